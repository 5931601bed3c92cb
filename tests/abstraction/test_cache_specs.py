"""The result cache with the other spec types (issue 9): game controllers (memory, automaton, masks,
tube masks, the stay region) are stored and loaded exactly, their content key is checked on load
without solving again, and a corrupted game entry is discarded and recomputed."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from designer.spec import Ellipsoid, Reach, Safety
from tests.abstraction.test_spec_pipeline import _mixed
from tests.models import SMALL_TUNING, small_pair


def _reach_net():
    """a: ◇R with B (then X' only), b: □B — the two kinds the mixed networks lack."""
    net = small_pair()
    specs = {"a": Reach(target=Ellipsoid.ball([1.1, 0.0], 0.6), safe=net.specs["a"].safe),
             "b": Safety(safe=net.specs["b"].safe)}
    return type(net)(net.systems, net.couplings, specs)


def _design(net):
    from abstraction.pipeline import RunOptions, run
    from designer.tuning import TuningOptions

    return run(net, options=RunOptions(tuning=TuningOptions(**SMALL_TUNING)), stop_after="tune").design


@pytest.fixture(scope="module", params=["reach", "ltl"])
def solved(request, tmp_path_factory):
    from abstraction.closedloop import synthesize_network

    net = _reach_net() if request.param == "reach" else _mixed("ltl")
    design = _design(net)
    root = tmp_path_factory.mktemp(f"cache-{request.param}")
    with warnings.catch_warnings():
        warnings.simplefilter("error")   # no "not cached" warning: game entries must be storable
        first = synthesize_network(net, design, cache=root)
    return net, design, root, first


def _same(a, b):
    """Every array of two controllers and of two abstract problems equal (same class, same memory table)."""
    assert type(a.controller) is type(b.controller)
    for k, v in a.controller.arrays().items():
        np.testing.assert_array_equal(v, b.controller.arrays()[k], err_msg=k)
    assert a.controller.key == b.controller.key
    pa, pb = getattr(a.abstract_spec, "problem", None), getattr(b.abstract_spec, "problem", None)
    assert (pa is None) == (pb is None)
    if pa is not None:
        assert pa.kind == pb.kind and pa.masks.keys() == pb.masks.keys()
        for k in pa.masks:
            np.testing.assert_array_equal(pa.masks[k], pb.masks[k], err_msg=k)
        np.testing.assert_array_equal(pa.allowed, pb.allowed)
        assert (pa.phase_allowed is None) == (pb.phase_allowed is None)
        if pa.phase_allowed is not None:
            np.testing.assert_array_equal(pa.phase_allowed, pb.phase_allowed)
        if pa.phase_region is not None:    # the stored set decides membership as the original does
            pts = np.random.default_rng(0).uniform(-2, 2, (2000, 2))
            np.testing.assert_array_equal(pa.phase_region.contains(pts), pb.phase_region.contains(pts))
        if pa.automaton is not None:
            np.testing.assert_array_equal(pa.automaton.table, pb.automaton.table)
            np.testing.assert_array_equal(pa.labels.must, pb.labels.must)


def test_game_controllers_round_trip_through_the_cache(solved):
    from abstraction.closedloop import synthesize_network
    from abstraction.games import GameController

    net, design, root, first = solved
    assert first.stats["cache"]["misses"] == len(first.distinct) and first.stats["cache"]["hits"] == 0
    assert any(isinstance(loc.controller, GameController) for loc in first.distinct)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        second = synthesize_network(net, design, cache=root)
    assert second.stats["cache"]["hits"] == len(first.distinct) and second.stats["cache"]["misses"] == 0
    for a, b in zip(first.distinct, second.distinct):
        assert b.stats["cache"] == "hit"
        _same(a, b)


def test_problem_key_is_the_solved_key(solved):
    """problem_key (no solving) equals the key each solver gives, for every kind in the network."""
    from abstraction.specs import problem_key, solve_problem

    for loc in solved[3].distinct:
        prob = getattr(loc.abstract_spec, "problem", None)
        if prob is not None:
            assert problem_key(loc.abstraction, prob) == loc.controller.key == solve_problem(loc.abstraction, prob).key


def test_corrupt_game_entry_is_discarded_and_recomputed(solved, tmp_path):
    """Mutation: a stored mask of a game problem edited on disk must fail its digest — warned, discarded,
    recomputed to the same controller."""
    import shutil

    from abstraction.cache import CacheWarning, ResultCache
    from abstraction.closedloop import synthesize_network

    net, design, root, first = solved
    copy = tmp_path / "c"
    shutil.copytree(root, copy)
    store = ResultCache(copy)
    game_rows = [i for i in design.distinct_rows()
                 if getattr(first.locals[i].abstract_spec, "problem", None) is not None]
    i = game_rows[0]
    d = store.path(store.key(net, design, i))
    import json

    files = {k: d / r[0] for k, r in json.loads((d / "entry.json").read_text())["arrays"].items()}
    name = next(k for k in files if ".problem." in k and "masks" in k)
    np.save(files[name], ~np.load(files[name]))
    with pytest.warns(CacheWarning, match="corrupt"):
        again = synthesize_network(net, design, cache=store)
    assert again.stats["cache"]["misses"] == 1
    _same(first.locals[i], again.locals[i])
