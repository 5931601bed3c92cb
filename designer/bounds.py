"""Sound enclosures of CasADi expressions over boxes (interval arithmetic on the expression graph).

:func:`interval_eval` walks the instruction list of a compiled SX ``casadi.Function`` and evaluates
every operation on intervals, vectorized over a batch of boxes, with *outward rounding* (every
endpoint is pushed one ulp outwards after each operation, two for transcendental functions, so the
result encloses the real-number range despite floating point).  :func:`enclose` tightens this by
subdividing the box (uniform split, then branch-and-bound on the sub-boxes that attain the bound) and
returns the union.  For affine expressions :func:`enclose` is exact (centre ± |J|·radius).

Every bound also comes with a *sampled* value (random points, vertices, centre), which is a lower bound
on the supremum: :class:`Bound` shows both, so the user sees how tight the proven bound is.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

__all__ = ["Bound", "BoundOptions", "interval_eval", "enclose", "sample_range", "sup_abs", "UnsupportedOperation"]


class UnsupportedOperation(NotImplementedError):
    """The expression uses a CasADi operation that has no interval rule here."""


@dataclass(frozen=True)
class BoundOptions:
    """How hard :func:`enclose` works.

    ``splits``: uniform subdivisions per axis before branch-and-bound (total boxes capped by
    ``max_boxes``); ``refine_rounds``: bisection rounds on the boxes attaining the bound;
    ``samples``: random points for the sampled lower bound.
    """

    splits: int = 4
    max_boxes: int = 4096
    refine_rounds: int = 8
    refine_keep: int = 64
    samples: int = 2000
    seed: int = 0

    def __post_init__(self) -> None:
        if self.splits < 1:
            raise ValueError(f"BoundOptions.splits must be >= 1, got {self.splits}")
        if self.max_boxes < 1:
            raise ValueError(f"BoundOptions.max_boxes must be >= 1, got {self.max_boxes}")
        if self.refine_rounds < 0 or self.refine_keep < 1:
            raise ValueError("BoundOptions.refine_rounds must be >= 0 and refine_keep >= 1")
        if self.samples < 0:
            raise ValueError(f"BoundOptions.samples must be >= 0, got {self.samples}")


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
# interval primitives on arrays (lo, hi), outward rounded
_INF = np.inf


def _down(a: np.ndarray, k: int = 1) -> np.ndarray:
    for _ in range(k):
        a = np.nextafter(a, -_INF)
    return a


def _up(a: np.ndarray, k: int = 1) -> np.ndarray:
    for _ in range(k):
        a = np.nextafter(a, _INF)
    return a


def _mul(alo, ahi, blo, bhi):
    with np.errstate(invalid="ignore"):
        c = np.stack([alo * blo, alo * bhi, ahi * blo, ahi * bhi])
    c = np.where(np.isnan(c), 0.0, c)  # 0·inf: the real product of a finite and an unbounded factor
    return _down(c.min(0)), _up(c.max(0))


def _div(alo, ahi, blo, bhi):
    zero = (blo <= 0) & (bhi >= 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        ilo = np.where(zero, -_INF, 1.0 / bhi)
        ihi = np.where(zero, _INF, 1.0 / blo)
    lo, hi = _mul(alo, ahi, _down(ilo), _up(ihi))
    return np.where(zero, -_INF, lo), np.where(zero, _INF, hi)


def _monotone(fun, lo, hi, k=2):
    with np.errstate(all="ignore"):
        return _down(fun(lo), k), _up(fun(hi), k)


def _sq(lo, hi):
    a, b = lo * lo, hi * hi
    mn = np.where((lo <= 0) & (hi >= 0), 0.0, np.minimum(a, b))
    return _down(mn), _up(np.maximum(a, b))


def _fabs(lo, hi):
    mn = np.where((lo <= 0) & (hi >= 0), 0.0, np.minimum(np.abs(lo), np.abs(hi)))
    return mn, np.maximum(np.abs(lo), np.abs(hi))


def _cos(lo, hi):
    # cos attains +1 at 2kπ and −1 at (2k+1)π; check whether such points lie in [lo, hi].
    with np.errstate(invalid="ignore"):
        clo, chi = np.cos(lo), np.cos(hi)
        mn = np.minimum(clo, chi)
        mx = np.maximum(clo, chi)
        k_max = np.ceil(lo / (2 * np.pi) - 1e-15)
        has_max = 2 * np.pi * k_max <= hi * (1 + 1e-15) + 1e-15
        k_min = np.ceil((lo - np.pi) / (2 * np.pi) - 1e-15)
        has_min = 2 * np.pi * k_min + np.pi <= hi * (1 + 1e-15) + 1e-15
    wide = ~np.isfinite(lo) | ~np.isfinite(hi) | (hi - lo >= 2 * np.pi)
    mx = np.where(has_max | wide, 1.0, _up(mx, 2))
    mn = np.where(has_min | wide, -1.0, _down(mn, 2))
    return np.maximum(mn, -1.0), np.minimum(mx, 1.0)


def _sin(lo, hi):
    return _cos(_down(lo - np.pi / 2, 2), _up(hi - np.pi / 2, 2))


def _tan(lo, hi):
    # tan is increasing between poles (k+1/2)π; a pole inside gives the whole line.
    k = np.floor((lo + np.pi / 2) / np.pi)
    pole = (k * np.pi + np.pi / 2) <= hi * (1 + 1e-15) + 1e-15
    wide = pole | ~np.isfinite(lo) | ~np.isfinite(hi) | (hi - lo >= np.pi)
    with np.errstate(all="ignore"):
        tlo, thi = _down(np.tan(lo), 2), _up(np.tan(hi), 2)
    return np.where(wide, -_INF, tlo), np.where(wide, _INF, thi)


def _constpow(lo, hi, e):
    if float(e).is_integer():
        e = int(e)
        if e == 0:
            return np.ones_like(lo), np.ones_like(hi)
        if e == 1:
            return lo, hi
        if e < 0:
            plo, phi = _constpow(lo, hi, -e)
            return _div(np.ones_like(lo), np.ones_like(hi), plo, phi)
        if e % 2 == 0:
            a, b = np.abs(lo) ** e, np.abs(hi) ** e
            mn = np.where((lo <= 0) & (hi >= 0), 0.0, np.minimum(a, b))
            return _down(mn, 2), _up(np.maximum(a, b), 2)
        return _monotone(lambda v: v**e, lo, hi)
    # real exponent: defined for x >= 0 only
    lo = np.maximum(lo, 0.0)
    if e > 0:
        return _monotone(lambda v: v**e, lo, hi)
    return _down(hi**e, 2), _up(lo**e, 2)


def interval_eval(fn: ca.Function, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Interval enclosure of an SX ``fn`` with one vector input, batched over boxes.

    ``lo``, ``hi``: shape ``(B, n_in)`` (or ``(n_in,)``).  Returns ``(lo_out, hi_out)`` of shape
    ``(B, n_out)``: every value of ``fn`` on box b lies in ``[lo_out[b], hi_out[b]]``.
    """
    if fn.n_in() != 1 or fn.n_out() != 1:
        raise ValueError("interval_eval expects a Function with one input and one output")
    if not fn.is_a("SXFunction"):
        fn = fn.expand()
    lo = np.atleast_2d(np.asarray(lo, float))
    hi = np.atleast_2d(np.asarray(hi, float))
    B = lo.shape[0]
    nout = fn.nnz_out(0)
    work_lo = np.zeros((fn.sz_w(), B))
    work_hi = np.zeros((fn.sz_w(), B))
    out_lo = np.zeros((nout, B))
    out_hi = np.zeros((nout, B))
    # structural zeros of the output stay zero: map nonzeros to dense rows
    sp = fn.sparsity_out(0)
    rows = np.array(sp.row()) + np.repeat(np.arange(sp.size2()), np.diff(sp.colind())) * sp.size1()
    dense_lo = np.zeros((fn.numel_out(0), B))
    dense_hi = np.zeros((fn.numel_out(0), B))
    in_sp = fn.sparsity_in(0)
    if in_sp.nnz() != in_sp.numel():
        raise ValueError("interval_eval expects a dense input vector")

    O = ca
    binary = {O.OP_ADD, O.OP_SUB, O.OP_MUL, O.OP_DIV, O.OP_FMIN, O.OP_FMAX, O.OP_POW, O.OP_ATAN2}
    for k in range(fn.n_instructions()):
        op = fn.instruction_id(k)
        i_in = fn.instruction_input(k)
        i_out = fn.instruction_output(k)
        if op == O.OP_INPUT:
            work_lo[i_out[0]] = lo[:, i_in[1]]
            work_hi[i_out[0]] = hi[:, i_in[1]]
            continue
        if op == O.OP_OUTPUT:
            out_lo[i_out[1]] = work_lo[i_in[0]]
            out_hi[i_out[1]] = work_hi[i_in[0]]
            continue
        if op == O.OP_CONST:
            c = fn.instruction_constant(k)
            work_lo[i_out[0]] = c
            work_hi[i_out[0]] = c
            continue
        a_lo, a_hi = work_lo[i_in[0]], work_hi[i_in[0]]
        if op in binary or op == O.OP_CONSTPOW:
            b_lo, b_hi = work_lo[i_in[1]], work_hi[i_in[1]]
        if op == O.OP_ASSIGN:
            r = (a_lo.copy(), a_hi.copy())
        elif op == O.OP_ADD:
            r = (_down(a_lo + b_lo), _up(a_hi + b_hi))
        elif op == O.OP_SUB:
            r = (_down(a_lo - b_hi), _up(a_hi - b_lo))
        elif op == O.OP_MUL:
            r = _mul(a_lo, a_hi, b_lo, b_hi)
        elif op == O.OP_DIV:
            r = _div(a_lo, a_hi, b_lo, b_hi)
        elif op == O.OP_NEG:
            r = (-a_hi, -a_lo)
        elif op == O.OP_TWICE:
            r = (2 * a_lo, 2 * a_hi)
        elif op == O.OP_SQ:
            r = _sq(a_lo, a_hi)
        elif op == O.OP_FABS:
            r = _fabs(a_lo, a_hi)
        elif op == O.OP_SQRT:
            r = _monotone(np.sqrt, np.maximum(a_lo, 0.0), np.maximum(a_hi, 0.0))
        elif op == O.OP_EXP:
            r = _monotone(np.exp, a_lo, a_hi)
        elif op == O.OP_LOG:
            r = _monotone(np.log, np.maximum(a_lo, 0.0), np.maximum(a_hi, 0.0))
        elif op == O.OP_SIN:
            r = _sin(a_lo, a_hi)
        elif op == O.OP_COS:
            r = _cos(a_lo, a_hi)
        elif op == O.OP_TAN:
            r = _tan(a_lo, a_hi)
        elif op == O.OP_ATAN:
            r = _monotone(np.arctan, a_lo, a_hi)
        elif op == O.OP_TANH:
            r = _monotone(np.tanh, a_lo, a_hi)
        elif op == O.OP_SINH:
            r = _monotone(np.sinh, a_lo, a_hi)
        elif op == O.OP_ASIN:
            r = _monotone(np.arcsin, np.clip(a_lo, -1, 1), np.clip(a_hi, -1, 1))
        elif op == O.OP_ACOS:
            c = np.clip
            r = (_down(np.arccos(c(a_hi, -1, 1)), 2), _up(np.arccos(c(a_lo, -1, 1)), 2))
        elif op == O.OP_COSH:
            alo, ahi = _fabs(a_lo, a_hi)
            r = _monotone(np.cosh, alo, ahi)
        elif op == O.OP_INV:
            r = _div(np.ones_like(a_lo), np.ones_like(a_hi), a_lo, a_hi)
        elif op == O.OP_FMIN:
            r = (np.minimum(a_lo, b_lo), np.minimum(a_hi, b_hi))
        elif op == O.OP_FMAX:
            r = (np.maximum(a_lo, b_lo), np.maximum(a_hi, b_hi))
        elif op == O.OP_CONSTPOW:
            if not np.all(b_lo == b_hi):
                raise UnsupportedOperation("constpow with a non-constant exponent")
            r = _constpow(a_lo, a_hi, float(b_lo[0]))
        elif op == O.OP_POW:
            # x^y = exp(y log x), x > 0
            llo, lhi = _monotone(np.log, np.maximum(a_lo, 0.0), np.maximum(a_hi, 0.0))
            plo, phi = _mul(llo, lhi, b_lo, b_hi)
            r = _monotone(np.exp, plo, phi)
        else:
            names = {getattr(ca, n): n for n in dir(ca) if n.startswith("OP_")}
            raise UnsupportedOperation(f"no interval rule for CasADi operation {names.get(op, op)}")
        work_lo[i_out[0]], work_hi[i_out[0]] = r
    dense_lo[rows] = out_lo
    dense_hi[rows] = out_hi
    return dense_lo.T, dense_hi.T


