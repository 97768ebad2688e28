"""Timing of the continuation core on a sparse chain problem.

    F_0 = x_0^2 + p,   F_i = x_i - x_{i-1}  (i = 1..n-1),   u = (x_0..x_{n-1}, p)

has a fold at p = 0.  Run: ``python benchmarks/bench_continuation_core.py [n ...]``.
"""
import sys
import time

import numpy as np
import scipy.sparse as sp

from hybridcont.core.continuation import ContinuationProblem, ContinuationSettings, Monitor, PseudoArclength, continuation


def chain_problem(n):
    rows = np.concatenate([[0, 0], np.arange(1, n), np.arange(1, n)])
    cols = np.concatenate([[0, n], np.arange(1, n), np.arange(0, n - 1)])
    base = np.concatenate([[0.0, 1.0], np.ones(n - 1), -np.ones(n - 1)])

    def residual(u):
        x, p = u[:n], u[n]
        return np.concatenate([[x[0] ** 2 + p], x[1:] - x[:-1]])

    def jacobian(u):
        vals = base.copy()
        vals[0] = 2.0 * u[0]
        return sp.csr_matrix((vals, (rows, cols)), shape=(n, n + 1))

    return ContinuationProblem(residual=residual, jacobian=jacobian, name=f"chain{n}",
                               monitors=[Monitor.component("p", n), Monitor.component("x0", 0)])


def main(sizes):
    settings = ContinuationSettings(ds=0.05, ds_max=0.2, max_steps=100, bounds={"x0": (-2.0, 1.5)})
    for n in sizes:
        prob = chain_problem(n)
        u0 = np.concatenate([-np.ones(n), [-1.0]])
        t0 = time.perf_counter()
        br = continuation(prob, PseudoArclength(), settings, u0)
        dt = time.perf_counter() - t0
        fp = br.special("FP")
        print(f"n={n:7d}  points={len(br):4d}  time={dt:7.3f}s  per point={1e3 * dt / len(br):7.2f} ms  "
              f"fold p={fp[0].monitors['p'] if fp else float('nan'):.2e}  status={br.status}")


if __name__ == "__main__":
    main([int(a) for a in sys.argv[1:]] or [100, 1000, 10000, 100000])
