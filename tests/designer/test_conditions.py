"""Cor. 1 η bound: closed forms, and a falsification of Thm. 2's one-step inequality on the real ODE."""

import numpy as np
import pytest
from scipy.integrate import quad
from scipy.linalg import expm

from designer import cascade, certify, eta_bound, intersample_factor, neighbour_norm


@pytest.mark.parametrize("lam,tau", [(1.0, 0.1), (0.3, 0.7), (2.5, 0.05), (1e-6, 0.2)])
def test_intersample_factor_matches_quadrature(lam, tau):
    integ = quad(lambda t: t * np.exp(-lam * (tau - t)), 0, tau)[0]
    assert intersample_factor(lam, tau, "integrated") == pytest.approx(integ, rel=1e-9)
    g = quad(lambda t: np.exp(-lam * (tau - t)), 0, tau)[0]
    assert intersample_factor(lam, tau, "paper") == pytest.approx(g * tau, rel=1e-9)
    assert integ <= g * tau  # the integrated form is never looser


def test_neighbour_norm():
    edges = np.array([[0, 1], [0, 2], [2, 1]])
    eps = np.array([0.1, 0.3, 0.2])
    np.testing.assert_allclose(neighbour_norm(eps, edges, 3, "inf"), [0.3, 0, 0.3])
    np.testing.assert_allclose(neighbour_norm(eps, edges, 3, "paper"), [np.hypot(0.3, 0.2), 0, 0.3])


def _flow_operators(A, B, E, tau):
    """Φ, Γ_u, Γ_w, Γ_w1 with x(τ) = Φx + Γ_u u + Γ_w w0 + Γ_w1 d for w(t) = w0 + d t (exact)."""
    n, m, p = A.shape[0], B.shape[1], E.shape[1]
    # augmented state (x, u, w0, d, s) with ẇ-part: w(t) = w0 + d·t, handled by the state t·d
    M = np.zeros((n + m + 2 * p, n + m + 2 * p))
    M[:n, :n], M[:n, n:n + m], M[:n, n + m:n + m + p] = A, B, E
    # x' = ... + E (w0 + c) with c' = d, c(0) = 0: put c into the w0 block and d driving it
    M[n + m:n + m + p, n + m + p:] = np.eye(p)
    F = expm(M * tau)
    return F[:n, :n], F[:n, n:n + m], F[:n, n + m:n + m + p], F[:n, n + m + p:]


def _one_step_violations(cert, net, name, *, tau, eps, omega, eta, rng, k=100_000, psi_scale=1.0):
    s = net[name]
    c = cert[name].certificate
    A, B, E, _ = s.affine_matrices
    Phi, Gu, Gw, Gd = _flow_operators(A, B, E, tau)
    # neighbour rates r_k on the coupled components, and ε̃ per channel
    rates = np.array([cert[j].rates[comp].upper for j, comp in net.couplings[name]]) * psi_scale
    eps_t = np.array([eps for _ in net.couplings[name]])
    qh = s.X.sample(rng, k)
    # q on the relation's boundary V(q, q̂) = αε (the worst case), random directions
    d = rng.standard_normal((k, s.n))
    d /= np.sqrt(np.einsum("ki,ij,kj->k", d, c.P, d))[:, None]
    q = qh + c.alpha_lo * eps * d
    uh = s.U.sample(rng, k)
    u = uh + omega * rng.choice([-1.0, 1.0], (k, s.m))
    wh = net.W(name).sample(rng, k)
    w0 = wh + eps_t * rng.choice([-1.0, 1.0], (k, s.p))            # mismatch at t = 0 at its bound
    rate = rates * rng.choice([-1.0, 1.0], (k, s.p))                 # neighbours moving at full speed
    q_next = q @ Phi.T + u @ Gu.T + w0 @ Gw.T + rate @ Gd.T
    z = qh @ Phi.T + uh @ Gu.T + wh @ Gw.T                            # abstract flow, constant ŵ
    V = c.V(q_next, z)
    return int(np.sum(V + c.gamma * eta > c.alpha_lo * eps * (1 + 1e-12)))


def _check_eta_bound(intersample, rng, repeats):
    """η at its Cor. 1 bound on the cascade (N = 2): no one-step violation in ``repeats`` × 10⁵ samples."""
    net = cascade(2)
    cert = certify(net)
    tau, eps, omega = 0.1, 0.7, 0.1
    eb = eta_bound(cert.arrays(), net.names, net.edges(), tau=tau, epsilon=eps, omega=omega,
                   intersample=intersample)
    for name in ("s1_2", "s2_2"):
        eta = eb.eta[net.index(name)]
        assert eta > 0
        for _ in range(repeats):  # 10⁵ at a time keeps the working set small
            assert _one_step_violations(cert, net, name, tau=tau, eps=eps, omega=omega, eta=eta, rng=rng) == 0


@pytest.mark.parametrize("intersample", ["integrated", "paper"])
def test_eta_bound_keeps_relation_on_real_flow(intersample, rng):
    """Thm. 2: V(q', z) + γη ≤ αε for 10⁵ worst-case-style samples, with η at its bound."""
    _check_eta_bound(intersample, rng, 1)


def test_falsification_has_teeth(rng):
    """Ignoring the inter-sample growth (ψ = 0) gives an η that the same test rejects."""
    net = cascade(2)
    cert = certify(net)
    ar = cert.arrays()
    ar["psi_zero"] = np.zeros(len(net))
    eb = eta_bound(ar, net.names, net.edges(), tau=0.1, epsilon=0.7, omega=0.1, psi_key="psi_zero")
    name = "s2_2"
    v = _one_step_violations(cert, net, name, tau=0.1, eps=0.7, omega=0.1, eta=eb.eta[net.index(name)], rng=rng)
    assert v > 0


def test_intersample_series_is_an_upper_bound_near_zero():
    """For λτ < 1e-3 the series cut after a positive term over-estimates I (the safe side of Cor. 1)."""
    from fractions import Fraction
    from math import factorial

    for lam, tau in [(1e-6, 0.1), (0.002, 0.4), (1.0, 9.9e-4), (3e-3, 0.3), (50.0, 1e-5)]:
        x = Fraction(lam) * Fraction(tau)
        exact = Fraction(tau) ** 2 * sum((-x) ** k / factorial(k + 2) for k in range(30))
        got = Fraction(float(intersample_factor(lam, tau, "integrated")))
        assert got >= exact * (1 - Fraction(1, 10**15))  # float rounding of the last ulp only
        assert abs(got - exact) <= exact * Fraction(1, 10**14)


@pytest.mark.slow
@pytest.mark.parametrize("intersample", ["integrated", "paper"])
def test_eta_condition_million_samples(intersample, rng):
    """Slow: Thm. 2's one-step inequality for 10⁶ samples per subsystem, η at its Cor. 1 bound."""
    _check_eta_bound(intersample, rng, 10)
