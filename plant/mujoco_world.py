"""The MuJoCo plant: the same bodies, forces, sensors and truth as the PyBullet plant, stepped by MuJoCo.

``[plant] engine = "mujoco"`` runs a scenario here instead of in :mod:`coopcl.plant.world`; everything the
master, the controller and the log see is the same: the vehicle's class is the PyBullet one's
(:class:`coopcl.plant.world.PointMassPlant`, :class:`coopcl.plant.quadrotor.QuadrotorPlant`: the same signals,
``scenario_config``, views and bookkeeping), with its core replaced by a MuJoCo one.

Two cores, the same bits (tests/test_engines.py), as for PyBullet:

- :class:`MuJoCoCCore`, where it runs: plantcore.c's MuJoCo engine (:mod:`coopcl.plant.core`, MuJoCo's C API
  looked up in the mujoco package's libmujoco): every law of the plant core (the contact laws of eqs. 3, 4
  from deflection and its rate, the drag of eq. 8 on the air-relative velocity, the disturbance of eq. 7,
  the quadrotors' flight controller, rotor lag and wrench, the ground's critically damped one-sided
  penalty, docs/decisions.md "The ground"), stepping its own copy of the model built here (loaded from
  its MJB bytes), so that orchestrator/cloop.c steps it as it steps a PyBullet plant;
- :class:`MuJoCoCore`, its readable form and the fallback (``COOPCL_PLANT=reference``): the numpy reference
  (:class:`coopcl.plant.reference.ReferenceCore`) with MuJoCo where PyBullet was, only the two calls that ask
  the engine (:meth:`_pull` the state, :meth:`_push` the forces and one step) MuJoCo's.

The model (MJCF, built here; docs/model.md, "The MuJoCo plant"):

- a point agent, and a payload that only translates, is a point mass on three slide joints along the
  world axes, so that ``qpos`` *is* its position and ``qvel`` its velocity; a quadrotor, and a turning
  payload (``payload.rotation = "free"``), is a free joint (qpos: position, quaternion (w, x, y, z);
  qvel: world velocity, body angular velocity), converted to PyBullet's conventions on reading (by
  :func:`_rotate`, and in C by the same operations);
- no geometry, so no contact of MuJoCo's own, and every constraint disabled;
- no joint damping, armature or friction loss (MuJoCo's defaults are zero; tested);
- ``integrator = "Euler"`` at ``timestep = step / physics_substeps``: semi-implicit Euler,
  v' = v + dt a(x, v), x' = x + dt v', the scheme PyBullet uses; with no damping it has no implicit
  part, so both engines advance the same difference equation (``[plant] integrator = "rk4"`` takes
  MuJoCo's Runge-Kutta instead, a second discretisation of the same model);
- gravity MuJoCo's (zero in ``dimension = 2``), every other force applied at the centres of mass in
  the world frame (``xfrc_applied``; a slide-joint body's on its joints, ``qfrc_applied``),
  recomputed at every physics substep from the state at its start, the commands held over the step.

Must not: know anything about the controller or the FMU, or import PyBullet.
"""
from __future__ import annotations

from typing import ClassVar, Mapping

import numpy as np

try:
    import mujoco
except ImportError as exc:  # pragma: no cover - depends on the install
    raise ImportError("the MuJoCo engine needs the mujoco package: pip install 'coopcl[mujoco]'") from exc

from . import core as _core
from .reference import ReferenceCore
from .world import PointMassPlant

__all__ = ["MuJoCoCore", "MuJoCoCCore", "MuJoCoWorld", "MuJoCoPointPlant", "INTEGRATORS", "mujoco_version"]

# [plant] integrator -> MuJoCo's: semi-implicit Euler, PyBullet's scheme (the default; see the module docstring),
# or the classical Runge-Kutta method over each physics step with the applied forces held.
INTEGRATORS = {"euler": "Euler", "rk4": "RK4"}


