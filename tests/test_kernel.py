"""The compiled kernel (controller_fmu/kernel.c) against the Python code it replaces: the same bits.
(How it is built and found, in-process and in the FMU: test_kernel_build.py.)

Each test runs the same inputs through the controller with the kernel and without it (the
flat-list Python code, and the (N, d) array code), and compares the outputs byte for byte.
"""
from __future__ import annotations

import math
import os

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import controller_fmu.core as core
from controller_fmu.core import CLController, ControllerConfig
from conftest import excited_inputs

H = 1e-3


@pytest.fixture
def kernel():
    if os.environ.get("COOPCL_KERNEL", "1") == "0":
        pytest.skip("COOPCL_KERNEL=0: the kernel is switched off on purpose")
    assert core._kernel is not None, "controller_fmu._kernel is not built: the install should have compiled it"
    return core._kernel


def _run(monkeypatch, form, cfg, steps, inputs=excited_inputs, hook=None):
    """Outputs of ``steps`` steps, the agents' arithmetic in the given form: 'kernel', 'lists', 'arrays'."""
    with monkeypatch.context() as m:
        if form != "kernel":
            m.setattr(core, "_kernel", None)
        m.setattr(core, "VECTOR_MIN_AGENTS", 1 if form == "arrays" else 1000)
        ctl = CLController(cfg)
        assert ctl._vector == (form == "arrays")
        out = []
        ctl.trace = []  # the change detector's state after every step (it shows in the outputs only later)
        for k in range(steps):
            if hook is not None:
                hook(k, ctl)
            out.append(ctl.step(k * H, H, inputs(cfg.n_agents, k * H)).copy())
            ctl.trace.append((ctl.change_armed, ctl._consistent_since, ctl._mismatch_since, ctl.stack_purges))
    return np.array(out), ctl


@pytest.mark.parametrize("n, dimension, quadrature", [(2, 3, "trapezoid"), (3, 2, "trapezoid"), (3, 3, "rectangle"),
                                                      (3, 2, "rectangle"), (12, 3, "trapezoid")])
def test_kernel_gives_the_bits_of_the_python_code(monkeypatch, kernel, n, dimension, quadrature):
    cfg = dict(n_agents=n, dimension=dimension, quadrature=quadrature, C_hat0=[[0.1, 0.2, 0.3]] * n)
    runs = {form: _run(monkeypatch, form, ControllerConfig(**cfg), 3000) for form in ("kernel", "lists", "arrays")}
    y, ctl = runs["kernel"]
    assert ctl.cl_active and ctl.stack_count.min() == 10 and ctl.stack_count_c == 10
    assert np.isfinite(y).all() and np.abs(y).max() > 1.0
    for form in ("lists", "arrays"):
        assert runs[form][0].tobytes() == y.tobytes(), form
        assert runs[form][1].theta_c_hat.tobytes() == ctl.theta_c_hat.tobytes()
        assert runs[form][1].gamma_inv_c.tobytes() == ctl.gamma_inv_c.tobytes()


def test_kernel_without_cl_and_without_change_detection(monkeypatch, kernel):
    cfg = dict(n_agents=2, cl_enabled=False, change_rel=0.0)
    a, _ = _run(monkeypatch, "kernel", ControllerConfig(**cfg), 2000)
    b, _ = _run(monkeypatch, "lists", ControllerConfig(**cfg), 2000)
    assert a.tobytes() == b.tobytes()


def test_kernel_leaves_the_clipped_spectrum_to_python(monkeypatch, kernel):
    """gamma_max = 1.5 gamma0 and no excitation: Gamma^-1 decays to its floor, where the payload update
    needs eigh (the Python code, called from the kernel's step)."""
    cfg = dict(n_agents=2, gamma_max=1500.0, t_collect=0.2)
    zero = lambda n, t: np.zeros(3 + 9 * n + 3)  # noqa: E731
    a, ka = _run(monkeypatch, "kernel", ControllerConfig(**cfg), 1500, inputs=zero)
    b, _ = _run(monkeypatch, "lists", ControllerConfig(**cfg), 1500, inputs=zero)
    assert ka._gic_lower == pytest.approx(1 / 1500.0, rel=1e-12)  # the floor was reached
    assert a.tobytes() == b.tobytes()


