"""Certificates, bounds and small gain: paper reproduction and falsification by sampling."""

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from models import pendulum_network

from designer import (
    Box,
    CertificateNotFound,
    CertifyOptions,
    ControlSystem,
    Network,
    cascade,
    certify,
    eta_bound,
)

PAPER_PSI = {"s1": 4.7405, "s2": 3.3541}


def _paper_cert(N=3):
    net = cascade(N)
    opts = CertifyOptions(norm="paper", P={n: 5 * np.eye(2) for n in net.names}, c_alpha=1.0)
    return net, certify(net, options=opts)


def test_paper_table1_constants():
    net, cert = _paper_cert()
    for name, sd in (("s1_2", 0.3162), ("s2_2", 0.6708)):
        c = cert[name].certificate
        for v in (c.alpha_lo, c.alpha_hi, c.gamma, c.sigma_u):
            assert v == pytest.approx(2.2361, abs=1e-4)
        assert c.sigma_d == pytest.approx(sd, abs=1e-4)
        assert c.lam == pytest.approx(1.0, abs=1e-9)


def test_paper_eta_and_rho():
    net, cert = _paper_cert()
    assert cert.smallgain.rho == pytest.approx(0.4606, abs=5e-5)
    ar = cert.arrays()
    ar["psi_paper"] = np.array([PAPER_PSI[n[:2]] for n in net.names])
    eb = eta_bound(ar, net.names, net.edges(), tau=0.1, epsilon=0.7, omega=0.1, intersample="paper",
                   psi_key="psi_paper", norm="paper")
    assert eb.eta[net.index("s1_2")] == pytest.approx(0.0236, abs=5e-4)
    assert eb.eta[net.index("s2_2")] == pytest.approx(0.0228, abs=5e-4)


def test_sound_values_differ_from_paper_as_documented():
    """Sound ψ (sup over X'×U'×W') exceeds Table I's, and the sound ∞-norm η is several times smaller."""
    net, cert = _paper_cert()
    assert cert["s1_2"].psi.upper > PAPER_PSI["s1"] and cert["s2_2"].psi.upper > PAPER_PSI["s2"]
    sound = certify(net)
    ar = sound.arrays()
    eb = eta_bound(ar, net.names, net.edges(), tau=0.1, epsilon=0.7, omega=0.1, intersample="paper", psi_key="psi")
    assert eb.eta[net.index("s2_2")] < 0.0228 / 3
    # the ∞-norm constants of P = I (the SDP's optimum for this A, up to scale)
    c = sound["s1_2"].certificate
    assert c.lam == pytest.approx(1.0, abs=1e-3)
    assert c.alpha_hi / c.alpha_lo == pytest.approx(np.sqrt(2), rel=1e-3)


def _falsify_lyapunov(system, W, cert, rng, k=100_000):
    """Sample (x, x', u, u', w, w') and check V̇ ≤ −λV + σ_u‖Δu‖∞ + σ_d‖Δw‖∞ (tol 1e-9)."""
    c = cert.certificate
    X = system.X.sample(rng, k)
    Xp = system.X.sample(rng, k)
    near = rng.random(k) < 0.5  # half the pairs close together: the ratio terms matter most there
    Xp[near] = np.clip(X[near] + 1e-3 * rng.standard_normal((near.sum(), system.n)), system.X.lower, system.X.upper)
    U, Up = system.U.sample(rng, k), system.U.sample(rng, k)
    Wv, Wp = W.sample(rng, k), W.sample(rng, k)
    e = X - Xp
    V = c.V(X, Xp)
    df = system.fn_batch(X, U, Wv) - system.fn_batch(Xp, Up, Wp)
    ok = V > 0
    Vdot = np.einsum("ki,ij,kj->k", e[ok], c.P, df[ok]) / V[ok]
    rhs = (-c.lam * V[ok] + c.sigma_u * np.abs(U - Up).max(1)[ok]
           + c.sigma_d * (np.abs(Wv - Wp).max(1)[ok] if system.p else 0))
    worst = float(np.max(Vdot - rhs))
    assert worst <= 1e-9, f"δ-ISS inequality violated by {worst}"
    return worst


