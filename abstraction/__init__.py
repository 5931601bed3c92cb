"""dbsynth.abstraction — grid abstractions, explicit synthesis, abstract specs, closed loop, CLI.

Consumes plain parameters (τ, η, ω, coupling boxes) and the designer's model types; never calls cvxpy.
"""

from designer.linear import flow_operators, robust_input_gain

from .grid import Grid, SizeError
from .intersample import intersample_allowed
from .spec import AbstractSpec, EmptySpecError, abstract_spec, cell_mask
from .synthesis import Controller, HashMismatch, load_controller, solve_reach, solve_reach_avoid, solve_safety
from .transitions import Abstraction, AbstractionOptions, abstract, predict_size

__all__ = [
    "Grid", "SizeError", "intersample_allowed", "AbstractSpec", "EmptySpecError", "abstract_spec", "cell_mask",
    "Controller",
    "HashMismatch", "load_controller", "solve_reach", "solve_reach_avoid", "solve_safety", "Abstraction",
    "AbstractionOptions", "abstract", "flow_operators", "robust_input_gain", "predict_size",
]
