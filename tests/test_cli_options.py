"""The command line that helps: --version, help with defaults, --set, validate, the cache.

Commands that exit (``--version``, a run, a bad ``--set``) run in a subprocess; the others through
``main`` in this process. About 4 s in all (three subprocesses, one of them a 0.05-s run).
"""
import argparse
import fcntl
import os
import shutil
import subprocess
import sys
import tomllib
from importlib.metadata import version

import pytest

from conftest import ROOT
from coopcl.orchestrator.cli import build_parser, main
from coopcl.orchestrator.scenario import load_scenario


def coopcl(*args, cwd=None, env=None):
    return subprocess.run([sys.executable, "-m", "coopcl.orchestrator.cli", *map(str, args)], capture_output=True,
                          text=True, cwd=cwd or ROOT, env={**os.environ, **(env or {})})


def test_version_is_the_distributions():
    r = coopcl("--version")
    assert r.returncode == 0 and r.stdout == f"coopcl {version('coopcl')}\n" and r.stderr == ""


def _subparsers(p: argparse.ArgumentParser) -> dict:
    action = next(a for a in p._actions if isinstance(a, argparse._SubParsersAction))
    return action.choices


def test_every_argument_has_help_and_every_default_is_shown():
    """Every argument of every command, positional ones included, has a help text; an option whose default
    is a value says so with %(default)s (the value from one place) or names its default in words."""
    p = build_parser()
    for name, sub in _subparsers(p).items():
        for a in sub._actions:
            if isinstance(a, argparse._HelpAction):
                continue
            assert a.help, (name, a.dest)
            if a.default not in (None, False, [], argparse.SUPPRESS):
                assert "%(default)" in a.help or "default" in a.help, (name, a.dest, a.help)
            elif a.option_strings and not a.required and not isinstance(a, argparse._StoreTrueAction):
                assert "default" in a.help, (name, a.dest, a.help)
        text = sub.format_help()
        assert "%(default)" not in text
    assert "(default: 2)" in _subparsers(p)["build-fmu"].format_help()  # --fmi, from its default


def test_set_overrides_a_key_as_the_file_would_and_the_run_writes_it(tmp_path):
    r = coopcl("run", "paper-example-1", "--set", "duration=0.05", "--set", "payload.mass=2.0", "--set",
               "agents[2].drag=[0.1, 0.1, 0.1]", "--out", tmp_path / "run", "--controller", "inprocess", "--quiet")
    assert r.returncode == 0, r.stderr
    written = tomllib.loads((tmp_path / "run" / "scenario.toml").read_text())
    assert written["duration"] == 0.05 and written["payload"]["mass"] == 2.0
    assert written["agents"][1]["drag"] == [0.1, 0.1, 0.1] and written["agents"][0]["drag"] == [0.2061] * 3
    assert (tmp_path / "run" / "log.csv").read_text().count("\n") == 7  # t = 0 to 0.05 s every 10 ms


