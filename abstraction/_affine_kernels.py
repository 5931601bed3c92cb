r"""Compiled kernels of the affine path: posts, the inter-sample tube test and the transition count.

numpy spends its time here on pair-sized temporaries: the affine post builds ``c``, ``a``, ``b``,
``ceil``/``floor`` and ``where`` arrays of pairs × n floats per chunk, and the tube test builds
pairs × n corners per sub-sample.  These kernels keep a few registers per pair and write the result
in place (the index boxes in the abstraction's own int16/int32 arrays, the tube's bool mask).  They
are serial, release the GIL and are run on disjoint row ranges by :func:`parallel_rows`'s threads.

*Same boxes as numpy* (:func:`affine_post`).  ``X @ Φᵀ`` goes through BLAS, which contracts to FMA and
may even round a row differently with the matrix's height (measured: 1 row in 10⁵ for n = 3), so it is
*not* recomputed here: the caller computes it with numpy on the same chunk as the numpy engine, and the
kernel evaluates the rest in numpy's order, ``ceil(((c − r) − η − first)/spacing − tol)`` with
``c = XΦᵀ + uterm``.  numba compiles without fast-math (no reassociation, no FMA contraction), and
+, −, ÷, ceil, floor are correctly rounded, so the boxes are bit-identical (tested).

*Tube test at least as conservative as numpy* (:func:`affine_tube`).  Here the dot products x̂ᵀΦ_j
are computed in the kernel (one per state and sub-sample, not per pair).  Any two evaluations of an
n-term dot product (any order, with or without FMA) differ by at most 2γ_n Σ|x_k||Φ_dk|, γ_n =
nu/(1 − nu); the kernel widens its value by δ = 8(n + 1)u·(Σ|x_k||Φ_dk| + 10⁻²⁹⁰) ≥ that plus the
rounding of the widening itself (a row of Φ_j with at most one non-zero entry is evaluated exactly by
both: δ = 0).  Every later operation (+, −, min, max) is a rounded monotone function, so each box the
kernel tests contains the box numpy tests for the same pair, and the compiled set test is monotone
(a box inside ⇒ every smaller box inside).  Hence a pair the kernel keeps is kept by numpy: same or
fewer pairs (tested against numpy and against the real ODE).  Per state, one accept test (the hull
over all inputs) and one reject test (an inner box of the first and last sub-sample over all inputs)
decide a state's M pairs at once, with the answers the per-pair tests would give or more
conservative ones (monotonicity again); only states near the set's boundary take the per-pair path.

*Set programs.*  A safe region built from boxes by complement and intersection is, by the
contains/intersects rules of :mod:`designer.spec`, "inside one box and disjoint from a list of boxes"
(:func:`set_program`; the same Boolean value as numpy's test, not an approximation).  Other Set kinds
(ellipsoids, polytopes, unions, an intersection under a complement: their box tests go through the
ball form) return ``None`` and the caller keeps numpy.

*No numba at run time.*  As in :mod:`abstraction._kernels`: called through
:class:`abstraction._native.NativeKernel`, whose cached machine code a later process loads with
:mod:`ctypes` (numba compiles on a cache miss only).  The kernels allocate nothing.
"""

from __future__ import annotations

import importlib.util

import numpy as np

from ._native import NativeKernel, code_key, num_threads, thread_pool

HAVE_NUMBA = importlib.util.find_spec("numba") is not None

__all__ = ["HAVE_NUMBA", "affine_post", "affine_tube", "set_program", "count_transitions", "parallel_rows"]

# dot-product widening of the tube test (module docstring): 8(n + 1) unit roundoffs
_U = 2.0**-53


def _affine_post_py(XP, src, uT, r, eta, first, spacing, rel, imin, imax, lo_out, hi_out):
    """Index boxes of every pair of the rows ``XP = XΦᵀ (k, n)`` × the inputs (``uT = uterm.T (n, M)``):
    the numpy engine's ``_index_box`` + ``np.clip`` in its order, written into ``lo_out/hi_out (k, M, n)``.
    The input loop is innermost and branch-free (LLVM may vectorize it; 0.92 → 0.59 s CPU at 5·10⁷ pairs
    against the per-pair axis loop): a non-relative axis subtracts 0.0, which leaves every float (−0.0
    included) as ``np.where`` does."""
    k, n = XP.shape
    M = uT.shape[1]
    for i in range(k):
        for d in range(n):
            x = XP[i, d]
            rd = r[d]
            ed = eta[d]
            fd = first[d]
            sd = spacing[d]
            off = np.float64(src[i, d]) if rel[d] else 0.0
            for j in range(M):
                c = x + uT[d, j]
                lo = np.ceil((c - rd - ed - fd) / sd - 1e-9) - off
                hi = np.floor((c + rd + ed - fd) / sd + 1e-9) - off
                lo_out[i, j, d] = min(max(lo, imin), imax)
                hi_out[i, j, d] = min(max(hi, imin), imax)


