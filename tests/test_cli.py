"""The CLI end to end: short runs, bad input, determinism, CSV comparison."""
import json
import subprocess
import sys

import pytest

from conftest import ROOT


def coopcl(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "coopcl.orchestrator.cli", *map(str, args)], capture_output=True,
                          text=True, cwd=cwd or ROOT)


def short_scenario(tmp_path, duration=1.5, **extra):
    from coopcl.orchestrator.scenario import dumps_toml, load_scenario

    scn = load_scenario("paper-example-1", duration=duration, **extra)
    path = tmp_path / "short.toml"
    path.write_text(dumps_toml(scn))
    return path


def test_run_writes_a_complete_run_folder(tmp_path):
    out = tmp_path / "run"
    r = coopcl("run", short_scenario(tmp_path), "--out", out, "--plot")
    assert r.returncode == 0, r.stderr
    for f in ("log.csv", "summary.json", "scenario.toml", "fmu.json", "velocity.png", "drag_error.png",
              "payload_error.png", "contact_force_error.png", "lambda_min.png"):
        assert (out / f).is_file(), f
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "completed" and s["rows"] == 151 and s["controller"] == "fmu"
    header = (out / "log.csv").read_text().splitlines()[0].split(",")
    assert header[0] == "time" and "agent[2].F.z" in header and "payload.pos.z" in header
    fmu = json.loads((out / "fmu.json").read_text())
    assert len(fmu["sha256"]) == 64 and fmu["parameters"]["k_agent"] == 0.0033
    assert not list(out.glob("*.part"))
    from coopcl.orchestrator.runfolder import FIGURE_FILES, RUN_FILES

    # the files the next run into this folder removes: everything this one wrote
    assert {p.name for p in out.iterdir()} <= set(RUN_FILES) | set(FIGURE_FILES)


def test_same_scenario_gives_byte_identical_log(tmp_path):
    scn = short_scenario(tmp_path, duration=1.2)
    for d in ("a", "b"):
        assert coopcl("run", scn, "--out", tmp_path / d, "--quiet").returncode == 0
    assert (tmp_path / "a" / "log.csv").read_bytes() == (tmp_path / "b" / "log.csv").read_bytes()


VALID = """name = "x"
duration = 1.0
[payload]
mass = 1.0
[contact]
stiffness = 1e4
[desired_velocity]
profile = "exp_ramp"
[[agents]]
mass = 0.75
attach = [0.0, 0.1, 0.0]
drag = [0.2, 0.2, 0.2]
"""


def test_valid_base_document_is_valid(tmp_path):
    path = tmp_path / "ok.toml"
    path.write_text(VALID)
    r = coopcl("validate", path)
    assert r.returncode == 0, r.stderr


@pytest.mark.parametrize("text,expect", [
    ('bogus = 1\n' + VALID, "bogus: unknown key"),
    ('step = -0.001\n' + VALID, "step: must be > 0"),
    ('log_interval = 0.0015\n' + VALID, "log_interval: 0.0015 is not a whole multiple of step"),
    (VALID.replace("mass = 1.0", "mass = 1"), None),
    (VALID.replace('profile = "exp_ramp"', 'profile = "table"'), "desired_velocity.table: required"),
    (VALID.replace('profile = "exp_ramp"', 'profile = "table"\ntable = "nope.csv"'), "desired_velocity.table: "),
    (VALID.replace('profile = "exp_ramp"', 'profile = "exp_ramp"\ndither_amplitude = 0.1\ndither_duration = 0.3'),
     "dither_duration: must hold a whole number of periods"),
    (VALID.replace('profile = "exp_ramp"', 'profile = "sawtooth"'), "desired_velocity.profile: must be one of"),
    ('name = "x"\n[payload]\nmass = 0.0\n', "payload.mass: must be > 0"),
    ('name = "x"\n[payload]\nmass = nan\n', "payload.mass: must be finite"),
    ('name = "x"\n[payload]\nmass = 1.0\n[contact]\nstiffness = 1e4\n[desired_velocity]\nprofile = "exp_ramp"\n'
     '[[agents]]\nmass = 0.75\nattach = [0.0, 0.1]\ndrag = [0.2, 0.2, 0.2]\n', "agents[1].attach: must be a list of 3"),
    ('name = "x"\n[payload]\nmass = 1.0\n[contact]\nstiffness = 1e4\n[desired_velocity]\nprofile = "exp_ramp"\n',
     "agents: missing"),
    ('this is not toml', "not valid TOML"),
])
def test_bad_scenario_is_one_clear_line(tmp_path, forked_cli, text, expect):
    """Each in a child forked from one process that imported the command line (conftest's forked_cli); the
    last in a fresh interpreter too, with the same answer."""
    path = tmp_path / "bad.toml"
    path.write_text(text)
    if expect is None:  # an integer where a float is expected is fine
        assert forked_cli(tmp_path, "validate", path).returncode == 0
        return
    r = forked_cli(tmp_path, "run", path, "--out", tmp_path / "out")
    if text == "this is not toml":
        fresh = coopcl("run", path, "--out", tmp_path / "out")
        assert (fresh.returncode, fresh.stdout, fresh.stderr) == (r.returncode, r.stdout, r.stderr)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr
    assert str(path) in lines[0] and expect in lines[0], lines[0]
    assert not (tmp_path / "out" / "summary.json").exists()


