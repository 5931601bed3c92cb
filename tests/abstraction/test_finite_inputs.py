"""Issue 8 §6: finite input sets (modes) as first-class inputs, ``ControlSystem(..., inputs=...)``.

Independent computations: the exact flow of each mode by ``scipy.linalg.expm`` of the augmented
matrix (posts of an affine switched system, enumerated grid point by grid point; sampled cells of a
nonlinear-written switched system under the growth relation), Cor. 1 at ω = 0 from
:func:`designer.conditions.eta_bound`, and a brute-force safety fixed point on the DC-DC converter's
2-input abstraction (explicit post cells, no summed-area tables or worklists).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.linalg import expm

from abstraction import AbstractionOptions, FiniteInputs, Grid, abstract
from abstraction.closedloop import simulate, synthesize_network
from abstraction.synthesis import load_controller
from designer import BoxSet, ControlSystem, Network, ReachAvoid, TuningOptions, certify, tune
from designer.conditions import eta_bound
from designer.tuning import _groups

ROOT = Path(__file__).resolve().parents[2]
TAU = 0.3
A = np.array([[-1.0, 0.5], [-0.5, -1.0]])
B = np.array([1.0, 0.5])
MODES = [[-1.5], [0.0], [1.5]]


def _affine_modes(modes=MODES, name="sw") -> ControlSystem:
    """ẋ = A x + B u with u ∈ {the modes}: a switched affine system with three constant drifts."""
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u")
    return ControlSystem(name, x, u, ca.SX(0, 1), ca.DM(A) @ x + ca.DM(B) * u[0], ([-2, -2], [2, 2]), inputs=modes)


A1 = np.array([[-2.0, 1.0], [0.0, -0.5]])
A2 = np.array([[-0.5, 0.0], [-1.0, -2.0]])
C1, C2 = np.array([1.0, 0.0]), np.array([0.0, 1.0])


def _if_else_modes() -> ControlSystem:
    """Two modes with different A, written the natural way: ``if_else(u[0] == 1, f1, f2)``."""
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u")
    f = ca.if_else(u[0] == 1, ca.DM(A1) @ x + ca.DM(C1), ca.DM(A2) @ x + ca.DM(C2))
    return ControlSystem("ie", x, u, ca.SX(0, 1), f, ([-2, -2], [2, 2]), inputs=[[1], [2]])


def _flow(Am, c, X, tau):
    """Exact successors of rows X under ẋ = Am x + c: expm of the augmented (n+1)×(n+1) matrix."""
    n = Am.shape[0]
    M = np.zeros((n + 1, n + 1))
    M[:n, :n], M[:n, n] = Am, c
    E = expm(M * tau)
    return X @ E[:n, :n].T + E[:n, n]


def _axis_points_within(grid: Grid, c: np.ndarray, tol=1e-9):
    """Per axis, the (unclamped) integer indices k with |first + 2ηk − c| ≤ η, by enumeration."""
    out = []
    for ax in range(grid.dim):
        k = np.arange(-200, grid.shape[ax] + 200)
        p = grid.first[ax] + grid.spacing[ax] * k
        sel = k[np.abs(p - c[ax]) <= grid.eta[ax] + tol]
        near = np.abs(np.abs(p - c[ax]) - grid.eta[ax]) < 1e-7     # a tie: either rounding is right
        out.append((sel, bool(near.any())))
    return out


# ---------------------------------------------------------------------------------------------------
def test_finite_inputs_interface():
    fi = Grid.finite([[1.0, 0.0], [2.0, -1.0], [0.5, 3.0]])
    assert isinstance(fi, FiniteInputs) and fi.size == 3 and fi.dim == 2 and fi.shape == (3,)
    np.testing.assert_array_equal(fi.lower, [0.5, -1.0])
    np.testing.assert_array_equal(fi.upper, [2.0, 3.0])
    np.testing.assert_array_equal(fi.eta, [0.0, 0.0])
    np.testing.assert_array_equal(fi.points([2, 0]), [[0.5, 3.0], [1.0, 0.0]])
    np.testing.assert_array_equal(fi.nearest([[1.9, -0.8], [0.6, 2.0]]).ravel(), [1, 2])
    assert fi.describe()["points"] == [[1.0, 0.0], [2.0, -1.0], [0.5, 3.0]]
    with pytest.raises(ValueError, match="distinct"):
        Grid.finite([[1.0], [1.0]])
    s = _affine_modes()
    assert isinstance(Grid.for_inputs(s, 0.1), FiniteInputs)           # ω is not used for modes
    x, u = ca.SX.sym("x"), ca.SX.sym("u")
    box = ControlSystem("b", x, u, ca.SX(0, 1), -x + u, ([-1], [1]), ([0], [1]))
    g = Grid.for_inputs(box, 0.125)   # covering radius 0.125: spacing 0.25, both bounds
    assert isinstance(g, Grid) and g.points().ravel().tolist() == [0.0, 0.25, 0.5, 0.75, 1.0]


def test_affine_mode_posts_equal_the_exact_flow_of_each_mode():
    """Bisimulation posts (affine f, exact expm flow) on the modes only: for every state and mode the
    index box equals the grid points within η of that mode's exact successor (enumerated)."""
    s = _affine_modes()
    states = Grid.from_box(s.X.lower, s.X.upper, 0.1)
    inputs = Grid.for_inputs(s, 0.0)
    ab = abstract(s, states, inputs, tau=TAU)
    assert ab.n_inputs == 3 and ab.params["inputs_grid"]["points"] == MODES and ab.params["omega"] == [0.0]
    S = states.size
    lo, hi, ok = ab.boxes(np.arange(S))
    X = states.points()
    checked = 0
    for k, (mode,) in enumerate(MODES):
        succ = _flow(A, B * mode, X, TAU)
        for q in range(S):
            per_axis = _axis_points_within(states, succ[q])
            if any(tie for _, tie in per_axis):
                continue
            inside = all(sel.size and sel.min() >= 0 and sel.max() <= states.shape[ax] - 1
                         for ax, (sel, _) in enumerate(per_axis))
            assert ok[q, k] == inside, (q, k)
            if inside:
                assert [sel.min() for sel, _ in per_axis] == lo[q, k].tolist()
                assert [sel.max() for sel, _ in per_axis] == hi[q, k].tolist()
                checked += 1
    assert checked > S                      # most pairs stay inside X'


