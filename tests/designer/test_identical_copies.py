"""Identical subsystems at scale (issue 11): the templated cascade, shared per-class work, the
vectorized small-gain test — each compared with an independent computation, and the per-class work
counted so that a regression that grows with N fails."""

import importlib

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import designer.model as model_mod
from designer import certify
from designer.examples import CASCADE_A, U1, U2, X1, X2, _spec, cascade
from designer.model import ControlSystem, Network, _fingerprint
from designer.smallgain import _rho_components, small_gain
from designer.spec import Ellipsoid
from designer.tuning import _groups

certify_mod = importlib.import_module("designer.certify")  # the package binds the name to the function


def _fresh_cascade(N: int) -> Network:
    """The cascade as it was built before templates: fresh symbols and spec objects per subsystem."""
    A = ca.DM(CASCADE_A)
    systems, couplings, specs = [], {}, {}
    for i in range(1, N + 1):
        x, u = ca.SX.sym(f"a{i}", 2), ca.SX.sym(f"b{i}", 1)
        w = ca.SX.sym(f"c{i}", 1 if i == 1 else 2)
        g = u + 0.1 * w[0] + (0.1 * w[1] if i > 1 else 0)
        systems.append(ControlSystem(f"s1_{i}", x, u, w, A @ x + ca.vertcat(0, g), X1, U1))
        couplings[f"s1_{i}"] = ((f"s2_{i}", 1),) if i == 1 else ((f"s1_{i-1}", 1), (f"s2_{i}", 1))
        specs[f"s1_{i}"] = _spec(X1, Ellipsoid([1.5, 0.0], np.eye(2) / 0.94))
        x, u, w = ca.SX.sym(f"d{i}", 2), ca.SX.sym(f"e{i}", 1), ca.SX.sym(f"h{i}", 1)
        systems.append(ControlSystem(f"s2_{i}", x, u, w, A @ x + ca.vertcat(0, u + 0.3 * w[0]), X2, U2))
        couplings[f"s2_{i}"] = ((f"s1_{i}", 1),)
        specs[f"s2_{i}"] = _spec(X2, Ellipsoid([-1.5, 0.0], np.eye(2) / 0.7))
    return Network(tuple(systems), couplings, specs)


@pytest.mark.parametrize("N", [1, 2, 3, 6])
def test_templated_cascade_equals_fresh_construction(N, rng):
    a, b = cascade(N), _fresh_cascade(N)
    assert a.names == b.names and a.couplings == b.couplings
    assert a.content_key() == b.content_key()
    assert a.structural_keys == b.structural_keys
    assert a.structural_keys == tuple(s.structural_key(a.W(s.name) if s.p else None) for s in a.systems)
    for sa, sb in zip(a.systems, b.systems):   # the same dynamics, evaluated
        X, U, W = rng.uniform(-3, 3, (50, 2)), rng.uniform(-5, 5, (50, 1)), rng.uniform(-3, 3, (50, sa.p))
        assert np.array_equal(sa.fn_batch(X, U, W), sb.fn_batch(X, U, W))
        assert (sa.n, sa.m, sa.p) == (sb.n, sb.m, sb.p)
    assert np.array_equal(a.edges(), b.edges())
    assert np.array_equal(_groups(certify(a)), _groups(certify(b))) if N <= 3 else True


def test_edges_first_appearance_order_brute_force():
    net = _fresh_cascade(4)
    brute = [(net.index(s.name), net.index(j)) for s in net.systems for j in net.neighbours(s.name)]
    assert net.edges().tolist() == [list(e) for e in brute]
    assert not net.edges().flags.writeable


def test_renamed_shares_and_validates():
    s = cascade(2).systems[2]
    c = s.renamed("copy")
    assert c.name == "copy" and c.f is s.f and c.fn is s.fn and c.X is s.X
    assert c.structural_key() == s.structural_key()
    with pytest.raises(model_mod.ModelError, match="name"):
        s.renamed("")


def test_compose_of_copies_with_shared_symbols(rng):
    """Copies share SX symbols; compose must still keep the members apart (fresh symbols)."""
    a, b = cascade(4), _fresh_cascade(4)
    members = ["s1_2", "s2_2", "s1_3", "s2_3", "s1_4"]   # s1_3, s1_4 copy s1_2's symbols
    ca_, ea = a.compose(members)
    cb, eb = b.compose(members)
    assert ea == eb and ca_.n == cb.n == 10
    X, U, W = rng.uniform(-3, 3, (40, 10)), rng.uniform(-5, 5, (40, 5)), rng.uniform(-3, 3, (40, ca_.p))
    assert np.allclose(ca_.fn_batch(X, U, W), cb.fn_batch(X, U, W))


