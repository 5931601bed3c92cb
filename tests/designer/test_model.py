import casadi as ca
import numpy as np
import pytest

from designer import Box, ControlSystem, ModelError, Network, cascade


def _sys(name, n=2, p=1, X=None):
    x, u, w = ca.SX.sym(f"x{name}", n), ca.SX.sym(f"u{name}"), ca.SX.sym(f"w{name}", p)
    f = -x + ca.vertcat(*([u + (ca.sum1(w) if p else 0)] + [0] * (n - 1)))
    return ControlSystem(name, x, u, w, f, X or Box(-np.ones(n), np.ones(n)), Box([-1], [1]))


def test_box_validation():
    with pytest.raises(ModelError, match="inverted on axis 1"):
        Box([0, 2], [1, 1])
    with pytest.raises(ModelError, match="finite"):
        Box([0], [np.inf])


def test_dimension_mismatch_messages():
    x, u, w = ca.SX.sym("x", 2), ca.SX.sym("u"), ca.SX.sym("w", 0)
    with pytest.raises(ModelError, match="f has 1 entries but x has 2"):
        ControlSystem("a", x, u, w, x[0], Box([0, 0], [1, 1]), Box([0], [1]))
    with pytest.raises(ModelError, match="X' has dimension 1"):
        ControlSystem("a", x, u, w, -x, Box([0], [1]), Box([0], [1]))


def test_network_validation():
    a, b = _sys("a"), _sys("b")
    with pytest.raises(ModelError, match="self-loop"):
        Network((a, b), {"a": (("a", 0),), "b": (("a", 0),)})
    with pytest.raises(ModelError, match="unknown neighbour 'c'"):
        Network((a, b), {"a": (("c", 0),), "b": (("a", 0),)})
    with pytest.raises(ModelError, match="component 5 of 'b' out of range 0..1"):
        Network((a, b), {"a": (("b", 5),), "b": (("a", 0),)})
    with pytest.raises(ModelError, match="w has 1 components but 0 couplings"):
        Network((a, b), {"b": (("a", 0),)})


def test_nonfinite_f_detected():
    x, u, w = ca.SX.sym("x"), ca.SX.sym("u"), ca.SX.sym("w", 0)
    s = ControlSystem("pole", x, u, w, 1 / x, Box([-1], [1]), Box([0], [1]))
    with pytest.raises(ModelError, match="'pole': f is not finite"):
        Network((s,), {}).validate()


def test_affine_detection_and_matrices():
    net = cascade(2)
    s = net["s1_2"]
    assert s.is_affine
    A, B, E, c = s.affine_matrices
    np.testing.assert_allclose(A, [[-1, 1], [-1, -1]])
    np.testing.assert_allclose(B, [[0], [1]])
    np.testing.assert_allclose(E, [[0, 0], [0.1, 0.1]])
    np.testing.assert_allclose(c, 0)


def test_cascade_structure():
    net = cascade(3)
    assert len(net) == 6 and sum(s.n for s in net.systems) == 12
    assert net.neighbours("s1_2") == ["s1_1", "s2_2"]
    W = net.W("s1_2")
    np.testing.assert_allclose(W.lower, [-3.2, -4.2])
    with pytest.raises(ModelError, match="N must be an integer >= 1"):
        cascade(0)


def test_composition_matches_components(rng):
    net = cascade(2)
    comp, ext = net.compose(["s1_2", "s2_2"])
    assert ext == (("s1_1", 1),) and comp.n == 4 and comp.p == 1
    X = rng.uniform(-1, 1, (50, 4))
    U = rng.uniform(-1, 1, (50, 2))
    W = rng.uniform(-1, 1, (50, 1))
    got = comp.fn_batch(X, U, W)
    f1 = net["s1_2"].fn_batch(X[:, :2], U[:, :1], np.c_[W[:, 0], X[:, 3]])
    f2 = net["s2_2"].fn_batch(X[:, 2:], U[:, 1:], X[:, 1:2])
    np.testing.assert_allclose(got, np.c_[f1, f2])


