"""SCOTS v0.2 vehicle reach-avoid (../shared/benchmarks/vehicle.md): growth-bound abstraction + reach game.

Prints states, inputs, transitions, winning states, abstraction and synthesis seconds (the first call
also loads the cached kernel's machine code, abstraction._native; a second, warm call is timed too),
the synthesis time as a ratio to one numpy pass over the transition array, and peak RSS.  Run under
``/usr/bin/time -v python benchmarks/vehicle.py`` for whole-process figures.
``--derived`` also builds the model-derived (sound, interval-bound) growth bound and reports its sizes.
"""

from __future__ import annotations

import resource
import sys
import time

import casadi as ca
import numpy as np

from abstraction import AbstractionOptions, Grid, abstract, cell_mask, solve_reach
from designer import BoxSet, ControlSystem, Union

TAU = 0.3
OBSTACLES = [((1, 1.2), (0, 9)), ((2.2, 2.4), (0, 5)), ((2.2, 2.4), (6, 10)), ((3.4, 3.6), (0, 9)),
             ((4.6, 4.8), (1, 10)), ((5.8, 6), (0, 6)), ((5.8, 6), (7, 10)), ((7, 7.2), (1, 10)),
             ((8.2, 8.4), (0, 8.5)), ((8.4, 9.3), (8.3, 8.5)), ((9.3, 10), (7.1, 7.3)), ((8.4, 9.3), (5.9, 6.1)),
             ((9.3, 10), (4.7, 4.9)), ((8.4, 9.3), (3.5, 3.7)), ((9.3, 10), (2.3, 2.5))]


def vehicle() -> ControlSystem:
    x, u = ca.SX.sym("x", 3), ca.SX.sym("u", 2)
    beta = ca.atan(ca.tan(u[1]) / 2)
    f = ca.vertcat(u[0] * ca.cos(beta + x[2]) / ca.cos(beta), u[0] * ca.sin(beta + x[2]) / ca.cos(beta),
                   u[0] * ca.tan(u[1]))
    return ControlSystem("vehicle", x, u, ca.SX(0, 1), f, ([0, 0, -3.5], [10, 10, 3.5]), ([-1, -1], [1, 1]))


def reference_growth(r, u, tau):
    """The benchmark's closed-form growth bound (r₃ unchanged)."""
    c = np.abs(u[:, 0]) * np.sqrt(np.tan(u[:, 1]) ** 2 / 4 + 1)
    out = r.copy()
    out[:, 0] += c * r[:, 2] * tau
    out[:, 1] += c * r[:, 2] * tau
    return out


def run(derived: bool = False) -> dict:
    t0 = time.perf_counter()
    sysm = vehicle()
    states = Grid.from_box([0, 0, -3.5], [10, 10, 3.5], 0.1)
    inputs = Grid.from_box([-1, -1], [1, 1], 0.15)
    opts = AbstractionOptions(relation="growth", integrator="rk4", substeps=10, growth_bound=reference_growth)
    ab = abstract(sysm, states, inputs, tau=TAU, options=opts)
    obstacle = Union(tuple(BoxSet([a[0], b[0], -10], [a[1], b[1], 10]) for a, b in OBSTACLES))
    avoid = cell_mask(states, obstacle, mode="touch", radius=states.eta + 1e-10)
    target = cell_mask(states, BoxSet([9, 0, -10], [9.5, 0.5, 10]), mode="inside", radius=states.eta)
    t1 = time.perf_counter()
    ctrl = solve_reach(ab, target, avoid=avoid)
    t2 = time.perf_counter()
    # once more: the first call also loads the kernel's cached machine code (a shared library, ≈ 1 ms)
    tw = time.perf_counter()
    solve_reach(ab, target, avoid=avoid)
    t_warm = time.perf_counter() - tw
    # transitions: Σ post sizes over allowed pairs of non-avoided states
    transitions = ab.transition_count(~avoid)
    # one numpy pass over a transition array of that length (int32 targets), timed in 4M-entry blocks so the
    # measurement itself does not inflate the peak RSS
    block = np.ones(1 << 22, np.int32)
    tp = time.perf_counter()
    for _ in range(transitions // block.size):
        block.sum()
    block[: transitions % block.size].sum()
    t_pass = time.perf_counter() - tp
    out = {"states": states.size, "inputs": inputs.size, "transitions": transitions,
           "winning": ctrl.domain_size, "abstraction_s": t1 - t0, "synthesis_s": t2 - t1,
           "pass_s": t_pass, "layers": ctrl.stats["layers"], "synthesis_warm_s": t_warm}
    if derived:
        td = time.perf_counter()
        abd = abstract(sysm, states, inputs, tau=TAU, options=AbstractionOptions(relation="growth", substeps=20))
        cd = solve_reach(abd, target, avoid=avoid)
        out["derived"] = {"transitions": abd.transition_count(~avoid), "winning": cd.domain_size,
                          "seconds": time.perf_counter() - td}
    return out


def main() -> None:
    r = run(derived="--derived" in sys.argv)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    cpu = time.process_time()
    print(f"states        {r['states']}")
    print(f"inputs        {r['inputs']}")
    print(f"transitions   {r['transitions']}")
    print(f"winning       {r['winning']}")
    print(f"abstraction s {r['abstraction_s']:.3f}")
    print(f"synthesis s   {r['synthesis_s']:.3f} first call (incl. loading the compiled kernel), "
          f"{r['synthesis_warm_s']:.3f} warm ({r['layers']} layers)")
    warm, first = r["synthesis_warm_s"] / r["pass_s"], r["synthesis_s"] / r["pass_s"]
    print(f"ratio         {warm:.1f}× (warm) / {first:.1f}× (first) one numpy pass over the "
          f"{r['transitions']}-entry transition array ({r['pass_s'] * 1e3:.1f} ms)")
    if "derived" in r:
        d = r["derived"]
        print(f"derived growth bound (interval-sound): transitions {d['transitions']}, winning {d['winning']}, "
              f"{d['seconds']:.2f} s")
    print(f"peak RSS MiB  {rss:.0f}")
    print(f"process CPU s {cpu:.2f} (imports included)")


if __name__ == "__main__":
    main()
