r"""Predicted peak memory of a whole run, before anything is built (issue: refuse before the work).

The process's resident set during :func:`abstraction.pipeline.run` is

    RSS(t) ≈ baseline + runtime + Σ_{distinct built so far} persistent_i + transient(current stage),

where *baseline* is the RSS when the plan is made (interpreter, imports, model, certificates),
*runtime* what the later stages load once (the compiled kernels, plotting), *persistent_i* the arrays a
distinct subsystem keeps until the end (posts, the inter-sample mask, the controller) and *transient*
the working set of the stage that runs (abstraction chunks, tube chunks, synthesis work arrays, the
simulation, the static check).  Every term is counted from the array shapes the code allocates
(:mod:`abstraction.transitions`, :mod:`abstraction.intersample`, :mod:`abstraction.synthesis`,
:mod:`abstraction._kernels`); the per-element factors of the chunked numpy stages (how many
temporaries of one chunk's size are alive at once) were measured with ``/proc/self/clear_refs``
(``benchmarks/memory.py`` prints predicted against measured per stage).  The prediction is held to
within 1.5× of the measured peak by ``tests/abstraction/test_memory.py``.

The compiled synthesis keeps a constant number of bytes per (state, input) pair — the safety pass
lists each pair once under its post's corner instead of one reverse edge per transition — so the
transition count (``transitions``, kept in the plan for the report) no longer enters the prediction.
"""

from __future__ import annotations

import importlib.util
import os
from dataclasses import dataclass, field

import numpy as np

from designer.errors import format_bytes

from ._native import num_threads
from .grid import Grid, SizeError
from .intersample import NUMPY_CHUNK_PAIRS

__all__ = ["MemoryPlan", "plan_memory", "check_budget", "current_rss", "peak_rss", "subsystem_bytes"]

_MiB = 2**20
# measured once-per-process costs of later stages (numba kernels loaded from cache, LLVM on a miss;
# matplotlib with its Agg backend and the figures)
_RUNTIME = 40 * _MiB
_REPORT = 70 * _MiB
_COMPILE = 40 * _MiB
_HAVE_NUMBA = importlib.util.find_spec("numba") is not None
# numpy temporaries alive at once per pair of a chunk, in float64 words per state axis (measured)
_ABSTRACT_AFFINE = 6
_ABSTRACT_NONLINEAR = 40      # + the vector field's work arrays (one per CasADi instruction, see below)
_TUBE_AFFINE = 3
_TUBE_NONLINEAR = 8           # + 2·K sub-step boxes


def _status_kb(key: str) -> int:
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith(key):
                    return int(line.split()[1]) * 1024
    except OSError:  # pragma: no cover - not Linux
        pass
    return 0


def current_rss() -> int:
    """Resident set size of this process now (bytes; 0 where /proc is unavailable)."""
    return _status_kb("VmRSS")


def peak_rss() -> int:
    """Peak resident set size of this process so far (VmHWM, bytes)."""
    return _status_kb("VmHWM")


def _slices(system, states: Grid) -> int:
    rel = ~system.depends_on_state()
    return int(np.prod([s for s, r in zip(states.shape, rel) if not r], dtype=np.int64))


def _instructions(system) -> int:
    try:
        return int(system.fn.n_instructions())
    except Exception:  # pragma: no cover - CasADi without the call
        return 64


