r"""The closed loop's refinement step for many distinct subsystems in one compiled call per period.

After each sampling period the simulator moves every subsystem's abstract state x̂ to a stored
successor related to the real state q' (:func:`abstraction.closedloop._related_successors`, the
growth relation's :func:`abstraction.closedloop._feedback_refine`) and lets the controller's memory
step (:mod:`abstraction.specs` policies).  Written per distinct subsystem in numpy, that is ≈ 40
array calls per subsystem and period — 0.6 ms each, whatever the number of runs: 3 of the 4.5 s loop
of 16 distinct 2-D subsystems, 25 of 53 s for 10³ distinct rooms.  Here it is one pass over the rows
(run, subsystem) of every distinct subsystem of one state dimension, with per-subsystem parameters
(grids, P, αε, the controller's per-cell tables) read through offsets into concatenated buffers.

Each row computes exactly what the numpy path computes, in the same order (so the same successors:
tested in ``tests/abstraction/test_refine.py`` against it):

* the stored post ``[lo, hi]`` of (x̂, û) — gathered by the caller (:class:`RefineBatch`) from each
  abstraction's own arrays, one ``np.take`` per subsystem and chunk of rows, since copying every
  abstraction into one buffer would double the run's largest arrays — and its admissibility;
* bisimulation: the candidates are the grid points of the post inside the relation set's box around
  q' (the nearest rule's box shrunk to the nearest post point's V, exactly as there); the nearest by
  V (first in raster order on ties), the farthest related one, or the worst by the policy's score
  (most steps to go, then largest V; reach-avoid's safety phase: the cell closest to the unsafe set);
  none related: the nearest post point.  ``V/(αε)`` of the nearest candidate is the relation ratio;
* growth: the cell containing q' (feedback refinement), a violation if q' left every cell or the cell
  is not in the post;
* the memory step and the next period's input (reach-avoid's target bit; a game controller's
  automaton state and pursued target, for the kinds whose letter is the abstract state's or constant).

A row whose candidate box holds more than ``window_cap`` points is flagged and left untouched: the
caller samples its candidates with the subsystem's own random stream (the numpy path), so a
subsystem's draws never depend on which other subsystems share the batch.  (The numpy path decides
per chunk of rows — a small box beside a large one is sampled too; here it is enumerated, which is
never less thorough: any related successor is allowed.)  A non-finite real state is a relation
violation (ratio +inf), not a silently "related" NaN.

Kernels follow :mod:`abstraction._native`: the caller passes every buffer, nothing is allocated.
"""

from __future__ import annotations

import importlib.util

import numpy as np

from ._kernels import _strides
from ._native import NativeKernel, code_key

HAVE_NUMBA = importlib.util.find_spec("numba") is not None

__all__ = ["HAVE_NUMBA", "post_index", "refine_rows", "KIND_REACH_AVOID", "KIND_GAME_REACH", "KIND_GAME"]

KIND_REACH_AVOID = 0   # ReachAvoidPolicy: memory (target reached,)
KIND_GAME_REACH = 1    # GamePolicy of a 'reach' controller: letter = the abstract state is in targets[0]
KIND_GAME = 2          # GamePolicy of the other kinds without atoms: constant letter 0


def _post_index_py(qh, ui, mcat, gi, fi, ctl):
    """``fi[row − r0]`` = the flat (slice, input) index of the rows ``[r0, r1)`` (``ctl[0:3]`` = r0, r1,
    the group of r0): the row of the subsystem's ``lo/hi.reshape(-1, n)`` and ``valid.reshape(-1)``."""
    n = (gi.shape[1] - 17) // 3
    c = 3 * n
    r0, r1, g = ctl[0], ctl[1], ctl[2]
    for row in range(r0, r1):
        while row >= gi[g, c + 15]:
            g += 1
        k_ = row - gi[g, c + 14]                 # rows are (run, member) per group
        r, i = k_ // gi[g, c + 12], mcat[gi[g, c + 13] + k_ % gi[g, c + 12]]
        rem = qh[r, i]
        sl = 0
        for k in range(n - 1, -1, -1):
            d = gi[g, k]
            sl += (rem % d) * gi[g, 2 * n + k]
            rem //= d
        fi[row - r0] = sl * gi[g, c + 16] + ui[r, i]


