# coopcl: every target makes its own virtual environment in .venv.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-stamp

.PHONY: demo test test-slow test-all test-floors test-wheels-only test-platforms bench results fmu docs clean

# The controller, its FMUs and the plant's C core are compiled on first use into coopcl's cache.
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[all,test]'
	touch $(STAMP)

# Build the controller FMU, run the paper's first example through it, write CSV and figures.
demo: $(STAMP)
	$(BIN)/coopcl build-fmu --agents 2 --out build
	$(BIN)/coopcl run paper-example-1 --fmu build/coopcl_controller_n2.fmu --out runs/paper-example-1 --plot
	@echo "demo: log, summary and figures in runs/paper-example-1/"

# The suite on two workers (pytest-xdist): every test is independent of the others' order and process.
# `make test` is the fast tier (about 3 minutes on two cores); `make test-slow` runs the tests marked slow
# (long runs, every built-in scenario against the readable references, Dask, tutorials: docs/testing.md);
# `make test-all` both at once. Python's bytecode cache is on for them (in build/pycache) even where the
# environment turns it off: pytest's assertion rewriting and every subprocess's imports are then compiled once.
# --dist loadgroup: the tests that share a module's costly fixture (an xdist_group) run on one worker.
PYTEST := env -u PYTHONDONTWRITEBYTECODE PYTHONPYCACHEPREFIX=$(CURDIR)/build/pycache $(BIN)/python -m pytest
test: $(STAMP)
	$(PYTEST) -q -n 2 --dist loadgroup -m "not slow"

test-slow: $(STAMP)
	$(PYTEST) -q -n 2 --dist loadgroup -m slow

test-all: $(STAMP)
	$(PYTEST) -q -n 2 --dist loadgroup

# The lowest versions pyproject.toml allows (uv's --resolution lowest-direct), in a fresh venv of a
# non-editable install: paper example 1 from outside the repository, and the short-reference tests (the
# installed package, not this tree: pytest puts only tests/ on the path). A few minutes.
FLOORS := build/floors
test-floors:
	rm -rf $(FLOORS)
	$(PYTHON) -m venv $(FLOORS)/uv
	$(FLOORS)/uv/bin/python -m pip install -q uv
	$(FLOORS)/uv/bin/uv venv -q -p $(PYTHON) $(FLOORS)/venv
	VIRTUAL_ENV=$(abspath $(FLOORS)/venv) $(FLOORS)/uv/bin/uv pip install -q --native-tls --resolution lowest-direct '.[test]'
	VIRTUAL_ENV=$(abspath $(FLOORS)/venv) $(FLOORS)/uv/bin/uv pip list
	cd $(FLOORS) && COOPCL_CACHE=$(abspath $(FLOORS)/cache) venv/bin/coopcl run paper-example-1 --out paper-example-1 --quiet
	COOPCL_CACHE=$(abspath $(FLOORS)/cache) $(FLOORS)/venv/bin/pytest -q -n 2 -p no:cacheprovider tests/test_scope.py \
	  -k short_runs_match_committed_references

# A wheels-only install on Python 3.12 or 3.13 (WHEELS_PYTHON; skipped, saying so, where neither runs): a
# fresh venv, `pip install --only-binary :all: .` (the MuJoCo engine, no pybullet), paper example 1 on MuJoCo
# from outside the repository on both C paths, its log byte-identical with the PyBullet run of .venv. A few
# minutes (the downloads).
WHEELS := build/wheels-only
WHEELS_PYTHON ?= $(shell for p in python3.12 python3.13; do $$p -c '' 2>/dev/null && command -v $$p && break; done)
test-wheels-only: $(STAMP)
	@if [ -z "$(WHEELS_PYTHON)" ]; then echo "test-wheels-only: no python3.12 or python3.13 here: skipped"; else \
	  set -e; rm -rf $(WHEELS); $(WHEELS_PYTHON) -m venv $(WHEELS)/venv; \
	  $(WHEELS)/venv/bin/python -m pip install -q --only-binary :all: .; \
	  if $(WHEELS)/venv/bin/python -c "import pybullet" 2>/dev/null; then echo "pybullet was installed"; exit 1; fi; \
	  cd $(WHEELS) && COOPCL_CACHE=$(abspath $(WHEELS)/cache) venv/bin/coopcl run paper-example-1 \
	    --set plant.engine=mujoco --out mujoco --quiet && cd $(CURDIR); \
	  $(WHEELS)/venv/bin/python -c "import json, sys; s = json.load(open('$(WHEELS)/mujoco/summary.json')); \
	    sys.exit(0 if s['plant']['path'] == 'C core' and s['loop']['path'] == 'C' else str((s['plant'], s['loop'])))"; \
	  $(BIN)/coopcl run paper-example-1 --out $(WHEELS)/pybullet --quiet; \
	  cmp $(WHEELS)/mujoco/log.csv $(WHEELS)/pybullet/log.csv; \
	  echo "test-wheels-only: $$($(WHEELS)/venv/bin/python --version), MuJoCo, the same log as PyBullet's"; fi

# The FMU's binaries for every platform, cross-built with zig (the [cross] extra), inspected and replayed
# (tests/test_platforms.py; the aarch64 replay needs qemu-user and libc6-arm64-cross). zig builds each
# target's C library on first use, into build/zig-cache: about 25 minutes the first time, then a few.
ZIG_GLOBAL_CACHE_DIR ?= $(CURDIR)/build/zig-cache
test-platforms: $(STAMP)
	$(BIN)/python -m pip install -q -e '.[test,cross]'
	COOPCL_TEST_PLATFORMS=1 ZIG_GLOBAL_CACHE_DIR=$(ZIG_GLOBAL_CACHE_DIR) $(BIN)/python -m pytest -q tests/test_platforms.py

fmu: $(STAMP)
	$(BIN)/coopcl build-fmu --agents 2 --out build

# Regenerate the generated parts of docs/: the scenario reference (from the key declarations) and the FMU's
# signal table (from the N = 2 FMU's model description).
docs: $(STAMP)
	$(BIN)/python -m coopcl.orchestrator.scenario docs/scenario.md
	$(BIN)/coopcl build-fmu --agents 2 --out build
	$(BIN)/python -m coopcl.orchestrator.fmu_info docs/fmu.md build/coopcl_controller_n2.fmu

# Regenerate the committed reference results under results/ (runs and studies; a few minutes).
results: $(STAMP)
	$(BIN)/python -m coopcl.orchestrator.reference results
	$(BIN)/python -m coopcl.orchestrator.reference --short tests/reference

bench: $(STAMP)
	$(BIN)/python bench/bench.py
	$(BIN)/python bench/bench_startup.py
	$(BIN)/python bench/bench_runs.py --repeat 1

clean:
	rm -rf $(VENV) build runs .pytest_cache
