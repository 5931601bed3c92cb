"""Models for tests/abstraction/test_memory.py, loaded by benchmarks/memory.py as ``path.py:function``."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/models.py

from designer import BoxSet, Network, ReachAvoid  # noqa: E402


def pendula():
    """The damped pendulum driven by a nonlinear neighbour (nonlinear posts and tubes)."""
    from models import pendulum_network
    net0 = pendulum_network(coupling=0.05)
    specs = {"pend": ReachAvoid(BoxSet([0.2, -0.5], [0.8, 0.5]), BoxSet([-1, -1.5], [1, 1.5])),
             "drv": ReachAvoid(BoxSet([-0.5, -0.5], [0.5, 0.5]), BoxSet([-1, -1], [1, 1]))}
    return Network(net0.systems, net0.couplings, specs)

