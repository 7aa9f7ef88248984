"""The master's loop in C (orchestrator/cloop.c) against its readable form, the simulator's Python loop: the
same bytes of log.csv on every built-in scenario, the same reasons where a run stops, the same sums where a
check's overflow decides, the same noise draws; and the Python loop wherever the C loop cannot run, saying why."""
from __future__ import annotations

import json
import sys

import numpy as np
import pytest

from conftest import builtin_scenarios
from coopcl.orchestrator.master import run_scenario
from coopcl.orchestrator.scenario import load_scenario


def _run(scn, out, loop: str, monkeypatch, **options):
    monkeypatch.setenv("COOPCL_LOOP", loop)
    res = run_scenario(scn, out, **options)
    monkeypatch.delenv("COOPCL_LOOP")
    return res


def _same_runs(a, b, pa, pb) -> None:
    assert (pa / "log.csv").read_bytes() == (pb / "log.csv").read_bytes()
    assert (a.status, a.message, a.summary["steps"], a.summary["stopped_at"]) == \
           (b.status, b.message, b.summary["steps"], b.summary["stopped_at"])
    drop = ("wall_time_s", "real_time_factor", "loop")
    assert {k: v for k, v in a.summary.items() if k not in drop} == {k: v for k, v in b.summary.items() if k not in drop}


# fast: point, quadrotor, tether, sensor noise, a controller through its FMU (the events: the FMU test below);
# every other scenario in the slow tier
@pytest.mark.parametrize("name", builtin_scenarios(("paper-example-1", "quadrotor-example-1", "tethered-payload",
                                                    "noisy-sensors", "baseline-no-estimation")))
def test_every_builtin_short_run_is_the_same_bytes_in_both_loops(short_runs_every_step, tmp_path, monkeypatch, name):
    """The session's short run of each built-in scenario (every step logged) came from the C loop; the Python
    loop writes the same log, byte for byte, and the same summary."""
    scn, log = short_runs_every_step(name)
    c_summary = json.loads((log.parent / "summary.json").read_text())
    assert c_summary["loop"]["path"] == "C", c_summary["loop"]
    mode = "inprocess" if scn.controller.model == "cl" else "fmu"
    res = _run(scn, tmp_path, "python", monkeypatch, controller=mode, log_every_step=True)
    assert res.summary["loop"] == {"path": "python", "why": "COOPCL_LOOP=python"}
    assert (tmp_path / "log.csv").read_bytes() == log.read_bytes()
    drop = ("wall_time_s", "real_time_factor", "loop")
    assert {k: v for k, v in res.summary.items() if k not in drop} == \
           {k: v for k, v in c_summary.items() if k not in drop}


@pytest.mark.parametrize("name, changes, fmi", [
    ("paper-example-1", {}, 2),
    ("paper-example-1", {}, 3),
    ("quadrotor-example-1", {}, 2),
    ("noisy-sensors", {}, 2),
    ("actuator-saturation", {}, 2),
    ("wind-gust", {"wind.start": 0.2, "wind.duration": 0.2}, 2),
    ("payload-pickup", {"payload_change.time": 0.25}, 2),
])
def test_the_fmu_runs_the_same_bytes_in_both_loops(tmp_path, monkeypatch, name, changes, fmi):
    """Through the native FMU's own fmi2/fmi3 functions (the C loop calls them by address), with every event."""
    from coopcl.controller_fmu.build import cached_fmu

    scn = load_scenario(name).replace(duration=0.5, **changes)
    fmu = cached_fmu(len(scn.agents), fmi_version=fmi)
    a = _run(scn, tmp_path / "c", "c", monkeypatch, fmu_path=fmu)
    b = _run(scn, tmp_path / "py", "python", monkeypatch, fmu_path=fmu)
    assert a.summary["loop"]["path"] == "C" and a.summary["loop"]["why"].startswith(f"C loop (fmi{fmi} controller")
    assert b.summary["loop"]["path"] == "python"
    _same_runs(a, b, tmp_path / "c", tmp_path / "py")


@pytest.mark.parametrize("name, changes, why", [
    ("paper-example-1", {"watchdog.max_speed": 1.0}, "speed of the"),
    ("paper-example-1", {"watchdog.max_deflection": 2e-4, "log_interval": 0.05}, "contact deflection of agent"),
    ("tethered-payload", {"watchdog.max_deflection": 2e-4}, "tether of agent"),
])
@pytest.mark.parametrize("mode", ["inprocess", "fmu"])
def test_a_run_stops_at_the_same_step_for_the_same_reason(tmp_path, monkeypatch, name, changes, why, mode):
    """The watchdog fires in C at the step it fires in Python; Python words the reason in both."""
    scn = load_scenario(name).replace(duration=1.0, **changes)
    a = _run(scn, tmp_path / "c", "c", monkeypatch, controller=mode)
    b = _run(scn, tmp_path / "py", "python", monkeypatch, controller=mode)
    assert a.summary["loop"]["path"] == "C"
    assert a.status == "diverged" and why in a.message, a.message
    _same_runs(a, b, tmp_path / "c", tmp_path / "py")