def test_missing_file_is_a_clear_error(tmp_path):
    r = coopcl("run", tmp_path / "nope.toml")
    assert r.returncode == 2 and "no such file" in r.stderr and "Traceback" not in r.stderr


def test_compare_passes_itself_and_fails_perturbed(tmp_path):
    out = tmp_path / "run"
    assert coopcl("run", short_scenario(tmp_path), "--out", out, "--quiet").returncode == 0
    log = out / "log.csv"
    assert coopcl("compare", log, log).returncode == 0
    lines = log.read_text().splitlines()
    header = lines[0].split(",")
    j = header.index("payload.M_hat")
    rows = [l.split(",") for l in lines[1:]]
    rows[-1][j] = repr(float(rows[-1][j]) * (1 + 1e-3))
    bad = tmp_path / "perturbed.csv"
    bad.write_text("\n".join([lines[0]] + [",".join(r) for r in rows]) + "\n")
    r = coopcl("compare", log, bad)
    assert r.returncode == 1 and "payload.M_hat" in r.stdout and "1 failed" in r.stdout
    missing = tmp_path / "missing.csv"
    keep = [i for i, h in enumerate(header) if h != "agent[1].F.x"]
    missing.write_text("\n".join(",".join(l.split(",")[i] for i in keep) for l in lines) + "\n")
    r = coopcl("compare", log, missing)
    assert r.returncode == 1 and "agent[1].F.x: missing" in r.stdout


@pytest.mark.parametrize("name", __import__("coopcl.orchestrator.scenario", fromlist=["x"]).builtin_names())
def test_resolved_scenarios_round_trip(name, tmp_path):
    """scenario.toml in a run folder must load back to the same resolved scenario."""
    from coopcl.orchestrator.scenario import dumps_toml, load_scenario

    scn = load_scenario(name)
    path = tmp_path / "s.toml"
    path.write_text(dumps_toml(scn))
    again = load_scenario(path)
    assert again == scn


def test_scenario_controller_defaults_are_the_cores():
    """A scenario that sets no [controller] key runs the core's own defaults (one place)."""
    from coopcl.controller_fmu.core import ControllerConfig
    from coopcl.orchestrator.master import controller_config
    from coopcl.orchestrator.scenario import resolve

    doc = {"name": "x", "payload": {"mass": 1.0}, "contact": {"stiffness": 1e4},
           "desired_velocity": {"profile": "exp_ramp"},
           "agents": [{"mass": 0.75, "attach": [0.0, 0.1, 0.0], "drag": [0.2, 0.2, 0.2]}]}
    cfg = controller_config(resolve(doc))
    assert cfg.as_dict() == {**ControllerConfig(n_agents=1).as_dict(), "agent_mass": [0.75], "K": 150.0,
                             "C_hat0": [0.0, 0.0, 0.0]}


def test_compare_signals_take_the_wirings_globs_too(tmp_path):
    """agent[*].vel.* selects as controller.unconnected's globs do (brackets literal); fnmatch's classes still work."""
    from coopcl.orchestrator.compare import compare_logs

    header = "time,agent[1].vel.x,agent[2].vel.x,agent[1].F.x,agent1.x"
    for name, row in (("a.csv", "0,1,2,3,4"), ("b.csv", "0,1,2,3,5")):
        (tmp_path / name).write_text(f"{header}\n{row}\n")
    assert compare_logs(tmp_path / "a.csv", tmp_path / "b.csv", signals="agent[*].vel.*").signals == [
        "agent[1].vel.x", "agent[2].vel.x"]
    assert compare_logs(tmp_path / "a.csv", tmp_path / "b.csv", signals="agent[1].*").signals == [
        "agent[1].vel.x", "agent[1].F.x", "agent1.x"]  # agent1.x: fnmatch's [1] class
    assert not compare_logs(tmp_path / "a.csv", tmp_path / "b.csv", signals="agent[[]1].*,agent?.x").ok
