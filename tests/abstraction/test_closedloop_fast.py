"""The closed loop's fast vector field and margins (issue 11) against the generic path: per-class
sparse affine field + stacked nonlinear rows, and box-form margins on the whole state, must give the
same trajectories, margins and verdicts as ``fn_batch`` per class and the recursive ``margin``."""

from types import SimpleNamespace

import casadi as ca
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from models import small_pair_controllers

from abstraction.closedloop import _Integrator, _layout, simulate
from abstraction.verification import box_form, margin
from designer import Box, ControlSystem, Network
from designer.spec import BoxSet, Complement, Ellipsoid, Intersection, Polytope


def _mixed_network(gains=(2.0, 2.0)):
    """Three identical affine subsystems (one class) and two pendula (one nonlinear class; with other
    ``gains``, two classes of one shape), coupled in a ring so every class sees the others' states."""
    A = ca.DM([[-1.0, 1.0], [-1.0, -1.0]])
    X, U = Box([-2.0, -2.0], [2.0, 2.0]), Box([-3.0], [3.0])
    systems = []
    for k in range(3):
        x, u, w = ca.SX.sym(f"xa{k}", 2), ca.SX.sym(f"ua{k}"), ca.SX.sym(f"wa{k}", 2)
        systems.append(ControlSystem(f"a{k}", x, u, w, A @ x + ca.vertcat(0.3 * w[1], u + 0.2 * w[0]), X, U))
    for k in range(2):
        x, u, w = ca.SX.sym(f"xp{k}", 2), ca.SX.sym(f"up{k}"), ca.SX.sym(f"wp{k}")
        f = ca.vertcat(x[1], -gains[k] * ca.sin(x[0]) - 1.5 * x[1] + u + 0.2 * w)
        systems.append(ControlSystem(f"p{k}", x, u, w, f, X, U))
    names = [s.name for s in systems]
    coup = {f"a{k}": ((names[(k + 1) % 5], 1), (names[(k + 4) % 5], 0)) for k in range(3)}
    coup.update({f"p{k}": ((names[(k + 4) % 5], 1),) for k in range(2)})
    return Network(tuple(systems), coup)


def _integrators(gains=(2.0, 2.0), **kw):
    net = _mixed_network(gains)
    groups = np.array([0, 0, 0, 1, 1] if gains[0] == gains[1] else [0, 0, 0, 1, 2])
    members = [np.flatnonzero(groups == g) for g in range(groups.max() + 1)]
    sysg = [net.systems[m[0]] for m in members]
    offsets, widx = _layout(net)
    xcols = [offsets[m][:, None] + np.arange(2)[None] for m in members]
    wcols = [np.stack([widx[i] for i in m]) for m in members]
    # the design's fields the integrator reads (τ, classes, χ of the RK4 path's speed bound)
    chi = SimpleNamespace(upper=20.0)
    design = SimpleNamespace(tau=0.2, groups=groups, certification={n: SimpleNamespace(chi=chi) for n in net.names})
    regions = [Intersection((BoxSet([-1.5, -1.5], [1.5, 1.5]), Complement(BoxSet([-0.6, -1.0], [0.2, 1.0])))),
               Ellipsoid.ball([0.0, 0.0], 1.4)]                    # box form, and the generic margin
    regions += regions[1:] * (len(members) - 2)
    args = (net, design, members, sysg, xcols, wcols, regions, int(offsets[-1]))
    return (_Integrator(*args, "rk4", vector_field="fast", **kw),
            _Integrator(*args, "rk4", vector_field="generic", **kw), members)


def _generic_field(gen, members, R):
    """The network's ẋ class by class through each system's own ``fn_batch`` (the reference)."""
    def field(xv, uu):
        dx = np.empty_like(xv)
        for g, m in enumerate(members):
            s = gen.sysg[g]
            Xg = xv[:, gen.xcols[g]].reshape(-1, 2)
            Wg = xv[:, gen.wcols[g]].reshape(Xg.shape[0], s.p)
            dx[:, gen.xcols[g]] = s.fn_batch(Xg, uu[g].reshape(-1, 1), Wg).reshape(R, m.size, -1)
        return dx
    return field


