"""CLI commands for measured data: ``compare``, ``compare-sweep``, ``diagnose``, ``fit``, ``synth``.

Everything rig-specific (channels, conditions, drive, effects) comes from the problem's
measurement model (:class:`hybridcont.model.measurement.Measurement`)."""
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
    if prob.measurement is None:
        raise InputError(f"problem {prob.name} declares no measurement model; add measurement=Measurement(...) to "
                         f"its Problem (see the README, 'Measurement model')")
    return prob, read_dataset(data, prob)


def _positive(v, what):
    if not (math.isfinite(v) and v > 0):
        raise InputError(f"{what} must be a positive number (got {v})")


def _fraction(v, what):
    if not (math.isfinite(v) and 0 <= v < 1):
        raise InputError(f"{what} must be a fraction in [0, 1) (got {v})")


def _clean(obj):
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items() if not str(k).startswith("_")}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def _shown(value, unit):
    from ..model.units import from_si

    return from_si(value, unit) if unit else value


def _fmt_param(prob, name, value):
    try:
        u = prob.system.parameter(name).shown_unit
    except Exception:  # noqa: BLE001 - an effect parameter of another variant
        u = ""
    return f"{_shown(value, u):.4g}{(' ' + u) if u else ''}"


def _parse_noise(prob, items):
    from ..model.units import parse_quantity

    m = prob.measurement
    out = {}
    for it in items:
        if "=" not in it:
            raise InputError(f"--noise: '{it}' is not CHANNEL=SIGMA; write e.g. --noise "
                             f"{m.error_channels[0].name}=0.01")
        k, v = (x.strip() for x in it.split("=", 1))
        if k not in m.channel_names:
            raise InputError(f"--noise: unknown channel '{k}'; channels: {', '.join(m.channel_names)}")
        c = m.channel(k)
        out[k] = parse_quantity(v, c.unit, name=f"noise of {k}", display_unit=c.unit)
        if not out[k] >= 0:
            raise InputError(f"--noise: the noise of {k} must not be negative")
    return out


