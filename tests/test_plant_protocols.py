"""The plant's parts behind their protocols: signals by name with units, the vehicle registry, the
contact keys of a scenario."""
import importlib.util

import numpy as np
import pytest

from coopcl.controller_fmu.parameters import signal_table
from coopcl.orchestrator.connections import Signal, wire
from coopcl.orchestrator.master import log_columns, make_plant
from coopcl.orchestrator.scenario import ScenarioError, load_scenario, resolve
from coopcl.plant.vehicles import VEHICLES, register_vehicle, vehicle_class
from coopcl.plant.world import PointMassPlant

SCENARIOS = {"point": "paper-example-1", "quadrotor": "quadrotor-example-1"}
# Every engine whose package is installed: the same protocol on each.
ENGINES = ["pybullet"] + (["mujoco"] if importlib.util.find_spec("mujoco") else [])


@pytest.fixture(params=[(v, e) for v in SCENARIOS for e in ENGINES], ids=lambda p: "-".join(p))
def plant(request):
    vehicle, engine = request.param
    p = make_plant(load_scenario(SCENARIOS[vehicle], **{"plant.engine": engine}))
    assert p.engine == engine
    p.advance(np.array([[1.0, 2.0, 0.75 * 9.81 + 1.0], [-1.0, 0.5, 0.75 * 9.81 - 1.0]]))
    yield p
    p.close()


def test_the_plant_connects_to_the_controller_by_name_and_unit(plant):
    """Every controller input is fed by the reference (v^d, v^d') or a plant sensor of the same name and unit;
    only the quadrotors feed F_applied; every actuator is driven by the controller output of its name."""
    rows = signal_table(plant.n)
    ins = [Signal(name, unit, kind) for name, cz, kind, unit, _ in rows if cz == "input"]
    outs = [Signal(name, unit, kind) for name, cz, kind, unit, _ in rows if cz == "output"]
    reference = [Signal(f"v_d.{c}", "m/s") for c in "xyz"] + [Signal(f"v_d_dot.{c}", "m/s2") for c in "xyz"]
    sensors = [Signal(name, unit) for name, unit in plant.sensor_signals()]
    actuators = [Signal(name, unit) for name, unit in plant.actuator_signals()]
    unconnected = [] if plant.measures_applied_force else ["agent[*].F_applied.*"]
    w = wire(reference, sensors, actuators, ins, outs, unconnected=unconnected)
    assert (w.controller_from >= 0).sum() == len(ins) - (0 if plant.measures_applied_force else 3 * plant.n)
    assert [outs[j].name for j in w.actuator_from] == [f"agent[{i}].F.{c}" for i in (1, 2) for c in "xyz"]
    assert [s.name for s in sensors[-3:]] == (["agent[2].F_applied.x", "agent[2].F_applied.y", "agent[2].F_applied.z"]
                                              if plant.measures_applied_force else ["payload.vel.x", "payload.vel.y",
                                                                                    "payload.vel.z"])


def test_every_plant_is_a_plant_protocol(plant):
    from coopcl.plant.protocol import Plant

    assert isinstance(plant, Plant) and plant.engine in ENGINES
    assert plant.provenance()["path"] in ("C core", "numpy reference") and plant.provenance()["engine"] == plant.engine


def test_an_engine_that_does_not_run_the_vehicle_is_a_scenario_error():
    VEHICLES[("point", "other-engine")] = PointMassPlant
    try:
        with pytest.raises(ScenarioError, match="plant.engine: 'other-engine' does not run vehicle 'quadrotor'"):
            load_scenario("quadrotor-example-1", **{"plant.engine": "other-engine"})
        assert load_scenario("paper-example-1", **{"plant.engine": "other-engine"})["plant"]["engine"] == "other-engine"
    finally:
        del VEHICLES[("point", "other-engine")]


