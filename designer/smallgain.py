r"""Small-gain test of Thm. 3: ``A = diag(λ_i c_α,i)``, ``B_ij = c_σ,i`` for j ∈ N(i).

Feasible iff some ``s > 0`` has ``(−A + B) s < 0``.  We solve that as an LP (HiGHS via scipy), report
the spectral test ρ(A⁻¹B) < 1 (Remark 3) computed per strongly connected component of the coupling
graph — ρ of a reducible matrix is the max over its irreducible diagonal blocks, and a feed-forward
cascade is mostly 1×1 blocks with ρ = 0 — and, on failure, name the components (rows) whose ρ ≥ 1.

Only certified (bisimulation) subsystems take part: :func:`designer.certify` passes the rows and
edges among them, a growth-bound subsystem being a bounded disturbance over its X' to its neighbours
(robust coupling, no gain term; see :mod:`designer.certify`).  With no row at all the test holds
vacuously.

For linear K∞ bounds the paper (Sec. V-C, remark (b)) takes ``c_α,i = α_i``, ``c_σ,i = σ_d,i`` and
ϑ(r) = r; its N = 3 figure ρ = 0.4606 uses ``c_α = 1``.  Both are available (``c_alpha``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

__all__ = ["SmallGain", "small_gain"]


@dataclass(frozen=True, eq=False)
class SmallGain:
    """Result of the small-gain test.

    ``rho``: ρ(A⁻¹B); ``s``: a positive vector with ``(−A+B)s < 0`` (None on failure);
    ``a``: the diagonal of A, ``λ_i c_α,i``; ``margin``: ``min_i ((A−B)s)_i / (As)_i`` ∈ (0, 1] on
    success; ``failing``: names of the rows in
    strongly connected components with ρ ≥ 1; ``status``: text that says what to do.
    """

    names: tuple[str, ...]
    a: np.ndarray
    B: sp.csr_matrix
    rho: float
    s: np.ndarray | None
    margin: float
    failing: tuple[str, ...]
    status: str

    @property
    def ok(self) -> bool:
        return self.s is not None

    def to_dict(self) -> dict:
        return {"rho": self.rho, "margin": self.margin, "ok": self.ok, "failing": list(self.failing),
                "status": self.status, "s": None if self.s is None else self.s.tolist()}

    def __repr__(self) -> str:
        return f"SmallGain(ok={self.ok}, ρ(A⁻¹B)={self.rho:.4f}, margin={self.margin:.4f}, {self.status})"


def _rho_block(M: sp.csr_matrix) -> float:
    k = M.shape[0]
    if M.nnz == 0:
        return 0.0
    if k <= 400:
        return float(np.max(np.abs(np.linalg.eigvals(M.toarray()))))
    from scipy.sparse.linalg import ArpackNoConvergence, eigs

    try:
        vals = eigs(M.astype(float), k=1, which="LM", return_eigenvectors=False, maxiter=10000)
    except ArpackNoConvergence:  # e.g. a pure cycle: all eigenvalues share the modulus ρ
        if k > 5000:
            raise
        return float(np.max(np.abs(np.linalg.eigvals(M.toarray()))))
    return float(np.abs(vals).max())


_BATCH_FLOATS = 1 << 22  # dense blocks per batched eigvals call (32 MiB of float64)


def _rho_components(M: sp.csr_matrix, ncomp: int, label: np.ndarray) -> np.ndarray:
    """ρ of each irreducible diagonal block ``M[C, C]`` (C a strongly connected component), vectorized
    over the components: no Python loop per component, which matters for a cascade of 10⁵ pairs
    (10⁵ blocks of size 2).

    Size 1: ``|M_ii|`` (0 without a self-loop).  Size 2: the closed form of the 2×2 eigenvalues
    ``(a+d)/2 ± √(((a−d)/2)² + bc)`` (a complex pair has modulus ``√|ad − bc|``).  Sizes 3..400: the
    blocks of one size are gathered into a dense stack (entries scattered by each node's position
    inside its component) and batched ``np.linalg.eigvals`` calls give all of them.  Larger blocks
    (few, by the node count) go to :func:`_rho_block` one by one.
    """
    N = M.shape[0]
    size = np.bincount(label, minlength=ncomp)
    order = np.argsort(label, kind="stable")
    start = np.concatenate([[0], np.cumsum(size)[:-1]])
    pos = np.empty(N, np.int64)
    pos[order] = np.arange(N) - start[label[order]]    # each node's index inside its component
    coo = M.tocoo()
    inside = label[coo.row] == label[coo.col]
    r, c, v, lab = coo.row[inside], coo.col[inside], coo.data[inside], label[coo.row[inside]]
    rho = np.zeros(ncomp)
    one = inside & (coo.row == coo.col) & (size[label[coo.row]] == 1)
    rho[label[coo.row[one]]] = np.abs(coo.data[one])
    for k in np.unique(size[size > 1]):
        comps = np.flatnonzero(size == k)
        sel = size[lab] == k
        if k == 2:
            blk = np.zeros((comps.size, 2, 2))
            where = np.searchsorted(comps, lab[sel])
            np.add.at(blk, (where, pos[r[sel]], pos[c[sel]]), v[sel])
            a, b, cc, d = blk[:, 0, 0], blk[:, 0, 1], blk[:, 1, 0], blk[:, 1, 1]
            h, disc = 0.5 * (a + d), 0.25 * (a - d) ** 2 + b * cc
            root = np.sqrt(np.maximum(disc, 0.0))
            # real pair h ± √disc, or a complex pair of modulus √det
            rho[comps] = np.where(disc >= 0, np.maximum(np.abs(h + root), np.abs(h - root)),
                                  np.sqrt(np.abs(a * d - b * cc)))
        elif k <= 400:
            per = max(1, _BATCH_FLOATS // int(k * k))
            rs, cs, vs, ls = r[sel], c[sel], v[sel], lab[sel]
            for lo in range(0, comps.size, per):  # chunks bound the dense stack's memory
                part = comps[lo:lo + per]
                m = (ls >= part[0]) & (ls <= part[-1])
                blk = np.zeros((part.size, k, k))
                np.add.at(blk, (np.searchsorted(part, ls[m]), pos[rs[m]], pos[cs[m]]), vs[m])
                rho[part] = np.abs(np.linalg.eigvals(blk)).max(axis=1)
        else:
            for comp in comps:
                idx = order[start[comp]:start[comp] + k]
                rho[comp] = _rho_block(M[idx][:, idx].tocsr())
    return rho


def small_gain(names, lam, c_alpha, c_sigma, edges) -> SmallGain:
    """Small-gain test for vectors ``lam``, ``c_alpha``, ``c_sigma`` (shape ``(N,)``) and ``edges``.

    ``edges``: integer array ``(E, 2)`` of ``(i, j)`` with j ∈ N(i).
    """
    names = tuple(names)
    N = len(names)
    lam, c_alpha, c_sigma = (np.asarray(v, float).reshape(N) for v in (lam, c_alpha, c_sigma))
    edges = np.asarray(edges, np.int64).reshape(-1, 2)
    if N == 0:  # no certified subsystem (every one has the growth-bound relation): nothing to test
        return SmallGain(names, np.zeros(0), sp.csr_matrix((0, 0)), 0.0, np.zeros(0), 1.0, (),
                         "small-gain: no certified subsystem (every subsystem has the growth-bound relation)")
    a = lam * c_alpha
    B = sp.csr_matrix((c_sigma[edges[:, 0]], (edges[:, 0], edges[:, 1])), shape=(N, N))
    B.sum_duplicates()
    B.data[:] = c_sigma[np.repeat(np.arange(N), np.diff(B.indptr))]  # one entry per neighbour
    AiB = sp.diags(1.0 / a) @ B
    from scipy.sparse.csgraph import connected_components

    ncomp, label = connected_components(B, directed=True, connection="strong")
    rho_comp = _rho_components(AiB.tocsr(), ncomp, label)
    rho = float(rho_comp.max()) if ncomp else 0.0
    failing = tuple(names[i] for i in np.flatnonzero(rho_comp[label] >= 1.0))
    # LP: find s ≥ 1 with (A − B) s ≥ 1 (homogeneous, so this normalisation loses nothing)
    M = (sp.diags(a) - B).tocsr()
    from scipy.optimize import linprog  # local: keep `import designer` light

    res = linprog(np.ones(N), A_ub=-M, b_ub=-np.ones(N), bounds=[(1.0, None)] * N, method="highs")
    if res.status == 0 and not failing:
        s = res.x
        margin = float(np.min((M @ s) / (a * s)))
        status = f"small-gain holds: ρ(A⁻¹B) = {rho:.4f} < 1, margin {margin:.3g}"
        return SmallGain(names, a, B, rho, s, margin, (), status)
    if not failing:  # LP failed for numerical reasons though ρ < 1: Perron-based fallback
        failing = tuple(names[i] for i in np.argsort(-(B @ np.ones(N)) / a)[:3])
    shown = ", ".join(failing[:8]) + (" …" if len(failing) > 8 else "")
    status = (f"small-gain fails: ρ(A⁻¹B) = {rho:.4f} ≥ 1; the coupling dominates in rows {shown} — "
              "weaken the coupling (smaller σ_d), or increase their decay rate λ")
    return SmallGain(names, a, B, rho, None, float(1 - rho), failing, status)