@settings(max_examples=25, deadline=None)
@given(a=st.floats(-2.0, -0.1), b=st.floats(0.2, 2.0), tau=st.floats(0.05, 0.5),
       modes=st.lists(st.integers(-8, 8), min_size=2, max_size=4, unique=True))
def test_scalar_mode_posts_match_the_closed_form(a, b, tau, modes):
    """1-D ẋ = a x + b u on random mode sets: each post is the grid points within η of the scalar closed
    form e^{aτ}x + (e^{aτ} − 1)/a · b u (no matrix exponential), every mode in the given order."""
    pts = [[m / 8] for m in modes]
    x, u = ca.SX.sym("x"), ca.SX.sym("u")
    s = ControlSystem("s1", x, u, ca.SX(0, 1), a * x + b * u, ([-1.0], [1.0]), inputs=pts)
    states = Grid.from_box(s.X.lower, s.X.upper, 0.05)
    ab = abstract(s, states, Grid.for_inputs(s, 0.0), tau=tau)
    lo, hi, ok = ab.boxes(np.arange(states.size))
    X = states.points()[:, 0]
    for k, (v,) in enumerate(pts):
        c = np.exp(a * tau) * X + np.expm1(a * tau) / a * b * v
        for q in range(states.size):
            (sel, tie), = _axis_points_within(states, np.array([c[q]]))
            if tie:
                continue
            inside = bool(sel.size) and sel.min() >= 0 and sel.max() <= states.shape[0] - 1
            assert ok[q, k] == inside
            if inside:
                assert (lo[q, k, 0], hi[q, k, 0]) == (sel.min(), sel.max())


def test_growth_posts_of_if_else_modes_contain_the_real_successors(rng):
    """Growth relation, f written with if_else (nonlinear path, Euler enclosure): for sampled real
    states of sampled cells, the exact successor under each mode lies in a cell of the stored post."""
    s = _if_else_modes()
    states = Grid.from_box(s.X.lower, s.X.upper, 0.08)
    tau = 0.1   # the a-priori enclosure of the τ-flow needs τ·sup|f| small on X' (‖A‖∞ = 3 here)
    ab = abstract(s, states, Grid.for_inputs(s, 0.0), tau=tau, options=AbstractionOptions(relation="growth"))
    assert ab.n_inputs == 2
    q = rng.choice(states.size, 300, replace=False)
    lo, hi, ok = ab.boxes(q)
    assert ok.mean() > 0.5
    centres = states.points(q)
    for k, (Am, c) in enumerate(((A1, C1), (A2, C2))):
        for _ in range(4):
            x0 = centres + rng.uniform(-1, 1, centres.shape) * states.eta * (1 - 1e-9)
            cell = np.rint((_flow(Am, c, x0, tau) - states.first) / states.spacing).astype(np.int64)
            good = ok[:, k]
            assert np.all(cell[good] >= lo[good, k]) and np.all(cell[good] <= hi[good, k])


