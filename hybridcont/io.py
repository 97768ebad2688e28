"""HDF5 input and output (h5py).

Every file written by hybridcont carries root attributes ``hybridcont_version``,
``created`` (ISO time), ``command`` (the command line) and ``problem``.  Long
runs append rows to resizable datasets with :func:`append_rows` and flush
after each, so an interrupted run leaves a valid file with everything so far.

Simulation layout (``hybridcont simulate --out``)::

    /simulation                      attrs: parameters (JSON, SI), units (JSON),
                                            status, message, n_events, summary (JSON)
    /simulation/modes                mode names (index -> name)
    /simulation/exits                transition names (index -> name; -1 = none)
    /simulation/segments/{mode, exit, t0, t1, z0, z1}   one row per mode segment
                                            (model units; z columns = state_names attr)
    /simulation/poincare/{t, z}      Poincare samples (start of every forcing period)
    /simulation/history/{time, mode, <coordinate>, <output>}  sampled time history in SI
                                            (attr unit on every dataset)
"""
from __future__ import annotations

import datetime
import json
import sys
from pathlib import Path

import h5py
import numpy as np

from . import __version__
from .errors import InputError

__all__ = ["open_output", "append_rows", "write_simulation", "read_simulation", "str_array"]


def _command_line():
    return " ".join([Path(sys.argv[0]).name] + sys.argv[1:])


def open_output(path, *, problem: str = "", command: str | None = None, mode: str = "w") -> h5py.File:
    """Create (or, with mode="a", reopen) an output file with the standard root attributes."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create folder {path.parent} for {path} ({exc}); choose another path") from None
    try:
        f = h5py.File(path, mode)
    except OSError as exc:
        raise InputError(f"cannot open {path} for writing ({exc}); check the path and permissions") from None
    if mode == "w" or "hybridcont_version" not in f.attrs:
        f.attrs["hybridcont_version"] = __version__
        f.attrs["created"] = datetime.datetime.now().isoformat(timespec="seconds")
        f.attrs["command"] = command if command is not None else _command_line()
        f.attrs["problem"] = problem
    return f


def str_array(items):
    return np.array([str(s).encode("utf-8") for s in items], dtype=h5py.string_dtype("utf-8"))


def append_rows(group: h5py.Group, name: str, rows, *, flush: bool = True, dtype=None, attrs=None):
    """Append ``rows`` (array whose first axis is the row) to a resizable dataset, creating it."""
    rows = np.asarray(rows) if dtype is None or dtype is not str else rows
    if dtype is str:
        rows = str_array(np.atleast_1d(rows))
    else:
        rows = np.atleast_1d(np.asarray(rows, dtype=dtype))
    if name not in group:
        ds = group.create_dataset(name, shape=(0,) + rows.shape[1:], maxshape=(None,) + rows.shape[1:],
                                  dtype=rows.dtype, chunks=True)
        for k, v in (attrs or {}).items():
            ds.attrs[k] = v
    ds = group[name]
    n0 = ds.shape[0]
    ds.resize(n0 + rows.shape[0], axis=0)
    ds[n0:] = rows
    if flush:
        group.file.flush()
    return ds


def _json(obj):
    def default(o):
        if isinstance(o, (np.floating, np.integer)):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
        return str(o)

    return json.dumps(obj, default=default)


def write_simulation(f: h5py.File, result, problem, *, t_history=None, summary=None, group: str = "simulation"):
    """Write a :class:`~hybridcont.simulate.SimulationResult` into group ``group`` of ``f``."""
    sys_ = problem.system
    g = f.require_group(group)
    pv = result.pvec
    g.attrs["parameters"] = _json(sys_.param_dict(pv))
    g.attrs["parameter_units"] = _json({q.name: q.unit for q in sys_.parameters})
    g.attrs["status"] = int(result.status)
    g.attrs["message"] = result.message
    g.attrs["n_events"] = int(result.n_events)
    g.attrs["state_names"] = _json(sys_.state_names)
    g.attrs["seconds_per_time_unit"] = problem.seconds(pv)
    if summary is not None:
        g.attrs["summary"] = _json(summary)
    modes = sys_.mode_names
    g.create_dataset("modes", data=str_array(modes))
    exits = sorted({e.name for m in sys_.modes.values() for e in m.exits})
    g.create_dataset("exits", data=str_array(exits))
    segs = result.segments
    sg = g.create_group("segments")
    sg.create_dataset("mode", data=np.array([modes.index(s.mode) for s in segs], dtype=np.int32))
    sg.create_dataset("exit", data=np.array([exits.index(s.exit) if s.exit else -1 for s in segs], dtype=np.int32))
    sg.create_dataset("t0", data=np.array([s.t0 for s in segs]))
    sg.create_dataset("t1", data=np.array([s.t1 for s in segs]))
    sg.create_dataset("z0", data=np.array([s.z0 for s in segs]).reshape(-1, sys_.n))
    sg.create_dataset("z1", data=np.array([s.z1 for s in segs]).reshape(-1, sys_.n))
    pg = g.create_group("poincare")
    pg.create_dataset("t", data=result.poincare_t)
    pg.create_dataset("z", data=result.poincare_z)
    if t_history is not None and len(t_history) and segs:
        hg = g.create_group("history")
        Z, md = result.sample(t_history)
        sec = problem.seconds(pv)
        ds = hg.create_dataset("time", data=np.asarray(t_history) * sec)
        ds.attrs["unit"] = "s"
        hg.create_dataset("mode", data=np.array([modes.index(m) for m in md], dtype=np.int32))
        coords = problem.coordinate_values(Z, pv)
        for name, vals in coords.items():
            ds = hg.create_dataset(name, data=vals)
            ds.attrs["unit"] = problem.coordinates[name].unit
        outs = result.outputs(t_history)
        for name, vals in outs.items():
            ds = hg.create_dataset(name, data=vals)
            ds.attrs["unit"] = sys_.output_units.get(name, ("", ""))[0]
    f.flush()


def read_simulation(path, group: str = "simulation") -> dict:
    """Read a simulation group back as a dict of numpy arrays and attributes."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"file {path} does not exist; check the path")
    try:
        with h5py.File(path, "r") as f:
            if group not in f:
                raise InputError(f"{path} holds no '{group}' group; was it written by 'hybridcont simulate --out'?")
            g = f[group]
            out = {k: (json.loads(v) if k in ("parameters", "parameter_units", "summary", "state_names") else v)
                   for k, v in g.attrs.items()}
            out["modes"] = [s.decode() if isinstance(s, bytes) else s for s in g["modes"][()]]
            out["exits"] = [s.decode() if isinstance(s, bytes) else s for s in g["exits"][()]]
            out["segments"] = {k: g["segments"][k][()] for k in g["segments"]}
            out["poincare"] = {k: g["poincare"][k][()] for k in g["poincare"]}
            if "history" in g:
                out["history"] = {k: g["history"][k][()] for k in g["history"]}
            return out
    except OSError as exc:
        raise InputError(f"{path}: not a readable HDF5 file ({exc})") from None
