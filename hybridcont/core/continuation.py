"""Generic numerical continuation of one-dimensional solution branches.

This module knows nothing about hybrid systems.  It traces the solution set of
an under-determined system of equations

    F(u) = 0,      F : R^N -> R^n,

together with *monitor functions* (named continuation parameters, as in COCO).
Every monitor ``m`` is either

* **active** -- held fixed at a value ``v``: the equation ``m(u) - v = 0`` is
  appended to ``F``; or
* **inactive** -- a free output that is only evaluated and recorded.

A run needs exactly one free direction: ``N - n - (#active monitors) == 1``
(the *deficit check*).  Which monitors are active is chosen per run, so the
same problem can be continued in ``p`` with ``q`` fixed and vice versa.

API (in the style of BifurcationKit.jl: problem, algorithm and settings are
separate objects handed to one call)::

    problem = ContinuationProblem(residual=F, jacobian=J,
                                  monitors=[Monitor.component("p", -1)])
    settings = ContinuationSettings(ds=0.05, ds_max=0.2, max_steps=200,
                                    bounds={"p": (-1.0, 1.0)})
    branch = continuation(problem, PseudoArclength(), settings, u0,
                          active=[], events=[Event("P0", "p", 0.0)])
    branch.monitor("p"), branch.special_points, branch.status, branch.message

``iterate(...)`` takes the same arguments and returns a
:class:`ContinuationRun`, an iterator that yields every
:class:`ContinuationPoint` as soon as it is computed (to stream points to a
file, plot live, or stop early); ``continuation(...)`` simply exhausts it.

Algorithm (:class:`PseudoArclength`)
------------------------------------
Let ``A(u) = [F_u(u); grad m_active(u)]`` be the ``(N-1) x N`` augmented
Jacobian.  At a point ``u_k`` with unit tangent ``t_k`` (``A t_k = 0``):

1. *Predictor*: ``u_pred = u_k + ds t_k``.
2. *Corrector*: Newton's method (:func:`hybridcont.core.newton.newton`, sparse LU
   through :func:`hybridcont.core.newton.solve_linear`) on the square system
   ``[F(u); m_active(u) - v; t_k . (u - u_pred)] = 0``.
3. *New tangent*: solve the bordered system ``[A(u_{k+1}); t_k^T] z = e_N``
   and set ``t_{k+1} = z / |z|``; the border makes ``t_k . t_{k+1} > 0``, so
   the orientation is consistent and the branch is never traversed backwards.
4. *Step control*: a failed corrector, or an angle between successive tangents
   above ``max_angle``, shrinks ``ds`` by ``step_shrink`` and retries; a
   corrector that converged in at most ``fast_iterations`` Newton steps grows
   ``ds`` by ``step_grow`` (capped at ``ds_max``).  If a step fails at
   ``ds_min`` the run ends with status 2 -- the points computed so far are kept.

:class:`NaturalParameter` replaces the arclength equation by
``m(u) - m(u_k) = +-ds`` for the direction monitor ``m``; it cannot pass folds.

Starting point
--------------
``u0`` is first corrected by Newton on ``[F; m_active - v; m_dir(u) - m_dir(u0)]``
(the direction monitor is held at its initial value).  If that system is
singular (``u0`` at a fold of ``m_dir``) the hyperplane through ``u0``
orthogonal to the local null vector is used instead; if both fail a
:class:`~hybridcont.errors.ConvergenceError` is raised.  The initial tangent
is oriented so that ``m_dir`` changes with sign ``settings.direction`` (or
along ``tangent0`` when given).

Limitations: the arclength is the unweighted Euclidean norm of ``u``, so for
problems with many state unknowns a step moves the parameters only little
(scale the unknowns if needed); the corrector uses the shared
:func:`hybridcont.core.newton.newton`, whose SuperLU call uses full partial
pivoting (a dense border row can cause fill for large sparse problems).

Events and special points
-------------------------
After every accepted step the following scalar test functions are compared at
both ends of the step; a sign change is *located* by a safeguarded secant
method (Illinois regula falsi with bisection fallback) on the step parameter
``sigma in [0, ds]``: every trial point is re-solved by Newton with the step's
own constraint (for pseudo-arclength ``t_k . (u - u_k) = sigma``), starting
from the tangent predictor of the nearest point already computed on the step,
so located points lie exactly on the branch.  Trial points that land on a
crossing branch (far from the predictor, or with a tangent turned by more
than ``max_angle``) are rejected.  Location stops when
``|g| <= event_tol * max(|g(0)|, |g(ds)|)`` or the bracket is narrower than
``event_tol * ds``; otherwise the best point is kept with ``located=False``.

* ``FP`` (fold): ``grad m . t`` for each fold monitor (default: the direction
  monitor) -- the tangent component along that continuation parameter.
* ``BP`` (branch point): the sign of ``det [A(u); t(u)^T]``, from the LU
  factorisation used for the tangent (signs of ``U``'s diagonal times the
  parities of the row/column permutations); for location the continuous
  ratio ``det(sigma) / |det(0)|`` is used.  Folds do not change this sign.
* :class:`Event` ``(label, monitor, value)``: zero of ``m(u) - value``.
* :class:`TestFunction` ``(label, fun)``: any scalar computed from a converged
  :class:`ContinuationPoint` (e.g. from Floquet multipliers, see
  :mod:`hybridcont.core.bifurcation`); an optional ``validate(point)`` rejects false
  positives at the located point.
* ``EP`` (terminal): ``ContinuationSettings.bounds`` -- when a monitor leaves
  its box the boundary point is located and the run ends (status 1).
  Events/test functions created with ``terminal=True`` end the run too
  (status 5).

Located special points are inserted into ``branch.points`` (in arclength
order, before the regular point that closed the step) with their ``label``
set, and are listed in ``branch.special_points`` as :class:`SpecialPoint`.

Hooks: stop and restart
-----------------------
``problem.point_hooks`` and the ``callback`` argument are called with every new
point (regular and special), in that order.  A hook returns ``None`` (or
``HookAction.CONTINUE``) to go on, ``HookAction.STOP`` (or ``True``) to end the
run (status 3), or ``HookAction.RESTART`` to end it with status 4 and the point
stored in ``branch.restart_point``.  The intended use for hybrid systems: a
:class:`TestFunction` measures the distance to the edge of the current mode
sequence's validity domain; when it is located (``point.label`` is that test's
label) the callback returns ``RESTART`` and the caller builds a new problem and
calls :func:`continuation` again from ``branch.restart_point.u`` (passing
``tangent0=branch.restart_point.tangent`` if the unknowns are unchanged).

Status codes (``Branch.status``, like ``scipy.integrate.solve_bvp``)
--------------------------------------------------------------------
0 reached ``max_steps``; 1 a monitor left its ``bounds`` (EP); 2 step size
fell below ``ds_min`` (corrector or tangent failure); 3 stopped by a hook;
4 restart requested by a hook; 5 terminal user event.  See ``STATUS_MESSAGES``.  The codes are
members of :class:`hybridcont.status.Status`, the enumeration the periodic-orbit layer shares.
"""
from __future__ import annotations

import dataclasses
import enum
import math
import numbers
import warnings
from dataclasses import dataclass, field
from typing import Any, Callable, ClassVar, Iterable, Mapping, Sequence

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..errors import ConvergenceError, InputError
from ..status import Status
from .linalg import augment, factorize
from .newton import newton

__all__ = [
    "Monitor",
    "Event",
    "TestFunction",
    "ContinuationProblem",
    "ContinuationSettings",
    "PseudoArclength",
    "NaturalParameter",
    "ContinuationPoint",
    "SpecialPoint",
    "Branch",
    "ContinuationRun",
    "HookAction",
    "iterate",
    "continuation",
    "lu_solve_det",
    "STATUS_MAX_STEPS",
    "STATUS_BOUNDS",
    "STATUS_STEP_TOO_SMALL",
    "STATUS_STOPPED",
    "STATUS_RESTART",
    "STATUS_TERMINAL_EVENT",
    "STATUS_MESSAGES",
]

