"""Measured data: runs, datasets and sweeps (readers, validators, writers).

**Run**: ``NAME.csv`` with a header line and columns ``t`` [s], ``xc`` [m]
(capsule displacement, LVDT), ``am`` [m/s^2] (shaft acceleration), ``fe``
[0/1] (drive signal), sampled at about 1 kHz, plus ``NAME.json``::

    {"surface": "aluminium", "Pd": 0.1724, "T": 0.0722, "D": 0.5, "sampling_hz": 1000}

(SI; ``"f"`` in Hz may replace ``"T"``; ``"units": {"xc": "mm"}`` overrides a
column's unit).  **Dataset**: a folder of runs, or one HDF5 file with a group
``runs/NAME`` per run holding datasets ``t, xc, am, fe`` and the sidecar JSON
as the attribute ``meta``.  **Sweep**: ``NAME.csv`` with one parameter column
(``T``, ``f``, ``D`` or ``Pd``) and ``vavg`` [m/s] plus ``NAME.json`` with the
fixed parameters and the surface.

Every error names the file and line; a dataset is returned only when every
file in it is valid (nothing half-loaded).
"""
from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError

__all__ = ["Run", "Sweep", "read_run", "read_dataset", "read_sweep", "write_run", "write_dataset_h5",
           "RUN_COLUMNS", "SWEEP_PARAMETERS"]

RUN_COLUMNS = ("t", "xc", "am", "fe")
_SI_UNITS = {"t": "s", "xc": "m", "am": "m/s^2", "fe": "", "vavg": "m/s", "T": "s", "f": "Hz", "D": "", "Pd": "N"}
SWEEP_PARAMETERS = ("T", "f", "D", "Pd")


@dataclass
class Run:
    """One measured run (SI arrays) and its conditions."""

    name: str
    t: np.ndarray
    xc: np.ndarray
    am: np.ndarray
    fe: np.ndarray
    surface: str
    Pd: float
    T: float
    D: float
    sampling_hz: float
    source: str = ""
    meta: dict = field(default_factory=dict)

    @property
    def conditions(self) -> dict:
        return {"Pd": self.Pd, "T": self.T, "D": self.D}

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0])


@dataclass
class Sweep:
    name: str
    parameter: str  # T, D or Pd (f converted to T)
    values: np.ndarray  # SI
    vavg: np.ndarray  # m/s
    surface: str
    fixed: dict
    source: str = ""


def _unit_factor(unit, si_unit, where):
    if unit is None or unit == si_unit:
        return 1.0
    from ..model.units import to_si

    try:
        return float(to_si(1.0, unit)) if si_unit else float(to_si(1.0, unit))
    except Exception as exc:  # noqa: BLE001 - report any unit problem in one line
        raise InputError(f"{where}: cannot read unit '{unit}' ({exc}); give e.g. \"mm\"") from None


def _read_csv(path: Path, required, *, numeric=True):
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
                raise InputError(f"{path}, line {line}: column '{header[j]}' value '{cell.strip()}' is not a number") from None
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
        raise InputError(f"{path}, line 1: the sidecar must be a JSON object {{\"surface\": ..., \"Pd\": ...}}")
    return meta


def _meta_number(meta, key, where, *, positive=True):
    v = meta.get(key)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
        raise InputError(f"{where}: \"{key}\" must be a number in SI units (got {v!r})")
    if positive and not v > 0:
        raise InputError(f"{where}: \"{key}\" must be positive (got {v})")
    return float(v)


def _check_surface(surface, where, surfaces):
    if not isinstance(surface, str) or not surface:
        raise InputError(f"{where}: \"surface\" must be a name such as \"aluminium\" (got {surface!r})")
    if surfaces is not None and surface not in surfaces:
        raise InputError(f"{where}: unknown surface '{surface}'; known: {', '.join(surfaces)}")


def _conditions(meta, where, *, need_D=True):
    out = {}
    if "T" in meta and "f" in meta:
        raise InputError(f"{where}: give either \"T\" or \"f\", not both")
    if "T" in meta:
        out["T"] = _meta_number(meta, "T", where)
    elif "f" in meta:
        out["T"] = 1.0 / _meta_number(meta, "f", where)
    if "Pd" in meta:
        out["Pd"] = _meta_number(meta, "Pd", where)
    if "D" in meta:
        out["D"] = _meta_number(meta, "D", where)
        if not out["D"] < 1:
            raise InputError(f"{where}: \"D\" must lie in (0, 1) (got {out['D']})")
    return out


