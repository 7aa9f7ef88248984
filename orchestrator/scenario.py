"""Scenario files: every key declared once; load, validate, fill in defaults, write back, document.

A scenario is a TOML document. Each key of each table is one :class:`Key` below (type, unit,
default, bounds, choices, one-line description), and that one declaration drives the
validation, the defaults, the ``scenario.toml`` a run writes (:func:`dumps_toml`) and the
reference ``docs/scenario.md`` (:func:`reference_markdown`; ``make docs``). The ``[controller]``
keys that are parameters of the built-in CL controller are not declared here: they are
``controller_fmu/parameters.py``'s declarations, read as keys. The ``[quadrotor]`` defaults are
``coopcl.plant.flight.QuadrotorParams``'.

:func:`resolve` returns a frozen :class:`Scenario` (one frozen table per TOML table, the agents
a tuple of :class:`Agent`, every list a tuple). Read it by attribute (``scn.payload.mass``) or
as a mapping (``scn["payload"]["mass"]``); change it with :meth:`Scenario.replace`, which
validates again. Every problem with a user's file is a :class:`ScenarioError` whose message
names the file, the key and the reason, on one line.

Must not: run a simulation, or know what the master does with a key beyond its bounds.
"""
from __future__ import annotations

import copy
import math
import os
import re
import sys
import tomllib
from collections.abc import Mapping
from dataclasses import MISSING, FrozenInstanceError, dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, ClassVar, Iterator

from coopcl.controller_fmu import parameters as P
from coopcl.controller_fmu.models import MODELS

__all__ = ["ScenarioError", "Key", "Scenario", "Agent", "FrozenMap", "load_scenario", "builtin_names", "resolve",
           "dumps_toml", "toml_string", "name_problem", "parse_override", "set_keys", "reference_markdown", "NAME_MAX",
           "TOP_KEYS", "TABLES", "AGENT_KEYS", "CONNECTIONS_KEY", "CONTROLLER_KEYS", "QUADROTOR_KEYS", "CL_ONLY_KEYS",
           "MAX_AGENTS", "MAX_SUBSTEPS", "MAX_STEPS", "MAX_BODY_STEPS", "MAX_LOG_BODY_ROWS", "MAX_WINDOW_STEPS",
           "MAX_WINDOW_AGENT_STEPS", "MAX_STACK_SIZE", "INT_MAX", "REAL_LIMIT"]


NAME_MAX = 128  # characters of a scenario name (a study's run names add 14 to its own name)
_NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")


class ScenarioError(Exception):
    """A scenario (or study) file is malformed: the message is one line, file: key: reason."""


def _frozen(v):
    """Lists as tuples, tables as FrozenMaps: a resolved value cannot be changed in place."""
    if isinstance(v, (list, tuple)):
        return tuple(_frozen(x) for x in v)
    if isinstance(v, dict):
        return FrozenMap({k: _frozen(x) for k, x in v.items()})
    return v


def _plain(v):
    """Tuples as lists, mappings (a resolved table) as dicts without their None (not given) entries."""
    if isinstance(v, Mapping):
        if hasattr(v, "to_dict") and not isinstance(v, dict):
            return v.to_dict()
        return {k: _plain(x) for k, x in v.items() if x is not None}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    return v


def _num_text(x: float) -> str:
    """A bound as a message shows it: 0, 1, 0.5, 1e+150, 100000."""
    return f"{x:g}" if not float(x).is_integer() or abs(x) >= 1e16 else str(int(x))


def _sci(x: float) -> str:
    """A cap as the docs and messages write it: 1e7, 3e6, 1e150."""
    return f"{x:.0e}".replace("e+0", "e").replace("e+", "e")


# ------------------------------------------------------------------ caps
# What a typo must not be able to do: allocate gigabytes or run for hours. Each cap is far above every
# built-in scenario and study (the largest: 4e4 steps, 2.4e5 body steps, 1.8e4 log body-rows, 4000 window
# agent-steps), and each is stated in the description of the keys it bounds (docs/scenario.md).
INT_MAX = 2**31 - 1  # every integer: what an FMI Integer (32-bit) holds
REAL_LIMIT = P.REAL_LIMIT  # every number, in magnitude: its square (and that times another) stays finite
MAX_AGENTS = P.MAX_AGENTS  # the C controller's own limit (256)
MAX_STACK_SIZE = P.MAX_STACK_SIZE  # points per history stack (the C controller's, 1000)
MAX_WINDOW_STEPS = P.MAX_WINDOW_STEPS  # tau / step and payload_average_time / step (the C controller's, 1e5)
# The window ring of the controller holds (tau + payload_average_time) / step rows of about 9 values per
# agent (clcore.c, layout()): at 5e6 agent-steps about 0.4 GB; the C controller alone would allow 256
# agents x 2e5 rows, 3.7 GB.
MAX_WINDOW_AGENT_STEPS = 5_000_000
MAX_SUBSTEPS = 100_000  # physics_substeps: h / 1e5 is 10 ns at h = 1 ms; one such step takes seconds
MAX_STEPS = 10_000_000  # duration / step: 2.8 h of simulated time at 1 ms
# duration / step x physics_substeps x (agents + 1): PyBullet body steps, 5-25 us each on one core of the
# machine the caps were chosen on (2 point agents to 8 quadrotors), so at most about 10-40 minutes.
MAX_BODY_STEPS = 100_000_000
# (duration / log_interval + 1) x (agents + 1): the summary and the figures hold the whole log in memory,
# 25-34 float64 per body and row (point agents, quadrotors): at most about 0.6-0.8 GB.
MAX_LOG_BODY_ROWS = 3_000_000


# ------------------------------------------------------------------ one declaration per key
# Value types. Vectors are [x, y, z]; bounds apply to each component (and to each agent's entry).
STR, BOOL, INT, FLOAT, VEC3 = "string", "boolean", "integer", "number", "[x, y, z]"
PATH = "path"  # a string naming a file, relative to the scenario file's folder; absolute once resolved
PER_AGENT = "number, or a list of one per agent"
PER_AGENT_VEC3 = "[x, y, z], or a list of one [x, y, z] per agent"
AGENT_LIST = "list of numbers, one per agent"
STEPS = "list of [time, [x, y, z]]"
STR_LIST = "list of strings"
STR_TABLE = "table of strings"
VALUE_TABLE = "table of values"

_REQUIRED = object()  # a Key's default when the file must give it


@dataclass(frozen=True)
class Key:
    """One scenario key: everything validation, defaults, writing and the docs need.

    ``default`` is the value of a key the file does not give (``required``: none, the file must
    give it; ``None``: optional, not given). Bounds are inclusive unless ``*_exclusive``; every
    number is finite with magnitude <= REAL_LIMIT and every integer within 32 bits, besides.
    """

    name: str
    type: str
    unit: str = ""
    default: Any = None
    description: str = ""
    min: float | None = None
    max: float | None = None
    min_exclusive: bool = False
    max_exclusive: bool = False
    choices: tuple = ()
    required: bool = False
    default_text: str = ""  # the docs' default, where the value alone does not say it

    def bounds_text(self) -> str:
        """The bounds as the docs show them ('' for none beyond the general ones)."""
        out = []
        if self.min is not None and not (self.min == -REAL_LIMIT and self.type != INT):
            out.append(f"{'>' if self.min_exclusive else '>='} {_num_text(self.min)}")
        if self.max is not None and not (self.max == REAL_LIMIT and self.type != INT):
            out.append(f"{'<' if self.max_exclusive else '<='} {_num_text(self.max)}")
        return ", ".join(out)


def _key(name, type_, unit="", default=None, description="", **kw) -> Key:
    if default is _REQUIRED:
        return Key(name, type_, unit, None, description, required=True, **kw)
    return Key(name, type_, unit, default, description, **kw)


def _pos(name, unit, default, description, type_=FLOAT, **kw) -> Key:
    return _key(name, type_, unit, default, description, min=0.0, min_exclusive=True, **kw)


def _nonneg(name, unit, default, description, type_=FLOAT, **kw) -> Key:
    return _key(name, type_, unit, default, description, min=0.0, **kw)


class _Registered:
    """The choices of a key that names a registry's entry (vehicles, contact laws): read when asked, so that
    an entry registered after this module was imported is a valid choice too."""

    def __init__(self, names):
        self._names = names

    def __iter__(self):
        return iter(self._names())

    def __contains__(self, value):
        return value in self._names()

    def __len__(self):
        return len(self._names())

    def __eq__(self, other):
        return tuple(self) == tuple(other)

    def __hash__(self):
        return hash(tuple(self))

    def __repr__(self):
        return repr(tuple(self))


def _choice(name, choices, default, description) -> Key:
    return _key(name, STR, "", default, description,
                choices=choices if isinstance(choices, _Registered) else tuple(choices))


PROFILES = ("constant", "exp_ramp", "paper_piecewise", "table", "exp_steps")
MODES = ("fmu", "inprocess", "python")
R = _REQUIRED

TOP_KEYS: tuple[Key, ...] = (
    _key("name", STR, "", R, f"names the run folder runs/NAME: 1-{NAME_MAX} letters, digits, '.', '_' or '-', "
         "starting with a letter or a digit"),
    _key("description", STR, "", "", "one line about the scenario (coopcl list shows it)"),
    _pos("duration", "s", 20.0, f"simulated time: a whole multiple of step, at most {_sci(MAX_STEPS)} steps "
         f"(duration / step x physics_substeps x (agents + 1) <= {_sci(MAX_BODY_STEPS)} PyBullet body steps)"),
    _pos("step", "s", 0.001, "communication step h: the controller's inputs and outputs are exchanged every step "
         "(t_k = k h), its commands held in between"),
    _key("physics_substeps", INT, "", 1, f"PyBullet steps per communication step (physics step h / "
         f"physics_substeps); at most {MAX_SUBSTEPS}, a step of 10 ns at h = 1 ms", min=1, max=MAX_SUBSTEPS),
    _pos("log_interval", "s", 0.01, "time between log.csv rows: a whole multiple of step, at most the duration; "
         f"(duration / log_interval + 1) x (agents + 1) <= {_sci(MAX_LOG_BODY_ROWS)} (the summary holds the log "
         "in memory)"),
    _key("dimension", INT, "", 3, "3: motion in R^3; 2: the horizontal x-y plane (vectors keep 3 entries; z is "
         "ignored)", choices=(2, 3)),
    _nonneg("gravity", "m/s2", 9.81, "gravitational acceleration g, for the plant and the controller"),
)

