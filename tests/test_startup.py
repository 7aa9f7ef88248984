"""What a short run's start-up loads and asks, held without a clock: the modules in ``sys.modules`` after
``import coopcl`` and after a 10-ms run, the package versions read without importlib.metadata (the same
answers), and the compiler's identity asked once and kept, a changed compiler still changing every digest.

About 5 s (two subprocesses that run 10 ms of paper example 1, two that import coopcl).
"""
from __future__ import annotations

import importlib.metadata
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

# Modules a run does not use: the tools (figures, tables, progress bars, studies, videos, the pythonfmu build, the
# environments, the second engine) and what the start-up reads without (importlib.metadata).
NOT_IN_A_RUN = ("matplotlib", "pandas", "dask", "distributed", "tqdm", "imageio", "imageio_ffmpeg", "pythonfmu",
                "gymnasium", "pettingzoo", "mujoco", "scipy", "PIL", "importlib.metadata")

_PROBE = """
import json, sys
{code}
print(json.dumps(sorted(sys.modules)))
"""


def _modules_after(code: str, cwd: Path) -> set[str]:
    out = subprocess.run([sys.executable, "-c", _PROBE.format(code=code)], capture_output=True, text=True, cwd=cwd,
                         env=dict(os.environ))
    assert out.returncode == 0, out.stderr[-2000:]
    return set(json.loads(out.stdout.splitlines()[-1]))


def test_import_coopcl_loads_nothing_it_does_not_use(tmp_path):
    mods = _modules_after("import coopcl", tmp_path)
    assert not {"numpy", "fmpy", "pybullet", "coopcl.orchestrator.master", "coopcl.orchestrator.scenario",
                *NOT_IN_A_RUN} & mods
    mods = _modules_after("import coopcl; coopcl.ScenarioError; coopcl.__version__", tmp_path)  # looked up on use
    assert "coopcl.orchestrator.scenario" in mods and not {*NOT_IN_A_RUN, "coopcl.api"} & mods


def test_a_short_run_loads_only_what_it_uses(tmp_path):
    out = tmp_path / "run"
    run = ("from coopcl.orchestrator.cli import main\n"
           f"assert main(['run', 'paper-example-1', '--set', 'duration=0.01', '--quiet', '--out', {str(out)!r}]) == 0")
    _modules_after(run, tmp_path)  # the builds in the cache (a first run compiles, under the cache's file locks)
    mods = _modules_after(run, tmp_path)
    assert {"numpy", "fmpy", "coopcl.orchestrator.master"} <= mods  # it ran
    assert sorted(set(NOT_IN_A_RUN) & mods) == []
    assert not {"coopcl.orchestrator.plots", "coopcl.orchestrator.animate", "coopcl.orchestrator.sweep", "coopcl.api",
                "coopcl.envs"} & mods
    versions = json.loads((out / "summary.json").read_text())["versions"]
    for name in ("numpy", "pybullet", "fmpy", "pythonfmu", "coopcl"):  # what importlib.metadata says
        assert versions[name] == _metadata_version(name), name


def _metadata_version(name: str) -> str | None:
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return None
    except KeyError:  # no Version field, as read by the importlib_metadata backport's finder, which joins
        return None   # sys.meta_path once any module of the process imports it (the stdlib's gives None)


@pytest.fixture
def fresh_versions():
    from coopcl import orchestrator

    def clear():
        orchestrator.distribution_version.cache_clear()
        orchestrator._distributions.cache_clear()

    clear()
    yield orchestrator.distribution_version
    clear()


@pytest.mark.parametrize("backport", [False, True], ids=["as-the-process-is", "with-importlib_metadata"])
def test_versions_are_importlib_metadata_s(tmp_path, monkeypatch, fresh_versions, backport):
    if backport:  # importing the backport (a dependency may) puts its finder first for every distribution lookup
        pytest.importorskip("importlib_metadata")
    names = ["numpy", "pybullet", "fmpy", "pythonfmu", "coopcl", "tomli-w", "tomli_w", "PyBullet", "attrs",
             "no-such-distribution-here"]
    site = tmp_path / "site"
    for folder, text in (("Foo_Bar-1.2.post1.dist-info", "Metadata-Version: 2.1\nName: Foo.Bar\nVersion: 1.2.post1\n"
                                                        "\nVersion: 9 (the description, not the header)\n"),
                         ("noversion-1.0.dist-info", "Metadata-Version: 2.1\nName: noversion\n"),
                         ("twice-1.0.dist-info", "Metadata-Version: 2.1\nName: twice\nVersion: 1.0\n"),
                         ("twice-2.0.dist-info", "Metadata-Version: 2.1\nName: twice\nVersion: 2.0\n"),
                         ("legacy-3.0.egg-info", "Metadata-Version: 1.1\nName: legacy\nVersion: 3.0\n")):
        (site / folder).mkdir(parents=True)
        (site / folder / ("PKG-INFO" if folder.endswith("egg-info") else "METADATA")).write_text(text)
    monkeypatch.syspath_prepend(str(site))
    importlib.invalidate_caches()
    names += ["foo-bar", "Foo.Bar", "foo_bar", "noversion", "twice", "legacy"]
    assert {n: fresh_versions(n) for n in names} == {n: _metadata_version(n) for n in names}
    assert fresh_versions("foo-bar") == "1.2.post1"


