"""The pythonfmu flavour of the controller FMU (coopcl build-fmu --python): the Python reference core.py
behind pythonfmu, for a researcher who changes it. Self-describing, the same bytes as --controller python,
stateful, several instances per process, and fmi2Error (never a silent NaN) for bad calls through coopcl's
status shim, with the shim's fast path for inputs and outputs."""
import contextlib
import ctypes
import os

import numpy as np
import pytest

from conftest import excited_inputs
from coopcl.controller_fmu import parameters as P
from coopcl.controller_fmu.build import UNITS, cached_fmu
from coopcl.controller_fmu.core import CLController, ControllerConfig, parameter_vector
from coopcl.orchestrator.controllers import ControllerError, FmuController, fmu_binary


_VP, _VR, _N = ctypes.c_void_p, ctypes.POINTER(ctypes.c_uint), ctypes.c_size_t
_FMI2_ARGTYPES = {  # fmi2FunctionTypes.h
    "fmi2SetReal": (_VP, _VR, _N, ctypes.POINTER(ctypes.c_double)),
    "fmi2GetReal": (_VP, _VR, _N, ctypes.POINTER(ctypes.c_double)),
    "fmi2GetInteger": (_VP, _VR, _N, ctypes.POINTER(ctypes.c_int)),
    "fmi2SetInteger": (_VP, _VR, _N, ctypes.POINTER(ctypes.c_int)),
    "fmi2SetBoolean": (_VP, _VR, _N, ctypes.POINTER(ctypes.c_int)),
    "fmi2DoStep": (_VP, ctypes.c_double, ctypes.c_double, ctypes.c_int),
    "fmi2ExitInitializationMode": (_VP,), "fmi2Reset": (_VP,),
    "fmi2SetFMUstate": (_VP, _VP), "fmi2FreeFMUstate": (_VP, ctypes.POINTER(_VP)),
    "fmi2DeSerializeFMUstate": (_VP, ctypes.c_char_p, _N, ctypes.POINTER(_VP)),
}


def _c(fmu) -> dict:
    """The FMI 2.0 C functions themselves (fmpy's wrappers raise on fmi2Error), by name, from a ctypes.CDLL of
    the binary of ``fmu`` (an fmpy FMU2Slave: the library it loaded, the same handle), argument types set."""
    lib = ctypes.CDLL(str(fmu_binary(fmu.unzipDirectory, fmu.modelIdentifier, 2)))
    functions = {}
    for name, argtypes in _FMI2_ARGTYPES.items():
        fn = getattr(lib, name)
        fn.argtypes, fn.restype = argtypes, ctypes.c_int
        functions[name] = fn
    return functions


def signal_table(n):
    return [(name, c, u, d) for name, c, _kind, u, d in P.signal_table(n)]

FMI2_ERROR = 3
H = 1e-3


@pytest.fixture(scope="session")
def fmu1(fmu_cache):
    return cached_fmu(1, flavour="python")


@pytest.fixture(scope="session")
def fmu2(fmu_cache):
    return cached_fmu(2, flavour="python")


# ------------------------------------------------------------------ self-describing

@pytest.mark.parametrize("n", [1, 2])
def test_model_description_is_complete(fmu_cache, n):
    from fmpy import read_model_description
    from fmpy.validation import validate_fmu

    path = cached_fmu(n, flavour="python")
    assert validate_fmu(str(path)) == []
    md = read_model_description(str(path))
    assert md.description and "numpy" in md.description
    assert md.generationTool.startswith("coopcl ") and "pythonfmu 0.7" in md.generationTool
    assert md.coSimulation.canGetAndSetFMUstate and md.coSimulation.canSerializeFMUstate
    assert md.coSimulation.modelIdentifier == f"coopcl_controller_n{n}_python"
    defined = {u.name for u in md.unitDefinitions}
    assert {"m", "m/s", "N", "kg"} <= defined <= set(UNITS)
    by_name = {v.name: v for v in md.modelVariables}
    for name, _, unit, desc in signal_table(n):
        assert by_name[name].unit == (unit or None) and by_name[name].description == desc
    for (name, p, _i, _j), default in zip(P.parameter_names(n), parameter_vector(ControllerConfig(n_agents=n))):
        v = by_name[name]
        assert v.causality == "parameter" and (v.unit or "") == p.unit
        start = {"Real": float, "Integer": int, "Boolean": lambda s: s in (True, "true", "1")}[p.type](v.start)
        assert start == default, name  # the paper's defaults
    assert all(v.description for v in md.modelVariables)


