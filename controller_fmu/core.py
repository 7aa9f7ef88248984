"""Concurrent-learning cooperative-transport controller: the pure-numpy core.

Implements the controller of Thapa, Self, Kamalapurkar and Bai, *Cooperative
Manipulation of an Unknown Payload with Concurrent Mass and Drag Force
Estimation*, eqs. (11)-(25), with the corrections recorded in
``docs/decisions.md`` (gravity in f_o, velocity on the left of (16), the sign
of the drag term, the transposes of (17), (19), (24)).

This module is the whole controller. It has no I/O and no clock of its own:
the caller (the FMU wrapper, or the orchestrator's in-process mode) owns time
and calls :meth:`CLController.step` once per communication step. It imports
nothing but numpy, because it is shipped inside the FMU and runs on the FMU
host's interpreter.

Units: SI throughout (m, m/s, N, kg, s). Frame: the inertial frame, z up.
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields
import copy
import io
import json
import math

import numpy as np

__all__ = ["ControllerConfig", "CLController", "ConfigError", "signal_names", "state_to_bytes", "state_from_bytes",
           "signal_table", "parameter_table"]


DEFAULT_K = 150.0  # N s/m, the paper's K_i = diag(150, 150, 150)
DEFAULT_AGENT_MASS = 0.75  # kg, the paper's m_i
# From this many agents on, the per-step agent arithmetic runs on (N, d) numpy arrays instead of
# flat lists of floats: measured crossover of the two (bench/README.md). Results do not depend on
# it: both evaluate the same operations in the same order (tests/test_kernel.py). With the compiled
# kernel the lists are used for any N.
VECTOR_MIN_AGENTS = 10

# The compiled kernel (kernel.c): the same per-step arithmetic in C, the same bits. Built when
# coopcl is installed and bundled in the FMU under its own name (build.py rewrites the line
# below); without it (no compiler, another interpreter, COOPCL_KERNEL=0) the Python code runs.
_KERNEL_MODULE = "controller_fmu._kernel"
_KERNEL_ABI = 3


def _load_kernel():
    """(the kernel module, '') or (None, why it is not used)."""
    import importlib
    import os

    if os.environ.get("COOPCL_KERNEL", "1") == "0":
        return None, "COOPCL_KERNEL=0"
    try:
        mod = importlib.import_module(_KERNEL_MODULE)
    except ImportError as exc:  # not built, or (in an FMU) not for this interpreter
        return None, f"cannot import {_KERNEL_MODULE}: {exc}"
    abi = getattr(mod, "ABI", None)
    if abi != _KERNEL_ABI:
        return None, f"{_KERNEL_MODULE} has ABI {abi!r}, the core needs {_KERNEL_ABI!r}"
    return mod, ""


_kernel, _kernel_missing = _load_kernel()


def arithmetic() -> str:
    """Which arithmetic runs the per-step core: the compiled kernel, or Python and why."""
    if _kernel is not None:
        return f"compiled kernel {_kernel.__name__}"
    return f"Python (no compiled kernel: {_kernel_missing or 'switched off'})"


class ConfigError(ValueError):
    """A controller parameter is outside its valid range."""


@dataclass
class ControllerConfig:
    """Every controller parameter, with the paper's values as defaults.

    Per-agent quantities are sequences of length ``n_agents``.
    """

    n_agents: int
    agent_mass: list[float] = field(default_factory=list)  # m_i, kg (eq. 8)
    K: list[float] = field(default_factory=list)  # K_i = K I_3, N s/m (eq. 12)
    C_hat0: list[list[float]] = field(default_factory=list)  # theta_i(0), kg/m
    theta_c_hat0: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0, 0.0])  # [F_d^x, F_d^y, F_d^z, M_c](0)
    mu_agent: float = 1e-6  # mu_i (eq. 14)
    mu_payload: float = 1e-6  # mu_c (eq. 22)
    k_agent: float = 0.0033  # k_i (eqs. 19, 20)
    k_payload: float = 0.0033  # k_c (eqs. 24, 25)
    alpha_agent: float = 1.0  # alpha_i (eq. 20)
    alpha_payload: float = 1.0  # alpha_c (eq. 25)
    beta_agent: float = 1.0  # beta_i (eq. 20)
    beta_payload: float = 1.0  # beta_c (eq. 25)
    gamma0_agent: float = 1000.0  # Gamma_i(0) = gamma0 I
    gamma0_payload: float = 1000.0  # Gamma_c(0) = gamma0 I
    gamma_max: float = 1e8  # overflow guard on every eigenvalue of Gamma
    tau: float = 0.1  # integration window of (16), (23), s
    stack_size: int = 10  # M, points per history stack
    dwell_time: float = 0.05  # minimum time between two stack changes once full, s
    t_collect: float = 1.0  # CL terms off before this time, s
    g: float = 9.81  # m/s^2
    dimension: int = 3  # 3: R^3; 2: the horizontal x-y plane
    cl_enabled: bool = True  # False: the plain gradient law (k = 0 in effect)
    quadrature: str = "trapezoid"  # sampled signals in the window integrals: "trapezoid" | "rectangle"
    # Payload change detection (beyond the paper; docs/decisions.md): once the payload
    # estimate explains the data, a sustained mismatch of new windows means the payload
    # changed, and the payload history stack is emptied so that it can refill.
    change_rel: float = 0.05  # mismatch threshold, relative to the mean contact force; 0: off
    change_abs: float = 0.1  # N, added to the threshold (noise floor)
    change_window: float = 0.1  # s of consecutive mismatch before the stack is emptied
    change_arm_time: float = 1.0  # s of consistent data (mismatch < threshold/2) before detection arms

    def __post_init__(self) -> None:
        n = self.n_agents
        if not self.agent_mass:
            self.agent_mass = [DEFAULT_AGENT_MASS] * n
        if not self.K:
            self.K = [DEFAULT_K] * n
        if not self.C_hat0:
            self.C_hat0 = [[0.0, 0.0, 0.0] for _ in range(n)]

    def validate(self) -> None:
        """Raise :class:`ConfigError` naming the first parameter out of range."""
        if int(self.n_agents) != self.n_agents or self.n_agents < 1:
            raise ConfigError(f"n_agents: must be an integer >= 1, got {self.n_agents!r}")
        n = self.n_agents
        for name in ("agent_mass", "K"):
            vals = getattr(self, name)
            if len(vals) != n:
                raise ConfigError(f"{name}: needs {n} entries, got {len(vals)}")
        if len(self.C_hat0) != n or any(len(c) != 3 for c in self.C_hat0):
            raise ConfigError(f"C_hat0: needs {n} entries of 3 values")
        if len(self.theta_c_hat0) != 4:
            raise ConfigError("theta_c_hat0: needs 4 values [F_d^x, F_d^y, F_d^z, M_c]")
        for i, m in enumerate(self.agent_mass):
            _check(f"agent[{i + 1}].m", m, positive=True)
        for i, k in enumerate(self.K):
            _check(f"agent[{i + 1}].K", k, positive=True)
        for i, c in enumerate(self.C_hat0):
            for j, v in enumerate(c):
                _check(f"agent[{i + 1}].C_hat0.{'xyz'[j]}", v)
        for name, v in zip(("payload.F_d_hat0.x", "payload.F_d_hat0.y", "payload.F_d_hat0.z", "payload.M_hat0"),
                           self.theta_c_hat0):
            _check(name, v)
        for name in ("mu_agent", "mu_payload", "alpha_agent", "alpha_payload", "beta_agent",
                     "beta_payload", "gamma0_agent", "gamma0_payload", "gamma_max", "tau"):
            _check(name, getattr(self, name), positive=True)
        for name in ("k_agent", "k_payload", "dwell_time", "t_collect", "g", "change_rel", "change_abs",
                     "change_window", "change_arm_time"):
            _check(name, getattr(self, name), nonnegative=True)
        if self.gamma_max < max(self.gamma0_agent, self.gamma0_payload):
            raise ConfigError("gamma_max: must be at least gamma0_agent and gamma0_payload")
        if int(self.stack_size) != self.stack_size or self.stack_size < 1:
            raise ConfigError(f"stack_size: must be an integer >= 1, got {self.stack_size!r}")
        if self.dimension not in (2, 3):
            raise ConfigError(f"dimension: must be 2 or 3, got {self.dimension!r}")
        if self.quadrature not in ("trapezoid", "rectangle"):
            raise ConfigError(f"quadrature: must be 'trapezoid' or 'rectangle', got {self.quadrature!r}")

    def as_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}


def _check(name: str, value: float, positive: bool = False, nonnegative: bool = False) -> None:
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
        raise ConfigError(f"{name}: must be a finite number, got {value!r}")
    if positive and not value > 0:
        raise ConfigError(f"{name}: must be > 0, got {value!r}")
    if nonnegative and not value >= 0:
        raise ConfigError(f"{name}: must be >= 0, got {value!r}")


def signal_names(n_agents: int) -> tuple[list[str], list[str]]:
    """The FMU's input and output names (DESIGN.md), in value-vector order."""
    xyz = ("x", "y", "z")
    inputs = [f"v_d.{c}" for c in xyz]
    for i in range(1, n_agents + 1):
        for q in ("pos", "vel", "f"):
            inputs += [f"agent[{i}].{q}.{c}" for c in xyz]
    inputs += [f"payload.vel.{c}" for c in xyz]
    outputs: list[str] = []
    for i in range(1, n_agents + 1):
        for q in ("F", "C_hat", "f_d_hat"):
            outputs += [f"agent[{i}].{q}.{c}" for c in xyz]
    outputs += [f"payload.F_d_hat.{c}" for c in xyz]
    outputs.append("payload.M_hat")
    outputs += [f"agent[{i}].lambda_min" for i in range(1, n_agents + 1)]
    outputs.append("payload.lambda_min")
    outputs.append("cl_active")
    return inputs, outputs


