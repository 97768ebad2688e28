"""Continuation of hybrid periodic orbits through mode-sequence changes.

This module joins the pieces: the continuation problem of one signature
(:mod:`hybridcont.orbits.signature`), the restart strategy at mode-sequence changes
(:mod:`hybridcont.orbits.restarts`) and the generic continuation core
(:mod:`hybridcont.core.continuation`), which sees only a residual, a Jacobian, monitors and
test functions.

**Unknowns.**  ``u = [w U, q]``: the BVP unknowns ``U`` scaled by ``w =
1/sqrt(len(U))`` (so that a step of the pseudo-arclength moves the parameter
and the profile alike) and the free parameter ``q`` in its display unit (ms,
mN, ...).

**Validity of a signature.**  A solution of the BVP of a signature is a
trajectory of the hybrid system only while

* every segment has a positive duration (test ``MS:T@i``);
* no exit guard of a segment's mode reaches its firing side inside the segment
  (test ``GR:<exit>@i``: the maximum over the segment of the signed guard, with
  the known zeros at the segment's ends divided out, so that a crossing that
  turns tangential at an end is caught too);
* every zero-duration visit still fires at once (test ``MS:via@i``).

These are test functions of the core, labelled by :class:`~hybridcont.orbits.labels.Change`;
when one changes sign the point is located (GR = grazing of a guard, MS = another mode-sequence
change) and :func:`~hybridcont.orbits.restarts.restart` finds the new signature, its first
point and the orientation that goes on in the direction of travel.  Folds (FP, reported as SN),
period doublings (PD) and Neimark-Sacker points (NS) are detected on every piece.

**Both directions.**  :func:`continue_orbits` with ``directions="both"`` traces the branch
through its start both ways; the points are then ordered along the arclength (the second half
reversed, then the first) and renumbered.  Every end of the branch is reported in
``branch.ends`` (how it was reached: a range end, a merge, a closed branch, or a failure with its
reason) and ``branch.coverage`` says which part of the parameter range was covered.
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field, replace

import numpy as np

from ..core.bifurcation import is_stable
from ..core.continuation import ContinuationPoint, ContinuationSettings, HookAction, PseudoArclength, iterate
from ..errors import ConvergenceError, InputError
from ..simulation.simulator import SimulationOptions, simulate
from ..status import Status
from .bvp import HybridOrbitBVP
from .labels import Change, Kind
from .restarts import (BranchMemory, FalseAlarm, Joins, LocatedChange, Refusal, Restart, forcing_periods,
                       held_sensitivity, orbit_coordinates, restart, step_beyond)
from .signature import OrbitSettings, SignatureProblem
from .switching import MergeTest, fold_sides, merge_point, pd_emanation, period_doubling_start

__all__ = ["OrbitSettings", "OrbitPoint", "OrbitBranch", "BranchEnd", "continue_orbits", "orbit_from_simulation",
           "period_doubling_start"]


@dataclass
class OrbitPoint:
    """A point of a traced orbit branch (all quantities in display units).  ``label`` is a
    :class:`~hybridcont.orbits.labels.Kind` (or a user event's name), ``change`` the
    :class:`~hybridcont.orbits.labels.Change` at GR/MS points."""

    index: int
    param: float
    monitors: dict
    multipliers: np.ndarray
    stable: bool
    signature_id: int
    label: str | None
    kind: str | None
    info: str = ""
    U: np.ndarray | None = None
    pvec: np.ndarray | None = None
    change: Change | None = None
    half: int = 0  # 0: traced in the first direction, 1: in the second


@dataclass
class BranchEnd:
    """How one end of a branch was reached: ``direction`` (+1 up, -1 down in the main
    parameter at the start), the :class:`~hybridcont.status.Status`, the parameter value there
    and the message."""

    direction: int
    status: Status
    param: float
    message: str

    @property
    def reached(self) -> bool:
        return Status.of(self.status).reached_end

    @property
    def failed(self) -> bool:
        return Status.of(self.status).failed

    def as_dict(self):
        st = Status.of(self.status)
        return {"direction": "up" if self.direction > 0 else "down", "status": int(st), "reason": st.reason,
                "reached_end": st.reached_end, "failed": st.failed, "param": self.param, "message": self.message}


@dataclass
class OrbitBranch:
    parameter: str
    unit: str
    points: list = field(default_factory=list)
    special: list = field(default_factory=list)  # OrbitPoint with label
    signatures: list = field(default_factory=list)  # Signature per id
    bvps: list = field(default_factory=list)  # HybridOrbitBVP per signature id
    status: int = Status.RUNNING
    message: str = ""
    ends: list = field(default_factory=list)  # BranchEnd per direction traced
    bounds: tuple = (-math.inf, math.inf)
    notes: list = field(default_factory=list)  # what the run adds (e.g. a switch skipped for want of a PD)

    def monitor(self, name):
        return np.array([p.monitors[name] for p in self.points])

    @property
    def params(self):
        return np.array([p.param for p in self.points])

    @property
    def stable(self):
        return np.array([p.stable for p in self.points])

    @property
    def complete(self) -> bool:
        """True if every traced end of the branch reached an end (no failure)."""
        return bool(self.ends) and all(e.reached for e in self.ends)

    @property
    def failed(self) -> bool:
        """True if an end of the branch is a failure (not an end, nor a limit the user set)."""
        return any(e.failed for e in self.ends) or not self.ends

    @property
    def coverage(self) -> dict:
        """Which part of the parameter range the branch covers and how each end was reached."""
        q = self.params
        lo, hi = self.bounds
        cov = [float(np.min(q)), float(np.max(q))] if len(q) else None
        frac = None
        if cov is not None and math.isfinite(lo) and math.isfinite(hi) and hi > lo:
            frac = (min(cov[1], hi) - max(cov[0], lo)) / (hi - lo)
        rng = [lo, hi] if math.isfinite(lo) and math.isfinite(hi) else None
        return {"range": rng, "covered": cov, "fraction": frac, "complete": self.complete, "failed": self.failed,
                "ends": [e.as_dict() for e in self.ends]}


# --------------------------------------------------------------------------
# starts
# --------------------------------------------------------------------------
def orbit_from_simulation(problem, pvec, z0, *, periods=300, options=None):
    """Simulate to a periodic steady state; returns the SimulationResult (raises if none)."""
    res = simulate(problem.system, pvec, z0, periods=periods, options=options or SimulationOptions())
    if res.steady is None:
        raise InputError(f"the simulation from the given start reached no periodic steady state in {periods} periods "
                         f"({res.message}); choose another start or more periods")
    return res


def _start_orbit(problem, pvec, start, orbit_settings, active, period_k):
    """The BVP and converged profile of the start: ``(bvp, U, k)``."""
    monitors_fn = getattr(problem, "orbit_monitors", None)
    if isinstance(start, tuple):
        bvp, U = start
        k = forcing_periods(problem.system, bvp.signature) or int(period_k)
        if not active:
            U = bvp.solve(U, pvec)
    else:
        if start.steady is None:
            raise InputError("the start simulation has no periodic steady state")
        k = start.steady.k
        bvp, U0 = HybridOrbitBVP.from_simulation(start, ntst=orbit_settings.ntst, ncol=orbit_settings.ncol,
                                                 monitors=monitors_fn)
        U = bvp.solve(U0, pvec)
    if orbit_settings.adapt_mesh:
        bvp, U = bvp.remesh(U)
        U = bvp.solve(U, pvec)
    return bvp, U, k


# --------------------------------------------------------------------------
# the public entry point
# --------------------------------------------------------------------------
def continue_orbits(problem, pvec, start, *, parameter: str, settings: ContinuationSettings,
                    orbit_settings: OrbitSettings = OrbitSettings(), bounds=None, callback=None, log=None,
                    extra_parameters=(), active=None, events=(), period_k: int = 1, tangent0=None,
                    directions="one", switched_from=None):
    """Trace periodic orbits of ``problem`` in ``parameter`` from ``start``.

    ``start``: a SimulationResult with a steady state, or a tuple ``(bvp, U)``.
    ``bounds``: (lo, hi) of the parameter in its display unit.  ``callback(point,
    branch)`` is called with every :class:`OrbitPoint` (e.g. to write HDF5).
    ``extra_parameters`` are freed too, and as many monitors must then be held
    fixed with ``active={monitor: value}`` (e.g. a grazing condition, or Vavg = 0):
    this is multi-parameter continuation of a condition.  ``events``: user
    :class:`~hybridcont.core.continuation.Event` s on monitors.  ``directions``:
    ``"one"`` (``settings.direction``) or ``"both"`` (through the start both ways; the points
    are then ordered along the arclength).  ``switched_from``: a description of the branch
    point a switched branch starts at (its first point is labelled BP).  Returns an
    :class:`OrbitBranch`.
    """
    from ..model.units import si_factor

    sys_ = problem.system
    params = [parameter] + [q for q in extra_parameters if q != parameter]
    active = dict(active or {})
    if len(active) != len(params) - 1:
        raise InputError(f"{len(params)} free parameters ({', '.join(params)}) need {len(params) - 1} fixed "
                         f"monitor(s), got {len(active)}; add active monitors or free fewer parameters")
    if directions not in ("one", "both"):
        raise InputError(f"directions={directions!r}: use \"one\" or \"both\"")
    bvp, U, k = _start_orbit(problem, pvec, start, orbit_settings, active, period_k)
    tracer = _Tracer(problem, params, [si_factor(sys_.parameter(q).shown_unit) for q in params], settings,
                     orbit_settings, bounds, callback, log, active, events, k, switched_from)
    signs = (settings.direction,) if directions == "one" else (settings.direction, -settings.direction)
    return tracer.trace(bvp, U, np.array(pvec, float), tangent0, signs)


# --------------------------------------------------------------------------
# the tracer
# --------------------------------------------------------------------------
@dataclass
class _HalfEnd:
    status: Status
    message: str


@dataclass
class _HalfState:
    """What one direction of a branch carries from point to point."""

    h: int
    first_piece: bool = True
    travel: np.ndarray | None = None  # motion in orbit coordinates over the last step
    prev_e: np.ndarray | None = None
    plain_e: np.ndarray | None = None  # orbit coordinates of the last regular point
    located: object = None  # the core point of the located change
    before: object = None  # the last regular core point before it
    op_before: object = None  # the last regular OrbitPoint recorded
    pending: tuple | None = None  # (fold OrbitPoint, the regular point before it) held back
    heading: float = 0.0  # sign of the main parameter's last resolved motion (apart by more than rounding)
    queue: list = field(default_factory=list)
    last_core: object = None  # the previous core point of the piece being traced
    mismatch: float = math.inf  # how far the last point's period-k orbit is from repeating itself
    mismatch_before: float = math.inf  # the same at the point before it
    mismatch_plain: float = math.inf  # on a branch of period-k orbits: the mismatch at the last regular point
    mismatch_max: float = 0.0  # ... and the largest at its regular points so far
    merge: object = None  # the MergeTest of a period-2m branch (one free parameter), else None


def _travel_sign(point, sp, sign):
    """The sign of the main parameter's motion along ``point``'s tangent (the direction of
    travel, which is the half's direction only until the branch first folds); ``sign`` where
    the tangent is (nearly) orthogonal to the main parameter."""
    t = np.asarray(point.tangent, float)
    return float(np.sign(t[-sp.nf])) if abs(t[-sp.nf]) > 1e-8 * np.linalg.norm(t) else sign


def _same_param(a, b):
    return abs(a - b) <= 1e-9 * (1.0 + abs(a))


class _Tracer:
    """Traces one branch: pieces of one signature joined by restarts, in one or two directions."""

    def __init__(self, problem, params, factors, settings, orbit_settings, bounds, callback, log, active, events,
                 period_k, switched_from):
        sys_ = problem.system
        self.problem = problem
        self.params = params
        self.factors = factors
        self.parameter = params[0]
        self.unit = sys_.parameter(self.parameter).shown_unit
        self.settings = settings
        self.os = orbit_settings
        self.lo, self.hi = bounds if bounds is not None else (-math.inf, math.inf)
        self.core_bounds = dict(settings.bounds)
        self.core_bounds[self.parameter] = (self.lo, self.hi)
        self.callback = callback
        self.log = log
        self.active = active
        self.events = events
        self.k_per = int(period_k)
        self.switched_from = switched_from
        self.monitors_fn = getattr(problem, "orbit_monitors", None)
        self.branch = OrbitBranch(self.parameter, self.unit, bounds=(self.lo, self.hi))
        self.memory = BranchMemory()
        self.halves = [[], []]  # computation-order indices of the points of each half
        self._closed = False
        self._first_tangent = None
        self._plain_before = None  # the last unlabelled point of the piece being traced (its test values)
        self._sensitivity_ref = None  # sensitivity of the held conditions at the start of a curve

    # ---- the branch ---------------------------------------------------------------
    def trace(self, bvp, U, p, tangent0, signs):
        start = (bvp, U, p)
        t_start = None if tangent0 is None else np.asarray(tangent0, float)
        for h, sign in enumerate(signs):
            if h == 1:
                if self._closed:
                    break
                if t_start is None:
                    break  # the first half never started
                if self.log:
                    self.log(f"tracing the other direction from the start ({self.parameter} "
                             f"{'up' if sign > 0 else 'down'})")
            end = self._half(h, sign, *start, None if t_start is None else (t_start if h == 0 else -t_start))
            if h == 0:
                t_start = self._first_tangent
            q_end = self.branch.points[self.halves[h][-1]].param if self.halves[h] else float("nan")
            self.branch.ends.append(BranchEnd(int(sign), end.status, q_end, end.message))
        self._finish()
        return self.branch

    def _finish(self):
        br = self.branch
        failed = [e for e in br.ends if not e.reached]
        worst = failed[0] if failed else (br.ends[0] if br.ends else None)
        br.status = worst.status if worst is not None else Status.FAILED
        if len(br.ends) == 1:
            br.message = br.ends[0].message
        else:
            br.message = "; ".join(f"{'up' if e.direction > 0 else 'down'}: {e.message}" for e in br.ends)
        if len(self.halves[1]):
            order = list(reversed(self.halves[1])) + self.halves[0]
            br.points = [br.points[i] for i in order]
            for j, op in enumerate(br.points):
                op.index = j
            br.special = [op for op in br.points if op.label is not None]

    # ---- one direction ----------------------------------------------------------------
    def _half(self, h, sign, bvp, U, p, tangent_hint):
        hs = _HalfState(h)
        if h:
            self.memory.new_piece(half=h)
        steps_left = self.settings.max_steps
        restarts = 0
        muted = None  # (change, orbit coordinates, parameter) of a false alarm: not reported again there
        while True:
            sp = self._signature_problem(bvp, U, p)
            sid = self._signature_id(bvp)
            self.memory.set_signature(bvp.signature)
            if self.log:
                self.log(f"signature {sid}: {len(bvp.signature)} segments: {bvp.signature.describe()}")
            try:
                run, first = self._first_steps(hs, sp, U, p, sign, tangent_hint, steps_left, muted)
            except StopIteration:
                first, run = [], None
            except ConvergenceError as exc:
                if hs.first_piece:
                    raise
                # the new piece cannot start (a singular point of the extended system right at the
                # change): the branch ends there, everything computed so far is kept
                self._flush(hs)
                return _HalfEnd(Status.PIECE_START_FAILED,
                                f"the branch ends at the mode-sequence change at {self.parameter} = "
                                f"{float(p[sp.ip] / sp.factors[0]):.9g}: {exc}")
            hs.located = hs.before = self._plain_before = None
            last = None
            for pt in itertools.chain(first, run if run is not None else ()):
                last = pt
                end = self._take(hs, sp, sid, pt, muted)
                if end is not None:
                    self._flush(hs)
                    return end
            if run is None:
                return _HalfEnd(Status.FAILED, "the continuation produced no point")
            hs.first_piece = False
            steps_left -= max(0, last.step if last is not None else 0)
            status = Status.of(run.status)
            if status != Status.RESTART or hs.located is None:
                self._flush(hs)
                return _HalfEnd(status, run.message)
            if restarts >= self.os.max_restarts:
                self._flush(hs)
                return _HalfEnd(Status.MAX_RESTARTS, f"stopped after {restarts} mode-sequence changes (max_restarts)")
            restarts += 1
            located = hs.located
            end = self._degenerate(sp, located, "there")
            if end is not None:
                self._flush(hs)
                return end
            res = restart(LocatedChange(self.problem, sp, located, located.label, self.os, self.k_per,
                                        self.monitors_fn, hs.travel, hs.before,
                                        held=dict(self.active) if len(self.params) > 1 else None),
                          self.memory, log=self.log)
            if isinstance(res, Restart):
                sp_new = self._signature_problem(res.bvp, res.U, res.p)
                end = self._degenerate(sp_new, located, f"on the sequence beyond ({res.how})",
                                       sp_new.join(res.U, res.p))
                if end is not None:
                    self._flush(hs)
                    return end
            if isinstance(res, Refusal):
                self._flush(hs)
                return _HalfEnd(res.status, res.message)
            if isinstance(res, Joins):
                self._flush(hs)
                self._closed = self._closed or hs.h == 0 and res.piece == 0
                return _HalfEnd(Status.CLOSED, f"the branch is closed: beyond {located.label.special} at "
                                               f"{self.parameter} = {float(located.u[-sp.nf]):.9g} it runs along "
                                               f"points computed before ({res.how})")
            if isinstance(res, FalseAlarm):
                if self.log:
                    self.log(f"no mode-sequence change beyond {located.label}; going on")
                U, p = res.U, res.p
                tangent_hint = np.asarray(located.tangent, float)  # same unknowns: keep the orientation
                muted = (located.label, self._coordinates(sp, located), float(located.u[-sp.nf]))
                self._flush(hs)
                continue
            muted = None
            self.memory.new_piece()
            self._flush(hs, turns=None if res.tangent is None else float(np.sign(res.tangent[-sp.nf])))
            bvp, U, p = res.bvp, res.U, res.p
            tangent_hint = res.tangent
            if tangent_hint is None:  # the core orients the new piece: the way the branch went, not the half's
                sign = _travel_sign(located, sp, sign)
            if steps_left <= 0:
                return _HalfEnd(Status.MAX_STEPS, "reached the maximum number of steps")

    def _take(self, hs, sp, sid, pt, muted):
        """Record one point of the core; returns a _HalfEnd if the half ends there."""
        if pt.index == 0 and hs.first_piece:
            if hs.h == 1:  # the start point is recorded once, by the first half
                hs.prev_e = self.memory.points[0]
                self.memory.add(hs.prev_e, new_stretch=True)
                return None
            self._first_tangent = np.asarray(pt.tangent, float)
            if self.active and len(self.params) > 1:
                self._sensitivity_ref = held_sensitivity(sp, pt.u, list(self.active))
        negative = _negative_duration(sp, pt)
        if negative is not None:
            # no orbit of the system (a segment run backwards): never recorded, the half ends here
            return _HalfEnd(Status.FAILED, f"the branch stops at {self.parameter} = {float(pt.u[-sp.nf]):.9g}: "
                                           f"{negative} - no valid orbit of this sequence there")
        is_change = isinstance(pt.label, Change) and not self._is_muted(pt, sp, muted)
        merged_from = self._curve_merges(hs, sp, pt)
        if merged_from is not None:
            return self._merge_end(hs, sp, sid, merged_from, pt, muted)
        if pt.label == MergeTest.label or self._merge_like(hs, sp, pt):
            pt = self._merge_refined(hs, sp, pt)
        op = self._record(sp, pt, sid, hs.h, hs.first_piece and pt.index == 0, muted)
        if pt.label == MergeTest.label and op.label == Kind.BP:
            return self._merge_located(hs, sp, pt, op)
        e = self._coordinates(sp, pt)
        joined = self.memory.runs_into(e, hs.prev_e) if hs.prev_e is not None and pt.index > 0 else None
        self.memory.add(e)
        if hs.prev_e is not None and pt.index > 0:
            hs.travel = e - hs.prev_e
            if hs.plain_e is not None and (self.memory.step_length(e, hs.prev_e)
                                           <= TRAVEL_MIN * self.memory.step_length(e, hs.plain_e)):
                # located right at the point located before it (a fold of the old sequence's
                # branch at a grazing where a soft contact vanishes, clearance d = 0.05 at
                # T = 5.48381062): the motion between the two is rounding noise; the motion that
                # brought the branch here is the one from the last regular point
                hs.travel = e - hs.plain_e
        hs.prev_e = e
        if not pt.label:
            hs.plain_e = e
            if self.k_per > 1 and len(self.params) == 1:
                hs.mismatch_plain = _mismatch(self.problem.system, sp.bvp, sp.split(pt.u)[0], self.k_per)
                if math.isfinite(hs.mismatch_plain):
                    hs.mismatch_max = max(hs.mismatch_max, hs.mismatch_plain)
        if is_change:
            hs.located = pt
        elif not pt.label:
            hs.before = self._plain_before = pt
        merged = not (hs.first_piece and pt.index == 0) and self._merges(sp, pt, op, hs)  # a switched start is no merge
        # a fold located right at a mode-sequence change is held back until the restart says
        # whether the branch turns there (else it is the old signature's fold, not the branch's)
        if hs.pending is not None and not (is_change and _same_param(hs.pending[0].param, op.param)):
            self._flush(hs)
        if op.label == Kind.PD and not merged:
            op.info = self._pd_info(sp, pt, hs.op_before)
        if op.label == Kind.SN and not merged:
            self._flush(hs)
            hs.pending = (op, hs.op_before, hs.heading)
        else:
            if hs.pending is not None:
                hs.queue.append(op)
            else:
                self._emit(op)
        if not op.label:
            if hs.op_before is not None and not _same_param(op.param, hs.op_before.param):
                hs.heading = float(np.sign(op.param - hs.op_before.param))
            hs.op_before = op
        if merged:
            return _HalfEnd(Status.MERGED,
                            f"the period-{self.k_per} orbit has become the lower-period orbit traversed "
                            f"repeatedly at BP ({self.parameter} = {op.param:.9g}): the branch ends there")
        if joined is not None:
            self._closed = self._closed or (hs.h == 0 and joined == 0)
            return _HalfEnd(Status.CLOSED, f"the branch is closed: at {self.parameter} = {op.param:.9g} it runs into "
                                           f"points it computed before")
        if hs.h == 0 and len(self.halves[0]) >= 4 and self.memory.on_first_stretch(e, self.memory.points[-2]):
            self._closed = True
            return _HalfEnd(Status.CLOSED, f"the branch returned to its start at {self.parameter} = "
                                           f"{op.param:.9g}: it is closed")
        return None

    def _merge_like(self, hs, sp, pt):
        """True for a BP or fold of a period-2m branch with a MergeTest that :meth:`_merges` reads
        as the merge (the orbit repeats itself after fewer forcing periods there, or its distance
        from repeating fell sharply: found on the step before the split's zero, a multiplier of
        the doubled orbit through +1, or the parameter's turning point at the merge): it is
        refined and ends the half like the test's zero, one mechanism for both."""
        if not hs.merge or not (pt.label == "BP" or str(pt.label or "").startswith("FP")):
            return False
        if hs.first_piece and (pt.index == 0 or self.switched_from is not None and self._at_switch_start(pt)):
            return False  # a switched branch starts at the merge: its turning point there is no end
        return self._mismatch_merged(hs, _mismatch(self.problem.system, sp.bvp, sp.split(pt.u)[0], self.k_per))

    def _merge_refined(self, hs, sp, pt):
        """The located merge replaced by the PD of the period-m orbit, doubled
        (:func:`~hybridcont.orbits.switching.merge_point`), searched from the located point both
        ways (first the way the branch went) within MERGE_REACH times the main parameter's motion
        from the last regular point: where a step jumped onto the period-m orbit (the families
        cross at the merge) the located zero can lie a step's fraction beyond the merge."""
        before = hs.before
        q = float(pt.u[-sp.nf])
        qb = q if before is None else float(before.u[-sp.nf])
        toward = _travel_sign(pt, sp, 1.0 if q >= qb else -1.0)
        reach = max(MERGE_REACH * abs(q - qb), 1e-6 * (1.0 + abs(q)))
        u = merge_point(self.problem, sp, pt.u, k=self.k_per, toward=toward, reach=reach, settings=self.settings,
                        orbit_settings=self.os)
        if u is None:
            return replace(pt, label=MergeTest.label, kind="test")
        cp = sp.continuation_problem()
        return ContinuationPoint(pt.index, pt.step, u, np.asarray(pt.tangent, float),
                                 {m.name: float(m.fun(u)) for m in cp.monitors}, pt.ds, 0, label=MergeTest.label,
                                 kind="test")

    def _merge_located(self, hs, sp, pt, op):
        """The half ends at the merge its MergeTest located: the period-2m orbit has become the
        period-m orbit traversed twice (that orbit's PD).  A fold held back at the same value is
        the parameter's turning point at the merge itself (the branch beyond it is the shifted
        copy): it is not listed."""
        m = self.k_per // 2
        if hs.pending is not None and abs(hs.pending[0].param - op.param) <= 1e-6 * (1.0 + abs(op.param)):
            fold = hs.pending[0]
            fold.label, fold.info = None, ""
            self.branch.special = [s for s in self.branch.special if s is not fold]
            hs.pending = None
            self._emit(fold)
        self._flush(hs)
        split = hs.merge.split(sp, pt.u)
        op.info = (f"the period-{self.k_per} orbit merges with the period-{m} orbit (its period doubling): the split "
                   f"between its halves vanishes ({float(np.max(np.abs(split))) if split is not None else 0.0:.1e}); "
                   f"beyond it the branch is its own copy shifted by {m} forcing period{'s' if m > 1 else ''}")
        self.memory.add(self._coordinates(sp, pt))
        self._emit(op)
        return _HalfEnd(Status.MERGED, f"the period-{self.k_per} orbit merges with the period-{m} orbit at BP "
                                       f"({self.parameter} = {op.param:.9g}, its period doubling): the branch ends there")

    def _flush(self, hs, turns=None):
        """Emit a held-back fold (relabelled as a regular point when the branch goes on in the
        direction it had before the fold: ``turns`` is the sign of the main parameter's motion
        after the restart) and the points queued behind it."""
        if hs.pending is not None:
            op, before, heading = hs.pending
            # the motion that led to the fold: from the point before it, or (where that point lies at
            # the fold itself, at a corner after a false alarm) the last resolved motion
            if before is not None and not _same_param(op.param, before.param):
                heading = float(np.sign(op.param - before.param))
            if turns is not None and before is not None and turns * heading > 0:
                op.label, op.info = None, ""
                self.branch.special = [s for s in self.branch.special if s is not op]
            else:
                after = hs.queue[0] if hs.queue else self.branch.points[-1]
                op.info = fold_sides(op.param, before, None if after is op else after, self.parameter, self.unit,
                                     side=-heading if heading else None)
            self._emit(op)
            hs.pending = None
        for op in hs.queue:
            self._emit(op)
        hs.queue = []

    def _pd_info(self, sp, pt, before):
        """Where the period-2k branch of a PD emanates and whether it is stable there."""
        if len(self.params) > 1 or not self.os.detect_pd:
            return "period doubling"
        U, p = sp.split(pt.u)
        return pd_emanation(self.problem, sp.bvp, U, p, parameter=self.parameter, factor=self.factors[0],
                            settings=self.settings, orbit_settings=self.os,
                            q_before=None if before is None else before.param,
                            mu_before=None if before is None else before.multipliers, unit=self.unit,
                            mu_at=sp.multipliers(pt.u))[2]

    def _emit(self, op):
        if self.callback is not None:
            self.callback(op, self.branch)
        if self.log:
            self.log(_describe(op, self.unit))

    # ---- pieces ---------------------------------------------------------------------
    def _signature_problem(self, bvp, U, p):
        sp = SignatureProblem(self.problem, bvp, p, self.params, self.factors, self.os)
        sp.fold_condition = "fold" in self.active
        sp.pd_condition = "pd" in self.active
        sp.graze = [k.split(":", 1)[1] for k in self.active if k.startswith("graze:")]
        sp.set_reference(U, p)
        return sp

    def _signature_id(self, bvp):
        for i, b in enumerate(self.branch.bvps):
            if b is bvp:
                return i
        self.branch.signatures.append(bvp.signature)
        self.branch.bvps.append(bvp)
        return len(self.branch.signatures) - 1

    def _first_steps(self, hs, sp, U, p, sign, tangent_hint, steps_left, muted):
        """The core run of a piece and its first points.  The first step from the start of a
        direction must move the main parameter that way (or locate the fold or change that turns
        it): a first step that comes back across the start - an event closer to the start than one
        step, jumped over - is taken again with a tenth of the step, down to ds_min."""
        ds = self.settings.ds
        while True:
            run = self._iterate(sp, U, p, sign, tangent_hint, steps_left, muted, ds=ds, merge=self._merge_test(hs))
            head = [next(run)]
            if not hs.first_piece or tangent_hint is not None or len(self.params) > 1:
                return run, head
            try:
                head.append(next(run))
            except StopIteration:
                return run, head
            q0, q1 = float(head[0].u[-sp.nf]), float(head[1].u[-sp.nf])
            lab = head[1].label
            turned = isinstance(lab, Change) or (bool(lab) and str(lab).startswith("FP"))
            if (q1 - q0) * sign > 0 or turned or ds * 0.1 < self.settings.ds_min:
                return run, head
            ds *= 0.1
            if self.log:
                self.log(f"the first step from the start came back across it: again with ds = {ds:.3g}")

    def _merge_test(self, hs):
        """The half's MergeTest (one free parameter, period 2m), made at its first piece."""
        if hs.merge is None and len(self.params) == 1:
            hs.merge = MergeTest.for_orbits(self.problem.system, self.k_per) or False
        return hs.merge or None

    def _iterate(self, sp, U, p, sign, tangent_hint, steps_left, muted, ds=None, merge=None):
        cp = sp.continuation_problem()
        tfs = sp.test_functions()
        if merge is not None:
            merge.update(sp, sp.join(U, p))
            tfs.append(merge.test_function(sp))
        ds = self.settings.ds if ds is None else ds
        st = self.settings.replace(bounds=self.core_bounds, direction=int(sign), direction_monitor=self.parameter,
                                   max_steps=max(1, steps_left), detect_branch_points=False, ds=ds,
                                   ds_min=min(self.settings.ds_min, ds),
                                   fold_monitors=() if sp.fold_condition else (self.parameter,))  # fold curve: CP

        def hook(pt):
            if merge is not None and not pt.label:
                merge.update(sp, pt.u)
            if isinstance(pt.label, Change) and not self._is_muted(pt, sp, muted):
                return HookAction.RESTART
            return None

        return iterate(cp, PseudoArclength(), st, sp.join(U, p), test_functions=tfs, callback=hook,
                       tangent0=tangent_hint, active=self.active or None, events=self.events)

    def _is_muted(self, pt, sp, muted):
        """A false alarm's test relocated right next to where it fired (within 1e-6 relative
        in the main parameter, or 1e-4 in orbit coordinates) is not a new change: near a
        corner such a test flips sign on numerical noise.  Nor is a test that returns from its
        invalid side (it was there at the point before: the first point of a piece that began
        at a corner with the test at its rounding level, or a discretisation error, above zero):
        the orbit becomes valid there, no sequence ends."""
        before = self._plain_before
        if (isinstance(pt.label, Change) and before is not None and before is not pt
                and pt.label in before.tests and pt.label.invalid(before.tests[pt.label])):
            return True
        if muted is None or pt.label != muted[0]:
            return False
        q, q0 = float(pt.u[-sp.nf]), muted[2]
        if abs(q - q0) <= 1e-6 * (1.0 + abs(q0)):
            return True
        return self.memory.distance(self._coordinates(sp, pt), muted[1]) <= 1e-4

    def _coordinates(self, sp, pt):
        U, p = sp.split(pt.u)
        return orbit_coordinates(sp.bvp, U, p, dict(pt.monitors))

    def _merges(self, sp, pt, op, hs):
        """A period-k branch through a BP/SN where its orbit repeats itself after fewer forcing
        periods goes on as the phase-shifted copy of itself: it ends there, labelled BP.  On a
        curve the fold is located in the main parameter, where the orbit's distance from
        repeating itself vanishes like the square root of the distance along the curve: a fold
        at which that distance has fallen below MERGE_DROP of its value at the point before is
        the merge too; on a branch likewise against the last regular point, or below MERGE_REL
        of the largest distance on the branch so far (the period-2 family through a PD of the
        period-1 orbit folds there, its halves apart like the square root of the location
        error: 2.5e-6 against 0.22 at clearance d = 0.1, A = 0.5, T = 9.22011424, started on the
        period-2 orbit by simulation)."""
        if op.label not in (Kind.BP, Kind.SN) or self.k_per <= 1:
            return False
        m = _mismatch(self.problem.system, sp.bvp, sp.split(pt.u)[0], self.k_per)
        if not self._mismatch_merged(hs, m):
            return False
        op.label, op.info = Kind.BP, f"the period-{self.k_per} orbit merges with the lower-period orbit (its PD)"
        return True

    def _mismatch_merged(self, hs, m):
        """True where a BP/fold with the mismatch ``m`` is a merge (see :meth:`_merges`)."""
        if len(self.params) > 1:
            dropped = math.isfinite(hs.mismatch_before) and m <= MERGE_DROP * hs.mismatch_before
        else:
            dropped = (math.isfinite(hs.mismatch_plain) and m <= MERGE_DROP * hs.mismatch_plain) or \
                (hs.mismatch_max > 0 and m <= MERGE_REL * hs.mismatch_max)
        return m <= MERGE_TOL or dropped

    def _degenerate(self, sp, located, where, u=None):
        """On a curve (monitors held fixed): a _HalfEnd where the held conditions no longer
        depend on the free parameters along the orbits of ``sp`` at ``u`` (default: the located
        point) - their sensitivity (:func:`~hybridcont.orbits.restarts.held_sensitivity`) has
        fallen below DEGENERATE_REL of its value at the start of the curve.  Beyond such a point
        the conditions hold on a whole region of the parameters or nowhere (e.g. a monitor that
        is constant on every orbit of the new mode sequence), so the curve ends there."""
        if not self.active or self._sensitivity_ref is None or not self._sensitivity_ref > 0:
            return None
        s = held_sensitivity(sp, located.u if u is None else u, list(self.active))
        if not s <= DEGENERATE_REL * self._sensitivity_ref:
            return None
        q = ", ".join(f"{k} = {float(located.monitors[k]):.9g}" for k in self.params if k in located.monitors)
        held = ", ".join(f"{k} = {v:g}" for k, v in self.active.items())
        return _HalfEnd(Status.DEGENERATE,
                        f"the curve ends at {located.label.special if located.label else 'the point'} ({q}): the held "
                        f"condition {held} no longer depends on the free parameters along the orbits {where} "
                        f"(sensitivity {s:.2g} against {self._sensitivity_ref:.2g} at the start): beyond it the "
                        f"condition holds on a whole region or nowhere")

    def _curve_merges(self, hs, sp, pt):
        """On a curve of period-k orbits (several free parameters, k > 1): the previous core
        point where the orbit has become the lower-period orbit traversed repeatedly since it,
        else None.  There the curve meets the period-doubling curve of the lower-period orbit:
        the period-k orbits end there, and the core would go on along the lower-period orbit's
        own curve (the same equations hold for it), so no fold or sign change need mark it."""
        if len(self.params) < 2 or self.k_per < 2:
            return None
        m = _mismatch(self.problem.system, sp.bvp, sp.split(pt.u)[0], self.k_per)
        before, hs.mismatch = hs.mismatch, m
        hs.mismatch_before = before
        last, hs.last_core = hs.last_core, pt
        return last if pt.index > 0 and last is not None and m <= MERGE_TOL < before else None

    def _merge_end(self, hs, sp, sid, a, b, muted):
        """End the half at the merge located between the core points ``a`` and ``b``."""
        u = _locate_merge(sp, self.active, self.problem.system, self.k_per, a, b)
        cp = sp.continuation_problem()
        bp = ContinuationPoint(b.index, b.step, u, np.asarray(b.tangent, float),
                               {m.name: float(m.fun(u)) for m in cp.monitors}, 0.0, 0, label="BP", kind="branch_point")
        self._flush(hs)
        op = self._record(sp, bp, sid, hs.h, False, muted)
        where = ", ".join(f"{k} = {bp.monitors[k]:.9g}" for k in self.params)
        op.info = (f"the period-{self.k_per} orbit collapses onto the lower-period orbit traversed repeatedly "
                   f"(it meets that orbit's period-doubling curve): the curve of period-{self.k_per} orbits ends")
        self.memory.add(self._coordinates(sp, bp))
        self._emit(op)
        return _HalfEnd(Status.MERGED, f"the period-{self.k_per} orbit collapses onto the lower-period orbit at {where}: "
                                       f"the curve ends there (it meets the period-doubling curve of that orbit)")

    # ---- recording -------------------------------------------------------------------
    def _record(self, sp, pt, sid, h, is_start, muted):
        U, p = sp.split(pt.u)
        mu = sp.multipliers(pt.u)
        stable = bool(is_stable(mu, self.os.stability_tol)) if len(mu) else True
        label, info, change = _label(sp, pt)
        if change is not None and (self._is_muted(pt, sp, muted) or self._listed(change, float(pt.u[-sp.nf]))):
            label, info, change = None, "", None
        if label == Kind.PD and len(mu) and float(np.min(np.abs(np.asarray(mu) + 1.0))) > 1e-3:
            # the PD test changed sign through infinity (multipliers blow up as an impact velocity
            # vanishes near a grazing), not through -1: not a period doubling
            label, info = None, ""
        if label == Kind.BP and pt.label != MergeTest.label and len(mu) and \
                float(np.min(np.abs(np.asarray(mu) - 1.0))) > 1e-3:
            # likewise a multiplier through infinity, not through +1 (a rigid impact's velocity
            # vanishing at a grazing, Nordmark's square-root singularity): no branch emanates
            label, info = None, ""
        if is_start and self.switched_from is not None:
            label, info = Kind.BP, f"branch point: {self.switched_from}"
        elif label == Kind.SN and self.switched_from is not None and self._at_switch_start(pt):
            label, info = None, ""  # the parameter's turning point at the branch point itself
        br = self.branch
        op = OrbitPoint(len(br.points), float(pt.u[-sp.nf]), dict(pt.monitors), np.asarray(mu), stable, sid, label,
                        pt.kind, info, change=change, half=h)
        # profiles: special points, every profile_every-th point, the first point of every piece
        # and the first point after a change of stability (every stable stretch has one)
        keep = (label is not None or pt.index == 0 or len(br.points) % max(1, self.os.profile_every) == 0
                or (br.points and br.points[-1].stable != stable))
        if keep:
            op.U, op.pvec = U, p
        br.points.append(op)
        self.halves[h].append(op.index)
        if label is not None:
            br.special.append(op)
        return op

    def _listed(self, change, q):
        """True for a grazing of a transition already listed at the same parameter value (at a
        corner the same grazing is seen again on the next signature, a few restart steps on:
        to 1e-6 relative): it is listed once."""
        return change.kind == "guard" and any(
            s.change is not None and s.change.kind == "guard" and s.change.exit == change.exit and
            abs(s.param - q) <= 1e-6 * (1.0 + abs(q)) for s in self.branch.special)

    def _at_switch_start(self, pt):
        """True for a fold located within the first step of a switched branch at its start."""
        if not self.branch.points:
            return False
        p0 = self.branch.points[0].param
        return pt.step <= 1 and abs(float(pt.u[-1]) - p0) <= 1e-6 * (1.0 + abs(p0))



TRAVEL_MIN = 1e-3  # a point this close to the one before it (against the last regular step) carries no motion
DEGENERATE_REL = 1e-8  # held conditions this much less sensitive than at the start of a curve: degenerate
MERGE_TOL = 1e-6  # relative mismatch below which a period-k orbit repeats itself after fewer forcing periods
MERGE_DROP = 1e-2  # a fold where the mismatch fell by this factor over the last step is a merge
MERGE_REL = 1e-3  # on a branch: ... or where it is this small against the largest on the branch so far
MERGE_REACH = 4.0  # the PD behind a located merge is sought this many times the last step's parameter motion away


def _label(sp, pt):
    """(label, info, change) of a core point."""
    lab = pt.label
    if not lab:
        return None, "", None
    if isinstance(lab, Change):
        across = _across_section(sp, pt, lab)
        if across is not None:
            return Kind.MS, across, lab
        return lab.special, lab.describe(sp.bvp.signature), lab
    if lab.startswith("FP"):
        return Kind.SN, "fold", None
    if lab.startswith("EP"):
        return Kind.EP, "end point", None
    if lab == MergeTest.label:
        return Kind.BP, "merge", None
    if lab == "CP":
        return Kind.CP, "cusp: two fold curves meet (quadratic fold coefficient zero)", None
    for k in (Kind.PD, Kind.NS, Kind.BP):
        if lab == k.value:
            return k, pt.kind or "", None
    return lab, pt.kind or "", None


DURATION_ROUNDING = 1e-9  # relative to the period: a segment duration below -1e-9 T is no rounding (as io.hdf5 reads)


def _negative_duration(sp, pt):
    """Why the core point ``pt`` is no orbit of the system (a segment of negative duration
    beyond rounding: the BVP continued past a change that was not located, e.g. with its test
    muted near a false alarm), or None."""
    U, _ = sp.split(pt.u)
    durs = np.asarray(sp.bvp.durations(U), float)
    total = float(np.sum(np.abs(durs)))
    k = int(np.argmin(durs))
    if durs[k] < -DURATION_ROUNDING * max(1.0, total):
        return f"segment {k} ({sp.bvp.signature[k].mode}) has the negative duration {durs[k]:.3g}"
    return None


def _across_section(sp, pt, change, n=201):
    """Where a grazing test fired because an event moved across the Poincare section, not
    because a guard touched zero: the description of that change (reported MS), else None.  So
    it is where the guard is the section's own (a clock does not graze), or where the guard's
    largest value over the segment sits at the section itself (the start of the first segment,
    the end of the last, anywhere in either where it has zero length) and the guard is crossed
    there at a rate (transversally: above 0.1 of its largest rate along the segment): the event now falls on the other side of the section, the
    sequence read from the section is rotated, nothing touches (clearance d = 0.1 at
    T = 6.28289576: x_max 1.197 against the stop at 1.1)."""
    system = sp.bvp.system
    if change.kind != "guard" or system.poincare is None:
        return None
    sig = sp.bvp.signature
    i, last = change.segment, len(sig) - 1
    mode = sig[i].mode
    names = [e.name for e in system.mode(mode).exits]
    if change.exit not in names:
        return None
    k = names.index(change.exit)
    direction = float(system.mode(mode).exits[k].direction)
    U, p = sp.split(pt.u)
    X = sp.bvp.states_at(U, i, np.linspace(0.0, 1.0, n))
    gf = system.guard_function(mode)
    vals = [gf(x, p) for x in X]
    g = np.array([float(np.asarray(v[0]).ravel()[k]) for v in vals]) * direction
    rate = np.array([float(np.asarray(v[1]).ravel()[k]) for v in vals]) * direction
    own = sig[i].exit == change.exit
    j = int(np.argmax(g[:-1] if own else g))
    durs = np.abs(sp.bvp.durations(U))
    tiny = durs[i] <= 1e-9 * float(np.sum(durs))  # a segment of zero length lies at its ends
    at_section = (i == 0 and (j == 0 or tiny)) or (i == last and (j == n - 1 or tiny))
    transversal = abs(rate[j]) > 0.1 * max(float(np.max(np.abs(rate))), 1e-300)
    if not transversal or not (at_section or change.exit == system.poincare):
        return None
    if change.exit == system.poincare:
        return (f"the Poincare section ({system.poincare}) passes inside segment {i} ({mode}): an event changes "
                f"sides of the section, no grazing")
    return (f"{change.exit} moves across the Poincare section ({system.poincare}) in segment {i} ({mode}): "
            f"an event changes sides of the section, no grazing")


def _mismatch(system, bvp, U, k):
    """How far the period-k orbit (bvp, U) is from repeating itself after fewer forcing periods:
    the smallest relative distance between its initial state and the state just after an earlier
    pass through the Poincare section (in the same mode; inf if there is none)."""
    return min((float(np.max(np.abs(v))) for _, v in _pass_differences(system, bvp, U, k)), default=math.inf)


def _pass_differences(system, bvp, U, k):
    """``(i, d)`` per earlier pass through the Poincare section that starts segment i + 1 in the
    orbit's first mode: d, the state there minus the initial state (periodic coordinates,
    relative to the initial state's size)."""
    if system.poincare is None:
        return []
    per = system.periodic_mask
    parts = bvp.unpack(U)
    z0 = parts[0][0][0]
    sig = bvp.signature
    out = []
    for i in range(len(sig) - 1):
        passes = forcing_periods(system, sig[:i + 1])
        if 0 < passes < k and k % passes == 0 and sig[i + 1].mode == sig[0].mode:
            out.append((i, (parts[i + 1][0][0][per] - z0[per]) / (1.0 + float(np.max(np.abs(z0[per]))))))
    return out


def _locate_merge(sp, held, system, k, a, b, tol=MERGE_TOL):
    """The point near core points ``a`` (a period-k orbit) and ``b`` (the lower-period orbit
    traversed k/j times) where the period-k orbits end: a march along the period-k family from
    a, then bisection on the pseudo-arclength along a's tangent, each trial point converged on
    the curve (the BVP, the ``held`` monitors at their values, the arclength); returns the
    bracket's far end (at the end the families meet, so it is that end to the bisection's
    resolution; ``b`` if no bracket is found)."""
    cp = sp.continuation_problem()
    t = np.asarray(a.tangent, float)
    ua, ub = np.asarray(a.u, float), np.asarray(b.u, float)
    h = float(t @ (ub - ua))

    # the signed distance from repeating, along the difference at a: positive on a's side, negative
    # on the phase-shifted copies beyond the end (the same family through it), 0 on the
    # lower-period orbit: bisection on "not positive" finds the end whichever family a trial
    # point converges to
    diffs = dict(_pass_differences(system, sp.bvp, sp.split(ua)[0], k))
    i_a = min(diffs, key=lambda i: float(np.max(np.abs(diffs[i]))))
    d_a = diffs[i_a] / float(np.linalg.norm(diffs[i_a]))

    def ahead(u):
        d = dict(_pass_differences(system, sp.bvp, sp.split(u)[0], k)).get(i_a)
        return d is not None and float(d @ d_a) > tol

    def solve(s, guess):
        return step_beyond(sp, cp, a, s, held, guess=guess, strict=True)[0]

    # march along the period-k family from a (secant predictor) until a point is not ahead: the
    # core's step may have landed on the lower-period orbit short of the end (the two families
    # cross there at an angle), so the end can lie beyond b's arclength
    lo, u_lo, slope, step = 0.0, ua, t, 0.25 * h
    hi = u_hi = None
    while hi is None and lo < 4.0 * h and step > 1e-12 * abs(h):
        u = solve(lo + step, u_lo + step * slope)
        if u is None:
            step *= 0.5
        elif ahead(u):
            slope, lo, u_lo, step = (u - u_lo) / step, lo + step, u, min(1.5 * step, 0.5 * h)
        else:
            hi, u_hi = lo + step, u
    if hi is None:
        return ub
    for _ in range(60):
        if not hi - lo > 1e-10 * abs(h):
            break
        for frac in (0.5, 0.25, 0.75):  # next to the end the system is nearly singular: other points
            mid = lo + frac * (hi - lo)
            u = solve(mid, u_lo + frac * (u_hi - u_lo))
            if u is not None:
                break
        if u is None:
            break
        if ahead(u):
            lo, u_lo = mid, u
        else:
            hi, u_hi = mid, u
    return u_hi


def _describe(op, unit):
    mons = ", ".join(f"{k}={v:.6g}" for k, v in op.monitors.items() if k != "period")
    lab = f"  [{op.label}: {op.info}]" if op.label else ""
    mu = np.max(np.abs(op.multipliers)) if len(op.multipliers) else 0.0
    return f"{op.index:5d}  {op.param:.9g} {unit}  {mons}  |mu|max={mu:.4g} {'stable' if op.stable else 'unstable'}{lab}"
