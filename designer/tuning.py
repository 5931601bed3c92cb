r"""Automatic choice of τ, ε_i, ω_i, η_i (Cor. 1 for all subsystems at once) — cvxpy.

For a fixed τ the conditions are: the η bound of Cor. 1 with ``‖ε̃_i‖∞ = max_{j∈N(i)} ε_j`` (an
epigraph variable per subsystem); surjectivity ``η ≤ αε/ᾱ``; the reach-avoid target surviving the
deflation, ``ε_i + η_i ≤ frac·inradius∞(R_i ∩ B_i ∩ X'_i)`` (the ε-deflated target keeps an ∞-ball
of radius η, so it contains a grid point); the user's input cap (``|U'|/2ω + 1 ≤ max_inputs``; a
subsystem with a finite input set has ω = 0 and K inputs instead, :func:`_input_count`); an
optional ε cap.  The objective is the predicted number of transitions summed over *distinct*
subsystems.  Per pair the post holds the grid points within η of a box of radius r (the coupling's
spread over τ: ``|Γ_w| w_r``, or ``∫₀^τ|e^{As}E|ds · w_r`` for the robust coupling), about
``∏_k (r_k/η_k + 2)`` points, so

    transitions ≈ Π_k |X'_k|/(2η) · Π_l |U'_l|/(2ω) · Π_k (r_k/η + 2),

a posynomial in 1/η and 1/ω.  Every constraint is a posynomial ≤ a monomial, so for fixed τ the
problem is a geometric program (convex in log variables; written in them as a vectorized cvxpy DCP
program, :class:`_FixedTauProgram`).  Subsystems with
the same structural key (model, X', U', W') share one variable set, with Cor. 1 imposed for every
member, so the program has as many blocks as there are distinct subsystems, whatever N.  τ is
scanned on a log grid and refined by golden-section search on the optimal value.

*τ's range from the dynamics* (``TuningOptions.tau_range=None``, the default).  A fixed interval
means nothing across models — a thermal model in minutes (λ ≈ 0.05/min) and a power converter
(λ ≈ 10⁴/s) differ by six decades — so the range is read off the certificates and the vector
field (:func:`time_scale`):

    T = min_i min( 1/λ_i ,  1/L_i ,  min_k |X'_i,k| / sup|f_i,k| ),

the shortest of the contraction times 1/λ, of the fastest linearized rates (``L = max ‖∂f/∂x‖∞``
over the certificate's Jacobian enclosure, so ``‖e^{Jt}‖∞ ≤ e^{Lt}``) and of the times the fastest
component needs to cross its box at full speed (``sup|f_i,k|`` over X'×U'×W' is the sound
``SubsystemCertificate.rates``), and the scanned range is ``[T/200, T/2]``:

* *upper end T/2* — within one period no component moves more than half its box.  The size
  objective cannot see the spec: for the robust coupling (and any system without coupling) it keeps
  falling with τ until τ ≈ 4/λ, because the η bound grows with (1 − e^{−λτ})/λ, while the closed
  loop gets coarser in time.  On the paper's cascade (λ = 1; ‖A‖∞ = 2 gives T = 0.5, the box
  crossing of Σ₂'s second axis 8.4 / 16.36 = 0.513 is next) the winning domain of Σ₂ is empty at
  τ = 0.5, 0.2 % of the safe set at τ = 0.3 and 2.7 % at T/2 = 0.25 (the pipeline's retry then
  lowers τ to 0.15); T/2 is the hand-set upper limit 0.25 the pipeline used before, now derived.
  The optimum sitting at T/2 is the cap doing its job, not a warning (``stats['tau_at_cap']``).
  The 1/L term matters for nonlinear models: their posts enclose the τ-flow by a Picard iteration
  ``δ ← τ·sup_{X'⊕δ}|f|``, which contracts by τL ≤ 1/2 at τ ≤ T/2, and their growth bounds grow
  like e^{Lτ}.
* *lower end T/200* — at τ = T/200 a step moves at most 1/200 of a box at full speed, and Cor. 1
  (γη ≤ τ·λαε for small τ) already needs ≥ γ/(ατλ) ≥ 200 cells per axis; smaller τ only grows the
  abstraction.  An interior optimum comes from the grid coupling's ψ·τ²/2 term against λαε·τ
  (τ* ≈ λαε/ψ); 2.3 decades below the cap leave room for it.  The cascade's scan thus runs over
  [0.0025, 0.25].

Scaling f by c (the same model in other time units) scales λ, the rates, σ_u, σ_d by c and ψ by c²;
Cor. 1 at τ/c is then the program at τ, so T, the range and the tuned τ scale by exactly 1/c
(``tests/designer/test_time_scale.py``).

*Edges.*  When the optimum lies on an edge of a given range (or on the lower end of the derived
one), a smaller or larger τ outside the scan may give a smaller abstraction: ``stats['tau_edge']``
and ``Design.status`` say so and :class:`TauEdgeWarning` is raised once per :func:`tune` call.
``TuningOptions.tau_cap`` lowers the upper end on top of either range (the pipeline's retry uses it);
an optimum at the cap is deliberate and not warned about.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field, replace

import numpy as np

from .certify import Certification
from .conditions import eta_bound, intersample_factor
from .errors import UserError, format_bytes
from .linear import flow_operators, robust_input_gain

__all__ = ["TuningOptions", "Design", "DesignInfeasible", "DesignTooLarge", "ConventionError", "TauEdgeWarning",
           "require_grid_convention", "time_scale", "scanned_tau_range", "tune"]

#: the derived τ range is ``[TAU_LOWER · T, TAU_UPPER · T]`` with T from :func:`time_scale` (module docstring)
TAU_LOWER = 1 / 200
TAU_UPPER = 1 / 2


class DesignInfeasible(UserError, ValueError):
    """No τ, ε, ω, η satisfy the conditions; the message names the subsystem and the killing term.

    ``culprits``: the subsystems whose bisimulation conditions (Cor. 1) have no room at the most
    favourable corner — those the growth-bound relation, which has no such condition, would free
    (``CertifyOptions.relation='auto'`` moves them there: :func:`abstraction.pipeline.design_network`)."""

    def __init__(self, message: str, culprits: tuple[str, ...] = ()):
        super().__init__(message)
        self.culprits = tuple(culprits)


class DesignTooLarge(DesignInfeasible):
    """The tuned abstraction of subsystem ``name`` would not fit the memory budget."""

    def __init__(self, name: str, message: str):
        self.name = name
        super().__init__(message)


class TauEdgeWarning(UserWarning):
    """The tuned τ sits on an edge of the scanned range: τ outside it may give a smaller abstraction."""


class ConventionError(UserError, ValueError):
    """Certificates in a norm convention the ∞-norm grid cannot use (``CertifyOptions(norm='paper')``)."""


def require_grid_convention(cert: Certification, *, stage: str) -> None:
    """Refuse certificates made with ``norm='paper'`` before anything is tuned or built from them.

    The grid cells are ∞-balls, so Cor. 1 needs α, ᾱ, γ, σ_u against the ∞-norm.  The paper's Euclidean
    constants are smaller by up to √n (e.g. γ = ‖P^{1/2}‖₂ instead of max_v ‖P^{1/2} v‖ over v ∈ {±1}ⁿ):
    the snapping step γη, the surjectivity bound αε/ᾱ and σ_u·ω all come out too small, and the
    resulting design breaks the relation (``tests/designer/test_tuning.py`` keeps a counterexample).
    Converting would mean recertifying, so refuse and say how.
    """
    bad = [s.name for s in cert.subsystems if s.certificate is not None and s.certificate.norm != "inf"]
    if bad:
        more = f" (and {len(bad) - 3} more)" if len(bad) > 3 else ""
        raise ConventionError(
            f"{stage}: the certificates of {', '.join(map(repr, bad[:3]))}{more} use norm='paper' (Table I's "
            "Euclidean convention, for reproducing the paper only); against the ∞-norm grid their α, γ, σ_u lack "
            "a factor up to √n and the design would break the relation — certify with CertifyOptions(norm='inf') "
            "(the default)")


@dataclass(frozen=True)
class TuningOptions:
    """Options of :func:`tune`.

    ``tau_range``: scanned interval (log grid of ``tau_points``, then ``golden_steps`` refinements),
    in the model's time unit; ``None`` (default): ``[T/200, T/2]`` with T the time scale of the
    dynamics (:func:`time_scale`, module docstring); ``(τ, τ)`` fixes τ;
    ``tau_cap``: an upper limit on τ on top of either range (the pipeline's retry lowers it; an
    optimum at the cap is not warned about);
    ``max_inputs``: cap on input grid points per input axis; ``target_fraction``: ε + η may use this
    fraction of the target's ∞-inradius; ``epsilon_max``: optional absolute cap on every ε (e.g. to
    keep narrow passages open); ``intersample`` / ``psi``: which η-bound variant (both sound);
    ``coupling``: ``'grid'`` (the
    paper's Cor. 1), ``'robust'`` (posts for every coupling signal in W', no coupling term) or
    ``'auto'`` (both, keep the smaller);
    ``memory_budget``: bytes the largest abstraction may take (predicted; refuse beyond);
    ``safety_fraction``: for a pure ``Safety(B)`` spec, ε + η may use this fraction of B's
    ∞-inradius (the certified set is B deflated by ε: keep it small);
    ``growth_pairs`` / ``growth_inputs``: the size target in (state, input) pairs and the input points
    per axis of a growth-bound subsystem (no Cor. 1 condition sets its η and ω; :func:`_growth_grid`);
    ``growth_cells_per_axis``: no axis of such a subsystem gets more cells than this from the size
    target alone (the pair count spread over one or two axes made a 1-D lag 190,651 cells); the spec's
    room still refines η below it.
    """

    tau_range: tuple[float, float] | None = None
    tau_cap: float | None = None
    tau_points: int = 17
    golden_steps: int = 8
    max_inputs: int = 101
    target_fraction: float = 0.5
    epsilon_max: float | None = None
    eta_max: float | None = None
    intersample: str = "integrated"
    psi: str = "psi_cw"
    coupling: str = "auto"
    memory_budget: int = 12 << 30
    solver: str = "CLARABEL"
    safety_fraction: float = 0.1
    growth_pairs: int = 1 << 21
    growth_inputs: int = 11
    growth_cells_per_axis: int = 1024

    def __post_init__(self) -> None:
        if self.tau_range is not None:
            try:
                lo, hi = (float(v) for v in self.tau_range)
            except (TypeError, ValueError):
                raise ValueError(f"TuningOptions.tau_range must be None or a pair (lo, hi), got {self.tau_range!r}") \
                    from None
            if not 0 < lo <= hi < math.inf:
                raise ValueError(f"TuningOptions.tau_range must satisfy 0 < lo <= hi < inf, got {self.tau_range}")
            object.__setattr__(self, "tau_range", (lo, hi))
        if self.tau_cap is not None and not 0 < self.tau_cap < math.inf:
            raise ValueError(f"TuningOptions.tau_cap must be None or a positive number, got {self.tau_cap!r}")
        if self.tau_points < 1 or self.golden_steps < 0:
            raise ValueError("TuningOptions.tau_points must be >= 1 and golden_steps >= 0")
        if self.max_inputs < 2:
            raise ValueError(f"TuningOptions.max_inputs must be >= 2, got {self.max_inputs}")
        if not 0 < self.target_fraction <= 1:
            raise ValueError(f"TuningOptions.target_fraction must be in (0, 1], got {self.target_fraction}")
        if self.coupling not in ("auto", "grid", "robust"):
            raise ValueError(f"TuningOptions.coupling must be 'auto', 'grid' or 'robust', got {self.coupling!r}")
        if self.intersample not in ("integrated", "paper") or self.psi not in ("psi", "psi_cw"):
            raise ValueError("TuningOptions.intersample must be 'integrated'|'paper' and psi 'psi'|'psi_cw'")
        if not 0 < self.safety_fraction <= 1:
            raise ValueError(f"TuningOptions.safety_fraction must be in (0, 1], got {self.safety_fraction}")
        if self.growth_pairs < 1:
            raise ValueError(f"TuningOptions.growth_pairs must be >= 1 (pairs of a growth-bound abstraction), got "
                             f"{self.growth_pairs}")
        if self.growth_inputs < 2:
            raise ValueError(f"TuningOptions.growth_inputs must be >= 2 (input points per axis of a growth-bound "
                             f"subsystem), got {self.growth_inputs}")
        if self.growth_cells_per_axis < 2:
            raise ValueError(f"TuningOptions.growth_cells_per_axis must be >= 2 (cells per axis of a growth-bound "
                             f"subsystem), got {self.growth_cells_per_axis}")


@dataclass(frozen=True, eq=False)
class Design:
    """A complete, checked parameter set: τ and per-subsystem ε, ω, η (arrays of shape ``(N,)``).

    ``eta_bound``: the Cor. 1 bound at the chosen (τ, ε, ω) — every ``eta ≤ eta_bound``;
    ``binding``: per distinct subsystem, the active constraint; ``sizes``: predicted states, inputs,
    pairs, transitions and bytes per distinct subsystem; ``scan``: (τ, objective) pairs tried.
    ``stats`` holds, besides timings, ``tau_range`` (the range scanned), ``tau_range_source``
    (``'derived'`` or ``'given'``), ``tau_cap`` (the option's value), ``time_scale`` (T and what set
    it), ``tau_edge`` (a warning text when τ sits on an edge worth widening, else None) and
    ``tau_at_cap`` (None, ``'time scale'`` or ``'tau_cap'``).  τ is in the network's ``time_unit``.
    """

    names: tuple[str, ...]
    tau: float
    epsilon: np.ndarray
    omega: np.ndarray
    eta: np.ndarray
    eta_bound: np.ndarray
    groups: np.ndarray
    certification: Certification
    binding: dict
    sizes: dict
    scan: list
    coupling: str = "grid"
    stats: dict = field(default_factory=dict)

    @property
    def time_unit(self) -> str:
        """The network's time unit (τ and every time are in it)."""
        return getattr(self.certification.network, "time_unit", "s")

    @property
    def relations(self) -> tuple[str, ...]:
        """Per subsystem ``'bisimulation'`` or ``'growth'`` (from the certification, :mod:`designer.certify`)."""
        return self.certification.relations

    def relation(self, name: str) -> str:
        return self.certification[name].relation

    @property
    def status(self) -> str:
        rows = [self.sizes[self.names[i]] for i in self.distinct_rows()]
        tot = sum(v["pairs"] for v in rows)
        cap = self.stats.get("tau_at_cap")
        at = {"time scale": " (the time-scale cap T/2)", "tau_cap": " (at tau_cap)"}.get(cap, "")
        edge = self.stats.get("tau_edge")
        rel = self.relations
        ng = sum(r == "growth" for r in rel)
        mix = (f", relations: {len(rel) - ng} bisimulation, {ng} growth-bound" if ng else "")
        forced = " (forced: growth-bound subsystems)" if ng and self.coupling == "robust" else ""
        return (f"design ({self.coupling} coupling{forced}): τ = {self.tau:.4g} {self.time_unit}{at}, {len(rows)} "
                f"distinct abstractions, {tot:.3g} (state, input) "
                f"pairs in all, largest {format_bytes(max(v['bytes'] for v in rows))} predicted{mix}"
                + (f"; warning: {edge}" if edge else ""))

    def distinct_rows(self) -> list[int]:
        seen: dict[int, int] = {}
        for i, g in enumerate(self.groups):
            seen.setdefault(int(g), i)
        return list(seen.values())

    def to_dict(self) -> dict:
        rows = self.distinct_rows()
        return {"tau": self.tau, "time_unit": self.time_unit, "coupling": self.coupling, "status": self.status,
                "subsystems": {self.names[i]: {"epsilon": float(self.epsilon[i]), "omega": float(self.omega[i]),
                                               "eta": float(self.eta[i]), "eta_bound": float(self.eta_bound[i]),
                                               "binding": self.binding[self.names[i]],
                                               "relation": self.relations[i],
                                               "relation_reason": self.certification.subsystems[i].reason,
                                               **self.sizes[self.names[i]]}
                               for i in rows},
                "smallgain": self.certification.smallgain.to_dict(), "scan": self.scan, "stats": self.stats}

    def table(self) -> str:
        hdr = (f"{'subsystem':>10} {'relation':>12} {'ε':>8} {'ω':>8} {'η':>9} {'η bound':>9} {'states':>9} "
               f"{'inputs':>7} {'pairs':>10} {'transitions':>12}  binding")
        out = [hdr, "-" * len(hdr)]
        rel = self.relations
        for i in self.distinct_rows():
            n = self.names[i]
            z = self.sizes[n]
            g = rel[i] == "growth"   # no ε (the relation is the cell) and no Cor. 1 bound
            eps = f"{'—':>8}" if g else f"{self.epsilon[i]:8.4f}"
            eb = f"{'—':>9}" if g else f"{self.eta_bound[i]:9.5f}"
            out.append(f"{n:>10} {rel[i]:>12} {eps} {self.omega[i]:8.4f} {self.eta[i]:9.5f} "
                       f"{eb} {z['states']:9d} {z['inputs']:7d} {z['pairs']:10.3g} "
                       f"{z['transitions']:12.3g}  {self.binding[n]}")
        return "\n".join(out)

    def __repr__(self) -> str:
        return f"Design(τ={self.tau:.4g} {self.time_unit})\n{self.table()}\n{self.status}"


