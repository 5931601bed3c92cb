"""abstraction.executor: serial vs Dask (LocalCluster, an external `dask scheduler` + `dask worker`),
a killed worker, user errors raised on a worker, memory resources, the shared (network, design) pickle."""

from __future__ import annotations

import os
import pickle
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from _hetero import designed, keys

from abstraction.closedloop import EmptyDomain, synthesize_network
from abstraction.executor import (
    ExecutorError,
    Job,
    _Failure,
    auto_workers,
    check_executor,
    dumps_shared,
    loads_shared,
    resolve_executor,
)
from abstraction.grid import SizeError

distributed = pytest.importorskip("distributed")


@pytest.fixture(scope="module")
def serial():
    net, design = designed(3)
    return net, design, synthesize_network(net, design)


@pytest.fixture(scope="module")
def local_client():
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                       scheduler_kwargs={"dashboard": False}, resources={"MEMORY": 4 << 30})
    client = distributed.Client(cluster, set_as_default=False)
    yield client
    client.close()
    cluster.close()


def _same(a, b) -> None:
    """Same controllers: keys, domains, steps and choices, and the same abstraction arrays."""
    assert keys(a) == keys(b)
    for x, y in zip(a.distinct, b.distinct):
        for arr in ("winning", "steps", "choice", "admissible", "invariant", "safe_choice"):
            assert np.array_equal(getattr(x.controller, arr), getattr(y.controller, arr)), (x.name, arr)
        assert np.array_equal(x.abstraction.lo, y.abstraction.lo) and np.array_equal(x.allowed, y.allowed)
        assert x.spec is y.spec  # the network's own spec object, not a worker's copy
    assert [loc.name for loc in a.locals] == [loc.name for loc in b.locals]


def test_shared_pickle_rebuilds_the_models(rng):
    net, design = designed(3)
    net2, design2 = loads_shared(dumps_shared((net, design)))
    assert net2.content_key() == net.content_key() and design2.certification.network is net2
    X, U, W = rng.uniform(-2, 2, (50, 2)), rng.uniform(-3, 3, (50, 1)), rng.uniform(-2, 2, (50, 1))
    for s, s2 in zip(net.systems, net2.systems):
        assert np.array_equal(s.fn_batch(X, U, W), s2.fn_batch(X, U, W))
        assert s.structural_key() == s2.structural_key()


def test_user_error_survives_the_trip_as_its_own_type():
    f = pickle.loads(pickle.dumps(_Failure(EmptyDomain("r1", "r1: the winning domain is empty"))))
    exc = f.exception()
    assert type(exc) is EmptyDomain and exc.name == "r1" and str(exc) == "r1: the winning domain is empty"


@pytest.mark.parametrize("bad", [0, -2, True, 2.5, "nonsense", object(), "tcp://127.0.0.1:99999",
                                 "tcp://127.0.0.1:0"])
def test_bad_executor_choice(bad):
    with pytest.raises(ExecutorError, match="executor = "):
        check_executor(bad)


def test_auto_workers_against_the_cost_model():
    """1 unless the predicted saving (serial − max(serial/w, largest)) beats the start-up overhead."""
    from abstraction import executor as ex

    small = [Job(str(k), (), 0, 2_000_000) for k in range(3)]      # 6 s of work: not worth 10 s of start-up
    big = [Job(str(k), (), 0, 4_000_000) for k in range(16)]       # 64 s of work: worth it
    skewed = [Job("a", (), 0, 40_000_000)] + [Job("b", (), 0, 1_000_000)]  # the big one dominates
    assert auto_workers(small, cores=2) == 1
    assert auto_workers(big, cores=2) == 2 and auto_workers(big, cores=8) == 8
    assert auto_workers(skewed, cores=2) == 1
    assert auto_workers(big[:1], cores=8) == 1
    for jobs in (small, big, skewed):
        w = min(8, len(jobs))
        t = [j.pairs / ex.AUTO_PAIRS_PER_S for j in jobs]
        gain = sum(t) - max(sum(t) / w, max(t))
        assert (auto_workers(jobs, cores=8) > 1) == (gain > ex.AUTO_OVERHEAD_S)


