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

import os
import re
from dataclasses import dataclass, field

import numpy as np

from .errors import UserError

__all__ = ["max_inradius", "SpecError", "Spec", "Set", "BoxSet", "Ellipsoid", "Polytope", "Complement",
           "Intersection", "Union", "ReachAvoid", "Safety", "Reach", "ReachStay", "Recurrence", "LTL", "DBA", "DPA",
           "spec_notation"]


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

    def contains_box(self, lo, hi) -> np.ndarray:
        """``[lo, hi] ⊆ self`` for boxes given by their corners, arrays ``(..., n)`` that broadcast
        (the inter-sample tubes test ``(states, inputs)`` pairs without building the pair array's centres).
        Default: the ∞-ball of the box's centre and half-width; sets with an exact box test override it."""
        lo, hi = np.broadcast_arrays(np.asarray(lo, float), np.asarray(hi, float))
        shp = lo.shape[:-1]
        c = (0.5 * (lo + hi)).reshape(-1, lo.shape[-1])
        r = (0.5 * (hi - lo)).reshape(-1, lo.shape[-1])
        return self.contains_ball(c, r).reshape(shp)

    def intersects_box(self, lo, hi) -> np.ndarray:
        """``[lo, hi] ∩ self ≠ ∅`` (boxes as in :meth:`contains_box`)."""
        lo, hi = np.broadcast_arrays(np.asarray(lo, float), np.asarray(hi, float))
        shp = lo.shape[:-1]
        c = (0.5 * (lo + hi)).reshape(-1, lo.shape[-1])
        r = (0.5 * (hi - lo)).reshape(-1, lo.shape[-1])
        return self.intersects_ball(c, r).reshape(shp)

    def ball_mask_on_axes(self, axes, r, inside: bool):
        """``contains_ball`` (``inside``) or ``intersects_ball`` of every point of the tensor grid
        ``axes[0] × axes[1] × …`` (1-D coordinate arrays), shape ``(len(axes[0]), len(axes[1]), …)``;
        ``None`` where the set has no separable form (the caller then tests the points).

        Boxes and their Boolean combinations are separable: a box's test is the AND of one 1-D test per
        axis, so the mask costs one byte per cell instead of a ``(cells, dim)`` float array of points.
        The comparisons are the ones ``contains_ball`` makes, on the same coordinates, so the masks are
        identical."""
        return None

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

    def ball_mask_on_axes(self, axes, r, inside: bool):
        r = np.broadcast_to(np.asarray(r, float), (self.dim,))
        out = np.ones((), bool)
        for k, a in enumerate(axes):
            a = np.asarray(a, float)
            m = ((a - r[k] >= self.lower[k]) & (a + r[k] <= self.upper[k]) if inside
                 else (a + r[k] >= self.lower[k]) & (a - r[k] <= self.upper[k]))
            out = out[..., None] & m            # outer AND: shape grows one axis at a time
        return out

    def contains_box(self, lo, hi):
        # axis by axis on the corners: boolean temporaries only, no centre/radius arrays
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        out = None
        for k in range(self.dim):
            t = (lo[..., k] >= self.lower[k]) & (hi[..., k] <= self.upper[k])
            out = t if out is None else (out & t)
        return out

    def intersects_box(self, lo, hi):
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        out = None
        for k in range(self.dim):
            t = (hi[..., k] >= self.lower[k]) & (lo[..., k] <= self.upper[k])
            out = t if out is None else (out & t)
        return out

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
        """Whether each box ``x ± r`` lies inside: the convex quadratic's maximum over a box is at a
        vertex, so every one of the 2ⁿ vertices is tested, in blocks of rows (one ``(k, 2ⁿ, n)`` array
        of all vertices held 1.6 GiB for 2²¹ boxes in 3-D and ran 3.5× slower than these cache-sized
        blocks: the inter-sample tube test of an ellipsoidal region spent 80 s in it).

        Diagonal Q (balls, axis-aligned ellipsoids): the maximum is the vertex with every coordinate
        on its farther side, Σ_k Q_kk·max((x−r−c)_k², (x+r−c)_k²) — the same floats as that vertex's
        own test, summed in another order, so it can differ from it only in the last bits: a box whose
        value is within 10⁻⁹ of 1 takes the vertex test, every other box is decided by this one pass
        (the same answers as the vertex test; tested)."""
        x = _pts(x)
        r = _radii(r, x)
        n = self.dim
        out = np.empty(x.shape[0], bool)
        todo = np.arange(x.shape[0])
        Q = self.Q
        if not np.any(Q - np.diag(np.diag(Q))):
            q, c, near = np.diag(Q), self.center, []
            for a in range(0, x.shape[0], 1 << 13):        # blocks that stay in cache
                xa, ra = x[a:a + (1 << 13)], r[a:a + (1 << 13)]
                far = np.maximum(np.abs((xa - ra) - c), np.abs((xa + ra) - c))
                val = (far * far) @ q
                out[a:a + xa.shape[0]] = val <= 1.0
                near.append(a + np.flatnonzero(np.abs(val - 1.0) <= 1e-9))
            todo = np.concatenate(near) if near else todo[:0]
        if todo.size:
            bits = (np.arange(2**n)[:, None] >> np.arange(n)) & 1
            signs = np.where(bits == 1, 1.0, -1.0)[None]
            step = max(1, (1 << 15) >> n)                  # ≤ 2¹⁵ vertices per block
            for a in range(0, todo.size, step):
                rows = todo[a:a + step]
                V = signs * r[rows, None, :]               # (rows, 2ⁿ, n) vertex offsets
                out[rows] = np.all(self._q(x[rows, None, :] + V) <= 1.0, axis=1)
        return out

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

    def contains_box(self, lo, hi):
        return ~self.inner.intersects_box(lo, hi)

    def intersects_box(self, lo, hi):
        return ~self.inner.contains_box(lo, hi)

    def ball_mask_on_axes(self, axes, r, inside: bool):
        m = self.inner.ball_mask_on_axes(axes, r, not inside)
        return None if m is None else ~m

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

    def contains_box(self, lo, hi):
        out = self.parts[0].contains_box(lo, hi)
        for p in self.parts[1:]:
            out = out & p.contains_box(lo, hi)
        return out

    def ball_mask_on_axes(self, axes, r, inside: bool):
        return _combine_masks(self.parts, axes, r, inside, np.logical_and)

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

    def ball_mask_on_axes(self, axes, r, inside: bool):
        return _combine_masks(self.parts, axes, r, inside, np.logical_or)

    def centres(self) -> np.ndarray:
        return np.vstack([p.centres() for p in self.parts])


