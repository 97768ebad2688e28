"""hybridcont: numerical continuation and bifurcation analysis of hybrid dynamical systems.

Public API (see README.md):

- hybrid system definition: :class:`SystemBuilder`, :class:`Parameter`, :class:`State`, :class:`HybridSystem`
- problems with a physical reading: :class:`Problem`, :class:`Coordinate`, :func:`load_problem`
- simulation: :func:`simulate`, :class:`SimulationOptions`, :class:`SimulationResult`
- errors: :class:`HybridContError` and subclasses
"""
__version__ = "0.1.0"

import os as _os

# hybridcont's dense linear algebra is on tiny matrices (state dimension ~5); a
# multi-threaded BLAS makes each call up to 100x slower on a busy machine.  Use
# one BLAS thread unless the user chose otherwise (effective when hybridcont is
# imported before numpy, as in the CLI; parallel work uses processes instead).
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")

from .errors import ConvergenceError, HybridContError, InputError, ProblemDefinitionError, ZenoError
from .model.problem import Coordinate, Problem, load_problem
from .model.system import HybridSystem, ModeLevels, Parameter, State, SystemBuilder
from .simulation.simulator import SimulationOptions, SimulationResult, SteadyState, detect_period, simulate

__all__ = [
    "__version__",
    "HybridContError", "InputError", "ProblemDefinitionError", "ConvergenceError", "ZenoError",
    "SystemBuilder", "Parameter", "State", "HybridSystem", "ModeLevels",
    "Problem", "Coordinate", "load_problem",
    "simulate", "SimulationOptions", "SimulationResult", "SteadyState", "detect_period",
]
