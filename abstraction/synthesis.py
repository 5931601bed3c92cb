r"""Explicit (BDD-free) fixed-point synthesis on box-shaped posts (DESIGN.md "Fixed points").

Every post is an index box, so "all successors of (x̂, û) lie in Z" is one test on the summed-area
table (n-D prefix sum) of Z's indicator: the count of Z-states in the box, from its 2ⁿ corners, equals
the box volume.  That makes the check O(2ⁿ) per pair whatever the post size.

The fixed points are computed layer by layer (a vectorized backward BFS):

* reachability μZ. T ∪ Pre(Z): layer k adds the states with an input whose post lies in Z_{k−1};
  only states within the posts' reach radius D (per axis, from :meth:`Abstraction.reach_radius`) of
  the previous layer's new states can change, so each layer tests only those (frontier dilation).
  This vectorized engine pays O(grid) per layer; the default engine is the compiled worklist of
  :mod:`abstraction._kernels` (watched cells), linear in the number of transitions, which gives the
  same domain, steps and admissible inputs (checked against each other and a naive implementation);
* safety νZ. S ∩ Pre(Z): states near the last removed ones are re-tested until nothing is removed;
* reach-avoid ◇R ∧ □B: Safe = νZ.B ∩ Pre(Z), then reachability of R ∩ Safe inside Safe; once in
  R ∩ Safe the safety controller keeps the state in Safe ⊆ B forever.

The controller stores the winning domain, the steps-to-go (worst case), a deterministic input with
fewest steps and the admissible inputs (bit-packed), and saves to ``.npz`` with a content hash.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np

from designer.errors import UserError

if TYPE_CHECKING:  # loading a controller needs neither the abstraction code nor numba
    from .transitions import Abstraction

__all__ = ["Controller", "controller_key", "solve_reach", "solve_safety", "solve_reach_avoid", "load_controller",
           "HashMismatch"]

Kind = Literal["reach", "safety", "reach-avoid"]


class HashMismatch(UserError, ValueError):
    """A saved controller belongs to another model/parameters."""


@dataclass(frozen=True, eq=False)
class Controller:
    """Result of a synthesis: per-state arrays over the abstraction's state grid (flat indices).

    ``winning (S,)`` bool; ``steps (S,)`` int32: worst-case steps to the target (0 in it; −1 outside
    the domain; for safety 0 on the whole domain); ``choice (S,)`` int32 input index (−1 outside);
    ``admissible`` bit-packed ``(S, ceil(M/8))``: inputs that keep the guarantee (for reach: lead
    strictly closer, for safety / in the target: keep invariance).

    Reach-avoid controllers have one bit of memory: until the target is reached they use ``choice``
    on ``winning``; from then on the safety controller ``safe_choice`` on ``invariant`` (⊇ winning)
    keeps □B forever.  ``invariant``/``safe_choice`` are None for the other kinds.
    """

    kind: Kind
    name: str
    winning: np.ndarray
    steps: np.ndarray
    choice: np.ndarray
    admissible: np.ndarray
    n_inputs: int
    key: str
    params: dict
    stats: dict = field(default_factory=dict)
    invariant: np.ndarray | None = None
    safe_choice: np.ndarray | None = None

    @property
    def domain_size(self) -> int:
        return int(self.winning.sum())

    @property
    def status(self) -> str:
        if self.domain_size == 0:
            return (f"{self.name}: the winning domain is empty — the abstract spec is unsatisfiable on this grid "
                    "(refine η/ω: eta_max/max_inputs, --eta-max/--max-inputs; shrink ε: epsilon_max, --epsilon-max; "
                    "or enlarge the target)")
        return f"{self.name}: {self.domain_size} winning states, max {int(self.steps.max())} steps"

    def admissible_inputs(self, state: int) -> np.ndarray:
        bits = np.unpackbits(self.admissible[state], count=self.n_inputs).astype(bool)
        return np.flatnonzero(bits)

    def arrays(self) -> dict[str, np.ndarray]:
        """The stored per-state arrays, by their archive names."""
        out = {"winning": self.winning, "steps": self.steps, "choice": self.choice, "admissible": self.admissible}
        if self.invariant is not None:
            out.update(invariant=self.invariant, safe_choice=self.safe_choice)
        return out

    def save(self, path: str | Path, **extra) -> Path:
        """Write a ``.npz`` whose ``meta`` records a sha256 per array and one over everything
        (:mod:`abstraction.integrity`); :func:`load_controller` refuses any mismatch."""
        from .integrity import save_archive

        return save_archive(path, {"format": 2, "kind": self.kind, "name": self.name, "n_inputs": self.n_inputs,
                                   "key": self.key, "params": self.params, **extra}, self.arrays())

    def __repr__(self) -> str:
        return (f"Controller({self.kind}, {self.name!r}: domain {self.domain_size}/{self.winning.size}, "
                f"max steps {int(self.steps.max()) if self.domain_size else -1}, key={self.key})")


def load_controller(path: str | Path, *, expect_key: str | None = None) -> Controller:
    """Load a saved controller after checking every array against its recorded sha256.

    Raises :class:`abstraction.integrity.IntegrityError` naming the file and what differs (an array,
    the metadata, or an unreadable archive), and :class:`HashMismatch` if ``expect_key`` (model +
    parameters hash) differs from the recorded one.
    """
    import zipfile

    from .integrity import IntegrityError, array_digest, meta_digest

    path = Path(path)
    names = ("winning", "steps", "choice", "admissible", "invariant", "safe_choice")
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            arrays = {k: z[k] for k in names if k in z.files}
            extra = sorted(set(z.files) - set(names) - {"meta"})
    except (zipfile.BadZipFile, OSError, EOFError, KeyError, ValueError, json.JSONDecodeError) as exc:
        raise IntegrityError(f"{path}: not a readable dbsynth controller archive ({type(exc).__name__}: "
                             f"{str(exc).splitlines()[0] if str(exc) else 'corrupt'}) — rerun `dbsynth run`") from None
    if isinstance(meta, dict) and meta.get("type") == "game":  # a memory controller (abstraction.games)
        from .games import load_game_controller

        return load_game_controller(path, expect_key=expect_key)
    if not isinstance(meta, dict) or "sha256" not in meta or "arrays_sha256" not in meta:
        raise IntegrityError(f"{path}: no integrity record (written by an older dbsynth, or not by dbsynth) — "
                             "rerun `dbsynth run`")
    if meta_digest(meta) != meta["sha256"]:
        raise IntegrityError(f"{path}: the metadata does not match its recorded sha256 (edited after dbsynth "
                             "wrote it) — rerun `dbsynth run`")
    recorded = meta["arrays_sha256"]
    if extra or set(arrays) != set(recorded):
        diff = sorted(set(arrays) ^ set(recorded)) + extra
        raise IntegrityError(f"{path}: arrays {diff} are missing or were added after dbsynth wrote it — "
                             "rerun `dbsynth run`")
    for k, a in arrays.items():
        if array_digest(k, a) != recorded[k]:
            raise IntegrityError(f"{path}: array {k!r} does not match its recorded sha256 (edited after dbsynth "
                                 "wrote it) — rerun `dbsynth run`")
    if expect_key is not None and meta["key"] != expect_key:
        raise HashMismatch(f"{path}: controller was built for key {meta['key']}, this model/parameters "
                           f"hash to {expect_key} — rebuild it (dbsynth run) instead of reusing it")
    return Controller(meta["kind"], meta["name"], arrays["winning"], arrays["steps"], arrays["choice"],
                      arrays["admissible"], int(meta["n_inputs"]), meta["key"], meta["params"], {"meta": meta},
                      arrays.get("invariant"), arrays.get("safe_choice"))


# ---------------------------------------------------------------------------------------------------
class _BoxTester:
    """Tests "post ⊆ Z" for many pairs via the summed-area table of Z.

    Per (slice, input) the 2ⁿ corner positions of the post box in the padded table are precomputed as
    constants relative to the source state (translation-invariant axes) or absolute (the others), so
    a test is one gather of 2ⁿ table entries per pair plus a signed sum.
    """

    def __init__(self, abs_: Abstraction, allowed: np.ndarray | None = None):
        a = self.a = abs_
        self.allowed = None if allowed is None else np.asarray(allowed, bool).reshape(a.n_states, a.n_inputs)
        self.shape = a.states.shape
        n = self.n = len(self.shape)
        shp = np.array(self.shape)
        bits = ((np.arange(2**n)[:, None] >> np.arange(n)) & 1).astype(bool)
        self.sign = np.where((n - bits.sum(1)) % 2 == 0, 1, -1).astype(np.int32)
        pshape = shp + 1
        self.pstrides = np.array([int(np.prod(pshape[k + 1:])) for k in range(n)], np.int64)
        self.rel = a.relative
        lo = a.lo.astype(np.int32)
        hi = a.hi.astype(np.int32)
        ok, self.smin, self.smax = a.slice_admissibility()
        # corner b of the padded table sits at lo_flat + Σ_{k∈b} (hi_k + 1 − lo_k)·stride_k
        ps = self.pstrides.astype(np.int32)
        lo = np.where(ok[..., None], lo, 0)
        hi = np.where(ok[..., None], hi, 0)
        lo_flat = np.zeros(ok.shape, np.int32)
        ext = []
        vol = np.ones(ok.shape, np.int32)
        for k in range(n):
            lo_flat += lo[..., k] * ps[k]
            width = hi[..., k] - lo[..., k] + 1
            ext.append(width * ps[k])
            vol *= width
        self.const = np.empty(ok.shape + (2**n,), np.int32)
        for b in range(2**n):
            c = lo_flat.copy()
            for k in np.flatnonzero(bits[b]):
                c += ext[k]
            self.const[..., b] = c
        self.vol = np.where(ok, vol, -1).astype(np.int32)
        self.ok = ok

    def table(self, Z: np.ndarray) -> np.ndarray:
        C = Z.reshape(self.shape).astype(np.int32)
        for k in range(self.n):
            np.cumsum(C, axis=k, dtype=np.int32, out=C)
        return np.pad(C, [(1, 0)] * self.n).ravel()

    def inside(self, C: np.ndarray, states: np.ndarray, chunk: int = 1 << 20) -> np.ndarray:
        """``(k, M)`` bool: pair allowed and its whole post in Z (C = :meth:`table` of Z)."""
        a = self.a
        out = np.empty((states.size, a.n_inputs), bool)
        step = max(1, chunk // max(1, a.n_inputs))
        rel = self.rel
        for s in range(0, states.size, step):
            multi = a.states.multi_index(states[s:s + step])
            sl = a.slice_of(multi)
            ok = self.ok[sl]
            if self.allowed is not None:
                ok = ok & self.allowed[states[s:s + step]]
            base = np.zeros(multi.shape[0], np.int64)
            if rel.any():
                src = multi[:, rel].astype(np.int32)[:, None, :]
                ok = ok & np.all((src >= self.smin[sl]) & (src <= self.smax[sl]), axis=-1)
                base = multi[:, rel] @ self.pstrides[rel]
            idx = self.const[sl] + base[:, None, None]
            cnt = np.take(C, idx, mode="clip") @ self.sign
            out[s:s + step] = ok & (cnt == self.vol[sl])
        return out


def _dilate(mask: np.ndarray, shape, D) -> np.ndarray:
    """States within D (per axis, index units) of a state in ``mask``."""
    idx = np.flatnonzero(mask)
    window = int(np.prod(2 * np.asarray(D) + 1))
    if idx.size == 0:
        return mask
    if idx.size * window < mask.size:  # small frontier: enumerate the window offsets directly
        multi = np.stack(np.unravel_index(idx, shape), -1)
        offs = np.stack(np.meshgrid(*[np.arange(-d, d + 1) for d in D], indexing="ij"), -1).reshape(-1, len(shape))
        cand = (multi[:, None, :] + offs[None]).reshape(-1, len(shape))
        keep = np.all((cand >= 0) & (cand < np.array(shape)), axis=1)
        out = np.zeros(mask.size, bool)
        out[np.ravel_multi_index(tuple(cand[keep].T), shape)] = True
        return out
    size = tuple(int(2 * d + 1) for d in D)
    from scipy.ndimage import maximum_filter

    return maximum_filter(mask.reshape(shape).view(np.uint8), size=size, mode="constant").ravel().astype(bool)


def _packbits_rows(mask: np.ndarray) -> np.ndarray:
    """``np.packbits(mask, axis=1)`` for a bool ``(S, M)`` mask, without its per-row cost: numpy packs a
    narrow row at a time (15 ms for 641,601 × 2, 63 ms for 10⁶ × 10); a few column passes (M ≤ 4) or
    one pack of the rows padded to whole bytes does the same in 2–13 ms."""
    S, M = mask.shape
    nb = (M + 7) // 8
    if M <= 4:
        out = np.zeros((S, nb), np.uint8)
        for k in range(M):
            out[:, 0] |= mask[:, k].view(np.uint8) << np.uint8(7 - k)
        return out
    if M % 8:
        padded = np.zeros((S, 8 * nb), bool)
        padded[:, :M] = mask
        mask = padded
    return np.packbits(np.ascontiguousarray(mask).reshape(-1)).reshape(S, nb)


def _pack(adm: np.ndarray, states: np.ndarray, S: int, M: int, into: np.ndarray | None = None) -> np.ndarray:
    out = np.zeros((S, (M + 7) // 8), np.uint8) if into is None else into
    if states.size:
        out[states] = _packbits_rows(np.asarray(adm, bool).reshape(states.size, M))
    return out


def controller_key(abs_: Abstraction, kind: str, *masks: np.ndarray | None) -> str:
    """Content hash of the abstraction's key, the spec masks and the allowed-pair mask."""
    h = hashlib.sha256(abs_.key.encode() + kind.encode())
    for m in masks:
        h.update(b"-" if m is None else np.packbits(np.asarray(m, bool)).tobytes())
    return h.hexdigest()[:16]


