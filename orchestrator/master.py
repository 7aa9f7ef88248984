"""The co-simulation master: a scenario's run, from its blocks to its summary.

A run (:func:`run_scenario`) is: the run folder checked and locked, a staging folder; the blocks made and
connected by signal name (:func:`assemble`: the reference, the plant, the controller described by
its model description or declaration, ``blocks.connect``); the recorder of the log's columns
(``recorder``); the faults and the watchdog as events (``events``); the simulator, which owns k and
t_k = k h and runs the exchange of the timing convention (``simulator``); then the summary, scored
from the log alone (``summary``). Timing: at t_k the master reads the plant's measurements, hands
them to the controller, calls its step over [t_k, t_k + h), reads the commands, holds them on the
plant while PyBullet takes ``physics_substeps`` steps. The CSV row stamped t_k holds the inputs
set at t_k and the outputs of that step: the commands applied over [t_k, t_k + h). The last row,
t = duration, has outputs that are never applied.

The master owns time; the plant and controller never advance a clock of their own.
"""
from __future__ import annotations

import contextlib
import json
import math
import platform
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from coopcl.controller_fmu.build import limit_note
from coopcl.plant.protocol import Plant
from coopcl.plant.vehicles import vehicle_class
from coopcl.plant.world import PlantConfig

from .blocks import Exchange, Reference, connect, connect_signals, unlogged_sources
from .connections import Signal, Wiring, WiringError, wire
from .controllers import (ControllerDescription, ControllerError, ParameterError, check_agents, controller_config,
                          describe, describe_model, open_controller, scenario_parameters, sha256_file)
from .events import scenario_events
from .recorder import Recorder
from .runfolder import RunTransaction, check_out_dir, write_text_whole
from .scenario import ScenarioError, dumps_toml
from .simulator import Interrupts, Simulator
from .summary import summarise

__all__ = ["RunResult", "run_scenario", "run_checked", "RunSetupError", "controller_config", "plant_config",
           "make_plant", "log_columns", "assemble", "check_setup", "Blocks", "SetupError", "SaturationWarning",
           "RunWarning"]


class SetupError(ControllerError):
    """The scenario's blocks cannot be connected, or its controller cannot take its parameters: one line,
    ``key: reason``, before the first step."""


class RunSetupError(ScenarioError):
    """A valid scenario whose run cannot be set up: its controller (an FMU made for another number of agents,
    a file that is not an FMU, a mode it does not have), its wiring or its controller's parameters. One line
    naming the scenario's file or the controller's, before the first step (``coopcl run`` exits 2)."""


class SaturationWarning(UserWarning):
    """The rotors could not give what the flight controller asked for during a run."""


class RunWarning(UserWarning):
    """Something about a run folder the user should know that does not change the run's result."""


@dataclass
class RunResult:
    out_dir: Path
    status: str  # "completed" | "diverged" | "interrupted" | "failed" (the log could not be summarised)
    summary: dict = field(default_factory=dict)
    message: str = ""


def plant_config(scn: dict) -> PlantConfig:
    """The configuration every vehicle shares (the vehicle's class adds its own: ``scenario_config``)."""
    contact = scn["contact"]
    return PlantConfig(
        agent_mass=np.array([a["mass"] for a in scn["agents"]]),
        attach=np.array([a["attach"] for a in scn["agents"]]),
        drag=np.array([a["drag"] for a in scn["agents"]]),
        payload_mass=scn["payload"]["mass"],
        disturbance=np.array(scn["payload"]["disturbance"]),
        payload_position=np.array(scn["payload"]["position"]),
        contact_model=contact["model"],
        stiffness=contact["stiffness"],
        contact_options={k: v for k, v in contact.items() if k not in ("model", "stiffness") and v is not None},
        gravity=scn["gravity"],
        dimension=scn["dimension"],
        dt=scn["step"],
        substeps=scn["physics_substeps"],
        preload=scn["plant"]["preload"],
        ground=scn["plant"]["ground"],
        ground_height=scn["plant"]["ground_height"],
    )