_SIGNAL_UNITS = {"v_d": "m/s", "pos": "m", "vel": "m/s", "f": "N", "F": "N", "C_hat": "kg/m", "f_d_hat": "N",
                 "F_d_hat": "N", "M_hat": "kg"}
_SIGNAL_DESCRIPTIONS = {
    "v_d": "desired velocity v^d(t)",
    "pos": "measured position x_{i} of agent {i}",
    "vel": "measured velocity x_{i}' of agent {i}",
    "f": "measured contact force f_{i} = grad P_{i}(z_{i}) that agent {i} exerts on the payload (eq. 4)",
    "F": "control force F_{i} of agent {i} (eq. 12), to hold over [t, t+h)",
    "C_hat": "drag-coefficient estimate theta_hat_{i} of agent {i} at t (eq. 14)",
    "f_d_hat": "contact-force set-point estimate f_hat_{i}^d of agent {i} (eq. 11)",
    "F_d_hat": "payload disturbance estimate (theta_hat_c, eq. 22)",
}


def signal_table(n_agents: int) -> list[tuple[str, str, str, str]]:
    """Every FMU input and output as (name, causality, unit, description), in value-vector order.

    One table serves the FMU's model description, ``coopcl fmu-info`` and the README.
    """
    ins, outs = signal_names(n_agents)
    rows = []
    for causality, names in (("input", ins), ("output", outs)):
        for name in names:
            rows.append((name, causality, *_signal_unit_and_description(name)))
    return rows


def _signal_unit_and_description(name: str) -> tuple[str, str]:
    if name == "payload.M_hat":
        return "kg", "payload mass estimate M_hat_c (theta_hat_c, eq. 22)"
    if name == "payload.lambda_min":
        return "", "smallest eigenvalue of the payload history-stack matrix script-G_c (eqs. 18, 23; mixed units)"
    if name.endswith("lambda_min"):
        i = name[len("agent["):name.index("]")]
        return "m4/s2", f"smallest eigenvalue of the history-stack matrix script-G_{i} of agent {i} (eq. 18)"
    if name == "cl_active":
        return "", "1 once the concurrent-learning terms are switched on (t >= t_collect), else 0"
    parts = name.split(".")
    key = parts[0] if parts[0] == "v_d" else parts[-2]
    i = name[len("agent["):name.index("]")] if name.startswith("agent[") else ""
    if parts[0] == "payload" and key == "vel":
        return "m/s", f"measured payload velocity x_c', {parts[-1]}"
    return _SIGNAL_UNITS[key], _SIGNAL_DESCRIPTIONS[key].format(i=i) + f", {parts[-1]}"


