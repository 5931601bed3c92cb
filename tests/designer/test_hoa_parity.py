"""The HOA reader's parity subset (designer.hoa, parity=True) and the DPA spec: canonical formulas of the
four conventions against an independent evaluation of the acceptance on every set of colours seen
infinitely often, the normalization to max even, and one-line errors for everything outside."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from designer.hoa import HOAError, _parity_tree, _show, parse_hoa_table
from designer.spec import DBA, DPA, BoxSet, SpecError


def _eval(tree, inf: set) -> bool:
    """An acceptance tree on the set of colours seen infinitely often (Inf: in it; Fin: not in it)."""
    op = tree[0]
    if op == "t":
        return True
    if op == "f":
        return False
    if op == "Inf":
        return tree[1] in inf
    if op == "Fin":
        return tree[1] not in inf
    vals = [_eval(c, inf) for c in tree[1]]
    return all(vals) if op == "&" else any(vals)


@pytest.mark.parametrize("k", range(1, 7))
@pytest.mark.parametrize("is_min,even", list(itertools.product([True, False], [True, False])))
def test_canonical_formulas_mean_parity_and_normalize_to_max_even(k, is_min, even):
    """For every nonempty set C of colours seen infinitely often: the canonical formula holds iff the
    min/max of C has the named parity, iff the max of the normalized priorities is even."""
    from designer.hoa import _normalize

    tree = _parity_tree(is_min, even, k)
    for r in range(1, k + 1):
        for C in itertools.combinations(range(k), r):
            ext = min(C) if is_min else max(C)
            want = (ext % 2 == 0) == even
            assert _eval(tree, set(C)) == want, (_show(tree), C)
            assert (max(_normalize(is_min, even, k, c) for c in C) % 2 == 0) == want
            assert all(_normalize(is_min, even, k, c) >= 0 for c in C)


TEXT = """HOA: v1
States: 2
Start: 0
AP: 1 "a"
{acc}
--BODY--
State: 0 {{{c0}}}
[0] 1
[!0] 0
State: 1 {{{c1}}}
[t] 0
--END--
"""
GOOD = "acc-name: parity max odd 2\nAcceptance: 2 Inf(1) | Fin(0)"


def test_a_parity_file_parses_with_priorities_and_a_rejecting_sink():
    t = parse_hoa_table(TEXT.format(acc=GOOD, c0=0, c1=1), parity=True)
    assert t.acceptance == "parity" and t.parity_name == "parity max odd 2"
    # max odd: c ↦ c + 1; the sink (row 2, for no undefined letter here) has priority 1
    assert np.argmax(t.accepting, axis=0).tolist() == [1, 2, 1]
    assert t.table.tolist() == [[0, 1], [0, 0], [2, 2]]


BAD = {
    "Rabin": ("acc-name: Rabin 1\nAcceptance: 2 Fin(0) & Inf(1)", 0, 1, "is not a parity condition"),
    "Streett": ("acc-name: Streett 1\nAcceptance: 2 Fin(0) | Inf(1)", 0, 1, "is not a parity condition"),
    "generalized Büchi": ("Acceptance: 2 Inf(0) & Inf(1)", 0, 1, "is not a parity condition"),
    "Rabin 2, no acc-name": ("Acceptance: 4 (Fin(0) & Inf(1)) | (Fin(2) & Inf(3))", 0, 1, "is not a parity condition"),
    "negated set": ("Acceptance: 2 Inf(!0) | Fin(1)", 0, 1, "is not a parity condition"),
    "wrong formula for the name": ("acc-name: parity min even 2\nAcceptance: 2 Inf(1) | Fin(0)", 0, 1,
                                   "is not its canonical formula"),
    "bad acc-name": ("acc-name: parity lowest even 2\nAcceptance: 2 Inf(1) | Fin(0)", 0, 1,
                     "is not 'parity min|max even|odd k'"),
    "missing priority": (GOOD, "", 1, "state 0 has no priority"),
    "two priorities": (GOOD, "0 1", 1, r"state 0 has priorities \[0, 1\]"),
    "mark outside the sets": (GOOD, 0, 2, "acceptance set '2' of state 1"),
    "bad formula": ("Acceptance: 2 Inf(0) | | Fin(1)", 0, 1, "Acceptance: unexpected"),
}


@pytest.mark.parametrize("what", sorted(BAD))
def test_outside_the_parity_subset_is_one_line(what):
    acc, c0, c1, why = BAD[what]
    with pytest.raises(HOAError, match=why) as e:
        parse_hoa_table(TEXT.format(acc=acc, c0=c0, c1=c1), "f.hoa", parity=True)
    assert "\n" not in str(e.value) and str(e.value).startswith("f.hoa: ")


def test_transition_based_and_nondeterministic_parity_are_refused():
    text = TEXT.format(acc=GOOD, c0=0, c1=1)
    with pytest.raises(HOAError, match="transition-based acceptance"):
        parse_hoa_table(text.replace("[0] 1\n", "[0] 1 {1}\n"), parity=True)
    with pytest.raises(HOAError, match="not deterministic"):
        parse_hoa_table(text.replace("[!0] 0\n", "[!0] 0\n[0] 0\n"), parity=True)


def test_dpa_spec_validates_like_dba(tmp_path):
    A = BoxSet([0.0], [1.0])
    f = tmp_path / "p.hoa"
    f.write_text(TEXT.format(acc=GOOD, c0=0, c1=1))
    d = DPA(str(f), regions={"a": A}, safe=BoxSet([-2.0], [2.0]))
    assert d.kind == "parity" and d.name == "dpa" and d.notation == "DPA(p.hoa) ∧ □B" and d.atoms == ("a",)
    with pytest.raises(SpecError, match=r"^DPA: .*name no region"):
        DPA(str(f), regions={"b": A})
    with pytest.raises(SpecError, match=r"^DBA: .*read it as designer.spec.DPA"):
        DBA(str(f), regions={"a": A})
    g = tmp_path / "m.hoa"
    g.write_text(TEXT.format(acc=GOOD, c0="", c1=1))
    with pytest.raises(SpecError, match=r"^DPA: .*state 0 has no priority"):
        DPA(str(g), regions={"a": A})
    # a Büchi file is not a parity file (its acc-name says so; without it, its unmarked states have no priority)
    b = tmp_path / "b.hoa"
    b.write_text(TEXT.format(acc="acc-name: Buchi\nAcceptance: 1 Inf(0)", c0="", c1=0))
    assert DBA(str(b), regions={"a": A}).kind == "buchi"
    with pytest.raises(SpecError, match="acc-name: Buchi is not a parity condition"):
        DPA(str(b), regions={"a": A})
    b.write_text(TEXT.format(acc="Acceptance: 1 Inf(0)", c0="", c1=0))
    with pytest.raises(SpecError, match="state 0 has no priority"):
        DPA(str(b), regions={"a": A})


def test_cli_exit_2_on_a_bad_parity_file(tmp_path):
    from tests.models import run_cli

    f = tmp_path / "bad.hoa"
    f.write_text(TEXT.format(acc="acc-name: Rabin 1\nAcceptance: 2 Fin(0) & Inf(1)", c0=0, c1=1))
    (tmp_path / "m.py").write_text(
        "from tests.models import small_pair\nfrom designer.spec import DPA, BoxSet\n\n\ndef net():\n"
        "    n = small_pair()\n"
        f"    d = DPA({str(f)!r}, regions={{'a': BoxSet([0.0, 0.0], [1.0, 1.0])}})\n"
        "    return type(n)(n.systems, n.couplings, {'a': d, 'b': n.specs['b']})\n")
    rc, out, err = run_cli(["run", f"{tmp_path / 'm.py'}:net", "--out", str(tmp_path / "out")])
    assert rc == 2, out + err
    assert "is not a parity condition" in out + err


def test_a_misspelt_body_keyword_is_named():
    """'Stat:' for 'State:' (a new user's typo): the error names the keyword, not a missing edge label."""
    from pathlib import Path

    from designer.hoa import HOAError, parse_hoa_table

    text = (Path(__file__).parents[1] / "abstraction" / "data" / "gf_a_or_fg_b.hoa").read_text()
    with pytest.raises(HOAError, match=r"unknown keyword 'Stat:' in the body — expected 'State:'"):
        parse_hoa_table(text.replace("State: 1", "Stat: 1", 1), "typo.hoa", parity=True)
