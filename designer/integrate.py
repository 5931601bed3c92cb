"""The classical fixed-step RK4 step on batches of states, shared by every simulation in dbsynth.

Each batch row is one trajectory; ``f(X, U, W)`` is a vectorized vector field such as
:meth:`designer.ControlSystem.fn_batch`.  (Fixed steps on purpose: the callers bound or check what
happens between the steps themselves.)
"""

from __future__ import annotations

from typing import Callable

import numpy as np

__all__ = ["rk4_step", "rk4"]

Field = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]


def rk4_step(f: Field, X: np.ndarray, U, W, h: float, k1: np.ndarray | None = None) -> np.ndarray:
    """One RK4 step of length ``h`` from ``X (k, n)`` with inputs ``U`` and disturbances ``W`` held
    constant; ``k1`` may be passed when ``f(X, U, W)`` is already known."""
    k1 = f(X, U, W) if k1 is None else k1
    k2 = f(X + 0.5 * h * k1, U, W)
    k3 = f(X + 0.5 * h * k2, U, W)
    k4 = f(X + h * k3, U, W)
    return X + (h / 6) * (k1 + 2 * k2 + 2 * k3 + k4)


def rk4(f: Field, X: np.ndarray, U, W, tau: float, steps: int, *, each: Callable | None = None) -> np.ndarray:
    """``steps`` RK4 steps covering ``tau``; ``each(X)`` is called after every step (e.g. a check)."""
    h = tau / steps
    for _ in range(steps):
        X = rk4_step(f, X, U, W, h)
        if each is not None:
            each(X)
    return X
