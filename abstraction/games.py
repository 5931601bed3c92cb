r"""Game solvers beyond reach-avoid (issue 9): reach-and-stay, (generalized) Büchi, automaton products.

The controller picks the input, the adversary picks the successor in the post box (and, on a product,
any letter consistent with the successor's three-valued label, :mod:`abstraction.automata`).  Every
fixed point runs on the compiled worklists (:mod:`abstraction._kernels`, :mod:`abstraction._game_kernels`);
products are enumerated on the fly, with O(S·Q) state arrays and O(S·Q·M) pair arrays only.

* :func:`solve_reach_stay` — ◇□R ∧ □B exactly: the co-Büchi fixed point μX. νY. B ∩ ((R ∩ CPre(Y))
  ∪ CPre(X)), as rounds of the safety kernel (stay in R ∩ B or move into the layers already won)
  and the reachability kernel (attract to them inside B); O(layers × transitions).  Memoryless; its
  ``steps`` are the rank φ, a bound on the samples outside R.  (It replaces "reach the invariant of
  R ∩ B", which lost e.g. an R-state whose adversary may stay or take a detour through ¬R.)
* :func:`solve_recurrence` — □B ∧ ⋀ₖ □◇Rₖ (generalized Büchi) on the plain abstraction:
  νY. ⋀ₖ μX. (Rₖ ∩ CPre(Y)) ∪ CPre(X) inside B.  Each outer round computes Tₖ = Rₖ ∩ Y ∩ CPre(Y) and
  the attractor Xₖ of Tₖ inside Y; Y ← ⋂ₖ Xₖ until stable (at most |B| rounds; each is linear).
* :func:`solve_buchi` — the same on the product with a deterministic (generalized) Büchi automaton.
* :func:`solve_parity` — the product with a deterministic parity automaton (max-even priorities):
  the invariant of B × Q, then Zielonka's recursive algorithm with compiled attractors (O(P^d)
  attractors in the worst case for d priorities); a positional strategy on the product.
* :func:`solve_ltl` — co-safe LTL ∧ □B: the attractor, on the product with the formula's DFA, of
  {(x, q) : q accepting, x in the maximal invariant of B}, inside B × Q; after acceptance the safety
  controller of B takes over (the formula is settled, □B remains).

Controllers carry memory: the automaton state q (updated with the real state's letter) and, for
generalized Büchi, the index j of the target set being pursued.  The mode update is: after a move,
advance j past every set the new (x, q) lies in (at most K times).  From mode j the controller plays
the attractor input of Tⱼ (strictly fewer worst-case steps), and in Tⱼ an input that keeps it in Y;
so every set is visited within (max steps + 1) moves of being pursued, forever.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np

from designer.errors import UserError

from .automata import Automaton, Labelling, successor_lists

if TYPE_CHECKING:
    from .transitions import Abstraction

__all__ = ["GameController", "solve_reach_stay", "solve_recurrence", "solve_buchi", "solve_parity", "solve_ltl",
           "load_game_controller"]

_ARRAYS = ("winning", "choice", "steps", "memory", "targets", "accepting")


@dataclass(frozen=True, eq=False)
class GameController:
    """A controller with memory, over the abstraction's flat state indices.

    ``choice, steps (S, Q, K)`` int32: the input and the worst-case steps to the pursued set in memory
    (q, j) (−1 outside the domain); ``winning (S,)``: states from which the controller wins for every
    letter the first sample may have; ``memory (Q, 2^k)``: the automaton table (next q given q and the
    letter of the new state, bits over ``atoms``); ``initial``: its state before any letter;
    ``targets (K, S)`` and ``accepting (K, Q)``: (x, q) lies in set j iff ``targets[j, x] &
    accepting[j, q]``.  Q = 1 and ``memory = 0`` without an automaton; K = 1 without generalized sets.
    Kind ``'parity'``: ``accepting (d, Q)`` is the one-hot priority table (max even), K = 1, steps 0 on
    the winning product states.  Kind ``'reach-stay'``: ``steps`` is the rank φ (a bound on the
    samples outside R; 0 on the invariant inside R).
    """

    kind: str
    name: str
    winning: np.ndarray
    choice: np.ndarray
    steps: np.ndarray
    memory: np.ndarray
    targets: np.ndarray
    accepting: np.ndarray
    initial: int
    atoms: tuple
    n_inputs: int
    key: str
    params: dict
    stats: dict = field(default_factory=dict)

    @property
    def n_memory(self) -> int:
        return self.memory.shape[0]

    @property
    def n_modes(self) -> int:
        return self.targets.shape[0]

    @property
    def domain_size(self) -> int:
        return int(self.winning.sum())

    @property
    def status(self) -> str:
        if self.domain_size == 0:
            return (f"{self.name}: the {self.kind} winning domain is empty — the abstract spec is unsatisfiable on "
                    "this grid (refine η/ω: eta_max/max_inputs, --eta-max/--max-inputs; shrink ε: epsilon_max, "
                    "--epsilon-max; or enlarge the regions)")
        if self.kind == "parity":
            return (f"{self.name}: {self.domain_size} winning states (parity, {self.accepting.shape[0]} priorities, "
                    f"{self.n_memory} automaton states)")
        if self.kind == "reach-stay":
            return (f"{self.name}: {self.domain_size} winning states (reach-stay), at most {int(self.steps.max())} "
                    "samples outside R")
        return (f"{self.name}: {self.domain_size} winning states ({self.kind}), max {int(self.steps.max())} steps "
                "between visits" if self.kind in ("recurrence", "buchi") else
                f"{self.name}: {self.domain_size} winning states ({self.kind}), max {int(self.steps.max())} steps")

    # ---- running the controller (one state at a time: the closed loop's job, not a grid loop)
    def _in_set(self, j: int, x: int, q: int) -> bool:
        return bool(self.targets[j, x] and self.accepting[j, q])

    def _advance(self, j: int, x: int, q: int) -> int:
        for _ in range(self.n_modes):
            if not self._in_set(j, x, q):
                break
            j = (j + 1) % self.n_modes
        return j

    def start(self, x: int, letter: int = 0) -> tuple[int, int]:
        """Memory (q, j) at the first sample: ``letter`` = the real state's valuation of ``atoms``."""
        q = int(self.memory[self.initial, letter])
        return q, self._advance(0, x, q)

    def update(self, q: int, j: int, x_next: int, letter: int = 0) -> tuple[int, int]:
        """Memory after moving to ``x_next`` whose real state has valuation ``letter``."""
        q2 = int(self.memory[q, letter])
        return q2, self._advance(j, x_next, q2)

    def input(self, x: int, q: int = 0, j: int = 0) -> int:
        return int(self.choice[x, q, j])

    # ---- storage
    def arrays(self) -> dict[str, np.ndarray]:
        return {k: getattr(self, k) for k in _ARRAYS}

    def save(self, path: str | Path, **extra) -> Path:
        """Write a ``.npz`` with a sha256 per array and one over everything (:mod:`abstraction.integrity`)."""
        from .integrity import save_archive

        return save_archive(path, {"format": 1, "type": "game", "kind": self.kind, "name": self.name,
                                   "n_inputs": self.n_inputs, "key": self.key, "params": self.params,
                                   "initial": self.initial, "atoms": list(self.atoms), **extra}, self.arrays())

    def __repr__(self) -> str:
        rows = [("kind", self.kind), ("domain", f"{self.domain_size}/{self.winning.size}"),
                ("memory states Q", self.n_memory), ("target sets K", self.n_modes),
                ("atoms", ", ".join(self.atoms) or "—"),
                ("max steps", int(self.steps.max()) if self.domain_size else -1), ("key", self.key)]
        rows += [(k, f"{v:.3g}" if isinstance(v, float) else v) for k, v in self.stats.items()
                 if isinstance(v, (int, float, str))]
        w = max(len(r[0]) for r in rows)
        return f"GameController {self.name!r}\n" + "\n".join(f"  {k:<{w}}  {v}" for k, v in rows)


