"""Static verification of every controlled pair (abstraction.verification), issue 7 §5.

It must pass on sound controllers and fail on the mutations a weak simulation let through: the
inter-sample tube mask removed from synthesis (safety only at sampling instants), one stored post
shrunk (the synthesis' own inclusion test still holds — only an independent post catches it), one
post grown into losing states.  The falsification samples the same guarantees on the real ODE; the
million-sample version is slow-marked.
"""

import dataclasses
import json

import numpy as np
import pytest
from models import small_pair_controllers

from abstraction.closedloop import NetworkControllers
from abstraction.verification import _abs_integral_upper, falsify, margin, static_check
from designer.linear import robust_input_gain
from designer.spec import BoxSet, Ellipsoid, Intersection, Polytope, Union


@pytest.fixture(scope="module")
def ctrls():
    return small_pair_controllers()


def _with_abstraction(ctrls, loc, ab):
    """The same controllers with the shared abstraction of ``loc`` replaced (copies share it)."""
    new = dataclasses.replace(loc, abstraction=ab)
    return NetworkControllers(ctrls.network, ctrls.design, tuple(new if lc is loc else lc for lc in ctrls.locals),
                              ctrls.stats)


def test_sound_controllers_pass_every_pair(ctrls):
    st = static_check(ctrls)
    assert st.ok, st.status
    loc = ctrls.distinct[0]
    c = loc.controller
    sc = st.subsystems[0]
    # every winning state's reach pair and every invariant state's safety pair, deduplicated
    assert sc.reach_pairs == int((c.winning & (c.steps > 0)).sum())
    assert sc.safety_pairs == int(c.invariant.sum())
    # a and b have different targets, hence one controller each (the spec is part of the group key)
    assert len(st.subsystems) == len(ctrls.distinct) == 2
    lo = sum(max(x.reach_pairs, x.safety_pairs) for x in st.subsystems)
    hi = sum(x.reach_pairs + x.safety_pairs for x in st.subsystems)
    assert lo <= st.pairs_checked == st.pairs_ok <= hi
    assert st.status.startswith(f"static check: {st.pairs_ok} of {st.pairs_checked} pairs (")
    assert all(v == 0 for v in sc.failed.values()) and not st.failures
    assert 0 < st.min_tube_clearance < 1 and 0 < st.relation_ratio <= 1
    assert sc.methods["posts"].startswith("exact affine flow")
    json.dumps(st.to_dict())


def test_mutation_tube_mask_removed_fails(ctrls):
    bad = small_pair_controllers(tube_mask=False)
    st = static_check(bad)
    assert not st.ok and st.pairs_ok < st.pairs_checked
    tube = sum(x.failed["tube"] for x in st.subsystems)
    assert all(x.failed["tube"] > 0 for x in st.subsystems) and tube == st.pairs_checked - st.pairs_ok
    for x in st.subsystems:                                          # posts and combinatorics still hold
        assert all(v == 0 for k, v in x.failed.items() if k != "tube")
    assert "FAILED" in st.status and "the inter-sample tube leaves the safe set" in st.failures[0]


def _reach_pair(loc):
    c, ab = loc.controller, loc.abstraction
    s = np.flatnonzero(c.winning & (c.steps > 0))
    u = c.choice[s]
    lo, hi, _ = ab.post_box(s, u)
    j = int(np.flatnonzero(np.any(hi > lo, axis=1))[0])
    sl = int(ab.slice_of(ab.states.multi_index(s[j:j + 1]))[0])
    return sl, int(u[j]), lo[j], hi[j]


def test_mutation_one_post_shrunk_fails(ctrls):
    loc = ctrls.distinct[0]
    ab = loc.abstraction
    sl, u, lo, hi = _reach_pair(loc)
    k = int(np.argmax(hi - lo))
    new_hi = ab.hi.copy()
    new_hi[sl, u, k] -= 1                              # still inside the winning set: synthesis can't tell
    st = static_check(_with_abstraction(ctrls, loc, dataclasses.replace(ab, hi=new_hi)))
    assert not st.ok
    failed = st.subsystems[0].failed
    assert failed["post too small"] >= 1 and failed["reach"] == 0 and failed["tube"] == 0
    assert any("misses grid points within η" in f for f in st.failures)


def test_mutation_post_grown_into_losing_states_fails(ctrls):
    loc = ctrls.distinct[0]
    ab = loc.abstraction
    sl, u, lo, hi = _reach_pair(loc)
    new_lo = ab.lo.copy()
    new_lo[sl, u, 0] = 0                               # down to the grid's edge: outside the domain
    st = static_check(_with_abstraction(ctrls, loc, dataclasses.replace(ab, lo=new_lo)))
    failed = st.subsystems[0].failed
    assert not st.ok and failed["reach"] >= 1 and failed["post too small"] == 0


