"""A ring of four rooms (1-D heat balance, a different loss per room, time in minutes)."""

import casadi as ca

from designer import Box, BoxSet, ControlSystem, Network, ReachAvoid, Safety


def _ring(k=4):
    systems, couplings = [], {}
    for i in range(k):
        name = f"room{i}"
        x, u, w = ca.SX.sym("T"), ca.SX.sym("u"), ca.SX.sym("w", 2)
        ae = 0.01 * (1 + 0.2 * i)
        f = ae * (10 - x) + 0.01 * u * (55 - x) + 0.01 * (w[0] - x) + 0.01 * (w[1] - x)
        systems.append(ControlSystem(name, x, u, w, f, Box([16.0], [26.0]), Box([0.0], [1.0])))
        couplings[name] = ((f"room{(i - 1) % k}", 0), (f"room{(i + 1) % k}", 0))
    return systems, couplings

B = BoxSet([18.0], [24.0])

def safety():
    s, c = _ring()
    return Network(tuple(s), c, {x.name: Safety(B) for x in s}, time_unit="min")

def reach_avoid():
    s, c = _ring()
    return Network(tuple(s), c, {x.name: ReachAvoid(B, B) for x in s}, time_unit="min")
