"""τ's search range from the dynamics (issue 8 §2): time scale, derived range, edge warnings, time units.

The thermal models are in minutes: ẋ = c·(−a(x − T_out) − k(x − w) + b·u·(T_h − x)), heater u ∈ [0, 1],
X' = [15, 25] °C.  ``c`` rescales time (c = 1/60: the same room with f per second), so every derived time
must scale by 1/c — the certificate (λ, σ, ψ) and the rates are recomputed from the scaled f, not copied.
"""

import math
import warnings

import casadi as ca
import numpy as np
import pytest

from designer import ControlSystem, Network, cascade, certify, tune
from designer.model import ModelError
from designer.spec import BoxSet, ReachAvoid
from designer.tuning import TAU_LOWER, TAU_UPPER, TauEdgeWarning, TuningOptions, scanned_tau_range, time_scale

A, B, T_OUT, T_H = 0.05, 0.0375, 5.0, 60.0  # 1/min; the heater holds 20 °C at u = 0.5


def _spec():
    return ReachAvoid(BoxSet([19.0], [21.0]), BoxSet([15.0], [25.0]))


def room(c=1.0, unit="min"):
    x, u = ca.SX.sym("T", 1), ca.SX.sym("u", 1)
    f = c * (-A * (x - T_OUT) + B * u * (T_H - x))
    s = ControlSystem("room", x, u, ca.SX(0, 1), f, ([15.0], [25.0]), ([0.0], [1.0]))
    return Network((s,), {}, {"room": _spec()}, time_unit=unit)


def rooms(c=1.0, k=0.02):
    """Two rooms exchanging heat: the grid coupling's ψ·τ² term gives an interior optimum."""
    systems, cpl = [], {}
    for i, j in (("r1", "r2"), ("r2", "r1")):
        x, u, w = ca.SX.sym(f"T_{i}", 1), ca.SX.sym(f"u_{i}", 1), ca.SX.sym(f"w_{i}", 1)
        f = c * (-A * (x - T_OUT) - k * (x - w) + B * u * (T_H - x))
        systems.append(ControlSystem(i, x, u, w, f, ([15.0], [25.0]), ([0.0], [1.0])))
        cpl[i] = ((j, 0),)
    return Network(tuple(systems), cpl, {"r1": _spec(), "r2": _spec()}, time_unit="min")


