"""Build the controller FMU for N agents with pythonfmu.

The FMU is generated from ``slave_template.py`` and ships a copy of
``core.py``. Module names inside the FMU carry a hash of the sources, so an FMU
never shares a module with another FMU or with the host's coopcl.

pythonfmu 0.7 writes no units (its ``Real`` has no ``unit`` attribute), so the
model description is post-processed here: ``UnitDefinitions`` with SI base-unit
exponents, a ``unit`` on every Real that has one (from the one signal and
parameter table in ``core.py``), and ``generationTool`` naming coopcl and
pythonfmu with their versions.

On Linux the FMU's binary is coopcl's status shim (``status_shim.c``, compiled
here with the system C compiler, ``$CC`` or ``cc``) in front of pythonfmu's
library, so that an error the slave logs comes back as fmi2Error, and so that
fmi2SetReal of inputs and fmi2GetReal of inputs and outputs are done in C on the
slave's value array (see docs/decisions.md, "FMI conventions"). The Windows
binary is pythonfmu's own.

The core's compiled kernel (``kernel.c``) ships too: on Linux it is compiled here as a
CPython extension for the building interpreter, ``resources/coopcl_clkernel_<hash><EXT_SUFFIX>``,
and the core's copy is rewritten to import it under that name. An interpreter of
another version does not find it and runs the core's Python arithmetic (docs/decisions.md,
"The compiled kernel: how it is built and found").
"""
from __future__ import annotations

import fcntl
import hashlib
import os
import re
import shutil
import subprocess
import sys
import sysconfig
import tempfile
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

HERE = Path(__file__).resolve().parent

__all__ = ["build_fmu", "cached_fmu", "fmu_digest", "fmu_file_name", "model_identifier", "BuildError"]

INNER_LIBRARY = "pythonfmu-export.so"  # pythonfmu's binary, beside the shim (name fixed in status_shim.c)
# The line of core.py that names the compiled kernel's module; the FMU's copy names its own.
KERNEL_LINE = '_KERNEL_MODULE = "controller_fmu._kernel"'
# No FP contraction (FMA) and no fast-math: the kernel must give the bits of core.py's Python floats.
# setup.py compiles the installed kernel with these too.
KERNEL_FLAGS = ["-O2", "-ffp-contract=off", "-fno-fast-math"]


class BuildError(RuntimeError):
    """The FMU cannot be built on this machine; the message says why."""


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("coopcl")
    except Exception:  # running from a source tree that is not installed
        return "0+unknown"


def fmu_digest(n_agents: int) -> str:
    """A hash of everything that goes into the FMU for this N."""
    h = hashlib.sha256()
    for name in ("core.py", "slave_template.py", "build.py", "status_shim.c", "kernel.c"):
        h.update((HERE / name).read_bytes())
    h.update(f"N={n_agents};v={_version()}".encode())
    # The kernel in the FMU is compiled for this interpreter: another one gets its own FMU from the cache.
    h.update(f";ext={sysconfig.get_config_var('EXT_SUFFIX')}".encode())
    try:
        import pythonfmu

        h.update(pythonfmu.__version__.encode())
    except Exception:
        pass
    return h.hexdigest()[:12]


def fmu_file_name(n_agents: int) -> str:
    return f"coopcl_controller_n{n_agents}.fmu"


def model_identifier(n_agents: int) -> str:
    return f"coopcl_controller_n{n_agents}"


def kernel_module_name(digest: str) -> str:
    """The compiled kernel's module name inside the FMU of this digest."""
    return f"coopcl_clkernel_{digest}"


