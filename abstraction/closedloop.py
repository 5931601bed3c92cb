r"""Decentralized controllers for a network, refinement, and closed-loop verification (paper Sec. VI).

:func:`synthesize_network` builds one abstraction and one reach-avoid controller per *distinct*
subsystem of a :class:`designer.Design` (copies share them).  :func:`simulate` runs the real network
in continuous time with every local controller refined as in Sec. VI-C: each controller keeps its
abstract state q̂_i, applies û_i = C_i(q̂_i) for τ, then moves q̂_i to a stored successor of
(q̂_i, û_i) related to the new real state (``V_i(q_i', q̂_i') ≤ α_i ε_i``); the candidate successors
are the grid points nearest to the real state and to the abstract flow ``z`` under the neighbours'
*abstract* states, clipped into the stored post.  The neighbours' continuous trajectories are the
disturbances of the real integration (fixed-step RK4 on the whole network, vectorized per distinct
subsystem and over runs).  Checked: the relation at every sample, the safe set at every sub-step
(dense time), the target at samples, and that each subsystem reaches its target within the
controller's worst-case step count.  Any violation is a bug in a bound, never noise.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from designer.linear import flow_operators
from designer.model import Network
from designer.spec import ReachAvoid
from designer.tuning import Design

from .grid import Grid
from .intersample import intersample_allowed
from .spec import AbstractSpec, abstract_spec
from .synthesis import Controller, HashMismatch, controller_key, solve_reach_avoid
from .transitions import Abstraction, AbstractionOptions, abstract

__all__ = ["EmptyDomain", "LocalSolution", "NetworkControllers", "ClosedLoopResult", "synthesize_network", "simulate"]

Progress = Callable[[str, int, int], None]


class EmptyDomain(ValueError):
    """A distinct subsystem's controller has an empty winning domain."""

    def __init__(self, name: str, message: str):
        self.name = name
        super().__init__(message)


@dataclass(frozen=True, eq=False)
class LocalSolution:
    """Abstraction, abstract spec and controller of one distinct subsystem (shared by its copies)."""

    name: str
    grid: Grid
    inputs: Grid
    abstraction: Abstraction
    allowed: np.ndarray
    spec: ReachAvoid
    abstract_spec: AbstractSpec
    controller: Controller
    epsilon: float
    stats: dict = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class NetworkControllers:
    """``locals[i]`` is the solution used by subsystem i (copies share the object)."""

    network: Network
    design: Design
    locals: tuple[LocalSolution, ...]
    stats: dict

    @property
    def distinct(self) -> list[LocalSolution]:
        seen: dict[int, LocalSolution] = {}
        for loc in self.locals:
            seen.setdefault(id(loc), loc)
        return list(seen.values())


def _coupling_hull(net: Network, design: Design, members) -> tuple[np.ndarray, np.ndarray]:
    """Box hull of the abstract coupling values ŵ: the neighbours' grid points on coupled components."""
    lo = hi = None
    for i in members:
        name = net.names[i]
        l, h = [], []
        for j, c in net.couplings[name]:
            jj = net.index(j)
            g = Grid.from_box(net[j].X.lower, net[j].X.upper, design.eta[jj])
            l.append(g.first[c])
            h.append(g.last[c])
        l, h = np.array(l, float), np.array(h, float)
        lo = l if lo is None else np.minimum(lo, l)
        hi = h if hi is None else np.maximum(hi, h)
    return lo, hi


def _build_local(network: Network, design: Design, i: int, memory_budget: int):
    """Grids, abstraction, inter-sample mask and abstract spec of the distinct subsystem of row i."""
    name = network.names[i]
    sysm = network.systems[i]
    spec = network.specs.get(name)
    if not isinstance(spec, ReachAvoid):
        raise ValueError(f"subsystem {name!r}: no ReachAvoid spec in network.specs")
    members = np.flatnonzero(design.groups == design.groups[i])
    states = Grid.from_box(sysm.X.lower, sysm.X.upper, design.eta[i])
    inputs = Grid.from_box(sysm.U.lower, sysm.U.upper, design.omega[i])
    W = network.W(name) if sysm.p else None
    if W is None:
        wl = wu = None
    elif design.coupling == "robust":   # posts for every coupling signal in the neighbours' X'
        wl, wu = W.lower, W.upper
    else:                               # the paper: ŵ over the neighbours' grid values
        wl, wu = _coupling_hull(network, design, members)
    ts = time.perf_counter()
    ab = abstract(sysm, states, inputs, tau=design.tau, w_lower=wl, w_upper=wu,
                  options=AbstractionOptions(memory_budget=memory_budget, coupling=design.coupling))
    ta = time.perf_counter()
    eps = float(design.epsilon[i])
    if sysm.is_affine:
        allowed = intersample_allowed(sysm, states, inputs, tau=design.tau, epsilon=eps, safe=spec.safe,
                                      w_lower=None if W is None else W.lower, w_upper=None if W is None else W.upper)
        asp = abstract_spec(states, spec, epsilon=eps, name=name)
    else:  # the paper's envelope: deflate the safe set by χτ/2
        chi = design.certification[name].chi.upper
        allowed = np.ones((states.size, inputs.size), bool)
        asp = abstract_spec(states, spec, epsilon=eps, chi_tau_half=chi * design.tau / 2, name=name)
    tb = time.perf_counter()
    return states, inputs, ab, allowed, spec, asp, eps, {"abstraction_s": ta - ts, "intersample_s": tb - ta}


