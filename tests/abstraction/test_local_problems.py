"""The paper's local problems Σ1, Σ2 (Sec. VIII) with hand-given parameters: non-empty reach-avoid domains."""

import numpy as np
import pytest

from abstraction import Grid, abstract, abstract_spec, intersample_allowed, solve_reach_avoid
from designer import cascade


@pytest.mark.parametrize("name", ["s1_2", "s2_2"])
def test_paper_local_problem(name, tmp_path):
    net = cascade(2)
    s, spec, W = net[name], net.specs[name], net.W(name)
    tau, eta, omega, eps = 0.1, 0.02, 0.2, 0.3   # hand-given (the paper's τ, η within 0.01..0.02)
    states = Grid.from_box(s.X.lower, s.X.upper, eta)
    inputs = Grid.from_box(s.U.lower, s.U.upper, omega)
    ab = abstract(s, states, inputs, tau=tau, w_lower=W.lower, w_upper=W.upper)
    allowed = intersample_allowed(s, states, inputs, tau=tau, epsilon=eps, safe=spec.safe,
                                  w_lower=W.lower, w_upper=W.upper)
    asp = abstract_spec(states, spec, epsilon=eps)
    ctrl = solve_reach_avoid(ab, asp.target, asp.safe, allowed=allowed)
    assert ctrl.domain_size > 0.2 * states.size
    # every winning state is safe and avoids the obstacle with its ε-ball
    pts = states.points(np.flatnonzero(ctrl.winning))
    assert np.all(spec.safe.contains_ball(pts, eps))
    # winning target states need 0 steps, all others strictly more, and follow a valid input
    assert np.all(ctrl.steps[asp.target & ctrl.winning] == 0)
    assert np.all(ctrl.steps[~asp.target & ctrl.winning] > 0)
    assert np.all(ctrl.choice[ctrl.winning] >= 0)
    import matplotlib.pyplot as plt

    from abstraction import plotting

    fig, ax = plt.subplots()
    plotting.domain(ax, states, ctrl.winning, spec, title=name)
    fig.savefig(tmp_path / f"{name}.png")
    plt.close(fig)
    assert (tmp_path / f"{name}.png").stat().st_size > 1000
