"""The closed loop's successor choice (closedloop._related_successors) against brute force.

Brute force: every grid point of the stored post inside the relation set's box, in raster order; the
nearest by V (first on ties), the farthest related one, or the best-scored related one.  The fast
path searches a shrunken box for the nearest rule and works in chunks; both must give the same
successors and the same V/(αε)."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from abstraction import Grid
from abstraction.closedloop import _related_successors


class _Cert:
    def __init__(self, P):
        self.P = P

    def V(self, x, xp):
        e = np.atleast_2d(x) - np.atleast_2d(xp)
        return np.sqrt(np.einsum("ki,ij,kj->k", e, self.P, e))


def _brute(grid, cert, aeps, rho0, q1, lo, hi, rule, score):
    shape = np.array(grid.shape)
    nq, rel = [], []
    for i in range(q1.shape[0]):
        clo = np.maximum(lo[i], np.ceil((q1[i] - rho0 - grid.first) / grid.spacing - 1e-9).astype(int))
        chi = np.minimum(hi[i], np.floor((q1[i] + rho0 - grid.first) / grid.spacing + 1e-9).astype(int))
        pts = [np.array(c) for c in np.ndindex(*np.maximum(chi - clo + 1, 0))]
        cand = np.array([clo + c for c in pts]).reshape(-1, q1.shape[1])
        x0 = np.clip(np.rint((q1[i] - grid.first) / grid.spacing).astype(int), lo[i], hi[i])
        if cand.shape[0] == 0:
            nq.append(int(np.ravel_multi_index(tuple(np.clip(x0, 0, shape - 1)), grid.shape)))
            rel.append(cert.V(q1[i], grid.first + grid.spacing * x0)[0] / aeps)
            continue
        v = cert.V(np.repeat(q1[i][None], cand.shape[0], 0), grid.first + grid.spacing * cand)
        j = int(np.argmin(v))
        rel.append(v[j] / aeps)
        related = v <= aeps * (1 + 1e-9)
        flat = np.ravel_multi_index(tuple(np.clip(cand, 0, shape - 1).T), grid.shape)
        if rule[i] == 1 and related.any():
            j = int(np.argmax(np.where(related, v, -np.inf)))
        elif rule[i] == 2 and related.any():
            j = int(np.argmax(np.where(related, score(flat[None], v[None])[0], -np.inf)))
        nq.append(int(flat[j]))
    return np.array(nq), np.array(rel)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 10**6), n=st.integers(1, 3), rules=st.sampled_from(["nearest", "mixed"]),
       cells=st.sampled_from([7, 1 << 19]))
def test_successor_choice_equals_brute_force(seed, n, rules, cells):
    rng = np.random.default_rng(seed)
    grid = Grid.from_box(-np.ones(n), np.ones(n), rng.uniform(0.03, 0.12, n))
    L = rng.normal(size=(n, n))
    P = L @ L.T + 0.3 * np.eye(n)
    P /= np.linalg.eigvalsh(P).min()
    cert = _Cert(P)
    aeps = rng.uniform(0.1, 0.4)
    rho0 = aeps * np.sqrt(np.diag(np.linalg.inv(P)))
    Q = 40
    q1 = rng.uniform(-1, 1, (Q, n))
    centre = np.rint((q1 + rng.normal(0, 0.1, (Q, n)) - grid.first) / grid.spacing).astype(np.int64)
    half = rng.integers(0, 6, (Q, n))
    lo = np.clip(centre - half, 0, np.array(grid.shape) - 1)
    hi = np.clip(centre + half, 0, np.array(grid.shape) - 1)
    rule = np.zeros(Q, np.int64) if rules == "nearest" else rng.integers(0, 3, Q)
    weights = rng.random(grid.size)

    def score(flat, v, *_):
        return weights[flat] + 1e-3 * v

    nq, rel = _related_successors(grid, cert, aeps, rho0, q1, lo, hi, rule, score, np.zeros((Q, 1)), rng,
                                  window_cap=1 << 20, cells=cells)
    nq_ref, rel_ref = _brute(grid, cert, aeps, rho0, q1, lo, hi, rule, score)
    np.testing.assert_allclose(rel, rel_ref, rtol=1e-12)
    np.testing.assert_array_equal(nq, nq_ref)
