"""Summaries of a closed loop over many subsystems (issue 11): the report of a network of 10⁵
subsystems cannot list each one, so it gives per-subsystem figures as histograms, the worst cases by
name, and draws a sample of at most 20 of the recorded subsystems.

Every figure here is computed from the simulation's own per-subsystem arrays (``reach_step`` over
all runs, ``subsystem_margin``), with numpy over all subsystems at once.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

__all__ = ["LARGE_NETWORK", "SAMPLE", "per_subsystem", "worst", "histogram", "sample_result",
           "summary_markdown", "summary_figure"]

LARGE_NETWORK = 40   # subsystems above which the report summarizes instead of one row per subsystem
SAMPLE = 20          # subsystems drawn in the figures of a large network


def per_subsystem(cl, tau: float) -> dict[str, np.ndarray]:
    """Per subsystem (shape ``(N,)``): ``reach`` — the latest first-reach time over all runs (``inf`` when
    some run never reached; NaN for specs without a reach time, e.g. safety), and ``margin`` — the
    smallest dense-time distance to the unsafe set over all runs (NaN when the simulation did not
    record it)."""
    rs = np.asarray(cl.reach_step)
    N = rs.shape[1]
    late = rs.max(axis=0).astype(float) * tau
    never = (rs < 0).any(axis=0)
    reach = np.where(never, np.inf, late)
    margin = (np.full(N, np.nan) if getattr(cl, "subsystem_margin", None) is None
              else np.asarray(cl.subsystem_margin, float).reshape(N))
    return {"reach": reach, "margin": margin}


def worst(names, values: np.ndarray, k: int = 10, *, largest: bool) -> list[tuple[str, float]]:
    """The ``k`` worst ``(name, value)`` pairs (largest or smallest values first; NaN skipped), found by
    ``argpartition`` — O(N), not a sort of all subsystems."""
    v = np.asarray(values, float)
    ok = np.flatnonzero(~np.isnan(v))
    if ok.size == 0:
        return []
    key = -v[ok] if largest else v[ok]
    k = min(k, ok.size)
    part = ok[np.argpartition(key, k - 1)[:k]]
    part = part[np.argsort(-v[part] if largest else v[part], kind="stable")]
    return [(names[i], float(v[i])) for i in part]


def histogram(values: np.ndarray, bins: int = 20) -> dict:
    """Counts of the finite values in ``bins`` equal bins, plus how many were infinite or NaN."""
    v = np.asarray(values, float)
    fin = v[np.isfinite(v)]
    if fin.size == 0:
        return {"edges": [], "counts": [], "infinite": int(np.isinf(v).sum()), "missing": int(np.isnan(v).sum())}
    lo, hi = float(fin.min()), float(fin.max())
    counts, edges = np.histogram(fin, bins=bins, range=(lo, hi if hi > lo else lo + 1e-12))
    return {"edges": edges.tolist(), "counts": counts.tolist(), "infinite": int(np.isinf(v).sum()),
            "missing": int(np.isnan(v).sum())}


def sample_result(cl, k: int = SAMPLE):
    """The closed-loop result restricted to at most ``k`` of its recorded subsystems, evenly spaced
    over them (the recorded ones are themselves spread over the network), for the figures."""
    n = len(cl.names)
    if n <= k:
        return cl
    pick = np.unique(np.linspace(0, n - 1, k).round().astype(np.int64))
    width = np.array([lc.grid.dim for lc in cl.locals])   # each recorded subsystem's state columns
    cols = np.concatenate([np.arange(cl.offsets[i], cl.offsets[i] + width[i]) for i in pick])
    offs = np.concatenate([[0], np.cumsum(width[pick])[:-1]]).astype(int).tolist()
    return replace(cl, names=[cl.names[i] for i in pick], offsets=offs, locals=[cl.locals[i] for i in pick],
                   dense=cl.dense[..., cols], samples=cl.samples[..., cols], abstract=cl.abstract[..., cols])


def summary_markdown(net, cl, tau: float, unit: str, *, k: int = 10) -> tuple[list[str], dict]:
    """Markdown lines and a JSON-able dict: histograms of reach times and margins, the worst cases."""
    per = per_subsystem(cl, tau)
    names = net.names
    late = worst(names, np.where(np.isinf(per["reach"]), np.nan, per["reach"]), k, largest=True)
    tight = worst(names, per["margin"], k, largest=False)
    never = [names[i] for i in np.flatnonzero(np.isinf(per["reach"]))[:k]]
    data = {"subsystems": len(names), "reach_time": histogram(per["reach"]), "margin": histogram(per["margin"]),
            "latest_reach": late, "smallest_margin": tight, "never_reached": never,
            "never_reached_count": int(np.isinf(per["reach"]).sum())}
    md = ["## Per-subsystem summary", "",
          f"{len(names)} subsystems: reach time = the latest first visit of the target over all "
          f"{cl.stats.get('runs', '?')} runs, margin = the smallest dense-time distance to the unsafe set "
          "(histograms in summary.png).", ""]
    if data["never_reached_count"]:
        md += [f"Never reached in some run: {data['never_reached_count']} subsystems, e.g. {', '.join(never)}.", ""]
    md += ["| latest reach | time | smallest margin | margin |", "|---|---|---|---|"]
    for a, b in zip(late + [None] * max(0, len(tight) - len(late)), tight + [None] * max(0, len(late) - len(tight))):
        md.append(f"| {a[0] if a else ''} | {f'{a[1]:.4g} {unit}' if a else ''} | {b[0] if b else ''} | "
                  f"{f'{b[1]:.4g}' if b else ''} |")
    md.append("")
    return md, data


def summary_figure(cl, tau: float, unit: str, *, path) -> None:
    """Two histograms over all subsystems: reach times and margins."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    per = per_subsystem(cl, tau)
    fig, axs = plt.subplots(1, 2, figsize=(10, 3.6))
    for ax, key, label in ((axs[0], "reach", f"latest reach time over the runs [{unit}]"),
                           (axs[1], "margin", "smallest dense-time margin")):
        v = per[key][np.isfinite(per[key])]
        if v.size:
            ax.hist(v, bins=30, color="tab:blue")
        else:
            ax.text(0.5, 0.5, "no data", ha="center", transform=ax.transAxes)
        ax.set_xlabel(label)
        ax.set_ylabel("subsystems")
    fig.suptitle(f"{per['reach'].size} subsystems")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
