"""Cross-engine tables: how far a study's runs on other plants (an engine, an integrator) are from PyBullet's.

A study that varies the plant (``plant`` in its ``[grid]``: whole tables such as
``{engine = "mujoco", integrator = "rk4"}``, or ``plant.engine``) runs the same scenario on
several engines. Every run whose plant is not PyBullet's semi-implicit Euler is paired with the
run that differs from it only in the plant and is on PyBullet; the two logs are compared on
their common time grid (never interpolated, :func:`coopcl.orchestrator.compare.compare_logs`) and
the largest |difference| over the run is tabulated per kind of signal, with the largest
difference relative to each signal's own range. ``engines.csv`` in the study folder holds one
row per pair; :func:`engine_rows` returns them.

Must not: run anything (the sweep does), or change what a run writes.
"""
from __future__ import annotations

import csv
import fnmatch
import io
import math
from pathlib import Path

from .compare import CompareError, compare_logs
from .estimates import ESTIMATE_COLUMNS
from .runfolder import write_text_whole

__all__ = ["varies_plant", "plant_label", "engine_rows", "write_engine_table", "GROUPS", "ENGINE_COLUMNS"]

REFERENCE = ("pybullet", "euler")


def _glob(column: str) -> str:
    """A log column pattern of coopcl.orchestrator.estimates as an fnmatch pattern: any agent, any component."""
    return ESTIMATE_COLUMNS[column].replace("[", "[[]").format(i="*", c="*")


# (column, signal patterns, meaning) of engines.csv, after the run, the plant and the step; the estimates by
# the names coopcl.orchestrator.estimates gives their log columns.
GROUPS = (
    ("payload_pos", ("payload.pos.*",), "max |difference| of the payload's position, m"),
    ("vel", ("agent[[]*].vel.*", "payload.vel.*"), "max |difference| of every velocity, m/s"),
    ("contact_force", ("agent[[]*].f.*",), "max |difference| of every contact force, N"),
    ("drag_hat", (_glob("drag_hat"),), "max |difference| of every drag estimate, kg/m"),
    ("disturbance_hat", (_glob("disturbance_hat"),), "max |difference| of the disturbance estimate, N"),
    ("mass_hat", (_glob("mass_hat"),), "max |difference| of the payload mass estimate, kg"),
)
ENGINE_COLUMNS = ["run", "plant", "step", "reference", *[g[0] for g in GROUPS], "max_relative", "worst_signal"]


def _plant_keys(study) -> list[str]:
    return [k for k in study.grid if k == "plant" or k.startswith("plant.")]


def varies_plant(study) -> bool:
    return bool(_plant_keys(study))


def _plant(scn: dict) -> tuple[str, str]:
    p = scn["plant"]
    return p.get("engine", "pybullet"), p.get("integrator", "euler")


def plant_label(scn: dict) -> str:
    """'engine/integrator' of a resolved scenario, e.g. 'mujoco/rk4'."""
    return "/".join(_plant(scn))


def engine_rows(study, out_dir: str | Path) -> list[dict]:
    """One row per run off PyBullet's Euler with a PyBullet partner, both run to the end (the others, such as a run
    the watchdog stopped, are left out: study.csv says why)."""
    out_dir = Path(out_dir)
    plant_keys = _plant_keys(study)
    key = lambda spec: tuple(repr(v) for k, v in spec.params.items() if k not in plant_keys)  # noqa: E731
    references = {key(s): s for s in study.runs if _plant(s.scenario) == REFERENCE}
    rows = []
    for spec in study.runs:
        ref = references.get(key(spec))
        if _plant(spec.scenario) == REFERENCE or ref is None:
            continue
        a, b = out_dir / "runs" / ref.name / "log.csv", out_dir / "runs" / spec.name / "log.csv"
        try:
            c = compare_logs(a, b, rtol=0.0, atol=0.0)
        except CompareError:
            continue  # a run that did not finish: study.csv says why
        if not all(d.ok for d in c.deviations if d.signal == "time"):
            continue  # stopped early (diverged): study.csv says why
        row = {"run": spec.name, "plant": plant_label(spec.scenario), "step": spec.scenario["step"],
               "reference": ref.name}
        devs = [d for d in c.deviations if d.signal != "time" and math.isfinite(d.max_abs)]
        for column, patterns, _ in GROUPS:
            hits = [d.max_abs for d in devs if any(fnmatch.fnmatchcase(d.signal, p) for p in patterns)]
            row[column] = max(hits) if hits else None
        rel = [(d.max_abs / d.scale, d.signal) for d in devs if d.scale and d.scale > 0]
        worst, signal = max(rel) if rel else (None, "")
        row["max_relative"], row["worst_signal"] = worst, signal if worst else ""  # none: the logs are equal
        rows.append(row)
    return rows


def write_engine_table(study, out_dir: str | Path) -> Path | None:
    """``engines.csv`` in the study folder (None, and nothing written, for a study that does not vary the plant)."""
    if not varies_plant(study):
        return None
    buf = io.StringIO()
    w = csv.DictWriter(buf, ENGINE_COLUMNS, lineterminator="\n")
    w.writeheader()
    for row in engine_rows(study, out_dir):
        w.writerow({k: "" if v is None else (repr(v) if isinstance(v, float) else v) for k, v in row.items()})
    path = Path(out_dir) / "engines.csv"
    write_text_whole(path, buf.getvalue())
    return path
