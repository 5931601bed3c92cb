"""Automatic tuning: conditions hold at the tuned point, infeasibility names the cause."""

import numpy as np
import pytest

from designer import DesignInfeasible, TuningOptions, cascade, certify, eta_bound, tune


@pytest.fixture(scope="module")
def cert3():
    return certify(cascade(3))


@pytest.mark.parametrize("coupling", ["grid", "robust"])
def test_tuned_point_satisfies_cor1(cert3, coupling):
    # grid coupling at the paper's sound bounds needs ~10⁸–10⁹ pairs: predicted only, never built here
    d = tune(cert3, options=TuningOptions(coupling=coupling, tau_range=(0.02, 0.25), tau_points=7, golden_steps=3,
                                          target_fraction=0.5, memory_budget=1 << 40))
    net = cert3.network
    eb = eta_bound(cert3.arrays(), net.names, net.edges(), tau=d.tau, epsilon=d.epsilon, omega=d.omega,
                   coupling=coupling)
    assert np.all(d.eta > 0) and np.all(d.eta <= eb.eta)
    # identical subsystems share one parameter set; the target room is respected
    for i, j in [(2, 4), (3, 5)]:
        assert d.epsilon[i] == d.epsilon[j] and d.eta[i] == d.eta[j]
    for n in (net.names[i] for i in d.distinct_rows()):
        room = net.specs[n].room(net[n].X.lower, net[n].X.upper)
        k = net.index(n)
        assert d.epsilon[k] + d.eta[k] <= 0.5 * room * (1 + 1e-6)
    assert d.coupling == coupling and len(d.distinct_rows()) == 3


def test_auto_keeps_the_smaller_abstraction(cert3):
    d = tune(cert3, options=TuningOptions(tau_range=(0.02, 0.25), tau_points=7, golden_steps=3))
    alt = d.stats["alternatives"]
    assert d.coupling == min(alt, key=alt.get)


def test_input_cap_is_respected(cert3):
    d = tune(cert3, options=TuningOptions(max_inputs=41, coupling="robust", tau_range=(0.05, 0.2), tau_points=4,
                                          memory_budget=1 << 40))
    for i in d.distinct_rows():
        assert d.sizes[d.names[i]]["inputs"] <= 41


def test_infeasible_names_subsystem_and_term():
    cert = certify(cascade(1, coupling=2.5))
    with pytest.raises(DesignInfeasible, match=r"subsystem 's2_1'.*the term σ_d·‖ε̃‖ is the largest"):
        # τ ≥ 0.02: the derived range reaches τ ≈ 0.002, where ψ·τ vanishes and Cor. 1 holds (at 10³ GiB)
        tune(cert, options=TuningOptions(coupling="grid", tau_range=(0.02, 0.5), tau_points=5, golden_steps=0))


def test_too_few_inputs_names_the_input_term(cert3):
    with pytest.raises(DesignInfeasible, match=r"σ_u·ω is the largest \(allow more input grid points"):
        tune(cert3, options=TuningOptions(max_inputs=11, coupling="robust", tau_points=4, golden_steps=0))


def test_memory_refusal_before_building(cert3):
    # both sizes in a unit that shows them (it read "need 0.0 GiB > memory_budget 0.0 GiB" for small budgets)
    with pytest.raises(DesignInfeasible, match=r"would need [1-9][\d.]* MiB \([\d.e+]+ pairs\) > memory_budget 1 MiB"):
        tune(cert3, options=TuningOptions(memory_budget=1 << 20, tau_points=4, golden_steps=0))


def test_format_bytes_picks_the_unit():
    from designer.errors import format_bytes

    assert [format_bytes(b) for b in (0, 1023, 1024, 1536, 5 << 20, 8.8 * 2**30, 3 << 40)] == [
        "0 B", "1023 B", "1 KiB", "1.5 KiB", "5 MiB", "8.8 GiB", "3 TiB"]


def test_options_validate():
    with pytest.raises(ValueError, match="coupling must be"):
        TuningOptions(coupling="tight")
    with pytest.raises(ValueError, match="tau_range"):
        TuningOptions(tau_range=(0.3, 0.1))


def test_inaccurate_infeasible_program_is_diagnosed_not_returned():
    """A single slow system whose target is too small for the input grid: the GP is infeasible (the
    solver may say 'optimal_inaccurate'); the error names σ_u·ω and the target, once."""
    import casadi as ca

    from designer import BoxSet, ControlSystem, Network, ReachAvoid, certify

    x, u = ca.SX.sym("x", 2), ca.SX.sym("u")
    s = ControlSystem("a", x, u, ca.SX(0, 1), ca.vertcat(-x[0] + x[1], -x[1] + u), ([-1, -1], [1, 1]), ([-1], [1]))
    net = Network((s,), {}, {"a": ReachAvoid(BoxSet([0.2, 0.2], [0.6, 0.6]), BoxSet([-1, -1], [1, 1]))})
    cert = certify(net)
    with pytest.raises(DesignInfeasible) as ei:
        tune(cert, options=TuningOptions(max_inputs=21))
    msg = str(ei.value)
    assert "σ_u·ω is the largest" in msg and "enlarge the target" in msg and "[grid]" not in msg
    d = tune(cert, options=TuningOptions(max_inputs=101))
    assert d.sizes["a"]["pairs"] < 1e8 and d.eta[0] > 1e-3


def test_identical_systems_with_different_specs_get_their_own_block():
    """Grouping covers the spec: a shared controller would be built for the first member's spec only."""
    import casadi as ca

    from designer import BoxSet, ControlSystem, Network, ReachAvoid, certify
    from designer.tuning import _groups

    def room(name):
        x, u = ca.SX.sym(f"x_{name}", 2), ca.SX.sym(f"u_{name}")
        return ControlSystem(name, x, u, ca.SX(0, 1), ca.vertcat(-x[0] + x[1], -x[1] + u), ([-1, -1], [1, 1]),
                             ([-1], [1]))

    safe = BoxSet([-1, -1], [1, 1])
    a, b, c = room("a"), room("b"), room("c")
    specs = {"a": ReachAvoid(BoxSet([0, 0], [.6, .6]), safe), "b": ReachAvoid(BoxSet([-.6, -.6], [0, 0]), safe),
             "c": ReachAvoid(BoxSet([0, 0], [.6, .6]), safe)}
    cert = certify(Network((a, b, c), {}, specs))
    assert _groups(cert).tolist() == [0, 1, 0]
    assert cert.stats["distinct"] == 1          # the certificate itself is still shared
