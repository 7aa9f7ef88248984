"""Nothing lost, nothing silent: signals anywhere, a cache that checks what it runs, coopcl.run's folder rule.

Signals are sent at points chosen by the CPU time a command has used (``cli_zygote``'s
``signal_at_cpu``), spread over its whole life: its parsing and lazy imports, its setup (an FMU
unpacked, a plant built), its loop, its drawing and encoding, its writing. Whatever the point, the command
ends with exit 130 (or 0, when it had finished its work), one line on stderr and no traceback,
and nothing half-written: no ``.part`` file, no staging folder, no lock; a good run that was in
the folder is either there byte for byte or replaced whole. No assertion depends on where the
signal lands, so none depends on the machine's speed or load.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from conftest import ROOT
from test_error_table import REF, RUN, Zygote, _good_run, both, good_run, scenario

POINTS = 3  # signals per command, at 1/4, 2/4 and 3/4 of the CPU time of a whole run of it; SIGTERM and SIGINT


@pytest.fixture(scope="module")
def zygote(fmu_cache):
    z = Zygote()
    yield z
    z.close()


def _copy_fmu(tmp: Path) -> None:
    from coopcl.controller_fmu.build import cached_fmu

    shutil.copy(cached_fmu(2), tmp / "c.fmu")


def _whole_png(p: Path) -> bool:
    data = p.read_bytes()
    return data.startswith(b"\x89PNG\r\n\x1a\n") and data.endswith(b"IEND\xaeB`\x82")


def _run_state(tmp: Path, code: int) -> None:
    """tmp/run: the good run as it was, or a run that replaced it whole (its log as long as its summary says)."""
    run = tmp / "run"
    s = json.loads((run / "summary.json").read_text())
    log = (run / "log.csv").read_bytes()
    if log == (_good_run() / "log.csv").read_bytes() and s["status"] == "completed":
        assert code in (0, 130)
    else:
        assert s["status"] == "interrupted" and code == 130, s
    assert log.endswith(b"\n") and log.count(b"\n") - 1 == s["rows"]
    for png in run.glob("*.png"):
        assert _whole_png(png), png


def _animate_state(tmp: Path, code: int) -> None:
    video = tmp / "run" / "v.mp4"
    assert video.exists() == (code == 0)
    if code == 0:
        assert video.stat().st_size > 1000
    _run_state(tmp, 0)


def _build_state(tmp: Path, code: int) -> None:
    fmus = list((tmp / "b").glob("*.fmu")) if (tmp / "b").is_dir() else []
    assert len(fmus) == (code == 0)
    for f in fmus:
        with zipfile.ZipFile(f) as z:
            assert z.testzip() is None and "modelDescription.xml" in z.namelist()


COMMANDS = {  # what the signal interrupts: (setup, argv, check of what is on disk afterwards, signals sent)
    "run": (both(scenario(), good_run("run")), (*RUN, "--out", "run"), _run_state, POINTS),
    "run-through-an-unpacked-fmu": (both(scenario(), good_run("run"), _copy_fmu),
                                    ("run", "s.toml", "--fmu", "c.fmu", "--quiet", "--out", "run"), _run_state, POINTS),
    "animate-and-encode": (good_run("run"), ("animate", "run", "--out", "run/v.mp4", "--size", "160x120", "--fps",
                                             "20", "--quiet"), _animate_state, POINTS),
    "build-and-zip-an-fmu": (None, ("build-fmu", "--agents", "2", "--fmi", "3", "--out", "b"), _build_state, POINTS),
    # (coopcl plot's figures are guarded as the frames are, one Interrupts flag between figures; its drawing
    # costs seconds of CPU, animate's a fraction: the drawing is interrupted here)
}


def _one(zygote: Zygote, tmp: Path, setup, argv, at: float, sig: str) -> tuple[int, str, float | None]:
    tmp.mkdir(parents=True)
    if setup is not None:
        setup(tmp)
    out, err, cpu = tmp.parent / f"{tmp.name}.out", tmp.parent / f"{tmp.name}.err", tmp.parent / f"{tmp.name}.cpu"
    pid = zygote.start(list(argv), tmp, {}, out, err, signal_at_cpu=at, signal=sig, cpu_file=str(cpu))
    code = zygote.wait(pid, 300)
    return code, err.read_text(), float(cpu.read_text()) if cpu.exists() else None


# animate-and-encode (matplotlib and ffmpeg at every counted point) in the slow tier
@pytest.mark.parametrize("what", [pytest.param(w, marks=pytest.mark.slow) if w == "animate-and-encode" else w
                                  for w in COMMANDS])
def test_a_signal_at_any_point_leaves_nothing_half_written(what, tmp_path, zygote):
    setup, argv, check, points = COMMANDS[what]
    code, err, cpu = _one(zygote, tmp_path / "whole", setup, argv, 0.0, "SIGINT")  # no signal: its CPU time
    assert code == 0, err
    check(tmp_path / "whole", 0)
    for k in range(1, points + 1):
        at, sig = cpu * k / (points + 1), ("SIGINT", "SIGTERM")[k % 2]
        tmp = tmp_path / f"at-{k}"
        code, err, _ = _one(zygote, tmp, setup, argv, at, sig)
        where = f"{what}: {sig} at {at:.3f} s of CPU of {cpu:.3f}: exit {code}: {err[-600:]}"
        assert code in (0, 130) and "Traceback" not in err, where
        lines = [x for x in err.strip().splitlines() if not x.startswith("coopcl: warning: ")]
        if code == 130:
            assert len(lines) == 1 and lines[0].startswith("coopcl: ") and "interrupted" in lines[0], where
        assert not [p for p in tmp.rglob("*") if p.name.endswith(".part") or "coopcl-staging" in p.name
                    or p.name == ".coopcl.lock"], where
        check(tmp, code)


def test_a_damaged_cache_costs_a_rebuild_with_a_warning(tmp_path, fmu_cache):
    """Eight zeroed bytes in the cached log formatter, junk in the cached controller object (its library not
    linked yet): the run completes, writes the same bytes as a run on a sound cache, and says which files of
    the cache it built again, once each."""
    from coopcl.controller_fmu.build import cached_core_library
    from coopcl.orchestrator.csvtext import _library

    cached_core_library()
    _library()
    cache = tmp_path / "cache"
    shutil.copytree(fmu_cache, cache, ignore=shutil.ignore_patterns(".build-*"))  # not another worker's build in progress
    (lib,) = cache.glob("lib/*/libcoopcl_csvtext.so")
    data = bytearray(lib.read_bytes())
    data[len(data) // 2:len(data) // 2 + 8] = bytes(8)
    lib.write_bytes(bytes(data))
    (obj,) = cache.glob("obj/*/clcore.o")
    obj.write_bytes(b"junk\n")
    (core,) = cache.glob("lib/*/libcoopcl_clcore.so")
    shutil.rmtree(core.parent)
    scenario()(tmp_path)
    env = {**os.environ, "PYTHONPATH": str(ROOT), "COOPCL_CACHE": str(cache)}
    r = subprocess.run([sys.executable, "-m", "coopcl.orchestrator.cli", *RUN, "--out", "run"], cwd=tmp_path,
                       capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 0, r.stderr
    warned = r.stderr.strip().splitlines()
    assert len(warned) == 2 and all(w.startswith(f"coopcl: warning: coopcl's cache {cache}: ") for w in warned), warned
    assert f"{lib} is not the file built there" in warned[0] + warned[1]
    assert f"{obj} is not the file built there" in warned[0] + warned[1]
    assert (tmp_path / "run" / "log.csv").read_bytes() == (_good_run() / "log.csv").read_bytes()
    r = subprocess.run([sys.executable, "-m", "coopcl.orchestrator.cli", *RUN, "--out", "again"], cwd=tmp_path,
                       capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 0 and r.stderr == "", r.stderr  # rebuilt once: the next run finds it sound


def test_coopcl_run_out_follows_the_command_lines_rule(tmp_path):
    """coopcl.run(..., out=) refuses to replace a completed run of another scenario unless overwrite=True, and
    a run it refuses, or one that cannot start, leaves the folder's bytes as they were."""
    import coopcl
    from coopcl.orchestrator.runfolder import RunFolderError

    out = tmp_path / "run"
    shutil.copytree(_good_run(), out)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    scn = coopcl.load(str(_good_run() / "scenario.toml"))
    with pytest.raises(RunFolderError, match=r"run: holds a completed run of another scenario \(payload.mass "
                       r"differs\); --overwrite replaces it"):
        coopcl.run(scn.replace(**{"payload.mass": 2.0}), out, controller="inprocess")
    (tmp_path / "junk.fmu").write_bytes(REF.read_bytes())
    with pytest.raises(coopcl.ScenarioError, match="junk.fmu: not an FMU"):
        coopcl.run(scn, out, fmu=tmp_path / "junk.fmu")
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    res = coopcl.run(scn.replace(**{"payload.mass": 2.0}), out, controller="inprocess", overwrite=True)
    assert res.status == "completed" and "mass = 2.0" in (out / "scenario.toml").read_text()