def test_tuning_finite_inputs_omega_zero_and_k_inputs():
    """ω = 0 and |U| = K for a finite-input subsystem; η satisfies Cor. 1 at ω = 0 (recomputed), and
    the same model with a box U' of the same hull needs a positive ω and more inputs."""
    net = Network((_affine_modes(),), {}, {"sw": ReachAvoid(BoxSet([0.5, -0.5], [1.5, 0.5]),
                                                              BoxSet([-1.9, -1.9], [1.9, 1.9]))})
    cert = certify(net)
    assert cert["sw"].relation == "bisimulation"
    d = tune(cert, options=TuningOptions(tau_range=(0.3, 0.3)))
    assert d.omega[0] == 0.0 and d.sizes["sw"]["inputs"] == 3
    eb = eta_bound(cert.arrays(), net.names, net.edges(), tau=d.tau, epsilon=d.epsilon, omega=0.0,
                   coupling=d.coupling)
    assert 0 < d.eta[0] <= eb.eta[0] and d.eta[0] >= eb.eta[0] * (1 - 1e-6)
    assert eb.terms["sigma_u_omega"][0] == 0.0
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u")
    box = ControlSystem("sw", x, u, ca.SX(0, 1), ca.DM(A) @ x + ca.DM(B) * u[0], ([-2, -2], [2, 2]), ([-1.5], [1.5]))
    db = tune(certify(Network((box,), {}, dict(net.specs))),
              options=TuningOptions(tau_range=(0.3, 0.3)))
    assert db.omega[0] > 0 and db.sizes["sw"]["inputs"] > 3


def test_input_sets_enter_the_structural_key():
    """Identical dynamics with different mode sets are not merged into one group (nor one abstraction)."""
    a, b, c = _affine_modes(name="a"), _affine_modes(name="b"), _affine_modes([[-1.5], [1.5]], name="c")
    assert a.structural_key() == b.structural_key() != c.structural_key()
    spec = ReachAvoid(BoxSet([0.5, -0.5], [1.5, 0.5]), BoxSet([-1.9, -1.9], [1.9, 1.9]))
    cert = certify(Network((a, b, c), {}, {"a": spec, "b": spec, "c": spec}))
    g = _groups(cert)
    assert g[0] == g[1] != g[2]


def test_affine_modes_closed_loop_holds():
    net = Network((_affine_modes(),), {}, {"sw": ReachAvoid(BoxSet([0.5, -0.5], [1.5, 0.5]),
                                                              BoxSet([-1.9, -1.9], [1.9, 1.9]))})
    d = tune(certify(net), options=TuningOptions(tau_range=(0.3, 0.3)))
    ctrls = synthesize_network(net, d)
    loc = ctrls.locals[0]
    assert isinstance(loc.inputs, FiniteInputs) and loc.controller.domain_size > 0
    ch = loc.controller.choice[loc.controller.winning]
    assert ch.min() >= 0 and ch.max() <= 2 and np.unique(ch).size >= 2   # indices of the modes, several used
    cl = simulate(ctrls, runs=12)
    assert cl.ok, cl.status
    assert cl.static.ok, cl.static.status


# ---------------------------------------------------------------------------------------------------
def _converter(finite: bool) -> ControlSystem:
    sys.path.insert(0, str(ROOT))
    try:
        import benchmarks.general as bg
    finally:
        sys.path.remove(str(ROOT))
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u")
    f = ca.if_else(u[0] == 1, ca.DM(bg.A1) @ x + ca.DM(bg.B), ca.DM(bg.A2) @ x + ca.DM(bg.B))
    X = ([0.649, 4.949], [1.65, 5.95])
    if finite:
        return ControlSystem("dcdc", x, u, ca.SX(0, 1), f, X, inputs=[[1], [2]])
    return ControlSystem("dcdc", x, u, ca.SX(0, 1), f, X, ([1], [2]))


def _brute_force_safety(ab, safe: np.ndarray, allowed: np.ndarray) -> np.ndarray:
    """Greatest fixed point W = {x ∈ safe : ∃u allowed, post valid, every post cell in W}, enumerating
    every post cell explicitly (independent of the synthesis kernels)."""
    lo, hi, ok = ab.boxes(np.arange(ab.n_states))
    ok &= allowed
    width = np.where(ok[..., None], hi - lo + 1, 1)
    wmax = width.reshape(-1, width.shape[-1]).max(axis=0)
    offs = np.stack(np.meshgrid(*[np.arange(w) for w in wmax], indexing="ij"), -1).reshape(-1, len(wmax))
    cells = lo[:, :, None, :] + offs[None, None]
    used = np.all(offs[None, None] < width[:, :, None, :], axis=-1)
    flat = np.ravel_multi_index(tuple(np.moveaxis(np.clip(cells, 0, np.array(ab.states.shape) - 1), -1, 0)),
                                ab.states.shape)
    W = safe.copy()
    while True:
        new = W & (ok & np.all(~used | W[flat], axis=-1)).any(axis=1)
        if np.array_equal(new, W):
            return W
        W = new


