r"""Quadratic δ-ISS Lyapunov certificates by SDP (cvxpy + Clarabel), DESIGN.md "Quadratic certificate".

Candidate: ``V(x, x') = ‖P^{1/2}(x − x')‖₂`` with ``P ≻ 0``.  Write e = x − x'.  By the mean-value
theorem along the segment between (x, u, w) and (x', u', w') (which lies in the convex box
X'×U'×W'),

    f(x,u,w) − f(x',u',w') = J̄_x e + J̄_u (u−u') + J̄_w (w−w'),

where each averaged Jacobian J̄ lies in the convex hull of the Jacobian's values on the box, hence in
its interval enclosure 𝒥 (exact, a single matrix, for affine f).  Then, with ∇_e V = P e / V,

    V̇ = eᵀP J̄_x e / V + eᵀP J̄_u Δu / V + eᵀP J̄_w Δw / V
       ≤ −λ V + ‖P^{1/2} J̄_u‖_{∞→2} ‖Δu‖∞ + ‖P^{1/2} J̄_w‖_{∞→2} ‖Δw‖∞          (Cauchy–Schwarz)

provided ``J_xᵀ P + P J_x ≼ −2λ P`` for every J_x in 𝒥_x; this LMI is affine in J_x, so it suffices on
the vertices of the interval matrix.  Hence (∞-norm convention of DESIGN.md)

* ``sigma_u = max_{J∈𝒥_u} ‖P^{1/2} J‖_{∞→2}``, ``sigma_d = max_{J∈𝒥_w} ‖P^{1/2} J‖_{∞→2}``
  (a convex function of J and of the ∞-ball direction, maximised over vertices),
* ``alpha_lo = min_k (P⁻¹)_kk^{-1/2}`` (``min_{‖e‖∞=1} ‖P^{1/2}e‖``), ``alpha_hi = gamma =
  max_{v∈{±1}ⁿ} ‖P^{1/2} v‖`` (V is a norm, so the triangle inequality gives γ = ᾱ).

Maximising λ is quasi-convex (a generalized eigenvalue problem): bisection on λ with an SDP
feasibility problem in P (λ is a cvxpy Parameter, so the problem is compiled once).  The reported λ
is *recomputed from the returned P* by an eigenvalue computation, never read off the solver.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from .errors import UserError

__all__ = [
    "Certificate",
    "CertificateNotFound",
    "LyapunovOptions",
    "JacobianEnclosure",
    "certify_quadratic",
    "certify_scalar",
    "certificate_from_P",
    "interval_vertices",
    "inf_to_2_norm",
]

Norm = Literal["inf", "paper"]


class CertificateNotFound(UserError, RuntimeError):
    """No quadratic δ-ISS certificate exists for this subsystem (best λ ≤ 0)."""

    def __init__(self, name: str, best_lambda: float, detail: str = "") -> None:
        self.name = name
        self.best_lambda = best_lambda
        msg = (f"subsystem {name!r}: no quadratic δ-ISS certificate, best λ = {best_lambda:.4g} ≤ 0 — "
               "no quadratic V(x, x') = (x − x')ᵀP(x − x') proves the open loop incrementally stable on X' (the "
               "LMIs at the Jacobian enclosure's vertices are infeasible; a non-quadratic one might exist): "
               "stabilize it, shrink X'/U' if the Jacobian enclosure is too loose, or use the growth relation "
               "(--relation auto)")
        super().__init__(msg + (f"; {detail}" if detail else ""))


@dataclass(frozen=True)
class LyapunovOptions:
    """Options of the certificate search.

    ``max_condition``: upper bound κ on cond(P) in the SDP (``I ≼ P ≼ κI``); ``bisection_tol``:
    relative gap at which the λ-bisection stops; ``lambda_fractions``: after the best λ* is found, P is
    re-optimised for the smallest condition number subject to ``λ ≥ f·λ*`` for each f, and the P
    with the largest ``λ·α/γ`` is kept (a well-conditioned P gives a larger η bound; trading a little
    λ for conditioning often pays); ``max_vertices``: cap on the
    vertex set of the Jacobian enclosure.
    """

    max_condition: float = 1e4
    bisection_tol: float = 1e-4
    max_bisection: int = 40
    lambda_fractions: tuple[float, ...] = (0.999, 0.95, 0.9, 0.75, 0.5, 0.3)
    max_vertices: int = 1024
    solver: str = "CLARABEL"
    # n = 1 (a scalar state): the certificate in closed form (certify_scalar), no SDP; False forces the SDP
    closed_form_1d: bool = True

    def __post_init__(self) -> None:
        if not self.max_condition > 1:
            raise ValueError(f"LyapunovOptions.max_condition must be > 1, got {self.max_condition}")
        if not 0 < self.bisection_tol < 1:
            raise ValueError(f"LyapunovOptions.bisection_tol must be in (0, 1), got {self.bisection_tol}")
        if not self.lambda_fractions or not all(0 < f <= 1 for f in self.lambda_fractions):
            raise ValueError(f"LyapunovOptions.lambda_fractions must be values in (0, 1], got {self.lambda_fractions}")
        if self.max_vertices < 1:
            raise ValueError(f"LyapunovOptions.max_vertices must be >= 1, got {self.max_vertices}")


@dataclass(frozen=True, eq=False)
class JacobianEnclosure:
    """Interval enclosures ``[lo, hi]`` of ∂f/∂x (n×n), ∂f/∂u (n×m), ∂f/∂w (n×p) on X'×U'×W'."""

    Jx_lo: np.ndarray
    Jx_hi: np.ndarray
    Ju_lo: np.ndarray
    Ju_hi: np.ndarray
    Jw_lo: np.ndarray
    Jw_hi: np.ndarray
    exact: bool = False  # True for affine f: lo == hi, the Jacobian itself

    @classmethod
    def constant(cls, A: np.ndarray, B: np.ndarray, E: np.ndarray) -> "JacobianEnclosure":
        A, B, E = (np.asarray(M, float) for M in (A, B, E))
        return cls(A, A, B, B, E, E, exact=True)


