"""Every spec type through the pipeline (issue 9, phase 2): mixed specs in one network, closed loop and
static check per type, clear errors for specs the pipeline cannot take."""

import numpy as np
import pytest

from designer.spec import LTL, BoxSet, Ellipsoid, ReachStay, Recurrence, Safety, SpecError
from tests.models import SMALL_TUNING, small_pair


def _mixed(which: str):
    """small_pair with other spec types: 'patrol' (a: □◇p ∧ □◇q, b: □B) or 'ltl' (a: F(p & F q), b: ◇□R)."""
    net = small_pair()
    safe = net.specs["a"].safe
    p = Ellipsoid.ball([1.1, 0.0], 0.6)
    q = BoxSet([0.9, 0.9], [1.7, 1.7])
    if which == "patrol":
        specs = {"a": Recurrence(targets=(p, q), safe=safe), "b": Safety(safe=net.specs["b"].safe)}
    else:
        # the stay set holds an equilibrium, (−1, −1) with u = −2 − 0.2w ∈ U: b's reach-avoid target
        # (ball((−1.3, 0), 0.7)) has none — there ẋ₁ = −x₁ + x₂ ≥ 1.3 − 0.7√2 > 0, no one stays
        specs = {"a": LTL("F (p & F q)", regions={"p": p, "q": q}, safe=safe),
                 "b": ReachStay(target=Ellipsoid.ball([-1.0, -1.0], 0.6), safe=net.specs["b"].safe)}
    return type(net)(net.systems, net.couplings, specs)


def _run(which, runs=12):
    from abstraction.pipeline import RunOptions, run
    from designer.tuning import TuningOptions

    return run(_mixed(which), options=RunOptions(runs=runs, tuning=TuningOptions(**SMALL_TUNING)))


@pytest.mark.parametrize("which", ["patrol", "ltl"])
def test_mixed_specs_hold_in_closed_loop(which):
    res = _run(which)
    cl = res.closed_loop
    print(cl.status)
    assert cl.static is not None and cl.static.ok, cl.static.status
    assert cl.ok, cl.status
    checks = cl.stats["specs"]
    from abstraction.specs import problem_key

    for loc in res.controllers.distinct:   # the key verify --rebuild and the cache check, without solving
        assert problem_key(loc.abstraction, loc.abstract_spec.problem) == loc.controller.key
    if which == "patrol":
        info = checks["a"]
        # every run visits both targets, and no gap exceeds the controller's bound
        assert min(info["visits_min"]) >= 2 and max(info["max_gap"]) <= info["bound"]
        # the safety subsystem: dense-time safety only (its progress holds at once)
        assert (cl.reach_step[:, 1] == 0).all()
    else:
        info = checks["a"]
        assert info["accepted"] == info["runs"] and info["monitor_disagreements"] == 0
        # reach-and-stay: the real state is in R at the end of every run
        assert checks["b"]["in_R_at_end"] == cl.reach_step.shape[0]


def test_monitor_catches_a_stopped_patrol():
    """Mutation: a trace that stops visiting target 2 must be a recurrence violation."""
    from abstraction.specs import SpecMonitor

    class Loc:
        spec = Recurrence(targets=(BoxSet([0.0], [1.0]), BoxSet([2.0], [3.0])), safe=BoxSet([-5.0], [5.0]))

        class controller:
            steps = np.array([[[0, 3]]])

    T = 40
    mon = SpecMonitor(Loc, 2, T)
    for k in range(T + 1):   # row 0 alternates; row 1 stops visiting target 2 after k = 10
        x0 = 0.5 if k % 4 < 2 else 2.5
        x1 = 0.5 if (k % 4 < 2 or k > 10) else 2.5
        mon.observe(k, np.array([[x0], [x1]]))
    _, viol, info = mon.finish(np.zeros(2, np.int64))
    assert viol == 1 and info["max_gap"][1] > info["bound"]


def test_check_specs_refuses_a_bare_set():
    from abstraction.pipeline import check_specs

    net = small_pair()
    with pytest.raises(SpecError, match="'b'"):   # the network (or check_specs) refuses it, naming 'b'
        check_specs(type(net)(net.systems, net.couplings, {"a": net.specs["a"], "b": BoxSet([0, 0], [1, 1])}))


def test_check_specs_refuses_a_region_outside_x():
    from abstraction.pipeline import check_specs

    net = small_pair()
    far = BoxSet([5.0, 5.0], [6.0, 6.0])
    bad = type(net)(net.systems, net.couplings, {"a": Recurrence(targets=(far,), safe=net.specs["a"].safe),
                                                 "b": net.specs["b"]})
    with pytest.raises(SpecError, match="no interior point inside X'"):
        check_specs(bad)


def test_a_reach_avoid_target_outside_x_is_refused_before_certification(monkeypatch):
    """A ReachAvoid target outside X' (no room whatever the design): one SpecError from check_specs,
    before any certificate is searched or a cluster started (tuning used to find it, after both)."""
    from abstraction import pipeline
    from designer.spec import ReachAvoid

    net = small_pair()
    far = ReachAvoid(target=BoxSet([5.0, 5.0], [6.0, 6.0]), safe=net.specs["a"].safe)
    bad = type(net)(net.systems, net.couplings, {"a": far, "b": net.specs["b"]})

    def no_certify(*a, **k):
        raise AssertionError("certification ran")

    monkeypatch.setattr(pipeline, "certify", no_certify)
    with pytest.raises(SpecError, match=r"spec of 'a': what it must keep has no interior point"):
        pipeline.run(bad)
    pipeline.check_specs(net)   # the unchanged network passes


def test_static_check_holds_reach_stay_to_its_rank_certificate():
    """Reach-and-stay's static check verifies the rank certificate: ranks never increase, and a move
    that keeps the rank (a stay move) starts in R with its tube in R ∩ B.  Mutation: one state's rank
    understated to 0 while its chosen post still holds higher ranks must fail the check."""
    import dataclasses

    from abstraction.closedloop import NetworkControllers
    from abstraction.verification import _rank_moves, static_check

    res = _run("ltl", runs=4)
    ctrls = res.controllers
    assert res.closed_loop.static.ok, res.closed_loop.static.status
    loc = next(lc for lc in ctrls.distinct if lc.controller.kind == "reach-stay")
    c = loc.controller
    rank, choice = c.steps[:, 0, 0], c.choice[:, 0, 0]
    stay, bad = _rank_moves(loc.abstraction, rank, choice)
    assert not bad.any() and stay[rank == 0].all() and (rank > 0).any()
    # a ranked state whose chosen post holds a state of rank ≥ 1 (a progress move out of a higher layer)
    lo, hi, ok = loc.abstraction.post_box(np.flatnonzero(rank > 0), np.maximum(choice[rank > 0], 0))
    cand = np.flatnonzero(rank > 0)
    grid_shape = loc.grid.shape
    pick = None
    for x, l_, h_ in zip(cand, lo, hi):
        box = tuple(slice(a, b + 1) for a, b in zip(l_, h_))
        if (rank.reshape(grid_shape)[box] >= 1).any():
            pick = x
            break
    assert pick is not None
    steps = c.steps.copy()
    steps[pick, 0, 0] = 0
    bad_loc = dataclasses.replace(loc, controller=dataclasses.replace(c, steps=steps))
    mutated = NetworkControllers(ctrls.network, ctrls.design,
                                 tuple(bad_loc if lc is loc else lc for lc in ctrls.locals), ctrls.stats)
    st = static_check(mutated)
    assert not st.ok, st.status