class CLController:
    """The CL controller for N agents, stepped at a fixed communication step.

    ``step(t, h, u)`` takes the input vector ``u`` (order of
    ``signal_names(N)[0]``: measurements at ``t``) and returns the output
    vector (order of ``signal_names(N)[1]``): the commands to hold over
    ``[t, t + h)`` and the estimates they were computed from, i.e. the
    estimates at ``t``. It then advances the estimator state to ``t + h``.

    Speed (bench/README.md, docs/decisions.md "How the arithmetic is evaluated"): the
    agents' per-step state lives on flat Python lists of floats, agent-major (entry
    ``i d + j`` is agent i, axis j). When the compiled kernel (kernel.c) is there, one C
    call per step does the arithmetic of every step on those lists, the payload update
    included. Without it, the Python code below does the same operations in the same
    order, one pass per stage (for arrays of 3 to 30 numbers numpy's fixed cost per call
    is larger than the arithmetic), and from ``VECTOR_MIN_AGENTS`` agents on it does them
    on (N, d) numpy arrays instead, which is cheaper for many agents. All three give the
    same bits. What changes a history stack (a few times a second) is numpy, in Python.
    The estimates may be updated in place: read ``theta_c_hat`` after a step, do not
    keep it.
    """

    def __init__(self, config: ControllerConfig):
        config.validate()
        self.config = config
        self.n = config.n_agents
        self.d = config.dimension
        self.n_inputs = 3 + 9 * self.n + 3
        self.n_outputs = 9 * self.n + 4 + self.n + 2
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        c, n, d = self.config, self.n, self.d
        nd = n * d
        # Estimates: theta_i (drag, eq. 14) flat (N d); theta_c = [F_d, M_c] (d + 1) (eq. 22).
        # The agents' per-step state and constants: flat lists of floats for a few agents, (N, d)
        # numpy arrays for many (see the class docstring); the same values either way.
        self._vector = n >= VECTOR_MIN_AGENTS and _kernel is None  # the kernel is fastest on lists for any N
        per = (lambda rows: np.array(rows, dtype=float).reshape(n, -1)) if self._vector else (
            lambda rows: [float(x) for row in rows for x in row])
        self._th = per([row[:d] for row in c.C_hat0])  # theta_hat_i, drag (eq. 14)
        tc0 = np.asarray(c.theta_c_hat0, dtype=float)
        self.theta_c_hat = np.concatenate([tc0[:d], tc0[3:4]])
        # Gamma is kept in information form Gamma^-1: (20)/(25) are linear in it.
        # Agents: diagonal, flat (N d). Payload: (d+1) x (d+1).
        self._gi = per([[1.0 / c.gamma0_agent] * d] * n)
        self.gamma_inv_c = np.eye(d + 1) / c.gamma0_payload
        self._gic_lower = 1.0 / c.gamma0_payload  # lower bound on lambda_min(Gamma_c^-1)
        # g e3 (in the plane gravity does not act); Y_f = [I_d, g e3] (eq. 11).
        self.grav = np.zeros(d)
        if d == 3:
            self.grav[2] = c.g
        # Per-entry constants of the flat per-step lists.
        self._grav_l = self.grav.tolist()
        masses = [float(m) for m in c.agent_mass]
        self._negK = per([[-float(k)] for k in c.K])  # -K_i
        self._inv_m = per([[1.0 / m] for m in masses])  # 1/m_i
        self._neg_inv_m = per([[-1.0 / m] for m in masses])
        self._mg = per([[m * gj for gj in self._grav_l] for m in masses])  # m_i g e3
        # History stacks (eqs. 17, 18, 23). Agents: G is diagonal, stored as (N, M, d).
        M = c.stack_size
        self.stack_G = np.zeros((n, M, d))
        self.stack_R = np.zeros((n, M, d))  # R = H - P = G theta  (corrected eq. 16)
        self.stack_count = np.zeros(n, dtype=int)
        self.stack_changed_at = np.full(n, -np.inf)
        self.sum_GG = np.zeros((n, d))  # script-G_i (diagonal)
        self.sum_GR = np.zeros((n, d))
        self.lambda_min = np.zeros(n)
        self.lambda_max = np.zeros(n)
        self.stack_Gc = np.zeros((M, d + 1, d))  # G_{k,c} in R^{(d+1) x d}
        self.stack_Pc = np.zeros((M, d))
        self.stack_count_c = 0
        self.stack_changed_at_c = -np.inf
        self.sum_GcGc = np.zeros((d + 1, d + 1))  # script-G_c
        self.sum_GcPc = np.zeros(d + 1)
        self.lambda_min_c = 0.0
        self.lambda_max_c = 0.0
        self._lam_out = [0.0] * (n + 1)
        # Screens and caches, refreshed whenever a stack changes (_offer_agent, _payload_stack_changed).
        self._agents_filling = True
        self._j_star = [0] * n  # the weakest axis of each agent's script-G
        self._min_g2 = [0.0] * n  # the smallest stored G_{s, j*}^2
        self._v_min_c = [0.0] * (d + 1)  # eigenvector of lambda_min(script-G_c)
        self._sum_minus_GG_c = np.zeros((M, d + 1, d + 1))
        self._min_q_c = 0.0  # min_s |G_s^T v|^2
        self._gamma_floor = 1.0 / c.gamma_max
        self._consistent_since = None  # change detection: start of the current consistent stretch
        self._mismatch_since = None
        self.change_armed = False
        self.stack_purges = 0  # times the payload stack was emptied
        # Window integrals: cumulative sums sampled at every step, kept in a ring of rows.
        # Row layout: [CH (N d), CY (N d), Cf_sum (d), v (N d), v_c (d), t] (see step).
        self._row_len = 3 * nd + 2 * d + 1
        self._n_int = 2 * nd + d  # the integrals' part of a row
        self._cum = [0.0] * self._row_len
        # The previous samples of F_i/m_i - g e3, -f_i/m_i, Y_i/m_i (per agent) and sum_i f_i.
        self._prev_rect, self._prev_fm, self._prev_ym = per([[0.0] * d] * n), per([[0.0] * d] * n), per([[0.0] * d] * n)
        self._prev_fsum = [0.0] * d
        self._trapezoid = c.quadrature == "trapezoid"
        self._ring: list | None = None
        self._n_win: int | None = None  # tau / h, fixed by the first step
        self._k = 0
        self._h: float | None = None
        self.cl_active = False
        self._phi = per([[0.0] * d] * n)  # this step's Phi_i (eq. 15), for the update
        self._out = [0.0] * self.n_outputs
        self._out_arr = np.zeros(self.n_outputs)

    # ------------------------------------------------------------ the step
    def step(self, t: float, h: float, u: np.ndarray) -> np.ndarray:
        n, d = self.n, self.d
        if not h > 0 or not math.isfinite(h):
            raise ConfigError(f"step size: must be a finite number > 0, got {h!r}")
        if self._h is None:
            self._check_input(u)
            self._start(h)
        elif h != self._h and not math.isclose(h, self._h, rel_tol=1e-9, abs_tol=0.0):
            raise ConfigError(f"step size: must stay {self._h!r}, got {h!r}")

        c = self.config
        if _kernel is not None and not self._vector:  # the same step in C (kernel.c), the same bits
            cl_active = bool(c.cl_enabled and t >= c.t_collect - 1e-9 * h)
            done = _kernel.step(self, t, u, self.theta_c_hat, cl_active)
            if done is None or done is NotImplemented:  # u refused, nothing changed
                done = self._kernel_retry(t, u, done, cl_active)
            self.cl_active = cl_active
            if done is not True:  # sum_i xi_i: the payload update is left to Python (Gamma_c^-1 at its floor)
                self._update_payload(done)
            self._k += 1
            return self._out_arr
        ul = self._check_input(u)
        nd = n * d
        li = self._n_int
        cum, out = self._cum, self._out
        thc = self.theta_c_hat.tolist()
        # (11): f_hat^d = Y_f theta_hat_c / N, Y_f = [I_d, g e3]
        fd = [x / n for x in thc[:d]]
        if d == 3:
            fd[2] = (thc[2] + self._grav_l[2] * thc[3]) / n
        # Window integrals (eqs. 13, 16 corrected; 23), advanced to the samples at t. Row layout
        # [CH (N d), CY (N d), Cf_sum (d), v (N d), v_c (d), t]:
        #   CH integrates f_o = (F_i - f_i)/m_i - g e3: F_i/m_i - g e3 is held over each step, so its
        #      integral is exact as a rectangle sum; -f_i/m_i is sampled;
        #   CY integrates Y_i/m_i (sampled), Cf_sum sum_i f_i (sampled).
        # Sampled signals by the trapezoidal rule (rectangle: the previous sample only); no
        # increment at k = 0, where the integrals start.
        if self._k == 0:
            w = (0.0, 0.0, 0.0)
        elif self._trapezoid:
            w = (0.5 * h, 1.0, h)
        else:
            w = (h, 0.0, h)
        if self._vector:
            fsum, xsum = self._agents_vector(np.asarray(u, dtype=float), fd, *w)
        else:
            fsum, xsum = self._agents_scalar(ul, fd, *w)
        w_prev, w_cur, _ = w
        pfs = self._prev_fsum
        for j in range(d):
            cum[2 * nd + j] += (pfs[j] + fsum[j] * w_cur) * w_prev
        self._prev_fsum = fsum
        base = 9 * n
        out[base:base + d] = thc[:d]
        out[base + 3] = thc[d]
        out[base + 4:base + 5 + n] = self._lam_out  # lambda_min of the stacks these estimates came from
        out[base + 5 + n] = 1.0 if self.cl_active else 0.0  # the flag these estimates were updated with
        vc0 = 3 + 9 * n
        cum[li + nd:li + nd + d] = ul[vc0:vc0 + d]
        cum[-1] = t
        ring = self._ring
        ring[self._k % len(ring)][:] = cum
        if self._k >= self._n_win:
            self._candidate(t, cum, ring[(self._k - self._n_win) % len(ring)], thc)
        self.cl_active = bool(c.cl_enabled and t >= c.t_collect - 1e-9 * h)
        if self._vector:
            self._update_agents_vector()
            self._out_arr[9 * n:] = out[9 * n:]  # the agents' part is written in place
        else:
            self._update_agents_scalar()
            self._out_arr[:] = out
        self._update_payload(xsum)
        self._k += 1
        return self._out_arr

    def _check_input(self, u) -> list:
        """The inputs as a list of floats; ValueError naming the first bad entry."""
        ul = u.tolist() if type(u) is np.ndarray else np.asarray(u, dtype=float).tolist()
        if len(ul) != self.n_inputs:
            raise ValueError(f"input: needs {self.n_inputs} values, got {len(ul)}")
        if not math.isfinite(sum(ul)) and not all(map(math.isfinite, ul)):  # one sum; the exact test on failure
            raise ValueError(f"input: non-finite value in {_first_bad(np.asarray(ul), self.n)}")
        return ul

    def _kernel_retry(self, t: float, u, refused, cl_active: bool):
        """The kernel refused ``u`` and changed nothing: a non-finite value (None), or not n_inputs
        contiguous float64s (NotImplemented). Raise as the Python code does, or step on the converted input."""
        if refused is None:
            self._check_input(u)  # raises, naming the signal
        done = _kernel.step(self, t, np.array(self._check_input(u), dtype=float), self.theta_c_hat, cl_active)
        if done is None or done is NotImplemented:  # pragma: no cover - _check_input accepted it
            raise RuntimeError(f"controller kernel refused a checked input ({done!r})")
        return done

    def _agents_scalar(self, ul: list, fd: list, w_prev: float, w_cur: float, w_rect: float):
        """The agents' part of a step, one pass over the flat lists: control law (12) and outputs,
        the samples and window integrals CH, CY, Phi_i (15). Returns sum_i f_i and sum_i xi_i."""
        n, d = self.n, self.d
        nd = n * d
        li = self._n_int
        th, out, cum = self._th, self._out, self._cum
        phi, prev_rect, prev_fm, prev_ym = self._phi, self._prev_rect, self._prev_fm, self._prev_ym
        grav, negK, inv_m, neg_inv_m, mg = self._grav_l, self._negK, self._inv_m, self._neg_inv_m, self._mg
        sqrt = math.sqrt
        vd = ul[0:d]
        fsum = [0.0] * d
        xsum = [0.0] * d
        e = 0  # flat index i d + j
        for i in range(n):
            b = 3 + 9 * i
            v = ul[b + 3:b + 3 + d]
            f = ul[b + 6:b + 6 + d]
            s2 = 0.0
            for x in v:
                s2 += x * x
            speed = sqrt(s2)
            nK, im, nim = negK[i], inv_m[i], neg_inv_m[i]
            o = 9 * i
            for j in range(d):
                vj = v[j]
                xi = vj - vd[j]  # xi_i = x_i' - v^d
                yv = speed * vj  # Y_i = ||x_i'|| x_i'
                tj = th[e]
                F = nK * xi + fd[j] + mg[e] + tj * yv  # (12)
                out[o] = F
                out[o + 3] = tj
                out[o + 6] = fd[j]
                o += 1
                fj = f[j]
                a = fj * nim
                y = yv * im
                cum[e] = (cum[e] + (prev_fm[e] + a * w_cur) * w_prev) + w_rect * prev_rect[e]
                cum[nd + e] += (prev_ym[e] + y * w_cur) * w_prev
                prev_rect[e] = F * im - grav[j]
                prev_fm[e] = a
                prev_ym[e] = y
                cum[li + e] = vj
                fsum[j] += fj
                xsum[j] += xi
                phi[e] = speed * xi * vj  # (15), with xi_i (not xi_1) in the first entry
                e += 1
        return fsum, xsum

    def _agents_vector(self, u: np.ndarray, fd: list, w_prev: float, w_cur: float, w_rect: float):
        """``_agents_scalar`` on (N, d) arrays: the same operations in the same order, so the same bits."""
        n, d = self.n, self.d
        nd = n * d
        li = self._n_int
        cum = self._cum
        agents = u[3:3 + 9 * n].reshape(n, 3, 3)
        v = agents[:, 1, :d]
        f = agents[:, 2, :d]
        s2 = v[:, 0] * v[:, 0]
        for j in range(1, d):
            s2 = s2 + v[:, j] * v[:, j]
        speed = np.sqrt(s2)[:, None]
        xi = v - u[0:d]  # xi_i = x_i' - v^d
        yv = speed * v  # Y_i = ||x_i'|| x_i'
        th = self._th
        F = self._negK * xi + np.array(fd) + self._mg + th * yv  # (12)
        out = self._out_arr[:9 * n].reshape(n, 3, 3)
        out[:, 0, :d] = F
        out[:, 1, :d] = th
        out[:, 2, :d] = fd
        a = f * self._neg_inv_m
        y = yv * self._inv_m
        ch = (np.array(cum[0:nd]).reshape(n, d) + (self._prev_fm + a * w_cur) * w_prev) + w_rect * self._prev_rect
        cy = np.array(cum[nd:2 * nd]).reshape(n, d) + (self._prev_ym + y * w_cur) * w_prev
        cum[0:nd] = ch.ravel().tolist()
        cum[nd:2 * nd] = cy.ravel().tolist()
        cum[li:li + nd] = v.ravel().tolist()
        self._prev_rect = F * self._inv_m - self.grav
        self._prev_fm, self._prev_ym = a, y
        self._phi = speed * xi * v  # (15)
        return np.add.reduce(f, axis=0).tolist(), np.add.reduce(xi, axis=0).tolist()  # sequential over agents

    def _start(self, h: float) -> None:
        c = self.config
        n_win = int(round(c.tau / h))
        if n_win < 1 or not math.isclose(n_win * h, c.tau, rel_tol=1e-6):
            raise ConfigError(f"tau: must be a whole multiple of the step {h!r}, got {c.tau!r}")
        if c.dwell_time > 0 and c.dwell_time < h * (1 - 1e-9):
            raise ConfigError(f"dwell_time: must be 0 or at least one step ({h!r}), got {c.dwell_time!r}")
        self._h = h
        self._n_win = n_win
        self._ring = [[0.0] * self._row_len for _ in range(n_win + 1)]
        # Constants of the estimator update for this step size.
        self._e_agent = math.exp(-c.beta_agent * h)
        self._e_payload = math.exp(-c.beta_payload * h)
        self._c1_agent = (1.0 - self._e_agent) / c.beta_agent
        self._c1_payload = (1.0 - self._e_payload) / c.beta_payload
        self._kh_agent = c.k_agent * h
        self._kh_payload = c.k_payload * h
        self._hmu_agent = h * c.mu_agent
        self._hmu_payload = h * c.mu_payload
        # The kernel's constants (kernel.c, enum K_*), as floats.
        self._kconst = tuple(float(x) for x in (
            self.n, self.d, self._n_int, n_win, c.stack_size, self._trapezoid, h, self._e_agent, self._gamma_floor,
            self._hmu_agent, c.dwell_time - 1e-9 * h, c.change_rel, c.change_abs, c.change_window,
            c.change_arm_time, 1e-9 * h, self._e_payload, self._hmu_payload, self._grav_l[2] if self.d == 3 else 0.0))
        self._cache_agent_rates()
        self._cache_payload_rates()

    # ------------------------------------------------- integrals and stacks
    def _candidate(self, t: float, cum: list, old: list, thc: list) -> None:
        """Offer the window [t - tau, t] (cum - old; thc: theta_hat_c at t) to every history stack (singular-value maximisation).

        A full stack takes the candidate in place of the stored point whose replacement
        gives the largest lambda_min, if that is larger than the current one and the dwell
        time has passed. Exact screens skip the eigenvalue work when no replacement can
        raise lambda_min (see the agents' screen and the Rayleigh bound below); what they
        let through is decided exactly as without them. The window is formed in full
        only for a stack that may take it.
        """
        c, n, d = self.config, self.n, self.d
        nd = n * d
        tau_w = cum[-1] - old[-1]  # exact window length
        M = c.stack_size
        due = c.dwell_time - 1e-9 * self._h

        # Agents: G diagonal, so script-G_i is diagonal and lambda_min is its smallest entry.
        if self._agents_filling:
            todo = range(n)
        else:
            # Replacing point s changes lambda_min = script-G_{j*} by G_{j*}^2 - G_{s,j*}^2: unless the
            # candidate's G_{j*}^2 exceeds the smallest stored one, nothing can raise lambda_min
            # (a relative margin of 1e-12 keeps rounding out).
            todo = []
            changed_at = self.stack_changed_at
            for i in range(n):
                e = nd + i * d + self._j_star[i]
                g = cum[e] - old[e]
                if g * g > self._min_g2[i] * (1.0 - 1e-12) and t - changed_at[i] >= due:
                    todo.append(i)
        if todo:
            w = np.subtract(cum, old)
            G = w[nd:2 * nd].reshape(n, d)  # integral of Y_i (diagonal)  (16)
            R = w[0:nd].reshape(n, d) - w[2 * nd + d:3 * nd + d].reshape(n, d)  # H - P = G theta_i  (16, corrected)
            for i in todo:
                self._offer_agent(i, t, G, R, due)
            self._agents_filling = bool((self.stack_count < M).any())

        # One pass over the axes: the window's P_c (integral of sum f_i, eq. 23), a = dv_c + g tau e3
        # (dv_c = x_c'(t) - x_c'(t - tau)), and |P_c - G_c^T theta_hat_c|^2 for change detection.
        o_pc, o_dv = 2 * nd, 3 * nd + d
        grav, mass = self._grav_l, thc[d]
        Pc, a = [0.0] * d, [0.0] * d
        r2 = p2 = 0.0
        for j in range(d):
            pc = cum[o_pc + j] - old[o_pc + j]
            aj = (cum[o_dv + j] - old[o_dv + j]) + tau_w * grav[j]
            r = pc - tau_w * thc[j] - mass * aj
            r2 += r * r
            p2 += pc * pc
            Pc[j], a[j] = pc, aj
        if c.change_rel > 0 and self.cl_active:
            self._detect_change(t, tau_w, r2, p2)
        # Payload: script-G_c = sum G G^T is (d+1) x (d+1); G_{k,c} = [tau I; (dv_c + g tau e3)^T].
        if self.stack_count_c < M:
            s = self.stack_count_c
            self.stack_count_c += 1
        elif t - self.stack_changed_at_c >= due:
            v = self._v_min_c
            # Rayleigh bound: lambda_min(G - G_s G_s^T + G_c G_c^T) <= lambda_min(G) - |G_s^T v|^2 + |G_c^T v|^2,
            # so if |G_c^T v|^2 is below every |G_s^T v|^2 (with a margin far above rounding) nothing improves.
            q = 0.0
            for j in range(d):
                gv = tau_w * v[j] + v[d] * a[j]  # G_c^T v
                q += gv * gv
            if q < self._min_q_c - 1e-10 * self.lambda_max_c:
                return
            Gc = self._payload_G(tau_w, a)
            trial = self._sum_minus_GG_c + (Gc @ Gc.T)[None]  # script-G_c with point s replaced, for every s
            lam = np.linalg.eigvalsh(trial)[:, 0]
            s = int(np.argmax(lam))
            if not lam[s] > self.lambda_min_c:
                return
        else:
            return
        self.stack_Gc[s] = self._payload_G(tau_w, a)
        self.stack_Pc[s] = Pc
        self.stack_changed_at_c = t
        self._payload_stack_changed()

    def _payload_G(self, tau_w: float, a: list) -> np.ndarray:
        d = self.d
        Gc = np.zeros((d + 1, d))  # G_{k,c}: transpose of the integral of Y_c (21, 23)
        Gc.flat[0:d * d:d + 1] = tau_w  # tau I
        Gc[d, :] = a
        return Gc

    def _payload_stack_changed(self) -> None:
        """Recompute the payload stack's sums, spectrum and the constants derived from them."""
        c = self.config
        self.sum_GcGc = np.einsum("kab,kcb->ac", self.stack_Gc, self.stack_Gc)
        self.sum_GcPc = np.einsum("kab,kb->a", self.stack_Gc, self.stack_Pc)
        ev = np.linalg.eigvalsh(self.sum_GcGc)
        self.lambda_min_c = max(float(ev[0]), 0.0)
        self.lambda_max_c = float(ev[-1])
        if self.stack_count_c == c.stack_size:
            # script-G_c less each stored point's G G^T: what a trial replacement starts from
            self._sum_minus_GG_c = self.sum_GcGc[None] - np.einsum("kab,kcb->kac", self.stack_Gc, self.stack_Gc)
            v = np.linalg.eigh(self.sum_GcGc)[1][:, 0]
            q = np.einsum("kab,a->kb", self.stack_Gc, v)
            self._v_min_c = v.tolist()
            self._min_q_c = float((q * q).sum(axis=1).min())
        self._lam_out[self.n] = self.lambda_min_c
        self._cache_payload_rates()

    def _offer_agent(self, i: int, t: float, G: np.ndarray, R: np.ndarray, due: float) -> None:
        M = self.config.stack_size
        if self.stack_count[i] < M:
            s = self.stack_count[i]
            self.stack_count[i] += 1
        elif t - self.stack_changed_at[i] >= due:
            trial = self.sum_GG[i][None, :] - self.stack_G[i] ** 2 + G[i] ** 2  # (M, d)
            lam = trial.min(axis=1)
            s = int(np.argmax(lam))
            if not lam[s] > self.lambda_min[i]:
                return
        else:
            return
        self.stack_G[i, s] = G[i]
        self.stack_R[i, s] = R[i]
        self.stack_changed_at[i] = t
        self.sum_GG[i] = np.einsum("kj,kj->j", self.stack_G[i], self.stack_G[i])
        self.sum_GR[i] = np.einsum("kj,kj->j", self.stack_G[i], self.stack_R[i])
        self.lambda_min[i] = self.sum_GG[i].min()
        self.lambda_max[i] = self.sum_GG[i].max()
        j = int(np.argmin(self.sum_GG[i]))
        self._j_star[i] = j
        self._min_g2[i] = float((self.stack_G[i, :self.stack_count[i], j] ** 2).min())
        self._lam_out[i] = float(self.lambda_min[i])
        self._cache_agent_rates()

    def _detect_change(self, t: float, tau_w: float, r2: float, p2: float) -> None:
        """Empty the payload stack when new windows keep contradicting theta_hat_c.

        Mismatch: the mean force residual |P_c - G_c^T theta_hat_c| / tau of the newest window
        (r2 is its square times tau^2, p2 = |P_c|^2). It is compared with change_rel |P_c| / tau
        + change_abs. Detection arms only after change_arm_time of consistent data (mismatch
        below half the threshold), so the initial convergence never triggers it; it disarms
        when it fires.
        """
        c = self.config
        mismatch = math.sqrt(r2) / tau_w
        threshold = c.change_rel * math.sqrt(p2) / tau_w + c.change_abs
        eps = 1e-9 * self._h
        if not self.change_armed:
            if mismatch < 0.5 * threshold:
                if self._consistent_since is None:
                    self._consistent_since = t
                if t - self._consistent_since >= c.change_arm_time - eps:
                    self.change_armed = True
            else:
                self._consistent_since = None
            return
        if mismatch <= threshold:
            self._mismatch_since = None
            return
        if self._mismatch_since is None:
            self._mismatch_since = t
        if t - self._mismatch_since >= c.change_window - eps:
            self.stack_count_c = 0
            self.stack_Gc[:] = 0.0
            self.stack_Pc[:] = 0.0
            self.stack_changed_at_c = -np.inf
            self._payload_stack_changed()
            self.stack_purges += 1
            self.change_armed = False
            self._consistent_since = self._mismatch_since = None

    # ---------------------------------------------------- estimator update
    def _cache_agent_rates(self) -> None:
        """Terms of (19), (20) that change only with the stacks, as flat lists."""
        c = self.config
        rate = (c.k_agent / (1.0 + c.alpha_agent * self.lambda_max))[:, None] * self.sum_GG
        self._gi_rate = self._c1_agent * rate
        self._kh_GR = self._kh_agent * self.sum_GR
        self._kh_GG = self._kh_agent * self.sum_GG
        if not self._vector:
            self._gi_rate, self._kh_GR, self._kh_GG = (x.ravel().tolist() for x in (self._gi_rate, self._kh_GR,
                                                                                    self._kh_GG))

    def _cache_payload_rates(self) -> None:
        c = self.config
        scale = self._c1_payload * c.k_payload / (1.0 + c.alpha_payload * self.lambda_max_c)
        self._gic_rate = scale * self.sum_GcGc
        self._gic_lower_rate = scale * self.lambda_min_c
        self._kh_GcPc = self._kh_payload * self.sum_GcPc
        self._kh_GcGc = self._kh_payload * self.sum_GcGc

    # Estimator update: integrate (14), (19), (20) and (22), (24), (25) over [t, t + h].
    # d(Gamma^-1)/dt = -beta Gamma^-1 + k script-G / (1 + alpha ||script-G||)  (20), integrated
    # exactly with script-G held over the step; Gamma^-1 floored at 1/gamma_max (NaN kept).
    # theta_hat by (14) + (19), linearly implicit so that the stiff CL term cannot overshoot:
    #   Gamma^-1 (theta+ - theta) = -h mu Phi + h k (sum G R - script-G theta+)
    def _update_agents_scalar(self) -> None:
        floor, e, hmu = self._gamma_floor, self._e_agent, self._hmu_agent
        th, gi_l, phi = self._th, self._gi, self._phi
        if self.cl_active:
            rate, khGR, khGG = self._gi_rate, self._kh_GR, self._kh_GG
            for q in range(len(th)):
                gi = gi_l[q] * e + rate[q]
                if floor > gi:
                    gi = floor
                gi_l[q] = gi
                th[q] = (gi * th[q] - hmu * phi[q] + khGR[q]) / (gi + khGG[q])
        else:
            for q in range(len(th)):
                gi = gi_l[q] * e
                if floor > gi:
                    gi = floor
                gi_l[q] = gi
                th[q] = th[q] - hmu * phi[q] / gi

    def _update_agents_vector(self) -> None:
        """``_update_agents_scalar`` on (N, d) arrays (the same bits)."""
        hmu = self._hmu_agent
        gi = self._gi * self._e_agent
        if self.cl_active:
            gi += self._gi_rate
            np.maximum(gi, self._gamma_floor, out=gi)
            self._th = (gi * self._th - hmu * self._phi + self._kh_GR) / (gi + self._kh_GG)
        else:
            np.maximum(gi, self._gamma_floor, out=gi)
            self._th = self._th - hmu * self._phi / gi
        self._gi = gi

    def _update_payload(self, xsum: list) -> None:
        """(22), (24), (25); ``xsum`` is sum_i xi_i.

        Element-wise numpy and then Python floats in a fixed order: kernel.c does the same
        operations (matrix-vector product summed left to right, Cholesky), so the two agree
        bit for bit; numpy's BLAS and LAPACK would not (their order and fused multiply-adds
        depend on the machine)."""
        floor = self._gamma_floor
        active = self.cl_active
        e = self._e_payload
        gic = self.gamma_inv_c * e
        lower = self._gic_lower * e
        if active:
            gic += self._gic_rate
            lower += self._gic_lower_rate
        if lower < floor:  # the bound is loose: look at the real spectrum, clip it if needed
            w, V = np.linalg.eigh(gic)
            if w[0] < floor:
                w = np.maximum(w, floor)
                gic = (V * w) @ V.T
            lower = float(w[0])
        self.gamma_inv_c = gic
        self._gic_lower = lower
        # (22): Phi_c = (1/N) Y_f^T sum_i xi_i, Y_f = [I_d, g e3]
        n, p = self.n, self.d + 1
        phic = [x / n for x in xsum]
        phic.append(self._grav_l[2] * xsum[2] / n if self.d == 3 else 0.0)
        # Gamma_c^-1 (theta_c+ - theta_c) = -h mu Phi_c + h k (sum G P - script-G_c theta_c+), for theta_c+
        thc = self.theta_c_hat.tolist()
        g = gic.ravel().tolist()
        hmu = self._hmu_payload
        rhs = []
        for i in range(p):
            s = 0.0
            for x, y in zip(g[i * p:i * p + p], thc):
                s += x * y
            rhs.append(s - hmu * phic[i])
        if active:
            rhs = [r + k for r, k in zip(rhs, self._kh_GcPc.tolist())]
            g = (gic + self._kh_GcGc).ravel().tolist()
        self.theta_c_hat = np.array(_cholesky_solve(g, rhs, p))

    # ------------------------------------------------------ save / restore
    # Every attribute that step() reads or writes. tests/test_core.py checks that
    # this list covers every attribute of a stepped controller, so a new piece of
    # state cannot be left out of a saved state.
    STATE_ATTRIBUTES = (
        "_vector", "_th", "theta_c_hat", "_gi", "gamma_inv_c", "_gic_lower", "grav", "_grav_l", "_negK",
        "_inv_m", "_neg_inv_m", "_mg",
        "stack_G", "stack_R", "stack_count", "stack_changed_at", "sum_GG", "sum_GR", "lambda_min", "lambda_max",
        "stack_Gc", "stack_Pc", "stack_count_c", "stack_changed_at_c", "sum_GcGc", "sum_GcPc",
        "lambda_min_c", "lambda_max_c", "_row_len", "_ring", "_n_win", "_k", "_h", "_cum",
        "cl_active", "_out", "_out_arr", "_phi", "_lam_out",
        # window-integral samples (step)
        "_n_int", "_prev_rect", "_prev_fm", "_prev_ym", "_prev_fsum", "_trapezoid",
        # screens and per-change caches (_candidate, _cache_*_rates) and step-size constants (_start)
        "_agents_filling", "_j_star", "_min_g2", "_v_min_c", "_sum_minus_GG_c", "_min_q_c", "_gamma_floor",
        "_kconst", "_e_agent", "_e_payload", "_c1_agent", "_c1_payload", "_kh_agent", "_kh_payload", "_hmu_agent",
        "_hmu_payload", "_gi_rate", "_kh_GR", "_kh_GG", "_gic_rate", "_gic_lower_rate", "_kh_GcPc", "_kh_GcGc",
        # payload-change detection (_detect_change)
        "change_armed", "stack_purges", "_consistent_since", "_mismatch_since",
    )

    def get_state(self) -> dict:
        """The whole internal state as plain data (a deep copy): config, history stacks,
        Gamma, window-integral buffers, step counter and timers.

        ``set_state`` on any controller, or ``state_from_bytes(state_to_bytes(s))``,
        restores it exactly: the next steps give bit-identical outputs.
        """
        values = {name: _copy_value(getattr(self, name)) for name in self.STATE_ATTRIBUTES}
        return {"format": _STATE_FORMAT, "config": copy.deepcopy(self.config.as_dict()), "values": values}

    def set_state(self, state: dict) -> None:
        """Restore a state from :meth:`get_state` (the state is copied, never shared)."""
        if not isinstance(state, dict) or state.get("format") != _STATE_FORMAT:
            raise ValueError(f"state: not a coopcl controller state of format {_STATE_FORMAT}")
        values = state["values"]
        missing = [name for name in self.STATE_ATTRIBUTES if name not in values]
        if missing:
            raise ValueError(f"state: lacks {missing[0]}")
        self.__init__(ControllerConfig(**copy.deepcopy(state["config"])))
        for name in self.STATE_ATTRIBUTES:
            setattr(self, name, _copy_value(values[name]))

    # ----------------------------------------------------------- accessors
    # The estimator state as numpy arrays (copies; the controller keeps flat lists, see the class).
    @property
    def theta_hat(self) -> np.ndarray:
        """Drag estimates theta_hat_i, (N, d)."""
        return np.array(self._th).reshape(self.n, self.d)

    @property
    def gamma_inv(self) -> np.ndarray:
        """Diagonals of Gamma_i^-1, (N, d)."""
        return np.array(self._gi).reshape(self.n, self.d)

    @property
    def gamma_agents(self) -> np.ndarray:
        """Diagonals of Gamma_i, (N, d)."""
        return 1.0 / self.gamma_inv

    @property
    def gamma_payload(self) -> np.ndarray:
        return np.linalg.inv(self.gamma_inv_c)