def test_the_compiler_is_asked_once_and_a_changed_compiler_changes_the_digests(tmp_path, monkeypatch):
    from coopcl.controller_fmu import build

    cc = tmp_path / "bin" / "cc"
    cc.parent.mkdir()

    def install(version: str) -> None:  # a compiler (the system's, under another version line), put in place as
        part = cc.with_name("cc.new")  # a package manager does: a new file renamed over the old one
        part.write_text(f'#!/bin/sh\nif [ "$1" = --version ]; then echo "testcc {version}"; exit 0; fi\nexec cc "$@"\n')
        part.chmod(0o755)
        os.replace(part, cc)

    install("1.0")
    monkeypatch.setenv("CC", str(cc))
    monkeypatch.setenv("COOPCL_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(build, "_compiler_ids", {})
    asked = []
    real_run = subprocess.run
    monkeypatch.setattr(build.subprocess, "run", lambda cmd, *a, **k: (asked.append(cmd), real_run(cmd, *a, **k))[1])
    first = build.core_library_digest()
    assert build._compiler_id() == f"{cc}:testcc 1.0" and asked == [[str(cc), "--version"]]
    monkeypatch.setattr(build, "_compiler_ids", {})  # another process: the line comes from the cache
    assert build.core_library_digest() == first and len(asked) == 1
    assert [p.name for p in (tmp_path / "cache" / "cc").iterdir()] and not (tmp_path / "cache" / "lib").exists()
    install("2.0")  # another compiler at the same path: its file changed, so it is asked again
    assert build._compiler_id() == f"{cc}:testcc 2.0" and len(asked) == 2
    assert build.core_library_digest() != first


def test_every_c_source_a_run_compiles_is_in_the_wheel():
    """A wheel (a normal install) holds every C file compiled on first use: without cloop.c an installed coopcl
    runs the Python loop, slower, with no error (summary.json's loop says why)."""
    import fnmatch
    import tomllib

    root = Path(__file__).resolve().parents[1]
    cfg = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]
    folders = {pkg: root / (cfg["package-dir"].get(pkg) or cfg["package-dir"][pkg.rsplit(".", 1)[0]] + "/" +
                            pkg.rsplit(".", 1)[1]) for pkg in cfg["packages"] if pkg != "coopcl"}
    data = cfg["package-data"]
    missing = []
    for top in ("plant", "controller_fmu", "orchestrator"):
        for f in sorted((root / top).rglob("*.[ch]")):
            pkg = max((p for p, d in folders.items() if d in f.parents), key=lambda p: len(str(folders[p])))
            rel = f.relative_to(folders[pkg]).as_posix()
            if not any(fnmatch.fnmatch(rel, g) for g in [*data.get(pkg, ()), *data.get("*", ())]):
                missing.append(f"{pkg}: {rel}")
    assert missing == []


@pytest.mark.parametrize("given, expected", [
    ({}, {"OPENBLAS_NUM_THREADS": "1"}),
    ({"OPENBLAS_NUM_THREADS": "4"}, {"OPENBLAS_NUM_THREADS": "4"}),
    ({"GOTO_NUM_THREADS": "3"}, {"GOTO_NUM_THREADS": "3"}),
    ({"OMP_NUM_THREADS": "2"}, {"OMP_NUM_THREADS": "2"}),
    ({"PATH": "/bin"}, {"PATH": "/bin", "OPENBLAS_NUM_THREADS": "1"}),
])
def test_the_command_chooses_one_blas_thread_unless_the_user_did(given, expected):
    from coopcl._command import prepare_environment

    env = dict(given)
    prepare_environment(env)
    assert env == expected


@pytest.mark.skipif(not Path("/proc/self/task").is_dir() or (os.cpu_count() or 1) < 2,
                    reason="counts the process's threads in /proc/self/task, on more than one core")
def test_numpy_starts_no_blas_threads_in_the_command(tmp_path):
    count = "import numpy, os; numpy.ones((4, 4)) @ numpy.ones((4, 4)); print(len(os.listdir('/proc/self/task')))"
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "GOTO_NUM_THREADS",
                                                             "OMP_NUM_THREADS")}

    def threads(code):
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, env=env)
        assert out.returncode == 0, out.stderr
        return int(out.stdout.split()[-1])

    assert threads(count) > 1  # numpy's OpenBLAS on its own: a thread per core
    assert threads("from coopcl._command import prepare_environment; prepare_environment()\n" + count) == 1
    # the command's own entry points go through it
    from importlib.metadata import entry_points
    assert [e.value for e in entry_points(group="console_scripts", name="coopcl")] == ["coopcl._command:main"]
    assert "from coopcl._command import main" in (Path(__file__).parents[1] / "coopcl" / "__main__.py").read_text()
