"""The compiled refinement step of the closed loop (abstraction._refine) against the numpy path.

The numpy path (``closedloop._related_successors``, ``_feedback_refine`` and the policies of
``abstraction.specs``, tested against brute force in test_related_successors.py) is the reference:
with ``REFINE_COMPILED`` off every group takes it.  On networks of every batched kind — reach-avoid
under bisimulation, a recurrence and a safety game, reach-and-stay beside an LTL spec (which stays on
the numpy path), the growth relation in 1-D, and a 2-D growth subsystem with a translation-invariant
axis (posts stored as offsets) — the compiled step must give the same successors, memories and inputs
at every period: the same traces bit for bit, the same verdicts and relation ratios.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from test_lockstep import _growth_controllers, _mixed_controllers, _same

from abstraction import closedloop
from abstraction.closedloop import simulate
from abstraction.pipeline import RunOptions, run
from designer import Box, BoxSet, ControlSystem, Network, ReachAvoid, TuningOptions


def _hetero_controllers():
    from _hetero import designed

    from abstraction.closedloop import synthesize_network

    net, design = designed(3)
    return synthesize_network(net, design)


def _invariant_axis_controllers():
    """ẋ₀ = u₀ (a pure integrator: no δ-ISS certificate, the growth relation), ẋ₁ = −x₁ + u₁: f does not
    depend on x₀, so the abstraction stores its posts as offsets along axis 0 (``relative``)."""
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 2)
    f = ca.vertcat(u[0], -x[1] + u[1])
    s = ControlSystem("v", x, u, ca.SX(0, 1), f, Box([-2.0, -2.0], [2.0, 2.0]), Box([-1.0, -1.0], [1.0, 1.0]))
    net = Network((s,), {}, {"v": ReachAvoid(BoxSet([0.4, -1.0], [1.6, 1.0]), BoxSet([-1.9, -1.9], [1.9, 1.9]))})
    tuning = TuningOptions(growth_pairs=20_000, tau_range=(0.6, 0.6))   # a shift of ≥ a cell per period
    res = run(net, options=RunOptions(runs=12, tuning=tuning), stop_after="synthesize")
    return res.controllers


CASES = {"reach-avoid": _hetero_controllers, "patrol": lambda: _mixed_controllers("patrol"),
         "ltl": lambda: _mixed_controllers("ltl"), "growth": _growth_controllers,
         "invariant-axis": _invariant_axis_controllers}


@pytest.mark.parametrize("which", list(CASES))
def test_compiled_refinement_equals_the_numpy_path(which, monkeypatch):
    ctrls = CASES[which]()
    if which == "invariant-axis":
        assert ctrls.distinct[0].abstraction.relative.tolist() == [True, False]
        assert ctrls.distinct[0].relation == "growth"
    monkeypatch.setattr(closedloop, "REFINE_COMPILED", False)
    ref = simulate(ctrls, runs=24)
    monkeypatch.setattr(closedloop, "REFINE_COMPILED", True)
    got = simulate(ctrls, runs=24)
    assert got.stats["refined_compiled"] == sum(1 for loc in ctrls.distinct
                                                if which != "ltl" or loc.name != "a")
    assert ref.stats["refined_compiled"] == 0
    assert ref.ok, ref.status
    got.stats.pop("refined_compiled"), ref.stats.pop("refined_compiled")
    _same(ref, got)


def test_rows_over_the_window_cap_are_sampled_from_their_own_stream(monkeypatch):
    """A window cap of 2 candidates sends most bisimulation rows to the sampled numpy path: the result is
    still sound (no relation violation: any related candidate may be taken) and does not depend on how
    the subsystems are split over processes (each samples from its own stream)."""
    ctrls = _hetero_controllers()
    monkeypatch.setattr(closedloop, "SIM_FORK_GROUP_STEPS", 0)
    one = simulate(ctrls, runs=12, window_cap=2, processes=1)
    two = simulate(ctrls, runs=12, window_cap=2, processes=2)
    assert one.stats["sampled_rows"] > 1000 and one.stats["processes"] == 1 and two.stats["processes"] == 2
    assert one.ok and one.relation_violations == 0, one.status
    _same(one, two)


def test_a_non_finite_state_is_a_relation_violation():
    """A real state that blew up (NaN) is not "related" by default (NaN ≤ αε is False either way): the
    kernel gives it ratio +inf, counts it, and marks its run bad."""
    from abstraction._refine import RefineBatch
    from abstraction.specs import policy_for

    ctrls = _hetero_controllers()
    design = ctrls.design
    loc = list(ctrls.distinct)
    cert = [design.certification[lc.name].certificate for lc in loc]
    aeps = [c.alpha_lo * lc.epsilon for c, lc in zip(cert, loc)]
    rho0 = [a * np.sqrt(np.diag(np.linalg.inv(c.P))) for a, c in zip(aeps, cert)]
    pol = [policy_for(lc, np.zeros(lc.grid.size)) for lc in loc]
    members = [np.array([i]) for i in range(len(loc))]
    offsets = np.arange(len(loc) + 1) * 2
    runs = 4
    bt = RefineBatch(range(len(loc)), members, runs, loc, cert, aeps, rho0, [False] * len(loc), pol, offsets, 4096)
    start = np.stack([np.flatnonzero(lc.controller.winning)[:runs] for lc in loc], axis=1)     # (runs, N)
    ui = np.stack([lc.controller.choice[start[:, j]] for j, lc in enumerate(loc)], axis=1).astype(np.int64)
    # real successors at a grid point of each stored post (related: V = 0), one of them NaN
    mid = [(lambda lo, hi, ok: (lo + hi) // 2)(*lc.abstraction.post_box(start[:, j], ui[:, j]))
           for j, lc in enumerate(loc)]
    x = np.concatenate([lc.grid.first + lc.grid.spacing * m for lc, m in zip(loc, mid)], axis=1)
    x[2, 0] = np.nan
    QH, UI = np.stack([start, np.zeros_like(start)]), np.stack([ui, np.zeros_like(ui)])   # period buffers 0, 1
    dead, bad = np.zeros(start.shape, bool), np.zeros(runs, bool)
    rule = np.zeros(runs, np.int64)
    ratio, viol = bt.refine(x, QH, UI, 0, 1, dead, bad, rule, True, None)
    assert viol == 1 and ratio == np.inf and bad.tolist() == [False, False, True, False]
    assert np.isinf(bt.rel[2]) and np.all(bt.rel[np.arange(bt.rel.size) != 2] < 1e-9)   # the rows are (run, subsystem)


@pytest.mark.parametrize("which", ["reach-avoid", "patrol"])
def test_chunks_that_split_a_subsystem_change_nothing(which, monkeypatch):
    """Rows go to the kernel in chunks of CHUNK_ROWS (bounded buffers for 10⁶ subsystems); chunks of 7 rows
    end inside a subsystem's rows and start mid-run: the result is the numpy path's."""
    from abstraction import _refine

    ctrls = CASES[which]()
    monkeypatch.setattr(closedloop, "REFINE_COMPILED", False)
    ref = simulate(ctrls, runs=12)
    monkeypatch.setattr(closedloop, "REFINE_COMPILED", True)
    monkeypatch.setattr(_refine, "CHUNK_ROWS", 7)
    got = simulate(ctrls, runs=12)
    assert got.stats["refined_compiled"] > 0
    got.stats.pop("refined_compiled"), ref.stats.pop("refined_compiled")
    _same(ref, got)


def test_the_numpy_path_counts_a_non_finite_state_as_a_violation_too():
    """The numpy path (LTL/parity groups, sampled rows) agrees with the kernel on a NaN state: ratio +inf
    (bisimulation and growth), so it is a relation violation rather than NaN > 1 = False."""
    import warnings

    from abstraction import Grid
    from abstraction.closedloop import _CellNorm, _feedback_refine, _related_successors

    grid = Grid.from_box(-np.ones(2), np.ones(2), np.array([0.1, 0.1]))
    q1 = np.array([[0.05, -0.02], [np.nan, 0.3]])
    lo, hi = np.array([[0, 0], [0, 0]]), np.array([[19, 19], [19, 19]])
    with warnings.catch_warnings(), np.errstate(invalid="ignore"):
        warnings.simplefilter("ignore", RuntimeWarning)     # the NaN's cast to an index
        _, rel = _related_successors(grid, _CellNorm(2), 0.15, np.array([0.15, 0.15]), q1, lo, hi,
                                     np.zeros(2, np.int64), None, np.zeros((2, 1)), np.random.default_rng(0), 4096)
        _, ratio, viol = _feedback_refine(grid, q1, lo, hi, np.ones(2, bool))
    assert np.isfinite(rel[0]) and rel[1] == np.inf and ratio[1] == np.inf and viol.tolist() == [False, True]
