"""Studies: grids and Monte Carlo draws over a base scenario, run on a Dask cluster.

A study file (TOML) names a base scenario and what varies::

    base = "paper-example-1"     # a built-in scenario's name, or a path (relative to the study file)
    [set]                         # fixed overrides for every run
    duration = 10.0
    [grid]                        # every combination, first key outermost
    "payload.mass" = [1.0, 2.0, 4.0]
    team_size = [2, 3]            # generated teams (see below)
    [random]                      # Monte Carlo: `runs` draws at each grid point
    runs = 100
    seed = 7
    "payload.disturbance.0" = {uniform = [0.0, 8.0]}

Keys are dotted paths into the resolved base scenario; integers index lists
(``agents.1.drag``: agents count from 1, as in the logs; ``payload.disturbance.0``). ``team_size = N`` replaces the
agents array by N copies of agent 1 spread evenly on the circle of agent 1's
attach radius (x-y plane), starting at its angle, before any other
override is applied (a team of quadrotors whose rotor discs would overlap is refused);
a grid over ``agents`` itself takes complete agents arrays.

This module loads and validates a study, expands it into run specifications
(each a resolved scenario with a name fixed by its parameters) and executes
them with dask.distributed: a LocalCluster of processes by default, or a
running scheduler. Every run is ``master.run_scenario`` in a worker process;
the worker runs in a temporary folder and sends the files back, and the client
alone writes the study folder. It must not change what a single run does.
"""
from __future__ import annotations

import copy
import csv
import hashlib
import io
import itertools
import json
import math
import os
import shutil
import signal
import sys
import tempfile
import threading
import time
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from .extras import need
from .runfolder import LOCK_NAME, FolderLock, RunFolderError, check_out_dir, write_text_whole
from .scenario import (NAME_MAX, ScenarioError, agent_list_index, dumps_toml, is_agent_list, load_scenario, name_problem,
                       resolve, toml_string)

__all__ = ["Study", "RunSpec", "StudyResult", "load_study", "iter_runs", "builtin_studies", "run_study", "execute_run",
           "study_rows", "plot_study", "METRICS", "TEAM_SIZE", "MAX_STUDY_RUNS"]

STUDY_KEYS = ("base", "name", "description", "set", "grid", "random")
DISTRIBUTIONS = ("uniform", "normal", "log_uniform")
TEAM_SIZE = "team_size"
STUDY_NAME_MAX = NAME_MAX - 14  # its runs are named NAME-0007-3fa92c1d
MAX_STUDY_RUNS = 10_000  # grid points x random.runs: the four digits of a run's name; at 12 s a run, 17 h on 2 cores

# study.csv columns after the parameters: (column, meaning). Times are None (empty) when
# the quantity never stays within its band up to the end of the run.
METRICS: list[tuple[str, str]] = [
    ("vel_err_final", "max over agents and payload of |v - v_d| at the end, m/s"),
    ("vel_t_converge", "time after which every |v - v_d| stays <= 1e-2 m/s, s"),
    ("M_hat_final", "payload mass estimate at the end, kg"),
    ("M_rel_error", "(estimate - M) / M of the payload mass at the end"),
    ("M_t_1pct", "time after which the payload mass estimate stays within 1 %, s"),
    ("F_d_rel_error_max", "max |estimate - F_d| / |F_d| of the disturbance over its non-zero components at the end"),
    ("F_d_t_1pct", "time after which those components stay within 1 %, s"),
    ("drag_rel_error_max", "max |estimate - C| / C of the drag coefficients over agents and axes at the end"),
    ("drag_xy_t_1pct", "time after which every horizontal drag estimate stays within 1 %, s"),
    ("force_err_final_max", "max |f_i - f_hat_i^d| at the end, N"),
    ("force_t_converge", "time after which every |f_i - f_hat_i^d| stays <= 0.05 N, s"),
    ("cl_on_at", "time the concurrent-learning terms switched on, s"),
    ("t_final", "last logged time, s"),
    ("wall_time_s", "wall time of the run's loop, s"),
]


# ------------------------------------------------------------------ the study file
@dataclass(frozen=True)
class RunSpec:
    index: int
    name: str  # "0007-3fa92c1d": index, then a hash of every override
    params: dict[str, Any]  # the varied values (grid, then random), by key, in file order
    scenario: dict  # resolved


@dataclass
class Study:
    path: str  # the file as given (its label in error messages)
    name: str
    base: str
    text: str
    fixed: dict[str, Any]
    grid: dict[str, list]
    random: dict[str, tuple[str, float, float]]
    draws: int
    seed: int | None
    runs: list[RunSpec] = field(default_factory=list)
    description: str = ""
    base_scenario: dict = field(default_factory=dict, repr=False)  # resolved: what base.toml holds

    @property
    def param_keys(self) -> list[str]:
        return [*self.grid, *self.random]


