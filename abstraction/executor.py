"""Where the per-subsystem work runs: in this process (serial, the default) or on dask.distributed.

``RunOptions(executor=...)`` / ``synthesize_network(executor=...)`` take

* ``None``, ``'serial'`` or ``1``: in this process, in order (what the tests use);
* ``'auto'``: serial unless the predicted work makes a LocalCluster on every core pay (:func:`auto_workers`);
* an int ``N >= 2``: a ``LocalCluster`` of N single-threaded worker processes on this machine (started
  once per process and reused, e.g. by the pipeline's re-tunings; :func:`close_executors` stops it);
* an address string (``'tcp://host:8786'``): an existing scheduler (``dask scheduler`` / ``dask worker``);
* a ``distributed.Client``: used as it is (never closed here).

What runs as tasks: each distinct subsystem's abstraction + synthesis (:func:`abstraction.closedloop.
synthesize_network`), with its static check beside it when the closed loop follows (the worker holds
the abstraction: shipping it back later would cost more than the check); the distinct subsystems'
certifications when that pays (:func:`certify_executor`, through :func:`task_mapper` as
:func:`designer.certify`'s ``mapper``).  An explicit worker count starts its LocalCluster in the
background as the run begins (:func:`prestart`; workers niced and preloaded by
:mod:`abstraction._worker_warm`), and the pipeline closes it once the design is done
(:func:`close_local`).  A worker that leaves mid-map is said once (``notify``) and counted.

One task per job.  What every task needs (the network and the design) is pickled once — CasADi SX
under ``casadi.global_pickle_context``, each ``ControlSystem`` rebuilt from its expressions on the
worker (its compiled kernels are not picklable and are cheap to rebuild) — and scattered once; each
worker unpickles it once.  A task's predicted memory (``design.sizes[name]['bytes']``) is requested
as the worker resource ``MEMORY``: the LocalCluster's workers advertise their share of the machine's
memory, so the scheduler never runs two tasks together that would not fit; an external cluster's
workers are asked for it only when every worker advertises ``MEMORY`` (start them with
``dask worker ADDRESS --resources MEMORY=<bytes>``), else tasks are unconstrained and the stats say so.

Results stream back as they finish (``as_completed``) and drive the caller's callback.  A worker that
dies mid-task has its task rescheduled by the scheduler (``distributed.scheduler.allowed-failures``);
a task raising an unexpected exception is retried once (``retries=1``); a task cancelled because its
input was lost (every worker holding the scattered network died) is resubmitted with the network
scattered again.  A task failing with a
:class:`designer.errors.UserError` fails the whole map with that same error type and message; when
several fail, the one of the earliest job in submission order wins (as in a serial run), so the
pipeline's retry logic sees what it would see serially.
"""

from __future__ import annotations

import atexit
import hashlib
import io
import os
import pickle
import time
from dataclasses import dataclass
from typing import Any, Callable

from designer.errors import UserError

__all__ = ["ExecutorError", "Executor", "Job", "check_executor", "resolve_executor", "choose_executor", "auto_workers",
           "close_executors", "close_local", "task_mapper", "certify_executor", "prestart"]


class ExecutorError(UserError, ValueError):
    """A bad ``executor`` choice (type, worker count, unreachable scheduler)."""


@dataclass(frozen=True)
class Job:
    """One task: ``fn(network, design, *args)``; ``memory``: predicted bytes (a resource request),
    ``pairs``: predicted (state, input) pairs (the work estimate of ``executor='auto'``)."""

    key: str
    args: tuple
    memory: int = 0
    pairs: int = 0


# ---------------------------------------------------------------------------------------------------
# pickling the shared (network, design) once
def _reduce_system(s):
    from designer.model import ControlSystem

    return ControlSystem, (s.name, s.x, s.u, s.w, s.f, s.X, s.U, s.state_names, s.input_names, s.inputs)


class _Pickler(pickle.Pickler):
    """Pickles ControlSystem by its constructor arguments (compiled Function/numpy kernels are rebuilt)."""

    def reducer_override(self, obj):
        from designer.model import ControlSystem

        if type(obj) is ControlSystem:
            return _reduce_system(obj)
        return NotImplemented


