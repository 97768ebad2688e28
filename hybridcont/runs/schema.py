"""The schema of every run file (continuation, basins, sweep), checked before any work.

One declaration per key: the key's name, what it may hold and what it means.  Every reader of
a run file calls :func:`check_run_file` (continuation runs, by ``load_run``) or
:func:`check_explore_file` (basins and sweep run files) once the TOML is read; the continuation
CLI then calls :func:`validate_run` with the problem loaded, before the start simulation.
An unknown key anywhere (top level, any section, ``[[branches]]`` tables, ``[switch]``, inline
tables such as ``[start] x0``) is an error naming the key and the section, with the nearest
allowed key when the name looks like a typo.  Values are checked for their type here, and, with
the problem, for their meaning: parameter and coordinate names, units of the right dimension,
ranges, monitor names, settings (the settings objects' own checks run up front).

**Adding a key** is one line in the table of its section, e.g. in ``CONTINUATION``::

    "corner_tol": Key(NUMBER, "tolerance of coinciding events", positive=True),

A key whose value is itself a table with known keys takes ``keys=`` (another dict of Keys); a
table of free names (parameters, coordinates, monitors) takes ``values=`` (the Key of each
value; the names are checked with the problem).  Kinds: ``STR``, ``INT``, ``NUMBER`` (int or
float, never a bool), ``BOOL``, ``QUANTITY`` (a number or a string with a unit), ``LIST``,
``TABLE``; a tuple of kinds allows each (``(STR, LIST)``).  Problem-aware checks of a new key
go into :func:`validate_run`.
"""
from __future__ import annotations

import difflib
import math
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import HybridContError, InputError

__all__ = ["Key", "CONTINUATION_RUN", "BASINS_RUN", "SWEEP_RUN", "check_run_file", "check_explore_file",
           "validate_run", "check_before_work", "monitor_names", "RunFileError"]


class RunFileError(InputError):
    """A run file that does not follow the schema (one line: file, section, key, fix)."""


STR, INT, NUMBER, BOOL, QUANTITY, LIST, TABLE = "str", "int", "number", "bool", "quantity", "list", "table"

_KIND_TEXT = {
    STR: "a string", INT: "an integer", NUMBER: "a number", BOOL: "true or false",
    QUANTITY: "a number or a string with a unit", LIST: "a list", TABLE: "a table",
}


@dataclass(frozen=True)
class Key:
    """One key of a run-file section: its kind(s), a short meaning, and simple value checks.

    ``keys``: the known keys of a table value; ``values``: the Key of every value of a table of
    free names; ``items``: the Key of every list item; ``choices``: allowed values;
    ``minimum`` (inclusive) / ``positive``: number bounds; ``length``: exact list length."""

    kind: object
    doc: str = ""
    keys: dict | None = None
    values: "Key | None" = None
    items: "Key | None" = None
    choices: tuple = ()
    minimum: float | None = None
    positive: bool = False
    length: int | None = None
    example: str = ""

    def kinds(self):
        return self.kind if isinstance(self.kind, tuple) else (self.kind,)


# --------------------------------------------------------------------------
# continuation run files (hybridcont continue)
# --------------------------------------------------------------------------
_POSINT = dict(minimum=1)

SETTINGS = {  # ContinuationSettings (core) and OrbitSettings (orbits) fields
    "ds": Key(NUMBER, "initial arclength step", positive=True),
    "ds_min": Key(NUMBER, "smallest step", positive=True),
    "ds_max": Key(NUMBER, "largest step", positive=True),
    "max_steps": Key(INT, "steps at most", **_POSINT),
    "newton_tol": Key(NUMBER, "Newton tolerance", positive=True),
    "newton_max_iter": Key(INT, "Newton iterations at most", **_POSINT),
    "step_grow": Key(NUMBER, "step growth factor (>= 1)", positive=True),
    "step_shrink": Key(NUMBER, "step reduction factor in (0, 1)", positive=True),
    "fast_iterations": Key(INT, "Newton iterations below which the step grows", minimum=0),
    "max_angle": Key(NUMBER, "largest angle between tangents (radians)", positive=True),
    "event_tol": Key(NUMBER, "location tolerance of special points", positive=True),
    "event_max_iter": Key(INT, "iterations of special-point location", **_POSINT),
    "detect_folds": Key(BOOL, "detect folds"),
    "ntst": Key(INT, "collocation intervals per segment", minimum=2),
    "ncol": Key(INT, "collocation points per interval (1..8)", minimum=1),
    "adapt_mesh": Key(BOOL, "adapt the mesh of every new mode sequence"),
    "max_restarts": Key(INT, "mode-sequence changes allowed", minimum=0),
    "restart_step": Key(NUMBER, "arclength step beyond a located change", positive=True),
    "detect_pd": Key(BOOL, "detect period doublings"),
    "detect_ns": Key(BOOL, "detect Neimark-Sacker points"),
    "profile_every": Key(INT, "store the orbit profile every k-th point", minimum=0),
    "stability_tol": Key(NUMBER, "multiplier modulus tolerance of stability", positive=True),
    "check_validity": Key(BOOL, "detect mode-sequence changes"),
}

