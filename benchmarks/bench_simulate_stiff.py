"""A fast stable time constant on the exact flow (issue #14): the capsule with the actuator lag.

The fitted aluminium capsule of issue #14 (Pd 0.2 N, T 118.4 ms, D 0.56, mu 0.3212, k1 40.22,
k2 17846, k3 15337 N/m, c 0.539 N s/m) simulates 100 forcing periods from the default initial
state: the base model, then the model with ``actuator_lag`` at several tau_a.  All in this
process, best of ``--repeat`` runs each; printed: time, ratio to the base model, segments,
whether the segment sequence is the base model's, the largest event-time difference to the
base model and the steady state's period.  With ``--full-grid`` the lag at tau_a = 1e-6 s is
also run without the slow twins (every step on the fast grid: the simulator before #14).

    .venv/bin/python benchmarks/bench_simulate_stiff.py [--periods 100] [--json]
"""
from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np

from hybridcont import load_problem, simulate
from hybridcont.simulation import simulator

ROOT = Path(__file__).resolve().parents[1]
COND = {"Pd": 0.2, "T": 0.1184, "D": 0.56, "mu": 0.3212, "k1": 40.22, "k2": 17846, "k3": 15337, "c": 0.539}
TAUS = (0.0, 1e-4, 1e-6, 1e-8, 1e-9)


def _best(prob, over, periods, repeat):
    pv = prob.pvec(prob.parameter_values("aluminium", {**COND, **over}))
    z0 = prob.initial_state({}, pv)
    simulate(prob.system, pv, z0, periods=1)  # tables and kernels built
    best, res = math.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        res = simulate(prob.system, pv, z0, periods=periods)
        best = min(best, time.perf_counter() - t0)
    return best, res


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--periods", type=int, default=100)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--full-grid", action="store_true", help="also time tau_a = 1e-6 s without the slow twins")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    base = load_problem(ROOT / "problems" / "capsule")
    lag = load_problem(ROOT / "problems" / "capsule", effects=["actuator_lag"])
    tb, rb = _best(base, {}, args.periods, args.repeat)
    modes = [s.mode for s in rb.segments]
    tb_ev = np.array([s.t1 for s in rb.segments])
    rows = [{"case": "base model", "time_s": tb, "ratio": 1.0, "segments": len(modes), "same_segments": True,
             "max_event_time_difference": 0.0, "steady_period": rb.steady.k if rb.steady else None}]
    cases = [(f"actuator_lag tau_a={tau:g} s", tau) for tau in TAUS]
    for name, tau in cases:
        t, r = _best(lag, {"tau_a": tau}, args.periods, args.repeat)
        same = [s.mode for s in r.segments] == modes
        rows.append({"case": name, "time_s": t, "ratio": t / tb, "segments": len(r.segments), "same_segments": same,
                     "max_event_time_difference": float(np.max(np.abs(np.array([s.t1 for s in r.segments]) - tb_ev)))
                     if same else None, "steady_period": r.steady.k if r.steady else None})
    if args.full_grid:
        gain = simulator._SPLIT_GAIN
        simulator._SPLIT_GAIN = math.inf  # no slow twins: the full grid everywhere
        lag.system._fun_cache.pop("_tables", None)
        try:
            t, r = _best(lag, {"tau_a": 1e-6}, args.periods, 1)
        finally:
            simulator._SPLIT_GAIN = gain
            lag.system._fun_cache.pop("_tables", None)
        rows.append({"case": "actuator_lag tau_a=1e-06 s, full grid", "time_s": t, "ratio": t / tb,
                     "segments": len(r.segments), "same_segments": [s.mode for s in r.segments] == modes,
                     "max_event_time_difference": None, "steady_period": r.steady.k if r.steady else None})
    ok = all(r["ratio"] < 2.0 and r["same_segments"] for r in rows[1:] if r["case"].endswith(("1e-06 s", "1e-09 s")))
    out = {"periods": args.periods, "rows": rows, "lag_at_1e-6_and_1e-9_under_twice_base_same_segments": ok}
    if args.json:
        print(json.dumps(out, indent=2))
        return
    print(f"{'case':40s} {'time [s]':>9s} {'ratio':>7s} {'segs':>6s} same  {'max |dt_event|':>14s} steady k")
    for r in rows:
        dt = r["max_event_time_difference"]
        print(f"{r['case']:40s} {r['time_s']:9.4f} {r['ratio']:7.2f} {r['segments']:6d} {str(r['same_segments']):5s} "
              f"{'-' if dt is None else f'{dt:.3g}':>14s} {r['steady_period']}")
    print(f"tau_a = 1e-6 s and 1e-9 s under twice the base model's time with its segments: {ok}")


if __name__ == "__main__":
    main()
