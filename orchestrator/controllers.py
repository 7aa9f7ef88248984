"""The controller block of a run: what it declares, its parameters, and the object the master steps.

A run's controller is described before anything is instantiated (:func:`describe`): its inputs,
outputs and parameters, read from the FMU's model description (``fmpy.read_model_description``),
or from the declaration of one of coopcl's own controller models (``coopcl.controller_fmu.models``:
``cl``, the paper's concurrent-learning controller, and ``baseline``, a velocity controller without
estimation). The master connects it to the plant by those names, then :func:`open_controller`
makes the object it steps, with the parameter values of :func:`scenario_parameters` checked against
the declaration (:func:`check_parameters`).

Every controller object exposes ``step(t, h, u) -> y`` on its input and output vectors, in the order
of its description, and ``close()``:

- ``FmuController``: any FMI 2.0 or 3.0 Co-Simulation FMU, one bulk set of the inputs, one doStep and
  one get per output type per step, on ctypes buffers made once, through the FMU's C functions
  called with arguments made once;
- ``InProcessController``: the CL controller's C code without the FMI layer (the same bytes);
- ``PythonController``: the CL controller's readable reference, ``coopcl.controller_fmu.core``.

Must not: know what a signal means (the wiring is by name, the scoring in ``estimates.py``).
"""
from __future__ import annotations

import ctypes
import difflib
import hashlib
import math
import re
import shutil
import sys
import tempfile
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from coopcl.controller_fmu import parameters as P
from coopcl.controller_fmu.core import CLController, ConfigError, ControllerConfig, config_from_vector, parameter_vector
from coopcl.controller_fmu.models import MODELS

from .connections import Signal

__all__ = ["ControllerError", "ParameterError", "ParameterInfo", "ControllerDescription", "describe",
           "describe_fmu", "describe_model", "check_agents", "check_parameters", "controller_config",
           "scenario_parameters", "open_controller", "fmu_parameters", "FmuController", "InProcessController",
           "PythonController", "sha256_file", "MODES"]

MODES = ("fmu", "inprocess", "python")
_REAL = ("Real", "Float64", "Float32")
_INTEGER = ("Integer", "Enumeration", "Int8", "UInt8", "Int16", "UInt16", "Int32", "UInt32", "Int64", "UInt64")
_INT_RANGE = {"Integer": 32, "Enumeration": 32, "Int32": 32, "Int8": 8, "Int16": 16, "Int64": 64}
_AGENT = re.compile(r"agent\[(\d+)\]\.")


class ControllerError(RuntimeError):
    """The controller (FMU or core) refused a call, or cannot be loaded; the message says why."""


class ParameterError(ValueError):
    """A parameter value the controller does not accept: ``key`` (as the scenario names it) and ``reason``."""

    def __init__(self, key: str, reason: str):
        super().__init__(f"{key}: {reason}")
        self.key, self.reason = key, reason


@dataclass(frozen=True)
class ParameterInfo:
    """One settable parameter of a controller, as its declaration gives it (bounds inclusive unless said)."""

    name: str
    type: str  # FMI type name: Real/Float64, Integer/Int32/..., Boolean, String, Enumeration
    start: object = None
    min: float | None = None
    max: float | None = None
    min_exclusive: bool = False
    unit: str = ""
    description: str = ""


@dataclass(frozen=True)
class ControllerDescription:
    """What a controller declares: enough to connect it and check its parameters, before it exists.

    ``model`` is the coopcl controller model it is a build of ("cl", "baseline"), or None for any
    other FMU; ``unconnected`` the inputs its declaration allows to leave at their start values.
    """

    label: str
    model: str | None
    inputs: tuple[Signal, ...]
    input_starts: tuple[float, ...]
    outputs: tuple[Signal, ...]
    parameters: dict[str, ParameterInfo] = field(default_factory=dict)
    unconnected: tuple[str, ...] = ()
    fmu: Path | None = None
    python: object = None  # a Python controller object (orchestrator/pycontroller.py), for model None

    @property
    def agents(self) -> list[int]:
        """The agent numbers its signals and parameters name (agent[i].*), ascending."""
        names = [s.name for s in (*self.inputs, *self.outputs)] + list(self.parameters)
        return sorted({int(m.group(1)) for m in map(_AGENT.match, names) if m})

    def has_output(self, name: str) -> bool:
        return any(s.name == name for s in self.outputs)


# ---------------------------------------------------------------------- descriptions
def describe_model(model: str, n_agents: int) -> ControllerDescription:
    """The declaration of one of coopcl's controller models for N agents (what its FMU's model description says)."""
    m = MODELS[model]
    rows = m.signal_table(n_agents)
    inputs = tuple(Signal(r[0], r[3], r[2]) for r in rows if r[1] == "input")
    outputs = tuple(Signal(r[0], r[3], r[2]) for r in rows if r[1] == "output")
    params = {}
    for name, p, _i, _j in m.parameter_names(n_agents):
        params[name] = ParameterInfo(name, p.type, p.default, p.min, p.max, p.min_exclusive, p.unit, p.description)
    # The CL controller regresses on the applied forces only where a plant measures them (use_applied_force).
    unconnected = ("agent[*].F_applied.*",) if model == "cl" else ()
    return ControllerDescription(f"the built-in {model} controller", model, inputs, (0.0,) * len(inputs), outputs,
                                 params, unconnected)


