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
lies in Z; a state stays while it has an alive pair.  The initial alive set (Z₀ = B) is one compiled
pass, O(2ⁿ) per pair from Z₀'s summed-area table.  Each state that loses its last alive pair is removed
and queued once; popping cell c must kill every alive pair whose box contains c.  A reverse edge per
transition (cell → pair) would cost 4 bytes × transitions (364 MiB on the 10⁶ × 10 benchmark, 3 GiB on
the 10⁶ × 51 one), so the pairs are indexed by the *lower corner* of their box instead — one entry per
pair: a box of widths ≤ W that contains c has its lower corner in the window [c − W + 1, c], so popping
c scans ∏W corner lists and checks each listed pair's upper corner.  W is the 99.9 % quantile of the
box widths per axis; the few wider pairs keep exact reverse edges (else one wide box would make every
window large).  Work is linear in the transitions plus ∏W per removed cell; the result is νZ.B ∩ Pre(Z)
with the maximally permissive alive pairs, the same as the sweeping numpy engine and a naive fixed point
(tested for every split between the two indices).

*No numba at run time.*  Every kernel takes its buffers from the caller and is called through
:class:`abstraction._native.NativeKernel`: a process that finds the kernels' cached machine code loads
it with :mod:`ctypes` and never imports numba (numba compiles on a cache miss).
"""

# ruff: noqa: F821 - the kernels call _source_slice/_pair_box, module globals bound by _jit_helpers
from __future__ import annotations

import importlib.util

import numpy as np

from ._native import NativeKernel, code_key, num_threads

# numba is imported only to compile a kernel on a cache miss (or to call it when its object code cannot
# be loaded): a process that finds the kernels in the cache never imports it (see abstraction._native)
HAVE_NUMBA = importlib.util.find_spec("numba") is not None

__all__ = ["HAVE_NUMBA", "reach_fixed_point", "safety_fixed_point"]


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


def _scan_slice_py(s, s_begin, shape, dep_axes, slice_strides, multi):
    """:func:`_source_slice_py` for a scan ``s = s_begin, s_begin + 1, …`` that calls it for every s:
    the first call unravels (:func:`_source_slice_py`), the others advance ``multi`` by one in C order
    (no integer division: the four divisions per state of a 2-D unravel were a fifth of the safety
    alive pass)."""
    if s == s_begin:
        return _source_slice(s, shape, dep_axes, slice_strides, multi)
    k = shape.size - 1
    while k > 0:
        multi[k] += 1
        if multi[k] < shape[k]:
            break
        multi[k] = 0
        k -= 1
    if k == 0:
        multi[0] += 1
    sl = 0
    for j in range(dep_axes.size):
        sl += multi[dep_axes[j]] * slice_strides[j]
    return sl


def _pair_box_py(s, u, sl, shape, relative, lo_arr, hi_arr, multi, lo, hi):
    """The absolute index box of pair (s, u) (slice ``sl``, ``multi`` = unravel of s) into ``lo``/``hi``;
    False if it leaves the grid."""
    for k in range(shape.size):
        lo[k] = lo_arr[sl, u, k]
        hi[k] = hi_arr[sl, u, k]
        if relative[k]:
            lo[k] += multi[k]
            hi[k] += multi[k]
        if lo[k] < 0 or hi[k] >= shape[k]:
            return False
    return True


def _jit_helpers():
    """Bind the njit helper the kernels call (module global, resolved by numba at compile time)."""
    g = globals()
    if "_source_slice" not in g:
        if HAVE_NUMBA:
            import numba

            jit = numba.njit(cache=True, nogil=True, inline="always", error_model="numpy")
            g["_source_slice"] = jit(_source_slice_py)
            g["_pair_box"] = jit(_pair_box_py)
            g["_scan_slice"] = jit(_scan_slice_py)
        else:  # pragma: no cover
            g["_source_slice"] = _source_slice_py
            g["_pair_box"] = _pair_box_py
            g["_scan_slice"] = _scan_slice_py
    return g["_source_slice"]


def __getattr__(name: str):
    # ``from ._kernels import _source_slice`` (abstraction._game_kernels) gets the njit helper
    if name == "_source_slice":
        return _jit_helpers()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


if not HAVE_NUMBA:  # pragma: no cover - the pure-Python kernels call the plain helper
    _jit_helpers()


def _reach_watch_py(shape, strides, relative, dep_axes, slice_strides, lo_arr, hi_arr, valid, allowed, has_allowed,
                    target, within, M, nxt, wid, off, steps, choice, adm, head, processed, multi, queue):
    """The watched-cell BFS.  Every buffer comes from the caller (no allocation: the kernel runs without
    numba's runtime, see :mod:`abstraction._native`): per pair the watch-list link ``nxt``, the box's
    widths ``wid`` and the odometer ``off`` of its raster scan (the cell index is tracked incrementally);
    per cell ``head`` (watch lists, −1), ``processed``, ``queue``; the results ``steps`` (−1),
    ``choice`` (−1), ``adm`` (zeros); ``multi`` (n,) scratch."""
    n = shape.size
    S = target.size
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


def _strides(shape) -> np.ndarray:
    shape = np.asarray(shape, np.int64)
    strides = np.ones(shape.size, np.int64)
    for k in range(shape.size - 2, -1, -1):
        strides[k] = strides[k + 1] * shape[k + 1]
    return strides


def _kernel(py, ret: str = "v") -> NativeKernel:
    """The compiled form of the pure-Python kernel ``py`` (object code cached by its source text)."""
    key = code_key(_source_slice_py, _scan_slice_py, _pair_box_py, py)

    def factory():
        if not HAVE_NUMBA:  # pragma: no cover
            return py
        import numba

        _jit_helpers()
        # numpy's error model: no raise sites (the indices are in range by construction), which the
        # object-code loader requires (see abstraction._native._resolvable)
        return numba.njit(cache=True, nogil=True, error_model="numpy")(py)

    return NativeKernel(factory, key, py.__name__.strip("_").removesuffix("_py"), ret)


reach_watch = _kernel(_reach_watch_py)


def reach_fixed_point(shape, relative, dep_axes, slice_strides, lo_arr, hi_arr, valid, allowed, target, within, M):
    """Allocate the work arrays (per-pair ones in the narrowest dtypes) and run :func:`reach_watch`;
    returns ``(steps, choice, adm)``."""
    shape = np.asarray(shape, np.int64)
    S = int(np.prod(shape))
    P = S * M
    n = len(shape)
    nxt = np.full(P, -1, np.int32 if P < 2**31 - 1 else np.int64)
    # widest box, in blocks of slices: a whole-array int64 difference would be 16 bytes per pair and axis
    # (1.6 GiB on the 10⁶ × 51 benchmark, the peak of its run)
    widest = 1
    step = max(1, (1 << 20) // max(1, M * n))
    for a in range(0, lo_arr.shape[0], step):
        d = hi_arr[a:a + step].astype(np.int64) - lo_arr[a:a + step]
        widest = max(widest, int(d.max(initial=0)) + 1)
    wdt = np.uint8 if widest < 255 else (np.int16 if widest < 2**15 - 1 else np.int32)
    wid = np.zeros((P, n), wdt)
    off = np.zeros((P, n), wdt)
    steps = np.full(S, -1, np.int32)
    choice = np.full(S, -1, np.int32)
    adm = np.zeros((S, (M + 7) // 8), np.uint8)
    head = np.full(S, -1, np.int64)
    processed = np.zeros(S, np.bool_)
    queue = np.empty(S, np.int64)
    reach_watch(shape, _strides(shape), relative, dep_axes, slice_strides, lo_arr, hi_arr, valid,
                allowed if allowed is not None else np.ones((1, 1), bool), allowed is not None,
                target, within, M, nxt, wid, off, steps, choice, adm, head, processed, np.zeros(n, np.int64), queue)
    return steps, choice, adm


def _width_hist_py(lo_arr, hi_arr, valid, hist, step):
    """``hist[k, w]``: the valid boxes of width w on axis k (clipped to the last bin) of every
    ``step``-th slice (a sample: W only steers the work, any W gives the same fixed point)."""
    last = hist.shape[1] - 1
    for sl in range(0, lo_arr.shape[0], step):
        for u in range(lo_arr.shape[1]):
            if valid[sl, u]:
                for k in range(lo_arr.shape[2]):
                    w = hi_arr[sl, u, k] - lo_arr[sl, u, k] + 1
                    hist[k, min(max(w, 0), last)] += 1


def _safety_alive_py(shape, strides, relative, dep_axes, slice_strides, lo_arr, hi_arr, valid, allowed,
                     has_allowed, alive, count, Z, table, pstrides, W, lo_ptr, rev_ptr, multi, lo, hi, cur, corners,
                     parity, s_begin, s_end):
    """The pairs alive in Z₀ — usable, box inside the grid, and the count of Z₀'s cells in the box, from
    the 2ⁿ corners of Z₀'s summed-area table ``table`` (zero-padded in front, strides ``pstrides``),
    equals its volume: O(2ⁿ) per pair whatever the box size — counted for the worklist's index in the
    same pass: a pair within ``W`` (per axis) into ``lo_ptr[c + 2]`` of its box's lower corner c, a wider
    one into ``rev_ptr[c + 2]`` of every cell c of its box.  Only the states ``[s_begin, s_end)`` (a
    thread's share: it writes their rows of ``alive`` and its own ``lo_ptr``/``rev_ptr``).  Returns the
    number of wide pairs."""
    n = shape.size
    M = alive.shape[1]
    wide = 0
    for s in range(s_begin, s_end):
        sl = _scan_slice(s, s_begin, shape, dep_axes, slice_strides, multi)
        if not Z[s]:
            continue
        for u in range(M):
            if not valid[sl, u] or (has_allowed and not allowed[s, u]):
                continue
            if not _pair_box(s, u, sl, shape, relative, lo_arr, hi_arr, multi, lo, hi):
                continue
            vol = 1
            narrow = True
            base = 0
            for k in range(n):
                vol *= hi[k] - lo[k] + 1
                if hi[k] - lo[k] + 1 > W[k]:
                    narrow = False
                base += lo[k] * pstrides[k]
                cur[k] = (hi[k] + 1 - lo[k]) * pstrides[k]   # the box's extent in the padded table
            # inclusion–exclusion over the 2ⁿ corners: corner b = base + Σ_{k ∈ b} extent_k, sign
            # (−1)^(n − |b|); each corner from the one without b's lowest bit (corners[], parity[]);
            # the plane and space, the common cases, in straight-line code
            if n == 2:
                cnt = table[base + cur[0] + cur[1]] - table[base + cur[0]] - table[base + cur[1]] + table[base]
            elif n == 3:
                e0, e1, e2 = cur[0], cur[1], cur[2]
                cnt = (table[base + e0 + e1 + e2] - table[base + e0 + e1] - table[base + e0 + e2]
                       - table[base + e1 + e2] + table[base + e0] + table[base + e1] + table[base + e2]
                       - table[base])
            else:
                corners[0] = base
                parity[0] = n & 1
                cnt = -table[base] if n & 1 else table[base]
                for b in range(1, 1 << n):
                    k = 0
                    while not (b >> k) & 1:
                        k += 1
                    corners[b] = corners[b ^ (1 << k)] + cur[k]
                    parity[b] = parity[b ^ (1 << k)] ^ 1
                    if parity[b]:
                        cnt -= table[corners[b]]
                    else:
                        cnt += table[corners[b]]
            if cnt != vol:
                continue
            alive[s, u] = True
            count[s] += 1
            cell = 0
            for k in range(n):
                cur[k] = lo[k]
                cell += lo[k] * strides[k]
            if narrow:
                lo_ptr[cell + 2] += 1
                continue
            wide += 1
            while True:
                rev_ptr[cell + 2] += 1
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
    return wide


def _safety_fill_py(shape, strides, relative, dep_axes, slice_strides, lo_arr, hi_arr, alive, Z, W, lo_ptr,
                    lo_idx, rev_ptr, rev_idx, multi, lo, hi, cur, s_begin, s_end):
    """Write the pair ids of the index counted by :func:`_safety_alive_py`: ``ptr[c + 1]`` (after the
    prefix sum: where the states ``[s_begin, s_end)`` start writing in cell c) is advanced per entry, so
    that afterwards (one range: all states) ``ptr[c]:ptr[c + 1]`` is cell c's list — CSR without a copy
    of the pointers."""
    n = shape.size
    M = alive.shape[1]
    for s in range(s_begin, s_end):
        sl = _scan_slice(s, s_begin, shape, dep_axes, slice_strides, multi)
        if not Z[s]:
            continue
        for u in range(M):
            if not alive[s, u]:
                continue
            p = s * M + u
            if n == 2:
                # the plane in straight-line code: the lower corner of a narrow box (alive pairs lie
                # inside the grid), else the general path below
                l0 = lo_arr[sl, u, 0] + (multi[0] if relative[0] else 0)
                l1 = lo_arr[sl, u, 1] + (multi[1] if relative[1] else 0)
                if (hi_arr[sl, u, 0] - lo_arr[sl, u, 0] < W[0]) and (hi_arr[sl, u, 1] - lo_arr[sl, u, 1] < W[1]):
                    cell = l0 * strides[0] + l1
                    lo_idx[lo_ptr[cell + 1]] = p
                    lo_ptr[cell + 1] += 1
                    continue
            elif n == 3:   # the same in space
                l0 = lo_arr[sl, u, 0] + (multi[0] if relative[0] else 0)
                l1 = lo_arr[sl, u, 1] + (multi[1] if relative[1] else 0)
                l2 = lo_arr[sl, u, 2] + (multi[2] if relative[2] else 0)
                if ((hi_arr[sl, u, 0] - lo_arr[sl, u, 0] < W[0]) and (hi_arr[sl, u, 1] - lo_arr[sl, u, 1] < W[1])
                        and (hi_arr[sl, u, 2] - lo_arr[sl, u, 2] < W[2])):
                    cell = l0 * strides[0] + l1 * strides[1] + l2
                    lo_idx[lo_ptr[cell + 1]] = p
                    lo_ptr[cell + 1] += 1
                    continue
            _pair_box(s, u, sl, shape, relative, lo_arr, hi_arr, multi, lo, hi)
            narrow = True
            cell = 0
            for k in range(n):
                if hi[k] - lo[k] + 1 > W[k]:
                    narrow = False
                cur[k] = lo[k]
                cell += lo[k] * strides[k]
            if narrow:
                lo_idx[lo_ptr[cell + 1]] = p
                lo_ptr[cell + 1] += 1
                continue
            while True:
                rev_idx[rev_ptr[cell + 1]] = p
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


def _safety_worklist_py(shape, strides, relative, dep_axes, slice_strides, lo_arr, hi_arr, alive, Z, W, lo_ptr,
                        lo_idx, rev_ptr, rev_idx, has_wide, count, queue, multi, lo, hi, cm, wlo, cur):
    """Predecessor counting (``count``: each state's alive pairs, from the alive pass): a state without
    alive pairs is removed and queued once; popping cell c
    kills every alive pair whose box contains c — the wide ones from c's reverse-edge list (read only
    when ``has_wide``), the narrow
    ones among the pairs listed under a lower corner in the window ``[c − W + 1, c]`` (a narrow box that
    contains c has its lower corner there), checked against their boxes.  Returns the removed count."""
    n = shape.size
    S = Z.size
    M = alive.shape[1]
    qt = 0
    for s in range(S):             # count[s]: the alive pairs of s (the alive pass counted them)
        if Z[s] and count[s] == 0:
            Z[s] = False
            queue[qt] = s
            qt += 1
    all_dep = dep_axes.size == n   # no translation-invariant axis: pair p's slice is its state
    qh = 0
    while qh < qt:
        c = queue[qh]
        qh += 1
        for e in range(rev_ptr[c] if has_wide else 0, rev_ptr[c + 1] if has_wide else 0):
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
        # the window of lower corners, as an odometer over [wlo, cm]
        r = c
        for k in range(n - 1, -1, -1):
            cm[k] = r % shape[k]
            r //= shape[k]
        cell = 0
        for k in range(n):
            wlo[k] = max(cm[k] - W[k] + 1, 0)
            cur[k] = wlo[k]
            cell += wlo[k] * strides[k]
        while True:
            for e in range(lo_ptr[cell], lo_ptr[cell + 1]):
                p = lo_idx[e]
                s = p // M
                u = p - s * M
                if not alive[s, u]:
                    continue
                if n == 2 and all_dep:     # the plane, absolute boxes: straight-line, no unravel
                    inside = hi_arr[s, u, 0] >= cm[0] and hi_arr[s, u, 1] >= cm[1]
                elif n == 3 and all_dep:   # space
                    inside = hi_arr[s, u, 0] >= cm[0] and hi_arr[s, u, 1] >= cm[1] and hi_arr[s, u, 2] >= cm[2]
                else:
                    sl = _source_slice(s, shape, dep_axes, slice_strides, multi)
                    _pair_box(s, u, sl, shape, relative, lo_arr, hi_arr, multi, lo, hi)
                    inside = True
                    for k in range(n):
                        if hi[k] < cm[k]:
                            inside = False
                            break
                if inside:
                    alive[s, u] = False
                    count[s] -= 1
                    if count[s] == 0:
                        Z[s] = False
                        queue[qt] = s
                        qt += 1
            k = n - 1
            while k >= 0:
                cur[k] += 1
                cell += strides[k]
                if cur[k] <= cm[k]:
                    break
                cell -= (cm[k] - wlo[k] + 1) * strides[k]
                cur[k] = wlo[k]
                k -= 1
            if k < 0:
                break
    return qt


def _pack_rows_py(alive, packed, choice):
    """Per row of the bool ``alive (S, M)``: its bits into ``packed (S, ⌈M/8⌉)`` (zeroed; np.packbits'
    order, column 0 in bit 7) and its first True column into ``choice`` (−1 for none) — one pass, where
    numpy's packbits + argmax took 6 ms for 641,601 × 2 and 17 ms for 10⁶ × 4."""
    S, M = alive.shape
    for s in range(S):
        first = -1
        for u in range(M):
            if alive[s, u]:
                if first < 0:
                    first = u
                packed[s, u >> 3] |= np.uint8(128 >> (u & 7))
        choice[s] = first


width_hist = _kernel(_width_hist_py)
pack_rows = _kernel(_pack_rows_py)
safety_alive = _kernel(_safety_alive_py, ret="i")
safety_fill = _kernel(_safety_fill_py)
safety_worklist = _kernel(_safety_worklist_py, ret="i")


def _narrow_widths(hist: np.ndarray, total: int, quantile: float = 0.999) -> np.ndarray:
    """Per axis the width W that ``quantile`` of the valid boxes do not exceed: pairs within W on every
    axis are listed once (by lower corner), the rest get exact reverse edges.  A removed cell scans a
    window of ∏W lower corners, so W follows the bulk of the widths, not the widest outlier."""
    if total == 0:
        return np.ones(hist.shape[0], np.int64)
    cum = np.cumsum(hist, axis=1)
    return np.maximum(np.argmax(cum >= quantile * total, axis=1), 1).astype(np.int64)


def _scratch(n: int, k: int = 4) -> list:
    """``k`` zeroed int64 work vectors of length n (the kernels' multi, lo, hi, cur, …)."""
    return [np.zeros(n, np.int64) for _ in range(k)]


def _on_threads(job, T: int) -> list:
    """``[job(t) for t in range(T)]``, on T threads when T > 1 (the kernels release the GIL)."""
    if T == 1:
        return [job(0)]
    from ._native import thread_pool

    return list(thread_pool(T).map(job, range(T)))


def _prefix_axes_py(a, shape):
    """In place, the running sum of the C-order array ``a`` (flat) of ``shape`` along every axis in turn
    — a summed-area table, or a prefix sum for one axis.  numpy's ``cumsum`` runs at ≈ 3 ns an entry
    on any axis (its accumulate loop is generic); here the inner loop adds whole rows (contiguous)
    except along the last axis."""
    n = shape.size
    for k in range(n):
        inner = 1
        for j in range(k + 1, n):
            inner *= shape[j]
        mid = shape[k]
        outer = a.size // (mid * inner)
        for o in range(outer):
            base = o * mid * inner
            for m in range(1, mid):
                row = base + m * inner
                for i in range(inner):
                    a[row + i] += a[row - inner + i]


prefix_axes = _kernel(_prefix_axes_py)


def _thread_pointers(counts: np.ndarray):
    """Per-thread counts ``(T, S + 2)`` (cell c's at ``[t, c + 2]``) → the CSR pointers the worklist reads
    (``ptr[c]:ptr[c + 1]`` is cell c's list, as the serial fill leaves them) and, per thread, the write
    cursors for the fill (``cur[t, c + 1]``: where thread t starts writing cell c).  The cursors
    overwrite ``counts``."""
    if counts.shape[0] == 1:                    # one thread: the serial layout, in place
        prefix_axes(counts[0], np.array([counts.shape[1]], np.int64))  # ptr[c + 1]: the start of cell c;
        return counts[0], counts                # the fill advances it to the end of cell c
    final = np.empty(counts.shape[1], counts.dtype)
    thread_pointers(counts, final)              # one compiled pass (numpy's took 16 ms at 10⁶ cells)
    return final, counts


def _thread_pointers_py(counts, final):
    """:func:`_thread_pointers` for T ≥ 2 in one pass over the cells.  With G[c] the prefix sum of the
    column totals: ``final[0] = 0``, ``final[c] = G[c + 1]`` (1 ≤ c ≤ L − 2), ``final[L − 1] = G[L − 1]``;
    the cursor ``counts[t, c] = G[c] + Σ_{t' < t} counts[t', c + 1]`` for c ≤ L − 2 (the last column
    is left as it is).  Column c is overwritten only after its totals are read; column c + 1 is read
    before it is written."""
    T, L = counts.shape
    final[0] = 0
    g = 0
    for c in range(L):
        for t in range(T):
            g += counts[t, c]
        if c >= 2:
            final[c - 1] = g
        if c <= L - 2:
            b = 0
            for t in range(T):
                v = counts[t, c + 1]
                counts[t, c] = g + b
                b += v
    final[L - 1] = g


thread_pointers = _kernel(_thread_pointers_py)


def _box_extrema_py(key_max, key_min, strides, lo, hi, out_max, out_min, idx):
    """Per pair p: the largest ``key_max`` and the smallest ``key_min`` over the cells of the index box
    ``lo[p] … hi[p]`` (inclusive, n-D; ``strides`` of the row-major grid), by visiting every cell.
    The static check's box tests (abstraction.verification: "every cell of the post is in the set")
    as one pass, where summed-area tables needed one table of the whole grid per step level.
    ``idx (n,)`` int64 scratch: the kernels allocate nothing (abstraction._native loads them without
    numba's runtime).  Allocating, this one was refused by the loader and ran on numba's dispatcher,
    importing numba into a process that had loaded native kernels already; a later numba kernel there
    died with "Fatal Python error: PyEval_SaveThread" (the test suite in a clean clone)."""
    P, n = lo.shape
    for p in range(P):
        for k in range(n):
            idx[k] = lo[p, k]
        mx = key_max[0]
        mn = key_min[0]
        first = True
        while True:
            flat = 0
            for k in range(n):
                flat += idx[k] * strides[k]
            a = key_max[flat]
            b = key_min[flat]
            if first or a > mx:
                mx = a
            if first or b < mn:
                mn = b
            first = False
            k = n - 1
            while k >= 0:
                idx[k] += 1
                if idx[k] <= hi[p, k]:
                    break
                idx[k] = lo[p, k]
                k -= 1
            if k < 0:
                break
        out_max[p] = mx
        out_min[p] = mn


box_extrema = _kernel(_box_extrema_py)


def safety_fixed_point(shape, relative, dep_axes, slice_strides, lo_arr, hi_arr, valid, allowed, Z,
                       quantile: float = 0.999, threads: int | None = None):
    """νZ.Z₀ ∩ Pre(Z) in place on ``Z (S,)``; returns ``(alive (S, M), removed states)``.

    Memory: one int32 (int64 beyond 2³¹ pairs) per alive pair (listed under its box's lower corner)
    plus exact reverse edges only for the few pairs wider than the 99.9 % width quantile — not one
    entry per transition.  Work: the alive pass and the index are linear in the transitions; each
    removed cell scans ∏W lower corners and the pairs listed there.  ``quantile`` (tests): 0 lists every
    pair wider than 1 by reverse edges, 1 lists every pair by its lower corner.  ``threads``: for the
    alive pass and the index fill (default: :func:`abstraction._native.num_threads` from 2¹⁷ pairs on);
    any count gives the same result.
    """
    shape = np.asarray(shape, np.int64)
    n = shape.size
    strides = _strides(shape)
    S = Z.size
    M = valid.shape[1]
    geo = (shape, strides, relative, dep_axes, slice_strides, lo_arr, hi_arr)
    # W from the widths of the valid boxes (a cheap pass over the slices), so that the alive pass can
    # count the index in the same sweep
    hist = np.zeros((n, int(shape.max()) + 2), np.int64)
    width_hist(lo_arr, hi_arr, valid, hist, max(1, lo_arr.shape[0] // (1 << 16)))
    W = _narrow_widths(hist, int(hist[0].sum()), quantile)
    alive = np.zeros((S, M), bool)
    count = np.zeros(S, np.int32)
    # the zero-padded summed-area table, built in its final buffer (no unpadded copy to pad)
    padded = np.zeros(tuple(shape + 1), np.int64 if S >= 2**31 else np.int32)
    padded[(slice(1, None),) * n] = Z.reshape(tuple(shape))
    table = padded.ravel()
    prefix_axes(table, shape + 1)   # the zero rows in front stay zero
    del padded
    itype = np.int32 if S * M < 2**31 - 1 else np.int64     # pair ids and the lower-corner pointers
    # the alive pass and the index fill run on T threads over contiguous state ranges (the kernels
    # release the GIL): each thread writes its states' rows of `alive` and counts into its own pointer
    # rows; thread t then writes cell c's entries after those of threads < t, so the lists come out in
    # the serial order (ascending pair id) — the worklist that follows is serial
    # threads pay from ≈ 2·10⁶ pairs on (the 641,601 × 2 converter: 60 → 79 ms with two)
    T = threads if threads is not None else (num_threads() if S * M >= 1 << 21 else 1)
    cuts = np.linspace(0, S, T + 1).astype(np.int64)
    lo_ptr = np.zeros((T, S + 2), itype)
    rev_ptr = np.zeros((T, S + 2), np.int64)
    tables = (table, _strides(shape + 1), W)
    flags = (allowed if allowed is not None else np.ones((1, 1), bool), allowed is not None, alive, count, Z)

    def alive_job(t):
        return safety_alive(*geo, valid, *flags, *tables, lo_ptr[t], rev_ptr[t], *_scratch(n),
                            np.zeros(1 << n, np.int64), np.zeros(1 << n, np.int64), cuts[t], cuts[t + 1])

    wide = sum(_on_threads(alive_job, T))
    del table, tables
    lo_ptr, lo_cur = _thread_pointers(lo_ptr)
    rev_ptr, rev_cur = _thread_pointers(rev_ptr) if wide else (rev_ptr[0], rev_ptr)
    lo_idx = np.empty(int(lo_ptr[-1]), itype)
    rev_idx = np.empty(int(rev_ptr[-1]), itype)

    def fill_job(t):
        safety_fill(*geo, alive, Z, W, lo_cur[t], lo_idx, rev_cur[t], rev_idx, *_scratch(n), cuts[t],
                    cuts[t + 1])

    _on_threads(fill_job, T)
    del lo_cur, rev_cur
    # without wide pairs the reverse-edge pointers are never read (their zero pages never mapped)
    removed = safety_worklist(*geo, alive, Z, W, lo_ptr, lo_idx, rev_ptr, rev_idx, int(wide > 0), count,
                              np.empty(S, np.int64 if S >= 2**31 else np.int32), *_scratch(n, 6))
    return alive, int(removed)
