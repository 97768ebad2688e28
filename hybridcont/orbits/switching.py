"""Branch switching at period doublings, and on which side new branches emanate.

* :func:`period_doubling_start` - the start of the period-2k branch born at a period doubling
  of a period-k orbit (any k: the period is read from the signature), for
  :func:`~hybridcont.orbits.driver.continue_orbits`.
* :func:`pd_emanation` - on which side of a period doubling the period-2k branch emanates and
  whether it is stable there (supercritical) or not (subcritical), from a few continuation steps
  along the emanating branch itself.
* :func:`fold_sides` - at a fold, the side on which the branch lies and the stability of its two
  halves.
* :class:`MergeTest` - the test function of a period-2m branch (a switched one, or a start that
  landed on a period-2m orbit) for the point where it merges with the period-m orbit (the PD of
  that orbit), and :func:`section_split`, the split between the orbit's two halves it reads.
"""
from __future__ import annotations

import math

import numpy as np

from ..core.bifurcation import is_stable, pd_test
from ..core.continuation import ContinuationPoint, ContinuationSettings, PseudoArclength, TestFunction, iterate
from ..errors import ConvergenceError, InputError
from .bvp import HybridOrbitBVP, signature_from_steady
from .restarts import forcing_periods, one_period, pack_simulated, step_beyond
from .signature import OrbitSettings, SignatureProblem

__all__ = ["period_doubling_start", "pd_emanation", "fold_sides", "MergeTest", "section_split"]


def period_doubling_start(problem, bvp: HybridOrbitBVP, U, pvec, *, orbit_settings=OrbitSettings(),
                          k=None, eps=1e-5):
    """Start of the period-2k branch born at a period doubling of the period-k orbit ``(bvp, U)``.

    ``k`` (the forcing periods of the orbit) is read from the signature when not given.  The
    doubled orbit (its mode sequence read from 2k simulated forcing periods) is a solution of
    the period-2k BVP; at the PD point that problem has a branch point, and the new branch
    leaves it along the critical Floquet eigenvector (multiplier -1), with opposite signs in
    the two halves.  That direction is built from two simulations started at the orbit's
    initial state +- eps times the eigenvector (the parameter does not change to first order:
    the tangent is for one free parameter).  Returns ``(bvp2, U2, tangent0)`` for
    :func:`~hybridcont.orbits.driver.continue_orbits` (``start=(bvp2, U2)``,
    ``tangent0=...``, ``period_k=2k``)."""
    from .floquet import monodromy

    system = problem.system
    k = int(k) if k else (forcing_periods(system, bvp.signature) or 1)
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
        res, fake = one_period(problem, pvec, z, mode0, k=2 * k)
        sig, _ = signature_from_steady(system, fake)
        return res, fake, sig

    res0, fake0, sig0 = doubled(z0)
    n_sec = forcing_periods(system, sig0)
    if n_sec and n_sec != 2 * k:
        raise InputError(f"the doubled orbit read at the PD passes the Poincare section {n_sec} times, not {2 * k}; "
                         f"start from a PD point away from grazing")
    bvp2 = HybridOrbitBVP(system, sig0, ntst=orbit_settings.ntst, ncol=orbit_settings.ncol, monitors=monitors_fn)
    U2 = bvp2.solve(pack_simulated(problem, bvp2, res0, fake0, pvec), pvec)
    rp, fp, sp_ = doubled(z0 + eps * v)
    rm, fm, sm = doubled(z0 - eps * v)
    if tuple(sp_) != tuple(sig0) or tuple(sm) != tuple(sig0):
        raise InputError("the period-doubled orbit changes its mode sequence within the switching perturbation; "
                         "start from a PD point away from grazing")
    dU = pack_simulated(problem, bvp2, rp, fp, pvec) - pack_simulated(problem, bvp2, rm, fm, pvec)
    # Newton at the PD (a pitchfork of the period-2k problem: singular there) leaves U2 a little way
    # along the new branch, to one side; the tangent points to that side, so the first steps do not
    # cross the branch point at once (where a step can fall onto the doubled period-k orbit: the
    # period-8 branch of the bouncing ball's cascade)
    d0 = section_split(system, bvp2, U2, 2 * k)
    d1 = section_split(system, bvp2, U2 + dU, 2 * k)
    if d0 is not None and d1 is not None and float(d0 @ (d1 - d0)) < 0.0:
        dU = -dU
    w_scale = 1.0 / math.sqrt(bvp2.n_unknowns)
    t0 = np.append(dU * w_scale, 0.0)
    t0 /= np.linalg.norm(t0)
    return bvp2, U2, t0