def mujoco_version() -> str:
    return mujoco.__version__


def _vec(a) -> str:
    return " ".join(repr(float(x)) for x in np.asarray(a, dtype=float).reshape(-1))


def _body_xml(name: str, mass: float, inertia, free: bool) -> str:
    """A body at the origin: a free joint, or (``free`` false) three slide joints along the world axes (qpos its
    position itself). The inertia of a slide body is required by MuJoCo and unused (it does not turn)."""
    joints = (f'      <freejoint name="{name}"/>\n' if free else
              "".join(f'      <joint name="{name}_{c}" type="slide" axis="{axis}"/>\n'
                      for c, axis in zip("xyz", ("1 0 0", "0 1 0", "0 0 1"))))
    inertia = "1 1 1" if inertia is None else _vec(inertia)
    return (f'    <body name="{name}">\n{joints}'
            f'      <inertial pos="0 0 0" mass="{mass!r}" diaginertia="{inertia}"/>\n    </body>\n')


def _rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """R(q) v per row, q (M, 4) unit quaternions (w, x, y, z), v (M, 3)."""
    w, x, y, z = q[:, 0:1], q[:, 1:2], q[:, 2:3], q[:, 3:4]
    a, b, c = v[:, 0:1], v[:, 1:2], v[:, 2:3]
    return np.hstack([
        (1.0 - 2.0 * (y * y + z * z)) * a + 2.0 * (x * y - z * w) * b + 2.0 * (x * z + y * w) * c,
        2.0 * (x * y + z * w) * a + (1.0 - 2.0 * (x * x + z * z)) * b + 2.0 * (y * z - x * w) * c,
        2.0 * (x * z - y * w) * a + 2.0 * (y * z + x * w) * b + (1.0 - 2.0 * (x * x + y * y)) * c])


def _free_bodies(spec: dict) -> list[bool]:
    """Which bodies (agents, then the payload) turn, on a free joint: the quadrotors, and the payload when it is
    free (plantcore.c's start_mujoco decides the same)."""
    quad = spec["vehicle"] == "quadrotor"
    return [quad] * spec["n"] + [bool(quad and spec["free_payload"])]


def _model(spec: dict, integrator: str) -> mujoco.MjModel:
    """The MJCF model of the spec's bodies (agents, then the payload), integrated by ``integrator`` (a key of
    :data:`INTEGRATORS`)."""
    if integrator not in INTEGRATORS:
        raise ValueError(f"integrator must be one of {tuple(INTEGRATORS)}, got {integrator!r}")
    n, quad = spec["n"], spec["vehicle"] == "quadrotor"
    mass = [*map(float, spec["mass"]), float(spec["payload_mass"])]
    names = [f"agent{i + 1}" for i in range(n)] + ["payload"]
    inertia = [spec["quad_inertia"] if quad else None] * n + [spec["payload_inertia"] if quad else None]
    bodies = "".join(_body_xml(name, m, J, free)
                     for name, m, J, free in zip(names, mass, inertia, _free_bodies(spec)))
    xml = f"""<mujoco model="coopcl">
  <option timestep="{spec['dt']!r}" gravity="0 0 {-spec['gravity']!r}" integrator="{INTEGRATORS[integrator]}">
    <flag contact="disable" constraint="disable"/>
  </option>
  <worldbody>
{bodies}  </worldbody>
</mujoco>"""
    return mujoco.MjModel.from_xml_string(xml)


def _set_mass(model: mujoco.MjModel, body: int, mass: float) -> None:
    """Body ``body``'s mass (0-based: agents, then the payload) in ``model``, with the derived constants that hold
    it too (MuJoCo keeps the old one in its mass matrix until they are recomputed; a scratch MjData, so that
    a plant's own state stays as it is)."""
    model.body_mass[body + 1] = float(mass)
    mujoco.mj_setConst(model, mujoco.MjData(model))


