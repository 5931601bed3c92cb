r"""Compiled kernels for games on the product of the abstraction with an automaton (numba).

The product is never materialized.  A product state is ``p = x·Q + q`` (grid state x, automaton state
q, where q has already read x's letter); a pair is ``p·M + u``.  The successors of a pair are
enumerated on the fly: every grid point x' of the post box of (x, u), and for each x' the automaton
states q' ∈ N(c(x'), q) — the successors of q under the letters consistent with the *label class*
c(x') of x' (CSR ``nptr``/``nidx`` over (class, q); see :mod:`abstraction.automata`).  Ambiguous
labels thus become adversarial choices: whichever letter the real state has, its q' is covered.

*Attractor* (:func:`product_attractor`): μX. T ∪ (W ∩ CPre(X)) with the watched-successor worklist
of :mod:`abstraction._kernels`, lifted to the product: every pair scans its successors (x' in raster
order, then q' in N order) and waits on the first product state not yet processed; popping that state
resumes the scan.  States are popped in nondecreasing steps, so a pair that finishes its scan while
state t (steps k) is popped has worst-case value k + 1, and a state's first ready pair gives its
minimal worst-case steps.  Scan positions only move forward: the work is Σ over pairs of the number
of product successors, i.e. linear in the product's transitions; memory is O(S·Q·M·n) small ints (the
per-pair odometer), the same order as the plain reachability kernel times Q.

*Controllable predecessor* (:func:`product_cpre`): for each candidate product state, the first input
whose every product successor lies in Y (a scan with early exit).
"""

from __future__ import annotations

import numpy as np

from ._kernels import HAVE_NUMBA, _source_slice

if HAVE_NUMBA:
    import numba

__all__ = ["product_attractor", "product_cpre", "attractor_fixed_point"]


def _strides_py(shape):
    n = shape.size
    strides = np.ones(n, np.int64)
    for k in range(n - 2, -1, -1):
        strides[k] = strides[k + 1] * shape[k + 1]
    return strides


_strides = numba.njit(cache=True, nogil=True, inline="always")(_strides_py) if HAVE_NUMBA else _strides_py


def _product_attractor_py(shape, relative, dep_axes, slice_strides, lo_arr, hi_arr, valid, allowed, has_allowed,
                          M, Q, cls, nptr, nidx, target, within, nxt, wid, off, qpos):
    n = shape.size
    P = target.size            # product states S·Q
    strides = _strides(shape)
    steps = np.full(P, -1, np.int32)
    choice = np.full(P, -1, np.int32)
    head = np.full(P, -1, np.int64)
    processed = np.zeros(P, np.bool_)
    multi = np.zeros(n, np.int64)
    for p in range(P):
        if not within[p] or target[p]:
            continue
        x = p // Q
        q = p - x * Q
        sl = _source_slice(x, shape, dep_axes, slice_strides, multi)
        for u in range(M):
            if not valid[sl, u] or (has_allowed and not allowed[x, u]):
                continue
            e = p * M + u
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
                wid[e, k] = hi - lo + 1
            if not ok:
                continue
            # wait on the first product successor: (first cell, first q' of its list)
            w = first * Q + nidx[nptr[cls[first] * Q + q]]
            nxt[e] = head[w]
            head[w] = e
    queue = np.empty(P, np.int64)
    qh = 0
    qt = 0
    for p in range(P):
        if target[p] and within[p]:
            steps[p] = 0
            queue[qt] = p
            qt += 1
    while qh < qt:
        t = queue[qh]
        qh += 1
        processed[t] = True
        k_t = steps[t]
        e = head[t]
        head[t] = -1
        while e != -1:
            e_next = nxt[e]
            p = e // M
            x = p // Q
            q = p - x * Q
            cell = t // Q              # the scan stands at (cell, qpos[e]) = t, just processed
            blocked = -1
            while True:
                # advance to the next product successor: next q' of this cell, else next cell
                base = nptr[cls[cell] * Q + q]
                qpos[e] += 1
                if qpos[e] >= nptr[cls[cell] * Q + q + 1] - base:
                    qpos[e] = 0
                    k = n - 1
                    while k >= 0:
                        off[e, k] += 1
                        cell += strides[k]
                        if off[e, k] < wid[e, k]:
                            break
                        cell -= wid[e, k] * strides[k]
                        off[e, k] = 0
                        k -= 1
                    if k < 0:
                        break          # the whole box (and every q' list) is processed
                    base = nptr[cls[cell] * Q + q]
                w = cell * Q + nidx[base + qpos[e]]
                if not processed[w]:
                    blocked = w
                    break
            if blocked >= 0:
                nxt[e] = head[blocked]
                head[blocked] = e
            else:
                u = e - p * M
                if steps[p] < 0:
                    steps[p] = k_t + 1
                    choice[p] = u
                    queue[qt] = p
                    qt += 1
            e = e_next
    return steps, choice