def test_structural_keys_differ_when_content_differs():
    """Identity sharing never merges different content: same f object, different X'."""
    s = cascade(1).systems[1]
    t = ControlSystem("t", s.x, s.u, s.w, s.f, ([-1, -1], [1, 1]), s.U)
    u = ControlSystem("u", s.x, s.u, s.w, s.f, s.X, s.U)
    net = Network((s.renamed("a"), t, u), {"a": (("t", 0),), "t": (("u", 0),), "u": (("t", 0),)})
    k = net.structural_keys
    assert k[0] != k[1] and k[0] == k[2]   # u: equal content, built separately — same key


def test_per_class_work_does_not_grow_with_N(monkeypatch):
    """Counted, not timed: f is printed once per template, ψ_cw once per (class, neighbour rates),
    each spec fingerprinted once per distinct object — for 50 pairs as for 5."""
    counts = {"f": 0, "psi": 0, "fp": 0}
    f_text = ControlSystem._f_text.func
    monkeypatch.setattr(ControlSystem, "_f_text", _counting_cached(f_text, counts, "f"))
    orig_norm = certify_mod.inf_to_2_norm

    def norm(*a, **k):
        counts["psi"] += 1
        return orig_norm(*a, **k)

    monkeypatch.setattr(certify_mod, "inf_to_2_norm", norm)
    orig_fp = model_mod._fingerprint
    calls = []
    monkeypatch.setattr(model_mod, "_fingerprint", lambda o: calls.append(1) or orig_fp(o))
    per_n = {}
    for N in (5, 50):
        for k in counts:
            counts[k] = 0
        calls.clear()
        net = cascade(N)
        cert = certify(net)
        net.content_key()
        _groups(cert)
        counts["fp"] = len(calls)
        per_n[N] = dict(counts)
        assert cert.stats["distinct"] == 3
    assert per_n[5] == per_n[50], per_n
    # fp counts the recursive calls too: two distinct specs, fingerprinted by content_key and by _groups
    assert per_n[50]["f"] == 3 and per_n[50]["psi"] <= 2 * 5 and per_n[50]["fp"] <= 100


def _counting_cached(func, counts, key):
    from functools import cached_property

    def wrapped(self):
        counts[key] += 1
        return func(self)

    prop = cached_property(wrapped)
    prop.__set_name__(ControlSystem, "_f_text")
    return prop


def test_certify_copies_match_fresh_network():
    a, b = certify(cascade(4)), certify(_fresh_cascade(4))
    for x, y in zip(a.subsystems, b.subsystems):
        assert x.name == y.name and x.certificate.name == x.name
        assert x.psi.upper == y.psi.upper and x.psi_cw.upper == y.psi_cw.upper and x.chi.upper == y.chi.upper
        assert x.certificate.lam == y.certificate.lam
    assert a.smallgain.rho == pytest.approx(b.smallgain.rho, rel=1e-12)
    assert "smallgain_seconds" in a.stats


def test_groups_brute_force():
    net = cascade(5)
    cert = certify(net)
    uniq: dict = {}
    brute = [uniq.setdefault((s.key, _fingerprint(net.specs[n])), len(uniq)) for s, n in zip(cert.subsystems,
                                                                                            net.names)]
    assert _groups(cert).tolist() == brute


# -- the small-gain test per strongly connected component, vectorized ---------------------------------
def _brute_rho(M: np.ndarray, label: np.ndarray, ncomp: int) -> np.ndarray:
    out = np.zeros(ncomp)
    for c in range(ncomp):
        idx = np.flatnonzero(label == c)
        out[c] = np.abs(np.linalg.eigvals(M[np.ix_(idx, idx)])).max()
    return out


@settings(max_examples=60, deadline=None)
@given(sizes=st.lists(st.integers(1, 6), min_size=1, max_size=12), seed=st.integers(0, 2**31 - 1),
       signed=st.booleans())
