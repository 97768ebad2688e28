"""Model against measurement (``hybridcont compare``).

Everything rig-specific comes from the problem's measurement model
(:class:`hybridcont.model.measurement.Measurement`): the channels, the drive channel, the
operating classes, the impacts and the hint groups.

**Data side** (:func:`prepare_run`): the phase origin of the record (the time of a Poincare
section of the model) comes from the drive channel: a discrete drive is aligned by its
edges (the interval of origins consistent with every sampled edge), a continuous one by
least squares; without a drive channel the model's phase is searched over a whole period.
The steady window is the last ``1 - skip`` of the record in whole (an even number of)
forcing periods.  The noise floor of each channel is the robust spread of its samples
about the mean cycle (the window folded on k forcing periods, k = 1 or 2 chosen from the
data; channels that drift are detrended first).

**Model side** (:func:`predict`): a steady orbit of the model is evaluated at every sample
of the window, at the best phase within the drive's uncertainty.  Where attractors
coexist the model is simulated from several starts (:mod:`hybridcont.measure.attractors`)
and every distinct attractor is compared; the one closest to the record is the one the
rig is on, and the report says whether the model reaches it from the record's own start.

**Errors**: per channel the rms residual (after removing the sensor's offset and drift as
declared), per rate channel the measured and modelled average rate, the impact timing, and
``E = sqrt(mean_samples(sum_channels (r_c / sigma_c)^2) / n_channels)``, the combined error
in units of the noise floor (1 when the model explains the data to the noise).

**Where it fails**: the normalised squared residual of each sample is attributed to the
model's operating classes at that sample (declared from the mode tags), to bins of a
declared coordinate and to the window after a drive edge; the table gives the residual
share against the time share of each class.  Around declared impacts the model is shifted
in time (:func:`timing_split`); what the shift removes is a timing error made before the
contact.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError
from .attractors import DEFAULT_TOLERANCES, carry_seed, find_attractors, record_starts, record_transient, steady_orbit
from .readout import ChannelTable, DenseOrbit, readout

__all__ = ["PreparedRun", "prepare_run", "predict", "run_errors", "compare_runs", "plot_comparison",
           "residual_table", "limit_blas_threads", "drive_edges", "run_values", "forcing_period_s",
           "match_record", "hint_concentrations"]


# --------------------------------------------------------------------------
# run values and periods
# --------------------------------------------------------------------------
def run_values(problem, run, overrides=None) -> dict:
    """SI parameter values of ``run``: the run's parameter set, the ``overrides`` (e.g. fitted
    values) and the run's conditions (which always win)."""
    return problem.parameter_values(run.set_name, {**(overrides or {}), **run.conditions})


def forcing_period_s(problem, pv) -> float:
    """The forcing period of the model at ``pv`` in seconds."""
    return float(problem.system.period_function()(pv)) * problem.seconds(pv)


@dataclass
class PreparedRun:
    """Data-side preparation of a run: the steady window ``t`` (record time) and its channel
    samples ``data``, the phase origin ``t_on`` (record time of a Poincare section of the model,
    uncertain by +-``half``), the forcing ``period`` (s), the number of periods ``n_periods``
    in the window, the data's period ``k``, the noise floor ``sigma`` per channel, the average
    ``rates`` of rate channels, and ``u0``, the drive phase (s) at the record's first sample."""

    run: object
    period: float
    t: np.ndarray
    data: dict
    t_on: float
    half: float
    n_periods: int
    k: int
    sigma: dict
    rates: dict
    u0: float | None
    channels: list
    extra: dict = field(default_factory=dict)

    @property
    def n(self) -> int:
        return len(self.t)


def drive_edges(signal, params, period, n=4096):
    """Edges of a discrete drive signal over one period: [(phase s, +1 rising / -1 falling)]."""
    u = np.arange(n) * (period / n)
    v = np.asarray(signal(u, params), float)
    out = []
    for i in range(n):
        a, b = v[i - 1], v[i]  # i = 0: the wrap-around from the period's end
        if a == b:
            continue
        lo = u[i - 1] - (period if i == 0 else 0.0)
        hi = u[i]
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            vm = float(np.asarray(signal(np.array([mid % period]), params), float)[0])
            if vm == a:
                lo = mid
            else:
                hi = mid
        out.append((hi % period, 1.0 if b > a else -1.0))
    return out


def _edge_phase(t, x, edges, period, fs):
    """Phase origin from a discrete drive channel: the interval of origins consistent with every
    sampled edge (an edge lies between its two samples).  Returns (t_on, half_width)."""
    d = np.diff(x)
    idx = np.nonzero(d != 0)[0]
    if idx.size == 0 or not edges:
        raise InputError("the drive signal has no edge in the record")
    dirs = np.sign(d[idx])
    best = None
    i0 = idx[0]
    for ue, se in edges:
        if se != dirs[0]:
            continue
        ref = t[i0 + 1] - ue
        lo, hi = -math.inf, math.inf
        for i, s in zip(idx, dirs):
            a, b = t[i], t[i + 1]
            cand = None
            for ue2, se2 in edges:
                if se2 != s:
                    continue
                j = np.round((b - ue2 - ref) / period)
                ca, cb = a - ue2 - j * period, b - ue2 - j * period
                dist = abs(0.5 * (ca + cb) - ref)
                if cand is None or dist < cand[0]:
                    cand = (dist, ca, cb)
            lo, hi = max(lo, cand[1]), min(hi, cand[2])
        gap = lo - hi
        if best is None or gap < best[0]:
            best = (gap, lo, hi, ref)
    gap, lo, hi, ref = best
    if gap <= 0:
        return 0.5 * (lo + hi), 0.5 * (hi - lo)
    # inconsistent edges (jitter, a period slightly off): the mean of the edge estimates
    est = []
    for i, s in zip(idx, dirs):
        for ue2, se2 in edges:
            if se2 == s:
                e = t[i + 1] - 0.5 / fs - ue2
                est.append((e - ref + 0.5 * period) % period - 0.5 * period)
                break
    return ref + float(np.mean(est)), 0.5 / fs