def test_a_bad_set_value_is_the_files_one_line_and_exit_2(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text((ROOT / "orchestrator" / "scenarios" / "paper-example-1.toml").read_text())
    r = coopcl("run", path, "--set", "payload.mass=-1", "--out", tmp_path / "run")
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr == f"coopcl: {path}: payload.mass: must be > 0, got -1.0\n"
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("arg,line", [
    ("payload.mass", "coopcl: --set: 'payload.mass': expected KEY=VALUE, e.g. payload.mass=2.0"),
    ("=2", "coopcl: --set: '=2': expected KEY=VALUE"),
    ("payload.mas=2", "coopcl: <built-in paper-example-1>: payload.mas: unknown key (known: "),
    ("plant.vehicle=blimp", "coopcl: <built-in paper-example-1>: plant.vehicle: must be one of 'point', 'quadrotor', "
                            "got 'blimp'"),
    ("duration=[1, 2", "coopcl: <built-in paper-example-1>: duration: must be a number, got a string"),
    ("agents[3].mass=1.0", "coopcl: <built-in paper-example-1>: agents[3]: no such entry (agents has 2, counted from 1)"),
    ("agents.0.mass=1.0", "coopcl: <built-in paper-example-1>: agents.0.mass: agents are counted from 1, as in the logs and "
                          "the FMU's signals (agent[1] is the first): write agents.1.mass for the first agent"),
    ("physics_substeps=1000000", "coopcl: <built-in paper-example-1>: physics_substeps: must be an integer <= 100000"),
])
def test_bad_set_arguments_are_one_line(capsys, arg, line):
    assert main(["validate", "paper-example-1", "--set", arg]) == 2
    out, err = capsys.readouterr()
    assert out == "" and err.startswith(line) and err.count("\n") == 1, err


def test_validate_prints_the_resolved_scenario(capsys):
    assert main(["validate", "paper-example-1", "--set", "plant.vehicle=quadrotor", "--set", "noise.seed=3"]) == 0
    out, err = capsys.readouterr()
    assert err == ""
    doc = tomllib.loads(out)  # a bare string (quadrotor) is read as a string
    assert doc["plant"]["vehicle"] == "quadrotor" and doc["noise"]["seed"] == 3 and "quadrotor" in doc
    from coopcl.orchestrator.scenario import dumps_toml

    assert out == dumps_toml(load_scenario("paper-example-1", **{"plant.vehicle": "quadrotor", "noise.seed": 3}))


# ------------------------------------------------------------------ the cache
@pytest.fixture
def cache(tmp_path, fmu_cache, fmu2):
    """A copy of the session's build cache (real builds in coopcl's layout: the FMU for N = 2, the in-process
    library and the object file they share), and a file beside it."""
    from coopcl.controller_fmu.build import cached_core_library

    cached_core_library()  # built once per session, like fmu2
    root = tmp_path / "cache"
    shutil.copytree(fmu_cache, root, symlinks=True, ignore=shutil.ignore_patterns(".build-*"))  # not another worker's build in progress
    (tmp_path / "beside.txt").write_text("keep me\n")
    return root


def _builds(root):
    return sorted(str(p.relative_to(root)) for p in root.glob("*/*"))


def test_cache_path_and_show(cache, capsys, monkeypatch):
    monkeypatch.setenv("COOPCL_CACHE", str(cache))
    assert main(["cache", "path"]) == 0
    assert capsys.readouterr().out == f"{cache}\n"
    assert main(["cache"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0] == str(cache) and out[1].startswith(f"  {len(_builds(cache))} builds, ")


def test_cache_clear_removes_the_builds_and_nothing_else(cache, capsys, monkeypatch):
    n = len(_builds(cache))
    assert n >= 2, _builds(cache)  # the session built the controller library and an FMU at least
    monkeypatch.setenv("COOPCL_CACHE", str(cache))
    assert main(["cache", "clear"]) == 0
    assert capsys.readouterr().out == f"{cache}: removed {n} builds\n"
    assert cache.is_dir() and list(cache.iterdir()) == []
    assert (cache.parent / "beside.txt").read_text() == "keep me\n"
    assert main(["cache", "clear"]) == 0 and capsys.readouterr().out == f"{cache}: removed 0 builds\n"


def test_cache_clear_leaves_a_build_another_process_holds(cache, capsys, monkeypatch):
    held = next(p for p in cache.glob("*/*") if (p / ".lock").is_file())
    monkeypatch.setenv("COOPCL_CACHE", str(cache))
    with open(held / ".lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        assert main(["cache", "clear"]) == 0
    assert "left 1 in use by another process" in capsys.readouterr().out
    assert _builds(cache) == [str(held.relative_to(cache))]


@pytest.mark.parametrize("where,reason", [
    ("root", "/: is the root folder, not coopcl's cache; nothing cleared"),
    ("home", "is your home folder, not coopcl's cache; nothing cleared"),
    ("above-home", "is a folder above your home folder, not coopcl's cache"),
    ("foreign", "holds notes.txt, which coopcl does not write: not coopcl's cache, nothing cleared"),
    ("project", "holds src/main.c, which coopcl does not write"),
    ("link", "holds fmu, which coopcl does not write"),
    ("file", "is not a folder; not coopcl's cache"),
])
def test_cache_clear_refuses_a_folder_that_is_not_coopcls(cache, tmp_path, where, reason):
    home = tmp_path / "home"
    home.mkdir()
    (home / ".bashrc").write_text("# mine\n")
    target = {"root": "/", "home": home, "above-home": tmp_path, "foreign": cache, "project": tmp_path / "project", "link": tmp_path / "l",
              "file": tmp_path / "beside.txt"}[where]
    if where == "foreign":
        (cache / "notes.txt").write_text("mine\n")
    if where == "project":
        (target / "src").mkdir(parents=True)
        (target / "src" / "main.c").write_text("int main;\n")
    if where == "link":  # a kind folder that is a link out of the cache
        target.mkdir()
        (target / "fmu").symlink_to(cache / "fmu")
    before = _builds(cache)
    r = coopcl("cache", "clear", env={"COOPCL_CACHE": str(target), "HOME": str(home)})
    assert r.returncode == 2 and r.stdout == "" and r.stderr.count("\n") == 1, r.stderr
    assert r.stderr.startswith("coopcl: ") and reason in r.stderr, r.stderr
    assert _builds(cache) == before and (home / ".bashrc").is_file()