def test_margin_is_the_exact_clearance(rng):
    box = BoxSet([-1.0, -2.0], [2.0, 1.0])
    obst = BoxSet([0.0, -0.5], [0.5, 0.5])
    poly = Polytope([[1.0, 2.0], [-1.0, 0.5]], [1.5, 1.0])
    for s in (box, ~obst, box & ~obst, Union((box & ~obst, obst)), poly, Intersection((poly, ~obst))):
        x = rng.uniform(-3, 3, (400, 2))
        r = rng.uniform(0, 0.3, (400, 2))
        m = margin(s, x, r)
        inside = m > 1e-9
        assert inside.any() and (~inside).any()
        assert np.all(s.contains_ball(x[inside], r[inside] + (m[inside] - 1e-9)[:, None]))
        ok = np.all(r + m[:, None] + 1e-9 >= 0, axis=1)   # a larger box (radius still ≥ 0) is not inside
        assert not np.any(s.contains_ball(x[ok], r[ok] + (m[ok] + 1e-9)[:, None])), s
    e = Ellipsoid.ball([0.0, 0.0], 1.0)                 # bisection: errs low, never claims room that is not there
    x = rng.uniform(-0.6, 0.6, (200, 2))
    m = margin(e, x)
    a, b = np.abs(x).T                                  # the box's far corner on the circle: (a+δ)² + (b+δ)² = 1
    exact = (-(a + b) + np.sqrt((a + b) ** 2 - 2 * (a * a + b * b - 1))) / 2
    assert np.all(m <= exact + 1e-12) and np.all(m >= exact - 1e-9)


def test_box_margin_is_margin_bit_for_bit(rng):
    """box_margin (the tube test's one-pass form) against the recursive margin, on boxes, complements
    of boxes, nested intersections, merged boxes and 1–3 dimensions, points inside, outside and on
    the faces (ties are where a different rounding would show)."""
    from abstraction.verification import box_form, box_margin

    for n in (1, 2, 3):
        outer = BoxSet(-np.ones(n) * 2, np.ones(n) * 2)
        inner = BoxSet(-np.ones(n) * 1.5, np.ones(n) * 1.75)
        h1 = BoxSet(np.zeros(n), np.full(n, 0.5))
        h2 = BoxSet(np.full(n, -1.0), np.full(n, -0.25))
        for s in (outer, ~h1, outer & ~h1, Intersection((outer, Intersection((inner, ~h1)), ~h2)), inner & outer):
            form = box_form(s)
            assert form is not None
            x = rng.uniform(-2.5, 2.5, (3000, n))
            x[:500] = rng.choice([-2.0, -1.5, -1.0, -0.25, 0.0, 0.5, 1.75, 2.0], (500, n))   # on the faces
            r = rng.uniform(0, 0.4, (3000, n))
            r[:200] = 0.0
            assert np.array_equal(box_margin(form, x, r), margin(s, x, r)), (n, s)


def _tube_reference(tube, region, X, ui, K):
    """The tube test in its plain form (fresh temporaries, the recursive margin): what
    ``_AffineTube.check`` must reproduce bit for bit."""
    Phi, R, Eh, L_rest, uterm, h = tube.constants(K)
    PhiM = Phi.transpose(2, 0, 1).reshape(tube.n, -1)
    v0 = X @ tube.A.T + tube.U[ui] @ tube.B.T + tube.E @ tube.wc + tube.c0
    C = (X @ PhiM).reshape(-1, K + 1, tube.n) + uterm[ui]
    L = np.abs((v0 @ PhiM).reshape(-1, K + 1, tube.n)[:, :-1]) @ Eh.T + L_rest[None]
    lo = np.minimum(C[:, :-1] - R[:-1], C[:, 1:] - R[1:]) - 0.5 * h * L
    hi = np.maximum(C[:, :-1] + R[:-1], C[:, 1:] + R[1:]) + 0.5 * h * L
    mid, half = ((lo + hi) / 2).reshape(-1, tube.n), ((hi - lo) / 2).reshape(-1, tube.n)
    mg = margin(region, mid, half)
    inside = mg > 0
    edge = np.flatnonzero(~inside)
    inside[edge] = region.contains_ball(mid[edge], half[edge])
    return inside.reshape(-1, K).all(axis=1), mg.reshape(-1, K).min(axis=1)


