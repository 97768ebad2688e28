"""Command-line interface (click).

``hybridcont COMMAND --help`` documents each command.  Problem parameters are
given as ``--NAME VALUE`` with units (``--Pd 172.4mN --T 72.2ms --D 0.5``,
``--f 18.5Hz``); the parameter set as ``--set NAME`` or by the problem's own
word (``--surface aluminium`` for the capsule); a parameter file with
``--params FILE.toml``.  Every command prints a machine-readable summary with
``--json``.  Errors are one line on stderr with exit status 2.

Further commands are registered by modules listed in ``_COMMAND_MODULES``;
each defines ``register(main)``.
"""
from __future__ import annotations

import functools
import importlib
import json
import math
import os
import sys
from pathlib import Path

import click
import numpy as np

from .. import __version__
from ..errors import HybridContError, InputError

_COMMAND_MODULES: list[str] = ["hybridcont.cli.continuation", "hybridcont.cli.explore", "hybridcont.cli.measure",
                               "hybridcont.cli.campaign"]


# --------------------------------------------------------------------------
# shared helpers (used by every command module)
# --------------------------------------------------------------------------
def fail(message: str, code: int = 2, *, as_json: bool = False):
    """One line ``error: ...`` on stderr and exit ``code``; with ``as_json`` also the JSON object
    ``{"status": code, "error": message}`` on stdout, so a script reading ``--json`` output
    gets a document on failure too."""
    click.echo(f"error: {message}", err=True)
    if as_json:
        emit_json({"status": code, "error": message})
    sys.exit(code)


class Terminated(KeyboardInterrupt):
    """SIGTERM (or SIGHUP) received: handled like Ctrl-C, so the files being written are closed
    with what was computed so far."""

    def __init__(self, signum):
        super().__init__(signum)
        self.signum = signum


#: seconds a command has to end after Ctrl-C / SIGTERM before it is stopped hard
SIGNAL_GRACE = float(os.environ.get("HYBRIDCONT_SIGNAL_GRACE", "10"))
_ARMED: list = []  # timers armed by a first signal


def _hard_exit(code):  # pragma: no cover - ends the process
    try:
        sys.stderr.write(f"error: the command did not end {SIGNAL_GRACE:g} s after the signal: stopped; the output "
                         f"holds every point flushed so far\n")
        sys.stderr.flush()
    finally:
        os._exit(code)


def _on_signal(signum, frame):
    """Ctrl-C, SIGTERM, SIGHUP: raise in the main thread (the command closes its files with what
    it computed). An interruption raised inside a C extension can be lost (CasADi checks for
    signals inside its calls): if the command has not ended ``SIGNAL_GRACE`` s later, or on a
    second signal, the process ends at once, which leaves the outputs as a kill does (every
    flushed point kept)."""
    import signal
    import threading

    if _ARMED:
        _hard_exit(128 + signum)
    t = threading.Timer(SIGNAL_GRACE, _hard_exit, args=(128 + signum,))
    t.daemon = True
    t.start()
    _ARMED.append(t)
    if signum == signal.SIGINT:
        raise KeyboardInterrupt
    raise Terminated(signum)


def _install_signal_handlers() -> dict:
    """Install :func:`_on_signal` where the default handlers are; returns the previous ones."""
    import signal
    import threading

    previous = {}
    if threading.current_thread() is not threading.main_thread():
        return previous
    for name in ("SIGINT", "SIGTERM", "SIGHUP"):
        sig = getattr(signal, name, None)
        if sig is None:
            continue
        old = signal.getsignal(sig)
        if old in (signal.SIG_DFL, None) or (sig == signal.SIGINT and old is signal.default_int_handler):
            previous[sig] = old
            signal.signal(sig, _on_signal)
    return previous


def _restore_signal_handlers(previous: dict):
    import signal

    for t in _ARMED:
        t.cancel()
    _ARMED.clear()
    for sig, old in previous.items():
        signal.signal(sig, old if old is not None else signal.SIG_DFL)


