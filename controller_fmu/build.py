"""Build the controller: native FMI 2.0 / 3.0 Co-Simulation FMUs, the in-process library, and the
pythonfmu flavour of the FMU.

Native FMUs (the default everywhere): the C controller (``clcore.c``) behind coopcl's own FMI
interface (``fmu_instance.c`` and ``fmi2_api.c`` or ``fmi3_api.c``), compiled here with the system C
compiler (``$CC``, else ``cc``) into ``binaries/linux64/<modelIdentifier>.so``. The FMU also carries
its C sources, the FMI headers and a build description in ``sources/``, so that a host on another
platform can compile it; the binary needs nothing but libc and libm. ``model.h``/``model.c`` (the
variable table for N agents) and the model description are generated from one declaration,
``controller_fmu/parameters.py``.

The in-process library (``cached_core_library``) is ``clcore.c`` alone, compiled with the same flags,
so the FMUs and ``coopcl run --controller inprocess`` give the same bytes.

The pythonfmu flavour (``build_fmu(..., flavour="python")``, ``coopcl build-fmu --python``) wraps the
readable Python reference ``core.py`` for a researcher who changes it; it runs only inside a host
that has CPython with numpy (docs/fmu.md).

Builds are cached by a digest of everything that goes into them (``cached_fmu``), checked against
their recorded SHA-256 before every use and rebuilt when damaged.
"""
from __future__ import annotations

import errno
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
import uuid
import warnings
import zipfile
from pathlib import Path

from . import parameters as P
from .models import model as get_model

HERE = Path(__file__).resolve().parent

__all__ = ["build_fmu", "cached_fmu", "cached_core_library", "cached_library", "fmu_digest", "fmu_file_name", "model_identifier",
           "BuildError", "CFLAGS", "UNITS", "cache_root"]

# C99, no FP contraction (FMA) and no fast-math: every build of clcore.c gives the same bits on a platform.
CFLAGS = ["-std=c99", "-O2", "-ffp-contract=off", "-fno-fast-math", "-fPIC", "-fvisibility=hidden",
          "-Wall", "-Wextra"]
CORE_SOURCES = ("clcore.c", "clcore.h", "cl_params.h", "numtext.c", "numtext.h")
FMU_SOURCES = ("fmu_instance.c", "fmu_instance.h", "numtext.c", "numtext.h")
FLAVOURS = ("native", "python")
# coopcl's own builds of the controller (clcore.h): the in-process library exports the cl_* functions; the FMUs
# built here link the same object and keep everything but the FMI functions local with a version script.
OWN_DEFINES = {"CL_EXPORT_API": "1"}


class BuildError(RuntimeError):
    """The FMU cannot be built on this machine; the message says why."""


def _version() -> str:
    """coopcl's installed version ("0+unknown" in a source tree that is not installed), read once per process."""
    from coopcl.orchestrator import installed_version

    return installed_version()


def fmu_file_name(n_agents: int, fmi_version: int = 2, flavour: str = "native", model: str = "cl") -> str:
    suffix = "" if (fmi_version, flavour) == (2, "native") else ("_fmi3" if flavour == "native" else "_python")
    return get_model(model).identifier.format(n=n_agents) + suffix + ".fmu"


def model_identifier(n_agents: int, fmi_version: int = 2, flavour: str = "native", model: str = "cl") -> str:
    return fmu_file_name(n_agents, fmi_version, flavour, model)[:-4]


def cache_root(cache_dir: str | os.PathLike | None = None) -> Path:
    """``cache_dir``, else ``$COOPCL_CACHE``, else the platform's user cache folder for coopcl (platformdirs:
    ``~/.cache/coopcl`` on Linux, ``~/Library/Caches/coopcl`` on macOS, ``%LOCALAPPDATA%\\coopcl\\Cache``)."""
    if cache_dir or os.environ.get("COOPCL_CACHE"):
        return Path(cache_dir or os.environ["COOPCL_CACHE"])
    import platformdirs

    return Path(platformdirs.user_cache_dir("coopcl", appauthor=False))


class CacheWarning(UserWarning):
    """A file in coopcl's cache was not the one built there; it was built again."""


