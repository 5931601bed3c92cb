r"""Compiled kernels for the reachability and safety fixed points (numba), linear in the transitions.

The vectorized layered BFS of :mod:`abstraction.synthesis` pays O(grid) per layer (a summed-area
table and a frontier dilation), which dominates for problems with hundreds of layers (the vehicle
benchmark: 474).  A worklist cannot be vectorized, so this kernel runs it compiled:

*Watched cells.*  Every pair (s, u) scans its post box in a fixed raster order and waits on the
first cell that is not yet *processed* (a cell is processed when the BFS pops it; cells are popped
in nondecreasing steps).  When that cell is popped, the pair resumes the scan.  Reaching the end of
the box means every successor has steps ≤ k, the current layer, so the pair is ready with worst-case
value k + 1 — and since pairs become ready in nondecreasing k, the first ready pair of a state gives
its minimal worst-case steps (the same value as the layered BFS).  Each pair's scan position only
moves forward, so the total work is Σ post sizes = the number of transitions, plus O(pairs).

*Safety by predecessor counting* (:func:`safety_fixed_point`).  A pair is *alive* while its whole post
lies in Z; a state stays while it has an alive pair.  The initial alive set is one summed-area pass
over Z₀ = B (done by the caller, vectorized).  The reverse edges of the alive pairs (cell → pairs
whose post contains it) are built in two compiled passes (count, fill) as CSR arrays, transitions × 4
bytes.  Each state that loses its last alive pair is removed and queued once; popping it kills every
alive pair on its reverse list.  Work and memory are linear in the transitions, whatever the drift
of the dynamics (a window search around removed cells would pay for the distance posts travel).  The
result is νZ.B ∩ Pre(Z) with the maximally permissive alive pairs, the same as the sweeping numpy
engine (tested).
"""

from __future__ import annotations

import numpy as np

try:
    import numba

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - numba is a dependency; the numpy engine remains usable
    HAVE_NUMBA = False

__all__ = ["HAVE_NUMBA", "reach_watch", "reach_fixed_point", "safety_worklist", "safety_fixed_point"]


def _source_slice_py(s, shape, dep_axes, slice_strides, multi):
    """Unravel flat state ``s`` into ``multi`` (in place, C order) and return its slice index (the raveled
    multi-index on the non-translation-invariant axes)."""
    r = s
    for k in range(shape.size - 1, -1, -1):
        multi[k] = r % shape[k]
        r //= shape[k]
    sl = 0
    for j in range(dep_axes.size):
        sl += multi[dep_axes[j]] * slice_strides[j]
    return sl


if HAVE_NUMBA:
    _source_slice = numba.njit(cache=True, nogil=True, inline="always")(_source_slice_py)
else:  # pragma: no cover
    _source_slice = _source_slice_py


