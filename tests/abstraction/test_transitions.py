"""Soundness of the stored posts, per relation, by integrating the real ODE (10⁵ samples each)."""

import numpy as np
import pytest
from models import in_post, pendulum_network, rk4

from abstraction import AbstractionOptions, Grid, SizeError, abstract, predict_size
from designer import cascade, certify, eta_bound

K = 100_000


def _sample_pairs(ab, rng, k, interior=0.0):
    """Exactly ``k`` random allowed (state, input) pairs (states ``interior`` away from X''s boundary)."""
    out = []
    got = 0
    while got < k:
        s = rng.integers(0, ab.n_states, 2 * k)
        u = rng.integers(0, ab.n_inputs, 2 * k)
        lo, hi, ok = ab.post_box(s, u)
        xh = ab.states.points(s)
        ok &= np.all((xh - interior >= ab.states.lower) & (xh + interior <= ab.states.upper), axis=1)
        out.append((s[ok], u[ok], lo[ok], hi[ok]))
        got += int(ok.sum())
    s, u, lo, hi = (np.concatenate(a)[:k] for a in zip(*out))
    return s, u, lo, hi


@pytest.mark.parametrize("which", ["linear", "nonlinear"])
def test_growth_bound_posts_contain_real_successors(which, rng):
    if which == "linear":
        net = cascade(1)
        sysm = net["s2_1"]
        W = net.W("s2_1")
        states, inputs = Grid.from_box(sysm.X.lower, sysm.X.upper, 0.1), Grid.from_box([-7], [7], 0.5)
    else:
        net = pendulum_network()
        sysm = net["pend"]
        W = net.W("pend")
        states, inputs = Grid.from_box(sysm.X.lower, sysm.X.upper, 0.05), Grid.from_box([-1], [1], 0.25)
    tau = 0.2
    ab = abstract(sysm, states, inputs, tau=tau, w_lower=W.lower, w_upper=W.upper,
                  options=AbstractionOptions(relation="growth", substeps=20))
    s, u, lo, hi = _sample_pairs(ab, rng, K)
    assert s.size == K
    x0 = ab.states.points(s) + rng.uniform(-1, 1, (s.size, sysm.n)) * states.eta  # any point of the cell
    U = ab.inputs.points(u)
    wconst = W.lower + rng.random((s.size, sysm.p)) * (W.upper - W.lower)   # any constant coupling value
    x1 = rk4(sysm, x0, U, lambda t: wconst, tau)
    assert np.all(in_post(states, lo, hi, x1))


def _db_setup(which, coupling="grid"):
    if which == "linear":
        net = cascade(2)
        name, nb = "s2_2", "s1_2"
        tau, eps, omega = 0.1, np.full(4, 0.7), 0.1
    else:
        net = pendulum_network(coupling=0.05)
        name, nb = "pend", "drv"
        tau, eps, omega = 0.05, np.array([0.5, 0.1]), 0.05
    cert = certify(net)
    eb = eta_bound(cert.arrays(), net.names, net.edges(), tau=tau, epsilon=eps, omega=omega, coupling=coupling)
    eta = float(eb.eta[net.index(name)])
    assert eta > 0
    return net, cert, name, nb, tau, float(eps[net.index(name)]), float(eps[net.index(nb)]), omega, eta


@pytest.mark.parametrize("which,coupling", [("linear", "grid"), ("nonlinear", "grid"),
                                            ("linear", "robust"), ("nonlinear", "robust")])
