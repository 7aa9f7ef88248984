"""The PyBullet plant: no hidden damping, drag and springs as in eqs. (7), (8)."""
import numpy as np
import pytest

from plant.world import PlantConfig, PointMassPlant


def make(n=1, drag=0.0, gravity=9.81, payload_mass=1.5, F_d=(0, 0, 0), h=1e-3, substeps=1, k=2.5e4):
    attach = np.array([[0.0, 0.15 * (1 - 2 * (i % 2)), 0.0] for i in range(n)])
    return PointMassPlant(PlantConfig(
        agent_mass=np.full(n, 0.75), attach=attach, drag=np.full((n, 3), drag), payload_mass=payload_mass,
        disturbance=np.array(F_d, dtype=float), payload_position=np.array([0.0, 0.0, 1.0]), stiffness=k,
        gravity=gravity, dt=h, substeps=substeps))


def test_pybullet_damping_is_zero():
    plant = make(n=2)
    for info in plant.dynamics_info():
        assert info[0] > 0  # mass
    # Behaviour, not only the setting: with no forces at all, velocity must not decay.
    plant = make(n=1, gravity=0.0)
    pb = plant._pb
    for b in plant.bodies:
        pb.resetBaseVelocity(b, [3.0, -2.0, 1.0], [0.5, 0.0, 0.0])
    plant._read()
    for _ in range(2000):
        plant.advance(np.zeros((1, 3)))  # agent and payload move together: springs stay unloaded
    for b in plant.bodies:
        lin, ang = pb.getBaseVelocity(b)
        np.testing.assert_allclose(lin, [3.0, -2.0, 1.0], rtol=0, atol=1e-12)
        np.testing.assert_allclose(ang, [0.5, 0.0, 0.0], rtol=0, atol=1e-12)
    plant.close()


def test_gravity_and_held_force_match_eq8():
    # One agent, payload far heavier is irrelevant here: check the agent's first step by hand.
    plant = make(n=1)
    F = np.array([[1.5, -3.0, 0.75 * 9.81 + 2.0]])
    plant.advance(F)
    # Semi-implicit Euler: v1 = h (F - m g e3) / m (springs unloaded at t = 0, no drag)
    expect = 1e-3 * np.array([1.5, -3.0, 2.0]) / 0.75
    np.testing.assert_allclose(plant.vel[0], expect, rtol=1e-12, atol=1e-15)
    plant.close()


def test_quadratic_drag_decay():
    # m v' = -C |v| v  ->  v(t) = v0 / (1 + C v0 t / m), in zero gravity, one agent, soft spring.
    plant = make(n=1, drag=0.2061, gravity=0.0, k=1e-9, h=1e-4)
    pb = plant._pb
    pb.resetBaseVelocity(plant.agents[0], [5.0, 0.0, 0.0], [0, 0, 0])
    plant._read()
    for _ in range(10000):
        plant.advance(np.zeros((1, 3)))
    v_exact = 5.0 / (1 + 0.2061 * 5.0 * 1.0 / 0.75)
    assert plant.vel[0, 0] == pytest.approx(v_exact, rel=1e-3)
    plant.close()


def test_contact_forces_equal_and_opposite():
    # Zero gravity, no drag: total momentum is conserved while the springs oscillate.
    plant = make(n=2, gravity=0.0)
    pb = plant._pb
    pb.resetBaseVelocity(plant.agents[0], [1.0, 0.0, 0.2], [0, 0, 0])
    plant._read()
    masses = np.array([0.75, 0.75, 1.5])
    p0 = (masses[:, None] * plant.vel).sum(axis=0)
    for _ in range(500):
        plant.advance(np.zeros((2, 3)))
    p1 = (masses[:, None] * plant.vel).sum(axis=0)
    np.testing.assert_allclose(p1, p0, atol=1e-12)
    assert np.abs(plant.contact_forces()).max() > 1.0  # the springs did work
    plant.close()


def test_measure_hides_truth():
    plant = make(n=2)
    m = plant.measure()
    assert set(m) == {"pos", "vel", "f", "payload_vel"}
    plant.close()


def test_pybullet_velocity_clamp_is_lifted():
    """PyBullet clamps each velocity coordinate at 100 by default: an unmodelled limit."""
    plant = make(n=1, gravity=0.0, k=1e-9)
    pb = plant._pb
    pb.resetBaseVelocity(plant.agents[0], [150.0, -120.0, 0.0], [0.0, 0.0, 130.0])
    plant._read()
    plant.advance(np.zeros((1, 3)))
    lin, ang = pb.getBaseVelocity(plant.agents[0])
    np.testing.assert_allclose(lin, [150.0, -120.0, 0.0], rtol=1e-9)
    np.testing.assert_allclose(ang, [0.0, 0.0, 130.0], rtol=1e-9)
    plant.close()