def dumps_shared(obj) -> bytes:
    """Bytes of ``obj`` (e.g. ``(network, design)``) that :func:`loads_shared` restores on a worker."""
    import casadi as ca

    buf = io.BytesIO()
    with ca.global_pickle_context():  # SX graphs pickled with one shared context: x, u, w and f stay linked
        _Pickler(buf, protocol=pickle.HIGHEST_PROTOCOL).dump(obj)
    return buf.getvalue()


_LOADED: dict[str, Any] = {}  # per worker process: digest → unpickled shared object (the last few)


def loads_shared(blob: bytes):
    import casadi as ca

    digest = hashlib.sha256(blob).hexdigest()
    if digest not in _LOADED:
        with ca.global_unpickle_context():
            obj = pickle.loads(blob)
        while len(_LOADED) >= 2:
            _LOADED.pop(next(iter(_LOADED)))
        _LOADED[digest] = obj
    return _LOADED[digest]


class _Failure:
    """A UserError raised in a task, carried back as plain data (exception classes with their own
    ``__init__`` signature, e.g. EmptyDomain(name, message), do not survive pickling as exceptions)."""

    def __init__(self, exc: UserError):
        cls = type(exc)
        for c in cls.__mro__:  # the most specific class the client can import by name
            try:
                pickle.loads(pickle.dumps(c))
                cls = c
                break
            except Exception:  # noqa: BLE001 - not importable by reference: try its base
                continue
        self.cls, self.args, self.state = cls, exc.args, dict(getattr(exc, "__dict__", {}))

    def exception(self) -> UserError:
        try:
            exc = self.cls(*self.args)
        except TypeError:  # its own __init__ signature (EmptyDomain(name, message)): bypass it
            exc = self.cls.__new__(self.cls, *self.args)
        exc.args = self.args
        exc.__dict__.update(self.state)
        return exc


class _Spilled:
    """A task's result whose large buffers wait in a file on this machine's shared memory (tmpfs):
    the pickle stream with its buffers out of band (protocol 5), and where each buffer lies in the file.

    Why: Dask ships a result over its TCP comm (serialize, frames, copy, deserialize) at a few hundred
    MB/s on loopback — 16 results of the heterogeneous benchmark (437 MiB) took 1.3–1.6 s of a 4.3–4.8 s
    map, on the same two cores as the work.  A file in ``/dev/shm`` is one memcpy on the worker and a
    copy-on-write ``mmap`` on the client (no copy until written).  Only for workers that see the
    client's spool directory with its random token (same machine and namespace: a LocalCluster, or
    ``dask worker`` processes beside the client); any other worker returns its result through Dask."""

    def __init__(self, path: str, data: bytes, spans: list[tuple[int, int]]):
        self.path, self.data, self.spans = path, data, spans

    def load(self):
        import mmap

        with open(self.path, "rb") as fh:
            mm = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_COPY)   # private: arrays stay writable
        os.unlink(self.path)                      # the mapping keeps the pages; nothing left behind
        view = memoryview(mm)
        return pickle.loads(self.data, buffers=[view[a:a + n] for a, n in self.spans])


def _spill(result, spool: tuple[str, str]):
    """``result`` as a :class:`_Spilled` in the spool directory, or itself when small, unpicklable out
    of band, when this worker does not see the client's spool (another machine: the token file is
    absent or different) or when the tmpfs lacks room (then Dask's comm carries it as before)."""
    import shutil
    import uuid

    spool, token = spool
    try:
        with open(os.path.join(spool, "token")) as fh:
            if fh.read() != token:
                return result
    except OSError:
        return result
    buffers: list = []
    try:
        data = pickle.dumps(result, protocol=5,
                            buffer_callback=lambda b: b.raw().nbytes < 1 << 16 or buffers.append(b))
    except Exception:  # noqa: BLE001 - whatever pickle refuses, Dask's own serializers may carry
        return result
    total = sum(b.raw().nbytes for b in buffers)
    if total < 1 << 20:
        return result
    try:
        if shutil.disk_usage(spool).free < 2 * total + (64 << 20):
            return result
        path = os.path.join(spool, f"{uuid.uuid4().hex}.buf")
        spans, pos = [], 0
        with open(path, "wb") as fh:
            for b in buffers:
                raw = b.raw()
                pad = -pos % 64                    # 64-byte aligned buffers, as numpy allocates them
                fh.write(b"\0" * pad)
                pos += pad
                fh.write(raw)
                spans.append((pos, raw.nbytes))
                pos += raw.nbytes
    except OSError:                                # the spool went away (map cancelled) or filled up
        return result
    return _Spilled(path, data, spans)


