"""One status enumeration for every layer that traces branches.

The generic continuation core (:mod:`hybridcont.core.continuation`) ends a run with one of the
first codes; the periodic-orbit driver (:mod:`hybridcont.orbits.driver`) adds the ways a branch of
hybrid orbits can end (merging with a lower-period orbit, no valid continuation after a
mode-sequence change, ...).  The values are stored in HDF5 files (``status`` attribute of a
branch), so a code never changes its meaning.

:attr:`Status.reached_end` tells whether a branch ended where it should (a range end, a terminal
event, a merge, a closed loop, a singular point); :attr:`Status.failed` whether it failed (a
numerical failure, no valid continuation after a mode-sequence change).  The others are limits
the user set (``max_steps``, ``max_restarts``) or a stop requested by a hook or the user.
"""
from __future__ import annotations

import enum

__all__ = ["Status"]


class Status(enum.IntEnum):
    RUNNING = -1
    MAX_STEPS = 0
    BOUNDS = 1
    STEP_TOO_SMALL = 2
    STOPPED = 3
    RESTART = 4
    TERMINAL_EVENT = 5
    # ---- periodic-orbit branches (driver) ----
    MERGED = 6
    NO_CONTINUATION = 7
    MAX_RESTARTS = 8
    PIECE_START_FAILED = 9
    CLOSED = 10
    INTERRUPTED = 11
    FAILED = 12
    DEGENERATE = 13
    DISCONTINUITY = 14

    @property
    def message(self) -> str:
        return _MESSAGES[self]

    @property
    def reached_end(self) -> bool:
        """True if a branch ending with this status reached an end (not a failure)."""
        return self in _ENDS

    @property
    def failed(self) -> bool:
        """True for a numerical failure (as opposed to an end, or a limit the user set:
        max_steps, max_restarts)."""
        return self in _FAILURES

    @property
    def reason(self) -> str:
        """Short word for coverage reports: how an end of a branch was reached."""
        return _REASONS[self]

    @classmethod
    def of(cls, value) -> "Status":
        """The member for a stored code (unknown codes read as FAILED)."""
        try:
            return cls(int(value))
        except (ValueError, TypeError):
            return cls.FAILED


_MESSAGES = {
    Status.RUNNING: "continuation has not finished",
    Status.MAX_STEPS: "reached the maximum number of steps",
    Status.BOUNDS: "a monitor left its bounds (EP)",
    Status.STEP_TOO_SMALL: "step size fell below ds_min",
    Status.STOPPED: "stopped by a point hook",
    Status.RESTART: "restart requested by a point hook",
    Status.TERMINAL_EVENT: "a terminal event was reached",
    Status.MERGED: "the branch merged with the lower-period orbit",
    Status.NO_CONTINUATION: "no valid continuation after a mode-sequence change",
    Status.MAX_RESTARTS: "stopped after the maximum number of mode-sequence changes",
    Status.PIECE_START_FAILED: "the branch cannot be continued past a mode-sequence change",
    Status.CLOSED: "the branch returned to its start (a closed branch)",
    Status.INTERRUPTED: "interrupted by the user",
    Status.FAILED: "the run failed with an error",
    Status.DEGENERATE: "the held conditions of a curve stop depending on the free parameters: the curve ends",
    Status.DISCONTINUITY: ("the orbit family ends at a discontinuity of the flow (a zero-duration visit starts "
                           "to last a finite time at once: the orbit jumps to another family)"),
}

_REASONS = {
    Status.RUNNING: "running",
    Status.MAX_STEPS: "max_steps",
    Status.BOUNDS: "range",
    Status.STEP_TOO_SMALL: "failure",
    Status.STOPPED: "stopped",
    Status.RESTART: "restart",
    Status.TERMINAL_EVENT: "terminal event",
    Status.MERGED: "merge",
    Status.NO_CONTINUATION: "failure",
    Status.MAX_RESTARTS: "max_restarts",
    Status.PIECE_START_FAILED: "singular",
    Status.CLOSED: "closed",
    Status.INTERRUPTED: "interrupted",
    Status.FAILED: "failure",
    Status.DEGENERATE: "degenerate condition",
    Status.DISCONTINUITY: "discontinuity",
}

_FAILURES = frozenset({Status.STEP_TOO_SMALL, Status.NO_CONTINUATION, Status.FAILED, Status.RUNNING})
_ENDS = frozenset({Status.BOUNDS, Status.TERMINAL_EVENT, Status.MERGED, Status.CLOSED, Status.PIECE_START_FAILED,
                   Status.DEGENERATE, Status.DISCONTINUITY})
