"""coopcl from Python: cooperative payload transport with a concurrent-learning adaptive controller.

N robots carry a payload of unknown mass under unknown drag; the controller (an FMI co-simulation
FMU, or the same law in process) estimates both while it tracks a desired velocity, and a PyBullet
plant flies them. This package is the front door for a Python session or a notebook: the same
scenarios, checks, run folders and errors as the ``coopcl`` command, as functions and objects.

    import coopcl

    scn = coopcl.load("paper-example-1", duration=5.0, **{"payload.mass": 2.0})
    run = coopcl.run(scn)                    # in memory; coopcl.run(scn, "runs/x") keeps the run folder
    run.status                               # "completed", "diverged" or "failed"
    run.log["payload.M_hat"].iloc[-1]        # the log, a DataFrame indexed by time (s)
    run.summary["payload"]["M"]["rel_error"]  # summary.json
    run.plot("figures")                      # the run's PNG figures; run.figures() returns them

- :func:`load`, :func:`run`, :class:`Run`, :func:`builtin_scenarios`: scenarios and runs; ``run(scn,
  controller=MyController(...))`` runs a Python controller of yours in the loop (docs/controllers.md).
- :class:`Simulation`: the same loop one step at a time (``reset``, ``step``, ``observation``); the
  Gymnasium and PettingZoo environments are ``coopcl.envs`` (docs/envs.md).
- :func:`sweep`, :func:`compare`, :func:`animate`: ``coopcl sweep``, ``compare`` and ``animate``.
- :class:`ScenarioError`: every user's mistake (the line ``coopcl`` prints, exit 2), with its
  kinds :class:`RunFolderError` and :class:`RunSetupError`; :class:`RunInterrupted` for Ctrl-C.
- :class:`CLController` and :class:`ControllerConfig`: the controller alone, the readable Python
  reference of the FMU's law, stepped by you: ``step_named(t, h, {name: value})`` takes and returns
  signals by name, ``step(t, h, u)`` flat vectors ordered by :func:`signal_names`.

The reference is docs/api.md; the scenario keys, their units and bounds are docs/scenario.md.
"""
from __future__ import annotations

# Every name is imported on first use (PEP 562), so that ``import coopcl`` (and the ``coopcl`` command, which
# runs under this package) loads only what it uses: numpy, fmpy and the master come with a run, pandas and
# matplotlib with reading or drawing one. tests/test_startup.py holds the command line to that.
_EXPORTS = {
    "CLController": "coopcl.controller_fmu.core", "ConfigError": "coopcl.controller_fmu.core",
    "ControllerConfig": "coopcl.controller_fmu.core", "signal_names": "coopcl.controller_fmu.core",
    "RunSetupError": "coopcl.orchestrator.master", "SaturationWarning": "coopcl.orchestrator.master",
    "RunFolderError": "coopcl.orchestrator.runfolder",
    "Scenario": "coopcl.orchestrator.scenario", "ScenarioError": "coopcl.orchestrator.scenario",
    "CLReference": "coopcl.orchestrator.pycontroller",
    "Simulation": "coopcl.orchestrator.simulation", "SimulationError": "coopcl.orchestrator.simulation",
    **{name: "coopcl.api" for name in ("Run", "RunInterrupted", "Sweep", "animate", "builtin_scenarios", "compare",
                                       "load", "run", "sweep")},
}

__all__ = ["load", "run", "Run", "builtin_scenarios", "Simulation", "SimulationError", "compare", "animate", "sweep",
           "Sweep", "CLReference", "Scenario", "ScenarioError", "RunFolderError", "RunSetupError",
           "RunInterrupted", "SaturationWarning", "CLController", "ControllerConfig", "ConfigError", "signal_names",
           "__version__"]


def __getattr__(name: str):
    if name == "__version__":  # the installed package's, as `coopcl --version` prints it
        from coopcl.orchestrator import installed_version

        value = installed_version()
    elif name in _EXPORTS:
        import importlib

        value = getattr(importlib.import_module(_EXPORTS[name]), name)
    else:
        raise AttributeError(f"module 'coopcl' has no attribute {name!r}")
    globals()[name] = value  # looked up once
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
