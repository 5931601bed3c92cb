"""Fixed points against a naive set-based implementation on tiny random abstractions (hypothesis)."""

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from abstraction import (
    Abstraction,
    Grid,
    HashMismatch,
    load_controller,
    solve_reach,
    solve_reach_avoid,
    solve_safety,
)


@st.composite
def tiny_abstractions(draw):
    a, b = draw(st.integers(2, 12)), draw(st.integers(2, 12))
    a = min(a, 200 // b)
    M = draw(st.integers(1, 4))
    states = Grid.from_box([0, 0], [a - 1, b - 1], 0.5)
    inputs = Grid.from_box([0], [M - 1], 0.5)
    seed = draw(st.integers(0, 2**31))
    rng = np.random.default_rng(seed)
    S = states.size
    multi = states.multi_index(np.arange(S))
    shift = rng.integers(-2, 3, size=(S, M, 2))
    lo = multi[:, None, :] + shift
    hi = lo + rng.integers(0, 3, size=(S, M, 2))
    valid = rng.random((S, M)) < 0.9
    ab = Abstraction("tiny", states, inputs, 1.0, "growth", np.zeros(2, bool), lo.astype(np.int32),
                     hi.astype(np.int32), valid, {}, f"t{seed}")
    target = rng.random(S) < draw(st.floats(0.02, 0.3))
    safe = rng.random(S) < draw(st.floats(0.5, 1.0))
    allowed = rng.random((S, M)) < 0.95
    return ab, target, safe, allowed


def _posts(ab, allowed):
    shape = np.array(ab.states.shape)
    out = {}
    for s in range(ab.n_states):
        for u in range(ab.n_inputs):
            lo, hi = ab.lo[s, u], ab.hi[s, u]
            if not ab.valid[s, u] or not allowed[s, u] or np.any(lo < 0) or np.any(hi >= shape):
                continue
            cells = {int(np.ravel_multi_index((i, j), ab.states.shape))
                     for i in range(lo[0], hi[0] + 1) for j in range(lo[1], hi[1] + 1)}
            out[(s, u)] = cells
    return out


def _pre(posts, Z):
    return {s for (s, u), c in posts.items() if c <= Z}


def _naive_safety(posts, safe):
    Z = set(np.flatnonzero(safe).tolist())
    while True:
        nZ = Z & _pre(posts, Z)
        if nZ == Z:
            return Z
        Z = nZ


def _naive_reach(posts, target, within):
    Z = set(np.flatnonzero(target).tolist()) & within
    steps = {s: 0 for s in Z}
    k = 0
    while True:
        k += 1
        new = (_pre(posts, Z) & within) - Z
        if not new:
            return Z, steps
        steps.update({s: k for s in new})
        Z |= new


def _check_controller(ctrl, posts, steps_ref, inv=None):
    for s in np.flatnonzero(ctrl.winning):
        if steps_ref[s] == 0 and inv is None:
            assert ctrl.choice[s] == -1  # plain reachability: in the target, nothing is left to do
            continue
        adm = ctrl.admissible_inputs(s)
        assert ctrl.choice[s] in adm
        for u in adm:
            succ = posts[(s, u)]
            if steps_ref[s] > 0:
                assert all(steps_ref[t] < steps_ref[s] for t in succ)
            elif inv is not None:
                assert succ <= inv


@settings(max_examples=150, deadline=None)
@given(tiny_abstractions(), st.sampled_from(["numba", "numpy"]))
def test_fixed_points_match_naive(case, engine):
    ab, target, safe, allowed = case
    posts = _posts(ab, allowed)
    S = ab.n_states
    # reachability (avoid = ~safe)
    Z, steps = _naive_reach(posts, target, set(np.flatnonzero(safe).tolist()))
    c = solve_reach(ab, target, avoid=~safe, allowed=allowed, engine=engine)
    assert set(np.flatnonzero(c.winning).tolist()) == Z
    assert all(c.steps[s] == steps[s] for s in Z) and np.all(c.steps[~c.winning] == -1)
    _check_controller(c, posts, c.steps)
    # safety
    inv = _naive_safety(posts, safe)
    cs = solve_safety(ab, safe, allowed=allowed, engine=engine)
    assert set(np.flatnonzero(cs.winning).tolist()) == inv
    for s in inv:
        assert all(posts[(s, u)] <= inv for u in cs.admissible_inputs(s))
        assert {u for (t, u) in posts if t == s and posts[(t, u)] <= inv} == set(cs.admissible_inputs(s).tolist())
    # reach-avoid: reach target ∩ inv inside inv
    Zra, steps_ra = _naive_reach(posts, target & np.isin(np.arange(S), list(inv)), inv)
    cra = solve_reach_avoid(ab, target, safe, allowed=allowed, engine=engine)
    assert set(np.flatnonzero(cra.winning).tolist()) == Zra
    assert all(cra.steps[s] == steps_ra[s] for s in Zra)
    _check_controller(cra, posts, cra.steps, inv)
    # after the target: the safety controller on the whole invariant keeps it invariant
    assert set(np.flatnonzero(cra.invariant).tolist()) == inv
    for s in inv:
        assert posts[(s, int(cra.safe_choice[s]))] <= inv


def test_translation_invariant_storage_matches_explicit():
    """Relative (offset) storage along an axis gives the same fixed point as explicit per-state boxes."""
    rng = np.random.default_rng(3)
    states = Grid.from_box([0, 0], [9, 7], 0.5)
    inputs = Grid.from_box([0], [2], 0.5)
    off_lo = rng.integers(-2, 1, size=(8, 3, 2))
    off_hi = off_lo + rng.integers(0, 2, size=(8, 3, 2))
    # axis 0 relative: slices are indexed by axis 1 only; axis-1 entries are absolute
    lo_rel = off_lo.copy()
    hi_rel = off_hi.copy()
    lo_rel[..., 1] += np.arange(8)[:, None]
    hi_rel[..., 1] += np.arange(8)[:, None]
    rel = Abstraction("r", states, inputs, 1.0, "growth", np.array([True, False]), lo_rel.astype(np.int32),
                      hi_rel.astype(np.int32), np.ones((8, 3), bool), {}, "r")
    multi = states.multi_index(np.arange(states.size))
    lo = multi[:, None, :] + off_lo[multi[:, 1]]
    hi = multi[:, None, :] + off_hi[multi[:, 1]]
    exp = Abstraction("e", states, inputs, 1.0, "growth", np.zeros(2, bool), lo.astype(np.int32),
                      hi.astype(np.int32), np.ones((states.size, 3), bool), {}, "e")
    target = np.zeros(states.size, bool)
    target[rng.choice(states.size, 6, replace=False)] = True
    a, b = solve_reach(rel, target), solve_reach(exp, target)
    np.testing.assert_array_equal(a.winning, b.winning)
    np.testing.assert_array_equal(a.steps, b.steps)
    c = solve_reach(rel, target, engine="numpy")
    np.testing.assert_array_equal(a.steps, c.steps)
    np.testing.assert_array_equal(a.admissible, c.admissible)
    assert rel.transition_count() == exp.transition_count()


def test_save_load_and_hash_refusal(tmp_path):
    states = Grid.from_box([0, 0], [3, 3], 0.5)
    inputs = Grid.from_box([0], [0], 0.5)
    multi = states.multi_index(np.arange(16))
    ab = Abstraction("s", states, inputs, 1.0, "growth", np.zeros(2, bool), multi[:, None, :].astype(np.int32),
                     multi[:, None, :].astype(np.int32), np.ones((16, 1), bool), {}, "k1")
    c = solve_safety(ab, np.ones(16, bool))
    p = c.save(tmp_path / "c.npz")
    d = load_controller(p, expect_key=c.key)
    np.testing.assert_array_equal(d.winning, c.winning)
    with pytest.raises(HashMismatch, match="rebuild it"):
        load_controller(p, expect_key="0000")


@st.composite
def nd_abstractions(draw):
    """2-D/3-D abstractions with random translation-invariant axes, narrow boxes and a few wide ones."""
    n = draw(st.integers(2, 3))
    shape = [draw(st.integers(2, 7)) for _ in range(n)]
    rel = np.array([draw(st.booleans()) for _ in range(n)])
    M = draw(st.integers(1, 3))
    rng = np.random.default_rng(draw(st.integers(0, 2**31)))
    states = Grid.from_box([0] * n, [k - 1 for k in shape], 0.5)
    inputs = Grid.from_box([0], [M - 1], 0.5)
    slice_shape = [k for k, r in zip(shape, rel) if not r] or [1]
    n_sl = int(np.prod(slice_shape))
    sl_multi = np.zeros((n_sl, n), np.int64)   # the slice's index on its absolute axes (0 on relative ones)
    sl_multi[:, ~rel] = np.stack(np.unravel_index(np.arange(n_sl), slice_shape), -1) if (~rel).any() else 0
    lo = rng.integers(-1, 2, size=(n_sl, M, n)) + np.where(rel, 0, sl_multi)[:, None, :]
    width = rng.integers(0, 2, size=(n_sl, M, n))
    wide = rng.random((n_sl, M)) < 0.1
    width[wide] += rng.integers(1, 4, size=(int(wide.sum()), n))
    ab = Abstraction("nd", states, inputs, 1.0, "growth", rel, lo.astype(np.int32), (lo + width).astype(np.int32),
                     rng.random((n_sl, M)) < 0.9, {}, "nd")
    safe = rng.random(states.size) < draw(st.floats(0.6, 1.0))
    allowed = rng.random((states.size, M)) < 0.95
    return ab, safe, allowed


def _explicit_posts(ab, allowed):
    S, M = ab.n_states, ab.n_inputs
    lo, hi, ok = ab.boxes(np.arange(S))
    out = {}
    for s in range(S):
        for u in range(M):
            if ok[s, u] and allowed[s, u]:
                axes = [range(lo[s, u, k], hi[s, u, k] + 1) for k in range(ab.states.dim)]
                out[(s, u)] = {int(np.ravel_multi_index(c, ab.states.shape)) for c in itertools.product(*axes)}
    return out


@settings(max_examples=120, deadline=None)
@given(nd_abstractions(), st.sampled_from([0.0, 0.5, 0.999, 1.0]), st.sampled_from([1, 2, 3]))
def test_safety_worklist_lower_corner_index_matches_naive(case, quantile, threads):
    """The safety kernel lists narrow pairs by lower corner and wide ones by reverse edges: any split
    (quantile 0: all but width-1 pairs exact; 1: all by corner) gives the naive fixed point and the
    maximally permissive inputs, on relative and absolute axes — on any number of threads for the
    alive pass and the index fill."""
    from abstraction import _kernels
    from abstraction.synthesis import _slice_layout

    ab, safe, allowed = case
    posts = _explicit_posts(ab, allowed)
    inv = _naive_safety(posts, safe)
    Z = safe.copy()
    dep, sl_strides = _slice_layout(ab)
    alive, removed = _kernels.safety_fixed_point(np.array(ab.states.shape), ab.relative.copy(), dep, sl_strides,
                                                 ab.lo, ab.hi, ab.valid, allowed, Z, quantile, threads)
    assert set(np.flatnonzero(Z).tolist()) == inv
    assert removed == len(set(np.flatnonzero(safe).tolist()) - inv)
    for s in range(ab.n_states):
        want = {u for u in range(ab.n_inputs) if (s, u) in posts and posts[(s, u)] <= inv} if s in inv else set()
        assert set(np.flatnonzero(alive[s]).tolist()) == want
    # the public solver (default split) and the numpy engine agree
    a = solve_safety(ab, safe, allowed=allowed)
    b = solve_safety(ab, safe, allowed=allowed, engine="numpy")
    np.testing.assert_array_equal(a.winning, b.winning)
    np.testing.assert_array_equal(a.admissible, b.admissible)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(1, 7), min_size=1, max_size=4), st.sampled_from([np.int32, np.int64]),
       st.integers(0, 2**31 - 1))
