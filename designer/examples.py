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

__all__ = ["cascade", "CASCADE_A", "CASCADE_MODEL", "mixed_specs_cascade"]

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

    The network has three distinct subsystems (Σ_{1,1} with one coupling input, Σ_{1,i≥2} with two,
    Σ_{2,i}); each is built once as a template and copied with :meth:`ControlSystem.renamed`, and the
    two specs are shared objects — building 10⁶ pairs costs seconds, not the ~1 ms of CasADi work per
    system that a fresh ControlSystem takes.
    """
    if not isinstance(N, (int, np.integer)) or N < 1:
        raise ModelError(f"cascade: N must be an integer >= 1, got {N!r}")
    N = int(N)
    A = ca.DM(CASCADE_A)
    spec1 = _spec(X1, Ellipsoid([1.5, 0.0], np.eye(2) / 0.94))
    spec2 = _spec(X2, Ellipsoid([-1.5, 0.0], np.eye(2) / 0.7))
    x, u, w = ca.SX.sym("x12_1", 2), ca.SX.sym("u1_1", 1), ca.SX.sym("w1_1", 1)
    first = ControlSystem("s1_1", x, u, w, A @ x + ca.vertcat(0, u + 0.1 * coupling * w[0]), X1, U1)
    x, u, w = ca.SX.sym("x12", 2), ca.SX.sym("u1", 1), ca.SX.sym("w1", 2)
    chain = ControlSystem("s1_2", x, u, w, A @ x + ca.vertcat(0, u + 0.1 * coupling * w[0]
                                                                + 0.1 * coupling * w[1]), X1, U1)
    x, u, w = ca.SX.sym("x34", 2), ca.SX.sym("u2", 1), ca.SX.sym("w2", 1)
    second = ControlSystem("s2_1", x, u, w, A @ x + ca.vertcat(0, u + 0.3 * coupling * w[0]), X2, U2)
    systems, couplings, specs = [], {}, {}
    for i in range(1, N + 1):
        a, b = f"s1_{i}", f"s2_{i}"
        systems.append(first if i == 1 else chain if i == 2 else chain.renamed(a))
        couplings[a] = ((b, 1),) if i == 1 else ((f"s1_{i-1}", 1), (b, 1))
        systems.append(second if i == 1 else second.renamed(b))
        couplings[b] = ((a, 1),)
        specs[a], specs[b] = spec1, spec2
    return Network(tuple(systems), couplings, specs)


def mixed_specs_cascade(coupling: float = 1.0) -> Network:
    """The paper's cascade with N = 2 and a different spec type per subsystem (issue 9):

    * ``s1_1`` patrols two regions, □◇a ∧ □◇b, avoiding the obstacle (:class:`Recurrence`);
    * ``s2_1`` safety only, □B (:class:`Safety`);
    * ``s1_2`` the sequence ``F (a & F b)`` (:class:`LTL`), avoiding the obstacle;
    * ``s2_2`` reach and stay, ◇□R ∧ □B (:class:`ReachStay`), in the paper's ellipse moved to (−1.5, −1.5).

    a is the paper's ellipse R₁, b a box in the upper right of X'₁; regions are visited at sampling
    instants, the obstacle is avoided in dense time.
    """
    from .spec import LTL, ReachStay, Recurrence, Safety

    net = cascade(2, coupling=coupling)
    a = Ellipsoid([1.5, 0.0], np.eye(2) / 0.94)
    b = BoxSet([1.6, 1.6], [2.8, 2.8])
    safe1 = Intersection((BoxSet(X1.lower, X1.upper), Complement(OBSTACLE)))
    safe2 = Intersection((BoxSet(X2.lower, X2.upper), Complement(OBSTACLE)))
    specs = {"s1_1": Recurrence(targets=(a, b), safe=safe1),
             "s2_1": Safety(safe=safe2),
             "s1_2": LTL("F (a & F b)", regions={"a": a, "b": b}, safe=safe1),
             # the stay set must hold an equilibrium: (−1.5, −1.5) with u2 = −3 − 0.3w ∈ U2 for every w in
             # X'; in the paper's ellipse around (−1.5, 0) ẋ₃ = −x₃ + x₄ ≥ 1.5 − √(2·0.7) > 0, no one stays
             "s2_2": ReachStay(target=Ellipsoid([-1.5, -1.5], np.eye(2) / 0.7), safe=safe2)}
    return Network(net.systems, net.couplings, specs)
