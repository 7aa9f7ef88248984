"""The PyBullet world: N force-actuated agents, a rigid payload, contact springs, drag.

This is the *plant* of the co-simulation. It owns the true parameters (payload
mass, disturbance, drag coefficients, contact stiffness) and never shows them
to the controller: :meth:`PointMassPlant.measure` returns only what sensors
would measure (agent positions and velocities, contact forces, payload
velocity). Truth is available separately through :meth:`PointMassPlant.truth`
for logging and scoring.

Dynamics (paper, eqs. 3, 4, 7, 8), all in the inertial frame, z up:

    z_i = x_i - (x_c + r_i)                      deflection
    f_i = grad P_i(z_i)                          force of agent i on the payload
    m_i x_i'' = F_i - f_i - m_i g e3 - C_i |x_i'| x_i'
    M_c x_c'' = sum_i f_i - M_c g e3 - F_d

Gravity is PyBullet's; the spring, drag, disturbance and command forces are
applied as external forces at the centres of mass, recomputed at every
physics substep from the state at its start (the command is held over the
communication step). PyBullet's default linear and angular damping (0.04) is
set to zero: left in, it would be an unmodelled drag.

In ``dimension = 2`` the world is the horizontal plane: no gravity, and every
z force is zero, so bodies that start in the plane stay in it.

Must not: know anything about the controller or the FMU.
"""
from __future__ import annotations

from dataclasses import dataclass

import functools
import os

import numpy as np


def _import_pybullet():
    """Import PyBullet without its build banner, which it writes to stderr from C."""
    try:
        saved = os.dup(2)
    except OSError:
        import pybullet

        return pybullet
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
            import pybullet
    finally:
        os.dup2(saved, 2)
        os.close(saved)
    return pybullet


pybullet = _import_pybullet()

# PyBullet clamps every velocity coordinate of a body at 100 (m/s, rad/s) unless told
# otherwise: an unmodelled limit, like its default damping. Lifted far out of reach; the
# watchdog's max_speed is the bound a run is held to.
MAX_VELOCITY = 1e6

from .contact import contact_force, deflection_for_force


@dataclass
class PlantConfig:
    agent_mass: np.ndarray  # (N,) kg
    attach: np.ndarray  # (N, 3) r_i, m, in the payload frame (the payload does not rotate)
    drag: np.ndarray  # (N, 3) true diagonal C_i, kg/m
    payload_mass: float  # M_c, kg
    disturbance: np.ndarray  # (3,) F_d, N; acts as -F_d on the payload (eq. 7)
    payload_position: np.ndarray  # (3,) x_c(0), m
    contact_model: str = "linear"
    stiffness: float = 2.5e4
    gravity: float = 9.81
    dimension: int = 3
    dt: float = 1e-3  # communication step h, s
    substeps: int = 1
    preload: bool = False  # start with springs deflected to carry the payload's weight


class PyBulletWorld:
    """What every plant shares: its private PyBullet client (``self.client``, ``self._pb``),
    its bodies (``self.bodies``, ``self.payload``), their lifecycle, and the sensor view.

    A plant provides ``n``, ``pos`` and ``vel`` (rows: agents, then the payload),
    ``contact_forces()``, ``deflections()`` and ``advance(F)``.
    """

    def close(self) -> None:
        if self.client is not None:
            pybullet.disconnect(self.client)
            self.client = None

    def __del__(self):  # pragma: no cover - best effort
        try:
            self.close()
        except Exception:
            pass

    def set_payload_mass(self, mass: float) -> None:
        """Change the true payload mass (picking up or dropping part of the load)."""
        self._pb.changeDynamics(self.payload, -1, mass=float(mass))

    def dynamics_info(self) -> list[tuple]:
        return [self._pb.getDynamicsInfo(b, -1) for b in self.bodies]

    def measure(self) -> dict[str, np.ndarray]:
        """What the sensors see at the current time (copies)."""
        return {
            "pos": self.pos[:self.n].copy(),
            "vel": self.vel[:self.n].copy(),
            "f": self.contact_forces().copy(),
            "payload_vel": self.vel[self.n].copy(),
        }

    def truth(self) -> dict[str, np.ndarray]:
        return {
            "payload_pos": self.pos[self.n].copy(),
            "z": self.deflections().copy(),
        }