def _refine_rows_py(x, QH, UI, dead, bad_run, rule, mcat, xoff, LO, HI, VAL, gf, P, gi, steps, choice, cellb,
                    cm, small, mem, ctl, sample, rel_out, stats, buf_i, buf_f):
    """One refinement step of the batch rows ``[r0, r1)`` (see the module docstring).

    ``ctl`` = (r0, r1, the group of r0, period buffer read, buffer written, window cap, whether to set
    the next inputs).  Rows are (run, member) per group, group after group; ``LO, HI, VAL, sample,
    rel_out`` hold the chunk's rows (index row − r0), ``mem (R, 2)`` the whole batch's controller memory.
    ``QH``, ``UI`` ``(buffers, runs, N)``: the abstract states and inputs.  ``sample[row − r0]``: left to
    the caller; ``rel_out``: the relation ratio (bisimulation: V/(αε) of the nearest candidate; growth:
    the ∞-distance to the cell over η); ``stats``: (largest ratio, violations), accumulated.
    ``buf_i (7, n)``, ``buf_f (2, n)``: scratch.

    Per group g, ``gf[g]`` = first, spacing, η, ρ₀ (n each), αε; ``gi[g]`` = grid shape, translation-
    invariant axes, slice strides (n each), then at 3n: growth, kind, modes, Q, K, L, S, the offsets of
    its tables in steps, choice, cellb, cm, small, its member count, their offset in ``mcat`` (the
    concatenated member indices), its first row, its row end, its input count.  (Packed: a kernel of
    more than 30 arguments makes CPython call it through a tuple, which the compiled wrapper cannot.)
    Tables: reach-avoid — ``cellb`` invariant, winning, target (3·S), ``steps`` (S), ``choice`` choice,
    safe choice (2·S), ``cm`` the cells' margins (S); a game controller — ``cellb`` targets (K·S),
    ``steps``/``choice`` (S·Q·K), ``small`` the memory table (Q·L) then accepting (K·Q)."""
    n = P.shape[1]
    c = 3 * n
    r0, r1, g, kb, knb, window_cap, do_inputs = ctl[0], ctl[1], ctl[2], ctl[3], ctl[4], ctl[5], ctl[6]
    lo, hi, cur, base, best_c, clo, wid = buf_i[0], buf_i[1], buf_i[2], buf_i[3], buf_i[4], buf_i[5], buf_i[6]
    q1, e = buf_f[0], buf_f[1]
    for row in range(r0, r1):
        while row >= gi[g, c + 15]:
            g += 1
        k_ = row - gi[g, c + 14]                 # rows are (run, member) per group
        r, i = k_ // gi[g, c + 12], mcat[gi[g, c + 13] + k_ % gi[g, c + 12]]
        w_ = row - r0                            # the row in this chunk's buffers
        sample[w_] = False
        c0 = xoff[i]
        finite = True
        for k in range(n):
            q1[k] = x[r, c0 + k]
            if not np.isfinite(q1[k]):
                finite = False
        # the stored post, absolute (translation-invariant axes are offsets from the source's index)
        ok = VAL[w_] != 0
        rem = QH[kb, r, i]
        for k in range(n - 1, -1, -1):
            d = gi[g, k]
            cur[k] = rem % d
            rem //= d
        for k in range(n):
            lo[k] = LO[w_, k]
            hi[k] = HI[w_, k]
            if gi[g, n + k]:
                lo[k] += cur[k]
                hi[k] += cur[k]
            if lo[k] < 0 or hi[k] > gi[g, k] - 1:
                ok = False
        rr = rule[r]
        S = gi[g, c + 6]
        if gi[g, c]:
            # feedback refinement: the cell that contains q', which must be a cell of the post
            ratio = 0.0
            viol = not ok
            for k in range(n):
                cell = np.int64(np.rint((q1[k] - gf[g, k]) / gf[g, n + k])) if finite else lo[k]
                cell = min(max(cell, 0), gi[g, k] - 1)
                best_c[k] = cell
                dk = np.abs(q1[k] - (gf[g, k] + gf[g, n + k] * cell)) / gf[g, 2 * n + k]
                if dk > ratio:
                    ratio = dk
                if cell < lo[k] or cell > hi[k]:
                    viol = True
            if not finite:
                ratio = np.inf
            if ratio > 1 + 1e-9:
                viol = True
        else:
            # the post point nearest q' on the grid (q' rounded, clipped to the post) and its V
            for k in range(n):
                cell = np.int64(np.rint((q1[k] - gf[g, k]) / gf[g, n + k])) if finite else lo[k]
                base[k] = min(max(cell, lo[k]), hi[k])
                e[k] = q1[k] - (gf[g, k] + gf[g, n + k] * base[k])
            s = 0.0
            for a in range(n):
                for b in range(n):
                    s += e[a] * P[g, a, b] * e[b]
            v0 = np.sqrt(s)
            ae = gf[g, 4 * n]
            # the candidates: the post ∩ the relation set's box around q' (the nearest rule: the box of
            # the ellipsoid V <= min(v0, αε), which holds the nearest post point)
            shrink = min(v0 / ae * (1 + 1e-9) + 1e-12, 1.0) if rr == 0 else 1.0
            count = 1
            for k in range(n):
                rho = gf[g, 3 * n + k] * shrink
                a_ = np.int64(np.ceil((q1[k] - rho - gf[g, k]) / gf[g, n + k] - 1e-9)) if finite else lo[k]
                b_ = np.int64(np.floor((q1[k] + rho - gf[g, k]) / gf[g, n + k] + 1e-9)) if finite else lo[k] - 1
                clo[k] = max(a_, lo[k])
                wid[k] = max(min(b_, hi[k]) - clo[k] + 1, 0)
                count *= wid[k]
            if count > window_cap:
                sample[w_] = True           # the caller samples this row's candidates (its own stream)
                continue
            best_v = np.inf
            best_s = -np.inf
            have_rel = False
            for k in range(n):
                cur[k] = 0
                best_c[k] = base[k]          # no candidate: the nearest post point
            for _ in range(count):           # raster order, last axis fastest
                flat = 0
                for k in range(n):
                    ck = clo[k] + cur[k]
                    e[k] = q1[k] - (gf[g, k] + gf[g, n + k] * ck)
                    flat = flat * gi[g, k] + min(max(ck, 0), gi[g, k] - 1)
                s = 0.0
                for b in range(n):
                    t = 0.0
                    for a in range(n):
                        t += e[a] * P[g, a, b]
                    s += t * e[b]
                v = np.sqrt(s)
                if v < best_v:
                    best_v = v
                    if not have_rel:             # until a related one is picked: the nearest so far
                        for k in range(n):
                            best_c[k] = clo[k] + cur[k]
                if rr != 0 and v <= ae * (1 + 1e-9):
                    if rr == 1:                  # the farthest related point
                        sc = v
                    elif gi[g, c + 1] == KIND_REACH_AVOID:
                        if mem[row, 0] > 0:      # the safety phase: closest to the unsafe set
                            inv_c = cellb[gi[g, c + 9] + flat] != 0
                            sc = (-cm[gi[g, c + 10] + flat] if inv_c else 1e9) + v * 1e-9
                        else:                    # most steps to go, then largest V
                            stv = steps[gi[g, c + 7] + flat]
                            sc = (1e9 if stv < 0 else np.float64(stv)) + v / ae * 1e-3
                    else:
                        lt = np.int64(cellb[gi[g, c + 9] + flat]) if gi[g, c + 1] == KIND_GAME_REACH else 0
                        q2 = np.int64(small[gi[g, c + 11] + mem[row, 0] * gi[g, c + 5] + lt])
                        stv = steps[gi[g, c + 7] + (flat * gi[g, c + 3] + q2) * gi[g, c + 4] + mem[row, 1]]
                        sc = (1e9 if stv < 0 else np.float64(stv)) + v / ae * 1e-3
                    if not have_rel or sc > best_s:
                        best_s = sc
                        have_rel = True
                        for k in range(n):
                            best_c[k] = clo[k] + cur[k]
                for k in range(n - 1, -1, -1):
                    cur[k] += 1
                    if cur[k] < wid[k]:
                        break
                    cur[k] = 0
            if count == 0:                   # the post misses the relation box: V to the nearest post point
                best_v = v0
            ratio = best_v / ae if finite else np.inf
            viol = ratio > 1 + 1e-9
        rel_out[w_] = ratio
        if ratio > stats[0]:
            stats[0] = ratio
        if viol:
            stats[1] += 1.0
            bad_run[r] = True
        nq = 0
        for k in range(n):
            nq = nq * gi[g, k] + min(max(best_c[k], 0), gi[g, k] - 1)
        if not ok:
            dead[r, i] = True
        # the controller's memory step, then the next period's input
        u = 0
        if gi[g, c + 1] == KIND_REACH_AVOID:
            o = gi[g, c + 9]
            inv = cellb[o + nq] != 0
            win = cellb[o + S + nq] != 0
            tgt = cellb[o + 2 * S + nq] != 0
            ph = mem[row, 0] > 0
            if (ph and not inv) or (not ph and not win):
                dead[r, i] = True
            mem[row, 0] = 1 if (ph or (tgt and inv)) else 0
            if do_inputs:
                u = choice[gi[g, c + 8] + S + nq] if mem[row, 0] > 0 else choice[gi[g, c + 8] + nq]
        else:
            Q, K = gi[g, c + 3], gi[g, c + 4]
            lt = np.int64(cellb[gi[g, c + 9] + nq]) if gi[g, c + 1] == KIND_GAME_REACH else 0
            q2 = np.int64(small[gi[g, c + 11] + mem[row, 0] * gi[g, c + 5] + lt])
            j = mem[row, 1]
            active = True
            acc = gi[g, c + 11] + Q * gi[g, c + 5]
            for _ in range(gi[g, c + 2]):
                active = active and cellb[gi[g, c + 9] + j * S + nq] != 0 and small[acc + j * Q + q2] != 0
                if active:
                    j = (j + 1) % gi[g, c + 2]
            mem[row, 0] = q2
            mem[row, 1] = j
            if steps[gi[g, c + 7] + (nq * Q + q2) * K + j] < 0:
                dead[r, i] = True
            if do_inputs:
                u = choice[gi[g, c + 8] + (nq * Q + q2) * K + j]
        QH[knb, r, i] = nq
        if do_inputs:
            if u < 0:                        # outside the domain: a soundness bug, counted by the caller
                dead[r, i] = True
                u = 0
            UI[knb, r, i] = u