# one enumeration shared with the periodic-orbit layer (hybridcont.status); the names below stay
STATUS_RUNNING = Status.RUNNING
STATUS_MAX_STEPS = Status.MAX_STEPS
STATUS_BOUNDS = Status.BOUNDS
STATUS_STEP_TOO_SMALL = Status.STEP_TOO_SMALL
STATUS_STOPPED = Status.STOPPED
STATUS_RESTART = Status.RESTART
STATUS_TERMINAL_EVENT = Status.TERMINAL_EVENT

STATUS_MESSAGES = {st: st.message for st in (STATUS_RUNNING, STATUS_MAX_STEPS, STATUS_BOUNDS, STATUS_STEP_TOO_SMALL,
                                             STATUS_STOPPED, STATUS_RESTART, STATUS_TERMINAL_EVENT)}

_FAILURE_STATUSES = (STATUS_STEP_TOO_SMALL,)

#: relative distance (max-norm, relative to 1 + |u|) below which the corrector's last
#: factorization stands for the tangent system at the corrected point (see _Context.reusable)
REUSE_DISTANCE = 1e-6


# --------------------------------------------------------------------------
# Problem description
# --------------------------------------------------------------------------
@dataclass(frozen=True)
class Monitor:
    """A named continuation parameter: scalar ``fun(u)`` and its gradient.

    ``grad(u)`` returns a 1-D array of length ``N`` (dense).  Use
    :meth:`Monitor.component` for the common case ``m(u) = u[index]``.
    """

    name: str
    fun: Callable[[np.ndarray], float]
    grad: Callable[[np.ndarray], np.ndarray]

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise InputError(f"monitor name {self.name!r} is not a non-empty string; give every Monitor a name")
        if not callable(self.fun) or not callable(self.grad):
            raise InputError(f"monitor '{self.name}': fun and grad must be callables u -> float and u -> array")

    @classmethod
    def component(cls, name: str, index: int) -> "Monitor":
        """Monitor ``m(u) = u[index]`` (negative indices count from the end)."""
        idx = int(index)

        def fun(u):
            return float(u[idx])

        def grad(u):
            g = np.zeros(len(u))
            g[idx] = 1.0
            return g

        return cls(name, fun, grad)


@dataclass(frozen=True)
class Event:
    """User event: the point where monitor ``monitor`` equals ``value``.

    The located point gets ``label``.  With ``terminal=True`` the run ends
    there (status 5).
    """

    label: str
    monitor: str
    value: float
    terminal: bool = field(default=False, kw_only=True)

    def __post_init__(self):
        if not isinstance(self.label, str) or not self.label:
            raise InputError(f"event label {self.label!r} is not a non-empty string; give the Event a label")
        if not isinstance(self.monitor, str):
            raise InputError(f"event '{self.label}': monitor must be a monitor name, got {self.monitor!r}")
        try:
            v = float(self.value)
        except (TypeError, ValueError):
            raise InputError(f"event '{self.label}': value {self.value!r} is not a number; pass a float") from None
        if not math.isfinite(v):
            raise InputError(f"event '{self.label}': value {v} is not finite; pass a finite float")
        object.__setattr__(self, "value", v)


@dataclass(frozen=True)
class TestFunction:
    """Generic test function ``fun(point) -> float``; its zeros are labelled.

    ``point`` is a converged :class:`ContinuationPoint` (``point.u``,
    ``point.tangent``, ``point.monitors``).  ``validate(point) -> bool``, if
    given, is called at the located zero; returning False discards it (e.g.
    the neutral saddles of the Neimark-Sacker test).  With ``terminal=True``
    the run ends at the located point (status 5).  ``uses_tangent=False`` declares
    that ``fun`` reads only ``point.u`` and ``point.monitors``: its zeros are then
    located without computing tangents at the trial points (chord iterations with
    the factorization of the step's end, see the module docstring).
    """

    __test__ = False  # not a pytest test class

    label: str
    fun: Callable[["ContinuationPoint"], float]
    validate: Callable[["ContinuationPoint"], bool] | None = field(default=None, kw_only=True)
    terminal: bool = field(default=False, kw_only=True)
    uses_tangent: bool = field(default=True, kw_only=True)

    def __post_init__(self):
        if not isinstance(self.label, str) or not self.label:
            raise InputError(f"test function label {self.label!r} is not a non-empty string; give it a label")
        if not callable(self.fun):
            raise InputError(f"test function '{self.label}': fun must be a callable point -> float")
        if self.validate is not None and not callable(self.validate):
            raise InputError(f"test function '{self.label}': validate must be a callable point -> bool or None")


def _as_tuple(value, what, cls=None):
    if value is None:
        return ()
    if callable(value) and cls is None:
        return (value,)
    if cls is not None and isinstance(value, cls):
        return (value,)
    try:
        items = tuple(value)
    except TypeError:
        raise InputError(f"{what} must be a list, got {type(value).__name__}") from None
    for item in items:
        if cls is not None and not isinstance(item, cls):
            raise InputError(f"{what} must contain {cls.__name__} objects, got {type(item).__name__}")
        if cls is None and not callable(item):
            raise InputError(f"{what} must contain callables, got {type(item).__name__}")
    return items


@dataclass(kw_only=True)
class ContinuationProblem:
    """The equations ``residual(u) = 0`` and the named monitors.

    ``residual(u)`` returns shape ``(n,)``; ``jacobian(u)`` returns the
    ``(n, N)`` derivative as a dense array or any ``scipy.sparse`` matrix (then
    all linear algebra is sparse).  ``u`` holds all unknowns (states and
    parameters alike).  ``events``/``test_functions`` are detected in every run
    of the problem (more can be passed per run), and ``point_hooks`` are called
    with every new point (see the module docstring for the return protocol).
    """

    residual: Callable[[np.ndarray], np.ndarray]
    jacobian: Callable[[np.ndarray], Any]
    monitors: Sequence[Monitor] = ()
    name: str = "problem"
    events: Sequence[Event] = ()
    test_functions: Sequence[TestFunction] = ()
    point_hooks: Sequence[Callable[["ContinuationPoint"], Any]] = ()

    def __post_init__(self):
        if not callable(self.residual) or not callable(self.jacobian):
            raise InputError(f"problem '{self.name}': residual and jacobian must be callables of u")
        self.monitors = _as_tuple(self.monitors, f"problem '{self.name}': monitors", Monitor)
        names = [m.name for m in self.monitors]
        dup = sorted({x for x in names if names.count(x) > 1})
        if dup:
            raise InputError(f"problem '{self.name}': duplicate monitor name(s) {dup}; give every monitor a unique name")
        self.events = _as_tuple(self.events, f"problem '{self.name}': events", Event)
        self.test_functions = _as_tuple(self.test_functions, f"problem '{self.name}': test_functions", TestFunction)
        self.point_hooks = _as_tuple(self.point_hooks, f"problem '{self.name}': point_hooks")

    @property
    def monitor_names(self) -> list[str]:
        return [m.name for m in self.monitors]

    def monitor(self, name: str) -> Monitor:
        """Return the monitor called ``name`` (``InputError`` if unknown)."""
        for m in self.monitors:
            if m.name == name:
                return m
        raise InputError(f"problem '{self.name}' has no monitor '{name}'; known monitors: {self.monitor_names}")


# --------------------------------------------------------------------------
# Settings and algorithms
# --------------------------------------------------------------------------
def _check_real(name, value, *, positive=False, nonneg=False):
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise InputError(f"ContinuationSettings: {name}={value!r} is not a number; pass a float")
    value = float(value)
    if not math.isfinite(value):
        raise InputError(f"ContinuationSettings: {name}={value} is not finite; pass a finite float")
    if positive and value <= 0:
        raise InputError(f"ContinuationSettings: {name}={value} must be > 0; pass a positive value")
    if nonneg and value < 0:
        raise InputError(f"ContinuationSettings: {name}={value} must be >= 0; pass a non-negative value")
    return value


def _check_int(name, value, minimum):
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise InputError(f"ContinuationSettings: {name}={value!r} is not an integer; pass an int >= {minimum}")
    if value < minimum:
        raise InputError(f"ContinuationSettings: {name}={value} is too small; pass an int >= {minimum}")
    return int(value)