# ---------------------------------------------------------------------------------------------------
def _flat(fn: ca.Function) -> ca.Function:
    """A Function with one dense vector input and one vector output, equivalent to ``fn``."""
    ins = [ca.SX.sym(f"i{k}", fn.sparsity_in(k)) for k in range(fn.n_in())]
    outs = fn.call(ins)
    z = ca.vertcat(*[ca.vec(i) for i in ins]) if ins else ca.SX(0, 1)
    zs = ca.SX.sym("z", z.numel())
    o = ca.vertcat(*[ca.vec(ca.densify(v)) for v in outs])
    return ca.Function("flat", [zs], [ca.substitute(o, z, zs)])


def _affine_range(fn: ca.Function, lo: np.ndarray, hi: np.ndarray):
    z = ca.SX.sym("z", fn.nnz_in(0))
    e = fn(z)
    J = ca.Function("J", [z], [ca.jacobian(e, z)])
    c = 0.5 * (lo + hi)
    r = 0.5 * (hi - lo)
    Jm = np.asarray(J(c), float)
    mid = np.asarray(fn(c), float).reshape(-1)
    rad = np.abs(Jm) @ r
    # the affine range is exact; widen by a few ulps for the rounding of this very computation
    scale = np.abs(mid) + rad + 1e-300
    return _down(mid - rad - 4 * np.finfo(float).eps * scale), _up(mid + rad + 4 * np.finfo(float).eps * scale)