def guarded(fn):
    """Turn library errors into a one-line message and exit status 2.

    An exception raised in a user's problem code (a problem folder's ``problem.py``,
    ``monitors.py`` ...) is the user's error too: exit 2 naming that file and line.  SIGTERM and
    SIGHUP are handled like Ctrl-C: the files being written keep every point so far."""

    @functools.wraps(fn)
    def wrapper(*args, **kw):
        from ..io.outputs import held_outputs, release_outputs_since

        handlers = _install_signal_handlers()
        locks = held_outputs()
        as_json = bool(kw.get("as_json"))
        try:
            return fn(*args, **kw)
        except HybridContError as exc:
            fail(str(exc).splitlines()[0] if str(exc).strip() else type(exc).__name__, as_json=as_json)
        except KeyboardInterrupt as exc:
            sig = getattr(exc, "signum", None)
            what = "interrupted" if sig is None else f"terminated by signal {sig}"
            click.echo(f"{what}: results computed so far have been kept", err=True)
            sys.exit(130 if sig is None else 128 + int(sig))
        except BrokenPipeError:  # output piped into e.g. `head`, which closed early
            try:
                sys.stdout = open(os.devnull, "w")
            except OSError:
                pass
            sys.exit(0)
        except click.exceptions.Exit:
            raise
        except click.ClickException:
            raise
        except Exception as exc:  # the user's problem code, or a bug: one line unless debugging
            if os.environ.get("HYBRIDCONT_DEBUG"):
                raise
            from ..model.problem import user_code_error

            where = user_code_error(exc)
            if where is not None:
                fail(f"the problem's code raised an error: {where}; fix the problem file", as_json=as_json)
            fail(f"internal error {type(exc).__name__}: {exc} (set HYBRIDCONT_DEBUG=1 for the traceback and "
                 f"please report it)".replace("\n", " "), code=1, as_json=as_json)
        finally:
            release_outputs_since(locks)  # the outputs this command claimed
            _restore_signal_handlers(handlers)

    return wrapper


def parse_extra_args(args, problem):
    """Split ``--NAME VALUE`` / ``--NAME=VALUE`` pairs into (set name, parameter overrides).

    Two options setting one parameter (``--T 72ms --f 18Hz``, or ``--T`` twice) are refused."""
    set_name = None
    overrides = {}
    given = {}  # parameter name -> the option that set it
    i = 0
    words = list(args)
    while i < len(words):
        w = words[i]
        if not w.startswith("--") or len(w) <= 2:
            raise InputError(f"unexpected argument '{w}'; parameters are given as --NAME VALUE (e.g. --T 72.2ms)")
        key = w[2:]
        if "=" in key:
            key, val = key.split("=", 1)
            i += 1
        else:
            if i + 1 >= len(words):
                raise InputError(f"option --{key} needs a value (e.g. --{key} 1.0)")
            val = words[i + 1]
            i += 2
        if key == "set" and "=" in val and val.split("=", 1)[0].strip() not in problem.parameter_sets:
            # '--set NAME=VALUE' as on continue/basins/sweep: a parameter override
            key, val = (part.strip() for part in val.split("=", 1))
        if key in ("set", problem.set_label):
            if set_name is not None:
                raise InputError(f"--{key} is given twice ({set_name}, {val}); give one")
            set_name = val
        else:
            pname, _ = problem.parse_parameter(key, val)  # validates name and value now (clear error)
            if pname in given:
                prev = given[pname]
                if prev == key:
                    raise InputError(f"--{key} is given twice; give it once")
                raise InputError(f"--{prev} and --{key} both set parameter {pname}; give one of them")
            given[pname] = key
            overrides[key] = val
    return set_name, overrides


def parse_assignments(text: str | None, what: str = "--x0") -> dict:
    """'Xr=1mm,Vr=0' -> {'Xr': '1mm', 'Vr': '0'}."""
    out = {}
    if not text:
        return out
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        if "=" not in part:
            raise InputError(f"{what}: '{part}' is not NAME=VALUE; write e.g. {what} Xr=1mm,Vr=0")
        k, v = part.split("=", 1)
        out[k.strip()] = v.strip()
    return out


def load_problem_arg(path):
    from ..model.problem import load_problem

    return load_problem(path)


