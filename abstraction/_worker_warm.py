"""Preloaded by the workers of dbsynth's own LocalCluster (``abstraction.executor._local_cluster``).

``dask_setup`` runs in each worker process as it starts, before it registers with the scheduler:

* it lowers the worker's CPU priority (``WORKER_NICE``): the cluster is started in the background
  while this machine's client process certifies and tunes on one core (``executor.prestart``), and
  the workers' start-up must take the idle cores, not that one.  During a map the client mostly waits,
  so the niced workers then run at full speed;
* it ignores SIGINT: a terminal's Ctrl-C reaches every process of its group, these workers too, and
  each printed a ``KeyboardInterrupt`` traceback (and the scheduler its "Removing worker" errors) over
  the client's one line — the client stops them itself as it cleans up;
* it imports what every synthesis task imports (the abstraction and static-check stack, numpy, scipy,
  CasADi, numba), so that the first task of each worker does not pay it.
"""

from __future__ import annotations

import os

WORKER_NICE = 5
NICE_ENV = "DBSYNTH_WORKER_NICE"   # the absolute nice value the client asks for (executor._worker_environ)


def dask_setup(worker) -> None:  # noqa: ARG001 - the preload protocol passes the worker
    # absolute, not relative: a worker spawned by the client's niced start-up thread (executor.prestart)
    # is there already, and must not be niced twice
    try:
        now = os.nice(0)
        target = int(os.environ.get(NICE_ENV, now + WORKER_NICE))
        if target > now:
            os.nice(target - now)
    except (OSError, ValueError):  # pragma: no cover - not permitted: run at the priority it has
        pass
    try:
        import signal

        signal.signal(signal.SIGINT, signal.SIG_IGN)
    except ValueError:  # pragma: no cover - not the worker's main thread: the default stays
        pass
    import abstraction.closedloop  # noqa: F401
    import abstraction.verification  # noqa: F401
