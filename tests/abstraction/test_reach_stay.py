"""◇□R ∧ □B solved exactly (co-Büchi, :func:`abstraction.games.solve_reach_stay`) against a naive
set-based μX. νY. B ∩ ((R ∩ CPreₛ(Y)) ∪ CPre(X)), written here with Python sets (two CPre's: the stay
moves may use only the ``stay_allowed`` pairs, the progress moves the ``allowed`` ones).

The controller is then checked exhaustively on the abstract game: its closed-loop graph from every
winning state (every adversarial successor) stays in B, has no cycle through a state outside R, and
every edge on a cycle is a stay move (x ∈ R, a ``stay_allowed`` pair) — so R also holds between
samples once the play settles; its rank ``steps`` never increases and drops on every other move.
"""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from abstraction import Abstraction, Grid
from abstraction.games import load_game_controller, solve_reach_stay
from tests.abstraction.test_games import NaiveProduct, _closed_loop, _on_cycle, _set, tiny_abstractions


@st.composite
def sticky_abstractions(draw, max_states=200):
    """Games where the adversary may often stay put or step to a neighbour (boxes around the state,
    drifting by −1/0/+1): the shape where "reach the invariant" and co-Büchi differ."""
    a, b = draw(st.integers(2, 14)), draw(st.integers(1, 8))
    a = min(a, max_states // b)
    M = draw(st.integers(1, 3))
    states = Grid.from_box([0, 0], [a - 1, b - 1], 0.5)
    inputs = Grid.from_box([0], [M - 1], 0.5)
    rng = np.random.default_rng(draw(st.integers(0, 2**31)))
    S = states.size
    multi = states.multi_index(np.arange(S))
    top = np.array(states.shape) - 1
    lo = np.clip(multi[:, None, :] + rng.choice([-1, 0, 0, 1], size=(S, M, 2)), 0, top)
    hi = np.clip(lo + rng.integers(0, 2, size=(S, M, 2)), 0, top)     # clipped: boxes stay in the grid
    valid = rng.random((S, M)) < 0.95
    ab = Abstraction("sticky", states, inputs, 1.0, "growth", np.zeros(2, bool), lo.astype(np.int32),
                     hi.astype(np.int32), valid, {}, "sticky")
    return ab, rng.random((S, M)) < 0.95, rng


def _naive_co_buchi(ab, allowed, stay_allowed, R, B):
    nv_a, nv_s = NaiveProduct(ab, allowed), NaiveProduct(ab, stay_allowed)
    Rs, Bs = {(x, 0) for x in _set(R)}, {(x, 0) for x in _set(B)}
    X = set()
    while True:
        cX, Y = nv_a.cpre(X), set(Bs)
        while True:
            nY = Bs & ((Rs & nv_s.cpre(Y)) | cX)
            if nY == Y:
                break
            Y = nY
        if Y == X:
            return {x for x, _ in X}
        X = Y


def _check_controller(c, ab, allowed, stay_allowed, R, B):
    nv = NaiveProduct(ab, allowed | stay_allowed)
    idx, edges = _closed_loop(c, nv, _set(c.winning))
    verts = list(idx)
    assert all(B[x] for x, _, _ in verts), "a play leaves B"
    phi = c.steps[:, 0, 0]
    for x, _, _ in verts:    # the rank certificate: stay moves in R on stay pairs, other moves strictly down
        u = c.input(x)
        post = nv.posts[(x, u)]
        stay = R[x] and stay_allowed[x, u] and all(phi[y] <= phi[x] for y in post)
        progress = allowed[x, u] and all(0 <= phi[y] < phi[x] for y in post)
        assert stay or progress, f"state {x} (rank {phi[x]}) plays input {u}: neither a stay nor a progress move"
        assert all(phi[y] >= 0 for y in post)
    if verts:
        on = _on_cycle(len(verts), edges, np.ones(len(verts), bool))
        notR = np.array([not R[x] for x, _, _ in verts])
        assert not np.any(on & notR), "a state outside R recurs: ◇□R fails"
        for a, b in edges:
            if on[a] and on[b]:
                x = verts[a][0]
                assert stay_allowed[x, c.input(x)], "a cycle uses a pair that does not keep R between samples"


@settings(max_examples=80, deadline=None)
@given(tiny_abstractions() | sticky_abstractions(), st.floats(0.2, 0.9), st.floats(0.6, 1.0), st.booleans())
def test_reach_stay_is_the_co_buchi_fixed_point_and_holds(case, pr, pb, separate_stay_mask):
    ab, allowed, rng = case
    S, M = ab.n_states, ab.n_inputs
    R, B = rng.random(S) < pr, rng.random(S) < pb
    stay_allowed = (allowed & (rng.random((S, M)) < 0.8)) if separate_stay_mask else allowed
    c = solve_reach_stay(ab, R, B, allowed=allowed, stay_allowed=stay_allowed if separate_stay_mask else None)
    assert _set(c.winning) == _naive_co_buchi(ab, allowed, stay_allowed, R, B)
    assert np.array_equal(c.steps[:, 0, 0] >= 0, c.winning)
    _check_controller(c, ab, allowed, stay_allowed, R, B)
    # steps == 0 exactly on the invariant inside R ∩ B (the stay set of layer 1)
    nv_s = NaiveProduct(ab, stay_allowed)
    inv = {x for x, _ in nv_s.safety({(x, 0) for x in _set(R & B)})}
    assert _set(c.steps[:, 0, 0] == 0) == inv


def _line(posts):
    """An n × 1 abstraction (a line of cells), one input; ``posts[x] = (lo, hi)`` its successor interval."""
    n = len(posts)
    states = Grid.from_box([0, 0], [n - 1, 0], 0.5)
    inputs = Grid.from_box([0], [0], 0.5)
    lo = np.array([[[p[0], 0]] for p in posts], np.int32)
    hi = np.array([[[p[1], 0]] for p in posts], np.int32)
    return Abstraction("line", states, inputs, 1.0, "growth", np.zeros(2, bool), lo, hi, np.ones((n, 1), bool), {},
                       "line")


def test_the_old_counterexample_now_wins(tmp_path):
    """a ∈ R may stay at a or take the detour a → b ∉ R → c ∈ R, c absorbing.  Every play eventually
    stays in R, but a never lies in the invariant of R (it may be forced to b), nor in its attractor
    (the adversary may stay at a forever): "reach the invariant" lost a, the co-Büchi game wins it."""
    ab = _line([(0, 1), (2, 2), (2, 2)])
    R = np.array([True, False, True])
    B = np.ones(3, bool)
    c = solve_reach_stay(ab, R, B)
    assert c.winning.tolist() == [True, True, True]
    # ranks: c is the invariant (0); b one step from it; a a stay state of the second layer
    assert c.steps[:, 0, 0].tolist() == [2, 1, 0] and c.stats["layers"] == 2
    _check_controller(c, ab, np.ones((3, 1), bool), np.ones((3, 1), bool), R, B)
    # a bigger chain of detours: every R state of the chain wins, and the rank bounds the exits from R
    chain = [(0, 1), (2, 2), (2, 3), (4, 4), (4, 4)]
    R = np.array([True, False, True, False, True])
    c = solve_reach_stay(_line(chain), R, np.ones(5, bool))
    assert c.winning.all() and int(c.steps[0, 0, 0]) >= 2     # a play from 0 may leave R twice
    # with B excluding the last detour state, 2 may be forced out of B: everything before it loses
    c2 = solve_reach_stay(_line(chain), R, np.array([True, True, True, False, True]))
    assert c2.winning.tolist() == [False, False, False, False, True]
    # save / load with the integrity hash, the rank included
    d = load_game_controller(c.save(tmp_path / "rs"), expect_key=c.key)
    assert np.array_equal(d.steps, c.steps) and np.array_equal(d.choice, c.choice) and d.kind == "reach-stay"


def test_a_state_that_may_alternate_forever_loses():
    """a ∈ R with successors {a, b}, b ∉ R back to a: the adversary can alternate forever — not winning."""
    ab = _line([(0, 1), (0, 0)])
    c = solve_reach_stay(ab, np.array([True, False]), np.ones(2, bool))
    assert not c.winning.any()


def test_reach_stay_monitor_counts_samples_outside_R():
    """The closed-loop judge: progress = samples outside R (bounded by the controller's rank), a run with
    more exits than its bound is "late"; settled_max is one past the last sample outside R."""
    from abstraction.specs import SpecMonitor
    from designer.spec import BoxSet, ReachStay

    class Loc:
        spec = ReachStay(target=BoxSet([0.0], [1.0]), safe=BoxSet([-2.0], [2.0]))
        controller = None

    T = 12
    inside = np.ones((T + 1, 2), bool)
    inside[[0, 1, 6], 0] = False           # two samples before entering, one detour later
    inside[[0, 1, 2], 1] = False
    mon = SpecMonitor(Loc, 2, T)
    for k in range(T + 1):
        mon.observe(k, np.where(inside[k], 0.5, 1.5)[:, None])
    out, viol, info = mon.finish(np.array([2, 3]))
    assert out.tolist() == [3, 3] and viol == 0
    assert (out > np.array([2, 3])).tolist() == [True, False]      # row 0 left R more often than its bound 2
    assert info["in_R_at_end"] == 2 and info["settled_max"] == 7 and info["outside_max"] == 3