def json_safe(obj):
    """``obj`` with numpy scalars and arrays as Python numbers and lists, paths as strings, and
    every NaN or infinity as None (JSON has no NaN: ``null`` is what other tools read)."""
    if isinstance(obj, dict):
        return {str(k) if not isinstance(k, (str, int, float, bool)) and k is not None else k: json_safe(v)
                for k, v in obj.items()}
    if isinstance(obj, (list, tuple, set)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    if isinstance(obj, (np.bool_, bool)):
        return bool(obj)
    if isinstance(obj, (np.integer, int)):
        return int(obj)
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if obj is None or isinstance(obj, str):
        return obj
    return str(obj)


def emit_json(obj):
    """Print ``obj`` as JSON on stdout (NaN and infinities as null)."""
    click.echo(json.dumps(json_safe(obj), indent=2, allow_nan=False))


def display_parameters(problem, values):
    from ..model.units import from_si

    out = {}
    for q in problem.system.parameters:
        out[q.name] = {"value": from_si(values[q.name], q.shown_unit), "unit": q.shown_unit}
    return out


def display_state(problem, z, pvec):
    from ..model.units import from_si

    vals = problem.coordinate_values(z, pvec)
    return {k: {"value": from_si(float(v[0]), problem.coordinates[k].shown_unit), "unit": problem.coordinates[k].shown_unit}
            for k, v in vals.items()}


def info(msg, quiet=False):
    if not quiet:
        click.echo(msg, err=True)


#: file suffixes the plots can be written as (matplotlib chooses the format by the suffix)
PLOT_SUFFIXES = (".png", ".pdf", ".svg")


def check_plot_output(path, what="--plot", *, derived=()):
    """Check a plot path (and the files named after it, ``derived`` suffixes such as
    ``"_phase"``) before the work; returns it as a Path, or None."""
    from ..io.outputs import check_output

    if path is None:
        return None
    p = check_output(path, what=what, suffixes=PLOT_SUFFIXES)
    for tail in derived:
        check_output(p.with_name(p.stem + tail + p.suffix), what=what, suffixes=PLOT_SUFFIXES)
    return p


def check_data_output(path, what="--out", *, inputs=(), others=()):
    """Check an HDF5 output path before the work and take its lock (held while this process
    runs); ``inputs``: (path, description) of files read by the command; ``others``: other
    outputs of the command, which must differ from this one."""
    from ..io.outputs import check_output, same_file

    if path is None:
        return None
    for o, desc in others:
        if o is not None and same_file(path, o):
            raise InputError(f"{what} {path} is also {desc}; give two different files")
    return check_output(path, what=what, inputs=inputs, lock=True)


def check_count(value, what, minimum=1, *, allow=()):
    if value in allow:
        return value
    if value < minimum:
        extra = f" (or {', '.join(map(str, allow))})" if allow else ""
        raise InputError(f"{what} must be at least {minimum}{extra} (got {value})")
    return value


def executor_options(f):
    """The --executor, --workers and --scheduler options of the commands that farm out simulations."""
    f = click.option("--executor", type=click.Choice(["process", "serial", "dask"]), default="process",
                     show_default=True, help="where the simulations run: local process pool (all cores), this "
                                             "process, or a Dask cluster")(f)
    f = click.option("--workers", type=int, default=None, help="processes of the local pool (default: all cores)")(f)
    f = click.option("--scheduler", default=None, help="Dask scheduler address (with --executor dask), e.g. "
                                                       "tcp://127.0.0.1:8786")(f)
    return f


def executor_from_options(executor, workers, scheduler):
    """The executor the --executor, --workers and --scheduler options ask for (checked)."""
    from ..explore.parallel import make_executor

    if workers is not None and workers < 1:
        raise InputError(f"--workers must be at least 1 (got {workers})")
    if executor != "dask" and scheduler:
        raise InputError("--scheduler is only used with --executor dask")
    if executor == "dask" and workers is not None:
        raise InputError("--workers sets the local pool; a Dask cluster has its own workers")
    return make_executor(executor, workers=workers, scheduler=scheduler)


def option_settings(pairs, cls):
    """--option NAME=VALUE,... -> dict with values typed like the fields of the settings dataclass ``cls``."""
    out = {}
    fields = cls.__dataclass_fields__
    for k, v in parse_assignments(pairs, "--option").items():
        if k not in fields:
            raise InputError(f"--option: unknown setting '{k}'; known: {', '.join(sorted(fields))}")
        default = fields[k].default
        try:
            if isinstance(default, bool):
                word = v.strip().lower()
                if word not in ("1", "true", "yes", "on", "0", "false", "no", "off"):
                    raise ValueError(v)
                out[k] = word in ("1", "true", "yes", "on")
            elif isinstance(default, int):
                out[k] = int(v)
            elif isinstance(default, float):
                out[k] = float(v)
            elif isinstance(default, tuple):
                out[k] = tuple(x for x in v.replace("+", " ").split() if x)
            else:
                out[k] = v
        except ValueError:
            raise InputError(f"--option {k}={v}: not a valid {type(default).__name__}") from None
    return out


# --------------------------------------------------------------------------
# the group
# --------------------------------------------------------------------------
@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="hybridcont")
def main():
    """hybridcont: continuation and bifurcation analysis of hybrid dynamical systems."""


