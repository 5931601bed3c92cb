"""abstraction.cache: hits, exactly one miss per changed subsystem, corrupt entries, concurrent writers, keys."""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
from _hetero import designed, keys

from abstraction.cache import CacheError, CacheWarning, ResultCache, default_cache_dir, entry_key
from abstraction.closedloop import synthesize_network


def _same(a, b) -> None:
    assert keys(a) == keys(b)
    for x, y in zip(a.distinct, b.distinct):
        for arr in ("winning", "steps", "choice", "admissible", "invariant", "safe_choice"):
            assert np.array_equal(getattr(x.controller, arr), getattr(y.controller, arr)), (x.name, arr)
        for arr in ("lo", "hi", "valid", "relative"):
            assert np.array_equal(getattr(x.abstraction, arr), getattr(y.abstraction, arr)), (x.name, arr)
        assert x.abstraction.params == y.abstraction.params and x.abstraction.states.shape == y.abstraction.states.shape
        assert np.array_equal(x.allowed, y.allowed) and np.array_equal(x.abstract_spec.safe, y.abstract_spec.safe)
        assert np.array_equal(x.abstract_spec.target, y.abstract_spec.target) and x.epsilon == y.epsilon
        assert x.spec is y.spec


@pytest.fixture(scope="module")
def filled(tmp_path_factory):
    """A cache filled by one run (timed), the run's controllers and the second, all-hit run (timed)."""
    net, design = designed(3)
    store = ResultCache(tmp_path_factory.mktemp("cache") / "c")
    t0 = time.perf_counter()
    first = synthesize_network(net, design, cache=store)
    t1 = time.perf_counter()
    # the best of three all-hit runs: one is 0.03–0.05 s, and a scheduling hiccup of another process
    # on this 2-core machine once made a single one miss the bound (a clean clone's test run beside
    # other work); the first run is one run, as a user's is
    best = np.inf
    for _ in range(3):
        ta = time.perf_counter()
        again = synthesize_network(net, design, cache=store)
        best = min(best, time.perf_counter() - ta)
    return net, design, store, first, again, t1 - t0, best


def test_second_run_hits_everything_in_a_fraction_of_the_time(filled):
    net, design, store, first, again, t_first, t_again = filled
    assert first.stats["cache"]["misses"] == 3 and first.stats["cache"]["hits"] == 0
    assert again.stats["cache"] == {"dir": str(store.root), "hits": 3, "misses": 0} and again.stats["tasks"] == 0
    assert [loc.stats["cache"] for loc in again.distinct] == ["hit"] * 3
    # a hit reads and sha256-checks every stored array (≈ 34 per subsystem): with the compiled kernels
    # this small problem's first run is 0.2–0.3 s, and the checked load 0.03–0.05 s of it (was < 10 %
    # when the posts were numpy) — the bound says that a hit is much cheaper than the work, not 10×
    assert t_again < 0.25 * t_first, (t_again, t_first)
    _same(first, again)                                # the first run computed everything (all misses)
    assert store.info()["entries"] == 3


def test_one_changed_subsystem_is_exactly_one_miss(filled):
    net, design, store, *_ = filled
    net2, design2 = designed(3, ((1, 0.05),))            # r1's target moves; nothing else changes
    for f in ("epsilon", "eta", "omega"):
        assert np.array_equal(getattr(design, f), getattr(design2, f))
    assert design.tau == design2.tau
    got = synthesize_network(net2, design2, cache=store)
    assert got.stats["cache"]["hits"] == 2 and got.stats["cache"]["misses"] == 1
    assert [loc.stats["cache"] for loc in got.distinct] == ["hit", "miss", "hit"]
    old = keys(filled[3])
    assert keys(got)[1] != old[1] and keys(got)[0] == old[0] and keys(got)[2] == old[2]
    assert got.distinct[1].spec is net2.specs["r1"] and got.distinct[1].stats["cache"] == "miss"


def _entry_files(entry: Path) -> tuple[dict, dict]:
    """The entry's metadata and ``{array name: file}``."""
    meta = json.loads((entry / "entry.json").read_text())
    return meta, {k: entry / r[0] for k, r in meta["arrays"].items()}


