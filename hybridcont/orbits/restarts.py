"""Restarts at mode-sequence changes: a located change in, a new signature and its first point out.

When continuation of one signature locates a change (a test of :class:`~hybridcont.orbits.labels.Change`
changes sign: a grazing, a duration reaching zero, a zero-duration visit that starts to last),
:func:`restart` finds how the branch goes on.  Its input is a :class:`LocatedChange` (the old
signature's problem, the located point with its tangent along the direction of travel, the change)
and the :class:`BranchMemory` of the branch so far; its output is one of

* :class:`Restart` - the new signature's BVP, its first point (converged just beyond the change)
  and the tangent that continues the branch in the direction of travel;
* :class:`Joins` - the continuation beyond the change runs along points the branch computed
  before (an earlier piece, or the other direction from the start): the branch is closed;
* :class:`FalseAlarm` - beyond the point the mode sequence is unchanged: go on with the old
  signature from a point just beyond (the test that fired is muted near that point); taken once
  per sequence and test at a point, and never where the old sequence beyond the point runs back
  along the points just computed (its branch folds at the change: the other candidates decide);
* :class:`Refusal` - nothing works: a message naming the parameter value, every signature tried
  and why each was refused.

**Candidates**, in this order (the first acceptable one wins):

1. the mode sequence read from a short simulation from points beyond the change on the old branch
   (arclength ``restart_step * 10^j``, j = 0..4) and - where the branch turns back there - from
   the located state with the parameters moved to the other side;
2. where the test that fired is on its invalid side beyond the point (a *corner*: two events
   coincide and the simulated order of the events is decided by the simulation's transient), the
   sequences one local change away (:mod:`hybridcont.orbits.neighbours`: two events swapped, a
   vanishing segment turned into a zero-duration visit, a visit into a short segment);
3. at a codimension-two point of the hybrid structure (other validity tests are zero at the
   located point too), every composition of the local changes of the coinciding events: the
   sequences consistent with their local ordering.

**Acceptance.**  A candidate must converge, continue the old orbit (monitors and parameters close
to their values at the change), be a valid hybrid orbit with a margin, and, once oriented, move
on in the direction of travel: its orientation is chosen by a trial step each way (the way on
which it stays valid wins; ties go to the way whose motion - measured on the main parameter, the
monitors and the state at the Poincare section, a representation that does not depend on the
signature - agrees with the motion that brought the branch to the change; on a curve, several
free parameters and monitors held fixed (``LocatedChange.held``), the trial steps go along the
curve's full tangent, extra parameters included, with the held monitors at their values, and a
tie goes to the main parameter's direction of travel).  A candidate is
refused if that trial step runs back along the points just computed (the angle between its
motion and the nearest stretch of the branch is small, that stretch is the piece that led here
and has the candidate's signature, or it is an earlier piece of that signature travelled
against the way the branch went along it: a turn-back), if it returns to a signature already left at this point, or if it was already
taken from this point and the branch came back to the same change (so a branch can neither turn
back nor loop).  If the nearest stretch belongs to an earlier piece of the same signature (or
the other direction) and the trial step goes the way the branch went along it, the branch has
come round to points it computed before: :class:`Joins`.
Close to points of another signature is no re-trace (near a grazing two sequences' orbits are
tangent to each other, yet different orbits).
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import ConvergenceError
from ..simulation.simulator import SimulationOptions, SteadyState, simulate
from ..status import Status
from .bvp import HybridOrbitBVP, exit_chain, signature_from_steady
from .labels import Change
from .sequences import exit_index, projection_function
from .signature import GR_TOL, SignatureProblem

__all__ = ["LocatedChange", "BranchMemory", "Restart", "Joins", "FalseAlarm", "Refusal", "restart", "forcing_periods",
           "one_period", "step_beyond", "orbit_coordinates", "signature_change", "held_sensitivity"]

_FACTORS = (1.0, 10.0, 100.0, 1e3, 1e4)
RETRACE_SIN = 0.2  # a trial step within ~11.5 degrees of the branch so far runs back along it


# --------------------------------------------------------------------------
# data passed in and out
# --------------------------------------------------------------------------
@dataclass
class LocatedChange:
    """A located mode-sequence change: ``point`` (a core ContinuationPoint of ``sp``'s problem,
    its tangent along the direction of travel), the ``change`` that fired, the orbit settings,
    the problem's monitor builder and the forcing periods ``period_k`` of the orbit."""

    problem: object
    sp: SignatureProblem
    point: object
    change: Change
    orbit_settings: object
    period_k: int = 1
    monitors_fn: object = None
    travel: np.ndarray | None = None  # motion (orbit coordinates) that brought the branch here
    previous: object = None  # the point of the branch before the located one (its test values)
    held: dict | None = None  # on a curve: the monitors held fixed and their values

    @property
    def param(self) -> float:
        return float(self.point.u[-self.sp.nf])


@dataclass
class Restart:
    bvp: HybridOrbitBVP
    U: np.ndarray
    p: np.ndarray
    tangent: np.ndarray | None
    k_new: int
    how: str
    tried: list = field(default_factory=list)


@dataclass
class Joins:
    """The continuation beyond the change runs along points the branch computed before (an
    earlier piece, or the other direction): the branch is closed there."""

    bvp: HybridOrbitBVP
    U: np.ndarray
    p: np.ndarray
    piece: int
    how: str
    tried: list = field(default_factory=list)


@dataclass
class FalseAlarm:
    U: np.ndarray
    p: np.ndarray
    tried: list = field(default_factory=list)


@dataclass
class Refusal:
    message: str
    tried: list = field(default_factory=list)
    status: Status = Status.NO_CONTINUATION


# --------------------------------------------------------------------------
# orbit coordinates independent of the signature, and what a branch remembers
# --------------------------------------------------------------------------
def orbit_coordinates(bvp, U, p, monitors: dict, system=None) -> np.ndarray:
    """A point of the branch in coordinates that do not depend on the signature: the monitors
    (the free parameters among them; sorted by name) and the periodic coordinates of the state at
    the start of the orbit (just after the Poincare section)."""
    system = system or bvp.system
    keys = sorted(k for k in monitors if k not in ("fold", "pd") and not k.startswith("graze:"))
    x0 = bvp.unpack(U)[0][0][0]
    return np.concatenate([[float(monitors[k]) for k in keys], np.asarray(x0, float)[system.periodic_mask]])


def _monitors_of(bvp, U, p, sp):
    """The monitors as the core reports them: the free parameters (display units) and the
    problem's orbit monitors (a monitor named like a free parameter is the parameter)."""
    mons = dict(bvp.monitor_values(U, p))
    mons.update({q: float(p[i] / f) for q, i, f in zip(sp.params, sp.ips, sp.factors)})
    return mons


