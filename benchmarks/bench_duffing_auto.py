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

Each program runs the whole job in its own fresh Python process, timed from the top of the
script: its imports (numpy included; bifpy for AUTO), hybridcont's setup (problem, BVP), the
three runs.  hybridcont runs twice: *cold*, with an empty cache of compiled (numba) kernels
(``HYBRIDCONT_CACHE_DIR`` pointed at a new folder: a machine that never ran this version), and
*warm*, with the cache that run left (every later run, also of a fresh install of the same
version: see hybridcont/jit.py); each is paired with an AUTO process (``--pairs N`` warm pairs).
The Duffing runs need no compiled kernel (their systems are below ``linalg.CONDENSE_MIN``), so
cold and warm differ only by noise; the script checks both give the same values and points.

Prints both sets of values, their differences (they must agree to 1e-6), the wall times per
part and the ratios AUTO / hybridcont per run and for the whole job, cold and warm.  AUTO's
time is also given as AUTO's own "Total Time" (without bifpy's tracing of the model with
sympy, its gfortran compile and link of the model in every run, and the parsing of AUTO's
output; AUTO's own library was compiled when bifpy was installed).  Without bifpy (CI does not
install it) the AUTO part is skipped and hybridcont's values are compared with AUTO-07p's
published ones.

    .venv/bin/python benchmarks/bench_duffing_auto.py [--ntst 30] [--ncol 4] [--pairs 1] [--no-auto] [--json]

Exit status 1 if a comparison fails.
"""
from __future__ import annotations

import time

_T0 = time.perf_counter()  # a child process's imports are timed from here (numpy included)

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import os  # noqa: E402
import re  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
from pathlib import Path  # noqa: E402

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
def import_hybridcont():
    """hybridcont's modules for the three runs (numpy, scipy, CasADi with them)."""
    import hybridcont  # noqa: F401  (sets single-threaded BLAS before numpy work)
    from hybridcont.orbits import driver  # noqa: F401


def run_hybridcont(ntst, ncol):
    import numpy as np

    from hybridcont import load_problem
    from hybridcont.core.continuation import ContinuationSettings
    from hybridcont.orbits.bvp import HybridOrbitBVP, SegmentSpec, Signature
    from hybridcont.orbits.driver import OrbitSettings, continue_orbits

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
def _child(tool, ntst, ncol):
    """One program's whole job in this fresh process (imports, then the three runs): one JSON line."""
    if tool == "hybridcont":
        import_hybridcont()
        t_import = time.perf_counter() - _T0
        out = run_hybridcont(ntst, ncol)
    else:
        import numpy  # noqa: F401
        import bifpy.auto  # noqa: F401
        t_import = time.perf_counter() - _T0
        out = run_auto(ntst, ncol)
    out["import"] = t_import
    out["total"] = time.perf_counter() - _T0  # imports, setup and runs
    print(json.dumps(out, default=float))


def _spawn(tool, ntst, ncol, cache=None):
    """Run one program in a fresh Python process (hybridcont's compiled kernels cached in ``cache``)."""
    env = dict(os.environ)
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    if cache is not None:
        env["HYBRIDCONT_CACHE_DIR"] = str(cache)
    t = time.perf_counter()
    r = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--child", tool, "--ntst", str(ntst),
                        "--ncol", str(ncol)], capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t
    lines = r.stdout.strip().splitlines()
    if r.returncode != 0 or not lines:
        tail = (r.stderr.strip().splitlines() or ["no output"])[-1]
        raise SystemExit(f"bench_duffing_auto: the {tool} process failed ({tail})")
    out = json.loads(lines[-1])
    out["process_wall"] = wall  # with the interpreter's own start
    if cache is not None:
        out["kernels_cached"] = sum(1 for _ in Path(cache).rglob("*.nbi"))
    return out


