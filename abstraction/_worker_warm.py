"""Preloaded by the workers of dbsynth's own LocalCluster (``abstraction.executor._local_cluster``).

``dask_setup`` runs in each worker process as it starts, before it registers with the scheduler:

* it lowers the worker's CPU priority (``WORKER_NICE``): the cluster is started in the background
  while this machine's client process certifies and tunes on one core (``executor.prestart``), and
  the workers' start-up must take the idle cores, not that one.  During a map the client mostly waits,
  so the niced workers then run at full speed;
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
    import abstraction.closedloop  # noqa: F401
    import abstraction.verification  # noqa: F401
