"""Figures for subsystems of any dimension 1–4 (issue 8 §1): projections, timelines, bad axes, edge cases.

The 1-D network (three rooms in a row) goes through the whole pipeline and the report writer — the
case that used to crash in ``plotting.domain`` after all the work was done.  The 2-, 3- and 4-D cases
use real abstractions and reach-avoid controllers on coarse grids, with trajectories that follow the
controller on the abstraction, in a result object carrying only the fields the plots read.
"""

import os
import signal
import time
from types import SimpleNamespace

import casadi as ca
import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from matplotlib.image import AxesImage  # noqa: E402
from matplotlib.patches import Ellipse, Polygon, Rectangle  # noqa: E402

from abstraction import Grid, abstract, abstract_spec, plotting, solve_reach_avoid  # noqa: E402
from abstraction.pipeline import RunOptions, run  # noqa: E402
from designer import Box, ControlSystem, ModelError, Network  # noqa: E402
from designer.spec import BoxSet, Complement, Ellipsoid, Intersection, Polytope, ReachAvoid  # noqa: E402
from designer.tuning import TuningOptions  # noqa: E402

TAU = 0.2


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


# --- a real 1-D network, through the whole pipeline ------------------------------------------------------
def rooms_network() -> Network:
    """Three rooms in a row: temperature deviation T_i, heating h_i, heat exchange with the neighbours."""
    names = ["room_0", "room_1", "room_2"]
    systems, couplings, specs = [], {}, {}
    for i, name in enumerate(names):
        nb = [j for j in (i - 1, i + 1) if 0 <= j < len(names)]
        x, u, w = ca.SX.sym(f"T{i}", 1), ca.SX.sym(f"h{i}", 1), ca.SX.sym(f"w{i}", len(nb))
        f = -0.5 * x + u + sum(0.05 * (w[k] - x) for k in range(len(nb)))
        systems.append(ControlSystem(name, x, u, w, f, Box([-2.0], [2.0]), Box([-1.0], [1.0])))
        couplings[name] = tuple((names[j], 0) for j in nb)
        specs[name] = ReachAvoid(target=BoxSet([0.5], [1.5]),
                                 safe=Intersection((BoxSet([-1.8], [1.9]), Complement(BoxSet([-2.0], [-1.6])))))
    return Network(tuple(systems), couplings, specs)


@pytest.fixture(scope="module")
def rooms():
    old = np.seterr(all="raise", under="ignore")
    try:
        tuning = TuningOptions(tau_range=(0.1, 0.25), tau_points=3, golden_steps=0, coupling="robust")
        return run(rooms_network(), options=RunOptions(runs=2, seed=1, tuning=tuning))
    finally:
        np.seterr(**old)


def test_one_dimensional_report_is_written(rooms, tmp_path):
    from abstraction.report import write_outputs

    assert rooms.closed_loop is not None, rooms.log
    write_outputs(rooms, tmp_path, meta={"model": "rooms"})
    for f in ("fig4_closed_loop.png", "fig5_all_trajectories.png", "design.png"):
        assert (tmp_path / f).stat().st_size > 2000, f


def test_each_figure_is_drawn_once(rooms, tmp_path, monkeypatch):
    """savefig draws each figure once: after tight_layout a placeholder layout engine made matplotlib
    lay the whole figure out in a dry draw first (a third of Fig. 5's time with 16 panels)."""
    from matplotlib.figure import Figure

    draws = []
    real = Figure.draw
    monkeypatch.setattr(Figure, "draw", lambda self, renderer: (draws.append(self), real(self, renderer))[1])
    cl = rooms.closed_loop
    for fn, arg in ((plotting.closed_loop, cl), (plotting.all_trajectories, cl), (plotting.design_sizes, rooms.design)):
        draws.clear()
        fn(arg, path=tmp_path / f"{fn.__name__}.png")
        assert len(draws) == 1, fn.__name__
        assert (tmp_path / f"{fn.__name__}.png").stat().st_size > 2000


