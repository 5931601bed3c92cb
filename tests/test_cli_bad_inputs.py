"""Issue 7 §1, §2, §4: every bad input gets one line, the right exit code, and loses nothing.

Each case runs ``dbsynth`` in-process (``abstraction.cli.main``) inside a scratch working directory
holding a model package, a user file and (for §2) copies of one real output, and asserts:

* the exit code (2 for the user's errors, 1 for dbsynth's own);
* exactly one line on stderr, no ``Traceback``;
* no file outside ``--out`` created, changed or removed (a snapshot of names, sizes, mtimes, hashes);
* ``--out`` exactly as it was before (absent stays absent: no staging directory left behind).

The signal cases run the real console script in a subprocess and send SIGINT/SIGTERM/SIGHUP while
it works.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

MODELS = '''
import casadi as ca
import numpy as np
from designer import BoxSet, ControlSystem, Network, ReachAvoid, cascade


def _one(n=2):
    x, u = ca.SX.sym("x", n), ca.SX.sym("u")
    f = -x + ca.vertcat(u, *([0] * (n - 1)))
    return ControlSystem("a", x, u, ca.SX(0, 1), f, ([-1] * n, [1] * n), ([-1], [1]))


def raises():
    raise ValueError("the pump curve table is empty")


def bare_set():
    return Network((_one(),), {}, {"a": BoxSet([-1, -1], [1, 1])})


def wrong_dim():
    return Network((_one(),), {}, {"a": ReachAvoid(BoxSet([0, 0, 0], [.5, .5, .5]), BoxSet([-1] * 3, [1] * 3))})


def no_spec():
    return Network((_one(),), {}, {})


def not_a_network():
    return 42


def bad_box():
    x, u = ca.SX.sym("x", 1), ca.SX.sym("u")
    return ControlSystem("a", x, u, ca.SX(0, 1), -x + u, ([1], [-1]), ([-1], [1]))


def needs_args(k):
    return cascade(k)


def paper_small():
    return cascade(1)
'''

# issue 9: the other spec types' user errors (LTL formulas, regions outside X')
MODELS += '''

from designer.spec import LTL, Recurrence


def _ltl(formula):
    return Network((_one(),), {}, {"a": LTL(formula, regions={"p": BoxSet([0, 0], [.5, .5])})})


def ltl_unknown_region():
    return _ltl("F (p & F q)")


def ltl_unsat():
    return _ltl("F (p & !p)")


def ltl_outside_fragment():
    return _ltl("G F p")


def region_outside_x():
    return Network((_one(),), {}, {"a": Recurrence(targets=(BoxSet([5, 5], [6, 6]),), safe=BoxSet([-1, -1], [1, 1]))})
'''
# issue 9: a user's Büchi automaton (HOA) that does not parse / is nondeterministic / names an unknown region
MODELS += '''

from pathlib import Path

from designer.spec import DBA


def _dba(file, regions=("p", "q")):
    regs = {r: BoxSet([0, 0], [.5, .5]) for r in regions}
    return Network((_one(),), {}, {"a": DBA(str(Path(__file__).parent / file), regions=regs)})


def dba_not_hoa():
    return _dba("broken.hoa")


def dba_nondeterministic():
    return _dba("nondet.hoa")


def dba_unknown_atom():
    return _dba("gf.hoa", regions=("p", "r"))
'''
_HOA = (Path(__file__).parent / "abstraction" / "data" / "gf_p_gf_q.hoa").read_text()
HOA_FILES = {"gf.hoa": _HOA, "broken.hoa": _HOA.replace("[0&1] 2", "[0&1 2", 1),
             "nondet.hoa": _HOA.replace("[!0] 0\nState: 1", "[!0] 0\n[!1] 1\nState: 1")}


def _snapshot(root: Path, skip: set[str]) -> dict:
    """name → (kind, size, mtime_ns, sha256) for everything under ``root`` except the ``skip`` tops."""
    out = {}
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root)
        if rel.parts[0] in skip:
            continue
        if p.is_dir():
            out[str(rel)] = ("dir", 0, 0, "")
        else:
            st = p.stat()
            out[str(rel)] = ("file", st.st_size, st.st_mtime_ns, hashlib.sha256(p.read_bytes()).hexdigest())
    return out


@pytest.fixture(scope="module")
def real_output(tmp_path_factory):
    """One real `dbsynth run` output (the cascade with one pair), reused by every §2 case."""
    root = tmp_path_factory.mktemp("real")
    with pytest.MonkeyPatch.context() as mp:  # the result cache of this test, not the user's
        mp.setenv("DBSYNTH_CACHE_DIR", str(root / "cache"))
        rc, _, err = _main(["run", "--pairs", "1", "--out", str(root / "out"), "--runs", "2"])
    assert rc == 0, err
    # stderr is no terminal: timestamped progress, and the retry is shown when it happens
    assert "] certify: 1/1" in err and "] retry: winning domain below 20% of the safe set" in err
    # the report says where the tasks ran and what the cache gave (a fresh cache: all misses)
    md = (root / "out" / "report.md").read_text()
    assert f"synthesis: 2 task(s) on serial; cache 0 hit(s), 2 miss(es) ({root / 'cache'}" in md, md
    return root / "out"


def _main(argv: list[str]) -> tuple[int, str, str]:
    """Run the console entry point in-process; returns (exit code, stdout, stderr)."""
    from models import run_cli

    return run_cli(argv)


@pytest.fixture
def workdir(tmp_path, monkeypatch, real_output):
    """A user's working directory: a model package, a notes file, a previous output, tampered copies."""
    w = tmp_path / "work"
    (w / "mymodels").mkdir(parents=True)
    (w / "mymodels" / "__init__.py").write_text("")
    (w / "mymodels" / "nets.py").write_text(MODELS)
    for fname, text in HOA_FILES.items():
        (w / "mymodels" / fname).write_text(text)
    (w / "notes.txt").write_text("my notes\n")
    shutil.copytree(real_output, w / "prev")
    shutil.copytree(real_output, w / "prev_foreign")
    (w / "prev_foreign" / "mine.txt").write_text("not dbsynth's\n")
    # §2 tampering: one choice edited (manifest and array digest both disagree)
    shutil.copytree(real_output, w / "t_choice")
    p = w / "t_choice" / "controllers" / "s1_1.npz"
    z = dict(np.load(p))
    i = int(np.flatnonzero(z["choice"] >= 0)[0])
    z["choice"][i] = (z["choice"][i] + 1) % 7
    np.savez_compressed(p, **z)
    # ... and the same edit with the directory manifest re-signed: the array digest still catches it
    shutil.copytree(w / "t_choice", w / "t_resigned")
    man = json.loads((w / "t_resigned" / ".dbsynth").read_text())
    man["files"]["controllers/s1_1.npz"] = hashlib.sha256(
        (w / "t_resigned" / "controllers" / "s1_1.npz").read_bytes()).hexdigest()
    (w / "t_resigned" / ".dbsynth").write_text(json.dumps(man))
    # every choice edited, re-signed
    shutil.copytree(real_output, w / "t_all")
    p = w / "t_all" / "controllers" / "s2_1.npz"
    z = dict(np.load(p))
    z["choice"] = np.where(z["choice"] >= 0, 0, z["choice"]).astype(z["choice"].dtype)
    np.savez_compressed(p, **z)
    man = json.loads((w / "t_all" / ".dbsynth").read_text())
    man["files"]["controllers/s2_1.npz"] = hashlib.sha256(p.read_bytes()).hexdigest()
    (w / "t_all" / ".dbsynth").write_text(json.dumps(man))
    # a flipped byte, a missing controller, an edited report
    shutil.copytree(real_output, w / "t_byte")
    p = w / "t_byte" / "controllers" / "s2_1.npz"
    b = bytearray(p.read_bytes())
    b[len(b) // 2] ^= 0xFF
    p.write_bytes(bytes(b))
    shutil.copytree(real_output, w / "t_missing")
    (w / "t_missing" / "controllers" / "s1_1.npz").unlink()
    shutil.copytree(real_output, w / "t_report")
    rep = json.loads((w / "t_report" / "report.json").read_text())
    next(iter(rep["design"]["subsystems"].values()))["eta"] *= 0.999
    (w / "t_report" / "report.json").write_text(json.dumps(rep))
    (w / "afile").write_text("x")
    (w / "typo.toml").write_text("[tuning]\nmax_input = 11\n")
    (w / "wrongtype.toml").write_text('runs = "many"\n')
    (w / "rejected.toml").write_text("[tuning]\ntarget_fraction = 2.0\n")
    (w / "badexec.toml").write_text("executor = 0\n")
    (w / "typos.toml").write_text("runz = 3\n[tuning]\nmax_input = 11\ncupling = 'robust'\n")
    (w / "badrel.toml").write_text("[certify]\nrelation = 'sometimes'\n")
    (w / "negruns.toml").write_text("runs = -3\n")
    (w / "emptydir").mkdir()
    monkeypatch.chdir(w)
    monkeypatch.syspath_prepend(str(w))
    monkeypatch.setenv("DBSYNTH_LOG_DIR", str(tmp_path / "logs"))
    monkeypatch.setenv("DBSYNTH_CACHE_DIR", str(tmp_path / "cache"))
    for mod in [m for m in sys.modules if m == "mymodels" or m.startswith("mymodels.")]:
        del sys.modules[mod]
    return w


M = "mymodels.nets"
# (id, argv, exit code, needle in the one stderr line, the --out path whose state must not change)
CASES = [
    # §1 output directories and arguments
    ("out-cwd", ["run", "--out", "."], 2, "not empty and holds no dbsynth output", "."),
    ("out-model-package", ["run", "--out", "mymodels"], 2, "not empty and holds no dbsynth output", "mymodels"),
    ("out-model-package-force", ["run", "--out", "mymodels", "--force"], 2, "holds no dbsynth output", "mymodels"),
    ("out-is-file", ["run", "--out", "afile"], 2, "is an existing file", "afile"),
    ("out-under-file", ["run", "--out", "afile/sub"], 2, "is a file, not a directory", "afile"),
    ("out-proc", ["run", "--out", "/proc/dbsynth_out"], 2, "under /proc", None),
    ("out-dev-null", ["run", "--out", "/dev/null/x"], 2, "under /dev", None),
    ("out-previous-no-force", ["run", "--out", "prev"], 2, "pass --force to replace it", "prev"),
    ("out-previous-foreign", ["run", "--out", "prev_foreign", "--force"], 2, "did not write (mine.txt)",
     "prev_foreign"),
    ("seed-negative", ["run", "--seed", "-1", "--out", "new"], 2, "--seed must be >= 0", "new"),
    ("retries-negative", ["run", "--retries", "-1", "--out", "new"], 2, "--retries must be >= 0", "new"),
    ("runs-zero", ["run", "--runs", "0", "--out", "new"], 2, "--runs must be >= 1", "new"),
    ("pairs-zero", ["run", "--pairs", "0", "--out", "new"], 2, "--pairs must be >= 1", "new"),
    ("max-inputs-one", ["design", "--max-inputs", "1", "--out", "new"], 2, "--max-inputs must be >= 2", "new"),
    ("unknown-option", ["run", "--bogus", "--out", "new"], 2, "No such option", "new"),
    ("seed-not-int", ["run", "--seed", "abc", "--out", "new"], 2, "Invalid value for '--seed'", "new"),
    ("verify-seed-negative", ["verify", "prev", "--seed", "-2"], 2, "--seed must be >= 0", "prev"),
    ("tau-zero", ["run", "--tau", "0", "--out", "new"], 2, "--tau '0': expected a positive value", "new"),
    ("tau-inverted", ["run", "--tau", "0.3:0.1", "--out", "new"], 2, "range lo:hi with 0 < lo <= hi", "new"),
    ("memory-budget-unit", ["run", "--memory-budget", "12XB", "--out", "new"], 2, "--memory-budget = '12XB'", "new"),
    ("coupling-unknown", ["run", "--coupling", "tight", "--out", "new"], 2, "--coupling must be auto, grid", "new"),
    ("min-domain-range", ["run", "--min-domain", "1.5", "--out", "new"], 2, "--min-domain must be in [0, 1)", "new"),
    ("epsilon-max-negative", ["run", "--epsilon-max", "-1", "--out", "new"], 2, "--epsilon-max must be > 0", "new"),
    ("config-missing", ["run", "--config", "nope.toml", "--out", "new"], 2, "--config nope.toml: no such file", "new"),
    ("config-not-toml", ["run", "--config", "notes.txt", "--out", "new"], 2, "not valid TOML", "new"),
    ("config-unknown-key", ["run", "--config", "typo.toml", "--out", "new"], 2, "[tuning] max_input: unknown option",
     "new"),
    ("config-wrong-type", ["run", "--config", "wrongtype.toml", "--out", "new"], 2,
     "runs = 'many': expected an integer", "new"),
    ("config-out-of-range", ["run", "--config", "negruns.toml", "--out", "new"], 2,
     "negruns.toml: RunOptions.runs must be >= 1, got -3", "new"),
    # issue 8 §8: every unknown key of the file in one line; --relation and its config key
    ("config-unknown-keys", ["run", "--config", "typos.toml", "--out", "new"], 2,
     "unknown options runz, [tuning] max_input, [tuning] cupling — valid keys are (top level: cache", "new"),
    ("relation-unknown", ["run", "--relation", "sometimes", "--out", "new"], 2,
     "--relation must be auto, bisimulation or growth, got 'sometimes'", "new"),
    ("relation-unknown-design", ["design", "--relation", "bisim", "--out", "new"], 2,
     "--relation must be auto, bisimulation or growth, got 'bisim'", "new"),
    ("config-relation-rejected", ["run", "--config", "badrel.toml", "--out", "new"], 2,
     "[certify] relation = 'sometimes': expected", "new"),
    ("config-rejected", ["run", "--config", "rejected.toml", "--out", "new"], 2, "target_fraction must be in (0, 1]",
     "new"),
    ("log-json-foreign", ["run", "--log-json", "notes.txt", "--out", "new"], 2, "was not written by dbsynth", "new"),
    ("log-json-inside-out", ["run", "--log-json", "prev/log.jsonl", "--out", "prev", "--force"], 2,
     "lies inside --out", "prev"),
    ("model-file-missing", ["run", "nosuch/file.py:f", "--out", "new"], 2, "no such file nosuch/file.py", "new"),
    # §2 controller integrity
    ("verify-one-choice", ["verify", "t_choice"], 2, "s1_1.npz: content differs from the sha256", "t_choice"),
    ("verify-one-choice-resigned", ["verify", "t_resigned"], 2, "array 'choice' does not match", "t_resigned"),
    ("verify-all-choices", ["verify", "t_all"], 2, "array 'choice' does not match", "t_all"),
    ("verify-byte-flip", ["verify", "t_byte"], 2, "s2_1.npz: content differs", "t_byte"),
    ("verify-missing", ["verify", "t_missing"], 2, "s1_1.npz: listed in .dbsynth but missing", "t_missing"),
    ("verify-report-edited", ["verify", "t_report"], 2, "report.json: content differs", "t_report"),
    ("verify-not-output", ["verify", "mymodels"], 2, "not a dbsynth output", "mymodels"),
    ("verify-no-dir", ["verify", "nowhere"], 2, "no such directory", "nowhere"),
    ("verify-a-file", ["verify", "notes.txt"], 2, "notes.txt: is a file, not a directory", "notes.txt"),
    ("verify-rebuild-tampered", ["verify", "t_all", "--rebuild"], 2, "array 'choice' does not match", "t_all"),
    # §4 the user's model
    ("model-raises", ["run", f"{M}:raises", "--out", "new"], 2, "raised ValueError in the model's own code: the pump "
     "curve table is empty (at", "new"),
    ("model-bare-set", ["run", f"{M}:bare_set", "--out", "new"], 2, "got BoxSet, expected a spec", "new"),
    ("model-wrong-dim", ["run", f"{M}:wrong_dim", "--out", "new"], 2, "is 3-D but the system has n = 2", "new"),
    ("model-no-spec", ["run", f"{M}:no_spec", "--out", "new"], 2, "the network has no specs at all", "new"),
    ("model-not-network", ["run", f"{M}:not_a_network", "--out", "new"], 2, "returned int, expected", "new"),
    ("model-bad-box", ["run", f"{M}:bad_box", "--out", "new"], 2, "is invalid: box is empty/inverted", "new"),
    ("model-needs-args", ["run", f"{M}:needs_args", "--out", "new"], 2, "cannot be called without arguments", "new"),
    ("model-no-module", ["run", "nosuch.mod:f", "--out", "new"], 2, "cannot import module 'nosuch.mod'", "new"),
    ("model-no-function", ["run", f"{M}:nosuch", "--out", "new"], 2, "has no function 'nosuch'", "new"),
    ("model-malformed", ["run", "justaname", "--out", "new"], 2, "must look like package.module:function", "new"),
    # issue 11: scale-out and cache options
    ("workers-zero", ["run", "--workers", "0", "--out", "new"], 2, "--workers must be >= 1, got 0", "new"),
    ("scheduler-bad-port", ["run", "--scheduler", "tcp://127.0.0.1:99999", "--out", "new"], 2,
     "--scheduler 'tcp://127.0.0.1:99999': port 99999 is not a TCP port (1–65535)", "new"),
    ("workers-not-int", ["run", "--workers", "two", "--out", "new"], 2, "Invalid value for '--workers'", "new"),
    ("workers-and-scheduler", ["run", "--workers", "2", "--scheduler", "tcp://127.0.0.1:8786", "--out", "new"], 2,
     "--workers and --scheduler exclude each other", "new"),
    ("scheduler-not-address", ["run", "--scheduler", "mycluster", "--out", "new"], 2,
     "--scheduler 'mycluster': not a scheduler address", "new"),
    ("scheduler-bare-number", ["run", "--scheduler", "8786", "--out", "new"], 2,
     "--scheduler '8786': not a scheduler address", "new"),
    ("scheduler-unreachable", ["run", "--scheduler", "tcp://127.0.0.1:9", "--out", "new"], 2,
     "cannot reach the scheduler", "new"),
    ("cache-is-file", ["run", "--cache", "afile", "--out", "new"], 2, "afile is a file, not a directory", "new"),
    ("cache-under-file", ["run", "--cache", "afile/sub", "--out", "new"], 2, "is a file, not a directory", "new"),
    ("cache-and-no-cache", ["run", "--cache", "c", "--no-cache", "--out", "new"], 2,
     "--cache c and --no-cache exclude each other", "new"),
    ("config-executor-bad", ["run", "--config", "badexec.toml", "--out", "new"], 2, "executor = 0: give", "new"),
    ("cache-info-file", ["cache", "info", "--cache", "afile"], 2, "is a file, not a cache directory", "afile"),
    ("cache-unknown-action", ["cache", "purge"], 2, "No such command 'purge'", None),
]
CASES += [   # issue 9: specs beyond reach-avoid
    ("ltl-unknown-region", ["run", f"{M}:ltl_unknown_region", "--out", "new"], 2,
     "names region(s) ['q'] that are not in regions ['p']", "new"),
    ("ltl-unsatisfiable", ["run", f"{M}:ltl_unsat", "--out", "new"], 2, "'F (p & !p)' is unsatisfiable", "new"),
    ("ltl-outside-fragment", ["run", f"{M}:ltl_outside_fragment", "--out", "new"], 2,
     "uses G, which is outside the syntactically co-safe LTL fragment", "new"),
    ("region-outside-x", ["run", f"{M}:region_outside_x", "--out", "new"], 2,
     "target 1 Box([5,6] × [5,6]) has no interior point inside X'", "new"),
    ("dba-not-hoa", ["run", f"{M}:dba_not_hoa", "--out", "new"], 2, "broken.hoa: line 11: missing ']'", "new"),
    ("dba-nondeterministic", ["run", f"{M}:dba_nondeterministic", "--out", "new"], 2,
     "the automaton is not deterministic", "new"),
    ("dba-unknown-atom", ["run", f"{M}:dba_unknown_atom", "--out", "new"], 2,
     "atomic proposition(s) ['q'] name no region — the known regions are ['p', 'r']", "new"),
]


@pytest.mark.parametrize("argv,code,needle,guarded", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input(workdir, argv, code, needle, guarded):
    before = _snapshot(workdir, skip=set())
    rc, _out, err = _main(argv)
    lines = err.strip().splitlines()
    assert rc == code, err
    assert len(lines) == 1, err
    assert needle in lines[0], lines[0]
    assert lines[0].startswith("error: ") and "Traceback" not in err
    assert _snapshot(workdir, skip=set()) == before        # nothing created, changed or removed anywhere
    if guarded == "new":
        assert not (workdir / "new").exists()


def test_internal_error_is_one_line_with_a_log(workdir, monkeypatch, tmp_path):
    import abstraction.pipeline as pipeline

    def boom(*a, **k):
        raise RuntimeError("simulated bug in a stage")

    monkeypatch.setattr(pipeline, "run", boom)
    before = _snapshot(workdir, skip=set())
    rc, _out, err = _main(["run", "--out", "new"])
    lines = err.strip().splitlines()
    assert rc == 1 and len(lines) == 1 and "Traceback" not in err
    assert lines[0].startswith("internal error: RuntimeError: simulated bug in a stage (details in ")
    log = Path(lines[0].rsplit("(details in ", 1)[1].rstrip(")"))
    assert log.parent == tmp_path / "logs" and "Traceback" in log.read_text() and "boom" in log.read_text()
    assert _snapshot(workdir, skip=set()) == before


def test_force_replaces_a_previous_output_only(workdir, real_output):
    """--force on a previous output swaps in the new one; modes follow the umask; nothing else moves."""
    before = _snapshot(workdir, skip={"prev"})
    rc, _out, err = _main(["design", "--pairs", "1", "--out", "prev", "--force"])
    assert rc == 0, err
    assert _snapshot(workdir, skip={"prev"}) == before
    assert json.loads((workdir / "prev" / "report.json").read_text())["meta"]["command"] == "design"
    assert not (workdir / "prev" / "controllers").exists()      # the old run's files are gone, not merged
    umask = os.umask(0)
    os.umask(umask)
    assert (workdir / "prev").stat().st_mode & 0o777 == 0o777 & ~umask
    assert not [p for p in workdir.iterdir() if p.name.startswith(".prev.")]


def test_new_output_in_missing_parents_and_empty_dir(workdir):
    rc, _out, err = _main(["design", "--pairs", "1", "--out", "a/b/c"])
    assert rc == 0, err
    assert (workdir / "a" / "b" / "c" / ".dbsynth").is_file()
    umask = os.umask(0)
    os.umask(umask)
    for d in ("a", "a/b", "a/b/c"):
        assert (workdir / d).stat().st_mode & 0o777 == 0o777 & ~umask, d
    rc, _out, err = _main(["design", "--pairs", "1", "--out", "emptydir"])
    assert rc == 0, err and (workdir / "emptydir" / "report.md").is_file()


def test_verify_intact_output_is_fast(real_output):
    t0 = time.perf_counter()
    rc, out, err = _main(["verify", str(real_output)])
    dt = time.perf_counter() - t0
    assert rc == 0, err
    assert "integrity: 7 files and 12 arrays of 2 controllers match their sha256" in out
    assert dt < 1.0


def _staging_run(tmp_path: Path):
    """The real console script running `dbsynth run --pairs 1 --out o` in ``tmp_path``, once it has begun
    staging its output: (process, staging directory)."""
    exe = Path(sys.executable).with_name("dbsynth")
    env = {**os.environ, "DBSYNTH_LOG_DIR": str(tmp_path / "logs"), "DBSYNTH_CACHE_DIR": str(tmp_path.parent / "cache")}
    proc = subprocess.Popen([str(exe), "run", "--pairs", "1", "--out", "o"], cwd=tmp_path, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while not list(tmp_path.glob(".o.tmp-*")) and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.02)
    stage = list(tmp_path.glob(".o.tmp-*"))
    assert stage, "the run never started staging"
    return proc, stage[0]


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGHUP])
def test_signal_mid_run_leaves_nothing(tmp_path, sig):
    """The real console script, interrupted while it works: one line, 128+signal, no staging left."""
    proc, _stage = _staging_run(tmp_path)
    time.sleep(0.3)
    proc.send_signal(sig)
    _out, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + sig, err
    import re

    # stderr is not a terminal: timestamped progress lines, then exactly one error line
    lines = [ln for ln in err.strip().splitlines() if not re.match(r"^\[\d\d:\d\d:\d\d\] ", ln)]
    assert len(lines) == 1 and "interrupted" in lines[0] and "Traceback" not in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == []   # no DIR, no .o.tmp-*, no log


