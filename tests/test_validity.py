"""Tests of hybridcont.orbits.validity: the refined maximum of a (deflated) guard along a
segment's collocation polynomial against a dense evaluation of the same polynomial (an
independent computation through SegmentCollocation.evaluate and a bounded Brent search)."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize_scalar

from hybridcont.orbits.collocation import SegmentCollocation
from hybridcont.orbits.validity import implied_orders, refine_max
from reference_problems import IMPACT_DEFAULTS, belt_oscillator, impact_oscillator, threshold_oscillator


def _segment(ntst=6, ncol=4, mesh=None):
    sys_ = threshold_oscillator(0.4)
    c = SegmentCollocation(sys_.rhs_function("below"), sys_.n, ntst=ntst, ncol=ncol, mesh=mesh)
    return sys_, c


def _dense_max(c, X, fun, a, b):
    """max over [a, b] of fun(tau, x(tau)) along the polynomial: a dense grid, then a bounded
    Brent search around its best point (tolerance 1e-15)."""
    t = np.linspace(a, b, 20001)[1:-1]
    v = fun(t, c.evaluate(X, t))
    j = int(np.argmax(v))
    lo, hi = t[max(j - 1, 0)], t[min(j + 1, len(t) - 1)]
    r = minimize_scalar(lambda s: -fun(np.array([s]), c.evaluate(X, [s]))[0], bounds=(lo, hi), method="bounded",
                        options={"xatol": 1e-15})
    return float(r.x), -float(r.fun)


@pytest.mark.parametrize("ncol", [3, 4, 6])
def test_refined_maximum_of_a_guard_matches_a_dense_search_on_a_nonuniform_mesh(ncol):
    mesh = np.array([0.0, 0.1, 0.25, 0.3, 0.55, 0.8, 1.0])
    sys_, c = _segment(ntst=6, ncol=ncol, mesh=mesh)
    tb = c.basis_times()
    X = np.column_stack([0.35 + 0.05 * np.sin(7.0 * tb + 0.3), np.cos(3.0 * tb)])  # x has a maximum inside
    p = np.array([0.4])
    guard = lambda t, Z: Z[:, 0] - 0.4  # noqa: E731  (the guard "level" of mode "below")
    t_ref, v_ref = _dense_max(c, X, guard, 0.1, 0.3)
    t_new, v_new = refine_max(sys_, c, X, p, "below", 0, 1.0, 0.1, 0.3, start=0.2)
    assert abs(v_new - v_ref) <= 5e-14  # two evaluations of the polynomial (Lagrange, monomial): rounding
    assert abs(t_new - t_ref) <= 1e-6
    assert v_new >= guard(np.array([0.2]), c.evaluate(X, [0.2]))[0]


@pytest.mark.parametrize("entry,terminal", [(1, False), (2, False), (0, True), (1, True)])
def test_refined_maximum_of_a_deflated_guard(entry, terminal):
    """Guard with known zeros at the segment's ends divided out: g / (tau^entry (1 - tau)^terminal)."""
    sys_, c = _segment(ntst=5, ncol=4)
    tb = c.basis_times()
    # x - 0.4 = tau^entry (1 - tau)^terminal (a + b sin(4 tau)) - a small negative offset inside
    fac = tb ** entry * (1.0 - tb) ** (1 if terminal else 0)
    x = 0.4 + fac * (-0.2 + 0.15 * np.sin(4.0 * tb))
    X = np.column_stack([x, np.ones_like(tb)])
    p = np.array([0.4])

    def defl(t, Z):
        return (Z[:, 0] - 0.4) / (t ** entry * (1.0 - t) ** (1 if terminal else 0))

    t_ref, v_ref = _dense_max(c, X, defl, 0.2, 0.6)
    t_new, v_new = refine_max(sys_, c, X, p, "below", 0, 1.0, 0.2, 0.6, entry, terminal, start=0.4)
    assert abs(v_new - v_ref) <= 1e-13
    assert abs(t_new - t_ref) <= 1e-5