def make_plant(scn: dict) -> Plant:
    """The plant of ``plant.vehicle`` on ``plant.engine``, from the vehicle registry (plant/vehicles.py)."""
    cls = vehicle_class(scn["plant"]["vehicle"], scn["plant"]["engine"])
    return cls(cls.scenario_config(plant_config(scn), scn))


def log_columns(n: int, vehicle: str = "point") -> list[str]:
    """The log's columns of a run of the built-in CL controller with ``n`` agents of ``vehicle`` (known before any
    plant exists): ``time``, its inputs and outputs, then the plant's truth (the vehicle's ``signal_table``)."""
    table = vehicle_class(vehicle).signal_table(n)
    desc = describe_model("cl", n)
    wiring = wire(Reference.signals(), [Signal(*s) for s in table.sensors], [Signal(*s) for s in table.actuators],
                  list(desc.inputs), list(desc.outputs), unconnected=list(desc.unconnected))
    unread = [wiring.sources[j].name for j in unlogged_sources(wiring)]
    return ["time", *[s.name for s in desc.inputs], *[s.name for s in desc.outputs], *unread,
            *[name for name, _ in table.truth]]


def run_scenario(scn: dict, out_dir: str | Path, *, controller=None, fmu_path: Path | None = None,
                 log_every_step: bool = False, progress: bool = False, plot: bool = False,
                 view=None, overwrite: bool = False) -> RunResult:
    """Run a resolved scenario and write its run folder; with ``plot``, its figures too.

    The run is a transaction on its folder (``runfolder.RunTransaction``): the folder is checked
    (RunFolderError, before anything is written), locked for the whole run (a second run into it
    is refused, naming this one), and the run writes into a staging folder that replaces the
    previous run's files only once the run has a result. A run that cannot start (its controller
    does not load), whose writes fail, or that is interrupted before its first step leaves the
    folder as it was. A completed or diverged run of another scenario in the folder is refused
    unless ``overwrite``. The previous run's figures stay when the new log is byte for byte the
    old one (they show the same run), and go otherwise. Never raises for a run that diverges or
    fails: the result's status says "completed", "diverged", "interrupted" or "failed" (the log
    could not be summarised), and ``message`` why. A controller or a wiring the scenario cannot
    have is a :class:`SetupError` (a ControllerError) before the folder is touched
    (:func:`check_setup`). ``controller``: "fmu", "inprocess" or "python" instead of the
    scenario's ``controller.mode``; ``fmu_path``: run this FMU file as the scenario's controller.
    ``view``: an object whose ``show(row)`` is called with every row as it is logged
    (``coopcl.orchestrator.gui.LiveView``); it only reads the row.
    """
    check_setup(scn, controller, fmu_path)  # a controller or wiring it cannot have: before any file is touched
    out_dir = check_out_dir(out_dir)
    with Interrupts() as stop, RunTransaction(out_dir, f"run of {scn['name']}", dumps_toml(scn), overwrite) as txn:
        try:
            res = _run(scn, txn.staging, stop, controller=controller, fmu_path=fmu_path,
                       log_every_step=log_every_step, progress=progress, view=view)
        except OSError as exc:  # the disk filled up, a quota, a file-size limit: the folder stays as it was
            if exc.filename is not None and not str(exc.filename).startswith(str(txn.staging)):
                raise  # not the run folder's: a file the run reads (the FMU, say) says so itself
            raise OSError(exc.errno, f"writing the run failed ({exc.strerror}{limit_note(exc.errno)}); the folder is "
                                     f"as it was", str(out_dir)) from None
        stopped = stop.requested() and res.status != "interrupted"  # a signal after the last step: keep the run
        if plot and not stop.requested():
            try:
                _plot(res, out_dir)
            except KeyboardInterrupt:  # the run is done: keep it, without figures, then stop
                stopped = True
                for f in txn.staging.iterdir():
                    if f.suffix in (".png", ".part"):
                        f.unlink()
        txn.commit(keep_figures=not plot and _same_file(txn.out / "log.csv", txn.staging / "log.csv"))
    res.out_dir = out_dir
    if stopped:
        raise KeyboardInterrupt
    return res