class BranchMemory:
    """What a branch has computed: its points in orbit coordinates (a polyline, for the re-trace
    test) with the piece each belongs to, and the changes handled at each location with the
    options taken there (per direction of the branch)."""

    def __init__(self):
        self.points = []  # orbit coordinates of every recorded point, in order of computation
        self.pieces = []  # piece number of every point
        self.breaks = set()  # indices i where points[i-1] -> points[i] is not a stretch of branch
        self.sites = []  # [coordinates, parameter, half, signatures left, options taken]
        self.piece = 0  # the piece being traced (a new one after every restart with a new signature)
        self.half = 0  # the direction being traced
        self.signature_of = {}  # piece -> its signature (tuple)
        self.half_of = {0: 0}  # piece -> the direction it was traced in

    # ---- points ---------------------------------------------------------------
    def add(self, e, *, new_stretch=False):
        if new_stretch and self.points:
            self.breaks.add(len(self.points))
        self.points.append(np.asarray(e, float))
        self.pieces.append(self.piece)

    def new_piece(self, *, half=None, signature=None):
        self.piece += 1
        if half is not None:
            self.half = half
        self.half_of[self.piece] = self.half
        if signature is not None:
            self.signature_of[self.piece] = tuple(signature)

    def set_signature(self, signature):
        """The signature of the piece being traced (set when a piece starts)."""
        self.signature_of.setdefault(self.piece, tuple(signature))

    def scale(self, extra=()) -> np.ndarray:
        """Per coordinate: its spread over the branch, at least 1e-6 of its size (a coordinate
        that does not move along the branch, e.g. the period of a forced orbit, only carries
        noise and must not weigh in distances)."""
        pts = list(self.points) + [np.asarray(x, float) for x in extra]
        A = np.array(pts)
        spread = np.ptp(A, axis=0) if len(A) > 1 else np.zeros(A.shape[1])
        return np.maximum(spread, 1e-6 * (1.0 + np.max(np.abs(A), axis=0)))

    def distance(self, a, b, s=None) -> float:
        s = self.scale((a, b)) if s is None else s
        return float(np.linalg.norm((np.asarray(a) - np.asarray(b)) / s))

    def _segments(self, keep):
        """Indices i of the stretches points[i-1] -> points[i] for which keep(i) holds."""
        return [i for i in range(1, len(self.points)) if i not in self.breaks and keep(i)]

    def nearest(self, e, extra, idx):
        """(distance, stretch index) of the stretch of ``idx`` nearest to the point ``e``, all in
        scaled coordinates (scale from the branch and the points ``extra``); (inf, None) if none."""
        if not idx:
            return math.inf, None
        s = self.scale(extra)
        A = np.array(self.points) / s
        P = np.asarray(e, float) / s
        a, b = A[np.array(idx) - 1], A[np.array(idx)]
        ab = b - a
        L2 = np.einsum("ij,ij->i", ab, ab)
        t = np.clip(np.einsum("ij,ij->i", P - a, ab) / np.where(L2 > 0, L2, 1.0), 0.0, 1.0)
        d = np.linalg.norm(P - (a + t[:, None] * ab), axis=1)
        k = int(np.argmin(d))
        return float(d[k]), idx[k]

    def step_length(self, a, b, extra=()):
        s = self.scale((a, b) + tuple(extra))
        return float(np.linalg.norm((np.asarray(a, float) - np.asarray(b, float)) / s))

    def retraces(self, probe, origin):
        """The piece whose points the step origin -> probe runs back along (the distance from
        probe to the polyline of computed points is small against the step), or None."""
        return self.retrace(probe, origin)[0]

    def retrace(self, probe, origin):
        """``(piece, same_direction)`` for the stretch the step origin -> probe runs along (see
        :meth:`retraces`; ``(None, False)`` if none): ``same_direction`` tells whether the step
        goes the way the branch went along that stretch (:meth:`along`)."""
        step = self.step_length(probe, origin)
        if len(self.points) < 2 or not step > 0:
            return None, False
        d, i = self.nearest(probe, (probe, origin), self._segments(lambda i: True))
        if i is None or not d < RETRACE_SIN * step:
            return None, False
        return self.pieces[i], self.along(i, np.asarray(probe, float) - np.asarray(origin, float), (probe, origin))

    def along(self, i, motion, extra=()) -> bool:
        """True if ``motion`` (in the direction being traced) goes the way the branch went along
        stretch ``i``: the way it was computed, reversed for a stretch of the other direction
        from the start (both directions travel away from the start, so they meet head-on)."""
        s = self.scale(extra)
        v = float(((self.points[i] - self.points[i - 1]) / s) @ (np.asarray(motion, float) / s))
        return v * (1.0 if self.half_of.get(self.pieces[i], 0) == self.half else -1.0) > 0

    def runs_into(self, e, prev) -> int | None:
        """The earlier piece (of the signature being traced, not the current piece) on whose
        computed stretch the step prev -> e has landed, or None: a branch that reaches points
        it computed before is closed there."""
        sig = self.signature_of.get(self.piece)
        if sig is None:
            return None
        idx = self._segments(lambda i: self.pieces[i] != self.piece and self.pieces[i - 1] == self.pieces[i]
                             and self.signature_of.get(self.pieces[i]) == sig)
        d, i = self.nearest(e, (e, prev), idx)
        if i is None or not d < min(0.05 * self.step_length(e, prev), 1e-6):
            return None
        # closed only when travelling along that stretch the way the branch went there
        return self.pieces[i] if self.along(i, np.asarray(e, float) - np.asarray(prev, float), (e, prev)) else None

    def on_first_stretch(self, e, prev) -> bool:
        """True if the step prev -> e has come back onto the branch's first stretch (its start)."""
        if len(self.points) < 4:
            return False
        d, _ = self.nearest(e, (e, prev), [1])
        return d < 0.2 * max(self.step_length(e, prev), 1e-12)

    # ---- changes ----------------------------------------------------------------
    def site(self, e, q):
        """The record of the change location at orbit coordinates ``e`` (parameter ``q``) in the
        direction being traced, created if new: ``[e, q, half, signatures left, options taken]``."""
        for rec in self.sites:
            if rec[2] == self.half and abs(rec[1] - q) <= 1e-7 * (1.0 + abs(q)) and self.distance(rec[0], e) <= 1e-5:
                return rec
        rec = [np.asarray(e, float), float(q), self.half, set(), set()]
        self.sites.append(rec)
        return rec


# --------------------------------------------------------------------------
# simulation helpers
# --------------------------------------------------------------------------
def forcing_periods(system, signature):
    """Number of forcing periods of an orbit of ``signature``: how often its transitions pass
    the Poincare section (0 if the system has none)."""
    if system.poincare is None:
        return 0
    return sum(1 for sg in signature for m, k in exit_chain(system, sg)
               if system.mode(m).exits[k].name == system.poincare)


