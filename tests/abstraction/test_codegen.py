"""Compiled posts (abstraction._codegen): the generated field equals CasADi, the fused kernels give the
numpy engine's boxes exactly, the on-disk cache is hit by a fresh process, unsupported ops fall back."""

import os
import subprocess
import sys
import textwrap
import warnings

import casadi as ca
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from abstraction import AbstractionOptions, Grid, abstract
from abstraction import _codegen as cg
from designer import ControlSystem
from designer.errors import UserError

pytestmark = pytest.mark.skipif(not cg.HAVE_NUMBA, reason="numba not installed")


def _zoo():
    x = ca.SX.sym("x", 3)
    a, b, c = x[0], x[1], x[2]
    exprs = [
        ca.sin(a) * b, ca.cos(b) - c, ca.tan(0.3 * a), ca.exp(c), ca.log(a), ca.log1p(b), ca.expm1(c), a ** b,
        b ** 3, ca.sqrt(c), ca.tanh(b), ca.sinh(a), ca.cosh(b), ca.asin(0.5 * a), ca.acos(0.5 * b), ca.atan(c),
        ca.asinh(a), ca.acosh(2 + c), ca.atanh(0.5 * b), ca.atan2(a, b), ca.fabs(a), ca.sign(b), ca.floor(2 * c),
        ca.ceil(2 * a), ca.fmin(a, b), ca.fmax(b, c), ca.fmod(a, 0.3), ca.erf(b), ca.copysign(a, b),
        ca.if_else(a > 0.2, b, c), ca.if_else(a == b, 1.0, c), a < b, a <= c, a == a, a != b,
        ca.logic_and(a > 0, b > 0), ca.logic_or(a > 0, c > 0), ca.logic_not(b > 0), 1 / a, a / b, 2 * c, -a,
        ca.hypot(a, c),
    ]
    return x, exprs


def test_generated_field_equals_casadi_on_a_zoo_of_operations(rng):
    x, exprs = _zoo()
    fn = ca.Function("zoo", [x], [ca.vertcat(*exprs)])
    mod = cg.compile_function(fn)
    assert mod is not None
    Z = rng.uniform(-2, 2, (4000, 3))
    Z[:50, 1] = Z[:50, 0]                               # ties for ==, <=, if_else(a == b)
    Z[50:60] = 0.0                                      # zeros for sign, 1/a, log
    out = np.empty((Z.shape[0], len(exprs)))
    mod.rows(Z, out)
    ref = np.asarray(fn.map(Z.shape[0])(Z.T), float).T
    with np.errstate(all="ignore"):
        assert np.array_equal(np.isnan(out), np.isnan(ref))
        fin = np.isfinite(ref)
        assert np.array_equal(out[~fin & ~np.isnan(ref)], ref[~fin & ~np.isnan(ref)])   # same ±inf
        assert np.allclose(out[fin], ref[fin], rtol=1e-13, atol=1e-300)
    # the generated scalar function itself (not only the row kernel)
    assert np.allclose(np.array(mod.vf(0.7, 0.4, 1.3)), np.asarray(fn([0.7, 0.4, 1.3]), float).ravel(), rtol=1e-13)


# --- compiled posts == numpy posts ------------------------------------------------------------------
def _family(kind: str) -> ControlSystem:
    """Small model families whose coefficients are the coupling input w (w_lower = w_upper = w): one
    compiled kernel per family serves every random model of it."""
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    if kind == "affine":        # affine in (x, u) for fixed w; f does not depend on x₀ (translation-invariant)
        w = ca.SX.sym("w", 3)
        f = ca.vertcat(x[1], w[0] * x[1] + w[1] * u[0] + w[2])
        X = ([-1, -1], [1, 1])
    else:                       # nonlinear and switched (if_else on the input and on the state)
        w = ca.SX.sym("w", 3)
        f = ca.vertcat(x[1] + 0.1 * ca.if_else(u[0] == 1, x[0], -x[0]),
                       -w[0] * ca.sin(x[0]) - w[1] * x[1] + u[0] + ca.if_else(x[0] > w[2], 0.1, -0.1))
        X = ([-1, -1], [1, 1])
    return ControlSystem(f"cg_{kind}", x, u, w, f, X, ([-1], [1]))