# ---------------------------------------------------------------------------------------------------
def time_scale(cert: Certification) -> dict:
    """The time scale of the dynamics, ``T = min_i min(1/λ_i, 1/L_i, min_k |X'_i,k| / sup|f_i,k|)``.

    λ_i is the certificate's contraction rate, ``L_i = max ‖∂f_i/∂x‖∞`` over the certificate's sound
    Jacobian enclosure, and ``sup|f_i,k|`` the sound per-component rate over X'×U'×W'
    (``SubsystemCertificate.rates``); components that do not move (rate 0) or have a degenerate box
    are skipped.  Returns ``{"T", "subsystem", "by"}`` (``by`` names the term: ``"1/λ"``,
    ``"1/‖∂f/∂x‖∞"`` or ``"|X'_k|/sup|f_k|, k = …"``).  In the network's time unit.
    """
    net = cert.network
    best = (math.inf, "", "")
    seen: set = set()
    for s in cert.subsystems:
        if s.key in seen:
            continue
        seen.add(s.key)
        lam = float(s.certificate.lam) if s.certificate is not None else math.nan   # growth: no λ
        cands = [(1 / lam, "1/λ")] if 0 < lam < math.inf else []
        enc = s.enclosure
        L = float(np.max(np.sum(np.maximum(np.abs(enc.Jx_lo), np.abs(enc.Jx_hi)), axis=1), initial=0.0))
        if 0 < L < math.inf:
            cands.append((1 / L, "1/‖∂f/∂x‖∞"))
        width = 2 * net[s.name].X.radius
        for k, b in enumerate(s.rates):
            r = float(b.upper)
            if 0 < r < math.inf and width[k] > 0:
                cands.append((float(width[k]) / r, f"|X'_k|/sup|f_k|, k = {k}"))
        for t, by in cands:
            if t < best[0]:
                best = (t, s.name, by)
    if not 0 < best[0] < math.inf:
        raise DesignInfeasible("no time scale: every subsystem has λ ≤ 0 and no moving component — give "
                               "TuningOptions.tau_range explicitly")
    return {"T": best[0], "subsystem": best[1], "by": best[2]}


