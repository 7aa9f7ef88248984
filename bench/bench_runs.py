"""What a user waits for, whole processes: `python bench/bench_runs.py [--repeat R] [--runs 100]`.

- the start-up of a 10-ms run (`coopcl run paper-example-1 --set duration=0.01`), the whole process, and its
  split: the interpreter alone (`python -c pass`), importing the CLI, the run's loop (summary.json), the rest
  (set-up of the blocks, the summary, the run folder);
- `coopcl run paper-example-1` (20 s): the real-time factor the CLI reports for its loop;
- a study of ``--runs`` 5-s runs of paper example 1 (a grid over the payload mass and the contact stiffness)
  on 2 workers (`coopcl sweep --workers 2`): its wall time and its split: the start-up (a 1-run study of one
  step: the cluster, the imports, the study folder), the runs' loops (the sum of their summary.json wall
  times, over the 2 workers) and the rest (each run's set-up, summary, files, their transfer and storing).

Each with the C loop and with the Python loop (COOPCL_LOOP=python), interleaved, medians of ``--repeat``.
"""
from __future__ import annotations

import argparse
import csv
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
COOPCL = str(BIN / "coopcl")
LOOPS = {"C loop": "", "Python loop": "python"}


def _env(loop: str) -> dict:
    env = dict(os.environ)
    env["COOPCL_LOOP"] = loop
    return env


def _timed(cmd: list, env: dict) -> tuple[float, str]:
    t0 = time.perf_counter()
    out = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if out.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)}: exit {out.returncode}: {out.stderr.strip()[-400:]}")
    return wall, out.stdout + out.stderr


def startup(repeat: int, tmp: Path) -> dict:
    med = statistics.median
    res = {"python -c pass": med([_timed([sys.executable, "-c", "pass"], os.environ)[0] for _ in range(repeat)])}
    code = "import time; t = time.perf_counter(); import coopcl.orchestrator.cli; print(time.perf_counter() - t)"
    res["import coopcl.orchestrator.cli"] = med([float(_timed([sys.executable, "-c", code], os.environ)[1].split()[-1])
                                          for _ in range(repeat)])
    walls, loops = {name: [] for name in LOOPS}, {name: [] for name in LOOPS}
    for _ in range(repeat):  # the two loops interleaved, so that a drift of the machine's load hits both alike
        for name, loop in LOOPS.items():
            out = tmp / f"startup-{loop or 'c'}"
            wall, _ = _timed([COOPCL, "run", "paper-example-1", "--set", "duration=0.01", "--quiet", "--out", str(out)],
                             _env(loop))
            walls[name].append(wall)
            summary = json.loads((out / "summary.json").read_text())
            loops[name].append(summary["wall_time_s"])
            assert summary["loop"]["path"] == ("python" if loop else "C"), summary["loop"]
    for name in LOOPS:
        res[name] = {"process_s": med(walls[name]), "loop_s": med(loops[name])}
    return res


def cli_rtf(repeat: int, tmp: Path) -> dict:
    out = {}
    for name, loop in LOOPS.items():
        rtf = []
        for _ in range(repeat):
            _, text = _timed([COOPCL, "run", "paper-example-1", "--out", str(tmp / "rtf")], _env(loop))
            rtf.append(float(re.search(r"\(([0-9.]+)x real time\)", text).group(1)))
        out[name] = statistics.median(rtf)
    return out


