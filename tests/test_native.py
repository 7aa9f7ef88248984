"""The controller against hand-derived cases (eqs. 11, 12, 14, 15, 20, 22), in both of its implementations:
the C controller (clcore.c, through coopcl.controller_fmu.native: what the FMUs and --controller inprocess run)
and the readable Python reference (coopcl.controller_fmu.core). Then the two against each other on the recorded
inputs of every built-in scenario's short run: the same history-stack decisions, every output within
1e-12 of its scale (a scenario of the baseline controller: its forces against its control law, evaluated here)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from conftest import builtin_scenarios, excited_inputs
from coopcl.controller_fmu import parameters as P
from coopcl.controller_fmu.core import CLController, ConfigError, ControllerConfig, parameter_vector, signal_names
from coopcl.controller_fmu.native import NativeController, NativeError

IMPLEMENTATIONS = ["c", "python"]


def make(cfg: ControllerConfig, impl: str):
    if impl == "c":
        return NativeController(cfg.n_agents, parameter_vector(cfg))
    return CLController(cfg)


def inputs(n, v_d, pos, vel, f, v_c):
    u = np.zeros(12 * n + 9)
    u[:3] = v_d
    a = u[3:3 + 9 * n].reshape(n, 3, 3)
    a[:, 0], a[:, 1], a[:, 2] = pos, vel, f
    u[3 + 9 * n:6 + 9 * n] = v_c
    return u


def test_signal_names_match_design():
    ins, outs = signal_names(2)
    assert ins[:3] == ["v_d.x", "v_d.y", "v_d.z"]
    assert ins[3:6] == ["agent[1].pos.x", "agent[1].pos.y", "agent[1].pos.z"]
    assert ins[21:24] == ["payload.vel.x", "payload.vel.y", "payload.vel.z"]
    assert outs[:3] == ["agent[1].F.x", "agent[1].F.y", "agent[1].F.z"]
    assert {"payload.M_hat", "agent[2].lambda_min", "payload.lambda_min", "cl_active"} <= set(outs)
    assert ins[24:27] == ["v_d_dot.x", "v_d_dot.y", "v_d_dot.z"] and ins[27] == "agent[1].F_applied.x"
    assert len(ins) == P.n_inputs(2) == 3 + 18 + 3 + 3 + 6 and len(outs) == P.n_outputs(2) == 18 + 4 + 2 + 1 + 1


def test_the_c_header_is_generated_from_the_declarations():
    from conftest import ROOT

    assert (ROOT / "controller_fmu" / "cl_params.h").read_text() == P.c_header(), \
        "run `python -m coopcl.controller_fmu.parameters`"


@pytest.mark.parametrize("impl", IMPLEMENTATIONS)
def test_one_step_control_law_by_hand(impl):
    cfg = ControllerConfig(n_agents=1, agent_mass=[0.8], K=[100.0], C_hat0=[[0.1, 0.2, 0.3]],
                           F_d_hat0=[1.0, 2.0, 3.0], M_hat0=0.5, g=10.0)
    ctl = make(cfg, impl)
    v = np.array([3.0, 4.0, 0.0])  # |v| = 5
    y = ctl.step(0.0, 1e-3, inputs(1, [2.0, 4.0, 1.0], [0, 0, 0], v, [0.5, 0.5, 0.5], [0, 0, 0]))
    # (11): f_d_hat = (F_d + M g e3)/N = [1, 2, 3 + 5]
    np.testing.assert_allclose(y[6:9], [1.0, 2.0, 8.0], rtol=1e-15)
    # (12): F = -K (v - v_d) + f_d_hat + m g e3 + diag(C_hat) |v| v
    xi = v - [2.0, 4.0, 1.0]
    F = -100 * xi + [1, 2, 8] + [0, 0, 8.0] + np.array([0.1, 0.2, 0.3]) * 5 * v
    np.testing.assert_allclose(y[0:3], F, rtol=1e-15)
    np.testing.assert_allclose(y[3:6], [0.1, 0.2, 0.3])  # estimates at t, before the update
    np.testing.assert_allclose(y[9:13], [1.0, 2.0, 3.0, 0.5])  # F_d_hat, M_hat at t
    assert y[-1] == 0.0  # CL off during data collection


@pytest.mark.parametrize("impl", IMPLEMENTATIONS)
def test_gradient_update_during_collection_by_hand(impl):
    # Before t_collect only the stabilising terms act: (14) and (22) with Gamma' = beta Gamma.
    h, mu, g0, beta = 1e-3, 1e-3, 10.0, 2.0
    cfg = ControllerConfig(n_agents=1, mu_agent=mu, mu_payload=mu, gamma0_agent=g0, gamma0_payload=g0,
                           beta_agent=beta, beta_payload=beta, g=10.0)
    ctl = make(cfg, impl)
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


@pytest.mark.parametrize("impl", IMPLEMENTATIONS)
def test_gamma_stays_bounded_without_excitation(impl):
    cfg = ControllerConfig(n_agents=2, gamma0_agent=1e3, gamma0_payload=1e3, gamma_max=1e5, t_collect=0.5, step=0.01)
    ctl = make(cfg, impl)
    u = inputs(2, [0, 0, 0], np.zeros((2, 3)), np.zeros((2, 3)), np.zeros((2, 3)), [0, 0, 0])
    h = 0.01
    # 15 s: unbounded, Gamma would reach 1e3 e^15 = 3e9; the guard (1e5) engages at 4.6 s and then holds
    # for the 10 s after it (a clamp applied at every step; 30 s proved no more, at twice the cost)
    for k in range(1500):
        y = ctl.step(k * h, h, u)
    assert np.all(np.isfinite(y))
    assert ctl.gamma_agents.max() <= 1e5 * (1 + 1e-12)
    assert ctl.gamma_agents.max() >= 1e5 * (1 - 1e-9)  # and the guard is what stopped it
    ev = np.linalg.eigvalsh(ctl.gamma_payload)
    assert ev.max() <= 1e5 * (1 + 1e-9)


BAD = [
    (dict(n_agents=2, agent_mass=[0.75, -1.0]), "agent[2].m: must be > 0, got -1"),
    (dict(n_agents=1, k_agent=-0.1), "k_agent: must be >= 0, got -0.1"),
    (dict(n_agents=1, tau=0.0105), "tau: must be a whole multiple of the step 0.001, got 0.0105"),
    (dict(n_agents=1, tau=1000.0), "tau: must be at most 100000 steps (100 s), got 1000 s"),
    (dict(n_agents=1, stack_size=1001), "stack_size: must be <= 1000, got 1001"),
    (dict(n_agents=1, dimension=4), "dimension: must be <= 3, got 4"),
    (dict(n_agents=1, gamma0_agent=float("nan")), "gamma0_agent: must be a finite number, got nan"),
    (dict(n_agents=1, gamma_max=10.0), "gamma_max: must be at least gamma0_agent and gamma0_payload"),
    (dict(n_agents=1, dwell_time=1e-4), "dwell_time: must be 0 or at least one step (0.001), got 0.0001"),
    (dict(n_agents=1, payload_average_time=0.0105),
     "payload_average_time: must be 0 or a whole multiple of the step 0.001, got 0.0105"),
    (dict(n_agents=1, payload_average_time=1000.0),
     "payload_average_time: must be at most 100000 steps (100 s), got 1000 s"),
    (dict(n_agents=1, payload_average_time=-0.1), "payload_average_time: must be >= 0, got -0.1"),
    (dict(n_agents=1, mu_payload=1e200), "mu_payload: must be <= 1e+150, got 1e+200"),
    (dict(n_agents=1, C_hat0=[0.0, float("inf"), 0.0]), "agent[1].C_hat0.y: must be a finite number, got inf"),
]


@pytest.mark.parametrize("kw, why", BAD)
def test_bad_parameters_are_named_in_the_same_words_by_both(kw, why):
    cfg = ControllerConfig(**kw)
    with pytest.raises(ConfigError) as py:
        CLController(cfg)
    with pytest.raises(NativeError) as c:
        NativeController(cfg.n_agents, parameter_vector(cfg))
    assert str(py.value) == str(c.value) == why


@pytest.mark.parametrize("impl", IMPLEMENTATIONS)
def test_non_finite_input_names_the_signal_and_changes_nothing(impl):
    ctl = make(ControllerConfig(n_agents=1), impl)
    y0 = ctl.step(0.0, 1e-3, excited_inputs(1, 0.0)).copy()
    u = excited_inputs(1, 1e-3)
    u[7] = np.nan  # agent[1].vel.y
    with pytest.raises(ValueError, match=r"non-finite value nan in agent\[1\]\.vel\.y"):
        ctl.step(1e-3, 1e-3, u)
    twin = make(ControllerConfig(n_agents=1), impl)
    twin.step(0.0, 1e-3, excited_inputs(1, 0.0))
    assert ctl.step(1e-3, 1e-3, excited_inputs(1, 1e-3)).tobytes() == \
        twin.step(1e-3, 1e-3, excited_inputs(1, 1e-3)).tobytes() and y0.size


@pytest.mark.parametrize("impl", IMPLEMENTATIONS)
def test_the_time_and_step_must_be_the_controllers(impl):
    ctl = make(ControllerConfig(n_agents=1), impl)
    ctl.step(0.0, 1e-3, excited_inputs(1, 0.0))
    with pytest.raises(ValueError, match=r"step 1 must start at t = 0\.001, got 0\.002"):
        ctl.step(2e-3, 1e-3, excited_inputs(1, 2e-3))
    with pytest.raises(ValueError, match="must be the fixed step 0.001, got 0.0005"):
        ctl.step(1e-3, 5e-4, excited_inputs(1, 1e-3))
    ctl.step(1e-3 * (1 + 1e-15), 1e-3, excited_inputs(1, 1e-3))  # a master's few ulp: accepted


# the Python reference steps 9000 times here: the slow tier (its state format is also held by the C one's)
@pytest.mark.parametrize("impl, n", [("c", 2), ("c", 12), pytest.param("python", 2, marks=pytest.mark.slow)])
@pytest.mark.parametrize("through_bytes", [False, True])
def test_state_restore_replays_bit_for_bit(impl, n, through_bytes):
    """Save at 3 s (stacks full, CL on), run to 5 s; restore into a fresh controller, run again: same bytes."""
    from coopcl.controller_fmu.core import state_from_bytes, state_to_bytes

    h = 1e-3
    ctl = make(ControllerConfig(n_agents=n), impl)
    for k in range(3000):
        ctl.step(k * h, h, excited_inputs(n, k * h))
    assert ctl.cl_active and ctl.stack_count_c == 10 and ctl.lambda_min_c > 0
    state = ctl.get_state()
    first = np.array([ctl.step(k * h, h, excited_inputs(n, k * h)).copy() for k in range(3000, 5000)])
    if impl == "c":
        other = NativeController(n, parameter_vector(ControllerConfig(n_agents=n, K=3.0)))  # other parameters
        other.set_state(bytes(bytearray(state)) if through_bytes else state)
    else:
        other = CLController(ControllerConfig(n_agents=1))  # any controller: the state carries the config
        other.set_state(state_from_bytes(state_to_bytes(state)) if through_bytes else state)
    second = np.array([other.step(k * h, h, excited_inputs(n, k * h)).copy() for k in range(3000, 5000)])
    assert first.tobytes() == second.tobytes()
    ctl.set_state(state)  # the saved state is a copy: it replays a second time too
    third = np.array([ctl.step(k * h, h, excited_inputs(n, k * h)).copy() for k in range(3000, 5000)])
    assert third.tobytes() == first.tobytes()


def test_a_c_state_of_another_controller_or_damaged_bytes_is_refused():
    one = NativeController(1, parameter_vector(ControllerConfig(n_agents=1)))
    two = NativeController(2, parameter_vector(ControllerConfig(n_agents=2)))
    for k in range(200):
        two.step(k * 1e-3, 1e-3, excited_inputs(2, k * 1e-3))
    good = two.get_state()
    with pytest.raises(NativeError, match="another size or number of agents"):
        two.set_state(one.get_state())
    for data in (b"garbage", bytes(len(good)), good[:-8]):
        with pytest.raises(NativeError, match="state"):
            two.set_state(data)
    damaged = bytearray(good)
    damaged[24:28] = (7).to_bytes(4, "little")  # the number of agents
    with pytest.raises(NativeError):
        two.set_state(bytes(damaged))
    two.set_state(good)  # still usable


def test_python_state_rejects_foreign_data():
    from coopcl.controller_fmu.core import state_to_bytes

    ctl = CLController(ControllerConfig(n_agents=1))
    with pytest.raises(ValueError, match="state"):
        ctl.set_state({"format": 99})
    with pytest.raises(TypeError):
        state_to_bytes({"x": object()})


# ------------------------------------------------------------------ C against the reference

def _decisions(ctl) -> tuple:
    """What the history stacks decided so far: when each last changed, how full each is, and the payload
    stack's purges (C controller or Python reference alike)."""
    if isinstance(ctl, NativeController):
        return (tuple(ctl.array("stack_changed_at")), ctl.scalar("stack_changed_at_c"), tuple(ctl.stack_count),
                ctl.stack_count_c, ctl.stack_purges)
    return (tuple(ctl.stack_changed_at), float(ctl.stack_changed_at_c), tuple(ctl.stack_count), ctl.stack_count_c,
            ctl.stack_purges)