@dataclass(frozen=True, kw_only=True)
class ContinuationSettings:
    """Numerical settings of a run; validated on construction.

    ds, ds_min, ds_max
        initial, minimal and maximal step length (``0 < ds_min <= ds <= ds_max``).
    max_steps
        number of continuation steps (special points do not count).
    newton_tol, newton_max_iter
        corrector tolerance (max-norm of the residual) and iteration limit.
    step_grow, step_shrink, fast_iterations
        ``ds *= step_grow`` after a corrector that needed at most
        ``fast_iterations`` iterations; ``ds *= step_shrink`` after a failure.
    max_angle
        largest accepted angle (radians) between successive tangents.
    bounds
        ``{monitor: (lo, hi)}``: terminal box; leaving it ends the run at the
        exactly located boundary point labelled ``EP`` (``+-inf`` allowed).
    direction, direction_monitor
        initial orientation: ``direction`` (+1 or -1) is the sign of the
        initial change of ``direction_monitor`` (default: the first inactive
        monitor).  The direction monitor also fixes the starting point in the
        initial correction and is the default fold monitor.
    event_tol, event_max_iter
        relative location tolerance and iteration limit of event location.
    detect_folds, fold_monitors
        fold (FP) detection for the given inactive monitors (default: the
        direction monitor).
    detect_branch_points
        branch point (BP) detection.
    """

    ds: float = 0.01
    ds_min: float = 1e-8
    ds_max: float = 0.1
    max_steps: int = 200
    newton_tol: float = 1e-10
    newton_max_iter: int = 10
    step_grow: float = 1.5
    step_shrink: float = 0.5
    fast_iterations: int = 3
    max_angle: float = 0.35
    bounds: Mapping[str, tuple[float, float]] = field(default_factory=dict)
    direction: int = 1
    direction_monitor: str | None = None
    event_tol: float = 1e-10
    event_max_iter: int = 60
    detect_folds: bool = True
    fold_monitors: Sequence[str] | None = None
    detect_branch_points: bool = True

    def __post_init__(self):
        ds = _check_real("ds", self.ds, positive=True)
        ds_min = _check_real("ds_min", self.ds_min, positive=True)
        ds_max = _check_real("ds_max", self.ds_max, positive=True)
        if ds_min > ds:
            raise InputError(f"ContinuationSettings: ds_min={ds_min} is larger than ds={ds}; choose ds_min <= ds <= ds_max")
        if ds > ds_max:
            raise InputError(f"ContinuationSettings: ds={ds} is larger than ds_max={ds_max}; choose ds_min <= ds <= ds_max")
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731
        set_("ds", ds)
        set_("ds_min", ds_min)
        set_("ds_max", ds_max)
        set_("max_steps", _check_int("max_steps", self.max_steps, 1))
        set_("newton_tol", _check_real("newton_tol", self.newton_tol, positive=True))
        set_("newton_max_iter", _check_int("newton_max_iter", self.newton_max_iter, 1))
        grow = _check_real("step_grow", self.step_grow, positive=True)
        if grow < 1.0:
            raise InputError(f"ContinuationSettings: step_grow={grow} must be >= 1; pass e.g. 1.5")
        set_("step_grow", grow)
        shrink = _check_real("step_shrink", self.step_shrink, positive=True)
        if shrink >= 1.0:
            raise InputError(f"ContinuationSettings: step_shrink={shrink} must be in (0, 1); pass e.g. 0.5")
        set_("step_shrink", shrink)
        set_("fast_iterations", _check_int("fast_iterations", self.fast_iterations, 0))
        angle = _check_real("max_angle", self.max_angle, positive=True)
        if angle > math.pi:
            raise InputError(f"ContinuationSettings: max_angle={angle} exceeds pi; pass an angle in radians in (0, pi]")
        set_("max_angle", angle)
        if isinstance(self.direction, bool) or self.direction not in (1, -1):
            raise InputError(f"ContinuationSettings: direction={self.direction!r} must be +1 or -1")
        set_("direction", int(self.direction))
        if self.direction_monitor is not None and not isinstance(self.direction_monitor, str):
            raise InputError(f"ContinuationSettings: direction_monitor={self.direction_monitor!r} must be a monitor name or None")
        tol = _check_real("event_tol", self.event_tol, positive=True)
        if tol >= 1.0:
            raise InputError(f"ContinuationSettings: event_tol={tol} must be < 1 (it is relative); pass e.g. 1e-10")
        set_("event_tol", tol)
        set_("event_max_iter", _check_int("event_max_iter", self.event_max_iter, 1))
        for flag in ("detect_folds", "detect_branch_points"):
            if not isinstance(getattr(self, flag), bool):
                raise InputError(f"ContinuationSettings: {flag}={getattr(self, flag)!r} must be True or False")
        if self.fold_monitors is not None:
            fm = (self.fold_monitors,) if isinstance(self.fold_monitors, str) else tuple(self.fold_monitors)
            if not all(isinstance(x, str) for x in fm):
                raise InputError(f"ContinuationSettings: fold_monitors={self.fold_monitors!r} must be monitor names")
            set_("fold_monitors", fm)
        if not isinstance(self.bounds, Mapping):
            raise InputError(f"ContinuationSettings: bounds must be a dict {{monitor: (lo, hi)}}, got {type(self.bounds).__name__}")
        bounds = {}
        for key, box in self.bounds.items():
            if not isinstance(key, str):
                raise InputError(f"ContinuationSettings: bounds key {key!r} must be a monitor name")
            try:
                lo, hi = (float(x) for x in box)
            except (TypeError, ValueError):
                raise InputError(f"ContinuationSettings: bounds['{key}']={box!r} must be a pair (lo, hi) of numbers") from None
            if math.isnan(lo) or math.isnan(hi) or not lo < hi:
                raise InputError(f"ContinuationSettings: bounds['{key}']=({lo}, {hi}) needs lo < hi; swap or widen the bounds")
            bounds[key] = (lo, hi)
        set_("bounds", bounds)

    def replace(self, **changes) -> "ContinuationSettings":
        """Return a validated copy with some fields changed."""
        return dataclasses.replace(self, **changes)


@dataclass(frozen=True, kw_only=True)
class PseudoArclength:
    """Pseudo-arclength continuation (tangent predictor, arclength corrector)."""

    name: ClassVar[str] = "pseudo-arclength"

    def validate(self, ctx: "_Context") -> None:
        return None

    def predict(self, ctx, u, t, ds):
        return u + ds * t

    def constraint(self, ctx, u_base, t_base, sigma):
        """Equation ``t_base . (u - u_base) - sigma`` and its gradient."""
        t_base = np.array(t_base, dtype=float)

        def fun(u):
            return float(t_base @ (u - u_base) - sigma)

        def grad(u):
            return t_base

        return fun, grad


@dataclass(frozen=True, kw_only=True)
class NaturalParameter:
    """Natural-parameter continuation: step the monitor ``monitor`` by ``ds``.

    The default monitor is the direction monitor.  The corrector solves
    ``m(u) - m(u_k) = direction * ds``; the run fails (status 2) at folds of
    ``m``.  Uses the tangent as predictor, scaled to the requested change.
    """

    monitor: str | None = None
    name: ClassVar[str] = "natural-parameter"

    def validate(self, ctx: "_Context") -> None:
        name = self.monitor or ctx.primary
        if name is None:
            raise InputError("NaturalParameter needs an inactive monitor to step; add a monitor or release one")
        if name not in ctx.inactive:
            raise InputError(f"NaturalParameter: monitor '{name}' is not an inactive monitor of problem "
                             f"'{ctx.problem.name}'; choose one of {ctx.inactive}")

    def _mon(self, ctx):
        return ctx.monitors[self.monitor or ctx.primary]

    def predict(self, ctx, u, t, ds):
        g = float(np.asarray(self._mon(ctx).grad(u), dtype=float) @ t)
        if abs(g) < 1e-12:
            return None
        return u + (ctx.direction * ds / g) * t

    def constraint(self, ctx, u_base, t_base, sigma):
        m = self._mon(ctx)
        target = float(m.fun(u_base)) + ctx.direction * sigma

        def fun(u):
            return float(m.fun(u)) - target

        def grad(u):
            return np.asarray(m.grad(u), dtype=float).ravel()

        return fun, grad