def synthesize_network(network: Network, design: Design, *, progress: Progress | None = None,
                       memory_budget: int = 12 << 30, controllers: dict | None = None) -> NetworkControllers:
    """One abstraction + reach-avoid controller per distinct subsystem.

    ``controllers``: optional ``{name: Controller}`` loaded from disk (``dbsynth verify``); each must
    carry the content hash of the rebuilt abstraction and spec, else :class:`HashMismatch` is raised.
    """
    t0 = time.perf_counter()
    rows = design.distinct_rows()
    by_group: dict[int, LocalSolution] = {}
    for k, i in enumerate(rows):
        name = network.names[i]
        if progress:
            progress(f"abstraction {name} ({design.sizes[name]['pairs']:.3g} pairs)", k, len(rows))
        states, inputs, ab, allowed, spec, asp, eps, st = _build_local(network, design, i, memory_budget)
        tb = time.perf_counter()
        if progress:
            progress(f"synthesis {name}", k, len(rows))
        if controllers is not None:
            ctrl = controllers[name]
            expect = controller_key(ab, "reach-avoid", asp.target, asp.safe, allowed)
            if ctrl.key != expect:
                raise HashMismatch(f"controller for {name!r} was built for key {ctrl.key}, the model and design "
                                   f"now hash to {expect} — rerun `dbsynth run`")
        else:
            ctrl = solve_reach_avoid(ab, asp.target, asp.safe, allowed=allowed)
        if ctrl.domain_size == 0:
            raise EmptyDomain(name, ctrl.status)
        te = time.perf_counter()
        by_group[int(design.groups[i])] = LocalSolution(
            name, states, inputs, ab, allowed, spec, asp, ctrl, eps,
            {**st, "synthesis_s": te - tb, "pairs": ab.stats["pairs"], "domain": ctrl.domain_size,
             "states": states.size, "inputs": inputs.size, "transitions": ab.transition_count(),
             "invariant": int(ctrl.invariant.sum()), "allowed_fraction": float(allowed.mean())})
    locs = tuple(by_group[int(g)] for g in design.groups)
    return NetworkControllers(network, design, locs, {"seconds": time.perf_counter() - t0})


# ---------------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class ClosedLoopResult:
    """Traces and verdicts of a closed-loop simulation.

    ``dense (R, T·K+1, Σn_rec)``, ``samples`` / ``abstract (R, T+1, Σn_rec)``: continuous, sampled
    and abstract states of the *recorded* subsystems (``names``), columns at ``offsets``.
    ``reach_step (R, N)``: first sample in the target (−1 never); verdict counts are over all N.
    """

    names: list[str]
    offsets: list[int]
    locals: list[LocalSolution]
    dense: np.ndarray
    samples: np.ndarray
    abstract: np.ndarray
    reach_step: np.ndarray
    relation_violations: int
    safety_violations: int
    unreached: int
    late: int
    max_relation_ratio: float
    stats: dict

    @property
    def ok(self) -> bool:
        return self.relation_violations == 0 and self.safety_violations == 0 and self.unreached == 0 and self.late == 0

    @property
    def status(self) -> str:
        R, N = self.reach_step.shape
        verdict = "all specs hold" if self.ok else "VIOLATIONS"
        return (f"closed loop: {verdict} — {R} runs × {N} subsystems, relation violations "
                f"{self.relation_violations}, safety violations (dense time) {self.safety_violations}, "
                f"unreached {self.unreached}, late {self.late}, max V/(αε) = {self.max_relation_ratio:.4f}")

    def to_dict(self) -> dict:
        rs = self.reach_step
        return {"ok": self.ok, "status": self.status, "relation_violations": self.relation_violations,
                "safety_violations": self.safety_violations, "unreached": self.unreached, "late": self.late,
                "max_relation_ratio": self.max_relation_ratio,
                "reach_time_mean": float(rs[rs >= 0].mean() * self.stats["tau"]) if (rs >= 0).any() else None,
                "reach_time_max": float(rs.max() * self.stats["tau"]), "stats": self.stats}


