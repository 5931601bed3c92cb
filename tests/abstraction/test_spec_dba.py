"""A user's deterministic Büchi automaton (HOA) as a spec (issue 9): ``DBA(path, regions, safe)``.

* construction refuses bad files (parse, nondeterminism, acceptance outside the subset) and atoms that
  are not exactly the region names, each with one clear :class:`SpecError`;
* the cache fingerprint follows the file's *content*, not its path;
* independent check: the product game with the hand-written DBA of □◇p ∧ □◇q has the same domain as
  :class:`Recurrence` over the same two regions (the same language, a different solver path);
* the monitor catches a trace whose automaton stops accepting (mutation);
* ``dbsynth run`` on small_pair with a: DBA ∧ □B, b: □B — every spec holds, visit counts in report.json.
"""

from __future__ import annotations

import functools
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from designer.spec import DBA, BoxSet, Recurrence, SpecError

HOA = Path(__file__).parent / "data" / "gf_p_gf_q.hoa"   # □◇p ∧ □◇q, 3 states, written by hand
P, Q = BoxSet([-1.6, -1.6], [-0.8, -0.8]), BoxSet([0.8, 0.8], [1.6, 1.6])


def _dba(path=HOA, **kw):
    return DBA(str(path), regions=kw.pop("regions", {"p": P, "q": Q}), safe=kw.pop("safe", None))


def test_dba_reads_the_file_and_prints_its_notation():
    d = DBA(HOA, regions={"p": P, "q": Q}, safe=BoxSet([-2, -2], [2, 2]))
    assert d.atoms == ("p", "q") and d.kind == "buchi"
    assert d.notation == "DBA(gf_p_gf_q.hoa) ∧ □B" and _dba().notation == "DBA(gf_p_gf_q.hoa)"
    # the table of the file: state 2 (accepting) after p then q; undefined letters: none (complete)
    t = d.table
    assert t.table.shape == (4, 4) and t.accepting[0].tolist() == [False, False, True, False]
    assert t.table[0].tolist() == [0, 1, 0, 2]   # letters 00, p, q, pq from state 0


BAD = {
    "garbage": (HOA.read_text().replace("[0&1] 2", "[0&1 2", 1), "missing '\\]'"),
    "bad-token": ("HOA: v1\nStates: 1 %%\n", "does not parse as HOA at line 2"),
    "not-hoa": ("hello\n", "does not start with 'HOA: v1'"),
    "nondeterministic": (HOA.read_text().replace("[!0] 0\nState: 1", "[!0] 0\n[!1] 1\nState: 1"),
                         "not deterministic"),
    "parity": (HOA.read_text().replace("acc-name: Buchi\nAcceptance: 1 Inf(0)",
                                       "acc-name: parity min even 2\nAcceptance: 2 Inf(0) | Fin(1)"),
               "is not supported; supported: deterministic"),
}


@pytest.mark.parametrize("what", sorted(BAD))
def test_bad_files_are_one_line_spec_errors(tmp_path, what):
    text, why = BAD[what]
    f = tmp_path / f"{what}.hoa"
    f.write_text(text)
    with pytest.raises(SpecError, match=why) as e:
        _dba(f)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith("DBA: ") and str(f) in msg


def test_atoms_must_be_exactly_the_regions(tmp_path):
    with pytest.raises(SpecError, match=r"atomic proposition\(s\) \['q'\] name no region — the known regions are "
                                        r"\['p', 'r'\]"):
        _dba(regions={"p": P, "r": Q})
    with pytest.raises(SpecError, match=r"region\(s\) \['r'\] are not atomic propositions"):
        _dba(regions={"p": P, "q": Q, "r": Q})
    with pytest.raises(SpecError, match="cannot read the automaton file"):
        _dba(tmp_path / "missing.hoa")
    with pytest.raises(SpecError, match="regions must be a non-empty dict"):
        DBA(str(HOA), regions={})