def _vehicle_names() -> tuple[str, ...]:
    from coopcl.plant.vehicles import vehicle_names

    return vehicle_names()


def _engine_names() -> tuple[str, ...]:
    from coopcl.plant.vehicles import engine_names

    return engine_names()


def _contact_names() -> tuple[str, ...]:
    from coopcl.plant.contact import CONTACT_LAWS

    return tuple(CONTACT_LAWS)


PLANT_KEYS: tuple[Key, ...] = (
    _choice("vehicle", _Registered(_vehicle_names), "point", "point: the paper's force-actuated point agents (eq. 8); "
            "quadrotor: rigid bodies with four rotors and an onboard attitude loop (Section V(a))"),
    _key("preload", BOOL, "", False, "start with the springs deflected to carry the payload's weight (false: "
         "unloaded, the paper's x_i(0) = x_c(0) + r_i)"),
    _choice("engine", _Registered(_engine_names), "pybullet", "the physics engine that steps the bodies: pybullet, or "
            "mujoco (the optional extra coopcl[mujoco]); the same bodies, forces, signals and log on either "
            "(docs/model.md)"),
    _key("ground", BOOL, "", True, "a floor at ground_height that no body's centre of mass passes (a stiff, "
         "critically damped one-sided penalty; ignored in dimension = 2)"),
    _key("ground_height", FLOAT, "m", 0.0, "the floor's altitude (world z)"),
    _choice("integrator", ("euler", "rk4"), "euler", "euler: semi-implicit Euler, PyBullet's scheme (either engine); "
            "rk4: MuJoCo's fourth-order Runge-Kutta over each physics step, the forces held (engine = \"mujoco\" "
            "only; docs/model.md)"),
)

PAYLOAD_KEYS: tuple[Key, ...] = (
    _pos("mass", "kg", R, "true payload mass M_c (the controller never sees it)"),
    _key("disturbance", VEC3, "N", (0.0, 0.0, 0.0), "true constant disturbance F_d; the payload feels -F_d "
         "(eq. 7)"),
    _key("position", VEC3, "m", (0.0, 0.0, 1.0), "initial payload position x_c(0)"),
    _choice("rotation", ("locked", "free"), "locked", "quadrotor plant only: locked (the paper: the payload only "
            "translates) or free (it rotates under the contact forces)"),
    _pos("inertia", "kg.m2", (0.02, 0.02, 0.04), "quadrotor plant with rotation = \"free\" only: the payload's "
         "diagonal inertia", type_=VEC3),
)
QUADROTOR_ONLY = {"payload": ("rotation", "inertia")}  # left out of a point-agent scenario.toml

CONTACT_KEYS: tuple[Key, ...] = (
    _choice("model", _Registered(_contact_names), "linear", "a contact law of plant/contact.py: linear: f = k z; quartic: "
            "P = b |z|^4, f = 4 b |z|^2 z; tether: a tension-only rope of rest length L, f = (k (|z| - L) + c "
            "d|z|/dt) z / |z| while taut and pulling, else 0 (z the deflection of the agent's contact, eqs. 3, 4)"),
    _pos("stiffness", "N/m or N/m3", R, "k of the linear spring and the tether (N/m), or b of the quartic one "
         "(N/m3)"),
    _pos("rest_length", "m", None, "the tether's rest length L (required with model = \"tether\"; the springs "
         "refuse it)"),
    _nonneg("damping", "N s/m", None, "the tether's damping c along the rope (default 0 with model = \"tether\"; "
            "the springs refuse it)"),
)

AGENT_KEYS: tuple[Key, ...] = (
    _pos("mass", "kg", R, "true mass m_i of the agent (of the vehicle, for quadrotors)"),
    _key("attach", VEC3, "m", R, "r_i: where the agent's spring meets the payload, from the payload's centre; the "
         "agent starts at x_c(0) + r_i"),
    _nonneg("drag", "kg/m", R, "true diagonal drag coefficients C_i: the agent feels -C_i (|x_i'| x_i') (eq. 8)",
            type_=VEC3),
)

VD_KEYS: tuple[Key, ...] = (
    _choice("profile", PROFILES, R, "v^d(t): constant (target); exp_ramp ((1 - e^(-t/T)) target); "
            "paper_piecewise (eq. 38); table (a CSV of time,x,y,z, linear between rows); exp_steps (a sequence of "
            "exponential ramps)"),
    _key("target", VEC3, "m/s", (0.0, 0.0, 0.0), "the velocity of the constant and exp_ramp profiles"),
    _pos("time_constant", "s", 1.0, "T of exp_ramp and exp_steps"),
    _key("table", PATH, "", "", "with profile = \"table\": a CSV file of time,x,y,z rows (relative to the scenario "
         "file's folder; absolute in the resolved scenario)"),
    _nonneg("dither_amplitude", "m/s", 0.0, "A of a z-velocity dither A sin(2 pi f t) added to v^d (0: off; not in "
            "dimension = 2)"),
    _pos("dither_frequency", "Hz", 2.0, "f of the dither"),
    _nonneg("dither_duration", "s", 1.0, "how long the dither lasts from t = 0: a whole number of its periods"),
    _key("steps", STEPS, "s, m/s", (), "with profile = \"exp_steps\": [[t0, [vx, vy, vz]], ...], times strictly "
         "increasing: from each t0 on, v^d heads exponentially (time_constant) for that velocity", min=0.0),
    _nonneg("ramp_time_constant", "s", 0.0, "the profile times 1 - e^(-t/T), for a smooth start (0: off)"),
)

WATCHDOG_KEYS: tuple[Key, ...] = (
    _pos("max_deflection", "m", 0.05, "a run whose contact deflection exceeds this stops as diverged (exit 3, the "
         "log kept)"),
    _pos("max_speed", "m/s", 100.0, "a run in which a body moves faster stops as diverged (exit 3, the log kept)"),
)

NOISE_KEYS: tuple[Key, ...] = (
    _nonneg("seed", "", 0, "seed of the sensor-noise generator", type_=INT, max=INT_MAX),
    _nonneg("position", "m", 0.0, "standard deviation of the white Gaussian noise on every measured position"),
    _nonneg("velocity", "m/s", 0.0, "standard deviation of the noise on every measured velocity"),
    _nonneg("force", "N", 0.0, "standard deviation of the noise on every measured contact force"),
)

ACTUATOR_KEYS: tuple[Key, ...] = (
    _pos("max_force", "N", None, "|F_i| is clipped to this, its direction kept (not given: no limit)",
         default_text="no limit"),
)

PAYLOAD_CHANGE_KEYS: tuple[Key, ...] = (
    _nonneg("time", "s", None, "when the true payload mass changes to payload_change.mass (both or neither); "
            "inside the run", default_text="no change"),
    _pos("mass", "kg", None, "the true payload mass from payload_change.time on", default_text="no change"),
)

WIND_KEYS: tuple[Key, ...] = (
    _nonneg("start", "s", 0.0, "when the gust starts"),
    _nonneg("duration", "s", 0.0, "length of a raised-cosine gust of air velocity (0: no wind)"),
    _key("velocity", VEC3, "m/s", (0.0, 0.0, 0.0), "the gust's peak air velocity w: the agents' drag acts on "
         "x_i' - w"),
)


