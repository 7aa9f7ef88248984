"""The plant on either engine: the same laws checked on PyBullet and on MuJoCo, and the two engines against each
other (docs/model.md, "Two engines": both semi-implicit Euler, so they differ by rounding only)."""
import numpy as np
import pytest

pytest.importorskip("mujoco")

from coopcl.orchestrator.compare import compare_logs  # noqa: E402
from coopcl.orchestrator.master import make_plant, run_scenario  # noqa: E402
from coopcl.orchestrator.scenario import ScenarioError, load_scenario  # noqa: E402
from coopcl.plant.flight import QuadrotorParams, euler_zyx  # noqa: E402
from coopcl.plant.quadrotor import QuadrotorPlantConfig  # noqa: E402
from coopcl.plant.vehicles import vehicle_class  # noqa: E402
from coopcl.plant.world import PlantConfig  # noqa: E402

ENGINES = ["pybullet", "mujoco"]
G = 9.81


def point(engine, n=1, drag=0.0, gravity=G, payload_mass=1.5, h=1e-3, k=2.5e4):
    attach = np.array([[0.0, 0.15 * (1 - 2 * (i % 2)), 0.0] for i in range(n)])
    return vehicle_class("point", engine)(PlantConfig(
        agent_mass=np.full(n, 0.75), attach=attach, drag=np.full((n, 3), drag), payload_mass=payload_mass,
        disturbance=np.zeros(3), payload_position=np.array([0.0, 0.0, 1.0]), stiffness=k, gravity=gravity, dt=h,
        ground=False))


def quad(engine, n=1, quad=None, k=1e-9, payload_mass=1.0, F_d=(0.0, 0.0, -9.81), rotation="locked"):
    attach = np.array([[0.0, 0.15 * (1 - 2 * (i % 2)), 0.0] for i in range(n)])
    return vehicle_class("quadrotor", engine)(QuadrotorPlantConfig(
        agent_mass=np.full(n, 0.75), attach=attach, drag=np.zeros((n, 3)), payload_mass=payload_mass,
        disturbance=np.array(F_d), payload_position=np.array([0.0, 0.0, 1.0]), stiffness=k, gravity=G, dt=1e-3,
        quad=quad or QuadrotorParams(), payload_rotation=rotation, ground=False))


def set_velocity(plant, body, v):
    """Give one body (0-based: agents, then the payload) a linear velocity, m/s, on either engine."""
    plant.reset_body(body, velocity=list(v))


@pytest.mark.parametrize("engine", ENGINES)
def test_the_configuration_names_the_engine_that_steps_the_bodies(engine):
    plant = point(engine)
    assert plant.engine == engine and plant.vehicle == "point"
    plant.close()
    plant = make_plant(load_scenario("quadrotor-example-1", **{"plant.engine": engine}))
    assert plant.engine == engine and plant.vehicle == "quadrotor"
    plant.close()


def test_the_mujoco_model_has_no_damping_contact_or_constraint_and_steps_by_the_scenario_s_step():
    import mujoco

    plant = point("mujoco", n=2, h=2e-3)
    m = plant.core.model
    assert m.opt.timestep == 2e-3 and m.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    assert m.ngeom == 0 and m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
    assert not m.dof_damping.any() and not m.dof_armature.any() and not m.dof_frictionloss.any()
    assert [i[0] for i in plant.dynamics_info()] == [0.75, 0.75, 1.5]
    assert all(i[2] == 0.0 for i in plant.dynamics_info())
    plant.close()


