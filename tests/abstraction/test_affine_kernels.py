"""The compiled affine path (abstraction._affine_kernels) against the numpy engine and the real ODE.

* posts: bit-identical index boxes to the numpy engine on random affine systems of dimension 1–3
  (both relations and couplings, translation-invariant axes, int16 and int32 boxes, clipping);
* tube test: the compiled test keeps the same or fewer pairs than the numpy test (random systems and
  random safe sets of boxes, complements and intersections), and every pair it keeps stays safe on the
  real ODE sampled on dense time (a tube for a quarter of the period is caught by the same sampler);
* the set program is exactly ``contains_box``; the compiled transition count equals brute force.
"""

import os
import subprocess
import sys
import textwrap

import casadi as ca
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from models import dense_violations

from abstraction import AbstractionOptions, Grid, abstract, intersample_allowed
from abstraction import _affine_kernels as ak
from abstraction.transitions import _index_box
from designer import Box, ControlSystem, cascade
from designer.errors import UserError
from designer.spec import BoxSet, Complement, Ellipsoid, Intersection, Union

pytestmark = pytest.mark.skipif(not ak.HAVE_NUMBA, reason="the compiled kernels need numba")
HYP = settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _affine_system(rng, n: int, p: int, invariant_axis: bool = False) -> ControlSystem:
    """A random stable-ish affine ẋ = Ax + Bu + Ew + c on [-1, 1]ⁿ (one column of A zero on request:
    a translation-invariant axis)."""
    A = rng.normal(0, 1.0, (n, n)) - 1.5 * np.eye(n)
    A[rng.random((n, n)) < 0.25] = 0.0
    if invariant_axis:
        A[:, rng.integers(n)] = 0.0
    B = rng.normal(0, 1.0, (n, 1))
    E = rng.normal(0, 0.5, (n, p))
    c = rng.normal(0, 0.3, n)
    x, u, w = ca.SX.sym("x", n), ca.SX.sym("u", 1), ca.SX.sym("w", p)
    f = ca.mtimes(ca.DM(A), x) + ca.mtimes(ca.DM(B), u) + c
    if p:
        f = f + ca.mtimes(ca.DM(E), w)
    return ControlSystem("aff", x, u, w, f, Box(-np.ones(n), np.ones(n)), Box([-1.0], [1.0]))


# --- posts ---------------------------------------------------------------------------------------------
@HYP
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 3), p=st.integers(0, 1),
       relation=st.sampled_from(["bisimulation", "growth"]), coupling=st.sampled_from(["grid", "robust"]),
       invariant=st.booleans(), chunk=st.sampled_from([7, 1000, 1 << 21]))
def test_compiled_affine_posts_are_the_numpy_boxes(seed, n, p, relation, coupling, invariant, chunk):
    rng = np.random.default_rng(seed)
    sysm = _affine_system(rng, n, p, invariant)
    states = Grid.from_box(sysm.X.lower, sysm.X.upper, rng.uniform(0.02, 0.2, n) if n < 3 else 0.15)
    inputs = Grid.from_box([-1.0], [1.0], rng.uniform(0.1, 0.5))
    tau = float(rng.uniform(0.02, 0.5))
    kw = dict(tau=tau, w_lower=-np.ones(p), w_upper=np.ones(p)) if p else dict(tau=tau)
    opts = dict(relation=relation, coupling=coupling, chunk_pairs=chunk)
    a = abstract(sysm, states, inputs, options=AbstractionOptions(engine="numpy", **opts), **kw)
    b = abstract(sysm, states, inputs, options=AbstractionOptions(engine="auto", **opts), **kw)
    assert a.stats["engine"] == "numpy" and b.stats["engine"] == "numba"
    np.testing.assert_array_equal(a.relative, b.relative)
    if invariant:
        assert a.relative.any()
    np.testing.assert_array_equal(a.lo, b.lo)
    np.testing.assert_array_equal(a.hi, b.hi)
    np.testing.assert_array_equal(a.valid, b.valid)
    assert a.lo.dtype == b.lo.dtype == np.int16


