r"""A strict reader of deterministic (generalized) Büchi and parity automata in HOA (the Hanoi
Omega-Automata format, e.g. written by Spot's ``ltl2tgba -D -S -B`` or ``autfilt``).

Parity (``parity=True``, :data:`PARITY_SUBSET`): ``Acceptance: k`` with the HOA format's canonical
parity formula for ``parity min|max even|odd k`` (checked against ``acc-name:`` when given;
parentheses and the order of ∧/∨ operands do not matter), state-based marks with exactly one
priority per state.  Transition-based marks are refused (Spot: ``autfilt -S``).  Priorities are
normalized to "max even" (a run is accepted iff the largest priority seen infinitely often is
even): max odd p ↦ p + 1, min even/odd p ↦ m − p with m the smallest even/odd number ≥ k − 1; the
rejecting sink gets priority 1.  ``accepting (d, Q+1)`` is then one-hot over the normalized priorities.

It lives in :mod:`designer` (not beside the games in :mod:`abstraction.automata`, which re-exports it)
so that :class:`designer.spec.DBA` can validate a user's file when the spec is built: a file that does
not parse, is nondeterministic or has an unsupported acceptance is refused before any grid is made.

The result is a plain :class:`HOATable`: ``table (Q+1, 2^k)`` int32 successors (the extra row Q is a
rejecting sink for the letters a state leaves undefined), the initial state, ``accepting (K, Q+1)``
and the sha256 of the text (the cache keys use it, so an edited file is never served a stale result).
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import UserError
from .ltl import MAX_ATOMS

__all__ = ["HOAError", "HOATable", "SUBSET", "PARITY_SUBSET", "parse_hoa_table", "read_hoa_text"]


class HOAError(UserError, ValueError):
    """An automaton file that does not parse, or lies outside the supported HOA subset."""


@dataclass(frozen=True, eq=False)
class HOATable:
    """A parsed HOA automaton: ``atoms`` (AP order = letter bits), ``table (Q+1, 2^k)``, ``initial``,
    ``accepting (K, Q+1)``, its ``name`` and the ``sha256`` of the file's text."""

    atoms: tuple
    table: np.ndarray
    initial: int
    accepting: np.ndarray
    name: str
    sha256: str
    acceptance: str = "buchi"      # 'buchi' (generalized Büchi / t) or 'parity' (one-hot max-even priorities)
    parity_name: str = ""          # e.g. 'parity min even 3', as the file's acceptance read


# ---------------------------------------------------------------------------------------------------
# HOA (Hanoi Omega-Automata format), strict subset: one initial state, explicit labels on every
# edge, state-based acceptance Inf(0)&…&Inf(K−1) (or t), deterministic.  Anything else is refused.

_TOKEN = re.compile(r'\s*(?:(/\*.*?\*/)|("(?:[^"\\]|\\.)*")|(--BODY--|--END--|--ABORT--)|([A-Za-z_][\w-]*:)'
                    r'|(-?\d+)|([A-Za-z_@][\w-]*)|([\[\]{}()!&|]))', re.S)
SUBSET = ("deterministic automata with state-based acceptance Inf(0)&…&Inf(K−1) (Büchi / generalized "
          "Büchi) or t, one initial state and an explicit label on every edge")
PARITY_SUBSET = ("deterministic parity automata: Acceptance: k with the canonical formula of parity min|max "
                 "even|odd k (acc-name), state-based marks with exactly one priority per state, one initial state "
                 "and an explicit label on every edge")
_CONVERT = ("convert it with Spot: autfilt -D -S --colored-parity='max even' (then read it as DPA), or for Büchi "
            "acceptance autfilt --gba --deterministic -S")