def test_structural_key_identifies_copies():
    net = cascade(4)
    keys = {net[n].structural_key(net.W(n)) for n in net.names}
    assert len(keys) == 3  # s1_1 (one neighbour), s1_i (two), s2_i


# -- finite input sets (issue 8 §6) -----------------------------------------------------------------
def _modes(inputs=None, U=None, m=1, name="sw"):
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", m)
    f = -x + ca.vertcat(ca.sum1(u), 0)
    return ControlSystem(name, x, u, ca.SX(0, 1), f, Box([-1, -1], [1, 1]), U, inputs=inputs)


def test_finite_inputs_hull_and_given_box():
    s = _modes([[2.0], [1.0]])
    assert s.finite_inputs and s.inputs.shape == (2, 1) and not s.inputs.flags.writeable
    np.testing.assert_array_equal(s.U.lower, [1.0])          # U defaults to the points' box hull
    np.testing.assert_array_equal(s.U.upper, [2.0])
    np.testing.assert_array_equal(_modes([1, 2]).inputs, [[1.0], [2.0]])   # a flat list for a scalar u
    t = _modes([[0.0, 1.0], [1.0, -1.0], [0.5, 0.5]], U=Box([0, -1], [1, 1]), m=2)
    np.testing.assert_array_equal(t.U.upper, [1.0, 1.0])     # a given U' is kept
    assert not _modes(U=Box([0], [1])).finite_inputs


@pytest.mark.parametrize("kw,needle", [
    ({"inputs": [[1.0], [3.0]], "U": Box([0], [2])}, r"input point 1 = \[3.0\] lies outside U"),
    ({"inputs": [[1.0, 2.0]]}, r"shape \(K, m\) = \(K, 1\).*got shape \(1, 2\)"),
    ({"inputs": []}, r"shape \(K, m\)"),
    ({"inputs": [[1.0], [np.nan]]}, r"input point 1 = \[nan\] is not finite"),
    ({"inputs": [[1.0], [2.0], [1.0]]}, r"input point \[1.0\] is given 2 times \(rows \[0, 2\]\)"),
    ({"inputs": [["a"], ["b"]]}, "inputs must be a \\(K, m\\) array of numbers"),
    ({}, "give the input box U=Box"),
])
def test_finite_inputs_validation(kw, needle):
    with pytest.raises(ModelError, match=needle):
        _modes(**kw)


def test_finite_inputs_in_the_structural_key_and_compose():
    a, b = _modes([[1.0], [2.0]], name="a"), _modes([[1.0], [2.0]], name="b")
    c, box = _modes([[1.0], [1.5], [2.0]], name="c"), _modes(U=Box([1], [2]), name="d")
    assert a.structural_key() == b.structural_key()
    assert len({a.structural_key(), c.structural_key(), box.structural_key()}) == 3
    # a box-input system keeps the key it had before finite sets existed (no inputs term hashed)
    assert box.structural_key() == _modes(U=Box([1], [2]), name="e").structural_key()
    comp, _ = Network((a, c), {}).compose(["a", "c"])
    assert comp.inputs.shape == (6, 2)                        # the product of the members' sets
    assert {tuple(r) for r in comp.inputs} == {(p, q) for p in (1.0, 2.0) for q in (1.0, 1.5, 2.0)}
    with pytest.raises(ModelError, match="finite input sets and .* input boxes"):
        Network((a, box), {}).compose(["a", "d"])


def test_finite_inputs_check_finite_evaluates_the_points():
    """f is checked at the given points: a pole between the modes (never applied) is not an error."""
    x, u = ca.SX.sym("x"), ca.SX.sym("u")
    s = ControlSystem("pole", x, u, ca.SX(0, 1), -x + 1 / (u - 1.5), Box([-1], [1]), inputs=[[1.0], [2.0]])
    Network((s,), {}).validate()
    bad = ControlSystem("pole2", x, u, ca.SX(0, 1), -x + 1 / (u - 2.0), Box([-1], [1]), inputs=[[1.0], [2.0]])
    with pytest.raises(ModelError, match="'pole2': f is not finite"):
        Network((bad,), {}).validate()
