"""The restart strategy (hybridcont.orbits.restarts) on synthetic corners with exact answers.

Small hybrid systems, each built so that one kind of mode-sequence change happens at a known
parameter value and the orbits on both sides are known in closed form:

* **a swap of two events**: two switches at the phases ``pa`` and ``pb`` of the forcing; as
  ``pa`` passes ``pb = 3`` their order is exchanged;
* **a visit that starts to last**: entering mode ``a`` with ``x`` already above its exit guard
  ``x = c`` is a zero-duration visit; once ``x`` enters below ``c`` the visit lasts;
* **a double grazing**: the forced oscillator x'' + c x' + x = F cos(t) between two stops at
  x = +-1 touches both at once when its amplitude F / c reaches 1;
* **a change exactly at the Poincare section**: the first switch of the period moves through the
  section (``pa`` through 0): the first segment becomes a zero-duration visit attached to the
  section's transition.

In the switching systems ``x' = -x + u(mode)``, so the periodic orbit is the fixed point of an
explicit affine map.  Each test traces the branch through the change with
:func:`~hybridcont.orbits.driver.continue_orbits` and checks where the change is located, the
new signature, that the branch goes on in the direction of travel (no turn-back) and the orbit
beyond the change against the closed form (the oscillator: against simulation).  Two tests call
:func:`~hybridcont.orbits.restarts.restart` directly: with the simulation reading disabled the
swap is still found among the local changes, and with every candidate refused the refusal
names the parameter value, the signatures tried and why each was refused.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from hybridcont import Parameter, SystemBuilder
from hybridcont.core.continuation import ContinuationSettings, HookAction, PseudoArclength, iterate
from hybridcont.model.problem import Problem
from hybridcont.orbits import restarts
from hybridcont.orbits.bvp import HybridOrbitBVP
from hybridcont.orbits.driver import continue_orbits
from hybridcont.orbits.labels import Change
from hybridcont.orbits.signature import OrbitSettings, SignatureProblem
from hybridcont.simulation.simulator import SimulationOptions, simulate
from reference_problems import switches_system, switches_x0

TWO_PI = 2 * math.pi
OS = OrbitSettings(ntst=10, ncol=4)  # collocation error of the exponentials below 1e-10


def _settings(direction=1, **kw):
    base = dict(ds=0.1, ds_max=0.3, max_steps=100, direction=direction)
    base.update(kw)
    return ContinuationSettings(**base)


# --------------------------------------------------------------------------
# synthetic systems and their closed forms
# --------------------------------------------------------------------------
def switches():
    """The switching system of tests/reference_problems.py (switches at phases pa, pb)."""
    return Problem(switches_system(), name="switches", time_unit=1.0)


def visit(pa=0.3, c=0.5):
    """x' = -x + u: u = 0 in n, 2 in a, 1 in w; n -> a at th = pa, a -> w when x reaches c (from
    below), w -> n at the section th = 2 pi.  Entering a with x > c fires at once (a visit)."""
    b = SystemBuilder("visit")
    x, th = b.states("x th")
    pa_, c_ = b.parameters(Parameter("pa", pa), Parameter("c", c))
    b.mode("n", [-x, 1])
    b.mode("a", [-x + 2, 1])
    b.mode("w", [-x + 1, 1])
    b.guard("ga", th - pa_)
    b.guard("up", x - c_)
    b.guard("period", th - TWO_PI)
    b.transition("ga", direction=+1, source="n", target="a", name="a_on")
    b.transition("up", direction=+1, source="a", target="w", name="up")
    for m in ("n", "a", "w"):
        b.transition("period", direction=+1, source=m, target="n", reset={"th": th - TWO_PI}, name="period")
    b.poincare_section("period")
    b.forcing_period(TWO_PI)
    return Problem(b.build(), name="visit", time_unit=1.0)


def visit_change(c=0.5):
    """pa where the visit of a starts to last: x(pa) = c on the orbit with the visit,
    x0 e^{-pa} = c with x0 = 1 + (c - 1) e^{-(2 pi - pa)}."""
    from scipy.optimize import brentq

    return brentq(lambda pa: (1 + (c - 1) * math.exp(-(TWO_PI - pa))) * math.exp(-pa) - c, 0.01, 3.0, xtol=1e-15)


def visit_x0(pa, c=0.5):
    """x at the section of the periodic orbit (fixed-point iteration of the contraction)."""
    x0 = 1.0
    for _ in range(200):
        xa = x0 * math.exp(-pa)
        if xa >= c:
            x0 = 1 + (xa - 1) * math.exp(-(TWO_PI - pa))
        else:
            ta = math.log((2 - xa) / (2 - c))
            x0 = 1 + (c - 1) * math.exp(-(TWO_PI - pa - ta))
    return x0


def stops(F=0.1, c=0.2, e=0.5):
    """x'' + c x' + x = F cos(th), th' = 1, stops at x = 1 and x = -1 with restitution e; the free
    orbit x = (F / c) sin(th) touches both stops at once when F = c."""
    import casadi as ca

    b = SystemBuilder("stops")
    x, v, th = b.states("x v th")
    F_, c_, e_ = b.parameters(Parameter("F", F), Parameter("c", c), Parameter("e", e))
    b.mode("free", [v, -x - c_ * v + F_ * ca.cos(th), 1])
    b.guard("hi", x - 1)
    b.guard("lo", x + 1)
    b.guard("period", th - TWO_PI)
    b.transition("hi", direction=+1, source="free", target="free", reset={"v": -e_ * v}, name="hi")
    b.transition("lo", direction=-1, source="free", target="free", reset={"v": -e_ * v}, name="lo")
    b.transition("period", direction=+1, source="free", target="free", reset={"th": th - TWO_PI}, name="period")
    b.poincare_section("period")
    b.forcing_period(TWO_PI)
    return Problem(b.build(), name="stops", time_unit=1.0)


def _start(problem, pvec, z0, mode0):
    res = simulate(problem.system, pvec, z0, periods=80, mode0=mode0,
                   options=SimulationOptions(stop_at_steady=True, min_periods=5, steady_tol=1e-12))
    assert res.steady is not None and res.steady.k == 1
    return res


def _x0_on(branch, q, parameter_index=0):
    """x at the section on the branch point nearest to q with a stored profile, and its q."""
    pts = [p for p in branch.points if p.U is not None]
    op = min(pts, key=lambda p: abs(p.param - q))
    return branch.bvps[op.signature_id].unpack(op.U)[0][0][0][0], op.param


def _trace(P, pv, z0, mode0, parameter, bounds, **kw):
    return continue_orbits(P, pv, _start(P, pv, z0, mode0), parameter=parameter, settings=_settings(**kw),
                           orbit_settings=OS, bounds=bounds)


def _monotone(branch):
    q = branch.params
    return np.all(np.diff(q) >= -1e-12) or np.all(np.diff(q) <= 1e-12)


# --------------------------------------------------------------------------
# traced through the change
# --------------------------------------------------------------------------
def test_swap_of_two_events():
    br = _trace(switches(), np.array([1.0, 3.0]), [0.5, 0.0], "n", "pa", (0.5, 5.0))
    sigs = [s.describe() for s in br.signatures]
    assert sigs == ["n --a_on | a --b_on | ab --period", "n --b_on | b --a_on | ab --period"]
    ch = [s for s in br.special if s.change is not None]
    assert len(ch) == 1 and ch[0].param == pytest.approx(3.0, abs=1e-9)  # where pa = pb
    assert _monotone(br) and br.params[-1] == pytest.approx(5.0)  # on in the direction of travel
    for q in (2.0, 4.0, 4.8):
        x0, qq = _x0_on(br, q)
        assert x0 == pytest.approx(switches_x0(qq, 3.0), abs=1e-9)


def test_visit_that_starts_to_last():
    br = _trace(visit(), np.array([0.3, 0.5]), [0.9, 0.0], "n", "pa", (0.3, 2.0))
    sigs = [s.describe() for s in br.signatures]
    assert sigs[0] == "n --a_on -> [a] up | w --period"
    assert sigs[-1] == "n --a_on | a --up | w --period"
    ch = [s for s in br.special if s.change is not None]
    assert ch and ch[0].change.kind == "visit"
    assert ch[0].param == pytest.approx(visit_change(), abs=1e-9)
    assert _monotone(br) and br.params[-1] == pytest.approx(2.0)
    for q in (0.5, 1.2, 1.9):
        x0, qq = _x0_on(br, q)
        assert x0 == pytest.approx(visit_x0(qq), abs=1e-9)


def test_double_grazing():
    from hybridcont.orbits.bvp import SegmentSpec, Signature

    P = stops(F=0.18)
    pv = np.array([0.18, 0.2, 0.5])
    # the start: the free orbit x = (F / c) sin(th) in closed form (one segment, free --period)
    bvp = HybridOrbitBVP(P.system, Signature([SegmentSpec("free", "period")]), ntst=8, ncol=4)
    th = TWO_PI * bvp.colls[0].basis_times()
    X = np.column_stack([0.9 * np.sin(th), 0.9 * np.cos(th), th])
    br = continue_orbits(P, pv, (bvp, bvp.pack([(X, TWO_PI)])), parameter="F", settings=_settings(ds=0.02, ds_max=0.05),
                         orbit_settings=OrbitSettings(ntst=8, ncol=4), bounds=(0.18, 0.22))
    grazings = [s for s in br.special if s.label == "GR"]
    assert grazings and grazings[0].param == pytest.approx(0.2, abs=1e-8)  # amplitude F / c = 1
    last = br.signatures[br.points[-1].signature_id]
    exits = [sg.exit for sg in last] + [e for sg in last for _, e in sg.via]
    assert exits.count("hi") == 1 and exits.count("lo") == 1  # both stops hit once per period
    # the impacting orbits: below the grazing to their fold (the square-root branch of a grazing
    # bifurcation), then up to the range end; never the free orbit again
    after = br.points[grazings[0].index + 1:]
    assert all(len(br.signatures[p.signature_id]) == 3 for p in after)
    folds = [s for s in br.special if s.label == "SN"]
    assert len(folds) == 1 and 0.19 < folds[0].param < 0.2
    assert not any(s.label == "PD" for s in br.special)  # the PD test's sign change through infinity is no PD
    assert br.params[-1] == pytest.approx(0.22)
    # beyond the grazing the orbit is what a simulation from it keeps: period 1, same impacts
    op = [p for p in br.points if p.U is not None and p.param > 0.205][0]
    bvp = br.bvps[op.signature_id]
    z = bvp.unpack(op.U)[0][0][0]
    res = simulate(P.system, op.pvec, z, periods=8, mode0="free", options=SimulationOptions(steady_tol=1e-8))
    assert res.steady is not None and res.steady.k == 1
    assert np.max(np.abs(res.poincare_z[-1][:2] - z[:2])) < 1e-7
    assert sorted(s.exit for s in res.steady.segments) == sorted(exits)


def test_change_exactly_at_the_poincare_section():
    br = _trace(switches(), np.array([1.0, 3.0]), [0.5, 0.0], "n", "pa", (-1.0, 1.0), direction=-1)
    sigs = [s.describe() for s in br.signatures]
    assert sigs[0] == "n --a_on | a --b_on | ab --period"
    assert sigs[-1] == "a --b_on | ab --period -> [n] a_on"  # the first switch is now at the section
    ch = [s for s in br.special if s.change is not None]
    assert ch and ch[0].param == pytest.approx(0.0, abs=1e-9)
    assert _monotone(br) and br.params[-1] == pytest.approx(-1.0)
    for q in (0.5, -0.5):
        x0, qq = _x0_on(br, q)
        assert x0 == pytest.approx(switches_x0(qq, 3.0), abs=1e-9)


# --------------------------------------------------------------------------
# the restart on its own
# --------------------------------------------------------------------------
def _located(problem, pv, parameter, q_range, settings, held=None):
    """The first located change of the start orbit's signature: (LocatedChange input, sp).  With
    ``held`` ({parameter: value}), a curve: that parameter freed too and held by a monitor."""
    res = _start(problem, pv, [0.5, 0.0], "n")
    bvp, U0 = HybridOrbitBVP.from_simulation(res, ntst=OS.ntst, ncol=OS.ncol)
    U = bvp.solve(U0, pv)
    params = [parameter] + list(held or ())
    sp = SignatureProblem(problem, bvp, pv, params, [1.0] * len(params), OS)
    sp.set_reference(U, pv)
    st = settings.replace(bounds={parameter: q_range}, direction_monitor=parameter, detect_branch_points=False)
    hook = (lambda pt: HookAction.RESTART if isinstance(pt.label, Change) else None)
    pts = list(iterate(sp.continuation_problem(), PseudoArclength(), st, sp.join(U, pv),
                       test_functions=sp.test_functions(), callback=hook, active=held))
    pt = pts[-1]
    assert isinstance(pt.label, Change)
    return restarts.LocatedChange(problem, sp, pt, pt.label, OS, 1, None, None, pts[-2], held=held), sp


def test_swap_found_among_local_changes_without_simulation(monkeypatch):
    P = switches()
    lc, sp = _located(P, np.array([1.0, 3.0]), "pa", (0.5, 5.0), _settings())
    assert lc.param == pytest.approx(3.0, abs=1e-9)
    monkeypatch.setattr(restarts, "_simulated_signature", lambda *a, **k: "simulation disabled")
    res = restarts.restart(lc, restarts.BranchMemory())
    assert isinstance(res, restarts.Restart), getattr(res, "message", res)
    assert res.bvp.signature.describe() == "n --b_on | b --a_on | ab --period"
    assert res.tangent[-1] > 0  # on in the direction of travel: pa increasing
    pv = res.p
    assert res.bvp.unpack(res.U)[0][0][0][0] == pytest.approx(switches_x0(float(pv[0]), 3.0), abs=1e-8)


def test_refusal_names_parameter_signatures_and_reasons(monkeypatch):
    P = switches()
    lc, sp = _located(P, np.array([1.0, 3.0]), "pa", (0.5, 5.0), _settings())
    monkeypatch.setattr(restarts, "_simulated_signature", lambda *a, **k: "simulation disabled")
    import hybridcont.orbits.neighbours as nb

    orig = nb.neighbour_candidates

    def demotions_only(problem, bvp_old, U_old, p, index, **kw):
        # only segments turned into zero-duration visits (and compositions of those): none is a
        # valid orbit beyond the swap, each must be refused for a stated reason
        return [c for c in orig(problem, bvp_old, U_old, p, index, **kw) if c[0].startswith("demote")]

    monkeypatch.setattr(nb, "neighbour_candidates", demotions_only)
    res = restarts.restart(lc, restarts.BranchMemory())
    assert isinstance(res, restarts.Refusal)
    assert "pa = 3" in res.message and "simulation disabled" in res.message
    assert res.tried and all(why for _, _, why in res.tried)
    assert any("=>" in sig for sig, _, _ in res.tried)  # the signatures named by what changes


def test_false_alarm_once_per_sequence_and_test_and_never_back(monkeypatch):
    """Where the simulation beyond a located change reads the old sequence and the change's test
    is not on its invalid side there: a false alarm (go on with the old sequence), taken once per
    sequence and test at a point (another test firing at
    the same point gets its own), and refused where the old sequence beyond the point runs back
    along the points just computed (its branch folds there: a turn-back, never taken)."""
    import dataclasses

    P = switches()
    lc, sp = _located(P, np.array([1.0, 3.0]), "pa", (0.5, 5.0), _settings())
    U_s, p_s = sp.split(lc.point.u)
    # the simulation reads the old sequence everywhere; no local change is tried
    monkeypatch.setattr(restarts, "_simulated_signature", lambda problem, sp_, U, p, *a, **k: (sp_.bvp, U, p, 0))
    import hybridcont.orbits.neighbours as nb

    monkeypatch.setattr(nb, "neighbour_candidates", lambda *a, **k: [])
    # where the change's own test is on its invalid side beyond the point, a simulation reading
    # the old sequence is no evidence (a simulator's event tolerance): no false alarm, even where
    # the old sequence beyond the point is a valid hybrid orbit
    not_hybrid = restarts.not_hybrid
    monkeypatch.setattr(restarts, "not_hybrid", lambda *a, **k: None)
    assert not isinstance(restarts.restart(lc, restarts.BranchMemory()), restarts.FalseAlarm)
    monkeypatch.setattr(restarts, "not_hybrid", not_hybrid)
    # a test at its rounding level one restart step beyond the point (not on its invalid side there)
    invalid_beyond = restarts._invalid_beyond
    monkeypatch.setattr(restarts, "_invalid_beyond", lambda sp_, change, step, fac=10.0:
                        invalid_beyond(sp_, change, step, fac) and fac >= 10.0)
    # beyond the swap the old sequence has a segment of negative duration: no orbit, no false alarm
    res = restarts.restart(lc, restarts.BranchMemory())
    assert isinstance(res, restarts.Refusal)
    assert any(how == "the old sequence beyond the point" and why.startswith("not a hybrid orbit: segment 1 has duration -")
               for _, how, why in res.tried)
    # an old sequence that is a valid orbit beyond the point (as the simulation says): a false alarm
    monkeypatch.setattr(restarts, "not_hybrid", lambda *a, **k: None)
    mem = restarts.BranchMemory()
    assert isinstance(restarts.restart(lc, mem), restarts.FalseAlarm)
    assert not isinstance(restarts.restart(lc, mem), restarts.FalseAlarm)  # the same test again: not twice
    other = next(c for c in sp.tests if c[0] != lc.change and c[1] == "guard")[0]
    assert isinstance(restarts.restart(dataclasses.replace(lc, change=other), mem), restarts.FalseAlarm)
    # a branch whose computed points run on beyond the change (the old sequence folds back there)
    origin = restarts.orbit_coordinates(sp.bvp, U_s, p_s, dict(lc.point.monitors))
    beyond = restarts.step_beyond(sp, sp.continuation_problem(), lc.point, lc.orbit_settings.restart_step)[0]
    U_b, p_b = sp.split(beyond)
    probe = restarts.orbit_coordinates(sp.bvp, U_b, p_b, restarts._monitors_of(sp.bvp, U_b, p_b, sp))
    back = restarts.BranchMemory()
    back.set_signature(sp.bvp.signature)
    for e in (origin - (probe - origin), origin + 3 * (probe - origin), origin):
        back.add(e)
    res = restarts.restart(lc, back)
    assert isinstance(res, restarts.Refusal)
    assert any("turn-back" in why for _, _, why in res.tried)


@pytest.mark.parametrize("curve", [False, True], ids=["branch", "curve"])
@pytest.mark.parametrize("earlier_went", ["the same way", "the other way"])
def test_closed_only_along_an_earlier_stretch_travelled_the_same_way(monkeypatch, earlier_went, curve):
    """A candidate whose first step runs along an earlier piece of its own sequence closes the
    branch only if the branch went that way along the piece (it has come round); running along
    that piece against its direction is going back (a turn-back, refused), never 'closed'.  Seen
    on the capsule (fig5 at Pd = 205 mN): after a grazing that ends a stuck segment, the orbit
    without the contact fired the same guard at once and the next candidate (the sequence just
    left) ran back up along its own points; the run reported 'closed' with a quarter of the
    lower sheet missing.  The same tests hold on a curve (here pb freed and held at 3 by its
    monitor): the new sequence's trial step is taken along the curve's full tangent."""
    P = switches()
    lc, sp = _located(P, np.array([1.0, 3.0]), "pa", (0.5, 5.0), _settings(), held={"pb": 3.0} if curve else None)
    monkeypatch.setattr(restarts, "_simulated_signature", lambda *a, **k: "simulation disabled")
    seen = []
    orient = restarts.orient

    def recording(*a, **k):
        out = orient(*a, **k)
        seen.append(out[1])
        return out

    monkeypatch.setattr(restarts, "orient", recording)
    first = restarts.restart(lc, restarts.BranchMemory())
    assert isinstance(first, restarts.Restart), getattr(first, "message", first)
    U_s, p_s = sp.split(lc.point.u)
    origin = restarts.orbit_coordinates(sp.bvp, U_s, p_s, dict(lc.point.monitors))
    d = seen[-1] - origin  # the new sequence's first step from the change
    mem = restarts.BranchMemory()
    mem.set_signature(first.bvp.signature)  # piece 0: computed earlier with the new sequence
    line = [origin - d, origin + 3 * d] if earlier_went == "the same way" else [origin + 3 * d, origin - d]
    for e in line:
        mem.add(e)
    mem.new_piece(signature=sp.bvp.signature)  # piece 1: the old sequence, which led to the change
    for e in (origin - d + np.full_like(d, 1.0), origin):
        mem.add(e, new_stretch=not mem.pieces or mem.pieces[-1] != 1)
    res = restarts.restart(lc, mem)
    if earlier_went == "the same way":
        assert isinstance(res, restarts.Joins) and res.piece == 0
    else:
        assert not isinstance(res, restarts.Joins)
        assert any("against their direction" in why for _, _, why in res.tried)


def test_restart_of_a_curve_goes_on_the_way_the_branch_went_not_the_way_it_started():
    """Several free parameters (a curve, one monitor held fixed): the restart leaves the new
    piece's orientation to the core, which orients by the main parameter's sign.  That sign must
    be the branch's direction of travel at the change, which after a fold of the whole branch is
    the opposite of the direction the half started in.  Here the curve pb = 3 in (pa, pb) is
    traced from pa = 4.5 with direction +1 but a start tangent towards smaller pa (as on the
    sheet beyond a fold); beyond the swap at pa = pb = 3 the branch must go on down to the bound.
    Seen on the capsule (fig10's Vavg = 0 curve): after the fold at D = 0.445005 the new piece at
    a corner (D = 0.447868) was oriented down again, ran back into the corner and the run failed
    there."""
    P = switches()
    pv = np.array([4.5, 3.0])
    res = _start(P, pv, [0.5, 0.0], "n")
    bvp, U0 = HybridOrbitBVP.from_simulation(res, ntst=OS.ntst, ncol=OS.ncol)
    t0 = np.zeros(bvp.n_unknowns + 2)
    t0[-2] = -1.0  # towards smaller pa
    br = continue_orbits(P, pv, res, parameter="pa", settings=_settings(direction=1), orbit_settings=OS,
                         bounds=(0.5, 5.0), extra_parameters=["pb"], active={"pb": 3.0}, tangent0=t0)
    assert br.complete, br.message
    sigs = [s.describe() for s in br.signatures]
    assert sigs == ["n --b_on | b --a_on | ab --period", "n --a_on | a --b_on | ab --period"]
    assert _monotone(br) and br.params[-1] == pytest.approx(0.5)
    for q in (4.0, 2.0, 1.0):
        x0, qq = _x0_on(br, q)
        assert x0 == pytest.approx(switches_x0(qq, 3.0), abs=1e-9)


def test_orbit_distance_tells_a_continuation_from_another_orbit():
    """restarts.orbit_distance (the check that refuses a restart landing on another orbit family)
    on the forced harmonic oscillator's periodic orbits in closed form: the same orbit on two
    meshes is at the sampling's distance; the orbit at half the drive amplitude (the same ellipse
    at half size) is at the Hausdorff distance of the two exact closed curves (dense samples,
    scaled like the check), far above the check's threshold."""
    from scipy.spatial import cKDTree

    from hybridcont.orbits.bvp import HybridOrbitBVP
    from hybridcont.orbits.restarts import JUMP_TOL, orbit_distance
    from hybridcont.orbits.sequences import SegmentSpec, Signature
    from reference_problems import forced_harmonic, forced_harmonic_exact

    om, ze = 1.7, 0.05
    T = 2 * math.pi / om

    def orbit(amp, t):
        den = (1 - om ** 2) ** 2 + (2 * ze * om) ** 2
        z0 = (amp * (1 - om ** 2) / den, om * amp * 2 * ze * om / den)  # on the periodic orbit at t = 0
        x, v = forced_harmonic_exact(t, z0, omega=om, zeta=ze, amp=amp)
        return np.column_stack([x, v, t])

    def bvp_orbit(amp, ntst):
        bvp = HybridOrbitBVP(forced_harmonic(omega=om, zeta=ze, amp=amp), Signature([SegmentSpec("run", "period")]),
                             ntst=ntst)
        return bvp, bvp.pack([(orbit(amp, bvp.colls[0].basis_times() * T), T)])

    a, b, c = bvp_orbit(0.8, 10), bvp_orbit(0.8, 17), bvp_orbit(0.4, 13)
    assert orbit_distance(*a, *b) < 0.02
    t = np.linspace(0.0, T, 20001)
    A, B = orbit(0.8, t), orbit(0.4, t)
    both = np.vstack([A, B])
    span = both.max(axis=0) - both.min(axis=0)
    exact = max(cKDTree(B / span).query(A / span)[0].max(), cKDTree(A / span).query(B / span)[0].max())
    assert orbit_distance(*a, *c) == pytest.approx(exact, abs=5e-3)
    assert exact > 2 * JUMP_TOL
    assert orbit_distance(*a, *c, bound=JUMP_TOL) == math.inf and orbit_distance(*a, *b, bound=JUMP_TOL) < 0.02