def describe_fmu(path: str | Path, model: str | None = None, md=None) -> ControllerDescription:
    """An FMU's inputs, outputs and parameters, from its model description; :class:`ControllerError` if unreadable.
    ``md``: the model description, already read from ``path`` (``_model_description``)."""
    path = Path(path)
    md = _model_description(path) if md is None else md
    inputs, starts, outputs, params = [], [], [], {}
    for v in md.modelVariables:
        unit = v.unit or (v.declaredType.unit if v.declaredType is not None else None) or ""
        if v.causality == "input":
            if v.type not in _REAL:
                raise ControllerError(f"{path}: input {v.name} is of type {v.type}: coopcl feeds Real inputs only")
            inputs.append(Signal(v.name, unit, "Real"))
            starts.append(float(v.start) if v.start is not None else 0.0)
        elif v.causality == "output":
            if v.type not in (*_REAL, "Boolean"):
                raise ControllerError(f"{path}: output {v.name} is of type {v.type}: coopcl reads Real and Boolean "
                                      f"outputs only")
            outputs.append(Signal(v.name, unit, "Boolean" if v.type == "Boolean" else "Real"))
        elif v.causality in ("parameter", "structuralParameter") and v.variability != "constant":
            params[v.name] = ParameterInfo(v.name, v.type, v.start, _float_or_none(v.min), _float_or_none(v.max),
                                           False, unit, v.description or "")
    unconnected = describe_model(model, 1).unconnected if model else ()
    return ControllerDescription(str(path), model, tuple(inputs), tuple(starts), tuple(outputs), params, unconnected,
                                 fmu=path)


def describe(scn, mode: str | None = None, fmu_path: str | Path | None = None, obj=None) -> ControllerDescription:
    """The controller a resolved scenario asks for.

    ``[controller] fmu`` names any FMU (its parameters come from ``[controller.parameters]`` only);
    otherwise ``[controller] model`` is one of coopcl's ("cl" by default), run as its cached native FMU
    or, for "cl", in-process or as the Python reference (``mode``). ``fmu_path`` runs that file instead
    of the scenario's: another build of the same controller (the CLI's ``--fmu``). ``[controller] python``, or
    ``obj`` (a Python controller object or class, mode "object"): a Python controller (``pycontroller``).
    """
    c = scn["controller"]
    if obj is not None or mode == "object" or (mode is None and c.get("python")):
        from .pycontroller import describe_object, load_class, make_object

        factory = obj if obj is not None else load_class(c["python"])
        return describe_object(make_object(factory, c.get("parameters"), scn))
    mode = mode or c["mode"]
    foreign = c.get("fmu")
    model = None if foreign else c.get("model", "cl")
    if mode not in MODES:
        raise ControllerError(f"controller mode: must be one of {', '.join(MODES)}, got {mode!r}")
    if mode != "fmu" and model != "cl":
        raise ControllerError(f"controller mode {mode!r}: only for the built-in cl controller; this scenario's is "
                              f"{foreign or model}")
    if mode == "fmu" and fmu_path is not None:
        return describe_fmu(fmu_path, model)
    if foreign:
        return describe_fmu(foreign)
    return describe_model(model, len(scn["agents"]))


def check_agents(desc: ControllerDescription, n: int) -> None:
    """Refuse a controller made for another number of agents than the scenario's (before the run)."""
    agents = desc.agents
    if agents and agents != list(range(1, n + 1)):
        k = agents[-1]
        raise ControllerError(f"{desc.label}: an FMU for {k} agent{'s' if k != 1 else ''}, the scenario has {n}"
                              if agents == list(range(1, k + 1))
                              else f"{desc.label}: its variables name the agents {agents}, the scenario has 1 to {n}")


def _model_description(path: Path):
    from fmpy import read_model_description

    if not path.is_file():
        raise ControllerError(f"{path}: no such FMU file")
    if not zipfile.is_zipfile(path):
        raise ControllerError(f"{path}: not an FMU (not a zip archive)")
    _check_fmi_version(path)
    try:
        md = read_model_description(str(path), validate=False)
    except Exception as exc:  # fmpy raises bare Exceptions for a bad archive or XML
        raise ControllerError(f"{path}: not a readable FMU ({exc})") from None
    if md.coSimulation is None:
        raise ControllerError(f"{path}: not a co-simulation FMU")
    _check_variables(path, md)
    _check_binary(path, md)
    return md


