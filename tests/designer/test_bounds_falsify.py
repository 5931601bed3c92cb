"""Falsification of designer.bounds: random expressions over every supported operation, random boxes.

For each case, CasADi evaluates the expression at many points of the box (vertices, centre, the poles,
extrema and domain edges that lie inside, random points).  Asserted, with no tolerance:

* every value CasADi computes lies in the enclosure (+inf/−inf only where that endpoint is infinite);
* the enclosure is never inverted or NaN;
* where CasADi meets a NaN in *any* instruction (also one that ``fmin``/``fmax`` hide from the output),
  ``interval_eval`` and ``enclose`` raise :class:`DomainError` instead of returning a bound.

A DomainError where no sample is undefined is allowed (definedness not provable by intervals).
"""

import operator
from fractions import Fraction

import casadi as ca
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from designer.bounds import BoundOptions, DomainError, UnsupportedOperation, enclose, interval_eval

# poles, extrema and domain edges, and their float neighbours
_CORE = [0.0, 1.0, -1.0, 0.5, -0.5, 2.0, -2.0, 3.0] + [k * np.pi / 2 for k in range(-6, 7) if k] + [
    1e-300, -1e-300, 1e-8, 700.0, 710.0, -745.0, 1e16, -1e16, 1e150, 1e300, -1e300]
SPECIAL = sorted({v for c in _CORE for v in (c, np.nextafter(c, np.inf), np.nextafter(c, -np.inf))})
WIDTHS = [0.0, 5e-324, 1e-300, 1e-16, 1e-14, 1e-10, 1e-6, 1e-3, 0.1, 0.5, 1.0, 2.0, 4.0, 10.0]


def _constpow(c):
    return lambda v: ca.SX.binary(ca.OP_CONSTPOW, v, ca.SX(c))


UNARY = {
    "sin": ca.sin, "cos": ca.cos, "tan": ca.tan, "atan": ca.atan, "tanh": ca.tanh, "sinh": ca.sinh,
    "cosh": ca.cosh, "exp": ca.exp, "expm1": ca.expm1, "log": ca.log, "log1p": ca.log1p, "sqrt": ca.sqrt,
    "asin": ca.asin, "acos": ca.acos, "asinh": ca.asinh, "acosh": ca.acosh, "atanh": ca.atanh,
    "fabs": ca.fabs, "sq": lambda v: v * v, "neg": lambda v: -v, "twice": lambda v: 2 * v,
    "inv": lambda v: 1 / v, "cube": lambda v: v**3, "pow-2": lambda v: v**-2,
    "pow2.5": _constpow(2.5), "pow-1.5": _constpow(-1.5), "pow0.3": _constpow(0.3),
}
BINARY = {
    "add": lambda a, b: a + b, "sub": lambda a, b: a - b, "mul": lambda a, b: a * b, "div": lambda a, b: a / b,
    "fmin": ca.fmin, "fmax": ca.fmax, "pow": lambda a, b: a**b, "hypot": ca.hypot,
}
_BIN_OPS = {ca.OP_ADD, ca.OP_SUB, ca.OP_MUL, ca.OP_DIV, ca.OP_FMIN, ca.OP_FMAX, ca.OP_POW, ca.OP_CONSTPOW,
            ca.OP_HYPOT}
N_IN = 3


@st.composite
def intervals(draw):
    kind = draw(st.sampled_from(["random", "touch", "straddle", "point", "special-point", "wide"]))
    if kind == "random":
        a = draw(st.floats(-6, 6))
        return a, a + draw(st.sampled_from(WIDTHS))
    s = draw(st.sampled_from(SPECIAL))
    if kind == "point":
        a = draw(st.floats(-6, 6))
        return a, a
    if kind == "special-point":
        return s, s
    w = draw(st.sampled_from(WIDTHS))
    if kind == "touch":
        return (s, s + w) if draw(st.booleans()) else (s - w, s)
    if kind == "straddle":
        return s - w, s + draw(st.sampled_from(WIDTHS))
    return -draw(st.sampled_from([1.0, 10.0, 1e3, 1e300])), draw(st.sampled_from([1.0, 10.0, 1e3, 1e300]))


