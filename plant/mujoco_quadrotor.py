"""Rigid quadrotors and the payload stepped by MuJoCo (``[plant] vehicle = "quadrotor"``, ``engine = "mujoco"``).

The same plant as :mod:`coopcl.plant.quadrotor`: the same bodies (mass m_i, inertia diag(J); the payload M_c,
diag(payload.inertia)), the same forces, sensors, truth and rotor bookkeeping by name. Only the
stepping of the bodies is MuJoCo's (:mod:`coopcl.plant.mujoco_world`'s cores); the per-substep
arithmetic (rotations and rates, attachment points, deflections and contact forces, the flight
controller, the rotor lag and wrench, the forces and torques on every body, the ground) is the plant
core's (plant/plantcore.c), or in the numpy form the reference's,
:meth:`coopcl.plant.reference.ReferenceCore._quadrotor_forces` and ``advance``.

Must not: know anything about the CL controller or the FMU, or import PyBullet.
"""
from __future__ import annotations

from .mujoco_world import MuJoCoWorld
from .quadrotor import QuadrotorPlant

__all__ = ["MuJoCoQuadrotorPlant"]


class MuJoCoQuadrotorPlant(MuJoCoWorld, QuadrotorPlant):
    """N rigid quadrotors with flight controllers and a payload, in a MuJoCo model of their own."""