def _check_binary(path: Path, md) -> None:
    """Refuse an ELF binary cut short (a truncated download or copy): the loader maps it whole and the
    process dies of SIGBUS on the first page past the end, with no message. Other platforms' binaries and
    an FMU without one are left to the loader, which reports them."""
    import struct

    ident = md.coSimulation.modelIdentifier
    names = [f"binaries/linux64/{ident}.so", f"binaries/x86_64-linux/{ident}.so"]
    try:
        with zipfile.ZipFile(path) as z:
            member = next((n for n in names if n in z.namelist()), None)
            data = z.read(member) if member else b""
    except (zipfile.BadZipFile, OSError, RuntimeError) as exc:
        raise ControllerError(f"{path}: not a readable FMU ({exc})") from None
    if data[:4] != b"\x7fELF" or data[4:6] != b"\x02\x01":  # only 64-bit little-endian ELF is checked
        return
    end = 64
    try:
        phoff, = struct.unpack_from("<Q", data, 32)
        phentsize, phnum = struct.unpack_from("<HH", data, 54)
        end = max(end, phoff + phentsize * phnum)
        for k in range(phnum):
            p_type, _flags, p_offset, _va, _pa, p_filesz = struct.unpack_from("<IIQQQQ", data, phoff + k * phentsize)
            if p_type == 1:  # PT_LOAD
                end = max(end, p_offset + p_filesz)
    except struct.error:
        end = len(data) + 1
    if end > len(data):
        raise ControllerError(f"{path}: {member} is cut short ({len(data)} bytes, its header asks for {end}): not a "
                              f"loadable library")


def _check_fmi_version(path: Path) -> None:
    """Refuse, before fmpy parses it, a model description of an FMI version coopcl does not run (1.0)."""
    import xml.etree.ElementTree as ET

    try:
        with zipfile.ZipFile(path) as z, z.open("modelDescription.xml") as fh:
            for _event, elem in ET.iterparse(fh, events=("start",)):
                version = elem.get("fmiVersion")  # the root element's
                break
    except KeyError:
        raise ControllerError(f"{path}: not an FMU (no modelDescription.xml)") from None
    except (ET.ParseError, zipfile.BadZipFile, OSError) as exc:
        raise ControllerError(f"{path}: modelDescription.xml is not readable XML ({exc})") from None
    if version is None or not (version == "2.0" or version.startswith("3.")):
        raise ControllerError(f"{path}: modelDescription.xml: fmiVersion {version or '(none)'}: coopcl runs FMI 2.0 "
                              f"and 3.0 co-simulation FMUs")


def _check_variables(path: Path, md) -> None:
    """Contradictions in a model description that fmpy reads without complaint: two variables of one name;
    two inputs or parameters on one value reference (FMI 2.0 aliases share one only among other variables;
    FMI 3.0 gives every variable its own)."""
    seen: dict[str, int] = {}
    refs: dict[tuple, str] = {}
    fmi3 = md.fmiVersion.startswith("3")
    for v in md.modelVariables:
        if v.name in seen:
            raise ControllerError(f"{path}: modelDescription.xml: the variable name {v.name} appears twice")
        seen[v.name] = v.valueReference
        if fmi3 or v.causality in ("input", "parameter", "structuralParameter"):
            key = (v.valueReference,) if fmi3 else (v.type, v.valueReference)
            if key in refs and (fmi3 or refs[key] != v.name):
                raise ControllerError(f"{path}: modelDescription.xml: {v.name} and {refs[key]} have one value "
                                      f"reference, {v.valueReference}")
            refs[key] = v.name


def _float_or_none(v) -> float | None:
    return None if v is None else float(v)


# ---------------------------------------------------------------------- parameters
def controller_config(scn, use_applied_force: bool = False) -> ControllerConfig:
    """The CL controller's parameters for a resolved scenario (it never sees the truth).

    ``use_applied_force``: whether the plant's applied forces feed the controller's inputs
    agent[i].F_applied (then the scenario's ``controller.use_applied_force`` decides).
    """
    c = scn["controller"]
    n = len(scn["agents"])
    masses = c["agent_mass"] if c["agent_mass"] is not None else [a["mass"] for a in scn["agents"]]
    cfg = ControllerConfig(
        n_agents=n, agent_mass=_plain(masses), K=_plain(c["K"]), C_hat0=_plain(c["C_hat0"]),
        F_d_hat0=_plain(c["F_d_hat0"]), M_hat0=c["M_hat0"], g=scn["gravity"], dimension=scn["dimension"],
        step=scn["step"],
    )
    for key in ("mu_agent", "mu_payload", "k_agent", "k_payload", "alpha_agent", "alpha_payload", "beta_agent",
                "beta_payload", "gamma0_agent", "gamma0_payload", "gamma_max", "tau", "stack_size", "dwell_time",
                "t_collect", "cl_enabled", "quadrature", "change_rel", "change_abs", "change_window",
                "change_arm_time", "acceleration_feedforward", "setpoint_ramp_time_constant", "payload_average_time",
                "cl_coupling"):
        setattr(cfg, key, c[key])
    cfg.use_applied_force = bool(c["use_applied_force"] and use_applied_force)
    cfg.validate()
    return cfg


def _plain(v):
    """Lists (and tuples) as fresh lists, recursively: the config never shares the scenario's objects."""
    return [_plain(x) for x in v] if isinstance(v, (list, tuple)) else v


def fmu_parameters(config: ControllerConfig) -> dict[str, float | int | bool]:
    """Every CL FMU parameter's value for this configuration, by FMU name, typed as the FMU declares it."""
    out = {}
    for (name, p, _i, _j), v in zip(P.parameter_names(config.n_agents), parameter_vector(config)):
        out[name] = bool(v) if p.type == "Boolean" else (int(v) if p.type == "Integer" else float(v))
    return out


