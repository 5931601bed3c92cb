"""The large-network report (issue 11): per-subsystem summaries against brute force, the figure
sample, the closed loop's run budget, and a report written in summary mode with per-stage times."""

import json
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from abstraction import summary
from abstraction.closedloop import MIN_RUNS, SIM_PAIR_BUDGET, simulated_runs


class _CL:
    """A stand-in with the fields the summary reads."""

    def __init__(self, reach_step, margin, runs):
        self.reach_step = reach_step
        self.subsystem_margin = margin
        self.stats = {"runs": runs}


@settings(max_examples=60, deadline=None)
@given(R=st.integers(1, 6), N=st.integers(1, 40), seed=st.integers(0, 2**31 - 1), k=st.integers(1, 12))
def test_per_subsystem_and_worst_against_brute_force(R, N, seed, k):
    r = np.random.default_rng(seed)
    rs = r.integers(-1, 30, (R, N)) if seed % 3 else r.integers(0, 30, (R, N))
    mg = r.uniform(-0.1, 1.0, N)
    names = [f"s{i}" for i in range(N)]
    per = summary.per_subsystem(_CL(rs, mg, R), tau=0.1)
    for i in range(N):  # the latest first visit over the runs, inf if some run never reached
        col = rs[:, i]
        want = np.inf if (col < 0).any() else col.max() * 0.1
        assert per["reach"][i] == want
    assert np.array_equal(per["margin"], mg)
    got = summary.worst(names, mg, k, largest=False)
    brute = sorted(zip(names, mg.tolist()), key=lambda t: t[1])[:k]
    assert [v for _, v in got] == [v for _, v in brute]
    got = summary.worst(names, mg, k, largest=True)
    brute = sorted(zip(names, mg.tolist()), key=lambda t: -t[1])[:k]
    assert [v for _, v in got] == [v for _, v in brute]
    h = summary.histogram(per["reach"])
    fin = per["reach"][np.isfinite(per["reach"])]
    assert sum(h["counts"]) == fin.size and h["infinite"] == int(np.isinf(per["reach"]).sum())


def test_simulated_runs_rule():
    assert simulated_runs(120, 6) == 120                                  # small networks: as requested
    assert simulated_runs(120, SIM_PAIR_BUDGET // 120) == 120
    assert simulated_runs(120, 200_000) == max(MIN_RUNS, SIM_PAIR_BUDGET // 200_000)
    assert simulated_runs(120, 2_000_000) == MIN_RUNS                       # never below the full mix
    assert simulated_runs(5, 2_000_000) == 5                                # never above the request
    for N in (10, 10**4, 10**5, 10**6):                                     # the pair budget holds
        runs = simulated_runs(120, N)
        assert runs * N <= max(SIM_PAIR_BUDGET, MIN_RUNS * N)


@pytest.fixture(scope="module")
def small_run():
    from abstraction.pipeline import RunOptions, run
    from designer import TuningOptions, cascade

    return run(cascade(1), options=RunOptions(runs=6, seed=1, tuning=TuningOptions(tau_range=(0.2, 0.2))))


def test_sample_result_keeps_the_columns(small_run):
    cl = small_run.closed_loop
    s = summary.sample_result(cl, k=1)
    assert s.names == cl.names[:1]
    s = replace(cl, names=cl.names[::-1], offsets=cl.offsets[::-1], locals=cl.locals[::-1])
    s = summary.sample_result(s, k=1)   # the first of the (reversed) recorded list: the last columns
    assert s.names == cl.names[-1:] and s.offsets == [0]
    for j, nm in enumerate(s.names):   # every sampled subsystem's trace equals its columns in the source
        i = cl.names.index(nm)
        n = cl.locals[i].grid.dim
        assert np.array_equal(s.dense[..., s.offsets[j]:s.offsets[j] + n],
                              cl.dense[..., cl.offsets[i]:cl.offsets[i] + n])
        assert np.array_equal(s.samples[..., s.offsets[j]:s.offsets[j] + n],
                              cl.samples[..., cl.offsets[i]:cl.offsets[i] + n])
    assert summary.sample_result(cl, k=len(cl.names)) is cl
    assert cl.subsystem_margin.shape == (len(small_run.certification.network),)
    assert cl.subsystem_margin.min() == pytest.approx(cl.min_margin)


def test_report_in_summary_mode_with_stage_times(small_run, tmp_path, monkeypatch):
    import abstraction.report as report

    monkeypatch.setattr(report, "LARGE_NETWORK", 1)    # 2 subsystems count as "large" here
    failed = report.write_outputs(small_run, tmp_path, meta={"model": "test"})
    assert not failed, failed
    md = (tmp_path / "report.md").read_text()
    js = json.loads((tmp_path / "report.json").read_text())
    assert "## Per-subsystem summary" in md and (tmp_path / "summary.png").stat().st_size > 0
    section = md.split("## Specifications")[1].split("##")[0].splitlines()
    spec_rows = [r for r in section if r.startswith("| s") and "subsystem" not in r]
    assert spec_rows == ["| s1_1 | ReachAvoid | ◇R ∧ □B | |", "| s2_1 | ReachAvoid | ◇R ∧ □B | |"]  # per spec
    cl = small_run.closed_loop
    tau = small_run.design.tau
    worst = max(range(2), key=lambda i: cl.reach_step[:, i].max())
    assert js["summary"]["latest_reach"][0][1] == pytest.approx(cl.reach_step[:, worst].max() * tau)
    tight = int(np.argmin(cl.subsystem_margin))
    assert js["summary"]["smallest_margin"][0] == [small_run.certification.network.names[tight],
                                                   pytest.approx(cl.subsystem_margin[tight])]
    for key in ("certify_s", "small_gain_s", "tune_s", "synthesis_s", "simulation_s", "static_check_s",
                "report_s", "writing_s"):
        assert js["times"][key] >= 0, key
    t = js["times"]
    assert t["certify_s"] + t["small_gain_s"] + t["tune_s"] + t["synthesis_s"] <= t["design_s"] + 1e-6


def test_specification_rows_say_what_the_closed_loop_saw(small_run, tmp_path):
    """A ReachAvoid row names how many runs reached the target, by which sample, and the subsystem's
    smallest dense-time margin — from the closed loop's own arrays (the column was empty: a user's trial)."""
    import abstraction.report as report

    assert not report.write_outputs(small_run, tmp_path, meta={"model": "test"})
    section = (tmp_path / "report.md").read_text().split("## Specifications")[1].split("##")[0].splitlines()
    rows = {r.split("|")[1].strip(): r.split("|")[4].strip() for r in section
            if r.startswith("| s") and not r.startswith("| subsystem")}
    cl = small_run.closed_loop
    net = small_run.certification.network
    assert set(rows) == set(net.names)
    for name, seen in rows.items():
        i = net.index(name)
        rs = cl.reach_step[:, i]
        assert seen == (f"target reached in {int((rs >= 0).sum())}/{rs.size} runs, by sample {int(rs.max())}; "
                        f"smallest dense-time margin to the unsafe set {float(cl.subsystem_margin[i]):.3g}")
        assert (rs >= 0).all()