def test_killed_child_is_one_line_and_leaves_no_staging_or_spool(tmp_path):
    """SIGKILL of the working process (the OOM killer, kill -9), not of the supervisor: the supervisor
    says so in one line, exits 137 and removes the staging directory and tmpfs spools the child left."""
    proc, stage = _staging_run(tmp_path)
    child = int(stage.name.split("-")[1])           # the staging directory carries the worker's pid
    assert child != proc.pid
    spool = Path(f"/dev/shm/dbsynth-spool-{child}-test")   # as if a Dask map had been under way
    if Path("/dev/shm").is_dir():
        spool.mkdir()
        (spool / "token").write_text("t")
    os.kill(child, signal.SIGKILL)
    _out, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + signal.SIGKILL, err
    import re

    lines = [ln for ln in err.strip().splitlines() if not re.match(r"^\[\d\d:\d\d:\d\d\] ", ln)]
    assert len(lines) == 1 and "killed by SIGKILL" in lines[0] and "out of memory" in lines[0], err
    assert sorted(p.name for p in tmp_path.iterdir()) == [] and not spool.exists()


def test_killed_supervisor_is_said_by_the_child(tmp_path):
    """kill -9 of the `dbsynth` process itself (the supervisor): the kernel sends its child SIGTERM
    (PR_SET_PDEATHSIG); the child's one line says that the supervisor ended — the user sent no SIGTERM —
    and it removes its staging directory."""
    proc, stage = _staging_run(tmp_path)
    child = int(stage.name.split("-")[1])
    proc.kill()
    _out, err = proc.communicate(timeout=60)   # the child holds the pipes until it has cleaned up
    deadline = time.monotonic() + 30
    while Path(f"/proc/{child}").exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    import re

    lines = [ln for ln in err.strip().splitlines() if not re.match(r"^\[\d\d:\d\d:\d\d\] ", ln)]
    assert len(lines) == 1 and "interrupted by SIGTERM (the dbsynth supervisor process ended" in lines[0], err
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_bad_blas_threads_variable_is_one_line(tmp_path, monkeypatch):
    monkeypatch.setenv("DBSYNTH_BLAS_THREADS", "two")
    rc, _out, err = _main(["run", "--pairs", "1", "--out", str(tmp_path / "o"), "--no-cache"])
    assert rc == 2 and err.strip().splitlines()[-1].startswith("error: DBSYNTH_BLAS_THREADS='two': expected an "
                                                               "integer"), err
    assert "Traceback" not in err and not (tmp_path / "o").exists()