def _spool_dir() -> tuple[str, str] | None:
    """A fresh private directory on this machine's tmpfs (``/dev/shm``) holding a random token, and
    the token; None without a tmpfs.  Spools left by a client that died (its pid is in the name) are
    removed first: tmpfs files hold memory until deleted."""
    import tempfile

    if not os.path.isdir("/dev/shm") or not os.access("/dev/shm", os.W_OK | os.X_OK):
        return None
    from ._launch import sweep_spools

    sweep_spools()
    try:
        d = tempfile.mkdtemp(prefix=f"dbsynth-spool-{os.getpid()}-", dir="/dev/shm")
        token = os.urandom(16).hex()
        with open(os.path.join(d, "token"), "w") as fh:
            fh.write(token)
        return d, token
    except OSError:
        return None


def _run_task(fn: Callable, shared: bytes, args: tuple, spool: tuple[str, str] | None = None):
    """What a worker runs: the job on the shared (network, design); user errors come back as data;
    with ``spool`` (the client's spool directory and token) a large result comes back as a
    :class:`_Spilled` when this worker shares the client's machine.

    One core per task thread, the dask convention (its nanny sets ``OMP_NUM_THREADS=1``): the compiled
    kernels and BLAS run on one thread (:func:`abstraction._native.limit_threads`), since the worker's
    siblings hold the other cores."""
    from threadpoolctl import threadpool_limits

    from ._native import limit_threads

    network, design = loads_shared(shared)
    try:
        with limit_threads(1), threadpool_limits(limits=1, user_api="blas"):
            result = fn(network, design, *args)
    except UserError as exc:
        return _Failure(exc)
    return result if spool is None else _spill(result, spool)


# ---------------------------------------------------------------------------------------------------
class Executor:
    """Runs jobs; :meth:`map` calls ``on_result(job, result)`` as each finishes (any order for Dask)."""

    label = "serial"
    in_process = True

    def workers(self) -> int:
        return 1

    def map(self, fn: Callable, network, design, jobs: list[Job], on_result: Callable[[Job, Any], None],
            notify: Callable[[str], None] | None = None) -> dict:
        """Serial: in order, in this process; the first exception propagates unchanged.  ``notify``: one
        line on an event worth telling the user (a lost worker, for Dask)."""
        for job in jobs:
            on_result(job, fn(network, design, *job.args))
        return {"executor": self.label, "tasks": len(jobs)}


_WHILE_WAITING: list[str] = []   # modules to import while a Dask map's workers compute (import_while_waiting)


def import_while_waiting(*modules: str) -> None:
    """Import ``modules`` (dotted names) during the next Dask map, after its tasks are submitted.

    This process only waits then, and what it imports afterwards is on the run's critical path:
    matplotlib and dbsynth's plotting took 0.5 s of a 2-worker run just before its figures were drawn
    (the figures' children fork from this process).  A serial run imports them where it needs them,
    as before.  An import that fails here is left to the place that needs the module, which reports it.
    """
    _WHILE_WAITING.extend(m for m in modules if m not in _WHILE_WAITING)


def _import_waiting() -> None:
    import importlib

    while _WHILE_WAITING:
        try:
            importlib.import_module(_WHILE_WAITING.pop(0))
        except Exception:  # noqa: BLE001 - imported again where it is needed, and reported there
            pass


NO_WORKERS_WAIT_S = 10.0   # how long a map waits for a scheduler's first worker
LOST_WORKER_POLL_S = 1.0   # how often a map asks the scheduler whether a worker has left