@dataclass(frozen=True, eq=False)
class Certificate:
    """A δ-ISS Lyapunov function ``V = ‖P^{1/2}(x−x')‖₂`` with linear K∞ bounds (Def. 5, eq. (7)).

    ``V̇ ≤ −lam·V + sigma_u‖Δu‖ + sigma_d‖Δw‖``; ``alpha_lo‖e‖ ≤ V ≤ alpha_hi‖e‖``;
    ``V(x',x) − V(x'',x) ≤ gamma‖x'−x''‖``; norms are ∞-norms (``norm='inf'``) or Euclidean
    (``norm='paper'``, the convention of the paper's Table I).
    """

    name: str
    P: np.ndarray
    lam: float
    alpha_lo: float
    alpha_hi: float
    gamma: float
    sigma_u: float
    sigma_d: float
    norm: Norm = "inf"
    stats: dict = field(default_factory=dict)

    @property
    def P_half(self) -> np.ndarray:
        w, U = np.linalg.eigh(self.P)
        return (U * np.sqrt(w)) @ U.T

    def V(self, x: np.ndarray, xp: np.ndarray) -> np.ndarray:
        """V(x, x') row-wise for arrays of shape ``(k, n)``."""
        e = np.atleast_2d(x) - np.atleast_2d(xp)
        return np.sqrt(np.einsum("ki,ij,kj->k", e, self.P, e))

    def to_dict(self) -> dict:
        return {"name": self.name, "P": self.P.tolist(), "lambda": self.lam, "alpha_lo": self.alpha_lo,
                "alpha_hi": self.alpha_hi, "gamma": self.gamma, "sigma_u": self.sigma_u,
                "sigma_d": self.sigma_d, "norm": self.norm,
                "stats": {k: v for k, v in self.stats.items() if isinstance(v, (int, float, str))}}

    def __repr__(self) -> str:
        return (f"Certificate({self.name!r}, norm={self.norm}: λ={self.lam:.4f}, α={self.alpha_lo:.4f}, "
                f"ᾱ=γ={self.alpha_hi:.4f}, σ_u={self.sigma_u:.4f}, σ_d={self.sigma_d:.4f})")


