"""hybridcont: numerical continuation and bifurcation analysis of hybrid dynamical systems.

Public API (see README.md, "Python API"):

- hybrid system definition: :class:`SystemBuilder`, :class:`Parameter`, :class:`State`, :class:`HybridSystem`
- problems with a physical reading: :class:`Problem`, :class:`Coordinate`, :func:`load_problem`
- simulation: :func:`simulate_problem`, :func:`summarize`, :func:`simulate` (system level),
  :class:`SimulationOptions`, :class:`SimulationResult`
- continuation of hybrid periodic orbits: :func:`continue_run` (a run file),
  :func:`continue_branch` (from arguments), :func:`continue_orbits` (the driver),
  :class:`OrbitSettings`
- the generic continuation core: :func:`continuation`, :class:`ContinuationProblem`,
  :class:`ContinuationSettings`, :class:`PseudoArclength`, :class:`Monitor`, :class:`Event`
- results: :func:`load_branch`, :func:`load_branches`, :class:`StoredBranch` (arrays, special
  points, profiles, pandas DataFrames), :func:`plot_branch`
- errors: :class:`HybridContError` and subclasses
"""
from .version import __version__

import os as _os

# hybridcont's dense linear algebra is on tiny matrices (state dimension ~5); a
# multi-threaded BLAS makes each call up to 100x slower on a busy machine.  Use
# one BLAS thread unless the user chose otherwise (effective when hybridcont is
# imported before numpy, as in the CLI; parallel work uses processes instead).
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")

from . import jit as _jit

_jit.install()  # compiled kernels cached per user and by content (survive a fresh install)

from .errors import ConvergenceError, HybridContError, InputError, ProblemDefinitionError, ZenoError
from .model.problem import Coordinate, Problem, load_problem
from .model.system import HybridSystem, ModeLevels, Parameter, State, SystemBuilder
from .simulation.simulator import SimulationOptions, SimulationResult, SteadyState, detect_period, simulate
from .core.continuation import (ContinuationProblem, ContinuationSettings, Event, Monitor, PseudoArclength,
                                continuation)
from .orbits.driver import OrbitSettings, continue_orbits
from .api import continue_branch, continue_run, plot_branch, simulate_problem, summarize
from .api import _lazy as _lazy_attribute

__all__ = [
    "__version__",
    "HybridContError", "InputError", "ProblemDefinitionError", "ConvergenceError", "ZenoError",
    "SystemBuilder", "Parameter", "State", "HybridSystem", "ModeLevels",
    "Problem", "Coordinate", "load_problem",
    "simulate", "SimulationOptions", "SimulationResult", "SteadyState", "detect_period",
    "simulate_problem", "summarize",
    "continuation", "ContinuationProblem", "ContinuationSettings", "PseudoArclength", "Monitor", "Event",
    "continue_orbits", "OrbitSettings", "continue_run", "continue_branch",
    "load_branch", "load_branches", "StoredBranch", "SpecialPoint", "plot_branch",
]

#: imported on first use (the results API brings h5py, which a run that writes no file does not need)
_LAZY = {"SpecialPoint": "io.branches", "StoredBranch": "io.branches", "load_branch": "io.branches",
         "load_branches": "io.branches"}


def __getattr__(name):
    return _lazy_attribute(globals(), _LAZY, name)


def __dir__():
    return sorted(set(globals()) | set(_LAZY))