def _reach_watch_py(shape, relative, dep_axes, slice_strides, lo_arr, hi_arr, valid, allowed, has_allowed,
                    target, within, M, nxt, wid, off):
    n = shape.size
    S = target.size
    strides = np.ones(n, np.int64)
    for k in range(n - 2, -1, -1):
        strides[k] = strides[k + 1] * shape[k + 1]
    steps = np.full(S, -1, np.int32)
    choice = np.full(S, -1, np.int32)
    adm = np.zeros((S, (M + 7) // 8), np.uint8)
    head = np.full(S, -1, np.int64)          # watch list of each cell (pair ids)
    # per pair (arrays from the caller, in the smallest dtypes that fit): the watch-list link, the
    # box's widths and the odometer of its raster scan (the cell index itself is tracked incrementally)
    processed = np.zeros(S, np.bool_)
    multi = np.zeros(n, np.int64)
    # attach every usable pair of a candidate state to the first cell of its box
    for s in range(S):
        if not within[s] or target[s]:
            continue
        sl = _source_slice(s, shape, dep_axes, slice_strides, multi)
        for u in range(M):
            if not valid[sl, u] or (has_allowed and not allowed[s, u]):
                continue
            p = s * M + u
            first = 0
            ok = True
            for k in range(n):
                lo = lo_arr[sl, u, k]
                hi = hi_arr[sl, u, k]
                if relative[k]:
                    lo += multi[k]
                    hi += multi[k]
                if lo < 0 or hi >= shape[k]:
                    ok = False
                    break
                first += lo * strides[k]
                wid[p, k] = hi - lo + 1
            if not ok:
                continue
            nxt[p] = head[first]
            head[first] = p
    # BFS over cells in nondecreasing steps (FIFO)
    queue = np.empty(S, np.int64)
    qh = 0
    qt = 0
    for s in range(S):
        if target[s] and within[s]:
            steps[s] = 0
            queue[qt] = s
            qt += 1
    while qh < qt:
        t = queue[qh]
        qh += 1
        processed[t] = True
        k_t = steps[t]
        p = head[t]
        head[t] = -1
        while p != -1:
            p_next = nxt[p]
            # the odometer points at cell t (just processed): advance it until an unprocessed cell
            cell = t
            blocked = -1
            while True:
                k = n - 1
                while k >= 0:
                    off[p, k] += 1
                    cell += strides[k]
                    if off[p, k] < wid[p, k]:
                        break
                    cell -= wid[p, k] * strides[k]
                    off[p, k] = 0
                    k -= 1
                if k < 0:
                    break                 # wrapped around: the whole box is processed
                if not processed[cell]:
                    blocked = cell
                    break
            if blocked >= 0:
                nxt[p] = head[blocked]
                head[blocked] = p
            else:
                s = p // M
                u = p - s * M
                if steps[s] < 0:
                    steps[s] = k_t + 1
                    choice[s] = u
                    queue[qt] = s
                    qt += 1
                if steps[s] == k_t + 1:
                    adm[s, u >> 3] |= np.uint8(128 >> (u & 7))
            p = p_next
    return steps, choice, adm


if HAVE_NUMBA:
    reach_watch = numba.njit(cache=True, nogil=True)(_reach_watch_py)
else:  # pragma: no cover
    reach_watch = _reach_watch_py


def reach_fixed_point(shape, relative, dep_axes, slice_strides, lo_arr, hi_arr, valid, allowed, target, within, M):
    """Allocate the per-pair work arrays in the narrowest dtypes and run :func:`reach_watch`."""
    S = int(np.prod(shape))
    P = S * M
    n = len(shape)
    nxt = np.full(P, -1, np.int32 if P < 2**31 - 1 else np.int64)
    widest = int(np.max(hi_arr.astype(np.int64) - lo_arr.astype(np.int64), initial=0)) + 1
    wdt = np.uint8 if widest < 255 else (np.int16 if widest < 2**15 - 1 else np.int32)
    wid = np.zeros((P, n), wdt)
    off = np.zeros((P, n), wdt)
    return reach_watch(shape, relative, dep_axes, slice_strides, lo_arr, hi_arr, valid,
                       allowed if allowed is not None else np.ones((1, 1), bool), allowed is not None,
                       target, within, M, nxt, wid, off)


def _box_cells_py(shape, strides, relative, dep_axes, slice_strides, lo_arr, hi_arr, alive, Z, rev_ptr, rev_idx,
                  fill):
    """Pass over the cells of every alive pair's post: count them per cell, or (``fill``) write the pair
    ids into the reverse-edge lists ``rev_idx[rev_ptr[c]:rev_ptr[c+1]]`` (``rev_ptr`` is advanced)."""
    n = shape.size
    S = Z.size
    M = alive.shape[1]
    multi = np.zeros(n, np.int64)
    lo = np.zeros(n, np.int64)
    hi = np.zeros(n, np.int64)
    cur = np.zeros(n, np.int64)
    for s in range(S):
        if not Z[s]:
            continue
        sl = _source_slice(s, shape, dep_axes, slice_strides, multi)
        for u in range(M):
            if not alive[s, u]:
                continue
            cell = 0
            for k in range(n):
                lo[k] = lo_arr[sl, u, k]
                hi[k] = hi_arr[sl, u, k]
                if relative[k]:
                    lo[k] += multi[k]
                    hi[k] += multi[k]
                cur[k] = lo[k]
                cell += lo[k] * strides[k]
            p = s * M + u
            while True:
                if fill:
                    rev_idx[rev_ptr[cell]] = p
                    rev_ptr[cell] += 1
                else:
                    rev_ptr[cell + 1] += 1
                k = n - 1
                while k >= 0:
                    cur[k] += 1
                    cell += strides[k]
                    if cur[k] <= hi[k]:
                        break
                    cell -= (hi[k] - lo[k] + 1) * strides[k]
                    cur[k] = lo[k]
                    k -= 1
                if k < 0:
                    break


def _safety_worklist_py(alive, Z, rev_ptr, rev_idx):
    """Predecessor counting: remove states without alive pairs; a removed cell kills the pairs that
    list it.  ``rev_ptr``/``rev_idx``: CSR reverse edges (cell → pair ids) of the alive pairs."""
    S = Z.size
    M = alive.shape[1]
    count = np.zeros(S, np.int32)
    queue = np.empty(S, np.int64)
    qt = 0
    for s in range(S):
        if Z[s]:
            c = 0
            for u in range(M):
                if alive[s, u]:
                    c += 1
            count[s] = c
            if c == 0:
                Z[s] = False
                queue[qt] = s
                qt += 1
    qh = 0
    while qh < qt:
        c = queue[qh]
        qh += 1
        for e in range(rev_ptr[c], rev_ptr[c + 1]):
            p = rev_idx[e]
            s = p // M
            u = p - s * M
            if alive[s, u]:
                alive[s, u] = False
                count[s] -= 1
                if count[s] == 0:
                    Z[s] = False
                    queue[qt] = s
                    qt += 1
    return qt


if HAVE_NUMBA:
    box_cells = numba.njit(cache=True, nogil=True)(_box_cells_py)
    safety_worklist = numba.njit(cache=True, nogil=True)(_safety_worklist_py)
else:  # pragma: no cover
    box_cells = _box_cells_py
    safety_worklist = _safety_worklist_py


def safety_fixed_point(shape, relative, dep_axes, slice_strides, lo_arr, hi_arr, alive, Z):
    """νZ.Z₀ ∩ Pre(Z) in place on ``alive (S, M)`` (pairs whose post ⊆ Z₀) and ``Z (S,)``.

    Builds the reverse edges of the alive pairs (one count pass, one fill pass: transitions × 4 or
    8 bytes), then runs the worklist.  Returns the number of removed states.
    """
    shape = np.asarray(shape, np.int64)
    n = shape.size
    strides = np.ones(n, np.int64)
    for k in range(n - 2, -1, -1):
        strides[k] = strides[k + 1] * shape[k + 1]
    S = Z.size
    ptr = np.zeros(S + 1, np.int64)
    dummy = np.zeros(0, np.int32)
    box_cells(shape, strides, relative, dep_axes, slice_strides, lo_arr, hi_arr, alive, Z, ptr, dummy, False)
    np.cumsum(ptr, out=ptr)
    idx = np.empty(int(ptr[-1]), np.int32 if alive.size < 2**31 - 1 else np.int64)
    fill = ptr[:-1].copy()
    box_cells(shape, strides, relative, dep_axes, slice_strides, lo_arr, hi_arr, alive, Z, fill, idx, True)
    del fill
    return int(safety_worklist(alive, Z, ptr, idx))