def builtin_studies() -> list[str]:
    folder = resources.files("coopcl.orchestrator") / "studies"
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def load_study(spec: str | Path, expand: bool = True) -> Study:
    """Load, validate and expand a study (built-in name or TOML path). Raises ScenarioError.

    ``expand=False``: its runs are not made (``Study.runs`` is empty; :func:`iter_runs` makes them one at a time)."""
    spec_s = str(spec)
    builtin = resources.files("coopcl.orchestrator") / "studies" / f"{spec_s}.toml"
    if not spec_s.endswith(".toml") and builtin.is_file():
        label, text, folder = f"<built-in study {spec_s}>", builtin.read_text(), None
        default_name = spec_s
    else:
        path = Path(spec_s)
        if path.exists() and not path.is_file():
            raise ScenarioError(f"{spec_s}: is {'a folder' if path.is_dir() else 'not a regular file'}, "
                                f"not a study file")
        if not path.is_file():
            known = ", ".join(builtin_studies())
            raise ScenarioError(f"{spec_s}: no such study file, and not a built-in study (built-ins: {known})")
        try:
            text = path.read_text(encoding="utf-8-sig")  # a byte-order mark is skipped, as in a scenario file
        except (OSError, UnicodeDecodeError) as exc:
            raise ScenarioError(f"{spec_s}: cannot be read ({exc.__class__.__name__})") from None
        label, folder, default_name = spec_s, path.parent, path.stem
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{label}: not valid TOML ({exc})") from None
    err = lambda key, reason: ScenarioError(f"{label}: {key}: {reason}")  # noqa: E731

    for key in doc:
        if key not in STUDY_KEYS:
            raise err(key, f"unknown key (known: {', '.join(STUDY_KEYS)})")
    base = doc.get("base")
    if not isinstance(base, str) or not base:
        raise err("base", "missing: the base scenario's built-in name or path")
    name = doc.get("name", default_name)
    why = name_problem(name, STUDY_NAME_MAX)
    if why:
        raise err("name", why + ("" if "name" in doc else " (the file's name; set `name` in the file)"))
    description = doc.get("description", "")
    if not isinstance(description, str):
        raise err("description", f"must be a string, got {type(description).__name__}")
    for tname in ("set", "grid", "random"):
        if not isinstance(doc.get(tname, {}), dict):
            raise err(tname, "must be a table")
    base_path = base
    if folder is not None and base.endswith(".toml") and not Path(base).is_absolute():
        base_path = str(folder / base)
    try:
        base_scn = load_scenario(base_path)
    except ScenarioError as exc:
        raise err("base", str(exc)) from None

    fixed = dict(doc.get("set", {}))
    grid: dict[str, list] = {}
    for key, values in doc.get("grid", {}).items():
        if not isinstance(values, list) or not values:
            raise err(f"grid.{key}", "must be a non-empty list of values")
        grid[key] = values
    rnd = dict(doc.get("random", {}))
    draws = rnd.pop("runs", 1)
    if isinstance(draws, bool) or not isinstance(draws, int) or draws < 1:
        raise err("random.runs", f"must be an integer >= 1, got {draws!r}")
    seed = rnd.pop("seed", None)
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int) or seed < 0):
        raise err("random.seed", f"must be an integer >= 0, got {seed!r}")
    dists: dict[str, tuple[str, float, float]] = {}
    for key, d in rnd.items():
        dists[key] = _distribution(d, f"random.{key}", err)
    if dists and seed is None:
        raise err("random.seed", "missing: draws need a seed so that the study is reproducible")
    for key in grid:
        if key in fixed:
            raise err(f"grid.{key}", "also fixed in [set]")
    for key in dists:
        if key in fixed or key in grid:
            raise err(f"random.{key}", "also in [set] or [grid]")
    for table, keys in (("set", fixed), ("grid", grid), ("random", dists)):
        for key in keys:
            if key == TEAM_SIZE and table == "random":
                raise err(f"random.{key}", "a team size cannot be drawn; put it in [grid] or [set]")
            if key == TEAM_SIZE:
                continue
            if key.split(".")[0] == "name":
                raise err(f"{table}.{key}", "run names are set by the study")

    points = math.prod(len(v) for v in grid.values())
    if points * draws > MAX_STUDY_RUNS:
        where = "random.runs" if draws > 1 and points <= MAX_STUDY_RUNS else "grid"
        raise err(where, f"the study would have {points * draws} runs ({points} grid point{'s' if points != 1 else ''}"
                         f" x {draws} draw{'s' if draws != 1 else ''}); at most {MAX_STUDY_RUNS}")
    study = Study(path=label, name=name, base=base, text=text, fixed=fixed, grid=grid, random=dists,
                  draws=draws, seed=seed, description=description, base_scenario=base_scn)
    if expand:
        study.runs = _expand(study, base_scn, label)
    return study


def _distribution(d, key: str, err) -> tuple[str, float, float]:
    if not isinstance(d, dict) or len(d) != 1:
        raise err(key, f"must be one distribution, e.g. {{uniform = [0.0, 1.0]}} (known: {', '.join(DISTRIBUTIONS)})")
    (kind, args), = d.items()
    kind = {"log-uniform": "log_uniform", "loguniform": "log_uniform"}.get(kind, kind)
    if kind not in DISTRIBUTIONS:
        raise err(key, f"unknown distribution {kind!r} (known: {', '.join(DISTRIBUTIONS)})")
    if (not isinstance(args, list) or len(args) != 2
            or not all(isinstance(a, (int, float)) and not isinstance(a, bool) and math.isfinite(a) for a in args)):
        raise err(key, f"{kind} takes two finite numbers [{'mean, std' if kind == 'normal' else 'low, high'}]")
    a, b = float(args[0]), float(args[1])
    if kind == "normal" and not b > 0:
        raise err(key, f"normal: the standard deviation must be > 0, got {b!r}")
    if kind != "normal" and not a < b:
        raise err(key, f"{kind}: low must be < high, got [{a!r}, {b!r}]")
    if kind == "log_uniform" and not a > 0:
        raise err(key, f"log_uniform: low must be > 0, got {a!r}")
    return kind, a, b


def _expand(study: Study, base_scn: dict, label: str) -> list[RunSpec]:
    return list(iter_runs(study, base_scn, label))


