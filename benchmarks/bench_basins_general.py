"""Basins of non-affine problems: the batch kernel against per-point simulation (ratios, one script).

1. The impact oscillator (oscillator states of cos x3) at A = 0.18, w = 1.1: an N x N grid by the
   batch kernel (serial, one core), against ``simulate`` run from each of the first ``--points``
   grid points to its steady state (``stop_at_steady``, the same ``steady_tol``; what a user
   without basins would script): time per point and the ratio.
2. The same points through the DOP853 fallback's driver (``simulate`` one period per call with
   the kernel's recognition) on the same compiled flows: the driver's cost alone.
3. Duffing (Taylor series) against the same Duffing with its cubic term through erfinv (no Taylor
   rule: the simulator's DOP853 fallback, as basins runs it for such problems): per point.

Timings are processor time of this process (``time.process_time``) after a warm-up (numba
kernels compiled/loaded), so the ratios hold on a loaded machine.

    .venv/bin/python benchmarks/bench_basins_general.py [--n 40] [--points 200] [--fallback-points 4]
"""
from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import sys

import numpy as np

from hybridcont import SimulationOptions, load_problem, simulate
from hybridcont.explore.basins import (BasinJob, BasinSettings, GridAxis, classify_points, compute_basins,
                                       grid_states, numeric_tables)
from hybridcont.model.problem import Problem

ROOT = Path(__file__).resolve().parents[1]
PI = math.pi
sys.path.insert(0, str(ROOT / "tests"))
import reference_problems as rp  # noqa: E402


def cpu(fn, *a, **k):
    t0 = time.process_time()
    out = fn(*a, **k)
    return out, time.process_time() - t0


def duffing_erfinv():
    """Duffing with its cubic through erfinv (no Taylor rule): the DOP853 fallback."""
    return Problem(rp.duffing_erfinv(), name="duffing_erfinv", initial_defaults={"x3": -PI})


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=40)
    ap.add_argument("--points", type=int, default=200)
    ap.add_argument("--fallback-points", type=int, default=4)
    args = ap.parse_args()
    s = BasinSettings(max_periods=400)

    # 1. impact oscillator: batch kernel vs simulate per point
    io = load_problem(ROOT / "problems" / "impact_oscillator")
    vals = io.parameter_values(None, {"A": 0.18, "w": 1.1})
    job = BasinJob(io, vals, GridAxis("x1", np.linspace(-2.5, 0.95, args.n)),
                   GridAxis("x2", np.linspace(-2.5, 2.5, args.n)), {"x3": -PI}, s)
    warm = BasinJob(io, vals, GridAxis("x1", np.array([0.0, 0.5])), GridAxis("x2", np.array([0.0])), {"x3": -PI}, s)
    compute_basins(warm, executor="serial", progress=False)
    res, t_batch = cpu(compute_basins, job, executor="serial", progress=False)
    per_batch = t_batch / job.n_points
    Z, Q = grid_states(job)
    m = min(args.points, len(Z))
    opts = SimulationOptions(record=False, stop_at_steady=True, steady_tol=s.steady_tol, max_period=s.max_period,
                             min_periods=s.min_periods)
    simulate(io.system, job.pvec, Z[0], periods=s.max_periods, options=opts)
    _, t_sim = cpu(lambda: [simulate(io.system, job.pvec, Z[i], periods=s.max_periods, options=opts) for i in range(m)])
    per_sim = t_sim / m
    print(f"impact oscillator {args.n}x{args.n}: {len(res.attractors)} attractors, "
          f"{res.summary()['mean_periods']:.1f} periods per point")
    print(f"  batch kernel (whole grid, attractor discovery included): {1e3 * per_batch:.3f} ms CPU per point")
    print(f"  simulate to steady state, per point ({m} points):        {1e3 * per_sim:.3f} ms CPU per point")
    print(f"  ratio simulate / batch kernel: {per_sim / per_batch:.1f}")

    # 2. the fallback's per-period driver on the same compiled flows
    tabs = numeric_tables(io.system, job.pvec)
    known = [(a.raw_id, a.points) for a in res.attractors]
    sub = np.arange(min(m, 100))
    drv = dict(tabs, compiled=False)
    _, t_k = cpu(classify_points, tabs, Z[sub], Q[sub], known, s)
    _, t_d = cpu(classify_points, drv, Z[sub], Q[sub], known, s, problem=io)
    print(f"  {len(sub)} points against the known attractors: kernel {1e3 * t_k / len(sub):.3f} ms, "
          f"per-period simulate driver {1e3 * t_d / len(sub):.3f} ms per point: ratio {t_d / t_k:.1f}")

    # 3. Duffing: Taylor series (compiled) vs the DOP853 fallback
    du = load_problem(ROOT / "problems" / "duffing")
    dvals = du.parameter_values(None, {"F": 2.0, "w": 2.5})
    k = args.fallback_points
    axes = (GridAxis("x1", np.linspace(-3, 3, k)), GridAxis("x2", np.array([0.0])))
    compute_basins(BasinJob(du, dvals, *axes, {"x3": -PI}, s), executor="serial", progress=False)
    r1, t1 = cpu(compute_basins, BasinJob(du, dvals, *axes, {"x3": -PI}, s), executor="serial", progress=False)
    fb = duffing_erfinv()
    t0w = time.perf_counter()
    r2, t2 = cpu(compute_basins, BasinJob(fb, {kk: float(v) for kk, v in dvals.items()}, *axes, {"x3": -PI}, s),
                 executor="serial", progress=False)
    same = bool(np.array_equal(r1.labels, r2.labels))
    print(f"duffing {k} points: compiled {1e3 * t1 / k:.2f} ms CPU per point, DOP853 fallback {1e3 * t2 / k:.1f} ms "
          f"per point ({time.perf_counter() - t0w:.1f} s wall): ratio {t2 / t1:.0f}; labels identical: {same}")


if __name__ == "__main__":
    main()