def test_figures_drawn_in_forked_processes_are_the_same(rooms, tmp_path):
    """processes=3: each figure drawn in a forked child — the same report and the same PNG bytes as in
    this process, no temporary outcome file and no child left behind."""
    import glob
    import tempfile

    import psutil

    from abstraction.report import write_outputs

    before = {p.pid for p in psutil.Process().children()}
    for k in (1, 3):
        (tmp_path / str(k)).mkdir()
        assert write_outputs(rooms, tmp_path / str(k), meta={"model": "rooms"}, processes=k) == []
    for f in ("fig4_closed_loop.png", "fig5_all_trajectories.png", "design.png"):
        assert (tmp_path / "3" / f).read_bytes() == (tmp_path / "1" / f).read_bytes(), f
    saved = sorted(p.name for p in (tmp_path / "1" / "controllers").iterdir())   # written while drawing
    assert saved and saved == sorted(p.name for p in (tmp_path / "3" / "controllers").iterdir())
    for f in saved:
        assert (tmp_path / "3" / "controllers" / f).read_bytes() == (tmp_path / "1" / "controllers" / f).read_bytes()
    figures = [ln for ln in (tmp_path / "1" / "report.md").read_text().splitlines() if ln.startswith("![")]
    assert len(figures) == 3
    assert figures == [ln for ln in (tmp_path / "3" / "report.md").read_text().splitlines() if ln.startswith("![")]
    assert not glob.glob(f"{tempfile.gettempdir()}/dbsynth-figure-*")
    assert not [p for k in (1, 3) for p in (tmp_path / str(k)).iterdir() if p.name.startswith(".figure-")]
    assert {p.pid for p in psutil.Process().children()} <= before   # every child reaped


def test_a_figure_failing_in_its_process_is_reported_not_fatal(tmp_path):
    """A plotting exception in a child comes back as a failed figure with its line; a child that dies
    (SIGKILL) without an outcome is a failed figure too; the others are drawn, in job order."""
    from abstraction.report import _draw

    def good(*, path, n):
        fig, ax = plt.subplots()
        ax.plot(range(n))
        fig.savefig(path)

    def bad(*, path):
        raise ValueError("no such axis")

    def dies(*, path):
        os.kill(os.getpid(), signal.SIGKILL)

    jobs = [(good, tmp_path / "a.png", "A", dict(n=3)), (bad, tmp_path / "b.png", "B", {}),
            (dies, tmp_path / "c.png", "C", {}), (good, tmp_path / "d.png", "D", dict(n=5))]
    figs, failed = _draw(jobs, 2)
    assert figs == [("a.png", "A"), ("d.png", "D")]
    assert [(f, why.split(":")[0]) for f, why, _ in failed] == [("b.png", "ValueError"),
                                                                ("c.png", "its drawing process was killed by SIGKILL")]
    assert "no such axis" in failed[0][1] and "Traceback" in failed[0][2]
    assert (tmp_path / "a.png").stat().st_size > 0 and not (tmp_path / "b.png").exists()
    assert not (tmp_path / "c.png").exists()


def test_one_dimensional_timelines(rooms, tmp_path):
    cl = rooms.closed_loop
    fig = plotting.closed_loop(cl)
    shown = [ax for ax in fig.axes if ax.axison]
    assert len(shown) == 3
    T = cl.samples.shape[1] - 1
    for ax, loc in zip(shown, cl.locals):
        assert ax.get_xlabel() == "t [s]" and ax.get_ylabel() == "x0"
        assert ax.get_ylim() == pytest.approx((loc.grid.lower[0], loc.grid.upper[0]))
        assert ax.get_xlim() == pytest.approx((0.0, T * cl.stats["tau"]))
        labels = [p.get_label() for p in ax.patches]
        assert "target" in labels and "obstacle" in labels and "domain" in labels
        # the safe box [-1.8, 1.9] is narrower than X' = [-2, 2]: its ends are dashed lines
        assert [ln.get_ydata()[0] for ln in ax.lines if ln.get_label() == "safe set"] == pytest.approx([-1.8, 1.9])
    fig.savefig(tmp_path / "t.png")
    assert (tmp_path / "t.png").stat().st_size > 2000
    # a 1-D network has no pair of axes to project onto
    with pytest.raises(ValueError, match=r"axes=\(0, 1\).*timeline.*axes=None"):
        plotting.closed_loop(cl, axes=(0, 1))
    with pytest.raises(ValueError, match="axes"):
        plotting.all_trajectories(cl, axes=(0, 1))
    with pytest.raises(ValueError, match="axes"):
        plotting.design_sizes(rooms.design, axes=(1,))
    plotting.design_sizes(rooms.design, axes=None, path=tmp_path / "d.png")
    assert (tmp_path / "d.png").stat().st_size > 2000


