"""The Python API (``import coopcl``): what comes in is validated as the command line validates it, what a run
gives back is what its run folder holds, and the example script runs.

Runs are 1-2 s of simulated time of paper example 1 (about 0.1 s each); the command line is called in a
subprocess where its words or its files are the reference, and a Ctrl-C is sent to a subprocess. The whole
module takes about 10 s, most of it the example script (about 3 s), the figures (about 2 s) and four
subprocesses.
"""
from __future__ import annotations

import csv
import json
import re
import subprocess
import sys
import tempfile
from importlib.metadata import version
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import coopcl
from coopcl.orchestrator.scenario import builtin_names, dumps_toml

ROOT = Path(__file__).resolve().parent.parent


def cli(*args, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "coopcl.orchestrator.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd or ROOT, timeout=120)


def scenario_file(tmp_path: Path, name: str, replace: tuple[str, str] | None = None, **overrides) -> Path:
    """paper-example-1 as a TOML file (as resolved), one of its lines optionally rewritten."""
    text = dumps_toml(coopcl.load("paper-example-1", **overrides))
    if replace is not None:
        old, new = replace
        assert re.search(old, text, flags=re.M), old
        text = re.sub(old, new, text, count=1, flags=re.M)
    path = tmp_path / name
    path.write_text(text)
    return path


# ------------------------------------------------------------------ load
def test_load_by_name_path_dict_and_scenario_gives_the_same_scenario(tmp_path):
    scn = coopcl.load("paper-example-1", duration=1.5, **{"payload.mass": 2.0, "agents[2].drag": [0.1, 0.2, 0.3]})
    assert isinstance(scn, coopcl.Scenario)
    assert (scn.duration, scn.payload.mass, scn.agents[1].drag) == (1.5, 2.0, (0.1, 0.2, 0.3))
    assert scn.agents[0].drag == (0.2061,) * 3 and scn.source == "<built-in paper-example-1>"
    path = tmp_path / "s.toml"
    path.write_text(dumps_toml(scn))
    for again in (coopcl.load(path), coopcl.load(str(path)), coopcl.load(scn.to_dict()), coopcl.load(scn)):
        assert again.to_dict() == scn.to_dict()
    # overrides apply to a scenario and to a dict as to a file: before validation, as the file would say it
    assert coopcl.load(scn, duration=1.0).duration == 1.0 and scn.duration == 1.5
    assert coopcl.load(scn.to_dict(), **{"payload.mass": 3.0}).payload.mass == 3.0
    assert coopcl.load(path, **{"payload.mass": 3.0}).payload.mass == 3.0
    # numpy values are the numbers and lists they hold, validated as those
    again = coopcl.load(scn, duration=np.int64(1), **{"payload.disturbance": np.array([1.0, 2.0, 0.0])})
    assert (again.duration, again.payload.disturbance) == (1.0, (1.0, 2.0, 0.0))
    with pytest.raises(coopcl.ScenarioError, match=r"payload\.mass: must be > 0, got -2"):
        coopcl.load(scn, **{"payload.mass": np.float32(-2.0)})


@pytest.mark.parametrize("what, line, key", [
    ("negative mass", (r"^mass = 1\.5$", "mass = -1.5"), "payload.mass"),
    ("typo key", (r"^mass = 1\.5$", "mas = 1.5"), "payload.mas"),
])
def test_a_bad_file_through_the_api_is_the_clis_line(tmp_path, what, line, key):
    path = scenario_file(tmp_path, "bad.toml", replace=line)
    r = cli("validate", path)
    assert r.returncode == 2 and r.stdout == ""
    with pytest.raises(coopcl.ScenarioError) as exc:
        coopcl.load(path)
    assert r.stderr == f"coopcl: {exc.value}\n"
    assert str(exc.value).startswith(f"{path}: {key}: ")
    with pytest.raises(coopcl.ScenarioError) as again:  # and run() refuses it the same way, running nothing
        coopcl.run(path, tmp_path / "run")
    assert str(again.value) == str(exc.value) and not (tmp_path / "run").exists()


def test_an_unvalidated_dict_or_override_is_refused_naming_the_key(tmp_path):
    doc = coopcl.load("paper-example-1").to_dict()
    doc["payload"]["mass"] = -1.5
    with pytest.raises(coopcl.ScenarioError, match=r"^<dict>: payload\.mass: must be > 0, got -1\.5$"):
        coopcl.load(doc)
    del doc["payload"]["mass"]
    doc["payload"]["mas"] = 1.5
    with pytest.raises(coopcl.ScenarioError, match=r"^<dict>: payload\.mas: unknown key"):
        coopcl.run(doc)
    with pytest.raises(coopcl.ScenarioError, match=r"^<built-in paper-example-1>: payload\.mass: must be > 0"):
        coopcl.load("paper-example-1", **{"payload.mass": -2.0})
    with pytest.raises(coopcl.ScenarioError, match=r"^no-such-scenario: no such file, and not a built-in"):
        coopcl.load("no-such-scenario")
    with pytest.raises(coopcl.ScenarioError, match=r"^coopcl\.load: expected .* got int$"):
        coopcl.load(3)


def test_builtin_scenarios_and_version():
    scenarios = coopcl.builtin_scenarios()
    assert list(scenarios) == builtin_names() and "paper-example-1" in scenarios
    assert scenarios["paper-example-1"] == coopcl.load("paper-example-1").description
    assert coopcl.__version__ == version("coopcl")
    assert set(coopcl.__all__) <= set(dir(coopcl))
    assert coopcl.CLController.step_named.__doc__ and "step_named" in coopcl.CLController.__doc__


# ------------------------------------------------------------------ run
def test_a_run_in_memory_reads_the_log_and_removes_its_folder(tmp_path, monkeypatch):
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # where the run's temporary folder goes
    scn = coopcl.load("paper-example-1", duration=1.0)
    run = coopcl.run(scn)
    assert list(tmp_path.iterdir()) == []  # the temporary run folder is gone
    assert run.status == "completed" and run.message == "" and run.out_dir is None
    assert run.scenario.to_dict() == scn.to_dict()
    assert run.summary["status"] == "completed" and run.summary["rows"] == 101
    assert isinstance(run.log, pd.DataFrame) and run.log.index.name == "time"
    assert len(run.log) == round(scn.duration / scn.log_interval) + 1
    assert run.log.index[0] == 0.0 and run.log.index[-1] == 1.0 and "payload.M_hat" in run.log.columns
    assert run.log["payload.M_hat"].iloc[-1] == run.summary["payload"]["M"]["final"]  # the file's float, exactly
    assert re.fullmatch(r"<coopcl\.Run paper-example-1: completed 1 s; max \|v - v_d\| = .* M_hat = .* kg .*>",
                        repr(run)), repr(run)


def test_a_run_into_a_folder_writes_what_the_cli_writes(tmp_path):
    ours, theirs = tmp_path / "api", tmp_path / "cli"
    run = coopcl.run(coopcl.load("paper-example-1", duration=2.0), out=ours)
    r = cli("run", "paper-example-1", "--set", "duration=2", "--out", theirs, "--quiet")
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in ours.iterdir()) == sorted(p.name for p in theirs.iterdir())
    for name in ("log.csv", "scenario.toml", "fmu.json"):
        assert (ours / name).read_bytes() == (theirs / name).read_bytes(), name
    a, b = (json.loads((d / "summary.json").read_text()) for d in (ours, theirs))
    for s in (a, b):
        for key in ("wall_time_s", "real_time_factor"):
            s.pop(key)
    assert a == b
    assert run.out_dir == ours and run.summary == json.loads((ours / "summary.json").read_text())
    with open(ours / "log.csv") as fh:  # every value of run.log is the file's float, to the last bit
        header, *rows = list(csv.reader(fh))
    assert [run.log.index.name, *run.log.columns] == header
    exact = np.array([[float(x) for x in row] for row in rows])
    assert np.array_equal(np.column_stack([run.log.index.to_numpy(), run.log.to_numpy(dtype=float)]), exact)
    pd.testing.assert_frame_equal(run.log, coopcl.run(run.scenario).log)  # in memory: the same log