def one_period(problem, pvec, z0, mode0, k=1):
    """Simulate 2k Poincare periods from z0 and return a SteadyState-like record of the
    last k: their start is a real section crossing, so the mode sequence read from them
    starts correctly even when an event moved across the section."""
    res = simulate(problem.system, pvec, z0, periods=2 * k, mode0=mode0,
                   options=SimulationOptions(max_period=1, steady_tol=1e300))
    i0 = int(res.poincare_seg[k - 1])
    i1 = int(res.poincare_seg[2 * k - 1])
    segs = res.segments[i0:i1]  # the transitions right after the last section belong to the next period
    fake = SteadyState(k, 0.0, res.poincare_t[k - 1], res.t_final, segs, res.poincare_z[k - 1].copy(), res.z_final)
    return res, fake


def pack_simulated(problem, bvp, res, fake, p):
    """Initial guess of ``bvp`` from the simulated segments of ``fake`` (drift coordinates
    anchored at the first state)."""
    parts = []
    segs = [s for s in fake.segments if s.duration > 0]
    for c, seg in zip(bvp.colls, segs):
        tau = c.basis_times()
        Z = np.empty((len(tau), problem.system.n))
        inner = (tau > 0) & (tau < 1)
        Z[inner] = res.sample(seg.t0 + tau[inner] * seg.duration)[0]  # dense output of the run
        Z[tau <= 0], Z[tau >= 1] = seg.z0, seg.z1  # the segment's own end states (an event at each end)
        parts.append((Z, seg.duration))
    drift = ~problem.system.periodic_mask
    off = parts[0][0][0].copy()
    return bvp.pack([(Z - np.where(drift, off, 0.0)[None, :], T) for Z, T in parts])


def _held_rows(cp, held):
    """(monitor, value) of the monitors ``held`` fixed on a curve (none on a branch)."""
    mons = {m.name: m for m in cp.monitors}
    return [(mons[k], float(v)) for k, v in (held or {}).items()]


def step_beyond(sp, cp, pt, delta, held=None, *, guess=None, strict=False):
    """Solve the old BVP at arclength ``delta`` beyond point ``pt`` along its tangent (on a curve
    with the ``held`` monitors at their values), from ``guess`` (default: the linear predictor).
    Returns ``(u, tangent)``; where Newton fails, u is the predictor (None if ``strict``)."""
    from ..core.newton import newton

    t = np.asarray(pt.tangent, float)
    u0 = np.asarray(pt.u, float)
    rows = _held_rows(cp, held)

    def fun(u):
        return np.concatenate([cp.residual(u), [m.fun(u) - v for m, v in rows], [t @ (u - u0) - delta]])

    def jac(u):
        import scipy.sparse as sp_

        extra = np.array([np.asarray(m.grad(u), float).ravel() for m, _ in rows] + [t])
        return sp_.vstack([cp.jacobian(u), sp_.csr_matrix(extra)], format="csc")

    res = newton(fun, jac, u0 + delta * t if guess is None else guess, tol=1e-11, max_iter=20)
    if res.converged:
        return res.x, t
    return (None if strict else u0 + delta * t), t


def _simulated_signature(problem, sp, U, p, orbit_settings, monitors_fn, k_per):
    """Read the mode sequence from a simulation of the orbit (bvp, U) at parameters p, pose and
    converge its BVP; returns ``(bvp, U, p, k_new)`` or a string saying why not."""
    bvp_old = sp.bvp
    X0, _ = bvp_old.unpack(U)[0]
    z0 = X0[0].copy()
    mode0 = bvp_old.signature[0].mode
    try:
        res, fake = one_period(problem, p, z0, mode0, k=k_per)
        sig, _ = signature_from_steady(problem.system, fake)
    except Exception as exc:  # e.g. Zeno chatter right at a tangency: the caller steps further
        return f"simulation failed ({type(exc).__name__}: {exc})"
    bvp = HybridOrbitBVP(problem.system, sig, ntst=orbit_settings.ntst, ncol=orbit_settings.ncol, monitors=monitors_fn)
    U0 = pack_simulated(problem, bvp, res, fake, p)
    durs = bvp.durations(U0)
    k_new = int(np.argmin(durs))  # the newest (shortest) segment: the one a grazing has just inserted
    try:
        U1 = bvp.solve(U0, p, tol=1e-10, max_iter=30)
    except ConvergenceError:
        # near a fold the parameter is a bad coordinate: free it and hold the new segment's duration
        U1 = _solve_holding_duration(bvp, U0, p, sp.ip, k_new)
        if U1 is None:
            return (bvp, None, p, k_new)
        U1, p = U1
    if orbit_settings.adapt_mesh:
        bvp, U1 = bvp.remesh(U1)
        try:
            U1 = bvp.solve(U1, p)
        except ConvergenceError:
            return (bvp, None, p, k_new)
    return bvp, U1, p, k_new


def _solve_holding_duration(bvp, U0, p, ip, k):
    """Newton on the BVP with parameter ip free and the duration of segment k fixed."""
    T_idx = int(bvp.offsets[k]) + bvp.colls[k].nx
    return _solve_held(bvp, U0, p, ip, depth_function(bvp, ("duration", k)), float(U0[T_idx]))


_RATES = {}  # (id(system), mode, exit index) -> (system, CasADi function of the guard's rate and its derivatives)


def _rate_function(system, mode, k):
    """CasADi Function (z, p) -> (dg_k, d dg_k/dz, d dg_k/dp): the time derivative of guard k of
    ``mode`` along its flow, with its exact derivatives."""
    import casadi as ca

    key = (id(system), mode, k)
    got = _RATES.get(key)
    if got is None or got[0] is not system:
        z = ca.SX.sym("z", system.n)
        q = ca.SX.sym("p", len(system.parameters))
        dg = system.guard_function(mode)(z, q)[1][k]
        got = (system, ca.Function("rate", [z, q], [dg, ca.jacobian(dg, z), ca.jacobian(dg, q)]))
        _RATES[key] = got
    return got[1]


def depth_function(bvp, depth):
    """``(U, p) -> (value, columns, derivatives, derivative by p)`` of the quantity ``depth``
    names (:func:`hybridcont.orbits.neighbours.inserted_excursions`): a segment's duration, or the
    crossing rate of a guard at a segment's end (signed by the exit's direction: positive when
    the guard is crossed the way the exit fires)."""
    if depth[0] == "duration":
        idx = int(bvp.offsets[depth[1]]) + bvp.colls[depth[1]].nx
        n_p = bvp.np

        def duration(U, p):
            return float(U[idx]), np.array([idx]), np.array([1.0]), np.zeros(n_p)

        return duration
    _, k, mode, exit_name = depth
    system = bvp.system
    exits = system.mode(mode).exits
    j = [e.name for e in exits].index(exit_name)
    sign = float(exits[j].direction)
    fn = _rate_function(system, mode, j)
    c = bvp.colls[k]
    first = int(bvp.offsets[k]) + (c.npts - 1) * c.n  # the segment's end state
    cols = np.arange(first, first + c.n)

    def rate(U, p):
        v, dz, dp = fn(np.asarray(U, float)[cols], p)
        return (sign * float(v), cols, sign * np.asarray(dz, float).ravel(), sign * np.asarray(dp, float).ravel())

    return rate