class DaskExecutor(Executor):
    in_process = False

    def __init__(self, client, label: str, *, owned: bool = False, cluster=None):
        self.client, self.label, self.owned, self.cluster = client, label, owned, cluster

    def _worker_info(self) -> dict:
        """The scheduler's record of every worker (newer distributed lists 5 unless asked for all)."""
        info = (self.client.scheduler_info(n_workers=-1) if _accepts_n_workers(self.client)
                else self.client.scheduler_info())
        return info.get("workers", {})

    def workers(self) -> int:
        """Workers connected now."""
        return len(self._worker_info())

    def _memory_capacity(self, workers: dict) -> int | None:
        """The smallest of ``workers``' (the scheduler's record) MEMORY resources when every worker
        advertises one, else None."""
        mem = [w.get("resources", {}).get("MEMORY") for w in workers.values()]
        if not mem or any(m is None for m in mem):
            return None
        return int(min(mem))

    def _require_workers(self) -> None:
        """A scheduler without workers would take the tasks and never run them (dask's scatter gives
        up with "No valid workers found"): wait ``NO_WORKERS_WAIT_S`` for one, else one user error."""
        timeout = NO_WORKERS_WAIT_S
        if self._worker_info():
            return
        try:
            self.client.wait_for_workers(1, timeout=timeout)
        except (TimeoutError, OSError):
            address = getattr(self.client.scheduler, "address", "?")
            raise ExecutorError(f"scheduler {address} has no workers (none joined within {timeout:g} s) — start "
                                f"some with `dask worker {address} --nthreads 1`, or run with --workers N") from None

    def map(self, fn, network, design, jobs, on_result, notify: Callable[[str], None] | None = None) -> dict:
        """As :meth:`Executor.map`; ``notify(line)`` is told, once per worker, when a worker that was
        there at the start has left (killed, out of memory, its machine gone) — Dask reschedules its
        tasks silently, and a run that slows down for that reason should say so."""
        from concurrent.futures import CancelledError

        from distributed import as_completed

        if not jobs:
            return {"executor": self.label, "tasks": 0}
        self._require_workers()
        workers = self._worker_info()            # one round-trip for the capacity and the lost-worker watch
        cap = self._memory_capacity(workers)
        start_workers = set(workers)
        lost: set[str] = set()
        next_look = [time.monotonic() + LOST_WORKER_POLL_S]

        def look(final: bool = False) -> None:   # at most every LOST_WORKER_POLL_S, and at the end
            if not final and time.monotonic() < next_look[0]:
                return
            next_look[0] = time.monotonic() + LOST_WORKER_POLL_S
            now = set(self._worker_info())
            for w in sorted(start_workers - now - lost):
                lost.add(w)
                if notify is not None:
                    notify(f"worker {w} lost mid-run; Dask reschedules its tasks ({len(now)} worker"
                           f"{'s' if len(now) != 1 else ''} left)")
        blob = dumps_shared((network, design))
        order = {job.key: k for k, job in enumerate(jobs)}
        futures = {}
        shared = None
        resubmitted = 0
        spool = _spool_dir()
        spilled = 0

        def submit(job):
            nonlocal shared
            if shared is None or shared.status != "finished":
                # a fresh key each time (hash=False): re-scattering a hashed key while the scheduler is
                # still releasing it from an earlier map cancels the new tasks ("lost dependencies",
                # dask/distributed#4612); broadcast: a killed worker does not take the only copy along
                shared = self.client.scatter(blob, broadcast=len(jobs) > 1, hash=False)  # once per worker
            # ask for the predicted memory, capped at one worker's share: a bigger task still runs, alone
            res = {"MEMORY": max(1, min(int(job.memory), cap))} if cap is not None else None
            # the largest predicted work first (longest processing time first): in submission order, Dask
            # ran the 16-subsystem benchmark's largest task last, alone, for 1.3 s on one of two cores.
            # The priority orders what waits in the scheduler's queue; tasks asking for a resource skip
            # that queue and are given to a worker as they arrive, so they are also submitted in LPT order
            fut = self.client.submit(_run_task, fn, shared, job.args, spool,
                                     key=f"dbsynth-{job.key}-{_token(blob, job)}-{resubmitted}", resources=res,
                                     retries=1, pure=False, priority=int(job.pairs))
            futures[fut] = job
            return fut

        first_fail: tuple[int, UserError] | None = None
        try:
            for job in sorted(jobs, key=lambda j: -int(j.pairs)):   # stable: ties keep the caller's order
                submit(job)
            _import_waiting()
            pending = as_completed(list(futures), loop=self.client.loop)
            for fut in pending:
                job = futures.pop(fut)  # released below: the worker need not keep the result
                k = order[job.key]
                if first_fail is not None and k > first_fail[0]:
                    continue  # cancelled or irrelevant: an earlier job already failed
                try:
                    result = fut.result()  # an unexpected exception (a bug) re-raises here
                except CancelledError:
                    # not cancelled by us: the scheduler lost the task's input (every worker holding the
                    # scattered network died); scatter it again and resubmit, a bounded number of times
                    if resubmitted >= 2 * len(jobs):
                        raise ExecutorError(f"dask cancelled task {job.key} {resubmitted} times (workers lost)"
                                            " — check the cluster's workers, or run with --workers 1") from None
                    resubmitted += 1
                    pending.add(submit(job))
                    continue
                fut.release()
                look()
                if isinstance(result, _Spilled):
                    result = result.load()
                    spilled += 1
                if isinstance(result, _Failure):
                    first_fail = (k, result.exception())
                    later = [f for f, j in futures.items() if order[j.key] > k]
                    if later:
                        self.client.cancel(later)
                    continue
                on_result(job, result)
        finally:
            if futures:
                self.client.cancel(list(futures))
            if spool is not None:
                import shutil

                shutil.rmtree(spool[0], ignore_errors=True)   # the token, results of cancelled tasks
        if first_fail is not None:
            raise first_fail[1]
        look(final=True)
        return {"executor": self.label, "tasks": len(jobs), "spilled": spilled, "workers_lost": len(lost),
                "memory_resource": "MEMORY" if cap is not None else "none (workers advertise no MEMORY resource)"}

    def close(self) -> None:
        if self.owned:
            self.client.close()
            if self.cluster is not None:
                self.cluster.close()


