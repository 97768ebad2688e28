"""CLI commands ``continue``, ``info`` and ``plot`` (continuation branches in HDF5)."""
from __future__ import annotations

from pathlib import Path

import click
import numpy as np

from .cli import emit_json, guarded
from .errors import InputError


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
    from .problem import load_problem
    from .runfile import apply_overrides, execute_run, expand_branches, load_run, prepare_run, switch_run

    run = load_run(runfile)
    base = Path(run["_path"]).parent
    prob_path = Path(run["problem"]) if Path(run["problem"]).is_absolute() else base / run["problem"]
    prob = load_problem(prob_path, **dict(run.get("options", {})))
    run = apply_overrides(run, overrides, prob)
    log = None if quiet else (lambda m: click.echo(m, err=True))
    cmd = ["hybridcont", "continue", str(runfile)] + [f"--set {o}" for o in overrides] + ([f"--out {out}"] if out else [])
    branches = []
    for i, sub in enumerate(expand_branches(run)):
        if log and "branches" in run:
            log(f"branch {sub.get('name')}")
        cr = prepare_run(sub, out=out, log=log)
        branch = execute_run(cr, log=log, command=" ".join(cmd), append=i > 0)
        branches.append((cr, branch))
    cr, branch = branches[0]
    follow = switch_run(run, cr.out)
    if follow is not None:
        if not any(s.label == "PD" for s in branch.special):
            raise InputError(f"[switch]: the branch {cr.name} has no period-doubling point to switch at")
        if log:
            log(f"switching to the period-doubled branch at PD {follow['start']['occurrence']}")
        cr2 = prepare_run(follow, out=str(cr.out), log=log)
        branch2 = execute_run(cr2, log=log, command=" ".join(cmd), append=True)
        branches.append((cr2, branch2))
    png = None
    if not no_plot:
        png = Path(plot_path) if plot_path else Path(cr.out).with_suffix(".png")
        from .plotting import plot_branch_file

        ys = [y for y in cr.plot_y if y in branch.points[0].monitors] if branch.points else []
        plot_branch_file(cr.out, png, x=cr.parameter, ys=ys or [list(branch.points[0].monitors)[1]],
                         branch=None if len(branches) > 1 else cr.name)
    summaries = [_branch_summary(b, c, png) for c, b in branches]
    if as_json:
        emit_json(summaries[0] if len(summaries) == 1 else {"branches": summaries, "out": str(cr.out),
                                                            "plot": str(png) if png else None})
    else:
        for (c, b), summary in zip(branches, summaries):
            click.echo(f"{c.name}: {len(b.points)} points, {len(b.special)} special points; {b.message}")
            for s in summary["special_points"]:
                click.echo(f"  {s['label']:3s} {c.parameter} = {s['param']:.9g} {s['unit']}  {s['info']}")
        click.echo(f"wrote {cr.out}" + (f" and {png}" if png else ""))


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
        "special_points": [{"label": s.label, "index": s.index, "param": s.param, "unit": branch.unit, "info": s.info,
                            "stable": bool(s.stable), "monitors": s.monitors} for s in branch.special],
    }


@click.command("info")
@click.argument("file", type=click.Path())
@click.option("--json", "as_json", is_flag=True, help="print JSON")
@guarded
def info_cmd(file, as_json):
    """List the branches and special points of a continuation file (or describe a simulation file)."""
    from .io import list_branches, read_branch

    names = list_branches(file)
    out = {"file": str(file), "branches": []}
    for nm in names:
        br = read_branch(file, nm)
        pts = br["points"]
        n = len(pts.get("index", []))
        out["branches"].append({
            "name": nm, "parameter": br["attrs"].get("parameter"), "unit": br["attrs"].get("unit"),
            "points": n, "status": int(br["attrs"].get("status", -1)), "message": br["attrs"].get("message", ""),
            "range": [float(np.min(pts["param"])), float(np.max(pts["param"]))] if n else None,
            "monitors": [k for k in pts if k not in ("index", "param", "stable", "n_unstable", "mu_max", "signature",
                                                      "label", "multipliers")],
            "mode_sequences": len(br["signatures"]),
            "special_points": br["special"],
            "profiles": len(br["profiles"]),
        })
    if not names:
        raise InputError(f"{file} holds no continuation branches (a simulation file? use h5py or hybridcont.io.read_simulation)")
    if as_json:
        emit_json(out)
        return
    for b in out["branches"]:
        click.echo(f"branch {b['name']}: {b['points']} points in {b['parameter']} [{b['unit']}] "
                   f"{b['range'][0]:.6g}..{b['range'][1]:.6g}; {b['mode_sequences']} mode sequences; status "
                   f"{b['status']} ({b['message']})")
        click.echo(f"  monitors: {', '.join(b['monitors'])}")
        for s in b["special_points"]:
            click.echo(f"  {s['label']:3s} #{s['index']:<5d} {b['parameter']} = {s['param']:.9g} {b['unit']}  {s['info']}")


@click.command("plot")
@click.argument("file", type=click.Path())
@click.option("--x", "x", default=None, help="monitor on the horizontal axis (default: the continuation parameter)")
@click.option("--y", "ys", multiple=True, help="monitor(s) on the vertical axis (repeatable; default Tc)")
@click.option("--branch", default=None, help="branch name (default: all)")
@click.option("--out", type=click.Path(), default=None, help="PNG file (default: FILE with .png)")
@click.option("--phase", "phase", multiple=True, help="also draw phase portraits (Xr, Vr) of points with these labels (e.g. GR, SN)")
@click.option("--json", "as_json", is_flag=True, help="print JSON")
@guarded
def plot_cmd(file, x, ys, branch, out, phase, as_json):
    """Bifurcation diagram of a continuation file: stable solid, unstable dashed, special points labelled."""
    from .plotting import plot_branch_file, plot_phase_portraits

    png = Path(out) if out else Path(file).with_suffix(".png")
    plot_branch_file(file, png, x=x, ys=list(ys) or ["Tc"], branch=branch)
    outs = [str(png)]
    if phase:
        pp = png.with_name(png.stem + "_phase.png")
        plot_phase_portraits(file, pp, labels=list(phase), branch=branch)
        outs.append(str(pp))
    if as_json:
        emit_json({"plots": outs})
    else:
        for o in outs:
            click.echo(f"wrote {o}")