EXTRA_ARGS = {"ignore_unknown_options": True, "allow_extra_args": True}


@main.command("simulate", context_settings=EXTRA_ARGS)
@click.argument("problem", type=click.Path())
@click.option("--params", "param_file", type=click.Path(), help="parameter file (TOML) with values and units")
@click.option("--x0", default=None, help="initial coordinates, e.g. Xr=1mm,Vr=0 (others default, capsule at rest)")
@click.option("--mode", "mode0", default=None, help="initial mode (default: inferred from the state)")
@click.option("--periods", type=int, default=300, show_default=True, help="forcing periods to simulate")
@click.option("--time", "duration", default=None, help="simulate this long instead (e.g. 2s)")
@click.option("--stop-at-steady", is_flag=True, help="stop as soon as a periodic steady state is confirmed")
@click.option("--steady-tol", type=float, default=1e-9, show_default=True, help="steady-state tolerance (relative max-norm at Poincare samples)")
@click.option("--max-period", type=int, default=8, show_default=True, help="largest period k looked for")
@click.option("--out", type=click.Path(), default=None, help="write the run to this HDF5 file")
@click.option("--plot", type=click.Path(), default=None, help="write a PNG of the time history")
@click.option("--plot-periods", type=int, default=5, show_default=True, help="periods shown in the plot (the last ones)")
@click.option("--history-periods", type=int, default=20, show_default=True, help="periods of sampled history stored in --out (0: none, -1: all)")
@click.option("--vary", default=None, help="simulate once per value of a parameter, e.g. --vary D=0.48,0.47,0.46 or --vary D=0.46:0.48:3; "
                                           "--plot then draws the displacement histories of all runs, one row each")