def _combine_masks(parts, axes, r, inside, op):
    out = None
    for p in parts:
        m = p.ball_mask_on_axes(axes, r, inside)
        if m is None:
            return None
        out = m if out is None else op(out, m, out=out)   # each part's mask is a fresh array
    return out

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


# ---------------------------------------------------------------------------------------------------
# Specification types beyond reach-avoid (issue 9).  Each validates at construction, names its sets
# for ``check_dim``, and prints itself in its own notation (□ always, ◇ eventually, the LTL formula).

def _need_set(owner: str, role: str, v, optional: bool = False) -> None:
    if v is None and optional:
        return
    if not isinstance(v, Set):
        raise SpecError(f"{owner}: {role} must be a designer.spec.Set (BoxSet, Ellipsoid, Polytope or a "
                        f"combination){' or None' if optional else ''}, got {type(v).__name__}")


def _same_dim(owner: str, sets: dict) -> None:
    dims = {role: s.dim for role, s in sets.items()}
    if len(set(dims.values())) > 1:
        raise SpecError(f"{owner}: its sets live in different dimensions {dims} — give every set in the "
                        "system's own coordinates")


def _room(sets, safe, lower, upper) -> float:
    box = BoxSet(lower, upper)
    r = [max_inradius(s & safe & box if safe is not None else s & box, lower, upper)[0] for s in sets]
    return float(min(r)) if r else float("inf")


def _region_sets(regions: dict, safe) -> dict[str, Set]:
    """The sets a region-naming spec (LTL, DBA/DPA) validates: each region, and B where given."""
    return {f"region {k}": s for k, s in regions.items()} | ({} if safe is None else {"safe": safe})


