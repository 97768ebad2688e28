"""CLI commands ``continue``, ``info`` and ``plot`` (continuation branches in HDF5)."""
from __future__ import annotations

import sys
from pathlib import Path

import click
import numpy as np

from ..errors import InputError
from ..io.schema import parse_grid
from ..orbits.accuracy import accuracy_line
from .app import (check_data_output, check_plot_output, emit_json, executor_from_options, executor_options, guarded,
                  info, option_settings, parse_assignments)


def register(main):
    main.add_command(continue_cmd)
    main.add_command(info_cmd)
    main.add_command(plot_cmd)


@click.command("continue")
@click.argument("runfile", type=click.Path())
@click.option("--set", "overrides", multiple=True, help="override a run-file value: --set Pd=183.3mN, --set settings.max_steps=50")
@click.option("--out", type=click.Path(), default=None, help="output HDF5 file (default: the run file's 'out')")
@click.option("--plot", "plot_path", type=click.Path(), default=None, help="PNG of the branch (default: next to the output)")
@click.option("--no-plot", is_flag=True, help="do not write the PNG")
@click.option("--json", "as_json", is_flag=True, help="print a JSON summary on stdout")
@click.option("--quiet", is_flag=True, help="no line per point")
@guarded
def continue_cmd(runfile, overrides, out, plot_path, no_plot, as_json, quiet):
    """Continue periodic orbits as described by RUNFILE (TOML).

    Prints a line per point (parameter, monitors, stability, special points);
    writes the branch point by point to HDF5 (an interrupted run keeps what it
    computed) and a PNG of the branch.
    """
    from ..runs.runfile import load_run, run_continuation

    run = load_run(runfile)
    log = None if quiet else (lambda m: click.echo(m, err=True))
    cmd = ["hybridcont", "continue", str(runfile)] + [f"--set {o}" for o in overrides] + ([f"--out {out}"] if out else [])
    png = None

    def check_plot(run, problem, outs):  # before the work, with the run's outputs known
        nonlocal png
        if not no_plot:
            png = Path(plot_path) if plot_path else Path(outs[0]).with_suffix(".png")
            regions_wanted = isinstance(run.get("plot"), dict) and bool(run["plot"].get("regions"))
            check_plot_output(png, "--plot", derived=("_regions",) if regions_wanted else ())

    branches = run_continuation(run, overrides=overrides, out=out, log=log, command=" ".join(cmd), check=check_plot)
    cr, branch = branches[0]
    if png is not None and not any(b.points for _, b in branches):
        if log:
            log("no points computed: no plot")
        png = None
    if png is not None:
        from ..plot.figures import plot_branch_file

        first = next(b for _, b in branches if b.points)
        ys = [y for y in (cr.plot_y or ()) if y in first.points[0].monitors]
        plot_branch_file(cr.out, png, x=cr.parameter, ys=ys or None, branch=None if len(branches) > 1 else cr.name)
    regions = None
    if png is not None:
        regions = _run_file_regions(run, cr.out, png, quiet or as_json, log)
    summaries = [_branch_summary(b, c, png) for c, b in branches]
    for (c, b), summary in zip(branches, summaries):
        summary["accuracy"] = _accuracy(c.out, c.name) if b.points else None
    failed = [s["name"] for s in summaries if s["coverage"]["failed"]]
    if as_json:
        obj = summaries[0] if len(summaries) == 1 else {"branches": summaries, "out": str(cr.out),
                                                        "plot": str(png) if png else None}
        if regions is not None:
            obj = {**obj, "regions": regions}
        emit_json(obj)
    else:
        for (c, b), summary in zip(branches, summaries):
            click.echo(f"{c.name}: {len(b.points)} points, {len(b.special)} special points; {b.message}")
            for line in _coverage_lines(summary["coverage"], c.parameter, b.unit):
                click.echo(line)
            line = accuracy_line(summary["accuracy"], c.parameter, b.unit)
            if line:
                click.echo(line)
            for note in b.notes:
                click.echo(f"  note: {note}")
            for s in summary["special_points"]:
                click.echo(f"  {s['label']:3s} {c.parameter} = {s['param']:.9g} {s['unit']}  {s['info']}")
        click.echo(f"wrote {cr.out}" + (f" and {png}" if png else "") + (f" and {regions['plot']}" if regions else ""))
    if failed:  # everything is written; the exit status says that a requested branch did not reach an end
        click.echo(f"error: branch(es) {', '.join(failed)} failed before reaching an end (see the coverage)", err=True)
        sys.exit(3)


