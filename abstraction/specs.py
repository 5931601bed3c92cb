r"""Every specification type through the pipeline (issue 9, phase 2): abstract specs, solver dispatch,
memory in the closed loop, and per-type closed-loop monitors.

:func:`build_problem` turns one subsystem's :mod:`designer.spec` spec into masks on its grid, with the
relation radius ε (real state within ε of its abstract state):

* regions a run must be *inside* (targets, the stay set R, the safe set B ∩ X') are deflated by ε —
  the abstract state's whole relation ball lies in them;
* LTL atoms are labelled three-valued (:class:`abstraction.automata.Labelling`: inside / touch), so an
  ambiguous cell lets the adversary pick the letter;
* dense time: B through the inter-sample tube mask (:func:`abstraction.intersample.intersample_allowed`,
  safe = B); ReachStay's stay phase gets a second tube mask with safe = R ∩ B, so "stay in R" also
  holds between samples; Reach's phase after the target (only X' must hold) gets one with safe = X'.
  LTL and recurrence regions are judged **at sampling instants** (the automaton reads the sampled
  states' letters); □B holds in dense time for every type.

:func:`solve_problem` dispatches to :mod:`abstraction.games` and returns a
:class:`abstraction.games.GameController`; ``ReachAvoid`` keeps its :class:`abstraction.synthesis.Controller`
path (built in :mod:`abstraction.closedloop`, unchanged keys).

Every type also implies □X' forever: the neighbours' abstractions assume this subsystem stays in its
X' (the coupling set W'), so a Reach controller keeps the state in X' after the target.

:class:`GamePolicy` / :class:`ReachAvoidPolicy` run a controller's memory beside the real network in
:func:`abstraction.closedloop.simulate`, vectorized over runs; the memory of LTL controllers is
updated from the *real* state's letter (regions in the automaton's atom order), that of the others
from the abstract state (the target / stay / patrol sets are abstract masks).  :class:`SpecMonitor`
judges the real sampled trace per type.
"""

from __future__ import annotations

import time
import weakref
from dataclasses import dataclass, field

import numpy as np

from designer.errors import UserError
from designer.spec import DBA, DPA, LTL, BoxSet, Reach, ReachAvoid, ReachStay, Recurrence, Safety, Set, SpecError

from .automata import Automaton, Labelling, dfa_from_formula
from .games import (
    GameController,
    load_game_controller,
    solve_buchi,
    solve_ltl,
    solve_parity,
    solve_reach_stay,
    solve_recurrence,
)
from .grid import Grid
from .spec import AbstractSpec, EmptySpecError, cell_mask

__all__ = ["SPEC_TYPES", "check_spec", "GameProblem", "build_problem", "solve_problem", "safe_region",
           "spec_regions", "problem_key", "GamePolicy", "ReachAvoidPolicy", "policy_for", "SpecMonitor",
           "load_any_controller", "game_pairs", "GameSpec"]

SPEC_TYPES = (ReachAvoid, Safety, Reach, ReachStay, Recurrence, LTL, DBA, DPA)


def check_spec(name: str, spec) -> None:
    """Raise :class:`SpecError` unless ``spec`` is one of :data:`SPEC_TYPES` (names the subsystem)."""
    if not isinstance(spec, SPEC_TYPES):
        got = "no spec" if spec is None else f"a {type(spec).__name__}"
        hint = " (a bare set is not a spec: wrap it, e.g. Safety(safe=...))" if isinstance(spec, Set) else ""
        raise SpecError(f"subsystem {name!r} has {got}{hint} — give network.specs[{name!r}] one of "
                        + ", ".join(t.__name__ for t in SPEC_TYPES) + " (designer.spec)")


def safe_region(spec, X) -> Set:
    """B ∩ X' (X' alone when the spec has no safe set): what must hold on dense time, forever."""
    box = BoxSet(X.lower, X.upper)
    safe = getattr(spec, "safe", None)
    return box if safe is None else safe & box


def spec_regions(spec) -> dict[str, Set]:
    """The named regions of a spec (for plots, monitors and the report)."""
    if isinstance(spec, (LTL, DBA)):
        return dict(spec.regions)
    if isinstance(spec, Recurrence):
        return {f"R{k}": s for k, s in enumerate(spec.targets, 1)}
    if isinstance(spec, (Reach, ReachAvoid, ReachStay)):
        return {"R": spec.target}
    return {}