def iter_runs(study: Study, base_scn: dict | None = None, label: str | None = None):
    """Every run of the study, one at a time, in a fixed order: grid points (first key outermost), then draws.

    The draws come from one numpy Generator seeded with the study's seed, taken in that
    order and, within a run, in the file's order of [random] keys: the same file always
    gives the same runs, and a run's values do not depend on which machine runs it.
    """
    base_scn = study.base_scenario if base_scn is None else base_scn
    label = study.path if label is None else label
    rng = np.random.default_rng(study.seed) if study.random else None
    sections = {**{k: "set" for k in study.fixed}, **{k: "grid" for k in study.grid},
                **{k: "random" for k in study.random}}
    base_doc = _strip_none(base_scn)
    index = -1
    for point in itertools.product(*study.grid.values()):
        grid_vals = dict(zip(study.grid, point))
        for _ in range(study.draws):
            drawn = {k: _draw(rng, *d) for k, d in study.random.items()}
            index += 1
            overrides = {**study.fixed, **grid_vals, **drawn}
            digest = hashlib.sha256(json.dumps(list(overrides.items()), sort_keys=False).encode()).hexdigest()[:8]
            name = f"{index:04d}-{digest}"
            doc = _apply(base_doc, overrides, sections, label, name)
            doc["name"] = f"{study.name}-{name}"
            try:
                scn = resolve(doc, f"{label}: run {name}", None)
            except ScenarioError as exc:
                raise ScenarioError(f"{exc} [{_describe(overrides)}]") from None
            yield RunSpec(index=index, name=name, params={**grid_vals, **drawn}, scenario=scn)


def _draw(rng: np.random.Generator, kind: str, a: float, b: float) -> float:
    if kind == "uniform":
        return float(rng.uniform(a, b))
    if kind == "normal":
        return float(rng.normal(a, b))
    return float(np.exp(rng.uniform(math.log(a), math.log(b))))  # log_uniform


def _strip_none(scn) -> dict:
    """A resolved scenario as a document resolve() accepts again (None means: not given)."""
    return scn.to_dict()


def _describe(overrides: dict) -> str:
    return ", ".join(f"{k} = {json.dumps(v)}" for k, v in overrides.items())


def _apply(base_doc: dict, overrides: dict, sections: dict, label: str, run: str) -> dict:
    doc = copy.deepcopy(base_doc)
    if TEAM_SIZE in overrides:
        _set_team(doc, overrides[TEAM_SIZE], label, run, f"{sections[TEAM_SIZE]}.{TEAM_SIZE}")
    for key, value in overrides.items():
        if key != TEAM_SIZE:
            _set_path(doc, key, copy.deepcopy(value), label, run, f"{sections[key]}.{key}")
    if TEAM_SIZE in overrides and doc.get("plant", {}).get("vehicle") == "quadrotor":
        _check_quadrotor_team(doc, label, run, f"{sections[TEAM_SIZE]}.{TEAM_SIZE}")
    return doc


def _check_quadrotor_team(doc: dict, label: str, run: str, where_key: str) -> None:
    """A generated team of quadrotors must keep its rotor discs apart at the start (level, yaw 0): one
    line naming the agents that would collide and the circle on which the team fits."""
    from coopcl.plant.flight import rotor_overlaps, team_radius

    q = doc["quadrotor"]
    agents = doc["agents"]
    x_c = np.asarray(doc["payload"]["position"], dtype=float)
    centres = x_c + np.array([a["attach"] for a in agents], dtype=float) - np.asarray(q["attach_offset"], dtype=float)
    hits = rotor_overlaps(centres, q["arm_length"], q["rotor_radius"])
    if hits:
        i, j, dist, needed = hits[0]
        x, y, _ = agents[0]["attach"]
        fit = team_radius(len(agents), math.atan2(y, x), q["arm_length"], q["rotor_radius"])
        raise ScenarioError(
            f"{label}: {where_key}: {len(agents)} quadrotors cannot be placed on the circle of radius "
            f"{math.hypot(x, y):.4g} m (agent 1's attach radius): the rotors of agents {i + 1} and {j + 1} would be "
            f"{dist:.3g} m apart, less than 2 x quadrotor.rotor_radius = {needed:.3g} m; they fit on a circle of "
            f"radius {fit:.3g} m or more (set agents.1.attach in the base scenario) (run {run})")


