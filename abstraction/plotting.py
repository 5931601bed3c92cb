"""All figures (the only module that imports matplotlib; algorithm modules never do).

``domain`` draws one controller domain (grey) with the spec's obstacles and target, and the named
regions of Recurrence / LTL / DBA specs labelled by name; ``closed_loop`` the paper's Fig. 4 (one panel
per subsystem, continuous and abstract trajectories; for those specs numbered markers 1, 2, … at the
entries into the regions along the first run, i.e. the visit order); ``all_trajectories``
its Fig. 5; ``design_sizes`` the parameter/abstraction-size figure; ``draw_set`` one set.

Every public function takes ``axes: tuple[int, int] | None = None``.  A subsystem with n states is
drawn in one of two ways:

* **projection** (n ≥ 2): state components ``axes = (i, j)`` (default ``(0, 1)``) on the horizontal
  and vertical axis, with the X' bounds of those components as limits.  For n > 2 the domain is
  projected by a max over the other axes — a pixel is grey when some cell of its column is winning,
  darker the larger the winning share of the column — and every set by its exact projection (boxes:
  their (i, j) faces; ellipsoids: their shadows; polytopes: the hull of their projected vertices).
* **timeline** (n = 1): time on the horizontal axis, the state on the vertical one; target and
  obstacles are horizontal bands, a safe set smaller than X' dashed lines, the controller domain a
  grey bar along the state axis (and a light shade across the panel).

In the network figures the axes apply to every drawn subsystem with n ≥ 2 and must be valid for each
of them (pass ``names=`` to plot subsystems of different dimension separately); 1-D subsystems are
always timelines.  A bad ``axes`` raises :class:`ValueError` naming the parameter before anything is
drawn.  Colours: domain grey, target cyan, obstacle purple, safe-set boundary green (dashed),
continuous trajectories red, abstract states blue, initial states green.

Set semantics (sound for display, not for proofs): a complement swaps safe ↔ obstacle (the complement
of a target is not drawn); parts of intersections/unions are drawn one by one, except that an
intersection of boxes is drawn as the box it is.
"""

from __future__ import annotations

import itertools
import math
import os
import sys

import matplotlib

# files only, no windows — but leave a backend the user chose (Jupyter's inline one, MPLBACKEND) alone
if not os.environ.get("MPLBACKEND") and "ipykernel" not in sys.modules:
    matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import to_rgba_array  # noqa: E402
from matplotlib.patches import Ellipse, Polygon, Rectangle  # noqa: E402

from designer.spec import BoxSet, Complement, Ellipsoid, Intersection, Polytope, Union  # noqa: E402

__all__ = ["domain", "closed_loop", "all_trajectories", "design_sizes", "draw_set"]

Axes = tuple[int, int]

_COLOR = {"target": "#00bcd4", "obstacle": "#7b3294", "safe": "#1a9850"}
_ALPHA = {"target": 0.8, "obstacle": 0.7}
_BAND_ALPHA = {"target": 0.45, "obstacle": 0.5}
_FLIP = {"safe": "obstacle", "obstacle": "safe", "target": None}
_ROLES = ("safe", "target", "obstacle")
_MAX_VERTEX_SYSTEMS = 20000  # polytopes needing more n-subsets of their facets are not drawn


# --- the axes keyword ---------------------------------------------------------------------------------
def _pair(axes) -> Axes | None:
    """Check the form of ``axes``: None or two different non-negative state indices."""
    if axes is None:
        return None
    try:
        a = tuple(axes)
    except TypeError:
        a = ()
    if len(a) != 2 or not all(isinstance(k, (int, np.integer)) and not isinstance(k, bool) for k in a):
        raise ValueError(f"axes must be None or a pair (i, j) of state indices, got {axes!r}")
    a = (int(a[0]), int(a[1]))
    if a[0] == a[1]:
        raise ValueError(f"axes={a}: the two state indices must differ")
    return a


