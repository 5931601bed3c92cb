r"""Sets and per-component specifications (paper Sec. VI, eq. (26)).

Every set answers two questions about whole ∞-balls ``B(x, r) = {y : |y_k − x_k| ≤ r_k}``:

* ``contains_ball(x, r)`` — *under*-approximates "B(x, r) ⊆ S" (never says yes wrongly);
* ``intersects_ball(x, r)`` — *over*-approximates "B(x, r) ∩ S ≠ ∅" (never says no wrongly).

Both are exact for boxes and polytopes' ``contains_ball`` and ellipsoids' ``contains_ball`` (a convex
set contains a box iff it contains its vertices); Boolean combinations stay on the sound side
(complement swaps the two, union/intersection combine them).  With r = 0 they are point membership.
Deflating a set by r is ``contains_ball(·, r)``; a grid cell is the ball of radius η around its
centre, so the same two calls serve points, cells and deflated sets.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import UserError

__all__ = ["max_inradius", "SpecError", "Spec", "Set", "BoxSet", "Ellipsoid", "Polytope", "Complement",
           "Intersection", "Union", "ReachAvoid"]


class SpecError(UserError, ValueError):
    """A malformed set or specification; the message names the spec and the fix."""


def _pts(x) -> np.ndarray:
    return np.atleast_2d(np.asarray(x, float))


def _radii(r, x: np.ndarray) -> np.ndarray:
    """Radii as rows matching the points ``x (k, n)``: scalar, per axis ``(n,)`` or per row ``(k, n)``."""
    return np.broadcast_to(np.asarray(r, float), x.shape)


class Set:
    """Base class; combine with ``~`` (complement), ``&`` (intersection), ``|`` (union)."""

    dim: int

    def contains_ball(self, x, r=0.0) -> np.ndarray:  # pragma: no cover - interface
        raise NotImplementedError

    def intersects_ball(self, x, r=0.0) -> np.ndarray:  # pragma: no cover - interface
        raise NotImplementedError

    def centres(self) -> np.ndarray:
        """Candidate centres of inscribed balls, shape ``(k, dim)`` (the set's own centres; may be empty).

        :func:`max_inradius` tries them beside its grid, so a set far smaller than the grid spacing
        (a 2e-4-wide target in a 6-wide X') is still found.
        """
        return np.zeros((0, self.dim))

    def contains(self, x) -> np.ndarray:
        return self.contains_ball(x, 0.0)

    def __invert__(self) -> "Set":
        return Complement(self)

    def __and__(self, other: "Set") -> "Set":
        return Intersection((self, other))

    def __or__(self, other: "Set") -> "Set":
        return Union((self, other))

    def inradius(self, hint) -> float:
        """Largest r (∞-norm) with ``contains_ball(hint, r)`` for the given hint point (bisection)."""
        hint = np.asarray(hint, float).reshape(1, -1)
        if not self.contains_ball(hint, 0.0)[0]:
            return 0.0
        lo, hi = 0.0, 1.0
        while self.contains_ball(hint, hi)[0] and hi < 1e9:
            lo, hi = hi, 2 * hi
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if self.contains_ball(hint, mid)[0] else (lo, mid)
        return lo


@dataclass(frozen=True, eq=False)
class BoxSet(Set):
    lower: np.ndarray
    upper: np.ndarray

    def __post_init__(self):
        object.__setattr__(self, "lower", np.asarray(self.lower, float).reshape(-1))
        object.__setattr__(self, "upper", np.asarray(self.upper, float).reshape(-1))
        if np.any(self.lower > self.upper):
            raise SpecError(f"BoxSet: lower {self.lower} exceeds upper {self.upper}")

    @property
    def dim(self):
        return self.lower.size

    def contains_ball(self, x, r=0.0):
        x = _pts(x)
        return np.all((x - r >= self.lower) & (x + r <= self.upper), axis=1)

    def intersects_ball(self, x, r=0.0):
        x = _pts(x)
        return np.all((x + r >= self.lower) & (x - r <= self.upper), axis=1)

    def inradius(self, hint=None):
        return float(0.5 * np.min(self.upper - self.lower))

    def centres(self) -> np.ndarray:
        return (0.5 * (self.lower + self.upper))[None]

    def __repr__(self):
        return "Box(" + " × ".join(f"[{a:g},{b:g}]" for a, b in zip(self.lower, self.upper)) + ")"


@dataclass(frozen=True, eq=False)
class Ellipsoid(Set):
    """``{x : (x − c)ᵀ Q (x − c) ≤ 1}``, Q ≻ 0."""

    center: np.ndarray
    Q: np.ndarray

    def __post_init__(self):
        object.__setattr__(self, "center", np.asarray(self.center, float).reshape(-1))
        Q = np.atleast_2d(np.asarray(self.Q, float))
        if Q.shape != (self.center.size,) * 2 or np.linalg.eigvalsh(0.5 * (Q + Q.T))[0] <= 0:
            raise SpecError("Ellipsoid: Q must be a positive definite matrix matching the centre")
        object.__setattr__(self, "Q", 0.5 * (Q + Q.T))

    @classmethod
    def ball(cls, center, radius: float) -> "Ellipsoid":
        c = np.asarray(center, float)
        return cls(c, np.eye(c.size) / radius**2)

    @property
    def dim(self):
        return self.center.size

    def _q(self, y):
        d = y - self.center
        return np.einsum("...i,ij,...j->...", d, self.Q, d)

    def contains_ball(self, x, r=0.0):
        x = _pts(x)
        r = _radii(r, x)
        n = self.dim
        bits = (np.arange(2**n)[:, None] >> np.arange(n)) & 1
        V = np.where(bits == 1, 1.0, -1.0)[None] * r[:, None, :]  # (k, 2^n, n) vertex offsets
        return np.all(self._q(x[:, None, :] + V) <= 1.0, axis=1)

    def intersects_ball(self, x, r=0.0):
        x = _pts(x)
        r = _radii(r, x)
        nearest = np.clip(self.center, x - r, x + r)  # point of the ball nearest to the centre
        lmin = np.linalg.eigvalsh(self.Q)[0]
        # necessary for intersection: every y in the ball has (y−c)ᵀQ(y−c) ≥ λ_min(Q)‖nearest − c‖²
        return lmin * np.sum((nearest - self.center) ** 2, axis=1) <= 1.0

    def inradius(self, hint=None):
        return super().inradius(self.center if hint is None else hint)

    def centres(self) -> np.ndarray:
        return self.center[None]

    def __repr__(self):
        return f"Ellipsoid(c={np.round(self.center, 4).tolist()})"


@dataclass(frozen=True, eq=False)
class Polytope(Set):
    """``{x : A x ≤ b}``."""

    A: np.ndarray
    b: np.ndarray

    def __post_init__(self):
        object.__setattr__(self, "A", np.atleast_2d(np.asarray(self.A, float)))
        object.__setattr__(self, "b", np.asarray(self.b, float).reshape(-1))
        if self.A.shape[0] != self.b.size:
            raise SpecError(f"Polytope: A has {self.A.shape[0]} rows but b has {self.b.size}")

    @property
    def dim(self):
        return self.A.shape[1]

    def contains_ball(self, x, r=0.0):
        x = _pts(x)
        return np.all(x @ self.A.T + _radii(r, x) @ np.abs(self.A).T <= self.b, axis=1)

    def intersects_ball(self, x, r=0.0):
        x = _pts(x)
        return np.all(x @ self.A.T - _radii(r, x) @ np.abs(self.A).T <= self.b, axis=1)

    def centres(self) -> np.ndarray:
        """The ∞-Chebyshev centre: max r s.t. A c + r·|A|·1 ≤ b (an LP; empty if none or unbounded)."""
        from scipy.optimize import linprog

        d = self.dim
        cost = np.zeros(d + 1)
        cost[-1] = -1.0
        A = np.hstack([self.A, np.abs(self.A).sum(axis=1, keepdims=True)])
        res = linprog(cost, A_ub=A, b_ub=self.b, bounds=[(None, None)] * d + [(0, None)], method="highs")
        return res.x[None, :d] if res.status == 0 else np.zeros((0, d))


@dataclass(frozen=True, eq=False)
class Complement(Set):
    inner: Set

    @property
    def dim(self):
        return self.inner.dim

    def contains_ball(self, x, r=0.0):
        return ~self.inner.intersects_ball(x, r)

    def intersects_ball(self, x, r=0.0):
        return ~self.inner.contains_ball(x, r)

    def __repr__(self):
        return f"¬{self.inner!r}"


@dataclass(frozen=True, eq=False)
class Intersection(Set):
    parts: tuple

    @property
    def dim(self):
        return self.parts[0].dim

    def contains_ball(self, x, r=0.0):
        return np.logical_and.reduce([p.contains_ball(x, r) for p in self.parts])

    def intersects_ball(self, x, r=0.0):
        return np.logical_and.reduce([p.intersects_ball(x, r) for p in self.parts])

    def _flat(self) -> list:
        out = []
        for p in self.parts:
            out += p._flat() if isinstance(p, Intersection) else [p]
        return out

    def centres(self) -> np.ndarray:
        parts = self._flat()
        cs = [p.centres() for p in parts]
        boxes = [p for p in parts if isinstance(p, BoxSet)]
        if boxes:  # the centre of the boxes' common part, e.g. a target box clipped by X'
            lo = np.max([b.lower for b in boxes], axis=0)
            hi = np.min([b.upper for b in boxes], axis=0)
            if np.all(lo <= hi):
                cs.append((0.5 * (lo + hi))[None])
        return np.vstack(cs) if cs else np.zeros((0, self.dim))

    def __repr__(self):
        return " ∩ ".join(repr(p) for p in self.parts)


@dataclass(frozen=True, eq=False)
class Union(Set):
    parts: tuple

    @property
    def dim(self):
        return self.parts[0].dim

    def contains_ball(self, x, r=0.0):
        return np.logical_or.reduce([p.contains_ball(x, r) for p in self.parts])

    def intersects_ball(self, x, r=0.0):
        return np.logical_or.reduce([p.intersects_ball(x, r) for p in self.parts])

    def centres(self) -> np.ndarray:
        return np.vstack([p.centres() for p in self.parts])

    def __repr__(self):
        return " ∪ ".join(repr(p) for p in self.parts)


def max_inradius(s: Set, lower, upper, *, resolution: int = 64, iters: int = 40) -> tuple[float, np.ndarray]:
    """A certified inner radius of ``s`` in the box [lower, upper]: the largest r (and a centre c) found
    with ``contains_ball(c, r)`` over a grid of candidate centres (vectorized bisection).

    Because ``contains_ball`` never says yes wrongly, the returned ball really lies in ``s``; the
    true inradius may be slightly larger (grid resolution).  The set's own centres
    (:meth:`Set.centres`) are candidates too, so sets narrower than the grid spacing are found.
    """
    lo_b, hi_b = np.asarray(lower, float), np.asarray(upper, float)
    d = lo_b.size
    k = max(2, min(resolution, int(round(65536 ** (1 / d)))))
    axes = [np.linspace(a, b, k) for a, b in zip(lo_b, hi_b)]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, d)
    extra = s.centres()
    if extra.size:
        pts = np.vstack([np.clip(extra, lo_b, hi_b), pts])
    inside = s.contains_ball(pts, 0.0)
    if not inside.any():
        return 0.0, pts[0]
    pts = pts[inside]
    lo = np.zeros(pts.shape[0])
    hi = np.full(pts.shape[0], float(np.max(hi_b - lo_b)))
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        ok = s.contains_ball(pts, mid[:, None] * np.ones(d))
        lo = np.where(ok, mid, lo)
        hi = np.where(ok, hi, mid)
    j = int(np.argmax(lo))
    return float(lo[j]), pts[j]


class Spec:
    """Base class of the per-component specifications; ``sets()`` names the sets it uses."""

    def sets(self) -> dict[str, Set]:  # pragma: no cover - interface
        raise NotImplementedError

    def check_dim(self, n: int, owner: str) -> None:
        """Raise :class:`SpecError` unless every set of the spec lives in R^n (no silent broadcasting)."""
        for role, st in self.sets().items():
            if st.dim != n:
                raise SpecError(f"spec of {owner!r}: {role} set {st!r} is {st.dim}-D but the system has n = {n} "
                                "states — give the set in the system's own coordinates")


@dataclass(frozen=True, eq=False)
class ReachAvoid(Spec):
    """``◇ target ∧ □ safe`` for one component (eq. (26)); ``safe`` is intersected with X'."""

    target: Set
    safe: Set
    name: str = "reach-avoid"

    def __post_init__(self) -> None:
        for role in ("target", "safe"):
            v = getattr(self, role)
            if not isinstance(v, Set):
                raise SpecError(f"ReachAvoid: {role} must be a designer.spec.Set (BoxSet, Ellipsoid, Polytope or a "
                                f"combination), got {type(v).__name__}")

    def sets(self) -> dict[str, Set]:
        return {"target": self.target, "safe": self.safe}

    def room(self, lower, upper) -> float:
        """Certified ∞-inradius of ``target ∩ safe ∩ [lower, upper]``: how far the spec can be deflated."""
        return max_inradius(self.target & self.safe & BoxSet(lower, upper), lower, upper)[0]