def _core_copy(source: str, kernel_module: str) -> str:
    """core.py's text with its kernel module line naming the FMU's own kernel."""
    pattern = re.compile("^" + re.escape(KERNEL_LINE) + "[ \t]*(#.*)?$", re.MULTILINE)
    found = pattern.findall(source)
    if len(found) != 1:
        raise BuildError(f"build-fmu: controller_fmu/core.py must contain the line {KERNEL_LINE!r} exactly once "
                         f"(found {len(found)}): the FMU's copy of the core names its compiled kernel there")
    return pattern.sub(lambda m: f'_KERNEL_MODULE = "{kernel_module}"' + (f"  {m.group(1)}" if m.group(1) else ""),
                       source)


def build_fmu(n_agents: int, out_dir: str | os.PathLike = ".") -> Path:
    """Write ``coopcl_controller_n{N}.fmu`` into ``out_dir`` and return its path."""
    if int(n_agents) != n_agents or n_agents < 1:
        raise ValueError(f"--agents: must be an integer >= 1, got {n_agents!r}")
    from pythonfmu.builder import FmuBuilder

    digest = fmu_digest(n_agents)
    core_module = f"coopcl_clcore_{digest}"
    kernel_module = kernel_module_name(digest)
    script_module = f"coopcl_clctrl_n{n_agents}_{digest}"
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    dest = out_dir / fmu_file_name(n_agents)
    with tempfile.TemporaryDirectory(prefix="coopcl_fmu_") as tmp:
        tmp = Path(tmp)
        src = tmp / "src"
        src.mkdir()
        core_file = src / f"{core_module}.py"
        core_file.write_text(_core_copy((HERE / "core.py").read_text(encoding="utf-8"), kernel_module),
                             encoding="utf-8")
        script = (HERE / "slave_template.py").read_text()
        script = (script.replace("@CORE_MODULE@", core_module)
                  .replace("@N_AGENTS@", str(int(n_agents)))
                  .replace("@VERSION@", _version())
                  .replace("@MODEL_NAME@", model_identifier(n_agents)))
        script_file = src / f"{script_module}.py"
        script_file.write_text(script)
        doc = tmp / "documentation"
        doc.mkdir()
        (doc / "index.html").write_text(_documentation(n_agents))
        before = set(sys.modules)
        try:
            tmp_fmu = tmp / dest.name
            FmuBuilder.build_FMU(script_file, dest=tmp_fmu, project_files=[core_file],
                                 documentation_folder=doc, canHandleVariableCommunicationStepSize=False,
                                 canGetAndSetFMUstate=True, canSerializeFMUstate=True)
        finally:
            # The builder imports the script to read its model description; drop those
            # modules and the temporary path so this process stays clean.
            for name in set(sys.modules) - before:
                if name.startswith(("coopcl_clcore_", "coopcl_clctrl_")):
                    del sys.modules[name]
            while str(src) in sys.path:
                sys.path.remove(str(src))
        linux = sys.platform.startswith("linux")
        shim = _compile_shim(tmp) if linux else None
        kernel = _compile_kernel(tmp, kernel_module) if linux else None
        final = tmp / "final.fmu"
        _rewrite_fmu(tmp_fmu, final, n_agents, shim, script_module, kernel)
        os.replace(final, dest)  # never a half-written FMU under the final name
    return dest


def cached_fmu(n_agents: int, cache_dir: str | os.PathLike | None = None) -> Path:
    """The FMU for N from the cache, built on first use.

    Safe when several processes ask at once (the workers of a sweep): the first
    builds under an exclusive lock on the cache folder, the others wait and then
    use its file, so one FMU (one checksum) serves every run of a given N.
    """
    root = Path(cache_dir or os.environ.get("COOPCL_CACHE") or Path.home() / ".cache" / "coopcl")
    folder = root / "fmu" / fmu_digest(n_agents)
    path = folder / fmu_file_name(n_agents)
    if path.exists():
        return path
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / ".lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file is closed
        if not path.exists():
            build_fmu(n_agents, folder)
    return path


