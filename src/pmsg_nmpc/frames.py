"""Park transform of the paper's appendix (amplitude invariant, d axis on the magnet).

    K(θ) = 2/3 [[ cos θ,  cos(θ - 2π/3),  cos(θ + 2π/3)],
                [-sin θ, -sin(θ - 2π/3), -sin(θ + 2π/3)],
                [ 1/2,    1/2,            1/2          ]]

θ is the electrical rotor angle (rad). abc quantities are peak-valued: a balanced set
a·cos(θ + φ - k·2π/3) maps to the constant (a cos φ, a sin φ, 0).
All functions broadcast over arrays: the last axis holds the three components.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

_SHIFTS = np.array([0.0, -2.0 * np.pi / 3.0, 2.0 * np.pi / 3.0])


def abc_to_dq0(x_abc: ArrayLike, theta: ArrayLike) -> NDArray[np.float64]:
    """Apply K(θ): abc (last axis, 3) → dq0 (last axis, 3)."""
    x = np.asarray(x_abc, dtype=float)
    angle = np.asarray(theta, dtype=float)[..., None] + _SHIFTS
    d = 2.0 / 3.0 * np.sum(np.cos(angle) * x, axis=-1)
    q = -2.0 / 3.0 * np.sum(np.sin(angle) * x, axis=-1)
    zero = np.sum(x, axis=-1) / 3.0
    return np.stack([d, q, zero], axis=-1)


def dq0_to_abc(x_dq0: ArrayLike, theta: ArrayLike) -> NDArray[np.float64]:
    """Apply K(θ)⁻¹: dq0 (last axis, 3) → abc (last axis, 3)."""
    x = np.asarray(x_dq0, dtype=float)
    angle = np.asarray(theta, dtype=float)[..., None] + _SHIFTS
    return np.cos(angle) * x[..., 0:1] - np.sin(angle) * x[..., 1:2] + x[..., 2:3]