def _lsq_phase(t, x, signal, params, period, fs):
    """Phase origin from a continuous drive channel: least squares of x ~ a + b signal(t - t_on)."""
    x0 = x - x.mean()

    def cost(t_on):  # the gain must be positive (a sinusoid half a period off fits with a negative one)
        s = np.asarray(signal(np.mod(t - t_on, period), params), float)
        A = np.column_stack([np.ones_like(s), s])
        c, *_ = np.linalg.lstsq(A, x, rcond=None)
        if c[1] <= 0:
            return float(x0 @ x0), c[1]
        r = x - A @ c
        return float(r @ r), c[1]

    grid = t[0] + np.arange(64) * period / 64
    costs = [cost(g)[0] for g in grid]
    i = int(np.argmin(costs))
    a, b = grid[i] - period / 64, grid[i] + period / 64
    gr = (math.sqrt(5) - 1) / 2
    c1, c2 = b - gr * (b - a), a + gr * (b - a)
    f1, f2 = cost(c1)[0], cost(c2)[0]
    for _ in range(60):
        if f1 < f2:
            b, c2, f2 = c2, c1, f1
            c1 = b - gr * (b - a)
            f1 = cost(c1)[0]
        else:
            a, c1, f1 = c1, c2, f2
            c2 = a + gr * (b - a)
            f2 = cost(c2)[0]
    t_on = 0.5 * (a + b)
    if cost(t_on)[1] < 0:
        raise InputError("the drive channel is inverted against the model's drive signal; check its sign")
    return t_on, 0.5 / fs


def _fold_sigma(t, x, t0, P, fs):
    """Robust noise level of x about its mean cycle of period P: the samples sorted by their
    phase (folded at t0), each compared with the line through its two phase neighbours (from
    other periods, so the cycle's own slope and curvature hardly enter); the median absolute
    deviation, scaled for the neighbours' own noise, is robust to the jumps of the cycle."""
    ph = (t - t0) % P
    if len(x) < 10:
        return float(np.std(x))
    o = np.argsort(ph, kind="stable")
    p, v = ph[o], x[o]
    dp = p[2:] - p[:-2]
    w = np.where(dp > 0, (p[1:-1] - p[:-2]) / np.where(dp > 0, dp, 1.0), 0.5)
    r = v[1:-1] - (v[:-2] + w * (v[2:] - v[:-2]))
    scale = np.sqrt(1.0 + (1.0 - w) ** 2 + w ** 2)
    return float(1.4826 * np.median(np.abs(r) / scale))


def prepare_run(run, problem, *, skip: float = 0.4) -> PreparedRun:
    """Data-side preparation (see the module docstring)."""
    if not 0 <= skip < 0.9:
        raise InputError(f"skip must lie in [0, 0.9) (got {skip})")
    m = problem.measurement
    vals = run_values(problem, run)
    pv = problem.pvec(vals)
    P = forcing_period_s(problem, pv)
    fs = run.sampling_hz
    drv = m.drive
    if drv is not None:
        x = run.channels[drv.channel]
        if m.channel(drv.channel).levels is not None:
            t_on, half = _edge_phase(run.t, x, drive_edges(drv.signal, vals, P), P, fs)
        else:
            t_on, half = _lsq_phase(run.t, x, drv.signal, vals, P, fs)
        u0 = float((run.t[0] - t_on) % P)
    else:
        t_on, half, u0 = float(run.t[0]), 0.5 * P, None
    t_a = run.t[0] + skip * run.duration
    n0 = math.ceil((t_a - t_on) / P)
    n_tot = math.floor((run.t[-1] - t_on) / P) - n0
    n_tot -= n_tot % 2  # an even number of periods (period-2 responses)
    if n_tot < 4:
        raise InputError(f"{run.source}: the steady part of the record holds {max(n_tot, 0)} forcing periods; "
                         f"record at least {int(math.ceil(4 / (1 - skip)))} periods (period {P:.4g} s)")
    w0 = t_on + n0 * P
    w1 = w0 + n_tot * P
    sel = (run.t >= w0) & (run.t < w1)
    t = run.t[sel]
    chans = m.error_channels
    data = {c.name: run.channels[c.name][sel] for c in chans}
    A = np.column_stack([np.ones_like(t), t - w0])
    rates, detr = {}, {}
    for c in chans:
        x = data[c.name]
        if c.rate or c.removes_trend:
            coef = np.linalg.lstsq(A, x, rcond=None)[0]
            if c.rate:
                rates[c.name] = float(coef[1])
            detr[c.name] = x - A @ coef
        else:
            detr[c.name] = x
    best = None
    for k in (1, 2):
        sig = {c.name: _fold_sigma(t, detr[c.name], w0, k * P, fs) for c in chans}
        if best is None:
            best = (k, sig)
        elif sum(sig[c] / max(best[1][c], 1e-300) for c in sig) < 0.8 * len(sig):
            best = (k, sig)
    k, sig = best
    sig = {c: max(s, 1e-12 * max(1.0, float(np.max(np.abs(data[c]))))) for c, s in sig.items()}
    return PreparedRun(run, P, t, data, w0, half, n_tot, k, sig, rates, u0, [c.name for c in chans],
                       extra={"values": vals})