# --------------------------------------------------------------------------
# Results
# --------------------------------------------------------------------------
@dataclass
class ContinuationPoint:
    """One point of a branch.

    ``index`` is the position in ``branch.points`` (-1 in the provisional
    copies handed to test functions, which are evaluated before a point is
    recorded and at trial points during event location), ``step`` the continuation step
    that produced it, ``ds`` the step length that reached it (for a located
    special point: the distance ``sigma`` from the previous regular point),
    ``monitors`` the values of all monitors, ``tests`` the test function values,
    ``label`` the special-point label (``'FP'``, ``'BP'``, ``'EP'``, an event
    or test-function label) or None, and ``kind`` its type (``'fold'``,
    ``'branch_point'``, ``'event'``, ``'test'``, ``'terminal'``) or None.
    """

    index: int
    step: int
    u: np.ndarray
    tangent: np.ndarray
    monitors: dict
    ds: float
    newton_iterations: int
    label: str | None = None
    kind: str | None = None
    tests: dict = field(default_factory=dict)


@dataclass
class SpecialPoint:
    """A located special point (also present in ``branch.points[index]``).

    ``name`` says which test produced it (e.g. ``'FP:p'`` for a fold with
    respect to monitor ``p``, the event label, ``'EP:p>1.0'``); ``located`` is
    False if the location did not reach ``event_tol`` (the best point found is
    stored).
    """

    kind: str
    label: str
    name: str
    index: int
    step: int
    u: np.ndarray
    monitors: dict
    located: bool
    point: ContinuationPoint


@dataclass
class Branch:
    """Result of :func:`continuation`.

    ``status`` and ``message`` describe why the run ended (``STATUS_MESSAGES``);
    ``restart_point`` is the point at which a hook requested a restart.
    """

    problem_name: str
    active: dict
    points: list = field(default_factory=list)
    special_points: list = field(default_factory=list)
    status: int = STATUS_RUNNING
    message: str = STATUS_MESSAGES[STATUS_RUNNING]
    restart_point: ContinuationPoint | None = None

    def __len__(self):
        return len(self.points)

    def __iter__(self):
        return iter(self.points)

    def __getitem__(self, i):
        return self.points[i]

    @property
    def success(self) -> bool:
        """False when the run ended with a numerical failure (status 2)."""
        return self.status not in _FAILURE_STATUSES and self.status != STATUS_RUNNING

    @property
    def u(self) -> np.ndarray:
        """All points as a ``(len(branch), N)`` array."""
        return np.array([p.u for p in self.points])

    @property
    def tangents(self) -> np.ndarray:
        return np.array([p.tangent for p in self.points])

    def monitor(self, name: str) -> np.ndarray:
        """Values of monitor ``name`` along the branch (all points, in order)."""
        if self.points and name not in self.points[0].monitors:
            raise InputError(f"branch of '{self.problem_name}' has no monitor '{name}'; "
                             f"known monitors: {list(self.points[0].monitors)}")
        return np.array([p.monitors[name] for p in self.points], dtype=float)

    def special(self, label: str | None = None) -> list:
        """Special points, optionally only those with ``label``."""
        return [s for s in self.special_points if label is None or s.label == label]

    def raise_for_status(self) -> "Branch":
        """Raise :class:`ConvergenceError` if the run ended in a numerical failure."""
        if not self.success:
            raise ConvergenceError(self.message)
        return self


class HookAction(enum.Enum):
    """Return values of point hooks."""

    CONTINUE = "continue"
    STOP = "stop"
    RESTART = "restart"


def _hook_action(value) -> HookAction:
    if value is None or value is False:
        return HookAction.CONTINUE
    if value is True:
        return HookAction.STOP
    if isinstance(value, HookAction):
        return value
    if isinstance(value, str):
        try:
            return HookAction(value.lower())
        except ValueError:
            pass
    raise InputError(f"point hook returned {value!r}; return None, HookAction.STOP or HookAction.RESTART")


# --------------------------------------------------------------------------
# Linear algebra
# --------------------------------------------------------------------------
def lu_solve_det(M, rhs):
    """Solve ``M x = rhs`` by LU and return ``(x, sign(det M), log|det M|)``.

    Sparse ``M`` uses SuperLU (:func:`hybridcont.core.linalg.factorize`, the column ordering
    of a recurring pattern reused): ``det = sign(perm_r) sign(perm_c) prod(diag U)`` since
    ``L`` has a unit diagonal; dense ``M`` uses LAPACK ``getrf`` (row pivots only).  Raises
    ``np.linalg.LinAlgError`` when ``M`` is singular.

    SuperLU runs with threshold pivoting (``diag_pivot_thresh=0.1``): with
    full partial pivoting a dense border row (the tangent) tends to be chosen
    as pivot after it has accumulated updates, which fills ``U`` densely.
    """
    x, f = _lu_solve(M, rhs)
    return x, f.sign, f.logabsdet


def _lu_solve(M, rhs):
    """(x, factorization) of ``M x = rhs``."""
    f = factorize(M)
    x = f.solve(np.asarray(rhs, dtype=float))
    if not np.all(np.isfinite(x)):
        raise np.linalg.LinAlgError("linear solve produced non-finite values")
    return x, f


# --------------------------------------------------------------------------
# Internal machinery
# --------------------------------------------------------------------------
@dataclass
class _State:
    u: np.ndarray
    t: np.ndarray
    det_sign: int
    det_log: float
    monitors: dict
    iterations: int = 0
    tests: dict = field(default_factory=dict)
    lu: Any = None  # factorization of [A(u); border^T] (the tangent's), for chord iterations
    border: np.ndarray | None = None