def test_the_python_loop_runs_where_the_c_loop_cannot_and_says_why(tmp_path, monkeypatch):
    scn = load_scenario("paper-example-1").replace(duration=0.05)
    res = run_scenario(scn, tmp_path / "python", controller="python")
    assert res.summary["loop"] == {"path": "python", "why": "the controller (python) steps in Python"}
    monkeypatch.setenv("COOPCL_PLANT", "reference")
    from coopcl.plant import core

    core.load.cache_clear()
    try:
        res = run_scenario(scn, tmp_path / "reference")
    finally:
        monkeypatch.delenv("COOPCL_PLANT")
        core.load.cache_clear()
    assert res.summary["loop"] == {"path": "python", "why": "the plant runs its numpy reference"}

    class View:
        def show(self, row):
            pass

    res = run_scenario(scn, tmp_path / "view", view=View())
    assert res.summary["loop"] == {"path": "python", "why": "a live view is shown every row from Python"}


def test_the_checks_sums_are_numpy_s_and_python_s():
    """Where a check's sum overflows decides whether it fires: cloop.c adds as np.add.reduce (pairwise, on
    the array and on the (N + 1, 3) positions), CPython's sum() and np.linalg.norm(axis=1) do, bit for bit."""
    from coopcl.orchestrator.cloop import load

    (lib, _, _, _), why = load()
    assert lib is not None, why
    rng = np.random.default_rng(7)
    big = 1.7e308
    for _ in range(3000):
        n = int(rng.integers(1, 300))
        a = rng.choice([big, -big, 1.0, -1.0, 0.0, -0.0, 1e-300, 3e307], size=n) * rng.uniform(0.9, 1.0, n)
        with np.errstate(all="ignore"):
            want = [np.add.reduce(a), sum(a.tolist())]
            if n % 3 == 0:
                want.append(a.reshape(-1, 3).copy().sum())
        got = [lib.cloop_numpy_sum(a.ctypes.data, n), lib.cloop_python_sum(a.ctypes.data, n,
                                                                         int(sys.version_info >= (3, 12)))]
        if n % 3 == 0:
            got.append(got[0])
        assert np.array(got).tobytes() == np.array(want).tobytes(), (a, got, want)
    F = rng.choice([big, 1e154, 1.3e154, -1e154, 1.0, 3.0, -0.0], size=(3000, 3)) * rng.uniform(0.5, 1.0, (3000, 3))
    out = np.empty(3000)
    lib.cloop_row_norms(F.ctypes.data, 3000, out.ctypes.data)
    with np.errstate(all="ignore"):
        assert out.tobytes() == np.linalg.norm(F, axis=1).tobytes()


def test_one_call_draws_the_noise_of_one_call_per_step():
    """The C loop's noise: one Generator.normal call per chunk on the tiled sigmas gives the draws SensorNoise
    makes with one call per group and step (the same generator, the same order, the same values)."""
    sig = [0.01] * 6 + [0.05] * 9 + [0.5] * 6
    groups = [(6, 0.01), (9, 0.05), (6, 0.5)]
    a, b = np.random.default_rng(3), np.random.default_rng(3)
    per_step = np.concatenate([a.normal(0.0, s, m) for _ in range(500) for m, s in groups])
    one = b.normal(0.0, np.tile(np.array(sig), 500))
    assert per_step.tobytes() == one.tobytes()
    assert a.normal() == b.normal()


@pytest.mark.parametrize("changes", [
    {"desired_velocity.profile": "constant"},
    {},  # exp_ramp
    {"desired_velocity.profile": "paper_piecewise"},
    {"desired_velocity.profile": "paper_piecewise", "desired_velocity.ramp_time_constant": 1.0},
    {"desired_velocity.dither_amplitude": 0.2, "desired_velocity.dither_frequency": 0.5,
     "desired_velocity.dither_duration": 2.0},
    {"desired_velocity.profile": "exp_steps", "desired_velocity.time_constant": 0.7,
     "desired_velocity.steps": [[0.0, [1.0, 0.5, 0.0]], [3.0, [-2.0, 1.0, 0.25]], [7.5, [0.0, 0.0, 0.0]]]},
])
def test_the_c_reference_is_the_profile_s_bits(changes):
    """cloop.c's v^d and v^d' against orchestrator/profiles.py at every step of 20 s (corners included)."""
    import ctypes

    from coopcl.orchestrator.blocks import Reference
    from coopcl.orchestrator.cloop import c_profile, load

    (lib, _, _, profile_t), why = load()
    assert lib is not None, why
    spec = load_scenario("paper-example-1").replace(**changes)["desired_velocity"]
    ref, pr = Reference(spec), c_profile(profile_t, spec)
    out = np.empty(6)
    for k in range(0, 20001):
        t = k * 0.001
        lib.cloop_reference(ctypes.byref(pr), t, out.ctypes.data)
        assert out.tobytes() == np.array([*ref.v_d(t), *ref.v_d_dot(t)]).tobytes(), (t, out)