class _Typed(Spec):
    """Shared behaviour of the typed specs: ``notation``, ``__str__``, ``check_inside``."""

    kind: str = ""

    @property
    def notation(self) -> str:  # pragma: no cover - interface
        raise NotImplementedError

    def _needs_room(self) -> dict[str, Set]:
        """The sets that must contain a ball (targets and regions a run has to enter)."""
        return {}

    def check_inside(self, lower, upper, owner: str) -> None:
        """Raise :class:`SpecError` if a set the spec must enter has no interior point in X' = [lower, upper]."""
        box = BoxSet(lower, upper)
        for role, s in self._needs_room().items():
            if max_inradius(s & box, lower, upper)[0] <= 0.0:
                raise SpecError(f"spec of {owner!r}: {role} {s!r} has no interior point inside X' = {box!r} — "
                                "move the set into X' or enlarge X'")

    def room(self, lower, upper) -> float:
        """Certified ∞-inradius of the tightest needed set ∩ safe ∩ X' (how far ε may deflate it)."""
        return _room(list(self._needs_room().values()), self.sets().get("safe"), lower, upper)

    def __str__(self) -> str:
        where = ", ".join(f"{role} = {s!r}" for role, s in self.sets().items())
        return f"{self.notation}   where {where}" if where else self.notation


@dataclass(frozen=True, eq=False)
class Safety(_Typed):
    """``□ B``: stay in ``safe`` (∩ X') forever, from the largest set of initial states."""

    safe: Set
    name: str = "safety"
    kind = "safety"

    def __post_init__(self) -> None:
        _need_set("Safety", "safe", self.safe)

    def sets(self) -> dict[str, Set]:
        return {"safe": self.safe}

    def room(self, lower, upper) -> float:
        return _room([self.safe], None, lower, upper)

    @property
    def notation(self) -> str:
        return "□B"


@dataclass(frozen=True, eq=False)
class Reach(_Typed):
    """``◇ R`` (and ``□ B`` until then, if ``safe`` is given; X' always bounds the run)."""

    target: Set
    safe: Set | None = None
    name: str = "reach"
    kind = "reach"

    def __post_init__(self) -> None:
        _need_set("Reach", "target", self.target)
        _need_set("Reach", "safe", self.safe, optional=True)
        _same_dim("Reach", self.sets())

    def sets(self) -> dict[str, Set]:
        return {"target": self.target} | ({} if self.safe is None else {"safe": self.safe})

    def _needs_room(self):
        return {"target": self.target}

    @property
    def notation(self) -> str:
        return "◇R" if self.safe is None else "◇R ∧ □B"


@dataclass(frozen=True, eq=False)
class ReachStay(_Typed):
    """``◇□ R ∧ □ B``: eventually enter ``target`` and stay there, never leaving ``safe``."""

    target: Set
    safe: Set
    name: str = "reach-stay"
    kind = "reach-stay"

    def __post_init__(self) -> None:
        _need_set("ReachStay", "target", self.target)
        _need_set("ReachStay", "safe", self.safe)
        _same_dim("ReachStay", self.sets())

    def sets(self) -> dict[str, Set]:
        return {"target": self.target, "safe": self.safe}

    def _needs_room(self):
        return {"target": self.target}

    @property
    def notation(self) -> str:
        return "◇□R ∧ □B"


_SUB = str.maketrans("0123456789", "₀₁₂₃₄₅₆₇₈₉")


@dataclass(frozen=True, eq=False)
class Recurrence(_Typed):
    """``□ B ∧ ⋀ₖ □◇ Rₖ`` (patrolling; generalized Büchi): visit every target infinitely often."""

    targets: tuple
    safe: Set
    name: str = "recurrence"
    kind = "recurrence"

    def __post_init__(self) -> None:
        t = self.targets
        if isinstance(t, Set) or not isinstance(t, (list, tuple)) or len(t) == 0:
            raise SpecError("Recurrence: targets must be a non-empty list/tuple of designer.spec.Set (one per "
                            f"region to visit infinitely often), got {type(t).__name__}")
        object.__setattr__(self, "targets", tuple(t))
        for k, s in enumerate(self.targets, 1):
            _need_set("Recurrence", f"targets[{k - 1}]", s)
        _need_set("Recurrence", "safe", self.safe)
        _same_dim("Recurrence", self.sets())

    def sets(self) -> dict[str, Set]:
        return {f"target {k}": s for k, s in enumerate(self.targets, 1)} | {"safe": self.safe}

    def _needs_room(self):
        return {f"target {k}": s for k, s in enumerate(self.targets, 1)}

    @property
    def notation(self) -> str:
        return "□B ∧ " + " ∧ ".join(f"□◇R{str(k).translate(_SUB)}" for k in range(1, len(self.targets) + 1))