@click.option("--json", "as_json", is_flag=True, help="print a JSON summary on stdout")
@click.option("--quiet", is_flag=True, help="no progress output")
@click.pass_context
@guarded
def simulate_cmd(ctx, problem, param_file, x0, mode0, periods, duration, stop_at_steady, steady_tol, max_period,
                 out, plot, plot_periods, history_periods, vary, as_json, quiet):
    """Simulate PROBLEM (a problem folder) and report its steady state.

    Problem parameters follow as --NAME VALUE with units, e.g.

      hybridcont simulate problems/capsule --surface aluminium --Pd 172.4mN --T 72.2ms --D 0.5 --x0 Xr=1mm,Vr=0
    """
    from ..model.units import parse_quantity
    from ..simulation.simulator import SimulationOptions, simulate

    # everything is checked before the first simulation
    check_count(periods, "--periods")
    check_count(max_period, "--max-period")
    check_count(plot_periods, "--plot-periods")
    check_count(history_periods, "--history-periods", 0, allow=(-1,))
    if not steady_tol > 0:
        raise InputError("--steady-tol must be positive")
    if x0 is not None and not x0.strip():
        raise InputError("--x0 is empty; give initial coordinates NAME=VALUE,..., e.g. --x0 Xr=1mm,Vr=0 "
                         "(or leave the option out)")
    if vary and out:
        raise InputError("--out stores one run; with --vary run simulate once per value with --out")
    prob = load_problem_arg(problem)
    set_name, overrides = parse_extra_args(ctx.args, prob)
    values = prob.parameter_values(set_name, overrides, parameter_file=param_file)
    pv = prob.pvec(values)
    z0 = prob.initial_state(parse_assignments(x0), pv)
    sec = prob.seconds(pv)
    t_end = math.inf
    n_per = periods
    if duration is not None:
        t_s = parse_quantity(duration, "s", name="--time")
        if not (t_s > 0 and math.isfinite(t_s)):
            raise InputError("--time must be a positive finite duration, e.g. --time 2s")
        t_end = t_s / sec
        n_per = None
    if prob.system.poincare is None and n_per is not None:
        raise InputError(f"problem {prob.name} has no forcing period; give --time instead of --periods")
    check_plot_output(plot)
    check_data_output(out, others=[(plot, "the --plot file")])
    opts = SimulationOptions(steady_tol=steady_tol, max_period=max_period, stop_at_steady=stop_at_steady,
                             min_periods=min(10, periods))
    if vary:
        return _simulate_vary(prob, set_name, overrides, param_file, x0, mode0, vary, t_end, n_per, opts, plot,
                              plot_periods, as_json)
    bar = None
    if not quiet and n_per is not None and n_per >= 2000:
        from tqdm import tqdm

        bar = tqdm(total=n_per, unit="period", file=sys.stderr, desc="simulate")

    def progress(k):
        if bar is not None:
            bar.n = min(k, bar.total)
            bar.refresh()

    res = simulate(prob.system, pv, z0, t_end=t_end, periods=n_per, mode0=mode0, options=opts, progress=progress)
    if bar is not None:
        bar.close()
    summary = {
        "problem": prob.name,
        "status": res.status,
        "message": res.message,
        "periods_simulated": int(len(res.poincare_t)),
        "events": int(res.n_events),
        "simulated_time_s": (res.t_final - 0.0) * sec,
        "parameters": display_parameters(prob, values),
        "initial_state": display_state(prob, z0, pv),
        "final_state": display_state(prob, res.z_final, pv),
        "final_mode": res.mode_final,
        "steady_state": None,
        "k": None,
        "mode_sequence": None,
    }
    if res.steady is not None:
        st = prob.summarize(res.steady, pv)
        summary["steady_state"] = st
        summary["k"] = st["period_k"]
        summary["mode_sequence"] = st["mode_sequence"]
        summary.update(prob.headline(st))  # the problem's headline quantities (capsule: Vavg, Tc)
        summary["units"] = st.get("units", {})
    if out:
        from ..io.hdf5 import write_output, write_simulation

        th = None
        if history_periods != 0 and res.segments:
            pt = res.poincare_t
            t_a = res.segments[0].t0 if history_periods < 0 or len(pt) <= history_periods else pt[-history_periods - 1]
            nper = max(1, int(np.sum(pt >= t_a)))
            th = np.linspace(t_a, res.t_final, min(500_000, 400 * nper))
        write_output(out, lambda f: write_simulation(f, res, prob, t_history=th, summary=summary), problem=prob.name)
        summary["out"] = str(out)
    if plot:
        from ..plot.figures import plot_time_history

        desc = summary["steady_state"]["description"] if summary["steady_state"] and "description" in summary["steady_state"] else res.message
        ttl = ", ".join(f"{k}={v['value']:.6g}{v['unit']}" for k, v in summary["parameters"].items() if k in prob.title_parameters())
        plot_time_history(res, prob, plot, periods=plot_periods, title=f"{prob.name}: {ttl} - {desc}")
        summary["plot"] = str(plot)
    if as_json:
        emit_json(summary)
    else:
        click.echo(f"{prob.name}: {res.message}; {summary['periods_simulated']} periods, {res.n_events} events")
        if summary["steady_state"]:
            st = summary["steady_state"]
            units = st.get("units", {})
            extras = ", ".join(f"{k} = {v:.6g} {units.get(k, '')}".strip() for k, v in prob.headline(st).items())
            click.echo(f"steady state: period {st['period_k']} (mismatch {st['steady_error']:.2g})"
                       + (f"; {extras}" if extras else ""))
            if "description" in st:
                click.echo(f"  {st['description']}")
            click.echo("  mode sequence: " + " -> ".join(st["mode_sequence"]))
        fs = summary["final_state"]
        click.echo("final state: " + ", ".join(f"{k} = {v['value']:.6g} {v['unit']}".strip() for k, v in fs.items()))
        if out:
            click.echo(f"wrote {out}")
        if plot:
            click.echo(f"wrote {plot}")