def test_sensor_and_truth_values_follow_their_declarations(plant):
    n = plant.n
    s = plant.sensor_values()
    assert len(s) == len(plant.sensor_signals()) == (12 if plant.measures_applied_force else 9) * n + 3
    m = plant.measure()
    head = np.concatenate([np.concatenate([m["pos"], m["vel"], m["f"]], axis=1).ravel(), m["payload_vel"]])
    np.testing.assert_array_equal(s[:9 * n + 3], head)
    if plant.measures_applied_force:
        np.testing.assert_array_equal(np.reshape(s[9 * n + 3:], (n, 3)), plant.applied_forces())
    truth = plant.truth_values()
    assert len(truth) == len(plant.truth_signals())
    np.testing.assert_array_equal(truth[:3 + 3 * n], np.concatenate([plant.pos[n], plant.deflections().ravel()]))
    assert [name for name, _ in plant.truth_signals()] == log_columns(n, plant.vehicle)[-len(truth):]
    units = dict(plant.truth_signals())
    assert units["payload.pos.x"] == units["agent[2].z.z"] == "m"


def test_the_registry_names_the_vehicles_and_a_new_one_is_one_class():
    assert vehicle_class("point") is PointMassPlant and vehicle_class("quadrotor").vehicle == "quadrotor"
    with pytest.raises(ValueError, match="unknown vehicle 'boat' \\(known: point, quadrotor"):
        vehicle_class("boat")
    with pytest.raises(ValueError, match="vehicle 'point' has no 'mujoco-x' engine \\(it has: pybullet"):
        vehicle_class("point", "mujoco-x")
    assert vehicle_class("point", "pybullet").engine == "pybullet"

    class Heavy(PointMassPlant):
        """A vehicle of its own: point agents twice as heavy as the scenario says."""

        vehicle = "heavy"

        @classmethod
        def scenario_config(cls, base, scn):
            base.agent_mass = 2.0 * base.agent_mass
            return base

    register_vehicle("heavy", Heavy)
    assert ("heavy", "pybullet") in VEHICLES
    try:
        scn = load_scenario("paper-example-1", **{"plant.vehicle": "heavy"})
        plant = make_plant(scn)
        assert type(plant) is Heavy and plant.dynamics_info()[0][0] == 1.5
        plant.close()
    finally:
        del VEHICLES[("heavy", "pybullet")]


@pytest.mark.parametrize("contact,key,reason", [
    ({"model": "linear", "stiffness": 1e4, "damping": 1.0}, "contact.damping",
     "the 'linear' contact law takes no damping (laws with one: 'tether')"),
    ({"model": "quartic", "stiffness": 1e9, "rest_length": 0.5}, "contact.rest_length", "takes no rest_length"),
    ({"model": "tether", "stiffness": 1e4}, "contact.rest_length", "required with model = 'tether'"),
    ({"model": "tether", "stiffness": 1e4, "rest_length": 0.0}, "contact.rest_length", "must be > 0"),
    ({"model": "tether", "stiffness": 1e4, "rest_length": 1.0, "damping": -2.0}, "contact.damping", "must be >= 0"),
    ({"model": "tether", "stiffness": 1e4, "rest_length": 1.0, "damping": "lots"}, "contact.damping",
     "must be a number"),
    ({"model": "rope", "stiffness": 1e4}, "contact.model", "must be one of 'linear', 'quartic', 'tether'"),
])
def test_contact_keys_are_checked_by_the_law(contact, key, reason):
    doc = {"name": "x", "payload": {"mass": 1.0}, "contact": contact,
           "agents": [{"mass": 0.75, "attach": [0.0, 0.15, 0.0], "drag": [0.2, 0.2, 0.2]}],
           "desired_velocity": {"profile": "constant"}}
    with pytest.raises(ScenarioError) as exc:
        resolve(doc, "f.toml")
    assert str(exc.value).startswith(f"f.toml: {key}: ") and reason in str(exc.value), str(exc.value)


def test_a_tether_needs_three_dimensions_and_gets_its_default_damping():
    doc = {"name": "x", "payload": {"mass": 1.0}, "contact": {"model": "tether", "stiffness": 1e4, "rest_length": 1.0},
           "agents": [{"mass": 0.75, "attach": [0.0, 0.15, 0.0], "drag": [0.2, 0.2, 0.2]}],
           "desired_velocity": {"profile": "constant"}}
    assert resolve(doc)["contact"] == {"model": "tether", "stiffness": 1e4, "rest_length": 1.0, "damping": 0.0}
    with pytest.raises(ScenarioError, match="contact.model: the 'tether' contact law needs dimension = 3"):
        resolve({**doc, "dimension": 2})
    spring = resolve({**doc, "contact": {"model": "linear", "stiffness": 1e4}})["contact"]
    assert spring["rest_length"] is None and spring["damping"] is None  # not written to a run's scenario.toml