def _quiet_tune(cert, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("error", TauEdgeWarning)  # none expected unless a test says so
        return tune(cert, options=TuningOptions(**kw))


def _golden_rtol(opts=TuningOptions()):
    """Relative width of the final golden-section bracket on the default log grid of the derived range."""
    step = math.log(TAU_UPPER / TAU_LOWER) / (opts.tau_points - 1)
    return math.expm1(2 * step * ((math.sqrt(5) - 1) / 2) ** opts.golden_steps)


@pytest.fixture(scope="module")
def cert_room():
    return certify(room())


@pytest.fixture(scope="module")
def cert_room_seconds():
    return certify(room(c=1 / 60, unit="s"))


@pytest.fixture(scope="module")
def design_room(cert_room):
    return _quiet_tune(cert_room)


@pytest.fixture(scope="module")
def cert_cascade():
    return certify(cascade(1))


# -- (a) a slow thermal model ---------------------------------------------------------------------
def test_thermal_time_scale_is_minutes(cert_room, design_room):
    # by hand: ∂f/∂x = −a − b·u ∈ [−a − b, −a], so λ = a and ‖∂f/∂x‖∞ = a + b; sup|f| at x = 15, u = 1:
    # −a·10 + b·45 = 1.1875 °C/min, so crossing X' takes 10 / 1.1875 = 8.4 min, the shortest of the three
    sup_f = -A * (15 - T_OUT) + B * (T_H - 15)
    T_hand = min(1 / A, 1 / (A + B), 10.0 / sup_f)
    assert T_hand == 10.0 / sup_f
    ts = time_scale(cert_room)
    assert ts["T"] == pytest.approx(T_hand, rel=1e-6) and ts["subsystem"] == "room"
    (lo, hi), src = scanned_tau_range(cert_room)
    assert src == "derived" and (lo, hi) == pytest.approx((T_hand / 200, T_hand / 2), rel=1e-6)
    d = design_room
    assert d.tau > 1.0  # minutes, not capped at the old 0.25
    assert d.tau == pytest.approx(hi, rel=1e-9) and d.stats["tau_at_cap"] == "time scale"
    assert d.stats["tau_edge"] is None and d.stats["tau_range"] == pytest.approx((lo, hi))
    # the old fixed range tunes the same room to its edge and predicts a far larger abstraction
    with pytest.warns(TauEdgeWarning):
        old = tune(cert_room, options=TuningOptions(tau_range=(0.02, 0.25)))
    assert old.tau == pytest.approx(0.25) and old.stats["objective_transitions"] > 5 * d.stats["objective_transitions"]


def test_derived_range_scales_with_one_over_rate(cert_room, cert_room_seconds, design_room):
    # the same room with f per second (c = 1/60): T, the range and τ are 60× larger, the design the same
    (lo, hi), _ = scanned_tau_range(cert_room)
    (lo_s, hi_s), _ = scanned_tau_range(cert_room_seconds)
    assert (lo_s, hi_s) == pytest.approx((60 * lo, 60 * hi), rel=1e-6)
    assert cert_room_seconds.subsystems[0].certificate.lam == pytest.approx(A / 60, rel=1e-6)
    d, d_s = design_room, _quiet_tune(cert_room_seconds)
    assert d_s.tau == pytest.approx(60 * d.tau, rel=1e-6)
    np.testing.assert_allclose(d_s.eta, d.eta, rtol=1e-4)
    np.testing.assert_allclose(d_s.omega, d.omega, rtol=1e-4)
    # a room twice as fast (a, b doubled) has half the time scale
    assert time_scale(certify(room(c=2.0)))["T"] == pytest.approx(time_scale(cert_room)["T"] / 2, rel=1e-6)


def test_time_scaling_invariance_of_an_interior_optimum():
    # grid coupling: η ∝ τ·[λαε − …] − ψτ²/2 peaks inside the range, so the golden search decides τ
    designs = {c: _quiet_tune(certify(rooms(c=c)), coupling="grid") for c in (1.0, 1 / 60)}
    d1, d60 = designs[1.0], designs[1 / 60]
    lo, hi = d1.stats["tau_range"]
    assert 1.5 * lo < d1.tau < hi / 1.5 and d1.stats["tau_at_cap"] is None and d1.stats["tau_edge"] is None
    assert d60.tau == pytest.approx(60 * d1.tau, rel=_golden_rtol())
    assert d60.stats["objective_transitions"] == pytest.approx(d1.stats["objective_transitions"], rel=1e-3)
    # and it is the optimum: no point of a fine scan around it is smaller by more than the solver's noise
    fine = tune(certify(rooms()), options=TuningOptions(coupling="grid", tau_range=(d1.tau / 2, d1.tau * 2),
                                                        tau_points=41, golden_steps=0))
    assert min(v for _, v in fine.scan) >= d1.stats["objective_transitions"] * (1 - 1e-3)


# -- (b) the paper's cascade keeps its design ----------------------------------------------------------
def test_cascade_range_contains_the_old_optimum(cert_cascade):
    (lo, hi), src = scanned_tau_range(cert_cascade)
    ts = time_scale(cert_cascade)
    # T = 1/‖A‖∞ = 1/2 (Σ₂'s box crossing 8.4 / 16.36 = 0.513 and 1/λ = 1 are slower)
    assert ts["T"] == pytest.approx(0.5, rel=1e-9) and ts["subsystem"] == "s1_1" and ts["by"] == "1/‖∂f/∂x‖∞"
    assert (lo, hi) == pytest.approx((0.0025, 0.25), rel=1e-9)  # today's optimum τ ≈ 0.1–0.25 is inside
    d = _quiet_tune(cert_cascade)
    with pytest.warns(TauEdgeWarning, match="upper end"):
        old = tune(cert_cascade, options=TuningOptions(tau_range=(0.02, 0.25)))
    assert d.coupling == old.coupling == "robust"
    assert d.tau == pytest.approx(old.tau, rel=0.05)
    assert d.stats["objective_transitions"] == pytest.approx(old.stats["objective_transitions"], rel=0.05)
    for i in d.distinct_rows():
        assert d.sizes[d.names[i]]["states"] == pytest.approx(old.sizes[d.names[i]]["states"], rel=0.1)
    # the grid coupling's interior optimum (τ ≈ 0.03) lies in both ranges: the same predicted size
    grid, grid_old = d.stats["alternatives"]["grid"], old.stats["alternatives"]["grid"]
    assert grid == pytest.approx(grid_old, rel=1e-2)


# -- (c) edges --------------------------------------------------------------------------------------
def test_edge_warning_lower_end():
    # the two rooms' grid-coupling optimum is ≈ 0.58 min: a range starting at 0.7 is narrow on the wrong side
    cert = certify(rooms())
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        d = tune(cert, options=TuningOptions(coupling="grid", tau_range=(0.7, 1.0)))
    edge = [w for w in rec if issubclass(w.category, TauEdgeWarning)]
    assert len(edge) == 1 and d.tau == pytest.approx(0.7)
    msg = d.stats["tau_edge"]
    assert str(edge[0].message) == msg
    assert "lower end of the scanned range [0.7, 1] min" in msg and "a smaller τ may give a smaller abstraction" in msg
    assert "widen TuningOptions.tau_range" in msg and "warning: τ = 0.7 min is the lower end" in d.status


def test_edge_warning_upper_end_in_model_units(cert_room):
    with pytest.warns(TauEdgeWarning, match=r"τ = 0.5 min is the upper end of the scanned range \[0.01, 0.5\] min"):
        d = tune(cert_room, options=TuningOptions(tau_range=(0.01, 0.5)))
    assert "a larger τ may give a smaller abstraction" in d.stats["tau_edge"] and "warning:" in d.status


def test_no_warning_for_fixed_tau_or_caps(cert_room):
    d = _quiet_tune(cert_room, tau_range=(1.0, 1.0))  # τ fixed by the user: nothing to widen
    assert d.tau == 1.0 and d.stats["tau_edge"] is None
    # the pipeline's retry caps the derived range from above and keeps its lower end
    (lo, hi), _ = scanned_tau_range(cert_room)
    d = _quiet_tune(cert_room, tau_cap=hi * 0.6)
    assert d.stats["tau_range"] == pytest.approx((lo, hi * 0.6)) and d.tau == pytest.approx(hi * 0.6)
    assert d.stats["tau_at_cap"] == "tau_cap" and "(at tau_cap)" in d.status and "warning" not in d.status


def test_tuning_options_validate():
    assert TuningOptions().tau_range is None
    assert TuningOptions(tau_range=[0.1, 1]).tau_range == (0.1, 1.0)
    for bad in ((0.3, 0.1), (0.0, 1.0), (0.1, math.inf), (0.1,), "fast"):
        with pytest.raises(ValueError, match="tau_range"):
            TuningOptions(tau_range=bad)
    with pytest.raises(ValueError, match="tau_cap"):
        TuningOptions(tau_cap=-1.0)


# -- (d) time units ---------------------------------------------------------------------------------
def test_time_unit_validated_and_hashed():
    net = room()
    assert net.time_unit == "min" and room(unit=" h ").time_unit == "h"
    for bad in ("", "  ", 5, None):
        with pytest.raises(ModelError, match="time_unit"):
            room(unit=bad)
    # the key covers the unit; the default "s" keeps the keys of models saved before the field existed
    assert room(unit="min").content_key() != room(unit="s").content_key()
    s = room().systems[0]
    assert Network((s,), {}, {"room": _spec()}).content_key() == room(unit="s").content_key()


def test_time_unit_in_design_text(design_room, cert_room_seconds):
    d = design_room
    assert f"τ = {d.tau:.4g} min" in d.status and f"Design(τ={d.tau:.4g} min)" in repr(d)
    assert d.to_dict()["time_unit"] == "min" and "min" in d.to_dict()["status"]
    d = _quiet_tune(cert_room_seconds)
    assert f"τ = {d.tau:.4g} s (the time-scale cap T/2)" in d.status


def test_time_unit_in_report(tmp_path):
    from abstraction.pipeline import RunOptions, run
    from abstraction.report import write_outputs

    res = run(room(), options=RunOptions(runs=1))
    assert res.closed_loop.ok, res.closed_loop.status
    write_outputs(res, tmp_path, meta={"model": "thermal"})
    md = (tmp_path / "report.md").read_text()
    tau = res.design.tau
    assert f"τ = {tau:.4g} min" in md and "derived from the dynamics" in md
    assert "Reach times: mean " in md and f"min (τ = {tau:.4g} min)." in md
