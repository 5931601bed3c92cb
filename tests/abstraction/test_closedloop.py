"""The closed-loop checker has teeth (issue 7 §5): ≥ 100 runs by default, adversarial starts and
successor rules, a horizon that covers the safety phase, dense time fine enough for the reported
margin, and the static check in the verdict — and it catches the tube-mask mutation that a random
200-run simulation passed."""

import json

import numpy as np
import pytest
from models import small_pair_controllers

from abstraction.closedloop import OFFSETS, POOLS, RULES, _mix, simulate


@pytest.fixture(scope="module")
def ctrls():
    return small_pair_controllers()


@pytest.fixture(scope="module")
def default_run(ctrls):
    return simulate(ctrls, record_runs=10**6)


def test_default_run_is_large_adversarial_and_passes(default_run):
    cl = default_run
    st = cl.stats
    assert cl.ok, cl.status
    R = cl.reach_step.shape[0]
    assert R >= 100 and st["runs"] == R
    mix = st["mix"]
    assert set(mix["rules"]) == set(RULES) and min(mix["rules"].values()) >= R // 3
    assert all(v > 0 for v in mix["pools"].values()) and all(v > 0 for v in mix["offsets"].values())
    assert 0 < mix["random"] < R / 2                   # random starts mixed with (more) adversarial ones
    assert st["steps"] >= 2 * st["longest_reach"] > 0   # the safety phase is simulated too
    assert np.all(cl.reach_step >= 0) and cl.unreached == cl.late == cl.domain_violations == 0
    assert st["resolution"] <= 0.1 + 1e-9              # speed·h below a tenth of the margin everywhere
    assert 0 < cl.margin_lower <= cl.min_margin < 1
    assert cl.static is not None and cl.static.ok
    assert f"min distance to unsafe {cl.min_margin:.4f}" in cl.status and "static check:" in cl.status
    d = cl.to_dict()
    assert d["min_margin"] == cl.min_margin and d["static"]["ok"]
    json.dumps(d, default=float)


def test_starts_are_where_they_claim(ctrls, default_run):
    """Edge offsets sit on V = αε; longest-reach starts have (nearly) the controller's max steps."""
    cl = default_run
    R = cl.samples.shape[0]
    rule, pool, off, rand = _mix(R)
    loc = cl.locals[0]
    cert = ctrls.design.certification[cl.names[0]].certificate
    x0 = cl.samples[:, 0, :2]
    xh0 = cl.abstract[:, 0, :2]
    ratio = cert.V(x0, xh0) / (cert.alpha_lo * loc.epsilon)
    assert np.all(ratio <= 1 + 1e-12)
    edge = off != OFFSETS.index("inside")
    assert edge.any() and np.allclose(ratio[edge], 1, atol=1e-6)
    assert ratio[~edge].max() < 1 - 1e-6                 # uniform inside for the others
    steps = loc.controller.steps[loc.grid.flat_index(loc.grid.nearest(xh0))]
    longest = pool == POOLS.index("longest")
    smax = int(loc.controller.steps.max())
    assert np.all(steps[longest] >= smax - np.ceil(0.05 * smax))


def test_successor_rules_pick_differently(ctrls, default_run):
    cl = default_run
    R = cl.samples.shape[0]
    rule = _mix(R)[0]
    cert = ctrls.design.certification[cl.names[0]].certificate
    aeps = cert.alpha_lo * cl.locals[0].epsilon
    v = cert.V(cl.samples[:, 1:, :2].reshape(-1, 2), cl.abstract[:, 1:, :2].reshape(-1, 2)).reshape(R, -1) / aeps
    near, far = v[rule == 0].mean(), v[rule == 1].mean()
    assert far > near and v[rule == 1].max() > 0.9 and v.max() <= 1 + 1e-9


def test_catches_the_tube_mask_mutation():
    """Synthesis without the inter-sample tube mask is safe at sampling instants only: the simulation
    alone (no static check) must find dense-time violations, and the verdict must say so."""
    bad = small_pair_controllers(tube_mask=False)
    cl = simulate(bad, static=False)
    assert cl.safety_violations > 0 and cl.stats["violating_runs"] > 0 and not cl.ok
    assert cl.min_margin < 0 and cl.status.startswith("closed loop: VIOLATIONS")
    # with the static check the verdict fails even when the few runs miss it
    few = simulate(bad, runs=2)
    assert not few.ok and few.static is not None and not few.static.ok and "FAILED" in few.status


def test_exact_and_rk4_integration_agree(ctrls):
    a = simulate(ctrls, runs=8, static=False, integrator="exact")
    b = simulate(ctrls, runs=8, static=False, integrator="rk4")
    assert a.stats["exact_flow"] and not b.stats["exact_flow"]
    assert np.allclose(a.samples, b.samples, atol=1e-8) and np.array_equal(a.abstract, b.abstract)
    assert abs(a.min_margin - b.min_margin) < 0.02 and a.ok and b.ok


def test_dense_time_resolution_adapts(ctrls):
    cl = simulate(ctrls, runs=6, substeps=2, static=False)
    assert cl.stats["max_substeps_used"] > 2 and cl.stats["refined_periods"] > 0
    assert cl.stats["resolution"] <= 0.1 + 1e-9
    assert cl.dense.shape[1] == cl.stats["steps"] * 2 + 1


def test_rk4_path_refines_by_interpolation(ctrls):
    cl = simulate(ctrls, runs=6, substeps=2, static=False, integrator="rk4")
    assert not cl.stats["exact_flow"] and cl.stats["interpolated_subintervals"] > 0
    assert cl.stats["resolution"] <= 0.1 + 1e-9 and cl.ok
