r"""Automata over region valuations, grid labellings, and a strict HOA reader (issue 9).

*Automaton.*  One dataclass for both kinds: ``table (Q, 2^k)`` int32 — the successor of each state
under each letter, a letter being a bitmask over the ``atoms`` (bit j ⇔ atom j holds) — the
``initial`` state (before any letter is read) and ``accepting (K, Q)``.  A ``'dfa'`` (co-safe LTL,
:func:`dfa_from_formula`, translated by flloat in :mod:`designer.ltl`) has K = 1 and absorbing
accepting states: reaching one settles the formula.  A ``'dba'`` (deterministic Büchi, read from
HOA by :func:`read_hoa`) accepts a run visiting every set ``accepting[j]`` infinitely often
(generalized Büchi; K = 1 is plain Büchi).  Letters a state leaves undefined go to a rejecting sink.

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

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from designer.errors import UserError
from designer.ltl import MAX_ATOMS

__all__ = ["Automaton", "Labelling", "HOAError", "dfa_from_formula", "read_hoa", "parse_hoa", "successor_lists"]


class HOAError(UserError, ValueError):
    """An automaton file that does not parse, or lies outside the supported HOA subset."""


@dataclass(frozen=True, eq=False)
class Automaton:
    """A deterministic automaton over the letters 2^atoms (see the module docstring)."""

    kind: str                      # 'dfa' (reach an accepting state) or 'dba' (generalized Büchi)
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
        if self.kind not in ("dfa", "dba"):
            raise ValueError(f"Automaton: kind must be 'dfa' or 'dba', got {self.kind!r}")
        object.__setattr__(self, "table", t)
        object.__setattr__(self, "accepting", acc)

    @property
    def n_states(self) -> int:
        return self.table.shape[0]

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
# HOA (Hanoi Omega-Automata format), strict subset: one initial state, explicit labels on every
# edge, state-based acceptance Inf(0)&…&Inf(K−1) (or t), deterministic.  Anything else is refused.

_TOKEN = re.compile(r'\s*(?:(/\*.*?\*/)|("(?:[^"\\]|\\.)*")|(--BODY--|--END--|--ABORT--)|([A-Za-z_][\w-]*:)'
                    r'|(-?\d+)|([A-Za-z_@][\w-]*)|([\[\]{}()!&|]))', re.S)
SUBSET = ("deterministic automata with state-based acceptance Inf(0)&…&Inf(K−1) (Büchi / generalized "
          "Büchi) or t, one initial state and an explicit label on every edge")


def _tokens(text: str, where: str):
    pos, out = 0, []
    text = text.rstrip()
    while pos < len(text):
        m = _TOKEN.match(text, pos)
        if not m or m.end() == pos:
            line = text.count("\n", 0, pos) + 1
            raise HOAError(f"{where}: does not parse as HOA at line {line} near {text[pos:pos + 20]!r}")
        pos = m.end()
        if m.group(1):
            continue
        kind = ["", "comment", "str", "sep", "hdr", "int", "id", "p"][m.lastindex]
        out.append((kind, m.group(m.lastindex), text.count("\n", 0, m.start()) + 1))
    return out


class _Label:
    """Recursive descent over ``t f INT ! & | ( )``; evaluates to the (2^k,) bool vector of letters."""

    def __init__(self, toks, i, k, where):
        self.t, self.i, self.k, self.where = toks, i, k, where
        self.bits = ((np.arange(2**k)[:, None] >> np.arange(k)) & 1).astype(bool) if k else np.zeros((1, 0), bool)

    def peek(self):
        return self.t[self.i][1] if self.i < len(self.t) else None

    def fail(self, what):
        line = self.t[min(self.i, len(self.t) - 1)][2]
        return HOAError(f"{self.where}: line {line}: {what} in an edge label — labels use t, f, AP numbers, !, &, |")

    def expr(self):
        v = self.conj()
        while self.peek() == "|":
            self.i += 1
            v = v | self.conj()
        return v

    def conj(self):
        v = self.atom()
        while self.peek() == "&":
            self.i += 1
            v = v & self.atom()
        return v

    def atom(self):
        if self.i >= len(self.t):
            raise self.fail("unexpected end")
        kind, tok, _ = self.t[self.i]
        self.i += 1
        if tok == "!":
            return ~self.atom()
        if tok == "(":
            v = self.expr()
            if self.peek() != ")":
                raise self.fail("missing ')'")
            self.i += 1
            return v
        if kind == "id" and tok in ("t", "f"):
            return np.full(2**self.k, tok == "t")
        if kind == "int":
            j = int(tok)
            if not 0 <= j < self.k:
                raise self.fail(f"AP number {j} outside 0..{self.k - 1}")
            return self.bits[:, j].copy()
        if kind == "id" and tok.startswith("@"):
            raise HOAError(f"{self.where}: aliases (@{tok[1:]}) are not supported; supported: {SUBSET}")
        raise self.fail(f"unexpected {tok!r}")


def parse_hoa(text: str, where: str = "HOA") -> Automaton:
    """Parse HOA text into a ``'dba'`` :class:`Automaton` (strict subset, :data:`SUBSET`)."""
    toks = _tokens(text, where)
    if not toks or toks[0][1] != "HOA:":
        raise HOAError(f"{where}: does not start with 'HOA: v1' — not an HOA automaton file")
    header: dict[str, list] = {}
    i = 0
    while i < len(toks) and toks[i][1] != "--BODY--":
        kind, tok, line = toks[i]
        if kind != "hdr":
            raise HOAError(f"{where}: line {line}: expected a header item 'Name:', got {tok!r}")
        i += 1
        vals = []
        while i < len(toks) and toks[i][0] != "hdr" and toks[i][1] != "--BODY--":
            vals.append(toks[i])
            i += 1
        if tok in ("Start:", "AP:", "Acceptance:", "States:") and tok in header:
            if tok == "Start:":
                raise HOAError(f"{where}: several Start: lines (several initial states); supported: {SUBSET}")
            raise HOAError(f"{where}: line {line}: {tok} given twice")
        header.setdefault(tok, []).extend(vals)
    if i >= len(toks):
        raise HOAError(f"{where}: no --BODY-- — the file is truncated or not HOA")
    if [v[1] for v in header["HOA:"]] != ["v1"]:
        raise HOAError(f"{where}: unsupported HOA version {[v[1] for v in header['HOA:']]} (expected v1)")
    if "Alias:" in header:
        raise HOAError(f"{where}: Alias: is not supported; supported: {SUBSET}")
    ap = header.get("AP:", [("int", "0", 0)])
    try:
        k = int(ap[0][1])
    except ValueError:
        raise HOAError(f"{where}: AP: must start with the number of propositions") from None
    names = [v[1][1:-1] for v in ap[1:]]
    if len(names) != k or any(v[0] != "str" for v in ap[1:]):
        raise HOAError(f"{where}: AP: announces {k} propositions but lists {len(names)} quoted names")
    if len(set(names)) != k:
        raise HOAError(f"{where}: AP: lists a proposition twice: {names}")
    if k > MAX_ATOMS:
        raise HOAError(f"{where}: {k} atomic propositions; at most {MAX_ATOMS} are supported")
    start = header.get("Start:")
    if not start:
        raise HOAError(f"{where}: no Start: line (no initial state); supported: {SUBSET}")
    if len(start) != 1 or start[0][0] != "int":
        raise HOAError(f"{where}: Start: {' '.join(v[1] for v in start)} is not one state (conjunctions of "
                       f"initial states are alternation); supported: {SUBSET}")
    acc = [v[1] for v in header.get("Acceptance:", [])]
    if not acc:
        raise HOAError(f"{where}: no Acceptance: line")
    K = int(acc[0]) if acc[0].lstrip("-").isdigit() else -1
    cond = "".join(acc[1:])
    if K == 0 and cond == "t":
        sets = []
    elif K >= 1 and cond == "&".join(f"Inf({j})" for j in range(K)):
        sets = list(range(K))
    else:
        raise HOAError(f"{where}: acceptance {acc[0]} {''.join(acc[1:])} is not supported; supported: {SUBSET} "
                       "(a parity or Rabin automaton can be converted with Spot: autfilt --gba --deterministic)")
    # ---- body
    i += 1
    body = toks[i:]
    if not body or body[-1][1] != "--END--":
        raise HOAError(f"{where}: the body does not end with --END-- (truncated or aborted file)")
    body = body[:-1]
    n_decl = int(header["States:"][0][1]) if "States:" in header else None
    edges: dict[int, list] = {}
    state_acc: dict[int, set] = {}
    j = 0
    cur = None
    while j < len(body):
        kind, tok, line = body[j]
        if tok == "State:":
            j += 1
            if j < len(body) and body[j][1] == "[":
                raise HOAError(f"{where}: line {line}: state labels are not supported; supported: {SUBSET}")
            if j >= len(body) or body[j][0] != "int":
                raise HOAError(f"{where}: line {line}: State: must be followed by a state number")
            cur = int(body[j][1])
            if cur in edges:
                raise HOAError(f"{where}: line {line}: state {cur} is defined twice")
            edges[cur] = []
            state_acc[cur] = set()
            j += 1
            if j < len(body) and body[j][0] == "str":
                j += 1
            if j < len(body) and body[j][1] == "{":
                j += 1
                while j < len(body) and body[j][1] != "}":
                    if body[j][0] != "int" or int(body[j][1]) not in sets:
                        raise HOAError(f"{where}: line {body[j][2]}: acceptance set {body[j][1]!r} of state {cur} "
                                       f"is not one of Acceptance's sets {sets}")
                    state_acc[cur].add(int(body[j][1]))
                    j += 1
                j += 1
            continue
        if cur is None:
            raise HOAError(f"{where}: line {line}: an edge before any State:")
        if tok != "[":
            raise HOAError(f"{where}: line {line}: edge without an explicit label [..] (implicit labels are not "
                           f"supported); supported: {SUBSET}")
        lab = _Label(body, j + 1, k, where)
        letters = lab.expr()
        j = lab.i
        if lab.peek() != "]":
            raise lab.fail("missing ']'")
        j += 1
        if j >= len(body) or body[j][0] != "int":
            raise HOAError(f"{where}: line {line}: an edge needs a target state number")
        dst = int(body[j][1])
        j += 1
        if j < len(body) and body[j][1] == "&":
            raise HOAError(f"{where}: line {line}: an edge to a conjunction of states (alternation) is not "
                           f"supported; supported: {SUBSET}")
        if j < len(body) and body[j][1] == "{":
            raise HOAError(f"{where}: line {line}: transition-based acceptance is not supported (use state-based: "
                           f"Spot's autfilt -S); supported: {SUBSET}")
        edges[cur].append((letters, dst, line))
    ids = sorted(edges)
    Q = len(ids)
    if n_decl is not None and Q != n_decl:
        raise HOAError(f"{where}: States: {n_decl} but the body defines {Q} states")
    if ids != list(range(Q)):
        raise HOAError(f"{where}: states must be numbered 0..{Q - 1}, got {ids}")
    q0 = int(start[0][1])
    if not 0 <= q0 < Q:
        raise HOAError(f"{where}: Start: {q0} is not a state")
    sink = Q
    table = np.full((Q + 1, 2**k), sink, np.int32)   # + rejecting sink for undefined letters
    for q in ids:
        seen = np.zeros(2**k, bool)
        for letters, dst, line in edges[q]:
            if not 0 <= dst < Q:
                raise HOAError(f"{where}: line {line}: edge to state {dst}, which is not defined")
            clash = seen & letters
            if clash.any():
                bad = int(np.flatnonzero(clash)[0])
                val = {names[b]: bool((bad >> b) & 1) for b in range(k)}
                raise HOAError(f"{where}: line {line}: state {q} has two edges for the letter {val} — the automaton "
                               f"is not deterministic; supported: {SUBSET}")
            seen |= letters
            table[q, letters] = dst
    accepting = np.zeros((max(1, len(sets)), Q + 1), bool)
    if sets:
        for q in ids:
            for s in state_acc[q]:
                accepting[s, q] = True
    else:  # acceptance t: every infinite run (that avoids the sink) is accepting
        accepting[0, :Q] = True
    name = header.get("name:", [("str", '""', 0)])[0][1][1:-1]
    return Automaton("dba", tuple(names), table, q0, accepting, name=name)


def read_hoa(path, where: str | None = None) -> Automaton:
    """Read a deterministic (generalized) Büchi automaton from an HOA file (:func:`parse_hoa`)."""
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise HOAError(f"{path}: cannot read the automaton file ({type(exc).__name__}) — give a readable HOA "
                       "text file") from None
    return parse_hoa(text, where or str(path))