def _set_team(doc: dict, n, label: str, run: str, where_key: str) -> None:
    """team_size = N: N copies of the first agent, evenly on the circle of its attach radius.

    Per-agent controller lists (K, agent_mass, C_hat0 per agent) take the first agent's entry.
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ScenarioError(f"{label}: {where_key}: must be an integer >= 1, got {n!r} (run {run})")
    a0 = doc["agents"][0]
    x, y, z = a0["attach"]
    r, phi0 = math.hypot(x, y), math.atan2(y, x)
    team = []
    for i in range(n):
        phi = phi0 + 2.0 * math.pi * i / n
        # Rounded so that N = 2 from [0, r, 0] gives exactly [0, -r, 0], not [-2.8e-17, -r, 0].
        attach = [round(r * math.cos(phi), 12) + 0.0, round(r * math.sin(phi), 12) + 0.0, z]
        team.append({**copy.deepcopy(a0), "attach": attach})
    doc["agents"] = team
    ctrl = doc.get("controller", {})
    for key in ("K", "agent_mass"):
        if isinstance(ctrl.get(key), list):
            ctrl[key] = [ctrl[key][0]] * n
    c0 = ctrl.get("C_hat0")
    if isinstance(c0, list) and c0 and isinstance(c0[0], list):
        ctrl["C_hat0"] = [list(c0[0]) for _ in range(n)]


def _set_path(doc: dict, key: str, value, label: str, run: str, where_key: str) -> None:
    parts = key.split(".")
    node: Any = doc
    where = []
    for j, part in enumerate(parts):
        last = j == len(parts) - 1
        here = ".".join(where) or "the scenario"
        if isinstance(node, dict):
            if part not in node:
                raise ScenarioError(f"{label}: {where_key}: no such key in the base scenario ({here} has "
                                    f"{', '.join(sorted(node)) or 'no keys'})")
            if last:
                node[part] = value
            else:
                node = node[part]
        elif isinstance(node, list):
            agents = is_agent_list(tuple(where))  # agents counted from 1: agents.1 is agent[1], the first
            index = int(part) if part.isdigit() else -1
            if agents and index == 0:
                agent_list_index(0, where_key, label)
            index = index - 1 if agents else index
            if not 0 <= index < len(node):
                raise ScenarioError(f"{label}: {where_key}: {part!r} is not an index of {here} "
                                    f"(a list of {len(node)}{', counted from 1' if agents else ''}; run {run})")
            if last:
                node[index] = value
            else:
                node = node[index]
        else:
            raise ScenarioError(f"{label}: {where_key}: {here} is a single value, it has no {part!r}")
        where.append(part)


# ------------------------------------------------------------------ one run, on a worker
_RUN_LOCK = threading.Lock()  # one run at a time per process, even on a many-threaded worker


def execute_run(scenario: dict) -> dict:
    """Run one resolved scenario in this process; return its status and its run folder's files.

    Runs inside a Dask worker. The run folder is a temporary one on the worker's disk, so
    the cluster needs no shared file system. Never raises for a failure of the run itself.
    """
    import socket

    from .master import run_scenario

    with _RUN_LOCK, tempfile.TemporaryDirectory(prefix="coopcl_run_") as tmp:
        try:
            res = run_scenario(scenario, tmp)
        except Exception as exc:  # a bug or a broken install on that worker: record it, go on
            return {"status": "error", "message": f"{type(exc).__name__}: {exc}", "files": {},
                    "host": socket.gethostname(), "pid": os.getpid()}
        files = {p.name: p.read_bytes() for p in sorted(Path(tmp).iterdir()) if p.is_file()}
        return {"status": res.status, "message": res.message, "files": files,
                "host": socket.gethostname(), "pid": os.getpid()}


# ------------------------------------------------------------------ the study folder
@dataclass
class StudyResult:
    out_dir: Path
    total: int
    completed: int = 0  # run by this invocation
    failed: int = 0  # run by this invocation, and failed
    skipped: int = 0  # intact from an earlier invocation (--resume): completed or diverged there
    failed_in_study: int = 0  # rows of study.csv that are not completed (this invocation and earlier)
    started: bool = False  # the study folder was written (the cluster came up, or nothing was left to run)
    interrupted: bool = False
    interrupted_by: str = ""  # "SIGINT" | "SIGTERM"
    wall_time_s: float = 0.0
    figures: list[Path] = field(default_factory=list)


def run_folder(out_dir: Path, spec: RunSpec) -> Path:
    return Path(out_dir) / "runs" / spec.name


def run_state(out_dir: Path, spec: RunSpec) -> tuple[dict | None, str]:
    """A run folder's summary if the folder is intact and this run's, else None and why.

    Intact: scenario.toml is exactly this run's, summary.json parses to a summary, and
    log.csv is there, whole (ends on a row), with as many rows as the summary says.
    """
    folder = run_folder(out_dir, spec)
    if not folder.is_dir():
        return None, "not run"
    try:
        if (folder / "scenario.toml").read_text() != dumps_toml(spec.scenario):
            return None, "its scenario.toml is not this run's"
    except (OSError, UnicodeDecodeError):
        return None, "no readable scenario.toml"
    try:
        s = json.loads((folder / "summary.json").read_text())
    except FileNotFoundError:
        return None, "no summary.json"
    except (OSError, ValueError) as exc:
        return None, f"summary.json is damaged ({type(exc).__name__})"
    if not isinstance(s, dict) or not isinstance(s.get("status"), str) or not isinstance(s.get("rows"), int):
        return None, "summary.json is damaged (not a run summary)"
    try:
        log = (folder / "log.csv").read_bytes()
    except OSError:
        return None, "no log.csv"
    rows = log.count(b"\n") - 1
    if not log.endswith(b"\n") or rows != s["rows"]:
        return None, f"log.csv holds {max(rows, 0)} whole rows, summary.json says {s['rows']}"
    return s, ""


def is_complete(out_dir: Path, spec: RunSpec) -> bool:
    """The run's folder is intact (see run_state): it holds this run's result, whatever its status."""
    return run_state(out_dir, spec)[0] is not None


def _settled(out_dir: Path, spec: RunSpec) -> tuple[bool, str]:
    """Whether --resume keeps the run as it is, and if not why it runs again.

    A run's own result (completed, or diverged: the same every time) is kept; a folder that
    is damaged, or holds a run that was interrupted or failed for a reason outside the
    scenario (its log could not be read back), runs again.
    """
    s, why = run_state(out_dir, spec)
    if s is None:
        return False, why
    if s["status"] not in ("completed", "diverged"):
        return False, f"{s['status']} earlier"
    return True, ""


def _store(out_dir: Path, spec: RunSpec, files: dict[str, bytes]) -> None:
    """Write a run folder whole: into a hidden folder, summary.json last, then rename."""
    final = run_folder(out_dir, spec)
    tmp = final.with_name(f".{spec.name}.part")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    for fname, data in files.items():
        if fname != "summary.json":
            (tmp / fname).write_bytes(data)
    if "summary.json" in files:
        (tmp / "summary.json").write_bytes(files["summary.json"])
    old = final.with_name(f".{spec.name}.old")
    shutil.rmtree(old, ignore_errors=True)
    if final.exists():  # the previous result stays until the new one is in place
        os.replace(final, old)
    os.replace(tmp, final)
    shutil.rmtree(old, ignore_errors=True)


# ------------------------------------------------------------------ study.toml: the study as it ran
BASE_FILE = "base.toml"


def study_text(study: Study) -> str:
    """The study as a self-contained file: every key as loaded, ``base`` the resolved base.toml beside it.

    ``coopcl sweep STUDY_FOLDER/study.toml`` expands it to the same runs (same names, same
    scenarios), from any folder and whatever becomes of the original study and base files.
    """
    lines = [f"# The study {study.name} as coopcl sweep ran it (from {study.path}); its base scenario, resolved,",
             f"# is {BASE_FILE} beside this file. coopcl sweep this file --out its folder --resume continues it.",
             f"name = {_toml(study.name)}"]
    if study.description:
        lines.append(f"description = {_toml(study.description)}")
    lines.append(f"base = {_toml(BASE_FILE)}")
    if study.fixed:
        lines += ["", "[set]", *(f"{_toml(k)} = {_toml(v)}" for k, v in study.fixed.items())]
    if study.grid:
        lines += ["", "[grid]", *(f"{_toml(k)} = {_toml(v)}" for k, v in study.grid.items())]
    if study.random or study.draws != 1 or study.seed is not None:
        lines += ["", "[random]", f"runs = {study.draws}"]
        if study.seed is not None:
            lines.append(f"seed = {study.seed}")
        lines += [f"{_toml(k)} = {{{kind} = {_toml([a, b])}}}" for k, (kind, a, b) in study.random.items()]
    return "\n".join(lines) + "\n"


def _toml(v) -> str:
    """A TOML value (inline tables for tables) that tomllib reads back to the same Python value."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else {math.inf: "inf", -math.inf: "-inf"}.get(v, "nan")
    if isinstance(v, str):
        return toml_string(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml(str(k))} = {_toml(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"cannot write {type(v).__name__} as TOML")


def _same_study(out_dir: Path, study: Study) -> str:
    """'' if out_dir's study.toml and base.toml are this study's, else what differs."""
    try:
        old = tomllib.loads((out_dir / "study.toml").read_text())
    except (OSError, ValueError) as exc:
        return f"its study.toml cannot be read ({type(exc).__name__})"
    new = tomllib.loads(study_text(study))
    if old != new:
        keys = sorted(k for k in {*old, *new} if old.get(k) != new.get(k))
        return f"its study.toml differs from {study.path} in {', '.join(keys)}"
    try:
        if (out_dir / BASE_FILE).read_text() != dumps_toml(study.base_scenario):
            return f"its {BASE_FILE} is not the base scenario of {study.path}"
    except OSError:
        return f"it has no {BASE_FILE}"
    return ""


def _check_study_folder(out_dir: Path, study: Study, resume: bool) -> None:
    """Refuse a folder that holds another study, a finished one without --resume, or anything else."""
    if not out_dir.is_dir():
        return
    entries = sorted(p.name for p in out_dir.iterdir() if p.name != LOCK_NAME)
    if not entries:
        return
    if not (out_dir / "study.toml").is_file():
        shown = ", ".join(entries[:3]) + (", ..." if len(entries) > 3 else "")
        raise RunFolderError(f"{out_dir}: is not empty and holds no study ({shown}); choose another --out")
    if not resume:
        raise RunFolderError(f"{out_dir}: already holds a study; continue it with --resume or choose another --out")
    why = _same_study(out_dir, study)
    if why:
        raise RunFolderError(f"{out_dir}: holds another study ({why}); choose another --out")


def _write_study_files(out_dir: Path, study: Study) -> None:
    (out_dir / "runs").mkdir(parents=True, exist_ok=True)
    for stale in [*(out_dir / "runs").glob(".*.part"), *(out_dir / "runs").glob(".*.old")]:
        shutil.rmtree(stale, ignore_errors=True)
    write_text_whole(out_dir / BASE_FILE, dumps_toml(study.base_scenario))
    write_text_whole(out_dir / "study.toml", study_text(study))


class _StopSignals:
    """SIGINT and SIGTERM ask the study to stop: finished runs kept, study.csv written, exit 130.

    The first signal only sets ``received``; the study's loop sees it within 50 ms, cancels what
    is not done and closes the cluster in order (an exception thrown into dask's own waiting code
    leaves its connections half-closed and its log full of tracebacks). A second signal raises
    KeyboardInterrupt, for a cluster that does not come up or go down. SIGTERM is what a batch
    system sends at its time limit: it is handled exactly as Ctrl-C.
    """

    def __init__(self):
        self.received = ""
        self._old: dict = {}
        self._holding = False

    def _on_signal(self, signum, frame):
        first = not self.received
        self.received = self.received or signal.Signals(signum).name
        if not first and not self._holding:
            raise KeyboardInterrupt

    def __enter__(self) -> _StopSignals:
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self._old[sig] = signal.signal(sig, self._on_signal)
            except ValueError:  # not the main thread: leave the handlers alone
                pass
        return self

    def hold(self) -> None:
        """From now on only remember signals: the study's own files are being written."""
        self._holding = True

    def __exit__(self, *exc) -> bool:
        for sig, old in self._old.items():
            signal.signal(sig, old)
        return False


def run_study(study: Study, out_dir: str | Path, *, workers: int | None = None, scheduler: str | None = None,
              resume: bool = False, progress: bool | None = None, plot: bool = True) -> StudyResult:
    """Run every run of the study not yet done, on a LocalCluster or at ``scheduler``.

    Writes ``out_dir/runs/NAME/`` per run, ``study.csv``, ``study.toml`` and ``base.toml`` (the
    study, self-contained) and figures. The folder is locked for the whole study. Nothing is
    written before the cluster is up, so a failed start leaves nothing behind. A run that
    diverges or fails is recorded and the others go on. On SIGINT or SIGTERM the finished runs
    are kept, study.csv lists what is done, and the result says interrupted.
    With ``resume``, runs whose folders hold their own result are kept; damaged ones run again.
    Raises RunFolderError (ScenarioError) for a folder that cannot hold this study.
    """
    need("dask.distributed", "sweep", "coopcl sweep")  # before anything is written
    out_dir = check_out_dir(out_dir, "study folder")
    created = []  # the folders the lock will create, deepest first
    p = out_dir
    while not p.exists() and p != p.parent:
        created.append(p)
        p = p.parent
    result = StudyResult(out_dir=out_dir, total=len(study.runs))
    lock = FolderLock(out_dir, f"sweep of {study.name}")
    try:
        with lock, _StopSignals() as signals:
            _check_study_folder(out_dir, study, resume)
            _run_study_in(study, out_dir, result, signals, workers, scheduler, resume, progress, plot)
    finally:
        for folder in created:  # nothing was started: leave no folder behind
            if folder.is_dir() and not any(folder.iterdir()):
                folder.rmdir()
    return result


def _run_study_in(study: Study, out_dir: Path, result: StudyResult, signals: _StopSignals,
                  workers: int | None, scheduler: str | None, resume: bool, progress: bool | None,
                  plot: bool) -> None:
    """run_study's work in its locked, checked folder."""
    todo, redo = [], {}
    for spec in study.runs:
        keep, why = _settled(out_dir, spec) if resume else (False, "")
        if not keep:
            todo.append(spec)
            if resume and why != "not run":
                redo[spec.name] = why
    result.skipped = len(study.runs) - len(todo)
    errors: dict[str, str] = {}  # run name -> reason, for runs with no summary.json
    started = False
    bar = None
    wall0 = time.perf_counter()
    try:
        if not todo:
            _write_study_files(out_dir, study)
            started = True
        else:
            with _client(workers, scheduler) as client:
                if signals.received:  # while the cluster was starting: nothing has been written
                    raise KeyboardInterrupt
                _write_study_files(out_dir, study)  # the cluster is up: the study starts now
                started = True
                bar = _Progress(len(study.runs), result.skipped, study.name, progress, redo)
                _submit_and_store(client, todo, out_dir, result, errors, bar, signals)
    except KeyboardInterrupt:  # while the cluster was starting or stopping
        result.interrupted = True
        _quiet_dask()
    finally:
        signals.hold()
        if bar is not None:
            bar.close()
        result.wall_time_s = time.perf_counter() - wall0
        result.interrupted_by = signals.received if result.interrupted else ""
        result.started = started
        if started:
            rows = study_rows(study, out_dir, errors)
            result.failed_in_study = sum(r["status"] != "completed" for r in rows)
            write_text_whole(out_dir / "study.csv", _csv_text(study, rows))
            from .engines import write_engine_table

            write_engine_table(study, out_dir)  # a study over plants: engines.csv, each run against PyBullet's
    if plot and started and not result.interrupted:
        result.figures = plot_study(study, out_dir)


def _quiet_dask() -> None:
    """After a stop was asked for: dask's complaints about the workers it loses are expected, not news.

    (A SIGTERM to the whole process group kills the workers before the client cancels their
    runs; the scheduler then logs "Couldn't gather keys" at ERROR for each.)
    """
    import logging

    for name in ["distributed", *logging.root.manager.loggerDict]:
        if name.startswith("distributed"):
            logging.getLogger(name).setLevel(logging.CRITICAL)


def _submit_and_store(client, todo: list[RunSpec], out_dir: Path, result: StudyResult, errors: dict[str, str],
                      bar: _Progress, signals: _StopSignals) -> None:
    """Submit every run to do and store each result as it arrives, until all are in or a signal came."""
    from dask.distributed import as_completed

    tag = os.urandom(4).hex()
    futures = {client.submit(execute_run, s.scenario, pure=False, key=f"coopcl-{s.name}-{tag}"): s for s in todo}
    pending = as_completed(list(futures))
    while not pending.is_empty():
        if signals.received:
            result.interrupted = True
            _quiet_dask()
            client.cancel(list(futures))  # the runs not yet stored
            return
        batch = pending.next_batch(block=False)
        if not batch:
            time.sleep(0.05)
            continue
        for fut in batch:
            spec = futures.pop(fut)  # dropped once stored: the cluster frees its files
            try:
                out = fut.result()
            except Exception as exc:  # the worker died (KilledWorker) or could not unpickle
                out = {"status": "error", "message": f"{type(exc).__name__}: {exc}", "files": {}}
            del fut
            if out["files"]:
                _store(out_dir, spec, out["files"])
            else:
                shutil.rmtree(run_folder(out_dir, spec), ignore_errors=True)  # no stale result
            if out["status"] == "completed":
                result.completed += 1
            else:
                result.failed += 1
                if out["status"] == "error":
                    errors[spec.name] = f"error: {out['message']}"
            bar.done(spec.name, out["status"], out["message"])


def _scheduler_address(spec: str) -> str:
    """The scheduler's address: ``spec`` itself, or the ``address`` of the scheduler file it names."""
    path = Path(spec)
    if not (spec.endswith(".json") or path.is_file()):
        return spec
    label = f"--scheduler {spec}"
    if not path.is_file():
        raise ScenarioError(f"{label}: no such scheduler file")
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ScenarioError(f"{label}: not a scheduler file (dask scheduler --scheduler-file writes one): "
                            f"{type(exc).__name__}") from None
    addr = doc.get("address") if isinstance(doc, dict) else None
    if not isinstance(addr, str) or "://" not in addr:
        raise ScenarioError(f"{label}: not a scheduler file: no \"address\" such as \"tcp://host:8786\" in it")
    return addr


class _client:
    """A dask Client on a fresh LocalCluster (processes, one thread each) or on a running scheduler."""

    def __init__(self, workers: int | None, scheduler: str | None):
        self.workers, self.scheduler = workers, scheduler
        self.cluster = self.client = None

    def __enter__(self):
        import logging

        from dask.distributed import Client, LocalCluster

        if self.scheduler:
            address = _scheduler_address(self.scheduler)
            # How long to try: dask's distributed.comm.timeouts.connect (30 s unless configured).
            try:
                self.client = Client(address)
            except (OSError, TimeoutError, ValueError, TypeError, AssertionError) as exc:
                raise ScenarioError(f"--scheduler {self.scheduler}: cannot connect ({exc or type(exc).__name__})") \
                    from None
        else:
            n = self.workers or os.cpu_count() or 1
            # Processes, one thread each: PyBullet clients and pythonfmu FMUs live per process.
            # No dashboard; the scheduler's own HTTP endpoints (health, metrics) on a free port, not
            # 8787, which another cluster on this machine may hold ("Port 8787 is already in use").
            self.cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                                        dashboard_address=None, scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
                                        silence_logs=logging.ERROR, preload=["coopcl.orchestrator._worker_setup"])
            try:
                self.client = Client(self.cluster)
            except BaseException:
                self.cluster.close()
                raise
        return self.client

    def __exit__(self, *exc):
        if self.client is not None:
            self.client.close()
        if self.cluster is not None:
            self.cluster.close()
        return False


