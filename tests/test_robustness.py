"""Bad input, divergence, interruption and faults in the loop."""
import json
import math
import re
import signal
import subprocess
import sys
import time
import tomllib

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import ROOT, scenario_file
from coopcl.orchestrator.master import run_scenario
from coopcl.orchestrator.scenario import ScenarioError, load_scenario, resolve

VALID = """name = "x"
duration = 1.0
step = 0.001
log_interval = 0.01
[payload]
mass = 1.0
disturbance = [1.0, 0.0, 0.0]
[contact]
model = "linear"
stiffness = 1e4
[desired_velocity]
profile = "exp_ramp"
target = [1.0, 0.0, 0.0]
[controller]
tau = 0.1
[[agents]]
mass = 0.75
attach = [0.0, 0.1, 0.0]
drag = [0.2, 0.2, 0.2]
"""


def sub(old, new):
    assert old in VALID, old
    return VALID.replace(old, new, 1)


# (document, the key the message must name, a word of the reason)
BAD = [
    ("bogus = 1\n" + VALID, "bogus", "unknown key"),
    (sub("[payload]\n", "[payload]\ncolour = 1\n"), "payload.colour", "unknown key"),
    (sub("[controller]\n", "[controller]\nKp = 3\n"), "controller.Kp", "unknown key"),
    (sub('name = "x"\n', ""), "name", "missing"),
    (sub("mass = 1.0\n", ""), "payload.mass", "missing"),
    (sub("stiffness = 1e4\n", ""), "contact.stiffness", "missing"),
    (sub('profile = "exp_ramp"\n', ""), "desired_velocity.profile", "missing"),
    (VALID.split("[[agents]]")[0], "agents", "missing"),
    (sub("drag = [0.2, 0.2, 0.2]\n", ""), "agents[1].drag", "missing"),
    (sub("duration = 1.0", 'duration = "long"'), "duration", "must be a number"),
    (sub("duration = 1.0", "duration = true"), "duration", "must be a number"),
    (sub("mass = 1.0", "mass = nan"), "payload.mass", "finite"),
    (sub("mass = 1.0", "mass = inf"), "payload.mass", "finite"),
    (sub("mass = 1.0", "mass = -1.0"), "payload.mass", "> 0"),
    (sub("mass = 0.75", "mass = 0.0"), "agents[1].mass", "> 0"),
    (sub("step = 0.001", "step = 0.0"), "step", "> 0"),
    (sub("stiffness = 1e4", "stiffness = -1e4"), "contact.stiffness", "> 0"),
    (sub("log_interval = 0.01", "log_interval = 0.0015"), "log_interval", "multiple of step"),
    (sub("duration = 1.0", "duration = 1.0005"), "duration", "multiple of step"),
    (sub("attach = [0.0, 0.1, 0.0]", "attach = [0.0, 0.1]"), "agents[1].attach", "3 numbers"),
    (sub("disturbance = [1.0, 0.0, 0.0]", 'disturbance = [1.0, "a", 0.0]'), "payload.disturbance[1]", "number"),
    (sub("drag = [0.2, 0.2, 0.2]", "drag = [0.2, -0.2, 0.2]"), "agents[1].drag[1]", ">= 0"),
    (sub('model = "linear"', 'model = "cubic"'), "contact.model", "must be one of"),
    (sub("dimension", "dimension") if "dimension" in VALID else "dimension = 4\n" + VALID, "dimension", "one of"),
    (sub("[controller]\n", "[controller]\nK = [150.0, 150.0]\n"), "controller.K", "one value per agent"),
    (sub("tau = 0.1", "tau = 0.10005"), "controller.tau", "multiple of step"),
    (sub('profile = "exp_ramp"', 'profile = "table"\ntable = "missing.csv"'), "desired_velocity.table", "no such file"),
    (sub("[payload]\n", "[payload_change]\ntime = 0.5\n[payload]\n"), "payload_change", "both time and mass"),
    (sub("[payload]\n", "[noise]\nvelocity = -0.1\n[payload]\n"), "noise.velocity", ">= 0"),
    (sub("[payload]\n", "[plant]\nvehicle = \"blimp\"\n[payload]\n"), "plant.vehicle", "must be one of"),
    ("name = \n", "", "not valid TOML"),
]


def coopcl(*args):
    return subprocess.run([sys.executable, "-m", "coopcl.orchestrator.cli", *map(str, args)], capture_output=True,
                          text=True, cwd=ROOT)


def test_the_bad_input_table_is_big_enough():
    assert len(BAD) >= 25