def _components(axes, n: int, who: str) -> tuple[int, ...]:
    """State components drawn for a subsystem with ``n`` states: ``(i, j)``, or ``(0,)`` for a timeline.

    1-D subsystems are always timelines (callers decide whether a given ``axes`` is an error there).
    """
    a = _pair(axes)
    if n < 2:
        return (0,)
    if a is None:
        return (0, 1)
    bad = [k for k in a if not 0 <= k < n]
    if bad:
        raise ValueError(f"axes={a}: state index {bad[0]} is out of range for {who} with {n} states "
                         f"(valid indices 0..{n - 1}); pass names= to plot subsystems of different "
                         "dimension separately")
    return a


def _no_timeline_axes(axes, who: str) -> None:
    if axes is not None:
        _pair(axes)
        raise ValueError(f"axes={tuple(axes)}: {who} has 1 state and is drawn as a timeline (state vs "
                         "time) — pass axes=None")


def _check_network_axes(axes, dims, names) -> None:
    """Validate ``axes`` against every drawn subsystem before any figure is made."""
    _pair(axes)
    if axes is not None and dims and all(d < 2 for d in dims):
        _no_timeline_axes(axes, "every subsystem drawn")
    for d, nm in zip(dims, names):
        _components(axes, d, f"subsystem {nm!r}")


def _view(X):
    """``(lower, upper)`` of a view box given as a Box/BoxSet/Grid, a pair, or None."""
    if X is None:
        return None
    if hasattr(X, "lower") and hasattr(X, "upper"):
        return np.asarray(X.lower, float).reshape(-1), np.asarray(X.upper, float).reshape(-1)
    lo, hi = X
    return np.asarray(lo, float).reshape(-1), np.asarray(hi, float).reshape(-1)


# --- sets: projected shapes -----------------------------------------------------------------------------
def _polytope_vertices(p: Polytope, lo: np.ndarray, hi: np.ndarray) -> np.ndarray | None:
    """Vertices of ``{A x ≤ b} ∩ [lo, hi]`` by enumerating n-subsets of the facets (n ≤ 4 is cheap)."""
    n = p.dim
    A = np.vstack([p.A, np.eye(n), -np.eye(n)])
    b = np.concatenate([p.b, hi, -lo])
    if not np.all(np.isfinite(b)) or math.comb(A.shape[0], n) > _MAX_VERTEX_SYSTEMS:
        return None
    idx = np.array(list(itertools.combinations(range(A.shape[0]), n)))
    M, rhs = A[idx], b[idx]
    keep = np.abs(np.linalg.det(M)) > 1e-12
    if not keep.any():
        return None
    x = np.linalg.solve(M[keep], rhs[keep][..., None])[..., 0]
    feas = np.all(x @ A.T <= b + 1e-9 * (1.0 + np.abs(b)), axis=1)
    return x[feas] if feas.any() else None


def _hull(P: np.ndarray) -> np.ndarray:
    """Convex hull (counter-clockwise) of 2-D points, Andrew's monotone chain."""
    pts = sorted({(float(a), float(b)) for a, b in np.round(P, 12)})
    if len(pts) < 3:
        return np.array(pts, float).reshape(-1, 2)

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list = []
    upper: list = []
    for seq, out in ((pts, lower), (pts[::-1], upper)):
        for q in seq:
            while len(out) >= 2 and cross(out[-2], out[-1], q) <= 0:
                out.pop()
            out.append(q)
    return np.array(lower[:-1] + upper[:-1], float)


def _shapes(s, role, comps, view):
    """Yield ``(role, kind, data)`` for the parts of ``s`` projected onto ``comps``.

    kinds: ``'box' (lo, hi)``, ``'ellipse' (centre, S)`` with S the projected inverse shape matrix
    (the shadow is ``{y : (y − c)ᵀ S⁻¹ (y − c) ≤ 1}``), ``'points' P`` (projected polytope vertices).
    """
    if s is None or role is None:
        return
    c = list(comps)
    if isinstance(s, (Intersection, Union)):
        if isinstance(s, Intersection) and role != "safe" and all(isinstance(p, BoxSet) for p in s.parts):
            lo = np.max([p.lower for p in s.parts], axis=0)
            hi = np.min([p.upper for p in s.parts], axis=0)
            if np.all(lo <= hi):
                yield from _shapes(BoxSet(lo, hi), role, comps, view)
            return
        for p in s.parts:
            yield from _shapes(p, role, comps, view)
    elif isinstance(s, Complement):
        yield from _shapes(s.inner, _FLIP[role], comps, view)
    elif getattr(s, "dim", 0) <= max(c):
        return  # a set of another dimension: nothing sensible to draw
    elif isinstance(s, BoxSet):
        yield role, "box", (s.lower[c], s.upper[c])
    elif isinstance(s, Ellipsoid):
        S = np.linalg.inv(s.Q)[np.ix_(c, c)]
        yield role, "ellipse", (s.center[c], 0.5 * (S + S.T))
    elif isinstance(s, Polytope) and view is not None and view[0].size == s.dim:
        V = _polytope_vertices(s, *view)
        if V is not None:
            yield role, "points", V[:, c]


