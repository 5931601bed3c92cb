r"""Certify a whole network: per-subsystem certificates, sound bounds χ, ψ, and the small-gain test.

Bounds (DESIGN.md, ∞-norm):

* ``chi_i = sup ‖f_i‖∞`` on X'_i×U'_i×W'_i (Assumption 5), and the per-component rates
  ``rate_i[k] = sup |f_i,k|``;
* ``psi_i`` (Assumption 4) bounds the growth rate of the inter-sample term ``‖P^{1/2}J̄_w(w(t)−ŵ)‖``.
  Between samples each coupled component moves at most at its neighbour's rate,
  ``|w_k(t) − w_k(0)| ≤ r_k t`` with ``r_k = rate_j[c]`` for ``w_k = x_j[c]``, so

  - ``psi_i = sigma_d,i · max_k r_k`` — the DESIGN.md/paper form, and
  - ``psi_cw_i = max_{J∈𝒥_w, ‖v‖∞≤1} ‖P^{1/2} J diag(r) v‖₂`` — *componentwise*, never larger (each
    channel weighted by its own rate; proof: ``w(t) − ŵ = δ₀ + δ₁(t)`` with ``|δ₀,k| ≤ ε̃_k`` and
    ``|δ₁,k(t)| ≤ r_k t``, then the triangle inequality and the definition of the ∞→2 norm).

  Both are proven upper bounds; ``psi_cw`` is the default in :mod:`designer.conditions`.

Each bound is reported beside a sampled lower bound of the same supremum.  Identical subsystems
(same f up to renaming, same X', U', W') are certified once (content-hash cache).

*Which relation each subsystem gets* (``CertifyOptions.relation``, issue 8 §5).  ``'bisimulation'``:
the paper's disturbance bisimulation; a subsystem without a quadratic δ-ISS certificate (best λ ≤ 0)
raises :class:`CertificateNotFound`.  ``'growth'``: every subsystem gets the growth-bound
(feedback-refinement) relation, SCOTS' relation — the abstract state is the grid cell containing the
real state, posts cover the successors of the whole cell (``AbstractionOptions(relation='growth')``),
no certificate is searched.  ``'auto'`` (default): bisimulation where the SDP finds λ > 0, else growth,
with the SDP's best λ as the recorded reason.  ``SubsystemCertificate.relation`` and ``.reason`` say
which and why; a growth subsystem has ``certificate=None`` (χ, the rates and the Jacobian enclosure are
still computed: the closed loop and the time scale use them).

*Why growth subsystems need no small-gain term.*  The small-gain test (Thm. 3) runs over the certified
subsystems only (the rows and edges among them).  A growth subsystem's state enters its neighbours as a
bounded disturbance: each of its neighbours is abstracted with the robust coupling, whose posts cover
every measurable signal with values in W' = the neighbours' X' (:mod:`designer.conditions`); and the
growth subsystem's own posts cover every signal in its own W'.  This is the assume–guarantee closure of
:mod:`designer.conditions` with W'_i = the neighbours' X': every local guarantee assumes only that the
neighbours stay in their X'_j, and every controller — bisimulation or growth — keeps its own state in its
safe set B_j ⊆ X'_j on dense time, so the clipped-coupling argument there closes without any gain
condition (no ε̃ of a neighbour enters any η condition).  The grid coupling of Cor. 1 needs ε̃_j and the
small-gain test for every coupled pair, which a growth subsystem cannot provide; :func:`designer.tune`
therefore uses the robust coupling for the whole design as soon as one subsystem is growth.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Literal

import casadi as ca
import numpy as np

from .bounds import Bound, BoundOptions, enclose, sup_abs
from .lyapunov import (
    Certificate,
    CertificateNotFound,
    JacobianEnclosure,
    LyapunovOptions,
    certificate_from_P,
    certify_quadratic,
    inf_to_2_norm,
)
from .model import ControlSystem, Network, _fname
from .smallgain import SmallGain, small_gain

__all__ = ["CertifyOptions", "SubsystemCertificate", "Certification", "certify", "certify_distinct", "demote_to_growth",
           "jacobian_enclosure"]


@dataclass(frozen=True)
class CertifyOptions:
    """Options of :func:`certify`.

    ``norm``: ``'inf'`` (sound default) or ``'paper'`` (Euclidean, reproduces Table I's K∞ values);
    ``relation``: ``'auto'`` (bisimulation where a certificate with λ > 0 exists, else the growth-bound
    relation), ``'bisimulation'`` (raise :class:`CertificateNotFound` where none exists) or ``'growth'``
    (every subsystem, no SDP) — see the module docstring;
    ``P``: a fixed matrix per system name (skips the SDP for those); ``c_alpha``: ``'alpha'`` (c_α,i =
    α_i, the paper's remark (b)) or a positive number (the paper's N = 3 figure uses 1).
    """

    norm: Literal["inf", "paper"] = "inf"
    lyapunov: LyapunovOptions = field(default_factory=LyapunovOptions)
    bounds: BoundOptions = field(default_factory=BoundOptions)
    P: dict = field(default_factory=dict)
    c_alpha: str | float = "alpha"
    validate: bool = True
    relation: Literal["auto", "bisimulation", "growth"] = "auto"

    def __post_init__(self) -> None:
        if self.relation not in ("auto", "bisimulation", "growth"):
            raise ValueError(f"CertifyOptions.relation must be 'auto', 'bisimulation' or 'growth', got "
                             f"{self.relation!r} — 'auto' uses the growth-bound relation where no δ-ISS "
                             "certificate exists")
        if self.norm not in ("inf", "paper"):
            raise ValueError(f"CertifyOptions.norm must be 'inf' or 'paper', got {self.norm!r}")
        if not (self.c_alpha == "alpha" or (isinstance(self.c_alpha, (int, float)) and self.c_alpha > 0)):
            raise ValueError(f"CertifyOptions.c_alpha must be 'alpha' or a positive number, got {self.c_alpha!r}")


@dataclass(frozen=True, eq=False)
class SubsystemCertificate:
    """Certificate plus the sound bounds of one subsystem (each Bound: proven upper and sampled).

    ``relation``: ``'bisimulation'`` (``certificate`` is its δ-ISS certificate) or ``'growth'``
    (``certificate`` is None; ψ is 0, unused); ``reason``: why, one line (e.g. ``"growth: no quadratic
    δ-ISS certificate, best λ = −0.034"``); ``best_lambda``: the SDP's best λ (None when not searched).
    """

    name: str
    certificate: Certificate | None
    enclosure: JacobianEnclosure
    chi: Bound
    rates: tuple[Bound, ...]          # sup |f_k| per state component
    psi: Bound                        # sigma_d · max_k r_k (paper/DESIGN form)
    psi_cw: Bound                     # componentwise form, ≤ psi
    key: str
    relation: str = "bisimulation"
    reason: str = "bisimulation: δ-ISS certificate"
    best_lambda: float | None = None

    @property
    def growth(self) -> bool:
        return self.relation == "growth"

    def to_dict(self) -> dict:
        c = (self.certificate.to_dict() if self.certificate is not None
             else {"name": self.name, "lambda": self.best_lambda})
        c.update({"relation": self.relation, "reason": self.reason})
        c.update({"chi": self.chi.upper, "chi_sampled": self.chi.sampled, "psi": self.psi.upper,
                  "psi_sampled": self.psi.sampled, "psi_cw": self.psi_cw.upper,
                  "psi_cw_sampled": self.psi_cw.sampled})
        return c


@dataclass(frozen=True, eq=False)
class Certification:
    """All certificates of a network, its small-gain test and timings."""

    network: Network
    subsystems: tuple[SubsystemCertificate, ...]
    smallgain: SmallGain
    stats: dict

    @property
    def status(self) -> str:
        g = self.growth_names
        return self.smallgain.status + (f"; growth-bound relation for {', '.join(g[:6])}"
                                        + (" …" if len(g) > 6 else "") if g else "")

    @property
    def relations(self) -> tuple[str, ...]:
        """``'bisimulation'`` or ``'growth'`` per subsystem, in network order."""
        return tuple(s.relation for s in self.subsystems)

    @property
    def growth_names(self) -> list[str]:
        return [s.name for s in self.subsystems if s.growth]

    def __getitem__(self, name: str) -> SubsystemCertificate:
        return self.subsystems[self.network.index(name)]

    def arrays(self) -> dict[str, np.ndarray]:
        """Vectorized constants over the network, each shape ``(N,)``; NaN in the certificate's
        constants of growth subsystems (they have none)."""
        c = [s.certificate for s in self.subsystems]

        def col(k):
            return np.array([getattr(x, k) if x is not None else np.nan for x in c], float)

        return {
            "lam": col("lam"), "alpha_lo": col("alpha_lo"), "alpha_hi": col("alpha_hi"), "gamma": col("gamma"),
            "sigma_u": col("sigma_u"), "sigma_d": col("sigma_d"),
            "psi": np.array([s.psi.upper for s in self.subsystems]),
            "psi_cw": np.array([s.psi_cw.upper for s in self.subsystems]),
            "chi": np.array([s.chi.upper for s in self.subsystems]),
        }

    def representatives(self) -> dict[str, str]:
        """Structural key → name of the first subsystem with that key (one per distinct subsystem)."""
        first: dict[str, str] = {}
        for s in self.subsystems:
            first.setdefault(s.key, s.name)
        return first

    def to_dict(self) -> dict:
        """Distinct subsystems in full, the others by reference (``same_as``)."""
        first = self.representatives()
        return {"subsystems": [self[n].to_dict() for n in first.values()],
                "same_as": {s.name: first[s.key] for s in self.subsystems},
                "smallgain": self.smallgain.to_dict(), "stats": self.stats}

    def table(self, names: list[str] | None = None) -> str:
        """A fixed-width table of certificates and bounds (one row per distinct subsystem by default)."""
        if names is None:
            names = list(self.representatives().values())
        hdr = (f"{'system':>10} {'λ':>7} {'α':>7} {'ᾱ=γ':>7} {'σ_u':>7} {'σ_d':>7} "
               f"{'χ (sampled)':>17} {'ψ (sampled)':>17} {'ψ_cw (sampled)':>17}  relation")
        rows = [hdr, "-" * len(hdr)]
        for n in names:
            s = self[n]
            c = s.certificate
            if c is None:
                lam = f"{s.best_lambda:7.4f}" if s.best_lambda is not None else f"{'—':>7}"
                head = f"{n:>10} {lam} {'—':>7} {'—':>7} {'—':>7} {'—':>7}"
            else:
                head = (f"{n:>10} {c.lam:7.4f} {c.alpha_lo:7.4f} {c.alpha_hi:7.4f} {c.sigma_u:7.4f} "
                        f"{c.sigma_d:7.4f}")
            # ψ, ψ_cw bound the coupling in the certificate's V: without one (the growth-bound relation,
            # whose abstraction takes the neighbours as a disturbance box) they are not defined — not 0
            psi = (f"{s.psi.upper:8.4f} ({s.psi.sampled:6.3f}) {s.psi_cw.upper:8.4f} ({s.psi_cw.sampled:6.3f})"
                   if c is not None else f"{'—':>17} {'—':>17}")
            rows.append(f"{head} {s.chi.upper:8.4f} ({s.chi.sampled:6.3f}) {psi}  {s.reason}")
        return "\n".join(rows)

    @property
    def norm(self) -> str:
        """The certificates' norm convention (``'inf'`` when no subsystem has a certificate)."""
        return next((s.certificate.norm for s in self.subsystems if s.certificate is not None), "inf")

    def __repr__(self) -> str:
        return (f"Certification({len(self.subsystems)} subsystems, "
                f"{self.stats.get('distinct', '?')} distinct, norm={self.norm})\n"
                f"{self.table()}\n{self.smallgain!r}")


# ---------------------------------------------------------------------------------------------------
def jacobian_enclosure(system: ControlSystem, W, *, options: BoundOptions = BoundOptions()) -> JacobianEnclosure:
    """Sound interval enclosure of ∂f/∂(x,u,w) on X'×U'×W' (exact for affine f)."""
    if system.is_affine:
        A, B, E, _ = system.affine_matrices
        return JacobianEnclosure.constant(A, B, E)
    n, m, p = system.n, system.m, system.p
    z = ca.vertcat(system.x, system.u, system.w)
    J = ca.Function(_fname(f"J_{system.name}"), [z], [ca.vec(ca.densify(ca.jacobian(system.f, z)))])
    lo = np.concatenate([system.X.lower, system.U.lower, W.lower])
    hi = np.concatenate([system.X.upper, system.U.upper, W.upper])
    jlo, jhi = enclose(J, lo, hi, options=options)
    jlo = jlo.reshape(n + m + p, n).T  # ca.vec is column-major
    jhi = jhi.reshape(n + m + p, n).T
    if not (np.all(np.isfinite(jlo)) and np.all(np.isfinite(jhi))):
        raise ValueError(f"subsystem {system.name!r}: the Jacobian is unbounded on X'×U'×W' "
                         "(a pole or an unbounded function) — shrink the boxes")
    return JacobianEnclosure(jlo[:, :n], jhi[:, :n], jlo[:, n:n + m], jhi[:, n:n + m],
                             jlo[:, n + m:], jhi[:, n + m:], exact=False)


def _rates(system: ControlSystem, W, options: BoundOptions) -> tuple[Bound, ...]:
    z = ca.vertcat(system.x, system.u, system.w)
    F = ca.Function(_fname(f"F_{system.name}"), [z], [system.f])
    lo = np.concatenate([system.X.lower, system.U.lower, W.lower])
    hi = np.concatenate([system.X.upper, system.U.upper, W.upper])
    return tuple(sup_abs(F, lo, hi, options=options))


def certify_distinct(system: ControlSystem, W, options: CertifyOptions) -> tuple:
    """The work of one distinct subsystem: ``(enclosure, certificate or None, rates, best λ or None,
    reason, χ)``.  Independent of every other subsystem (ψ and the small-gain test, which couple them,
    come after), so :func:`certify` may run these calls anywhere (its ``mapper``)."""
    if options.validate:  # identical subsystems (same key) are checked once
        system.check_finite(W)
    enc = jacobian_enclosure(system, W, options=options.bounds)
    cert, best, reason = None, None, "growth: forced (CertifyOptions(relation='growth'))"
    if system.name in options.P:  # a user-given P is a request for its certificate, whatever the relation
        cert = certificate_from_P(system.name, np.asarray(options.P[system.name], float), enc, norm=options.norm,
                                  max_vertices=options.lyapunov.max_vertices, stats={"method": "given P"})
    elif options.relation != "growth":
        try:
            cert = certify_quadratic(system.name, enc, options=options.lyapunov, norm=options.norm)
        except CertificateNotFound as exc:
            if options.relation == "bisimulation":
                raise
            best = float(exc.best_lambda)
            reason = "growth: no quadratic δ-ISS certificate, best λ = " + f"{best:.2g}".replace("-", "−")
    rt = _rates(system, W, options.bounds)
    chi = Bound(max(b.upper for b in rt), max(b.sampled for b in rt))
    return enc, cert, rt, best, reason, chi


def _certify_task(network: Network, options: CertifyOptions, name: str) -> tuple:
    """``mapper``'s unit of work: :func:`certify_distinct` of the subsystem ``name``."""
    return certify_distinct(network.systems[network.index(name)], network.W(name), options)


def _serial_map(fn: Callable, shared: tuple, items: list[tuple]) -> list:
    return [fn(*shared, *item) for item in items]


def certify(network: Network, *, options: CertifyOptions = CertifyOptions(),
            mapper: Callable | None = None) -> Certification:
    """Certificates for every subsystem, χ/ψ bounds and the small-gain test (paper Sec. IV–V).

    ``mapper(fn, shared, items)``: where the distinct subsystems' certifications run — it must return
    ``[fn(*shared, *item) for item in items]`` in that order, and may make the calls in other processes
    (``shared`` is the same for every call: ``(network, options)``, to be shipped once).  Default: in
    this process, in order.  ``abstraction`` passes one that runs them as Dask tasks; any error a call
    raises must propagate (the first in ``items`` order, as serially)."""
    t0 = time.perf_counter()
    keys, todo = [], {}  # todo: key → the first subsystem of that key (its representative)
    for s, skey in zip(network.systems, network.structural_keys):  # each distinct key hashed once
        key = skey + (f"|P:{hash(np.asarray(options.P[s.name]).tobytes())}" if s.name in options.P else "")
        keys.append(key)
        todo.setdefault(key, s.name)
    items = [(name,) for name in todo.values()]
    run = mapper if mapper is not None and len(items) > 1 else _serial_map
    results = list(run(_certify_task, (network, options), items))
    if len(results) != len(items):
        raise RuntimeError(f"certify: mapper returned {len(results)} results for {len(items)} subsystems")
    cache: dict[str, tuple] = dict(zip(todo, results))
    t_cert = time.perf_counter() - t0
    # ψ needs the neighbours' rates on the coupled components
    rates = {s.name: cache[k][2] for s, k in zip(network.systems, keys)}
    # ψ, ψ_cw depend only on (the subsystem's class, its neighbours' rates): one computation per such
    # class (an ∞→2 norm over the vertices of the Jacobian enclosure each), shared by the copies
    psi_memo: dict = {}   # (class, neighbour rates) → a prototype SubsystemCertificate of that class
    subs = []
    for s, key in zip(network.systems, keys):
        cpl = network.couplings[s.name]
        r_up_t = tuple(rates[j][c].upper for j, c in cpl)
        r_sm_t = tuple(rates[j][c].sampled for j, c in cpl)
        memo_key = (key, r_up_t, r_sm_t)
        proto = psi_memo.get(memo_key)
        if proto is None:
            enc, cert, rt, best, reason, chi = cache[key]
            psi, psi_cw = _psi(cert, enc, np.array(r_up_t), np.array(r_sm_t))
            if cert is None:
                proto = SubsystemCertificate(s.name, None, enc, chi, rt, psi, psi_cw, key, "growth", reason, best)
            else:
                proto = SubsystemCertificate(s.name, cert, enc, chi, rt, psi, psi_cw, key, "bisimulation",
                                             f"bisimulation: δ-ISS certificate, λ = {cert.lam:.3g}",
                                             float(cert.stats.get("lambda_max", cert.lam)))
            psi_memo[memo_key] = proto
        # the copies: a shallow copy of the prototype under their own name (and certificate name)
        sub = object.__new__(SubsystemCertificate)
        sub.__dict__.update(proto.__dict__)
        object.__setattr__(sub, "name", s.name)
        c = proto.certificate
        if c is not None and c.name != s.name:
            object.__setattr__(sub, "certificate", _renamed(c, s.name))
        subs.append(sub)
    t_sg = time.perf_counter()
    sg = _small_gain_certified(network, subs, options)
    t_sg = time.perf_counter() - t_sg
    stats = {"seconds": time.perf_counter() - t0, "certify_seconds": t_cert, "smallgain_seconds": t_sg,
             "distinct": len(cache),
             "subsystems": len(subs), "growth": sum(x.growth for x in subs), "psi_classes": len(psi_memo)}
    return Certification(network, tuple(subs), sg, stats)


def _psi(cert, enc, r_up: np.ndarray, r_sm: np.ndarray) -> tuple[Bound, Bound]:
    """ψ (paper form) and ψ_cw (componentwise) of one subsystem from its neighbours' rates (module
    docstring); both 0 without coupling or certificate."""
    if r_up.size and cert is not None:
        # sup ‖ẇ‖ in the certificate's norm: max_k r_k (∞) or ‖r‖₂ (paper's Euclidean convention)
        nrm = (lambda r: float(r.max())) if cert.norm == "inf" else (lambda r: float(np.linalg.norm(r)))
        psi = Bound(cert.sigma_d * nrm(r_up), cert.sigma_d * nrm(r_sm))
        Ph = cert.P_half
        if cert.norm == "inf":
            up = inf_to_2_norm(Ph, enc.Jw_lo, enc.Jw_hi, scale=r_up) * (1 + 1e-12)
            sm = inf_to_2_norm(Ph, enc.Jw_lo, enc.Jw_hi, scale=r_sm)
            psi_cw = Bound(min(up, psi.upper), min(sm, psi.sampled))
        else:
            psi_cw = psi
        return psi, psi_cw
    return Bound(0.0, 0.0), Bound(0.0, 0.0)


def demote_to_growth(cert: Certification, names, *, reason: str,
                     options: CertifyOptions = CertifyOptions()) -> Certification:
    """The same certification with the subsystems ``names`` (and every copy sharing their structural key)
    moved to the growth-bound relation, ``reason`` recorded; small gain re-run over the rest.

    Sound for any subset: a δ-ISS certificate is never *needed* — the growth relation uses none, and
    the certified subsystems keep theirs, with the demoted ones entering as bounded disturbances over
    their X' (robust coupling, module docstring).  The pipeline uses it when the bisimulation's grids
    (η from Cor. 1) would not fit the memory budget while a feedback-refinement abstraction would.
    """
    from dataclasses import replace as _replace

    keys = {cert[n].key for n in names}
    subs = tuple(_replace(x, certificate=None, relation="growth", reason=reason, psi=Bound(0.0, 0.0),
                          psi_cw=Bound(0.0, 0.0)) if x.key in keys else x for x in cert.subsystems)
    sg = _small_gain_certified(cert.network, subs, options)
    stats = {**cert.stats, "growth": sum(x.growth for x in subs), "demoted": sorted(keys)}
    return Certification(cert.network, subs, sg, stats)


def _small_gain_certified(network: Network, subs, options: CertifyOptions) -> SmallGain:
    """Thm. 3 over the certified subsystems and the edges among them (module docstring: a growth
    subsystem's state is a bounded disturbance over its X' to its neighbours, robust coupling)."""
    keep = np.array([x.certificate is not None for x in subs], bool)
    idx = np.flatnonzero(keep)
    c = [subs[i].certificate for i in idx]
    lam = np.array([x.lam for x in c], float)
    if options.c_alpha == "alpha":
        ca_ = np.array([x.alpha_lo for x in c], float)
    else:
        ca_ = np.full(len(c), float(options.c_alpha))
    edges = network.edges()
    new = np.full(len(subs), -1, np.int64)
    new[idx] = np.arange(idx.size)
    if edges.size:
        edges = edges[keep[edges[:, 0]] & keep[edges[:, 1]]]
        edges = new[edges]
    return small_gain([network.names[i] for i in idx], lam, ca_, np.array([x.sigma_d for x in c], float), edges)


def _renamed(cert: Certificate, name: str) -> Certificate:
    """The class's certificate under a copy's name: a shallow copy (the arrays are shared and read-only
    in use); ``dataclasses.replace`` would re-run the constructor, 50 µs × 10⁵ copies."""
    new = object.__new__(type(cert))
    new.__dict__.update(cert.__dict__)
    object.__setattr__(new, "name", name)
    return new