def _flip(p: Path) -> None:
    b = bytearray(p.read_bytes())
    b[len(b) // 2] ^= 0xFF
    p.write_bytes(bytes(b))


def _corrupt(entry: Path, how: str) -> None:
    meta, files = _entry_files(entry)
    largest = max(files.values(), key=lambda p: p.stat().st_size)
    if how == "flip-array":
        _flip(largest)
    elif how == "flip-controller":
        _flip(files["controller.choice"])
    elif how == "flip-header":                   # the .npy header (shape/dtype) is under the digest too
        b = bytearray(largest.read_bytes())
        i = b.index(b"'shape': (") + len("'shape': (")
        b[i] = ord("9") if b[i] != ord("9") else ord("8")
        largest.write_bytes(bytes(b))
    elif how == "truncated":
        largest.write_bytes(largest.read_bytes()[: largest.stat().st_size // 3])
    elif how == "missing-array":
        files["controller.choice"].unlink()
    elif how == "added-file":
        np.save(entry / "extra.npy", np.zeros(3))
    elif how == "edited-array-resaved":          # an array edited and written back as a valid .npy file
        k = next(k for k in files if k.endswith("allowed"))
        np.save(files[k], ~np.load(files[k]))
    elif how == "meta-edited":                    # metadata changed without its digest
        meta["local"]["epsilon"] = meta["local"]["epsilon"] * 0.5
        (entry / "entry.json").write_text(json.dumps(meta))
    elif how == "meta-truncated":
        p = entry / "entry.json"
        p.write_text(p.read_text()[:100])
    elif how == "other-entry":                    # a complete, valid entry filed under the wrong key
        other = next(e for e in entry.parent.parent.glob("*/*") if e != entry)
        shutil.rmtree(entry)
        shutil.copytree(other, entry)
    else:
        raise AssertionError(how)


KINDS = ["flip-array", "flip-controller", "flip-header", "truncated", "missing-array", "added-file",
         "edited-array-resaved", "meta-edited", "meta-truncated", "other-entry"]


@pytest.mark.parametrize("how", KINDS)
def test_corrupt_entry_is_detected_and_discarded(filled, tmp_path, how):
    net, design, store, *_ = filled
    copy = ResultCache(tmp_path / "c")
    shutil.copytree(store.root, copy.root)
    i = design.distinct_rows()[0]
    key = entry_key(net, design, i)
    before = copy.info()["entries"]
    _corrupt(copy.path(key), how)
    with pytest.warns(CacheWarning, match="is corrupt .*discarded and recomputed"):
        assert copy.load(key, net, design, i) is None
    assert not copy.path(key).exists() and copy.info()["entries"] == before - 1
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for j in design.distinct_rows()[1:]:        # the others are intact
            assert copy.load(entry_key(net, design, j), net, design, j) is not None


def test_corrupt_entry_is_recomputed(filled, tmp_path):
    net, design, store, first, *_ = filled
    copy = ResultCache(tmp_path / "c")
    shutil.copytree(store.root, copy.root)
    _corrupt(copy.path(entry_key(net, design, design.distinct_rows()[2])), "flip-array")
    with pytest.warns(CacheWarning):
        got = synthesize_network(net, design, cache=copy)
    assert got.stats["cache"]["hits"] == 2 and got.stats["cache"]["misses"] == 1
    _same(first, got)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert synthesize_network(net, design, cache=copy).stats["cache"]["hits"] == 3   # rewritten, valid


WRITER = r"""
import os, pathlib, sys, time, warnings
warnings.simplefilter("error")
from abstraction.cache import ResultCache
from abstraction.closedloop import synthesize_network
from abstraction.executor import loads_shared
net, design = loads_shared(pathlib.Path(sys.argv[1]).read_bytes())
store = ResultCache(sys.argv[2])
bar = pathlib.Path(sys.argv[3])
(bar / str(os.getpid())).touch()
while len(list(bar.iterdir())) < 2:     # one common start
    time.sleep(0.002)
ctrls = synthesize_network(net, design, cache=store)
loc = ctrls.distinct[0]
for k in range(40):                     # both processes publish the same keys at the same moments
    store.save(f"ace{k:02x}" + "0" * 35, loc)   # named like real keys (40 hex digits)
print(ctrls.stats["cache"]["hits"], ctrls.stats["cache"]["misses"], *(l.controller.key for l in ctrls.distinct))
"""


def test_concurrent_writers_leave_a_valid_cache(tmp_path):
    from abstraction.executor import dumps_shared

    net, design = designed(2)
    blob = tmp_path / "shared.pkl"
    blob.write_bytes(dumps_shared((net, design)))
    root = tmp_path / "shared"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    barrier = tmp_path / "barrier"
    barrier.mkdir()
    procs = [subprocess.Popen([sys.executable, "-c", WRITER, str(blob), str(root), str(barrier)], env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    outs = [p.communicate(timeout=240) for p in procs]
    for p, (_out, err) in zip(procs, outs):
        assert p.returncode == 0, err
    lines = [o.split() for o, _ in outs]
    assert lines[0][2:] == lines[1][2:]                       # same controllers
    assert sum(int(x[1]) for x in lines) >= 2                 # each key computed at least once
    store = ResultCache(root)
    assert store.info()["entries"] == 2 + 40
    assert not [p for p in root.glob("*/.*")]                 # no temporary or trash directory left
    with warnings.catch_warnings():
        warnings.simplefilter("error")                        # every entry verifies
        got = synthesize_network(net, design, cache=store)
        assert got.stats["cache"]["hits"] == 2
        for k in range(40):
            assert store.load(f"ace{k:02x}" + "0" * 35, net, design, design.distinct_rows()[0]) is not None
    assert [loc.controller.key for loc in got.distinct] == lines[0][2:]


def test_key_covers_what_the_result_depends_on():
    """Row 0 (r0, coupled to r2's x[1]): its key changes with its own τ, ε, η, ω, spec and with r2's η
    (the grid coupling's ŵ hull), and not with r1's parameters."""
    net, design = designed(3)
    base = entry_key(net, design, 0)
    assert entry_key(net, design, 0) == base and entry_key(net, design, 1) != base

    def bumped(field, j, f=1.01):
        arr = getattr(design, field).copy()
        arr[j] *= f
        return dataclasses.replace(design, **{field: arr})

    for field in ("epsilon", "eta", "omega"):
        assert entry_key(net, bumped(field, 0), 0) != base, field
        assert entry_key(net, bumped(field, 1), 0) == base, field       # r1 does not feed r0
    assert entry_key(net, bumped("eta", 2), 0) != base                  # r2's grid feeds r0's ŵ hull
    assert entry_key(net, dataclasses.replace(design, tau=design.tau * 0.99), 0) != base
    net2, design2 = designed(3, ((0, 0.05),))
    assert entry_key(net2, design2, 0) != base and entry_key(net2, design2, 1) == entry_key(net, design, 1)


def test_default_dir_and_cli_info_clear(filled, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("DBSYNTH_CACHE_DIR", str(tmp_path / "env"))
    assert default_cache_dir() == tmp_path / "env" and ResultCache().root == tmp_path / "env"
    monkeypatch.delenv("DBSYNTH_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert default_cache_dir() == tmp_path / "xdg" / "dbsynth" / "results"
    store = filled[2]
    copy = tmp_path / "c"
    shutil.copytree(store.root, copy)
    (copy / "ab").mkdir(exist_ok=True)
    (copy / "ab" / ".tmp-interrupted-writer").mkdir()
    from abstraction import cli

    def main(*argv):
        monkeypatch.setattr(sys, "argv", ["dbsynth", *argv])
        with pytest.raises(SystemExit) as e:
            cli.main()
        return e.value.code, capsys.readouterr()

    n = ResultCache(copy).info()["entries"]
    assert n >= 3
    rc, out = main("cache", "info", "--cache", str(copy))
    assert rc == 0 and f"cache {copy}: {n} entries" in out.out
    rc, out = main("cache", "clear", "--cache", str(copy))
    assert rc == 0 and f"removed {n} entries" in out.out
    assert ResultCache(copy).info()["entries"] == 0 and not list(copy.glob("*/*"))
    rc, out = main("cache", "info", "--cache", str(copy / "ab" / "nothing"))
    assert rc == 0 and "0 entries" in out.out


def test_a_file_blocking_an_entry_is_removed_and_the_entry_rewritten(filled, tmp_path):
    """A plain file where an entry's directory belongs: warned and removed on load (it blocked every later
    write of that key: "could not write the entry" on each run), then written again."""
    net, design, store, first, *_ = filled
    copy = ResultCache(tmp_path / "c")
    shutil.copytree(store.root, copy.root)
    i = design.distinct_rows()[0]
    key = entry_key(net, design, i)
    shutil.rmtree(copy.path(key))
    copy.path(key).write_text("not an entry")
    with pytest.warns(CacheWarning, match="not a directory; removed and recomputed"):
        got = synthesize_network(net, design, cache=copy)
    assert got.stats["cache"]["misses"] == 1 and copy.path(key).is_dir()
    _same(first, got)


def test_info_and_clear_touch_only_entries_and_report_what_stays(filled, tmp_path, monkeypatch):
    net, design, store, *_ = filled
    copy = ResultCache(tmp_path / "c")
    shutil.copytree(store.root, copy.root)
    n = copy.info()["entries"]
    mine = copy.root / "zz" / "notakey"                  # not named like an entry: not dbsynth's
    mine.mkdir(parents=True)
    (mine / "entry.json").write_text("{}")
    (copy.root / "notes.txt").write_text("mine")
    assert copy.info()["entries"] == n
    # an entry that cannot be removed (chattr +i, another user's files): named, not counted as removed
    stuck = copy.entries()[0]
    real = ResultCache._discard
    monkeypatch.setattr(ResultCache, "_discard", lambda self, d: None if d == stuck else real(self, d))
    want = rf"removed {n - 1} of {n} entries, 1 could not be removed \({re.escape(str(stuck))}"
    with pytest.raises(CacheError, match=want):
        copy.clear()
    assert stuck.is_dir() and copy.info()["entries"] == 1
    monkeypatch.setattr(ResultCache, "_discard", real)
    assert copy.clear() == 1 and copy.info()["entries"] == 0
    assert (mine / "entry.json").is_file() and (copy.root / "notes.txt").read_text() == "mine"


def test_a_cached_static_check_is_not_run_again(tmp_path, monkeypatch):
    """With ``check_at`` the task's static check is kept in the entry: a hit carries the same verdict and
    figures, and ``static_check`` uses it instead of checking again (here: checking again would fail)."""
    from abstraction import verification

    net, design = designed(3)
    store = ResultCache(tmp_path / "c")
    first = synthesize_network(net, design, cache=store, check_at=0.0)
    assert all(loc.check is not None and loc.check.ok for loc in first.distinct)
    again = synthesize_network(net, design, cache=store, check_at=0.0)
    assert again.stats["cache"]["hits"] == 3
    for a, b in zip(first.distinct, again.distinct):
        assert b.check is not None and b.check.to_dict() == a.check.to_dict()
        assert (a.check.clearance is None) == (b.check.clearance is None)
        if a.check.clearance is not None:
            assert np.array_equal(a.check.clearance, b.check.clearance)

    def no_second_check(*args, **kwargs):
        raise AssertionError("the static check ran again on a cache hit")

    monkeypatch.setattr(verification, "_check_local", no_second_check)
    st = verification.static_check(again)
    assert st.ok and st.pairs_checked == sum(loc.check.pairs_checked for loc in first.distinct)


def test_a_check_does_not_vouch_for_replaced_parts(tmp_path):
    """A solution whose abstraction or controller is replaced (``dataclasses.replace``) keeps the
    ``check`` field but not its validity: ``static_check`` checks it again, and the cache does not
    store the stale check."""
    net, design = designed(3)
    ctrls = synthesize_network(net, design, check_at=0.0)
    loc = ctrls.distinct[0]
    assert loc.valid_check is loc.check and loc.check is not None
    for part in ("abstraction", "controller"):
        other = dataclasses.replace(loc, **{part: dataclasses.replace(getattr(loc, part))})
        assert other.check is loc.check and other.valid_check is None
    respec = dataclasses.replace(loc, spec=loc.spec)       # not a checked part: still invalid (no mark)
    assert respec.valid_check is None and respec.with_check(loc.check).valid_check is loc.check
    store = ResultCache(tmp_path / "c")
    stale = dataclasses.replace(loc, controller=dataclasses.replace(loc.controller))
    assert store.save("0" * 64, stale) and "check" not in json.loads(
        (store.path("0" * 64) / "entry.json").read_text())["local"]
