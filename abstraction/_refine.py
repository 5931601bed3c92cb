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
tested in ``tests/abstraction/test_refine_kernels.py`` against it):

* the stored post ``[lo, hi]`` of (x̂, û) — gathered by the caller (:class:`RefineBatch`) from each
  abstraction's own arrays, one ``np.take`` per subsystem, since copying every abstraction into one
  buffer would double the run's largest arrays — and its admissibility;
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
subsystem's draws never depend on which other subsystems share the batch.  A non-finite real state
is a relation violation (ratio +inf), not a silently "related" NaN.

Kernels follow :mod:`abstraction._native`: the caller passes every buffer, nothing is allocated.
"""

from __future__ import annotations

import importlib.util

import numpy as np

from ._native import NativeKernel, code_key

HAVE_NUMBA = importlib.util.find_spec("numba") is not None

__all__ = ["HAVE_NUMBA", "post_index", "refine_rows", "KIND_REACH_AVOID", "KIND_GAME_REACH", "KIND_GAME"]

KIND_REACH_AVOID = 0   # ReachAvoidPolicy: memory (target reached,)
KIND_GAME_REACH = 1    # GamePolicy of a 'reach' controller: letter = the abstract state is in targets[0]
KIND_GAME = 2          # GamePolicy of the other kinds without atoms: constant letter 0


def _post_index_py(qh, ui, row_run, row_sub, row_grp, shape, sstride, M, fi):
    """``fi[row]`` = the flat (slice, input) index of each row's abstract state and input: the row of
    its abstraction's ``lo/hi.reshape(-1, n)`` and ``valid.reshape(-1)`` (``sstride``: the slice's C
    strides on the absolute axes, 0 on the translation-invariant ones)."""
    n = shape.shape[1]
    for row in range(row_run.size):
        r, i, g = row_run[row], row_sub[row], row_grp[row]
        rem = qh[r, i]
        sl = 0
        for k in range(n - 1, -1, -1):
            d = shape[g, k]
            sl += (rem % d) * sstride[g, k]
            rem //= d
        fi[row] = sl * M[g] + ui[r, i]


def _refine_rows_py(x, QH, UI, kb, knb, dead, bad_run, rule, rows, xoff, LO, HI, VAL, gf, P, gi,
                    steps, choice, cellb, cm, small, mem, window_cap, do_inputs, sample, rel_out, stats, buf_i, buf_f):
    """One refinement step of every row (see the module docstring).  ``sample[row]``: left to the
    caller; ``rel_out[row]``: the relation ratio (bisimulation: V/(αε) of the nearest candidate; growth:
    the ∞-distance to the cell over η); ``stats``: (largest ratio, violations) accumulated over the
    rows done here.  ``buf_i (7, n)``, ``buf_f (2, n)``: scratch.  ``QH``, ``UI`` ``(buffers, runs, N)``: the
    abstract states and inputs, period buffer ``kb`` read, ``knb`` written; ``rows (3, R)``: each row's
    run, subsystem and batch group.  Per group g: ``gf[g]`` = first, spacing, η, ρ₀ (n each), αε;
    ``gi[g]`` = grid shape, translation-invariant axes (n each), growth, kind, modes, Q, K, L, S, then the
    offsets of its tables in steps, choice, cellb, cm, small.  (Packed: a kernel of more than 30
    arguments makes CPython call it through a tuple, which the compiled wrapper cannot.)

    Per-subsystem tables (offsets per batch group g): reach-avoid — ``cellb`` invariant, winning,
    target (3·S), ``steps`` (S), ``choice`` choice, safe choice (2·S), ``cm`` the cells' margins (S);
    a game controller — ``cellb`` targets (K·S), ``steps``/``choice`` (S·Q·K), ``small`` the memory
    table (Q·L) then accepting (K·Q)."""
    n = P.shape[1]
    lo, hi, cur, base, best_c, clo, wid = buf_i[0], buf_i[1], buf_i[2], buf_i[3], buf_i[4], buf_i[5], buf_i[6]
    q1, e = buf_f[0], buf_f[1]
    for row in range(rows.shape[1]):
        r, i, g = rows[0, row], rows[1, row], rows[2, row]
        sample[row] = False
        c0 = xoff[i]
        finite = True
        for k in range(n):
            q1[k] = x[r, c0 + k]
            if not np.isfinite(q1[k]):
                finite = False
        # the stored post, absolute (translation-invariant axes are offsets from the source's index)
        ok = VAL[row] != 0
        rem = QH[kb, r, i]
        for k in range(n - 1, -1, -1):
            d = gi[g, k]
            cur[k] = rem % d
            rem //= d
        for k in range(n):
            lo[k] = LO[row, k]
            hi[k] = HI[row, k]
            if gi[g, n + k]:
                lo[k] += cur[k]
                hi[k] += cur[k]
            if lo[k] < 0 or hi[k] > gi[g, k] - 1:
                ok = False
        rr = rule[r]
        S = gi[g, 2 * n + 6]
        if gi[g, 2 * n]:
            # feedback refinement: the cell that contains q', which must be a cell of the post
            ratio = 0.0
            viol = not ok
            for k in range(n):
                c = np.int64(np.rint((q1[k] - gf[g, k]) / gf[g, n + k])) if finite else lo[k]
                c = min(max(c, 0), gi[g, k] - 1)
                best_c[k] = c
                dk = np.abs(q1[k] - (gf[g, k] + gf[g, n + k] * c)) / gf[g, 2 * n + k]
                if dk > ratio:
                    ratio = dk
                if c < lo[k] or c > hi[k]:
                    viol = True
            if not finite:
                ratio = np.inf
            if ratio > 1 + 1e-9:
                viol = True
        else:
            # the post point nearest q' on the grid (q' rounded, clipped to the post) and its V
            for k in range(n):
                c = np.int64(np.rint((q1[k] - gf[g, k]) / gf[g, n + k])) if finite else lo[k]
                base[k] = min(max(c, lo[k]), hi[k])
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
                sample[row] = True           # the caller samples this row's candidates (its own stream)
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
                    elif gi[g, 2 * n + 1] == KIND_REACH_AVOID:
                        if mem[row, 0] > 0:      # the safety phase: closest to the unsafe set
                            inv_c = cellb[gi[g, 2 * n + 9] + flat] != 0
                            sc = (-cm[gi[g, 2 * n + 10] + flat] if inv_c else 1e9) + v * 1e-9
                        else:                    # most steps to go, then largest V
                            stv = steps[gi[g, 2 * n + 7] + flat]
                            sc = (1e9 if stv < 0 else np.float64(stv)) + v / ae * 1e-3
                    else:
                        lt = np.int64(cellb[gi[g, 2 * n + 9] + flat]) if gi[g, 2 * n + 1] == KIND_GAME_REACH else 0
                        q2 = np.int64(small[gi[g, 2 * n + 11] + mem[row, 0] * gi[g, 2 * n + 5] + lt])
                        stv = steps[gi[g, 2 * n + 7] + (flat * gi[g, 2 * n + 3] + q2) * gi[g, 2 * n + 4] + mem[row, 1]]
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
        rel_out[row] = ratio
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
        if gi[g, 2 * n + 1] == KIND_REACH_AVOID:
            o = gi[g, 2 * n + 9]
            inv = cellb[o + nq] != 0
            win = cellb[o + S + nq] != 0
            tgt = cellb[o + 2 * S + nq] != 0
            ph = mem[row, 0] > 0
            if (ph and not inv) or (not ph and not win):
                dead[r, i] = True
            mem[row, 0] = 1 if (ph or (tgt and inv)) else 0
            if do_inputs:
                u = choice[gi[g, 2 * n + 8] + S + nq] if mem[row, 0] > 0 else choice[gi[g, 2 * n + 8] + nq]
        else:
            Q, K = gi[g, 2 * n + 3], gi[g, 2 * n + 4]
            lt = np.int64(cellb[gi[g, 2 * n + 9] + nq]) if gi[g, 2 * n + 1] == KIND_GAME_REACH else 0
            q2 = np.int64(small[gi[g, 2 * n + 11] + mem[row, 0] * gi[g, 2 * n + 5] + lt])
            j = mem[row, 1]
            active = True
            acc = gi[g, 2 * n + 11] + Q * gi[g, 2 * n + 5]
            for _ in range(gi[g, 2 * n + 2]):
                active = active and cellb[gi[g, 2 * n + 9] + j * S + nq] != 0 and small[acc + j * Q + q2] != 0
                if active:
                    j = (j + 1) % gi[g, 2 * n + 2]
            mem[row, 0] = q2
            mem[row, 1] = j
            if steps[gi[g, 2 * n + 7] + (nq * Q + q2) * K + j] < 0:
                dead[r, i] = True
            if do_inputs:
                u = choice[gi[g, 2 * n + 8] + (nq * Q + q2) * K + j]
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
    pairs per cell (its tables would be copied once more: see :func:`table_bytes`)."""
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