def scanned_tau_range(cert: Certification,
                      options: "TuningOptions | None" = None) -> tuple[tuple[float, float], str]:
    """The τ interval :func:`tune` scans, and ``'derived'`` or ``'given'``.

    ``options.tau_range`` if given, else ``[T/200, T/2]`` (:func:`time_scale`); then ``tau_cap``
    lowers the upper end (and the lower one, if the cap lies below it).
    """
    options = options if options is not None else TuningOptions()
    if options.tau_range is None:
        T = time_scale(cert)["T"]
        lo, hi, src = TAU_LOWER * T, TAU_UPPER * T, "derived"
    else:
        (lo, hi), src = options.tau_range, "given"
    if options.tau_cap is not None:
        lo, hi = min(lo, options.tau_cap), min(hi, options.tau_cap)
    return (float(lo), float(hi)), src


def _edge(tau: float, rng: tuple[float, float], src: str, options: "TuningOptions", unit: str):
    """``(warning text or None, cap label or None)`` for the tuned τ against the scanned range."""
    lo, hi = rng
    shown = f"[{lo:.4g}, {hi:.4g}] {unit}"
    what = "derived" if src == "derived" else "scanned"
    if not hi > lo * (1 + 1e-9):
        return None, None  # τ fixed by the user
    if tau <= lo * (1 + 1e-9):
        return (f"τ = {tau:.4g} {unit} is the lower end of the {what} range {shown}: a smaller τ may give a "
                f"smaller abstraction — widen TuningOptions.tau_range (--tau lo:hi, e.g. {lo / 10:.3g}:{hi:.3g})"), None
    if tau >= hi * (1 - 1e-9):
        if options.tau_cap is not None and hi >= options.tau_cap * (1 - 1e-12):
            return None, "tau_cap"
        if src == "derived":
            return None, "time scale"
        return (f"τ = {tau:.4g} {unit} is the upper end of the scanned range {shown}: a larger τ may give a "
                f"smaller abstraction — widen TuningOptions.tau_range (--tau lo:hi, e.g. {lo:.3g}:{hi * 4:.3g}) or "
                "leave it None (no --tau) to derive it from the dynamics; to cap τ on purpose, set "
                "TuningOptions.tau_cap instead"), None
    return None, None


def _groups(cert: Certification) -> np.ndarray:
    """Subsystems with the same structural key (model, X', U', W') *and the same spec* share one
    parameter block, one abstraction and one controller.

    Each block must satisfy Cor. 1 for *every* member, with ε̃ taken over all members' neighbour
    blocks.  The spec is part of the key because the controller is synthesized for it: two identical
    rooms with different targets need two controllers (the certificate, which depends only on the
    model, is still computed once).
    """
    from .model import _fingerprints

    net = cert.network
    uniq: dict = {}
    fps = _fingerprints([net.specs.get(n) for n in net.names])  # once per distinct spec object
    return np.array([uniq.setdefault((s.key, fp), len(uniq)) for s, fp in zip(cert.subsystems, fps)])