# ---------------------------------------------------------------------------------------------------
def interval_vertices(lo: np.ndarray, hi: np.ndarray, cap: int) -> np.ndarray:
    """Vertices of the interval matrix ``[lo, hi]``: shape ``(2^k, *lo.shape)``, k uncertain entries."""
    lo = np.asarray(lo, float)
    hi = np.asarray(hi, float)
    unc = np.flatnonzero((hi > lo).ravel())
    if 2 ** unc.size > cap:
        raise ValueError(
            f"the Jacobian enclosure has {unc.size} uncertain entries, i.e. {2 ** unc.size} vertices > "
            f"max_vertices={cap}; raise LyapunovOptions.max_vertices or split X' into smaller boxes"
        )
    V = np.repeat(lo.ravel()[None], 2 ** unc.size, axis=0)
    if unc.size:
        bits = (np.arange(2 ** unc.size)[:, None] >> np.arange(unc.size)) & 1
        V[:, unc] = np.where(bits == 1, hi.ravel()[unc], lo.ravel()[unc])
    return V.reshape((-1,) + lo.shape)


def inf_to_2_norm(P_half: np.ndarray, J_lo: np.ndarray, J_hi: np.ndarray, *, scale: np.ndarray | None = None) -> float:
    """``max_{J∈[J_lo,J_hi], ‖v‖∞≤1} ‖P^{1/2} J diag(scale) v‖₂`` — exact (vertex enumeration).

    For fixed v, y = J diag(scale) v ranges over a box (entries of J independent), and a convex
    function of y is maximised on that box's vertices; v ranges over {±1}^m (up to sign).
    """
    J_lo = np.atleast_2d(J_lo)
    J_hi = np.atleast_2d(J_hi)
    n, m = J_lo.shape
    if m == 0:
        return 0.0
    s = np.ones(m) if scale is None else np.asarray(scale, float)
    Jl, Jh = np.minimum(J_lo * s, J_hi * s), np.maximum(J_lo * s, J_hi * s)
    if m > 20:
        raise ValueError(f"inf_to_2_norm: {m} columns is too many for exact enumeration")
    bits = (np.arange(2 ** (m - 1))[:, None] >> np.arange(m)) & 1
    V = np.where(bits == 1, -1.0, 1.0)  # (K, m), first entry fixed to +1 by symmetry
    # y-box per direction: center Jc v ± |Jr| |v|
    Jc, Jr = 0.5 * (Jl + Jh), 0.5 * (Jh - Jl)
    yc = V @ Jc.T
    yr = np.abs(V) @ Jr.T
    unc = np.flatnonzero(np.any(yr > 0, axis=0))
    if unc.size > 16:
        raise ValueError("inf_to_2_norm: too many uncertain rows for exact enumeration")
    best = 0.0
    signs = (np.arange(2 ** unc.size)[:, None] >> np.arange(unc.size)) & 1
    signs = np.where(signs == 1, 1.0, -1.0)
    for sg in signs:
        y = yc.copy()
        y[:, unc] += sg * yr[:, unc]
        best = max(best, float(np.max(np.linalg.norm(y @ P_half.T, axis=1))))
    return best


def _spectral_max(P_half, J_lo, J_hi, cap) -> float:
    if np.atleast_2d(J_lo).shape[1] == 0:
        return 0.0
    return max(float(np.linalg.norm(P_half @ J, 2)) for J in interval_vertices(J_lo, J_hi, cap))


def _sqrtm_psd(P: np.ndarray) -> np.ndarray:
    w, U = np.linalg.eigh(P)
    return (U * np.sqrt(np.maximum(w, 0.0))) @ U.T


def _vertex_count(lo, hi) -> int:
    return 2 ** int(np.count_nonzero(np.asarray(hi, float) > np.asarray(lo, float)))


