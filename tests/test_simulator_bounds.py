"""Compiled simulation loops are bounded and interruptible (issue #12, item 3).

The kernels return to Python every ``CHUNK_STEPS`` grid steps, so a signal handler runs
within a fraction of a second; more steps or events within one forcing period than the
options allow raise :class:`SimulationLimitError` (exit status 2 in the CLI).
"""
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

import reference_problems as rp
from hybridcont import SimulationOptions, simulate
from hybridcont.errors import HybridContError, SimulationLimitError

ROOT = Path(__file__).resolve().parents[1]


def long_period(kind, omega):
    """A forced undamped oscillator whose forcing period 2 pi / omega may dwarf its own time
    scale (1): exact flow ("exact"), exact flow with an oscillator for cos(omega s)
    ("oscillator"), or the Duffing oscillator on the Taylor-series path ("series").  Undamped,
    so that its oscillation never decays and the slow twin of the exact flow (which follows
    a damped one's slow manifold in steps of half a forcing period) cannot take over."""
    if kind == "series":
        from hybridcont import load_problem

        P = load_problem(ROOT / "problems" / "duffing")
        return P.system, P.system.param_vector(w=omega), [0.3, 0.0, -np.pi]
    S = rp.forced_harmonic(omega=omega, zeta=0.0, affine=kind == "exact")
    return S, S.param_vector(), [0.3, 0.0, 0.0, 1.0, 0.0] if kind == "exact" else [0.3, 0.0, 0.0]


@pytest.mark.parametrize("kind", ["exact", "oscillator", "series"])
def test_steps_per_period_bound_raises(kind):
    S, pv, z0 = long_period(kind, 1e-9)
    opts = SimulationOptions(max_steps_per_period=2000)
    with pytest.raises(SimulationLimitError) as ei:
        simulate(S, pv, z0, periods=2, options=opts)
    msg = str(ei.value)
    assert isinstance(ei.value, HybridContError)
    assert "more than 2000 integration steps within one forcing period" in msg and "forcing period 6.28" in msg
    assert len(msg.splitlines()) == 1
    # the bound counts steps between Poincare samples, not in the whole run: an ordinary period is unaffected
    S1, pv1, z1 = long_period(kind, 1.7)
    r = simulate(S1, pv1, z1, periods=20, options=SimulationOptions(max_steps_per_period=200))
    assert len(r.poincare_t) == 20
    assert np.allclose(r.poincare_t, 2 * np.pi / 1.7 * np.arange(1, 21), rtol=0, atol=1e-9)


@pytest.mark.parametrize("kind", ["exact", "oscillator"])
def test_unresolvable_forcing_period_refused_up_front(kind):
    """A forcing period so long that floating-point times at its end are farther apart than the
    model's fastest grid step (2 pi 1e29 here: spacing ~1e14 > a step of ~1): refused before any
    stepping, whatever the step bound (a damped oscillator would otherwise follow its slow
    manifold in steps the times cannot resolve)."""
    S = rp.forced_harmonic(omega=1e-29, affine=kind == "exact")
    z0 = [0.3, 0.0, 0.0, 1.0, 0.0] if kind == "exact" else [0.3, 0.0, 0.0]
    with pytest.raises(SimulationLimitError, match="floating-point numbers are .* apart, coarser than the model's "
                                                   "fastest time scale") as ei:
        simulate(S, S.param_vector(), z0, periods=2, options=SimulationOptions(max_steps_per_period=10**15))
    assert "forcing period of 6.28e+29" in str(ei.value) and len(str(ei.value).splitlines()) == 1
    # resolvable: runs
    r = simulate(S, S.param_vector(), z0, t_end=100.0)
    assert r.t_final == 100.0


def test_events_per_period_bound_raises():
    """A piecewise-linear oscillator switches about twice per unit time: a bound of 10 events in a run
    without a Poincare section stops it after the eleventh, at the time of that event."""
    S = rp.piecewise_linear_oscillator()
    opts = SimulationOptions(max_events_per_period=10)
    with pytest.raises(SimulationLimitError, match="more than 10 events in this run"):
        simulate(S, S.param_vector(), [0.0, 1.0], t_end=1e6, options=opts)
    r = simulate(S, S.param_vector(), [0.0, 1.0], t_end=30.0, options=SimulationOptions(max_events_per_period=40))
    assert 10 < len(r.events) <= 40


