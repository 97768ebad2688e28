"""Widely separated time scales on the exact flow (issue #14): a fast stable part of an affine
mode (an actuator lag, a fast relaxation) costs a few grid steps after each excitation and
then drops out of the event search (the slow twin of the mode's tables), so a stiff but
stable mode costs about what the mode without it costs and finds the same events.

Truths: closed-form event times and states (fast relaxation), the work bound
(``max_steps_per_period``: the full-step grid needs ~lam steps per time unit), and on the
capsule the smooth dependence of every event time on the lag tau_a (a quadratic in tau_a
through tau_a = 0, 1e-7, 1e-6 s predicts 1e-9 s and 1e-8 s) with the base model's segments.
"""
from pathlib import Path

import numpy as np
import pytest

import reference_problems as rp
from hybridcont import SimulationOptions, load_problem, simulate
from hybridcont.errors import SimulationLimitError
from hybridcont.simulation.simulator import mode_tables

ROOT = Path(__file__).resolve().parents[1]
CAPSULE = ROOT / "problems" / "capsule"
# the reproduction of issue #14 (a fitted aluminium capsule)
COND = {"Pd": 0.2, "T": 0.1184, "D": 0.56, "mu": 0.3212, "k1": 40.22, "k2": 17846, "k3": 15337, "c": 0.539}


@pytest.mark.parametrize("lam", [30.0, 1e4, 1e9])
def test_fast_relaxation_exact_events_and_states(lam):
    S = rp.fast_relaxation(lam)
    t_rise, t_cycle = rp.fast_relaxation_cycle(lam)
    # 20 cycles within 2000 grid steps per cycle: the full-step grid alone (step ~1.35 / lam)
    # needs ~lam steps per cycle
    res = simulate(S, S.param_vector(), [0.0, 0.0], periods=20, mode0="rise",
                   options=SimulationOptions(max_steps_per_period=2000))
    assert [s.mode for s in res.segments] == ["rise", "hold"] * 20
    ev = np.array([s.t1 for s in res.segments])
    k = np.arange(20)
    # 'reached' fires inside the fast transient, 'restart' on the slow flow
    np.testing.assert_allclose(ev[0::2], k * t_cycle + t_rise, rtol=0, atol=1e-13)
    np.testing.assert_allclose(ev[1::2], (k + 1) * t_cycle, rtol=0, atol=1e-13)
    rise = np.diff(np.c_[ev[1::2][:-1], ev[2::2]], axis=1).ravel()
    np.testing.assert_allclose(rise, t_rise, rtol=1e-5, atol=1e-14)
    # states inside the transient and on the slow flow (first cycle: times exact in floating point)
    t = np.array([0.5 * t_rise, 3 * t_rise, min(40 / lam, 0.2), 0.5])
    Z = res.sample(t)[0]
    exact = np.c_[t + np.expm1(-lam * t) / lam, -np.expm1(-lam * t)]
    np.testing.assert_allclose(Z, exact, rtol=0, atol=1e-14)


def test_fast_relaxation_slow_twin_tables():
    """The slow twin exists where the time scales separate, and its projector is the exact one:
    P_s w = (x + (u - 1) / lam, 1, 1) for the field x' = u, u' = -lam (u - 1)."""
    lam = 1e6
    S = rp.fast_relaxation(lam)
    tab = mode_tables(S, S.param_vector())
    assert np.all(tab.HS > 1e4 * tab.H)
    w = np.array([0.3, 0.2, 1.0])
    np.testing.assert_allclose(tab.PTS[0, 0] @ w, [0.3 + (0.2 - 1) / lam, 1.0, 1.0], rtol=1e-12, atol=1e-15)
    S = rp.fast_relaxation(2.0)  # no separation: no twin
    assert np.all(mode_tables(S, S.param_vector()).HS == 0)


@pytest.fixture(scope="module")
def lag_runs():
    base = load_problem(CAPSULE)
    lag = load_problem(CAPSULE, effects=["actuator_lag"])
    opts = SimulationOptions(max_steps_per_period=5000)

    def run(prob, over):
        pv = prob.pvec(prob.parameter_values("aluminium", {**COND, **over}))
        return simulate(prob.system, pv, prob.initial_state({}, pv), periods=100, options=opts)

    out = {"base": run(base, {})}
    for tau in (0.0, 1e-9, 1e-8, 1e-7, 1e-6):
        out[tau] = run(lag, {"tau_a": tau})
    return out


def test_actuator_lag_same_segments_as_base(lag_runs):
    """100 forcing periods at tau_a = 0 .. 1e-6 s (max 5000 grid steps per period: the full grid
    at tau_a = 1e-9 s would need ~1e8): the base model's segments, and its steady state."""
    base = lag_runs["base"]
    modes = [s.mode for s in base.segments]
    assert len(modes) == 1400
    for tau in (0.0, 1e-9, 1e-8, 1e-7, 1e-6):
        r = lag_runs[tau]
        assert [s.mode for s in r.segments] == modes, tau
        assert [s.exit for s in r.segments] == [s.exit for s in base.segments], tau
        # the lag's effect on the motion is first order in tau_a (about 6.6e-3 per ms here)
        assert np.max(np.abs(r.z_final[:5] - base.z_final)) < 1e-8 + 1e4 * tau, tau
        steady = r.steady
        assert steady is not None and steady.mode_sequence == base.steady.mode_sequence, tau


def test_actuator_lag_event_times_smooth_in_tau(lag_runs):
    """Every event time is a smooth function of tau_a: the quadratic through tau_a = 0, 1e-7 and
    1e-6 s predicts the 1400 event times at 1e-8 s and 1e-9 s (rounding and tau^3 terms)."""
    T = {tau: np.array([s.t1 for s in lag_runs[tau].segments]) for tau in (0.0, 1e-9, 1e-8, 1e-7, 1e-6)}
    x1, x2 = 1e-7, 1e-6
    d1, d2 = T[x1] - T[0.0], T[x2] - T[0.0]
    b = (d2 / x2 - d1 / x1) / (x2 - x1)
    a = d1 / x1 - b * x1
    assert np.max(np.abs(d2)) > 1e-5  # the lag moves the events measurably
    for tau in (1e-8, 1e-9):
        err = np.max(np.abs(T[tau] - T[0.0] - a * tau - b * tau ** 2))
        assert err < 1e-10, (tau, err)
    # tau_a = 0 is the base model
    np.testing.assert_allclose(T[0.0], [s.t1 for s in lag_runs["base"].segments], rtol=0, atol=1e-12)


def test_undamped_fast_oscillation_keeps_the_full_grid():
    """A fast part that does not decay (an undamped oscillation) never leaves the event search:
    the step bound then holds (the simulator does not skip a motion it cannot drop)."""
    S = rp.forced_harmonic(omega=1e-9, zeta=0.0, affine=True)
    with pytest.raises(SimulationLimitError):
        simulate(S, S.param_vector(), [0.3, 0.0, 0.0, 1.0, 0.0], periods=1,
                 options=SimulationOptions(max_steps_per_period=2000))