def _covers(lo, hi, vlo, vhi) -> bool:
    tol = 1e-9 * (1.0 + np.abs(vhi - vlo))
    return bool(np.all(lo <= vlo + tol) and np.all(hi >= vhi - tol))


def _draw_shape(ax, role, kind, data, comps, view) -> None:
    vlo = vhi = None
    if view is not None:
        vlo, vhi = view[0][list(comps)], view[1][list(comps)]
    label = role if role != "safe" else "safe set"
    if kind == "box":
        lo, hi = data
        if vlo is not None:
            if role == "safe" and _covers(lo, hi, vlo, vhi):
                return  # the safe set is all of X' on these axes: its edges are the plot's
            lo, hi = np.maximum(lo, vlo), np.minimum(hi, vhi)
        if np.any(lo > hi) or not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            return
    elif kind == "ellipse":
        ctr, S = data
        r = np.sqrt(np.maximum(np.diag(S), 0.0))
        lo, hi = ctr - r, ctr + r
    else:
        lo, hi = data.min(axis=0), data.max(axis=0)
    if len(comps) == 1:  # timeline: horizontal bands
        a, b = float(lo[0]), float(hi[0])
        if vlo is not None:
            a, b = max(a, float(vlo[0])), min(b, float(vhi[0]))
            if a > b:
                return
        if role == "safe":
            for y in (a, b):
                if vlo is None or vlo[0] < y < vhi[0]:
                    ax.axhline(y, color=_COLOR["safe"], ls="--", lw=1.0, label=label)
        else:
            ax.axhspan(a, b, color=_COLOR[role], alpha=_BAND_ALPHA[role], lw=0, label=label, zorder=1)
        return
    style = (dict(fill=False, ec=_COLOR["safe"], ls="--", lw=1.0) if role == "safe"
             else dict(color=_COLOR[role], alpha=_ALPHA[role], lw=0))
    if kind == "box":
        ax.add_patch(Rectangle(lo, *(hi - lo), label=label, **style))
    elif kind == "ellipse":
        w, U = np.linalg.eigh(S)
        w = np.maximum(w, 0.0)
        ang = np.degrees(np.arctan2(U[1, 1], U[0, 1]))
        ax.add_patch(Ellipse(ctr, 2 * np.sqrt(w[1]), 2 * np.sqrt(w[0]), angle=ang, label=label, **style))
    else:
        H = _hull(data)
        if H.shape[0] >= 3:
            ax.add_patch(Polygon(H, closed=True, label=label, **style))


def draw_set(ax, s, *, role: str, X=None, axes: Axes | None = None) -> None:
    """Draw ``s`` on ``ax`` as a ``role`` ('target' cyan, 'obstacle' purple, 'safe' dashed green outline).

    ``X``: the view box (a Box, BoxSet or Grid, or ``(lower, upper)``) — shapes are clipped to it and a
    safe set covering it is not outlined.  ``axes``: the two state components to project onto
    (default the first two); a 1-D set is drawn as horizontal bands of a timeline.
    """
    if role not in _ROLES:
        raise ValueError(f"role must be one of {_ROLES}, got {role!r}")
    n = int(getattr(s, "dim", 0) or 0)
    if n < 2:
        _no_timeline_axes(axes, f"the set {s!r}")
    comps = _components(axes, max(n, 1), f"the set {s!r}")
    view = _view(X)
    for r, kind, data in _shapes(s, role, comps, view):
        _draw_shape(ax, r, kind, data, comps, view)