def _critical_outside_side(q_pd, q_before, mu_before, target, mu_at=None):
    """+1/-1: the side of the special point (in the main parameter) where the critical
    multiplier (the one through ``target``, +1 or -1) is outside the unit circle.  Given the
    multipliers ``mu_at`` at the point itself: the before side where more real multipliers lie
    beyond the unit circle on ``target``'s side there than at the point (the critical one is on
    it at the point; a step before it may have moved it far from ``target``: -1.86 next to
    -0.24, README soft stop in A at T = 8 s, PD at A = 0.196604194); else the side of the one
    nearest ``target`` at the point before."""
    if q_before is None or mu_before is None or not len(mu_before):
        return 0
    mu = np.asarray(mu_before)
    toward = 1 if q_pd > q_before else -1
    if mu_at is not None and len(mu_at):
        def beyond(m, tol):
            m = np.asarray(m, complex)
            real = np.abs(m.imag) <= 1e-9 * (1.0 + np.abs(m))
            return int(np.sum(real & (m.real * target > 0) & (np.abs(m) > 1.0 + tol)))

        return -toward if beyond(mu, 0.0) > beyond(mu_at, 1e-3) else toward
    m = mu[int(np.argmin(np.abs(mu - target)))]
    return toward if abs(m) < 1.0 else -toward


def _side_word(parameter, q, side, unit=""):
    u = f" {unit}" if unit else ""
    return f"{parameter} {'>' if side > 0 else '<'} {q:.9g}{u}"