def _spread(cert: Certification, i: int, tau: float, coupling: str) -> np.ndarray:
    """Half-width of the successor box over the coupling range: affine f ``|Γ_w| w_r`` (grid coupling)
    or ``∫₀^τ|e^{As}E|ds · w_r`` (robust coupling); nonlinear f the first-order part of the Euler
    enclosure's radius, ``(∫₀^τ e^{Ms}ds) G w_r`` with M the Metzler bound of ∂f/∂x and G ≥ |∂f/∂w| on
    X'×U'×W' (the certificate's Jacobian enclosure) — an estimate for sizing the grids, not a bound:
    without it the tuner would believe nonlinear posts are points and pick η far below the spread
    (a user's two pendulums got 6·10⁷ pairs with ≈ 200 transitions each)."""
    net = cert.network
    s = net.systems[i]
    if not s.p:
        return np.zeros(s.n)
    if not s.is_affine:
        enc = cert.subsystems[i].enclosure
        Mz = np.maximum(np.abs(enc.Jx_lo), np.abs(enc.Jx_hi))
        np.fill_diagonal(Mz, np.diag(enc.Jx_hi))        # Metzler: the diagonal keeps its sign
        G = np.maximum(np.abs(enc.Jw_lo), np.abs(enc.Jw_hi))
        _, IG = flow_operators(Mz, G, tau)
        return IG @ net.W(s.name).radius
    A, _, E, _ = s.affine_matrices
    if coupling == "robust":
        return robust_input_gain(A, E, tau) @ net.W(s.name).radius
    _, Gw = flow_operators(A, E, tau)
    return np.abs(Gw) @ net.W(s.name).radius


def _target_room(net, name, options: "TuningOptions | None" = None) -> float:
    """The room the constraint ``ε + η ≤ target_fraction · room`` sees: the ∞-inradius of what the
    spec must keep after the ε-deflation (target ∩ safe ∩ X' for reach-type specs, every region an
    LTL/recurrence spec visits).  A pure safety spec has no target: its certified set is B deflated by
    ε, so a large ε is a loss, not a saving — its room is scaled so that ε + η ≤ ``safety_fraction`` ·
    (B's inradius) instead (``ReachAvoid(B, B)`` lets them take ``target_fraction`` of it)."""
    from .spec import Safety

    spec = net.specs.get(name)
    if spec is None:
        return math.inf
    X = net[name].X
    room = float(spec.room(X.lower, X.upper))
    if isinstance(spec, Safety) and options is not None:
        room *= options.safety_fraction / options.target_fraction
    return room


def _spreads(cert: Certification, rows, tau: float, coupling: str) -> list[np.ndarray]:
    """:func:`_spread` for many rows at once (the same formulas, batched): rows of one kind (robust or grid
    affine, nonlinear) and one size (n, p) share one stacked ``scipy.linalg.expm`` call and the 64-piece sum
    of :func:`designer.linear.robust_input_gain` is one batched product per piece — per τ the tuner needs
    every distinct subsystem's spread, and 10³ distinct rooms made the per-row expm calls most of its time."""
    from scipy.linalg import expm

    from .linear import metzler

    net = cert.network
    out: list = [None] * len(rows)
    batches: dict = {}
    for k, i in enumerate(rows):
        s = net.systems[i]
        if not s.p:
            out[k] = np.zeros(s.n)
            continue
        kind = "nonlinear" if not s.is_affine else ("robust" if coupling == "robust" else "grid")
        batches.setdefault((kind, s.n, s.p), []).append(k)
    for (kind, n, _p), ks in batches.items():
        idx = [rows[k] for k in ks]
        wr = np.stack([net.W(net.names[i]).radius for i in idx])           # (b, p)
        if kind == "nonlinear":
            encs = [cert.subsystems[i].enclosure for i in idx]
            Mz = np.stack([np.maximum(np.abs(e.Jx_lo), np.abs(e.Jx_hi)) for e in encs])
            d = np.arange(n)
            Mz[:, d, d] = np.stack([np.diag(e.Jx_hi) for e in encs])      # Metzler: the diagonal keeps its sign
            G = np.stack([np.maximum(np.abs(e.Jw_lo), np.abs(e.Jw_hi)) for e in encs])
            r = np.einsum("bij,bj->bi", _batched_flow(Mz, G, tau)[1], wr)
        else:
            mats = [net.systems[i].affine_matrices for i in idx]
            A = np.stack([m[0] for m in mats])
            E = np.stack([m[2] for m in mats])
            if kind == "grid":
                r = np.einsum("bij,bj->bi", np.abs(_batched_flow(A, E, tau)[1]), wr)
            else:  # robust_input_gain, batched (same pieces, same order of operations)
                pieces = 64
                h = tau / pieces
                M = np.stack([metzler(a) for a in A])
                _, IM = _batched_flow(M, np.broadcast_to(np.eye(n), A.shape), h)
                step = expm(A * h)
                P = np.broadcast_to(np.eye(n), A.shape).copy()
                acc = np.zeros_like(A)
                for _ in range(pieces):
                    acc += np.abs(P)
                    P = P @ step
                gain = acc @ IM @ np.abs(E)
                r = np.einsum("bij,bj->bi", gain, wr)
        for k, v in zip(ks, r):
            out[k] = v
    return out