# ------------------------------------------------------------- [controller]
# The general keys (any controller) ...
CONTROLLER_GENERAL: tuple[Key, ...] = (
    _choice("mode", MODES, "fmu", "how the controller runs: fmu (its FMU, through FMI); inprocess (the built-in CL "
            "controller's C code without the FMI layer); python (its readable Python reference); inprocess and "
            "python need model = \"cl\" and no fmu"),
    _choice("model", tuple(MODELS), "cl", "the built-in controller: cl (the paper's concurrent-learning controller) "
            "or baseline (a velocity controller without estimation); not with fmu"),
    _key("fmu", PATH, "", None, "a controller FMU to run instead of a built-in model (relative to the scenario "
         "file's folder; absolute in the resolved scenario; it must exist); its parameters go in "
         "[controller.parameters]", default_text="none: the built-in model"),
    _key("python", STR, "", None, "a Python controller: \"file.py:ClassName\" (the file relative to the scenario "
         "file's folder; absolute in the resolved scenario) or \"package.module:ClassName\"; "
         "[controller.parameters] are its constructor's keywords (docs/controllers.md); not with fmu or model",
         default_text="none"),
    _key("unconnected", STR_LIST, "", (), "glob patterns of controller inputs that nothing feeds, left at their "
         "start values"),
    _key("parameters", VALUE_TABLE, "", {}, "the controller FMU's parameters by their FMU names, e.g. "
         "\"payload.M_nominal\" = 1.5, \"agent[1].K\" = 120.0: booleans, integers, numbers or strings",
         default_text="`{}`"),
)
# ... and how the CL controller's parameter declarations become keys where the scenario says more.
_CL_KEY_OVERRIDES = {
    "K": dict(type=PER_AGENT, description="velocity feedback gain K_i = K I_3 (eq. 12), one for all or one per "
              "agent; used by both built-in models (the CL and the baseline controller)",
              default_text="150 (not given with fmu)"),
    "agent_mass": dict(type=AGENT_LIST, default=None, description="the masses m_i the controller believes (eq. 8), "
                       "one per agent; used by both built-in models", default_text="the agents' true masses"),
    "C_hat0": dict(type=PER_AGENT_VEC3),
    "use_applied_force": dict(default=True, description="the regression (13, 16) integrates the force each vehicle "
                              "delivers where the plant measures it (quadrotors: k_f omega^2 along body z) instead "
                              "of the commanded F_i; false: always the command"),
    "tau": dict(description=f"integration window tau of (16), (23): a whole multiple of the step, at most "
                f"{MAX_WINDOW_STEPS} steps, and (tau + payload_average_time) / step x agents <= "
                f"{_sci(MAX_WINDOW_AGENT_STEPS)} (the controller's window ring)"),
    "payload_average_time": dict(description="T_a: the payload regression (23) uses the mean of the windows ending "
                                 "in [t - T_a, t], against sensor noise; 0 (off) or a whole multiple of the step, at "
                                 f"most {MAX_WINDOW_STEPS} steps"),
    "stack_size": dict(description=f"M, the number of points in every history stack (at most {MAX_STACK_SIZE})"),
    "quadrature": dict(description="window integrals of sampled signals: trapezoid, or rectangle (left)"),
    "cl_coupling": dict(description="direct: one estimate per parameter, (14) with (19), (22) with (24), as the "
                        "paper; delayed: the authors' published model, a separate estimator integrates the "
                        "concurrent-learning rate alone and the controller's estimate integrates the gradient "
                        "term plus that rate of one step earlier (it keeps an offset: docs/decisions.md)"),
}
# FMU parameters that are scenario keys elsewhere (the top level), not [controller] keys.
_CL_PARAMETERS_AT_TOP = {"g": "gravity", "step": "step", "dimension": "dimension"}
_SHARED_CL_KEYS = ("K", "agent_mass")  # parameters every built-in model has: allowed with any controller


def _from_parameter(p: P.Parameter) -> Key:
    """A [controller] key from the controller's declaration of the parameter (its unit, default, bounds)."""
    over = _CL_KEY_OVERRIDES.get(p.key, {})
    if p.choices:
        type_ = STR
    elif p.type == "Boolean":
        type_ = BOOL
    elif p.type == "Integer":
        type_ = INT
    else:
        type_ = VEC3 if p.components else FLOAT
    default = p.default
    desc = p.description.replace("{i}", "i")
    lo, hi = (None, None) if p.type == "Boolean" or p.choices else (p.min, p.max)
    if type_ == INT:
        lo = -INT_MAX - 1 if lo is None else lo
        hi = INT_MAX if hi is None else hi
    return Key(p.key, over.get("type", type_), p.unit, over.get("default", default), over.get("description", desc),
               min=lo, max=hi, min_exclusive=p.min_exclusive, choices=tuple(p.choices),
               default_text=over.get("default_text", ""))


def _controller_keys() -> tuple[Key, ...]:
    keys = list(CONTROLLER_GENERAL)
    for p in P.GLOBAL_PARAMETERS:
        if p.key not in _CL_PARAMETERS_AT_TOP:
            keys.append(_from_parameter(p))
    keys += [_from_parameter(p) for p in P.AGENT_PARAMETERS]
    return tuple(keys)


CONTROLLER_KEYS = _controller_keys()
# Keys that are parameters of the built-in CL controller only: an error with another controller.
CL_ONLY_KEYS = tuple(k.name for k in CONTROLLER_KEYS[len(CONTROLLER_GENERAL):] if k.name not in _SHARED_CL_KEYS)
# [controller] keys that may hold one value per agent: their indices in keys count agents from 1
AGENT_LIST_KEYS = tuple(k.name for k in CONTROLLER_KEYS if k.type in (PER_AGENT, PER_AGENT_VEC3, AGENT_LIST))


# ------------------------------------------------------------- [quadrotor]
# Units, descriptions and bounds; the defaults are coopcl.plant.flight.QuadrotorParams' (one place).
_QUADROTOR = {
    "preset": (STR, "", "a published vehicle whose values become this table's defaults (docs/crazyflie.md); the "
               "keys the file sets override them", {}),
    "arm_length": (FLOAT, "m", "l, from the centre to each rotor's axis", dict(min=0.0, min_exclusive=True)),
    "inertia": (VEC3, "kg.m2", "J, the vehicle's diagonal inertia", dict(min=0.0, min_exclusive=True)),
    "k_f": (FLOAT, "N/(rad/s)2", "thrust coefficient: each rotor pushes k_f omega^2 along body z",
            dict(min=0.0, min_exclusive=True)),
    "k_m": (FLOAT, "N.m/(rad/s)2", "drag-torque coefficient: each rotor twists the body by k_m omega^2",
            dict(min=0.0, min_exclusive=True)),
    "motor_time_constant": (FLOAT, "s", "tau_m of the first-order rotor-speed lag (0: none)", dict(min=0.0)),
    "omega_min": (FLOAT, "rad/s", "idle rotor speed; below omega_max", dict(min=0.0)),
    "omega_max": (FLOAT, "rad/s", "maximum rotor speed", dict(min=0.0, min_exclusive=True)),
    "attitude_frequency": (VEC3, "rad/s", "natural frequency omega_n of the attitude loop: roll, pitch, yaw",
                           dict(min=0.0, min_exclusive=True)),
    "attitude_damping": (FLOAT, "", "damping ratio zeta of every axis of the attitude loop",
                         dict(min=0.0, min_exclusive=True)),
    "attach_offset": (VEC3, "m", "the spring's attachment point in the body frame", {}),
    "rotor_radius": (FLOAT, "m", "propeller radius, for placing teams; at most arm_length / sqrt(2)",
                     dict(min=0.0, min_exclusive=True)),
}


def _quadrotor_keys() -> tuple[Key, ...]:
    from coopcl.plant.flight import PRESET_NAMES, QuadrotorParams

    d = QuadrotorParams()
    keys = []
    for name, (type_, unit, desc, bounds) in _QUADROTOR.items():
        default = getattr(d, name)
        choices = PRESET_NAMES if name == "preset" else ()
        keys.append(Key(name, type_, unit, _frozen(default), desc, choices=choices, **bounds))
    return tuple(keys)


QUADROTOR_KEYS = _quadrotor_keys()

CONNECTIONS_KEY = _key("connections", STR_TABLE, "", {}, "destination = \"source\": a signal fed by another of a "
                       "different name (e.g. \"agent[1].F_applied.x\" = \"agent[1].F.x\"; a key with * is a pattern: "
                       "\"agent[*].F.*\" = \"robot*.force.*\"); signals of equal names connect by themselves", default_text="`{}`")

TABLES: dict[str, tuple[Key, ...]] = {
    "plant": PLANT_KEYS, "payload": PAYLOAD_KEYS, "contact": CONTACT_KEYS, "desired_velocity": VD_KEYS,
    "controller": CONTROLLER_KEYS, "watchdog": WATCHDOG_KEYS, "noise": NOISE_KEYS, "actuator": ACTUATOR_KEYS,
    "payload_change": PAYLOAD_CHANGE_KEYS, "wind": WIND_KEYS, "quadrotor": QUADROTOR_KEYS,
}
_TABLE_TEXT = {
    "plant": "The plant's fidelity.",
    "payload": "The payload and its truth (the controller never sees these).",
    "contact": "The elastic contact between each agent and the payload.",
    "desired_velocity": "The velocity v^d(t) that agents and payload must follow.",
    "controller": "Which controller runs, and its parameters. Every key is optional: the defaults are the "
                  "paper's values where it gives them. The keys marked *CL* are parameters of the built-in CL "
                  "controller (`controller_fmu/parameters.py` declares them, with these units and bounds); with "
                  "another controller (`model = \"baseline\"` or an `fmu`) they are an error: set that "
                  "controller's parameters in `[controller.parameters]`. `K` and `agent_mass` are parameters of "
                  "both built-in models and may be given with either.",
    "watchdog": "Bounds on the true state: a run that leaves them stops, says why, exits 3 and keeps its log.",
    "noise": "White Gaussian noise on what the controller is given (the plant and the log's truth columns see the "
             "true state).",
    "actuator": "Actuator limits.",
    "payload_change": "A step in the true payload mass during the run (part of the load picked up or dropped).",
    "wind": "A gust of wind.",
    "quadrotor": "The vehicle and its flight controller, used with `plant.vehicle = \"quadrotor\"` (ignored by the "
                 "point plant, so that one file can be flown by both). The defaults are `plant/flight.py`'s "
                 "QuadrotorParams; each vehicle's mass is its agent's `mass`.",
}


# ------------------------------------------------------------------ the resolved scenario
class FrozenMap(Mapping):
    """A read-only table (``[controller.parameters]``, ``[connections]``): a mapping that cannot change."""

    __slots__ = ("_d",)

    def __init__(self, items: Mapping | None = None):
        object.__setattr__(self, "_d", dict(items or {}))

    def __getitem__(self, key):
        return self._d[key]

    def __iter__(self) -> Iterator:
        return iter(self._d)

    def __len__(self) -> int:
        return len(self._d)

    def __setattr__(self, name, value):
        raise AttributeError("a resolved scenario cannot change: use Scenario.replace()")

    def __repr__(self) -> str:
        return f"FrozenMap({self._d!r})"

    def __reduce__(self):
        return FrozenMap, (self._d,)

    def __deepcopy__(self, memo):
        return FrozenMap(copy.deepcopy(self._d, memo))

    def to_dict(self) -> dict:
        return {k: _plain(v) for k, v in self._d.items()}