def _solve_held(bvp, U0, p, ip, depth_fn, target):
    """Newton on the BVP with parameter ip free and the quantity ``depth_fn`` (see
    :func:`depth_function`) held at ``target``; ``(U, p)`` or None."""
    import scipy.sparse as sp_

    from ..core.newton import newton

    N = len(U0)

    def split(v):
        pp = p.copy()
        pp[ip] = v[-1]
        return v[:-1], pp

    def fun(v):
        U, pp = split(v)
        return np.append(bvp.residual(U, pp), depth_fn(U, pp)[0] - target)

    def jac(v):
        U, pp = split(v)
        _, JU, Jp = bvp.evaluate(U, pp)
        _, cols, vals, dp = depth_fn(U, pp)
        v_, c_ = np.append(vals, dp[ip]), np.append(cols, N)
        keep = v_ != 0.0
        row = sp_.csr_matrix((v_[keep], (np.zeros(int(keep.sum()), int), c_[keep])), shape=(1, N + 1))
        return sp_.vstack([sp_.hstack([JU, sp_.csc_matrix(Jp[:, [ip]])]), row], format="csc")

    try:
        res = newton(fun, jac, np.append(U0, p[ip]), tol=1e-10, max_iter=30)
    except (np.linalg.LinAlgError, RuntimeError, ValueError):
        return None
    if not res.converged:
        return None
    return split(res.x)


# --------------------------------------------------------------------------
# acceptance tests
# --------------------------------------------------------------------------
SEGMENT_MIN = 1e-11  # a segment of a candidate shorter than this (relative to the period) did not open
JUMP_TOL = 0.1  # a candidate orbit this far (relative to the orbit's size) from the old one is another orbit


def orbit_distance(bvp_a, U_a, bvp_b, U_b, bound=None) -> float:
    """The Hausdorff distance between two orbits as point sets in the periodic state coordinates
    (each segment's collocation polynomial at 32 points per mesh interval), each coordinate scaled
    by the orbits' extent in it: a measure that does not depend on the signatures, the meshes or
    where the orbits start, and that is small (the sampling, ~1e-2) between an orbit and its
    continuation through a mode-sequence change, but of order one between two orbit families at
    the same parameters.  With ``bound``: inf where the distance exceeds it (found faster)."""
    from scipy.spatial import cKDTree

    mask = bvp_a.system.periodic_mask

    def cloud(bvp, U):
        return np.vstack([bvp.states_at(U, i, np.linspace(0.0, 1.0, 32 * c.ntst + 1))
                          for i, c in enumerate(bvp.colls)])[:, mask]

    A, B = cloud(bvp_a, U_a), cloud(bvp_b, U_b)
    both = np.vstack([A, B])
    span = both.max(axis=0) - both.min(axis=0)
    span = np.where(span > 1e-12 * (1.0 + np.abs(both).max(axis=0)), span, 1.0)
    A, B = A / span, B / span
    ub = np.inf if bound is None else float(bound)
    return float(max(cKDTree(B).query(A, distance_upper_bound=ub)[0].max(),
                     cKDTree(A).query(B, distance_upper_bound=ub)[0].max()))


def _implausible(problem, cand, sp_old, orbit_settings, mon_old, period_k=1, changes=1):
    """Why a converged candidate is not the continuation of the old orbit (None if it is): it
    must be a neighbour of the old signature (at most two segments more or fewer per forcing
    period of the orbit and per change that coincides at the point: an event may appear in each
    of them at once, and at a double grazing two excursions are inserted at once), continue the
    old orbit (monitors and free parameters close to their values at the change) and pass its own
    validity tests with a margin (positive durations, zero-duration visits that fire clearly, no
    guard on its firing side inside a segment long enough for the sign to mean something)."""
    bvp, U, p, _ = cand
    if abs(len(bvp.signature) - len(sp_old.bvp.signature)) > 2 * max(1, int(period_k)) * max(1, int(changes)):
        return f"{len(bvp.signature)} segments against {len(sp_old.bvp.signature)}: not one local change away"
    sp = SignatureProblem(problem, bvp, p, sp_old.params, sp_old.factors, orbit_settings)
    sp.set_reference(U, p)
    u = sp.join(U, p)
    mons = _monitors_of(bvp, U, p, sp)
    for k, v0 in mon_old.items():
        if k in mons and abs(mons[k] - v0) > 1e-2 * (1.0 + abs(v0)):
            return f"does not continue the old orbit ({k} = {mons[k]:.6g} against {v0:.6g} at the change)"
    return not_hybrid(sp, U, u)


def not_hybrid(sp, U, u):
    """Why the orbit ``u`` of ``sp``'s signature is not a valid hybrid orbit with a margin (None
    if it is): a duration that is not positive, a zero-duration visit that does not fire clearly,
    a guard on its firing side inside a segment long enough for the sign to mean something."""
    vals = sp.validity(u)
    total = float(np.sum(np.abs(sp.bvp.durations(U))))
    for label, v in vals.items():
        if label.kind == "duration" and not v > 0:
            return f"not a hybrid orbit: segment {label.segment} has duration {v:.3g}"
        if label.kind == "duration" and not v > SEGMENT_MIN * total:
            # a segment that did not open (an inserted excursion converged to nothing: the orbit
            # is the old one with its event at the wrong side of a guard, e.g. a stick entered
            # above its release force - stick_slip --set T=12.5s, T = 11.898368)
            return (f"not a hybrid orbit: segment {label.segment} has duration {v:.3g}, at the rounding level "
                    f"of the period (a segment that does not open)")
        if label.kind == "visit" and not v > 1e-9:
            return f"not a hybrid orbit: the zero-duration visit after segment {label.segment} does not fire ({v:.3g})"
    durs = sp.bvp.durations(U)
    long_ = durs > 1e-4 * float(np.sum(np.abs(durs)))
    for label, kind, i, k, _, term in sp.tests:
        if kind == "guard" and not term and long_[i] and vals[label] > GR_TOL:
            return f"not a hybrid orbit: the guard of {label.exit} is on its firing side inside segment {i}"
    return None


def _n_invalid(vals):
    """Number of validity tests on their invalid side."""
    return sum(1 for label, v in vals.items() if label.invalid(v))


def _null_vector(sp, cp, u, held=None):
    """The tangent of the new signature's branch (on a curve: with the held monitors' rows)."""
    import scipy.sparse as sp_

    from ..core.newton import solve_linear

    J = cp.jacobian(u)
    rows = [np.asarray(m.grad(u), float).ravel() for m, _ in _held_rows(cp, held)]
    rng = np.random.default_rng(0)
    r = rng.standard_normal(J.shape[1])
    M = sp_.vstack([J, sp_.csr_matrix(np.array(rows + [r]))], format="csc")
    t = solve_linear(M, np.append(np.zeros(M.shape[0] - 1), 1.0))
    return t / np.linalg.norm(t)


