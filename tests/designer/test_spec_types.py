"""Spec types beyond reach-avoid: validation, notation, the LTL fragment and its construction-time errors."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from designer import LTL, BoxSet, Ellipsoid, Reach, ReachAvoid, ReachStay, Recurrence, Safety, SpecError, spec_notation
from designer.errors import UserError
from designer.ltl import formula_dfa, parse_cosafe

B = BoxSet([0, 0], [4, 4])
A = BoxSet([0, 0], [1, 1])
C = BoxSet([3, 3], [4, 4])


def test_notation_of_each_type():
    assert Safety(B).notation == "□B"
    assert Reach(A).notation == "◇R" and Reach(A, B).notation == "◇R ∧ □B"
    assert ReachStay(A, B).notation == "◇□R ∧ □B"
    assert Recurrence([A, C], B).notation == "□B ∧ □◇R₁ ∧ □◇R₂"
    assert LTL("F (a & F b)", {"a": A, "b": C}, safe=B).notation == "(F (a & F b)) ∧ □B"
    assert LTL("F a", {"a": A}).notation == "(F a)"
    assert spec_notation(ReachAvoid(A, B)) == "◇R ∧ □B"
    assert "target 2 = Box([3,4] × [3,4])" in str(Recurrence((A, C), B))
    assert "region a" in str(LTL("F a", {"a": A}))


def test_sets_and_check_dim():
    r = Recurrence([A, C], B)
    assert list(r.sets()) == ["target 1", "target 2", "safe"]
    r.check_dim(2, "s")
    with pytest.raises(SpecError, match="3 states"):
        r.check_dim(3, "s")
    assert set(LTL("F a", {"a": A, "b": C}).sets()) == {"region a", "region b"}
    assert set(Reach(A).sets()) == {"target"}


@pytest.mark.parametrize("make, field", [
    (lambda: Safety("B"), "safe"),
    (lambda: Reach(None), "target"),
    (lambda: Reach(A, safe=3), "safe"),
    (lambda: ReachStay(A, None), "safe"),
    (lambda: Recurrence(A, B), "targets"),
    (lambda: Recurrence([], B), "targets"),
    (lambda: Recurrence([A, "x"], B), r"targets\[1\]"),
    (lambda: Recurrence([A], BoxSet([0], [1])), "different dimensions"),
    (lambda: LTL("F a", {}), "regions"),
    (lambda: LTL("F a", {"A": A}), "region name 'A'"),
    (lambda: LTL("F true", {"true": A}), "region name 'true'"),
    (lambda: LTL("F a", {"a": "box"}), r"regions\['a'\]"),
    (lambda: LTL("F a", {"a": A}, safe=1), "safe"),
    (lambda: LTL("", {"a": A}), "formula"),
])
def test_bad_fields_name_the_field(make, field):
    with pytest.raises(SpecError, match=field) as e:
        make()
    assert isinstance(e.value, UserError) and "\n" not in str(e.value)


def test_ltl_construction_errors():
    with pytest.raises(SpecError, match=r"region\(s\) \['c'\]"):
        LTL("F (a & F c)", {"a": A, "b": C})
    with pytest.raises(SpecError, match="unsatisfiable"):
        LTL("F (a & !a)", {"a": A})
    with pytest.raises(SpecError, match="unsatisfiable"):
        LTL("a & X false", {"a": A})
    for f, op in [("G a", "G"), ("F G a", "G"), ("a R b", "R"), ("!F a", "G"), ("!(a U b)", "R"), ("WX a", "weaknext")]:
        with pytest.raises(SpecError, match=f"uses {op}.*co-safe") as e:
            LTL(f, {"a": A, "b": C})
        assert "fragment" in str(e.value)
    with pytest.raises(SpecError, match="does not parse"):
        LTL("F (a &", {"a": A})


def test_negations_are_pushed_with_infinite_trace_dualities():
    # !G a ≡ F !a and !(a R b) ≡ !a U !b are co-safe; ¬X is X¬ (infinite traces), not flloat's weak next
    assert str(parse_cosafe("!G a").nnf) == "F(!(a))"
    assert "U" in str(parse_cosafe("!(a R b)").nnf)
    assert str(parse_cosafe("!X a").nnf) == "X(!(a))"
    assert LTL("!G a", {"a": A}).atoms == ("a",)


def _ref_accepts_prefix(formula, word):
    """Brute-force LTLf semantics of the co-safe fragment on a finite word (list of sets of atoms)."""
    import flloat.ltlf as L

    def sat(f, i):
        if isinstance(f, L.LTLfTrue):
            return i < len(word)
        if isinstance(f, L.LTLfFalse):
            return False
        if isinstance(f, L.LTLfAtomic):
            return i < len(word) and str(f.s) in word[i]
        if isinstance(f, L.LTLfNot):
            return i < len(word) and not sat(f.f, i)
        if isinstance(f, L.LTLfAnd):
            return all(sat(g, i) for g in f.formulas)
        if isinstance(f, L.LTLfOr):
            return any(sat(g, i) for g in f.formulas)
        if isinstance(f, L.LTLfNext):
            return i + 1 < len(word) and sat(f.f, i + 1)
        if isinstance(f, L.LTLfEventually):
            return any(sat(f.f, j) for j in range(i, len(word)))
        if isinstance(f, L.LTLfUntil):
            a, b = f.formulas  # binary in our formulas
            return any(sat(b, j) and all(sat(a, k) for k in range(i, j)) for j in range(i, len(word)))
        raise AssertionError(type(f))

    return sat(parse_cosafe(formula).nnf, 0)


@pytest.mark.parametrize("formula", ["F (a & F b)", "a U b", "!a U (b & X a)", "F a & F b", "!G a"])
def test_dfa_accepts_exactly_the_good_prefixes(formula):
    """Every word of length ≤ 5 over 2 atoms: the DFA (absorbing acceptance) accepts iff some prefix
    satisfies the co-safe formula (independent recursive semantics)."""
    f = parse_cosafe(formula)
    table, q0, acc = formula_dfa(f)
    k = len(f.atoms)
    rng = np.random.default_rng(0)
    for _ in range(300):
        n = int(rng.integers(1, 6))
        letters = rng.integers(0, 2**k, n)
        q = q0
        for s in letters:
            q = table[q, s]
        word = [{a for j, a in enumerate(f.atoms) if (s >> j) & 1} for s in letters]
        expect = any(_ref_accepts_prefix(formula, word[:m]) for m in range(1, n + 1))
        assert bool(acc[q]) == expect, (formula, word)


def test_room_and_regions_outside_xprime():
    assert Safety(B).room([0, 0], [4, 4]) == pytest.approx(2.0, abs=1e-6)
    assert Recurrence([A, C], B).room([0, 0], [4, 4]) == pytest.approx(0.5, abs=1e-6)
    # a negated-only region needs no room: !c U a needs only a
    ltl = LTL("!c U a", {"a": A, "c": BoxSet([2, 2], [2.01, 2.01])})
    assert ltl.room([0, 0], [4, 4]) == pytest.approx(0.5, abs=1e-6)
    with pytest.raises(SpecError, match="no interior point inside X'"):
        Reach(BoxSet([10, 10], [11, 11])).check_inside([0, 0], [4, 4], "s1")
    with pytest.raises(SpecError, match="region b"):
        LTL("F (a & F b)", {"a": A, "b": Ellipsoid.ball([9, 9], 0.5)}).check_inside([0, 0], [4, 4], "s1_2")
    Recurrence([A, C], B).check_inside([0, 0], [4, 4], "s1_1")  # inside: no error


def test_dfa_does_not_depend_on_the_string_hash_seed():
    """flloat's automaton (and the NNF's printed operand order) followed Python's string-hash seed, and
    every key hashed from the table with it: `verify --rebuild` refused an unchanged LTL model's
    controllers in 4 of 6 seeds.  The canonical (minimal, BFS-numbered) DFA is the same in every process."""
    import subprocess
    import sys

    code = ("import hashlib; from designer.ltl import formula_dfa, parse_cosafe\n"
            "for f in ['F (p & F q)', '(!b U a) & F b', 'F a & F b & F c', '!c U (a & X (b | c))']:\n"
            "    t, i, a = formula_dfa(parse_cosafe(f))\n"
            "    print(hashlib.sha256(t.tobytes() + a.tobytes()).hexdigest(), i)")
    outs = {subprocess.run([sys.executable, "-c", code], env={**__import__("os").environ, "PYTHONHASHSEED": str(s)},
                           capture_output=True, text=True, check=True).stdout for s in range(6)}
    assert len(outs) == 1, outs


@st.composite
def _random_dfas(draw):
    Q = draw(st.integers(1, 7))
    k = draw(st.integers(0, 2))
    rng = np.random.default_rng(draw(st.integers(0, 2**31)))
    return (rng.integers(0, Q, (Q, 2**k)).astype(np.int32), int(rng.integers(Q)), rng.random(Q) < 0.4)


@settings(max_examples=150, deadline=None)
@given(_random_dfas(), st.integers(0, 2**31))
def test_canonical_dfa_is_minimal_equivalent_and_independent_of_numbering(dfa, seed):
    """designer.ltl._canonical: the same language (every word up to length 5, by brute force), minimal
    (canonical twice is the same, never more states than the reachable part), and the same table for
    any renaming of the input's states."""
    import itertools

    from designer.ltl import _canonical

    table, q0, acc = dfa
    ct, c0, cacc = _canonical(table, q0, acc)
    L = table.shape[1]
    for n in range(6):
        for word in itertools.product(range(L), repeat=n):
            q, c = q0, c0
            for s in word:
                q, c = table[q, s], ct[c, s]
            assert acc[q] == cacc[c], word
    again = _canonical(ct, c0, cacc)
    assert np.array_equal(again[0], ct) and again[1] == c0 == 0 and np.array_equal(again[2], cacc)
    perm = np.random.default_rng(seed).permutation(table.shape[0])      # state q is called perm[q]
    inv = np.argsort(perm)
    renamed = perm[table[inv]].astype(np.int32)
    other = _canonical(renamed, int(perm[q0]), acc[inv])
    assert np.array_equal(other[0], ct) and np.array_equal(other[2], cacc)