class _Table(Mapping):
    """Read access to a frozen table by mapping (``t["mass"]``, ``in``, ``.get``, ``.items()``) beside attributes.

    Equality is a mapping's: two tables are equal when they hold the same keys and values.
    """

    _keys: ClassVar[tuple[str, ...]] = ()
    _key_set: ClassVar[frozenset] = frozenset()

    def __getitem__(self, key):
        if key in self._key_set:
            return self.__dict__[key]
        raise KeyError(key)

    def __iter__(self) -> Iterator[str]:
        return iter(self._keys)

    def __len__(self) -> int:
        return len(self._keys)

    __hash__ = None  # type: ignore[assignment]

    def to_dict(self) -> dict:
        """Plain dicts and lists, the keys that are not given (None) left out."""
        return {k: _plain(v) for k in self._keys if (v := self.__dict__[k]) is not None}


def _table_class(cls_name: str, keys: tuple[Key, ...], doc: str, extra: tuple = (), base: type = _Table) -> type:
    """A frozen class with one attribute per key (and ``extra`` attributes, not keys), built with keyword
    arguments only: what a frozen dataclass would be, made without generating its methods' code (dataclasses'
    code generation cost a run's start-up 12 ms for these 15 classes)."""
    names = tuple(k.name for k in keys)
    extras = {name: f for name, _type, f in extra}  # name -> dataclasses.field() with its default
    shown = names + tuple(name for name, f in extras.items() if f.repr)
    allowed = frozenset(names) | frozenset(extras)

    def __init__(self, **values):
        unknown = set(values) - allowed
        if unknown:
            raise TypeError(f"{cls_name}.__init__() got an unexpected keyword argument {sorted(unknown)[0]!r}")
        missing = [name for name in names if name not in values]
        if missing:
            raise TypeError(f"{cls_name}.__init__() missing required keyword argument {missing[0]!r}")
        d = self.__dict__
        for name in names:
            d[name] = values[name]
        for name, f in extras.items():
            d[name] = values[name] if name in values else (f.default if f.default is not MISSING
                                                           else f.default_factory())

    def __repr__(self):
        return f"{cls_name}({', '.join(f'{name}={self.__dict__[name]!r}' for name in shown)})"

    def __setattr__(self, name, value):
        raise FrozenInstanceError(f"cannot assign to field {name!r}")

    def __delattr__(self, name):
        raise FrozenInstanceError(f"cannot delete field {name!r}")

    cls = type(cls_name, (base,), {"__doc__": doc, "__module__": __name__, "__qualname__": cls_name,
                                   "__init__": __init__, "__repr__": __repr__, "__setattr__": __setattr__,
                                   "__delattr__": __delattr__, "_keys": names, "_key_set": frozenset(names)})
    for f in (__init__, __repr__, __setattr__, __delattr__):
        f.__qualname__ = f"{cls_name}.{f.__name__}"
    return cls


def _camel(name: str) -> str:
    return "".join(part.capitalize() for part in name.split("_"))


# One frozen dataclass per table, importable by name (pickling sends scenarios to a sweep's workers).
Agent = _table_class("Agent", AGENT_KEYS, "One [[agents]] table, resolved.")
_TABLE_CLASSES: dict[str, type] = {}
for _name, _keys in TABLES.items():
    _TABLE_CLASSES[_name] = globals()[_camel(_name)] = _table_class(_camel(_name), _keys,
                                                                   f"The [{_name}] table, resolved.")
del _name, _keys


class _ScenarioBase(_Table):
    """Methods of :class:`Scenario` (its fields are generated from the declarations)."""

    def replace(self, **changes) -> "Scenario":
        """A new scenario: this one's document with ``changes`` applied, validated again.

        Keys are dotted paths, as in the docs and in error messages: ``duration``, ``payload.mass``,
        ``agents[1].mass`` (or ``agents.1.mass``), ``payload.disturbance[0]``,
        ``controller.parameters.payload.M_nominal``, ``connections.agent[1].F.x``. The change is made to
        the document this scenario was resolved from, so it means what the same line in the file
        would (a ``quadrotor.preset`` brings its defaults; a relative path is relative to the file's
        folder). A bad value is the :class:`ScenarioError` the file would give, naming the key.
        """
        doc = copy.deepcopy(self._doc)
        set_keys(doc, changes, self.source, self)
        return resolve(doc, self.source, self._base)

    def to_dict(self) -> dict:
        """The resolved scenario as plain dicts and lists (what :func:`resolve` accepts again, and what
        :func:`dumps_toml` writes); keys that are not given (None) are left out."""
        return super().to_dict()


_ALL_KEYS = (*TOP_KEYS, *(Key(t, "table") for t in TABLES), Key("connections", STR_TABLE), Key("agents", "agents"))
Scenario = _table_class("Scenario", _ALL_KEYS, "A resolved scenario: frozen, read by attribute or as a mapping.",
                        extra=(("source", str, field(default="<scenario>")),
                               ("_doc", dict, field(default_factory=dict, repr=False)),
                               ("_base", Any, field(default=None, repr=False))),
                        base=_ScenarioBase)


# ------------------------------------------------------------------ loading
def builtin_names() -> list[str]:
    folder = resources.files("coopcl.orchestrator") / "scenarios"
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def _builtin_path(name: str):
    return resources.files("coopcl.orchestrator") / "scenarios" / f"{name}.toml"


def load_scenario(spec: str | Path, /, **overrides) -> Scenario:
    """Load a built-in scenario by name or a TOML file by path, validated and resolved.

    ``overrides``: dotted keys and values (``**{"payload.mass": 2.0}``, ``duration=5.0``) applied to the
    file's document before it is validated, as if the file said so (``coopcl run --set``); after the
    scenario it ``extends``, if any, is merged in.
    """
    doc, label, base = _read_document(str(spec))
    doc = extend_document(doc, label, base)
    set_keys(doc, overrides, label)
    return resolve(doc, label, base)


def _read_document(spec_s: str, refer: str = "") -> tuple[dict, str, Path | None]:
    """(TOML document, label, folder of the file) of a built-in's name or a file's path. ``refer``: the
    key that names it, in the messages (``extends``)."""
    path = Path(spec_s)
    if not spec_s.endswith(".toml") and _builtin_path(spec_s).is_file():
        label = f"<built-in {spec_s}>"
        text = _builtin_path(spec_s).read_text()
        base = None
    else:
        label = spec_s
        if not path.exists():
            known = ", ".join(builtin_names())
            raise ScenarioError(f"{refer}{spec_s}: no such file, and not a built-in scenario (built-ins: {known})")
        if path.is_dir():
            raise ScenarioError(f"{refer}{spec_s}: is a folder, not a scenario file")
        if not path.is_file():  # a device or a pipe: reading it might never end
            raise ScenarioError(f"{refer}{spec_s}: is not a regular file")
        try:
            text = path.read_text(encoding="utf-8-sig")  # UTF-8; a byte-order mark (some Windows editors) is skipped
        except (OSError, UnicodeDecodeError) as exc:
            raise ScenarioError(f"{refer}{spec_s}: cannot be read ({exc.__class__.__name__})") from None
        base = path.parent
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{label}: not valid TOML ({exc})") from None
    return doc, label, base


# the keys that say which controller runs: a [controller] table that has one replaces the extended one whole
_CONTROLLER_CHOICE = ("python", "fmu", "model")
_PATH_KEYS = (("controller", "fmu"), ("controller", "python"), ("desired_velocity", "table"))


def extend_document(doc: Mapping, label: str, base: Path | None, _chain: tuple = ()) -> dict:
    """The document with the scenario its ``extends`` key names merged under it (recursively): a built-in's
    name, or a TOML file relative to this one's folder. Tables merge key by key; any other value (a list, the
    [[agents]] array) replaces the extended one's; a [controller] table naming its controller (python, fmu or
    model) replaces the extended one's whole. Relative paths of the extended file stay relative to its folder."""
    doc = dict(doc)
    parent = doc.pop("extends", None)
    if parent is None:
        return doc
    if not isinstance(parent, str):
        raise ScenarioError(f"{label}: extends: must be a built-in scenario's name or a TOML file's path, got "
                            f"{_tn(parent)}")
    spec = parent
    if not _builtin_path(parent).is_file() or parent.endswith(".toml"):
        spec = str(_absolute(parent, base))
    if spec in _chain:
        raise ScenarioError(f"{label}: extends: {parent!r} extends itself (through {' -> '.join(_chain)})")
    pdoc, plabel, pbase = _read_document(spec, refer=f"{label}: extends: ")
    pdoc = extend_document(pdoc, plabel, pbase, (*_chain, spec))
    for table, key in _PATH_KEYS:  # the extended file's relative paths, from its own folder
        sub = pdoc.get(table)
        if isinstance(sub, dict) and isinstance(sub.get(key), str) and pbase is not None:
            where, colon, name = sub[key].rpartition(":") if key == "python" else (sub[key], "", "")
            if not key == "python" or where.endswith(".py"):
                sub[key] = str(_absolute(where, pbase)) + (colon + name)
    own_ctrl = doc.get("controller")
    if isinstance(own_ctrl, dict) and any(k in own_ctrl for k in _CONTROLLER_CHOICE):
        pdoc.pop("controller", None)
    return _merged(pdoc, doc)


def _merged(under: dict, over: dict) -> dict:
    out = dict(under)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merged(out[key], value)
        else:
            out[key] = value
    return out


def parse_override(text: str, label: str = "--set") -> tuple[str, Any]:
    """``KEY=VALUE`` (``coopcl run --set``): the key, and the value read as a TOML value (``2.0``,
    ``[1, 2, 3]``, ``true``, ``"x"``), or as the bare string when it is not one (``quadrotor``)."""
    key, eq, raw = text.partition("=")
    key = key.strip()
    if not eq or not key:
        raise ScenarioError(f"{label}: {text!r}: expected KEY=VALUE, e.g. payload.mass=2.0")
    raw = raw.strip()
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return key, value