# --- domains --------------------------------------------------------------------------------------------
def _column_share(grid, winning: np.ndarray, comps) -> np.ndarray:
    """Share of winning cells in each column over the axes not in ``comps``; shape ``grid.shape[comps]``."""
    W = np.asarray(winning, bool).reshape(grid.shape)
    k = len(comps)
    W = np.moveaxis(W, list(comps), list(range(k)))
    return W.reshape(W.shape[:k] + (-1,)).mean(axis=-1)


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1) - 1))


def _sets_of(spec):
    return getattr(spec, "safe", None), getattr(spec, "target", None)


def _named_regions(spec) -> dict:
    """The regions a Recurrence / LTL / DBA / DPA spec names (``R1, R2, …`` for Recurrence's targets)."""
    if spec is None or getattr(spec, "kind", None) not in ("recurrence", "ltl", "buchi", "parity"):
        return {}
    from .specs import spec_regions

    return spec_regions(spec)


def _shape_centre(kind, data) -> np.ndarray:
    if kind == "box":
        return 0.5 * (data[0] + data[1])
    if kind == "ellipse":
        return np.asarray(data[0], float)
    return np.asarray(data, float).mean(axis=0)


def _draw_regions(ax, spec, comps, view) -> None:
    """Each named region as a target shape, labelled by its name at its (projected) centre."""
    for nm, region in _named_regions(spec).items():
        shapes = list(_shapes(region, "target", comps, view))
        for r, kind, data in shapes:
            _draw_shape(ax, r, kind, data, comps, view)
        own = [(k, d) for r, k, d in shapes if r == "target"]
        if not own:
            continue
        at = _shape_centre(*own[0])
        style = dict(fontsize=8, fontweight="bold", ha="center", va="center", zorder=4,
                     bbox=dict(boxstyle="round,pad=0.15", fc="white", ec="none", alpha=0.7))
        if len(comps) == 1:   # timeline: the name at the band's height, at the right edge
            ax.text(0.97, float(at[0]), nm, transform=ax.get_yaxis_transform(), **style)
        else:
            ax.text(float(at[0]), float(at[1]), nm, **style)


def _visit_order(spec, samples: np.ndarray, max_marks: int = 6) -> list[tuple[int, str]]:
    """``(sample, region)`` of the entries into the spec's named regions along one sampled trace
    ``samples (T+1, n)`` in time order (a sample inside a region whose previous sample was not), at most
    ``max_marks`` of them: the patrol / sequencing order the closed-loop figure numbers."""
    regions = _named_regions(spec)
    if not regions:
        return []
    inside = np.stack([np.asarray(R.contains(samples), bool) for R in regions.values()], axis=1)   # (T+1, k)
    enter = inside & ~np.vstack([np.zeros((1, inside.shape[1]), bool), inside[:-1]])
    ks, js = np.nonzero(enter)          # row-major: time order, then region order
    names = list(regions)
    return [(int(k), names[j]) for k, j in zip(ks[:max_marks], js[:max_marks])]


def _draw_visit_order(ax, spec, samples: np.ndarray, times: np.ndarray, comps) -> None:
    """Numbered markers (1, 2, …) at the entries into the named regions along one trace."""
    for num, (k, _region) in enumerate(_visit_order(spec, samples), 1):
        x = samples[k, list(comps)]
        xy = (float(times[k]), float(x[0])) if len(comps) == 1 else (float(x[0]), float(x[1]))
        ax.plot(*xy, "o", ms=9, mfc="white", mec="k", mew=0.8, zorder=5)
        ax.annotate(str(num), xy, ha="center", va="center", fontsize=6, zorder=6)


