"""dbsynth.abstraction — grid abstractions, explicit synthesis, abstract specs, closed loop, CLI.

Consumes plain parameters (τ, η, ω, coupling boxes) and the designer's model types; never calls cvxpy.

The public names are loaded lazily: each comes from its submodule on first access.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from designer._lazy import lazy_attributes

if TYPE_CHECKING:  # static analysers see the eager imports
    from designer.linear import flow_operators, robust_input_gain

    from .automata import Automaton, HOAError, Labelling, dfa_from_formula, parse_hoa, read_hoa
    from .games import (
        GameController,
        load_game_controller,
        solve_buchi,
        solve_ltl,
        solve_reach_stay,
        solve_recurrence,
    )
    from .grid import FiniteInputs, Grid, SizeError
    from .intersample import intersample_allowed
    from .spec import AbstractSpec, EmptySpecError, abstract_spec, cell_mask
    from .synthesis import Controller, HashMismatch, load_controller, solve_reach, solve_reach_avoid, solve_safety
    from .transitions import Abstraction, AbstractionOptions, abstract, predict_size

_WHERE = {
    'flow_operators': 'designer.linear',
    'robust_input_gain': 'designer.linear',
    'Grid': '.grid',
    'FiniteInputs': '.grid',
    'SizeError': '.grid',
    'intersample_allowed': '.intersample',
    'AbstractSpec': '.spec',
    'EmptySpecError': '.spec',
    'abstract_spec': '.spec',
    'cell_mask': '.spec',
    'Controller': '.synthesis',
    'HashMismatch': '.synthesis',
    'load_controller': '.synthesis',
    'solve_reach': '.synthesis',
    'solve_reach_avoid': '.synthesis',
    'solve_safety': '.synthesis',
    'Automaton': '.automata',
    'Labelling': '.automata',
    'HOAError': '.automata',
    'dfa_from_formula': '.automata',
    'read_hoa': '.automata',
    'parse_hoa': '.automata',
    'GameController': '.games',
    'load_game_controller': '.games',
    'solve_reach_stay': '.games',
    'solve_recurrence': '.games',
    'solve_buchi': '.games',
    'solve_ltl': '.games',
    'Abstraction': '.transitions',
    'AbstractionOptions': '.transitions',
    'abstract': '.transitions',
    'predict_size': '.transitions',
}

__all__ = [
    "Grid", "FiniteInputs", "SizeError", "intersample_allowed", "AbstractSpec", "EmptySpecError", "abstract_spec",
    "cell_mask",
    "Controller",
    "HashMismatch", "load_controller", "solve_reach", "solve_reach_avoid", "solve_safety", "Abstraction",
    "AbstractionOptions", "abstract", "flow_operators", "robust_input_gain", "predict_size",
    "Automaton", "Labelling", "HOAError", "dfa_from_formula", "read_hoa", "parse_hoa", "GameController",
    "load_game_controller", "solve_reach_stay", "solve_recurrence", "solve_buchi", "solve_ltl",
]


__getattr__, __dir__ = lazy_attributes(__name__, _WHERE, __all__)
