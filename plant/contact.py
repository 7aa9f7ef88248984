"""Contact potentials P_i(z_i) and their gradients f_i = grad P_i(z_i) (eq. 4).

z_i = x_i - (x_c + r_i) is the deflection of agent i's contact (eq. 3). The force
f_i is what agent i exerts on the payload; the agent feels -f_i (eqs. 7, 8).
"""
from __future__ import annotations

import numpy as np

MODELS = ("linear", "quartic")


def contact_force(model: str, stiffness: float, z: np.ndarray) -> np.ndarray:
    """f(z) for deflections z of shape (..., 3), in N.

    linear:  P = (k/2)|z|^2,  f = k z           (k in N/m)
    quartic: P = b |z|^4,     f = 4 b |z|^2 z   (b in N/m^3)
    """
    if model == "linear":
        return stiffness * z
    if model == "quartic":
        return (4.0 * stiffness) * np.sum(z * z, axis=-1, keepdims=True) * z
    raise ValueError(f"unknown contact model {model!r}")


def contact_forces_xyz(model: str, stiffness: float):
    """``forces(zs) -> fs``: :func:`contact_force` of a list of deflections, each a tuple
    ``(zx, zy, zz)`` of Python floats, as a list of tuples ``(fx, fy, fz)``.

    The same IEEE operations in the same order as :func:`contact_force`, so the results
    are bit-identical (numpy's sum over three elements adds them left to right); without
    numpy's fixed cost per call, which dominates for a few agents.
    """
    if model == "linear":
        k = float(stiffness)

        def linear(zs: list) -> list:
            return [(k * zx, k * zy, k * zz) for zx, zy, zz in zs]
        return linear
    if model == "quartic":
        b4 = 4.0 * float(stiffness)

        def quartic(zs: list) -> list:
            out = []
            for zx, zy, zz in zs:
                c = b4 * (zx * zx + zy * zy + zz * zz)  # (4b |z|^2) z, grouped as contact_force does
                out.append((c * zx, c * zy, c * zz))
            return out
        return quartic
    raise ValueError(f"unknown contact model {model!r}")


def contact_potential(model: str, stiffness: float, z: np.ndarray) -> np.ndarray:
    """P(z), J, for deflections z of shape (..., 3)."""
    r2 = np.sum(z * z, axis=-1)
    if model == "linear":
        return 0.5 * stiffness * r2
    if model == "quartic":
        return stiffness * r2 * r2
    raise ValueError(f"unknown contact model {model!r}")


def deflection_for_force(model: str, stiffness: float, f: np.ndarray) -> np.ndarray:
    """The deflection z with f(z) = f (the inverse of contact_force)."""
    if model == "linear":
        return f / stiffness
    if model == "quartic":
        fn = np.linalg.norm(f, axis=-1, keepdims=True)
        # |f| = 4 b |z|^3  ->  |z| = (|f| / 4b)^(1/3), z parallel to f
        r = np.cbrt(fn / (4.0 * stiffness))
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(fn > 0, f * (r / np.where(fn > 0, fn, 1.0)), 0.0)
    raise ValueError(f"unknown contact model {model!r}")