def _clock(a, K, s0):
    """s' = 1 on [0, 1] (exit "wrap" at s = 1 resets s to 0), with a second exit "probe" whose
    guard a - K (s - s0)^2 peaks at s = s0 with the value a (firing upwards)."""
    from hybridcont import Parameter, SystemBuilder

    b = SystemBuilder("clock")
    s = b.states("s")
    ap, Kp, s0p = b.parameters(Parameter("a", a), Parameter("K", K), Parameter("s0", s0))
    b.mode("run", [1.0])
    b.mode("other", [1.0])
    b.guard("end", s - 1.0)
    b.guard("bump", ap - Kp * (s - s0p) ** 2)
    b.transition("end", direction=+1, source="run", target="run", reset={"s": 0.0}, name="wrap")
    b.transition("bump", direction=+1, source="run", target="other", name="probe")
    b.transition("end", direction=+1, source="other", target="run", reset={"s": 0.0}, name="back")
    return b.build()


@pytest.mark.parametrize("a", [-2e-6, 3e-6])
@pytest.mark.parametrize("at_end", [False, True])
def test_peak_of_a_guard_just_inside_a_segment_end_is_seen(a, at_end):
    """A guard whose maximum lies between a segment's end and the nearest point of the fine
    grid (tau = 0.002 < 1 / (8 ntst)): the test value is the peak a (closed form), not the
    value at the end a - K s0^2; with a > 0 the orbit is invalid there."""
    from hybridcont.orbits.bvp import HybridOrbitBVP
    from hybridcont.orbits.labels import Change
    from hybridcont.orbits.sequences import SegmentSpec, Signature
    from hybridcont.orbits.validity import ValidityTests

    s0 = 0.998 if at_end else 0.002
    sys_ = _clock(a, 10.0, s0)
    bvp = HybridOrbitBVP(sys_, Signature([SegmentSpec("run", "wrap")]), ntst=10, ncol=4)
    c = bvp.colls[0]
    U = bvp.pack([(c.basis_times()[:, None], 1.0)])  # s = tau, T = 1: exact
    p = np.array([a, 10.0, s0])
    assert np.max(np.abs(bvp.residual(U, p))) < 1e-12
    vt = ValidityTests(bvp)
    vt.set_reference(U, p)
    v = vt.values(U, p, {})[Change.guard("probe", 0)]
    assert a - 10.0 * s0 ** 2 < -3e-5 if not at_end else a - 10.0 * (1 - s0) ** 2 < -3e-5  # the end value
    assert v == pytest.approx(a, abs=1e-12)
    assert (v > 0) == (a > 0)


def _counting(monkeypatch):
    """Count the compiled guard evaluations of refine_max."""
    import hybridcont.orbits.validity as V

    calls = [0]
    orig = V._polynomial_guard_function

    class Counted:
        def __init__(self, f):
            self.f = f

        def buffers(self):
            ins, outs, call = self.f.buffers()

            def counted_call():
                calls[0] += 1
                call()
            return ins, outs, counted_call

    def counted(*args):
        return Counted(orig(*args))

    monkeypatch.setattr(V, "_polynomial_guard_function", counted)
    return calls


