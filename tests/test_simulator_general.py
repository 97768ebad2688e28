"""Simulation off the plain exact-flow path (issue #11, item 4).

Modes are classified from their CasADi expressions: sinusoids of phase states become
oscillator states (exact flow), curved guards are evaluated on the exact flow by Taylor
arithmetic, general fields are integrated by the compiled Taylor interpreter.  Every
check is against an independent truth: CasADi's own symbolic derivatives (the Taylor
arithmetic), a tight event-driven solve_ivp reference (events, states), closed forms.
"""
import math
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

import reference_problems as rp
from hybridcont import SimulationOptions, SystemBuilder, load_problem, simulate
from hybridcont.errors import InputError
from hybridcont.simulation import series as ts
from hybridcont.simulation.programs import ProgramSet
from hybridcont.simulation.simulator import _mode_tables, _segment_states

ROOT = Path(__file__).resolve().parents[1]


# --------------------------------------------------------------------------
# Taylor arithmetic of every operation against CasADi's symbolic derivatives
# --------------------------------------------------------------------------
def test_taylor_coefficients_of_every_operation():
    z = ca.SX.sym("z", 2)
    p = ca.SX.sym("p", 2)
    exprs = [z[0] * z[1], z[0] / z[1], ca.exp(z[0]), ca.log(z[1]), ca.sqrt(z[1]), z[0] ** 2.5, ca.sin(z[0]),
             ca.cos(z[1] * p[0]), ca.tan(z[0]), ca.tanh(z[1]), ca.atan(z[0]), ca.asin(z[0] / 3), ca.acos(z[0] / 3),
             ca.asinh(z[0]), ca.acosh(z[1] + 1), ca.atanh(z[0] / 3), ca.erf(z[0]), z[1] ** z[0], ca.fabs(z[0] - 3),
             1 / z[1], ca.sinh(z[0]), ca.cosh(z[0]), ca.atan2(z[0], z[1]), ca.hypot(z[0], z[1]), ca.log1p(z[0]),
             ca.expm1(z[0]), ca.if_else(z[0] > p[1], z[1] ** 2, -z[0]), ca.fmin(z[0], z[1]), ca.fmax(z[0], -z[1]),
             p[0] * p[1] + z[0], ca.sign(z[0]) * z[1], ca.exp(ca.sin(z[0]) * z[1]) / (1 + z[0] ** 2)]
    e = ca.vertcat(*exprs)
    ps = ProgramSet()
    pid = ps.add(e, z, p)
    m = 8
    coef = np.zeros((2, m + 1))
    coef[0, :5] = [0.7, 0.3, -0.2, 0.1, 0.05]
    coef[1, :6] = [1.3, -0.4, 0.25, 0.0, -0.1, 0.02]
    pv = np.array([1.7, 0.2])
    W = np.zeros((ps.max_length, m + 1))
    OUT = np.zeros((len(exprs), m + 1))
    ts.prog_eval(pid, m, False, 0, coef.copy(), pv, W, OUT, *ps.arrays())
    t = ca.SX.sym("t")
    zt = ca.vertcat(*[sum(coef[i, k] * t ** k for k in range(m + 1)) for i in range(2)])
    d = ca.substitute(e, ca.vertcat(z, p), ca.vertcat(zt, ca.DM(pv)))
    ref = np.zeros_like(OUT)
    for k in range(m + 1):
        ref[:, k] = np.array(ca.Function("d", [t], [d])(0.0)).ravel() / math.factorial(k)
        d = ca.jacobian(d, t)
    err = np.abs(OUT - ref) / (1 + np.abs(ref))
    assert np.max(err) < 1e-14, [(str(exprs[i]), float(np.max(err[i]))) for i in np.argsort(-np.max(err, 1))[:3]]


