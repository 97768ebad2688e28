"""The forced Duffing oscillator side by side with AUTO-07p, in one script.

    x'' + 0.2 x' + x + x^3 = F cos(w t)        (problems/duffing)

Both programs do the same three runs from the same start, the trivial orbit x = 0 at
F = 0, w = 0.5 (so neither needs a simulation):

1. the orbit continued in F from 0 to 2.5 at w = 0.5;
2. continued in w from 0.5 to 4: four folds (two small ones of the 3:1 superharmonic
   resonance near w = 0.59, and the two of the primary resonance, w = 3.3787 and 2.0333);
3. the fold near w = 2.0333 continued in (w, F) down in F to the cusp where it meets the
   fold curve of w = 3.3787 (hybridcont: the located CP; AUTO-07p labels the same point as
   a fold LP of the locus in F), and on to F = 2.5.

hybridcont: one segment (mode ``free``, exit ``phase``), the forcing phase x3 reset at the
Poincare section.  AUTO-07p (through the ``bifpy`` package, which compiles AUTO's Fortran
and the model with gfortran): the autonomous system with the forcing written as an
appended oscillator,

    x3' = x3 + w x4 - x3 (x3^2 + x4^2),   x4' = -w x3 + x4 - x4 (x3^2 + x4^2),

whose stable orbit is x3 = sin(w t), x4 = cos(w t), and the forcing F x4.  The same mesh
(``--ntst``, ``--ncol``) for both; AUTO with exact Jacobians (``AUTO_JACOBIAN``).

Prints both sets of values, their differences (they must agree to 1e-6) and the ratio of
wall times.  AUTO's time is given twice: the wall time of the bifpy calls (tracing the
model with sympy, gfortran compile and link, AUTO's run, parsing the output) and AUTO's
own "Total Time".  Without bifpy (CI does not install it) the AUTO part is skipped and
hybridcont's values are compared with AUTO-07p's published ones.

    .venv/bin/python benchmarks/bench_duffing_auto.py [--ntst 30] [--ncol 4] [--no-auto] [--json]

Exit status 1 if a comparison fails.
"""
from __future__ import annotations

import argparse
import json
import math
import re
import shutil
import time
from pathlib import Path

import numpy as np

import hybridcont  # noqa: F401  (sets single-threaded BLAS before numpy work)
from hybridcont import load_problem
from hybridcont.core.condensed import warm_up
from hybridcont.core.continuation import ContinuationSettings
from hybridcont.orbits.driver import OrbitSettings, continue_orbits
from hybridcont.orbits.bvp import HybridOrbitBVP, SegmentSpec, Signature

ROOT = Path(__file__).resolve().parents[1]
C, K, B = 0.2, 1.0, 1.0
W0, F1, W_END = 0.5, 2.5, 4.0
# AUTO-07p's published values (the issue): the two folds of the primary resonance and the cusp
AUTO_PUBLISHED = {"fold_hi": 3.3787224302, "fold_lo": 2.0332952689, "cusp_w": 1.1873, "cusp_F": 0.1647}
PUBLISHED_TOL = {"fold_hi": 1e-6, "fold_lo": 1e-6, "cusp_w": 1e-4, "cusp_F": 1e-4}
TOL = 1e-6


def _folds(ws):
    """Name the four folds of the w run (in the order met: 0.596, 0.593, 3.379, 2.033)."""
    out = {}
    for w in ws:
        if w > 3.0:
            out["fold_hi"] = w
        elif w > 1.5:
            out["fold_lo"] = w
        elif "fold_super1" not in out:
            out["fold_super1"] = w
        else:
            out["fold_super2"] = w
    return out