def register(main):
    from .app import emit_json, guarded, parse_assignments

    @main.command("synth")
    @click.argument("problem", type=click.Path())
    @click.option("--out", "out", type=click.Path(), required=True, help="folder to write the runs into")
    @click.option("--effect", "effects", multiple=True, help="effect of the problem's library (repeatable)")
    @click.option("--set", "assignments", default="", help="parameter values NAME=VALUE,... (the hidden truth; SI or with units)")
    @click.option("--parameter-set", "set_name", default=None, help="parameter set (default: the problem's)")
    @click.option("--runs", "run_spec", default=None,
                  help="run conditions separated by ';', e.g. 'T=60ms,D=0.5;T=90ms,D=0.5' (default: the problem's)")
    @click.option("--duration", default=None, type=float, help="record length (s; default: the problem's)")
    @click.option("--sampling-hz", default=None, type=float, help="sampling rate (default: the problem's)")
    @click.option("--noise", "noise", multiple=True, help="sensor noise CHANNEL=SIGMA (repeatable; default: declared)")
    @click.option("--seed", default=0, show_default=True)
    @click.option("--settle", default="0", show_default=True,
                  help="simulated time (s) before the record starts, or 'steady': once the response is periodic "
                       "(0: the record starts with the rig at rest)")
    @click.option("--json", "as_json", is_flag=True)
    @click.option("--quiet", is_flag=True)
    @guarded
    def synth_cmd(problem, out, effects, assignments, set_name, run_spec, duration, sampling_hz, noise, seed, settle,
                  as_json, quiet):
        """Write measurement-like runs of PROBLEM (plus effects) into --out."""
        from ..io.outputs import check_output
        from ..measure.synth import synthesize_dataset
        from ..model.problem import load_problem

        if duration is not None:
            _positive(duration, "--duration")
        if sampling_hz is not None:
            _positive(sampling_hz, "--sampling-hz")
        check_output(out, what="--out", kind="folder")  # before the work
        prob = load_problem(problem, effects=tuple(effects)) if effects else load_problem(problem)
        if prob.measurement is None:
            raise InputError(f"problem {prob.name} declares no measurement model; synth needs its channels")
        params = {}
        for k, v in parse_assignments(assignments, "--set").items():
            name, val = prob.parse_parameter(k, v)
            params[name] = val
        conds = None
        if run_spec is not None:
            conds = []
            for part in [p for p in run_spec.split(";") if p.strip()]:
                c = {}
                for k, v in parse_assignments(part, "--runs").items():
                    name, val = prob.parse_parameter(k, v)
                    c[name] = val
                conds.append(c)
        if duration is not None and not duration > 0:
            raise InputError("--duration must be positive")
        runs = synthesize_dataset(problem, out, conds, effects=effects, parameters=params, set_name=set_name,
                                  duration=duration, sampling_hz=sampling_hz, noise=_parse_noise(prob, noise),
                                  seed=seed, progress=_progress(quiet), settle=settle)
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
        """Compare PROBLEM with the runs in --data (errors, attractors, residual share per class, noise floor)."""
        from ..measure.compare import compare_runs, limit_blas_threads, plot_comparison
        from ..measure.fitting import problem_with_file

        limit_blas_threads(1)
        _fraction(skip, "--skip")
        if plot:
            from ..io.outputs import check_output

            check_output(plot, what="--plot", kind="folder")
        prob, runs = _load_runs(problem, data)
        prob, extra = problem_with_file(problem, prob, param_file)
        m = prob.measurement
        rep = compare_runs(prob, runs, extra, skip=skip, progress=_progress(quiet))
        tot = rep["total"]
        if not no_scan and tot["E"] >= 1.5 and m.effects:
            from ..measure.diagnose import effect_scan, scan_hint

            _progress(quiet)("compare: scanning the effects library for the hint")
            tot["effect_scan"] = effect_scan(problem, prob, rep["_preps"], extra)
            h = scan_hint(tot["effect_scan"], m)
            tot["hint_location"] = tot["hint"]
            tot["hint"] = h or ("no family of the effects library stands out; by location: " + tot["hint"])
        if plot:
            for prep, pred in zip(rep["_preps"], rep["_preds"]):
                plot_comparison(prep, pred, prob, Path(plot) / f"{prep.run.name}.png")
        if as_json:
            emit_json(_clean(rep))
            return
        chans = [m.channel(c) for c in rep["_preps"][0].channels]
        rates = list(rep["runs"][0]["rates"])
        head = f"{'run':8s} " + " ".join(f"{k:>9s}" for k in m.conditions) + f" {'E':>7s}"
        head += "".join(f" {c.name + (' ' + c.shown_unit if c.shown_unit else ''):>11s}" for c in chans)
        for nm in rates:
            ru = m.channel(rep["runs"][0]["rates"][nm]["channel"]).rate_unit or ""
            head += f" {nm + ' data':>11s} {'model':>8s}" + (f" [{ru}]" if ru else "")
        head += f" {'imp ms':>7s}  attractor"
        click.echo(head)
        for e in rep["runs"]:
            line = f"{e['run']:8s} " + " ".join(f"{_fmt_param(prob, k, v):>9s}" for k, v in e["conditions"].items())
            line += f" {e['E']:7.2f}"
            for c in chans:
                line += f" {_shown(e['rms'][c.name], c.shown_unit):11.4g}"
            for nm in rates:
                rv = e["rates"][nm]
                ru = m.channel(rv["channel"]).rate_unit or ""
                line += f" {_shown(rv['data'], ru):11.4g} {_shown(rv['model'], ru):8.4g}"
            it = "-" if e["impact_timing"] is None else f"{e['impact_timing'] * 1e3:.3f}"
            a = e["attractor"]
            mark = "ok" if a["matched"] == a["from_record_start"] else "other start"
            if a["attractors"][a["matched"]]["E"] > 3.0:
                mark = "none matches"
            line += f" {it:>7s}  {mark} ({a['n_found']} found)"
            click.echo(line)
        sig = ", ".join(f"sigma_{c.name} = {_shown(tot['noise_floor']['sigma'][c.name], c.shown_unit):.2g} "
                        f"{c.shown_unit}".rstrip() for c in chans)
        click.echo(f"total: E = {tot['E']:.3g} x noise floor ({sig}); {tot['hint']}")
        for e in rep["runs"]:  # the runs whose attractor is not the one the model reaches from their start
            if e["attractor"]["matched"] != e["attractor"]["from_record_start"]:
                click.echo(f"  {e['run']}: {e['attractor']['note']}")
        click.echo(f"{'class':24s} {'residual':>9s} {'local':>9s} {'time':>7s}")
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
    @click.option("--problem", "problem_path", type=click.Path(), default=None,
                  help="problem folder (default: the one recorded in the first branch file)")
    @click.option("--plot", type=click.Path(), default=None, help="PNG of the sweep over the branches")
    @click.option("--json", "as_json", is_flag=True)
    @guarded
    def compare_sweep_cmd(sweep_path, branch_files, labels, problem_path, plot, as_json):
        """A measured sweep (a summary quantity against one condition) against continuation branches:
        the discrepancy per measured point to the nearest stable branch value."""
        from ..io.hdf5 import list_branches, read_branch
        from ..measure.data import read_sweep
        from ..measure.sweeps import plot_sweep_discrepancy, sweep_discrepancy
        from ..model.problem import load_problem
        from .app import check_plot_output

        check_plot_output(plot)
        default = ["model", "refit"] + [f"model{i}" for i in range(3, 10)]
        labels = list(labels) + default[len(labels):len(branch_files)]
        if len(labels) != len(branch_files) or len(set(labels)) != len(labels):
            raise InputError("give one distinct --label per --branches file")
        sets = {lab: [read_branch(fn, nm) for nm in list_branches(fn)] for lab, fn in zip(labels, branch_files)}
        for lab, fn in zip(labels, branch_files):
            if not sets[lab]:
                raise InputError(f"{fn} holds no branches; was it written by 'hybridcont continue'?")
        if problem_path is None:
            problem_path = next((b["attrs"].get("problem_path") for brs in sets.values() for b in brs
                                 if b["attrs"].get("problem_path")), None)
            if not problem_path:
                raise InputError(f"{branch_files[0]} does not record its problem; give --problem FOLDER")
        prob = load_problem(problem_path)
        if prob.measurement is None or prob.measurement.sweep is None:
            raise InputError(f"problem {prob.name} declares no sweep quantity (Measurement.sweep)")
        sw = read_sweep(sweep_path, prob)
        rep = sweep_discrepancy(sw, sets, prob)
        if plot:
            plot_sweep_discrepancy(sw, rep, sets, plot, prob)
        if as_json:
            emit_json(_clean(rep))
            return
        sq = prob.measurement.sweep
        par = sw.parameter
        pu = prob.system.parameter(par).shown_unit
        qu = sq.monitor_unit
        head = f"{par + (' ' + pu if pu else ''):>9s} {sq.monitor + ' meas':>10s}"
        for lab in labels:
            head += f" {lab + (' ' + qu if qu else ''):>12s} {'diff':>8s}"
        click.echo(head)
        for p in rep["points"]:
            line = f"{_shown(p[par], pu):9.4g} {_shown(p['measured'], qu):10.4g}"
            for lab in labels:
                q = p[lab]
                if q["model"] is None:
                    line += f" {'-':>12s} {'-':>8s}"
                else:
                    flag = "" if q["stable"] else "u"
                    line += f" {_shown(q['model'], qu):11.4g}{flag or ' '} {_shown(q['discrepancy'], qu):8.3g}"
            click.echo(line)
        for lab in labels:
            t = rep["totals"][lab]
            rms = "-" if t["rms"] is None else f"{_shown(t['rms'], qu):.3g} {qu}"
            mx = "-" if t["max_abs"] is None else f"{_shown(t['max_abs'], qu):.3g} {qu}"
            click.echo(f"{lab}: rms discrepancy {rms}, max {mx} over {t['covered']} of {t['n_points']} points "
                       f"covered by a stable branch (u: only an unstable branch)")

    @main.command("diagnose")
    @click.argument("problem", type=click.Path())
    @click.option("--data", required=True, type=click.Path())
    @click.option("--candidate", "candidates", multiple=True, help="restrict to these effects (default: whole library)")
    @click.option("--skip", default=0.4, show_default=True)
    @click.option("--max-nfev", default=8, show_default=True, help="optimizer iterations per refinement")
    @click.option("--candidate-evaluations", default=None, type=int,
                  help="budget of each candidate's fit: evaluations of the training runs")
    @click.option("--candidate-seconds", default=None, type=float,
                  help="budget of each candidate's fit: seconds (a candidate that spends it is reported as cut short)")
    @click.option("--json", "as_json", is_flag=True)
    @click.option("--quiet", is_flag=True)
    @guarded
    def diagnose_cmd(problem, data, candidates, skip, max_nfev, candidate_evaluations, candidate_seconds, as_json,
                     quiet):
        """Which effect of the library explains the discrepancy between PROBLEM and --data?"""
        from ..measure.diagnose import diagnose

        if max_nfev < 1:
            raise InputError(f"--max-nfev must be at least 1 (got {max_nfev})")
        _fraction(skip, "--skip")
        prob, runs = _load_runs(problem, data)
        d = diagnose(problem, runs, candidates=list(candidates) or None, skip=skip, max_nfev=max_nfev,
                     progress=_progress(quiet), candidate_evaluations=candidate_evaluations,
                     candidate_seconds=candidate_seconds)
        if as_json:
            emit_json(_clean(d))
            return
        click.echo(f"baseline error: {d['baseline_error']:.3g} (nominal), {d['baseline_error_fitted']:.3g} (fitted), "
                   f"{d['baseline_error_validated']:.3g} (held-out runs {', '.join(d['held_out_runs']) or '-'}) "
                   f"x noise floor")
        click.echo(f"{'rank':>4s} {'effect':20s} {'E fit':>7s} {'E held-out':>10s} {'dBIC':>9s} {'time':>7s}  parameters")
        for r in d["ranked"]:
            ps = ", ".join(f"{k}={v:.4g}+-{(r['uncertainty'].get(k) or 0):.2g}" for k, v in r["parameters"].items())
            eq = f"  (equivalent: {', '.join(r['equivalent'])})" if r["equivalent"] else ""
            tags = "".join(f"  [{t}]" for t, on in (("cut short", r["cut_short"]), ("effect absent", r["absent"]))
                           if on)
            click.echo(f"{r['rank']:4d} {r['name']:20s} {r['error_after']:7.3g} {r['error_validated']:10.3g} "
                       f"{r['delta_bic']:9.1f} {r['seconds']:6.1f}s  {ps}{eq}{tags}")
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
        from ..io.outputs import check_output
        from ..measure.fitting import fit_sequence, write_parameter_file
        from .app import check_plot_output

        if max_nfev < 1:
            raise InputError(f"--max-nfev must be at least 1 (got {max_nfev})")
        _fraction(skip, "--skip")
        check_output(out, what="--out", suffixes=(".toml",))  # before the fit: a computed fit is never lost
        check_plot_output(plot)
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
            note = "  (cut short)" if s.get("fit") is not None and s["fit"].cut_short else ""
            click.echo(f"{s['label']:40s} E = {s['E']:8.3g} x noise floor{note}")
        click.echo(f"wrote {out}" + (f" and {plot}" if plot else ""))