_RANGE = Key(LIST, "[lo, hi] in the display unit or strings with units", items=Key(QUANTITY), length=2,
             example='range = ["50 ms", "90 ms"]')
_DIRECTION = Key((STR, INT), "\"both\" (default: through the start both ways) or one: \"up\", \"down\" (or 1, -1)",
                 choices=("both", "up", "down", "+", "-", 1, -1), example='direction = "up"')

CONTINUATION = {
    "parameter": Key(STR, "the continuation parameter", example='parameter = "T"'),
    "range": _RANGE,
    "direction": _DIRECTION,
    "extra_parameters": Key(LIST, "further free parameters (two-parameter runs)", items=Key(STR)),
    "active": Key(TABLE, "conditions held fixed: {fold = 0.0}, {pd = 0.0}, {MONITOR = value}",
                  values=Key(NUMBER)),
}

START = {
    "x0": Key(TABLE, "initial coordinates, simulated to the steady state", values=Key(QUANTITY),
              example='x0 = {Xr = "1 mm"}'),
    "periods": Key(INT, "forcing periods simulated from x0", **_POSINT),
    "max_period": Key(INT, "largest period k looked for", **_POSINT),
    "file": Key(STR, "start from a stored point (continuation file) or an attractor (basin file)"),
    "branch": Key(STR, "branch of the start file"),
    "label": Key(STR, "special-point label of the start file (e.g. \"GR\")"),
    "occurrence": Key(INT, "which point with that label (1 = first)", **_POSINT),
    "param": Key(QUANTITY, "the point with that label nearest to this parameter value (instead of occurrence)"),
    "index": Key(INT, "point index in the start file", minimum=0),
    "attractor": Key(INT, "attractor number of a basin file", minimum=0),
    "switch": Key(STR, "branch switching at the start point", choices=("period_doubling", "pd", "PD")),
    "period_k": Key(INT, "forcing periods per orbit period of the start orbit", **_POSINT),
}

EVENT = {
    "monitor": Key(STR, "monitor name"),
    "value": Key(NUMBER, "value of the monitor at the event"),
    "label": Key(STR, "label of the special point"),
}

MONITORS = {
    "events": Key((LIST, TABLE), "user events: [{monitor = \"Vavg\", value = 0.0, label = \"V0\"}] or {Vavg = 0.0}",
                  items=Key(TABLE, keys=EVENT), values=Key(NUMBER)),
}

PLOT = {
    "y": Key((STR, LIST), "monitors on the vertical axes", items=Key(STR), example='y = ["Tc", "Vavg"]'),
    "regions": Key((STR, LIST), "region classifiers drawn after the run", items=Key(STR)),
    "grid": Key((INT, STR, LIST), "region samples: N, \"NXxNY\" or [NX, NY]", items=Key(INT)),
    "xrange": Key(LIST, "region window on x", items=Key(QUANTITY), length=2),
    "yrange": Key(LIST, "region window on y", items=Key(QUANTITY), length=2),
    "initial": Key((TABLE, LIST), "initial conditions simulated at every region sample",
                   values=Key(QUANTITY), items=Key(TABLE, values=Key(QUANTITY))),
    "chains": Key(LIST, "axes along which attractors are followed", items=Key(STR, choices=("x", "y"))),
    "vtol": Key(NUMBER, "sign classifiers of the regions: |value| up to this counts as zero (the quantity's unit)",
                positive=True),
    "options": Key(TABLE, "region simulation settings (SweepSettings fields)", values=Key((INT, NUMBER, STR, BOOL, LIST))),
    "numbering": Key(STR, "order in which points of one label are numbered",
                     choices=("arclength", "ascending", "descending")),
    "names": Key(TABLE, "a label's prefix or its list of names, e.g. {SN = \"F\"}, {PD = [\"PD2\", \"PD1\"]}",
                 values=Key((STR, LIST), items=Key(STR))),
    "named": Key((STR, LIST), "labels named in the diagram (\"all\" or a list; others are marked)", items=Key(STR)),
}

