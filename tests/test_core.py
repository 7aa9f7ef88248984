"""The controller core against hand-derived cases (eqs. 11, 12, 14, 15, 20, 22)."""
import math

import numpy as np
import pytest

from controller_fmu.core import CLController, ConfigError, ControllerConfig, signal_names
from conftest import excited_inputs


def inputs(n, v_d, pos, vel, f, v_c):
    u = np.zeros(3 + 9 * n + 3)
    u[:3] = v_d
    a = u[3:3 + 9 * n].reshape(n, 3, 3)
    a[:, 0], a[:, 1], a[:, 2] = pos, vel, f
    u[3 + 9 * n:] = v_c
    return u


def test_signal_names_match_design():
    ins, outs = signal_names(2)
    assert ins[:3] == ["v_d.x", "v_d.y", "v_d.z"]
    assert ins[3:6] == ["agent[1].pos.x", "agent[1].pos.y", "agent[1].pos.z"]
    assert ins[-3:] == ["payload.vel.x", "payload.vel.y", "payload.vel.z"]
    assert outs[:3] == ["agent[1].F.x", "agent[1].F.y", "agent[1].F.z"]
    assert {"payload.M_hat", "agent[2].lambda_min", "payload.lambda_min", "cl_active"} <= set(outs)
    assert len(ins) == 3 + 18 + 3 and len(outs) == 18 + 4 + 2 + 1 + 1


def test_one_step_control_law_by_hand():
    cfg = ControllerConfig(n_agents=1, agent_mass=[0.8], K=[100.0], C_hat0=[[0.1, 0.2, 0.3]],
                           theta_c_hat0=[1.0, 2.0, 3.0, 0.5], g=10.0)
    ctl = CLController(cfg)
    v = np.array([3.0, 4.0, 0.0])  # |v| = 5
    y = ctl.step(0.0, 1e-3, inputs(1, [2.0, 4.0, 1.0], [0, 0, 0], v, [0.5, 0.5, 0.5], [0, 0, 0]))
    # (11): f_d_hat = (F_d + M g e3)/N = [1, 2, 3 + 5]
    np.testing.assert_allclose(y[6:9], [1.0, 2.0, 8.0], rtol=1e-15)
    # (12): F = -K (v - v_d) + f_d_hat + m g e3 + diag(C_hat) |v| v
    xi = v - [2.0, 4.0, 1.0]
    F = -100 * xi + [1, 2, 8] + [0, 0, 8.0] + np.array([0.1, 0.2, 0.3]) * 5 * v
    np.testing.assert_allclose(y[0:3], F, rtol=1e-15)
    np.testing.assert_allclose(y[3:6], [0.1, 0.2, 0.3])  # estimates at t, before the update
    assert y[-1] == 0.0  # CL off during data collection


def test_gradient_update_during_collection_by_hand():
    # Before t_collect only the stabilising terms act: (14) and (22) with Gamma' = beta Gamma.
    h, mu, g0, beta = 1e-3, 1e-3, 10.0, 2.0
    cfg = ControllerConfig(n_agents=1, mu_agent=mu, mu_payload=mu, gamma0_agent=g0, gamma0_payload=g0,
                           beta_agent=beta, beta_payload=beta, g=10.0)
    ctl = CLController(cfg)
    v = np.array([1.0, -2.0, 2.0])  # |v| = 3
    vd = np.array([0.5, 0.0, 1.0])
    ctl.step(0.0, h, inputs(1, vd, [0, 0, 0], v, [0, 0, 0], [0, 0, 0]))
    gamma = g0 * math.exp(beta * h)  # exact solution of Gamma' = beta Gamma
    xi = v - vd
    Phi = 3.0 * xi * v  # (15)
    np.testing.assert_allclose(ctl.theta_hat[0], -h * mu * gamma * Phi, rtol=1e-12)
    Phi_c = np.array([*xi, 10.0 * xi[2]])  # (22): (1/N) Y_f^T xi, Y_f = [I, g e3]
    np.testing.assert_allclose(ctl.theta_c_hat, -h * mu * gamma * Phi_c, rtol=1e-12)
    np.testing.assert_allclose(ctl.gamma_agents[0], [gamma] * 3, rtol=1e-12)


