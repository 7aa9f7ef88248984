"""coopcl benchmark: `make bench` (or `python bench/bench.py [--quick]`).

Measures, in one run so that the ratios are comparable on a shared machine:

- the whole co-simulation of paper example 1 (N = 2, h = 1 ms, 20 s) through the FMU
  and with the controller in-process: wall time, real-time factor, µs per step;
- the split of a step: plant (PyBullet world + springs + drag), controller core
  (the C controller in-process, through its ctypes call), FMU boundary (the native FMU's fmi2SetReal +
  fmi2DoStep + fmi2GetReal + fmi2GetBoolean, less the core it runs), logging; each timed in its own replay
  loop on the inputs of a recorded run, so the numbers are of the real code and not of a timer inside the loop;
- the C controller's step alone (bench/core_step.c, no Python around it), and the Python reference's;
- the bare PyBullet loop with the same bodies (read the states, apply forces, step,
  through PyBullet's Python API and nothing else), the physics limit;
- the same for N = 4, 8, 16, 32 agents (agents evenly around the payload);
- peak RSS of a 20-s and a 600-s run, each in a fresh process;
- the physics floor (``bench_floor``, bench/floor.c): the plant core's bodies stepped through the same
  Bullet C API calls with nothing else, beside the co-simulation for N = 2, 8, 32 and quadrotor-example-1
  (``--only-floor``: this part alone);
- quadrotors (``bench_quadrotors``): the built-in quadrotor scenarios for N = 2, 4, 8
  (quadrotor-example-1, quadrotor-team-4, quadrotor-team-8) through the FMU beside the same
  scenario flown by point agents, in the same run: wall times and their ratio; the plant's
  step alone (the C core and the numpy reference, and the point plant) and the
  controller core alone, each on its own recorded inputs (``--only-quadrotors``: this part alone).
- the two engines (``bench_engines``): paper example 1, its team of N = 32 and quadrotor-example-1 on
  PyBullet and on MuJoCo, in pairs: the whole run in-process and the plant alone on the same recorded
  commands, and their ratios; MuJoCo's numpy reference too, on the first REFERENCE_STEPS commands
  (``--only-engines``: this part alone).

Every figure is the median of ``--repeat`` repetitions.
"""
from __future__ import annotations

import argparse
import json
import math
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from coopcl.controller_fmu.build import cached_fmu  # noqa: E402
from coopcl.controller_fmu.build import _compile, _core_object  # noqa: E402
from coopcl.controller_fmu.core import CLController, parameter_vector  # noqa: E402
from coopcl.controller_fmu.native import NativeController  # noqa: E402
from coopcl.orchestrator.controllers import FmuController  # noqa: E402
from coopcl.orchestrator.logger import CsvLog  # noqa: E402
from coopcl.orchestrator.master import controller_config, log_columns, plant_config, run_scenario  # noqa: E402
from coopcl.orchestrator.scenario import load_scenario  # noqa: E402
from coopcl.plant.world import PointMassPlant, pybullet  # noqa: E402


def scenario(n: int, duration: float) -> dict:
    scn = load_scenario("paper-example-1", duration=duration)
    if n != 2:
        r = 0.15
        scn = scn.replace(agents=[{"mass": 0.75, "attach": [r * math.cos(2 * math.pi * i / n),
                                                            r * math.sin(2 * math.pi * i / n), 0.0],
                                   "drag": [0.2061] * 3} for i in range(n)])
    return scn


def timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def record_inputs(scn: dict):
    """Run once in-process, keeping every step's inputs, outputs and log row in memory: the replay material."""
    from coopcl.orchestrator.profiles import make_profile

    n = len(scn["agents"])
    h = scn["step"]
    steps = int(round(scn["duration"] / h))
    ctl = NativeController(n, parameter_vector(controller_config(scn)))
    plant = PointMassPlant(plant_config(scn))
    vd_of = make_profile(scn["desired_velocity"])
    n_in = 3 + 9 * n
    U = np.zeros((steps + 1, 12 * n + 9))
    Y = np.zeros((steps + 1, ctl.n_outputs))
    rows = np.zeros((steps + 1, len(log_columns(n))))
    for k in range(steps + 1):
        u = U[k]
        u[:3] = vd_of(k * h)
        a = u[3:n_in].reshape(n, 3, 3)
        a[:, 0], a[:, 1], a[:, 2] = plant.pos[:n], plant.vel[:n], plant.contact_forces()
        u[n_in:n_in + 3] = plant.vel[n]
        Y[k] = ctl.step(k * h, h, u)
        rows[k, 0] = k * h
        rows[k, 1:1 + len(u)] = u
        rows[k, 1 + len(u):1 + len(u) + len(Y[k])] = Y[k]
        if k < steps:
            plant.advance(Y[k, :9 * n].reshape(n, 3, 3)[:, 0])
    plant.close()
    return rows, U, Y


def bench_plant(scn, F_rec, python_path: bool = False) -> float:
    """Seconds per step of the point plant alone, replaying the commands F_rec; ``python_path``: its Python
    reference (plant/reference.py, PyBullet's Python API) instead of the C core (the same bits)."""
    plant = PointMassPlant(plant_config(scn), path="reference" if python_path else None)
    steps = len(F_rec) - 1

    def loop():
        for k in range(steps):
            plant.contact_forces()  # what the master reads for the measurements
            plant.advance(F_rec[k])
    dt = timed(loop)
    plant.close()
    return dt / steps


def bench_bare_pybullet(scn, steps: int) -> float:
    """The physics limit: the same bodies, states read and forces applied through the Python API only."""
    cfg = plant_config(scn)
    c = pybullet.connect(pybullet.DIRECT)
    pybullet.setGravity(0, 0, -9.81, physicsClientId=c)
    pybullet.setTimeStep(cfg.dt, physicsClientId=c)
    bodies = []
    for m, pos in [(cfg.payload_mass, cfg.payload_position)] + [(float(m), cfg.payload_position + r)
                                                               for m, r in zip(cfg.agent_mass, cfg.attach)]:
        b = pybullet.createMultiBody(baseMass=m, basePosition=list(map(float, pos)), physicsClientId=c)
        pybullet.changeDynamics(b, -1, linearDamping=0, angularDamping=0, physicsClientId=c)
        bodies.append(b)
    force = [0.0, 0.0, 9.81 * 0.75]
    wf = pybullet.WORLD_FRAME

    def loop():
        for _ in range(steps):
            for b in bodies:
                pos, _ = pybullet.getBasePositionAndOrientation(b, physicsClientId=c)
                pybullet.getBaseVelocity(b, physicsClientId=c)
                pybullet.applyExternalForce(b, -1, force, pos, wf, physicsClientId=c)
            pybullet.stepSimulation(physicsClientId=c)
    dt = timed(loop)
    pybullet.disconnect(c)
    return dt / steps


def bench_core(scn, U, form: str = "c") -> float:
    """The controller alone on recorded inputs, called from Python: "c" (the C controller through ctypes, as
    --controller inprocess runs it) or "python" (the readable reference)."""
    cfg = controller_config(scn)
    ctl = NativeController(cfg.n_agents, parameter_vector(cfg)) if form == "c" else CLController(cfg)
    h = scn["step"]
    rows = U if form == "c" else U[:2000]  # the reference is slow: 2 s of it is enough for a figure

    def loop():
        for k in range(len(rows)):
            ctl.step(k * h, h, rows[k])
    return timed(loop) / len(rows)


_CORE_STEP = None