def test_local_cluster_gives_the_serial_controllers(serial, local_client):
    net, design, ref = serial
    seen = []
    got = synthesize_network(net, design, executor=local_client, progress=lambda s, k, n: seen.append((s, k, n)))
    _same(ref, got)
    assert got.stats["tasks"] == 3 and got.stats["memory_resource"] == "MEMORY"
    # the workers share this machine: every (≥ 1 MiB) result came back through the tmpfs spool, which
    # is gone after the map
    assert got.stats["spilled"] == 3
    assert not [d for d in os.listdir("/dev/shm") if d.startswith(f"dbsynth-spool-{os.getpid()}-")]
    done = [(s, k, n) for s, k, n in seen if n]
    assert [k for _, k, _ in done] == [0, 1, 2] and all(n == 3 for *_, n in done)   # streamed, counted
    assert {s.split()[1] for s, _, _ in done} == {"r0", "r1", "r2"}


def test_user_error_on_a_worker_fails_the_run_with_its_line(serial, local_client):
    """SizeError raised inside the task (memory budget) comes back as itself, the first row's message."""
    net, design, _ = serial
    with pytest.raises(SizeError) as want:
        synthesize_network(net, design, memory_budget=1000)
    with pytest.raises(SizeError) as got:
        synthesize_network(net, design, memory_budget=1000, executor=local_client)
    assert str(got.value) == str(want.value) and "'r0'" in str(got.value)