def _same_file(a: Path, b: Path) -> bool:
    import filecmp

    try:
        return a.is_file() and filecmp.cmp(a, b, shallow=False)
    except OSError:
        return False


def run_checked(scn, out_dir: str | Path, **options) -> RunResult:
    """:func:`run_scenario` (same ``options``) as ``coopcl run`` and ``coopcl.run`` run it: a problem before
    the first step is a :class:`ScenarioError` of one line (a ``RunFolderError`` for the folder, a
    :class:`RunSetupError` for the blocks), and an actuator that saturated is a :class:`SaturationWarning`.
    A run that diverges or fails is a result, as from :func:`run_scenario`."""
    try:
        res = run_scenario(scn, out_dir, **options)
    except SetupError as exc:  # the scenario's wiring or controller parameters: name the scenario's file
        raise RunSetupError(each_line(f"{getattr(scn, 'source', '<scenario>')}: ", str(exc))) from None
    except ControllerError as exc:  # the controller's own words name its file
        raise RunSetupError(str(exc)) from None
    for who, sat in res.summary.get("actuator_saturation", {}).items():
        if sat["fraction_of_steps"] > 0:
            warnings.warn(f"{scn['name']}: {who}'s force saturated at actuator.max_force in "
                          f"{100 * sat['fraction_of_steps']:.2f} % of the steps (first at t = {sat['first_at']:g} s)",
                          SaturationWarning, stacklevel=3)  # the caller of coopcl.run or the CLI
    return res


def each_line(prefix: str, text: str) -> str:
    """``prefix`` before every line of ``text``: a wiring's problems, one line each, each naming the file."""
    return "\n".join(prefix + line for line in text.splitlines())


def _plot(res: RunResult, out_dir: Path) -> None:
    """The run's figures, into its staging folder. A log that cannot be plotted is a warning, not a failure."""
    from .plots import plot_run

    if not res.summary.get("rows"):  # nothing to draw; the run's own message says no rows were logged
        return
    try:
        plot_run(res.out_dir)
    except Exception as exc:  # a figure is not a result: say so, keep the run's status
        warnings.warn(f"{out_dir}: figures not written ({type(exc).__name__}: {exc})", RunWarning, stacklevel=3)


def _run(scn: dict, out_dir: Path, stop: Interrupts, *, controller, fmu_path: Path | None,
         log_every_step: bool, progress: bool, view=None) -> RunResult:
    """The run itself, in its staging folder: blocks, recorder, events, then the simulator. A signal before
    the first step (``stop``) is a KeyboardInterrupt: a run that did not start."""
    mode, obj = controller_choice(scn, controller)
    h = scn["step"]
    write_text_whole(out_dir / "scenario.toml", dumps_toml(scn))
    with contextlib.ExitStack() as stack:
        blocks = assemble(scn, mode, fmu_path, stack, obj)
        stop.check()
        write_controller_record(out_dir, blocks)
        recorder = Recorder(out_dir / "log.csv", blocks.wiring, blocks.exchange, blocks.plant, view)
        events = scenario_events(scn, blocks.plant, [s.name for s in blocks.wiring.sources])
        sim = Simulator(h, int(round(scn["duration"] / h)), 1 if log_every_step else int(round(scn["log_interval"] / h)),
                        scn["physics_substeps"])
        outcome = sim.run(blocks.exchange, blocks.controller, blocks.plant, recorder, events, stop,
                          scn["name"] if progress else None)
        rotors = blocks.plant.saturation() if hasattr(blocks.plant, "saturation") else None
        plant_record = _plant_record(blocks.plant)
    return write_summary(scn, out_dir, blocks, recorder, events, outcome, mode, rotors, plant_record)


