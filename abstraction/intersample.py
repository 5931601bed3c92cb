r"""Inter-sample safety of a pair (x̂, û) — a sharper, proven replacement of the χτ/2 deflation.

The paper keeps the continuous trajectory safe between samples by deflating the safe set by χτ/2
with χ = sup‖f‖ on all of X'×U'×W' (Sec. VI-A).  For the cascade that is ≈ 0.8 at τ = 0.1 and
leaves no room for the paper's own target next to the obstacle.  For affine f we bound the tube
instead, per pair.  In the closed loop the real state starts in ``B∞(x̂, ε)`` (the relation), the
real input is û, and ``w(s)`` is any measurable signal in W' (the neighbours' X').  At sub-sample
times ``t_j = jτ/K``

    q(t_j) ∈ Φ(t_j)x̂ + Γ_u(t_j)û + Γ_w(t_j)w_c + Γ_c(t_j) ⊕ [ |Φ(t_j)|ε + (∫₀^{t_j} e^{Ms}ds)|E| w_r ],

using ``|e^{As}| ≤ e^{Ms}`` elementwise for the Metzler majorant M of A (M_kk = A_kk, M_kl = |A_kl|).
Between sub-samples, as long as the trajectory is in X', ``‖q̇‖ ≤ χ_û := sup_{X'×{û}×W'}|f|`` per
component, so ``q(t) ∈ box_j ⊕ χ_û τ/K`` on ``[t_j, t_{j+1}]``.  If every ``box_j ⊕ χ_û τ/K`` lies in
B ∩ X' (and ``box_K`` does), the trajectory cannot leave B during the period (induction on the first
exit time).  Pairs that fail are not allowed; the sample-time safe set is then deflated by ε only.

*Nonlinear f* (the same argument with the derived Euler enclosure of :mod:`abstraction.transitions`,
replacing the paper's global χτ/2).  Let K ⊇ every τ-trajectory piece from X' (the a-priori box of
:func:`abstraction.transitions.euler_setup`, built here for the *real* coupling box W'), and c_j the
Euler centres of x̂ under û and w_c with step h = τ/K_s.  Every real trajectory from
``q(0) ∈ B∞(x̂, ε)`` with any measurable w(·) in W' satisfies ``|q(t_j) − c_j| ≤ r_j`` componentwise,
where ``r_0 = ε`` and ``r_{j+1} = e^{Mh} r_j + (∫₀^h e^{Ms}ds) G w_r + (h²/2) D`` (M the Metzler bound
of ∂f/∂x, G ≥ |∂f/∂w|, D ≥ |(∂f/∂x) f| on K×{û}×W'; the error recursion of transitions.py with the
cell radius replaced by ε), provided every centre stays where a flow of length h stays in K.  On
``[t_j, t_{j+1}]``, ``q(t) − q(t_j) = ∫ f ∈ [0, h]·[f_lo(û), f_hi(û)]`` (the interval enclosure of f on
K×{û}×W', per axis and with its sign), so the trajectory lies in the box
``[c_j − r_j + h·min(0, f_lo), c_j + r_j + h·max(0, f_hi)]``.  If all K_s such boxes lie in B ∩ X', so
does the whole period's trajectory — the same first-exit induction as above (q(0) ∈ X' holds because
the j = 0 box, which contains the relation ball, is checked too).  A pair whose centre leaves the
admissible part of K is not allowed.  Per pair this is as sharp as the post's enclosure and local in
û: the tube of a slow input is thin even when sup‖f‖ over U' is large.
"""

from __future__ import annotations

import numpy as np

from designer.errors import UserError
from designer.linear import flow_operators, metzler
from designer.model import ControlSystem
from designer.spec import BoxSet, Set

from .grid import Grid

__all__ = ["intersample_allowed"]

NUMPY_CHUNK_PAIRS = 1 << 16   # pairs per chunk of the numpy tube test (the compiled one takes chunk_pairs)


class _EngineError(UserError, ValueError):
    """An invalid ``engine`` of :func:`intersample_allowed`."""