def pd_emanation(problem, bvp, U, pvec, *, parameter, factor, settings, orbit_settings, q_before=None,
                 mu_before=None, unit="", mu_at=None):
    """On which side of a period doubling of ``(bvp, U)`` the period-2k branch emanates, and
    whether it is stable there.  A few pseudo-arclength steps are taken along the emanating
    branch (from :func:`period_doubling_start`) until the main parameter has moved clearly; the
    side is the sign of that motion and the stability that of the last point.  Supercritical
    when the branch emanates where the critical multiplier of the period-k orbit is outside the
    unit circle (the side the period-k orbit lost a multiplier through -1), subcritical
    otherwise.  Returns ``(side, stable, text)`` (side 0 and a reason when it cannot tell)."""
    system = problem.system
    ip = system.parameter_names.index(parameter)
    q_pd = float(pvec[ip] / factor)
    try:
        bvp2, U2, t0 = period_doubling_start(problem, bvp, U, pvec, orbit_settings=orbit_settings)
        sp = SignatureProblem(problem, bvp2, pvec, [parameter], [factor], orbit_settings)
        sp.set_reference(U2, pvec)
        ds = 0.25 * min(settings.ds, 0.2 * settings.ds_max)  # short steps: the next doubling may be close
        st = ContinuationSettings(ds=ds, ds_min=min(settings.ds_min, ds), ds_max=settings.ds_max, max_steps=20,
                                  newton_tol=settings.newton_tol, newton_max_iter=settings.newton_max_iter,
                                  direction_monitor=parameter, detect_folds=False, detect_branch_points=False)
        cp = sp.continuation_problem()
        # At the PD the period-2k problem has a branch point (the period-k orbit traversed twice
        # crosses the new branch): a tangent computed from the Jacobian there is not unique, and
        # the first continuation step can follow either branch, as rounding decides.  The doubled
        # period-k orbit has no component along the antisymmetric t0, so the orbit pinned at a
        # small amplitude along it (Newton with t0 . (u - u0) = a, the parameter free) lies on the
        # new branch.
        u1 = None
        at_pd = ContinuationPoint(0, 0, sp.join(U2, pvec), t0, {}, 0.0, 0)
        for a in (ds, 0.1 * ds, 0.01 * ds):
            u1 = step_beyond(sp, cp, at_pd, a, strict=True)[0]
            if u1 is not None:
                break
        if u1 is None:  # no pinned point (a degenerate PD): from the PD itself, checked by the split below
            u1 = sp.join(U2, pvec)
        moved = None
        for pt in iterate(cp, PseudoArclength(), st, u1, tangent0=t0):
            dq = float(pt.u[-1]) - q_pd
            if _half_split(bvp2, sp.split(pt.u)[0]) <= SPLIT_TOL:
                # back on the doubled period-k orbit (it crosses the new branch at the PD): no answer
                return 0, None, "period doubling (the side of the new branch is not resolved: the steps fell back " \
                                "onto the period-k orbit)"
            # far enough that the new orbit's multiplier born at +1 has clearly left the unit circle
            mu = sp.multipliers(pt.u)
            if pt.index >= 1 and abs(dq) > 1e-6 * (1.0 + abs(q_pd)) and \
                    float(np.min(np.abs(np.abs(mu) - 1.0))) > 1e-4:
                moved = pt
                break
        if moved is None:
            return 0, None, "period doubling (the side of the new branch is not resolved within 20 steps)"
    except Exception as exc:  # an annotation of the PD: it never ends the run
        return 0, None, f"period doubling (the side of the new branch is not determined: {type(exc).__name__}: {exc})"
    side = 1 if float(moved.u[-1]) > q_pd else -1
    mu = sp.multipliers(moved.u)
    stable = bool(is_stable(mu, orbit_settings.stability_tol))
    k = forcing_periods(system, bvp.signature) or 1
    outside = _critical_outside_side(q_pd, q_before, mu_before, -1.0, mu_at)
    crit = "" if outside == 0 else (" (supercritical)" if side == outside else " (subcritical)")
    text = (f"period doubling: the period-{2 * k} branch emanates towards {_side_word(parameter, q_pd, side, unit)}, "
            f"{'stable' if stable else 'unstable'} there{crit}")
    return side, stable, text


SPLIT_TOL = 1e-7  # two halves of a period-2k orbit closer than this (relative) are one period-k orbit twice


def _half_split(bvp2, U):
    """How far apart the two halves of a period-2k orbit are (the states at the starts of the two
    halves, relative to the orbit's size); 0 on the period-k orbit traversed twice, inf when the
    halves' mode sequences differ."""
    sig = tuple(bvp2.signature)
    S = len(sig) // 2
    if S == 0 or len(sig) % 2 or sig[:S] != sig[S:]:
        return math.inf
    parts = bvp2.unpack(U)
    per = np.asarray(bvp2.system.periodic_mask, dtype=bool)
    a, b = np.asarray(parts[0][0][0])[per], np.asarray(parts[S][0][0])[per]
    scale = 1.0 + max(float(np.max(np.abs(X[:, per]))) for X, _ in parts)
    return float(np.max(np.abs(a - b))) / scale


def fold_sides(q_fold, before, after, parameter, unit="", side=None):
    """The side of a fold on which the branch lies (that of the points before and after it, or
    ``side`` = +1/-1 where given) and the stability of the two halves: a one-line description."""
    if before is None or after is None:
        return "fold"
    if side is None:
        side = 1 if before.param > q_fold else -1
    def word(op):
        n = int(np.sum(np.abs(np.asarray(op.multipliers)) > 1.0 + 1e-7))
        return "stable" if op.stable else f"unstable ({n} multiplier{'s' if n != 1 else ''} outside)"
    return (f"fold: the branch turns back, both halves at {_side_word(parameter, q_fold, side, unit)}; "
            f"{word(before)} before, {word(after)} after")


