"""The heterogeneous ring of benchmarks/heterogeneous.py, designed once per test process (small and fast)."""

from __future__ import annotations

import functools
import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
BENCH = ROOT / "benchmarks" / "heterogeneous.py"


@functools.lru_cache(maxsize=None)
def bench():
    spec = importlib.util.spec_from_file_location("dbsynth_bench_heterogeneous", BENCH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@functools.lru_cache(maxsize=None)
def designed(K: int = 3, shift: tuple = ()):
    """(network, design) of K distinct subsystems; ``shift=((k, dx),)`` moves subsystem k's target."""
    from designer.certify import certify
    from designer.tuning import TuningOptions, tune

    b = bench()
    net = b.network(K, shift=dict(shift))
    return net, tune(certify(net), options=TuningOptions(**b.TUNING))


def keys(ctrls) -> list[tuple[str, str, str]]:
    """(name, abstraction key, controller key) of every distinct subsystem, in row order."""
    return [(loc.name, loc.abstraction.key, loc.controller.key) for loc in ctrls.distinct]