def _run_file_regions(run, out, png, quiet, log):
    """[plot] regions = "multistability" (or a list; with grid, xrange, yrange, initial, chains,
    vtol, options) in a run file: the regions plot PNG_regions.png after the run."""
    pl = run.get("plot") if isinstance(run.get("plot"), dict) else {}
    want = pl.get("regions")
    if not want:
        return None
    classes = [want] if isinstance(want, str) else list(want)
    g = pl.get("grid", 12)
    grid = parse_grid(g)
    initial = pl.get("initial")
    if isinstance(initial, dict):
        initial = [initial]
    rpng = Path(png).with_name(Path(png).stem + "_regions.png")
    return run_regions(out, classes, rpng, grid=grid, xrange=pl.get("xrange"), yrange=pl.get("yrange"),
                       initial=[{k: str(v) for k, v in d.items()} for d in initial] if initial else None,
                       chains=tuple(pl.get("chains", ("x", "y"))), options=pl.get("options"), quiet=quiet,
                       vtol=pl.get("vtol"), log=log)


def _branch_summary(branch, cr, png):
    return {
        "name": cr.name,
        "out": str(cr.out),
        "plot": str(png) if png else None,
        "parameter": cr.parameter,
        "unit": branch.unit,
        "status": branch.status,
        "message": branch.message,
        "points": len(branch.points),
        "mode_sequences": len(branch.signatures),
        "special_points": [{"label": str(s.label), "index": s.index, "param": s.param, "unit": branch.unit,
                            "info": s.info, "stable": bool(s.stable), "monitors": s.monitors} for s in branch.special],
        "coverage": branch.coverage,
        "notes": list(branch.notes),
    }


def _coverage_lines(cov, parameter, unit):
    """Human-readable coverage: the part of the range covered and how each end was reached."""
    if not cov:
        return []
    c, r = cov.get("covered"), cov.get("range")
    frac = cov.get("fraction")
    head = (f"  coverage: {parameter} {c[0]:.9g}..{c[1]:.9g} {unit}" if c else "  coverage: no points") + \
        (f" of {r[0]:g}..{r[1]:g} ({100 * frac:.1f} %)" if frac is not None and r else "") + \
        ("  FAILED" if cov.get("failed") else "" if cov.get("complete") else "  (stopped by a limit)")
    lines = [head]
    for e in cov.get("ends", []):
        lines.append(f"    {e['direction']:4s} end: {e['reason']} at {parameter} = {e['param']:.9g} ({e['message']})")
    return lines


@click.command("info")
@click.argument("file", type=click.Path())
@click.option("--json", "as_json", is_flag=True, help="print JSON")
@guarded
def info_cmd(file, as_json):
    """List the branches and special points of a continuation file (or describe a simulation file)."""
    from ..io.hdf5 import read_branches

    out = {"file": str(file), "branches": []}
    brs = read_branches(file, nonempty=True)
    for br in brs:
        pts = br["points"]
        n = len(pts.get("index", []))
        out["branches"].append({
            "name": br["name"], "parameter": br["attrs"].get("parameter"), "unit": br["attrs"].get("unit"),
            "points": n, "status": _int_attr(br["attrs"].get("status", -1)), "message": br["attrs"].get("message", ""),
            "range": [float(np.min(pts["param"])), float(np.max(pts["param"]))] if n else None,
            "monitors": [k for k in pts if k not in ("index", "param", "stable", "n_unstable", "mu_max", "signature",
                                                      "label", "multipliers")],
            "mode_sequences": len(br["signatures"]),
            "special_points": br["special"],
            "profiles": len(br["profiles"]),
            "coverage": _stored_coverage(br),
            "accuracy": _accuracy(file, br["name"]) if n else None,
        })
    if as_json:
        emit_json(out)
        return
    for b in out["branches"]:
        if not b["points"]:
            click.echo(f"branch {b['name']}: no points; status {b['status']} ({b['message']})")
            continue
        unit = f" [{b['unit']}]" if b["unit"] else ""
        click.echo(f"branch {b['name']}: {b['points']} points in {b['parameter']}{unit} "
                   f"{b['range'][0]:.6g}..{b['range'][1]:.6g}; {b['mode_sequences']} mode sequences; status "
                   f"{b['status']} ({b['message']})")
        click.echo(f"  monitors: {', '.join(b['monitors'])}")
        for line in _coverage_lines(b["coverage"], b["parameter"], b["unit"]):
            click.echo(line)
        line = accuracy_line(b["accuracy"], b["parameter"], b["unit"] or "")
        if line:
            click.echo(line)
        for sp in b["special_points"]:
            click.echo(f"  {str(sp.get('label', '')):3s} #{_int_attr(sp.get('index', -1)):<5d} {b['parameter']} = "
                       f"{_float(sp.get('param')):.9g} {b['unit']}  {sp.get('info', '')}")