@pytest.mark.parametrize("doc,key,reason", BAD, ids=[f"{i:02d}-{b[1] or 'toml'}" for i, b in enumerate(BAD)])
def test_bad_scenario_exit_2_one_line(tmp_path, forked_cli, doc, key, reason):
    """Each in a child forked from one process that imported the command line (conftest's forked_cli); the
    first and the last in a fresh interpreter too, with the same answer."""
    path = tmp_path / "bad.toml"
    path.write_text(doc)
    out = tmp_path / "run"
    if doc in (BAD[0][0], BAD[-1][0]):
        r = coopcl("run", path, "--out", out)
        assert not (out / "summary.json").exists()
        forked = forked_cli(tmp_path, "run", path, "--out", out)
        assert (forked.returncode, forked.stdout, forked.stderr) == (r.returncode, r.stdout, r.stderr)
    else:
        r = forked_cli(tmp_path, "run", path, "--out", out)
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, lines
    msg = lines[0]
    assert str(path) in msg and f"{key}:" in msg and reason in msg, msg
    assert not (out / "summary.json").exists()


def test_missing_and_unreadable_paths(tmp_path):
    r = coopcl("run", tmp_path / "nope.toml")
    assert r.returncode == 2 and "no such file" in r.stderr and "Traceback" not in r.stderr
    r = coopcl("run", tmp_path)
    assert r.returncode == 2 and "is a folder" in r.stderr


_base = tomllib.loads(VALID)
_scalars = st.one_of(st.none(), st.booleans(), st.integers(-10, 10), st.floats(allow_nan=True, allow_infinity=True),
                     st.text(max_size=5))
_values = st.recursive(_scalars, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                         st.dictionaries(st.text(max_size=4), inner, max_size=3)),
                       max_leaves=8)


@pytest.mark.slow  # 300 hypothesis documents
@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.sampled_from(["", "payload", "contact", "desired_velocity", "controller", "agents",
                                           "noise", "watchdog", "wind", "plant"]),
                          st.sampled_from(["mass", "step", "duration", "stiffness", "profile", "target", "tau",
                                           "K", "attach", "drag", "seed", "velocity", "name", "x", "steps",
                                           "max_deflection", "dimension", "log_interval", "vehicle"]),
                          _values), max_size=4))
def test_random_documents_only_ever_raise_scenario_error(edits):
    import copy

    doc = copy.deepcopy(_base)
    for table, key, value in edits:
        if table == "":
            target = doc
        elif table == "agents":
            target = doc["agents"][0]
        else:
            target = doc.setdefault(table, {})
            if not isinstance(target, dict):
                continue
        if value is None:
            target.pop(key, None)
        else:
            target[key] = value
    try:
        out = resolve(doc, "<random>")
    except ScenarioError as exc:
        msg = str(exc)
        assert msg.startswith("<random>: ") and "\n" not in msg
        return
    assert out["duration"] > 0 and math.isfinite(out["step"])


def test_forced_divergence_stops_with_exit_3_and_a_valid_log(tmp_path):
    out = tmp_path / "run"
    r = coopcl("run", scenario_file("forced-divergence"), "--out", out)
    assert r.returncode == 3, r.stderr
    assert "diverged" in r.stderr and "deflection" in r.stderr and "Traceback" not in r.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "diverged" and 0 < s["stopped_at"] < 20.0 and "deflection" in s["message"]
    df = pd.read_csv(out / "log.csv")
    assert len(df) >= 2 and df.notna().all().all()
    assert df["time"].iloc[-1] <= s["stopped_at"]


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_interrupt_keeps_a_valid_partial_log(tmp_path, sig):
    out = tmp_path / "run"
    # paper example 1 made 600 s long, so that the signal surely arrives during the run on a fast machine
    text = (ROOT / "orchestrator" / "scenarios" / "paper-example-1.toml").read_text()
    scn = tmp_path / "long.toml"
    scn.write_text(re.sub(r"(?m)^duration = .*$", "duration = 600.0", text, count=1))
    p = subprocess.Popen([sys.executable, "-m", "coopcl.orchestrator.cli", "run", str(scn), "--out", str(out),
                          "--controller", "inprocess"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)
    deadline = time.monotonic() + 60
    while not list(tmp_path.glob(".run.coopcl-staging-*/log.csv.part")) and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.5)  # a few simulated seconds into the run
    p.send_signal(sig)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 130, err
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "interrupted" and 0 < s["stopped_at"] < 600.0, s["message"]
    text = (out / "log.csv").read_text()
    assert text.endswith("\n")
    df = pd.read_csv(out / "log.csv")
    from coopcl.orchestrator.master import log_columns

    assert df.notna().all().all() and len(df) == s["rows"] and list(df.columns) == log_columns(2)
    assert not (out / "log.csv.part").exists() and not list(tmp_path.glob(".run.coopcl-staging-*"))