class _Progress:
    """Runs done, failed and remaining: a bar on a terminal, one line per run otherwise."""

    def __init__(self, total: int, skipped: int, name: str, enabled: bool | None, redo: dict[str, str] | None = None):
        self.total, self.done_n, self.failed = total, skipped, 0
        self.enabled = True if enabled is None else enabled
        self.bar = None
        if self.enabled and redo:
            for run, why in redo.items():
                print(f"{name}: {run} runs again ({why})", file=sys.stderr, flush=True)
        if self.enabled and sys.stderr.isatty():
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=skipped, desc=name, unit="run", file=sys.stderr)
            self._postfix()
        elif self.enabled and skipped:
            print(f"{name}: {skipped} of {total} runs already done", file=sys.stderr, flush=True)

    def _postfix(self, refresh=True):
        self.bar.set_postfix_str(f"failed {self.failed}, remaining {self.total - self.done_n}", refresh=refresh)

    def done(self, run: str, status: str, message: str):
        self.done_n += 1
        self.failed += status != "completed"
        if self.bar is not None:
            self._postfix(refresh=False)
            self.bar.update(1)
        elif self.enabled:
            why = f": {message}" if message else ""
            print(f"[{self.done_n}/{self.total}] {run} {status}{why} (failed {self.failed}, "
                  f"remaining {self.total - self.done_n})", file=sys.stderr, flush=True)

    def close(self):
        if self.bar is not None:
            self.bar.close()


