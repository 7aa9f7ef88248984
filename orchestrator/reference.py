"""Regenerate the committed reference results: ``python -m orchestrator.reference results``.

Each reference is a full run of a built-in scenario through the FMU, with its log
decimated (every ``DECIMATE``-th row) to stay under 1 MB, its summary and figures;
each reference study keeps its study.toml, study.csv and figures (not its run folders).
"""
from __future__ import annotations

import shutil
import sys
import tempfile
from pathlib import Path

REFERENCES = ["paper-example-1"]
STUDIES = ["payload-mass-team-size"]
DECIMATE = 4  # 0.01 s logging -> 0.04 s rows in the committed log


def decimate(src: Path, dst: Path, every: int) -> None:
    with open(src) as fin, open(dst, "w") as fout:
        fout.write(fin.readline())
        for i, line in enumerate(fin):
            if i % every == 0:
                fout.write(line)


def regenerate(root: Path, names=REFERENCES) -> None:
    from .master import run_scenario
    from .plots import plot_run
    from .scenario import load_scenario

    for name in names:
        out = root / name
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory() as tmp:
            res = run_scenario(load_scenario(name), tmp)
            if res.status != "completed":
                raise SystemExit(f"{name}: {res.status}: {res.message}")
            for f in ("summary.json", "scenario.toml"):
                shutil.copy2(Path(tmp) / f, out / f)
            decimate(Path(tmp) / "log.csv", out / "log.csv", DECIMATE)
        plot_run(out)
        print(f"{name}: {out}")


def regenerate_studies(root: Path, names=STUDIES, workers: int | None = None) -> None:
    from .sweep import load_study, run_study

    for name in names:
        out = root / name
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory() as tmp:
            res = run_study(load_study(name), Path(tmp) / name, workers=workers)
            if res.failed or res.interrupted:
                raise SystemExit(f"{name}: {res.failed} runs failed" + (", interrupted" if res.interrupted else ""))
            for f in ("study.toml", "study.csv", *(p.name for p in res.figures)):
                shutil.copy2(Path(tmp) / name / f, out / f)
        print(f"{name}: {out}")


if __name__ == "__main__":
    root = Path(sys.argv[1] if len(sys.argv) > 1 else "results")
    regenerate(root)
    regenerate_studies(root)
