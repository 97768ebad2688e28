"""hybridcont: numerical continuation and bifurcation analysis of hybrid dynamical systems.

Public API (see README.md):

- hybrid system definition: :class:`SystemBuilder`, :class:`Parameter`, :class:`State`, :class:`HybridSystem`
- problems with a physical reading: :class:`Problem`, :class:`Coordinate`, :func:`load_problem`
- simulation: :func:`simulate`, :class:`SimulationOptions`, :class:`SimulationResult`
- errors: :class:`HybridContError` and subclasses
"""
__version__ = "0.1.0"

from .errors import ConvergenceError, HybridContError, InputError, ProblemDefinitionError, ZenoError
from .system import HybridSystem, ModeLevels, Parameter, State, SystemBuilder
from .problem import Coordinate, Problem, load_problem
from .simulate import SimulationOptions, SimulationResult, SteadyState, detect_period, simulate

__all__ = [
    "__version__",
    "HybridContError", "InputError", "ProblemDefinitionError", "ConvergenceError", "ZenoError",
    "SystemBuilder", "Parameter", "State", "HybridSystem", "ModeLevels",
    "Problem", "Coordinate", "load_problem",
    "simulate", "SimulationOptions", "SimulationResult", "SteadyState", "detect_period",
]