# --------------------------------------------------------------------------
# hybridcont
# --------------------------------------------------------------------------
def run_hybridcont(ntst, ncol):
    t_start = time.perf_counter()
    times = {}
    P = load_problem(ROOT / "problems" / "duffing")
    pv = P.pvec(P.parameter_values("benchmark", {"w": W0, "F": 0.0}))
    OS = OrbitSettings(ntst=ntst, ncol=ncol, detect_pd=False, detect_ns=False)
    bvp = HybridOrbitBVP(P.system, Signature([SegmentSpec("free", "phase")]), ntst=ntst, ncol=ncol,
                         monitors=P.orbit_monitors)
    tau = bvp.colls[0].basis_times()
    Z = np.zeros((len(tau), 3))
    Z[:, 2] = -math.pi + 2 * math.pi * tau  # x = 0, the phase from -pi to pi
    U0 = bvp.pack([(Z, 2 * math.pi / W0)])
    warm_up()  # numba's one-time load of the condensation kernels (~0.3 s CPU per process), as setup
    times_setup = time.perf_counter() - t_start

    t0 = time.perf_counter()
    st = ContinuationSettings(ds=0.1, ds_min=1e-8, ds_max=0.5, max_steps=100, direction=1)
    b1 = continue_orbits(P, pv, (bvp, U0), parameter="F", settings=st, orbit_settings=OS, bounds=(0.0, F1))
    ep = b1.special[-1]
    assert ep.label == "EP" and abs(ep.param - F1) < 1e-12, b1.message
    times["F 0 -> 2.5"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    st = ContinuationSettings(ds=0.05, ds_min=1e-8, ds_max=0.2, max_steps=300, direction=1)
    b2 = continue_orbits(P, ep.pvec, (b1.bvps[ep.signature_id], ep.U), parameter="w", settings=st,
                         orbit_settings=OS, bounds=(W0, W_END))
    times["w 0.5 -> 4"] = time.perf_counter() - t0
    sns = [s for s in b2.special if s.label == "SN"]
    values = _folds([s.param for s in sns])

    t0 = time.perf_counter()
    sn = [s for s in sns if 1.5 < s.param < 3.0][0]
    st = ContinuationSettings(ds=0.02, ds_min=1e-9, ds_max=0.1, max_steps=300, direction=-1)
    curve = continue_orbits(P, sn.pvec, (b2.bvps[sn.signature_id], sn.U), parameter="F", extra_parameters=["w"],
                            active={"fold": 0.0}, settings=st, orbit_settings=OS, bounds=(0.05, F1))
    times["fold curve"] = time.perf_counter() - t0
    cps = [s for s in curve.special if s.label == "CP"]
    if cps:
        values["cusp_F"] = cps[0].param
        values["cusp_w"] = cps[0].monitors["w"]
    end = curve.special[-1]
    if end.label == "EP":
        values["curve_end_w"] = end.monitors["w"]  # at F = 2.5: the other fold
    wall = time.perf_counter() - t_start
    return {"values": values, "times": times, "wall": wall, "setup": times_setup,
            "points": [len(b1.points), len(b2.points), len(curve.points)],
            "labels": [s.label for s in curve.special]}


# --------------------------------------------------------------------------
# AUTO-07p (bifpy)
# --------------------------------------------------------------------------
def _auto_func(u, par):
    x1, x2, x3, x4 = u
    w, F = par[0], par[1]
    r2 = x3 * x3 + x4 * x4
    return [x2, F * x4 - C * x2 - K * x1 - B * x1 ** 3,
            x3 + w * x4 - x3 * r2, -w * x3 + x4 - x4 * r2]


def _auto_stpnt(u, par, t):
    from bifpy import auto

    par[0] = W0
    par[1] = 0.0
    par[auto.PERIOD_INDEX - 1] = 2 * math.pi / W0
    u[0] = 0.0
    u[1] = 0.0
    u[2] = math.sin(2 * math.pi * t)
    u[3] = math.cos(2 * math.pi * t)


def _auto_total_time(result):
    """AUTO's own "Total Time" from its output (then remove the kept output folder)."""
    d = getattr(result, "output_directory", None)
    if d is None:
        return float("nan")
    total = 0.0
    for f in ("stdout.txt", "fort.7"):
        p = Path(d) / f
        if p.exists():
            m = re.findall(r"Total Time\s+([0-9.Ee+-]+)", p.read_text())
            if m:
                total = float(m[-1])
                break
    shutil.rmtree(d, ignore_errors=True)
    return total


def run_auto(ntst, ncol):
    from bifpy import auto

    kw = dict(transpile=True, jac=auto.AUTO_JACOBIAN, keep_output=True)
    base = dict(ips=auto.IPS_PERIODIC_ORBIT, ndim=4, npar=11, nmx=500, ntst=ntst, ncol=ncol, iad=3, ilp=1, isp=2,
                iads=1, itmx=30, itnw=7, nwtn=3, jac=1, ds=0.05, dsmin=1e-5, dsmax=0.2,
                rl0=0.0, rl1=10.0, a0=-1e300, a1=1e300, epsl=1e-10, epsu=1e-10, epss=1e-7, npr=1000)
    T = auto.PERIOD_INDEX
    times, own = {}, {}
    t_start = time.perf_counter()

    t0 = time.perf_counter()
    r1 = auto.run(_auto_func, _auto_stpnt, dict(base, ilp=0), icu=[2, T], uzstop={2: F1}, **kw)
    times["F 0 -> 2.5"] = time.perf_counter() - t0
    own["F 0 -> 2.5"] = _auto_total_time(r1)
    uz = [q for b in r1.branches for q in b.points if q.point_type == auto.PointType.USER_SPECIFIED_VALUE][-1]

    t0 = time.perf_counter()
    r2 = auto.restart(_auto_func, dict(base, rl0=W0, rl1=W_END), uz, icu=[1, T], isw=1, **kw)
    times["w 0.5 -> 4"] = time.perf_counter() - t0
    own["w 0.5 -> 4"] = _auto_total_time(r2)
    lps = [q for b in r2.branches for q in b.points if q.point_type == auto.PointType.FOLD]
    values = _folds([q.parameters[0] for q in lps])

    t0 = time.perf_counter()
    lp = [q for q in lps if 1.5 < q.parameters[0] < 3.0][0]
    s2 = dict(base, isp=0, rl0=0.05, rl1=1e3, nmx=400, dsmax=0.1)
    icu2 = [2, 1, T]  # F, w, period
    # AUTO's fold-of-periodic-orbits restart first generates the extended system's start data
    gen = auto.restart(_auto_func, s2, lp, icu=icu2, isw=2, **kw)
    own_gen = _auto_total_time(gen)
    start = next(q for q in gen.branches[0].points if q.is_labeled)
    loc = auto.restart(_auto_func, dict(s2, ds=-0.02), start, icu=icu2, isw=2, uzstop={2: F1}, **kw)
    times["fold curve"] = time.perf_counter() - t0
    own["fold curve"] = own_gen + _auto_total_time(loc)
    # the cusp: where the locus turns in F (AUTO labels it LP)
    turns = [q for b in loc.branches for q in b.points if q.point_type == auto.PointType.FOLD]
    if turns:
        values["cusp_F"] = turns[0].parameters[0]
        values["cusp_w"] = turns[0].parameters[1]
    wall = time.perf_counter() - t_start
    return {"values": values, "times": times, "own_times": own, "wall": wall,
            "points": [sum(len(b.points) for b in r.branches) for r in (r1, r2, loc)]}


def have_bifpy():
    try:
        import bifpy.auto  # noqa: F401
    except Exception:
        return False
    return shutil.which("gfortran") is not None


# --------------------------------------------------------------------------
def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ntst", type=int, default=30, help="mesh intervals (both programs; 30: every value within 3e-8 of the mesh limit)")
    ap.add_argument("--ncol", type=int, default=4, help="collocation points per interval (both programs)")
    ap.add_argument("--no-auto", action="store_true", help="skip AUTO-07p even if bifpy is installed")
    ap.add_argument("--json", action="store_true", help="print a JSON summary instead of the table")
    args = ap.parse_args(argv)

    hc = run_hybridcont(args.ntst, args.ncol)
    au = None
    skipped = None
    if args.no_auto:
        skipped = "AUTO-07p: skipped (--no-auto)"
    elif not have_bifpy():
        skipped = "AUTO-07p (bifpy) not installed: skipped"
    else:
        au = run_auto(args.ntst, args.ncol)

    keys = ["fold_super1", "fold_super2", "fold_hi", "fold_lo", "cusp_w", "cusp_F"]
    rows, ok = [], True
    if au is not None:
        ref, tol = au["values"], {k: TOL for k in keys}
        ref_name = "AUTO-07p"
    else:
        ref, tol = AUTO_PUBLISHED, PUBLISHED_TOL
        ref_name = "AUTO-07p (published)"
    for k in keys:
        a = hc["values"].get(k)
        b = ref.get(k)
        if b is None:
            rows.append((k, a, None, None, None))
            continue
        d = None if a is None else abs(a - b)
        good = d is not None and d <= tol[k]
        ok &= good
        rows.append((k, a, b, d, good))
    end_w = hc["values"].get("curve_end_w")
    end_ok = end_w is not None and abs(end_w - hc["values"].get("fold_hi", math.nan)) < 1e-8
    ok &= end_ok and "CP" in hc["labels"]
    summary = {
        "ntst": args.ntst, "ncol": args.ncol,
        "hybridcont": hc, "auto": au, "auto_skipped": skipped, "reference": ref_name,
        "comparison": [{"value": k, "hybridcont": a, "reference": b, "difference": d, "tolerance": tol.get(k),
                        "ok": g} for k, a, b, d, g in rows],
        "fold_curve_ends_on_other_fold": bool(end_ok),
        "time_ratio_auto_over_hybridcont": (au["wall"] / hc["wall"]) if au else None,
        "ok": bool(ok),
    }
    if args.json:
        print(json.dumps(summary, indent=1, default=float))
        return 0 if ok else 1

    print(f"forced Duffing oscillator, ntst = {args.ntst}, ncol = {args.ncol}")
    if skipped:
        print(skipped)
    print(f"{'value':12s} {'hybridcont':>16s} {ref_name:>22s} {'difference':>11s}")
    for k, a, b, d, g in rows:
        fa = f"{a:16.10f}" if a is not None else f"{'-':>16s}"
        fb = f"{b:22.10f}" if b is not None else f"{'-':>22s}"
        fd = f"{d:11.2e}" if d is not None else f"{'-':>11s}"
        print(f"{k:12s} {fa} {fb} {fd}  {'' if g is None else ('ok' if g else 'FAIL')}")
    print(f"fold curve: labels {' '.join(hc['labels'])}; at F = 2.5 it ends at w = {end_w:.10f} "
          f"(the other fold: {'ok' if end_ok else 'FAIL'})")
    print(f"{'run':12s} {'hybridcont s':>13s}" + (f" {'AUTO wall s':>12s} {'AUTO own s':>11s}" if au else ""))
    for k, t in hc["times"].items():
        extra = f" {au['times'][k]:12.3f} {au['own_times'][k]:11.3f}" if au else ""
        print(f"{k:12s} {t:13.3f}{extra}")
    print(f"{'(setup)':12s} {hc['setup']:13.3f}" + ("   (problem, BVP, kernels; AUTO's model compile is cached)" if au else ""))
    print(f"{'total':12s} {hc['wall']:13.3f}" + (f" {au['wall']:12.3f} {sum(au['own_times'].values()):11.3f}" if au
                                                  else "") + "   (hybridcont total includes setup)")
    if au:
        print(f"points       hybridcont {hc['points']}, AUTO {au['points']}")
        print(f"time ratio AUTO / hybridcont: {au['wall'] / hc['wall']:.2f} (wall), "
              f"{sum(au['own_times'].values()) / hc['wall']:.2f} (AUTO's own time)")
    print("all values agree" if ok else "COMPARISON FAILED")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
