"""HDF5 input and output (h5py).

Every file written by hybridcont carries root attributes ``hybridcont_version``,
``created`` (ISO time), ``command`` (the command line) and ``problem``.  Long
runs append rows to resizable datasets with :func:`append_rows` and flush
after each row or batch of rows (:class:`BranchWriter`), so an interrupted run
leaves a valid file with everything so far.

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
import math
import re
import sys
import time
from pathlib import Path

import h5py
import numpy as np

from ..version import __version__
from ..errors import InputError
from .outputs import check_output, commit_temporary, lock_output, release_output, temporary_name

__all__ = ["open_output", "write_output", "open_existing", "read_branch", "read_branches", "list_branches",
           "read_profile", "require_points", "append_rows", "write_simulation", "read_simulation", "str_array"]


def _command_line():
    return " ".join([Path(sys.argv[0]).name] + sys.argv[1:])


class OutputFile(h5py.File):
    """An output file opened by :func:`open_output`: holds the output's lock until closed."""

    _lock_key = None

    def close(self):
        try:
            super().close()
        finally:
            if self._lock_key is not None:
                release_output(self._lock_key)
                self._lock_key = None


def _locked(exc) -> bool:
    """An HDF5 open refused by another process's file lock ("unable to lock file, errno = 11");
    not any message holding the letters: a truncated file's error names its superblock "sblock"."""
    return re.search(r"\block", str(exc), re.IGNORECASE) is not None


def _h5_error(path, exc, doing="open"):
    if _locked(exc):
        return InputError(f"{path} is open in another process (HDF5 file lock: a run writing it?); wait for it "
                          f"to end or use another file")
    return InputError(f"cannot {doing} {path} ({exc}); check the path and permissions")


def open_output(path, *, problem: str = "", command: str | None = None, mode: str = "w") -> h5py.File:
    """Create (or, with mode="a", reopen) an output file with the standard root attributes.

    The output's lock (:func:`hybridcont.io.outputs.lock_output`) is taken *before* the file
    is opened and held until it is closed: a second writer is refused without touching it.
    A new file (``mode="w"``) is created under a temporary name and moved into place once it
    holds its root attributes, so the path always holds a valid HDF5 file."""
    path = Path(path)
    check_output(path, what="output")
    key = lock_output(path, what="output")
    try:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InputError(f"cannot create folder {path.parent} for {path} ({exc}); choose another path") from None
        if mode == "a" and not path.exists():
            mode = "w"
        if mode == "w":
            tmp = temporary_name(path)
            try:
                f = OutputFile(tmp, "w")
            except OSError as exc:
                tmp.unlink(missing_ok=True)
                raise _h5_error(path, exc, "create") from None
            try:
                _root_attrs(f, problem, command)
                f.flush()
                commit_temporary(tmp, path)
            except BaseException:
                f.close()
                tmp.unlink(missing_ok=True)
                raise
        else:
            try:
                f = OutputFile(path, mode)
            except OSError as exc:
                raise _h5_error(path, exc) from None
            if "hybridcont_version" not in f.attrs:
                _root_attrs(f, problem, command)
    except BaseException:
        release_output(key)
        raise
    f._lock_key = key
    return f


def write_output(path, fill, *, problem: str = "", command: str | None = None) -> Path:
    """Write a whole HDF5 file at once: ``fill(f)`` writes into a temporary file next to ``path``,
    which is moved into place when ``fill`` returns (an error or an interruption leaves the old
    file, or none)."""
    from .outputs import atomic_output

    path = Path(path)
    with atomic_output(path, what="output") as tmp:
        try:
            f = h5py.File(tmp, "w")
        except OSError as exc:
            raise _h5_error(path, exc, "create") from None
        with f:
            _root_attrs(f, problem, command)
            fill(f)
    return path


def _root_attrs(f, problem, command):
    f.attrs["hybridcont_version"] = __version__
    f.attrs["created"] = datetime.datetime.now().isoformat(timespec="seconds")
    f.attrs["command"] = command if command is not None else _command_line()
    f.attrs["problem"] = problem