def test_prefix_axes_kernel_is_cumsum_along_every_axis(shape, dtype, seed):
    """The compiled summed-area table / prefix sum (_kernels.prefix_axes) equals numpy's cumsum along
    each axis in turn, in place on the flat array."""
    from abstraction import _kernels

    a = np.random.default_rng(seed).integers(0, 3, shape).astype(dtype)
    want = a.copy()
    for k in range(a.ndim):
        want = np.cumsum(want, axis=k, dtype=dtype)
    flat = a.ravel()
    _kernels.prefix_axes(flat, np.array(shape, np.int64))
    np.testing.assert_array_equal(flat.reshape(shape), want)


@settings(max_examples=60, deadline=None)
@given(st.integers(2, 4), st.integers(2, 60), st.sampled_from([np.int32, np.int64]), st.integers(0, 2**31 - 1))
def test_thread_pointers_kernel_equals_the_prefix_sum_formula(T, L, dtype, seed):
    """The compiled per-thread CSR layout (_kernels.thread_pointers) is the numpy formula: final pointers
    from the prefix sum G of the column totals, cursors G[c] + the counts of the threads before."""
    from abstraction import _kernels

    counts = np.random.default_rng(seed).integers(0, 5, (T, L)).astype(dtype)
    G = np.cumsum(counts.sum(axis=0))
    want_final = np.concatenate([[0], G[2:], [G[-1]]])
    before = np.vstack([np.zeros(L, dtype), np.cumsum(counts, axis=0)[:-1]])
    want_cur = counts.copy()
    want_cur[:, :-1] = G[:-1] + before[:, 1:]
    final, cur = _kernels._thread_pointers(counts)
    np.testing.assert_array_equal(final, want_final)
    np.testing.assert_array_equal(cur, want_cur)
    assert final.dtype == dtype


@settings(max_examples=80, deadline=None)
@given(st.integers(0, 70), st.integers(0, 40), st.floats(0, 0.7), st.integers(0, 2**31 - 1))
def test_row_packing_and_first_input_equal_numpy(M, S, p, seed):
    """The controllers' admissible bits and first choices (synthesis._packbits_rows, the compiled
    _kernels.pack_rows of the safety engine) are np.packbits(axis=1) and np.argmax(axis=1) (−1 on empty
    rows), for every row width."""
    from abstraction._kernels import pack_rows
    from abstraction.synthesis import _packbits_rows

    M = max(M, 1)
    A = np.random.default_rng(seed).random((S, M)) < p
    want_bits = np.packbits(A, axis=1)
    np.testing.assert_array_equal(_packbits_rows(A), want_bits)
    want = np.where(A.any(axis=1), np.argmax(A, axis=1) if S else np.zeros(0, int), -1)
    P, first = np.zeros_like(want_bits), np.full(S, 7, np.int32)
    pack_rows(A, P, first)
    np.testing.assert_array_equal(P, want_bits)
    np.testing.assert_array_equal(first, want)