def test_fingerprint_follows_the_file_content(tmp_path):
    """The cache key (abstraction.cache.entry_key) hashes the spec's fingerprint: the content must enter it."""
    from designer.model import _fingerprint

    f = tmp_path / "a.hoa"
    shutil.copy(HOA, f)
    before = _dba(f)
    f.write_text(HOA.read_text().replace("State: 1 \"wait q\"\n[1] 2", "State: 1 \"wait q\"\n[1] 0"))
    after = _dba(f)
    assert before.sha256 != after.sha256 and _fingerprint(before) != _fingerprint(after)
    g = tmp_path / "b.hoa"
    shutil.copy(HOA, g)
    assert _dba(g).sha256 == before.sha256


@functools.lru_cache(maxsize=1)
def _small_abstraction():
    """A stable linear 2-D system on a coarse grid (test_games' recurrence case), built once."""
    import casadi as ca

    from abstraction import AbstractionOptions, Grid, abstract
    from designer.model import Box, ControlSystem

    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u", 2)
    sysm = ControlSystem("lin", x, u, ca.SX.sym("w", 0), -0.5 * x + u, Box([-2, -2], [2, 2]), Box([-1, -1], [1, 1]))
    states = Grid.from_box([-2, -2], [2, 2], 0.1)
    inputs = Grid.from_box([-1, -1], [1, 1], 0.25)
    return sysm, states, inputs, abstract(sysm, states, inputs, tau=0.4, options=AbstractionOptions(relation="growth"))


@pytest.mark.parametrize("safe", [None, BoxSet([-1.9, -1.9], [1.9, 1.9]) & ~BoxSet([-0.5, 0.3], [0.5, 0.7])])
def test_product_domain_equals_recurrence(safe):
    """Independent check: □◇p ∧ □◇q via the user's DBA (product game) and via Recurrence (generalized
    Büchi on the plain abstraction) — the same language, so the same domain, state by state."""
    from abstraction.specs import build_problem, problem_key, solve_problem

    sysm, states, inputs, ab = _small_abstraction()
    eps = states.eta
    kw = dict(eps=eps, tau=0.4, W=None, name="lin", allowed=None)
    safe = BoxSet([-2, -2], [2, 2]) if safe is None else safe
    rec = build_problem(sysm, states, inputs, Recurrence(targets=(P, Q), safe=safe), **kw).problem
    dba = build_problem(sysm, states, inputs, _dba(safe=safe), **kw).problem
    c_rec, c_dba = solve_problem(ab, rec), solve_problem(ab, dba)
    assert c_dba.kind == "buchi" and c_dba.memory.shape == (4, 4)
    assert c_dba.winning.any() and not c_dba.winning.all()
    assert np.array_equal(c_dba.winning, c_rec.winning)
    assert problem_key(ab, dba) == c_dba.key


_corner = st.tuples(st.floats(-1.9, 1.0), st.floats(-1.9, 1.0), st.floats(0.6, 0.9), st.floats(0.6, 0.9))


@settings(max_examples=12, deadline=None)
@given(_corner, _corner)
def test_product_domain_equals_recurrence_random_regions(a, b):
    """The same, for random box regions p, q (either may be unreachable: then both domains are empty)."""
    from abstraction.specs import build_problem, solve_problem

    sysm, states, inputs, ab = _small_abstraction()
    p = BoxSet([a[0], a[1]], [a[0] + a[2], a[1] + a[3]])
    q = BoxSet([b[0], b[1]], [b[0] + b[2], b[1] + b[3]])
    safe = BoxSet([-2, -2], [2, 2])
    kw = dict(eps=states.eta, tau=0.4, W=None, name="lin", allowed=None)
    rec = build_problem(sysm, states, inputs, Recurrence(targets=(p, q), safe=safe), **kw).problem
    dba = build_problem(sysm, states, inputs, _dba(regions={"p": p, "q": q}, safe=safe), **kw).problem
    assert np.array_equal(solve_problem(ab, dba).winning, solve_problem(ab, rec).winning)