def test_disturbance_bisimulation_step_is_sound(which, coupling, rng):
    """Def. 3 (b)/(c), Thm. 2: the real successor of a related pair is related to a stored successor.

    Grid coupling: the neighbour signal starts within ε̃ of ŵ and moves at most at its rate bound.
    Robust coupling: any signal in the neighbour's X' — here one that oscillates far faster than
    any rate bound (the posts and the η condition must not rely on it).
    """
    net, cert, name, nb, tau, eps, eps_nb, omega, eta = _db_setup(which, coupling)
    sysm = net[name]
    c = cert[name].certificate
    states = Grid.from_box(sysm.X.lower, sysm.X.upper, eta)
    inputs = Grid.from_box(sysm.U.lower, sysm.U.upper, omega)
    # ŵ: the neighbour's grid values on the coupled component (its own η: hand-given here)
    (j, comp), = net.couplings[name]
    ngrid = Grid.from_box(net[j].X.lower, net[j].X.upper, 0.05)
    w_vals = ngrid.axis_points(comp)
    if coupling == "grid":
        ab = abstract(sysm, states, inputs, tau=tau, w_lower=[w_vals[0]], w_upper=[w_vals[-1]])
    else:
        Wr = net.W(name)
        ab = abstract(sysm, states, inputs, tau=tau, w_lower=Wr.lower, w_upper=Wr.upper,
                      options=AbstractionOptions(coupling="robust"))
    s, u, lo, hi = _sample_pairs(ab, rng, K, interior=eps)
    k = s.size
    assert k == K
    qh = states.points(s)
    d = rng.standard_normal((k, sysm.n))
    d /= c.V(d, np.zeros_like(d))[:, None]
    q = qh + c.alpha_lo * eps * rng.uniform(0.9, 1.0, (k, 1)) * d              # V(q, q̂) ≤ αε, near the edge
    uh = inputs.points(u)
    # half the samples: Def. 3 (c), the real input is û; the others (b): any input within ω of û
    real_u = np.clip(uh + omega * rng.uniform(-1, 1, (k, 1)) * (rng.random((k, 1)) < 0.5), sysm.U.lower, sysm.U.upper)
    wh = rng.choice(w_vals, (k, 1))
    rate = cert[j].rates[comp].upper
    w0 = np.clip(wh + eps_nb * rng.uniform(-1, 1, (k, 1)), net[j].X.lower[comp], net[j].X.upper[comp])
    slope = rate * rng.choice([-1.0, 1.0], (k, 1)) * rng.uniform(0.5, 1.0, (k, 1))
    omega_t = rng.uniform(5, 40, (k, 1))
    lo_w, hi_w = net[j].X.lower[comp], net[j].X.upper[comp]

    if coupling == "robust":  # bang-bang-like, 10³ rad/s: no rate bound at all
        amp = rng.uniform(0, 1, (k, 1)) * (hi_w - lo_w)
        phase = rng.uniform(0, 2 * np.pi, (k, 1))

        def w_of_t(t):
            return np.clip(lo_w + amp * (0.5 + 0.5 * np.sign(np.sin(1e3 * t + phase))), lo_w, hi_w)
    else:
        def w_of_t(t):  # continuous, |ẇ| ≤ rate, inside the neighbour's X'
            return np.clip(w0 + slope * np.sin(omega_t * t) / omega_t, lo_w, hi_w)

    q1 = rk4(sysm, q, real_u, w_of_t, tau)
    # some stored successor x̂' of (q̂, û) with V(q', x̂') ≤ αε: enumerate the post box
    ext = int((hi - lo + 1).max())
    offs = np.stack(np.meshgrid(*[np.arange(ext)] * sysm.n, indexing="ij"), -1).reshape(-1, sysm.n)
    best = np.full(k, np.inf)
    for o in offs:
        idx = lo + o
        inside = np.all(idx <= hi, axis=1)
        pts = states.first + states.spacing * idx
        best = np.where(inside, np.minimum(best, c.V(q1, pts)), best)
    assert np.all(best <= c.alpha_lo * eps * (1 + 1e-9)), f"{np.sum(best > c.alpha_lo * eps)} violations"


def test_size_prediction_and_refusal():
    net = cascade(1)
    s = net["s2_1"]
    states = Grid.from_box(s.X.lower, s.X.upper, 0.001)
    inputs = Grid.from_box(s.U.lower, s.U.upper, 0.01)
    pred = predict_size(states, inputs)
    assert pred["pairs"] == states.size * inputs.size
    with pytest.raises(SizeError, match=r"GiB .* memory_budget"):
        abstract(s, states, inputs, tau=0.1, w_lower=[-3.2], w_upper=[3.2],
                 options=AbstractionOptions(memory_budget=1 << 30))


