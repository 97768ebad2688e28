"""CLI commands ``hybridcont basins`` and ``hybridcont sweep`` (registered by :func:`register`)."""
from __future__ import annotations

import math

import click
import numpy as np

from ..errors import InputError
from .app import (EXTRA_ARGS, check_data_output, check_plot_output, emit_json, executor_from_options, executor_options,
                  guarded, info, option_settings, parse_assignments, parse_extra_args)


def _run_data(ctx, run, problem_path, without_run, kind):
    """The run file's data (checked against its schema), the problem and the --NAME VALUE
    overrides of the basins and sweep commands (the parameter-set word, e.g. --surface,
    replaces the file's set)."""
    from ..model.problem import load_problem, read_toml
    from ..io.schema import check_explore_file

    if run and str(run).startswith("--"):  # no run file: an unknown option was taken for it
        ctx.args.insert(0, run)
        run = None
    data = read_toml(run) if run else {}
    prob = load_problem(problem_path) if problem_path else None
    if prob is None and not data:
        raise InputError(f"give a run file (RUN.toml) or {without_run}")
    if prob is None:
        from ..explore.basins import problem_from_run

        prob = problem_from_run(data, run)
    check_explore_file(data, run, kind=kind, set_label=prob.set_label)  # before the flags are merged in
    set_name, overrides = parse_extra_args(ctx.args, prob)
    data = dict(data)
    if set_name is not None:
        data.pop("set", None)
        data[prob.set_label] = set_name
    return run, data, prob, overrides


