"""Continuation of hybrid periodic orbits through mode-sequence changes.

This module joins the pieces: the collocation BVP of a signature
(:mod:`hybridcont.orbits.bvp`), Floquet multipliers (:mod:`hybridcont.orbits.floquet`),
bifurcation test functions (:mod:`hybridcont.core.bifurcation`) and the generic
continuation core (:mod:`hybridcont.core.continuation`), which sees only a residual,
a Jacobian, monitors and test functions.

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

These are test functions of the core; when one changes sign the point is
located (GR = grazing of a guard, MS = another mode-sequence change), a point
just beyond it is computed on the old branch, one forcing period is simulated
from its initial state to read the new mode sequence, the new BVP is posed and
converged there, and continuation goes on in the same direction.  Folds (FP,
reported as SN), period doublings (PD) and Neimark-Sacker points (NS) are
detected on every piece.
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np

from ..core.bifurcation import is_stable
from ..core.continuation import ContinuationSettings, HookAction, PseudoArclength, iterate
from ..core.newton import newton
from ..errors import ConvergenceError, InputError
from ..simulation.simulator import SimulationOptions, SteadyState, simulate
from .bvp import HybridOrbitBVP, exit_chain
from .signature import GR_TOL, OrbitSettings, SignatureProblem

__all__ = ["OrbitSettings", "OrbitPoint", "OrbitBranch", "continue_orbits", "orbit_from_simulation",
           "period_doubling_start"]


@dataclass
class OrbitPoint:
    """A point of a traced orbit branch (all quantities in display units)."""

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


@dataclass
class OrbitBranch:
    parameter: str
    unit: str
    points: list = field(default_factory=list)
    special: list = field(default_factory=list)  # OrbitPoint with label
    signatures: list = field(default_factory=list)  # Signature per id
    bvps: list = field(default_factory=list)  # HybridOrbitBVP per signature id
    status: int = -1
    message: str = ""

    def monitor(self, name):
        return np.array([p.monitors[name] for p in self.points])

    @property
    def params(self):
        return np.array([p.param for p in self.points])

    @property
    def stable(self):
        return np.array([p.stable for p in self.points])


# --------------------------------------------------------------------------
# driver
# --------------------------------------------------------------------------
def orbit_from_simulation(problem, pvec, z0, *, periods=300, options=None):
    """Simulate to a periodic steady state; returns the SimulationResult (raises if none)."""
    res = simulate(problem.system, pvec, z0, periods=periods, options=options or SimulationOptions())
    if res.steady is None:
        raise InputError(f"the simulation from the given start reached no periodic steady state in {periods} periods "
                         f"({res.message}); choose another start or more periods")
    return res


def _one_period(problem, pvec, z0, mode0, k=1):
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


def continue_orbits(problem, pvec, start, *, parameter: str, settings: ContinuationSettings,
                    orbit_settings: OrbitSettings = OrbitSettings(), bounds=None, callback=None, log=None,
                    extra_parameters=(), active=None, events=(), period_k: int = 1, tangent0=None):
    """Trace periodic orbits of ``problem`` in ``parameter`` from ``start``.

    ``start``: a SimulationResult with a steady state, or a tuple ``(bvp, U)``.
    ``bounds``: (lo, hi) of the parameter in its display unit.  ``callback(point,
    branch)`` is called with every :class:`OrbitPoint` (e.g. to write HDF5).
    ``extra_parameters`` are freed too, and as many monitors must then be held
    fixed with ``active={monitor: value}`` (e.g. a grazing condition, or Vavg = 0):
    this is multi-parameter continuation of a condition.  ``events``: user
    :class:`~hybridcont.core.continuation.Event` s on monitors.  Returns an
    :class:`OrbitBranch`.
    """
    from ..model.units import si_factor

    sys_ = problem.system
    params = [parameter] + [q for q in extra_parameters if q != parameter]
    factors = [si_factor(sys_.parameter(q).shown_unit) for q in params]
    unit = sys_.parameter(parameter).shown_unit
    monitors_fn = getattr(problem, "orbit_monitors", None)
    active = dict(active or {})
    if len(active) != len(params) - 1:
        raise InputError(f"{len(params)} free parameters ({', '.join(params)}) need {len(params) - 1} fixed "
                         f"monitor(s), got {len(active)}; add active monitors or free fewer parameters")
    k_per = int(period_k)
    if isinstance(start, tuple):
        bvp, U = start
        k_per = _forcing_periods(sys_, bvp.signature) or k_per
        if not active:
            U = bvp.solve(U, pvec)
    else:
        if start.steady is None:
            raise InputError("the start simulation has no periodic steady state")
        k_per = start.steady.k
        bvp, U0 = HybridOrbitBVP.from_simulation(start, ntst=orbit_settings.ntst, ncol=orbit_settings.ncol,
                                                 monitors=monitors_fn)
        U = bvp.solve(U0, pvec)
    if orbit_settings.adapt_mesh:
        bvp, U = bvp.remesh(U)
        U = bvp.solve(U, pvec)
    branch = OrbitBranch(parameter, unit)
    p_cur = np.array(pvec, float)
    direction = settings.direction
    lo, hi = bounds if bounds is not None else (-math.inf, math.inf)
    core_bounds = dict(settings.bounds)
    core_bounds[parameter] = (lo, hi)
    steps_left = settings.max_steps
    restarts = 0
    history = []  # (signature, parameter) at each restart, against ping-pong between two sequences
    tangent_hint = None if tangent0 is None else np.asarray(tangent0, float)
    while True:
        sp = SignatureProblem(problem, bvp, p_cur, params, factors, orbit_settings)
        sp.fold_condition = "fold" in active
        sp.pd_condition = "pd" in active
        sp.graze = [k.split(":", 1)[1] for k in active if k.startswith("graze:")]
        sp.set_reference(U, p_cur)
        branch.signatures.append(bvp.signature)
        branch.bvps.append(bvp)
        sid = len(branch.signatures) - 1
        if log:
            log(f"signature {sid}: {len(bvp.signature)} segments: {bvp.signature.describe()}")
        cp = sp.continuation_problem()
        st = _replace(settings, bounds=core_bounds, direction=direction, direction_monitor=parameter,
                      max_steps=max(1, steps_left), detect_branch_points=False,
                      fold_monitors=() if sp.fold_condition else (parameter,))  # on a fold curve: CP
        u0 = sp.join(U, p_cur)
        last = {"pt": None}

        def hook(pt):
            if pt.label and (pt.label.startswith("GR:") or pt.label.startswith("MS:")):
                return HookAction.RESTART
            return None

        try:
            run = iterate(cp, PseudoArclength(), st, u0, test_functions=sp.test_functions(), callback=hook,
                          tangent0=tangent_hint, active=active or None, events=events)
            first = [next(run)]
        except StopIteration:
            first = []
        except ConvergenceError as exc:
            if restarts == 0:
                raise
            # the new piece cannot start (a singular point of the extended system right at the
            # change): the branch ends there, everything computed so far is kept
            branch.status = 2
            branch.message = f"the branch ends at the mode-sequence change at {parameter} = {history[-1][1]:.9g}: {exc}"
            break
        restart = None
        for pt in itertools.chain(first, run):
            op = _record(sp, pt, branch, sid, orbit_settings)
            ends = op.label in ("BP", "SN") and k_per > 1 and _repeats(sys_, sp.bvp, *sp.split(pt.u), k_per)
            if ends:  # through this point the branch would go on as the phase-shifted copy of itself
                op.label, op.info = "BP", f"the period-{k_per} orbit merges with the lower-period orbit (its PD)"
            if callback is not None:
                callback(op, branch)
            if log:
                log(_describe(op, unit))
            last["pt"] = pt
            if pt.label and (pt.label.startswith("GR:") or pt.label.startswith("MS:")):
                restart = pt
            if ends:
                merged = op
                break
        else:
            merged = None
        if merged is not None:
            branch.status = 1
            branch.message = (f"the period-{k_per} orbit has become the lower-period orbit traversed repeatedly at "
                              f"BP ({parameter} = {merged.param:.9g}): the branch ends there")
            break
        steps_left -= max(0, (last["pt"].step if last["pt"] is not None else 0))
        status = run.status
        if status != 4 or restart is None:
            branch.status = status
            branch.message = run.message
            break
        if restarts >= orbit_settings.max_restarts:
            branch.status = 3
            branch.message = f"stopped after {restarts} mode-sequence changes (max_restarts)"
            break
        restarts += 1
        # a point just beyond the change, on the old branch; the step grows until the
        # simulated mode sequence there differs from the old one and its BVP converges
        new = None
        same = None
        mon_old = dict(restart.monitors)
        U_s, p_s = sp.split(restart.u)
        history.append((tuple(bvp.signature), float(restart.u[-sp.nf])))
        beyond = {}  # restart_step factor -> point that far beyond on the old branch (solved once)

        def step(fac, sp=sp, cp=cp, restart=restart):
            if fac not in beyond:
                beyond[fac] = _step_beyond(sp, cp, restart, orbit_settings.restart_step * fac)[0]
            return beyond[fac]

        t_b = np.asarray(restart.tangent, float)  # _step_beyond steps along the restart's tangent
        for fac in (1.0, 10.0, 100.0, 1e3, 1e4):
            u_b = step(fac)
            U_b, p_b = sp.split(u_b)
            # the new mode sequence is read beyond the point along the branch, or - when the branch
            # turns back there (a crossing that becomes tangential and disappears) - from the
            # point's own state with the parameters moved to the other side
            for U_c, p_c in ((U_b, p_b), (U_s, 2 * p_s - p_b)):
                new = _new_signature(problem, sp, U_c, p_c, orbit_settings, monitors_fn, k_per)
                if new is not None and tuple(new[0].signature) == tuple(bvp.signature):
                    if same is None:
                        same = (U_b, p_b)
                    new = None
                    continue
                if new is not None and _plausible(problem, new, params, factors, orbit_settings, bvp.signature,
                                                  mon_old) and not _ping_pong(history, new, sp):
                    break
                new = None
            if new is not None:
                break
        direction = 1 if t_b[-sp.nf] >= 0 else -1  # the main parameter's component
        if new is None and _invalid_beyond(sp, restart, step):
            # near a corner (two events coinciding) the simulated order of the events is decided
            # by the simulation's transient: try the sequences one local change away instead
            new = _neighbour_signature(problem, sp, restart, step, orbit_settings, monitors_fn, params, factors,
                                       mon_old, history, log)
        if new is None and same is not None:
            # a false alarm: beyond the located point the mode sequence is unchanged
            if log:
                log(f"no mode-sequence change beyond {restart.label}; going on")
            U, p_cur = same
            tangent_hint = np.asarray(restart.tangent, float)  # same unknowns: keep the orientation
            continue
        if new is None:
            branch.status = 2
            branch.message = f"could not pose the new mode sequence after {restart.label} (Newton failed)"
            break
        old_len = len(bvp.signature)
        bvp, U, p_cur, k_new = new
        # preferred orientation: where an inserted segment grows, else the old parameter direction
        prefer = np.zeros(bvp.n_unknowns + len(params))
        if len(bvp.signature) > old_len:
            prefer[int(bvp.offsets[k_new]) + bvp.colls[k_new].nx] = 1.0
        else:
            prefer[-len(params)] = direction
        tangent_hint = (_choose_tangent(problem, bvp, U, p_cur, params, factors, orbit_settings,
                                        100 * orbit_settings.restart_step, prefer) if len(params) == 1 else None)
        if steps_left <= 0:
            branch.status = 0
            branch.message = "reached the maximum number of steps"
            break
    return branch


def _repeats(system, bvp, U, p, k, tol=1e-6):
    """True if the period-k orbit (bvp, U) repeats itself after fewer forcing periods: the state
    just after an earlier pass through the Poincare section equals the initial one."""
    if system.poincare is None:
        return False
    per = system.periodic_mask
    parts = bvp.unpack(U)
    z0 = parts[0][0][0]
    sig = bvp.signature
    for i in range(len(sig) - 1):
        passes = _forcing_periods(system, sig[:i + 1])
        if 0 < passes < k and k % passes == 0 and sig[i + 1].mode == sig[0].mode:
            x = parts[i + 1][0][0]
            if np.max(np.abs(x[per] - z0[per])) <= tol * (1.0 + np.max(np.abs(z0[per]))):
                return True
    return False


def _forcing_periods(system, signature):
    """Number of forcing periods of an orbit of ``signature``: how often its transitions pass
    the Poincare section (0 if the system has none)."""
    if system.poincare is None:
        return 0
    return sum(1 for sg in signature for m, k in exit_chain(system, sg)
               if system.mode(m).exits[k].name == system.poincare)


def _plausible(problem, new, params, factors, orbit_settings, old_signature, mon_old):
    """A new signature is accepted when it is a neighbour of the old one (at most two
    segments more or fewer), its converged orbit continues the old one (monitors and free
    parameters close to their values at the change) and it passes its own validity tests
    with a margin: positive durations, zero-duration visits that fire clearly."""
    bvp, U, p, _ = new
    if abs(len(bvp.signature) - len(old_signature)) > 2:
        return False
    sp = SignatureProblem(problem, bvp, p, params, factors, orbit_settings)
    sp.set_reference(U, p)
    u = sp.join(U, p)
    mons = dict(zip(params, u[-len(params):]))
    mons.update(bvp.monitor_values(U, p))
    for k, v0 in mon_old.items():
        if k in mons and abs(mons[k] - v0) > 1e-2 * (1.0 + abs(v0)):
            return False
    vals = sp.validity(u)
    for label, v in vals.items():
        if label.startswith("MS:T") and not v > 0:
            return False
        if label.startswith("MS:via") and not v > 1e-9:
            return False
    # guard excursions on the firing side, on segments long enough for the sign of the deflated
    # test to be meaningful (on a just-inserted short segment the guard's known zeros at both ends
    # dominate) and not for a segment's own exit guard
    durs = bvp.durations(U)
    long_ = durs > 1e-4 * float(np.sum(np.abs(durs)))
    for label, kind, i, k, _, term in sp.tests:
        if kind == "guard" and not term and long_[i] and vals[label] > GR_TOL:
            return False
    return True


# a guard excursion above this (firing side, nondimensional) makes a new signature invalid


def _invalid_beyond(sp, restart, step):
    """True if the test that located ``restart`` is on its invalid side just beyond it
    (``step(fac)``: the point fac restart steps beyond it on the old branch)."""
    label = restart.label or ""
    if not (label.startswith("GR:") or label.startswith("MS:")):
        return False
    v = sp.validity(step(10.0)).get(label)
    if v is None:
        return False
    return v > 0 if label.startswith("GR:") else v <= 0


def _neighbour_signature(problem, sp, restart, step, orbit_settings, monitors_fn, params, factors, mon_old,
                         history, log=None):
    """The valid orbit of a sequence one local change away from the old one (see
    :mod:`hybridcont.orbits.neighbours`), converged just beyond ``restart``; None if there is none."""
    from .neighbours import neighbour_candidates

    seg = int(restart.label.split("@")[1])
    for fac in (10.0, 100.0, 1e3, 1e4):
        U_b, p_b = sp.split(step(fac))
        best = None
        for name, bvp, U0 in neighbour_candidates(problem, sp.bvp, U_b, p_b, seg, ntst=orbit_settings.ntst,
                                                  ncol=orbit_settings.ncol, monitors=monitors_fn):
            try:
                U1 = bvp.solve(U0, p_b, tol=1e-10, max_iter=30)
            except ConvergenceError:
                continue
            k_new = int(np.argmin(bvp.durations(U1)))
            cand = (bvp, U1, p_b, k_new)
            if not _plausible(problem, cand, params, factors, orbit_settings, sp.bvp.signature, mon_old):
                continue
            if _ping_pong(history, cand, sp):
                continue
            dev = sum(abs(v - mon_old[k]) for k, v in bvp.monitor_values(U1, p_b).items() if k in mon_old)
            if best is None or dev < best[0]:
                best = (dev, name, cand)
        if best is not None:
            if log:
                log(f"new mode sequence from a local change ({best[1]}) at {restart.label}")
            return best[2]
    return None


def _ping_pong(history, new, sp):
    """True if ``new`` returns to a mode sequence left at (nearly) the same parameter value:
    switching back and forth between two sequences at one point makes no progress."""
    bvp, U, p, _ = new
    q = float(p[sp.ips[0]] / sp.factors[0])
    sig = tuple(bvp.signature)
    for old_sig, q_old in history[:-1]:
        if old_sig == sig and abs(q - q_old) <= 1e-6 * (1.0 + abs(q)):
            return True
    return False


def _n_invalid(vals):
    """Number of validity tests on their invalid side (durations and visits must be positive,
    guard excursions negative)."""
    bad = 0
    for label, v in vals.items():
        if label.startswith("GR:"):
            bad += v > 0
        else:
            bad += v <= 0
    return bad


def _choose_tangent(problem, bvp, U, p, params, factors, orbit_settings, delta, prefer):
    """Orientation of the new branch: a trial step each way along the null vector; the way
    on which the new mode sequence stays valid wins (ties: the one closer to ``prefer``)."""
    import scipy.sparse as sp_

    from ..core.continuation import ContinuationPoint

    sp = SignatureProblem(problem, bvp, p, params, factors, orbit_settings)
    sp.set_reference(U, p)
    cp = sp.continuation_problem()
    u = sp.join(U, p)
    J = cp.jacobian(u)
    rng = np.random.default_rng(0)
    r = rng.standard_normal(J.shape[1])
    try:
        from ..core.newton import solve_linear

        t = solve_linear(sp_.vstack([J, sp_.csr_matrix(r[None, :])], format="csc"),
                         np.append(np.zeros(J.shape[0]), 1.0))
    except np.linalg.LinAlgError:
        return prefer
    t = t / np.linalg.norm(t)
    scores = {}
    for sgn in (1.0, -1.0):
        pt = ContinuationPoint(0, 0, u, sgn * t, {}, 0.0, 0)
        ub, _ = _step_beyond(sp, cp, pt, delta)
        scores[sgn] = _n_invalid(sp.validity(ub))
    pref = 1.0 if prefer is None else (1.0 if float(np.dot(prefer, t)) >= 0 else -1.0)
    if scores[1.0] == scores[-1.0]:
        return pref * t
    return t if scores[1.0] < scores[-1.0] else -t


def _replace(settings, **kw):
    import dataclasses

    return dataclasses.replace(settings, **kw)


def _step_beyond(sp, cp, pt, delta):
    """Solve the old BVP at arclength ``delta`` beyond point ``pt`` along its tangent."""
    t = np.asarray(pt.tangent, float)
    u0 = np.asarray(pt.u, float)

    def fun(u):
        return np.append(cp.residual(u), t @ (u - u0) - delta)

    def jac(u):
        import scipy.sparse as sp_

        return sp_.vstack([cp.jacobian(u), sp_.csr_matrix(t[None, :])], format="csc")

    res = newton(fun, jac, u0 + delta * t, tol=1e-11, max_iter=20)
    return (res.x if res.converged else u0 + delta * t), t


def _new_signature(problem, sp, U, p, orbit_settings, monitors_fn, k_per):
    """Read the mode sequence beyond a change by simulating one orbit period, pose and converge the BVP."""
    bvp_old = sp.bvp
    X0, _ = bvp_old.unpack(U)[0]
    z0 = X0[0].copy()
    mode0 = bvp_old.signature[0].mode
    try:
        res, fake = _one_period(problem, p, z0, mode0, k=k_per)
        from .bvp import signature_from_steady

        sig, times = signature_from_steady(problem.system, fake)
    except Exception as exc:  # e.g. Zeno chatter right at a tangency: the caller steps further
        _LAST_FAILURE[0] = f"{type(exc).__name__}: {exc}"
        return None
    bvp = HybridOrbitBVP(problem.system, sig, ntst=orbit_settings.ntst, ncol=orbit_settings.ncol, monitors=monitors_fn)
    parts = []
    segs = [s for s in fake.segments if s.duration > 0]
    from ..simulation.simulator import _segment_states

    tab = res._tables()
    for c, seg in zip(bvp.colls, segs):
        tt = seg.t0 + c.basis_times() * seg.duration
        Z = _segment_states(problem.system, p, seg, tt, tab if seg.dense is None else None)
        parts.append((Z, seg.duration))
    drift = ~problem.system.periodic_mask
    off = parts[0][0][0].copy()
    parts = [(Z - np.where(drift, off, 0.0)[None, :], T) for Z, T in parts]
    U0 = bvp.pack(parts)
    # the newest (shortest) segment: the one a grazing has just inserted
    durs = bvp.durations(U0)
    k_new = int(np.argmin(durs))
    try:
        U1 = bvp.solve(U0, p, tol=1e-10, max_iter=30)
    except ConvergenceError:
        # near a fold the parameter is a bad coordinate: free it and hold the new
        # segment's duration instead
        U1 = _solve_holding_duration(bvp, U0, p, sp.ip, k_new)
        if U1 is None:
            return None
        U1, p = U1
    if orbit_settings.adapt_mesh:
        bvp, U1 = bvp.remesh(U1)
        try:
            U1 = bvp.solve(U1, p)
        except ConvergenceError:
            return None
    return bvp, U1, p, k_new


def _solve_holding_duration(bvp, U0, p, ip, k):
    """Newton on the BVP with parameter ip free and the duration of segment k fixed."""
    import scipy.sparse as sp_

    T_idx = int(bvp.offsets[k]) + bvp.colls[k].nx
    T_fix = float(U0[T_idx])

    def split(v):
        pp = p.copy()
        pp[ip] = v[-1]
        return v[:-1], pp

    def fun(v):
        U, pp = split(v)
        return np.append(bvp.residual(U, pp), U[T_idx] - T_fix)

    def jac(v):
        U, pp = split(v)
        _, JU, Jp = bvp.evaluate(U, pp)
        row = sp_.csr_matrix(([1.0], ([0], [T_idx])), shape=(1, len(v)))
        return sp_.vstack([sp_.hstack([JU, sp_.csc_matrix(Jp[:, [ip]])]), row], format="csc")

    res = newton(fun, jac, np.append(U0, p[ip]), tol=1e-10, max_iter=30)
    if not res.converged:
        return None
    return split(res.x)


_KIND_LABEL = {"fold": "SN", "terminal": "EP"}
_LAST_FAILURE = [""]


def _record(sp, pt, branch, sid, orbit_settings):
    U, p = sp.split(pt.u)
    mu = sp.multipliers(pt.u)
    stable = bool(is_stable(mu, orbit_settings.stability_tol)) if len(mu) else True
    label, info = None, ""
    if pt.label:
        if pt.label.startswith("FP"):
            label, info = "SN", "fold"
        elif pt.label.startswith("GR:"):
            exit_name, seg = pt.label[3:].split("@")
            label, info = "GR", f"grazing: {exit_name} in segment {seg} ({sp.bvp.signature[int(seg)].mode})"
        elif pt.label.startswith("MS:"):
            what, seg = pt.label[3:].split("@")
            mode = sp.bvp.signature[int(seg)].mode
            label = "MS"
            info = (f"segment {seg} ({mode}) shrinks to zero duration" if what == "T" else
                    f"zero-duration visit after segment {seg} ({mode}) starts to last")
        elif pt.label.startswith("EP"):
            label, info = "EP", "end point"
        elif pt.label == "CP":
            label, info = "CP", "cusp: two fold curves meet (quadratic fold coefficient zero)"
        else:
            label, info = pt.label, pt.kind or ""
    mons = dict(pt.monitors)
    op = OrbitPoint(len(branch.points), float(pt.u[-sp.nf]), mons, np.asarray(mu), stable, sid, label, pt.kind, info)
    keep = label is not None or (len(branch.points) % max(1, orbit_settings.profile_every) == 0)
    if keep:
        op.U, op.pvec = U, p
    branch.points.append(op)
    if label is not None:
        branch.special.append(op)
    return op


def _describe(op, unit):
    mons = ", ".join(f"{k}={v:.6g}" for k, v in op.monitors.items() if k != "period")
    lab = f"  [{op.label}: {op.info}]" if op.label else ""
    mu = np.max(np.abs(op.multipliers)) if len(op.multipliers) else 0.0
    return f"{op.index:5d}  {op.param:.9g} {unit}  {mons}  |mu|max={mu:.4g} {'stable' if op.stable else 'unstable'}{lab}"


# --------------------------------------------------------------------------
# branch switching at a period doubling
# --------------------------------------------------------------------------
def period_doubling_start(problem, bvp: HybridOrbitBVP, U, pvec, *, orbit_settings=OrbitSettings(),
                          k=1, eps=1e-5):
    """Start of the period-2k branch born at a period doubling of the period-k orbit ``(bvp, U)``.

    The doubled orbit (its mode sequence read from two simulated orbit periods) is a solution
    of the period-2k BVP; at the PD point that problem has a branch point, and the new branch
    leaves it along the critical Floquet eigenvector (multiplier -1), with opposite signs in
    the two halves.  That direction is built from two simulations started at the orbit's
    initial state +- eps times the eigenvector (the parameter does not change to first order:
    the tangent is for one free parameter).  Returns ``(bvp2, U2, tangent0)`` for
    :func:`continue_orbits` (``start=(bvp2, U2)``, ``tangent0=...``, ``period_k=2k``)."""
    from .floquet import monodromy

    system = problem.system
    M = monodromy(bvp, U, pvec)
    per = system.periodic_mask
    w, V = np.linalg.eig(M[np.ix_(per, per)])
    j = int(np.argmin(np.abs(w + 1.0)))
    if abs(w[j] + 1.0) > 1e-2:
        raise InputError(f"no Floquet multiplier near -1 at this point (closest {w[j]:.4g}); start from a PD point")
    v = np.zeros(system.n)
    v[per] = np.real(V[:, j])
    v /= np.linalg.norm(v)
    X0, _ = bvp.unpack(U)[0]
    z0 = X0[0].copy()
    mode0 = bvp.signature[0].mode
    monitors_fn = getattr(problem, "orbit_monitors", None)

    def doubled(z):
        res, fake = _one_period(problem, pvec, z, mode0, k=2 * k)
        from .bvp import signature_from_steady

        sig, _ = signature_from_steady(system, fake)
        return res, fake, sig

    res0, fake0, sig0 = doubled(z0)
    bvp2 = HybridOrbitBVP(system, sig0, ntst=orbit_settings.ntst, ncol=orbit_settings.ncol, monitors=monitors_fn)

    def pack(res, fake):
        from ..simulation.simulator import _segment_states

        tab = res._tables()
        segs = [s for s in fake.segments if s.duration > 0]
        parts = []
        for c, seg in zip(bvp2.colls, segs):
            tt = seg.t0 + c.basis_times() * seg.duration
            parts.append((_segment_states(system, pvec, seg, tt, tab), seg.duration))
        drift = ~per
        off = parts[0][0][0].copy()
        return bvp2.pack([(Z - np.where(drift, off, 0.0)[None, :], T) for Z, T in parts])

    U2 = bvp2.solve(pack(res0, fake0), pvec)
    rp, fp, sp_ = doubled(z0 + eps * v)
    rm, fm, sm = doubled(z0 - eps * v)
    if tuple(sp_) != tuple(sig0) or tuple(sm) != tuple(sig0):
        raise InputError("the period-doubled orbit changes its mode sequence within the switching perturbation; "
                         "start from a PD point away from grazing")
    dU = pack(rp, fp) - pack(rm, fm)
    w_scale = 1.0 / math.sqrt(bvp2.n_unknowns)
    t0 = np.append(dU * w_scale, 0.0)
    t0 /= np.linalg.norm(t0)
    return bvp2, U2, t0