def test_translation_invariance_detected():
    import casadi as ca

    from designer import ControlSystem

    x, u = ca.SX.sym("x", 3), ca.SX.sym("u", 2)
    f = ca.vertcat(u[0] * ca.cos(x[2]), u[0] * ca.sin(x[2]), u[1])
    s = ControlSystem("car", x, u, ca.SX(0, 1), f, ([0, 0, -1], [2, 2, 1]), ([-1, -1], [1, 1]))
    ab = abstract(s, Grid.from_box(s.X.lower, s.X.upper, 0.1), Grid.from_box(s.U.lower, s.U.upper, 0.5),
                  tau=0.2, options=AbstractionOptions(relation="growth"))
    assert ab.relative.tolist() == [True, True, False] and ab.lo.shape[0] == ab.states.shape[2]
    # validity must not depend on the slice's representative (index 0 on the relative axes): only
    # the x3 extremes may lose pairs
    assert ab.valid[3:-3].all()


def test_model_undefined_on_the_widened_enclosure_names_that_box_and_the_fixes():
    """ḣ = −sqrt(h) + u on X' = [0.5, 2]: the τ-flow's a-priori enclosure reaches h < 0 at a long τ — the
    error names the widened box and the guard / smaller-τ fixes (shrinking X' alone would not help)."""
    import casadi as ca

    from abstraction import AbstractionOptions, Grid, abstract
    from designer import ControlSystem, DomainError

    h, u = ca.SX.sym("h"), ca.SX.sym("u")
    tank = ControlSystem("tank", h, u, ca.SX(0, 1), -ca.sqrt(h) + u, ([0.5], [2.0]), ([0.0], [1.0]))
    states, inputs = Grid.from_box([0.5], [2.0], 0.05), Grid.from_box([0.0], [1.0], 0.25)
    with pytest.raises(DomainError, match=r"'tank': f is not defined on the a-priori enclosure of the τ-flow, X' "
                                          r"widened by δ⁻ = .*sqrt\(fmax\(h, 0\)\).*smaller τ"):
        abstract(tank, states, inputs, tau=2.0, options=AbstractionOptions(relation="growth"))
    # at a short τ the enclosure stays where sqrt is defined
    ab = abstract(tank, states, inputs, tau=0.05, options=AbstractionOptions(relation="growth"))
    assert ab.valid.any()


def _apriori_models():
    """Three models the a-priori box must hold: a stabilizing cubic drift (the uniform margin
    δ ≥ τ·sup_K|f| has no solution there), an unstable coupled 2-D drift that pushes out of X' through
    every face, and a slow 3-D chain (τ long against nothing, margins tiny)."""
    import casadi as ca

    from designer import ControlSystem

    x, u, w = ca.SX.sym("x"), ca.SX.sym("u"), ca.SX.sym("w")
    cubic = ControlSystem("cubic", x, u, w, -x - 0.2 * x**3 + 0.4 * ca.tanh(x) + u + 0.2 * w,
                          ([-2.0], [2.0]), ([-2.0], [2.0]))
    x, u, w = ca.SX.sym("x", 2), ca.SX.sym("u"), ca.SX.sym("w")
    unstable = ControlSystem("unstable", x, u, w,
                             ca.vertcat(x[1] + 0.3 * ca.sin(x[0]) + 0.5 * w,
                                        0.5 * x[0] + 0.2 * x[1] + 0.1 * x[0] ** 2 + u),
                             ([-1.0, -1.0], [1.0, 1.0]), ([-0.5], [0.5]))
    x, u, w = ca.SX.sym("x", 3), ca.SX.sym("u"), ca.SX.sym("w")
    slow = ControlSystem("slow", x, u, w,
                         ca.vertcat(-0.01 * x[0] + 0.005 * u, 0.01 * (x[0] - x[1]) - 1e-3 * x[1] ** 3,
                                    0.02 * ca.tanh(x[1] - x[2]) + 0.01 * w),
                         ([0.0, 0.0, 0.0], [10.0, 10.0, 10.0]), ([-1.0], [1.0]))
    return [(cubic, ([-3.0], [3.0]), 0.15), (unstable, ([-1.0], [1.0]), 0.3), (slow, ([-2.0], [2.0]), 20.0)]


def _escapes(system, starts, U, wl, wu, t_end, lo, hi, rng, steps=400):
    """RK4 from ``starts`` with each row's input fixed and a bang-bang w(·) in [wl, wu] switching at
    random steps; True per row whose trajectory leaves [lo, hi] at any step."""
    k, h = starts.shape[0], t_end / steps
    X = starts.copy()
    out = np.zeros(k, bool)
    switch = rng.random((steps, k)) < 8 / steps
    W = np.where(rng.random((k, wl.size)) < 0.5, wl, wu)
    f = system.fn_batch
    for j in range(steps):
        W = np.where(switch[j][:, None], wl + wu - W, W)
        k1 = f(X, U, W)
        k2 = f(X + 0.5 * h * k1, U, W)
        k3 = f(X + 0.5 * h * k2, U, W)
        X = X + (h / 6) * (k1 + 2 * k2 + 2 * k3 + f(X + h * k3, U, W))
        out |= np.any((X < lo) | (X > hi), axis=1)
    return out


