"""Interval enclosures contain every sampled value (hypothesis-generated expressions), and the
regressions of the soundness review (see also test_bounds_falsify.py)."""

from fractions import Fraction

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from designer import BoundOptions, enclose, interval_eval, sup_abs
from designer.bounds import DomainError, UnsupportedOperation
from designer.model import ModelError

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
    with pytest.raises(UnsupportedOperation, match="OP_ERF"):
        interval_eval(ca.Function("g", [x], [ca.erf(x)]), [0.0], [1.0])
    # floor has an exact rule now: the image of [0, 1] is {0, 1}
    lo, hi = interval_eval(ca.Function("g", [x], [ca.floor(x)]), [0.0], [1.0])
    assert (float(np.ravel(lo)[0]), float(np.ravel(hi)[0])) == (0.0, 1.0)


# ---------------------------------------------------------------------------------------------------
# Regressions: the review's counterexamples, verbatim (each failed before the fix)


def _f(e, *syms):
    z = ca.vertcat(*syms)
    return ca.Function("g", [z], [e])


def _casadi(fn, pts):
    P = np.atleast_2d(np.asarray(pts, float))
    return np.asarray(fn.map(P.shape[0])(P.T)).ravel()


def test_tan_pole_at_float_half_pi_is_detected():
    # float π/2 lies *below* the pole, so [np.pi/2, 2] contains it; was the inverted [1.6e16, −2.19]
    x = ca.SX.sym("x")
    fn = _f(ca.tan(x), x)
    lo, hi = interval_eval(fn, [np.pi / 2], [2.0])
    assert lo[0, 0] == -np.inf and hi[0, 0] == np.inf
    b = sup_abs(fn, [np.pi / 2], [2.0])[0]
    assert b.sampled >= 1.6e16 and b.upper == np.inf   # was upper 298 against sampled 1.6e16


def test_tan_pole_at_negative_endpoint_is_detected():
    # hi·(1 + 1e-15) tightened for hi < 0: [−2, −np.pi/2] (contains −π/2) gave [2.185, −1.6e16]
    x = ca.SX.sym("x")
    lo, hi = interval_eval(_f(ca.tan(x), x), [-2.0], [-np.pi / 2])
    assert lo[0, 0] == -np.inf and hi[0, 0] == np.inf


@pytest.mark.parametrize("fun, lo, hi, at", [
    # intervals just past an extremum at large negative x: the float-π test missed the extremum
    (ca.cos, -3141592653588.97, -3141592653586.6514, -3141592653586.652),   # CasADi: −0.9999999780214059
    (ca.sin, -3141592653587.663, -3141592653585.0806, -3141592653585.081),  # CasADi: −0.9999999789454046
])
def test_sin_cos_extrema_at_large_negative_arguments(fun, lo, hi, at):
    x = ca.SX.sym("x")
    fn = _f(fun(x), x)
    elo, ehi = interval_eval(fn, [lo], [hi])
    v = _casadi(fn, [[at]])[0]
    assert elo[0, 0] <= v <= ehi[0, 0]   # was lower bound −0.99999996 / −0.9999992
    assert elo[0, 0] == -1.0


def test_pow_symbolic_exponent_with_negative_base():
    # x ∈ [−2, −1], y = 2 a symbol with interval [2, 2]: true range [1, 4]; was ±1e-323
    z = ca.SX.sym("z", 2)
    fn = _f(z[0] ** z[1], z)
    assert _casadi(fn, [[-2, 2], [-1, 2]]).tolist() == [4.0, 1.0]   # CasADi: C pow, integer y allowed
    for lo, hi in (interval_eval(fn, [-2, 2], [-1, 2]), enclose(fn, [-2, 2], [-1, 2])):
        assert 1 - 1e-12 <= np.ravel(lo)[0] <= 1 and 4 <= np.ravel(hi)[0] <= 4 + 1e-12
    # y an expression: z1 + 1 on z1 ∈ [1, 1]; an odd power keeps the sign
    lo, hi = interval_eval(_f(z[0] ** (z[1] + 1), z), [-2, 1], [-1, 1])
    assert 1 - 1e-12 <= lo[0, 0] <= 1 and 4 <= hi[0, 0] <= 4 + 1e-12
    lo, hi = interval_eval(fn, [-2, 3], [-1, 3])
    assert -8 - 1e-12 <= lo[0, 0] <= -8 and -1 <= hi[0, 0] <= -1 + 1e-12
    # a negative base to a non-integer (or not provably integer) power is NaN in CasADi: undefined
    assert np.isnan(_casadi(fn, [[-2, 2.5]])[0])
    for lo, hi in (([-2, 2.5], [-1, 2.5]), ([-2, 2], [-1, 3])):
        with pytest.raises(DomainError, match="pow"):
            interval_eval(fn, lo, hi)
        with pytest.raises(DomainError, match="pow"):
            enclose(fn, lo, hi)


