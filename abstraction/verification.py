r"""Static verification of a network's controllers over *every* controlled pair, and sampled falsification.

Simulation only demonstrates; the guarantee is a property of each (state, input) pair the controllers
can use (DESIGN.md, "Refinement and the closed loop").  :func:`static_check` tests, for every
distinct subsystem, every pair ``(x̂, choice[x̂])`` on the winning domain (reach phase) and every pair
``(x̂, safe_choice[x̂])`` on the invariant (safety phase):

1. *combinatorics* — the stored post is valid and inside the grid; in the reach phase it lies in the
   winning set with strictly fewer steps to go, in the safety phase in the invariant; a state with 0
   steps (and every abstract target state of the invariant) has its relation set inside the target;
2. *posts* — the stored post box contains every grid point within η of the abstract flow set,
   computed here and not by :mod:`abstraction.transitions`:  for affine f the exact centre
   ``Φx̂ + Γ_u û + Γ_w w_c + g_c`` from :func:`designer.linear.flow_operators` and the coupling's
   spread — ``|Γ_w| w_r`` over the neighbours' grid hull (grid coupling) or a rigorous upper bound of
   ``∫₀^τ|e^{As}E|ds · w_r`` over W' (robust coupling; per piece the exact integral where the
   integrand provably keeps its sign, a tent bound where it may cross zero) — plus ``|Φ|η`` for the
   growth relation.  For nonlinear f it is a necessary, sampled test (the centre's RK4 successors for
   the corners and centre of the coupling box);
3. *tubes* — the continuous trajectory between samples stays in the safe set ∩ X'.  Affine f: from any
   real state in the relation set ``{V(x, x̂) ≤ αε}`` (its exact box hull, ``ρ_k(t) = αε‖P^{-1/2}
   Φ(t)ᵀe_k‖``), under û and any measurable w(·) in W', the state at time t lies in the box
   ``c(t) ± (ρ(t) + r_w(t))``.  Between sub-samples t_j, t_{j+1} each face of that box moves at most
   ``L_j = e^{|A|h}(|Φ(t_j)f(x̂,û,w_c)| + |A|ρ(t_j) + |Φ(t_j)E|w_r)`` per unit time
   (``|e^{Aσ}| ≤ e^{|A|σ}``, ``Φ(t) = Φ(σ)Φ(t_j)``), so the hull of the two boxes inflated by
   ``L_j h/2`` encloses the tube on the sub-interval — a bound independent of
   :mod:`abstraction.intersample` (which uses ``χ_û τ/K`` around each sub-sample box).  Sub-samples
   start at 16 per period and are refined ×4 only for the pairs that fail, up to 4096.  Nonlinear f:
   a necessary, sampled test independent of the Euler-enclosure tube that admitted the pair — RK4
   trajectories from the centre and the axis extremes of the relation set's box under constant w at the
   corners of W', every sub-step in the safe set ∩ X';
4. *relation* (affine, a check of the design rather than of a pair) — from a related pair the real and
   the abstract flow keep ``V ≤ ‖P^{1/2}ΦP^{-1/2}‖₂ αε`` (plus, for grid coupling, the coupling
   mismatch ``∫‖P^{1/2}e^{A(τ−s)}E diag(ε̃ + χ̃ s)‖_{∞→2} ds``), and the nearest grid point adds at most
   ``max_{v∈{±1}ⁿ}‖P^{1/2}(η∘v)‖``; the sum must stay ≤ αε.  The real input is û itself in the closed
   loop (no ω term).

*Growth-bound subsystems* (the certification's relation, not the abstraction's record of it): the
relation set is the cell x̂ ± η, so the target check uses the cell, the posts add ``|Φ|η`` (affine,
exact) or the cell's corners (nonlinear, sampled), the affine tube starts from the cell (box hull
``|Φ(t)|η``, exact for a box) and there is no Lyapunov relation to check (feedback refinement: the
posts are the whole guarantee).  :func:`falsify` samples real states in the cell (half on its
vertices) and requires the successor's cell to be a stored post cell.

Everything is vectorized over pairs (chunks bound the memory); the only Python loops run over
subsystems, step levels, sub-sample refinements and corners of an index box.

:func:`falsify` samples the same guarantees on the real ODE: related real states (half on the
relation's edge), controlled pairs (half next to the unsafe set), piecewise-constant neighbour
signals in W' (half bang-bang); the successor must have a related stored post point, the abstract
centre's successor must snap into the post, and dense-time states must be safe.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import expm

from designer.integrate import rk4
from designer.linear import flow_operators
from designer.spec import BoxSet, Complement, Intersection, Polytope, Set, Union

from .grid import Grid
from .specs import game_pairs

__all__ = ["margin", "SubsystemCheck", "StaticCheck", "static_check", "start_clearance", "Falsification",
           "falsify"]

CHUNK = 1 << 16               # pairs per vectorised pass of the static check (memory, not results)
MAX_TUBE_SUBSTEPS = 4096      # the static check's finest tube sub-division
# (pair, sub-sample) rows per pass of the affine tube test: its dozen (rows, n) temporaries then stay
# in a core's L2 cache (2¹⁵ rows × 2 states × 8 B = 0.5 MiB each).  At 2¹⁹ they streamed from memory:
# the static check of the heterogeneous benchmark's 1.2·10⁶ pairs took 4.4–4.6 s, 2.85 s at 2¹⁵ (the
# same bits), and two workers checking at once contended for the memory bus.  ≥ 7 pairs per pass up
# to MAX_TUBE_SUBSTEPS sub-samples.
TUBE_CHUNK = 1 << 15

_TOL = 1e-9          # index units: a grid point this close to a post's bound counts as on the lenient side
_MAX_FAIL = 8        # readable failure lines kept


# ---------------------------------------------------------------------------------------------------
# signed ∞-clearance of boxes with respect to a set
def margin(s: Set, x, r=0.0) -> np.ndarray:
    """Signed ∞-clearance of the boxes ``x ± r`` from the complement of ``s``, row-wise.

    The largest δ with ``s.contains_ball(x, r + δ)`` (≥ 0: the box is inside with that room); negative:
    the box sticks out.  Exact (w.r.t. the set's own ball tests) for boxes, polytopes and their
    complements, intersections and unions; other sets by bisection on ``contains_ball``, which errs
    low (never reports room that is not there).
    """
    x = np.atleast_2d(np.asarray(x, float))
    r = np.broadcast_to(np.asarray(r, float), x.shape)
    if isinstance(s, BoxSet):
        return _rowmin(np.minimum(x - r - s.lower, s.upper - x - r))
    if isinstance(s, Polytope):
        nrm = np.abs(s.A).sum(axis=1)
        return _rowmin((s.b - x @ s.A.T - r @ np.abs(s.A).T) / nrm)
    if isinstance(s, Complement):
        return _gap(s.inner, x, r)
    if isinstance(s, Intersection):
        return np.minimum.reduce([margin(p, x, r) for p in s.parts])
    if isinstance(s, Union):
        return np.maximum.reduce([margin(p, x, r) for p in s.parts])
    return _bisect(lambda d: s.contains_ball(x, r + d[:, None]), x.shape[0], inside=s.contains_ball(x, r))


def box_form(s: Set):
    """``s`` as ``(lo, hi, holes)`` — the box [lo, hi] minus the boxes ``holes`` (a list of
    ``(lo_k, hi_k)``) — when it is a BoxSet, a Complement(BoxSet) inside some box, or an
    Intersection of those (nested intersections flattened); else None.

    Then ``margin(s, x)`` is exactly (bit for bit: only min/max of the same differences)
    ``min(rowmin(min(x − lo, hi − x)), min_k rowmax(max(lo_k − x, x − hi_k)))``, which
    :class:`abstraction.closedloop._Integrator` evaluates on the whole network's state at once,
    without a per-class gather or the recursion of :func:`margin`.
    """
    parts = list(s.parts) if isinstance(s, Intersection) else [s]
    n = s.dim
    lo, hi, holes = np.full(n, -np.inf), np.full(n, np.inf), []
    while parts:
        p = parts.pop()
        if isinstance(p, Intersection):
            parts.extend(p.parts)
        elif isinstance(p, BoxSet):              # box ∩ box: the componentwise max of lowers, min of uppers
            lo, hi = np.maximum(lo, p.lower), np.minimum(hi, p.upper)
        elif isinstance(p, Complement) and isinstance(p.inner, BoxSet):
            holes.append((p.inner.lower, p.inner.upper))
        else:
            return None
    return lo, hi, holes


def box_margin(form, x: np.ndarray, r: np.ndarray) -> np.ndarray:
    """:func:`margin` of the boxes ``x ± r (k, n)`` for a region in :func:`box_form` ``form``, bit for
    bit, with one ``x − r`` for all parts instead of the recursion's one per part: the box part is
    ``(x − r) − lo`` and ``(hi − x) − r`` (lo/hi merged by max/min, which commute with the rounded,
    monotone subtraction), each hole ``max((lo_k − x) − r, (x − r) − hi_k)`` row-wise, as in :func:`_gap`.
    The static check's tube test spent 1.9 of 5.3 s in :func:`margin` (16 subsystems, 1.2·10⁶ pairs ×
    16 sub-samples)."""
    lo, hi, holes = form
    xr = x - r
    d = xr - lo
    e = hi - x
    np.subtract(e, r, out=e)
    np.minimum(d, e, out=d)
    out = _rowmin(d)
    for hlo, hhi in holes:
        np.subtract(hlo, x, out=d)
        np.subtract(d, r, out=d)
        np.subtract(xr, hhi, out=e)
        np.maximum(d, e, out=d)
        np.minimum(out, _rowmax(d), out=out)
    return out


def _rowmin(d: np.ndarray) -> np.ndarray:
    """Row-wise min of a (k, n) array with small n (column by column: numpy's axis=1 reduction is slow
    for short rows, and these run on every dense-time state of a simulation)."""
    out = d[:, 0].copy()
    for j in range(1, d.shape[1]):
        np.minimum(out, d[:, j], out=out)
    return out


def _rowmax(d: np.ndarray) -> np.ndarray:
    out = d[:, 0].copy()
    for j in range(1, d.shape[1]):
        np.maximum(out, d[:, j], out=out)
    return out


def _gap(s: Set, x: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Largest δ with ``not s.intersects_ball(x, r + δ)``: the ∞-distance from the box to ``s``."""
    if isinstance(s, BoxSet):
        return _rowmax(np.maximum(s.lower - x - r, x - r - s.upper))
    if isinstance(s, Polytope):
        nrm = np.abs(s.A).sum(axis=1)
        return _rowmax((x @ s.A.T - r @ np.abs(s.A).T - s.b) / nrm)
    if isinstance(s, Complement):
        return margin(s.inner, x, r)
    if isinstance(s, Intersection):   # intersects = AND of the parts' tests: apart as soon as one part is
        return np.maximum.reduce([_gap(p, x, r) for p in s.parts])
    if isinstance(s, Union):
        return np.minimum.reduce([_gap(p, x, r) for p in s.parts])
    return _bisect(lambda d: ~s.intersects_ball(x, r + d[:, None]), x.shape[0], inside=~s.intersects_ball(x, r))