def test_post_kernel_int32_boxes_clipping_and_threads(rng):
    """The kernel directly: int32 boxes, coordinates far outside the grid clipped like ``np.clip``,
    relative axes, and any split of the rows over threads gives the same arrays."""
    grid = Grid.from_box([-1.0, -2.0, 0.0], [1.0, 2.0, 3.0], [0.01, 0.3, 0.07])
    k, M, n = 301, 9, 3
    src = np.stack([rng.integers(0, s, k) for s in grid.shape], -1).astype(np.int64)
    X = grid.first + grid.spacing * src
    Phi = rng.normal(0, 1, (n, n))
    XP = X @ Phi.T
    XP[:5] *= 1e12                                   # far outside: clipped to imin/imax
    uterm = rng.normal(0, 1, (M, n))
    r = np.abs(rng.normal(0, 0.1, n))
    rel = np.array([False, True, False])
    for itype in (np.int16, np.int32):
        imin, imax = int(np.iinfo(itype).min), int(np.iinfo(itype).max)
        lo, hi = _index_box(grid, XP[:, None, :] + uterm[None], r, rel, src[:, None, :])
        want_lo, want_hi = np.clip(lo, imin, imax).astype(itype), np.clip(hi, imin, imax).astype(itype)
        assert (want_lo == imin).any() and (want_hi == imax).any()
        for threads in (1, 2, 5):
            got_lo, got_hi = np.empty((k, M, n), itype), np.empty((k, M, n), itype)
            ak.affine_post(XP, src, uterm, r, grid.eta, grid.first, grid.spacing, rel, imin, imax, got_lo, got_hi,
                           threads=threads)
            np.testing.assert_array_equal(got_lo, want_lo)
            np.testing.assert_array_equal(got_hi, want_hi)


# --- set programs --------------------------------------------------------------------------------------
def _random_set(rng, n: int, depth: int):
    """A random Boolean combination of boxes (complement, intersection; union and ellipsoids rarely)."""
    r = rng.random()
    if depth == 0 or r < 0.3:
        c = rng.uniform(-1.2, 1.2, n)
        h = rng.uniform(0.05, 1.5, n)
        return BoxSet(c - h, c + h)
    if r < 0.55:
        return Complement(_random_set(rng, n, depth - 1))
    if r < 0.95:
        return Intersection(tuple(_random_set(rng, n, depth - 1) for _ in range(rng.integers(1, 4))))
    if r < 0.975:
        return Union((_random_set(rng, n, depth - 1), _random_set(rng, n, depth - 1)))
    return Ellipsoid.ball(rng.uniform(-1, 1, n), 0.7)


def _safe_set(rng, n: int, depth: int):
    """A safe set with room in it: a large box minus a few small ones (nested complements for ``depth``)."""
    lo, hi = rng.uniform(-1.1, -0.6, n), rng.uniform(0.6, 1.1, n)
    parts = [BoxSet(lo, hi)]
    for _ in range(rng.integers(0, 3)):
        c = rng.uniform(-0.8, 0.8, n)
        h = rng.uniform(0.05, 0.3, n)
        parts.append(Complement(BoxSet(c - h, c + h)))
    if depth:   # a box under an even number of complements, or a small box's complement under two more
        inner = BoxSet(lo - 0.3, hi + 0.3) if rng.random() < 0.5 else ~BoxSet(-0.1 * np.ones(n), 0.1 * np.ones(n))
        for _ in range(depth):
            inner = ~~inner
        parts.append(inner)
    return Intersection(tuple(parts)) if len(parts) > 1 else parts[0]


def _program_contains(program, lo, hi):
    IL, IU, OL, OU = program
    ok = np.all((lo >= IL) & (hi <= IU), axis=-1)
    for b in range(OL.shape[0]):
        ok &= ~np.all((hi >= OL[b]) & (lo <= OU[b]), axis=-1)
    return ok


@HYP
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 3), depth=st.integers(0, 4))
def test_set_program_is_contains_box(seed, n, depth):
    rng = np.random.default_rng(seed)
    region = _random_set(rng, n, depth) & BoxSet(-1.5 * np.ones(n), 1.5 * np.ones(n))
    program = ak.set_program(region, n)
    c = rng.uniform(-2, 2, (4000, n))
    h = rng.exponential(0.3, (4000, n))
    lo, hi = c - h, c + h
    want = region.contains_box(lo, hi)
    if program is None:   # a node with only a ball-form box test: numpy keeps it
        return
    np.testing.assert_array_equal(_program_contains(program, lo, hi), want)


def test_set_program_refuses_ball_forms():
    box = BoxSet([0.0, 0.0], [1.0, 1.0])
    other = BoxSet([0.5, -1.0], [2.0, 0.5])
    assert ak.set_program(box & ~other, 2) is not None
    assert ak.set_program(~~box, 2) is not None
    for s in (box | other, ~(box & other), Ellipsoid.ball([0.0, 0.0], 1.0) & box, box & ~Ellipsoid.ball([0, 0], 1)):
        assert ak.set_program(s, 2) is None
    assert ak.set_program(box, 3) is None      # a dimension mismatch is numpy's to report