def _batched_flow(A: np.ndarray, B: np.ndarray, tau: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`designer.linear.flow_operators` on stacks ``A (b, n, n)``, ``B (b, n, q)``: one stacked expm."""
    from scipy.linalg import expm

    b, n, q = A.shape[0], A.shape[1], B.shape[2]
    M = np.zeros((b, n + q, n + q))
    M[:, :n, :n] = A
    M[:, :n, n:] = B
    F = expm(M * tau)
    return F[:, :n, :n], F[:, :n, n:]


class _FixedTauProgram:
    """The geometric program of one coupling mode with τ as *parameters* (DPP): compiled once, then
    re-solved per τ — the τ scan costs one canonicalization instead of one per point.

    Everything τ-dependent enters as a positive parameter: g = (1−e^{−λτ})/λ, the inter-sample
    factor ψ·I(λ, τ), and the coefficients of the predicted-size posynomial (the spread r(τ) of the
    posts).  Which monomials are present depends only on which r_k are positive, so the program is
    rebuilt only when that pattern changes.

    The program is *vectorized* over the groups (issue 11: 10³ distinct subsystems): groups with the
    same terms in Cor. 1 (finite inputs or not, a ψ term, a coupling term) share one vector constraint,
    groups with the same monomial exponents one vector parameter of coefficients; per group it is the
    same program as one scalar constraint per group (cvxpy's canonicalization and the per-τ parameter
    update were O(G) Python objects, 0.45 s per τ at G = 100).
    """

    def __init__(self, cert, groups, opts, rows, room, arrays, coupling, pattern):
        import cvxpy as cp

        net = cert.network
        G = int(groups.max()) + 1
        self.G, self.rows, self.opts, self.room, self.arrays, self.coupling = G, rows, opts, room, arrays, coupling
        self.cert = cert
        self.pattern = pattern
        # the GP in log variables (y = log ε, log ω, log η, log t), written as cvxpy DCP: a monomial is an
        # affine function of y, "posynomial ≤ monomial" is log_sum_exp(rows) ≤ 0 — exactly the program
        # cvxpy's DGP mode would produce, but built from vector atoms: DGP's canonicalization of an
        # *elementwise* posynomial sum makes one indexed log_sum_exp per element, O(G²) memory
        # (21 GB and killed at G = 300 distinct rooms)
        self.y_eps = ye = cp.Variable(G)
        self.y_om = yo = cp.Variable(G)
        self.y_eta = yh = cp.Variable(G)
        yt = cp.Variable(G)
        self.cons = cons = []
        nb = np.unique(groups[net.edges()], axis=0) if len(net.edges()) else np.zeros((0, 2), np.int64)
        if coupling == "grid" and nb.shape[0]:
            cons.append(yt[nb[:, 0]] >= ye[nb[:, 1]])
        has_nb = np.zeros(G, bool)
        has_nb[nb[:, 0]] = True
        c = {k: np.array([float(arrays[k][i]) for i in rows])
             for k in ("alpha_lo", "alpha_hi", "gamma", "sigma_u", "sigma_d", opts.psi)}
        lam = np.asarray(arrays["lam"][rows], float)
        finite = np.array([_is_finite(net.systems[i]) for i in rows], bool)
        room_a = np.asarray(room, float)
        # Cor. 1 rearranged with positive coefficients, divided by its right side λα_lo·g·ε:
        #   γη/(λα g ε) + σ_u ω/(λα ε) + ψI/(λα g ε) + σ_d t/(λα ε) ≤ 1
        # (a finite input set has ω = 0: no σ_u·ω term, :func:`_input_count`; its ω is pinned to 1 and
        # reported as 0).  One vector constraint per term pattern (a zero coefficient has no logarithm);
        # log g and log ψI are the τ-dependent parameters.
        use_psi = (coupling == "grid") & (c[opts.psi] > 0)
        use_sd = (coupling == "grid") & (c["sigma_d"] > 0) & has_nb
        key = np.stack([finite, use_psi, use_sd], 1)
        self.lg_parts, self.lpsi_parts, self.rel = [], [], []
        with np.errstate(divide="ignore"):
            lrhs = np.log(lam * c["alpha_lo"])
            lgam, lsu, lsd = np.log(c["gamma"]), np.log(c["sigma_u"]), np.log(c["sigma_d"])
        for pat in sorted({tuple(r) for r in key.tolist()}):
            idx = np.flatnonzero(np.all(key == np.array(pat), axis=1))
            fin, ps, sd = pat
            lg = cp.Parameter(idx.size)
            self.lg_parts.append((idx, lg))
            base = -lrhs[idx] - ye[idx]                      # log of 1/(λα ε)
            cols = [lgam[idx] + yh[idx] - lg + base]
            if not fin:
                cols.append(lsu[idx] + yo[idx] + base)
            if ps:
                lpsi = cp.Parameter(idx.size)
                self.lpsi_parts.append((idx, lpsi))
                cols.append(lpsi - lg + base)
            if sd:
                cols.append(lsd[idx] + yt[idx] + base)
            lhs = cols[0] if len(cols) == 1 else cp.log_sum_exp(cp.vstack(cols), axis=0)
            rel = lhs <= 0
            self.rel.append((idx, rel))
            cons.append(rel)
        # the solver meets a constraint to its tolerance (≈ 1e-8 in the logarithm): the caps that the design
        # reports as met (surjectivity, the target room, ε/η caps) get a 1e-7 relative margin so that they hold
        # exactly at the returned point (Cor. 1's η is re-checked and clipped by eta_bound after the search)
        tight = math.log1p(-1e-7)
        self.sur = np.log(c["alpha_hi"]) + yh <= np.log(c["alpha_lo"]) + ye + tight
        cons.append(self.sur)
        fin_room = np.flatnonzero(np.isfinite(room_a))
        if fin_room.size:
            cons.append(cp.log_sum_exp(cp.vstack([ye[fin_room], yh[fin_room]]), axis=0)
                        <= np.log(opts.target_fraction * room_a[fin_room]) + tight)
        fi, nf = np.flatnonzero(finite), np.flatnonzero(~finite)
        if fi.size:
            cons += [yo[fi] >= 0.0, yo[fi] <= 0.0]
        if nf.size:
            wmax = np.array([float((2 * net.systems[rows[k]].U.radius).max()) for k in nf])
            cons.append(np.log(wmax / (2 * (opts.max_inputs - 1))) <= yo[nf])
        if opts.epsilon_max is not None:
            cons.append(ye <= math.log(opts.epsilon_max) + tight)
        if opts.eta_max is not None:
            cons.append(yh <= math.log(opts.eta_max) + tight)
        # predicted transitions: Π (|X'_k|/2η) Π (|U'_l|/2ω) Π (r_k/η + 2) expanded into monomials
        # (a finite input set: K instead of Π |U'_l|/2ω, in the coefficient, see poly); minimised as the
        # log of the sum (the same minimiser), the log-coefficients one parameter vector
        gis, js, expo = [], [], []
        for gi, i in enumerate(rows):
            s = net.systems[i]
            n, m = s.n, (0 if finite[gi] else s.m)
            for j in range(len(pattern[gi])):
                if pattern[gi][j]:
                    gis.append(gi)
                    js.append(j)
                    expo.append((n + j, m))
        self.gis, self.js = np.array(gis, np.int64), np.array(js, np.int64)
        a_, m_ = (np.array([e[k] for e in expo], float) for k in (0, 1))
        self.lcoef = cp.Parameter(len(gis))
        terms = self.lcoef - cp.multiply(a_, yh[self.gis]) - cp.multiply(m_, yo[self.gis])
        self.lam, self.psi = lam, c[opts.psi]
        self.prob = cp.Problem(cp.Minimize(cp.log_sum_exp(terms)), cons)

    @property
    def eps(self):
        return np.exp(self.y_eps.value)

    @property
    def om(self):
        return np.exp(self.y_om.value)

    @property
    def eta(self):
        return np.exp(self.y_eta.value)

    @staticmethod
    def poly(cert, rows, tau, coupling):
        """Per group, the coefficients of η^{-j} in coef·Π_k (2 + r_k(τ) η^{-1})."""
        out = []
        for i, r in zip(rows, _spreads(cert, rows, tau, coupling)):
            s = cert.network.systems[i]
            poly = np.array([1.0])
            for rk in r:
                poly = np.convolve(poly, [2.0, rk])
            inputs = s.inputs.shape[0] if _is_finite(s) else np.prod(s.U.radius)  # × ω^{-m} in the program
            out.append(float(np.prod(s.X.radius) * inputs) * poly)
        return out

    def solve(self, tau: float, polys):
        import warnings

        import cvxpy as cp

        lam = self.lam
        lg = np.log(-np.expm1(-lam * tau) / lam)
        for idx, par in self.lg_parts:
            par.value = lg[idx]
        lpsi = np.log(np.maximum(self.psi * intersample_factor(lam, tau, self.opts.intersample), 1e-300))
        for idx, par in self.lpsi_parts:
            par.value = lpsi[idx]
        self.lcoef.value = np.log([polys[gi][j] for gi, j in zip(self.gis.tolist(), self.js.tolist())])
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)  # "may be inaccurate": checked below instead
                self.prob.solve(solver=self.opts.solver)
        except cp.error.SolverError:
            return None
        if self.prob.status not in ("optimal", "optimal_inaccurate") or self.y_eps.value is None:
            return None
        if self.prob.status == "optimal_inaccurate" and not _constraints_hold(self.cons):
            # an infeasible program can come back "optimal_inaccurate" with garbage (η ≈ 1e-11): treat
            # it as infeasible so that the diagnosis names the killing term, not a 10¹⁵ GiB abstraction
            return None
        eps, om, eta = self.eps, self.om, self.eta
        slack_rel = np.zeros(self.G)
        for idx, rel in self.rel:
            slack_rel[idx] = np.asarray(rel.dual_value if rel.dual_value is not None else 0.0, float)
        slack_sur = np.asarray(self.sur.dual_value if self.sur.dual_value is not None else np.zeros(self.G), float)
        binding, room, opts = {}, self.room, self.opts
        for gi in range(self.G):
            binding[gi] = "η condition (Cor. 1)" if slack_rel[gi] >= slack_sur[gi] else "surjectivity η ≤ αε/ᾱ"
            if opts.target_fraction * room[gi] - eps[gi] - eta[gi] < 1e-6 * max(room[gi], 1):
                binding[gi] += " + target room"
        return float(np.exp(self.prob.value)), eps, om, eta, binding


def _solve_fixed_tau(cert, groups, tau, opts, rows, room, arrays, coupling, programs: dict | None = None):
    """Optimal (objective, ε, ω, η, binding) at this τ, or None if infeasible; ``programs`` caches the
    compiled :class:`_FixedTauProgram` per monomial pattern across calls."""
    polys = _FixedTauProgram.poly(cert, rows, tau, coupling)
    pattern = tuple(tuple(bool(v > 0) for v in p) for p in polys)
    programs = {} if programs is None else programs
    prog = programs.get(pattern)
    if prog is None:
        prog = programs[pattern] = _FixedTauProgram(cert, groups, opts, rows, room, arrays, coupling, pattern)
    return prog.solve(tau, polys)


def _constraints_hold(cons, rel: float = 1e-6) -> bool:
    """Every constraint ``lhs ≤ rhs`` (or ``≥``) of the log-space program holds at the returned point to
    ``rel`` in the logarithm (a relative tolerance on the GP's own constraint)."""
    for c in cons:
        lhs, rhs = c.args
        a, b = np.asarray(lhs.value, float), np.asarray(rhs.value, float)
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b)) and np.all(a <= b + rel)):
            return False
    return True