def open_existing(path) -> h5py.File:
    """Open an existing HDF5 file for reading; InputError (one line) if missing or unreadable."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"file {path} does not exist; check the path")
    try:
        return h5py.File(path, "r")
    except OSError as exc:
        if _locked(exc):
            raise InputError(f"{path} is being written by a running process (HDF5 file lock); wait for it to "
                             f"end") from None
        raise InputError(f"{path}: not a readable HDF5 file ({str(exc).splitlines()[0]})") from None


#: what a malformed file (not written by hybridcont, or truncated) raises inside h5py and numpy
_MALFORMED = (KeyError, TypeError, ValueError, AttributeError, IndexError, OSError, RuntimeError,
              UnicodeDecodeError, json.JSONDecodeError)


def _malformed(path, what, exc):
    detail = str(exc).splitlines()[0] if str(exc).strip() else type(exc).__name__
    return InputError(f"{path}: {what} is malformed ({detail}); was it written by hybridcont?")


def str_array(items):
    return np.array([str(s).encode("utf-8") for s in items], dtype=h5py.string_dtype("utf-8"))


def append_rows(group: h5py.Group, name: str, rows, *, flush: bool = True, dtype=None, attrs=None):
    """Append ``rows`` (array whose first axis is the row) to a resizable dataset, creating it.

    The rows are written by one hyperslab write of the low-level API (h5py's ``__setitem__``
    costs ten times more per call)."""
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
    dsid = ds.id
    n0 = dsid.shape[0]
    shape = (n0 + rows.shape[0],) + tuple(dsid.shape[1:])
    if rows.shape[0]:
        dsid.set_extent(shape)
        fspace = dsid.get_space()
        fspace.select_hyperslab((n0,) + (0,) * (len(shape) - 1), (rows.shape[0],) + shape[1:])
        mtype = h5py.h5t.py_create(rows.dtype) if rows.dtype == object else None
        dsid.write(h5py.h5s.create_simple((rows.shape[0],) + shape[1:]), fspace,
                   np.ascontiguousarray(rows.reshape((rows.shape[0],) + shape[1:])), mtype=mtype)
    if flush:
        group.file.flush()
    return ds


class _Column:
    """A resizable dataset appended to in batches of rows (BranchWriter): its low-level id, row
    count and type kept, so an append is set_extent + one hyperslab write."""

    __slots__ = ("dsid", "n", "tail", "zeros", "mtype", "dtype")

    def __init__(self, ds):
        self.dsid = ds.id
        self.n = int(ds.id.shape[0])
        self.tail = tuple(ds.id.shape[1:])
        self.zeros = (0,) * len(self.tail)
        self.dtype = ds.dtype
        self.mtype = h5py.h5t.py_create(ds.dtype) if ds.dtype == object else None

    def append(self, rows):
        """Append ``rows`` (contiguous, shape ``(k,) + tail``)."""
        n, k = self.n, int(rows.shape[0])
        self.dsid.set_extent((n + k,) + self.tail)
        fspace = self.dsid.get_space()
        fspace.select_hyperslab((n,) + self.zeros, (k,) + self.tail)
        self.dsid.write(h5py.h5s.create_simple((k,) + self.tail), fspace, rows, mtype=self.mtype)
        self.n = n + k


def _float_dataset(gid, name, a):
    """A contiguous float64 dataset ``name`` holding ``a`` in the group ``gid`` (h5py's low-level API:
    the same dataset as ``create_dataset(name, data=a)`` at a third of its cost)."""
    a = np.ascontiguousarray(a, dtype=float)
    ds = h5py.h5d.create(gid, name.encode(), h5py.h5t.IEEE_F64LE, h5py.h5s.create_simple(a.shape))
    ds.write(h5py.h5s.ALL, h5py.h5s.ALL, a)


def _json(obj):
    def default(o):
        if isinstance(o, (np.floating, np.integer)):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
        return str(o)

    return json.dumps(obj, default=default)


def write_simulation(f: h5py.File, result, problem, *, t_history=None, summary=None, group: str = "simulation"):
    """Write a :class:`~hybridcont.simulation.simulator.SimulationResult` into group ``group`` of ``f``."""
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
    try:
        with open_existing(path) as f:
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
    except InputError:
        raise
    except _MALFORMED as exc:
        raise _malformed(path, f"/{group}", exc) from None


# --------------------------------------------------------------------------
# continuation branches
# --------------------------------------------------------------------------
class BranchWriter:
    """Writes an orbit branch into ``/branches/<name>``, its points in batches.

    Points are kept in memory and written (rows appended, profiles created, the file flushed)
    together once ``flush_interval`` seconds have passed since the last write, and at every
    :meth:`set_attrs`, :meth:`reorder` and :meth:`close` (the run's end, a failure, an
    interruption).  Messages given to :meth:`say` while points are unwritten are held back and
    printed right after the write that stores them, so a printed point is always in the file
    (a run killed without warning loses at most the points it had not printed yet).
    ``flush_interval=0`` writes every point at once.

    Layout::

        /branches/<name>            attrs: parameter, unit, parameters (JSON, SI), settings (JSON),
                                           status, message, run (the run file, TOML text)
        /branches/<name>/points/{index, param, stable, n_unstable, mu_max, signature, label,
                                 <monitor>..., multipliers (complex, padded with NaN)}
        /branches/<name>/special/{index, label, info, param, <monitor>...}
        /branches/<name>/signatures   one description string per mode sequence
        /branches/<name>/profiles/<index>   attrs label, param, signature, modes, durations,
                                            parameters (JSON); datasets seg<i> (npts x n states)
                                            and tau<i> (rescaled basis times)
    """

    def __init__(self, f: h5py.File, name: str, *, parameter, unit, attrs=None, n_mu=8, flush_interval=0.25):
        self.f = f
        g = f.require_group("branches")
        if name in g:
            del g[name]
        self.g = g.create_group(name)
        self.g.attrs["parameter"] = parameter
        self.g.attrs["unit"] = unit
        self.g.attrs["status"] = -1
        self.g.attrs["message"] = "running (or interrupted)"
        for k, v in (attrs or {}).items():
            self.g.attrs[k] = v if isinstance(v, (str, int, float)) else _json(v)
        self.n_mu = n_mu
        self.n_sig = 0
        self._ds = {}  # the datasets appended to, by (group, name)
        self.flush_interval = float(flush_interval)
        self._rows = {}  # (group name, dataset name) -> [group, dtype, rows not yet written]
        self._profiles = []  # (op, bvp) of the profiles not yet written
        self._said = []  # messages held back until the points before them are written
        self._last_write = time.monotonic()
        f.flush()

    def _group(self, name):
        g = self._ds.get(name)
        if g is None:
            g = self._ds[name] = self.g.require_group(name)
        return g

    def _append(self, group, name, value, dtype):
        """Queue one row ``value`` of ``group/name`` (written by :meth:`write`)."""
        key = (group.name, name)
        q = self._rows.get(key)
        if q is None:
            q = self._rows[key] = [group, dtype, []]
        q[2].append(value)

    def _write_rows(self):
        for (gname, name), q in self._rows.items():
            group, dtype, rows = q
            if not rows:
                continue
            key = ("col", gname, name)
            col = self._ds.get(key)
            if col is None:
                arr = rows if dtype is str else np.asarray(rows, dtype=dtype)
                col = self._ds[key] = _Column(append_rows(group, name, arr, dtype=dtype, flush=False))
            else:
                arr = str_array(rows) if dtype is str else np.asarray(rows, dtype=col.dtype)
                col.append(np.ascontiguousarray(arr.reshape((len(rows),) + col.tail)))
            q[2] = []

    def write(self):
        """Write the queued points and profiles, flush the file, then print the messages held back."""
        if self._rows or self._profiles:
            self._write_rows()
            for snap, bvp in self._profiles:
                self._write_profile(snap, bvp)
            self._profiles = []
        self.f.flush()
        self._last_write = time.monotonic()
        said, self._said = self._said, []
        for log, msg in said:
            log(msg)

    def _pending(self) -> bool:
        return bool(self._profiles) or any(q[2] for q in self._rows.values())

    def say(self, log, msg):
        """``log(msg)`` now, or right after the points queued so far are written."""
        if self._said or self._pending():
            self._said.append((log, msg))
        else:
            log(msg)

    def point(self, op, branch):
        g = self._group("points")
        while self.n_sig < len(branch.signatures):
            self._append(self.g, "signatures", branch.signatures[self.n_sig].describe(), str)
            bvps = getattr(branch, "bvps", ())
            self._monitor_units(getattr(bvps[self.n_sig], "monitor_units", None) if self.n_sig < len(bvps) else None)
            self.n_sig += 1
        mu = np.full(self.n_mu, np.nan + 0j, dtype=complex)
        m = np.asarray(op.multipliers)[: self.n_mu]
        mu[: len(m)] = m
        add = self._append
        add(g, "index", op.index, np.int64)
        add(g, "param", op.param, float)
        add(g, "stable", int(op.stable), np.int8)
        add(g, "n_unstable", int(np.sum(np.abs(m) > 1 + 1e-7)), np.int32)
        add(g, "mu_max", float(np.max(np.abs(m))) if len(m) else 0.0, float)
        add(g, "signature", op.signature_id, np.int32)
        add(g, "label", op.label or "", str)
        add(g, "multipliers", mu, complex)
        for k, v in op.monitors.items():
            add(g, k, float(v), float)
        if op.label:
            s = self._group("special")
            add(s, "index", op.index, np.int64)
            add(s, "label", op.label, str)
            add(s, "info", op.info, str)
            add(s, "param", op.param, float)
            for k, v in op.monitors.items():
                add(s, k, float(v), float)
        if op.U is not None:
            self.profile(op, branch)
        if time.monotonic() - self._last_write >= self.flush_interval:
            self.write()

    def _monitor_units(self, units):
        """Merge the display units of a signature's monitors into the branch's ``monitor_units``."""
        if not units:
            return
        have = self.g.attrs.get("monitor_units")
        try:
            known = json.loads(have) if isinstance(have, (str, bytes)) else {}
        except ValueError:
            known = {}
        merged = {**{k: v for k, v in units.items() if v is not None}, **known}
        if merged != known:
            self.g.attrs["monitor_units"] = _json(merged)

    def profile(self, op, branch):
        bvp = branch.bvps[op.signature_id] if hasattr(branch, "bvps") else None
        if bvp is not None:  # what the point is now (the driver renumbers points at the end)
            snap = (op.index, str(op.label or ""), op.param, op.signature_id, np.array(op.U, dtype=float), op.pvec)
            self._profiles.append((snap, bvp))

    def _write_profile(self, snap, bvp):
        index, label, param, signature_id, U, pvec = snap
        pg = self.g.require_group("profiles").create_group(str(index))
        pg.attrs["label"] = label
        pg.attrs["param"] = param
        pg.attrs["signature"] = signature_id
        pg.attrs["modes"] = _json(bvp.signature.modes)
        pg.attrs["exits"] = _json([s.exit for s in bvp.signature])
        pg.attrs["vias"] = _json([list(map(list, s.via)) for s in bvp.signature])
        parts = bvp.unpack(U)
        pg.attrs["durations"] = _json([float(T) for _, T in parts])
        pg.attrs["parameters"] = _json(pvec)
        gid = pg.id
        for i, ((X, T), c) in enumerate(zip(parts, bvp.colls)):
            _float_dataset(gid, f"seg{i}", X)
            _float_dataset(gid, f"tau{i}", c.basis_times())
            _float_dataset(gid, f"mesh{i}", c.mesh)

    def set_attrs(self, **attrs):
        self.write()
        for k, v in attrs.items():
            self.g.attrs[k] = v if isinstance(v, (str, int, float)) else _json(v)
        self.f.flush()

    def reorder(self, order):
        """Store the points in the order ``order`` (their indices as written), renumbered
        0..n-1: the rows of ``points``, the special points (and their indices) and the names of
        the profiles follow.  Used for a branch traced both ways from its start."""
        self.write()
        order = np.asarray(order, dtype=np.int64)
        n = len(order)
        pts = self.g["points"] if "points" in self.g else None
        if pts is None or n == 0 or np.array_equal(order, np.arange(n)):
            return
        if pts["index"].shape[0] != n or sorted(order.tolist()) != list(range(n)):
            raise ValueError("reorder: the order must be a permutation of the stored points")
        new = np.empty(n, dtype=np.int64)
        new[order] = np.arange(n)
        for k, ds in pts.items():
            ds[...] = np.arange(n) if k == "index" else ds[()][order]
        if "special" in self.g and "index" in self.g["special"]:
            s = self.g["special"]
            idx = new[s["index"][()]]
            rows = np.argsort(idx, kind="stable")
            for k, ds in s.items():
                ds[...] = idx[rows] if k == "index" else ds[()][rows]
        if "profiles" in self.g:
            pg = self.g["profiles"]
            names = list(pg)
            for nm in names:
                pg.move(nm, f"_{nm}")
            for nm in names:
                pg.move(f"_{nm}", str(int(new[int(nm)])))
        self.f.flush()

    def close(self, status, message):
        """Write what is queued, then the branch's status (the messages held back follow the write)."""
        try:
            self._write_rows()
            for snap, bvp in self._profiles:
                self._write_profile(snap, bvp)
            self._profiles = []
            self.g.attrs["status"] = int(status)
            self.g.attrs["message"] = message
        finally:
            self.write()