def resolve(doc: Mapping, label: str = "<scenario>", base: Path | None = None) -> Scenario:
    """Validate a scenario document and return it resolved: every default filled in, frozen.

    ``doc``: the TOML document (a Scenario or its ``to_dict()`` also); ``label`` names it in error
    messages; ``base``: the folder relative paths in it are relative to (None: the working folder).
    """
    if not isinstance(doc, Mapping):
        raise ScenarioError(f"{label}: a scenario is a TOML table")
    doc = extend_document(_plain(doc), label, base)

    def err(key: str, reason: str) -> ScenarioError:
        return ScenarioError(f"{label}: {key}: {reason}")

    allowed = [k.name for k in _ALL_KEYS]  # (extends was merged in above)
    for key in doc:
        if key not in allowed:
            raise err(key, f"unknown key (known: {', '.join(sorted(allowed))})")
    out: dict[str, Any] = {k.name: _value(doc, k, k.name, err) for k in TOP_KEYS}
    why = name_problem(out["name"], NAME_MAX)
    if why:
        raise err("name", why)
    tables: dict[str, dict] = {}
    for tname, keys in TABLES.items():
        sub = _table(doc, tname, keys, err)
        tables[tname] = {k.name: _value(sub, k, f"{tname}.{k.name}", err) for k in keys}
        if tname == "quadrotor":
            _apply_preset(tables[tname], sub)
    connections = _value(doc, CONNECTIONS_KEY, "connections", err)
    agents = _agents(doc, err)
    _check_run_size(out, agents, err)
    ctrl = tables["controller"]
    if ctrl["fmu"] is not None:
        ctrl["fmu"] = _fmu_file(ctrl["fmu"], base, err)
    if ctrl["python"] is not None:
        ctrl["python"] = _python_spec(ctrl["python"], base, err)
    _check_controller_choice(doc.get("controller", {}), ctrl, err)
    _check_rules(out, tables, agents, err)
    _check_contact(tables["contact"], out["dimension"], doc.get("contact", {}), err)
    vd = tables["desired_velocity"]
    if vd["profile"] == "table":
        vd["table"] = _table_file(vd["table"], base, err)
    scn = Scenario(**out, **{t: _TABLE_CLASSES[t](**v) for t, v in tables.items()}, connections=connections,
                   agents=tuple(Agent(**a) for a in agents), source=label, _doc=doc, _base=base)
    if ctrl["model"] == "cl" and ctrl["fmu"] is None:
        _check_cl_controller(scn, err)
    _check_controller_declaration(ctrl, len(agents), err)
    return scn


def _table(doc: dict, tname: str, keys: tuple[Key, ...], err) -> dict:
    sub = doc.get(tname, {})
    if not isinstance(sub, dict):
        raise err(tname, "must be a table")
    names = [k.name for k in keys]
    for key in sub:
        if key not in names:
            raise err(f"{tname}.{key}", f"unknown key (known: {', '.join(sorted(names))})")
    return sub


def _agents(doc: dict, err) -> list[dict]:
    agents = doc.get("agents")
    if agents is None:
        raise err("agents", "missing: at least one [[agents]] table is required")
    if not isinstance(agents, list) or not all(isinstance(a, dict) for a in agents):
        raise err("agents", "must be an array of tables ([[agents]])")
    if len(agents) == 0:
        raise err("agents", "needs at least one agent")
    if len(agents) > MAX_AGENTS:
        raise err("agents", f"{len(agents)} agents: at most {MAX_AGENTS} (what the controller holds)")
    out = []
    names = [k.name for k in AGENT_KEYS]
    for i, a in enumerate(agents):
        for key in a:
            if key not in names:
                raise err(f"agents[{i + 1}].{key}", f"unknown key (known: {', '.join(sorted(names))})")
        out.append({k.name: _value(a, k, f"agents[{i + 1}].{k.name}", err) for k in AGENT_KEYS})
    return out


def _apply_preset(q: dict, given: dict) -> None:
    """[quadrotor] preset = "...": the preset's values replace the defaults of the keys the file does not set."""
    from coopcl.plant.flight import PRESETS

    for key, value in PRESETS.get(q["preset"], {}).items():
        if key not in given:
            q[key] = _frozen(value)


def _check_run_size(top: dict, agents: list, err) -> None:
    """The caps on what a run costs (see the constants): one line naming the key that sets the size."""
    step, dur, li, sub = top["step"], top["duration"], top["log_interval"], top["physics_substeps"]
    n = len(agents)
    steps = dur / step
    if steps > MAX_STEPS + 0.5:
        raise err("duration", f"{dur!r} s is {steps:.3g} steps of {step!r} s: at most {_sci(MAX_STEPS)} steps")
    body_steps = round(steps) * sub * (n + 1)
    if body_steps > MAX_BODY_STEPS:
        raise err("duration", f"{round(steps)} steps x physics_substeps {sub} x {n + 1} bodies (agents and payload) "
                  f"= {body_steps:.3g} PyBullet body steps: at most {_sci(MAX_BODY_STEPS)} (hours of wall time)")
    rows = dur / li + 1
    if rows * (n + 1) > MAX_LOG_BODY_ROWS + 0.5:
        raise err("log_interval", f"{li!r} s gives {rows:.3g} log rows x {n + 1} bodies = {rows * (n + 1):.3g}: at "
                  f"most {_sci(MAX_LOG_BODY_ROWS)} (the summary holds the log in memory); log less often")


def _check_rules(out: dict, tables: dict, agents: list, err) -> None:
    """The rules between keys."""
    n = len(agents)
    step, dur, li = out["step"], out["duration"], out["log_interval"]
    if not _is_multiple(li, step):
        raise err("log_interval", f"{li!r} is not a whole multiple of step {step!r}")
    if not _is_multiple(dur, step):
        raise err("duration", f"{dur!r} is not a whole multiple of step {step!r}")
    if li > dur:
        raise err("log_interval", f"{li!r} is longer than the duration {dur!r}")
    ctrl = tables["controller"]
    if ctrl["tau"] is not None:  # the CL controller's
        _check_cl_rules(ctrl, step, n, err)
    for key in ("K", "agent_mass"):
        val = ctrl[key]
        if isinstance(val, tuple) and len(val) != n:
            raise err(f"controller.{key}", f"needs one value per agent ({n}), got {len(val)}")
    payload = tables["payload"]
    from coopcl.plant.vehicles import VEHICLES

    if (tables["plant"]["vehicle"], tables["plant"]["engine"]) not in VEHICLES:
        has = [e for v, e in VEHICLES if v == tables["plant"]["vehicle"]]
        raise err("plant.engine", f"{tables['plant']['engine']!r} does not run vehicle {tables['plant']['vehicle']!r} "
                  f"(engines for it: {', '.join(has)})")
    if tables["plant"]["integrator"] != "euler" and tables["plant"]["engine"] != "mujoco":
        raise err("plant.integrator", f"{tables['plant']['integrator']!r} needs plant.engine = \"mujoco\" "
                  "(PyBullet integrates by semi-implicit Euler only)")
    import importlib.util

    engine = tables["plant"]["engine"]
    if engine in ("pybullet", "mujoco") and importlib.util.find_spec(engine) is None:  # the packages' names
        install = {"mujoco": "pip install 'coopcl[mujoco]'",
                   "pybullet": "pip install pybullet, or set plant.engine = \"mujoco\""}[engine]
        raise err("plant.engine", f"{engine!r} needs the {engine} package ({install})")
    if tables["plant"]["vehicle"] == "quadrotor":
        if out["dimension"] != 3:
            raise err("dimension", "quadrotors need dimension = 3 (they fly against gravity)")
        q = tables["quadrotor"]
        if not q["omega_min"] < q["omega_max"]:
            raise err("quadrotor.omega_min", f"{q['omega_min']!r} must be below quadrotor.omega_max {q['omega_max']!r}")
        from coopcl.plant.flight import max_rotor_radius

        if q["rotor_radius"] > max_rotor_radius(q["arm_length"]):
            raise err("quadrotor.rotor_radius", f"{q['rotor_radius']!r} m: the vehicle's own rotors would overlap "
                      f"(at most arm_length / sqrt(2) = {max_rotor_radius(q['arm_length']):.4g} m)")
    elif payload["rotation"] != "locked":
        # [quadrotor] and payload.inertia are ignored by the point plant (one file can be flown by
        # both fidelities), but a rotating payload is something the point plant cannot give.
        raise err("payload.rotation", f"{payload['rotation']!r} needs plant.vehicle = \"quadrotor\"")
    vd = tables["desired_velocity"]
    if vd["profile"] == "exp_steps" and not vd["steps"]:
        raise err("desired_velocity.steps", "required with profile = \"exp_steps\": [[t0, [vx, vy, vz]], ...]")
    pc = tables["payload_change"]
    if (pc["time"] is None) != (pc["mass"] is None):
        raise err("payload_change", "needs both time and mass")
    if pc["time"] is not None and pc["time"] >= dur:
        raise err("payload_change.time", f"{pc['time']!r} is not inside the run (duration {dur!r})")
    if vd["dither_amplitude"] > 0:
        cycles = vd["dither_duration"] * vd["dither_frequency"]
        if abs(cycles - round(cycles)) > 1e-9 * max(1.0, cycles) or round(cycles) < 1:
            raise err("desired_velocity.dither_duration",
                      f"must hold a whole number of periods of dither_frequency, got {cycles:g} periods")
        if out["dimension"] == 2:
            raise err("desired_velocity.dither_amplitude", "the z dither has no effect in dimension = 2")
    if vd["profile"] == "table" and not vd["table"]:
        raise err("desired_velocity.table", "required with profile = \"table\" (a CSV of time,x,y,z)")