@pytest.mark.parametrize("pairs", [60_000, pytest.param(600_000, marks=pytest.mark.slow)])
def test_dcdc_modes_vs_box_inputs_and_brute_force(pairs):
    """The DC-DC converter as ``inputs=[[1], [2]]`` (growth relation, no certificate): the same grid
    as the box model restricted to the two box points (growth_inputs=2), an identical winning domain,
    equal to a brute-force safety fixed point."""
    S = BoxSet([1.15, 5.45], [1.55, 5.85])
    out = {}
    for finite in (True, False):
        net = Network((_converter(finite),), {}, {"dcdc": ReachAvoid(S, S)})
        cert = certify(net)
        assert cert["dcdc"].relation == "growth"
        opts = TuningOptions(growth_pairs=pairs, tau_range=(0.5, 0.5), **({} if finite else {"growth_inputs": 2}))
        d = tune(cert, options=opts)
        ctrls = synthesize_network(net, d)
        out[finite] = (d, ctrls)
    (df, cf), (db, cb) = out[True], out[False]
    assert df.omega[0] == 0.0 and df.sizes["dcdc"]["inputs"] == 2
    assert df.eta[0] == db.eta[0] and df.tau == db.tau
    lf, lb = cf.locals[0], cb.locals[0]
    np.testing.assert_array_equal(lf.inputs.points(), lb.inputs.points())     # {1, 2} both ways
    assert np.array_equal(lf.abstraction.lo, lb.abstraction.lo) and np.array_equal(lf.abstraction.hi, lb.abstraction.hi)
    assert np.array_equal(lf.controller.invariant, lb.controller.invariant)
    W = _brute_force_safety(lf.abstraction, lf.abstract_spec.safe, lf.allowed)
    assert np.array_equal(W, lf.controller.invariant) and W.sum() > 0.5 * lf.abstract_spec.safe.sum()
    # (its closed loop on the real ODE: test_cli_run_switched_converter_end_to_end)


# ---------------------------------------------------------------------------------------------------
MODEL = '''
import casadi as ca
import numpy as np
from designer import BoxSet, ControlSystem, Network, ReachAvoid

XC, XL, RC, RL, R0, VS = 70.0, 3.0, 0.005, 0.05, 1.0, 1.0
A1 = np.array([[-RL / XL, 0.0], [0.0, -1 / XC / (R0 + RC)]])
A2 = np.array([[-(RL + R0 * RC / (R0 + RC)) / XL, -R0 / (R0 + RC) / XL / 5],
               [5 * R0 / (R0 + RC) / XC, -1 / XC / (R0 + RC)]])
B = np.array([VS / XL, 0.0])


def net():
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u")
    f = ca.if_else(u[0] == 1, ca.DM(A1) @ x + ca.DM(B), ca.DM(A2) @ x + ca.DM(B))
    s = ControlSystem("dcdc", x, u, ca.SX(0, 1), f, ([0.649, 4.949], [1.65, 5.95]), inputs=[[1], [2]],
                      state_names=("i_L", "v_C/5"), input_names=("mode",))
    S = BoxSet([1.15, 5.45], [1.55, 5.85])
    return Network((s,), {}, {"dcdc": ReachAvoid(S, S)})
'''


def test_cli_run_switched_converter_end_to_end(tmp_path, monkeypatch):
    """`dbsynth run` on a model file with a mode set: growth relation chosen automatically, the
    specs hold, the saved controller records the two modes."""
    (tmp_path / "converter.py").write_text(MODEL)
    (tmp_path / "fast.toml").write_text("runs = 4\n\n[tuning]\ngrowth_pairs = 60000\ntau_range = [0.5, 0.5]\n")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("DBSYNTH_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv("DBSYNTH_LOG_DIR", str(tmp_path / "logs"))
    from models import run_cli

    rc, out, err = run_cli(["run", "converter.py:net", "--out", str(tmp_path / "out"), "--config", "fast.toml",
                            "--relation", "auto"])
    assert rc == 0, err
    assert "all specs hold" in out and "growth: no quadratic δ-ISS certificate" in out
    c = load_controller(tmp_path / "out" / "controllers" / "dcdc.npz")
    assert c.params["inputs_grid"]["points"] == [[1.0], [2.0]] and c.n_inputs == 2
    rep = json.loads((tmp_path / "out" / "report.json").read_text())
    assert rep["design"]["subsystems"]["dcdc"]["omega"] == 0.0 and rep["meta"]["relation"] == "auto"
