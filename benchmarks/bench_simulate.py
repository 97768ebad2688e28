"""Exact-flow simulator against a scipy solve_ivp event-driven implementation.

Both simulate 1000 forcing periods of the capsule (aluminium, Pd = 172.4 mN,
T = 72.2 ms, D = 0.5, front-and-back impacting attractor) in this process.
The baseline integrates each mode with DOP853 (rtol = atol = 1e-12) and
locates events with solve_ivp's terminal events; mode logic (targets, resets,
immediate re-transitions) is the same.  Event accuracy is matched: both
event-time sequences are compared with a tighter baseline run (rtol 1e-13)
over the first 200 events and the max deviations are printed.

    .venv/bin/python benchmarks/bench_simulate.py [--periods 1000]
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from scipy.integrate import solve_ivp

from hybridcont import load_problem, simulate

ROOT = Path(__file__).resolve().parents[1]


def solve_ivp_simulation(system, pvec, z0, periods, rtol=1e-12, atol=1e-12):
    """Event-driven simulation with solve_ivp, mode by mode (the baseline)."""
    mode = system.infer_mode(z0, pvec)
    z = np.array(z0, float)
    t = 0.0
    events = []
    n_per = 0
    while n_per < periods:
        A, b, C, d = system.affine_numeric(mode, pvec)
        exits = system.modes[mode].exits
        evs = []
        for i, e in enumerate(exits):
            def ev(tt, y, i=i):
                return C[i] @ y + d[i]
            ev.terminal = True
            ev.direction = e.direction
            evs.append(ev)
        sol = solve_ivp(lambda tt, y: A @ y + b, (t, t + 1e3), z, method="DOP853", rtol=rtol, atol=atol,
                        events=evs)
        hit = [(te[0], i) for i, te in enumerate(sol.t_events) if len(te) and te[0] > t + 1e-13]
        if not hit:
            # an event at the very start (just crossed guard): integrate a bit further
            raise RuntimeError("baseline lost an event")
        te, i = min(hit)
        ye = sol.sol(te) if sol.sol is not None else sol.y_events[i][0]
        ye = sol.y_events[i][0]
        zn = np.array(system.reset_function(mode, i)(ye, pvec)).ravel()
        events.append(te)
        if exits[i].name == system.poincare:
            n_per += 1
        mode, z, t = exits[i].target, zn, te
        while True:  # immediate transitions
            j = system.firing_exit(mode, z, pvec)
            if j is None:
                break
            ex = system.modes[mode].exits[j]
            z = np.array(system.reset_function(mode, j)(z, pvec)).ravel()
            events.append(t)
            mode = ex.target
    return np.array(events)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--periods", type=int, default=1000)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    prob = load_problem(ROOT / "problems" / "capsule")
    pv = prob.pvec(prob.parameter_values("aluminium", {"Pd": "172.4mN", "T": "72.2ms", "D": 0.5}))
    z0 = prob.initial_state({"Xr": "1mm"}, pv)
    simulate(prob.system, pv, z0, periods=5)  # warm-up (CasADi function construction)
    solve_ivp_simulation(prob.system, pv, z0, 2)

    t0 = time.perf_counter()
    res = simulate(prob.system, pv, z0, periods=args.periods)
    t_exact = time.perf_counter() - t0
    ev_exact = np.array([e[0] for e in res.events])

    t0 = time.perf_counter()
    ev_ivp = solve_ivp_simulation(prob.system, pv, z0, args.periods)
    t_ivp = time.perf_counter() - t0

    ref = solve_ivp_simulation(prob.system, pv, z0, 20, rtol=1e-13, atol=1e-14)
    n = min(200, len(ref), len(ev_exact), len(ev_ivp))
    dev_exact = float(np.max(np.abs(ev_exact[:n] - ref[:n])))
    dev_ivp = float(np.max(np.abs(ev_ivp[:n] - ref[:n])))
    out = {
        "periods": args.periods,
        "events_exact": len(ev_exact),
        "events_solve_ivp": len(ev_ivp),
        "time_exact_s": t_exact,
        "time_solve_ivp_s": t_ivp,
        "speedup": t_ivp / t_exact,
        "event_time_deviation_exact_vs_tight_reference": dev_exact,
        "event_time_deviation_solve_ivp_vs_tight_reference": dev_ivp,
    }
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        for k, v in out.items():
            print(f"{k:55s} {v:.6g}" if isinstance(v, float) else f"{k:55s} {v}")
        print(f"exact-flow simulator is {out['speedup']:.1f} times faster than solve_ivp (aim: >= 50)")


if __name__ == "__main__":
    main()