def _accuracy(path, name):
    """The mesh-error summary of a stored branch (orbits/accuracy.py); None where the file keeps
    no readable orbit of it (the file's own error is reported by whoever reads it next)."""
    from ..orbits.accuracy import branch_accuracy

    try:
        return branch_accuracy(path, name)
    except (InputError, ValueError, KeyError, TypeError, OSError):  # a file not as hybridcont writes them
        return None


def _int_attr(v):
    try:
        return int(v)
    except (TypeError, ValueError):
        return -1


def _float(v):
    try:
        return float(v)
    except (TypeError, ValueError):
        return float("nan")


def _stored_coverage(br):
    """The coverage a branch file stores (files written before it was stored: from the points)."""
    import json

    from ..status import Status

    cov = br["attrs"].get("coverage")
    if cov:
        return json.loads(cov)
    q = br["points"].get("param", [])
    st = Status.of(br["attrs"].get("status", -1))
    bounds = json.loads(br["attrs"]["bounds"]) if "bounds" in br["attrs"] else None
    return {"range": bounds, "covered": [float(np.min(q)), float(np.max(q))] if len(q) else None, "fraction": None,
            "complete": st.reached_end, "failed": st.failed, "ends": []}


def _range_arg(text, what):
    """'MIN:MAX' (numbers in the display unit, or with units) -> (str, str)."""
    if text is None:
        return None
    parts = text.split(":")
    if len(parts) != 2:
        raise InputError(f"{what} {text}: write MIN:MAX, e.g. {what} 50ms:78ms")
    return parts[0].strip(), parts[1].strip()


def run_regions(file, classifiers, png, *, x=None, y=None, branch=None, grid=(12, 12), xrange=None, yrange=None,
                initial=None, chains=("x", "y"), options=None, store=None, recompute=False, executor=None,
                quiet=False, vtol=None, log=None):
    """Regions plot of a continuation file (used by ``plot --regions`` and run files' [plot] regions)."""
    from ..explore.regions import regions_for_file
    from ..explore.sweep import SweepSettings

    settings = SweepSettings.from_dict(dict(options or {}), where="region options")
    return regions_for_file(file, classifiers, png, x=x, y=y, branch=branch, grid=grid, xrange=xrange, yrange=yrange,
                            initial=initial, chains=chains, settings=settings, store=store, recompute=recompute,
                            executor=executor, progress=not quiet, vtol=vtol, log=log)


def _region_options(f):
    opts = [
        click.option("--regions", "regions", multiple=True,
                     help="classify the plane bounded by the curves by simulation and label its regions: "
                          "multistability (number of attractors), sign:QUANTITY (sign of a headline quantity) "
                          "or a classifier the problem declares (the capsule: progression); repeatable"),
        click.option("--grid", default="12", show_default=True, help="region samples: N or NXxNY"),
        click.option("--xrange", default=None, help="region window MIN:MAX on x (default: the curves' extent + 10%)"),
        click.option("--yrange", default=None, help="region window MIN:MAX on y, e.g. 50ms:78ms"),
        click.option("--x0", "x0s", multiple=True, help="initial condition simulated at every sample (repeatable), "
                                                       "e.g. --x0 Xr=3mm,Vr=-100mm/s; default: the problem's"),
        click.option("--chains", default="x,y", show_default=True,
                     help="axes along which attractors are followed sample to sample (x, y, both or none)"),
        click.option("--vtol", type=float, default=None,
                     help="sign classifiers: |value| up to this counts as zero, in the quantity's unit "
                          "(default: the problem's declared tol, else 1e-6 of the largest |value|)"),
        click.option("--region-option", "region_options", default="",
                     help="simulation settings NAME=VALUE,..., e.g. transient=200,max_periods=300"),
        click.option("--regions-file", type=click.Path(), default=None,
                     help="HDF5 file storing the region sampling (default: FILE itself, group /regions)"),
        click.option("--recompute", is_flag=True, help="simulate the regions again even if stored"),
        click.option("--quiet", is_flag=True, help="no progress bar"),
    ]
    for o in reversed(opts):
        f = o(f)
    return executor_options(f)


@click.command("plot")
@click.argument("file", type=click.Path())
@click.option("--x", "x", default=None, help="monitor on the horizontal axis (default: the continuation parameter)")
@click.option("--y", "ys", multiple=True, help="monitor(s) on the vertical axis (repeatable; default Tc; with "
                                              "--regions the plane's second parameter, default the extra one)")