class _Context:
    """Problem + active set + settings, with evaluation helpers."""

    def __init__(self, problem, settings, u0, active):
        self.problem = problem
        self.settings = settings
        self.monitors = {m.name: m for m in problem.monitors}
        u0 = np.array(u0, dtype=float).ravel()
        if u0.size == 0 or not np.all(np.isfinite(u0)):
            raise InputError(f"problem '{problem.name}': u0 must be a non-empty finite vector")
        self.N = u0.size
        r0 = np.asarray(problem.residual(u0), dtype=float).ravel()
        self.n = r0.size
        J0 = problem.jacobian(u0)
        shape = J0.shape if sp.issparse(J0) else np.shape(J0)
        if tuple(shape) != (self.n, self.N):
            raise InputError(f"problem '{problem.name}': jacobian(u0) has shape {tuple(shape)} but residual has "
                             f"{self.n} equations in {self.N} unknowns; return an ({self.n}, {self.N}) matrix")
        self.sparse = sp.issparse(J0)

        # active set
        if active is None:
            active = {}
        elif isinstance(active, str):
            active = [active]
        if isinstance(active, Mapping):
            items = list(active.items())
        else:
            items = [(name, None) for name in active]
        self.active_values = {}
        for name, value in items:
            if name not in self.monitors:
                raise InputError(f"active monitor '{name}' is not a monitor of problem '{problem.name}'; "
                                 f"known monitors: {list(self.monitors)}")
            if name in self.active_values:
                raise InputError(f"monitor '{name}' is listed twice in active; list it once")
            self.active_values[name] = float(self.monitors[name].fun(u0)) if value is None else float(value)
        self.active = list(self.active_values)
        self.inactive = [m for m in self.monitors if m not in self.active_values]
        self._active_target = np.array([self.active_values[k] for k in self.active], dtype=float)

        deficit = self.N - self.n - len(self.active)
        if deficit != 1:
            what = (f"problem '{problem.name}' has {self.N} unknowns, {self.n} equations and {len(self.active)} "
                    f"active monitor(s), leaving {deficit} free direction(s) where continuation needs exactly 1; ")
            if deficit > 1:
                fix = f"fix {deficit - 1} more parameter(s) by making monitor(s) active (inactive: {self.inactive})"
            else:
                fix = f"release {1 - deficit} more parameter(s) by making active monitor(s) inactive (active: {self.active})"
            raise InputError(what + fix)

        # direction monitor
        s = settings
        if s.direction_monitor is not None:
            if s.direction_monitor not in self.monitors:
                raise InputError(f"direction_monitor '{s.direction_monitor}' is not a monitor of problem "
                                 f"'{problem.name}'; known monitors: {list(self.monitors)}")
            if s.direction_monitor in self.active_values:
                raise InputError(f"direction_monitor '{s.direction_monitor}' is active (fixed); choose an inactive "
                                 f"monitor from {self.inactive} or release it")
            self.primary = s.direction_monitor
        else:
            self.primary = self.inactive[0] if self.inactive else None
        self.direction = s.direction
        for name in s.bounds:
            if name not in self.monitors:
                raise InputError(f"bounds refer to unknown monitor '{name}' of problem '{problem.name}'; "
                                 f"known monitors: {list(self.monitors)}")
        if s.fold_monitors is not None:
            for name in s.fold_monitors:
                if name not in self.inactive:
                    raise InputError(f"fold monitor '{name}' is not an inactive monitor of problem "
                                     f"'{problem.name}'; choose from {self.inactive}")
            self.fold_monitors = list(s.fold_monitors)
        else:
            self.fold_monitors = [self.primary] if self.primary is not None else []
        if not s.detect_folds:
            self.fold_monitors = []

    # --- evaluations -------------------------------------------------------
    def residual(self, u):
        return np.asarray(self.problem.residual(u), dtype=float).ravel()

    def monitor_values(self, u) -> dict:
        return {name: float(m.fun(u)) for name, m in self.monitors.items()}

    def grad(self, name, u):
        g = np.asarray(self.monitors[name].grad(u), dtype=float).ravel()
        if g.size != self.N:
            raise InputError(f"monitor '{name}': grad returned {g.size} entries for {self.N} unknowns; "
                             f"return a vector of length {self.N}")
        return g

    def active_residual(self, u):
        return np.array([float(self.monitors[k].fun(u)) for k in self.active]) - self._active_target

    def _stack(self, J, rows):
        rows = np.atleast_2d(np.asarray(rows, dtype=float)) if len(rows) else np.zeros((0, self.N))
        if self.sparse or sp.issparse(J):
            return augment(J, rows)
        return np.vstack([np.asarray(J, dtype=float).reshape(self.n, self.N), rows])

    def system(self, extra_fun, extra_grad):
        """Square system [F; active monitors; extra] and its Jacobian."""

        def fun(u):
            return np.concatenate([self.residual(u), self.active_residual(u), [extra_fun(u)]])

        def jac(u):
            rows = [self.grad(k, u) for k in self.active] + [np.asarray(extra_grad(u), dtype=float).ravel()]
            return self._stack(self.problem.jacobian(u), rows)

        return fun, jac

    def newton(self, fun, jac, guess):
        s = self.settings
        return newton(fun, jac, guess, tol=s.newton_tol, max_iter=s.newton_max_iter, predict_converged=True)

    def reusable(self, res, cg, c):
        """The corrector's last factorization when it stands for the tangent system at ``res.x``:
        the border row is ``c`` (pseudo-arclength) and the last Newton step, the distance from
        where that Jacobian was evaluated, is below ``REUSE_DISTANCE`` (relative; the tangent then
        agrees with a fresh one to about that, which moves the next predictor, not the branch;
        located points get a fresh tangent)."""
        x = res.x
        if res.lu is None or not res.lu_distance <= REUSE_DISTANCE * (1.0 + float(np.max(np.abs(x)))):
            return None
        if not np.array_equal(np.asarray(cg(x), dtype=float), np.asarray(c, dtype=float)):
            return None
        return res.lu

    def tangent(self, u, c, lu=None):
        """Tangent at ``u`` from ``[A(u); c^T] z = e_N``; returns (t, sign, log|det[A; t^T]|).

        ``t = z/|z|`` satisfies ``c . t > 0``; ``det[A; t^T] = det[A; c^T] / (c . t)``
        because the last row enters the determinant linearly and ``t`` spans
        the null space of ``A``.  ``lu``: a factorization of that matrix already at hand (the
        corrector's last one, evaluated a negligible distance from ``u``).
        """
        rhs = np.zeros(self.N)
        rhs[-1] = 1.0
        if lu is None:
            rows = [self.grad(k, u) for k in self.active] + [np.asarray(c, dtype=float)]
            M = self._stack(self.problem.jacobian(u), rows)
            z, lu = _lu_solve(M, rhs)
        else:
            z = lu.solve(rhs)
            if not np.all(np.isfinite(z)):
                raise np.linalg.LinAlgError("linear solve produced non-finite values")
        self._last_lu = lu
        nz = float(np.linalg.norm(z))
        if not nz > 0 or not math.isfinite(nz):
            raise np.linalg.LinAlgError("tangent has zero or non-finite norm")
        if not self.settings.detect_branch_points:  # the determinant is read only by the BP test
            return z / nz, 1, math.nan
        return z / nz, lu.sign, lu.logabsdet + math.log(nz)

    def state(self, u, c, iterations=0, lu=None):
        t, sign, logdet = self.tangent(u, c, lu)
        return _State(u=np.array(u, dtype=float), t=t, det_sign=sign, det_log=logdet,
                      monitors=self.monitor_values(u), iterations=iterations, lu=self._last_lu,
                      border=np.asarray(c, dtype=float))


COINCIDE_REL = 1e-6  # a test this small at a point located on a step (against its value at the start) vanishes there too
COINCIDE_PROBES = (0.1, 1e-3)  # where a zero may hide before a located point: its sign read this far back


class _Test:
    """Internal scalar test function evaluated at states."""

    def __init__(self, key, kind, label, value, *, terminal=False, validate=None, boundary=False,
                 needs_tangent=False):
        self.key = key
        self.kind = kind
        self.label = label
        self._value = value
        self.terminal = terminal
        self.validate = validate
        self.boundary = boundary  # inside >= 0, crossing when it becomes < 0
        self.needs_tangent = needs_tangent  # its value reads the tangent or the determinant

    def value(self, state, ref):
        return float(self._value(state, ref))

    def crossed(self, ga, gb):
        if not (math.isfinite(ga) and math.isfinite(gb)):
            return False
        if self.boundary:
            return ga >= 0.0 > gb
        return (ga > 0.0 and gb <= 0.0) or (ga < 0.0 and gb >= 0.0)


def _provisional_point(state, step=-1, ds=0.0):
    return ContinuationPoint(index=-1, step=step, u=state.u, tangent=state.t, monitors=dict(state.monitors),
                             ds=ds, newton_iterations=state.iterations, tests=dict(state.tests))