def test_order_zero_program_values_of_every_operation():
    """prog_eval0 (resets, oscillator states: values only, no Taylor recurrences) against CasADi's
    own evaluation, and bit for bit against order 0 of the full interpreter (same operations)."""
    z = ca.SX.sym("z", 2)
    p = ca.SX.sym("p", 2)
    exprs = [z[0] * z[1], z[0] / z[1], ca.exp(z[0]), ca.log(z[1]), ca.sqrt(z[1]), z[0] ** 2.5, z[1] ** z[0],
             ca.sin(z[0]), ca.cos(z[1] * p[0]), ca.tan(z[0]), ca.tanh(z[1]), ca.atan(z[0]), ca.asin(z[0] / 3),
             ca.acos(z[0] / 3), ca.asinh(z[0]), ca.acosh(z[1] + 1), ca.atanh(z[0] / 3), ca.erf(z[0]),
             ca.fabs(z[0] - 3), 1 / z[1], ca.sinh(z[0]), ca.cosh(z[0]), ca.atan2(z[0], z[1]), ca.hypot(z[0], z[1]),
             ca.log1p(z[0]), ca.expm1(z[0]), ca.if_else(z[0] > p[1], z[1] ** 2, -z[0]), ca.fmin(z[0], z[1]),
             ca.fmax(z[0], -z[1]), p[0] * p[1] + z[0], ca.sign(z[0]) * z[1], ca.floor(z[1] * 3), p[1] ** p[0]]
    e = ca.vertcat(*exprs)
    ps = ProgramSet()
    pid = ps.add(e, z, p)
    zv, pv = np.array([0.7, 1.3]), np.array([1.7, 0.2])
    Z = np.zeros((2, 1))
    Z[:, 0] = zv
    W = np.zeros((ps.max_length, 1))
    OUT0 = np.zeros((len(exprs), 1))
    ts.prog_eval0(pid, Z, pv, W, OUT0, *ps.arrays())
    ref = np.array(ca.Function("f", [z, p], [e])(zv, pv)).ravel()
    assert np.max(np.abs(OUT0[:, 0] - ref) / (1 + np.abs(ref))) < 1e-15
    OUT = np.zeros((len(exprs), 1))
    ts.prog_eval(pid, 0, False, 0, Z.copy(), pv, np.zeros((ps.max_length, 1)), OUT, *ps.arrays())
    assert np.array_equal(OUT0, OUT)


def test_taylor_series_of_an_ode_is_its_solution():
    """z' = z^2 from z(0) = 1: z = 1 / (1 - t), all Taylor coefficients 1; z' = -z from 2: 2 (-1)^k / k!."""
    z = ca.SX.sym("z", 2)
    p = ca.SX.sym("p", 0)
    ps = ProgramSet()
    pid = ps.add(ca.vertcat(z[0] ** 2, -z[1]), z, p)
    m = 20
    Z = np.zeros((2, m + 1))
    Z[:, 0] = [1.0, 2.0]
    W = np.zeros((ps.max_length, m + 1))
    OUT = np.zeros((2, m + 1))
    ts.prog_eval(pid, m, True, 2, Z, np.zeros(0), W, OUT, *ps.arrays())
    assert np.allclose(Z[0], 1.0, rtol=1e-14, atol=0)
    assert np.allclose(Z[1], [2 * (-1) ** k / math.factorial(k) for k in range(m + 1)], rtol=1e-13, atol=0)


# --------------------------------------------------------------------------
# classification from the expressions
# --------------------------------------------------------------------------
def test_modes_classified_from_their_expressions():
    io = rp.impact_oscillator()
    fs = io.flow_structure()
    assert fs.n_oscillators == 1 and ca.is_equal(fs.phases[0], io.z[2])
    assert fs.modes["free"].kind == "exact"
    assert rp.moving_stop_oscillator().flow_structure().modes["free"].kind == "exact"
    assert rp.circular_stop_oscillator().flow_structure().modes["free"].kind == "curved"
    du = load_problem(ROOT / "problems" / "duffing").system
    assert du.flow_structure().modes["free"].kind == "series"
    assert {m.kind for m in rp.threshold_oscillator(0.5, affine=False).flow_structure().modes.values()} == {"series"}
    # a sinusoid of a state whose rate depends on the state is no forcing: a general field
    b = SystemBuilder("pendulum")
    th, om = b.states("th om")
    b.mode("swing", [om, -ca.sin(th)])
    b.guard("g", th - 1.0)
    b.transition("g", direction=1, source="swing", target="swing", reset={"om": -om})
    assert b.build().flow_structure().modes["swing"].kind == "series"
    # the capsule with a cubic spring: 18 general modes, no oscillator
    cap = load_problem(ROOT / "problems" / "capsule", effects=["cubic_spring"]).system
    fs = cap.flow_structure()
    assert fs.n_oscillators == 0 and {m.kind for m in fs.modes.values()} == {"series"}


