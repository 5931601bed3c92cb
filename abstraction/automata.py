r"""Automata over region valuations, grid labellings, and a strict HOA reader (issue 9).

*Automaton.*  One dataclass for both kinds: ``table (Q, 2^k)`` int32 — the successor of each state
under each letter, a letter being a bitmask over the ``atoms`` (bit j ⇔ atom j holds) — the
``initial`` state (before any letter is read) and ``accepting (K, Q)``.  A ``'dfa'`` (co-safe LTL,
:func:`dfa_from_formula`, translated by flloat in :mod:`designer.ltl`) has K = 1 and absorbing
accepting states: reaching one settles the formula.  A ``'dba'`` (deterministic Büchi, read from
HOA by :func:`read_hoa`) accepts a run visiting every set ``accepting[j]`` infinitely often
(generalized Büchi; K = 1 is plain Büchi).  A ``'dpa'`` (deterministic parity, from HOA) has a
one-hot ``accepting (d, Q)``: state q has priority p iff ``accepting[p, q]``, in the "max even"
convention (a run is accepted iff the largest priority it sees infinitely often is even; the reader
converts min/odd files).  Letters a state leaves undefined go to a rejecting sink.

*Run convention.*  The automaton reads the label of every sampled state, the first one included:
q₀ = δ(initial, L(x₀)), q_{t+1} = δ(q_t, L(x_{t+1})).  A product state (x, q) carries the q that has
read x's label.

*Labelling* (:class:`Labelling`).  The abstract state x̂ stands for every real state within its
relation radius ε (``‖x − x̂‖∞ ≤ ε``).  Atom a is *certainly true* at x̂ when the whole ball lies in
region a (``contains_ball``: ``must``), *certainly false* when the ball misses it (not
``intersects_ball``), and *ambiguous* otherwise (``may`` but not ``must``).  Both tests are sound
(:mod:`designer.spec`), so the real state's letter σ always satisfies ``must ⊆ σ ⊆ may``.  The games
let the adversary pick any such σ — i.e. every automaton successor of a consistent letter — so an
ambiguous state is never given a label it may not have, and the controller's memory is updated with
the *real* state's letter, which is one of those the game already covered.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from designer.errors import UserError
from designer.hoa import SUBSET, HOAError, parse_hoa_table, read_hoa_text  # noqa: F401  (re-exported)

__all__ = ["Automaton", "Labelling", "HOAError", "dfa_from_formula", "read_hoa", "parse_hoa", "successor_lists"]


@dataclass(frozen=True, eq=False)
class Automaton:
    """A deterministic automaton over the letters 2^atoms (see the module docstring)."""

    kind: str                      # 'dfa' (reach an accepting state), 'dba' (generalized Büchi), 'dpa' (parity)
    atoms: tuple[str, ...]
    table: np.ndarray              # (Q, 2^k) int32
    initial: int
    accepting: np.ndarray          # (K, Q) bool
    name: str = ""

    def __post_init__(self) -> None:
        t = np.asarray(self.table, np.int32)
        acc = np.atleast_2d(np.asarray(self.accepting, bool))
        k = len(self.atoms)
        if t.ndim != 2 or t.shape[1] != 2**k or t.min(initial=0) < 0 or t.max(initial=0) >= t.shape[0]:
            raise ValueError(f"Automaton: table must be (Q, 2^{k}) with entries in [0, Q), got shape {t.shape}")
        if acc.shape[1] != t.shape[0] or not 0 <= self.initial < t.shape[0]:
            raise ValueError("Automaton: accepting must be (K, Q) and initial a state")
        if self.kind not in ("dfa", "dba", "dpa"):
            raise ValueError(f"Automaton: kind must be 'dfa', 'dba' or 'dpa', got {self.kind!r}")
        if self.kind == "dpa" and not np.all(acc.sum(axis=0) == 1):
            raise ValueError("Automaton: a 'dpa' needs a one-hot accepting (d, Q): exactly one priority per state")
        object.__setattr__(self, "table", t)
        object.__setattr__(self, "accepting", acc)

    @property
    def n_states(self) -> int:
        return self.table.shape[0]

    @property
    def priorities(self) -> np.ndarray:
        """``(Q,)`` int64: each state's priority (max-even convention) — 'dpa' only."""
        if self.kind != "dpa":
            raise ValueError(f"Automaton: a {self.kind!r} has no priorities")
        return np.argmax(self.accepting, axis=0).astype(np.int64)

    def run(self, letters) -> np.ndarray:
        """The states q₀, q₁, … after reading each letter of ``letters`` (ints)."""
        q, out = self.initial, []
        for s in letters:  # a trace, not a grid: fine in Python
            q = int(self.table[q, int(s)])
            out.append(q)
        return np.array(out, np.int64)

    def letter(self, truth: dict) -> int:
        """The letter (bitmask) of a valuation ``{atom: bool}``."""
        return int(sum(1 << j for j, a in enumerate(self.atoms) if truth[a]))

    def __repr__(self) -> str:
        return (f"Automaton({self.kind}, {self.n_states} states, atoms {list(self.atoms)}, "
                f"{self.accepting.shape[0]} acceptance set(s))")


