"""Plots (matplotlib, Agg backend: PNG files, no screen needed)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .errors import InputError
from .units import from_si

__all__ = ["plot_time_history", "new_figure", "save_figure"]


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
    """Draw one branch (dict from :func:`hybridcont.io.read_branch`) on ``ax``."""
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
    from .io import list_branches, read_branch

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
    from .io import list_branches, read_branch, read_profile
    from .problem import load_problem

    names = [branch] if branch else list_branches(path)
    items = []
    for nm in names:
        br = read_branch(path, nm)
        prob_path = br["attrs"].get("problem_path")
        if not prob_path:
            raise InputError(f"{path}: branch {nm} does not record its problem folder; cannot draw phase portraits")
        prob = load_problem(prob_path)
        counts = {}
        for sp in br["special"]:
            counts[sp["label"]] = counts.get(sp["label"], 0) + 1
            if sp["label"] in labels and int(sp["index"]) in br["profiles"]:
                items.append((prob, read_profile(path, nm, int(sp["index"])), f"{sp['label']}{counts[sp['label']]}",
                              sp["param"], br["attrs"].get("unit", "")))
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
