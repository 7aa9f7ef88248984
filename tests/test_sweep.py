"""Studies: expansion, a LocalCluster, a real dask scheduler, SIGINT and --resume, failures.

Real dask.distributed and real processes throughout; runs are 1-2 s of simulated time.
Every scheduler and worker process started here binds to 127.0.0.1 on a port the OS
chooses, and is killed by its fixture's finaliser.
"""
import csv
import glob
import json
import math
import os
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest

from conftest import ROOT
from coopcl.orchestrator.cli import main as coopcl_main
from coopcl.orchestrator.master import run_scenario
from coopcl.orchestrator.scenario import load_scenario
from coopcl.orchestrator.sweep import is_complete, load_study, run_folder, run_study

BIN = Path(sys.executable).parent

ISSUE_FORM = """base = "paper-example-1"      # a built-in scenario's name or a path
[set]                          # fixed overrides for every run
duration = 10.0
[grid]                         # every combination
"payload.mass" = [1.0, 2.0, 4.0]
"agents.1.drag" = [[0.2, 0.2, 0.2], [0.3, 0.3, 0.3]]
[random]                       # Monte Carlo: `runs` draws at each grid point
runs = 100
seed = 7
"payload.disturbance.0" = {uniform = [0.0, 8.0]}
"""

SIX = """base = "paper-example-1"
[set]
duration = 1.5
[grid]
team_size = [2, 3]
"payload.mass" = [1.0, 2.0, 4.0]
[random]
seed = 3
"payload.disturbance.1" = {normal = [2.0, 0.5]}
"""