def _kernel(py) -> NativeKernel:
    key = code_key(py)

    def factory():
        if not HAVE_NUMBA:  # pragma: no cover
            return py
        import numba

        return numba.njit(cache=True, nogil=True, error_model="numpy")(py)

    return NativeKernel(factory, key, "refine_" + py.__name__.strip("_").removesuffix("_py"))


post_index = _kernel(_post_index_py)
refine_rows = _kernel(_refine_rows_py)


def _policy_kind(pol) -> int | None:
    """The kernel's kind for a policy of :mod:`abstraction.specs`, None where only the numpy path
    applies: a game controller whose letter is the *real* state's (LTL/DBA atoms), a parity policy
    (it records the product path for its monitor), or one with more than ``_MAX_MODES`` (memory, target)
    pairs per cell (its tables would be copied once more: see :data:`TABLE_BYTES_PER_STATE`)."""
    from .specs import GamePolicy, ReachAvoidPolicy

    if type(pol) is ReachAvoidPolicy:
        return KIND_REACH_AVOID
    if type(pol) is GamePolicy and pol.trace is None and not pol.regions:
        c = pol.c
        if c.kind == "parity" or c.steps.shape[1] * c.steps.shape[2] > _MAX_MODES:
            return None
        return KIND_GAME_REACH if c.kind == "reach" else KIND_GAME
    return None


