"""The headline quantities that sweeps, basins and regions carry.

An exploration stores, for every orbit it finds, the problem's *headline
quantities*: the scalars :meth:`Problem.headline` picks from the orbit summary
(the problem's ``summary_keys``, e.g. the capsule's ``Vavg`` and ``Tc``, the
impact oscillator's ``impacts`` and ``x1_max_segment_ends``; a problem that
declares none gets every number its summary holds; a problem without an
``orbit_summary`` has none).  Their units are the ones the summary reports in
its own ``units`` dict (``""`` when it gives none).  Nothing here knows any
particular problem.

- :func:`headline_of` - (values, units) of one summary, every value a float
  (NaN where the summary lacks the key or it is not a number);
- :func:`quantity_names` - the ordered names a whole result carries: the
  declared ``summary_keys``, else the union of what the summaries gave, in
  order of first appearance;
- :func:`same_quantities` - the attractor-identity test on them;
- :func:`canonical_key` - the sort key of attractors (first quantity
  descending, then the period ``k``, then the other quantities ascending);
- :func:`json_safe` - plain Python for ``json.dumps``: NaN and infinities
  become ``None`` (JSON has no NaN), numpy scalars and arrays become numbers
  and lists.
"""
from __future__ import annotations

import json
import math

import numpy as np

__all__ = ["headline_of", "quantity_names", "same_quantities", "canonical_key", "json_safe", "quantity_label",
           "scales_of", "merge_units", "object_array", "columns", "encode", "decode", "write_columns", "read_names"]


def _number(v):
    if isinstance(v, (bool, np.bool_)):
        return float(v)
    if isinstance(v, (int, float, np.integer, np.floating)):
        return float(v)
    return math.nan


def headline_of(problem, summary) -> tuple[dict, dict]:
    """(values, units) of the headline quantities of one orbit summary (see the module docstring)."""
    if not summary:
        return ({k: math.nan for k in problem.summary_keys}, {})
    picked = problem.headline(summary)
    names = list(problem.summary_keys) or list(picked)
    units = summary.get("units") if isinstance(summary.get("units"), dict) else {}
    vals = {k: _number(picked.get(k)) for k in names}
    return vals, {k: str(units[k]) for k in names if units.get(k)}


def quantity_names(problem, headlines=()) -> list:
    """Names of the headline quantities of a result: the problem's ``summary_keys``, or (none declared)
    the union of the keys of ``headlines`` (dicts), in order of first appearance."""
    if problem is not None and problem.summary_keys:
        return list(problem.summary_keys)
    out = []
    for h in headlines:
        for k in h or ():
            if k not in out:
                out.append(k)
    return out


def merge_units(unit_dicts) -> dict:
    """One unit per quantity from several summaries' unit dicts (the first one reported wins)."""
    out = {}
    for u in unit_dicts:
        out.update({k: v for k, v in (u or {}).items() if k not in out})
    return out


def object_array(items):
    """A 1-D numpy object array of ``items`` (e.g. one headline dict per record)."""
    arr = np.empty(len(items), dtype=object)
    arr[:] = items
    return arr


def same_quantities(a: dict, b: dict, tol: float) -> bool:
    """Whether two headline dicts agree: every quantity within ``tol * (1 + |a|)``, NaN only with NaN."""
    for k in set(a) | set(b):
        va, vb = _number(a.get(k)), _number(b.get(k))
        if math.isnan(va) or math.isnan(vb):
            if math.isnan(va) != math.isnan(vb):
                return False
            continue
        if abs(va - vb) > tol * (1.0 + abs(va)):
            return False
    return True


def canonical_key(headline: dict, k: int, names, scales: dict):
    """Sort key of an attractor: the first quantity descending, then ``k``, then the other quantities
    ascending, each rounded to 1e-6 of its ``scales`` entry (the largest magnitude among the attractors
    ordered together) so that round-off never decides the order.  Missing values count as 0."""
    def r(name):
        v = _number(headline.get(name))
        if math.isnan(v):
            return 0.0
        s = scales.get(name) or 1.0
        return round(v / s, 6) + 0.0  # + 0.0: -0.0 and 0.0 sort alike

    names = list(names)
    first = (-r(names[0]),) if names else ()
    return first + (int(k),) + tuple(r(n) for n in names[1:])


def scales_of(headlines, names) -> dict:
    """Largest finite magnitude of each quantity over ``headlines`` (for :func:`canonical_key`)."""
    out = {}
    for n in names:
        vals = [abs(_number(h.get(n))) for h in headlines]
        vals = [v for v in vals if math.isfinite(v)]
        out[n] = max(vals) if vals and max(vals) > 0 else 1.0
    return out


def quantity_label(name: str, units: dict) -> str:
    """Axis label ``name [unit]`` (just ``name`` without a unit)."""
    u = (units or {}).get(name, "")
    return f"{name} [{u}]" if u else name


def json_safe(obj):
    """``obj`` with NaN/inf as None, numpy scalars as numbers, arrays and tuples as lists."""
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return [json_safe(v) for v in obj.tolist()]
    if isinstance(obj, (np.bool_, bool)):
        return bool(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        v = float(obj)
        return v if math.isfinite(v) else None
    return obj


# ---- storage: one JSON string per record (streamed), float columns when complete ----------
def encode(values: dict) -> str:
    """One record's headline values as the JSON string stored per row (NaN as null)."""
    return json.dumps(json_safe(values), sort_keys=False)


def decode(text) -> dict:
    """Inverse of :func:`encode` (null as NaN)."""
    s = text.decode() if isinstance(text, bytes) else str(text)
    d = json.loads(s) if s else {}
    return {k: (math.nan if v is None else float(v)) for k, v in d.items()}


def columns(headlines, names) -> dict:
    """Float columns (one entry per record, NaN where absent) of the quantities ``names``."""
    return {n: np.array([_number(h.get(n)) for h in headlines], float) for n in names}


def write_columns(group, headlines, names, units):
    """Datasets ``group/<name>`` (float, attr ``unit``) of the quantities ``names``; the group's
    attrs ``names`` (JSON list, order of the result) and ``units`` (JSON dict)."""
    for n, col in columns(headlines, names).items():
        ds = group.create_dataset(n, data=col)
        ds.attrs["unit"] = units.get(n, "")
    group.attrs["names"] = json.dumps(list(names))
    group.attrs["units"] = json.dumps({n: units.get(n, "") for n in names})


def read_names(group) -> tuple[list, dict]:
    """(names, units) stored by :func:`write_columns` (empty for a group without them)."""
    def attr(key, default):
        v = group.attrs.get(key)
        if v is None:
            return default
        return json.loads(v.decode() if isinstance(v, bytes) else v)

    return list(attr("names", [])), dict(attr("units", {}))
