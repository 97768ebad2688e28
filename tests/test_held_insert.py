"""Restarts at a grazing that inserts an impact, with the impact's depth held and the parameter free.

The system: a damped oscillator x'' + c x' + x = +-F (a square wave of period T: +F in mode
``on`` for the first half, -F in ``off`` for the second) with a rigid stop at x = d (restitution
r).  Along its one-impact family (an impact in ``on``), going up in T, the orbit grazes the stop in
the ``off`` half at T_g = 8.7062765: the family with a second impact in ``off`` is born there, but
on the side the branch came from (a nonsmooth fold: it exists for T < T_g only, and turns at an
ordinary fold near T = 8.276 back up).  The mirror of the nonsmooth fold is the same system
written in the parameter Tn = -T: its grazing is reached going down and the new family lies
above it.  An ordinary crossing: the README's soft stop going down in T from its orbit without
contact, where a contact phase is inserted and its family lies beyond the grazing.

:func:`~hybridcont.orbits.restarts.held_insert_candidates` poses the inserted impact with its
crossing rate (the contact phase: its duration) held small and T free; the side it lands on is
checked against simulation (one period from the candidate's orbit at the candidate's parameters
returns to it, through the new event), and :func:`~hybridcont.orbits.restarts.restart` must continue the branch from it in the
direction that leaves the grazing.
"""
from __future__ import annotations

import numpy as np
import pytest

from hybridcont import Parameter, SystemBuilder
from hybridcont.core.continuation import ContinuationSettings, HookAction, PseudoArclength, iterate
from hybridcont.model.problem import Problem
from hybridcont.orbits import restarts
from hybridcont.orbits.bvp import HybridOrbitBVP
from hybridcont.orbits.labels import Change
from hybridcont.orbits.signature import OrbitSettings, SignatureProblem
from hybridcont.simulation.simulator import SimulationOptions, simulate

OS = OrbitSettings(ntst=20, ncol=4)


def square_impact(mirror=False):
    """The square-wave forced oscillator with a stop; with ``mirror`` its period parameter is
    Tn = -T."""
    b = SystemBuilder("square_impact")
    x, v, s = b.states("x v s")
    c, F, d, r, q = b.parameters(Parameter("c", 0.1), Parameter("F", 1.0), Parameter("d", 1.2), Parameter("r", 0.8),
                                 Parameter("Tn", -5.0) if mirror else Parameter("T", 5.0, bounds=(0, None)))
    T = -q if mirror else q
    b.mode("on", [v, -c * v - x + F, 1])
    b.mode("off", [v, -c * v - x - F, 1])
    b.guard("half", s - T / 2)
    b.guard("period", s - T)
    b.guard("wall", x - d)
    b.transition("half", direction=+1, source="on", target="off")
    b.transition("period", direction=+1, source="off", target="on", reset={"s": s - T})
    for m in ("on", "off"):
        b.transition("wall", direction=+1, source=m, target=m, reset={"v": -r * v}, name="impact")
    b.poincare_section("period")
    b.forcing_period(T)
    return Problem(b.build(), name="square_impact", time_unit=1.0)


def _located(P, q0, direction, q_range, pv=(0.1, 1.0, 1.2, 0.8), mode0="on"):
    """The first mode-sequence change met from the attractor at parameter q0 (LocatedChange);
    the parameter is the system's last one."""
    name = P.system.parameters[-1].name
    pv = np.array(list(pv) + [q0])
    res = simulate(P.system, pv, [0.0, 0.0, 0.0], periods=400, mode0=mode0,
                   options=SimulationOptions(stop_at_steady=True, min_periods=5, steady_tol=1e-12))
    assert res.steady is not None and res.steady.k == 1
    bvp, U0 = HybridOrbitBVP.from_simulation(res, ntst=OS.ntst, ncol=OS.ncol)
    U = bvp.solve(U0, pv)
    sp = SignatureProblem(P, bvp, pv, [name], [1.0], OS)
    sp.set_reference(U, pv)
    st = ContinuationSettings(ds=0.05, ds_max=0.3, max_steps=200, direction=direction, bounds={name: q_range},
                              direction_monitor=name, detect_branch_points=False)
    hook = (lambda pt: HookAction.RESTART if isinstance(pt.label, Change) else None)
    pts = list(iterate(sp.continuation_problem(), PseudoArclength(), st, sp.join(U, pv),
                       test_functions=sp.test_functions(), callback=hook))
    pt = pts[-1]
    assert isinstance(pt.label, Change) and pt.label.kind == "guard"
    return restarts.LocatedChange(P, sp, pt, pt.label, OS, 1, None, None, pts[-2])


def _periodic_by_simulation(P, bvp, U, pv):
    """One period simulated from the orbit's start returns to it, through the orbit's own events."""
    parts = bvp.unpack(U)
    z0 = parts[0][0][0]
    period = float(sum(T for _, T in parts))
    res = simulate(P.system, pv, z0, t_end=period, mode0=bvp.signature[0].mode)
    events = [(sg.mode, sg.exit) for sg in res.segments if sg.duration > 0]
    return float(np.max(np.abs(res.z_final[:2] - z0[:2]))), events