def test_interrupt_inside_an_extension_import_is_an_interrupt(capsys):
    """Ctrl-C while a compiled module initialises surfaces as ImportError("initialization failed")
    with the KeyboardInterrupt as its cause (pybind11): exit 130 and the interrupt's line, not an
    'internal error' (seen when SIGINT hit scipy's HiGHS bindings during cvxpy's first import)."""
    import typer

    from abstraction.cli import _guard
    from abstraction.outdir import Interrupted

    def boom(cause):
        def f():
            try:
                raise cause
            except BaseException as exc:
                raise ImportError("initialization failed") from exc
        return f

    with pytest.raises(typer.Exit) as e:
        _guard(boom(KeyboardInterrupt()))()
    assert e.value.exit_code == 130 and "interrupted (SIGINT)" in capsys.readouterr().err
    with pytest.raises(typer.Exit) as e:
        _guard(boom(Interrupted(signal.SIGTERM)))()
    assert e.value.exit_code == 128 + signal.SIGTERM and "interrupted by SIGTERM" in capsys.readouterr().err
    with pytest.raises(typer.Exit) as e:
        _guard(boom(ValueError("x")))()
    assert e.value.exit_code == 1 and "internal error: ImportError" in capsys.readouterr().err


def test_resource_tracker_warning_of_a_killed_child_is_silenced(monkeypatch):
    """A child killed outright leaves multiprocessing's resource tracker to warn about "leaked semaphore
    objects" on the user's terminal (after the supervisor's own line).  The child's environment
    filters that one message (the user's own PYTHONWARNINGS kept): the same script warns without it."""
    from abstraction._launch import _TRACKER_FILTER, _child_env

    script = ("import multiprocessing as mp, os, signal; ctx = mp.get_context('spawn'); s = ctx.Semaphore(); "
              "os.kill(os.getpid(), signal.SIGKILL)")
    monkeypatch.setenv("PYTHONWARNINGS", "default::DeprecationWarning")
    env = _child_env()
    assert env["PYTHONWARNINGS"] == f"default::DeprecationWarning,{_TRACKER_FILTER}"
    runs = {}
    for label, e in (("plain", {k: v for k, v in os.environ.items() if k != "PYTHONWARNINGS"}), ("child", env)):
        p = subprocess.run([sys.executable, "-c", script], env=e, capture_output=True, text=True, timeout=60)
        assert p.returncode == -signal.SIGKILL
        runs[label] = p.stderr   # the tracker holds the same stderr pipe: run() reads until it exits
    assert "leaked semaphore" in runs["plain"] and "leaked semaphore" not in runs["child"], runs