def test_tube_check_is_the_reference_bit_for_bit(ctrls, rng):
    """_AffineTube.check (in-place temporaries, box_margin, chunks) against the plain formulas, on every
    distinct subsystem of the small pair, at 4 and 16 sub-samples, with chunks smaller than the pairs."""
    from abstraction.verification import _AffineTube, _coupling_boxes, _safe_region

    net, design = ctrls.network, ctrls.design
    for loc in ctrls.distinct:
        i = net.index(loc.name)
        sysm = net.systems[i]
        cert = design.certification[loc.name].certificate
        members = np.flatnonzero(design.groups == design.groups[i])
        Wl, Wu, _, _ = _coupling_boxes(net, design, members, loc.name)
        tube = _AffineTube(sysm, loc.inputs.points(), float(design.tau), cert, float(loc.epsilon), Wl, Wu)
        region = _safe_region(loc.spec, sysm.X)
        X = loc.grid.points(rng.integers(0, loc.grid.size, 5000))
        ui = rng.integers(0, loc.inputs.size, 5000)
        for K in (4, 16):
            ok, clear = tube.check(region, X, ui, K, chunk=1 << 12)
            ok_ref, clear_ref = _tube_reference(tube, region, X, ui, K)
            assert np.array_equal(ok, ok_ref) and np.array_equal(clear, clear_ref), (loc.name, K)
            # the same bits for any pass of ≥ 2 pairs (TUBE_CHUNK gives ≥ 7 up to MAX_TUBE_SUBSTEPS); a pass
            # of one pair goes through BLAS's matrix-vector path, whose last bits may differ
            for chunk in (2 * (K + 1), 5 * (K + 1), 777, 1 << 19):
                ok_c, clear_c = tube.check(region, X, ui, K, chunk=chunk)
                assert np.array_equal(ok, ok_c) and np.array_equal(clear, clear_c), (loc.name, K, chunk)
            assert ok.any() and (~ok).any()   # both verdicts exercised


def test_abs_integral_bound_is_rigorous_and_tight():
    A = np.array([[-1.0, 1.0], [-1.0, -1.0]])
    E = np.array([[0.0], [0.3]])
    tau = 0.15
    s = (np.arange(20000) + 0.5) * tau / 20000         # midpoint reference of ∫|e^{As}E|ds, e^{As} = V e^{Λs} V⁻¹
    lam, V = np.linalg.eig(A)
    G = ((V[None] * np.exp(lam[None] * s[:, None])[:, None, :]) @ np.linalg.solve(V, E)).real
    ref = np.abs(G).sum(axis=0) * tau / s.size
    up = _abs_integral_upper(A, E, tau, 4096)[-1]
    assert np.all(up >= ref * (1 - 1e-9)) and np.all(up <= ref * (1 + 1e-5) + 1e-12)
    # the abstraction's own bound encloses it too (posts computed either way agree)
    assert np.all(robust_input_gain(A, E, tau) >= ref * (1 - 1e-9))


def test_falsification_small(ctrls):
    f = falsify(ctrls, samples=20000, seed=1)
    assert f.ok, f.status
    c = f.counts["a"]
    assert c["post_samples"] == c["tube_samples"] == 20000 and c["tube_points"] == 20000 * 65
    assert 0 < c["min_margin"]
    bad = falsify(small_pair_controllers(tube_mask=False), samples=20000, seed=1)
    assert not bad.ok and bad.counts["a"]["tube_fail"] > 0 and bad.counts["a"]["post_fail"] == 0


@pytest.mark.slow
def test_falsification_million_samples_cascade():
    """≥ 10⁶ samples per guarantee and distinct subsystem of the paper's cascade: related real
    successors in the stored post (relation + post), the abstract centre's successor snapping into
    it (post), and 65·10⁶ dense-time states in the safe set (tube)."""
    from abstraction.pipeline import RunOptions, run
    from designer import cascade

    ctrls = run(cascade(1), options=RunOptions(), stop_after="synthesize").controllers
    st = static_check(ctrls)
    assert st.ok, st.status
    f = falsify(ctrls, samples=10**6, seed=7)
    print(f.status, f.counts)
    assert f.ok, f.status
    for c in f.counts.values():
        assert c["post_samples"] >= 10**6 and c["tube_points"] >= 10**6 and c["min_margin"] > 0


@pytest.mark.parametrize("shape", [(37,), (19, 23), (7, 9, 11)])
def test_summed_area_counts_are_brute_force_counts(shape, rng):
    """The static check's box counts (``_Table``: the reach, invariant and rank tests) against counting
    the mask's cells in each index box directly, on 1-, 2- and 3-D grids, boxes touching the borders."""
    from abstraction.verification import _Table

    mask = rng.random(int(np.prod(shape))) < 0.6
    dims = np.array(shape)
    lo = rng.integers(0, dims, (400, len(shape)))
    hi = np.minimum(dims - 1, lo + rng.integers(0, 6, (400, len(shape))))
    lo[0], hi[0] = 0, dims - 1                       # the whole grid
    got = _Table(mask, shape).count(lo, hi)
    cube = mask.reshape(shape)
    want = [int(cube[tuple(slice(a, b + 1) for a, b in zip(l, h))].sum()) for l, h in zip(lo, hi)]
    assert got.tolist() == want