def test_long_segment_split_across_kernel_calls_is_one_segment():
    """A segment longer than one kernel call's step budget is continued, not cut: the same
    segments, times and states as a run that never returns early."""
    from hybridcont.simulation import simulator as sm

    S = rp.forced_harmonic(affine=True)
    z0 = [0.3, 0.0, 0.0, 1.0, 0.0]
    ref = simulate(S, S.param_vector(), z0, periods=3)
    old = sm.CHUNK_STEPS
    try:
        sm.CHUNK_STEPS = 3  # a period is about 20 grid steps
        got = simulate(S, S.param_vector(), z0, periods=3)
    finally:
        sm.CHUNK_STEPS = old
    assert [(s.mode, s.exit) for s in got.segments] == [(s.mode, s.exit) for s in ref.segments]
    assert np.allclose([s.t1 for s in got.segments], [s.t1 for s in ref.segments], rtol=0, atol=1e-12)
    assert np.allclose(got.poincare_z, ref.poincare_z, rtol=0, atol=1e-12)


SCRIPT = textwrap.dedent("""
    import signal, sys, time
    sys.path.insert(0, {tests!r})
    from test_simulator_bounds import long_period
    from hybridcont import SimulationOptions, simulate
    if {term}:
        signal.signal(signal.SIGTERM, lambda *a: sys.exit(3))
    S, pv, z0 = long_period({kind!r}, 1e-9)
    try:  # compile the kernels first
        simulate(S, pv, z0, periods=1, options=SimulationOptions(max_steps_per_period=20))
    except Exception:
        pass
    print("running", flush=True)
    simulate(S, pv, z0, periods=1, options=SimulationOptions(max_steps_per_period=10**15))
""")


@pytest.mark.parametrize("sig, kind", [(signal.SIGINT, "exact"), (signal.SIGTERM, "exact"), (signal.SIGINT, "series")])
def test_signal_ends_a_run_that_would_never_finish(sig, kind):
    code = SCRIPT.format(tests=str(ROOT / "tests"), term=sig == signal.SIGTERM, kind=kind)
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        try:
            line = p.stdout.readline()
            assert line.strip() == "running", p.stderr.read()
        except BaseException:
            p.kill()
            raise
        time.sleep(1.0)  # well inside the endless simulation
        p.send_signal(sig)
        t0 = time.monotonic()
        rc = p.wait(timeout=20)
        waited = time.monotonic() - t0
    finally:
        if p.poll() is None:
            p.kill()
    err = p.stderr.read()
    if sig == signal.SIGINT:
        assert "KeyboardInterrupt" in err, err
    else:
        assert rc == 3, err
    assert waited < 10, waited


@pytest.mark.slow
def test_cli_long_period_exit_2_one_line():
    """`hybridcont simulate problems/capsule --periods 5 --T 1e30s` ends with exit 2 and one line
    (refused up front by the CLI's validation, or stopped by the step bound)."""
    exe = Path(sys.executable).parent / "hybridcont"
    p = subprocess.run([str(exe), "simulate", str(ROOT / "problems" / "capsule"), "--periods", "5", "--T", "1e30s"],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 2, p.stderr
    err = p.stderr.strip()
    assert err.startswith("error: ") and len(err.splitlines()) == 1, err


ROUNDS = textwrap.dedent("""
    import sys, time
    sys.path.insert(0, {tests!r})
    import reference_problems as rp
    from hybridcont import simulate
    S = rp.duffing_erfinv()  # erfinv: the DOP853 loop, a CasADi call per step
    pv = S.param_vector()
    simulate(S, pv, [1.0, 0.0, -3.14159], periods=1)
    for r in range({rounds}):
        print("running", r, flush=True)
        t0 = time.monotonic()
        try:
            simulate(S, pv, [1.0, 0.0, -3.14159], periods=100000)
            print("finished", flush=True)
        except KeyboardInterrupt:
            print("interrupted", flush=True)
""")


def test_ctrl_c_in_the_dop853_loop_is_never_lost():
    """CasADi checks for signals inside its calls and can swallow the KeyboardInterrupt raised
    there (about one Ctrl-C in three in this loop before simulation/signals.py): every one of
    several Ctrl-C must end the run within seconds."""
    rounds = 5
    code = ROUNDS.format(tests=str(ROOT / "tests"), rounds=rounds)
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env={**os.environ, "PYTHONUNBUFFERED": "1"})
    waits = []
    try:
        for r in range(rounds):
            line = p.stdout.readline()
            assert line.split() == ["running", str(r)], (line, p.stderr.read() if p.poll() is not None else "")
            time.sleep(0.3 + 0.17 * r)  # somewhere inside the DOP853 steps
            p.send_signal(signal.SIGINT)
            t0 = time.monotonic()
            import select

            ready, _, _ = select.select([p.stdout], [], [], 8.0)
            assert ready, f"round {r}: the run did not end 8 s after Ctrl-C"
            assert p.stdout.readline().strip() == "interrupted"
            waits.append(time.monotonic() - t0)
        p.wait(timeout=20)
    finally:
        if p.poll() is None:
            p.kill()
    assert max(waits) < 8, waits