def _s(x):
    return x.decode() if isinstance(x, bytes) else str(x)


def list_branches(path) -> list:
    """Names of the branches in a continuation file."""
    with open_existing(path) as f:
        if "branches" not in f:
            return []
        g = f["branches"]
        if not isinstance(g, h5py.Group):
            raise _malformed(path, "/branches", TypeError("a dataset, not a group"))
        return [k for k in g if isinstance(g[k], h5py.Group)]


#: the columns of text among a branch's points and special points; every other one holds numbers
TEXT_COLUMNS = ("label", "info")


def _rows(group, path, what):
    """Datasets of a group of row-wise columns, cut to the rows every column has (a run killed
    while writing a point may leave one column a row longer than another)."""
    cols = {}
    for k, ds in group.items():
        if not isinstance(ds, h5py.Dataset) or ds.ndim == 0:
            raise _malformed(path, f"{what}/{k}", TypeError("not a column of rows"))
        if k not in TEXT_COLUMNS and ds.dtype.kind not in "biufc":
            raise _malformed(path, f"{what}/{k}", TypeError(f"holds {ds.dtype} values, not numbers"))
        v = ds[()]
        cols[k] = np.array([_s(x) for x in v]) if ds.dtype.kind in "OS" else v
    n = min((len(v) for v in cols.values()), default=0)
    return {k: v[:n] for k, v in cols.items()}, n