# --------------------------------------------------------------------------
# a contact phase that vanishes at a grazing (and an impact that moves across the section)
# --------------------------------------------------------------------------
def soft_stop(A=0.3, g=0.5, c=0.1, k2=10.0):
    """The README's soft one-sided spring: x'' + c x' + x = A cos(2 pi s / T), plus k2 (x - g)
    in contact (x > g); the clock s is reset at the section s = T.  Without contact the orbit is
    the linear response of amplitude A / sqrt((1 - w^2)^2 + (c w)^2), w = 2 pi / T."""
    import casadi as ca

    b = SystemBuilder("soft_stop")
    x, v, s = b.states("x v s")
    c_, k2_, g_, A_, T_ = b.parameters(Parameter("c", c), Parameter("k2", k2), Parameter("g", g), Parameter("A", A),
                                       Parameter("T", 9.7, bounds=(0, None)))
    force = A_ * ca.cos(TWO_PI * s / T_)
    b.mode("free", [v, -c_ * v - x + force, 1])
    b.mode("contact", [v, -c_ * v - x - k2_ * (x - g_) + force, 1])
    b.guard("hit", x - g_)
    b.transition("hit", direction=+1, source="free", target="contact")
    b.transition("hit", direction=-1, source="contact", target="free")
    b.guard("period", s - T_)
    for m in ("free", "contact"):
        b.transition("period", direction=+1, source=m, target=m, reset={"s": s - T_})
    b.poincare_section("period")
    b.forcing_period(T_)
    return Problem(b.build(), name="soft_stop", time_unit=1.0)