def test_noise_of_realistic_size_leaves_a_bounded_bias(tmp_path):
    """sigma = 1 mm, 1 mm/s, 0.05 N per 1-ms sample. The z drag, excited only by the 5 cm/s sink,
    is not identifiable through that noise; every other estimate stays within the stated bound, and
    averaging the payload's samples over 0.1 s takes the payload estimates' bias below 0.2 %."""
    s = run_scenario(load_scenario("noisy-sensors"), tmp_path / "raw").summary
    assert s["status"] == "completed"
    # The payload's regression sees the noise of every sampled force and velocity: M_hat is biased by about
    # -0.9 +- 0.2 % over seeds (docs/decisions.md); payload averaging removes it (below).
    assert abs(s["payload"]["M"]["rel_error"]) < 0.015
    for c in "xy":
        assert abs(s["payload"][f"F_d.{c}"]["rel_error"]) < 0.015
        for i in (1, 2):
            assert abs(s["drag"][f"agent[{i}].{c}"]["rel_error"]) < 0.015
    assert max(v["final"] for v in s["velocity_error"].values()) < 1e-2
    a = run_scenario(load_scenario("noisy-sensors-averaged"), tmp_path / "averaged").summary
    assert a["status"] == "completed"
    assert abs(a["payload"]["M"]["rel_error"]) < 0.002 < abs(s["payload"]["M"]["rel_error"])
    for c in "xy":
        assert abs(a["payload"][f"F_d.{c}"]["rel_error"]) < 0.002


def test_estimates_reconverge_after_a_50_percent_mass_change(tmp_path):
    s = run_scenario(load_scenario("payload-pickup"), tmp_path).summary
    assert s["status"] == "completed"
    assert abs(s["payload"]["M"]["rel_error"]) < 0.01 and s["payload"]["M"]["truth"] == 2.25
    assert s["payload_change"]["reconverge_after_s"] is not None and s["payload_change"]["reconverge_after_s"] < 10
    for c in "xy":
        assert abs(s["payload"][f"F_d.{c}"]["rel_error"]) < 0.01


def test_change_detection_fires_once_on_the_pickup_and_never_without_one(example1):
    from test_estimation import closed_loop

    scn = load_scenario("payload-pickup", duration=14.0)
    for t, plant, ctl, _ in closed_loop(scn, 14.0):
        if t == 10.0:
            plant.set_payload_mass(2.25)
    assert ctl.stack_purges == 1
    for t, plant, ctl, _ in closed_loop(example1, 20.0):
        pass
    assert ctl.stack_purges == 0 and ctl.change_armed


def test_actuator_saturation_is_reported(tmp_path):
    from coopcl.orchestrator.scenario import dumps_toml

    scn = load_scenario("actuator-saturation", duration=2.0)
    path = tmp_path / "sat.toml"
    path.write_text(dumps_toml(scn))
    r = coopcl("run", path, "--out", tmp_path / "run", "--controller", "inprocess")
    assert r.returncode == 0
    assert "warning" in r.stderr and "saturated" in r.stderr and "agent[1]" in r.stderr
    s = json.loads((tmp_path / "run" / "summary.json").read_text())
    sat = s["actuator_saturation"]["agent[1]"]
    assert sat["fraction_of_steps"] > 0 and 0.9 < sat["first_at"] < 1.1  # the CL-on instant


def test_wind_gust_is_rejected_after_it_passes(tmp_path):
    s = run_scenario(load_scenario("wind-gust"), tmp_path).summary
    df = pd.read_csv(tmp_path / "log.csv")
    t = df["time"].to_numpy()
    e = np.linalg.norm(df[[f"agent[1].vel.{c}" for c in "xyz"]].to_numpy()
                       - df[["v_d.x", "v_d.y", "v_d.z"]].to_numpy(), axis=1)
    assert e[(t > 10) & (t < 13)].max() > 1e-3  # the gust is felt ...
    assert s["velocity_error"]["agent[1]"]["final"] < 1e-2  # ... and gone
    assert abs(s["payload"]["M"]["rel_error"]) < 0.01


def test_settling_time_edge_cases():
    from coopcl.orchestrator.summary import settling_time

    t = np.array([0.0, 1.0, 2.0, 3.0])
    assert settling_time(t, np.array([1.0, 0.5, 0.0, 0.0]), 0.1) == 2.0
    assert settling_time(t, np.array([0.0, 0.0, 0.0, 0.0]), 0.1) == 0.0
    assert settling_time(t, np.array([0.0, 0.0, 0.0, 1.0]), 0.1) is None
    assert settling_time(t, np.array([0.0, np.nan, 0.0, 0.0]), 0.1) == 2.0  # NaN is never "inside"
    assert settling_time(t[:0], t[:0], 0.1) is None
