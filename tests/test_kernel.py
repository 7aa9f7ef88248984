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
        for k in range(steps):
            if hook is not None:
                hook(k, ctl)
            out.append(ctl.step(k * H, H, inputs(cfg.n_agents, k * H)).copy())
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