@dataclass(frozen=True, eq=False)
class GameProblem:
    """The abstract problem of one subsystem with a non-ReachAvoid spec.

    ``masks``: flat masks on the grid (``safe`` = B ∩ X' deflated by ε; ``target``/``stay``/``target k``);
    ``allowed``: the tube mask in B ∩ X'; ``phase_allowed``: the second tube mask (ReachStay: R ∩ B;
    Reach: X'), None otherwise; ``phase_region``: its set; ``automaton``/``labels`` for LTL.
    """

    kind: str
    masks: dict
    allowed: np.ndarray
    phase_allowed: np.ndarray | None = None
    phase_region: Set | None = None
    automaton: Automaton | None = None
    labels: Labelling | None = None
    stats: dict = field(default_factory=dict)


def _need(mask: np.ndarray, what: str, name: str, eps) -> np.ndarray:
    if not mask.any():
        raise EmptySpecError(f"subsystem {name!r}: {what} deflated by ε = {np.max(eps):.4g} contains no grid point "
                             "— reduce epsilon or eta, or enlarge the set")
    return mask


def build_problem(sysm, states: Grid, inputs: Grid, spec, *, eps: float, tau: float, W, name: str,
                  allowed: np.ndarray):
    """Abstract spec of a non-ReachAvoid ``spec``: a :class:`GameSpec` (masks + its :class:`GameProblem`).

    ``allowed``: the tube mask already computed with safe = B ∩ X' (closedloop's ``_build_local``).
    The :class:`AbstractSpec` carries the main target (the safe set itself for Safety; the first
    region for Recurrence; the accepting regions' union is not needed) for the start pools and plots.
    """
    from .intersample import intersample_allowed

    e = np.broadcast_to(np.asarray(eps, float), (states.dim,))
    region = safe_region(spec, sysm.X)
    B = _need(cell_mask(states, region, mode="inside", radius=e), "the safe set ∩ X'", name, e)
    wl = None if W is None else W.lower
    wu = None if W is None else W.upper
    masks = {"safe": B}
    kw: dict = {}
    if isinstance(spec, Safety):
        target = B
    elif isinstance(spec, Reach):
        target = _need(cell_mask(states, spec.target, mode="inside", radius=e) & B, "the target ∩ safe set", name, e)
        X = BoxSet(sysm.X.lower, sysm.X.upper)
        kw = {"phase_region": X, "phase_allowed": intersample_allowed(sysm, states, inputs, tau=tau, epsilon=eps,
                                                                      safe=X, w_lower=wl, w_upper=wu)}
        masks["X"] = _need(cell_mask(states, X, mode="inside", radius=e), "X'", name, e)
    elif isinstance(spec, ReachStay):
        stay = spec.target & region
        target = _need(cell_mask(states, stay, mode="inside", radius=e), "the stay set R ∩ B", name, e)
        kw = {"phase_region": stay, "phase_allowed": intersample_allowed(sysm, states, inputs, tau=tau, epsilon=eps,
                                                                         safe=stay, w_lower=wl, w_upper=wu)}
    elif isinstance(spec, Recurrence):
        for k, R in enumerate(spec.targets, 1):
            masks[f"target {k}"] = _need(cell_mask(states, R, mode="inside", radius=e) & B, f"target {k} ∩ safe set",
                                         name, e)
        target = masks["target 1"]
    elif isinstance(spec, LTL):
        aut = dfa_from_formula(spec)
        labels = Labelling.from_sets(states, spec.regions, aut.atoms, e)
        kw = {"automaton": aut, "labels": labels}
        target = np.zeros(states.size, bool)
        for a in aut.atoms:
            target |= cell_mask(states, spec.regions[a], mode="inside", radius=e)
    elif isinstance(spec, DBA):   # DBA or DPA (a subclass)
        # the user's automaton, read and validated when the spec was built (designer.hoa)
        t = spec.table
        aut = Automaton("dpa" if isinstance(spec, DPA) else "dba", t.atoms, t.table, t.initial, t.accepting,
                        name=t.name or spec.path)
        labels = Labelling.from_sets(states, spec.regions, aut.atoms, e)
        kw = {"automaton": aut, "labels": labels}
        target = np.zeros(states.size, bool)
        for a in aut.atoms:
            target |= cell_mask(states, spec.regions[a], mode="inside", radius=e)
    else:  # pragma: no cover - check_spec refuses the rest first
        check_spec(name, spec)
    masks["target"] = target
    return GameSpec(target, B, e, e, GameProblem(spec.kind, masks, allowed, **kw))