def _cholesky_solve(a: list, b: list, p: int) -> list:
    """x with A x = b, A symmetric positive definite (p x p, row-major; only its lower triangle is
    read), by Cholesky A = L L^T. Every sum runs left to right from its first term, as in kernel.c."""
    if p == 4:
        return _cholesky_solve4(a, b)
    L = []  # rows of L, each as long as its index + 1
    for i in range(p):
        row = a[i * p:i * p + i + 1]
        Li = []
        for j in range(i):
            s = row[j]
            for x, y in zip(Li, L[j]):  # k < j
                s -= x * y
            Li.append(s / L[j][j])
        s = row[i]
        for x in Li:
            s -= x * x
        Li.append(math.sqrt(s) if s >= 0.0 else math.nan)  # C's sqrt: NaN, not an exception
        L.append(Li)
    y = []
    for i in range(p):
        s = b[i]
        for x, yk in zip(L[i], y):
            s -= x * yk
        y.append(s / L[i][i])
    x = [0.0] * p
    for i in reversed(range(p)):
        s = y[i]
        for k in range(i + 1, p):
            s -= L[k][i] * x[k]
        x[i] = s / L[i][i]
    return x


def _cholesky_solve4(a: list, b: list) -> list:
    """``_cholesky_solve`` for p = 4 (the 3-D payload), written out: the same operations in the same
    order, a quarter of the time in Python."""
    sqrt, nan = math.sqrt, math.nan
    s = a[0]
    l00 = sqrt(s) if s >= 0.0 else nan
    l10 = a[4] / l00
    s = a[5] - l10 * l10
    l11 = sqrt(s) if s >= 0.0 else nan
    l20 = a[8] / l00
    l21 = (a[9] - l20 * l10) / l11
    s = (a[10] - l20 * l20) - l21 * l21
    l22 = sqrt(s) if s >= 0.0 else nan
    l30 = a[12] / l00
    l31 = (a[13] - l30 * l10) / l11
    l32 = ((a[14] - l30 * l20) - l31 * l21) / l22
    s = ((a[15] - l30 * l30) - l31 * l31) - l32 * l32
    l33 = sqrt(s) if s >= 0.0 else nan
    y0 = b[0] / l00
    y1 = (b[1] - l10 * y0) / l11
    y2 = ((b[2] - l20 * y0) - l21 * y1) / l22
    y3 = (((b[3] - l30 * y0) - l31 * y1) - l32 * y2) / l33
    x3 = y3 / l33
    x2 = (y2 - l32 * x3) / l22
    x1 = ((y1 - l21 * x2) - l31 * x3) / l11
    x0 = (((y0 - l10 * x1) - l20 * x2) - l30 * x3) / l00
    return [x0, x1, x2, x3]


