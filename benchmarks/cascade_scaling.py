"""The whole pipeline on the paper's cascade for growing N, seconds per stage (issue 11).

Each N runs in a fresh process (so peak RSS is that run's own), building the model, certifying
(certificates and bounds per distinct subsystem), the small-gain test, tuning, synthesis (one per
distinct subsystem), the closed-loop simulation and its static check.

Run: ``python benchmarks/cascade_scaling.py [--runs R] [--design-only] N ...``, e.g.
``python benchmarks/cascade_scaling.py --design-only 1000 10000 100000 1000000`` (model, certify,
small gain, tune) or ``python benchmarks/cascade_scaling.py --runs 5 100 1000``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

CHILD = r"""
import json, resource, sys, time
from abstraction.pipeline import RunOptions, run
from abstraction.report import stage_times
from designer import cascade
N, runs, design_only = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3] == "1"
t0 = time.perf_counter()
net = cascade(N)
net.content_key()
t_model = time.perf_counter() - t0
res = run(net, options=RunOptions(runs=runs, cache=None), stop_after="tune" if design_only else "verify")
t = {"model_s": t_model, **stage_times(res), "total_s": time.perf_counter() - t0,
     "rss_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
     "verdict": (res.closed_loop.status.split(" — ")[0] if res.closed_loop is not None else res.design.status[:60]),
     "runs": None if res.closed_loop is None else res.closed_loop.stats["runs"]}
print(json.dumps(t))
"""

STAGES = ("model_s", "certify_s", "small_gain_s", "tune_s", "synthesis_s", "simulation_s", "static_check_s")


def measure(N: int, runs: int, design_only: bool) -> dict:
    out = subprocess.run([sys.executable, "-c", CHILD, str(N), str(runs), "1" if design_only else "0"],
                         capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sizes", type=int, nargs="*", default=[3, 100])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--design-only", action="store_true")
    a = ap.parse_args(argv)
    cols = [s for s in STAGES if not (a.design_only and s in ("synthesis_s", "simulation_s", "static_check_s"))]
    print(f"{'pairs':>8} {'states':>8} " + " ".join(f"{c[:-2]:>10}" for c in cols)
          + f" {'total':>8} {'RSS GiB':>8}  verdict", flush=True)
    rows = []
    for N in a.sizes:
        r = measure(N, a.runs, a.design_only)
        rows.append({"pairs": N, **r})
        print(f"{N:8d} {4 * N:8d} " + " ".join(f"{r.get(c, float('nan')):10.2f}" for c in cols)
              + f" {r['total_s']:8.1f} {r['rss_gib']:8.2f}  {r['verdict']}", flush=True)
    return rows


if __name__ == "__main__":
    main()
