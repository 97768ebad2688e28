"""A measured sweep against continuation branches (``hybridcont compare-sweep``).

The sweep quantity and the branch monitor it is compared with come from the problem's
measurement model (:class:`hybridcont.model.measurement.SweepQuantity`).
"""
from __future__ import annotations

import numpy as np

from ..errors import InputError

__all__ = ["sweep_discrepancy", "plot_sweep_discrepancy"]


def _branch_curves(br, parameter, problem):
    """(param in SI, monitor in SI, stable) arrays of a branch read by ``io.read_branch``, or None
    when the branch is continued in another parameter or lacks the monitor."""
    from ..model.units import to_si

    sq = problem.measurement.sweep
    name = br["attrs"].get("parameter")
    pts = br["points"]
    if sq.monitor not in pts or "param" not in pts:
        return None
    x = to_si(np.asarray(pts["param"], float), br["attrs"].get("unit", "") or "")
    q = problem.system.parameter(parameter)
    if name != parameter:
        if name not in q.aliases:
            return None
        x = np.array([q.aliases[name][1](v) for v in x], float)
    y = to_si(np.asarray(pts[sq.monitor], float), sq.monitor_unit)
    st = np.asarray(pts.get("stable", np.ones(len(x))), bool)
    return x, y, st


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


def sweep_discrepancy(sweep, branch_sets, problem) -> dict:
    """Measured sweep (``data.Sweep``) against continuation branches.

    ``branch_sets``: {label: [branch dicts from ``io.read_branch``]} (e.g. "model" and "refit").
    Per measured point and label: the branch value nearest to the measurement among the stable
    branches at that parameter value (``model``), the discrepancy measured - model (SI), and
    ``stable=False`` when only unstable branches cover the point (None when none does).
    Totals: rms and max |discrepancy| over the covered points, and the number of points covered."""
    sq = problem.measurement.sweep
    out = {"sweep": sweep.name, "parameter": sweep.parameter, "monitor": sq.monitor, "points": [], "totals": {}}
    curves = {}
    for label, brs in branch_sets.items():
        cs = [c for c in (_branch_curves(b, sweep.parameter, problem) for b in brs) if c is not None]
        if not cs:
            raise InputError(f"{label}: no branch continued in {sweep.parameter} with monitor {sq.monitor}; "
                             f"continue the model in {sweep.parameter} first")
        curves[label] = cs
    for x0, v in zip(sweep.values, sweep.quantity):
        row = {sweep.parameter: float(x0), "measured": float(v)}
        for label, cs in curves.items():
            vals = [y for c in cs for y in _values_at(x0, *c, True)]
            stable = True
            if not vals:
                vals = [y for c in cs for y in _values_at(x0, *c, False)]
                stable = False if vals else None
            if vals:
                mval = min(vals, key=lambda y: abs(y - v))
                row[label] = {"model": mval, "discrepancy": float(v - mval), "stable": stable,
                              "n_branch_values": len(vals)}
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


def plot_sweep_discrepancy(sweep, rep, branch_sets, path, problem):
    """Measured sweep over the branches of every label (stable solid, unstable dashed, special
    points marked), with the per-point discrepancy in a lower panel."""
    from ..model.units import from_si, to_si
    from ..plot.figures import new_figure, save_figure

    sq = problem.measurement.sweep
    par = sweep.parameter
    pu = problem.system.parameter(par).shown_unit
    qu = sq.monitor_unit

    def X(v):
        return from_si(np.asarray(v, float), pu) if pu else np.asarray(v, float)

    def Y(v):
        return from_si(np.asarray(v, float), qu) if qu else np.asarray(v, float)

    colors = ["tab:blue", "tab:red", "tab:green", "tab:purple"]
    fig, ax = new_figure(2, 1, figsize=(7, 7), sharex=True)
    for (label, brs), col in zip(branch_sets.items(), colors):
        first = True
        for x, y, st in rep["_curves"][label]:
            for i in range(len(x) - 1):
                ls = "-" if st[i] and st[i + 1] else "--"
                ax[0].plot(X(x[i:i + 2]), Y(y[i:i + 2]), ls, color=col, lw=1.3, label=label if first else None)
                first = False
        for b in brs:
            for sp in b.get("special", []):
                if sp.get("label") and sq.monitor in sp and b["attrs"].get("parameter") == par:
                    xv = to_si(float(sp["param"]), b["attrs"].get("unit", "") or "")
                    ax[0].plot(X(xv), sp[sq.monitor], "o", mfc="none", color=col, ms=7)
                    ax[0].annotate(sp["label"], (X(xv), sp[sq.monitor]), fontsize=7, color=col)
        d = [(p[par], p[label]["discrepancy"]) for p in rep["points"] if p[label]["discrepancy"] is not None]
        if d:
            dx, dy = np.array(d).T
            ax[1].plot(X(dx), Y(dy), "o-", color=col, ms=4, label=label)
    ax[0].plot(X(sweep.values), Y(sweep.quantity), "ks", ms=5, label="measured")
    ax[0].set_ylabel(f"{sq.monitor} ({qu})" if qu else sq.monitor)
    ax[0].legend(fontsize=8)
    ax[1].axhline(0, color="k", lw=0.5)
    ax[1].set_ylabel(f"measured - model ({qu})" if qu else "measured - model")
    ax[1].set_xlabel(f"{par} ({pu})" if pu else par)
    ax[1].legend(fontsize=8)
    fig.suptitle(f"sweep {sweep.name} against the continuation branches")
    fig.tight_layout()
    return save_figure(fig, path)