def _cache_folder(folder: Path) -> Path:
    """``folder`` (inside the cache) made, or a BuildError naming the cache when it cannot be."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        root = cache_root()
        probe = root
        while not probe.exists() and probe != probe.parent:
            probe = probe.parent
        named = f"COOPCL_CACHE={os.environ['COOPCL_CACHE']}" if os.environ.get("COOPCL_CACHE") else f"the cache {root}"
        if probe.exists() and not probe.is_dir():
            why = "is a file, not a folder" if probe == root else f"cannot be made: {probe} is a file"
        else:
            why = f"cannot be written ({exc.strerror or exc})"
        raise BuildError(f"{named}: {why} (coopcl's build cache; set COOPCL_CACHE to a folder)") from None
    return folder


def _lock(folder: Path):
    """An exclusive lock on a cache folder (``folder/.lock``), waiting for the process that holds it."""
    import filelock

    return filelock.FileLock(str(folder / ".lock"))


# ------------------------------------------------------------------ compiling
def _find_cc() -> str:
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if not cc:
        raise BuildError("build-fmu: no C compiler found (set CC, or install gcc): the controller is C code "
                         "compiled on this machine")
    return cc


_compiler_ids: dict[tuple, str] = {}  # this process's compiler identities, by the compiler file's identity


def _compiler_id() -> str:
    """The compiler's own version line (part of every digest: another compiler, another build).

    ``cc --version`` runs once per compiler file: its line is kept in this process and in the cache
    (``cc/<digest>/id``), under a digest of the compiler's path as given, the file it resolves to and that
    file's size, modification and change times and inode. Installing another compiler in its place changes
    them, so the line is read again and every digest that holds it changes (docs/decisions.md, "The
    compiler's identity")."""
    cc = _find_cc()
    try:
        exe = shutil.which(cc) or cc
        real = os.path.realpath(exe)
        st = os.stat(real)
    except OSError:  # not a file we can look at: ask the compiler itself every time
        return _compiler_version_line(cc)
    key = (cc, exe, real, st.st_size, st.st_mtime_ns, st.st_ctime_ns, st.st_ino, st.st_dev)
    if key in _compiler_ids:
        return _compiler_ids[key]
    try:
        record = cache_root() / "cc" / _digest([repr(key).encode()]) / "id"
    except Exception:  # no cache folder can be named (platformdirs missing): keep it in this process only
        record = None
    line = None
    if record is not None:
        try:
            text = record.read_text()
            line = text[:-1] if text.endswith("\n") and text.startswith(cc + ":") else None
        except (OSError, UnicodeDecodeError):
            pass
    if line is None:
        line = _compiler_version_line(cc)
        if record is not None and line != cc:  # a compiler that answered
            try:
                record.parent.mkdir(parents=True, exist_ok=True)
                part = record.with_name(f"id.{os.getpid()}.part")
                part.write_text(line + "\n")
                os.replace(part, record)
            except OSError:  # a cache that cannot be written: the line is still right, only not kept
                pass
    _compiler_ids[key] = line
    return line


def _compiler_version_line(cc: str) -> str:
    try:
        res = subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30)
        return cc + ":" + (res.stdout.splitlines() or [""])[0]
    except (OSError, subprocess.SubprocessError):
        return cc


def _fmi_headers(fmi_version: int) -> list[Path]:
    import fmpy

    folder = Path(fmpy.__file__).parent / "c-code"
    names = (("fmi2Functions.h", "fmi2FunctionTypes.h", "fmi2TypesPlatform.h") if fmi_version == 2 else
             ("fmi3Functions.h", "fmi3FunctionTypes.h", "fmi3PlatformTypes.h"))
    paths = [folder / n for n in names]
    missing = [p for p in paths if not p.is_file()]
    if missing:
        raise BuildError(f"build-fmu: fmpy's FMI {fmi_version} header {missing[0]} is missing")
    return paths


def _compile(sources: list[Path], out: Path, include: list[Path], defines: dict[str, str] | None = None,
             kind: str = "shared", exports: str | None = None) -> None:
    """Compile ``sources`` into a ``kind`` of "shared" library, "object" file or "program"; ``exports``: a glob
    of the only symbols the shared library exports (GNU ld version script), e.g. "fmi2*" for an FMU."""
    cc = _find_cc()
    mode = {"shared": ["-shared"], "object": ["-c"], "program": []}[kind]
    cmd = [cc, *mode, *CFLAGS, *[f"-I{d}" for d in include],
           *[f"-D{k}={v}" for k, v in (defines or {}).items()], "-o", str(out), *map(str, sources)]
    if kind != "object":
        cmd.append("-lm")
    if exports:
        script = out.with_name(out.name + ".map")
        script.write_text(f"{{ global: {exports}; local: *; }};\n")
        cmd.append(f"-Wl,--version-script={script}")
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        if ("File too large" in res.stderr or "File size limit" in res.stderr) and limit_note(errno.EFBIG):
            raise OSError(errno.EFBIG, f"compiling failed (File too large{limit_note(errno.EFBIG)})", str(out))
        lines = [x for x in res.stderr.strip().splitlines() if "error" in x.lower()] or res.stderr.strip().splitlines()
        raise BuildError(f"build-fmu: compiling {', '.join(Path(str(x)).name for x in sources)} failed with "
                         f"{Path(cc).name}: {(lines or ['no message'])[0].strip()}")


def limit_note(errno_: int | None) -> str:
    """For a write refused by the process's file-size limit (EFBIG): the limit, named; else ''."""
    if errno_ != errno.EFBIG:
        return ""
    try:
        import resource

        soft, _ = resource.getrlimit(resource.RLIMIT_FSIZE)
    except (ImportError, OSError, ValueError):  # no such limit on this platform
        return ""
    return "" if soft == resource.RLIM_INFINITY else f": the file-size limit (ulimit -f) is {soft} bytes"


RECORD = "sha256"  # in each build folder: the SHA-256 of every file built there, written when it was built
_checked: set[Path] = set()  # the build folders checked by this process


def _record_of(folder: Path) -> dict[str, str] | None:
    try:
        lines = (folder / RECORD).read_text().splitlines()
        return dict(reversed(line.split("  ", 1)) for line in lines if line)
    except (OSError, ValueError, UnicodeDecodeError):
        return None


def _damaged(folder: Path, path: Path) -> str:
    """Why the build in ``folder`` cannot be used ('' if it can): ``path`` or another file it made is missing,
    or not the bytes recorded when it was built."""
    record = _record_of(folder)
    if not path.is_file():
        return "missing"
    if record is None or path.name not in record:
        return "no record"
    for name, digest in record.items():
        try:
            if _sha256(folder / name) != digest:
                return f"{folder / name} is not the file built there (its SHA-256 differs from the one recorded)"
        except OSError:
            return f"{folder / name} is missing"
    return ""