def orient(problem, cand, sp_old, orbit_settings, delta, prefer, travel=None, memory=None, origin=None, held=None):
    """Orientation of the new piece: a trial step each way along the null vector of the new
    signature's problem (on a curve, ``held`` monitors fixed: the curve's full tangent, the extra
    parameters included).  The way on which the new sequence stays valid wins; on a tie, the way
    whose motion in orbit coordinates agrees with ``travel`` (the motion that brought the branch
    to the change), else the one closer to ``prefer``.  Returns ``(tangent, probe_coordinates)``."""
    from ..core.continuation import ContinuationPoint

    bvp, U, p, _ = cand
    sp = SignatureProblem(problem, bvp, p, sp_old.params, sp_old.factors, orbit_settings)
    # the conditions a curve holds (fold, pd, grazings) are monitors of the old problem: the same here
    sp.fold_condition, sp.pd_condition, sp.graze = sp_old.fold_condition, sp_old.pd_condition, list(sp_old.graze)
    sp.set_reference(U, p)
    cp = sp.continuation_problem()
    u = sp.join(U, p)
    try:
        t = _null_vector(sp, cp, u, held)
    except (np.linalg.LinAlgError, RuntimeError):
        return (prefer if not held else None), None
    scores, probes = {}, {}
    for sgn in (1.0, -1.0):
        pt = ContinuationPoint(0, 0, u, sgn * t, {}, 0.0, 0)
        ub, _ = step_beyond(sp, cp, pt, delta, held)
        scores[sgn] = _n_invalid(sp.validity(ub))
        Ub, pb = sp.split(ub)
        probes[sgn] = orbit_coordinates(bvp, Ub, pb, _monitors_of(bvp, Ub, pb, sp))
    if scores[1.0] != scores[-1.0]:
        sgn = 1.0 if scores[1.0] < scores[-1.0] else -1.0
        return sgn * t, probes[sgn]
    sgn = 1.0 if prefer is None or float(np.dot(prefer, t)) >= 0 else -1.0
    if travel is not None and origin is not None and memory is not None and not held:
        # (on a curve a tie goes to ``prefer``, the main parameter's direction of travel: the
        # orbit coordinates' rates change at the change, and near it the probes' offset from the
        # located point, not the trial step, would decide the cosines)
        s = memory.scale((probes[1.0], probes[-1.0], origin))
        along = [float(((probes[g] - origin) / s) @ (travel / s)) for g in (1.0, -1.0)]
        norms = [float(np.linalg.norm((probes[g] - origin) / s)) * float(np.linalg.norm(travel / s)) for g in (1.0, -1.0)]
        cosines = [a / n if n > 0 else 0.0 for a, n in zip(along, norms)]
        if max(abs(c) for c in cosines) > 1e-3 and abs(cosines[0] - cosines[1]) > 1e-3:
            sgn = 1.0 if cosines[0] > cosines[1] else -1.0
    return sgn * t, probes[sgn]


def held_sensitivity(sp, u, held) -> float:
    """How strongly the ``held`` monitors (the conditions that make a multi-parameter run a
    curve, e.g. ``Vavg = 0``) vary along the orbits of ``sp``'s signature at ``u``: the smallest
    singular value of their derivative along the null space of the BVP's Jacobian (the orbits
    near ``u`` with the free parameters moved), per unit of the monitor gradient's size.  It is
    0 where the conditions no longer depend on the parameters along the orbits (a monitor that
    is constant on the whole family: the conditions then hold on a region, or nowhere), and the
    curve cannot go on there."""
    import scipy.sparse as sp_

    from ..core.newton import solve_linear

    cp = sp.continuation_problem()
    J = cp.jacobian(u)
    N, n = J.shape[1], J.shape[0]
    free = N - n
    if not held or free < 1:
        return math.inf
    mons = {m.name: m for m in cp.monitors}
    G = np.array([np.asarray(mons[k].grad(u), float).ravel() for k in held])
    rng = np.random.default_rng(1)
    R = rng.standard_normal((free, N))
    M = sp_.vstack([J, sp_.csr_matrix(R)], format="csc")
    try:
        Z = np.column_stack([solve_linear(M, np.append(np.zeros(n), e)) for e in np.eye(free)])
    except (np.linalg.LinAlgError, RuntimeError):
        return 0.0
    Q, _ = np.linalg.qr(Z)  # an orthonormal basis of the null space: the orbits' own directions
    size = float(np.max(np.linalg.norm(G, axis=1)))
    if not size > 0:
        return 0.0
    return float(np.linalg.svd(G @ Q, compute_uv=False)[-1]) / size


def _invalid_beyond(sp, change, step, fac=10.0):
    """True if the test that located the change is on its invalid side ``fac`` restart steps
    beyond it."""
    v = sp.validity(step(fac)).get(change)
    if v is None:
        return False
    return change.invalid(v)


# --------------------------------------------------------------------------
# candidate generators
# --------------------------------------------------------------------------
AHEAD_REL = 1e-3  # beyond points that move the parameter less than this per unit arclength: moved ahead instead


def _ahead(lc, p_b, fac, direction):
    """Where the old branch does not carry the main parameter on in the direction of travel at
    ``fac`` restart steps beyond the change (its tangent's parameter component vanishes there or
    has turned: a segment vanishing like a square root at a grazing, the old sequence's branch
    folding right at the change), the parameters of the located point with the main parameter
    moved ahead by ``restart_step * fac`` relative; else None.  The new sequence is posed there
    too: at the located parameter it is a valid orbit only to the discretisation error (~1e-7
    relative), and the old branch's beyond points do not leave the located parameter."""
    sp = lc.sp
    ip = sp.ip
    p_s = sp.split(lc.point.u)[1]
    delta = lc.orbit_settings.restart_step * fac * (1.0 + abs(p_s[ip]))
    if sp.nf > 1 or (p_b[ip] - p_s[ip]) * direction > AHEAD_REL * delta:
        return None
    p_a = p_s.copy()
    p_a[ip] += direction * delta
    return p_a


