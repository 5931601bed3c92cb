"""The whole pipeline on the paper's cascade for growing N (certify → tune → synthesize → simulate).

Prints seconds per stage and the verdict; N = 10000 (40,000 states) is the issue's scale target.
Run: ``python benchmarks/cascade_scaling.py 3 100 10000``.
"""

from __future__ import annotations

import resource
import sys
import time

from abstraction.pipeline import RunOptions, run
from designer import cascade


def main(sizes) -> None:
    print(f"{'pairs':>6} {'states':>7} {'design s':>9} {'simulate s':>11} {'total s':>8} {'RSS GiB':>8}  verdict")
    for N in sizes:
        t0 = time.perf_counter()
        net = cascade(N)
        res = run(net, options=RunOptions(runs=5))
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
        print(f"{N:6d} {4 * N:7d} {res.times['design_s']:9.1f} {res.times['simulate_s']:11.1f} "
              f"{time.perf_counter() - t0:8.1f} {rss:8.2f}  {res.closed_loop.status}", flush=True)


if __name__ == "__main__":
    main([int(a) for a in sys.argv[1:]] or [3, 100])
