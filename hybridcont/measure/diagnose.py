"""Which physical effect is missing?  (``hybridcont diagnose`` and ``compare``'s effect scan.)

``diagnose``:

1. splits the runs into training runs and held-out runs (every third run);
2. fits the base model on the training runs (:func:`hybridcont.measure.fitting.fit_base`);
3. fits base + each candidate effect of the problem's library on the training runs
   (:func:`fit_effect`, within a :class:`~hybridcont.measure.fitting.Budget` per candidate:
   a candidate that spends it is reported as cut short);
4. evaluates each on the held-out runs (validated error) and the BIC on the training runs,
   ranks by validated error and groups candidates that give the same model on the data;
5. states a verdict: the best candidate if the fitted base model's error is above 1.5 x the
   noise floor, the candidate reduces it by at least 20 %, does not increase the held-out
   error (5 % tolerance), and improves the BIC by more than 10; otherwise ``None``;
6. refits the winner on all runs and says whether its error is at the noise floor, and if
   not, why (cut short, parameters at the limits of their ranges, runs whose attractor the
   model does not have).

An effect whose fitted parameters end at the end of their physical range where the effect
vanishes (``Effect.null_end``) is reported as **absent**.
"""
from __future__ import annotations

import math
import time

import numpy as np

from ..errors import HybridContError, InputError
from .compare import limit_blas_threads, run_values
from .fitting import Budget, FitResult, Problems, _E, evaluate_error, fit_base, fit_model, fit_parameters, prepare

__all__ = ["diagnose", "fit_effect", "effect_scan", "scan_hint", "DiagnoseSettings"]

# looser tolerances of the general integrator for fits of non-affine candidates (rtol, atol, steady_tol)
FIT_TOLERANCES_NONAFFINE = (1e-5, 1e-7, 1e-5)
# scan of a one-parameter effect (fractions of its range; both signs for two-sided ranges):
# the fit's basin around the true value is narrow (impacts move with the effect parameter), so
# the scan is dense; each point costs one evaluation of the training runs
EFFECT_SCAN_DENSE = (0.05, 0.15, 0.3, 0.45, 0.6, 0.75, 0.9)
NOISE_FLOOR_E = 1.5  # an error below this many noise floors counts as "at the noise floor"


class DiagnoseSettings:
    """Work per candidate: ``max_nfev`` least-squares evaluations per refinement, ``seconds``
    and ``evaluations`` of its budget."""

    def __init__(self, max_nfev=8, seconds=None, evaluations=None):
        self.max_nfev = max_nfev
        self.seconds = seconds
        self.evaluations = evaluations


def _split(n):
    if n < 3:
        return list(range(n)), list(range(n))
    val = [i for i in range(n) if i % 3 == 2]
    train = [i for i in range(n) if i % 3 != 2]
    return train, val


def _effect_starts(eff, n=3):
    """Start values of an effect's parameters: points spread over their ranges, one of them close
    to the null end (where the effect vanishes: the base fit is there already).
    ``n``: 2 (non-affine candidates), 3, or ``"dense"`` (EFFECT_SCAN_DENSE)."""
    names = eff.parameter_names
    grids = []
    for q in names:
        a, b = eff.range_of(q)
        if a < 0 < b:
            c, h = 0.5 * (a + b), 0.5 * (b - a)
            if n == "dense":
                fr = tuple(-f for f in reversed(EFFECT_SCAN_DENSE)) + EFFECT_SCAN_DENSE
            else:
                fr = (-0.5, -0.1, 0.1, 0.5) if n >= 3 else (-0.2, 0.2)
            g = [c + f * h for f in fr]
        else:
            fr = EFFECT_SCAN_DENSE if n == "dense" else ((0.05, 0.3, 0.7) if n >= 3 else (0.05, 0.35))
            g = [a + f * (b - a) for f in fr]
        grids.append(g)
    if len(names) == 1:
        return [{names[0]: v} for v in grids[0]]
    # several parameters: the diagonal and anti-diagonal of the grid (few evaluations)
    m = min(len(g) for g in grids)
    out = [{q: g[i] for q, g in zip(names, grids)} for i in range(m)]
    out += [{q: (g[i] if k == 0 else g[m - 1 - i]) for k, (q, g) in enumerate(zip(names, grids))} for i in range(m)
            if m - 1 - i != i]
    return out


