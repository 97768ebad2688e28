"""Measured data: runs, datasets and sweeps (readers, validators, writers).

What a record holds is declared by the problem's measurement model
(:class:`hybridcont.model.measurement.Measurement`); :class:`RecordFormat` is its reading.

**Run**: ``NAME.csv`` with a header line and the columns ``t`` [s] plus one column per
declared channel (SI units unless the sidecar says otherwise), plus ``NAME.json``::

    {"<set key>": "<parameter set>", "<condition>": <SI value>, ..., "sampling_hz": 1000}

(a condition may be given by an alias of its parameter, e.g. a frequency for a period;
``"units": {"<channel>": "mm"}`` overrides a column's unit).  **Dataset**: a folder of
runs, or one HDF5 file with a group ``runs/NAME`` per run holding the datasets ``t`` and
one per channel, and the sidecar JSON as the attribute ``meta``.  **Sweep**: ``NAME.csv``
with one condition column and the declared sweep quantity's column, plus ``NAME.json``
with the fixed conditions and the parameter set.

Every error names the file and line; a dataset is returned only when every file in it is
valid (nothing half-loaded).
"""
from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError

__all__ = ["Run", "Sweep", "RecordFormat", "record_format", "read_run", "read_dataset", "read_sweep",
           "read_sweeps", "write_run", "write_dataset_h5"]


@dataclass
class Run:
    """One measured run: sample times ``t`` [s], SI ``channels`` (name -> array), the
    ``conditions`` its sidecar sets (parameter -> SI value) and the parameter set
    ``set_name``.  Channels and conditions can also be read as attributes
    (``run.<channel>``, ``run.<parameter>``)."""

    name: str
    t: np.ndarray
    channels: dict
    conditions: dict
    set_name: str | None
    sampling_hz: float
    source: str = ""
    meta: dict = field(default_factory=dict)
    set_key: str | None = None

    def __getattr__(self, key):
        if key.startswith("_"):
            raise AttributeError(key)
        d = self.__dict__
        if key in d.get("channels", {}):
            return d["channels"][key]
        if key in d.get("conditions", {}):
            return d["conditions"][key]
        raise AttributeError(f"run {d.get('name', '?')} has no channel or condition '{key}'")

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0])

    def sidecar(self) -> dict:
        """The sidecar JSON of this run (SI)."""
        meta = {}
        if self.set_key and self.set_name is not None:
            meta[self.set_key] = self.set_name
        meta.update({k: float(v) for k, v in self.conditions.items()})
        meta["sampling_hz"] = self.sampling_hz
        meta.update({k: v for k, v in self.meta.items() if k not in meta and k != "units"})
        return meta


@dataclass
class Sweep:
    """A measured sweep: ``values`` (SI) of the condition ``parameter`` against the
    measured ``quantity`` (SI), at the ``fixed`` conditions and the parameter set."""

    name: str
    parameter: str
    values: np.ndarray
    quantity: np.ndarray
    set_name: str | None
    fixed: dict
    source: str = ""
    column: str = ""


def _unit_factor(unit, si_unit, where):
    if unit is None or unit == si_unit:
        return 1.0
    from ..model.units import unit_factor

    return unit_factor(unit, si_unit, name=where)  # checks the dimension too ("ms" is no acceleration)