def _simulated_candidates(lc, step, same, direction=1.0):
    """Sequences read by simulation from points beyond the change (see the module docstring).
    ``same`` collects the first beyond point where the sequence read is the old one.  Where the
    old branch does not carry the main parameter ahead (:func:`_ahead`), the located orbit is
    also simulated with the main parameter moved ahead."""
    sp = lc.sp
    U_s, p_s = sp.split(lc.point.u)
    old = tuple(sp.bvp.signature)
    for fac in _FACTORS:
        U_b, p_b = sp.split(step(fac))
        tries = [(U_b, p_b, f"simulated {fac:g} restart steps beyond"),
                 (U_s, 2 * p_s - p_b, f"simulated with the parameters moved {fac:g} steps to the other side")]
        p_a = _ahead(lc, p_b, fac, direction)
        if p_a is not None:
            tries.append((U_s, p_a, f"simulated with the parameter moved {fac:g} restart steps ahead"))
        for U_c, p_c, how in tries:
            got = _simulated_signature(lc.problem, sp, U_c, p_c, lc.orbit_settings, lc.monitors_fn, lc.period_k)
            if isinstance(got, str):
                yield how, None, got
                continue
            if tuple(got[0].signature) == old:
                # only a simulation beyond the change says the sequence there is the old one (on
                # the other side the old sequence is valid anyway: no evidence of a false alarm),
                # and only where the change's own test does not say the old orbit is invalid there
                # (a simulator's event tolerance keeps a stick entered 1e-9 above its release:
                # stick-slip belt, GR:slip_bwd@3 at T = 11.898368)
                if not same and U_c is U_b and not _invalid_beyond(sp, lc.change, step, fac):
                    same.append((U_b, p_b))
                yield how, None, "the simulated sequence is the old one"
                continue
            if got[1] is None:
                yield how, got, "Newton failed on the simulated sequence"
                continue
            yield how, got, None


def _grazing_exit(change, seg):
    """The exit whose guard grazes in segment ``seg`` at ``change`` (a GR change there), or None."""
    return change.exit if change.kind == "guard" and change.segment == seg else None


def _bases(lc, step, fac, direction):
    """The orbits a local change is applied to at ``fac`` restart steps: the old branch's point
    beyond the change, and where that does not carry the main parameter ahead (:func:`_ahead`)
    the located orbit with the parameter moved ahead.  ``(U, p, where)``."""
    sp = lc.sp
    U_b, p_b = sp.split(step(fac))
    out = [(U_b, p_b, f"{fac:g} steps beyond")]
    p_a = _ahead(lc, p_b, fac, direction)
    if p_a is not None:
        out.append((sp.split(lc.point.u)[0], p_a, f"the parameter moved {fac:g} restart steps ahead"))
    return out


def _neighbour_candidates(lc, step, segments=None, factors=(10.0, 100.0, 1e3, 1e4), direction=1.0):
    """Sequences one local change away at the change's segment (or at ``segments``), converged
    at points beyond the change; per distance, the candidates are ordered by their deviation
    from the old monitors."""
    from .neighbours import neighbour_candidates

    sp = lc.sp
    segs = [lc.change.segment] if segments is None else list(segments)
    mon_old = dict(lc.point.monitors)
    for fac in factors:
        found = []
        for U_b, p_b, where in _bases(lc, step, fac, direction):
            for seg in segs:
                for name, bvp, U0 in neighbour_candidates(lc.problem, sp.bvp, U_b, p_b, seg,
                                                          ntst=lc.orbit_settings.ntst, ncol=lc.orbit_settings.ncol,
                                                          monitors=lc.monitors_fn, graze=_grazing_exit(lc.change, seg)):
                    found.append((f"{name} at segment {seg}, {where}", bvp, U0, p_b))
        yield from _converged(found, mon_old)


def _converged(found, mon_old):
    done = []
    for how, bvp, U0, p_b in found:
        try:
            U1 = bvp.solve(U0, p_b, tol=1e-10, max_iter=30)
        except ConvergenceError:
            done.append((math.inf, how, (bvp, None, p_b, 0), "Newton failed"))
            continue
        k_new = int(np.argmin(bvp.durations(U1)))
        dev = sum(abs(v - mon_old[k]) for k, v in bvp.monitor_values(U1, p_b).items() if k in mon_old)
        done.append((dev, how, (bvp, U1, p_b, k_new), None))
    done.sort(key=lambda item: item[0])
    for _, how, cand, why in done:
        yield how, cand, why


HELD_DEPTHS = (1e-4, 1e-3, 1e-2)  # an inserted excursion's depth held at these fractions of its scale


def _depth_scale(system, bvp, U, p, depth, k_old):
    """The scale of an inserted excursion's depth: the old orbit's period for a duration, the
    largest rate of the guard along the old segment ``k_old`` for a crossing rate."""
    if depth[0] == "duration":
        return float(np.sum(np.abs(bvp.durations(U))))
    _, _, mode, exit_name = depth
    j = [e.name for e in system.mode(mode).exits].index(exit_name)
    gf = system.guard_function(mode)
    X = bvp.states_at(U, k_old, np.linspace(0.0, 1.0, 65))
    rates = [abs(float(np.asarray(gf(x, p)[1]).ravel()[j])) for x in X]
    return max(rates) or 1.0


def held_insert_candidates(lc, prefers=None):
    """At a grazing (a guard change of a branch in one parameter): every sequence that inserts an
    excursion where the guard grazes (:func:`hybridcont.orbits.neighbours.inserted_excursions`),
    posed at the located orbit with the excursion's depth (the inserted segment's duration, or
    an impact's crossing rate) held small and positive (``HELD_DEPTHS`` of its scale) and the
    main parameter free.  The solution says on which side of the grazing the new family lives:
    beyond it for an ordinary crossing, on the side the branch came from at a nonsmooth fold
    (both families end at the grazing: square-wave forced oscillator with a stop, T = 8.706),
    where no orbit of the new sequence exists at the parameters beyond the change.  ``prefers``
    receives, per candidate, the direction in which the depth grows (away from the grazing, where
    the new family meets the branch computed so far): the way on where the trial steps tie."""
    from .neighbours import inserted_excursions

    ch, sp = lc.change, lc.sp
    if ch.kind != "guard" or sp.nf != 1 or lc.held:
        return
    U_s, p_s = sp.split(lc.point.u)
    system = lc.problem.system
    for name, bvp, U0, depth in inserted_excursions(lc.problem, sp.bvp, U_s, p_s, ch.segment, ch.exit,
                                                    ntst=lc.orbit_settings.ntst, ncol=lc.orbit_settings.ncol,
                                                    monitors=lc.monitors_fn):
        fn = depth_function(bvp, depth)
        scale = _depth_scale(system, sp.bvp, U_s, p_s, depth, ch.segment)
        k = int(depth[1])
        for frac in HELD_DEPTHS:
            how = (f"{name} at segment {ch.segment}, its depth ({depth[0]} of segment {k}) held at {frac:g} of "
                   f"its scale, {sp.param} free")
            got = _solve_held(bvp, U0, p_s, sp.ip, fn, frac * scale)
            if got is None:
                yield how, (bvp, None, p_s, k), "Newton failed with the depth held"
                continue
            U1, p1 = got
            if prefers is not None:  # the depth's gradient in the continuation unknowns (U / w, p * factor)
                _, cols, vals, dp = fn(U1, p1)
                g = np.zeros(bvp.n_unknowns + 1)
                g[cols] = vals * math.sqrt(bvp.n_unknowns)
                g[-1] = dp[sp.ip] * sp.factors[0]
                prefers[how] = g
            yield how, (bvp, U1, p1, k), None


