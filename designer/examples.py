"""Built-in example: the paper's cascade of N feedback pairs (Sec. VIII), any N ≥ 1.

Pair i: Σ_{1,i} with state (x1, x2), input u1 ∈ [−5, 5], coupled to x_{2,i−1} (the previous pair's
first system, absent for i = 1, where the paper sets it to 0) and to x_{4,i}; Σ_{2,i} with state
(x3, x4), input u2 ∈ [−7, 7], coupled to x_{2,i}.  Specs (eq. (26)): reach the ellipse R and avoid
the obstacle [−1, 0.5] × [−1.5, 1.5], inside X'.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from .model import Box, ControlSystem, ModelError, Network
from .spec import BoxSet, Complement, Ellipsoid, Intersection, ReachAvoid

__all__ = ["cascade", "CASCADE_A", "CASCADE_MODEL"]

# how the CLI names this example (its default MODEL); the report recognizes the paper's own problem by it
CASCADE_MODEL = "designer.examples:cascade"

CASCADE_A = np.array([[-1.0, 1.0], [-1.0, -1.0]])
X1 = Box([-3.2, -3.2], [3.2, 3.2])
X2 = Box([-4.2, -4.2], [4.2, 4.2])
U1 = Box([-5.0], [5.0])
U2 = Box([-7.0], [7.0])
OBSTACLE = BoxSet([-1.0, -1.5], [0.5, 1.5])


def _spec(X: Box, target: Ellipsoid) -> ReachAvoid:
    safe = Intersection((BoxSet(X.lower, X.upper), Complement(OBSTACLE)))
    return ReachAvoid(target=target, safe=safe)


def cascade(N: int = 3, *, coupling: float = 1.0) -> Network:
    """The paper's network of ``N`` pairs (``2N`` systems, ``4N`` states).

    ``coupling`` scales every coupling gain (1 = the paper; large values break the small-gain test).
    """
    if not isinstance(N, (int, np.integer)) or N < 1:
        raise ModelError(f"cascade: N must be an integer >= 1, got {N!r}")
    systems, couplings, specs = [], {}, {}
    A = ca.DM(CASCADE_A)
    R1 = Ellipsoid([1.5, 0.0], np.eye(2) / 0.94)
    R2 = Ellipsoid([-1.5, 0.0], np.eye(2) / 0.7)
    for i in range(1, N + 1):
        x = ca.SX.sym(f"x12_{i}", 2)
        u = ca.SX.sym(f"u1_{i}", 1)
        if i == 1:
            w = ca.SX.sym(f"w1_{i}", 1)
            f = A @ x + ca.vertcat(0, u + 0.1 * coupling * w[0])
            couplings[f"s1_{i}"] = ((f"s2_{i}", 1),)
        else:
            w = ca.SX.sym(f"w1_{i}", 2)
            f = A @ x + ca.vertcat(0, u + 0.1 * coupling * w[0] + 0.1 * coupling * w[1])
            couplings[f"s1_{i}"] = ((f"s1_{i-1}", 1), (f"s2_{i}", 1))
        systems.append(ControlSystem(f"s1_{i}", x, u, w, f, X1, U1))
        specs[f"s1_{i}"] = _spec(X1, R1)
        x = ca.SX.sym(f"x34_{i}", 2)
        u = ca.SX.sym(f"u2_{i}", 1)
        w = ca.SX.sym(f"w2_{i}", 1)
        f = A @ x + ca.vertcat(0, u + 0.3 * coupling * w[0])
        couplings[f"s2_{i}"] = ((f"s1_{i}", 1),)
        systems.append(ControlSystem(f"s2_{i}", x, u, w, f, X2, U2))
        specs[f"s2_{i}"] = _spec(X2, R2)
    return Network(tuple(systems), couplings, specs)
