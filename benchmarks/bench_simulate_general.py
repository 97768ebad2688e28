"""Simulation off the plain exact-flow path: compiled flows against the DOP853 fallback.

Problems whose modes are not affine in the state, or whose guards are curved:

- ``impact_oscillator``: problems/impact_oscillator (forcing A cos x3 through a phase
  state): exact flow with the forcing as an appended linear oscillator;
- ``moving_stop``: the same oscillator against a sinusoidally moving stop (guard
  x1 - d - a sin x3, a nonlinear reset): exact flow, oscillator, compiled reset;
- ``circular_stop``: a planar oscillator inside a circular stop (guard x^2 + y^2 - R^2,
  reflection reset): exact flow, guards by Taylor arithmetic on it;
- ``duffing``: problems/duffing (cubic stiffness): compiled Taylor series;
- ``capsule_cubic``: the capsule with the ``cubic_spring`` effect (18 nonlinear modes).

Each is simulated in this process by the default simulator and by the fallback of the
simulator before the compiled general flows (``SimulationOptions(general="dop853")``:
scipy's DOP853, rtol = atol = 1e-12, a CasADi call per stage); the ratio of the costs
per forcing period is printed.  Event times (and the states after the events) of both
are compared with a tight event-driven solve_ivp reference (DOP853, rtol 1e-13, atol
1e-15) over the first ``--ref-periods`` forcing periods.

    .venv/bin/python benchmarks/bench_simulate_general.py [--periods 200] [--json]
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

import reference_problems as rp  # noqa: E402

from hybridcont import SimulationOptions, load_problem, simulate  # noqa: E402


def cases():
    io = load_problem(ROOT / "problems" / "impact_oscillator")
    du = load_problem(ROOT / "problems" / "duffing")
    cap = load_problem(ROOT / "problems" / "capsule", effects=["cubic_spring"])
    cap_pv = cap.pvec(cap.parameter_values("aluminium", {"Pd": "172.4mN", "T": "72.2ms", "D": 0.5,
                                                          "k1_cubic": "2e6N/m^3"}))
    ms, cs = rp.moving_stop_oscillator(), rp.circular_stop_oscillator()
    return [
        ("impact_oscillator", io.system, io.pvec(io.parameter_values("recipes")), [0.0, 0.0, -math.pi]),
        ("moving_stop", ms, ms.param_vector(), [0.0, 0.0, -math.pi]),
        ("circular_stop", cs, cs.param_vector(), [0.0, 0.0, 0.0, 0.0, -math.pi]),
        ("duffing", du.system, du.pvec(du.parameter_values("benchmark", {"w": 1.4})), [0.1, 0.0, -math.pi]),
        ("capsule_cubic", cap.system, cap_pv, cap.initial_state({"Xr": "1mm"}, cap_pv)),
    ]


def deviation(res, ref_events, ref_states):
    """Largest event-time and post-event-state deviation from the reference (events in the same order)."""
    got = [(e[0], e[2]) for e in res.events]
    n = min(len(got), len(ref_events))
    if [nm for _, nm in got[:n]] != [nm for _, nm in ref_events[:n]] or n < len(ref_events) - 1:
        return math.inf, math.inf
    dt = max(abs(a[0] - b[0]) for a, b in zip(got[:n], ref_events[:n]))
    after = []
    segs = [s for s in res.segments]
    for k, sg in enumerate(segs[:-1]):
        if sg.exit is not None:
            after.append(segs[k + 1].z0)
    dz = max(float(np.max(np.abs(a - b) / (1 + np.abs(b)))) for a, b in zip(after[:n], ref_states[:n]))
    return dt, dz


def timed(fn, min_time=0.2):
    """Best of repeated runs (at least min_time in total) - the machine is shared."""
    best, total, out = math.inf, 0.0, None
    while total < min_time or best == math.inf:
        t0 = time.perf_counter()
        out = fn()
        dt = time.perf_counter() - t0
        best, total = min(best, dt), total + dt
    return best, out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--periods", type=int, default=200, help="forcing periods of the compiled runs")
    ap.add_argument("--fallback-periods", type=int, default=10, help="forcing periods of the DOP853 runs")
    ap.add_argument("--ref-periods", type=int, default=10, help="forcing periods compared with the reference")
    ap.add_argument("--only", default=None, help="comma-separated case names")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    rows = []
    for name, S, pv, z0 in cases():
        if args.only and name not in args.only.split(","):
            continue
        T = float(S.period_function()(pv))
        new = SimulationOptions()
        old = SimulationOptions(general="dop853")
        simulate(S, pv, z0, periods=2, options=new)  # warm-up: kernels loaded, tables built
        simulate(S, pv, z0, periods=1, options=old)
        t_new, _ = timed(lambda: simulate(S, pv, z0, periods=args.periods, options=new))
        t_old, _ = timed(lambda: simulate(S, pv, z0, periods=args.fallback_periods, options=old), 0.0)
        t_ref = args.ref_periods * T * (1 - 1e-9)
        ref_ev, ref_z = rp.ivp_events(S, pv, z0, t_ref)
        r_new = simulate(S, pv, z0, t_end=t_ref, options=new)
        r_old = simulate(S, pv, z0, t_end=t_ref, options=old)
        dt_new, dz_new = deviation(r_new, ref_ev, ref_z)
        dt_old, dz_old = deviation(r_old, ref_ev, ref_z)
        tab = r_new._tables()
        per_new, per_old = t_new / args.periods, t_old / args.fallback_periods
        rows.append({
            "case": name, "modes": sorted(set(tab.kind)), "oscillators": tab.n_ext - tab.n,
            "events_per_period": len(r_new.events) / args.ref_periods,
            "time_per_period_compiled_s": per_new, "time_per_period_dop853_s": per_old, "speedup": per_old / per_new,
            "reference_events": len(ref_ev),
            "event_time_deviation_compiled": dt_new, "event_time_deviation_dop853": dt_old,
            "state_deviation_compiled": dz_new, "state_deviation_dop853": dz_old,
        })
    if args.json:
        print(json.dumps(rows, indent=2))
        return rows
    print(f"{'case':18s} {'kinds':18s} {'ev/T':>5s} {'compiled/T':>11s} {'dop853/T':>10s} {'speedup':>8s} "
          f"{'dt compiled':>12s} {'dt dop853':>10s} {'dz compiled':>12s} {'dz dop853':>10s}")
    for r in rows:
        print(f"{r['case']:18s} {','.join(r['modes']):18s} {r['events_per_period']:5.1f} "
              f"{r['time_per_period_compiled_s']:11.2e} {r['time_per_period_dop853_s']:10.2e} {r['speedup']:8.0f} "
              f"{r['event_time_deviation_compiled']:12.1e} {r['event_time_deviation_dop853']:10.1e} "
              f"{r['state_deviation_compiled']:12.1e} {r['state_deviation_dop853']:10.1e}")
    print("(aim: speedup >= 20, compiled event times within 1e-10 of the tight reference)")
    return rows


if __name__ == "__main__":
    main()