def coinciding_changes(sp, u, change, previous=None, rel=1e-6, drop=1e-3):
    """The other validity tests that vanish at the located point ``u`` too (a codimension-two
    point of the hybrid structure): ``|value| <= rel`` times the test's scale, or - given the
    test values at the ``previous`` point of the branch - a value that fell by the factor
    ``drop`` over the last step (an event approaching the located one)."""
    vals = sp.validity(u)
    U, _ = sp.split(u)
    durs = np.abs(sp.bvp.durations(U))
    total = float(np.sum(durs))
    before = dict(getattr(previous, "tests", None) or {})
    out = []
    for label, v in vals.items():
        if label == change:
            continue
        scale = total if label.kind == "duration" else 1.0
        v0 = before.get(str(label))
        if abs(v) <= rel * scale or (v0 is not None and math.isfinite(v0) and abs(v) <= drop * abs(v0)):
            out.append(label)
    return out


def _corner_candidates(lc, step, direction=1.0):
    """At a codimension-two point: the local changes of every coinciding event, and their
    compositions (two changes applied one after the other), converged beyond the point."""
    from .neighbours import neighbour_candidates

    sp = lc.sp
    others = coinciding_changes(sp, lc.point.u, lc.change, lc.previous)
    if not others:
        return
    segs = sorted({lc.change.segment} | {c.segment for c in others})
    n = len(sp.bvp.signature)
    mon_old = dict(lc.point.monitors)
    seen = {}  # base kind -> sequences tried
    for fac in (10.0, 100.0, 1e3):
        found = []
        for b, (U_b, p_b, where) in enumerate(_bases(lc, step, fac, direction)):
            # each sequence once on the beyond points; on the located orbit moved ahead once per
            # distance (the farther ahead, the clearer a sequence's validity)
            seen_here = seen.setdefault(b, {tuple(sp.bvp.signature)}) if b == 0 else {tuple(sp.bvp.signature)}
            firsts = []
            for seg in segs:
                graze = next((e for e in (_grazing_exit(c, seg) for c in [lc.change] + others) if e), None)
                firsts += [(f"{name} at segment {seg}", bvp, U0) for name, bvp, U0 in
                           neighbour_candidates(lc.problem, sp.bvp, U_b, p_b, seg, ntst=lc.orbit_settings.ntst,
                                                ncol=lc.orbit_settings.ncol, monitors=lc.monitors_fn, graze=graze)]
            for how, bvp, U0 in firsts:
                if tuple(bvp.signature) not in seen_here:
                    seen_here.add(tuple(bvp.signature))
                    found.append((f"corner: {how}, {where}", bvp, U0, p_b))
                m = len(bvp.signature)
                for seg in segs:
                    for seg2 in {(seg - 1) % m, seg % m, (seg + m - n) % m}:
                        for name2, bvp2, U2 in neighbour_candidates(lc.problem, bvp, U0, p_b, seg2,
                                                                    ntst=lc.orbit_settings.ntst,
                                                                    ncol=lc.orbit_settings.ncol,
                                                                    monitors=lc.monitors_fn):
                            key = tuple(bvp2.signature)
                            if key in seen_here:
                                continue
                            seen_here.add(key)
                            found.append((f"corner: {how} then {name2} at segment {seg2}, {where}", bvp2, U2, p_b))
        yield from _converged(found, mon_old)


