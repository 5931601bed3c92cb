"""Sound enclosures of CasADi expressions over boxes (interval arithmetic on the expression graph).

:func:`interval_eval` walks the instruction list of a compiled SX ``casadi.Function`` and evaluates
every operation on intervals, vectorized over a batch of boxes.  :func:`enclose` tightens this by
subdividing the box (uniform split, then branch-and-bound on the sub-boxes that attain the bound) and
returns the union.  For affine expressions of + − × ÷ :func:`enclose` uses the exact centred form,
widened by a running bound on CasADi's own rounding error.

What is proven.  For every point z of a box, the interval returned for it contains both the
real-number value of the expression graph at z and the value CasADi's own floating-point evaluation
returns at z.  An endpoint ±inf means "unbounded" (a pole, a division by an interval containing 0, an
overflow); an interval is never inverted.  The proof rests on

* ``+ − × ÷`` and ``sqrt`` being IEEE-754 round-to-nearest: each endpoint is rounded in the proven
  direction *exactly* — error-free transformations (TwoSum, Dekker's product, the exact division
  remainder) tell whether the nearest float already is a bound — so an exact result such as
  ``1 − 1·1 = 0`` is not pushed past a domain edge, and an inexact one moves one ulp outwards (for
  subnormal results and overflow, where those transformations fail, both sides move one ulp);
* numpy's and the C library's elementary functions (exp, sin, pow, …) erring by at most 4 ulp: their
  endpoint values are widened by at least 8 ulp (numpy's value to the true one, and on to CasADi's),
  except at the exact points (exp 0 = 1, log 1 = 0, sin 0 = 0, …), and clipped to the function's range;
* the rules' own mathematics (monotonicity, the extrema of sin/cos, the poles of tan) decided with π
  enclosed in ``[np.pi, nextafter(np.pi, 4)]`` (float π is *below* π), never with float π.

Undefined values.  Where an operation may be applied outside its domain on a box (sqrt/log of a
negative number, asin beyond ±1, a negative base to a non-integer power, …) or may produce NaN (0/0,
0·∞, ∞ − ∞, sin ∞), CasADi returns NaN there — and ``fmin``/``fmax`` silently drop a NaN operand, so
the NaN need not even reach the output.  No enclosure is returned then: :class:`DomainError` is raised
instead.  :func:`interval_eval` raises as soon as definedness is not proven on one of its boxes;
:func:`enclose` first bisects the sub-boxes where it is not proven (``BoundOptions.domain_rounds``), so
overestimation alone (``sqrt(x·x − 2x + 1.01)``) does not count as undefined, and raises when some
sub-box is proven undefined or stays unproven.

Every bound also comes with a *sampled* value (random points, vertices, centre), which is a lower bound
on the supremum: :class:`Bound` shows both, so the user sees how tight the proven bound is.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from .errors import UserError
from .model import ModelError

__all__ = ["Bound", "BoundOptions", "DomainError", "interval_eval", "enclose", "sample_range", "sup_abs",
           "UnsupportedOperation"]


class UnsupportedOperation(UserError, NotImplementedError):
    """The expression uses a CasADi operation that has no interval rule here (the model's to change)."""


class DomainError(ModelError):
    """The model is (or is not provably) defined on the box: an operation may leave its domain or yield NaN.

    ``operation``: what failed, with its argument intervals; ``box``: the input box, as ``(lo, hi)``;
    ``proven``: True when some point of the box is proven undefined, False when definedness merely
    could not be proven (interval arithmetic overestimates; refine the box or guard the expression).
    """

    def __init__(self, message: str, *, operation: str = "", box=None, proven: bool = True):
        super().__init__(message)
        self.operation = operation
        self.box = box
        self.proven = proven


@dataclass(frozen=True)
class BoundOptions:
    """How hard :func:`enclose` works.

    ``splits``: uniform subdivisions per axis before branch-and-bound (total boxes capped by
    ``max_boxes``); ``refine_rounds``: bisection rounds on the boxes attaining the bound;
    ``domain_rounds``: bisection rounds on the sub-boxes where definedness is not yet proven, before
    :class:`DomainError` is raised; ``samples``: random points for the sampled lower bound.
    """

    splits: int = 4
    max_boxes: int = 4096
    refine_rounds: int = 8
    refine_keep: int = 64
    samples: int = 2000
    seed: int = 0
    domain_rounds: int = 12

    def __post_init__(self) -> None:
        if self.splits < 1:
            raise ValueError(f"BoundOptions.splits must be >= 1, got {self.splits}")
        if self.max_boxes < 1:
            raise ValueError(f"BoundOptions.max_boxes must be >= 1, got {self.max_boxes}")
        if self.refine_rounds < 0 or self.refine_keep < 1:
            raise ValueError("BoundOptions.refine_rounds must be >= 0 and refine_keep >= 1")
        if self.samples < 0:
            raise ValueError(f"BoundOptions.samples must be >= 0, got {self.samples}")
        if self.domain_rounds < 0:
            raise ValueError(f"BoundOptions.domain_rounds must be >= 0, got {self.domain_rounds}")


@dataclass(frozen=True)
class Bound:
    """A proven ``upper`` bound beside a ``sampled`` lower bound of the same supremum."""

    upper: float
    sampled: float

    @property
    def ratio(self) -> float:
        """upper / sampled (≥ 1 up to rounding; ∞ when the sampled value is 0)."""
        return float(self.upper / self.sampled) if self.sampled > 0 else (1.0 if self.upper == 0 else np.inf)

    def __repr__(self) -> str:
        return f"Bound(upper={self.upper:.6g}, sampled={self.sampled:.6g}, ratio={self.ratio:.3f})"


# ---------------------------------------------------------------------------------------------------
# directed rounding of the basic operations (all callers run under np.errstate(all="ignore"))
_INF = np.inf
_MAX = np.finfo(float).max
_PI_LO = np.pi                      # float π is below π ...
_PI_HI = np.nextafter(np.pi, 4.0)   # ... and its successor above: π ∈ [_PI_LO, _PI_HI]
_HALF_PI_HI = np.nextafter(_PI_HI / 2, 4.0)
_LIB = 8                            # ulps (at least) of widening for library functions (see module doc)
_SPLIT = 134217729.0                # 2^27 + 1, Veltkamp's splitting constant
_NORMAL = np.finfo(float).tiny      # smallest normal float


def _down(a: np.ndarray, k: int = 1) -> np.ndarray:
    """At least ``k`` floats below ``a`` (exactly one for k = 1)."""
    if k == 1:
        return np.nextafter(a, -_INF)
    # one pass instead of k: a step is at most twice |a|'s spacing within k ≪ 2^52 steps, and the
    # final nextafter absorbs the rounding of the subtraction
    with np.errstate(all="ignore"):
        b = np.nextafter(a - (2 * k) * np.spacing(np.abs(a)), -_INF)
    return np.where(np.isfinite(a), b, np.nextafter(a, -_INF))   # ∞ → the largest float, as for k = 1


def _up(a: np.ndarray, k: int = 1) -> np.ndarray:
    """At least ``k`` floats above ``a`` (exactly one for k = 1)."""
    if k == 1:
        return np.nextafter(a, _INF)
    with np.errstate(all="ignore"):
        b = np.nextafter(a + (2 * k) * np.spacing(np.abs(a)), _INF)
    return np.where(np.isfinite(a), b, np.nextafter(a, _INF))


def _directed(s, e):
    """Round-down and round-up of the real ``s + e`` given the nearest float ``s`` and the sign of the
    exact error ``e`` (NaN: unknown — both sides move one ulp, which is always enough)."""
    return np.where(e >= 0, s, _down(s)), np.where(e <= 0, s, _up(s))


def _sum(a, b):
    """(round-down, round-up) of the real sum a + b: TwoSum's error term is exact barring overflow."""
    s = a + b
    bb = s - a
    return _directed(s, (a - (s - bb)) + (b - bb))


def _prod_err(a, b, p):
    """The exact ``a·b − p`` for ``p = fl(a·b)`` (Dekker's product, no FMA needed), for a, b with
    |a|, |b| in [0.5, 2): there neither the splitting overflows nor the error term underflows."""
    c = _SPLIT * a
    ah = c - (c - a)
    al = a - ah
    c = _SPLIT * b
    bh = c - (c - b)
    bl = b - bh
    return ((ah * bh - p) + ah * bl + al * bh) + al * bl


def _prod(a, b):
    """(round-down, round-up) of the real product a·b; 0·∞ counts as 0 (the real product of zero and
    an unbounded factor — whether CasADi may meet 0·∞ is checked separately).

    Rounding to nearest is invariant under powers of two while the result is not subnormal, so the
    error's sign is that of the mantissas' product (in [1/4, 1): Dekker exact).  Subnormal results,
    overflow: one ulp outwards on both sides.
    """
    p = a * b
    ma, _ = np.frexp(a)
    mb, _ = np.frexp(b)
    e = _prod_err(ma, mb, ma * mb)
    lo, hi = _directed(p, np.where(np.isfinite(p) & (np.abs(p) >= _NORMAL), e, np.nan))
    zero = (a == 0) | (b == 0)
    return np.where(zero, 0.0, lo), np.where(zero, 0.0, hi)


def _quot(a, b):
    """(round-down, round-up) of the real quotient a/b for b ≠ 0 (NaN from ∞/∞ becomes ∓∞).

    As for :func:`_prod`, on the mantissas: q = fl(ma/mb), and ma − q·mb is exact (Sterbenz for
    ma − fl(q·mb), Dekker for the rest), its sign that of ma/mb − q.
    """
    q = a / b
    ma, _ = np.frexp(a)
    mb, _ = np.frexp(b)
    qm = ma / mb
    pm = qm * mb
    r = (ma - pm) - _prod_err(qm, mb, pm)
    ok = np.isfinite(q) & (np.abs(q) >= _NORMAL) & np.isfinite(b)
    err = np.where(ok, np.sign(r) * np.sign(mb), np.nan)   # sign of the exact a/b − q
    err = np.where((a == 0) & (b != 0) & np.isfinite(b), 0.0, err)
    lo, hi = _directed(q, err)
    return np.where(np.isnan(lo), -_INF, lo), np.where(np.isnan(hi), _INF, hi)


def _lib_lo(fun, x, fixed=None):
    """Lower bound of the library function's true value at x (≥ 8 ulp below numpy's; exact at ``fixed``)."""
    y = _down(fun(x), _LIB)
    return y if fixed is None else np.where(x == fixed[0], fixed[1], y)


def _lib_hi(fun, x, fixed=None):
    y = _up(fun(x), _LIB)
    return y if fixed is None else np.where(x == fixed[0], fixed[1], y)


# ---------------------------------------------------------------------------------------------------
# interval rules on arrays (lo, hi)
def _contains0(lo, hi):
    return (lo <= 0) & (hi >= 0)


def _unbounded(lo, hi):
    return ~np.isfinite(lo) | ~np.isfinite(hi)


def _mul(alo, ahi, blo, bhi):
    c = [_prod(x, y) for x in (alo, ahi) for y in (blo, bhi)]
    return np.minimum.reduce([t[0] for t in c]), np.maximum.reduce([t[1] for t in c])


def _div(alo, ahi, blo, bhi):
    c = [_quot(x, y) for x in (alo, ahi) for y in (blo, bhi)]
    lo = np.minimum.reduce([t[0] for t in c])
    hi = np.maximum.reduce([t[1] for t in c])
    # a divisor that may be 0 gives ±∞ (CasADi: a/0 = ±∞ by the sign of 0 and a; 0/0 is flagged)
    zero = _contains0(blo, bhi)
    return np.where(zero, -_INF, lo), np.where(zero, _INF, hi)


def _sq(lo, hi):
    l2, h2 = _prod(lo, lo), _prod(hi, hi)
    mn = np.where(_contains0(lo, hi), 0.0, np.minimum(l2[0], h2[0]))
    return mn, np.maximum(l2[1], h2[1])


def _fabs(lo, hi):
    mn = np.where(_contains0(lo, hi), 0.0, np.minimum(np.abs(lo), np.abs(hi)))
    return mn, np.maximum(np.abs(lo), np.abs(hi))


def _sqrt(lo, hi):
    # IEEE sqrt is correctly rounded: one ulp outwards unless r·r = x exactly
    def side(x, out):
        r = np.sqrt(x)
        plo, phi = _prod(r, r)
        exact = ((plo == x) & (phi == x)) | ~np.isfinite(x)
        return np.where(exact, r, out(r))

    return np.maximum(side(lo, _down), 0.0), side(hi, _up)


def _hits(lo, hi, period: float, shift: float):
    """May [lo, hi] contain a point (k + shift)·period·π, k ∈ ℤ?  ``False`` is proven.

    q(x) = x/(period·π) − shift is enclosed with π ∈ [_PI_LO, _PI_HI] and outward rounding; such a
    point would give q_lo(lo) ≤ q(lo) ≤ k ≤ q(hi) ≤ q_hi(hi), hence ceil(q_lo(lo)) ≤ q_hi(hi).
    """
    p_lo, p_hi = period * _PI_LO, period * _PI_HI   # exact: period is 1 or 2
    ql = _down(_down(np.minimum(lo / p_lo, lo / p_hi)) - shift)
    qh = _up(_up(np.maximum(hi / p_lo, hi / p_hi)) - shift)
    return ~(np.ceil(ql) > qh)   # NaN-safe: unknown counts as a hit


def _cos(lo, hi):
    # cos attains +1 at 2kπ and −1 at (2k+1)π; elsewhere the extremes are at the endpoints.  A point
    # interval needs no test: its endpoint values are its values (and a float is never an extremum
    # but 0, where cos 0 = 1 is exact).
    c1, c2 = np.cos(lo), np.cos(hi)
    mn = _down(np.minimum(c1, c2), _LIB)
    mx = _up(np.maximum(c1, c2), _LIB)
    wide = (lo < hi) | _unbounded(lo, hi)
    mx = np.where(_hits(lo, hi, 2.0, 0.0) & wide, 1.0, mx)
    mn = np.where(_hits(lo, hi, 2.0, 0.5) & wide, -1.0, mn)
    return np.clip(mn, -1.0, 1.0), np.clip(mx, -1.0, 1.0)


def _sin(lo, hi):
    # sin attains +1 at π/2 + 2kπ and −1 at 3π/2 + 2kπ; sin 0 = 0 exactly
    fx = (0.0, 0.0)
    a, b = _lib_lo(np.sin, lo, fx), _lib_lo(np.sin, hi, fx)
    c, d = _lib_hi(np.sin, lo, fx), _lib_hi(np.sin, hi, fx)
    wide = (lo < hi) | _unbounded(lo, hi)   # a point interval: see _cos
    mn = np.where(_hits(lo, hi, 2.0, 0.75) & wide, -1.0, np.minimum(a, b))
    mx = np.where(_hits(lo, hi, 2.0, 0.25) & wide, 1.0, np.maximum(c, d))
    return np.clip(mn, -1.0, 1.0), np.clip(mx, -1.0, 1.0)


def _tan(lo, hi):
    # tan increases between its poles (k + 1/2)π; a pole that may lie in [lo, hi] gives the whole line.
    # A float is never a pole (π is irrational), so a point interval is always finite.
    pole = (_hits(lo, hi, 1.0, 0.5) & (lo < hi)) | _unbounded(lo, hi)
    fx = (0.0, 0.0)
    return np.where(pole, -_INF, _lib_lo(np.tan, lo, fx)), np.where(pole, _INF, _lib_hi(np.tan, hi, fx))


def _ipow(lo, hi, n):
    """x^n for integer-valued n (an array, per box): any base."""
    m = np.abs(n)
    one = np.ones_like(lo)
    alo, ahi = _fabs(lo, hi)
    # |x|^m on [alo, ahi] (increasing), then the sign: odd m keeps the order of x
    pw = np.power
    even_lo = np.where(alo == 0, 0.0, np.maximum(_down(pw(alo, m), _LIB), 0.0))
    even_hi = _up(pw(ahi, m), _LIB)
    odd_lo = np.where(lo == 0, 0.0, np.sign(lo) * np.where(lo < 0, _up(pw(-lo, m), _LIB), _down(pw(lo, m), _LIB)))
    odd_hi = np.where(hi == 0, 0.0, np.sign(hi) * np.where(hi < 0, _down(pw(-hi, m), _LIB), _up(pw(hi, m), _LIB)))
    s_lo, s_hi = _sq(lo, hi)
    odd = m % 2 == 1
    plo = np.where(odd, odd_lo, even_lo)
    phi = np.where(odd, odd_hi, even_hi)
    plo = np.where(m == 2, s_lo, np.where(m == 1, lo, np.where(m == 0, one, plo)))
    phi = np.where(m == 2, s_hi, np.where(m == 1, hi, np.where(m == 0, one, phi)))
    # negative n: 1/x^m; an even power is ≥ +0, so pow(±0, −even) = +∞ and the range stays one-sided
    rlo, rhi = _div(one, one, plo, phi)
    even_pole = ~odd & (plo == 0)
    rlo = np.where(even_pole, _down(np.where(phi > 0, 1.0 / phi, _INF)), rlo)
    rhi = np.where(even_pole, _INF, rhi)
    return np.where(n < 0, rlo, plo), np.where(n < 0, rhi, phi)


def _pow(alo, ahi, blo, bhi):
    """x^y with C ``pow`` semantics (CasADi's), and the boxes where it may be NaN.

    Returns ``(lo, hi, possibly_nan, surely_nan)``: NaN needs a negative base and a non-integer exponent;
    a point exponent that is an integer allows any base (integer power), otherwise x ≥ 0 and
    x^y = exp(y·log x) (log 0 = −∞, and 0·∞ := 0 reproduces pow(0, 0) = 1).
    """
    deg_int = (blo == bhi) & np.isfinite(blo) & (np.floor(blo) == blo)
    possibly = (alo < 0) & ~deg_int
    surely = (ahi < 0) & (np.ceil(blo) > bhi)      # every base negative, no integer exponent
    xl, xh = np.maximum(alo, 0.0), np.maximum(ahi, 0.0)
    fx = (1.0, 0.0)
    llo, lhi = _lib_lo(np.log, xl, fx), _lib_hi(np.log, xh, fx)
    plo, phi = _mul(llo, lhi, blo, bhi)
    fx = (0.0, 1.0)
    elo, ehi = np.maximum(_lib_lo(np.exp, plo, fx), 0.0), _lib_hi(np.exp, phi, fx)
    n = np.where(deg_int, blo, 0.0)
    ilo, ihi = _ipow(alo, ahi, n)
    return np.where(deg_int, ilo, elo), np.where(deg_int, ihi, ehi), possibly, surely


# unary rules of monotone library functions: op -> (numpy function, increasing, exact point, range,
# domain, domain text); the domain is closed (log 0 = −∞, atanh ±1 = ±∞ are CasADi's values there)
_H = _HALF_PI_HI
_MONO = {
    ca.OP_EXP: (np.exp, True, (0.0, 1.0), (0.0, _INF), None, ""),
    ca.OP_EXPM1: (np.expm1, True, (0.0, 0.0), (-1.0, _INF), None, ""),
    ca.OP_SINH: (np.sinh, True, (0.0, 0.0), (-_INF, _INF), None, ""),
    ca.OP_TANH: (np.tanh, True, (0.0, 0.0), (-1.0, 1.0), None, ""),
    ca.OP_ATAN: (np.arctan, True, (0.0, 0.0), (-_H, _H), None, ""),
    ca.OP_ASINH: (np.arcsinh, True, (0.0, 0.0), (-_INF, _INF), None, ""),
    ca.OP_LOG: (np.log, True, (1.0, 0.0), (-_INF, _INF), (0.0, _INF), "negative"),
    ca.OP_LOG1P: (np.log1p, True, (0.0, 0.0), (-_INF, _INF), (-1.0, _INF), "below −1"),
    ca.OP_ASIN: (np.arcsin, True, (0.0, 0.0), (-_H, _H), (-1.0, 1.0), "outside [−1, 1]"),
    ca.OP_ACOS: (np.arccos, False, (1.0, 0.0), (0.0, _PI_HI), (-1.0, 1.0), "outside [−1, 1]"),
    ca.OP_ACOSH: (np.arccosh, True, (1.0, 0.0), (0.0, _INF), (1.0, _INF), "below 1"),
    ca.OP_ATANH: (np.arctanh, True, (0.0, 0.0), (-_INF, _INF), (-1.0, 1.0), "outside [−1, 1]"),
}
_NAMES = {getattr(ca, n): n for n in dir(ca) if n.startswith("OP_")}
_SHORT = {ca.OP_SQRT: "sqrt", ca.OP_EXP: "exp", ca.OP_EXPM1: "expm1", ca.OP_SINH: "sinh", ca.OP_TANH: "tanh",
          ca.OP_ATAN: "atan", ca.OP_ASINH: "asinh", ca.OP_LOG: "log", ca.OP_LOG1P: "log1p", ca.OP_ASIN: "asin",
          ca.OP_ACOS: "acos", ca.OP_ACOSH: "acosh", ca.OP_ATANH: "atanh", ca.OP_SIN: "sin", ca.OP_COS: "cos",
          ca.OP_TAN: "tan"}


def _num(v) -> str:
    return repr(float(v))


def _iv(lo, hi) -> str:
    return f"[{_num(lo)}, {_num(hi)}]"


def _box(lo, hi) -> str:
    return " × ".join(_iv(a, b) for a, b in zip(np.ravel(lo), np.ravel(hi)))


class _Flags:
    """Per box: is it proven defined (code 0), possibly undefined (1) or proven undefined (2), and why.

    The first reason is kept; a proven one replaces a merely possible one.  ``why[b]`` holds a template
    and the argument intervals, formatted only when an error is raised.
    """

    def __init__(self, B: int):
        self.code = np.zeros(B, np.int8)
        self.why = np.empty(B, object)

    def add(self, possibly, surely, template: str, *args) -> None:
        possibly = np.broadcast_to(possibly | surely, self.code.shape)
        surely = np.broadcast_to(surely, self.code.shape)
        upd = (possibly & (self.code == 0)) | (surely & (self.code < 2))
        for b in np.flatnonzero(upd):
            self.why[b] = (template, tuple(float(np.broadcast_to(a, self.code.shape)[b]) for a in args))
        self.code[upd] = np.where(surely[upd], 2, 1)

    def text(self, b: int) -> str:
        template, args = self.why[b]
        ivs = [_iv(args[i], args[i + 1]) for i in range(0, len(args), 2)]
        return template.format(*ivs, q="" if self.code[b] == 2 else "possibly ")


def _rule(op, a_lo, a_hi, b_lo, b_hi, flags: _Flags):
    """The interval rule of one operation; records on ``flags`` where it may be undefined."""
    O = ca
    if op == O.OP_ASSIGN:
        return a_lo.copy(), a_hi.copy()
    if op == O.OP_ADD:
        flags.add(((a_hi == _INF) & (b_lo == -_INF)) | ((a_lo == -_INF) & (b_hi == _INF)), False,
                  "the sum of {} and {} ({q}∞ − ∞)", a_lo, a_hi, b_lo, b_hi)
        return _sum(a_lo, b_lo)[0], _sum(a_hi, b_hi)[1]
    if op == O.OP_SUB:
        flags.add(((a_hi == _INF) & (b_hi == _INF)) | ((a_lo == -_INF) & (b_lo == -_INF)), False,
                  "the difference of {} and {} ({q}∞ − ∞)", a_lo, a_hi, b_lo, b_hi)
        return _sum(a_lo, -b_hi)[0], _sum(a_hi, -b_lo)[1]
    if op == O.OP_MUL:
        flags.add((_contains0(a_lo, a_hi) & _unbounded(b_lo, b_hi)) | (_contains0(b_lo, b_hi) & _unbounded(a_lo, a_hi)),
                  False, "the product of {} and {} ({q}0·∞)", a_lo, a_hi, b_lo, b_hi)
        return _mul(a_lo, a_hi, b_lo, b_hi)
    if op in (O.OP_DIV, O.OP_INV):
        if op == O.OP_INV:
            a_lo, a_hi, b_lo, b_hi = np.ones_like(a_lo), np.ones_like(a_hi), a_lo, a_hi
        flags.add(_contains0(a_lo, a_hi) & _contains0(b_lo, b_hi),
                  (a_lo == 0) & (a_hi == 0) & (b_lo == 0) & (b_hi == 0),
                  "the division of {} by {} ({q}0/0)", a_lo, a_hi, b_lo, b_hi)
        flags.add(_unbounded(a_lo, a_hi) & _unbounded(b_lo, b_hi), False,
                  "the division of {} by {} ({q}∞/∞)", a_lo, a_hi, b_lo, b_hi)
        return _div(a_lo, a_hi, b_lo, b_hi)
    if op == O.OP_NEG:
        return -a_hi, -a_lo
    if op == O.OP_TWICE:
        return 2.0 * a_lo, 2.0 * a_hi   # exact (an overflow to ∞ is capped by the caller)
    if op == O.OP_SQ:
        return _sq(a_lo, a_hi)
    if op == O.OP_FABS:
        return _fabs(a_lo, a_hi)
    if op == O.OP_FMIN:
        return np.minimum(a_lo, b_lo), np.minimum(a_hi, b_hi)
    if op == O.OP_FMAX:
        return np.maximum(a_lo, b_lo), np.maximum(a_hi, b_hi)
    if op == O.OP_SQRT:
        flags.add(a_lo < 0, a_hi < 0, "sqrt of an argument in {} ({q}negative)", a_lo, a_hi)
        return _sqrt(np.maximum(a_lo, 0.0), np.maximum(a_hi, 0.0))
    if op in (O.OP_SIN, O.OP_COS, O.OP_TAN):
        flags.add(_unbounded(a_lo, a_hi), False, _SHORT[op] + " of an argument in {} ({q}infinite)", a_lo, a_hi)
        return {O.OP_SIN: _sin, O.OP_COS: _cos, O.OP_TAN: _tan}[op](a_lo, a_hi)
    if op == O.OP_COSH:
        x_lo, x_hi = _fabs(a_lo, a_hi)
        return np.maximum(_lib_lo(np.cosh, x_lo, (0.0, 1.0)), 1.0), _lib_hi(np.cosh, x_hi, (0.0, 1.0))
    if op in _MONO:
        fun, incr, fixed, (r_lo, r_hi), dom, dom_text = _MONO[op]
        if dom is not None:
            flags.add((a_lo < dom[0]) | (a_hi > dom[1]), (a_hi < dom[0]) | (a_lo > dom[1]),
                      _SHORT[op] + " of an argument in {} ({q}" + dom_text + ")", a_lo, a_hi)
            a_lo, a_hi = np.clip(a_lo, *dom), np.clip(a_hi, *dom)   # only the flagged boxes move
        if incr:
            lo, hi = _lib_lo(fun, a_lo, fixed), _lib_hi(fun, a_hi, fixed)
        else:
            lo, hi = _lib_lo(fun, a_hi, fixed), _lib_hi(fun, a_lo, fixed)
        return np.clip(lo, r_lo, r_hi), np.clip(hi, r_lo, r_hi)
    if op == O.OP_HYPOT:
        x_lo, x_hi = _fabs(a_lo, a_hi)
        y_lo, y_hi = _fabs(b_lo, b_hi)
        # hypot increases in |x| and |y|; hypot(0, v) = |v| exactly
        lo = np.where((x_lo == 0) | (y_lo == 0), np.maximum(x_lo, y_lo), _down(np.hypot(x_lo, y_lo), _LIB))
        hi = np.where((x_hi == 0) | (y_hi == 0), np.maximum(x_hi, y_hi), _up(np.hypot(x_hi, y_hi), _LIB))
        return np.maximum(lo, 0.0), hi
    if op in (O.OP_POW, O.OP_CONSTPOW):
        lo, hi, possibly, surely = _pow(a_lo, a_hi, b_lo, b_hi)
        flags.add(np.isnan(b_lo) | np.isnan(b_hi), np.isnan(b_lo) | np.isnan(b_hi),
                  "pow of a base in {} to a NaN exponent", a_lo, a_hi)
        flags.add(possibly, surely, "pow of a base in {} to an exponent in {} ({q}a negative base to a "
                  "non-integer power)", a_lo, a_hi, b_lo, b_hi)
        return lo, hi
    if op in _PIECEWISE:
        return _piecewise(op, a_lo, a_hi, b_lo, b_hi)
    raise UnsupportedOperation(f"no interval rule for CasADi operation {_NAMES.get(op, op)}: dbsynth cannot bound "
                               "this model soundly — rewrite that part of f (or give P / a growth bound)")


def _truth(lo, hi):
    """(surely true, surely false) of a value in [lo, hi] used as a condition (true ⇔ ≠ 0)."""
    return (lo > 0) | (hi < 0), (lo == 0) & (hi == 0)


def _bool_iv(yes, no):
    """[1, 1] where surely true, [0, 0] where surely false, [0, 1] otherwise."""
    return np.where(yes, 1.0, 0.0), np.where(no, 0.0, 1.0)


def _piecewise(op, a_lo, a_hi, b_lo, b_hi):
    """Comparisons, logic, if_else_zero, floor, ceil and sign: exact images of intervals.

    These are monotone (floor, ceil, sign) or two-valued, so the image of [lo, hi] is decided by the
    endpoints; an undecided condition gives {0, 1}, hence the hull [0, 1] — and ``if_else_zero(c, x)``
    with an undecided c gives the hull of 0 and x.  CasADi's switched models (``if_else(u == 1, f1,
    f2)`` on U' = [1, 2]) get the hull of both modes, a sound common enclosure.
    """
    O = ca
    if op == O.OP_FLOOR:
        return np.floor(a_lo), np.floor(a_hi)
    if op == O.OP_CEIL:
        return np.ceil(a_lo), np.ceil(a_hi)
    if op == O.OP_SIGN:
        return np.sign(a_lo), np.sign(a_hi)
    if op == O.OP_NOT:
        yes, no = _truth(a_lo, a_hi)
        return _bool_iv(no, yes)
    if op == O.OP_LT:
        return _bool_iv(a_hi < b_lo, a_lo >= b_hi)
    if op == O.OP_LE:
        return _bool_iv(a_hi <= b_lo, a_lo > b_hi)
    if op in (O.OP_EQ, O.OP_NE):
        same = (a_lo == a_hi) & (b_lo == b_hi) & (a_lo == b_lo)
        apart = (a_hi < b_lo) | (b_hi < a_lo)
        return _bool_iv(same, apart) if op == O.OP_EQ else _bool_iv(apart, same)
    ya, na = _truth(a_lo, a_hi)
    if op == O.OP_IF_ELSE_ZERO:   # a ? b : 0
        lo = np.where(ya, b_lo, np.where(na, 0.0, np.minimum(b_lo, 0.0)))
        hi = np.where(ya, b_hi, np.where(na, 0.0, np.maximum(b_hi, 0.0)))
        return lo, hi
    yb, nb = _truth(b_lo, b_hi)
    if op == O.OP_AND:
        return _bool_iv(ya & yb, na | nb)
    if op == O.OP_OR:
        return _bool_iv(ya | yb, na & nb)
    raise AssertionError(op)  # pragma: no cover - _PIECEWISE lists exactly the cases above


_PIECEWISE = {ca.OP_FLOOR, ca.OP_CEIL, ca.OP_SIGN, ca.OP_NOT, ca.OP_LT, ca.OP_LE, ca.OP_EQ, ca.OP_NE,
              ca.OP_IF_ELSE_ZERO, ca.OP_AND, ca.OP_OR}

_BINARY = {ca.OP_ADD, ca.OP_SUB, ca.OP_MUL, ca.OP_DIV, ca.OP_FMIN, ca.OP_FMAX, ca.OP_POW, ca.OP_CONSTPOW,
           ca.OP_ATAN2, ca.OP_HYPOT, ca.OP_FMOD, ca.OP_REMAINDER, ca.OP_COPYSIGN, ca.OP_LT, ca.OP_LE, ca.OP_EQ,
           ca.OP_NE, ca.OP_AND, ca.OP_OR, ca.OP_IF_ELSE_ZERO}


def _check_box(lo, hi, n: int | None, what: str):
    lo = np.asarray(lo, float)
    hi = np.asarray(hi, float)
    if lo.shape != hi.shape:
        raise ValueError(f"{what}: lower and upper bounds have shapes {lo.shape} and {hi.shape}")
    if n is not None and lo.shape[-1:] != (n,):
        raise ValueError(f"{what}: box has {lo.shape[-1:]} entries, function has {n} inputs")
    if np.any(np.isnan(lo)) or np.any(np.isnan(hi)):
        raise ValueError(f"{what}: box bounds contain NaN")
    if np.any(lo > hi):
        raise ValueError(f"{what}: box is inverted (a lower bound exceeds its upper bound)")
    return lo, hi


def _eval(fn: ca.Function, lo: np.ndarray, hi: np.ndarray):
    """(lo_out, hi_out, flags) on a batch of boxes ``(B, n_in)``; outputs of flagged boxes are (−∞, ∞)."""
    B = lo.shape[0]
    nout = fn.nnz_out(0)
    work_lo = np.zeros((fn.sz_w(), B))
    work_hi = np.zeros((fn.sz_w(), B))
    out_lo = np.zeros((nout, B))
    out_hi = np.zeros((nout, B))
    flags = _Flags(B)
    with np.errstate(all="ignore"):   # infinities and NaN are handled explicitly below
        for k in range(fn.n_instructions()):
            op = fn.instruction_id(k)
            i_in = fn.instruction_input(k)
            i_out = fn.instruction_output(k)
            if op == ca.OP_INPUT:
                work_lo[i_out[0]] = lo[:, i_in[1]]
                work_hi[i_out[0]] = hi[:, i_in[1]]
                continue
            if op == ca.OP_OUTPUT:
                out_lo[i_out[1]] = work_lo[i_in[0]]
                out_hi[i_out[1]] = work_hi[i_in[0]]
                continue
            if op == ca.OP_CONST:
                c = fn.instruction_constant(k)
                flags.add(np.bool_(np.isnan(c)), np.bool_(np.isnan(c)), "a NaN constant in the expression")
                # a constant ±∞ (e.g. CasADi's folding of 1/0) is an unbounded value like any other
                work_lo[i_out[0]] = min(c, _MAX) if not np.isnan(c) else -_INF
                work_hi[i_out[0]] = max(c, -_MAX) if not np.isnan(c) else _INF
                continue
            a_lo, a_hi = work_lo[i_in[0]], work_hi[i_in[0]]
            b_lo = b_hi = None
            if op in _BINARY:
                b_lo, b_hi = work_lo[i_in[1]], work_hi[i_in[1]]
            r_lo, r_hi = _rule(op, a_lo, a_hi, b_lo, b_hi, flags)
            # a lower endpoint +∞ or upper −∞ would claim a value beyond every real: cap at the largest float
            r_lo = np.minimum(r_lo, _MAX)
            r_hi = np.maximum(r_hi, -_MAX)
            dead = flags.code > 0
            bad = ~dead & ~(r_lo <= r_hi)
            if np.any(bad):   # a rule returned an inverted or NaN interval: a bug here, never a bound
                b = int(np.argmax(bad))
                raise RuntimeError(f"internal error: interval rule for {_NAMES.get(op, op)} returned "
                                   f"[{r_lo[b]}, {r_hi[b]}] on arguments {_iv(a_lo[b], a_hi[b])}")
            work_lo[i_out[0]] = np.where(dead, -_INF, r_lo)
            work_hi[i_out[0]] = np.where(dead, _INF, r_hi)
    dead = flags.code > 0
    out_lo[:, dead] = -_INF
    out_hi[:, dead] = _INF
    return out_lo, out_hi, flags


def _dense(fn: ca.Function, out_lo, out_hi):
    """Nonzero rows → dense output rows (structural zeros stay exactly zero), shape (B, numel)."""
    sp = fn.sparsity_out(0)
    rows = np.array(sp.row()) + np.repeat(np.arange(sp.size2()), np.diff(sp.colind())) * sp.size1()
    dense_lo = np.zeros((fn.numel_out(0), out_lo.shape[1]))
    dense_hi = np.zeros((fn.numel_out(0), out_lo.shape[1]))
    dense_lo[rows] = out_lo
    dense_hi[rows] = out_hi
    return dense_lo.T, dense_hi.T


def _domain_error(flags: _Flags, b: int, box, sub=None) -> DomainError:
    """The DomainError for box ``b`` of ``flags``; ``sub``: the sub-box or point where it was found."""
    what = flags.text(b)
    proven = bool(flags.code[b] == 2)
    where = f"on the box z ∈ {_box(*box)}"
    if sub is not None and np.array_equal(sub[0], sub[1]):
        where += f" (at z = [{', '.join(_num(v) for v in sub[0])}])"
    elif sub is not None and not (np.array_equal(sub[0], box[0]) and np.array_equal(sub[1], box[1])):
        where += f" (on its sub-box z ∈ {_box(*sub)})"
    state = "undefined there" if proven else "not provably defined there (interval arithmetic cannot exclude it)"
    return DomainError(f"{what} {where}: the model is {state} — shrink X'/U' or guard the expression",
                       operation=what, box=box, proven=proven)


def _prepare(fn: ca.Function) -> ca.Function:
    if fn.n_in() != 1 or fn.n_out() != 1:
        raise ValueError("interval_eval expects a Function with one input and one output")
    if not fn.is_a("SXFunction"):
        fn = fn.expand()
    in_sp = fn.sparsity_in(0)
    if in_sp.nnz() != in_sp.numel():
        raise ValueError("interval_eval expects a dense input vector")
    return fn


def interval_eval(fn: ca.Function, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Interval enclosure of an SX ``fn`` with one vector input, batched over boxes.

    ``lo``, ``hi``: shape ``(B, n_in)`` (or ``(n_in,)``).  Returns ``(lo_out, hi_out)`` of shape
    ``(B, n_out)``, ``lo_out ≤ hi_out``.  Proven: for every z in box b, the real value of every output
    of ``fn`` at z and the value CasADi computes for it lie in ``[lo_out[b], hi_out[b]]`` (±inf:
    unbounded).  Raises :class:`DomainError` if on some box an operation is not proven to stay in its
    domain and NaN-free (no refinement here: see :func:`enclose`), :class:`UnsupportedOperation` for an
    operation without interval rule.
    """
    fn = _prepare(fn)
    lo, hi = _check_box(np.atleast_2d(lo), np.atleast_2d(hi), fn.nnz_in(0), "interval_eval")
    out_lo, out_hi, flags = _eval(fn, lo, hi)
    if np.any(flags.code > 0):
        b = int(np.argmax(flags.code))   # a proven failure first
        raise _domain_error(flags, b, (lo[b], hi[b]))
    return _dense(fn, out_lo, out_hi)


# ---------------------------------------------------------------------------------------------------
def _flat(fn: ca.Function) -> ca.Function:
    """A Function with one dense vector input and one vector output, equivalent to ``fn``."""
    ins = [ca.SX.sym(f"i{k}", fn.sparsity_in(k)) for k in range(fn.n_in())]
    outs = fn.call(ins)
    z = ca.vertcat(*[ca.vec(i) for i in ins]) if ins else ca.SX(0, 1)
    zs = ca.SX.sym("z", z.numel())
    o = ca.vertcat(*[ca.vec(ca.densify(v)) for v in outs])
    return ca.Function("flat", [zs], [ca.substitute(o, z, zs)])


_LINEAR = {ca.OP_INPUT, ca.OP_OUTPUT, ca.OP_CONST, ca.OP_ASSIGN, ca.OP_ADD, ca.OP_SUB, ca.OP_NEG, ca.OP_TWICE,
           ca.OP_MUL, ca.OP_DIV, ca.OP_INV, ca.OP_SQ}
_U = 2.0**-53          # unit roundoff of round-to-nearest
_ETA = 2.0**-1074      # absolute rounding error bound in the subnormal range


def _float_error(f: ca.Function, lo: np.ndarray, hi: np.ndarray):
    """Per output: a bound on |CasADi's floating-point value − the real value| over the box, or None.

    Running error analysis over the instruction list (only +, −, ×, ÷, sq, neg, twice): with the
    interval of every node over the box bounding both its real and its floating-point value,
    ``e(a∘b) ≤ (propagated input errors) + 2u·max|a∘b| + η``.
    """
    wl = np.zeros(f.sz_w())
    wh = np.zeros(f.sz_w())
    we = np.zeros(f.sz_w())
    out = np.zeros(f.nnz_out(0))
    dummy = _Flags(1)

    def mag(i):
        return max(abs(wl[i]), abs(wh[i]))

    def rnd(i):
        return _up(_up(2 * _U * mag(i)) + _ETA)

    with np.errstate(all="ignore"):
        for k in range(f.n_instructions()):
            op = f.instruction_id(k)
            i_in = f.instruction_input(k)
            o = f.instruction_output(k)
            if op == ca.OP_INPUT:
                wl[o[0]], wh[o[0]], we[o[0]] = lo[i_in[1]], hi[i_in[1]], 0.0
                continue
            if op == ca.OP_OUTPUT:
                out[o[1]] = we[i_in[0]]
                continue
            if op == ca.OP_CONST:
                c = f.instruction_constant(k)
                if not np.isfinite(c):
                    return None
                wl[o[0]] = wh[o[0]] = c
                we[o[0]] = 0.0
                continue
            a = i_in[0]
            b = i_in[1] if op in _BINARY else None
            args = (wl[a:a + 1], wh[a:a + 1]) + ((wl[b:b + 1], wh[b:b + 1]) if b is not None else (None, None))
            r_lo, r_hi = _rule(op, *args, dummy)
            if dummy.code[0] or not (np.isfinite(r_lo[0]) and np.isfinite(r_hi[0])):
                return None
            ea = we[a]
            eb = we[b] if b is not None else 0.0
            if op in (ca.OP_ADD, ca.OP_SUB):
                prop = _up(ea + eb)
            elif op == ca.OP_MUL:
                prop = _up(_up(ea * mag(b)) + _up(mag(a) * eb))
            elif op in (ca.OP_DIV, ca.OP_INV):
                d = b if op == ca.OP_DIV else a
                num_err, num_mag = (ea, mag(a)) if op == ca.OP_DIV else (0.0, 1.0)
                den_err = we[d]
                mb = min(abs(wl[d]), abs(wh[d]))
                if wl[d] <= 0 <= wh[d]:
                    return None
                prop = _up(_up(num_err / _down(mb)) + _up(_up(num_mag * den_err) / _down(_down(mb * mb))))
            elif op == ca.OP_SQ:
                prop = _up(_up(2 * mag(a)) * ea)
            elif op in (ca.OP_NEG, ca.OP_ASSIGN):
                prop = ea
            elif op == ca.OP_TWICE:
                prop = 2 * ea
            else:
                return None
            wl[o[0]], wh[o[0]] = r_lo[0], r_hi[0]
            # the rounding of this very operation (exact ones — neg, twice, assign — have none)
            we[o[0]] = prop if op in (ca.OP_NEG, ca.OP_ASSIGN, ca.OP_TWICE) else _up(prop + rnd(o[0]))
            if not np.isfinite(we[o[0]]):
                return None
    return out


def _affine_range(f: ca.Function, lo: np.ndarray, hi: np.ndarray):
    """Proven range of an affine ``f`` (+, −, ×, ÷ only) on the box, or None where this does not apply.

    Real values: the centred form f(c) + J·(z − c) is exact for affine f; f(c) and the constant J are
    enclosed by :func:`_eval` at the point c, the product and sums are rounded outwards.  CasADi's
    floating-point values: widened by :func:`_float_error`.
    """
    ops = {f.instruction_id(k) for k in range(f.n_instructions())}
    if not ops <= _LINEAR:
        return None
    err = _float_error(f, lo, hi)
    if err is None:
        return None
    c = np.clip(0.5 * lo + 0.5 * hi, lo, hi)
    m_lo, m_hi, fl = _eval(f, c[None], c[None])
    z = ca.SX.sym("z", f.nnz_in(0))
    Jf = ca.Function("J", [z], [ca.vec(ca.densify(ca.jacobian(f(z), z)))])
    j_lo, j_hi, jfl = _eval(Jf, c[None], c[None])
    if fl.code[0] or jfl.code[0]:
        return None
    nout, n = f.nnz_out(0), lo.size
    with np.errstate(all="ignore"):
        j_lo = j_lo[:, 0].reshape(n, nout).T   # ca.vec is column-major
        j_hi = j_hi[:, 0].reshape(n, nout).T
        d_lo = _sum(lo, -c)[0]
        d_hi = _sum(hi, -c)[1]
        t_lo, t_hi = _mul(j_lo, j_hi, np.broadcast_to(d_lo, j_lo.shape), np.broadcast_to(d_hi, j_lo.shape))
        r_lo, r_hi = m_lo[:, 0], m_hi[:, 0]
        for j in range(n):
            r_lo = _sum(r_lo, t_lo[:, j])[0]
            r_hi = _sum(r_hi, t_hi[:, j])[1]
        r_lo = _sum(r_lo, -err)[0]
        r_hi = _sum(r_hi, err)[1]
    if not (np.all(np.isfinite(r_lo)) and np.all(np.isfinite(r_hi))):
        return None
    return r_lo, r_hi   # _flat's output is dense: nonzeros are the entries


def _is_affine(fn: ca.Function) -> bool:
    z = ca.SX.sym("z", fn.nnz_in(0))
    e = fn(z)
    return not bool(ca.depends_on(ca.jacobian(e, z), z))


def _bisect(blo, bhi, lo, hi):
    """Halve every sub-box along its widest axis relative to the box ``[lo, hi]``'s widths."""
    k = np.arange(blo.shape[0])
    with np.errstate(all="ignore"):   # widths may overflow (∞/∞) or be zero (0/0)
        rel = (bhi - blo) / (hi - lo)
    rel = np.where(hi > lo, np.nan_to_num(rel, nan=1.0, posinf=1.0), -1.0)
    ax = np.argmax(rel, axis=1)
    mid = np.clip(0.5 * blo[k, ax] + 0.5 * bhi[k, ax], blo[k, ax], bhi[k, ax])   # (subnormal halves round)
    left_hi, right_lo = bhi.copy(), blo.copy()
    left_hi[k, ax] = mid
    right_lo[k, ax] = mid
    return np.vstack([blo, right_lo]), np.vstack([left_hi, bhi])


def _settle_domain(f, blo, bhi, olo, ohi, flags, box, options: BoundOptions):
    """Bisect the sub-boxes where definedness is not proven; raise :class:`DomainError` where it fails.

    Raises at once when a sub-box — or a corner or the centre of one, evaluated as a point — is proven
    undefined (an argument interval entirely outside the domain: then every point of it is undefined);
    after ``domain_rounds`` rounds, or when the flagged sub-boxes outnumber ``max_boxes``, raises for
    the remaining unproven ones.  Returns the sub-boxes (all proven defined) and their enclosures.
    """
    lo, hi = box
    varying = hi > lo
    for rnd in range(options.domain_rounds + 1):
        bad = flags.code > 0
        if not np.any(bad):
            return blo, bhi, olo, ohi
        if np.any(flags.code == 2):
            b = int(np.argmax(flags.code == 2))
            raise _domain_error(flags, b, box, (blo[b], bhi[b]))
        idx = np.flatnonzero(bad)
        P = np.vstack([blo[idx], bhi[idx], np.clip(0.5 * blo[idx] + 0.5 * bhi[idx], blo[idx], bhi[idx])])
        _, _, pf = _eval(f, P, P)
        if np.any(pf.code == 2):
            b = int(np.argmax(pf.code == 2))
            raise _domain_error(pf, b, box, (P[b], P[b]))
        if rnd == options.domain_rounds or not np.any(varying) or 2 * idx.size > options.max_boxes:
            b = int(idx[0])
            raise _domain_error(flags, b, box, (blo[b], bhi[b]))
        nlo, nhi = _bisect(blo[idx], bhi[idx], lo, hi)
        nolo, nohi, nfl = _eval(f, nlo, nhi)
        keep = ~bad
        blo = np.vstack([blo[keep], nlo])
        bhi = np.vstack([bhi[keep], nhi])
        olo = np.hstack([olo[:, keep], nolo])
        ohi = np.hstack([ohi[:, keep], nohi])
        code = np.concatenate([flags.code[keep], nfl.code])
        why = np.concatenate([flags.why[keep], nfl.why])
        flags = _Flags(code.size)
        flags.code, flags.why = code, why
    raise AssertionError("unreachable")


def enclose(fn: ca.Function, lo, hi, *, options: BoundOptions = BoundOptions()) -> tuple[np.ndarray, np.ndarray]:
    """Sound interval hull ``(lo_out, hi_out)`` of ``fn`` over the box ``[lo, hi]``.

    ``fn`` may have several (dense) inputs: they are stacked in order, and ``lo``/``hi`` are the
    stacked bounds, shape ``(n_in,)``.  Proven: every real value of ``fn`` on the box, and every value
    CasADi computes there, lies in the hull (±inf: unbounded).  Affine ``fn`` built from + − × ÷: the
    exact centred form (widened by CasADi's own rounding error).  Otherwise: subdivide uniformly into
    ``splits`` per axis (capped at ``max_boxes``), bisect the sub-boxes where definedness is not yet
    proven (:class:`DomainError` if it fails, see :func:`_settle_domain`), then bisect, for
    ``refine_rounds`` rounds, the ``refine_keep`` sub-boxes attaining each output's extreme values.
    """
    f = _flat(fn)
    lo, hi = _check_box(np.asarray(lo, float).reshape(-1), np.asarray(hi, float).reshape(-1), f.nnz_in(0),
                        "enclose")
    if _is_affine(f):
        r = _affine_range(f, lo, hi)
        if r is not None:
            return r
    d = lo.size
    varying = hi > lo
    nv = int(varying.sum())
    s = options.splits
    while nv and s > 1 and s**nv > options.max_boxes:
        s -= 1
    if nv:
        t = np.linspace(0.0, 1.0, s + 1)
        grids = [np.arange(s) if v else np.zeros(1, int) for v in varying]
        idx = np.stack(np.meshgrid(*grids, indexing="ij"), -1).reshape(-1, d)
        # grid points per axis: lo + (hi − lo)·t, or lo·(1 − t) + hi·t where hi − lo overflows; made
        # nondecreasing and pinned to lo, hi so that the sub-boxes cover the box exactly
        with np.errstate(all="ignore"):   # the unused branch of the where may overflow
            w = hi - lo
            g = np.where(np.isfinite(w), lo + w * t[:, None], lo * (1 - t[:, None]) + hi * t[:, None])
        g = np.maximum.accumulate(np.clip(g, lo, hi), axis=0)
        g[0], g[-1] = lo, hi
        cols = np.arange(d)
        blo = np.where(varying, g[idx, cols], lo)
        bhi = np.where(varying, g[np.minimum(idx + 1, s), cols], hi)
    else:
        blo, bhi = lo[None], hi[None]
    olo, ohi, flags = _eval(f, blo, bhi)
    blo, bhi, olo, ohi = _settle_domain(f, blo, bhi, olo, ohi, flags, (lo, hi), options)
    olo, ohi = olo.T, ohi.T
    for _ in range(options.refine_rounds):
        if not nv:
            break
        keep = options.refine_keep
        pick = np.unique(np.concatenate([np.argsort(-ohi, axis=0)[:keep].ravel(),
                                         np.argsort(olo, axis=0)[:keep].ravel()]))
        nlo, nhi = _bisect(blo[pick], bhi[pick], lo, hi)
        nolo, nohi, nfl = _eval(f, nlo, nhi)
        if np.any(nfl.code > 0):   # children of proven-defined boxes are defined; kept for soundness
            b = int(np.argmax(nfl.code))
            raise _domain_error(nfl, b, (lo, hi), (nlo[b], nhi[b]))
        rest = np.setdiff1d(np.arange(blo.shape[0]), pick)
        blo = np.vstack([blo[rest], nlo])
        bhi = np.vstack([bhi[rest], nhi])
        olo = np.vstack([olo[rest], nolo.T])
        ohi = np.vstack([ohi[rest], nohi.T])
    return olo.min(0), ohi.max(0)   # _flat's output is dense: nonzeros are the entries


def sample_range(fn: ca.Function, lo, hi, *, options: BoundOptions = BoundOptions()) -> tuple[np.ndarray, np.ndarray]:
    """Sampled (inner) range of ``fn`` on the box: random points, the vertices (≤ 2^12) and the centre.

    Raises :class:`DomainError` where CasADi returns NaN at a sample.
    """
    f = _flat(fn)
    lo = np.asarray(lo, float).reshape(-1)
    hi = np.asarray(hi, float).reshape(-1)
    rng = np.random.default_rng(options.seed)
    pts = [rng.uniform(lo, hi, size=(options.samples, lo.size)), 0.5 * (lo + hi)[None]]
    if lo.size <= 12:
        bits = (np.arange(2**lo.size)[:, None] >> np.arange(lo.size)) & 1
        pts.append(np.where(bits == 1, hi, lo))
    P = np.vstack(pts)
    vals = np.asarray(f.map(P.shape[0])(P.T), float).T
    nan = np.isnan(vals).any(axis=1)
    if np.any(nan):
        z = P[int(np.argmax(nan))]
        raise DomainError(f"CasADi returns NaN at z = [{', '.join(_num(v) for v in z)}] on the box z ∈ "
                          f"{_box(lo, hi)}: the model is undefined there — shrink X'/U' or guard the expression",
                          operation="NaN sample", box=(lo, hi))
    return vals.min(0), vals.max(0)


def sup_abs(fn: ca.Function, lo, hi, *, options: BoundOptions = BoundOptions()) -> list[Bound]:
    """Per output component: proven ``sup |fn|`` on the box beside its sampled value."""
    elo, ehi = enclose(fn, lo, hi, options=options)
    slo, shi = sample_range(fn, lo, hi, options=options)
    up = np.maximum(np.abs(elo), np.abs(ehi))
    sm = np.maximum(np.abs(slo), np.abs(shi))
    return [Bound(float(a), float(b)) for a, b in zip(up, sm)]
