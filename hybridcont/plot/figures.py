"""Plots (matplotlib, Agg backend: PNG files, no screen needed)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from ..model.units import from_si

__all__ = ["plot_time_history", "new_figure", "save_figure", "plot_displacement_histories", "plot_profiles",
           "profile_history"]


def _mpl():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def new_figure(*args, **kw):
    plt = _mpl()
    return plt.subplots(*args, **kw)


def save_figure(fig, path):
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create folder {path.parent} for {path} ({exc}); choose another path") from None
    fig.savefig(path, dpi=130)
    _mpl().close(fig)
    return path


def _shade(ax, t_ms, modes, problem, spec):
    """Shade the time intervals where a mode tag takes a level listed in spec."""
    for factor, levels in spec.items():
        tags = np.array([problem.tags(m).get(factor) for m in modes])
        for level, (label, color) in levels.items():
            on = tags == level
            if not np.any(on):
                continue
            edges = np.diff(np.concatenate([[0], on.astype(int), [0]]))
            starts = np.nonzero(edges == 1)[0]
            ends = np.nonzero(edges == -1)[0] - 1
            first = True
            for a, b in zip(starts, ends):
                ax.axvspan(t_ms[a], t_ms[b], color=color, alpha=0.18, lw=0, label=label if first else None)
                first = False


def plot_time_history(result, problem, path, *, periods: int | None = 5, samples_per_period: int = 400,
                      title: str | None = None):
    """Time histories of the problem's plot panels (capsule: displacement, shaft acceleration,
    drive) over the last ``periods`` forcing periods, contact phases shaded, and the phase
    portrait of the first two coordinates with the contact boundaries."""
    sys_ = problem.system
    pv = result.pvec
    sec = problem.seconds(pv)
    if not result.segments:
        raise InputError("nothing to plot: the simulation recorded no segments")
    t_end = result.t_final
    pt = result.poincare_t
    if periods is not None and len(pt) > periods:
        t_start = pt[-periods - 1] if len(pt) > periods else result.segments[0].t0
    else:
        t_start = result.segments[0].t0
    nper = max(1, (len(pt[pt >= t_start]) if len(pt) else 1))
    npts = int(min(200_000, max(2000, samples_per_period * nper)))
    t = np.linspace(t_start, t_end, npts)
    # include event times so that kinks and jumps are drawn sharply
    ev = np.array([sg.t1 for sg in result.segments if t_start <= sg.t1 <= t_end])
    t = np.unique(np.concatenate([t, ev, np.nextafter(ev, np.inf)]))
    t = t[(t >= t_start) & (t <= t_end)]
    Z, modes = result.sample(t)
    coords = problem.coordinate_values(Z, pv)
    outs = result.outputs(t)
    panels = problem.plot_spec.get("panels") or [("coord", c) for c in list(problem.coordinates)[:3]]
    shade = problem.plot_spec.get("shade", {})
    plt = _mpl()
    fig = plt.figure(figsize=(12, 7.5))
    gs = fig.add_gridspec(len(panels), 2, width_ratios=[2.3, 1])
    t_ms = t * sec * 1e3
    axes = []
    for k, (kind, name) in enumerate(panels):
        ax = fig.add_subplot(gs[k, 0], sharex=axes[0] if axes else None)
        if kind == "coord":
            c = problem.coordinates[name]
            y = from_si(coords[name], c.shown_unit)
            label = f"{name} [{c.shown_unit}]" if c.shown_unit else name
        else:
            unit, disp = sys_.output_units.get(name, ("", ""))
            y = from_si(outs[name], disp)
            label = f"{name} [{disp}]" if disp else name
        ax.plot(t_ms, y, lw=1.0, color="k")
        _shade(ax, t_ms, modes, problem, shade)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        axes.append(ax)
    axes[-1].set_xlabel("time [ms]")
    if shade:
        axes[0].legend(loc="upper left", fontsize=8)
    # phase portrait of Xr, Vr (or the first two coordinates)
    ax = fig.add_subplot(gs[:, 1])
    names = [n for n in ("Xr", "Vr") if n in coords] or list(coords)[:2]
    if len(names) == 2:
        cx, cy = (problem.coordinates[n] for n in names)
        x = from_si(coords[names[0]], cx.shown_unit)
        y = from_si(coords[names[1]], cy.shown_unit)
        ax.plot(x, y, lw=0.9, color="k")
        pvd = sys_.param_dict(pv)
        if "G2" in pvd and "G3" in pvd and cx.shown_unit:
            ax.axvline(from_si(pvd["G2"], cx.shown_unit), color="tab:red", ls="--", lw=1, label="front constraint G2")
            ax.axvline(-from_si(pvd["G3"], cx.shown_unit), color="tab:blue", ls="--", lw=1, label="back constraint -G3")
            ax.legend(fontsize=8, loc="lower right")
        ax.set_xlabel(f"{names[0]} [{cx.shown_unit}]")
        ax.set_ylabel(f"{names[1]} [{cy.shown_unit}]")
        ax.set_title("phase portrait", fontsize=10)
        ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)


# --------------------------------------------------------------------------
# bifurcation diagrams
# --------------------------------------------------------------------------
_SPECIAL_STYLE = {"SN": ("o", "tab:red"), "GR": ("s", "tab:green"), "MS": ("d", "tab:olive"), "PD": ("^", "tab:purple"),
                  "NS": ("v", "tab:brown"), "EP": ("x", "k")}


def _segments_by_stability(x, y, stable):
    """Split a polyline into runs of equal stability (shared end points)."""
    runs = []
    start = 0
    for i in range(1, len(x) + 1):
        if i == len(x) or stable[i] != stable[start]:
            a, b = start, min(i, len(x) - 1)
            runs.append((x[a:b + 1], y[a:b + 1], bool(stable[start])))
            start = i
    return runs


def draw_branch(ax, br, xname, yname, *, color="k", label_points=True, name=None):
    """Draw one branch (dict from :func:`hybridcont.io.hdf5.read_branch`) on ``ax``."""
    pts = br["points"]
    par = br["attrs"].get("parameter")
    xk = "param" if xname in (None, par) else xname
    if xk not in pts or yname not in pts:
        known = [k for k in pts if k not in ("index", "stable", "n_unstable", "signature", "label", "multipliers")]
        raise InputError(f"branch {br['name']} has no monitor '{xname if xk != 'param' else par}' or '{yname}'; "
                         f"monitors: {', '.join(known)}")
    x = np.asarray(pts[xk], float)
    y = np.asarray(pts[yname], float)
    st = np.asarray(pts["stable"]).astype(bool)
    first = True
    for xs, ys, s in _segments_by_stability(x, y, st):
        ax.plot(xs, ys, "-" if s else "--", color=color, lw=1.3 if s else 1.0,
                label=(name or br["name"]) if first else None)
        first = False
    if label_points:
        counts = {}
        for sp in br["special"]:
            lab = sp["label"]
            if lab == "EP":
                continue
            counts[lab] = counts.get(lab, 0) + 1
            mk, col = _SPECIAL_STYLE.get(lab, ("*", "tab:orange"))
            i = int(sp["index"])
            if i >= len(x):
                continue
            ax.plot(x[i], y[i], mk, color=col, ms=6, mfc="none" if lab in ("GR", "MS") else col)
            ax.annotate(f"{lab}{counts[lab]}", (x[i], y[i]), textcoords="offset points", xytext=(4, 4), fontsize=7,
                        color=col)


def plot_branch_file(path, png, *, x=None, ys=("Tc",), branch=None, title=None):
    """Bifurcation diagram(s) of a continuation file: one panel per monitor in ``ys``."""
    from ..io.hdf5 import list_branches, read_branch

    names = list_branches(path)
    if not names:
        raise InputError(f"{path} holds no branches")
    if branch is not None and branch not in names:
        raise InputError(f"{path} has no branch '{branch}'; branches: {', '.join(names)}")
    sel = [branch] if branch else names
    brs = [read_branch(path, nm) for nm in sel]
    ys = list(ys)
    plt = _mpl()
    fig, axes = plt.subplots(len(ys), 1, figsize=(9, 3.6 * len(ys)), sharex=True, squeeze=False)
    colors = ["k", "tab:blue", "tab:red", "tab:green", "tab:purple"]
    for j, yname in enumerate(ys):
        ax = axes[j, 0]
        for k, br in enumerate(brs):
            draw_branch(ax, br, x, yname, color=colors[k % len(colors)], name=br["name"])
        unit = _unit_of(brs[0], yname)
        ax.set_ylabel(f"{yname} [{unit}]" if unit else yname)
        ax.grid(alpha=0.3)
    par = brs[0]["attrs"].get("parameter")
    xl = x or par
    xunit = brs[0]["attrs"].get("unit", "") if xl == par else _unit_of(brs[0], xl)
    axes[-1, 0].set_xlabel(f"{xl} [{xunit}]" if xunit else xl)
    axes[0, 0].plot([], [], "k-", label="stable")
    axes[0, 0].plot([], [], "k--", label="unstable")
    axes[0, 0].legend(fontsize=8, loc="best")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return save_figure(fig, png)


_MON_UNITS = {"Vavg": "mm/s", "Tc": "ms", "Tc_k2": "ms", "Tc_k3": "ms", "T_stick": "ms", "Xr_max": "mm", "period": "ms"}


def _unit_of(br, name):
    units = br["attrs"].get("monitor_units")
    if isinstance(units, str):
        import json

        try:
            return json.loads(units).get(name, "")
        except ValueError:
            pass
    return _MON_UNITS.get(name, "")


def plot_phase_portraits(path, png, *, labels=("GR",), branch=None, coords=("Xr", "Vr")):
    """Phase portraits of the stored profiles of labelled points, contact boundaries drawn."""
    items = [(prob, prof, pname, par, br["attrs"].get("unit", ""))
             for _, br, prob, pname, par, prof in _stored_profiles(path, branch, labels, "phase portraits")]
    if not items:
        raise InputError(f"{path}: no stored profiles for points labelled {', '.join(labels)}")
    plt = _mpl()
    ncol = min(4, len(items))
    nrow = (len(items) + ncol - 1) // ncol
    fig, axes = plt.subplots(nrow, ncol, figsize=(3.6 * ncol, 3.2 * nrow), squeeze=False)
    for k, (prob, prof, lab, par, unit) in enumerate(items):
        ax = axes[k // ncol, k % ncol]
        pv = np.array(prof["parameters"], float)
        cx, cy = (prob.coordinates[c] for c in coords)
        for Z, mode in zip(prof["segments"], prof["modes"]):
            vals = prob.coordinate_values(Z, pv, list(coords))
            contact = prob.tags(mode).get("contact", "")
            col = {"Ck2": "tab:red", "Ck3": "tab:blue"}.get(contact, "k")
            ax.plot(from_si(vals[coords[0]], cx.shown_unit), from_si(vals[coords[1]], cy.shown_unit), color=col, lw=1)
        pd = prob.system.param_dict(pv)
        if "G2" in pd and "G3" in pd:
            ax.axvline(from_si(pd["G2"], cx.shown_unit), color="tab:red", ls="--", lw=0.8)
            ax.axvline(-from_si(pd["G3"], cx.shown_unit), color="tab:blue", ls="--", lw=0.8)
        ax.set_title(f"{lab}: {par:.6g} {unit}", fontsize=9)
        ax.set_xlabel(f"{coords[0]} [{cx.shown_unit}]", fontsize=8)
        ax.set_ylabel(f"{coords[1]} [{cy.shown_unit}]", fontsize=8)
        ax.grid(alpha=0.3)
    for k in range(len(items), nrow * ncol):
        axes[k // ncol, k % ncol].axis("off")
    fig.tight_layout()
    return save_figure(fig, png)


# --------------------------------------------------------------------------
# displacement per forcing period: time histories of steady states and of stored orbit profiles
# --------------------------------------------------------------------------
def _per_period(t, y, marks):
    """Change of ``y`` over each interval between consecutive ``marks`` (linear interpolation)."""
    ym = np.interp(marks, t, y)
    return np.diff(ym)


def _draw_history_row(axes, t_ms, cols, units, marks_ms, modes, problem, label, relative=("Xc",), shade=True,
                      legend=False):
    """One row of panels: the coordinates ``cols`` (dict name -> display values) against time,
    forcing periods marked and numbered; written in per period: the change for the coordinates
    in ``relative`` (drift: the capsule's displacement), the maximum for the others."""
    spec = problem.plot_spec.get("shade", {}) if shade else {}
    for ax, (name, y) in zip(axes, cols.items()):
        ax.plot(t_ms, y, color="k", lw=1.0)
        if spec:
            _shade(ax, t_ms, modes, problem, spec)
        for m in marks_ms:
            ax.axvline(m, color="0.45", ls=":", lw=0.8)
        if name in relative:
            texts = [f"{d:+.3g}" for d in _per_period(t_ms, y, marks_ms)]
        else:
            texts = [f"max {np.max(y[(t_ms >= a) & (t_ms <= b)], initial=-np.inf):.4g}"
                     for a, b in zip(marks_ms[:-1], marks_ms[1:])]
        top = ax.get_ylim()[1]
        for j, txt in enumerate(texts):
            ax.text(0.5 * (marks_ms[j] + marks_ms[j + 1]), top, f"{j + 1}: {txt}", ha="center", va="bottom",
                    fontsize=7, color="tab:blue")
        unit = f" [{units[name]}]" if units[name] else ""
        ax.set_ylabel(f"{name}{unit}", fontsize=8)
        ax.grid(alpha=0.3)
        if legend and spec and ax is axes[0]:
            ax.legend(loc="lower right", fontsize=7)
    axes[0].set_title(label, fontsize=9, loc="left", pad=12)


def plot_displacement_histories(runs, problem, path, *, periods: int = 4, coords=("Xc", "Xr"), relative=("Xc",),
                                samples_per_period: int = 400, title: str | None = None):
    """Time histories of the last ``periods`` forcing periods of several simulations, one row per
    run (the paper's Fig. 9b-d): ``coords`` (default capsule displacement Xc and Xr; those in
    ``relative`` are drawn from their value at the window's start) with every forcing period marked and the change of each coordinate
    over each period written in (a period-2 orbit alternates).

    ``runs``: list of (label, SimulationResult recorded with segments).  Returns (path, data):
    per run its label, steady period k, and ``displacement_per_period`` of the first coordinate."""
    coords = [c for c in coords if c in problem.coordinates]
    if not coords:
        raise InputError(f"problem {problem.name} has none of the coordinates to plot; "
                         f"known: {', '.join(problem.coordinates)}")
    plt = _mpl()
    fig, axes = plt.subplots(len(runs), len(coords), figsize=(6.2 * len(coords), 2.6 * len(runs) + 0.6),
                             squeeze=False)
    data = []
    for r, (label, res) in enumerate(runs):
        if not res.segments:
            raise InputError(f"{label}: the simulation recorded no segments")
        pt = np.asarray(res.poincare_t, float)
        if len(pt) < periods + 1:
            raise InputError(f"{label}: only {len(pt)} forcing periods simulated; {periods + 1} needed")
        marks = pt[-periods - 1:]
        t = np.linspace(marks[0], marks[-1], samples_per_period * periods)
        ev = np.array([sg.t1 for sg in res.segments if marks[0] <= sg.t1 <= marks[-1]])
        t = np.unique(np.concatenate([t, ev, np.nextafter(ev, -np.inf)]))
        t = t[(t >= marks[0]) & (t <= marks[-1])]
        Z, modes = res.sample(t)
        vals = problem.coordinate_values(Z, res.pvec, coords)
        units = {c: problem.coordinates[c].shown_unit for c in coords}
        cols = {c: from_si(vals[c], units[c]) for c in coords}
        for c in coords:
            if c in relative:
                cols[c] = cols[c] - np.interp(marks[0], t, cols[c])
        sec = problem.seconds(res.pvec) * 1e3
        t_ms = (t - marks[0]) * sec
        marks_ms = (marks - marks[0]) * sec
        k = res.steady.k if res.steady is not None else None
        _draw_history_row(axes[r], t_ms, cols, units, marks_ms, modes, problem,
                          f"{label}" + (f" (period {k})" if k else " (no periodic steady state)"), relative=relative,
                          legend=r == 0)
        data.append({"label": label, "k": k, "coordinate": coords[0], "unit": units[coords[0]],
                     "displacement_per_period": [float(v) for v in _per_period(t_ms, cols[coords[0]], marks_ms)]})
    for ax in axes[-1]:
        ax.set_xlabel("time in the window [ms] (dotted: forcing periods)")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path), data