def test_dba_monitor_catches_a_stopped_patrol():
    """Mutation: a run that stops visiting q never reaches the accepting state again — a violation."""
    from abstraction.automata import read_hoa
    from abstraction.specs import SpecMonitor

    aut = read_hoa(HOA)
    p1, q1 = BoxSet([0.0], [1.0]), BoxSet([2.0], [3.0])

    class Loc:
        spec = DBA(str(HOA), regions={"p": p1, "q": q1})

        class controller:
            steps = np.array([[[0], [3], [2], [-1]]])     # max steps 3: bound H = 1·(3 + 1) = 4
            memory, accepting, initial, atoms = aut.table, aut.accepting, aut.initial, aut.atoms

    T = 40
    mon = SpecMonitor(Loc, 2, T)
    for k in range(T + 1):   # row 0 alternates p, q; row 1 stays at p after k = 10
        x0 = 0.5 if k % 4 < 2 else 2.5
        x1 = 0.5 if (k % 4 < 2 or k > 10) else 2.5
        mon.observe(k, np.array([[x0], [x1]]))
    first, viol, info = mon.finish(np.zeros(2, np.int64))
    assert viol == 1 and mon.bad.tolist() == [False, True]
    assert info["max_gap"][0] > info["bound"] == 4 and info["visits_min"][0] < info["visits_mean"][0]
    assert first.tolist() == [2, 2]           # p at 0, 1, then q at 2: the first accepting visit
    assert info["region_visits_min"] == [21, 5]


SRC = """from designer.spec import DBA
from tests.abstraction.test_spec_pipeline import _mixed


def net():
    n, spec_b = _mixed("patrol"), _mixed("ltl").specs["b"]
    a = n.specs["a"]
    p, q = a.targets
    return type(n)(n.systems, n.couplings, {{"a": DBA({path!r}, regions={{"p": p, "q": q}}, safe=a.safe),
                                            "b": n.specs["b"] if {b!r} == "safety" else spec_b}})
"""


@pytest.mark.parametrize("b", ["reach-stay", pytest.param("safety", marks=pytest.mark.slow)])
def test_cli_dba_patrol(tmp_path, monkeypatch, b):
    """`dbsynth run` on small_pair, a: DBA(□◇p ∧ □◇q) ∧ □B, b: ◇□R ∧ □B (default) or □B (slow,
    ~80 s: Safety's small ε makes b's grid large) — all specs hold, visit counts in the report."""
    from tests.abstraction.test_spec_cli import _run_and_verify

    cl, md = _run_and_verify(SRC.format(path=str(HOA), b=b), tmp_path, monkeypatch,
                             ["--runs", "12", "--tau", "0.25", "--max-inputs", "41"])
    info = cl["stats"]["specs"]["a"]
    assert info["kind"] == "buchi" and info["runs"] == 12
    # every run visits the accepting state again and again, within the controller's bound
    assert min(info["visits_min"]) >= 2 and max(info["max_gap"]) <= info["bound"]
    assert min(info["region_visits_min"]) >= 2 and info["regions"] == ["p", "q"]
    assert "| a | DBA | DBA(gf_p_gf_q.hoa) ∧ □B | accepting visits per acceptance set: min" in md
    rep = json.loads((tmp_path / "out" / "report.json").read_text())
    assert rep["closed_loop"]["stats"]["specs"]["a"]["visits_min"] == info["visits_min"]


def test_cache_entry_key_follows_the_file_content(tmp_path):
    """abstraction.cache.entry_key of a DBA subsystem changes when the file's content does (same path),
    so an edited automaton is never served the controller of the old one."""
    from abstraction.cache import entry_key
    from tests.abstraction.test_cache_specs import _design
    from tests.abstraction.test_spec_pipeline import _mixed

    f = tmp_path / "patrol.hoa"
    shutil.copy(HOA, f)
    n = _mixed("patrol")
    p, q = n.specs["a"].targets

    def net():
        return type(n)(n.systems, n.couplings, {"a": DBA(str(f), regions={"p": p, "q": q}, safe=n.specs["a"].safe),
                                                "b": n.specs["b"]})

    first = net()
    design = _design(first)
    k0 = entry_key(first, design, 0)
    assert entry_key(net(), design, 0) == k0                                    # same content: same key
    f.write_text(HOA.read_text().replace("State: 1 \"wait q\"\n[1] 2", "State: 1 \"wait q\"\n[1] 0"))
    assert entry_key(net(), design, 0) != k0 and entry_key(first, design, 1) == entry_key(net(), design, 1)