class RefineBatch:
    """The refinement of the distinct subsystems ``groups`` (one state dimension, one post dtype) as
    one :func:`refine_rows` call per period; rows are (run, member) per group, group after group.

    ``mem``: the controllers' memory per row ``(R, 2)`` (this batch owns it from the first sample on).
    The per-cell tables are concatenated once (:data:`TABLE_BYTES_PER_STATE` per state); the post
    boxes stay in each abstraction and are gathered per period (:func:`post_index`, one ``np.take``
    per subsystem and array)."""

    def __init__(self, groups, members, runs: int, loc, cert, aeps, rho0s, growth, pol, offsets,
                 window_cap: int):
        self.groups = list(groups)
        G = len(self.groups)
        n = loc[self.groups[0]].grid.dim
        self.n, self.runs, self.window_cap = n, runs, int(window_cap)
        self.members, self.loc, self.cert, self.pol, self.aeps, self.rho0s = members, loc, cert, pol, aeps, rho0s
        sizes = [runs * members[g].size for g in self.groups]
        self.seg = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        R = int(self.seg[-1])
        self.row_run = np.concatenate([np.repeat(np.arange(runs), members[g].size) for g in self.groups])
        self.row_sub = np.concatenate([np.tile(members[g], runs) for g in self.groups]).astype(np.int64)
        self.row_grp = np.repeat(np.arange(G), sizes).astype(np.int64)
        self.xoff = np.ascontiguousarray(offsets, np.int64)
        f64 = lambda rows: np.ascontiguousarray(np.array(rows, float).reshape(G, -1))  # noqa: E731
        grids = [loc[g].grid for g in self.groups]
        abs_ = [loc[g].abstraction for g in self.groups]
        self.first, self.spacing, self.eta = (f64([gr.first for gr in grids]), f64([gr.spacing for gr in grids]),
                                              f64([gr.eta for gr in grids]))
        self.shape = np.array([gr.shape for gr in grids], np.int64).reshape(G, n)
        self.relative = np.array([ab.relative for ab in abs_], bool).reshape(G, n)
        self.sstride = np.zeros((G, n), np.int64)
        for j, ab in enumerate(abs_):
            dep = np.flatnonzero(~ab.relative)
            stride = 1
            for k in dep[::-1]:
                self.sstride[j, k] = stride
                stride *= self.shape[j, k]
        self.M = np.array([ab.n_inputs for ab in abs_], np.int64)
        self.P = np.ascontiguousarray(np.array([cert[g].P for g in self.groups], float).reshape(G, n, n))
        self.ae = np.array([aeps[g] for g in self.groups], float)
        self.rho0 = f64([rho0s[g] for g in self.groups])
        self.growth = np.array([growth[g] for g in self.groups], bool)
        self.lo = [np.ascontiguousarray(ab.lo).reshape(-1, n) for ab in abs_]
        self.hi = [np.ascontiguousarray(ab.hi).reshape(-1, n) for ab in abs_]
        self.valid = [np.ascontiguousarray(ab.valid).reshape(-1) for ab in abs_]
        self.LO = np.empty((R, n), self.lo[0].dtype)
        self.HI = np.empty((R, n), self.hi[0].dtype)
        self.VAL = np.empty(R, bool)
        self.fi = np.empty(R, np.int64)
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
        self.off = {k: np.array(v, np.int64) + 1 for k, v in offs.items()}
        self.kind = np.array(kinds, np.int64)
        self.gQ, self.gK, self.gL, self.gS, self.n_modes = (np.array(v, np.int64) for v in (gQ, gK, gL, gS, nm))
        self.rows = np.ascontiguousarray(np.stack([self.row_run, self.row_sub, self.row_grp]), np.int64)
        self.gf = np.ascontiguousarray(np.hstack([self.first, self.spacing, self.eta, self.rho0, self.ae[:, None]]))
        self.gi = np.ascontiguousarray(np.hstack([
            self.shape, self.relative.astype(np.int64),
            np.stack([self.growth.astype(np.int64), self.kind, self.n_modes, self.gQ, self.gK, self.gL, self.gS,
                      *(self.off[k] for k in ("st", "ch", "cb", "cm", "sm"))], axis=1)]))
        self.mem = np.zeros((R, 2), np.int64)
        self.sample = np.zeros(R, bool)
        self.rel = np.zeros(R)
        self.stats = np.zeros(2)
        self.buf_i = np.zeros((7, n), np.int64)
        self.buf_f = np.zeros((2, n))

    @staticmethod
    def eligible(pol) -> bool:
        return _policy_kind(pol) is not None

    def set_memory(self, g: int, mem_g: np.ndarray) -> None:
        """Group ``g``'s memory at the first sample (its policy's ``start``, rows (run, member))."""
        j = self.groups.index(g)
        a, b = self.seg[j], self.seg[j + 1]
        self.mem[a:b, :mem_g.shape[1]] = mem_g

    def refine(self, x, QH, UI, b: int, nb: int, dead, bad_run, rule, do_inputs: bool, sampled) -> tuple[float, int]:
        """Every row's refinement step from period buffer ``b`` of ``QH``, ``UI`` ``(buffers, runs, N)``
        into ``nb`` (see :func:`refine_rows`); rows flagged for sampling go to ``sampled(g, rows, self)``
        (the numpy path, the group's own stream).  Returns (largest relation ratio, violations) of the
        rows done here."""
        post_index(QH[b], UI[b], self.row_run, self.row_sub, self.row_grp, self.shape, self.sstride, self.M, self.fi)
        for j in range(len(self.groups)):
            a, e = self.seg[j], self.seg[j + 1]
            idx = self.fi[a:e]
            np.take(self.lo[j], idx, axis=0, out=self.LO[a:e], mode="clip")
            np.take(self.hi[j], idx, axis=0, out=self.HI[a:e], mode="clip")
            np.take(self.valid[j], idx, out=self.VAL[a:e], mode="clip")
        self.stats[:] = 0.0
        refine_rows(x, QH, UI, int(b), int(nb), dead, bad_run, rule, self.rows, self.xoff, self.LO, self.HI, self.VAL,
                    self.gf, self.P, self.gi, self.steps, self.choice, self.cellb, self.cm, self.small, self.mem,
                    self.window_cap, int(do_inputs), self.sample, self.rel, self.stats, self.buf_i, self.buf_f)
        ratio, viol = float(self.stats[0]), int(self.stats[1])
        if self.sample.any():
            rows = np.flatnonzero(self.sample)
            for j in np.unique(self.row_grp[rows]):
                mine = rows[self.row_grp[rows] == j]
                r2, v2 = sampled(self.groups[j], mine, self)
                ratio, viol = max(ratio, r2), viol + v2
        return ratio, viol