def test_a_diverged_run_is_a_result_with_its_log(tmp_path):
    run = coopcl.run(coopcl.load("paper-example-1", duration=1.0, **{"controller.K": 1e6}), out=tmp_path / "run")
    assert run.status == "diverged" and run.summary["status"] == "diverged"
    assert "deflection" in run.message and run.message == run.summary["message"]
    assert 0 < len(run.log) < 101 and run.log.index[-1] < 1.0 and (tmp_path / "run" / "log.csv").is_file()
    assert repr(run).startswith("<coopcl.Run paper-example-1: diverged at t = ") and run.message in repr(run)


def test_an_fmu_for_another_number_of_agents_is_the_clis_setup_error(tmp_path):
    from coopcl.controller_fmu.build import build_fmu

    fmu = build_fmu(3, tmp_path)
    r = cli("run", "paper-example-1", "--set", "duration=1", "--fmu", fmu, "--out", tmp_path / "cli")
    assert r.returncode == 2
    with pytest.raises(coopcl.RunSetupError) as exc:
        coopcl.run(coopcl.load("paper-example-1", duration=1.0), fmu=fmu)
    assert isinstance(exc.value, coopcl.ScenarioError)
    assert r.stderr == f"coopcl: {exc.value}\n" and "an FMU for 3 agents, the scenario has 2" in r.stderr