def test_fast_field_gives_the_generic_trajectories_on_a_mixed_network():
    fast, gen, members = _integrators()
    assert fast.fast and not gen.fast and fast.nonlin == [1] and fast.generic == [1]
    rng = np.random.default_rng(3)
    R = 7
    x0 = rng.uniform(-1.6, 1.6, (R, fast.ntot))
    u = [rng.uniform(-3, 3, (R, m.size, 1)) for m in members]
    # the field itself, against the generic per-class evaluation
    generic_field = _generic_field(gen, members, R)

    assert np.allclose(fast.field(x0, u), generic_field(x0, u), rtol=0, atol=1e-12)
    m_f, bad_f = fast.margins(x0)
    m_g, bad_g = gen.margins(x0)
    assert np.array_equal(m_f, m_g) and np.array_equal(bad_f, bad_g) and bad_g.any() and (~bad_g).any()
    keep = np.arange(3)
    out_f = fast.period(x0, u, 12, m_f, fast.field, keep)
    out_g = gen.period(x0, u, 12, m_g, generic_field, keep)
    for a, b in zip(out_f, out_g):
        assert a.dtype == b.dtype and np.allclose(a, b, rtol=0, atol=1e-9)
    assert np.array_equal(out_f[4], out_g[4])          # the unsafe masks exactly
    # subsystems of different dimensions take the reduceat path of the per-subsystem reductions
    v = rng.standard_normal((4, R, fast.ntot))
    speed = fast._speed(v)
    fast.n_common = 0
    assert np.array_equal(fast.margins(x0)[0], m_g) and np.array_equal(fast._speed(v), speed)
    assert np.array_equal(speed, np.abs(v).reshape(4, R, 5, 2).max(axis=-1))


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10**6))
def test_box_form_margin_is_the_recursive_margin(seed):
    """Random boxes minus random holes, as nested intersections: box_form's closed form equals
    :func:`margin` bit for bit (and sets that are not in box form are refused)."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 4))

    def box():
        c, r = rng.uniform(-1, 1, n), rng.uniform(0.05, 1, n)
        return BoxSet(c - r, c + r)

    parts = [box() for _ in range(int(rng.integers(1, 3)))]
    parts += [Complement(box()) for _ in range(int(rng.integers(0, 3)))]
    s = Intersection((Intersection(tuple(parts[:1])), *parts[1:])) if len(parts) > 1 else parts[0]
    lo, hi, holes = box_form(s)
    x = rng.uniform(-2, 2, (64, n))
    ref = np.minimum(x - lo, hi - x).min(axis=1)
    for a, b in holes:
        ref = np.minimum(ref, np.maximum(a - x, x - b).max(axis=1))
    assert np.array_equal(ref, margin(s, x))
    assert box_form(Polytope(np.eye(n), np.ones(n))) is None
    assert box_form(Intersection((box(), Complement(Ellipsoid.ball(np.zeros(n), 0.5))))) is None


def test_simulate_fast_and_generic_agree():
    """End to end on the small pair: same trajectories (to 1e-9), abstract traces and verdict counts."""
    ctrls = small_pair_controllers()
    a = simulate(ctrls, runs=8, static=False, integrator="rk4", vector_field="fast")
    b = simulate(ctrls, runs=8, static=False, integrator="rk4", vector_field="generic")
    assert np.allclose(a.samples, b.samples, rtol=0, atol=1e-9) and np.allclose(a.dense, b.dense, rtol=0, atol=1e-9)
    assert np.array_equal(a.abstract, b.abstract) and np.array_equal(a.reach_step, b.reach_step)
    for k in ("relation_violations", "safety_violations", "unreached", "late", "domain_violations"):
        assert getattr(a, k) == getattr(b, k), k
    assert abs(a.min_margin - b.min_margin) < 1e-9 and a.ok and b.ok


def test_top_powers_are_the_top_rows_of_the_powers(rng):
    """_top_powers (rows :n of F^j, preallocated doubling) against the full powers, for K not a power of
    two and at the block cap's typical sizes."""
    from scipy.linalg import expm

    from abstraction.closedloop import _top_powers
    from abstraction.verification import _powers

    for n, K in ((1, 1), (3, 7), (6, 20), (10, 33)):
        A = rng.normal(size=(n, n)) - 2 * np.eye(n)
        aug = np.zeros((2 * n, 2 * n))
        aug[:n, :n], aug[:n, n:] = A, np.eye(n)
        F = expm(aug * 0.05)
        got = _top_powers(F, n, K)
        want = _powers(F, K)[1:, :n]
        assert got.shape == (K, n, 2 * n) and np.allclose(got, want, rtol=1e-12, atol=1e-14)
        assert np.allclose(got[0], F[:n]) and np.allclose(got[-1], np.linalg.matrix_power(F, K)[:n], rtol=1e-10)


def test_exact_flow_cache_stays_within_what_the_plan_charges():
    """The exact network flow's operator cache (Integrator._ops) over every refinement level a run may
    use never holds more than abstraction.memory.exact_flow_bytes, which the memory plan charges the
    simulation (120 states: the size of a user's 60 two-state rooms, whose simulation had peaked at 2×
    the plan)."""
    from types import SimpleNamespace

    from abstraction import closedloop as C
    from abstraction.memory import exact_flow_bytes

    n = 120
    integ = object.__new__(C._Integrator)
    integ.ntot, integ.tau, integ.A, integ._cache = n, 0.3, -np.eye(n), {}
    net = SimpleNamespace(systems=[SimpleNamespace(n=2, is_affine=True)] * 60)
    bound = exact_flow_bytes(net, 20)
    most = 0
    K = 20
    while K <= 1 << 12:
        integ._ops(K, C.exact_block(K, n))
        most = max(most, sum(v[0].base.nbytes for v in integ._cache.values()))
        K *= 2
    assert 0 < most <= bound <= C.EXACT_CACHE_BYTES + (C.exact_block(1 << 14, n) + 1) * n * 2 * n * 8
    assert exact_flow_bytes(SimpleNamespace(systems=[SimpleNamespace(n=2, is_affine=False)]), 20) == 0