def _linear3(rng, coupling=0.3):
    A = -1.5 * np.eye(3) + 0.6 * rng.standard_normal((3, 3))
    while np.max(np.linalg.eigvals(A).real) > -0.3:
        A = -1.5 * np.eye(3) + 0.6 * rng.standard_normal((3, 3))
    B = rng.standard_normal((3, 1))
    E = coupling * rng.standard_normal((3, 2))
    x, u, w = ca.SX.sym("xa", 3), ca.SX.sym("ua"), ca.SX.sym("wa", 2)
    a = ControlSystem("lin3", x, u, w, ca.DM(A) @ x + ca.DM(B) @ u + ca.DM(E) @ w,
                      Box(-np.ones(3), np.ones(3)), Box([-1], [1]))
    y, v = ca.SX.sym("yb", 2), ca.SX.sym("vb")
    b = ControlSystem("nb", y, v, ca.SX.sym("wb", 0), ca.vertcat(-y[0] + v, -2 * y[1] + y[0]),
                      Box([-2, -2], [2, 2]), Box([-1], [1]))
    return A, Network((a, b), {"lin3": (("nb", 0), ("nb", 1))})


def test_sdp_linear_falsification(rng):
    A, net = _linear3(rng)
    cert = certify(net)
    s = cert["lin3"]
    abscissa = -np.max(np.linalg.eigvals(A).real)
    # the bisection reaches the spectral abscissa; the kept P may trade λ for conditioning (λ·α/γ)
    assert 0.99 * abscissa <= s.certificate.stats["lambda_max"] <= abscissa + 1e-9
    assert 0 < s.certificate.lam <= abscissa + 1e-9
    _falsify_lyapunov(net["lin3"], net.W("lin3"), s, rng)
    # χ is exact for affine f: equal to the sampled max over vertices
    assert s.chi.upper == pytest.approx(s.chi.sampled, rel=1e-9)
    assert s.psi_cw.upper <= s.psi.upper + 1e-12


def _pendulum():
    return pendulum_network()


def test_sdp_nonlinear_falsification(rng):
    net = _pendulum()
    cert = certify(net)
    s = cert["pend"]
    assert not s.enclosure.exact and s.certificate.lam > 0
    _falsify_lyapunov(net["pend"], net.W("pend"), s, rng)


def test_reported_suprema_dominate_independent_samples(rng):
    """χ, per-component rates and ψ: proven upper ≥ an independent 10⁵-sample max, and within 1.25×."""
    net = _pendulum()
    cert = certify(net)
    for name in net.names:
        s, sysm, W = cert[name], net[name], net.W(name)
        k = 100_000
        vals = np.abs(sysm.fn_batch(sysm.X.sample(rng, k), sysm.U.sample(rng, k), W.sample(rng, k)))
        samp = vals.max(0)
        for b, m in zip(s.rates, samp):
            assert b.upper >= m and b.upper <= 1.25 * m + 1e-12
        assert s.chi.upper >= samp.max()
    # ψ of pend: σ_d · sup|ż_1| of the driver, sampled independently
    drv = net["drv"]
    r = np.abs(drv.fn_batch(drv.X.sample(rng, 100_000), drv.U.sample(rng, 100_000))[:, 1]).max()
    psi = cert["pend"].psi
    assert psi.upper >= cert["pend"].certificate.sigma_d * r
    assert psi.upper <= 1.25 * cert["pend"].certificate.sigma_d * r


