"""The core's compiled kernel (kernel.c): built by the install, shipped in the FMU under the FMU's own name,
the one the FMU runs, and a Python fallback that says why (docs/decisions.md, "The compiled kernel")."""
import json
import os
import re
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import numpy as np
import pytest

import controller_fmu.build as build
from conftest import ROOT, excited_inputs
from controller_fmu import core
from controller_fmu.build import BuildError, build_fmu, fmu_digest, kernel_module_name
from controller_fmu.core import CLController, ControllerConfig
from orchestrator.controllers import FmuController

H = 1e-3
LINUX = sys.platform.startswith("linux")
KERNEL_OFF = os.environ.get("COOPCL_KERNEL", "1") == "0"
needs_kernel = pytest.mark.skipif(KERNEL_OFF, reason="COOPCL_KERNEL=0: the kernel is switched off on purpose")


def _digest(fmu_path):
    with zipfile.ZipFile(fmu_path) as z:
        (core_file,) = [n for n in z.namelist() if n.startswith("resources/coopcl_clcore_")]
    return core_file[len("resources/coopcl_clcore_"):-len(".py")]


@needs_kernel
def test_the_install_built_the_kernel_and_the_core_uses_it():
    """`pip install -e .` (make's install step) compiled kernel.c: CI proves it here."""
    assert core._kernel is not None, (
        "controller_fmu._kernel is missing or was refused: the install did not build it "
        "(`pip install -v -e .` shows build_ext's warning) or its ABI differs from core._KERNEL_ABI")
    assert core._kernel.__name__ == "controller_fmu._kernel" and core._kernel.ABI == core._KERNEL_ABI


def test_install_and_fmu_compile_the_kernel_with_the_same_strict_flags():
    """No FMA contraction, no fast-math, in both places (the kernel must give Python's bits): setup.py
    takes build.py's flags, which the FMU build uses."""
    text = (ROOT / "setup.py").read_text()
    assert "from controller_fmu.build import KERNEL_FLAGS" in text
    assert re.search(r'Extension\("controller_fmu\._kernel", sources=\["controller_fmu/kernel\.c"\], optional=True,'
                     r'\s*extra_compile_args=KERNEL_FLAGS\)', text)
    assert {"-ffp-contract=off", "-fno-fast-math"} <= set(build.KERNEL_FLAGS)


@pytest.mark.skipif(not LINUX, reason="the kernel is compiled into the FMU on Linux only")
def test_fmu_ships_its_kernel_under_its_digest_and_its_core_names_it(fmu2):
    digest = _digest(fmu2)
    assert digest == fmu_digest(2)
    name = kernel_module_name(digest)
    so = f"resources/{name}{sysconfig.get_config_var('EXT_SUFFIX')}"
    with zipfile.ZipFile(fmu2) as z:
        names = z.namelist()
        core_copy = z.read(f"resources/coopcl_clcore_{digest}.py").decode()
        binary = z.read(so) if so in names else b""
    assert [n for n in names if "clkernel" in n] == [so]
    assert f"PyInit_{name}".encode() in binary  # compiled with COOPCL_KERNEL_NAME = the FMU's name
    assert re.findall(r"^_KERNEL_MODULE = .*$", core_copy, re.M) == [f'_KERNEL_MODULE = "{name}"']
    # The rest of the copy is core.py, byte for byte.
    original = (ROOT / "controller_fmu" / "core.py").read_text()
    assert core_copy == original.replace(build.KERNEL_LINE, f'_KERNEL_MODULE = "{name}"')