def dfa_from_formula(formula, regions=None) -> Automaton:
    """The DFA of a co-safe LTL formula: ``formula`` is a :class:`designer.spec.LTL` or a string
    (checked against ``regions`` if given).  Raises :class:`designer.spec.SpecError` as ``LTL`` does."""
    from designer.ltl import formula_dfa, parse_cosafe
    from designer.spec import LTL

    parsed = formula.parsed if isinstance(formula, LTL) else parse_cosafe(formula, regions)
    table, q0, acc = formula_dfa(parsed)
    return Automaton("dfa", parsed.atoms, table, q0, acc[None], name=parsed.text)


# ---------------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Labelling:
    """Three-valued labels of the grid states: ``must``/``may (S,)`` int64 bitmasks over ``atoms``."""

    atoms: tuple[str, ...]
    must: np.ndarray
    may: np.ndarray

    def __post_init__(self) -> None:
        must = np.asarray(self.must, np.int64).ravel()
        may = np.asarray(self.may, np.int64).ravel() | must  # sound tests agree: inside ⇒ touches
        object.__setattr__(self, "must", must)
        object.__setattr__(self, "may", may)

    @classmethod
    def from_masks(cls, atoms, must: dict, may: dict) -> "Labelling":
        """From per-atom flat bool masks ``must[a]`` (surely in a) and ``may[a]`` (possibly in a)."""
        atoms = tuple(atoms)
        S = np.asarray(next(iter(must.values()))).size if atoms else 0
        mu = np.zeros(S, np.int64)
        ma = np.zeros(S, np.int64)
        for j, a in enumerate(atoms):
            mu |= np.asarray(must[a], bool).ravel().astype(np.int64) << j
            ma |= np.asarray(may[a], bool).ravel().astype(np.int64) << j
        return cls(atoms, mu, ma)

    @classmethod
    def from_sets(cls, grid, regions: dict, atoms, radius) -> "Labelling":
        """Label the grid points of ``grid`` by the regions (``{name: Set}``) for relation radius ``radius``
        (ε, scalar or per axis): must = ball ⊆ region, may = ball ∩ region ≠ ∅."""
        from .spec import cell_mask

        missing = [a for a in atoms if a not in regions]
        if missing:
            raise UserError(f"Labelling: atoms {missing} have no region — add them to regions")
        must = {a: cell_mask(grid, regions[a], mode="inside", radius=radius) for a in atoms}
        may = {a: cell_mask(grid, regions[a], mode="touch", radius=radius) for a in atoms}
        return cls.from_masks(atoms, must, may)

    @classmethod
    def none(cls, n_states: int) -> "Labelling":
        return cls((), np.zeros(n_states, np.int64), np.zeros(n_states, np.int64))

    @property
    def n_ambiguous(self) -> int:
        return int(np.count_nonzero(self.must != self.may))

    def classes(self):
        """``cls (S,)`` int32 and the distinct ``(must, may)`` pairs ``(C,)`` each."""
        k = len(self.atoms)
        key = (self.must << k) | self.may
        uniq, inv = np.unique(key, return_inverse=True)
        return inv.astype(np.int32).ravel(), uniq >> k, uniq & ((1 << k) - 1)


def successor_lists(aut: Automaton, must_c: np.ndarray, may_c: np.ndarray, states=None):
    """CSR lists N(c, q) = {δ(q, σ) : must_c ⊆ σ ⊆ may_c} over (class c, state q ∈ ``states``, default
    all): ``nptr (C·|states| + 1)``, ``nidx`` int64 (sorted per list).  Class- and automaton-sized work."""
    L = aut.table.shape[1]
    states = range(aut.n_states) if states is None else states
    sig = np.arange(L, dtype=np.int64)
    cons = ((sig[None] & ~may_c[:, None]) == 0) & ((must_c[:, None] & ~sig[None]) == 0)   # (C, L)
    lists = [np.unique(aut.table[q, cons[c]]) for c in range(cons.shape[0]) for q in states]
    nptr = np.zeros(len(lists) + 1, np.int64)
    nptr[1:] = np.cumsum([x.size for x in lists])
    nidx = np.concatenate(lists).astype(np.int64) if lists else np.zeros(0, np.int64)
    return nptr, nidx


# ---------------------------------------------------------------------------------------------------
# HOA: the strict reader lives in designer.hoa (designer.spec.DBA validates files with it); these wrap
# its table into an Automaton.
def _from_table(t) -> Automaton:
    return Automaton("dpa" if t.acceptance == "parity" else "dba", t.atoms, t.table, t.initial, t.accepting,
                     name=t.name)


def parse_hoa(text: str, where: str = "HOA", *, parity: bool = False) -> Automaton:
    """Parse HOA text into a ``'dba'`` :class:`Automaton` (strict subset, :data:`designer.hoa.SUBSET`);
    ``parity=True``: a deterministic parity automaton instead, a ``'dpa'`` (:data:`designer.hoa.PARITY_SUBSET`)."""
    return _from_table(parse_hoa_table(text, where, parity=parity))


def read_hoa(path, where: str | None = None, *, parity: bool = False) -> Automaton:
    """Read a deterministic (generalized) Büchi — or, ``parity=True``, parity — automaton from an HOA file."""
    return _from_table(read_hoa_text(path, where, parity=parity)[1])