def test_core_ships_under_a_coopcl_module_name(fmu2):
    import zipfile

    with zipfile.ZipFile(fmu2) as z:
        names = z.namelist()
        script = z.read("resources/slavemodule.txt").decode()
    cores = [f for f in names if f.startswith("resources/coopcl_clcore_")]
    params = [f for f in names if f.startswith("resources/coopcl_clparams_")]
    assert len(cores) == 1 and len(params) == 1 and script.startswith("coopcl_clctrl_n2_")
    slave = script.replace("coopcl_clctrl_", "coopcl_clslave_")
    assert f"resources/{slave}.py" in names
    with zipfile.ZipFile(fmu2) as z:
        entry = z.read(f"resources/{script}.py").decode()
    assert "class " not in entry and f"from {slave} import CoopclController" in entry  # see build._entry_stub
    assert not any(f in names for f in ("resources/core.py", "resources/controller_fmu/core.py"))
    # The status shim in front of pythonfmu's binary (Linux).
    assert {"binaries/linux64/coopcl_controller_n2_python.so", "binaries/linux64/pythonfmu-export.so"} <= set(names)


# ------------------------------------------------------------------ FMU state

def _run(ctl, n, k0, k1):
    return np.array([ctl.step(k * H, H, excited_inputs(n, k * H)).copy() for k in range(k0, k1)])


def test_fmu_state_save_restore_replays_identically(fmu2):
    """Save at t = 0.6 s (stacks full, CL on), run to 0.9 s, restore, run again: identical outputs. Also
    through fmi2SerializeFMUstate into a fresh instance, and equal to the Python reference in-process."""
    cfg = ControllerConfig(n_agents=2, t_collect=0.3)
    ctl = FmuController(fmu2, cfg)
    try:
        _run(ctl, 2, 0, 600)
        state = ctl.fmu.getFMUstate()
        first = _run(ctl, 2, 600, 900)
        assert first[0, -1] == 1.0 and first[0, -2] > 0  # cl_active, payload lambda_min: a full state
        ctl.fmu.setFMUstate(state)
        second = _run(ctl, 2, 600, 900)
        assert second.tobytes() == first.tobytes()
        blob = ctl.fmu.serializeFMUstate(state)
        ctl.fmu.freeFMUstate(state)
    finally:
        ctl.close()
    fresh = FmuController(fmu2, ControllerConfig(n_agents=2, K=[10.0, 10.0]), instance_name="fresh")
    try:
        _run(fresh, 2, 0, 10)  # some other history, other parameters: all overwritten by the state
        restored = fresh.fmu.deSerializeFMUstate(blob)
        fresh.fmu.setFMUstate(restored)
        third = _run(fresh, 2, 600, 900)
        fresh.fmu.freeFMUstate(restored)
    finally:
        fresh.close()
    assert third.tobytes() == first.tobytes()
    core = CLController(cfg)
    _run(core, 2, 0, 600)
    assert _run(core, 2, 600, 900).tobytes() == first.tobytes()