_RESERVED = {"true", "false", "last", "end"}


@dataclass(frozen=True, eq=False)
class LTL(_Typed):
    """A co-safe LTL ``formula`` over named ``regions`` (∧ ``□ safe`` if given), e.g.
    ``LTL("F (a & F b)", regions={"a": A, "b": B}, safe=obstacle_free)``.

    The fragment and its semantics are in :mod:`designer.ltl` (negation normal form with only atoms,
    ¬atom, ∧, ∨, X, F, U; translated to a DFA by ``flloat``).  At construction: an unknown region name,
    a formula outside the fragment and an unsatisfiable formula are :class:`SpecError`.  An atom is
    true at a sampled state when that state lies in the region; the abstraction labels a grid point
    only by what holds for its whole relation ball (see :mod:`abstraction.automata`).
    """

    formula: str
    regions: dict
    safe: Set | None = None
    name: str = "ltl"
    kind = "ltl"

    def __post_init__(self) -> None:
        from .ltl import formula_dfa, parse_cosafe, reachable_accepting

        if not isinstance(self.regions, dict) or not self.regions:
            raise SpecError("LTL: regions must be a non-empty dict {name: designer.spec.Set}, got "
                            f"{type(self.regions).__name__}")
        for nm, s in self.regions.items():
            if not isinstance(nm, str) or not re.fullmatch(r"[a-z][a-z0-9_]*", nm) or nm in _RESERVED:
                raise SpecError(f"LTL: region name {nm!r} is not usable in a formula — use lower-case "
                                "[a-z][a-z0-9_]* other than true/false/last/end")
            _need_set("LTL", f"regions[{nm!r}]", s)
        _need_set("LTL", "safe", self.safe, optional=True)
        object.__setattr__(self, "regions", dict(self.regions))
        _same_dim("LTL", self.sets())
        parsed = parse_cosafe(self.formula, self.regions, where="LTL")
        table, q0, acc = formula_dfa(parsed)
        if not reachable_accepting(table, q0, acc):
            raise SpecError(f"LTL: formula {self.formula!r} is unsatisfiable (its automaton has no reachable "
                            "accepting state) — no controller can meet it; fix the formula")
        object.__setattr__(self, "_parsed", parsed)

    @property
    def atoms(self) -> tuple[str, ...]:
        """The regions the formula uses, in the DFA's letter-bit order."""
        return self._parsed.atoms

    @property
    def parsed(self):
        """The :class:`designer.ltl.CoSafeFormula` (text, NNF, atoms)."""
        return self._parsed

    def sets(self) -> dict[str, Set]:
        return _region_sets(self.regions, self.safe)

    def _needs_room(self):
        from .ltl import positive_atoms

        pos = positive_atoms(self._parsed)
        return {f"region {k}": s for k, s in self.regions.items() if k in pos}

    @property
    def notation(self) -> str:
        return f"({self.formula.strip()})" + ("" if self.safe is None else " ∧ □B")


