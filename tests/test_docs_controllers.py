"""docs/controllers.md, run as a reader would: every block in order, in an empty folder.

A block after a paragraph ending "Save this as `NAME`:" is written to NAME; any other ```bash block runs in bash (-e),
any other ```python block in Python, both with this interpreter's scripts first on PATH (``coopcl``,
``python``). Every command of the page runs: the Python class from a scenario and from ``coopcl.run``, the
pythonfmu FMU built and run, the C FMU compiled, validated and run, the three logs compared, and the
step-wise loop. About 6 s (four 2-s runs of three agents, in subprocesses).
"""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys

import pytest

from conftest import ROOT

PAGE = ROOT / "docs" / "controllers.md"
_BLOCK = re.compile(r"^```(\w+)\n(.*?)^```$", re.S | re.M)


def blocks(text: str) -> list[tuple[str, str | None, str]]:
    out = []
    for m in _BLOCK.finditer(text):
        before = " ".join(text[:m.start()].rstrip().split("\n\n")[-1].split())  # the paragraph before it
        save = re.search(r"Save this as `([^`]+)`:$", before)
        out.append((m.group(1), save.group(1) if save else None, m.group(2)))
    return out


def test_the_page_has_the_three_ways_and_saves_each_file():
    saved = [name for _, name, _ in blocks(PAGE.read_text()) if name]
    assert saved == ["velocity_p.py", "velocity_p.toml", "velocity_p_fmu.py", "velocity_p_fmu.toml", "model.c",
                     "fmi2.c", "make_fmu.py", "velocity_p_c.toml"]


@pytest.mark.slow  # every block of docs/controllers.md, builds included
@pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler")
def test_every_block_of_the_tutorial_runs(tmp_path, fmu_cache):
    env = {**os.environ, "PATH": f"{os.path.dirname(sys.executable)}{os.pathsep}{os.environ['PATH']}",
           "PYTHONPATH": str(tmp_path)}
    for lang, name, code in blocks(PAGE.read_text()):
        if name is not None:
            (tmp_path / name).write_text(code)
            continue
        assert lang in ("bash", "python"), f"a {lang} block that is neither saved nor run"
        cmd = ["bash", "-e", "-c", code] if lang == "bash" else [sys.executable, "-c", code]
        r = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True)
        assert r.returncode == 0, f"{code}\n--- stdout\n{r.stdout}\n--- stderr\n{r.stderr}"
        if "validate_fmu" in code:
            assert "valid" in r.stdout.splitlines()  # fmpy found nothing wrong with the C FMU
        if "coopcl compare" in code:
            assert "FAIL" not in r.stdout
        if "Simulation" in code:
            assert r.stdout.startswith("completed 2.0 ")
    logs = {d: (tmp_path / "runs" / d / "log.csv") for d in ("python", "python-api", "pythonfmu", "c")}
    assert all(p.is_file() for p in logs.values())
    assert logs["python"].read_bytes() == logs["python-api"].read_bytes()
    import coopcl

    same = coopcl.compare(logs["python"], logs["c"], rtol=0.0, atol=0.0, signals="robot*,agent*,payload*")
    assert same.passed, same.report()  # the C law is the Python law's arithmetic, bit for bit
