"""Classical Runge–Kutta integration, shared by the plant models and the reduced loop."""

from __future__ import annotations

from collections.abc import Callable
from typing import TypeVar

import numpy as np

State = TypeVar("State", float, np.ndarray)


def rk4(f: Callable[[State], State], x: State, dt: float, substeps: int) -> State:
    """Integrate dx/dt = f(x) over dt with classical RK4 on ``substeps`` equal steps."""
    h = dt / substeps
    for _ in range(substeps):
        k1 = f(x)
        k2 = f(x + 0.5 * h * k1)
        k3 = f(x + 0.5 * h * k2)
        k4 = f(x + h * k3)
        x = x + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x