INTERRUPT = """
import os, signal, sys, threading, time
from pathlib import Path
import coopcl

out = Path(sys.argv[1])
def interrupt():  # Ctrl-C once the run is logging (its log is log.csv.part in a staging folder beside out)
    while not list(out.parent.glob(".run.coopcl-staging-*/log.csv.part")):
        time.sleep(0.01)
    time.sleep(0.2)
    os.kill(os.getpid(), signal.SIGINT)
threading.Thread(target=interrupt, daemon=True).start()
try:
    coopcl.run(coopcl.load("paper-example-1", duration=300.0), out)  # about 8 s if not stopped
except coopcl.RunInterrupted as exc:
    print(isinstance(exc, KeyboardInterrupt), exc.run.status, len(exc.run.log), exc.run.summary["status"])
"""


def test_ctrl_c_is_run_interrupted_with_the_run_so_far(tmp_path):
    """A SIGINT during coopcl.run (in a subprocess, about 1 s): a KeyboardInterrupt that holds the run so far."""
    r = subprocess.run([sys.executable, "-c", INTERRUPT, tmp_path / "run"], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    is_kbi, status, rows, written = r.stdout.split()
    assert (is_kbi, status, written) == ("True", "interrupted", "interrupted")
    assert 0 < int(rows) < 30001  # stopped before its 300 s


def test_plot_writes_the_figures_and_figures_returns_them(tmp_path):
    run = coopcl.run(coopcl.load("paper-example-1", duration=1.0))
    with pytest.raises(ValueError, match="made in memory"):
        run.plot()
    paths = run.plot(tmp_path / "figs")
    names = [p.name for p in paths]
    assert {"velocity.png", "payload_error.png", "drag_error.png", "paths.png"} <= set(names)
    assert sorted(p.name for p in (tmp_path / "figs").iterdir()) == sorted(names)  # the PNGs only, no lock left
    assert all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 10_000 for p in paths)
    figs = run.figures()
    assert list(figs) == names
    assert figs["payload_error.png"].axes[-1].get_lines()[0].get_xdata()[-1] == 1.0  # drawn from this run's log
    import matplotlib.pyplot as plt

    for fig in figs.values():
        plt.close(fig)
    (tmp_path / "a-file").write_text("")
    with pytest.raises(coopcl.RunFolderError, match="a-file: is a file"):
        run.plot(tmp_path / "a-file")


# ------------------------------------------------------------------ the example
@pytest.mark.slow  # the example's two runs in a subprocess
def test_the_first_steps_example_runs_with_the_public_api_only(tmp_path):
    """examples/first_steps.py, in a subprocess (about 4 s): it imports coopcl alone, and its two runs estimate
    the two payload masses they were given."""
    script = ROOT / "examples" / "first_steps.py"
    imports = re.findall(r"^\s*(?:import|from)\s+(\S+)", script.read_text(), flags=re.M)
    assert set(imports) <= {"coopcl", "pathlib"}, imports
    r = subprocess.run([sys.executable, script], capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert r.returncode == 0, r.stderr
    m = re.search(r"^M_hat: (\S+) kg payload -> (\S+) kg, (\S+) kg payload -> (\S+) kg$", r.stdout, flags=re.M)
    assert m, r.stdout
    light, light_hat, heavy, heavy_hat = map(float, m.groups())
    assert (light, heavy) == (1.5, 2.0)
    assert abs(light_hat / light - 1) < 0.01 and abs(heavy_hat / heavy - 1) < 0.01, m.group(0)
    assert (tmp_path / "first_steps" / "mass_estimates.png").stat().st_size > 10_000
    assert (tmp_path / "first_steps" / "velocity.png").is_file()
