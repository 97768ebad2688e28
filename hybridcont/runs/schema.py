"""Run files checked with their problem, before any work (the key tables: :mod:`hybridcont.io.schema`).

:func:`validate_run` checks a continuation run (after ``--set`` overrides) against the loaded
problem: the parameter set, parameter and coordinate names and values (units of the right
dimension, inside the parameters' bounds, no parameter set twice), the range (not empty), the
start (a simulation or a stored point, the start value inside the range), monitor names (in
``[plot] y``, events and active conditions), the settings (the settings objects' own checks),
the ``[plot]`` regions and the ``[switch]``; every ``[[branches]]`` table merged with the top
level, as it will run.  :func:`check_before_work` adds the output files (checked and locked,
never a start file); :func:`hybridcont.runs.runfile.run_continuation` calls it before the first
simulation.
"""
from __future__ import annotations

import difflib
import math
from pathlib import Path

from ..errors import HybridContError, InputError
from ..io.schema import (BASINS_RUN, CONTINUATION_RUN, SWEEP_RUN, Key, RunFileError, Where, check_explore_file,
                         check_run_file, parse_grid, show_value, where_file)
from .layout import expand_branches, output_path, run_settings, start_file, stored_start

__all__ = ["Key", "CONTINUATION_RUN", "BASINS_RUN", "SWEEP_RUN", "RunFileError", "check_run_file",
           "check_explore_file", "validate_run", "check_before_work", "monitor_names"]


class _StubBVP:
    """Just enough of a BVP for a problem's ``orbit_monitors(ctx)`` to name its monitors:
    one segment per mode, symbolic states and durations."""

    def __init__(self, system):
        import casadi as ca
        from types import SimpleNamespace

        self.system = system
        modes = list(system.mode_names)
        self.signature = SimpleNamespace(modes=modes)
        self.S = len(modes)
        self._Xs = [ca.MX.sym(f"X{i}", system.n, 3) for i in range(self.S)]
        self._Ts = [ca.MX.sym(f"T{i}") for i in range(self.S)]

    def _X(self, U, i):
        return self._Xs[i]

    def _T(self, U, i):
        return self._Ts[i]


def monitor_names(problem) -> set | None:
    """Names of the orbit monitors of ``problem`` (with ``period``), or None when they cannot
    be found without a BVP (the checks of monitor names are then skipped)."""
    cached = getattr(problem, "_schema_monitor_names", False)
    if cached is not False:
        return cached
    fn = getattr(problem, "orbit_monitors", None)
    names = {"period"}
    if fn is not None:
        try:
            import casadi as ca

            from ..orbits.bvp import MonitorContext

            ctx = MonitorContext(_StubBVP(problem.system), None, ca.MX.sym("p", len(problem.system.parameter_names)))
            names |= set(dict(fn(ctx)))
        except Exception:  # a monitor function that needs a real BVP: check names at run time
            names = None
    try:
        problem._schema_monitor_names = names
    except AttributeError:  # pragma: no cover
        pass
    return names


def _qty(problem, pname, v, where, what, *, bounds=True):
    """A value of parameter ``pname`` (number in the display unit or a string with a unit)
    -> display-unit number; dimension, finiteness and (with ``bounds``) the parameter's bounds
    checked."""
    from ..model.units import from_si, parse_quantity

    q = problem.system.parameter(pname)
    try:
        si = parse_quantity(v, q.unit, name=what, display_unit=q.shown_unit)
        if bounds:
            q.check(si, source=what)
    except InputError as exc:
        raise where.err(str(exc).splitlines()[0]) from None
    return from_si(si, q.shown_unit)


def _param(problem, name, where, what):
    if name not in problem.system.parameter_names:
        near = difflib.get_close_matches(name, problem.system.parameter_names, n=1)
        hint = f" (did you mean '{near[0]}'?)" if near else ""
        raise where.err(f"{what} '{name}' is not a parameter of problem {problem.name}{hint}; known: "
                        f"{', '.join(problem.system.parameter_names)}")
    return name


def _wrap(where, fn, *a, **kw):
    try:
        return fn(*a, **kw)
    except RunFileError:
        raise
    except HybridContError as exc:
        raise where.err(str(exc).splitlines()[0]) from None


def _check_fixed(run, problem, where):
    seen = {}
    for k, v in run.get("fixed", {}).items():
        pname, _ = _wrap(where, problem.parse_parameter, k, v)
        if pname in seen:
            raise where.err(f"{seen[pname]} and {k} both set parameter {pname}; keep one")
        seen[pname] = k
    return seen