def test_an_interrupt_after_the_output_is_in_place_says_so(tmp_path, capsys, monkeypatch):
    """A Ctrl-C that lands after the output was swapped in (while the summary prints, at exit) must not
    say "nothing was written": the line names the complete output; one inside the staging still says
    nothing was written, and leaves nothing (a user's trial: 4 of 4 SIGINTs 0–0.2 s after the swap)."""
    import typer

    from abstraction import outdir
    from abstraction.cli import _guard

    monkeypatch.setattr(outdir, "COMMITTED", [])

    def run(out, *, late: bool):
        def f():
            with outdir.staged_output(out, manifest={"command": "run", "model": "test"}) as stage:
                (stage / "report.md").write_text("done\n")
                if not late:
                    raise KeyboardInterrupt
            raise KeyboardInterrupt
        return f

    with pytest.raises(typer.Exit) as e:
        _guard(run(tmp_path / "early", late=False))()
    err = capsys.readouterr().err
    assert e.value.exit_code == 130 and "nothing was written" in err and not (tmp_path / "early").exists()
    with pytest.raises(typer.Exit) as e:
        _guard(run(tmp_path / "late", late=True))()
    err = capsys.readouterr().err
    assert e.value.exit_code == 130 and "nothing was written" not in err, err
    assert f"the output was already complete in {tmp_path / 'late'}" in err and err.count("\n") == 1
    assert (tmp_path / "late" / "report.md").read_text() == "done\n"


