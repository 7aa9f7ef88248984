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
