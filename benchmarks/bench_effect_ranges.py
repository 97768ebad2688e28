"""Benchmark (#14): what a fit costs at the ends of every effect's physical range.

A fit searches each effect parameter within its declared range (``Effect.ranges``); a fit that
wanders to an end must not pay minutes per residual there (a fast time constant once made the
exact-flow search cost like 1/tau).  For every effect of both rigs' libraries and every one of its
parameters at the low and the high end of its range (the others at their null values), this
simulates the first condition of the diagnose benchmark for ``PERIODS`` forcing periods and
prints the time against the base model's in the same process (ratio; median of 3), and the
segments.  An end whose ratio is far above 1 is where a fit would stall.
    .venv/bin/python benchmarks/bench_effect_ranges.py [--periods N]
"""
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hybridcont.model.problem import load_problem  # noqa: E402
from hybridcont.simulation.simulator import simulate  # noqa: E402

RIGS = {"capsule": ("aluminium", {"Pd": 0.1833, "T": 0.06, "D": 0.5}),
        "impact_oscillator": (None, {"A": 1.0, "w": 1.0})}


def _time(prob, values, periods, reps=3):
    pv = prob.pvec(values)
    z0 = prob.initial_state({}, pv)
    ts, res = [], None
    for _ in range(reps):
        t0 = time.perf_counter()
        res = simulate(prob.system, pv, z0, periods=periods)
        ts.append(time.perf_counter() - t0)
    return sorted(ts)[len(ts) // 2], len(res.segments)


def main():
    periods = int(sys.argv[sys.argv.index("--periods") + 1]) if "--periods" in sys.argv else 100
    worst = (0.0, "")
    print(f"{'rig':18s} {'effect':22s} {'parameter':15s} {'value':>10s} {'ratio':>7s} {'segments':>9s}")
    for rig, (set_name, cond) in RIGS.items():
        path = str(ROOT / "problems" / rig)
        base = load_problem(path)
        t_base, n_base = _time(base, base.parameter_values(set_name, cond), periods)
        print(f"{rig:18s} {'(base)':22s} {'':15s} {'':>10s} {1.0:7.2f} {n_base:9d}   ({t_base * 1e3:.0f} ms)")
        for name, eff in base.measurement.effects.items():
            prob = load_problem(path, effects=[name])
            null = eff.null_ends()
            for q in eff.parameter_names:
                for end in eff.range_of(q):
                    vals = prob.parameter_values(set_name, {**cond, **null, q: end})
                    t, n = _time(prob, vals, periods)
                    ratio = t / t_base
                    worst = max(worst, (ratio, f"{rig} {name} {q}={end:g}"))
                    print(f"{rig:18s} {name:22s} {q:15s} {end:10.4g} {ratio:7.2f} {n:9d}")
    print(f"worst end: {worst[1]} at {worst[0]:.2f} x the base model's time")


if __name__ == "__main__":
    main()
