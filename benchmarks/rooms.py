"""Scale-out benchmark (issue 11): a ring of K *distinct* rooms, 1-D heat balance, time in minutes.

Room k has its own wall conductance a_k (to the outside at 10 °C), heater gain b_k (a heater at
55 °C), conductances c_k to its two neighbours on the ring, and its own set-point s_k; even rooms
must stay in a band around s_k (``Safety``), odd rooms must reach a narrow band around s_k while
staying in a wider one (``ReachAvoid``).  No two rooms share a certificate, a design or an
abstraction, so everything per distinct subsystem shows up at K = 10³.  ``network(K)`` is a
dbsynth MODEL::

    dbsynth run benchmarks/rooms.py:network --pairs 1000

``python benchmarks/rooms.py K [more K …]`` runs that command (``--no-cache``, a fresh process per
K, ``--workers 1``) and prints its per-stage timers, the wall and CPU seconds of the process and
the load average.
"""

from __future__ import annotations

import casadi as ca

from designer import Box, BoxSet, ControlSystem, Network, ReachAvoid, Safety

X = Box([14.0], [28.0])  # operating range of every room (°C)
U = Box([0.0], [1.0])    # heater duty cycle


def _frac(k: int, p: int) -> float:
    """A low-discrepancy value in [0, 1) (golden-ratio sequence), so that neighbouring rooms differ."""
    return (k * 0.6180339887498949 * p) % 1.0


def room_parameters(k: int) -> dict:
    """The parameters of room k (pure function of k: the network of K rooms is a prefix-stable family)."""
    return dict(a=0.008 * (1.0 + 0.75 * _frac(k, 1)),          # wall conductance to the outside (1/min)
                b=0.40 * (0.9 + 0.4 * _frac(k + 7, 3)),         # heater power at full duty (°C/min)
                c=0.004 * (1.0 + 0.5 * _frac(k + 3, 5)),        # conductance to each neighbour (1/min)
                s=20.0 + round(2.0 * _frac(k + 11, 7), 2))       # set-point (°C), 20 … 22


def network(K: int = 30, *, heater: str = "power") -> Network:
    """K distinct rooms ``room0 … room{K-1}`` on a ring (K ≥ 3 for a ring of distinct neighbours).

    ``heater="power"`` (default): the heater adds b·u °C/min (an affine room: exact flows).
    ``heater="water"``: a radiator at 55 °C, b/40·u·(55 − T) (bilinear: the nonlinear abstraction path,
    about the same gain at 15 °C)."""
    if K < 3:
        from designer.errors import UserError

        raise UserError(f"rooms.network: K = {K} rooms is too few for a ring; give K >= 3")
    systems, couplings, specs = [], {}, {}
    for k in range(K):
        p = room_parameters(k)
        T, u, w = ca.SX.sym("T"), ca.SX.sym("u"), ca.SX.sym("w", 2)
        if heater == "power":
            heat = p["b"] * u
        elif heater == "water":
            heat = p["b"] / 40.0 * u * (55.0 - T)
        else:
            from designer.errors import UserError

            raise UserError(f"rooms.network: heater = {heater!r} is not known; give 'power' or 'water'")
        f = p["a"] * (10.0 - T) + heat + p["c"] * (w[0] - T) + p["c"] * (w[1] - T)
        name = f"room{k}"
        systems.append(ControlSystem(name, T, u, w, f, X, U))
        couplings[name] = ((f"room{(k - 1) % K}", 0), (f"room{(k + 1) % K}", 0))
        s = p["s"]
        if k % 2 == 0:
            specs[name] = Safety(BoxSet([s - 3.0], [s + 3.0]))
        else:
            specs[name] = ReachAvoid(BoxSet([s - 1.0], [s + 1.0]), BoxSet([s - 4.0], [s + 4.0]))
    return Network(tuple(systems), couplings, specs, time_unit="min")


def main(Ks) -> None:
    import json
    import os
    import subprocess
    import sys
    import tempfile
    import time

    here = os.path.abspath(__file__)
    exe = os.path.join(os.path.dirname(sys.executable), "dbsynth")
    for K in Ks:
        with tempfile.TemporaryDirectory() as d:
            load0 = os.getloadavg()[0]
            t0 = time.perf_counter()
            c0 = os.times()
            r = subprocess.run([exe, "run", f"{here}:network", "--pairs", str(K), "--out", f"{d}/o", "--no-cache",
                                "--workers", "1"], capture_output=True, text=True)
            c1 = os.times()
            wall = time.perf_counter() - t0
            cpu = (c1.children_user - c0.children_user) + (c1.children_system - c0.children_system)
            print(f"K = {K}: rc {r.returncode}, {wall:.1f} s wall, {cpu:.1f} s CPU (user+sys), "
                  f"load {load0:.1f} → {os.getloadavg()[0]:.1f}")
            if r.returncode:
                print(r.stderr[-2000:])
                continue
            rep = json.loads(open(f"{d}/o/report.json").read())
            print("    " + ", ".join(f"{k[:-2]} {v:.1f}" for k, v in rep["times"].items()))
            cl = rep["closed_loop"]
            print(f"    {len(rep['abstractions'])} distinct abstractions; {cl['status'][:60]}…; "
                  f"{cl['static']['status'][:60]}…; retries: {sum('retry:' in x for x in rep['log'])}")


if __name__ == "__main__":
    import sys

    main([int(a) for a in sys.argv[1:]] or [30])
