"""The plant's C core (``plantcore.c`` behind ``plantcore.h``) through ctypes, and the choice between it and
the numpy reference (:mod:`coopcl.plant.reference`).

The core is compiled on first use into coopcl's cache, like the controller (``coopcl.controller_fmu.build``:
one build under a lock, named by a digest of the sources, the flags and the compiler). It calls
Bullet's public C client API: the ``b3*`` functions are looked up by name in the pybullet module
Python has already loaded (``ctypes.CDLL`` of its file returns the loaded library; only exported
functions are found there), in the order of the library's own ``plantcore_b3_names``. The ctypes
structure of ``plantcore_params`` is built from the table of fields the library exports
(``plantcore_params_fields``: name, kind, count, offset) and checked against its size, so no C
layout is written down twice.

The same library is a MuJoCo plant's core (:func:`load_mujoco`): MuJoCo's C functions are looked up by
name in the mujoco package's own libmujoco, in the order of ``plantcore_mj_names``, and bound only then,
so neither engine's package is needed for the other's plants.

:func:`plant_path` says which path a plant takes and why: the C core, or the reference when the core
cannot run (no compiler, a pybullet without one of the functions, another Bullet API version) or
``COOPCL_PLANT=reference`` is set in the environment. Both give the same bits (tests/test_plantcore.py).

Must not: know anything of the controller; hold any of the plant's arithmetic (that is plantcore.c's,
and plant/reference.py's for the reader).
"""
from __future__ import annotations

import ctypes
import functools
import itertools
import os
import struct
from pathlib import Path

import numpy as np

__all__ = ["CCore", "plant_path", "load", "load_mujoco", "mujoco_path", "contact_forces", "PATH_ENV"]

HERE = Path(__file__).resolve().parent
SOURCES, HEADERS = ("plantcore.c",), ("plantcore.h",)
PATH_ENV = "COOPCL_PLANT"  # "reference": the numpy reference even where the C core runs
API_VERSION = 202010061  # plantcore.h's PLANTCORE_API_VERSION: the Bullet headers its declarations follow
ABI = 2  # plantcore.h's PLANTCORE_ABI
PYTHON_ONLY = ("flight", "contact")  # spec entries for the reference alone (its FlightController, ContactLaw)
_KINDS = {b"i": ctypes.c_int, b"d": ctypes.c_double, b"p": ctypes.c_void_p}


class _Field(ctypes.Structure):
    _fields_ = [("name", ctypes.c_char_p), ("kind", ctypes.c_char), ("count", ctypes.c_int),
                ("offset", ctypes.c_size_t)]


def _names(lib: ctypes.CDLL, symbol: str) -> list[str]:
    """A NULL-terminated ``const char *const[]`` the library exports."""
    table = (ctypes.c_char_p * 64).in_dll(lib, symbol)
    return [s.decode() for s in itertools.takewhile(lambda s: s is not None, table)]


@functools.lru_cache(maxsize=None)
def _params_type(lib: ctypes.CDLL) -> type[ctypes.Structure]:
    """The ctypes structure of plantcore_params, from the library's own table; ValueError if it does not fit.
    One per library: both engines' bindings of a library share it (its functions' argtypes name it)."""
    table = (_Field * 128).in_dll(lib, "plantcore_params_fields")
    fields = list(itertools.takewhile(lambda f: f.name is not None, table))
    fields.sort(key=lambda f: f.offset)
    cls = type("plantcore_params", (ctypes.Structure,),
               {"_fields_": [(f.name.decode(), _KINDS[f.kind] * f.count if f.count > 1 else _KINDS[f.kind])
                             for f in fields]})
    lib.plantcore_params_size.restype = ctypes.c_size_t
    for f in fields:
        if getattr(cls, f.name.decode()).offset != f.offset:
            raise ValueError(f"plantcore_params.{f.name.decode()} is not where the library has it")
    if ctypes.sizeof(cls) != lib.plantcore_params_size():
        raise ValueError("plantcore_params has fields the library's table does not list")
    return cls


@functools.lru_cache(maxsize=1)
def _library() -> tuple[ctypes.CDLL | None, str]:
    """(the core's library, compiled on first use, its file name) or (None, why not): no engine bound yet."""
    try:
        from coopcl.controller_fmu.build import BuildError, cached_library
    except ImportError as exc:  # pragma: no cover - a broken install
        return None, f"no C build ({exc})"
    try:
        path = cached_library("coopcl_plantcore", [HERE / s for s in SOURCES], [HERE / h for h in HEADERS])
    except (BuildError, OSError) as exc:  # no compiler at all, or it failed
        return None, f"the C core did not compile: {str(exc).splitlines()[0]}"
    return ctypes.CDLL(str(path)), path.name


