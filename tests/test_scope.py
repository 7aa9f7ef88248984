"""The paper's whole scope: example 2, the plane, quartic contact, CL off, excitation.

Each test is a full run of a built-in scenario through the FMU, scored on its summary.
"""

import numpy as np
import pandas as pd
import pytest

from conftest import ROOT
from coopcl.orchestrator.compare import compare_logs
from coopcl.orchestrator.master import run_scenario
from coopcl.orchestrator.reference import REFERENCES, short_scenario
from coopcl.orchestrator.scenario import load_scenario
from test_acceptance import check_claims


def run(name, tmp_path, **changes):
    scn = load_scenario(name, **changes)
    res = run_scenario(scn, tmp_path)
    assert res.status == "completed", res.message
    return res.summary, pd.read_csv(tmp_path / "log.csv")


def test_paper_example_2(tmp_path):
    s, df = run("paper-example-2", tmp_path)
    t = df["time"].to_numpy()
    vd = df[["v_d.x", "v_d.y", "v_d.z"]].to_numpy()
    for who in ("agent[1]", "agent[2]", "payload"):
        e = np.linalg.norm(df[[f"{who}.vel.{c}" for c in "xyz"]].to_numpy() - vd, axis=1)
        for a, b in ((6.0, 10.0), (16.0, 25.0)):  # the constant segments, after their first second
            assert e[(t >= a) & (t <= b)].max() < 0.05, (who, a, b)
    assert abs(s["payload"]["M"]["rel_error"]) < 0.01
    for c in "xy":
        assert abs(s["payload"][f"F_d.{c}"]["rel_error"]) < 0.01
    f_err = df[[f"agent[1].f.{c}" for c in "xyz"]].to_numpy() - df[[f"agent[1].f_d_hat.{c}" for c in "xyz"]].to_numpy()
    # Steady state: small once v^d is constant ...
    assert np.linalg.norm(f_err[t >= 20.0], axis=1).max() < 0.05
    # ... and during the deceleration ramp the error is M_c dv^d/dt / N (no acceleration feed-forward)
    ramp = (t >= 12.0) & (t <= 14.5)
    np.testing.assert_allclose(f_err[ramp, :2].mean(axis=0), [-1.5 * 1.0 / 2, -1.5 * 0.4 / 2], rtol=0.02)


@pytest.mark.parametrize("name", ["planar-3-agents", "quartic-contact"])
def test_generality_meets_example_1_claims(tmp_path, name):
    s, _ = run(name, tmp_path)
    check_claims(s)


def test_planar_run_stays_in_the_plane(tmp_path):
    s, df = run("planar-3-agents", tmp_path, duration=2.0)
    for c in ("agent[1].vel.z", "payload.vel.z", "agent[1].F.z", "agent[1].C_hat.z", "payload.F_d_hat.z"):
        assert np.all(df[c] == 0.0), c


@pytest.mark.slow  # two long runs: the convergence needs their length
def test_concurrent_learning_is_what_makes_parameters_converge(tmp_path):
    on, _ = run("paper-example-1", tmp_path / "on")
    off, _ = run("paper-example-1-no-cl", tmp_path / "off")
    # Both track v^d ...
    assert max(v["final"] for v in off["velocity_error"].values()) < 1e-2
    check_claims(on)
    # ... but without CL the parameters stay wrong: they only balance the forces at this velocity.
    assert abs(off["drag"]["agent[1].x"]["rel_error"]) > 0.3
    assert abs(off["payload"]["F_d.x"]["rel_error"]) > 0.5
    assert off["contact_force_error"]["agent[1]"]["final_vs_setpoint"] > 1.0


def test_z_dither_makes_the_z_drag_identifiable(tmp_path):
    """theta_c_hat(0) = theta_c: no sink, so without excitation C_hat^z cannot move."""
    with_d, _ = run("excitation-dither", tmp_path / "d", duration=8.0)
    without, _ = run("excitation-none", tmp_path / "n", duration=8.0)
    assert abs(with_d["drag"]["agent[1].z"]["rel_error"]) < 0.01
    assert abs(without["drag"]["agent[1].z"]["rel_error"]) > 0.9


@pytest.mark.parametrize("name", REFERENCES)
def test_short_runs_match_committed_references(tmp_path, name):
    """Band 1e-6 of each signal's scale: far above last-bit differences between machines in these
    contracting loops, far below what any change of model, controller or timing does."""
    res = run_scenario(short_scenario(name), tmp_path)
    assert res.status == "completed"
    cmp = compare_logs(ROOT / "tests" / "reference" / f"{name}.csv", tmp_path / "log.csv", rtol=1e-6, atol=1e-12)
    # compare's contract: the same grid (row count, span, every time), every signal of both files in the band
    assert cmp.ok, cmp.report()
    with open(tmp_path / "log.csv") as fh:
        assert cmp.signals == fh.readline().strip().split(",")[1:]
    assert cmp.rows_compared == res.summary["rows"]