def _layout(net: Network):
    offsets = np.cumsum([0] + [s.n for s in net.systems])
    widx = []
    for s in net.systems:
        widx.append(np.array([offsets[net.index(j)] + c for j, c in net.couplings[s.name]], np.int64))
    return offsets, widx


def simulate(ctrls: NetworkControllers, *, runs: int = 5, seed: int = 0, substeps: int = 20,
             record: int = 256, progress: Progress | None = None) -> ClosedLoopResult:
    """Run every local controller on the real network from ``runs`` random related initial states."""
    t0 = time.perf_counter()
    net, design = ctrls.network, ctrls.design
    tau = design.tau
    rng = np.random.default_rng(seed)
    N = len(net)
    offsets, widx = _layout(net)
    ntot = int(offsets[-1])
    groups = design.groups
    G = int(groups.max()) + 1
    members = [np.flatnonzero(groups == g) for g in range(G)]
    loc = [ctrls.locals[m[0]] for m in members]
    sysg = [net.systems[m[0]] for m in members]
    cert = [design.certification[net.names[m[0]]].certificate for m in members]
    # index arrays per group: state columns (|g|, n), coupling columns (|g|, p)
    xcols = [offsets[m][:, None] + np.arange(sysg[g].n)[None] for g, m in enumerate(members)]
    wcols = [np.stack([widx[i] for i in m]) if sysg[g].p else np.zeros((len(m), 0), np.int64)
             for g, m in enumerate(members)]
    # initial states: a random winning abstract state per subsystem and run, real state related to it
    qh = np.zeros((runs, N), np.int64)
    x = np.zeros((runs, ntot))
    for g, m in enumerate(members):
        win = np.flatnonzero(loc[g].controller.winning)
        pick = win[rng.integers(0, win.size, (runs, m.size))]
        qh[:, m] = pick
        pts = loc[g].grid.points(pick.ravel())
        d = rng.standard_normal(pts.shape)
        d /= cert[g].V(d, np.zeros_like(d))[:, None]
        d *= (cert[g].alpha_lo * loc[g].epsilon * rng.uniform(0, 1, (pts.shape[0], 1)) ** (1 / sysg[g].n))
        x[:, xcols[g]] = (pts + d).reshape(runs, m.size, -1)
    steps0 = np.stack([loc[groups[i]].controller.steps[qh[:, i]] for i in range(N)], axis=1)  # (R, N)
    T = int(steps0.max()) + 1
    # affine flows for the abstract successor candidate z (nonlinear: the real-state candidate only)
    flows = []
    for g in range(G):
        s = sysg[g]
        if s.is_affine:
            A, B, E, c0 = s.affine_matrices
            Phi, Gm = flow_operators(A, np.hstack([B, E, c0[:, None]]), tau)
            flows.append((Phi, Gm[:, :s.m], Gm[:, s.m:s.m + s.p], Gm[:, -1]))
        else:
            flows.append(None)
    rec = np.arange(min(N, record))
    rec_cols = np.concatenate([np.arange(offsets[i], offsets[i + 1]) for i in rec])
    dense = np.zeros((runs, T * substeps + 1, rec_cols.size))
    samples = np.zeros((runs, T + 1, rec_cols.size))
    abstract_tr = np.zeros((runs, T + 1, rec_cols.size))
    reach = np.full((runs, N), -1, np.int64)
    rel_viol = safe_viol = 0
    max_ratio = 0.0

    def abstract_coords(qh_):
        out = np.zeros((runs, ntot))
        for g, m in enumerate(members):
            out[:, xcols[g]] = loc[g].grid.points(qh_[:, m].ravel()).reshape(runs, m.size, -1)
        return out

    def deriv(xv, u):
        dx = np.empty_like(xv)
        for g, m in enumerate(members):
            X = xv[:, xcols[g]].reshape(-1, sysg[g].n)
            W = xv[:, wcols[g]].reshape(X.shape[0], sysg[g].p)
            dx[:, xcols[g]] = sysg[g].fn_batch(X, u[g].reshape(-1, sysg[g].m), W).reshape(runs, m.size, -1)
        return dx

    def check_safe(xv):
        bad = 0
        for g in range(G):
            pts = xv[:, xcols[g]].reshape(-1, sysg[g].n)
            bad += int(np.sum(~loc[g].spec.safe.contains(pts)))
        return bad

    def check_reach(xv, k):
        for g, m in enumerate(members):
            pts = xv[:, xcols[g]].reshape(-1, sysg[g].n)
            inr = loc[g].spec.target.contains(pts).reshape(runs, m.size)
            sub = reach[:, m]
            sub[(sub < 0) & inr] = k
            reach[:, m] = sub

    samples[:, 0] = x[:, rec_cols]
    abstract_tr[:, 0] = abstract_coords(qh)[:, rec_cols]
    dense[:, 0] = x[:, rec_cols]
    safe_viol += check_safe(x)
    check_reach(x, 0)
    h = tau / substeps
    # one bit of controller memory per subsystem: has the abstract state reached the target?
    phase = np.zeros((runs, N), bool)

    def update_phase():
        for g, m in enumerate(members):
            phase[:, m] |= loc[g].abstract_spec.target[qh[:, m]] & loc[g].controller.invariant[qh[:, m]]

    update_phase()
    for k in range(T):
        if progress:
            progress("simulation", k, T)
        uidx = [np.where(phase[:, m], loc[g].controller.safe_choice[qh[:, m]], loc[g].controller.choice[qh[:, m]])
                for g, m in enumerate(members)]
        if any(np.any(ui < 0) for ui in uidx):
            raise RuntimeError("refinement reached an abstract state outside the controller domain — "
                               "a soundness bug; please report")
        u = [loc[g].inputs.points(uidx[g].ravel()).reshape(runs, members[g].size, -1) for g in range(G)]
        for j in range(substeps):  # RK4 on the whole network, neighbours' continuous states as w
            k1 = deriv(x, u)
            k2 = deriv(x + 0.5 * h * k1, u)
            k3 = deriv(x + 0.5 * h * k2, u)
            k4 = deriv(x + h * k3, u)
            x = x + (h / 6) * (k1 + 2 * k2 + 2 * k3 + k4)
            dense[:, k * substeps + j + 1] = x[:, rec_cols]
            safe_viol += check_safe(x)
        # refinement: move every q̂_i to a related stored successor, using the neighbours' abstract ŵ
        xa = abstract_coords(qh)
        new_qh = np.empty_like(qh)
        for g, m in enumerate(members):
            s, grid, ab = sysg[g], loc[g].grid, loc[g].abstraction
            q1 = x[:, xcols[g]].reshape(-1, s.n)
            src, ui = qh[:, m].ravel(), uidx[g].ravel()
            lo, hi, ok = ab.post_box(src, ui)
            if not np.all(ok):
                raise RuntimeError("controller chose a disallowed pair — a soundness bug; please report")
            cands = [grid.nearest(q1)]
            if flows[g] is not None:
                Phi, Gu, Gw, gc = flows[g]
                xh = grid.points(src)
                wh = xa[:, wcols[g]].reshape(-1, s.p)
                z = xh @ Phi.T + u[g].reshape(-1, s.m) @ Gu.T + wh @ Gw.T + gc
                cands.append(grid.nearest(z))
            base = cands[0]
            offs = np.stack(np.meshgrid(*[np.arange(-1, 2)] * s.n, indexing="ij"), -1).reshape(-1, s.n)
            cands += [base + o for o in offs]
            best_v = np.full(src.size, np.inf)
            best_i = np.zeros_like(lo)
            for c in cands:
                c = np.clip(c, lo, hi)
                v = cert[g].V(q1, grid.first + grid.spacing * c)
                better = v < best_v
                best_v = np.where(better, v, best_v)
                best_i = np.where(better[:, None], c, best_i)
            bound = cert[g].alpha_lo * loc[g].epsilon
            ratio = best_v / bound
            max_ratio = max(max_ratio, float(ratio.max()))
            rel_viol += int(np.sum(ratio > 1 + 1e-9))
            new_qh[:, m] = grid.flat_index(best_i).reshape(runs, m.size)
        qh = new_qh
        update_phase()
        samples[:, k + 1] = x[:, rec_cols]
        abstract_tr[:, k + 1] = abstract_coords(qh)[:, rec_cols]
        check_reach(x, k + 1)
    unreached = int(np.sum(reach < 0))
    late = int(np.sum((reach > steps0)))
    rec_off = list(np.cumsum([0] + [net.systems[i].n for i in rec])[:-1])
    stats = {"seconds": time.perf_counter() - t0, "tau": tau, "steps": T, "substeps": substeps, "runs": runs,
             "subsystems": N, "states": ntot}
    return ClosedLoopResult([net.names[i] for i in rec], [int(o) for o in rec_off],
                            [ctrls.locals[i] for i in rec], dense, samples, abstract_tr, reach, rel_viol,
                            safe_viol, unreached, late, max_ratio, stats)