class ContinuationRun:
    """Iterator over the points of one continuation run (see :func:`iterate`).

    Construction validates the inputs and corrects the starting point, so
    input errors and a failed initial correction surface immediately.  The
    result accumulates in ``run.branch`` (complete once the iterator is
    exhausted); ``run.status`` and ``run.message`` mirror the branch.
    """

    def __init__(self, problem, algorithm, settings, u0, *, active=None, tangent0=None,
                 events=(), test_functions=(), callback=None):
        if not isinstance(problem, ContinuationProblem):
            raise InputError(f"problem must be a ContinuationProblem, got {type(problem).__name__}")
        if not isinstance(settings, ContinuationSettings):
            raise InputError(f"settings must be a ContinuationSettings, got {type(settings).__name__}")
        if not (hasattr(algorithm, "predict") and hasattr(algorithm, "constraint")):
            raise InputError(f"algorithm must be PseudoArclength() or NaturalParameter(), got {algorithm!r}")
        if callback is not None and not callable(callback):
            raise InputError("callback must be a callable point -> None | HookAction")
        self.problem = problem
        self.algorithm = algorithm
        self.settings = settings
        self._ctx = ctx = _Context(problem, settings, u0, active)
        algorithm.validate(ctx)
        self._hooks = list(problem.point_hooks) + ([callback] if callback is not None else [])
        events = tuple(problem.events) + _as_tuple(events, "events", Event)
        test_functions = tuple(problem.test_functions) + _as_tuple(test_functions, "test_functions", TestFunction)
        self._tests = self._build_tests(events, test_functions)
        self.branch = Branch(problem_name=problem.name, active=dict(ctx.active_values))
        self._start = self._initial_state(np.array(u0, dtype=float).ravel(), tangent0)
        for test in self._tests:
            if test.boundary and test.value(self._start, self._start) < 0:
                raise InputError(f"starting point has monitor '{test.monitor}' = {self._start.monitors[test.monitor]:.6g} "
                                 f"outside bounds {settings.bounds[test.monitor]}; widen bounds or choose another u0")
        self._gen = self._generate()

    # --- iterator protocol -----------------------------------------------
    def __iter__(self):
        return self

    def __next__(self) -> ContinuationPoint:
        return next(self._gen)

    @property
    def status(self) -> int:
        return self.branch.status

    @property
    def message(self) -> str:
        return self.branch.message

    def run(self) -> Branch:
        """Exhaust the iterator and return the branch."""
        for _ in self:
            pass
        return self.branch

    # --- setup -------------------------------------------------------------
    def _build_tests(self, events, test_functions):
        ctx, s = self._ctx, self.settings
        tests = []
        for name in ctx.fold_monitors:
            def fold_value(state, ref, _name=name):
                return float(ctx.grad(_name, state.u) @ state.t)
            tests.append(_Test(f"FP:{name}", "fold", "FP", fold_value, needs_tangent=True))
        if s.detect_branch_points:
            def bp_value(state, ref):
                return state.det_sign * math.exp(min(state.det_log - ref.det_log, 700.0))
            tests.append(_Test("BP", "branch_point", "BP", bp_value, needs_tangent=True))
        for ev in events:
            if ev.monitor not in ctx.monitors:
                raise InputError(f"event '{ev.label}' refers to unknown monitor '{ev.monitor}' of problem "
                                 f"'{self.problem.name}'; known monitors: {list(ctx.monitors)}")
            def ev_value(state, ref, _ev=ev):
                return state.monitors[_ev.monitor] - _ev.value
            tests.append(_Test(ev.label, "event", ev.label, ev_value, terminal=ev.terminal))
        for tf in test_functions:
            def tf_value(state, ref, _tf=tf):
                return float(_tf.fun(_provisional_point(state)))
            tests.append(_Test(tf.label, "test", tf.label, tf_value, terminal=tf.terminal, validate=tf.validate,
                               needs_tangent=tf.uses_tangent))
        for name, (lo, hi) in s.bounds.items():
            if math.isfinite(lo):
                t = _Test(f"EP:{name}<{lo:g}", "terminal", "EP",
                          lambda state, ref, _n=name, _lo=lo: state.monitors[_n] - _lo, terminal=True, boundary=True)
                t.monitor = name
                tests.append(t)
            if math.isfinite(hi):
                t = _Test(f"EP:{name}>{hi:g}", "terminal", "EP",
                          lambda state, ref, _n=name, _hi=hi: _hi - state.monitors[_n], terminal=True, boundary=True)
                t.monitor = name
                tests.append(t)
        keys = [t.key for t in tests]
        dup = sorted({k for k in keys if keys.count(k) > 1})
        if dup:
            raise InputError(f"duplicate event/test function label(s) {dup}; give every event a unique label")
        return tests

    def _initial_state(self, u0, tangent0):
        ctx, s = self._ctx, self.settings
        rng = np.random.default_rng(20240607)
        messages = []
        res = None
        if ctx.primary is not None:
            m = ctx.monitors[ctx.primary]
            target = float(m.fun(u0))
            fun, jac = ctx.system(lambda u: float(m.fun(u)) - target, lambda u: ctx.grad(ctx.primary, u))
            res = ctx.newton(fun, jac, u0)
            if not res.converged:
                messages.append(f"with '{ctx.primary}' fixed: {res.message}")
                res = None
        if res is None:
            # fall back to the hyperplane through u0 orthogonal to the local tangent
            try:
                c = rng.standard_normal(ctx.N)
                t_star, _, _ = ctx.tangent(u0, c / np.linalg.norm(c))
                fun, jac = ctx.system(lambda u: float(t_star @ (u - u0)), lambda u: t_star)
                res = ctx.newton(fun, jac, u0)
                if not res.converged:
                    messages.append(f"on the tangent hyperplane: {res.message}")
                    res = None
            except np.linalg.LinAlgError as exc:
                messages.append(f"augmented Jacobian singular at u0 ({exc})")
        if res is None:
            raise ConvergenceError(f"initial correction of u0 failed for problem '{self.problem.name}' "
                                   f"({'; '.join(messages)}); start closer to a solution or raise newton_max_iter")
        u = res.x

        state = None
        if tangent0 is not None:
            c = np.array(tangent0, dtype=float).ravel()
            if c.size != ctx.N or not np.all(np.isfinite(c)) or not np.linalg.norm(c) > 0:
                raise InputError(f"tangent0 must be a non-zero finite vector of length {ctx.N}")
            c = c / np.linalg.norm(c)
            try:
                state = ctx.state(u, c, res.iterations)
            except np.linalg.LinAlgError as exc:
                raise ConvergenceError(f"cannot compute the tangent at the starting point of '{self.problem.name}' "
                                       f"({exc}); the augmented Jacobian is singular there, start elsewhere") from None
            return state
        if ctx.primary is not None:
            g = ctx.grad(ctx.primary, u)
            if np.linalg.norm(g) > 0:
                try:
                    state = ctx.state(u, g / np.linalg.norm(g), res.iterations)
                except np.linalg.LinAlgError:
                    state = None
        if state is None:
            c = rng.standard_normal(ctx.N)
            try:
                state = ctx.state(u, c / np.linalg.norm(c), res.iterations)
            except np.linalg.LinAlgError as exc:
                raise ConvergenceError(f"cannot compute the tangent at the starting point of '{self.problem.name}' "
                                       f"({exc}); it may be a branch point: start elsewhere or pass tangent0") from None
        # orientation
        if ctx.primary is not None:
            along = float(ctx.grad(ctx.primary, u) @ state.t)
        else:
            along = float(state.t[-1])
        if along * ctx.direction < 0:
            state.t = -state.t
            state.det_sign = -state.det_sign
        return state

    # --- main loop -----------------------------------------------------------
    def _test_values(self, state):
        state.tests = {t.key: t.value(state, state) for t in self._tests}

    def _attempt(self, a, ds):
        """One predictor-corrector step of length ds; returns (state | None, reason)."""
        ctx, alg = self._ctx, self.algorithm
        pred = alg.predict(ctx, a.u, a.t, ds)
        if pred is None:
            return None, "predictor undefined (direction monitor does not change along the tangent)"
        cf, cg = alg.constraint(ctx, a.u, a.t, ds)
        fun, jac = ctx.system(cf, cg)
        res = ctx.newton(fun, jac, pred)
        if not res.converged:
            return None, f"corrector: {res.message}"
        try:
            b = ctx.state(res.x, a.t, res.iterations, lu=ctx.reusable(res, cg, a.t))
        except np.linalg.LinAlgError as exc:
            return None, f"tangent: {exc}"
        return b, ""

    def _solve_at(self, a, h, sigma, known):
        """Point of the step from ``a`` at step parameter ``sigma`` in [0, h].

        ``known`` lists ``(sigma_k, state_k)`` already on this step (at least
        both ends).  The initial guess is the tangent predictor from the
        nearest known point, scaled to satisfy the linearised step constraint:
        its error shrinks quadratically as the bracket closes, which keeps
        Newton on this branch near a branch point (where the hyperplane also
        cuts the crossing branch close by).
        """
        for s_k, st_k in known:
            if sigma == s_k:
                return st_k
        ctx = self._ctx
        cf, cg = self.algorithm.constraint(ctx, a.u, a.t, sigma)
        fun, jac = ctx.system(cf, cg)
        s_k, st_k = min((k for k in known if k[1].t is not None), key=lambda item: abs(item[0] - sigma))
        rate = float(np.asarray(cg(st_k.u), dtype=float) @ st_k.t)
        guesses = []
        if rate != 0.0 and math.isfinite(rate):
            tau = -cf(st_k.u) / rate  # arclength from the nearest known point
            guesses.append((st_k.u + tau * st_k.t, abs(tau)))
        (s_lo, lo), (s_hi, hi) = known[0], known[1]
        guesses.append((lo.u + ((sigma - s_lo) / (s_hi - s_lo)) * (hi.u - lo.u), None))  # chord of the step
        for guess, dist in guesses:
            res = ctx.newton(fun, jac, guess)
            if not res.converged:
                continue
            x, extra, lu = self._polish(fun, jac, res.x)
            if dist is not None and np.linalg.norm(x - guess) > 0.3 * dist + 1e-12 * (1.0 + np.linalg.norm(x)):
                # converged far from the tangent predictor: most likely onto a crossing branch
                return None
            break
        else:
            return None
        if lu is not None and not np.array_equal(np.asarray(cg(x), dtype=float), np.asarray(a.t, dtype=float)):
            lu = None  # the step's border row is not the tangent system's
        try:
            st = ctx.state(x, a.t, res.iterations + extra, lu=lu)
        except np.linalg.LinAlgError:
            return None
        if float(st.t @ st_k.t) < math.cos(self.settings.max_angle):
            return None  # tangent turned more than a whole step may: a crossing branch
        return st

    def _polish(self, fun, jac, x, max_extra=4):
        """Extra Newton steps until the step itself is negligible; returns (x, steps, lu).

        Near a branch point the residual is quadratically small in the distance
        to the solution set, so a small residual alone does not pin down the
        point; the location needs the Newton *step* to be small as well.  ``lu`` is the
        factorization of the system's Jacobian at a round-off distance from the returned x
        (where the last step was negligible, or x itself), or None.
        """
        tol = self._ctx.settings.newton_tol
        for k in range(max_extra):
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", sla.LinAlgWarning)
                    dx, lu = _lu_solve(jac(x), -fun(x))
            except (np.linalg.LinAlgError, ValueError):
                return x, k, None
            x_new = x + dx
            if not np.max(np.abs(fun(x_new))) <= tol:
                return x, k, lu  # evaluated at x itself
            x = x_new
            if np.max(np.abs(dx)) <= 1e-13 * (1.0 + np.max(np.abs(x))):
                return x, k + 1, lu
        return x, max_extra, None

    def _locate(self, test, a, b, h):
        """Zero of ``test`` on the step a -> b; returns (sigma, state, located).

        Illinois regula falsi on ``sigma in [0, h]``: the interpolation uses
        weights that are halved when the same end is kept twice; bisection is
        used when the interpolant leaves the bracket or the bracket failed to
        halve within three iterations.
        """
        s = self.settings
        g = lambda st: test.value(st, a)  # noqa: E731
        if test.needs_tangent:
            solve = self._solve_at
        else:  # chord iterations from the factorization at the step's end, no tangents
            chord = {"lu": self._chord_factorization(a, b, h)}
            solve = lambda a_, h_, sig_, known_: self._solve_at_chord(a_, h_, sig_, known_, chord)  # noqa: E731
        lo, hi = 0.0, h
        glo, ghi = g(a), g(b)
        slo, shi = a, b
        if glo == 0.0:
            return 0.0, a, True
        if ghi == 0.0:
            return h, b, True
        wlo, whi = glo, ghi  # Illinois weights
        known = [(0.0, a), (h, b)]
        tol_g = s.event_tol * max(abs(glo), abs(ghi))
        tol_s = s.event_tol * h
        side = 0
        widths = [hi - lo]
        for _ in range(s.event_max_iter):
            width = hi - lo
            if width <= tol_s:
                break
            sig = (lo * whi - hi * wlo) / (whi - wlo) if whi != wlo else 0.5 * (lo + hi)
            if len(widths) > 3 and widths[-1] > 0.5 * widths[-4]:
                sig = 0.5 * (lo + hi)
            if not lo < sig < hi:
                sig = 0.5 * (lo + hi)
            st = solve(a, h, sig, known)
            if st is None:
                # e.g. a singular tangent system exactly at a branch point: try other interior points
                for frac in (0.5, 0.25, 0.75):
                    sig = lo + frac * width
                    st = solve(a, h, sig, known)
                    if st is not None:
                        break
            if st is None:
                break
            known.append((sig, st))
            gs = g(st)
            if not math.isfinite(gs):
                break
            if abs(gs) <= tol_g:
                return self._complete(sig, st, a, True)
            if (gs > 0) == (ghi > 0):
                hi, ghi, whi, shi = sig, gs, gs, st
                if side == 1:
                    wlo *= 0.5
                side = 1
            else:
                lo, glo, wlo, slo = sig, gs, gs, st
                if side == -1:
                    whi *= 0.5
                side = -1
            widths.append(hi - lo)
        located = hi - lo <= tol_s
        if abs(glo) <= abs(ghi):
            return self._complete(lo, slo, a, located)
        return self._complete(hi, shi, a, located)

    def _complete(self, sigma, st, a, located):
        """(sigma, state, located) with the state's tangent and all its test values (a trial
        point of a location carries only what the located test needed)."""
        if st.t is None:
            try:
                st = self._ctx.state(st.u, a.t, st.iterations)
            except np.linalg.LinAlgError:  # singular exactly there: keep the step's orientation
                st.t, st.det_sign, st.det_log, located = np.array(a.t), a.det_sign, a.det_log, False
        if len(st.tests) < len(self._tests):
            self._test_values(st)
        return sigma, st, located

    def _chord_factorization(self, a, b, h):
        """A factorization of the Jacobian of the step's system near its end b: the one of b's
        tangent when that system is the step's own ([A(b); t_a^T] for pseudo-arclength)."""
        cf, cg = self.algorithm.constraint(self._ctx, a.u, a.t, h)
        row = np.asarray(cg(b.u), dtype=float)
        if b.lu is not None and b.border is not None and np.array_equal(b.border, row):
            return b.lu
        fun, jac = self._ctx.system(cf, cg)
        try:
            return factorize(jac(b.u))
        except (np.linalg.LinAlgError, ValueError):
            return None

    def _solve_at_chord(self, a, h, sigma, known, chord):
        """Point of the step at ``sigma`` without its tangent (for test functions that do not
        read it): chord iterations with the factorization in ``chord`` (refreshed at the
        current iterate when they contract slowly), from the interpolation between the known
        points that bracket ``sigma``; the full Newton of :meth:`_solve_at` if they fail."""
        for s_k, st_k in known:
            if sigma == s_k:
                return st_k
        ctx, tol = self._ctx, self.settings.newton_tol
        cf, cg = self.algorithm.constraint(ctx, a.u, a.t, sigma)
        fun, jac = ctx.system(cf, cg)
        s_lo, lo = max((k for k in known if k[0] < sigma), key=lambda k: k[0])
        s_hi, hi = min((k for k in known if k[0] > sigma), key=lambda k: k[0])
        x = lo.u + ((sigma - s_lo) / (s_hi - s_lo)) * (hi.u - lo.u)
        r = fun(x)
        rn = float(np.max(np.abs(r)))
        refreshed = False
        ok = False
        its = 0
        for its in range(1, 31):
            lu = chord["lu"]
            if lu is None or not math.isfinite(rn):
                break
            dx = lu.solve(-r)
            x = x + dx
            r = fun(x)
            rn_new = float(np.max(np.abs(r)))
            if not math.isfinite(rn_new):
                break
            small = float(np.max(np.abs(dx))) <= 1e-13 * (1.0 + float(np.max(np.abs(x))))
            if rn_new <= tol and (small or rn_new >= 0.5 * rn):
                ok = True
                break
            if rn_new > 0.3 * rn and rn_new > tol:
                if refreshed and rn_new > rn:
                    break
                try:  # slow contraction: a new factorization here (later trial points are closer)
                    chord["lu"] = factorize(jac(x))
                    refreshed = True
                except (np.linalg.LinAlgError, ValueError):
                    break
            rn = rn_new
        if not ok:
            return self._solve_at(a, h, sigma, known)
        st = _State(u=x, t=None, det_sign=0, det_log=math.nan, monitors=ctx.monitor_values(x), iterations=its)
        return st

    def _detect(self, a, b, h):
        found = []
        for test in self._tests:
            ga, gb = a.tests[test.key], b.tests[test.key]
            tol = self.settings.event_tol
            if not test.boundary and math.isfinite(ga) and math.isfinite(gb):
                if abs(ga) <= tol * abs(gb):
                    continue  # the zero sits at the previous point (recorded there, or the start point)
            if not test.boundary and abs(gb) <= tol * abs(ga):
                sigma, st, located = h, b, True  # the step landed on the zero
            elif test.crossed(ga, gb):
                sigma, st, located = self._locate(test, a, b, h)
            else:
                continue
            if test.validate is not None and not test.validate(_provisional_point(st)):
                continue
            found.append((sigma, st, test, located))
        found.sort(key=lambda item: item[0])
        for i, item in enumerate(found):
            if item[2].terminal:
                return found[: i + 1]
        return found

    def _hidden_crossing(self, a, h, found):
        """A test may change sign twice on one step (same sign at both ends), e.g. a fold of the
        branch and, just after it, another event whose point is also a fold of the problem's
        branch (a grazing where a segment's duration vanishes: README soft stop at A = 0.3 N, the
        branch folds at T = 4.989902 and comes back down to the grazing at 4.988180, both in one
        step).  At the first point located on the step, every test not found on the step that
        vanishes there too (at the rounding level) or has the sign opposite to the one at the
        step's start may hide a zero before it.  Its sign is read at points on the branch a
        fraction ``COINCIDE_PROBES`` of the step's parameter back from the located point (from the
        chord of the step; the tangent oriented towards the located point); at the first where it differs from the
        sign at the start, ``(sigma, state)`` of that point is returned: the step is cut there, the
        hidden zero is located on the shorter step and the located point found on a later one.
        None if no test hides a zero."""
        if not found:
            return None
        s_k, st_k, _, _ = min(found, key=lambda item: item[0])
        if not 0.0 < s_k < h:
            return None
        keys = {t_.key for _, _, t_, _ in found}
        hidden = []
        for test in self._tests:
            ga, gk = a.tests.get(test.key, math.nan), st_k.tests.get(test.key, math.nan)
            if test.key in keys or test.boundary or not (math.isfinite(ga) and math.isfinite(gk)) or ga == 0.0:
                continue
            if abs(gk) <= COINCIDE_REL * abs(ga) or test.crossed(ga, gk):
                hidden.append(test)
        if not hidden:
            return None
        ctx = self._ctx
        for frac in COINCIDE_PROBES:
            sigma = (1.0 - frac) * s_k
            cf, cg = self.algorithm.constraint(ctx, a.u, a.t, sigma)
            fun, jac = ctx.system(cf, cg)
            res = ctx.newton(fun, jac, a.u + (1.0 - frac) * (st_k.u - a.u))  # the chord of the step
            if not res.converged:
                continue
            try:  # oriented towards the located point (the branch may have turned by more than a right angle)
                st = ctx.state(res.x, st_k.u - res.x, res.iterations)
            except np.linalg.LinAlgError:
                continue
            self._test_values(st)
            if any(test.crossed(a.tests[test.key], st.tests[test.key]) for test in hidden):
                return sigma, st
        return None

    def _record(self, state, *, step, ds, label=None, kind=None, name=None, located=True):
        """Append a point to the branch and run the hooks; returns (point, action)."""
        index = len(self.branch.points)
        pt = ContinuationPoint(index=index, step=step, u=np.array(state.u), tangent=np.array(state.t),
                               monitors=dict(state.monitors), ds=float(ds), newton_iterations=state.iterations,
                               label=label, kind=kind, tests=dict(state.tests))
        self.branch.points.append(pt)
        if label is not None:
            self.branch.special_points.append(SpecialPoint(kind=kind, label=label, name=name, index=index, step=step,
                                                           u=pt.u, monitors=pt.monitors, located=located, point=pt))
        action = HookAction.CONTINUE
        for hook in self._hooks:
            act = _hook_action(hook(pt))
            if act is not HookAction.CONTINUE:
                action = act
                break
        return pt, action

    def _finish(self, status, message, point=None):
        self.branch.status = status
        self.branch.message = message
        if status == STATUS_RESTART:
            self.branch.restart_point = point

    def _hook_finish(self, action, pt):
        where = f"point {pt.index}" + (f" ({pt.label})" if pt.label else "")
        if action is HookAction.RESTART:
            self._finish(STATUS_RESTART, f"restart requested by a point hook at {where}", pt)
        else:
            self._finish(STATUS_STOPPED, f"stopped by a point hook at {where}")

    def _generate(self):
        s, ctx = self.settings, self._ctx
        a = self._start
        self._test_values(a)
        pt, action = self._record(a, step=0, ds=0.0)
        yield pt
        if action is not HookAction.CONTINUE:
            self._hook_finish(action, pt)
            return
        ds = s.ds
        cos_max = math.cos(s.max_angle)
        step = 0
        while step < s.max_steps:
            while True:
                b, reason = self._attempt(a, ds)
                at_min = ds <= s.ds_min * (1.0 + 1e-12)
                if b is not None:
                    cosang = float(np.clip(a.t @ b.t, -1.0, 1.0))
                    if cosang < cos_max and not at_min:
                        reason = f"angle {math.acos(cosang):.3g} rad between tangents exceeds max_angle={s.max_angle}"
                        b = None
                if b is not None:
                    break
                if at_min:
                    m = a.monitors
                    where = ", ".join(f"{k}={v:.6g}" for k, v in m.items()) or f"|u|={np.linalg.norm(a.u):.6g}"
                    self._finish(STATUS_STEP_TOO_SMALL,
                                 f"step size fell below ds_min={s.ds_min:g} after step {step} at {where} "
                                 f"(last failure: {reason}); {len(self.branch.points)} points kept; "
                                 f"reduce ds_min or newton_tol, or check the Jacobian")
                    return
                ds = max(ds * s.step_shrink, s.ds_min)
            step += 1
            self._test_values(b)
            found = self._detect(a, b, ds)
            cut = self._hidden_crossing(a, ds, found)
            if cut is not None:  # the step crossed a zero hidden behind the first located point
                ds, b = cut
                found = self._detect(a, b, ds)
            for sigma, st, test, located in found:
                pt, action = self._record(st, step=step, ds=sigma, label=test.label, kind=test.kind,
                                          name=test.key, located=located)
                yield pt
                if action is not HookAction.CONTINUE:
                    self._hook_finish(action, pt)
                    return
                if test.terminal:
                    if test.kind == "terminal":
                        self._finish(STATUS_BOUNDS, f"monitor '{test.monitor}' reached the bound of "
                                     f"{s.bounds[test.monitor]} at {st.monitors[test.monitor]:.12g} (EP, step {step})")
                    else:
                        self._finish(STATUS_TERMINAL_EVENT, f"terminal event '{test.label}' reached at step {step}")
                    return
            pt, action = self._record(b, step=step, ds=ds)
            yield pt
            if action is not HookAction.CONTINUE:
                self._hook_finish(action, pt)
                return
            if b.iterations <= s.fast_iterations:
                ds = min(ds * s.step_grow, s.ds_max)
            a = b
        self._finish(STATUS_MAX_STEPS, f"reached max_steps={s.max_steps}")


