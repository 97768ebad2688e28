"""Branch switching at period doublings, and on which side new branches emanate.

* :func:`period_doubling_start` - the start of the period-2k branch born at a period doubling
  of a period-k orbit (any k: the period is read from the signature), for
  :func:`~hybridcont.orbits.driver.continue_orbits`.
* :func:`pd_emanation` - on which side of a period doubling the period-2k branch emanates and
  whether it is stable there (supercritical) or not (subcritical), from a few continuation steps
  along the emanating branch itself.
* :func:`fold_sides` - at a fold, the side on which the branch lies and the stability of its two
  halves.
"""
from __future__ import annotations

import math

import numpy as np

from ..core.bifurcation import is_stable
from ..core.continuation import ContinuationPoint, ContinuationSettings, PseudoArclength, iterate
from ..errors import InputError
from .bvp import HybridOrbitBVP, signature_from_steady
from .restarts import forcing_periods, one_period, pack_simulated, step_beyond
from .signature import OrbitSettings, SignatureProblem

__all__ = ["period_doubling_start", "pd_emanation", "fold_sides"]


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
    w_scale = 1.0 / math.sqrt(bvp2.n_unknowns)
    t0 = np.append(dU * w_scale, 0.0)
    t0 /= np.linalg.norm(t0)
    return bvp2, U2, t0


def _critical_outside_side(q_pd, q_before, mu_before, target):
    """+1/-1: the side of the special point (in the main parameter) where the critical
    multiplier (the one nearest ``target``, +1 or -1) is outside the unit circle."""
    if q_before is None or mu_before is None or not len(mu_before):
        return 0
    mu = np.asarray(mu_before)
    m = mu[int(np.argmin(np.abs(mu - target)))]
    toward = 1 if q_pd > q_before else -1
    return toward if abs(m) < 1.0 else -toward


def _side_word(parameter, q, side, unit=""):
    u = f" {unit}" if unit else ""
    return f"{parameter} {'>' if side > 0 else '<'} {q:.9g}{u}"


def pd_emanation(problem, bvp, U, pvec, *, parameter, factor, settings, orbit_settings, q_before=None,
                 mu_before=None, unit=""):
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
    outside = _critical_outside_side(q_pd, q_before, mu_before, -1.0)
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