def _diagnose(cert, groups, rows, opts, room, arrays, coupling) -> tuple[str, str]:
    """Which subsystem and term makes Cor. 1 infeasible at the most favourable corner: the message and
    the subsystem's name.

    The corner: the smallest τ of the range, every ε at its cap, every ω at the input cap's minimum;
    the terms are :func:`designer.conditions.eta_bound`'s own.
    """
    net = cert.network
    tau = opts.tau_range[0]
    eps_g, om_g, capped = [], [], {}
    for gi, i in enumerate(rows):
        s = net.systems[i]
        room_cap = opts.target_fraction * room[gi] if math.isfinite(room[gi]) else np.inf
        cap = min(room_cap, opts.epsilon_max or np.inf)
        if math.isfinite(room_cap) and room_cap <= (opts.epsilon_max or np.inf):
            capped[i] = room[gi]
        eps_g.append(cap if math.isfinite(cap) else float(2 * s.X.radius.max()))
        om_g.append(0.0 if _is_finite(s) else float(2 * s.U.radius.max()) / (2 * (opts.max_inputs - 1)))
    eps, om = np.array(eps_g)[groups], np.array(om_g)[groups]
    eb = eta_bound(arrays, net.names, net.edges(), tau=tau, epsilon=eps, omega=om,
                   intersample=opts.intersample, psi_key=opts.psi, coupling=coupling)
    labels = {"sigma_u_omega": "σ_u·ω", "sigma_d_eps": "σ_d·‖ε̃‖", "psi_tau": "ψ·τ"}
    margin = eb.terms["lam_alpha_eps"] - sum(eb.terms[k] for k in labels)
    i = min(rows, key=lambda r: margin[r])
    terms = {labels[k]: float(eb.terms[k][i]) for k in labels}
    term = labels[eb.binding_term(i)]
    shown = ", ".join(f"{k} = {v:.3g}" for k, v in terms.items())
    hint = {"σ_u·ω": "allow more input grid points (TuningOptions.max_inputs, --max-inputs), a smaller U', or a "
                     "finite input set (ControlSystem(inputs=...): ω = 0)",
            "σ_d·‖ε̃‖": "weaken the coupling, or use the robust coupling mode (coupling='robust', --coupling robust)",
            "ψ·τ": "lower τ's range (tau_range, --tau lo:hi), weaken the coupling, or use the robust coupling mode "
                   "(coupling='robust', --coupling robust)"}[term]
    largest = f"at its largest ε = {eps[i]:.3g}"
    if i in capped:  # ε is capped by the target's size: a larger target is a remedy too
        largest += (f" (ε + η may use {opts.target_fraction:g} of the target's ∞-inradius {capped[i]:.3g})")
        hint += "; or enlarge the target"
    lo, hi = opts.tau_range
    unit = getattr(net, "time_unit", "s")
    # the bisimulation's conditions are what fail: the growth-bound relation has none of them
    hint += (f"; or give {net.names[i]!r} the growth-bound relation, which needs no δ-ISS condition "
             "(CertifyOptions(relation='growth'), --relation growth)")
    return (f"no τ in [{lo:.4g}, {hi:.4g}] {unit} admits η > 0: subsystem {net.names[i]!r} has λαε = "
            f"{eb.terms['lam_alpha_eps'][i]:.3g} {largest}, but {shown} — the term {term} is the largest ({hint})",
            net.names[i])


def _search_tau(cert, groups, rows, options, room, arrays, coupling):
    """Log-grid scan of τ, then golden-section refinement; returns (best (τ, result) or None, scan)."""
    lo, hi = options.tau_range
    taus = np.geomspace(lo, hi, options.tau_points) if hi > lo else np.array([lo])
    scan, cache, programs = [], {}, {}

    def evaluate(tau):
        if tau not in cache:
            cache[tau] = _solve_fixed_tau(cert, groups, float(tau), options, rows, room, arrays, coupling, programs)
            scan.append((float(tau), cache[tau][0] if cache[tau] else float("inf")))
        return cache[tau]

    best = None
    for tau in taus:
        r = evaluate(tau)
        if r is not None and (best is None or r[0] < best[1][0]):
            best = (tau, r)
    if best is None:
        return None, scan
    k = int(np.argmin(np.abs(taus - best[0])))
    a = math.log(taus[max(k - 1, 0)])
    b = math.log(taus[min(k + 1, len(taus) - 1)])
    phi = (math.sqrt(5) - 1) / 2

    def val(lt):
        r = evaluate(math.exp(lt))
        return math.inf if r is None else r[0]

    c, d = b - phi * (b - a), a + phi * (b - a)
    for _ in range(options.golden_steps if b > a else 0):
        if val(c) < val(d):
            b, d = d, c
            c = b - phi * (b - a)
        else:
            a, c = c, d
            d = a + phi * (b - a)
    for tau, r in cache.items():
        if r is not None and r[0] < best[1][0]:
            best = (tau, r)
    return best, scan