def _affine_tube_py(X, Phi, dfac, rad, ut, mg, ulo, uhi, S_acc, S_ut, S_rr, IL, IU, OL, OU, out, XL, XH, blo, bhi):
    """The tube test of every pair of the rows ``X (k, n)`` × the M inputs into ``out (k, M)``.

    Sub-sample j (J of them): box ``[x̂Φ_jᵀ − δ + ut_j[u] − (rad_j + mg_j[u]), x̂Φ_jᵀ + δ + ut_j[u] + (rad_j
    + mg_j[u])]``; first the hull of all j (split into a state and an input part, ``ulo/uhi`` from the
    caller, as numpy does), then j = J − 1, 0, J − 2, …, 1 until one fails (the end of the period and
    its start fail most often).  The set: inside ``[IL, IU]`` and disjoint from every ``[OL_b, OU_b]``
    (:func:`set_program`).

    Per state, two tests decide all M inputs at once, with the same answers (the set test is monotone
    in the box's corners and every rounded operation here is monotone): the hull's state part plus
    ``S_acc = (min_u ulo, max_u uhi)`` contains every input's hull box — inside: all kept; and for
    j = J − 1 and 0 the box ``[(XL_j + max_u ut_j) − min_u rr_j, (XH_j + min_u ut_j) + min_u rr_j]``
    (``S_ut = (min, max) of ut``, ``S_rr = min_u (rad + mg)``) lies in every input's box j — not
    inside: none kept.  Scratch ``XL, XH (J + 1, n)`` (row J: the hull's state part), ``blo, bhi (n,)``."""
    k, n = X.shape
    J = Phi.shape[0]
    M = ut.shape[1]
    B = OL.shape[0]

    def inside():
        ok = True
        for d in range(n):
            ok = ok and blo[d] >= IL[d] and bhi[d] <= IU[d]
        for b in range(B):
            if not ok:
                break
            meets = True
            for d in range(n):
                meets = meets and bhi[d] >= OL[b, d] and blo[d] <= OU[b, d]
            ok = not meets
        return ok

    for i in range(k):
        for d in range(n):
            XL[J, d] = np.inf
            XH[J, d] = -np.inf
        for j in range(J):
            for d in range(n):
                s = 0.0
                a = 0.0
                for q in range(n):
                    s += X[i, q] * Phi[j, d, q]
                    a += abs(X[i, q]) * abs(Phi[j, d, q])
                e = dfac[j, d] * (a + 1e-290)
                XL[j, d] = s - e
                XH[j, d] = s + e
                XL[J, d] = min(XL[J, d], XL[j, d] - rad[j, d])
                XH[J, d] = max(XH[J, d], XH[j, d] + rad[j, d])
        # the whole state at once: all inputs' hulls inside, or one sub-sample outside for every input
        for d in range(n):
            blo[d] = XL[J, d] + S_acc[0, d]
            bhi[d] = XH[J, d] + S_acc[1, d]
        if inside():
            for u in range(M):
                out[i, u] = True
            continue
        none = False
        for j in (J - 1, 0):
            for d in range(n):
                blo[d] = (XL[j, d] + S_ut[1, j, d]) - S_rr[j, d]
                bhi[d] = (XH[j, d] + S_ut[0, j, d]) + S_rr[j, d]
            if not inside():
                none = True
                break
        if none:
            for u in range(M):
                out[i, u] = False
            continue
        for u in range(M):
            keep = True
            for t in range(J + 1):
                # t = 0: the hull; then the sub-samples J − 1, 0, J − 2, …, 1
                if t == 0:
                    for d in range(n):
                        blo[d] = XL[J, d] + ulo[u, d]
                        bhi[d] = XH[J, d] + uhi[u, d]
                else:
                    j = J - 1 if t == 1 else (0 if t == 2 else J - t + 1)
                    for d in range(n):
                        rr = rad[j, d] + mg[j, u, d]
                        blo[d] = (XL[j, d] + ut[j, u, d]) - rr
                        bhi[d] = (XH[j, d] + ut[j, u, d]) + rr
                ok = inside()
                if t == 0 and ok:
                    break          # the hull is inside: so is every sub-sample box
                if t > 0 and not ok:
                    keep = False
                    break
            out[i, u] = keep