def write(tmp_path, text, name="study.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def read_csv(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def coopcl(*args, **kw):
    return subprocess.run([str(BIN / "coopcl"), *map(str, args)], capture_output=True, text=True, cwd=ROOT, **kw)


# ------------------------------------------------------------------ the study file
@pytest.mark.slow  # 600 runs' scenarios resolved three times
def test_issue_form_expands_reproducibly(tmp_path):
    path = write(tmp_path, ISSUE_FORM)
    a, b = load_study(path), load_study(path)
    assert len(a.runs) == 3 * 2 * 100
    assert [r.name for r in a.runs] == [r.name for r in b.runs]
    assert [r.params for r in a.runs] == [r.params for r in b.runs]
    assert len({r.name for r in a.runs}) == len(a.runs)
    first = a.runs[0]
    assert first.params["payload.mass"] == 1.0 and first.params["agents.1.drag"] == [0.2, 0.2, 0.2]
    assert first.scenario["duration"] == 10.0 and first.scenario["payload"]["mass"] == 1.0
    assert first.scenario["payload"]["disturbance"][0] == first.params["payload.disturbance.0"]
    assert first.scenario["agents"][1]["drag"] == (0.2061,) * 3  # only agent 0 varies
    draws = [r.params["payload.disturbance.0"] for r in a.runs]
    assert all(0.0 <= d < 8.0 for d in draws) and len(set(draws)) == len(draws)
    # The last grid point, mass 4 with drag 0.3, holds the last 100 runs.
    assert {r.params["payload.mass"] for r in a.runs[-100:]} == {4.0}
    other = load_study(write(tmp_path, ISSUE_FORM.replace("seed = 7", "seed = 8"), "s8.toml"))
    assert [r.params for r in other.runs] != [r.params for r in a.runs]


def test_the_three_distributions(tmp_path):
    text = ('base = "paper-example-1"\n[random]\nruns = 400\nseed = 1\n"payload.mass" = {log-uniform = [0.5, 5.0]}\n'
            '"payload.disturbance.0" = {normal = [3.0, 0.5]}\n"payload.disturbance.1" = {uniform = [-1.0, 1.0]}\n')
    runs = load_study(write(tmp_path, text)).runs
    import numpy as np

    m = np.array([r.params["payload.mass"] for r in runs])
    n = np.array([r.params["payload.disturbance.0"] for r in runs])
    u = np.array([r.params["payload.disturbance.1"] for r in runs])
    assert m.min() >= 0.5 and m.max() <= 5.0 and abs(np.median(np.log(m)) - np.log(np.sqrt(2.5))) < 0.15
    assert abs(n.mean() - 3.0) < 0.1 and abs(n.std() - 0.5) < 0.1
    assert u.min() >= -1.0 and u.max() < 1.0 and abs(u.mean()) < 0.1
    rng = np.random.default_rng(1)  # the documented order: run by run, keys in file order
    first = [float(np.exp(rng.uniform(np.log(0.5), np.log(5.0)))), float(rng.normal(3.0, 0.5)), float(rng.uniform(-1, 1))]
    assert list(runs[0].params.values()) == first


def test_team_size_spreads_copies_of_agent_0(tmp_path):
    study = load_study(write(tmp_path, 'base = "paper-example-1"\n[grid]\nteam_size = [1, 2, 3, 4]\n'))
    base = load_scenario("paper-example-1")
    by_n = {r.params["team_size"]: r.scenario for r in study.runs}
    assert by_n[2]["agents"] == base["agents"]  # the base team, exactly
    for n, scn in by_n.items():
        assert len(scn["agents"]) == n
        for i, a in enumerate(scn["agents"]):
            assert a["mass"] == 0.75 and a["drag"] == (0.2061,) * 3
            x, y, z = a["attach"]
            assert math.isclose(math.hypot(x, y), 0.15) and z == 0.0
            assert math.isclose(math.atan2(y, x) % (2 * math.pi), (math.pi / 2 + 2 * math.pi * i / n) % (2 * math.pi),
                                abs_tol=1e-9)


@pytest.mark.parametrize("text,expect", [
    ('base = "paper-example-1"\nbogus = 1\n', "bogus: unknown key"),
    ('[grid]\n"payload.mass" = [1.0]\n', "base: missing"),
    ('base = "nope-such-scenario"\n', "base: nope-such-scenario: no such file"),
    ('base = "paper-example-1"\n[grid]\n"payload.mas" = [1.0]\n', "grid.payload.mas: no such key in the base scenario"),
    ('base = "paper-example-1"\n[grid]\n"agents.3.drag" = [[0.1, 0.1, 0.1]]\n', "grid.agents.3.drag: '3' is not an index"),
    ('base = "paper-example-1"\n[set]\n"payload.mass.x" = 1.0\n', "set.payload.mass.x: payload.mass is a single value"),
    ('base = "paper-example-1"\n[grid]\n"payload.mass" = []\n', "grid.payload.mass: must be a non-empty list"),
    ('base = "paper-example-1"\n[grid]\n"payload.mass" = [1.0, -2.0]\n', "payload.mass: must be > 0, got -2.0"),
    ('base = "paper-example-1"\n[random]\nruns = 0\nseed = 1\n', "random.runs: must be an integer >= 1"),
    ('base = "paper-example-1"\n[random]\nruns = 2\nseed = 1\n"payload.mass" = {gamma = [1.0, 2.0]}\n',
     "random.payload.mass: unknown distribution 'gamma'"),
    ('base = "paper-example-1"\n[random]\nruns = 2\nseed = 1\n"payload.mass" = {uniform = [2.0, 1.0]}\n',
     "random.payload.mass: uniform: low must be < high"),
    ('base = "paper-example-1"\n[random]\nruns = 2\nseed = 1\n"payload.mass" = {log_uniform = [0.0, 1.0]}\n',
     "log_uniform: low must be > 0"),
    ('base = "paper-example-1"\n[random]\nruns = 2\nseed = 1\n"payload.mass" = {normal = [1.0, 0.0]}\n',
     "normal: the standard deviation must be > 0"),
    ('base = "paper-example-1"\n[random]\nruns = 2\n"payload.mass" = {uniform = [1.0, 2.0]}\n', "random.seed: missing"),
    ('base = "paper-example-1"\n[grid]\nteam_size = [2, 0]\n', "grid.team_size: must be an integer >= 1, got 0"),
    ('base = "paper-example-1"\n[set]\n"payload.mass" = 2.0\n[grid]\n"payload.mass" = [1.0]\n', "also fixed in [set]"),
    ('base = "paper-example-1"\n[grid]\n"payload.mass" = [1.0]\n[set]\n"duration" = 0.0015\n',
     "duration: 0.0015 is not a whole multiple of step"),
    ('base = "paper-example-1"\n[grid\n', "not valid TOML"),
])
def test_bad_study_is_one_clear_line_and_runs_nothing(tmp_path, capsys, text, expect):
    path = write(tmp_path, text)
    out = tmp_path / "out"
    assert coopcl_main(["sweep", str(path), "--out", str(out), "--workers", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"coopcl: {path}: ") and expect in err[0], err
    assert not out.exists()


def test_dry_run_lists_the_runs_and_runs_nothing(tmp_path, capsys):
    path = write(tmp_path, SIX)
    assert coopcl_main(["sweep", str(path), "--dry-run", "--out", str(tmp_path / "o")]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [line.split()[0] for line in lines] == [r.name for r in load_study(path).runs]
    assert lines[0].split()[1:3] == ["team_size=2", "payload.mass=1.0"]
    assert not (tmp_path / "o").exists()
    assert coopcl_main(["sweep", str(path), "--workers", "2", "--scheduler", "tcp://127.0.0.1:1"]) == 2
    assert "--workers: only for the local cluster" in capsys.readouterr().err


# ------------------------------------------------------------------ a LocalCluster
@pytest.fixture(scope="module")
def local_six(tmp_path_factory, fmu_cache):
    """The 6-run study on a LocalCluster of 2 worker processes (N = 2 and N = 3 FMUs built by the workers)."""
    tmp = tmp_path_factory.mktemp("six")
    study = load_study(write(tmp, SIX))
    res = run_study(study, tmp / "local", workers=2, progress=False)
    return study, tmp / "local", res


@pytest.mark.xdist_group("local_six")  # one worker makes the LocalCluster study once
@pytest.mark.slow  # the LocalCluster study of the local_six fixture
def test_local_cluster_study_csv_matches_run_folders(local_six):
    study, out, res = local_six
    assert (res.total, res.completed, res.failed, res.skipped, res.interrupted) == (6, 6, 0, 0, False)
    rows = read_csv(out / "study.csv")
    assert [r["run"] for r in rows] == [s.name for s in study.runs]
    assert list(rows[0])[:4] == ["run", "team_size", "payload.mass", "payload.disturbance.1"]
    for row, spec in zip(rows, study.runs):
        folder = out / row["folder"]
        assert folder == run_folder(out, spec) and is_complete(out, spec)
        s = json.loads((folder / "summary.json").read_text())
        scn = load_scenario(folder / "scenario.toml")
        assert row["status"] == "completed" == s["status"] and row["reason"] == ""
        assert int(row["team_size"]) == len(scn["agents"]) == spec.params["team_size"]
        assert float(row["payload.mass"]) == scn["payload"]["mass"]
        assert float(row["payload.disturbance.1"]) == scn["payload"]["disturbance"][1]
        assert float(row["M_hat_final"]) == s["payload"]["M"]["final"]
        assert float(row["M_rel_error"]) == s["payload"]["M"]["rel_error"]
        assert float(row["vel_err_final"]) == max(v["final"] for v in s["velocity_error"].values())
        assert float(row["wall_time_s"]) == s["wall_time_s"] and float(row["t_final"]) == 1.5 == s["t_final"]
        assert float(row["cl_on_at"]) == s["cl_on_at"]
        assert s["controller"] == "fmu" and (folder / "fmu.json").is_file()
    assert (out / "study_convergence.png").stat().st_size > 10_000
    assert (out / "study_heatmap.png").stat().st_size > 10_000
    assert not list((out / "runs").glob(".*"))


@pytest.mark.xdist_group("local_six")  # one worker makes the LocalCluster study once
@pytest.mark.slow  # the LocalCluster study (local_six)
def test_a_finished_study_folder_is_not_overwritten_without_resume(local_six, capsys):
    _, out, _ = local_six
    assert coopcl_main(["sweep", str(out / "study.toml"), "--out", str(out)]) == 2
    assert "already holds a study; continue it with --resume" in capsys.readouterr().err


@pytest.mark.xdist_group("local_six")  # one worker makes the LocalCluster study once
@pytest.mark.slow  # the LocalCluster study (local_six)
def test_the_study_folder_re_runs_from_anywhere(local_six, monkeypatch):
    """study.toml and base.toml in the study folder expand to the same runs, from any folder."""
    study, out, _ = local_six
    monkeypatch.chdir("/")
    again = load_study(out / "study.toml")
    assert again.name == study.name and tomllib.loads((out / "study.toml").read_text())["base"] == "base.toml"
    assert [(r.name, r.params, r.scenario) for r in again.runs] == [(r.name, r.params, r.scenario) for r in study.runs]
    r = coopcl("sweep", out / "study.toml", "--out", out, "--resume", "--no-plot", timeout=240)
    assert r.returncode == 0 and "0 completed, 0 failed, 6 already done" in r.stdout, r.stderr


def test_a_study_with_relative_paths_is_self_contained(tmp_path, monkeypatch):
    """A base scenario given relative to the study file, whose table profile is relative to the
    base: the study folder's copy still names the same runs once the originals are gone."""
    from coopcl.orchestrator.sweep import _write_study_files

    (tmp_path / "src" / "scn").mkdir(parents=True)
    (tmp_path / "src" / "scn" / "vd.csv").write_text("time,x,y,z\n0,0,0,0\n1,1,0.5,0\n")
    base = (ROOT / "orchestrator" / "scenarios" / "paper-example-1.toml").read_text()
    base = base.replace('profile = "exp_ramp"', 'profile = "table"\ntable = "vd.csv"')
    (tmp_path / "src" / "scn" / "base.toml").write_text(base)
    write(tmp_path / "src", 'base = "scn/base.toml"\ndescription = "relative"\n[set]\nduration = 1.0\n'
                                   '[grid]\n"payload.mass" = [1.0, 2.0]\n[random]\nruns = 2\nseed = 4\n'
                                   '"payload.disturbance.0" = {log-uniform = [0.5, 8.0]}\n')
    monkeypatch.chdir(tmp_path / "src")
    study = load_study("study.toml")
    _write_study_files(tmp_path / "folder", study)
    monkeypatch.chdir("/")
    copy = load_study(tmp_path / "folder" / "study.toml")
    assert [(r.name, r.params, r.scenario) for r in copy.runs] == [(r.name, r.params, r.scenario) for r in study.runs]
    assert copy.runs[0].scenario["desired_velocity"]["table"] == str(tmp_path / "src" / "scn" / "vd.csv")
    assert copy.description == "relative" and copy.name == "study"


@pytest.mark.xdist_group("local_six")  # one worker makes the LocalCluster study once
@pytest.mark.slow  # the LocalCluster study (local_six)
def test_resume_refuses_a_folder_of_another_study(local_six, tmp_path, capsys):
    _, out, _ = local_six
    other = write(tmp_path, SIX.replace("duration = 1.5", "duration = 1.0"))
    assert coopcl_main(["sweep", str(other), "--out", str(out), "--resume", "--workers", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "holds another study (its study.toml differs from" in err[0] and "in set" in err[0], err


@pytest.mark.xdist_group("local_six")  # one worker makes the LocalCluster study once
@pytest.mark.slow  # the LocalCluster study (local_six)
def test_resume_keeps_only_intact_run_folders(local_six, tmp_path):
    """What --resume keeps (its own result: completed or diverged) and what it runs again, with why.
    The end-to-end path (a damaged folder run again by a real cluster) is in the SIGINT test."""
    import shutil

    from coopcl.orchestrator.sweep import _settled, run_state, study_rows

    study, local, _ = local_six
    out = tmp_path / "copy"
    shutil.copytree(local, out)
    specs = study.runs
    folder = [run_folder(out, s) for s in specs]
    assert all(_settled(out, s) == (True, "") for s in specs)
    (folder[0] / "summary.json").write_text((folder[0] / "summary.json").read_text()[:50])
    (folder[1] / "log.csv").unlink()
    log = (folder[2] / "log.csv").read_text().splitlines(keepends=True)
    (folder[2] / "log.csv").write_text("".join(log[:-1]))
    s3 = json.loads((folder[3] / "summary.json").read_text())
    (folder[3] / "summary.json").write_text(json.dumps({**s3, "status": "interrupted"}))
    s4 = json.loads((folder[4] / "summary.json").read_text())
    (folder[4] / "summary.json").write_text(json.dumps({**s4, "status": "diverged"}))
    (folder[5] / "scenario.toml").write_text((folder[5] / "scenario.toml").read_text().replace("1.5", "1.25", 1))
    assert [_settled(out, s) for s in specs] == [
        (False, "summary.json is damaged (JSONDecodeError)"), (False, "no log.csv"),
        (False, "log.csv holds 150 whole rows, summary.json says 151"), (False, "interrupted earlier"),
        (True, ""), (False, "its scenario.toml is not this run's")]
    shutil.rmtree(folder[0])
    assert run_state(out, specs[0]) == (None, "not run")
    rows = {r["run"]: r for r in study_rows(study, out)}
    assert rows[specs[1].name]["status"] == "missing" and rows[specs[1].name]["reason"] == "no log.csv"
    assert rows[specs[4].name]["status"] == "failed"


@pytest.mark.xdist_group("local_six")  # one worker makes the LocalCluster study once
@pytest.mark.slow  # the LocalCluster study (local_six)
def test_a_study_run_equals_the_same_run_in_this_process(local_six, tmp_path):
    study, out, _ = local_six
    spec = study.runs[4]  # N = 3
    run_scenario(spec.scenario, tmp_path)
    assert (tmp_path / "log.csv").read_bytes() == (run_folder(out, spec) / "log.csv").read_bytes()


# ------------------------------------------------------------------ a real dask scheduler
def _kill_group(proc):
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
    try:
        proc.wait(timeout=15)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=15)


@pytest.fixture
def dask_scheduler(tmp_path, fmu_cache):
    """`dask scheduler` and two `dask worker` processes on 127.0.0.1, ports chosen by the OS."""
    procs = []
    logs = tmp_path / "dask-logs"
    logs.mkdir()

    def start(name, *args):
        log = open(logs / f"{name}.log", "w")
        procs.append(subprocess.Popen([str(BIN / "dask"), *map(str, args)], stdout=log, stderr=subprocess.STDOUT,
                                      stdin=subprocess.DEVNULL, cwd=tmp_path, start_new_session=True))
        log.close()

    try:
        sfile = tmp_path / "scheduler.json"
        start("scheduler", "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard", "--scheduler-file", sfile)
        deadline = time.monotonic() + 60
        addr = None
        while addr is None:
            assert time.monotonic() < deadline, "scheduler did not start"
            assert procs[0].poll() is None, (logs / "scheduler.log").read_text()
            try:
                addr = json.loads(sfile.read_text())["address"]
            except (OSError, ValueError, KeyError):
                time.sleep(0.1)
        assert addr.startswith("tcp://127.0.0.1:")
        for i in (1, 2):
            start(f"worker{i}", "worker", addr, "--host", "127.0.0.1", "--nthreads", "1", "--nworkers", "1",
                  "--no-dashboard", "--name", f"w{i}")
        from dask.distributed import Client

        with Client(addr, timeout="30s") as client:
            client.wait_for_workers(2, timeout=60)
            hosts = [w.split("://")[1].split(":")[0] for w in client.scheduler_info()["workers"]]
            assert hosts == ["127.0.0.1", "127.0.0.1"]
        yield addr
    finally:
        for p in reversed(procs):
            _kill_group(p)


@pytest.mark.xdist_group("local_six")  # one worker makes the LocalCluster study once
@pytest.mark.slow  # a Dask scheduler and workers in subprocesses, and local_six
def test_scheduler_results_equal_local_bit_for_bit(local_six, dask_scheduler, tmp_path):
    study, local, _ = local_six
    out = tmp_path / "remote"
    r = coopcl("sweep", local / "study.toml", "--out", out, "--scheduler", dask_scheduler, "--no-plot", timeout=240)
    assert r.returncode == 0, r.stderr
    assert "6 runs: 6 completed, 0 failed" in r.stdout
    for spec in study.runs:
        for f in ("log.csv", "scenario.toml"):
            assert (run_folder(out, spec) / f).read_bytes() == (run_folder(local, spec) / f).read_bytes(), (spec.name, f)
        a = json.loads((run_folder(local, spec) / "summary.json").read_text())
        b = json.loads((run_folder(out, spec) / "summary.json").read_text())
        for s in (a, b):
            for k in ("wall_time_s", "real_time_factor"):
                s.pop(k)
        assert a == b
    la, lb = read_csv(local / "study.csv"), read_csv(out / "study.csv")
    for row in la + lb:
        row.pop("wall_time_s")
    assert la == lb


def test_unreachable_scheduler_is_one_clear_line(tmp_path, capsys):
    import socket

    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    path = write(tmp_path, 'base = "paper-example-1"\n[set]\nduration = 1.0\n')
    import dask

    with dask.config.set({"distributed.comm.timeouts.connect": "2s"}):
        rc = coopcl_main(["sweep", str(path), "--out", str(tmp_path / "o"), "--scheduler",
                          f"tcp://127.0.0.1:{port}", "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "--scheduler tcp://127.0.0.1:" in err[0] and "cannot connect" in err[0], err
    assert not (tmp_path / "o").exists()  # nothing that would block the next try


# ------------------------------------------------------------------ SIGINT, --resume, failures
TEN = """base = "paper-example-1"
[set]
duration = 2.0
[grid]
"payload.mass" = [1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0, 4.5, 5.0, 5.5]
"""


@pytest.mark.slow  # two coopcl sweep processes on a LocalCluster
def test_sigint_then_resume_loses_nothing_and_repeats_nothing(tmp_path):
    path = write(tmp_path, TEN)
    out = tmp_path / "out"
    study = load_study(path)
    # A foreground process gets SIGINT from Ctrl-C; a background one would have it ignored.
    proc = subprocess.Popen([str(BIN / "coopcl"), "sweep", str(path), "--out", str(out), "--workers", "2"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL), start_new_session=True)
    try:
        deadline = time.monotonic() + 180
        while len(glob.glob(str(out / "runs" / "*" / "summary.json"))) < 2:
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
            time.sleep(0.02)
        os.killpg(proc.pid, signal.SIGINT)  # as Ctrl-C on a terminal: the whole process group
        _, err = proc.communicate(timeout=60)
    finally:
        _kill_group(proc)
    assert proc.returncode == 130, err
    assert "interrupted" in err and "--resume" in err and "Traceback" not in err
    done = [s for s in study.runs if is_complete(out, s)]
    assert 2 <= len(done) < len(study.runs), "the study finished before the interrupt took effect"
    before = {s.name: (run_folder(out, s) / "summary.json").read_bytes() for s in done}
    rows = read_csv(out / "study.csv")
    assert sum(r["status"] == "completed" for r in rows) == len(done) and len(rows) == len(study.runs)

    # A damaged run folder (its summary.json cut short) is not complete: --resume runs it again.
    damaged = done[0]
    log_before = (run_folder(out, damaged) / "log.csv").read_bytes()
    summary = run_folder(out, damaged) / "summary.json"
    summary.write_text(summary.read_text()[:100])
    before.pop(damaged.name)
    rows = read_csv(out / "study.csv")

    r = coopcl("sweep", path, "--out", out, "--workers", "2", "--resume", timeout=240)
    assert r.returncode == 0, r.stderr
    assert f"{len(study.runs) - len(done) + 1} completed, 0 failed, {len(done) - 1} already done" in r.stdout
    assert f"{damaged.name} runs again (summary.json is damaged (JSONDecodeError))" in r.stderr
    ran = [line for line in r.stderr.splitlines() if line.startswith("[")]
    assert len(ran) == len(study.runs) - len(done) + 1  # none done twice
    for name, data in before.items():
        assert (out / "runs" / name / "summary.json").read_bytes() == data, name  # untouched, not re-run
    assert (run_folder(out, damaged) / "log.csv").read_bytes() == log_before
    rows = read_csv(out / "study.csv")
    assert [r["run"] for r in rows] == [s.name for s in study.runs]  # none lost
    assert all(r["status"] == "completed" for r in rows)
    assert all(is_complete(out, s) for s in study.runs)
    assert sorted(p.name for p in (out / "runs").iterdir()) == sorted(s.name for s in study.runs)


@pytest.mark.slow  # two coopcl sweep processes on a LocalCluster
def test_a_diverging_run_is_marked_failed_and_the_others_finish(tmp_path):
    # K = 1e6 with h = 1 ms: K h / m >> 2, the explicit velocity loop blows up within a few steps.
    path = write(tmp_path, 'base = "paper-example-1"\n[set]\nduration = 1.0\n[grid]\n'
                           '"controller.K" = [150.0, 1e6, 120.0]\n')
    out = tmp_path / "out"
    r = coopcl("sweep", path, "--out", out, "--workers", "2", timeout=240)
    assert r.returncode == 3, r.stderr
    assert "1 of 3 runs failed" in r.stderr and "Traceback" not in r.stderr
    rows = read_csv(out / "study.csv")
    assert [r["status"] for r in rows] == ["completed", "failed", "completed"]
    assert rows[1]["reason"].startswith("diverged: "), rows[1]
    s = json.loads((out / rows[1]["folder"] / "summary.json").read_text())
    assert s["status"] == "diverged" and s["message"] in rows[1]["reason"]
    assert rows[0]["reason"] == rows[2]["reason"] == ""
    # Resumed, nothing is left to run (a diverged run diverges again): still exit 3, never a green light.
    csv_before = (out / "study.csv").read_bytes()
    r = coopcl("sweep", path, "--out", out, "--resume", timeout=240)
    assert r.returncode == 3, r.stderr
    assert "0 completed, 0 failed, 3 already done" in r.stdout and "1 of 3 runs failed" in r.stderr
    assert (out / "study.csv").read_bytes() == csv_before


@pytest.mark.slow  # about 3 s: a LocalCluster and a few 2-s runs
@pytest.mark.parametrize("group", [True], ids=["kill-group"])
def test_sigterm_stops_a_study_as_ctrl_c_does(tmp_path, group):
    """SIGTERM to the whole process group, as a batch system sends at its time limit: finished runs
    kept, a partial study.csv, exit 130 and one line saying so. (group=False, `kill PID` on the
    client alone, passes too: the client's handling is the same; left out for time.)"""
    path = write(tmp_path, TEN)
    out = tmp_path / "out"
    study = load_study(path)
    proc = subprocess.Popen([str(BIN / "coopcl"), "sweep", str(path), "--out", str(out), "--workers", "2", "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, start_new_session=True)
    try:
        deadline = time.monotonic() + 180
        while len(glob.glob(str(out / "runs" / "*" / "summary.json"))) < 1:
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
            time.sleep(0.02)
        if group:
            os.killpg(proc.pid, signal.SIGTERM)
        else:
            proc.send_signal(signal.SIGTERM)
        out_text, err = proc.communicate(timeout=60)
    finally:
        _kill_group(proc)
    assert proc.returncode == 130, err
    lines = [line for line in err.strip().splitlines() if line]
    assert len(lines) == 1 and lines[0].startswith(f"coopcl: {study.name}: interrupted by SIGTERM: "), err
    assert "--resume" in lines[0] and out_text == ""
    done = [s for s in study.runs if is_complete(out, s)]
    assert 1 <= len(done) < len(study.runs)
    rows = read_csv(out / "study.csv")
    assert [r["run"] for r in rows] == [s.name for s in study.runs]
    assert {r["run"] for r in rows if r["status"] == "completed"} == {s.name for s in done}
    assert all(r["status"] in ("completed", "missing") for r in rows)
    assert not list((out / "runs").glob(".*")) and not (out / ".coopcl.lock").exists()