def _dynamics(model: mujoco.MjModel, body: int) -> tuple:
    """(mass, inertia diagonal, the largest joint damping of its translations, of its rotations (None for a body
    that does not turn))."""
    m, b = model, body + 1
    dofs = [d for d in range(m.nv) if m.dof_bodyid[d] == b]
    damping = m.dof_damping[dofs]
    return (float(m.body_mass[b]), tuple(float(x) for x in m.body_inertia[b]), float(damping[:3].max()),
            float(damping[3:].max()) if len(dofs) > 3 else None)


def _mjb(model: mujoco.MjModel) -> bytes:
    """The model's MJB bytes (mj_saveModel to a buffer): what the C core loads its own copy from."""
    buffer = np.zeros(mujoco.mj_sizeModel(model), dtype=np.uint8)
    mujoco.mj_saveModel(model, None, buffer)
    return buffer.tobytes()


class MuJoCoCCore(_core.CCore):
    """plantcore.c on MuJoCo's C API (:func:`coopcl.plant.core.load_mujoco`): the interface and the buffers of
    :class:`coopcl.plant.core.CCore`, the C core's own copy of the model made here (``model``, kept for its
    masses and damping), and :class:`MuJoCoCore`'s state conversions in C. The same bits as
    :class:`MuJoCoCore` (tests/test_engines.py)."""

    def __init__(self, spec: dict, integrator: str = "euler"):
        self.model = _model(spec, integrator)
        mjb, state = _mjb(self.model), mujoco.mjtState
        super().__init__(dict(spec, engine="mujoco", mjb=mjb, mjb_size=len(mjb), mj_qpos=int(state.mjSTATE_QPOS),
                              mj_qvel=int(state.mjSTATE_QVEL), mj_qfrc=int(state.mjSTATE_QFRC_APPLIED),
                              mj_xfrc=int(state.mjSTATE_XFRC_APPLIED)), _core.load_mujoco()[0])

    def set_mass(self, body: int, mass: float) -> None:
        _set_mass(self.model, body, mass)
        mjb = _mjb(self.model)
        if self._lib.plantcore_set_model(self._handle, mjb, len(mjb)):
            raise RuntimeError(f"the plant's C core: {self._lib.plantcore_error(self._handle).decode()}")
        super().set_mass(body, mass)

    def dynamics(self, body: int) -> tuple:
        return _dynamics(self.model, body)

    def close(self) -> None:
        super().close()
        self.model = None


