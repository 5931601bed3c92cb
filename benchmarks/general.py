"""General-path benchmark (issue 10): no axis is translation-invariant.

The SCOTS v0.2 DC-DC boost converter: 2-D switched affine dynamics with two modes written the natural
way (``if_else(u == 1, f1, f2)``), a user growth bound with RK4 centres (SCOTS' own recipe), and the
safety game □[1.15, 1.55]×[5.45, 5.85].  The state grid has ≈ 6.4·10⁵ cells.

Prints the sizes, the time of each phase, the winning count and the peak RSS of this process; with
``--repeat K`` it re-runs itself K times in fresh processes and prints the median wall time
(whole process, imports included) and the peak RSS.
"""

from __future__ import annotations

import resource
import statistics
import subprocess
import sys
import time

T_START = time.perf_counter()

import casadi as ca  # noqa: E402
import numpy as np  # noqa: E402

from abstraction import AbstractionOptions, Grid, abstract, cell_mask, solve_safety  # noqa: E402
from designer import BoxSet, ControlSystem  # noqa: E402

TAU = 0.5
XC, XL, RC, RL, R0, VS = 70.0, 3.0, 0.005, 0.05, 1.0, 1.0
A1 = np.array([[-RL / XL, 0.0], [0.0, -1 / XC / (R0 + RC)]])
# SCOTS scales the capacitor voltage by 5 (x₂ ∈ [4.95, 5.95]): hence the factors 1/5 and 5
A2 = np.array([[-(RL + R0 * RC / (R0 + RC)) / XL, -R0 / (R0 + RC) / XL / 5],
               [5 * R0 / (R0 + RC) / XC, -1 / XC / (R0 + RC)]])
B = np.array([VS / XL, 0.0])


def converter() -> ControlSystem:
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u")
    f1 = ca.DM(A1) @ x + ca.DM(B)
    f2 = ca.DM(A2) @ x + ca.DM(B)
    return ControlSystem("dcdc", x, u, ca.SX(0, 1), ca.if_else(u == 1, f1, f2), ([0.649, 4.949], [1.65, 5.95]),
                         ([1], [2]))


def _metzler(A):
    L = np.abs(A)
    np.fill_diagonal(L, np.diag(A))
    return L


def growth(r, u, tau):
    """SCOTS' growth bound r' = e^{Lτ} r with L the Metzler majorant of the mode's A."""
    from scipy.linalg import expm

    G1, G2 = expm(_metzler(A1) * tau), expm(_metzler(A2) * tau)
    mode1 = (u[:, 0] == 1)[:, None]
    return np.where(mode1, r @ G1.T, r @ G2.T)


def run() -> dict:
    t0 = time.perf_counter()
    sysm = converter()
    states = Grid.from_box([0.649, 4.949], [1.65, 5.95], 6.25e-4)  # cell width 1.25e-3: ≈ 801² cells
    inputs = Grid.from_box([1], [2], 0.5)
    opts = AbstractionOptions(relation="growth", integrator="rk4", substeps=5, growth_bound=growth)
    ab = abstract(sysm, states, inputs, tau=TAU, options=opts)
    t1 = time.perf_counter()
    safe = cell_mask(states, BoxSet([1.15, 5.45], [1.55, 5.85]), mode="inside", radius=states.eta)
    t2 = time.perf_counter()
    ctrl = solve_safety(ab, safe)
    t3 = time.perf_counter()
    return {"states": states.size, "inputs": inputs.size, "transitions": ab.transition_count(),
            "winning": ctrl.domain_size, "abstraction_s": t1 - t0, "spec_s": t2 - t1, "synthesis_s": t3 - t2,
            "import_s": t0 - T_START, "total_s": time.perf_counter() - T_START,
            "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


if __name__ == "__main__":
    if "--repeat" in sys.argv:
        k = int(sys.argv[sys.argv.index("--repeat") + 1])
        walls, rss = [], []
        for _ in range(k):
            t = time.perf_counter()
            out = subprocess.run([sys.executable, __file__], capture_output=True, text=True, check=True).stdout
            walls.append(time.perf_counter() - t)
            rss.append(float(out.split("peak_rss_mib")[1].split()[1]))
        print(out.strip())
        print(f"whole process over {k} runs: median wall {statistics.median(walls):.2f} s "
              f"(min {min(walls):.2f}), peak RSS {max(rss):.0f} MiB")
    else:
        for key, v in run().items():
            print(f"{key:>14} {v:.4g}" if isinstance(v, float) else f"{key:>14} {v}")