_SYSTEMS = {k: _family(k) for k in ("affine", "nonlinear")}


def _growth(L):
    def g(r, u, tau):
        return r * np.exp(L * tau) + 0.01 * np.abs(u[:, :1])
    return g


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(fam=st.sampled_from(["affine", "nonlinear"]), how=st.sampled_from(["rk4", "growth", "bisimulation"]),
       w=st.lists(st.floats(-1.5, 1.5), min_size=3, max_size=3), eta=st.floats(0.03, 0.2),
       tau=st.floats(0.05, 0.4), substeps=st.integers(1, 6), omega=st.sampled_from([0.25, 0.5, 1.0]))
def test_compiled_posts_equal_numpy_posts(fam, how, w, eta, tau, substeps, omega):
    sysm = _SYSTEMS[fam]
    states = Grid.from_box(sysm.X.lower, sysm.X.upper, eta)
    inputs = Grid.from_box([-1], [1], omega)
    if how == "rk4":
        base = dict(relation="growth", integrator="rk4", growth_bound=_growth(2.0))
    else:
        base = dict(relation=how)
    out = {}
    for engine in ("numpy", "numba"):
        opts = AbstractionOptions(substeps=substeps, engine=engine, chunk_pairs=64, **base)
        out[engine] = abstract(sysm, states, inputs, tau=tau, w_lower=w, w_upper=w, options=opts)
    a, b = out["numpy"], out["numba"]
    assert a.stats["engine"] == "numpy" and b.stats["engine"] == "numba"
    assert a.lo.dtype == b.lo.dtype == np.int16
    np.testing.assert_array_equal(a.valid, b.valid)
    np.testing.assert_array_equal(a.lo, b.lo)
    np.testing.assert_array_equal(a.hi, b.hi)


def test_compiled_posts_equal_numpy_posts_on_the_switched_converter():
    """The benchmark's model (if_else on the mode, user growth bound, RK4) on a coarse grid."""
    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "..", "benchmarks"))
    import general

    sysm = general.converter()
    states = Grid.from_box([0.649, 4.949], [1.65, 5.95], 5e-3)
    inputs = Grid.from_box([1], [2], 0.5)
    res = []
    for engine in ("numpy", "numba"):
        opts = AbstractionOptions(relation="growth", integrator="rk4", substeps=5, growth_bound=general.growth,
                                  engine=engine)
        res.append(abstract(sysm, states, inputs, tau=general.TAU, options=opts))
    assert res[1].stats["engine"] == "numba"
    assert res[0].transition_count() == res[1].transition_count() > 0
    np.testing.assert_array_equal(res[0].lo, res[1].lo)
    np.testing.assert_array_equal(res[0].hi, res[1].hi)


# --- cache, fallback, options -----------------------------------------------------------------------
_CHILD = textwrap.dedent("""
    import casadi as ca, numpy as np
    from abstraction import _codegen as cg
    x = ca.SX.sym("x", 2)
    mod = cg.compile_function(ca.Function("cachetest", [x], [ca.vertcat(ca.sin(x[0]) * x[1], x[0] ** 2)]))
    out = np.empty((3, 2))
    mod.rows(np.arange(6.0).reshape(3, 2), out)
    assert np.allclose(out[:, 1], [0.0, 4.0, 16.0])
    print(sum(mod.rows.stats.cache_hits.values()), sum(mod.rows.stats.cache_misses.values()), mod.__file__)
""")


