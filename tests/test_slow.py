"""Slow benchmarks with their budgets (``make test-slow``; not run in CI)."""

import importlib.util
import sys
import time
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


def _load(name):
    spec = importlib.util.spec_from_file_location(name, BENCH / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow
def test_million_state_abstraction_within_budget():
    """In a fresh process (its peak RSS is the job's, not this session's); the script asserts its counts."""
    import re
    import subprocess

    out = subprocess.run([sys.executable, str(BENCH / "large_abstraction.py"), "1000", "50"], check=True,
                         capture_output=True, text=True).stdout
    seconds = float(re.search(r"total s\s+([0-9.]+) wall", out).group(1))
    rss = float(re.search(r"peak RSS GiB\s+([0-9.]+)", out).group(1))
    assert "counts        as recorded" in out
    # issue 10's budget is 20 s and 1.5 GiB on an idle 2-core machine (10.3 s, 1.00 GiB measured): the
    # memory is deterministic and asserted as such, the time gets 3× headroom for a shared machine
    assert seconds < 60 and rss < 1.5, out


@pytest.mark.slow
def test_cascade_10000_pairs_completes():
    from abstraction.pipeline import RunOptions, run
    from designer import cascade

    t0 = time.perf_counter()
    res = run(cascade(10000), options=RunOptions(runs=5))
    assert res.closed_loop.ok, res.closed_loop.status
    print(f"N = 10000: {time.perf_counter() - t0:.1f} s, {res.closed_loop.status}")


@pytest.mark.slow
def test_vehicle_benchmark_figures():
    r = _load("vehicle").run()
    assert r["states"] == 91035 and r["inputs"] == 49 and r["winning"] > 40000


@pytest.mark.slow
def test_nonlinear_network_end_to_end():
    """The damped pendulum driven by a nonlinear neighbour: Euler-enclosure posts and tubes."""
    from models import pendulum_network

    from abstraction.pipeline import RunOptions, run
    from designer import BoxSet, Network, ReachAvoid

    net0 = pendulum_network(coupling=0.05)
    specs = {"pend": ReachAvoid(BoxSet([0.2, -0.5], [0.8, 0.5]), BoxSet([-1, -1.5], [1, 1.5])),
             "drv": ReachAvoid(BoxSet([-0.5, -0.5], [0.5, 0.5]), BoxSet([-1, -1], [1, 1]))}
    res = run(Network(net0.systems, net0.couplings, specs), options=RunOptions(runs=3))
    assert res.closed_loop.ok, res.closed_loop.status


@pytest.mark.slow
def test_identical_subsystems_design_grows_linearly():
    """10⁴ and 10⁵ pairs, model → certify → small gain → tune in fresh processes: nothing grows faster
    than N (10× the pairs may cost at most 15× per stage beyond a 5 s floor) and 10⁵ pairs design in
    < 2 min on this 2-core machine."""
    rows = _load("cascade_scaling").main(["--design-only", "10000", "100000"])
    small, big = rows
    for stage in ("model_s", "certify_s", "small_gain_s", "tune_s"):
        assert big[stage] <= 15 * max(small[stage], 5.0), (stage, small[stage], big[stage])
    assert big["model_s"] + big["certify_s"] + big["small_gain_s"] + big["tune_s"] < 120, big


@pytest.mark.slow
def test_cli_100000_pairs_end_to_end(tmp_path):
    """``dbsynth run --pairs 100000 --runs 1``: all specs hold, the report summarizes (histograms,
    worst cases) and times every stage."""
    import json
    import subprocess

    out = tmp_path / "big"
    exe = Path(sys.executable).with_name("dbsynth")
    subprocess.run([str(exe), "run", "--pairs", "100000", "--runs", "1", "--out", str(out), "--no-cache"],
                   check=True, capture_output=True, timeout=3600)
    rep = json.loads((out / "report.json").read_text())
    assert rep["closed_loop"]["ok"], rep["closed_loop"]["status"]
    assert rep["summary"]["subsystems"] == 200000 and len(rep["summary"]["smallest_margin"]) == 10
    assert (out / "summary.png").exists()
    for k in ("model_s", "certify_s", "small_gain_s", "tune_s", "synthesis_s", "simulation_s", "static_check_s",
              "report_s", "writing_s"):
        assert k in rep["times"], k