class RecordFormat:
    """The file format of a problem's records, from its measurement model."""

    def __init__(self, problem):
        m = problem.measurement
        if m is None:
            raise InputError(f"problem {problem.name} declares no measurement model; add measurement=Measurement(...) "
                             f"to its Problem (see the README, 'Measurement model')")
        self.problem = problem
        self.measurement = m
        self.channels = list(m.channels)
        self.columns = ("t",) + tuple(c.name for c in self.channels)
        self.units = {"t": "s", **{c.name: c.unit for c in self.channels}}
        self.set_key = m.set_key_for(problem)
        self.sets = list(problem.parameter_sets)
        self.conditions = list(m.conditions)
        self.drive = m.drive

    # ---- conditions --------------------------------------------------------------
    def aliases(self, name):
        return list(self.problem.system.parameter(name).aliases)

    def _number(self, meta, key, where):
        v = meta.get(key)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
            raise InputError(f"{where}: \"{key}\" must be a number in SI units (got {v!r})")
        return float(v)

    def read_conditions(self, meta, where, *, required=True) -> dict:
        """SI condition values of a sidecar (aliases converted, ranges checked)."""
        out = {}
        for name in self.conditions:
            keys = [k for k in [name] + self.aliases(name) if k in meta]
            if len(keys) > 1:
                raise InputError(f"{where}: give either " + " or ".join(f"\"{k}\"" for k in keys) + ", not both")
            if not keys:
                if required:
                    al = self.aliases(name)
                    alt = (" (or " + ", ".join(f"\"{a}\"" for a in al) + ")") if al else ""
                    raise InputError(f"{where}: missing \"{name}\"{alt}; the sidecar gives the run conditions "
                                     f"({', '.join(self.conditions)}) in SI units")
                continue
            k = keys[0]
            v = self._number(meta, k, where)
            try:
                pname, val = self.problem.parse_parameter(k, v)
            except InputError as exc:
                raise InputError(f"{where}: \"{k}\": {exc}") from None
            out[pname] = val
        return out

    def read_set(self, meta, where):
        key = self.set_key
        if key not in meta:
            if self.measurement.set_required:
                raise InputError(f"{where}: missing \"{key}\"; name the {key} (known: {', '.join(self.sets)})")
            return self.problem.default_set
        s = meta[key]
        if not isinstance(s, str) or not s:
            raise InputError(f"{where}: \"{key}\" must be a name such as \"{self.sets[0] if self.sets else 'name'}\" "
                             f"(got {s!r})")
        if self.sets and s not in self.sets:
            raise InputError(f"{where}: unknown {key} '{s}'; known: {', '.join(self.sets)}")
        return s

    def units_of(self, meta, where, columns):
        units = meta.get("units", {}) or {}
        if not isinstance(units, dict):
            raise InputError(f"{where}: \"units\" must be an object such as {{\"{columns[-1]}\": \"mm\"}}")
        for k in units:
            if k not in columns:
                raise InputError(f"{where}: \"units\" names unknown column '{k}'; columns: {', '.join(columns)}")
        return units

    # ---- runs --------------------------------------------------------------------
    def run_from_arrays(self, name, cols, meta, where_csv, where_json, lines=None) -> Run:
        """Validate and build a Run from SI-converted columns; ``lines`` maps row -> file line."""
        t = cols["t"]
        lines = lines if lines is not None else np.arange(len(t)) + 2
        set_name = self.read_set(meta, where_json)
        cond = self.read_conditions(meta, where_json)
        fs = self._number(meta, "sampling_hz", where_json)
        if not fs > 0:
            raise InputError(f"{where_json}: \"sampling_hz\" must be positive (got {fs})")
        dt = np.diff(t)
        bad = np.nonzero(dt <= 0)[0]
        if bad.size:
            i = bad[0] + 1
            raise InputError(f"{where_csv}, line {lines[i]}: time is not increasing (t = {t[i]:.6g} s after "
                             f"{t[i - 1]:.6g} s); sort the samples or remove duplicates")
        med = float(np.median(dt))
        if abs(med * fs - 1.0) > 0.05:
            raise InputError(f"{where_csv}: the samples are {1 / med:.6g} Hz apart but {where_json} says sampling_hz = "
                             f"{fs:g}; fix the sidecar or the time column")
        for c in self.channels:
            if c.levels is None:
                continue
            x = cols[c.name]
            badv = np.nonzero(~np.isin(x, np.asarray(c.levels, float)))[0]
            if badv.size:
                i = badv[0]
                raise InputError(f"{where_csv}, line {lines[i]}: column '{c.name}' is {x[i]:g}; it must be one of "
                                 f"{', '.join(f'{v:g}' for v in c.levels)}")
        if self.drive is not None:
            x = cols[self.drive.channel]
            if np.ptp(x) == 0:
                raise InputError(f"{where_csv}: the drive signal {self.drive.channel} never changes; a run needs "
                                 f"the drive running")
        chans = {c.name: np.asarray(cols[c.name], float) for c in self.channels}
        return Run(name, t, chans, cond, set_name, fs, source=where_csv, meta=dict(meta), set_key=self.set_key)


def record_format(problem) -> RecordFormat:
    return RecordFormat(problem)


