"""The two ways to run the controller: through the FMU (fmpy) or in-process.

Both expose ``step(t, h, u) -> y`` on the FMU's input/output vectors
(``controller_fmu.core.signal_names``), so the master loop does not know which
one it drives. The FMU path makes one bulk fmi2SetReal, one fmi2DoStep and one
fmi2GetReal per step, on ctypes buffers made once, through ctypes function
pointers called with arguments made once (no per-call argument conversion).
"""
from __future__ import annotations

import ctypes
import hashlib
import shutil
import tempfile
from pathlib import Path

import numpy as np

from controller_fmu.core import CLController, ControllerConfig, get_parameter, parameter_table, signal_names

__all__ = ["InProcessController", "FmuController", "ControllerError", "fmu_parameters", "sha256_file"]


class ControllerError(RuntimeError):
    """The controller (FMU or core) refused a call; the message says why."""


def fmu_parameters(config: ControllerConfig) -> dict[str, float | int | bool]:
    """Every FMU parameter's value for this configuration, by FMU name."""
    return {name: get_parameter(config, path) for name, _, _, _, path in parameter_table(config.n_agents)}


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


class InProcessController:
    kind = "inprocess"

    def __init__(self, config: ControllerConfig):
        self.core = CLController(config)

    def step(self, t: float, h: float, u: np.ndarray) -> np.ndarray:
        try:
            return self.core.step(t, h, u)
        except ValueError as exc:
            raise ControllerError(f"controller at t={t!r}: {exc}") from None

    def close(self) -> None:
        pass


