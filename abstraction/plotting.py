"""All figures (the only module that imports matplotlib; algorithm modules never do).

``domain`` draws a 2-D controller domain (grey), obstacles and targets; ``closed_loop`` draws the
paper's Fig. 4 (one panel per subsystem, continuous and abstract trajectories); ``all_trajectories``
its Fig. 5; ``design_sizes`` the parameter/abstraction-size figure.
"""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Ellipse, Rectangle  # noqa: E402

from designer.spec import BoxSet, Complement, Ellipsoid, Intersection, Union  # noqa: E402

__all__ = ["domain", "closed_loop", "all_trajectories", "design_sizes", "draw_set"]


def draw_set(ax, s, *, role: str, X=None) -> None:
    """Draw ``s`` on ``ax``: ``role`` 'target' (cyan) or 'obstacle' (purple); complements are obstacles."""
    if isinstance(s, Intersection) or isinstance(s, Union):
        for p in s.parts:
            draw_set(ax, p, role=role, X=X)
    elif isinstance(s, Complement):
        draw_set(ax, s.inner, role="obstacle" if role != "obstacle" else "target", X=X)
    elif isinstance(s, BoxSet) and role == "obstacle":
        lo, hi = s.lower[:2], s.upper[:2]
        ax.add_patch(Rectangle(lo, *(hi - lo), color="#7b3294", alpha=0.7, lw=0, label="obstacle"))
    elif isinstance(s, Ellipsoid):
        w, U = np.linalg.eigh(np.linalg.inv(s.Q[:2, :2]))
        ang = np.degrees(np.arctan2(U[1, 1], U[0, 1]))
        ax.add_patch(Ellipse(s.center[:2], 2 * np.sqrt(w[1]), 2 * np.sqrt(w[0]), angle=ang, color="#00bcd4",
                             alpha=0.8, lw=0, label="target"))


def domain(ax, grid, winning: np.ndarray, spec=None, *, title: str = "") -> None:
    """Grey winning domain of a 2-D grid controller, with the spec's obstacle and target."""
    img = winning.reshape(grid.shape).T.astype(float)
    ext = [grid.first[0] - grid.eta[0], grid.last[0] + grid.eta[0], grid.first[1] - grid.eta[1],
           grid.last[1] + grid.eta[1]]
    ax.imshow(np.where(img > 0, 0.8, 1.0), origin="lower", extent=ext, cmap="gray", vmin=0, vmax=1,
              interpolation="nearest")
    if spec is not None:
        draw_set(ax, spec.safe, role="safe")
        draw_set(ax, spec.target, role="target")
    ax.set_xlim(grid.lower[0], grid.upper[0])
    ax.set_ylim(grid.lower[1], grid.upper[1])
    ax.set_aspect("equal")
    if title:
        ax.set_title(title, fontsize=9)


def _finish(fig, path):
    fig.tight_layout()
    if path:
        fig.savefig(path, dpi=110)
        plt.close(fig)
    return fig


def closed_loop(result, *, names=None, path=None):
    """Paper Fig. 4: per-subsystem panels, domain grey, continuous (red) and abstract (blue) trajectories."""
    names = list(result.names if names is None else names)
    cols = min(len(names), 4)
    rows = int(np.ceil(len(names) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 3.2 * rows), squeeze=False)
    for ax, name in zip(axes.ravel(), names):
        i = result.names.index(name)
        local = result.locals[i]
        domain(ax, local.grid, local.controller.winning, local.spec, title=name)
        for r in range(result.dense.shape[0]):
            xs = result.dense[r, :, result.offsets[i]:result.offsets[i] + 2]
            ax.plot(xs[:, 0], xs[:, 1], "r-", lw=0.8)
            xa = result.abstract[r, :, result.offsets[i]:result.offsets[i] + 2]
            ax.plot(xa[:, 0], xa[:, 1], "b.", ms=1.5)
            ax.plot(*xs[0], "o", color="#2ca02c", ms=4)
    for ax in axes.ravel()[len(names):]:
        ax.axis("off")
    return _finish(fig, path)


def all_trajectories(result, *, path=None, max_lines: int = 4000):
    """Paper Fig. 5: every subsystem's continuous trajectories on one pair of axes per kind of subsystem."""
    kinds = sorted({n.split("_")[0] for n in result.names})
    fig, axes = plt.subplots(1, len(kinds), figsize=(4.2 * len(kinds), 4.2), squeeze=False)
    for ax, kind in zip(axes.ravel(), kinds):
        idx = [i for i, n in enumerate(result.names) if n.split("_")[0] == kind]
        local = result.locals[idx[0]]
        domain(ax, local.grid, local.controller.winning, local.spec, title=f"{kind}_* ({len(idx)} subsystems)")
        count = 0
        for i in idx:
            for r in range(result.dense.shape[0]):
                if count >= max_lines:
                    break
                xs = result.dense[r, :, result.offsets[i]:result.offsets[i] + 2]
                ax.plot(xs[:, 0], xs[:, 1], "-", lw=0.4, alpha=0.6)
                count += 1
    return _finish(fig, path)


def design_sizes(design, *, path=None):
    """Tuned parameters and predicted abstraction sizes per distinct subsystem, and the τ scan."""
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    rows = design.distinct_rows()
    labels = [design.names[i] for i in rows]
    x = np.arange(len(rows))
    ax = axes[0]
    ax.bar(x - 0.25, design.epsilon[rows], 0.25, label="ε")
    ax.bar(x, 10 * design.eta[rows], 0.25, label="10·η")
    ax.bar(x + 0.25, design.omega[rows], 0.25, label="ω")
    ax.set_xticks(x, labels, fontsize=8)
    ax.legend(fontsize=8)
    ax.set_title(f"τ = {design.tau:.4g}", fontsize=9)
    ax = axes[1]
    scan = np.array(design.scan)
    if scan.size:
        ax.semilogy(scan[:, 0], scan[:, 1], "o-")
        ax.axvline(design.tau, color="k", ls=":")
    ax.set_xlabel("τ")
    ax.set_ylabel("predicted (state, input) pairs")
    return _finish(fig, path)