def write_controller_record(out_dir: Path, blocks: Blocks) -> None:
    """fmu.json: the FMU a run steps, its checksum and the parameters it was given (nothing without an FMU)."""
    if blocks.fmu_path is not None:
        write_text_whole(out_dir / "fmu.json", json.dumps({
            "fmu": str(blocks.fmu_path.resolve()), "sha256": sha256_file(blocks.fmu_path),
            "parameters": blocks.parameters}, indent=2) + "\n")


def write_summary(scn, out_dir: Path, blocks: Blocks, recorder, events, outcome, mode: str, rotors,
                  plant_record: dict) -> RunResult:
    """summary.json of a run whose recorder is closed, scored from its log; the run's result."""
    h = scn["step"]
    summary, why = _summary_of(scn, recorder)
    status, message = outcome.status, outcome.message
    if why and status == "completed":  # never a green light on a log nobody can read back
        status, message = "failed", why
    summary.update(events.report())
    if rotors is not None:
        summary["saturation"] = _saturation(rotors, h, scn["name"], outcome.steps * h)
    summary.update({
        "status": status, "message": message, "stopped_at": outcome.stopped_at, "controller": mode,
        "steps": outcome.steps, "wall_time_s": outcome.wall_time_s,
        "real_time_factor": (outcome.steps * h) / outcome.wall_time_s if outcome.wall_time_s > 0 else None,
        "wiring": blocks.wiring_record(), "plant": plant_record, "loop": {"path": outcome.loop, "why": outcome.loop_why},
        "versions": _versions(),
    })
    write_text_whole(out_dir / "summary.json", json.dumps(_clean(summary), indent=2) + "\n")
    return RunResult(out_dir=out_dir, status=status, summary=summary, message=message)


@dataclass
class Blocks:
    """A run's blocks, connected: the reference, the plant, the controller (and its description, the FMU file
    and the parameter values it was given), the wiring and its per-step exchange."""

    reference: Reference
    plant: object
    description: ControllerDescription
    wiring: Wiring
    exchange: Exchange
    controller: object
    parameters: dict
    fmu_path: Path | None

    def wiring_record(self) -> dict:
        """What the run's summary says of the wiring: the controller, its inputs left at their start
        values, and the connections between different names."""
        rows = self.wiring.describe()
        return {"controller": self.description.label,
                "unconnected": [d[len("controller."):] for d, src in rows if src == "start value"],
                "mapped": {d: src for d, src in rows
                           if src != "start value" and d.split(".", 1)[1] != src.split("controller.", 1)[-1]}}


def controller_choice(scn, controller=None) -> tuple[str, object]:
    """(mode, Python controller or None) of a run: ``controller`` is a mode ("fmu", "inprocess", "python"), a
    Python controller object or class (mode "object"), or None: the scenario's (``[controller] python`` is
    mode "object" too)."""
    if controller is None or isinstance(controller, str):
        if controller is None and scn["controller"].get("python"):
            return "object", None
        return controller or scn["controller"]["mode"], None
    return "object", controller


def assemble(scn, mode: str, fmu_path: Path | None, stack: contextlib.ExitStack, obj=None) -> Blocks:
    """The blocks of a scenario, connected by name, the controller instantiated with its parameters (every
    block closed by ``stack``); :class:`SetupError` when the controller or the wiring cannot be. ``obj``: a
    Python controller (object or class) for mode "object"."""
    n = len(scn["agents"])
    desc = describe(scn, mode, fmu_path, obj)
    check_agents(desc, n)
    plant = make_plant(scn)
    stack.callback(plant.close)
    reference = Reference(scn["desired_velocity"])
    wiring, parameters = _wiring_and_parameters(scn, desc, lambda: connect(scn, reference, plant, desc))
    ctrl, path = open_controller(desc, parameters, mode, n)
    stack.callback(ctrl.close)
    exchange = Exchange(wiring, reference, plant, desc.input_starts)
    return Blocks(reference, plant, desc, wiring, exchange, ctrl, parameters, path)


