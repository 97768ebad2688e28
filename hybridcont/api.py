"""The Python API: what the command line does, as functions for scripts and notebooks.

Everything here is a thin layer over the same code the CLI runs (problems, the simulator, run
files and their execution, the HDF5 readers and the plots), so a notebook and a command give
the same numbers::

    import hybridcont as hc

    prob = hc.load_problem("problems/capsule")
    res = hc.simulate_problem(prob, T="72.2 ms", x0={"Xr": "1 mm"})
    hc.summarize(prob, res)["Vavg"]                         # mm/s

    branches = hc.continue_run("problems/capsule/runs/fig5.toml", out="fig5.h5")
    fig5 = branches[0]                                      # a StoredBranch
    fig5.param, fig5["Vavg"], fig5.stable                   # arrays
    fig5.point("SN1").param                                 # ms
    fig5.to_dataframe()                                     # with pandas installed
    hc.plot_branch("fig5.h5", "fig5.png")

:func:`continue_branch` poses a run from arguments (the keys of a run file's sections).
"""
from __future__ import annotations

from pathlib import Path

from .errors import InputError
from .model.problem import Problem, load_problem

_LAZY = {"StoredBranch": "io.branches", "load_branch": "io.branches", "load_branches": "io.branches"}

__all__ = ["simulate_problem", "summarize", "continue_run", "continue_branch", "plot_branch", "load_branch",
           "load_branches", "StoredBranch"]


def _problem(problem, options=None) -> Problem:
    if isinstance(problem, Problem):
        return problem
    return load_problem(problem, **dict(options or {}))


def simulate_problem(problem, *, x0=None, periods: int | None = 300, time=None, set: str | None = None,
                     params=None, mode=None, options=None, **values):
    """Simulate a problem (a :class:`Problem` or its folder) as ``hybridcont simulate`` does.

    ``values``: parameters with units (``T="72.2 ms"``, ``Pd="172.4 mN"``; numbers are SI);
    ``set``: a parameter set of the problem; ``params``: a parameter file; ``x0``: initial
    coordinates (``{"Xr": "1 mm"}``); ``periods`` forcing periods, or ``time`` (``"2 s"``)
    instead; ``options``: :class:`~hybridcont.simulation.simulator.SimulationOptions`.
    Returns the :class:`~hybridcont.simulation.simulator.SimulationResult` (``.steady`` is the
    periodic steady state found, if any; :func:`summarize` reads it)."""
    from .model.units import parse_quantity
    from .simulation.simulator import SimulationOptions, simulate

    prob = _problem(problem)
    pv = prob.pvec(prob.parameter_values(set, values, parameter_file=params))
    z0 = prob.initial_state(dict(x0 or {}), pv)
    t_end = float("inf")
    if time is not None:
        t_s = parse_quantity(time, "s", name="time") if isinstance(time, str) else float(time)
        if not t_s > 0:
            raise InputError("time must be positive")
        t_end, periods = t_s / prob.seconds(pv), None
    elif periods is None or periods < 1:
        raise InputError("give periods >= 1 or a time")
    return simulate(prob.system, pv, z0, t_end=t_end, periods=periods, mode0=mode,
                    options=options or SimulationOptions())


def summarize(problem, result) -> dict | None:
    """The problem's summary of the periodic steady state a simulation reached (None if none)."""
    prob = _problem(problem)
    return None if result.steady is None else prob.summarize(result.steady, result.pvec)


def _overrides(set_values) -> list:
    if set_values is None:
        return []
    if isinstance(set_values, dict):
        return [f"{k}={v}" for k, v in set_values.items()]
    return [str(s) for s in set_values]


