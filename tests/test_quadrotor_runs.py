"""Whole runs with the quadrotor plant: acceptance, equivalence with the point model, saturation."""
import json
import subprocess
import sys
import warnings

import numpy as np
import pytest

from conftest import ROOT
from coopcl.orchestrator.master import SaturationWarning, run_scenario
from coopcl.orchestrator.scenario import dumps_toml, load_scenario

# the module's tests on one pytest-xdist worker (--dist loadgroup): its fixture (quad_run) made once
pytestmark = pytest.mark.xdist_group("test_quadrotor_runs")


def quad_scenario(**top):
    return load_scenario("quadrotor-example-1", **top)


def velocities(log_path) -> np.ndarray:
    """(rows, N + 1, 3) logged velocities of the agents and the payload."""
    with open(log_path) as fh:
        header = fh.readline().strip().split(",")
    data = np.loadtxt(log_path, delimiter=",", skiprows=1, ndmin=2)
    names = [h[:-2] for h in header if h.endswith(".vel.x")]
    cols = [[header.index(f"{b}.{c}") for c in "xyz"] for b in names]
    return data[:, np.array(cols)]


# ------------------------------------------------------------------ acceptance
@pytest.fixture(scope="module")
def quad_run(tmp_path_factory, fmu2):
    out = tmp_path_factory.mktemp("quad1")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = run_scenario(load_scenario("quadrotor-example-1"), out, fmu_path=fmu2)
    return out, res, caught


def test_quadrotor_example_1_converges(quad_run):
    out, res, _ = quad_run
    s = res.summary
    assert s["status"] == "completed" and s["t_final"] == 20.0
    for who, v in s["velocity_error"].items():
        assert v["final"] < 5e-2, (who, v)
    assert abs(s["payload"]["M"]["rel_error"]) < 0.03
    for c in "xy":
        assert abs(s["payload"][f"F_d.{c}"]["rel_error"]) < 0.03
    for key, d in s["drag"].items():
        if not key.endswith(".z"):
            assert abs(d["rel_error"]) < 0.05, (key, d)


def test_quadrotor_example_1_estimates_within_1_percent_far_above_the_ground(quad_run):
    """Every drag estimate on every axis, M_hat_c and F_hat_d within 1 % at 20 s; the summary has the lowest
    altitudes, and no body comes near the ground (the team's sink of the first second stays under 0.6 m)."""
    s = quad_run[1].summary
    for key, d in s["drag"].items():
        assert abs(d["rel_error"]) < 0.01, (key, d)
    assert abs(s["payload"]["M"]["rel_error"]) < 0.01
    for c in "xy":
        assert abs(s["payload"][f"F_d.{c}"]["rel_error"]) < 0.01
    a = s["altitude"]
    assert not a["reached_ground"] and a["lowest_body_altitude"] > 1.0 and 0 < a["payload_drop"] < 0.6, a
    assert 0 < s["saturation"]["agent[1]"]["fraction_of_time"] < 0.01


def test_quadrotor_run_logs_and_plots_its_extras(quad_run):
    from coopcl.orchestrator.plots import plot_run

    out, res, caught = quad_run
    header = (out / "log.csv").read_text().split("\n", 1)[0].split(",")
    assert header.index("agent[1].roll") > header.index("agent[2].z.z")
    assert {"agent[2].omega[4]", "agent[1].thrust", "agent[1].saturated"} <= set(header)
    s = json.loads((out / "summary.json").read_text())
    # The step of v_d'(0) asks for a tilt faster than the rotors' torque allows, for a few ms: reported.
    sat = s["saturation"]
    assert sat["any"] and 0 < sat["agent[1]"]["fraction_of_time"] < 0.01 and sat["agent[1]"]["first_time"] < 0.1
    assert any(issubclass(w.category, SaturationWarning) for w in caught)
    paths = plot_run(out)
    assert out / "attitude_rotors.png" in paths


# ------------------------------------------------------------------ equivalence with the point model
def _faster(scn, alpha: float):
    """The same vehicle with an attitude loop alpha times faster: wn * alpha, tau_m / alpha, and
    J / alpha^2, so that the torques, hence the rotor-speed margins, stay those of alpha = 1."""
    q = scn.quadrotor
    return scn.replace(**{"quadrotor.attitude_frequency": [w * alpha for w in q.attitude_frequency],
                          "quadrotor.motor_time_constant": q.motor_time_constant / alpha,
                          "quadrotor.inertia": [j / alpha ** 2 for j in q.inertia]})