class PointMassPlant(PyBulletWorld):
    """Point agents and a translating payload in a private PyBullet DIRECT client."""

    def __init__(self, cfg: PlantConfig):
        self.cfg = cfg
        self.n = len(cfg.agent_mass)
        self.m = np.asarray(cfg.agent_mass, dtype=float)
        self.r = np.asarray(cfg.attach, dtype=float).reshape(self.n, 3)
        self.C = np.asarray(cfg.drag, dtype=float).reshape(self.n, 3)
        self.F_d = np.asarray(cfg.disturbance, dtype=float).reshape(3)
        self.planar = cfg.dimension == 2
        self._mask = np.array([1.0, 1.0, 0.0]) if self.planar else np.ones(3)
        g = 0.0 if self.planar else cfg.gravity
        self.client = pybullet.connect(pybullet.DIRECT)
        pb = self._pb = _Client(self.client)
        pb.resetSimulation()
        pb.setGravity(0.0, 0.0, -g)
        pb.setTimeStep(cfg.dt / cfg.substeps)
        pb.setPhysicsEngineParameter(numSubSteps=0, deterministicOverlappingPairs=1)
        x_c0 = np.asarray(cfg.payload_position, dtype=float).reshape(3)
        x0 = x_c0 + self.r
        if cfg.preload and not self.planar:
            # Springs loaded to share the weight: f_i = M_c g e3 / N.
            share = np.array([0.0, 0.0, cfg.payload_mass * cfg.gravity / self.n])
            x0 = x0 + deflection_for_force(cfg.contact_model, cfg.stiffness, share)[None, :]
        self.payload = self._body(cfg.payload_mass, x_c0)
        self.agents = [self._body(float(self.m[i]), x0[i]) for i in range(self.n)]
        self.bodies = [*self.agents, self.payload]
        self.wind = np.zeros(3)  # air velocity, m/s: drag acts on the velocity relative to it
        self.pos = np.zeros((self.n + 1, 3))  # rows: agents, then payload
        self.vel = np.zeros((self.n + 1, 3))
        self._read()

    def _body(self, mass: float, position: np.ndarray) -> int:
        pb = self._pb
        body = pb.createMultiBody(baseMass=mass, baseCollisionShapeIndex=-1,
                                  baseVisualShapeIndex=-1, basePosition=list(map(float, position)))
        pb.changeDynamics(body, -1, linearDamping=0.0, angularDamping=0.0, maxJointVelocity=MAX_VELOCITY)
        return body

    # ---------------------------------------------------------------- state
    def _read(self) -> None:
        """Read every body's state, then the deflections and contact forces it implies (once per state)."""
        bodies = self.bodies
        get_pos, get_vel = self._pb.getBasePositionAndOrientation, self._pb.getBaseVelocity
        self.pos[:] = [get_pos(b)[0] for b in bodies]
        self.vel[:] = [get_vel(b)[0] for b in bodies]
        z = self.pos[:self.n] - (self.pos[self.n] + self.r)
        if self.planar:
            z *= self._mask
        self._z = z
        self._f = contact_force(self.cfg.contact_model, self.cfg.stiffness, z)

    def deflections(self) -> np.ndarray:
        """z_i = x_i - (x_c + r_i), (N, 3) (eq. 3), at the current state. Read-only."""
        return self._z

    def contact_forces(self) -> np.ndarray:
        """f_i = grad P(z_i), (N, 3): force of agent i on the payload (eq. 4), at the current state. Read-only."""
        return self._f

    # ---------------------------------------------------------------- step
    def advance(self, F: np.ndarray) -> None:
        """Hold the commands F (N, 3) over one communication step."""
        pb = self._pb
        n = self.n
        F = np.asarray(F, dtype=float).reshape(n, 3)
        if self.planar:
            F = F * self._mask
        apply, step = pb.applyExternalForce, pb.stepSimulation
        wf = pybullet.WORLD_FRAME
        for _ in range(self.cfg.substeps):
            f = self._f
            v = self.vel[:n] - self.wind  # air-relative velocity
            if self.planar:
                v *= self._mask
            drag = self.C * np.sqrt(np.add.reduce(v * v, axis=1, keepdims=True)) * v  # C_i |v| v
            agent_force = (F - f - drag).tolist()  # eq. (8) less gravity, which PyBullet applies
            payload_force = f.sum(axis=0) - self.F_d  # eq. (7) less gravity
            if self.planar:
                payload_force *= self._mask
            at = self.pos.tolist()
            for i, b in enumerate(self.agents):
                apply(b, -1, agent_force[i], at[i], wf)
            apply(self.payload, -1, payload_force.tolist(), at[n], wf)
            step()
            self._read()


class _Client:
    """Bind a PyBullet client id to every call, so that worlds never share state."""

    def __init__(self, client: int):
        self._client = client

    def __getattr__(self, name):
        call = functools.partial(getattr(pybullet, name), physicsClientId=self._client)  # C-level, no Python frame
        setattr(self, name, call)
        return call