def load_game_controller(path: str | Path, *, expect_key: str | None = None) -> GameController:
    """Load a saved :class:`GameController`, checking every array and the metadata against their sha256
    (:class:`abstraction.integrity.IntegrityError` names what differs; a wrong ``expect_key`` raises
    :class:`abstraction.synthesis.HashMismatch`)."""
    import zipfile

    from .integrity import IntegrityError, array_digest, meta_digest
    from .synthesis import HashMismatch

    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            arrays = {k: z[k] for k in _ARRAYS if k in z.files}
            extra = sorted(set(z.files) - set(_ARRAYS) - {"meta"})
    except (zipfile.BadZipFile, OSError, EOFError, KeyError, ValueError, json.JSONDecodeError) as exc:
        raise IntegrityError(f"{path}: not a readable dbsynth controller archive ({type(exc).__name__}) — rerun "
                             "`dbsynth run`") from None
    if not isinstance(meta, dict) or "sha256" not in meta or "arrays_sha256" not in meta or meta.get("type") != "game":
        raise IntegrityError(f"{path}: no game-controller integrity record (not written by "
                             "GameController.save) — rerun `dbsynth run`")
    if meta_digest(meta) != meta["sha256"]:
        raise IntegrityError(f"{path}: the metadata does not match its recorded sha256 (edited after dbsynth "
                             "wrote it) — rerun `dbsynth run`")
    recorded = meta["arrays_sha256"]
    if extra or set(arrays) != set(recorded) or set(arrays) != set(_ARRAYS):
        raise IntegrityError(f"{path}: arrays {sorted(set(arrays) ^ set(recorded)) + extra} are missing or were "
                             "added after dbsynth wrote it — rerun `dbsynth run`")
    for k, a in arrays.items():
        if array_digest(k, a) != recorded[k]:
            raise IntegrityError(f"{path}: array {k!r} does not match its recorded sha256 (edited after dbsynth "
                                 "wrote it) — rerun `dbsynth run`")
    if expect_key is not None and meta["key"] != expect_key:
        raise HashMismatch(f"{path}: controller was built for key {meta['key']}, this model/parameters hash to "
                           f"{expect_key} — rebuild it (dbsynth run) instead of reusing it")
    return GameController(meta["kind"], meta["name"], arrays["winning"], arrays["choice"], arrays["steps"],
                          arrays["memory"], arrays["targets"], arrays["accepting"], int(meta["initial"]),
                          tuple(meta["atoms"]), int(meta["n_inputs"]), meta["key"], meta["params"], {"meta": meta})