def tune(cert: Certification, *, options: TuningOptions = TuningOptions()) -> Design:
    """Choose τ, ε, ω, η for every subsystem; raise :class:`DesignInfeasible` naming the cause.

    ``options.coupling='auto'`` tunes both the paper's grid coupling (Cor. 1 with ε̃ and ψ, small-gain
    required) and the robust coupling (no coupling term), and keeps the smaller predicted abstraction;
    the other's objective is reported in ``stats['alternatives']``.

    *Growth-bound subsystems* (``SubsystemCertificate.relation == 'growth'``, no δ-ISS certificate) have
    no ε and no Cor. 1 condition: their relation is the cell itself (``ε_i := η_i`` is stored, the
    ∞-radius of the cell), their η and ω are set by :func:`_growth_grid` (the spec's room, the size
    target ``growth_pairs``, the memory budget), and they take no part in the geometric program.  When
    any subsystem is growth the whole design uses the robust coupling (a growth neighbour has no ε̃ for
    Cor. 1's coupling term and no small-gain row; :mod:`designer.certify`), ``coupling='grid'`` is
    refused.  With no certified subsystem at all τ is the upper end of the scanned range (the time-scale
    cap T/2: within one period no component moves more than half its box); the pipeline's retry lowers
    it like any other τ.
    """
    t0 = time.perf_counter()
    require_grid_convention(cert, stage="tune")
    net = cert.network
    scanned, src = scanned_tau_range(cert, options)
    given = options
    options = replace(options, tau_range=scanned, tau_cap=None)  # what the search and the diagnosis see
    groups = _groups(cert)
    G = int(groups.max()) + 1
    rows = [int(np.flatnonzero(groups == g)[0]) for g in range(G)]
    arrays = cert.arrays()
    room = [_target_room(net, net.names[i], options) for i in rows]
    for gi, i in enumerate(rows):
        if room[gi] <= 0:
            raise DesignInfeasible(f"subsystem {net.names[i]!r}: the target has no interior inside the safe set "
                                   "(∞-inradius 0) — no ε > 0 leaves it non-empty after deflation")
    is_growth = np.array([s.growth for s in cert.subsystems], bool)
    crow = [gi for gi, i in enumerate(rows) if not is_growth[i]]     # groups in the geometric program
    grow = [gi for gi, i in enumerate(rows) if is_growth[i]]
    # the program sees the certified groups only, renumbered 0..len(crow)−1 (growth members: −1, unused:
    # their coupling terms exist only in grid mode, which a growth subsystem rules out)
    renum = np.full(G, -1, np.int64)
    renum[crow] = np.arange(len(crow))
    groups_c = renum[groups]
    rows_c = [rows[gi] for gi in crow]
    room_c = [room[gi] for gi in crow]
    if grow:
        shown = ", ".join(repr(net.names[rows[gi]]) for gi in grow[:3]) + (" …" if len(grow) > 3 else "")
        if options.coupling == "grid":
            raise DesignInfeasible(
                f"coupling='grid' (Cor. 1) needs ε̃ and a small-gain row for every coupled subsystem, but {shown} "
                "use the growth-bound relation (no δ-ISS certificate) — use coupling='robust' or 'auto' "
                "(--coupling robust|auto)")
        modes: tuple[str, ...] = ("robust",)
    else:
        modes = ("grid", "robust") if options.coupling == "auto" else (options.coupling,)
    results, reasons, culprits = {}, {}, {}
    for mode in modes:
        if not crow:  # nothing to tune by Cor. 1: τ at the scanned range's upper end (docstring)
            results[mode] = ((scanned[1], (0.0, np.zeros(0), np.zeros(0), np.zeros(0), {})), [])
            continue
        if mode == "grid" and not cert.smallgain.ok:
            reasons[mode] = cert.smallgain.status
            continue
        best, scan = _search_tau(cert, groups_c, rows_c, options, room_c, arrays, mode)
        if best is None:
            reasons[mode], culprits[mode] = _diagnose(cert, groups_c, rows_c, options, room_c, arrays, mode)
        else:
            results[mode] = (best, scan)
    if not results:
        texts = list(dict.fromkeys(reasons.values()))
        # the subsystems that Cor. 1 left without room in the modes it failed (grid mode may have failed by
        # the small gain, which a growth subsystem leaves as well: it enters its neighbours as a bounded
        # disturbance over its X', and the coupling becomes robust)
        named = tuple(dict.fromkeys(culprits.values()))
        if len(texts) == 1:  # e.g. no coupling at all: both modes fail for the same reason
            raise DesignInfeasible(texts[0], named)
        raise DesignInfeasible("; ".join(f"[{m}] {r}" for m, r in reasons.items()), named)
    coupling = min(results, key=lambda m: results[m][0][1][0])
    (tau, (objv, eps_c, om_c, eta_c, binding_c)), scan = results[coupling]
    tau = float(tau)
    eps_g, om_g, eta_g = np.ones(G), np.ones(G), np.ones(G)
    binding_g = {}
    from .spec import Safety

    for k, gi in enumerate(crow):
        eps_g[gi], om_g[gi], eta_g[gi] = eps_c[k], om_c[k], eta_c[k]
        if _is_finite(net.systems[rows[gi]]):
            om_g[gi] = 0.0   # the program's pinned ω: a finite input set has no input mismatch
        binding_g[gi] = binding_c[k]
        if isinstance(net.specs.get(net.names[rows[gi]]), Safety):   # its room is the safe set's (_target_room)
            binding_g[gi] = binding_g[gi].replace("target room", "safe-set room")
    for gi in grow:
        eta_g[gi], om_g[gi], binding_g[gi] = _growth_grid(net.systems[rows[gi]], room[gi], options)
        eps_g[gi] = eta_g[gi]          # the growth relation is the cell: ‖x − x̂‖∞ ≤ η
    eps, om = eps_g[groups], om_g[groups]
    # η: a hair below the bound so rounding cannot cross it, then re-checked by the same formula
    eb = eta_bound(arrays, net.names, net.edges(), tau=tau, epsilon=eps, omega=om,
                   intersample=options.intersample, psi_key=options.psi, coupling=coupling)
    bound = np.where(is_growth, eta_g[groups], eb.eta)       # growth rows: no Cor. 1 bound (NaN there)
    # one η per group (the copies share one grid): the smallest of its members' bounds
    eta_grp = eta_g.copy()
    for gi in crow:
        eta_grp[gi] = min(eta_g[gi], bound[groups == gi].min()) * (1 - 1e-9)
    eta = eta_grp[groups]
    cert_rows = ~is_growth
    if np.any(eta <= 0) or np.any(eta[cert_rows] > eb.eta[cert_rows]):
        raise DesignInfeasible("tuning produced η outside the Cor. 1 bound (numerical failure); "
                               "narrow TuningOptions.tau_range (--tau lo:hi)")
    sizes, binding = {}, {}
    for gi, i in enumerate(rows):
        s = net.systems[i]
        n_states = s.X.grid_size(eta[i])
        n_inputs = _input_count(s, om[i])  # input grids include their bounds; finite sets: K (closedloop)
        r = _spread(cert, i, tau, coupling)
        if is_growth[i]:  # the post of the whole cell: + |Φ|η (affine), ≈ e^{Lτ}η (nonlinear)
            r = r + _cell_growth(cert, i, tau) * eta[i]
        post = float(np.prod(r / eta[i] + 2))
        pairs = n_states * n_inputs
        bytes_ = _predicted_bytes(s.n, pairs)
        for j in np.flatnonzero(groups == gi):
            sizes[net.names[j]] = {"states": n_states, "inputs": n_inputs, "pairs": pairs,
                                   "transitions": pairs * post, "bytes": bytes_}
            binding[net.names[j]] = binding_g[gi]
        if bytes_ > options.memory_budget:
            raise DesignTooLarge(
                s.name,
                f"subsystem {s.name!r}: the tuned abstraction would need {format_bytes(bytes_)} "
                f"({pairs:.3g} pairs) > memory_budget {format_bytes(options.memory_budget)} — enlarge the "
                "targets (larger ε and η become admissible), shrink X'/U', or raise memory_budget "
                "(--memory-budget; fewer inputs raise ω and so force a finer η)")
    if not crow:
        objv = float(sum(sizes[net.names[rows[gi]]]["transitions"] for gi in grow))
        results[coupling] = ((tau, (objv,) + results[coupling][0][1][1:]), scan)
    # per coupling mode, all subsystems' predicted transitions: the program's objective covers the certified
    # ones; the growth rows' grids do not depend on the mode (robust coupling either way), so they add alike
    growth_total = float(sum(sizes[net.names[rows[gi]]]["transitions"] for gi in grow)) if crow else 0.0
    alternatives = {m: results[m][0][1][0] + growth_total for m in results}
    alternatives.update({m: reasons[m] for m in reasons})
    unit = getattr(net, "time_unit", "s")
    edge, at_cap = _edge(tau, scanned, src, given, unit)
    try:
        ts = time_scale(cert)
    except DesignInfeasible:
        ts = None
    stats = {"seconds": time.perf_counter() - t0, "objective_transitions": objv, "distinct": G,
             "programs": sum(len(results[m][1]) for m in results), "alternatives": alternatives,
             "tau_range": scanned, "tau_range_source": src, "tau_cap": given.tau_cap, "time_scale": ts,
             "tau_edge": edge, "tau_at_cap": at_cap, "growth": [net.names[rows[gi]] for gi in grow],
             "coupling_forced": "robust (growth-bound subsystems present)" if grow else None}
    if edge:
        warnings.warn(edge, TauEdgeWarning, stacklevel=2)
    return Design(tuple(net.names), tau, eps, om, eta, bound, groups, cert, binding, sizes, scan, coupling, stats)


