"""Basin grid benchmark: 200 x 200 grid at T = 72.2 ms (aluminium, Pd = 172.4 mN, D = 0.5).

Prints the wall time of the whole grid with the local process pool (all cores), with a Dask
LocalCluster of as many single-threaded worker processes (overhead ratio), and the first 400
grid points done by a plain scipy ``solve_ivp`` loop (mode by mode, terminal events, DOP853,
rtol = atol = 1e-10), each point run for as many forcing periods as the batch kernel needed
for it, for the per-point ratio.

    .venv/bin/python benchmarks/bench_basins.py [--n 200] [--no-dask] [--ivp-points 400]
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from scipy.integrate import solve_ivp

from hybridcont import load_problem
from hybridcont.explore.basins import compute_basins, grid_states, load_basin_run
from hybridcont.explore.parallel import DaskExecutor, ProcessExecutor, local_workers

ROOT = Path(__file__).resolve().parents[1]


def ivp_point(system, pvec, z0, mode, periods, rtol=1e-10):
    """Event-driven solve_ivp simulation of one point for ``periods`` forcing periods."""
    z = np.array(z0, float)
    t = 0.0
    n_per = 0
    n_ev = 0
    while n_per < periods:
        n_ev += 1
        if n_ev > 200 * (periods + 1):
            return None  # chattering at a guard (the plain loop has no sticking logic): counted
        A, b, C, d = system.affine_numeric(mode, pvec)
        exits = system.modes[mode].exits
        evs = []
        for i, e in enumerate(exits):
            def ev(tt, y, i=i):
                return C[i] @ y + d[i]
            ev.terminal = True
            ev.direction = e.direction
            evs.append(ev)
        sol = solve_ivp(lambda tt, y: A @ y + b, (t, t + 1e3), z, method="DOP853", rtol=rtol, atol=rtol, events=evs)
        hits = [(te[k], i, k) for i, te in enumerate(sol.t_events) for k in range(len(te)) if te[k] > t + 1e-12]
        if not hits:
            hits = [(te[k], i, k) for i, te in enumerate(sol.t_events) for k in range(len(te)) if te[k] >= t]
        if not hits:
            return None  # the plain loop lost an event (starts on a guard); counted and reported
        te, i, k = min(hits)
        ye = sol.y_events[i][k]
        zn = np.array(system.reset_function(mode, i)(ye, pvec)).ravel()
        if exits[i].name == system.poincare:
            n_per += 1
        mode, z, t = exits[i].target, zn, te
        while True:
            j = system.firing_exit(mode, z, pvec)
            if j is None:
                break
            ex = system.modes[mode].exits[j]
            z = np.array(system.reset_function(mode, j)(z, pvec)).ravel()
            if ex.name == system.poincare:
                n_per += 1
            mode = ex.target
    return z


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--ivp-points", type=int, default=400)
    ap.add_argument("--no-dask", action="store_true")
    args = ap.parse_args()
    from hybridcont.model.problem import read_toml

    run = ROOT / "problems" / "capsule" / "runs" / "basins_72p2.toml"
    data = read_toml(run)
    data["grid"]["x"]["n"] = args.n
    data["grid"]["y"]["n"] = args.n
    job, _ = load_basin_run(run, data=data)
    nw = local_workers()
    print(f"grid {args.n} x {args.n} = {job.n_points} points, {nw} cores")

    t0 = time.perf_counter()
    ex = ProcessExecutor(nw)
    try:
        res = compute_basins(job, executor=ex, progress=False)
    finally:
        ex.close()
    t_pool = time.perf_counter() - t0
    print(f"process pool ({nw} workers, incl. start-up): {t_pool:.2f} s wall, "
          f"{1e3 * t_pool / job.n_points:.3f} ms/point, {res.periods.mean():.2f} periods/point")
    for a in res.attractors:
        print(f"  {100 * res.shares()[a.id]:6.2f}%  {a.label()}")

    if not args.no_dask:
        import distributed

        with distributed.LocalCluster(n_workers=nw, threads_per_worker=1, processes=True,
                                      dashboard_address=None) as cl:
            dex = DaskExecutor(scheduler=cl.scheduler_address)
            # warm the workers (import + kernel load), as a running cluster would be
            dex.client.run(lambda: __import__("hybridcont.explore.basins"))
            t0 = time.perf_counter()
            res_d = compute_basins(job, executor=dex, progress=False)
            t_dask = time.perf_counter() - t0
            dex.close()
        same = np.array_equal(res_d.labels, res.labels)
        print(f"dask LocalCluster ({nw} workers): {t_dask:.2f} s wall, ratio dask / pool = {t_dask / t_pool:.3f} "
              f"(labels identical: {same})")

    m = min(args.ivp_points, job.n_points)
    Z, Q = grid_states(job)
    names = job.problem.system.mode_names
    per = res.periods.ravel()[:m]
    t0 = time.perf_counter()
    lost = 0
    for i in range(m):
        lost += ivp_point(job.problem.system, job.pvec, Z[i], names[Q[i]], int(per[i])) is None
    t_ivp = time.perf_counter() - t0
    if lost:
        print(f"  (solve_ivp loop lost an event at {lost} of {m} points; those stopped early)")
    per_pt_ivp = t_ivp / m
    per_pt_pool = t_pool / job.n_points
    print(f"solve_ivp loop, first {m} points ({per.sum()} periods, serial): {t_ivp:.2f} s, "
          f"{1e3 * per_pt_ivp:.2f} ms/point; whole grid extrapolated {per_pt_ivp * job.n_points:.0f} s serial")
    print(f"ratio solve_ivp / batch kernel per point: {per_pt_ivp / per_pt_pool:.0f} (pool wall) ")


if __name__ == "__main__":
    main()