@st.composite
def cases(draw):
    x = ca.SX.sym("x", N_IN)
    pool = [x[0], x[1], x[2], ca.SX(draw(st.sampled_from(SPECIAL + [0.1, -0.3, 1.5, 2.5])))]
    names = ["x0", "x1", "x2", str(pool[3])]
    for _ in range(draw(st.integers(1, 6))):
        if draw(st.integers(0, 2)):
            name = draw(st.sampled_from(sorted(UNARY)))
            i = draw(st.integers(0, len(pool) - 1))
            pool.append(UNARY[name](pool[i]))
            names.append(f"{name}({names[i]})")
        else:
            name = draw(st.sampled_from(sorted(BINARY)))
            i, j = draw(st.integers(0, len(pool) - 1)), draw(st.integers(0, len(pool) - 1))
            pool.append(BINARY[name](pool[i], pool[j]))
            names.append(f"{name}({names[i]}, {names[j]})")
    box = [draw(intervals()) for _ in range(N_IN)]
    lo = np.array([b[0] for b in box])
    hi = np.array([b[1] for b in box])
    return ca.Function("g", [x], [pool[-1]]), names[-1], lo, hi


def reference(fn: ca.Function, P: np.ndarray):
    """CasADi's value of ``fn`` at the points ``P`` (N, n) and, per point, whether any instruction is NaN.

    Each instruction is evaluated with CasADi's own numerics (``DM.unary``/``DM.binary``), so a NaN that
    ``fmax`` discards later is still seen.
    """
    N = P.shape[0]
    w = [None] * fn.sz_w()
    nan = np.zeros(N, bool)
    out = np.zeros((N, fn.nnz_out(0)))
    for k in range(fn.n_instructions()):
        op, i_in, o = fn.instruction_id(k), fn.instruction_input(k), fn.instruction_output(k)
        if op == ca.OP_INPUT:
            v = P[:, i_in[1]].copy()
        elif op == ca.OP_CONST:
            v = np.full(N, fn.instruction_constant(k))
        elif op == ca.OP_OUTPUT:
            out[:, o[1]] = w[i_in[0]]
            continue
        elif op in _BIN_OPS:
            v = np.asarray(ca.DM.binary(op, ca.DM(w[i_in[0]]), ca.DM(w[i_in[1]]))).ravel()
        else:
            v = np.asarray(ca.DM.unary(op, ca.DM(w[i_in[0]]))).ravel()
        nan |= np.isnan(v)
        w[o[0]] = v
    return out, nan


def sample_points(lo, hi, n, rng):
    """Vertices, centre, and points mixing each axis's endpoints, special values inside and random ones."""
    d = lo.size
    bits = (np.arange(2**d)[:, None] >> np.arange(d)) & 1
    pts = [np.where(bits == 1, hi, lo), (0.5 * lo + 0.5 * hi)[None]]
    cand = []
    for a, b in zip(lo, hi):
        inside = [s for s in SPECIAL if a <= s <= b]
        cand.append(np.array([a, b, 0.5 * a + 0.5 * b] + inside))
    mix = np.stack([c[rng.integers(0, c.size, n)] for c in cand], axis=1)
    rand = rng.uniform(lo, hi, (n, d))
    pick = rng.random((n, d)) < 0.5
    pts.append(np.where(pick, mix, rand))
    pts.append(rng.uniform(lo, hi, (n, d)))
    return np.clip(np.vstack(pts), lo, hi)   # halves of subnormals round out of the box


def check(fn, name, lo, hi, n_samples, rng, stats=None):
    P = sample_points(lo, hi, n_samples, rng)
    vals, nan = reference(fn, P)
    direct = np.asarray(fn.map(P.shape[0])(P.T)).T
    # the reference evaluator must agree with CasADi's own evaluation, else the check means nothing
    assert np.array_equal(vals, direct, equal_nan=True), f"reference evaluator disagrees with CasADi on {name}"
    undefined = bool(nan.any())
    opts = BoundOptions(splits=2, refine_rounds=1, refine_keep=4, domain_rounds=3, max_boxes=64, samples=0)
    for method in ("interval_eval", "enclose"):
        try:
            if method == "interval_eval":
                elo, ehi = (np.ravel(v) for v in interval_eval(fn, lo, hi))
            else:
                elo, ehi = enclose(fn, lo, hi, options=opts)
        except DomainError as e:
            assert str(e) and "\n" not in str(e)
            if stats is not None:
                stats["raised" if undefined else "conservative"] += 1
            continue
        where = f"{method} of {name} on {list(zip(lo, hi))}"
        assert not undefined, f"{where}: CasADi meets NaN at {P[np.argmax(nan)]} but a bound was returned"
        assert np.all(elo <= ehi), f"{where}: inverted/NaN enclosure [{elo}, {ehi}]"
        v = vals[:, 0]
        fin = np.isfinite(v)
        bad = fin & ((v < elo[0]) | (v > ehi[0]))
        bad |= (v == np.inf) & (ehi[0] != np.inf)
        bad |= (v == -np.inf) & (elo[0] != -np.inf)
        assert not bad.any(), (f"{where}: CasADi gives {v[np.argmax(bad)]!r} at {P[np.argmax(bad)].tolist()}, "
                               f"outside [{elo[0]!r}, {ehi[0]!r}]")
        if stats is not None:
            stats["bounded"] += 1
    if stats is not None:
        stats["samples"] += P.shape[0]


