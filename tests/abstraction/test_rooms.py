"""``benchmarks/rooms.py`` (issue 11: 10³ distinct subsystems) through the CLI at a small K: every
room is its own distinct subsystem (its own certificate, design and abstraction, counted by the report),
Safety and ReachAvoid rooms mixed, and every spec holds in the closed loop and in the static check."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest
from models import run_cli

BENCH = Path(__file__).resolve().parents[2] / "benchmarks"
sys.path.insert(0, str(BENCH))


def test_rooms_are_distinct_and_valid():
    import rooms

    from designer.spec import ReachAvoid, Safety

    net = rooms.network(24)
    assert len(net) == 24 and len(set(net.structural_keys)) == 24
    kinds = {type(net.specs[n]) for n in net.names}
    assert kinds == {Safety, ReachAvoid}
    for k, n in enumerate(net.names):  # a ring: each room hears both neighbours' temperature
        assert {j for j, _ in net.couplings[n]} == {f"room{(k - 1) % 24}", f"room{(k + 1) % 24}"}
    with pytest.raises(Exception, match="K = 2"):
        rooms.network(2)
    with pytest.raises(Exception, match="heater"):
        rooms.network(5, heater="gas")


def test_rooms_cli_all_specs_hold(tmp_path):
    K = 24
    out = tmp_path / "o"
    rc, stdout, stderr = run_cli(["run", f"{BENCH / 'rooms.py'}:network", "--pairs", str(K), "--out", str(out),
                                  "--no-cache", "--workers", "1", "--runs", "40"])
    assert rc == 0, stderr[-2000:]
    rep = json.loads((out / "report.json").read_text())
    # one abstraction per room: K distinct subsystems, K synthesis tasks, no two controllers alike
    assert len(rep["abstractions"]) == K == rep["design"]["stats"]["distinct"]
    assert rep["meta"]["synthesis"]["tasks"] == K
    assert len({a["transitions"] for a in rep["abstractions"].values()}) > K // 2
    cl = rep["closed_loop"]
    assert cl["ok"] and "all specs hold" in cl["status"]
    for k in ("relation_violations", "safety_violations", "unreached", "late", "domain_violations",
              "spec_violations"):
        assert cl[k] == 0, k
    assert cl["stats"]["subsystems"] == K
    # the status line lists 8 monitors and counts the rest (12 safety rooms here)
    assert "room14 safety; … 4 more (4 safety), spec violations 0" in cl["status"]
    assert set(cl["stats"]["specs"]) == {f"room{k}" for k in range(0, K, 2)}
    st = cl["static"]
    assert st["ok"] and st["pairs_checked"] == st["pairs_ok"] > 0
    # the certificates came from the closed form (one state per room), with λ = −∂f/∂T
    certs = rep["certification"]
    text = json.dumps(certs)
    assert "closed form" in text
    assert np.isfinite(cl["min_margin"]) and cl["min_margin"] > 0
