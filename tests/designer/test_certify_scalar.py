"""The closed-form certificate of one-state subsystems (``lyapunov.certify_scalar``) against the SDP, and
against the real ODE (issue 11: 10³ distinct rooms made one SDP per subsystem the certify stage's cost)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from designer.lyapunov import CertificateNotFound, JacobianEnclosure, LyapunovOptions, certify_quadratic, certify_scalar

SDP = LyapunovOptions(closed_form_1d=False)


def _enc(jx_lo, jx_hi, ju, jw):
    return JacobianEnclosure(np.array([[jx_lo]]), np.array([[jx_hi]]), np.array([ju[0]]), np.array([ju[1]]),
                             np.array([jw[0]]), np.array([jw[1]]), exact=jx_lo == jx_hi)


pair = st.tuples(st.floats(-2, 2), st.floats(0, 1)).map(lambda t: (t[0], t[0] + t[1]))


@settings(max_examples=25, deadline=None)
@given(jx=st.tuples(st.floats(-3, -0.01), st.floats(0, 1)), m=st.integers(1, 2), p=st.integers(0, 3),
       data=st.data())
def test_closed_form_equals_sdp(jx, m, p, data):
    """Same λ, α, ᾱ, γ, σ_u, σ_d as the bisection + SDP (which returns P = [[1]] after normalising)."""
    lo, hi = jx[0] - jx[1], jx[0]
    ju = [data.draw(pair) for _ in range(m)]
    jw = [data.draw(pair) for _ in range(p)]
    enc = JacobianEnclosure(np.array([[lo]]), np.array([[hi]]),
                            np.array([[a for a, _ in ju]]), np.array([[b for _, b in ju]]),
                            np.array([[a for a, _ in jw]]).reshape(1, p), np.array([[b for _, b in jw]]).reshape(1, p),
                            exact=lo == hi)
    closed = certify_scalar("s", enc)
    via_auto = certify_quadratic("s", enc)
    sdp = certify_quadratic("s", enc, options=SDP)
    assert via_auto.stats["method"].startswith("closed form") and sdp.stats["method"].startswith("bisection")
    assert closed.lam == pytest.approx(-hi, rel=1e-9, abs=1e-12)
    for k in ("lam", "alpha_lo", "alpha_hi", "gamma", "sigma_u", "sigma_d"):
        a, b = getattr(closed, k), getattr(sdp, k)
        assert a == pytest.approx(b, rel=1e-6, abs=1e-9), k
        assert getattr(via_auto, k) == a
    assert np.allclose(sdp.P, closed.P, rtol=1e-6)


def test_unstable_is_refused_like_the_sdp():
    enc = _enc(-1.0, 0.2, (1.0, 1.0), (0.1, 0.1))
    for opts in (LyapunovOptions(), SDP):
        with pytest.raises(CertificateNotFound):
            certify_quadratic("u", enc, options=opts)


def test_falsified_on_the_real_ode():
    """V = |x − x'| decays at least at λ − and grows by at most σ_u|Δu| + σ_d|Δw| − on a nonlinear room
    (f = −a x + b u (55 − x) + c w), integrated pairwise from sampled starts with sampled inputs."""
    import casadi as ca

    from designer import Box, ControlSystem
    from designer.certify import jacobian_enclosure

    x, u, w = ca.SX.sym("x"), ca.SX.sym("u"), ca.SX.sym("w")
    sysm = ControlSystem("r", x, u, w, -0.01 * x + 0.0125 * u * (55 - x) + 0.004 * w,
                         Box([14.0], [28.0]), Box([0.0], [1.0]))
    W = Box([14.0], [28.0])
    enc = jacobian_enclosure(sysm, W)
    c = certify_quadratic("r", enc)
    assert c.stats["method"].startswith("closed form") and c.lam > 0
    rng = np.random.default_rng(0)
    k = 4000
    X = rng.uniform(14, 28, (k, 2))
    Uu = rng.uniform(0, 1, (k, 2))
    Ww = rng.uniform(14, 28, (k, 2))

    def f(xx, uu, ww):
        return -0.01 * xx + 0.0125 * uu * (55 - xx) + 0.004 * ww

    # d/dt |e| at t = 0 (the dissipation inequality is pointwise in time)
    e = X[:, 0] - X[:, 1]
    de = f(X[:, 0], Uu[:, 0], Ww[:, 0]) - f(X[:, 1], Uu[:, 1], Ww[:, 1])
    Vdot = np.sign(e) * de
    bound = -c.lam * np.abs(e) + c.sigma_u * np.abs(Uu[:, 0] - Uu[:, 1]) + c.sigma_d * np.abs(Ww[:, 0] - Ww[:, 1])
    assert np.all(Vdot <= bound + 1e-12)
    # and the bound is not vacuous: some sampled pair comes within 30 % of it
    tight = (bound - Vdot) / np.maximum(np.abs(bound), 1e-9)
    assert np.min(tight[np.abs(e) > 1]) < 0.3
