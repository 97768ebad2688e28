"""The paper's Fig. 5 continuation against its cost floor and a brute-force simulation sweep, in one script.

1. Continuation: ``problems/capsule/runs/fig5.toml`` (setup included: problem loading,
   CasADi function construction, the start simulation, every restart), wall time, and the share
   of it spent in sparse factorizations and solves.
2. Cost floor (issue #11): the work per point that cannot be avoided - one residual with its
   sparse Jacobian and one sparse LU (with a solve) of the continuation system of the same size -
   times 3 Newton steps per point, summed over the points of the branch, each point with the
   system of its own mode sequence (timed here, best of several repetitions).  Also shown, not
   in the floor: what every point needs besides (its validity tests and Floquet multipliers,
   once per point) and the ratio to floor + those.
3. Brute force (what users do without continuation): sweep T upward from 72.0 ms on the
   non-impacting attractor and downward from 62 ms on the front-and-back impacting attractor in
   steps of 0.01 ms, each step starting from the last state and simulating ``--periods``
   forcing periods; F1 is where the attractor followed upward is lost (Tc or Vavg jump: the
   grazing GR1 just before it is continuous), F2 where the impacting one is lost.  Both
   located to 0.01 ms.

Prints the special points and the ratios continuation / floor (issue #11: at most 3) and brute
force / continuation (at least 3).

    .venv/bin/python benchmarks/bench_fig5.py [--periods 300] [--no-bruteforce] [--json]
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
from hybridcont.core.linalg import LINALG_STATS, augment, factorize
from hybridcont.orbits.floquet import floquet_multipliers
from hybridcont.orbits.validity import ValidityTests
from hybridcont.runs.runfile import execute_run, load_run, prepare_run

ROOT = Path(__file__).resolve().parents[1]
NEWTON_STEPS = 3


def run_continuation(out):
    LINALG_STATS.update(time=0.0, count=0)
    t0 = time.perf_counter()
    run = load_run(ROOT / "problems" / "capsule" / "runs" / "fig5.toml")
    cr = prepare_run(run, out=str(out))
    branch = execute_run(cr)
    wall = time.perf_counter() - t0
    sp = [(s.label, s.param) for s in branch.special]
    return wall, LINALG_STATS["time"], LINALG_STATS["count"], sp, branch


def _best(fun, reps=15):
    fun()
    best = np.inf
    for _ in range(reps):
        t0 = time.perf_counter()
        fun()
        best = min(best, time.perf_counter() - t0)
    return best


def newton_step_cost(bvp, U, p):
    """(seconds of residual + sparse Jacobian, seconds of LU + solve) of one Newton step of the
    continuation system [F_U F_T; t^T] of this BVP at (U, p)."""
    ev = bvp.compiled
    rng = np.random.default_rng(0)
    t = rng.standard_normal(bvp.n_unknowns + 1)
    t /= np.linalg.norm(t)
    ip = 0

    def evaluate():
        d = ev.full(U, p)
        J = ev.jacobian_U(d["jnz"])
        Jp = ev.jacobian_p(d["jpnz"])[:, [ip]]
        return d, J, Jp

    t_eval = _best(evaluate)
    import scipy.sparse as sp

    _, J, Jp = evaluate()
    M = augment(sp.hstack([J, Jp], format="csc"), t[None, :])
    rhs = np.ones(M.shape[0])
    t_lu = _best(lambda: factorize(M).solve(rhs))
    return t_eval, t_lu


def point_tests_cost(bvp, U, p):
    """Seconds of what every point needs besides its Newton steps: its validity tests (one
    compiled evaluation of the guards on the fine grids, with the refinements of near-zero
    maxima) and its Floquet multipliers (its stability), from the point's own data."""
    vt = ValidityTests(bvp)
    vt.set_reference(U, p)
    parts = bvp.unpack(U)
    t_val = _best(lambda: vt.values(U, p, {"parts": parts}))
    data = bvp.compiled.full(U, p)
    t_mu = _best(lambda: floquet_multipliers(bvp, U, p, data=data))
    return t_val + t_mu


