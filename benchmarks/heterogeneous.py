"""Heterogeneous network benchmark (issue 11): ≥ 16 *distinct* 2-D subsystems, serial vs Dask, cached re-run.

The network is a ring of K damped oscillators (the paper's cascade dynamics with perturbed damping
and input gain), each coupled to its predecessor's x[1], each with its own target; no two
subsystems share a certificate or an abstraction.  ``network(K)`` is also a dbsynth MODEL::

    dbsynth run benchmarks/heterogeneous.py:network --pairs 16

``python benchmarks/heterogeneous.py [K]`` times the synthesis stage (certify and tune run once and
are shared) with ``--workers 1`` (serial, in-process) and ``--workers 2`` (a LocalCluster of two
single-threaded worker processes), then a cached re-run.  ``--whole`` times the whole ``dbsynth run``
instead (fresh processes, interleaved pairs; η capped as above or at ``--eta-max E``, or the spec's own
grids with ``--spec-grids``): ``python benchmarks/heterogeneous.py 16 3 --whole --eta-max 0.003`` is
K = 16 subsystems, 3 pairs; each pair also prints the share of CPU time the hypervisor stole (this VM's
second core is slower, for everything, while it is high), and ``--stages`` each run's stage times.
"""

from __future__ import annotations

import os
import statistics
import sys
import tempfile
import time

import casadi as ca

from designer import Box, BoxSet, Complement, ControlSystem, Ellipsoid, Intersection, Network, ReachAvoid

X = Box([-2.0, -2.0], [2.0, 2.0])
U = Box([-3.0], [3.0])
OBSTACLE = BoxSet([-0.6, -1.0], [0.2, 1.0])
TUNING = dict(tau_cap=0.3, max_inputs=41, tau_points=5, golden_steps=2)
# finer grids than the spec needs, so that each distinct subsystem's task is ≈ 1 s of work: with the
# compiled affine kernels the spec's own grids (4·10⁵ pairs each) take 0.06 s, less than a task's
# scheduling and transfer, and a comparison of executors would measure Dask's overhead alone
ETA_MAX = 0.006
REPEAT = 3


def network(K: int = 16, *, coupling: float = 0.2, shift: dict | None = None) -> Network:
    """K distinct subsystems ``r0 … r{K-1}``; ``shift={k: dx}`` moves subsystem k's target by dx along x1
    (changes that subsystem's spec only, not the design of the others)."""
    shift = shift or {}
    systems, couplings, specs = [], {}, {}
    for k in range(K):
        x, u, w = ca.SX.sym(f"x{k}", 2), ca.SX.sym(f"u{k}"), ca.SX.sym(f"w{k}")
        damp = 1.0 + 0.5 * k / max(1, K - 1)          # every subsystem differs: its own certificate
        gain = 1.0 + 0.1 * (k % 4)
        A = ca.DM([[-1.0, 1.0], [-1.0, -damp]])
        f = A @ x + ca.vertcat(0, gain * u + coupling * w)
        name = f"r{k}"
        systems.append(ControlSystem(name, x, u, w, f, X, U))
        couplings[name] = ((f"r{(k - 1) % K}", 1),)
        cx = (1.1 if k % 2 == 0 else -1.3) + shift.get(k, 0.0)
        specs[name] = ReachAvoid(Ellipsoid.ball([cx, 0.0], 0.7),
                                 Intersection((BoxSet(X.lower, X.upper), Complement(OBSTACLE))))
    return Network(tuple(systems), couplings, specs)


def _design(K: int):
    from designer.certify import certify
    from designer.tuning import TuningOptions, tune

    net = network(K)
    t0 = time.perf_counter()
    cert = certify(net)
    t1 = time.perf_counter()
    design = tune(cert, options=TuningOptions(**TUNING, eta_max=ETA_MAX))
    t2 = time.perf_counter()
    return net, design, t1 - t0, t2 - t1


