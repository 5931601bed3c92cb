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


def dask_setup(worker) -> None:  # noqa: ARG001 - the preload protocol passes the worker
    try:
        os.nice(WORKER_NICE)
    except OSError:  # pragma: no cover - not permitted: run at the normal priority
        pass
    import abstraction.closedloop  # noqa: F401
    import abstraction.verification  # noqa: F401