def _read_csv(path: Path, required):
    if not path.is_file():
        raise InputError(f"{path}: file does not exist; check the path")
    try:
        with open(path, newline="") as fh:
            rows = list(csv.reader(fh))
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read the file ({exc})") from None
    rows = [r for r in rows if r and any(c.strip() for c in r)]
    if not rows:
        raise InputError(f"{path}: the file is empty; it needs a header line ({', '.join(required)})")
    header = [h.strip() for h in rows[0]]
    for col in required:
        if col not in header:
            raise InputError(f"{path}, line 1: missing column '{col}' (header: {', '.join(header)}); "
                             f"the columns must include {', '.join(required)}")
    data = np.empty((len(rows) - 1, len(header)))
    for i, r in enumerate(rows[1:]):
        line = i + 2
        if len(r) != len(header):
            raise InputError(f"{path}, line {line}: {len(r)} values but the header has {len(header)} columns")
        for j, cell in enumerate(r):
            try:
                v = float(cell)
            except ValueError:
                raise InputError(f"{path}, line {line}: column '{header[j]}' value '{cell.strip()}' is not a "
                                 f"number") from None
            if not math.isfinite(v):
                raise InputError(f"{path}, line {line}: column '{header[j]}' is {cell.strip()} (NaN or infinite); "
                                 f"remove or repair the sample")
            data[i, j] = v
    if len(data) < 2:
        raise InputError(f"{path}: fewer than two data lines; a run needs samples")
    return header, data


def _read_json(path: Path):
    if not path.is_file():
        raise InputError(f"{path}: sidecar file does not exist; every NAME.csv needs a NAME.json with the conditions")
    try:
        with open(path) as fh:
            meta = json.load(fh)
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}, line {exc.lineno}: not valid JSON ({exc.msg})") from None
    if not isinstance(meta, dict):
        raise InputError(f"{path}, line 1: the sidecar must be a JSON object of the run's conditions")
    return meta


def _format(problem_or_format):
    return problem_or_format if isinstance(problem_or_format, RecordFormat) else RecordFormat(problem_or_format)


def read_run(csv_path, problem) -> Run:
    """Read and validate one run (``NAME.csv`` + ``NAME.json``) of ``problem`` (or a RecordFormat)."""
    fmt = _format(problem)
    p = Path(csv_path)
    if p.suffix != ".csv":
        p = p.with_suffix(".csv")
    jp = p.with_suffix(".json")
    meta = _read_json(jp)
    header, data = _read_csv(p, fmt.columns)
    units = fmt.units_of(meta, jp, fmt.columns)
    cols = {c: data[:, header.index(c)] * _unit_factor(units.get(c), fmt.units[c], f"{jp} (units.{c})")
            for c in fmt.columns}
    return fmt.run_from_arrays(p.stem, cols, meta, str(p), str(jp))


def _is_sweep_csv(path: Path, fmt) -> bool:
    sw = fmt.measurement.sweep
    if sw is None:
        return False
    try:
        with open(path, newline="") as fh:
            head = next(csv.reader(fh), [])
    except OSError:
        return False
    return sw.column in [h.strip() for h in head]


def read_dataset(path, problem) -> list:
    """All runs of a dataset folder (every ``*.csv`` that is not a sweep) or HDF5 file."""
    fmt = _format(problem)
    p = Path(path)
    if p.is_file() and p.suffix.lower() in (".h5", ".hdf5"):
        return _read_h5(p, fmt)
    if not p.is_dir():
        raise InputError(f"{p}: no such dataset; give a folder of runs (NAME.csv + NAME.json) or an HDF5 file")
    files = sorted(f for f in p.glob("*.csv") if not _is_sweep_csv(f, fmt))
    if not files:
        raise InputError(f"{p}: the folder holds no runs (NAME.csv + NAME.json)")
    return [read_run(f, fmt) for f in files]  # any error aborts the whole load


def read_sweeps(path, problem) -> list:
    fmt = _format(problem)
    p = Path(path)
    if not p.is_dir():
        return []
    return [read_sweep(f, fmt) for f in sorted(p.glob("*.csv")) if _is_sweep_csv(f, fmt)]


def _read_h5(p, fmt):
    import h5py

    try:
        f = h5py.File(p, "r")
    except OSError as exc:
        raise InputError(f"{p}: not a readable HDF5 file ({exc})") from None
    runs = []
    with f:
        if "runs" not in f or not len(f["runs"]):
            raise InputError(f"{p}: no group 'runs' with one subgroup per run")
        for name in sorted(f["runs"]):
            g = f["runs"][name]
            where = f"{p}:/runs/{name}"
            try:
                meta = json.loads(g.attrs.get("meta", "{}"))
            except json.JSONDecodeError as exc:
                raise InputError(f"{where}: attribute 'meta' is not valid JSON ({exc.msg})") from None
            if not isinstance(meta, dict):
                raise InputError(f"{where}: attribute 'meta' must be a JSON object")
            units = fmt.units_of(meta, where + " (meta)", fmt.columns)
            cols = {}
            for c in fmt.columns:
                if c not in g:
                    raise InputError(f"{where}: missing dataset '{c}'; a run needs {', '.join(fmt.columns)}")
                cols[c] = np.asarray(g[c][...], float).ravel() * _unit_factor(units.get(c), fmt.units[c], where)
            n = len(cols["t"])
            for c in fmt.columns:
                if len(cols[c]) != n:
                    raise InputError(f"{where}: dataset '{c}' has {len(cols[c])} samples, 't' has {n}")
                bad = np.nonzero(~np.isfinite(cols[c]))[0]
                if bad.size:
                    raise InputError(f"{where}: dataset '{c}' sample {bad[0]} is NaN or infinite; repair the record")
            runs.append(fmt.run_from_arrays(name, cols, meta, where, where + " (meta)", lines=np.arange(n)))
    return runs