def read_branch(path, name: str | None = None) -> dict:
    """A branch as arrays: ``points`` (dict of arrays), ``special`` (list of dicts),
    ``signatures``, ``attrs``, ``profiles`` (indices of stored profiles).

    Raises InputError on a file that is not a continuation file or a malformed branch; a branch
    may have no points (``len(points.get("index", [])) == 0``)."""
    names = list_branches(path)
    if not names:
        raise InputError(f"{path} holds no branches; was it written by 'hybridcont continue'?")
    if name is None:
        name = names[0]
    if name not in names:
        raise InputError(f"{path} has no branch '{name}'; branches: {', '.join(names)}")
    try:
        with open_existing(path) as f:
            g = f["branches"][name]
            attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in g.attrs.items()}
            pts, n = _rows(g["points"], path, f"branch {name} points") if "points" in g else ({}, 0)
            if n and "param" not in pts:
                raise TypeError("the points have no 'param' column")
            if n and "index" not in pts:  # written by hand: number the points
                pts["index"] = np.arange(n)
            special = []
            if "special" in g and "index" in g["special"]:
                cols, m = _rows(g["special"], path, f"branch {name} special")
                for i in range(m):
                    special.append({k: (v[i].item() if hasattr(v[i], "item") else v[i]) if v.dtype.kind not in "U" else
                                    str(v[i]) for k, v in cols.items()})
            sigs = [_s(x) for x in g["signatures"][()]] if "signatures" in g else []
            profiles = sorted(int(k) for k in g["profiles"]) if "profiles" in g else []
            file_attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
    except InputError:
        raise
    except _MALFORMED as exc:
        raise _malformed(path, f"branch {name}", exc) from None
    return {"name": name, "attrs": attrs, "points": pts, "special": special, "signatures": sigs,
            "profiles": profiles, "file": file_attrs}