@functools.lru_cache(maxsize=1)
def load() -> tuple[tuple | None, str]:
    """((the library, its params structure, its law and vehicle codes), why) or (None, why not)."""
    if os.environ.get(PATH_ENV, "") == "reference":
        return None, f"{PATH_ENV}=reference"
    from .world import pybullet

    if pybullet.getAPIVersion() != API_VERSION:
        return None, f"pybullet's Bullet API {pybullet.getAPIVersion()} is not the {API_VERSION} plantcore.h declares"
    lib, name = _library()
    if lib is None:
        return None, name
    loaded, why = bind(lib)
    if loaded is None:
        return None, why
    return loaded, f"C core ({name}, pybullet's exported Bullet C API)"


def _libmujoco():
    """The mujoco package's own libmujoco (the file its Python extension links), or None."""
    import mujoco

    here = Path(mujoco.__file__).resolve().parent
    for pattern in ("libmujoco.so.*", "libmujoco.*.dylib", "libmujoco.dylib", "mujoco.dll"):
        found = sorted(here.glob(pattern))
        if found:
            return found[0]
    return None


@functools.lru_cache(maxsize=1)
def load_mujoco() -> tuple[tuple | None, str]:
    """As :func:`load`, with MuJoCo's functions bound (looked up by name in the mujoco package's libmujoco) instead
    of Bullet's: the core of a MuJoCo plant, or (None, why not). Needs no pybullet."""
    if os.environ.get(PATH_ENV, "") == "reference":
        return None, f"{PATH_ENV}=reference"
    import mujoco

    path = _libmujoco()
    if path is None:
        return None, f"no libmujoco beside the mujoco {mujoco.__version__} package"
    lib, name = _library()
    if lib is None:
        return None, name
    if lib.plantcore_abi() != ABI:
        return None, "a build of another plantcore.c"
    mj = ctypes.CDLL(str(path))  # the loaded library (dlopen of a loaded path returns it)
    addresses, missing = _addresses(mj, _names(lib, "plantcore_mj_names"))
    if addresses is None:
        return None, f"{path.name} does not export {missing}"
    mj.mj_version.restype = ctypes.c_int
    if mj.mj_version() != mujoco.mj_version():
        return None, f"{path.name} is MuJoCo {mj.mj_version()}, the bindings' {mujoco.mj_version()}"
    try:
        params = _params_type(lib)
    except ValueError as exc:
        return None, str(exc)
    if lib.plantcore_bind_mujoco(addresses) != 0:
        return None, "the MuJoCo functions could not be bound"
    _signatures(lib, params)
    lib.plantcore_set_model.argtypes = [ctypes.c_void_p, ctypes.c_char_p, ctypes.c_int]
    return (lib, params, *_codes(lib)), f"C core ({name}, MuJoCo {mujoco.__version__}'s exported C API)"


def mujoco_path(contact) -> tuple[bool, str]:
    """As :func:`plant_path`, for a MuJoCo plant."""
    loaded, why = load_mujoco()
    if loaded is None:
        return False, why
    if contact.name not in loaded[2] or type(contact).__module__ != __package__ + ".contact":
        return False, f"the {contact.name!r} contact law is not in plantcore.c"
    return True, why


def _addresses(library: ctypes.CDLL, names: list[str]) -> tuple[ctypes.Array | None, str]:
    """The addresses of ``names`` in a loaded library, in order, for plantcore_bind*: (them, "") or (None, the
    first name it does not export)."""
    addresses = (ctypes.c_void_p * len(names))()
    for i, name in enumerate(names):
        try:
            addresses[i] = ctypes.cast(getattr(library, name), ctypes.c_void_p).value
        except AttributeError:
            return None, name
    return addresses, ""


def _codes(lib: ctypes.CDLL) -> tuple[dict, dict]:
    """The library's law and vehicle codes by name."""
    laws = {name: i for i, name in enumerate(_names(lib, "plantcore_law_names"))}
    vehicles = {name: i for i, name in enumerate(_names(lib, "plantcore_vehicle_names"))}
    return laws, vehicles


def bind(lib: ctypes.CDLL) -> tuple[tuple | None, str]:
    """A library holding plantcore.c (the core's own, or bench/floor.c's) bound to the loaded pybullet's Bullet
    functions: ((it, its params structure, its law and vehicle codes), '') or (None, why not)."""
    from .world import pybullet

    if lib.plantcore_abi() != ABI:
        return None, "a build of another plantcore.c"
    try:
        params = _params_type(lib)
    except ValueError as exc:
        return None, str(exc)
    module = ctypes.CDLL(pybullet.__file__)  # the loaded module (dlopen of a loaded path returns it)
    addresses, missing = _addresses(module, _names(lib, "plantcore_b3_names"))
    if addresses is None:
        return None, f"pybullet does not export {missing}"
    if lib.plantcore_bind(addresses) != 0:
        return None, "the Bullet functions could not be bound"
    _signatures(lib, params)
    return (lib, params, *_codes(lib)), ""


