"""A 10⁶-state × 50-input abstraction (the cascade's Σ₂ on a 1000 × 1000 grid): build, tube check, reach-avoid.

Prints sizes, seconds per stage and peak RSS; the issue's budget is 24 GiB and 5 minutes.
Run: ``python benchmarks/large_abstraction.py [points_per_axis] [inputs]``.
"""

from __future__ import annotations

import resource
import sys
import time

from abstraction import (
    AbstractionOptions,
    Grid,
    abstract,
    abstract_spec,
    intersample_allowed,
    predict_size,
    solve_reach_avoid,
)
from designer import cascade


def vm(key: str = "VmHWM") -> float:
    """This process's peak (VmHWM) or current (VmRSS) resident memory in GiB."""
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(key + ":"):
                return int(line.split()[1]) / 2**20
    return float("nan")


def main(k: int = 1000, m: int = 50) -> dict:
    net = cascade(1)
    name = "s2_1"
    s, spec, W = net[name], net.specs[name], net.W(name)
    # spacing width/k on a symmetric box: k + 1 grid points per axis (the multiples of the spacing)
    eta = (s.X.upper[0] - s.X.lower[0]) / (2 * k)
    omega = (s.U.upper[0] - s.U.lower[0]) / (2 * m)
    states = Grid.from_box(s.X.lower, s.X.upper, eta)
    inputs = Grid.from_box(s.U.lower, s.U.upper, omega)
    tau, eps = 0.05, 0.2
    pred = predict_size(states, inputs)
    print(f"grid {states.shape} = {states.size} states × {inputs.size} inputs = {pred['pairs']:.3g} pairs; "
          f"predicted: post arrays {pred['post_bytes'] / 2**20:.0f} MiB, synthesis work arrays "
          f"{pred['synthesis_bytes'] / 2**20:.0f} MiB")
    t0 = time.perf_counter()
    c0 = time.process_time()
    ab = abstract(s, states, inputs, tau=tau, w_lower=W.lower, w_upper=W.upper,
                  options=AbstractionOptions(coupling="robust"))
    t1 = time.perf_counter()
    c1, m1 = time.process_time(), vm()
    allowed = intersample_allowed(s, states, inputs, tau=tau, epsilon=eps, safe=spec.safe, w_lower=W.lower,
                                  w_upper=W.upper)
    asp = abstract_spec(states, spec, epsilon=eps)
    t2 = time.perf_counter()
    c2, m2 = time.process_time(), vm()
    ctrl = solve_reach_avoid(ab, asp.target, asp.safe, allowed=allowed)
    t3 = time.perf_counter()
    c3, m3 = time.process_time(), vm()
    trans = ab.transition_count()
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    print(f"transitions   {trans:.4g}")
    print(f"abstraction s {t1 - t0:.1f} wall, {c1 - c0:.1f} CPU; peak so far {m1:.2f} GiB")
    print(f"tube check s  {t2 - t1:.1f} wall, {c2 - c1:.1f} CPU; peak so far {m2:.2f} GiB  "
          f"(allowed {allowed.mean():.2%})")
    st = ctrl.stats
    print(f"synthesis s   {t3 - t2:.1f} wall, {c3 - c2:.1f} CPU; peak so far {m3:.2f} GiB  ({st['layers']} layers, "
          f"{st['safety_iterations']} states removed by the safety worklist)")
    print(f"winning       {ctrl.domain_size} of {states.size}")
    print(f"total s       {t3 - t0:.1f}")
    print(f"peak RSS GiB  {rss:.2f}")
    return {"states": states.size, "inputs": inputs.size, "seconds": t3 - t0, "rss_gib": rss,
            "winning": ctrl.domain_size}


if __name__ == "__main__":
    main(*(int(a) for a in sys.argv[1:3]))
