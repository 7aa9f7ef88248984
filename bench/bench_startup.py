"""Where a 10-ms run's start-up goes, piece by piece: `python bench/bench_startup.py [--repeat R]`.

Runs `coopcl run paper-example-1 --set duration=0.01 --quiet` in fresh processes of this interpreter (medians of
``--repeat``): the whole process, `python -c pass`, then processes under `python -X importtime` whose imports
are summed by package (each module's own time, so nothing counts twice), and processes that import
first what a run imports (so the pieces after it hold no import) and times the run's pieces by wrapping the
functions that do them. Run it with the interpreter of the install to measure (a wheel install has bytecode; an
editable one under PYTHONDONTWRITEBYTECODE=1 compiles coopcl's modules at every start).
"""
from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

RUN = ["run", "paper-example-1", "--set", "duration=0.01", "--quiet", "--overwrite"]
GROUPS = {  # import groups: a module belongs to the first whose prefix it has
    "numpy": ("numpy",), "fmpy (with lxml, attrs)": ("fmpy", "lxml", "attrs", "attr"), "pybullet": ("pybullet",),
    "filelock": ("filelock",), "importlib.metadata": ("importlib.metadata",), "tomli_w": ("tomli_w",),
    "coopcl": ("coopcl",),
}
# (label, module, attribute path): the pieces of a run after its imports, timed around these functions
PIECES = [
    ("parse the command line", "coopcl.orchestrator.cli", "build_parser"),
    ("read and validate the scenario", "coopcl.orchestrator.cli", "load_scenario"),
    ("check the controller and wiring (no file touched)", "coopcl.orchestrator.master", "check_setup"),
    ("lock the run folder", "coopcl.orchestrator.runfolder", "FolderLock.acquire"),
    ("make the plant (Bullet client, bodies)", "coopcl.orchestrator.master", "make_plant"),
    ("the FMU from the cache (digest, checksum)", "coopcl.controller_fmu.build", "cached_fmu"),
    ("load and initialise the FMU", "coopcl.orchestrator.controllers", "FmuController.__init__"),
    ("the step loop (10 steps)", "coopcl.orchestrator.simulator", "Simulator.run"),
    ("summary.json (log read back, scored, versions)", "coopcl.orchestrator.master", "write_summary"),
    ("commit the run folder", "coopcl.orchestrator.runfolder", "RunTransaction.commit"),
]

_HARNESS = r"""
import importlib, json, sys, time
t0 = time.perf_counter()
for m in {modules!r}:
    try:
        importlib.import_module(m)
    except Exception:
        pass
t_imports = time.perf_counter() - t0
from coopcl.orchestrator import master
times = {{}}
def wrap(label, owner, name):
    f = getattr(owner, name)
    def timed(*a, **k):
        t = time.perf_counter()
        try:
            return f(*a, **k)
        finally:
            times[label] = times.get(label, 0.0) + time.perf_counter() - t
    setattr(owner, name, timed)
for label, mod, path in {pieces!r}:
    owner = importlib.import_module(mod)
    *outer, name = path.split(".")
    for part in outer:
        owner = getattr(owner, part)
    wrap(label, owner, name)
from coopcl.orchestrator.cli import main
t = time.perf_counter()
code = main({argv!r})
times["the whole run after its imports (main)"] = time.perf_counter() - t
print(json.dumps({{"imports_s": t_imports, "times": times, "code": code}}))
"""


def _timed(cmd, env=None) -> tuple[float, subprocess.CompletedProcess]:
    t = time.perf_counter()
    out = subprocess.run(cmd, capture_output=True, text=True, env=env)
    return time.perf_counter() - t, out


def _import_groups(stderr: str) -> tuple[dict, float, list[str]]:
    """Import time by group (the sum of its modules' own times, so that nothing counts twice), the total, and
    every module imported, in order."""
    groups = dict.fromkeys([*GROUPS, "the standard library and the rest"], 0.0)
    total, modules = 0.0, []
    for line in stderr.splitlines():
        m = re.match(r"import time:\s+(\d+) \|\s+(\d+) \|( *)(\S+)", line)
        if not m:
            continue
        own, name = int(m.group(1)) / 1e6, m.group(4)
        modules.append(name)
        total += own
        group = next((g for g, prefixes in GROUPS.items()
                      if any(name == p or name.startswith(p + ".") for p in prefixes)), None)
        groups[group or "the standard library and the rest"] += own
    return groups, total, modules


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args(argv)
    py = sys.executable
    coopcl = str(Path(py).parent / "coopcl")
    med = statistics.median
    with open("/proc/loadavg") as fh:
        load_before = " ".join(fh.read().split()[:3])
    with tempfile.TemporaryDirectory() as tmp:
        out = str(Path(tmp) / "run")
        argv_run = [*RUN, "--out", out]
        _timed([coopcl, *argv_run])  # the cache warm
        whole, passes, cpu = [], [], []
        for _ in range(args.repeat):
            passes.append(_timed([py, "-c", "pass"])[0])
            t0 = os.times()
            whole.append(_timed([coopcl, *argv_run])[0])
            t1 = os.times()
            cpu.append((t1.children_user - t0.children_user) + (t1.children_system - t0.children_system))
        imp = [_timed([py, "-X", "importtime", "-m", "coopcl.orchestrator.cli", *argv_run]) for _ in range(args.repeat)]
        parsed = [_import_groups(o.stderr) for _, o in imp]
        modules = parsed[0][2]
        pieces = []
        for _ in range(args.repeat):
            code = _HARNESS.format(modules=modules, pieces=PIECES, argv=argv_run)
            _, o = _timed([py, "-c", code])
            pieces.append(json.loads(o.stdout.splitlines()[-1]))
    with open("/proc/loadavg") as fh:
        load_after = " ".join(fh.read().split()[:3])
    print(f"{py}; PYTHONDONTWRITEBYTECODE={os.environ.get('PYTHONDONTWRITEBYTECODE', '')!r}; load average "
          f"{load_before} before, {load_after} after; medians of {args.repeat}\n")
    print("| piece | ms | what it is for |\n|---|---|---|")
    print(f"| the whole process (`coopcl run ... --set duration=0.01`) | {1e3 * med(whole):.0f} | (CPU: "
          f"{1e3 * med(cpu):.0f} ms) |")
    print(f"| the interpreter (`python -c pass`) | {1e3 * med(passes):.0f} | Python and site |")
    print(f"| all imports (`-X importtime`, the sum of the modules' own times) | {1e3 * med(p[1] for p in parsed):.0f} | |")
    for g in parsed[0][0]:
        print(f"| imports: {g} | {1e3 * med(p[0][g] for p in parsed):.0f} | |")
    labels = [lab for lab, _m, _p in PIECES] + ["the whole run after its imports (main)"]
    for lab in labels:
        vals = [p["times"].get(lab, 0.0) for p in pieces]
        print(f"| {lab} | {1e3 * med(vals):.1f} | |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