# --- real controllers in 2, 3 and 4 dimensions, on coarse grids ---------------------------------------------
def _local(name, A, B, X, U, eta, omega, spec):
    n, m = B.shape
    x, u = ca.SX.sym(f"x_{name}", n), ca.SX.sym(f"u_{name}", m)
    s = ControlSystem(name, x, u, ca.SX.sym(f"w_{name}", 0), ca.DM(A) @ x + ca.DM(B) @ u, X, U)
    states = Grid.from_box(s.X.lower, s.X.upper, eta)
    inputs = Grid.from_box(s.U.lower, s.U.upper, omega)
    ab = abstract(s, states, inputs, tau=TAU)
    asp = abstract_spec(states, spec, epsilon=0.0, name=name)
    ctrl = solve_reach_avoid(ab, asp.target, asp.safe)
    return SimpleNamespace(name=name, grid=states, abstraction=ab, controller=ctrl, spec=spec)


def _trajectories(loc, runs, steps, rng):
    """Follow the controller on the abstraction (centre of each post box): (runs, steps + 1, n)."""
    g, c = loc.grid, loc.controller
    q = rng.choice(np.flatnonzero(c.winning), runs)
    out = [g.points(q)]
    for _ in range(steps):
        u = np.where(c.choice[q] >= 0, c.choice[q], 0)
        lo, hi, _ = loc.abstraction.post_box(q, u)
        q = np.where(c.choice[q] >= 0, g.flat_index((lo + hi) // 2), q)
        out.append(g.points(q))
    return np.stack(out, axis=1)


def _result(locals_, *, runs=2, steps=6, substeps=4, seed=0):
    """The fields of a ClosedLoopResult that the plots read, from real local controllers."""
    rng = np.random.default_rng(seed)
    ab = np.concatenate([_trajectories(loc, runs, steps, rng) for loc in locals_], axis=2)
    t = np.arange(steps + 1)
    td = np.linspace(0, steps, steps * substeps + 1)
    dense = np.stack([np.stack([np.interp(td, t, ab[r, :, k]) for k in range(ab.shape[2])], 1)
                      for r in range(runs)])
    dims = [loc.grid.dim for loc in locals_]
    return SimpleNamespace(names=[loc.name for loc in locals_], offsets=list(np.cumsum([0] + dims[:-1])),
                           locals=list(locals_), dense=dense, samples=ab, abstract=ab,
                           reach_step=np.zeros((runs, len(locals_)), int), stats={"tau": TAU})


OSC = np.array([[-1.0, 1.0], [-1.0, -1.0]])


def build_locals() -> dict:
    """Real controllers: 1-D, 2-D (the paper's Σ1 shape), 3-D and 4-D linear systems on coarse grids."""
    old = np.seterr(all="raise", under="ignore")
    try:
        X2 = Box([-2.0, -2.0], [2.0, 2.0])
        obst2 = BoxSet([-1.0, -0.5], [-0.2, 0.5])
        two = _local("two", OSC, np.array([[0.0], [1.0]]), X2, Box([-3.0], [3.0]), 0.1, 0.5,
                     ReachAvoid(Ellipsoid([1.0, 0.0], np.eye(2) / 0.6**2),
                                Intersection((BoxSet(X2.lower, X2.upper), Complement(obst2)))))
        A3 = np.zeros((3, 3))
        A3[:2, :2], A3[2, 2] = OSC, -1.0
        X3 = Box([-2.0] * 3, [2.0] * 3)
        three = _local("three", A3, np.array([[0.0], [1.0], [1.0]]), X3, Box([-3.0], [3.0]), 0.1, 1.0,
                       ReachAvoid(Ellipsoid([1.0, 0.0, 0.0], np.diag([1 / 0.9**2, 1 / 0.9**2, 1 / 1.5**2])),
                                  Intersection((BoxSet(X3.lower, X3.upper),
                                                Complement(BoxSet([-1.0, -0.5, -2.0], [-0.2, 0.5, 0.5]))))))
        A4 = np.zeros((4, 4))
        A4[:2, :2] = A4[2:, 2:] = OSC
        X4 = Box([-2.0] * 4, [2.0] * 4)
        four = _local("four", A4, np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 0.0], [0.0, 1.0]]), X4,
                      Box([-3.0, -3.0], [3.0, 3.0]), 0.25, 1.5,
                      ReachAvoid(Intersection((BoxSet([0.0, -1.5, -1.5, -1.5], [2.0, 1.5, 1.5, 1.5]),
                                               BoxSet([-2.0, -2.0, -1.2, -2.0], [2.0, 2.0, 1.2, 2.0]))),
                                 BoxSet([-1.9, -2.0, -2.0, -2.0], [2.0, 2.0, 2.0, 2.0])))
        one = _local("one", np.array([[-1.0]]), np.array([[1.0]]), Box([-2.0], [2.0]), Box([-1.0], [1.0]),
                     0.02, 0.1, ReachAvoid(BoxSet([0.5], [1.5]), BoxSet([-2.0], [2.0])))
    finally:
        np.seterr(**old)
    return {loc.name: loc for loc in (one, two, three, four)}