def scenario_parameters(scn, desc: ControllerDescription, connected: set[str] = frozenset()) -> dict:
    """The parameter values a scenario gives its controller, by name, checked against its declaration.

    A coopcl model takes its values from the scenario's typed keys (the CL controller all of
    ``[controller]``; the baseline the gravity, step, agent masses and gains); then
    ``[controller.parameters]`` sets any parameter by its FMU name. ``connected``: the names of the
    controller inputs the wiring feeds. :class:`ParameterError` names the scenario key at fault.
    """
    values: dict = {}
    if desc.python is not None:  # a Python controller took [controller.parameters] in its constructor
        return values
    n = len(scn["agents"])
    c = scn["controller"]
    if desc.model == "cl":
        applied = any(name.startswith("agent[") and ".F_applied." in name for name in connected)
        values = fmu_parameters(controller_config(scn, use_applied_force=applied))
    elif desc.model == "baseline":
        masses = c["agent_mass"] if c["agent_mass"] is not None else [a["mass"] for a in scn["agents"]]
        K = c["K"] if isinstance(c["K"], (list, tuple)) else [c["K"]] * n
        values = {"g": float(scn["gravity"]), "step": float(scn["step"])}
        for i in range(n):
            values[f"agent[{i + 1}].m"] = float(masses[i])
            values[f"agent[{i + 1}].K"] = float(K[i])
    given = dict(c.get("parameters") or {})
    for name in given:  # one source of truth: what a typed key sets is set there
        if name in values:
            key = f'controller.parameters."{name}"' if not re.fullmatch(r"[A-Za-z0-9_-]+", name) else \
                f"controller.parameters.{name}"
            raise ParameterError(key, f"is set by the scenario's {_typed_source(name, c)} (here "
                                      f"{_shown(values[name])}): give each value in one place, there")
    values.update(check_parameters(desc, given, where="controller.parameters"))
    return values


def _typed_source(name: str, c) -> str:
    """The scenario key a coopcl model's parameter ``name`` is set from, for a message."""
    m = re.fullmatch(r"agent\[(\d+)\]\.(m|K|C_hat0)(\.[xyz])?", name)
    if m:
        return {"m": f"agents[{m[1]}].mass (or controller.agent_mass)", "K": "controller.K",
                "C_hat0": "controller.C_hat0"}[m[2]]
    if name.startswith("payload.") and name.split(".")[1] in c:
        return f"controller.{name.split('.')[1]}"
    return {"step": "step", "g": "gravity", "dimension": "dimension"}.get(name) or (
        f"controller.{name}" if name in c else "keys")