SWITCH = {
    "at": Key(STR, "special point to switch at", choices=("PD",)),
    "occurrence": Key(INT, "which one (1 = first, along the branch as stored)", **_POSINT),
    "param": Key(QUANTITY, "the PD nearest to this parameter value (instead of occurrence)"),
    "name": Key(STR, "name of the new branch"),
    "direction": _DIRECTION,
    "range": _RANGE,
    "settings": Key(TABLE, "settings of the new branch", keys=SETTINGS),
}

#: the top level of a continuation run file (``[[branches]]`` tables take the same keys)
CONTINUATION_RUN = {
    "problem": Key(STR, "problem folder, relative to the run file"),
    "set": Key(STR, "parameter set of the problem"),
    "params": Key(STR, "parameter file (e.g. from hybridcont fit), relative to the run file"),
    "out": Key(STR, "output HDF5 file, relative to the run file"),
    "name": Key(STR, "branch name in the file"),
    "options": Key(TABLE, "options of the problem's build_problem()", values=Key((STR, INT, NUMBER, BOOL, LIST))),
    "fixed": Key(TABLE, "parameter values (with units)", values=Key(QUANTITY), example='Pd = "172.4 mN"'),
    "continuation": Key(TABLE, "continuation parameter, range, direction", keys=CONTINUATION),
    "start": Key(TABLE, "the start orbit", keys=START),
    "monitors": Key(TABLE, "user events on monitors", keys=MONITORS),
    "settings": Key(TABLE, "continuation and orbit settings", keys=SETTINGS),
    "plot": Key(TABLE, "plotted monitors and regions", keys=PLOT),
    "switch": Key((TABLE, LIST), "branch switching after the run: [switch], or a chain [[switch]] (each at a PD of "
                  "the branch the one before started); inside [[branches]]: that branch's own", keys=SWITCH,
                  items=Key(TABLE, keys=SWITCH)),
    "branches": Key(LIST, "several runs into one file, each overriding the top level", items=Key(TABLE)),
}

# --------------------------------------------------------------------------
# basins and sweep run files (hybridcont basins / sweep)
# --------------------------------------------------------------------------
_OUTPUT = {"out": Key(STR, "HDF5 file the results stream into"), "plot": Key(STR, "PNG")}
_AXIS = {"name": Key(STR, "initial coordinate"), "min": Key(QUANTITY), "max": Key(QUANTITY),
         "n": Key(INT, "samples")}

BASINS_RUN = {
    "problem": Key(STR, "problem folder, relative to the run file"),
    "set": Key(STR, "parameter set of the problem"),
    "parameters": Key(TABLE, "parameter values (with units)", values=Key(QUANTITY)),
    "grid": Key(TABLE, "grid of initial coordinates", keys={"x": Key(TABLE, keys=_AXIS), "y": Key(TABLE, keys=_AXIS)}),
    "fixed": Key(TABLE, "the other initial coordinates", values=Key(QUANTITY)),
    "settings": Key(TABLE, "BasinSettings fields", values=Key((INT, NUMBER, BOOL))),
    "output": Key(TABLE, "output files", keys=_OUTPUT),
}

SWEEP_RUN = {
    "problem": Key(STR, "problem folder, relative to the run file"),
    "set": Key(STR, "parameter set of the problem"),
    "parameters": Key(TABLE, "parameter values (with units)", values=Key(QUANTITY)),
    "sweep": Key(TABLE, "the swept parameter and its values", keys={
        "parameter": Key(STR), "min": Key(QUANTITY), "max": Key(QUANTITY), "step": Key(QUANTITY),
        "n": Key(INT, minimum=2), "values": Key(LIST, items=Key(QUANTITY))}),
    "initial": Key((LIST, TABLE), "fixed initial conditions", items=Key(TABLE, values=Key(QUANTITY)),
                   values=Key(QUANTITY)),
    "settings": Key(TABLE, "SweepSettings fields", values=Key((INT, NUMBER, STR, BOOL, LIST))),
    "output": Key(TABLE, "output files", keys=_OUTPUT),
}