# ---------------------------------------------------------------------------------------------------
class _Product:
    """The kernels' view of abstraction × automaton: grid layout, label classes, successor lists."""

    def __init__(self, abs_: Abstraction, aut: Automaton | None, labels: Labelling | None, allowed):
        from .synthesis import _slice_layout

        S, M = abs_.n_states, abs_.n_inputs
        self.a, self.S, self.M = abs_, S, M
        self.dep, self.sl_strides = _slice_layout(abs_)
        self.shape = np.array(abs_.states.shape, np.int64)
        self.allowed = None if allowed is None else np.asarray(allowed, bool).reshape(S, M)
        if aut is None:
            self.Q = 1
            self.cls = np.zeros(S, np.int32)
            self.nptr = np.array([0, 1], np.int64)
            self.nidx = np.zeros(1, np.int64)
            self.n_classes = 1
            self.init_lists = [np.zeros(1, np.int64)]
            return
        if labels is None or tuple(labels.atoms) != tuple(aut.atoms):
            raise UserError(f"games: the labelling's atoms {None if labels is None else list(labels.atoms)} must be "
                            f"the automaton's {list(aut.atoms)} in that order — build it with "
                            "Labelling.from_sets(grid, regions, automaton.atoms, epsilon)")
        if labels.must.size != S:
            raise UserError(f"games: the labelling has {labels.must.size} states, the abstraction {S}")
        self.Q = aut.n_states
        self.cls, must_c, may_c = labels.classes()
        self.n_classes = must_c.size
        self.nptr, self.nidx = successor_lists(aut, must_c, may_c)
        # first sample: q = δ(initial, σ) for every letter σ consistent with x's class
        p0, i0 = successor_lists(aut, must_c, may_c, states=[aut.initial])
        self.init_lists = [i0[p0[c]:p0[c + 1]] for c in range(self.n_classes)]

    def attractor(self, target: np.ndarray, within: np.ndarray):
        from ._game_kernels import attractor_fixed_point

        a = self.a
        return attractor_fixed_point(self.shape, a.relative.copy(), self.dep, self.sl_strides, a.lo, a.hi, a.valid,
                                     self.allowed, self.M, self.Q, self.cls, self.nptr, self.nidx,
                                     np.ascontiguousarray(target, bool), np.ascontiguousarray(within, bool))

    def cpre(self, Y: np.ndarray, cand: np.ndarray) -> np.ndarray:
        from ._game_kernels import product_cpre

        a = self.a
        return product_cpre(self.shape, a.relative.copy(), self.dep, self.sl_strides, a.lo, a.hi, a.valid,
                            self.allowed if self.allowed is not None else np.ones((1, 1), bool),
                            self.allowed is not None, self.M, self.Q, self.cls, self.nptr, self.nidx,
                            np.ascontiguousarray(Y, bool), np.ascontiguousarray(cand, bool))

    def safety(self, region: np.ndarray, exits: np.ndarray | None = None):
        """νZ. region ∩ CPre(Z ∪ exits) on the product, and an input per state of Z whose successors all
        lie in Z ∪ exits (−1 elsewhere).  Rounds of the compiled CPre: the first tests every state of
        ``region``; a later one only the states whose grid cell lies within the abstraction's reach
        radius of a cell removed in the round before (only their posts can have changed).  Rounds: at
        most the length of the longest removal chain; each is O(P) plus the scans of its candidates."""
        from .synthesis import _dilate

        P = self.S * self.Q
        Z = np.ascontiguousarray(region, bool).copy()
        ex = np.zeros(P, bool) if exits is None else np.asarray(exits, bool)
        D = self.a.reach_radius()
        shape = tuple(self.a.states.shape)
        cand = Z.copy()
        choice = np.full(P, -1, np.int32)
        while True:
            c = self.cpre(Z | ex, cand)
            gone = cand & (c < 0)
            choice[cand] = c[cand]
            if not gone.any():
                break
            Z &= ~gone
            cells = gone.reshape(self.S, self.Q).any(axis=1)
            cand = Z & np.repeat(_dilate(cells, shape, D), self.Q)
        choice[~Z] = -1
        return Z, choice

    def initially_winning(self, good: np.ndarray) -> np.ndarray:
        """x wins iff (x, q) is good for every q the first letter may give (vectorized per class)."""
        good = good.reshape(self.S, self.Q)
        out = np.zeros(self.S, bool)
        for c, qs in enumerate(self.init_lists):  # classes: a handful
            m = self.cls == c
            out[m] = good[np.ix_(np.flatnonzero(m), qs)].all(axis=1)
        return out


