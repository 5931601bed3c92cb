"""End to end on the cascade: tuned design, decentralized refinement, closed-loop verification, CLI."""

import json
from dataclasses import replace

import numpy as np
import pytest
from typer.testing import CliRunner

import abstraction.closedloop as cl_mod
from abstraction.cli import app
from abstraction.closedloop import simulate, synthesize_network
from abstraction.pipeline import RunOptions, paper_hand_choice, run
from designer import cascade


@pytest.fixture(scope="module")
def result():
    return run(cascade(1), options=RunOptions(runs=5, seed=3))


def test_closed_loop_satisfies_every_spec(result):
    cl = result.closed_loop
    assert cl.ok, cl.status
    assert cl.reach_step.shape == (5, 2) and np.all(cl.reach_step >= 0)
    assert cl.max_relation_ratio <= 1.0
    # dense-time check really looked at the trajectory: every recorded dense point is in its safe set
    for i in range(len(cl.names)):
        pts = cl.dense[:, :, cl.offsets[i]:cl.offsets[i] + 2].reshape(-1, 2)
        assert np.all(cl.locals[i].spec.safe.contains(pts))


def test_design_respects_cor1_and_beats_hand_choice(result):
    d = result.design
    assert np.all(d.eta <= d.eta_bound) and np.all(d.eta > 0)
    hc = paper_hand_choice(result.certification, d)
    # under sound bounds the paper's ε = 0.7 leaves an empty deflated target, and its grid-coupling
    # η needs more states than the tuned design
    assert not hc["grid"]["target_survives"]
    assert hc["grid"]["total_states"] >= hc["tuned_states"]


def test_closed_loop_check_has_teeth(result, monkeypatch):
    """Posts that ignore the neighbours' motion (zero-width coupling hull) must be caught as violations."""
    d = replace(result.design, coupling="grid")

    def narrow(net, design, members):
        lo, hi = cl_mod.__dict__["_orig_hull"](net, design, members)
        c = 0.5 * (lo + hi)
        return c, c

    monkeypatch.setitem(cl_mod.__dict__, "_orig_hull", cl_mod._coupling_hull)
    monkeypatch.setattr(cl_mod, "_coupling_hull", narrow)
    ctrls = synthesize_network(result.controllers.network, d)
    bad = simulate(ctrls, runs=5, seed=1)
    assert bad.relation_violations > 0 and not bad.ok


def test_cli_design_stops_after_tuning(tmp_path):
    out = tmp_path / "d"
    r = CliRunner().invoke(app, ["design", "--pairs", "2", "--out", str(out)])
    assert r.exit_code == 0, r.output
    rep = json.loads((out / "report.json").read_text())
    assert rep["closed_loop"] is None and rep["abstractions"] is None
    assert not (out / "controllers").exists()
    for sub in rep["design"]["subsystems"].values():
        assert 0 < sub["eta"] <= sub["eta_bound"]


@pytest.mark.parametrize("model,needle", [
    ("nosuch.module:fn", "cannot import module 'nosuch.module'"),
    # badmodels:unstable (no δ-ISS certificate) is no longer a bad input: it gets the growth-bound relation
    # (issue 8 §5, tests/abstraction/test_growth_fallback.py); CertifyOptions(relation='bisimulation') refuses it
    # the bisimulation has no room for a 1e-6 target ('auto' then tries the growth relation, whose cells
    # for it would not fit any memory): enlarge the target, says the one line
    ("badmodels:tiny_target", "cells small enough for its target (η ≤ 3.54e-07)"),
    ("badmodels:strong", "small-gain fails"),
])
def test_cli_bad_inputs_one_line_and_nothing_written(model, needle, tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(tmp_path))
    (tmp_path / "badmodels.py").write_text(BAD_MODELS)
    out = tmp_path / "out"
    r = CliRunner().invoke(app, ["run", model, "--out", str(out), "--retries", "0"])
    assert r.exit_code == 2
    lines = [ln for ln in r.output.strip().splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and needle in lines[0], r.output
    assert not out.exists() and not any(p.name.startswith(".out.tmp") for p in tmp_path.iterdir())


BAD_MODELS = '''
import casadi as ca
from designer import cascade, Network, ControlSystem
from designer.spec import ReachAvoid, BoxSet, Ellipsoid

def strong():
    return cascade(1, coupling=12.0)

def unstable():
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u")
    s = ControlSystem("pump_3", x, u, ca.SX(0, 1), ca.vertcat(0.21 * x[0] + x[1], -x[1] + u),
                      ([-1, -1], [1, 1]), ([-1], [1]))
    return Network((s,), {}, {"pump_3": ReachAvoid(Ellipsoid.ball([0, 0], 0.3), BoxSet([-1, -1], [1, 1]))})

def tiny_target():
    net = cascade(1)
    specs = dict(net.specs)
    specs["s1_1"] = ReachAvoid(Ellipsoid.ball([1.5, 0], 1e-6), specs["s1_1"].safe)
    return Network(net.systems, net.couplings, specs)
'''


def test_nonlinear_subsystem_end_to_end():
    """A nonlinear system without coupling: interval-bound certificate, Euler-enclosure posts and
    per-pair inter-sample tubes, and the closed loop on the real ODE (the full nonlinear network is a
    slow test)."""
    from models import pendulum_network

    from designer import BoxSet, Network, ReachAvoid

    drv = pendulum_network()["drv"]
    net = Network((drv,), {}, {"drv": ReachAvoid(BoxSet([-0.4, -0.4], [0.4, 0.4]), BoxSet([-1, -1], [1, 1]))})
    res = run(net, options=RunOptions(runs=5, seed=2))
    assert not drv.is_affine and res.closed_loop.ok, res.closed_loop.status
    assert res.controllers.distinct[0].abstraction.params["method"].startswith("euler enclosure")


def test_progress_eta_restarts_with_a_stage_seen_again(monkeypatch, capsys):
    """A retry builds every abstraction again under the same stage label: its ETA is measured from the
    new pass, at the rate of the steps since the pass's first report (a stale start made a user's
    "inter-sample tubes p0: 1/9" say "ETA 1196 s" in a run that ended a minute later)."""
    from abstraction import cli

    clock = [1000.0]
    monkeypatch.setattr(cli.time, "time", lambda: clock[0])
    p = cli._Progress(every=0.0)
    p.tty, p.bar = False, None

    def step(k, n=10, dt=2.0):
        clock[0] += dt
        p("tubes r0", k, n)
        return capsys.readouterr().err.strip().splitlines()[-1]

    assert step(0).endswith("tubes r0: 1/10")                # no rate yet
    assert step(1).endswith("2/10, ETA 16 s")                # 2 s per step, 8 to go
    step(9)
    clock[0] += 600.0                                        # minutes later: the retry
    assert step(0).endswith("tubes r0: 1/10")                # a new pass: no ETA from the old start
    assert step(1, dt=3.0).endswith("2/10, ETA 24 s")
