"""Shared fixtures: a per-session FMU cache, helpers to run short scenarios."""
from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pytest

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent


@pytest.fixture(scope="session", autouse=True)
def fmu_cache(tmp_path_factory):
    """Keep the tests' FMU builds out of the user's cache: one fresh cache per session, shared by the
    session's pytest-xdist workers (the cache's own file locks make concurrent builds build once, as for
    any processes sharing a cache), so each controller, FMU and C core is compiled once, not once per worker."""
    if os.environ.get("PYTEST_XDIST_WORKER"):
        cache = tmp_path_factory.getbasetemp().parent / "fmu-cache"  # the session's folder, above each worker's
        cache.mkdir(exist_ok=True)
    else:
        cache = tmp_path_factory.mktemp("fmu-cache")
    old = os.environ.get("COOPCL_CACHE")
    os.environ["COOPCL_CACHE"] = str(cache)
    yield cache
    if old is None:
        os.environ.pop("COOPCL_CACHE", None)
    else:
        os.environ["COOPCL_CACHE"] = old


@pytest.fixture(scope="session")
def fmu2(fmu_cache):
    from coopcl.controller_fmu.build import cached_fmu

    return cached_fmu(2)


@pytest.fixture
def example1():
    from coopcl.orchestrator.scenario import load_scenario

    return load_scenario("paper-example-1")


def scenario_file(name: str) -> Path:
    return HERE / "scenarios" / f"{name}.toml"


@pytest.fixture(scope="session")
def recorded_example1(fmu2, tmp_path_factory):
    """A 3 s run of paper example 1 through the FMU, logged at every step (1 ms): the replay script."""
    from coopcl.orchestrator.master import run_scenario
    from coopcl.orchestrator.scenario import load_scenario

    scn = load_scenario("paper-example-1", duration=3.0)
    out = tmp_path_factory.mktemp("example1-every-step")
    res = run_scenario(scn, out, controller="fmu", fmu_path=fmu2, log_every_step=True)
    assert res.status == "completed"
    return out


def excited_inputs(n: int, t: float) -> np.ndarray:
    """Smooth, persistently exciting measurements at t (no plant): enough to fill and churn the stacks."""
    u = np.zeros(12 * n + 9)
    u[:3] = [5.0 * (1 - math.exp(-t)), 2.0 * (1 - math.exp(-t)), 0.0]
    u[6 + 9 * n:9 + 9 * n] = [5.0 * math.exp(-t), 2.0 * math.exp(-t), 0.0]  # v_d_dot
    a = u[3:3 + 9 * n].reshape(n, 3, 3)
    for i in range(n):
        a[i, 1] = u[:3] + 0.1 * np.sin(np.array([3.0, 5.0, 7.0]) * t + i)
        a[i, 0] = t * u[:3]
        a[i, 2] = [3.0 + math.sin(2 * t + i), 1.0 + math.cos(3 * t), 7.0 + 0.5 * math.sin(t)]
    u[3 + 9 * n:6 + 9 * n] = u[:3] + 0.05 * np.cos(np.array([2.0, 3.0, 4.0]) * t)
    for i in range(n):  # what the vehicles deliver: near the weight and the set-point, lagging a little
        u[9 + 9 * n + 3 * i:12 + 9 * n + 3 * i] = [0.3 * math.sin(t - 0.01 + i), 0.2 * math.cos(t), 9.0 + math.sin(3 * t)]
    return u


@pytest.fixture(scope="session")
def short_runs_every_step(tmp_path_factory):
    """name -> (resolved short scenario, its log.csv logged at every step), the C controller in-process
    (another controller, which has no in-process mode, through its FMU); each run made once per session,
    on first use."""
    from coopcl.orchestrator.master import run_scenario
    from coopcl.orchestrator.reference import short_scenario

    done = {}

    def get(name):
        if name not in done:
            scn = short_scenario(name)
            out = tmp_path_factory.mktemp(f"short-{name}")
            mode = "inprocess" if scn.controller.model == "cl" else "fmu"
            res = run_scenario(scn, out, controller=mode, log_every_step=True)
            assert res.status == "completed", res.message
            done[name] = (scn, out / "log.csv")
        return done[name]

    return get


def builtin_scenarios(fast: tuple[str, ...]) -> list:
    """Every built-in scenario as a parameter; those not in ``fast`` (one per distinct code path the test
    exercises) marked ``slow``: ``make test`` runs the fast ones, ``make test-slow`` the rest (docs/testing.md).
    Each scenario's tests go to one pytest-xdist worker (``--dist loadgroup``), which makes its session's short
    run (short_runs_every_step) once."""
    from coopcl.orchestrator.scenario import builtin_names

    names = builtin_names()
    missing = [n for n in fast if n not in names]
    assert not missing, f"not built-in scenarios: {missing}"
    return [pytest.param(n, id=n, marks=[pytest.mark.xdist_group(f"short-run-{n}"),
                                         *(() if n in fast else [pytest.mark.slow])]) for n in names]


@pytest.fixture(scope="module")
def forked_cli(fmu_cache):
    """``forked_cli(tmp_path, *args)``: ``coopcl ARGS`` from the repository in a child forked from one process
    that imported the command line once (tests/cli_zygote.py: the child's own pid, cwd, environment, files and
    exit code), as a CompletedProcess; for tables of cases whose answer a fresh interpreter gives the same."""
    import subprocess

    from test_error_table import Zygote

    zygote = Zygote()

    def run(tmp_path: Path, *args, cwd: Path = ROOT, timeout: float = 120) -> subprocess.CompletedProcess:
        argv = [str(a) for a in args]
        out, err = tmp_path / "forked-stdout.txt", tmp_path / "forked-stderr.txt"
        code = zygote.wait(zygote.start(argv, cwd, {}, out, err), timeout)
        return subprocess.CompletedProcess(argv, code, out.read_text(), err.read_text())

    yield run
    zygote.close()