@dataclass(frozen=True, eq=False)
class DBA(_Typed):
    """A user's deterministic (generalized) Büchi automaton over named ``regions`` (∧ ``□ safe`` if
    given), read from an HOA file, e.g. one written by Spot (``ltl2tgba -D -S "GF a & GF b"``)::

        DBA("patrol.hoa", regions={"a": A, "b": B}, safe=obstacle_free)

    A run is accepted when it visits every acceptance set infinitely often; the automaton reads the
    letter (which regions hold) of every sampled state.  Validated at construction (:mod:`designer.hoa`,
    the supported subset is :data:`designer.hoa.SUBSET`): a file that does not parse or lies outside the
    subset (nondeterministic, parity/Rabin, transition-based acceptance) and atomic propositions that are
    not exactly the region names are :class:`SpecError`.  ``sha256`` is the file's content hash: it is
    a field, so the cache key (the spec's fingerprint) changes when the file does, not only its path.
    """

    path: str
    regions: dict
    safe: Set | None = None
    name: str = "dba"
    sha256: str = field(init=False, default="")
    kind = "buchi"

    _parity = False                # DPA: the file must hold a parity automaton instead

    def __post_init__(self) -> None:
        from .hoa import HOAError, read_hoa_text

        me = type(self).__name__
        if not isinstance(self.path, (str, os.PathLike)):
            raise SpecError(f"{me}: path must be the name of an HOA file (str or Path), got {type(self.path).__name__}")
        object.__setattr__(self, "path", os.fspath(self.path))
        if not isinstance(self.regions, dict) or not self.regions:
            raise SpecError(f"{me}: regions must be a non-empty dict {{name: designer.spec.Set}}, one per atomic "
                            f"proposition of the automaton, got {type(self.regions).__name__}")
        for nm, s in self.regions.items():
            if not isinstance(nm, str):
                raise SpecError(f"{me}: region name {nm!r} must be a string (an atomic proposition of the automaton)")
            _need_set(me, f"regions[{nm!r}]", s)
        _need_set(me, "safe", self.safe, optional=True)
        object.__setattr__(self, "regions", dict(self.regions))
        _same_dim(me, self.sets())
        try:
            _, table = read_hoa_text(self.path, parity=self._parity)
        except HOAError as exc:
            raise SpecError(f"{me}: {exc}") from None
        unknown = [a for a in table.atoms if a not in self.regions]
        if unknown:
            raise SpecError(f"{me}: {self.path}: atomic proposition(s) {unknown} name no region — the known regions "
                            f"are {sorted(self.regions)}; add them to regions or rename the APs")
        unused = sorted(set(self.regions) - set(table.atoms))
        if unused:
            raise SpecError(f"{me}: {self.path}: region(s) {unused} are not atomic propositions of the automaton "
                            f"(its APs are {list(table.atoms)}) — remove them from regions")
        object.__setattr__(self, "sha256", table.sha256)
        object.__setattr__(self, "_table", table)

    @property
    def atoms(self) -> tuple[str, ...]:
        """The automaton's atomic propositions in letter-bit order (HOA's AP order)."""
        return self._table.atoms

    @property
    def table(self):
        """The parsed :class:`designer.hoa.HOATable` (read once, at construction)."""
        return self._table

    def sets(self) -> dict[str, Set]:
        return _region_sets(self.regions, self.safe)

    def _needs_room(self):
        # every AP may be needed positively by some accepting cycle; deflating all of them is the safe side
        return {f"region {k}": s for k, s in self.regions.items()}

    @property
    def notation(self) -> str:
        return f"{type(self).__name__}({os.path.basename(self.path)})" + ("" if self.safe is None else " ∧ □B")


@dataclass(frozen=True, eq=False)
class DPA(DBA):
    """A user's deterministic *parity* automaton over named ``regions`` (∧ ``□ safe`` if given), read
    from an HOA file, e.g. one written by Spot (``ltl2tgba -D -S --colored-parity='max even' "GF a | FG b"``)::

        DPA("a_often_or_b_forever.hoa", regions={"a": A, "b": B}, safe=obstacle_free)

    The file gives ``Acceptance: k`` with the canonical formula of ``parity min|max even|odd k`` and
    exactly one priority mark per state (:data:`designer.hoa.PARITY_SUBSET`; transition-based marks,
    Rabin/Streett and other shapes are refused with a one-line :class:`SpecError`).  Validation,
    notation and cache fingerprint as for :class:`DBA`; ``table.accepting`` is the one-hot priority
    table in the max-even convention (:mod:`designer.hoa`).
    """

    name: str = "dpa"
    kind = "parity"
    _parity = True


def spec_notation(spec: Spec) -> str:
    """A spec in its own notation: the typed specs' ``notation``; ``ReachAvoid`` as ``◇R ∧ □B``."""
    if isinstance(spec, ReachAvoid):
        return "◇R ∧ □B"
    note = getattr(spec, "notation", None)
    return note if isinstance(note, str) else type(spec).__name__
