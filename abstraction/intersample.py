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
"""

from __future__ import annotations

import numpy as np

from designer.linear import flow_operators, metzler
from designer.model import ControlSystem
from designer.spec import BoxSet, Set

from .grid import Grid

__all__ = ["intersample_allowed"]


def intersample_allowed(system: ControlSystem, states: Grid, inputs: Grid, *, tau: float, epsilon,
                        safe: Set, w_lower=None, w_upper=None, substeps: int = 10,
                        chunk_pairs: int = 1 << 21) -> np.ndarray:
    """``(states, inputs)`` bool: the whole inter-sample tube of the pair stays in ``safe ∩ X'``.

    ``w_lower, w_upper``: the box of the *real* coupling signal (the neighbours' X' on the coupled
    components).  Affine systems only (raises ``NotImplementedError`` otherwise — use the χτ/2
    deflation of :func:`abstraction.spec.abstract_spec` there).
    """
    if not system.is_affine:
        raise NotImplementedError(f"system {system.name!r} is nonlinear: the tube check is implemented for "
                                  "affine f; deflate the safe set by χτ/2 instead (abstract_spec(chi_tau_half=...))")
    A, B, E, c0 = system.affine_matrices
    n, m, p = system.n, system.m, system.p
    wl = np.zeros(p) if w_lower is None else np.asarray(w_lower, float).reshape(p)
    wu = np.zeros(p) if w_upper is None else np.asarray(w_upper, float).reshape(p)
    wc, wr = 0.5 * (wl + wu), 0.5 * (wu - wl)
    eps = np.broadcast_to(np.asarray(epsilon, float), (n,))
    region = safe & BoxSet(system.X.lower, system.X.upper)
    U = inputs.points()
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
    step = max(1, chunk_pairs // Mi)
    for a in range(0, S, step):
        X = states.points(np.arange(a, min(a + step, S)))
        # 1) one test on a hull of all sub-sample boxes, split into a state part and an input part
        #    (min_j(a_j + b_j) ≥ min_j a_j + min_j b_j: a larger, still enclosing box): most pairs pass it
        xlo = np.min([X @ Phi.T - rad for Phi, _, rad, _ in ops], axis=0)
        xhi = np.max([X @ Phi.T + rad for Phi, _, rad, _ in ops], axis=0)
        hlo = xlo[:, None, :] + ulo[None]
        hhi = xhi[:, None, :] + uhi[None]
        ok = region.contains_ball(((hlo + hhi) / 2).reshape(-1, n), ((hhi - hlo) / 2).reshape(-1, n))
        # 2) the exact per-sub-sample test for the pairs whose hull touches the boundary
        redo = np.flatnonzero(~ok)
        if redo.size:
            si, ui = np.divmod(redo, Mi)
            live = np.arange(redo.size)
            for Phi, uterm, rad, mg in ops[::-1]:  # the end of the period fails most often: test it first
                cen = X[si[live]] @ Phi.T + uterm[ui[live]]
                live = live[region.contains_ball(cen, rad[None, :] + mg[ui[live]])]
                if live.size == 0:
                    break
            good = np.zeros(redo.size, bool)
            good[live] = True
            ok[redo] = good
        out[a:a + X.shape[0]] = ok.reshape(X.shape[0], Mi)
    return out
