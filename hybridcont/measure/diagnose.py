"""Which physical effect is missing?  (``hybridcont diagnose`` and ``compare``'s effect scan.)

``diagnose``:

1. splits the runs into training runs and held-out runs (every third run);
2. fits the base model on the training runs (:func:`hybridcont.measure.fitting.fit_base`);
3. fits base + each candidate effect of the problem's library on the training runs, within a
   :class:`~hybridcont.measure.fitting.Budget` per candidate (a candidate that spends it is
   reported as cut short): every candidate is screened on the most smoothed residuals, those
   that screen better than the base model race through the next smoothing stage, and the best
   of the race are continued to the raw residuals (the others are screened out);
4. evaluates each on the held-out runs (validated error) and the BIC on the training runs,
   ranks by validated error and groups candidates that give the same model on the data;
5. states a verdict: the best candidate if the fitted base model's error is above 1.5 x the
   noise floor, the candidate reduces it by at least 20 %, does not increase the held-out
   error (5 % tolerance), and improves the BIC by more than 10; otherwise ``None``;
6. refits the winner on all runs and says whether its error is at the noise floor, and if
   not, why (cut short, parameters at the limits of their ranges, runs whose attractor the
   model does not have).

An effect whose fitted parameters end at the end of their physical range where the effect
vanishes (``Effect.is_absent``), or a screened-out one whose screening found no value of its
parameters better than the base fit, is reported as **absent**.
"""
from __future__ import annotations

import math
import time

import numpy as np

from ..errors import HybridContError, InputError
from .compare import limit_blas_threads, run_values
from .fitting import (FIT_TOLERANCES_NONAFFINE, NOISE_FLOOR_E, SMOOTHING, STAGE_NFEV, Budget, BudgetExhausted,
                      FitResult, Problems, base_affine, evaluate_error, export_seeds, fit_base, fit_cycles, fit_model,
                      fit_parameters, import_seeds, normalised_error, prepare, scan_starts)

__all__ = ["diagnose", "effect_scan", "scan_hint", "DiagnoseSettings"]

class DiagnoseSettings:
    """Work per candidate: ``max_nfev`` least-squares iterations of the last (raw) stage, and its
    budget: ``screen_evaluations`` for the screening, ``evaluations`` for the continued fit (a
    quarter of each for slow candidates, non-affine ones of an affine base model), ``seconds``
    for each phase."""

    def __init__(self, max_nfev=10, seconds=None, evaluations=None, screen_evaluations=None):
        self.max_nfev = max_nfev
        self.seconds = seconds if seconds is not None else CANDIDATE_SECONDS
        self.evaluations = evaluations if evaluations is not None else CANDIDATE_EVALUATIONS
        self.screen_evaluations = screen_evaluations if screen_evaluations is not None else SCREEN_EVALUATIONS
        self.base_smooth = math.inf  # the base fit's error on the most smoothed residuals


CANDIDATE_EVALUATIONS = 160  # default budget of a candidate's continued fit (evaluations of the training runs)
SCREEN_EVALUATIONS = 100  # ... and of its screening (two-sided scans from two starts and two refinements fit)
CANDIDATE_SECONDS = 600.0  # wall-clock safety of each phase of a candidate


def _split(n):
    if n < 3:
        return list(range(n)), list(range(n))
    val = [i for i in range(n) if i % 3 == 2]
    train = [i for i in range(n) if i % 3 != 2]
    return train, val