@pytest.mark.parametrize("ncol", [3, 4, 6])
def test_value_only_refinement_gives_the_maximum_in_a_few_newton_steps(ncol, monkeypatch):
    """value_only: the same maximum (dense search, to rounding) in at most as many evaluations
    as refining tau* to 1e-13 (on the capsule's guards that takes ~37, value_only 3-5: Newton
    reaches the derivative's rounding noise there, then the bracket shrinks by bisection)."""
    mesh = np.array([0.0, 0.1, 0.25, 0.3, 0.55, 0.8, 1.0])
    sys_, c = _segment(ntst=6, ncol=ncol, mesh=mesh)
    tb = c.basis_times()
    X = np.column_stack([0.35 + 0.05 * np.sin(7.0 * tb + 0.3), np.cos(3.0 * tb)])
    p = np.array([0.4])
    guard = lambda t, Z: Z[:, 0] - 0.4  # noqa: E731
    _, v_ref = _dense_max(c, X, guard, 0.1, 0.3)
    calls = _counting(monkeypatch)
    _, v_full = refine_max(sys_, c, X, p, "below", 0, 1.0, 0.1, 0.3, start=0.2)
    n_full, calls[0] = calls[0], 0
    _, v_fast = refine_max(sys_, c, X, p, "below", 0, 1.0, 0.1, 0.3, start=0.2, value_only=1e-6)
    assert abs(v_fast - v_ref) <= 5e-14 and abs(v_fast - v_full) <= 5e-14
    assert calls[0] <= min(n_full, 8)
    # a value below the threshold (a test near its zero) is refined as before, call for call
    calls[0] = 0
    _, v_near = refine_max(sys_, c, X, p, "below", 0, 1.0, 0.1, 0.3, start=0.2, value_only=1.0)
    assert v_near == v_full and calls[0] == n_full



def _clock_validity(sys_):
    """(U, p, validity tests) of a clock system's one-segment cycle in mode "run" (exit "wrap") at
    its exact solution s = tau, T = 1, with the known zeros read from it."""
    from hybridcont.orbits.bvp import HybridOrbitBVP
    from hybridcont.orbits.sequences import SegmentSpec, Signature
    from hybridcont.orbits.validity import ValidityTests

    bvp = HybridOrbitBVP(sys_, Signature([SegmentSpec("run", "wrap")]), ntst=10, ncol=4)
    c = bvp.colls[0]
    U = bvp.pack([(c.basis_times()[:, None], 1.0)])
    p = sys_.param_vector()
    vt = ValidityTests(bvp)
    vt.set_reference(U, p)
    return U, p, vt


def _two_bump_clock(a1, s1, a2, s2, K=10.0):
    """The clock of _clock with two peaked exits: "probe1" (peak a1 at s = s1), "probe2" (a2 at s2)."""
    from hybridcont import SystemBuilder

    b = SystemBuilder("clock2")
    s = b.states("s")
    b.mode("run", [1.0])
    b.mode("other", [1.0])
    b.guard("end", s - 1.0)
    b.guard("bump1", a1 - K * (s - s1) ** 2)
    b.guard("bump2", a2 - K * (s - s2) ** 2)
    b.transition("end", direction=+1, source="run", target="run", reset={"s": 0.0}, name="wrap")
    b.transition("bump1", direction=+1, source="run", target="other", name="probe1")
    b.transition("bump2", direction=+1, source="run", target="other", name="probe2")
    b.transition("end", direction=+1, source="other", target="run", reset={"s": 0.0}, name="back")
    return b.build()


def test_a_test_asked_alone_is_refined_alone_and_has_the_value_of_the_full_evaluation(monkeypatch):
    """A location asks a trial point for the located test only: that test's value is the closed
    form peak and bit for bit the one of evaluating all tests; another test whose peak needs
    refining is refined only when asked later, and no row is refined twice (the same compiled
    calls in total)."""
    from hybridcont.orbits.labels import Change

    a1, a2 = 3e-6, -2e-6
    sys_ = _two_bump_clock(a1, 0.33, a2, 0.61)
    U, p, vt = _clock_validity(sys_)
    probe1, probe2 = Change.guard("probe1", 0), Change.guard("probe2", 0)
    calls = _counting(monkeypatch)
    full = vt.values(U, p, {})
    n_all, calls[0] = calls[0], 0
    assert full[probe1] == pytest.approx(a1, abs=1e-12) and full[probe2] == pytest.approx(a2, abs=1e-12)
    data = {}
    one = vt.values(U, p, data, [probe1])
    assert probe1 in one and probe2 not in one
    assert all(one[k] == full[k] for k in one)
    n_one = calls[0]
    assert 0 < n_one < n_all
    rest = vt.values(U, p, data)
    assert rest == full and calls[0] == n_all