class FmuController:
    """The controller FMU, loaded with fmpy, driven through the raw FMI 2.0 C API."""

    kind = "fmu"

    def __init__(self, fmu_path: str | Path, config: ControllerConfig, instance_name: str = "controller"):
        from fmpy import extract, read_model_description
        from fmpy.fmi2 import (FMU2Slave, calloc, fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                               fmi2CallbackFunctions, fmi2CallbackLoggerTYPE, free)

        self.path = Path(fmu_path)
        self.messages: list[str] = []
        md = read_model_description(str(self.path))
        n = config.n_agents
        ins, outs = signal_names(n)
        by_name = {v.name: v for v in md.modelVariables}
        missing = [s for s in ins + outs if s not in by_name]
        if missing:
            raise ControllerError(f"{self.path}: FMU lacks signal {missing[0]} (built for another N?)")
        self._tmp = tempfile.mkdtemp(prefix="coopcl_fmu_")
        unzipdir = extract(str(self.path), unzipdir=self._tmp)

        def logger(component, instance, status, category, message):
            # The text arrives as the format string with no arguments (pythonfmu; coopcl's status shim
            # doubles every '%'). fmpy's addLoggerProxy is not used: it keeps one logger for the whole
            # process, so a second FmuController would get the first one's messages, and a message after
            # the proxy's owner was collected would call freed memory.
            text = message.decode("utf-8", "replace") if message else ""
            self.messages.append(text.replace("%%", "%"))

        self._cb = fmi2CallbackFunctions()  # kept as long as the instance: the FMU holds pointers into it
        self._cb.logger = fmi2CallbackLoggerTYPE(logger)
        self._cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        self._cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        self.fmu = FMU2Slave(guid=md.guid, unzipDirectory=unzipdir,
                             modelIdentifier=md.coSimulation.modelIdentifier, instanceName=instance_name)
        f = self.fmu._functions
        self._set_real, self._get_real, self._do_step = f["fmi2SetReal"], f["fmi2GetReal"], f["fmi2DoStep"]
        self.fmu.instantiate(callbacks=self._cb, loggingOn=True)
        self._comp = self.fmu.component
        self._alive = True
        self.fmu.setupExperiment(startTime=0.0)
        self.fmu.enterInitializationMode()
        self.parameters = fmu_parameters(config)
        reals = [(by_name[k].valueReference, float(v)) for k, v in self.parameters.items()
                 if by_name[k].type == "Real"]
        ints = [(by_name[k].valueReference, int(v)) for k, v in self.parameters.items()
                if by_name[k].type == "Integer"]
        bools = [(by_name[k].valueReference, bool(v)) for k, v in self.parameters.items()
                 if by_name[k].type == "Boolean"]
        self.fmu.setReal([r for r, _ in reals], [v for _, v in reals])
        self.fmu.setInteger([r for r, _ in ints], [v for _, v in ints])
        self.fmu.setBoolean([r for r, _ in bools], [v for _, v in bools])
        try:
            self.fmu.exitInitializationMode()
        except Exception:
            message = self._last_message()
            self.close()  # free the instance now, while the callbacks it points to are alive
            raise ControllerError(f"{self.path}: exitInitializationMode failed: {message}") from None
        vr_t = ctypes.c_uint * len(ins)
        self._vr_in = vr_t(*[by_name[s].valueReference for s in ins])
        self._vr_out = (ctypes.c_uint * len(outs))(*[by_name[s].valueReference for s in outs])
        self._buf_in = (ctypes.c_double * len(ins))()
        self._buf_out = (ctypes.c_double * len(outs))()
        self._np_in = np.ctypeslib.as_array(self._buf_in)
        self._np_out = np.ctypeslib.as_array(self._buf_out)
        self._n_in, self._n_out = len(ins), len(outs)
        # The hot path. fmpy's raw functions have argtypes, and converting four arguments costs as much as the
        # call itself (~4 k instructions of ~9 k per call): these are the same C functions behind prototypes
        # without argtypes, called with ctypes objects made here (t and h are written into two c_double).
        # PYFUNCTYPE keeps the GIL across the call: the FMU (pythonfmu) takes it again at once to run the
        # slave, so releasing it only hands it to any other thread between the two (and costs ~0.4 k
        # instructions per call); the shim's fast path needs no GIL either way. Status checks as before.
        raw = ctypes.PYFUNCTYPE(ctypes.c_int)  # fmi2Status; argument types come from the ctypes objects passed

        def address(fn):
            return ctypes.cast(fn, ctypes.c_void_p).value

        comp = ctypes.c_void_p(self._comp)
        self._t, self._h = ctypes.c_double(0.0), ctypes.c_double(0.0)
        self._fast_set = raw(address(self._set_real))
        self._fast_step = raw(address(self._do_step))
        self._fast_get = raw(address(self._get_real))
        self._set_args = (comp, self._vr_in, ctypes.c_size_t(self._n_in), self._buf_in)
        self._step_args = (comp, self._t, self._h, ctypes.c_int(1))  # noSetFMUStatePriorToCurrentPoint
        self._get_args = (comp, self._vr_out, ctypes.c_size_t(self._n_out), self._buf_out)

    def _last_message(self) -> str:
        """The FMU's own explanation: pythonfmu's generic wrapper text only when there is nothing else."""
        own = [m for m in self.messages if not m.startswith("Fatal py exception")]
        if own:
            return own[-1]
        return self.messages[-1] if self.messages else "no message from the FMU"

    def step(self, t: float, h: float, u: np.ndarray) -> np.ndarray:
        self._np_in[...] = u
        if self._fast_set(*self._set_args) > 1:
            raise ControllerError(f"fmi2SetReal failed at t={t!r}: {self._last_message()}")
        self._t.value = t
        self._h.value = h
        if self._fast_step(*self._step_args) > 1:
            raise ControllerError(f"fmi2DoStep failed at t={t!r}: {self._last_message()}")
        if self._fast_get(*self._get_args) > 1:
            raise ControllerError(f"fmi2GetReal failed at t={t!r}: {self._last_message()}")
        return self._np_out

    def _closed(self, *args):
        raise ControllerError(f"{self.path}: the FMU instance is closed")

    def close(self) -> None:
        # The raw pointers outlive the instance and fmpy's library handle: a step after close must not call them.
        self._fast_set = self._fast_step = self._fast_get = self._closed
        if getattr(self, "_alive", False):
            self._alive = False
            try:
                self.fmu.terminate()
            except Exception:
                pass
            try:
                self.fmu.freeInstance()
            except Exception:
                pass
        if getattr(self, "_tmp", None):
            shutil.rmtree(self._tmp, ignore_errors=True)
            self._tmp = None