def _bisect(ok, k: int, *, inside: np.ndarray, iters: int = 48) -> np.ndarray:
    """Largest δ ≥ 0 with ``ok(δ)`` where ``ok(0)`` holds (``inside``), else 0 (sign unknown: −0 room)."""
    lo = np.zeros(k)
    hi = np.ones(k)
    for _ in range(60):                     # bracket: double until the test fails
        grow = inside & ok(hi)
        if not grow.any():
            break
        lo = np.where(grow, hi, lo)
        hi = np.where(grow, 2 * hi, hi)
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        g = ok(mid)
        lo = np.where(g, mid, lo)
        hi = np.where(g, hi, mid)
    return np.where(inside, lo, -0.0)


# ---------------------------------------------------------------------------------------------------
# flows and integrals (independent of transitions.py / intersample.py)
def _powers(F: np.ndarray, K: int) -> np.ndarray:
    """``F^j`` for j = 0..K, by doubling (log K batched matmuls instead of K)."""
    out = np.eye(F.shape[0])[None]
    P = F
    while out.shape[0] < K + 1:
        out = np.concatenate([out, out @ P], axis=0)
        P = P @ P
    return out[:K + 1]


def _abs_integral_upper(A: np.ndarray, E: np.ndarray, tau: float, pieces: int) -> np.ndarray:
    """Rigorous upper bounds of ``∫₀^{s_i}|e^{As}E| ds`` at ``s_i = iτ/pieces``, shape ``(pieces+1, n, p)``.

    On a piece [a, a+δ] with g(s) = e^{As}E: ``|g(s) − g(a)| ≤ D(s−a)``, ``D = |A|e^{|A|δ}|g(a)|``.
    Where g(a) + g(a+δ) keeps its sign with room ``> Dδ`` the entry cannot vanish on the piece and
    ``∫|g| = |∫g|``, exact from the matrix exponential; elsewhere the tent bound
    ``δ(|g(a)| + |g(a+δ)|)/2 + Dδ²/4``.
    """
    n, p = E.shape
    d = tau / pieces
    Phi_d, Gam_d = flow_operators(A, np.eye(n), d)            # e^{Aδ}, ∫₀^δ e^{As}ds
    stack = _powers(Phi_d, pieces)                              # e^{A s_i}
    g = stack @ E                                               # (pieces+1, n, p)
    exact = np.abs(stack[:-1] @ Gam_d @ E)                      # |∫_{s_i}^{s_i+δ} g|, (Gamma commutes with Phi)
    D = (np.abs(A) @ expm(np.abs(A) * d)) @ np.abs(g[:-1])
    ga, gb = g[:-1], g[1:]
    sure = (np.sign(ga) == np.sign(gb)) & (np.abs(ga + gb) > D * d)
    tent = d * (np.abs(ga) + np.abs(gb)) / 2 + D * d * d / 4
    piece = np.where(sure, exact, tent)
    return np.concatenate([np.zeros((1, n, p)), np.cumsum(piece, axis=0)], axis=0)


def _coupling_boxes(net, design, members, name: str):
    """Real w box W' (the neighbours' X') and the abstraction's ŵ box for the design's coupling mode.

    Grid coupling: ŵ ranges over the neighbours' grid points on the coupled components, hull over every
    member of the group (the members share one abstraction), recomputed here from the design's η.
    """
    s = net[name]
    if not s.p:
        z = np.zeros(0)
        return z, z, z, z
    W = net.W(name)
    if design.coupling == "robust":
        return W.lower, W.upper, W.lower, W.upper
    lo = np.full(s.p, np.inf)
    hi = np.full(s.p, -np.inf)
    for i in members:
        for k, (j, c) in enumerate(net.couplings[net.names[i]]):
            jj = net.index(j)
            g = Grid.from_box(net[j].X.lower, net[j].X.upper, design.eta[jj])
            lo[k] = min(lo[k], g.first[c])
            hi[k] = max(hi[k], g.last[c])
    return W.lower, W.upper, lo, hi


def _decode(ab, s: np.ndarray, u: np.ndarray):
    """Absolute post index boxes of pairs (s, u) read from the stored arrays (not via Abstraction.post_box)."""
    shape = np.array(ab.states.shape)
    multi = np.stack(np.unravel_index(s, ab.states.shape), -1)
    dep = ~ab.relative
    if dep.any():
        sl = np.ravel_multi_index(tuple(multi[:, dep].T), tuple(shape[dep]))
    else:
        sl = np.zeros(s.size, np.int64)
    lo = ab.lo[sl, u].astype(np.int64)
    hi = ab.hi[sl, u].astype(np.int64)
    lo[:, ab.relative] += multi[:, ab.relative]
    hi[:, ab.relative] += multi[:, ab.relative]
    ok = ab.valid[sl, u] & np.all((lo >= 0) & (hi <= shape - 1) & (lo <= hi), axis=1)
    return lo, hi, ok