def read_branches(path, branch: str | None = None, *, nonempty: bool = False) -> list:
    """Every branch of a continuation file (or the one named ``branch``) as :func:`read_branch`
    gives them; InputError when there are none (or, with ``nonempty``, when none of them has
    a point)."""
    names = list_branches(path)
    if not names:
        raise InputError(f"{path} holds no continuation branches; was it written by 'hybridcont continue'?")
    if branch is not None and branch not in names:
        raise InputError(f"{path} has no branch '{branch}'; branches: {', '.join(names)}")
    brs = [read_branch(path, nm) for nm in ([branch] if branch else names)]
    if nonempty and not any(branch_has_points(br) for br in brs):
        require_points(brs[0], path)
    return brs


def branch_has_points(br: dict) -> bool:
    return len(br["points"].get("index", [])) > 0


def require_points(br: dict, path) -> dict:
    """``br`` (from :func:`read_branch`), or InputError when the branch has no points."""
    if not branch_has_points(br):
        msg = br["attrs"].get("message", "")
        raise InputError(f"{path}: branch {br['name']} has no points" + (f" (its run: {msg})" if msg else "")
                         + "; run the continuation again")
    return br


def read_profile(path, branch: str, index: int) -> dict:
    """The stored orbit profile of point ``index``: segments' states, modes, durations, parameters."""
    try:
        with open_existing(path) as f:
            g = f["branches"][branch]
            if "profiles" not in g or str(index) not in g["profiles"]:
                have = sorted(int(k) for k in g["profiles"]) if "profiles" in g else []
                raise InputError(f"{path}: branch {branch} stores no profile for point {index}; stored: {have[:20]}")
            return _profile(path, branch, index, g["profiles"][str(index)])
    except InputError:
        raise
    except _MALFORMED as exc:
        raise _malformed(path, f"the profile of point {index} of branch {branch}", exc) from None