@pytest.fixture(scope="module")
def locals_():
    out = build_locals()
    assert all(loc.controller.domain_size > 0 for loc in out.values()), {k: v.controller.status for k, v in out.items()}
    return out


@pytest.mark.parametrize("name, axes", [("three", None), ("three", (2, 0)), ("three", (1, 2)),
                                        ("four", None), ("four", (3, 1)), ("two", (1, 0))])
def test_projection_limits_labels_and_domain(locals_, name, axes, tmp_path):
    loc = locals_[name]
    res = _result([loc])
    path = tmp_path / "f.png"
    fig = plotting.closed_loop(res, path=path, axes=axes)  # written and closed; its axes stay readable
    assert path.stat().st_size > 2000
    assert len(fig.axes) == 1  # a network of one subsystem: one panel
    ax = fig.axes[0]
    i, j = axes or (0, 1)
    g = loc.grid
    assert (ax.get_xlabel(), ax.get_ylabel()) == (f"x{i}", f"x{j}")
    assert ax.get_xlim() == pytest.approx((g.lower[i], g.upper[i]))
    assert ax.get_ylim() == pytest.approx((g.lower[j], g.upper[j]))
    assert ("max over" in ax.get_title()) == (g.dim > 2)
    # the projected domain: grey exactly where some cell of the column is winning
    img = next(a for a in ax.get_children() if isinstance(a, AxesImage)).get_array()
    W = np.moveaxis(loc.controller.winning.reshape(g.shape), (i, j), (0, 1)).reshape(g.shape[i], g.shape[j], -1)
    assert img.shape == (g.shape[j], g.shape[i])
    np.testing.assert_array_equal(np.asarray(img) < 1, W.any(axis=-1).T)
    plotting.all_trajectories(res, axes=axes, path=tmp_path / "a.png")
    assert (tmp_path / "a.png").stat().st_size > 2000


def test_sets_are_projected(locals_):
    fig, ax = plt.subplots()
    loc = locals_["three"]
    plotting.domain(ax, loc.grid, loc.controller.winning, loc.spec, axes=(0, 2))
    rect = next(p for p in ax.patches if isinstance(p, Rectangle) and p.get_label() == "obstacle")
    # obstacle [-1, -0.2] × [-0.5, 0.5] × [-2, 0.5]: its (x0, x2) face
    assert (rect.get_x(), rect.get_y(), rect.get_width(), rect.get_height()) == pytest.approx((-1, -2, 0.8, 2.5))
    ell = next(p for p in ax.patches if isinstance(p, Ellipse))
    # the shadow of an axis-aligned ellipsoid on (x0, x2): semi-axes 0.9 and 1.5
    assert sorted([ell.width, ell.height]) == pytest.approx([1.8, 3.0])
    # 4-D: an intersection of boxes is drawn as one box; the safe box's left end (−1.9) as a dashed outline
    fig, ax = plt.subplots()
    loc = locals_["four"]
    plotting.domain(ax, loc.grid, loc.controller.winning, loc.spec, axes=(0, 2))
    tgt = [p for p in ax.patches if p.get_label() == "target"]
    assert len(tgt) == 1 and (tgt[0].get_x(), tgt[0].get_y(), tgt[0].get_width(), tgt[0].get_height()) == \
        pytest.approx((0.0, -1.2, 2.0, 2.4))
    safe = [p for p in ax.patches if p.get_label() == "safe set"]
    assert len(safe) == 1 and not safe[0].get_fill() and safe[0].get_x() == pytest.approx(-1.9)


