"""The tuner's batched pieces (issue 11, 10³ distinct subsystems) against their one-by-one definitions:
the posts' spreads (stacked expm) against ``_spread`` row by row, and the vectorized geometric program
against one program per group (the robust coupling's program is separable over the groups)."""

import functools
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from designer import certify
from designer.tuning import TuningOptions, _FixedTauProgram, _groups, _spread, _spreads, _target_room

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))


@functools.lru_cache(maxsize=None)
def _cert(kind: str):
    import heterogeneous
    import rooms

    net = {"power": lambda: rooms.network(7), "water": lambda: rooms.network(5, heater="water"),
           "hetero": lambda: heterogeneous.network(4)}[kind]()
    return certify(net)


@settings(max_examples=20, deadline=None)
@given(kind=st.sampled_from(["power", "water", "hetero"]), coupling=st.sampled_from(["robust", "grid"]),
       log_tau=st.floats(-3, 1.5))
def test_batched_spreads_equal_row_by_row(kind, coupling, log_tau):
    cert = _cert(kind)
    tau = float(np.exp(log_tau))
    rows = list(range(len(cert.network)))
    batched = _spreads(cert, rows, tau, coupling)
    for i, r in zip(rows, batched):
        one = _spread(cert, i, tau, coupling)
        assert r.shape == one.shape
        assert np.allclose(r, one, rtol=1e-10, atol=1e-14)
        assert np.all(r > 0)  # every room is coupled: a zero spread would mean the batch lost a term


@pytest.mark.parametrize("kind", ["power", "water", "hetero"])
def test_vectorized_program_equals_one_program_per_group(kind):
    cert = _cert(kind)
    net = cert.network
    opts = TuningOptions(tau_range=(0.05, 5.0))
    groups = _groups(cert)
    G = int(groups.max()) + 1
    rows = [int(np.flatnonzero(groups == g)[0]) for g in range(G)]
    room = [_target_room(net, net.names[i], opts) for i in rows]
    arrays = cert.arrays()
    tau = 0.3 if kind == "hetero" else 3.0
    polys = _FixedTauProgram.poly(cert, rows, tau, "robust")
    pattern = tuple(tuple(bool(v > 0) for v in p) for p in polys)
    joint = _FixedTauProgram(cert, groups, opts, rows, room, arrays, "robust", pattern).solve(tau, polys)
    assert joint is not None
    total = 0.0
    for gi, i in enumerate(rows):
        one_groups = np.zeros_like(groups)  # a program of group gi alone (G = 1: nothing to vectorize)
        prog = _FixedTauProgram(cert, one_groups, opts, [i], [room[gi]], arrays, "robust", (pattern[gi],))
        res = prog.solve(tau, [polys[gi]])
        assert res is not None
        total += res[0]
        for k in (1, 2, 3):  # ε, ω, η (the optimum is flat along ω: the solver's tolerance shows at 1e-4)
            assert res[k][0] == pytest.approx(joint[k][gi], rel=1e-3)
        assert res[4][0] == joint[4][gi]
    assert total == pytest.approx(joint[0], rel=1e-4)
