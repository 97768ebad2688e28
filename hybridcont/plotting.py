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