def test_foreign_or_broken_state_is_fmi2_error(fmu2, fmu1):
    """A state of the N = 1 FMU, or bytes that are not a state: fmi2Error, and the instance steps on."""
    from fmpy.fmi2 import fmi2FMUstate

    one = FmuController(fmu1, ControllerConfig(n_agents=1), "one")
    two = FmuController(fmu2, ControllerConfig(n_agents=2), "two")
    try:
        one.step(0.0, H, excited_inputs(1, 0.0))
        blob = one.fmu.serializeFMUstate(one.fmu.getFMUstate())
        f = _c(two.fmu)
        for data, why in ((blob, "another number of agents"), (b"not a state", "cannot deserialise")):
            state = fmi2FMUstate()
            buf = ctypes.create_string_buffer(data, len(data))
            assert f["fmi2DeSerializeFMUstate"](two.fmu.component, buf, len(data), ctypes.byref(state)) == 0
            assert f["fmi2SetFMUstate"](two.fmu.component, state) == FMI2_ERROR
            assert why in two.messages[-1]
            f["fmi2FreeFMUstate"](two.fmu.component, ctypes.byref(state))
        assert _raw(two, 0.0, H, excited_inputs(2, 0.0))[0] == 0
    finally:
        one.close()
        two.close()


# ------------------------------------------------------------------ several instances

def test_two_instances_in_one_process_are_independent(fmu2, fmu1):
    """Two teams (different parameters, different measurements), stepped interleaved, plus an
    N = 1 FMU beside them: each equals its own in-process core bit for bit."""
    cfg_a = ControllerConfig(n_agents=2)
    cfg_b = ControllerConfig(n_agents=2, agent_mass=[1.0, 0.5], K=[120.0, 90.0], k_payload=0.01)
    cfg_c = ControllerConfig(n_agents=1)
    fmus = [FmuController(fmu2, cfg_a, "team_a"), FmuController(fmu2, cfg_b, "team_b"),
            FmuController(fmu1, cfg_c, "solo")]
    cores = [CLController(cfg_a), CLController(cfg_b), CLController(cfg_c)]
    shift = [0.0, 0.37, 1.1]  # different measurements for each team
    try:
        for k in range(400):
            for f, c, s, n in zip(fmus, cores, shift, (2, 2, 1)):
                u = excited_inputs(n, k * H + s)
                assert f.step(k * H, H, u).tobytes() == c.step(k * H, H, u).tobytes()
    finally:
        for f in fmus:
            f.close()
    assert cores[0].theta_c_hat.tobytes() != cores[1].theta_c_hat.tobytes()


def test_each_instance_gets_its_own_messages(fmu2):
    """An error in one team's instance is reported to that instance's logger only, and a logger
    of an instance that is gone is never called (fmpy's logger proxy is one per process)."""
    gone = FmuController(fmu2, ControllerConfig(n_agents=2), "gone")
    gone.close()
    del gone
    a = FmuController(fmu2, ControllerConfig(n_agents=2), "team_a")
    b = FmuController(fmu2, ControllerConfig(n_agents=2), "team_b")
    try:
        u = excited_inputs(2, 0.0)
        a.step(0.0, H, u)
        u[5] = float("nan")  # agent[1].pos.z
        with pytest.raises(ControllerError, match=r"agent\[1\]\.pos\.z"):
            b.step(0.0, H, u)
        assert not any("non-finite" in m for m in a.messages)
        assert any("non-finite value nan in agent[1].pos.z" in m for m in b.messages)
    finally:
        a.close()
        b.close()