def _acc_tree(toks, where):
    """The acceptance formula (HOA tokens) as a tree: ('Inf'|'Fin', j), ('t',), ('f',), ('&'|'|', children)
    with nested same operators flattened and children sorted (operand order and parentheses do not matter)."""
    pos = [0]

    def peek():
        return toks[pos[0]][1] if pos[0] < len(toks) else None

    def fail(what):
        raise HOAError(f"{where}: Acceptance: {what} — expected Inf(j), Fin(j), t, f, &, |, ( )")

    def expr():
        kids = [conj()]
        while peek() == "|":
            pos[0] += 1
            kids.append(conj())
        return _flat("|", kids)

    def conj():
        kids = [atom()]
        while peek() == "&":
            pos[0] += 1
            kids.append(atom())
        return _flat("&", kids)

    def atom():
        tok = peek()
        if tok is None:
            fail("unexpected end")
        pos[0] += 1
        if tok == "(":
            v = expr()
            if peek() != ")":
                fail("missing ')'")
            pos[0] += 1
            return v
        if tok in ("t", "f"):
            return (tok,)
        if tok in ("Inf", "Fin"):
            neg = False
            if peek() != "(":
                fail(f"{tok} without '('")
            pos[0] += 1
            if peek() == "!":
                neg = True
                pos[0] += 1
            if pos[0] >= len(toks) or toks[pos[0]][0] != "int":
                fail(f"{tok}( needs a set number")
            j = int(toks[pos[0]][1])
            pos[0] += 1
            if peek() != ")":
                fail("missing ')'")
            pos[0] += 1
            return (tok + ("!" if neg else ""), j)
        fail(f"unexpected {tok!r}")

    v = expr()
    if pos[0] != len(toks):
        fail(f"unexpected {toks[pos[0]][1]!r}")
    return v


def _flat(op, kids):
    out = []
    for c in kids:
        out.extend(c[1] if c[0] == op else [c])
    return out[0] if len(out) == 1 else (op, tuple(sorted(out, key=repr)))


def _parity_tree(is_min: bool, even: bool, k: int):
    """The HOA format's canonical formula of ``parity min|max even|odd k`` as an :func:`_acc_tree` tree."""
    order = list(range(k)) if is_min else list(range(k - 1, -1, -1))
    tree = None
    for j in reversed(order):
        good = (j % 2 == 0) == even
        leaf = ("Inf", j) if good else ("Fin", j)
        tree = leaf if tree is None else _flat("|" if good else "&", [leaf, tree])
    return tree


def _parity_kind(tree, k):
    """Every ``(is_min, even)`` whose canonical formula with k sets is ``tree``."""
    return [(mn, ev) for mn in (True, False) for ev in (True, False) if k >= 1 and _parity_tree(mn, ev, k) == tree]


def _normalize(is_min: bool, even: bool, k: int, c: int) -> int:
    """Priority c of ``parity min|max even|odd k`` in the max-even convention (see the module docstring)."""
    if not is_min:
        return c if even else c + 1
    m = k - 1
    if (m % 2 == 0) != even:
        m += 1
    return m - c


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