def _slice_layout(a: Abstraction):
    """The kernels' view of the slices: dependent axes and their strides in the slice index."""
    dep = np.flatnonzero(~a.relative).astype(np.int64)
    sl_shape = np.array(a.slice_shape, np.int64)
    sl_strides = np.array([int(np.prod(sl_shape[j + 1:])) for j in range(dep.size)], np.int64)
    return dep, sl_strides


def _safety_core(abs_: Abstraction, safe: np.ndarray, allowed, engine: str = "auto"):
    """νZ. safe ∩ Pre(Z); returns (Z, iterations, alive pairs of Z's states or None, tester or None).

    The compiled engine needs no summed-area tester (its per-pair corner tables take 2ⁿ int32 per pair)."""
    if _use_numba(engine):
        from ._kernels import safety_fixed_point

        Z = safe.copy()
        dep, sl_strides = _slice_layout(abs_)
        if allowed is not None:
            allowed = np.ascontiguousarray(np.asarray(allowed, bool).reshape(abs_.n_states, abs_.n_inputs))
        alive, removed = safety_fixed_point(np.array(abs_.states.shape), abs_.relative.copy(), dep, sl_strides,
                                            abs_.lo, abs_.hi, abs_.valid, allowed, Z)
        return Z, removed, alive, None
    tester = _BoxTester(abs_, allowed)
    shape, D = abs_.states.shape, abs_.reach_radius()
    Z = safe.copy()
    check = Z.copy()
    it = 0
    while True:
        it += 1
        cand = np.flatnonzero(check & Z)
        if cand.size == 0:
            break
        C = tester.table(Z)
        keep = tester.inside(C, cand).any(1)
        removed = cand[~keep]
        if removed.size == 0:
            break
        Z[removed] = False
        rm = np.zeros_like(Z)
        rm[removed] = True
        check = _dilate(rm, shape, D)
    return Z, it, None, tester