class MuJoCoCore(ReferenceCore):
    """:class:`coopcl.plant.reference.ReferenceCore`'s interface and arithmetic on a MuJoCo model of the spec's bodies
    (agents, then the payload), integrated by ``integrator`` (a key of :data:`INTEGRATORS`): the readable form of
    :class:`MuJoCoCCore`, and the path where that cannot run."""

    def __init__(self, spec: dict, integrator: str = "euler"):
        self.pb, self.spec = None, spec
        self._arrays(spec)
        n = self.n
        self.free = _free_bodies(spec)
        x0 = np.asarray(spec["x0"], dtype=float).reshape(n + 1, 3)
        self.model = _model(spec, integrator)
        self.data = mujoco.MjData(self.model)
        self.client = True
        # Per body its slices of qpos and qvel (a free joint: 7 and 6; three slides: 3 and 3).
        self._q, self._v, qa, va = [], [], 0, 0
        for free in self.free:
            self._q.append(slice(qa, qa + (7 if free else 3)))
            self._v.append(slice(va, va + (6 if free else 3)))
            qa, va = qa + (7 if free else 3), va + (6 if free else 3)
        for b in range(n + 1):
            self.data.qpos[self._q[b]][0:3] = x0[b]
            if self.free[b]:
                self.data.qpos[self._q[b].start + 3] = 1.0  # level: the identity quaternion (w, x, y, z)
        self._read()

    # ---------------------------------------------------------------- the engine
    def _pull(self) -> None:
        qpos, qvel, s = self.data.qpos, self.data.qvel, self.state
        for b, free in enumerate(self.free):
            q, v = qpos[self._q[b]], qvel[self._v[b]]
            s[b, 0:3] = q[0:3]
            s[b, 7:10] = v[0:3]
            if free:
                s[b, 3:6], s[b, 6] = q[4:7], q[3]  # PyBullet's (x, y, z, w)
                s[b, 10:13] = _rotate(q[None, 3:7], v[None, 3:6])[0]  # the world angular velocity R w_body
            else:
                s[b, 3:7] = (0.0, 0.0, 0.0, 1.0)
                s[b, 10:13] = 0.0

    def _push(self, force: np.ndarray, torque: np.ndarray | None) -> None:
        data = self.data
        for b, free in enumerate(self.free):
            if free:
                data.xfrc_applied[b + 1, 0:3] = force[b]
                data.xfrc_applied[b + 1, 3:6] = 0.0 if torque is None else torque[b]
            else:
                data.qfrc_applied[self._v[b]] = force[b]
        mujoco.mj_step(self.model, data)

    # ---------------------------------------------------------------- the rest of the interface
    def set_mass(self, body: int, mass: float) -> None:
        _set_mass(self.model, body, mass)
        self.mass[body] = float(mass)

    def dynamics(self, body: int) -> tuple:
        return _dynamics(self.model, body)

    def reset_body(self, body: int, position=None, orientation=None, velocity=None, angular_velocity=None) -> None:
        q, v = self.data.qpos[self._q[body]], self.data.qvel[self._v[body]]
        if position is not None:
            q[0:3] = position
        if velocity is not None:
            v[0:3] = velocity
        if self.free[body]:
            if orientation is not None:
                x, y, z, w = (float(c) for c in orientation)
                q[3:7] = (w, x, y, z)
            if angular_velocity is not None:  # world -> body: R^T w, R^T of the conjugate quaternion
                conj = q[3:7] * np.array([1.0, -1.0, -1.0, -1.0])
                v[3:6] = _rotate(conj[None, :], np.asarray(angular_velocity, dtype=float)[None, :])[0]
        self._read()

    def close(self) -> None:
        self.model = self.data = None
        self.client = None


class MuJoCoWorld:
    """The engine's part of a MuJoCo plant: mixed in before the PyBullet vehicle class, it starts a
    :class:`MuJoCoCore` where that class would start its C core or numpy reference."""

    engine: ClassVar[str] = "mujoco"

    @classmethod
    def scenario_config(cls, base, scn: Mapping):
        cfg = super().scenario_config(base, scn)
        cfg.integrator = scn["plant"].get("integrator", "euler")
        return cfg

    def _start(self, spec: dict, path: str | None) -> None:
        """plantcore.c on MuJoCo's C API where it runs (:class:`MuJoCoCCore`), else :class:`MuJoCoCore`; ``path``
        as for the PyBullet plants: None for that choice, "reference" for the numpy form, "c" for C or an error."""
        if path not in (None, "c", "reference"):
            raise ValueError(f"path must be None, 'c' or 'reference', got {path!r}")
        integrator = getattr(self.cfg, "integrator", "euler")
        use_c, self.path_reason = _core.mujoco_path(self.contact)
        if path == "c" and not use_c:
            raise RuntimeError(f"the plant's C core cannot run: {self.path_reason}")
        if path == "reference":
            use_c, self.path_reason = False, "asked for"
        self.core = (MuJoCoCCore if use_c else MuJoCoCore)(spec, integrator)
        self.core_spec = spec
        self.path = self.core.path
        self.wind = np.zeros(3)

    def provenance(self) -> dict:
        return dict(super().provenance(), integrator=getattr(self.cfg, "integrator", "euler"),
                    mujoco=mujoco.__version__)


class MuJoCoPointPlant(MuJoCoWorld, PointMassPlant):
    """Point agents and a translating payload (``[plant] vehicle = "point"``), stepped by MuJoCo."""