def _first_valid(lc):
    for how, cand, why in restarts.held_insert_candidates(lc, {}):
        if why is None and restarts.not_hybrid(*_sp_u(lc, cand)) is None:
            return how, cand
    raise AssertionError("no valid candidate with the depth held")


def _sp_u(lc, cand):
    bvp, U, p, _ = cand
    sp = SignatureProblem(lc.problem, bvp, p, lc.sp.params, lc.sp.factors, OS)
    sp.set_reference(U, p)
    return sp, U, sp.join(U, p)


@pytest.mark.parametrize("case", ["fold-down", "fold-up (mirror)", "crossing"])
def test_inserted_excursion_posed_with_its_depth_held_lands_on_the_family_side(case):
    """At the nonsmooth fold the new family lies on the side the branch came from (below T_g in
    T, above it in Tn = -T); at an ordinary crossing (the README's soft stop going down in T from
    its orbit without contact: a contact phase is inserted where the linear orbit's amplitude
    reaches the stop, A / sqrt((1 - w^2)^2 + (c w)^2) = g, w = 2 pi / T) beyond it."""
    from scipy.optimize import brentq

    from test_restarts import _linear_amplitude, soft_stop

    if case == "crossing":
        P = soft_stop()
        lc = _located(P, 10.3, -1, (9.7, 10.3), pv=(0.1, 10.0, 0.5, 0.3), mode0="free")
        q_g, side, new_event = brentq(lambda T: _linear_amplitude(T) - 0.5, 9.5, 11.0), -1.0, ("contact", "hit")
    else:
        mirror = case.startswith("fold-up")
        P = square_impact(mirror)
        sign = -1.0 if mirror else 1.0
        lc = _located(P, sign * 5.0, int(sign), (-9.5, -5.0) if mirror else (5.0, 9.5))
        q_g, side, new_event = sign * 8.70627649, -sign, ("off", "impact")
    assert lc.param == pytest.approx(q_g, rel=3e-7)
    how, cand = _first_valid(lc)
    bvp, U, p, _ = cand
    q1 = float(p[-1])
    assert side * (q1 - lc.param) > 0  # the side the family lives on
    assert abs(q1 - lc.param) < 1e-2 * abs(lc.param)
    # independent truth: a simulation from the orbit at its parameters is periodic, with the new event
    mismatch, events = _periodic_by_simulation(P, bvp, U, p)
    assert mismatch < 1e-7
    assert new_event in events


@pytest.mark.parametrize("mirror", [False, True], ids=["down", "up (mirror)"])
def test_restart_at_a_nonsmooth_fold_continues_back_away_from_the_grazing(monkeypatch, mirror):
    """The whole restart at the nonsmooth fold: the reading from simulation beyond the grazing and
    the candidates converged at fixed parameters beyond it find nothing valid (the new family does
    not exist there), the candidate with the depth held does: the branch goes on with it, back in
    the parameter (down in T; up in Tn = -T), and the first trial step leaves the grazing."""
    P = square_impact(mirror)
    sign = -1.0 if mirror else 1.0
    lc = _located(P, sign * 5.0, int(sign), (-9.5, -5.0) if mirror else (5.0, 9.5))
    res = restarts.restart(lc, restarts.BranchMemory())
    assert isinstance(res, restarts.Restart), getattr(res, "message", res)
    assert "held" in res.how
    assert sign * res.tangent[-1] < 0  # back: T decreasing along the new family
    sp, U, u = _sp_u(lc, (res.bvp, res.U, res.p, res.k_new))
    assert restarts.not_hybrid(sp, U, u) is None
    mismatch, events = _periodic_by_simulation(P, res.bvp, res.U, res.p)
    assert mismatch < 1e-7 and ("off", "impact") in events and ("on", "impact") in events


def test_no_branch_point_where_a_multiplier_passes_through_infinity():
    """Going down in T from T = 5 the branch folds at T = 3.545 and comes back up with an impact
    in ``off``, which loses its velocity and vanishes at the grazing T = 4.4051847 (the branch
    then goes on down without impacts): a multiplier grows without bound there (|mu| ~ 1e10 at the located
    points) and the BP test, the product of (mu - 1), changes sign through infinity.
    No branch emanates there (no multiplier near +1): the grazing is listed, a BP is not."""
    from hybridcont.orbits.driver import continue_orbits

    P = square_impact()
    pv = np.array([0.1, 1.0, 1.2, 0.8, 5.0])
    res = simulate(P.system, pv, [0.0, 0.0, 0.0], periods=400, mode0="on",
                   options=SimulationOptions(stop_at_steady=True, min_periods=5, steady_tol=1e-12))
    br = continue_orbits(P, pv, res, parameter="T", settings=ContinuationSettings(ds=0.05, ds_max=0.3, max_steps=200,
                                                                                   direction=-1),
                         orbit_settings=OrbitSettings(), bounds=(3.0, 5.0))
    labels = [(s.label, s.param) for s in br.special]
    grazings = [q for lab, q in labels if lab == "GR"]
    assert any(abs(q - 4.40518472) < 1e-6 for q in grazings), labels
    assert not [q for lab, q in labels if lab == "BP"], labels
    mu_max = max(float(np.max(np.abs(op.multipliers))) for op in br.points if abs(op.param - 4.40518472) < 1e-6)
    assert mu_max > 1e6  # the singularity is there