def test_a_blown_up_state_is_unsafe_in_the_closed_loop_margins():
    """A NaN or ±inf state (a simulation that blew up) has margin −inf and is unsafe, for the box-form
    and the generic margins alike (NaN ≤ 0 is False: it used to count as safe)."""
    fast, gen, members = _integrators()
    x0 = np.zeros((3, fast.ntot))
    x0[:, 0:6:2] = 1.0                         # subsystems 0–2 at (1, 0): safe (right of the obstacle)
    x0[0, 0] = np.nan                          # subsystem 0 (box form)
    x0[1, 7] = np.inf                          # subsystem 3 (the ellipsoid: generic margin)
    x0[2, 9] = np.nan                          # subsystem 4
    for integ in (fast, gen):
        with np.errstate(invalid="ignore"):    # NaN − lo: the strict numerics of conftest would raise
            m, bad = integ.margins(x0)
        # the box form's NaN margin becomes −inf; the generic (bisection) margin of an outside point is ≤ 0
        assert m[0, 0] == -np.inf and m[1, 3] <= 0 and m[2, 4] <= 0
        assert bad[0, 0] and bad[1, 3] and bad[2, 4]
        assert bad.sum() == 3


def test_nonlinear_classes_of_one_shape_are_one_compiled_call():
    """Two pendula with other gains are two classes of one shape: the fast field evaluates both in one
    compiled call, each row with its own class's constants — the generic per-class field gives the same
    derivatives (a kernel that mixed up the rows' constants would not), and the same periods."""
    fast, gen, members = _integrators(gains=(2.0, 3.1))
    assert fast.nonlin == [1, 2] and len(fast._shapes) == 1 and fast._shapes[0][0] == [1, 2]
    rng = np.random.default_rng(5)
    R = 6
    x0 = rng.uniform(-1.6, 1.6, (R, fast.ntot))
    u = [rng.uniform(-3, 3, (R, m.size, 1)) for m in members]
    generic_field = _generic_field(gen, members, R)
    want = generic_field(x0, u)
    assert np.allclose(fast.field(x0, u), want, rtol=0, atol=1e-12)
    assert not np.allclose(want[:, 7], want[:, 9])        # the two gains differ where it shows: ẋ₂ of p0, p1
    m_f, _ = fast.margins(x0)
    out_f = fast.period(x0, u, 12, m_f, fast.field, np.arange(2))
    out_g = gen.period(x0, u, 12, gen.margins(x0)[0], generic_field, np.arange(2))
    for a, b in zip(out_f, out_g):
        assert np.allclose(a, b, rtol=0, atol=1e-9)


def test_lookahead_of_an_affine_subsystem_is_its_exact_flow():
    """The starts' lookahead (closedloop._lookahead_margin) of an affine subsystem samples the exact flow;
    against RK4 at 100× finer steps of the same subsystem (the generic path, is_affine hidden) its
    margins agree to RK4's error, and a margin that misses a sub-sample (the start only) is visibly off."""
    from abstraction.closedloop import _lookahead_margin

    s = _mixed_network().systems[0]
    region = Intersection((BoxSet([-2.0, -2.0], [2.0, 2.0]), Complement(BoxSet([-0.6, -1.0], [0.2, 1.0]))))
    rng = np.random.default_rng(3)
    X = rng.uniform(-1.8, 1.8, (40, 2))
    U = rng.uniform(-3.0, 3.0, (40, 1))
    lo, hi = np.array([-2.0, -2.0]), np.array([2.0, 2.0])
    got = _lookahead_margin(s, region, X, U, lo, hi, 0.4)
    generic = SimpleNamespace(n=s.n, p=s.p, is_affine=False, fn_batch=s.fn_batch)
    fine = _lookahead_margin(generic, region, X, U, lo, hi, 0.4, steps=1000)
    # the fine RK4 sees 100 samples between each of ours: ours may only be larger (fewer samples), by
    # at most the flow's speed × half a sub-step
    speed = np.abs(s.fn_batch(X, U, np.zeros((40, 2)))).max()
    assert np.all(got >= fine - 1e-9) and np.all(got - fine <= 0.5 * 0.04 * 3 * speed)
    exact_at_samples = _lookahead_margin(generic, region, X, U, lo, hi, 0.4, steps=10)
    assert np.allclose(got, exact_at_samples, atol=1e-6)        # RK4 at h = 0.04 is close to the exact flow
    assert not np.allclose(got, margin(region, X), atol=1e-3)    # and the flow moved the states