_MAX_MODES = 4
# bytes per abstract state of a batched subsystem's tables (reach-avoid: 3 masks, steps, 2 choices, the
# cell margin = 19 bytes; a game with Q·K ≤ 4: 4·K masks + 8·Q·K = ≤ 48), for abstraction.memory
TABLE_BYTES_PER_STATE = 48


CHUNK_ROWS = 1 << 18   # rows per kernel call: the per-row buffers stay ≈ 7 MiB for any network


class RefineBatch:
    """The refinement of the distinct subsystems ``groups`` (one state dimension, one post dtype) as
    :func:`refine_rows` calls of ≤ ``CHUNK_ROWS`` rows per period; rows are (run, member) per group,
    group after group.

    ``mem``: the controllers' memory per row ``(R, 2)`` int32 (this batch owns it from the first sample
    on; 8 bytes per row, what the numpy path kept).  The per-cell tables are concatenated once
    (:data:`TABLE_BYTES_PER_STATE` per state); the post boxes stay in each abstraction and are gathered
    per chunk (:func:`post_index`, one ``np.take`` per subsystem and array)."""

    def __init__(self, groups, members, runs: int, loc, cert, aeps, rho0s, growth, pol, offsets,
                 window_cap: int):
        self.groups = list(groups)
        G = len(self.groups)
        n = loc[self.groups[0]].grid.dim
        self.window_cap = int(window_cap)
        msize = np.array([members[g].size for g in self.groups], np.int64)
        self.seg = np.concatenate([[0], np.cumsum(runs * msize)]).astype(np.int64)
        R = int(self.seg[-1])
        self.mcat = np.concatenate([members[g] for g in self.groups]).astype(np.int64)
        moff = np.concatenate([[0], np.cumsum(msize)[:-1]]).astype(np.int64)
        self.msize, self.moff = msize, moff
        self.xoff = np.ascontiguousarray(offsets, np.int64)
        grids = [loc[g].grid for g in self.groups]
        abs_ = [loc[g].abstraction for g in self.groups]
        shape = np.array([gr.shape for gr in grids], np.int64).reshape(G, n)
        relative = np.array([ab.relative for ab in abs_], bool).reshape(G, n)
        sstride = np.zeros((G, n), np.int64)   # the slice's C strides on the absolute axes, 0 elsewhere
        for j, ab in enumerate(abs_):
            dep = np.flatnonzero(~ab.relative)
            sstride[j, dep] = _strides(shape[j, dep])
        f64 = lambda rows: np.array(rows, float).reshape(G, -1)  # noqa: E731
        self.P = np.ascontiguousarray(np.array([cert[g].P for g in self.groups], float).reshape(G, n, n))
        self.gf = np.ascontiguousarray(np.hstack([f64([gr.first for gr in grids]), f64([gr.spacing for gr in grids]),
                                                  f64([gr.eta for gr in grids]), f64([rho0s[g] for g in self.groups]),
                                                  f64([aeps[g] for g in self.groups])]))
        self.lo = [np.ascontiguousarray(ab.lo).reshape(-1, n) for ab in abs_]
        self.hi = [np.ascontiguousarray(ab.hi).reshape(-1, n) for ab in abs_]
        self.valid = [np.ascontiguousarray(ab.valid).reshape(-1) for ab in abs_]
        # the controllers' per-cell tables, concatenated (offsets per group)
        kinds, nm, gQ, gK, gL, gS = [], [], [], [], [], []
        steps, choice, cellb, cm, small = [], [], [], [], []
        offs = {k: [] for k in ("st", "ch", "cb", "cm", "sm")}
        tot = dict.fromkeys(offs, 0)

        def put(name, parts, store):
            offs[name].append(tot[name])
            for p_ in parts:
                store.append(p_)
                tot[name] += p_.size

        for g in self.groups:
            p_, S = pol[g], loc[g].grid.size
            kind = _policy_kind(p_)
            kinds.append(kind)
            c = p_.c
            if kind == KIND_REACH_AVOID:
                put("cb", [c.invariant.astype(np.uint8), c.winning.astype(np.uint8), p_.t.astype(np.uint8)], cellb)
                put("st", [c.steps.astype(np.int32, copy=False)], steps)
                put("ch", [c.choice.astype(np.int32, copy=False), c.safe_choice.astype(np.int32, copy=False)],
                    choice)
                put("cm", [np.asarray(p_.cm, float)], cm)
                put("sm", [], small)
                gQ.append(1), gK.append(1), gL.append(1), nm.append(0)
            else:
                put("cb", [c.targets.astype(np.uint8).reshape(-1)], cellb)
                put("st", [c.steps.astype(np.int32, copy=False).reshape(-1)], steps)
                put("ch", [c.choice.astype(np.int32, copy=False).reshape(-1)], choice)
                put("cm", [], cm)
                put("sm", [c.memory.astype(np.int32).reshape(-1), c.accepting.astype(np.int32).reshape(-1)], small)
                gQ.append(c.steps.shape[1]), gK.append(c.steps.shape[2]), gL.append(c.memory.shape[1])
                nm.append(c.n_modes)
            gS.append(S)
        cat = lambda parts, dt: np.concatenate([np.zeros(1, dt)] + [p.astype(dt, copy=False) for p in parts])  # noqa: E731
        # a leading pad element: every buffer is non-empty; offsets shift by one
        self.steps, self.choice = cat(steps, np.int32), cat(choice, np.int32)
        self.cellb, self.cm, self.small = cat(cellb, np.uint8), cat(cm, float), cat(small, np.int32)
        off = [np.array(offs[k], np.int64) + 1 for k in ("st", "ch", "cb", "cm", "sm")]
        M = np.array([ab.n_inputs for ab in abs_], np.int64)
        self.gi = np.ascontiguousarray(np.hstack([
            shape, relative.astype(np.int64), sstride,
            np.stack([np.array([growth[g] for g in self.groups], np.int64), np.array(kinds, np.int64),
                      *(np.array(v, np.int64) for v in (nm, gQ, gK, gL, gS)), *off, msize, moff,
                      self.seg[:-1], self.seg[1:], M], axis=1)]))
        self.mem = np.zeros((R, 2), np.int32)
        ch = min(R, CHUNK_ROWS)
        self.LO = np.empty((ch, n), self.lo[0].dtype)
        self.HI = np.empty((ch, n), self.hi[0].dtype)
        self.VAL = np.empty(ch, bool)
        self.fi = np.empty(ch, np.int64)
        self.sample = np.zeros(ch, bool)
        self.rel = np.zeros(ch)
        self.stats = np.zeros(2)
        self.ctl = np.zeros(7, np.int64)
        self.buf_i = np.zeros((7, n), np.int64)
        self.buf_f = np.zeros((2, n))

    @staticmethod
    def eligible(pol) -> bool:
        return _policy_kind(pol) is not None

    def rows_of(self, j: int, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(run, subsystem) of the batch rows ``rows`` of batch group ``j``."""
        k = rows - self.seg[j]
        return k // self.msize[j], self.mcat[self.moff[j] + k % self.msize[j]]

    def set_memory(self, j: int, mem_g: np.ndarray) -> None:
        """Batch group ``j``'s memory at the first sample (its policy's ``start``, rows (run, member))."""
        self.mem[self.seg[j]:self.seg[j + 1], :mem_g.shape[1]] = mem_g

    def refine(self, x, QH, UI, b: int, nb: int, dead, bad_run, rule, do_inputs: bool, sampled) -> tuple[float, int]:
        """Every row's refinement step from period buffer ``b`` of ``QH``, ``UI`` ``(buffers, runs, N)``
        into ``nb`` (see :func:`refine_rows`); rows flagged for sampling go to ``sampled(g, j, rows, self)``
        (the numpy path, group ``g``'s own stream; ``j`` its index here).  Returns (largest relation
        ratio, violations) of the rows done here."""
        self.stats[:] = 0.0
        R, ch = int(self.seg[-1]), self.LO.shape[0]
        ctl = self.ctl
        ctl[3:] = (b, nb, self.window_cap, int(do_inputs))
        flagged = []
        for r0 in range(0, R, ch):
            r1 = min(R, r0 + ch)
            j0 = int(np.searchsorted(self.seg, r0, side="right")) - 1
            ctl[0], ctl[1], ctl[2] = r0, r1, j0
            fi = self.fi[:r1 - r0]
            post_index(QH[b], UI[b], self.mcat, self.gi, fi, ctl)
            for j in range(j0, len(self.groups)):           # the groups this chunk covers
                a, e = max(r0, self.seg[j]), min(r1, self.seg[j + 1])
                if a >= e:
                    break
                sl = slice(a - r0, e - r0)
                np.take(self.lo[j], fi[sl], axis=0, out=self.LO[sl], mode="clip")
                np.take(self.hi[j], fi[sl], axis=0, out=self.HI[sl], mode="clip")
                np.take(self.valid[j], fi[sl], out=self.VAL[sl], mode="clip")
            refine_rows(x, QH, UI, dead, bad_run, rule, self.mcat, self.xoff, self.LO, self.HI, self.VAL, self.gf,
                        self.P, self.gi, self.steps, self.choice, self.cellb, self.cm, self.small, self.mem, ctl,
                        self.sample, self.rel, self.stats, self.buf_i, self.buf_f)
            if self.sample[:r1 - r0].any():
                flagged.append(r0 + np.flatnonzero(self.sample[:r1 - r0]))
        ratio, viol = float(self.stats[0]), int(self.stats[1])
        if flagged:
            rows = np.concatenate(flagged)
            grp = np.searchsorted(self.seg, rows, side="right") - 1
            for j in np.unique(grp):
                r2, v2 = sampled(self.groups[j], j, rows[grp == j], self)
                ratio, viol = max(ratio, r2), viol + v2
        return ratio, viol
