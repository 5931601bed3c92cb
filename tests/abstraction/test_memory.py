"""The memory plan (abstraction.memory) against the measured peak RSS of real runs, in fresh processes.

``benchmarks/memory.py`` runs the pipeline with every stage's high-water mark reset before it and read
after it (/proc/self/clear_refs, VmHWM); the plan is made from the design before any abstraction.  The
whole run's predicted peak must be within 1.5× of the measured one (both ways).
"""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
MODELS = Path(__file__).with_name("_memory_models.py")


def _measure(*args: str) -> dict:
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "memory.py"), "--json", *args],
                         capture_output=True, text=True, cwd=ROOT, timeout=1200)
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def _check(r: dict) -> None:
    ratio = r["predicted_peak"] / r["measured_peak"]
    assert 1 / 1.5 <= ratio <= 1.5, (ratio, r["stages"])
    # the peak must be dominated by the arrays, else the check would only test the interpreter's size
    assert r["measured_peak"] > 1.5 * r["plan"]["baseline"]


def test_plan_matches_the_measured_peak_affine_cascade():
    _check(_measure("--pairs", "1", "--tau", "0.15", "--runs", "10"))


@pytest.mark.slow
def test_plan_matches_the_measured_peak_nonlinear_pendula():
    _check(_measure(f"{MODELS}:pendula", "--runs", "10"))


def test_refused_before_any_work(tmp_path):
    """A budget below the plan's peak is refused right after tuning: no abstraction is built."""
    import abstraction.closedloop as cl
    from abstraction.grid import SizeError
    from abstraction.pipeline import RunOptions, run
    from designer import cascade
    from designer.tuning import TuningOptions

    built = []
    orig = cl.abstract
    cl.abstract = lambda *a, **k: built.append(1) or orig(*a, **k)
    try:
        with pytest.raises(SizeError, match="memory-budget"):
            run(cascade(1), options=RunOptions(memory_budget=200 << 20, tuning=TuningOptions(tau_range=(0.15, 0.15))))
    finally:
        cl.abstract = orig
    assert built == []


def test_subsystem_bytes_counts_the_allocated_arrays():
    """The persistent part equals the byte sizes of the arrays a built subsystem really keeps."""
    from abstraction.memory import subsystem_bytes
    from abstraction.pipeline import RunOptions, run
    from designer import cascade
    from designer.tuning import TuningOptions

    res = run(cascade(1), options=RunOptions(runs=2, tuning=TuningOptions(tau_range=(0.2, 0.2))), verify=False)
    for loc in res.controllers.distinct:
        ab, ctrl = loc.abstraction, loc.controller
        kept = (ab.lo.nbytes + ab.hi.nbytes + ab.valid.nbytes + np.asarray(loc.allowed).nbytes
                + loc.abstract_spec.target.nbytes + loc.abstract_spec.safe.nbytes
                + sum(a.nbytes for a in ctrl.arrays().values()))
        sysm = res.design.certification.network[loc.name]
        z = subsystem_bytes(sysm, loc.grid, loc.inputs, transitions=ab.transition_count())
        assert abs(z["persistent"] - kept) <= 0.02 * kept, (loc.name, z["persistent"], kept)