def parse_hoa_table(text: str, where: str = "HOA", *, parity: bool = False) -> HOATable:
    """Parse HOA text into its :class:`HOATable` (strict subset, :data:`SUBSET`; ``parity=True``: a
    deterministic parity automaton, :data:`PARITY_SUBSET`)."""
    subset = PARITY_SUBSET if parity else SUBSET   # the errors name the subset asked for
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
                raise HOAError(f"{where}: several Start: lines (several initial states); supported: {subset}")
            raise HOAError(f"{where}: line {line}: {tok} given twice")
        header.setdefault(tok, []).extend(vals)
    if i >= len(toks):
        raise HOAError(f"{where}: no --BODY-- — the file is truncated or not HOA")
    if [v[1] for v in header["HOA:"]] != ["v1"]:
        raise HOAError(f"{where}: unsupported HOA version {[v[1] for v in header['HOA:']]} (expected v1)")
    if "Alias:" in header:
        raise HOAError(f"{where}: Alias: is not supported; supported: {subset}")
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
        raise HOAError(f"{where}: no Start: line (no initial state); supported: {subset}")
    if len(start) != 1 or start[0][0] != "int":
        raise HOAError(f"{where}: Start: {' '.join(v[1] for v in start)} is not one state (conjunctions of "
                       f"initial states are alternation); supported: {subset}")
    acc_toks = header.get("Acceptance:", [])
    acc = [v[1] for v in acc_toks]
    if not acc:
        raise HOAError(f"{where}: no Acceptance: line")
    K = int(acc[0]) if acc[0].lstrip("-").isdigit() else -1
    cond = "".join(acc[1:])
    acc_name = " ".join(v[1] for v in header.get("acc-name:", []))
    pkind: tuple | None = None
    if parity:
        tree = _acc_tree(acc_toks[1:], where) if K >= 1 else None
        kinds = _parity_kind(tree, K) if tree is not None else []
        named = acc_name.split()
        if named and named[0] != "parity":   # Rabin 1 (Fin(0)&Inf(1)) is min odd 2's formula: the file says otherwise
            raise HOAError(f"{where}: acc-name: {acc_name} is not a parity condition; supported: {subset} — {_CONVERT}")
        if named[:1] == ["parity"]:
            if len(named) != 4 or named[1] not in ("min", "max") or named[2] not in ("even", "odd") \
                    or not named[3].isdigit():
                raise HOAError(f"{where}: acc-name: {acc_name} is not 'parity min|max even|odd k'")
            want = (named[1] == "min", named[2] == "even")
            if int(named[3]) != K or want not in kinds:
                raise HOAError(f"{where}: acc-name: {acc_name} but Acceptance: {acc[0]} {cond} is not its canonical "
                               f"formula (Acceptance: {named[3]} {_show(_parity_tree(*want, int(named[3])))})")
            kinds = [want]
        if not kinds:
            what = f" ({acc_name})" if acc_name else ""
            raise HOAError(f"{where}: acceptance {acc[0]} {cond}{what} is not a parity condition; supported: {subset} "
                           f"— {_CONVERT}")
        pkind = kinds[0]
        sets = list(range(K))
    elif K == 0 and cond == "t":
        sets = []
    elif K >= 1 and cond == "&".join(f"Inf({j})" for j in range(K)):
        sets = list(range(K))
    else:
        hint = (" — a parity automaton: read it as designer.spec.DPA" if acc_name.startswith("parity")
                else f" — {_CONVERT}")
        raise HOAError(f"{where}: acceptance {acc[0]} {''.join(acc[1:])} is not supported; supported: {subset}"
                       + hint)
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
                raise HOAError(f"{where}: line {line}: state labels are not supported; supported: {subset}")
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
        if kind == "hdr":   # a keyword in the body that is not State: (e.g. a misspelt 'Stat:')
            raise HOAError(f"{where}: line {line}: unknown keyword {tok!r} in the body — expected 'State:' or an "
                           "edge [label] target")
        if cur is None:
            raise HOAError(f"{where}: line {line}: an edge before any State:")
        if tok != "[":
            raise HOAError(f"{where}: line {line}: edge without an explicit label [..] (implicit labels are not "
                           f"supported); supported: {subset}")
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
                           f"supported; supported: {subset}")
        if j < len(body) and body[j][1] == "{":
            raise HOAError(f"{where}: line {line}: transition-based acceptance is not supported (use state-based: "
                           f"Spot's autfilt -S); supported: {subset}")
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
                               f"is not deterministic; supported: {subset}")
            seen |= letters
            table[q, letters] = dst
    if pkind is not None:
        bad = [(q, sorted(state_acc[q])) for q in ids if len(state_acc[q]) != 1]
        if bad:
            q, got = bad[0]
            how = "no priority" if not got else f"priorities {got}"
            raise HOAError(f"{where}: state {q} has {how} — a parity automaton needs exactly one acceptance mark "
                           f"{{p}}, 0 ≤ p < {K}, on every state (Spot: autfilt -S --colored-parity)")
        pr = np.array([_normalize(*pkind, K, next(iter(state_acc[q]))) for q in ids] + [1], np.int64)
        accepting = np.zeros((int(pr.max()) + 1, Q + 1), bool)
        accepting[pr, np.arange(Q + 1)] = True
        name = header.get("name:", [("str", '""', 0)])[0][1][1:-1]
        pname = f"parity {'min' if pkind[0] else 'max'} {'even' if pkind[1] else 'odd'} {K}"
        return HOATable(tuple(names), table, q0, accepting, name, hashlib.sha256(text.encode()).hexdigest(),
                        "parity", pname)
    accepting = np.zeros((max(1, len(sets)), Q + 1), bool)
    if sets:
        for q in ids:
            for s in state_acc[q]:
                accepting[s, q] = True
    else:  # acceptance t: every infinite run (that avoids the sink) is accepting
        accepting[0, :Q] = True
    name = header.get("name:", [("str", '""', 0)])[0][1][1:-1]
    return HOATable(tuple(names), table, q0, accepting, name, hashlib.sha256(text.encode()).hexdigest())


def _show(tree) -> str:
    """An :func:`_acc_tree` tree in HOA syntax."""
    if tree[0] in ("&", "|"):
        return f" {tree[0]} ".join(f"({_show(c)})" if c[0] in ("&", "|") else _show(c) for c in tree[1])
    return tree[0] if len(tree) == 1 else f"{tree[0]}({tree[1]})"


def read_hoa_text(path, where: str | None = None, *, parity: bool = False) -> tuple[str, HOATable]:
    """Read an HOA file: its text and its :class:`HOATable` (:func:`parse_hoa_table`)."""
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise HOAError(f"{path}: cannot read the automaton file ({type(exc).__name__}) — give a readable HOA "
                       "text file") from None
    return text, parse_hoa_table(text, where or str(path), parity=parity)