def _signatures(lib: ctypes.CDLL, params: type[ctypes.Structure]) -> None:
    lib.plantcore_new.restype = ctypes.c_void_p
    lib.plantcore_new.argtypes = [ctypes.POINTER(params), ctypes.c_char_p, ctypes.c_int]
    lib.plantcore_free.argtypes = [ctypes.c_void_p]
    lib.plantcore_buffer.restype = ctypes.POINTER(ctypes.c_double)
    lib.plantcore_buffer.argtypes = [ctypes.c_void_p, ctypes.c_char_p, ctypes.POINTER(ctypes.c_int)]
    lib.plantcore_advance.argtypes = [ctypes.c_void_p, ctypes.c_int]
    lib.plantcore_error.restype = ctypes.c_char_p
    lib.plantcore_error.argtypes = [ctypes.c_void_p]
    lib.plantcore_set_wind.argtypes = [ctypes.c_void_p] + [ctypes.c_double] * 3
    lib.plantcore_set_mass.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_double]
    lib.plantcore_dynamics.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.POINTER(ctypes.c_double)]
    lib.plantcore_reset_body.argtypes = [ctypes.c_void_p, ctypes.c_int] + [ctypes.POINTER(ctypes.c_double)] * 4
    lib.plantcore_contact_forces.argtypes = [ctypes.POINTER(params), ctypes.c_int] + [ctypes.c_void_p] * 3


def plant_path(contact) -> tuple[bool, str]:
    """(whether the C core runs a plant with this contact law (a coopcl.plant.contact.ContactLaw), why): the why is one
    line for summary.json and the CLI."""
    loaded, why = load()
    if loaded is None:
        return False, why
    if contact.name not in loaded[2] or type(contact).__module__ != __package__ + ".contact":
        return False, f"the {contact.name!r} contact law is not in plantcore.c"
    return True, why


def contact_forces(contact, z: np.ndarray, zdot: np.ndarray) -> np.ndarray:
    """plantcore.c's contact law ``contact`` (a coopcl.plant.contact.ContactLaw) on deflections z and rates zdot
    (M, 3), m and m/s: f (M, 3), N. For the tests that hold it to the law's numpy ``force``."""
    (lib, params_type, laws, _), _ = load()
    p = params_type(law=laws[contact.name], stiffness=float(contact.stiffness),
                    rest_length=float(getattr(contact, "rest_length", 0.0)), damping=float(getattr(contact, "damping", 0.0)))
    z, zdot = (np.ascontiguousarray(a, dtype=float).reshape(-1, 3) for a in (z, zdot))
    f = np.empty_like(z)
    lib.plantcore_contact_forces(ctypes.byref(p), len(z), z.ctypes.data, zdot.ctypes.data, f.ctypes.data)
    return f


def _doubles(values) -> ctypes.Array:
    flat = np.ascontiguousarray(values, dtype=float).ravel()
    return (ctypes.c_double * max(1, flat.size))(*flat.tolist())


