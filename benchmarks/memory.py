"""Predicted against measured memory, per stage, of a whole run (abstraction.memory).

    python benchmarks/memory.py [MODEL] [--tau T] [--json]

MODEL as for ``dbsynth run`` (default: the paper's cascade).  Each stage's peak resident set is
measured with ``/proc/self/clear_refs`` (reset the high-water mark, run the stage, read VmHWM) and
printed beside :func:`abstraction.memory.plan_memory`'s prediction, made before any abstraction.
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from abstraction import closedloop, memory, pipeline  # noqa: E402
from abstraction.cli import load_model  # noqa: E402


def _reset_peak() -> None:
    with open("/proc/self/clear_refs", "w") as fh:
        fh.write("5")


def measure(model: str | None, tau: float | None = None, runs: int = 20, pairs: int | None = None) -> dict:
    """Run the pipeline on ``model`` (no report) and return per-stage predicted/measured peaks (bytes)."""
    from designer.tuning import TuningOptions

    net = load_model(model, pairs)
    measured: dict[str, int] = {}
    plan_box: dict = {}
    current = {"name": None}

    def wrap(mod, fname, stage):
        f = getattr(mod, fname)

        @functools.wraps(f)
        def g(*a, **k):
            _reset_peak()
            out = f(*a, **k)
            key = f"{stage} {current['name']}" if current["name"] and stage in ("abstraction", "tube", "synthesis") \
                else stage
            measured[key] = max(measured.get(key, 0), memory.peak_rss())
            return out
        setattr(mod, fname, g)

    orig_build = closedloop._build_local

    def build(network, design, i, *a, **k):
        current["name"] = network.names[i]
        if not plan_box:
            plan_box["plan"] = memory.plan_memory(network, design, runs=runs, report=False)
        return orig_build(network, design, i, *a, **k)

    closedloop._build_local = build
    wrap(closedloop, "abstract", "abstraction")
    wrap(closedloop, "intersample_allowed", "tube")
    wrap(closedloop, "solve_reach_avoid", "synthesis")
    wrap(pipeline, "simulate", "simulation")
    opts = pipeline.RunOptions(runs=runs, tuning=TuningOptions(tau_range=(tau, tau)) if tau else TuningOptions())
    t0 = time.perf_counter()
    # the plan is made for the first design the loop builds; a retry re-plans (measured stages of the
    # last design win, so compare against the plan of the last design)
    orig_synth = closedloop.synthesize_network

    def synth(network, design, **k):
        plan_box["plan"] = memory.plan_memory(network, design, runs=runs, report=False)
        measured.clear()
        return orig_synth(network, design, **k)

    pipeline.synthesize_network = synth
    pipeline.run(net, options=opts)
    plan = plan_box["plan"]
    rows = {k: {"predicted": int(plan.stages[k]), "measured": int(v)} for k, v in measured.items()
            if k in plan.stages}
    return {"model": model or "cascade", "seconds": time.perf_counter() - t0, "stages": rows,
            "predicted_peak": plan.peak, "measured_peak": max(v for v in measured.values()),
            "plan": plan.to_dict()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model", nargs="?")
    ap.add_argument("--tau", type=float)
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--pairs", type=int, help="the cascade with this many pairs (no MODEL)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    r = measure(a.model, a.tau, a.runs, a.pairs)
    if a.json:
        print(json.dumps(r))
        return
    plan = r["plan"]
    print(f"baseline {plan['baseline'] / 2**20:.0f} MiB when planned, runtime {plan['runtime'] / 2**20:.0f} MiB")
    for name, z in r["plan"]["subsystems"].items():
        print(f"  {name}: " + ", ".join(f"{k} {v / 2**20:.0f} MiB" for k, v in z.items()
                                        if k in ("persistent", "abstraction", "tube", "synthesis")))
    print(f"{'stage':>28} {'predicted':>10} {'measured':>10} {'ratio':>6}   MiB")
    for k, v in r["stages"].items():
        print(f"{k:>28} {v['predicted'] / 2**20:10.0f} {v['measured'] / 2**20:10.0f} "
              f"{v['predicted'] / max(1, v['measured']):6.2f}")
    print(f"{'peak':>28} {r['predicted_peak'] / 2**20:10.0f} {r['measured_peak'] / 2**20:10.0f} "
          f"{r['predicted_peak'] / r['measured_peak']:6.2f}   ({r['seconds']:.1f} s)")


if __name__ == "__main__":
    main()
