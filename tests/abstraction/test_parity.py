"""Deterministic parity automata (issue 9): the product game solved by Zielonka's algorithm on the
compiled kernels (:func:`abstraction.games.solve_parity`) against the textbook algorithm written here
on an explicitly built bipartite product (controller states, adversary pairs, edges cut in subgames;
letters enumerated by brute force from the must/may labels), and the controller's closed loop checked
exhaustively: every cycle reachable in the closed-loop product graph has an even largest priority
(for each odd p, no cycle of the subgraph of priorities ≤ p passes a vertex of priority p).
"""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from abstraction.automata import Automaton, parse_hoa
from abstraction.games import load_game_controller, solve_buchi, solve_parity
from tests.abstraction.test_games import NaiveProduct, _closed_loop, _on_cycle, _random_labels, _set, tiny_abstractions
from tests.abstraction.test_reach_stay import sticky_abstractions


@st.composite
def random_dpa(draw):
    Q = draw(st.integers(2, 4))
    rng = np.random.default_rng(draw(st.integers(0, 2**31)))
    table = rng.integers(0, Q, size=(Q, 4)).astype(np.int32)
    pr = rng.integers(0, 4, size=Q)
    acc = np.zeros((4, Q), bool)
    acc[pr, np.arange(Q)] = True
    return Automaton("dpa", ("a", "b"), table, int(rng.integers(Q)), acc)


def _naive_parity(nv, prio, B):
    """Textbook Zielonka (max even) on the explicit bipartite product; returns the controller's region.

    Controller vertices ('c', x, q), adversary vertices ('a', x, q, u); a state outside B or without an
    input becomes absorbing with an odd priority above all others."""
    top = int(prio.max()) + 2 - (int(prio.max()) + 2) % 2 + 1          # odd, above every priority
    succ, owner, pri = {}, {}, {}
    for x in range(nv.S):
        for q in range(nv.Q):
            v = ("c", x, q)
            owner[v] = 0
            us = [u for u in range(nv.M) if ((x, q), u) in nv.succ] if B[x] else []
            if not us:
                succ[v], pri[v] = {v}, top
                continue
            pri[v] = int(prio[q])
            succ[v] = set()
            for u in us:
                e = ("a", x, q, u)
                owner[e], pri[e] = 1, 0
                succ[e] = {("c", y, r) for (y, r) in nv.succ[((x, q), u)]}
                succ[v].add(e)

    def attr(V, T, i):
        A = set(T)
        while True:
            new = {v for v in V - A if (owner[v] == i and succ[v] & A) or (owner[v] != i and succ[v] & V <= A)}
            if not new:
                return A
            A |= new

    def solve(V):
        if not V:
            return set(), set()
        d = max(pri[v] for v in V)
        i = d % 2
        A = attr(V, {v for v in V if pri[v] == d}, i)
        W = solve(V - A)
        if not W[1 - i]:
            out = [set(), set()]
            out[i] = set(V)
            return tuple(out)
        Bt = attr(V, W[1 - i], 1 - i)
        W2 = solve(V - Bt)
        out = [set(), set()]
        out[1 - i] = W2[1 - i] | Bt
        out[i] = W2[i]
        return tuple(out)

    return {(v[1], v[2]) for v in solve(set(succ))[0] if v[0] == "c"}


def _check_closed_loop(c, nv, prio, B):
    idx, edges = _closed_loop(c, nv, _set(c.winning))
    verts = list(idx)
    assert all(B[x] for x, _, _ in verts), "a play leaves B"
    if not verts:
        return 0
    p = np.array([prio[q] for _, q, _ in verts])
    for odd in range(1, int(p.max()) + 1, 2):
        on = _on_cycle(len(verts), edges, p <= odd)
        assert not np.any(on & (p == odd)), f"a closed-loop cycle has the odd largest priority {odd}"
    return len(verts)


@settings(max_examples=60, deadline=None)
@given(tiny_abstractions(max_states=120) | sticky_abstractions(max_states=200), random_dpa(), st.floats(0.7, 1.0))
def test_parity_product_matches_naive_zielonka_and_holds(case, aut, pb):
    ab, allowed, rng = case
    S = ab.n_states
    lab = _random_labels(rng, S, 2)
    B = rng.random(S) < pb
    c = solve_parity(ab, aut, lab, B, allowed=allowed)
    nv = NaiveProduct(ab, allowed, aut, lab)
    W = _naive_parity(nv, aut.priorities, B)
    assert np.array_equal(c.steps[..., 0] >= 0, np.array([[(x, q) in W for q in range(nv.Q)] for x in range(S)]))
    assert _set(c.winning) == {x for x in range(S) if nv.init(x) <= W}
    _check_closed_loop(c, nv, aut.priorities, B)
    # the report's invariant counts states (some memory state keeps □B), not product states
    assert c.stats["invariant"] <= S and c.stats["invariant"] <= c.stats["invariant_product"]
    assert c.stats["invariant"] >= c.domain_size


