"""The schema of every run file (continuation, basins, sweep): its keys and their types.

One declaration per key: the key's name, what it may hold and what it means.  Every reader of
a run file checks it here once the TOML is read (:func:`check_run_file` for continuation runs,
by ``runs.runfile.load_run``; :func:`check_explore_file` for basins and sweep run files); the
checks that need the problem (names of parameters, coordinates and monitors, units, ranges,
settings) are in :mod:`hybridcont.runs.schema`, which runs them before any work.  An unknown
key anywhere (top level, any section, ``[[branches]]`` tables, ``[switch]``, inline tables such
as ``[start] x0``) is an error naming the key and the section, with the nearest allowed key when
the name looks like a typo.

This module knows nothing above ``io`` (it is read by ``explore`` and ``runs`` alike).

**Adding a key** is one line in the table of its section, e.g. in ``CONTINUATION``::

    "corner_tol": Key(NUMBER, "tolerance of coinciding events", positive=True),

A key whose value is itself a table with known keys takes ``keys=`` (another dict of Keys); a
table of free names (parameters, coordinates, monitors) takes ``values=`` (the Key of each
value; the names are checked with the problem).  Kinds: ``STR``, ``INT``, ``NUMBER`` (int or
float, never a bool), ``BOOL``, ``QUANTITY`` (a number or a string with a unit), ``LIST``,
``TABLE``; a tuple of kinds allows each (``(STR, LIST)``).  Problem-aware checks of a new key go
into :func:`hybridcont.runs.schema.validate_run`.
"""
from __future__ import annotations

import difflib
import math
from dataclasses import dataclass

from ..errors import InputError

__all__ = ["Key", "RunFileError", "Where", "STR", "INT", "NUMBER", "BOOL", "QUANTITY", "LIST", "TABLE",
           "CONTINUATION_RUN", "CONTINUATION", "START", "EVENT", "MONITORS", "PLOT", "SWITCH", "SETTINGS",
           "BASINS_RUN", "SWEEP_RUN", "check_table", "check_run_file", "check_explore_file", "show_value",
           "where_file", "parse_grid"]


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
    "mode": Key(STR, "initial mode of the simulation from x0 (when the state alone does not tell)"),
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


def show_value(v) -> str:
    """A value as it would be written in TOML (shortened)."""
    import json

    try:
        s = json.dumps(v, ensure_ascii=False)
    except (TypeError, ValueError):
        s = repr(v)
    return s if len(s) <= 40 else s[:37] + "..."


class Where:
    """Location of a value for messages: file, section path, key."""

    def __init__(self, file, section="", *, tables=False):
        self.file = file
        self.section = section
        self.tables = tables  # the keys below are sections: [name]

    def sub(self, name):
        if not self.section:
            return Where(self.file, f"[{name}]")
        return Where(self.file, f"{self.section} [{name}]" if self.tables else f"{self.section} {name}")

    def item(self, i):
        return Where(self.file, f"{self.section} #{i + 1}")

    def err(self, msg):
        loc = f"{self.section}: " if self.section else ""
        return RunFileError(f"{self.file}: {loc}{msg}")


def _unknown(where, key, allowed):
    near = difflib.get_close_matches(str(key), list(allowed), n=1, cutoff=0.6)
    hint = f" (did you mean '{near[0]}'?)" if near else ""
    sec = where.section or "the top level"
    return RunFileError(f"{where.file}: unknown key '{key}' in {sec}{hint}; allowed: {', '.join(sorted(allowed))}")


def _check_value(v, key: Key, where: Where, name: str):
    kinds = key.kinds()
    if not any(_is_kind(v, k) for k in kinds):
        want = " or ".join(_KIND_TEXT[k] for k in kinds)
        ex = f" (e.g. {key.example})" if key.example else ""
        raise where.err(f"{name} = {show_value(v)}: expected {want}{ex}")
    if isinstance(v, float) and not math.isfinite(v):
        raise where.err(f"{name} = {show_value(v)}: not a finite number")
    if key.choices and not isinstance(v, (list, dict)) and v not in key.choices:
        raise where.err(f"{name} = {show_value(v)}: must be one of {', '.join(show_value(c) for c in key.choices)}")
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


def check_table(data: dict, keys: dict, where: Where):
    """Check every key of ``data`` against ``keys`` (unknown keys, kinds, simple bounds)."""
    for k, v in data.items():
        if str(k).startswith("_"):  # internal (the reader's _path, _text)
            continue
        if k not in keys:
            raise _unknown(where, k, keys)
        _check_value(v, keys[k], where, str(k))


def where_file(path):
    return str(path) if path is not None else "run file"


def check_run_file(data: dict, path=None, *, set_label: str | None = None):
    """Structural check of a continuation run file (before the problem is loaded).

    The problem's parameter-set word (``surface`` for the capsule) is allowed beside ``set``;
    with ``set_label=None`` the only top-level key not in the schema that is let through is one
    string-valued key (checked again by :func:`validate_run` once the problem is known)."""
    w = Where(where_file(path))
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
            check_table(b, btop, Where(w.file, f"[[branches]] #{i + 1}{name}", tables=True))


def check_explore_file(data: dict, path=None, *, kind: str, set_label: str | None = None):
    """Structural check of a basins (``kind="basins"``) or sweep (``"sweep"``) run file."""
    w = Where(where_file(path))
    top = dict(BASINS_RUN if kind == "basins" else SWEEP_RUN)
    if set_label:
        top[set_label] = Key(STR, "parameter set of the problem")
    check_table(data, top, w)


def parse_grid(text, what: str = "grid"):
    """Region samples ``N`` or ``"NXxNY"`` (or ``[NX, NY]``) -> (nx, ny), each side 2..100."""
    if isinstance(text, (list, tuple)):
        text = "x".join(str(v) for v in text)
    t = str(text).lower().replace(" ", "")
    try:
        nx, ny = (int(v) for v in t.split("x")) if "x" in t else (int(t), int(t))
    except ValueError:
        raise InputError(f"{what} {text}: write N or NXxNY, e.g. 12 or 16x12") from None
    if nx < 2 or ny < 2 or nx * ny > 10_000:
        raise InputError(f"{what} {text}: each side needs 2 to 100 samples")
    return nx, ny