def _run_from_arrays(name, cols, meta, where_csv, where_json, surfaces, lines=None):
    """Validate and build a Run from SI-converted columns; ``lines`` maps row -> file line."""
    lines = lines if lines is not None else np.arange(len(cols["t"])) + 2
    _check_surface(meta.get("surface"), where_json, surfaces)
    cond = _conditions(meta, where_json)
    for k in ("T", "Pd", "D"):
        if k not in cond:
            raise InputError(f"{where_json}: missing \"{k}\"" + (" (or \"f\")" if k == "T" else "") +
                             "; the sidecar gives the run conditions in SI units")
    fs = _meta_number(meta, "sampling_hz", where_json)
    t = cols["t"]
    dt = np.diff(t)
    bad = np.nonzero(dt <= 0)[0]
    if bad.size:
        i = bad[0] + 1
        raise InputError(f"{where_csv}, line {lines[i]}: time is not increasing (t = {t[i]:.6g} s after {t[i - 1]:.6g} s); "
                         f"sort the samples or remove duplicates")
    med = float(np.median(dt))
    if abs(med * fs - 1.0) > 0.05:
        raise InputError(f"{where_csv}: the samples are {1 / med:.6g} Hz apart but {where_json} says sampling_hz = "
                         f"{fs:g}; fix the sidecar or the time column")
    fe = cols["fe"]
    badfe = np.nonzero((fe != 0) & (fe != 1))[0]
    if badfe.size:
        i = badfe[0]
        raise InputError(f"{where_csv}, line {lines[i]}: column 'fe' is {fe[i]:g}; the drive signal must be 0 or 1")
    if not (np.any(fe == 1) and np.any(fe == 0)):
        raise InputError(f"{where_csv}: the drive signal fe never switches; a run needs the drive on and off")
    return Run(name, t, cols["xc"], cols["am"], fe.astype(float), meta["surface"], cond["Pd"], cond["T"], cond["D"],
               fs, source=where_csv, meta=dict(meta))


def _units_of(meta, where_json, columns):
    units = meta.get("units", {}) or {}
    if not isinstance(units, dict):
        raise InputError(f"{where_json}: \"units\" must be an object such as {{\"xc\": \"mm\"}}")
    for k in units:
        if k not in columns:
            raise InputError(f"{where_json}: \"units\" names unknown column '{k}'; columns: {', '.join(columns)}")
    return units


def read_run(csv_path, *, surfaces=None) -> Run:
    """Read and validate one run (``NAME.csv`` + ``NAME.json``)."""
    p = Path(csv_path)
    if p.suffix != ".csv":
        p = p.with_suffix(".csv")
    jp = p.with_suffix(".json")
    meta = _read_json(jp)
    header, data = _read_csv(p, RUN_COLUMNS)
    units = _units_of(meta, jp, RUN_COLUMNS)
    cols = {}
    for c in RUN_COLUMNS:
        cols[c] = data[:, header.index(c)] * _unit_factor(units.get(c), _SI_UNITS[c], f"{jp} (units.{c})")
    return _run_from_arrays(p.stem, cols, meta, str(p), str(jp), surfaces)


def _is_sweep_csv(path: Path) -> bool:
    try:
        with open(path, newline="") as fh:
            head = next(csv.reader(fh), [])
    except OSError:
        return False
    return "vavg" in [h.strip() for h in head]


def read_dataset(path, *, surfaces=None) -> list:
    """All runs of a dataset folder (every ``*.csv`` that is not a sweep) or HDF5 file."""
    p = Path(path)
    if p.is_file() and p.suffix.lower() in (".h5", ".hdf5"):
        return _read_h5(p, surfaces)
    if not p.is_dir():
        raise InputError(f"{p}: no such dataset; give a folder of runs (NAME.csv + NAME.json) or an HDF5 file")
    files = sorted(f for f in p.glob("*.csv") if not _is_sweep_csv(f))
    if not files:
        raise InputError(f"{p}: the folder holds no runs (NAME.csv + NAME.json)")
    return [read_run(f, surfaces=surfaces) for f in files]  # any error aborts the whole load