def domain(ax, grid, winning: np.ndarray, spec=None, *, title: str = "", axes: Axes | None = None,
           labels=None) -> tuple[int, ...]:
    """Grey winning domain of a grid controller (any dimension), with the spec's obstacles and target.

    ``labels``: the state names (default ``x0, x1, …``; :attr:`ControlSystem.state_labels`).

    Returns the drawn state components: ``axes`` (default ``(0, 1)``), or ``(0,)`` for a 1-D grid,
    which is drawn as a timeline (state on the vertical axis; time is left to the caller).
    """
    n = grid.dim
    winning = np.asarray(winning, bool).reshape(-1)
    if winning.size != grid.size:
        raise ValueError(f"winning has {winning.size} entries but the grid {grid!r} has {grid.size} points")
    if n < 2:
        _no_timeline_axes(axes, f"the grid {grid!r}")
    comps = _components(axes, n, f"the grid {grid!r}")
    names = list(labels) if labels is not None and len(labels) == n else [f"x{k}" for k in range(n)]
    share = _column_share(grid, winning, comps)
    view = (grid.lower, grid.upper)
    c = list(comps)
    lo_c, hi_c = grid.first[c] - grid.eta[c], grid.last[c] + grid.eta[c]
    if len(comps) == 1:
        for a, b in _runs(share > 0):
            y0 = float(grid.first[0] + grid.spacing[0] * a - grid.eta[0])
            y1 = float(grid.first[0] + grid.spacing[0] * b + grid.eta[0])
            ax.axhspan(y0, y1, color="0.9", lw=0, zorder=0.5)
            ax.axhspan(y0, y1, xmin=0.0, xmax=0.035, color="0.45", lw=0, zorder=1.5, label="domain")
        ax.set_ylim(grid.lower[0], grid.upper[0])
        ax.set_ylabel(names[0])
    else:
        shade = np.where(share > 0, 0.92 - 0.12 * share, 1.0).T
        ax.imshow(shade, origin="lower", extent=[lo_c[0], hi_c[0], lo_c[1], hi_c[1]], cmap="gray", vmin=0,
                  vmax=1, interpolation="nearest")
    if spec is not None:
        safe, target = _sets_of(spec)
        for s, role in ((safe, "safe"), (target, "target")):
            for r, kind, data in _shapes(s, role, comps, view):
                _draw_shape(ax, r, kind, data, comps, view)
        _draw_regions(ax, spec, comps, view)
    if len(comps) == 2:
        i, j = comps
        ax.set_xlim(grid.lower[i], grid.upper[i])
        ax.set_ylim(grid.lower[j], grid.upper[j])
        ax.set_xlabel(names[i])
        ax.set_ylabel(names[j])
        spans = grid.upper[c] - grid.lower[c]
        ratio = spans[1] / spans[0] if spans[0] > 0 else np.inf
        ax.set_aspect("equal" if 0.25 <= ratio <= 4 else "auto")
        if n > 2:
            rest = ", ".join(names[k] for k in range(n) if k not in comps)
            title = f"{title} (max over {rest})" if title else f"max over {rest}"
    if title:
        ax.set_title(title, fontsize=9)
    return comps


# --- figures --------------------------------------------------------------------------------------------
def _lines(ax, traces: list, **style) -> None:
    """Polylines ``traces`` (each ``(T, 2)``) as one LineCollection (axis limits are set by the caller)."""
    if traces:
        from matplotlib.collections import LineCollection

        ax.add_collection(LineCollection(traces, **style))


def _finish(fig, path):
    fig.tight_layout()
    # tight_layout leaves a placeholder layout engine behind, and savefig then runs a dry draw of the
    # whole figure before the real one (every tick and text laid out twice: 0.5 s of Fig. 5's 1.6 s with
    # 16 panels); the subplot positions it computed stay
    fig.set_layout_engine(None)
    if path:
        fig.savefig(path, dpi=110)
        plt.close(fig)
    return fig


def _panel_figure(k: int, size: float, max_cols: int = 4):
    k = max(int(k), 1)
    cols = min(k, max_cols)
    rows = math.ceil(k / cols)
    fig, axs = plt.subplots(rows, cols, figsize=(size * cols, size * rows), squeeze=False)
    if k > 1:
        # at most 5 ticks per axis: matplotlib's default put 9 labels (-2.0, -1.5, … 2.0) on a 4-inch
        # panel, touching each other, and laying out tick labels is most of a panel figure's time
        # (Fig. 5 of 16 panels: 2.40–2.49 s → 1.92–2.15 s)
        from matplotlib.ticker import MaxNLocator

        for ax in axs.flat:
            ax.xaxis.set_major_locator(MaxNLocator(4))
            ax.yaxis.set_major_locator(MaxNLocator(4))
    return fig, axs.ravel()


