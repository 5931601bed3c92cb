"""The design loop under a memory budget: refuse before work, or move a subsystem to the growth-bound
relation when only its δ-ISS grids are too fine; the diagnosis of small domains names the cause."""

import numpy as np
import pytest

from abstraction.grid import SizeError
from abstraction.pipeline import RunOptions, diagnose_domain, run
from designer import CertifyOptions, cascade
from designer.tuning import TuningOptions

TAU = TuningOptions(tau_range=(0.15, 0.15))


def _bisimulation_peak(net) -> int:
    """The memory plan's peak for the bisimulation design of ``net`` (made the same way the pipeline does)."""
    from abstraction.memory import plan_memory

    d = run(net, options=RunOptions(tuning=TAU), stop_after="tune").design
    return plan_memory(net, d, runs=12).peak


@pytest.fixture
def steady_rss(monkeypatch):
    """A fixed resident set for the memory plans: a plan's baseline is the RSS when it is made, and in a
    full test run it moved by more than the 8 MiB the budgets below leave (a clean clone's run once made
    the bisimulation design fit, so nothing was moved to growth)."""
    import abstraction.memory as mem

    monkeypatch.setattr(mem, "current_rss", lambda: 300 << 20)


def test_bisimulation_too_fine_moves_the_largest_subsystem_to_growth(steady_rss):
    net = cascade(1)
    budget = _bisimulation_peak(net) - (8 << 20)     # just too small for the bisimulation design
    res = run(net, options=RunOptions(memory_budget=budget, runs=12, tuning=TAU))
    cert = res.certification
    assert [n for n in cert.network.names if cert[n].growth] == ["s2_1"]          # the largest one only
    assert "memory budget" in cert["s2_1"].reason
    assert any("moved to the growth-bound relation" in line for line in res.log)
    assert res.design.coupling == "robust" and res.design.relation("s2_1") == "growth"
    assert res.closed_loop.ok, res.closed_loop.status


def test_design_alone_makes_the_same_move_as_the_run(steady_rss):
    """`dbsynth design` (stop_after='tune') tunes within the same memory plan as `run`: a design that a
    run would build after moving the largest subsystem to growth is that design, not a refusal."""
    net = cascade(1)
    budget = _bisimulation_peak(net) - (8 << 20)
    res = run(net, options=RunOptions(memory_budget=budget, runs=12, tuning=TAU), stop_after="tune")
    assert res.controllers is None and res.design.relation("s2_1") == "growth"
    assert [n for n in res.certification.network.names if res.certification[n].growth] == ["s2_1"]
    moved = [line for line in res.log if "moved to the growth-bound relation" in line]
    # the move says what the small gain of the certified rest is now (the log had only the first one)
    assert moved and moved[0].endswith(res.certification.smallgain.status)


def test_no_fallback_when_the_relation_is_forced(steady_rss):
    net = cascade(1)
    budget = _bisimulation_peak(net) - (8 << 20)
    opts = RunOptions(memory_budget=budget, tuning=TAU, certify=CertifyOptions(relation="bisimulation"))
    with pytest.raises(SizeError, match="memory-budget"):
        run(net, options=opts)


def test_diagnosis_names_the_stage_that_loses_the_states():
    """The classifier on a built solution: the full one is a reachability phrase; with the tube mask cut
    to 20 % it names the tube with that figure; with the invariant cut it names the posts' widths."""
    from dataclasses import replace

    res = run(cascade(1), options=RunOptions(runs=2, tuning=TuningOptions(tau_range=(0.2, 0.2))), verify=False)
    loc = res.controllers.distinct[0]
    assert "target is reached from" in diagnose_domain(loc)
    rng = np.random.default_rng(0)
    cut = np.asarray(loc.allowed) & (rng.random(np.shape(loc.allowed)) < 0.2)
    t = diagnose_domain(replace(loc, allowed=cut))
    frac = float(cut[loc.abstract_spec.safe].mean())
    assert "inter-sample tube" in t and f"{frac:.0%}" in t
    inv = loc.controller.invariant.copy()
    inv[np.flatnonzero(inv)[::3]] = False
    inv[np.flatnonzero(inv)[::2]] = False
    t = diagnose_domain(replace(loc, controller=replace(loc.controller, invariant=inv)))
    assert "can stay inside it" in t and "cells wide" in t