def test_unknown_operation_falls_back_to_dop853():
    """A guard through erfinv (no Taylor rule): the mode takes the DOP853 path, events still right."""
    b = SystemBuilder("erfinv_guard")
    x = b.states("x")
    b.mode("m", [1.0 + 0 * x])
    b.guard("g", ca.erfinv(x / 4) - float(ca.erfinv(0.5)))
    b.transition("g", direction=1, source="m", target="m", reset={"x": 0.0})
    S = b.build()
    tab = _mode_tables(S, S.param_vector(), 1.0)
    assert tab.kind == ["fallback"] and not tab.compiled
    r = simulate(S, S.param_vector(), [0.0], t_end=5.0)
    assert [e[0] for e in r.events] == pytest.approx([2.0, 4.0], abs=1e-9)


# --------------------------------------------------------------------------
# event times and states against a tight solve_ivp reference
# --------------------------------------------------------------------------
def _cases():
    io = load_problem(ROOT / "problems" / "impact_oscillator")
    du = load_problem(ROOT / "problems" / "duffing")
    return {
        "impact_oscillator": (io.system, io.pvec(io.parameter_values("recipes")), [0.0, 0.0, -math.pi], 8),
        "impact_oscillator_w0.8": (rp.impact_oscillator(), rp.impact_oscillator().param_vector(),
                                   [0.0, 0.0, -math.pi], 8),
        "moving_stop": (rp.moving_stop_oscillator(), rp.moving_stop_oscillator().param_vector(),
                        [0.0, 0.0, -math.pi], 8),
        "circular_stop": (rp.circular_stop_oscillator(), rp.circular_stop_oscillator().param_vector(),
                          [0.0, 0.0, 0.0, 0.0, -math.pi], 8),
        "circular_stop_w0.8": (rp.circular_stop_oscillator(e=0.7, A=0.5, R=1.3, w=0.8),
                               rp.circular_stop_oscillator(e=0.7, A=0.5, R=1.3, w=0.8).param_vector(),
                               [0.2, 0.0, -0.1, 0.0, -math.pi], 6),
        "duffing": (du.system, du.pvec(du.parameter_values("benchmark", {"w": 1.4})), [0.1, 0.0, -math.pi], 8),
    }


@pytest.mark.parametrize("case", list(_cases()))
def test_events_and_states_against_tight_reference(case):
    S, pv, z0, periods = _cases()[case]
    T = float(S.period_function()(pv))
    t_end = periods * T * (1 - 1e-9)
    ref, ref_z = rp.ivp_events(S, pv, z0, t_end)
    r = simulate(S, pv, z0, t_end=t_end)
    got = [(e[0], e[2]) for e in r.events]
    assert [nm for _, nm in got] == [nm for _, nm in ref]
    assert len(ref) >= periods - 1
    assert max(abs(a[0] - b[0]) for a, b in zip(got, ref)) < 1e-10
    after = [r.segments[k + 1].z0 for k, sg in enumerate(r.segments[:-1]) if sg.exit is not None]
    dz = max(float(np.max(np.abs(a - b) / (1 + np.abs(b)))) for a, b in zip(after, ref_z))
    assert dz < 1e-9, dz


