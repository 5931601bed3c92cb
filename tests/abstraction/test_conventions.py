"""Issue 7 §3: certificates in the paper's Euclidean convention must never reach tuning or synthesis.

The counterexample of the review is kept verbatim: with ``CertifyOptions(norm='paper')`` constants a
design can be valid by Cor. 1's arithmetic and still break the relation on the ∞-norm grid.
"""

import numpy as np
import pytest

from abstraction import AbstractionOptions, Grid, abstract
from abstraction.closedloop import synthesize_network
from designer import CertifyOptions, ConventionError, Design, cascade, certify, tune
from designer.linear import flow_operators
from designer.tuning import _groups

TAU, EPS, OMEGA, ETA = 0.25, 0.28083535, 0.08892134, 0.04245122
XHAT = np.array([2.5470731615, 3.0564877938])
UHAT, U, W = -3.0233257005, -3.1122470447, -4.2
Q0 = np.array([2.4418703888, 2.7961017942])


@pytest.fixture(scope="module")
def paper_cert():
    return certify(cascade(1), options=CertifyOptions(norm="paper"))


def test_counterexample_breaks_the_relation_under_paper_constants(paper_cert):
    """The review's pair: V(q0, x̂) = αε, yet every stored successor of (x̂, û) has V > 1.04·αε."""
    net = paper_cert.network
    s = net["s1_1"]
    c = paper_cert["s1_1"].certificate
    bound = c.alpha_lo * EPS
    assert c.V(Q0[None], XHAT[None])[0] == pytest.approx(bound, rel=1e-6)
    A, B, E, c0 = s.affine_matrices
    Phi, G = flow_operators(A, np.hstack([B, E, c0[:, None]]), TAU)
    q1 = Phi @ Q0 + G @ np.array([U, W, 1.0])          # w ≡ −4.2 is constant: the flow is exact
    states = Grid.from_box(s.X.lower, s.X.upper, ETA)
    inputs = Grid.from_box(s.U.lower, s.U.upper, OMEGA)
    Wb = net.W("s1_1")
    ab = abstract(s, states, inputs, tau=TAU, w_lower=Wb.lower, w_upper=Wb.upper,
                  options=AbstractionOptions(coupling="grid"))
    src = states.flat_index(states.nearest(XHAT[None]))
    ui = inputs.flat_index(inputs.nearest(np.array([[UHAT]])))
    # the review gave x̂ and û to 10 digits: they are the grid point and input nearest to them
    assert np.max(np.abs(states.points(src) - XHAT)) < 1e-6 and abs(inputs.points(ui)[0, 0] - UHAT) < 1e-6
    lo, hi, ok = ab.post_box(src, ui)
    assert ok.all()
    idx = np.stack(np.meshgrid(*[np.arange(lo[0, k], hi[0, k] + 1) for k in range(2)], indexing="ij"), -1)
    pts = states.first + states.spacing * idx.reshape(-1, 2)
    best = c.V(np.repeat(q1[None], len(pts), 0), pts).min()
    assert best / bound > 1.04          # the review measured 1.0498


def test_tune_refuses_paper_convention(paper_cert):
    with pytest.raises(ConventionError, match="norm='paper'.*CertifyOptions\\(norm='inf'\\)"):
        tune(paper_cert)


def test_synthesis_refuses_a_hand_made_design_with_paper_constants(paper_cert):
    net = paper_cert.network
    N = len(net)
    groups = _groups(paper_cert)
    ones = np.ones(N)
    design = Design(net.names, TAU, EPS * ones, OMEGA * ones, ETA * ones, ETA * ones, groups, paper_cert,
                    {n: "" for n in net.names}, {n: {"pairs": 0} for n in net.names}, [], "grid", {})
    with pytest.raises(ConventionError):
        synthesize_network(net, design)