def _deflated_clock(psi):
    """The clock of _clock whose exit "probe" has the guard s psi(s): zero at every segment start
    (the wrap reset s = 0 implies it, order 1), so its test is the deflated psi."""
    from hybridcont import Parameter, SystemBuilder

    b = SystemBuilder("clock_deflated")
    s = b.states("s")
    b.parameters(Parameter("unused", 0.0))
    b.mode("run", [1.0])
    b.mode("other", [1.0])
    b.guard("end", s - 1.0)
    b.guard("bump", s * psi(s))
    b.transition("end", direction=+1, source="run", target="run", reset={"s": 0.0}, name="wrap")
    b.transition("bump", direction=+1, source="run", target="other", name="probe")
    b.transition("end", direction=+1, source="other", target="run", reset={"s": 0.0}, name="back")
    return b.build()


@pytest.mark.parametrize("case", ["rises_to_the_end", "peaks_in_the_last_cell"])
def test_a_deflated_guard_at_the_segment_end_is_refined_only_where_it_peaks_inside(case, monkeypatch):
    """The deflated test psi = g / tau at a segment's end: psi = e + m (s - 1) rises to the end
    while g = s psi falls into it (g' = e + m < 0): the test is the end value e, with no
    refinement; psi = e - K (s - s0)^2 peaks inside the last grid cell while g rises to the end
    (g' = psi + psi' > 0 there): the test is the closed-form peak e, not the end value."""
    from hybridcont.orbits.labels import Change

    if case == "rises_to_the_end":
        e = -1e-3
        sys_ = _deflated_clock(lambda s: e + 5e-4 * (s - 1.0))
    else:
        e, K, s0 = 0.0125, 10.0, 0.9995
        sys_ = _deflated_clock(lambda s: e - K * (s - s0) ** 2)
    U, p, vt = _clock_validity(sys_)
    assert vt.entry[(0, 1)] == 1  # the known zero at the start is divided out
    calls = _counting(monkeypatch)
    v = vt.values(U, p, {})[Change.guard("probe", 0)]
    assert v == pytest.approx(e, abs=1e-12)
    if case == "rises_to_the_end":
        assert calls[0] == 0
    else:
        assert 0 < calls[0] <= 40

# ---- known zeros at segment starts: implied by the boundary conditions, or a coincidence ------
def test_known_zeros_are_the_ones_the_boundary_conditions_imply():
    """Orders of the zeros of the guards at a segment's start, against the structure worked out by
    hand.  Impact oscillator (exits [impact, phase]): after an impact x1 - d = 0 holds because
    the impact fired there (order 1, also at a grazing impact where its derivative -e x2 happens
    to vanish); at the Poincare section x1 = d is a coincidence (order 0).  Block on a belt:
    entering 'bwd' from 'stick' the stick guard v - vb vanishes (stick's constraint) and its
    derivative F cos th - x - muk vanishes on the release surface exactly when mus = muk."""
    from hybridcont.orbits.sequences import SegmentSpec

    sys_ = impact_oscillator()
    p = sys_.param_vector()
    after_impact = SegmentSpec("free", "impact")
    for v in (0.6, 0.0):
        assert implied_orders(sys_, after_impact, "free", False, np.array([1.0, v, 0.3]), p) == [1, 0]
    assert implied_orders(sys_, SegmentSpec("free", "phase"), "free", True, np.array([1.0, 0.6, np.pi]), p) == [0, 0]
    for mus, order in ((1.0, 2), (1.3, 1)):
        belt = belt_oscillator(mus=mus)
        th = 0.3
        x_release = np.array([2.0 * np.cos(th) - mus, 0.5, th])  # F cos th - x = mus, v = vb
        assert implied_orders(belt, SegmentSpec("stick", "slip_bwd"), "bwd", False, x_release, belt.param_vector()) \
            == [order, 0]
        # sticking after 'bwd': stick's release guards are not zero there
        assert implied_orders(belt, SegmentSpec("bwd", "stick"), "stick", False, np.array([0.1, 0.5, th]),
                              belt.param_vector()) == [0, 0, 0]


