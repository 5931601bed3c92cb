"""Certificates, bounds and small gain: paper reproduction and falsification by sampling."""

import casadi as ca
import numpy as np
import pytest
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