def _norm_bounded_factors(lo, hi):
    """``J = J_c + D F E`` with ``F = diag(δ)``, ``|δ| ≤ 1``: one column of D and row of E per uncertain entry
    (k, l) of radius R_kl, ``D[:, q] = √R_kl e_k``, ``E[q, :] = √R_kl e_lᵀ`` (so ``D F E = Σ δ_q R_kl e_k e_lᵀ``)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    Jc, R = 0.5 * (lo + hi), 0.5 * (hi - lo)
    k, l = np.nonzero(R > 0)
    n = lo.shape[0]
    D = np.zeros((n, k.size))
    E = np.zeros((k.size, n))
    r = np.sqrt(R[k, l])
    D[k, np.arange(k.size)] = r
    E[np.arange(k.size), l] = r
    return Jc, D, E


def lambda_lower(P: np.ndarray, enc: JacobianEnclosure, max_vertices: int = 1024) -> float:
    """A proven lower bound of the decay rate λ of ``V = ‖P^½(x − x')‖`` over the Jacobian enclosure.

    Up to ``max_vertices`` vertices: the exact vertex test (:func:`certified_lambda`; the LMI is affine in
    J, so the vertices of the interval matrix suffice).  Beyond: the norm-bounded form ``J = J_c + DFE``,
    ``‖F‖ ≤ 1`` (:func:`_norm_bounded_factors`), and Petersen's lemma (Young's inequality
    ``PDFE + EᵀFᵀDᵀP ≼ μ⁻¹PDDᵀP + μEᵀE`` for any μ > 0, since FFᵀ ≼ I): every J of the enclosure satisfies
    ``JᵀP + PJ ≼ J_cᵀP + PJ_c + μ⁻¹PDDᵀP + μEᵀE =: Ψ(μ)``, so ``λ = −½ λ_max(L⁻¹Ψ(μ)L⁻ᵀ)`` (P = LLᵀ) is
    certified for every μ; the best of a golden-section search over log μ is returned, with the same
    rounding margin as the vertex test.  Conservative (F is really diagonal), never unsound.
    """
    if _vertex_count(enc.Jx_lo, enc.Jx_hi) <= max_vertices:
        return certified_lambda(P, interval_vertices(enc.Jx_lo, enc.Jx_hi, max_vertices))
    Jc, D, E = _norm_bounded_factors(enc.Jx_lo, enc.Jx_hi)
    L = np.linalg.cholesky(P)
    Li = np.linalg.inv(L)
    base = Jc.T @ P + P @ Jc
    PD = P @ D
    A1, A2 = PD @ PD.T, E.T @ E
    cond = np.linalg.cond(P)

    def lam_at(logmu: float) -> float:
        mu = float(np.exp(logmu))
        S = Li @ (base + A1 / mu + mu * A2) @ Li.T
        ev = np.linalg.eigvalsh(0.5 * (S + S.T))
        return -0.5 * (float(ev[-1]) + 64 * np.finfo(float).eps * float(np.abs(ev).max() + 1.0) * cond)

    a, b = -20.0, 20.0
    g = (np.sqrt(5) - 1) / 2
    c, d = b - g * (b - a), a + g * (b - a)
    fc, fd = lam_at(c), lam_at(d)
    best = max(fc, fd)
    for _ in range(60):
        if fc > fd:
            b, d, fd = d, c, fc
            c = b - g * (b - a)
            fc = lam_at(c)
        else:
            a, c, fc = c, d, fd
            d = a + g * (b - a)
            fd = lam_at(d)
        best = max(best, fc, fd)
    return best


def _bisect_lambda(prob, lam, P, certified, lam_lo: float, lam_hi: float, options: LyapunovOptions, *,
                   quiet: bool = False):
    """Bisection on the DPP parameter ``lam`` of the feasibility SDP ``prob`` in the variable ``P``: a
    mid-point counts only when the solver's P, re-checked soundly (``certified(P) ≥ mid``), really
    certifies it.  Returns (best P, final upper end, SDP solves)."""
    import cvxpy as cp

    best_P = np.eye(P.shape[0])
    scale = max(1.0, abs(lam_lo), abs(lam_hi))
    solves = it = 0
    while lam_hi - lam_lo > options.bisection_tol * scale and it < options.max_bisection:
        it += 1
        mid = 0.5 * (lam_lo + lam_hi)
        lam.value = mid
        try:
            with warnings.catch_warnings():  # an inaccurate P is re-checked soundly below
                if quiet:
                    warnings.filterwarnings("ignore", message="Solution may be inaccurate")
                prob.solve(solver=options.solver)
            ok = prob.status in ("optimal", "optimal_inaccurate") and P.value is not None
        except cp.error.SolverError:
            ok = False
        solves += 1
        if ok:
            cand = 0.5 * (P.value + P.value.T)
            if np.linalg.eigvalsh(cand)[0] > 0 and certified(cand) >= mid - 1e-6 * scale:
                lam_lo, best_P = mid, cand
                continue
        lam_hi = mid
    return best_P, lam_hi, solves


def _certify_norm_bounded(name: str, enc: JacobianEnclosure, *, options: LyapunovOptions, norm: Norm,
                          t0: float) -> Certificate:
    """The SDP for enclosures with more than ``max_vertices`` vertices: maximise λ by bisection subject to
    the Schur complement of Petersen's bound (:func:`lambda_lower`),
    ``[[J_cᵀP + PJ_c + 2λP + μEᵀE, PD], [DᵀP, −μI]] ≼ 0``, linear in (P, μ) for fixed λ."""
    import cvxpy as cp

    Jc, D, E = _norm_bounded_factors(enc.Jx_lo, enc.Jx_hi)
    n, q = Jc.shape[0], D.shape[1]
    I = np.eye(n)
    P = cp.Variable((n, n), symmetric=True)
    mu = cp.Variable(nonneg=True)
    lam = cp.Parameter()
    top = Jc.T @ P + P @ Jc + 2 * lam * P + mu * (E.T @ E)
    blk = cp.bmat([[top, P @ D], [D.T @ P, -mu * np.eye(q)]])
    prob = cp.Problem(cp.Minimize(0), [P >> I, P << options.max_condition * I, 0.5 * (blk + blk.T) << 0])
    # bracket: the centre's spectral abscissa is an upper bound of any common quadratic λ; P = I gives
    # a lower one (possibly negative)
    lam_hi = -float(np.max(np.linalg.eigvals(Jc).real))
    lam_lo = lambda_lower(I, enc, 0)
    best_P, lam_hi, solves = _bisect_lambda(prob, lam, P, lambda c: lambda_lower(c, enc, 0), lam_lo, lam_hi,
                                            options, quiet=True)
    best_lam = lambda_lower(best_P, enc, 0)
    if best_lam <= 0:
        raise CertificateNotFound(name, best_lam)
    stats = {"sdp_solves": solves, "seconds": time.perf_counter() - t0, "lambda_upper": lam_hi,
             "lambda_max": best_lam, "vertices": _vertex_count(enc.Jx_lo, enc.Jx_hi),
             "condition": float(np.linalg.cond(best_P)),
             "method": f"norm-bounded LMI (Petersen's lemma, {q} uncertain entries; clarabel)"}
    return certificate_from_P(name, best_P / np.linalg.eigvalsh(best_P)[0], enc, norm=norm,
                              max_vertices=options.max_vertices, stats=stats)


def certified_lambda(P: np.ndarray, Jx_vertices: np.ndarray) -> float:
    """Largest λ with ``JᵀP + PJ ≼ −2λP`` for all vertices — from eigenvalues, with a rounding margin."""
    L = np.linalg.cholesky(P)
    Li = np.linalg.inv(L)
    worst = -np.inf
    for J in Jx_vertices:
        M = J.T @ P + P @ J
        S = Li @ M @ Li.T
        S = 0.5 * (S + S.T)
        ev = np.linalg.eigvalsh(S)
        worst = max(worst, float(ev[-1]) + 64 * np.finfo(float).eps * float(np.abs(ev).max() + 1.0)
                    * np.linalg.cond(P))
    return -0.5 * worst


def certificate_from_P(name: str, P: np.ndarray, enc: JacobianEnclosure, *, norm: Norm = "inf",
                       max_vertices: int = 1024, stats: dict | None = None) -> Certificate:
    """Evaluate every constant of a given ``P`` soundly (used after the SDP, and for user-given P)."""
    P = 0.5 * (np.asarray(P, float) + np.asarray(P, float).T)
    if np.linalg.eigvalsh(P)[0] <= 0:
        raise ValueError(f"subsystem {name!r}: P must be positive definite")
    Ph = _sqrtm_psd(P)
    lam = lambda_lower(P, enc, max_vertices)
    up, down = 1 + 1e-12, 1 - 1e-12
    if norm == "inf":
        alpha_lo = float(np.min(1.0 / np.sqrt(np.diag(np.linalg.inv(P))))) * down
        n = P.shape[0]
        if n <= 16:
            bits = (np.arange(2 ** max(n - 1, 0))[:, None] >> np.arange(n)) & 1
            Vv = np.where(bits == 1, -1.0, 1.0)
            alpha_hi = float(np.sqrt(np.max(np.einsum("ki,ij,kj->k", Vv, P, Vv)))) * up
        else:  # triangle inequality over the unit vectors: a sound (looser) bound
            alpha_hi = float(np.sum(np.linalg.norm(Ph, axis=0))) * up
        sigma_u = inf_to_2_norm(Ph, enc.Ju_lo, enc.Ju_hi) * up
        sigma_d = inf_to_2_norm(Ph, enc.Jw_lo, enc.Jw_hi) * up
    elif norm == "paper":
        ev = np.linalg.eigvalsh(P)
        alpha_lo = float(np.sqrt(ev[0])) * down
        alpha_hi = float(np.sqrt(ev[-1])) * up
        sigma_u = _spectral_max(Ph, enc.Ju_lo, enc.Ju_hi, max_vertices) * up
        sigma_d = _spectral_max(Ph, enc.Jw_lo, enc.Jw_hi, max_vertices) * up
    else:
        raise ValueError(f"norm must be 'inf' or 'paper', got {norm!r}")
    return Certificate(name, P, lam, alpha_lo, alpha_hi, alpha_hi, sigma_u, sigma_d, norm, dict(stats or {}))


def certify_scalar(name: str, enc: JacobianEnclosure, *, options: LyapunovOptions = LyapunovOptions(),
                   norm: Norm = "inf") -> Certificate:
    r"""The optimal quadratic certificate of a subsystem with one state (n = 1), in closed form.

    *Claim.*  For n = 1 the certificate :func:`certify_quadratic`'s SDP would return (after its
    normalisation ``P / λ_min(P)``) is ``P = [[1]]``, with ``λ = −max 𝒥_x = −Jx_hi``, and no quadratic V
    has a larger λ.

    *Proof.*  Every candidate is ``P = [[p]]``, p > 0, ``V = √p |x − x'|``.  The LMI
    ``J p + p J ≼ −2λ p`` reads ``2p(J + λ) ≤ 0``, i.e. ``λ ≤ −J``, for every J in the interval
    ``[Jx_lo, Jx_hi]``; so the largest certified λ is ``−Jx_hi`` for *every* p: the bisection has
    nothing to choose (its bracket ``[min_J −J, min_J −J]`` is one point) and the polish step, which
    maximises the scale-free merit ``λ·α/γ = λ``, cannot improve it either.  The normalisation divides P by
    its smallest eigenvalue p, so the SDP's answer is exactly ``P = [[1]]`` (up to the solver's
    rounding, which the normalisation removes).  ∎

    The constants are then evaluated by :func:`certificate_from_P` exactly as after the SDP — λ from
    :func:`certified_lambda` (with its rounding margin), α, γ, σ_u, σ_d by the same sound formulas — so
    nothing is read off a closed form that the SDP path re-checks: only the search is skipped.
    Raises :class:`CertificateNotFound` when λ ≤ 0 (``Jx_hi ≥ 0``: not incrementally stable).
    """
    t0 = time.perf_counter()
    P = np.ones((1, 1))
    cert = certificate_from_P(name, P, enc, norm=norm, max_vertices=options.max_vertices)
    if cert.lam <= 0:
        raise CertificateNotFound(name, cert.lam)
    stats = {"sdp_solves": 0, "seconds": time.perf_counter() - t0, "lambda_upper": -float(np.max(enc.Jx_hi)),
             "lambda_max": cert.lam, "vertices": _vertex_count(enc.Jx_lo, enc.Jx_hi), "condition": 1.0,
             "method": "closed form (n = 1: P = 1, λ = −max ∂f/∂x)"}
    return Certificate(cert.name, cert.P, cert.lam, cert.alpha_lo, cert.alpha_hi, cert.gamma, cert.sigma_u,
                       cert.sigma_d, cert.norm, stats)


def certify_quadratic(name: str, enc: JacobianEnclosure, *, options: LyapunovOptions = LyapunovOptions(),
                      norm: Norm = "inf") -> Certificate:
    """Maximise λ over quadratic V by bisection + SDP, then re-optimise P's conditioning.

    A subsystem with one state gets :func:`certify_scalar` (the same certificate in closed form, proof
    there) unless ``options.closed_form_1d`` is False.  Raises :class:`CertificateNotFound` when the best
    λ is ≤ 0.
    """
    if options.closed_form_1d and np.asarray(enc.Jx_lo).shape == (1, 1):
        return certify_scalar(name, enc, options=options, norm=norm)
    import cvxpy as cp  # imported here: the abstraction side must not pay cvxpy's start-up time

    t0 = time.perf_counter()
    if _vertex_count(enc.Jx_lo, enc.Jx_hi) > options.max_vertices:
        return _certify_norm_bounded(name, enc, options=options, norm=norm, t0=t0)
    verts = interval_vertices(enc.Jx_lo, enc.Jx_hi, options.max_vertices)
    n = verts.shape[1]
    I = np.eye(n)
    # bracket: P = I certifies λ = min_J −λ_max(sym J); no P beats min_J −max Re eig(J)
    lam_lo = min(-float(np.linalg.eigvalsh(0.5 * (J + J.T))[-1]) for J in verts)
    lam_hi = min(-float(np.max(np.linalg.eigvals(J).real)) for J in verts)
    P = cp.Variable((n, n), symmetric=True)
    lam = cp.Parameter()
    cons = [P >> I, P << options.max_condition * I]
    cons += [J.T @ P + P @ J + 2 * lam * P << 0 for J in verts]
    prob = cp.Problem(cp.Minimize(0), cons)
    best_P, lam_hi, solves = _bisect_lambda(prob, lam, P, lambda c: certified_lambda(c, verts), lam_lo, lam_hi,
                                            options)
    best_lam = certified_lambda(best_P, verts)
    if best_lam <= 0:
        raise CertificateNotFound(name, best_lam)
    # polish: for a few targets λ ≥ f·λ*, the best-conditioned P; keep the one with the largest
    # λ·α/γ — the leading term of the η bound (Cor. 1: γη ≲ τ·λαε for small τ), scale-free in P
    kappa = cp.Variable()
    target = cp.Parameter()
    pol = cp.Problem(cp.Minimize(kappa), [P >> I, P << kappa * I]
                     + [J.T @ P + P @ J + 2 * target * P << 0 for J in verts])
    best_merit = -np.inf
    for frac in options.lambda_fractions:
        target.value = frac * best_lam
        try:
            pol.solve(solver=options.solver)
        except cp.error.SolverError:
            continue
        solves += 1
        if P.value is None:
            continue
        cand = 0.5 * (P.value + P.value.T)
        if np.linalg.eigvalsh(cand)[0] <= 0:
            continue
        c = certificate_from_P(name, cand, enc, norm=norm, max_vertices=options.max_vertices)
        merit = c.lam * c.alpha_lo / c.gamma
        if c.lam > 0 and merit > best_merit:
            best_merit, polished = merit, cand
    if best_merit > -np.inf:
        best_P = polished
    stats = {"sdp_solves": solves, "seconds": time.perf_counter() - t0, "lambda_upper": lam_hi,
             "lambda_max": best_lam,
             "vertices": int(verts.shape[0]), "condition": float(np.linalg.cond(best_P)),
             "method": "bisection+SDP (clarabel)"}
    cert = certificate_from_P(name, best_P / np.linalg.eigvalsh(best_P)[0], enc, norm=norm,
                              max_vertices=options.max_vertices, stats=stats)
    if cert.lam <= 0:
        raise CertificateNotFound(name, cert.lam)
    return cert
