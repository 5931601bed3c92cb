"""A heterogeneous *nonlinear* network: a ring of K Duffing oscillators, each with its own damping,
cubic stiffness and input gain, coupled to its successor's position, each with the README's
reach-avoid spec.  Every subsystem has its own coefficients, but they share one model *shape*, so
they share the compiled kernels (``abstraction._codegen``: the coefficients are kernel parameters)::

    dbsynth run benchmarks/duffing_ring.py:network --pairs 6

``python benchmarks/duffing_ring.py [K]`` runs that in a fresh process (``--no-cache``, kernels as
cached) and prints the wall time, the peak memory and the stage times.
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import tempfile
import time

import casadi as ca

from designer import Box, ControlSystem, Network
from designer.spec import BoxSet, Ellipsoid, ReachAvoid


def network(K: int = 6) -> Network:
    """K Duffing oscillators ``d0 … d{K-1}``: ẍ = −x − d·ẋ − a·x³ + g·u + 0.2·w, w the next one's x."""
    systems, couplings, specs = [], {}, {}
    safe = BoxSet([-1.9, -1.9], [1.9, 1.9]) & ~BoxSet([0.4, -0.3], [0.9, 0.3])
    for k in range(K):
        x, u, w = ca.SX.sym("x", 2), ca.SX.sym("u"), ca.SX.sym("w")
        d, a, g = 0.5 + 0.05 * k, 0.3 - 0.02 * k, 1.0 + 0.03 * k
        f = ca.vertcat(x[1], -x[0] - d * x[1] - a * x[0] ** 3 + g * u + 0.2 * w)
        name = f"duff{k}"
        systems.append(ControlSystem(name, x, u, w, f, X=Box([-2, -2], [2, 2]), U=Box([-1.5], [1.5])))
        couplings[name] = ((f"duff{(k + 1) % K}", 0),)
        specs[name] = ReachAvoid(target=Ellipsoid.ball([1.2, 0], 0.5), safe=safe)
    return Network(tuple(systems), couplings, specs)


def main(K: int = 6) -> None:
    exe = os.path.join(os.path.dirname(sys.executable), "dbsynth")
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        r = subprocess.run([exe, "run", f"{os.path.abspath(__file__)}:network", "--pairs", str(K), "--out",
                            f"{d}/o", "--no-cache"], capture_output=True, text=True)
        wall = time.perf_counter() - t0
        if r.returncode != 0:
            sys.exit(f"dbsynth run failed ({r.returncode}): {r.stderr.strip().splitlines()[-1]}")
        peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
        times = json.loads(open(f"{d}/o/report.json").read())["times"]
        holds = "all specs hold" in r.stdout
    print(f"{K} Duffing oscillators: {wall:.1f} s wall, peak {peak:.0f} MiB, all specs hold: {holds}")
    print("  " + ", ".join(f"{k[:-2]} {v:.2f}" for k, v in times.items() if k.endswith("_s")))


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 6)