def test_kernel_through_a_payload_change_and_a_stack_purge(monkeypatch, kernel):
    """The closed loop of the payload pickup (the true mass jumps by 50 % at 10 s): the change detector
    arms, fires and empties the payload stack, which refills; the kernel and Python agree throughout."""
    from orchestrator.scenario import load_scenario
    from test_estimation import closed_loop

    runs = []
    for form in ("kernel", "lists"):
        with monkeypatch.context() as m:
            if form == "lists":
                m.setattr(core, "_kernel", None)
            out = []
            for t, plant, ctl, _ in closed_loop(load_scenario("payload-pickup"), 10.5):
                if t == 10.0:
                    plant.set_payload_mass(2.25)
                if t > 0:
                    out.append(ctl._out_arr.copy())
            runs.append((np.array(out), ctl))
    (a, ka), (b, kb) = runs
    assert ka.stack_purges == 1 and kb.stack_purges == 1 and ka.stack_count_c == 10
    assert a.tobytes() == b.tobytes()


def test_state_saved_with_the_kernel_replays_without_it_and_back(monkeypatch, kernel):
    cfg = ControllerConfig(n_agents=2)
    ctl = CLController(cfg)
    for k in range(2500):
        ctl.step(k * H, H, excited_inputs(2, k * H))
    state = core.state_from_bytes(core.state_to_bytes(ctl.get_state()))
    ref = np.array([ctl.step(k * H, H, excited_inputs(2, k * H)).copy() for k in range(2500, 3500)])
    with monkeypatch.context() as m:
        m.setattr(core, "_kernel", None)
        other = CLController(ControllerConfig(n_agents=1))
        other.set_state(state)
        mid = [other.step(k * H, H, excited_inputs(2, k * H)).copy() for k in range(2500, 3000)]
        half = other.get_state()
    back = CLController(ControllerConfig(n_agents=1))
    back.set_state(half)  # Python's state, stepped on by the kernel
    rest = [back.step(k * H, H, excited_inputs(2, k * H)).copy() for k in range(3000, 3500)]
    assert np.array(mid + rest).tobytes() == ref.tobytes()


def test_kernel_takes_any_input_the_python_code_takes_and_refuses_the_same(monkeypatch, kernel):
    n = 2
    u = excited_inputs(n, 0.3)
    # a list, a strided view, integers: taken, with the bits of the Python code; a 2-D array: refused
    for form in (u.tolist(), np.repeat(u, 2)[::2], (10 * u).astype(np.int64)):
        with monkeypatch.context() as m:
            m.setattr(core, "_kernel", None)
            ref = CLController(ControllerConfig(n_agents=n)).step(0.0, H, form).copy()
        assert CLController(ControllerConfig(n_agents=n)).step(0.0, H, form).tobytes() == ref.tobytes()
    with pytest.raises(ValueError, match="needs 24 values, got 1"):
        CLController(ControllerConfig(n_agents=n)).step(0.0, H, u.reshape(1, -1))
    ctl = CLController(ControllerConfig(n_agents=n))
    ctl.step(0.0, H, u)
    bad = u.copy()
    bad[7] = math.inf  # agent[1].vel.y
    before = ctl.get_state()
    with pytest.raises(ValueError, match=r"non-finite value in agent\[1\]\.vel\.y"):
        ctl.step(H, H, bad)
    with pytest.raises(ValueError, match="needs 24 values, got 23"):
        ctl.step(H, H, u[:-1])
    with pytest.raises(ValueError, match="needs 24 values, got 23"):
        ctl.step(H, H, u[:-1].tolist())
    after = ctl.get_state()  # a refused input changes nothing
    assert core.state_to_bytes(after) == core.state_to_bytes(before)