def _product_cpre_py(shape, relative, dep_axes, slice_strides, lo_arr, hi_arr, valid, allowed, has_allowed,
                     M, Q, cls, nptr, nidx, Y, cand):
    n = shape.size
    P = Y.size
    strides = _strides(shape)
    choice = np.full(P, -1, np.int32)
    multi = np.zeros(n, np.int64)
    lo = np.zeros(n, np.int64)
    hi = np.zeros(n, np.int64)
    cur = np.zeros(n, np.int64)
    for p in range(P):
        if not cand[p]:
            continue
        x = p // Q
        q = p - x * Q
        sl = _source_slice(x, shape, dep_axes, slice_strides, multi)
        for u in range(M):
            if not valid[sl, u] or (has_allowed and not allowed[x, u]):
                continue
            cell = 0
            ok = True
            for k in range(n):
                lo[k] = lo_arr[sl, u, k]
                hi[k] = hi_arr[sl, u, k]
                if relative[k]:
                    lo[k] += multi[k]
                    hi[k] += multi[k]
                if lo[k] < 0 or hi[k] >= shape[k]:
                    ok = False
                    break
                cur[k] = lo[k]
                cell += lo[k] * strides[k]
            if not ok:
                continue
            good = True
            while good:
                c = cls[cell] * Q + q
                for j in range(nptr[c], nptr[c + 1]):
                    if not Y[cell * Q + nidx[j]]:
                        good = False
                        break
                if not good:
                    break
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
            if good:
                choice[p] = u
                break
    return choice


if HAVE_NUMBA:
    product_attractor = numba.njit(cache=True, nogil=True)(_product_attractor_py)
    product_cpre = numba.njit(cache=True, nogil=True)(_product_cpre_py)
else:  # pragma: no cover
    product_attractor = _product_attractor_py
    product_cpre = _product_cpre_py


def attractor_fixed_point(shape, relative, dep_axes, slice_strides, lo_arr, hi_arr, valid, allowed, M, Q, cls,
                          nptr, nidx, target, within):
    """Allocate the per-pair work arrays (narrowest dtypes) and run :func:`product_attractor`."""
    S = int(np.prod(shape))
    E = S * Q * M
    n = len(shape)
    nxt = np.full(E, -1, np.int32 if E < 2**31 - 1 else np.int64)
    widest = int(np.max(hi_arr.astype(np.int64) - lo_arr.astype(np.int64), initial=0)) + 1
    wdt = np.uint8 if widest < 255 else (np.int16 if widest < 2**15 - 1 else np.int32)
    wid = np.zeros((E, n), wdt)
    off = np.zeros((E, n), wdt)
    qpos = np.zeros(E, np.uint8 if Q < 255 else np.int32)
    return product_attractor(np.asarray(shape, np.int64), relative, dep_axes, slice_strides, lo_arr, hi_arr, valid,
                             allowed if allowed is not None else np.ones((1, 1), bool), allowed is not None,
                             M, Q, cls, nptr, nidx, target, within, nxt, wid, off, qpos)