def section_split(system, bvp, U, k):
    """The split between the two halves of a period-k orbit (k even): the state just after the
    (k/2)-th pass through the Poincare section minus the initial state (periodic coordinates,
    relative to the initial state's size).  It vanishes where the orbit is the period-k/2 orbit
    traversed twice, and changes sign on the copy shifted by k/2 forcing periods.  None when k is
    odd, the system has no section, or the orbit's transitions pass it fewer than k/2 times."""
    if k < 2 or k % 2 or system.poincare is None:
        return None
    sig = bvp.signature
    for i in range(len(sig) - 1):
        if forcing_periods(system, sig[:i + 1]) == k // 2:
            per = np.asarray(system.periodic_mask, dtype=bool)
            parts = bvp.unpack(U)
            z0 = np.asarray(parts[0][0][0], float)[per]
            zh = np.asarray(parts[i + 1][0][0], float)[per]
            return (zh - z0) / (1.0 + float(np.max(np.abs(z0))))
    return None


REF_MIN = 1e-4  # the split (relative) from which its direction is the merge test's reference
VALID_MAX = 1e-4  # a located zero of the merge test with a larger split (relative) is no merge


class MergeTest:
    """Test function for the merge of a period-k branch (k = 2m) with the period-m orbit.

    Near the merge (a PD of the period-m orbit, a pitchfork of the period-k problem) the split
    between the orbit's halves (:func:`section_split`) is proportional to the arclength along the
    period-k branch: it goes through zero there, and the branch goes on as the copy shifted by m
    forcing periods (the same orbits again, traversed back to where it came from), or a step
    lands on the period-m orbit traversed twice (split zero to rounding), which crosses the
    period-k branch there.  The test is the split's component along its direction at the last
    recorded point, less ``tol``: it changes sign on both routes and is located like any event
    (between a point of the period-k branch and the first beyond), where the split has fallen to
    ``tol`` (relative): the parameter there is that of the merge to second order.  Call
    :meth:`update` with every recorded point (the direction follows the branch); before the first
    point with a clear split (a switched branch starts at the merge itself) the test is +1."""

    label = "MERGE"

    def __init__(self, system, k, tol=SPLIT_TOL):
        self.system, self.k, self.tol = system, int(k), float(tol)
        self.ref = None

    @classmethod
    def for_orbits(cls, system, k):
        """A MergeTest for period-k orbits of ``system``, or None where none can merge (k odd)."""
        return cls(system, k) if k >= 2 and k % 2 == 0 and system.poincare is not None else None

    def split(self, sp, u):
        return section_split(self.system, sp.bvp, sp.split(u)[0], self.k)

    def value(self, sp, u):
        d = None if self.ref is None else self.split(sp, u)
        return 1.0 if d is None else float(d @ self.ref) - self.tol

    def update(self, sp, u):
        """Follow the split's direction to the point ``u``; the first direction is taken where the
        split is clear (REF_MIN: next to a branch point the split is rounding noise of any sign)."""
        d = self.split(sp, u)
        n = 0.0 if d is None else float(np.linalg.norm(d))
        if n > (REF_MIN if self.ref is None else 10.0 * self.tol):
            self.ref = d / n

    def valid(self, sp, u):
        """A located zero is the merge only where the split has vanished there (not where its
        direction turned against the reference: rounding at the first points of a switched branch,
        or a restart onto the other orientation)."""
        d = self.split(sp, u)
        return d is not None and float(np.max(np.abs(d))) <= VALID_MAX

    def test_function(self, sp):
        return TestFunction(self.label, lambda pt: self.value(sp, pt.u), validate=lambda pt: self.valid(sp, pt.u),
                            uses_tangent=False, terminal=True)