def check_setup(scn, mode=None, fmu_path: Path | None = None) -> None:
    """Refuse, before anything is built or written, what :func:`assemble` would: the controller the scenario
    names (its description, its agents), the wiring by name (from the plant's declared signals), the
    controller's parameter values. :class:`SetupError` (``key: reason``) or :class:`ControllerError`.
    ``mode``: as :func:`run_scenario`'s ``controller``."""
    n = len(scn["agents"])
    mode, obj = controller_choice(scn, mode)
    desc = describe(scn, mode, fmu_path, obj)
    check_agents(desc, n)
    table = vehicle_class(scn["plant"]["vehicle"], scn["plant"]["engine"]).signal_table(n)
    _wiring_and_parameters(scn, desc, lambda: connect_signals(scn, table.sensors, table.actuators, desc))


def _wiring_and_parameters(scn, desc: ControllerDescription, wiring_of) -> tuple[Wiring, dict]:
    """``wiring_of()``, and the controller's parameter values given what it feeds; :class:`SetupError`."""
    try:
        wiring = wiring_of()
        fed = {s.name for s, j in zip(wiring.controller_inputs, wiring.controller_from) if j >= 0}
        return wiring, scenario_parameters(scn, desc, fed)
    except (WiringError, ParameterError) as exc:
        raise SetupError(str(exc)) from None


def _summary_of(scn: dict, log) -> tuple[dict, str]:
    """The run's summary read back from its log.csv, and why it cannot be trusted ('' if it can).

    The log must read back with every row the run wrote; a summary that cannot be made is
    an empty one with the reason.
    """
    try:
        summary = summarise(scn, log.path)
    except Exception as exc:  # a log the run wrote must always summarise: anything else is a failed run
        return {"rows": 0}, f"log.csv cannot be summarised ({type(exc).__name__}: {exc})"
    if summary.get("rows", 0) != log.rows:
        return summary, f"log.csv reads back {summary.get('rows', 0)} rows, the run wrote {log.rows}"
    return summary, ""


def _saturation(stats: dict, h: float, name: str, duration: float) -> dict:
    """summary.json's "saturation" entry (per agent the fraction of physics substeps saturated, that time in
    seconds, the first step with one), and a warning when any rotor saturated."""
    out = {}
    for i, (frac, first) in enumerate(zip(stats["fraction"], stats["first_step"]), start=1):
        out[f"agent[{i}]"] = {"fraction_of_time": frac, "time_s": frac * duration,
                              "first_time": None if first is None else round(first * h, 12)}
    hit = {k: v for k, v in out.items() if v["first_time"] is not None}
    out["any"] = bool(hit)
    if hit:
        parts = ", ".join(f"{k} {100 * v['fraction_of_time']:.2f} % of the time from t = {v['first_time']:g} s"
                          for k, v in hit.items())
        warnings.warn(f"{name}: rotor saturation: {parts} (the applied forces differed from F_i)",
                      SaturationWarning, stacklevel=4)
    return out


def _clean(obj):
    """JSON has no NaN or infinity: write them as null."""
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def _plant_record(plant: Plant) -> dict:
    """summary.json's "plant": the engine and vehicle, which path ran (C core or numpy reference) and why, and
    what the ground saw (the lowest centre of mass, m; body-substeps it pushed), where the plant says."""
    record = plant.provenance() if hasattr(plant, "provenance") else {"engine": plant.engine,
                                                                       "vehicle": plant.vehicle}
    if hasattr(plant, "lowest_altitude"):
        record.update(lowest_altitude=plant.lowest_altitude(), ground_contacts=plant.ground_contacts())
    return record


def _versions() -> dict:
    from . import distribution_version  # importlib.metadata's answers, without importing it (__init__.py)

    out = {"python": platform.python_version()}
    for mod in ("numpy", "pybullet", "fmpy", "pythonfmu", "coopcl"):
        out[mod] = distribution_version(mod)
    return out