def _accepts_n_workers(client) -> bool:
    import inspect

    return "n_workers" in inspect.signature(client.scheduler_info).parameters


def _token(blob: bytes, job: Job) -> str:
    return hashlib.sha256(blob + repr(job.args).encode()).hexdigest()[:12]


_LOCAL: dict[int, DaskExecutor] = {}
_REMOTE: dict[str, DaskExecutor] = {}  # address → client (connected once per process)


def stays_here(spec) -> bool:
    """Whether ``spec`` runs everything in this process (None, ``'serial'`` or 1)."""
    return spec is None or spec == "serial" or spec == 1


def local_workers(spec) -> int:
    """The worker count of an explicit LocalCluster choice (an int ≥ 2, not a bool), else 0."""
    return spec if isinstance(spec, int) and not isinstance(spec, bool) and spec >= 2 else 0


def local_processes(spec) -> int:
    """Processes this machine's own stages may fork (the closed loop's lock-step parts, the figures):
    one when the run was asked to stay in one process, the worker count of an explicit LocalCluster
    (closed by then), else the cores (``'auto'``, or a scheduler elsewhere: this machine's cores are
    idle while the client simulates)."""
    if stays_here(spec):
        return 1
    return local_workers(spec) or os.cpu_count() or 1


_STARTING: dict[int, Any] = {}   # worker count → the thread starting that LocalCluster (prestart)


def prestart(spec) -> None:
    """Start the LocalCluster of an explicit worker count (``spec``: an int ≥ 2) in a background thread,
    so that the cluster's start-up and its workers' imports (niced, :mod:`abstraction._worker_warm`)
    overlap this process's certification and tuning, which run on one core.  The first
    :func:`resolve_executor` of that count waits for it; anything else is a no-op."""
    import threading

    if not local_workers(spec):
        return
    if spec in _STARTING or (spec in _LOCAL and _LOCAL[spec].client.status == "running"):
        return

    def start() -> None:
        # niced, as the workers' own start-up will be (_worker_warm): on Linux a nice value is the
        # thread's, and the threads this one starts (Dask's event loop, the nannies' process watchers)
        # and the worker processes they spawn inherit it — so the workers' interpreter start and
        # imports, before their preload runs, do not take the core that certifies
        from ._worker_warm import WORKER_NICE

        try:
            tid = threading.get_native_id()
            os.setpriority(os.PRIO_PROCESS, tid, os.getpriority(os.PRIO_PROCESS, tid) + WORKER_NICE)
        except (AttributeError, OSError):  # pragma: no cover - not Linux, or not permitted
            pass
        try:
            _local_cluster(spec, _joining=False)
        except BaseException:  # noqa: BLE001 - the caller's own start (not in the background) reports it
            pass

    t = threading.Thread(target=start, name=f"dbsynth-start-{spec}-workers", daemon=True)
    _STARTING[spec] = t
    t.start()


def _join_start(n: int) -> None:
    t = _STARTING.pop(n, None)
    if t is not None:
        t.join()


