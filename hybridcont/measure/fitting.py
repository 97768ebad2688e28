"""Fitting a model to measured runs.

``fit_model`` fits the uncertain base parameters (``Measurement.fit_parameters``, within
``Measurement.fit_bounds`` of the nominal set) plus the parameters of chosen effects
(within their physical ranges, ``Effect.ranges``) by bounded nonlinear least squares
(scipy ``least_squares``, trust-region reflective) on the residuals of
:mod:`hybridcont.measure.compare`: every channel of every steady-window sample, divided by
its noise floor.  Parameter uncertainties come from the Gauss-Newton covariance
``s^2 (J^T J)^-1``.  ``E`` is the error of ``compare`` (1 when the model explains the data
to the noise).

**The attractor a fit follows.**  At the start of a fit every run is matched to the model
attractor closest to it (from the record's start, the default start and the attractor
matched before, :func:`hybridcont.measure.compare.match_record`); while the fit runs, each
run is simulated from that attractor's Poincare state (the *seed*), so the fit follows
the attractor the rig is on and a residual costs a few forcing periods, not a transient.

**Budgets.**  Every fit runs within a :class:`Budget` (evaluations and seconds); a fit
that exhausts it stops with the best point found and says it was cut short.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from ..errors import HybridContError, InputError
from .attractors import DEFAULT_TOLERANCES, record_transient, steady_orbit
from .compare import limit_blas_threads, match_record, predict, prepare_run, run_values

__all__ = ["FitResult", "Budget", "BudgetExhausted", "Problems", "fit_model", "fit_base", "evaluate_error",
           "fit_effect", "fit_sequence", "write_parameter_file", "problem_with_file", "fit_parameters",
           "normalised_error", "scan_starts", "base_affine", "export_seeds", "import_seeds"]


class BudgetExhausted(Exception):
    """Raised inside a fit when its budget is spent (caught by the fit, never by users)."""


@dataclass
class Budget:
    """Work allowed to a fit: ``evaluations`` of the runs' residuals and wall ``seconds``
    (None: unbounded).  ``spend()`` is called before every evaluation."""

    evaluations: int | None = None
    seconds: float | None = None
    used: int = 0
    t0: float = field(default_factory=time.time)
    exhausted: bool = False

    def spend(self):
        if (self.evaluations is not None and self.used >= self.evaluations) or (
                self.seconds is not None and time.time() - self.t0 > self.seconds):
            self.exhausted = True
            raise BudgetExhausted()
        self.used += 1

    @property
    def elapsed(self):
        return time.time() - self.t0


@dataclass
class FitResult:
    effects: tuple
    names: list
    values: dict  # fitted SI values
    sigma: dict  # 1-sigma uncertainties (SI)
    E: float  # combined error (x noise floor) on the fitted runs
    chi2: float
    n: int  # number of samples
    nfev: int
    seconds: float
    base_values: dict = field(default_factory=dict)  # nominal values the base parameters were scaled by
    cut_short: bool = False
    at_bounds: list = field(default_factory=list)  # fitted parameters that ended at a bound of their range
    note: str = ""
    stages: list = field(default_factory=list)  # (smoothing, E, evaluations) of a continued fit

    @property
    def n_params(self):
        return len(self.names)

    def bic(self):
        return self.n * math.log(max(self.chi2, 1e-300) / self.n) + self.n_params * math.log(self.n)


class Problems:
    """Built problems per effect combination (one load per combination)."""

    def __init__(self, path):
        from ..model.problem import load_problem

        self.path = path
        self._load = load_problem
        self._cache = {}
        self.base = self.get(())
        if self.base.measurement is None:
            raise InputError(f"problem {self.base.name} declares no measurement model; add measurement=Measurement(...) "
                             f"to its Problem (see the README, 'Measurement model')")

    @property
    def measurement(self):
        return self.base.measurement

    def get(self, effects):
        key = tuple(sorted(effects))
        if key not in self._cache:
            self._cache[key] = self._load(self.path, effects=key) if key else self._load(self.path)
        return self._cache[key]

    def library(self):
        lib = self.base.measurement.effects if self.base.measurement is not None else None
        lib = lib or self.base.options.get("effects_library")
        if not lib:
            raise InputError(f"problem {self.base.name} has no effects library (Measurement.effects)")
        return lib


def fit_parameters(problem) -> tuple:
    """The uncertain base parameters of ``problem`` (its measurement model's ``fit_parameters``)."""
    return tuple(problem.measurement.fit_parameters) if problem.measurement is not None else ()


# --------------------------------------------------------------------------
# residuals of prepared runs (with the attractor each run follows)
# --------------------------------------------------------------------------
def _seeds(prep):
    return prep.extra.setdefault("seeds", {})


def export_seeds(problem, preps) -> list:
    """The attractor each prepared run follows for ``problem`` (its seed: a Poincare state and
    mode, picklable), to carry a fit's attractors to another process (:func:`import_seeds`)."""
    return [_seeds(p).get(id(problem)) for p in preps]


def import_seeds(problem, preps, seeds):
    """Let the runs follow the attractors of ``seeds`` (from :func:`export_seeds`) for ``problem``:
    a fit continued in another process from where one ended must follow the attractors that fit
    followed, not those a fresh match at its end finds first (where attractors coexist these
    differ: on a hidden drive-force effect, the fit's second stage from the screening's end reached
    E = 4.6 on the screening's attractors and 12.4 on those matched afresh)."""
    for p, sd in zip(preps, seeds or ()):
        if sd is not None:
            _seeds(p)[id(problem)] = sd


def run_prediction(problem, prep, values, *, rematch=False, tolerances=None, smooth=None):
    """Prediction of one prepared run at SI ``values``: from the run's seed of this problem, or,
    with ``rematch`` (or without a seed), from the best of the record's starts and the seeds
    known (the seed is then updated)."""
    tol = tolerances or getattr(problem, "_hc_tolerances", None) or DEFAULT_TOLERANCES
    pv = problem.pvec(run_values(problem, prep.run, values))
    seeds = _seeds(prep)
    sd = seeds.get(id(problem))
    if sd is None or rematch:
        cand = sd if sd is not None and not isinstance(sd[0], str) else seeds.get("steady", (None, None))[0]
        src = problem if cand is sd else seeds.get("steady", (None, None))[1]
        # a slow model (general integrator) is not run over whole records: steady orbits only
        pred, _ = match_record(problem, pv, prep, seed=cand, seed_problem=src, tolerances=tol, vector=True,
                               smooth=smooth, transient=not getattr(problem, "_hc_slow", False))
        seeds[id(problem)] = pred["orbit"].seed
        if pred["orbit"].kind == "steady":
            seeds["steady"] = (pred["orbit"].seed, problem)
        return pred
    if isinstance(sd[0], str):  # the record's window is not yet steady: the motion from its start
        orbit = record_transient(problem, pv, prep, tolerances=tol)
    else:
        orbit = steady_orbit(problem, pv, sd[0], sd[1], min_periods=4, tolerances=tol, label="seed")
    return predict(problem, pv, prep, orbit, vector=True, smooth=smooth)


def residuals(problem, preps, values, *, rematch=False, budget=None, smooth=None):
    """Normalised residual vector of all prepared runs at SI ``values`` (each channel's residual
    divided by its noise floor and by sqrt(number of channels)); ``smooth``: low-pass the
    residuals (a Gaussian of ``smooth`` x the forcing period, see ``compare.smoothed``)."""
    if budget is not None:
        budget.spend()
    out = []
    for prep in preps:
        pred = run_prediction(problem, prep, values, rematch=rematch,
                              smooth=smooth * prep.period if smooth else None)
        out.append(pred["vector"])
    return np.concatenate(out)


def _n_samples(preps):
    return sum(p.n for p in preps)


def normalised_error(chi2, n_samples):
    """Combined error in noise floors from the chi2 of the normalised residuals of ``n_samples``
    samples: the E of ``compare`` (1 at the noise floor)."""
    return math.sqrt(chi2 / max(n_samples, 1))


def evaluate_error(problem, preps, values, *, rematch=True, budget=None, smooth=None) -> tuple:
    """(E, chi2, n samples, residual vector) of ``problem`` at SI ``values`` on prepared runs."""
    n = _n_samples(preps)
    try:
        r = residuals(problem, preps, values, rematch=rematch, budget=budget, smooth=smooth)
    except HybridContError:
        return math.inf, math.inf, n, None
    chi2 = float(r @ r)
    return normalised_error(chi2, n), chi2, n, r


# --------------------------------------------------------------------------
# least squares
# --------------------------------------------------------------------------
def _spec(problem, effects, free, nominal, library):
    """Names, scales, bounds of the fitted parameters (base: relative to nominal; effects: their
    physical ranges)."""
    m = problem.measurement
    names, scale, lo, hi = [], [], [], []
    for nm in free:
        v = nominal[nm]
        a, b = m.relative_bounds(nm)
        names.append(nm)
        scale.append(v if v != 0 else 1.0)
        lo.append(a if v != 0 else -abs(b - a))
        hi.append(b if v != 0 else abs(b - a))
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


def fit_model(problems: Problems, preps, effects=(), *, start=None, free=None, max_nfev=12, fixed=None,
              progress=None, budget=None, ftol=1e-6, smooth=None) -> FitResult:
    """Fit base parameters ``free`` (default: the measurement's fit parameters) plus all parameters
    of ``effects`` on prepared runs, from ``start`` (SI; defaults: the parameter set of the first
    run and the effects' defaults); ``fixed``: SI values held fixed.  Each run follows the
    attractor matched at the start point."""
    from scipy.optimize import least_squares

    t0 = time.time()
    effects = tuple(effects)
    prob = problems.get(effects)
    lib = problems.library() if effects else {}
    free = fit_parameters(prob) if free is None else tuple(free)
    nominal = run_values(prob, preps[0].run)
    names, scale, lo, hi = _spec(prob, effects, free, nominal, lib)
    start = dict(start or {})
    fixed = dict(fixed or {})
    x0 = np.array([start.get(nm, nominal[nm]) / s for nm, s in zip(names, scale)])
    x0 = np.clip(x0, lo + 1e-9 * (hi - lo), hi - 1e-9 * (hi - lo))
    nsmp = _n_samples(preps)
    cache = {}
    best = [math.inf, x0.copy()]

    def values(x):
        v = dict(fixed)
        v.update({nm: float(xi * s) for nm, xi, s in zip(names, x, scale)})
        return v

    def fun(x, rematch=False):
        key = x.tobytes()
        if key in cache:
            return cache[key]
        try:
            r = residuals(prob, preps, values(x), rematch=rematch, budget=budget, smooth=smooth)
            if not np.all(np.isfinite(r)):
                raise InputError("non-finite residual")
        except HybridContError:
            r = None
        if r is None:
            r = np.full(nsmp * len(preps[0].channels), 1e3)
        c2 = float(r @ r)
        if c2 < best[0]:
            best[0], best[1] = c2, x.copy()
        cache[key] = r
        return r

    cut = False
    sol = None
    try:
        fun(x0, rematch=True)  # match every run to its attractor at the start point
        if names:
            sol = least_squares(fun, x0, bounds=(lo, hi), method="trf", diff_step=1e-3, x_scale=1.0,
                                max_nfev=max_nfev, xtol=1e-6, ftol=ftol)
    except BudgetExhausted:
        cut = True
    x = best[1] if sol is None or best[0] < float(sol.fun @ sol.fun) else sol.x
    r = cache.get(x.tobytes())
    chi2 = float(r @ r) if r is not None else math.inf
    sig = {nm: math.nan for nm in names}
    if sol is not None and not cut:
        try:
            J = sol.jac
            dof = max(1, len(r) - len(names))
            cov = np.linalg.pinv(J.T @ J) * chi2 / dof
            sig = {nm: float(math.sqrt(max(cov[i, i], 0.0)) * s) for i, (nm, s) in enumerate(zip(names, scale))}
        except (np.linalg.LinAlgError, ValueError):
            pass
    span = hi - lo
    at_b = [nm for nm, xi, a, b, w in zip(names, x, lo, hi, span) if xi <= a + 1e-3 * w or xi >= b - 1e-3 * w]
    res = FitResult(effects, names, values(x), sig, normalised_error(chi2, nsmp), chi2, nsmp,
                    len(cache), time.time() - t0, nominal, cut_short=cut, at_bounds=at_b)
    if progress:
        progress(f"fit {'+'.join(effects) or 'base'}: E = {res.E:.3g} x noise floor ({res.nfev} evaluations, "
                 f"{res.seconds:.1f} s{', cut short' if cut else ''})")
    return res


def prepare(runs, problem, skip):
    return [prepare_run(r, problem, skip=skip) for r in runs]


# continuation in smoothing: least squares on residuals low-passed by a Gaussian of these widths
# (fractions of the forcing period; None: the raw residuals), each stage starting where the last
# ended.  Mistimed impacts make the raw error flat far from the optimum (the least squares then
# stop in whatever basin they start in); smoothed, the error falls steadily towards it.  On a
# hidden actuator lag with the base parameters up to 9 % off, the raw fit stopped at E = 20,
# the continued fit reached the truth's basin (E = 2 after 150 evaluations, then 1).
SMOOTHING = (0.3, 0.05, None)
STAGE_NFEV = (6, 6, 10)


def fit_continued(problems, preps, effects, start, *, free=None, smoothing=SMOOTHING, nfev=STAGE_NFEV,
                  budget=None, progress=None, fixed=None) -> FitResult:
    """Least squares continued in the smoothing of the residuals (``SMOOTHING``): each stage starts
    where the last ended; the result's E is that of the raw residuals.  Within ``budget``; a fit
    that spends it ends with the best point of its current stage (and says it was cut short)."""
    v = dict(start)
    stages = []
    f = None
    for sm, n in zip(smoothing, nfev):
        f = fit_model(problems, preps, effects, start=v, free=free, smooth=sm, max_nfev=n, budget=budget,
                      fixed=fixed)
        if math.isfinite(f.E):
            v = f.values
        stages.append((sm, f.E, f.nfev))
        if f.cut_short:
            break
    if smoothing[len(stages) - 1] is not None:  # ended in a smoothed stage: the raw error of its result
        E, chi2, n, _ = evaluate_error(problems.get(tuple(effects)), preps, v, rematch=False)
        f.E, f.chi2, f.values = E, chi2, {**f.values, **v}
    f.stages = stages
    if progress:
        progress(f"fit {'+'.join(effects) or 'base'}: E = {f.E:.3g} x noise floor (stages "
                 + ", ".join(f"{'raw' if sm is None else sm}: {E:.3g}" for sm, E, _ in stages)
                 + f"{', cut short' if f.cut_short else ''})")
    return f


NOISE_FLOOR_E = 1.5  # an error below this many noise floors counts as "at the noise floor"
CYCLE_GAIN = 0.9  # another cycle of the continued fit only while each lowers E by at least 10 %


def fit_cycles(problems, preps, effects, start, *, max_cycles=3, budget=None, progress=None, smoothing=SMOOTHING,
               nfev=STAGE_NFEV) -> FitResult:
    """The continued fit (:func:`fit_continued`) repeated from its own result while the error is
    above the noise floor and each cycle lowers it by at least 10 % (within ``budget``): raw least
    squares stop in a valley's local minimum, and smoothing the residuals again lets the fit move
    along it (a second harmonic of the oscillator's drive hidden with the stiffness 10 % off: one
    cycle E = 3.5, two 2.2)."""
    f = fit_continued(problems, preps, effects, start, budget=budget, smoothing=smoothing, nfev=nfev,
                      progress=progress)
    cycles = 1
    while f.E > NOISE_FLOOR_E and cycles < max_cycles and not f.cut_short:
        g = fit_continued(problems, preps, effects, f.values, budget=budget, progress=progress)
        cycles += 1
        better = g.E < CYCLE_GAIN * f.E
        if g.E < f.E:
            g.stages = f.stages + g.stages
            f = g
        if not better:
            break
    f.note = f"{cycles} cycle(s) of the continued fit"
    return f


BASE_SCAN = (0.92, 1.0, 1.08)  # coarse scan factors on the first two fit parameters


def fit_base(problems, preps, *, progress=None, budget=None, **_) -> FitResult:
    """Base fit robust to perturbed parameters: a coarse scan of the first two fit parameters
    around the nominal set on the most smoothed residuals, then the fit continued in smoothing
    from the best scan point."""
    base = problems.base
    free = fit_parameters(base)
    nominal = run_values(base, preps[0].run)
    pts = [{}]
    for nm in free[:2]:
        pts = [{**p, nm: nominal[nm] * f} for p in pts for f in BASE_SCAN]
    best = None
    for i, st in enumerate(pts):
        E = evaluate_error(base, preps, st, smooth=SMOOTHING[0], budget=budget, rematch=i == 0)[0]
        if best is None or E < best[0]:
            best = (E, st)
    if progress and free:
        progress("base scan: best start " + ", ".join(f"{k}={v:.4g}" for k, v in best[1].items())
                 + f" (E = {best[0]:.3g}, smoothed)")
    return fit_cycles(problems, preps, (), {**{k: nominal[k] for k in free}, **best[1]}, budget=budget,
                      progress=progress)


# looser tolerances of the general integrator for fits of non-affine candidates (rtol, atol, steady_tol)
FIT_TOLERANCES_NONAFFINE = (1e-5, 1e-7, 1e-5)
# scan of a one-parameter effect (fractions of its range; both signs for two-sided ranges):
# the fit's basin around the true value is narrow (impacts move with the effect parameter), so
# the scan is dense; each point costs one evaluation of the training runs
EFFECT_SCAN_DENSE = (0.05, 0.15, 0.3, 0.45, 0.6, 0.75, 0.9)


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


def scan_starts(problems, preps, effects, base_starts, *, budget=None, smooth=SMOOTHING[0], dense=True):
    """The best (smoothed E, start) of the new effect's scan (the last of ``effects``) from each
    base start; the better first."""
    lib = problems.library()
    eff = lib[effects[-1]]
    prob = problems.get(tuple(effects))
    n = ("dense" if len(eff.parameter_names) == 1 else 3) if dense else 2
    bests = []
    for bv in base_starts:
        best = None
        for st in _effect_starts(eff, n=n):
            # seeded (the attractor matched at the scan's first point): a rematch costs several starts
            E = evaluate_error(prob, preps, {**bv, **st}, budget=budget, smooth=smooth, rematch=False)[0]
            if best is None or E < best[0]:
                best = (E, {**bv, **st})
        bests.append(best)
    return sorted(bests, key=lambda b: b[0])


def fit_effect(problems, preps, effects, base: FitResult, *, max_nfev=8, progress=None, budget=None,
               starts_of_base=None) -> FitResult:
    """Fit base + ``effects`` (the last one new): the new effect's parameters are scanned over their
    ranges from each base start (``starts_of_base``, default the base fit) on smoothed residuals,
    and the fit is continued in smoothing (:func:`fit_continued`) from the best scan point."""
    lib = problems.library()
    eff = lib[effects[-1]]
    prob = problems.get(tuple(effects))
    if not eff.affine and base_affine(problems):
        prob._hc_tolerances = FIT_TOLERANCES_NONAFFINE
        prob._hc_slow = True
    bests = scan_starts(problems, preps, effects, starts_of_base or [dict(base.values)], budget=budget)
    nfev = tuple(max(n, max_nfev) if i == len(STAGE_NFEV) - 1 else n for i, n in enumerate(STAGE_NFEV))
    return fit_continued(problems, preps, tuple(effects), bests[0][1], budget=budget, progress=progress, nfev=nfev)


def base_affine(problems):
    sys_ = problems.base.system
    return all(sys_.is_affine(md) for md in sys_.mode_names)


# --------------------------------------------------------------------------
# fit command helpers
# --------------------------------------------------------------------------
def fit_sequence(problem_path, runs, effects, *, skip=0.4, max_nfev=15, progress=None) -> list:
    """Error at the nominal parameters, after fitting the base model, then after adding each effect in turn."""
    limit_blas_threads(1)
    problems = Problems(problem_path)
    lib = problems.library() if effects else {}
    for nm in effects:
        if nm not in lib:
            raise InputError(f"unknown effect '{nm}'; known effects: {', '.join(lib)}")
    preps = prepare(runs, problems.base, skip)
    steps = [{"label": "nominal", "E": evaluate_error(problems.base, preps, {})[0], "effects": [], "parameters": {}}]
    f = fit_base(problems, preps, max_nfev=max_nfev, progress=progress)
    steps.append({"label": "base fit", "E": f.E, "effects": [], "parameters": f.values, "uncertainty": f.sigma,
                  "fit": f})
    cur = []
    for nm in effects:
        cur.append(nm)
        f = fit_effect(problems, preps, tuple(cur), f, max_nfev=max_nfev, progress=progress)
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
    from ..io.outputs import write_text_atomic

    write_text_atomic(path, "\n".join(lines) + "\n")  # the old file stays until the new one is whole
    return path


def problem_with_file(problem_path, prob, param_file):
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