def _extreme_starts(lo, hi, U_lo, U_hi, rng, k):
    """``k`` starts in [lo, hi] (a third on faces, corners included) with inputs at random or extreme."""
    n = lo.size
    X = lo + (hi - lo) * rng.random((k, n))
    face = rng.integers(0, n, k)
    side = rng.random(k) < 0.5
    third = np.arange(k) < k // 3
    X[third, face[third]] = np.where(side[third], hi[face[third]], lo[face[third]])
    U = np.where(rng.random((k, U_lo.size)) < 0.5, U_lo, U_hi)
    U[k // 2:] = U_lo + (U_hi - U_lo) * rng.random((k - k // 2, U_lo.size))
    return X, U


@pytest.mark.parametrize("case", [0, 1, 2], ids=["cubic", "unstable-2d", "slow-3d"])
def test_apriori_box_holds_every_tau_trajectory_and_its_core_every_substep_flow(case, rng):
    """Falsification of the module doc's "A-priori box": from starts in X' (faces and corners among
    them), any input and bang-bang neighbours, no trajectory leaves K within τ; from starts in the
    Euler centres' box, none leaves K within a sub-step h.  The same trajectories do leave a box with
    the margins cut to a third where f pushes outward, so the check can fail."""
    from abstraction.transitions import euler_setup

    system, (wl, wu), tau = _apriori_models()[case]
    wl, wu = np.asarray(wl), np.asarray(wu)
    lower, upper = system.X.lower, system.X.upper
    U_grid = np.stack(np.meshgrid(*[np.linspace(a, b, 5) for a, b in zip(system.U.lower, system.U.upper)],
                                  indexing="ij"), -1).reshape(-1, system.m)
    es = euler_setup(system, U_grid, wl, wu, tau, lower, upper, AbstractionOptions(), np.zeros(system.n, bool))
    assert np.all(es.K_lo < lower) and np.all(es.K_hi > upper)
    X, U = _extreme_starts(lower, upper, system.U.lower, system.U.upper, rng, 6000)
    assert not _escapes(system, X, U, wl, wu, tau, es.K_lo, es.K_hi, rng).any()
    Xc, Uc = _extreme_starts(es.Kin_lo, es.Kin_hi, system.U.lower, system.U.upper, rng, 6000)
    assert not _escapes(system, Xc, Uc, wl, wu, es.h, es.K_lo, es.K_hi, rng, steps=40).any()
    if case == 1:   # pushes out through every face: a third of the margins is too little
        cut_lo, cut_hi = lower - (lower - es.K_lo) / 3, upper + (es.K_hi - upper) / 3
        assert _escapes(system, X, U, wl, wu, tau, cut_lo, cut_hi, rng).mean() > 0.01
    if case == 0:   # stabilizing: the margins are the positive floor, far below τ·sup|f|
        assert np.all(es.K_hi - upper < 1e-6) and np.all(lower - es.K_lo < 1e-6) and np.all(tau * es.F > 0.5)


def test_apriori_box_refused_when_trajectories_can_escape_every_box():
    """ẋ = x² + 1 + u from X' = [0, 1] blows up before τ = 2 (at π/4 from x = 1): no box holds the
    τ-flow, and the error says that — not that f is undefined somewhere."""
    import casadi as ca

    from designer import ControlSystem, ModelError

    x, u = ca.SX.sym("x"), ca.SX.sym("u")
    s = ControlSystem("blowup", x, u, ca.SX(0, 1), x**2 + 1 + u, ([0.0], [1.0]), ([0.0], [0.5]))
    with pytest.raises(ModelError, match=r"'blowup': no a-priori enclosure of the τ-flow found at τ = 2 .*smaller τ"):
        abstract(s, Grid.from_box([0.0], [1.0], 0.05), Grid.from_box([0.0], [0.5], 0.25), tau=2.0,
                 options=AbstractionOptions(relation="growth"))