# --------------------------------------------------------------------------
# model side: a steady orbit at the record's samples
# --------------------------------------------------------------------------
def _remove(r, c, A):
    if c.removes_trend:
        return r - A @ np.linalg.lstsq(A, r, rcond=None)[0]
    if c.removes_offset:
        return r - r.mean()
    return r


def dense_orbit(problem, pv, orbit, fs):
    """The orbit's :class:`DenseOrbit` for records sampled at ``fs`` (nodes 4 per sample interval
    or finer; cached on the orbit)."""
    h = 0.25 / fs / orbit.sec
    d = getattr(orbit, "_dense", None)
    if d is None or d[0] != h:
        orbit._dense = (h, DenseOrbit(problem, pv, orbit.sub, orbit.segments, h))
    return orbit._dense[1]


class _Evaluator:
    """Model channels of one orbit at the samples of one prepared run, for phase shifts."""

    def __init__(self, problem, pv, prep, orbit, extra_sources=()):
        self.problem, self.pv, self.prep, self.orbit = problem, pv, prep, orbit
        m = problem.measurement
        self.chans = [m.channel(c) for c in prep.channels]
        self.sources = [c.model_source for c in self.chans]
        self.ro = readout(problem, self.sources + list(extra_sources))
        self.w = np.array([1.0 / prep.sigma[c.name] for c in self.chans])
        self.A = np.column_stack([np.ones(prep.n), prep.t - prep.t[0]])
        mask = np.asarray(problem.system.periodic_mask, bool)
        dz = orbit.z_end - orbit.z_start
        dz[mask] = 0.0
        self.dz = dz if np.any(dz != 0) and orbit.kind == "steady" else None
        self.T = prep.period
        self.P = orbit.k * prep.period
        self.sec = orbit.sec
        self.dense = dense_orbit(problem, pv, orbit, prep.run.sampling_hz)
        tab = ChannelTable(self.dense, self.ro, pv, self.sources, self.dz)
        self.table = tab if tab.ok else None

    def tau_of(self, t, j, delta):
        """Model times (and drift cycles) of record times ``t`` at orbit shift ``j`` (forcing
        periods) and phase correction ``delta`` (s).  A steady orbit is folded on its period; a
        transient runs from the record's start (model time 0 at record time ``t_rec0``)."""
        if self.orbit.kind == "transient":
            return (t - self.orbit.t_rec0 - delta) / self.sec, np.zeros(len(t))
        u = t - self.prep.t_on - delta - j * self.T
        cyc = np.floor(u / self.P)
        return self.orbit.t_start + (u - cyc * self.P) / self.sec, cyc

    def taus(self, j, delta):
        return self.tau_of(self.prep.t, j, delta)

    def record_times(self, tau, j, delta):
        """Record times (within the window) of model time ``tau`` of the orbit (every period for a
        steady orbit)."""
        if self.orbit.kind == "transient":
            return np.array([self.orbit.t_rec0 + delta + tau * self.sec])
        ph = (tau - self.orbit.t_start) * self.sec
        base = self.prep.t_on + delta + j * self.T + ph
        c = np.arange(-1, int(self.prep.n_periods // self.orbit.k) + 2)
        return base + c * self.P

    def signals(self, tau, cyc, names=None):
        if self.table is not None and (names is None or list(names) == self.sources):
            vals, j = self.table.values(tau, cyc)
            return vals, self.dense.modes[j], None
        Z, j = self.dense.states_index(tau)
        if self.dz is not None:
            Z = Z + cyc[:, None] * self.dz[None, :]
        return self.ro.at_index(self.pv, Z, j, self.dense.modes, names or self.sources), self.dense.modes[j], Z

    def residuals(self, vals, sl=slice(None)):
        """Residual per channel (offset/trend removed as declared) of model values ``vals``."""
        A = self.A
        out = []
        for c, src in zip(self.chans, self.sources):
            r = vals[src][sl] - self.prep.data[c.name]
            out.append(_remove(r, c, A))
        return out

    def _q(self, rs):
        return float(sum(np.sum((r * w) ** 2) for r, w in zip(rs, self.w)))

    def cost_many(self, shifts):
        """(q, residuals) for each (j, delta) of ``shifts``, from one sampling."""
        n = self.prep.n
        taus, cycs = zip(*(self.taus(j, d) for j, d in shifts))
        vals, _, _ = self.signals(np.concatenate(taus), np.concatenate(cycs))
        out = []
        for i in range(len(shifts)):
            rs = self.residuals(vals, slice(i * n, (i + 1) * n))
            out.append((self._q(rs), rs))
        return out

    def refine(self, j, delta, half, iters=3, eps=1e-6):
        """Gauss-Newton on the phase within [-half, half] (finite-difference derivative);
        returns (q, delta, residuals) of the best phase met."""
        n = self.prep.n
        best = None
        for _ in range(iters + 2):
            ta, ca = self.taus(j, delta)
            tb, cb = self.taus(j, delta + eps)
            vals, _, _ = self.signals(np.concatenate([ta, tb]), np.concatenate([ca, cb]))
            r0 = self.residuals(vals, slice(0, n))
            r1 = self.residuals(vals, slice(n, 2 * n))
            q = self._q(r0)
            if best is not None and q >= best[0]:
                delta = 0.5 * (delta + best[1])
                if abs(delta - best[1]) < 1e-9:
                    break
                continue
            best = (q, delta, r0)
            num = sum(np.sum(a * (b - a) / eps) * w * w for a, b, w in zip(r0, r1, self.w))
            den = sum(np.sum(((b - a) / eps) ** 2) * w * w for a, b, w in zip(r0, r1, self.w))
            if den <= 0:
                break
            new = float(np.clip(delta - num / den, -half, half)) if half > 0 else delta
            if abs(new - delta) < 1e-9:
                break
            delta = new
        return best

    def align(self, refine=True):
        """Best (q, j, delta, residuals): a grid over the phase uncertainty, then Gauss-Newton
        (``refine``; smoothed residuals do not need it)."""
        half = self.prep.half
        k = self.orbit.k if self.orbit.kind == "steady" else 1
        if half > 1e-7:
            ng = 9 if half < 0.05 * self.T else max(9, int(math.ceil(4 * half * self.prep.run.sampling_hz)))
            grid = np.linspace(-half, half, ng)
            shifts = [(j, d) for j in range(k) for d in grid]
            cs = self.cost_many(shifts)
            qs = [c[0] for c in cs]
            if not refine:
                i = int(np.argmin(qs))
                return qs[i], shifts[i][0], shifts[i][1], cs[i][1]
            order = np.argsort(qs)[:2]
            cands = [self.refine(shifts[i][0], shifts[i][1], half) + (shifts[i][0],) for i in order]
            q, d, rs, j = min(cands, key=lambda c: c[0])
        else:
            cs = self.cost_many([(j, 0.0) for j in range(k)])
            j = int(np.argmin([c[0] for c in cs]))
            (q, rs), d = cs[j], 0.0
        return q, j, d, rs

    def detail(self, j, delta, extra=()):
        tau, cyc = self.taus(j, delta)
        vals, modes, Z = self.signals(tau, cyc, self.sources + list(extra))
        rs = self.residuals(vals)
        return vals, rs, modes, tau


def smoothed(r, width):
    """Residual ``r`` low-pass filtered by a Gaussian of ``width`` samples (standard deviation) and
    rescaled so that white noise keeps its level: E of smoothed residuals is 1 at the noise
    floor too.  Mistimed impacts and other narrow features stop dominating; the slow part of
    the error (drift, phase of the motion) remains."""
    from scipy.ndimage import gaussian_filter1d

    if not width or width <= 0:
        return r
    return gaussian_filter1d(r, width, mode="nearest") * math.sqrt(2.0 * math.sqrt(math.pi) * width)


def predict(problem, pv, prep, orbit, *, detail=False, vector=False, smooth=None) -> dict:
    """The steady ``orbit`` of the model at ``pv`` evaluated at the prepared run's samples, at the
    best phase: ``q`` (sum of squared normalised residuals), ``E``; with ``vector`` the residual
    vector (each channel divided by its noise floor and by sqrt(number of channels)); with
    ``detail`` the model channels, residuals, modes and coordinates at the samples."""
    m = problem.measurement
    extra = list(m.bins) if detail else []
    ev = _Evaluator(problem, pv, prep, orbit, extra)
    q, j, d, rs = ev.align(refine=not (smooth and vector and not detail))
    nc = len(ev.chans)
    E = math.sqrt(q / (prep.n * nc))
    out = {"q": q, "E": E, "shift": j, "delta": d, "k": orbit.k, "orbit": orbit}
    rc = [c for c in ev.chans if c.rate]
    if rc and orbit.kind == "steady":
        ends = ev.ro.at(pv, np.vstack([orbit.z_start, orbit.z_end]), [orbit.seed[1]] * 2,
                        [c.model_source for c in rc])
        out["rates"] = {c.name: float(ends[c.model_source][1] - ends[c.model_source][0]) / orbit.period_s
                        for c in rc}
    elif rc:  # a transient: the slope of the model channel over the window
        vals, _, _ = ev.signals(*ev.taus(j, d))
        out["rates"] = {c.name: float(np.polyfit(prep.t, vals[c.model_source], 1)[0]) for c in rc}
    else:
        out["rates"] = {}
    if vector:
        sw = smooth * prep.run.sampling_hz if smooth else None
        out["vector"] = np.concatenate([smoothed(r, sw) * (w / math.sqrt(nc)) for r, w in zip(rs, ev.w)])
    if detail:
        vals, rs, modes, tau = ev.detail(j, d, extra)
        out.update(model={c.name: vals[c.model_source] for c in ev.chans}, res={c.name: r for c, r in zip(ev.chans, rs)},
                   modes=modes, tau=tau, coords={b: vals[b] for b in extra}, evaluator=ev)
        events = set(m.impacts.events) if m.impacts is not None else set()
        segs = orbit.steady.segments if orbit.kind == "steady" else orbit.sub.segments
        imp = [(sg.t1, sg.exit) for sg in segs if sg.exit in events]
        lo, hi = prep.t[0] - 0.5 * prep.period, prep.t[-1] + 0.5 * prep.period
        out["impacts"] = [(float(tr), ex) for tau, ex in imp for tr in ev.record_times(tau, j, d) if lo <= tr <= hi]
        out["impacts_per_period"] = len(imp) / orbit.k if orbit.kind == "steady" else (
            len(out["impacts"]) / max(1, prep.n_periods))
    return out


TRANSIENT_PREFERENCE = 0.98  # the motion from the record's start is used when it fits this much better


def match_record(problem, pv, prep, *, phases=0, seed=None, seed_problem=None, tolerances=None, detail=False,
                 vector=False, transient=True, smooth=None):
    """The model's attractors reached from the record's starts (:func:`attractors.record_starts`)
    and, with ``transient``, the model's motion from the record's own start over the record, each
    compared with the record.  Returns (best prediction, info): info lists the candidates, the one
    closest to the record (``matched``) and the attractor reached from the record's start
    (``from_record_start``).  The motion from the start is chosen only when it fits clearly
    better than every steady orbit (the window is not yet steady)."""
    sd = carry_seed(problem, seed, seed_problem or problem) if seed is not None and seed[0] is not None \
        and not isinstance(seed[0], str) else None
    starts = record_starts(problem, pv, prep, phases=phases, seed=sd)
    if sd is not None and not transient:  # a slow model follows the seed alone (no transients from rest)
        starts = starts[:1]
    atts = find_attractors(problem, pv, starts, tolerances=tolerances)
    preds = [predict(problem, pv, prep, a, detail=detail, vector=vector, smooth=smooth) for a in atts]
    if transient:
        try:
            tr = record_transient(problem, pv, prep, tolerances=tolerances)
        except InputError:
            tr = None
        if tr is not None:
            atts.append(tr)
            preds.append(predict(problem, pv, prep, tr, detail=detail, vector=vector, smooth=smooth))
    if not atts:
        raise InputError(f"{prep.run.source}: the model reached no steady state from any start; check the parameters")
    steady = [j for j, a in enumerate(atts) if a.kind == "steady"]
    i = min(steady, key=lambda j: preds[j]["q"]) if steady else len(atts) - 1
    if atts[-1].kind == "transient" and (not steady or preds[-1]["q"] < TRANSIENT_PREFERENCE * preds[i]["q"]):
        i = len(atts) - 1
    i_rec = next((j for j, a in enumerate(atts) if "record start" in a.reached_from), None)
    if i_rec is None:
        i_rec = next((j for j, a in enumerate(atts) if "default start" in a.reached_from), i)
    info = {"n_found": len(steady), "matched": i, "from_record_start": i_rec,
            "attractors": [{"k": a.k, "E": p["E"], "reached_from": list(a.reached_from), "steady": bool(a.reached),
                            "kind": a.kind, "rates": {problem.measurement.channel(c).rate: v for c, v in p["rates"].items()}}
                           for a, p in zip(atts, preds)]}
    return preds[i], info


def attractor_note(info, E_floor=1.5) -> str:
    """The report's sentence on the attractor the record is on."""
    a = info["attractors"]
    i, ir = info["matched"], info["from_record_start"]
    best = a[i]
    n = info["n_found"]
    if best["kind"] == "transient":
        s = (f"the record is not yet steady: the model's motion from the record's start (at rest) explains it "
             f"best (E = {best['E']:.3g}; the attractor it goes to: E = {a[ir]['E']:.3g})")
        if best["E"] > E_floor * 2:
            s = (f"the model has no attractor that matches the record, nor does its motion from the record's start "
                 f"(best E = {best['E']:.3g}, {n} attractors found)")
        return s
    lab = (best["reached_from"] or ["?"])[0]
    if i == ir:
        s = f"the model reaches the attractor closest to the record from the record's start ({n} found)"
    else:
        s = (f"the model has the attractor closest to the record (E = {best['E']:.3g}, reached from the {lab}) but "
             f"reaches another from the record's start (E = {a[ir]['E']:.3g}); {n} attractors found")
    if best["E"] > E_floor * 2:
        s = (f"the model has no attractor that matches the record: the closest of {n} found has "
             f"E = {best['E']:.3g}" + ("" if i == ir else f" (reached from the {lab}, not from the record's start)"))
    return s


# --------------------------------------------------------------------------
# errors, classes, impacts
# --------------------------------------------------------------------------
def _impact_timing(prep, pred, problem):
    """Mean |shift| (s) between model impacts and the measured extremes of the impact channel."""
    im = problem.measurement.impacts
    if im is None or not pred["impacts"] or im.channel not in prep.data:
        return None
    fs = prep.run.sampling_hz
    win = im.window[1]
    ev = pred["evaluator"]
    src = problem.measurement.channel(im.channel).model_source
    data = prep.data[im.channel]
    shifts = []
    for tc0, kind in pred["impacts"]:
        sgn = float(im.sign.get(kind, 1.0))
        tt = tc0 + np.linspace(0, im.max_shift, 101)
        vals, _, _ = ev.signals(*ev.tau_of(tt, pred["shift"], pred["delta"]), [src])
        tc = tt[int(np.argmax(sgn * vals[src]))]
        sel = np.abs(prep.t - tc) <= win
        if sel.sum() < 3:
            continue
        a = sgn * data[sel]
        i = int(np.argmax(a))
        tm = prep.t[sel][i]
        if 0 < i < len(a) - 1:
            den = a[i - 1] - 2 * a[i] + a[i + 1]
            if den < 0:
                tm += 0.5 * (a[i - 1] - a[i + 1]) / den / fs
        shifts.append(tm - tc)
    if not shifts:
        return None
    return float(np.mean(np.abs(shifts)))


def _classes(prep, pred, problem):
    """Boolean sample masks of the operating classes (declared from mode tags), and
    ``after_switch`` (the window after each edge of a discrete drive)."""
    m = problem.measurement
    defs = m.class_definitions(problem)
    modes = pred["modes"]
    uniq = {md: problem.tags(md) for md in set(modes.tolist())}
    cls = {c: np.zeros(len(modes), bool) for c in defs}
    for md, tg in uniq.items():
        sel = modes == md
        for c, req in defs.items():
            if all(tg.get(k) == v for k, v in req.items()):
                cls[c] |= sel
    drv = m.drive
    if drv is not None and drv.switch_window > 0 and m.channel(drv.channel).levels is not None:
        vals = prep.extra["values"]
        ph = (prep.t - prep.t_on) % prep.period
        after = np.zeros(len(ph), bool)
        for ue, _ in drive_edges(drv.signal, vals, prep.period):
            after |= ((ph - ue) % prep.period) < drv.switch_window
        cls["after_switch"] = after
    return cls


def _norm_q(prep, pred, channels=None):
    """Per-sample squared normalised residual averaged over ``channels`` (default: all)."""
    names = channels or prep.channels
    return sum((pred["res"][c] / prep.sigma[c]) ** 2 for c in names) / len(prep.channels)


def timing_split(prep, pred, cls, q, problem):
    """Split the per-sample residual ``q`` of the impact channel into a local part and the part
    explained by shifting the model in time around each impact (a mistimed impact: the error
    that made it arrive early or late was made before the contact).

    Returns (q_local, window mask, per-event shifts in s)."""
    im = problem.measurement.impacts
    n = len(q)
    if im is None:
        return q.copy(), np.zeros(n, bool), []
    contact = np.zeros(n, bool)
    for c in im.classes:
        contact |= cls[c]
    if not im.classes:  # instantaneous impacts: the samples nearest to each impact
        fs = prep.run.sampling_hz
        idx = np.round((np.array([tc for tc, _ in pred["impacts"]]) - prep.t[0]) * fs).astype(int)
        idx = idx[(idx >= 0) & (idx < n)]
        contact[idx] = True
    if not contact.any():
        return q.copy(), np.zeros(n, bool), []
    fs = prep.run.sampling_hz
    nb, na = int(round(im.window[0] * fs)), int(round(im.window[1] * fs))
    d = np.diff(contact.astype(int))
    s0 = list(np.nonzero(d > 0)[0] + 1)
    s1 = list(np.nonzero(d < 0)[0] + 1)
    if contact[0]:
        s0.insert(0, 0)
    if contact[-1]:
        s1.append(n)
    wins = []
    for a, b in zip(s0, s1):
        a, b = max(0, a - nb), min(n, b + na)
        if wins and a <= wins[-1][1]:
            wins[-1][1] = b
        else:
            wins.append([a, b])
    shifts = np.arange(-im.max_shift, im.max_shift + 1e-12, im.step)
    idx = np.concatenate([np.arange(a, b) for a, b in wins])
    ev = pred["evaluator"]
    src = problem.measurement.channel(im.channel).model_source
    tq = (prep.t[idx][None, :] + shifts[:, None]).ravel()
    vals, _, _ = ev.signals(*ev.tau_of(tq, pred["shift"], pred["delta"]), [src])
    am_s = vals[src].reshape(len(shifts), len(idx))
    ra = pred["res"][im.channel][idx][None, :] + am_s - pred["model"][im.channel][idx][None, :]
    qs = (ra / prep.sigma[im.channel]) ** 2 / len(prep.channels)
    q_local = q.copy()
    mask = np.zeros(n, bool)
    out_shifts = []
    pos = 0
    explains = 0.25
    for a, b in wins:
        mm = b - a
        tot = qs[:, pos:pos + mm].sum(axis=1)
        j = int(np.argmin(tot))
        # a timing error only when the shifted model explains most of the window's residual
        # (a shape error - other contact physics - is reduced by a shift too, but not removed)
        if tot[j] <= explains * q[a:b].sum() and 0 < j < len(shifts) - 1:
            q_local[a:b] = qs[j, pos:pos + mm]
            out_shifts.append(float(shifts[j]))
        mask[a:b] = True
        pos += mm
    return q_local, mask, out_shifts


def _bin_name(coord, lo, hi, problem):
    from ..model.units import from_si

    u = problem.coordinates[coord].shown_unit

    def f(x):
        return f"{from_si(x, u):g}" if u else f"{x:g}"
    if lo <= 0:
        return f"|{coord}|<{f(hi)}{u}"
    if math.isinf(hi):
        return f"|{coord}|>{f(lo)}{u}"
    return f"|{coord}| {f(lo)}-{f(hi)}{u}"


def residual_table(prep, pred, problem) -> dict:
    """Residual share and time share of each operating class and coordinate bin.

    ``residual_share``: share of the residual; ``local_share``: share of the impact channel's
    residual left after the impact-timing part is removed (:func:`timing_split`; all channels
    when no impacts are declared); the entry ``impact_timing`` holds the share of that residual
    explained by mistimed impacts (its time share: the samples around contacts) and the mean
    |shift|."""
    m = problem.measurement
    q = _norm_q(prep, pred)
    tot = float(np.sum(q)) or 1.0
    n = len(q)
    cls = _classes(prep, pred, problem)
    im = m.impacts
    qa = _norm_q(prep, pred, [im.channel]) if im is not None and im.channel in prep.data else q
    q_local, win, shifts = timing_split(prep, pred, cls, qa, problem)
    ltot = float(np.sum(q_local)) or 1.0
    out = {}
    for c, sel in cls.items():
        out[c] = {"residual_share": float(np.sum(q[sel]) / tot), "time_share": float(np.sum(sel) / n),
                  "local_share": float(np.sum(q_local[sel]) / ltot)}
    for coord, edges in m.bins.items():
        v = np.abs(pred["coords"][coord])
        for lo, hi in zip(edges[:-1], edges[1:]):
            sel = (v >= lo) & (v < hi)
            out[_bin_name(coord, lo, hi, problem)] = {"residual_share": float(np.sum(q[sel]) / tot),
                                                      "time_share": float(np.sum(sel) / n),
                                                      "local_share": float(np.sum(q_local[sel]) / ltot)}
    if im is not None:
        atot = float(np.sum(qa))
        out["impact_timing"] = {"residual_share": float(1.0 - float(np.sum(q_local)) / atot) if atot > 0 else 0.0,
                                "time_share": float(np.sum(win) / n), "local_share": 0.0,
                                "mean_abs_shift_s": float(np.mean(np.abs(shifts))) if shifts else 0.0,
                                "local_total": float(np.sum(q_local)), "am_total": atot}
    return out


def run_errors(prep: PreparedRun, pred: dict, problem) -> dict:
    m = problem.measurement
    out = {
        "run": prep.run.name,
        "conditions": dict(prep.run.conditions),
        "set": prep.run.set_name,
        "E": pred["E"],
        "rms": {c: float(np.sqrt(np.mean(pred["res"][c] ** 2))) for c in prep.channels},
        "sigma": dict(prep.sigma),
        "rates": {m.channel(c).rate: {"data": prep.rates[c], "model": pred["rates"][c],
                                      "error": pred["rates"][c] - prep.rates[c], "channel": c}
                  for c in prep.rates},
        "k_data": prep.k, "k_model": pred["k"],
        "impact_timing": _impact_timing(prep, pred, problem),
        "impacts_per_period_model": pred["impacts_per_period"],
        "n_samples": int(prep.n),
        "steady_model": bool(pred["orbit"].reached),
    }
    out["shares"] = residual_table(prep, pred, problem)
    return out


def hint_concentrations(shares, measurement) -> dict:
    """Concentration (share of the local residual / share of time) of each hint group."""
    out = {}
    for g, spec in measurement.groups.items():
        members = spec[0]
        ls = sum(shares[c]["local_share"] for c in members if c in shares)
        ts = sum(shares[c]["time_share"] for c in members if c in shares)
        if ts > 0.005:
            out[g] = ls / ts
    return out


HINT_MIN_CONCENTRATION = 1.5
HINT_AMPLIFIER_DOMINANCE = 4.0


def location_hint(shares, E, measurement) -> str:
    """Where the model fails: the hint group (declared by the measurement model) whose share of
    the local residual most exceeds its share of time.  Mistimed impacts are not counted for
    the contact phases they fall in.  Impacts amplify any earlier error of the motion, so the
    ``amplifying_group`` counts only when its concentration exceeds every other group's
    ``HINT_AMPLIFIER_DOMINANCE`` times; otherwise the hint says it is not conclusive."""
    if E < 1.5:
        return "the model explains this run to the noise floor"
    conc = hint_concentrations(shares, measurement)
    tim = shares.get("impact_timing", {})
    tail = ""
    if tim.get("residual_share", 0.0) > 0.3:
        tail = (f"; {tim['residual_share'] * 100:.0f} % of the residual at impacts is mistimed impacts "
                f"(by {tim.get('mean_abs_shift_s', 0.0) * 1e3:.2g} ms on average)")
    if not conc:
        return "residual spread over the cycle" + tail
    top = max(conc, key=conc.get)
    others = [v for g, v in conc.items() if g != top]
    table = ", ".join(f"{g} {v:.2g}" for g, v in conc.items())
    if conc[top] < HINT_MIN_CONCENTRATION:
        return f"residual spread over the cycle (concentration: {table})" + tail
    if top == measurement.amplifying_group and others and conc[top] < HINT_AMPLIFIER_DOMINANCE * max(others):
        return (f"residual largest in {top} phases, where impacts amplify earlier errors (concentration: {table}); "
                f"not conclusive: run diagnose" + tail)
    return f"residual concentrated in {measurement.groups[top][1]} (concentration: {table})" + tail


def compare_runs(problem, runs, overrides=None, *, skip=0.4, progress=None, phases=7) -> dict:
    """Compare ``problem`` at ``overrides`` (SI values, e.g. a fit) with ``runs``: per run the
    attractors reached from the record's starts (``phases`` rest phases besides the record's
    and the default start), the closest one's errors and where it fails."""
    if problem.measurement is None:
        raise InputError(f"problem {problem.name} declares no measurement model; add measurement=Measurement(...)")
    m = problem.measurement
    per, preds, preps = [], [], []
    qsum, nsum = 0.0, 0
    for r in runs:
        prep = prepare_run(r, problem, skip=skip)
        pv = problem.pvec(run_values(problem, r, overrides))
        pred, info = match_record(problem, pv, prep, phases=phases, detail=True)
        e = run_errors(prep, pred, problem)
        e["hint"] = location_hint(e["shares"], e["E"], m)
        e["attractor"] = {**info, "note": attractor_note(info)}
        per.append(e)
        preds.append(pred)
        preps.append(prep)
        qsum += e["E"] ** 2 * e["n_samples"]
        nsum += e["n_samples"]
        if progress:
            rates = ", ".join(f"{nm} data {v['data']:.4g}, model {v['model']:.4g}" for nm, v in e["rates"].items())
            progress(f"compare: {r.name}: E = {e['E']:.3g} x noise floor" + (f", {rates}" if rates else "")
                     + f"; {e['attractor']['note']}")
    shares = {}
    im = m.impacts
    qloc = [p["shares"]["impact_timing"]["local_total"] if im else p["E"] ** 2 * p["n_samples"] for p in per]
    for c in per[0]["shares"]:
        w = [p["shares"][c]["residual_share"] * p["E"] ** 2 * p["n_samples"] for p in per]
        wl = [p["shares"][c]["local_share"] * ql for p, ql in zip(per, qloc)]
        ts = [p["shares"][c]["time_share"] * p["n_samples"] for p in per]
        shares[c] = {"residual_share": float(sum(w) / max(qsum, 1e-300)), "time_share": float(sum(ts) / nsum),
                     "local_share": float(sum(wl) / max(sum(qloc), 1e-300))}
    if im is not None:
        sh = [p["shares"]["impact_timing"]["mean_abs_shift_s"] for p in per]
        it = shares["impact_timing"]
        it["mean_abs_shift_s"] = float(np.mean(sh))
        it["local_total"] = float(sum(qloc))
        it["am_total"] = float(sum(p["shares"]["impact_timing"]["am_total"] for p in per))
        it["residual_share"] = 1.0 - it["local_total"] / max(it["am_total"], 1e-300)
    E = math.sqrt(qsum / nsum)
    rate_names = list(per[0]["rates"])
    total = {
        "E": E,
        "rms": {c: float(np.sqrt(np.mean(np.concatenate([p["res"][c] ** 2 for p in preds]))))
                for c in preps[0].channels},
        "rate_rms_error": {nm: float(np.sqrt(np.mean([e["rates"][nm]["error"] ** 2 for e in per]))) for nm in rate_names},
        "noise_floor": {"sigma": {c: float(np.median([e["sigma"][c] for e in per])) for c in preps[0].channels},
                        "E": 1.0},
        "shares": shares,
        "hint": location_hint(shares, E, m),
        "attractor_mismatch": [e["run"] for e in per
                               if e["attractor"]["matched"] != e["attractor"]["from_record_start"]],
    }
    return {"runs": per, "total": total, "_preds": preds, "_preps": preps}


def plot_comparison(prep, pred, problem, path, *, periods=4, title=None):
    """Data against model for each channel over the last periods; the residual coloured by the
    operating classes of each mode tag."""
    from ..model.units import from_si
    from ..plot.figures import new_figure, save_figure

    m = problem.measurement
    T = prep.period
    sel = prep.t >= prep.t[-1] - periods * T
    t = prep.t[sel] - prep.t[sel][0]
    chans = [m.channel(c) for c in prep.channels]
    defs = m.class_definitions(problem)
    by_tag = {}
    for c, req in defs.items():
        if len(req) == 1:
            by_tag.setdefault(next(iter(req)), []).append(c)
    cls = _classes(prep, pred, problem)
    npan = len(chans) + max(1, len(by_tag))
    fig, ax = new_figure(npan, 1, figsize=(10, 2.5 * npan), sharex=True)
    ax = np.atleast_1d(ax)
    for i, c in enumerate(chans):
        u = c.shown_unit
        off = np.mean(pred["model"][c.name] - prep.data[c.name]) if c.removes_offset else 0.0
        ax[i].plot(t, from_si(prep.data[c.name][sel], u), ".", ms=2, color="0.4", label="data")
        ax[i].plot(t, from_si(pred["model"][c.name][sel] - off, u), "-", color="tab:red", lw=1, label="model")
        ax[i].set_ylabel(f"{c.name} ({u})" if u else c.name)
        ax[i].legend(loc="upper left", fontsize=8)
    r = np.sqrt(_norm_q(prep, pred)[sel])
    palette = ["tab:gray", "tab:green", "tab:purple", "tab:red", "tab:blue", "tab:orange", "tab:cyan", "tab:brown"]
    groups = list(by_tag.items()) or [("all", [])]
    for k, (tag, names) in enumerate(groups):
        a = ax[len(chans) + k]
        if not names:
            a.plot(t, r, ".", ms=3, color="tab:gray")
        for name, col in zip(names, palette):
            mk = cls[name][sel]
            a.plot(t[mk], r[mk], ".", ms=3, color=col, label=name)
        a.axhline(1.0, color="k", lw=0.5, ls="--")
        a.set_ylabel("|residual| / noise")
        if names:
            a.legend(loc="upper left", fontsize=7, ncol=5, title=tag, title_fontsize=7)
    ax[-1].set_xlabel("time in the last periods (s)")
    cond = ", ".join(f"{k}={v:.4g}" for k, v in prep.run.conditions.items())
    fig.suptitle(title or f"{prep.run.name}: {cond}")
    fig.tight_layout()
    return save_figure(fig, path)


def limit_blas_threads(n: int = 1):
    """Limit OpenBLAS threads in this process (small matrices: threads only cost time).

    scipy's expm of the small mode matrices is several times slower with a
    multi-threaded BLAS; fits evaluate thousands of them."""
    import ctypes

    try:
        with open("/proc/self/maps") as fh:
            libs = {line.split()[-1] for line in fh if "openblas" in line.lower() and ".so" in line}
    except OSError:
        return False
    done = False
    for lib in libs:
        if not lib.startswith("/"):
            continue
        try:
            h = ctypes.CDLL(lib)
        except OSError:
            continue
        for sym in ("openblas_set_num_threads", "scipy_openblas_set_num_threads", "openblas_set_num_threads64_",
                    "scipy_openblas_set_num_threads64_"):
            fn = getattr(h, sym, None)
            if fn is not None:
                fn(int(n))
                done = True
    return done


__all__ += ["steady_orbit", "DEFAULT_TOLERANCES", "attractor_note", "location_hint"]