def _as_parity(dba: Automaton) -> Automaton:
    """The same Büchi automaton with priorities: accepting 2, the others 1 (max even)."""
    acc = dba.accepting[0]
    pr = np.where(acc, 2, 1)
    one = np.zeros((3, dba.n_states), bool)
    one[pr, np.arange(dba.n_states)] = True
    return Automaton("dpa", dba.atoms, dba.table, dba.initial, one)


@st.composite
def random_buchi(draw):
    Q = draw(st.integers(1, 4))
    rng = np.random.default_rng(draw(st.integers(0, 2**31)))
    return Automaton("dba", ("a", "b"), rng.integers(0, Q, size=(Q, 4)).astype(np.int32), int(rng.integers(Q)),
                     rng.random((1, Q)) < 0.5)


@settings(max_examples=40, deadline=None)
@given(tiny_abstractions(max_states=200) | sticky_abstractions(max_states=200), random_buchi(), st.floats(0.7, 1.0))
def test_buchi_written_as_parity_gives_the_dba_domain(case, dba, pb):
    ab, allowed, rng = case
    lab = _random_labels(rng, ab.n_states, 2)
    B = rng.random(ab.n_states) < pb
    b = solve_buchi(ab, dba, lab, B, allowed=allowed)
    p = solve_parity(ab, _as_parity(dba), lab, B, allowed=allowed)
    assert np.array_equal(b.winning, p.winning)
    assert np.array_equal(b.steps[..., 0] >= 0, p.steps[..., 0] >= 0)


def _pq(lab):
    from abstraction.automata import Labelling

    return Labelling(("p", "q"), lab.must, lab.may)


HOA = """HOA: v1
name: "GF p & GF q as parity"
States: 3
Start: 0
AP: 2 "p" "q"
{acc}
--BODY--
State: 0 {{{o}}}
[0&1] 2
[0&!1] 1
[!0] 0
State: 1 {{{o}}}
[1] 2
[!1] 1
State: 2 {{{a}}}
[0&1] 2
[0&!1] 1
[!0] 0
--END--
"""
# the Büchi acceptance of gf_p_gf_q.hoa in three parity conventions: (header, accepting mark, other mark)
CONVENTIONS = {
    "min even 2": ("acc-name: parity min even 2\nAcceptance: 2 Inf(0) | Fin(1)", 0, 1),
    "max odd 2": ("acc-name: parity max odd 2\nAcceptance: 2 Inf(1) | Fin(0)", 1, 0),
    "max even 3": ("acc-name: parity max even 3\nAcceptance: 3 Inf(2) | (Fin(1) & Inf(0))", 2, 1),
    "min odd 3, no acc-name, reordered": ("Acceptance: 3 (Inf(1) | Fin(2)) & Fin(0)", 1, 2),
}


@pytest.mark.parametrize("conv", sorted(CONVENTIONS))
def test_hoa_parity_conventions_equal_the_buchi_file(conv):
    from pathlib import Path

    head, a, o = CONVENTIONS[conv]
    dpa = parse_hoa(HOA.format(acc=head, a=a, o=o), parity=True)
    dba = parse_hoa((Path(__file__).parent / "data" / "gf_p_gf_q.hoa").read_text())
    assert dpa.kind == "dpa" and np.array_equal(dpa.table, dba.table)
    # accepting ⇔ even after normalization to max even; the sink is odd
    assert (dpa.priorities % 2 == 0).tolist() == dba.accepting[0].tolist()
    rng = np.random.default_rng(5)
    from abstraction import Abstraction, Grid

    states = Grid.from_box([0, 0], [9, 9], 0.5)
    inputs = Grid.from_box([0], [4], 0.5)
    S = states.size
    multi = states.multi_index(np.arange(S))
    moves = np.array([[0, 0], [1, 0], [-1, 0], [0, 1], [0, -1]])          # stay or step, the adversary widens
    lo = np.clip(multi[:, None, :] + moves[None], 0, 9)
    hi = np.clip(lo + (rng.random((S, 5, 2)) < 0.15), 0, 9)
    ab = Abstraction("g", states, inputs, 1.0, "growth", np.zeros(2, bool), lo.astype(np.int32), hi.astype(np.int32),
                     np.ones((S, 5), bool), {}, "g")
    lab = _pq(_random_labels(rng, S, 2, p_amb=0.1))
    B = rng.random(S) < 0.85
    w_b = solve_buchi(ab, dba, lab, B).winning
    w_p = solve_parity(ab, dpa, lab, B).winning
    assert np.array_equal(w_b, w_p) and w_b.any() and not w_b.all()