def solve_safety(abs_: Abstraction, safe: np.ndarray, *, allowed: np.ndarray | None = None,
                 engine: str = "auto") -> Controller:
    """Maximal controlled invariant inside ``safe`` (flat bool mask), maximally permissive.

    ``allowed``: optional ``(states, inputs)`` mask of pairs that may be used at all (e.g. the
    inter-sample tube check of :func:`abstraction.spec.intersample_allowed`).  ``engine``:
    ``'numba'`` (predecessor counting on a worklist), ``'numpy'`` (re-testing sweeps) or ``'auto'``.
    """
    t0 = time.perf_counter()
    safe = np.asarray(safe, bool).ravel()
    Z, iters, alive, tester = _safety_core(abs_, safe, allowed, engine)
    S, M = abs_.n_states, abs_.n_inputs
    if alive is not None:
        from ._kernels import pack_rows

        # the worklist leaves a removed (or never safe) state without alive pairs, so the whole
        # table packs as it is (no (domain, inputs) copy), with the first admissible input as the
        # choice (−1 outside the domain) in the same pass
        packed = np.zeros((S, (M + 7) // 8), np.uint8)
        choice = np.empty(S, np.int32)
        pack_rows(alive, packed, choice)
    else:
        dom = np.flatnonzero(Z)
        adm = tester.inside(tester.table(Z), dom) if dom.size else np.zeros((0, abs_.n_inputs), bool)
        choice = np.full(S, -1, np.int32)
        choice[dom] = np.argmax(adm, axis=1)
        packed = _pack(adm, dom, S, M)
    steps = np.full(S, -1, np.int32)
    steps[Z] = 0
    key = controller_key(abs_, "safety", safe, allowed)
    return Controller("safety", abs_.name, Z, steps, choice, packed, M, key,
                      dict(abs_.params), {"seconds": time.perf_counter() - t0, "iterations": iters})


def _use_numba(engine: str) -> bool:
    if engine not in ("auto", "numba", "numpy"):
        raise ValueError(f"engine must be 'auto', 'numba' or 'numpy', got {engine!r}")
    from ._kernels import HAVE_NUMBA

    return engine == "numba" or (engine == "auto" and HAVE_NUMBA)


def _reach_core(abs_, target, within, allowed, tester, S, M, engine="auto"):
    """Backward BFS: returns winning, steps (−1 unreached), choice, admissible (packed), layers.

    ``engine='numba'`` (default when available): the compiled watched-cell worklist of
    :mod:`abstraction._kernels`, linear in the transitions; ``'numpy'``: the vectorized layered BFS.
    """
    if _use_numba(engine):
        from ._kernels import reach_fixed_point

        a = abs_
        dep, sl_strides = _slice_layout(a)
        steps, choice, adm = reach_fixed_point(
            np.array(a.states.shape, np.int64), a.relative.copy(), dep, sl_strides, a.lo, a.hi, a.valid,
            None if allowed is None else np.asarray(allowed, bool).reshape(S, M), target & within, within, M)
        return steps >= 0, steps, choice, adm, int(steps.max(initial=0))
    shape, D = abs_.states.shape, abs_.reach_radius()
    Z = target & within
    steps = np.where(Z, 0, -1).astype(np.int32)
    choice = np.full(S, -1, np.int32)
    adm = np.zeros((S, (M + 7) // 8), np.uint8)
    frontier = Z.copy()
    layer = 0
    while frontier.any():
        layer += 1
        cand = np.flatnonzero(_dilate(frontier, shape, D) & within & ~Z)
        if cand.size == 0:
            break
        ins = tester.inside(tester.table(Z), cand)
        won = ins.any(1)
        new = cand[won]
        if new.size == 0:
            break
        choice[new] = np.argmax(ins[won], axis=1)
        _pack(ins[won], new, S, M, into=adm)
        steps[new] = layer
        Z[new] = True
        frontier = np.zeros_like(Z)
        frontier[new] = True
    return Z, steps, choice, adm, layer


def solve_reach(abs_: Abstraction, target: np.ndarray, *, avoid: np.ndarray | None = None,
                allowed: np.ndarray | None = None, engine: str = "auto") -> Controller:
    """Least fixed point: states that reach ``target`` for sure, with worst-case steps.

    ``avoid``: states that get no transitions (e.g. cells touching obstacles); they are never entered
    because no post containing them is ⊆ the winning set.  ``engine``: ``'numba'`` (the compiled
    worklist, linear in the transitions), ``'numpy'`` (vectorized layers) or ``'auto'``.
    """
    t0 = time.perf_counter()
    target = np.asarray(target, bool).ravel()
    within = np.ones_like(target) if avoid is None else ~np.asarray(avoid, bool).ravel()
    tester = None if _use_numba(engine) else _BoxTester(abs_, allowed)
    S, M = abs_.n_states, abs_.n_inputs
    Z, steps, choice, adm, layers = _reach_core(abs_, target, within, allowed, tester, S, M, engine)
    key = controller_key(abs_, "reach", target, within, allowed)
    return Controller("reach", abs_.name, Z, steps, choice, adm, M, key, dict(abs_.params),
                      {"seconds": time.perf_counter() - t0, "layers": layers})


def solve_reach_avoid(abs_: Abstraction, target: np.ndarray, safe: np.ndarray, *,
                      allowed: np.ndarray | None = None, engine: str = "auto") -> Controller:
    """◇R ∧ □B: reach ``target`` inside the maximal invariant of ``safe``, then stay in it forever."""
    t0 = time.perf_counter()
    target = np.asarray(target, bool).ravel()
    safe = np.asarray(safe, bool).ravel()
    S, M = abs_.n_states, abs_.n_inputs
    inv, iters, alive, tester = _safety_core(abs_, safe, allowed, engine)
    Z, steps, choice, adm, layers = _reach_core(abs_, target, inv, allowed, tester, S, M, engine)
    # in R ∩ Safe: the safety controller's inputs; after the target, the safety controller on Safe
    dom = np.flatnonzero(inv)
    safe_choice = np.full(S, -1, np.int32)
    if dom.size:
        ins = alive[dom] if alive is not None else tester.inside(tester.table(inv), dom)
        safe_choice[dom] = np.argmax(ins, axis=1)
        tgt = np.flatnonzero(target[dom])
        choice[dom[tgt]] = safe_choice[dom[tgt]]
        _pack(ins[tgt], dom[tgt], S, M, into=adm)
    key = controller_key(abs_, "reach-avoid", target, safe, allowed)
    return Controller("reach-avoid", abs_.name, Z, steps, choice, adm, M, key, dict(abs_.params),
                      {"seconds": time.perf_counter() - t0, "layers": layers, "safety_iterations": iters,
                       "invariant": int(inv.sum())}, inv, safe_choice)
