"""End to end: ``dbsynth run`` on a small network of my own (two coupled 1-D nonlinear subsystems,
ẋ = −x + 0.3 sin x + u + 0.2 w) where ``l`` has a parity spec from an HOA file and ``r`` reaches and
stays (the exact co-Büchi solver), then ``dbsynth verify``; every spec holds.

The parity spec is GF a ∨ FG b ("visit a infinitely often, or eventually stay in b") ∧ □B
(tests/abstraction/data/gf_a_or_fg_b.hoa, parity max even 3: a ↦ 2, b ∧ ¬a ↦ 0, else 1).  It is not
DBA-recognizable (Landweber): a DBA accepting bᵚ reaches an accepting state after some bⁿ¹, then
after bⁿ¹ c bⁿ² (c: neither), and so on — so it would accept bⁿ¹ c bⁿ² c …, which has no a and
infinitely many c's.  So it needs the parity solver, not DBA.
"""

from __future__ import annotations

import json
from pathlib import Path

from designer.spec import DBA, DPA, BoxSet, SpecError

HOA = Path(__file__).parent / "data" / "gf_a_or_fg_b.hoa"

SRC = """import casadi as ca

from designer import Box, ControlSystem, Network
from designer.spec import DPA, BoxSet, ReachStay


def net():
    systems = []
    X, U = Box([-2.0], [2.0]), Box([-2.5], [2.5])
    for name in ("l", "r"):
        x, u, w = ca.SX.sym(f"x{{name}}"), ca.SX.sym(f"u{{name}}"), ca.SX.sym(f"w{{name}}")
        systems.append(ControlSystem(name, x, u, w, -x + 0.3 * ca.sin(x) + u + 0.2 * w, X, U))
    a, b = BoxSet([0.8], [1.6]), BoxSet([-1.6], [-0.8])
    safe = BoxSet([-1.9], [1.9])
    specs = {{"l": DPA({path!r}, regions={{"a": a, "b": b}}, safe=safe),
             "r": ReachStay(target=BoxSet([-0.5], [0.5]), safe=safe)}}
    return Network(tuple(systems), {{"l": (("r", 0),), "r": (("l", 0),)}}, specs)
"""


def test_the_file_is_a_parity_automaton_not_a_dba():
    d = DPA(HOA, regions={"a": BoxSet([0.8], [1.6]), "b": BoxSet([-1.6], [-0.8])})
    assert d.kind == "parity" and d.table.parity_name == "parity max even 3" and d.notation == "DPA(gf_a_or_fg_b.hoa)"
    try:
        DBA(HOA, regions={"a": BoxSet([0.8], [1.6]), "b": BoxSet([-1.6], [-0.8])})
    except SpecError as e:
        assert "read it as designer.spec.DPA" in str(e)
    else:  # pragma: no cover
        raise AssertionError("DBA accepted a parity automaton")


def test_cli_parity_and_reach_stay(tmp_path):
    """``--no-cache``: no result cache, but the compiled kernels' default cache (a fresh
    DBSYNTH_CACHE_DIR would rebuild them: ≈ 40 s more on this machine)."""
    from typer.testing import CliRunner

    from abstraction.cli import app

    (tmp_path / "parity_model.py").write_text(SRC.format(path=str(HOA)))
    out = tmp_path / "out"
    r = CliRunner().invoke(app, ["run", f"{tmp_path / 'parity_model.py'}:net", "--out", str(out), "--no-cache",
                                 "--runs", "12", "--tau", "0.18", "--max-inputs", "41"])
    assert r.exit_code == 0, r.output
    cl = json.loads((out / "report.json").read_text())["closed_loop"]
    assert cl["ok"] and cl["spec_violations"] == 0, cl["status"]
    md = (out / "report.md").read_text()
    v = CliRunner().invoke(app, ["verify", str(out)])
    assert v.exit_code == 0, v.output
    info = cl["stats"]["specs"]["l"]
    assert info["kind"] == "parity" and info["runs"] == 12 and info["memory_checked"]
    assert info["memory_mismatches"] == 0 and info["outside_domain"] == 0 and info["odd_cycles"] == 0
    assert info["runs_with_cycle"] == 12 and info["cycles_checked"] > 12       # every run closed cycles
    assert all(p % 2 == 0 for p in info["final_window_max_priority"])
    rs = cl["stats"]["specs"]["r"]
    assert rs["kind"] == "reach-stay" and rs["in_R_at_end"] == 12
    assert "| l | DPA | DPA(gf_a_or_fg_b.hoa) ∧ □B | closed cycles of the product path:" in md
    rep = json.loads((tmp_path / "out" / "report.json").read_text())
    assert rep["closed_loop"]["stats"]["specs"]["l"]["odd_cycles"] == 0
