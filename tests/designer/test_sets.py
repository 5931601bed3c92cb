"""Set.contains_box / intersects_box (the tube checks' fast path) against the ball tests and brute force."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from designer.spec import BoxSet, Ellipsoid, Polytope


def _random_set(rng, n):
    B = BoxSet(-rng.uniform(0.5, 2, n), rng.uniform(0.5, 2, n))
    lo = rng.uniform(-1, 0.5, n)
    O = BoxSet(lo, lo + rng.uniform(0.1, 1, n))
    E = Ellipsoid.ball(rng.uniform(-1, 1, n), rng.uniform(0.3, 1.0))
    A = rng.normal(size=(3, n))
    Pl = Polytope(A, np.abs(rng.normal(size=3)) + 0.5)
    pick = rng.integers(0, 4)
    return [B & ~O, (B & ~O) & ~E, B | E, B & Pl][pick]


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 10**6), n=st.integers(1, 3))
def test_box_tests_agree_with_the_ball_tests(seed, n):
    rng = np.random.default_rng(seed)
    S = _random_set(rng, n)
    c = rng.uniform(-2, 2, (400, n))
    r = rng.uniform(0, 0.6, (400, n))
    lo, hi = c - r, c + r
    got, ref = S.contains_box(lo, hi), S.contains_ball(c, r)
    # equal up to rounding at exact ties (c ± r vs lo/hi): compare away from them
    far = np.abs(S.contains_ball(c, r * (1 + 1e-9)) ^ S.contains_ball(c, r * (1 - 1e-9))) == 0
    assert np.array_equal(got[far], ref[far])
    # broadcasting (k, 1, n) × (1, M, n) gives the pair matrix
    m = S.contains_box(lo[:20, None, :] + np.zeros((1, 7, n)), hi[:20, None, :] + np.zeros((1, 7, n)))
    assert m.shape == (20, 7)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10**6), n=st.integers(1, 3))
def test_contains_box_is_sound_by_sampling(seed, n):
    """A box reported inside has every sampled point (corners included) inside the set."""
    rng = np.random.default_rng(seed)
    S = _random_set(rng, n)
    c = rng.uniform(-2, 2, (200, n))
    r = rng.uniform(0, 0.5, (200, n))
    inside = S.contains_box(c - r, c + r)
    for k in np.flatnonzero(inside)[:50]:
        t = rng.uniform(-1, 1, (256, n))
        t[:2**n] = np.where((np.arange(2**n)[:, None] >> np.arange(n)) & 1, 1.0, -1.0)[:256]
        assert S.contains(c[k] + t * r[k]).all()


def _box_combination(rng, n):
    B = BoxSet(-rng.uniform(0.5, 2, n), rng.uniform(0.5, 2, n))
    lo = rng.uniform(-1, 0.5, n)
    O = BoxSet(lo, lo + rng.uniform(0.1, 1, n))
    lo2 = rng.uniform(-1.5, 0.5, n)
    P = BoxSet(lo2, lo2 + rng.uniform(0.1, 1.5, n))
    return [B, B & ~O, (B & ~O) | P, ~(O | P) & B, ~O][rng.integers(0, 5)]


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 10**6), n=st.integers(1, 3))
def test_separable_grid_masks_equal_the_point_tests(seed, n):
    """The tensor-grid masks of boxes and their Boolean combinations are bit-identical to
    contains_ball / intersects_ball on the grid's points; sets without a separable form say None."""
    from abstraction import Grid, cell_mask

    rng = np.random.default_rng(seed)
    S = _box_combination(rng, n)
    lower = rng.uniform(-2.5, -1.5, n)
    g = Grid.from_box(lower, lower + rng.uniform(2, 4, n), rng.uniform(0.02, 0.2, n))
    pts = g.points()
    for radius in (0.0, rng.uniform(0, 0.3), rng.uniform(0, 0.3, n)):
        for mode, ref in (("inside", S.contains_ball(pts, radius)), ("touch", S.intersects_ball(pts, radius))):
            np.testing.assert_array_equal(cell_mask(g, S, mode=mode, radius=radius), ref)
    E = Ellipsoid.ball(np.zeros(n), 1.0)
    assert E.ball_mask_on_axes([g.axis_points(k) for k in range(n)], 0.1, True) is None
    assert (S & E).ball_mask_on_axes([g.axis_points(k) for k in range(n)], 0.1, True) is None
    np.testing.assert_array_equal(cell_mask(g, S & E, mode="inside", radius=0.1),
                                  (S & E).contains_ball(pts, 0.1))


def _vertex_test(E, x, r):
    """The reference: every one of the box's 2ⁿ vertices satisfies (v − c)ᵀQ(v − c) ≤ 1, all at once."""
    n = E.dim
    bits = (np.arange(2**n)[:, None] >> np.arange(n)) & 1
    V = np.where(bits == 1, 1.0, -1.0)[None] * r[:, None, :]
    return np.all(E._q(x[:, None, :] + V) <= 1.0, axis=1)


@pytest.mark.parametrize("Q", [np.eye(3) / 0.36, np.diag([2.0, 5.0, 0.5]),
                               np.array([[3.0, 0.5, 0.1], [0.5, 2.0, 0.3], [0.1, 0.3, 4.0]])])
def test_ellipsoid_box_test_equals_the_vertex_test_at_the_boundary(Q):
    """Ellipsoid.contains_ball (a separable pass for diagonal Q, vertex blocks otherwise) gives the vertex
    test's answer on random boxes and on boxes whose farthest vertex lies on the surface to the last bits
    (q = 1 ± a few ulp), where a separable sum in another order could round the other way."""
    E = Ellipsoid(np.array([0.1, -0.2, 0.05]), Q)
    rng = np.random.default_rng(11)
    k = 20000
    x = rng.uniform(-1.0, 1.0, (k, 3))
    r = rng.uniform(0.0, 0.3, (k, 3))
    # boxes with a vertex on the surface: a random surface point v, the box [v − 2r, v] or [v, v + 2r]
    d = rng.standard_normal((k, 3))
    d /= np.sqrt(np.einsum("ki,ij,kj->k", d, E.Q, d))[:, None]
    v = E.center + d
    side = np.sign(d)                                   # the box lies on the centre's side of v
    rb = rng.uniform(0.0, 0.05, (k, 3))
    xb = v - side * rb
    for xx, rr in ((x, r), (xb, rb), (np.nextafter(xb, xb + side), rb)):
        want = _vertex_test(E, xx, rr)
        assert np.array_equal(E.contains_ball(xx, rr), want)
    assert 0 < want.sum() < k                           # both answers occur on the surface
