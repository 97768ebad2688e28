"""Time per point of two-parameter continuation against one-parameter runs of the same problem.

All in one script, from nothing (no earlier output needed):

1. One-parameter runs in T (capsule, aluminium, Pd = 172.4 mN, D = 0.5): from the non-impacting
   orbit at 71 ms up through the fold F1 (~72.28 ms), and from the front-and-back impacting orbit
   at 62 ms down through the fold F2 (~57.26 ms).  Baseline: their time per point.
2. Fig. 7b's fold curves: F1 and F2 continued in (D, T) for D in [0.47, 0.51], up and down
   (the minimally augmented fold condition ``fold = 0``, ``problems/capsule/runs/fig7b.toml``'s
   settings), started from the SN points of step 1.
3. A monitor-condition curve: the event Vavg = 1.6 mm/s on the F2 run (front-and-back impacting
   orbits, ~60 ms) continued in (D, T) with ``active = {Vavg = 1.6}`` (orbits of equal average
   speed), up and down.  (The paper's Vavg = 0 curve, fig10.toml, needs the period-2 branch of
   fig9.toml, a run of minutes; started from the period-1 orbit's Vavg = 0 point, D = 0.4673 on
   the intestine, the curve failed at once in a trial: singular tangent at the start.)

Prints, per run, points, wall time (``execute_run``: BVP set-up and every point; the start -
simulation or reading the stored point - is timed apart as ``prepare``) and seconds per point,
and the ratios two-parameter / one-parameter seconds per point.

    .venv/bin/python benchmarks/bench_two_parameter.py [--json] [--part all|folds|vconst]
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import hybridcont  # noqa: F401  (sets single-threaded BLAS before numpy work)
from hybridcont.runs.runfile import execute_run, load_run, prepare_run

ROOT = Path(__file__).resolve().parents[1]
CAPSULE = ROOT / "problems" / "capsule"

_COMMON = """
problem = "{problem}"
surface = "{surface}"
out = "{out}"
name = "{name}"
"""

RUNS = {
    # one-parameter, aluminium: F1 from the non-impacting orbit
    "T_F1": ("one", """
[fixed]
Pd = "172.4 mN"
D = 0.5
T = "71 ms"
[continuation]
parameter = "T"
range = ["71 ms", "72.4 ms"]
direction = "up"
[start]
x0 = {Xr = "1.5 mm", Vr = "-112 mm/s"}
periods = 300
[settings]
ds = 0.05
ds_max = 0.5
max_steps = 30
ntst = 10
ncol = 4
"""),
    # one-parameter, aluminium: F2 from the front-and-back impacting orbit
    "T_F2": ("one", """