def test_quadrotor_approaches_the_point_model_as_its_attitude_loop_gets_faster(tmp_path):
    duration = 3.0  # the ramp, the CL switch-on at 1 s and the convergence of every estimate but C^z
    # K = 6: a velocity loop (K / (m_i + M_c / N) = 4 rad/s) well below the attitude loop's 50 rad/s, so that
    # the attitude loop's lag is the first-order difference this test measures (the scenario's K = 15 puts
    # the two loops within a factor of 5, where the rotors' saturation in the first steps dominates instead).
    slow = {"controller.K": 6.0}
    point = quad_scenario(**{"duration": duration, "plant.vehicle": "point", **slow})
    run_scenario(point, tmp_path / "point", controller="inprocess")
    v_point = velocities(tmp_path / "point" / "log.csv")
    rms = []
    for alpha in (1.0, 2.0, 4.0):
        scn = _faster(quad_scenario(duration=duration, **slow), alpha)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", SaturationWarning)
            res = run_scenario(scn, tmp_path / f"quad{alpha:g}", controller="inprocess")
        assert res.status == "completed"
        d = np.linalg.norm(velocities(tmp_path / f"quad{alpha:g}" / "log.csv") - v_point, axis=2).max(axis=1)
        rms.append(float(np.sqrt(np.mean(d ** 2))))
    # RMS over [0, 3] s of max over agents and payload of |v_quad - v_point|. Measured: 0.0291, 0.0142,
    # 0.0071 m/s: the difference halves each time the attitude loop gets twice as fast (first order).
    ratios = [rms[1] / rms[0], rms[2] / rms[1]]
    assert all(r < 0.6 for r in ratios), (rms, ratios)
    assert rms[2] < 0.01


# ------------------------------------------------------------------ saturation is never silent
def test_saturation_is_reported_in_summary_and_warning(tmp_path):
    scn = quad_scenario(duration=1.0).replace(**{
        "payload.mass": 6.0,  # each vehicle must carry 0.75 + 3 kg: 36.8 N > 4 k_f omega_max^2 = 32.4 N
        "controller.M_hat0": 6.0})  # and the controller asks for it from the start
    with pytest.warns(SaturationWarning, match="rotor saturation"):
        res = run_scenario(scn, tmp_path / "heavy", controller="inprocess")
    sat = json.loads((tmp_path / "heavy" / "summary.json").read_text())["saturation"]
    assert res.status == "completed" and sat["any"]
    for i in (1, 2):
        assert sat[f"agent[{i}]"]["fraction_of_time"] > 0.5 and sat[f"agent[{i}]"]["first_time"] < 0.5
    header = (tmp_path / "heavy" / "log.csv").read_text().split("\n", 1)[0].split(",")
    data = np.loadtxt(tmp_path / "heavy" / "log.csv", delimiter=",", skiprows=1)
    assert data[-1, header.index("agent[1].saturated")] == 1.0
    # and on the command line: one warning line on stderr
    path = tmp_path / "heavy.toml"
    path.write_text(dumps_toml(scn.replace(duration=0.3)))
    r = subprocess.run([sys.executable, "-m", "coopcl.orchestrator.cli", "run", str(path), "--out", str(tmp_path / "cli"),
                        "--controller", "inprocess", "--quiet"], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    lines = [l for l in r.stderr.splitlines() if "rotor saturation" in l]
    assert len(lines) == 1 and lines[0].startswith("coopcl: warning: ")


def test_no_saturation_no_warning(tmp_path):
    scn = quad_scenario(duration=1.0).replace(**{
        "desired_velocity.target": [0.0, 0.0, 0.0],  # hover with the payload
        "plant.preload": True,
        "controller.M_hat0": 1.5,
        "payload.disturbance": [0.0, 0.0, 0.0]})  # a held F_d would ask for a step in tilt at t = 0
    with warnings.catch_warnings():
        warnings.simplefilter("error", SaturationWarning)
        res = run_scenario(scn, tmp_path / "hover", controller="inprocess")
    assert res.summary["saturation"]["any"] is False
    assert res.summary["saturation"]["agent[1]"] == {"fraction_of_time": 0.0, "first_time": None, "time_s": 0.0}
    assert res.summary["velocity_error"]["payload"]["final"] < 1e-3


def test_free_payload_run_completes(tmp_path):
    scn = quad_scenario(duration=2.0).replace(**{"payload.rotation": "free"})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SaturationWarning)
        res = run_scenario(scn, tmp_path / "free", controller="inprocess")
    assert res.status == "completed"
    header = (tmp_path / "free" / "log.csv").read_text().split("\n", 1)[0].split(",")
    data = np.loadtxt(tmp_path / "free" / "log.csv", delimiter=",", skiprows=1)
    att = data[:, [header.index(f"payload.{a}") for a in ("roll", "pitch", "yaw")]]
    assert np.all(np.isfinite(att)) and np.abs(att).max() > 0  # it does turn, and stays bounded
    assert np.abs(att).max() < 0.5