def subsystem_bytes(system, states: Grid, inputs: Grid, *, transitions: float, chunk_pairs: int = 1 << 21,
                    substeps: int = 10) -> dict:
    """Bytes per stage of one distinct subsystem: ``persistent`` (kept to the end) and the transient
    ``abstraction``, ``tube`` and ``synthesis`` working sets (see the module docstring)."""
    S, M, n = states.size, inputs.size, states.dim
    L = _slices(system, states)
    b = 2 if max(states.shape) < 2**15 - 1 else 4
    LM, P = L * M, S * M
    persistent = (2 * LM * n * b + LM            # posts lo/hi and valid
                  + P                            # the inter-sample mask
                  + 2 * S                        # abstract target / safe masks
                  + S * (1 + 4 + 4 + 1 + 4) + S * ((M + 7) // 8))   # the controller's arrays
    if system.is_affine:
        # the compiled affine post (abstraction._affine_kernels) writes the boxes in place: a chunk holds
        # only its sources' indices, coordinates and XΦᵀ (3 words per source and axis), not the numpy
        # path's pairs × n temporaries (charged for the cascade's s2 when compiled, they were 192 MiB
        # never allocated: 441 MiB planned against 205 measured).  The tube test may still take the
        # numpy path (a safe set without a compiled box program): charged as such
        if _HAVE_NUMBA:
            abstraction = max(1, chunk_pairs // max(M, 1)) * n * 8 * 3
        else:
            abstraction = min(LM, chunk_pairs) * n * 8 * _ABSTRACT_AFFINE
        # (the numpy test works on chunks of intersample.NUMPY_CHUNK_PAIRS, the compiled one in place)
        tube = min(P, chunk_pairs, NUMPY_CHUNK_PAIRS) * n * 8 * _TUBE_AFFINE
    elif _HAVE_NUMBA:  # the fused kernel of abstraction._codegen: blocks of 128 sources per thread, and
        # LLVM's working set when the model's kernel is compiled (a cache miss)
        abstraction = _COMPILE + 128 * M * n * 8 * 8 * (os.cpu_count() or 1)
        ckt = min(P, min(chunk_pairs, 1 << 18))
        tube = ckt * 8 * (n * (_TUBE_NONLINEAR + 2 * substeps) + _instructions(system))
    else:
        ck = min(LM, min(chunk_pairs, 1 << 18))
        abstraction = ck * 8 * (n * _ABSTRACT_NONLINEAR + _instructions(system))
        ckt = min(P, min(chunk_pairs, 1 << 18))
        tube = ckt * 8 * (n * (_TUBE_NONLINEAR + 2 * substeps) + _instructions(system))
    # synthesis, compiled engine (abstraction._kernels): the safety pass keeps the alive mask (1 byte per
    # pair), each alive pair listed once under its post's lower corner (4 bytes) plus exact reverse edges
    # for the rare very wide posts, and per-state pointers, counts and a queue; then the reach worklist,
    # with the alive mask still held: a next pointer (4 bytes) and the odometer's widths and offsets
    # (n bytes each) per pair, and per state its watch head, queue, steps, choice and admissible bits.
    # numpy engine: the summed-area tester (2ⁿ corner offsets, volume, admissibility per slice pair, the
    # int32 copies of the posts while it is set up) and the same masks
    if _HAVE_NUMBA:
        # per thread of the alive pass and the fill, int32 + int64 pointer rows; then the merged ones
        T = num_threads() if P >= 1 << 21 else 1
        safety = P + 4 * P + 12 * (S + 2) * (T + 1) + 12 * S
        reach = P + P * (4 + 2 * n) + 25 * S + S * ((M + 7) // 8)
        synthesis = max(safety, reach)
    else:
        tester = LM * (4 * 2**n + 4 + 1) + 2 * LM * n * 4 + 4 * (S + 2**n)
        synthesis = tester + P * (4 + 2 * n) + 16 * S + P
    return {"states": S, "inputs": M, "slices": L, "transitions": float(transitions), "persistent": persistent,
            "abstraction": abstraction, "tube": tube, "synthesis": int(synthesis)}


@dataclass(frozen=True)
class MemoryPlan:
    """Predicted resident set per stage of a run (bytes); ``peak`` is the largest, at ``peak_stage``."""

    baseline: int
    runtime: int
    subsystems: dict
    stages: dict
    peak: int
    peak_stage: str
    stats: dict = field(default_factory=dict)

    @property
    def status(self) -> str:
        return (f"predicted peak {self.peak / _MiB:.0f} MiB at {self.peak_stage} (baseline "
                f"{self.baseline / _MiB:.0f} MiB now)")

    def table(self) -> str:
        hdr = f"{'subsystem':>12} {'persistent':>11} {'abstraction':>12} {'tube':>9} {'synthesis':>10}  MiB"
        out = [hdr, "-" * len(hdr)]
        for name, z in self.subsystems.items():
            out.append(f"{name:>12} {z['persistent'] / _MiB:11.1f} {z['abstraction'] / _MiB:12.1f} "
                       f"{z['tube'] / _MiB:9.1f} {z['synthesis'] / _MiB:10.1f}")
        return "\n".join(out)

    def to_dict(self) -> dict:
        return {"baseline": self.baseline, "runtime": self.runtime, "peak": self.peak, "peak_stage": self.peak_stage,
                "stages": dict(self.stages), "subsystems": {k: dict(v) for k, v in self.subsystems.items()}}

    def __repr__(self) -> str:
        return f"MemoryPlan({self.status})\n{self.table()}"


def exact_flow_bytes(network, substeps: int = 20, max_substeps: int = 1 << 14) -> int:
    """What the closed loop's exact network flow keeps (``closedloop._Integrator._ops``) — 0 unless it
    is used (every subsystem affine, Σn ≤ 256): per refinement level K = substeps·2ᵏ ≤ max_substeps one
    (block + 1, Σn, 2Σn) array of float64, at most ``EXACT_CACHE_BYTES`` of them plus the one added
    last.  A 120-state network: 4.6 MiB at K = 20, 67 MiB from K = 320 on (block 291), 131 MiB bound."""
    from .closedloop import EXACT_CACHE_BYTES, exact_block

    n = sum(s.n for s in network.systems)
    if n > 256 or not all(s.is_affine for s in network.systems):
        return 0
    sizes, K = [], substeps
    while K <= max_substeps:
        sizes.append((exact_block(K, n) + 1) * n * 2 * n * 8)
        K *= 2
    return int(min(sum(sizes), EXACT_CACHE_BYTES + max(sizes, default=0)))


def plan_memory(network, design, *, baseline: int | None = None, runs: int = 120, report: bool = True,
                chunk_pairs: int = 1 << 21, substeps: int = 20) -> MemoryPlan:
    """Predict the run's memory per stage from the design alone (no abstraction is built).

    ``baseline``: the resident set now (default: measured).  ``runs``: closed-loop runs of the simulation;
    ``report``: whether figures are drawn at the end (:mod:`abstraction.report`); ``substeps``: the
    simulation's sub-samples per period (its exact network flow, :func:`exact_flow_bytes`).
    """
    import sys

    base = current_rss() if baseline is None else int(baseline)
    # the compiled kernels (numba, LLVM) are loaded once per process: not again on a retry
    runtime = 0 if "abstraction._kernels" in sys.modules else _RUNTIME
    subs: dict = {}
    stages: dict = {}
    kept = 0
    for i in design.distinct_rows():
        name = network.names[i]
        sysm = network.systems[i]
        states = Grid.from_box(sysm.X.lower, sysm.X.upper, design.eta[i])
        inputs = Grid.for_inputs(sysm, design.omega[i])
        z = subsystem_bytes(sysm, states, inputs, transitions=design.sizes[name]["transitions"],
                            chunk_pairs=chunk_pairs)
        subs[name] = z
        for st in ("abstraction", "tube", "synthesis"):
            stages[f"{st} {name}"] = base + runtime + kept + z["persistent"] + z[st]
        kept += z["persistent"]
    # simulation and static check: all controllers kept.  The simulation holds per simulated run ≈ 24
    # float64 vectors of the network's state (x, the RK4 stages, the field, the recorded sub-samples)
    # and ≈ 16 per-subsystem arrays (margins, verdicts, abstract states); the refinement's successor
    # choice works on chunks of ≤ 2¹⁹ candidates, ≈ 24n + 40 bytes each (closedloop._related_successors).
    # Calibrated on the cascade: 10⁴ pairs 385 MiB predicted vs 360 measured, 10⁵ pairs 1.05 vs 0.96 GiB.
    # The static check works on chunks of 2¹⁶ pairs.
    from .closedloop import simulated_runs

    N = len(network)
    n_all = sum(s.n for s in network.systems)
    n_max = max((s.n for s in network.systems), default=1)
    r_sim = simulated_runs(runs, N)
    # the compiled refinement (abstraction._refine) copies each distinct subsystem's per-cell controller
    # tables once (TABLE_BYTES_PER_STATE), keeps the controllers' memory (8 bytes per (run, subsystem))
    # and gathers the posts in chunks of CHUNK_ROWS rows (≈ 4n + 26 bytes each: boxes, indices, verdicts)
    from ._refine import CHUNK_ROWS, TABLE_BYTES_PER_STATE

    tables = (sum(z["states"] for z in subs.values()) * TABLE_BYTES_PER_STATE + r_sim * N * 8
              + min(r_sim * N, CHUNK_ROWS) * (4 * n_max + 26))
    stages["simulation"] = (base + runtime + kept + r_sim * (n_all * 8 * 24 + N * 8 * 16)
                            + min(r_sim * N * 64, 1 << 19) * (24 * n_max + 40)
                            + exact_flow_bytes(network, substeps) + tables)
    biggest = max((z["states"] for z in subs.values()), default=0)
    # the static check holds, per controlled pair (≤ 2 per state: reach and safety phase), the pair's
    # states, inputs, decoded post box and verdicts (≈ 48n + 64 bytes), plus one chunk's flow work
    n_big = max((network[nm].n for nm in subs), default=1)
    stages["static check"] = base + runtime + kept + 2 * biggest * (48 * n_big + 64) + (1 << 16) * 8 * 64
    if report:
        stages["report"] = base + runtime + _REPORT + kept + biggest * 16
    peak_stage = max(stages, key=stages.get) if stages else "baseline"
    peak = int(stages.get(peak_stage, base))
    return MemoryPlan(base, runtime, subs, stages, peak, peak_stage,
                      {"pid": os.getpid(), "kept": kept})


def check_budget(plan: MemoryPlan, budget: int, *, what: str = "the run") -> None:
    """Raise :class:`SizeError` (a user error, before any work) when the predicted peak exceeds ``budget``."""
    if plan.peak <= budget:
        return
    big = max(plan.subsystems.items(), key=lambda kv: kv[1]["persistent"] + kv[1]["synthesis"],
              default=(None, None))
    who = ""
    if big[0] is not None:
        z = big[1]
        who = (f"; largest: {big[0]!r} with {z['states']} states × {z['inputs']} inputs "
               f"({format_bytes(z['persistent'] + z['synthesis'])} for its arrays and synthesis)")
    raise SizeError(f"{what} would need {format_bytes(plan.peak)} at its peak ({plan.peak_stage}) > "
                    f"memory_budget {format_bytes(budget)}{who} — raise memory_budget (--memory-budget), lower "
                    "max_inputs (--max-inputs), "
                    "or give the spec more room (larger target and safe sets let ε and η grow)")