def _is_affine(fn: ca.Function) -> bool:
    z = ca.SX.sym("z", fn.nnz_in(0))
    e = fn(z)
    return not bool(ca.depends_on(ca.jacobian(e, z), z))


def enclose(fn: ca.Function, lo, hi, *, options: BoundOptions = BoundOptions()) -> tuple[np.ndarray, np.ndarray]:
    """Sound interval hull ``(lo_out, hi_out)`` of ``fn`` over the box ``[lo, hi]``.

    ``fn`` may have several (dense) inputs: they are stacked in order, and ``lo``/``hi`` are the
    stacked bounds, shape ``(n_in,)``.  Affine ``fn``: exact.  Otherwise: subdivide uniformly into
    ``splits`` per axis (capped at ``max_boxes``), then bisect, for ``refine_rounds`` rounds, the
    ``refine_keep`` sub-boxes attaining each output's extreme values.
    """
    f = _flat(fn)
    lo = np.asarray(lo, float).reshape(-1)
    hi = np.asarray(hi, float).reshape(-1)
    if lo.size != f.nnz_in(0):
        raise ValueError(f"enclose: box has {lo.size} entries, function has {f.nnz_in(0)} inputs")
    if _is_affine(f):
        return _affine_range(f, lo, hi)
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
        blo = np.where(varying, lo + (hi - lo) * t[idx], lo)
        bhi = np.where(varying, lo + (hi - lo) * t[np.minimum(idx + 1, s)], hi)
        blo = np.where(varying & (idx == 0), lo, blo)
        bhi = np.where(varying & (idx == s - 1), hi, bhi)
    else:
        blo, bhi = lo[None], hi[None]
    olo, ohi = interval_eval(f, blo, bhi)
    for _ in range(options.refine_rounds):
        if not nv:
            break
        keep = options.refine_keep
        pick = np.unique(np.concatenate([np.argsort(-ohi, axis=0)[:keep].ravel(),
                                         np.argsort(olo, axis=0)[:keep].ravel()]))
        plo, phi = blo[pick], bhi[pick]
        ax = np.argmax((phi - plo) / np.where(varying, hi - lo, 1.0), axis=1)
        mid = 0.5 * (plo[np.arange(pick.size), ax] + phi[np.arange(pick.size), ax])
        l2, h2 = plo.copy(), phi.copy()
        phi_a = phi.copy()
        phi_a[np.arange(pick.size), ax] = mid
        l2[np.arange(pick.size), ax] = mid
        nlo = np.vstack([plo, l2])
        nhi = np.vstack([phi_a, h2])
        nolo, nohi = interval_eval(f, nlo, nhi)
        rest = np.setdiff1d(np.arange(blo.shape[0]), pick)
        blo = np.vstack([blo[rest], nlo])
        bhi = np.vstack([bhi[rest], nhi])
        olo = np.vstack([olo[rest], nolo])
        ohi = np.vstack([ohi[rest], nohi])
    return olo.min(0), ohi.max(0)


def sample_range(fn: ca.Function, lo, hi, *, options: BoundOptions = BoundOptions()) -> tuple[np.ndarray, np.ndarray]:
    """Sampled (inner) range of ``fn`` on the box: random points, the vertices (≤ 2^12) and the centre."""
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
    return vals.min(0), vals.max(0)


def sup_abs(fn: ca.Function, lo, hi, *, options: BoundOptions = BoundOptions()) -> list[Bound]:
    """Per output component: proven ``sup |fn|`` on the box beside its sampled value."""
    elo, ehi = enclose(fn, lo, hi, options=options)
    slo, shi = sample_range(fn, lo, hi, options=options)
    up = np.maximum(np.abs(elo), np.abs(ehi))
    sm = np.maximum(np.abs(slo), np.abs(shi))
    return [Bound(float(a), float(b)) for a, b in zip(up, sm)]
