"""Models: boxes, control systems and networks of control systems (paper Sec. IV, V-A).

A :class:`ControlSystem` holds CasADi SX symbols ``x`` (n), ``u`` (m), ``w`` (p) and the vector field
``f(x, u, w)``, together with the compact boxes X' and U' on which every bound is computed.  A
:class:`Network` adds the couplings: ``w_i`` is the stack of the neighbour components listed in
``couplings[i]`` (DESIGN.md "Coupling"), so W'_i is the product of those components' ranges in the
neighbours' X'.

CasADi expressions are compiled once, in ``__post_init__``, into named ``casadi.Function`` objects;
downstream code evaluates them on numpy arrays only.
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass, field
from functools import cached_property
from typing import Iterable, Mapping, Sequence

import casadi as ca
import numpy as np

from .errors import UserError
from .npfun import NumpyFunction

__all__ = ["Box", "ControlSystem", "Network", "ModelError", "grid_index_range", "spanning_counts"]


class ModelError(UserError, ValueError):
    """A model is malformed; the message names the system, the parameter and the fix."""


@dataclass(frozen=True, eq=False)
class Box:
    """Closed axis-aligned box ``[lower, upper]`` (both shape ``(d,)``)."""

    lower: np.ndarray
    upper: np.ndarray

    def __post_init__(self) -> None:
        lo = np.atleast_1d(np.asarray(self.lower, dtype=float)).copy()
        hi = np.atleast_1d(np.asarray(self.upper, dtype=float)).copy()
        if lo.shape != hi.shape or lo.ndim != 1:
            raise ModelError(f"box bounds must be 1-D of equal length, got {lo.shape} and {hi.shape}")
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise ModelError(f"box bounds must be finite (compact sets), got lower={lo}, upper={hi}")
        if np.any(lo > hi):
            k = int(np.argmax(lo > hi))
            raise ModelError(f"box is empty/inverted on axis {k}: lower={lo[k]} > upper={hi[k]}")
        lo.setflags(write=False)
        hi.setflags(write=False)
        object.__setattr__(self, "lower", lo)
        object.__setattr__(self, "upper", hi)

    @property
    def dim(self) -> int:
        return int(self.lower.size)

    @property
    def center(self) -> np.ndarray:
        return 0.5 * (self.lower + self.upper)

    @property
    def radius(self) -> np.ndarray:
        return 0.5 * (self.upper - self.lower)

    def grid_size(self, eta) -> int:
        """Number of points of the grid ``[self]_{2η}``."""
        k0, k1 = grid_index_range(self.lower, self.upper, eta)
        return int(np.prod(np.maximum(k1 - k0 + 1, 0)))

    def spanning_counts(self, radius) -> np.ndarray:
        """Points per axis of the grid that spans the box bounds with covering radius ≤ ``radius``
        (see :func:`spanning_counts`)."""
        return spanning_counts(self.lower, self.upper, radius)

    def spanning_size(self, radius) -> int:
        return int(np.prod(self.spanning_counts(radius)))

    def sample(self, rng: np.random.Generator, k: int) -> np.ndarray:
        """``k`` uniform points, shape ``(k, d)``."""
        return rng.uniform(self.lower, self.upper, size=(k, self.dim))

    def vertices(self) -> np.ndarray:
        """All ``2^d`` vertices, shape ``(2^d, d)``."""
        d = self.dim
        bits = (np.arange(2**d)[:, None] >> np.arange(d)) & 1
        return np.where(bits == 1, self.upper, self.lower)

    def product(self, other: "Box") -> "Box":
        return Box(np.concatenate([self.lower, other.lower]), np.concatenate([self.upper, other.upper]))

    def __repr__(self) -> str:
        # the constructor's own form (lower corner, upper corner): per-axis intervals read like Box(lo, hi)
        # of another box
        def vec(v) -> str:
            return "[" + ", ".join(f"{a:g}" for a in v) + "]"

        return f"Box({vec(self.lower)}, {vec(self.upper)})"


GRID_TOL = 1e-9


def grid_index_range(lower, upper, eta) -> tuple[np.ndarray, np.ndarray]:
    """Integer range ``k0..k1`` per axis of the grid points ``2kη`` lying in ``[lower, upper]``.

    The one definition of the paper's grid ``[A]_{2η}`` (Sec. IV-B): the designer predicts sizes with
    it and :class:`abstraction.grid.Grid` builds grids with it.
    """
    lo = np.asarray(lower, float).reshape(-1)
    hi = np.asarray(upper, float).reshape(-1)
    h = 2 * np.broadcast_to(np.asarray(eta, float), lo.shape)
    return np.ceil(lo / h - GRID_TOL), np.floor(hi / h + GRID_TOL)


def spanning_counts(lower, upper, radius) -> np.ndarray:
    """Points per axis of the uniform grid from ``lower`` to ``upper`` *including both bounds* whose
    covering radius (half the spacing) is at most ``radius``: ``K = ⌈(upper − lower)/(2·radius)⌉ + 1``
    (1 on a degenerate axis).  The input grids are of this kind, so a heater can use u = 1 exactly.
    """
    lo = np.asarray(lower, float).reshape(-1)
    hi = np.asarray(upper, float).reshape(-1)
    r = np.broadcast_to(np.asarray(radius, float), lo.shape)
    width = hi - lo
    with np.errstate(divide="ignore", invalid="ignore"):
        k = np.where(width > 0, np.ceil(width / (2 * r) - GRID_TOL) + 1, 1)
    return np.maximum(k, 1).astype(np.int64)


def _fname(name: str) -> str:
    """A valid CasADi Function name (letters, digits, single underscores) derived from ``name``."""
    out = re.sub(r"[^0-9A-Za-z]+", "_", name).strip("_")
    out = re.sub(r"_+", "_", out)
    return out if out and out[0].isalpha() else f"f_{out}"


def _rows(A, k: int, d: int) -> np.ndarray:
    """``A`` as an array of ``k`` rows of length ``d`` (broadcast; zeros when ``d == 0`` or None)."""
    if d == 0 or A is None:
        return np.zeros((k, d))
    return np.broadcast_to(np.asarray(A, float).reshape(-1, d), (k, d))


def _input_points(points, u: ca.SX, name: str) -> np.ndarray:
    """``inputs=`` as a read-only ``(K, m)`` float array: finite, no duplicate rows, m = u's length."""
    m = int(u.numel()) if isinstance(u, ca.SX) else None
    try:
        P = np.array(points, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ModelError(f"system {name!r}: inputs must be a (K, m) array of numbers, got {points!r} ({exc})") \
            from None
    if P.ndim == 1 and m == 1:
        P = P[:, None]  # [1, 2] for a scalar input: K points of one coordinate
    if P.ndim != 2 or P.shape[0] == 0 or (m is not None and P.shape[1] != m):
        raise ModelError(f"system {name!r}: inputs must have shape (K, m) = (K, {m}) with K >= 1, got shape "
                         f"{P.shape} — one row per input point, e.g. inputs=[[1], [2]] for a scalar u")
    if not np.all(np.isfinite(P)):
        k = int(np.argmax(~np.all(np.isfinite(P), axis=1)))
        raise ModelError(f"system {name!r}: input point {k} = {P[k].tolist()} is not finite")
    _, first, counts = np.unique(P, axis=0, return_index=True, return_counts=True)
    if np.any(counts > 1):
        dup = P[first[np.argmax(counts > 1)]]
        rows = np.flatnonzero(np.all(P == dup, axis=1)).tolist()
        raise ModelError(f"system {name!r}: input point {dup.tolist()} is given {len(rows)} times (rows {rows}) — "
                         "list every input once")
    P.setflags(write=False)
    return P


def _as_box(b: Box | tuple | Sequence, what: str) -> Box:
    if isinstance(b, Box):
        return b
    try:
        lo, hi = b
    except Exception as exc:  # noqa: BLE001 - rephrase for the user
        raise ModelError(f"{what} must be a Box or a (lower, upper) pair, got {b!r}") from exc
    return Box(np.asarray(lo, float), np.asarray(hi, float))


@dataclass(frozen=True, eq=False)
class ControlSystem:
    """A control system ``ẋ = f(x, u, w)`` with compact boxes X' (states) and U' (inputs).

    ``x``, ``u``, ``w`` are CasADi SX column symbols (``w`` may have 0 rows for an undisturbed system);
    ``f`` is an SX expression of shape ``(n, 1)``.  ``fn`` is the compiled ``casadi.Function``
    ``f(x, u, w) -> xdot``; ``fn_batch(X, U, W)`` evaluates it on arrays of shape ``(k, n)``,
    ``(k, m)``, ``(k, p)`` and returns ``(k, n)``.

    ``state_names`` / ``input_names``: optional labels with units for reports and plots, e.g.
    ``("T [°C]",)``; the defaults are ``x0, x1, …`` and ``u0, …``.

    ``inputs``: a *finite* input set (modes), a ``(K, m)`` array-like of input points, e.g.
    ``[[1], [2]]`` for a switched system written with ``if_else(u[0] == 1, f1, f2)``.  The
    abstraction then uses exactly these points, nothing in between (``abstraction.grid.FiniteInputs``)
    and the tuner has no ω to choose (ω = 0, K inputs).  ``U`` defaults to the points' box hull; a
    given ``U`` must contain every point.  Certificates and bounds are computed over ``U`` (a superset
    of the points, so every constant stays valid on them).  ``inputs=None`` (default): U' is a box and
    the abstraction's inputs are a lattice of it.
    """

    name: str
    x: ca.SX
    u: ca.SX
    w: ca.SX
    f: ca.SX
    X: Box
    U: Box | None = None
    state_names: Sequence[str] | None = None
    input_names: Sequence[str] | None = None
    inputs: np.ndarray | Sequence[Sequence[float]] | None = None
    fn: ca.Function = field(init=False, repr=False)

    @property
    def state_labels(self) -> tuple[str, ...]:
        return tuple(self.state_names) if self.state_names is not None else tuple(f"x{k}" for k in range(self.n))

    @property
    def input_labels(self) -> tuple[str, ...]:
        return tuple(self.input_names) if self.input_names is not None else tuple(f"u{k}" for k in range(self.m))

    @property
    def finite_inputs(self) -> bool:
        """True when the input set is the finite ``inputs`` (modes), not the box U'."""
        return self.inputs is not None

    def __post_init__(self) -> None:
        object.__setattr__(self, "X", _as_box(self.X, f"system {self.name!r}: X"))
        if self.inputs is not None:
            object.__setattr__(self, "inputs", _input_points(self.inputs, self.u, self.name))
            if self.U is None:  # the box hull of the points: certificates over a superset stay sound
                object.__setattr__(self, "U", Box(self.inputs.min(axis=0), self.inputs.max(axis=0)))
        elif self.U is None:
            raise ModelError(f"system {self.name!r}: give the input box U=Box(lower, upper) or a finite input "
                             "set inputs=[[...], ...]")
        object.__setattr__(self, "U", _as_box(self.U, f"system {self.name!r}: U"))
        for sym, what in ((self.x, "x"), (self.u, "u"), (self.w, "w")):
            if not isinstance(sym, ca.SX) or (sym.numel() and not sym.is_valid_input()):
                raise ModelError(f"system {self.name!r}: {what} must be a CasADi SX symbol vector")
        f = ca.SX(self.f)
        if f.numel() != self.x.numel():
            raise ModelError(
                f"system {self.name!r}: f has {f.numel()} entries but x has {self.x.numel()} "
                "(dimension mismatch)"
            )
        f = ca.reshape(f, self.x.numel(), 1)
        object.__setattr__(self, "f", f)
        if self.X.dim != self.n:
            raise ModelError(f"system {self.name!r}: X' has dimension {self.X.dim} but x has {self.n}")
        if self.U.dim != self.m:
            raise ModelError(f"system {self.name!r}: U' has dimension {self.U.dim} but u has {self.m}")
        if self.inputs is not None:
            out = ~np.all((self.inputs >= self.U.lower - GRID_TOL) & (self.inputs <= self.U.upper + GRID_TOL), axis=1)
            if np.any(out):
                k = int(np.argmax(out))
                raise ModelError(f"system {self.name!r}: input point {k} = {self.inputs[k].tolist()} lies outside "
                                 f"U = {self.U!r} — enlarge U or leave it out (it defaults to the points' box hull)")
        free = ca.symvar(f)
        known = {s.name() for s in ca.symvar(ca.vertcat(self.x, self.u, self.w))}
        stray = [s.name() for s in free if s.name() not in known]
        if stray:
            raise ModelError(f"system {self.name!r}: f depends on unknown symbols {stray}")
        for attr, dim in (("state_names", self.n), ("input_names", self.m)):
            names = getattr(self, attr)
            if names is None:
                continue
            if isinstance(names, str) or len(names) != dim or not all(isinstance(v, str) and v for v in names):
                raise ModelError(f"system {self.name!r}: {attr} must be {dim} non-empty strings, got {names!r}")
            object.__setattr__(self, attr, tuple(names))
        object.__setattr__(self, "fn", ca.Function(_fname(f"f_{self.name}"), [self.x, self.u, self.w], [f],
                                                   ["x", "u", "w"], ["xdot"]))

    # -- sizes (cached: a CasADi numel call costs µs, and networks of 10⁵ systems ask often) ---------
    @cached_property
    def n(self) -> int:
        return int(self.x.numel())

    @cached_property
    def m(self) -> int:
        return int(self.u.numel())

    @cached_property
    def p(self) -> int:
        return int(self.w.numel())

    # -- compiled evaluation ---------------------------------------------------------------------
    def fn_batch(self, X: np.ndarray, U: np.ndarray, W: np.ndarray | None = None) -> np.ndarray:
        """Evaluate ``f`` row-wise: ``X (k,n)``, ``U (k,m)``, ``W (k,p)`` → ``(k,n)``."""
        X = np.asarray(X, float).reshape(-1, self.n)
        k = X.shape[0]
        U = _rows(U, k, self.m)
        W = _rows(W, k, self.p)
        return self._np(np.hstack([X, U, W]))

    @cached_property
    def _np(self) -> NumpyFunction:
        """f as one vectorized numpy kernel of the stacked (x, u, w) — built once from the SX graph."""
        z = ca.vertcat(self.x, self.u, self.w)
        zs = ca.SX.sym("z", z.numel())
        return NumpyFunction(ca.Function("fz", [zs], [ca.substitute(self.f, z, zs)]))

    @cached_property
    def is_affine(self) -> bool:
        """True when f is affine in (x, u, w) — then every bound is computed exactly."""
        z = ca.vertcat(self.x, self.u, self.w)
        jac = ca.jacobian(self.f, z)
        return not bool(ca.depends_on(jac, z))

    @cached_property
    def affine_matrices(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(A, B, E, c)`` with ``f = A x + B u + E w + c``; only for affine systems."""
        if not self.is_affine:
            raise ModelError(f"system {self.name!r} is not affine in (x, u, w)")
        z = ca.vertcat(self.x, self.u, self.w)
        J = ca.Function("J", [z], [ca.jacobian(self.f, z), ca.substitute(self.f, z, ca.DM.zeros(z.shape))])
        jac, c = (np.asarray(v, float) for v in J(np.zeros(z.numel())))
        A = jac[:, : self.n]
        B = jac[:, self.n : self.n + self.m]
        E = jac[:, self.n + self.m :]
        return A, B, E, c.reshape(-1)

    def depends_on_state(self) -> np.ndarray:
        """Boolean mask ``(n,)``: does f depend on x_k at all (CasADi sparsity)?"""
        jac = ca.jacobian(self.f, self.x)
        sp = jac.sparsity()
        mask = np.zeros(self.n, bool)
        for j in range(self.n):
            col = ca.SX(jac[:, j])
            mask[j] = sp.colind()[j + 1] > sp.colind()[j] and not col.is_zero()
        return mask

    @cached_property
    def _f_text(self) -> bytes:
        """f printed with canonical symbol names (x, u, w) — the model part of :meth:`structural_key`.

        Cached per instance (the CasADi substitution costs ~0.5 ms); copies made with :meth:`renamed`
        share it, so a network of 10⁵ copies of one template prints f once."""
        xs = ca.SX.sym("x", self.n)
        us = ca.SX.sym("u", self.m)
        ws = ca.SX.sym("w", self.p)
        return str(ca.substitute(self.f, ca.vertcat(self.x, self.u, self.w), ca.vertcat(xs, us, ws))).encode()

    def renamed(self, name: str) -> "ControlSystem":
        """A copy of this system under another ``name``, sharing its symbols, ``f``, the compiled
        ``fn`` and every cached derivation (structural key text, numpy kernel, affine matrices).

        Building 10⁵ identical subsystems this way costs microseconds each instead of the ~1 ms of
        CasADi work that :meth:`__post_init__` does (symvar, vertcat, Function).  Copies share the
        *same* SX symbols; everything downstream treats each system's expressions separately, and
        :meth:`Network.compose` gives members with shared symbols fresh ones."""
        if not isinstance(name, str) or not name:
            raise ModelError(f"renamed: name must be a non-empty string, got {name!r}")
        self._f_text  # noqa: B018 - computed once on the template, inherited by every copy
        new = object.__new__(type(self))
        new.__dict__.update(self.__dict__)
        object.__setattr__(new, "name", name)
        return new

    def structural_key(self, W: Box | None = None) -> str:
        """Content hash of (f up to symbol renaming, X', U', W', the finite input points if any):
        identical subsystems share it (and so certificates and abstractions) only if their input sets
        are equal too."""
        h = hashlib.sha256(self._f_text)
        for b in (self.X, self.U) + ((W,) if W is not None else ()):
            h.update(np.ascontiguousarray(b.lower).tobytes())
            h.update(np.ascontiguousarray(b.upper).tobytes())
        if self.inputs is not None:  # hashed only when given, so the keys of box-input systems stay as they were
            h.update(f"|inputs{self.inputs.shape}|".encode())
            h.update(np.ascontiguousarray(self.inputs).tobytes())
        return h.hexdigest()[:20]

    def check_finite(self, W: Box | None, *, samples: int = 256, seed: int = 0) -> None:
        """Raise :class:`ModelError` if f is NaN/inf somewhere on X'×U'×W' (sampled + vertices)."""
        rng = np.random.default_rng(seed)
        Z = self.X.product(self.U)
        if W is not None and W.dim:
            Z = Z.product(W)
        pts = Z.sample(rng, samples)
        if Z.dim <= 10:
            pts = np.vstack([pts, Z.vertices(), Z.center[None]])
        if self.inputs is not None:  # the abstraction evaluates f at the input points only: check those
            k = pts.shape[0]
            pts[:, self.n:self.n + self.m] = self.inputs[np.arange(k) % self.inputs.shape[0]]
        vals = self.fn_batch(pts[:, : self.n], pts[:, self.n : self.n + self.m], pts[:, self.n + self.m :])
        bad = ~np.all(np.isfinite(vals), axis=1)
        if np.any(bad):
            z = pts[np.argmax(bad)]
            raise ModelError(
                f"system {self.name!r}: f is not finite at x={z[:self.n]}, u={z[self.n:self.n+self.m]}, "
                f"w={z[self.n+self.m:]} inside X'×U'×W' — shrink the boxes or fix f"
            )


Coupling = tuple[str, int]


def _fingerprint(obj) -> str:
    """Exact, canonical text of a spec/set tree (floats as hex, arrays with shape), for hashing."""
    import dataclasses

    if obj is None or isinstance(obj, (str, bool, int)):
        return repr(obj)
    if isinstance(obj, float):
        return obj.hex()
    if isinstance(obj, np.ndarray):
        return f"array{obj.shape}[{','.join(float(v).hex() for v in obj.ravel())}]"
    if isinstance(obj, (tuple, list)):
        return "(" + ",".join(_fingerprint(v) for v in obj) + ")"
    if isinstance(obj, dict):
        return "{" + ",".join(f"{k!r}:{_fingerprint(v)}" for k, v in sorted(obj.items())) + "}"
    if dataclasses.is_dataclass(obj):
        return type(obj).__name__ + "(" + ",".join(
            f"{f.name}={_fingerprint(getattr(obj, f.name))}" for f in dataclasses.fields(obj)) + ")"
    return f"{type(obj).__name__}:{obj!r}"


def _fingerprints(objs) -> list[str]:
    """``_fingerprint`` of each object, computed once per distinct object (a network of 10⁵ copies
    shares a few spec objects; the recursive text costs ~0.5 ms each).  The memo lives for one call
    while ``objs`` keeps every object alive, so an ``id`` is never reused within it."""
    memo: dict[int, str] = {}
    return [memo[id(o)] if id(o) in memo else memo.setdefault(id(o), _fingerprint(o)) for o in objs]


@dataclass(frozen=True, eq=False)
class Network:
    """Systems plus couplings: ``couplings[name]`` lists ``(neighbour, component)`` forming ``w``.

    The k-th entry of ``couplings[i]`` says that ``w_i[k] = x_neighbour[component]``.  Systems whose
    ``p == 0`` need no entry.  N(i), the neighbour set of the paper, is the set of neighbour names.

    ``time_unit`` names the unit of the model's time (``f`` is a rate per that unit): ``"s"`` by
    default, e.g. ``"min"`` for a thermal model.  It only labels results (τ, reach times); τ's search
    range comes from the dynamics whatever the unit (:func:`designer.tuning.time_scale`).
    """

    systems: tuple[ControlSystem, ...]
    couplings: Mapping[str, tuple[Coupling, ...]] = field(default_factory=dict)
    specs: Mapping[str, object] = field(default_factory=dict)
    time_unit: str = "s"

    def __post_init__(self) -> None:
        if not isinstance(self.time_unit, str) or not self.time_unit.strip():
            raise ModelError(f"network: time_unit must be a non-empty string such as 's' or 'min', "
                             f"got {self.time_unit!r}")
        object.__setattr__(self, "time_unit", self.time_unit.strip())
        systems = tuple(self.systems)
        object.__setattr__(self, "systems", systems)
        names = [s.name for s in systems]
        if len(set(names)) != len(names):
            dup = sorted({n for n in names if names.count(n) > 1})
            raise ModelError(f"network: duplicate system names {dup}")
        by = {s.name: s for s in systems}
        cpl: dict[str, tuple[Coupling, ...]] = {}
        for name, lst in dict(self.couplings).items():
            if name not in by:
                raise ModelError(f"network: couplings given for unknown system {name!r}")
            cpl[name] = tuple((str(j), int(k)) for j, k in lst)
        for s in systems:
            lst = cpl.get(s.name, ())
            if len(lst) != s.p:
                raise ModelError(
                    f"system {s.name!r}: w has {s.p} components but {len(lst)} couplings are given "
                    "(dimension mismatch)"
                )
            for j, k in lst:
                if j == s.name:
                    raise ModelError(f"system {s.name!r}: self-loop — w may not contain its own state")
                if j not in by:
                    raise ModelError(f"system {s.name!r}: unknown neighbour {j!r}")
                if not 0 <= k < by[j].n:
                    raise ModelError(
                        f"system {s.name!r}: coupling component {k} of {j!r} out of range 0..{by[j].n - 1}"
                    )
            cpl[s.name] = lst
        object.__setattr__(self, "couplings", cpl)
        from .spec import Spec, SpecError  # spec imports nothing from model; keep the import local anyway

        checked: set = set()
        for name, spec in dict(self.specs).items():
            if name not in by:
                raise ModelError(f"network: spec given for unknown system {name!r}")
            if not isinstance(spec, Spec):
                raise SpecError(f"network.specs[{name!r}]: got {type(spec).__name__}, expected a spec such as "
                                "ReachAvoid(target=..., safe=...) (a bare set is not a specification)")
            if (id(spec), by[name].n) not in checked:  # a spec object shared by 10⁵ copies is checked once
                spec.check_dim(by[name].n, name)
                checked.add((id(spec), by[name].n))
        object.__setattr__(self, "_by_name", by)

    # -- structure ----------------------------------------------------------------------------------
    def __getitem__(self, name: str) -> ControlSystem:
        try:
            return self._by_name[name]  # type: ignore[attr-defined]
        except KeyError:
            raise ModelError(f"network: unknown system {name!r}") from None

    def __len__(self) -> int:
        return len(self.systems)

    @cached_property
    def names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.systems)

    @cached_property
    def _index(self) -> dict[str, int]:
        return {n: k for k, n in enumerate(self.names)}

    def index(self, name: str) -> int:
        try:
            return self._index[name]
        except KeyError:
            raise ModelError(f"network: unknown system {name!r}") from None

    def neighbours(self, name: str) -> list[str]:
        """N(i): distinct neighbour names in order of first appearance in w_i."""
        seen: dict[str, None] = {}
        for j, _ in self.couplings[name]:
            seen.setdefault(j, None)
        return list(seen)

    def W(self, name: str) -> Box:
        """W'_i: the box of w_i, from the neighbours' X' on the coupled components."""
        lst = self.couplings[name]
        lo = [self[j].X.lower[k] for j, k in lst]
        hi = [self[j].X.upper[k] for j, k in lst]
        return Box(np.array(lo, float), np.array(hi, float))

    def content_key(self) -> str:
        """sha256 over every subsystem's structural key (f, X', U', W'), the names, couplings, specs and
        the time unit (hashed only when it is not the default ``"s"``, so older keys stay valid).

        Two networks with the same key define the same synthesis problem; a saved output records it so
        that ``dbsynth verify`` notices a changed model without rebuilding anything.
        """
        h = hashlib.sha256()
        fps = _fingerprints([self.specs.get(n) for n in self.names])
        for s, key, fp in zip(self.systems, self.structural_keys, fps):
            h.update(f"{s.name}|{key}|{self.couplings[s.name]}|".encode())
            h.update(fp.encode())
        if self.time_unit != "s":
            h.update(f"|time_unit:{self.time_unit}".encode())
        return h.hexdigest()

    @cached_property
    def structural_keys(self) -> tuple[str, ...]:
        """``structural_key(W'_i)`` of every system, in network order, each distinct one computed once.

        Systems whose fields are the *same objects* (copies from :meth:`ControlSystem.renamed`) and whose
        couplings read the same components of the same X' objects share one computation; anything else
        is hashed on its own, so equal keys still mean equal content, never merely equal identity."""
        import dataclasses
        from operator import attrgetter

        memo: dict = {}
        out = []
        fields = attrgetter(*[f.name for f in dataclasses.fields(ControlSystem) if f.name not in ("name", "fn")])
        by = self._by_name  # type: ignore[attr-defined]
        for s in self.systems:
            cpl = self.couplings[s.name]
            ident = (tuple(map(id, fields(s))), tuple((id(by[j].X), k) for j, k in cpl))
            key = memo.get(ident)
            if key is None:
                key = memo[ident] = s.structural_key(self.W(s.name) if s.p else None)
            out.append(key)
        return tuple(out)

    def validate(self) -> None:
        """Finite-ness of every f on its X'×U'×W' (raises :class:`ModelError`)."""
        for s in self.systems:
            s.check_finite(self.W(s.name))

    def edges(self) -> np.ndarray:
        """Array ``(E, 2)`` of ``(i, j)`` index pairs, j ∈ N(i) (read-only, computed once)."""
        return self._edges

    @cached_property
    def _edges(self) -> np.ndarray:
        # every coupling entry as (i, j), then the first appearance of each pair in w_i's order
        idx = self._index
        pairs = np.array([(k, idx[j]) for k, s in enumerate(self.systems) for j, _ in self.couplings[s.name]],
                         dtype=np.int64).reshape(-1, 2)
        _, first = np.unique(pairs[:, 0] * max(1, len(self.systems)) + pairs[:, 1], return_index=True)
        out = pairs[np.sort(first)]
        out.setflags(write=False)
        return out

    # -- composition (Sec. V-A) ---------------------------------------------------------------------
    def compose(self, subset: Iterable[str], name: str | None = None) -> tuple[ControlSystem, tuple[Coupling, ...]]:
        """The composition ⟦Σ_i⟧_{i∈I'} as a ControlSystem, and the couplings of its external w.

        Internal couplings (neighbour inside I') are substituted by the neighbour's state symbol;
        external ones stay as entries of the composed ``w`` in order of appearance.
        """
        subset = list(dict.fromkeys(subset))
        if not subset:
            raise ModelError("compose: the subset I' is empty")
        members = [self[n] for n in subset]
        seen: set = set()
        for k, s in enumerate(members):  # copies from ControlSystem.renamed share symbols: give them fresh ones
            ids = {v.element_hash() for v in ca.symvar(ca.vertcat(s.x, s.u, s.w))}
            if ids & seen:
                z = ca.vertcat(s.x, s.u, s.w)
                x_, u_, w_ = (ca.SX.sym(f"{c}_{s.name}", d) for c, d in (("x", s.n), ("u", s.m), ("w", s.p)))
                f_ = ca.substitute(s.f, z, ca.vertcat(x_, u_, w_))
                s = members[k] = ControlSystem(s.name, x_, u_, w_, f_, s.X, s.U, inputs=s.inputs)
            seen |= {v.element_hash() for v in ca.symvar(ca.vertcat(s.x, s.u, s.w))}
        by = {s.name: s for s in members}
        inside = set(subset)
        ext: list[Coupling] = []
        ext_sym: list[ca.SX] = []
        fs = []
        for s in members:
            repl = []
            for j, k in self.couplings[s.name]:
                if j in inside:
                    repl.append(by[j].x[k])
                else:
                    if (j, k) not in ext:
                        ext.append((j, k))
                        ext_sym.append(ca.SX.sym(f"w_{j}_{k}"))
                    repl.append(ext_sym[ext.index((j, k))])
            f = s.f
            if s.p:
                f = ca.substitute(f, s.w, ca.vertcat(*repl))
            fs.append(f)
        X = Box(np.concatenate([s.X.lower for s in members]), np.concatenate([s.X.upper for s in members]))
        U = Box(np.concatenate([s.U.lower for s in members]), np.concatenate([s.U.upper for s in members]))
        w = ca.vertcat(*ext_sym) if ext_sym else ca.SX(0, 1)
        finite = [s.inputs is not None for s in members]
        if any(finite) and not all(finite):
            raise ModelError(f"compose: {[s.name for s, f in zip(members, finite) if f]} have finite input sets and "
                             f"{[s.name for s, f in zip(members, finite) if not f]} input boxes — the composition's "
                             "input set would be neither; give every member inputs= or none")
        points = None
        if all(finite):  # the product of the members' finite sets, C-order over the members
            grids = np.meshgrid(*[np.arange(s.inputs.shape[0]) for s in members], indexing="ij")
            points = np.hstack([s.inputs[g.ravel()] for s, g in zip(members, grids)])
        sys = ControlSystem(name or "+".join(subset), ca.vertcat(*[s.x for s in members]),
                            ca.vertcat(*[s.u for s in members]), w, ca.vertcat(*fs), X, U, inputs=points)
        return sys, tuple(ext)