# ------------------------------------------------------------------ study.csv
def study_rows(study: Study, out_dir: str | Path, errors: dict[str, str] | None = None) -> list[dict]:
    """One row per run of the study, read back from the run folders (so a resumed study is whole)."""
    rows = []
    for spec in study.runs:
        row: dict[str, Any] = {"run": spec.name}
        row.update({k: spec.params[k] for k in study.param_keys})
        s, why = run_state(Path(out_dir), spec)
        if s is None:
            row["status"] = "failed" if errors and spec.name in errors else "missing"
            row["reason"] = (errors or {}).get(spec.name, "not run (interrupted?)" if why == "not run" else why)
        else:
            row["status"] = "completed" if s["status"] == "completed" else "failed"
            row["reason"] = "" if s["status"] == "completed" else f"{s['status']}: {s.get('message', '')}"
            row.update(_metrics(s))
        row["folder"] = str(Path("runs") / spec.name)
        rows.append(row)
    return rows


def _metrics(s: dict) -> dict:
    def mx(values):
        values = list(values)
        return None if not values or any(v is None for v in values) else max(values)

    if not s.get("rows"):
        return {"t_final": None, "wall_time_s": s.get("wall_time_s")}
    # The estimates' entries exist only for a controller that outputs them (estimates.py): empty cells otherwise.
    pay = s.get("payload", {})
    M = pay.get("M", {})
    fd = [v for k, v in pay.items() if k.startswith("F_d.") and "rel_error" in v]
    drag = s.get("drag", {})
    force = list(s["contact_force_error"].values())
    own = force and all("final_vs_setpoint" in v for v in force)
    return {
        "vel_err_final": mx(v["final"] for v in s["velocity_error"].values()),
        "vel_t_converge": mx(v["t_converge"] for v in s["velocity_error"].values()),
        "M_hat_final": M.get("final"),
        "M_rel_error": M.get("rel_error"),
        "M_t_1pct": M.get("t_1pct"),
        "F_d_rel_error_max": mx(abs(v["rel_error"]) for v in fd) if fd else None,
        "F_d_t_1pct": mx(v["t_1pct"] for v in fd) if fd else None,
        "drag_rel_error_max": mx(abs(d["rel_error"]) for d in drag.values() if d["rel_error"] is not None),
        "drag_xy_t_1pct": mx(d["t_1pct"] for k, d in drag.items() if not k.endswith(".z")),
        "force_err_final_max": mx(v["final_vs_setpoint"] for v in force) if own else None,
        "force_t_converge": mx(v["t_converge_0.05N"] for v in force) if own else None,
        "cl_on_at": s.get("cl_on_at"),
        "t_final": s.get("t_final"),
        "wall_time_s": s.get("wall_time_s"),
    }


