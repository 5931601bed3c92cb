r"""Co-safe LTL over named regions: parsing, the supported fragment, and the DFA (through ``flloat``).

A formula is parsed by `flloat <https://pypi.org/project/flloat/>`_'s LTLf parser (syntax: atoms
``[a-z][a-z0-9_]*``, ``true``, ``false``, ``!``, ``&``, ``|``, ``->``, ``<->``, ``X``, ``F``, ``G``,
``U``, ``R``, parentheses), pushed into negation normal form with the *infinite-trace* dualities
(¬X φ ≡ X ¬φ, ¬F φ ≡ G ¬φ, ¬G φ ≡ F ¬φ, ¬(φ U ψ) ≡ ¬φ R ¬ψ), and accepted only if that NNF lies in the
**syntactically co-safe fragment**

    φ ::= a | ¬a | true | false | φ ∧ φ | φ ∨ φ | X φ | F φ | φ U φ        (no G, R, WX, last, end).

*Why accepting a finite good prefix is sound on infinite traces.*  For φ in this fragment, read with
LTLf semantics (strong next: ``X φ`` needs a next position), every finite trace w with w ⊨_f φ has
every infinite extension w·σ ⊨ φ, by induction on φ: atoms and negated atoms look at one position of
w; ∧, ∨ combine; X φ and φ U ψ only quantify over positions that exist in w.  Conversely every
infinite trace satisfying φ has a finite prefix satisfying φ (same induction: the witnesses lie at
finite positions).  So flloat's LTLf DFA accepts exactly the good prefixes, and reaching one of its
accepting states settles the formula for good; :func:`formula_dfa` makes those states absorbing.

Errors at construction (all :class:`designer.spec.SpecError`): a formula that does not parse, an
atom that names no region, an NNF outside the fragment (the message names the fragment and the
offending operator), and an unsatisfiable formula (no accepting state reachable in the DFA).
The translation is cached per formula (flloat's construction costs up to seconds for nested F's).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

__all__ = ["FRAGMENT", "CoSafeFormula", "parse_cosafe", "formula_dfa", "MAX_ATOMS"]

FRAGMENT = ("the syntactically co-safe LTL fragment: after pushing negations to the atoms, only "
            "atoms, !atom, true, false, &, |, X, F and U (no G, R, WX, last, end)")
MAX_ATOMS = 12  # the DFA's alphabet is every valuation of the atoms: 2^k letters


def _spec_error(msg: str):
    from .spec import SpecError  # local: spec.py imports this module lazily too

    return SpecError(msg)


@dataclass(frozen=True)
class CoSafeFormula:
    """A parsed co-safe formula: its text, its NNF (flloat formula) and its atoms (sorted)."""

    text: str
    nnf: object
    atoms: tuple[str, ...]


def _nnf(f, neg: bool, where: str):
    """NNF with infinite-trace dualities; raises on operators outside the co-safe fragment."""
    import flloat.ltlf as L

    def bad(op: str):
        return _spec_error(f"{where}: its negation normal form uses {op}, which is outside "
                           f"{FRAGMENT} — rewrite it, or give a deterministic Büchi automaton (HOA) instead")

    if isinstance(f, L.LTLfTrue):  # (flloat's true/false subclass its atoms: test them first)
        return L.LTLfFalse() if neg else f
    if isinstance(f, L.LTLfFalse):
        return L.LTLfTrue() if neg else f
    if isinstance(f, L.LTLfAtomic):
        return L.LTLfNot(f) if neg else f
    if isinstance(f, L.LTLfNot):
        return _nnf(f.f, not neg, where)
    if isinstance(f, (L.LTLfAnd, L.LTLfOr)):
        parts = [_nnf(g, neg, where) for g in f.formulas]
        return (L.LTLfOr if isinstance(f, L.LTLfAnd) == neg else L.LTLfAnd)(parts)
    if isinstance(f, L.LTLfImplies):  # a -> b -> c is a -> (b -> c)
        *init, last = f.formulas
        g = last
        for h in reversed(init):
            g = L.LTLfOr([L.LTLfNot(h), g])
        return _nnf(g, neg, where)
    if isinstance(f, L.LTLfEquivalence):
        a, *rest = f.formulas
        if len(rest) != 1:
            raise bad("a chained <->")
        b = rest[0]
        g = L.LTLfOr([L.LTLfAnd([a, b]), L.LTLfAnd([L.LTLfNot(a), L.LTLfNot(b)])])
        return _nnf(g, neg, where)
    if isinstance(f, L.LTLfNext):
        return L.LTLfNext(_nnf(f.f, neg, where))  # ¬X φ ≡ X ¬φ on infinite traces
    if isinstance(f, L.LTLfEventually):
        if neg:
            raise bad("G (from !F)")
        return L.LTLfEventually(_nnf(f.f, False, where))
    if isinstance(f, L.LTLfAlways):
        if not neg:
            raise bad("G")  # !G φ ≡ F !φ is co-safe
        return L.LTLfEventually(_nnf(f.f, True, where))
    if isinstance(f, L.LTLfUntil):
        if neg:
            raise bad("R (from !U)")
        parts = [_nnf(g, False, where) for g in f.formulas]
        return L.LTLfUntil(parts)
    if isinstance(f, L.LTLfRelease):
        if not neg:
            raise bad("R")  # !(φ R ψ) ≡ !φ U !ψ is co-safe
        return L.LTLfUntil([_nnf(g, True, where) for g in f.formulas])
    raise bad(type(f).__name__.replace("LTLf", "").lower() or "an unknown operator")


def _atoms(f, out: set) -> set:
    import flloat.ltlf as L

    if isinstance(f, L.LTLfAtomic) and not isinstance(f, (L.LTLfTrue, L.LTLfFalse)):
        out.add(str(f.s))
    for g in getattr(f, "formulas", None) or ():
        _atoms(g, out)
    if hasattr(f, "f"):
        _atoms(f.f, out)
    return out


@lru_cache(maxsize=8)
def _parser():
    from flloat.parser.ltlf import LTLfParser

    return LTLfParser()


def parse_cosafe(formula: str, regions=None, *, where: str = "LTL") -> CoSafeFormula:
    """Parse ``formula``, check every atom names a region (if ``regions`` is given) and the fragment."""
    if not isinstance(formula, str) or not formula.strip():
        raise _spec_error(f"{where}: formula must be a non-empty string such as 'F (a & F b)', got {formula!r}")
    try:
        tree = _parser()(formula)
    except Exception as exc:  # lark raises several classes; all mean "does not parse"
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise _spec_error(f"{where}: formula {formula!r} does not parse ({first}) — atoms are lower-case names "
                          "[a-z][a-z0-9_]*, operators ! & | -> <-> X F G U R and parentheses") from None
    atoms = tuple(sorted(_atoms(tree, set())))
    if regions is not None:
        unknown = [a for a in atoms if a not in regions]
        if unknown:
            raise _spec_error(f"{where}: formula {formula!r} names region(s) {unknown} that are not in regions "
                              f"{sorted(regions)} — add them to regions= or fix the name")
    if len(atoms) > MAX_ATOMS:
        raise _spec_error(f"{where}: formula {formula!r} has {len(atoms)} atoms; at most {MAX_ATOMS} are supported "
                          "(the alphabet has 2^atoms letters)")
    nnf = _nnf(tree, False, f"{where} {formula!r}")
    return CoSafeFormula(formula, nnf, atoms)


@lru_cache(maxsize=64)
def _dfa_cached(nnf_text: str, atoms: tuple[str, ...]):
    from flloat.parser.ltlf import LTLfParser

    dfa = LTLfParser()(nnf_text).to_automaton()
    states = sorted(dfa.states)
    index = {s: i for i, s in enumerate(states)}
    Q, k = len(states) + 1, len(atoms)   # + a rejecting sink for letters the DFA leaves undefined
    sink = Q - 1
    table = np.full((Q, 2**k), sink, np.int32)
    for s in states:
        for letter in range(2**k):
            val = {a: bool((letter >> j) & 1) for j, a in enumerate(atoms)}
            t = dfa.get_successor(s, val)
            if t is not None:
                table[index[s], letter] = index[t]
    accepting = np.zeros(Q, bool)
    accepting[[index[s] for s in dfa.accepting_states]] = True
    table[accepting] = np.arange(Q, dtype=np.int32)[accepting][:, None]  # a good prefix settles φ for good
    table, initial, accepting = _canonical(table, int(index[dfa.initial_state]), accepting)
    table.setflags(write=False)
    accepting.setflags(write=False)
    return table, initial, accepting


def _canonical(table: np.ndarray, initial: int, accepting: np.ndarray) -> tuple[np.ndarray, int, np.ndarray]:
    """The minimal DFA of the same language, states numbered in breadth-first order from the initial
    state (letters ascending).  Why: flloat builds its automaton from sets of subformulas, so its state
    numbering (and even the automaton, through the operand order of the NNF's printed form) changed with
    Python's string-hash seed — and with it every key hashed from the table: ``verify --rebuild``
    refused controllers of an unchanged model in 4 of 6 seeds.  The minimal DFA of a language is unique
    up to renaming, and the BFS order fixes the renaming.  Moore's partition refinement on a table of a
    few states: automaton-sized work."""
    Q = table.shape[0]
    reach = np.zeros(Q, bool)
    reach[initial] = True
    frontier = [initial]
    while frontier:
        nxt = np.unique(table[frontier])
        new = nxt[~reach[nxt]]
        reach[new] = True
        frontier = new.tolist()
    states = np.flatnonzero(reach)
    cls = np.full(Q, -1, np.int64)
    cls[states] = accepting[states].astype(np.int64)
    while True:   # refine by (own class, the classes of the successors) until stable
        sig = np.column_stack([cls[states], cls[table[states]]])
        _, new_cls = np.unique(sig, axis=0, return_inverse=True)
        new_cls = new_cls.ravel()
        if new_cls.max() == cls[states].max() and len(np.unique(cls[states])) == new_cls.max() + 1:
            break
        cls[states] = new_cls
    # breadth-first renumbering of the classes from the initial state's
    order = {int(cls[initial]): 0}
    queue = [int(cls[initial])]
    rep = {int(cls[q]): int(q) for q in states[::-1]}   # a representative per class
    for c in queue:
        for t in table[rep[c]]:
            ct = int(cls[t])
            if ct not in order:
                order[ct] = len(order)
                queue.append(ct)
    out = np.empty((len(order), table.shape[1]), np.int32)
    acc = np.zeros(len(order), bool)
    for c, i in order.items():
        out[i] = [order[int(cls[t])] for t in table[rep[c]]]
        acc[i] = bool(accepting[rep[c]])
    return out, 0, acc


def formula_dfa(f: CoSafeFormula) -> tuple[np.ndarray, int, np.ndarray]:
    """The minimal DFA of a co-safe formula (:func:`_canonical`): ``table (Q, 2^k)`` int32 (letter bit j =
    atom ``f.atoms[j]`` holds), ``initial`` state (0), ``accepting (Q,)`` bool (absorbing); letters the
    formula's automaton left undefined lead to a rejecting sink."""
    return _dfa_cached(str(f.nnf), f.atoms)


def reachable_accepting(table: np.ndarray, initial: int, accepting: np.ndarray) -> bool:
    """Whether some word leads from ``initial`` to an accepting state (graph search on the table)."""
    seen = np.zeros(table.shape[0], bool)
    seen[initial] = True
    stack = [initial]
    while stack:  # automaton-sized (a handful of states), not grid-sized
        q = stack.pop()
        if accepting[q]:
            return True
        for t in np.unique(table[q]):
            if not seen[t]:
                seen[t] = True
                stack.append(int(t))
    return False


def positive_atoms(f: CoSafeFormula) -> set[str]:
    """Atoms that occur un-negated in the NNF (the regions a run may have to enter)."""
    import flloat.ltlf as L

    out: set[str] = set()

    def walk(g, under_not: bool):
        if isinstance(g, L.LTLfNot):
            return walk(g.f, True)
        if isinstance(g, L.LTLfAtomic) and not isinstance(g, (L.LTLfTrue, L.LTLfFalse)):
            if not under_not:
                out.add(str(g.s))
            return
        for h in getattr(g, "formulas", None) or ():
            walk(h, under_not)
        if hasattr(g, "f"):
            walk(g.f, under_not)

    walk(f.nnf, False)
    return out
