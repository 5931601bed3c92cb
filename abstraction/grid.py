"""Uniform grids ``[A]_{2η}`` (paper Sec. IV-B) and index ↔ point maps.

Grid points are the integer multiples of the spacing ``2η_k`` that lie in the box (the paper's
definition, and the vehicle benchmark's); every point of the box is within η (∞-norm) of a grid point
provided the box's ends are within η of the outermost points — :meth:`Grid.covers` checks it.  Each
point is the centre of the cell ``point ± η``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from designer.errors import UserError
from designer.model import GRID_TOL, grid_index_range, spanning_counts

__all__ = ["Grid", "SizeError"]

_TOL = GRID_TOL


class SizeError(UserError, MemoryError):
    """An abstraction would not fit the memory budget; the message gives the predicted figure."""


@dataclass(frozen=True, eq=False)
class Grid:
    """Grid of a box with cell radius ``eta`` (spacing ``2·eta``) per axis.

    ``first``: coordinates of the grid point of index 0 per axis; ``shape``: points per axis.
    Flat indices are C-order (row-major) over ``shape``.
    """

    lower: np.ndarray
    upper: np.ndarray
    eta: np.ndarray
    first: np.ndarray
    shape: tuple[int, ...]

    @classmethod
    def from_box(cls, lower, upper, eta) -> "Grid":
        lo = np.asarray(lower, float).reshape(-1)
        hi = np.asarray(upper, float).reshape(-1)
        eta = np.broadcast_to(np.asarray(eta, float), lo.shape).copy()
        if np.any(eta <= 0) or not np.all(np.isfinite(eta)):
            raise ValueError(f"grid: eta must be positive and finite on every axis, got {eta}")
        h = 2 * eta
        k0, k1 = grid_index_range(lo, hi, eta)
        if np.any(k1 < k0):
            ax = int(np.argmax(k1 < k0))
            raise ValueError(
                f"grid: no multiple of the spacing 2η={h[ax]:g} lies in [{lo[ax]:g}, {hi[ax]:g}] on axis {ax}; "
                "choose a smaller eta"
            )
        shape = tuple(int(v) for v in (k1 - k0 + 1))
        return cls(lo, hi, eta, k0 * h, shape)

    @classmethod
    def spanning(cls, lower, upper, radius) -> "Grid":
        """The uniform grid from ``lower`` to ``upper`` with both bounds as grid points and covering
        radius (its ``eta``) at most ``radius`` per axis — the input grids, so that every input
        bound is usable (:func:`designer.model.spanning_counts` gives the counts)."""
        lo = np.asarray(lower, float).reshape(-1)
        hi = np.asarray(upper, float).reshape(-1)
        r = np.broadcast_to(np.asarray(radius, float), lo.shape).copy()
        if np.any(r <= 0) or not np.all(np.isfinite(r)):
            raise ValueError(f"grid: the covering radius must be positive and finite on every axis, got {r}")
        k = spanning_counts(lo, hi, r)
        eta = np.where(k > 1, (hi - lo) / (2 * np.maximum(k - 1, 1)), r)
        return cls(lo, hi, eta, lo.copy(), tuple(int(v) for v in k))

    # -- sizes -------------------------------------------------------------------------------------
    @property
    def dim(self) -> int:
        return len(self.shape)

    @property
    def size(self) -> int:
        return int(np.prod(self.shape, dtype=np.int64))

    @property
    def spacing(self) -> np.ndarray:
        return 2 * self.eta

    @property
    def last(self) -> np.ndarray:
        return self.first + self.spacing * (np.array(self.shape) - 1)

    def covers(self) -> bool:
        """Every point of [lower, upper] is within η of a grid point."""
        lo_ok = np.all(self.first - self.eta <= self.lower + _TOL)
        return bool(lo_ok and np.all(self.last + self.eta >= self.upper - _TOL))

    # -- maps --------------------------------------------------------------------------------------
    def points(self, flat=None) -> np.ndarray:
        """Coordinates of flat indices (default: all), shape ``(k, dim)``."""
        if flat is None:
            flat = np.arange(self.size)
        multi = np.stack(np.unravel_index(np.asarray(flat), self.shape), axis=-1)
        return self.first + self.spacing * multi

    def axis_points(self, k: int) -> np.ndarray:
        return self.first[k] + self.spacing[k] * np.arange(self.shape[k])

    def multi_index(self, flat) -> np.ndarray:
        return np.stack(np.unravel_index(np.asarray(flat), self.shape), axis=-1)

    def flat_index(self, multi) -> np.ndarray:
        return np.ravel_multi_index(tuple(np.asarray(multi).T), self.shape)

    def nearest(self, x) -> np.ndarray:
        """Multi-index of the nearest grid point (clipped to the grid), shape ``(k, dim)``."""
        x = np.atleast_2d(np.asarray(x, float))
        m = np.rint((x - self.first) / self.spacing).astype(np.int64)
        return np.clip(m, 0, np.array(self.shape) - 1)

    def __repr__(self) -> str:
        return f"Grid({'×'.join(map(str, self.shape))} = {self.size} points, η={np.round(self.eta, 6).tolist()})"