def iter_profiles(path, branch: str, *, skip_malformed: bool = False):
    """``(index, profile)`` of every stored profile of ``branch`` in index order, as
    :func:`read_profile` gives them, from one opening of the file; ``skip_malformed`` leaves out
    the profiles :func:`read_profile` would refuse instead of raising."""
    with open_existing(path) as f:
        try:
            g = f["branches"][branch]
            keys = sorted((k for k in g["profiles"] if k.isdigit()), key=int) if "profiles" in g else []
        except _MALFORMED as exc:
            raise _malformed(path, f"branch {branch}", exc) from None
        for k in keys:
            try:
                prof = _profile(path, branch, int(k), g["profiles"][k])
            except InputError:
                if skip_malformed:
                    continue
                raise
            yield int(k), prof


def _profile(path, branch, index, pg) -> dict:
    try:
        out = {k: (json.loads(v) if k in ("modes", "exits", "vias", "durations", "parameters") else
                   (v.decode() if isinstance(v, bytes) else v)) for k, v in pg.attrs.items()}
        n = len(out["modes"])
        out["segments"] = [np.asarray(pg[f"seg{i}"][()], float) for i in range(n)]
        out["tau"] = [pg[f"tau{i}"][()] for i in range(n)]
        meshes = [f"mesh{i}" in pg for i in range(n)]
        if any(meshes) and not all(meshes):
            raise KeyError(f"mesh{meshes.index(False)} missing")
        out["mesh"] = [np.asarray(pg[f"mesh{i}"][()], float) for i in range(n)] if n and all(meshes) else None
        _check_profile(out)
    except _MALFORMED as exc:
        raise _malformed(path, f"the profile of point {index} of branch {branch}", exc) from None
    return out


_DURATION_ROUNDING = 1e-9  # relative to the period: durations down to -1e-9 T are rounding


def _check_profile(prof):
    """The shape of a stored profile (ValueError naming the first inconsistency)."""
    n = len(prof["modes"])
    if n == 0:
        raise ValueError("no segments")
    for key in ("exits", "vias", "durations"):
        if len(prof[key]) != n:
            raise ValueError(f"{len(prof[key])} {key} for {n} segments")
    durations = prof["durations"]
    if not all(isinstance(d, (int, float)) and math.isfinite(d) for d in durations):
        raise ValueError("durations must be finite numbers >= 0")
    # a segment that shrinks to zero at a special point (MS) is stored at its rounding level,
    # which may be a hair below zero (-8.6e-15 of a 10 s period seen); anything more is malformed
    if any(d < -_DURATION_ROUNDING * max(1.0, sum(abs(d) for d in durations)) for d in durations):
        raise ValueError("durations must be finite numbers >= 0")
    cols = {X.shape[1] if X.ndim == 2 else -1 for X in prof["segments"]}
    if len(cols) != 1 or -1 in cols or any(len(X) < 2 or not np.all(np.isfinite(X)) for X in prof["segments"]):
        raise ValueError("segment states must be finite arrays of one width with at least 2 rows")
    if prof["mesh"] is not None:
        for X, m in zip(prof["segments"], prof["mesh"]):
            if m.ndim != 1 or len(m) < 2 or (len(X) - 1) % (len(m) - 1):
                raise ValueError("a mesh does not fit its segment's states")
    if not all(isinstance(v, (int, float)) for v in prof.get("parameters", [None])):
        raise ValueError("parameters must be a list of numbers")
    if not all(isinstance(v, list) and all(isinstance(x, list) and all(isinstance(y, str) for y in x) for x in v)
               for v in prof["vias"]):
        raise ValueError("vias must be lists of lists of transition names")
