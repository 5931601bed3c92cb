"""The closed loop in lock-step processes (abstraction._lockstep, simulate(processes=...)): the barrier
protocol, a child's failure and death, nothing left running, and a split simulation equal to the
one-process simulation bit for bit (ReachAvoid, the spec monitors, a parity controller's trace, the
growth relation)."""

from __future__ import annotations

import os
import signal

import numpy as np
import psutil
import pytest

from abstraction import closedloop
from abstraction._lockstep import run_lockstep, shared_array
from abstraction.closedloop import _sim_parts, simulate


def _children() -> set[int]:
    return {c.pid for c in psutil.Process().children(recursive=True) if c.status() != psutil.STATUS_ZOMBIE}


def test_parts_see_each_others_writes_after_each_sync():
    """Each part writes its row of a shared array, syncs, and must then read every other part's row of
    the same step (a part that ran ahead of the barrier would read the previous step's values)."""
    P, K = 3, 40
    board = shared_array((P,), np.int64)
    before = _children()

    def body(p, sync):
        seen = []
        for k in range(K):
            board[p] = k * 10 + p
            sync()
            seen.append(board.copy())
            sync()            # nobody writes step k + 1 before everyone has read step k
        return p, seen

    out = run_lockstep(P, body)
    assert [o[0] for o in out] == list(range(P))
    for _, seen in out:
        assert all((s == np.arange(P) + 10 * k).all() for k, s in enumerate(seen))
    assert _children() <= before


def test_one_part_runs_here_without_a_fork():
    pid = os.getpid()
    assert run_lockstep(1, lambda p, sync: (sync(), os.getpid())[1]) == [pid]


def test_a_childs_exception_is_raised_here_and_nothing_is_left():
    before = _children()

    def body(p, sync):
        for k in range(5):
            if p == 1 and k == 3:
                raise KeyError(f"part {p} failed at step {k}")
            sync()
        return p

    with pytest.raises(KeyError, match="part 1 failed at step 3"):
        run_lockstep(2, body)
    assert _children() <= before


def test_a_killed_child_is_a_clear_error_not_a_hang():
    before = _children()

    def body(p, sync):
        for k in range(5):
            if p == 1 and k == 2:
                os.kill(os.getpid(), signal.SIGKILL)
            sync()
        return p

    with pytest.raises(RuntimeError, match="killed by SIGKILL"):
        run_lockstep(2, body)
    assert _children() <= before


def test_the_leads_exception_ends_the_children():
    before = _children()

    def body(p, sync):
        sync()
        if p == 0:
            raise ValueError("the lead failed")
        sync()               # the child waits here for a lead that never comes
        return p

    with pytest.raises(ValueError, match="the lead failed"):
        run_lockstep(2, body)
    assert _children() <= before


def test_parts_unequal_sync_counts_are_an_error():
    def body(p, sync):
        if p == 0:
            sync()
        return p

    with pytest.raises(RuntimeError, match="ended before its end"):
        run_lockstep(2, body)


def test_sim_parts_balance_and_threshold(monkeypatch):
    members = [np.arange(k) for k in (1, 1, 1, 1, 200, 1)]
    assert _sim_parts(members, runs=120, T=10**4, processes=1) == [list(range(6))]
    assert _sim_parts(members, runs=120, T=1, processes=4) == [list(range(6))]     # 6 group-periods: no fork
    parts = _sim_parts(members, runs=120, T=10**4, processes=2)
    assert sorted(g for p in parts for g in p) == list(range(6)) and len(parts) == 2
    assert [4] in parts                                   # 200 members × 120 runs outweigh the five others
    assert len(_sim_parts(members[:2], runs=1, T=10**4, processes=8)) == 2           # never more parts than groups


def _same(a, b):
    for f in ("dense", "samples", "abstract", "reach_step", "subsystem_margin"):
        assert np.array_equal(getattr(a, f), getattr(b, f)), f
    assert a.status == b.status
    da, db = a.to_dict(), b.to_dict()
    for d in (da, db):
        for k in ("seconds", "static_s", "processes", "processes_lost"):
            d["stats"].pop(k)
        d["static"].pop("seconds")
    assert da == db


def _mixed_controllers(which):
    from tests.abstraction.test_spec_pipeline import _run

    return _run(which).controllers