# SI base-unit exponents of every unit the FMU uses (FMI 2.0, section 2.2.2).
UNITS = {
    "m": {"m": 1}, "m/s": {"m": 1, "s": -1}, "m/s2": {"m": 1, "s": -2}, "s": {"s": 1}, "1/s": {"s": -1},
    "kg": {"kg": 1}, "kg/m": {"kg": 1, "m": -1}, "N": {"kg": 1, "m": 1, "s": -2}, "N.s/m": {"kg": 1, "s": -1},
    "m4/s2": {"m": 4, "s": -2},
}


def variable_units(n_agents: int) -> dict[str, str]:
    """The unit of every FMU variable that has one, by name."""
    from .core import parameter_table, signal_table

    units = {name: unit for name, _, unit, _ in signal_table(n_agents) if unit}
    units.update({name: unit for name, _, unit, _, _ in parameter_table(n_agents) if unit})
    return units


def _model_description(xml: bytes, n_agents: int) -> bytes:
    import pythonfmu

    root = ET.fromstring(xml)
    root.set("generationTool", f"coopcl {_version()} (pythonfmu {pythonfmu.__version__})")
    units = variable_units(n_agents)
    unknown = sorted(set(units.values()) - set(UNITS))
    if unknown:
        raise ValueError(f"unit {unknown[0]!r} has no definition in controller_fmu.build.UNITS")
    defs = ET.Element("UnitDefinitions")
    for name in sorted(set(units.values())):
        ET.SubElement(ET.SubElement(defs, "Unit", name=name), "BaseUnit",
                      {k: str(v) for k, v in UNITS[name].items()})
    # FMI 2.0 element order: CoSimulation, UnitDefinitions, TypeDefinitions, LogCategories, ...
    cosim = root.find("CoSimulation")
    root.insert(list(root).index(cosim) + 1, defs)
    for var in root.iter("ScalarVariable"):
        unit = units.get(var.get("name"))
        real = var.find("Real")
        if unit and real is not None:
            real.set("unit", unit)
    ET.indent(root, space="  ")
    return ET.tostring(root, encoding="UTF-8", xml_declaration=True) + b"\n"


def _find_cc(what: str) -> str:
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if not cc:
        raise BuildError(f"build-fmu: no C compiler found (set CC, or install gcc): {what} is compiled on Linux")
    return cc


def _compile_shim(tmp: Path) -> Path:
    cc = _find_cc("the FMU's status shim (controller_fmu/status_shim.c)")
    out = tmp / "status_shim.so"
    cmd = [cc, "-shared", "-fPIC", "-O2", "-fvisibility=hidden", "-Wall", "-Wextra",
           "-o", str(out), str(HERE / "status_shim.c"), "-ldl"]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        raise BuildError(f"build-fmu: compiling the status shim failed ({' '.join(cmd)}):\n{res.stderr.strip()}")
    return out


def _compile_kernel(tmp: Path, kernel_module: str) -> Path:
    """kernel.c as a CPython extension module named ``kernel_module``, for this interpreter's version."""
    cc = _find_cc("the controller core's kernel (controller_fmu/kernel.c)")
    paths = sysconfig.get_paths()
    includes = dict.fromkeys([paths["include"], paths["platinclude"]])  # usually one folder
    out = tmp / (kernel_module + sysconfig.get_config_var("EXT_SUFFIX"))
    cmd = [cc, "-shared", "-fPIC", *KERNEL_FLAGS, f"-DCOOPCL_KERNEL_NAME={kernel_module}",
           *[f"-I{d}" for d in includes], "-o", str(out), str(HERE / "kernel.c")]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        raise BuildError(f"build-fmu: compiling the kernel failed ({' '.join(cmd)}):\n{res.stderr.strip()}")
    return out


