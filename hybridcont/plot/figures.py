"""Plots (matplotlib, Agg backend: PNG files, no screen needed)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..io.branches import monitor_names, point_names, run_plot_options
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
    from ..io.outputs import atomic_output

    try:
        with atomic_output(path, what="plot") as tmp:  # never half a PNG, even when interrupted
            fig.savefig(tmp, dpi=130, format=path.suffix.lstrip(".").lower() or "png")
    finally:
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


def _axis_label(name, unit):
    return f"{name} [{unit}]" if unit else name


def _time_label(unit, what="time"):
    return f"{what} [{unit}]" if unit else f"{what} (model time)"


def _broken_at(t, values, jumps):
    """``values`` (dict of arrays over ``t``) with NaN inserted after every time in ``jumps``,
    so that lines are not drawn across resets (impacts, phase wraps)."""
    if not len(jumps):
        return t, values
    # the sample at an event time may belong to either side: cut before and after it
    k = np.concatenate([np.searchsorted(t, jumps, side="left"), np.searchsorted(t, jumps, side="right")])
    k = np.unique(k[(k > 0) & (k < len(t))])
    t2 = np.insert(t, k, np.nan)
    return t2, {n: np.insert(np.asarray(v, float), k, np.nan) for n, v in values.items()}


def _phase_portrait(ax, problem, pvec, series, *, names=None, legend=True, fontsize=None):
    """Draw a phase portrait of ``names`` (default the problem's phase coordinates): ``series``
    is a list of (dict coordinate -> SI values, colour) pieces; reference lines from the
    problem's ``phase_lines`` when ``names`` are its phase coordinates."""
    declared = problem.phase_coordinates()
    names = list(names or declared)
    if len(names) < 2:
        ax.axis("off")
        return
    cx, cy = (problem.coordinates[n] for n in names)
    for vals, col in series:
        ax.plot(from_si(vals[names[0]], cx.shown_unit), from_si(vals[names[1]], cy.shown_unit), lw=0.9,
                color=col or "k")
    labelled = False
    for axis, value, label, colour in (problem.phase_lines(pvec) if names == declared else ()):
        c = cx if axis == "x" else cy
        (ax.axvline if axis == "x" else ax.axhline)(from_si(value, c.shown_unit), color=colour, ls="--", lw=1,
                                                    label=label)
        labelled = labelled or bool(label)
    if legend and labelled:
        ax.legend(fontsize=8, loc="lower right")
    ax.set_xlabel(_axis_label(names[0], cx.shown_unit), fontsize=fontsize)
    ax.set_ylabel(_axis_label(names[1], cy.shown_unit), fontsize=fontsize)
    ax.grid(alpha=0.3)


def plot_time_history(result, problem, path, *, periods: int | None = 5, samples_per_period: int = 400,
                      title: str | None = None):
    """Time histories of the problem's plot panels (``plot_spec['panels']``, default its first
    coordinates) over the last ``periods`` forcing periods, shaded by the mode tags the problem
    declares, and its phase portrait with the reference lines it declares."""
    sys_ = problem.system
    pv = result.pvec
    if not result.segments:
        raise InputError("nothing to plot: the simulation recorded no segments")
    t_end = result.t_final
    pt = result.poincare_t
    if periods is not None and len(pt) > periods:
        t_start = pt[-periods - 1]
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
    factor, tunit = problem.time_axis(pv)
    tt = t * factor
    plt = _mpl()
    fig = plt.figure(figsize=(12, 7.5))
    gs = fig.add_gridspec(len(panels), 2, width_ratios=[2.3, 1])
    axes = []
    for k, (kind, name) in enumerate(panels):
        ax = fig.add_subplot(gs[k, 0], sharex=axes[0] if axes else None)
        if kind == "coord":
            c = problem.coordinates[name]
            y, label = from_si(coords[name], c.shown_unit), _axis_label(name, c.shown_unit)
        else:
            unit, disp = sys_.output_units.get(name, ("", ""))
            y, label = from_si(outs[name], disp), _axis_label(name, disp)
        ax.plot(tt, y, lw=1.0, color="k")
        _shade(ax, tt, modes, problem, shade)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        axes.append(ax)
    axes[-1].set_xlabel(_time_label(tunit))
    if shade and any(ax.get_legend_handles_labels()[0] for ax in axes[:1]):
        axes[0].legend(loc="upper left", fontsize=8)
    ax = fig.add_subplot(gs[:, 1])
    names = problem.phase_coordinates()
    if len(names) >= 2:
        tb, vals = _broken_at(t, {n: coords[n] for n in names}, ev)
        _phase_portrait(ax, problem, pv, [(vals, "k")])
        ax.set_title("phase portrait", fontsize=10)
    else:  # a one-state problem has no phase plane
        ax.axis("off")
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


def _branch_xy(br, xname, yname):
    pts = br["points"]
    par = br["attrs"].get("parameter")
    xk = "param" if xname in (None, par) else xname
    if xk not in pts or yname not in pts:
        known = [par, *monitor_names(br)]
        raise InputError(f"branch {br['name']} has no monitor '{xname if xk != 'param' else par}' or '{yname}'; "
                         f"monitors: {', '.join(str(k) for k in known)}")
    return np.asarray(pts[xk], float), np.asarray(pts[yname], float), np.asarray(pts["stable"]).astype(bool)


def _place_labels(ax, items, fontsize=7):
    """Write ``items`` (x, y, text, colour) next to their points without overlaps: each label
    takes the first of a ring of offsets whose box meets no earlier label (display space)."""
    fig = ax.figure
    trans = ax.transData
    px = fig.dpi / 72.0
    placed = []
    offsets = [(4, 4), (4, -11), (-6, 8), (-6, -14), (4, 16), (4, -23), (-6, 20), (-6, -26), (4, 28), (4, -35)]
    for x, y, text, colour in sorted(items, key=lambda it: (it[0], it[1])):
        X, Y = trans.transform((x, y))
        w, h = 0.62 * fontsize * len(text) * px, 1.1 * fontsize * px
        choice = offsets[0]
        for dx, dy in offsets:
            x0 = X + dx * px - (w if dx < 0 else 0)
            y0 = Y + dy * px
            box = (x0, y0, x0 + w, y0 + h)
            if not any(b[0] < box[2] and box[0] < b[2] and b[1] < box[3] and box[1] < b[3] for b in placed):
                choice = (dx, dy)
                placed.append(box)
                break
        else:
            placed.append((X, Y, X + w, Y + h))
        far = abs(choice[1]) > 12
        ax.annotate(text, (x, y), textcoords="offset points", xytext=choice, fontsize=fontsize, color=colour,
                    ha="right" if choice[0] < 0 else "left", va="bottom" if choice[1] >= 0 else "top",
                    arrowprops={"arrowstyle": "-", "color": colour, "lw": 0.5, "shrinkA": 0, "shrinkB": 3}
                    if far else None)


def draw_branch(ax, br, xname, yname, *, color="k", label_points=True, name=None, numbering=None, names=None,
                named=None, window=None):
    """Draw one branch (dict from :func:`hybridcont.io.hdf5.read_branch`) on ``ax``: stable
    solid, unstable dashed, special points marked and named (see :func:`point_names`); with
    ``window`` = (xmin, xmax) only the points inside it are named.  Returns the (x, y, label,
    name) of the special points drawn."""
    x, y, st = _branch_xy(br, xname, yname)
    first = True
    for xs, ys, s in _segments_by_stability(x, y, st):
        ax.plot(xs, ys, "-" if s else "--", color=color, lw=1.3 if s else 1.0,
                label=name if first and name else None)
        first = False
    drawn, texts = [], []
    for j, lab, nm in point_names(br, numbering=numbering, names=names, named=named):
        mk, col = _SPECIAL_STYLE.get(lab, ("*", "tab:orange"))
        ax.plot(x[j], y[j], mk, color=col, ms=6, mfc="none" if lab in ("GR", "MS") else col)
        drawn.append((x[j], y[j], lab, nm))
        if nm and label_points and (window is None or window[0] <= x[j] <= window[1]):
            texts.append((x[j], y[j], nm, col))
    if texts:
        _place_labels(ax, texts)
    return drawn


def _crowded_windows(pts, xspan, yspan, *, gap=0.02, near=0.05, most=2):
    """x windows (lo, hi) where the names of special points would pile up: groups of points
    closer than ``gap`` x span to each other along x, ranked by how many of their points have a
    neighbour closer than ``near`` (in axis fractions of both spans), at most ``most``."""
    if len(pts) < 2 or not xspan > 0:
        return []
    pts = sorted(pts)
    groups, cur = [], [pts[0]]
    for q in pts[1:]:
        if q[0] - cur[-1][0] <= gap * xspan:
            cur.append(q)
        else:
            groups.append(cur)
            cur = [q]
    groups.append(cur)
    ys = yspan or 1.0
    scored = []
    for g in groups:
        crowded = sum(1 for i, a in enumerate(g) if any(
            j != i and abs(a[0] - b[0]) / xspan < near and abs(a[1] - b[1]) / ys < near for j, b in enumerate(g)))
        if crowded:
            scored.append((-crowded, -len(g), g[0][0], (g[0][0], g[-1][0])))
    return [w for *_, w in sorted(scored)[:most]]


def _draw_row(fig, cell, brs, x, yname, colors, *, numbering=None, names=None, named=None, zoom=True):
    """One row of a diagram: the main axes with every branch and, where special points cluster
    too closely to be named on the full axis, zoom panels beside it (the paper's insets).
    Returns the main axes."""
    many = len(brs) > 1
    xy = [_branch_xy(br, x, yname)[:2] for br in brs]
    xs_all = np.concatenate([a for a, _ in xy])
    ys_all = np.concatenate([b for _, b in xy])
    fin = np.isfinite(xs_all) & np.isfinite(ys_all)
    xspan = float(np.ptp(xs_all[fin])) if fin.any() else 0.0
    yspan = float(np.ptp(ys_all[fin])) if fin.any() else 0.0
    specials = [(xv[j], yv[j]) for br, (xv, yv) in zip(brs, xy)
                for j, _, nm in point_names(br, numbering=numbering, names=names, named=named) if nm]
    windows = []
    if zoom and len(specials) >= 2:
        # everything happens in a small part of the range (e.g. a period-doubling window): zoom on it
        lo, hi = min(s[0] for s in specials), max(s[0] for s in specials)
        if 0 < hi - lo < 0.15 * xspan:
            windows.append((lo, hi))
        windows += [w for w in _crowded_windows(specials, xspan, yspan) if w not in windows]
        windows = windows[:2]
    if windows:
        sub = cell.subgridspec(len(windows), 2, width_ratios=[2.7, 1.25], wspace=0.18, hspace=0.35)
        ax = fig.add_subplot(sub[:, 0])
        zooms = [fig.add_subplot(sub[i, 1]) for i in range(len(windows))]
    else:
        ax, zooms = fig.add_subplot(cell), []
    drawn = [draw_branch(ax, br, x, yname, color=colors[k % len(colors)], name=br["name"] if many else None,
                         numbering=numbering, names=names, named=named, label_points=False) for k, br in enumerate(brs)]
    tags = "abcdefgh"
    lims = ax.get_xlim(), ax.get_ylim()
    outside = [(px_, py_, nm, _SPECIAL_STYLE.get(lab, ("*", "tab:orange"))[1]) for pts in drawn
               for px_, py_, lab, nm in pts if nm and not any(lo <= px_ <= hi for lo, hi in windows)]
    for n, ((lo, hi), axz) in enumerate(zip(windows, zooms)):
        pad = max(0.3 * (hi - lo), 0.004 * xspan)
        a, b = lo - pad, hi + pad
        inside = fin & (xs_all >= a) & (xs_all <= b)
        ya, yb = float(np.min(ys_all[inside])), float(np.max(ys_all[inside]))
        ypad = 0.15 * (yb - ya) or 0.05 * (abs(ya) or 1.0)
        for k, br in enumerate(brs):
            draw_branch(axz, br, x, yname, color=colors[k % len(colors)], numbering=numbering, names=names, named=named,
                        label_points=False)
        axz.set_xlim(a, b)
        axz.set_ylim(ya - ypad, yb + ypad)
        axz.tick_params(labelsize=6)
        axz.grid(alpha=0.3)
        axz.set_title(f"({tags[n]}) {a:.6g} - {b:.6g}", fontsize=7, loc="left")
        ax.add_patch(_mpl().Rectangle((a, ya - ypad), b - a, yb - ya + 2 * ypad, fill=False, ec="0.45", lw=0.8))
        ax.annotate(f"({tags[n]})", (b, yb + ypad), fontsize=7, color="0.35")
        _place_labels(axz, [(px_, py_, nm, _SPECIAL_STYLE.get(lab, ("*", "tab:orange"))[1]) for pts in drawn
                            for px_, py_, lab, nm in pts if nm and a <= px_ <= b])
    ax.set_xlim(*lims[0])
    ax.set_ylim(*lims[1])
    ax.grid(alpha=0.3)
    _place_labels(ax, outside)
    return ax


def default_monitors(br) -> list:
    """The monitors a diagram of ``br`` shows when the user names none: the run file's
    ``[plot] y``, else what the branch's problem declares (``plot_spec['diagram']``), else its
    first monitor that varies along the branch."""
    avail = monitor_names(br)
    run_y = [m for m in (run_plot_options(br).get("y") or []) if m in avail]
    if run_y:
        return run_y
    prob_path = br["attrs"].get("problem_path")
    if prob_path:
        from ..errors import HybridContError
        from ..model.problem import load_problem

        try:
            declared = [m for m in load_problem(prob_path).plot_spec.get("diagram", ()) if m in avail]
        except HybridContError:
            declared = []
        if declared:
            return declared
    # in the problem's order of its monitors (the file lists them alphabetically); a monitor that
    # is an affine function of the parameter (the period of a forced orbit, a clock's maximum)
    # only after those that carry information
    try:
        order = list(json.loads(br["attrs"].get("monitor_units") or "{}"))
    except (TypeError, ValueError):
        order = []
    avail = [m for m in order if m in avail] + [m for m in avail if m not in order]
    par = np.asarray(br["points"]["param"], float)
    varying, affine = [], []
    for m in avail:
        v = np.asarray(br["points"][m], float)
        ok = np.isfinite(v) & np.isfinite(par)
        v, x = v[ok], par[ok]
        if not len(v) or np.ptp(v) <= 1e-9 * (1.0 + np.max(np.abs(v))):
            continue
        A = np.column_stack([x, np.ones_like(x)])
        resid = v - A @ np.linalg.lstsq(A, v, rcond=None)[0]
        (affine if np.max(np.abs(resid)) <= 1e-9 * (1.0 + np.max(np.abs(v))) else varying).append(m)
    return (varying or affine or avail)[:1]


_MEANING = {"SN": "fold (SN)", "GR": "grazing (GR)", "MS": "mode-sequence change (MS)", "PD": "period doubling (PD)",
            "NS": "Neimark-Sacker (NS)", "BP": "branch point (BP)", "CP": "cusp (CP)"}


def plot_branch_file(path, png, *, x=None, ys=None, branch=None, title=None, numbering=None, names=None,
                     named=None, insets=True):
    """Bifurcation diagram(s) of a continuation file: one panel per monitor in ``ys`` (default:
    see :func:`default_monitors`), axes labelled with units, stable branches solid and unstable
    dashed, special points named (see :func:`point_names`), and an inset wherever special points
    cluster too closely to be named on the full axis."""
    from ..io.hdf5 import read_branches

    brs = [b for b in read_branches(path, branch) if len(b["points"].get("param", ()))]
    if not brs:
        raise InputError(f"{path}: no points in {'branch ' + branch if branch else 'its branches'}; nothing to plot")
    ys = list(ys) if ys else default_monitors(brs[0])
    if not ys:
        raise InputError(f"{path}: branch {brs[0]['name']} records no monitors to plot")
    plt = _mpl()
    fig = plt.figure(figsize=(12, 4.2 * len(ys)))
    gs = fig.add_gridspec(len(ys), 1, hspace=0.3)
    colors = ["k", "tab:blue", "tab:red", "tab:green", "tab:purple"]
    par = brs[0]["attrs"].get("parameter")
    xl = x or par
    xunit = brs[0]["attrs"].get("unit", "") if xl == par else _unit_of(brs[0], xl)
    axes = np.empty((len(ys), 1), dtype=object)
    for j, yname in enumerate(ys):
        ax = _draw_row(fig, gs[j, 0], brs, x, yname, colors, numbering=numbering, names=names, named=named, zoom=insets)
        unit = _unit_of(brs[0], yname)
        ax.set_ylabel(f"{yname} [{unit}]" if unit else yname)
        ax.set_xlabel(f"{xl} [{xunit}]" if xunit else xl)
        axes[j, 0] = ax
    ax0 = axes[0, 0]
    ax0.plot([], [], "k-", lw=1.3, label="stable (solid)")
    ax0.plot([], [], "k--", lw=1.0, label="unstable (dashed)")
    seen = {lab for br in brs for _, lab, _ in point_names(br, numbering=numbering, names=names, named=named)}
    for lab in sorted(seen):
        mk, col = _SPECIAL_STYLE.get(lab, ("*", "tab:orange"))
        ax0.plot([], [], mk, color=col, ms=6, ls="none", mfc="none" if lab in ("GR", "MS") else col,
                 label=_MEANING.get(lab, lab))
    handles, labels = ax0.get_legend_handles_labels()
    height = 4.2 * len(ys)
    rows = 1 + (len(labels) - 1) // 4
    title_h = 0.3 if title else 0.0
    top = 1.0 - (0.1 + 0.17 * rows + title_h) / height
    fig.legend(handles, labels, loc="upper center", ncol=min(4, len(labels)), fontsize=7, frameon=False,
               bbox_to_anchor=(0.5, 1.0 - title_h / height))
    if title:
        fig.suptitle(title, fontsize=10, y=1.0)
    fig.subplots_adjust(left=0.07, right=0.98, bottom=0.45 / height + 0.03, top=top)
    return save_figure(fig, png)


def _unit_of(br, name):
    """Display unit of monitor ``name`` as the branch file records it ('' if it does not)."""
    units = br["attrs"].get("monitor_units")
    if isinstance(units, str):
        import json

        try:
            return json.loads(units).get(name, "") or ""
        except ValueError:
            pass
    return ""


def _mode_colour(problem, mode, default="k"):
    """The colour the problem's ``shade`` declaration gives a mode (``default`` if none)."""
    tags = problem.tags(mode)
    for factor, levels in problem.plot_spec.get("shade", {}).items():
        hit = levels.get(tags.get(factor))
        if hit:
            return hit[1]
    return default


def plot_phase_portraits(path, png, *, labels=("GR",), branch=None, coords=None):
    """Phase portraits of the stored profiles of labelled points: the problem's phase
    coordinates (or ``coords``), segments coloured by the mode tags it shades, its reference
    lines drawn."""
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
        names = list(coords) if coords is not None else prob.phase_coordinates()
        missing = [c for c in names if c not in prob.coordinates]
        if missing or len(names) != 2:
            raise InputError(f"phase portraits need two coordinates of problem {prob.name} (got "
                             f"{', '.join(names) or 'none'}); coordinates: {', '.join(prob.coordinates)}")
        series = [(prob.coordinate_values(Z, pv, names), _mode_colour(prob, mode))
                  for Z, mode in zip(prof["segments"], prof["modes"])]
        _phase_portrait(ax, prob, pv, series, names=names, legend=False, fontsize=8)
        ax.set_title(f"{lab}: {par:.6g} {unit}".rstrip(), fontsize=9)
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


def _history_coordinates(problem, coords, relative):
    """The coordinates of a history plot and those drawn relative to the window's start, from
    the arguments or the problem's declarations; InputError if none of them is a coordinate."""
    names = list(coords) if coords is not None else problem.history_coordinates()
    missing = [c for c in names if c not in problem.coordinates]
    if missing or not names:
        raise InputError(f"problem {problem.name} has no coordinate {', '.join(missing) or 'to plot'}; "
                         f"coordinates: {', '.join(problem.coordinates) or 'none'}")
    rel = list(relative) if relative is not None else problem.relative_coordinates()
    return names, [c for c in rel if c in names]


def _draw_history_row(axes, t_ms, cols, units, marks_ms, modes, problem, label, relative=(), shade=True,
                      legend=False):
    """One row of panels: the coordinates ``cols`` (dict name -> display values) against time,
    forcing periods marked and numbered; written in per period: the change for the coordinates
    in ``relative`` (drift coordinates, e.g. a displacement), the maximum for the others."""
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


def plot_displacement_histories(runs, problem, path, *, periods: int = 4, coords=None, relative=None,
                                samples_per_period: int = 400, title: str | None = None):
    """Time histories of the last ``periods`` forcing periods of several simulations, one row per
    run (the paper's Fig. 9b-d): ``coords`` (default the problem's history coordinates; those in
    ``relative``, default its drift coordinates, are drawn from their value at the window's
    start) with every forcing period marked and the change of each coordinate over each period
    written in (a period-2 orbit alternates).

    ``runs``: list of (label, SimulationResult recorded with segments).  Returns (path, data):
    per run its label, steady period k, and ``displacement_per_period`` of the first coordinate."""
    coords, relative = _history_coordinates(problem, coords, relative)
    tunit = ""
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
        factor, tunit = problem.time_axis(res.pvec)
        t_ms = (t - marks[0]) * factor
        marks_ms = (marks - marks[0]) * factor
        k = res.steady.k if res.steady is not None else None
        _draw_history_row(axes[r], t_ms, cols, units, marks_ms, modes, problem,
                          f"{label}" + (f" (period {k})" if k else " (no periodic steady state)"), relative=relative,
                          legend=r == 0)
        data.append({"label": label, "k": k, "coordinate": coords[0], "unit": units[coords[0]],
                     "displacement_per_period": [float(v) for v in _per_period(t_ms, cols[coords[0]], marks_ms)]})
    for ax in axes[-1]:
        ax.set_xlabel(_time_label(tunit, "time in the window") + " (dotted: forcing periods)")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path), data