def _match_points(br, labels):
    """Indices and names (label + number on the branch, e.g. PD2) of special points matching
    ``labels`` (a bare label matches all of its points; ``#12`` is the point of index 12)."""
    counts = {}
    out = []
    pts = br["points"]
    for lab in labels:
        t = str(lab).lstrip("#")
        if t.isdigit() and "index" in pts:
            j = np.nonzero(np.asarray(pts["index"]) == int(t))[0]
            if j.size:
                out.append((int(t), f"#{t}", float(pts["param"][j[0]])))
    for sp in br["special"]:
        lab = sp["label"]
        counts[lab] = counts.get(lab, 0) + 1
        nm = f"{lab}{counts[lab]}"
        if lab in labels or nm in labels:
            out.append((int(sp["index"]), nm, float(sp["param"])))
    return out


def _stored_profiles(path, branch, labels, what):
    """(branch name, branch, problem, point name, parameter value, profile) for every stored
    profile of a point matching ``labels`` (see :func:`_match_points`) in the branches of ``path``
    (or only ``branch``); the problem is loaded from the folder each branch records."""
    from ..io.hdf5 import list_branches, read_branch, read_profile
    from ..model.problem import load_problem

    for nm in [branch] if branch else list_branches(path):
        br = read_branch(path, nm)
        prob_path = br["attrs"].get("problem_path")
        if not prob_path:
            raise InputError(f"{path}: branch {nm} does not record its problem folder; cannot draw {what}")
        prob = None
        for idx, pname, par in _match_points(br, labels):
            if idx in br["profiles"]:
                prob = prob or load_problem(prob_path)
                yield nm, br, prob, pname, par, read_profile(path, nm, idx)


