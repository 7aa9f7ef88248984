"""Build the controller FMU for N agents with pythonfmu.

The FMU is generated from ``slave_template.py`` and ships a copy of
``core.py``. Module names inside the FMU carry a hash of the sources, so an FMU
never shares a module with another FMU or with the host's coopcl.
"""
from __future__ import annotations

import fcntl
import hashlib
import os
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent

__all__ = ["build_fmu", "cached_fmu", "fmu_digest", "fmu_file_name"]


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("coopcl")
    except Exception:  # running from a source tree that is not installed
        return "0+unknown"


def fmu_digest(n_agents: int) -> str:
    """A hash of everything that goes into the FMU for this N."""
    h = hashlib.sha256()
    for name in ("core.py", "slave_template.py", "build.py"):
        h.update((HERE / name).read_bytes())
    h.update(f"N={n_agents};v={_version()}".encode())
    try:
        import pythonfmu

        h.update(pythonfmu.__version__.encode())
    except Exception:
        pass
    return h.hexdigest()[:12]


def fmu_file_name(n_agents: int) -> str:
    return f"coopcl_controller_n{n_agents}.fmu"


def build_fmu(n_agents: int, out_dir: str | os.PathLike = ".") -> Path:
    """Write ``coopcl_controller_n{N}.fmu`` into ``out_dir`` and return its path."""
    if int(n_agents) != n_agents or n_agents < 1:
        raise ValueError(f"--agents: must be an integer >= 1, got {n_agents!r}")
    from pythonfmu.builder import FmuBuilder

    digest = fmu_digest(n_agents)
    core_module = f"coopcl_clcore_{digest}"
    script_module = f"coopcl_clctrl_n{n_agents}_{digest}"
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    dest = out_dir / fmu_file_name(n_agents)
    with tempfile.TemporaryDirectory(prefix="coopcl_fmu_") as tmp:
        tmp = Path(tmp)
        src = tmp / "src"
        src.mkdir()
        core_file = src / f"{core_module}.py"
        core_file.write_bytes((HERE / "core.py").read_bytes())
        script = (HERE / "slave_template.py").read_text()
        script = (script.replace("@CORE_MODULE@", core_module)
                  .replace("@N_AGENTS@", str(int(n_agents)))
                  .replace("@VERSION@", _version()))
        script_file = src / f"{script_module}.py"
        script_file.write_text(script)
        doc = tmp / "documentation"
        doc.mkdir()
        (doc / "index.html").write_text(_documentation(n_agents))
        before = set(sys.modules)
        try:
            tmp_fmu = tmp / dest.name
            FmuBuilder.build_FMU(script_file, dest=tmp_fmu, project_files=[core_file],
                                 documentation_folder=doc, canHandleVariableCommunicationStepSize=False)
        finally:
            # The builder imports the script to read its model description; drop those
            # modules and the temporary path so this process stays clean.
            for name in set(sys.modules) - before:
                if name.startswith(("coopcl_clcore_", "coopcl_clctrl_")):
                    del sys.modules[name]
            while str(src) in sys.path:
                sys.path.remove(str(src))
        os.replace(tmp_fmu, dest)  # never a half-written FMU under the final name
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


def _documentation(n_agents: int) -> str:
    from .core import parameter_table, signal_names

    ins, outs = signal_names(n_agents)
    rows = "".join(f"<tr><td>{n}</td><td>{t}</td><td>{u}</td><td>{d}</td></tr>"
                   for n, t, u, d, _ in parameter_table(n_agents))
    return ("<html><body><h1>coopcl concurrent-learning controller</h1>"
            f"<p>N = {n_agents} agents. Inputs: {', '.join(ins)}.</p><p>Outputs: {', '.join(outs)}.</p>"
            "<h2>Parameters</h2><table><tr><th>name</th><th>type</th><th>unit</th><th>meaning</th></tr>"
            f"{rows}</table></body></html>")
