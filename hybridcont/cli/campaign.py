"""CLI command ``hybridcont campaign``: one run file continued at many parameter values."""
from __future__ import annotations

import sys
from pathlib import Path

import click

from .app import emit_json, executor_from_options, executor_options, guarded, info


def register(main):
    main.add_command(campaign_cmd)


@click.command("campaign")
@click.argument("runfile", type=click.Path())
@click.option("--vary", "varies", multiple=True, required=True,
              help="NAME=V1,V2,... or NAME=LO:HI:N (N evenly spaced values); repeat for a product of values")
@click.option("--set", "overrides", multiple=True, help="override a run-file value for every run (as for continue)")
@click.option("--out", type=click.Path(), default=None,
              help="HDF5 file with a branch group per run (default: the run file's out with _campaign)")
@executor_options
@click.option("--json", "as_json", is_flag=True, help="print a JSON summary on stdout")
@click.option("--quiet", is_flag=True, help="no progress bar, no line per run")
@guarded
def campaign_cmd(runfile, varies, overrides, out, executor, workers, scheduler, as_json, quiet):
    """Continue RUNFILE once per value of --vary (as `continue RUNFILE --set NAME=VALUE` would), each
    run an independent task on the local process pool (or --executor dask), and write every branch of
    every run into one HDF5 file (branch groups BRANCH[NAME=VALUE]).  Exits with status 3 when a run
    failed or one of its branches failed before reaching an end.

      hybridcont campaign problems/capsule/runs/fig5.toml --vary Pd=150mN:320mN:8 --out fig5_campaign.h5
    """
    from ..runs.campaign import run_campaign
    from ..runs.runfile import load_run, output_path

    if out is None:
        base = output_path(load_run(runfile))
        out = str(Path(base).with_name(Path(base).stem + "_campaign.h5"))
    ex = executor_from_options(executor, workers, scheduler)
    try:
        runs = run_campaign(runfile, list(varies), overrides=overrides, out=out, executor=ex,
                            log=None if (quiet or as_json) else info, progress=not (quiet or as_json),
                            command=" ".join(["hybridcont", "campaign", str(runfile)] + [f"--vary {v}" for v in varies]
                                             + [f"--set {o}" for o in overrides]))
    finally:
        ex.close()
    failed = [r.label for r in runs if r.failed]
    if as_json:
        emit_json({"out": str(out), "runs": [r.as_dict() for r in runs], "failed": failed})
    else:
        click.echo(f"{'run':24s} {'branch':16s} {'points':>6s}  {'covered':22s} {'ends':28s} special points")
        for r in runs:
            if not r.ok:
                click.echo(f"{r.label:24s} FAILED: {r.error}")
                continue
            for b in r.branches:
                cov = b["coverage"]
                c = cov.get("covered")
                span = f"{c[0]:.6g}..{c[1]:.6g}" if c else "-"
                ends = ", ".join(f"{e['direction']}:{e['reason']}" for e in cov.get("ends", []))
                sp = " ".join(f"{k}x{v}" for k, v in sorted(b["special"].items()))
                click.echo(f"{r.label:24s} {b['name']:16s} {b['points']:6d}  {span:22s} {ends:28s} {sp}")
        click.echo(f"wrote {out}: {len(runs)} runs, {len(failed)} failed")
    if failed:
        click.echo(f"error: run(s) {', '.join(failed)} failed (see above)", err=True)
        sys.exit(3)