def _count_py(s0, s1, shape, relative, dep_axes, slice_strides, lo_arr, hi_arr, valid, mask, multi):
    """Σ post volumes of the usable pairs of the states ``s0 … s1 − 1`` in ``mask`` (as
    :meth:`Abstraction.transition_count`: valid, and the absolute box inside the grid)."""
    n = shape.size
    M = lo_arr.shape[1]
    total = 0
    for s in range(s0, s1):
        if not mask[s]:
            continue
        r = s
        for k in range(n - 1, -1, -1):
            multi[k] = r % shape[k]
            r //= shape[k]
        sl = 0
        for j in range(dep_axes.size):
            sl += multi[dep_axes[j]] * slice_strides[j]
        for u in range(M):
            if not valid[sl, u]:
                continue
            vol = 1
            inside = True
            for k in range(n):
                lo = np.int64(lo_arr[sl, u, k])
                hi = np.int64(hi_arr[sl, u, k])
                if relative[k]:
                    lo += multi[k]
                    hi += multi[k]
                if lo < 0 or hi >= shape[k]:
                    inside = False
                    break
                vol *= hi - lo + 1
            if inside:
                total += vol
    return total


def _kernel(py, ret: str = "v") -> NativeKernel:
    """The compiled form of ``py`` (object code cached by its source text)."""
    key = code_key(py)

    def factory():
        if not HAVE_NUMBA:  # pragma: no cover - the pure-Python kernel
            return py
        import numba

        return numba.njit(cache=True, nogil=True, error_model="numpy")(py)

    return NativeKernel(factory, key, "affine_" + py.__name__.strip("_").removesuffix("_py"), ret)


_POST = _kernel(_affine_post_py)
_TUBE = _kernel(_affine_tube_py)
_COUNT = _kernel(_count_py, "i")


def parallel_rows(job, rows: int, threads: int | None = None) -> list:
    """Run ``job(a, b)`` on disjoint row ranges covering ``0 … rows − 1``, one per thread (the
    kernels release the GIL); returns the jobs' results in order."""
    T = max(1, min(num_threads() if threads is None else threads, rows))
    if T == 1:
        return [job(0, rows)]
    cut = np.linspace(0, rows, T + 1).astype(np.int64)
    return list(thread_pool(T).map(job, cut[:-1].tolist(), cut[1:].tolist()))


def affine_post(XP, src, uterm, r, eta, first, spacing, rel, imin: int, imax: int, lo_out, hi_out,
                threads: int | None = None) -> None:
    """Index boxes of the chunk's pairs into ``lo_out, hi_out (k, M, n)`` (see :func:`_affine_post_py`)."""
    XP = np.ascontiguousarray(XP, float)
    src = np.ascontiguousarray(src, np.int64)
    consts = [np.ascontiguousarray(a, float) for a in (np.transpose(uterm), r, eta, first, spacing)]
    rel = np.ascontiguousarray(rel, np.bool_)

    def job(a, b):
        _POST(XP[a:b], src[a:b], *consts, rel, int(imin), int(imax), lo_out[a:b], hi_out[a:b])

    parallel_rows(job, XP.shape[0], threads)


