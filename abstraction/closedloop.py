r"""Decentralized controllers for a network, refinement, and closed-loop verification (paper Sec. VI).

:func:`synthesize_network` builds one abstraction and one reach-avoid controller per *distinct*
subsystem of a :class:`designer.Design` (copies share them).  :func:`simulate` runs the real network
in continuous time with every local controller refined as in Sec. VI-C: each controller keeps its
abstract state q̂_i, applies û_i = C_i(q̂_i) for τ, then moves q̂_i to a stored successor of
(q̂_i, û_i) related to the new real state (``V_i(q_i', q̂_i') ≤ α_i ε_i``).  The refinement allows
*any* related stored successor, so the simulation does not pick the friendly one only: runs are
split between the nearest, the farthest related and the worst (most steps to go / closest to the
unsafe set) successor, and start adversarially (the relation's edge in the directions that push
outward or towards the unsafe set; the domain's boundary, cells next to unsafe ones, the
longest-reach cells) as well as at random.  The neighbours' continuous trajectories are the
disturbances of the real integration (the exact flow of the network's affine ODE, or RK4; vectorized
over runs).  Checked: the relation at every sample, the safe set on dense time with sub-samples fine
enough that the speed bound times the sub-step stays below a tenth of the margin (refined per run
and period where needed), the target at samples, that each subsystem reaches its target within the
controller's worst-case step count, and that the abstract state stays in the domain; the horizon
covers the safety phase (2× the longest reach bound).  The smallest distance to the unsafe set is
reported, and the static check of every controlled pair (:mod:`abstraction.verification`) runs
beside the simulation, which only demonstrates.  Any violation is a bug in a bound, never noise.

*Growth-bound subsystems* (no δ-ISS certificate, :mod:`designer.certify`) are abstracted with
``relation='growth'`` (posts of the whole cell x̂ ± η under every neighbour signal in the neighbours'
X′), their abstract spec keeps the cells inside the target / safe set (ε := η) and their tube starts
from the whole cell; the refinement is feedback refinement: at each sample the abstract state is the
cell containing the real state (:func:`_feedback_refine`), which must be one of the stored post's
cells (counted as a relation violation otherwise) and in the domain; starts are uniform in the cell or
on its boundary (the same adversarial offsets, in the ∞-norm of the cell).
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass, field, replace
from functools import lru_cache, partial
from typing import Callable

import numpy as np
from scipy.linalg import expm
from scipy.ndimage import maximum_filter

from designer.errors import UserError
from designer.integrate import rk4, rk4_step
from designer.linear import flow_operators
from designer.model import Network
from designer.spec import BoxSet, Reach, ReachAvoid, Recurrence
from designer.tuning import Design, require_grid_convention

from ._kernels import _strides
from ._lockstep import PartLost, run_lockstep
from ._lockstep import shared_array as _shared
from ._refine import RefineBatch
from .grid import Grid
from .intersample import intersample_allowed
from .spec import AbstractSpec, abstract_spec
from .specs import SpecMonitor, build_problem, check_spec, policy_for, problem_key, safe_region, solve_problem
from .synthesis import Controller, HashMismatch, controller_key, solve_reach_avoid
from .transitions import Abstraction, AbstractionOptions, abstract
from .verification import StaticCheck, SubsystemCheck, _powers, box_form, margin, start_clearance, static_check

_STATUS_CHECKS = 8  # spec monitors listed one by one in the closed loop's status line

__all__ = ["EmptyDomain", "LocalSolution", "NetworkControllers", "ClosedLoopResult", "synthesize_network", "simulate"]

Progress = Callable[[str, int, int], None]


class EmptyDomain(UserError, ValueError):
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
    # the static check of its pairs when the synthesis task ran it (where the abstraction already is;
    # cached with the result); see valid_check
    check: SubsystemCheck | None = field(default=None, repr=False)

    def with_check(self, check: SubsystemCheck) -> LocalSolution:
        """This solution with ``check`` attached, vouching for exactly its present parts (grids,
        abstraction, masks, abstract spec, controller): :attr:`valid_check`."""
        loc = replace(self, check=check)
        object.__setattr__(loc, "_checked_parts", loc._parts())
        return loc

    def _parts(self) -> tuple:
        return (self.grid, self.inputs, self.abstraction, self.allowed, self.abstract_spec, self.controller)

    @property
    def valid_check(self) -> SubsystemCheck | None:
        """``check`` if it was attached by :meth:`with_check` to these very parts, else None: a
        ``dataclasses.replace`` of any of them (a mutation test, a user's edit) copies the field but
        not the mark, and the static check then runs again instead of vouching for parts it never saw."""
        parts = getattr(self, "_checked_parts", None)
        if self.check is None or parts is None or any(a is not b for a, b in zip(parts, self._parts())):
            return None
        return self.check

    @property
    def relation(self) -> str:
        """``'bisimulation'`` (refinement through V ≤ αε) or ``'growth'`` (feedback refinement: the
        abstract state is the cell containing the real state; ``epsilon`` is then the cell radius η)."""
        return self.abstraction.relation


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

    @property
    def status(self) -> str:
        """Where the abstraction + synthesis tasks ran and what the result cache gave."""
        st, c = self.stats, self.stats.get("cache")
        lost = st.get("workers_lost") or 0
        return (f"synthesis: {st.get('tasks', 0)} task(s) on {st.get('executor', 'serial')}"
                + (f" ({lost} worker{'s' if lost != 1 else ''} lost mid-run, tasks rescheduled)" if lost else "")
                + "; " + ("no cache" if c is None else
                          f"cache {c['hits']} hit(s), {c['misses']} miss(es) ({c['dir']})"))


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


def _build_local(network: Network, design: Design, i: int, memory_budget: int, progress: Progress | None = None):
    """Grids, abstraction, inter-sample mask and abstract spec of the distinct subsystem of row i."""
    name = network.names[i]
    sysm = network.systems[i]
    spec = network.specs.get(name)
    check_spec(name, spec)
    members = np.flatnonzero(design.groups == design.groups[i])
    states = Grid.from_box(sysm.X.lower, sysm.X.upper, design.eta[i])
    inputs = Grid.for_inputs(sysm, design.omega[i])  # finite modes as given, or U's lattice with its bounds
    W = network.W(name) if sysm.p else None
    if W is None:
        wl = wu = None
    elif design.coupling == "robust":   # posts for every coupling signal in the neighbours' X'
        wl, wu = W.lower, W.upper
    else:                               # the paper: ŵ over the neighbours' grid values
        wl, wu = _coupling_hull(network, design, members)
    ts = time.perf_counter()
    # growth-bound subsystems (no δ-ISS certificate): posts of the whole cell, feedback refinement; the
    # design's coupling is then robust (designer.tune), so W' is the neighbours' X'
    relation = design.relation(name)
    ab = abstract(sysm, states, inputs, tau=design.tau, w_lower=wl, w_upper=wu,
                  options=AbstractionOptions(memory_budget=memory_budget, coupling=design.coupling,
                                             relation=relation))
    ta = time.perf_counter()
    # ε: the bisimulation's relation radius; for the growth relation the cell itself, ε := η (so the
    # abstract spec keeps the cells inside the target / safe set, and the tube starts from the cell)
    eps = float(design.eta[i]) if relation == "growth" else float(design.epsilon[i])
    # the per-pair inter-sample tube (exact flow for affine f, the Euler enclosure for nonlinear f)
    # replaces the paper's χτ/2 deflation: the sample-time safe set is deflated by ε only
    safe = spec.safe if getattr(spec, "safe", None) is not None else BoxSet(sysm.X.lower, sysm.X.upper)
    allowed = intersample_allowed(sysm, states, inputs, tau=design.tau, epsilon=eps, safe=safe,
                                  w_lower=None if W is None else W.lower, w_upper=None if W is None else W.upper,
                                  progress=None if progress is None else
                                  (lambda d, t: progress(f"inter-sample tubes {name}", d, t)))
    if isinstance(spec, ReachAvoid):
        asp = abstract_spec(states, spec, epsilon=eps, name=name)
    else:  # the other spec types: masks, a second tube mask where the spec needs one, the automaton
        asp = build_problem(sysm, states, inputs, spec, eps=eps, tau=design.tau, W=W, name=name, allowed=allowed)
    tb = time.perf_counter()
    return states, inputs, ab, allowed, spec, asp, eps, {"abstraction_s": ta - ts, "intersample_s": tb - ta}


def _solve_local(network: Network, design: Design, i: int, memory_budget: int, controller: Controller | None = None,
                 check_at: float | None = None, progress: Progress | None = None, k: int = 0,
                 n: int = 1) -> LocalSolution:
    """One task: abstraction + reach-avoid controller of the distinct subsystem of row i.

    Top-level (picklable) so that a Dask worker can run it (:mod:`abstraction.executor`); the serial
    executor calls it in-process with the progress callback.  ``controller``: a loaded controller to
    check against the rebuilt abstraction instead of synthesizing (``dbsynth verify --rebuild``).
    ``check_at``: also run the static check of the controlled pairs (``LocalSolution.check``) when the
    winning domain covers at least this fraction of the safe set's cells — a smaller one makes the
    pipeline retry, and the check would be wasted.
    """
    name = network.names[i]
    if progress:
        progress(f"abstraction {name} ({design.sizes[name]['pairs']:.3g} pairs)", k, n)
    states, inputs, ab, allowed, spec, asp, eps, st = _build_local(network, design, i, memory_budget, progress)
    tb = time.perf_counter()
    if progress:
        progress(f"synthesis {name}", k, n)
    game = getattr(asp, "problem", None)   # a memory-controller spec (abstraction.specs)
    if controller is not None:
        ctrl = controller
        expect = (controller_key(ab, "reach-avoid", asp.target, asp.safe, allowed) if game is None
                  else problem_key(ab, game))
        if ctrl.key != expect:
            raise HashMismatch(f"controller for {name!r} was built for key {ctrl.key}, the model and design "
                               f"now hash to {expect} — rerun `dbsynth run`")
    elif game is None:
        ctrl = solve_reach_avoid(ab, asp.target, asp.safe, allowed=allowed)
    else:
        ctrl = solve_problem(ab, game)
    te = time.perf_counter()
    loc = LocalSolution(
        name, states, inputs, ab, allowed, spec, asp, ctrl, eps,
        {**st, "synthesis_s": te - tb, "pairs": ab.stats["pairs"], "domain": ctrl.domain_size,
         "states": states.size, "inputs": inputs.size, "transitions": ab.transition_count(),
         "invariant": int(ctrl.invariant.sum()) if game is None else
         int(ctrl.stats.get("invariant", ctrl.stats.get("stay", ctrl.domain_size))),
         "allowed_fraction": float(allowed.mean())})
    if ctrl.domain_size == 0:
        exc = EmptyDomain(name, ctrl.status)
        exc.solution = loc   # so that the pipeline can say why (abstraction.pipeline.diagnose_domain)
        raise exc
    if check_at is not None and domain_fraction(loc) >= check_at:
        from .verification import check_solution

        if progress:
            progress(f"static check {name} ({ctrl.domain_size} states)", k, n)
        tc = time.perf_counter()
        loc = loc.with_check(check_solution(network, design, loc))
        loc.stats["check_s"] = time.perf_counter() - tc
    return loc


def domain_fraction(loc: LocalSolution) -> float:
    """The winning domain's share of the safe set's cells (what ``RunOptions.min_domain_fraction`` bounds)."""
    return loc.controller.domain_size / max(1, int(loc.abstract_spec.safe.sum()))


def synthesize_network(network: Network, design: Design, *, progress: Progress | None = None,
                       memory_budget: int = 12 << 30, controllers: dict | None = None, executor=None,
                       cache=None, check_at: float | None = None) -> NetworkControllers:
    """One abstraction + reach-avoid controller per distinct subsystem.

    ``controllers``: optional ``{name: Controller}`` loaded from disk (``dbsynth verify``); each must
    carry the content hash of the rebuilt abstraction and spec, else :class:`HashMismatch` is raised.
    ``executor``: where the per-subsystem tasks run (:func:`abstraction.executor.resolve_executor`:
    None/'serial', a worker count, 'auto', a scheduler address or a ``distributed.Client``); the
    controllers are the same whichever runs them.  ``cache``: a :class:`abstraction.cache.ResultCache`
    or a directory (None: no cache); a hit skips the subsystem's abstraction and synthesis.  ``stats``
    counts ``cache`` hits/misses and names the executor.  ``check_at``: each task (serial or Dask)
    also runs the static check of its subsystem when its winning domain covers at least this fraction
    of its safe set (:func:`_solve_local`), and the cache keeps it with the result: a cached re-run
    does not check again (:func:`abstraction.verification.static_check` uses ``LocalSolution.check``).
    A design the pipeline retries for another subsystem's small domain wastes the checks already done.
    """
    from .executor import Job, choose_executor

    t0 = time.perf_counter()
    require_grid_convention(design.certification, stage="synthesize_network")
    rows = design.distinct_rows()
    by_group: dict[int, LocalSolution] = {}
    store = None
    if cache is not None and controllers is None:  # verify --rebuild checks saved controllers: no cache
        from .cache import ResultCache

        store = cache if isinstance(cache, ResultCache) else ResultCache(cache)
    keys: dict[int, str] = {}
    jobs = []
    for i in rows:
        name = network.names[i]
        if store is not None:
            keys[i] = store.key(network, design, i)
            loc = store.load(keys[i], network, design, i)
            if loc is not None:
                by_group[int(design.groups[i])] = loc
                if progress:
                    progress(f"cached {name}", len(by_group) - 1, len(rows))
                continue
        jobs.append(Job(name, (i, memory_budget, None if controllers is None else controllers[name], check_at),
                        int(design.sizes[name].get("bytes", 0)), int(design.sizes[name].get("pairs", 0))))
    hits = len(by_group)
    ex = choose_executor(executor, jobs)
    if ex.in_process:
        jobs = [Job(j.key, j.args[:4] + (progress, hits + k, len(rows)), j.memory, j.pairs)
                for k, j in enumerate(jobs)]
    elif progress and jobs:
        progress(f"{len(jobs)} abstraction + synthesis tasks on {ex.label}", 0, 0)

    def finished(job, loc: LocalSolution) -> None:
        i = job.args[0]
        spec = network.specs.get(loc.name)
        checked = loc.check
        if loc.spec is not spec:  # came back from a worker: the network's own spec object, not a copy
            loc = replace(loc, spec=spec)
        if checked is not None and loc.valid_check is None:
            # the task checked exactly the parts it returned (whatever the transport did to the mark)
            loc = loc.with_check(checked)
        loc.stats["cache"] = "miss" if store is not None else "off"
        by_group[int(design.groups[i])] = loc
        if store is not None:
            store.save(keys[i], loc)
        if progress and not ex.in_process:
            progress(f"synthesis {loc.name} ({loc.stats['pairs']:.3g} pairs)", len(by_group) - 1, len(rows))

    run_stats = ex.map(_solve_local, network, design, jobs, finished,
                       notify=None if progress is None else (lambda line: progress(line, 0, 0)))
    locs = tuple(by_group[int(g)] for g in design.groups)
    return NetworkControllers(network, design, locs, {
        "seconds": time.perf_counter() - t0, **run_stats,
        "cache": None if store is None else {"dir": str(store.root), "hits": hits, "misses": len(jobs)}})


# ---------------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class ClosedLoopResult:
    """Traces and verdicts of a closed-loop simulation.

    ``dense (R_rec, T·K+1, Σn_rec)``, ``samples`` / ``abstract (R_rec, T+1, Σn_rec)``: continuous
    (at the base resolution K), sampled and abstract states of the *recorded* runs and subsystems
    (``names``), columns at ``offsets``.  ``reach_step (R, N)``: first sample in the target (−1 never);
    verdict counts are over all runs and all N subsystems.  ``safety_violations`` counts (run,
    subsystem, period) triples with an unsafe dense-time state; ``domain_violations`` (run,
    subsystem) pairs whose abstract state left the controller's domain or used a disallowed pair.
    ``min_margin``: the smallest ∞-distance of a dense-time state to the complement of the safe set
    ∩ X' (``margin_at`` names the subsystem), ``margin_lower``: a bound below which no state between
    the sub-samples went (sub-samples plus the speed bound).  ``static``: the static check of every
    controlled pair (:func:`abstraction.verification.static_check`), None when skipped.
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
    domain_violations: int = 0
    min_margin: float = float("inf")
    margin_lower: float = float("inf")
    margin_at: str = ""
    static: StaticCheck | None = None
    # non-ReachAvoid specs (stats['specs'] per subsystem): recurrence gaps longer than the controller's
    # bound, LTL traces the independent monitor (flloat) judges otherwise than the automaton
    spec_violations: int = 0
    # (N,): each subsystem's smallest dense-time margin over all runs (the report's histogram, worst cases)
    subsystem_margin: np.ndarray | None = None

    @property
    def ok(self) -> bool:
        return (self.relation_violations == 0 and self.safety_violations == 0 and self.unreached == 0
                and self.late == 0 and self.domain_violations == 0 and self.spec_violations == 0
                and (self.static is None or self.static.ok))

    @property
    def status(self) -> str:
        R, N = self.reach_step.shape
        st = self.stats
        verdict = "all specs hold" if self.ok else f"VIOLATIONS in {st.get('violating_runs', '?')} runs"
        mix = st.get("mix", {})
        rules = "/".join(str(v) for v in mix.get("rules", {}).values())
        res = st.get("resolution", 0.0)
        # the relation's ratio: V/(αε) for the bisimulation, the ∞-distance to the cell over η for the growth
        # relation (a user read "max V/(αε)" on an all-growth network as meaningless)
        rels = set(st.get("relations", {}).values()) or {"bisimulation"}
        ratio_name = ("V/(αε)" if rels == {"bisimulation"} else "‖x − x̂‖∞/η" if rels == {"growth"} else
                      "relation ratio (V/(αε); growth: ‖x − x̂‖∞/η)")
        out = (f"closed loop: {verdict} — {R} runs × {N} subsystems ({mix.get('random', R)} random, "
               f"{R - mix.get('random', R)} adversarial starts; successor rules nearest/farthest/worst {rules}; "
               f"{st.get('steps', 0)} steps ≥ max(2× the longest reach bound {st.get('longest_reach', 0)}, "
               f"{MIN_SAFETY_STEPS})), "
               f"relation violations {self.relation_violations}, safety violations (dense time) "
               f"{self.safety_violations}, unreached {self.unreached}, late {self.late}, domain violations "
               f"{self.domain_violations}, max {ratio_name} = {self.max_relation_ratio:.4f}, min distance to unsafe "
               f"{self.min_margin:.4f} ({self.margin_at}; ≥ {self.margin_lower:.4f} between sub-samples, "
               f"speed·h ≤ {res:.3g}·margin)")
        if st.get("specs"):
            from .specs import monitor_summary

            checks = st["specs"]
            shown = dict(list(checks.items())[:_STATUS_CHECKS])
            text = monitor_summary(shown)
            if len(checks) > len(shown):  # 500 "roomK safety" entries made a 8.5 kB status line at 10³ rooms
                kinds: dict = {}
                for info in list(checks.values())[len(shown):]:
                    kinds[info.get("kind")] = kinds.get(info.get("kind"), 0) + 1
                text += (f"; … {len(checks) - len(shown)} more (" + ", ".join(f"{v} {k}" for k, v in kinds.items())
                         + ")")
            # reach-avoid subsystems are judged by the unreached/late counts above, not by a monitor (a user
            # read the list as leaving them unchecked)
            out += (f"; monitors of the other specs (reach-avoid: unreached and late above): {text}, spec "
                    f"violations {self.spec_violations}")
        if self.static is not None:
            out += "; " + self.static.status
        return out

    def to_dict(self) -> dict:
        rs = self.reach_step
        return {"ok": self.ok, "status": self.status, "relation_violations": self.relation_violations,
                "safety_violations": self.safety_violations, "unreached": self.unreached, "late": self.late,
                "domain_violations": self.domain_violations, "spec_violations": self.spec_violations,
                "max_relation_ratio": self.max_relation_ratio,
                "min_margin": self.min_margin, "margin_lower": self.margin_lower, "margin_at": self.margin_at,
                "reach_time_mean": float(rs[rs >= 0].mean() * self.stats["tau"]) if (rs >= 0).any() else None,
                "reach_time_max": float(rs.max() * self.stats["tau"]), "stats": self.stats,
                "static": None if self.static is None else self.static.to_dict()}


def _layout(net: Network):
    offsets = np.cumsum([0] + [s.n for s in net.systems])
    widx = []
    for s in net.systems:
        widx.append(np.array([offsets[net.index(j)] + c for j, c in net.couplings[s.name]], np.int64))
    return offsets, widx


RULES = ("nearest", "farthest", "worst")
POOLS = ("random", "boundary", "near-unsafe", "longest", "tight")
MIN_SAFETY_STEPS = 40  # periods simulated at least, whatever the reach bounds (the safety phase)
OFFSETS = ("inside", "edge-field", "edge-expand", "edge-unsafe")


def _near(mask: np.ndarray, shape) -> np.ndarray:
    """States with a grid neighbour (3ⁿ window) in ``mask``; cells beyond the grid count as in it."""
    m = np.pad(mask.reshape(shape), 1, constant_values=True)
    return maximum_filter(m.view(np.uint8), size=3, mode="constant", cval=1)[
        tuple(slice(1, -1) for _ in shape)].ravel().astype(bool)


def _start_pools(loc: LocalSolution, clearance: np.ndarray, steps: np.ndarray | None = None) -> list[np.ndarray]:
    """Abstract start pools (``POOLS``): the winning domain, its boundary, the winning states next to
    unsafe cells, the longest-reach cells (top 5% of steps-to-go) and the tightest cells (lowest 2% of
    the tube ``clearance`` of their first pair, lowest first); an empty pool falls back to the whole
    domain.  ``steps``: per state steps-to-go (default the controller's; memory controllers: the max
    over their memory)."""
    ctrl, shape = loc.controller, loc.grid.shape
    steps = ctrl.steps if steps is None else steps
    win = ctrl.winning
    allw = np.flatnonzero(win)
    smax = int(steps.max())
    cw = clearance[allw]
    tight = allw[np.argsort(cw, kind="stable")[:max(1, int(0.02 * allw.size))]]  # lowest first
    pools = [allw,
             np.flatnonzero(win & _near(~win, shape)),
             np.flatnonzero(win & _near(~loc.abstract_spec.safe, shape)),
             np.flatnonzero(win & (steps >= smax - int(np.ceil(0.05 * smax)))),
             tight]
    return [p if p.size else allw for p in pools]


# closed-loop (run, subsystem) pairs simulated at most before the runs are reduced (simulated_runs)
SIM_PAIR_BUDGET = 4_000_000
MIN_RUNS = 24  # _mix(24): every rule, every (pool, offset) pair of _mix(120), 18 of its 27 (rule, pool, offset)


def _cell_margins(region, grid: Grid, chunk: int = 1 << 16) -> np.ndarray:
    """Every cell centre's ∞-margin to the unsafe set (S,): the safety phase's successor score.  In
    chunks of cells: :func:`margin` of the whole grid at once held ≈ 40 floats per cell of temporaries
    (a bisected region: 380 MiB on the one-pair cascade, the closed loop's peak)."""
    out = np.empty(grid.size)
    for a in range(0, grid.size, chunk):
        out[a:a + chunk] = margin(region, grid.points(np.arange(a, min(a + chunk, grid.size))))
    return out


def simulated_runs(runs: int, N: int) -> int:
    """How many closed-loop runs :func:`simulate` runs for ``runs`` requested on ``N`` subsystems.

    Every run simulates the *whole* network (a subsystem's state is its neighbours' input), so the work
    and every per-run array grow as runs × N.  Up to ``SIM_PAIR_BUDGET`` (run, subsystem) pairs all
    requested runs are simulated; beyond, ``max(MIN_RUNS, SIM_PAIR_BUDGET // N)`` (never more than
    requested).  What is covered: every subsystem still gets that many runs with the adversarial mix
    (every successor rule and every start pool), and each *distinct* subsystem gets runs × (its number
    of copies) runs in total, far more than the requested ``runs``; ``stats['runs_requested']`` records
    the request.  With 2·10⁵ subsystems: 24 runs, 4.8·10⁶ pairs, each state array 4.8·10⁶·n floats.
    """
    if runs * N <= SIM_PAIR_BUDGET:
        return runs
    return min(runs, max(MIN_RUNS, SIM_PAIR_BUDGET // max(N, 1)))


# The closed loop in lock-step processes (simulate(processes=...), abstraction._lockstep): each
# process refines its share of the distinct subsystems and integrates the whole network itself.  What
# splits is per distinct subsystem whatever the runs — the starts (≈ 7 ms each: pools, the adversarial
# lookahead), the spec monitors, the numpy path's refinement (≈ 0.6 ms per period) — so the split is by
# subsystem, not by run; below SIM_FORK_GROUP_STEPS (periods × distinct subsystems) a fork and its
# barrier per period do not pay (16 distinct 2-D subsystems over 214 periods, with the compiled
# refinement of abstraction._refine: 1.8–2.4 s in one process, 1.4–1.6 s in two).  Only affine
# networks split: there a period's integration is a few matrix products, while a nonlinear network's
# RK4 periods (fn_batch at every sub-step, refined where fast) dominate and would run in every process
# (a user's 8 distinct pendulums: 57–127 s with 2 processes against 59–65 s with one).  Each process
# holds the whole state (runs × states floats and the integrator's temporaries): above SIM_FORK_STATES
# one process simulates.
SIM_FORK_GROUP_STEPS = 1000
SIM_FORK_STATES = 1 << 20
SIM_FORK_NONLINEAR = False   # split nonlinear networks too (the tests do: the result must not change)
REFINE_COMPILED = True       # the refinement in abstraction._refine (False: the numpy path for every group)


def _sim_parts(members: list, runs: int, T: int, processes: int, affine: bool = True) -> list[list[int]]:
    """The distinct subsystems (groups) each process refines: one part unless ``processes`` ≥ 2, the
    network is affine and the loop is long enough; balanced by a call's overhead plus its rows
    (longest first)."""
    G = len(members)
    P = min(int(processes), G) if hasattr(os, "fork") else 1
    if P < 2 or not (affine or SIM_FORK_NONLINEAR) or G * T < SIM_FORK_GROUP_STEPS:
        return [list(range(G))]
    cost = [1.0 + runs * m.size / 2000.0 for m in members]
    parts: list[list[int]] = [[] for _ in range(P)]
    load = [0.0] * P
    for g in sorted(range(G), key=lambda g: -cost[g]):
        p = load.index(min(load))
        parts[p].append(g)
        load[p] += cost[g]
    return [sorted(p) for p in parts]


def _mix(runs: int):
    """Successor rule, start pool and real offset of every run: every 4th run starts at random (pool
    and offset 0); the others walk through the (pool, offset) pairs, 20 consecutive adversarial runs
    covering all of them, except that the tightest cells always start towards the unsafe set; the
    rules cycle over all runs."""
    r = np.arange(runs)
    rule = r % len(RULES)
    rand = r % 4 == 0
    a = r - r // 4 - 1                                  # index among the adversarial runs
    pool = np.where(rand, 0, a % len(POOLS))
    off = np.where(rand, 0, (a // len(POOLS) + a) % len(OFFSETS))
    off = np.where(pool == POOLS.index("tight"), OFFSETS.index("edge-unsafe"), off)  # press the tight tubes
    return rule, pool, off, rand


def _to_edge(v: np.ndarray, fallback: np.ndarray, cert, edge: float) -> np.ndarray:
    """Scale the directions v (rows) onto the level set V = ``edge``; zero rows take ``fallback``."""
    nv = cert.V(v, np.zeros_like(v))
    zero = nv <= 0
    v = np.where(zero[:, None], fallback, v)
    nv = np.where(zero, cert.V(fallback, np.zeros_like(fallback)), nv)
    return v * (edge / nv)[:, None]


def _lookahead_margin(sysm, region, X, U, W_lo, W_hi, tau, steps: int = 10) -> np.ndarray:
    """Smallest ∞-margin along one period of the subsystem alone (constant u; at ``steps`` sub-samples of
    the exact flow for affine f, else of RK4), the worst over a constant w at the centre and at the
    corners of W' (all in one batch).  A heuristic (it ranks adversarial starts), not a bound."""
    p, k = sysm.p, X.shape[0]
    ws = [0.5 * (W_lo + W_hi)]
    if p:
        bits = (np.arange(2 ** p)[:, None] >> np.arange(p)) & 1
        ws += list(np.where(bits == 1, W_hi, W_lo))
    nw = len(ws)
    Y = np.tile(X, (nw, 1))
    U = np.tile(U, (nw, 1))
    W = np.repeat(np.array(ws).reshape(nw, p), k, axis=0)
    if sysm.is_affine:
        # the exact flow at the same sub-samples, every one at once: x(jh) = Φ(jh)x₀ + Γ(jh)(Bu + Ew + c)
        # (rows :n of the augmented flow's powers).  The RK4 steps were ≈ 100 array calls per press, the
        # starts' largest cost for networks of many distinct small subsystems (1.7 of 5 s, 300 rooms)
        A, B, E, c = sysm.affine_matrices
        n = sysm.n
        F = _flow_powers(A, tau / steps, steps)                                # (steps, n, 2n)
        b = U @ B.T + c + (W @ E.T if p else 0.0)
        Z = np.einsum("jab,kb->jka", F[:, :, :n], Y) + np.einsum("jab,kb->jka", F[:, :, n:], b)
        worst = np.minimum(margin(region, Y), margin(region, Z.reshape(-1, n)).reshape(steps, -1).min(axis=0))
        return worst.reshape(nw, k).min(axis=0)
    worst = margin(region, Y)

    def track(Z):
        nonlocal worst
        worst = np.minimum(worst, margin(region, Z))

    rk4(sysm.fn_batch, Y, U, W, tau, steps, each=track)
    return worst.reshape(nw, k).min(axis=0)


def _press(sysm, region, cert, pts, u0, wbox, tau, edge, rng):
    """For each abstract start ``pts`` (input ``u0``): the real offset on the relation's edge (V = edge)
    whose first period comes closest to the unsafe set, and that smallest margin.

    Candidates: {−1, 0, 1}ⁿ and, for affine f, the support directions of every coordinate of the
    relation set along the period (argmax e_kᵀΦ(t)d over dᵀPd ≤ c is d ∝ P⁻¹Φ(t)ᵀe_k), each tried with
    a constant w at the centre and the corners of W' (:func:`_lookahead_margin`).
    """
    n = sysm.n
    dirs = _unit_directions(n, rng)
    if sysm.is_affine:
        A = sysm.affine_matrices[0]
        Pinv = np.linalg.inv(cert.P)
        sup = (Pinv[None] @ _powers(expm(A * tau / 5), 5).transpose(0, 2, 1)).transpose(0, 2, 1).reshape(-1, n)
        dirs = np.vstack([dirs, sup, -sup])
    k = pts.shape[0]
    fb = np.broadcast_to(np.eye(n)[0], (k, n))
    cand = np.stack([_to_edge(np.broadcast_to(v, (k, n)), fb, cert, edge) for v in dirs], axis=1)
    start = (pts[:, None, :] + cand).reshape(-1, n)
    worst = _lookahead_margin(sysm, region, start, np.repeat(u0, len(dirs), axis=0), *wbox, tau).reshape(k, -1)
    j = np.argmin(worst, axis=1)
    return worst[np.arange(k), j], cand[np.arange(k), j]


def _unit_directions(n: int, rng) -> np.ndarray:
    """Candidate directions for the 'towards the unsafe set' start: {−1, 0, 1}ⁿ∖0 (n ≤ 4), else axes + random."""
    if n <= 4:
        d = np.stack(np.meshgrid(*[np.arange(-1, 2)] * n, indexing="ij"), -1).reshape(-1, n).astype(float)
        return d[np.any(d != 0, axis=1)]
    return np.vstack([np.eye(n), -np.eye(n), rng.standard_normal((32, n))])


class _Integrator:
    """Dense-time integration of the whole network over one sampling period.

    All subsystems affine and ``Σn ≤ exact_max``: the exact flow of the network's affine ODE at K
    sub-samples, and per sub-interval the speed bound ``e^{|A|h}|ẋ(t_j)|`` (ẋ obeys v̇ = Av while the
    inputs are constant).  Otherwise fixed-step RK4, with the speed bound ``|ẋ_i(t_j)| + h‖[A_i E_i]‖∞
    e^{‖A‖∞h}‖ẋ(t_j)‖∞`` when every subsystem is affine (the same v̇ = Av, in norms, without forming the
    network's matrix), else χ_i = sup‖f_i‖∞ of the certificate.  Either way the margin between
    sub-samples t_j, t_{j+1} is at least ``(m_j + m_{j+1} − L_j h)/2`` (the ∞-distance is 1-Lipschitz;
    up to the integrator's error on the RK4 path).
    """

    def __init__(self, net, design, members, sysg, xcols, wcols, regions, ntot, mode: str = "auto",
                 exact_max: int = 256, vector_field: str = "fast"):
        self.net, self.members, self.sysg, self.xcols, self.wcols = net, members, sysg, xcols, wcols
        self.regions = regions
        self.ntot = ntot
        self.tau = design.tau
        self.offsets = np.cumsum([0] + [s.n for s in net.systems])
        self.N = len(net)
        affine = all(s.is_affine for s in sysg)
        if mode not in ("auto", "exact", "rk4"):
            raise ValueError(f"integrator must be 'auto', 'exact' or 'rk4', got {mode!r}")
        if mode == "exact" and not affine:
            raise ValueError("integrator='exact' needs every subsystem affine")
        self.exact = mode == "exact" or (mode == "auto" and affine and ntot <= exact_max)
        self.hermite = affine and not self.exact
        self.chi = np.array([float(design.certification[nm].chi.upper) for nm in net.names])
        self.group_of = np.asarray(design.groups)
        self.interpolated = 0          # sub-intervals refined by interpolation (RK4 path, affine f)
        self.affine = affine
        if affine:  # per subsystem ‖[A_i E_i]‖∞ (row sums), for the RK4 path's local speed bound
            self.a_row = np.zeros(self.N)
            for g, m in enumerate(members):
                Ai, _, Ei, _ = sysg[g].affine_matrices
                self.a_row[m] = float((np.abs(Ai).sum(axis=1) + np.abs(Ei).sum(axis=1)).max())
            self.a = float(self.a_row.max())
        self._cache: dict[int, tuple] = {}
        self._setup_margins()
        if vector_field not in ("fast", "generic"):
            raise ValueError(f"vector_field must be 'fast' or 'generic', got {vector_field!r}")
        self.fast = vector_field == "fast"
        if self.fast:
            self._setup_field()
        if self.exact:
            A = np.zeros((ntot, ntot))
            for g, m in enumerate(members):
                Ai, Bi, Ei, ci = sysg[g].affine_matrices
                for r in range(m.size):
                    rows = xcols[g][r]
                    A[np.ix_(rows, rows)] += Ai
                    if sysg[g].p:
                        np.add.at(A, (rows[:, None], wcols[g][r][None, :]), Ei)
            self.A = A

    def drift(self, u) -> np.ndarray:
        """Constant part b (R, ntot) of ẋ = Ax + b for the period's inputs (exact mode)."""
        R = u[0].shape[0]
        b = np.zeros((R, self.ntot))
        for g in range(len(self.members)):
            _, Bi, _, ci = self.sysg[g].affine_matrices
            b[:, self.xcols[g]] = u[g] @ Bi.T + ci
        return b

    def _ops(self, K: int, block: int):
        """``[Φ(jh) ∫₀^{jh} e^{As} ds]`` for j = 1..block (h = τ/K; ``(block, n, 2n)``: the flow of the
        stacked ``[x b]``) and e^{|A|h}; cached per (K, block),
        at most ``EXACT_CACHE_BYTES`` of them kept (the oldest dropped first: the base resolution is
        used every period, a refinement level now and then)."""
        key = (K, block)
        if key not in self._cache:
            h = self.tau / K
            F = _flow_powers(self.A, h, block)                           # (block, n, 2n): rows :n only
            self._cache[key] = (F, expm(np.abs(self.A) * h))
            while len(self._cache) > 1 and sum(v[0].base.nbytes for v in self._cache.values()) > EXACT_CACHE_BYTES:
                self._cache.pop(next(k for k in self._cache if k != key))
        return self._cache[key]

    def _setup_margins(self):
        """Per-state bounds for :meth:`margins`: every class whose region has a :func:`box_form` is
        evaluated on the whole ``(…, ntot)`` state at once (columns of the network, no gather per
        class); the others (polytopes, ellipsoids, unions) through :func:`margin` per class."""
        n_all = np.diff(self.offsets)
        self.n_common = int(n_all[0]) if n_all.size and np.all(n_all == n_all[0]) else 0
        self.lo_neg = np.full(self.ntot, -np.inf)   # classes not in box form: +inf room, overwritten per class
        self.hi = np.full(self.ntot, np.inf)
        self.holes: list[tuple[np.ndarray, np.ndarray]] = []
        self.generic: list[int] = []
        forms = [box_form(r) for r in self.regions]
        layers = max([len(f[2]) for f in forms if f is not None], default=0)
        hl = np.full((layers, self.ntot), np.inf)   # lo_k − x = +inf: no hole there
        hh = np.full((layers, self.ntot), np.inf)
        for g, f in enumerate(forms):
            cols = self.xcols[g]
            if f is None:
                self.generic.append(g)
                continue
            self.lo_neg[cols] = f[0]
            self.hi[cols] = f[1]
            for k, (a, b) in enumerate(f[2]):
                hl[k, cols], hh[k, cols] = a, b
        self.holes = [(hl[k], hh[k]) for k in range(layers)]

    def _segment(self, d: np.ndarray, op) -> np.ndarray:
        """Per subsystem ``op``-reduction (np.minimum / np.maximum) of ``d (…, ntot)`` over its own
        coordinates → ``(…, N)``: column by column on a reshaped view when all subsystems have the
        same dimension (numpy's reduceat and short-axis reductions are slow), else reduceat."""
        n = self.n_common
        if n:
            v = d.reshape(d.shape[:-1] + (self.N, n))
            out = v[..., 0].copy()
            for j in range(1, n):
                op(out, v[..., j], out=out)
            return out
        return op.reduceat(d, self.offsets[:-1], axis=-1)

    def margins(self, xs: np.ndarray):
        """``(…, N)`` ∞-margins of the states ``xs (…, ntot)`` and whether each is actually unsafe."""
        lead = xs.shape[:-1]
        if self.fast:
            # box-form classes, all at once: min(x − lo, hi − x) and, per hole, max(lo_k − x, x − hi_k)
            d = xs - self.lo_neg
            np.minimum(d, self.hi - xs, out=d)
            out = self._segment(d, np.minimum)
            for hl, hh in self.holes:
                e = hl - xs
                np.maximum(e, xs - hh, out=e)
                np.minimum(out, self._segment(e, np.maximum), out=out)
            classes = self.generic
        else:
            out = np.empty(lead + (self.N,))
            classes = range(len(self.members))
        for g in classes:
            m = self.members[g]
            pts = xs[..., self.xcols[g]].reshape(-1, self.sysg[g].n)
            out[..., m] = margin(self.regions[g], pts).reshape(lead + (m.size,))
        # a state that blew up (NaN) is outside every region: NaN ≤ 0 is False, so it would have counted
        # as safe, with a NaN margin that the run's minimum then ignores or propagates
        nan = np.isnan(out)
        if nan.any():
            out[nan] = -np.inf
        unsafe = np.zeros(lead + (self.N,), bool)
        sus = out <= 0                      # margin 0 is unsafe for an open complement only: ask the set
        if sus.any():
            for g, m in enumerate(self.members):
                sm = sus[..., m]
                if not sm.any():
                    continue
                idx = np.nonzero(sm)
                cols = self.xcols[g][idx[-1]]                              # (k, n): the suspects' coordinates
                pts = xs[tuple(i[:, None] for i in idx[:-1]) + (cols,)]
                sub = np.zeros(sm.shape, bool)
                sub[idx] = ~self.regions[g].contains(pts)
                unsafe[..., m] = sub
        return out, unsafe

    def _speed(self, v: np.ndarray) -> np.ndarray:
        """Per subsystem max over its own components of |v| (``(…, ntot)`` → ``(…, N)``)."""
        return self._segment(np.abs(v), np.maximum)

    def _setup_field(self):
        """The vector field for :meth:`period`, evaluated per distinct class on all its members at once.

        Affine classes: one sparse matrix of the network (``A_i`` on a subsystem's own rows, ``E_i`` on
        its neighbours' columns) times the state plus the period's constant drift ``B_i u + c_i`` — no
        CasADi evaluation and no (x, u, w) stacking per call.  Nonlinear classes: their numpy kernel on
        the stacked (runs × members) rows, written in place.
        """
        from scipy.sparse import coo_matrix

        rows, cols, vals = [], [], []
        self.nonlin = []
        for g, m in enumerate(self.members):
            s = self.sysg[g]
            if not s.is_affine:
                self.nonlin.append(g)
                continue
            Ai, _, Ei, _ = s.affine_matrices
            xc = self.xcols[g]                                            # (M, n)
            rows.append(np.broadcast_to(xc[:, :, None], (m.size, s.n, s.n)).ravel())
            cols.append(np.broadcast_to(xc[:, None, :], (m.size, s.n, s.n)).ravel())
            vals.append(np.broadcast_to(Ai[None], (m.size, s.n, s.n)).ravel())
            if s.p:
                wc = self.wcols[g]                                        # (M, p)
                rows.append(np.broadcast_to(xc[:, :, None], (m.size, s.n, s.p)).ravel())
                cols.append(np.broadcast_to(wc[:, None, :], (m.size, s.n, s.p)).ravel())
                vals.append(np.broadcast_to(Ei[None], (m.size, s.n, s.p)).ravel())
        # nonlinear classes of one shape (the same expression graph, other coefficients: one compiled kernel,
        # abstraction._codegen) are evaluated in one call, each row with its class's constants; a class
        # without a compiled form keeps its numpy kernel.  A ring of 6 distinct pendulums made 6 numpy
        # evaluations of 120 rows per RK4 stage (≈ 10⁵ calls a run), now one of 720 rows.
        from ._codegen import compile_system

        self._np_classes, self._shapes, self._km = [], [], {}
        by: dict[str, list] = {}
        for g in self.nonlin:
            kern = compile_system(self.sysg[g], "rk4")
            if kern is None:
                self._np_classes.append(g)
            else:
                by.setdefault(kern.shape_key, []).append((g, kern))
        for lst in by.values():
            gs = [g for g, _ in lst]
            s = self.sysg[gs[0]]
            KM = np.concatenate([np.broadcast_to(k.K, (self.members[g].size, k.K.size)) for g, k in lst])
            widx = np.concatenate([self.wcols[g] for g in gs]) if s.p else None
            self._shapes.append((gs, lst[0][1].field_rows, np.concatenate([self.xcols[g] for g in gs]), widx,
                                 np.ascontiguousarray(KM, float), s.n, s.m, s.p))
        cat = (lambda a: np.concatenate(a)) if rows else (lambda a: np.zeros(0))
        # duplicates (a neighbour listed twice) are summed, as f sums the E columns
        self.A_sp = coo_matrix((cat(vals), (cat(rows).astype(np.int64), cat(cols).astype(np.int64))),
                               shape=(self.ntot, self.ntot)).tocsr()
        self._u_key = None

    def _drift_any(self, u) -> np.ndarray:
        """``B_i u + c_i`` on the rows of the affine classes, 0 on the others; cached for the list ``u``
        (a period passes the same list to every evaluation)."""
        if self._u_key is not None and self._u_key[0] is u:
            return self._u_key[1]
        R = u[0].shape[0]
        b = np.zeros((R, self.ntot))
        for g in range(len(self.members)):
            if g in self.nonlin:
                continue
            _, Bi, _, ci = self.sysg[g].affine_matrices
            b[:, self.xcols[g]] = u[g] @ Bi.T + ci
        self._u_key = (u, b)     # holding u keeps its id from being reused
        return b

    def field(self, xv: np.ndarray, u) -> np.ndarray:
        """ẋ of the network at the states ``xv (R, ntot)`` under the per-class inputs ``u``."""
        R = xv.shape[0]
        dx = np.empty((R, self.ntot))
        np.add((self.A_sp @ xv.T).T, self._drift_any(u), out=dx)
        for k, (gs, kernel, xidx, widx, KM, n, m, p) in enumerate(self._shapes):
            Mt = xidx.shape[0]
            Z = np.empty((R, Mt, n + m + p))
            Z[..., :n] = xv[:, xidx]
            Z[..., n:n + m] = (u[gs[0]].reshape(R, Mt, m) if len(gs) == 1 else
                               np.concatenate([u[g].reshape(R, self.members[g].size, m) for g in gs], axis=1))
            if p:
                Z[..., n + m:] = xv[:, widx]
            KR = self._km.get((k, R))
            if KR is None:     # the constants of every row: the classes' own, for each of the R runs
                KR = self._km[(k, R)] = np.ascontiguousarray(np.tile(KM, (R, 1)))
            out = np.empty((R * Mt, n))
            kernel(KR, Z.reshape(R * Mt, -1), out)
            dx[:, xidx] = out.reshape(R, Mt, n)
        for g in self._np_classes:
            s, m = self.sysg[g], self.members[g]
            k = R * m.size
            Z = np.empty((R, m.size, s.n + s.m + s.p))
            Z[..., :s.n] = xv[:, self.xcols[g]]
            Z[..., s.n:s.n + s.m] = u[g].reshape(R, m.size, s.m)
            if s.p:
                Z[..., s.n + s.m:] = xv[:, self.wcols[g]]
            dx[:, self.xcols[g]] = s._np(Z.reshape(k, -1)).reshape(R, m.size, s.n)
        return dx

    def period(self, x0, u, K: int, m0, deriv, keep=None, resolution: float = 0.1, max_virtual: int = 4096):
        """Integrate one period from x0 (R, ntot) with K sub-samples; ``m0``: margins at x0.

        Returns ``x_end`` and, per (run, subsystem), ``m_min`` (smallest sub-sample margin), ``ratio``
        (largest ``L_j h / min(m_j, m_{j+1})`` over the sub-intervals whose margins are positive),
        ``lower`` (the bound no state between sub-samples went below) and ``unsafe``; plus the
        sub-sample states of the rows ``keep`` (``(K, len(keep), ntot)``, or None).  On the RK4 path
        with affine f, sub-intervals whose ratio exceeds ``resolution`` are refined in place by cubic
        Hermite interpolation (see :meth:`_hermite`) instead of integrating the network again.
        """
        R = x0.shape[0]
        h = self.tau / K
        m_min = np.full((R, self.N), np.inf)
        ratio = np.zeros((R, self.N))
        lower = np.full((R, self.N), np.inf)
        unsafe = np.zeros((R, self.N), bool)
        rec = [] if keep is not None else None
        m_prev = m0
        if self.exact:
            b = self.drift(u)
            block = exact_block(K, self.ntot)
            F, Eh = self._ops(K, block)
            x = x0
            j = 0
            while j < K:
                nb = min(block, K - j)
                # x(t_j) = Φ(jh) x + Ψ(jh) b for the block's sub-samples, one batched BLAS product of the
                # stacked [x b] (two einsums took 4.0 ms a period for 120 runs × 32 states, this 0.3 ms;
                # the transposed view is passed to BLAS as it is, not copied)
                xs = np.matmul(np.concatenate([x, b], axis=1), F[:nb].transpose(0, 2, 1))
                starts = np.concatenate([x[None], xs[:-1]], axis=0)           # states at t_j of each sub-interval
                L = self._speed(np.abs(starts @ self.A.T + b[None]) @ Eh.T)   # (nb, R, N)
                mg, bad = self.margins(xs)
                r_, lo_ = _pieces(np.concatenate([m_prev[None], mg[:-1]], axis=0), mg, L * h)
                ratio = np.maximum(ratio, r_.max(axis=0))
                lower = np.minimum(lower, lo_.min(axis=0))
                m_min = np.minimum(m_min, mg.min(axis=0))
                unsafe |= bad.any(axis=0)
                if rec is not None:
                    rec.append(xs[:, keep])
                x = xs[-1]
                m_prev = mg[-1]
                j += nb
            return x, m_min, ratio, lower, unsafe, (np.concatenate(rec, axis=0) if rec is not None else None)
        x = x0
        L = np.broadcast_to(self.chi, (R, self.N))
        grow = h * self.a_row * np.exp(self.a * h) if self.affine else None
        k1 = deriv(x, u)
        for _ in range(K):
            if grow is not None:  # |v_i(t)| ≤ |v_i(t_j)| + h‖[A_i E_i]‖∞ e^{‖A‖h}‖v(t_j)‖∞ on the sub-interval
                vmax = np.abs(k1).max(axis=1, keepdims=True)
                L = self._speed(k1) + grow[None] * vmax
            x_new = rk4_step(lambda y, uu, _w: deriv(y, uu), x, u, None, h, k1=k1)
            k1_new = deriv(x_new, u) if grow is not None else None   # ẋ at the end: next step's k1
            mg, bad = self.margins(x_new)
            unsafe |= bad
            r_, lo_ = _pieces(m_prev, mg, L * h)
            need = r_ > resolution
            if grow is not None and need.any():
                self.interpolated += int(need.sum())
                eh = h ** 4 / 384 * self.a ** 3 * np.exp(self.a * h) * vmax[:, 0]   # interpolation error
                r_v, lo_v, m_v, bad_v = self._hermite(need, x, x_new, k1, k1_new, L, h, m_prev, mg, eh,
                                                      resolution, max_virtual)
                r_, lo_ = np.where(need, r_v, r_), np.where(need, lo_v, lo_)
                m_min = np.minimum(m_min, m_v)
                unsafe |= bad_v
            ratio = np.maximum(ratio, r_)
            lower = np.minimum(lower, lo_)
            m_min = np.minimum(m_min, mg)
            m_prev = mg
            if rec is not None:
                rec.append(x_new[keep][None])
            x = x_new
            k1 = k1_new if grow is not None else None
            if k1 is None:
                k1 = deriv(x, u)
        return x, m_min, ratio, lower, unsafe, (np.concatenate(rec, axis=0) if rec is not None else None)

    def _hermite(self, need, x0, x1, v0, v1, L, h, m0, m1, eh, resolution, max_virtual):
        """Virtual sub-samples of the (run, subsystem) sub-intervals in ``need``.

        The cubic Hermite interpolant of a subsystem's own coordinates from x and ẋ at both ends is
        within ``eh = h⁴/384·sup|x⁗|`` of the trajectory (x⁗ = A³ẋ for affine f, bounded through
        ‖A‖∞); its margins, lowered by eh, at ``M`` equal pieces (M a power of two, enough for the
        coarse ratio to fall below ``resolution``) replace the coarse sub-interval.  Returns
        ``ratio, lower, m_min, unsafe`` of shape (R, N) (neutral where not refined).
        """
        rr, ii = np.nonzero(need)
        ratio0 = L[rr, ii] * h / np.minimum(m0[rr, ii], m1[rr, ii])
        M = int(min(max_virtual, 2 ** int(np.ceil(np.log2(max(2.0, ratio0.max() / resolution))))))
        sv = np.arange(1, M) / M
        hb = np.stack([2 * sv**3 - 3 * sv**2 + 1, sv**3 - 2 * sv**2 + sv, -2 * sv**3 + 3 * sv**2, sv**3 - sv**2])
        mv = np.empty((M + 1, rr.size))
        mv[0], mv[M] = m0[rr, ii], m1[rr, ii]
        bad_v = np.zeros(need.shape, bool)
        # the groups with refined sub-intervals only, each once (a scan of every group per call was 1.9 s
        # of the 1000-room loop, most of them with nothing to refine)
        gi = self.group_of[ii]
        order = np.argsort(gi, kind="stable")
        present, starts = np.unique(gi[order], return_index=True)
        for g, sel in zip(present, np.split(order, starts[1:])):
            n = self.sysg[g].n
            cols = self.offsets[ii[sel]][:, None] + np.arange(n)[None]
            r = rr[sel][:, None]
            ends = np.stack([x0[r, cols], h * v0[r, cols], x1[r, cols], h * v1[r, cols]])   # (4, k, n)
            pts = np.einsum("bs,bkn->skn", hb, ends).reshape(-1, n)
            mg = margin(self.regions[g], pts)
            sus = np.flatnonzero(mg <= 0)
            if sus.size:
                bad = np.zeros(mg.shape, bool)
                bad[sus] = ~self.regions[g].contains(pts[sus])
                hit = bad.reshape(M - 1, -1).any(axis=0)
                bad_v[rr[sel][hit], ii[sel][hit]] = True
            mv[1:M, sel] = mg.reshape(M - 1, -1) - eh[rr[sel]][None]
        r_, lo_ = _pieces(mv[:-1], mv[1:], L[rr, ii][None] * (h / M))
        ratio = np.zeros(need.shape)
        lower = np.full(need.shape, np.inf)
        m_min = np.full(need.shape, np.inf)
        ratio[rr, ii] = r_.max(axis=0)
        lower[rr, ii] = lo_.min(axis=0)
        m_min[rr, ii] = mv.min(axis=0)
        return ratio, lower, m_min, bad_v


class _CellNorm:
    """The growth relation's stand-in for a certificate in :func:`simulate`'s start geometry: V is the
    ∞-distance, P = I, α = 1, so ``α·ε`` with ε = η is the cell radius and "the relation's edge" is the
    cell's boundary (the feedback refinement relates a real state to the cell that contains it)."""

    def __init__(self, n: int):
        self.P = np.eye(n)
        self.P_half = np.eye(n)
        self.alpha_lo = 1.0

    @staticmethod
    def V(x: np.ndarray, xp: np.ndarray) -> np.ndarray:
        return np.abs(np.atleast_2d(x) - np.atleast_2d(xp)).max(axis=1)


def _feedback_refine(grid: Grid, q1: np.ndarray, lo: np.ndarray, hi: np.ndarray, ok: np.ndarray):
    """Feedback refinement of the growth relation: the new abstract state is the cell containing the
    real successor ``q1`` (the nearest grid point), which must be one of the stored post's cells.

    Returns the flat cells, ``ratio`` = max_k |q1_k − x̂_k|/η_k (≤ 1: the state is in its cell; > 1: it
    left every cell of the grid) and ``viol``: not in a cell, or the cell is not in the (valid) post —
    a broken growth bound, never noise."""
    shp = np.array(grid.shape)
    base = np.rint((q1 - grid.first) / grid.spacing).astype(np.int64)
    cell = np.clip(base, 0, shp - 1)
    ratio = (np.abs(q1 - (grid.first + grid.spacing * cell)) / grid.eta).max(axis=1)
    ratio = np.where(np.isnan(ratio), np.inf, ratio)    # a state that blew up is in no cell
    in_post = ok & np.all((cell >= lo) & (cell <= hi), axis=1)
    viol = (ratio > 1 + 1e-9) | ~in_post
    return grid.flat_index(cell), ratio, viol


def _pieces(m_a, m_b, Lh):
    """Per sub-interval with end margins m_a, m_b and speed bound × length Lh: the resolution ratio
    ``Lh / min(m_a, m_b)`` (0 where a margin is ≤ 0 — a violation, reported as such) and the lower
    bound ``(m_a + m_b − Lh)/2`` of the margin inside it."""
    mm = np.minimum(m_a, m_b)
    pos = mm > 0
    return np.where(pos, Lh, 0) / np.where(pos, mm, 1), 0.5 * (m_a + m_b - Lh)


@lru_cache(maxsize=256)
def _box_offsets(widths: tuple[int, ...]) -> np.ndarray:
    """The index offsets of a box of ``widths`` in raster order, ``(∏ widths, n)``, read-only: the
    refinement asks for the same few boxes every period (a meshgrid per call was 0.4 s of a 16-subsystem
    loop's 4 s)."""
    offs = np.stack(np.meshgrid(*[np.arange(k) for k in widths], indexing="ij"), -1).reshape(-1, len(widths))
    offs.flags.writeable = False
    return offs


def _related_successors(grid, cert, aeps, rho0, q1, lo, hi, rule, score, mem, rng, window_cap,
                        cells: int = 1 << 19):
    """The refinement's successor choice for the rows ``q1 (Q, n)`` (real states after a period) with
    stored posts ``[lo, hi] (Q, n)``: per row a related stored successor picked by its ``rule`` (0 the
    nearest, 1 the farthest, 2 the worst by ``score``), the nearest post point where none is related.
    Returns its flat index ``(Q,)`` and ``V/(αε)`` of the nearest related candidate ``(Q,)`` (> 1: the
    relation is broken).

    The candidates of a row are the grid points of its post inside the relation set's box around q'
    (half-widths ``rho0`` = αε·√diag P⁻¹), all of them up to ``window_cap`` per row, else a random
    sample.  A row that wants only the nearest point (rule 0) searches a smaller box, exactly: the
    post point x₀ nearest to q' on the grid (q' rounded, clipped to the post) has V(q', x₀) = v₀, so the
    nearest post point lies in the ellipsoid V ≤ min(v₀, αε) — within √diag P⁻¹ · min(v₀, αε) of q' per
    axis (|e_k| ≤ V·√(P⁻¹)_kk) — and, that box being a sub-box in the same raster order, ties resolve
    as in the full box.  Rows are taken per rule group in chunks of at most ``cells`` candidates
    (≈ 50 MiB of temporaries): those of a network of 10⁶ subsystems would otherwise take several GiB."""
    Q, n = q1.shape
    nq = np.empty(Q, np.int64)
    rel = np.empty(Q)
    shape = np.array(grid.shape)
    base = np.rint((q1 - grid.first) / grid.spacing).astype(np.int64)
    x0 = np.clip(base, lo, hi)
    v0 = cert.V(q1, grid.first + grid.spacing * x0) if Q else np.zeros(0)
    shrink = np.where(rule == 0, np.minimum(v0 / aeps * (1 + 1e-9) + 1e-12, 1.0), 1.0)
    rho = rho0[None, :] * shrink[:, None]
    clo = np.maximum(lo, np.ceil((q1 - rho - grid.first) / grid.spacing - 1e-9).astype(np.int64))
    chi_ = np.minimum(hi, np.floor((q1 + rho - grid.first) / grid.spacing + 1e-9).astype(np.int64))
    width = np.maximum(chi_ - clo + 1, 0)
    for rows in (np.flatnonzero(rule == 0), np.flatnonzero(rule != 0)):
        if rows.size == 0:
            continue
        per_row = int(min(np.prod(width[rows].max(axis=0)), window_cap))
        step = max(1, cells // max(per_row, 1))
        for a in range(0, rows.size, step):
            r = rows[a:a + step]
            c_lo, c_hi, w = clo[r], chi_[r], width[r]
            wmax = np.maximum(w.max(axis=0), 1)  # ≥ 1 candidate: rows of width 0 are marked invalid below
            if np.prod(wmax) <= window_cap:      # every point of the candidate box
                cand = c_lo[:, None, :] + _box_offsets(tuple(int(k) for k in wmax))[None]   # (q, C, n)
            else:                                # too many: a random sample of each row's box (any related
                frac = rng.random((r.size, window_cap, n))                       # successor is allowed)
                cand = c_lo[:, None, :] + np.floor(frac * w[:, None, :]).astype(np.int64)
                cand[:, 0] = np.clip(base[r], c_lo, c_hi)
            valid = np.all(cand <= c_hi[:, None, :], axis=2) & np.all(w > 0, axis=1)[:, None]
            e = q1[r, None, :] - (grid.first + grid.spacing * cand)
            v = np.sqrt(np.sum((e @ cert.P) * e, axis=2))
            vv = np.where(valid, v, np.inf)
            near_i = np.argmin(vv, axis=1)
            best_v = vv[np.arange(r.size), near_i]
            empty = ~np.isfinite(best_v)
            if empty.any():                  # the post misses the relation box: measure V to its nearest point
                best_v[empty] = v0[r][empty]
            rel[r] = best_v / aeps           # the relation needs *some* related stored successor
            rr = rule[r]
            if rr.any():
                related = valid & (v <= aeps * (1 + 1e-9))
                flat = np.ravel_multi_index(tuple(np.clip(cand, 0, shape - 1).transpose(2, 0, 1)), grid.shape)
                # worst: most steps to go (then largest V); reach-avoid's safety phase: closest to unsafe
                sc = score(flat, v, aeps, mem[r], q1[r])
                pick = np.where(rr[:, None] == 1, np.where(related, v, -np.inf),
                                np.where(related, sc, -np.inf)).argmax(axis=1)
                use = (rr > 0) & related.any(axis=1)
                choice = np.where(use, pick, near_i)
            else:
                choice = near_i
            chosen = cand[np.arange(r.size), choice]
            chosen = np.where(empty[:, None], x0[r], chosen)   # no related point: the nearest post point
            nq[r] = grid.flat_index(np.clip(chosen, 0, shape - 1))
    # a real state that blew up (NaN) is related to nothing: NaN > 1 is False, so it had counted as related
    return nq, np.where(np.isnan(rel), np.inf, rel)


# the exact network flow's operators kept across periods (_Integrator._ops); with one level's entry
# beyond it, what abstraction.memory charges the simulation for them
EXACT_CACHE_BYTES = 64 << 20


def exact_block(K: int, ntot: int) -> int:
    """Sub-steps per batch of the exact flow (``Integrator.advance``): ≤ 512, ≤ 2²⁴ words of (2n)² each."""
    return int(min(K, 512, max(1, (1 << 24) // (4 * ntot ** 2))))


def _flow_powers(A: np.ndarray, h: float, K: int) -> np.ndarray:
    """``[Φ(jh)  ∫₀^{jh} e^{As} ds]`` for j = 1..K, ``(K, n, 2n)``: the flow of ẋ = Ax + b with b constant
    (x(jh) = Φ(jh)x₀ + Ψ(jh)b), as the top rows of the powers of the augmented flow e^{[[A, I], [0, 0]]h}."""
    n = A.shape[0]
    aug = np.zeros((2 * n, 2 * n))
    aug[:n, :n], aug[:n, n:] = A, np.eye(n)
    return _top_powers(expm(aug * h), n, K)


def _top_powers(F: np.ndarray, n: int, K: int) -> np.ndarray:
    """Rows ``:n`` of ``F^j`` for j = 1..K, ``(K, n, F.shape[0])``, by doubling into one preallocated
    array.  The whole powers were (2n)² each, held twice over by the doubling's concatenations and kept
    alive under views: 600 MiB for a 120-state network refined to 320 sub-steps (a user's 60 rooms,
    twice the memory plan); the top rows are all the flow needs (the lower block of F stays [0 I])."""
    N = F.shape[0]
    out = np.empty((K + 1, n, N))
    out[0] = np.eye(N)[:n]
    P, m = F, 1
    while m < K + 1:
        k = min(m, K + 1 - m)
        np.matmul(out[:k], P, out=out[m:m + k])
        m += k
        if m < K + 1:
            P = P @ P
    return out[1:]


def simulate(ctrls: NetworkControllers, *, runs: int = 120, seed: int = 0, substeps: int = 20,
             record: int = 256, record_runs: int = 16, resolution: float = 0.1, max_substeps: int = 1 << 14,
             horizon_factor: float = 2.0, window_cap: int = 4096, static: bool = True,
             integrator: str = "auto", progress: Progress | None = None,
             vector_field: str = "fast", processes: int = 1) -> ClosedLoopResult:
    """Run every local controller on the real network from ``runs`` initial states, adversarial ones mixed in.

    Every 4th run starts at random (a random winning state, a real state uniform in its relation
    set); the others combine an abstract start pool and a real offset (:func:`_mix`), and the runs
    cycle through the successor rules ``RULES``:

    * pools — a random winning state; the winning domain's boundary; winning states next to unsafe
      cells; the longest-reach cells; the tightest cells (smallest tube clearance of the static check,
      or of :func:`abstraction.verification.start_clearance`, re-ranked by :func:`_press`);
    * offsets — uniform in the relation set {V ≤ αε}; on its edge (V = αε) along the vector field
      f(x̂, û, w_c), along the least-contracted direction of the period's flow (affine f), or in the
      edge direction whose first period (the subsystem alone under û, w constant at the centre or a
      corner of W') comes closest to the unsafe set (:func:`_press`); tight cells always take the last;
    * successor rules — every stored successor x̂' of (q̂, û) with V(q', x̂') ≤ αε is allowed by the
      refinement: the nearest (smallest V), the farthest (largest V) or the worst (most steps to go
      in the reach phase, the cell closest to the unsafe set in the safety phase).  The candidates
      are all grid points of the stored post within the relation set's box around q' (a random
      sample of ``window_cap`` of them where there are more).

    The horizon is ``horizon_factor`` × the longest reach bound of the chosen starts (the safety
    phase is simulated as long as the reach phase).  Dense time: ``substeps`` sub-samples per period;
    wherever a sub-interval's speed bound L gives ``L·h > resolution · margin`` it is refined (the
    run's period integrated again with 2ᵏ× the sub-steps, up to ``max_substeps``, or interpolated on
    the RK4 path with affine f) — so no excursion between sub-samples can hide: the state stays
    ≥ margin·(1 − resolution/2) from the unsafe set there.  This is the "sup‖f‖·h below a tenth of
    the smallest margin" rule, applied locally with the local speed bound (where the margin is
    larger the sub-steps may be), so the reported smallest margin is resolved to 5 % and a cheap
    demo stays cheap.
    ``static``: also run the static check of every controlled pair (``ClosedLoopResult.static``).
    Traces are kept for the first ``record_runs`` runs and ``record`` subsystems (verdicts cover all).
    ``integrator``: ``'exact'`` (the affine network's flow), ``'rk4'`` or ``'auto'`` (exact when every
    subsystem is affine and the network has at most 256 states).
    ``vector_field``: ``'fast'`` (per distinct class: affine classes as one sparse network matrix
    plus the period's drift, nonlinear ones on their stacked rows; box-form regions' margins on the
    whole state at once) or ``'generic'`` (every class through ``fn_batch`` and :func:`margin`, the
    reference the fast path is tested against).
    ``processes``: at most this many lock-step processes (forked; :func:`_sim_parts` decides, one for a
    short loop or a huge state), each refining its share of the distinct subsystems.  The result does
    not depend on it: every distinct subsystem draws its sampled candidates from its own random
    stream, and every process integrates the same network on the same inputs.
    """
    if isinstance(processes, bool) or not isinstance(processes, (int, np.integer)) or processes < 1:
        raise ValueError(f"processes must be an integer >= 1, got {processes!r}")
    t0 = time.perf_counter()
    net, design = ctrls.network, ctrls.design
    tau = design.tau
    N = len(net)
    runs_requested = runs
    runs = simulated_runs(runs, N)  # huge networks: fewer runs, each still covering every subsystem
    offsets, widx = _layout(net)
    ntot = int(offsets[-1])
    groups = design.groups
    G = int(groups.max()) + 1
    members = [np.flatnonzero(groups == g) for g in range(G)]
    loc = [ctrls.locals[m[0]] for m in members]
    sysg = [net.systems[m[0]] for m in members]
    # growth-bound subsystems have no certificate: their start geometry is the cell (∞-norm, radius η)
    cert = [design.certification[net.names[m[0]]].certificate or _CellNorm(sysg[g].n) for g, m in enumerate(members)]
    growth = [lc.relation == "growth" for lc in loc]
    aeps = [c.alpha_lo * lc.epsilon for c, lc in zip(cert, loc)]
    # what holds on dense time forever: B ∩ X' (X' for Reach, whose B binds only until the target —
    # that part is the static check's tube)
    regions = [BoxSet(s.X.lower, s.X.upper) if isinstance(lc.spec, Reach) else safe_region(lc.spec, s.X)
               for lc, s in zip(loc, sysg)]
    # every controller's memory beside the real state (abstraction.specs): reach-avoid's target bit,
    # the game controllers' automaton state and pursued target
    # (each cell's margin, for the safety-phase score, is computed when first used: in the process that
    # refines the subsystem — 0.4 s of 16 distinct 2-D subsystems at η = 0.004)
    pol = [policy_for(loc[g], partial(_cell_margins, regions[g], loc[g].grid)) for g in range(G)]
    xcols = [offsets[m][:, None] + np.arange(sysg[g].n)[None] for g, m in enumerate(members)]
    wcols = [np.stack([widx[i] for i in m]) if sysg[g].p else np.zeros((len(m), 0), np.int64)
             for g, m in enumerate(members)]
    Ph = [c.P_half for c in cert]
    Pih = [np.linalg.inv(p) for p in Ph]
    # affine one-period flows: the least-contracted start direction
    flows = []
    for g in range(G):
        s = sysg[g]
        if s.is_affine:
            A, B, E, c0 = s.affine_matrices
            flows.append(flow_operators(A, np.hstack([B, E, c0[:, None]]), tau)[0])
        else:
            flows.append(None)
    wbox = [(net.W(net.names[m[0]]).lower, net.W(net.names[m[0]]).upper) if sysg[g].p else (np.zeros(0),) * 2
            for g, m in enumerate(members)]
    wcen = [0.5 * (lo + hi) for lo, hi in wbox]

    # -- starts ------------------------------------------------------------------------------------
    stc = static_check(ctrls, progress=progress) if static else None
    rule_of, pool_of, off_of, rand_of = _mix(runs)
    clear_of = {} if stc is None else {sc.name: sc.clearance for sc in stc.subsystems}
    def horizon(longest: int) -> int:
        """Periods simulated for starts whose longest reach bound is ``longest``.  The safety phase needs
        a horizon of its own: a pure safety spec has reach bound 0, and "stay in B forever" checked over
        2 samples would say nothing — at least MIN_SAFETY_STEPS periods."""
        return max(int(np.ceil(horizon_factor * longest)), longest + 1, MIN_SAFETY_STEPS,
                   *[p_.horizon() for p_ in pol if hasattr(p_, "horizon")])

    # from the controllers' step bounds (≥ the starts'): only to decide the split, before the starts
    T_est = horizon(max(int(p_.state_steps().max(initial=0)) for p_ in pol))

    def start_group(g: int, rng) -> np.ndarray:
        """Group g's starts (abstract states into QH, real states into X0, their step bounds into STEPS0)
        from its own random stream; returns the controllers' memory at the first sample."""
        m = members[g]
        s, lc, c = sysg[g], loc[g], cert[g]
        clear = clear_of.get(lc.name)
        pools = _start_pools(lc, start_clearance(ctrls, lc) if clear is None else clear, pol[g].state_steps())
        # the tightest cells, ranked by how close their first period can be pushed to the unsafe set
        tp = pools[POOLS.index("tight")][:128]
        if tp.size > 16 and np.any(pool_of == POOLS.index("tight")):
            tpts = lc.grid.points(tp)
            u_t = lc.inputs.points(np.maximum(pol[g].inputs(tp, pol[g].start(tp, tpts)), 0))
            worst_t = _press(s, regions[g], c, lc.grid.points(tp), u_t, wbox[g], tau, aeps[g] * (1 - 1e-9), rng)[0]
            pools[POOLS.index("tight")] = tp[np.argsort(worst_t, kind="stable")[:16]]
        pick = np.zeros((runs, m.size), np.int64)
        for k, pool in enumerate(pools):
            rows = np.flatnonzero(pool_of == k)
            pick[rows] = pool[rng.integers(0, pool.size, (rows.size, m.size))]
        QH[0][:, m] = pick
        flat = pick.ravel()
        pts = lc.grid.points(flat)
        kind = np.repeat(off_of, m.size)
        u0 = lc.inputs.points(np.maximum(pol[g].inputs(flat, pol[g].start(flat, pts)), 0))
        y = rng.standard_normal(pts.shape)
        y /= np.linalg.norm(y, axis=1, keepdims=True)
        d = (y * rng.uniform(0, 1, (pts.shape[0], 1)) ** (1 / s.n)) @ Pih[g].T * aeps[g]   # uniform inside
        if growth[g]:                                                            # uniform in the cell
            d = rng.uniform(-1, 1, pts.shape) * lc.grid.eta * (1 - 1e-9)
        edge = aeps[g] * (1 - 1e-9)

        sel = kind == 1                                                          # along the vector field
        if sel.any():
            W0 = np.broadcast_to(wcen[g], (int(sel.sum()), s.p))
            d[sel] = _to_edge(s.fn_batch(pts[sel], u0[sel], W0), y[sel], c, edge)
        sel = kind == 2                                                          # least-contracted direction
        if sel.any():
            if flows[g] is not None:
                _, _, Vt = np.linalg.svd(Ph[g] @ flows[g] @ Pih[g])
                top = Pih[g] @ Vt[0]
                sign = np.where(rng.random(int(sel.sum())) < 0.5, -1.0, 1.0)[:, None]
                d[sel] = _to_edge(sign * top[None], y[sel], c, edge)
            else:
                d[sel] = _to_edge(y[sel], y[sel], c, edge)
        sel = np.flatnonzero(kind == 3)        # towards the unsafe set (once per distinct start state)
        if sel.size:
            _, first, back = np.unique(flat[sel], return_index=True, return_inverse=True)
            d[sel] = _press(s, regions[g], c, pts[sel][first], u0[sel][first], wbox[g], tau, edge, rng)[1][back]
        X0[:, xcols[g]] = (pts + d).reshape(runs, m.size, -1)
        # the memory at the first sample, from the real start (LTL: its letter); the bound of each start
        mem_g = pol[g].start(pick.ravel(), X0[:, xcols[g]].reshape(-1, s.n))
        STEPS0[:, m] = pol[g].steps(pick.ravel(), mem_g).reshape(runs, m.size)
        return mem_g

    def deriv(xv, u):
        dx = np.empty_like(xv)
        R_ = xv.shape[0]
        for g, m in enumerate(members):
            Xg = xv[:, xcols[g]].reshape(-1, sysg[g].n)
            Wg = xv[:, wcols[g]].reshape(Xg.shape[0], sysg[g].p)
            dx[:, xcols[g]] = sysg[g].fn_batch(Xg, u[g].reshape(-1, sysg[g].m), Wg).reshape(R_, m.size, -1)
        return dx

    # the grid point of every state column from the abstract states (k, N), for the whole network at once:
    # column c is axis k of subsystem i, multi-index (q̂_i // stride_c) % shape_c (C order)
    c_sub, c_stride, c_shape = np.zeros(ntot, np.int64), np.zeros(ntot, np.int64), np.ones(ntot, np.int64)
    c_first, c_spacing = np.zeros(ntot), np.zeros(ntot)
    for g, m in enumerate(members):
        gr = loc[g].grid
        shp = np.array(gr.shape, np.int64)
        c_sub[xcols[g]] = m[:, None]
        c_stride[xcols[g]] = _strides(shp)[None]
        c_shape[xcols[g]], c_first[xcols[g]], c_spacing[xcols[g]] = shp[None], gr.first[None], gr.spacing[None]

    def abstract_coords(qh_):
        """The recorded columns' grid points of the abstract states ``qh_ (k, N)``: ``(k, rec_cols)``."""
        cs = rec_cols
        return c_first[cs] + c_spacing[cs] * ((qh_[:, c_sub[cs]] // c_stride[cs]) % c_shape[cs])

    integ = _Integrator(net, design, members, sysg, xcols, wcols, regions, ntot, integrator,
                        vector_field=vector_field)
    if integ.fast:
        deriv = integ.field  # noqa: F811 - the per-class field replaces the generic one above
    # recorded subsystems: all up to `record`, else `record` spread evenly over the network (a sample
    # of every part of a long cascade, not only its head)
    rec = np.arange(N) if N <= record else np.unique(np.linspace(0, N - 1, record).round().astype(np.int64))
    rec_cols = np.concatenate([np.arange(offsets[i], offsets[i + 1]) for i in rec])
    keep = np.arange(min(runs, record_runs))
    # related candidates lie in the stored post ∩ the relation set's box around q' (ρ₀ = αε√diag P⁻¹)
    rho0s = [aeps[g] * np.sqrt(np.diag(np.linalg.inv(cert[g].P))) for g in range(G)]
    # each distinct subsystem's own random streams (its starts, its refinement's sampled candidates): its
    # draws do not depend on which process runs it, so the result is the same for every `processes`
    streams = [ss.spawn(2) for ss in np.random.SeedSequence([seed, G]).spawn(G)]
    parts = _sim_parts(members, runs, T_est, processes if runs * ntot <= SIM_FORK_STATES else 1, integ.affine)
    # the starts, abstract states and inputs of every subsystem, written by the process that runs it and
    # read by all (shared pages across the fork; plain arrays in one process).  The abstract states and
    # inputs are double-buffered, period k in buffer k % 2: a part writes period k + 1's before the
    # period's one barrier while another may still read period k's — one barrier a period, not two
    # (on this 2-core VM a barrier costs 1–7 ms of waking a descheduled core: 429 of them were 0.7–1.2 s
    # of a 6 s loop).  One process reads each period's arrays before it writes the next: one buffer
    # (2·10⁶ subsystems × 24 runs: 384 MiB each)
    share = _shared if len(parts) > 1 else np.zeros
    nbuf = 2 if len(parts) > 1 else 1
    QH, UIDX = share((nbuf, runs, N), np.int64), share((nbuf, runs, N), np.int64)
    STEPS0 = share((runs, N), np.int64)
    X0 = share((runs, ntot), float)

    def advance(p: int, sync: Callable[[], None]) -> dict:
        """Simulate the whole network over T periods, starting and refining the groups ``parts[p]``.
        Every process integrates the whole network (the same arithmetic on the same inputs: the same
        states); the lead (p = 0) also records and counts what the integration sees."""
        mine, lead = parts[p], p == 0
        # fresh generators from fixed seed sequences: a redone loop draws alike
        mem_ = {g: start_group(g, np.random.default_rng(streams[g][0])) for g in mine}
        grng = {g: np.random.default_rng(streams[g][1]) for g in mine}
        # the groups refined in one compiled call per period (abstraction._refine), per state dimension
        # and post dtype; the others (LTL/DBA letters of the real state, parity) on the numpy path below
        batches = []
        if REFINE_COMPILED:
            by: dict = {}
            for g in mine:
                if RefineBatch.eligible(pol[g]):
                    by.setdefault((sysg[g].n, loc[g].abstraction.lo.dtype.str), []).append(g)
            batches = [RefineBatch(gs, members, runs, loc, cert, aeps, rho0s, growth, pol, offsets, window_cap)
                       for gs in by.values()]
            for bt in batches:
                for j, g in enumerate(bt.groups):
                    bt.set_memory(j, mem_[g])
        batched = {g for bt in batches for g in bt.groups}
        numpy_groups = [g for g in mine if g not in batched]
        n_sampled = [0]                                # batch rows whose candidates were sampled
        sync()                                         # every group's starts are in QH, X0 and STEPS0
        longest = int(STEPS0.max())
        T = horizon(longest)
        x = np.array(X0)
        dead = np.zeros((runs, N), bool)
        reach = np.full((runs, N), -1, np.int64)
        # per-type judges of the real sampled trace (visits, stays, acceptance) for the non-ReachAvoid specs
        mons = {g: SpecMonitor(loc[g], runs * members[g].size, T) for g in mine
                if not isinstance(loc[g].spec, ReachAvoid)}
        rel_viol, max_ratio = 0, 0.0
        bad_run = np.zeros(runs, bool)

        def check_reach(xv, k):
            for g in mine:
                m = members[g]
                pts = xv[:, xcols[g]].reshape(-1, sysg[g].n)
                if g in mons:
                    mons[g].observe(k, pts)
                    continue
                inr = loc[g].spec.target.contains(pts).reshape(runs, m.size)
                sub = reach[:, m]
                sub[(sub < 0) & inr] = k
                reach[:, m] = sub

        m_now, bad0 = integ.margins(x)
        # every group's input points, looked up per period (Grid.points' unravel per group and period was
        # 0.3 s of a 16-subsystem loop)
        utab = [loc[g].inputs.points() for g in range(G)]
        out = {}
        if lead:
            dense = np.zeros((keep.size, T * substeps + 1, rec_cols.size))
            samples = np.zeros((keep.size, T + 1, rec_cols.size))
            abstract_tr = np.zeros((keep.size, T + 1, rec_cols.size))
            samples[:, 0] = x[keep][:, rec_cols]
            abstract_tr[:, 0] = abstract_coords(QH[0][keep])
            dense[:, 0] = x[keep][:, rec_cols]
            safe_viol = int(bad0.sum())
            bad_run |= bad0.any(axis=1)
            m_min_all = m_now.min(axis=0)
            lower_all = m_now.min(axis=0)
            worst_res, refined, max_k = 0.0, 0, substeps
        check_reach(x, 0)
        label = "simulation" if len(parts) == 1 else f"simulation ({len(parts)} lock-step processes)"

        def set_inputs(b: int, groups) -> None:
            """The inputs of ``groups`` at the abstract states QH[b] into UIDX[b]."""
            for g in groups:
                m = members[g]
                ui = pol[g].inputs(QH[b][:, m].ravel(), mem_[g]).reshape(runs, m.size)
                gone = ui < 0                          # outside the domain: a soundness bug, counted once
                sub = dead[:, m]
                sub |= gone
                dead[:, m] = sub
                UIDX[b][:, m] = np.where(gone, 0, ui)

        set_inputs(0, mine)
        sync()                                         # every group's first inputs are in UIDX[0]
        for k in range(T):
            if lead and progress:
                progress(label, k, T)
            b, nb = k % nbuf, (k + 1) % nbuf
            u = [utab[g][UIDX[b][:, members[g]]] for g in range(G)]   # (runs, members, m) per group
            x_start = x
            x, m_min, ratio, lower, unsafe, subs = integ.period(x_start, u, substeps, m_now, deriv,
                                                                keep if lead else None, resolution=resolution)
            if lead:
                dense[:, k * substeps + 1:(k + 1) * substeps + 1] = np.moveaxis(subs[:, :, rec_cols], 0, 1)
            # adaptive resolution: where a sub-interval's speed bound × length is not below `resolution` ×
            # its margin, integrate the run's period again with 2ᵏ× more sub-steps (the RK4 path with
            # affine f refines such sub-intervals itself, by interpolation)
            Kr = np.full(runs, substeps)
            cap = substeps if integ.hermite else (max_substeps if integ.exact else min(max_substeps, 1024))
            for _ in range(16):
                need = (m_min > 0) & (ratio > resolution)
                rows = np.flatnonzero(need.any(axis=1) & (Kr < cap))
                if rows.size == 0:
                    break
                grow = np.maximum(1, np.ceil(np.log2(ratio[rows].max(axis=1) / resolution))).astype(np.int64)
                Knew = np.minimum(cap, Kr[rows] * 2 ** grow)
                for Kb in np.unique(Knew):
                    rb = rows[Knew == Kb]
                    _, m2, r2, lo2, un2, _ = integ.period(x_start[rb], [uu[rb] for uu in u], int(Kb), m_now[rb],
                                                          deriv, resolution=resolution)
                    m_min[rb] = np.minimum(m_min[rb], m2)
                    ratio[rb] = r2
                    lower[rb] = np.maximum(lower[rb], lo2)  # both are valid lower bounds on the period's margin
                    unsafe[rb] |= un2
                    Kr[rb] = Kb
                    if lead:
                        refined += rb.size
            if lead:
                worst_res = max(worst_res, float(np.where(m_min > 0, ratio, 0).max()))
                max_k = max(max_k, int(Kr.max()))
                safe_viol += int(unsafe.sum())
                bad_run |= unsafe.any(axis=1)
                m_min_all = np.minimum(m_min_all, m_min.min(axis=0))
                lower_all = np.minimum(lower_all, lower.min(axis=0))
            m_now, _ = integ.margins(x)
            # refinement: move every q̂_i to a related stored successor chosen by the run's rule (a group
            # reads and writes its own columns of QH only)
            last = k + 1 >= T

            def sampled(g, j, rows, bt, b=b, nb=nb, x=x, last=last, bad_run=bad_run):
                """Batch rows whose candidate box exceeds window_cap: the numpy path, the group's stream."""
                r_, i_ = bt.rows_of(j, rows)
                q1 = x[r_[:, None], offsets[i_][:, None] + np.arange(sysg[g].n)]
                lo, hi, ok = loc[g].abstraction.post_box(QH[b][r_, i_], UIDX[b][r_, i_])
                w = pol[g].width
                nq, rel = _related_successors(loc[g].grid, cert[g], aeps[g], rho0s[g], q1, lo, hi, rule_of[r_],
                                              pol[g].score, bt.mem[rows, :w], grng[g], window_cap)
                viol = rel > 1 + 1e-9
                bad_run[r_[viol]] = True
                bt.mem[rows, :w], gone = pol[g].step(nq, bt.mem[rows, :w], q1)
                d = ~ok | gone
                if not last:
                    ui = pol[g].inputs(nq, bt.mem[rows, :w])
                    d |= ui < 0
                    UIDX[nb][r_, i_] = np.where(ui < 0, 0, ui)
                dead[r_, i_] |= d
                QH[nb][r_, i_] = nq
                n_sampled[0] += rows.size
                return float(rel.max()), int(viol.sum())

            for bt in batches:
                r_b, v_b = bt.refine(x, QH, UIDX, b, nb, dead, bad_run, rule_of, not last, sampled)
                max_ratio = max(max_ratio, r_b)
                rel_viol += v_b
            for g in numpy_groups:
                m = members[g]
                s, grid, ab = sysg[g], loc[g].grid, loc[g].abstraction
                q1 = x[:, xcols[g]].reshape(-1, s.n)
                src, ui = QH[b][:, m].ravel(), UIDX[b][:, m].ravel()
                lo, hi, ok = ab.post_box(src, ui)
                sub = dead[:, m]
                sub |= ~ok.reshape(runs, m.size)
                if growth[g]:
                    nq, ratio_g, viol = _feedback_refine(grid, q1, lo, hi, ok)
                    max_ratio = max(max_ratio, float(ratio_g.max()))
                    rel_viol += int(viol.sum())
                    bad_run |= viol.reshape(runs, m.size).any(axis=1)
                else:
                    nq, rel = _related_successors(grid, cert[g], aeps[g], rho0s[g], q1, lo, hi,
                                                  np.repeat(rule_of, m.size), pol[g].score, mem_[g], grng[g],
                                                  window_cap)
                    max_ratio = max(max_ratio, float(rel.max()))
                    rel_viol += int(np.sum(rel > 1 + 1e-9))
                    bad_run |= (rel > 1 + 1e-9).reshape(runs, m.size).any(axis=1)
                mem_[g], gone = pol[g].step(nq, mem_[g], q1)
                sub |= gone.reshape(runs, m.size)
                dead[:, m] = sub
                QH[nb][:, m] = nq.reshape(runs, m.size)
            if not last:                               # the next period's inputs (none after the last)
                set_inputs(nb, numpy_groups)
            sync()                                     # every group's new abstract state and inputs are in
            if lead:                                   # QH[nb] and UIDX[nb]
                samples[:, k + 1] = x[keep][:, rec_cols]
                abstract_tr[:, k + 1] = abstract_coords(QH[nb][keep])
            check_reach(x, k + 1)
        # the other spec types: progress and violations from their monitors (abstraction.specs.SpecMonitor)
        timed = np.ones((runs, N), bool)      # columns whose progress has a step bound (not recurrence)
        checks = {}
        spec_viol = 0
        for g, mon in mons.items():
            m = members[g]
            r_, v_, info = mon.finish(STEPS0[:, m].ravel())
            reach[:, m] = r_.reshape(runs, m.size)
            spec_viol += v_
            checks[g] = info
            if isinstance(loc[g].spec, Recurrence):
                timed[:, m] = False
                bad_run |= mon.gap_bad.reshape(runs, m.size).any(axis=1)
            elif getattr(mon, "bad", None) is not None:   # LTL traces and DBA gaps the monitor judged bad
                bad_run |= mon.bad.reshape(runs, m.size).any(axis=1)
        cols = np.concatenate([members[g] for g in mine]) if mine else np.zeros(0, np.int64)
        out.update(cols=cols, dead=dead[:, cols], reach=reach[:, cols], timed=timed[:, cols], checks=checks,
                   spec_viol=spec_viol, rel_viol=rel_viol, max_ratio=max_ratio, bad_run=bad_run,
                   compiled=sum(len(bt.groups) for bt in batches), sampled=n_sampled[0])
        if lead:
            out.update(T=T, longest=longest, dense=dense, samples=samples, abstract=abstract_tr, safe_viol=safe_viol,
                       m_min_all=m_min_all, lower_all=lower_all, worst_res=worst_res, refined=refined,
                       max_k=max_k)
        return out

    lost = 0
    try:
        outs = run_lockstep(len(parts), advance)
    except PartLost as exc:
        # a part killed (the OOM killer, a user): its share is redone here, the whole loop in this process
        # — the same result, since no part's draws or arithmetic depend on the split
        lost = len(parts) - 1
        if progress:
            progress(f"{exc}; the closed loop runs again in this process", 0, 0)
        parts = [list(range(G))]
        integ.interpolated = 0
        outs = run_lockstep(1, advance)
    lead_out = outs[0]
    dead = np.zeros((runs, N), bool)
    reach = np.full((runs, N), -1, np.int64)
    timed = np.ones((runs, N), bool)
    bad_run = np.zeros(runs, bool)
    checks_by_group: dict = {}
    for o in outs:
        dead[:, o["cols"]], reach[:, o["cols"]], timed[:, o["cols"]] = o["dead"], o["reach"], o["timed"]
        bad_run |= o["bad_run"]
        checks_by_group.update(o["checks"])
    spec_checks = {loc[g].name: checks_by_group[g] for g in sorted(checks_by_group)}
    spec_viol = sum(o["spec_viol"] for o in outs)
    rel_viol = sum(o["rel_viol"] for o in outs)
    max_ratio = max(o["max_ratio"] for o in outs)
    dense, samples, abstract_tr = lead_out["dense"], lead_out["samples"], lead_out["abstract"]
    safe_viol, m_min_all, lower_all = lead_out["safe_viol"], lead_out["m_min_all"], lead_out["lower_all"]
    worst_res, refined, max_k = lead_out["worst_res"], lead_out["refined"], lead_out["max_k"]
    T, longest, steps0 = lead_out["T"], lead_out["longest"], np.array(STEPS0)
    unreached = int(np.sum(reach < 0))
    late = int(np.sum((reach > steps0) & timed))
    bad_run |= dead.any(axis=1) | (reach < 0).any(axis=1) | ((reach > steps0) & timed).any(axis=1)
    j = int(np.argmin(m_min_all))
    rec_off = list(np.cumsum([0] + [net.systems[i].n for i in rec])[:-1])
    random_runs = int(rand_of.sum())
    stats = {"seconds": time.perf_counter() - t0, "tau": tau, "time_unit": design.time_unit,
             "steps": T, "substeps": substeps, "runs": runs, "runs_requested": runs_requested,
             "subsystems": N, "states": ntot, "longest_reach": longest, "resolution": worst_res,
             "violating_runs": int(bad_run.sum()), "refined_periods": refined, "max_substeps_used": max_k,
             "interpolated_subintervals": integ.interpolated,
             # distinct subsystems refined by the compiled step (abstraction._refine), and its rows whose
             # candidate box exceeded window_cap (sampled on the numpy path)
             "refined_compiled": sum(o["compiled"] for o in outs), "sampled_rows": sum(o["sampled"] for o in outs),
             "exact_flow": integ.exact, "processes": len(parts), "processes_lost": lost,
             "mix": {"random": random_runs,
                     "rules": {r: int(np.sum(rule_of == k)) for k, r in enumerate(RULES)},
                     "pools": {p: int(np.sum(pool_of == k)) for k, p in enumerate(POOLS)},
                     "offsets": {o: int(np.sum(off_of == k)) for k, o in enumerate(OFFSETS)}},
             "static_s": None if stc is None else stc.seconds,
             "relations": {lc.name: lc.relation for lc in loc}, "specs": spec_checks}
    return ClosedLoopResult([net.names[i] for i in rec], [int(o) for o in rec_off],
                            [ctrls.locals[i] for i in rec], dense, samples, abstract_tr, reach, rel_viol,
                            safe_viol, unreached, late, max_ratio, stats, int(dead.sum()),
                            float(m_min_all.min()), float(lower_all.min()), net.names[j], stc, spec_viol,
                            m_min_all)