def test_polytopes_and_draw_set(locals_):
    fig, ax = plt.subplots()
    X = Box([-2.0] * 3, [2.0] * 3)
    tri = Polytope(np.array([[-1.0, 0, 0], [0, -1.0, 0], [1.0, 1.0, 1.0]]), np.array([0.0, 0.0, 1.0]))
    plotting.draw_set(ax, tri, role="target", X=X, axes=(0, 1))
    poly = next(p for p in ax.patches if isinstance(p, Polygon))
    # x0, x1 ≥ 0, x0 + x1 + x2 ≤ 1 inside [-2, 2]³: the shadow is x0, x1 ∈ [0, 2], x0 + x1 ≤ 3
    xy = {tuple(v) for v in np.round(poly.get_xy(), 9) + 0.0}
    assert xy == {(0, 0), (2, 0), (2, 1), (1, 2), (0, 2)}
    plotting.draw_set(ax, Polytope(np.array([[1.0, 0, 0], [-1.0, 0, 0]]), np.array([-1.0, -1.0])),
                      role="obstacle", X=X)  # empty: nothing drawn, no error
    plotting.draw_set(ax, BoxSet([0.0, 0.0, 0.0], [0.0, 0.0, 0.0]), role="obstacle", X=X)  # degenerate box
    with pytest.raises(ValueError, match="role"):
        plotting.draw_set(ax, tri, role="goal")
    with pytest.raises(ValueError, match=r"axes=\(0, 3\).*out of range"):
        plotting.draw_set(ax, tri, role="target", axes=(0, 3))
    fig, ax = plt.subplots()
    plotting.draw_set(ax, BoxSet([0.5], [1.5]), role="target", X=Box([-2.0], [2.0]))  # a 1-D band
    assert [p.get_label() for p in ax.patches] == ["target"]


def test_mixed_dimensions_in_one_network(locals_, tmp_path):
    res = _result([locals_[k] for k in ("one", "two", "three", "four")])
    fig = plotting.closed_loop(res, path=tmp_path / "c.png")
    assert (tmp_path / "c.png").stat().st_size > 5000
    axs = [ax for ax in fig.axes if ax.axison]
    assert [(ax.get_xlabel(), ax.get_ylabel()) for ax in axs] == [("t [s]", "x0")] + [("x0", "x1")] * 3
    assert axs[0].get_xlim() == pytest.approx((0, 6 * TAU))
    fig = plotting.all_trajectories(res, axes=(1, 0), path=tmp_path / "a.png")
    assert (tmp_path / "a.png").stat().st_size > 5000
    # a kind with one subsystem is titled by its name, not by a prefix pattern
    titles = [ax.get_title() for ax in fig.axes if ax.axison]
    assert all("_*" not in t for t in titles) and any(t.startswith("two (1 subsystem") for t in titles), titles
    # axes must be valid for every subsystem with ≥ 2 states; the 1-D one stays a timeline
    with pytest.raises(ValueError, match=r"axes=\(0, 2\).*'two' with 2 states.*names="):
        plotting.closed_loop(res, axes=(0, 2))
    fig = plotting.closed_loop(res, names=["one", "three", "four"], axes=(0, 2))
    assert [ax.get_xlabel() for ax in fig.axes if ax.axison] == ["t [s]", "x0", "x0"]
    for bad in [(0, 7), (-1, 0), (1, 1), (0, 1, 2), "ab", (0.0, 1.0)]:
        with pytest.raises(ValueError, match="axes"):
            plotting.closed_loop(res, axes=bad)
    with pytest.raises(ValueError, match="names"):
        plotting.closed_loop(res, names=["nope"])


def test_edge_cases(locals_, tmp_path):
    loc = locals_["three"]
    # no target or obstacle to draw, an empty domain, no spec at all
    bare = SimpleNamespace(name="bare", grid=loc.grid, spec=ReachAvoid(Complement(BoxSet([0.0] * 3, [1.0] * 3)),
                                                                       BoxSet(loc.grid.lower, loc.grid.upper)),
                           controller=SimpleNamespace(winning=np.zeros(loc.grid.size, bool)))
    for spec in (bare.spec, None):
        fig, ax = plt.subplots()
        plotting.domain(ax, bare.grid, bare.controller.winning, spec, axes=(1, 2))
        assert not ax.patches and np.all(ax.images[0].get_array() == 1.0)
    one = locals_["one"]
    fig, ax = plt.subplots()
    plotting.domain(ax, one.grid, np.zeros(one.grid.size, bool), None)
    assert not ax.patches and ax.get_ylim() == pytest.approx((-2, 2))
    with pytest.raises(ValueError, match="winning"):
        plotting.domain(ax, one.grid, np.zeros(3, bool))
    # no subsystems selected
    res = _result([loc])
    plotting.closed_loop(res, names=[], path=tmp_path / "e.png")
    assert (tmp_path / "e.png").stat().st_size > 1000