def bench_core_alone(scn, U, tmp: Path, repeat: int) -> float:
    """µs per cl_step with no Python around it (bench/core_step.c, compiled here against the same object)."""
    global _CORE_STEP
    if _CORE_STEP is None:
        _CORE_STEP = tmp / "core_step"
        obj = _core_object()
        _compile([ROOT / "bench" / "core_step.c", obj, obj.with_name("numtext.o")], _CORE_STEP, [ROOT / "controller_fmu"],
                 kind="program")
        _CORE_STEP.chmod(0o755)
    n = len(scn["agents"])
    params, inputs = tmp / "params.bin", tmp / "inputs.bin"
    np.asarray(parameter_vector(controller_config(scn)), dtype="<f8").tofile(params)
    np.ascontiguousarray(U, dtype="<f8").tofile(inputs)
    out = subprocess.run([str(_CORE_STEP), str(n), str(params), str(inputs), str(len(U)), str(max(repeat, 3))],
                         capture_output=True, text=True, check=True).stdout.split()
    return float(out[0]) / 1000.0


def bench_fmu(scn, U, fmu) -> float:
    ctl = FmuController(fmu, controller_config(scn))
    h = scn["step"]

    def loop():
        for k in range(len(U)):
            ctl.step(k * h, h, U[k])
    dt = timed(loop)
    ctl.close()
    return dt / len(U)


def bench_log(scn, data, tmp: Path) -> float:
    every = int(round(scn["log_interval"] / scn["step"]))
    rows = data[::every]
    log = CsvLog(tmp / "bench_log.csv", log_columns(len(scn["agents"])))

    def loop():
        for r in rows:
            log.append(r)
        log.close()
    return timed(loop) / len(data)


def bench_full(scn, tmp: Path, controller: str, loop: str = "") -> float:
    """The run's loop wall time (summary.json), s; ``loop="python"``: the Python loop (COOPCL_LOOP)."""
    import os

    old = os.environ.get("COOPCL_LOOP")
    os.environ["COOPCL_LOOP"] = loop
    try:
        res = run_scenario(scn, tmp / f"full_{controller}", controller=controller, overwrite=True)
    finally:
        if old is None:
            os.environ.pop("COOPCL_LOOP")
        else:
            os.environ["COOPCL_LOOP"] = old
    assert res.status == "completed", res.message
    return res.summary["wall_time_s"]