@needs_kernel
@pytest.mark.skipif(not LINUX, reason="the kernel is compiled into the FMU on Linux only")
def test_the_fmu_runs_its_own_kernel_and_says_so_once(fmu2):
    """Through the master's FMU path: the FMU's core imported the kernel shipped in its resources/, not the
    host's controller_fmu._kernel, and the instance logged that once (not per step)."""
    name = kernel_module_name(_digest(fmu2))
    ctl = FmuController(fmu2, ControllerConfig(n_agents=2))
    try:
        for k in range(20):
            ctl.step(k * H, H, excited_inputs(2, k * H))
        fmu_core = sys.modules[f"coopcl_clcore_{_digest(fmu2)}"]
        kernel = sys.modules[name]
        assert fmu_core._kernel is kernel and kernel is not core._kernel
        assert Path(kernel.__file__).name == name + sysconfig.get_config_var("EXT_SUFFIX")
        assert Path(kernel.__file__).parent.name == "resources"
        reports = [m for m in ctl.messages if m.startswith("controller core: ")]
        assert reports == [f"controller core: compiled kernel {name}"]
    finally:
        ctl.close()


def _messages_with(fmu_path, logging_on, categories=None):
    """(status, category, text) of every message up to exitInitializationMode, for this logging set-up."""
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import (FMU2Slave, calloc, fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                           fmi2CallbackFunctions, fmi2CallbackLoggerTYPE, free)

    md = read_model_description(str(fmu_path))
    messages = []
    cb = fmi2CallbackFunctions()
    cb.logger = fmi2CallbackLoggerTYPE(
        lambda env, inst, status, cat, msg: messages.append((status, cat.decode(), msg.decode())))
    cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
    cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
    fmu = FMU2Slave(guid=md.guid, unzipDirectory=extract(str(fmu_path)),
                    modelIdentifier=md.coSimulation.modelIdentifier, instanceName="logging")
    fmu.instantiate(loggingOn=logging_on, callbacks=cb)
    try:
        if categories is not None:
            fmu.setDebugLogging(True, categories)
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        fmu.exitInitializationMode()
        fmu.doStep(0.0, H)
    finally:
        fmu.terminate()
        fmu.freeInstance()
    return messages


def test_the_kernel_report_is_a_debug_message_the_host_can_turn_on_and_off(fmu2):
    """Category logDebug (declared in the model description), status fmi2OK; sent with loggingOn at
    fmi2Instantiate, or when fmi2SetDebugLogging right after it names logDebug; not sent otherwise."""
    from fmpy import read_model_description

    assert "logDebug" in [c.name for c in read_model_description(str(fmu2)).logCategories]
    report = [(0, "logDebug")]
    assert [(st, cat) for st, cat, m in _messages_with(fmu2, True) if m.startswith("controller core: ")] == report
    assert [(st, cat) for st, cat, m in _messages_with(fmu2, False, ["logDebug"])
            if m.startswith("controller core: ")] == report
    assert _messages_with(fmu2, False) == []
    assert _messages_with(fmu2, False, ["logStatusError"]) == []


_CHILD = """
import json, sys
import numpy as np
sys.path.insert(0, "tests")
from conftest import excited_inputs
from controller_fmu.core import ControllerConfig
from orchestrator.controllers import FmuController
ctl = FmuController(sys.argv[1], ControllerConfig(n_agents=2))
y = [ctl.step(k * 1e-3, 1e-3, excited_inputs(2, k * 1e-3)).copy() for k in range(int(sys.argv[2]))]
ctl.close()
print(json.dumps({"messages": ctl.messages, "y": np.array(y).tobytes().hex(),
                  "kernels": sorted(m for m in sys.modules if m.startswith("coopcl_clkernel_"))}))
"""


