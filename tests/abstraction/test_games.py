"""Game solvers (reach-stay, recurrence, Büchi/LTL products) against naive set-based fixed points.

The naive side is written plainly here: Python sets of product states, successors enumerated from
the post boxes and from *every* letter consistent with a state's must/may label (not through
:func:`abstraction.automata.successor_lists`), and the textbook fixed-point formulas.  The
controllers are then checked exhaustively on the abstract game: the closed-loop graph of
(state, memory) under every adversarial successor and letter is built from the controller's own
``start``/``update``/``input`` and must satisfy the objective (cycles analysed with scipy's SCCs).
"""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from abstraction import Abstraction, Grid, abstract
from abstraction.automata import Automaton, HOAError, Labelling, dfa_from_formula, parse_hoa, read_hoa
from abstraction.games import (
    GameController,
    load_game_controller,
    solve_buchi,
    solve_ltl,
    solve_reach_stay,
    solve_recurrence,
)
from abstraction.integrity import IntegrityError


# ---------------------------------------------------------------------------------------------------
# tiny random games
@st.composite
def tiny_abstractions(draw, max_states=200):
    a, b = draw(st.integers(2, 12)), draw(st.integers(2, 12))
    a = min(a, max_states // b)
    M = draw(st.integers(1, 3))
    states = Grid.from_box([0, 0], [a - 1, b - 1], 0.5)
    inputs = Grid.from_box([0], [M - 1], 0.5)
    seed = draw(st.integers(0, 2**31))
    rng = np.random.default_rng(seed)
    S = states.size
    multi = states.multi_index(np.arange(S))
    lo = multi[:, None, :] + rng.integers(-2, 3, size=(S, M, 2))
    hi = lo + rng.integers(0, 2, size=(S, M, 2))
    valid = rng.random((S, M)) < 0.9
    ab = Abstraction("tiny", states, inputs, 1.0, "growth", np.zeros(2, bool), lo.astype(np.int32),
                     hi.astype(np.int32), valid, {}, f"t{seed}")
    allowed = rng.random((S, M)) < 0.95
    return ab, allowed, rng


def _posts(ab, allowed):
    shape = np.array(ab.states.shape)
    out = {}
    for s in range(ab.n_states):
        for u in range(ab.n_inputs):
            lo, hi = ab.lo[s, u], ab.hi[s, u]
            if not ab.valid[s, u] or not allowed[s, u] or np.any(lo < 0) or np.any(hi >= shape):
                continue
            out[(s, u)] = [int(np.ravel_multi_index((i, j), ab.states.shape))
                           for i in range(lo[0], hi[0] + 1) for j in range(lo[1], hi[1] + 1)]
    return out


def _letters(lab, x):
    """Every letter consistent with x's three-valued label, by brute force over all valuations."""
    k = len(lab.atoms)
    return [s for s in range(2**k) if (s & int(lab.must[x])) == int(lab.must[x]) and (s & ~int(lab.may[x])) == 0]


class NaiveProduct:
    """Product states (x, q); pair successors from boxes × consistent letters."""

    def __init__(self, ab, allowed, aut=None, lab=None):
        self.posts = _posts(ab, allowed)
        self.S, self.M = ab.n_states, ab.n_inputs
        self.table = np.zeros((1, 1), int) if aut is None else aut.table
        self.Q = self.table.shape[0]
        self.lab = lab
        self.letters = {x: ([0] if lab is None else _letters(lab, x)) for x in range(self.S)}
        self.succ = {}
        for (x, u), cells in self.posts.items():
            for q in range(self.Q):
                self.succ[((x, q), u)] = {(y, int(self.table[q, s])) for y in cells for s in self.letters[y]}
        self.init = (lambda x: {(x, 0)}) if aut is None else \
            (lambda x: {(x, int(aut.table[aut.initial, s])) for s in self.letters[x]})

    def cpre(self, Z):
        return {p for (p, u), c in self.succ.items() if c <= Z}

    def attractor(self, T, W):
        X, steps, k = set(T), {p: 0 for p in T}, 0
        while True:
            k += 1
            new = (W & self.cpre(X)) - X
            if not new:
                return X, steps
            steps.update({p: k for p in new})
            X |= new

    def safety(self, W):
        Z = set(W)
        while True:
            nZ = Z & self.cpre(Z)
            if nZ == Z:
                return Z
            Z = nZ


def _naive_gen_buchi(nv, F, W):
    """The textbook νY. ⋀ⱼ μX. W ∩ ((Fⱼ ∩ CPre(Y)) ∪ CPre(X)) (X not restricted to Y)."""
    Y = set(W)
    while True:
        Ynew = set(W)
        cY = nv.cpre(Y)
        for Fj in F:
            X = set()
            while True:
                nX = W & ((Fj & cY) | nv.cpre(X))
                if nX == X:
                    break
                X = nX
            Ynew &= X
        if Ynew == Y:
            return Y
        Y = Ynew


def _closed_loop(ctrl, nv, roots):
    """(vertices, edges) of the closed loop on (x, q, j) from the winning states, every successor and
    letter; asserts that every reached vertex has an input whose post the naive model knows."""
    idx, edges, stack = {}, [], []
    for x in roots:
        for s in nv.letters[x]:
            v = (x, *ctrl.start(x, s))
            if v not in idx:
                idx[v] = len(idx)
                stack.append(v)
    while stack:
        v = stack.pop()
        x, q, j = v
        u = ctrl.input(x, q, j)
        assert u >= 0, f"no input at reachable vertex {v}"
        assert (x, u) in nv.posts, f"input {u} at {v} is not an allowed pair"
        for y in nv.posts[(x, u)]:
            for s in nv.letters[y]:
                w = (y, *ctrl.update(q, j, y, s))
                if w not in idx:
                    idx[w] = len(idx)
                    stack.append(w)
                edges.append((idx[v], idx[w]))
    return idx, edges


def _on_cycle(n, edges, keep):
    """Bool per vertex: lies on a cycle of the subgraph induced by ``keep``."""
    e = np.array([(a, b) for a, b in edges if keep[a] and keep[b]], int).reshape(-1, 2)
    g = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    _, lab = connected_components(g, directed=True, connection="strong")
    size = np.bincount(lab, minlength=n)
    loop = np.zeros(n, bool)
    loop[e[e[:, 0] == e[:, 1], 0]] = True
    return keep & ((size[lab] > 1) | loop)


def _set(mask):
    return set(np.flatnonzero(mask).tolist())


# ---------------------------------------------------------------------------------------------------
@settings(max_examples=60, deadline=None)
@given(tiny_abstractions(), st.floats(0.1, 0.6), st.floats(0.6, 1.0))
def test_reach_stay_matches_naive_and_holds(case, pr, pb):
    """The exact co-Büchi game (more in tests/abstraction/test_reach_stay.py); "reach the invariant of
    R ∩ B" — the old, incomplete construction — is a subset of it."""
    ab, allowed, rng = case
    S = ab.n_states
    R, B = rng.random(S) < pr, rng.random(S) < pb
    c = solve_reach_stay(ab, R, B, allowed=allowed)
    nv = NaiveProduct(ab, allowed)
    Rs, Bs = {(x, 0) for x in _set(R)}, {(x, 0) for x in _set(B)}
    stay = nv.safety(Rs & Bs)
    dom, steps = nv.attractor(stay, Bs)
    assert {x for x, _ in dom} <= _set(c.winning)
    assert _set(c.steps[:, 0, 0] == 0) == {x for x, _ in stay}
    # equal to the full co-Büchi game μX. νY. B ∩ ((R ∩ CPre(Y)) ∪ CPre(X))
    X = set()
    while True:
        cX, Y = nv.cpre(X), set(Bs)
        while True:
            nY = Bs & ((Rs & nv.cpre(Y)) | cX)
            if nY == Y:
                break
            Y = nY
        if Y == X:
            break
        X = Y
    assert {(x, 0) for x in _set(c.winning)} == X
    # the controller on the abstract game: always in B, and no cycle through a state outside R
    idx, edges = _closed_loop(c, nv, _set(c.winning))
    verts = list(idx)
    assert all(B[x] for x, _, _ in verts)
    if verts:
        notR = np.array([not R[x] for x, _, _ in verts])
        on = _on_cycle(len(verts), edges, np.ones(len(verts), bool))
        assert not np.any(on & notR), "a non-R state recurs: ◇□R fails"
        for x, _, _ in verts:  # the rank never increases, and drops on every move from outside R
            post = nv.posts[(x, c.input(x))]
            assert all(0 <= c.steps[y, 0, 0] <= c.steps[x, 0, 0] for y in post)
            if not R[x]:
                assert all(c.steps[y, 0, 0] < c.steps[x, 0, 0] for y in post)


@settings(max_examples=50, deadline=None)
@given(tiny_abstractions(), st.integers(1, 3), st.floats(0.7, 1.0))
def test_recurrence_matches_naive_and_visits_every_target(case, K, pb):
    ab, allowed, rng = case
    S = ab.n_states
    F = [rng.random(S) < rng.uniform(0.05, 0.4) for _ in range(K)]
    B = rng.random(S) < pb
    c = solve_recurrence(ab, F, B, allowed=allowed)
    nv = NaiveProduct(ab, allowed)
    Y = _naive_gen_buchi(nv, [{(x, 0) for x in _set(f)} for f in F], {(x, 0) for x in _set(B)})
    assert _set(c.winning) == {x for x, _ in Y}
    assert c.n_modes == K and c.choice.shape == (S, 1, K)
    idx, edges = _closed_loop(c, nv, _set(c.winning))
    verts = list(idx)
    assert all(B[x] for x, _, _ in verts)
    for j in range(K):  # every infinite play visits F_j infinitely often ⇔ no cycle avoiding F_j
        keep = np.array([not F[j][x] for x, _, _ in verts], bool)
        if verts:
            assert not _on_cycle(len(verts), edges, keep).any(), f"a play avoids target {j} forever"


def _gba_ab():
    """A deterministic generalized Büchi automaton for □◇a ∧ □◇b: the state is the last letter."""
    table = np.tile(np.arange(4, dtype=np.int32), (4, 1))
    acc = np.array([[s & 1 for s in range(4)], [(s >> 1) & 1 for s in range(4)]], bool)
    return Automaton("dba", ("a", "b"), table, 0, acc)


@st.composite
def random_dba(draw):
    Q = draw(st.integers(1, 3))
    seed = draw(st.integers(0, 2**31))
    rng = np.random.default_rng(seed)
    table = rng.integers(0, Q, size=(Q, 4)).astype(np.int32)
    acc = rng.random((draw(st.integers(1, 2)), Q)) < 0.5
    return Automaton("dba", ("a", "b"), table, int(rng.integers(Q)), acc)


def _random_labels(rng, S, k, p_amb=0.2):
    must = rng.integers(0, 2**k, S)
    amb = rng.integers(0, 2**k, S) & (rng.random((S, 1)) < p_amb).any(1) * (2**k - 1)
    return Labelling(tuple("ab"[:k]), must & ~amb, must | amb)


@settings(max_examples=40, deadline=None)
@given(tiny_abstractions(max_states=80), random_dba() | st.just(_gba_ab()), st.floats(0.7, 1.0))
def test_buchi_product_matches_naive_and_holds(case, aut, pb):
    ab, allowed, rng = case
    S = ab.n_states
    lab = _random_labels(rng, S, 2)
    B = rng.random(S) < pb
    c = solve_buchi(ab, aut, lab, B, allowed=allowed)
    nv = NaiveProduct(ab, allowed, aut, lab)
    Fs = [{(x, q) for x in range(S) for q in range(nv.Q) if aut.accepting[j, q]} for j in range(aut.accepting.shape[0])]
    W = {(x, q) for x in _set(B) for q in range(nv.Q)}
    Y = _naive_gen_buchi(nv, Fs, W)
    assert _set(c.winning) == {x for x in range(S) if nv.init(x) <= Y}
    assert np.array_equal(c.steps[..., 0] >= 0, np.array([[(x, q) in Y for q in range(nv.Q)] for x in range(S)]))
    idx, edges = _closed_loop(c, nv, _set(c.winning))
    verts = list(idx)
    assert all(B[x] for x, _, _ in verts)
    for j in range(aut.accepting.shape[0]):
        keep = np.array([not aut.accepting[j, q] for _, q, _ in verts], bool)
        if verts:
            assert not _on_cycle(len(verts), edges, keep).any(), f"a play avoids acceptance set {j} forever"


FORMULAS = ["F (a & F b)", "a U b", "F a & F b", "!a U (b & X a)", "F (a & X (b | !a))"]


@settings(max_examples=40, deadline=None)
@given(tiny_abstractions(max_states=100), st.sampled_from(FORMULAS), st.floats(0.7, 1.0))
def test_ltl_product_matches_naive_and_is_accepted(case, formula, pb):
    ab, allowed, rng = case
    S = ab.n_states
    aut = dfa_from_formula(formula)
    lab = _random_labels(rng, S, len(aut.atoms))
    B = rng.random(S) < pb
    c = solve_ltl(ab, aut, lab, B, allowed=allowed)
    nv = NaiveProduct(ab, allowed, aut, lab)
    acc = aut.accepting[0]
    base = NaiveProduct(ab, allowed)
    inv = {x for x, _ in base.safety({(x, 0) for x in _set(B)})}
    T = {(x, q) for x in inv for q in range(nv.Q) if acc[q]}
    W = {(x, q) for x in _set(B) for q in range(nv.Q)}
    dom, steps = nv.attractor(T, W)
    assert _set(c.winning) == {x for x in range(S) if nv.init(x) <= dom}
    for (x, q) in dom:
        assert c.steps[x, q, 0] == steps[(x, q)]
    # exhaustive: no cycle before acceptance, always in B, after acceptance inside the invariant
    idx, edges = _closed_loop(c, nv, _set(c.winning))
    verts = list(idx)
    assert all(B[x] for x, _, _ in verts)
    assert all(x in inv for x, q, _ in verts if acc[q])
    if verts:
        keep = np.array([not acc[q] for _, q, _ in verts], bool)
        assert not _on_cycle(len(verts), edges, keep).any(), "a play never reaches acceptance"
    # a random adversary: the letter trace is accepted by flloat's own automaton (independent of our table)
    win = np.flatnonzero(c.winning)
    if win.size:
        from flloat.parser.ltlf import LTLfParser

        ref = LTLfParser()(formula).to_automaton()
        x = int(rng.choice(win))
        s = int(rng.choice(nv.letters[x]))
        q, j = c.start(x, s)
        trace = [s]
        for _ in range(int(c.steps.max()) + 2):
            if acc[q]:
                break
            y = int(rng.choice(nv.posts[(x, c.input(x, q, j))]))
            s = int(rng.choice(nv.letters[y]))
            q, j = c.update(q, j, y, s)
            x = y
            trace.append(s)
        assert acc[q]
        assert ref.accepts([{a: bool((t >> b) & 1) for b, a in enumerate(aut.atoms)} for t in trace])


# ---------------------------------------------------------------------------------------------------
def test_game_controller_save_load_and_tamper(tmp_path):
    rng = np.random.default_rng(3)
    states = Grid.from_box([0, 0], [7, 7], 0.5)
    inputs = Grid.from_box([0], [2], 0.5)
    S, M = states.size, inputs.size
    multi = states.multi_index(np.arange(S))
    lo = multi[:, None, :] + rng.integers(-1, 2, size=(S, M, 2))
    ab = Abstraction("saved", states, inputs, 1.0, "growth", np.zeros(2, bool), lo.astype(np.int32),
                     lo.astype(np.int32), np.ones((S, M), bool), {"eta": 0.5}, "k0")
    aut = _gba_ab()
    lab = _random_labels(rng, S, 2, p_amb=0.0)
    c = solve_buchi(ab, aut, lab, np.ones(S, bool))
    assert c.domain_size > 0
    p = c.save(tmp_path / "ctrl")
    d = load_game_controller(p, expect_key=c.key)
    assert isinstance(d, GameController)
    for k, v in c.arrays().items():
        assert np.array_equal(v, d.arrays()[k])
    assert d.atoms == c.atoms and d.initial == c.initial and d.kind == "buchi"
    x = int(np.flatnonzero(c.winning)[0])
    assert d.start(x, 1) == c.start(x, 1) and d.input(x, *d.start(x, 1)) == c.input(x, *c.start(x, 1))
    # tamper: change one memory entry, keep the recorded digests
    with np.load(p) as z:
        arrs = {k: z[k] for k in z.files}
    arrs["memory"] = arrs["memory"].copy()
    arrs["memory"][0, 0] = (arrs["memory"][0, 0] + 1) % arrs["memory"].shape[0]
    bad = tmp_path / "bad.npz"
    np.savez_compressed(bad, **arrs)
    with pytest.raises(IntegrityError, match="memory"):
        load_game_controller(bad)
    from abstraction.synthesis import HashMismatch

    with pytest.raises(HashMismatch):
        load_game_controller(p, expect_key="0" * 16)
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(IntegrityError, match="not a readable"):
        load_game_controller(tmp_path / "junk.npz")
    text = repr(c)
    assert "domain" in text and "memory states Q" in text and str(c.domain_size) in text
    assert "winning states" in c.status


def test_labelling_is_sound_on_a_real_grid():
    """On a real abstraction: every real point within ε of a grid point has a letter the label allows."""
    from designer.spec import BoxSet, Ellipsoid

    grid = Grid.from_box([0, 0], [4, 4], 0.25)
    regions = {"a": BoxSet([1, 1], [2, 2]), "b": Ellipsoid.ball([3, 3], 0.8)}
    eps = 0.3
    lab = Labelling.from_sets(grid, regions, ("a", "b"), eps)
    rng = np.random.default_rng(0)
    pts = grid.points()
    for _ in range(20):
        y = pts + rng.uniform(-eps, eps, pts.shape)
        sig = regions["a"].contains(y).astype(int) | (regions["b"].contains(y).astype(int) << 1)
        assert np.all((sig & lab.must) == lab.must) and np.all((sig & ~lab.may) == 0)
    assert lab.n_ambiguous > 0  # the test exercises ambiguous states


def test_recurrence_on_a_linear_system_patrols_two_regions():
    """A real growth-bound abstraction of ẋ = −x/2 + u: following the controller with the *real* sampled
    state (exact flow, state quantized to its cell) visits both regions again and again, inside B."""
    import casadi as ca

    from abstraction.spec import cell_mask
    from abstraction.transitions import AbstractionOptions
    from designer.model import Box, ControlSystem
    from designer.spec import BoxSet

    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u", 2)
    sysm = ControlSystem("lin", x, u, ca.SX.sym("w", 0), -0.5 * x + u, Box([-2, -2], [2, 2]), Box([-1, -1], [1, 1]))
    states = Grid.from_box([-2, -2], [2, 2], 0.1)
    inputs = Grid.from_box([-1, -1], [1, 1], 0.25)
    tau = 0.4
    ab = abstract(sysm, states, inputs, tau=tau, options=AbstractionOptions(relation="growth"))
    eta = states.eta
    A, C = BoxSet([-1.6, -1.6], [-0.8, -0.8]), BoxSet([0.8, 0.8], [1.6, 1.6])
    F = [cell_mask(states, R, mode="inside", radius=eta) for R in (A, C)]  # whole cell inside the region
    safe = cell_mask(states, BoxSet([-1.9, -1.9], [1.9, 1.9]), mode="inside", radius=eta)
    c = solve_recurrence(ab, F, safe)
    assert c.domain_size > 0.5 * safe.sum()
    a_ = np.exp(-0.5 * tau)
    b_ = (1 - a_) / 0.5
    rng = np.random.default_rng(7)
    win = np.flatnonzero(c.winning)
    for start in rng.choice(win, 3):
        xr = states.points([start])[0] + rng.uniform(-1, 1, 2) * eta  # any real state of the cell
        cell = int(states.flat_index(states.nearest(xr))[0])
        q, j = c.start(cell)
        visits = {0: [], 1: []}
        for t in range(300):
            assert BoxSet([-1.9, -1.9], [1.9, 1.9]).contains(xr)[0]
            for k, R in enumerate((A, C)):
                if R.contains(xr)[0]:
                    visits[k].append(t)
            uu = inputs.points([c.input(cell, q, j)])[0]
            xr = a_ * xr.ravel() + b_ * uu          # the exact flow over one period
            cell = int(states.flat_index(states.nearest(xr))[0])
            q, j = c.update(q, j, cell)
        gap = 2 * (int(c.steps.max()) + 1)
        for k in (0, 1):
            assert len(visits[k]) >= 300 // gap - 1, f"region {k} visited only {len(visits[k])} times"
            assert np.all(np.diff([0] + visits[k] + [299]) <= gap + 1)


def test_hoa_reader_accepts_the_subset_and_refuses_the_rest(tmp_path):
    good = """HOA: v1
name: "GFa & GFb"
States: 3
Start: 0
AP: 2 "a" "b"
acc-name: Buchi
Acceptance: 1 Inf(0)
properties: trans-labels explicit-labels state-acc deterministic
--BODY--
State: 0
[0&1] 2
[0&!1] 1
[!0] 0
State: 1 "got a"
[1] 2
[!1] 1
State: 2 {0}
[0&1] 2
[0&!1] 1
[!0] 0
--END--
"""
    aut = parse_hoa(good)
    assert aut.atoms == ("a", "b") and aut.n_states == 4 and aut.kind == "dba"  # + sink
    # independent evaluation of the labels: letter bit 0 = a, bit 1 = b
    exp = {0: [0, 1, 0, 2], 1: [1, 1, 2, 2], 2: [0, 1, 0, 2]}
    for q, row in exp.items():
        assert aut.table[q].tolist() == row
    assert aut.accepting.tolist() == [[False, False, True, False]]
    p = tmp_path / "a.hoa"
    p.write_text(good)
    assert read_hoa(p).table.tolist() == aut.table.tolist()
    bad = {
        "not HOA": "hello",
        "several initial": good.replace("Start: 0", "Start: 0\nStart: 1"),
        "parity": good.replace("Acceptance: 1 Inf(0)", "Acceptance: 2 Inf(0) | Fin(1)"),
        "transition-based": good.replace("[!1] 1\n", "[!1] 1 {0}\n"),
        "implicit": good.replace("[!0] 0\nState: 1", "0\nState: 1"),
        "nondeterministic": good.replace("[!0] 0\nState: 1", "[!0] 0\n[0] 0\nState: 1"),
        "truncated": good.replace("--END--\n", ""),
        "bad label": good.replace("[0&1] 2\n[0&!1] 1\n[!0] 0\nState: 1", "[0&&1] 2\nState: 1"),
        "unknown AP": good.replace("[!1] 1", "[!5] 1"),
        "alternating": good.replace("[!1] 1", "[!1] 1&2"),
    }
    why = {"not HOA": "HOA: v1", "several initial": "several Start", "parity": "Fin\\(1\\) is not supported",
           "transition-based": "transition-based", "implicit": "explicit label",
           "nondeterministic": "not deterministic",
           "truncated": "--END--", "bad label": "unexpected '&'", "unknown AP": "AP number 5",
           "alternating": "alternation"}
    for what, text in bad.items():
        with pytest.raises(HOAError, match=why[what]):
            parse_hoa(text, where=what)
    with pytest.raises(HOAError, match="cannot read"):
        read_hoa(tmp_path / "missing.hoa")


def test_labelling_mismatch_and_wrong_kinds_are_user_errors():
    rng = np.random.default_rng(1)
    states = Grid.from_box([0, 0], [3, 3], 0.5)
    inputs = Grid.from_box([0], [1], 0.5)
    S = states.size
    multi = states.multi_index(np.arange(S))
    lo = np.repeat(multi[:, None, :], 2, axis=1).astype(np.int32)
    ab = Abstraction("e", states, inputs, 1.0, "growth", np.zeros(2, bool), lo, lo, np.ones((S, 2), bool), {}, "e")
    from designer.errors import UserError

    aut = dfa_from_formula("F a")
    with pytest.raises(UserError, match="atoms"):
        solve_ltl(ab, aut, _random_labels(rng, S, 2))
    with pytest.raises(UserError, match="DFA"):
        solve_ltl(ab, _gba_ab(), _random_labels(rng, S, 2))
    with pytest.raises(UserError, match="Büchi"):
        solve_buchi(ab, aut, Labelling(("a",), np.zeros(S, int), np.zeros(S, int)))