def _check_cl_rules(ctrl: dict, step: float, n: int, err) -> None:
    """The rules between the CL controller's keys and the step (its window ring, its stacks)."""
    tau, t_avg = ctrl["tau"], ctrl["payload_average_time"]
    if tau / step > MAX_WINDOW_STEPS + 0.5:
        raise err("controller.tau", f"{tau!r} s is {tau / step:.3g} steps of {step!r} s: at most "
                  f"{MAX_WINDOW_STEPS} steps")
    if not _is_multiple(tau, step):
        raise err("controller.tau", f"{tau!r} is not a whole multiple of step {step!r}")
    if t_avg / step > MAX_WINDOW_STEPS + 0.5:
        raise err("controller.payload_average_time", f"{t_avg!r} s is {t_avg / step:.3g} steps of {step!r} s: at "
                  f"most {MAX_WINDOW_STEPS} steps")
    window = (tau + t_avg) / step * n
    if window > MAX_WINDOW_AGENT_STEPS + 0.5:
        raise err("controller.tau", f"(tau + payload_average_time) / step x {n} agents = {window:.3g} window steps "
                  f"to hold: at most {_sci(MAX_WINDOW_AGENT_STEPS)} (the controller's memory)")
    if ctrl["dwell_time"] and ctrl["dwell_time"] < step:
        raise err("controller.dwell_time", f"{ctrl['dwell_time']!r} is shorter than one step {step!r}")
    if ctrl["gamma_max"] < max(ctrl["gamma0_agent"], ctrl["gamma0_payload"]):
        raise err("controller.gamma_max", "must be at least gamma0_agent and gamma0_payload")
    c0 = ctrl["C_hat0"]
    if isinstance(c0[0], tuple) and len(c0) != n:
        raise err("controller.C_hat0", f"needs one [x, y, z] per agent ({n}), got {len(c0)}")


def _check_controller_choice(given: dict, ctrl: dict, err) -> None:
    """Which controller runs (model, fmu, mode), and which keys that allows. The keys of the CL controller's
    parameters become None (not given) for another controller; K and agent_mass too for an FMU of the user's,
    which refuses them (they would be set on nothing)."""
    if ctrl["fmu"] is not None and "model" in given:
        raise err("controller.model", "not with controller.fmu: give one of them (the FMU is the controller)")
    if ctrl["python"] is not None:
        for key in ("fmu", "model", "mode"):
            if key in given:
                raise err(f"controller.{key}", "not with controller.python: give one of them (the Python class "
                          "is the controller)")
    if ctrl["fmu"] is not None or ctrl["python"] is not None:
        ctrl["model"] = None
    if ctrl["model"] == "cl" and ctrl["fmu"] is None:
        return
    which = (f"the FMU {ctrl['fmu']}" if ctrl["fmu"] is not None else f"the Python controller {ctrl['python']}"
             if ctrl["python"] is not None else f"model = {toml_string(ctrl['model'])}")
    if ctrl["mode"] != "fmu":
        raise err("controller.mode", f"{toml_string(ctrl['mode'])} runs the built-in CL controller without an FMU; "
                  f"this scenario's controller is {which}: use mode = \"fmu\"")
    for key in CL_ONLY_KEYS:
        if key in given:
            raise err(f"controller.{key}", f"a parameter of the built-in CL controller; this scenario's controller "
                      f"is {which}: set its parameters in [controller.parameters]")
        ctrl[key] = None
    if ctrl["fmu"] is not None or ctrl["python"] is not None:  # the user's: nothing but [controller.parameters]
        for key in _SHARED_CL_KEYS:
            if key in given:
                raise err(f"controller.{key}", f"a parameter of the built-in models; this scenario's controller is "
                          f"{which}: set its parameters in [controller.parameters]")
            ctrl[key] = None


def _table_file(value: str, base: Path | None, err) -> str:
    """desired_velocity.table: absolute (so that the scenario.toml a run writes re-runs from any folder),
    and read now (a bad table is an error before the run, not in the middle of it)."""
    tpath = _absolute(value, base)
    from .profiles import load_table

    try:
        load_table(tpath)
    except ValueError as exc:
        raise err("desired_velocity.table", str(exc)) from None
    return str(tpath)


def _fmu_file(value: str, base: Path | None, err) -> str:
    """controller.fmu: absolute, and an existing regular file now."""
    path = _absolute(value, base)
    if not path.exists():
        raise err("controller.fmu", f"no such file {path}")
    if not path.is_file():
        raise err("controller.fmu", f"{path}: is {'a folder' if path.is_dir() else 'not a regular file'}, not an FMU")
    return str(path)


def _python_spec(value: str, base: Path | None, err) -> str:
    """controller.python: "file.py:Class" with the file absolute and existing, or "package.module:Class"."""
    where, colon, name = value.rpartition(":")
    if not colon or not where or not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", name):
        raise err("controller.python", f"{value!r}: expected \"file.py:ClassName\" or \"package.module:ClassName\"")
    if not where.endswith(".py"):
        return value
    path = _absolute(where, base)
    if not path.is_file():
        raise err("controller.python", f"no such file {path}")
    return f"{path}:{name}"


def _absolute(value: str, base: Path | None) -> Path:
    path = Path(value)
    if not path.is_absolute() and base is not None:
        path = base / path
    return Path(os.path.abspath(path))


def _check_contact(c: dict, dimension: int, sub_given: dict, err) -> None:
    """The contact law's own rules on its keys (plant/contact.py): which it takes, which it needs; its defaults
    filled in (a tether without damping: 0)."""
    from coopcl.plant.contact import ContactError, law_options, make_contact

    own = law_options(c["model"])
    options = {k: v for k, v in c.items() if k not in ("model", "stiffness") and k in sub_given}
    try:
        law = make_contact(c["model"], c["stiffness"], **options)
    except ContactError as exc:
        raise err(f"contact.{exc.key}", exc.reason) from None
    for key, default in own.items():
        if c.get(key) is None:
            c[key] = default
    if dimension == 2 and not law.planar_ok:
        raise err("contact.model", f"the {c['model']!r} contact law needs dimension = 3")


def name_problem(name: str, max_len: int) -> str:
    """Why ``name`` cannot name a folder under runs/ ('' if it can).

    A name becomes a folder name (runs/NAME) and part of a study's run names: letters,
    digits, '.', '_' and '-', starting with a letter or a digit (so never '', '.', '..', a
    hidden name, an absolute path or a path with '/'), at most ``max_len`` characters.
    """
    if not isinstance(name, str) or not _NAME_RE.fullmatch(name) or len(name) > max_len:
        return (f"must be 1-{max_len} characters of letters, digits, '.', '_', '-', starting with a letter "
                f"or a digit (it names the run folder), got {name!r}")
    return ""


def _check_cl_controller(scn: Scenario, err) -> None:
    """The CL controller's own checks (controller_fmu/core.py), reported under the scenario's key: the
    declarations' bounds are checked above, this is the rest of what the C controller refuses."""
    from coopcl.controller_fmu.core import ConfigError

    from .master import controller_config

    try:
        controller_config(scn)
    except ConfigError as exc:
        name, _, reason = str(exc).partition(": ")
        raise err(_scenario_key(name, scn), reason or str(exc)) from None


def _check_controller_declaration(ctrl: dict, n: int, err) -> None:
    """An FMU's agents, and ``[controller.parameters]`` (names, types, declared bounds), against what the
    controller declares: the FMU's model description, read now, or the built-in model's declaration. The
    run refuses the same before its first step; here ``coopcl validate`` refuses them too."""
    if ctrl["python"] is not None or (ctrl["fmu"] is None and not ctrl["parameters"]):
        return  # a Python controller is made (and checked) by the run's setup, which `coopcl validate` runs too
    from .controllers import ControllerError, ParameterError, check_agents, check_parameters, describe_fmu, \
        describe_model

    try:
        desc = describe_fmu(ctrl["fmu"]) if ctrl["fmu"] is not None else describe_model(ctrl["model"], n)
        check_agents(desc, n)
    except ControllerError as exc:
        raise err("controller.fmu", str(exc)) from None
    try:
        check_parameters(desc, dict(ctrl["parameters"]), where="controller.parameters")
    except ParameterError as exc:
        raise err(exc.key, exc.reason) from None


def _scenario_key(fmu_name: str, scn) -> str:
    """The scenario key behind an FMU parameter name (agent[2].m -> agents[2].mass, payload.M_hat0 ->
    controller.M_hat0, g -> gravity, ...)."""
    if fmu_name in _CL_PARAMETERS_AT_TOP:
        return _CL_PARAMETERS_AT_TOP[fmu_name]
    if fmu_name.startswith("payload.F_d_hat0."):
        return f"controller.F_d_hat0[{'xyz'.index(fmu_name[-1])}]"
    if fmu_name == "payload.M_hat0":
        return "controller.M_hat0"
    if fmu_name.startswith("agent["):
        i = int(fmu_name[6:fmu_name.index("]")])  # agents counted from 1 in keys too
        what = fmu_name[fmu_name.index("]") + 2:]
        ctrl = scn["controller"]
        if what == "m":
            return f"controller.agent_mass[{i}]" if ctrl["agent_mass"] is not None else f"agents[{i}].mass"
        if what == "K":
            return f"controller.K[{i}]" if isinstance(ctrl["K"], (list, tuple)) else "controller.K"
        if what.startswith("C_hat0."):
            j = "xyz".index(what[-1])
            return (f"controller.C_hat0[{i}][{j}]" if isinstance(ctrl["C_hat0"][0], (list, tuple))
                    else f"controller.C_hat0[{j}]")
    return f"controller.{fmu_name}"


def _is_multiple(value: float, step: float) -> bool:
    r = value / step
    return abs(r - round(r)) <= 1e-9 * max(1.0, abs(r)) and round(r) >= 1