def _empty(path, what: str):
    fig, axs = _panel_figure(1, 3.2)
    axs[0].axis("off")
    axs[0].text(0.5, 0.5, what, ha="center", va="center", fontsize=9, transform=axs[0].transAxes)
    return _finish(fig, path)


def _times(result):
    """Times of the samples and of the dense points, and the time axis' label."""
    stats = getattr(result, "stats", None) or {}
    tau = stats.get("tau")
    T = result.samples.shape[1] - 1
    step = float(tau) if tau else 1.0
    return (np.arange(T + 1) * step, np.linspace(0.0, T * step, result.dense.shape[1]),
            f"t [{stats.get('time_unit', 's')}]" if tau else "sample")


def _check_max(max_panels: int) -> None:
    if not isinstance(max_panels, (int, np.integer)) or max_panels < 1:
        raise ValueError(f"max_panels must be an integer >= 1, got {max_panels!r}")


def closed_loop(result, *, names=None, path=None, axes: Axes | None = None, max_panels: int = 16):
    """Paper Fig. 4: per-subsystem panels, domain grey, continuous (red) and abstract (blue) trajectories.

    At most ``max_panels`` panels (the first subsystems of ``names``; 4 per row); 1-D subsystems as
    timelines, others projected onto ``axes``.
    """
    _check_max(max_panels)
    names = list(result.names if names is None else names)
    unknown = [n for n in names if n not in result.names]
    if unknown:
        raise ValueError(f"names: unknown subsystem(s) {unknown}; the result records {list(result.names)}")
    total = len(names)
    names = names[:max_panels]
    if not names:
        return _empty(path, "no subsystems to plot")
    idx = [result.names.index(n) for n in names]
    dims = [result.locals[i].grid.dim for i in idx]
    _check_network_axes(axes, dims, names)
    ts, td, tlabel = _times(result)
    fig, axs = _panel_figure(len(names), 3.2)
    for ax, name, i, n in zip(axs, names, idx, dims):
        local, off = result.locals[i], result.offsets[i]
        comps = domain(ax, local.grid, local.controller.winning, local.spec, title=name,
                       labels=local.abstraction.params.get("state_labels"),
                       axes=axes if n > 1 else None)
        cols = [off + k for k in comps]
        if result.dense.shape[0]:
            # one artist per kind of mark for all runs (an artist per run made 16 panels × 120 runs ×
            # 3 artists: 3.5 s to lay out and render)
            xs, xa = result.dense[:, :, cols], result.abstract[:, :, cols]     # (runs, times, 1 or 2)
            if len(cols) == 1:
                _lines(ax, [np.column_stack([td, x[:, 0]]) for x in xs], colors="r", linewidths=0.8)
                ax.plot(np.tile(ts, xa.shape[0]), xa[:, :, 0].ravel(), "b.", ms=1.5)
                ax.plot(np.full(xs.shape[0], td[0]), xs[:, 0, 0], "o", color="#2ca02c", ms=4)
            else:
                _lines(ax, list(xs), colors="r", linewidths=0.8)
                ax.plot(xa[:, :, 0].ravel(), xa[:, :, 1].ravel(), "b.", ms=1.5)
                ax.plot(xs[:, 0, 0], xs[:, 0, 1], "o", color="#2ca02c", ms=4)
        if result.samples.shape[0]:   # the order of the visits to the named regions along the first run
            n_i = local.grid.dim
            _draw_visit_order(ax, local.spec, result.samples[0][:, off:off + n_i], ts, comps)
        if len(cols) == 1:
            ax.set_xlabel(tlabel)
            if td[-1] > 0:
                ax.set_xlim(0.0, td[-1])
    for ax in axs[len(names):]:
        ax.axis("off")
    if total > len(names):
        fig.suptitle(f"first {len(names)} of {total} subsystems", fontsize=9)
    return _finish(fig, path)