def _settings_budget(settings, eff, problems, phase):
    slow = not eff.affine and base_affine(problems)
    n = settings.screen_evaluations if phase == "screen" else settings.evaluations
    if n is not None and slow:
        n = max(4, n // 4)
    return Budget(evaluations=n, seconds=settings.seconds)


def _screen_candidate(problems, P_tr, base, nm, settings):
    """Screening of base + ``nm`` on the training runs, on the most smoothed residuals: the effect's
    scan from two base starts (the base fit and the nominal set: the base fit often drifts to
    mimic the missing effect), then the first stage of the continued fit from the best scan point
    of each.  Returns the screening error (the best of these points) and the points themselves,
    each with the attractors it followed (the race stage starts from the one it finds best)."""
    lib = problems.library()
    eff = lib[nm]
    prob = problems.get((nm,))
    slow = not eff.affine and base_affine(problems)
    if slow:  # the general integrator on an affine base: looser tolerances, steady orbits only
        prob._hc_tolerances = FIT_TOLERANCES_NONAFFINE
        prob._hc_slow = True
    t0, c0 = time.time(), time.process_time()
    budget = _settings_budget(settings, eff, problems, "screen")
    nominal = run_values(prob, P_tr[0].run)
    sets = [dict(base.values), {k: nominal[k] for k in base.values}]
    points, cut = [], False  # (smoothed E, start, seeds)
    try:
        if slow:  # a 2-point scan from the base fit; refined only when it beats the base model
            bests = scan_starts(problems, P_tr, (nm,), sets[:1], budget=budget, dense=False)
            refine = bests[:1] if bests[0][0] < SLOW_PROMISE * settings.base_smooth else []
        else:
            bests = scan_starts(problems, P_tr, (nm,), sets, budget=budget)
            # both base starts are refined on the smoothed residuals (the better scan point need not
            # lead to the better basin: from a base fit that mimics the effect it often does not)
            refine = bests[:2]
        points.append((bests[0][0], bests[0][1], export_seeds(prob, P_tr)))  # the attractors the scan followed
        for E0, st in refine:
            f = fit_model(problems, P_tr, (nm,), start=st, smooth=SMOOTHING[0],
                          max_nfev=max(2, SCREEN_NFEV // 2) if slow else SCREEN_NFEV, budget=budget,
                          free=fit_parameters(prob)[:2] if slow else None,
                          fixed={k: v for k, v in st.items() if k in base.values} if slow else None)
            if math.isfinite(f.E):  # with the attractors this refinement followed (matched at its start)
                points.append((f.E, f.values, export_seeds(prob, P_tr)))
            cut = cut or f.cut_short
            if cut:
                break
    except BudgetExhausted:
        cut = True
    points.sort(key=lambda q: q[0])
    best = points[0] if points else (math.inf, None, None)
    return {"name": nm, "start": best[1], "E_screen": best[0], "cut_short": cut or budget.exhausted,
            "seeds": best[2], "points": points[:RACE_STARTS],
            "seconds": time.time() - t0, "cpu_seconds": time.process_time() - c0, "evaluations": budget.used}


RACE_STARTS = 3  # screening points the race stage compares (at its own smoothing) before it fits


def _race_candidate(problems, P_tr, nm, screen, settings):
    """The next stage of the candidate's continued fit (the residuals low-passed by SMOOTHING[1])
    from the best of its screening points at that smoothing, within its continued fit's budget.

    The most smoothed residuals let a wrong model come close (they blur the impacts' timing, and
    an effect can trade against a base parameter along a valley): on a hidden drive-force effect
    (the README's hidden-effect table) another effect screened at E = 2.2 (7.4 at the next
    smoothing) and the true effect's two screening points at 5.1 and 6.4, of which the first lies
    in another basin (14.7 at the next smoothing: the start from the base fit, which had drifted
    15 % in the stiffness the effect trades against) and the second in the truth's (5.2; the race
    then reached 1.07 and the raw fit 0.99).  So every candidate that screened better than the
    base model runs this stage, from the screening point that is best at this smoothing, and the
    candidates continued to the raw residuals are chosen by its error."""
    eff = problems.library()[nm]
    t0, c0 = time.time(), time.process_time()
    budget = _settings_budget(settings, eff, problems, "full")
    out = {"name": nm, "start": screen.get("start"), "E_race": math.inf, "cut_short": False, "evaluations": 0,
           "seeds": screen.get("seeds")}
    prob = problems.get((nm,))
    try:
        pts = screen.get("points") or []
        if len(pts) > 1:  # each point on the attractors it followed, at this stage's smoothing
            scored = []
            for _, st, sd in pts:
                import_seeds(prob, P_tr, sd)
                E = evaluate_error(prob, P_tr, st, smooth=SMOOTHING[1], rematch=False, budget=budget)[0]
                scored.append((E, st, sd))
            _, st, sd = min(scored, key=lambda q: q[0])
            out.update(start=st, seeds=sd)
        import_seeds(prob, P_tr, out["seeds"])
        if out["start"] is not None:
            f = fit_model(problems, P_tr, (nm,), start=out["start"], smooth=SMOOTHING[1], max_nfev=STAGE_NFEV[1],
                          budget=budget)
            if math.isfinite(f.E):
                out.update(start=f.values, E_race=f.E, stage=(SMOOTHING[1], f.E, f.nfev),
                           seeds=export_seeds(prob, P_tr))
            out["cut_short"] = bool(f.cut_short)
    except BudgetExhausted:
        out["cut_short"] = True
    out.update(seconds=time.time() - t0, cpu_seconds=time.process_time() - c0, evaluations=budget.used)
    return out


def _full_candidate(problems, P_tr, P_va, base, nm, screen, settings, *, base_val=None, full=True, race=None):
    """The candidate's fit continued in smoothing from its screening result (``full``; from its
    race stage's result, ``race``, when it ran one), then its held-out error.  A candidate
    screened out, one that does not beat the base fit, or one whose parameters end where the
    effect vanishes (absent), falls back to the base fit."""
    lib = problems.library()
    eff = lib[nm]
    prob = problems.get((nm,))
    t0, c0 = time.time(), time.process_time()
    budget = _settings_budget(settings, eff, problems, "full")
    race = race or {}
    import_seeds(prob, P_tr, race.get("seeds") or screen.get("seeds"))
    if budget.evaluations is not None:
        budget.evaluations = max(1, budget.evaluations - race.get("evaluations", 0))
    nominal = run_values(prob, P_tr[0].run)
    f = None
    cut = screen.get("cut_short", False) or race.get("cut_short", False)
    if screen.get("start") is not None:
        if full:
            nfev = tuple(max(n, settings.max_nfev) if i == len(STAGE_NFEV) - 1 else n
                         for i, n in enumerate(STAGE_NFEV))
            k = 2 if "stage" in race else 1  # the race ran the first of these stages
            f = fit_cycles(problems, P_tr, (nm,), race.get("start") or screen["start"], smoothing=SMOOTHING[k:],
                           nfev=nfev[k:], budget=budget)
            if "stage" in race:
                f.stages = [race["stage"]] + f.stages
        cut = cut or (f.cut_short if f is not None else False)
    absent = f is not None and eff.is_absent(f.values)
    if f is None and not cut and math.isfinite(screen.get("E_screen", math.inf)):
        # screened out: absent when no scanned value of the effect beat its absence (the base fit)
        absent = screen["E_screen"] >= settings.base_smooth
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
            "chi2_all": f.chi2 + v[1], "n_all": f.n + v[2], "cut_short": bool(cut), "full": bool(full),
            "E_screen": screen.get("E_screen", math.inf),
            "E_all": normalised_error(f.chi2 + v[1], f.n + v[2]) if math.isfinite(v[1]) else math.inf,
            "bic": f.bic(), "parameters": {k: f.values[k] for k in eff.parameter_names},
            "sigma": {k: f.sigma.get(k) for k in eff.parameter_names},
            "E_race": race.get("E_race", math.inf),
            "seconds": screen.get("seconds", 0.0) + race.get("seconds", 0.0) + time.time() - t0,
            "cpu_seconds": screen.get("cpu_seconds", 0.0) + race.get("cpu_seconds", 0.0) + time.process_time() - c0,
            "evaluations": screen.get("evaluations", 0) + race.get("evaluations", 0) + budget.used}


_JOB = {}


def _job(task):
    phase, nm = task
    j = _JOB
    try:
        if phase == "screen":
            return _screen_candidate(j["problems"], j["P_tr"], j["base"], nm, j["settings"])
        if phase == "race":
            return _race_candidate(j["problems"], j["P_tr"], nm, j["screens"][nm], j["settings"])
        return _full_candidate(j["problems"], j["P_tr"], j["P_va"], j["base"], nm, j["screens"][nm], j["settings"],
                               base_val=j.get("base_val"), full=nm in j["full"], race=j["races"].get(nm))
    except HybridContError as exc:
        return {"name": nm, "fit": None, "start": None, "E_screen": math.inf, "E_race": math.inf, "E_train": math.inf,
                "E_val": math.inf, "r_val": None, "E_all": math.inf, "bic": math.inf, "parameters": {},
                "sigma": {}, "error": str(exc), "seconds": 0.0, "cut_short": False, "absent": False,
                "evaluations": 0, "full": False}


def _map(tasks, workers, progress, say):
    """Run ``_job`` on ``tasks`` on ``workers`` processes (fork: the prepared runs and the problems
    are inherited), reporting each result in order."""
    import os

    out = {}
    if workers is None:
        workers = min(len(tasks), os.cpu_count() or 1, 2)
    ctx = None
    if workers > 1 and len(tasks) > 1:
        import multiprocessing as mp

        try:
            ctx = mp.get_context("fork")
        except ValueError:
            ctx = None
    if ctx is not None:
        from ..explore.parallel import ProcessExecutor

        # workers end with this process (SIGINT, SIGTERM, SIGKILL), and with an error here
        with ProcessExecutor(workers, start_method="fork") as ex:
            futs = {t: ex.submit(_job, t) for t in tasks}
            for t in tasks:
                out[t[1]] = futs[t].result()
                if progress:
                    say(progress, out[t[1]])
    else:
        for t in tasks:
            out[t[1]] = _job(t)
            if progress:
                say(progress, out[t[1]])
    return out


SCREEN_NFEV = 4  # least-squares iterations of each screening refinement
SLOW_PROMISE = 0.9  # a slow candidate is refined only when its scan beats the base model's smoothed error this much
FULL_CANDIDATES = 3  # at most this many candidates' fits are continued to the raw residuals: those whose
FULL_MARGIN = 1.3  # race error is within this factor of the best one's (and the library's equivalents)


def _race_entrants(names, screens, slow, base_smooth):
    """The candidates that run the race stage: every one whose screening beat the base model's
    smoothed error (the others are absent or screened out); of the slow ones only those among the
    FULL_CANDIDATES best screenings; always the best screening."""
    ranked = sorted(names, key=lambda nm: screens[nm]["E_screen"])
    top = set(ranked[:FULL_CANDIDATES])
    out = {nm for nm in names if screens[nm].get("start") is not None and screens[nm]["E_screen"] < base_smooth
           and (not slow(nm) or nm in top)}
    return out | {ranked[0]}


def _run_candidates(problems, P_tr, P_va, base, names, settings, workers, progress, base_val=None):
    """Screen every candidate (smoothing SMOOTHING[0]); race those that screened better than the
    base model through the next stage (SMOOTHING[1]); continue the fits of the best
    ``FULL_CANDIDATES`` of the race (and of those the library declares equivalent to them) to the
    raw residuals.  Non-affine (slow) candidates first in each phase."""
    lib = problems.library()
    order = sorted(names, key=lambda nm: (lib[nm].affine, names.index(nm)))
    affine_base = base_affine(problems)
    if affine_base:  # set before forking: both phases' workers inherit it
        for nm in names:
            if not lib[nm].affine:
                prob = problems.get((nm,))
                prob._hc_tolerances = FIT_TOLERANCES_NONAFFINE
                prob._hc_slow = True
    _JOB.update(problems=problems, P_tr=P_tr, P_va=P_va, base=base, settings=settings, base_val=base_val)
    try:
        screens = _map([("screen", nm) for nm in order], workers, progress, _say_screen)
        entrants = _race_entrants(names, screens, lambda nm: affine_base and not lib[nm].affine,
                                  settings.base_smooth)
        _JOB.update(screens=screens)
        races = _map([("race", nm) for nm in order if nm in entrants], workers, progress, _say_race)
        ranked = sorted(races, key=lambda nm: races[nm]["E_race"])
        e_min = races[ranked[0]]["E_race"]
        full = {nm for nm in ranked[:FULL_CANDIDATES] if races[nm]["E_race"] <= FULL_MARGIN * e_min} | {ranked[0]}
        for nm in list(full):
            full |= {e for e in lib[nm].equivalent if e in names}
        _JOB.update(races=races, full=full)
        rows = _map([("full", nm) for nm in order], workers, progress, _say)
    finally:
        _JOB.clear()
    return [rows[nm] for nm in names]


def _say_screen(progress, r):
    progress(f"diagnose: {r['name']}: screening E = {r['E_screen']:.3g} (smoothed, training), {r['seconds']:.1f} s"
             + (" [cut short]" if r.get("cut_short") else "") + (f" [{r['error']}]" if "error" in r else ""))


def _say_race(progress, r):
    progress(f"diagnose: {r['name']}: race stage E = {r['E_race']:.3g} (smoothing {SMOOTHING[1]}, training), "
             f"{r['seconds']:.1f} s" + (" [cut short]" if r.get("cut_short") else "")
             + (f" [{r['error']}]" if "error" in r else ""))


def _say(progress, r):
    tags = [t for t, on in (("cut short", r.get("cut_short")), ("effect absent", r.get("absent")),
                            ("screened out", not r.get("full", True))) if on]
    progress(f"diagnose: {r['name']}: E = {r['E_train']:.3g} (training), {r['E_val']:.3g} (validated), "
             f"{r['seconds']:.1f} s" + (f" [{', '.join(tags)}]" if tags else "")
             + (f" [{r['error']}]" if "error" in r else ""))


def _fallback_to_base(r, eff, base, base_val, nominal):
    vals = {**base.values, **{q: nominal[q] for q in eff.parameter_names}}
    names = list(base.names) + [q for q in eff.parameter_names if q not in base.names]
    r["fit"] = FitResult((r["name"],), names, vals, {q: math.nan for q in names}, base.E, base.chi2, base.n,
                         r["fit"].nfev, r["fit"].seconds, r["fit"].base_values, cut_short=r["fit"].cut_short)
    r.update(E_train=base.E, E_val=base_val[0], r_val=base_val[3], chi2_all=base.chi2 + base_val[1],
             n_all=base.n + base_val[2], E_all=normalised_error(base.chi2 + base_val[1], base.n + base_val[2]),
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


def diagnose(problem_path, runs, *, candidates=None, skip=0.4, max_nfev=10, progress=None, workers=None,
             candidate_seconds=CANDIDATE_SECONDS, candidate_evaluations=None) -> dict:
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
    if progress:
        progress(f"diagnose: {len(names)} candidates; budget per candidate {settings.screen_evaluations} + "
                 f"{settings.evaluations} evaluations (a quarter for slow ones), {settings.seconds:g} s per phase")
    preps = prepare(runs, problems.base, skip)
    tr, va = _split(len(preps))
    P_tr = [preps[i] for i in tr]
    P_va = [preps[i] for i in va]
    held_out = [runs[i].name for i in va] if va != tr else []
    t0, c0 = time.time(), time.process_time()
    E0 = evaluate_error(problems.base, preps, {})[0]
    base = fit_base(problems, P_tr, progress=progress)
    base_val = evaluate_error(problems.base, P_va, base.values)
    t_base = time.time() - t0
    cpu = {"base": time.process_time() - c0}
    if progress:
        progress(f"diagnose: base model E = {E0:.3g} (nominal), {base.E:.3g} fitted (training), "
                 f"{base_val[0]:.3g} validated ({t_base:.1f} s)")
    settings.base_smooth = evaluate_error(problems.base, P_tr, base.values, smooth=SMOOTHING[0], rematch=False)[0]
    for nm in names:  # build the candidate problems once, before forking
        problems.get((nm,))
    t1 = time.time()
    rows = _run_candidates(problems, P_tr, P_va, base, names, settings, workers, progress, base_val=base_val)
    timings = {"base": t_base}
    timings.update({r["name"]: r["seconds"] for r in rows})
    timings["candidates_wall"] = time.time() - t1
    cpu.update({r["name"]: r.get("cpu_seconds", 0.0) for r in rows})
    c1 = time.process_time()
    base, base_val = _better_base(problems, P_tr, P_va, base, base_val, rows, lib, max_nfev, progress, timings)
    cpu["base_refit"] = time.process_time() - c1
    groups = _group(rows, lib)
    ranked = []
    for rank, g in enumerate(groups, 1):
        for r in g:
            ranked.append({"rank": rank, "name": r["name"], "error_after": r["E_train"], "error_validated": r["E_val"],
                           "bic": r["bic"], "delta_bic": r["bic"] - base.bic(), "parameters": r["parameters"],
                           "uncertainty": r["sigma"], "equivalent": [x["name"] for x in g if x is not r],
                           "cut_short": r.get("cut_short", False), "absent": r.get("absent", False),
                           "seconds": r["seconds"], "cpu_seconds": r.get("cpu_seconds", 0.0),
                           "evaluations": r.get("evaluations", 0),
                           **({"error": r["error"]} if "error" in r else {})})
    first = [r for r in ranked if r["rank"] == 1]
    best = None
    if first:  # lowest validated error; on a tie (1 %) the first in library order
        e_min = min(r["error_validated"] for r in first)
        best = next(r for r in first if r["error_validated"] <= 1.01 * e_min)
    E_all_base = normalised_error(base.chi2 + base_val[1], base.n + base_val[2])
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
        "cpu_s": cpu,  # processor time of each step (a candidate's on its worker): the work, whatever the load
    }
    if significant:
        t2, c2 = time.time(), time.process_time()
        eff = lib[verdict]
        prob = problems.get((verdict,))
        if not eff.affine:
            prob._hc_tolerances = None
        slow = not eff.affine and base_affine(problems)
        start = {**base.values, **best_row["fit"].values}
        budget = Budget(evaluations=settings.evaluations, seconds=settings.seconds)
        if slow:
            f = fit_model(problems, preps, (verdict,), start=start, max_nfev=max(2, max_nfev // 3), progress=progress,
                          budget=budget)
        else:  # raw least squares on all runs, then more cycles of the continued fit while above the floor
            f = fit_model(problems, preps, (verdict,), start=start, max_nfev=max(max_nfev, 15), progress=progress,
                          budget=budget)
            if f.E > NOISE_FLOOR_E and not f.cut_short:
                g = fit_cycles(problems, preps, (verdict,), f.values, budget=budget, progress=progress)
                f = g if g.E < f.E else f
        timings["final_fit"] = time.time() - t2
        cpu["final_fit"] = time.process_time() - c2
        out["final_fit"] = {"effect": verdict, "error_after": f.E, "parameters": f.values, "uncertainty": f.sigma,
                            "cut_short": f.cut_short, "at_bounds": f.at_bounds}
        out["error_after"] = f.E
        out["residual_remains"] = bool(f.E > NOISE_FLOOR_E)
        out["why_not_noise_floor"] = _why(f, preps, problems, verdict) if f.E > NOISE_FLOOR_E else None
        out["final_fit"]["runs"] = _per_run(problems.get((verdict,)), preps, f.values)
    else:
        out["residual_remains"] = bool(E_all_base > NOISE_FLOOR_E)
        out["error_after"] = E_all_base
        out["why_not_noise_floor"] = None
    out["message"] = _message(out)
    return out


def _per_run(problem, preps, values):
    """Per-run error and attractor note of ``problem`` at ``values`` (the closest attractor, from
    the record's starts)."""
    from .compare import attractor_note, match_record

    out = {}
    for prep in preps:
        pv = problem.pvec(run_values(problem, prep.run, values))
        try:
            pred, info = match_record(problem, pv, prep)
        except HybridContError as exc:
            out[prep.run.name] = {"E": math.inf, "note": str(exc)}
            continue
        out[prep.run.name] = {"E": pred["E"], "note": attractor_note(info)}
    return out


def _why(fit, preps, problems, effect):
    """Why a fit is not at the noise floor: cut short, parameters at their range limits, runs on an
    attractor the model does not have (or reaches only from other starts)."""
    reasons = []
    if fit.cut_short:
        reasons.append("the fit was cut short by its budget")
    if fit.at_bounds:
        reasons.append("parameters at the limits of their ranges: " + ", ".join(fit.at_bounds))
    per = _per_run(problems.get((effect,)), preps, fit.values)
    bad = [f"{nm} (E = {r['E']:.3g}: {r['note']})" for nm, r in per.items() if r["E"] > 2 * NOISE_FLOOR_E]
    if bad:
        reasons.append("runs far from the noise floor: " + "; ".join(bad))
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
    affine_base = all(problem.system.is_affine(md) for md in problem.system.mode_names)
    effects = {}
    for nm, eff in lib.items():
        if nm in current or (affine_base and not eff.affine) or not eff.family:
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