# ------------------------------------------------------------------ one value
def _value(table: dict, key: Key, path: str, err):
    """The resolved value of ``key`` in ``table`` (its default if not given), or a ScenarioError."""
    if key.name not in table:
        if key.required:
            raise err(path, "missing (required)")
        return _frozen(key.default)
    v = table[key.name]
    t = key.type
    if t in (STR, PATH):
        if not isinstance(v, str):
            raise err(path, f"must be a string, got {_tn(v)}")
        if key.choices and v not in key.choices:
            raise err(path, f"must be one of {', '.join(repr(o) for o in key.choices)}, got {v!r}")
        return v
    if t == BOOL:
        if not isinstance(v, bool):
            raise err(path, f"must be true or false, got {_tn(v)}")
        return v
    if t == INT:
        return _int(v, key, path, err)
    if t == FLOAT:
        return _num(v, key, path, err)
    if t == VEC3:
        return _vec3(v, key, path, err)
    if t == PER_AGENT:  # agents counted from 1 in the messages, as in the keys
        if isinstance(v, list):
            return tuple(_num(x, key, f"{path}[{i + 1}]", err) for i, x in enumerate(v))
        return _num(v, key, path, err)
    if t == PER_AGENT_VEC3:
        if isinstance(v, list) and v and isinstance(v[0], list):
            return tuple(_vec3(x, key, f"{path}[{i + 1}]", err) for i, x in enumerate(v))
        return _vec3(v, key, path, err)
    if t == AGENT_LIST:
        if not isinstance(v, list):
            raise err(path, f"must be a list of numbers, one per agent, got {_tn(v)}")
        return tuple(_num(x, key, f"{path}[{i + 1}]", err) for i, x in enumerate(v))
    if t == STEPS:
        return _steps(v, key, path, err)
    if t == STR_LIST:
        if not isinstance(v, list):
            raise err(path, f"must be a list of strings, got {_tn(v)}")
        for i, x in enumerate(v):
            if not isinstance(x, str):
                raise err(f"{path}[{i}]", f"must be a string, got {_tn(x)}")
        return tuple(v)
    if t == STR_TABLE:
        if not isinstance(v, dict):
            raise err(path, f"must be a table of names (destination = \"source\"), got {_tn(v)}")
        for name, x in v.items():
            if not isinstance(x, str):
                raise err(f"{path}.{_key_text(name)}", f"must be a signal name (a string), got {_tn(x)}")
        return FrozenMap(v)
    if t == VALUE_TABLE:
        if not isinstance(v, dict):
            raise err(path, f"must be a table of parameter names and values, got {_tn(v)}")
        for name, x in v.items():
            where = f"{path}.{_key_text(name)}"
            if isinstance(x, bool) or isinstance(x, str):
                continue
            if isinstance(x, int):
                if not -INT_MAX - 1 <= x <= INT_MAX:
                    raise err(where, f"an integer must fit in 32 bits (FMI Integer), got {x}")
            elif isinstance(x, float):
                if not math.isfinite(x):
                    raise err(where, f"must be finite, got {x!r}")
            else:
                raise err(where, f"must be a boolean, an integer, a number or a string, got {_tn(x)}")
        return FrozenMap(v)
    raise AssertionError(t)


def _int(v, key: Key, path: str, err) -> int:
    if key.choices:
        if isinstance(v, bool) or not isinstance(v, int) or v not in key.choices:
            raise err(path, f"must be one of {list(key.choices)}, got {v!r}")
        return v
    lo = -INT_MAX - 1 if key.min is None else int(key.min) + (1 if key.min_exclusive else 0)
    hi = INT_MAX if key.max is None else int(key.max) - (1 if key.max_exclusive else 0)
    if isinstance(v, bool) or not isinstance(v, int) or v < lo:
        raise err(path, f"must be an integer >= {lo}, got {v!r}")
    if v > hi:
        raise err(path, f"must be an integer <= {hi}, got {v!r}")
    return v


def _num(v, key: Key, path: str, err) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise err(path, f"must be a number, got {_tn(v)}")
    v = float(v)
    if not math.isfinite(v):
        raise err(path, f"must be finite, got {v!r}")
    lo = -REAL_LIMIT if key.min is None else key.min
    hi = REAL_LIMIT if key.max is None else key.max
    if v < lo or (key.min_exclusive and v == lo):
        raise err(path, f"must be {'>' if key.min_exclusive else '>='} {_num_text(lo)}, got {v!r}")
    if v > hi or (key.max_exclusive and v == hi):
        raise err(path, f"must be {'<' if key.max_exclusive else '<='} {_num_text(hi)}, got {v!r}")
    return v


def _vec3(v, key: Key, path: str, err) -> tuple[float, float, float]:
    if not isinstance(v, list) or len(v) != 3:
        got = f"{len(v)} entries" if isinstance(v, list) else _tn(v)
        raise err(path, f"must be a list of 3 numbers [x, y, z], got {got}")
    return tuple(_num(x, key, f"{path}[{i}]", err) for i, x in enumerate(v))


def _steps(v, key: Key, path: str, err) -> tuple:
    if not isinstance(v, list):
        raise err(path, "must be a list of [time, [vx, vy, vz]]")
    steps, last = [], -math.inf
    any_vec = Key("", VEC3)
    for i, st in enumerate(v):
        if not isinstance(st, list) or len(st) != 2:
            raise err(f"{path}[{i}]", "must be [time, [vx, vy, vz]]")
        t0 = _num(st[0], key, f"{path}[{i}][0]", err)
        if t0 <= last:
            raise err(f"{path}[{i}][0]", "step times must increase strictly")
        last = t0
        steps.append((t0, _vec3(st[1], any_vec, f"{path}[{i}][1]", err)))
    return tuple(steps)


def _tn(v) -> str:
    return {str: "a string", bool: "a boolean", int: "an integer", float: "a number", list: "a list",
            dict: "a table", type(None): "nothing"}.get(type(v), type(v).__name__)


# ------------------------------------------------------------------ dotted keys (replace, --set)
_KEY_PART = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)((?:\[\d+\])*)")


def _split_key(key: str) -> list:
    """``agents[1].mass`` -> ["agents", 1, "mass"]; ``controller.parameters.payload.M_nominal`` ->
    ["controller", "parameters", "payload.M_nominal"]; ``connections.agent[1].F.x`` -> ["connections",
    "agent[1].F.x"]. ValueError if it is not a key path."""
    if key.startswith("connections."):
        return ["connections", _unquote(key[len("connections."):])]
    if key.startswith("controller.parameters."):
        return ["controller", "parameters", _unquote(key[len("controller.parameters."):])]
    parts: list = []
    for piece in key.split("."):
        if piece.isdigit() and parts:
            parts.append(int(piece))
            continue
        m = _KEY_PART.fullmatch(piece)
        if not m:
            raise ValueError(key)
        parts.append(m.group(1))
        parts += [int(i) for i in re.findall(r"\[(\d+)\]", m.group(2))]
    return parts


def is_agent_list(path: tuple) -> bool:
    """Whether the list at this key path holds one entry per agent: ``agents``, and the [controller] keys given one
    value per agent (``controller.K``, ...). Its index in a key counts agents from 1, as the logs and the FMU's
    signals do (``agents[1]``, ``agents.1`` is agent[1], the first)."""
    return path == ("agents",) or (len(path) == 2 and path[0] == "controller" and path[1] in AGENT_LIST_KEYS)


def agent_list_index(number: int, key: str, label: str) -> int:
    """The list index of agent ``number`` (from 1) in ``key``; index 0 refused, saying what to write instead."""
    if number < 1:
        fixed = re.sub(r"(agents|K|agent_mass|C_hat0)(\.|\[)0(\]?)", r"\g<1>\g<2>1\g<3>", key, count=1)
        raise ScenarioError(f"{label}: {key}: agents are counted from 1, as in the logs and the FMU's signals "
                            f"(agent[1] is the first): write {fixed} for the first agent")
    return number - 1


def _unquote(name: str) -> str:
    if len(name) >= 2 and name[0] == name[-1] == '"':
        return name[1:-1]
    if not name:
        raise ValueError(name)
    return name


def set_keys(doc: dict, changes: Mapping[str, Any], label: str, resolved: Scenario | None = None) -> None:
    """Apply dotted keys and their values (``{"payload.mass": 2.0}``) to the scenario document ``doc`` in
    place, as if the file said so (``load_scenario``'s overrides, ``Scenario.replace``); ``label`` names
    the document in a :class:`ScenarioError`. Validates nothing beyond the key's path: :func:`resolve` does."""
    for key, value in changes.items():
        _set_key(doc, key, value, resolved, label)


def _set_key(doc: dict, key: str, value, resolved: Scenario | None, label: str) -> None:
    """Set the dotted ``key`` in the document ``doc`` (in place). A table the document does not have is
    made; a list it does not have (a vector left at its default) is taken from ``resolved`` first."""
    try:
        parts = _split_key(key)
    except ValueError:
        raise ScenarioError(f"{label}: {key}: not a key (e.g. duration, payload.mass, agents[1].drag, "
                            f"payload.disturbance[0])") from None
    value = _plain(value)
    node: Any = doc
    ref: Any = resolved.to_dict() if resolved is not None else _defaults_document()
    where = ""
    for j, part in enumerate(parts):
        last = j == len(parts) - 1
        here = where or "the scenario"
        if isinstance(part, int) and is_agent_list(tuple(parts[:j])):
            part = agent_list_index(part, key, label)
            parts[j] = part
        if isinstance(part, int):
            if not isinstance(node, list):
                raise ScenarioError(f"{label}: {where}: is not a list, it has no [{part}]")
            shown = part + 1 if is_agent_list(tuple(parts[:j])) else part
            if part >= len(node):
                raise ScenarioError(f"{label}: {where}[{shown}]: no such entry ({where} has {len(node)}"
                                    f"{', counted from 1' if shown != part else ''})")
            name = f"{where}[{shown}]"
        else:
            if not isinstance(node, dict):
                raise ScenarioError(f"{label}: {here}: is a single value, it has no {part!r}")
            name = f"{where}.{part}" if where else part
        if last:
            node[part] = value
            return
        nxt_is_index = isinstance(parts[j + 1], int)
        child = node[part] if (isinstance(part, int) or part in node) else None
        ref_child = _child(ref, part)
        if child is None:
            if nxt_is_index:
                if not isinstance(ref_child, list):
                    raise ScenarioError(f"{label}: {name}: is not a list, it has no [{parts[j + 1]}]")
                child = copy.deepcopy(ref_child)
            else:
                child = {}
            node[part] = child
        node, ref, where = child, ref_child, name