def _generalized_buchi(prod: _Product, F: np.ndarray, W: np.ndarray):
    """νY. ⋀ⱼ μX. (Fⱼ ∩ CPre(Y)) ∪ CPre(X) inside W (all (S·Q,)); returns Y, steps and choice (K, S·Q)."""
    K = F.shape[0]
    Y = W.copy()
    rounds = 0
    while True:
        rounds += 1
        steps = np.full((K, Y.size), -1, np.int32)
        choice = np.full((K, Y.size), -1, np.int32)
        Ynew = Y.copy()
        for j in range(K):
            c = prod.cpre(Y, F[j] & Y)
            T = c >= 0
            steps[j], choice[j] = prod.attractor(T, Y)
            choice[j][T] = c[T]
            Ynew &= steps[j] >= 0
        if np.array_equal(Ynew, Y):
            return Y, steps, choice, rounds
        Y = Ynew


def _pack(kind, name, prod, win, choice_kp, steps_kp, memory, targets, accepting, initial, atoms, key, stats):
    S, Q = prod.S, prod.Q
    K = choice_kp.shape[0]
    choice = np.ascontiguousarray(choice_kp.reshape(K, S, Q).transpose(1, 2, 0)).astype(np.int32)
    steps = np.ascontiguousarray(steps_kp.reshape(K, S, Q).transpose(1, 2, 0)).astype(np.int32)
    return GameController(kind, name, win, choice, steps, np.asarray(memory, np.int32), np.asarray(targets, bool),
                          np.asarray(accepting, bool), int(initial), tuple(atoms), prod.M, key,
                          dict(prod.a.params), stats)


