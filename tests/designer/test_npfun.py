"""The vectorized evaluator agrees with CasADi's own, operation by operation, switched models included."""

import warnings

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from designer.npfun import NumpyFunction

x = ca.SX.sym("x", 3)
EXPRS = {
    "if_else": ca.if_else(x[0] > 0.2, -x[1] + 1, 2 * x[1] - x[2]),
    "switched_modes": ca.if_else(x[2] == 1, ca.vertcat(-x[0], x[1]), ca.vertcat(x[1], -x[0] - x[1])),
    "compare_logic": ca.logic_and(x[0] < x[1], ca.logic_or(x[2] >= 0, x[0] != 0.5)) + ca.logic_not(x[1] <= 0),
    "fmin_fmax": ca.fmax(ca.fmin(x[0], x[1]), -x[2]),
    "atan2_hypot": ca.atan2(x[0], x[1] + 0.1) + ca.hypot(x[1], x[2]),
    "sign_abs": ca.sign(x[0]) * ca.fabs(x[1]) + ca.copysign(x[2], x[0]),
    "fmod_floor_ceil": ca.fmod(3 * x[0], 0.7) + ca.floor(x[1] * 4) - ca.ceil(x[2] * 2),
    "remainder": ca.remainder(5 * x[0], 0.9),
    "hyperbolic": ca.asinh(x[0]) + ca.tanh(x[1]) + ca.atanh(0.5 * x[2]) + ca.acosh(2 + x[0] ** 2),
    "exp_log": ca.expm1(x[0]) + ca.log1p(x[1] ** 2) + ca.erf(x[2]) + ca.exp(-x[0]) * ca.log(2 + x[1]),
    "pow": ca.power(x[0] ** 2 + 0.5, x[1]) + x[2] ** 3 + ca.sqrt(x[1] ** 2 + 1),
    "trig": ca.sin(x[0]) * ca.cos(x[1]) + ca.tan(0.5 * x[2]) + ca.asin(0.5 * x[0]) + ca.acos(0.4 * x[1]),
}


@pytest.mark.parametrize("name", list(EXPRS))
def test_matches_casadi_on_random_points(name, rng):
    f = ca.Function(name, [x], [EXPRS[name]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")          # no silent point-wise fallback for any of these
        nf = NumpyFunction(f)
    assert nf.prog is not None
    Z = rng.uniform(-1, 1, (4000, 3))
    Z[:50, 2] = 1.0                              # hit the equality branch of the switched model
    Z[50:100, 0] = 0.5
    want = np.asarray(f.map(Z.shape[0])(Z.T), float).T.reshape(Z.shape[0], -1)
    np.testing.assert_allclose(nf(Z), want, rtol=1e-13, atol=1e-13, equal_nan=True)


def test_nan_handling_follows_casadi():
    """fmin/fmax ignore a NaN operand (C semantics) and if_else_zero ignores the unused branch."""
    z = ca.SX.sym("z", 2)
    f = ca.Function("g", [z], [ca.vertcat(ca.fmax(ca.sqrt(z[0]), z[1]), ca.if_else(z[0] > 0, ca.sqrt(z[0]), z[1]))])
    Z = np.array([[-2.05, -0.468], [0.25, 0.1]])
    want = np.asarray(f.map(2)(Z.T), float).T
    with np.errstate(invalid="ignore"):
        np.testing.assert_allclose(NumpyFunction(f)(Z), want, equal_nan=True)


def test_fallback_warns_once_naming_the_operation(monkeypatch, rng):
    """An operation without a numpy form (simulated by removing sin) warns once, and stays correct."""
    import designer.npfun as npfun

    monkeypatch.setattr(npfun, "_UNARY", {k: v for k, v in npfun._UNARY.items() if k != ca.OP_SIN})
    monkeypatch.setattr(npfun, "_WARNED", set())
    f = ca.Function("trig", [x], [EXPRS["trig"]])
    with pytest.warns(RuntimeWarning, match="CasADi operation 'sin' has no vectorized numpy form"):
        nf = NumpyFunction(f)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        NumpyFunction(f)                        # once per operation, not per function
    Z = rng.uniform(-1, 1, (50, 3))
    np.testing.assert_allclose(nf(Z), np.asarray(f.map(50)(Z.T), float).T, rtol=1e-13)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-3, 3), min_size=3, max_size=3), st.sampled_from(list(EXPRS)))
def test_single_points_match(pt, name):
    f = ca.Function(name, [x], [EXPRS[name]])
    nf = NumpyFunction(f)
    want = np.asarray(f(ca.DM(pt)), float).reshape(1, -1)
    with np.errstate(all="ignore"):
        np.testing.assert_allclose(nf(np.array([pt])), want, rtol=1e-12, atol=1e-12, equal_nan=True)