def peak_rss(duration: float) -> float:
    """MiB, a fresh process running paper example 1 for `duration` s through the FMU.

    Read from VmHWM, the new address space's own high-water mark: getrusage's ru_maxrss
    survives execve on Linux, so in a child it would report this (large) process's peak.
    """
    code = (
        "import sys, tempfile\n"
        f"sys.path.insert(0, {str(ROOT)!r})\n"
        "from coopcl.orchestrator.scenario import load_scenario\n"
        "from coopcl.orchestrator.master import run_scenario\n"
        f"scn = load_scenario('paper-example-1', duration={duration!r})\n"
        "with tempfile.TemporaryDirectory() as d:\n"
        "    run_scenario(scn, d)\n"
        "hwm = [l for l in open('/proc/self/status') if l.startswith('VmHWM:')][0]\n"
        "print(int(hwm.split()[1]))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return int(out.stdout.strip().splitlines()[-1]) / 1024.0  # kB -> MiB


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--agents", default="2,4,8,16,32")
    ap.add_argument("--duration", type=float, default=20.0, help="simulated seconds of the full runs")
    ap.add_argument("--quick", action="store_true", help="2 s runs, N = 2 and 32 only, one repetition, no RSS")
    ap.add_argument("--json", help="also write the figures here")
    ap.add_argument("--only-floor", action="store_true", help="the physics floor against the co-simulation alone")
    add_quadrotor_arguments(ap)
    ap.add_argument("--only-engines", action="store_true", help="the PyBullet / MuJoCo part alone")
    args = ap.parse_args(argv)
    if args.quick:
        args.repeat, args.agents, args.duration = 1, "2,32", 2.0
    if args.only_quadrotors:
        return quadrotors_main(args)
    if args.only_floor:
        with tempfile.TemporaryDirectory() as tmpd:
            print_floor(floor_rows(args.duration, args.repeat, Path(tmpd)))
        return 0
    if args.only_engines:
        return engines_main(args)
    med = statistics.median
    rows = []
    with tempfile.TemporaryDirectory() as tmpd:
        tmp = Path(tmpd)
        for n in [int(x) for x in args.agents.split(",")]:
            scn = scenario(n, args.duration)
            fmu = cached_fmu(n)
            steps = int(round(scn["duration"] / scn["step"]))
            data, U, Y = record_inputs(scn)
            F = Y[:, :9 * n].reshape(len(Y), n, 3, 3)[:, :, 0]
            r = {"N": n, "steps": steps}
            r["full_fmu_s"] = med([bench_full(scn, tmp, "fmu") for _ in range(args.repeat)])
            r["full_inprocess_s"] = med([bench_full(scn, tmp, "inprocess") for _ in range(args.repeat)])
            # The plant's C path and its Python path, timed in pairs, back to back.
            plant_pairs = [(bench_plant(scn, F), bench_plant(scn, F, python_path=True)) for _ in range(args.repeat)]
            r["plant_us"] = 1e6 * med([c for c, _ in plant_pairs])
            r["plant_python_us"] = 1e6 * med([p for _, p in plant_pairs])
            r["bare_pybullet_us"] = 1e6 * med([bench_bare_pybullet(scn, steps) for _ in range(args.repeat)])
            # The boundary is the FMU replay less the core replay: timed in pairs, back to back, and the
            # median of the pairs' differences taken, so that a drift of the machine's speed cancels.
            pairs = [(bench_core(scn, U), bench_fmu(scn, U, fmu)) for _ in range(args.repeat)]
            r["core_us"] = 1e6 * med([c for c, _ in pairs])
            r["fmu_us"] = 1e6 * med([f for _, f in pairs])
            r["boundary_us"] = 1e6 * med([f - c for c, f in pairs])
            r["core_alone_us"] = bench_core_alone(scn, U, tmp, args.repeat)
            r["core_python_us"] = 1e6 * med([bench_core(scn, U, "python") for _ in range(min(args.repeat, 2))])
            r["log_us"] = 1e6 * med([bench_log(scn, data, tmp) for _ in range(args.repeat)])
            r["step_us"] = 1e6 * r["full_fmu_s"] / (steps + 1)
            r["rtf"] = scn["duration"] / r["full_fmu_s"]
            rows.append(r)
            print(f"N={n:3d}: {r['full_fmu_s']:.3f} s wall for {scn['duration']:g} s ({r['rtf']:.1f}x real time), "
                  f"{r['step_us']:.1f} us/step", flush=True)
        quad_rows = bench_quadrotors(quad_team_sizes(args), args.duration, args.repeat, tmp)
        floor = floor_rows(args.duration, args.repeat, tmp)
        engine_rows = bench_engines(args.duration, args.repeat, tmp)
        rss = {}
        if not args.quick:
            rss = {"20 s": peak_rss(20.0), "600 s": peak_rss(600.0)}
    print()
    print("| N | wall [s] | RTF | µs/step | plant | core | FMU boundary | log | other | in-process wall [s] "
          "| bare PyBullet µs/step | co-sim / bare | µs per agent-step |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        other = r["step_us"] - r["plant_us"] - r["core_us"] - r["boundary_us"] - r["log_us"]
        print(f"| {r['N']} | {r['full_fmu_s']:.3f} | {r['rtf']:.1f} | {r['step_us']:.1f} | {r['plant_us']:.1f} | "
              f"{r['core_us']:.1f} | {r['boundary_us']:.1f} ({100 * r['boundary_us'] / r['step_us']:.0f} %) | "
              f"{r['log_us']:.2f} | {other:.1f} | {r['full_inprocess_s']:.3f} | {r['bare_pybullet_us']:.1f} | "
              f"{r['step_us'] / r['bare_pybullet_us']:.2f} | {r['step_us'] / r['N']:.2f} |")
    print("\ncontroller µs/step: the C step alone / the C controller through ctypes / the Python reference: " +
          ", ".join(f"N = {r['N']}: {r['core_alone_us']:.2f} / {r['core_us']:.2f} / {r['core_python_us']:.0f}"
                    for r in rows))
    print("\npoint plant µs/step: the C core (plant/plantcore.c) / the numpy reference: " +
          ", ".join(f"N = {r['N']}: {r['plant_us']:.1f} / {r['plant_python_us']:.1f}" for r in rows))
    by_n = {r["N"]: r for r in rows}
    if 4 in by_n and 32 in by_n:
        print(f"\nscaling: µs per agent-step at N = 32 / at N = 4 = "
              f"{(by_n[32]['step_us'] / 32) / (by_n[4]['step_us'] / 4):.2f}")
    if rss:
        print(f"peak RSS: 20 s run {rss['20 s']:.0f} MiB, 600 s run {rss['600 s']:.0f} MiB "
              f"(ratio {rss['600 s'] / rss['20 s']:.2f})")
    print_quadrotors(quad_rows)
    print_floor(floor)
    print_engines(engine_rows)
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "rss_mib": rss, "quadrotors": quad_rows, "floor": floor,
                                               "engines": engine_rows}, indent=2))
    return 0