@pytest.mark.parametrize("shape", [(37,), (19, 23), (7, 9, 11)])
def test_box_tests_visit_cells_as_the_tables_count_them(shape, rng, monkeypatch):
    """The reach and invariant box tests (``_box_tests``) by visiting every cell of every post box
    (the compiled kernel) and by summed-area tables give the answers of a brute-force loop over the
    boxes, on 1-, 2- and 3-D grids, boxes touching the borders, losing cells, pairs with no valid post."""
    from abstraction import verification as V

    S, P = int(np.prod(shape)), 500
    dims = np.array(shape)
    winning = rng.random(S) < 0.8
    steps = np.where(winning, rng.integers(0, 6, S), -1).astype(np.int32)
    inv = winning & (rng.random(S) < 0.9)
    lo = rng.integers(0, dims, (P, len(shape)))
    hi = np.minimum(dims - 1, lo + rng.integers(0, 4, (P, len(shape))))
    lo[0], hi[0] = 0, dims - 1                         # the whole grid
    ok = rng.random(P) < 0.9
    lo, hi = np.where(ok[:, None], lo, 0), np.where(ok[:, None], hi, 0)
    vol = np.prod(hi - lo + 1, axis=1)
    safe, reach = rng.random(P) < 0.5, rng.random(P) < 0.7
    lev = np.where(reach, rng.integers(1, 7, P), 0)
    want_inv, want_reach = np.zeros(P, bool), np.zeros(P, bool)
    w3, s3, i3 = winning.reshape(shape), steps.reshape(shape), inv.reshape(shape)
    for p in range(P):
        box = tuple(slice(a, b + 1) for a, b in zip(lo[p], hi[p]))
        want_inv[p] = safe[p] and ok[p] and not i3[box].all()
        want_reach[p] = reach[p] and ok[p] and not (w3[box] & (s3[box] >= 0) & (s3[box] < lev[p])).all()
    assert want_inv.any() and want_reach.any() and not want_reach.all()
    for direct in (np.inf, 0.0):                       # visit the cells / always the tables
        monkeypatch.setattr(V, "DIRECT_BOX_CELLS", direct)
        f_inv, f_reach = V._box_tests(shape, inv, winning, steps, lo, hi, vol, ok, safe, reach, lev)
        assert f_inv.tolist() == want_inv.tolist() and f_reach.tolist() == want_reach.tolist()


@pytest.mark.parametrize("direct", [np.inf, 0.0], ids=["cells", "tables"])
def test_mutation_post_grown_fails_with_either_box_method(ctrls, monkeypatch, direct):
    from abstraction import verification as V

    monkeypatch.setattr(V, "DIRECT_BOX_CELLS", direct)
    assert static_check(ctrls).ok
    test_mutation_post_grown_into_losing_states_fails(ctrls)


_CHECK_CHILD = """
import sys
import numpy as np
from abstraction import verification as V
V.DIRECT_BOX_CELLS = float("inf")      # the kernel, whatever the sizes
shape, P = (9, 7), 50
rng = np.random.default_rng(0)
winning = rng.random(63) < 0.8
steps = np.where(winning, rng.integers(0, 4, 63), -1).astype(np.int32)
lo = rng.integers(0, 5, (P, 2))
hi = lo + 2
ones = np.ones(P, bool)
vol = np.prod(hi - lo + 1, axis=1)
f_inv, f_reach = V._box_tests(shape, winning, winning, steps, lo, hi, vol, ones, ones, ones, np.full(P, 3))
print(int(f_inv.sum()) + int(f_reach.sum()) > 0, "numba" in sys.modules)
"""


def test_the_static_check_runs_without_numba_once_compiled(tmp_path):
    """The box tests' kernel loads from the object-code cache like the others: a process that has
    compiled it once (the first child, in a fresh kernel directory) never imports numba again (a
    kernel that allocates falls back to numba's dispatcher, and numba loaded beside native kernels
    aborted the test process)."""
    import os
    import subprocess
    import sys

    here = os.path.dirname(__file__)
    paths = [os.path.abspath(os.path.join(here, "..", "..")), os.path.abspath(os.path.join(here, ".."))]
    env = dict(os.environ, DBSYNTH_KERNEL_DIR=str(tmp_path),
               PYTHONPATH=os.pathsep.join([*paths, os.environ.get("PYTHONPATH", "")]))
    runs = [subprocess.run([sys.executable, "-c", _CHECK_CHILD], env=env, capture_output=True, text=True,
                           timeout=600) for _ in range(2)]
    assert all(r.returncode == 0 for r in runs), runs[-1].stderr
    assert runs[0].stdout.split()[0] == "True" and runs[1].stdout.split() == ["True", "False"], runs[1].stdout