# --- tube test -----------------------------------------------------------------------------------------
@HYP
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 3), p=st.integers(0, 1), depth=st.integers(0, 3),
       chunk=st.sampled_from([50, 1 << 21]))
def test_compiled_tube_keeps_no_pair_numpy_rejects(seed, n, p, depth, chunk):
    rng = np.random.default_rng(seed)
    sysm = _affine_system(rng, n, p)
    states = Grid.from_box(sysm.X.lower, sysm.X.upper, rng.uniform(0.03, 0.2, n) if n < 3 else 0.12)
    inputs = Grid.from_box([-1.0], [1.0], rng.uniform(0.1, 0.5))
    safe = _safe_set(rng, n, depth)
    while ak.set_program(safe & BoxSet(sysm.X.lower, sysm.X.upper), n) is None:
        safe = _safe_set(rng, n, depth)
    kw = dict(tau=float(rng.uniform(0.02, 0.4)), epsilon=rng.uniform(0.0, 0.2, n), safe=safe,
              substeps=int(rng.integers(1, 12)), chunk_pairs=chunk)
    if p:
        kw.update(w_lower=-np.ones(p), w_upper=np.ones(p))
    ref = intersample_allowed(sysm, states, inputs, engine="numpy", **kw)
    got = intersample_allowed(sysm, states, inputs, **kw)
    assert not (got & ~ref).any()                          # never more than numpy: at least as conservative
    # and not vacuously: the widening only covers rounding, so (almost) nothing numpy keeps is lost
    assert (ref & ~got).sum() <= 1e-3 * max(1, ref.sum())


def test_tube_kernel_threads_agree(monkeypatch):
    net = cascade(1)
    s, W, spec = net["s2_1"], net.W("s2_1"), net.specs["s2_1"]
    states = Grid.from_box(s.X.lower, s.X.upper, 0.05)
    inputs = Grid.from_box(s.U.lower, s.U.upper, 0.7)
    kw = dict(tau=0.05, epsilon=0.2, safe=spec.safe, w_lower=W.lower, w_upper=W.upper, chunk_pairs=1 << 16)
    ref = intersample_allowed(s, states, inputs, engine="numpy", **kw)
    calls = []
    orig = ak.affine_tube

    def spy(*a, **k):
        calls.append(a)
        return orig(*a, **k)

    monkeypatch.setattr(ak, "affine_tube", spy)
    got = intersample_allowed(s, states, inputs, **kw)
    np.testing.assert_array_equal(got, ref)
    assert 0.3 < ref.mean() < 0.95 and len(calls) > 1
    # the kernel itself on one and on several threads (disjoint row ranges of the same chunk)
    for a in calls[:3]:
        outs = []
        for threads in (1, 3):
            out = np.zeros_like(a[-1])
            orig(*a[:-1], out, threads=threads)
            outs.append(out)
        np.testing.assert_array_equal(outs[0], outs[1])
        np.testing.assert_array_equal(outs[0], a[-1])


def test_bad_tube_engine_is_a_user_error():
    net = cascade(1)
    s, spec = net["s2_1"], net.specs["s2_1"]
    g = Grid.from_box(s.X.lower, s.X.upper, 0.5)
    with pytest.raises(UserError, match="engine must be 'auto' or 'numpy', got 'fast'"):
        intersample_allowed(s, g, Grid.from_box(s.U.lower, s.U.upper, 1.0), tau=0.1, epsilon=0.1, safe=spec.safe,
                            w_lower=np.zeros(1), w_upper=np.zeros(1), engine="fast")


TAU = 0.1


def _cascade_setup():
    net = cascade(1)
    s, W, spec = net["s2_1"], net.W("s2_1"), net.specs["s2_1"]
    states = Grid.from_box(s.X.lower, s.X.upper, 0.06)
    inputs = Grid.from_box(s.U.lower, s.U.upper, 0.7)
    region = spec.safe & BoxSet(s.X.lower, s.X.upper)
    assert ak.set_program(region, 2) is not None          # the compiled test is the one under test
    return s, W, spec.safe, region, states, inputs


