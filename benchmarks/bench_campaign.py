"""Campaign benchmark (issue #10): the paper's fig5 and fig9 runs at many drive amplitudes, each
result checked against simulation independently of the continuation.

    nice -n 10 .venv/bin/python benchmarks/bench_campaign.py                # 8 + 5 amplitudes
    .venv/bin/python benchmarks/bench_campaign.py --fig5 3 --fig9 0         # a quick look
    .venv/bin/python benchmarks/bench_campaign.py --reuse                   # check stored campaigns again

The runs are ``hybridcont campaign`` runs (:func:`hybridcont.runs.campaign.run_campaign` on a
local process pool): ``problems/capsule/runs/fig5.toml`` at ``--fig5`` amplitudes evenly spaced in
150-320 mN and ``fig9.toml`` at ``--fig9`` amplitudes in 240-320 mN, with nothing changed but
``--set Pd=...``.  Each run's branches are then checked by direct simulation only (the
continuation's own numbers are what is checked, never what checks):

* **stable pieces**: in every stretch of stable points, the stored orbit nearest the stretch's
  middle is perturbed (1e-9 relative at the Poincare section) and simulated; the attractor it
  reaches must have the period of the orbit and its Vavg to 1e-6 mm/s;
* **folds**: from a stored stable orbit next to each fold, a simulated sweep in the parameter
  (each simulation starting where the one before ended) walks up to the fold and a little past it:
  inside, the attractor follows the branch to the fold's orbit; past it, it jumps (its Vavg is
  more than 3 times farther from the fold's than just inside).  Folds without a stable side show
  no jump and are not counted;
* **period doublings**: the same kind of sweep from the stable side across each PD: period k
  inside, not period k past it (period 2k for a supercritical PD);
* **no re-tracing**: no branch runs along a stretch it computed before (two consecutive points,
  apart, both on earlier stretches of the branch, to 1e-7 of the ranges of the parameter and the
  monitors; the two ends of a closed branch may meet);
* **no repeats**: no special point listed twice (same label, event and segment at the same
  parameter value, to 1e-7 of the branch's range).

Prints a table (amplitude, special points, coverage, checks passed) and the fraction of runs that
pass (all branches reach an end and every check passes).  ``--json`` writes the table as JSON.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hybridcont import simulate  # noqa: E402
from hybridcont.io.hdf5 import list_branches, read_branch, read_profile  # noqa: E402
from hybridcont.model.problem import load_problem  # noqa: E402
from hybridcont.simulation.simulator import SimulationOptions  # noqa: E402

RUNS = ROOT / "problems" / "capsule" / "runs"
VTOL = 1e-6  # mm/s


# --------------------------------------------------------------------------
# simulation helpers (independent of the continuation)
# --------------------------------------------------------------------------
def _k_of(problem, prof):
    """Forcing periods of a stored orbit: passes of its transitions through the Poincare section."""
    sec = problem.system.poincare
    n = 0
    for e, via in zip(prof["exits"], prof["vias"]):
        n += (e == sec) + sum(1 for _, ev in via if ev == sec)
    return max(n, 1)


def _attractor(problem, pvec, z0, mode0, periods, kmax):
    """Period and Vavg of the attractor a simulation from z0 reaches.  A period-k steady state
    whose samples also nearly repeat after a divisor d of k (an orbit of period d approached with
    alternating deviations, a multiplier near -1) is simulated further until the period settles."""
    opts = SimulationOptions(max_period=kmax, steady_tol=1e-9, stop_at_steady=True, min_periods=min(periods, 40))
    res = simulate(problem.system, pvec, z0, periods=periods, mode0=mode0, options=opts)
    per = problem.system.periodic_mask
    for _ in range(4):
        if res.steady is None:
            return None, None, res
        k = res.steady.k
        P = np.asarray(res.poincare_z)[:, per]
        scale = 1.0 + float(np.max(np.abs(P[-1])))
        near = [d for d in range(1, k) if k % d == 0 and len(P) > d and
                float(np.max(np.abs(P[-1] - P[-1 - d]))) / scale < 1e-5]
        if not near:
            break
        # no early stop: a steady-state test would fire again on the alternating approach
        res = simulate(problem.system, pvec, res.z_final, periods=min(periods, 5000), mode0=res.mode_final,
                       options=SimulationOptions(max_period=kmax, steady_tol=1e-9))
    if res.steady is None:
        return None, None, res
    return res.steady.k, float(problem.summarize(res.steady, pvec)["Vavg"]), res


def _with_param(problem, pvec, parameter, q):
    from hybridcont.model.units import si_factor

    pv = np.array(pvec, float)
    pv[problem.system.parameter_names.index(parameter)] = q * si_factor(problem.system.parameter(parameter).shown_unit)
    return pv


def _stretches(flags):
    """[(i0, i1)] of maximal runs of True in flags (inclusive)."""
    out, start = [], None
    for i, f in enumerate(list(flags) + [False]):
        if f and start is None:
            start = i
        if not f and start is not None:
            out.append((start, i - 1))
            start = None
    return out


# --------------------------------------------------------------------------
# the checks of one branch
# --------------------------------------------------------------------------
class Checker:
    def __init__(self, problem, path, name):
        self.problem = problem
        self.path = path
        self.name = name
        self.br = read_branch(path, name)
        self.pts = self.br["points"]
        self.parameter = self.br["attrs"]["parameter"]
        self.q = np.asarray(self.pts["param"], float)
        self.stable = np.asarray(self.pts["stable"]).astype(bool)
        self.labels = np.asarray(self.pts["label"])
        self.profiles = set(self.br["profiles"])
        self.notes = []

    def profile(self, i):
        prof = read_profile(self.path, self.name, int(i))
        z0 = np.asarray(prof["segments"][0][0], float)
        return prof, z0, prof["modes"][0], np.array(prof["parameters"], float)

    def stable_pieces(self):
        passed = total = 0
        for i0, i1 in _stretches(self.stable):
            cands = [i for i in range(i0, i1 + 1) if i in self.profiles]
            if not cands:
                self.notes.append(f"stable stretch {self.q[i0]:.6g}..{self.q[i1]:.6g}: no stored orbit")
                total += 1
                continue
            mid = 0.5 * (i0 + i1)
            plain = [i for i in cands if not self.labels[i]] or cands
            i = min(plain, key=lambda j: abs(j - mid))
            prof, z0, mode0, pv = self.profile(i)
            k = _k_of(self.problem, prof)
            zp = z0 * (1.0 + 1e-9) + 1e-12
            kk, v, _ = _attractor(self.problem, pv, zp, mode0, 400 * k, max(8, 2 * k))
            v_branch = float(self.pts["Vavg"][i])
            # a merge point (BP of a period-k branch) is the lower-period orbit traversed k/d times
            k_ok = kk == k or (str(self.labels[i]) == "BP" and kk is not None and k % kk == 0)
            ok = k_ok and v is not None and abs(v - v_branch) <= VTOL
            total += 1
            passed += ok
            if not ok:
                self.notes.append(f"stable piece at {self.parameter} = {self.q[i]:.9g}: simulation reaches period {kk}, "
                                  f"Vavg {v} against {v_branch:.9g}")
        return passed, total

    def _stable_side_start(self, j):
        """For special point j: the nearest stored stable orbit on a stable stretch adjacent to
        it, and the sign s (+1/-1) of the parameter side on which that stretch lies."""
        best = None
        for nb in (j - 1, j + 1):
            if not 0 <= nb < len(self.q) or not self.stable[nb]:
                continue
            step = -1 if nb < j else 1
            i = nb
            while 0 <= i < len(self.q) and self.stable[i]:
                if i in self.profiles and not self.labels[i]:
                    if best is None or abs(i - j) < abs(best[0] - j):
                        best = (i, 1 if self.q[i] > self.q[j] else -1)
                    break
                i += step
        return best

    def _sweep(self, j, i, s, delta, k, approach, periods):
        """Simulated sweep from stored stable orbit i to special point j and past it: returns
        [(q, period, Vavg)] for values inside (approaching) and one past the point."""
        prof, z, mode, pv = self.profile(i)
        qj, qi = self.q[j], self.q[i]
        # towards the point in steps (for a fold then ever closer to it: its orbit is approached
        # like the square root of the distance), then one step past it
        inside = list(np.linspace(qi, qj + s * delta, 5)[1:])
        if approach:
            inside += [qj + s * delta / 4 ** m for m in (1, 2, 3)]
        out = []
        for q in inside + [qj - s * delta]:
            pv_q = _with_param(self.problem, pv, self.parameter, q)
            kk, v, res = _attractor(self.problem, pv_q, z, mode, periods, max(8, 4 * k))
            out.append((q, kk, v))
            z = np.asarray(res.z_final, float)
            mode = res.mode_final
            if kk is None:
                break
        return out

    def folds(self):
        return self._crossings("SN")

    def period_doublings(self):
        return self._crossings("PD")

    def _crossings(self, label):
        passed = total = 0
        for sp in self.br["special"]:
            if sp["label"] != label:
                continue
            j = int(sp["index"])
            start = self._stable_side_start(j)
            if start is None:
                continue  # no stable side: nothing to see in a simulation
            i, s = start
            prof, *_ = self.profile(i)
            k = _k_of(self.problem, prof)
            lo, hi = np.min(self.q), np.max(self.q)
            span = abs(self.q[i] - self.q[j])
            if label == "SN":
                delta = min(2e-4 * (hi - lo), 0.25 * span)
            else:
                # a PD: far enough that the multiplier near -1 lets the simulation settle, closer than
                # the next special points on either side
                others = [abs(float(o["param"]) - self.q[j]) for o in self.br["special"]
                          if int(o["index"]) != j and abs(float(o["param"]) - self.q[j]) > 0]
                delta = min([0.02 * (hi - lo), 0.5 * span] + [0.5 * d for d in others])
            delta = max(delta, 1e-7 * (1 + abs(self.q[j])))
            sweep = self._sweep(j, i, s, delta, k, approach=label == "SN", periods=3000 if label == "SN" else 40000)
            total += 1
            ok, why = self._judge(label, sp, sweep, k)
            passed += ok
            if not ok:
                self.notes.append(f"{label} at {self.parameter} = {self.q[j]:.9g}: {why}; sweep "
                                  + ", ".join(f"({q:.9g}: k={kk}, V={v if v is None else round(v, 6)})"
                                              for q, kk, v in sweep))
        return passed, total

    def _judge(self, label, sp, sweep, k):
        if len(sweep) < 3 or any(kk is None for _, kk, _ in sweep[:-1]):
            return False, "no steady state inside"
        (_, k1, v1), (_, k2, v2) = sweep[-3], sweep[-2]
        _, k3, v3 = sweep[-1]
        if label == "SN":
            # inside, the attractor approaches the fold's orbit (like the square root of the distance);
            # past it, it is another attractor: much farther from the fold's orbit than the last one inside
            if k3 is None:
                return True, ""
            if k1 != k or k2 != k:
                return False, f"inside the attractor is not the branch's period-{k} orbit"
            v_f = float(sp["Vavg"])
            near, far = abs(v2 - v_f), (abs(v3 - v_f) if k3 == k else math.inf)
            return (far > 3 * near + 1e-6, f"no jump past the fold (Vavg {far:.3g} from the fold's against {near:.3g} "
                                           f"just inside)")
        # PD
        if k2 != k:
            return False, f"inside the attractor has period {k2}, not {k}"
        if k3 == k:
            return False, f"past the PD the attractor still has period {k}"
        if "supercritical" in sp.get("info", "") and k3 != 2 * k:
            return False, f"supercritical, but past the PD the attractor has period {k3}"
        return True, ""

    def retrace(self):
        """(1, 1) if the branch never runs along a stretch it computed before, else (0, 1): two
        consecutive points both on an earlier stretch (the ends of a closed branch may meet)."""
        keys = ["param"] + [k for k in self.pts if k not in ("index", "param", "stable", "n_unstable", "mu_max",
                                                             "signature", "label", "multipliers", "period")]
        A = np.column_stack([np.asarray(self.pts[k], float) for k in keys])
        rng = np.ptp(A, axis=0)
        A = A / np.where(rng > 0, rng, 1.0)
        n = len(A)

        def on_earlier(j):
            """Index of an earlier stretch (i, i+1), i + 1 < j - 1, that point j lies on (to 1e-7)."""
            P = A[j]
            for i in range(j - 2):
                a, b = A[i], A[i + 1]
                ab = b - a
                L2 = float(ab @ ab)
                t = 0.0 if L2 == 0 else float(np.clip((P - a) @ ab / L2, 0.0, 1.0))
                if np.max(np.abs(P - (a + t * ab))) < 1e-7:
                    return i
            return None

        bad = []
        prev = None
        for j in range(n):
            hit = on_earlier(j)
            step = float(np.max(np.abs(A[j] - A[j - 1]))) if j else 0.0
            if hit is not None and prev is not None and step > 1e-7:  # a stretch, not a single point
                bad.append((hit, j))
            prev = hit
        if bad:
            i, j = bad[0]
            self.notes.append(f"re-traces its points: #{i} and #{j} at {self.parameter} = {self.q[i]:.9g} "
                              f"({len(bad)} such pairs)")
        return (0 if bad else 1), 1

    def repeats(self):
        """(1, 1) if no special point is listed twice: the same label and description (event,
        segment) at the same parameter value (to 1e-7 of the branch's range), else (0, 1)."""
        span = float(np.ptp(self.q)) if len(self.q) > 1 else 1.0
        seen, twice = [], []
        for sp in self.br["special"]:
            key, q = (sp["label"], sp.get("info", "")), float(sp["param"])
            # the same orbit: its monitors agree too (both ends of a branch can meet a range bound
            # at one value on different orbits: two EPs, not a repeat)
            mon = np.array([float(sp[m]) for m in sorted(sp) if m not in ("label", "info", "index", "param")
                            and isinstance(sp[m], (int, float, np.floating, np.integer))])
            if any(k == key and abs(q - q0) <= 1e-7 * max(span, 1e-12) and m0.shape == mon.shape
                   and np.allclose(mon, m0, rtol=1e-6, atol=1e-9) for k, q0, m0 in seen):
                twice.append(f"{key[0]} {key[1]} at {q:.10g}")
            seen.append((key, q, mon))
        if twice:
            self.notes.append("listed twice: " + "; ".join(twice[:3]))
        return (0 if twice else 1), 1


# --------------------------------------------------------------------------
# the benchmark
# --------------------------------------------------------------------------
def run(runfile, values, out, workers, reuse):
    from hybridcont.explore.parallel import make_executor
    from hybridcont.runs.campaign import run_campaign

    if reuse and Path(out).exists():
        return None
    ex = make_executor("process", workers=workers)
    try:
        t0 = time.time()
        runs = run_campaign(runfile, [f"Pd={','.join(values)}"], out=out, executor=ex,
                            log=lambda m: print("  " + m, file=sys.stderr, flush=True), progress=False)
        print(f"  campaign {Path(runfile).name}: {len(runs)} runs in {time.time() - t0:.0f} s", file=sys.stderr)
    finally:
        ex.close()
    return runs


def check_file(problem, out):
    import h5py

    rows = []
    with h5py.File(out, "r") as f:
        recs = {}
        g = f["campaign"]
        for i in range(g["label"].shape[0]):
            lab = g["label"][i].decode() if isinstance(g["label"][i], bytes) else str(g["label"][i])
            err = g["error"][i].decode() if isinstance(g["error"][i], bytes) else str(g["error"][i])
            recs[lab] = {"ok": bool(g["ok"][i]), "error": err}
    names = list_branches(out)
    for lab, rec in recs.items():
        row = {"run": lab, "branches": [], "error": rec["error"], "checks": [0, 0], "notes": [], "complete": rec["ok"]}
        for nm in [n for n in names if n.endswith(f"[{lab}]")]:
            c = Checker(problem, out, nm)
            cov = json.loads(c.br["attrs"].get("coverage", "{}") or "{}")
            row["complete"] &= bool(cov.get("complete"))
            res = [c.stable_pieces(), c.folds(), c.period_doublings(), c.retrace(), c.repeats()]
            p, t = sum(r[0] for r in res), sum(r[1] for r in res)
            row["checks"][0] += p
            row["checks"][1] += t
            sp = {}
            for s in c.br["special"]:
                sp[s["label"]] = sp.get(s["label"], 0) + 1
            row["branches"].append({"name": nm, "special": sp, "coverage": cov,
                                    "checks": {"stable": res[0], "folds": res[1], "pd": res[2], "retrace": res[3],
                                               "repeats": res[4]}})
            row["notes"] += [f"{nm}: {n}" for n in c.notes]
        row["pass"] = bool(row["complete"] and row["branches"] and row["checks"][0] == row["checks"][1])
        rows.append(row)
    return rows


def print_table(title, rows):
    print(f"\n{title}")
    print(f"{'run':14s} {'branch':34s} {'special points':40s} {'coverage':34s} {'checks':>7s}")
    for r in rows:
        if not r["branches"]:
            print(f"{r['run']:14s} FAILED: {r['error']}")
            continue
        for b in r["branches"]:
            cov = b["coverage"]
            frac = cov.get("fraction")
            ends = ",".join(e["reason"] for e in cov.get("ends", []))
            cv = f"{100 * frac:5.1f}% ({ends})" if frac is not None else f"- ({ends})"
            sp = " ".join(f"{k}{v}" for k, v in sorted(b["special"].items()))
            ch = b["checks"]
            n_ok = sum(v[0] for v in ch.values())
            n_all = sum(v[1] for v in ch.values())
            print(f"{r['run']:14s} {b['name'][:34]:34s} {sp[:40]:40s} {cv[:34]:34s} {n_ok:3d}/{n_all:<3d}")
        print(f"{'':14s} -> {'PASS' if r['pass'] else 'FAIL'}" + ("" if r["pass"] else "; " + "; ".join(r["notes"][:4])))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fig5", type=int, default=8, help="fig5 amplitudes in 150-320 mN (default 8)")
    ap.add_argument("--fig9", type=int, default=5, help="fig9 amplitudes in 240-320 mN (default 5)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--dir", default=str(ROOT / "out" / "bench_campaign"), help="where the campaign files go")
    ap.add_argument("--reuse", action="store_true", help="check existing campaign files instead of running")
    ap.add_argument("--json", default=None, help="write the table as JSON to this file")
    args = ap.parse_args(argv)
    Path(args.dir).mkdir(parents=True, exist_ok=True)
    problem = load_problem(ROOT / "problems" / "capsule")
    tables = {}
    for name, n, lo, hi in (("fig5", args.fig5, 150.0, 320.0), ("fig9", args.fig9, 240.0, 320.0)):
        if n <= 0:
            continue
        values = [f"{v:.6g}mN" for v in np.linspace(lo, hi, n)]
        out = Path(args.dir) / f"{name}_campaign.h5"
        run(RUNS / f"{name}.toml", values, out, args.workers, args.reuse)
        t0 = time.time()
        tables[name] = check_file(problem, out)
        print(f"  checks of {name}: {time.time() - t0:.0f} s", file=sys.stderr)
        print_table(f"{name}.toml at Pd = {', '.join(values)}", tables[name])
    rows = [r for t in tables.values() for r in t]
    n_pass = sum(r["pass"] for r in rows)
    print(f"\npass: {n_pass}/{len(rows)} runs ({100.0 * n_pass / max(len(rows), 1):.0f} %)")
    if args.json:
        Path(args.json).write_text(json.dumps(tables, indent=1, default=str))
    return 0 if n_pass == len(rows) else 1


if __name__ == "__main__":
    sys.exit(main())