def _simulate_vary(prob, set_name, overrides, param_file, x0, mode0, vary, t_end, n_per, opts, plot, plot_periods,
                   as_json):
    """simulate --vary NAME=V1,V2,...: one run per value, displacement histories in one figure."""
    from ..simulation.simulator import simulate

    from ..runs.campaign import parse_vary

    [(name, items)] = parse_vary([vary], prob)  # NAME=V1,V2,... or NAME=LO:HI:N, every value checked
    pname, _ = prob.parse_parameter(name, items[0])
    for k in overrides:
        if prob.parse_parameter(k, overrides[k])[0] == pname:
            raise InputError(f"--{k} and --vary {name}=... both set parameter {pname}; give one of them")
    starts = []  # every value checked before the first simulation
    for v in items:
        values = prob.parameter_values(set_name, {**overrides, name: v}, parameter_file=param_file)
        pv = prob.pvec(values)
        starts.append((v, pv, prob.initial_state(parse_assignments(x0), pv)))
    runs, rows = [], []
    for v, pv, z0 in starts:
        res = simulate(prob.system, pv, z0, t_end=t_end, periods=n_per, mode0=mode0, options=opts)
        row = {"value": v, "status": res.status, "message": res.message, "k": None}
        label = f"{name} = {v}"
        if res.steady is not None:
            st = prob.summarize(res.steady, pv)
            head = prob.headline(st)
            row.update(k=st["period_k"], **head, description=st.get("description", ""), units=st.get("units", {}))
            if head:
                first, val = next(iter(head.items()))
                label += f": {first} = {val:.4g} {row['units'].get(first, '')}".rstrip()
        runs.append((label, res))
        rows.append(row)
    summary = {"problem": prob.name, "parameter": pname, "runs": rows}
    if plot:
        from ..plot.figures import plot_displacement_histories

        fixed = ", ".join(f"{k}={v['value']:.6g}{v['unit']}" for k, v in display_parameters(
            prob, prob.parameter_values(set_name, overrides, parameter_file=param_file)).items()
            if k in prob.title_parameters() and k != pname)
        _, data = plot_displacement_histories(runs, prob, plot, periods=plot_periods,
                                              title=f"{prob.name}: {fixed}")
        for row, d in zip(rows, data):
            row["displacement_per_period"] = d["displacement_per_period"]
            row["displacement_unit"] = d["unit"]
        summary["plot"] = str(plot)
    if as_json:
        emit_json(summary)
        return
    for row in rows:
        head = {k: row[k] for k in prob.summary_keys if row.get(k) is not None}
        extra = "" if row["k"] is None else f"period {row['k']}" + "".join(
            f", {k} = {v:.6g} {row['units'].get(k, '')}".rstrip() for k, v in head.items()) + (
            f" - {row['description']}" if row.get("description") else "")
        click.echo(f"{name} = {row['value']}: {extra or row['message']}")
        if "displacement_per_period" in row:
            click.echo(f"  displacement per forcing period [{row['displacement_unit']}]: "
                       + ", ".join(f"{d:+.4g}" for d in row["displacement_per_period"]))
    if plot:
        click.echo(f"wrote {plot}")


def _register_all():
    for modname in _COMMAND_MODULES:
        try:
            mod = importlib.import_module(modname)
        except ImportError:  # pragma: no cover - a command module under construction
            continue
        mod.register(main)


_register_all()

if __name__ == "__main__":  # pragma: no cover
    main()