def _rss_kib() -> int:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * (os.sysconf("SC_PAGE_SIZE") // 1024)


@pytest.mark.slow  # 50 pythonfmu instances, RSS measured
def test_fifty_instantiate_reset_free_cycles(fmu2):
    """50 x (instantiate, initialise, 5 steps, reset, initialise, 5 steps, free): same outputs every
    cycle, before and after reset; sys.path does not grow; RSS does not grow, and the Python objects
    left per cycle are the few that pythonfmu's findClass leaks (the slave class itself used to leak
    with them, 30-50 KiB per instance: see build._entry_stub)."""
    import gc
    import sys
    import tracemalloc

    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave

    md = read_model_description(str(fmu2))
    unzipdir = extract(str(fmu2))
    by_name = {v.name: v.valueReference for v in md.modelVariables}
    ins = [by_name[n] for n, c, _, _ in signal_table(2) if c == "input"]
    outs = [by_name[n] for n, c, _, _ in signal_table(2) if c == "output"]

    def twenty_steps(fmu):
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        fmu.exitInitializationMode()
        ys = []
        for k in range(5):
            fmu.setReal(ins, excited_inputs(2, k * H).tolist())
            fmu.doStep(k * H, H)
            ys.append(fmu.getReal(outs))
        return np.array(ys)

    reference = None

    def cycle(i):
        nonlocal reference
        fmu = FMU2Slave(guid=md.guid, unzipDirectory=unzipdir, modelIdentifier=md.coSimulation.modelIdentifier,
                        instanceName=f"cycle{i}")
        fmu.instantiate()
        a = twenty_steps(fmu)
        fmu.reset()
        b = twenty_steps(fmu)
        fmu.terminate()
        fmu.freeInstance()
        if reference is None:
            reference = a
        assert a.tobytes() == reference.tobytes() and b.tobytes() == reference.tobytes()

    n_path = len(sys.path)
    rss = []
    for i in range(50):
        cycle(i)
        gc.collect()
        rss.append(_rss_kib())
    assert len(sys.path) == n_path  # pythonfmu adds the resources folder at every instantiation; we take it off
    # 20 more cycles, counting the Python objects left behind (tracemalloc inflates RSS, so not above).
    tracemalloc.start()
    try:
        gc.collect()
        before = tracemalloc.get_traced_memory()[0]
        for i in range(20):
            cycle(50 + i)
        gc.collect()
        per_cycle = (tracemalloc.get_traced_memory()[0] - before) / 20 / 1024
    finally:
        tracemalloc.stop()
    print(f"50 cycles: RSS {rss[9]} -> {rss[-1]} KiB after cycles 10 and 50; "
          f"then {per_cycle:.2f} KiB of Python objects left per cycle")
    assert rss[-1] - rss[9] < 512
    assert per_cycle < 8.0  # measured 3.3 here; with the slave class in the entry module it was 30-50


# ------------------------------------------------------------------ errors: fmi2Error, by name

def _raw(ctl, t, h, u):
    """One step through the raw C API: (status of fmi2DoStep, outputs read afterwards)."""
    f, comp = _c(ctl.fmu), ctl.fmu.component
    ctl._np_in[:] = u
    assert f["fmi2SetReal"](comp, ctl._vr_in, ctl._n_in, ctl._buf_in) == 0
    status = f["fmi2DoStep"](comp, t, h, 1)
    assert f["fmi2GetReal"](comp, ctl._vr_out, ctl._n_out, ctl._buf_out) == 0
    return status, ctl._np_out.copy()


@pytest.mark.parametrize("h", [0.0, -1e-3, float("nan")])
def test_bad_step_size_is_fmi2_error(fmu2, h):
    ctl = FmuController(fmu2, ControllerConfig(n_agents=2))
    try:
        ok, y0 = _raw(ctl, 0.0, H, excited_inputs(2, 0.0))
        status, y = _raw(ctl, H, h, excited_inputs(2, H))
        assert (ok, status) == (0, FMI2_ERROR)
        assert f"step size: must be the fixed step 0.001, got {h!r}" in ctl.messages[-1]
        assert y.tobytes() == y0.tobytes()  # outputs untouched: the last good step's, never NaN
        assert _raw(ctl, H, H, excited_inputs(2, H))[0] == 0  # the instance is still usable
    finally:
        ctl.close()


def test_tau_not_a_multiple_of_the_step_is_fmi2_error_at_initialisation(fmu2):
    with pytest.raises(ControllerError, match="invalid parameter tau: must be a whole multiple of the step 0.001, "
                                              "got 0.1005"):
        FmuController(fmu2, ControllerConfig(n_agents=2, tau=0.1005))  # valid alone; not with h = 1 ms


@pytest.mark.parametrize("name, value", [("agent[2].vel.x", float("nan")), ("payload.vel.z", float("inf")),
                                         ("v_d.y", float("-inf")), ("agent[1].f.z", float("nan"))])
def test_non_finite_input_is_fmi2_error(fmu2, name, value):
    from coopcl.controller_fmu.core import signal_names

    ctl = FmuController(fmu2, ControllerConfig(n_agents=2))
    try:
        _raw(ctl, 0.0, H, excited_inputs(2, 0.0))
        u = excited_inputs(2, H)
        u[signal_names(2)[0].index(name)] = value
        status, y = _raw(ctl, H, H, u)
        assert status == FMI2_ERROR
        assert f"non-finite value {value} in {name}" in ctl.messages[-1]
        assert np.all(np.isfinite(y))
    finally:
        ctl.close()


def test_unknown_value_reference_is_fmi2_error(fmu2):
    """A value reference the FMU does not have: fmi2Error, and the instance lives on (an exception would
    have been fmi2Fatal, with pythonfmu's Python object behind the instance freed)."""
    ctl = FmuController(fmu2, ControllerConfig(n_agents=2))
    f = _c(ctl.fmu)
    try:
        vr = (ctypes.c_uint * 1)(100000)
        real, integer = (ctypes.c_double * 1)(), (ctypes.c_int * 1)()
        assert f["fmi2GetReal"](ctl.fmu.component, vr, 1, real) == FMI2_ERROR
        assert "value reference 100000" in ctl.messages[-1]
        assert f["fmi2SetReal"](ctl.fmu.component, vr, 1, real) == FMI2_ERROR
        assert f["fmi2GetInteger"](ctl.fmu.component, vr, 1, integer) == FMI2_ERROR
        assert f["fmi2SetBoolean"](ctl.fmu.component, vr, 1, integer) == FMI2_ERROR
        assert _raw(ctl, 0.0, H, excited_inputs(2, 0.0))[0] == 0
    finally:
        ctl.close()


def test_setting_an_output_or_a_fixed_parameter_after_initialisation_is_fmi2_error(fmu2):
    from fmpy import read_model_description

    by_name = {v.name: v.valueReference for v in read_model_description(str(fmu2)).modelVariables}
    ctl = FmuController(fmu2, ControllerConfig(n_agents=2))
    f = _c(ctl.fmu)
    try:
        y0 = _raw(ctl, 0.0, H, excited_inputs(2, 0.0))[1]
        for name, why in (("agent[1].K", "is a fixed parameter"), ("agent[1].F.x", "is an output")):
            vr, value = (ctypes.c_uint * 1)(by_name[name]), (ctypes.c_double * 1)(1.0)
            assert f["fmi2SetReal"](ctl.fmu.component, vr, 1, value) == FMI2_ERROR
            assert ctl.messages[-1] == f"fmi2SetReal: {name} {why}" + (
                ": set it before fmi2ExitInitializationMode" if "parameter" in why else "")
        vr, one = (ctypes.c_uint * 1)(by_name["stack_size"]), (ctypes.c_int * 1)(3)
        assert f["fmi2SetInteger"](ctl.fmu.component, vr, 1, one) == FMI2_ERROR
        status, y1 = _raw(ctl, H, H, excited_inputs(2, H))
        core = CLController(ControllerConfig(n_agents=2))
        core.step(0.0, H, excited_inputs(2, 0.0))
        assert status == 0 and y1.tobytes() == core.step(H, H, excited_inputs(2, H)).tobytes()  # nothing changed
        assert y0[0] != 1.0
    finally:
        ctl.close()


def _init_status(fmu_path, **params):
    """fmi2ExitInitializationMode's status and the FMU's messages, with these parameters set."""
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import (FMU2Slave, calloc, fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                           fmi2CallbackFunctions, fmi2CallbackLoggerTYPE, free)

    md = read_model_description(str(fmu_path))
    by_name = {v.name: v for v in md.modelVariables}
    fmu = FMU2Slave(guid=md.guid, unzipDirectory=extract(str(fmu_path)),
                    modelIdentifier=md.coSimulation.modelIdentifier, instanceName="bad")
    messages = []
    cb = fmi2CallbackFunctions()
    cb.logger = fmi2CallbackLoggerTYPE(lambda env, inst, status, cat, msg: messages.append((status, msg.decode())))
    cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
    cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
    fmu.instantiate(loggingOn=False, callbacks=cb)
    fmu.setupExperiment(startTime=0.0)
    fmu.enterInitializationMode()
    for name, value in params.items():
        vr = [by_name[name].valueReference]
        if by_name[name].type == "Integer":
            fmu.setInteger(vr, [value])
        else:
            fmu.setReal(vr, [value])
    raw = _c(fmu)  # the C functions themselves: fmpy's wrappers raise on fmi2Error
    status = raw["fmi2ExitInitializationMode"](fmu.component)
    step = raw["fmi2DoStep"](fmu.component, 0.0, H, 1)
    fmu.freeInstance()
    return status, step, messages


@pytest.mark.parametrize("name, value, why", [
    ("agent[2].m", 0.0, "must be > 0"), ("agent[1].m", -0.75, "must be > 0"),
    ("agent[1].K", -150.0, "must be > 0"), ("k_agent", -0.0033, "must be >= 0"),
    ("mu_payload", -1e-6, "must be > 0"), ("gamma0_agent", float("nan"), "finite"),
    ("stack_size", 0, "must be >= 1"),
])
def test_bad_parameter_is_fmi2_error_naming_it(fmu2, name, value, why):
    cfg = ControllerConfig(n_agents=2, agent_mass=[0.75, 0.75], K=[150.0, 150.0])
    if name.startswith("agent["):
        key = {"m": "agent_mass", "K": "K"}[name.split(".")[1]]
        getattr(cfg, key)[int(name[6]) - 1] = value
    else:
        setattr(cfg, name, value)
    pattern = "invalid parameter " + name.replace("[", r"\[").replace("]", r"\]") + ": .*" + why
    with pytest.raises(ControllerError, match="ExitInitializationMode failed: " + pattern):
        FmuController(fmu2, cfg)
    # The raw status codes, with the host's logging off: fmi2Error from exitInitializationMode and from
    # every doStep after it (never fmi2Fatal, never fmi2OK with NaN outputs), and the messages still
    # reach the host's logger, with status fmi2Error.
    status, step, messages = _init_status(fmu2, **{name: value})
    assert (status, step) == (FMI2_ERROR, FMI2_ERROR)
    assert len(messages) == 2 and all(st == FMI2_ERROR and f"invalid parameter {name}: " in m for st, m in messages)


# ------------------------------------------------------------------ the status shim's fast path

def _slave_class(fmu_path):
    """The slave class in this process's sys.modules (pythonfmu runs it on our interpreter)."""
    import sys
    import zipfile

    with zipfile.ZipFile(fmu_path) as z:
        entry = z.read("resources/slavemodule.txt").decode().strip()
    return sys.modules[entry.replace("coopcl_clctrl_", "coopcl_clslave_")].CoopclController


@contextlib.contextmanager
def _python_calls(fmu_path):
    """Count the calls that reach the slave's get_real / set_real (i.e. went through pythonfmu)."""
    cls = _slave_class(fmu_path)
    calls = {"get_real": 0, "set_real": 0}
    original = {name: cls.__dict__[name] for name in calls}

    def counting(name):
        def method(self, *args):
            calls[name] += 1
            return original[name](self, *args)
        return method

    for name in calls:
        setattr(cls, name, counting(name))
    try:
        yield calls
    finally:
        for name, method in original.items():
            setattr(cls, name, method)


def _set(ctl, vrs, values):
    vrs, values = list(vrs), list(values)
    f = _c(ctl.fmu)["fmi2SetReal"]
    return f(ctl.fmu.component, (ctypes.c_uint * len(vrs))(*vrs), len(vrs), (ctypes.c_double * len(vrs))(*values))


def _get(ctl, vrs):
    vrs = list(vrs)
    out = (ctypes.c_double * len(vrs))()
    status = _c(ctl.fmu)["fmi2GetReal"](ctl.fmu.component, (ctypes.c_uint * len(vrs))(*vrs), len(vrs), out)
    return status, np.array(out[:])


def _vrs(fmu_path):
    from fmpy import read_model_description

    return {v.name: v.valueReference for v in read_model_description(str(fmu_path)).modelVariables}


def test_fast_path_sets_and_gets_inputs_and_outputs_in_c(fmu2):
    """Inputs set and read back, outputs read, all without a Python call, bit for bit (odd doubles too);
    the values are the slave's own: its doStep sees them, and they equal the in-process core's."""
    ctl = FmuController(fmu2, ControllerConfig(n_agents=2))
    try:
        n_in, n_out = ctl._n_in, ctl._n_out
        odd = np.array([-0.0, 5e-324, -1.5e308, np.pi, 1 / 3, -7.25, 2.0 ** -1074 * 3] * 10)[:n_in]
        with _python_calls(fmu2) as calls:
            assert _set(ctl, range(n_in), odd) == 0
            status, back = _get(ctl, range(n_in))
            assert status == 0 and back.tobytes() == odd.tobytes()
            # Any order, repeats, a subset, and zero values; the last of a repeated vr wins.
            assert _set(ctl, [5, 2, 5], [1.0, 2.0, 3.0]) == 0 and _set(ctl, [], []) == 0
            assert _get(ctl, [5, 2, 0])[1].tolist() == [3.0, 2.0, odd[0]]
            status, y = _raw(ctl, 0.0, H, excited_inputs(2, 0.0))  # set inputs, doStep, get outputs
            both = _get(ctl, list(range(n_in + n_out)))[1]
        assert calls == {"get_real": 0, "set_real": 0}
        core = CLController(ControllerConfig(n_agents=2))
        assert status == 0 and y.tobytes() == core.step(0.0, H, excited_inputs(2, 0.0)).tobytes()
        assert both.tobytes() == np.concatenate([excited_inputs(2, 0.0), y]).tobytes()
    finally:
        ctl.close()


def test_everything_else_still_goes_through_the_slave(fmu2):
    """Parameters (read, and set after initialisation), outputs being set, unknown value references and
    mixed calls take pythonfmu's path, with the same fmi2Error and message; nothing is half-written."""
    by_name = _vrs(fmu2)
    ctl = FmuController(fmu2, ControllerConfig(n_agents=2))
    try:
        u = excited_inputs(2, 0.0)
        assert _set(ctl, range(ctl._n_in), u) == 0
        K, Fx = by_name["agent[1].K"], by_name["agent[1].F.x"]
        with _python_calls(fmu2) as calls:
            status, values = _get(ctl, [K, 0])  # a parameter and an input
            assert status == 0 and values.tolist() == [150.0, u[0]]
            assert _set(ctl, [0, K], [9.0, 1.0]) == FMI2_ERROR  # an input and a fixed parameter
            assert ctl.messages[-1] == "fmi2SetReal: agent[1].K is a fixed parameter: set it before " \
                                       "fmi2ExitInitializationMode"
            assert _set(ctl, [1, Fx], [9.0, 1.0]) == FMI2_ERROR
            assert ctl.messages[-1] == "fmi2SetReal: agent[1].F.x is an output"
            assert _set(ctl, [2, 100000], [9.0, 1.0]) == FMI2_ERROR
            status, _ = _get(ctl, [3, 100000])
            assert status == FMI2_ERROR and ctl.messages[-1] == "fmi2GetReal: no variable with value reference 100000"
        assert calls == {"get_real": 2, "set_real": 3}
        status, back = _get(ctl, range(ctl._n_in))
        assert status == 0 and back.tobytes() == u.tobytes()  # no rejected call wrote an input
        assert _get(ctl, [K])[1].tolist() == [150.0]  # not 1.0
    finally:
        ctl.close()


def test_parameters_before_initialisation_still_reach_the_slave(fmu2):
    """A Real parameter set before fmi2ExitInitializationMode configures the controller (pythonfmu's path)."""
    cfg = ControllerConfig(n_agents=2, agent_mass=[1.0, 0.5], K=[120.0, 90.0])
    ctl = FmuController(fmu2, cfg)
    core = CLController(cfg)
    try:
        for k in range(50):
            u = excited_inputs(2, k * H)
            assert ctl.step(k * H, H, u).tobytes() == core.step(k * H, H, u).tobytes()
    finally:
        ctl.close()


def test_two_instances_have_their_own_arrays(fmu2):
    a = FmuController(fmu2, ControllerConfig(n_agents=2), "a")
    b = FmuController(fmu2, ControllerConfig(n_agents=2), "b")
    try:
        n = a._n_in
        assert _set(a, range(n), np.arange(n) + 1.0) == 0
        assert _set(b, range(n), -np.arange(n) - 1.0) == 0
        assert _get(a, range(n))[1].tolist() == (np.arange(n) + 1.0).tolist()
        assert _get(b, range(n))[1].tolist() == (-np.arange(n) - 1.0).tolist()
        ya = _raw(a, 0.0, H, excited_inputs(2, 0.0))[1]
        assert _get(b, range(n))[1].tolist() == (-np.arange(n) - 1.0).tolist()  # a's step left b alone
        assert _get(b, a._vr_out)[1].tolist() == [0.0] * a._n_out and np.any(ya != 0.0)
    finally:
        a.close()
        b.close()


def test_state_restore_and_reset_keep_the_fast_path_on_the_slaves_values(fmu2):
    """fmi2SetFMUstate copies into the attached array (the restored inputs and outputs are what C reads,
    and the next step is the saved one's); fmi2Reset makes a new slave, which attaches its own array."""
    ctl = FmuController(fmu2, ControllerConfig(n_agents=2))
    try:
        _run(ctl, 2, 0, 1500)
        saved_io = _get(ctl, list(range(ctl._n_in + ctl._n_out)))[1]
        state = ctl.fmu.getFMUstate()
        first = _run(ctl, 2, 1500, 1600)
        with _python_calls(fmu2) as calls:
            ctl.fmu.setFMUstate(state)
            assert _get(ctl, list(range(ctl._n_in + ctl._n_out)))[1].tobytes() == saved_io.tobytes()
            second = _run(ctl, 2, 1500, 1600)
        assert second.tobytes() == first.tobytes() and calls == {"get_real": 0, "set_real": 0}
        ctl.fmu.freeFMUstate(state)
        assert _c(ctl.fmu)["fmi2Reset"](ctl.fmu.component) == 0
        with _python_calls(fmu2) as calls:
            assert _get(ctl, list(range(ctl._n_in + ctl._n_out)))[1].tolist() == [0.0] * (ctl._n_in + ctl._n_out)
            ctl.fmu.setupExperiment(startTime=0.0)
            ctl.fmu.enterInitializationMode()
            ctl.fmu.exitInitializationMode()
            again = _run(ctl, 2, 0, 100)
        assert calls == {"get_real": 0, "set_real": 0}
        core = CLController(ControllerConfig(n_agents=2))
        assert again.tobytes() == _run(core, 2, 0, 100).tobytes()
    finally:
        ctl.close()


def test_pythonfmus_own_binary_gives_the_same_values_without_the_fast_path(fmu2):
    """The slave under pythonfmu's library alone (no shim to attach to, as in any other binary): every
    get and set goes to the slave's Python methods, and the outputs are the same bits."""
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave

    md = read_model_description(str(fmu2))
    fmu = FMU2Slave(guid=md.guid, unzipDirectory=extract(str(fmu2)), modelIdentifier="pythonfmu-export",
                    instanceName="bare")
    ins = list(range(33))
    outs = list(range(len(ins), len(ins) + CLController(ControllerConfig(n_agents=2)).n_outputs))
    core = CLController(ControllerConfig(n_agents=2))
    fmu.instantiate()
    try:
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        fmu.exitInitializationMode()
        with _python_calls(fmu2) as calls:
            for k in range(20):
                u = excited_inputs(2, k * H)
                fmu.setReal(ins, u.tolist())
                fmu.doStep(k * H, H)
                assert np.array(fmu.getReal(outs)).tobytes() == core.step(k * H, H, u).tobytes()
        assert calls == {"get_real": 20, "set_real": 20}
    finally:
        fmu.terminate()
        fmu.freeInstance()