def _built_once(path: Path, build) -> Path:
    """``path`` in the cache, made by ``build(out)`` into a temporary file of the same name once: under a lock,
    so that several processes asking at once build it once, and moved into place whole.

    The SHA-256 of every file the build leaves in the folder is recorded when it is built, and checked
    before the first use in a process: a file that is not what was built (a bit flipped, a truncated or
    replaced file) is built again, with a warning naming it, never linked or loaded."""
    folder = path.parent
    if folder in _checked and path.is_file():
        return path
    if not _damaged(folder, path):
        _checked.add(folder)
        return path
    _cache_folder(folder)
    with _lock(folder):
        why = _damaged(folder, path)
        if why:
            if why not in ("missing", "no record"):
                warnings.warn(f"coopcl's cache {cache_root()}: {why}; built again", CacheWarning, stacklevel=3)
            for old in [*(_record_of(folder) or {}), path.name]:
                (folder / old).unlink(missing_ok=True)
            (folder / RECORD).unlink(missing_ok=True)
            with tempfile.TemporaryDirectory(dir=folder, prefix=".build-") as tmp:
                out = Path(tmp) / path.name
                build(out)
                os.replace(out, path)
            made = sorted(p for p in folder.iterdir() if p.is_file() and not p.name.startswith(".") and p.name != RECORD)
            part = folder / (RECORD + ".part")
            part.write_text("".join(f"{_sha256(p)}  {p.name}\n" for p in made))
            os.replace(part, folder / RECORD)
    _checked.add(folder)
    return path


def _core_object(cache_dir: str | os.PathLike | None = None) -> Path:
    """clcore.c compiled once (an object file in the cache): the FMUs and the in-process library link the
    same machine code, and a build of another FMU does not compile it again."""
    folder = cache_root(cache_dir) / "obj" / core_library_digest()

    def build(out: Path) -> None:
        _compile([HERE / "clcore.c"], out, [HERE], OWN_DEFINES, kind="object")
        _compile([HERE / "numtext.c"], out.with_name("numtext.o"), [HERE], OWN_DEFINES, kind="object")
        os.replace(out.with_name("numtext.o"), folder / "numtext.o")  # before clcore.o: its presence means both

    return _built_once(folder / "clcore.o", build)


def _digest(parts: list[bytes]) -> str:
    h = hashlib.sha256()
    for p in parts:
        h.update(hashlib.sha256(p).digest())
    return h.hexdigest()[:16]


def core_library_digest() -> str:
    return _digest([(HERE / n).read_bytes() for n in CORE_SOURCES] + [" ".join(CFLAGS).encode(), repr(OWN_DEFINES).encode(),
                                                                        _compiler_id().encode()])


def cached_core_library(cache_dir: str | os.PathLike | None = None) -> Path:
    """The C controller as a shared library for ctypes (``native.py``), compiled on first use."""
    def build(out: Path) -> None:
        obj = _core_object(cache_dir)
        _compile([obj, obj.with_name("numtext.o")], out, [HERE])

    return _built_once(cache_root(cache_dir) / "lib" / core_library_digest() / "libcoopcl_clcore.so", build)


def cached_library(name: str, sources: list[Path], headers: list[Path], defines: dict[str, str] | None = None,
                   cache_dir: str | os.PathLike | None = None) -> Path:
    """``lib<name>.so``, the C ``sources`` compiled with ``CFLAGS`` (``-I`` their folder) for ctypes, on first use.

    ``headers``: the files they include. The cache folder ``lib/<digest>`` is named by a digest of every
    source and header, the flags, ``defines`` and the compiler, so a change to any of them builds anew. Safe
    when several processes ask at once, as ``cached_core_library``. Raises ``BuildError`` (no compiler, or
    compiling failed)."""
    flags = [" ".join(CFLAGS), repr(sorted((defines or {}).items())), _compiler_id()]
    digest = _digest([name.encode(), *[p.read_bytes() for p in [*sources, *headers]], *map(str.encode, flags)])
    return _built_once(cache_root(cache_dir) / "lib" / digest / f"lib{name}.so",
                       lambda out: _compile(list(sources), out, [sources[0].parent], defines))


# ------------------------------------------------------------------ the variable table
# SI base-unit exponents of every unit the FMU uses (FMI 2.0, 2.2.2; FMI 3.0, 2.4.3).
UNITS = {
    "m": {"m": 1}, "m/s": {"m": 1, "s": -1}, "m/s2": {"m": 1, "s": -2}, "s": {"s": 1}, "1/s": {"s": -1},
    "kg": {"kg": 1}, "kg/m": {"kg": 1, "m": -1}, "N": {"kg": 1, "m": 1, "s": -2}, "N.s/m": {"kg": 1, "s": -1},
    "m4/s2": {"m": 4, "s": -2},
}
# The physical quantity of every unit the FMU uses: its variables' ``quantity`` and the type definitions.
QUANTITIES = {
    "m": "Length", "m/s": "Velocity", "m/s2": "Acceleration", "s": "Time", "1/s": "Rate", "kg": "Mass",
    "kg/m": "DragCoefficient", "N": "Force", "N.s/m": "TranslationalDampingConstant",
    "m4/s2": "HistoryStackEigenvalue",
}
# Without SOURCE_DATE_EPOCH and a git checkout of the sources (e.g. an installed wheel), generationDateAndTime
# is this fixed time, the time stamp of every file in the FMU's zip.
FIXED_GENERATION_TIME = "2020-01-01T00:00:00Z"
# Steps of the default experiment: the FMU Compliance Checker's default number of output points, so that its
# default step (stopTime / 500) is the FMU's fixed step.
DEFAULT_EXPERIMENT_STEPS = 500


