"""The per-pair inter-sample tube for nonlinear f (abstraction.intersample, Euler enclosure).

Falsified on the real ODE: for admitted pairs, real starts anywhere in the relation ball B∞(x̂, ε)
(corners included) under piecewise-constant and bang-bang neighbour signals in W' must stay in the
safe set ∩ X' on dense time.  The same sampler, fed a tube built for ε = 0 but started at distance ε,
finds violations — so the test can fail.
"""

import numpy as np
import pytest
from models import dense_violations, pendulum_network

from abstraction.grid import Grid
from abstraction.intersample import intersample_allowed
from abstraction.spec import cell_mask
from designer.spec import BoxSet, Complement

TAU = 0.3


def _setup():
    net = pendulum_network(coupling=0.3)
    pend = net["pend"]
    W = net.W("pend")
    safe = BoxSet(pend.X.lower, pend.X.upper) & Complement(BoxSet([0.0, 0.3], [0.4, 1.0]))
    states = Grid.from_box(pend.X.lower, pend.X.upper, np.array([0.05, 0.075]))
    inputs = Grid.spanning(pend.U.lower, pend.U.upper, np.array([0.5]))
    return pend, W, safe, states, inputs


@pytest.mark.parametrize("samples", [20000])
def test_nonlinear_tube_holds_on_the_real_ode(samples):
    pend, W, safe, states, inputs = _setup()
    eps = np.array([0.04, 0.06])
    allowed = intersample_allowed(pend, states, inputs, tau=TAU, epsilon=eps, safe=safe,
                                  w_lower=W.lower, w_upper=W.upper)
    region = safe & BoxSet(pend.X.lower, pend.X.upper)
    # only pairs whose relation ball starts inside the safe set are ever used (the ε-deflated safe set)
    start_ok = region.contains_ball(states.points(), eps)
    s, u = np.nonzero(allowed & start_ok[:, None])
    assert 0.2 < s.size / allowed.size < 0.95      # neither everything nor nothing is admitted
    rng = np.random.default_rng(7)
    pick = rng.integers(0, s.size, samples)
    X, U = states.points(s[pick]), inputs.points(u[pick])
    assert dense_violations(pend, region, X, U, eps, W, rng, TAU) == 0


def test_the_sampler_has_teeth():
    """A tube built for a quarter of the period admits pairs the real ODE breaks within τ: found."""
    pend, W, safe, states, inputs = _setup()
    eps = np.array([0.04, 0.06])
    kw = dict(epsilon=eps, safe=safe, w_lower=W.lower, w_upper=W.upper)
    short = intersample_allowed(pend, states, inputs, tau=TAU / 4, **kw)
    allowed = intersample_allowed(pend, states, inputs, tau=TAU, **kw)
    region = safe & BoxSet(pend.X.lower, pend.X.upper)
    s, u = np.nonzero(short & ~allowed & region.contains_ball(states.points(), eps)[:, None])
    assert s.size > 0
    rng = np.random.default_rng(3)
    pick = rng.integers(0, s.size, 4000)
    assert dense_violations(pend, region, states.points(s[pick]), inputs.points(u[pick]), eps, W, rng, TAU) > 0


def test_sharper_than_the_chi_tau_half_envelope():
    """The per-pair tube keeps more usable pairs than the paper's global χτ/2 deflation of the safe set."""
    pend, W, safe, states, inputs = _setup()
    eps, tau = 0.04, 0.1
    allowed = intersample_allowed(pend, states, inputs, tau=tau, epsilon=eps, safe=safe,
                                  w_lower=W.lower, w_upper=W.upper)
    region = safe & BoxSet(pend.X.lower, pend.X.upper)
    tube_states = cell_mask(states, region, mode="inside", radius=eps)
    # χ = sup‖f‖∞ over X'×U'×W' for this model: |θ̇| ≤ 1.5, |ω̇| ≤ 2 + 1.5·1.5 + 1 + 0.3·1 = 5.55
    env_states = cell_mask(states, region, mode="inside", radius=eps + 5.55 * tau / 2)
    usable_tube = int((allowed & tube_states[:, None]).sum())
    usable_env = int(env_states.sum()) * inputs.size
    assert usable_env > 0 and usable_tube > 1.5 * usable_env


def test_the_numpy_affine_tube_mask_does_not_depend_on_its_chunks(monkeypatch):
    """The numpy tube test (a region without a compiled box program: here a ball) runs in chunks of
    NUMPY_CHUNK_PAIRS pairs; every pair's verdict is its own, so chunks of 64 pairs and one chunk of
    everything give the same mask (and both admit and refuse pairs)."""
    import casadi as ca

    from abstraction import intersample
    from designer import Box, ControlSystem
    from designer.spec import Ellipsoid

    x, u, w = ca.SX.sym("x", 2), ca.SX.sym("u"), ca.SX.sym("w")
    s = ControlSystem("lin", x, u, w, ca.vertcat(-x[0] + 0.5 * x[1], -x[1] + u + 0.2 * w),
                      Box([-1.0, -1.0], [1.0, 1.0]), Box([-1.0], [1.0]))
    states = Grid.from_box(s.X.lower, s.X.upper, np.array([0.05, 0.05]))
    inputs = Grid.spanning(s.U.lower, s.U.upper, np.array([0.25]))
    safe = Ellipsoid.ball([0.0, 0.0], 0.9)
    kw = dict(tau=0.2, epsilon=0.03, safe=safe, w_lower=np.array([-1.0]), w_upper=np.array([1.0]))
    monkeypatch.setattr(intersample, "NUMPY_CHUNK_PAIRS", 64)
    small = intersample_allowed(s, states, inputs, **kw)
    monkeypatch.setattr(intersample, "NUMPY_CHUNK_PAIRS", 1 << 30)
    whole = intersample_allowed(s, states, inputs, **kw)
    assert np.array_equal(small, whole) and 0 < whole.sum() < whole.size
