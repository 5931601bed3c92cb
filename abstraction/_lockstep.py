"""Forked processes that run one computation in lock step (the closed loop's groups, :func:`simulate`).

Why fork and not Dask: every process needs the whole closed-loop state (controllers, abstractions,
the integrator's operators — hundreds of MiB), which a fork shares copy-on-write; and the processes
meet once per sampling period (a barrier), ~200 times in a run, which a pipe does in microseconds —
plus the time to wake a core the hypervisor descheduled meanwhile (1–7 ms a barrier on the 2-core VM,
which is why the closed loop double-buffers its exchanged arrays to need one barrier a period, not two).

The protocol, over one ``multiprocessing.Pipe`` per child: a child sends ``b"."`` at each ``sync()``
and waits for the lead's ``b"."``; at the end it sends one pickled ``("ok", result)`` or ``("error",
exception, traceback text)``.  A child that dies closes its pipe: the lead's next read is an EOF, a
:class:`PartLost` naming its wait status.  The lead's own exception or interrupt kills the children
(``finally``), and a child dies with the lead (``PR_SET_PDEATHSIG``).
"""

from __future__ import annotations

import os
import pickle
import signal
import traceback
from typing import TYPE_CHECKING, Any, Callable

if TYPE_CHECKING:
    import numpy as np

__all__ = ["run_lockstep", "child_setup", "shared_array", "PartLost"]


class PartLost(RuntimeError):
    """A child part ended without its result (killed: the OOM killer, a user's ``kill``); the caller may
    redo the work in one process (:func:`abstraction.closedloop.simulate` does)."""

_SYNC = b"."


def before_fork() -> None:
    """In this process, before each fork: a LocalCluster being stopped in the background
    (:func:`abstraction.executor.close_local`) is waited for, so that a child never starts while its
    workers still hold their memory, nor copies that thread mid-shutdown."""
    import sys

    executor = sys.modules.get("abstraction.executor")   # not loaded: no cluster was ever started
    if executor is not None:
        executor.finish_closing()


def child_setup() -> None:
    """In a forked child: die with the parent, leave interrupts to it (the parent's ``finally`` ends
    us), print no warnings on its terminal."""
    try:
        import ctypes

        ctypes.CDLL(None).prctl(1, signal.SIGKILL)   # PR_SET_PDEATHSIG
    except Exception:  # noqa: BLE001 - not Linux: the parent still kills and reaps it
        pass
    for sig in (signal.SIGINT, getattr(signal, "SIGUSR1", None)):
        if sig is not None:
            signal.signal(sig, signal.SIG_IGN)
    import warnings

    warnings.simplefilter("ignore")


def shared_array(shape: tuple, dtype) -> "np.ndarray":
    """A zeroed array on anonymous shared pages: writes before or after a fork are seen by both sides."""
    import mmap

    import numpy as np

    dtype = np.dtype(dtype)
    size = int(np.prod(shape)) * dtype.itemsize
    buf = mmap.mmap(-1, max(size, 1))          # MAP_SHARED | MAP_ANONYMOUS
    return np.frombuffer(buf, dtype, count=int(np.prod(shape))).reshape(shape)


def _receive(conn, pid: int) -> bytes:
    try:
        return conn.recv_bytes()
    except (EOFError, OSError):
        try:
            _, status = os.waitpid(pid, 0)
            how = (f"was killed by {signal.Signals(os.WTERMSIG(status)).name}" if os.WIFSIGNALED(status)
                   else f"exited with code {os.WEXITSTATUS(status)}")
        except (ChildProcessError, OSError):
            how = "ended"
        raise PartLost(f"a closed-loop simulation process {how} before its end") from None


def _terminal(msg: bytes):
    """A child's last message: its result, or its exception raised here."""
    kind, *rest = pickle.loads(msg)
    if kind == "ok":
        return rest[0]
    exc, tb = rest
    if isinstance(exc, BaseException):
        raise exc
    raise RuntimeError(f"a closed-loop simulation process failed:\n{tb}")


def run_lockstep(parts: int, body: Callable[[int, Callable[[], None]], Any]) -> list:
    """``body(p, sync)`` for ``p = 0 … parts − 1``: part 0 in this process, the others in forked
    children; every part must call ``sync()`` equally often (a barrier across all parts).  Returns the
    parts' results in order; a child's exception is raised here."""
    if parts <= 1:
        return [body(0, lambda: None)]
    if not hasattr(os, "fork"):   # pragma: no cover - callers ask for one part there (closedloop._sim_parts)
        raise RuntimeError(f"run_lockstep({parts}): needs os.fork; run one part")
    from multiprocessing import Pipe

    conns: list = []
    pids: list[int] = []
    before_fork()
    try:
        for p in range(1, parts):
            here, there = Pipe()
            pid = os.fork()
            if pid == 0:   # the child: its part, its result, leave without this process's exit code
                code = 1
                try:
                    here.close()
                    for c in conns:
                        c.close()
                    child_setup()

                    def sync(there=there):   # this child's end (bound now: the loop goes on in the lead)
                        there.send_bytes(_SYNC)
                        if there.recv_bytes() != _SYNC:   # pragma: no cover - the lead sends nothing else
                            raise RuntimeError("lock-step protocol broken")

                    try:
                        out = ("ok", body(p, sync))
                    except BaseException as exc:  # noqa: BLE001 - reported to the lead, raised there
                        out = ("error", exc, traceback.format_exc())
                    try:
                        data = pickle.dumps(out)
                    except Exception:  # noqa: BLE001 - an exception that does not pickle: its text
                        data = pickle.dumps(("error", None, out[-1] if out[0] == "error" else traceback.format_exc()))
                    there.send_bytes(data)
                    code = 0
                finally:
                    os._exit(code)
            there.close()
            conns.append(here)
            pids.append(pid)

        def sync():
            for c, pid in zip(conns, pids):
                msg = _receive(c, pid)
                if msg != _SYNC:
                    _terminal(msg)   # a child that failed raises here; one that ended early:
                    raise RuntimeError("a closed-loop simulation process ended before its end (its part "
                                       "called sync() fewer times)")
            for c in conns:
                c.send_bytes(_SYNC)

        results = [body(0, sync)]
        for c, pid in zip(conns, pids):
            msg = _receive(c, pid)
            if msg == _SYNC:   # pragma: no cover - a part that syncs more often than the lead
                raise RuntimeError("lock-step parts disagree on the number of sync() calls")
            results.append(_terminal(msg))
        return results
    finally:
        for c in conns:
            c.close()
        for pid in pids:   # done (exited: reap it) or interrupted (nothing of ours keeps running)
            try:
                done, _ = os.waitpid(pid, os.WNOHANG)
                if not done:
                    os.kill(pid, signal.SIGKILL)
                    os.waitpid(pid, 0)
            except (ChildProcessError, OSError):
                pass