def _mask(m, S, what):
    m = np.asarray(m, bool).ravel()
    if m.size != S:
        raise UserError(f"games: {what} has {m.size} entries, the abstraction has {S} states")
    return m


def _automaton_safe(abs_, automaton, safe, who: str, kind: str, what: str, use: str) -> np.ndarray:
    """The product games' common entry: ``automaton`` must be of ``kind``; the safe mask (default all)."""
    if automaton.kind != kind:
        raise UserError(f"{who}: needs {what} (kind {kind!r}), got {automaton.kind!r} — use {use}")
    S = abs_.n_states
    return np.ones(S, bool) if safe is None else _mask(safe, S, "safe")


def _key(abs_, kind, *parts) -> str:
    """Content hash of the abstraction's key, the kind and every mask/table the game used."""
    h = hashlib.sha256(abs_.key.encode() + kind.encode())
    for m in parts:
        h.update(b"-" if m is None else np.ascontiguousarray(m).tobytes() + str(np.shape(m)).encode())
    return h.hexdigest()[:16]


def solve_reach_stay(abs_: Abstraction, target: np.ndarray, safe: np.ndarray, *,
                     allowed: np.ndarray | None = None, stay_allowed: np.ndarray | None = None) -> GameController:
    r"""◇□R ∧ □B, exactly: the co-Büchi winning region W = μX. νY. B ∩ ((R ∩ CPreₛ(Y)) ∪ CPre(X)).

    ``stay_allowed``: the pairs a *stay* move may use (e.g. the inter-sample tube mask with safe =
    R ∩ B, so that "stay in R" also holds between samples); default ``allowed``.  CPreₛ uses it,
    CPre (the moves that make progress towards the lower layers) uses ``allowed``.

    Computed as layers of the compiled kernels (no loop over states): W₀ = ∅ and, per round i,

    * Sᵢ = (νZ. ((R ∩ B) ∪ Wᵢ₋₁) ∩ CPre(Z)) ∖ Wᵢ₋₁ — the safety kernel, with the stay mask on the new
      states and ``allowed ∪ stay_allowed`` on Wᵢ₋₁ (Wᵢ₋₁ is closed under its own strategy, so it is
      never removed): from Sᵢ the controller keeps the sampled state in R ∩ B or moves into Wᵢ₋₁;
    * Wᵢ = the attractor of Wᵢ₋₁ ∪ Sᵢ inside B (the reachability kernel),

    until Wᵢ = Wᵢ₋₁.  Its fixed point is W (W contains every μ-iterate Xᵢ of the formula: Xᵢ ∖ W would
    be a post-fixed point of Y ↦ R ∩ B ∩ CPreₛ(Y ∪ W), hence ⊆ S ⊆ W; the converse by the strategy
    below).  Rounds: at most the number of distinct layers + 1 (≤ |B|); each round is linear in the
    transitions, so the worst case is O(layers × transitions) — a handful of rounds in practice.

    Controller (memoryless; co-Büchi games need no memory): the layer i and the attractor steps k
    give the rank φ = offᵢ + k with offᵢ = Σ_{l<i} (max steps in layer l + 1).  In Sᵢ (k = 0) it
    plays the safety choice (successors in Sᵢ ∪ Wᵢ₋₁: same or lower rank); elsewhere the attractor
    choice (strictly lower rank).  φ never increases, and decreases on every move that is not a stay
    move; a stay move is played from R only.  Hence every play stays in B, leaves R at most φ(x₀)
    times (``steps`` = φ is that bound), and eventually makes stay moves only — inside R.  ``steps
    == 0`` exactly on S₁ = νZ. R ∩ B ∩ CPreₛ(Z), the invariant inside R.
    """
    from .synthesis import solve_reach, solve_safety

    t0 = time.perf_counter()
    S, M = abs_.n_states, abs_.n_inputs
    R, B = _mask(target, S, "target"), _mask(safe, S, "safe")
    al = np.ones((S, M), bool) if allowed is None else np.asarray(allowed, bool).reshape(S, M)
    st = al if stay_allowed is None else np.asarray(stay_allowed, bool).reshape(S, M)
    both = al | st
    W = np.zeros(S, bool)
    choice = np.full(S, -1, np.int32)
    steps = np.full(S, -1, np.int32)
    off, rounds = 0, 0
    while True:
        rounds += 1
        mix = np.where(W[:, None], both, st)
        inv = solve_safety(abs_, (R & B) | W, allowed=mix, engine="numba")
        Snew = inv.winning & ~W
        if not Snew.any():
            break
        reach = solve_reach(abs_, W | Snew, avoid=~B, allowed=al, engine="numba")
        layer = reach.winning & ~W
        if not layer.any():
            break
        k = reach.steps
        choice[layer] = np.where(Snew[layer], inv.choice[layer], reach.choice[layer])
        steps[layer] = off + k[layer]
        off += int(k[layer].max()) + 1
        W |= layer
    prod = _Product(abs_, None, None, allowed)
    stats = {"seconds": time.perf_counter() - t0, "stay": int((steps == 0).sum()), "rounds": rounds,
             "layers": rounds - 1}
    return _pack("reach-stay", abs_.name, prod, W.copy(), choice[None], steps[None], np.zeros((1, 1)),
                 np.ones((1, S)), np.ones((1, 1)), 0, (), _key(abs_, "reach-stay", R, B, allowed, stay_allowed), stats)


