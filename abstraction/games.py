r"""Game solvers beyond reach-avoid (issue 9): reach-and-stay, (generalized) Büchi, automaton products.

The controller picks the input, the adversary picks the successor in the post box (and, on a product,
any letter consistent with the successor's three-valued label, :mod:`abstraction.automata`).  Every
fixed point runs on the compiled worklists (:mod:`abstraction._kernels`, :mod:`abstraction._game_kernels`);
products are enumerated on the fly, with O(S·Q) state arrays and O(S·Q·M) pair arrays only.

* :func:`solve_reach_stay` — ◇□R ∧ □B: Stay = νZ. (R ∩ B) ∩ CPre(Z) (the safety kernel), then the
  attractor of Stay inside B (the reachability kernel); from Stay the safety controller keeps R ∩ B.
  Sound and memoryless, linear in the transitions.  It is the "reach the invariant" construction: a
  state that could be forced to leave R only finitely often *without* ever being forced into Stay
  (e.g. an R-state whose adversary may stay or take a detour through ¬R) is not in the domain; the
  full co-Büchi fixed point μX.νY. would add such states at O(layers × transitions).
* :func:`solve_recurrence` — □B ∧ ⋀ₖ □◇Rₖ (generalized Büchi) on the plain abstraction:
  νY. ⋀ₖ μX. (Rₖ ∩ CPre(Y)) ∪ CPre(X) inside B.  Each outer round computes Tₖ = Rₖ ∩ Y ∩ CPre(Y) and
  the attractor Xₖ of Tₖ inside Y; Y ← ⋂ₖ Xₖ until stable (at most |B| rounds; each is linear).
* :func:`solve_buchi` — the same on the product with a deterministic (generalized) Büchi automaton.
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

__all__ = ["GameController", "solve_reach_stay", "solve_recurrence", "solve_buchi", "solve_ltl",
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


def _key(abs_, kind, *parts) -> str:
    """Content hash of the abstraction's key, the kind and every mask/table the game used."""
    h = hashlib.sha256(abs_.key.encode() + kind.encode())
    for m in parts:
        h.update(b"-" if m is None else np.ascontiguousarray(m).tobytes() + str(np.shape(m)).encode())
    return h.hexdigest()[:16]


def solve_reach_stay(abs_: Abstraction, target: np.ndarray, safe: np.ndarray, *,
                     allowed: np.ndarray | None = None, stay_allowed: np.ndarray | None = None) -> GameController:
    """◇□R ∧ □B: the attractor, inside ``safe``, of the maximal invariant of ``target ∩ safe``.

    ``stay_allowed``: the pairs the stay phase may use (e.g. the inter-sample tube mask with safe =
    R ∩ B, so that "stay in R" also holds between samples); default ``allowed``."""
    from .synthesis import solve_reach, solve_safety

    t0 = time.perf_counter()
    S = abs_.n_states
    R, B = _mask(target, S, "target"), _mask(safe, S, "safe")
    stay = solve_safety(abs_, R & B, allowed=allowed if stay_allowed is None else stay_allowed, engine="numba")
    reach = solve_reach(abs_, stay.winning, avoid=~B, allowed=allowed, engine="numba")
    choice = reach.choice.copy()
    choice[stay.winning] = stay.choice[stay.winning]
    steps = np.where(reach.winning, reach.steps, -1).astype(np.int32)
    prod = _Product(abs_, None, None, allowed)
    stats = {"seconds": time.perf_counter() - t0, "stay": int(stay.domain_size),
             "layers": reach.stats.get("layers", 0)}
    return _pack("reach-stay", abs_.name, prod, reach.winning.copy(), choice[None], steps[None], np.zeros((1, 1)),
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
    if automaton.kind != "dba":
        raise UserError(f"solve_buchi: needs a Büchi automaton (kind 'dba'), got {automaton.kind!r} — use solve_ltl "
                        "for a DFA")
    B = np.ones(S, bool) if safe is None else _mask(safe, S, "safe")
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
    if automaton.kind != "dfa":
        raise UserError(f"solve_ltl: needs a DFA (kind 'dfa'), got {automaton.kind!r} — use solve_buchi for a Büchi "
                        "automaton")
    B = np.ones(S, bool) if safe is None else _mask(safe, S, "safe")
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
