"""Safety(B) against ReachAvoid(B, B) on a ring of rooms: the pure safety spec keeps ε small
(``TuningOptions.safety_fraction``), so it certifies more of B (issue 9's must-show)."""

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))

import _rooms_ring as ring  # noqa: E402

from abstraction.pipeline import RunOptions, run  # noqa: E402


def _certified(res) -> dict:
    """Per distinct room: the length of B covered by the relation intervals of the winning cells / |B|."""
    out = {}
    for loc in res.controllers.distinct:
        x = np.sort(loc.grid.points(np.flatnonzero(loc.controller.winning))[:, 0])
        eps = loc.epsilon
        lo = np.maximum(x - eps, 18.0)
        hi = np.minimum(x + eps, 24.0)
        # union of the intervals (sorted by lower end)
        total, cur_lo, cur_hi = 0.0, lo[0], hi[0]
        for a, b in zip(lo[1:], hi[1:]):
            if a > cur_hi:
                total += cur_hi - cur_lo
                cur_lo, cur_hi = a, b
            else:
                cur_hi = max(cur_hi, b)
        out[loc.name] = (total + cur_hi - cur_lo) / 6.0
    return out


def test_safety_spec_tunes_a_smaller_epsilon():
    s = run(ring.safety(), options=RunOptions(), stop_after="tune").design
    r = run(ring.reach_avoid(), options=RunOptions(), stop_after="tune").design
    assert np.all(s.epsilon + s.eta <= 0.1 * 3.0 * (1 + 1e-9))      # safety_fraction · inradius of B
    assert np.all(s.epsilon < r.epsilon)
    # a safety spec has no target: where its room binds, the table says whose room it is
    assert set(s.binding.values()) == {"η condition (Cor. 1) + safe-set room"}
    assert set(r.binding.values()) == {"η condition (Cor. 1) + target room"}


@pytest.mark.slow
def test_safety_certifies_more_than_reach_avoid_on_a_ring_of_rooms():
    safe = run(ring.safety(), options=RunOptions(runs=20))
    ra = run(ring.reach_avoid(), options=RunOptions(runs=20))
    assert safe.closed_loop.ok and ra.closed_loop.ok
    cs, cr = _certified(safe), _certified(ra)
    print("certified share of B — Safety:", cs, "ReachAvoid(B, B):", cr)
    assert sum(cs.values()) > sum(cr.values())
    assert all(cs[k] >= cr[k] for k in cs)
