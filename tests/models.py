"""Small models shared by the tests (not part of the library)."""

import functools

import casadi as ca
import numpy as np

from designer import Box, ControlSystem, Network


def pendulum_network(coupling: float = 0.2) -> Network:
    """A damped pendulum ``pend`` driven by a nonlinear neighbour ``drv`` through ``drv.x[1]``."""
    x, u, w = ca.SX.sym("xp", 2), ca.SX.sym("up"), ca.SX.sym("wp")
    f = ca.vertcat(x[1], -2.0 * ca.sin(x[0]) - 1.5 * x[1] + u + coupling * w)
    p = ControlSystem("pend", x, u, w, f, Box([-1.0, -1.5], [1.0, 1.5]), Box([-1], [1]))
    z, v = ca.SX.sym("zq", 2), ca.SX.sym("vq")
    q = ControlSystem("drv", z, v, ca.SX.sym("wq", 0), ca.vertcat(-z[0] + v, -z[1] + 0.5 * ca.sin(z[0])),
                      Box([-1, -1], [1, 1]), Box([-1], [1]))
    return Network((p, q), {"pend": (("drv", 1),)})


def rk4(system, X, U, w_of_t, tau, steps=200):
    """Fixed-step RK4 of ``system`` from rows X (k, n) with inputs U (k, m); ``w_of_t(t) -> (k, p)``."""
    h = tau / steps
    f = system.fn_batch
    t = 0.0
    for _ in range(steps):
        k1 = f(X, U, w_of_t(t))
        k2 = f(X + 0.5 * h * k1, U, w_of_t(t + 0.5 * h))
        k3 = f(X + 0.5 * h * k2, U, w_of_t(t + 0.5 * h))
        k4 = f(X + h * k3, U, w_of_t(t + h))
        X = X + (h / 6) * (k1 + 2 * k2 + 2 * k3 + k4)
        t += h
    return X


def in_post(grid, lo, hi, P, slack=1e-9):
    """Row-wise: is some grid point of the index box [lo, hi] within η (∞) of point P?"""
    a = np.ceil((P - grid.first - grid.eta) / grid.spacing - slack)
    b = np.floor((P - grid.first + grid.eta) / grid.spacing + slack)
    return np.all((np.maximum(a, lo) <= np.minimum(b, hi)), axis=1)


def small_pair(coupling: float = 0.2):
    """Two identical cascade-like systems ``a``, ``b`` coupled through each other's x[1], with different
    targets (so two controllers, on one certificate); small abstractions (≈ 5600 states × 39 inputs)
    keep the closed-loop and static-check tests fast."""
    from designer.spec import BoxSet, Complement, Ellipsoid, Intersection, ReachAvoid

    A = ca.DM([[-1.0, 1.0], [-1.0, -1.0]])
    X, U = Box([-2.0, -2.0], [2.0, 2.0]), Box([-3.0], [3.0])
    obstacle = BoxSet([-0.6, -1.0], [0.2, 1.0])
    systems, specs = [], {}
    for name, target in (("a", [1.1, 0.0]), ("b", [-1.3, 0.0])):
        x, u, w = ca.SX.sym(f"x{name}", 2), ca.SX.sym(f"u{name}"), ca.SX.sym(f"w{name}")
        systems.append(ControlSystem(name, x, u, w, A @ x + ca.vertcat(0, u + coupling * w), X, U))
        specs[name] = ReachAvoid(Ellipsoid.ball(target, 0.7),
                                 Intersection((BoxSet(X.lower, X.upper), Complement(obstacle))))
    return Network(tuple(systems), {"a": (("b", 1),), "b": (("a", 1),)}, specs)


SMALL_TUNING = dict(tau_cap=0.3, max_inputs=41, tau_points=5, golden_steps=2)


@functools.lru_cache(maxsize=None)
def small_pair_controllers(tube_mask: bool = True):
    """Synthesized controllers of :func:`small_pair` (cached per test process); ``tube_mask=False``
    synthesizes the same design with the inter-sample tube mask removed (``allowed=None``), the
    mutation that keeps safety at sampling instants only."""
    from abstraction import closedloop
    from abstraction.pipeline import RunOptions, run
    from designer.tuning import TuningOptions

    ctrls = run(small_pair(), options=RunOptions(tuning=TuningOptions(**SMALL_TUNING)),
                stop_after="synthesize").controllers
    if tube_mask:
        return ctrls
    orig = closedloop.intersample_allowed
    closedloop.intersample_allowed = lambda system, states, inputs, **kw: np.ones((states.size, inputs.size), bool)
    try:
        return closedloop.synthesize_network(ctrls.network, ctrls.design)
    finally:
        closedloop.intersample_allowed = orig


def run_cli(argv: list[str]) -> tuple[int, str, str]:
    """Run the ``dbsynth`` console entry point in-process; returns (exit code, stdout, stderr)."""
    import contextlib
    import io
    import sys

    from abstraction import cli

    old = sys.argv
    sys.argv = ["dbsynth", *argv]
    out, err = io.StringIO(), io.StringIO()
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                cli.main()
                rc = 0
            except SystemExit as exc:
                rc = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    finally:
        sys.argv = old
    return rc, out.getvalue(), err.getvalue()


def dense_violations(sysm, region, X, U, eps, W, rng, tau, *, pieces=4, steps_per_piece=50) -> int:
    """Pairs (x̂, û) whose sampled real trajectory leaves ``region`` on dense time: a start anywhere in
    B∞(x̂, ε) (corners favoured), piecewise-constant neighbour signals in W (bang-bang half the time),
    RK4 with ``pieces × steps_per_piece`` fine steps over one period ``tau``, checked at every step."""
    k, n = X.shape
    corners = np.where(rng.random((k, n)) < 0.5, -1.0, 1.0)
    off = np.where(rng.random((k, 1)) < 0.5, corners, rng.uniform(-1, 1, (k, n))) * eps
    Q = X + off
    bad = ~region.contains_ball(Q, 0.0)
    h = tau / (pieces * steps_per_piece)
    for _ in range(pieces):
        bang = rng.random((k, 1)) < 0.5
        w = np.where(bang, np.where(rng.random((k, sysm.p)) < 0.5, W.lower, W.upper),
                     rng.uniform(W.lower, W.upper, (k, sysm.p)))
        for _ in range(steps_per_piece):
            k1 = sysm.fn_batch(Q, U, w)
            k2 = sysm.fn_batch(Q + 0.5 * h * k1, U, w)
            k3 = sysm.fn_batch(Q + 0.5 * h * k2, U, w)
            k4 = sysm.fn_batch(Q + h * k3, U, w)
            Q = Q + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            bad |= ~region.contains_ball(Q, 0.0)
    return int(bad.sum())