def register(main):
    @main.command("basins", context_settings=EXTRA_ARGS)
    @click.argument("run", type=click.Path(), required=False)
    @click.option("--problem", "problem_path", type=click.Path(), default=None,
                  help="problem folder (instead of, or overriding, the run file's)")
    @click.option("--x", "xspec", default=None, help="grid coordinate NAME:MIN:MAX:N, e.g. Xr:-1mm:5mm:200")
    @click.option("--y", "yspec", default=None, help="grid coordinate NAME:MIN:MAX:N, e.g. Vr:-150mm/s:150mm/s:200")
    @click.option("--fixed", default="", help="other initial coordinates, e.g. Vc=0,t=0 (default 0)")
    @click.option("--option", "options", default="", help="basin settings NAME=VALUE,..., e.g. max_periods=300,tol=1e-3")
    @click.option("--out", type=click.Path(), default=None, help="HDF5 file the results stream into")
    @click.option("--resume", is_flag=True, help="continue an interrupted --out file of the same job")
    @click.option("--plot", type=click.Path(), default=None, help="PNG basin map")
    @executor_options
    @click.option("--json", "as_json", is_flag=True, help="print a JSON summary on stdout")
    @click.option("--quiet", is_flag=True, help="no progress bar")
    @click.pass_context
    @guarded
    def basins_cmd(ctx, run, problem_path, xspec, yspec, fixed, options, out, resume, plot, executor, workers,
                   scheduler, as_json, quiet):
        """Basins of attraction on a grid of initial conditions.

        RUN is a TOML run file (see problems/capsule/runs/basins_72p2.toml); flags override it.
        Without a run file give --problem, --x and --y, e.g.

          hybridcont basins --problem problems/capsule --surface aluminium --Pd 172.4mN --T 72.2ms --D 0.5
              --x Xr:-1mm:5mm:200 --y Vr:-150mm/s:150mm/s:200 --out basins.h5 --plot basins.png
        """
        from ..explore.basins import BasinSettings, compute_basins, load_basin_run, plot_basins

        run, data, prob, overrides = _run_data(ctx, run, problem_path, "--problem with --x and --y", "basins")
        grid = dict(data.get("grid", {}))
        for key, spec in (("x", xspec), ("y", yspec)):
            if spec:
                parts = spec.split(":")
                if len(parts) != 4:
                    raise InputError(f"--{key} {spec}: write NAME:MIN:MAX:N, e.g. Xr:-1mm:5mm:200")
                try:
                    n = int(parts[3])
                except ValueError:
                    raise InputError(f"--{key} {spec}: N must be an integer") from None
                grid[key] = {"name": parts[0], "min": parts[1], "max": parts[2], "n": n}
        data["grid"] = grid
        if fixed:
            data["fixed"] = parse_assignments(fixed, "--fixed")
        job, output = load_basin_run(run, data=data, problem=prob, overrides=overrides,
                                     settings_overrides=option_settings(options, BasinSettings))
        out = out or output.get("out")
        plot = plot or output.get("plot")
        if resume and not out:
            raise InputError("--resume needs --out (or output.out in the run file)")
        check_plot_output(plot)
        check_data_output(out, others=[(plot, "the --plot file")])
        ex = executor_from_options(executor, workers, scheduler)
        info(f"basins: {job.n_points} points ({len(job.x.values)} {job.x.name} x {len(job.y.values)} {job.y.name}) "
             f"on {getattr(ex, 'workers', 1)} {ex.name} worker(s)", quiet or as_json)
        res, summary = _compute(compute_basins, job, ex, out=out, resume=resume, quiet=quiet)
        if plot:
            ttl = ", ".join(f"{k} = {_show(job.problem, k, job.values[k])}" for k in job.problem.title_parameters())
            plot_basins(res, plot, job.problem, title=f"{job.problem.name}: basins at {ttl}")
            summary["plot"] = str(plot)
        if as_json:
            emit_json(summary)
            return
        click.echo(f"{job.problem.name}: {summary['n_points']} points, {len(res.attractors)} attractor(s), "
                   f"unresolved {100 * summary['unresolved_share']:.2f}%, failed {100 * summary['failed_share']:.2f}%, "
                   f"{summary['mean_periods']:.1f} periods per point on average")
        for a in summary["attractors"]:
            qs = "".join(f", {_quantity(n, v, summary['units'])}" for n, v in a["quantities"].items())
            click.echo(f"  A{a['id']}: {100 * a['share']:6.2f}% of the grid - period {a['k']}{qs} - {a['description']}")
        if out:
            click.echo(f"wrote {out}")
        if plot:
            click.echo(f"wrote {plot}")

    @main.command("sweep", context_settings=EXTRA_ARGS)
    @click.argument("run", type=click.Path(), required=False)
    @click.option("--problem", "problem_path", type=click.Path(), default=None, help="problem folder")
    @click.option("--parameter", default=None, help="swept parameter, e.g. T")
    @click.option("--range", "prange", default=None, help="MIN:MAX:STEP with units, e.g. 50ms:200ms:1ms")
    @click.option("--x0", "x0s", multiple=True, help="an initial condition (repeatable), e.g. --x0 Xr=1mm "
                                                    "--x0 Xr=3mm,Vr=-100mm/s; the first starts the up/down chains")
    @click.option("--option", "options", default="", help="sweep settings NAME=VALUE,..., e.g. transient=200")
    @click.option("--out", type=click.Path(), default=None, help="HDF5 file the records stream into")
    @click.option("--resume", is_flag=True, help="continue an interrupted --out file of the same sweep")
    @click.option("--plot", type=click.Path(), default=None,
                  help="PNG of a headline quantity (see --monitor) of every attractor against the parameter")
    @click.option("--monitor", default=None,
                  help="quantity on the plot's vertical axis: a headline quantity of the problem (default: its "
                       "first, e.g. the capsule's Vavg) or k (the orbit's period)")
    @click.option("--overlay", "overlays", multiple=True, type=click.Path(),
                  help="continuation file(s) whose branches (their monitor of the same name) are drawn under "
                       "the sweep (writes PLOT_overlay.png)")
    @executor_options
    @click.option("--json", "as_json", is_flag=True, help="print a JSON summary on stdout")
    @click.option("--quiet", is_flag=True, help="no progress bar")
    @click.pass_context
    @guarded
    def sweep_cmd(ctx, run, problem_path, parameter, prange, x0s, options, out, resume, plot, monitor, overlays,
                  executor, workers, scheduler, as_json, quiet):
        """Brute-force parameter sweep up and down, with fixed initial conditions.

        RUN is a TOML run file (see problems/capsule/runs/sweep_183mN.toml); flags override it, e.g.

          hybridcont sweep --problem problems/capsule --surface aluminium --Pd 183.3mN --D 0.5
              --parameter T --range 50ms:200ms:1ms --x0 Xr=1mm --x0 Xr=3mm,Vr=-100mm/s --plot sweep.png
        """
        from ..explore.sweep import SweepSettings, compute_sweep, load_sweep_run, plot_sweep

        run, data, prob, overrides = _run_data(ctx, run, problem_path, "--problem with --parameter and --range", "sweep")
        sw = dict(data.get("sweep", {}))
        if parameter:
            sw["parameter"] = parameter
        if prange:
            parts = prange.split(":")
            if len(parts) != 3:
                raise InputError(f"--range {prange}: write MIN:MAX:STEP, e.g. 50ms:200ms:1ms")
            sw.pop("n", None)
            sw.pop("values", None)
            sw.update(min=parts[0], max=parts[1], step=parts[2])
        data["sweep"] = sw
        if x0s:
            data["initial"] = [parse_assignments(x, "--x0") for x in x0s]
        if sw.get("parameter") in overrides:
            overrides.pop(sw["parameter"])
        job, output = load_sweep_run(run, data=data, problem=prob, overrides=overrides,
                                     settings_overrides=option_settings(options, SweepSettings))
        out = out or output.get("out")
        plot = plot or output.get("plot")
        if resume and not out:
            raise InputError("--resume needs --out (or output.out in the run file)")
        _check_monitor(monitor, job.problem)
        if overlays:  # read before the sweep: a bad overlay file fails now, not after the work
            from ..explore.sweep import branches_from_file

            mon = monitor or (job.problem.summary_keys[0] if job.problem.summary_keys else None)
            if mon is None and job.problem.orbit_summary is None:
                raise InputError(f"--overlay: problem {job.problem.name} has no orbit_summary, so a sweep carries only "
                                 f"the period k and nothing to draw over a branch's monitors; give problem.py an "
                                 f"orbit_summary returning the monitor to compare (README, 'Problem files')")
            if mon is None:
                raise InputError(f"--overlay: problem {job.problem.name} declares no headline quantity; name the "
                                 f"monitor to overlay with --monitor")
            for f in overlays:
                branches_from_file(f, parameter=job.parameter, monitor=mon)
        check_plot_output(plot, derived=("_overlay",) if overlays else ())
        if overlays and not plot:
            check_plot_output(f"sweep_{job.parameter}_overlay.png", "the overlay plot")
        check_data_output(out, others=[(plot, "the --plot file")], inputs=[(f, "an --overlay file") for f in overlays])
        ex = executor_from_options(executor, workers, scheduler)
        info(f"sweep: {job.parameter} over {job.grid.size} values, {len(job.initial)} initial condition(s), "
             f"chains {', '.join(job.settings.directions) or 'none'}, on {getattr(ex, 'workers', 1)} {ex.name} worker(s)",
             quiet or as_json)
        res, summary = _compute(compute_sweep, job, ex, out=out, resume=resume, quiet=quiet)
        if monitor is not None and monitor != "k" and monitor not in res.quantities:
            raise InputError(f"--monitor {monitor}: the sweep has no such quantity; it has: "
                             f"{', '.join(res.quantities + ['k'])}")
        monitor = monitor or res.default_monitor()
        if plot:
            fixed = ", ".join(f"{k} = {_show(job.problem, k, job.values[k])}" for k in job.problem.title_parameters()
                              if k != job.parameter)
            plot_sweep(res, plot, monitor=monitor, title=f"{job.problem.name}: sweep in {job.parameter} at {fixed}")
            summary["plot"] = str(plot)
            summary["monitor"] = monitor
        if overlays:
            from pathlib import Path as _P

            from ..explore.sweep import branches_from_file, plot_overlay

            # again, now that the sweep's unit of the monitor is known (a monitor in other units is converted)
            brs = [b for f in overlays for b in branches_from_file(f, parameter=job.parameter, monitor=monitor,
                                                                   unit=res.unit_of(monitor))]
            png = _P(plot).with_name(_P(plot).stem + "_overlay.png") if plot else _P(f"sweep_{job.parameter}_overlay.png")
            _, matches = plot_overlay(res, brs, png, monitor=monitor,
                                      title=f"{job.problem.name}: sweep over continuation branches")
            summary["overlay_plot"] = str(png)
            ok = matches[:, 0] >= 0
            summary["on_branch"] = int(np.sum(ok))
            summary["on_stable_branch"] = int(np.sum(ok & (matches[:, 1] == 1)))
        if as_json:
            emit_json(summary)
            return
        rng = summary["multistable_range"]
        click.echo(f"{job.problem.name}: {summary['n_records']} simulations over {summary['n_values']} values of "
                   f"{job.parameter}; unresolved {summary['unresolved']}, failed {summary['failed']}")
        if rng:
            click.echo(f"  coexisting attractors for {job.parameter} in [{rng[0]:.6g}, {rng[1]:.6g}] {res.display_unit} "
                       f"({len(summary['multistable_values'])} values)")
        else:
            click.echo("  one attractor at every value")
        if out:
            click.echo(f"wrote {out}")
        if plot:
            click.echo(f"wrote {plot}")


