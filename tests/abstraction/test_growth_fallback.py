"""Issue 8 §5: subsystems without a δ-ISS certificate get the growth-bound (feedback-refinement) relation.

End to end (certify → tune → abstract → synthesize → simulate → static check → report/CLI) on an
open-loop unstable plant alone and coupled to a certified neighbour, and on the SCOTS DC-DC boost
converter (no common quadratic certificate).  Independent computations: a brute-force safety fixed
point on the same growth abstraction (explicit post cells, no summed-area tables or worklists), and
a falsification on the real ODE (RK4 at fine steps, random neighbour signals in X′) of the feedback
refinement: the successor's cell is in the stored post, dense time stays safe.
"""

from __future__ import annotations

import sys
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from models import rk4, run_cli

from abstraction.closedloop import simulate, synthesize_network
from abstraction.pipeline import RunOptions, run
from abstraction.verification import falsify, static_check
from designer import Box, BoxSet, ControlSystem, Network, ReachAvoid, TuningOptions, certify, tune

ROOT = Path(__file__).resolve().parents[2]


def _unstable(name="unst", w=False, a=0.5):
    """ẋ = a·x + u (+ 0.2·w): open-loop unstable, no δ-ISS certificate (best λ = −a)."""
    x, u = ca.SX.sym(f"x{name}"), ca.SX.sym(f"u{name}")
    ws = ca.SX.sym(f"w{name}") if w else ca.SX(0, 1)
    f = a * x + u + (0.2 * ws if w else 0)
    return ControlSystem(name, x, u, ws, f, Box([-2.0], [2.0]), Box([-1.5], [1.5]))


def _stable(name="stab"):
    x, u, w = ca.SX.sym(f"x{name}"), ca.SX.sym(f"u{name}"), ca.SX.sym(f"w{name}")
    return ControlSystem(name, x, u, w, -x + u + 0.2 * w, Box([-2.0], [2.0]), Box([-1.5], [1.5]))


def _single():
    s = _unstable()
    return Network((s,), {}, {"unst": ReachAvoid(BoxSet([-0.3], [0.3]), BoxSet([-1.8], [1.8]))})


def _mixed():
    a, b = _unstable("a", w=True), _stable("b")
    specs = {"a": ReachAvoid(BoxSet([0.2], [0.7]), BoxSet([-1.8], [1.8])),
             "b": ReachAvoid(BoxSet([-0.8], [0.0]), BoxSet([-1.9], [1.9]))}
    return Network((a, b), {"a": (("b", 0),), "b": (("a", 0),)}, specs)


SMALL = TuningOptions(growth_pairs=20_000)


@pytest.fixture(scope="module")
def mixed_run():
    return run(_mixed(), options=RunOptions(runs=40, tuning=SMALL))


# ---------------------------------------------------------------------------------------------------
def test_single_unstable_system_end_to_end():
    res = run(_single(), options=RunOptions(runs=40, tuning=SMALL))
    sc = res.certification["unst"]
    assert sc.relation == "growth" and sc.certificate is None
    assert sc.best_lambda == pytest.approx(-0.5, abs=1e-3)
    d = res.design
    assert d.relations == ("growth",) and d.coupling == "robust"
    assert d.epsilon[0] == d.eta[0]                    # the relation is the cell: ε := η
    assert d.eta[0] <= 0.5 * 0.3 + 1e-12               # η within the target's inradius share
    assert "growth" in d.table() and "—" in d.table()
    loc = res.controllers.locals[0]
    assert loc.relation == "growth" and loc.abstraction.relation == "growth"
    cl = res.closed_loop
    assert cl.ok, cl.status
    assert "max ‖x − x̂‖∞/η = " in cl.status and "V/(αε)" not in cl.status   # the growth relation's own ratio
    assert cl.static is not None and cl.static.ok and cl.static.pairs_checked > 0
    assert cl.max_relation_ratio <= 1.0                # every real state lay in its cell
    assert cl.stats["relations"] == {"unst": "growth"}
    # the winning domain is a real part of the safe set (an unstable plant: not all of it)
    assert 0.5 * loc.abstract_spec.safe.sum() < loc.controller.domain_size <= loc.abstract_spec.safe.sum()