def _absent(eff, values, sigma=None):
    """True when every parameter of ``eff`` sits at the end of its range where the effect vanishes
    (within 1 % of the range): the fit found no effect."""
    ends = eff.null_ends()
    if not ends:
        return False
    for q in eff.parameter_names:
        a, b = eff.range_of(q)
        end = ends.get(q)
        if end is None or abs(values.get(q, end) - end) > 0.01 * (b - a):
            return False
    return True


def fit_effect(problems, preps, effects, base: FitResult, *, max_nfev=8, progress=None, budget=None,
               starts_of_base=None) -> FitResult:
    """Fit base + ``effects`` (the last one new): the new effect's parameters are scanned over their
    ranges from each base start (``starts_of_base``, default the base fit), the best scan point of
    each start is refined by least squares, the better fit is kept."""
    lib = problems.library()
    nm = effects[-1]
    eff = lib[nm]
    prob = problems.get(tuple(effects))
    if not eff.affine:
        prob._hc_tolerances = FIT_TOLERANCES_NONAFFINE
    starts = _effect_starts(eff, n=("dense" if len(eff.parameter_names) == 1 else 3) if eff.affine else 2)
    sets = starts_of_base or [dict(base.values)]
    bests = []
    for bv in sets:
        best = None
        for st in starts:
            E = evaluate_error(prob, preps, {**bv, **st}, budget=budget)[0]
            if best is None or E < best[0]:
                best = (E, {**bv, **st})
        bests.append(best)
    if not eff.affine:
        bests = [min(bests, key=lambda b: b[0])]
    all_free = fit_parameters(prob)
    free = all_free if eff.affine else all_free[:2]
    nfev = max_nfev if eff.affine else max(2, max_nfev // 3)
    f = None
    for _, st in bests:
        g = fit_model(problems, preps, tuple(effects), start=st, free=free, max_nfev=nfev, budget=budget,
                      fixed={k: v for k, v in st.items() if k not in free and k in base.values}, progress=progress)
        if f is None or g.E < f.E:
            f = g
        if g.cut_short:
            break
    return f


def _fit_candidate(problems, P_tr, P_va, base, nm, *, settings, base_val=None):
    """Screening fit of base + ``nm`` on the training runs from two base starts (the base fit and
    the nominal set: the base fit often drifts to mimic the missing effect), within the
    candidate's budget."""
    lib = problems.library()
    eff = lib[nm]
    prob = problems.get((nm,))
    t0 = time.time()
    budget = Budget(evaluations=settings.evaluations, seconds=settings.seconds)
    nominal = run_values(prob, P_tr[0].run)
    sets = [dict(base.values), {k: nominal[k] for k in base.values}]
    try:
        f = fit_effect(problems, P_tr, (nm,), base, max_nfev=settings.max_nfev, budget=budget, starts_of_base=sets)
    except Exception:  # noqa: BLE001 - a budget exhausted in the scan: nothing better than the base
        f = None
    cut = budget.exhausted
    absent = f is not None and _absent(eff, f.values)
    if f is None or not f.E < base.E or absent:
        # the effect does not improve on the base fit: its defaults give the base model exactly
        vals = {**base.values, **{q: nominal[q] for q in eff.parameter_names}}
        names = list(base.names) + [q for q in eff.parameter_names if q not in base.names]
        f = FitResult((nm,), names, vals, {q: math.nan for q in names}, base.E, base.chi2, base.n,
                      f.nfev if f else 0, time.time() - t0, base.base_values, cut_short=cut)
        v = base_val if base_val is not None else evaluate_error(problems.base, P_va, vals)
    else:
        v = evaluate_error(prob, P_va, f.values)
    return {"name": nm, "fit": f, "E_train": f.E, "E_val": v[0], "r_val": v[3], "absent": bool(absent),
            "chi2_all": f.chi2 + v[1], "n_all": f.n + v[2], "cut_short": bool(cut),
            "E_all": _E(f.chi2 + v[1], f.n + v[2]) if math.isfinite(v[1]) else math.inf,
            "bic": f.bic(), "parameters": {k: f.values[k] for k in eff.parameter_names},
            "sigma": {k: f.sigma.get(k) for k in eff.parameter_names}, "seconds": time.time() - t0,
            "evaluations": budget.used}


_JOB = {}


def _candidate_job(nm):
    j = _JOB
    try:
        return _fit_candidate(j["problems"], j["P_tr"], j["P_va"], j["base"], nm, settings=j["settings"],
                              base_val=j.get("base_val"))
    except HybridContError as exc:
        return {"name": nm, "fit": None, "E_train": math.inf, "E_val": math.inf, "r_val": None, "E_all": math.inf,
                "bic": math.inf, "parameters": {}, "sigma": {}, "error": str(exc), "seconds": 0.0,
                "cut_short": False, "absent": False, "evaluations": 0}


def _run_candidates(problems, P_tr, P_va, base, names, settings, workers, progress, base_val=None):
    """Fit every candidate, on ``workers`` processes (fork: the prepared runs and the problems are
    inherited); non-affine (slow) candidates first."""
    import os

    lib = problems.library()
    order = sorted(names, key=lambda nm: (lib[nm].affine, names.index(nm)))
    _JOB.update(problems=problems, P_tr=P_tr, P_va=P_va, base=base, settings=settings, base_val=base_val)
    rows = {}
    if workers is None:
        workers = min(len(order), os.cpu_count() or 1, 2)
    ctx = None
    if workers > 1 and len(order) > 1:
        import multiprocessing as mp

        try:
            ctx = mp.get_context("fork")
        except ValueError:
            ctx = None
    if ctx is not None:
        from ..explore.parallel import ProcessExecutor

        # workers end with this process (SIGINT, SIGTERM, SIGKILL), and with an error here
        with ProcessExecutor(workers, start_method="fork") as ex:
            futs = {nm: ex.submit(_candidate_job, nm) for nm in order}
            for nm in order:
                rows[nm] = futs[nm].result()
                if progress:
                    _say(progress, rows[nm])
    else:
        for nm in order:
            rows[nm] = _candidate_job(nm)
            if progress:
                _say(progress, rows[nm])
    _JOB.clear()
    return [rows[nm] for nm in names]


def _say(progress, r):
    tags = [t for t, on in (("cut short", r.get("cut_short")), ("effect absent", r.get("absent"))) if on]
    progress(f"diagnose: {r['name']}: E = {r['E_train']:.3g} (training), {r['E_val']:.3g} (validated), "
             f"{r['seconds']:.1f} s" + (f" [{', '.join(tags)}]" if tags else "")
             + (f" [{r['error']}]" if "error" in r else ""))


def _fallback_to_base(r, eff, base, base_val, nominal):
    vals = {**base.values, **{q: nominal[q] for q in eff.parameter_names}}
    names = list(base.names) + [q for q in eff.parameter_names if q not in base.names]
    r["fit"] = FitResult((r["name"],), names, vals, {q: math.nan for q in names}, base.E, base.chi2, base.n,
                         r["fit"].nfev, r["fit"].seconds, r["fit"].base_values, cut_short=r["fit"].cut_short)
    r.update(E_train=base.E, E_val=base_val[0], r_val=base_val[3], chi2_all=base.chi2 + base_val[1],
             n_all=base.n + base_val[2], E_all=_E(base.chi2 + base_val[1], base.n + base_val[2]),
             bic=base.bic(), parameters={q: nominal[q] for q in eff.parameter_names},
             sigma={q: math.nan for q in eff.parameter_names})


def _better_base(problems, P_tr, P_va, base, base_val, rows, lib, max_nfev, progress, timings):
    """The base fit is the best base model found from any start: a candidate's fit (which also
    starts from the nominal set) may end with base parameters that fit better than the base fit
    even with the effect switched off.  Then the base model is refitted from the best of them, and
    candidates that do not beat the new base fit fall back to it."""
    t0 = time.time()
    starts = []
    for r in rows:
        f = r.get("fit")
        if f is None or not f.E < base.E:
            continue
        bv = {k: f.values[k] for k in base.values if k in f.values}
        E = evaluate_error(problems.base, P_tr, bv)[0]
        if E < base.E:
            starts.append((E, r["name"], bv))
    if not starts:
        return base, base_val
    E, nm, bv = min(starts, key=lambda s: s[0])
    nb = fit_model(problems, P_tr, (), start=bv, max_nfev=max(max_nfev, 10), progress=progress)
    if not nb.E < base.E:
        return base, base_val
    if progress:
        progress(f"diagnose: the base parameters of the {nm} fit give a better base fit: E = {base.E:.3g} -> "
                 f"{nb.E:.3g} (training)")
    base, base_val = nb, evaluate_error(problems.base, P_va, nb.values)
    for r in rows:
        if r.get("fit") is None or r["E_train"] < base.E:
            continue
        eff = lib[r["name"]]
        _fallback_to_base(r, eff, base, base_val, run_values(problems.get((r["name"],)), P_tr[0].run))
    timings["base_refit"] = time.time() - t0
    return base, base_val


def _group(rows, lib):
    order = {nm: i for i, nm in enumerate(lib)}
    rows.sort(key=lambda r: (r["E_val"], order.get(r["name"], 99)))
    groups = []
    for r in rows:
        placed = False
        for g in groups:
            h = g[0]
            if r["r_val"] is None or h["r_val"] is None:
                continue
            close = abs(r["E_val"] - h["E_val"]) <= 0.03 * h["E_val"]
            diff = math.sqrt(float(np.mean((r["r_val"] - h["r_val"]) ** 2)))
            declared = (r["name"] in lib[h["name"]].equivalent or h["name"] in lib[r["name"]].equivalent)
            if (close and diff < 0.5) or (declared and abs(r["E_val"] - h["E_val"]) <= 0.15 * h["E_val"]):
                g.append(r)
                placed = True
                break
        if not placed:
            groups.append([r])
    for g in groups:
        g.sort(key=lambda r: order.get(r["name"], 99))
    return groups


def diagnose(problem_path, runs, *, candidates=None, skip=0.4, max_nfev=8, progress=None, workers=None,
             candidate_seconds=None, candidate_evaluations=None) -> dict:
    """Rank the effects of the problem's library by how well they explain ``runs`` (see module doc).
    ``candidate_seconds`` / ``candidate_evaluations``: the budget of each candidate's fit."""
    limit_blas_threads(1)
    problems = Problems(problem_path)
    lib = problems.library()
    names = list(lib) if candidates is None else list(candidates)
    for nm in names:
        if nm not in lib:
            raise InputError(f"unknown effect '{nm}'; known effects: {', '.join(lib)}")
    settings = DiagnoseSettings(max_nfev, candidate_seconds, candidate_evaluations)
    preps = prepare(runs, problems.base, skip)
    tr, va = _split(len(preps))
    P_tr = [preps[i] for i in tr]
    P_va = [preps[i] for i in va]
    held_out = [runs[i].name for i in va] if va != tr else []
    t0 = time.time()
    E0 = evaluate_error(problems.base, preps, {})[0]
    base = fit_base(problems, P_tr, max_nfev=max(max_nfev, 10), progress=progress)
    base_val = evaluate_error(problems.base, P_va, base.values)
    t_base = time.time() - t0
    if progress:
        progress(f"diagnose: base model E = {E0:.3g} (nominal), {base.E:.3g} fitted (training), "
                 f"{base_val[0]:.3g} validated ({t_base:.1f} s)")
    for nm in names:  # build the candidate problems once, before forking
        problems.get((nm,))
    t1 = time.time()
    rows = _run_candidates(problems, P_tr, P_va, base, names, settings, workers, progress, base_val=base_val)
    timings = {"base": t_base}
    timings.update({r["name"]: r["seconds"] for r in rows})
    timings["candidates_wall"] = time.time() - t1
    base, base_val = _better_base(problems, P_tr, P_va, base, base_val, rows, lib, max_nfev, progress, timings)
    groups = _group(rows, lib)
    ranked = []
    for rank, g in enumerate(groups, 1):
        for r in g:
            ranked.append({"rank": rank, "name": r["name"], "error_after": r["E_train"], "error_validated": r["E_val"],
                           "bic": r["bic"], "delta_bic": r["bic"] - base.bic(), "parameters": r["parameters"],
                           "uncertainty": r["sigma"], "equivalent": [x["name"] for x in g if x is not r],
                           "cut_short": r.get("cut_short", False), "absent": r.get("absent", False),
                           "seconds": r["seconds"], "evaluations": r.get("evaluations", 0),
                           **({"error": r["error"]} if "error" in r else {})})
    first = [r for r in ranked if r["rank"] == 1]
    best = None
    if first:  # lowest validated error; on a tie (1 %) the first in library order
        e_min = min(r["error_validated"] for r in first)
        best = next(r for r in first if r["error_validated"] <= 1.01 * e_min)
    E_all_base = _E(base.chi2 + base_val[1], base.n + base_val[2])
    best_row = next((r for r in rows if best and r["name"] == best["name"]), None)
    significant = bool(best and math.isfinite(best["error_validated"]) and E_all_base > NOISE_FLOOR_E
                       and best_row["E_all"] < E_all_base / 1.2 and not best_row.get("absent")
                       and best["error_validated"] <= 1.05 * base_val[0] and best["delta_bic"] < -10)
    verdict = best["name"] if significant else None
    out = {
        "baseline_error": E0,
        "baseline_error_fitted": base.E,
        "baseline_error_validated": base_val[0],
        "baseline_error_all": E_all_base,
        "noise_floor": {"E": 1.0, "sigma": {c: float(np.median([p.sigma[c] for p in preps]))
                                            for c in preps[0].channels}},
        "held_out_runs": held_out,
        "base_fit": {"parameters": base.values, "uncertainty": base.sigma},
        "ranked": ranked,
        "verdict": verdict,
        "equivalent": [x for x in best["equivalent"]] if significant else [],
        "cut_short": [r["name"] for r in ranked if r["cut_short"]],
        "absent": [r["name"] for r in ranked if r["absent"]],
        "timings_s": timings,
    }
    if significant:
        t2 = time.time()
        eff = lib[verdict]
        prob = problems.get((verdict,))
        if not eff.affine:
            prob._hc_tolerances = None
        f = fit_model(problems, preps, (verdict,), start={**base.values, **best_row["fit"].values},
                      max_nfev=max_nfev if eff.affine else max(2, max_nfev // 3), progress=progress)
        timings["final_fit"] = time.time() - t2
        out["final_fit"] = {"effect": verdict, "error_after": f.E, "parameters": f.values, "uncertainty": f.sigma,
                            "cut_short": f.cut_short, "at_bounds": f.at_bounds}
        out["error_after"] = f.E
        out["residual_remains"] = bool(f.E > NOISE_FLOOR_E)
        out["why_not_noise_floor"] = _why(f, preps, problems, verdict) if f.E > NOISE_FLOOR_E else None
    else:
        out["residual_remains"] = bool(E_all_base > NOISE_FLOOR_E)
        out["error_after"] = E_all_base
        out["why_not_noise_floor"] = None
    out["message"] = _message(out)
    return out


def _why(fit, preps, problems, effect):
    """Why a fit is not at the noise floor: cut short, parameters at their range limits, runs on an
    attractor the model does not have."""
    reasons = []
    if fit.cut_short:
        reasons.append("the fit was cut short by its budget")
    if fit.at_bounds:
        reasons.append("parameters at the limits of their ranges: " + ", ".join(fit.at_bounds))
    return "; ".join(reasons) or "no candidate effect explains the rest (another effect, or several, missing)"


def _message(d):
    if d["verdict"] is None:
        if d["baseline_error_fitted"] <= NOISE_FLOOR_E and d["baseline_error_validated"] <= NOISE_FLOOR_E:
            return "no effect needed: the base model explains the data to the noise floor"
        return ("no candidate effect explains the discrepancy significantly; a residual of "
                f"{d['error_after']:.3g} x the noise floor remains")
    eq = f" (equivalent on these data: {', '.join(d['equivalent'])})" if d["equivalent"] else ""
    tail = (f"; the error is not at the noise floor: {d['why_not_noise_floor']}" if d["residual_remains"] else
            "; the remaining error is at the noise floor")
    return (f"{d['verdict']} explains the discrepancy{eq}: error {d['baseline_error_fitted']:.3g} -> "
            f"{d['error_after']:.3g} x noise floor{tail}")


# --------------------------------------------------------------------------
# compare's hint: which part of the model would reduce the residual (effect scan)
# --------------------------------------------------------------------------
HINT_SCAN_FRACTIONS = (0.1, 0.3, 0.6)  # effect parameter values scanned, as fractions of the range's end
HINT_MIN_GAIN = 0.2  # share of the residual (beyond the base parameters) the best family must remove
HINT_MARGIN = 1.3  # ... and this many times the next family's share


def effect_scan(problem_path, problem, preps, extra=None, *, free=None) -> dict:
    """Which family of the problem's effects library (``Effect.family``) reduces the residual of
    ``problem`` at ``extra`` on prepared runs?

    The base parameters ``free`` (default: the measurement's fit parameters) enter linearised
    (one 1 % finite-difference column each; the residual and every scanned residual are
    projected on the complement of their span, i.e. the base parameters are refitted to first
    order).  Each affine effect with a family is evaluated at ``HINT_SCAN_FRACTIONS`` of its
    range (both signs for two-sided ranges): its gain is the largest share of the projected
    residual it removes (negative: it only makes things worse).  Non-affine effects are skipped
    when the base model is affine (they would cost far more than the base); a base model
    that is not affine scans them all.  Cost: one evaluation of the runs per base parameter
    and per scanned value."""
    extra = dict(extra or {})
    problems = Problems(problem_path)
    lib = problem.measurement.effects or {}
    free = fit_parameters(problem) if free is None else free
    current = list(problem.options.get("effects", []))
    from .fitting import residuals

    r0 = residuals(problem, preps, extra, rematch=True)
    vals0 = run_values(problem, preps[0].run, extra)
    cols = []
    for k in free:
        v = {**extra, k: vals0[k] * 1.01}
        try:
            cols.append(residuals(problem, preps, v) - r0)
        except HybridContError:
            continue
    Q = np.linalg.qr(np.array(cols).T)[0] if cols else np.zeros((len(r0), 0))

    def proj(r):
        return r - Q @ (Q.T @ r)

    rp = proj(r0)
    chi = float(rp @ rp) or 1e-300
    base_affine = all(problem.system.is_affine(md) for md in problem.system.mode_names)
    effects = {}
    for nm, eff in lib.items():
        if nm in current or (base_affine and not eff.affine) or not eff.family:
            continue
        prob = problems.get(tuple(current + [nm]))
        best = None
        for f in HINT_SCAN_FRACTIONS:
            for sign in ((1, -1) if any(eff.range_of(q)[0] < 0 < eff.range_of(q)[1] for q in eff.parameter_names)
                         else (1,)):
                v = dict(extra)
                for q in eff.parameter_names:
                    a, b = eff.range_of(q)
                    v[q] = sign * f * max(abs(a), abs(b)) if a < 0 < b else a + f * (b - a)
                try:
                    r = proj(residuals(prob, preps, v, rematch=True))
                except HybridContError:
                    continue
                g = 1.0 - float(r @ r) / chi
                if best is None or g > best[0]:
                    best = (g, {q: v[q] for q in eff.parameter_names})
        if best is not None:
            effects[nm] = {"family": eff.family, "gain": best[0], "at": best[1]}
    fam = {}
    for nm, e in effects.items():
        if e["family"] not in fam or e["gain"] > fam[e["family"]]["gain"]:
            fam[e["family"]] = {"gain": e["gain"], "effect": nm}
    return {"effects": effects, "families": fam, "residual_after_base": chi / max(float(r0 @ r0), 1e-300)}


def scan_hint(scan, measurement) -> str | None:
    """The hint from :func:`effect_scan`: the family whose best effect removes the largest share
    of the residual, when it removes at least HINT_MIN_GAIN and HINT_MARGIN times the next
    family's share; None when no family stands out."""
    fam = sorted(scan["families"].items(), key=lambda kv: -kv[1]["gain"])
    if not fam or fam[0][1]["gain"] < HINT_MIN_GAIN:
        return None
    top, info = fam[0]
    second = fam[1][1]["gain"] if len(fam) > 1 else 0.0
    if second > 0 and info["gain"] < HINT_MARGIN * second:
        return None
    others = ", ".join(f"{f} {max(v['gain'], 0.0) * 100:.0f} %" for f, v in fam[1:])
    return (f"look at {measurement.families.get(top, 'the ' + top)}: {info['effect']} removes "
            f"{info['gain'] * 100:.0f} % of the residual left by the base parameters"
            + (f" (best of the other families: {others})" if others else ""))
