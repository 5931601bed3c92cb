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

__all__ = ["Grid", "FiniteInputs", "SizeError"]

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

    @classmethod
    def finite(cls, points) -> "FiniteInputs":
        """The finite input set of exactly these ``(K, m)`` points (:class:`FiniteInputs`)."""
        return FiniteInputs(points)

    @classmethod
    def for_inputs(cls, system, omega) -> "Grid | FiniteInputs":
        """The abstraction's input set of ``system``: its finite ``inputs`` (modes) when it has them
        (ω is then unused, the tuner sets it to 0), else the lattice of U' spanning both bounds with
        covering radius ≤ ``omega`` — the one place closed loop, memory plan and benchmarks choose it."""
        if getattr(system, "inputs", None) is not None:
            return FiniteInputs(system.inputs)
        return cls.spanning(system.U.lower, system.U.upper, omega)

    def describe(self) -> dict:
        """JSON-able record of the grid (saved with an abstraction's params)."""
        return {"lower": self.lower.tolist(), "upper": self.upper.tolist(), "first": self.first.tolist(),
                "shape": list(self.shape)}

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


@dataclass(frozen=True, eq=False)
class FiniteInputs:
    """A finite input set (modes): exactly the ``(K, m)`` points given, nothing in between.

    It has the interface the abstraction, synthesis and closed loop use of an input :class:`Grid`:
    flat index k ↔ ``points[k]`` (in the given order), ``size`` K, ``dim`` m, ``lower``/``upper`` the
    points' box hull and ``eta`` = 0 (ω = 0: the closed loop applies the abstract input itself, which
    *is* a real input, so there is no input mismatch; ``designer.tuning``).  ``shape`` is ``(K,)``: the
    flat index is the only index, so ``len(shape)`` may differ from ``dim``.
    """

    pts: np.ndarray

    def __post_init__(self) -> None:
        P = np.array(self.pts, dtype=float)
        if P.ndim == 1:
            P = P[:, None]
        if P.ndim != 2 or P.shape[0] == 0 or not np.all(np.isfinite(P)):
            raise ValueError(f"FiniteInputs: expected a non-empty finite (K, m) array, got shape {P.shape}")
        if np.unique(P, axis=0).shape[0] != P.shape[0]:
            raise ValueError("FiniteInputs: the points must be distinct")
        P.setflags(write=False)
        object.__setattr__(self, "pts", P)

    @property
    def lower(self) -> np.ndarray:
        return self.pts.min(axis=0)

    @property
    def upper(self) -> np.ndarray:
        return self.pts.max(axis=0)

    @property
    def eta(self) -> np.ndarray:
        return np.zeros(self.dim)

    @property
    def spacing(self) -> np.ndarray:
        return np.zeros(self.dim)

    @property
    def first(self) -> np.ndarray:
        return self.pts[0].copy()

    @property
    def shape(self) -> tuple[int]:
        return (int(self.pts.shape[0]),)

    @property
    def dim(self) -> int:
        return int(self.pts.shape[1])

    @property
    def size(self) -> int:
        return int(self.pts.shape[0])

    def covers(self) -> bool:
        """Every input of the set is one of the points (trivially)."""
        return True

    def points(self, flat=None) -> np.ndarray:
        """Coordinates of flat indices (default: all), shape ``(k, dim)``."""
        if flat is None:
            return self.pts.copy()
        return self.pts[np.asarray(flat, np.int64)]

    def multi_index(self, flat) -> np.ndarray:
        return np.asarray(flat, np.int64)[..., None]

    def flat_index(self, multi) -> np.ndarray:
        return np.asarray(multi, np.int64).reshape(-1)

    def nearest(self, u) -> np.ndarray:
        """Index ``(k, 1)`` of the nearest point (∞-norm; the first on ties) of each row of ``u``."""
        u = np.atleast_2d(np.asarray(u, float))
        d = np.max(np.abs(u[:, None, :] - self.pts[None]), axis=-1)
        return np.argmin(d, axis=1)[:, None]

    def describe(self) -> dict:
        """JSON-able record (saved with an abstraction's params): the points themselves."""
        return {"lower": self.lower.tolist(), "upper": self.upper.tolist(), "points": self.pts.tolist(),
                "shape": list(self.shape), "finite": True}

    def __repr__(self) -> str:
        return f"FiniteInputs({self.size} points: {np.round(self.pts, 6).tolist()})"