def read_sweep(csv_path, problem) -> Sweep:
    """A measured sweep ``NAME.csv`` (+ ``NAME.json``) of ``problem``'s sweep quantity."""
    fmt = _format(problem)
    sq = fmt.measurement.sweep
    p = Path(csv_path)
    if sq is None:
        raise InputError(f"problem {fmt.problem.name} declares no sweep quantity (Measurement.sweep); "
                         f"it cannot read sweeps")
    jp = p.with_suffix(".json")
    meta = _read_json(jp)
    header, data = _read_csv(p, (sq.column,))
    allowed = [k for c in fmt.conditions for k in [c] + fmt.aliases(c)]
    params = [c for c in header if c in allowed]
    if len(params) != 1:
        raise InputError(f"{p}, line 1: a sweep needs exactly one parameter column out of {', '.join(allowed)} "
                         f"(found {', '.join(params) or 'none'})")
    col = params[0]
    set_name = fmt.read_set(meta, str(jp))
    fixed = fmt.read_conditions(meta, str(jp), required=False)
    units = fmt.units_of(meta, str(jp), header)
    pname = fmt.problem.system.parameter(col).name if col in fmt.problem.system.parameter_names else None
    if pname is None:
        pname = next(c for c in fmt.conditions if col in fmt.aliases(c))
        si_col = fmt.problem.system.parameter(pname).aliases[col][0]
    else:
        si_col = fmt.problem.system.parameter(pname).unit
    raw = data[:, header.index(col)] * _unit_factor(units.get(col), si_col, str(jp))
    vals = np.empty(len(raw))
    for i, v in enumerate(raw):
        try:
            vals[i] = fmt.problem.parse_parameter(col, float(v))[1]
        except InputError as exc:
            raise InputError(f"{p}, line {i + 2}: {exc}") from None
    q = data[:, header.index(sq.column)] * _unit_factor(units.get(sq.column), sq.unit, str(jp))
    return Sweep(p.stem, pname, vals, q, set_name, fixed, str(p), sq.column)


# --------------------------------------------------------------------------
# writers
# --------------------------------------------------------------------------
def _fmt_of(values):
    v = np.asarray(values)
    return "%d" if v.size and np.all(v == np.round(v)) and np.all(np.abs(v) < 2 ** 31) else "%.9e"


def write_run(folder, run: Run):
    """Write ``run`` as ``folder/NAME.csv`` + ``NAME.json`` (SI)."""
    from ..io.outputs import atomic_output, write_text_atomic

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    names = list(run.channels)
    arr = np.column_stack([run.t] + [run.channels[c] for c in names])
    # each file whole or not at all; the sidecar first, the CSV (which makes it a run) last
    write_text_atomic(folder / f"{run.name}.json", json.dumps(run.sidecar(), indent=2))
    with atomic_output(folder / f"{run.name}.csv") as tmp:
        np.savetxt(tmp, arr, delimiter=",", header=",".join(["t"] + names), comments="",
                   fmt=["%.6f"] + [_fmt_of(run.channels[c]) for c in names])
    return folder / f"{run.name}.csv"


def write_dataset_h5(path, runs):
    """Write ``runs`` into one HDF5 dataset file (``/runs/NAME/{t, channels}``, attribute ``meta``)."""
    from ..io.hdf5 import write_output

    def fill(f):
        g = f.create_group("runs")
        for r in runs:
            h = g.create_group(r.name)
            h.create_dataset("t", data=r.t)
            for c, v in r.channels.items():
                h.create_dataset(c, data=v)
            h.attrs["meta"] = json.dumps(r.sidecar())

    return write_output(path, fill)  # a whole file or none (tmp + rename)
