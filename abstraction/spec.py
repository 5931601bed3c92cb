"""Abstract specifications on a grid (paper Sec. VI-A): concrete sets deflated by ε and χτ/2.

The real state q is related to its abstract state q̂ by V(q, q̂) ≤ αε, hence ‖q − q̂‖∞ ≤ ε.  Between
samples the trajectory stays within χτ/2 of one of the two sample points (‖ẋ‖∞ ≤ χ, the envelope of
eq. (27)).  So:

* ``target`` (reached at a sample instant, which is a point of the continuous trajectory): grid points
  whose ε-ball lies in R;
* ``safe`` (must hold on dense time): grid points whose (ε + χτ/2)-ball lies in B ∩ X'.

An empty abstract set is an error that names the set — never a silent empty controller.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from designer.errors import UserError
from designer.spec import BoxSet, ReachAvoid, Set

from .grid import Grid

__all__ = ["AbstractSpec", "abstract_spec", "cell_mask", "EmptySpecError"]


class EmptySpecError(UserError, ValueError):
    """A deflated set has no grid point."""


def cell_mask(grid: Grid, s: Set, *, mode: str, radius=0.0, chunk: int = 1 << 20) -> np.ndarray:
    """Flat bool mask over ``grid``: ``mode='inside'`` (ball of ``radius`` ⊆ s) or ``'touch'`` (∩ s ≠ ∅)."""
    if hasattr(grid, "axis_points"):  # a tensor grid: separable sets need no point array
        m = s.ball_mask_on_axes([grid.axis_points(k) for k in range(grid.dim)], radius, mode == "inside")
        if m is not None:
            return m.reshape(-1)  # C order = the grid's flat order (np.unravel_index)
    out = np.empty(grid.size, bool)
    for a in range(0, grid.size, chunk):
        pts = grid.points(np.arange(a, min(a + chunk, grid.size)))
        out[a:a + pts.shape[0]] = s.contains_ball(pts, radius) if mode == "inside" else s.intersects_ball(pts, radius)
    return out


@dataclass(frozen=True, eq=False)
class AbstractSpec:
    """Flat masks of the abstract target and safe set, with the deflation radii used."""

    target: np.ndarray
    safe: np.ndarray
    target_radius: np.ndarray
    safe_radius: np.ndarray


def abstract_spec(grid: Grid, spec: ReachAvoid, *, epsilon, chi_tau_half=0.0, name: str = "") -> AbstractSpec:
    """Deflate ``spec`` for the relation (``epsilon``, per axis or scalar) and the envelope ``χτ/2``."""
    eps = np.broadcast_to(np.asarray(epsilon, float), (grid.dim,))
    env = np.broadcast_to(np.asarray(chi_tau_half, float), (grid.dim,))
    box = BoxSet(grid.lower, grid.upper)
    target = cell_mask(grid, spec.target, mode="inside", radius=eps)
    safe = cell_mask(grid, spec.safe & box, mode="inside", radius=eps + env)
    who = f"subsystem {name!r}: " if name else ""
    if not target.any():
        raise EmptySpecError(f"{who}the target {spec.target!r} deflated by ε = {eps.max():.4g} contains no grid "
                             "point — reduce epsilon or eta, or enlarge the target")
    if not safe.any():
        raise EmptySpecError(f"{who}the safe set deflated by ε + χτ/2 = {(eps + env).max():.4g} is empty — reduce "
                             "epsilon or tau")
    if not (target & safe).any():
        raise EmptySpecError(f"{who}the deflated target and safe set do not overlap — reduce epsilon or tau")
    return AbstractSpec(target, safe, eps, eps + env)