def _match_points(br, labels):
    """Indices and names (as the diagram names them, e.g. PD2; see :func:`point_names`) of the
    special points matching ``labels`` (a bare label matches all of its points; ``#12`` is the
    point of index 12)."""
    out = []
    pts = br["points"]
    idx = np.asarray(pts.get("index", ()))
    for lab in labels:
        t = str(lab).lstrip("#")
        if t.isdigit() and len(idx):
            j = np.nonzero(idx == int(t))[0]
            if j.size:
                out.append((int(t), f"#{t}", float(pts["param"][j[0]])))
    for j, lab, nm in point_names(br, named="all", end_points=True):
        if lab in labels or nm in labels:
            out.append((int(idx[j]), nm, float(pts["param"][j])))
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


def profile_history(problem, prof, coords=None, repeat: int = 1):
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
    names = problem.history_coordinates() if coords is None else coords
    vals = problem.coordinate_values(Z, pv, [c for c in names if c in problem.coordinates])
    return {"t": t, "values": vals, "modes": np.array(ms, dtype=object), "marks": np.array(sorted(marks)), "k": k,
            "period": P, "forcing_period": Tf, "pvec": pv}


def plot_profiles(path, png, *, labels=("PD",), branch=None, coords=None, relative=None, repeat: int = 2):
    """Time histories of the stored orbit profiles of labelled points of a continuation file
    over ``repeat`` orbit periods, one row per point: the problem's history coordinates (or
    ``coords``; drift coordinates from the orbit's start), every forcing period marked, the
    change of each drift coordinate over each forcing period written in (a period-2 orbit
    alternates).  Returns (path, data per point)."""
    items = [(nm, pname, par, br["attrs"].get("parameter"), br["attrs"].get("unit", ""), prob, prof, br)
             for nm, br, prob, pname, par, prof in _stored_profiles(path, branch, labels, "profiles")]
    if not items:
        raise InputError(f"{path}: no stored profiles for points {', '.join(labels)}")
    coords0, relative = _history_coordinates(items[0][5], coords, relative)
    plt = _mpl()
    fig, axes = plt.subplots(len(items), len(coords0), figsize=(6.2 * len(coords0), 2.6 * len(items) + 0.6),
                             squeeze=False)
    data = []
    for r, (bn, pname, par, parname, unit, prob, prof, br) in enumerate(items):
        h = profile_history(prob, prof, coords0, repeat=repeat)
        units = {c: prob.coordinates[c].shown_unit for c in coords0}
        cols = {c: from_si(h["values"][c], units[c]) for c in coords0}
        factor, tunit = prob.time_axis(h["pvec"])
        t_ms = h["t"] * factor
        marks_ms = h["marks"] * factor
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
        ax.set_xlabel(_time_label(tunit, "time from the orbit's start") +
                      f", {repeat} orbit period(s) (dotted: forcing periods)")
    fig.tight_layout()
    return save_figure(fig, png), data