def _shown(v) -> str:
    """A value as the scenario file writes it: 0.001, 10, true (never a numpy repr)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)) or hasattr(v, "dtype"):
        f = float(v)
        return str(int(f)) if f.is_integer() and abs(f) < 1e15 and not isinstance(v, float) else f"{f:g}"
    return repr(v)


def check_parameters(desc: ControllerDescription, values: dict, where: str = "controller.parameters",
                     bounds: bool = True) -> dict:
    """``values`` (parameter name -> value) typed as the controller declares them; :class:`ParameterError`
    for a name it does not have, a value of the wrong type, or (``bounds``) a non-finite one or one
    outside its declared min/max."""
    out = {}
    for name, value in values.items():
        key = f'{where}."{name}"' if not re.fullmatch(r"[A-Za-z0-9_-]+", name) else f"{where}.{name}"
        info = desc.parameters.get(name)
        if info is None:
            raise ParameterError(key, _unknown_parameter(desc, name))
        out[name] = _typed_value(info, value, key, desc.label, bounds)
    return out


def _unknown_parameter(desc: ControllerDescription, name: str) -> str:
    for kind, signals in (("an input", desc.inputs), ("an output", desc.outputs)):
        if any(s.name == name for s in signals):
            return f"{kind} of {desc.label}, not a parameter"
    near = difflib.get_close_matches(name, list(desc.parameters), n=3)
    hint = f"; did you mean {', '.join(near)}?" if near else ""
    names = list(desc.parameters)
    listing = ", ".join(names[:8]) + (f", ... ({len(names)} in all)" if len(names) > 8 else "")
    return f"{desc.label} has no parameter of this name (it has {listing or 'none'}){hint}"


def _typed_value(info: ParameterInfo, value, key: str, label: str, bounds: bool = True):
    t = info.type
    if t == "Boolean":
        if not isinstance(value, bool):
            raise ParameterError(key, f"a Boolean parameter of {label}: must be true or false, got {value!r}")
        return value
    if t == "String":
        if not isinstance(value, str):
            raise ParameterError(key, f"a String parameter of {label}: must be a string, got {value!r}")
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ParameterError(key, f"a {t} parameter of {label}: must be a number, got {value!r}")
    if t in _INTEGER:
        if isinstance(value, float) and not value.is_integer():
            raise ParameterError(key, f"an {t} parameter of {label}: must be an integer, got {value!r}")
        value = int(value)
        bits = _INT_RANGE.get(t)
        lo, hi = ((-(2 ** (bits - 1)), 2 ** (bits - 1) - 1) if bits else (0, 2 ** int(t[4:]) - 1))
        if not lo <= value <= hi:
            raise ParameterError(key, f"does not fit the parameter's {t} type ({lo} to {hi}), got {value}")
    elif t in _REAL:
        value = float(value)
    else:
        raise ParameterError(key, f"a {t} parameter of {label}: coopcl does not set parameters of this type")
    if not bounds:
        return value
    if not math.isfinite(value):
        raise ParameterError(key, f"must be finite, got {value!r}")
    if info.min is not None and (value <= info.min if info.min_exclusive else value < info.min):
        raise ParameterError(key, f"must be {'>' if info.min_exclusive else '>='} {P._g(info.min)} (the "
                                  f"parameter's declared minimum), got {P._g(value)}")
    if info.max is not None and value > info.max:
        raise ParameterError(key, f"must be <= {P._g(info.max)} (the parameter's declared maximum), got "
                                  f"{P._g(value)}")
    return value


# ---------------------------------------------------------------------- opening
def open_controller(desc: ControllerDescription, parameters: dict, mode: str = "fmu",
                    n_agents: int | None = None, instance_name: str = "controller"):
    """The object the master steps for ``desc`` with these parameter values: (controller, FMU path or None).

    A coopcl model without an FMU file of its own runs as its cached native FMU (built on first use); a Python
    controller (``desc.python``, mode "object") as itself.
    """
    if desc.python is not None:
        from .pycontroller import ObjectController

        return ObjectController(desc), None
    if mode == "fmu":
        path = desc.fmu
        if path is None:
            from coopcl.controller_fmu.build import BuildError, cached_fmu

            try:
                path = cached_fmu(n_agents, model=desc.model)
            except BuildError as exc:
                raise ControllerError(str(exc)) from None
        ctl = FmuController(path, parameters, instance_name, n_agents=n_agents)
        if desc.fmu is None and (ctl.inputs != desc.inputs or ctl.outputs != desc.outputs):
            ctl.close()
            raise ControllerError(f"{path}: its signals are not those of {desc.label} (a stale cached build?)")
        return ctl, Path(path)
    vector = [float(parameters[name]) for name, _p, _i, _j in P.parameter_names(n_agents)]
    if mode == "inprocess":
        return InProcessController(n_agents, vector), None
    if mode == "python":
        return PythonController(config_from_vector(n_agents, vector)), None
    raise ControllerError(f"controller mode: must be one of {', '.join(MODES)}, got {mode!r}")


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


class InProcessController:
    """The C controller in this process (``coopcl.controller_fmu.native``), from its parameter vector."""

    kind = "inprocess"

    def __init__(self, n_agents: int, vector: list[float]):
        from coopcl.controller_fmu.build import BuildError
        from coopcl.controller_fmu.native import NativeController, NativeError

        try:
            self.core = NativeController(n_agents, vector)
        except (NativeError, BuildError) as exc:
            raise ControllerError(str(exc)) from None
        self._error = NativeError

    def step(self, t: float, h: float, u: np.ndarray) -> np.ndarray:
        try:
            return self.core.step(t, h, u)
        except self._error as exc:
            raise ControllerError(f"controller at t={t!r}: {exc}") from None

    def close(self) -> None:
        pass

    def c_calls(self) -> dict:
        """For a loop in C (orchestrator/cloop.c): cl_step's address and its arguments' buffers."""
        core = self.core
        return {"kind": "cl", "instance": core._mem.ctypes.data, "step": ctypes.cast(core._step, ctypes.c_void_p).value,
                "u": core._u, "y": core._y, "why": core._why, "why_len": len(core._why), "core": core}


class PythonController:
    """The readable Python reference (``coopcl.controller_fmu.core``)."""

    kind = "python"

    def __init__(self, config: ControllerConfig):
        try:
            self.core = CLController(config)
        except ConfigError as exc:
            raise ControllerError(str(exc)) from None

    def step(self, t: float, h: float, u: np.ndarray) -> np.ndarray:
        try:
            return self.core.step(t, h, u)
        except ValueError as exc:
            raise ControllerError(f"controller at t={t!r}: {exc}") from None

    def close(self) -> None:
        pass


# The FMI C functions of the hot path, by name, in the order: set the Real inputs, doStep, get the Real outputs,
# get the Boolean outputs (their prototypes: FMI 2.0 fmi2FunctionTypes.h, FMI 3.0 fmi3FunctionTypes.h).
_FMI2_HOT = ("fmi2SetReal", "fmi2DoStep", "fmi2GetReal", "fmi2GetBoolean")
_FMI3_HOT = ("fmi3SetFloat64", "fmi3DoStep", "fmi3GetFloat64", "fmi3GetBoolean")


def fmu_binary(unzipdir: str | Path, model_identifier: str, fmi_version: int) -> Path:
    """The shared library of an unpacked FMU for this platform (FMI 2.0: ``binaries/linux64/``; FMI 3.0:
    ``binaries/x86_64-linux/``)."""
    import fmpy

    folder = f"{fmpy.platform}" if fmi_version == 2 else fmpy.platform_tuple
    return Path(unzipdir, "binaries", folder, model_identifier + fmpy.sharedLibraryExtension).resolve()


def _close_library(lib: ctypes.CDLL) -> None:
    """Give back one reference to a library opened with ctypes (the counterpart of dlopen: ctypes has none)."""
    if sys.platform.startswith("win"):
        free = ctypes.WinDLL("kernel32").FreeLibrary
    else:
        free = ctypes.CDLL(None).dlclose
    free.argtypes = [ctypes.c_void_p]
    free(lib._handle)  # ``_handle``: the documented attribute of a ctypes library, its system handle


class FmuController:
    """A controller FMU (FMI 2.0 or 3.0 Co-Simulation), loaded with fmpy, stepped through its own C functions.

    ``parameters``: values by variable name (or a CL :class:`ControllerConfig`), set in initialisation
    mode with the types the model description declares. ``inputs`` and ``outputs`` are its Real inputs
    and its Real and Boolean outputs, in model-description order: the order of ``step``'s vectors.
    ``n_agents``: refuse an FMU whose variables name other agents. Every failure to load or initialise
    it is a :class:`ControllerError` naming the file and, where the FMU said why, its own message; the
    temporary folder it is unpacked into never outlives the object (nor a failed construction).
    """

    kind = "fmu"

    def __init__(self, fmu_path: str | Path, parameters: dict | ControllerConfig, instance_name: str = "controller",
                 n_agents: int | None = None):
        self.path = Path(fmu_path)
        self.messages: list[str] = []
        self._tmp = None
        self._alive = False
        self.fmu = None
        self._lib = None
        if isinstance(parameters, ControllerConfig):
            n_agents = parameters.n_agents if n_agents is None else n_agents
            parameters = fmu_parameters(parameters)
        try:
            self._load(dict(parameters), instance_name, n_agents)
        except ControllerError:
            self.close()
            raise
        except Exception as exc:  # fmpy raises bare Exceptions; never let one out as a traceback
            self.close()
            raise ControllerError(f"{self.path}: cannot load the FMU: {self._last_message(str(exc))}") from None

    # ------------------------------------------------------------------ loading
    def _load(self, parameters: dict, instance_name: str, n_agents: int | None) -> None:
        from fmpy import extract

        md = _model_description(self.path)
        desc = describe_fmu(self.path, md=md)  # the file read once
        if n_agents is not None:
            check_agents(desc, n_agents)
        self.inputs, self.outputs = desc.inputs, desc.outputs
        try:
            # names and types; the values' bounds are the FMU's to check (the scenario's were checked before)
            self.parameters = check_parameters(desc, parameters, where="parameter", bounds=False)
        except ParameterError as exc:
            raise ControllerError(f"{self.path}: {exc}") from None
        self.fmi_version = 3 if md.fmiVersion.startswith("3") else 2
        by_name = {v.name: v for v in md.modelVariables}
        self._tmp = tempfile.mkdtemp(prefix="coopcl_fmu_")
        try:
            unzipdir = extract(str(self.path), unzipdir=self._tmp)
        except Exception as exc:
            raise ControllerError(f"{self.path}: cannot unpack the FMU ({exc})") from None
        self._md, self._unzipdir = md, unzipdir
        ins = [s.name for s in self.inputs]
        outs = [s.name for s in self.outputs]
        if self.fmi_version == 2:
            self._load2(md, unzipdir, instance_name, by_name, ins, outs)
        else:
            self._load3(md, unzipdir, instance_name, by_name, ins, outs)

    def _typed_parameters(self, by_name):
        def vr_values(types):
            return [(by_name[k].valueReference, v) for k, v in self.parameters.items() if by_name[k].type in types]

        return (vr_values(_REAL), vr_values(("Integer", "Enumeration", "Int32")), vr_values(("Boolean",)),
                vr_values(("String",)))

    def _buffers(self, by_name, ins, outs) -> None:
        """The ctypes buffers of the hot path, made once: the inputs (``input_buffer``: a caller may write u
        there itself and skip a copy) and the outputs, which fmi*GetFloat64 writes straight into ``y`` when
        the Real outputs come first (coopcl's FMUs); Boolean outputs are copied into their slots of ``y``."""
        self._n_in, self._n_out = len(ins), len(outs)
        self._vr_in = (ctypes.c_uint * max(len(ins), 1))(*[by_name[s].valueReference for s in ins])
        self._buf_in = (ctypes.c_double * max(len(ins), 1))()
        self._np_in = np.ctypeslib.as_array(self._buf_in)[:len(ins)]
        self.input_buffer = self._np_in
        real_idx = [j for j, s in enumerate(outs) if by_name[s].type in _REAL]
        bool_idx = [j for j, s in enumerate(outs) if by_name[s].type == "Boolean"]
        self._real_idx, self._bool_idx = np.array(real_idx, dtype=int), np.array(bool_idx, dtype=int)
        self._vr_out = (ctypes.c_uint * max(len(real_idx), 1))(*[by_name[outs[j]].valueReference for j in real_idx])
        self._buf_y = (ctypes.c_double * max(len(outs), 1))()
        self._y = np.ctypeslib.as_array(self._buf_y)[:len(outs)]
        self._contiguous = real_idx == list(range(len(real_idx)))
        self._buf_out = self._buf_y if self._contiguous else (ctypes.c_double * max(len(real_idx), 1))()
        self._np_out = np.ctypeslib.as_array(self._buf_out)[:len(real_idx)]
        self._vr_bool = (ctypes.c_uint * max(len(bool_idx), 1))(*[by_name[outs[j]].valueReference for j in bool_idx])
        bool_t = ctypes.c_int if self.fmi_version == 2 else ctypes.c_bool
        self._buf_bool = (bool_t * max(len(bool_idx), 1))()
        self._np_bool = np.ctypeslib.as_array(self._buf_bool)[:len(bool_idx)]
        # Boolean outputs in one block (coopcl's: one, last) take a slice assignment, not a fancy one
        block = bool_idx and bool_idx == list(range(bool_idx[0], bool_idx[0] + len(bool_idx)))
        self._bool_at = slice(bool_idx[0], bool_idx[0] + len(bool_idx)) if block else self._bool_idx

    def _logger_text(self, message: bytes | str | None) -> None:
        text = message.decode("utf-8", "replace") if isinstance(message, bytes) else (message or "")
        self.messages.append(text.replace("%%", "%") if self.fmi_version == 2 else text)

    def _load2(self, md, unzipdir, instance_name, by_name, ins, outs) -> None:
        from fmpy.fmi2 import (FMU2Slave, calloc, fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                               fmi2CallbackFunctions, fmi2CallbackLoggerTYPE, free)

        def logger(component, instance, status, category, message):
            # fmpy's addLoggerProxy is not used: it keeps one logger for the whole process, so a second
            # FmuController would get the first one's messages.
            self._logger_text(message)

        self._cb = fmi2CallbackFunctions()  # kept as long as the instance: the FMU holds pointers into it
        self._cb.logger = fmi2CallbackLoggerTYPE(logger)
        self._cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        self._cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        self.fmu = FMU2Slave(guid=md.guid, unzipDirectory=unzipdir, modelIdentifier=md.coSimulation.modelIdentifier,
                             instanceName=instance_name)
        self.fmu.instantiate(callbacks=self._cb, loggingOn=False)
        self._alive = True
        reals, ints, bools, strings = self._typed_parameters(by_name)
        fmu = self.fmu
        self._call(lambda: fmu.setupExperiment(startTime=0.0), "fmi2SetupExperiment")
        self._call(lambda: fmu.enterInitializationMode(), "fmi2EnterInitializationMode")
        for setter, name, pairs in ((fmu.setReal, "fmi2SetReal", reals), (fmu.setInteger, "fmi2SetInteger", ints),
                                    (fmu.setBoolean, "fmi2SetBoolean", bools), (fmu.setString, "fmi2SetString",
                                                                                strings)):
            if pairs:
                self._call(lambda: setter([r for r, _ in pairs], [v for _, v in pairs]), name)
        self._call(lambda: fmu.exitInitializationMode(), "fmi2ExitInitializationMode")
        self._buffers(by_name, ins, outs)
        self._hot_path(self.fmu.component, _FMI2_HOT)
        self._step_args = (self._comp, self._t, self._h, ctypes.c_int(1))  # noSetFMUStatePriorToCurrentPoint
        self._set_args = (self._comp, self._vr_in, ctypes.c_size_t(self._n_in), self._buf_in)
        self._get_args = (self._comp, self._vr_out, ctypes.c_size_t(len(self._real_idx)), self._buf_out)
        self._get_bool_args = (self._comp, self._vr_bool, ctypes.c_size_t(len(self._bool_idx)), self._buf_bool)
        self._names = _FMI2_HOT

    def _load3(self, md, unzipdir, instance_name, by_name, ins, outs) -> None:
        from fmpy.fmi3 import FMU3Slave

        def logger(env, status, category, message):
            self._logger_text(message)

        self.fmu = FMU3Slave(guid=md.guid, unzipDirectory=unzipdir, modelIdentifier=md.coSimulation.modelIdentifier,
                             instanceName=instance_name)
        fmu = self.fmu
        try:
            fmu.instantiate(loggingOn=False, logMessage=logger)
        except Exception:
            raise ControllerError(f"{self.path}: fmi3InstantiateCoSimulation failed: {self._last_message()}") from None
        self._alive = True
        reals, ints, bools, strings = self._typed_parameters(by_name)
        self._call(lambda: fmu.enterInitializationMode(startTime=0.0), "fmi3EnterInitializationMode")
        for setter, name, pairs in ((fmu.setFloat64, "fmi3SetFloat64", reals), (fmu.setInt32, "fmi3SetInt32", ints),
                                    (fmu.setBoolean, "fmi3SetBoolean", bools),
                                    (fmu.setString, "fmi3SetString", strings)):
            if pairs:
                self._call(lambda: setter([r for r, _ in pairs], [v for _, v in pairs]), name)
        self._call(lambda: fmu.exitInitializationMode(), "fmi3ExitInitializationMode")
        self._buffers(by_name, ins, outs)
        self._hot_path(fmu.component, _FMI3_HOT)
        inst = self._comp
        self._flags = [ctypes.c_bool(False) for _ in range(3)]
        self._last_time = ctypes.c_double(0.0)
        n_in, n_real, n_bool = (ctypes.c_size_t(k) for k in (self._n_in, len(self._real_idx), len(self._bool_idx)))
        self._set_args = (inst, self._vr_in, n_in, self._buf_in, n_in)
        self._step_args = (inst, self._t, self._h, ctypes.c_bool(True), *[ctypes.byref(x) for x in self._flags],
                           ctypes.byref(self._last_time))
        self._get_args = (inst, self._vr_out, n_real, self._buf_out, n_real)
        self._get_bool_args = (inst, self._vr_bool, n_bool, self._buf_bool, n_bool)
        self._names = _FMI3_HOT

    def _hot_path(self, component, functions) -> None:
        """The step's C functions from coopcl's own ``ctypes.CDLL`` of the FMU's binary (the library fmpy
        loaded: the same handle), by name. Their prototypes declare the return type only: the arguments are
        ctypes objects of the C types, made once (t and h are written into two c_double), and converting them
        through ``argtypes`` would cost about as much as the call (measured: 33 against 46 µs per step, FMI 2,
        N = 2; bench/README.md). ``PYFUNCTYPE`` keeps the GIL across the call (cheaper; the FMU's logger
        callback takes it again re-entrantly)."""
        md = self._md
        self._lib = ctypes.CDLL(str(fmu_binary(self._unzipdir, md.coSimulation.modelIdentifier, self.fmi_version)))
        self._comp = ctypes.c_void_p(component)
        self._t, self._h = ctypes.c_double(0.0), ctypes.c_double(0.0)
        prototype = ctypes.PYFUNCTYPE(ctypes.c_int)
        self._fast_set, self._fast_step, self._fast_get, self._fast_get_bool = (
            prototype((name, self._lib)) for name in functions)

    def _call(self, fn, name: str) -> None:
        try:
            fn()
        except Exception:
            raise ControllerError(f"{self.path}: {name} failed: {self._last_message()}") from None

    def _last_message(self, fallback: str = "") -> str:
        """The FMU's own explanation: pythonfmu's generic wrapper text only when there is nothing else."""
        own = [m for m in self.messages if not m.startswith("Fatal py exception")]
        if own:
            return own[-1]
        return self.messages[-1] if self.messages else (fallback or "no message from the FMU")

    # ------------------------------------------------------------------ stepping
    def step(self, t: float, h: float, u: np.ndarray) -> np.ndarray:
        """Set the inputs u, doStep(t, h), return the outputs: an array this object overwrites at the next step
        (copy it to keep it). ``u`` may be ``input_buffer`` itself, already filled."""
        if self._n_in:
            if u is not self._np_in:
                self._np_in[...] = u
            if self._fast_set(*self._set_args) > 1:
                raise ControllerError(f"{self._names[0]} failed at t={t!r}: {self._last_message()}")
        self._t.value = t
        self._h.value = h
        if self._fast_step(*self._step_args) > 1:
            raise ControllerError(f"{self._names[1]} failed at t={t!r}: {self._last_message()}")
        if len(self._real_idx) and self._fast_get(*self._get_args) > 1:
            raise ControllerError(f"{self._names[2]} failed at t={t!r}: {self._last_message()}")
        y = self._y
        if not self._contiguous:
            y[self._real_idx] = self._np_out
        if len(self._bool_idx):
            if self._fast_get_bool(*self._get_bool_args) > 1:
                raise ControllerError(f"{self._names[3]} failed at t={t!r}: {self._last_message()}")
            y[self._bool_at] = self._np_bool
        return y

    def c_calls(self) -> dict | None:
        """For a loop in C (orchestrator/cloop.c): the instance, the addresses of the set, doStep and get
        functions the hot path calls, the value-reference arrays and the buffers; None once closed."""
        if not self._alive:
            return None
        address = lambda fn: ctypes.cast(fn, ctypes.c_void_p).value  # noqa: E731
        return {"kind": f"fmi{self.fmi_version}", "instance": self._set_args[0].value,
                "set": address(self._fast_set), "step": address(self._fast_step), "get": address(self._fast_get),
                "get_bool": address(self._fast_get_bool), "vr_in": self._vr_in, "vr_real": self._vr_out,
                "vr_bool": self._vr_bool, "u": self._np_in, "y": self._y, "real_buf": self._buf_out,
                "contiguous": self._contiguous, "real_at": self._real_idx, "bool_at": self._bool_idx,
                "bool_buf": self._buf_bool, "last_time": getattr(self, "_last_time", None), "names": self._names}

    def _closed(self, *args):
        raise ControllerError(f"{self.path}: the FMU instance is closed")

    def close(self) -> None:
        # The raw pointers outlive the instance and fmpy's library handle: a step after close must not call them.
        self._fast_set = self._fast_step = self._fast_get = self._fast_get_bool = self._closed
        if self._alive:
            self._alive = False
            for name in ("terminate", "freeInstance"):
                try:
                    getattr(self.fmu, name)()
                except Exception:
                    pass
        if self._lib is not None:
            _close_library(self._lib)
            self._lib = None
        if self._tmp:
            shutil.rmtree(self._tmp, ignore_errors=True)
            self._tmp = None

    def __del__(self):  # pragma: no cover - best effort
        try:
            self.close()
        except Exception:
            pass
