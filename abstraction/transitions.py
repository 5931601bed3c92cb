r"""Grid abstractions: one post operator, two relations (paper Def. 4; SCOTS-style growth bounds).

For a state grid point x̂ (or a cell x̂ ± η) and an input grid point û, the post is the index box of
grid points within η (∞-norm) of an enclosure ``[c − r, c + r]`` of the time-τ successors:

* ``relation='bisimulation'`` (the paper's Def. 4): successors of the *centre* x̂ for *all* coupling
  values ŵ on the neighbours' grids (their box hull), inflated by η.  Linear f: exact hull,
  ``c = Φx̂ + Γ_u û + Γ_w w_c``, ``r = |Γ_w| w_r`` (Φ = e^{Aτ}, Γ = ∫₀^τ e^{As}ds·B via one expm).
* ``relation='growth'`` (feedback refinement): successors of every point of the *cell* x̂ ± η:
  linear ``r = |Φ|η + |Γ_w| w_r``; nonlinear from a growth bound (user-given, or derived below).
  "Cells the box touches" and "grid points within η of the box" are the same index range, so both
  relations share :func:`_index_box`.

*A-priori box (derived, sound).*  K = Π_k [lo_k − δ⁻_k, hi_k + δ⁺_k] ⊇ X' = Π_k [lo_k, hi_k] holds
every trajectory piece of length ≤ τ that starts in X' (any û ∈ U, any measurable w(·) in W) when
every margin is positive and exceeds what f can push across its face's slab:

    δ⁺_k > τ·max(0, sup{f_k(x, û, w) : x ∈ K, x_k ≥ hi_k}),  δ⁻_k > τ·max(0, −inf{f_k : x ∈ K, x_k ≤ lo_k}).

Proof: suppose x(·) from x(0) ∈ X' leaves K before τ, and let t* be the infimum of the times it is
outside.  K is closed and x(0) lies in its interior (δ > 0), so 0 < t* < τ, x([0, t*]) ⊆ K and some
face is reached at t*, say x_k(t*) = hi_k + δ⁺_k.  Let s be the last time in [0, t*] with
x_k(s) ≤ hi_k (x_k(0) ≤ hi_k, continuity): x_k(s) = hi_k, and on [s, t*] the state is in the slab
K ∩ {x_k ≥ hi_k}.  So δ⁺_k = ∫_s^{t*} f_k dt ≤ (t* − s)·max(0, sup_slab f_k) ≤ τ·max(0, sup_slab f_k),
against the hypothesis.  (Until t* the solution stays in the compact K, so it exists that long.)
The same argument from a start c with c_k ≤ hi_k, or with hi_k < c_k ≤ hi_k + δ⁺_k − h·sup_K|f_k|
(then reaching the face takes longer than h), shows that a flow of length h from any c in
Π_k [min(lo_k, K_lo,k + hF_k), max(hi_k, K_hi,k − hF_k)], F = sup_K|f|, stays in K: that box is where
Euler centres may be.  The older uniform margin δ ≥ τ·sup_K|f| implies these conditions but has no
solution for a stabilizing superlinear drift (−x³: sup_K|f| grows faster than δ); the slab
conditions hold there with δ ≈ 0, since f_k ≤ 0 on the upper slab.  Found by iteration
(:func:`_apriori_box`), with the inequalities themselves as the exit test.

*Nonlinear enclosure (derived, sound).*  With the a-priori box K ⊇ every trajectory piece of
length τ from X' (above), the Metzler bound M (M_kk ≥ sup ∂f_k/∂x_k,
M_kl ≥ sup|∂f_k/∂x_l|) and G ≥ sup|∂f/∂w| on K×{û}×W, and D ≥ sup|(∂f/∂x) f| on K×{û}×{w_c}, Euler
sub-steps of length h give, for the error e_j between any true trajectory and the Euler centre c_j,

    |e_{j+1}| ≤ e^{Mh}|e_j| + (∫₀^h e^{Ms}ds) G w_r + (h²/2) D,

(exact flow from the true state vs from c_j: growth bound; ŵ vs w_c: variation of constants;
Euler's local error: Taylor with the remainder's sup), all componentwise.  ``|e_0|`` = η (cell) or 0.

*Translation invariance.*  When f does not depend on x_k (CasADi sparsity), the flow commutes with
shifts along e_k, so posts are computed for one slice and stored as offsets along those axes.

Storage: ``lo``, ``hi`` integer arrays of shape ``(slices, inputs, n)``; no per-cell objects.
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass, field
from typing import Callable, Literal

import casadi as ca
import numpy as np

from designer.bounds import BoundOptions, DomainError, enclose, interval_eval
from designer.errors import UserError, format_bytes
from designer.integrate import rk4
from designer.model import ControlSystem, ModelError

from .grid import Grid, SizeError

__all__ = ["AbstractionOptions", "Abstraction", "abstract", "predict_size", "EulerSetup", "euler_setup",
           "euler_centres"]

_TOL = 1e-9
Relation = Literal["bisimulation", "growth"]
GrowthBound = Callable[[np.ndarray, np.ndarray, float], np.ndarray]


class AbstractionOptionError(UserError, ValueError):
    """An invalid :class:`AbstractionOptions` value."""


@dataclass(frozen=True)
class AbstractionOptions:
    """Options of :func:`abstract`.

    ``coupling``: ``'grid'`` (the paper: ŵ ranges over the neighbours' grid values, constant over
    the period; pass their hull as ``w_lower/w_upper``) or ``'robust'`` (any measurable w(·) in the
    box ``w_lower/w_upper`` — pass the neighbours' X' — so the post needs no ŵ and the η condition
    loses its σ_d‖ε̃‖ and ψ terms, see :mod:`designer.conditions`).
    ``growth_bound(r, u, tau) -> r'`` (arrays ``(k, n)``, ``(k, m)``): a user-given growth bound for
    ``relation='growth'`` on nonlinear systems, used with ``integrator='rk4'`` centres (the SCOTS
    reference; *its* soundness is the user's claim).  Without it the derived enclosure above is used
    (``integrator='euler-enclosure'``, sound).  ``memory_budget``: bytes the post arrays and the
    synthesis work arrays may take together (predicted by :func:`predict_size` before anything is built).
    The user growth bound is evaluated once per input row (``r = η`` for every source, and it does not
    see x).  ``engine``: how nonlinear posts are computed — ``'numba'`` (a fused kernel generated from
    f's CasADi graph, :mod:`abstraction._codegen`), ``'numpy'`` (vectorized over chunks), ``'auto'``
    (numba when installed and f has no operation without a compiled form; else numpy, warned).  Both
    give the same boxes (see :mod:`abstraction._codegen` for the last-bit caveat of transcendental
    functions).  Affine posts: ``'numpy'`` or the fused index-box kernel of :mod:`abstraction._affine_kernels`
    (``'auto'``/``'numba'``; bit-identical boxes).
    """

    relation: Relation = "bisimulation"
    coupling: Literal["grid", "robust"] = "grid"
    substeps: int = 10
    integrator: Literal["euler-enclosure", "rk4"] = "euler-enclosure"
    growth_bound: GrowthBound | None = None
    memory_budget: int = 8 << 30
    chunk_pairs: int = 1 << 21
    bound_splits: int = 4
    engine: Literal["auto", "numba", "numpy"] = "auto"

    def __post_init__(self) -> None:
        if self.engine not in ("auto", "numba", "numpy"):
            raise AbstractionOptionError(f"AbstractionOptions.engine must be 'auto', 'numba' or 'numpy', got "
                                         f"{self.engine!r} — 'auto' compiles the posts with numba when available")
        if self.relation not in ("bisimulation", "growth"):
            raise ValueError(f"AbstractionOptions.relation must be 'bisimulation' or 'growth', got {self.relation!r}")
        if self.substeps < 1:
            raise ValueError(f"AbstractionOptions.substeps must be >= 1, got {self.substeps}")
        if self.integrator == "rk4" and self.growth_bound is None:
            raise ValueError("AbstractionOptions: integrator='rk4' needs a user growth_bound (RK4 centres carry "
                             "no error bound); use 'euler-enclosure' for the derived sound enclosure")
        if self.growth_bound is not None and self.relation != "growth":
            raise ValueError("AbstractionOptions: growth_bound is only used with relation='growth'")
        if self.coupling not in ("grid", "robust"):
            raise ValueError(f"AbstractionOptions.coupling must be 'grid' or 'robust', got {self.coupling!r}")
        if self.memory_budget <= 0:
            raise ValueError(f"AbstractionOptions.memory_budget must be > 0, got {self.memory_budget}")


@dataclass(frozen=True, eq=False)
class Abstraction:
    """A finite abstraction: grids, and the post index box of every (state, input) pair.

    ``relative[k]``: axis k is translation-invariant — ``lo/hi[..., k]`` are offsets from the source
    index; otherwise absolute.  ``lo, hi``: ``(slices, inputs, n)``, where the slice of a state is its
    multi-index on the non-relative axes (raveled).  ``valid``: ``(slices, inputs)`` pairs whose post
    was computable (e.g. stayed in the a-priori enclosure).
    """

    name: str
    states: Grid
    inputs: Grid
    tau: float
    relation: Relation
    relative: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    valid: np.ndarray
    params: dict
    key: str
    stats: dict = field(default_factory=dict)

    @property
    def n_states(self) -> int:
        return self.states.size

    @property
    def n_inputs(self) -> int:
        return self.inputs.size

    @property
    def slice_shape(self) -> tuple[int, ...]:
        return tuple(s for s, r in zip(self.states.shape, self.relative) if not r)

    def slice_of(self, multi: np.ndarray) -> np.ndarray:
        dep = ~self.relative
        if not dep.any():
            return np.zeros(multi.shape[0], np.int64)
        return np.ravel_multi_index(tuple(multi[:, dep].T), self.slice_shape)

    def boxes(self, states: np.ndarray, inputs: np.ndarray | None = None):
        """Index boxes of the pairs ``states × inputs`` (flat state indices ``(k,)``).

        Returns ``lo, hi`` of shape ``(k, M, n)`` (int64, absolute) and ``ok`` ``(k, M)``: the post is
        valid and lies inside the grid (a pair whose post leaves X' is not allowed).
        """
        states = np.asarray(states, np.int64)
        inputs = np.arange(self.n_inputs) if inputs is None else np.asarray(inputs, np.int64)
        k, M = states.size, inputs.size
        lo, hi, ok = self.post_box(np.repeat(states, M), np.tile(inputs, k))
        return lo.reshape(k, M, -1), hi.reshape(k, M, -1), ok.reshape(k, M)

    def slice_admissibility(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Where each (slice, input) post may be used: ``ok (S, M)`` — valid, and inside the grid on the
        absolute axes — and ``smin, smax (S, M, r)``: the source indices along the r translation-invariant
        axes for which the shifted post stays inside the grid (unclamped)."""
        shp = np.array(self.states.shape)
        rel = self.relative
        lo = self.lo.astype(np.int32)
        hi = self.hi.astype(np.int32)
        ok = self.valid.copy()
        for k in np.flatnonzero(~rel):
            ok &= (lo[..., k] >= 0) & (hi[..., k] <= shp[k] - 1)
        return ok, -lo[..., rel], (shp[rel] - 1 - hi[..., rel]).astype(np.int32)

    def post_box(self, states: np.ndarray, inputs: np.ndarray):
        """Index boxes of the pairs ``(states[k], inputs[k])``: ``lo, hi`` ``(k, n)`` and ``ok`` ``(k,)``."""
        states = np.asarray(states, np.int64)
        inputs = np.asarray(inputs, np.int64)
        multi = self.states.multi_index(states)
        sl = self.slice_of(multi)
        lo = self.lo[sl, inputs].astype(np.int64)
        hi = self.hi[sl, inputs].astype(np.int64)
        rel = self.relative
        lo[:, rel] += multi[:, rel]
        hi[:, rel] += multi[:, rel]
        ok = self.valid[sl, inputs] & np.all((lo >= 0) & (hi < np.array(self.states.shape)), axis=-1)
        return lo, hi, ok

    def reach_radius(self) -> np.ndarray:
        """Per axis, max over valid pairs of |post index − source index| (for frontier dilation)."""
        D = np.zeros(self.states.dim, np.int64)
        if not self.valid.any():
            return D
        dep = list(np.flatnonzero(~self.relative))
        for k in range(self.states.dim):
            lo, hi = self.lo[..., k], self.hi[..., k]
            if self.relative[k]:
                d = np.maximum(np.abs(lo), np.abs(hi))
            else:  # absolute axis: the source index along k is part of the slice index
                src = np.unravel_index(np.arange(self.lo.shape[0]), self.slice_shape)[dep.index(k)]
                src = src.astype(lo.dtype)[:, None]
                d = np.maximum(np.abs(lo - src), np.abs(hi - src))
            D[k] = int(np.max(np.where(self.valid, d, 0)))
        return D

    def transition_count(self, state_mask: np.ndarray | None = None, chunk: int = 1 << 13) -> int:
        """Σ post sizes over allowed pairs (of states in ``state_mask``, default all).

        With translation-invariant axes a (slice, input) pair has one post volume and is allowed on a
        rectangle of source positions, so the count is a rectangle sum of the mask per slice (a
        summed-area table over the relative axes) — no per-state work.
        """
        shape = np.array(self.states.shape)
        mask = np.ones(self.n_states, bool) if state_mask is None else np.asarray(state_mask, bool).ravel()
        rel = self.relative
        if rel.any():
            m = mask.reshape(self.states.shape)
            # move relative axes last, slices first: (slices, *relative shape)
            order = list(np.flatnonzero(~rel)) + list(np.flatnonzero(rel))
            m = np.transpose(m, order).reshape((self.lo.shape[0],) + tuple(shape[rel]))
            C = m.astype(np.int64)
            for ax in range(1, C.ndim):
                C = np.cumsum(C, axis=ax)
            C = np.pad(C, [(0, 0)] + [(1, 0)] * int(rel.sum()))
            lo = self.lo.astype(np.int64)
            hi = self.hi.astype(np.int64)
            ok, smin, smax = self.slice_admissibility()
            smin = np.maximum(smin, 0)                                # (S, M, r) first allowed source
            smax = np.minimum(smax, shape[rel] - 1)
            ok &= np.all(smax >= smin, axis=-1)
            r = int(rel.sum())
            cnt = np.zeros(ok.shape, np.int64)
            sl = np.arange(ok.shape[0])[:, None]
            for b in range(2**r):
                bits = [(b >> j) & 1 for j in range(r)]
                idx = tuple(np.where(bits[j], smax[..., j] + 1, smin[..., j]).clip(0, shape[rel][j]) for j in range(r))
                sign = (-1) ** (r - sum(bits))
                cnt += sign * C[(np.broadcast_to(sl, ok.shape),) + idx]
            vol = np.prod(hi - lo + 1, axis=-1)
            return int(np.sum(np.where(ok, cnt * vol, 0)))
        from . import _affine_kernels as ak

        if ak.HAVE_NUMBA:   # compiled: one pass over the pairs, no per-chunk box arrays (8 s → 0.1 s at 5·10⁷ pairs)
            dep = np.flatnonzero(~rel)
            strides = np.cumprod((self.slice_shape + (1,))[::-1])[::-1][1:] if dep.size else np.zeros(0, np.int64)
            return ak.count_transitions(shape, rel, dep, strides, self.lo, self.hi, self.valid, mask)
        idx = np.flatnonzero(mask)
        total = 0
        for s in range(0, idx.size, chunk):
            lo, hi, ok = self.boxes(idx[s:s + chunk])
            vol = np.prod(hi - lo + 1, axis=-1)
            total += int(vol[ok].sum())
        return total

    def __repr__(self) -> str:
        return (f"Abstraction({self.name!r}, {self.relation}, τ={self.tau:g}: {self.n_states} states × "
                f"{self.n_inputs} inputs, {self.lo.shape[0]} slice(s), key={self.key})")


# ---------------------------------------------------------------------------------------------------
def predict_size(states: Grid, inputs: Grid, relative: np.ndarray | None = None) -> dict:
    """Predicted pairs and bytes of the post arrays before anything is built."""
    n = states.dim
    rel = np.zeros(n, bool) if relative is None else relative
    slices = int(np.prod([s for s, r in zip(states.shape, rel) if not r], dtype=np.int64))
    itemsize = 2 if max(states.shape) < 2**15 - 1 else 4
    pairs = states.size * inputs.size
    post_bytes = 2 * slices * inputs.size * n * itemsize + slices * inputs.size
    # synthesis (compiled engine, abstraction.memory): per pair the inter-sample mask, the alive mask,
    # the corner list / next pointer and the odometer's widths and offsets
    synthesis_bytes = pairs * (1 + 1 + 4 + 2 * n)
    return {"states": states.size, "inputs": inputs.size, "pairs": pairs, "slices": slices,
            "post_bytes": post_bytes, "synthesis_bytes": synthesis_bytes, "itemsize": itemsize}


def _index_box(grid: Grid, c: np.ndarray, r: np.ndarray, relative: np.ndarray, src: np.ndarray):
    """Indices of grid points within η of [c − r, c + r]; relative axes as offsets from ``src``."""
    h = grid.spacing
    a = (c - r - grid.eta - grid.first) / h
    b = (c + r + grid.eta - grid.first) / h
    lo = np.ceil(a - _TOL)
    hi = np.floor(b + _TOL)
    lo = np.where(relative, lo - src, lo)
    hi = np.where(relative, hi - src, hi)
    return lo, hi


def _content_key(system: ControlSystem, states: Grid, inputs: Grid, tau: float, relation: str,
                 w_box, extra: str) -> str:
    h = hashlib.sha256()
    h.update(system.structural_key().encode())
    for arr in (states.lower, states.upper, states.eta, inputs.lower, inputs.upper, inputs.eta,
                np.asarray(w_box[0], float), np.asarray(w_box[1], float)):
        h.update(np.ascontiguousarray(arr, float).tobytes())
    h.update(f"{tau!r}|{relation}|{extra}".encode())
    return h.hexdigest()[:16]


def abstract(system: ControlSystem, states: Grid, inputs: Grid, *, tau: float, w_lower=None, w_upper=None,
             options: AbstractionOptions = AbstractionOptions()) -> Abstraction:
    """Build the abstraction of ``system`` on ``states × inputs`` for sampling time ``tau``.

    ``w_lower, w_upper``: the box hull of the coupling values ŵ (the neighbours' grid points on the
    coupled components); required when ``system.p > 0``.  Refuses (``SizeError``) when the predicted
    post arrays exceed ``options.memory_budget``.
    """
    t0 = time.perf_counter()
    if not tau > 0:
        raise ValueError(f"tau must be > 0, got {tau}")
    if states.dim != system.n or inputs.dim != system.m:
        raise ValueError(f"system {system.name!r}: grids have dimensions {states.dim}/{inputs.dim}, "
                         f"the system {system.n}/{system.m}")
    if system.p:
        if w_lower is None or w_upper is None:
            raise ValueError(f"system {system.name!r}: w has {system.p} components — give w_lower/w_upper "
                             "(the hull of the neighbours' grid values)")
        wl = np.asarray(w_lower, float).reshape(system.p)
        wu = np.asarray(w_upper, float).reshape(system.p)
    else:
        wl = wu = np.zeros(0)
    wc, wr = 0.5 * (wl + wu), 0.5 * (wu - wl)
    relative = ~system.depends_on_state()
    size = predict_size(states, inputs, relative)
    need = size["post_bytes"] + size["synthesis_bytes"]
    if need > options.memory_budget:
        raise SizeError(
            f"system {system.name!r}: the abstraction and its synthesis need {format_bytes(need)} for "
            f"{size['pairs']:.3g} (state, input) pairs > memory_budget {format_bytes(options.memory_budget)} — "
            "coarsen η/ω or raise the budget (memory_budget, --memory-budget)"
        )
    n_slices = size["slices"]
    # one representative state per slice: index 0 along relative axes.  Slice s is the C-order ravel of
    # the multi-index over shp1 (the grid shape with 1 on relative axes); computed per chunk, so the
    # working set stays bounded by the chunk.
    shp1 = np.where(relative, 1, np.array(states.shape)).astype(np.int64)

    def sources(s0: int, s1: int) -> np.ndarray:
        return np.stack(np.unravel_index(np.arange(s0, s1), tuple(shp1)), -1).astype(np.int64)

    U = inputs.points()
    M = U.shape[0]
    itype = np.int16 if size["itemsize"] == 2 else np.int32
    imin, imax = int(np.iinfo(itype).min), int(np.iinfo(itype).max)
    lo_arr = np.empty((n_slices, M, states.dim), itype)
    hi_arr = np.empty_like(lo_arr)
    valid = np.ones((n_slices, M), bool)
    growth = options.relation == "growth"
    spread_cells = None
    engine = "numpy"
    if system.is_affine:
        # imported here: scipy.linalg costs ≈ 0.2 s and 26 MiB that the nonlinear path never needs
        from designer.linear import flow_operators, robust_input_gain

        A, B, E, c0 = system.affine_matrices
        Phi, G = flow_operators(A, np.hstack([B, E, c0[:, None]]), tau)
        Gu, Gw, gc = G[:, :system.m], G[:, system.m:system.m + system.p], G[:, -1]
        w_gain = np.abs(Gw) if options.coupling == "grid" else robust_input_gain(A, E, tau)
        r_const = w_gain @ wr + (np.abs(Phi) @ states.eta if growth else 0.0)
        # how many grid cells (spacing 2η) the coupling's spread alone adds to a post: the diagnosis of a
        # small domain names the compositional assumption when this dominates
        spread_cells = np.round(w_gain @ wr / states.eta, 1).tolist() if system.p else None
        uterm = U @ Gu.T + Gw @ wc + gc  # (M, n)
        step = max(1, options.chunk_pairs // max(M, 1))
        post = _affine_post_kernel(options.engine)
        for s in range(0, n_slices, step):
            src = sources(s, min(s + step, n_slices))
            X = states.first + states.spacing * src
            # XΦᵀ by numpy on the same chunk in both engines: BLAS's rounding (FMA) is part of the boxes
            XP = X @ Phi.T
            if post is not None:   # fused: no pairs × n temporaries, same arithmetic as _index_box
                post(XP, src, uterm, r_const, states.eta, states.first, states.spacing, relative, imin, imax,
                     lo_arr[s:s + step], hi_arr[s:s + step])
                continue
            c = XP[:, None, :] + uterm[None]
            lo, hi = _index_box(states, c, r_const, relative, src[:, None, :])
            lo_arr[s:s + step] = np.clip(lo, imin, imax)
            hi_arr[s:s + step] = np.clip(hi, imin, imax)
        engine = "numpy" if post is None else "numba"
        method = f"linear (exact flow, expm), {engine} engine"
    else:
        kind = "rk4" if options.growth_bound is not None else "euler"
        kern = _compiled_post(system, kind, options.engine)
        h = tau / options.substeps
        if kind == "rk4":
            # the user growth bound does not see x and r = η for every source: one row per input
            ru = np.asarray(options.growth_bound(np.broadcast_to(states.eta, (M, states.dim)).copy(), U, tau),
                            float).reshape(M, states.dim)
            method = f"rk4 ({options.substeps} sub-steps) + user growth bound"
        else:
            es = euler_setup(system, U, wl, wu, tau, states.lower, states.upper, options, relative)
            radii = es.radii(states.eta if growth else 0.0)
            method = f"euler enclosure ({options.substeps} sub-steps, interval bounds)"
        if kern is not None:
            engine = "numba"
            # the compiled kernel keeps a few registers per pair and writes the boxes in place: its
            # chunk only bounds the call, not a working set
            step = max(1, options.chunk_pairs // max(M, 1))
            geo = (shp1, states.first.astype(float), states.spacing.astype(float), states.eta.astype(float),
                   np.ascontiguousarray(U, float), np.ascontiguousarray(wc, float), float(h), int(options.substeps))
            if kind == "rk4":
                args = geo + (ru, relative, imin, imax)
            else:
                args = geo + (radii, es.F, es.Kin_lo, es.Kin_hi, es.X_lo, es.X_hi, not growth, relative, imin, imax)
            from ._codegen import run_post

            run_post(kern, n_slices, step, args, lo_arr, hi_arr, valid)
        else:
            if kind == "rk4":
                def post(X):
                    return _rk4_user_growth(system, X, U, wc, tau, ru, options)
            else:
                post = _euler_post(system, U, wc, es, radii, growth)
            # chunks of ≈ chunk_pairs pairs: the working set (centres, radii, the vector field's work
            # arrays) is bounded by the chunk, not by the grid.  The vector field holds one work array
            # per CasADi instruction: a smaller chunk than the affine path.
            step = max(1, min(options.chunk_pairs, 1 << 18) // max(M, 1))
            for s in range(0, n_slices, step):
                src = sources(s, min(s + step, n_slices))
                c, r, ok = post(states.first + states.spacing * src)
                # a non-finite centre or radius bounds nothing: the pair is not allowed
                ok &= np.all(np.isfinite(c) & np.isfinite(r), axis=-1)
                with np.errstate(invalid="ignore"):
                    lo, hi = _index_box(states, c, r, relative, src[:, None, :])
                lo_arr[s:s + step] = np.clip(np.where(ok[..., None], lo, imax), imin, imax)
                hi_arr[s:s + step] = np.clip(np.where(ok[..., None], hi, imax), imin, imax)
                valid[s:s + step] &= ok
        method += f", {engine} engine"
    key = _content_key(system, states, inputs, tau, options.relation, (wl, wu),
                       f"{options.substeps}|{options.integrator}|{options.growth_bound is not None}|{options.coupling}")
    params = {"tau": tau, "eta": states.eta.tolist(), "omega": inputs.eta.tolist(), "relation": options.relation,
              "coupling": options.coupling,
              "states_grid": {"lower": states.lower.tolist(), "upper": states.upper.tolist(),
                              "first": states.first.tolist(), "shape": list(states.shape)},
              "inputs_grid": inputs.describe(),  # a finite input set stores its points
              "w_lower": wl.tolist(), "w_upper": wu.tolist(), "method": method,
              "coupling_spread_cells": spread_cells,
              "state_labels": list(system.state_labels), "input_labels": list(system.input_labels)}
    stats = {"seconds": time.perf_counter() - t0, "engine": engine, **size}
    return Abstraction(system.name, states, inputs, tau, options.relation, relative, lo_arr, hi_arr, valid,
                       params, key, stats)


# ---------------------------------------------------------------------------------------------------
def _rk4_user_growth(system, X, U, wc, tau, ru, options):
    """numpy engine: RK4 centres of every pair of the chunk ``X (k, n) × U``; radius ``ru[u]`` (M, n)."""
    k, M = X.shape[0], U.shape[0]
    Xs = np.repeat(X, M, axis=0)
    Us = np.tile(U, (k, 1))
    W = np.broadcast_to(wc, (Xs.shape[0], system.p))
    Xs = rk4(system.fn_batch, Xs, Us, W, tau, options.substeps)
    return Xs.reshape(k, M, -1), np.broadcast_to(ru, (k,) + ru.shape), np.ones((k, M), bool)


def _affine_post_kernel(engine: str):
    """The compiled affine post (:func:`abstraction._affine_kernels.affine_post`) or ``None`` for the
    numpy engine (``engine='numpy'``, or numba not installed with ``engine='auto'``)."""
    if engine == "numpy":
        return None
    from . import _affine_kernels

    if not _affine_kernels.HAVE_NUMBA:
        if engine == "numba":
            raise AbstractionOptionError("AbstractionOptions.engine='numba' but numba is not installed — "
                                         "pip install numba, or use engine='auto'")
        return None
    return _affine_kernels.affine_post


def _compiled_post(system, kind: str, engine: str):
    """The fused numba post kernel of ``system`` (see :mod:`abstraction._codegen`) or ``None`` for the
    numpy engine (``engine='numpy'``, no numba, or an operation without a compiled form — warned)."""
    if engine == "numpy":
        return None
    from . import _codegen

    if not _codegen.HAVE_NUMBA:
        if engine == "numba":
            raise AbstractionOptionError("AbstractionOptions.engine='numba' but numba is not installed — "
                                         "pip install numba, or use engine='auto'")
        return None
    return _codegen.compile_system(system, kind)


def _per_input_sup(fn: ca.Function, K_lo, K_hi, U, W_lo, W_hi, splits: int):
    """Interval enclosure of ``fn(x, u, w)`` over K×{û}×W for each input row, subdividing K."""
    n = K_lo.size
    s = max(1, splits)
    t = np.linspace(0, 1, s + 1)
    idx = np.stack(np.meshgrid(*[np.arange(s)] * n, indexing="ij"), -1).reshape(-1, n)
    blo = K_lo + (K_hi - K_lo) * t[idx]
    bhi = K_lo + (K_hi - K_lo) * t[idx + 1]
    B, M = blo.shape[0], U.shape[0]
    lo = np.hstack([np.repeat(blo, M, 0), np.tile(U, (B, 1)), np.broadcast_to(W_lo, (B * M, W_lo.size))])
    hi = np.hstack([np.repeat(bhi, M, 0), np.tile(U, (B, 1)), np.broadcast_to(W_hi, (B * M, W_hi.size))])
    olo, ohi = interval_eval(fn, lo, hi)
    olo = olo.reshape(B, M, -1).min(0)
    ohi = ohi.reshape(B, M, -1).max(0)
    return olo, ohi


def _apriori_box(system: ControlSystem, fx: ca.Function, lower, upper, Ulo, Uhi, wl, wu, tau: float):
    r"""The a-priori box of the module doc and sup |f| on it: ``(K_lo, K_hi, F)``, each ``(n,)``.

    Margins δ± with δ > τ·max(0, ±sup f_k) on each face's slab, found by iteration: each step
    overshoots by 25 %, so that it passes a fixed point in finitely many steps; the exit test is the
    inequality itself, no tolerance."""
    n = lower.size

    # the boxes bounded per step: the 2n face slabs — K ∩ {x_k ≥ hi_k} (row 2k: how fast may x_k grow
    # there?), K ∩ {x_k ≤ lo_k} (row 2k + 1) — and K itself (the last row, for sup_K |f|)
    ks = np.arange(n)

    def boxes(Klo, Khi):
        B_lo, B_hi = np.tile(Klo, (2 * n + 1, 1)), np.tile(Khi, (2 * n + 1, 1))
        B_lo[2 * ks, ks] = upper
        B_hi[2 * ks + 1, ks] = lower
        return B_lo, B_hi                                                     # (2n + 1, n)

    # one batched interval evaluation per step, each box cut into s^n sub-boxes (≤ 256); where it cannot
    # prove f defined (it does not refine), `enclose` per box does
    s = max(1, min(4, int(256 ** (1 / max(n, 1)) + 1e-9)))
    cut = np.linspace(0.0, 1.0, s + 1)
    sub = np.stack(np.meshgrid(*[np.arange(s)] * n, indexing="ij"), -1).reshape(-1, n)   # (s^n, n)
    rest_lo, rest_hi = np.concatenate([Ulo, wl]), np.concatenate([Uhi, wu])

    def batched(B_lo, B_hi):
        span = B_hi - B_lo
        lo_s = B_lo[:, None, :] + span[:, None, :] * cut[sub]                 # (2n + 1, s^n, n)
        hi_s = np.where(sub == s - 1, B_hi[:, None, :], B_lo[:, None, :] + span[:, None, :] * cut[sub + 1])
        m = lo_s.shape[0] * lo_s.shape[1]
        flo, fhi = interval_eval(fx, np.hstack([lo_s.reshape(m, n), np.broadcast_to(rest_lo, (m, rest_lo.size))]),
                                 np.hstack([hi_s.reshape(m, n), np.broadcast_to(rest_hi, (m, rest_hi.size))]))
        return flo.reshape(2 * n + 1, -1, n).min(1), fhi.reshape(2 * n + 1, -1, n).max(1)

    def refined(B_lo, B_hi):
        out = [enclose(fx, np.concatenate([a, rest_lo]), np.concatenate([b, rest_hi]),
                       options=BoundOptions(splits=2, refine_rounds=2)) for a, b in zip(B_lo, B_hi)]
        return np.array([o[0] for o in out]), np.array([o[1] for o in out])

    def needs(Klo, Khi):
        """(need_lo, need_hi, F): 1.01·τ·max(0, ∓f_k) on the slabs, and sup_K |f|."""
        B_lo, B_hi = boxes(Klo, Khi)
        try:
            flo, fhi = batched(B_lo, B_hi)
        except DomainError:
            flo, fhi = refined(B_lo, B_hi)
        return (1.01 * tau * np.maximum(0.0, -flo[2 * ks + 1, ks]), 1.01 * tau * np.maximum(0.0, fhi[2 * ks, ks]),
                np.maximum(np.abs(flo[-1]), np.abs(fhi[-1])))

    width = np.maximum(upper - lower, 0.0)
    # δ must be > 0 on every face (the proof's contradiction needs it); 1e-9 of the box is nothing
    floor = 1e-9 * np.maximum(width, np.maximum(np.abs(lower), np.abs(upper))) + 1e-300
    ceiling = 1e6 * np.maximum(1.0, np.maximum(width, np.maximum(np.abs(lower), np.abs(upper))))
    dlo, dhi = floor.copy(), floor.copy()
    for _ in range(200):
        Klo, Khi = lower - dlo, upper + dhi
        try:
            need_lo, need_hi, F = needs(Klo, Khi)
        except DomainError as exc:
            # K is X' widened by the distance a trajectory may travel in τ: say so, and what helps —
            # advice to shrink X' alone would not (K grows with τ·sup f wherever X' is)
            raise DomainError(
                f"system {system.name!r}: f is not defined on the a-priori enclosure of the τ-flow, X' widened "
                f"by δ⁻ = [{', '.join(f'{d:.3g}' for d in dlo)}] below and δ⁺ = [{', '.join(f'{d:.3g}' for d in dhi)}] "
                f"above (every state a trajectory from X' might reach within τ = {tau:.4g}; "
                f"{str(exc).split(' — ')[0]}) — guard the expression where trajectories "
                "cannot go (e.g. sqrt(fmax(h, 0)) for a level h ≥ 0), allow a smaller τ (TuningOptions.tau_range, "
                "--tau lo:hi), or move X' away from where f is undefined",
                operation=exc.operation, box=exc.box, proven=exc.proven) from None
        done = np.all(need_lo <= dlo) and np.all(need_hi <= dhi)
        if done:
            if np.all(np.isfinite(F)):
                return Klo, Khi, F
            break
        if not (np.all(np.isfinite(need_lo)) and np.all(np.isfinite(need_hi))):
            break
        dlo = np.maximum(dlo, 1.25 * need_lo)
        dhi = np.maximum(dhi, 1.25 * need_hi)
        if np.any(dlo > ceiling) or np.any(dhi > ceiling):
            break   # the margin outgrows X' a million times over: f pushes outward faster than it grows
    raise ModelError(f"system {system.name!r}: no a-priori enclosure of the τ-flow found at τ = {tau:.4g} (f pushes "
                     "trajectories out of X' faster than any margin around it grows) — use a smaller τ (--tau) or "
                     "a smaller X'")


@dataclass(frozen=True, eq=False)
class EulerSetup:
    r"""The input-independent-of-x part of the derived Euler enclosure (set up once per abstraction).

    ``K_lo, K_hi`` (n,): the a-priori box K = X' ⊕ δ containing every τ-trajectory piece from X'.
    ``F`` (n,): per-axis sup|f| on K×U×W.  ``F_u_lo, F_u_hi`` (M, n): interval enclosure of f on
    K×{û}×W per input row.  ``EM, IM`` (M, n, n): e^{Mh} and ∫₀^h e^{Ms}ds of the per-input Metzler
    bound M.  ``add`` (M, n): the per-step additive error term (∫e^{Ms})G w_r + (h²/2) D.  ``h`` the
    Euler step τ/substeps.  ``Kin_lo, Kin_hi`` (n,): where an Euler centre may be (a true flow of
    length h from it stays in K; ±∞ along translation-invariant axes); ``X_lo, X_hi`` (n,): X' (±∞
    along translation-invariant axes), for the bisimulation check.
    """

    K_lo: np.ndarray
    K_hi: np.ndarray
    F: np.ndarray
    F_u_lo: np.ndarray
    F_u_hi: np.ndarray
    EM: np.ndarray
    IM: np.ndarray
    add: np.ndarray
    h: float
    substeps: int
    Kin_lo: np.ndarray
    Kin_hi: np.ndarray
    X_lo: np.ndarray
    X_hi: np.ndarray

    def radii(self, r0) -> np.ndarray:
        """Radii after each sub-step, ``(substeps, M, n)``, from ``|e_0| ≤ r0`` (η for cells, 0 for points):
        r_{j+1} = e^{Mh} r_j + add.  They do not depend on the source point."""
        Mi, n = self.add.shape
        r = np.broadcast_to(np.asarray(r0, float), (Mi, n)).astype(float).copy()
        out = np.empty((self.substeps, Mi, n))
        for j in range(self.substeps):
            r = np.einsum("mij,mj->mi", self.EM, r) + self.add
            out[j] = r
        return out


def euler_setup(system: ControlSystem, U: np.ndarray, wl: np.ndarray, wu: np.ndarray, tau: float,
                lower: np.ndarray, upper: np.ndarray, options: AbstractionOptions,
                relative: np.ndarray) -> EulerSetup:
    """Set up the derived enclosure on X' = [lower, upper] for the input rows ``U (M, m)`` and the
    coupling box [wl, wu]: a-priori box, per-input Jacobian bounds and step maps (see module doc)."""
    n = system.n
    lower = np.asarray(lower, float)
    upper = np.asarray(upper, float)
    z = ca.vertcat(system.x, system.u, system.w)
    Jx = ca.jacobian(system.f, system.x)
    F_all = ca.Function("enc", [z], [ca.vertcat(ca.vec(ca.densify(Jx)),
                                                 ca.vec(ca.densify(ca.jacobian(system.f, system.w))),
                                                 ca.densify(Jx @ system.f), system.f)])
    # a-priori box K = [lo − δ⁻, hi + δ⁺] ⊇ every trajectory piece of length ≤ τ from X' (module doc,
    # "A-priori box"): per face, only the slab a trajectory must cross to leave through it counts.
    Klo, Khi, F = _apriori_box(system, ca.Function("fz", [z], [system.f]), lower, upper, U.min(0), U.max(0),
                               wl, wu, tau)
    lo0, hi0 = lower, upper
    p = system.p
    olo, ohi = _per_input_sup(F_all, Klo, Khi, U, wl, wu, options.bound_splits)
    Jxl, Jxh = olo[:, :n * n].reshape(-1, n, n).transpose(0, 2, 1), ohi[:, :n * n].reshape(-1, n, n).transpose(0, 2, 1)
    Mi = U.shape[0]
    Jwl = olo[:, n * n:n * n + n * p].reshape(Mi, p, n).transpose(0, 2, 1)
    Jwh = ohi[:, n * n:n * n + n * p].reshape(Mi, p, n).transpose(0, 2, 1)
    Dl, Dh = olo[:, n * n + n * p:n * n + n * p + n], ohi[:, n * n + n * p:n * n + n * p + n]
    if not all(np.all(np.isfinite(a)) for a in (Jxl, Jxh, Jwl, Jwh, Dl, Dh)):
        raise ModelError(f"system {system.name!r}: unbounded Jacobian on the a-priori enclosure of the τ-flow — "
                         "use a smaller τ or X'")
    Mz = np.maximum(np.abs(Jxl), np.abs(Jxh))
    diag = np.arange(n)
    Mz[:, diag, diag] = Jxh[:, diag, diag]  # Metzler: the diagonal keeps its sign
    Gw = np.maximum(np.abs(Jwl), np.abs(Jwh))
    D = np.maximum(np.abs(Dl), np.abs(Dh))
    h = tau / options.substeps
    # per-input step maps: e^{Mh} and (∫₀^h e^{Ms}ds) via one expm each (M inputs, small n)
    from designer.linear import flow_operators

    EM = np.empty_like(Mz)
    IM = np.empty_like(Mz)
    for j in range(Mz.shape[0]):
        EM[j], IM[j] = flow_operators(Mz[j], np.eye(n), h)
    add = np.einsum("mij,mj->mi", IM, np.einsum("mij,j->mi", Gw, 0.5 * (wu - wl))) + 0.5 * h * h * D  # (M, n)
    # Euler centres must stay where a true flow of length h from them remains inside K.  Along
    # translation-invariant axes f does not depend on the coordinate, so K is unbounded there (and
    # the slice's representative sits at index 0 — a bound there would wrongly depend on it).
    # Any point of X' qualifies (K holds its flows of length ≤ τ ≥ h); beyond X' along axis k, a flow
    # of length h needs the room h·F_k to the face (module doc, "A-priori box", last step).
    Kin_lo = np.where(relative, -np.inf, np.minimum(lo0, Klo + h * F))
    Kin_hi = np.where(relative, np.inf, np.maximum(hi0, Khi - h * F))
    # In the bisimulation relation the δ-ISS certificate (computed on X') compares the real and the
    # abstract trajectory over the whole period, so the abstract centre's enclosure must stay in X'
    # too (⊕ h·F between sub-steps); pairs that leave it are not allowed.
    X_lo = np.where(relative, -np.inf, lo0)
    X_hi = np.where(relative, np.inf, hi0)
    return EulerSetup(K_lo=Klo, K_hi=Khi, F=F, F_u_lo=olo[:, -n:].copy(), F_u_hi=ohi[:, -n:].copy(),
                      EM=EM, IM=IM, add=add, h=h, substeps=options.substeps,
                      Kin_lo=Kin_lo, Kin_hi=Kin_hi, X_lo=X_lo, X_hi=X_hi)


def euler_centres(system: ControlSystem, X: np.ndarray, U: np.ndarray, wc: np.ndarray, h: float, substeps: int):
    """Euler centres of every pair ``X (k, n) × U (M, m)`` with the coupling at ``wc``: yields the
    centres ``(k, M, n)`` after each of the ``substeps`` steps c ← c + h·f(c, û, w_c)."""
    n = system.n
    k, Mi = X.shape[0], U.shape[0]
    c = np.repeat(X[:, None, :], Mi, axis=1)           # (k, M, n)
    Uf = np.broadcast_to(U[None], (k, Mi, U.shape[1])).reshape(-1, U.shape[1])
    Wf = np.broadcast_to(np.asarray(wc, float), (k * Mi, system.p))
    for _ in range(substeps):
        c = c + h * system.fn_batch(c.reshape(-1, n), Uf, Wf).reshape(k, Mi, n)
        yield c


def _euler_post(system, U, wc, es: EulerSetup, radii: np.ndarray, growth: bool):
    """numpy engine: ``post(X) -> (c, r, ok)`` for a chunk of source points ``X (k, n)``."""
    Mi = U.shape[0]
    h, F = es.h, es.F

    def post(X):
        ok = np.ones((X.shape[0], Mi), bool)
        for rj, c in zip(radii, euler_centres(system, X, U, wc, h, es.substeps)):
            ok &= np.all((c >= es.Kin_lo) & (c <= es.Kin_hi), axis=-1)
            if not growth:
                ok &= np.all((c - rj - h * F >= es.X_lo) & (c + rj + h * F <= es.X_hi), axis=-1)
        return c, np.broadcast_to(radii[-1], c.shape), ok

    return post


def _euler_enclosure(system, U, wl, wu, tau, states: Grid, growth: bool, options, relative):
    """Set up the derived enclosure once (:func:`euler_setup`); returns ``post(X) -> (c, r, ok)`` for a
    chunk of source points ``X (k, n)`` (numpy engine)."""
    es = euler_setup(system, U, wl, wu, tau, states.lower, states.upper, options, relative)
    return _euler_post(system, U, 0.5 * (wl + wu), es, es.radii(states.eta if growth else 0.0), growth)