def study_file(tmp: Path, runs: int, duration: float) -> Path:
    a = max(1, int(round(runs ** 0.5)))
    b = max(1, runs // a)
    masses = [round(1.0 + 1.0 * i / max(1, a - 1), 6) for i in range(a)]
    stiff = [round(2.0e4 + 1.0e4 * j / max(1, b - 1), 3) for j in range(b)]
    path = tmp / f"study-{runs}-{duration:g}.toml"
    path.write_text(f'base = "paper-example-1"\ndescription = "bench: {a * b} runs of {duration:g} s"\n\n'
                    f'[set]\n"duration" = {duration!r}\n"log_interval" = {min(0.01, duration)!r}\n\n[grid]\n"payload.mass" = {masses!r}\n'
                    f'"contact.stiffness" = {stiff!r}\n')
    return path


def study(runs: int, repeat: int, tmp: Path) -> dict:
    med = statistics.median
    big, tiny = study_file(tmp, runs, 5.0), study_file(tmp, 1, 0.001)
    acc = {name: {"wall": [], "start": [], "loops": [], "runs": 0} for name in LOOPS}
    for r in range(repeat):  # the two loops interleaved
        for name, loop in LOOPS.items():
            a = acc[name]
            d = tmp / f"study-{loop or 'c'}-{r}"
            a["start"].append(_timed([COOPCL, "sweep", str(tiny), "--workers", "2", "--no-plot", "--quiet", "--out",
                                      str(tmp / f"tiny-{loop or 'c'}-{r}")], _env(loop))[0])
            a["wall"].append(_timed([COOPCL, "sweep", str(big), "--workers", "2", "--no-plot", "--quiet", "--out",
                                     str(d)], _env(loop))[0])
            with open(d / "study.csv") as fh:
                rows = list(csv.DictReader(fh))
            a["runs"] = len(rows)
            assert all(row["status"] == "completed" for row in rows)
            a["loops"].append(sum(float(row["wall_time_s"]) for row in rows))
            paths = {json.loads(p.read_text())["loop"]["path"] for p in (d / "runs").glob("*/summary.json")}
            assert paths == {"python" if loop else "C"}, paths
            print(name, "study", a["wall"][-1], a["start"][-1], a["loops"][-1], flush=True)
    return {name: {"runs": a["runs"], "wall_s": med(a["wall"]), "startup_s": med(a["start"]),
                   "loops_s": med(a["loops"])} for name, a in acc.items()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--runs", type=int, default=100)
    args = ap.parse_args(argv)
    with open("/proc/loadavg") as fh:
        load_before = fh.read().split()[:3]
    with tempfile.TemporaryDirectory() as tmpd:
        tmp = Path(tmpd)
        s = startup(max(5, args.repeat), tmp)
        print("start-up", json.dumps(s), flush=True)
        rtf = cli_rtf(args.repeat, tmp)
        print("rtf", json.dumps(rtf), flush=True)
        st = study(args.runs, max(1, min(args.repeat, 2)), tmp)
    with open("/proc/loadavg") as fh:
        load_after = fh.read().split()[:3]
    print(f"load average before {' '.join(load_before)}, after {' '.join(load_after)}\n")
    print(f"A 10-ms run, the whole process: python -c pass {s['python -c pass']:.3f} s, importing the CLI "
          f"{s['import coopcl.orchestrator.cli']:.3f} s (in a process of its own)\n")
    print("| loop | whole process [s] | its loop [s] | the rest: interpreter, imports, set-up, writing [s] |")
    print("|---|---|---|---|")
    for name in LOOPS:
        r = s[name]
        print(f"| {name} | {r['process_s']:.3f} | {r['loop_s']:.4f} | {r['process_s'] - r['loop_s']:.3f} |")
    print("\n`coopcl run paper-example-1`, × real time in its loop as the CLI reports it: " +
          ", ".join(f"{name} {v:.1f}×" for name, v in rtf.items()))
    print(f"\nA study of {args.runs} runs of 5 s on 2 workers (`coopcl sweep --workers 2`):\n")
    print("| loop | runs | wall [s] | start-up [s] | the runs' loops / 2 [s] | the rest [s] |")
    print("|---|---|---|---|---|---|")
    for name in LOOPS:
        r = st[name]
        rest = r["wall_s"] - r["startup_s"] - r["loops_s"] / 2
        print(f"| {name} | {r['runs']} | {r['wall_s']:.1f} | {r['startup_s']:.1f} | {r['loops_s'] / 2:.1f} | "
              f"{rest:.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