def test_fmax_does_not_hide_sqrt_of_negative():
    # fmax(sqrt(z0), z1): CasADi returns −0.468 at z0 = −2.05 (sqrt → NaN, fmax(NaN, a) = a), but the
    # clipped sqrt gave [−1e-323, 0.63]; the model is undefined there
    z = ca.SX.sym("z", 2)
    fn = _f(ca.fmax(ca.sqrt(z[0]), z[1]), z)
    lo, hi = [-2.05, -0.468], [0.40, -0.465]
    assert _casadi(fn, [[-2.05, -0.468]])[0] == -0.468
    for call in (lambda: interval_eval(fn, lo, hi), lambda: enclose(fn, lo, hi), lambda: sup_abs(fn, lo, hi)):
        with pytest.raises(DomainError) as e:
            call()
        msg = str(e.value)
        assert "sqrt of an argument in [-2.05" in msg and "negative" in msg and "z ∈ [-2.05, 0.4]" in msg
        assert "\n" not in msg and "shrink X'/U' or guard the expression" in msg
    assert issubclass(DomainError, ModelError) and issubclass(DomainError, ValueError)
    with pytest.raises(DomainError, match=r"sqrt of an argument in \[-2.05, 0.4\] \(possibly negative\)"):
        interval_eval(fn, lo, hi)
    with pytest.raises(DomainError, match="the model is undefined there"):   # a sub-box proves it
        enclose(fn, lo, hi)


@pytest.mark.parametrize("op, lo, hi", [
    (ca.log, -1.0, 1.0), (ca.asin, 0.5, 1.5), (ca.acos, -1.5, 0.0), (ca.acosh, 0.0, 2.0), (ca.atanh, 0.5, 2.0),
    (ca.log1p, -2.0, 0.0), (lambda v: v**2.5, -1.0, 1.0), (lambda v: 1 / (v + ca.sqrt(v)), -1.0, 1.0),
])
def test_fmax_does_not_hide_other_domain_errors(op, lo, hi):
    # each was clipped into its domain (or had no rule); fmax(·, −10) hides CasADi's NaN from the output
    x = ca.SX.sym("x")
    fn = _f(ca.fmax(op(x), -10.0), x)
    with pytest.raises(DomainError):
        interval_eval(fn, [lo], [hi])
    with pytest.raises(DomainError):
        enclose(fn, [lo], [hi])


def test_division_by_an_interval_containing_zero():
    z = ca.SX.sym("z", 2)
    # a pole: unbounded (CasADi: ±inf), so certify's χ/ψ bounds report it as unbounded
    lo, hi = interval_eval(_f(1 / z[0], z), [-1, 0], [1, 0])
    assert lo[0, 0] == -np.inf and hi[0, 0] == np.inf
    assert enclose(_f(1 / z[0], z), [0.5, 0], [1, 0])[1][0] <= 2 + 1e-12   # away from 0: finite
    # 0/0 is NaN in CasADi: undefined, even behind fmax
    assert np.isnan(_casadi(_f(z[0] / z[1], z), [[0, 0]])[0])
    with pytest.raises(DomainError, match="0/0"):
        interval_eval(_f(ca.fmax(z[0] / z[1], 0), z), [-1, -1], [1, 1])
    with pytest.raises(DomainError, match="0/0"):
        enclose(_f(ca.fmax(z[0] / z[1], 0), z), [-1, -1], [1, 1])