def solve_recurrence(abs_: Abstraction, targets: Sequence[np.ndarray], safe: np.ndarray, *,
                     allowed: np.ndarray | None = None) -> GameController:
    """□B ∧ ⋀ₖ □◇Rₖ (generalized Büchi) on the abstraction; ``targets``: flat masks, one per Rₖ."""
    t0 = time.perf_counter()
    S = abs_.n_states
    if len(targets) == 0:
        raise UserError("solve_recurrence: targets is empty — give at least one target mask")
    F = np.stack([_mask(t, S, f"targets[{j}]") for j, t in enumerate(targets)])
    B = _mask(safe, S, "safe")
    prod = _Product(abs_, None, None, allowed)
    Y, steps, choice, rounds = _generalized_buchi(prod, F, B)
    stats = {"seconds": time.perf_counter() - t0, "rounds": rounds}
    return _pack("recurrence", abs_.name, prod, Y.copy(), choice, steps, np.zeros((1, 1)), F,
                 np.ones((F.shape[0], 1)), 0, (), _key(abs_, "recurrence", B, allowed, *F), stats)


def solve_buchi(abs_: Abstraction, automaton: Automaton, labels: Labelling, safe: np.ndarray | None = None, *,
                allowed: np.ndarray | None = None) -> GameController:
    """The product game with a deterministic (generalized) Büchi automaton, inside ``safe`` (default: all)."""
    t0 = time.perf_counter()
    S = abs_.n_states
    B = _automaton_safe(abs_, automaton, safe, "solve_buchi", "dba", "a Büchi automaton", "solve_ltl for a DFA")
    prod = _Product(abs_, automaton, labels, allowed)
    Q = prod.Q
    F = np.repeat(automaton.accepting[:, None, :], S, axis=1).reshape(automaton.accepting.shape[0], S * Q)
    W = np.repeat(B, Q)
    Y, steps, choice, rounds = _generalized_buchi(prod, F, W)
    win = prod.initially_winning(Y)
    stats = {"seconds": time.perf_counter() - t0, "rounds": rounds, "label_classes": prod.n_classes,
             "ambiguous_states": labels.n_ambiguous}
    return _pack("buchi", abs_.name, prod, win, choice, steps, automaton.table, np.ones((F.shape[0], S)),
                 automaton.accepting, automaton.initial, automaton.atoms,
                 _key(abs_, "buchi", B, allowed, automaton.table, automaton.accepting, labels.must, labels.may), stats)