def _linear_amplitude(T, A=0.3, c=0.1):
    w = TWO_PI / T
    return A / math.sqrt((1 - w * w) ** 2 + (c * w) ** 2)


def _entry_before_section(P, T):
    """Simulated steady state of the soft stop at period T: how long before the section the
    contact phase begins (negative: after it)."""
    pv = np.array([0.1, 10.0, 0.5, 0.3, T])
    res = simulate(P.system, pv, [0.1, 0.0, 0.0], periods=400, mode0="free",
                   options=SimulationOptions(stop_at_steady=True, min_periods=5, steady_tol=1e-13))
    s = res.steady.segments
    return s[-1].t1 - s[-1].t0 if s[-1].mode == "contact" else -(s[0].t1 - s[0].t0)


@pytest.mark.parametrize("direction", [1, -1], ids=["up", "down"])
@pytest.mark.parametrize("simulated", [True, False], ids=["simulation", "local-changes-only"])
def test_vanishing_contact_phase_goes_on_as_the_orbit_without_contact(monkeypatch, simulated, direction):
    """Going up in T the contact phase of the impacting orbit first moves across the section (the
    entry into contact, at the T where a simulation's steady state starts its contact at the section),
    then shrinks to nothing where the orbit's maximum reaches the stop: the grazing of the linear
    orbit, A / sqrt((1 - w^2)^2 + (c w)^2) = g in closed form.  Beyond it the old sequence's BVP has a
    twin with the contact run backwards (x < g in contact), from which a simulation falls back onto
    the impacting orbit and reads the old sequence: that is no false alarm.  The branch must go on
    up as the orbit without contact, a real orbit of the system.  With the simulation reading
    disabled (as on an unstable branch) the local changes alone must do it: the swap of the entry
    into contact with the section, then the contact phase - which straddles the orbit's start -
    excised with the orbit cut open elsewhere, posed with T moved ahead of the grazing (the old
    branch turns there like a square root, its beyond points do not move T).  Down in T from the
    orbit without contact the same changes come the other way: the grazing inserts a contact
    phase (without simulation: the excursion inserted where the guard grazes, spanning its
    quadratic model's crossings), then the entry into contact moves across the section."""
    from scipy.optimize import brentq

    if not simulated:
        monkeypatch.setattr(restarts, "_simulated_signature", lambda *a, **k: "simulation disabled")
    P = soft_stop()
    lo, hi = 9.7, 10.3
    pv = np.array([0.1, 10.0, 0.5, 0.3, lo if direction > 0 else hi])
    br = continue_orbits(P, pv, _start(P, pv, [0.1, 0.0, 0.0], "free"), parameter="T",
                         settings=_settings(ds=0.05, ds_max=0.3, direction=direction), orbit_settings=OrbitSettings(),
                         bounds=(lo, hi))
    T_cross = brentq(lambda T: _entry_before_section(P, T), 9.85, 9.86, xtol=1e-12)  # 9.85422936
    T_graze = brentq(lambda T: _linear_amplitude(T) - 0.5, 9.5, 11.0)  # 9.8929904526
    grazings = sorted((s for s in br.special if s.label == "GR" or (s.label == "MS" and "Poincare section" in s.info)),
                      key=lambda s: s.param)
    assert len(grazings) == 2  # the entry into contact across the section, the contact phase's end
    assert grazings[0].label == "MS" and grazings[1].label == "GR"  # moving across the section is no grazing
    assert grazings[0].param == pytest.approx(T_cross, rel=1e-7)  # to the discretisation error
    assert grazings[1].param == pytest.approx(T_graze, rel=3e-7)  # (one segment, 10 intervals: 1e-7)
    last = br.signatures[br.points[-1].signature_id].describe()
    assert (last == "free --period") if direction > 0 else ("contact" in last and len(last.split("|")) == 3)
    assert _monotone(br) and br.params[-1] == pytest.approx(hi if direction > 0 else lo)  # no turn-back
    assert br.complete
    for op in (p for p in br.points if p.U is not None):
        bvp = br.bvps[op.signature_id]
        parts = bvp.unpack(op.U)
        j = int(np.argmax([T for _, T in parts]))
        z0 = parts[j][0][len(parts[j][0]) // 2]  # inside the longest segment
        res = simulate(P.system, op.pvec, z0, t_end=float(sum(T for _, T in parts)), mode0=bvp.signature[j].mode)
        assert np.max(np.abs(res.z_final[:2] - z0[:2])) < 1e-6  # a real periodic orbit: no twin
        if op.param > T_graze + 1e-3:  # the linear response, at the section: Re X, -w Im X
            w = TWO_PI / op.param
            X = 0.3 / complex(1 - w * w, 0.1 * w)
            assert parts[0][0][0][:2] == pytest.approx([X.real, -w * X.imag], abs=1e-7)


def test_inserted_excursions_follow_the_exit_chains():
    """neighbours._insert on the soft stop: a contact phase inserted inside a free segment, or at
    its start as a zero-duration visit of free after the exit chain before it (for a segment
    alone, after its own chain); every sequence is a valid cycle of the system's transitions."""
    from hybridcont.orbits.bvp import SegmentSpec, Signature
    from hybridcont.orbits.neighbours import _insert

    system = soft_stop().system
    one = Signature([SegmentSpec("free", "period")])
    three = Signature([SegmentSpec("free", "hit"), SegmentSpec("contact", "hit"), SegmentSpec("free", "period")])
    got = {(len(sig), at): [s.describe() for _, s, _ in _insert(system, sig, len(sig) - 1, "hit", at)]
           for sig in (one, three) for at in (False, True)}
    assert got[(1, False)] == ["free --hit | contact --hit | free --period"]
    assert got[(1, True)] == ["contact --hit | free --period -> [free] hit"]
    assert got[(3, False)] == ["free --hit | contact --hit | free --hit | contact --hit | free --period"]
    assert got[(3, True)] == ["free --hit | contact --hit -> [free] hit | contact --hit | free --period"]
    for sig in (one, three):
        for at in (False, True):
            for _, s, _ in _insert(system, sig, len(sig) - 1, "hit", at):
                s.validate(system)