def profile_history(problem, prof, coords=("Xc", "Xr"), repeat: int = 1):
    """Time history of a stored orbit profile (see :func:`hybridcont.io.hdf5.read_profile`) over
    ``repeat`` orbit periods: dict with ``t`` (model time from the orbit's start), SI coordinate
    values, ``modes``, the forcing-period marks ``marks`` (model time; the starts of forcing
    periods: ends of segments leaving through the Poincare transition) and ``k`` (forcing periods
    per orbit period).  Drift coordinates continue from period to period."""
    sys_ = problem.system
    pv = np.array(prof["parameters"], float)
    pf = sys_.period_function()
    Tf = float(pf(pv)) if pf is not None else None
    durs = np.asarray(prof["durations"], float)
    P = float(durs.sum())
    k = int(round(P / Tf)) if Tf else 1
    starts = np.concatenate([[0.0], np.cumsum(durs)[:-1]])
    ts, Zs, ms, marks = [], [], [], []
    periodic = np.asarray(sys_.periodic_mask, bool)
    z_first = np.asarray(prof["segments"][0][0], float)
    z_last = np.asarray(prof["segments"][-1][-1], float)
    shift = np.where(periodic, 0.0, z_last - z_first)  # drift per orbit period (only drift states)
    exits = prof.get("exits") or [None] * len(durs)
    vias = prof.get("vias") or [[] for _ in durs]
    for rep in range(repeat):
        for i, (Z, tau) in enumerate(zip(prof["segments"], prof["tau"])):
            ts.append(rep * P + starts[i] + np.asarray(tau, float) * durs[i])
            Zs.append(np.asarray(Z, float) + rep * shift)
            ms.extend([prof["modes"][i]] * len(tau))
            names = [exits[i]] + [v[0] if isinstance(v, (list, tuple)) and v else v for v in (vias[i] or [])]
            if sys_.poincare is not None and sys_.poincare in names:
                marks.append(rep * P + starts[i] + durs[i])
    t = np.concatenate(ts)
    Z = np.vstack(Zs)
    if not marks and Tf:
        marks = list(np.arange(0.0, repeat * P + 1e-12, Tf))
    vals = problem.coordinate_values(Z, pv, [c for c in coords if c in problem.coordinates])
    return {"t": t, "values": vals, "modes": np.array(ms, dtype=object), "marks": np.array(sorted(marks)), "k": k,
            "period": P, "forcing_period": Tf, "pvec": pv}