def solve_ltl(abs_: Abstraction, automaton: Automaton, labels: Labelling, safe: np.ndarray | None = None, *,
              allowed: np.ndarray | None = None) -> GameController:
    """Co-safe LTL ∧ □B on the product with the formula's DFA (:func:`abstraction.automata.dfa_from_formula`)."""
    from .synthesis import solve_safety

    t0 = time.perf_counter()
    S = abs_.n_states
    B = _automaton_safe(abs_, automaton, safe, "solve_ltl", "dfa", "a DFA", "solve_buchi for a Büchi automaton")
    inv = solve_safety(abs_, B, allowed=allowed, engine="numba")
    prod = _Product(abs_, automaton, labels, allowed)
    Q = prod.Q
    acc = automaton.accepting[0]
    target = (inv.winning[:, None] & acc[None, :]).ravel()
    steps, choice = prod.attractor(target, np.repeat(B, Q))
    # accepting memory: the formula is settled; the safety controller keeps □B
    ch = choice.reshape(S, Q)
    ch[:, acc] = np.where(inv.winning[:, None], inv.choice[:, None], ch[:, acc])
    win = prod.initially_winning(steps >= 0)
    stats = {"seconds": time.perf_counter() - t0, "invariant": int(inv.domain_size),
             "label_classes": prod.n_classes, "ambiguous_states": labels.n_ambiguous}
    return _pack("ltl", abs_.name, prod, win, choice[None], steps[None], automaton.table, np.ones((1, S)),
                 np.zeros((1, Q)), automaton.initial, automaton.atoms,
                 _key(abs_, "ltl", B, allowed, automaton.table, automaton.accepting, labels.must, labels.may), stats)