def _predicted_bytes(n: int, pairs: int) -> int:
    """Bytes per abstraction, the per-pair part of ``abstraction.memory``'s plan for per-state posts:
    int16 post boxes and a validity mask (4n + 1), the inter-sample mask (1), and the compiled
    synthesis' working set — alive mask, corner list or next pointer, the odometer's widths and
    offsets (1 + 4 + 2n).  (The run's whole peak, with its baseline and stages, is
    :func:`abstraction.memory.plan_memory`'s.)"""
    return pairs * ((2 * n * 2 + 1) + 1 + (1 + 4 + 2 * n))


def _is_finite(s) -> bool:
    """Does subsystem ``s`` have a finite input set (``ControlSystem(..., inputs=...)``)?"""
    return getattr(s, "inputs", None) is not None


def _input_count(s, omega: float) -> int:
    r"""The abstraction's number of inputs of subsystem ``s`` at ω (what ``Grid.for_inputs`` builds).

    *Finite input sets have ω = 0, soundly.*  ω is the covering radius of the input lattice: in
    Cor. 1 it bounds the mismatch ‖u − û‖ between a real input u ∈ U' and the abstract input û that
    stands for it, entering the Lyapunov decrease as σ_u·ω.  With ``inputs=`` the real system's input
    set *is* the K points, and the abstraction's inputs are the same K points, so each real input is
    its own abstract input: u = û, ‖u − û‖ = 0.  In particular, in the direction the closed loop uses
    (controller refinement: the controller picks û from the abstraction and applies u := û to the
    plant, :mod:`abstraction.closedloop`), the comparison lemma runs with ``V̇ ≤ −λV + σ_d‖ε̃‖ + ψt``
    and no input term, so Cor. 1 at ω = 0 keeps the relation; the certificate's constants hold on
    U' ⊇ the points, hence on the points.  (The growth-bound relation never uses ω: feedback
    refinement applies the abstract input itself too.)  The size objective's Π|U'_l|/2ω becomes K.
    """
    if _is_finite(s):
        return int(s.inputs.shape[0])
    return s.U.spanning_size(omega)


def _cell_growth(cert: Certification, i: int, tau: float) -> np.ndarray:
    """Per axis, the factor g with post radius ≈ g·η from the cell alone: ``|Φ|·1`` (affine, exact) or
    ``e^{Lτ}`` with L = max‖∂f/∂x‖∞ over the Jacobian enclosure (nonlinear; a size estimate only)."""
    s = cert.network.systems[i]
    if s.is_affine:
        A = s.affine_matrices[0]
        Phi, _ = flow_operators(A, np.zeros((s.n, 0)), tau)
        return np.abs(Phi).sum(axis=1)
    enc = cert.subsystems[i].enclosure
    L = float(np.max(np.sum(np.maximum(np.abs(enc.Jx_lo), np.abs(enc.Jx_hi)), axis=1), initial=0.0))
    return np.full(s.n, math.exp(min(L * tau, 50.0)))


def _growth_grid(s, room: float, options: "TuningOptions") -> tuple[float, float, str]:
    """(η, ω, binding) of a growth-bound subsystem: no ε and no Cor. 1 condition, so the grid is set by

    * ω: ``min(growth_inputs, max_inputs)`` input points on the widest input axis (the bounds included);
      a finite input set keeps its K points, ω = 0;
    * η: the cubic cell that gives ``growth_pairs`` (state, input) pairs, but no more than
      ``growth_cells_per_axis`` cells on any axis, refined where the spec needs it — the target must
      keep whole cells, ``η ≤ target_fraction · inradius(target ∩ safe ∩ X')``
      (then the η-deflated target contains a grid point) — and coarsened to fit ``memory_budget``;
      a target too small for the budget is refused here, naming both.
    """
    if _is_finite(s):  # the given modes: no ω to choose, growth_inputs does not apply
        om = 0.0
    else:
        k = max(2, min(options.growth_inputs, options.max_inputs))
        wU = 2 * s.U.radius
        om = float(wU.max()) / (2 * (k - 1)) if wU.max() > 0 else 1.0
    n_in = _input_count(s, om)
    width = 2 * s.X.radius
    live = width > 0
    states = max(1.0, options.growth_pairs / n_in)
    eta = 0.5 * float(np.prod(width[live]) / states) ** (1 / max(1, int(live.sum()))) if live.any() else 1.0
    why = f"growth: η from the size target growth_pairs = {options.growth_pairs:.3g}"
    # a pair count is a size for the plane or space; on one axis it is absurdly fine: cap cells per axis
    floor = float(width[live].max()) / (2 * options.growth_cells_per_axis) if live.any() else 0.0
    if eta < floor:
        eta, why = floor, f"growth: η from growth_cells_per_axis = {options.growth_cells_per_axis} cells per axis"
    cap = options.target_fraction * room if math.isfinite(room) else math.inf
    if eta > cap:
        eta, why = cap, f"growth: η ≤ {options.target_fraction:g}·inradius of the target (cells inside it)"
    if options.eta_max is not None and eta > options.eta_max:
        eta, why = options.eta_max, "growth: η ≤ eta_max"
    # the memory model grows like η^{-n}: coarsen until it fits, or refuse if the spec forbids that
    for _ in range(200):
        if _predicted_bytes(s.n, s.X.grid_size(eta) * n_in) <= options.memory_budget:
            break
        if eta * 1.05 > cap:
            raise DesignInfeasible(
                f"subsystem {s.name!r} (growth-bound relation): cells small enough for its target (η ≤ {cap:.3g}) "
                f"need {format_bytes(_predicted_bytes(s.n, s.X.grid_size(eta) * n_in))} > memory_budget "
                f"{format_bytes(options.memory_budget)} — enlarge the target, shrink X', use fewer inputs "
                "(TuningOptions.growth_inputs, [tuning] growth_inputs in --config) or raise memory_budget "
                "(--memory-budget)")
        eta *= 1.05
        why = "growth: η coarsened to fit memory_budget"
    return float(eta), float(om), why