def set_program(region, n: int):
    """``(IL, IU, OL, OU)`` with ``region.contains_box(lo, hi)`` ⟺ ``[lo, hi] ⊆ [IL, IU]`` and
    ``[lo, hi] ∩ [OL_b, OU_b] = ∅`` for every b — or ``None`` when a node has no such form (the caller
    keeps the numpy test).

    The rules of :mod:`designer.spec`: C(Box) = contains_box, C(¬x) = ¬I(x), C(∩ parts) = ∧ C(part),
    I(Box) = intersects_box, I(¬y) = ¬C(y) (I(∩ …) and every other Set use the ball form: ``None``).
    So C is a conjunction of "inside B" and "¬ intersects B" literals, and the "inside" ones are one
    box: ``lo ≥ L₁ ∧ lo ≥ L₂`` ⟺ ``lo ≥ max(L₁, L₂)`` exactly in floating point (no NaN bounds)."""
    from designer.spec import BoxSet, Complement, Intersection

    inside: list = []
    outside: list = []

    def emit(node, contains: bool) -> bool:
        t = type(node)
        if t is BoxSet:
            if node.dim != n or np.isnan(node.lower).any() or np.isnan(node.upper).any():
                return False
            (inside if contains else outside).append((node.lower, node.upper))
            return True
        if t is Complement:
            if contains:            # C(¬x) = ¬I(x): x must be a box (¬IBOX) or a complement (¬¬C = C)
                x = node.inner
                if type(x) is BoxSet:
                    return emit(x, False)
                return type(x) is Complement and emit(x.inner, True)
            return False            # I(¬y) at the top of a contains literal never arises above
        if t is Intersection and contains and len(node.parts) > 0:
            return all(emit(p, True) for p in node.parts)
        return False

    if not emit(region, True):
        return None
    IL = np.full(n, -np.inf)
    IU = np.full(n, np.inf)
    for lo, hi in inside:
        IL = np.maximum(IL, lo)
        IU = np.minimum(IU, hi)
    OL = np.ascontiguousarray([b[0] for b in outside], float).reshape(len(outside), n)
    OU = np.ascontiguousarray([b[1] for b in outside], float).reshape(len(outside), n)
    return IL, IU, OL, OU


def tube_widening(Phi: np.ndarray) -> np.ndarray:
    """``(J, n)``: the per-row factor of δ (module docstring); 0 where a row has ≤ 1 non-zero entry."""
    n = Phi.shape[-1]
    nnz = np.count_nonzero(Phi, axis=-1)
    return np.where(nnz <= 1, 0.0, 8.0 * (n + 1) * _U)


def affine_tube(X, Phi, rad, ut, mg, ulo, uhi, program, out, threads: int | None = None) -> None:
    """The tube test of the chunk ``X (k, n)`` × M inputs into ``out (k, M)`` bool (in place)."""
    X = np.ascontiguousarray(X, float)
    Phi = np.ascontiguousarray(Phi, float)
    J, n = Phi.shape[0], Phi.shape[1]
    dfac = np.ascontiguousarray(tube_widening(Phi))
    rad, ut, mg, ulo, uhi = (np.ascontiguousarray(a, float) for a in (rad, ut, mg, ulo, uhi))
    # the per-state shortcuts' input extremes (exactly the values the per-pair tests would round from)
    S_acc = np.ascontiguousarray([ulo.min(0), uhi.max(0)])
    S_ut = np.ascontiguousarray([ut.min(1), ut.max(1)])
    S_rr = np.ascontiguousarray((rad[:, None, :] + mg).min(1))
    consts = [rad, ut, mg, ulo, uhi, S_acc, S_ut, S_rr]
    IL, IU, OL, OU = (np.ascontiguousarray(a, float) for a in program)

    def job(a, b):
        _TUBE(X[a:b], Phi, dfac, *consts, IL, IU, OL, OU, out[a:b], np.empty((J + 1, n)), np.empty((J + 1, n)),
              np.empty(n), np.empty(n))

    parallel_rows(job, X.shape[0], threads)


def count_transitions(shape, relative, dep_axes, slice_strides, lo_arr, hi_arr, valid, mask,
                      threads: int | None = None) -> int:
    """Σ post sizes over the usable pairs of the states in ``mask`` (compiled, threads over states)."""
    shape = np.ascontiguousarray(shape, np.int64)
    relative = np.ascontiguousarray(relative, np.bool_)
    dep_axes = np.ascontiguousarray(dep_axes, np.int64)
    slice_strides = np.ascontiguousarray(slice_strides, np.int64)
    mask = np.ascontiguousarray(mask, np.bool_)
    valid = np.ascontiguousarray(valid, np.bool_)

    def job(a, b):
        return _COUNT(int(a), int(b), shape, relative, dep_axes, slice_strides, lo_arr, hi_arr, valid, mask,
                      np.empty(shape.size, np.int64))

    return int(sum(parallel_rows(job, mask.size, threads)))
