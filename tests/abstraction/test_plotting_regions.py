"""Plots of the spec types with named regions (issue 9): regions labelled by name, visit order numbered."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from abstraction import Grid
from abstraction.plotting import _visit_order, domain
from designer.spec import DBA, LTL, BoxSet, Ellipsoid, Recurrence

HOA = Path(__file__).parent / "data" / "gf_p_gf_q.hoa"
P, Q = BoxSet([0.0], [1.0]), BoxSet([2.0], [3.0])


def _brute_entries(inside: np.ndarray) -> list[tuple[int, int]]:
    """Entries (time, region) by a plain double loop over the trace."""
    out = []
    for k in range(inside.shape[0]):
        for j in range(inside.shape[1]):
            if inside[k, j] and (k == 0 or not inside[k - 1, j]):
                out.append((k, j))
    return out


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-1.0, 4.0), min_size=1, max_size=30))
def test_visit_order_matches_brute_force(xs):
    spec = DBA(str(HOA), regions={"p": P, "q": Q})
    tr = np.array(xs)[:, None]
    inside = np.stack([P.contains(tr), Q.contains(tr)], axis=1)
    want = [(k, "pq"[j]) for k, j in _brute_entries(inside)][:6]
    assert _visit_order(spec, tr) == want


def test_visit_order_of_a_patrol():
    spec = Recurrence(targets=(P, Q), safe=BoxSet([-5.0], [5.0]))
    tr = np.array([[0.5], [0.5], [1.5], [2.5], [2.6], [0.1], [2.2]])
    assert _visit_order(spec, tr) == [(0, "R1"), (3, "R2"), (5, "R1"), (6, "R2")]
    assert _visit_order(spec, tr, max_marks=2) == [(0, "R1"), (3, "R2")]


def test_domain_labels_every_named_region():
    import matplotlib.pyplot as plt

    g = Grid.from_box([-2, -2], [2, 2], 0.1)
    a, b = Ellipsoid.ball([1.1, 0.0], 0.6), BoxSet([-1.5, 0.9], [-0.7, 1.7])
    specs = [DBA(str(HOA), regions={"p": a, "q": b}, safe=BoxSet([-2, -2], [2, 2])),
             LTL("F (p & F q)", regions={"p": a, "q": b}),
             Recurrence(targets=(a, b), safe=BoxSet([-2, -2], [2, 2]))]
    for spec, names in zip(specs, (["p", "q"], ["p", "q"], ["R1", "R2"])):
        fig, ax = plt.subplots()
        domain(ax, g, np.ones(g.size, bool), spec)
        texts = {t.get_text(): t.get_position() for t in ax.texts}
        assert sorted(texts) == names
        assert np.allclose(texts[names[0]], (1.1, 0.0)) and np.allclose(texts[names[1]], (-1.1, 1.3))
        assert len(ax.patches) >= 2          # both regions drawn as shapes
        plt.close(fig)


def test_parity_spec_regions_are_drawn():
    """A DPA names its regions like a DBA: the figures draw and label them (they were left out)."""
    from pathlib import Path

    from abstraction.plotting import _named_regions
    from designer.spec import DPA, BoxSet

    hoa = Path(__file__).parent / "data" / "gf_a_or_fg_b.hoa"
    a, b = BoxSet([0.8], [1.6]), BoxSet([-1.6], [-0.8])
    assert _named_regions(DPA(hoa, regions={"a": a, "b": b})) == {"a": a, "b": b}