def variables(n_agents: int, model: str = "cl") -> list[dict]:
    """Every FMU variable of ``model`` in value-reference order: time, inputs, outputs, parameters."""
    m = get_model(model)
    rows = [dict(name="time", causality="independent", type="Real", unit="s", start=0.0, variability="continuous",
                 description="simulation time t, s")]
    for name, causality, kind, unit, desc in m.signal_table(n_agents):
        rows.append(dict(name=name, causality=causality, type=kind, unit=unit, description=desc,
                         start=False if kind == "Boolean" else 0.0,
                         variability="continuous" if causality == "input" else "discrete"))
    for name, p, i, j in m.parameter_names(n_agents):
        start = p.default[j] if isinstance(p.default, tuple) else p.default
        if p.choices:
            start = p.choices.index(start)
        desc = p.description.format(i=i) if i is not None else p.description
        if p.components:
            desc += f", {p.components[j]}"
        bounds = p.bounds_text() if p.type != "Boolean" else ""
        if p.min_exclusive:  # FMI has no exclusive bounds: the description says it, the FMU checks it
            desc += f" ({bounds.split(',')[0]})"
        rows.append(dict(name=name, causality="parameter", type=p.type, unit=p.unit, description=desc, start=start,
                         variability="fixed", min=None if (p.min is None or p.min_exclusive) else p.min,
                         max=p.max, initial="exact"))
    for vr, row in enumerate(rows):
        row["vr"] = vr
    return rows


def _token(digest: str) -> str:
    return "{" + str(uuid.UUID(hex=hashlib.sha256(digest.encode()).hexdigest()[:32])) + "}"


def model_header(n_agents: int, identifier: str, token: str, model: str = "cl") -> tuple[str, str]:
    """model.h and model.c of the FMU: its identity, variable table and model functions (fmu_instance.h)."""
    m = get_model(model)
    rows = variables(n_agents, model)
    n_in = sum(1 for r in rows if r["causality"] == "input")
    n_out = sum(1 for r in rows if r["causality"] == "output")
    n_par = sum(1 for r in rows if r["causality"] == "parameter")
    x = m.prefix
    functions = [f'#include "{m.header}"', f"#define MODEL_CHECK {x}_check", f"#define MODEL_SIZE {x}_size",
                 f"#define MODEL_INIT(mem, size, n, p, t0, why, len) {x}_init(mem, size, n, p, t0, why, len)",
                 f"#define MODEL_STEP(mem, u, y, why, len) {x}_step(mem, u, y, why, len)",
                 f"#define MODEL_VALIDATE {x}_validate", f"#define MODEL_TIME(mem) {x}_time(mem)",
                 f"#define MODEL_STEPS(mem) {x}_steps(mem)", f"#define MODEL_STEP_SIZE(mem) {x}_step_size(mem)",
                 f"#define MODEL_WHY_LEN {x.upper()}_WHY_LEN", ""]
    h = [f"/* model.h: GENERATED by coopcl build-fmu: {m.title}, {n_agents} agents. */", "#ifndef MODEL_H",
         "#define MODEL_H", "", *functions,
         f"#define MODEL_IDENTIFIER {identifier}", f'#define MODEL_IDENTIFIER_STRING "{identifier}"',
         f'#define INSTANTIATION_TOKEN "{token}"', f"#define N_AGENTS {n_agents}", f"#define N_INPUTS {n_in}",
         f"#define N_OUTPUTS {n_out}", f"#define N_PARAMETERS {n_par}", "#define VR_INPUTS 1",
         f"#define VR_OUTPUTS {1 + n_in}", f"#define VR_PARAMETERS {1 + n_in + n_out}",
         f"#define N_VARIABLES {len(rows)}", "",
         "enum { T_REAL = 0, T_INTEGER = 1, T_BOOLEAN = 2 };",
         "enum { C_INDEPENDENT = 0, C_INPUT = 1, C_OUTPUT = 2, C_PARAMETER = 3 };",
         "typedef struct { const char* name; unsigned char type, causality; double start; } fmu_variable;",
         "#if !defined(CL_EXPORT_API) && defined(__GNUC__) && !defined(_WIN32)",
         "#pragma GCC visibility push(hidden) /* internal to the binary: only the FMI functions are exported */",
         "#endif", "extern const fmu_variable VARIABLES[N_VARIABLES];",
         "#if !defined(CL_EXPORT_API) && defined(__GNUC__) && !defined(_WIN32)", "#pragma GCC visibility pop",
         "#endif", "", "#endif", ""]
    types = {"Real": "T_REAL", "Integer": "T_INTEGER", "Boolean": "T_BOOLEAN"}
    caus = {"independent": "C_INDEPENDENT", "input": "C_INPUT", "output": "C_OUTPUT", "parameter": "C_PARAMETER"}
    c = [f"/* model.c: GENERATED by coopcl build-fmu for {n_agents} agents. */", '#include "model.h"', "",
         "const fmu_variable VARIABLES[N_VARIABLES] = {"]
    for r in rows:
        c.append(f'    {{"{r["name"]}", {types[r["type"]]}, {caus[r["causality"]]}, {float(r["start"])!r}}},')
    c += ["};", ""]
    return "\n".join(h), "\n".join(c)