def solve_problem(ab, problem: GameProblem) -> GameController:
    """Dispatch to the solver of the problem's kind (all return a :class:`GameController`)."""
    from .synthesis import solve_reach, solve_safety

    m, al = problem.masks, problem.allowed
    kind = problem.kind
    if kind == "reach-stay":
        return solve_reach_stay(ab, m["target"], m["safe"], allowed=al, stay_allowed=problem.phase_allowed)
    if kind == "recurrence":
        ks = sorted((k for k in m if k.startswith("target ")), key=lambda s: int(s.split()[1]))
        return solve_recurrence(ab, [m[k] for k in ks], m["safe"], allowed=al)
    if kind == "ltl":
        return solve_ltl(ab, problem.automaton, problem.labels, m["safe"], allowed=al)
    if kind == "buchi":
        return solve_buchi(ab, problem.automaton, problem.labels, m["safe"], allowed=al)
    if kind == "parity":
        return solve_parity(ab, problem.automaton, problem.labels, m["safe"], allowed=al)
    t0 = time.perf_counter()
    S, M = ab.n_states, ab.n_inputs
    if kind == "safety":
        inv = solve_safety(ab, m["safe"], allowed=al, engine="numba")
        choice = inv.choice[:, None, None].copy()
        steps = np.where(inv.winning, 0, -1).astype(np.int32)[:, None, None]
        return GameController("safety", ab.name, inv.winning.copy(), choice, steps, np.zeros((1, 1), np.int32),
                              np.ones((1, S), bool), np.ones((1, 1), bool), 0, (), M,
                              _key(ab, "safety", m["safe"], al), dict(ab.params),
                              {"seconds": time.perf_counter() - t0, "invariant": inv.domain_size})
    if kind == "reach":
        # ◇R with B until then, X' forever: reach T = R ∩ Inv(X') inside B with the B tube, then the
        # safety controller of X' with the X' tube.  Memory q: 0 pursuing, 1 the abstract state reached T.
        inv = solve_safety(ab, m["X"], allowed=problem.phase_allowed, engine="numba")
        T = m["target"] & inv.winning
        r = solve_reach(ab, T, avoid=~m["safe"], allowed=al, engine="numba")
        choice = np.stack([np.where(T, inv.choice, r.choice), inv.choice], axis=1)[:, :, None].astype(np.int32)
        steps = np.stack([r.steps, np.where(inv.winning, 0, -1)], axis=1)[:, :, None].astype(np.int32)
        memory = np.array([[0, 1], [1, 1]], np.int32)   # letter = "the abstract state lies in T"
        return GameController("reach", ab.name, r.winning.copy(), choice, steps, memory, T[None].copy(),
                              np.ones((1, 2), bool), 0, ("target",), M, _key(ab, "reach", m["target"], m["safe"], al,
                                                                             problem.phase_allowed),
                              dict(ab.params), {"seconds": time.perf_counter() - t0, "invariant": inv.domain_size,
                                                "layers": r.stats.get("layers", 0)})
    raise UserError(f"solve_problem: unknown kind {kind!r}")  # pragma: no cover


def _key(ab, kind, *parts) -> str:
    from .games import _key as gkey

    return gkey(ab, kind, *parts)


def problem_key(ab, problem: GameProblem) -> str:
    """The content key :func:`solve_problem` gives the controller of ``problem`` on ``ab``, without
    solving: the same masks and tables in the same order as each solver hashes them.  The result cache
    and ``verify --rebuild`` check a stored controller against it (tests: equal to the solved key for
    every kind)."""
    m, al, kind = problem.masks, problem.allowed, problem.kind
    if kind == "reach-stay":
        return _key(ab, kind, m["target"], m["safe"], al, problem.phase_allowed)
    if kind == "recurrence":
        ks = sorted((k for k in m if k.startswith("target ")), key=lambda s: int(s.split()[1]))
        return _key(ab, kind, m["safe"], al, *np.stack([m[k] for k in ks]))
    if kind in ("ltl", "buchi", "parity"):
        a, lb = problem.automaton, problem.labels
        return _key(ab, kind, m["safe"], al, a.table, a.accepting, lb.must, lb.may)
    if kind == "safety":
        return _key(ab, kind, m["safe"], al)
    if kind == "reach":
        return _key(ab, kind, m["target"], m["safe"], al, problem.phase_allowed)
    raise UserError(f"problem_key: unknown kind {kind!r}")  # pragma: no cover


