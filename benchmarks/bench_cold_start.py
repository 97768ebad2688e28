"""First run of a version on a machine (cold: no compiled kernels cached) against later runs (warm).

Each command runs in a fresh process.  COLD: ``HYBRIDCONT_CACHE_DIR`` points at a new empty
folder, so numba compiles every simulator kernel the command calls (what a new user, or a
grader on a fresh machine, waits for); WARM: the same folder again, the kernels are loaded
from it.  Wall and CPU seconds of each run and the ratio cold / warm are printed; the cost of
compiling is cold - warm.  Commands (shipped problems, each a different kernel variant):

- ``continue_A``: ``hybridcont continue problems/impact_oscillator/runs/continue_A.toml`` (exact
  flows with the forcing as a linear oscillator; #11 asks for under 2 s wall including its
  start simulation);
- ``simulate_duffing``: ``hybridcont simulate problems/duffing`` (a nonlinear field: the
  Taylor-series kernels, so the general variant of the event loop).

``--breakdown`` compiles the kernels of ``continue_A`` in this process instead and prints the
compile time of every kernel (numba's compile events: exclusive of the kernels it calls,
inclusive, and the LLVM part), largest first.

    .venv/bin/python benchmarks/bench_cold_start.py [--repeat 2] [--json] [--breakdown]
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HC = [str(Path(sys.executable).with_name("hybridcont"))]  # the console script next to this Python

CASES = {
    "continue_A": ["continue", "problems/impact_oscillator/runs/continue_A.toml", "--no-plot", "--quiet", "--json"],
    "simulate_duffing": ["simulate", "problems/duffing", "--periods", "50", "--quiet", "--json"],
}


def run(args, cache, out):
    """(wall s, CPU s) of one fresh process of ``hybridcont args`` with the kernel cache ``cache``."""
    env = dict(os.environ, HYBRIDCONT_CACHE_DIR=str(cache), MPLBACKEND="Agg")
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    p = subprocess.run(HC + args + ["--out", str(out)], cwd=ROOT, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if p.returncode != 0:
        raise SystemExit(f"bench_cold_start: '{' '.join(args)}' failed (exit {p.returncode}): {p.stderr.strip()[-300:]}")
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def breakdown():
    """Compile every kernel continue_A needs in this process; per-kernel seconds, largest first."""
    os.environ["HYBRIDCONT_CACHE_DIR"] = tempfile.mkdtemp(prefix="hc-cold-")
    from numba.core import event

    stack, rows, llvm = [], [], [0.0]

    class Compile(event.Listener):
        def on_start(self, ev):
            stack.append([ev.data["dispatcher"].py_func.__qualname__, time.perf_counter(), 0.0, 0.0])

        def on_end(self, ev):
            name, t0, inner, ll = stack.pop()
            dt = time.perf_counter() - t0
            if stack:
                stack[-1][2] += dt
            rows.append((name, dt - inner, dt, ll))

    class Llvm(event.Listener):
        def on_start(self, ev):
            self.t0 = time.perf_counter()

        def on_end(self, ev):
            dt = time.perf_counter() - self.t0
            llvm[0] += dt
            if stack:
                stack[-1][3] += dt

    event.register("numba:compile", Compile())
    event.register("numba:llvm_lock", Llvm())
    from hybridcont.cli.app import main

    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        main.main(CASES["continue_A"][:-1] + ["--out", str(Path(tmp) / "a.h5")], standalone_mode=False)
    total = time.perf_counter() - t0
    rows.sort(key=lambda r: -r[1])
    print(f"continue_A in-process, cold: {total:.1f} s; compiling {sum(r[1] for r in rows):.1f} s "
          f"({len(rows)} compilations, LLVM {llvm[0]:.1f} s)")
    print(f"{'exclusive':>9s} {'inclusive':>9s} {'LLVM':>6s}  kernel")
    for name, excl, incl, ll in rows:
        if excl >= 0.05:
            print(f"{excl:9.2f} {incl:9.2f} {ll:6.2f}  {name}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=2, help="cold/warm pairs per command (default 2)")
    ap.add_argument("--cases", default=",".join(CASES), help="comma-separated subset of " + ", ".join(CASES))
    ap.add_argument("--json", action="store_true", help="print the rows as JSON")
    ap.add_argument("--breakdown", action="store_true", help="per-kernel compile times of continue_A instead")
    a = ap.parse_args(argv)
    if a.breakdown:
        return breakdown()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for case in a.cases.split(","):
            args = CASES[case]
            for r in range(a.repeat):
                cache = Path(tmp) / f"cache-{case}-{r}"
                cache.mkdir()
                out = Path(tmp) / f"{case}-{r}.h5"
                cold = run(args, cache, out)
                warm = run(args, cache, out)  # the pair back to back: the machine's load is shared
                rows.append({"case": case, "cold_wall": cold[0], "cold_cpu": cold[1], "warm_wall": warm[0],
                             "warm_cpu": warm[1], "ratio_wall": cold[0] / warm[0], "ratio_cpu": cold[1] / warm[1]})
    if a.json:
        print(json.dumps(rows, indent=2))
        return
    print(f"{'case':18s} {'cold wall':>9s} {'cold CPU':>9s} {'warm wall':>9s} {'warm CPU':>9s} "
          f"{'cold/warm wall':>14s} {'CPU':>6s}")
    for r in rows:
        print(f"{r['case']:18s} {r['cold_wall']:9.2f} {r['cold_cpu']:9.2f} {r['warm_wall']:9.2f} {r['warm_cpu']:9.2f} "
              f"{r['ratio_wall']:14.2f} {r['ratio_cpu']:6.2f}")


if __name__ == "__main__":
    main()