def _zielonka(prod: _Product, pr: np.ndarray, G0: np.ndarray):
    r"""Zielonka's recursive algorithm for the parity condition "the largest priority seen infinitely
    often is even" on the product arena ``G0`` (a controlled invariant: every state has an input with
    all successors in G0).  Returns (W, choice (P,), calls).

    Subgames are Γ(G, D): states G; D = states already known (or, in the even case, assumed) good
    for the controller, where a play that enters D counts as won; states outside G ∪ D lose.  This
    replaces the edge deletion of the textbook subgame by sinks, which the compiled kernels express
    with their target/within masks: the controller's attractor is ``attractor(T ∪ D, G ∪ D)``, the
    adversary's attractor of T is G ∖ νZ. (G ∖ T) ∩ CPre(Z ∪ D) (:meth:`_Product.safety`).  With d the
    largest priority in G and T its states:

    * d even: A = Attr_C(T); solve Γ(G ∖ A, D ∪ A).  If the controller wins all of it, it wins all of
      G (attractor choice on A ∖ T, any input into G ∪ D on T, the subgame's choice elsewhere: a play
      that keeps returning to A sees d infinitely often).  Else its losing part L is truly lost
      (the adversary never needs the assumed-good A); remove Attr_A(L) and repeat on the rest.
    * d odd: A = Attr_A(T); solve Γ(G ∖ A, D) (A now loses).  Its winning part W′ is truly won; if
      empty, the controller wins nothing of G.  Else B = Attr_C(W′ ∪ D) is won (attractor choice on
      B ∖ W′); repeat on Γ(G ∖ B, D ∪ B).

    Each level removes at least one state per round and recurses once per round on a game with one
    priority fewer: O(P^d) attractor computations in the worst case for d priorities (Zielonka's bound,
    each attractor linear in the product's transitions, each ν-step of the adversary's attractor a few
    compiled CPre rounds); realistic automata (d ≤ 8) on abstraction products need a few calls.
    """
    P = pr.size
    choice = np.full(P, -1, np.int32)
    calls = [0]

    def attr_c(T, G, D):
        steps, ch = prod.attractor(T | D, G | D)
        return (steps >= 0) & G, ch

    def solve(G, D):
        calls[0] += 1
        won = np.zeros(P, bool)
        G = G.copy()
        D = D.copy()
        while G.any():
            d = int(pr[G].max())
            T = G & (pr == d)
            if d % 2 == 0:
                A, ch = attr_c(T, G, D)
                W1 = solve(G & ~A, D | A)
                L = G & ~A & ~W1
                if not L.any():
                    sel = A & ~T
                    choice[sel] = ch[sel]
                    c = prod.cpre(G | D, T)
                    choice[T] = c[T]
                    return won | G
                Zs, _ = prod.safety(G & ~L, D)
                G &= Zs                                   # drop Attr_A(L), lost in Γ(G, D)
            else:
                Zs, _ = prod.safety(G & ~T, D)            # G ∖ Attr_A(T)
                W1 = solve(Zs, D)
                if not W1.any():
                    return won
                Bm, ch = attr_c(W1, G, D)
                sel = Bm & ~W1
                choice[sel] = ch[sel]
                won |= Bm
                D |= Bm
                G &= ~Bm
        return won

    W = solve(G0, np.zeros(P, bool))
    choice[~W] = -1
    return W, choice, calls[0]


def solve_parity(abs_: Abstraction, automaton: Automaton, labels: Labelling, safe: np.ndarray | None = None, *,
                 allowed: np.ndarray | None = None) -> GameController:
    """The product game with a deterministic parity automaton (kind ``'dpa'``), inside ``safe``.

    The automaton's ``accepting (d, Q)`` is one-hot: state q has priority p iff ``accepting[p, q]``,
    normalized to "max even" (the largest priority seen infinitely often is even; :mod:`designer.hoa`
    converts min/odd conventions).  First the maximal invariant of B × Q on the product (every state
    outside loses), then :func:`_zielonka` on it.  The controller is positional on the product: its
    memory is the automaton state (as for a DBA), ``choice (S, Q, 1)``; ``steps`` is 0 on the winning
    product states and −1 elsewhere (a parity objective has no step bound).
    """
    t0 = time.perf_counter()
    S = abs_.n_states
    B = _automaton_safe(abs_, automaton, safe, "solve_parity", "dpa", "a parity automaton",
                        "solve_buchi for a Büchi automaton, solve_ltl for a DFA")
    prod = _Product(abs_, automaton, labels, allowed)
    Q = prod.Q
    prio = automaton.priorities
    pr = np.tile(prio, S)
    G0, _ = prod.safety(np.repeat(B, Q))
    W, choice, calls = _zielonka(prod, pr, G0)
    win = prod.initially_winning(W)
    steps = np.where(W, 0, -1).astype(np.int32)
    stats = {"seconds": time.perf_counter() - t0, "zielonka_calls": calls, "priorities": int(prio.max()) + 1,
             # states (as for every other controller) from which some memory state keeps □B; the
             # product count beside it
             "invariant": int(G0.reshape(S, Q).any(axis=1).sum()), "invariant_product": int(G0.sum()),
             "label_classes": prod.n_classes, "ambiguous_states": labels.n_ambiguous}
    return _pack("parity", abs_.name, prod, win, choice[None], steps[None], automaton.table, np.ones((1, S)),
                 automaton.accepting, automaton.initial, automaton.atoms,
                 _key(abs_, "parity", B, allowed, automaton.table, automaton.accepting, labels.must, labels.may), stats)
