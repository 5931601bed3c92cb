"""Linear-systems maths shared by the designer and the abstraction: exact flows and input gains."""

from __future__ import annotations

import numpy as np
from scipy.linalg import expm

__all__ = ["flow_operators", "robust_input_gain", "metzler"]


def metzler(A: np.ndarray) -> np.ndarray:
    """Metzler majorant of A: ``M_kk = A_kk``, ``M_kl = |A_kl|`` (then ``|e^{At}| ≤ e^{Mt}`` elementwise)."""
    M = np.abs(A)
    np.fill_diagonal(M, np.diag(A))
    return M


def flow_operators(A: np.ndarray, B: np.ndarray, tau: float) -> tuple[np.ndarray, np.ndarray]:
    """``Φ = e^{Aτ}`` and ``Γ = ∫₀^τ e^{As} ds · B`` from one matrix exponential."""
    n, q = A.shape[0], B.shape[1]
    M = np.zeros((n + q, n + q))
    M[:n, :n] = A
    M[:n, n:] = B
    F = expm(M * tau)
    return F[:n, :n], F[:n, n:]


def robust_input_gain(A: np.ndarray, E: np.ndarray, tau: float, pieces: int = 64) -> np.ndarray:
    """Sound elementwise bound on ``∫₀^τ |e^{As} E| ds`` (so ``|∫₀^τ e^{A(τ−s)}E w(s) ds| ≤ (·) w_r``
    for any measurable ``|w(s) − w_c| ≤ w_r``).

    On each piece ``[s_j, s_j + h]``: ``e^{As} = e^{As_j} e^{Aσ}`` and ``|e^{Aσ}| ≤ e^{Mσ}`` for the
    Metzler majorant M of A, so ``∫|e^{As}E| ≤ Σ_j |e^{As_j}| (∫₀^h e^{Mσ}dσ) |E|`` — tight as h → 0.
    """
    n = A.shape[0]
    M = metzler(A)
    h = tau / pieces
    _, IM = flow_operators(M, np.eye(n), h)
    step = expm(A * h)
    P = np.eye(n)
    acc = np.zeros((n, n))
    for _ in range(pieces):
        acc += np.abs(P)
        P = P @ step
    return acc @ IM @ np.abs(E)