@pytest.mark.parametrize("engine", ENGINES)
def test_gravity_and_held_force_match_eq8(engine):
    plant = point(engine)
    plant.advance(np.array([[1.5, -3.0, 0.75 * G + 2.0]]))
    # Semi-implicit Euler: v1 = h (F - m g e3) / m (springs unloaded at t = 0, no drag)
    np.testing.assert_allclose(plant.vel[0], 1e-3 * np.array([1.5, -3.0, 2.0]) / 0.75, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(plant.pos[0], [0.0, 0.15, 1.0] + 1e-3 * plant.vel[0], rtol=0, atol=1e-15)
    plant.close()


@pytest.mark.parametrize("engine", ENGINES)
def test_a_coasting_body_keeps_its_velocity(engine):
    """No damping of the engine's own: agent and payload moving together keep their velocity exactly."""
    plant = point(engine, gravity=0.0)
    for b in range(2):
        set_velocity(plant, b, [3.0, -2.0, 1.0])
    for _ in range(2000):
        plant.advance(np.zeros((1, 3)))
    np.testing.assert_allclose(plant.vel, [[3.0, -2.0, 1.0]] * 2, rtol=0, atol=1e-12)
    plant.close()


@pytest.mark.parametrize("engine", ENGINES)
def test_quadratic_drag_decay(engine):
    # m v' = -C |v| v  ->  v(t) = v0 / (1 + C v0 t / m), in zero gravity, one agent, soft spring.
    plant = point(engine, drag=0.2061, gravity=0.0, k=1e-9, h=1e-3)
    set_velocity(plant, 0, [5.0, 0.0, 0.0])
    for _ in range(1000):
        plant.advance(np.zeros((1, 3)))
    assert plant.vel[0, 0] == pytest.approx(5.0 / (1 + 0.2061 * 5.0 * 1.0 / 0.75), rel=1e-3)
    plant.close()


@pytest.mark.parametrize("engine", ENGINES)
def test_contact_forces_are_equal_and_opposite(engine):
    """Zero gravity, no drag: total momentum is conserved while the springs oscillate."""
    plant = point(engine, n=2, gravity=0.0)
    set_velocity(plant, 0, [1.0, 0.0, 0.2])
    masses = np.array([0.75, 0.75, 1.5])[:, None]
    p0 = (masses * plant.vel).sum(axis=0)
    for _ in range(500):
        plant.advance(np.zeros((2, 3)))
    np.testing.assert_allclose((masses * plant.vel).sum(axis=0), p0, atol=1e-12)
    assert np.abs(plant.contact_forces()).max() > 1.0
    plant.close()


@pytest.mark.parametrize("engine", ENGINES)
def test_rotor_wrench_reaches_the_engine_as_computed(engine):
    """One substep, tilted command: dv = h (T b3 - m g e3)/m and dW = h J^-1 M with the rotors' own T, M."""
    q = QuadrotorParams(motor_time_constant=0.0)
    plant = quad(engine, quad=q)
    plant.advance(np.array([[1.0, -0.5, 0.75 * G + 0.3]]))
    T, M = plant.fc.wrench(plant.omega)
    np.testing.assert_allclose(plant.vel[0], 1e-3 * (T[0] * np.array([0, 0, 1.0]) - [0, 0, 0.75 * G]) / 0.75,
                               rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(plant.W[0], 1e-3 * M[0] / np.array(q.inertia), rtol=1e-6, atol=1e-12)
    assert np.linalg.norm(M[0]) > 0.1
    plant.close()


@pytest.mark.parametrize("engine", ENGINES)
def test_hover_holds_and_extras_have_their_columns(engine):
    plant = quad(engine, n=2)
    for _ in range(500):
        plant.advance(np.array([[0.0, 0.0, 0.75 * G]] * 2))
    np.testing.assert_allclose(plant.vel[:2], 0.0, atol=1e-9)
    ex = plant.extras()
    assert len(ex) == len(plant.truth_signals()) - 3 - 3 * 2 == 2 * 9 + 3
    np.testing.assert_array_equal(plant.truth_values()[3 + 3 * 2:], ex)
    np.testing.assert_allclose(ex[3:7], np.sqrt(0.75 * G / (4 * QuadrotorParams().k_f)), rtol=1e-9)
    assert ex[7] == pytest.approx(0.75 * G, rel=1e-9) and ex[8] == 0.0
    plant.close()


@pytest.mark.parametrize("engine", ENGINES)
def test_a_free_payload_turns_under_an_offset_force_and_a_locked_one_does_not(engine):
    for rotation in ("locked", "free"):
        plant = quad(engine, k=2.5e4, payload_mass=1.5, rotation=rotation)
        for _ in range(200):
            plant.advance(np.array([[0.0, 0.0, 0.75 * G + 2.0]]))  # pulls up at r_1 = [0, 0.15, 0]: torque about x
        roll = euler_zyx(plant.R)[1, 0]
        assert roll == 0.0 if rotation == "locked" else roll > 1e-3
        plant.close()


# Short runs of scenarios that exercise every law and event, on both engines, compared. The tolerance is the
# rounding of two implementations of one difference equation (docs/model.md, "Two engines"), not a discretisation
# error: 1e-9 of each signal's range.
SHORT = {"paper-example-1": 0.3, "quadrotor-example-1": 0.2, "tethered-payload": 0.3, "quartic-contact": 0.2,
         "planar-3-agents": 0.2, "wind-gust": 0.2, "payload-pickup": 0.2}


EVENTS = {"payload-pickup": {"payload_change.time": 0.1}, "wind-gust": {"wind.start": 0.05, "wind.duration": 0.1}}


def _short(name, duration, **over):
    return load_scenario(name, **{"duration": duration, "controller.mode": "inprocess", **EVENTS.get(name, {}), **over})


@pytest.mark.parametrize("name", sorted(SHORT))
def test_a_short_run_agrees_across_engines(name, tmp_path):
    for engine in ENGINES:
        res = run_scenario(_short(name, SHORT[name], **{"plant.engine": engine}), tmp_path / engine,
                           log_every_step=True)
        assert res.status == "completed", res.message
    c = compare_logs(tmp_path / "pybullet" / "log.csv", tmp_path / "mujoco" / "log.csv", rtol=1e-9, atol=1e-12)
    assert c.ok, c.report()


def test_rk4_is_a_different_discretisation_whose_difference_shrinks_with_the_step(tmp_path):
    """MuJoCo's RK4 integrates each held force exactly over the step (x += h v + h^2 a / 2, against semi-implicit
    Euler's h v + h^2 a): the payload's path differs from Euler's by O(h)."""
    diffs = []
    for h in (1e-3, 5e-4):
        logs = []
        for integrator in ("euler", "rk4"):
            scn = load_scenario("paper-example-1", **{"duration": 0.3, "step": h, "controller.mode": "inprocess",
                                                      "plant.engine": "mujoco", "plant.integrator": integrator})
            assert run_scenario(scn, tmp_path / f"{integrator}{h}").status == "completed"
            logs.append(tmp_path / f"{integrator}{h}" / "log.csv")
        c = compare_logs(*logs, rtol=0.0, atol=0.0, signals="payload.vel.*")
        diffs.append(max(d.max_abs for d in c.deviations if d.signal != "time"))
    assert diffs[0] > 1e-6  # a real difference, not rounding
    assert 1.6 < diffs[0] / diffs[1] < 2.5  # first order in h


def test_rk4_on_pybullet_and_an_unknown_engine_are_refused():
    with pytest.raises(ScenarioError, match="plant.integrator: 'rk4' needs plant.engine"):
        load_scenario("paper-example-1", **{"plant.integrator": "rk4"})
    with pytest.raises(ScenarioError, match="plant.engine"):
        load_scenario("paper-example-1", **{"plant.engine": "ode"})


def test_a_study_over_plants_tabulates_each_run_against_pybullet(tmp_path):
    """engines.csv's rows: the MuJoCo Euler run at rounding from PyBullet's, the RK4 run a real difference."""
    from coopcl.orchestrator.engines import engine_rows, write_engine_table
    from coopcl.orchestrator.sweep import load_study

    (tmp_path / "s.toml").write_text('base = "paper-example-1"\n[set]\nduration = 0.2\n"controller.mode" = '
                                     '"inprocess"\n[grid]\nplant = [{engine = "pybullet"}, {engine = "mujoco"}, '
                                     '{engine = "mujoco", integrator = "rk4"}]\n')
    study = load_study(tmp_path / "s.toml")
    out = tmp_path / "out"
    for spec in study.runs:
        assert run_scenario(spec.scenario, out / "runs" / spec.name).status == "completed"
    rows = engine_rows(study, out)
    assert [r["plant"] for r in rows] == ["mujoco/euler", "mujoco/rk4"]
    assert all(r["reference"] == study.runs[0].name for r in rows)
    euler, rk4 = rows
    assert euler["max_relative"] <= 1e-9 and rk4["max_relative"] > 1e-6 and rk4["payload_pos"] > 0
    text = write_engine_table(study, out).read_text().splitlines()
    assert text[0].startswith("run,plant,step,reference,payload_pos") and len(text) == 3


@pytest.mark.parametrize("engine", ENGINES)
def test_the_ground_holds_a_falling_body_by_the_same_law_on_either_engine(engine):
    """A payload dropped onto the floor settles g / omega^2 below it (the critically damped penalty of
    coopcl.plant.reference.ground_forces), and both engines count the same contacts."""
    cfg = PlantConfig(agent_mass=np.full(1, 0.75), attach=np.zeros((1, 3)), drag=np.zeros((1, 3)), payload_mass=1.5,
                      disturbance=np.zeros(3), payload_position=np.array([0.0, 0.0, 0.05]), stiffness=2.5e4,
                      gravity=G, dt=1e-3)
    plant = vehicle_class("point", engine)(cfg)
    for _ in range(1500):
        plant.advance(np.zeros((1, 3)))
    omega = min(100.0, 0.2 / 1e-3)
    assert plant.pos[1, 2] == pytest.approx(-G / omega ** 2, abs=2e-3)
    assert plant.lowest_altitude() < 0.0 and plant.ground_contacts() > 0
    plant.close()


def test_the_ground_is_the_same_on_both_engines_to_rounding():
    cfg = dict(agent_mass=np.full(1, 0.75), attach=np.zeros((1, 3)), drag=np.zeros((1, 3)), payload_mass=1.5,
               disturbance=np.zeros(3), payload_position=np.array([0.0, 0.0, 0.05]), stiffness=2.5e4, gravity=G,
               dt=1e-3)
    plants = [vehicle_class("point", e)(PlantConfig(**cfg)) for e in ENGINES]
    for _ in range(600):
        for p in plants:
            p.advance(np.zeros((1, 3)))
    np.testing.assert_allclose(plants[0].pos, plants[1].pos, rtol=0, atol=1e-9)
    assert plants[0].ground_contacts() == plants[1].ground_contacts()
    for p in plants:
        p.close()


# ---------------------------------------------------------------- MuJoCo's C core against its numpy reference
# plantcore.c on MuJoCo's C API (coopcl.plant.mujoco_world.MuJoCoCCore, stepped by the C loop) and MuJoCoCore (the
# numpy reference's arithmetic, mujoco.mj_step from Python, the Python loop): the same bits. Each case is a short
# log of a scenario that exercises one part: point agents, quadrotors, a turning payload, the quartic law, the
# tether, the plane, MuJoCo's RK4, a mass change (the C core's model reloaded), a gust.
C_VS_NUMPY = {"point": ("paper-example-1", {}), "quadrotor": ("quadrotor-example-1", {}),
              "free-payload": ("quadrotor-example-1", {"payload.rotation": "free"}),
              "quartic": ("quartic-contact", {}), "tether": ("tethered-payload", {}), "planar": ("planar-3-agents", {}),
              "rk4": ("paper-example-1", {"plant.integrator": "rk4"}),
              "mass-change": ("payload-pickup", {"payload_change.time": 0.05}),
              "gust": ("wind-gust", {"wind.start": 0.02, "wind.duration": 0.05})}


def _mujoco_numpy_path(monkeypatch) -> None:
    from coopcl.plant import core

    monkeypatch.setattr(core, "mujoco_path", lambda contact: (False, "test"))


@pytest.mark.parametrize("case", sorted(C_VS_NUMPY))
def test_the_mujoco_c_core_logs_the_same_bytes_as_its_numpy_reference(case, tmp_path, monkeypatch):
    import warnings

    name, over = C_VS_NUMPY[case]
    scn = load_scenario(name, **{"duration": 0.1, "controller.mode": "inprocess", "plant.engine": "mujoco", **over})
    warnings.simplefilter("ignore")
    c = run_scenario(scn, tmp_path / "c", log_every_step=True)
    assert c.status == "completed" and c.summary["plant"]["path"] == "C core", c.summary["plant"]
    assert c.summary["plant"]["why"].startswith("C core (") and "MuJoCo" in c.summary["plant"]["why"]
    assert c.summary["loop"]["path"] == "C", c.summary["loop"]
    _mujoco_numpy_path(monkeypatch)
    py = run_scenario(scn, tmp_path / "py", log_every_step=True)
    assert py.summary["plant"]["path"] == "numpy reference" and py.summary["plant"]["why"] == "test"
    assert py.summary["loop"]["path"] == "python"
    assert (tmp_path / "c" / "log.csv").read_bytes() == (tmp_path / "py" / "log.csv").read_bytes()
    for key in ("lowest_altitude", "ground_contacts"):
        assert c.summary["plant"][key] == py.summary["plant"][key]


def test_the_mujoco_c_core_and_its_reference_agree_on_the_ground_resets_and_masses():
    """What the short logs leave out, plant by plant: the ground's contacts, a quadrotor and a turning payload put
    at an orientation and an angular velocity (the quaternion and angular-velocity conversions), a mass change."""
    from coopcl.plant.mujoco_world import MuJoCoCCore, MuJoCoCore

    ground = dict(agent_mass=np.full(1, 0.75), attach=np.zeros((1, 3)), drag=np.zeros((1, 3)), payload_mass=1.5,
                  disturbance=np.zeros(3), payload_position=np.array([0.0, 0.0, 0.05]), stiffness=2.5e4, gravity=G,
                  dt=1e-3)
    cls = vehicle_class("point", "mujoco")
    plants = [cls(PlantConfig(**ground), path=p) for p in ("c", "reference")]
    qcfg = lambda: QuadrotorPlantConfig(  # noqa: E731
        agent_mass=np.full(2, 0.75), attach=np.array([[0.0, 0.15, 0.0], [0.0, -0.15, 0.0]]), drag=np.full((2, 3), 0.1),
        payload_mass=1.0, disturbance=np.array([0.5, 0.0, 0.0]), payload_position=np.array([0.0, 0.0, 1.0]),
        stiffness=2.5e4, gravity=G, dt=1e-3, substeps=2, quad=QuadrotorParams(), payload_rotation="free")
    qcls = vehicle_class("quadrotor", "mujoco")
    quads = [qcls(qcfg(), path=p) for p in ("c", "reference")]
    assert [type(p.core) for p in plants + quads] == [MuJoCoCCore, MuJoCoCore] * 2
    q = np.array([0.1, -0.2, 0.05, 1.0]) / np.linalg.norm([0.1, -0.2, 0.05, 1.0])
    for p in quads:
        p.reset_body(0, orientation=q, angular_velocity=[0.3, -0.1, 0.2])
        p.reset_body(2, orientation=q[[1, 0, 2, 3]], angular_velocity=[-0.2, 0.4, 0.1], velocity=[0.1, 0.0, 0.0])
    for k in range(300):
        if k == 150:
            for p in plants + quads:
                p.set_payload_mass(2.0)
        for p in plants:
            p.advance(np.zeros((1, 3)))
        for p in quads:
            p.advance(np.array([[0.2, 0.0, 0.75 * G + 1.0], [0.2, 0.1, 0.75 * G + 1.0]]))
    for a, b in (plants, quads):
        np.testing.assert_array_equal(a.body_state(), b.body_state())
        np.testing.assert_array_equal(a.truth_values(), b.truth_values())
        assert a.ground_contacts() == b.ground_contacts() and a.lowest_altitude() == b.lowest_altitude()
        assert a.dynamics_info() == b.dynamics_info()
    assert plants[0].ground_contacts() > 0 and plants[0].dynamics_info()[1][0] == 2.0
    assert abs(euler_zyx(quads[0].R)[2, 0]) > 1e-3  # the payload turned
    for p in plants + quads:
        p.close()


def test_the_plant_core_runs_without_the_engine_it_does_not_use(tmp_path):
    """The one library serves both engines and binds each one's functions only when its plant starts: a MuJoCo plant
    runs on the C core in a process that cannot import pybullet (a wheels-only install), and a PyBullet one in a
    process that cannot import mujoco."""
    import subprocess
    import sys

    code = ("import sys; sys.modules[{blocked!r}] = None\n"
            "from coopcl.orchestrator.master import make_plant\n"
            "from coopcl.orchestrator.scenario import load_scenario\n"
            "p = make_plant(load_scenario('paper-example-1', **{{'plant.engine': {engine!r}}}))\n"
            "p.advance([[0.0, 0.0, 8.0]] * 2); print(p.path, '|', p.path_reason)")
    for blocked, engine, api in (("pybullet", "mujoco", "MuJoCo"), ("mujoco", "pybullet", "Bullet")):
        out = subprocess.run([sys.executable, "-c", code.format(blocked=blocked, engine=engine)], capture_output=True,
                             text=True, timeout=120)
        assert out.returncode == 0, out.stderr
        path, why = out.stdout.strip().split(" | ")
        assert path == "C core" and api in why, out.stdout