def test_gamma_stays_bounded_without_excitation():
    cfg = ControllerConfig(n_agents=2, gamma0_agent=1e3, gamma0_payload=1e3, gamma_max=1e5, t_collect=0.5)
    ctl = CLController(cfg)
    u = inputs(2, [0, 0, 0], np.zeros((2, 3)), np.zeros((2, 3)), np.zeros((2, 3)), [0, 0, 0])
    h = 0.01
    for k in range(3000):  # 30 s: unbounded, Gamma would reach 1e3 e^30
        y = ctl.step(k * h, h, u)
    assert np.all(np.isfinite(y))
    assert ctl.gamma_agents.max() <= 1e5 * (1 + 1e-12)
    assert ctl.gamma_agents.max() >= 1e5 * (1 - 1e-9)  # and the guard is what stopped it
    ev = np.linalg.eigvalsh(ctl.gamma_payload)
    assert ev.max() <= 1e5 * (1 + 1e-9)


def test_bad_parameters_name_the_parameter():
    with pytest.raises(ConfigError, match=r"agent\[2\]\.m"):
        CLController(ControllerConfig(n_agents=2, agent_mass=[0.75, -1.0]))
    with pytest.raises(ConfigError, match="k_agent"):
        CLController(ControllerConfig(n_agents=1, k_agent=-0.1))
    with pytest.raises(ConfigError, match="tau"):
        CLController(ControllerConfig(n_agents=1, tau=0.0105)).step(0.0, 1e-3, np.zeros(15))


def test_non_finite_input_names_the_signal():
    ctl = CLController(ControllerConfig(n_agents=1))
    u = np.zeros(15)
    u[7] = np.nan  # agent[1].vel.y
    with pytest.raises(ValueError, match=r"agent\[1\]\.vel\.y"):
        ctl.step(0.0, 1e-3, u)



def test_state_covers_every_attribute():
    ctl = CLController(ControllerConfig(n_agents=2))
    for k in range(300):
        ctl.step(k * 1e-3, 1e-3, excited_inputs(2, k * 1e-3))
    structural = {"config", "n", "d", "n_inputs", "n_outputs"}  # fixed by the config, rebuilt by set_state
    assert set(vars(ctl)) - structural == set(CLController.STATE_ATTRIBUTES)


@pytest.mark.parametrize("n, form", [(2, "kernel"), (2, "lists"), (12, "arrays")])  # kernel.c; Python lists, arrays
@pytest.mark.parametrize("through_bytes", [False, True])
def test_state_restore_replays_bit_for_bit(monkeypatch, through_bytes, n, form):
    """Save at 3 s (stacks full, CL on), run to 5 s; restore into a fresh controller, run again: same bytes."""
    import controller_fmu.core as core
    from controller_fmu.core import state_from_bytes, state_to_bytes

    if form == "kernel":
        assert core._kernel is not None
    else:
        monkeypatch.setattr(core, "_kernel", None)
    h = 1e-3
    ctl = CLController(ControllerConfig(n_agents=n))
    for k in range(3000):
        ctl.step(k * h, h, excited_inputs(n, k * h))
    state = ctl.get_state()
    assert ctl.cl_active and ctl.stack_count_c == 10 and ctl.lambda_min_c > 0
    first = np.array([ctl.step(k * h, h, excited_inputs(n, k * h)).copy() for k in range(3000, 5000)])
    other = CLController(ControllerConfig(n_agents=1))  # any controller: the state carries the config
    other.set_state(state_from_bytes(state_to_bytes(state)) if through_bytes else state)
    second = np.array([other.step(k * h, h, excited_inputs(n, k * h)).copy() for k in range(3000, 5000)])
    assert first.tobytes() == second.tobytes()
    # The saved state is a copy: stepping on did not change it, so it replays a second time too.
    ctl.set_state(state)
    third = np.array([ctl.step(k * h, h, excited_inputs(n, k * h)).copy() for k in range(3000, 5000)])
    assert third.tobytes() == first.tobytes()


def test_state_rejects_foreign_data():
    from controller_fmu.core import state_to_bytes

    ctl = CLController(ControllerConfig(n_agents=1))
    with pytest.raises(ValueError, match="state"):
        ctl.set_state({"format": 99})
    with pytest.raises(TypeError):
        state_to_bytes({"x": object()})