def _ratios(au, hc):
    r = {k: au["times"][k] / hc["times"][k] for k in hc["times"]}
    r["total"] = au["total"] / hc["total"]
    return r


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ntst", type=int, default=30, help="mesh intervals (both programs; 30: every value within 3e-8 of the mesh limit)")
    ap.add_argument("--ncol", type=int, default=4, help="collocation points per interval (both programs)")
    ap.add_argument("--no-auto", action="store_true", help="skip AUTO-07p even if bifpy is installed")
    ap.add_argument("--pairs", type=int, default=1, help="warm (hybridcont, AUTO) pairs after the cold one (default 1)")
    ap.add_argument("--json", action="store_true", help="print a JSON summary instead of the table")
    ap.add_argument("--child", choices=["hybridcont", "auto"], help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        _child(args.child, args.ntst, args.ncol)
        return 0

    skipped = None
    if args.no_auto:
        skipped = "AUTO-07p: skipped (--no-auto)"
    elif not have_bifpy():
        skipped = "AUTO-07p (bifpy) not installed: skipped"
    with_auto = skipped is None
    # cold: hybridcont's kernel cache empty (as on a machine that never ran this version); warm: the
    # same cache after that run (what every later run, also of a fresh install of this version, finds)
    cache = Path(tempfile.mkdtemp(prefix="bench-duffing-cache-"))
    try:
        hc_cold = _spawn("hybridcont", args.ntst, args.ncol, cache)
        au_cold = _spawn("auto", args.ntst, args.ncol) if with_auto else None
        pairs = []
        for _ in range(max(1, args.pairs)):
            hc = _spawn("hybridcont", args.ntst, args.ncol, cache)
            pairs.append((hc, _spawn("auto", args.ntst, args.ncol) if with_auto else None))
    finally:
        shutil.rmtree(cache, ignore_errors=True)
    hc, au = pairs[-1]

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
    same = all(p[0]["values"] == hc_cold["values"] and p[0]["points"] == hc_cold["points"] for p in pairs)
    ok &= same
    ratio_cold = _ratios(au_cold, hc_cold) if with_auto else None
    ratio_warm = [_ratios(a, h) for h, a in pairs] if with_auto else None
    summary = {
        "ntst": args.ntst, "ncol": args.ncol,
        "hybridcont_cold": hc_cold, "hybridcont_warm": [p[0] for p in pairs],
        "auto": [au_cold] + [p[1] for p in pairs] if with_auto else None,
        "auto_skipped": skipped, "reference": ref_name,
        "comparison": [{"value": k, "hybridcont": a, "reference": b, "difference": d, "tolerance": tol.get(k),
                        "ok": g} for k, a, b, d, g in rows],
        "fold_curve_ends_on_other_fold": bool(end_ok),
        "cold_and_warm_identical": bool(same),
        "ratio_auto_over_hybridcont_cold": ratio_cold,
        "ratio_auto_over_hybridcont_warm": ratio_warm,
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
    print(f"cold and warm runs give the same values and points: {'yes' if same else 'NO'}")
    print("wall times in s, each program in its own fresh process; cold = hybridcont's kernel cache empty "
          f"({hc_cold['kernels_cached']} kernels compiled), warm = that cache; AUTO: bifpy compiles the model "
          "with gfortran in every run (its AUTO library was built at install)")
    runs = list(hc["times"])
    lines = [("import", "import", None), ("setup", "setup", None)] + [(k, None, k) for k in runs] + \
            [("total", "total", "total")]

    def val(d, key, run):
        if d is None:
            return None
        if key is not None:
            return d.get(key, 0.0)
        return d["times"][run]

    head = f"{'':12s} {'hc cold':>8s}" + (f" {'AUTO':>7s} {'ratio':>6s}" if with_auto else "") + f" {'hc warm':>8s}" + \
        (f" {'AUTO':>7s} {'ratio':>6s} {'AUTO own':>8s}" if with_auto else "")
    print(head)
    for name, key, run in lines:
        c, w = val(hc_cold, key, run), val(hc, key, run)
        row = f"{name:12s} {c:8.3f}"
        if with_auto:
            a1 = val(au_cold, key, run) if name != "setup" else None
            rc = ratio_cold.get(run) if run else None
            row += f" {a1:7.3f}" if a1 is not None else f" {'-':>7s}"
            row += f" {rc:6.2f}" if rc is not None else f" {'':6s}"
        row += f" {w:8.3f}"
        if with_auto:
            a2 = val(au, key, run) if name != "setup" else None
            rw = ratio_warm[-1].get(run) if run else None
            own = au["own_times"].get(run) if run in au["own_times"] else (sum(au["own_times"].values())
                                                                         if name == "total" else None)
            row += f" {a2:7.3f}" if a2 is not None else f" {'-':>7s}"
            row += f" {rw:6.2f}" if rw is not None else f" {'':6s}"
            row += f" {own:8.3f}" if own is not None else ""
        print(row)
    if with_auto:
        print(f"points       hybridcont {hc['points']}, AUTO {au['points']}")
        if len(pairs) > 1:
            tot = sorted(r["total"] for r in ratio_warm)
            print(f"warm total ratios of the {len(pairs)} pairs: " + " ".join(f"{r:.2f}" for r in tot))
        print(f"time ratio AUTO / hybridcont, whole job (imports, setup, runs): cold {ratio_cold['total']:.2f}, "
              f"warm {ratio_warm[-1]['total']:.2f}; per run (warm): " +
              ", ".join(f"{k} {ratio_warm[-1][k]:.2f}" for k in runs))
    print("all values agree" if ok else "COMPARISON FAILED")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