def load_any_controller(path, *, expect_key: str | None = None):
    """Load a saved controller of either class (a memory controller's archive says ``type: game``)."""
    import json

    from .synthesis import load_controller

    try:
        with np.load(path, allow_pickle=False) as z:
            game = json.loads(str(z["meta"])).get("type") == "game"
    except Exception:  # unreadable: let load_controller raise its own integrity error
        game = False
    return load_game_controller(path, expect_key=expect_key) if game else load_controller(path, expect_key=expect_key)


# ---------------------------------------------------------------------------------------------------
# the controllers' memory in the closed loop (vectorized over runs)
class ReachAvoidPolicy:
    """The reach-avoid controller's one bit (target reached), exactly as the simulator always ran it."""

    width = 1

    def __init__(self, loc, cell_margin):
        """``cell_margin``: every cell's margin to the unsafe set (S,), or a function computing it when
        first needed — the split closed loop computes it in the process that refines this subsystem."""
        self.c, self.t, self._cm = loc.controller, loc.abstract_spec.target, cell_margin

    @property
    def cm(self) -> np.ndarray:
        if callable(self._cm):
            self._cm = self._cm()
        return self._cm

    def start(self, x, real):
        return (self.t[x] & self.c.invariant[x]).astype(np.int64)[:, None]

    def inputs(self, x, mem):
        return np.where(mem[:, 0] > 0, self.c.safe_choice[x], self.c.choice[x])

    def state_steps(self):
        return self.c.steps

    def steps(self, x, mem):
        return self.c.steps[x]

    def score(self, cand, v, aeps, mem, real_new):
        c = self.c
        st = c.steps[cand]
        reach_score = np.where(st < 0, 1e9, st) + v / aeps * 1e-3      # most steps, then largest V
        safe_score = np.where(c.invariant[cand], -self.cm[cand], 1e9) + v * 1e-9
        return np.where(mem[:, :1] > 0, safe_score, reach_score)

    def step(self, x_new, mem, real_new):
        ph = mem[:, 0] > 0
        dead = np.where(ph, ~self.c.invariant[x_new], ~self.c.winning[x_new])
        new = (ph | (self.t[x_new] & self.c.invariant[x_new])).astype(np.int64)[:, None]
        return new, dead


_POLICIES: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()   # loc → its latest parity policy


