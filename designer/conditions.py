r"""The η condition of Cor. 1 (eq. (13)) for linear K∞ bounds, vectorized over the network.

The relation is ``R_i = {(q, q̂) : V_i(q, q̂) ≤ α_i ε_i}``.  Along one sampling period, with the
input mismatch ≤ ω_i and the coupling mismatch ``‖w(t) − ŵ‖ ≤ ‖ε̃_i‖ + (rate) t``, the comparison
lemma on ``V̇ ≤ −λV + σ_u ω + σ_d‖ε̃‖ + ψ t`` gives

    V(τ) ≤ e^{−λτ} αε + ∫₀^τ e^{−λ(τ−t)} (σ_u ω + σ_d‖ε̃‖ + ψ t) dt,

and the successor is kept in the relation after snapping to the η-grid iff that plus γη ≤ αε.

*Inter-sample term.*  The paper (proof of Thm. 2) bounds ``ψ t ≤ ψ τ`` under the integral
(``intersample='paper'``): ``(1−e^{−λτ})/λ · ψτ``.  Integrating the growth instead
(``intersample='integrated'``, the default) gives exactly

    ψ ∫₀^τ t e^{−λ(τ−t)} dt = ψ (τ/λ − (1 − e^{−λτ})/λ²),

about half as large for λτ ≪ 1 (both sound; the second is the exact integral of the same bound).
Hence

    γ_i η_i ≤ (1−e^{−λ_iτ})/λ_i · [λ_i α_i ε_i − σ_u,i ω_i − σ_d,i ‖ε̃_i‖] − ψ_i · I(λ_i, τ),
    η_i ≤ α_i ε_i / ᾱ_i,

with ``I = τ(1−e^{−λτ})/λ`` (paper) or ``τ/λ − (1−e^{−λτ})/λ²`` (integrated).  ``‖ε̃_i‖`` is the
∞-norm ``max_{j∈N(i)} ε_j`` in the ∞ convention and the Euclidean norm of (ε_j) in the paper's.

*Robust coupling (a sharper alternative, ``coupling='robust'``).*  The paper's abstraction takes,
for synthesis, the union of its posts over all ŵ anyway (ŵ is adversarial).  If instead each post
encloses the successors of the cell centre under *every* measurable w(·) with values in W' (the
neighbours' X'; for affine f the extra width is ``∫₀^τ|e^{As}E|ds · w_r`` instead of
``|Γ_w| w_r``, nearly equal for small τ), then let z be the abstract centre's successor under the
*real* w(·).  Both trajectories see the same disturbance, so ``Δw ≡ 0`` in the Lyapunov inequality:

    V(q', z) ≤ e^{−λτ} αε + (1 − e^{−λτ})/λ · σ_u ω,

and some stored x̂' within η of z gives V(q', x̂') ≤ V(q', z) + γη.  Hence the condition

    γ_i η_i ≤ (1−e^{−λ_iτ})/λ_i · [λ_i α_i ε_i − σ_u,i ω_i],   η_i ≤ α_i ε_i/ᾱ_i,

with no coupling term at all: every subsystem is tuned on its own, no small-gain condition is
needed, and Def. 3 holds for every ε̃ (the posts ignore ŵ).  The price is posts sized for W' rather
than for the neighbours' grid hull — the same boxes up to O(τ²).

*Finite input sets (modes, ``ControlSystem(..., inputs=...)``): ω = 0.*  ω bounds the mismatch
between the input applied to the plant and the abstract input of the transition.  The closed loop
refines the abstract controller by applying the chosen abstract input itself (u := û), and with a
finite input set û is one of the plant's own inputs, so the mismatch is 0 and the σ_u·ω term
vanishes: ``eta_bound(..., omega=0)`` on those rows is Cor. 1 for that system, in both directions of
the relation (every real input is an abstract one).  The constants σ_u, α, … come from certificates
computed over the points' box hull U' ⊇ the points, so they hold on the points.

*Why the assume–guarantee argument closes (no circularity).*  Each local guarantee assumes its
neighbours' states stay in their X'_j, i.e. ``w_i(t) ∈ W'_i``, and delivers ``x_i(t) ∈ B_i ⊆ X'_i``.
"At the first exit time nobody has left" needs one step more than continuity, because after that
time the assumption is gone.  Replace every coupling by its projection onto the box,
``w_i = Π_{W'_i}(x_j[c])``: Π is 1-Lipschitz, so the clipped closed loop (piecewise-constant inputs
chosen from the sampled states) has a unique global solution.  In it every ``w_i`` lies in W'_i at
all times, so every local guarantee holds on every sampling period, and ``x_j(t) ∈ B_j ⊆ X'_j`` for
all j and t; hence the projections are never active, and the clipped solution solves the original
closed loop.  f is locally Lipschitz in x, so by Grönwall's inequality the original solution is
unique and is this one: nobody ever leaves.  (The same argument covers the grid coupling of Cor. 1.)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

__all__ = ["EtaBound", "eta_bound", "intersample_factor", "neighbour_norm"]

Intersample = Literal["integrated", "paper"]


def intersample_factor(lam, tau, intersample: Intersample = "integrated"):
    r"""The factor I(λ, τ) multiplying ψ (see module docstring), vectorized.

    *Accuracy of the integrated form.*  With x = λτ, ``I = τ²·(x − 1 + e^{−x})/x²
    = τ²·Σ_{k≥0} (−x)^k/(k+2)!``, an alternating series with decreasing terms for 0 < x < 1.  For
    x < 10⁻³ it is cut after the x⁴ term, a *positive* one, so the partial sum is an upper bound
    (I is subtracted in Cor. 1, so over-estimating it is the safe side) with error
    ≤ τ² x⁵/5040 < 2·10⁻¹⁹ τ², i.e. below 4·10⁻¹⁹ relative to I ≈ τ²/2.  For x ≥ 10⁻³ the closed form
    ``(τ − g)/λ`` loses at most ≈ 2ε_mach/(x/2) ≤ 5·10⁻¹³ relative to cancellation.  Both are far
    below the 10⁻⁹ relative margin that :func:`designer.tune` keeps between η and its bound.
    """
    lam = np.asarray(lam, float)
    g = -np.expm1(-lam * tau) / lam  # (1 − e^{−λτ})/λ, accurate for small λτ
    if intersample == "paper":
        return g * tau
    if intersample == "integrated":
        # τ/λ − (1−e^{−λτ})/λ² = (τ − g)/λ; use a series when λτ is tiny to avoid cancellation
        x = lam * tau
        series = tau**2 * (0.5 - x / 6 + x**2 / 24 - x**3 / 120 + x**4 / 720)
        with np.errstate(divide="ignore", invalid="ignore"):
            closed = (tau - g) / lam
        return np.where(x < 1e-3, series, closed)
    raise ValueError(f"intersample must be 'integrated' or 'paper', got {intersample!r}")


def neighbour_norm(eps: np.ndarray, edges: np.ndarray, N: int, norm: str = "inf") -> np.ndarray:
    """‖ε̃_i‖ for every i: ``max_{j∈N(i)} ε_j`` (inf) or ``sqrt(Σ_j ε_j²)`` (paper); 0 without neighbours."""
    eps = np.broadcast_to(np.asarray(eps, float), (N,))
    out = np.zeros(N)
    if edges.size:
        i, j = edges[:, 0], edges[:, 1]
        if norm == "inf":
            np.maximum.at(out, i, eps[j])
        else:
            np.add.at(out, i, eps[j] ** 2)
            out = np.sqrt(out)
    return out


@dataclass(frozen=True, eq=False)
class EtaBound:
    """Upper bounds on η_i, with the terms of eq. (13) so the binding one is visible."""

    names: tuple[str, ...]
    eta: np.ndarray            # the bound: min(relation, surjectivity), ≤ 0 means infeasible
    eta_relation: np.ndarray
    eta_surjective: np.ndarray
    terms: dict                # name -> array: 'lam_alpha_eps', 'sigma_u_omega', 'sigma_d_eps', 'psi_tau'

    @property
    def feasible(self) -> np.ndarray:
        return self.eta > 0

    def binding_term(self, i: int) -> str:
        """The largest subtracted term of row i (what kills η when it is ≤ 0)."""
        sub = {k: self.terms[k][i] for k in ("sigma_u_omega", "sigma_d_eps", "psi_tau")}
        return max(sub, key=sub.get)

    def __repr__(self) -> str:
        rows = [f"{'system':>10} {'η bound':>10} {'λαε':>8} {'σ_uω':>8} {'σ_d‖ε̃‖':>8} {'ψ-term':>8}"]
        t = self.terms
        for k, n in enumerate(self.names):
            rows.append(f"{n:>10} {self.eta[k]:10.5f} {t['lam_alpha_eps'][k]:8.4f} {t['sigma_u_omega'][k]:8.4f} "
                        f"{t['sigma_d_eps'][k]:8.4f} {t['psi_tau'][k]:8.4f}")
        return "\n".join(rows)


def eta_bound(constants: dict, names, edges, *, tau: float, epsilon, omega,
              intersample: Intersample = "integrated", psi_key: str = "psi_cw", norm: str = "inf",
              coupling: str = "grid") -> EtaBound:
    """Cor. 1 upper bound on η_i for all subsystems at once.

    ``coupling='robust'``: the abstraction's post already covers every measurable coupling signal in
    W' (``AbstractionOptions(coupling='robust')``), so compare the real successor with the abstract
    flow under the *same* w(·): the σ_d‖ε̃‖ and ψ terms vanish (see the module docstring).

    ``constants``: arrays of shape ``(N,)`` keyed 'lam', 'alpha_lo', 'alpha_hi', 'gamma', 'sigma_u',
    'sigma_d' and ``psi_key`` (e.g. :meth:`designer.certify.Certification.arrays`, or hand-given);
    ``epsilon``, ``omega``: scalars or ``(N,)``; ``edges``: ``(E, 2)`` array of (i, j ∈ N(i)).
    The bracket terms are expressed per unit of ``(1−e^{−λτ})/λ`` so they compare directly.
    """
    names = tuple(names)
    N = len(names)
    if not tau > 0:
        raise ValueError(f"tau must be > 0, got {tau}")
    eps = np.broadcast_to(np.asarray(epsilon, float), (N,))
    om = np.broadcast_to(np.asarray(omega, float), (N,))
    if np.any(eps <= 0) or np.any(om < 0):
        raise ValueError("epsilon must be > 0 and omega >= 0 for every subsystem")
    c = {k: np.broadcast_to(np.asarray(constants[k], float), (N,)) for k in
         ("lam", "alpha_lo", "alpha_hi", "gamma", "sigma_u", "sigma_d", psi_key)}
    lam = c["lam"]
    g = -np.expm1(-lam * tau) / lam
    et = neighbour_norm(eps, np.asarray(edges).reshape(-1, 2), N, norm)
    if coupling not in ("grid", "robust"):
        raise ValueError(f"coupling must be 'grid' or 'robust', got {coupling!r}")
    live = 1.0 if coupling == "grid" else 0.0
    terms = {
        "lam_alpha_eps": lam * c["alpha_lo"] * eps,
        "sigma_u_omega": c["sigma_u"] * om,
        "sigma_d_eps": live * c["sigma_d"] * et,
        "psi_tau": live * c[psi_key] * intersample_factor(lam, tau, intersample) / g,
    }
    bracket = terms["lam_alpha_eps"] - terms["sigma_u_omega"] - terms["sigma_d_eps"] - terms["psi_tau"]
    eta_rel = g * bracket / c["gamma"]
    eta_sur = c["alpha_lo"] * eps / c["alpha_hi"]
    return EtaBound(names, np.minimum(eta_rel, eta_sur), eta_rel, eta_sur, terms)