def _local_cluster(n: int, *, _joining: bool = True) -> DaskExecutor:
    """A LocalCluster of ``n`` single-threaded worker processes, each advertising its memory share."""
    if _joining:
        _join_start(n)
    ex = _LOCAL.get(n)
    if ex is not None and ex.client.status == "running":
        return ex
    finish_closing()   # an earlier cluster still stopping: not two clusters' workers at once
    import logging

    import dask
    from distributed import Client, LocalCluster
    from distributed.system import MEMORY_LIMIT

    share = int(MEMORY_LIMIT // n)
    with dask.config.set({"distributed.nanny.pre-spawn-environ": _worker_environ()}):
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None,
                               scheduler_kwargs={"dashboard": False}, preload=["abstraction._worker_warm"],
                               silence_logs=logging.ERROR, memory_limit=share, resources={"MEMORY": share})
    client = Client(cluster, set_as_default=False)
    ex = _LOCAL[n] = DaskExecutor(client, f"LocalCluster({n} workers × 1 thread, {share / 2**30:.1f} GiB each)",
                                  owned=True, cluster=cluster)
    return ex


_TRIM = "MALLOC_TRIM_THRESHOLD_"
_USER_TRIM = os.environ.get(_TRIM)   # the user's own, read before any nanny of this process set one


def _worker_environ() -> dict:
    """The nanny's environment for our workers: Dask's, without ``MALLOC_TRIM_THRESHOLD_``.

    Dask sets it (64 KiB) so that workers give freed memory back to the OS.  Setting any of glibc's
    malloc thresholds also switches off the *dynamic* mmap threshold, so every array above 128 KiB is a
    fresh ``mmap`` whose pages fault in again: numpy temporaries of the static check ran 1.45× slower
    on a worker than in-process (0.48 against 0.33 s for one subsystem, the same with one worker
    alone), synthesis tasks 1.2–1.3×.  Our tasks free their arrays when they return (the results go
    back through the spool), so the trim buys nothing here.  A nanny copies its environment into this
    process's ``os.environ`` before spawning (and an existing variable wins over its config), so the
    value an earlier Dask cluster of this process left there is removed too — unless the user set
    one, which is theirs to keep."""
    import dask

    from ._worker_warm import NICE_ENV, WORKER_NICE

    env = dict(dask.config.get("distributed.nanny.pre-spawn-environ", {}) or {})
    env.pop(_TRIM, None)
    try:   # this process's own (main thread's) nice value + WORKER_NICE, whichever thread starts the cluster
        env[NICE_ENV] = str(os.getpriority(os.PRIO_PROCESS, os.getpid()) + WORKER_NICE)
    except (AttributeError, OSError):  # pragma: no cover - not POSIX
        pass
    if _USER_TRIM is None:
        os.environ.pop(_TRIM, None)
    return env


def close_local(n: int, *, wait: bool = True) -> None:
    """Stop the LocalCluster of ``n`` workers this process started (waiting for a background start),
    if any; 0.13–0.3 s on the 2-core machine, mostly waiting for the worker processes to end.

    ``wait=False``: stop it in a background thread, while this process goes on (the closed loop's
    set-up, 0.3 s); :func:`finish_closing` waits for it, and every fork of this process does so first
    (:func:`abstraction._lockstep.before_fork`): the workers' memory is back before the lock-step
    parts or the figures' children exist, as it was when this call waited."""
    import threading

    _join_start(n)
    ex = _LOCAL.pop(n, None)
    if ex is None:
        return
    if wait:
        _close_quietly(ex)
        return
    t = threading.Thread(target=_close_quietly, args=(ex,), name=f"dbsynth-close-{n}-workers", daemon=True)
    _CLOSING.append(t)
    t.start()


_CLOSING: list = []   # threads stopping a LocalCluster (close_local(wait=False))


def finish_closing() -> None:
    """Wait for the LocalClusters being stopped in the background (:func:`close_local`)."""
    import threading

    while _CLOSING:
        if _CLOSING[-1] is not threading.current_thread():
            _CLOSING[-1].join()     # an interrupt here leaves it listed: the exit's close waits for it
        _CLOSING.pop()


def _close_quietly(ex) -> None:
    try:
        ex.close()
    except Exception:  # noqa: BLE001 - shutting down: nothing left to save
        pass


