"""``--config`` files, option precedence, model files, help and progress lines of the CLI."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from abstraction.config import ConfigError, build_options, load_config, parse_bytes


@pytest.mark.parametrize("text,bytes_", [("4 GiB", 4 << 30), ("512M", 512 << 20), ("2.5GB", 2_500_000_000),
                                         (1024, 1024), ("1k", 1024)])
def test_parse_bytes(text, bytes_):
    assert parse_bytes(text) == bytes_


@pytest.mark.parametrize("bad", ["", "12XB", "-3G", True, "G"])
def test_parse_bytes_refuses(bad):
    with pytest.raises(ConfigError, match="memory_budget"):
        parse_bytes(bad)


def test_config_mirrors_run_options_and_cli_overrides(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text('runs = 7\nmemory_budget = "1 GiB"\nmin_domain_fraction = 0.05\n'
                 '[tuning]\ntau_range = [0.05, 0.2]\nmax_inputs = 41\ncoupling = "robust"\n'
                 '[certify]\nc_alpha = 1.0\n')
    cfg = load_config(f)
    opts = build_options(cfg, run={"runs": None, "seed": 3}, tuning={"max_inputs": 11, "coupling": None})
    assert opts.runs == 7 and opts.seed == 3 and opts.min_domain_fraction == 0.05
    assert opts.memory_budget == 1 << 30 and opts.tuning.memory_budget == 1 << 30
    assert opts.tuning.tau_range == (0.05, 0.2) and opts.tuning.coupling == "robust"
    assert opts.tuning.max_inputs == 11            # the command line wins
    assert opts.certify.c_alpha == 1.0


@pytest.mark.parametrize("text,needle", [
    ("bogus = 1\n", "bogus: unknown option — valid keys are"),
    ("[tuning]\ntau_range = 0.1\n", "tau_range = 0.1: expected"),
    ("[certify]\nnorm = 'euclid'\n", "[certify] norm = 'euclid': expected"),
    ("runs = 1.5\n", "runs = 1.5: expected"),
    ("[tuning]\nmax_inputs = 1\n", "max_inputs must be >= 2"),
    ("tuning = 3\n", "must be tables"),
])
def test_config_errors_name_the_key(tmp_path, text, needle):
    f = tmp_path / "c.toml"
    f.write_text(text)
    with pytest.raises(ConfigError) as ei:
        build_options(load_config(f), run={}, tuning={})
    assert needle in str(ei.value)


def test_relation_from_config_and_command_line(tmp_path):
    """[certify] relation mirrors CertifyOptions.relation; --relation (the ``certify`` overrides) wins."""
    f = tmp_path / "c.toml"
    f.write_text('[certify]\nrelation = "bisimulation"\n')
    cfg = load_config(f)
    assert build_options(cfg, run={}, tuning={}).certify.relation == "bisimulation"
    assert build_options(cfg, run={}, tuning={}, certify={"relation": "growth"}).certify.relation == "growth"
    assert build_options(cfg, run={}, tuning={}, certify={"relation": None}).certify.relation == "bisimulation"
    assert build_options(None, run={}, tuning={}).certify.relation == "auto"


def test_a_key_in_the_wrong_table_is_sent_to_its_table(tmp_path):
    """`relation` (a CertifyOptions field) at the top level, `runs` (a RunOptions field) under [tuning]."""
    f = tmp_path / "c.toml"
    f.write_text('relation = "growth"\n')
    with pytest.raises(ConfigError, match=r"relation: unknown option \(relation belongs in \[certify\]\)"):
        load_config(f)
    f.write_text('[tuning]\nruns = 3\nmax_inputs = 9\n')
    with pytest.raises(ConfigError, match=r"runs belongs in the top level"):
        load_config(f)


def test_several_unknown_keys_in_one_error(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text("bogus = 1\nrunz = 2\n[tuning]\nmax_input = 3\n[certify]\nrelashun = 'auto'\n")
    with pytest.raises(ConfigError) as ei:
        load_config(f)
    msg = str(ei.value)
    assert "\n" not in msg
    assert "unknown options bogus, runz, [tuning] max_input, [certify] relashun — valid keys are" in msg
    for section, key in (("top level", "min_domain_fraction"), ("[tuning]", "max_inputs"), ("[certify]", "relation")):
        assert section in msg and key in msg


def _dbsynth(*args, cwd):
    exe = Path(sys.executable).with_name("dbsynth")
    return subprocess.run([str(exe), *args], cwd=cwd, capture_output=True, text=True, timeout=300)


def test_no_arguments_prints_help_and_version(tmp_path):
    r = _dbsynth(cwd=tmp_path)
    assert r.returncode == 0 and "Usage: dbsynth" in r.stdout and "verify" in r.stdout
    r = _dbsynth("--version", cwd=tmp_path)
    assert r.returncode == 0 and r.stdout.startswith("dbsynth 0.")
    r = _dbsynth("run", "-h", cwd=tmp_path)
    assert r.returncode == 0 and "--memory-budget" in r.stdout and "--config" in r.stdout
    assert list(tmp_path.iterdir()) == []


def test_model_file_path_plain_progress_and_json_log(tmp_path):
    """MODEL as path/to/file.py:function (importing a sibling), design only, non-TTY progress lines."""
    d = tmp_path / "models"
    d.mkdir()
    (d / "helpers.py").write_text("LIMIT = 1.0\n")
    (d / "plant.py").write_text(
        "import casadi as ca\nfrom helpers import LIMIT\n"
        "from designer import BoxSet, ControlSystem, Network, ReachAvoid\n"
        "def plant():\n"
        "    x, u = ca.SX.sym('x', 2), ca.SX.sym('u')\n"
        "    s = ControlSystem('p', x, u, ca.SX(0, 1), ca.vertcat(-x[0] + x[1], -2 * x[1] + u),\n"
        "                      ([-LIMIT] * 2, [LIMIT] * 2), ([-1], [1]))\n"
        "    return Network((s,), {}, {'p': ReachAvoid(BoxSet([0, 0], [0.6, 0.6]), BoxSet([-1] * 2, [1] * 2))})\n")
    r = _dbsynth("design", "models/plant.py:plant", "--out", "o", "--log-json", "p.jsonl", "--max-inputs", "41",
                 cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "[" in r.stderr and "] certify: 1/1" in r.stderr and "] tune: " in r.stderr
    recs = [json.loads(line) for line in (tmp_path / "p.jsonl").read_text().splitlines()]
    assert recs[0]["stage"] == "certify" and {"time", "done", "total"} <= set(recs[0])
    rep = json.loads((tmp_path / "o" / "report.json").read_text())
    assert rep["meta"]["model"] == "models/plant.py:plant" and "p" in rep["design"]["subsystems"]
    assert rep["paper_hand_choice"] is None and "hand choice" not in (tmp_path / "o" / "report.md").read_text()
    # the same log file may be rewritten by dbsynth (it wrote it), and the output replaced with --force
    r = _dbsynth("design", "models/plant.py:plant", "--out", "o", "--force", "--log-json", "p.jsonl",
                 "--max-inputs", "41", cwd=tmp_path)
    assert r.returncode == 0, r.stderr


def test_verify_resolves_the_model_from_where_run_started(tmp_path, monkeypatch):
    """A relative ``path.py:function`` recorded by `run` is found by `verify` from any directory."""
    from abstraction.cli import _load_recorded_model

    (tmp_path / "models").mkdir()
    (tmp_path / "models" / "tiny.py").write_text(
        "import casadi as ca\nfrom designer import BoxSet, ControlSystem, Network, ReachAvoid\n"
        "def net():\n    x, u = ca.SX.sym('x', 1), ca.SX.sym('u')\n"
        "    s = ControlSystem('t', x, u, ca.SX(0, 1), -x + u, ([-1], [1]), ([-1], [1]))\n"
        "    return Network((s,), {}, {'t': ReachAvoid(BoxSet([0], [.5]), BoxSet([-1], [1]))})\n")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    net = _load_recorded_model({"model": "models/tiny.py:net", "model_cwd": str(tmp_path), "pairs": None})
    assert net.names == ("t",)