def study_columns(study: Study) -> list[str]:
    return ["run", *study.param_keys, "status", "reason", *(m for m, _ in METRICS), "folder"]


def _csv_text(study: Study, rows: list[dict]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    cols = study_columns(study)
    w.writerow(cols)
    for row in rows:
        w.writerow([_cell(row.get(c)) for c in cols])
    return buf.getvalue()


def _cell(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, (list, dict)):
        return json.dumps(v)
    return str(v)


# ------------------------------------------------------------------ figures
def plot_study(study: Study, out_dir: str | Path) -> list[Path]:
    """Convergence times against the study's main numeric parameter; a heat map over a 2-D grid.

    The x axis is the numeric grid key with the most values (else the first drawn key);
    the other grid keys make one line each. Monte Carlo draws at a grid point are shown as
    their mean, with the spread (min to max) as a band. A quantity that never converged in a
    completed run has no point; a run that diverged or failed is an x at the top of each
    panel (and a heat-map cell whose runs all diverged or failed says so).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import pandas as pd

    out_dir = Path(out_dir)
    df = pd.read_csv(out_dir / "study.csv")
    bad = df[df["status"] == "failed"].copy()
    bad["outcome"] = ["diverged" if str(r).startswith("diverged") else "failed" for r in bad["reason"]]
    df = df[df["status"] == "completed"]
    if df.empty and bad.empty:
        return []
    numeric = lambda k: all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in study.grid[k])  # noqa: E731
    gkeys = [k for k in study.grid if len(study.grid[k]) > 1]
    xs = sorted((k for k in gkeys if numeric(k)), key=lambda k: -len(study.grid[k]))
    if xs:
        x, scatter = xs[0], False
    elif study.random:
        x, scatter = next(iter(study.random)), True
    else:
        return []
    groups = [k for k in gkeys if k != x]
    panels = [("M_t_1pct", "M̂_c within 1 %"), ("drag_xy_t_1pct", "horizontal Ĉ_i within 1 %"),
              ("vel_t_converge", "|v − v_d| ≤ 1e-2 m/s"), ("force_t_converge", "|f_i − f̂_i^d| ≤ 0.05 N")]
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.8), sharex=True)
    label_of = lambda k, v: f"N = {v}" if k == TEAM_SIZE else f"{k} = {v}"  # noqa: E731
    parts = list(df.groupby(groups, sort=False)) if groups else [((), df)]
    for ax, (metric, title) in zip(axes, panels):
        for gvals, sub in parts:
            sub = sub.dropna(subset=[metric])
            if sub.empty:
                continue
            lab = ", ".join(label_of(k, v) for k, v in zip(groups, gvals)) if groups else None
            if scatter:
                ax.plot(sub[x], sub[metric], "o", ms=3, label=lab)
                continue
            st = sub.groupby(x)[metric].agg(["mean", "min", "max", "count"]).sort_index()
            line, = ax.plot(st.index, st["mean"], "o-", ms=4, label=lab)
            if (st["count"] > 1).any():
                ax.fill_between(st.index, st["min"], st["max"], color=line.get_color(), alpha=0.2, lw=0)
        for outcome, marker in (("diverged", "x"), ("failed", "+")):
            xb = bad.loc[bad["outcome"] == outcome, x]
            if len(xb):  # at the top of the panel (no time to converge); they do not stretch the x axis
                ax.plot(xb, np.full(len(xb), 0.97), marker, color="C3", ms=7, mew=1.5, ls="none", scalex=False,
                        transform=ax.get_xaxis_transform(), label=f"{outcome} ({len(xb)})")
        ax.set_title(title, fontsize=10)
        ax.set_xlabel(_axis_label(x))
        ax.grid(True, alpha=0.3)
    axes[0].set_ylabel("time to converge (s)")
    if groups or not bad.empty:  # one legend, of every panel's lines (a panel may have none of some)
        seen = {}
        for ax in axes:
            for h, lab in zip(*ax.get_legend_handles_labels()):
                seen.setdefault(lab, h)
        if seen:
            axes[0].legend(list(seen.values()), list(seen), fontsize=8)
    spread = f"; {study.draws} draws per point: mean, band = min-max" if study.draws > 1 and not scatter else ""
    counts = ", ".join(f"{(bad['outcome'] == o).sum()} {o} ({_axis_label(x)} = "
                       f"{', '.join(f'{v:g}' for v in sorted(set(bad.loc[bad['outcome'] == o, x]))[:4])})"
                       for o in ("diverged", "failed") if (bad["outcome"] == o).any())
    fig.suptitle(f"{study.name}: {len(df)} completed runs{spread}{'; ' + counts + ', x at the top' if counts else ''}"
                 "; a missing point never converged", fontsize=10)
    fig.tight_layout()
    paths = [out_dir / "study_convergence.png"]
    fig.savefig(paths[0], dpi=120)
    plt.close(fig)

    if len(gkeys) == 2 and all(numeric(k) for k in gkeys):
        ky, kx = gkeys  # first key outermost: rows
        maps = [("vel_t_converge", "every |v − v_d| ≤ 1e-2 m/s after (s)"), ("M_t_1pct", "M̂_c within 1 % after (s)")]
        fig, axes = plt.subplots(1, len(maps), figsize=(2.0 + 2.2 * len(maps) + 0.6 * len(maps) * len(study.grid[kx]),
                                                        1.6 + 0.45 * len(study.grid[ky])))
        for ax, (metric, title) in zip(axes, maps):
            tab = pd.DataFrame() if df.empty else df.pivot_table(index=ky, columns=kx, values=metric, aggfunc="mean")
            tab = tab.reindex(index=sorted(study.grid[ky]), columns=sorted(study.grid[kx]))
            val = tab.to_numpy(dtype=float)
            im = ax.imshow(val, origin="lower", aspect="auto", cmap="viridis")
            ax.set_xticks(range(tab.shape[1]), [f"{v:g}" for v in tab.columns])
            ax.set_yticks(range(tab.shape[0]), [f"{v:g}" for v in tab.index])
            mid = np.nanmean(val) if np.isfinite(val).any() else 0.0
            for (i, j), v in np.ndenumerate(val):
                ax.text(j, i, _cell_word(df, bad, ky, tab.index[i], kx, tab.columns[j]) if np.isnan(v) else f"{v:.2f}",
                        ha="center", va="center", fontsize=8,
                        color="k" if np.isnan(v) or v > mid else "w")  # a NaN cell is blank: black text
            ax.set_xlabel(_axis_label(kx))
            ax.set_ylabel(_axis_label(ky))
            ax.set_title(title, fontsize=9)
            fig.colorbar(im, ax=ax)
        each = f" (mean of {study.draws} draws)" if study.draws > 1 else ""
        fig.suptitle(f"{study.name}: time to converge{each}", fontsize=10)
        fig.tight_layout()
        paths.append(out_dir / "study_heatmap.png")
        fig.savefig(paths[-1], dpi=120)
        plt.close(fig)
    return paths


def _cell_word(done, bad, ky, vy, kx, vx) -> str:
    """What a heat-map cell without a time says: "never" (its runs completed without converging),
    "diverged" or "failed" (none completed)."""
    if ((done[ky] == vy) & (done[kx] == vx)).any():
        return "never"
    at = bad.loc[(bad[ky] == vy) & (bad[kx] == vx), "outcome"]
    return "diverged" if len(at) and (at == "diverged").all() else "failed"


def _axis_label(key: str) -> str:
    return {TEAM_SIZE: "team size N", "payload.mass": "payload mass M_c (kg)"}.get(key, key)