def read_sweeps(path, *, surfaces=None) -> list:
    p = Path(path)
    if not p.is_dir():
        return []
    return [read_sweep(f, surfaces=surfaces) for f in sorted(p.glob("*.csv")) if _is_sweep_csv(f)]


def _read_h5(p, surfaces):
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
            units = _units_of(meta, where + " (meta)", RUN_COLUMNS)
            cols = {}
            for c in RUN_COLUMNS:
                if c not in g:
                    raise InputError(f"{where}: missing dataset '{c}'; a run needs {', '.join(RUN_COLUMNS)}")
                cols[c] = np.asarray(g[c][...], float).ravel() * _unit_factor(units.get(c), _SI_UNITS[c], where)
            n = len(cols["t"])
            for c in RUN_COLUMNS:
                if len(cols[c]) != n:
                    raise InputError(f"{where}: dataset '{c}' has {len(cols[c])} samples, 't' has {n}")
                bad = np.nonzero(~np.isfinite(cols[c]))[0]
                if bad.size:
                    raise InputError(f"{where}: dataset '{c}' sample {bad[0]} is NaN or infinite; repair the record")
            runs.append(_run_from_arrays(name, cols, meta, where, where + " (meta)", surfaces, lines=np.arange(n)))
    return runs


def read_sweep(csv_path, *, surfaces=None) -> Sweep:
    p = Path(csv_path)
    jp = p.with_suffix(".json")
    meta = _read_json(jp)
    header, data = _read_csv(p, ("vavg",))
    params = [c for c in header if c in SWEEP_PARAMETERS]
    if len(params) != 1:
        raise InputError(f"{p}, line 1: a sweep needs exactly one parameter column out of {', '.join(SWEEP_PARAMETERS)} "
                         f"(found {', '.join(params) or 'none'})")
    par = params[0]
    _check_surface(meta.get("surface"), str(jp), surfaces)
    fixed = _conditions(meta, str(jp))
    units = _units_of(meta, str(jp), header)
    vals = data[:, header.index(par)] * _unit_factor(units.get(par), _SI_UNITS[par], str(jp))
    vavg = data[:, header.index("vavg")] * _unit_factor(units.get("vavg"), "m/s", str(jp))
    if par == "f":
        if np.any(vals <= 0):
            i = int(np.nonzero(vals <= 0)[0][0])
            raise InputError(f"{p}, line {i + 2}: frequency must be positive")
        vals, par = 1.0 / vals, "T"
    return Sweep(p.stem, par, vals, vavg, meta["surface"], fixed, str(p))


# --------------------------------------------------------------------------
# writers
# --------------------------------------------------------------------------
def write_run(folder, run: Run):
    """Write ``run`` as ``folder/NAME.csv`` + ``NAME.json`` (SI)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    arr = np.column_stack([run.t, run.xc, run.am, run.fe])
    np.savetxt(folder / f"{run.name}.csv", arr, delimiter=",", header="t,xc,am,fe", comments="",
               fmt=["%.6f", "%.9e", "%.6e", "%d"])
    meta = {"surface": run.surface, "Pd": run.Pd, "T": run.T, "D": run.D, "sampling_hz": run.sampling_hz}
    meta.update({k: v for k, v in run.meta.items() if k not in meta and k != "units"})
    with open(folder / f"{run.name}.json", "w") as fh:
        json.dump(meta, fh, indent=2)
    return folder / f"{run.name}.csv"


def write_dataset_h5(path, runs):
    import h5py

    with h5py.File(path, "w") as f:
        g = f.create_group("runs")
        for r in runs:
            h = g.create_group(r.name)
            for c in RUN_COLUMNS:
                h.create_dataset(c, data=getattr(r, c))
            meta = {"surface": r.surface, "Pd": r.Pd, "T": r.T, "D": r.D, "sampling_hz": r.sampling_hz}
            h.attrs["meta"] = json.dumps(meta)
    return Path(path)