# --------------------------------------------------------------------------
# structural checks (no problem needed)
# --------------------------------------------------------------------------
def _is_kind(v, kind) -> bool:
    if kind == STR:
        return isinstance(v, str)
    if kind == INT:
        return isinstance(v, int) and not isinstance(v, bool)
    if kind == NUMBER:
        return isinstance(v, (int, float)) and not isinstance(v, bool)
    if kind == BOOL:
        return isinstance(v, bool)
    if kind == QUANTITY:
        return isinstance(v, (int, float, str)) and not isinstance(v, bool)
    if kind == LIST:
        return isinstance(v, list)
    if kind == TABLE:
        return isinstance(v, dict)
    raise ValueError(kind)  # pragma: no cover


def _show(v) -> str:
    """A value as it would be written in TOML (shortened)."""
    import json

    try:
        s = json.dumps(v, ensure_ascii=False)
    except (TypeError, ValueError):
        s = repr(v)
    return s if len(s) <= 40 else s[:37] + "..."


class _Where:
    """Location of a value for messages: file, section path, key."""

    def __init__(self, file, section="", *, tables=False):
        self.file = file
        self.section = section
        self.tables = tables  # the keys below are sections: [name]

    def sub(self, name):
        if not self.section:
            return _Where(self.file, f"[{name}]")
        return _Where(self.file, f"{self.section} [{name}]" if self.tables else f"{self.section} {name}")

    def item(self, i):
        return _Where(self.file, f"{self.section} #{i + 1}")

    def err(self, msg):
        loc = f"{self.section}: " if self.section else ""
        return RunFileError(f"{self.file}: {loc}{msg}")


def _unknown(where, key, allowed):
    near = difflib.get_close_matches(str(key), list(allowed), n=1, cutoff=0.6)
    hint = f" (did you mean '{near[0]}'?)" if near else ""
    sec = where.section or "the top level"
    return RunFileError(f"{where.file}: unknown key '{key}' in {sec}{hint}; allowed: {', '.join(sorted(allowed))}")


def _check_value(v, key: Key, where: _Where, name: str):
    kinds = key.kinds()
    if not any(_is_kind(v, k) for k in kinds):
        want = " or ".join(_KIND_TEXT[k] for k in kinds)
        ex = f" (e.g. {key.example})" if key.example else ""
        raise where.err(f"{name} = {_show(v)}: expected {want}{ex}")
    if isinstance(v, float) and not math.isfinite(v):
        raise where.err(f"{name} = {_show(v)}: not a finite number")
    if key.choices and not isinstance(v, (list, dict)) and v not in key.choices:
        raise where.err(f"{name} = {_show(v)}: must be one of {', '.join(_show(c) for c in key.choices)}")
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        if key.positive and not v > 0:
            raise where.err(f"{name} = {v!r}: must be positive")
        if key.minimum is not None and v < key.minimum:
            raise where.err(f"{name} = {v!r}: must be at least {key.minimum:g}")
    if isinstance(v, list):
        if key.length is not None and len(v) != key.length:
            ex = f" (e.g. {key.example})" if key.example else ""
            raise where.err(f"{name}: expected {key.length} values, got {len(v)}{ex}")
        if key.items is not None:
            for i, it in enumerate(v):
                _check_value(it, key.items, where, f"{name}[{i}]")
    if isinstance(v, dict):
        inner = where.sub(name)
        if key.keys is not None:
            check_table(v, key.keys, inner)
        elif key.values is not None:
            for k, x in v.items():
                _check_value(x, key.values, inner, str(k))


def check_table(data: dict, keys: dict, where: _Where):
    """Check every key of ``data`` against ``keys`` (unknown keys, kinds, simple bounds)."""
    for k, v in data.items():
        if str(k).startswith("_"):  # internal (the reader's _path, _text)
            continue
        if k not in keys:
            raise _unknown(where, k, keys)
        _check_value(v, keys[k], where, str(k))


def _where_file(path):
    return str(path) if path is not None else "run file"