def test_mixed_network_certified_and_growth(mixed_run):
    res = mixed_run
    cert = res.certification
    assert cert.relations == ("growth", "bisimulation")
    assert cert["b"].certificate is not None and cert["b"].certificate.lam > 0
    # the small-gain test runs over the certified subsystem only (no edge a–b in it)
    assert cert.smallgain.names == ("b",) and cert.smallgain.ok and cert.smallgain.B.nnz == 0
    d = res.design
    assert d.coupling == "robust" and "forced" in d.status
    assert d.stats["alternatives"].keys() == {"robust"}
    # the reported total counts the growth subsystem too (the program's objective covers "b" only)
    assert d.stats["alternatives"]["robust"] > d.sizes["a"]["transitions"] > 0
    assert d.stats["alternatives"]["robust"] > d.stats["objective_transitions"]
    cl = res.closed_loop
    assert cl.ok, cl.status
    assert cl.static.ok, cl.static.status
    by = {sc.name: sc for sc in cl.static.subsystems}
    assert by["a"].relation_ratio is None and "feedback refinement" in by["a"].methods["relation"]
    assert by["b"].relation_ratio is not None and by["b"].relation_ratio <= 1
    assert "|Φ(t)|η" in by["a"].methods["tubes"]


def test_grid_coupling_refused_with_a_growth_subsystem():
    cert = certify(_mixed())
    with pytest.raises(Exception, match="coupling='grid'.*'a'.*growth-bound"):
        tune(cert, options=TuningOptions(coupling="grid", growth_pairs=20_000))


def _cell_of(grid, x):
    return np.clip(np.rint((x - grid.first) / grid.spacing).astype(np.int64), 0, np.array(grid.shape) - 1)


