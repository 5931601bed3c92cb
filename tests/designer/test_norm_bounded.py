"""The norm-bounded (Petersen) LMI for Jacobian enclosures with too many vertices (designer.lyapunov).

Its λ is a proven lower bound: checked against the exact vertex test where that is computable (never
larger), and falsified on random Jacobians of the enclosure (entries anywhere in [lo, hi], vertices
included) — every one must satisfy ``JᵀP + PJ ≼ −2λP``.
"""

import casadi as ca
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from designer import Box, ControlSystem
from designer.certify import jacobian_enclosure
from designer.lyapunov import (
    JacobianEnclosure,
    LyapunovOptions,
    certified_lambda,
    certify_quadratic,
    interval_vertices,
    lambda_lower,
)


def _random_enclosure(rng, n, spread):
    A = -np.eye(n) * rng.uniform(1.0, 3.0, n) + rng.normal(0, 0.4, (n, n))
    R = np.abs(rng.normal(0, spread, (n, n)))
    return JacobianEnclosure(A - R, A + R, np.zeros((n, 1)), np.zeros((n, 1)), np.zeros((n, 0)),
                             np.zeros((n, 0)))


def _worst_sampled(P, enc, rng, k=4000):
    """Largest λ_max(L⁻¹(JᵀP + PJ)L⁻ᵀ)/(−2) violation check over sampled J: returns min over J of the decay."""
    n = P.shape[0]
    L = np.linalg.cholesky(P)
    Li = np.linalg.inv(L)
    lo, hi = enc.Jx_lo, enc.Jx_hi
    t = rng.random((k, n, n))
    t[: k // 2] = np.round(t[: k // 2])            # half on vertices
    J = lo + (hi - lo) * t
    M = np.einsum("kji,jl->kil", J, P) + np.einsum("ij,kjl->kil", P, J)
    S = Li @ M @ Li.T
    return float((-0.5 * np.linalg.eigvalsh(0.5 * (S + np.swapaxes(S, 1, 2)))[:, -1]).min())


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10**6), n=st.integers(2, 3), spread=st.floats(0.01, 0.3))
def test_petersen_bound_never_exceeds_the_vertex_test(seed, n, spread):
    rng = np.random.default_rng(seed)
    enc = _random_enclosure(rng, n, spread)
    G = rng.normal(size=(n, n))
    P = G @ G.T + n * np.eye(n)
    exact = certified_lambda(P, interval_vertices(enc.Jx_lo, enc.Jx_hi, 1 << 12))
    nb = lambda_lower(P, enc, 0)                     # force the norm-bounded form
    assert nb <= exact + 1e-9
    assert _worst_sampled(P, enc, rng, 2000) >= nb - 1e-9


def test_certifies_a_4d_nonlinear_system_beyond_the_vertex_cap():
    """16 uncertain Jacobian entries (65,536 vertices): certified by the norm-bounded LMI, then falsified."""
    x, u = ca.SX.sym("x", 4), ca.SX.sym("u", 1)
    f = ca.vertcat(-2 * x[0] + 0.3 * ca.sin(x[1]) + 0.2 * ca.sin(x[2]) + 0.1 * ca.sin(x[3]) + u,
                   -2.5 * x[1] + 0.3 * ca.sin(x[0]) + 0.2 * ca.sin(x[2] + x[3]),
                   -1.5 * x[2] + 0.2 * ca.tanh(x[0] - x[1]) + 0.1 * ca.sin(x[3]),
                   -2 * x[3] + 0.25 * ca.sin(x[0] * x[1]) + 0.2 * x[2] ** 2 / 4 - 0.1 * ca.sin(x[3]))
    s = ControlSystem("nb4", x, u, ca.SX.sym("w", 0), f, Box([-1] * 4, [1] * 4), Box([-1], [1]))
    enc = jacobian_enclosure(s, Box(np.zeros(0), np.zeros(0)))
    assert 2 ** int(np.count_nonzero(enc.Jx_hi > enc.Jx_lo)) > 1024
    cert = certify_quadratic("nb4", enc, options=LyapunovOptions())
    assert cert.lam > 0 and "norm-bounded" in cert.stats["method"]
    rng = np.random.default_rng(5)
    assert _worst_sampled(cert.P, enc, rng, 20000) >= cert.lam * (1 - 1e-9)
    # and on the real vector field: the Jacobian at random points of X' × U' lies in the enclosure, so
    # the decay must hold there too
    Jf = ca.Function("J", [x, u], [ca.jacobian(f, x)])
    L = np.linalg.cholesky(cert.P)
    Li = np.linalg.inv(L)
    for _ in range(500):
        J = np.array(Jf(rng.uniform(-1, 1, 4), rng.uniform(-1, 1, 1)))
        S = Li @ (J.T @ cert.P + cert.P @ J) @ Li.T
        assert -0.5 * np.linalg.eigvalsh(0.5 * (S + S.T))[-1] >= cert.lam * (1 - 1e-9)