class GamePolicy:
    """Memory (q, j) of a :class:`GameController`: q the automaton state, j the pursued target set.

    A parity controller's policy also records the closed loop's product path (x̂ₜ, qₜ) — the abstract
    states and the memory it really ran — in ``trace``; the :class:`SpecMonitor` of the same
    ``loc`` reads it (registered in ``_POLICIES``) to check it against its own automaton run."""

    width = 2

    def __init__(self, loc):
        self.c = loc.controller
        spec = loc.spec
        self.regions = [spec.regions[a] for a in self.c.atoms] if isinstance(spec, (LTL, DBA)) else []
        self.trace: list | None = None
        if self.c.kind == "parity":
            self.trace = []
            _POLICIES[loc] = self

    def _record(self, x, q):
        if self.trace is not None:
            self.trace.append((np.asarray(x, np.int64).copy(), np.asarray(q, np.int64).copy()))

    def letter(self, x, real):
        c = self.c
        if c.kind == "reach":
            return c.targets[0, x].astype(np.int64)
        out = np.zeros(x.shape[0], np.int64)
        for j, R in enumerate(self.regions):    # the real state's valuation, atom order of the automaton
            out |= R.contains(real).astype(np.int64) << j
        return out

    def _advance(self, j, x, q):
        c = self.c
        active = np.ones(j.shape, bool)
        for _ in range(c.n_modes):
            active &= c.targets[j, x] & c.accepting[j, q]
            j = np.where(active, (j + 1) % c.n_modes, j)
        return j

    def start(self, x, real):
        q = self.c.memory[self.c.initial, self.letter(x, real)].astype(np.int64)
        if self.trace is not None:
            self.trace.clear()
        self._record(x, q)
        return np.stack([q, self._advance(np.zeros_like(q), x, q)], axis=1)

    def inputs(self, x, mem):
        return self.c.choice[x, mem[:, 0], mem[:, 1]]

    def state_steps(self):
        return np.where(self.c.winning, self.c.steps.max(axis=(1, 2)), -1)

    def steps(self, x, mem):
        return self.c.steps[x, mem[:, 0], mem[:, 1]]

    def score(self, cand, v, aeps, mem, real_new):
        c = self.c
        mem = np.asarray(mem, np.int64)
        if c.kind == "reach":
            lt = c.targets[0, cand].astype(np.int64)
        else:
            lt = np.broadcast_to(self.letter(np.zeros(real_new.shape[0], np.int64), real_new)[:, None], cand.shape)
        q2 = c.memory[mem[:, :1], lt]
        st = c.steps[cand, q2, mem[:, 1:2]]
        return np.where(st < 0, 1e9, st) + v / aeps * 1e-3

    def step(self, x_new, mem, real_new):
        mem = np.asarray(mem, np.int64)
        q2 = self.c.memory[mem[:, 0], self.letter(x_new, real_new)].astype(np.int64)
        j2 = self._advance(mem[:, 1].copy(), x_new, q2)
        self._record(x_new, q2)
        return np.stack([q2, j2], axis=1), self.c.steps[x_new, q2, j2] < 0

    def horizon(self) -> int:
        """Periods a simulation needs to see the spec's progress (recurrence: several patrol rounds;
        parity: long enough for the product path to close cycles, which the monitor judges)."""
        smax = int(self.c.steps.max(initial=0))
        if self.c.kind == "parity":
            return max(PARITY_HORIZON, 10 * self.c.n_memory)
        return 4 * self.c.n_modes * (smax + 1) if self.c.kind in ("recurrence", "buchi") else 0


PARITY_HORIZON = 80   # periods simulated at least for a parity spec (cycles of the product path to judge)


def policy_for(loc, cell_margin):
    return GamePolicy(loc) if isinstance(loc.controller, GameController) else ReachAvoidPolicy(loc, cell_margin)


def game_pairs(ctrl: GameController, M: int, stay: np.ndarray | None = None):
    """The pairs a memory controller uses, deduplicated over its memory: states, inputs (−1: none), and
    whether the pair is used with steps > 0 (the progress role) / in the second tube phase ``stay``
    (ReachStay: x in the stay set; Reach: memory q = 1)."""
    S, Q, K = ctrl.choice.shape
    x = np.repeat(np.arange(S), Q * K)
    qq = np.tile(np.repeat(np.arange(Q), K), S)
    ch = ctrl.choice.reshape(-1).astype(np.int64)
    st = ctrl.steps.reshape(-1)
    use = st >= 0
    if ctrl.kind == "reach":
        ph2 = qq == 1
    elif stay is not None:
        ph2 = stay[x]
    else:
        ph2 = np.zeros(x.size, bool)
    x, ch, st, ph2 = x[use], ch[use], st[use], ph2[use]
    ch = np.where((ch < 0) | (ch >= M), -1, ch)
    keys = (x.astype(np.int64) * (M + 1) + ch + 1) * 2 + ph2
    uk, inv = np.unique(keys, return_inverse=True)
    prog = np.zeros(uk.size, bool)
    np.logical_or.at(prog, inv, st > 0)
    ph = (uk % 2).astype(bool)
    pk = uk // 2
    return pk // (M + 1), pk % (M + 1) - 1, prog, ph