# ------------------------------------------------------------------ quadrotors
QUAD_SCENARIOS = {2: "quadrotor-example-1", 4: "quadrotor-team-4", 8: "quadrotor-team-8"}


def add_quadrotor_arguments(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--quad-agents", default="2,4,8", help="quadrotor team sizes (2, 4, 8: the built-in scenarios)")
    ap.add_argument("--only-quadrotors", action="store_true", help="the quadrotor part alone")


def quad_team_sizes(args) -> list:
    return [2] if args.quick else [int(x) for x in args.quad_agents.split(",") if x]


def quadrotors_main(args) -> int:
    """``--only-quadrotors``: the quadrotor part of the bench alone."""
    with tempfile.TemporaryDirectory() as tmpd:
        quad_rows = bench_quadrotors(quad_team_sizes(args), args.duration, args.repeat, Path(tmpd))
    print_quadrotors(quad_rows)
    if args.json:
        Path(args.json).write_text(json.dumps({"quadrotors": quad_rows}, indent=2))
    return 0


def quad_scenario(n: int, duration: float, vehicle: str = "quadrotor") -> dict:
    """The built-in quadrotor scenario with n vehicles, or the same scenario flown by point agents."""
    changes = {"duration": duration, "plant.vehicle": vehicle}
    if vehicle == "point":
        changes["payload.rotation"] = "locked"
    return load_scenario(QUAD_SCENARIOS[n], **changes)


def record_run(scn: dict):
    """Run once in-process through the master's blocks (coopcl.orchestrator.master.assemble: the plant, the wiring by
    name, the C controller), keeping every step's controller inputs and F_i."""
    import contextlib

    from coopcl.orchestrator.master import assemble

    h = scn["step"]
    steps = int(round(scn["duration"] / h))
    with contextlib.ExitStack() as stack:
        b = assemble(scn, "inprocess", None, stack)
        ex, ctl, plant = b.exchange, b.controller, b.plant
        U = np.zeros((steps + 1, ex.n_inputs))
        F = []
        for k in range(steps + 1):
            ex.fill(U[k], ex.read(k * h))
            y = ctl.step(k * h, h, U[k])
            if k < steps:
                F.append([list(f) for f in ex.commands(y)])
                plant.advance(F[-1])
    return U, F


def bench_plant_replay(scn: dict, F: list, compiled: bool | None = None) -> float:
    """µs per step of the plant alone on recorded commands (as the master drives it: measurements, advance).
    ``compiled``: True the C core, False the numpy reference, None the default."""
    from coopcl.orchestrator.master import make_plant

    plant = make_plant(scn)
    if compiled is not None:
        cfg = plant.cfg
        plant.close()
        plant = type(plant)(cfg, path="c" if compiled else "reference")
    advance, sensors = plant.advance, plant.sensor_values

    def loop():
        for f in F:
            sensors()
            advance(f)
    dt = timed(loop)
    plant.close()
    return 1e6 * dt / len(F)


def bench_quadrotors(team_sizes: list, duration: float, repeat: int, tmp: Path) -> list:
    """Quadrotors beside point agents, the same scenario, the same run: see the module docstring."""
    import warnings

    from coopcl.orchestrator.master import SaturationWarning

    from coopcl.plant import core

    arithmetic, forms = core.load()[1], ([True, False] if core.load()[0] is not None else [False])
    med = statistics.median
    out = []
    for n in team_sizes:
        quad, point = quad_scenario(n, duration), quad_scenario(n, duration, "point")
        steps = int(round(duration / quad["step"]))
        cached_fmu(n)
        r = {"N": n, "scenario": QUAD_SCENARIOS[n], "steps": steps, "duration": duration, "plant_path": arithmetic}
        walls = {"quad": [], "point": []}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", SaturationWarning)
            for _ in range(repeat):  # interleaved, so that a drift of the machine's speed hits both alike
                walls["quad"].append(bench_full(quad, tmp, "fmu"))
                walls["point"].append(bench_full(point, tmp, "fmu"))
            U_q, F_q = record_run(quad)
            U_p, F_p = record_run(point)
        r["quad_wall_s"], r["point_wall_s"] = med(walls["quad"]), med(walls["point"])
        r["ratio"] = r["quad_wall_s"] / r["point_wall_s"]
        r["quad_rtf"], r["point_rtf"] = duration / r["quad_wall_s"], duration / r["point_wall_s"]
        for c in forms:
            key = {True: "plant_c_us", False: "plant_floats_us", None: "plant_numpy_us"}[c]
            r[key] = med([bench_plant_replay(quad, F_q, c) for _ in range(repeat)])
        r["plant_point_us"] = med([bench_plant_replay(point, F_p) for _ in range(repeat)])
        r["core_quad_us"] = 1e6 * med([bench_core(quad, U_q) for _ in range(repeat)])
        r["core_point_us"] = 1e6 * med([bench_core(point, U_p) for _ in range(repeat)])
        # The controller's cost depends on its inputs (how often its stack screens fall back to Python):
        # the quadrotor run with the core's cost on the point agents' inputs instead of its own.
        excess = max(0.0, r["core_quad_us"] - r["core_point_us"]) * 1e-6 * (steps + 1)
        r["quad_wall_same_core_s"] = r["quad_wall_s"] - excess
        r["ratio_same_core"] = r["quad_wall_same_core_s"] / r["point_wall_s"]
        out.append(r)
        print(f"quadrotors N={n}: {r['quad_wall_s']:.3f} s wall ({r['quad_rtf']:.1f}x real time), point agents "
              f"{r['point_wall_s']:.3f} s ({r['point_rtf']:.1f}x): ratio {r['ratio']:.2f}", flush=True)
    return out


# ------------------------------------------------------------------ the physics floor
# (N, vehicle, physics substeps: None for the scenario's own; paper example 1 also at 1, the step as Bullet's)
FLOOR_CASES = [(2, "point", None), (8, "point", None), (32, "point", None), (2, "quadrotor", None), (2, "point", 1)]


def bench_floor(plant, steps: int) -> float:
    """µs per physics step of bench/floor.c on the bodies of ``plant`` (a made plant: its core's spec)."""
    import ctypes

    from coopcl.controller_fmu.build import cached_library
    from coopcl.plant import core

    lib = ctypes.CDLL(str(cached_library("coopcl_floor", [ROOT / "plant" / "plantcore.c", ROOT / "bench" / "floor.c"],
                                         [ROOT / "plant" / "plantcore.h"])))
    loaded, why = core.bind(lib)
    if loaded is None:
        raise RuntimeError(f"the floor cannot run: {why}")
    lib.floor_run.argtypes = [ctypes.c_void_p] + [ctypes.c_int] * 3
    c = core.CCore(plant.core_spec, loaded)
    quad = plant.vehicle == "quadrotor"
    torques = plant.n + (1 if quad and plant.free else 0) if quad else 0
    t0 = time.perf_counter()
    bad = lib.floor_run(c._handle, plant.n, torques, steps)
    dt = time.perf_counter() - t0
    c.close()
    if bad:
        raise RuntimeError("the floor's Bullet loop failed")
    return 1e6 * dt / steps


def floor_rows(duration: float, repeat: int, tmp: Path) -> list:
    """Co-simulation (through the FMU) against the floor, µs per step, for FLOOR_CASES."""
    import warnings

    from coopcl.orchestrator.master import SaturationWarning, make_plant

    med = statistics.median
    rows = []
    for n, vehicle, substeps in FLOOR_CASES:
        scn = quad_scenario(n, duration) if vehicle == "quadrotor" else scenario(n, duration)
        if substeps is not None:
            scn = scn.replace(physics_substeps=substeps)
        steps = int(round(duration / scn["step"]))
        cached_fmu(n)
        plant = make_plant(scn)
        walls, walls_python, floors = [], [], []
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", SaturationWarning)
            for _ in range(repeat):  # interleaved, so that a drift of the machine's speed hits both alike
                walls.append(bench_full(scn, tmp, "fmu"))
                walls_python.append(bench_full(scn, tmp, "fmu", loop="python"))
                floors.append(bench_floor(plant, steps * scn["physics_substeps"]))
        plant.close()
        # The floor per communication step: its physics steps (physics_substeps of them) at the floor's cost each.
        r = {"N": n, "vehicle": vehicle, "substeps": scn["physics_substeps"],
             "cosim_us": 1e6 * med(walls) / (steps + 1), "floor_us": med(floors) * scn["physics_substeps"],
             "cosim_python_us": 1e6 * med(walls_python) / (steps + 1)}
        r["ratio"] = r["cosim_us"] / r["floor_us"]
        r["ratio_python"] = r["cosim_python_us"] / r["floor_us"]
        rows.append(r)
        print(f"floor {vehicle} N={n}: co-simulation {r['cosim_us']:.1f} us/step (Python loop "
              f"{r['cosim_python_us']:.1f}), floor {r['floor_us']:.1f}: {r['ratio']:.2f} ({r['ratio_python']:.2f})",
              flush=True)
    return rows


def print_floor(rows: list) -> None:
    print("\nThe physics floor (bench/floor.c: the same bodies, the same Bullet C API calls, nothing else):\n")
    print("| N | vehicle | physics substeps | co-simulation µs/step (FMU, C loop) | the same, Python loop | "
          "floor µs/step | co-simulation / floor: C loop | Python loop |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['N']} | {r['vehicle']} | {r['substeps']} | {r['cosim_us']:.1f} | {r['cosim_python_us']:.1f} | "
              f"{r['floor_us']:.1f} | "
              f"{r['ratio']:.2f} | {r['ratio_python']:.2f} |")


def print_quadrotors(rows: list) -> None:
    if not rows:
        return
    print(f"\nQuadrotors through the FMU beside point agents, the same scenario (plant: "
          f"{rows[0]['plant_path']}):\n")
    print("| N | scenario | quadrotors wall [s] | × real time | point agents wall [s] | × real time | quad / point "
          "| plant µs/step: quad C core / quad numpy reference / point | core µs/step on quad / point inputs "
          "| quad wall with the point inputs' core cost [s] (× real time, / point) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        c = f"{r['plant_c_us']:.1f}" if "plant_c_us" in r else "n/a"
        py = r.get("plant_floats_us", r.get("plant_numpy_us"))
        print(f"| {r['N']} | {r['scenario']} | {r['quad_wall_s']:.3f} | {r['quad_rtf']:.1f} | {r['point_wall_s']:.3f} | "
              f"{r['point_rtf']:.1f} | {r['ratio']:.2f} | {c} / {py:.1f} / {r['plant_point_us']:.1f} | "
              f"{r['core_quad_us']:.1f} / {r['core_point_us']:.1f} | {r['quad_wall_same_core_s']:.3f} "
              f"({r['duration'] / r['quad_wall_same_core_s']:.1f}×, {r['ratio_same_core']:.2f}) |")


# ------------------------------------------------------------------ engines
ENGINE_CASES = (("paper-example-1", 2), ("N = 32", 32), ("quadrotor-example-1", None))
REFERENCE_STEPS = 1000  # steps of the MuJoCo plant's numpy reference timed per case (it is slow)


def engine_scenario(n: int | None, duration: float, engine: str) -> dict:
    """paper example 1 with n agents (n = 2: the paper's), or quadrotor-example-1 (n None), on ``engine``."""
    if n is None:
        return load_scenario("quadrotor-example-1", **{"duration": duration, "plant.engine": engine})
    return scenario(n, duration).replace(**{"plant.engine": engine})


def bench_engines(duration: float, repeat: int, tmp: Path) -> list:
    """Per case, PyBullet and MuJoCo in pairs, back to back: the whole run in-process (wall s) and the plant
    alone replaying the PyBullet run's commands (µs/step); medians and the MuJoCo / PyBullet ratios."""
    med = statistics.median
    rows = []
    for case, n in ENGINE_CASES:
        scns = {e: engine_scenario(n, duration, e) for e in ("pybullet", "mujoco")}
        _, F = record_run(scns["pybullet"])
        where = {e: tmp / f"engines-{n}-{e}" for e in scns}  # a folder per scenario: one holds the runs of one
        for d in where.values():
            d.mkdir(exist_ok=True)
        full = [(bench_full(scns["pybullet"], where["pybullet"], "inprocess"),
                 bench_full(scns["mujoco"], where["mujoco"], "inprocess")) for _ in range(repeat)]
        plant = [(bench_plant_replay(scns["pybullet"], F), bench_plant_replay(scns["mujoco"], F))
                 for _ in range(repeat)]
        # MuJoCo's numpy reference (its forces in numpy, mj_step from Python), on the first REFERENCE_STEPS commands
        reference = bench_plant_replay(scns["mujoco"], F[:REFERENCE_STEPS], compiled=False)
        r = {"case": case, "steps": len(F),
             "full_pybullet_s": med([a for a, _ in full]), "full_mujoco_s": med([b for _, b in full]),
             "full_ratio": med([b / a for a, b in full]),
             "plant_pybullet_us": med([a for a, _ in plant]), "plant_mujoco_us": med([b for _, b in plant]),
             "plant_ratio": med([b / a for a, b in plant]), "plant_mujoco_reference_us": reference,
             "reference_ratio": reference / med([a for a, _ in plant])}
        rows.append(r)
        print(f"{case}: in-process run {r['full_pybullet_s']:.2f} s (PyBullet), {r['full_mujoco_s']:.2f} s (MuJoCo)",
              flush=True)
    return rows


def print_engines(rows: list) -> None:
    if not rows:
        return
    print("\n| case | run, PyBullet [s] | run, MuJoCo [s] | MuJoCo / PyBullet | plant µs/step, PyBullet | "
          "plant µs/step, MuJoCo | MuJoCo / PyBullet | MuJoCo's numpy reference µs/step | / PyBullet |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['case']} | {r['full_pybullet_s']:.2f} | {r['full_mujoco_s']:.2f} | {r['full_ratio']:.2f} | "
              f"{r['plant_pybullet_us']:.1f} | {r['plant_mujoco_us']:.1f} | {r['plant_ratio']:.2f} | "
              f"{r['plant_mujoco_reference_us']:.1f} | {r['reference_ratio']:.1f} |")


def engines_main(args) -> int:
    """``--only-engines``: the two engines side by side, alone."""
    with tempfile.TemporaryDirectory() as tmpd:
        rows = bench_engines(args.duration, args.repeat, Path(tmpd))
    print_engines(rows)
    if args.json:
        Path(args.json).write_text(json.dumps({"engines": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