class _Table:
    """Summed-area table of a mask on the grid: number of mask states in index boxes, 2ⁿ gathers each."""

    def __init__(self, mask: np.ndarray, shape):
        # the zero-padded table summed in place, in int32 where the counts fit: half the memory traffic
        # of int64 sums and a padded copy (2.2 → 1.4 ms for 501² cells; the reach test builds one
        # table per step level, ≈ 60 per subsystem)
        n = len(shape)
        ps = tuple(int(k) + 1 for k in shape)
        T = np.zeros(ps, np.int32 if int(np.prod(ps)) < 2**31 else np.int64)
        T[(slice(1, None),) * n] = np.asarray(mask, bool).reshape(shape)
        for k in range(n):
            np.cumsum(T, axis=k, out=T)
        self.T = T.ravel()
        self.strides = np.array([int(np.prod(ps[k + 1:])) for k in range(n)], np.int64)
        self.n = n

    def count(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        out = np.zeros(lo.shape[0], np.int64)
        for b in range(2 ** self.n):
            bits = (b >> np.arange(self.n)) & 1
            corner = np.where(bits == 1, hi + 1, lo)
            sign = -1 if (self.n - bits.sum()) % 2 else 1
            out += sign * self.T[corner @ self.strides]
        return out


DIRECT_BOX_CELLS = 1.0   # box tests by visiting cells while they hold ≤ this × (levels × grid cells)


def _box_tests(shape, inv, winning, steps, lo, hi, vol, ok, safe, reach, lev):
    """The reach-avoid controller's two box tests, per pair: ``(invariant failed, reach failed)``.

    * invariant: a safety-phase pair (``safe``) whose post box has a cell outside ``inv``;
    * reach: a reach pair of step level L (``lev``) whose post box has a cell outside
      ``winning ∩ {0 ≤ steps < L}`` — every successor is strictly closer to the target.

    Two exact methods.  Visiting every cell of every post box (:data:`abstraction._kernels.box_extrema`:
    the box's largest step, its smallest invariant bit) touches Σ vol cells once.  Summed-area tables
    (:class:`_Table`) answer a box in 2ⁿ reads, but need a table of the whole grid per step level: 148
    tables of 1.78·10⁶ cells for one subsystem at η = 0.003, 0.49 of its 1.58 s check, and memory
    traffic that made two concurrent checks each 33 % slower.  The cells are visited while they are
    fewer than the tables' cells (``DIRECT_BOX_CELLS``), the tables used beyond (huge posts); a test
    checks that both give the same answers.
    """
    levels = np.unique(lev[reach])
    S = int(np.prod(shape))
    if float(vol[ok].sum()) <= DIRECT_BOX_CELLS * max(1, levels.size) * S:
        from ._kernels import _strides, box_extrema

        far = np.iinfo(np.int32).max   # not winning: never closer than any level
        key_max = np.where(winning & (steps >= 0), steps, far).astype(np.int32)
        key_min = np.ascontiguousarray(inv, bool).view(np.uint8)
        bmax, bmin = np.empty(lo.shape[0], np.int64), np.empty(lo.shape[0], np.int64)
        box_extrema(key_max, key_min, _strides(shape), np.ascontiguousarray(lo, np.int64),
                    np.ascontiguousarray(hi, np.int64), bmax, bmin, np.empty(len(shape), np.int64))
        return safe & ok & (bmin == 0), reach & ok & (bmax >= lev)
    f_inv = safe & ok & (_Table(inv, shape).count(lo, hi) != vol)
    f_reach = np.zeros(lo.shape[0], bool)
    for L in levels:
        sel = np.flatnonzero(reach & (lev == L) & ok)
        tab = _Table(winning & (steps >= 0) & (steps < L), shape)
        f_reach[sel] = tab.count(lo[sel], hi[sel]) != vol[sel]
    return f_inv, f_reach


def _rank_moves(ab, rank: np.ndarray, choice: np.ndarray):
    """Reach-and-stay's rank certificate (:func:`abstraction.games.solve_reach_stay`), per state with a
    rank: is the chosen pair a *stay* move (some successor has the state's own rank — then the state must
    be in R and the tube in R ∩ B), and does it break the certificate (a successor of higher rank, or
    outside the ranked set)?  Ranks never increase and drop on every other move, so a play makes
    finitely many non-stay moves and then stays in R — which is what ◇□R needs.  Returns
    ``(stay (S,), bad (S,))``."""
    S = rank.size
    stay, bad = np.zeros(S, bool), np.zeros(S, bool)
    xs = np.flatnonzero((rank >= 0) & (choice >= 0))
    if xs.size == 0:
        return stay, bad
    lo, hi, ok = _decode(ab, xs, choice[xs].astype(np.int64))
    lo, hi = np.where(ok[:, None], lo, 0), np.where(ok[:, None], hi, 0)
    vol = np.prod(hi - lo + 1, axis=1)
    shape = ab.states.shape
    tables: dict = {}

    def below(t):   # the table of the ranked cells of rank < t (rank ≤ L is rank < L + 1: built once each)
        if t not in tables:
            tables[t] = _Table((rank >= 0) & (rank < t), shape)
        return tables[t]

    for L in np.unique(rank[xs]):
        sel = np.flatnonzero(rank[xs] == L)
        lower = below(L).count(lo[sel], hi[sel]) == vol[sel]
        within = below(L + 1).count(lo[sel], hi[sel]) == vol[sel]
        tables.pop(L, None)     # the next level asks for L + 1 and L + 2 only
        stay[xs[sel]] = ~lower
        bad[xs[sel]] = ~within | ~ok[sel]
    return stay, bad


# ---------------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class SubsystemCheck:
    """Result of the static check of one distinct subsystem (its copies share it)."""

    name: str
    pairs_checked: int
    pairs_ok: int
    reach_pairs: int
    safety_pairs: int
    failed: dict                       # failure kind -> number of pairs
    min_tube_clearance: float          # certified ∞-clearance of every tube from the unsafe set
    relation_ratio: float | None       # worst V'/(αε) after one period and snapping (None: not checked)
    methods: dict                      # how posts / tubes / relation were checked
    failures: tuple[str, ...] = ()
    clearance: np.ndarray | None = field(default=None, repr=False)  # per winning state: its first pair's

    @property
    def ok(self) -> bool:
        return self.pairs_ok == self.pairs_checked and (self.relation_ratio is None or self.relation_ratio <= 1.0)

    def to_dict(self) -> dict:
        return {"name": self.name, "ok": self.ok, "pairs_checked": self.pairs_checked, "pairs_ok": self.pairs_ok,
                "reach_pairs": self.reach_pairs, "safety_pairs": self.safety_pairs, "failed": dict(self.failed),
                "min_tube_clearance": self.min_tube_clearance, "relation_ratio": self.relation_ratio,
                "methods": dict(self.methods), "failures": list(self.failures)}


@dataclass(frozen=True, eq=False)
class StaticCheck:
    """Static verification of every controlled (state, input) pair of a network's controllers."""

    ok: bool
    pairs_checked: int
    pairs_ok: int
    subsystems: tuple[SubsystemCheck, ...]
    failures: tuple[str, ...]          # the first failures, readable
    min_tube_clearance: float
    relation_ratio: float | None
    seconds: float

    @property
    def status(self) -> str:
        head = f"static check: {self.pairs_ok} of {self.pairs_checked} pairs"
        rel = "" if self.relation_ratio is None else f", relation ≤ {self.relation_ratio:.4f}·αε"
        if self.ok:
            sampled = [sc.name for sc in self.subsystems if sc.methods.get("posts", "").startswith("sampled")]
            how = f" (sampled for nonlinear {', '.join(sampled)})" if sampled else ""
            return (f"{head} (posts winning with fewer steps / invariant and ⊇ the flow + η{how}, tubes safe "
                    f"with clearance ≥ {self.min_tube_clearance:.4f}{rel})")
        kinds: dict[str, int] = {}
        for sc in self.subsystems:
            for k, v in sc.failed.items():
                kinds[k] = kinds.get(k, 0) + v
        what = ", ".join(f"{k} {v}" for k, v in kinds.items() if v)
        bad_rel = [sc.name for sc in self.subsystems if sc.relation_ratio is not None and sc.relation_ratio > 1]
        if bad_rel:
            what += (", " if what else "") + f"relation breaks for {', '.join(bad_rel)}"
        first = f"; first: {self.failures[0]}" if self.failures else ""
        return f"{head} — FAILED ({what}){first}"

    def to_dict(self) -> dict:
        return {"ok": self.ok, "status": self.status, "pairs_checked": self.pairs_checked, "pairs_ok": self.pairs_ok,
                "min_tube_clearance": self.min_tube_clearance, "relation_ratio": self.relation_ratio,
                "failures": list(self.failures), "seconds": self.seconds,
                "subsystems": {sc.name: sc.to_dict() for sc in self.subsystems}}


def _pairs(ctrl, M: int):
    """The controlled pairs, deduplicated: states, inputs (−1: none), reach role, safety role."""
    win, steps = ctrl.winning, ctrl.steps
    rs = np.flatnonzero(win & (steps > 0))
    inv = ctrl.invariant if ctrl.invariant is not None else win
    sc = ctrl.safe_choice if ctrl.safe_choice is not None else ctrl.choice
    ss = np.flatnonzero(inv | (win & (steps == 0)))
    ui = np.concatenate([ctrl.choice[rs], sc[ss]]).astype(np.int64)
    ui = np.where((ui < 0) | (ui >= M), -1, ui)          # keyed as M + 1 slots so that −1 cannot collide
    keys = np.concatenate([rs, ss]).astype(np.int64) * (M + 1) + ui + 1
    role = np.concatenate([np.ones(rs.size, np.int8), np.full(ss.size, 2, np.int8)])
    uk, inv_idx = np.unique(keys, return_inverse=True)
    flags = np.zeros(uk.size, np.int8)
    np.bitwise_or.at(flags, inv_idx, role)
    return uk // (M + 1), uk % (M + 1) - 1, (flags & 1) > 0, (flags & 2) > 0


def _safe_region(spec, X) -> Set:
    """B ∩ X' of any spec type (X' alone where it has no safe set)."""
    safe = getattr(spec, "safe", None)
    box = BoxSet(X.lower, X.upper)
    return box if safe is None else safe & box


def _rho0(cert, eps: float) -> np.ndarray:
    """Box hull radius of the relation set {V(x, x̂) ≤ αε}: αε·sqrt(diag P⁻¹)."""
    return cert.alpha_lo * eps * np.sqrt(np.diag(np.linalg.inv(cert.P)))


def _affine_posts(sysm, grid: Grid, growth: bool, X: np.ndarray, U: np.ndarray, wbox, tau, robust_gain):
    """Required index boxes (grid points within η of the exact flow set) for pairs (X, U); ``growth``: of
    the whole cell (the certification's relation, not the abstraction's own record of it)."""
    A, B, E, c0 = sysm.affine_matrices
    m, p = sysm.m, sysm.p
    Phi, G = flow_operators(A, np.hstack([B, E, c0[:, None]]), tau)
    wl, wu = wbox
    wc, wr = 0.5 * (wl + wu), 0.5 * (wu - wl)
    c = X @ Phi.T + U @ G[:, :m].T + G[:, m:m + p] @ wc + G[:, -1]
    r = (robust_gain if robust_gain is not None else np.abs(G[:, m:m + p])) @ wr
    if growth:
        r = r + np.abs(Phi) @ grid.eta
    a = (c - r - grid.eta - grid.first) / grid.spacing
    b = (c + r + grid.eta - grid.first) / grid.spacing
    return np.ceil(a + _TOL).astype(np.int64), np.floor(b - _TOL).astype(np.int64)


def _rk4_runner(sysm):
    """``run(X, U, W, tau, steps) -> X(τ)``, RK4 with U and W held constant: the fused compiled kernel
    of f (:func:`abstraction._codegen.rk4_rows`: the arithmetic of :func:`designer.integrate.rk4`, in
    its order, with the state in registers — 10–17× the numpy form's speed on 2-D polynomial and
    trigonometric fields, and the same bits) when numba is installed and f compiles, else numpy."""
    from ._codegen import compile_system, rk4_rows

    kern = compile_system(sysm, "rk4")
    if kern is None:
        return lambda X, U, W, tau, steps: rk4(sysm.fn_batch, X, U, W, tau, steps)

    return lambda X, U, W, tau, steps: rk4_rows(kern, X, U, W, tau / steps, steps)


def _sampled_posts(sysm, grid: Grid, growth: bool, X, U, wbox, tau):
    """Nonlinear f: index boxes that the post must contain, from RK4 successors of the centre (and of the
    cell's corners for the growth relation) under constant w at the corners and centre of the ŵ box."""
    wl, wu = wbox
    p, n = sysm.p, sysm.n
    wpts = [0.5 * (wl + wu)]
    if p:
        bits = (np.arange(2 ** p)[:, None] >> np.arange(p)) & 1
        wpts += list(np.where(bits == 1, wu, wl))
    offs = [np.zeros(n)]
    if growth:
        bits = (np.arange(2 ** n)[:, None] >> np.arange(n)) & 1
        offs += list(np.where(bits == 1, grid.eta, -grid.eta))
    lo = np.full(X.shape, np.inf)
    hi = np.full(X.shape, -np.inf)
    run = _rk4_runner(sysm)
    for w in wpts:
        for o in offs:
            Y = run(X + o, U, np.broadcast_to(w, (X.shape[0], p)), tau, 40)
            lo = np.minimum(lo, Y)
            hi = np.maximum(hi, Y)
    a = (lo - grid.eta - grid.first) / grid.spacing
    b = (hi + grid.eta - grid.first) / grid.spacing
    # a successor that blew up (±inf, NaN) must fail the containment test: casting it to int64 is
    # platform-defined (INT64_MIN on x86, where +inf then passed "hi ≥ b"), so it gets the widest box
    big = np.iinfo(np.int64)
    bad = ~(np.isfinite(a) & np.isfinite(b))
    a = np.where(bad, 0.0, a)
    b = np.where(bad, 0.0, b)
    # RK4 with 40 steps is accurate to far below 1e-6 of a cell: leave that much as numerical slack
    rl = np.where(bad, big.min, np.ceil(a + 1e-6).astype(np.int64))
    rh = np.where(bad, big.max, np.floor(b - 1e-6).astype(np.int64))
    return rl, rh


def _sampled_tubes(sysm, region: Set, X: np.ndarray, U: np.ndarray, rho0: np.ndarray, W_lo, W_hi, tau: float,
                   steps: int = 32, chunk: int = 1 << 15):
    """Nonlinear f: RK4 trajectories of every pair from the centre and the 2n axis extremes of the relation
    set's box ``x̂ ± ρ₀``, under constant w at the corners of W' (at most 4, else the centre and the two
    extreme corners), sampled at ``steps`` sub-steps.  Returns (fail, clearance): a pair fails when a
    sampled state leaves ``region``; the clearance is the smallest sampled margin.  A necessary test —
    the sound per-pair tube is :mod:`abstraction.intersample`'s; this one is computed independently of it
    (RK4, no enclosure) and catches an enclosure that is too small."""
    n, p = sysm.n, sysm.p
    offs = [np.zeros(n)] + [sgn * rho0[k] * np.eye(n)[k] for k in range(n) for sgn in (-1.0, 1.0)]
    if p and 2 ** p <= 4:
        bits = (np.arange(2 ** p)[:, None] >> np.arange(p)) & 1
        wpts = list(np.where(bits == 1, W_hi, W_lo))
    elif p:
        wpts = [0.5 * (W_lo + W_hi), W_lo, W_hi]
    else:
        wpts = [np.zeros(0)]
    from ._codegen import compile_system, rk4_margin

    P = X.shape[0]
    clear = np.full(P, np.inf)
    form = box_form(region)    # a box minus boxes: the same margins in one pass (box_margin), not the recursion
    # compiled f and a box-form region: RK4 and the margin after each step fused in one kernel (the
    # trajectory stays in registers; 32 kernel calls and 32 numpy margins per chunk before, 13 of a
    # Duffing pair's 28 s); else one RK4 step at a time and the margin in numpy — the same numbers
    kern = compile_system(sysm, "rk4") if form is not None else None
    run = _rk4_runner(sysm) if kern is None else None
    room = (lambda Y: box_margin(form, Y, 0.0)) if form is not None else (lambda Y: margin(region, Y))
    for a in range(0, P, chunk):
        sl = slice(a, a + chunk)
        k = X[sl].shape[0]
        starts = np.concatenate([X[sl] + o for o in offs])                     # (k·(2n+1), n)
        Us = np.tile(U[sl], (len(offs), 1))
        for w in wpts:
            # contiguous once, not copied by each of the steps' kernel calls
            Ws = np.ascontiguousarray(np.broadcast_to(w, (starts.shape[0], p)), float)
            if kern is not None:
                low = rk4_margin(kern, starts, Us, Ws, tau / steps, steps, form)
            else:
                low = room(starts)
                Y = starts
                for _ in range(steps):            # one RK4 step of τ/steps at a time: the margin after each
                    Y = run(Y, Us, Ws, tau / steps, 1)
                    np.minimum(low, room(Y), out=low)
                # a trajectory that blew up (NaN) is outside every region: NaN < 0 is False, so it would
                # have passed (np.minimum keeps the NaN, as the fused kernel's −inf is kept)
                low[np.isnan(low)] = -np.inf
            per = low.reshape(len(offs), k).min(0)
            clear[sl] = np.minimum(clear[sl], per)
    fail = clear < 0
    return fail, clear


class _AffineTube:
    """Sub-sample constants of the tube enclosure for one affine subsystem, cached per resolution K."""

    def __init__(self, sysm, U: np.ndarray, tau: float, cert, eps: float, W_lo, W_hi, cell=None):
        self.A, self.B, self.E, self.c0 = sysm.affine_matrices
        self.n, self.m, self.p = sysm.n, sysm.m, sysm.p
        self.U, self.tau = U, tau
        # the start set: the relation set {V ≤ αε} (its box hull along the flow: αε‖P^{-1/2}Φ(t)ᵀe_k‖), or
        # for the growth relation the whole cell x̂ ± η (box hull |Φ(t)|η, exact for a box)
        self.cell = None if cell is None else np.asarray(cell, float)
        self.Pinv = None if cert is None else np.linalg.inv(cert.P)
        self.aeps = None if cert is None else cert.alpha_lo * eps
        self.wc = 0.5 * (W_lo + W_hi)
        self.wr = 0.5 * (W_hi - W_lo)
        self._cache: dict[int, tuple] = {}

    def constants(self, K: int):
        if K in self._cache:
            return self._cache[K]
        A, B, E, c0, n, m, p = self.A, self.B, self.E, self.c0, self.n, self.m, self.p
        h = self.tau / K
        q = m + p + 1
        aug = np.zeros((n + q, n + q))
        aug[:n, :n] = A
        aug[:n, n:] = np.hstack([B, E, c0[:, None]])
        F = _powers(expm(aug * h), K)                                   # exact flows at t_j = jh
        Phi, G = F[:, :n, :n], F[:, :n, n:]
        if self.cell is not None:
            rho = np.abs(Phi) @ self.cell
        else:
            rho = self.aeps * np.sqrt(np.einsum("jkl,lm,jkm->jk", Phi, self.Pinv, Phi))
        Q = max(1, -(-256 // K))                                        # ≥ 256 integration pieces per period
        rw = (_abs_integral_upper(A, E, self.tau, K * Q)[::Q] @ self.wr) if p else np.zeros((K + 1, n))
        Eh = expm(np.abs(A) * h)
        L_rest = rho[:-1] @ (np.abs(A) @ Eh).T
        if p:
            L_rest = L_rest + (np.abs(Phi[:-1] @ E) @ self.wr) @ Eh.T
        uterm = (np.einsum("jkl,ml->mjk", G[:, :, :m], self.U) + (G[:, :, m:m + p] @ self.wc)[None]
                 + G[:, :, -1][None])                                   # (M, K+1, n)
        out = (Phi, rho + rw, Eh, L_rest, uterm, h)
        self._cache[K] = out
        return out

    def check(self, region: Set, X: np.ndarray, ui: np.ndarray, K: int, chunk: int = TUBE_CHUNK):
        """``ok (P,)`` and certified clearance ``(P,)`` of the tubes of pairs (X, U[ui]) at K sub-samples,
        ``chunk`` (pair, sub-sample) rows per pass: the same bits for any pass of ≥ 2 pairs (each row
        is computed alone; one pair per pass would take BLAS's matrix-vector path)."""
        Phi, R, Eh, L_rest, uterm, h = self.constants(K)
        form = box_form(region)
        PhiM = Phi.transpose(2, 0, 1).reshape(self.n, -1)                  # x @ PhiM = (Φ(t_j)x)_j, one BLAS call
        P = X.shape[0]
        ok = np.zeros(P, bool)
        clear = np.full(P, -np.inf)
        step = max(1, chunk // (K + 1))
        for a in range(0, P, step):
            x, u = X[a:a + step], ui[a:a + step]
            v0 = x @ self.A.T + self.U[u] @ self.B.T + self.E @ self.wc + self.c0
            C = (x @ PhiM).reshape(-1, K + 1, self.n) + uterm[u]            # (P, K+1, n) centres
            L = np.abs((v0 @ PhiM).reshape(-1, K + 1, self.n)[:, :-1]) @ Eh.T + L_rest[None]
            # the same operations in the same order as min(C_j − R_j, C_j+1 − R_j+1) − ½hL etc., with
            # four (P, K, n) temporaries reused in place instead of a dozen fresh ones
            L *= 0.5 * h
            lo = C[:, :-1] - R[:-1]
            np.minimum(lo, np.subtract(C[:, 1:], R[1:], out=(tmp := np.empty_like(lo))), out=lo)
            lo -= L
            hi = C[:, :-1] + R[:-1]
            np.maximum(hi, np.add(C[:, 1:], R[1:], out=tmp), out=hi)
            hi += L
            mid = np.add(lo, hi, out=tmp)
            mid /= 2
            half = np.subtract(hi, lo, out=L)
            half /= 2
            mid, half = mid.reshape(-1, self.n), half.reshape(-1, self.n)
            mg = margin(region, mid, half) if form is None else box_margin(form, mid, half)
            inside = mg > 0                      # margin > 0 ⇒ inside; ask the set itself only at the edge
            edge = np.flatnonzero(~inside)
            if edge.size:
                inside[edge] = region.contains_ball(mid[edge], half[edge])
            ok[a:a + step] = inside.reshape(-1, K).all(axis=1)
            clear[a:a + step] = mg.reshape(-1, K).min(axis=1)
        return ok, clear


def _relation_affine(sysm, cert, eps: float, eta: np.ndarray, tau: float, coupling: str, nb_terms) -> float:
    """Worst V(q', x̂')/(αε) after one period from a related pair, with x̂' the grid point nearest the flow."""
    A, _, E, _ = sysm.affine_matrices
    Ph = cert.P_half
    Phi = expm(A * tau)
    kappa = np.linalg.norm(Ph @ Phi @ np.linalg.inv(Ph), 2)
    n = sysm.n
    bits = (np.arange(2 ** n)[:, None] >> np.arange(n)) & 1
    snap = np.max(np.linalg.norm(np.where(bits == 1, 1.0, -1.0) * eta @ Ph.T, axis=1))
    aeps = cert.alpha_lo * eps
    extra = 0.0
    if coupling == "grid" and sysm.p and nb_terms:
        # |w(s) − ŵ| ≤ ε̃ + χ̃ s per coupled component (relation at the sample + the neighbour's speed);
        # midpoint rule on a smooth integrand, 1e-6 relative slack for its error
        pieces = 512
        d = tau / pieces
        sm = (np.arange(pieces) + 0.5) * d
        Ms = Ph @ (_powers(expm(A * d), pieces)[:pieces][::-1] @ expm(A * d / 2)) @ E   # P^½e^{A(τ−s)}E at midpoints
        p = sysm.p
        V = np.where(((np.arange(2 ** p)[:, None] >> np.arange(p)) & 1) == 1, 1.0, -1.0)
        rows = np.unique(np.array([np.concatenate([et, ch]) for et, ch in nb_terms]), axis=0)
        for row in rows:                                      # distinct neighbour constants only
            wgt = row[:p][None, :] + row[p:][None, :] * sm[:, None]             # (pieces, p)
            vec = np.einsum("jkl,vl->jvk", Ms * wgt[:, None, :], V)
            extra = max(extra, float(np.linalg.norm(vec, axis=2).max(axis=1).sum() * d * (1 + 1e-6)))
    return float((kappa * aeps + snap + extra) / aeps)


def _affine_sup(sysm, W_lo, W_hi) -> np.ndarray:
    """Exact sup over X'×U'×W' of |f_k| for affine f, per component."""
    A, B, E, c0 = sysm.affine_matrices
    X, U = sysm.X, sysm.U
    wc, wr = 0.5 * (W_lo + W_hi), 0.5 * (W_hi - W_lo)
    mid = A @ X.center + B @ U.center + E @ wc + c0
    return np.abs(mid) + np.abs(A) @ X.radius + np.abs(B) @ U.radius + np.abs(E) @ wr


class _Controllers:
    """The two fields of a NetworkControllers that :func:`_check_local` reads (a task has no other)."""

    def __init__(self, network, design):
        self.network, self.design = network, design


def check_solution(network, design, loc, *, chunk: int = CHUNK,
                   max_tube_substeps: int = MAX_TUBE_SUBSTEPS) -> SubsystemCheck:
    """The static check of one distinct subsystem's solution on its own — what a Dask task runs right
    after the synthesis, on the worker that holds the abstraction (the same as :func:`static_check`'s)."""
    i = network.index(loc.name)
    members = np.flatnonzero(design.groups == design.groups[i])
    return _check_local(_Controllers(network, design), loc, members, chunk=chunk,
                        max_tube_substeps=max_tube_substeps)


def _check_local(ctrls, loc, members, *, chunk: int, max_tube_substeps: int) -> SubsystemCheck:
    net, design = ctrls.network, ctrls.design
    i = int(members[0])
    name = net.names[i]
    sysm = net.systems[i]
    grid, inputs, ab, ctrl = loc.grid, loc.inputs, loc.abstraction, loc.controller
    cert = design.certification[name].certificate
    eps = float(loc.epsilon)
    tau = float(design.tau)
    M = inputs.size
    region = _safe_region(loc.spec, sysm.X)
    game = not hasattr(ctrl, "invariant")          # a memory controller (abstraction.specs / games)
    problem = getattr(loc.abstract_spec, "problem", None)
    if game:   # every (state, chosen input) over the automaton states and modes; phase 2: the second tube
        stay = rank_bad = None
        if ctrl.kind == "reach-stay":   # the stay moves (tube in R ∩ B) and the rank certificate
            stay, rank_bad = _rank_moves(ab, ctrl.steps[:, 0, 0], ctrl.choice[:, 0, 0])
        s, u, reach, safe = game_pairs(ctrl, M, stay)
    else:
        s, u, reach, safe = _pairs(ctrl, M)
    P = s.size
    fail = {"input": np.zeros(P, bool), "post invalid": np.zeros(P, bool), "reach": np.zeros(P, bool),
            "invariant": np.zeros(P, bool), "target": np.zeros(P, bool), "post too small": np.zeros(P, bool),
            "tube": np.zeros(P, bool)}
    methods: dict = {}
    fail["input"] = u < 0
    u = np.where(fail["input"], 0, u)
    lo, hi, ok = _decode(ab, s, u)
    fail["post invalid"] = ~ok
    lo = np.where(ok[:, None], lo, 0)
    hi = np.where(ok[:, None], hi, 0)
    vol = np.prod(hi - lo + 1, axis=1)
    # 1) combinatorics with my own summed-area tables
    X = grid.points(s)
    growth = design.certification[name].relation == "growth"   # from the certification, not the abstraction
    rho0 = grid.eta.copy() if growth else _rho0(cert, eps)      # growth: the relation set is the cell
    if game:
        # memory controllers: the post must stay in the projection of the domain (every memory
        # state's own steps are the solvers' business, checked against naive fixed points in the
        # tests); phase 2 (Reach after the target, ReachStay's stay set) inside its own invariant
        dom = (ctrl.steps >= 0).any(axis=(1, 2))
        fail["reach"] = ok & (_Table(dom, grid.shape).count(lo, hi) != vol)
        if ctrl.kind == "reach":
            fail["invariant"] = safe & ok & (_Table(ctrl.steps[:, 1, 0] >= 0, grid.shape).count(lo, hi) != vol)
        elif ctrl.kind == "reach-stay":        # a successor of higher rank breaks the certificate
            fail["invariant"] = rank_bad[s]
        if ctrl.kind == "reach-stay":          # stay states: the relation set inside R
            tsel = np.flatnonzero(safe)
            fail["target"][tsel] = ~loc.spec.target.contains_ball(X[tsel], rho0)
    else:
        inv = ctrl.invariant if ctrl.invariant is not None else ctrl.winning
        steps = ctrl.steps
        lev = np.where(reach, steps[s], 0)
        fail["invariant"], fail["reach"] = _box_tests(grid.shape, inv, ctrl.winning, steps, lo, hi, vol, ok,
                                                      safe, reach, lev)
        tmask = (ctrl.winning & (steps == 0)) | (loc.abstract_spec.target & inv)
        tsel = np.flatnonzero(tmask[s])
        fail["target"][tsel] = ~loc.spec.target.contains_ball(X[tsel], rho0)
    # the tube of each pair against its phase's set: B ∩ X', or the second tube's set (ReachStay's
    # stay phase: R ∩ B; Reach after the target: X')
    phases = [(~safe if game and problem is not None and problem.phase_region is not None else np.ones(P, bool),
               region)]
    if game and problem is not None and problem.phase_region is not None:
        phases.append((safe, problem.phase_region & BoxSet(sysm.X.lower, sysm.X.upper)))
    # 2) posts, computed independently
    Wl, Wu, wl, wu = _coupling_boxes(net, design, members, name)
    gain = None
    if sysm.is_affine:
        A, B, E, c0 = sysm.affine_matrices
        if design.coupling == "robust" and sysm.p:
            gain = _abs_integral_upper(A, E, tau, 4096)[-1]
        methods["posts"] = "exact affine flow" + (" + rigorous ∫|e^{As}E|ds" if gain is not None else "")
    else:
        methods["posts"] = "sampled RK4 successors (necessary test only)"
    U = inputs.points(u)
    for a in range(0, P, chunk):
        sl = slice(a, a + chunk)
        if sysm.is_affine:
            rl, rh = _affine_posts(sysm, grid, growth, X[sl], U[sl], (wl, wu), tau, gain)
        else:
            rl, rh = _sampled_posts(sysm, grid, growth, X[sl], U[sl], (wl, wu), tau)
        fail["post too small"][sl] = ok[sl] & ~np.all((lo[sl] <= rl) & (hi[sl] >= rh), axis=1)
    # 3) tubes
    if sysm.is_affine:
        tube = _AffineTube(sysm, inputs.points(), tau, cert, eps, Wl, Wu, cell=grid.eta if growth else None)
        clear = np.full(P, -np.inf)
        passed = np.zeros(P, bool)
        levels = []
        for pmask, preg in phases:
            K = 16
            todo = np.flatnonzero(pmask)
            while todo.size and K <= max_tube_substeps:
                okk, cl = tube.check(preg, X[todo], u[todo], K)
                clear[todo] = cl
                passed[todo[okk]] = True
                levels.append(f"{K}:{todo.size}")
                todo = todo[~okk]
                K *= 4
        fail["tube"] = ~passed
        methods["tubes"] = ("exact affine flow, " + ("the whole cell (|Φ(t)|η)" if growth else "relation-set hull")
                            + ", Lipschitz remainder; sub-samples (pairs) " + " ".join(levels))
    else:
        fail["tube"] = np.zeros(P, bool)
        clear = np.full(P, np.inf)
        for pmask, preg in phases:
            sel = np.flatnonzero(pmask)
            ft, cl = _sampled_tubes(sysm, preg, X[sel], U[sel], rho0, Wl, Wu, tau)
            fail["tube"][sel], clear[sel] = ft, cl
        methods["tubes"] = ("sampled RK4 trajectories (necessary test only): centre and axis extremes of the "
                            "relation set's box, constant w at the corners of W', 32 sub-steps")
    # 4) relation (design-level)
    rel = None
    if growth:
        methods["relation"] = ("feedback refinement (growth bound): the abstract state is the cell containing "
                               "the real state — the posts above are the whole guarantee")
    elif sysm.is_affine:
        nb = []
        if design.coupling == "grid" and sysm.p:
            for m_ in members:
                et, ch = [], []
                for j, c in net.couplings[net.names[m_]]:
                    jj = net.index(j)
                    sj = net[j]
                    et.append(float(design.epsilon[jj]))
                    if sj.is_affine:
                        Wj = net.W(j) if sj.p else None
                        rate = _affine_sup(sj, *(np.zeros(0), np.zeros(0)) if Wj is None else (Wj.lower, Wj.upper))
                        ch.append(float(rate[c]))
                    else:
                        ch.append(float(design.certification[j].chi.upper))
                nb.append((np.array(et), np.array(ch)))
        rel = _relation_affine(sysm, cert, eps, grid.eta, tau, design.coupling, nb)
        methods["relation"] = "‖P^½ΦP^-½‖αε + snap" + (" + coupling mismatch" if nb else "") + " (input = û)"
    else:
        methods["relation"] = "not checked (nonlinear f: rests on the certificate)"
    bad = np.zeros(P, bool)
    for v in fail.values():
        bad |= v
    lines = []
    for k, v in fail.items():
        for j in np.flatnonzero(v)[:2]:
            lines.append(f"{name}: state {int(s[j])} x̂={np.round(X[j], 4).tolist()}, input {int(u[j])} "
                         f"û={np.round(U[j], 4).tolist()} ({'reach' if reach[j] else 'safety'} phase): {_WHY[k]}")
    if rel is not None and rel > 1.0:
        lines.insert(0, f"{name}: the relation breaks: V after one period and snapping reaches {rel:.4f}·αε")
    # per state, the clearance of the pair a run starting there uses first (reach pair; safety pair in
    # the target): where a simulation should start to press the tube hardest
    start = ((reach | safe) if game else np.where(ctrl.steps[s] > 0, reach, safe)) & ctrl.winning[s]
    per_state = np.full(grid.size, np.inf)
    np.minimum.at(per_state, s[start], np.where(bad, -np.inf, clear)[start])
    return SubsystemCheck(name, int(P), int(P - bad.sum()), int(reach.sum()), int(safe.sum()),
                          {k: int(v.sum()) for k, v in fail.items()},
                          float(clear[~bad].min()) if (~bad).any() else float("nan"), rel, methods,
                          tuple(lines[:_MAX_FAIL]), per_state)


def start_clearance(ctrls, loc) -> np.ndarray:
    """Per state: the certified tube clearance of the pair a run starting there uses first (affine f,
    16 sub-samples; nonlinear f: sampled RK4 trajectories, 8 sub-steps) — the cheap part of
    :func:`static_check` that tells a simulation where to start to press the tubes hardest."""
    net, design = ctrls.network, ctrls.design
    rep = next(k for k, l in enumerate(ctrls.locals) if l is loc)
    name, sysm = net.names[rep], net.systems[rep]
    cert = design.certification[name].certificate
    ctrl, grid = loc.controller, loc.grid
    growth = design.certification[name].relation == "growth"
    rho0 = grid.eta.copy() if growth else _rho0(cert, float(loc.epsilon))
    region = _safe_region(loc.spec, sysm.X)
    s = np.flatnonzero(ctrl.winning)
    if not hasattr(ctrl, "invariant"):    # memory controller: the first input any memory state uses
        ch = ctrl.choice[s].reshape(s.size, -1)
        u = ch[np.arange(s.size), np.argmax(ch >= 0, axis=1)]
    else:
        inv = ctrl.invariant if ctrl.invariant is not None else ctrl.winning
        sc = ctrl.safe_choice if ctrl.safe_choice is not None else ctrl.choice
        u = np.where(loc.abstract_spec.target[s] & inv[s], sc[s], ctrl.choice[s])
    out = np.full(grid.size, np.inf)
    X = grid.points(s)
    if sysm.is_affine:
        W = net.W(name) if sysm.p else None
        Wl, Wu = (W.lower, W.upper) if W is not None else (np.zeros(0), np.zeros(0))
        tube = _AffineTube(sysm, loc.inputs.points(), float(design.tau), cert, float(loc.epsilon), Wl, Wu,
                           cell=grid.eta if growth else None)
        ok, cl = tube.check(region, X, np.maximum(u, 0), 16)
        out[s] = np.where(u >= 0, cl, -np.inf)
    else:
        W = net.W(name) if sysm.p else None
        Wl, Wu = (W.lower, W.upper) if W is not None else (np.zeros(0), np.zeros(0))
        _, cl = _sampled_tubes(sysm, region, X, loc.inputs.points(np.maximum(u, 0)),
                               rho0, Wl, Wu, float(design.tau), steps=8)
        out[s] = np.where(u >= 0, cl, -np.inf)
    return out


_WHY = {"input": "the controller has no valid input there",
        "post invalid": "the stored post is invalid or leaves the grid",
        "reach": "the post is not inside the winning set with fewer steps to go",
        "invariant": "the post is not inside the invariant",
        "target": "a target state's relation set is not inside the target",
        "post too small": "the stored post misses grid points within η of the flow set",
        "tube": "the inter-sample tube leaves the safe set"}


def static_check(ctrls, *, chunk: int = CHUNK, max_tube_substeps: int = MAX_TUBE_SUBSTEPS,
                 progress=None) -> StaticCheck:
    """Check every controlled (state, input) pair of every distinct subsystem (see the module docstring).

    ``ctrls``: a :class:`abstraction.closedloop.NetworkControllers`; ``progress(stage, k, n)`` is told
    before each distinct subsystem.  A subsystem whose Dask task already ran the check
    (``LocalSolution.check``, :func:`check_solution` with the default ``max_tube_substeps``) is not
    checked again unless another ``max_tube_substeps`` is asked for.
    """
    t0 = time.perf_counter()
    groups = ctrls.design.groups
    subs = []
    distinct = ctrls.distinct
    for k_, loc in enumerate(distinct):
        done = loc.valid_check if hasattr(loc, "valid_check") else None   # checked on these very parts
        if done is not None and max_tube_substeps == MAX_TUBE_SUBSTEPS:   # what the task ran with
            subs.append(done)
            continue
        if progress is not None:
            progress(f"static check {loc.name} ({loc.controller.domain_size} states)", k_, len(distinct))
        rep = next(k for k, l in enumerate(ctrls.locals) if l is loc)
        members = np.flatnonzero(groups == groups[rep])
        subs.append(_check_local(ctrls, loc, members, chunk=chunk, max_tube_substeps=max_tube_substeps))
    pc = sum(sc.pairs_checked for sc in subs)
    po = sum(sc.pairs_ok for sc in subs)
    rels = [sc.relation_ratio for sc in subs if sc.relation_ratio is not None]
    clears = [sc.min_tube_clearance for sc in subs if np.isfinite(sc.min_tube_clearance)]
    fails = tuple(line for sc in subs for line in sc.failures)[:_MAX_FAIL]
    return StaticCheck(all(sc.ok for sc in subs), pc, po, tuple(subs), fails,
                       float(min(clears)) if clears else float("nan"), max(rels) if rels else None,
                       time.perf_counter() - t0)


# ---------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Falsification:
    """Sampled falsification of the guarantees on the real ODE, per distinct subsystem.

    ``counts[name]``: ``post_samples`` (successors checked), ``post_fail`` (no related stored post point),
    ``snap_fail`` (the abstract centre's successor does not snap into the post), ``tube_samples``
    (trajectories), ``tube_points`` (dense-time states), ``tube_fail``, ``min_margin``.
    """

    counts: dict
    seconds: float
    stats: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return all(c["post_fail"] == 0 and c["snap_fail"] == 0 and c["tube_fail"] == 0 for c in self.counts.values())

    @property
    def status(self) -> str:
        ps = sum(c["post_samples"] for c in self.counts.values())
        tp = sum(c["tube_points"] for c in self.counts.values())
        bad = sum(c["post_fail"] + c["snap_fail"] + c["tube_fail"] for c in self.counts.values())
        mm = min(c["min_margin"] for c in self.counts.values())
        return (f"falsification: {ps} successors and {tp} dense-time states sampled, {bad} violations, "
                f"min distance to unsafe {mm:.4f}")


def falsify(ctrls, *, samples: int = 10**6, seed: int = 0, pieces: int = 4, dense: int = 64,
            chunk: int = 1 << 16) -> Falsification:
    """Sample ``samples`` (pair, related real state, neighbour signal) triples per distinct subsystem.

    Affine f is integrated exactly (piecewise-constant w, matrix exponentials); nonlinear f by RK4 with
    ``dense`` steps per period.  ``pieces``: constant pieces of w(·) per period (values at W'
    corners for half the samples, uniform for the rest); ``dense``: dense-time states per period.
    """
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    net, design = ctrls.network, ctrls.design
    tau = float(design.tau)
    groups = design.groups
    counts = {}
    dense = max(pieces, dense - dense % pieces)
    for loc in ctrls.distinct:
        rep = next(k for k, l in enumerate(ctrls.locals) if l is loc)
        members = np.flatnonzero(groups == groups[rep])
        name = net.names[rep]
        sysm = net.systems[rep]
        n, p = sysm.n, sysm.p
        grid, inputs, ab, ctrl = loc.grid, loc.inputs, loc.abstraction, loc.controller
        cert = design.certification[name].certificate
        growth = design.certification[name].relation == "growth"
        if growth:  # feedback refinement: real states anywhere in the cell x̂ ± η (∞-ball, radius η)
            cert = None
        aeps = loc.epsilon if growth else cert.alpha_lo * loc.epsilon
        region = _safe_region(loc.spec, sysm.X)
        s_all, u_all, _, _ = _pairs(ctrl, inputs.size)
        keep = u_all >= 0
        s_all, u_all = s_all[keep], u_all[keep]
        pm = margin(region, grid.points(s_all))
        near = np.flatnonzero(pm <= np.quantile(pm, 0.1))
        Wl, Wu, wl, wu = _coupling_boxes(net, design, members, name)
        robust = design.coupling == "robust"
        nb_eps = np.array([float(design.epsilon[net.index(j)]) for j, _ in net.couplings[name]])
        nb_chi = np.array([float(design.certification[j].chi.upper) for j, _ in net.couplings[name]])
        Pinv_half = None if growth else np.linalg.inv(cert.P_half)
        rho0 = grid.eta.copy() if growth else _rho0(cert, loc.epsilon)
        if sysm.is_affine:
            A, B, E, c0 = sysm.affine_matrices
            d = tau / dense
            Fd, Gd = flow_operators(A, np.hstack([B, E, c0[:, None]]), d)
        c = {"post_samples": 0, "post_fail": 0, "snap_fail": 0, "tube_samples": 0, "tube_points": 0,
             "tube_fail": 0, "min_margin": np.inf}
        done = 0
        while done < samples:
            k = min(chunk, samples - done)
            pick = np.where(rng.random(k) < 0.5, rng.integers(0, s_all.size, k), near[rng.integers(0, near.size, k)])
            s, ui = s_all[pick], u_all[pick]
            xh = grid.points(s)
            uu = inputs.points(ui)
            y = rng.standard_normal((k, n))
            y /= np.linalg.norm(y, axis=1, keepdims=True)
            rad = np.where(rng.random(k) < 0.5, 1.0, rng.random(k) ** (1 / n)) * aeps * (1 - 1e-12)
            if growth:  # half on the cell's vertices, half uniform in the cell
                vert = np.where(rng.random((k, n)) < 0.5, -1.0, 1.0)
                x = xh + np.where((rng.random(k) < 0.5)[:, None], vert, rng.uniform(-1, 1, (k, n))) \
                    * grid.eta * (1 - 1e-12)
            else:
                x = xh + (y * rad[:, None]) @ Pinv_half.T             # V(x, x̂) = rad ≤ αε
            # neighbour signal: `pieces` constant values per period
            if p:
                corner = np.where(rng.random((k, pieces, p)) < 0.5, Wl, Wu)
                unif = Wl + (Wu - Wl) * rng.random((k, pieces, p))
                wv = np.where((rng.random(k) < 0.5)[:, None, None], corner, unif)
                if robust:
                    what = wv                                        # the abstract flow sees the same w(·)
                else:  # grid coupling: ŵ a neighbour grid value held over the period, and the real w(s)
                    #     within ε̃ + χ̃ s of it (the neighbour's relation at the sample and its speed)
                    what = np.broadcast_to((wl + (wu - wl) * rng.random((k, p)))[:, None, :], wv.shape)
                    t_end = tau * (np.arange(pieces) + 1) / pieces
                    spread = nb_eps[None, None, :] + nb_chi[None, None, :] * t_end[None, :, None]
                    wv = np.clip(what + spread * (2 * rng.random(wv.shape) - 1), Wl, Wu)
            else:
                wv = what = np.zeros((k, pieces, 0))
            z = xh.copy()
            q = x.copy()
            mm = margin(region, q)
            bad = np.zeros(k, bool)
            for j in range(dense + 1):
                if j:
                    wj = wv[:, (j - 1) * pieces // dense]
                    zj = what[:, (j - 1) * pieces // dense]
                    if sysm.is_affine:
                        q = q @ Fd.T + np.hstack([uu, wj, np.ones((k, 1))]) @ Gd.T
                        z = z @ Fd.T + np.hstack([uu, zj, np.ones((k, 1))]) @ Gd.T
                    else:
                        q = rk4(sysm.fn_batch, q, uu, wj, tau / dense, 1)
                        z = rk4(sysm.fn_batch, z, uu, zj, tau / dense, 1)
                    mj = margin(region, q)
                    mm = np.minimum(mm, mj)
                else:
                    mj = mm
                edge = np.flatnonzero(mj <= 0)       # margin 0 is unsafe only for an open part: ask the set
                if edge.size:
                    bad[edge] |= ~region.contains(q[edge])
            lo, hi, ok = _decode(ab, s, ui)
            # the abstract centre's successor must snap into the post (every grid point within η is in it)
            a = np.ceil((z - grid.eta - grid.first) / grid.spacing + _TOL)
            b = np.floor((z + grid.eta - grid.first) / grid.spacing - _TOL)
            snap_bad = ~ok | ~np.all((lo <= a) & (hi >= b), axis=1)
            if growth:  # the real successor's cell (nearest grid point, within η) must be a post cell
                cell = np.rint((q - grid.first) / grid.spacing).astype(np.int64)
                in_cell = np.all(np.abs(q - (grid.first + grid.spacing * cell)) <= grid.eta * (1 + 1e-9), axis=1)
                post_bad = ~ok | ~in_cell | ~np.all((lo <= cell) & (cell <= hi), axis=1)
                c["post_samples"] += k
                c["post_fail"] += int(post_bad.sum())
                c["snap_fail"] += int(snap_bad.sum())
                c["tube_samples"] += k
                c["tube_points"] += k * (dense + 1)
                c["tube_fail"] += int(bad.sum())
                c["min_margin"] = float(min(c["min_margin"], mm.min()))
                done += k
                continue
            # the real successor must have a related stored post point: search post ∩ the relation box of q
            clo = np.maximum(lo, np.ceil((q - rho0 - grid.first) / grid.spacing - _TOL).astype(np.int64))
            chi_ = np.minimum(hi, np.floor((q + rho0 - grid.first) / grid.spacing + _TOL).astype(np.int64))
            width = np.maximum(chi_ - clo + 1, 0)
            wmax = width.max(axis=0)
            offs = np.stack(np.meshgrid(*[np.arange(w) for w in wmax], indexing="ij"), -1).reshape(-1, n)
            best = np.full(k, np.inf)
            for o in np.array_split(offs, max(1, offs.shape[0] // 32)):
                cand = clo[:, None, :] + o[None]
                inbox = np.all(cand <= chi_[:, None, :], axis=2)
                e = q[:, None, :] - (grid.first + grid.spacing * cand)
                v = np.sqrt(np.sum((e @ cert.P) * e, axis=2))
                best = np.minimum(best, np.where(inbox, v, np.inf).min(axis=1))
            post_bad = ~ok | (best > aeps * (1 + 1e-9))
            c["post_samples"] += k
            c["post_fail"] += int(post_bad.sum())
            c["snap_fail"] += int(snap_bad.sum())
            c["tube_samples"] += k
            c["tube_points"] += k * (dense + 1)
            c["tube_fail"] += int(bad.sum())
            c["min_margin"] = float(min(c["min_margin"], mm.min()))
            done += k
        counts[name] = c
    return Falsification(counts, time.perf_counter() - t0, {"samples": samples, "pieces": pieces, "dense": dense})