# ---------------------------------------------------------------------------------------------------
class SpecMonitor:
    """Judges the real sampled states of one group of subsystems (rows ``(runs·m,)``) for its spec.

    ``observe(k, real)`` at every sample k = 0..T; ``finish(steps0)`` returns ``reach (rows,)`` — the
    first sample from which the spec's progress holds (−1 never) — and ``(violations, info)``:

    * Safety: progress holds at once (dense-time safety is the simulator's own check);
    * Reach / ReachAvoid: the first sample in R;
    * ReachStay: the number of samples outside R, which the controller bounds by its rank φ(x̂₀)
      (``steps``, :func:`abstraction.games.solve_reach_stay`): a run "late" beyond that bound has left
      R more often than the controller allows.  ``info``: ``in_R_at_end`` and ``settled_max`` (the
      latest "one past the last sample outside R").  A finite run cannot show that R is never left
      again; the rank argument and the exhaustive closed-loop tests are the proof;
    * Recurrence: visit counts per target; a violation per (row, target) with a gap of more than
      H = K·(max steps + 1) samples without a visit (start and end of the trace included);
    * LTL: the first sample the automaton (on the real letters) accepts; a violation when flloat's own
      LTLf ``truth`` of the finite trace of letters disagrees with the automaton (independent monitor);
    * DBA (a user's Büchi automaton): the automaton runs on the real letters; visit counts per
      acceptance set, and a violation per (row, set) with a gap of more than H = K·(max steps + 1)
      samples without an accepting visit (as for Recurrence).  Progress: the first visit of the set
      the controller pursues from the start (mode j₀), which must come within the start's bound.
    * DPA (a user's parity automaton): the automaton runs on the real letters and must equal the
      memory the controller really ran (the policy's recorded trace, ``GamePolicy.trace``), every
      visited product state (x̂ₜ, qₜ) must be winning, and every *closed cycle* of the product path —
      each pair of samples t₁ < t₂ with (x̂, q) equal — must have an even largest priority in
      qₜ₁…qₜ₂₋₁ (max-even convention): the controller is positional on (x̂, q), so the adversary could
      repeat that cycle forever, and an odd one would be a rejected run it allows.  The final such
      window is the run's lasso-like tail.  What a finite simulation cannot check: that the run's
      infinite continuation is accepting — a finite prefix without a closed cycle says nothing, and
      a prefix is consistent with both outcomes; the exhaustive SCC check of the closed-loop product
      graph in the tests is the proof.  Progress: 0 (a parity objective has no step bound).
    """

    def __init__(self, loc, rows: int, T: int):
        self.spec = loc.spec
        self.ctrl = loc.controller
        self.T = T
        spec = self.spec
        if isinstance(spec, (LTL, DBA)):
            self.sets = [spec.regions[a] for a in self.ctrl.atoms]
        elif isinstance(spec, Recurrence):
            self.sets = list(spec.targets)
        elif isinstance(spec, Safety):
            self.sets = []
        else:
            self.sets = [spec.target]
        self.hist = np.zeros((T + 1, rows, len(self.sets)), bool)
        self.policy = _POLICIES.get(loc) if isinstance(spec, DPA) else None

    def observe(self, k: int, real: np.ndarray) -> None:
        for j, R in enumerate(self.sets):
            self.hist[k, :, j] = R.contains(real)

    def finish(self, steps0: np.ndarray):
        h = self.hist
        rows = h.shape[1]
        info: dict = {"kind": getattr(self.spec, "kind", "reach-avoid")}
        viol = 0
        if isinstance(self.spec, Safety):
            return np.zeros(rows, np.int64), 0, info
        if isinstance(self.spec, (Reach, ReachAvoid)):
            hit = h[:, :, 0]
            return np.where(hit.any(axis=0), hit.argmax(axis=0), -1), 0, info
        if isinstance(self.spec, ReachStay):
            out = ~h[:, :, 0]
            last = np.where(out.any(axis=0), self.T - out[::-1].argmax(axis=0), -1)
            info["in_R_at_end"] = int(h[-1, :, 0].sum())
            info["settled_max"] = int(last.max(initial=-1) + 1)
            info["outside_max"] = int(out.sum(axis=0).max(initial=0))
            return out.sum(axis=0).astype(np.int64), 0, info
        if isinstance(self.spec, Recurrence):
            K = h.shape[2]
            H = K * (int(self.ctrl.steps.max(initial=0)) + 1)
            visits = h.sum(axis=0)                                     # (rows, K)
            idx = np.arange(self.T + 1)[:, None, None]
            # gap: the longest stretch of samples without a visit, the trace's ends counting as visits
            marks = np.where(h, idx, -1)
            last = np.maximum.accumulate(marks, axis=0)                # latest visit at or before k
            gap = (idx - last).max(axis=0)                             # (rows, K); last = -1 before the first
            bad = gap > H
            self.gap_bad = bad.any(axis=1)
            viol = int(bad.sum())
            info.update(visits_min=visits.min(axis=0).tolist(), visits_mean=visits.mean(axis=0).round(2).tolist(),
                        max_gap=gap.max(axis=0).tolist(), bound=H, horizon=self.T)
            first_all = np.where(visits.min(axis=1) > 0, np.argmax(np.cumsum(h, axis=0).min(axis=2) > 0, axis=0), -1)
            return first_all, viol, info
        if isinstance(self.spec, DPA):
            return self._finish_parity(h, info)
        if isinstance(self.spec, DBA):
            return self._finish_buchi(h, info)
        # LTL
        from designer.ltl import formula_dfa  # noqa: F401  (the DFA is the controller's memory table)

        letters = (h.astype(np.int64) << np.arange(h.shape[2])[None, None]).sum(axis=2)   # (T+1, rows)
        c = self.ctrl
        q = np.full(rows, c.initial, np.int64)
        acc_at = np.full(rows, -1, np.int64)
        acc = self._dfa_accepting()
        for k in range(self.T + 1):   # a trace of T+1 letters, all runs at once
            q = c.memory[q, letters[k]].astype(np.int64)
            acc_at = np.where((acc_at < 0) & acc[q], k, acc_at)
        parsed = self.spec.parsed
        atoms = list(c.atoms)
        self.bad = np.zeros(rows, bool)
        truth = {}
        for r in range(rows):        # flloat's own semantics on each finite trace (independent check)
            key = letters[:, r].tobytes()
            if key not in truth:
                trace = [{a: bool((int(s) >> j) & 1) for j, a in enumerate(atoms)} for s in letters[:, r]]
                truth[key] = bool(parsed.nnf.truth(trace, 0))
            self.bad[r] = truth[key] != (acc_at[r] >= 0)
        disagree = int(self.bad.sum())
        info.update(accepted=int((acc_at >= 0).sum()), monitor_disagreements=disagree, runs=rows)
        return acc_at, disagree, info

    def _finish_buchi(self, h: np.ndarray, info: dict):
        c = self.ctrl
        letters = (h.astype(np.int64) << np.arange(h.shape[2])[None, None]).sum(axis=2)   # (T+1, rows)
        rows = letters.shape[1]
        qs = np.empty(letters.shape, np.int64)
        q = np.full(rows, c.initial, np.int64)
        for k in range(self.T + 1):   # the automaton on the real letters, all runs at once
            q = c.memory[q, letters[k]].astype(np.int64)
            qs[k] = q
        acc = np.asarray(c.accepting, bool)[:, qs].transpose(1, 2, 0)       # (T+1, rows, K) accepting visits
        K = acc.shape[2]
        # the start mode j₀, as GamePolicy._advance sets it (a DBA's targets are all-true)
        j0 = np.zeros(rows, np.int64)
        active = np.ones(rows, bool)
        for _ in range(K):
            active &= c.accepting[j0, qs[0]]
            j0 = np.where(active, (j0 + 1) % K, j0)
        hit = acc[:, np.arange(rows), j0]                                     # (T+1, rows)
        first = np.where(hit.any(axis=0), hit.argmax(axis=0), -1)
        H = K * (int(c.steps.max(initial=0)) + 1)
        idx = np.arange(self.T + 1)[:, None, None]
        last = np.maximum.accumulate(np.where(acc, idx, -1), axis=0)       # latest accepting visit at or before k
        gap = (idx - last).max(axis=0)                                        # (rows, K)
        bad = gap > H
        self.gap_bad = bad.any(axis=1)
        self.bad = self.gap_bad
        visits = acc.sum(axis=0)
        info.update(visits_min=visits.min(axis=0).tolist(), visits_mean=visits.mean(axis=0).round(2).tolist(),
                    max_gap=gap.max(axis=0).tolist(), bound=H, horizon=self.T,
                    region_visits_min=h.sum(axis=0).min(axis=0).tolist(), regions=list(c.atoms), runs=rows)
        return first, int(bad.sum()), info

    def _finish_parity(self, h: np.ndarray, info: dict):
        c = self.ctrl
        letters = (h.astype(np.int64) << np.arange(h.shape[2])[None, None]).sum(axis=2)   # (T+1, rows)
        T1, rows = letters.shape
        qs = np.empty(letters.shape, np.int64)
        q = np.full(rows, c.initial, np.int64)
        for k in range(T1):   # the automaton on the real letters, all runs at once
            q = c.memory[q, letters[k]].astype(np.int64)
            qs[k] = q
        prio = np.argmax(np.asarray(c.accepting, bool), axis=0)                  # max-even priorities (Q,)
        bad = np.zeros(rows, bool)
        tr = None if self.policy is None else self.policy.trace
        checked = tr is not None and len(tr) == T1 and tr[0][0].shape == (rows,)
        mismatch = out = windows = odd = 0
        last_max = np.full(rows, -1, np.int64)
        if checked:
            xs = np.stack([t[0] for t in tr])                                      # (T+1, rows)
            qm = np.stack([t[1] for t in tr])
            mis = (qm != qs).any(axis=0)
            dom = (c.steps[xs, qm, 0] < 0).any(axis=0)
            mismatch, out = int(mis.sum()), int(dom.sum())
            bad |= mis | dom
            # closed cycles of the product path: consecutive occurrences of the same (x̂, q) in a row
            P = c.choice.shape[0] * c.choice.shape[1]
            ids = (xs * c.choice.shape[1] + qm).T.ravel()                          # row-major (rows, T+1)
            g = np.arange(ids.size)
            order = np.lexsort((g, ids + (g // T1) * P))
            same = (ids[order][1:] == ids[order][:-1]) & ((order[1:] // T1) == (order[:-1] // T1))
            g1, g2 = order[:-1][same], order[1:][same]
            if g1.size:
                pri = prio[qm.T.ravel()]
                wmax = np.maximum.reduceat(pri, np.stack([g1, g2], axis=1).ravel())[::2]
                rw = g1 // T1
                oddw = wmax % 2 == 1
                windows, odd = int(g1.size), int(oddw.sum())
                bad[np.unique(rw[oddw])] = True
                latest = np.full(rows, -1, np.int64)                           # the final window per row
                np.maximum.at(latest, rw, g2)
                fin = g2 == latest[rw]
                last_max[rw[fin]] = wmax[fin]
        self.bad = bad
        info.update(runs=rows, horizon=self.T, memory_checked=bool(checked), memory_mismatches=mismatch,
                    outside_domain=out, cycles_checked=windows, odd_cycles=odd,
                    final_window_max_priority=last_max.tolist(), runs_with_cycle=int((last_max >= 0).sum()),
                    priorities_seen=sorted(set(prio[qs].ravel().tolist())), regions=list(c.atoms))
        return np.zeros(rows, np.int64), int(bad.sum()), info

    def _dfa_accepting(self) -> np.ndarray:
        from designer.ltl import formula_dfa

        return np.asarray(formula_dfa(self.spec.parsed)[2], bool)


@dataclass(frozen=True, eq=False)
class GameSpec(AbstractSpec):
    """An :class:`AbstractSpec` that also carries the :class:`GameProblem` of a non-ReachAvoid spec."""

    problem: GameProblem | None = None



def _gap_verdict(info) -> str:
    """"longest gap [15, 15] within the bound 26" (or "exceeds"): the gap between visits against the
    controller's bound, as a verdict rather than a question."""
    gaps = np.atleast_1d(np.asarray(info["max_gap"]))
    word = "within" if np.all(gaps <= info["bound"]) else "EXCEEDS"
    return f"longest gap {info['max_gap']} {word} the bound {info['bound']}"

def monitor_summary(checks: dict) -> str:
    """One line per the monitors' ``info`` dicts: visit counts, stays, acceptance."""
    parts = []
    for name, info in checks.items():
        k = info.get("kind")
        if k == "parity":
            parts.append(f"{name} parity: {info['cycles_checked']} closed cycles of the product path checked, "
                         f"{info['odd_cycles']} odd; memory mismatches {info['memory_mismatches']}")
        elif k == "buchi":
            parts.append(f"{name} accepting visits per acceptance set min {info['visits_min']} mean "
                         f"{info['visits_mean']} over {info['horizon'] + 1} samples ({_gap_verdict(info)})")
        elif k == "recurrence":
            parts.append(f"{name} visits per target min {info['visits_min']} mean {info['visits_mean']} over "
                         f"{info['horizon'] + 1} samples ({_gap_verdict(info)})")
        elif k == "ltl":
            parts.append(f"{name} accepted {info['accepted']}/{info['runs']} (flloat disagrees on "
                         f"{info['monitor_disagreements']})")
        elif k == "reach-stay":
            parts.append(f"{name} in R at the end {info['in_R_at_end']}")
        else:
            parts.append(f"{name} {k}")
    return "; ".join(parts)