def test_dense_output_of_series_segments():
    """Sampling a Taylor-integrated run re-takes its steps: states at arbitrary times agree
    with a tight solve_ivp solution, and the segment ends with the recorded states."""
    from scipy.integrate import solve_ivp

    du = load_problem(ROOT / "problems" / "duffing")
    pv = du.pvec(du.parameter_values("benchmark", {"w": 1.4}))
    p = du.system.param_dict(pv)
    z0 = [0.1, 0.0, -math.pi]
    r = simulate(du.system, pv, z0, periods=3)

    def rhs(t, z):
        return [z[1], p["F"] * math.cos(z[2]) - p["c"] * z[1] - p["k"] * z[0] - p["b"] * z[0] ** 3, p["w"]]

    ts_ = np.linspace(0.0, r.segments[0].t1, 97)[1:-1]
    sol = solve_ivp(rhs, (0, ts_[-1]), z0, method="DOP853", rtol=1e-13, atol=1e-15, dense_output=True)
    Z, modes = r.sample(ts_)
    assert np.max(np.abs(Z - sol.sol(ts_).T)) < 1e-10
    tab = r._tables()
    for sg in r.segments:
        Zs = _segment_states(du.system, pv, sg, np.array([sg.t0, sg.t1]), tab)
        assert np.allclose(Zs[0], sg.z0, rtol=0, atol=1e-13) and np.allclose(Zs[1], sg.z1, rtol=0, atol=1e-11)


def test_compiled_and_dop853_paths_agree():
    S = rp.moving_stop_oscillator()
    pv = S.param_vector()
    z0 = [0.0, 0.0, -math.pi]
    a = simulate(S, pv, z0, periods=20)
    b = simulate(S, pv, z0, periods=20, options=SimulationOptions(general="dop853"))
    assert [e[2] for e in a.events] == [e[2] for e in b.events]
    assert max(abs(x[0] - y[0]) for x, y in zip(a.events, b.events)) < 1e-9
    assert np.max(np.abs(a.poincare_z - b.poincare_z)) < 1e-9


def test_blow_up_is_a_clear_error():
    """x' = x^2 from x = 1 blows up at t = 1."""
    b = SystemBuilder("blowup")
    x = b.states("x")
    b.mode("m", [x ** 2])
    b.guard("g", x + 10.0)
    b.transition("g", direction=-1, source="m", target="m")
    S = b.build()
    with pytest.raises(InputError, match="stopped being finite"):
        simulate(S, S.param_vector(), [1.0], t_end=2.0)
    r = simulate(S, S.param_vector(), [1.0], t_end=0.5)
    assert r.z_final[0] == pytest.approx(2.0, rel=1e-12)


def test_steady_state_of_the_impact_oscillator_matches_closed_form_free_flight():
    """At A = 1 (recipes set) the steady orbit has one impact per period; between impacts
    the exact flow of the extended system is the closed-form linear oscillator solution."""
    io = load_problem(ROOT / "problems" / "impact_oscillator")
    pv = io.pvec(io.parameter_values("recipes"))
    r = simulate(io.system, pv, [-0.98, -0.29, -math.pi], periods=200,
                 options=SimulationOptions(stop_at_steady=True, steady_tol=1e-11))
    assert r.steady is not None and r.steady.k == 1
    assert [s.exit for s in r.steady.segments if s.duration > 0] == ["impact", "phase"]
    p = io.system.param_dict(pv)
    seg = [s for s in r.steady.segments if s.duration > 0][1]  # after the impact up to the section
    # x'' + c x' + k x = A cos(w t + phi0): particular + homogeneous solution from the segment start
    k, c, A, w = p["k"], p["c"], p["A"], p["w"]
    x0, v0, ph0 = seg.z0
    den = (k - w ** 2) ** 2 + (c * w) ** 2
    X, Y = A * (k - w ** 2) / den, A * c * w / den
    wd = math.sqrt(k - c ** 2 / 4)
    tt = seg.duration
    xp0, vp0 = X * math.cos(ph0) + Y * math.sin(ph0), w * (-X * math.sin(ph0) + Y * math.cos(ph0))
    a0, b0 = x0 - xp0, (v0 - vp0 + c / 2 * (x0 - xp0)) / wd
    x_end = math.exp(-c / 2 * tt) * (a0 * math.cos(wd * tt) + b0 * math.sin(wd * tt)) + \
        X * math.cos(ph0 + w * tt) + Y * math.sin(ph0 + w * tt)
    assert seg.z1[0] == pytest.approx(x_end, abs=1e-12)
    assert seg.z1[2] == pytest.approx(math.pi, abs=1e-12)