def _check_monitor(name, known, where, what):
    if known is not None and name not in known:
        near = difflib.get_close_matches(name, sorted(known), n=1)
        hint = f" (did you mean '{near[0]}'?)" if near else ""
        raise where.err(f"{what} '{name}' is not a monitor of this run{hint}; known: {', '.join(sorted(known))}")


def _resolve(base: Path, p) -> Path:
    p = Path(str(p))
    return p if p.is_absolute() else base / p


def _check_settings(sset, where):
    _wrap(where, run_settings, {"settings": dict(sset)})


def validate_run(run: dict, problem, *, path=None, produced=()) -> None:
    """Check a continuation run (after ``--set`` overrides) against ``problem``, before any work.

    Every ``[[branches]]`` table is checked merged with the top level, as it will run, and so is
    the ``[switch]`` follow-up.  ``produced``: files this run writes before a later branch reads
    them (a later branch may start from the run's own output)."""
    file = where_file(path if path is not None else run.get("_file", run.get("_path")))
    check_run_file(run, file, set_label=problem.set_label)
    subs = expand_branches(run)
    for i, sub in enumerate(subs):
        label = f"[[branches]] #{i + 1} ('{sub.get('name')}'): " if "branches" in run else ""
        _validate_one(sub, problem, Where(file, label.rstrip(": ") if label else ""),
                      produced=produced if i > 0 else ())