def _check_monitor(monitor, problem):
    """--monitor before the work: k, or one of the declared summary_keys (undeclared ones are known
    only from the summaries, so they are checked after the sweep)."""
    if monitor is None or monitor == "k":
        return
    if problem.orbit_summary is None:  # then a sweep or basin run carries the period k alone
        raise InputError(f"--monitor {monitor}: problem {problem.name} has no orbit_summary, so explorations carry "
                         f"only the period k; give problem.py an orbit_summary (README, 'Problem files') or use "
                         f"--monitor k")
    if not problem.summary_keys:
        return
    if monitor not in problem.summary_keys:
        raise InputError(f"--monitor {monitor}: not a headline quantity of problem {problem.name}; use one of "
                         f"{', '.join(list(problem.summary_keys) + ['k'])}")


def _quantity(name, value, units):
    if value is None:
        return f"{name} = n/a"
    u = units.get(name, "")
    return f"{name} = {value:.6g}" + (f" {u}" if u else "")


def _compute(compute, job, ex, *, out, resume, quiet):
    """``compute(job)`` (compute_basins or compute_sweep) on the executor ``ex``, closed afterwards
    (its workers end with it, also on an error or Ctrl-C): the result and its summary."""
    try:
        res = compute(job, executor=ex, out=out, resume=resume, progress=not quiet)
    finally:
        ex.close()
    summary = res.summary()
    summary["problem"] = job.problem.name
    if out:
        summary["out"] = str(out)
    return res, summary


def _show(problem, name, value):
    from ..model.units import from_si

    q = problem.system.parameter(name)
    v = from_si(value, q.shown_unit)
    return f"{v:.6g} {q.shown_unit}".strip() if math.isfinite(v) else str(v)