# --------------------------------------------------------------------------
# the restart
# --------------------------------------------------------------------------
def restart(lc: LocatedChange, memory: BranchMemory | None = None, *, log=None):
    """How the branch goes on after the located change ``lc`` (see the module docstring)."""
    memory = memory if memory is not None else BranchMemory()
    sp = lc.sp
    os_ = lc.orbit_settings
    cp = sp.continuation_problem()
    beyond = {}

    def step(fac):
        if fac not in beyond:
            beyond[fac] = step_beyond(sp, cp, lc.point, os_.restart_step * fac, lc.held)[0]
        return beyond[fac]

    U_s, p_s = sp.split(lc.point.u)
    origin = orbit_coordinates(sp.bvp, U_s, p_s, dict(lc.point.monitors))
    site = memory.site(origin, lc.param)
    left, taken = site[3], site[4]
    left.add(tuple(sp.bvp.signature))
    mon_old = dict(lc.point.monitors)
    tried = []
    same = []
    prefers = {}  # how -> the preferred orientation of a candidate posed with an excursion's depth held
    # changes that coincide at the point (a double grazing: two excursions inserted at once)
    n_changes = 1 + len(coinciding_changes(sp, lc.point.u, lc.change, lc.previous))
    t_old = np.asarray(lc.point.tangent, float)
    direction = 1.0 if t_old[-sp.nf] >= 0 else -1.0
    dq_last = lc.param - float(lc.previous.u[-sp.nf]) if lc.previous is not None else 0.0
    # the last resolved step decides the way on where the located tangent's parameter component
    # says nothing (a segment's duration vanishing like a square root at a grazing, README problem
    # at T = 11.4458 s: -3e-9), or, at a grazing, disagrees with that step (the old sequence's
    # branch, continued past its validity, turns in the parameter right there while the branch
    # goes on the way it came: fig9 at 320 mN, D = 0.380483)
    if dq_last != 0 and (abs(t_old[-sp.nf]) <= 1e-6 * float(np.linalg.norm(t_old))
                         or (lc.change.kind == "guard" and dq_last * t_old[-sp.nf] < 0)):
        direction = float(np.sign(dq_last))

    def judge(how, cand):
        """None if ``cand`` is acceptable, else the reason it is not; sets the tangent."""
        key = tuple(cand[0].signature)
        if key in left:
            return "returns to a sequence left at this point"
        if key in taken:
            return "already taken from this point, and the branch came back to this change"
        why = _implausible(lc.problem, cand, sp, os_, mon_old, lc.period_k, n_changes)
        if why:
            return why
        if orbit_distance(cand[0], cand[1], sp.bvp, U_s, bound=JUMP_TOL) > JUMP_TOL:
            return (f"another orbit: more than {JUMP_TOL:g} of the orbit's size away from the orbit at the "
                    f"change (a jump to another family, not its continuation)")
        return None

    def accept(how, cand):
        bvp, U, p, k_new = cand
        prefer = np.zeros(bvp.n_unknowns + sp.nf)
        travel = lc.travel
        if how in prefers:  # an excursion posed with its depth held: away from the grazing, where it grows
            prefer, travel = prefers[how], None
        elif len(bvp.signature) > len(sp.bvp.signature):
            prefer[int(bvp.offsets[k_new]) + bvp.colls[k_new].nx] = 1.0
        else:
            prefer[-sp.nf] = direction
        tangent, probe = None, None
        if sp.nf == 1 or lc.held:
            tangent, probe = orient(lc.problem, cand, sp, os_, 100 * os_.restart_step, prefer, travel, memory,
                                    origin, lc.held if sp.nf > 1 else None)
        piece, forward = memory.retrace(probe, origin) if probe is not None else (None, False)
        if piece is not None and memory.signature_of.get(piece) not in (None, tuple(bvp.signature)):
            piece = None  # close to computed points of another sequence: other orbits, not a re-trace
        if piece is not None and piece == memory.piece:
            return None, "runs back along the points just computed (a turn-back)"
        if piece is not None and not forward:
            # along an earlier piece against the way the branch went there: back, not round
            return None, "runs back along points computed before, against their direction (a turn-back)"
        taken.add(tuple(bvp.signature))
        if piece is not None:  # it goes on along an earlier part of the branch: the branch is closed
            return Joins(bvp, U, p, piece, how, tried), None
        return Restart(bvp, U, p, tangent, k_new, how, tried), None

    def consider(gen):
        for how, cand, why in gen:
            if why is None:
                why = judge(how, cand)
            if why is None:
                res, why = accept(how, cand)
                if res is not None:
                    return res
            tried.append((signature_change(sp.bvp.signature, cand[0].signature) if cand is not None else "-", how, why))
        return None

    res = consider(_simulated_candidates(lc, step, same, direction))
    neighbours_done = False
    if res is None and _invalid_beyond(sp, lc.change, step):
        neighbours_done = True
        res = consider(_neighbour_candidates(lc, step, direction=direction))
        if res is not None and log:
            log(f"new mode sequence from a local change ({res.how}) at {lc.change}")
    if res is not None:
        return res
    alarm = ("false alarm", tuple(sp.bvp.signature), str(lc.change))  # once per sequence and test at a point
    if same and alarm not in taken:
        U_b, p_b = same[0]
        probe = orbit_coordinates(sp.bvp, U_b, p_b, _monitors_of(sp.bvp, U_b, p_b, sp))
        broken = not_hybrid(sp, U_b, sp.join(U_b, p_b))
        if broken:
            # the old sequence continued past the change is no orbit of the system (e.g. beyond a
            # grazing where a contact phase vanishes, the BVP's twin with the contact run backwards:
            # the simulation from it falls onto the orbit the branch came along, which reads the old
            # sequence); no false alarm, the other candidates decide
            tried.append(("-", "the old sequence beyond the point", broken))
        elif memory.retraces(probe, origin) is None:
            taken.add(alarm)
            return FalseAlarm(U_b, p_b, tried)
        else:
            # the old sequence beyond the point runs back along the points just computed (the old
            # sequence's branch folds at the change): no false alarm, the other candidates decide
            tried.append(("-", "the old sequence beyond the point", "runs back along the points just computed (a turn-back)"))
    if not neighbours_done:
        res = consider(_neighbour_candidates(lc, step, direction=direction))
        if res is not None:
            if log:
                log(f"new mode sequence from a local change ({res.how}) at {lc.change}")
            return res
    res = consider(_corner_candidates(lc, step, direction))
    if res is not None:
        if log:
            log(f"new mode sequence at a corner of the hybrid structure ({res.how}) at {lc.change}")
        return res
    res = consider(held_insert_candidates(lc, prefers))
    if res is not None:
        if log:
            log(f"new mode sequence from an excursion inserted with its depth held ({res.how}) at {lc.change}")
        return res
    lasting = _visit_lasts_at_once(lc)
    if lasting is not None:
        return Refusal(f"the family of orbits ends at a discontinuity at {lc.sp.param} = {lc.param:.9g}: {lasting} "
                       f"({len(tried)} candidate sequence(s) tried, none continues the orbit)", tried, Status.DISCONTINUITY)
    return Refusal(_refusal_message(lc, tried), tried)


def _visit_lasts_at_once(lc):
    """Why the zero-duration visit of a located ``MS:via`` change cannot start to last for a short
    time, or None.  Where the visit starts to last, its exit guard is zero at the entry; if the
    guard's time derivative along the visited mode's flow points away from firing, the visit,
    once it lasts, lasts a finite time at once (a sticking that holds until the force reverses):
    the Poincare map jumps there, and the orbit family ends instead of continuing with a short
    visit."""
    ch = lc.change
    if ch.kind != "visit":
        return None
    sp = lc.sp
    bvp = sp.bvp
    sys_ = bvp.system
    sg = bvp.signature[ch.segment]
    U, p = sp.split(lc.point.u)
    x = np.asarray(bvp.unpack(U)[ch.segment][0][-1], float)
    chain = exit_chain(sys_, sg)
    for m, k in chain[:ch.via + 1]:
        x = sys_.reset_function(m, k)(x, p)
    mode, exit_name = sg.via[ch.via]
    proj = projection_function(sys_, mode)
    if proj is not None:
        x = proj(x, p)
    k = exit_index(sys_, mode, exit_name)
    g, dg, _ = sys_.guard_function(mode)(x, p)
    direction = sys_.mode(mode).exits[k].direction
    rate = float(np.asarray(dg).ravel()[k]) * direction
    scale = float(np.linalg.norm(np.asarray(sys_.rhs_function(mode)(x, p), float))) or 1.0
    if rate >= -1e-9 * scale:
        return None
    return (f"the visit of {mode} after segment {ch.segment} ({sg.mode}) starts to last, but its exit "
            f"{exit_name} moves away from firing there (rate {rate:.3g}): the visit lasts a finite time at "
            f"once and the orbit jumps to another family")


def signature_change(old, new) -> str:
    """The part of signature ``new`` that differs from ``old``: ``segments i-j: A | B -> C``."""
    a, b = list(old), list(new)
    i = 0
    while i < min(len(a), len(b)) and a[i] == b[i]:
        i += 1
    j = 0
    while j < min(len(a), len(b)) - i and a[len(a) - 1 - j] == b[len(b) - 1 - j]:
        j += 1
    left = " | ".join(sg.label() for sg in a[i:len(a) - j]) or "(nothing)"
    right = " | ".join(sg.label() for sg in b[i:len(b) - j]) or "(nothing)"
    where = f"segment {i}" if len(a) - j - i <= 1 else f"segments {i}-{len(a) - j - 1}"
    return f"{where}: {left} => {right}"


def _refusal_message(lc, tried):
    seen = {}
    for sig, how, why in tried:
        seen.setdefault((sig, why), how)
    parts = [f"[{sig}] ({how}): {why}" for (sig, why), how in itertools.islice(seen.items(), 12)]
    more = len(seen) - 12
    return (f"no valid continuation after {lc.change.special} ({lc.change.describe(lc.sp.bvp.signature)}) at "
            f"{lc.sp.param} = {lc.param:.9g}; tried {len(tried)} candidate(s): " + "; ".join(parts) +
            (f"; and {more} more" if more > 0 else ""))
