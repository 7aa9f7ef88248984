"""The controller FMU: valid FMI 2.0, and bit-identical to the in-process core."""

import numpy as np
import pytest

from controller_fmu.build import build_fmu
from controller_fmu.core import ControllerConfig, signal_names
from orchestrator.controllers import ControllerError, FmuController
from orchestrator.master import run_scenario


@pytest.mark.parametrize("n", [1, 2])
def test_fmu_passes_fmpy_validation(tmp_path, n):
    from fmpy import read_model_description
    from fmpy.validation import validate_fmu

    path = build_fmu(n, tmp_path)
    assert validate_fmu(str(path)) == []
    md = read_model_description(str(path))
    names = {v.name: v for v in md.modelVariables}
    ins, outs = signal_names(n)
    assert [v.name for v in md.modelVariables if v.causality == "input"] == ins
    assert [v.name for v in md.modelVariables if v.causality == "output"] == outs
    assert names["agent[1].m"].causality == "parameter" and float(names["agent[1].m"].start) == 0.75
    assert float(names["k_agent"].start) == 0.0033 and float(names["mu_payload"].start) == 1e-6


def test_fmu_equals_inprocess_bit_for_bit(example1, tmp_path, fmu2):
    """3 s of paper example 1 logged at every step (3001 controller steps): identical bytes."""
    example1["duration"] = 3.0
    a = run_scenario(example1, tmp_path / "fmu", controller="fmu", fmu_path=fmu2, log_every_step=True)
    b = run_scenario(example1, tmp_path / "inproc", controller="inprocess", log_every_step=True)
    assert a.status == b.status == "completed"
    la, lb = (tmp_path / "fmu" / "log.csv").read_bytes(), (tmp_path / "inproc" / "log.csv").read_bytes()
    assert la.count(b"\n") == 3002
    assert la == lb


def test_fmu_rejects_bad_parameter_with_a_message(fmu2):
    cfg = ControllerConfig(n_agents=2, agent_mass=[0.75, -0.75])
    with pytest.raises(ControllerError, match=r"agent\[2\]\.m"):
        FmuController(fmu2, cfg)


def test_fmu_rejects_nan_input_with_a_message(fmu2):
    ctl = FmuController(fmu2, ControllerConfig(n_agents=2))
    u = np.zeros(3 + 18 + 3)
    ctl.step(0.0, 1e-3, u)
    u[4] = np.inf  # agent[1].pos.y
    with pytest.raises(ControllerError, match=r"agent\[1\]\.pos\.y"):
        ctl.step(1e-3, 1e-3, u)
    ctl.close()


def test_fmu_module_names_are_unique(fmu2):
    import zipfile

    with zipfile.ZipFile(fmu2) as z:
        module = z.read("resources/slavemodule.txt").decode()
        files = z.namelist()
    assert module.startswith("coopcl_clctrl_n2_")
    assert any(f.startswith("resources/coopcl_clcore_") for f in files)


def test_fmu_runs_in_fmpy_simulate(fmu2):
    """fmpy's own master drives it too (not our loop): agents at rest, v_d = 0, weightless payload estimate."""
    import fmpy

    res = fmpy.simulate_fmu(str(fmu2), stop_time=0.05, step_size=1e-3, output=["agent[1].F.z", "cl_active"])
    # At rest with zero initial estimates, (12) gives F = m g e3 exactly. fmpy stamps the outputs
    # read after doStep(t, h) with t + h (our log stamps them t), so its first row is the start value 0.
    assert res["agent[1].F.z"][0] == 0.0
    np.testing.assert_allclose(res["agent[1].F.z"][1:], 0.75 * 9.81, rtol=1e-15)
    assert np.all(res["cl_active"] == 0.0)


def test_fmu_step_after_close_is_an_error_not_a_crash(fmu2):
    """FmuController calls the FMI functions through raw pointers: once the instance is freed they are gone."""
    ctl = FmuController(fmu2, ControllerConfig(n_agents=2))
    ctl.step(0.0, 1e-3, np.zeros(3 + 18 + 3))
    ctl.close()
    with pytest.raises(ControllerError, match="closed"):
        ctl.step(1e-3, 1e-3, np.zeros(3 + 18 + 3))