def _parity_controllers(tmp_path):
    import importlib.util

    from abstraction.pipeline import RunOptions, run
    from designer.tuning import TuningOptions
    from tests.abstraction.test_parity_cli import HOA, SRC

    path = tmp_path / "parity_model.py"
    path.write_text(SRC.format(path=str(HOA)))
    spec = importlib.util.spec_from_file_location("parity_model", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return run(mod.net(), options=RunOptions(runs=12, tuning=TuningOptions(tau_range=(0.18, 0.18), max_inputs=41)),
               stop_after="synthesize").controllers


def _growth_controllers():
    from abstraction.pipeline import RunOptions, run
    from tests.abstraction.test_growth_fallback import SMALL, _mixed

    return run(_mixed(), options=RunOptions(runs=12, tuning=SMALL), stop_after="synthesize").controllers


@pytest.mark.parametrize("which", ["patrol", "ltl", "parity", "growth"])
def test_simulation_in_parts_equals_one_process(which, tmp_path, monkeypatch):
    """The same runs, draws, traces, verdicts and margins with the groups refined in two processes as in
    one (the fork threshold lowered so that these small networks split)."""
    ctrls = (_parity_controllers(tmp_path) if which == "parity" else _growth_controllers() if which == "growth"
             else _mixed_controllers(which))
    monkeypatch.setattr(closedloop, "SIM_FORK_GROUP_STEPS", 0)
    monkeypatch.setattr(closedloop, "SIM_FORK_NONLINEAR", True)   # the parity pair is nonlinear
    before = _children()
    one = simulate(ctrls, runs=12, processes=1)
    two = simulate(ctrls, runs=12, processes=3)
    assert one.stats["processes"] == 1 and two.stats["processes"] == 2   # 2 distinct subsystems: 2 parts
    assert one.ok, one.status
    _same(one, two)
    if which == "parity":
        assert "parity" in {info.get("kind") for info in one.stats["specs"].values()}
    assert _children() <= before


@pytest.mark.parametrize("which", ["patrol", "parity"])
def test_a_killed_part_is_redone_in_this_process(which, tmp_path, monkeypatch):
    """SIGKILL of the forked part mid-loop (the OOM killer, a user): the loop runs again in this process,
    says so on the progress line, and gives the one-process result (fresh streams, the parity traces
    and counters reset)."""
    ctrls = _parity_controllers(tmp_path) if which == "parity" else _mixed_controllers(which)
    monkeypatch.setattr(closedloop, "SIM_FORK_GROUP_STEPS", 0)
    monkeypatch.setattr(closedloop, "SIM_FORK_NONLINEAR", True)
    lead, calls = os.getpid(), [0]

    def dying(real):
        def call(*a, **k):
            calls[0] += 1
            if os.getpid() != lead and calls[0] == 7:
                os.kill(os.getpid(), signal.SIGKILL)
            return real(*a, **k)
        return call

    ref = simulate(ctrls, runs=12, processes=1)
    # the refinement step of a period, on either path (the compiled batch, the numpy one)
    monkeypatch.setattr(closedloop, "_related_successors", dying(closedloop._related_successors))
    monkeypatch.setattr(closedloop.RefineBatch, "refine", dying(closedloop.RefineBatch.refine))
    lines = []
    before = _children()
    got = simulate(ctrls, runs=12, processes=2, progress=lambda stage, k, n: lines.append(stage))
    assert got.stats["processes"] == 1 and got.stats["processes_lost"] == 1
    assert any("killed by SIGKILL" in s and "runs again in this process" in s for s in lines), set(lines)
    assert any(s.startswith("simulation (2 lock-step processes)") for s in lines)
    _same(ref, got)
    assert _children() <= before


def test_nonlinear_networks_stay_in_one_process():
    """Their RK4 periods dominate and would run in every part: no split (SIM_FORK_NONLINEAR off)."""
    members = [np.arange(1)] * 16
    assert len(_sim_parts(members, runs=120, T=10**3, processes=2, affine=True)) == 2
    assert _sim_parts(members, runs=120, T=10**3, processes=2, affine=False) == [list(range(16))]


def test_processes_is_validated():
    with pytest.raises(ValueError, match="processes must be an integer >= 1, got 0"):
        simulate(None, processes=0)