def _xml_number(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    return repr(float(v))


def _start(r) -> str:
    if r["type"] == "Boolean":
        return "true" if r["start"] else "false"
    if r["type"] == "Integer":
        return str(int(r["start"]))
    return repr(float(r["start"]))


def _description_text(n_agents: int, model: str = "cl") -> str:
    what = " and the estimates at t" if model == "cl" else ""
    return (f"coopcl {_version()}: {get_model(model).describe(n_agents)}. Inputs: measurements at t; outputs read "
            f"after doStep(t, h): the forces to hold over [t, t+h){what} (masters stamp them t + h). Fixed "
            "communication step (parameter 'step'). Native code.")


def generation_time() -> str:
    """generationDateAndTime, reproducible: SOURCE_DATE_EPOCH (the reproducible-builds convention), else the
    time of the last git commit of these sources, else FIXED_GENERATION_TIME."""
    import datetime

    def utc(seconds: int) -> str:
        return datetime.datetime.fromtimestamp(seconds, datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")

    epoch = os.environ.get("SOURCE_DATE_EPOCH", "").strip()
    if epoch:
        if not epoch.isdigit():
            raise BuildError(f"SOURCE_DATE_EPOCH: must be a whole number of seconds since 1970, got {epoch!r}")
        return utc(int(epoch))
    try:
        res = subprocess.run(["git", "log", "-1", "--format=%ct", "--", "."], cwd=HERE, capture_output=True,
                             text=True, timeout=30)
        if res.returncode == 0 and res.stdout.strip().isdigit():
            return utc(int(res.stdout.strip()))
    except (OSError, subprocess.SubprocessError):
        pass
    return FIXED_GENERATION_TIME


def _type_definitions(units: list[str], fmi_version: int) -> str:
    if fmi_version == 2:
        types = "".join(f'    <SimpleType name="{QUANTITIES[u]}"><Real quantity="{QUANTITIES[u]}" unit="{u}"/>'
                        "</SimpleType>\n" for u in units)
    else:
        types = "".join(f'    <Float64Type name="{QUANTITIES[u]}" quantity="{QUANTITIES[u]}" unit="{u}"/>\n'
                        for u in units)
    return "  <TypeDefinitions>\n" + types + "  </TypeDefinitions>\n"


def _physical(r) -> list[str]:
    """The unit, quantity and declared type of a Real variable with a unit."""
    if r["type"] != "Real" or not r.get("unit"):
        return []
    q = QUANTITIES[r["unit"]]
    return [f'declaredType="{q}"', f'quantity="{q}"', f'unit="{r["unit"]}"']


def model_description(n_agents: int, fmi_version: int, identifier: str, token: str, sources: list[str],
                      model: str = "cl") -> str:
    from xml.sax.saxutils import quoteattr  # here, not at import: a run that only uses the cached FMU never needs it

    rows = variables(n_agents, model)
    if fmi_version == 2:
        # FMI 2.0 (2.2.7): the independent variable time is implicitly present when none is declared, and a
        # declared one must have no start value, which FMI Library's older releases (libcosim's) then
        # report as an error. The binary keeps time at value reference 0.
        rows = [r for r in rows if r["causality"] != "independent"]
    step = P.GLOBAL_PARAMETERS[1].default
    units = sorted({r["unit"] for r in rows if r["unit"]})
    unknown = [u for u in units if u not in UNITS or u not in QUANTITIES]
    if unknown:
        raise BuildError(f"unit {unknown[0]!r} has no definition in coopcl.controller_fmu.build.UNITS and QUANTITIES")
    attrs = (f'modelName="{identifier}" description={quoteattr(_description_text(n_agents, model))} '
             f'author="coopcl developers" version="{_version()}" license="MIT" '
             f'generationTool="coopcl {_version()}" generationDateAndTime="{generation_time()}" '
             'variableNamingConvention="structured"')
    cats = ('  <LogCategories>\n'
            '    <Category name="logStatusError" description="errors: a misuse of the FMU or an invalid value, '
            'with the reason"/>\n'
            '    <Category name="logDebug" description="the controller\'s set-up at instantiation and '
            'initialisation"/>\n'
            '  </LogCategories>\n')
    unit_defs = "  <UnitDefinitions>\n" + "".join(
        f'    <Unit name="{u}"><BaseUnit ' + " ".join(f'{k}="{v}"' for k, v in UNITS[u].items()) + "/></Unit>\n"
        for u in units) + "  </UnitDefinitions>\n"
    default = (f'  <DefaultExperiment startTime="0" stopTime="{DEFAULT_EXPERIMENT_STEPS * step!r}" '
               f'stepSize="{step!r}"/>\n')
    types = _type_definitions(units, fmi_version)
    out_index = [i + 1 for i, r in enumerate(rows) if r["causality"] == "output"]  # FMI 2: 1-based positions
    out_vrs = [r["vr"] for r in rows if r["causality"] == "output"]
    lines = ['<?xml version="1.0" encoding="UTF-8"?>']
    if fmi_version == 2:
        lines.append(f'<fmiModelDescription fmiVersion="2.0" {attrs} guid="{token}" numberOfEventIndicators="0">')
        lines.append(f'  <CoSimulation modelIdentifier="{identifier}" canHandleVariableCommunicationStepSize="false" '
                     'canInterpolateInputs="false" maxOutputDerivativeOrder="0" canRunAsynchronuously="false" '
                     'canBeInstantiatedOnlyOncePerProcess="false" canNotUseMemoryManagementFunctions="true" '
                     'canGetAndSetFMUstate="true" canSerializeFMUstate="true" providesDirectionalDerivative="false">')
        lines.append("    <SourceFiles>")
        lines += [f'      <File name="{s}"/>' for s in sources if s.endswith(".c")]
        lines.append("    </SourceFiles>")
        lines.append("  </CoSimulation>")
        body = unit_defs + types + cats + default
        lines.append(body.rstrip("\n"))
        lines.append("  <ModelVariables>")
        for r in rows:
            a = [f'name="{r["name"]}"', f'valueReference="{r["vr"]}"', f'description={quoteattr(r["description"])}',
                 f'causality="{r["causality"]}"', f'variability="{r["variability"]}"']
            if r["causality"] in ("output", "parameter"):
                a.append('initial="exact"')
            t = {"Real": "Real", "Integer": "Integer", "Boolean": "Boolean"}[r["type"]]
            ta = _physical(r)
            ta.append(f'start="{_start(r)}"')
            if r.get("min") is not None:
                ta.append(f'min="{_xml_number(int(r["min"]) if r["type"] == "Integer" else r["min"])}"')
            if r.get("max") is not None:
                ta.append(f'max="{_xml_number(int(r["max"]) if r["type"] == "Integer" else r["max"])}"')
            lines.append(f'    <ScalarVariable {" ".join(a)}><{t} {" ".join(ta)}/></ScalarVariable>'.replace(" />", "/>"))
        lines.append("  </ModelVariables>")
        lines.append("  <ModelStructure>")
        lines.append("    <Outputs>")
        lines += [f'      <Unknown index="{i}" dependencies=""/>' for i in out_index]
        lines.append("    </Outputs>")
        lines.append("  </ModelStructure>")
    else:
        lines.append(f'<fmiModelDescription fmiVersion="3.0" {attrs} instantiationToken="{token}">')
        lines.append(f'  <CoSimulation modelIdentifier="{identifier}" canHandleVariableCommunicationStepSize="false" '
                     'canGetAndSetFMUState="true" canSerializeFMUState="true" providesDirectionalDerivatives="false" '
                     'providesAdjointDerivatives="false" canBeInstantiatedOnlyOncePerProcess="false" '
                     'hasEventMode="false" providesIntermediateUpdate="false" canReturnEarlyAfterIntermediateUpdate="false" '
                     'maxOutputDerivativeOrder="0"/>')
        lines.append((unit_defs + types + cats + default).rstrip("\n"))
        lines.append("  <ModelVariables>")
        for r in rows:
            t = {"Real": "Float64", "Integer": "Int32", "Boolean": "Boolean"}[r["type"]]
            a = [f'name="{r["name"]}"', f'valueReference="{r["vr"]}"', f'description={quoteattr(r["description"])}',
                 f'causality="{r["causality"]}"', f'variability="{r["variability"]}"']
            if r["causality"] in ("output", "parameter"):
                a.append('initial="exact"')
            a += _physical(r)
            if r["causality"] != "independent":
                a.append(f'start="{_start(r)}"')
            if r.get("min") is not None:
                a.append(f'min="{_xml_number(int(r["min"]) if r["type"] == "Integer" else r["min"])}"')
            if r.get("max") is not None:
                a.append(f'max="{_xml_number(int(r["max"]) if r["type"] == "Integer" else r["max"])}"')
            lines.append(f'    <{t} {" ".join(a)}/>')
        lines.append("  </ModelVariables>")
        lines.append("  <ModelStructure>")
        lines += [f'    <Output valueReference="{vr}" dependencies=""/>' for vr in out_vrs]
        lines.append("  </ModelStructure>")
    lines.append("</fmiModelDescription>")
    return "\n".join(lines) + "\n"


def _build_description(identifier: str, fmi_version: int, c_files: list[str]) -> str:
    files = "".join(f'      <SourceFile name="{f}"/>\n' for f in c_files)
    return ('<?xml version="1.0" encoding="UTF-8"?>\n<fmiBuildDescription fmiVersion="3.0">\n'
            f'  <BuildConfiguration modelIdentifier="{identifier}">\n'
            f'    <SourceFileSet language="C99" compilerOptions="{" ".join(CFLAGS[1:5])}">\n{files}'
            f'      <PreprocessorDefinition name="FMI_VERSION" value="{fmi_version}"/>\n'
            '      <IncludeDirectory name="."/>\n    </SourceFileSet>\n    <Library name="m"/>\n'
            '  </BuildConfiguration>\n</fmiBuildDescription>\n')


def source_build_command(identifier: str, c_files: list[str], suffix: str = ".so") -> list[str]:
    """The one compile command of an FMU's sources/ (run in that folder; ``cc`` any C99 compiler): the one in
    sources/README.txt and docs/fmu.md, and, with a ``-target``, coopcl's cross builds."""
    return ["cc", "-shared", "-fPIC", *CFLAGS[:4], "-fvisibility=hidden", "-I.", "-o", f"{identifier}{suffix}",
            *c_files, "-lm"]


def _sources_readme(identifier: str, c_files: list[str]) -> str:
    return (f"{identifier}: the C sources of this FMU (C99, libc and libm only).\n\n"
            "Build the binary for your platform from this folder, e.g. with gcc or clang:\n\n"
            f"    {' '.join(source_build_command(identifier, c_files))}\n\n"
            "-ffp-contract=off and no fast-math keep the results bit-identical to coopcl's own builds on the\n"
            "same platform. Only the fmi2*/fmi3* functions are exported, with or without -fvisibility=hidden.\n"
            "The binary needs the C maths library (exp, sqrt, floor, lround): keep -lm, which some build tools\n"
            "drop (fmpy's compile does; in a host process that has no libm loaded such a binary does not load).\n"
            "buildDescription.xml says the same for tools that read it.\n")


# ------------------------------------------------------------------ native FMUs
def fmu_digest(n_agents: int, fmi_version: int = 2, flavour: str = "native", model: str = "cl") -> str:
    """A hash of everything that goes into the FMU."""
    if flavour == "python":
        from .build_python import python_fmu_digest

        return python_fmu_digest(n_agents)
    m = get_model(model)
    names = [*m.sources, *m.headers, *FMU_SOURCES, f"fmi{fmi_version}_api.c", "build.py", "parameters.py", "models.py"]
    parts = [(HERE / n).read_bytes() for n in names]
    parts += [p.read_bytes() for p in _fmi_headers(fmi_version)]
    parts += [f"model={model};N={n_agents};fmi={fmi_version};v={_version()};{' '.join(CFLAGS)}".encode(),
              _compiler_id().encode()]
    return _digest(parts)


def platform_folder(fmi_version: int) -> str:
    """The binaries/ folder for this machine: FMI 2.0's linux64, FMI 3.0's <arch>-linux."""
    import platform

    arch = {"amd64": "x86_64", "arm64": "aarch64"}.get(platform.machine().lower(), platform.machine().lower())
    if fmi_version == 2:
        return "linux64" if arch == "x86_64" else f"{arch}-linux"
    return f"{arch}-linux"


def _zip_write(z: zipfile.ZipFile, name: str, data: bytes, mode: int = 0o644) -> None:
    """One file, reproducibly (fixed time stamp); ``mode``: its Unix permissions (binaries 0o755)."""
    info = zipfile.ZipInfo(name, date_time=(2020, 1, 1, 0, 0, 0))
    info.compress_type = zipfile.ZIP_DEFLATED
    info.create_system = 3  # Unix, so that external_attr holds the permissions
    info.external_attr = (0o100000 | mode) << 16
    z.writestr(info, data)


def _check_n(n_agents) -> int:
    if isinstance(n_agents, bool) or int(n_agents) != n_agents or not 1 <= n_agents <= P.MAX_AGENTS:
        raise ValueError(f"--agents: must be an integer from 1 to {P.MAX_AGENTS}, got {n_agents!r}")
    return int(n_agents)


def build_fmu(n_agents: int, out_dir: str | os.PathLike = ".", fmi_version: int = 2,
              flavour: str = "native", cache_dir: str | os.PathLike | None = None, model: str = "cl",
              platforms: str | list[str] | None = None, warn=None) -> Path:
    """Write the controller FMU for N agents into ``out_dir`` and return its path (see the module docstring).

    ``platforms``: None or "host", the binary of this machine, compiled with its C compiler (the default);
    "all" or a list of names of ``cross.PLATFORMS``, those binaries cross-compiled with zig (the ``ziglang``
    package); a platform that cannot be built is left out with one line to ``warn`` (default: stderr), the
    others are built. The file appears whole or not at all (written under a temporary name, then renamed)."""
    made = not os.path.lexists(out_dir)
    try:
        return _build_fmu(n_agents, out_dir, fmi_version, flavour, cache_dir, model, platforms, warn)
    except BaseException as exc:
        if made:  # a build that failed leaves no folder it made
            shutil.rmtree(out_dir, ignore_errors=True)
        if not isinstance(exc, OSError) or exc.errno != errno.EFBIG:
            raise
        raise OSError(exc.errno, f"building the FMU failed (File too large{limit_note(exc.errno)})",
                      str(out_dir)) from None


def _build_fmu(n_agents: int, out_dir, fmi_version: int, flavour: str, cache_dir, model: str, platforms=None,
               warn=None) -> Path:
    n = _check_n(n_agents)
    targets = None
    if platforms not in (None, "host", ["host"]):
        from .cross import resolve_platforms

        targets = resolve_platforms(platforms)
        if flavour != "native":
            raise ValueError("--platforms: the pythonfmu flavour has no binaries to cross-build")
    if flavour not in FLAVOURS:
        raise ValueError(f"flavour: must be one of {FLAVOURS}, got {flavour!r}")
    if fmi_version not in (2, 3):
        raise ValueError(f"--fmi: must be 2 or 3, got {fmi_version!r}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    m = get_model(model)
    dest = out_dir / fmu_file_name(n, fmi_version, flavour, model)
    if flavour == "python":
        if model != "cl":
            raise ValueError("--python: the pythonfmu flavour is of the CL controller only")
        if fmi_version != 2:
            raise ValueError("--python: the pythonfmu flavour is FMI 2.0 only")
        from .build_python import build_python_fmu

        return build_python_fmu(n, dest)
    if targets is None and not sys.platform.startswith("linux"):
        raise BuildError("build-fmu: binaries are built for Linux (linux64) only; on another platform compile "
                         "the FMU's sources/ (see sources/README.txt)")
    identifier = model_identifier(n, fmi_version, model=model)
    digest = fmu_digest(n, fmi_version, model=model)
    token = _token(digest)
    api = f"fmi{fmi_version}_api.c"
    model_h, model_c = model_header(n, identifier, token, model)
    c_files = [*m.sources, "numtext.c", "fmu_instance.c", api, "model.c"]
    with tempfile.TemporaryDirectory(prefix="coopcl_build_") as tmp:
        src = Path(tmp) / "sources"
        src.mkdir()
        for name in dict.fromkeys([*m.sources, *m.headers, *FMU_SOURCES, api]):
            shutil.copy(HERE / name, src / name)
        for header in _fmi_headers(fmi_version):
            shutil.copy(header, src / header.name)
        (src / "model.h").write_text(model_h)
        (src / "model.c").write_text(model_c)
        if targets is None:
            binary = Path(tmp) / f"{identifier}.so"
            if model == "cl":  # the controller's machine code is the in-process library's: one object for both
                obj = _core_object(cache_dir)
                objects = [obj, obj.with_name("numtext.o"),
                           *[src / f for f in c_files if f not in ("clcore.c", "numtext.c")]]
            else:
                objects = [src / f for f in c_files]
            _compile(objects, binary, [src], {"FMI_VERSION": str(fmi_version), **OWN_DEFINES},
                     exports=f"fmi{fmi_version}*")
            binaries = {f"binaries/{platform_folder(fmi_version)}/{identifier}.so": binary.read_bytes()}
        else:
            from .cross import cross_binaries

            binaries = cross_binaries(src, identifier, c_files, fmi_version, targets, Path(tmp) / "cross",
                                      cache_root(cache_dir), warn)
        md = model_description(n, fmi_version, identifier, token, sorted(p.name for p in src.iterdir()), model)
        part = dest.with_name(dest.name + ".part")
        with zipfile.ZipFile(part, "w") as z:
            _zip_write(z, "modelDescription.xml", md.encode())
            for name, data in sorted(binaries.items()):
                _zip_write(z, name, data, mode=0o755)
            for f in sorted(src.iterdir()):
                _zip_write(z, f"sources/{f.name}", f.read_bytes())
            _zip_write(z, "sources/buildDescription.xml", _build_description(identifier, fmi_version, c_files).encode())
            _zip_write(z, "sources/README.txt", _sources_readme(identifier, c_files).encode())
            _zip_write(z, "documentation/index.html", _documentation(n, fmi_version, model).encode())
        os.replace(part, dest)
    return dest


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def cached_fmu(n_agents: int, cache_dir: str | os.PathLike | None = None, fmi_version: int = 2,
               flavour: str = "native", model: str = "cl") -> Path:
    """The FMU for N from the cache, built on first use.

    Safe when several processes ask at once (the workers of a sweep): the first builds under an
    exclusive lock on the cache folder, the others wait and then use its file. Each use checks the
    file against the SHA-256 recorded when it was built; a damaged or truncated cached FMU is
    rebuilt, never used.
    """
    n = _check_n(n_agents)
    folder = cache_root(cache_dir) / "fmu" / fmu_digest(n, fmi_version, flavour, model)
    path = folder / fmu_file_name(n, fmi_version, flavour, model)
    record = folder / "sha256"

    def intact() -> bool:
        try:
            return path.is_file() and record.read_text().strip() == _sha256(path)
        except OSError:
            return False

    if intact():
        return path
    _cache_folder(folder)
    with _lock(folder):
        if not intact():
            if path.is_file() and record.is_file():
                warnings.warn(f"coopcl's cache {cache_root(cache_dir)}: {path} is not the file built there (its "
                              f"SHA-256 differs from the one recorded); built again", CacheWarning, stacklevel=2)
            path.unlink(missing_ok=True)
            record.unlink(missing_ok=True)
            build_fmu(n, folder, fmi_version, flavour, cache_dir=cache_dir, model=model)
            tmp = record.with_name("sha256.part")
            tmp.write_text(_sha256(path) + "\n")
            os.replace(tmp, record)
    return path


def cache_contents(cache_dir: str | os.PathLike | None = None) -> list[Path]:
    root = cache_root(cache_dir)
    return sorted(p for p in root.glob("*/*") if p.is_dir()) if root.is_dir() else []


def _documentation(n_agents: int, fmi_version: int, model: str = "cl") -> str:
    from html import escape

    def table(rows):
        head = "<tr><th>name</th><th>value reference</th><th>causality</th><th>type</th><th>unit</th>" \
               "<th>start</th><th>meaning</th></tr>"
        body = "".join("<tr>" + "".join(f"<td>{escape(str(c))}</td>" for c in r) + "</tr>" for r in rows)
        return f"<table>{head}{body}</table>"

    rows = [(r["name"], r["vr"], r["causality"], r["type"], r["unit"], r["start"], r["description"])
            for r in variables(n_agents, model)]
    return (f"<html><body><h1>{escape(get_model(model).title)}</h1>"
            f"<p>N = {n_agents} agents. FMI {fmi_version}.0 Co-Simulation, native code (C99, libc and libm). "
            "Fixed communication step: every doStep must have the step size of the parameter 'step', and start at "
            "the start time plus a whole number of steps. The outputs read after doStep(t_k, h) are the commands to "
            "hold over [t_k, t_k + h) and the estimates at t_k they were computed from; masters usually stamp them "
            "t_k + h. Errors (a misuse, an invalid parameter or input) return "
            f"fmi{fmi_version}Error with a message to the logger (category logStatusError) and leave the outputs at "
            "their last good values.</p>"
            f"<h2>Variables</h2>{table(rows)}</body></html>")