def _validate_one(run, problem, where: Where, produced=()):
    base = Path(run.get("_path", "run.toml")).parent
    w = where
    sec = lambda name: Where(w.file, f"{w.section} [{name}]".strip())  # noqa: E731
    set_name = run.get("set", run.get(problem.set_label))
    if set_name is not None and set_name not in problem.parameter_sets:
        known = ", ".join(problem.parameter_sets) or "none"
        raise w.err(f"unknown {problem.set_label} '{set_name}' for problem {problem.name}; known: {known}")
    if run.get("params") is not None:
        pf = _resolve(base, run["params"])
        if not pf.is_file():
            raise w.err(f"params = \"{run['params']}\": no such file {pf}")
    _check_fixed(run, problem, sec("fixed"))
    values = _wrap(w, problem.parameter_values, set_name, dict(run.get("fixed", {})),
                   parameter_file=_resolve(base, run["params"]) if run.get("params") else None)
    cont = run.get("continuation", {})
    cw = sec("continuation")
    if "parameter" not in cont:
        raise cw.err("needs 'parameter' (the continuation parameter, e.g. parameter = \"T\")")
    pname = _param(problem, cont["parameter"], cw, "parameter")
    extra = list(cont.get("extra_parameters", []))
    for e in extra:
        _param(problem, e, cw, "extra parameter")
    if pname in extra or len(set(extra)) != len(extra):
        raise cw.err("extra_parameters must be distinct and differ from the continuation parameter")
    q = problem.system.parameter(pname)
    from ..model.units import from_si

    if "range" in cont:
        lo, hi = (_qty(problem, pname, v, cw, "range") for v in cont["range"])
        if not lo < hi:
            raise cw.err(f"range = {show_value(cont['range'])}: empty or reversed; give [lo, hi] with lo < hi")
    else:
        lo, hi = -math.inf, math.inf
    known = monitor_names(problem)
    if known is not None:
        known = known | {pname, *extra, "mu_max"} | set(cont.get("active", {}))
    for k in cont.get("active", {}):
        if k in ("fold", "pd") or k.startswith("graze:"):
            continue
        _check_monitor(k, known, cw, "active condition")
    if len(cont.get("active", {})) != len(extra):
        raise cw.err(f"{1 + len(extra)} free parameter(s) need {len(extra)} active condition(s) "
                     f"(continuation.active), got {len(cont.get('active', {}))}")
    st = run.get("start", {})
    sw = sec("start")
    if "file" in st:
        if "x0" in st:
            raise sw.err("give either x0 (simulate) or file (a stored point), not both")
        f = _resolve(base, st["file"])
        if not f.is_file() and not any(_same(f, p) for p in produced):
            raise sw.err(f"file = \"{st['file']}\": no such file {f}")
        if "attractor" not in st and "label" not in st and "index" not in st:
            raise sw.err("a start file needs label = \"...\" (with occurrence) or index = N, or attractor = N "
                         "for a basin file")
        if "label" in st and "index" in st:
            raise sw.err("give label (with occurrence) or index, not both")
        if f.is_file() and not any(_same(f, p) for p in produced):  # read the start point now, not after work
            if "attractor" in st:
                from ..explore.basins import read_basins

                ids = [a.id for a in _wrap(sw, read_basins, f).attractors]
                if st["attractor"] not in ids:
                    raise sw.err(f"{f}: no attractor {st['attractor']}; the file holds attractors "
                                 f"{', '.join(map(str, ids)) or 'none'}")
            else:
                _wrap(sw, stored_start, st, problem, base)
    else:
        for k in ("label", "index", "occurrence", "branch", "attractor", "switch"):
            if k in st:
                raise sw.err(f"'{k}' needs a start file (file = \"...\")")
        if "mode" in st and st["mode"] not in problem.system.mode_names:
            near = difflib.get_close_matches(str(st["mode"]), problem.system.mode_names, n=1)
            hint = f" (did you mean '{near[0]}'?)" if near else ""
            raise sw.err(f"mode = {show_value(st['mode'])} is not a mode of problem {problem.name}{hint}")
        x0 = st.get("x0", {})
        _wrap(sw, problem.initial_state, {k: (v if isinstance(v, str) else float(v)) for k, v in x0.items()},
              problem.pvec(values))
        if "mode" in st and st["mode"] not in problem.system.mode_names:
            raise sw.err(f"mode = {show_value(st['mode'])}: no such mode; modes: {', '.join(problem.system.mode_names)}")
        v0 = from_si(values[pname], q.shown_unit)
        if not lo <= v0 <= hi:
            raise w.err(f"the start value {pname} = {v0:g} {q.shown_unit} lies outside the range [{lo:g}, {hi:g}]; "
                        f"set it in [fixed] or change the range")
    mons = run.get("monitors", {})
    ev = mons.get("events", [])
    for e in (ev if isinstance(ev, list) else [{"monitor": k, "value": v} for k, v in ev.items()]):
        if "monitor" not in e:
            raise sec("monitors").err("every event needs monitor = \"NAME\" and value = number")
        _check_monitor(e["monitor"], known, sec("monitors"), "event monitor")
    _check_settings(run.get("settings", {}), sec("settings"))
    pl = run.get("plot", {})
    ys = pl.get("y", [])
    for y in [ys] if isinstance(ys, str) else ys:
        _check_monitor(y, known, sec("plot"), "y")
    if "regions" in pl:
        from ..explore.regions import classifier_for

        for c in [pl["regions"]] if isinstance(pl["regions"], str) else pl["regions"]:
            _wrap(sec("plot"), classifier_for, c, problem)
        if pl["regions"]:  # the regions plane: the continuation parameter and the first extra one
            if not extra:
                raise sec("plot").err("regions need a two-parameter run (continuation.extra_parameters): the plane "
                                      "is the continuation parameter against the first extra parameter")
            for key, name in (("xrange", pname), ("yrange", extra[0])):
                if key in pl:
                    a, b = (_qty(problem, name, v, sec("plot"), key) for v in pl[key])
                    if not a < b:
                        raise sec("plot").err(f"{key} = {show_value(pl[key])}: empty or reversed; give [min, max]")
            ini = pl.get("initial", [])
            for d in [ini] if isinstance(ini, dict) else ini:
                _wrap(sec("plot"), problem.initial_state,
                      {k: (v if isinstance(v, str) else float(v)) for k, v in d.items()}, problem.pvec(values))
    if "options" in pl:
        from ..explore.sweep import SweepSettings

        _wrap(sec("plot"), SweepSettings.from_dict, dict(pl["options"]), where="options")
    if "grid" in pl:
        _wrap(sec("plot"), parse_grid, pl["grid"])
    for swt in ([run["switch"]] if isinstance(run.get("switch"), dict) else list(run.get("switch") or [])):
        sww = sec("switch")
        if "range" in swt:
            a, b = (_qty(problem, pname, v, sww, "range") for v in swt["range"])
            if not a < b:
                raise sww.err(f"range = {show_value(swt['range'])}: empty or reversed; give [lo, hi] with lo < hi")
        if "settings" in swt:
            merged = {**run.get("settings", {}), **swt["settings"]}
            _check_settings(merged, sww)


def _same(a, b) -> bool:
    from ..io.outputs import same_file

    return same_file(a, b)


def check_before_work(run: dict, problem, *, out=None, log=None) -> list:
    """Everything a continuation run needs checked before its first simulation: the run (after
    overrides) against ``problem`` (:func:`validate_run`) and its output files, which are locked
    from now on (:func:`hybridcont.io.outputs.check_output`), never one of the run's start files.
    Returns the output paths, one per branch."""
    from ..io.outputs import check_output

    subs = expand_branches(run)
    outs = [output_path(sub, out) for sub in subs]
    validate_run(run, problem, produced=outs)
    starts = [(start_file(sub), f"the start file of branch {sub.get('name')!r}") for sub in subs[:1]]
    for o in dict.fromkeys(outs):
        existed = o.is_file()
        check_output(o, what="--out" if out else "the run file's out", inputs=starts, lock=True)
        if existed and log:
            log(f"{o} exists: it is replaced by this run")
    return outs