@click.option("--branch", default=None, help="branch name (default: all)")
@click.option("--out", type=click.Path(), default=None, help="PNG file (default: FILE with .png)")
@click.option("--phase", "phase", multiple=True, help="also draw phase portraits (Xr, Vr) of points with these labels (e.g. GR, SN)")
@click.option("--profile", "profiles", multiple=True,
              help="also draw the time histories (Xc, Xr) of the stored orbit profiles of these points over their "
                   "period: a label (PD: every PD point), a label with its number on the branch (PD2, V01) or "
                   "a point index (#3; stored profiles: see hybridcont info)")
@_region_options
@click.option("--json", "as_json", is_flag=True, help="print JSON")
@guarded
def plot_cmd(file, x, ys, branch, out, phase, profiles, regions, grid, xrange, yrange, x0s, chains, vtol,
             region_options, regions_file, recompute, quiet, executor, workers, scheduler, as_json):
    """Bifurcation diagram of a continuation file: stable solid, unstable dashed, special points labelled.

    With --regions, the curves of a two-parameter run are drawn in their plane and the regions they
    bound are classified by simulation on a coarse grid and labelled, e.g.

      hybridcont plot out/fig7b.h5 --regions multistability --regions progression --grid 12
    """
    from ..io.hdf5 import read_branches
    from ..plot.figures import plot_branch_file, plot_phase_portraits, plot_profiles

    # checked before the work: the file's branches have points, the PNG paths can be written
    read_branches(file, branch, nonempty=True)
    png = Path(out) if out else Path(file).with_suffix(".png")
    derived = (["_phase"] if phase else []) + (["_profile"] if profiles else [])
    check_plot_output(png, "--out", derived=derived)
    if regions:  # the sampling is stored in --regions-file, or in FILE itself
        check_data_output(regions_file or file, "--regions-file" if regions_file else "FILE")
    outs = []
    result = {}
    if regions:
        from ..explore.sweep import SweepSettings

        if len(ys) > 1:
            raise InputError("with --regions give at most one --y (the plane's second parameter)")
        ch = tuple(c for c in chains.replace(" ", "").split(",") if c and c != "none")
        opts = option_settings(region_options, SweepSettings)
        ex = executor_from_options(executor, workers, scheduler)
        try:
            summ = run_regions(file, list(regions), png, x=x, y=ys[0] if ys else None, branch=branch,
                               grid=parse_grid(grid, "--grid"), xrange=_range_arg(xrange, "--xrange"),
                               yrange=_range_arg(yrange, "--yrange"),
                               initial=[parse_assignments(v, "--x0") for v in x0s] or None, chains=ch, options=opts,
                               store=regions_file, recompute=recompute, executor=ex, quiet=quiet or as_json,
                               vtol=vtol, log=None if (quiet or as_json) else info)
        finally:
            ex.close()
        result["regions"] = summ
        outs.append(str(png))
    else:
        plot_branch_file(file, png, x=x, ys=list(ys) or None, branch=branch)
        outs.append(str(png))
    if phase:
        pp = png.with_name(png.stem + "_phase.png")
        plot_phase_portraits(file, pp, labels=list(phase), branch=branch)
        outs.append(str(pp))
    if profiles:
        pp = png.with_name(png.stem + "_profile.png")
        _, prof = plot_profiles(file, pp, labels=list(profiles), branch=branch)
        outs.append(str(pp))
        result["profiles"] = prof
    if as_json:
        emit_json({"plots": outs, **result})
    else:
        if "regions" in result:
            r = result["regions"]
            click.echo(f"regions of ({r['x']}, {r['y']}): {r['grid'][0]} x {r['grid'][1]} samples, "
                       f"{r['simulations']} simulations{'' if r['recomputed'] else ' (stored)'}, "
                       f"{r['seconds']:.1f} s; stored in {r['stored_in']}")
            for cname, c in r["classifiers"].items():
                shares = ", ".join(f"{k} {100 * v:.0f}%" for k, v in c["shares"].items())
                click.echo(f"  {cname}: {shares}; {len(c['regions'])} region(s)")
        for p in result.get("profiles", []):
            per = ", ".join(f"{v:+.4g}" for v in p["displacement_per_period"])
            unit = f" [{p['unit']}]" if p["unit"] else ""
            click.echo(f"  {p['branch']} {p['point']}: period {p['k']}, displacement per forcing period{unit}: {per}")
        for o in outs:
            click.echo(f"wrote {o}")