def intersample_allowed(system: ControlSystem, states: Grid, inputs: Grid, *, tau: float, epsilon,
                        safe: Set, w_lower=None, w_upper=None, substeps: int = 10,
                        chunk_pairs: int = 1 << 21, progress=None, engine: str = "auto") -> np.ndarray:
    """``(states, inputs)`` bool: the whole inter-sample tube of the pair stays in ``safe ∩ X'``.

    ``w_lower, w_upper``: the box of the *real* coupling signal (the neighbours' X' on the coupled
    components).  Affine f: exact flow operators; nonlinear f: the derived Euler enclosure (module
    docstring; ``substeps`` Euler steps, the abstraction's default).  ``progress(done, total)`` is called
    after each chunk of source states (the CLI shows it with an ETA).  ``engine``: for affine f and a
    safe set built from boxes, complements and intersections, ``'auto'`` runs the compiled test of
    :mod:`abstraction._affine_kernels` when numba is installed (it keeps the same or fewer pairs than
    the numpy test: its boxes are widened by a bound on the dot products' rounding); ``'numpy'`` the
    vectorized test below.
    """
    if engine not in ("auto", "numpy"):
        raise _EngineError(f"intersample_allowed: engine must be 'auto' or 'numpy', got {engine!r} — 'auto' "
                           "uses the compiled tube test where it applies")
    n, p = system.n, system.p
    wl = np.zeros(p) if w_lower is None else np.asarray(w_lower, float).reshape(p)
    wu = np.zeros(p) if w_upper is None else np.asarray(w_upper, float).reshape(p)
    eps = np.broadcast_to(np.asarray(epsilon, float), (n,))
    region = safe & BoxSet(system.X.lower, system.X.upper)
    U = inputs.points()
    if not system.is_affine:
        return _nonlinear_allowed(system, states, U, tau, eps, region, wl, wu, substeps, chunk_pairs, progress)
    A, B, E, c0 = system.affine_matrices
    m = system.m
    wc, wr = 0.5 * (wl + wu), 0.5 * (wu - wl)
    # χ_û per input and component: sup over X'×{û}×W' of |f| (exact for affine f)
    fc = U @ B.T + (system.X.center @ A.T + E @ wc + c0)[None]
    chi = np.abs(fc) + (np.abs(A) @ system.X.radius + np.abs(E) @ wr)[None]     # (M, n)
    margin = chi * tau / substeps
    Mz = metzler(A)
    ops = []
    for j in range(substeps + 1):
        t = tau * j / substeps
        Phi, G = flow_operators(A, np.hstack([B, E, c0[:, None]]), t)
        _, IM = flow_operators(Mz, np.eye(n), t)
        rad = np.abs(Phi) @ eps + IM @ (np.abs(E) @ wr)
        uterm = U @ G[:, :m].T + G[:, m:m + p] @ wc + G[:, -1]
        ops.append((Phi, uterm, rad, margin if j < substeps else np.zeros_like(margin)))
    S, Mi = states.size, U.shape[0]
    out = np.ones((S, Mi), bool)
    ulo = np.min([uterm - mg for _, uterm, _, mg in ops], axis=0)
    uhi = np.max([uterm + mg for _, uterm, _, mg in ops], axis=0)
    kernel = _compiled_tube(region, n, ops, ulo, uhi, engine)
    # the numpy test in chunks of NUMPY_CHUNK_PAIRS: its (pairs, n) temporaries then stay in cache (a ball
    # in 3-D, 2.8·10⁷ pairs: 13.9–14.9 s with chunks of 2²¹ pairs, 7.6–8.8 s with 2¹⁶, the same mask)
    step = max(1, (chunk_pairs if kernel is not None else min(chunk_pairs, NUMPY_CHUNK_PAIRS)) // Mi)
    for a in range(0, S, step):
        X = states.points(np.arange(a, min(a + step, S)))
        if kernel is not None:   # compiled: same or fewer pairs than the numpy test below (_affine_kernels)
            kernel(X, out[a:a + X.shape[0]])
            if progress is not None:
                progress(a // step, -(-S // step))
            continue
        # 1) one test on a hull of all sub-sample boxes, split into a state part and an input part
        #    (min_j(a_j + b_j) ≥ min_j a_j + min_j b_j: a larger, still enclosing box): most pairs pass it
        xlo = np.min([X @ Phi.T - rad for Phi, _, rad, _ in ops], axis=0)
        xhi = np.max([X @ Phi.T + rad for Phi, _, rad, _ in ops], axis=0)
        ok = region.contains_box(xlo[:, None, :] + ulo[None], xhi[:, None, :] + uhi[None]).reshape(-1)
        # 2) the exact per-sub-sample test for the pairs whose hull touches the boundary
        redo = np.flatnonzero(~ok)
        if redo.size:
            si, ui = np.divmod(redo, Mi)
            live = np.arange(redo.size)
            for Phi, uterm, rad, mg in ops[::-1]:  # the end of the period fails most often: test it first
                cen = X[si[live]] @ Phi.T + uterm[ui[live]]
                r = rad[None, :] + mg[ui[live]]
                live = live[region.contains_box(cen - r, cen + r)]
                if live.size == 0:
                    break
            good = np.zeros(redo.size, bool)
            good[live] = True
            ok[redo] = good
        out[a:a + X.shape[0]] = ok.reshape(X.shape[0], Mi)
        if progress is not None:
            progress(a // step, -(-S // step))
    return out


def _nonlinear_allowed(system: ControlSystem, states: Grid, U: np.ndarray, tau: float, eps: np.ndarray,
                       region: Set, wl: np.ndarray, wu: np.ndarray, substeps: int, chunk_pairs: int,
                       progress=None) -> np.ndarray:
    """The nonlinear tube test of the module docstring, chunked over source states."""
    from .transitions import AbstractionOptions, euler_centres, euler_setup

    n, Mi = system.n, U.shape[0]
    # no translation-invariant shortcut here: the safe set is not translation-invariant
    es = euler_setup(system, U, wl, wu, tau, system.X.lower, system.X.upper,
                     AbstractionOptions(substeps=substeps), np.zeros(n, bool))
    radii = es.radii(eps)                                   # (K, M, n): r_1 … r_K
    r_start = np.concatenate([np.broadcast_to(eps, (1, Mi, n)), radii[:-1]])   # r_0 … r_{K−1}
    drift_lo = es.h * np.minimum(0.0, es.F_u_lo)            # (M, n): how far a sub-step may move down
    drift_hi = es.h * np.maximum(0.0, es.F_u_hi)
    wc = 0.5 * (wl + wu)
    S = states.size
    out = np.empty((S, Mi), bool)
    step = max(1, min(chunk_pairs, 1 << 16) // Mi)          # the vector field keeps work arrays per instruction
    for a in range(0, S, step):
        X = states.points(np.arange(a, min(a + step, S)))
        k = X.shape[0]
        c = np.repeat(X[:, None, :], Mi, axis=1)            # c_0 = x̂
        ok = np.ones((k, Mi), bool)
        blo = np.empty((substeps, k, Mi, n))
        bhi = np.empty_like(blo)
        for j, nxt in enumerate(euler_centres(system, X, U, wc, es.h, substeps)):
            blo[j] = c - r_start[j] + drift_lo               # box_j ⊕ the sub-step's drift, with c = c_j
            bhi[j] = c + r_start[j] + drift_hi
            c = nxt                                          # c_{j+1}: its error bound needs it in K's core
            ok &= np.all((c >= es.Kin_lo) & (c <= es.Kin_hi), axis=-1)
        # 1) the hull of the period's boxes: most pairs pass this one test
        hlo, hhi = blo.min(0), bhi.max(0)
        inside = region.contains_box(hlo, hhi)
        # 2) box by box for the pairs whose hull touches the boundary
        redo = np.flatnonzero(ok & ~inside)
        if redo.size:
            si, ui = np.divmod(redo, Mi)
            live = np.arange(redo.size)
            for j in range(substeps - 1, -1, -1):  # the end of the period fails most often: test it first
                lo_j, hi_j = blo[j, si[live], ui[live]], bhi[j, si[live], ui[live]]
                live = live[region.contains_box(lo_j, hi_j)]
                if live.size == 0:
                    break
            good = np.zeros(redo.size, bool)
            good[live] = True
            inside.reshape(-1)[redo] = good
        out[a:a + k] = ok & inside
        if progress is not None:
            progress(a // step, -(-S // step))
    return out



def _compiled_tube(region: Set, n: int, ops: list, ulo: np.ndarray, uhi: np.ndarray, engine: str):
    """``kernel(X, out)`` running the compiled affine tube test on a chunk, or ``None`` (numpy test):
    ``engine='numpy'``, numba not installed, or a safe set without a compiled box test."""
    if engine == "numpy":
        return None
    from . import _affine_kernels as ak

    if not ak.HAVE_NUMBA:
        return None
    program = ak.set_program(region, n)
    if program is None:
        return None
    Phi = np.stack([o[0] for o in ops])
    rad = np.stack([o[2] for o in ops])
    ut = np.stack([o[1] for o in ops])
    mg = np.stack([o[3] for o in ops])

    def kernel(X, out):
        ak.affine_tube(X, Phi, rad, ut, mg, ulo, uhi, program, out)

    return kernel