def close_executors() -> None:
    """Stop the LocalClusters this process started and its clients of external schedulers (also at exit);
    a cluster still starting in the background is waited for first, then stopped; one being stopped in
    the background is waited for."""
    for n in list(_STARTING):
        _join_start(n)
    while _LOCAL or _REMOTE:
        _close_quietly((_LOCAL or _REMOTE).popitem()[1])
    finish_closing()


atexit.register(close_executors)


def task_mapper(executor: Executor, label: str, progress: Callable | None = None) -> Callable:
    """``mapper(fn, shared, items)`` in :func:`designer.certify`'s sense (``[fn(*shared, *item) …]`` in
    ``items`` order), each call one task of ``executor``; ``shared = (a, b)`` travels once, as the
    (network, design) of a synthesis map does.  ``progress(label, k, total)`` after each result (k from
    0, the pipeline's convention: shown as k + 1 of total)."""

    def mapper(fn: Callable, shared: tuple, items: list[tuple]) -> list:
        jobs = [Job(f"{label}{k}", tuple(item)) for k, item in enumerate(items)]
        where = {job.key: k for k, job in enumerate(jobs)}
        out: list = [None] * len(jobs)
        done = [0]

        def got(job: Job, result) -> None:
            out[where[job.key]] = result
            done[0] += 1
            if progress is not None:   # the progress convention: (stage, k, n) with k counted from 0
                progress(label, done[0] - 1, len(jobs))

        executor.map(fn, shared[0], shared[1], jobs, got)
        return out

    return mapper


# Certification on workers.  A distinct subsystem's SDP, enclosures and rate bounds take 0.10–0.15 s
# on one core of the 2-core machine for n ≥ 2 (16 distinct 2-D oscillators: 1.2 s warm, 2.0–2.3 s in
# a fresh process), ≈ 6 ms for n = 1 (the scalar certificate has a closed form: 10³ distinct rooms
# certified in 5.9 s).  A worker's first certification task imports and warms up cvxpy/Clarabel and
# CasADi (16 tasks on 2 fresh workers: 2.35 s against 0.8 s warm), and this process must still warm
# them up for the small-gain test and tuning (+0.2 s and +0.8 s measured): ≈ 3 s that the split must
# win back before it pays, on top of the cluster's start-up when none runs yet.
CERTIFY_S = {1: 0.006}          # seconds per distinct subsystem of state dimension n (default below)
CERTIFY_S_DEFAULT = 0.15
CERTIFY_WARMUP_S = 3.0


def certify_executor(spec, dims: list[int], cores: int | None = None) -> Executor:
    """Where :func:`designer.certify`'s calls run, one per distinct subsystem (``dims``: their state
    dimensions): in this process unless splitting them over the run's workers saves more than the
    workers' warm-up (``CERTIFY_WARMUP_S``; with ``'auto'`` and no LocalCluster running yet, also its
    start-up ``AUTO_OVERHEAD_S``).  On 2 cores: never for 16 distinct 2-D subsystems (1.2 s to gain),
    from ≈ 40 of them with explicit workers and ≈ 170 with ``'auto'``; far fewer on more cores."""
    work = sum(CERTIFY_S.get(int(n), CERTIFY_S_DEFAULT) for n in dims)
    if len(dims) < 2 or stays_here(spec):
        return Executor()

    def pays(w: int, overhead: float) -> bool:
        w = min(w, len(dims))
        return w >= 2 and work * (1 - 1 / w) > overhead * (1 + 1e-9)   # not on a rounding error

    if spec == "auto":
        running = _running_local()
        if running is not None:
            return running if pays(running.workers(), CERTIFY_WARMUP_S) else Executor()
        w = cores or os.cpu_count() or 1
        return resolve_executor(w) if pays(w, CERTIFY_WARMUP_S + AUTO_OVERHEAD_S) else Executor()
    if isinstance(spec, int) and not pays(spec, CERTIFY_WARMUP_S):
        # decided on the count alone: resolving would wait here for the LocalCluster that `prestart`
        # is starting in the background (≈ 2 s of a 16-subsystem run) while this core could certify
        return Executor()
    # a worker count, a scheduler or a Client: started / connected for the synthesis anyway
    ex = resolve_executor(spec)
    return ex if pays(ex.workers(), CERTIFY_WARMUP_S) else Executor()