def test_unstable_subsystem_names_best_lambda():
    x, u = ca.SX.sym("xu", 2), ca.SX.sym("uu")
    s = ControlSystem("pump_3", x, u, ca.SX.sym("wu", 0), ca.vertcat(0.21 * x[0] + x[1], -x[1] + u),
                      Box([-1, -1], [1, 1]), Box([-1], [1]))
    with pytest.raises(CertificateNotFound, match=r"'pump_3'.*best λ = -0\.21") as exc:
        certify(Network((s,), {}), options=CertifyOptions(relation="bisimulation"))
    assert exc.value.best_lambda == pytest.approx(-0.21, abs=1e-3)
    # the default ('auto') gives it the growth-bound relation instead, with the same λ as the reason
    sc = certify(Network((s,), {}))["pump_3"]
    assert sc.relation == "growth" and sc.certificate is None
    assert sc.best_lambda == pytest.approx(-0.21, abs=1e-3) and sc.reason.endswith("best λ = −0.21")


def test_strong_coupling_fails_small_gain_naming_rows():
    net = cascade(3, coupling=12.0)
    cert = certify(net)
    sg = cert.smallgain
    assert not sg.ok and sg.rho >= 1
    assert set(sg.failing) == set(net.names)  # each pair's feedback loop is its own SCC
    assert "s1_2" in sg.status and "weaken the coupling" in sg.status


def test_identical_subsystems_cached():
    cert = certify(cascade(20))
    assert cert.stats["distinct"] == 3 and cert.stats["subsystems"] == 40


@pytest.mark.slow
def test_certificate_inequality_million_samples(rng):
    """Slow: the δ-ISS inequality of the SDP certificates at 10⁶ samples each (linear and nonlinear)."""
    _, net = _linear3(rng)
    cert = certify(net)
    _falsify_lyapunov(net["lin3"], net.W("lin3"), cert["lin3"], rng, k=1_000_000)
    pend = _pendulum()
    cp = certify(pend)
    _falsify_lyapunov(pend["pend"], pend.W("pend"), cp["pend"], rng, k=1_000_000)


# --- issue 8 §5: which relation each subsystem gets -------------------------------------------------
def _lin1(name, a, coupled=False):
    x, u = ca.SX.sym(f"x{name}"), ca.SX.sym(f"u{name}")
    w = ca.SX.sym(f"w{name}") if coupled else ca.SX(0, 1)
    return ControlSystem(name, x, u, w, a * x + u + (0.3 * w if coupled else 0), Box([-1], [1]), Box([-1], [1]))


def test_relation_option_validated():
    with pytest.raises(ValueError, match="CertifyOptions.relation.*'auto', 'bisimulation' or 'growth'.*'bisim'"):
        CertifyOptions(relation="bisim")


@settings(max_examples=8, deadline=None)
@given(a=st.floats(-2.0, 2.0).filter(lambda v: abs(v) > 0.05))
def test_auto_relation_matches_the_closed_form_decay_rate(a):
    """ẋ = a·x + u: the best quadratic λ is −a exactly (1-D), so 'auto' certifies iff a < 0, and a growth
    subsystem records λ = −a as its reason."""
    sc = certify(Network((_lin1("p", a),), {}))["p"]
    if a < 0:
        assert sc.relation == "bisimulation" and sc.certificate.lam == pytest.approx(-a, rel=1e-3)
    else:
        assert sc.relation == "growth" and sc.certificate is None
        assert sc.best_lambda == pytest.approx(-a, abs=1e-3) and "best λ = −" in sc.reason


def test_small_gain_over_certified_subsystems_only():
    """A growth subsystem's row and edges leave Thm. 3: the test equals the one of the certified
    subnetwork alone (computed independently on that subnetwork)."""
    g, b, c = _lin1("g", 0.4, True), _lin1("b", -1.0, True), _lin1("c", -2.0, True)
    net = Network((g, b, c), {"g": (("b", 0),), "b": (("g", 0),), "c": (("b", 0),)})
    cert = certify(net)
    assert cert.relations == ("growth", "bisimulation", "bisimulation")
    sg = cert.smallgain
    assert sg.names == ("b", "c") and sg.ok
    # the certified subnetwork on its own: c listens to b; b's coupling to g is gone
    sub = Network((_lin1("b", -1.0, False), _lin1("c", -2.0, True)), {"c": (("b", 0),)})
    ref = certify(sub).smallgain
    assert sg.rho == pytest.approx(ref.rho, abs=1e-12) and sg.B.nnz == ref.B.nnz == 1
    assert "growth-bound relation for g" in cert.status
    d = cert.to_dict()["subsystems"]
    assert [x["relation"] for x in d] == ["growth", "bisimulation", "bisimulation"]
    row = cert.table().splitlines()[2]
    assert "growth" in row
    # no certificate: α, ᾱ, σ_u, σ_d and the coupling bounds ψ, ψ_cw (defined through V) are "—", not 0
    assert row.split("growth")[0].count("—") == 6, row


