"""A 10⁶-state × 51-input abstraction (the cascade's Σ₂ on a 1001 × 1001 grid): build, tube check, reach-avoid.

Prints sizes, wall and CPU seconds per stage and peak RSS (issue 10's budget: ≤ 20 s, ≤ 1.5 GiB).  At
the default size the counts are checked against the ones recorded before the affine path was
compiled (transitions, allowed pairs, winning states): a faster run must compute the same thing.
Run: ``python benchmarks/large_abstraction.py [points_per_axis] [inputs]``; ``NUMBA_NUM_THREADS=1``
runs the compiled kernels on one thread.
"""

from __future__ import annotations

import resource
import sys
import time

T_START, C_START = time.perf_counter(), time.process_time()

from abstraction import (  # noqa: E402 - the import time is part of the figures
    AbstractionOptions,
    Grid,
    abstract,
    abstract_spec,
    intersample_allowed,
    predict_size,
    solve_reach_avoid,
)
from designer import cascade  # noqa: E402

# recorded with the numpy engine (commit 263f6de) at the default size: the compiled kernels must agree
EXPECTED = {(1000, 50): {"transitions": 785229547, "allowed": 38874272, "winning": 775549}}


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
    imports = (t0 - T_START, c0 - C_START)
    ab = abstract(s, states, inputs, tau=tau, w_lower=W.lower, w_upper=W.upper,
                  options=AbstractionOptions(coupling="robust"))
    t1 = time.perf_counter()
    c1, m1 = time.process_time(), vm()
    allowed = intersample_allowed(s, states, inputs, tau=tau, epsilon=eps, safe=spec.safe, w_lower=W.lower,
                                  w_upper=W.upper)
    t2 = time.perf_counter()
    c2, m2 = time.process_time(), vm()
    asp = abstract_spec(states, spec, epsilon=eps)
    t3 = time.perf_counter()
    c3 = time.process_time()
    ctrl = solve_reach_avoid(ab, asp.target, asp.safe, allowed=allowed)
    t4 = time.perf_counter()
    c4, m4 = time.process_time(), vm()
    trans = ab.transition_count()
    t5 = time.perf_counter()
    c5 = time.process_time()
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    n_allowed = int(allowed.sum())
    print(f"imports s     {imports[0]:.2f} wall, {imports[1]:.2f} CPU (with the model)")
    print(f"abstraction s {t1 - t0:.2f} wall, {c1 - c0:.2f} CPU; peak so far {m1:.2f} GiB  ({ab.stats['engine']})")
    print(f"tube check s  {t2 - t1:.2f} wall, {c2 - c1:.2f} CPU; peak so far {m2:.2f} GiB  "
          f"(allowed {n_allowed} = {n_allowed / allowed.size:.2%})")
    print(f"spec masks s  {t3 - t2:.2f} wall, {c3 - c2:.2f} CPU")
    st = ctrl.stats
    print(f"synthesis s   {t4 - t3:.2f} wall, {c4 - c3:.2f} CPU; peak so far {m4:.2f} GiB  ({st['layers']} layers, "
          f"{st['safety_iterations']} states removed by the safety worklist)")
    print(f"count s       {t5 - t4:.2f} wall, {c5 - c4:.2f} CPU  (transitions {trans})")
    print(f"winning       {ctrl.domain_size} of {states.size}")
    print(f"total s       {t5 - T_START:.2f} wall, {c5 - C_START:.2f} CPU (whole process: imports to the count)")
    print(f"peak RSS GiB  {rss:.2f}")
    got = {"transitions": trans, "allowed": n_allowed, "winning": int(ctrl.domain_size)}
    want = EXPECTED.get((k, m))
    if want is not None:
        assert got == want, f"counts changed: {got} != recorded {want}"
        print("counts        as recorded (transitions, allowed pairs, winning states)")
    return {"states": states.size, "inputs": inputs.size, "seconds": t5 - T_START, "cpu": c5 - C_START,
            "rss_gib": rss, **got}


if __name__ == "__main__":
    main(*(int(a) for a in sys.argv[1:3]))
