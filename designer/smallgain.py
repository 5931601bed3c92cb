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
    from scipy.sparse.linalg import eigs

    vals = eigs(M.astype(float), k=1, which="LM", return_eigenvectors=False, maxiter=10000)
    return float(np.abs(vals).max())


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
    rho_comp = np.zeros(ncomp)
    for c in np.unique(label[np.bincount(label, minlength=ncomp)[label] > 1]):
        idx = np.flatnonzero(label == c)
        rho_comp[c] = _rho_block(AiB[idx][:, idx].tocsr())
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
