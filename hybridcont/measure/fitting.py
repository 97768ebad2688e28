"""Fitting the model to measured runs, and diagnosing the missing effect.

``fit_model`` fits the base model's uncertain parameters (mu, k1, k2, k3, c,
within +-25 % of the nominal set) plus the parameters of the chosen effects
(within their physical ranges) by bounded nonlinear least squares (scipy
``least_squares``, trust-region reflective) on the residuals of
:mod:`hybridcont.measure.compare` (capsule displacement and shaft acceleration of
every steady-window sample, each divided by its noise floor).  Parameter
uncertainties come from the Gauss-Newton covariance ``s^2 (J^T J)^-1``.

``E`` is the error of ``compare`` in units of the noise floor (1 when the
model explains the data to the noise).

``diagnose``:

1. splits the runs into training runs and held-out runs (every third run);
2. fits the base model on the training runs robustly (``fit_base``): a coarse
   3 x 3 scan of (mu, k1) (+-8 % around the nominal set; they dominate), then
   bounded least squares on (mu, k1, k2, k3, c) from the best scan point;
3. for every candidate effect fits base + effect on the training runs
   (``_fit_candidate``): the effect parameter is scanned over its range (7
   points, 14 for two-sided ranges, ``EFFECT_SCAN_DENSE``: the optimum's basin
   is narrow because impacts move with the parameter) twice, with the base
   parameters at the base fit and at Table 1 (the base fit often drifts to
   mimic the missing effect), then least squares on the effect parameters and
   all base parameters from the best scan point of each; the better fit is
   kept.  Non-affine candidates (general integrator) use looser integration
   tolerances (``FIT_TOLERANCES_NONAFFINE``), a 2-point scan, one least squares
   (from the better start), only mu and k1 free among the base parameters and
   a third of the evaluations.  Candidates run on up to 2 processes (fork);
4. evaluates each on the held-out runs (validated error) and the BIC on the
   training runs, ranks by validated error; candidates whose validated errors
   agree within 3 % and whose predictions differ by less than half the noise
   floor, or that the library declares equivalent (``Effect.equivalent``) with
   validated errors within 15 %, are reported as *equivalent* (one group,
   listed in library order; the group's lowest validated error, ties within
   1 % going to the first in library order, represents it);
5. verdict: the best candidate if the fitted base model's error over all runs
   is above 1.5 x the noise floor, the candidate reduces it by at least 20 %,
   does not increase the held-out error (5 % tolerance), and improves the BIC
   by more than 10; otherwise ``None``;
6. refits the winner (all base parameters free, default tolerances) on all
   runs and reports its parameters with uncertainties and whether a residual
   far above the noise floor remains (E > 2).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from ..errors import HybridContError, InputError
from .compare import limit_blas_threads, model_prediction, prepare_run

__all__ = ["FitResult", "fit_model", "diagnose", "evaluate_error", "BASE_FIT_PARAMETERS"]

BASE_FIT_PARAMETERS = ("mu", "k1", "k2", "k3", "c")
BASE_REL_BOUND = 0.25


@dataclass
class FitResult:
    effects: tuple
    names: list
    values: dict  # fitted SI values
    sigma: dict  # 1-sigma uncertainties (SI)
    E: float  # combined error (x noise floor) on the fitted runs
    chi2: float
    n: int
    nfev: int
    seconds: float
    base_values: dict = field(default_factory=dict)  # nominal values the base parameters were scaled by

    @property
    def n_params(self):
        return len(self.names)

    def bic(self):
        return self.n * math.log(max(self.chi2, 1e-300) / self.n) + self.n_params * math.log(self.n)


class _Problems:
    """Cache of built problems per effect combination."""

    def __init__(self, path):
        from ..model.problem import load_problem

        self.path = path
        self._load = load_problem
        self._cache = {}
        self.base = self.get(())

    def get(self, effects):
        key = tuple(sorted(effects))
        if key not in self._cache:
            self._cache[key] = self._load(self.path, effects=key) if key else self._load(self.path)
        return self._cache[key]

    def library(self):
        lib = self.base.options.get("effects_library")
        if not lib:
            raise InputError(f"problem {self.base.name} has no effects library (options['effects_library'])")
        return lib


def _residuals(problem, preps, fixed, *, surfaces):
    out = []
    for prep in preps:
        r = prep.run
        vals = problem.parameter_values(r.surface, {**r.conditions, **fixed})
        pred = model_prediction(problem, problem.pvec(vals), prep)
        out.append(pred["rx"] / prep.sigma_xc / math.sqrt(2))
        out.append(pred["ra"] / prep.sigma_am / math.sqrt(2))
    return np.concatenate(out)


def _E(chi2, n_res):
    """Combined error in noise floors from the chi2 of ``n_res`` residuals (2 per sample,
    each already divided by sqrt(2) x its noise floor): the E of ``compare`` (1 at the noise floor)."""
    return math.sqrt(2.0 * chi2 / max(n_res, 1))


def evaluate_error(problem, preps, values) -> tuple:
    """(E, chi2, n, residual vector) of ``problem`` at SI ``values`` on prepared runs."""
    try:
        r = _residuals(problem, preps, values, surfaces=None)
    except HybridContError:
        n = sum(2 * len(p.t) for p in preps)
        return math.inf, math.inf, n, None
    chi2 = float(r @ r)
    return _E(chi2, len(r)), chi2, len(r), r


def _spec(problem, effects, free, nominal, library):
    """Names, scales, bounds of the fitted parameters."""
    names, scale, lo, hi = [], [], [], []
    for nm in free:
        v = nominal[nm]
        names.append(nm)
        scale.append(v)
        lo.append(1 - BASE_REL_BOUND)
        hi.append(1 + BASE_REL_BOUND)
    for eff in effects:
        e = library[eff] if isinstance(eff, str) else eff
        for nm in e.parameter_names:
            a, b = e.range_of(nm)
            s = e.scale_of(nm)
            names.append(nm)
            scale.append(s)
            lo.append(a / s)
            hi.append(b / s)
    return names, np.array(scale), np.array(lo), np.array(hi)


def fit_model(problems: _Problems, preps, effects=(), *, start=None, free=BASE_FIT_PARAMETERS, max_nfev=12,
              fixed=None, progress=None) -> FitResult:
    """Fit base parameters ``free`` plus all parameters of ``effects`` on prepared runs.

    ``start``: SI values to start from (defaults: the parameter set of the first run's
    surface and the effects' defaults); ``fixed``: SI values held fixed."""
    from scipy.optimize import least_squares

    t0 = time.time()
    effects = tuple(effects)
    prob = problems.get(effects)
    lib = problems.library()
    surface = preps[0].run.surface
    nominal = prob.parameter_values(surface, {})
    names, scale, lo, hi = _spec(prob, effects, free, nominal, lib)
    start = dict(start or {})
    fixed = dict(fixed or {})
    x0 = np.array([start.get(nm, nominal[nm]) / s for nm, s in zip(names, scale)])
    x0 = np.clip(x0, lo + 1e-9 * (hi - lo), hi - 1e-9 * (hi - lo))
    n_res = sum(2 * len(p.t) for p in preps)
    cache = {}

    def values(x):
        v = dict(fixed)
        v.update({nm: float(xi * s) for nm, xi, s in zip(names, x, scale)})
        return v

    def fun(x):
        key = x.tobytes()
        if key in cache:
            return cache[key]
        try:
            r = _residuals(prob, preps, values(x), surfaces=None)
            if not np.all(np.isfinite(r)):
                raise InputError("non-finite residual")
        except HybridContError:
            r = np.full(n_res, 1e3)
        cache[key] = r
        return r

    if not names:
        r = fun(x0)
        chi2 = float(r @ r)
        return FitResult(effects, [], {}, {}, _E(chi2, len(r)), chi2, len(r), 1, time.time() - t0, nominal)
    sol = least_squares(fun, x0, bounds=(lo, hi), method="trf", diff_step=1e-3, x_scale=1.0, max_nfev=max_nfev,
                        xtol=1e-6, ftol=1e-6)
    r = fun(sol.x)
    chi2 = float(r @ r)
    n = len(r)
    sig = {}
    try:
        J = sol.jac
        dof = max(1, n - len(names))
        cov = np.linalg.pinv(J.T @ J) * chi2 / dof
        for i, (nm, s) in enumerate(zip(names, scale)):
            sig[nm] = float(math.sqrt(max(cov[i, i], 0.0)) * s)
    except (np.linalg.LinAlgError, ValueError):
        sig = {nm: math.nan for nm in names}
    res = FitResult(effects, names, values(sol.x), sig, _E(chi2, n), chi2, n, int(sol.nfev),
                    time.time() - t0, nominal)
    if progress:
        progress(f"fit {'+'.join(effects) or 'base'}: E = {res.E:.3g} x noise floor ({res.nfev} evaluations, "
                 f"{res.seconds:.1f} s)")
    return res


def _prepare(runs, skip):
    return [prepare_run(r, skip=skip) for r in runs]


def _split(n):
    if n < 3:
        return list(range(n)), list(range(n))
    val = [i for i in range(n) if i % 3 == 2]
    train = [i for i in range(n) if i % 3 != 2]
    return train, val


# looser tolerances of the general integrator for fits of non-affine candidates (rtol, atol, steady_tol)
FIT_TOLERANCES_NONAFFINE = (1e-5, 1e-7, 1e-5)
BASE_SCAN = (0.92, 1.0, 1.08)  # coarse scan factors on mu and k1 (they dominate the base fit)


def fit_base(problems, preps, *, max_nfev=10, progress=None) -> FitResult:
    """Base fit robust to perturbed parameters: a coarse scan of (mu, k1) around the nominal set,
    then bounded least squares on (mu, k1, k2, k3, c) from the best scan point."""
    nominal = problems.base.parameter_values(preps[0].run.surface, {})
    best = None
    for fm in BASE_SCAN:
        for fk in BASE_SCAN:
            st = {"mu": nominal["mu"] * fm, "k1": nominal["k1"] * fk}
            E = evaluate_error(problems.base, preps, st)[0]
            if best is None or E < best[0]:
                best = (E, st)
    if progress:
        progress(f"base scan: best start mu={best[1]['mu']:.4g}, k1={best[1]['k1']:.4g} (E = {best[0]:.3g})")
    return fit_model(problems, preps, (), start=best[1], max_nfev=max_nfev, progress=progress)


# scan of a one-parameter affine effect (fractions of its range; both signs for two-sided ranges):
# the fit's basin around the true value is narrow (impacts move with the effect parameter), so
# the scan is dense; each point costs one evaluation of the training runs
EFFECT_SCAN_DENSE = (0.05, 0.15, 0.3, 0.45, 0.6, 0.75, 0.9)


def _effect_starts(eff, n=3):
    """Start values of an effect's parameters: points spread over their ranges, one of them close
    to the default (the default itself gives the base model, where the base fit already is).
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


def _fit_candidate(problems, P_tr, P_va, base, nm, *, max_nfev=8, base_val=None):
    """Screening fit of base + ``nm`` on the training runs: a scan of the effect parameters over
    their ranges with the base parameters at the base fit and at Table 1, then least squares on
    the effect parameters and the base parameters from the best scan point of each (the better
    fit is kept)."""
    lib = problems.library()
    eff = lib[nm]
    prob = problems.get((nm,))
    t0 = time.time()
    if not eff.affine:
        prob._hc_tolerances = FIT_TOLERANCES_NONAFFINE
    starts = _effect_starts(eff, n=("dense" if len(eff.parameter_names) == 1 else 3) if eff.affine else 2)
    nominal = prob.parameter_values(P_tr[0].run.surface, {})
    # two starts for the base parameters: the base fit and Table 1.  The base fit often drifts
    # (up to the +-25 % bounds) to mimic the missing effect, and from there the least squares
    # ends in a wrong optimum even when the scan found the effect's value (solenoid_position);
    # the truth lies within a few % of Table 1.  Each start's best scan point is refined by
    # least squares (affine candidates; non-affine ones, slow, refine the better of the two)
    # and the better fit is kept, so the second start can only help.
    sets = [dict(base.values), {k: nominal[k] for k in base.values}]
    bests = []
    for bv in sets:
        best = None
        for st in starts:
            E = evaluate_error(prob, P_tr, {**bv, **st})[0]
            if best is None or E < best[0]:
                best = (E, {**bv, **st})
        bests.append(best)
    if not eff.affine:
        bests = [min(bests, key=lambda b: b[0])]
    free = BASE_FIT_PARAMETERS if eff.affine else ("mu", "k1")
    nfev = max_nfev if eff.affine else max(2, max_nfev // 3)
    f = None
    for _, st in bests:
        g = fit_model(problems, P_tr, (nm,), start=st, free=free, max_nfev=nfev,
                      fixed={k: v for k, v in st.items() if k not in free and k in base.values})
        if f is None or g.E < f.E:
            f = g
    if not f.E < base.E:
        # the effect does not improve on the base fit: its defaults give the base model exactly
        vals = {**base.values, **{q: nominal[q] for q in eff.parameter_names}}
        names = list(base.names) + [q for q in eff.parameter_names if q not in base.names]
        f = FitResult((nm,), names, vals, {q: math.nan for q in names}, base.E, base.chi2, base.n,
                      f.nfev, f.seconds, f.base_values)
        v = base_val if base_val is not None else evaluate_error(problems.base, P_va, vals)
    else:
        v = evaluate_error(prob, P_va, f.values)
    return {"name": nm, "fit": f, "E_train": f.E, "E_val": v[0], "r_val": v[3],
            "chi2_all": f.chi2 + v[1], "n_all": f.n + v[2],
            "E_all": _E(f.chi2 + v[1], f.n + v[2]) if math.isfinite(v[1]) else math.inf,
            "bic": f.bic(), "parameters": {k: f.values[k] for k in eff.parameter_names},
            "sigma": {k: f.sigma.get(k) for k in eff.parameter_names}, "seconds": time.time() - t0}


_JOB = {}


def _candidate_job(nm):
    j = _JOB
    try:
        return _fit_candidate(j["problems"], j["P_tr"], j["P_va"], j["base"], nm, max_nfev=j["max_nfev"],
                              base_val=j.get("base_val"))
    except HybridContError as exc:
        return {"name": nm, "fit": None, "E_train": math.inf, "E_val": math.inf, "r_val": None, "E_all": math.inf,
                "bic": math.inf, "parameters": {}, "sigma": {}, "error": str(exc), "seconds": 0.0}


def _run_candidates(problems, P_tr, P_va, base, names, max_nfev, workers, progress, base_val=None):
    """Fit every candidate, on ``workers`` processes (fork: the prepared runs and the base problem
    are inherited); non-affine (slow) candidates first."""
    import os

    lib = problems.library()
    order = sorted(names, key=lambda nm: (lib[nm].affine, names.index(nm)))
    _JOB.update(problems=problems, P_tr=P_tr, P_va=P_va, base=base, max_nfev=max_nfev, base_val=base_val)
    rows = {}
    if workers is None:
        workers = min(len(order), os.cpu_count() or 1, 2)
    if workers > 1 and len(order) > 1:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        try:
            ctx = mp.get_context("fork")
        except ValueError:
            ctx = None
    else:
        ctx = None
    if ctx is not None:
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as ex:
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
    progress(f"diagnose: {r['name']}: E = {r['E_train']:.3g} (training), {r['E_val']:.3g} (validated), "
             f"{r['seconds']:.1f} s" + (f" [{r['error']}]" if "error" in r else ""))


def _better_base(problems, P_tr, P_va, base, base_val, rows, lib, max_nfev, progress, timings):
    """The base fit is the best base model found from any start: a candidate's fit (which also
    starts from Table 1) may end with base parameters that fit better than the base fit even
    with the effect switched off (on data without a hidden effect the base fit can stop at
    E = 5.5 where the truth gives 1).  Then the base model is refitted from the best of them,
    and candidates that do not beat the new base fit fall back to it (their effect explains
    nothing the base parameters do not)."""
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
        nominal = problems.get((r["name"],)).parameter_values(P_tr[0].run.surface, {})
        vals = {**base.values, **{q: nominal[q] for q in eff.parameter_names}}
        names = list(base.names) + [q for q in eff.parameter_names if q not in base.names]
        r["fit"] = FitResult((r["name"],), names, vals, {q: math.nan for q in names}, base.E, base.chi2, base.n,
                             r["fit"].nfev, r["fit"].seconds, r["fit"].base_values)
        r.update(E_train=base.E, E_val=base_val[0], r_val=base_val[3], chi2_all=base.chi2 + base_val[1],
                 n_all=base.n + base_val[2], E_all=_E(base.chi2 + base_val[1], base.n + base_val[2]),
                 bic=base.bic(), parameters={q: nominal[q] for q in eff.parameter_names},
                 sigma={q: math.nan for q in eff.parameter_names})
    timings["base_refit"] = time.time() - t0
    return base, base_val


def diagnose(problem_path, runs, *, candidates=None, skip=0.4, max_nfev=8, progress=None, workers=None) -> dict:
    """Rank the effects of the problem's library by how well they explain ``runs`` (see module doc)."""
    limit_blas_threads(1)
    problems = _Problems(problem_path)
    lib = problems.library()
    names = list(lib) if candidates is None else list(candidates)
    for nm in names:
        if nm not in lib:
            raise InputError(f"unknown effect '{nm}'; known effects: {', '.join(lib)}")
    surfaces = list(problems.base.parameter_sets)
    for r in runs:
        if r.surface not in surfaces:
            raise InputError(f"{r.source}: unknown surface '{r.surface}'; known: {', '.join(surfaces)}")
    preps = _prepare(runs, skip)
    tr, va = _split(len(preps))
    P_tr = [preps[i] for i in tr]
    P_va = [preps[i] for i in va]
    held_out = [runs[i].name for i in va] if va != tr else []
    t0 = time.time()
    E0, _, _, _ = evaluate_error(problems.base, preps, {})
    base = fit_base(problems, P_tr, max_nfev=max(max_nfev, 10), progress=progress)
    base_val = evaluate_error(problems.base, P_va, base.values)
    t_base = time.time() - t0
    if progress:
        progress(f"diagnose: base model E = {E0:.3g} (nominal), {base.E:.3g} fitted (training), "
                 f"{base_val[0]:.3g} validated ({t_base:.1f} s)")
    for nm in names:  # build the candidate problems once, before forking
        problems.get((nm,))
    t1 = time.time()
    rows = _run_candidates(problems, P_tr, P_va, base, names, max_nfev, workers, progress, base_val=base_val)
    timings = {"base": t_base}
    timings.update({r["name"]: r["seconds"] for r in rows})
    timings["candidates_wall"] = time.time() - t1
    base, base_val = _better_base(problems, P_tr, P_va, base, base_val, rows, lib, max_nfev, progress, timings)
    # equivalence groups and ranking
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
    ranked = []
    for rank, g in enumerate(groups, 1):
        g.sort(key=lambda r: order.get(r["name"], 99))
        for r in g:
            ranked.append({"rank": rank, "name": r["name"], "error_after": r["E_train"], "error_validated": r["E_val"],
                           "bic": r["bic"], "delta_bic": r["bic"] - base.bic(), "parameters": r["parameters"],
                           "uncertainty": r["sigma"], "equivalent": [x["name"] for x in g if x is not r],
                           **({"error": r["error"]} if "error" in r else {})})
    # the group's best member (lowest validated error) represents it
    first = [r for r in ranked if r["rank"] == 1]
    best = None
    if first:  # lowest validated error; on a tie (1 %) the first in library order
        e_min = min(r["error_validated"] for r in first)
        best = next(r for r in first if r["error_validated"] <= 1.01 * e_min)
    E_all_base = _E(base.chi2 + base_val[1], base.n + base_val[2])
    best_row = next((r for r in rows if best and r["name"] == best["name"]), None)
    significant = bool(best and math.isfinite(best["error_validated"]) and E_all_base > 1.5
                       and best_row["E_all"] < E_all_base / 1.2
                       and best["error_validated"] <= 1.05 * base_val[0] and best["delta_bic"] < -10)
    verdict = best["name"] if significant else None
    out = {
        "baseline_error": E0,
        "baseline_error_fitted": base.E,
        "baseline_error_validated": base_val[0],
        "baseline_error_all": E_all_base,
        "noise_floor": {"E": 1.0, "sigma_xc": float(np.median([p.sigma_xc for p in preps])),
                        "sigma_am": float(np.median([p.sigma_am for p in preps]))},
        "held_out_runs": held_out,
        "base_fit": {"parameters": base.values, "uncertainty": base.sigma},
        "ranked": ranked,
        "verdict": verdict,
        "equivalent": [x for x in best["equivalent"]] if significant else [],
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
        out["final_fit"] = {"effect": verdict, "error_after": f.E, "parameters": f.values, "uncertainty": f.sigma}
        out["residual_remains"] = bool(f.E > 2.0)
        out["error_after"] = f.E
    else:
        out["residual_remains"] = bool(E_all_base > 2.0)
        out["error_after"] = E_all_base
    out["message"] = _message(out)
    return out


def _message(d):
    if d["verdict"] is None:
        if d["baseline_error_fitted"] <= 1.5 and d["baseline_error_validated"] <= 1.5:
            return "no effect needed: the base model explains the data to the noise floor"
        return ("no candidate effect explains the discrepancy significantly; a residual of "
                f"{d['error_after']:.3g} x the noise floor remains")
    eq = f" (equivalent on these data: {', '.join(d['equivalent'])})" if d["equivalent"] else ""
    tail = ("; a residual far above the noise floor remains" if d["residual_remains"] else
            "; the remaining error is close to the noise floor")
    return (f"{d['verdict']} explains the discrepancy{eq}: error {d['baseline_error_fitted']:.3g} -> "
            f"{d['error_after']:.3g} x noise floor{tail}")


# --------------------------------------------------------------------------
# compare's hint: which part of the model would reduce the residual (effect scan)
# --------------------------------------------------------------------------
HINT_SCAN_FRACTIONS = (0.1, 0.3, 0.6)  # effect parameter values scanned, as fractions of the range's end
HINT_FAMILY_MESSAGES = {"friction": "the friction law (sliding phases)", "contact": "the contact model",
                        "actuator": "the actuator (drive force)"}
HINT_MIN_GAIN = 0.2  # share of the residual (beyond the base parameters) the best family must remove
HINT_MARGIN = 1.3  # ... and this many times the next family's share


def effect_scan(problem_path, problem, preps, extra=None, *, free=BASE_FIT_PARAMETERS) -> dict:
    """Which family of the problem's effects library (``Effect.family``: friction, contact,
    actuator) reduces the residual of ``problem`` at ``extra`` on prepared runs?

    The base parameters ``free`` enter linearised (one 1 % finite-difference column each; the
    residual and every scanned residual are projected on the complement of their span, i.e.
    the base parameters are refitted to first order).  Each affine effect with a family is
    evaluated at ``HINT_SCAN_FRACTIONS`` of its range (both signs for two-sided ranges): its
    gain is the largest share of the projected residual it removes (negative: it only makes
    things worse).  Non-affine effects are skipped (slow).  Cost: one evaluation of the runs
    per base parameter and per scanned value."""
    extra = dict(extra or {})
    problems = _Problems(problem_path)
    lib = problem.options.get("effects_library") or {}
    current = list(problem.options.get("effects", []))
    r0 = _residuals(problem, preps, extra, surfaces=None)
    vals0 = problem.parameter_values(preps[0].run.surface, extra)
    cols = []
    for k in free:
        v = {**extra, k: vals0[k] * 1.01}
        try:
            cols.append(_residuals(problem, preps, v, surfaces=None) - r0)
        except HybridContError:
            continue
    Q = np.linalg.qr(np.array(cols).T)[0] if cols else np.zeros((len(r0), 0))

    def proj(r):
        return r - Q @ (Q.T @ r)

    rp = proj(r0)
    chi = float(rp @ rp) or 1e-300
    effects = {}
    for nm, eff in lib.items():
        if nm in current or not eff.affine or not eff.family:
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
                    r = proj(_residuals(prob, preps, v, surfaces=None))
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


def scan_hint(scan) -> str | None:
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
    return (f"look at {HINT_FAMILY_MESSAGES.get(top, top)}: {info['effect']} removes "
            f"{info['gain'] * 100:.0f} % of the residual left by the base parameters"
            + (f" (best of the other families: {others})" if others else ""))


# --------------------------------------------------------------------------
# fit command helpers
# --------------------------------------------------------------------------
def fit_sequence(problem_path, runs, effects, *, skip=0.4, max_nfev=15, progress=None) -> list:
    """Error at the nominal parameters, after fitting the base model, then after adding each effect in turn."""
    limit_blas_threads(1)
    problems = _Problems(problem_path)
    lib = problems.library()
    for nm in effects:
        if nm not in lib:
            raise InputError(f"unknown effect '{nm}'; known effects: {', '.join(lib)}")
    preps = _prepare(runs, skip)
    steps = [{"label": "nominal", "E": evaluate_error(problems.base, preps, {})[0], "effects": [], "parameters": {}}]
    f = fit_base(problems, preps, max_nfev=max_nfev, progress=progress)
    steps.append({"label": "base fit", "E": f.E, "effects": [], "parameters": f.values, "uncertainty": f.sigma, "fit": f})
    cur = []
    for nm in effects:
        cur.append(nm)
        f = fit_model(problems, preps, tuple(cur), start=f.values, max_nfev=max_nfev, progress=progress)
        steps.append({"label": "+ " + nm, "E": f.E, "effects": list(cur), "parameters": f.values,
                      "uncertainty": f.sigma, "fit": f})
    return steps


def write_parameter_file(path, step, problem):
    """Write fitted values as a parameter file: base parameters in [parameters] (what
    ``simulate --params`` and ``continue --params`` read), effect names and parameters in
    [parameters.effects] (skipped by the base reader; ``compare --params`` applies them)."""
    base_names = set(problem.system.parameter_names)
    lines = ["# fitted by hybridcont fit", "[parameters]"]
    unc = step.get("uncertainty", {})
    for k, v in step["parameters"].items():
        if k in base_names:
            u = problem.system.parameter(k).unit
            s = f" # +- {unc[k]:.3g}" if k in unc and unc[k] is not None and math.isfinite(unc[k]) else ""
            lines.append(f'{k} = "{v!r} {u}"{s}' if u else f"{k} = {v!r}{s}")
    lines.append("")
    lines.append("[parameters.effects]")
    lines.append("names = [" + ", ".join(f'"{e}"' for e in step["effects"]) + "]")
    for k, v in step["parameters"].items():
        if k not in base_names:
            s = f" # +- {unc[k]:.3g}" if k in unc and unc[k] is not None and math.isfinite(unc[k]) else ""
            lines.append(f"{k} = {v!r}{s}")
    from pathlib import Path

    Path(path).write_text("\n".join(lines) + "\n")
    return path


def _problem_with_file(problem_path, prob, param_file):
    """(problem with the file's effects, SI values from the file) for ``compare --params``."""
    if param_file is None:
        return prob, {}
    from ..model.problem import load_problem, read_parameter_file, read_toml

    data = read_toml(param_file)
    eff = (data.get("parameters", {}) or {}).get("effects", {}) or {}
    names = eff.get("names", [])
    if names:
        prob = load_problem(problem_path, effects=tuple(names))
    vals = read_parameter_file(param_file, prob)
    for k, v in eff.items():
        if k != "names":
            n, val = prob.parse_parameter(k, v)
            vals[n] = val
    return prob, vals