def test_falsify_feedback_refinement_on_the_real_ode(mixed_run):
    """Random real states in domain cells of the growth subsystem, random piecewise-constant neighbour
    signals in its X′, RK4 with 400 steps per period: the successor's cell lies in the stored post and
    every dense-time state is safe (the sampled guarantee of the growth relation)."""
    ctrls = mixed_run.controllers
    net, tau = ctrls.network, ctrls.design.tau
    loc = ctrls.locals[net.index("a")]
    sysm, grid, ctrl = net["a"], loc.grid, loc.controller
    rng = np.random.default_rng(7)
    k = 4000
    win = np.flatnonzero(ctrl.winning)
    s = win[rng.integers(0, win.size, k)]
    ui = np.where(loc.abstract_spec.target[s] & ctrl.invariant[s], ctrl.safe_choice[s], ctrl.choice[s])
    assert np.all(ui >= 0)
    xh = grid.points(s)
    vert = rng.random(k) < 0.5                       # half on the cell's vertices, half inside
    off = np.where(vert[:, None], np.sign(rng.standard_normal((k, 1))), rng.uniform(-1, 1, (k, 1)))
    x = xh + off * grid.eta * (1 - 1e-12)
    U = loc.inputs.points(ui)
    W = net.W("a")
    levels = W.lower + (W.upper - W.lower) * rng.random((k, 5, 1))          # 5 pieces per period
    levels[: k // 2] = np.where(rng.random((k // 2, 5, 1)) < 0.5, W.lower, W.upper)   # bang-bang half

    def w_of_t(t):
        return levels[:, min(int(t / tau * 5), 4)]

    safe = loc.spec.safe & BoxSet(sysm.X.lower, sysm.X.upper)
    steps, h = 400, tau / 400
    X = x.copy()
    unsafe = ~safe.contains(X)
    for j in range(steps):        # one RK4 step at a time so that every dense-time state is checked
        X = rk4(sysm, X, U, lambda t, j=j: w_of_t(j * h + t), h, steps=1)
        unsafe |= ~safe.contains(X)
    assert not unsafe.any()
    lo, hi, ok = loc.abstraction.post_box(s, ui)
    assert ok.all()
    cell = _cell_of(grid, X)
    assert np.all(np.abs(X - grid.points(grid.flat_index(cell))) <= grid.eta * (1 + 1e-9))   # in a grid cell
    inside = np.all((cell >= lo) & (cell <= hi), axis=1)
    assert inside.all(), f"{(~inside).sum()} successors outside the stored post"
    # and the library's own falsifier agrees on both relations
    fz = falsify(ctrls, samples=5000, seed=3)
    assert fz.ok, fz.status


def test_simulation_catches_a_broken_growth_bound(mixed_run):
    """Mutation: shrink the growth subsystem's stored posts to the centre's cell; the closed loop and
    the static check must both report it (the checks have teeth)."""
    from dataclasses import replace

    ctrls = mixed_run.controllers
    i = ctrls.network.index("a")
    loc = ctrls.locals[i]
    ab = loc.abstraction
    mid = ((ab.lo.astype(np.int64) + ab.hi) // 2).astype(ab.lo.dtype)
    bad_ab = replace(ab, lo=mid, hi=mid.copy())
    bad = replace(loc, abstraction=bad_ab)
    locs = tuple(bad if j == i else lc for j, lc in enumerate(ctrls.locals))
    mutated = replace(ctrls, locals=locs)
    st = static_check(mutated)
    assert not st.ok and any(sc.failed["post too small"] for sc in st.subsystems if sc.name == "a")
    cl = simulate(mutated, runs=24, static=False)
    assert cl.relation_violations > 0


# ---------------------------------------------------------------------------------------------------
def _converter():
    sys.path.insert(0, str(ROOT))
    try:
        from benchmarks.general import converter
    finally:
        sys.path.remove(str(ROOT))
    return converter()


def _brute_force_safety(ab, safe: np.ndarray, allowed: np.ndarray) -> np.ndarray:
    """Greatest fixed point W = {x ∈ safe : ∃u allowed, post valid, every post cell in W}, by explicit
    enumeration of every post cell (independent of the synthesis kernels)."""
    S = ab.n_states
    lo, hi, ok = ab.boxes(np.arange(S))
    ok &= allowed
    width = np.where(ok[..., None], hi - lo + 1, 1)
    wmax = width.reshape(-1, width.shape[-1]).max(axis=0)
    offs = np.stack(np.meshgrid(*[np.arange(w) for w in wmax], indexing="ij"), -1).reshape(-1, len(wmax))
    cells = lo[:, :, None, :] + offs[None, None]                         # (S, M, C, n)
    used = np.all(offs[None, None] < width[:, :, None, :], axis=-1)      # (S, M, C)
    flat = np.ravel_multi_index(tuple(np.moveaxis(np.clip(cells, 0, np.array(ab.states.shape) - 1), -1, 0)),
                                ab.states.shape)
    W = safe.copy()
    while True:
        good = ok & np.all(~used | W[flat], axis=-1)                    # (S, M)
        new = W & good.any(axis=1)
        if np.array_equal(new, W):
            return W
        W = new


@pytest.mark.parametrize("pairs", [60_000, pytest.param(800_000, marks=pytest.mark.slow)])
def test_dcdc_converter_growth_fallback_vs_brute_force(pairs):
    """The SCOTS DC-DC boost converter (switched affine, CasADi if_else; no common quadratic
    certificate) gets the growth relation; its safety domain on a small grid equals an independent
    brute-force fixed point on the same abstraction, and the closed loop holds."""
    s = _converter()
    S = BoxSet([1.15, 5.45], [1.55, 5.85])
    net = Network((s,), {}, {"dcdc": ReachAvoid(S, S)})
    cert = certify(net)
    sc = cert["dcdc"]
    assert sc.relation == "growth" and sc.best_lambda < 0
    assert sc.reason.startswith("growth: no quadratic δ-ISS certificate, best λ = −0.03")
    d = tune(cert, options=TuningOptions(growth_pairs=pairs, growth_inputs=2, tau_range=(0.5, 0.5)))
    assert d.tau == 0.5 and d.relations == ("growth",)
    ctrls = synthesize_network(net, d)
    loc = ctrls.locals[0]
    assert loc.inputs.size == 2 and loc.abstraction.relation == "growth"
    W = _brute_force_safety(loc.abstraction, loc.abstract_spec.safe, loc.allowed)
    assert W.sum() > 0.5 * loc.abstract_spec.safe.sum()
    assert np.array_equal(W, loc.controller.invariant)
    assert loc.controller.domain_size == int(W.sum())
    cl = simulate(ctrls, runs=8)
    assert cl.ok, cl.status
    assert cl.static.ok, cl.static.status


# ---------------------------------------------------------------------------------------------------
MODEL = '''
import casadi as ca
from designer import Box, BoxSet, ControlSystem, Network, ReachAvoid


def net():
    x, u = ca.SX.sym("x"), ca.SX.sym("u")
    s = ControlSystem("unst", x, u, ca.SX(0, 1), 0.5 * x + u, Box([-2.0], [2.0]), Box([-1.5], [1.5]))
    return Network((s,), {}, {"unst": ReachAvoid(BoxSet([-0.3], [0.3]), BoxSet([-1.8], [1.8]))})
'''


def test_cli_run_on_an_uncertified_model(tmp_path, monkeypatch):
    (tmp_path / "plant.py").write_text(MODEL)
    (tmp_path / "fast.toml").write_text("runs = 24\n\n[tuning]\ngrowth_pairs = 20000\n\n[certify]\n"
                                        'relation = "auto"\n')
    monkeypatch.chdir(tmp_path)
    rc, text, err = run_cli(["run", "plant.py:net", "--out", str(tmp_path / "out"), "--config", "fast.toml"])
    assert rc == 0, err
    assert "growth: no quadratic δ-ISS certificate, best λ = −0.5" in text
    assert "all specs hold" in text
    report = (tmp_path / "out" / "report.md").read_text()
    assert "| unst | growth | growth: no quadratic δ-ISS certificate, best λ = −0.5 |" in report
    assert "| subsystem | relation | states |" in report


def _weakly_stable():
    """ẋ = −0.002·x + u + 0.2·w: δ-ISS (λ = 0.002), so it is certified, but λαε is far below σ_u·ω for
    any input grid the tuner may take: no τ admits η > 0 for its bisimulation (Cor. 1)."""
    x, u, w = ca.SX.sym("xw"), ca.SX.sym("uw"), ca.SX.sym("ww")
    return ControlSystem("weak", x, u, w, -0.002 * x + u + 0.2 * w, Box([-2.0], [2.0]), Box([-1.5], [1.5]))


def test_auto_relation_moves_a_subsystem_without_bisimulation_room_to_growth():
    """A user's trial: damped pendulums whose bisimulation had no room made `--relation auto` fail with
    "no τ … admits η > 0 … or give 'p4' the growth-bound relation".  With 'auto' the named subsystem now
    takes the growth relation (the rest keeps its certificates) and the run holds every spec; with
    'bisimulation' the same network is refused with that line."""
    from abstraction.pipeline import design_network
    from designer import CertifyOptions
    from designer.tuning import DesignInfeasible

    a, b = _weakly_stable(), _stable("b")
    net = Network((a, b), {"weak": (("b", 0),), "b": (("weak", 0),)},
                  {"weak": ReachAvoid(BoxSet([0.2], [0.7]), BoxSet([-1.8], [1.8])),
                   "b": ReachAvoid(BoxSet([-0.8], [0.0]), BoxSet([-1.9], [1.9]))})
    with pytest.raises(DesignInfeasible, match=r"admits η > 0: subsystem 'weak'") as info:
        design_network(net, options=RunOptions(tuning=SMALL, certify=CertifyOptions(relation="bisimulation")))
    assert info.value.culprits == ("weak",)
    res = run(net, options=RunOptions(runs=40, tuning=SMALL))
    cert = res.certification
    assert cert["weak"].growth and cert["weak"].reason.startswith("growth: no τ admits η > 0")
    assert not cert["b"].growth and cert["b"].certificate is not None
    assert any("'weak' moved to the growth-bound relation" in line for line in res.log)
    assert res.closed_loop.ok