def test_forced_growth_and_forced_bisimulation():
    net = cascade(1)
    forced = certify(net, options=CertifyOptions(relation="growth"))
    assert all(s.relation == "growth" and s.certificate is None for s in forced.subsystems)
    assert forced.smallgain.ok and forced.smallgain.names == ()
    assert forced.arrays()["lam"].shape == (len(net),) and np.isnan(forced.arrays()["lam"]).all()
    assert all("forced" in s.reason for s in forced.subsystems)
    normal = certify(net, options=CertifyOptions(relation="bisimulation"))
    assert all(s.relation == "bisimulation" for s in normal.subsystems)


def test_tuning_of_growth_subsystems():
    """No ε and no Cor. 1: η from the size target, refined for the target's room, coarsened for the
    memory budget (or refused naming both); the design is robust; the table shows the relation."""
    from designer import BoxSet, DesignInfeasible, ReachAvoid, TuningOptions, tune

    g = _lin1("g", 0.5)
    wide = ReachAvoid(BoxSet([-0.8], [0.8]), BoxSet([-1], [1]))
    d = tune(certify(Network((g,), {}, {"g": wide})), options=TuningOptions(growth_pairs=11 * 500))
    n_in = d.sizes["g"]["inputs"]
    assert n_in == 11 and d.sizes["g"]["states"] == pytest.approx(500, rel=0.05)
    assert d.epsilon[0] == d.eta[0] and d.relations == ("growth",)
    narrow = ReachAvoid(BoxSet([-0.01], [0.01]), BoxSet([-1], [1]))
    cert_n = certify(Network((g,), {}, {"g": narrow}))
    d2 = tune(cert_n, options=TuningOptions(growth_pairs=11 * 50))    # the size target alone: η = 0.02
    assert d2.eta[0] <= 0.5 * 0.01 * (1 + 1e-12) and "inradius" in d2.binding["g"]
    with pytest.raises(DesignInfeasible, match="'g' \\(growth-bound relation\\).*memory_budget"):
        tune(cert_n, options=TuningOptions(growth_pairs=11 * 50, memory_budget=1 << 14))
    coarse = tune(certify(Network((g,), {}, {"g": wide})), options=TuningOptions(growth_pairs=10**6,
                                                                               memory_budget=1 << 16))
    assert coarse.sizes["g"]["bytes"] <= 1 << 16 and "memory" in coarse.binding["g"]
    row = [ln for ln in d.table().splitlines() if ln.strip().startswith("g ")][0]
    assert "growth" in row and "—" in row
    # the default size target on one axis: at most growth_cells_per_axis cells (was 190,651 for a 1-D lag)
    dflt = tune(certify(Network((g,), {}, {"g": wide})))
    assert dflt.sizes["g"]["states"] <= 1024 + 1 and "cells per axis" in dflt.binding["g"]
    assert dflt.eta[0] == pytest.approx(2.0 / (2 * 1024))
    few = tune(certify(Network((g,), {}, {"g": wide})), options=TuningOptions(growth_cells_per_axis=100))
    assert few.sizes["g"]["states"] <= 101
    # ... and the target's room still refines it
    fine = tune(cert_n, options=TuningOptions(growth_cells_per_axis=10))
    assert fine.eta[0] <= 0.5 * 0.01 * (1 + 1e-12) and "inradius" in fine.binding["g"]
    assert d.to_dict()["subsystems"]["g"]["relation"] == "growth"
