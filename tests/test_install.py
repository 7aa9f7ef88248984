"""The install: one top-level package, coopcl (a wheel of this tree in a fresh venv), and the extras.

The wheel is built once (``pip wheel --no-deps``), installed with ``--no-deps`` into a venv whose heavy
dependencies (numpy, pybullet, fmpy, ...) come from this environment's site-packages through a .pth
line; everything runs from a folder outside the repository.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

from conftest import ROOT

# the module's tests on one pytest-xdist worker (--dist loadgroup): its fixture (installed: the wheel) made once
pytestmark = pytest.mark.xdist_group("test_install")


def _run(args, cwd, **kw):
    return subprocess.run([str(a) for a in args], cwd=cwd, capture_output=True, text=True, timeout=300, **kw)


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(wheel, the venv's python, its site-packages, a folder outside the repository)."""
    tmp = tmp_path_factory.mktemp("install")
    # the sources only: setuptools builds in the tree, and a build/ folder left there by an earlier build
    # (of another layout) would end up in the wheel
    src = tmp / "src"
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(".git", ".venv", "build", "runs", "results", "*.so",
                                                             "__pycache__", "*.egg-info", ".pytest_cache"))
    r = _run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", tmp / "dist",
              src], tmp)
    assert r.returncode == 0, r.stderr
    wheel = next((tmp / "dist").glob("coopcl-*.whl"))
    assert _run([sys.executable, "-m", "venv", "--without-pip", tmp / "venv"], tmp).returncode == 0
    py = tmp / "venv" / "bin" / "python"
    site = Path(_run([py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], tmp).stdout.strip())
    r = _run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-index", "--target", site, wheel], tmp)
    assert r.returncode == 0, r.stderr
    # the dependencies from here, after the venv's own packages (a path only: that folder's .pth files,
    # among them this tree's editable install, are not read)
    (site / "zz_coopcl_test_dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    elsewhere = tmp / "elsewhere"
    elsewhere.mkdir()
    return wheel, py, site, elsewhere


@pytest.mark.slow
def test_the_wheel_installs_one_top_level_package(installed):
    """About 20-30 s (the wheel's build compiles the plant's C files)."""
    wheel, py, site, elsewhere = installed
    with zipfile.ZipFile(wheel) as z:
        top = {name.split("/")[0] for name in z.namelist()}
    assert top == {"coopcl", wheel.name.split("-")[0] + "-" + wheel.name.split("-")[1] + ".dist-info"}, top
    for name in ("plant", "orchestrator", "controller_fmu"):
        r = _run([py, "-c", f"import {name}"], elsewhere)  # namespace: keep
        assert r.returncode == 1 and f"No module named '{name}'" in r.stderr, (name, r.stderr)
    r = _run([py, "-c", "import coopcl.plant, coopcl.orchestrator.cli, coopcl.controller_fmu.core, coopcl; "
              "print(coopcl.plant.__file__); print(coopcl.__version__)"], elsewhere)
    assert r.returncode == 0, r.stderr
    assert r.stdout.splitlines()[0].startswith(str(site)) and r.stdout.splitlines()[1] == "0.1.0"


@pytest.mark.slow
def test_coopcl_runs_paper_example_1_outside_the_repository(installed):
    """A short run of the built-in scenario (package data of the wheel), by ``python -m coopcl``."""
    _wheel, py, site, elsewhere = installed
    r = _run([py, "-m", "coopcl", "run", "paper-example-1", "--set", "duration=0.5", "--out", "run", "--quiet"],
             elsewhere)
    assert r.returncode == 0, r.stderr
    assert (elsewhere / "run" / "log.csv").read_text().count("\n") == 52  # the header, t = 0, 0.01, ..., 0.5 s
    summary = json.loads((elsewhere / "run" / "summary.json").read_text())  # the wheel holds every C source
    assert summary["plant"]["path"] == "C core" and summary["loop"]["path"] == "C", (summary["plant"], summary["loop"])
    assert str(ROOT) not in _run([py, "-c", "import coopcl.orchestrator.master as m; print(m.__file__)"],
                                 elsewhere).stdout


@pytest.mark.parametrize("blocked, argv, line", [
    ("dask", ["sweep", "noisy-sensors-seeds", "--out", "study"],
     "coopcl: coopcl sweep needs the 'sweep' extra: pip install 'coopcl[sweep]'"),
    ("pythonfmu", ["build-fmu", "--python", "--agents", "2", "--out", "fmu"],
     "coopcl: coopcl build-fmu --python needs the 'fmi-tools' extra: pip install 'coopcl[fmi-tools]'"),
])
def test_a_missing_extra_is_one_line_naming_it(tmp_path, blocked, argv, line):
    """Without the extra's package (made unimportable in the child), one line and exit 2; no study, no FMU."""
    code = (f"import sys; sys.modules[{blocked!r}] = None; from coopcl.orchestrator.cli import main; "
            f"sys.exit(main({argv!r}))")
    r = _run([sys.executable, "-c", code], tmp_path, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert (r.returncode, r.stderr.strip()) == (2, line), r.stderr
    assert not (tmp_path / "study").exists() and not list(tmp_path.rglob("*.fmu"))
