"""Interval enclosures contain every sampled value (hypothesis-generated expressions)."""

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from designer import BoundOptions, enclose, interval_eval, sup_abs
from designer.bounds import UnsupportedOperation

UNARY = [ca.sin, ca.cos, ca.atan, ca.tanh, ca.exp, lambda v: v**2, lambda v: v**3, ca.fabs,
         lambda v: ca.sqrt(v * v + 1), lambda v: -v, lambda v: 2 * v, lambda v: 1 / (v * v + 0.5)]
BINARY = [lambda a, b: a + b, lambda a, b: a - b, lambda a, b: a * b, lambda a, b: ca.fmax(a, b),
          lambda a, b: ca.fmin(a, b)]


@st.composite
def expressions(draw):
    x = ca.SX.sym("x", 3)
    pool = [x[0], x[1], x[2], ca.SX(draw(st.floats(-2, 2)))]
    for _ in range(draw(st.integers(1, 7))):
        if draw(st.booleans()):
            pool.append(draw(st.sampled_from(UNARY))(draw(st.sampled_from(pool))))
        else:
            pool.append(draw(st.sampled_from(BINARY))(draw(st.sampled_from(pool)), draw(st.sampled_from(pool))))
    lo = np.array([draw(st.floats(-3, 2)) for _ in range(3)])
    hi = lo + np.array([draw(st.floats(0, 3)) for _ in range(3)])
    return ca.Function("g", [x], [pool[-1]]), lo, hi


@settings(max_examples=120, deadline=None)
@given(expressions())
def test_enclosure_contains_samples(case):
    fn, lo, hi = case
    rng = np.random.default_rng(0)
    P = rng.uniform(lo, hi, (4000, 3))
    vals = np.asarray(fn.map(P.shape[0])(P.T)).ravel()
    for elo, ehi in (interval_eval(fn, lo, hi), enclose(fn, lo, hi, options=BoundOptions(splits=3, refine_rounds=2))):
        assert np.all(vals >= np.ravel(elo)[0] - 1e-12) and np.all(vals <= np.ravel(ehi)[0] + 1e-12)


def test_subdivision_tightens():
    x = ca.SX.sym("x")
    fn = ca.Function("g", [x], [x * (1 - x)])  # dependency problem: naive interval is loose
    naive = interval_eval(fn, [0.0], [1.0])
    tight = enclose(fn, [0.0], [1.0], options=BoundOptions(splits=16, refine_rounds=10))
    assert naive[1][0, 0] >= 1.0 - 1e-12
    assert 0.25 <= tight[1][0] <= 0.26


def test_affine_is_exact():
    x = ca.SX.sym("x", 2)
    b = sup_abs(ca.Function("g", [x], [3 * x[0] - 2 * x[1] + 1 - x[0]]), [-1, -1], [1, 1])[0]
    assert b.upper == pytest.approx(5.0, rel=1e-14) and b.sampled == pytest.approx(5.0)


def test_trig_extrema_detected():
    x = ca.SX.sym("x")
    lo, hi = enclose(ca.Function("g", [x], [ca.sin(x)]), [0.0], [3.0], options=BoundOptions(splits=1, refine_rounds=0))
    assert hi[0] >= 1.0 and lo[0] <= 0.0


def test_unsupported_operation_is_named():
    x = ca.SX.sym("x")
    with pytest.raises(UnsupportedOperation, match="OP_FLOOR"):
        interval_eval(ca.Function("g", [x], [ca.floor(x)]), [0.0], [1.0])