[fixed]
Pd = "172.4 mN"
D = 0.5
T = "62 ms"
[continuation]
parameter = "T"
range = ["56 ms", "62.5 ms"]
direction = "down"
[start]
x0 = {Xr = "1 mm"}
periods = 300
[monitors]
events = [{monitor = "Vavg", value = 1.6, label = "V16"}]
[settings]
ds = 0.05
ds_max = 0.5
max_steps = 40
ntst = 10
ncol = 4
"""),
}

CURVE = """
[fixed]
Pd = "172.4 mN"
[continuation]
parameter = "D"
range = [0.47, 0.51]
extra_parameters = ["T"]
active = {{{active} = {value}}}
direction = "{direction}"
[start]
file = "{start}"
label = "{label}"
[settings]
ds = 0.02
ds_max = 0.1
max_steps = {max_steps}
detect_pd = false
detect_ns = false
"""


def run_one(tmp, name, surface, body):
    path = tmp / f"{name}.toml"
    out = tmp / f"{name}.h5"
    path.write_text(_COMMON.format(problem=CAPSULE, surface=surface, out=out, name=name) + body)
    t0 = time.perf_counter()
    cr = prepare_run(load_run(path))
    t1 = time.perf_counter()
    br = execute_run(cr)
    t2 = time.perf_counter()
    n = len(br.points)
    return out, {"name": name, "points": n, "prepare_s": t1 - t0, "wall_s": t2 - t1, "s_per_point": (t2 - t1) / max(n, 1),
                 "special": [f"{s.label} {s.param:.6g}" for s in br.special if s.label != "EP"],
                 "message": br.message}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--max-steps", type=int, default=200, help="steps per fold curve (they end at the D bounds first)")
    ap.add_argument("--vavg-steps", type=int, default=30, help="steps per Vavg curve (its mode sequence keeps changing "
                                                                "towards small D)")
    ap.add_argument("--part", choices=["all", "folds", "vconst"], default="all", help="run only part of the benchmark")
    args = ap.parse_args()
    t_start = time.perf_counter()
    rows = {}
    log = (lambda m: None) if args.json else print
    with tempfile.TemporaryDirectory(prefix="bench2p_") as td:
        tmp = Path(td)
        files = {}
        want = {"all": RUNS, "folds": ["T_F1", "T_F2"], "vconst": ["T_F2"]}[args.part]
        for name, (_, body) in RUNS.items():
            if name not in want:
                continue
            files[name], rows[name] = run_one(tmp, name, "aluminium", body)
            log(f"{name}: {rows[name]['points']} points, {rows[name]['s_per_point']:.3f} s/point "
                f"({', '.join(rows[name]['special'])})")
        for fold, src in (("F1", "T_F1"), ("F2", "T_F2")) if args.part != "vconst" else ():
            for d in ("up", "down"):
                nm = f"{fold}_{d}"
                _, rows[nm] = run_one(tmp, nm, "aluminium",
                                      CURVE.format(active="fold", value=0.0, label="SN", direction=d,
                                                   start=files[src], max_steps=args.max_steps))
                log(f"{nm}: {rows[nm]['points']} points, {rows[nm]['s_per_point']:.3f} s/point - {rows[nm]['message']}")
        for d in ("up", "down") if args.part != "folds" else ():
            nm = f"V16_{d}"
            _, rows[nm] = run_one(tmp, nm, "aluminium",
                                  CURVE.format(active="Vavg", value=1.6, label="V16", direction=d,
                                               start=files["T_F2"], max_steps=args.vavg_steps))
            log(f"{nm}: {rows[nm]['points']} points, {rows[nm]['s_per_point']:.3f} s/point - {rows[nm]['message']}")

    def per_point(names):
        n = sum(rows[k]["points"] for k in names if k in rows)
        return (sum(rows[k]["wall_s"] for k in names if k in rows) / n if n else float("nan")), n

    one_T, n1 = per_point(["T_F1", "T_F2"])
    folds, n2 = per_point(["F1_up", "F1_down", "F2_up", "F2_down"])
    vconst, n3 = per_point(["V16_up", "V16_down"])
    # the same orbit family: F1 curves (few-segment orbits near the non-impacting branch) against
    # the F1 run, F2 and Vavg curves (front-and-back impacting orbits, 12-13 segments) against the F2 run
    f1_one, _ = per_point(["T_F1"])
    f2_one, _ = per_point(["T_F2"])
    f1_curve, _ = per_point(["F1_up", "F1_down"])
    f2_curve, _ = per_point(["F2_up", "F2_down"])
    summary = {
        "runs": rows,
        "F1_ratio": f1_curve / f1_one, "F2_ratio": f2_curve / f2_one, "vavg_ratio_F2_family": vconst / f2_one,
        "one_parameter_s_per_point": one_T, "one_parameter_points": n1,
        "fold_curves_s_per_point": folds, "fold_curves_points": n2, "fold_ratio": folds / one_T,
        "vavg_curve_s_per_point": vconst, "vavg_curve_points": n3, "vavg_ratio": vconst / one_T,
        "total_s": time.perf_counter() - t_start,
    }
    if args.json:
        print(json.dumps(summary, indent=2))
        return
    print(f"one-parameter runs in T:          {one_T:.3f} s/point over {n1} points")
    print(f"fold curves F1, F2 in (D, T):     {folds:.3f} s/point over {n2} points: ratio {folds / one_T:.2f}")
    print(f"Vavg = 1.6 mm/s curve in (D, T):  {vconst:.3f} s/point over {n3} points: ratio {vconst / one_T:.2f}")
    print(f"same orbit family: F1 curves / F1 run {summary['F1_ratio']:.2f}, F2 curves / F2 run "
          f"{summary['F2_ratio']:.2f}, Vavg curve / F2 run {summary['vavg_ratio_F2_family']:.2f}")
    print(f"total {summary['total_s']:.0f} s")

if __name__ == "__main__":
    main()