@pytest.fixture(scope="module")
def recorded_inputs():
    """The controller's inputs over 5 s of the closed loop of paper example 1 (N = 2): data that the
    stacks' screens and the change detector see in a real run, where most windows change nothing
    (excited_inputs, which no payload explains, churn the stacks at almost every step)."""
    from orchestrator.master import controller_config, plant_config
    from orchestrator.profiles import make_profile
    from orchestrator.scenario import load_scenario
    from plant.world import PointMassPlant

    scn = load_scenario("paper-example-1")
    ctl, plant = CLController(controller_config(scn)), PointMassPlant(plant_config(scn))
    vd_of = make_profile(scn["desired_velocity"])
    U = np.zeros((5000, 24))  # the change detector arms at 3.95 s with the default parameters
    try:
        for k, u in enumerate(U):
            u[:3] = vd_of(k * H)
            a = u[3:21].reshape(2, 3, 3)
            a[:, 0], a[:, 1], a[:, 2] = plant.pos[:2], plant.vel[:2], plant.contact_forces()
            u[21:] = plant.vel[2]
            plant.advance(ctl.step(k * H, H, u)[:18].reshape(2, 3, 3)[:, 0])
    finally:
        plant.close()
    return U


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(dimension=st.sampled_from([2, 3]), quadrature=st.sampled_from(["trapezoid", "rectangle"]),
       stack_size=st.integers(1, 12), window_steps=st.integers(1, 150), dwell_steps=st.integers(0, 100),
       t_collect=st.sampled_from([0.0, 0.3, 1.0]), cl_enabled=st.booleans(),
       change_rel=st.sampled_from([0.0, 0.05, 0.5]), change_abs=st.sampled_from([0.0, 0.1, 1.0]),
       change_arm_time=st.sampled_from([0.0, 0.2, 1.0]), change_window=st.sampled_from([0.0, 0.01, 0.1]),
       gamma_max=st.sampled_from([1.5e3, 1e8]), noise=st.sampled_from([0.0, 1e-3, 0.05]), seed=st.integers(0, 2 ** 16))
def test_kernel_gives_the_bits_of_the_python_code_for_any_configuration(
        monkeypatch, kernel, recorded_inputs, dimension, quadrature, stack_size, window_steps, dwell_steps,
        t_collect, cl_enabled, change_rel, change_abs, change_arm_time, change_window, gamma_max, noise, seed):
    """Random parameters (a one-point stack, a one-step window, no dwell time, Gamma at its bound, CL off,
    change detection from hair-trigger to off) on the recorded inputs of a real run, with sensor noise
    of up to 5 cm/s and 0.05 N: the kernel and the Python code agree bit for bit."""
    rng = np.random.default_rng(seed)
    U = recorded_inputs + rng.normal(0.0, noise, recorded_inputs.shape)
    cfg = dict(n_agents=2, dimension=dimension, quadrature=quadrature, stack_size=stack_size, tau=window_steps * H,
               dwell_time=dwell_steps * H, t_collect=t_collect, cl_enabled=cl_enabled, change_rel=change_rel,
               change_abs=change_abs, change_arm_time=change_arm_time, change_window=change_window,
               gamma_max=gamma_max, agent_mass=list(rng.uniform(0.5, 1.0, 2)), K=list(rng.uniform(100.0, 200.0, 2)))
    replay = lambda n, t: U[int(round(t / H))]  # noqa: E731
    a, ka = _run(monkeypatch, "kernel", ControllerConfig(**cfg), len(U), inputs=replay)
    b, kb = _run(monkeypatch, "lists", ControllerConfig(**cfg), len(U), inputs=replay)
    assert a.tobytes() == b.tobytes()
    assert ka.trace == kb.trace