def test_leave_waits_for_threads_runs_atexit_and_flushes(tmp_path):
    """The supervised child's fast exit (``cli._leave``) skips only the interpreter's teardown: a
    non-daemon thread still writing is waited for, an idle thread pool is stopped, the atexit handlers
    run, and what Python and C had buffered on stdout reaches the pipe; the exit code is kept."""
    script = f"""
import atexit, ctypes, sys, threading, time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from abstraction.cli import _leave
d = Path({str(tmp_path)!r})
atexit.register(lambda: (d / "atexit").write_text("ran"))
threading.Thread(target=lambda: (time.sleep(0.3), (d / "thread").write_text("done"))).start()
pool = ThreadPoolExecutor(2)
list(pool.map(abs, [1, 2]))          # its idle workers are non-daemon threads too
sys.stdout.write("python, unflushed")
ctypes.CDLL(None).printf(b" and C, unflushed")
_leave(3)
"""
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert p.returncode == 3, p.stderr
    assert p.stdout == "python, unflushed and C, unflushed", p.stdout
    assert (tmp_path / "thread").read_text() == "done" and (tmp_path / "atexit").read_text() == "ran"
    assert time.perf_counter() - t0 < 30


def test_a_whole_supervised_run_says_everything_before_it_exits(tmp_path):
    """The real console script to the end (the child leaves through ``_leave``): exit 0, the summary's
    last line on stdout, the JSON log complete and closed, the output verified."""
    exe = Path(sys.executable).with_name("dbsynth")
    env = {**os.environ, "DBSYNTH_LOG_DIR": str(tmp_path / "logs"), "DBSYNTH_CACHE_DIR": str(tmp_path / "cache")}
    p = subprocess.run([str(exe), "run", "--pairs", "1", "--out", "o", "--log-json", "log.jsonl"], cwd=tmp_path,
                       env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert p.stdout.rstrip().splitlines()[-1].startswith("report: "), p.stdout
    records = [json.loads(line) for line in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert records and (tmp_path / "log.jsonl").read_text().endswith("\n")
    v = subprocess.run([str(exe), "verify", "o"], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert v.returncode == 0, v.stdout + v.stderr


def _child(script: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)


def test_a_pending_second_signal_is_no_traceback():
    """A terminal's Ctrl-C reaches the supervised child twice (SIGINT, and the supervisor's SIGUSR1).
    Both pending at once: one KeyboardInterrupt, and the second copy does nothing — with handlers that
    switched to SIG_IGN, Python raised "OSError: Signal 10 ignored due to race condition" later."""
    p = _child("""
import os, signal
from abstraction import cli
cli._interrupt_once()
both = {signal.SIGINT, signal.SIGUSR1}
signal.pthread_sigmask(signal.SIG_BLOCK, both)
os.kill(os.getpid(), signal.SIGUSR1)
os.kill(os.getpid(), signal.SIGINT)
try:
    signal.pthread_sigmask(signal.SIG_UNBLOCK, both)
    for _ in range(10000):
        pass
    print("no interrupt")
except KeyboardInterrupt:
    print("interrupted once")
for _ in range(10000):
    pass
os.kill(os.getpid(), signal.SIGTERM)        # later signals: nothing either
for _ in range(10000):
    pass
print("went on")
""")
    assert p.returncode == 0 and p.stdout.split() == ["interrupted", "once", "went", "on"], p.stdout + p.stderr
    assert "Traceback" not in p.stderr and "race condition" not in p.stderr, p.stderr


def test_an_interrupt_dropped_by_a_finalizer_is_raised_at_the_next_progress():
    """The handler's KeyboardInterrupt lands in a weakref finalizer, which prints and drops it; the
    next progress report raises it again (the run used to go on to exit 0, deaf to further Ctrl-C)."""
    p = _child("""
import os, signal, weakref
from abstraction import cli
cli._interrupt_once()
class Box:
    pass
def finalizer():
    os.kill(os.getpid(), signal.SIGUSR1)
    for _ in range(10000):
        pass
b = Box()
weakref.finalize(b, finalizer)
del b
print("dropped")
progress = cli._Progress()
try:
    progress("synthesis", 0, 2)
    print("not raised")
except KeyboardInterrupt:
    print("raised")
progress("synthesis", 1, 2)                 # once: not again
print("once")
""")
    assert p.returncode == 0 and p.stdout.split() == ["dropped", "raised", "once"], p.stdout + p.stderr
    assert "KeyboardInterrupt" in p.stderr      # what the finalizer dropped (Python prints it)


@pytest.mark.parametrize("both", [False, True], ids=["stdout", "stdout+stderr"])
def test_a_reader_that_closes_early_loses_nothing(tmp_path, both):
    """`dbsynth run … | head -2` and `… 2>&1 | head -2`: the reader goes away after two lines; the run
    still completes its output (progress that cannot be shown is dropped), exits 0, files no bug log."""
    exe = Path(sys.executable).with_name("dbsynth")
    env = {**os.environ, "DBSYNTH_LOG_DIR": str(tmp_path / "logs"), "DBSYNTH_CACHE_DIR": str(tmp_path / "cache")}
    proc = subprocess.Popen([str(exe), "run", "--pairs", "1", "--out", "o"], cwd=tmp_path, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT if both else subprocess.PIPE)
    first = [proc.stdout.readline() for _ in range(2)]
    proc.stdout.close()                          # what `head -2` does
    err = proc.stderr.read().decode() if not both else ""
    rc = proc.wait(timeout=300)
    assert all(first) and rc == 0, (first, err)
    assert "internal error" not in err and "Traceback" not in err, err
    assert not (tmp_path / "logs").exists() or not list((tmp_path / "logs").iterdir())
    v = subprocess.run([str(exe), "verify", "o"], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert v.returncode == 0, v.stdout + v.stderr