def _running_local() -> DaskExecutor | None:
    """The LocalCluster this process started and still runs (the largest), if any."""
    live = [ex for ex in _LOCAL.values() if ex.client.status == "running"]
    return max(live, key=lambda ex: ex.workers(), default=None)


# executor='auto' (the CLI's default): a LocalCluster only when it pays for itself.  Measured on the
# 2-core machine: starting 2 workers and importing the abstraction stack on them takes ≈ 6 s, closing
# ≈ 1.5 s; abstraction + synthesis run at ≈ 0.5–0.8 M (state, input) pairs/s per core.  So the
# estimate below is optimistic about serial speed and charges 10 s of overhead: the cluster is
# started only when the predicted saving exceeds that (e.g. never for `make demo`'s 3 subsystems).
AUTO_PAIRS_PER_S = 1.0e6
AUTO_OVERHEAD_S = 10.0


def auto_workers(jobs: list[Job], cores: int | None = None) -> int:
    """Worker count for ``executor='auto'``: 1 (serial) unless N workers save more than the overhead."""

    cores = cores or os.cpu_count() or 1
    w = min(cores, len(jobs))
    if w < 2:
        return 1
    work = [j.pairs / AUTO_PAIRS_PER_S for j in jobs]
    serial = sum(work)
    parallel = max(serial / w, max(work))
    return w if serial - parallel > AUTO_OVERHEAD_S else 1


def choose_executor(spec, jobs: list[Job]) -> Executor:
    """:func:`resolve_executor`, with ``'auto'`` decided on the jobs' predicted work."""
    if spec == "auto":
        running = _running_local()   # started for certification: its start-up is paid
        if running is not None and jobs:
            return running
        return resolve_executor(auto_workers(jobs))
    if not jobs and not stays_here(spec):
        return Executor()  # nothing to run (all cached): start no cluster
    return resolve_executor(spec)


def check_executor(spec) -> None:
    """Refuse a bad choice before any work (one line naming the value and what is allowed)."""
    if spec is None or (isinstance(spec, str) and spec in ("serial", "auto")):
        return
    if isinstance(spec, bool) or (isinstance(spec, int) and spec < 1):
        raise ExecutorError(f"executor = {spec!r}: give None/'serial', 'auto', a worker count >= 1, a scheduler "
                            "address such as 'tcp://127.0.0.1:8786', or a distributed.Client")
    if isinstance(spec, int):
        return
    if isinstance(spec, str):
        if "://" not in spec and ":" not in spec:
            raise ExecutorError(f"executor = {spec!r}: not a scheduler address — expected e.g. "
                                "'tcp://127.0.0.1:8786' (or 'serial', 'auto', or a worker count)")
        port = spec.rsplit(":", 1)[1].split("/")[0]
        if port.isdigit() and not 1 <= int(port) <= 65535:   # refused at once, not after a connect timeout
            raise ExecutorError(f"executor = {spec!r}: port {port} is not a TCP port (1–65535) — e.g. "
                                "'tcp://127.0.0.1:8786', the address `dask scheduler` prints")
        return
    if type(spec).__name__ == "Client" and type(spec).__module__.startswith("distributed"):
        return
    raise ExecutorError(f"executor = {spec!r}: give None/'serial', a worker count, a scheduler address or a "
                        "distributed.Client")


def resolve_executor(spec, *, connect_timeout: float = 10.0) -> Executor:
    """The :class:`Executor` for ``spec`` (see the module docstring); an address must answer within
    ``connect_timeout`` seconds."""
    check_executor(spec)
    if stays_here(spec):
        return Executor()
    if isinstance(spec, int):
        return _local_cluster(spec)
    if isinstance(spec, str):
        from distributed import Client

        ex = _REMOTE.get(spec)
        if ex is not None and ex.client.status == "running":
            return ex
        try:
            client = Client(spec, timeout=f"{connect_timeout}s", set_as_default=False)
        except (OSError, TimeoutError) as exc:
            raise ExecutorError(f"scheduler address {spec!r}: cannot reach the scheduler ({type(exc).__name__}: "
                                f"{str(exc).splitlines()[0] if str(exc) else 'timeout'}) — start one with "
                                "`dask scheduler` and give its address") from None
        ex = _REMOTE[spec] = DaskExecutor(client, f"scheduler {spec}", owned=True)
        return ex
    return DaskExecutor(spec, f"client {getattr(spec, 'scheduler', None) and spec.scheduler.address}")