class CCore:
    """One plant in plantcore.c: its Bullet client and bodies, and numpy views of its buffers, which the core
    rewrites at every physics substep (see plant/reference.py's :class:`~coopcl.plant.reference.ReferenceCore`, the
    same interface):

    ``state`` (N + 1, 13): position, quaternion (x, y, z, w), velocity, world angular velocity per body
    (agents, then the payload); ``R`` (N + 1, 3, 3) body to world; ``W`` (N, 3) body rates; ``z``, ``f``
    (N, 3) (eqs. 3, 4); ``sensors`` (flat, the plant's sensor order); ``omega`` (N, 4), ``thrust`` (N,);
    ``sat`` (N,) the last substep's saturated mixers; ``sat_count`` (N,) saturated substeps of the last
    :meth:`advance`; ``ground`` (2,): the lowest body altitude so far (m) and the body-substeps in contact.
    """

    path = "C core"

    def __init__(self, spec: dict, loaded: tuple | None = None):
        (lib, params_type, laws, vehicles) = loaded or load()[0]
        n = spec["n"]
        p = params_type()
        keep = []
        for name, value in spec.items():
            if name in PYTHON_ONLY:
                continue
            if name in ("law", "vehicle"):
                value = (laws if name == "law" else vehicles)[value]
            elif name == "engine":
                value = _names(lib, "plantcore_engine_names").index(value)
            ctype = dict(params_type._fields_)[name]
            if ctype is ctypes.c_void_p and isinstance(value, bytes):  # MJB bytes
                arr = ctypes.create_string_buffer(value, len(value))
                keep.append(arr)
                setattr(p, name, ctypes.cast(arr, ctypes.c_void_p))
            elif ctype is ctypes.c_void_p:
                arr = _doubles(value)
                keep.append(arr)
                setattr(p, name, ctypes.cast(arr, ctypes.c_void_p))
            elif issubclass(ctype, ctypes.Array):
                getattr(p, name)[:] = [float(x) for x in np.asarray(value, dtype=float).ravel()]
            else:
                setattr(p, name, ctype(value).value)
        why = ctypes.create_string_buffer(200)
        handle = lib.plantcore_new(ctypes.byref(p), why, len(why))
        if not handle:
            raise RuntimeError(f"the plant's C core did not start: {why.value.decode()}")
        self._lib, self._handle, self.n = lib, handle, n
        count = ctypes.c_int()

        def view(name: str, shape: tuple) -> np.ndarray:
            ptr = lib.plantcore_buffer(handle, name.encode(), ctypes.byref(count))
            return np.ctypeslib.as_array(ptr, shape=(count.value,)).reshape(shape)

        self.state = view("state", (n + 1, 13))
        self.R, self.W = view("R", (n + 1, 3, 3)), view("W", (n, 3))
        self.z, self.f = view("z", (n, 3)), view("f", (n, 3))
        self.sensors = view("sensors", (-1,))
        self.omega, self.thrust = view("omega", (n, 4)), view("thrust", (n,))
        self.sat, self.sat_count, self.ground = view("sat", (n,)), view("sat_count", (n,)), view("ground", (2,))
        F = lib.plantcore_buffer(handle, b"F", ctypes.byref(count))
        self._pack_F = functools.partial(struct.Struct(f"={3 * n}d").pack_into,
                                         (ctypes.c_double * (3 * n)).from_address(ctypes.addressof(F.contents)), 0)
        self._advance = functools.partial(lib.plantcore_advance, handle)

    def set_commands(self, F) -> None:
        """Hold F_i ((N, 3) rows, N, world frame) until the next call."""
        self._pack_F(*itertools.chain.from_iterable(F))

    def advance(self, substeps: int) -> int:
        """``substeps`` physics substeps: how many mixers saturated in them (summed; 0 for point agents)."""
        if self._handle is None:
            raise RuntimeError("the plant is closed")
        saturated = self._advance(substeps)
        if saturated < 0:
            raise RuntimeError(f"the plant's C core: {self._lib.plantcore_error(self._handle).decode()}")
        return saturated

    def set_wind(self, wind) -> None:
        self._lib.plantcore_set_wind(self._handle, *map(float, wind))

    def set_mass(self, body: int, mass: float) -> None:
        self._lib.plantcore_set_mass(self._handle, body, float(mass))

    def dynamics(self, body: int) -> tuple:
        """(mass kg, inertia diagonal (3,) kg m^2, linear damping, angular damping) of body ``body``."""
        out = (ctypes.c_double * 6)()
        if self._lib.plantcore_dynamics(self._handle, body, out):
            raise RuntimeError(f"Bullet gave no dynamics of body {body}")
        return out[0], tuple(out[1:4]), out[4], out[5]

    def reset_body(self, body: int, position=None, orientation=None, velocity=None, angular_velocity=None) -> None:
        args = [None if v is None else _doubles(v) for v in (position, orientation, velocity, angular_velocity)]
        if self._lib.plantcore_reset_body(self._handle, body, *args):
            raise RuntimeError(f"the plant's C core: {self._lib.plantcore_error(self._handle).decode()}")

    def loop_handles(self) -> dict:
        """What a loop in C needs to step this core (orchestrator/cloop.c): the core's handle, the addresses of
        plantcore_advance and plantcore_set_wind, and of its buffers by name (doubles owned by the core)."""
        if self._handle is None:
            raise RuntimeError("the plant is closed")
        address = lambda fn: ctypes.cast(fn, ctypes.c_void_p).value  # noqa: E731
        count = ctypes.c_int()
        buffers = {name: ctypes.cast(self._lib.plantcore_buffer(self._handle, name.encode(), ctypes.byref(count)),
                                     ctypes.c_void_p).value
                   for name in ("sensors", "F", "state", "z", "R", "omega", "thrust", "sat_count")}
        return {"plant": self._handle, "advance": address(self._lib.plantcore_advance),
                "set_wind": address(self._lib.plantcore_set_wind), "buffers": buffers,
                "error": lambda: self._lib.plantcore_error(self._handle).decode()}

    def close(self) -> None:
        if self._handle is not None:
            self._lib.plantcore_free(self._handle)
            self._handle = None
            self._advance = None