def _run_child(fmu_path, steps, **env):
    full = {k: v for k, v in os.environ.items() if k != "COOPCL_KERNEL"}
    full.update(env)
    r = subprocess.run([sys.executable, "-c", _CHILD, str(fmu_path), str(steps)], cwd=ROOT, env=full,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


def _core_outputs(steps):
    ctl = CLController(ControllerConfig(n_agents=2))
    return np.array([ctl.step(k * H, H, excited_inputs(2, k * H)).copy() for k in range(steps)]).tobytes().hex()


@pytest.mark.skipif(not LINUX, reason="the kernel is compiled into the FMU on Linux only")
def test_without_its_kernel_the_fmu_runs_python_says_why_and_gives_the_same_bits(fmu2, tmp_path):
    """An interpreter that cannot load the FMU's kernel (another Python version: simulated by an FMU without
    the .so) and COOPCL_KERNEL=0 both run the core's Python code, say why, and give the bits of the
    in-process core (which runs the installed kernel)."""
    name = kernel_module_name(_digest(fmu2))
    stripped = tmp_path / fmu2.name
    with zipfile.ZipFile(fmu2) as zin, zipfile.ZipFile(stripped, "w", zipfile.ZIP_DEFLATED) as zout:
        for info in zin.infolist():
            if "clkernel" not in info.filename:
                zout.writestr(info, zin.read(info.filename))
    steps = 300
    expected = _core_outputs(steps)
    no_so = _run_child(stripped, steps)
    assert [m for m in no_so["messages"] if m.startswith("controller core: ")] == [
        f"controller core: Python (no compiled kernel: cannot import {name}: No module named '{name}')"]
    assert no_so["kernels"] == [] and no_so["y"] == expected
    off = _run_child(fmu2, steps, COOPCL_KERNEL="0")
    assert [m for m in off["messages"] if m.startswith("controller core: ")] == [
        "controller core: Python (no compiled kernel: COOPCL_KERNEL=0)"]
    assert off["kernels"] == [] and off["y"] == expected
    if not KERNEL_OFF:
        on = _run_child(fmu2, steps)
        assert [m for m in on["messages"] if m.startswith("controller core: ")] == [
            f"controller core: compiled kernel {name}"]
        assert on["kernels"] == [name] and on["y"] == expected


# ------------------------------------------------------------------ build errors

def _sources(tmp_path, monkeypatch, edit):
    """build_fmu reading a copy of controller_fmu/ with one file edited."""
    here = tmp_path / "controller_fmu"
    shutil.copytree(build.HERE, here, ignore=shutil.ignore_patterns("__pycache__", "*.so"))
    edit(here)
    monkeypatch.setattr(build, "HERE", here)


@pytest.mark.parametrize("how, found", [("missing", 0), ("twice", 2)])
def test_build_fails_unless_the_core_names_its_kernel_exactly_once(tmp_path, monkeypatch, how, found):
    line = build.KERNEL_LINE

    def edit(here):
        text = (here / "core.py").read_text()
        assert text.count(line) == 1
        new = line.replace("controller_fmu._kernel", "somewhere.else") if how == "missing" else line + "\n" + line
        (here / "core.py").write_text(text.replace(line, new))

    _sources(tmp_path, monkeypatch, edit)
    with pytest.raises(BuildError, match=rf"core\.py must contain the line .*_KERNEL_MODULE.* exactly once "
                                         rf"\(found {found}\)"):
        build_fmu(1, tmp_path / "out")
    assert not (tmp_path / "out" / "coopcl_controller_n1.fmu").exists()


@pytest.mark.skipif(not LINUX, reason="the kernel is compiled into the FMU on Linux only")
def test_a_kernel_that_does_not_compile_fails_the_build_naming_the_command_and_the_error(tmp_path, monkeypatch):
    def edit(here):
        with open(here / "kernel.c", "a") as fh:
            fh.write("\n#error this kernel is broken on purpose\n")

    _sources(tmp_path, monkeypatch, edit)
    with pytest.raises(BuildError) as err:
        build_fmu(1, tmp_path / "out")
    text = str(err.value)
    assert text.startswith("build-fmu: compiling the kernel failed (")
    assert "-ffp-contract=off" in text and "-DCOOPCL_KERNEL_NAME=coopcl_clkernel_" in text and "kernel.c" in text
    assert "this kernel is broken on purpose" in text
    assert not (tmp_path / "out" / "coopcl_controller_n1.fmu").exists()
