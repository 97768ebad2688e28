"""Error types.

Every error a user can cause (bad problem file, bad data, parameter out of
range, a Newton solve that diverges) is raised as a subclass of
:class:`HybridContError`.  Its message is one line that names the cause and
the fix; the CLI prints it and exits with status 2 instead of a traceback.
"""
from __future__ import annotations


class HybridContError(Exception):
    """Base class of all user-facing errors (one-line message: cause and fix)."""


class ProblemDefinitionError(HybridContError):
    """A hybrid system or problem file is malformed (unknown mode, wrong dimension, ...)."""


class InputError(HybridContError, ValueError):
    """A value given by the user is invalid (unit, range, unknown name, malformed file)."""


class ConvergenceError(HybridContError):
    """A numerical solve failed (Newton diverged, step size underflow, ...)."""


class ZenoError(HybridContError):
    """Infinitely many events in finite time (Zeno behaviour, chattering).

    ``t_accumulation`` is the estimated accumulation time (model units) or None."""

    def __init__(self, message, t_accumulation=None):
        super().__init__(message)
        self.t_accumulation = t_accumulation


class SimulationLimitError(HybridContError):
    """A simulation needs more work than its bounds allow: more integration steps or events
    within one forcing period than ``SimulationOptions.max_steps_per_period`` /
    ``max_events_per_period`` (e.g. a forcing period far longer than the model's time scales)."""