def all_trajectories(result, *, path=None, max_lines: int = 4000, axes: Axes | None = None,
                     max_panels: int = 16):
    """Paper Fig. 5: every subsystem's continuous trajectories, one panel per kind of subsystem.

    A kind is the name's prefix before ``_`` (and the state dimension); its first member's domain is
    drawn.  At most ``max_panels`` kinds (4 panels per row) and ``max_lines`` trajectories per panel.
    """
    _check_max(max_panels)
    kinds: dict[tuple[str, int], list[int]] = {}
    for i, nm in enumerate(result.names):
        kinds.setdefault((nm.split("_")[0], result.locals[i].grid.dim), []).append(i)
    if not kinds:
        return _empty(path, "no subsystems to plot")
    keys = sorted(kinds)
    total = len(keys)
    keys = keys[:max_panels]
    _check_network_axes(axes, [n for _, n in keys], [f"{k}_*" for k, _ in keys])
    mixed = len({k for k, _ in keys}) < len(keys)
    ts, td, tlabel = _times(result)
    fig, axs = _panel_figure(len(keys), 4.2)
    for ax, key in zip(axs, keys):
        kind, n = key
        idx = kinds[key]
        local = result.locals[idx[0]]
        # a kind of one subsystem is named as it is ('a', 'r3'), a kind of several by its prefix ('s1_*')
        label = result.names[idx[0]] if len(idx) == 1 else f"{kind}_*"
        title = f"{label} ({len(idx)} subsystem{'s' if len(idx) != 1 else ''}{f', {n}-D' if mixed else ''})"
        comps = domain(ax, local.grid, local.controller.winning, local.spec, title=title,
                       labels=local.abstraction.params.get("state_labels"),
                       axes=axes if n > 1 else None)
        traces = []
        for i in idx:
            cols = [result.offsets[i] + k for k in comps]
            for r in range(min(result.dense.shape[0], max_lines - len(traces))):
                xs = result.dense[r][:, cols]
                traces.append(np.column_stack([td, xs[:, 0]]) if len(cols) == 1 else xs)
        # one collection, the colour cycle per trace as separate lines would get it
        # (as RGBA rows: 4000 colour names were parsed one by one, 0.12 s of the figure)
        cycle = to_rgba_array(plt.rcParams["axes.prop_cycle"].by_key().get("color", ["C0"]))
        _lines(ax, traces, colors=cycle[np.arange(len(traces)) % len(cycle)], linewidths=0.4, alpha=0.6)
        if len(comps) == 1:
            ax.set_xlabel(tlabel)
            if td[-1] > 0:
                ax.set_xlim(0.0, td[-1])
    for ax in axs[len(keys):]:
        ax.axis("off")
    if total > len(keys):
        fig.suptitle(f"first {len(keys)} of {total} kinds of subsystem", fontsize=9)
    return _finish(fig, path)


def design_sizes(design, *, path=None, axes: Axes | None = None):
    """Tuned parameters and predicted abstraction sizes per distinct subsystem, and the τ scan.

    ``axes`` is accepted (and checked) for a uniform signature; this figure has no state axes.
    """
    _pair(axes)
    fig, axs = plt.subplots(1, 2, figsize=(10, 3.6))
    rows = design.distinct_rows()
    rel = getattr(design, "relations", ("bisimulation",) * len(design.names))
    growth = np.array([rel[i] == "growth" for i in rows], bool)   # no ε: the relation is the cell
    labels = [design.names[i] + ("\n(growth)" if g else "") for i, g in zip(rows, growth)]
    x = np.arange(len(rows))
    ax = axs[0]
    ax.bar(x - 0.25, np.where(growth, 0.0, design.epsilon[rows]), 0.25, label="ε")
    ax.bar(x, 10 * design.eta[rows], 0.25, label="10·η")
    ax.bar(x + 0.25, design.omega[rows], 0.25, label="ω")
    ax.set_xticks(x, labels, fontsize=8 if len(rows) <= 8 else 6, rotation=0 if len(rows) <= 8 else 60)
    ax.legend(fontsize=8)
    ax.set_title(f"τ = {design.tau:.4g}", fontsize=9)
    ax = axs[1]
    scan = np.array(design.scan, float).reshape(-1, 2)
    scan = scan[np.all(np.isfinite(scan), axis=1) & (scan[:, 1] > 0)]
    if scan.size:
        ax.semilogy(scan[:, 0], scan[:, 1], "o-")
        ax.axvline(design.tau, color="k", ls=":")
    ax.set_xlabel("τ")
    ax.set_ylabel("predicted transitions (the tuner's objective)")
    return _finish(fig, path)