def iterate(problem: ContinuationProblem, algorithm, settings: ContinuationSettings, u0, *,
            active: Sequence[str] | Mapping[str, float] | None = None, tangent0=None,
            events: Iterable[Event] = (), test_functions: Iterable[TestFunction] = (),
            callback: Callable[[ContinuationPoint], Any] | None = None) -> ContinuationRun:
    """Start a run and return an iterator over its :class:`ContinuationPoint` s.

    ``active`` lists the monitors held fixed (a dict ``{name: value}`` also
    sets their values; a list keeps their values at ``u0``).  ``tangent0``
    orients the initial tangent (default: ``settings.direction`` along the
    direction monitor).  ``events``/``test_functions`` add to the problem's;
    ``callback`` is called after the problem's ``point_hooks``.  After the
    iterator is exhausted, ``run.branch`` holds the complete :class:`Branch`.
    """
    return ContinuationRun(problem, algorithm, settings, u0, active=active, tangent0=tangent0,
                           events=events, test_functions=test_functions, callback=callback)


def continuation(problem: ContinuationProblem, algorithm, settings: ContinuationSettings, u0, *,
                 active: Sequence[str] | Mapping[str, float] | None = None, tangent0=None,
                 events: Iterable[Event] = (), test_functions: Iterable[TestFunction] = (),
                 callback: Callable[[ContinuationPoint], Any] | None = None) -> Branch:
    """Trace a branch from ``u0`` and return it (arguments as in :func:`iterate`).

    Numerical failures during the run do not raise: they end the run with a
    status code (``branch.status``, ``branch.message``; use
    ``branch.raise_for_status()`` to turn them into :class:`ConvergenceError`).
    Bad inputs raise :class:`InputError`; a failed initial correction raises
    :class:`ConvergenceError`.
    """
    return iterate(problem, algorithm, settings, u0, active=active, tangent0=tangent0, events=events,
                   test_functions=test_functions, callback=callback).run()