def test_rho_components_against_dense_blocks(sizes, seed, signed):
    """Blocks of random sizes (random cycles inside, random feed-forward edges between, self-loops
    sometimes, signed entries sometimes): every component's ρ equals the dense eigenvalue computation."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    r = np.random.default_rng(seed)
    N = sum(sizes)
    M = np.zeros((N, N))
    start = 0
    for k in sizes:
        idx = r.permutation(np.arange(start, start + k))
        for a, b in zip(idx, np.roll(idx, 1)):   # a cycle: strongly connected
            if k > 1:
                M[a, b] = r.uniform(0.1, 2)
        extra = r.random((k, k)) < 0.3
        M[start:start + k, start:start + k] += extra * r.uniform(0, 1, (k, k))
        start += k
    # edges from later blocks to earlier ones only (strictly lower triangle): no cycle across blocks
    Mfull = M + np.tril(r.random((N, N)) < 0.15, -1) * r.uniform(0, 1, (N, N))
    if signed:
        Mfull = Mfull * np.where(r.random((N, N)) < 0.3, -1, 1)
    perm = r.permutation(N)
    Mfull = Mfull[np.ix_(perm, perm)]
    S = sp.csr_matrix(Mfull)
    ncomp, label = connected_components(S, directed=True, connection="strong")
    got = _rho_components(S, ncomp, label)
    assert np.allclose(got, _brute_rho(Mfull, label, ncomp), rtol=1e-9, atol=1e-12)


@settings(max_examples=30, deadline=None)
@given(n=st.integers(2, 30), seed=st.integers(0, 2**31 - 1), density=st.floats(0.02, 0.4))
def test_small_gain_rho_equals_dense_spectral_radius(n, seed, density):
    """ρ(A⁻¹B) of the whole matrix (dense eigenvalues) equals the per-component maximum, and the LP
    certificate s really satisfies (−A + B)s < 0 when the test holds."""
    r = np.random.default_rng(seed)
    lam, ca_, cs = r.uniform(0.2, 2, n), r.uniform(0.5, 2, n), r.uniform(0, 0.8, n)
    E = np.argwhere((r.random((n, n)) < density) & ~np.eye(n, dtype=bool))
    sg = small_gain([f"s{i}" for i in range(n)], lam, ca_, cs, E)
    B = np.zeros((n, n))
    B[E[:, 0], E[:, 1]] = cs[E[:, 0]]
    rho = np.abs(np.linalg.eigvals(np.diag(1 / (lam * ca_)) @ B)).max() if n else 0.0
    assert sg.rho == pytest.approx(rho, rel=1e-9, abs=1e-12)
    if sg.ok:
        assert rho < 1 and np.all((-np.diag(lam * ca_) + B) @ sg.s < 0)


def test_rho_components_large_block_and_many_pairs():
    """10⁴ pairs (the cascade's shape) and one block above the dense size limit."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    r = np.random.default_rng(1)
    P = 10_000
    a, b = r.uniform(0, 1, P), r.uniform(0, 1, P)
    rows = np.concatenate([2 * np.arange(P), 2 * np.arange(P) + 1, 2 * np.arange(1, P)])
    cols = np.concatenate([2 * np.arange(P) + 1, 2 * np.arange(P), 2 * np.arange(P - 1)])
    vals = np.concatenate([a, b, r.uniform(0, 1, P - 1)])
    S = sp.csr_matrix((vals, (rows, cols)), shape=(2 * P, 2 * P))
    ncomp, label = connected_components(S, directed=True, connection="strong")
    rho = _rho_components(S, ncomp, label)
    assert ncomp == P
    assert np.allclose(np.sort(rho), np.sort(np.sqrt(a * b)))   # [[0, a], [b, 0]]: ρ = √(ab)
    k = 450    # a cycle with chords, rows scaled to sum 0.7: a non-negative matrix with equal row sums has ρ = 0.7
    rows = np.concatenate([np.arange(k), r.integers(0, k, 3 * k)])
    cols = np.concatenate([(np.arange(k) + 1) % k, r.integers(0, k, 3 * k)])
    C = sp.csr_matrix((r.uniform(0.5, 1.5, rows.size), (rows, cols)), shape=(k, k))
    C = sp.diags(0.7 / np.asarray(C.sum(axis=1)).ravel()) @ C
    nc, lab = connected_components(C, directed=True, connection="strong")
    assert nc == 1
    assert _rho_components(C.tocsr(), nc, lab)[0] == pytest.approx(0.7, rel=1e-6)
