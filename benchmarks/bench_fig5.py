"""The paper's Fig. 5 continuation against a brute-force simulation sweep, in one script.

1. Continuation: ``problems/capsule/runs/fig5.toml`` (setup included: problem loading,
   CasADi function construction, the start simulation), wall time, and the share of it
   spent in sparse linear solves (Newton corrections, tangents).
2. Brute force (what users do without continuation): sweep T upward from 72.0 ms on the
   non-impacting attractor and downward from 62 ms on the front-and-back impacting attractor in
   steps of 0.01 ms, each step starting from the last state and simulating ``--periods``
   forcing periods; F1 is where the attractor followed upward is lost (Tc or Vavg jump: the
   grazing GR1 just before it is continuous), F2 where the impacting one is lost.  Both
   located to 0.01 ms.

Prints both sets of values and the ratio of times.

    .venv/bin/python benchmarks/bench_fig5.py [--periods 300] [--json]
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

import hybridcont  # noqa: F401  (sets single-threaded BLAS before numpy work)
from hybridcont import load_problem, simulate
from hybridcont.core.newton import LINALG_STATS
from hybridcont.runs.runfile import execute_run, load_run, prepare_run

ROOT = Path(__file__).resolve().parents[1]


def run_continuation(out):
    LINALG_STATS.update(time=0.0, count=0)
    t0 = time.perf_counter()
    run = load_run(ROOT / "problems" / "capsule" / "runs" / "fig5.toml")
    cr = prepare_run(run, out=str(out))
    branch = execute_run(cr)
    wall = time.perf_counter() - t0
    sp = [(s.label, s.param) for s in branch.special]
    return wall, LINALG_STATS["time"], LINALG_STATS["count"], sp, branch


def state(prob, pv, res):
    """(Tc, Vavg) of the attractor reached, or None."""
    if res.steady is None:
        return None
    sm = prob.summarize(res.steady, pv)
    return sm["Tc"], sm["Vavg"]


def jumped(a, b):
    """The attractor was lost between two sweep steps: Tc or Vavg jump (a fold is a jump
    onto another attractor; a grazing is continuous)."""
    if a is None or b is None:
        return a is not b
    return abs(a[0] - b[0]) > 0.3 or abs(a[1] - b[1]) > 0.1


def brute_force(periods):
    prob = load_problem(ROOT / "problems" / "capsule")
    t0 = time.perf_counter()
    sims = 0
    # upward from the non-impacting attractor
    T = 72.0
    pv = prob.pvec(prob.parameter_values("aluminium", {"T": f"{T}ms"}))
    z = prob.initial_state({"Xr": "1.5mm", "Vr": "-112mm/s"}, pv)
    res = simulate(prob.system, pv, z, periods=periods)
    last = state(prob, pv, res)
    f1 = None
    while T < 73.0:
        T = round(T + 0.01, 2)
        pv = prob.pvec(prob.parameter_values("aluminium", {"T": f"{T}ms"}))
        res = simulate(prob.system, pv, res.z_final, periods=periods)
        sims += 1
        now = state(prob, pv, res)
        if jumped(last, now):
            f1 = T - 0.005
            break
        last = now
    # downward from the impacting attractor
    T = 62.0
    pv = prob.pvec(prob.parameter_values("aluminium", {"T": f"{T}ms"}))
    res = simulate(prob.system, pv, prob.initial_state({"Xr": "1mm"}, pv), periods=periods)
    last = state(prob, pv, res)
    f2 = None
    while T > 55.0:
        T = round(T - 0.01, 2)
        pv = prob.pvec(prob.parameter_values("aluminium", {"T": f"{T}ms"}))
        res = simulate(prob.system, pv, res.z_final, periods=periods)
        sims += 1
        now = state(prob, pv, res)
        if jumped(last, now):
            f2 = T + 0.005
            break
        last = now
    return time.perf_counter() - t0, f1, f2, sims


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--periods", type=int, default=300, help="periods per sweep step")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        wall, t_lin, n_lin, sp, branch = run_continuation(Path(tmp) / "fig5.h5")
    f1c = [v for lab, v in sp if lab == "SN" and 72.2 < v < 72.4]
    f2c = [v for lab, v in sp if lab == "SN" and 56 < v < 59]
    t_bf, f1b, f2b, sims = brute_force(args.periods)
    out = {
        "continuation_wall_s": wall,
        "linear_solve_s": t_lin,
        "linear_solves": n_lin,
        "linear_solve_share": t_lin / wall,
        "continuation_points": len(branch.points),
        "special_points": sp,
        "F1_continuation_ms": f1c[0] if f1c else None,
        "F2_continuation_ms": f2c[0] if f2c else None,
        "bruteforce_wall_s": t_bf,
        "bruteforce_simulations": sims,
        "F1_bruteforce_ms": f1b,
        "F2_bruteforce_ms": f2b,
        "time_ratio_bruteforce_over_continuation": t_bf / wall,
    }
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        for k, v in out.items():
            if k != "special_points":
                print(f"{k:45s} {v}")
        print("special points:", ", ".join(f"{lab} {v:.6f}" for lab, v in sp))


if __name__ == "__main__":
    main()