def _defaults_document() -> dict:
    """Every table's defaults, as plain values (what a key the file does not give holds)."""
    tables = {t: {k.name: _plain(k.default) for k in keys if k.default is not None} for t, keys in TABLES.items()}
    return {**{k.name: _plain(k.default) for k in TOP_KEYS if k.default is not None}, **tables}


def _child(ref, part):
    if isinstance(part, int):
        return ref[part] if isinstance(ref, list) and part < len(ref) else None
    return ref.get(part) if isinstance(ref, dict) else None


def _key_text(name: str) -> str:
    """A table key as a dotted path shows it: bare if it can be, else quoted."""
    return name if re.fullmatch(r"[A-Za-z0-9_-]+", name) else toml_string(name)


# ------------------------------------------------------------------ writing
def dumps_toml(scn: Mapping) -> str:
    """The resolved scenario as TOML (written by tomli-w): every key with its value (read back by load_scenario to
    the same scenario). Keys not given (None) are left out, and so are the [quadrotor] table and the quadrotor-only
    payload keys of a point-agent scenario (their defaults come back on loading; the file stays short)."""
    import tomli_w

    d = scn.to_dict() if hasattr(scn, "to_dict") else _plain(scn)
    doc = {k.name: d[k.name] for k in TOP_KEYS if k.name in d}
    quad = d["plant"]["vehicle"] == "quadrotor"
    for tname in TABLES:
        if tname == "quadrotor" and not quad:
            continue
        skip = () if quad else QUADROTOR_ONLY.get(tname, ())
        doc[tname] = {k: v for k, v in d[tname].items() if k not in skip}
    doc["connections"] = dict(d.get("connections", {}))
    doc["agents"] = list(d["agents"])
    return tomli_w.dumps(doc)


def toml_string(v: str) -> str:
    """A TOML basic string that reads back to ``v``: quotes, backslashes and control characters escaped.

    (JSON's escapes are TOML's, except that TOML also wants DEL escaped.)
    """
    import json

    return json.dumps(v, ensure_ascii=False).replace("\x7f", "\\u007f")


def _tv(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        return toml_string(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_tv(x) for x in v) + "]"
    raise TypeError(type(v))


# ------------------------------------------------------------------ docs/scenario.md
def reference_markdown() -> str:
    """``docs/scenario.md``: every key of every table, from the declarations (``make docs``; a test fails
    when the committed file is stale)."""
    out = ["# Scenario files", "",
           "<!-- GENERATED by `python -m coopcl.orchestrator.scenario docs/scenario.md` (make docs) from the declarations "
           "in orchestrator/scenario.py and controller_fmu/parameters.py. Do not edit. -->", "",
           "A scenario is a TOML file: top-level keys, then tables. A built-in scenario is named "
           "(`coopcl run paper-example-1`), a file is given by path; start from "
           "`orchestrator/scenarios/paper-example-1.toml`. `coopcl validate FILE` prints the scenario as resolved "
           "(every default filled in): what a run writes to its `scenario.toml`.", "",
           "A mistake is one line naming the file, the key and the reason, and exit code 2: an unknown key, a "
           "missing required key, a wrong type, a value out of its bounds, or a broken rule between keys. "
           f"Besides the bounds listed, every number must be finite and at most {_sci(REAL_LIMIT)} in "
           f"magnitude (its square stays finite), and every integer must fit in 32 bits.", "",
           "`coopcl run FILE --set KEY=VALUE` (repeatable) changes one key as if the file said so, e.g. "
           "`--set payload.mass=2.0 --set agents[1].drag=[0.1,0.1,0.1]` (agents are counted from 1, as in the logs: "
           "`agents[1]`, or `agents.1`, is `agent[1]`, the first; vector components from 0); in Python, "
           "`scenario.replace(**{\"payload.mass\": 2.0})`.", "",
           "## `extends`", "",
           "`extends = \"paper-example-1\"` (a built-in's name, or a TOML file relative to this one's folder) "
           "starts from that scenario: this file's keys are merged over it. Tables merge key by key; any other "
           "value, a list or the `[[agents]]` array, replaces the extended one's; a `[controller]` table that "
           "names its controller (`python`, `fmu` or `model`) replaces the extended one's whole. A run's "
           "`scenario.toml` is the merged scenario, complete.", "",
           "## Limits", "",
           "So that a typo cannot allocate gigabytes or run for hours (every built-in scenario is far below them):",
           "",
           "| what | at most | why |", "| --- | --- | --- |",
           f"| agents | {MAX_AGENTS} | what the controller holds |",
           f"| `duration / step` | {_sci(MAX_STEPS)} steps | 2.8 h of simulated time at 1 ms |",
           f"| `physics_substeps` | {MAX_SUBSTEPS} | a physics step of 10 ns at h = 1 ms |",
           f"| `duration / step × physics_substeps × (agents + 1)` | {_sci(MAX_BODY_STEPS)} body steps | 5-25 µs each: "
           "at most about 10-40 min of wall time |",
           f"| `(duration / log_interval + 1) × (agents + 1)` | {_sci(MAX_LOG_BODY_ROWS)} | the summary holds the log "
           "in memory: at most about 0.8 GB |",
           f"| `controller.tau / step`, `controller.payload_average_time / step` | {MAX_WINDOW_STEPS} steps | the "
           "controller's window ring |",
           f"| `(tau + payload_average_time) / step × agents` | {_sci(MAX_WINDOW_AGENT_STEPS)} | the window ring's "
           "memory: about 0.4 GB |",
           f"| `controller.stack_size` | {MAX_STACK_SIZE} | points per history stack |", "",
           "## Top level", ""]
    out += _key_table(TOP_KEYS)
    for tname, keys in TABLES.items():
        out += ["", f"## `[{tname}]`", "", _TABLE_TEXT[tname], ""]
        out += _key_table(keys, CL_ONLY_KEYS if tname == "controller" else ())
    out += ["", "## `[connections]`", "",
            "How the controller's signals meet the plant's and the reference's: by equal names, unless mapped "
            "here. Each key is a destination signal (a controller input or a plant actuator), its value the "
            "source signal that feeds it (`\"agent[1].F_applied.x\" = \"agent[1].F.x\"`). Default: no mapping.", "",
            "A key with `*` is a pattern: it maps every destination it matches, each `*` standing for a part of a "
            "name without `.`, `[` or `]`, to the source with the same parts in place of its own `*`, in the same "
            "order. Three lines wire a controller of any number of agents with names of its own:", "",
            "```toml", "[connections]", "\"ref.*\" = \"v_d.*\"                  # ref.x <- v_d.x, ...",
            "\"robot*.v.*\" = \"agent[*].vel.*\"     # robot2.v.x <- agent[2].vel.x, ...",
            "\"agent[*].F.*\" = \"robot*.force.*\"   # agent[2].F.x <- robot2.force.x, ...", "```", "",
            "A key without `*` takes precedence over a pattern. A pattern that matches nothing, or two that map "
            "the same destination, are errors. `coopcl validate` lists every controller input nothing feeds and "
            "every actuator nothing drives, one line each.", "",
            "## `[[agents]]`", "",
            f"One table per agent: at least one, at most {MAX_AGENTS} (what the controller holds). Keys, error "
            "messages and `--set` count them from 1, as the logs and the FMU's signals do: `agents[1].mass` (or "
            "`agents.1.mass`) is `agent[1]`'s, the first agent's; `agents.0...` is refused. So do the per-agent "
            "lists of `[controller]` (`controller.K[1]`).",
            ""]
    out += _key_table(AGENT_KEYS)
    return "\n".join(out) + "\n"


def _key_table(keys: tuple[Key, ...], cl_only: tuple[str, ...] = ()) -> list[str]:
    rows = ["| key | type | unit | default | bounds | description |", "| --- | --- | --- | --- | --- | --- |"]
    for k in keys:
        tag = "*CL* " if k.name in cl_only else ""
        rows.append(f"| `{k.name}` | {_type_text(k)} | {_md(k.unit)} | {_default_text(k)} | "
                    f"{_md(k.bounds_text())} | {tag}{_md(k.description)} |")
    return rows


def _type_text(k: Key) -> str:
    if k.choices:
        return " \\| ".join(f"`{_tv(c)}`" for c in k.choices)
    return _md(k.type)


def _default_text(k: Key) -> str:
    if k.required:
        return "required"
    if k.default_text:
        return _md(k.default_text)
    if k.default is None:
        return "none"
    return f"`{_tv(_plain(k.default))}`"


def _md(text: str) -> str:
    return text.replace("|", "\\|")


if __name__ == "__main__":  # python -m coopcl.orchestrator.scenario docs/scenario.md
    target = Path(sys.argv[1])
    text = reference_markdown()
    changed = not target.is_file() or target.read_text() != text
    if changed:
        target.write_text(text)
    print("updated" if changed else "up to date")