def plot_profiles(path, png, *, labels=("PD",), branch=None, coords=("Xc", "Xr"), relative=("Xc",), repeat: int = 2):
    """Time histories of the stored orbit profiles of labelled points of a continuation file
    over ``repeat`` orbit periods, one row per point: capsule displacement Xc (from the orbit's
    start) and Xr, every forcing period marked, the displacement over each forcing period written
    in (a period-2 orbit alternates).  Returns (path, data per point)."""
    items = [(nm, pname, par, br["attrs"].get("parameter"), br["attrs"].get("unit", ""), prob, prof, br)
             for nm, br, prob, pname, par, prof in _stored_profiles(path, branch, labels, "profiles")]
    if not items:
        raise InputError(f"{path}: no stored profiles for points {', '.join(labels)}")
    coords0 = [c for c in coords if c in items[0][5].coordinates]
    plt = _mpl()
    fig, axes = plt.subplots(len(items), len(coords0), figsize=(6.2 * len(coords0), 2.6 * len(items) + 0.6),
                             squeeze=False)
    data = []
    for r, (bn, pname, par, parname, unit, prob, prof, br) in enumerate(items):
        h = profile_history(prob, prof, coords0, repeat=repeat)
        units = {c: prob.coordinates[c].shown_unit for c in coords0}
        cols = {c: from_si(h["values"][c], units[c]) for c in coords0}
        sec = prob.seconds(h["pvec"]) * 1e3
        t_ms = h["t"] * sec
        marks_ms = h["marks"] * sec
        if len(marks_ms) and marks_ms[0] > t_ms[0] + 1e-9:
            marks_ms = np.concatenate([[t_ms[0]], marks_ms])
        if len(marks_ms) and marks_ms[-1] < t_ms[-1] - 1e-9:
            marks_ms = np.concatenate([marks_ms, [t_ms[-1]]])
        lab = f"{bn} {pname}: {parname} = {par:.6g} {unit}".rstrip() + f", period {h['k']}"
        _draw_history_row(axes[r], t_ms, cols, units, marks_ms, h["modes"], prob, lab, relative=relative,
                          legend=r == 0)
        first = coords0[0]
        data.append({"branch": bn, "point": pname, "param": par, "k": h["k"], "coordinate": first,
                     "unit": units[first], "displacement_per_period":
                         [float(v) for v in _per_period(t_ms, cols[first], marks_ms)]})
    for ax in axes[-1]:
        ax.set_xlabel(f"time from the orbit's start [ms], {repeat} orbit period(s) (dotted: forcing periods)")
    fig.tight_layout()
    return save_figure(fig, png), data