def _entry_stub(script_module: str, slave_module: str) -> str:
    """The FMU's entry module (the one ``slavemodule.txt`` names): three lines.

    pythonfmu 0.7's ``findClass`` (PySlaveInstance.cpp) re-executes the entry module's source at
    every fmi2Instantiate, leaks every class that defines (through the MRO lists it never frees;
    30-50 KiB per instance with the slave defined there), and decrements the module dict's
    reference count once more than it increments it. So the entry module defines no class: it
    imports the slave class from a module that is imported once, and keeps one reference to its
    own globals per execution, which balances the extra decrement.
    """
    return (f'"""pythonfmu entry point of the coopcl controller FMU (the slave: {slave_module}.py)."""\n'
            f"import {slave_module} as _slave\n"
            f"_slave.ENTRY_GLOBALS.append(globals())  # pythonfmu 0.7 releases this dict once per instance\n"
            f"from {slave_module} import CoopclController  # noqa: E402,F401\n")


def _rewrite_fmu(src: Path, dest: Path, n_agents: int, shim: Path | None, script_module: str,
                 kernel: Path | None = None) -> None:
    """Copy the FMU made by pythonfmu: model description completed, the slave behind a one-line entry
    module, the status shim in front of pythonfmu's binary, the compiled kernel in resources/."""
    linux_binary = f"binaries/linux64/{model_identifier(n_agents)}.so"
    entry = f"resources/{script_module}.py"
    slave_module = script_module.replace("coopcl_clctrl_", "coopcl_clslave_")
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dest, "w", zipfile.ZIP_DEFLATED) as zout:
        names = zin.namelist()
        for needed in [entry] + ([linux_binary] if shim is not None else []):
            if needed not in names:
                raise BuildError(f"build-fmu: pythonfmu wrote no {needed}")
        for info in zin.infolist():
            data = zin.read(info.filename)
            if info.filename == "modelDescription.xml":
                data = _model_description(data, n_agents)
            if info.filename == entry:
                zout.writestr(f"resources/{slave_module}.py", data)
                data = _entry_stub(script_module, slave_module).encode()
            if info.filename == linux_binary and shim is not None:
                zout.writestr(f"binaries/linux64/{INNER_LIBRARY}", data)
                data = shim.read_bytes()
            zout.writestr(info, data, compress_type=zipfile.ZIP_DEFLATED)
        if kernel is not None:
            # resources/ is on sys.path when the host imports the FMU's modules: the core's copy imports it.
            zout.write(kernel, f"resources/{kernel.name}", compress_type=zipfile.ZIP_DEFLATED)


def _documentation(n_agents: int) -> str:
    from html import escape

    from .core import parameter_table, signal_table

    def table(rows):
        head = "<tr><th>name</th><th>causality</th><th>type</th><th>unit</th><th>meaning</th></tr>"
        body = "".join("<tr>" + "".join(f"<td>{escape(str(c))}</td>" for c in r) + "</tr>" for r in rows)
        return f"<table>{head}{body}</table>"

    kernel_note = ""
    if sys.platform.startswith("linux"):
        suffix = escape(sysconfig.get_config_var("EXT_SUFFIX"))
        kernel_note = (f"<p>The core's per-step arithmetic is also compiled (resources/*{suffix}), for CPython "
                       f"{sys.version_info.major}.{sys.version_info.minor}, the interpreter that built this FMU; "
                       "on any other interpreter it runs in Python (the kernel is written to give the same bits).</p>")
    signals = [(n, c, "Real", u, d) for n, c, u, d in signal_table(n_agents)]
    params = [(n, "parameter", t, u, d) for n, t, u, d, _ in parameter_table(n_agents)]
    return ("<html><body><h1>coopcl concurrent-learning controller</h1>"
            f"<p>N = {n_agents} agents. FMI 2.0 Co-Simulation, fixed communication step. The row a master "
            "logs at t_k holds the inputs set at t_k and the outputs read after doStep(t_k, h).</p>"
            "<p>Runs on the host's Python interpreter, which needs numpy.</p>" + kernel_note +
            f"<h2>Signals</h2>{table(signals)}<h2>Parameters</h2>{table(params)}</body></html>")