def test_real_system_test_tells_an_infeasible_spec_from_a_feasible_one():
    import casadi as ca

    from abstraction.grid import Grid
    from abstraction.pipeline import real_system_can_stay
    from designer import Box, BoxSet, ControlSystem, ReachAvoid

    x, u = ca.SX.sym("x"), ca.SX.sym("u")
    drift = ControlSystem("drift", x, u, ca.SX.sym("w", 0), 1 + 0.1 * u, Box([0], [10]), Box([-1], [1]))
    spec = ReachAvoid(BoxSet([4.5], [5]), BoxSet([0], [5.2]))
    inputs = Grid.spanning(drift.U.lower, drift.U.upper, np.array([0.1]))
    found, tried = real_system_can_stay(drift, spec, None, 1.0, inputs)
    assert tried > 100 and found == 0                  # moving right at ≥ 0.9: B is left within τ = 1
    stable = ControlSystem("stable", x, u, ca.SX.sym("w", 0), -x + u, Box([0], [10]), Box([-1], [1]))
    found, tried = real_system_can_stay(stable, spec, None, 1.0, inputs)
    assert found == tried > 100                        # u = x-ish holds it: every sampled state can stay


def test_an_empty_domain_is_diagnosed_too():
    """ẋ = x + u, |u| ≤ 0.1 on X' = [−2, 2]: only |x| ≲ 0.1 can be held, so the target [1.4, 1.6] has an
    empty winning domain at every τ.  The retries and the final error say why (was "(empty)" alone)."""
    import casadi as ca

    from designer import BoxSet, ControlSystem, Network, ReachAvoid
    from designer.errors import UserError

    x, u = ca.SX.sym("x"), ca.SX.sym("u")
    s = ControlSystem("unstable", x, u, ca.SX(0, 1), x + u, ([-2.0], [2.0]), ([-0.1], [0.1]))
    net = Network((s,), {"unstable": ()}, {"unstable": ReachAvoid(BoxSet([1.4], [1.6]), BoxSet([-2.0], [2.0]))})
    with pytest.raises(UserError, match=r"unstable \(empty; only \d+% of the safe set's cells can stay inside it"):
        run(net, options=RunOptions(runs=4, retries=1))


def test_retries_stop_when_lowering_tau_no_longer_helps():
    """The same empty domain: each retry at a smaller τ narrows the posts less (2.6 → 2.3 → 2.2 → 2.1
    cells); once a retry neither enlarges a too-small domain nor narrows its posts by 5 %, another one
    would rebuild everything for nothing (a user's 3-D actuator: five futile rounds of 40 s).  The final
    line says so, with the numbers, before the retries run out."""
    import casadi as ca

    from designer import BoxSet, ControlSystem, Network, ReachAvoid
    from designer.errors import UserError

    x, u = ca.SX.sym("x"), ca.SX.sym("u")
    s = ControlSystem("unstable", x, u, ca.SX(0, 1), x + u, ([-2.0], [2.0]), ([-0.1], [0.1]))
    net = Network((s,), {"unstable": ()}, {"unstable": ReachAvoid(BoxSet([1.4], [1.6]), BoxSet([-2.0], [2.0]))})
    notes = []
    with pytest.raises(UserError, match=r"after (\d) retries .*stopped retrying: the last lowering of τ enlarged no "
                                        r"winning domain.*unstable 0\.0% → 0\.0%, posts \d\.\d → \d\.\d cells") as e:
        run(net, options=RunOptions(runs=4, retries=8),
            progress=lambda stage, k, n: notes.append(stage) if n == 0 else None)
    retries = sum(m.startswith("retry:") for m in notes)
    assert 1 <= retries < 8 and f"after {retries} retries" in str(e.value)


def test_what_counts_as_progress_between_retries():
    from abstraction.pipeline import _progressed

    prev = {"p4": (0.085, 3.0)}
    assert _progressed(prev, {"p0": (0.0, 2.2)})               # p4 is large enough now: try once more
    assert _progressed(prev, {"p4": (0.09, 3.0)})              # p4 grew
    assert _progressed(prev, {"p4": (0.085, 2.8)})             # its posts got ≥ 5 % narrower
    assert not _progressed(prev, {"p4": (0.085, 2.9)})         # 3 % narrower, the same domain: stop
    assert not _progressed(prev, {"p4": (0.05, 3.0), "p2": (0.0, 2.0)})   # worse, and another one too small


def test_diagnosis_of_an_empty_game_domain_measures_the_safe_sets_invariant():
    """A game controller (here a recurrence) keeps no invariant: the diagnosis computes the safe set's own
    on the same posts and tube instead of taking the (empty) winning set for it — which had said "only 0 %
    of the safe set's cells can stay inside it" where half of them could."""
    from dataclasses import replace

    from test_lockstep import _mixed_controllers

    loc = next(lc for lc in _mixed_controllers("patrol").distinct if lc.controller.kind == "recurrence")
    empty = replace(loc, controller=replace(loc.controller, winning=np.zeros_like(loc.controller.winning)))
    text = diagnose_domain(empty)
    assert "can stay inside" not in text and "recurrence objective is won from 0% of the safe set's invariant" in text
    cells = int(text.split("invariant (")[1].split(" cells")[0])
    assert cells >= loc.controller.domain_size > 0       # the invariant holds the real winning domain