def _start_cluster(tmp: Path, workers: int, nanny: bool = True):
    """`dask scheduler` and `dask worker` processes on loopback (MEMORY advertised); returns (address, procs)."""
    exe = Path(sys.executable).with_name("dask")
    sched_file = tmp / "scheduler.json"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    procs = [subprocess.Popen([str(exe), "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                               "--scheduler-file", str(sched_file)], env=env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, start_new_session=True)]
    import json

    # the scheduler writes its file in place: an existing file may still be empty or half-written (a
    # busy machine: JSONDecodeError once in CI-like runs), so wait for one that parses
    deadline = time.monotonic() + 60
    address = None
    while address is None and time.monotonic() < deadline:
        try:
            address = json.loads(sched_file.read_text())["address"]
        except (OSError, ValueError, KeyError):
            time.sleep(0.1)
    assert address is not None, f"`dask scheduler` wrote no readable {sched_file} within 60 s"
    for k in range(workers):
        procs.append(subprocess.Popen([str(exe), "worker", address, "--nthreads", "1", "--resources",
                                       f"MEMORY={4 << 30}", "--no-dashboard", "--name", f"w{k}",
                                       *([] if nanny else ["--no-nanny"])], env=env, stdout=subprocess.DEVNULL,
                                      stderr=subprocess.DEVNULL, start_new_session=True))
    with distributed.Client(address, set_as_default=False, timeout="30s") as c:
        if workers:
            c.wait_for_workers(workers, timeout=60)
    return address, procs


def _stop(procs) -> None:
    for p in reversed(procs):
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    for p in procs:
        try:
            p.wait(timeout=20)
        except subprocess.TimeoutExpired:
            p.kill()


@pytest.fixture(scope="module")
def external(tmp_path_factory):
    """A `dask scheduler` and three `dask worker --no-nanny` processes on loopback, shared by the tests below
    (the kill test removes one worker for good)."""
    from abstraction.executor import close_executors

    address, procs = _start_cluster(tmp_path_factory.mktemp("dask"), 3, nanny=False)
    yield address, procs
    close_executors()
    _stop(procs)


def test_external_scheduler_and_workers_on_loopback(serial, external):
    net, design, ref = serial
    address, _ = external
    got = synthesize_network(net, design, executor=address)
    _same(ref, got)
    assert got.stats["executor"] == f"scheduler {address}" and got.stats["memory_resource"] == "MEMORY"


def _kill_one_worker_mid_run(procs, address, net, design):
    """SIGKILL one `dask worker --no-nanny` as soon as the first result is back (the other tasks are
    running or queued, some on that worker); the run must still complete."""
    victim = next(p for p in procs[1:] if p.poll() is None)
    killed = threading.Event()

    def progress(stage, k, n):
        if n and not killed.is_set():
            victim.kill()
            victim.wait(timeout=20)
            killed.set()

    lines = []

    def progress_and_lines(stage, k, n):
        if not n:
            lines.append(stage)
        progress(stage, k, n)

    got = synthesize_network(net, design, executor=address, progress=progress_and_lines)
    assert killed.is_set() and victim.returncode == -signal.SIGKILL
    # said once, with what is left; counted in the stats and the status line
    said = [ln for ln in lines if "lost mid-run" in ln]
    assert len(said) == 1 and said[0].startswith("worker tcp://") and "Dask reschedules its tasks" in said[0], lines
    assert got.stats["workers_lost"] == 1 and "1 worker lost mid-run, tasks rescheduled" in got.status
    return got


def test_killed_worker_quick(serial, external):
    net, design, ref = serial
    address, procs = external
    _same(ref, _kill_one_worker_mid_run(procs, address, net, design))


@pytest.mark.slow
def test_killed_worker_many_tasks(tmp_path):
    from abstraction.executor import close_executors

    net, design = designed(8)
    ref = synthesize_network(net, design)
    address, procs = _start_cluster(tmp_path, 2, nanny=False)
    try:
        _same(ref, _kill_one_worker_mid_run(procs, address, net, design))
    finally:
        close_executors()
        _stop(procs)


def test_unreachable_scheduler_is_one_user_error():
    t0 = time.perf_counter()
    with pytest.raises(ExecutorError, match="cannot reach the scheduler"):
        resolve_executor("tcp://127.0.0.1:9", connect_timeout=1.0)
    assert time.perf_counter() - t0 < 15


def _die_once(network, design, marker: str):
    """A task that kills its own worker process the first time it runs (marker file), then succeeds."""
    if not os.path.exists(marker):
        Path(marker).write_text("killed")
        os._exit(1)
    return (os.getpid(), len(network.names), float(design.tau))


def test_task_whose_input_died_with_its_worker_is_resubmitted(serial, tmp_path):
    """One job: its scattered input lives on one worker only (no broadcast for one task); that worker
    dies mid-task, so the scheduler cancels the task for lost dependencies.  The map scatters again and
    resubmits: the run completes on the restarted/other worker instead of failing with CancelledError."""
    from abstraction.executor import DaskExecutor

    net, design, _ = serial
    address, procs = _start_cluster(tmp_path, 2, nanny=True)
    try:
        with distributed.Client(address, set_as_default=False, timeout="30s") as client:
            got = []
            stats = DaskExecutor(client, "test").map(_die_once, net, design,
                                                     [Job("only", (str(tmp_path / "marker"),))],
                                                     lambda job, r: got.append((job.key, r)))
        assert (tmp_path / "marker").read_text() == "killed"   # the first attempt really died
        assert [k for k, _ in got] == ["only"] and got[0][1][1:] == (3, float(design.tau))
        assert stats["tasks"] == 1
    finally:
        _stop(procs)


# ---------------------------------------------------------------------------------------------------
# results through the tmpfs spool (executor._Spilled)
@pytest.fixture
def spool():
    import shutil

    from abstraction.executor import _spool_dir

    got = _spool_dir()
    if got is None:
        pytest.skip("no writable /dev/shm")
    yield got
    shutil.rmtree(got[0], ignore_errors=True)


def test_spilled_result_round_trips_writable_and_leaves_nothing(spool):
    from abstraction.executor import _spill, _Spilled

    rng = np.random.default_rng(1)
    obj = {"lo": rng.integers(-99, 99, (3000, 24, 2)).astype(np.int16), "valid": rng.random((3000, 24)) < 0.5,
           "f": np.asfortranarray(rng.random((400, 300))), "small": np.arange(3), "name": "r0", "t": (1.5, None)}
    sp = _spill(obj, spool)
    assert isinstance(sp, _Spilled) and len(sp.data) < 1 << 16       # the arrays travel out of band
    got = sp.load()
    assert sorted(os.listdir(spool[0])) == ["token"]                # the file is unlinked once mapped
    for k in ("lo", "valid", "f", "small"):
        assert got[k].dtype == obj[k].dtype and np.array_equal(got[k], obj[k]), k
    assert got["f"].flags.f_contiguous and got["name"] == "r0" and got["t"] == (1.5, None)
    got["lo"][0, 0, 0] += 1                                          # copy-on-write: writable, private
    assert got["lo"][0, 0, 0] == obj["lo"][0, 0, 0] + 1


def test_spill_falls_back_to_dask_when_it_cannot_share(spool, monkeypatch, tmp_path):
    import shutil as _shutil
    from collections import namedtuple

    from abstraction.executor import _spill

    big = {"a": np.zeros(1 << 18)}                                    # 2 MiB
    assert _spill({"a": np.zeros(10)}, spool)["a"].size == 10          # small: as it is
    assert _spill(big, (spool[0], "0" * 32)) is big                    # another machine: token differs
    assert _spill(big, (str(tmp_path / "absent"), spool[1])) is big    # no spool there at all
    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(_shutil, "disk_usage", lambda p: usage(1 << 30, 1 << 30, 1 << 20))
    assert _spill(big, spool) is big                                   # tmpfs without room
    assert sorted(os.listdir(spool[0])) == ["token"]


def test_spools_of_dead_clients_are_removed(spool):
    import shutil

    from abstraction.executor import _spool_dir

    p = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead = int(p.stdout)                                               # exited: its pid is free
    stale = f"/dev/shm/dbsynth-spool-{dead}-abcd1234"
    foreign = f"/dev/shm/dbsynth-spool-{dead}-notours00"                # no token: not ours, kept
    os.makedirs(stale)
    Path(stale, "token").write_text("x")
    Path(stale, "r.buf").write_bytes(b"\0" * 4096)
    os.makedirs(foreign)
    try:
        again = _spool_dir()
        assert not os.path.exists(stale) and os.path.isdir(foreign) and os.path.isdir(spool[0])
        shutil.rmtree(again[0])
    finally:
        shutil.rmtree(stale, ignore_errors=True)
        shutil.rmtree(foreign, ignore_errors=True)


def test_scheduler_without_workers_is_one_user_error_and_leaves_no_spool(serial, tmp_path, monkeypatch):
    """A `dask scheduler` nobody joined: one ExecutorError naming the fix (was an internal TimeoutError
    from dask's scatter, with the tmpfs spool left behind)."""
    from abstraction import executor
    from abstraction.executor import close_executors

    net, design, _ = serial
    monkeypatch.setattr(executor, "NO_WORKERS_WAIT_S", 1.0)
    address, procs = _start_cluster(tmp_path, 0)
    try:
        t0 = time.perf_counter()
        with pytest.raises(ExecutorError, match=r"has no workers .* start some with `dask worker"):
            synthesize_network(net, design, executor=address)
        assert time.perf_counter() - t0 < 20
        assert not [d for d in os.listdir("/dev/shm") if d.startswith(f"dbsynth-spool-{os.getpid()}-")]
    finally:
        close_executors()
        _stop(procs)


# ---------------------------------------------------------------------------------------------------
# certification and the static check as tasks
def test_certification_on_workers_is_the_serial_one(local_client):
    """designer.certify with its distinct subsystems' SDPs as Dask tasks: the same certificates, bounds
    and small-gain verdict, bit for bit (the SDPs, enclosures and rates are deterministic)."""
    from abstraction.executor import task_mapper
    from designer.certify import certify

    net, _ = designed(3)
    seen = []
    ref = certify(net)
    got = certify(net, mapper=task_mapper(resolve_executor(local_client), "certify",
                                          lambda s, k, n: seen.append((k, n))))
    assert [s.name for s in got.subsystems] == list(net.names) and got.stats["distinct"] == 3
    for a, b in zip(ref.subsystems, got.subsystems):
        assert np.array_equal(a.certificate.P, b.certificate.P) and a.certificate.lam == b.certificate.lam
        assert (a.chi, a.psi, a.psi_cw, a.rates, a.reason) == (b.chi, b.psi, b.psi_cw, b.rates, b.reason)
        assert np.array_equal(a.enclosure.Jx_lo, b.enclosure.Jx_lo)
    assert got.smallgain.status == ref.smallgain.status and sorted(seen) == [(0, 3), (1, 3), (2, 3)]


def test_certificate_not_found_on_a_worker_is_the_serial_error(local_client):
    """relation='bisimulation' on a network whose 2nd and 3rd subsystems have no δ-ISS certificate: the
    error of the first of them in row order, as serially, whichever task finishes first."""
    import casadi as ca

    from abstraction.executor import task_mapper
    from designer import Box, ControlSystem, Network
    from designer.certify import CertifyOptions, certify
    from designer.lyapunov import CertificateNotFound

    systems = []
    for k, a in enumerate((-1.0, 0.5, 0.8)):         # 0.5, 0.8: unstable scalar plants, bounded input
        x, u = ca.SX.sym(f"x{k}"), ca.SX.sym(f"u{k}")
        systems.append(ControlSystem(f"p{k}", x, u, ca.SX.sym(f"w{k}", 0), a * x + u, Box([-1.0], [1.0]),
                                     Box([-1.0], [1.0])))
    net = Network(tuple(systems), {s.name: () for s in systems}, {})
    opts = CertifyOptions(relation="bisimulation")
    with pytest.raises(CertificateNotFound) as want:
        certify(net, options=opts)
    with pytest.raises(CertificateNotFound) as got:
        certify(net, options=opts, mapper=task_mapper(resolve_executor(local_client), "certify"))
    assert str(got.value) == str(want.value) and "p1" in str(got.value)


def test_mapper_result_count_is_checked():
    from designer.certify import certify

    net, _ = designed(3)
    with pytest.raises(RuntimeError, match="mapper returned 2 results for 3"):
        certify(net, mapper=lambda fn, shared, items: [fn(*shared, *it) for it in items[:2]])


def test_certification_split_only_when_it_pays(local_client, monkeypatch):
    """certify_executor: in this process unless the predicted work × (1 − 1/w) beats the workers'
    warm-up (and, for 'auto' without a running cluster, the cluster's start-up); 1-D subsystems (a
    closed form) count far less than an SDP."""
    from abstraction import executor as ex

    per = ex.CERTIFY_S_DEFAULT

    def smallest(overhead):   # the fewest 2-D subsystems whose split on 2 workers pays (the rule, by count)
        k = 2
        while k * per * (1 - 1 / 2) <= overhead * (1 + 1e-9):
            k += 1
        return k

    assert ex.certify_executor(local_client, [2] * 16).in_process          # 1.2 s to gain < 3 s warm-up
    need = smallest(ex.CERTIFY_WARMUP_S)                                   # 41 on 2 workers
    assert ex.certify_executor(local_client, [2] * need).client is local_client
    assert ex.certify_executor(local_client, [2] * (need - 1)).in_process
    assert ex.certify_executor(local_client, [1] * need).in_process        # 41 rooms: 0.25 s of work
    assert ex.certify_executor(local_client, [1] * 1000).in_process        # 6 s: 3 s to gain
    for spec in (None, "serial", 1):
        assert ex.certify_executor(spec, [3] * 10**4).in_process
    monkeypatch.setattr(ex, "_running_local", lambda: None)
    started = []
    dask_ex = resolve_executor(local_client)
    monkeypatch.setattr(ex, "resolve_executor", lambda spec, **kw: started.append(spec) or dask_ex)
    auto_need = smallest(ex.CERTIFY_WARMUP_S + ex.AUTO_OVERHEAD_S)
    assert 30 < need < 60 and 150 < auto_need < 200
    assert ex.certify_executor("auto", [2] * (auto_need - 1), cores=2).in_process and not started
    assert ex.certify_executor("auto", [2] * auto_need, cores=2) is dask_ex and started == [2]
    assert ex.certify_executor("auto", [2] * 10**4, cores=1).in_process
    # an explicit count decides on the count: no wait for the cluster `prestart` is starting, unless it pays
    started.clear()
    assert ex.certify_executor(2, [2] * (need - 1)).in_process and not started
    assert ex.certify_executor(2, [2] * need) is dask_ex and started == [2]


def test_static_check_beside_the_synthesis_is_the_clients(serial, local_client):
    """check_at: each task also runs its subsystem's static check; static_check then reuses it, and it
    equals the check run here on the serial controllers (pairs, failures, clearances, relation ratio)."""
    from abstraction.verification import static_check

    net, design, ref = serial
    got = synthesize_network(net, design, executor=local_client, check_at=0.0)
    assert all(loc.check is not None and loc.stats["check_s"] > 0 for loc in got.distinct)
    want = static_check(ref)
    mine = static_check(got)
    assert mine.ok and want.ok and mine.pairs_checked == want.pairs_checked > 0
    for a, b in zip(want.subsystems, mine.subsystems):
        assert b is next(loc.check for loc in got.distinct if loc.name == b.name)   # reused, not redone
        assert a.to_dict() == b.to_dict() and np.array_equal(a.clearance, b.clearance)
    # a domain below check_at: no check in the task (the pipeline would retry that design)
    none = synthesize_network(net, design, executor=local_client, check_at=1.0)
    assert all(loc.check is None for loc in none.distinct)
    # another max_tube_substeps than the tasks used: checked again here
    again = static_check(got, max_tube_substeps=64)
    assert all(sc is not loc.check for sc, loc in zip(again.subsystems, got.distinct))


def test_workers_keep_the_dynamic_malloc_threshold():
    """Our LocalCluster's nanny does not set MALLOC_TRIM_THRESHOLD_ (it froze glibc's mmap threshold:
    numpy temporaries were fresh mmaps, the static check 1.45× slower on a worker), the rest of
    Dask's worker environment (one BLAS/OpenMP thread) stays."""
    import dask

    from abstraction.executor import _local_cluster, _worker_environ, close_executors

    env = _worker_environ()
    assert "MALLOC_TRIM_THRESHOLD_" not in env and str(env.get("OMP_NUM_THREADS")) == "1"
    assert "MALLOC_TRIM_THRESHOLD_" in dask.config.get("distributed.nanny.pre-spawn-environ")   # Dask's own
    try:
        got = _local_cluster(1).client.run(os.getenv, "MALLOC_TRIM_THRESHOLD_")
        assert list(got.values()) == [None]
        got = _local_cluster(1).client.run(os.getenv, "OMP_NUM_THREADS")
        assert list(got.values()) == ["1"]
    finally:
        close_executors()


def _worker_state():
    import signal
    import sys

    return os.nice(0), "abstraction.verification" in sys.modules, signal.getsignal(signal.SIGINT) == signal.SIG_IGN


def test_prestarted_cluster_is_the_one_used_and_its_workers_are_warm_and_niced():
    """prestart(2) starts the LocalCluster in the background; resolve_executor(2) waits for that one
    (no second cluster); its workers run niced (WORKER_NICE) with the task stack imported and SIGINT
    ignored (a terminal's Ctrl-C is the client's to handle); anything
    but a worker count ≥ 2 starts nothing; close_executors waits for a start in flight and leaves no
    process behind."""
    import psutil

    from abstraction import executor as ex
    from abstraction._worker_warm import WORKER_NICE

    def ours():   # worker and nanny processes (multiprocessing's resource tracker lives on, by design)
        pids = set()
        for p in psutil.Process().children(recursive=True):
            try:
                if not any("resource_tracker" in a for a in p.cmdline()):
                    pids.add(p.pid)
            except psutil.Error:   # ended meanwhile
                pass
        return pids

    before = ours()
    for spec in (None, "serial", 1, "auto", "tcp://127.0.0.1:1", True):
        ex.prestart(spec)
    assert not ex._STARTING
    base = os.nice(0)
    try:
        ex.prestart(2)
        assert 2 in ex._STARTING
        got = resolve_executor(2)
        assert not ex._STARTING and ex._LOCAL[2] is got and got.workers() == 2
        ex.prestart(2)                                   # running already: nothing new
        assert not ex._STARTING
        state = got.client.run(_worker_state)
        assert [tuple(v) for v in state.values()] == [(base + WORKER_NICE, True, True)] * 2   # niced, warm, no Ctrl-C
    finally:
        ex.close_executors()
    ex.prestart(2)
    ex.close_executors()                                 # while it is starting
    assert not ex._STARTING and not ex._LOCAL
    deadline = time.monotonic() + 30
    while ours() - before and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not ours() - before


def test_cluster_stopped_in_the_background_is_gone_before_any_fork():
    """close_local(2, wait=False) returns at once; the next fork of this process (a lock-step part,
    a figure's child) waits for the stop: the child sees no worker process alive, and no thread is
    left stopping a cluster."""
    from abstraction import executor as ex
    from abstraction._lockstep import run_lockstep

    try:
        got = resolve_executor(2)
        pids = [int(p) for p in got.client.run(os.getpid).values()]
        assert len(pids) == 2
        ex.close_local(2, wait=False)
        assert 2 not in ex._LOCAL

        def alive(pid):
            try:
                with open(f"/proc/{pid}/stat") as fh:   # a zombie of the nanny's counts as gone
                    return fh.read().split(")")[-1].split()[0] != "Z"
            except OSError:
                return False

        seen = run_lockstep(2, lambda p, sync: [alive(pid) for pid in pids])
        assert seen == [[False, False], [False, False]] and not ex._CLOSING
    finally:
        ex.close_executors()


def test_whole_cli_run_on_two_workers_is_the_serial_run(tmp_path):
    """`dbsynth run --workers 2` end to end (background cluster start, synthesis and static check as
    tasks, figures in forked processes, the cluster closed before the closed loop) against
    `--workers 1`: the same controllers (content keys of every saved .npz), the same static check and
    closed-loop verdicts, every figure drawn, and nothing of the cluster left running."""
    import json

    import psutil
    from _hetero import BENCH
    from models import run_cli

    from abstraction import executor as ex

    def spawned():   # Dask worker processes (multiprocessing spawn) of this process, alive
        pids = set()
        for p in psutil.Process().children(recursive=True):
            try:
                if "spawn_main" in " ".join(p.cmdline()) and p.status() != psutil.STATUS_ZOMBIE:
                    pids.add(p.pid)
            except psutil.Error:   # ended meanwhile
                pass
        return pids

    before = spawned()   # another test's module-scoped cluster may be running
    reps = {}
    for w in (1, 2):
        out = tmp_path / f"w{w}"
        rc, _, err = run_cli(["run", f"{BENCH}:network", "--pairs", "3", "--out", str(out), "--no-cache",
                              "--workers", str(w), "--max-inputs", "41", "--tau", "0.05:0.3", "--runs", "30"])
        assert rc == 0, err[-2000:]
        reps[w] = json.loads((out / "report.json").read_text())
        assert all((out / f).stat().st_size > 2000 for f in ("fig4_closed_loop.png", "fig5_all_trajectories.png",
                                                            "design.png"))
    one, two = reps[1], reps[2]
    assert one["meta"]["synthesis"]["executor"] == "serial"
    assert two["meta"]["synthesis"]["executor"].startswith("LocalCluster(2 workers")
    keys = {w: {n: json.loads(str(np.load(tmp_path / f"w{w}" / "controllers" / f"{n}.npz")["meta"]))["key"]
                for n in reps[w]["abstractions"]} for w in (1, 2)}
    assert keys[1] == keys[2] and len(keys[1]) == 3
    for k in ("ok", "pairs_checked", "pairs_ok", "min_tube_clearance", "relation_ratio"):
        assert one["closed_loop"]["static"][k] == two["closed_loop"]["static"][k], k
    assert one["closed_loop"]["static"]["ok"] and "static_check_s" not in two["times"]   # ran in the tasks
    assert two["times"]["static_check_in_tasks_s"] > 0 and "static_check_in_tasks_s" not in one["times"]
    for k in ("relation_violations", "safety_violations", "unreached", "min_margin"):
        assert one["closed_loop"][k] == two["closed_loop"][k], k
    assert not ex._LOCAL and not ex._STARTING

    deadline = time.monotonic() + 20    # a closed cluster's worker processes exit within a few seconds
    while spawned() - before and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not spawned() - before