_STATE_FORMAT = 1


def _copy_value(v):
    if isinstance(v, np.ndarray):
        return v.copy()
    if isinstance(v, list):
        return [_copy_value(x) for x in v]
    if isinstance(v, tuple):
        return tuple(_copy_value(x) for x in v)
    return v


def state_to_bytes(state) -> bytes:
    """Serialise plain data (dicts with str keys, lists, tuples, numpy arrays, numbers, str, None).

    Arrays go into an ``.npz`` archive bit for bit; everything else into one JSON
    document inside it (floats round-trip exactly, infinities included). No pickle,
    so loading a state never runs code.
    """
    arrays: list[np.ndarray] = []
    doc = json.dumps(_encode(state, arrays), allow_nan=True).encode("utf-8")
    buf = io.BytesIO()
    np.savez(buf, __json__=np.frombuffer(doc, dtype=np.uint8), **{f"a{i}": a for i, a in enumerate(arrays)})
    return buf.getvalue()


def state_from_bytes(data: bytes):
    """The inverse of :func:`state_to_bytes`."""
    with np.load(io.BytesIO(bytes(data)), allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    doc = json.loads(arrays.pop("__json__").tobytes().decode("utf-8"))
    return _decode(doc, arrays)


def _encode(obj, arrays: list):
    if isinstance(obj, np.ndarray):
        arrays.append(obj)
        return {"__array__": len(arrays) - 1}
    if isinstance(obj, tuple):
        return {"__tuple__": [_encode(x, arrays) for x in obj]}
    if isinstance(obj, list):
        return [_encode(x, arrays) for x in obj]
    if isinstance(obj, dict):
        if not all(isinstance(k, str) for k in obj) or "__array__" in obj or "__tuple__" in obj:
            raise TypeError("state: dict keys must be plain strings")
        return {k: _encode(v, arrays) for k, v in obj.items()}
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return float(obj)
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    raise TypeError(f"state: cannot serialise a {type(obj).__name__}")


def _decode(obj, arrays: dict):
    if isinstance(obj, dict):
        if "__array__" in obj:
            return arrays[f"a{obj['__array__']}"]
        if "__tuple__" in obj:
            return tuple(_decode(x, arrays) for x in obj["__tuple__"])
        return {k: _decode(v, arrays) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_decode(x, arrays) for x in obj]
    return obj


def _first_bad(u: np.ndarray, n: int) -> str:
    names = signal_names(n)[0]
    bad = np.flatnonzero(~np.isfinite(u))
    return names[int(bad[0])] if bad.size else "?"


# ---------------------------------------------------------------- parameters
# The FMU's parameters: (name, type, unit, description). Real unless noted.
# Per-agent entries use i = 1..N. One table serves the FMU, the orchestrator
# and the documentation, so the three cannot drift apart.
_GLOBAL_PARAMETERS = [
    ("g", "Real", "m/s2", "gravitational acceleration g (eqs. 7, 8, 11, 21)", "g"),
    ("dimension", "Integer", "", "3: motion in R^3; 2: the horizontal x-y plane (z ignored)", "dimension"),
    ("cl_enabled", "Boolean", "", "concurrent-learning terms on after t_collect (false: plain gradient law)", "cl_enabled"),
    ("quadrature", "Integer", "", "window integrals of sampled signals: 0 trapezoid, 1 rectangle (left)", "quadrature"),
    ("mu_agent", "Real", "", "mu_i, gain of the stabilising drag update (eq. 14)", "mu_agent"),
    ("mu_payload", "Real", "", "mu_c, gain of the stabilising payload update (eq. 22)", "mu_payload"),
    ("k_agent", "Real", "", "k_i, concurrent-learning gain of the drag estimators (eqs. 19, 20)", "k_agent"),
    ("k_payload", "Real", "", "k_c, concurrent-learning gain of the payload estimator (eqs. 24, 25)", "k_payload"),
    ("alpha_agent", "Real", "", "alpha_i, normalisation in the least-squares gain law (eq. 20)", "alpha_agent"),
    ("alpha_payload", "Real", "", "alpha_c, normalisation in the least-squares gain law (eq. 25)", "alpha_payload"),
    ("beta_agent", "Real", "1/s", "beta_i, forgetting rate of the least-squares gain (eq. 20)", "beta_agent"),
    ("beta_payload", "Real", "1/s", "beta_c, forgetting rate of the least-squares gain (eq. 25)", "beta_payload"),
    ("gamma0_agent", "Real", "", "Gamma_i(0) = gamma0_agent I", "gamma0_agent"),
    ("gamma0_payload", "Real", "", "Gamma_c(0) = gamma0_payload I", "gamma0_payload"),
    ("gamma_max", "Real", "", "upper bound on every eigenvalue of Gamma_i, Gamma_c (overflow guard)", "gamma_max"),
    ("tau", "Real", "s", "integration window tau of (16), (23); a whole multiple of the step", "tau"),
    ("stack_size", "Integer", "", "M, number of points in every history stack", "stack_size"),
    ("dwell_time", "Real", "s", "minimum time between two changes of a full history stack", "dwell_time"),
    ("t_collect", "Real", "s", "data-collection time: concurrent-learning terms off before it", "t_collect"),
    ("change_rel", "Real", "", "payload-change detection threshold, relative to the mean contact force (0: off)", "change_rel"),
    ("change_abs", "Real", "N", "payload-change detection threshold, absolute part", "change_abs"),
    ("change_window", "Real", "s", "sustained mismatch before the payload history stack is emptied", "change_window"),
    ("change_arm_time", "Real", "s", "consistent data needed before payload-change detection arms", "change_arm_time"),
    ("payload.F_d_hat0.x", "Real", "N", "initial estimate of the payload disturbance F_d, x", ("theta_c_hat0", 0)),
    ("payload.F_d_hat0.y", "Real", "N", "initial estimate of the payload disturbance F_d, y", ("theta_c_hat0", 1)),
    ("payload.F_d_hat0.z", "Real", "N", "initial estimate of the payload disturbance F_d, z", ("theta_c_hat0", 2)),
    ("payload.M_hat0", "Real", "kg", "initial estimate of the payload mass M_c", ("theta_c_hat0", 3)),
]


def parameter_table(n_agents: int) -> list[tuple[str, str, str, str, object]]:
    """Every FMU parameter as (name, type, unit, description, config path)."""
    table = list(_GLOBAL_PARAMETERS)
    for i in range(1, n_agents + 1):
        table.append((f"agent[{i}].m", "Real", "kg", f"mass m_{i} of agent {i} (eq. 8)", ("agent_mass", i - 1)))
        table.append((f"agent[{i}].K", "Real", "N.s/m", f"velocity feedback gain, K_{i} = K I_3 (eq. 12)", ("K", i - 1)))
        for j, c in enumerate("xyz"):
            table.append((f"agent[{i}].C_hat0.{c}", "Real", "kg/m",
                          f"initial drag-coefficient estimate of agent {i}, {c}", ("C_hat0", i - 1, j)))
    return table


def get_parameter(config: ControllerConfig, path) -> float | int | bool:
    if isinstance(path, str):
        value = getattr(config, path)
        if path == "quadrature":
            return 0 if value == "trapezoid" else 1
        return value
    value = getattr(config, path[0])
    for idx in path[1:]:
        value = value[idx]
    return value


def set_parameter(config: ControllerConfig, path, value) -> None:
    if isinstance(path, str):
        if path == "quadrature":
            value = {0: "trapezoid", 1: "rectangle"}.get(int(value), value)
        setattr(config, path, value)
        return
    target = getattr(config, path[0])
    for idx in path[1:-1]:
        target = target[idx]
    target[path[-1]] = value
