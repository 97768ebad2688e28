"""Model against measurement (``hybridcont compare``).

For each run the model is simulated at the run's Pd, T, D from rest to its
periodic steady state; the steady orbit is phase-aligned to the measured
drive signal (the drive's rising and falling edges give the phase origin to a
fraction of a sample) and evaluated at every sample of the measured steady
window (the last ``1 - skip`` of the record, whole drive periods).  Errors:

* ``xc_rms``: capsule displacement after removing the best constant offset
  (the LVDT zero); it includes the drift, so a wrong Vavg shows here too;
* ``vavg``: measured (slope over the steady window) minus model average velocity;
* ``am_rms``: shaft acceleration after removing the accelerometer offset;
* ``impact_timing``: mean absolute shift between model and measured impacts;
* ``E``: the combined error in units of the noise floor,
  ``sqrt((xc_rms / sigma_xc)^2 / 2 + (am_rms / sigma_am)^2 / 2)``; a model
  that explains the data to the noise gives E = 1.

**Noise floor**: the measured steady window is folded on the drive period
(k periods for a period-k response, k chosen from the data) and the robust
spread of the samples about the folded mean cycle gives sigma_xc, sigma_am.

**Where it fails**: the normalized squared residual of each sample is
attributed to the model's operation mode at that sample (stick, slide
forward/backward, no contact/contact k2/contact k3, drive on/off, the 5 ms
after a drive switch) and to model capsule-speed bins; the table gives the
residual share against the time share of each class.
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError

__all__ = ["PreparedRun", "prepare_run", "model_prediction", "run_errors", "compare_runs", "plot_comparison",
           "residual_table", "MODE_CLASSES", "limit_blas_threads", "sweep_discrepancy", "plot_sweep_discrepancy"]

MODE_CLASSES = ("stick", "slide_fwd", "slide_bwd", "no_contact", "contact_k2", "contact_k3", "drive_on", "drive_off",
                "after_switch")
SPEED_BINS_MM_S = (0.0, 1e-6, 5.0, 20.0, 50.0, math.inf)


@dataclass
class PreparedRun:
    run: object
    t: np.ndarray  # steady-window sample times (record time, s)
    xc: np.ndarray
    am: np.ndarray
    fe: np.ndarray
    t_on: float  # a drive rising edge (record time), phase origin
    n_periods: int
    k: int  # period of the measured response (in drive periods)
    sigma_xc: float
    sigma_am: float
    vavg: float
    extra: dict = field(default_factory=dict)


def _edge_phase(t, fe, T, D, fs):
    """Phase origin (time of a rising edge): the interval of origins consistent with every
    sampled drive edge, and its midpoint.  Returns (t_on, half_width)."""
    d = np.diff(fe)
    ir = np.nonzero(d > 0)[0]
    if_ = np.nonzero(d < 0)[0]
    if ir.size == 0:
        raise InputError("the drive signal has no rising edge in the record")
    ref = t[ir[0] + 1]
    lo, hi = -math.inf, math.inf
    for idx, shift in ((ir, 0.0), (if_, D * T)):
        if idx.size == 0:
            continue
        a = t[idx] - shift  # the edge lies in (t[i], t[i+1]]
        b = t[idx + 1] - shift
        j = np.round((b - ref) / T)
        lo = max(lo, float(np.max(a - j * T)))
        hi = min(hi, float(np.min(b - j * T)))
    if lo <= hi:
        return 0.5 * (lo + hi), 0.5 * (hi - lo)
    # inconsistent edges (jitter, T slightly off): mean of the edge estimates
    e = np.concatenate([t[ir + 1] - 0.5 / fs, t[if_ + 1] - 0.5 / fs - D * T])
    dev = (e - ref + 0.5 * T) % T - 0.5 * T
    return ref + float(np.mean(dev)), 0.5 / fs


def _fold_sigma(t, x, t0, P, fs):
    """Robust spread of x about its mean cycle of period P (folded at t0)."""
    ph = (t - t0) % P
    n_per = max(1.0, (t[-1] - t[0]) / P)
    nb = max(int(round(P * fs)), int(n_per * P * fs / 4))
    b = np.minimum((ph / P * nb).astype(int), nb - 1)
    cnt = np.bincount(b, minlength=nb)
    s = np.bincount(b, weights=x, minlength=nb)
    ok = cnt[b] >= 2
    if ok.sum() < 10:
        return float(np.std(x)), np.zeros_like(x)
    mean = s[b] / np.maximum(cnt[b], 1)
    res = (x - mean)[ok] * np.sqrt(cnt[b][ok] / (cnt[b][ok] - 1.0))
    return float(1.4826 * np.median(np.abs(res))), mean


def prepare_run(run, *, skip: float = 0.4) -> PreparedRun:
    """Data-side preparation: steady window (whole periods), phase origin, noise floor, Vavg."""
    if not 0 <= skip < 0.9:
        raise InputError(f"skip must lie in [0, 0.9) (got {skip})")
    T, D, fs = run.T, run.D, run.sampling_hz
    t_on, half = _edge_phase(run.t, run.fe, T, D, fs)
    t_a = run.t[0] + skip * run.duration
    n0 = math.ceil((t_a - t_on) / T)
    n_tot = math.floor((run.t[-1] - t_on) / T) - n0
    n_tot -= n_tot % 2  # an even number of periods (period-2 responses)
    if n_tot < 4:
        raise InputError(f"{run.source}: the steady part of the record holds {max(n_tot, 0)} drive periods; "
                         f"record at least {int(math.ceil(4 / (1 - skip)))} periods (T = {T * 1e3:.4g} ms)")
    w0 = t_on + n0 * T
    w1 = w0 + n_tot * T
    sel = (run.t >= w0) & (run.t < w1)
    t, xc, am, fe = run.t[sel], run.xc[sel], run.am[sel], run.fe[sel]
    A = np.column_stack([np.ones_like(t), t - w0])
    coef = np.linalg.lstsq(A, xc, rcond=None)[0]
    vavg = float(coef[1])
    xd = xc - A @ coef
    best = None
    for k in (1, 2):
        sx, _ = _fold_sigma(t, xd, w0, k * T, fs)
        sa, _ = _fold_sigma(t, am, w0, k * T, fs)
        if best is None:
            best = (k, sx, sa)
        elif sx / best[1] + sa / best[2] < 0.8 * 2:
            best = (k, sx, sa)
    k, sx, sa = best
    sx = max(sx, 1e-9)
    sa = max(sa, 1e-6)
    return PreparedRun(run, t, xc, am, fe, w0, n_tot, k, sx, sa, vavg, extra={"phase_halfwidth": half})


# integration tolerances of the steady-state simulation: (rtol, atol, steady_tol); affine
# modes use exact flows (the tolerances hardly matter), non-affine ones the general integrator,
# for which fits use the looser FIT_TOLERANCES_NONAFFINE (see fitting.py)
DEFAULT_TOLERANCES = (1e-8, 1e-10, 1e-7)


def _all_affine(problem):
    cache = problem.__dict__.setdefault("_hc_readout", {})
    if "all_affine" not in cache:
        sysm = problem.system
        cache["all_affine"] = all(sysm.is_affine(m) for m in sysm.modes)
    return cache["all_affine"]


def _steady(problem, pv, *, max_periods=400, tolerances=None):
    from ..simulation.simulator import SimulationOptions, simulate

    z0 = problem.initial_state({}, pv)
    rtol, atol, stol = tolerances or DEFAULT_TOLERANCES
    # max_events: parameter sets that chatter (millions of events) end early with the last period as
    # the reference cycle (a large, finite error) instead of stalling a fit for minutes
    opts = SimulationOptions(stop_at_steady=True, steady_tol=stol, max_period=4, min_periods=8, rtol=rtol, atol=atol,
                             max_events=200 * max_periods)
    res = simulate(problem.system, pv, z0, periods=max_periods, options=opts)
    steady = res.steady
    if steady is None:  # no periodic state reached: use the last period as the reference cycle
        from ..simulation.simulator import SteadyState

        pt = res.poincare_t
        if len(pt) < 2:
            raise InputError("the model did not complete two drive periods; check the parameters")
        i0 = res.poincare_seg[-2]
        i1 = res.poincare_seg[-1]
        steady = SteadyState(1, math.inf, pt[-2], pt[-1], res.segments[i0:i1], res.poincare_z[-2], res.poincare_z[-1])
    return res, steady


def _linear_readout(problem, pv):
    """Per-mode affine coefficients of the output am and of the coordinates Xc, Vc at ``pv``
    (None where they are not affine in the state): a fast replacement for CasADi maps."""
    import casadi as ca

    sysm = problem.system
    cache = problem.__dict__.setdefault("_hc_readout", {})
    fun = cache.get("fun")
    if fun is None:
        z, p = sysm.z, sysm.p
        outs, aff = [], {}
        for md, m in sysm.modes.items():
            e = m.outputs["am"]
            J = ca.jacobian(e, z)
            aff[md] = not ca.depends_on(J, z)
            if aff[md]:
                outs += [ca.densify(J), ca.densify(ca.substitute(e, z, ca.DM.zeros(sysm.n)))]
        cexpr = ca.vertcat(problem.coordinates["Xc"].expr, problem.coordinates["Vc"].expr)
        cJ = ca.jacobian(cexpr, z)
        caff = not ca.depends_on(cJ, z)
        if caff:
            outs += [ca.densify(cJ), ca.densify(ca.substitute(cexpr, z, ca.DM.zeros(sysm.n)))]
        fun = (ca.Function("readout", [p], outs), aff, caff)
        cache["fun"] = fun
    key = pv.tobytes()
    hit = cache.get(key)
    if hit is not None:
        return hit
    f, aff, caff = fun
    vals = [np.array(v) for v in f(pv)]
    res = {"am": {}, "coords": None}
    i = 0
    for md in sysm.modes:
        if aff[md]:
            res["am"][md] = (vals[i].ravel(), float(vals[i + 1].ravel()[0]))
            i += 2
        else:
            res["am"][md] = None
    if caff:
        res["coords"] = (vals[i].reshape(2, -1), vals[i + 1].ravel())
    if len(cache) > 64:
        f0 = cache["fun"]
        cache.clear()
        cache["fun"] = f0
    cache[key] = res
    return res


def model_prediction(problem, pv, prep: PreparedRun, *, with_modes=True, tolerances=None) -> dict:
    """Model steady orbit evaluated at the prepared run's samples (best of the k phase alignments).

    ``tolerances``: (rtol, atol, steady_tol) of the steady-state simulation (default
    ``DEFAULT_TOLERANCES``; the problem attribute ``_hc_tolerances`` overrides it)."""
    res, st = _steady(problem, pv, tolerances=tolerances or getattr(problem, "_hc_tolerances", None))
    sec = problem.seconds(pv)
    sub = copy.copy(res)
    sub.segments = st.segments
    k = st.k
    T = prep.run.T
    P = k * T
    pvd = problem.system.param_dict(pv)
    cz = problem.coordinate_values(np.vstack([st.z_start, st.z_end]), pv, ["Xc"])["Xc"]
    dX = float(cz[1] - cz[0])
    sysm = problem.system
    names = sysm.output_names
    iam = names.index("am")

    lin = _linear_readout(problem, pv)

    def signals(tau):
        Z, modes = sub.sample(tau)
        am = np.empty(len(tau))
        for md in set(modes):
            sel = np.nonzero(modes == md)[0]
            cd = lin["am"].get(md)
            if cd is not None:
                am[sel] = Z[sel] @ cd[0] + cd[1]
            else:
                F = sysm.output_function(md).map(len(sel))
                am[sel] = np.array(F(Z[sel].T, np.tile(pv[:, None], (1, len(sel))))).reshape(len(names), -1)[iam]
        if lin["coords"] is not None:
            C, d = lin["coords"]
            X = Z @ C.T + d
            cv = {"Xc": X[:, 0], "Vc": X[:, 1]}
        else:
            cv = problem.coordinate_values(Z, pv, ["Xc", "Vc"])
        return Z, modes, cv, am

    def taus(j, delta):
        u = prep.t - prep.t_on - delta - j * T
        cyc = np.floor(u / P)
        return st.t_start + (u - cyc * P) / sec, cyc

    wx, wa = 1.0 / prep.sigma_xc, 1.0 / prep.sigma_am

    def evaluate(j, delta, eps=None):
        tau, cyc = taus(j, delta)
        n = len(tau)
        if eps is not None:
            tau = np.concatenate([tau, taus(j, delta + eps)[0]])
            cyc2 = np.concatenate([cyc, taus(j, delta + eps)[1]])
        else:
            cyc2 = cyc
        Z, modes, cv, am = signals(tau)
        xc = cv["Xc"] + cyc2 * dX
        rx = xc[:n] - prep.xc
        ra = am[:n] - prep.am
        rx = rx - rx.mean()
        ra = ra - ra.mean()
        q = float(np.sum((rx * wx) ** 2 + (ra * wa) ** 2))
        out = dict(xc=xc[:n], am=am[:n], modes=modes[:n], vc=cv["Vc"][:n], rx=rx, ra=ra, shift=j, tau=tau[:n],
                   delta=delta)
        if eps is not None:
            dx = (xc[n:] - xc[:n]) / eps
            da = (am[n:] - am[:n]) / eps
            out["_d"] = (dx - dx.mean(), da - da.mean())
        return q, out

    def refine(j, delta, half, iters=3):
        best = None
        step_scale = 1.0
        last = delta
        for _ in range(iters + 2):
            q, o = evaluate(j, delta, eps=1e-6)
            if best is not None and q >= best[0]:
                step_scale *= 0.3
                if step_scale < 0.05:
                    break
                delta = last + step_scale * (delta - last)
                continue
            last = delta
            best = (q, o)
            dx, da = o.pop("_d")
            num = np.sum(o["rx"] * dx) * wx ** 2 + np.sum(o["ra"] * da) * wa ** 2
            den = np.sum(dx * dx) * wx ** 2 + np.sum(da * da) * wa ** 2
            if den <= 0:
                break
            step = -num / den
            new = float(np.clip(delta + step, -half, half)) if half > 0 else delta
            if abs(new - delta) < 1e-8:
                break
            delta = new
        best[1].pop("_d", None)
        return best

    half = prep.extra.get("phase_halfwidth", 0.0)
    prev = prep.extra.get("delta")
    best = None
    for j in range(k):
        if half > 1e-7:
            # the drive edges fix the phase only within +-half: best phase in that interval
            # always scan the interval (a start from the previous evaluation's phase alone makes
            # the error depend on the evaluation history and traps fits at the am jumps of impacts)
            grid = np.linspace(-half, half, 9)
            qs = [evaluate(j, d)[0] for d in grid]
            starts = [grid[i] for i in np.argsort(qs)[:2]]
            if prev is not None and prev[0] == j and all(abs(prev[1] - s0) > 1e-9 for s0 in starts):
                starts.append(prev[1])
            e = min((refine(j, s0, half) for s0 in starts), key=lambda c: c[0])
        else:
            e = evaluate(j, 0.0)
        if best is None or e[0] < best[0]:
            best = e
    prep.extra["delta"] = (best[1]["shift"], best[1]["delta"])
    out = best[1]
    impacts = [((sg.t1 - st.t_start) * sec, sg.exit) for sg in st.segments if sg.exit in ("k2_on", "k3_on")]
    out.update(k=k, vavg=dX / (st.period * sec), steady_error=st.error, impacts=impacts, period_s=st.period * sec,
               sub=sub, t_start=st.t_start, sec=sec, params=pvd)
    return out


def _impact_timing(prep, pred):
    """Mean |shift| (s) between model impacts and the measured acceleration extremes near them."""
    if not pred["impacts"]:
        return None
    T, fs = prep.run.T, prep.run.sampling_hz
    P = pred["k"] * T
    win = 0.006
    shifts = []
    sub = pred["sub"]
    for ph, kind in pred["impacts"]:
        # model extreme time near the impact, on a fine grid
        tt = ph + np.linspace(0, 0.005, 101)
        amf = sub.outputs(pred["t_start"] + tt / pred["sec"])["am"]
        sgn = -1.0 if kind == "k2_on" else 1.0
        t_model = tt[int(np.argmax(sgn * amf))]
        base = prep.t_on + pred.get("delta", 0.0) + pred["shift"] * T
        ncyc = int(prep.n_periods // pred["k"])
        for c in range(ncyc):
            tc = base + c * P + t_model
            sel = np.abs(prep.t - tc) <= win
            if sel.sum() < 3:
                continue
            a = sgn * prep.am[sel]
            i = int(np.argmax(a))
            # parabolic refinement of the sampled extreme
            tm = prep.t[sel][i]
            if 0 < i < len(a) - 1:
                den = a[i - 1] - 2 * a[i] + a[i + 1]
                if den < 0:
                    tm += 0.5 * (a[i - 1] - a[i + 1]) / den / fs
            shifts.append(tm - tc)
    if not shifts:
        return None
    return float(np.mean(np.abs(shifts)))


def run_errors(prep: PreparedRun, pred: dict, problem=None) -> dict:
    rx, ra = pred["rx"], pred["ra"]
    xrms = float(np.sqrt(np.mean(rx ** 2)))
    arms = float(np.sqrt(np.mean(ra ** 2)))
    q = 0.5 * ((rx / prep.sigma_xc) ** 2 + (ra / prep.sigma_am) ** 2)
    out = {
        "run": prep.run.name,
        "Pd": prep.run.Pd, "T": prep.run.T, "D": prep.run.D,
        "xc_rms": xrms, "am_rms": arms,
        "vavg_data": prep.vavg, "vavg_model": pred["vavg"], "vavg_error": pred["vavg"] - prep.vavg,
        "sigma_xc": prep.sigma_xc, "sigma_am": prep.sigma_am,
        "E": float(np.sqrt(np.mean(q))),
        "k_data": prep.k, "k_model": pred["k"],
        "impact_timing": _impact_timing(prep, pred),
        "impacts_per_period_model": len(pred["impacts"]) / pred["k"],
        "n_samples": int(len(rx)),
    }
    if problem is not None:
        out["shares"] = residual_table(prep, pred, problem, q)
    return out


def _classes(prep, pred, problem):
    tags = {}
    modes = pred["modes"]
    uniq = {m: problem.tags(m) for m in set(modes)}
    cls = {c: np.zeros(len(modes), bool) for c in MODE_CLASSES}
    for m, tg in uniq.items():
        sel = modes == m
        mot = tg.get("motion")
        con = tg.get("contact")
        drv = tg.get("drive")
        cls["stick"] |= sel & (mot == "Vc0")
        cls["slide_fwd"] |= sel & (mot == "Vcp")
        cls["slide_bwd"] |= sel & (mot == "Vcn")
        cls["no_contact"] |= sel & (con == "NC")
        cls["contact_k2"] |= sel & (con == "Ck2")
        cls["contact_k3"] |= sel & (con == "Ck3")
        cls["drive_on"] |= sel & (drv == "ON")
        cls["drive_off"] |= sel & (drv == "OFF")
    T, D = prep.run.T, prep.run.D
    ph = (prep.t - prep.t_on) % T
    cls["after_switch"] = (ph < 0.005) | ((ph - D * T >= 0) & (ph - D * T < 0.005))
    del tags
    return cls


# impact timing: the model's signals around each contact event are shifted in time by the best
# shift within +-IMPACT_SHIFT_MAX_S; the residual this removes is a timing error (made before the
# contact), the rest is local.  The window runs from IMPACT_WINDOW_S[0] before the contact to
# IMPACT_WINDOW_S[1] after it (the rebound).
IMPACT_WINDOW_S = (0.002, 0.006)
IMPACT_SHIFT_MAX_S = 0.005
IMPACT_SHIFT_STEP_S = 2.5e-4
IMPACT_SHIFT_EXPLAINS = 0.25


def timing_split(prep, pred, cls, q):
    """Split the per-sample residual ``q`` into a local part and the part explained by shifting
    the model in time around each contact event (a mistimed impact: the error that made it
    arrives early or late is made before the contact, e.g. in the sliding phase).

    Returns (q_local, window mask, per-event shifts in s)."""
    contact = cls["contact_k2"] | cls["contact_k3"]
    n = len(q)
    if not contact.any():
        return q.copy(), np.zeros(n, bool), []
    fs = prep.run.sampling_hz
    nb, na = int(round(IMPACT_WINDOW_S[0] * fs)), int(round(IMPACT_WINDOW_S[1] * fs))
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
    shifts = np.arange(-IMPACT_SHIFT_MAX_S, IMPACT_SHIFT_MAX_S + 1e-12, IMPACT_SHIFT_STEP_S)
    idx = np.concatenate([np.arange(a, b) for a, b in wins])
    sub, sec, ts = pred["sub"], pred["sec"], pred["t_start"]
    per = pred["period_s"] / sec
    tz = pred["tau"][idx][None, :] + shifts[:, None] / sec
    tz = ts + np.mod(tz - ts, per)
    am_s = sub.outputs(tz.ravel())["am"].reshape(len(shifts), len(idx))
    ra = pred["ra"][idx][None, :] + am_s - pred["am"][idx][None, :]
    qs = 0.5 * (ra / prep.sigma_am) ** 2
    q_local = q.copy()
    mask = np.zeros(n, bool)
    out_shifts = []
    pos = 0
    for a, b in wins:
        m = b - a
        tot = qs[:, pos:pos + m].sum(axis=1)
        j = int(np.argmin(tot))
        # a timing error only when the shifted model explains most of the window's residual
        # (a shape error - other contact physics - is reduced by a shift too, but not removed)
        if tot[j] <= IMPACT_SHIFT_EXPLAINS * q[a:b].sum() and 0 < j < len(shifts) - 1:
            q_local[a:b] = qs[j, pos:pos + m]
            out_shifts.append(float(shifts[j]))
        mask[a:b] = True
        pos += m
    return q_local, mask, out_shifts


def residual_table(prep, pred, problem, q=None) -> dict:
    """Residual share and time share of each operation-mode class and capsule-speed bin.

    ``residual_share``: share of the residual; ``local_share``: share of the acceleration
    residual left after the impact-timing part is removed (see :func:`timing_split`); the
    entry ``impact_timing`` holds the share of the acceleration residual explained by mistimed
    impacts (its time share: the samples around contacts) and the mean |shift|."""
    if q is None:
        q = 0.5 * ((pred["rx"] / prep.sigma_xc) ** 2 + (pred["ra"] / prep.sigma_am) ** 2)
    tot = float(np.sum(q)) or 1.0
    n = len(q)
    cls = _classes(prep, pred, problem)
    # the location of the error: the acceleration residual (the force balance at that moment;
    # the displacement residual accumulates the drift of every earlier phase)
    qa = 0.5 * (pred["ra"] / prep.sigma_am) ** 2
    q_local, win, shifts = timing_split(prep, pred, cls, qa)
    ltot = float(np.sum(q_local)) or 1.0
    out = {}
    for c, sel in cls.items():
        out[c] = {"residual_share": float(np.sum(q[sel]) / tot), "time_share": float(np.sum(sel) / n),
                  "local_share": float(np.sum(q_local[sel]) / ltot)}
    sp = np.abs(pred["vc"]) * 1e3
    for lo, hi in zip(SPEED_BINS_MM_S[:-1], SPEED_BINS_MM_S[1:]):
        sel = (sp >= lo) & (sp < hi)
        key = "speed_0" if hi <= 1e-6 else f"speed_{lo:g}-{hi:g}mm/s"
        out[key] = {"residual_share": float(np.sum(q[sel]) / tot), "time_share": float(np.sum(sel) / n),
                    "local_share": float(np.sum(q_local[sel]) / ltot)}
    atot = float(np.sum(qa))
    out["impact_timing"] = {"residual_share": float(1.0 - float(np.sum(q_local)) / atot) if atot > 0 else 0.0,
                            "time_share": float(np.sum(win) / n), "local_share": 0.0,
                            "mean_abs_shift_s": float(np.mean(np.abs(shifts))) if shifts else 0.0,
                            "local_total": float(np.sum(q_local)), "am_total": atot}
    return out


# classes the hint compares (unions of MODE_CLASSES) and what each points to
HINT_GROUPS = {"sliding": (("slide_fwd", "slide_bwd"), "sliding phases: look at the friction law"),
               "contact": (("contact_k2", "contact_k3"), "contact phases: look at the contact model"),
               "after_switch": (("after_switch",), "right after the drive switches: look at the actuator")}
HINT_MIN_CONCENTRATION = 1.5
HINT_CONTACT_DOMINANCE = 4.0


def hint_concentrations(shares) -> dict:
    """Concentration (share of the local residual / share of time) of each hint group."""
    out = {}
    for g, (members, _) in HINT_GROUPS.items():
        ls = sum(shares[c]["local_share"] for c in members)
        ts = sum(shares[c]["time_share"] for c in members)
        if ts > 0.005:
            out[g] = ls / ts
    return out


def _hint(shares, E):
    """Where the model fails: the hint group whose share of the local acceleration residual most
    exceeds its share of time (concentration).  Mistimed impacts are not counted for the contact
    phases they fall in (a wrong friction law or actuator makes the impacts early or late).
    Even so, impacts amplify any earlier error of the shaft's motion into a large acceleration
    error (on synthetic data with a hidden friction, actuator or contact effect the contact
    phases show 1.5 to 3 times the concentration of the sliding phases), so contact phases
    point to the contact model only when their concentration exceeds every other group's
    ``HINT_CONTACT_DOMINANCE`` times; otherwise the hint says it is not conclusive."""
    if E < 1.5:
        return "the model explains this run to the noise floor"
    conc = hint_concentrations(shares)
    tim = shares.get("impact_timing", {})
    tail = ""
    if tim.get("residual_share", 0.0) > 0.3:
        tail = (f"; {tim['residual_share'] * 100:.0f} % of the acceleration residual is mistimed impacts "
                f"(by {tim.get('mean_abs_shift_s', 0.0) * 1e3:.2g} ms on average)")
    if not conc:
        return "residual spread over the cycle" + tail
    top = max(conc, key=conc.get)
    others = [v for g, v in conc.items() if g != top]
    table = ", ".join(f"{g} {v:.2g}" for g, v in conc.items())
    if conc[top] < HINT_MIN_CONCENTRATION:
        return f"residual spread over the cycle (concentration: {table})" + tail
    if top == "contact" and others and conc[top] < HINT_CONTACT_DOMINANCE * max(others):
        return (f"residual largest in contact phases, where impacts amplify earlier errors (concentration: {table}); "
                f"not conclusive: run diagnose" + tail)
    return f"residual concentrated in {HINT_GROUPS[top][1]} (concentration: {table})" + tail


def compare_runs(problem, runs, values_for_run, *, skip=0.4, progress=None) -> dict:
    """Compare ``problem`` with ``runs``; ``values_for_run(run) -> SI parameter dict``."""
    per = []
    preds = []
    preps = []
    qsum = 0.0
    nsum = 0
    for r in runs:
        prep = prepare_run(r, skip=skip)
        pv = problem.pvec(values_for_run(r))
        pred = model_prediction(problem, pv, prep)
        e = run_errors(prep, pred, problem)
        e["hint"] = _hint(e["shares"], e["E"])
        per.append(e)
        preds.append(pred)
        preps.append(prep)
        qsum += e["E"] ** 2 * e["n_samples"]
        nsum += e["n_samples"]
        if progress:
            progress(f"compare: {r.name}: E = {e['E']:.3g} x noise floor, Vavg data {prep.vavg * 1e3:.3g} mm/s, "
                     f"model {pred['vavg'] * 1e3:.3g} mm/s")
    shares = {}
    qloc = [p["shares"]["impact_timing"]["local_total"] for p in per]
    for c in per[0]["shares"]:
        w = [p["shares"][c]["residual_share"] * p["E"] ** 2 * p["n_samples"] for p in per]
        wl = [p["shares"][c]["local_share"] * ql for p, ql in zip(per, qloc)]
        ts = [p["shares"][c]["time_share"] * p["n_samples"] for p in per]
        shares[c] = {"residual_share": float(sum(w) / max(qsum, 1e-300)), "time_share": float(sum(ts) / nsum),
                     "local_share": float(sum(wl) / max(sum(qloc), 1e-300))}
    sh = [p["shares"]["impact_timing"]["mean_abs_shift_s"] for p in per]
    shares["impact_timing"]["mean_abs_shift_s"] = float(np.mean(sh))
    shares["impact_timing"]["local_total"] = float(sum(qloc))
    shares["impact_timing"]["am_total"] = float(sum(p["shares"]["impact_timing"]["am_total"] for p in per))
    shares["impact_timing"]["residual_share"] = 1.0 - shares["impact_timing"]["local_total"] / max(
        shares["impact_timing"]["am_total"], 1e-300)
    E = math.sqrt(qsum / nsum)
    total = {
        "E": E,
        "xc_rms": float(np.sqrt(np.mean(np.concatenate([p["rx"] ** 2 for p in preds])))),
        "am_rms": float(np.sqrt(np.mean(np.concatenate([p["ra"] ** 2 for p in preds])))),
        "vavg_rms_error": float(np.sqrt(np.mean([e["vavg_error"] ** 2 for e in per]))),
        "noise_floor": {"sigma_xc": float(np.median([e["sigma_xc"] for e in per])),
                        "sigma_am": float(np.median([e["sigma_am"] for e in per])), "E": 1.0},
        "shares": shares,
        "hint": _hint(shares, E),
    }
    return {"runs": per, "total": total, "_preds": preds, "_preps": preps}


def plot_comparison(prep, pred, problem, path, *, periods=4, title=None):
    """Data against model (xc, am) over the last periods, residual coloured by mode and drive phase."""
    from ..plot.figures import new_figure, save_figure

    T = prep.run.T
    t_end = prep.t[-1]
    sel = prep.t >= t_end - periods * T
    t = (prep.t[sel] - prep.t[sel][0]) * 1e3
    fig, ax = new_figure(4, 1, figsize=(10, 10), sharex=True)
    off = np.mean(pred["xc"] - prep.xc)
    ax[0].plot(t, (prep.xc[sel]) * 1e3, ".", ms=2, color="0.4", label="data")
    ax[0].plot(t, (pred["xc"][sel] - off) * 1e3, "-", color="tab:red", lw=1, label="model")
    ax[0].set_ylabel("Xc (mm)")
    ax[0].legend(loc="upper left", fontsize=8)
    aoff = np.mean(pred["am"] - prep.am)
    ax[1].plot(t, prep.am[sel], ".", ms=2, color="0.4", label="data")
    ax[1].plot(t, pred["am"][sel] - aoff, "-", color="tab:red", lw=1, label="model")
    ax[1].set_ylabel("am (m/s$^2$)")
    q = 0.5 * ((pred["rx"] / prep.sigma_xc) ** 2 + (pred["ra"] / prep.sigma_am) ** 2)
    r = np.sqrt(q[sel])
    cls = _classes(prep, pred, problem)
    colors = {"stick": "tab:gray", "slide_fwd": "tab:green", "slide_bwd": "tab:purple"}
    for c, col in colors.items():
        m = cls[c][sel]
        ax[2].plot(t[m], r[m], ".", ms=3, color=col, label=c)
    for c, col in (("contact_k2", "tab:red"), ("contact_k3", "tab:blue")):
        m = cls[c][sel]
        ax[2].plot(t[m], r[m], "x", ms=4, color=col, label=c)
    ax[2].axhline(1.0, color="k", lw=0.5, ls="--")
    ax[2].set_ylabel("|residual| / noise")
    ax[2].legend(loc="upper left", fontsize=7, ncol=5)
    for c, col in (("drive_on", "tab:orange"), ("drive_off", "tab:cyan")):
        m = cls[c][sel]
        ax[3].plot(t[m], r[m], ".", ms=3, color=col, label=c)
    ax[3].axhline(1.0, color="k", lw=0.5, ls="--")
    ax[3].set_ylabel("|residual| / noise")
    ax[3].set_xlabel("time in the last periods (ms)")
    ax[3].legend(loc="upper left", fontsize=7)
    fig.suptitle(title or f"{prep.run.name}: Pd={prep.run.Pd * 1e3:.4g} mN, T={T * 1e3:.4g} ms, D={prep.run.D:.3g}")
    fig.tight_layout()
    return save_figure(fig, path)


def limit_blas_threads(n: int = 1):
    """Limit OpenBLAS threads in this process (small matrices: threads only cost time).

    scipy's expm of the small mode matrices is several times slower with a
    multi-threaded BLAS; fits evaluate thousands of them."""
    import ctypes

    try:
        with open("/proc/self/maps") as fh:
            libs = {line.split()[-1] for line in fh if "openblas" in line.lower() and line.strip().endswith(".so")
                    or ("openblas" in line.lower() and ".so" in line)}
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


# --------------------------------------------------------------------------
# measured sweep against continuation branches (issue 5, point 7)
# --------------------------------------------------------------------------
def _branch_curves(br, parameter, monitor):
    """(param in SI, monitor in SI, stable) arrays of a branch read by ``io.read_branch``, or None
    when the branch is continued in another parameter or lacks the monitor."""
    from ..model.units import to_si

    name = br["attrs"].get("parameter")
    pts = br["points"]
    if monitor not in pts or "param" not in pts:
        return None
    x = to_si(np.asarray(pts["param"], float), br["attrs"].get("unit", "") or "")
    if name == "f" and parameter == "T":
        x = 1.0 / x
    elif name != parameter:
        return None
    y = to_si(np.asarray(pts[monitor], float), _MONITOR_UNITS.get(monitor, ""))
    st = np.asarray(pts.get("stable", np.ones(len(x))), bool)
    return x, y, st


_MONITOR_UNITS = {"Vavg": "mm/s"}


def _values_at(x0, x, y, st, want_stable):
    """Monitor values of the branch at parameter x0 (linear interpolation on every segment that
    brackets x0 and has the wanted stability there: that of the segment end nearer to x0)."""
    out = []
    for i in range(len(x) - 1):
        a, b = x[i], x[i + 1]
        if not (min(a, b) <= x0 <= max(a, b)) or a == b:
            continue
        s_here = st[i] if abs(x0 - a) <= abs(x0 - b) else st[i + 1]
        if bool(s_here) != want_stable:
            continue
        out.append(float(y[i] + (x0 - a) / (b - a) * (y[i + 1] - y[i])))
    return out


def sweep_discrepancy(sweep, branch_sets, *, monitor="Vavg") -> dict:
    """Measured sweep (``data.Sweep``) against continuation branches.

    ``branch_sets``: {label: [branch dicts from ``io.read_branch``]} (e.g. "model" and "refit").
    Per measured point and label: the branch value nearest to the measurement among the stable
    branches at that parameter value (``model``), the discrepancy measured - model (SI), and
    ``stable=False`` when only unstable branches cover the point (None when none does).
    Totals: rms and max |discrepancy| over the covered points, and the number of points covered."""
    out = {"sweep": sweep.name, "parameter": sweep.parameter, "monitor": monitor, "points": [], "totals": {}}
    curves = {}
    for label, brs in branch_sets.items():
        cs = [c for c in (_branch_curves(b, sweep.parameter, monitor) for b in brs) if c is not None]
        if not cs:
            raise InputError(f"{label}: no branch continued in {sweep.parameter} (or f) with monitor {monitor}; "
                             f"continue the model in {sweep.parameter} first")
        curves[label] = cs
    for x0, v in zip(sweep.values, sweep.vavg):
        row = {sweep.parameter: float(x0), "measured": float(v)}
        for label, cs in curves.items():
            vals = [y for c in cs for y in _values_at(x0, *c, True)]
            stable = True
            if not vals:
                vals = [y for c in cs for y in _values_at(x0, *c, False)]
                stable = False if vals else None
            if vals:
                m = min(vals, key=lambda y: abs(y - v))
                row[label] = {"model": m, "discrepancy": float(v - m), "stable": stable, "n_branch_values": len(vals)}
            else:
                row[label] = {"model": None, "discrepancy": None, "stable": None, "n_branch_values": 0}
        out["points"].append(row)
    for label in curves:
        d = np.array([p[label]["discrepancy"] for p in out["points"] if p[label]["discrepancy"] is not None
                      and p[label]["stable"]])
        out["totals"][label] = {"rms": float(np.sqrt(np.mean(d ** 2))) if d.size else None,
                                "max_abs": float(np.max(np.abs(d))) if d.size else None,
                                "covered": int(d.size), "n_points": len(out["points"])}
    out["_curves"] = curves
    return out


def plot_sweep_discrepancy(sweep, rep, branch_sets, path, *, monitor="Vavg"):
    """Measured sweep over the branches of every label (stable solid, unstable dashed, special
    points marked), with the per-point discrepancy in a lower panel."""
    from ..plot.figures import new_figure, save_figure

    par = sweep.parameter
    xs = {"T": (1e3, "T (ms)"), "D": (1.0, "D"), "Pd": (1e3, "Pd (mN)")}.get(par, (1.0, par))
    colors = ["tab:blue", "tab:red", "tab:green", "tab:purple"]
    fig, ax = new_figure(2, 1, figsize=(7, 7), sharex=True)
    for (label, brs), col in zip(branch_sets.items(), colors):
        first = True
        for x, y, st in rep["_curves"][label]:
            for i in range(len(x) - 1):
                ls = "-" if st[i] and st[i + 1] else "--"
                ax[0].plot(x[i:i + 2] * xs[0], y[i:i + 2] * 1e3, ls, color=col, lw=1.3,
                           label=label if first else None)
                first = False
        for b in brs:
            for sp in b.get("special", []):
                if sp.get("label") and monitor in sp and b["attrs"].get("parameter") == par:
                    from ..model.units import to_si

                    xv = to_si(float(sp["param"]), b["attrs"].get("unit", "") or "")
                    ax[0].plot(xv * xs[0], sp[monitor], "o", mfc="none", color=col, ms=7)
                    ax[0].annotate(sp["label"], (xv * xs[0], sp[monitor]), fontsize=7, color=col)
        d = [(p[par], p[label]["discrepancy"]) for p in rep["points"] if p[label]["discrepancy"] is not None]
        if d:
            dx, dy = np.array(d).T
            ax[1].plot(dx * xs[0], dy * 1e3, "o-", color=col, ms=4, label=label)
    ax[0].plot(sweep.values * xs[0], sweep.vavg * 1e3, "ks", ms=5, label="measured")
    ax[0].set_ylabel("Vavg (mm/s)")
    ax[0].legend(fontsize=8)
    ax[1].axhline(0, color="k", lw=0.5)
    ax[1].set_ylabel("measured - model (mm/s)")
    ax[1].set_xlabel(xs[1])
    ax[1].legend(fontsize=8)
    fig.suptitle(f"sweep {sweep.name} against the continuation branches")
    fig.tight_layout()
    return save_figure(fig, path)