def test_kernel_cache_is_hit_in_a_fresh_process(tmp_path):
    env = dict(os.environ, DBSYNTH_CACHE_DIR=str(tmp_path))
    env.pop("DBSYNTH_KERNEL_DIR", None)       # it would take precedence over the fresh directory
    root = os.path.join(os.path.dirname(__file__), "..", "..")
    env["PYTHONPATH"] = os.pathsep.join([os.path.abspath(root), env.get("PYTHONPATH", "")])

    def child():
        r = subprocess.run([sys.executable, "-c", _CHILD], env=env, capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr
        hits, misses, path = r.stdout.split()
        return int(hits), int(misses), path

    h1, m1, p1 = child()
    h2, m2, p2 = child()
    assert (h1, m1) == (0, 1)                 # first process compiles
    assert (h2, m2) == (1, 0)                 # the second loads numba's cache of the same generated file
    assert p1 == p2 and os.path.dirname(p1) == str(tmp_path)
    assert not [f for f in os.listdir(tmp_path) if f.endswith(".tmp")]   # temp files were replaced


def test_unsupported_operation_falls_back_to_numpy_with_one_warning(monkeypatch):
    monkeypatch.setattr(cg, "_WARNED", set())
    x, u = ca.SX.sym("x", 1), ca.SX.sym("u", 1)
    sysm = ControlSystem("cg_erfinv", x, u, ca.SX(0, 1), -x + 0.1 * ca.erfinv(0.5 * ca.tanh(x)) + u,
                         ([-1], [1]), ([-1], [1]))
    states, inputs = Grid.from_box([-1], [1], 0.05), Grid.from_box([-1], [1], 0.5)
    opts = AbstractionOptions(relation="growth", integrator="rk4", growth_bound=_growth(1.0))
    with pytest.warns(RuntimeWarning, match="'erfinv'"):
        ab = abstract(sysm, states, inputs, tau=0.1, options=opts)
    assert ab.stats["engine"] == "numpy" and "numpy engine" in ab.params["method"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")                  # once: the second abstraction is silent
        ab2 = abstract(sysm, states, inputs, tau=0.1, options=opts)
    ref = abstract(sysm, states, inputs, tau=0.1, options=AbstractionOptions(
        relation="growth", integrator="rk4", growth_bound=_growth(1.0), engine="numpy"))
    for a in (ab, ab2):
        np.testing.assert_array_equal(a.lo, ref.lo)
        np.testing.assert_array_equal(a.hi, ref.hi)


def test_engine_option_is_validated():
    with pytest.raises(UserError, match="engine.*'gpu'"):
        AbstractionOptions(engine="gpu")


# --- object code loaded without numba (abstraction._native) ------------------------------------------
_NATIVE_CHILD = textwrap.dedent("""
    import sys
    import casadi as ca, numpy as np
    from abstraction import AbstractionOptions, Grid, abstract, solve_reach, solve_safety, solve_reach_avoid
    from designer import ControlSystem
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u")
    f = ca.vertcat(-x[0] + 0.5 * x[1], ca.if_else(u > 0.5, -x[1] - 0.2 * ca.sin(x[0]), -0.8 * x[1] + 0.1 * x[0] * x[1])
                   + 0.2 * (u - 0.5))
    sysm = ControlSystem("native_child", x, u, ca.SX(0, 1), f, ([-1, -1], [1, 1]), ([0], [1]))
    states, inputs = Grid.from_box([-1, -1], [1, 1], 0.02), Grid.from_box([0], [1], 0.25)
    gb = lambda r, uu, tau: r * np.exp(0.5 * tau)
    res = {}
    for eng in ("auto", "numpy"):
        opts = AbstractionOptions(relation="growth", integrator="rk4", substeps=3, growth_bound=gb, engine=eng)
        res[eng] = abstract(sysm, states, inputs, tau=0.1, options=opts)
        # the derived Euler enclosure (the other fused kernel), both relations
        for rel in ("growth", "bisimulation"):
            eo = AbstractionOptions(relation=rel, substeps=3, engine=eng)
            res[eng, rel] = abstract(sysm, states, inputs, tau=0.1, options=eo)
    for rel in ("growth", "bisimulation"):
        e1, e2 = res["auto", rel], res["numpy", rel]
        assert e1.stats["engine"] == "numba" and e2.stats["engine"] == "numpy"
        assert np.array_equal(e1.lo, e2.lo) and np.array_equal(e1.hi, e2.hi) and np.array_equal(e1.valid, e2.valid)
    a, b = res["auto"], res["numpy"]
    assert a.stats["engine"] == "numba" and b.stats["engine"] == "numpy"
    assert np.array_equal(a.lo, b.lo) and np.array_equal(a.hi, b.hi) and np.array_equal(a.valid, b.valid)
    p = states.points()
    safe = np.all(np.abs(p) <= 0.8, axis=1)
    target = np.all(np.abs(p) <= 0.15, axis=1)
    for solve, args in ((solve_safety, (safe,)), (solve_reach, (target,)), (solve_reach_avoid, (target, safe))):
        c1, c2 = solve(a, *args), solve(a, *args, engine="numpy")
        for k, v in c1.arrays().items():
            assert np.array_equal(v, c2.arrays()[k]), (solve.__name__, k)
    print("numba" in sys.modules, int(solve_safety(a, safe).domain_size))
""")


def test_kernels_load_without_numba_in_a_fresh_process(tmp_path):
    """First process: numba compiles the post, safety and reach kernels and stores their object code;
    second process: the same results (equal to the numpy engines) without importing numba."""
    env = dict(os.environ, DBSYNTH_CACHE_DIR=str(tmp_path))
    env.pop("DBSYNTH_KERNEL_DIR", None)       # it would take precedence over the fresh directory
    root = os.path.join(os.path.dirname(__file__), "..", "..")
    env["PYTHONPATH"] = os.pathsep.join([os.path.abspath(root), env.get("PYTHONPATH", "")])

    def child():
        r = subprocess.run([sys.executable, "-c", _NATIVE_CHILD], env=env, capture_output=True, text=True,
                           timeout=600)
        assert r.returncode == 0, r.stderr
        loaded, won = r.stdout.split()
        return loaded == "True", int(won)

    first, second = child(), child()
    assert first[0] and not second[0]          # numba compiled once, then never imported
    assert first[1] == second[1] > 0
    assert [f for f in os.listdir(tmp_path) if f.endswith(".o")]
    assert not [f for f in os.listdir(tmp_path) if f.endswith(".tmp")]


def test_native_kernel_refuses_objects_that_can_raise_or_allocate():
    """An object file whose externals include numba's raise or allocation runtime is not loaded (the
    dispatcher runs instead); the stubs and libm are accepted."""
    from abstraction import _native

    llvm = _native._llvm()
    if llvm is None:
        pytest.skip("llvmlite unavailable")
    ll, _ = llvm
    assert _native._resolvable(ll, "sin") and _native._resolvable(ll, "NRT_MemInfo_call_dtor")
    for name in ("numba_do_raise", "NRT_MemInfo_alloc_aligned", "numba_unpickle", "no_such_symbol_xyz"):
        assert not _native._resolvable(ll, name)


def test_kernel_dir_variable_separates_kernels_from_the_result_cache(monkeypatch, tmp_path):
    """$DBSYNTH_KERNEL_DIR (kernels only) takes precedence over $DBSYNTH_CACHE_DIR (kernels and results)."""
    from abstraction import _codegen, _native
    from abstraction.cache import default_cache_dir

    monkeypatch.setenv("DBSYNTH_CACHE_DIR", str(tmp_path / "all"))
    monkeypatch.delenv("DBSYNTH_KERNEL_DIR", raising=False)
    assert _native.cache_dir() == _codegen.cache_dir() == tmp_path / "all"
    monkeypatch.setenv("DBSYNTH_KERNEL_DIR", str(tmp_path / "k"))
    assert _native.cache_dir() == _codegen.cache_dir() == tmp_path / "k"
    assert default_cache_dir() == tmp_path / "all"      # the result cache does not move


def test_compiling_a_kernel_is_announced(monkeypatch, tmp_path):
    """A kernel compiled on first use (an empty kernel directory) tells the pipeline's progress first:
    a first run otherwise sat silently on one progress line for 5–30 s per model."""
    import uuid

    from abstraction._native import NativeKernel, compile_notices

    monkeypatch.setenv("DBSYNTH_KERNEL_DIR", str(tmp_path))

    def _twice_py(a, out):
        for i in range(a.size):
            out[i] = 2.0 * a[i]

    def factory():
        import numba

        return numba.njit(cache=False, nogil=True, error_model="numpy")(_twice_py)

    kern = NativeKernel(factory, f"test-{uuid.uuid4().hex}", "twice")
    seen: list[str] = []
    a, out = np.arange(4.0), np.zeros(4)
    with compile_notices(seen.append):
        kern(a, out)
    assert np.array_equal(out, 2 * a)
    assert seen and seen[0].startswith("compiling the twice kernel") and str(tmp_path) in seen[0]


_STORE_THEN_NUMBA = textwrap.dedent("""
    import numpy as np
    import numba
    import casadi as ca
    from abstraction import _codegen as cg
    from abstraction._kernels import box_extrema
    numba.njit(lambda a: a + 1)(1)      # numba's helpers are in the process's symbol table
    k = np.arange(12, dtype=np.int32)
    a, b = np.empty(1, np.int64), np.empty(1, np.int64)
    box_extrema(k, np.ones(12, np.uint8), np.array([4, 1]), np.zeros((1, 2), np.int64),
                np.array([[2, 3]]), a, b, np.empty(2, np.int64))   # numba loaded: stored for the next process
    x = ca.SX.sym("x", 2)
    mod = cg.compile_function(ca.Function("f", [x], [ca.vertcat(ca.sin(x[0]), x[0] * x[1])]))
    Z = np.random.default_rng(0).uniform(-1, 1, (500, 2))
    out = np.empty((500, 2))
    mod.rows(Z, out)                    # a nogil numba kernel compiled after the store
    print(int(a[0]), int(b[0]), bool(np.allclose(out[:, 1], Z[:, 0] * Z[:, 1])))
""")


def test_a_kernel_stored_in_a_numba_process_leaves_numba_working(tmp_path):
    """Storing a kernel's object file for the next process, in a process where numba is loaded, must
    not replace numba's GIL helpers in the symbol table: numba's later nogil kernels then died with
    "Fatal Python error: PyEval_SaveThread" (a clean clone's test session, 2026-12-15)."""
    root = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))
    env = dict(os.environ, DBSYNTH_KERNEL_DIR=str(tmp_path / "kernels"), NUMBA_CACHE_DIR=str(tmp_path / "numba"),
               PYTHONPATH=os.pathsep.join([root, os.environ.get("PYTHONPATH", "")]))
    r = subprocess.run([sys.executable, "-c", _STORE_THEN_NUMBA], env=env, capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.split() == ["11", "1", "True"], r.stdout
    assert list((tmp_path / "kernels").glob("*.json"))        # the object file was stored


@pytest.mark.parametrize("which", ["cubic-2d", "trig-coupled", "no-coupling-3d"])
def test_fused_rk4_rows_equal_the_numpy_rk4(which, rng):
    """The static check's fused RK4 (``rk4_rows``, its own kernel in the generated module) against
    :func:`designer.integrate.rk4` with the numpy field: the same bits for a polynomial field, within
    1e-13 for sin/tanh (the C library against numpy's loops), with and without a coupling input; the
    kernel may write in place and runs over thread ranges."""
    from designer.integrate import rk4

    x, u = ca.SX.sym("x", 2), ca.SX.sym("u")
    if which == "cubic-2d":
        w = ca.SX.sym("w")
        f = ca.vertcat(x[1], -x[0] - 0.5 * x[1] - 0.3 * x[0] ** 3 + u + 0.2 * w)
    elif which == "trig-coupled":
        w = ca.SX.sym("w", 2)
        f = ca.vertcat(x[1] + 0.1 * ca.tanh(w[1]), -2 * ca.sin(x[0]) - 1.5 * x[1] + u + 0.2 * w[0])
    else:
        x, w = ca.SX.sym("x", 3), ca.SX(0, 1)
        f = ca.vertcat(-x[0] + u, x[0] * x[2] - x[1], -x[2] + x[0] ** 2)
    n = int(x.numel())
    s = ControlSystem(which, x, u, w, f, ([-2.0] * n, [2.0] * n), ([-1.0], [1.0]))
    kern = cg.compile_system(s, "rk4")
    k = 20_000
    X = rng.uniform(-2, 2, (k, s.n))
    U = rng.uniform(-1, 1, (k, s.m))
    W = rng.uniform(-1, 1, (k, s.p))
    want = rk4(s.fn_batch, X, U, W, 0.3, 25)
    got = cg.rk4_rows(kern, X, U, W, 0.3 / 25, 25)
    if which == "trig-coupled":
        assert np.max(np.abs(got - want)) < 1e-13
    else:
        assert np.array_equal(got, want)
    Y = X.copy()
    for _ in range(25):                     # step by step, in place: what the tube check does
        cg.rk4_rows(kern, Y, U, W, 0.3 / 25, 1, out=Y)
    assert np.max(np.abs(Y - want)) < 1e-12


# --- one kernel per model shape ---------------------------------------------------------------------
def _duffing(damp: float, cubic: float, gain: float, power: int = 3) -> ControlSystem:
    x, u, w = ca.SX.sym("x", 2), ca.SX.sym("u"), ca.SX.sym("w")
    f = ca.vertcat(x[1] - 0.5 * x[0], -x[0] - damp * x[1] - cubic * x[0] ** power + gain * u + 0.2 * w)
    return ControlSystem(f"duff_{damp}_{cubic}", x, u, w, f, ([-2, -2], [2, 2]), ([-1.5], [1.5]))


def test_systems_differing_in_coefficients_share_one_compiled_kernel_and_keep_their_own_posts():
    """A heterogeneous network (one model, other coefficients) compiles each kernel once; each system's
    constants are bound to its own kernel object, so every system still gets exactly the numpy
    engine's boxes — a kernel that kept the first system's coefficients would fail here."""
    systems = [_duffing(0.5, 0.3, 1.1), _duffing(0.9, 0.05, 1.3), _duffing(1.4, 0.2, 0.8)]
    kerns = [cg.compile_system(s, "euler") for s in systems]
    assert len({k.key for k in kerns}) == 1 and len({k.post.kernel for k in kerns}) == 1
    assert len({k.rk4_rows.kernel for k in kerns + [cg.compile_system(s, "rk4") for s in systems]}) == 1
    assert len({k.K.tobytes() for k in kerns}) == 3
    # the exponent stays in the source (x³ and x² are different shapes)
    assert cg.compile_system(_duffing(0.5, 0.3, 1.1, power=2), "euler").key != kerns[0].key
    states = Grid.from_box([-2, -2], [2, 2], 0.1)
    inputs = Grid.from_box([-1.5], [1.5], 0.5)
    posts = []
    for s in systems:
        out = {e: abstract(s, states, inputs, tau=0.2, w_lower=[-0.3], w_upper=[0.4],
                           options=AbstractionOptions(relation="growth", engine=e)) for e in ("numpy", "numba")}
        assert out["numba"].stats["engine"] == "numba"
        np.testing.assert_array_equal(out["numpy"].lo, out["numba"].lo)
        np.testing.assert_array_equal(out["numpy"].hi, out["numba"].hi)
        posts.append(out["numba"].lo)
    assert not np.array_equal(posts[0], posts[1])          # the coefficients matter, and were used
    rng = np.random.default_rng(3)
    X, U, W = rng.uniform(-2, 2, (5000, 2)), rng.uniform(-1.5, 1.5, (5000, 1)), rng.uniform(-1, 1, (5000, 1))
    from designer.integrate import rk4

    for s, k in zip(systems, kerns):
        assert np.array_equal(cg.rk4_rows(k, X, U, W, 0.02, 10), rk4(s.fn_batch, X, U, W, 0.2, 10))


@pytest.mark.parametrize("holes", [0, 1, 2])
def test_fused_rk4_margin_equals_rk4_steps_and_box_margin(holes, rng):
    """The static check's fused kernel (RK4 and the region margin after each step) against the numpy
    RK4 engine stepped one step at a time and :func:`box_margin` after each step: the same numbers."""
    from abstraction.verification import box_form, box_margin
    from designer.integrate import rk4
    from designer.spec import BoxSet

    s = _duffing(0.7, 0.25, 1.2)
    region = BoxSet([-1.9, -1.8], [1.9, 1.7])
    for b in range(holes):
        region = region & ~BoxSet([0.4 - b, -0.3], [0.9 - b, 0.3 + b])
    form = box_form(region)
    k = 20_000
    X = rng.uniform(-2, 2, (k, 2))
    U, W = rng.uniform(-1.5, 1.5, (k, 1)), rng.uniform(-2, 2, (k, 1))
    got = cg.rk4_margin(cg.compile_system(s, "rk4"), X, U, W, 0.3 / 16, 16, form)
    want = box_margin(form, X, 0.0)
    Y = X
    for _ in range(16):
        Y = rk4(s.fn_batch, Y, U, W, 0.3 / 16, 1)
        np.minimum(want, box_margin(form, Y, 0.0), out=want)
    assert np.array_equal(got, want)
    assert (got < 0).any() and (got > 0).any()     # both verdicts occur: the comparison is not vacuous


def test_a_blown_up_trajectory_fails_the_sampled_tube_check(monkeypatch):
    """ẋ = x² − x from x₀ = 4 blows up before t = 1: RK4 reaches inf, then inf − inf = NaN.  NaN < 0 is
    False, so a NaN margin used to pass; both the fused kernel and the numpy path must fail the pair."""
    from abstraction.verification import _sampled_tubes
    from designer.spec import BoxSet

    x, u = ca.SX.sym("x"), ca.SX.sym("u")
    s = ControlSystem("blow", x, u, ca.SX(0, 1), x ** 2 - x + 0.0 * u, ([-5.0], [5.0]), ([-1.0], [1.0]))
    X, U = np.array([[4.0], [-0.5]]), np.zeros((2, 1))

    def check():
        return _sampled_tubes(s, BoxSet([-5.0], [5.0]), X, U, np.array([0.0]), np.zeros(0), np.zeros(0), 1.0,
                              steps=32)

    fail, clear = check()                                   # the fused kernel
    assert fail.tolist() == [True, False] and clear[0] == -np.inf
    monkeypatch.setattr(cg, "compile_system", lambda *a: None)
    fail, clear = check()                                   # numpy RK4, one step at a time
    assert fail.tolist() == [True, False] and clear[0] == -np.inf


def test_a_blown_up_successor_fails_the_sampled_post_check():
    """A sampled RK4 successor at ±inf or NaN gets the widest index box, so no stored post contains it
    (the int64 cast of inf was INT64_MIN on x86: ``hi ≥ b`` then held for a successor at +inf)."""
    from abstraction.verification import _sampled_posts

    x, u = ca.SX.sym("x"), ca.SX.sym("u")
    for f in (x ** 2, x ** 2 - x):                          # → +inf, and → inf − inf = NaN
        s = ControlSystem("blow", x, u, ca.SX(0, 1), f + 0.0 * u, ([-5.0], [5.0]), ([-1.0], [1.0]))
        grid = Grid.from_box([-5.0], [5.0], 0.5)
        rl, rh = _sampled_posts(s, grid, False, np.array([[4.0], [-0.5]]), np.zeros((2, 1)), (np.zeros(0),
                                np.zeros(0)), 1.0)
        lo, hi = np.zeros((2, 1), np.int64), np.full((2, 1), grid.shape[0] - 1, np.int64)   # the whole grid
        contains = np.all((lo <= rl) & (hi >= rh), axis=1)
        assert contains.tolist() == [False, True]
    # the growth relation's corners: from the cell 0 ± 0.5 over τ = 3, x₀ = 0.5 blows up at t = 2 while
    # x₀ = −0.5 stays finite — one successor at +inf beside finite ones
    s = ControlSystem("blow", x, u, ca.SX(0, 1), x ** 2 + 0.0 * u, ([-5.0], [5.0]), ([-1.0], [1.0]))
    rl, rh = _sampled_posts(s, grid, True, np.array([[0.0]]), np.zeros((1, 1)), (np.zeros(0), np.zeros(0)), 3.0)
    assert not np.all((lo[:1] <= rl) & (hi[:1] >= rh))