def _impact_at_the_section():
    """The impact oscillator's period-1 orbit with one impact exactly at the Poincare section
    (the corner where the impact moves through it): the impact velocity v and the drive A from
    the linear map over one forcing period, x(T) = Phi x0 + A b with x0 = (d, -e v), x(T) = (d, v)."""
    from scipy.integrate import solve_ivp

    c, k, w, d, e = (IMPACT_DEFAULTS[q] for q in ("c", "k", "w", "d", "e"))
    Tf = 2 * np.pi / w

    def flow(x0, A):
        f = lambda t, z: [z[1], A * np.cos(z[2]) - c * z[1] - k * z[0], w]  # noqa: E731
        return solve_ivp(f, (0, Tf), [x0[0], x0[1], -np.pi], rtol=1e-13, atol=1e-14, dense_output=True)

    b = flow([0.0, 0.0], 1.0).y[:2, -1]
    Phi = np.column_stack([flow([1.0, 0.0], 0.0).y[:2, -1], flow([0.0, 1.0], 0.0).y[:2, -1]])
    M = np.array([[-e * Phi[0, 1], b[0]], [-e * Phi[1, 1] - 1.0, b[1]]])
    v, A = np.linalg.solve(M, [d - Phi[0, 0] * d, -Phi[1, 0] * d])
    return v, A, Tf, flow


def test_a_zero_at_a_corner_is_not_divided_out():
    """Signature [free --impact | free --phase] at the corner where segment 0 (from the section to
    the impact) has zero duration: there the wall guard vanishes at segment 0's start by
    coincidence, at segment 1's start because the impact fired.  The reference read at the corner
    keeps only the second: a little way off the corner (segment 0 of positive duration) the tests
    are the same as with a reference read there, and the test of segment 0 is minus the impact
    velocity (its terminal limit, normalised by the segment's duration), not a deflated value
    (with the start's zero divided out it would stay at the curvature limit of the corner)."""
    from hybridcont.orbits.bvp import HybridOrbitBVP
    from hybridcont.orbits.labels import Change
    from hybridcont.orbits.sequences import SegmentSpec, Signature
    from hybridcont.orbits.validity import ValidityTests

    v, A, Tf, flow = _impact_at_the_section()
    assert v > 0
    sys_ = impact_oscillator(A=A)
    bvp = HybridOrbitBVP(sys_, Signature([SegmentSpec("free", "impact"), SegmentSpec("free", "phase")]), ntst=20)
    c0, c1 = bvp.colls
    X1 = flow([1.0, -IMPACT_DEFAULTS["e"] * v], A).sol(c1.basis_times() * Tf).T
    U = bvp.solve(bvp.pack([(np.tile([1.0, v, -np.pi], (c0.npts, 1)), 0.0), (X1, Tf)]), sys_.param_vector())
    assert abs(bvp.durations(U)[0]) < 1e-9  # the corner
    vt = ValidityTests(bvp)
    vt.set_reference(U, sys_.param_vector())
    assert vt.entry == {(0, 0): 0, (0, 1): 0, (1, 0): 1, (1, 1): 0}
    p = sys_.param_vector(dict(IMPACT_DEFAULTS, A=A + 1e-3))  # the impact moves after the section
    U2 = bvp.solve(U, p)
    T0 = bvp.durations(U2)[0]
    assert 1e-4 < T0 < 1e-2
    here = ValidityTests(bvp)
    here.set_reference(U2, p)
    assert here.entry == vt.entry
    vals, ref = vt.values(U2, p, {}), here.values(U2, p, {})
    assert vals == pytest.approx(ref, rel=1e-12, abs=1e-15)
    v_impact = bvp.unpack(U2)[0][0][-1][1]
    assert vals[Change.guard("impact", 0)] == pytest.approx(-v_impact, rel=1e-2)