@pytest.mark.parametrize("expr, lo, hi, want", [
    # no false "undefined": arguments that only touch a domain edge, or only look like leaving it
    (lambda v: ca.sqrt(v * v + 1), -3, 3, (1, np.sqrt(10))),
    (lambda v: ca.sqrt(1 - v * v), -1, 1, (0, 1)),
    (lambda v: ca.sqrt(v - 1), 1, 2, (0, 1)),
    (lambda v: ca.asin(v / 2), -2, 2, (-np.pi / 2, np.pi / 2)),
    (lambda v: ca.acos(ca.cos(v)), -4, 4, (0, np.pi)),
    (lambda v: ca.sqrt(1 + ca.sin(v)), -3, 3, (0, np.sqrt(2))),
    (lambda v: ca.sqrt(ca.log(v)), 1, 2, (0, np.sqrt(np.log(2)))),
    (lambda v: ca.log(v), 0, 1, (-np.inf, 0)),
    (lambda v: ca.sqrt(v * v - 2 * v + 1.01), 0, 2, (0.1, np.sqrt(1.01))),   # needs refinement
])
def test_no_false_domain_error(expr, lo, hi, want):
    x = ca.SX.sym("x")
    elo, ehi = enclose(_f(expr(x), x), [lo], [hi])
    assert elo[0] <= want[0] + 1e-9 and ehi[0] >= want[1] - 1e-9
    assert elo[0] >= want[0] - 0.05 and ehi[0] <= want[1] + 0.05


def test_affine_fast_path_is_proven_for_reals_and_floats():
    # the centred form used float f(c) and widened by a few ulps of |f(c)| + radius: with cancellation
    # the real range was missed ([−0.05, 0.05] for a real range inside [0.055, 0.156])
    x = ca.SX.sym("x")
    for e, (a, b) in [(0.1 * (x + 1e16) - 1e15, (0.0, 1.0)), ((x + 1e16) - (1e16 - 2), (0.0, 1.0))]:
        fn = _f(e, x)
        lo, hi = enclose(fn, [a], [b])
        # exact real range of the affine graph (its float constants taken exactly): the endpoint values
        ends = [_exact_affine(fn, t) for t in (a, b)]
        assert Fraction(lo[0]) <= min(ends) and max(ends) <= Fraction(hi[0])
        v = _casadi(fn, np.linspace(a, b, 101)[:, None])
        assert np.all((lo[0] <= v) & (v <= hi[0]))


def _exact_affine(fn, t):
    """Exact real value of an SX graph of + − × at x = t (constants and t as exact rationals)."""
    w = {}
    ops = {ca.OP_ADD: lambda a, b: a + b, ca.OP_SUB: lambda a, b: a - b, ca.OP_MUL: lambda a, b: a * b,
           ca.OP_NEG: lambda a, b: -a, ca.OP_TWICE: lambda a, b: 2 * a}
    for k in range(fn.n_instructions()):
        op, i_in, o = fn.instruction_id(k), fn.instruction_input(k), fn.instruction_output(k)
        if op == ca.OP_INPUT:
            w[o[0]] = Fraction(t)
        elif op == ca.OP_CONST:
            w[o[0]] = Fraction(fn.instruction_constant(k))
        elif op == ca.OP_OUTPUT:
            return w[i_in[0]]
        else:
            w[o[0]] = ops[op](w[i_in[0]], w.get(i_in[1]) if len(i_in) > 1 else None)
    raise AssertionError


def test_strict_numerics_do_not_break_the_rules():
    # overflow and pow(0, negative) raised FloatingPointError under np.seterr(all="raise")
    x = ca.SX.sym("x")
    lo, hi = interval_eval(_f(x * x, x), [1e200], [1e201])
    assert hi[0, 0] == np.inf and lo[0, 0] <= np.finfo(float).max
    lo, hi = interval_eval(_f(x**-1.5, x), [0.0], [1.0])
    assert lo[0, 0] <= 1 <= lo[0, 0] + 1e-12 and hi[0, 0] == np.inf


def test_interval_is_never_inverted_and_point_boxes_are_tight():
    x = ca.SX.sym("x")
    for e in (ca.tan(x), ca.sin(x), ca.cos(x), ca.exp(x), ca.atan(x)):
        for v in (np.pi / 2, -np.pi / 2, 1e22, -7.5, 0.0):
            lo, hi = interval_eval(_f(e, x), [v], [v])
            c = _casadi(_f(e, x), [[v]])[0]
            assert lo[0, 0] <= c <= hi[0, 0] and hi[0, 0] - lo[0, 0] <= 1e-13 * max(1.0, abs(c))