@settings(max_examples=150, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(cases())
def test_enclosures_contain_casadi_values(case):
    fn, name, lo, hi = case
    check(fn, name, lo, hi, 120, np.random.default_rng(0))


@pytest.mark.slow
@settings(max_examples=1200, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(cases())
def test_enclosures_contain_casadi_values_many(case):
    fn, name, lo, hi = case
    check(fn, name, lo, hi, 450, np.random.default_rng(1))   # ≥ 1200 × 900 ≈ 1.1e6 samples


# ---------------------------------------------------------------------------------------------------
# tan around its poles, decided exactly: (k + 1/2)π against the floats next to it
_PI = Fraction(314159265358979323846264338327950288419716939937510582097494459, 10**62)


def _pole_floats(ks):
    """Largest float below and smallest above each pole (k + 1/2)π (a pole is never a float)."""
    below = []
    for k in ks:
        p = (Fraction(int(k)) + Fraction(1, 2)) * _PI
        f = float(p)
        if Fraction(f) > p:
            f = np.nextafter(f, -np.inf)
        below.append(f)
    below = np.array(below)
    return below, np.nextafter(below, np.inf)


def tan_sweep(n: int, seed: int):
    rng = np.random.default_rng(seed)
    ks = np.arange(-60, 61)
    below, above = _pole_floats(ks)
    i = rng.integers(0, ks.size, n)
    centre = np.where(rng.random(n) < 0.5, below[i], above[i])
    off = rng.choice([0.0, 1e-16, 1e-15, 1e-14, 1e-12, 1e-8, 1e-3, 0.5], n) * rng.uniform(-1, 1, n)
    wid = rng.choice([0.0, 1e-16, 1e-14, 1e-12, 1e-8, 1e-3, 1.0], n) * rng.random(n)
    lo = centre + off - wid * rng.random(n)
    hi = np.maximum(lo + wid, lo)
    straddles = (lo <= below[i]) & (hi >= above[i])
    x = ca.SX.sym("x")
    fn = ca.Function("t", [x], [ca.tan(x)])
    elo, ehi = (np.ravel(v) for v in interval_eval(fn, lo[:, None], hi[:, None]))
    return lo, hi, straddles, elo, ehi, fn


@pytest.mark.parametrize("n", [40_000, pytest.param(1_000_000, marks=pytest.mark.slow)])
def test_tan_never_misses_a_pole(n):
    lo, hi, straddles, elo, ehi, fn = tan_sweep(n, 7)
    assert straddles.sum() > n // 10
    missed = straddles & ~((elo == -np.inf) & (ehi == np.inf))
    assert not missed.any(), f"{missed.sum()} of {straddles.sum()} pole-straddling intervals missed"
    assert np.all(elo <= ehi)
    # where no pole is inside, CasADi's values at both endpoints are enclosed
    ok = ~straddles & np.isfinite(elo)
    for pts in (lo[ok], hi[ok]):
        v = np.asarray(fn.map(pts.size)(pts[None])).ravel()
        assert np.all((elo[ok] <= v) & (v <= ehi[ok]))


# ---------------------------------------------------------------------------------------------------
x = ca.SX.sym("x")
y = ca.SX.sym("y")
UNSUPPORTED = {
    "OP_FMOD": ca.fmod(x, y), "OP_COPYSIGN": ca.copysign(x, y), "OP_ERF": ca.erf(x), "OP_ERFINV": ca.erfinv(x),
    "OP_ATAN2": ca.atan2(x, y), "OP_REMAINDER": ca.remainder(x, y),
}
# piecewise-constant and switching operations: exact interval images (comparisons give [0, 1] when
# undecided, if_else the hull of its branches); checked against CasADi at every sample below
PIECEWISE = {
    "floor": ca.floor(3 * x), "ceil": ca.ceil(2 * x - y), "sign": ca.sign(x - 1) * y,
    "lt": (x < y) + 0.5 * (x <= 2 * y), "eq": ca.if_else(y == 1, -x, 2 * x), "ne": (x != y) * x,
    "logic": ca.logic_and(x > 0.9, ca.logic_or(y < 1.5, ca.logic_not(x - 1))),
    "switched": ca.if_else(ca.floor(y) == 1, x * x - y, ca.sin(x) + y),
}


@pytest.mark.parametrize("name", sorted(PIECEWISE))
def test_piecewise_operations_enclose_every_value(name, rng):
    fn = ca.Function("g", [ca.vertcat(x, y)], [PIECEWISE[name]])
    for _ in range(300):
        c = rng.uniform(-2, 3, 2)
        w = rng.choice([0.0, 1e-9, 0.3, 1.0, 2.5], 2)
        lo, hi = np.round(c - w, 1), np.round(c + w, 1)   # endpoints on round values hit the switches
        blo, bhi = interval_eval(fn, lo, hi)
        pts = np.vstack([rng.uniform(lo, hi, (60, 2)), lo, hi, [lo[0], hi[1]], [hi[0], lo[1]]])
        vals = np.asarray(fn.map(pts.shape[0])(pts.T), float).ravel()
        assert blo[0] <= blo[0] <= bhi[0]
        assert np.all(vals >= blo[0]) and np.all(vals <= bhi[0]), (name, lo, hi, blo, bhi)
        elo, ehi = enclose(fn, lo, hi)
        assert np.all(vals >= elo[0]) and np.all(vals <= ehi[0]), (name, lo, hi, elo, ehi)


@pytest.mark.parametrize("op", sorted(UNSUPPORTED))
def test_operations_without_rule_are_rejected(op):
    # no interval rule (yet): refused, never guessed (floor & co. were once taken for affine: their
    # Jacobian is structurally 0, and f(centre) was returned)
    fn = ca.Function("g", [ca.vertcat(x, y)], [UNSUPPORTED[op]])
    with pytest.raises(UnsupportedOperation, match=op):
        interval_eval(fn, [0.5, 1.0], [1.5, 2.0])
    with pytest.raises(UnsupportedOperation, match=op):
        enclose(fn, [0.5, 1.0], [1.5, 2.0])


# ---------------------------------------------------------------------------------------------------
def _extreme_floats(rng, n):
    """Floats over the whole exponent range, with signs, zeros, subnormals and exact small integers."""
    m = rng.uniform(1, 2, n) * rng.choice([-1.0, 1.0], n)
    e = rng.integers(-1074, 1024, n)
    v = np.ldexp(m, e)
    v = np.where(rng.random(n) < 0.1, rng.integers(-8, 9, n).astype(float), v)
    v = np.where(rng.random(n) < 0.05, np.ldexp(rng.integers(1, 9, n).astype(float), -1074), v)
    return np.where(np.isfinite(v), v, np.finfo(float).max)


@pytest.mark.parametrize("op", ["sum", "prod", "quot"])
def test_directed_rounding_of_basic_operations(op):
    """Round-down/up of + × ÷ bracket the exact result, tightly, and do not move exact results."""
    from designer import bounds as bd

    rng = np.random.default_rng(3)
    a, b = _extreme_floats(rng, 3000), _extreme_floats(rng, 3000)
    # mix in nearby magnitudes, where cancellation and exact results are frequent
    b = np.where(rng.random(a.size) < 0.5, a * rng.choice([-1.0, 0.5, 3.0, -0.75], a.size), b)
    if op == "quot":
        b = np.where(b == 0, 1.0, b)
    with np.errstate(all="ignore"):
        lo, hi = {"sum": bd._sum, "prod": bd._prod, "quot": bd._quot}[op](a, b)
        near = {"sum": a + b, "prod": a * b, "quot": a / b}[op]
    for ai, bi, l, h, r in zip(a, b, lo, hi, near):
        exact = {"sum": operator.add, "prod": operator.mul, "quot": operator.truediv}[op](Fraction(ai), Fraction(bi))
        if not np.isfinite(r):   # overflow: only the side towards the finite range is a number
            assert (l == np.finfo(float).max and h == np.inf) or (l == -np.inf and h == -np.finfo(float).max)
            continue
        assert Fraction(l) <= exact <= Fraction(h), (op, ai, bi)
        assert h <= np.nextafter(np.nextafter(l, np.inf), np.inf), (op, ai, bi)   # at most two ulps wide
        # inside the range where the error-free transformations are exact, the rounding is exact too
        safe = op == "sum" or abs(r) >= np.finfo(float).tiny
        if safe and Fraction(r) == exact:
            assert l == h == r, (op, ai, bi)
        elif safe:
            assert h == np.nextafter(l, np.inf), (op, ai, bi)