def check_run_file(data: dict, path=None, *, set_label: str | None = None):
    """Structural check of a continuation run file (before the problem is loaded).

    The problem's parameter-set word (``surface`` for the capsule) is allowed beside ``set``;
    with ``set_label=None`` the only top-level key not in the schema that is let through is one
    string-valued key (checked again by :func:`validate_run` once the problem is known)."""
    w = _Where(_where_file(path))
    top = dict(CONTINUATION_RUN)
    if set_label:
        top[set_label] = Key(STR, "parameter set of the problem")
    branches = data.get("branches")
    tables = [data] + (branches if isinstance(branches, list) and all(isinstance(b, dict) for b in branches) else [])
    if set_label is None:  # the set word is judged with the problem: let one unknown string key through
        pending = {k for t in tables for k in t if not str(k).startswith("_") and k not in top and isinstance(t[k], str)}
        if len(pending) == 1:
            top[pending.pop()] = Key(STR)
    check_table(data, top, w)
    if "problem" not in data:
        raise w.err("no 'problem' key; give the problem folder, e.g. problem = \"..\"")
    if branches is not None:
        btop = {k: v for k, v in top.items() if k != "branches"}
        for i, b in enumerate(branches):
            name = f" ('{b['name']}')" if isinstance(b.get("name"), str) else ""
            check_table(b, btop, _Where(w.file, f"[[branches]] #{i + 1}{name}", tables=True))


def check_explore_file(data: dict, path=None, *, kind: str, set_label: str | None = None):
    """Structural check of a basins (``kind="basins"``) or sweep (``"sweep"``) run file."""
    w = _Where(_where_file(path))
    top = dict(BASINS_RUN if kind == "basins" else SWEEP_RUN)
    if set_label:
        top[set_label] = Key(STR, "parameter set of the problem")
    check_table(data, top, w)


# --------------------------------------------------------------------------
# checks with the problem (before any simulation)
# --------------------------------------------------------------------------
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
    from .runfile import run_settings

    _wrap(where, run_settings, {"settings": dict(sset)})


def validate_run(run: dict, problem, *, path=None, produced=()) -> None:
    """Check a continuation run (after ``--set`` overrides) against ``problem``, before any work.

    Every ``[[branches]]`` table is checked merged with the top level, as it will run, and so is
    the ``[switch]`` follow-up.  ``produced``: files this run writes before a later branch reads
    them (a later branch may start from the run's own output)."""
    from .runfile import expand_branches

    file = _where_file(path if path is not None else run.get("_file", run.get("_path")))
    check_run_file(run, file, set_label=problem.set_label)
    subs = expand_branches(run)
    for i, sub in enumerate(subs):
        label = f"[[branches]] #{i + 1} ('{sub.get('name')}'): " if "branches" in run else ""
        _validate_one(sub, problem, _Where(file, label.rstrip(": ") if label else ""),
                      produced=produced if i > 0 else ())


def _validate_one(run, problem, where: _Where, produced=()):
    base = Path(run.get("_path", "run.toml")).parent
    w = where
    sec = lambda name: _Where(w.file, f"{w.section} [{name}]".strip())  # noqa: E731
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
            raise cw.err(f"range = {_show(cont['range'])}: empty or reversed; give [lo, hi] with lo < hi")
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
    else:
        for k in ("label", "index", "occurrence", "branch", "attractor", "switch"):
            if k in st:
                raise sw.err(f"'{k}' needs a start file (file = \"...\")")
        x0 = st.get("x0", {})
        _wrap(sw, problem.initial_state, {k: (v if isinstance(v, str) else float(v)) for k, v in x0.items()},
              problem.pvec(values))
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
                        raise sec("plot").err(f"{key} = {_show(pl[key])}: empty or reversed; give [min, max]")
            ini = pl.get("initial", [])
            for d in [ini] if isinstance(ini, dict) else ini:
                _wrap(sec("plot"), problem.initial_state,
                      {k: (v if isinstance(v, str) else float(v)) for k, v in d.items()}, problem.pvec(values))
    if "options" in pl:
        from ..explore.sweep import SweepSettings

        _wrap(sec("plot"), SweepSettings.from_dict, dict(pl["options"]), where="options")
    if "grid" in pl:
        from ..cli.continuation import _grid_arg

        g = pl["grid"]
        _wrap(sec("plot"), _grid_arg, g if isinstance(g, (int, str)) else "x".join(str(v) for v in g))
    for swt in ([run["switch"]] if isinstance(run.get("switch"), dict) else list(run.get("switch") or [])):
        sww = sec("switch")
        if "range" in swt:
            a, b = (_qty(problem, pname, v, sww, "range") for v in swt["range"])
            if not a < b:
                raise sww.err(f"range = {_show(swt['range'])}: empty or reversed; give [lo, hi] with lo < hi")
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
    from .runfile import expand_branches, output_path, start_file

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