def cost_floor(branch):
    """Sum over the branch's points of NEWTON_STEPS x (residual + Jacobian + LU) of their own
    signature's system; returns (floor seconds, per-signature costs).  The costs also hold
    each signature's point tests (validity + multipliers, see point_tests_cost)."""
    prob_p = {}
    for pt in branch.points:
        if pt.U is not None and pt.signature_id not in prob_p:
            prob_p[pt.signature_id] = (pt.U, pt.pvec)
    costs = {}
    for sid, bvp in enumerate(branch.bvps):
        if sid in prob_p:
            U, p = prob_p[sid]
        else:  # a piece without a stored profile: the cost does not depend on the values
            U, p = np.ones(bvp.n_unknowns), next(iter(prob_p.values()))[1]
        costs[sid] = (bvp.n_unknowns,) + newton_step_cost(bvp, U, p) + (point_tests_cost(bvp, U, p),)
    floor = sum(NEWTON_STEPS * (costs[pt.signature_id][1] + costs[pt.signature_id][2]) for pt in branch.points)
    return floor, costs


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
    ap.add_argument("--no-bruteforce", action="store_true", help="skip the brute-force sweep")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    cpu0 = time.process_time()
    with tempfile.TemporaryDirectory() as tmp:
        wall, t_lin, n_lin, sp, branch = run_continuation(Path(tmp) / "fig5.h5")
    cpu = time.process_time() - cpu0
    floor, costs = cost_floor(branch)
    tests = sum(costs[pt.signature_id][3] for pt in branch.points)
    f1c = [v for lab, v in sp if lab == "SN" and 72.2 < v < 72.4]
    f2c = [v for lab, v in sp if lab == "SN" and 56 < v < 59]
    n = len(branch.points)
    out = {
        "continuation_wall_s": wall,
        "continuation_cpu_s": cpu,
        "linear_algebra_s": t_lin,
        "factorizations": n_lin,
        "linear_algebra_share": t_lin / wall,
        "continuation_points": n,
        "signatures": len(branch.bvps),
        "largest_system": max(c[0] for c in costs.values()) + 1,
        "eval_ms_largest": 1e3 * max(c[1] for c in costs.values()),
        "lu_ms_largest": 1e3 * max(c[2] for c in costs.values()),
        "cost_floor_s": floor,
        "ratio_continuation_over_floor": wall / floor,
        # on a shared machine the process's CPU time is the steadier figure (the floor is a
        # best-of-15 wall time, close to its CPU time)
        "ratio_continuation_cpu_over_floor": cpu / floor,
        # what a point needs besides its Newton steps (its validity tests and multipliers, once
        # per point): not part of the floor, shown to say how much of the rest they are
        "point_tests_s": tests,
        "ratio_continuation_cpu_over_floor_with_point_tests": cpu / (floor + tests),
        "wall_per_point_ms": 1e3 * wall / n,
        "special_points": sp,
        "F1_continuation_ms": f1c[0] if f1c else None,
        "F2_continuation_ms": f2c[0] if f2c else None,
    }
    if not args.no_bruteforce:
        cpu0 = time.process_time()
        t_bf, f1b, f2b, sims = brute_force(args.periods)
        cpu_bf = time.process_time() - cpu0
        out.update({
            "bruteforce_wall_s": t_bf,
            "bruteforce_cpu_s": cpu_bf,
            "ratio_bruteforce_over_continuation_cpu": cpu_bf / cpu,
            "bruteforce_simulations": sims,
            "F1_bruteforce_ms": f1b,
            "F2_bruteforce_ms": f2b,
            "ratio_bruteforce_over_continuation": t_bf / wall,
        })
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        for k, v in out.items():
            if k != "special_points":
                print(f"{k:45s} {v}")
        print("special points:", ", ".join(f"{lab} {v:.7f}" for lab, v in sp))


if __name__ == "__main__":
    main()