def test_parity_controller_save_load_and_wrong_kind(tmp_path):
    from abstraction import Abstraction, Grid
    from designer.errors import UserError

    rng = np.random.default_rng(2)
    states = Grid.from_box([0, 0], [7, 7], 0.5)
    inputs = Grid.from_box([0], [2], 0.5)
    S = states.size
    multi = states.multi_index(np.arange(S))
    lo = (multi[:, None, :] + rng.integers(-1, 2, size=(S, 3, 2))).astype(np.int32)
    ab = Abstraction("s", states, inputs, 1.0, "growth", np.zeros(2, bool), lo, lo, np.ones((S, 3), bool), {}, "s")
    aut = parse_hoa(HOA.format(acc=CONVENTIONS["max even 3"][0], a=2, o=1), parity=True)
    lab = _pq(_random_labels(rng, S, 2, p_amb=0.0))
    c = solve_parity(ab, aut, lab)
    assert c.kind == "parity" and c.domain_size > 0 and "parity" in c.status
    d = load_game_controller(c.save(tmp_path / "p"), expect_key=c.key)
    assert d.kind == "parity" and np.array_equal(d.choice, c.choice) and np.array_equal(d.accepting, c.accepting)
    nv = NaiveProduct(ab, np.ones((S, 3), bool), aut, lab)
    assert _check_closed_loop(d, nv, aut.priorities, np.ones(S, bool)) > 0
    with pytest.raises(UserError, match="parity automaton"):
        solve_parity(ab, parse_hoa((__import__("pathlib").Path(__file__).parent / "data" / "gf_p_gf_q.hoa")
                                   .read_text()), lab)


def test_parity_monitor_catches_odd_cycles_and_memory_mismatch():
    """Mutations of a closed-loop run judged by SpecMonitor: a run cycling through 'neither' (priority 1)
    only, and a run whose recorded memory disagrees with the automaton on the real letters."""
    from pathlib import Path

    from abstraction.automata import read_hoa
    from abstraction.specs import SpecMonitor
    from designer.spec import DPA, BoxSet

    hoa = Path(__file__).parent / "data" / "gf_a_or_fg_b.hoa"
    aut = read_hoa(hoa, parity=True)
    a, b = BoxSet([0.0], [1.0]), BoxSet([2.0], [3.0])
    S, Q = 8, aut.n_states

    class Loc:
        spec = DPA(str(hoa), regions={"a": a, "b": b})

        class controller:
            steps = np.zeros((S, Q, 1), np.int32)
            choice = np.zeros((S, Q, 1), np.int32)
            memory, accepting, initial, atoms = aut.table, aut.accepting, aut.initial, aut.atoms

    T = 20
    real = np.zeros((T + 1, 4))
    real[:, 0] = np.where(np.arange(T + 1) % 2 == 0, 0.5, 5.0)     # a, neither, a, …: max priority 2
    real[:, 1] = 5.0                                                # neither forever: priority 1 only
    real[:, 2] = real[:, 0]                                         # as row 0, memory corrupted below
    real[:, 3] = np.where(np.arange(T + 1) < 3, 5.0, 2.5)           # neither in 3 cells, then b forever: 0
    mon = SpecMonitor(Loc, 4, T)
    qs = np.zeros((T + 1, 4), np.int64)
    q = np.full(4, aut.initial)
    for k in range(T + 1):
        mon.observe(k, real[k][:, None])
        letter = (a.contains(real[k][:, None]).astype(int) | (b.contains(real[k][:, None]).astype(int) << 1))
        q = aut.table[q, letter]
        qs[k] = q
    xs = np.where(real == 0.5, 0, np.where(real == 5.0, 1, 2)).astype(np.int64)
    xs[:3, 3] = [3, 4, 5]       # (a repeated (x̂, q) in 'neither' would be an odd cycle: judged bad)
    qm = qs.copy()
    qm[5, 2] = 1

    class Policy:
        trace = [(xs[k], qm[k]) for k in range(T + 1)]

    mon.policy = Policy
    first, viol, info = mon.finish(np.zeros(4, np.int64))
    assert mon.bad.tolist() == [False, True, True, False] and viol == 2
    assert info["memory_mismatches"] == 1 and info["odd_cycles"] >= T - 1 and info["memory_checked"]
    assert info["final_window_max_priority"] == [2, 1, 2, 0] and first.tolist() == [0, 0, 0, 0]
    # without the policy's trace nothing can be judged but the automaton run: no violation claimed
    mon.policy = None
    assert mon.finish(np.zeros(4, np.int64))[1] == 0