def continue_run(run, *, set=None, out=None, plot=None, log=None) -> list:
    """Run a run file (path, or a dict as read from one) as ``hybridcont continue`` does.

    ``set``: overrides as ``--set`` takes them, a dict (``{"Pd": "183.3 mN",
    "settings.max_steps": 50}``) or ``KEY=VALUE`` strings; ``out``: the HDF5 file (default the
    run file's); ``plot``: a PNG path for the diagram (None: none); ``log``: a callable taking
    the progress lines (None: quiet).  Returns the branches written, as :class:`StoredBranch`."""
    from .runs.runfile import run_continuation

    done = run_continuation(run, overrides=_overrides(set), out=out, log=log,
                            command=f"hybridcont.continue_run({str(run)!r})" if not isinstance(run, dict) else None)
    path = done[0][0].out
    if plot:
        from .plot.figures import plot_branch_file

        plot_branch_file(path, plot, branch=None if len(done) > 1 else done[0][0].name)
    from .io.branches import load_branch

    return [load_branch(path, cr.name) for cr, _ in done]


def continue_branch(problem, *, parameter: str, range, out, fixed=None, start=None, direction=None,
                    settings=None, monitors=None, name: str = "branch", set: str | None = None, params=None,
                    options=None, extra_parameters=(), active=None, plot=None, log=None) -> "StoredBranch":
    """Continue a branch posed from arguments instead of a run file; the arguments are a run
    file's keys (README, "Run files"): ``problem`` (folder), ``parameter`` and ``range``
    (``["50 ms", "90 ms"]``), ``fixed`` parameter values with units (including the start value
    of the parameter), ``start`` (``{"x0": {...}, "periods": 300}`` or ``{"file": ..., "label":
    "PD"}``), ``direction`` (``"up"``/``"down"``; default both ways through the start, as in a run
    file), ``settings``, ``monitors`` (``{"events": [...]}``), ``set`` (the
    parameter set), ``params`` (a parameter file), ``options`` (problem options, e.g.
    ``{"effects": ["speed_friction"]}``), ``extra_parameters`` and ``active`` (two-parameter
    runs).  Returns the :class:`StoredBranch` written to ``out``."""
    folder = problem.path if isinstance(problem, Problem) else Path(problem)
    if folder is None:
        raise InputError("continue_branch needs a problem loaded from a folder (load_problem(path)) or the folder")
    cont = {"parameter": parameter, "range": list(range)}
    if direction is not None:
        cont["direction"] = direction
    if extra_parameters:
        cont["extra_parameters"] = list(extra_parameters)
    if active:
        cont["active"] = dict(active)
    run = {"problem": str(Path(folder).resolve()), "_path": str(Path.cwd() / f"{name}.toml"), "name": name,
           "out": str(out), "fixed": dict(fixed or {}), "continuation": cont, "start": dict(start or {}),
           "settings": dict(settings or {}), "monitors": dict(monitors or {})}
    for key, value in (("set", set), ("params", params), ("options", options)):
        if value:
            run[key] = value if key != "params" else str(Path(value).resolve())
    return continue_run(run, plot=plot, log=log)[0]


def plot_branch(path, png, **options):
    """The bifurcation diagram of a continuation file as ``hybridcont plot`` draws it (keyword
    options of :func:`hybridcont.plot.figures.plot_branch_file`: ``x``, ``ys``, ``branch``,
    ``numbering``, ``names``, ``named``, ``title``)."""
    from .plot.figures import plot_branch_file

    return plot_branch_file(path, png, **options)


def _lazy(namespace, table, name):
    """Module attribute ``name`` imported on first use from the submodule ``table[name]`` (of
    hybridcont) and kept in ``namespace`` (a module's globals); for modules' ``__getattr__``."""
    if name not in table:
        raise AttributeError(f"module {namespace['__name__']!r} has no attribute {name!r}")
    import importlib

    value = namespace[name] = getattr(importlib.import_module(f"hybridcont.{table[name]}"), name)
    return value


def __getattr__(name):  # the results API (h5py with it) is imported on first use, not with the package
    return _lazy(globals(), _LAZY, name)