def _scales(y: np.ndarray, n: int, lambda_max: np.ndarray) -> np.ndarray:
    """Each output's scale, against which rounding is measured: the largest |value| of its quantity over the
    run (the three components of a vector share one: a rounding error is relative to the size of the vector,
    also in a component that stays near zero, such as F_d_hat.z); for the lambda_min of a stack, the largest
    eigenvalue of that stack's script-G over the run (an eigenvalue is computed to within rounding of the
    matrix's norm, not of itself)."""
    names = signal_names(n)[1]
    quantity = [s.rsplit(".", 1)[0] if s[-2:] in (".x", ".y", ".z") else s for s in names]
    peak = np.abs(y).max(axis=0)
    by_q = {}
    for q, v in zip(quantity, peak):
        by_q[q] = max(by_q.get(q, 0.0), v)
    scale = np.array([by_q[q] for q in quantity])
    lam = [j for j, s in enumerate(names) if s.endswith("lambda_min")]  # agents 1..N, then the payload
    scale[lam] = np.maximum(scale[lam], lambda_max.max(axis=0))
    return np.maximum(scale, 1e-300)


def _lockstep(c, py, steps, u_of, h) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Step both controllers on the same inputs; their stack decisions must agree at every step. Returns
    both outputs and the C controller's largest eigenvalue of every stack's script-G at every step."""
    y_c, y_py, lam_max = [], [], []
    for k in range(steps):
        u = u_of(k)
        y_c.append(c.step(k * h, h, u).copy())
        y_py.append(py.step(k * h, h, u).copy())
        dc, dp = _decisions(c), _decisions(py)
        assert dc == dp, f"step {k}: the history stacks decided differently: C {dc}, Python {dp}"
        lam_max.append([*c.array("lambda_max"), c.scalar("lambda_max_c")])
    return np.array(y_c), np.array(y_py), np.array(lam_max)


def _compare(y_c: np.ndarray, y_py: np.ndarray, lam_max: np.ndarray, n: int, what: str) -> float:
    names = signal_names(n)[1]
    assert np.array_equal(y_c[:, names.index("cl_active")], y_py[:, names.index("cl_active")])
    dev = np.abs(y_c - y_py).max(axis=0) / _scales(y_c, n, lam_max)
    j = int(np.argmax(dev))
    assert dev[j] <= 1e-12, f"{what}: {names[j]} differs by {dev[j]:.2e} of its scale"
    return float(dev[j])


# fast: the point plant, the quadrotors (applied forces connected), the baseline controller (its own law);
# every other scenario in the slow tier (the Python reference steps ~1 ms a step, 2000+ steps each)
@pytest.mark.parametrize("name", builtin_scenarios(("paper-example-1", "quadrotor-example-1", "baseline-no-estimation")))
def test_c_and_the_python_reference_agree_on_every_builtin_short_run(short_runs_every_step, name):
    """The inputs the C controller saw in the built-in scenario's short run (2 s, every step), replayed
    through a fresh C controller (the log's outputs, bit for bit) and the Python reference in lockstep: the
    same history-stack decisions at every step, every output within 1e-12 of its scale."""
    from coopcl.orchestrator.master import controller_config

    scn, log = short_runs_every_step(name)
    n = len(scn["agents"])
    header, data = _read_exact(log)
    if scn.controller.model != "cl":  # no Python reference of its own: its control law, by hand
        assert scn.controller.model == "baseline", f"{name}: no check of a {scn.controller.model} controller here"
        dev = _baseline_against_its_law(scn, header, data)
        print(f"{name}: largest deviation {dev:.1e} of its scale (baseline against its law)")
        return
    ins, outs = signal_names(n)
    col = {c: j for j, c in enumerate(header)}
    u, y_log = data[:, [col[s] for s in ins]], data[:, [col[s] for s in outs]]
    # the run connected the applied forces where the plant measures them (the quadrotors')
    cfg = controller_config(scn, use_applied_force=scn["plant"]["vehicle"] == "quadrotor")
    y_c, y_py, lam_max = _lockstep(make(cfg, "c"), make(cfg, "python"), len(u), lambda k: u[k], scn["step"])
    assert y_c.tobytes() == y_log.tobytes()
    dev = _compare(y_c, y_py, lam_max, n, name)
    print(f"{name}: largest deviation {dev:.1e} of its scale")


def _baseline_against_its_law(scn, header: list[str], data: np.ndarray) -> float:
    """The baseline FMU's logged forces against F_i = -K_i (x_i' - v^d) + m_i g e3 + M_nominal g e3 / N
    evaluated here on its logged inputs, with the values the scenario gives (not the FMU's): every force
    within 1e-12 of its scale. Returns the largest deviation."""
    n = len(scn.agents)
    col = {c: j for j, c in enumerate(header)}
    c = scn.controller
    K = np.broadcast_to(np.asarray(c.K, dtype=float), (n,))
    m = np.array(c.agent_mass if c.agent_mass is not None else [a.mass for a in scn.agents], dtype=float)
    M_nominal = float(c.parameters["payload.M_nominal"])  # the built-in scenario says it (the FMU's default is not used)
    g = scn.gravity
    v_d = data[:, [col[f"v_d.{x}"] for x in "xyz"]]
    worst = 0.0
    for i in range(n):
        vel = data[:, [col[f"agent[{i + 1}].vel.{x}"] for x in "xyz"]]
        F = data[:, [col[f"agent[{i + 1}].F.{x}"] for x in "xyz"]]
        want = -K[i] * (vel - v_d)
        want[:, 2] += m[i] * g + M_nominal * g / n
        scale = max(np.abs(want).max(), 1e-300)
        dev = float(np.abs(F - want).max() / scale)
        assert dev <= 1e-12, f"agent[{i + 1}].F differs from the baseline's law by {dev:.2e} of its scale"
        worst = max(worst, dev)
    return worst


def _read_exact(path) -> tuple[list[str], np.ndarray]:
    with open(path) as fh:
        header = fh.readline().strip().split(",")
        return header, np.array([[float(x) for x in line.split(",")] for line in fh])


@pytest.mark.parametrize("coupling", ["direct", "delayed"])
@pytest.mark.parametrize("seed", range(4))
def test_c_and_the_python_reference_agree_for_random_configurations(seed, coupling):
    """Random configurations (team size, plane, quadrature, CL off, change detection, gains, stack size, dwell,
    the options beyond the paper), with either coupling of the CL term (cl_coupling), on persistently exciting
    inputs with a load change: the same decisions and outputs to 1e-12."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 4))
    cfg = ControllerConfig(
        n_agents=n, dimension=int(rng.choice([2, 3])), quadrature=str(rng.choice(["trapezoid", "rectangle"])),
        cl_enabled=bool(rng.random() < 0.8), stack_size=int(rng.integers(3, 12)),
        dwell_time=float(rng.choice([0.0, 0.01, 0.05])), t_collect=float(rng.uniform(0.1, 0.6)),
        gamma0_agent=float(10 ** rng.uniform(1, 4)), gamma0_payload=float(10 ** rng.uniform(1, 4)),
        k_agent=float(rng.uniform(0.001, 0.01)), change_rel=float(rng.choice([0.0, 0.05])),
        change_arm_time=0.2, agent_mass=list(rng.uniform(0.3, 1.5, n)), K=list(rng.uniform(20, 200, n)),
        acceleration_feedforward=bool(rng.random() < 0.5), use_applied_force=bool(rng.random() < 0.5),
        setpoint_ramp_time_constant=float(rng.choice([0.0, 0.3])),
        payload_average_time=float(rng.choice([0.0, 0.02, 0.05])), cl_coupling=coupling)
    h = cfg.step

    def u_of(k):
        u = excited_inputs(n, k * h)
        if k > 400:  # a load change the detector may catch
            u[3 + 9 * np.arange(n)[:, None] + 6 + np.arange(3)] *= 1.3
        return u

    y_c, y_py, lam_max = _lockstep(make(cfg, "c"), make(cfg, "python"), 800, u_of, h)
    _compare(y_c, y_py, lam_max, n, f"seed {seed}")