def merge_point(problem, sp, u, *, k, toward, reach, settings, orbit_settings):
    """The merge of a period-k branch (k = 2m) located precisely, from a point ``u`` of the
    branch's problem ``sp`` near it (on either family): the period-doubling point of the period-m
    orbit, traversed twice.  The first half of the orbit at ``u`` (its mode sequence must repeat
    in the second half) is converged as a period-m orbit and continued in the main parameter, at
    most ``reach`` (display units) from ``u``'s value, first the way ``toward`` (+1/-1), until its
    PD test (a multiplier through -1) changes sign; the located PD orbit, doubled, is returned as
    a point of ``sp`` (``None`` where the halves differ, no PD is found within reach, or a solve
    fails: the caller keeps its own estimate).  The event on the period-k problem (the split
    through zero) is located near a pitchfork of that problem, where its Jacobian is nearly
    singular and a step may jump onto the crossing family; the period-m problem is regular
    there, so its PD is located to the core's event tolerance."""
    system = problem.system
    bvp = sp.bvp
    sig = tuple(bvp.signature)
    S = len(sig) // 2
    if S == 0 or len(sig) % 2 or sig[:S] != sig[S:] or forcing_periods(system, sig[:S]) != k // 2:
        return None
    c1, c2 = bvp.colls[:S], bvp.colls[S:]
    if any(a.ntst != b.ntst or a.ncol != b.ncol or not np.array_equal(a._mesh, b._mesh) for a, b in zip(c1, c2)):
        return None
    try:
        U, p = sp.split(u)
        parts = bvp.unpack(U)
        bvp_m = HybridOrbitBVP(system, sig[:S], ntst=[c.ntst for c in c1], ncol=[c.ncol for c in c1],
                               meshes=[c._mesh for c in c1], monitors=getattr(problem, "orbit_monitors", None))
        U_m = bvp_m.solve(bvp_m.pack(parts[:S]), p)
        spm = SignatureProblem(problem, bvp_m, p, sp.params[:1], sp.factors[:1], orbit_settings)
        spm.set_reference(U_m, p)
        cp = spm.continuation_problem()
        q0 = float(p[sp.ip] / sp.factors[0])
        pd = TestFunction("PD", lambda pt: float(np.real(pd_test(spm.multipliers(pt.u)))), uses_tangent=False,
                          terminal=True)
        ds = max(min(settings.ds, 0.25 * reach), settings.ds_min)
        found = []
        for sign in (toward, -toward):
            st = ContinuationSettings(ds=ds, ds_min=min(settings.ds_min, 1e-3 * ds), ds_max=max(ds, 0.5 * reach),
                                      max_steps=40, newton_tol=settings.newton_tol,
                                      newton_max_iter=settings.newton_max_iter, direction=int(sign),
                                      direction_monitor=sp.params[0], detect_folds=False, detect_branch_points=False,
                                      bounds={sp.params[0]: (q0 - reach, q0 + reach)})
            for pt in iterate(cp, PseudoArclength(), st, spm.join(U_m, p), test_functions=[pd]):
                if pt.label == "PD":
                    found.append(pt.u)
                    break
    except (ConvergenceError, InputError, np.linalg.LinAlgError, ValueError, RuntimeError):
        # a refinement only (a solve failed, CasADi refused a point): the located estimate stands
        return None
    if not found:
        return None
    Um, pm = spm.split(min(found, key=lambda v: abs(float(v[-1]) - q0)))  # the PD nearest to the estimate
    half = bvp_m.unpack(Um)
    # the second traversal starts where the first ends: drift coordinates (a capsule's position)
    # go on from the first half's end, they do not start again from its start
    shift = np.zeros(system.n)
    drift = ~np.asarray(system.periodic_mask, bool)
    shift[drift] = half[-1][0][-1][drift] - half[0][0][0][drift]
    U2 = bvp.pack(half + [(X + shift[None, :], T) for X, T in half])
    try:  # converged on the period-k problem (nearly singular at the merge: the guess stands if it fails)
        U2 = bvp.solve(U2, pm)
    except (ConvergenceError, InputError, np.linalg.LinAlgError, ValueError, RuntimeError):
        pass
    return sp.join(U2, pm)
