"""Set.contains_box / intersects_box (the tube checks' fast path) against the ball tests and brute force."""

import numpy as np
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
