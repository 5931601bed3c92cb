"""`dbsynth run path.py:fn` on networks mixing spec types (issue 9 §3), then `dbsynth verify`: the report
shows each subsystem's spec and the closed-loop visit counts / acceptance / stays."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from abstraction.cli import app


def _run_and_verify(model_src: str, tmp_path, monkeypatch, extra: list[str], rebuild: bool = False):
    monkeypatch.setenv("DBSYNTH_CACHE_DIR", str(tmp_path / "cache"))
    (tmp_path / "mixed_model.py").write_text(model_src)
    out = tmp_path / "out"
    r = CliRunner().invoke(app, ["run", f"{tmp_path / 'mixed_model.py'}:net", "--out", str(out), *extra])
    assert r.exit_code == 0, r.output
    rep = json.loads((out / "report.json").read_text())
    cl = rep["closed_loop"]
    assert cl["ok"] and cl["spec_violations"] == 0, cl["status"]
    md = (out / "report.md").read_text()
    v = CliRunner().invoke(app, ["verify", str(out)])
    assert v.exit_code == 0, v.output
    if rebuild:   # the rebuilt abstractions give the saved controllers' keys (problem_key), re-simulated
        v = CliRunner().invoke(app, ["verify", str(out), "--rebuild", "--runs", "8"])
        assert v.exit_code == 0, v.output
    return cl, md


def test_cli_small_mixed_specs(tmp_path, monkeypatch):
    """Default-suite version: small_pair with a: F(p & F q) (LTL), b: ◇□R (reach and stay)."""
    src = "from tests.abstraction.test_spec_pipeline import _mixed\n\n\ndef net():\n    return _mixed('ltl')\n"
    cl, md = _run_and_verify(src, tmp_path, monkeypatch, ["--runs", "12", "--tau", "0.25", "--max-inputs", "41"])
    specs = cl["stats"]["specs"]
    assert specs["a"]["accepted"] == specs["a"]["runs"] == 12 and specs["a"]["monitor_disagreements"] == 0
    assert specs["b"]["in_R_at_end"] == 12
    assert "| a | LTL |" in md and "| b | ReachStay | ◇□R ∧ □B |" in md and "accepted 12/12 runs" in md


@pytest.mark.slow
def test_cli_mixed_specs_cascade(tmp_path, monkeypatch):
    """The issue's demo: the paper's cascade, N = 2, one spec type per subsystem, all in dense time."""
    src = "from designer.examples import mixed_specs_cascade\n\n\ndef net():\n    return mixed_specs_cascade()\n"
    cl, md = _run_and_verify(src, tmp_path, monkeypatch, ["--runs", "24"], rebuild=True)
    specs = cl["stats"]["specs"]
    patrol = specs["s1_1"]
    assert min(patrol["visits_min"]) >= 2 and max(patrol["max_gap"]) <= patrol["bound"]   # both, again and again
    assert specs["s1_2"]["accepted"] == specs["s1_2"]["runs"] and specs["s1_2"]["monitor_disagreements"] == 0
    assert specs["s2_2"]["in_R_at_end"] == 24
    assert cl["safety_violations"] == 0 and cl["min_margin"] > 0
    assert "visits per target" in md and "| s2_1 | Safety | □B |" in md