def main(K: int = 16) -> None:
    from abstraction.cache import ResultCache
    from abstraction.closedloop import synthesize_network
    from abstraction.executor import close_executors

    net, design, tc, tt = _design(K)
    sizes = [design.sizes[n]["pairs"] for n in design.names]
    print(f"{K} subsystems, {len(design.distinct_rows())} distinct; certify {tc:.1f} s, tune {tt:.1f} s; "
          f"{sum(sizes):.3g} (state, input) pairs in all, τ = {design.tau:.4g}")
    times: dict[str, list[float]] = {}
    keys = {}
    # serial and warm distributed runs interleaved, REPEAT of each (this VM's speed drifts by up to 1.8×
    # between minutes: medians of interleaved runs compare like with like)
    plan = [("1", 1), ("2 (cold: starts the LocalCluster)", 2)] + [("1", 1), ("2 (warm: cluster reused)", 2)] * REPEAT
    for label, workers in plan:
        t0 = time.perf_counter()
        ctrls = synthesize_network(net, design, executor=workers)
        times.setdefault(label, []).append(time.perf_counter() - t0)
        keys[label] = [loc.controller.key for loc in ctrls.distinct]
        print(f"synthesis stage, --workers {label}: {times[label][-1]:.2f} s wall ({ctrls.stats['executor']}"
              + (f", {ctrls.stats['spilled']} results through the tmpfs spool)" if workers > 1 else ")"))
    close_executors()
    assert len({tuple(v) for v in keys.values()}) == 1, "serial and distributed controllers differ"
    med = {k: statistics.median(v) for k, v in times.items()}
    base = med["1"]
    print(f"medians: --workers 1 {base:.2f} s over {len(times['1'])} runs (range {min(times['1']):.2f}–"
          f"{max(times['1']):.2f})")
    for label in list(med)[1:]:
        print(f"ratio --workers {label} / --workers 1 (medians): {med[label] / base:.2f} (target ≤ 0.6)")
    print(f"load average during the run: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    with tempfile.TemporaryDirectory() as d:
        cache = ResultCache(d)
        t0 = time.perf_counter()
        synthesize_network(net, design, cache=cache)
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        again = synthesize_network(net, design, cache=cache)
        second = time.perf_counter() - t0
        st = again.stats["cache"]
        print(f"cache: first (all misses, writes) {first:.2f} s, re-run {second:.2f} s = {second / first:.1%} of "
              f"the first ({st['hits']} hits, {st['misses']} misses, {cache.info()['bytes'] / 2**20:.0f} MiB)")


def whole_runs(K: int = 16, pairs: int = REPEAT, *, eta_max: float | None = ETA_MAX) -> None:
    """The whole ``dbsynth run`` (certify, tune, synthesize, simulate, static check, figures) with
    ``--workers 1`` and ``--workers 2``, each in a fresh process, in ``pairs`` interleaved pairs; the
    ratio of each pair (this VM's speed drifts by up to 2× between minutes: a pair runs within one
    minute) and their median.  ``eta_max=None``: the spec's own grids (three tuning rounds)."""
    import json
    import subprocess

    def cpu_ticks():   # /proc/stat's cpu line: (all ticks, stolen ticks) — the hypervisor's share of this VM
        try:
            v = [int(t) for t in open("/proc/stat").readline().split()[1:]]
            return sum(v[:8]), v[7]
        except (OSError, IndexError, ValueError):
            return 0, 0

    here = os.path.abspath(__file__)
    exe = os.path.join(os.path.dirname(sys.executable), "dbsynth")
    ratios, stages = [], {1: [], 2: []}
    for p in range(pairs):
        wall, steal = {}, {}
        for workers in (1, 2):
            with tempfile.TemporaryDirectory() as d:
                c0 = cpu_ticks()
                t0 = time.perf_counter()
                subprocess.run([exe, "run", f"{here}:network", "--pairs", str(K), "--out", f"{d}/o", "--no-cache",
                                "--workers", str(workers), "--max-inputs", "41", "--tau", "0.02:0.3",
                                *(["--eta-max", str(eta_max)] if eta_max else [])], check=True, capture_output=True)
                wall[workers] = time.perf_counter() - t0
                c1 = cpu_ticks()
                steal[workers] = (c1[1] - c0[1]) / max(1, c1[0] - c0[0])
                stages[workers].append(json.loads(open(f"{d}/o/report.json").read())["times"])
                if "--stages" in sys.argv:   # each run's own stage times (which stage moved between runs)
                    last = stages[workers][-1]
                    print(f"  --workers {workers}: " + ", ".join(f"{k[:-2]} {v:.2f}" for k, v in last.items()
                                                             if k.endswith("_s") and k != "model_s"))
        ratios.append(wall[2] / wall[1])
        # steal: CPU time the hypervisor gave to other guests while the run wanted it (on the 2-core VM
        # this grows when both cores are busy, and the 2-worker run pays it twice at every barrier)
        print(f"pair {p + 1}: dbsynth run --workers 1 {wall[1]:.1f} s, --workers 2 {wall[2]:.1f} s wall: "
              f"{ratios[-1]:.2f} (CPU stolen by the hypervisor: {steal[1]:.0%} and {steal[2]:.0%})")
    print(f"whole run (eta_max {eta_max}): --workers 2 / --workers 1 = {statistics.median(ratios):.2f} (median of "
          f"{pairs} pairs, range {min(ratios):.2f}–{max(ratios):.2f}; target ≤ 0.6)")
    for workers in (1, 2):
        keys = [k for k in stages[workers][0] if k.endswith("_s") and k not in ("model_s",)]
        print(f"  --workers {workers} stage medians: " + ", ".join(
            f"{k[:-2]} {statistics.median(t[k] for t in stages[workers]):.2f}" for k in keys))

if __name__ == "__main__":
    argv = sys.argv[1:]
    eta = ETA_MAX
    if "--eta-max" in argv:        # another grid cap for --whole: e.g. 0.003, where the tasks dominate
        i = argv.index("--eta-max")
        eta = float(argv[i + 1])
        del argv[i:i + 2]
    args = [a for a in argv if not a.startswith("--")]
    K = int(args[0]) if args else 16
    if "--whole" in argv:          # the whole pipeline through the CLI, --workers 1 against 2
        whole_runs(K, int(args[1]) if len(args) > 1 else REPEAT, eta_max=None if "--spec-grids" in argv else eta)
    else:
        main(K)
