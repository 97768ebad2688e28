"""CLI commands for measured data: ``compare``, ``compare-sweep``, ``diagnose``, ``fit``, ``synth``."""
from __future__ import annotations

import math
from pathlib import Path

import click

from ..errors import InputError


def _progress(quiet):
    def say(msg):
        if not quiet:
            click.echo(msg, err=True)
    return say


def _load_runs(problem_path, data):
    from ..measure.data import read_dataset
    from ..model.problem import load_problem

    prob = load_problem(problem_path)
    runs = read_dataset(data, surfaces=list(prob.parameter_sets) or None)
    return prob, runs


def _clean(obj):
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items() if not str(k).startswith("_")}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def register(main):
    from .app import emit_json, guarded, parse_assignments

    @main.command("synth")
    @click.argument("problem", type=click.Path())
    @click.option("--out", "out", type=click.Path(), required=True, help="folder to write the runs into")
    @click.option("--effect", "effects", multiple=True, help="effect of the problem's library (repeatable)")
    @click.option("--set", "assignments", default="", help="parameter values, e.g. alpha_v=8,mu=0.3 (SI or with units)")
    @click.option("--surface", default="aluminium", show_default=True)
    @click.option("--runs", "run_spec", default="Pd=183.3mN,T=60ms,D=0.5;Pd=183.3mN,T=90ms,D=0.5;Pd=183.3mN,T=120ms,D=0.5;"
                  "Pd=183.3mN,T=80ms,D=0.4;Pd=183.3mN,T=100ms,D=0.3;Pd=183.3mN,T=70ms,D=0.6", show_default=True,
                  help="run conditions separated by ';'")
    @click.option("--duration", default=3.0, show_default=True, help="record length (s)")
    @click.option("--sampling-hz", default=1000.0, show_default=True)
    @click.option("--noise-xc", default=1e-5, show_default=True, help="LVDT noise (m)")
    @click.option("--noise-am", default=0.3, show_default=True, help="accelerometer noise (m/s^2)")
    @click.option("--seed", default=0, show_default=True)
    @click.option("--settle", default="0", show_default=True,
                  help="simulated time (s) before the record starts, or 'steady': once the response is periodic "
                       "(0: the record holds the start-up transient)")
    @click.option("--json", "as_json", is_flag=True)
    @click.option("--quiet", is_flag=True)
    @guarded
    def synth_cmd(problem, out, effects, assignments, surface, run_spec, duration, sampling_hz, noise_xc, noise_am,
                  seed, settle, as_json, quiet):
        """Write measurement-like runs of PROBLEM (plus effects) into --out."""
        from ..measure.synth import SynthNoise, synthesize_dataset
        from ..model.problem import load_problem

        prob = load_problem(problem, effects=tuple(effects)) if effects else load_problem(problem)
        params = {}
        for k, v in parse_assignments(assignments, "--set").items():
            name, val = prob.parse_parameter(k, v)
            params[name] = val
        conds = []
        for part in [p for p in run_spec.split(";") if p.strip()]:
            c = {}
            for k, v in parse_assignments(part, "--runs").items():
                name, val = prob.parse_parameter(k, v)
                c[name] = val
            conds.append(c)
        if not duration > 0:
            raise InputError("--duration must be positive")
        runs = synthesize_dataset(problem, out, conds, effects=effects, parameters=params, surface=surface,
                                  duration=duration, sampling_hz=sampling_hz,
                                  noise=SynthNoise(sigma_xc=noise_xc, sigma_am=noise_am), seed=seed,
                                  progress=_progress(quiet), settle=settle)
        summary = {"out": str(out), "runs": [r.name for r in runs], "effects": list(effects), "parameters": params}
        if as_json:
            emit_json(summary)
        else:
            click.echo(f"wrote {len(runs)} runs to {out}")

    @main.command("compare")
    @click.argument("problem", type=click.Path())
    @click.option("--data", required=True, type=click.Path(), help="dataset folder or HDF5 file")
    @click.option("--params", "param_file", type=click.Path(), default=None, help="parameter file (e.g. from fit)")
    @click.option("--skip", default=0.4, show_default=True, help="fraction of each record treated as transient")
    @click.option("--plot", type=click.Path(), default=None, help="folder for one PNG per run")
    @click.option("--no-scan", is_flag=True, help="skip the effect scan behind the hint (location only)")
    @click.option("--json", "as_json", is_flag=True)
    @click.option("--quiet", is_flag=True)
    @guarded
    def compare_cmd(problem, data, param_file, skip, plot, no_scan, as_json, quiet):
        """Compare PROBLEM with the runs in --data (errors, residual share per mode, noise floor)."""
        from ..measure.compare import compare_runs, limit_blas_threads, plot_comparison
        from ..measure.fitting import _problem_with_file

        limit_blas_threads(1)
        prob, runs = _load_runs(problem, data)
        prob, extra = _problem_with_file(problem, prob, param_file)
        rep = compare_runs(prob, runs, lambda r: prob.parameter_values(r.surface, {**r.conditions, **extra}), skip=skip,
                           progress=_progress(quiet))
        tot = rep["total"]
        if not no_scan and tot["E"] >= 1.5 and prob.options.get("effects_library"):
            from ..measure.fitting import effect_scan, scan_hint

            _progress(quiet)("compare: scanning the effects library for the hint")
            tot["effect_scan"] = effect_scan(problem, prob, rep["_preps"], extra)
            h = scan_hint(tot["effect_scan"])
            tot["hint_location"] = tot["hint"]
            tot["hint"] = h or ("no family of the effects library stands out; by location: " + tot["hint"])
        if plot:
            for prep, pred in zip(rep["_preps"], rep["_preds"]):
                plot_comparison(prep, pred, prob, Path(plot) / f"{prep.run.name}.png")
        if as_json:
            emit_json(_clean(rep))
            return
        click.echo(f"{'run':8s} {'Pd mN':>7s} {'T ms':>7s} {'D':>5s} {'E':>7s} {'Xc um':>8s} {'am m/s2':>8s} "
                   f"{'Vavg data':>10s} {'model':>8s} {'imp ms':>7s}")
        for e in rep["runs"]:
            it = "-" if e["impact_timing"] is None else f"{e['impact_timing'] * 1e3:.3f}"
            click.echo(f"{e['run']:8s} {e['Pd'] * 1e3:7.1f} {e['T'] * 1e3:7.1f} {e['D']:5.2f} {e['E']:7.2f} "
                       f"{e['xc_rms'] * 1e6:8.1f} {e['am_rms']:8.2f} {e['vavg_data'] * 1e3:10.3f} "
                       f"{e['vavg_model'] * 1e3:8.3f} {it:>7s}")
        tot = rep["total"]
        click.echo(f"total: E = {tot['E']:.3g} x noise floor (sigma_xc = {tot['noise_floor']['sigma_xc'] * 1e6:.2g} um, "
                   f"sigma_am = {tot['noise_floor']['sigma_am']:.2g} m/s^2); {tot['hint']}")
        click.echo(f"{'class':24s} {'residual':>9s} {'local am':>9s} {'time':>7s}")
        for c, v in tot["shares"].items():
            loc = "" if c == "impact_timing" else f"{v['local_share'] * 100:8.1f}%"
            click.echo(f"  {c:22s} {v['residual_share'] * 100:8.1f}% {loc:>9s} {v['time_share'] * 100:6.1f}%")
        scan = tot.get("effect_scan")
        if scan:
            fam = sorted(scan["families"].items(), key=lambda kv: -kv[1]["gain"])
            click.echo("effect scan (share of the residual left by the base parameters that the family's best "
                       "effect removes): " + ", ".join(f"{f} {v['gain'] * 100:.0f} % ({v['effect']})" for f, v in fam))

    @main.command("compare-sweep")
    @click.option("--sweep", "sweep_path", required=True, type=click.Path(), help="measured sweep NAME.csv (+ NAME.json)")
    @click.option("--branches", "branch_files", multiple=True, required=True, type=click.Path(),
                  help="continuation file (HDF5) of the model; give it again for the refitted model")
    @click.option("--label", "labels", multiple=True, help="label of each --branches file (default: model, refit, ...)")
    @click.option("--plot", type=click.Path(), default=None, help="PNG of the sweep over the branches")
    @click.option("--json", "as_json", is_flag=True)
    @guarded
    def compare_sweep_cmd(sweep_path, branch_files, labels, plot, as_json):
        """A measured sweep (Vavg against T, f, D or Pd) against continuation branches: the
        discrepancy per measured point to the nearest stable branch value."""
        from ..io.hdf5 import list_branches, read_branch
        from ..measure.compare import plot_sweep_discrepancy, sweep_discrepancy
        from ..measure.data import read_sweep

        sw = read_sweep(sweep_path)
        default = ["model", "refit"] + [f"model{i}" for i in range(3, 10)]
        labels = list(labels) + default[len(labels):len(branch_files)]
        if len(labels) != len(branch_files) or len(set(labels)) != len(labels):
            raise InputError("give one distinct --label per --branches file")
        sets = {lab: [read_branch(fn, nm) for nm in list_branches(fn)] for lab, fn in zip(labels, branch_files)}
        for lab, fn in zip(labels, branch_files):
            if not sets[lab]:
                raise InputError(f"{fn} holds no branches; was it written by 'hybridcont continue'?")
        rep = sweep_discrepancy(sw, sets)
        if plot:
            plot_sweep_discrepancy(sw, rep, sets, plot)
        if as_json:
            emit_json(_clean(rep))
            return
        par = sw.parameter
        fac, unit = {"T": (1e3, "ms"), "Pd": (1e3, "mN")}.get(par, (1.0, ""))
        head = f"{par + (' ' + unit if unit else ''):>9s} {'Vavg meas':>10s}"
        for lab in labels:
            head += f" {lab + ' mm/s':>12s} {'diff':>8s}"
        click.echo(head)
        for p in rep["points"]:
            line = f"{p[par] * fac:9.4g} {p['measured'] * 1e3:10.3f}"
            for lab in labels:
                q = p[lab]
                if q["model"] is None:
                    line += f" {'-':>12s} {'-':>8s}"
                else:
                    flag = "" if q["stable"] else "u"
                    line += f" {q['model'] * 1e3:11.3f}{flag or ' '} {q['discrepancy'] * 1e3:8.3f}"
            click.echo(line)
        for lab in labels:
            t = rep["totals"][lab]
            rms = "-" if t["rms"] is None else f"{t['rms'] * 1e3:.3g} mm/s"
            mx = "-" if t["max_abs"] is None else f"{t['max_abs'] * 1e3:.3g} mm/s"
            click.echo(f"{lab}: rms discrepancy {rms}, max {mx} over {t['covered']} of {t['n_points']} points "
                       f"covered by a stable branch (u: only an unstable branch)")

    @main.command("diagnose")
    @click.argument("problem", type=click.Path())
    @click.option("--data", required=True, type=click.Path())
    @click.option("--candidate", "candidates", multiple=True, help="restrict to these effects (default: whole library)")
    @click.option("--skip", default=0.4, show_default=True)
    @click.option("--max-nfev", default=8, show_default=True, help="optimizer iterations per candidate")
    @click.option("--json", "as_json", is_flag=True)
    @click.option("--quiet", is_flag=True)
    @guarded
    def diagnose_cmd(problem, data, candidates, skip, max_nfev, as_json, quiet):
        """Which effect of the library explains the discrepancy between PROBLEM and --data?"""
        from ..measure.fitting import diagnose

        prob, runs = _load_runs(problem, data)
        d = diagnose(problem, runs, candidates=list(candidates) or None, skip=skip, max_nfev=max_nfev,
                     progress=_progress(quiet))
        if as_json:
            emit_json(_clean(d))
            return
        click.echo(f"baseline error: {d['baseline_error']:.3g} (nominal), {d['baseline_error_fitted']:.3g} (fitted), "
                   f"{d['baseline_error_validated']:.3g} (held-out runs {', '.join(d['held_out_runs']) or '-'}) "
                   f"x noise floor")
        click.echo(f"{'rank':>4s} {'effect':20s} {'E fit':>7s} {'E held-out':>10s} {'dBIC':>9s}  parameters")
        for r in d["ranked"]:
            ps = ", ".join(f"{k}={v:.4g}+-{(r['uncertainty'].get(k) or 0):.2g}" for k, v in r["parameters"].items())
            eq = f"  (equivalent: {', '.join(r['equivalent'])})" if r["equivalent"] else ""
            click.echo(f"{r['rank']:4d} {r['name']:20s} {r['error_after']:7.3g} {r['error_validated']:10.3g} "
                       f"{r['delta_bic']:9.1f}  {ps}{eq}")
        click.echo(f"verdict: {d['verdict']}: {d['message']}")

    @main.command("fit")
    @click.argument("problem", type=click.Path())
    @click.option("--data", required=True, type=click.Path())
    @click.option("--effect", "effects", multiple=True, help="effect to add (repeatable, added in the given order)")
    @click.option("--out", "out", type=click.Path(), default="fitted.toml", show_default=True,
                  help="parameter file to write")
    @click.option("--plot", type=click.Path(), default=None, help="PNG of the error after each added effect")
    @click.option("--skip", default=0.4, show_default=True)
    @click.option("--max-nfev", default=15, show_default=True)
    @click.option("--json", "as_json", is_flag=True)
    @click.option("--quiet", is_flag=True)
    @guarded
    def fit_cmd(problem, data, effects, out, plot, skip, max_nfev, as_json, quiet):
        """Fit PROBLEM (base parameters, then each --effect added in turn) to --data."""
        from ..measure.fitting import fit_sequence, write_parameter_file

        prob, runs = _load_runs(problem, data)
        steps = fit_sequence(problem, runs, list(effects), skip=skip, max_nfev=max_nfev, progress=_progress(quiet))
        write_parameter_file(out, steps[-1], prob)
        if plot:
            from ..plot.figures import new_figure, save_figure

            fig, ax = new_figure(figsize=(6, 4))
            labels = [s["label"] for s in steps]
            ax.semilogy(range(len(steps)), [s["E"] for s in steps], "o-")
            ax.axhline(1.0, color="k", ls="--", lw=0.8, label="noise floor")
            ax.set_xticks(range(len(steps)), labels, rotation=20)
            ax.set_ylabel("error / noise floor")
            ax.legend()
            fig.tight_layout()
            save_figure(fig, plot)
        summary = {"steps": [{k: v for k, v in s.items() if k != "fit"} for s in steps], "out": str(out)}
        if as_json:
            emit_json(_clean(summary))
            return
        for s in steps:
            click.echo(f"{s['label']:40s} E = {s['E']:8.3g} x noise floor")
        click.echo(f"wrote {out}" + (f" and {plot}" if plot else ""))