@pytest.mark.parametrize("samples", [20000])
def test_affine_tube_holds_on_the_real_ode(samples):
    s, W, safe, region, states, inputs = _cascade_setup()
    eps = np.array([0.15, 0.2])
    allowed = intersample_allowed(s, states, inputs, tau=TAU, epsilon=eps, safe=safe, w_lower=W.lower,
                                  w_upper=W.upper)
    si, ui = np.nonzero(allowed)
    assert 0.2 < si.size / allowed.size < 0.95
    rng = np.random.default_rng(11)
    # favour pairs near the boundary: the hull test is where a too-generous tube would show first
    near = ~region.contains_ball(states.points(si), eps + 0.5)
    pick = np.concatenate([rng.choice(np.flatnonzero(near), samples // 2), rng.integers(0, si.size, samples // 2)])
    X, U = states.points(si[pick]), inputs.points(ui[pick])
    assert dense_violations(s, region, X, U, eps, W, rng, TAU, steps_per_piece=40) == 0


def test_the_affine_sampler_has_teeth():
    """A tube built for a quarter of the period admits pairs the real ODE breaks within τ: found."""
    s, W, safe, region, states, inputs = _cascade_setup()
    eps = np.array([0.15, 0.2])
    kw = dict(epsilon=eps, safe=safe, w_lower=W.lower, w_upper=W.upper)
    short = intersample_allowed(s, states, inputs, tau=TAU / 4, **kw)
    allowed = intersample_allowed(s, states, inputs, tau=TAU, **kw)
    si, ui = np.nonzero(short & ~allowed)
    assert si.size > 0
    rng = np.random.default_rng(5)
    pick = rng.integers(0, si.size, 4000)
    assert dense_violations(s, region, states.points(si[pick]), inputs.points(ui[pick]), eps, W, rng, TAU,
                            steps_per_piece=40) > 0


# --- transition count ----------------------------------------------------------------------------------
def _brute_count(ab, mask):
    total = 0
    for s in np.flatnonzero(mask):
        lo, hi, ok = ab.boxes(np.array([s]))
        total += int(np.prod(hi[0] - lo[0] + 1, axis=-1)[ok[0]].sum())
    return total


@pytest.mark.parametrize("invariant", [False, True])
def test_compiled_transition_count_is_brute_force(invariant, monkeypatch):
    rng = np.random.default_rng(3 + invariant)
    sysm = _affine_system(rng, 2, 1, invariant)
    states = Grid.from_box(sysm.X.lower, sysm.X.upper, [0.04, 0.05])
    inputs = Grid.from_box([-1.0], [1.0], 0.25)
    ab = abstract(sysm, states, inputs, tau=0.3, w_lower=[-1.0], w_upper=[1.0],
                  options=AbstractionOptions(relation="growth"))
    assert ab.relative.any() == invariant
    mask = rng.random(ab.n_states) < 0.4
    want = _brute_count(ab, mask)
    assert want > 0
    dep = np.flatnonzero(~ab.relative)
    strides = np.array([ab.slice_shape[1], 1] if dep.size == 2 else [1][:dep.size], np.int64)
    for threads in (1, 3):
        got = ak.count_transitions(states.shape, ab.relative, dep, strides, ab.lo, ab.hi, ab.valid, mask,
                                   threads=threads)
        assert got == want
    assert ab.transition_count(mask) == want                  # the method (compiled or summed-area)
    monkeypatch.setattr(ak, "HAVE_NUMBA", False)
    assert ab.transition_count(mask) == want                  # and the numpy chunks


# --- no numba at run time ------------------------------------------------------------------------------
_CHILD = textwrap.dedent("""
    import sys
    import numpy as np
    from abstraction import Grid, abstract, intersample_allowed
    from designer import cascade
    net = cascade(1)
    s, W, spec = net["s2_1"], net.W("s2_1"), net.specs["s2_1"]
    g, u = Grid.from_box(s.X.lower, s.X.upper, 0.2), Grid.from_box(s.U.lower, s.U.upper, 1.0)
    ab = abstract(s, g, u, tau=0.05, w_lower=W.lower, w_upper=W.upper)
    ok = intersample_allowed(s, g, u, tau=0.05, epsilon=0.2, safe=spec.safe, w_lower=W.lower, w_upper=W.upper)
    print(ab.stats["engine"], ab.transition_count(), int(ok.sum()), "numba" in sys.modules)
""")


def test_a_process_with_the_cache_does_not_import_numba():
    root = os.path.join(os.path.dirname(__file__), "..", "..")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([os.path.abspath(root), os.environ.get("PYTHONPATH", "")]))

    def child():
        r = subprocess.run([sys.executable, "-c", _CHILD], env=env, capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, r.stderr
        return r.stdout.split()

    first = child()            # compiles on a cache miss (numba imported there)
    second = child()
    assert first[:3] == second[:3] and second[0] == "numba"
    assert second[3] == "False"
