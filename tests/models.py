"""Small models shared by the tests (not part of the library)."""

import casadi as ca
import numpy as np

from designer import Box, ControlSystem, Network


def pendulum_network(coupling: float = 0.2) -> Network:
    """A damped pendulum ``pend`` driven by a nonlinear neighbour ``drv`` through ``drv.x[1]``."""
    x, u, w = ca.SX.sym("xp", 2), ca.SX.sym("up"), ca.SX.sym("wp")
    f = ca.vertcat(x[1], -2.0 * ca.sin(x[0]) - 1.5 * x[1] + u + coupling * w)
    p = ControlSystem("pend", x, u, w, f, Box([-1.0, -1.5], [1.0, 1.5]), Box([-1], [1]))
    z, v = ca.SX.sym("zq", 2), ca.SX.sym("vq")
    q = ControlSystem("drv", z, v, ca.SX.sym("wq", 0), ca.vertcat(-z[0] + v, -z[1] + 0.5 * ca.sin(z[0])),
                      Box([-1, -1], [1, 1]), Box([-1], [1]))
    return Network((p, q), {"pend": (("drv", 1),)})


def rk4(system, X, U, w_of_t, tau, steps=200):
    """Fixed-step RK4 of ``system`` from rows X (k, n) with inputs U (k, m); ``w_of_t(t) -> (k, p)``."""
    h = tau / steps
    f = system.fn_batch
    t = 0.0
    for _ in range(steps):
        k1 = f(X, U, w_of_t(t))
        k2 = f(X + 0.5 * h * k1, U, w_of_t(t + 0.5 * h))
        k3 = f(X + 0.5 * h * k2, U, w_of_t(t + 0.5 * h))
        k4 = f(X + h * k3, U, w_of_t(t + h))
        X = X + (h / 6) * (k1 + 2 * k2 + 2 * k3 + k4)
        t += h
    return X


def in_post(grid, lo, hi, P, slack=1e-9):
    """Row-wise: is some grid point of the index box [lo, hi] within η (∞) of point P?"""
    a = np.ceil((P - grid.first - grid.eta) / grid.spacing - slack)
    b = np.floor((P - grid.first + grid.eta) / grid.spacing + slack)
    return np.all((np.maximum(a, lo) <= np.minimum(b, hi)), axis=1)