def test_many_subsystems_are_capped(locals_, tmp_path):
    base = _result([locals_["two"]], steps=3)
    N = 40
    res = SimpleNamespace(names=[f"k{i}_x" for i in range(N)], offsets=[2 * i for i in range(N)],
                          locals=[locals_["two"]] * N, dense=np.tile(base.dense, (1, 1, N)),
                          samples=np.tile(base.samples, (1, 1, N)), abstract=np.tile(base.abstract, (1, 1, N)),
                          reach_step=np.zeros((2, N), int), stats={"tau": TAU})
    fig = plotting.closed_loop(res)
    assert len(fig.axes) == 16 and fig.get_size_inches() == pytest.approx((12.8, 12.8))
    assert "first 16 of 40" in fig.get_suptitle()
    fig = plotting.all_trajectories(res, max_panels=6, path=tmp_path / "a.png")
    assert (tmp_path / "a.png").stat().st_size > 2000
    assert fig.axes[0].get_title().startswith("k0_x (1 subsystem")
    assert len(fig.axes) == 8 and sum(ax.axison for ax in fig.axes) == 6
    assert "first 6 of 40 kinds" in fig.get_suptitle()
    with pytest.raises(ValueError, match="max_panels"):
        plotting.closed_loop(res, max_panels=0)


def test_named_states_label_the_axes(tmp_path):
    """``ControlSystem(state_names=...)`` reaches the plots' axis labels through the abstraction."""
    x, u = ca.SX.sym("xn", 2), ca.SX.sym("un")
    s = ControlSystem("tank", x, u, ca.SX(0, 1), ca.vertcat(-x[0] + u, x[0] - x[1]), ([0, 0], [1, 1]), ([0], [1]),
                      state_names=("level [m]", "outflow [m³/s]"), input_names=("valve",))
    states = Grid.from_box(s.X.lower, s.X.upper, 0.05)
    inputs = Grid.from_box(s.U.lower, s.U.upper, 0.25)
    ab = abstract(s, states, inputs, tau=TAU)
    assert ab.params["state_labels"] == ["level [m]", "outflow [m³/s]"] and ab.params["input_labels"] == ["valve"]
    fig, ax = plt.subplots()
    plotting.domain(ax, states, np.ones(states.size, bool), labels=ab.params["state_labels"])
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("level [m]", "outflow [m³/s]")
    plt.close(fig)
    with pytest.raises(ModelError, match="state_names must be 2 non-empty strings"):
        ControlSystem("bad", x, u, ca.SX(0, 1), ca.vertcat(-x[0], -x[1]), ([0, 0], [1, 1]), ([0], [1]),
                      state_names=("only one",))


@pytest.mark.parametrize("processes", [1, 2])
def test_meanwhile_runs_once_here_while_the_figures_draw(tmp_path, processes):
    """``_draw(..., meanwhile=f)``: f runs once, in this process — with processes > 1 while a child is
    still drawing (the report's controllers are written then), else before the figures."""
    import psutil

    from abstraction.report import _draw

    def slow(*, path):
        time.sleep(0.5)
        fig, ax = plt.subplots()
        fig.savefig(path)

    calls = []

    def meanwhile():
        calls.append((os.getpid(), len(psutil.Process().children()), (tmp_path / "a.png").exists()))

    jobs = [(slow, tmp_path / "a.png", "A", {}), (slow, tmp_path / "b.png", "B", {})]
    figs, failed = _draw(jobs, processes, meanwhile=meanwhile)
    assert failed == [] and [f for f, _ in figs] == ["a.png", "b.png"]
    assert len(calls) == 1 and calls[0][0] == os.getpid()
    if processes > 1:
        assert calls[0][1] >= 1          # a child was drawing
    else:
        assert calls[0][2] is False      # before the first figure
