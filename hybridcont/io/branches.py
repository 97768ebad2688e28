"""Branches as stored in a continuation file, for readers and the Python API.

:class:`StoredBranch` is a branch of a ``hybridcont continue`` file as arrays: its points
(``param``, every monitor, ``stable``, multipliers), its special points as
:class:`SpecialPoint` objects named as the diagrams name them (:func:`point_names`:
``SN1``, ``PD2``, ... numbered along the branch or in the parameter, with the names the
run file's ``[plot]`` table gives), its stored orbit profiles, and pandas DataFrames where
pandas is installed.  :func:`load_branch` and :func:`load_branches` read them.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError
from .hdf5 import list_branches, read_branch, read_profile

__all__ = ["StoredBranch", "SpecialPoint", "load_branch", "load_branches", "monitor_names", "point_names",
           "run_plot_options"]

_BOOKKEEPING = ("index", "param", "stable", "n_unstable", "mu_max", "signature", "label", "multipliers")


def monitor_names(data) -> list:
    """Names of the monitors a branch (dict from :func:`hybridcont.io.hdf5.read_branch`) records."""
    par = data["attrs"].get("parameter")
    return [k for k in data["points"] if k not in _BOOKKEEPING and k != par]


def point_names(br, *, numbering=None, names=None, named=None, end_points=False) -> list:
    """(index into the branch's points, label, name) of its special points (end points only with ``end_points``;
    name None for the labels not in ``named``, a list of labels or ``"all"``: those are marked,
    not named).

    Points of one label are numbered ``label1, label2, ...`` in the order ``numbering`` says:
    ``"arclength"`` (along the branch, the default), ``"ascending"`` or ``"descending"`` (in
    the continuation parameter).  ``names`` maps a label to another prefix (``{"SN": "F"}``)
    or to the list of names in that order (``{"PD": ["PD2", "PD1"]}``, a publication's names).
    Without arguments these come from the ``[plot]`` table of the run file stored with the branch."""
    opts = run_plot_options(br)
    numbering = numbering or opts.get("numbering") or "arclength"
    names = names if names is not None else opts.get("names") or {}
    named = named if named is not None else opts.get("named")
    if numbering not in ("arclength", "ascending", "descending"):
        raise InputError(f"numbering '{numbering}': use arclength, ascending or descending")
    pts = br["points"]
    idx = np.asarray(pts.get("index", np.arange(len(pts.get("param", ())))))
    pos = {int(i): j for j, i in enumerate(idx)}
    by_label = {}
    for sp in br["special"]:
        if (sp["label"] == "EP" and not end_points) or int(sp["index"]) not in pos:
            continue
        by_label.setdefault(sp["label"], []).append((pos[int(sp["index"])], float(sp["param"])))
    out = []
    for lab, items in by_label.items():
        if numbering != "arclength":
            items = sorted(items, key=lambda it: it[1], reverse=numbering == "descending")
        given = names.get(lab)
        for n, (j, _) in enumerate(items, start=1):
            if isinstance(given, (list, tuple)) and n <= len(given):
                nm = str(given[n - 1])
            else:
                prefix = given if isinstance(given, str) else lab
                nm = f"{prefix}{'_' if prefix[-1:].isdigit() else ''}{n}"
            out.append((j, lab, nm if named in (None, "all") or lab in named else None))
    return sorted(out)


def run_plot_options(br) -> dict:
    """The ``[plot]`` table of the run file stored with a branch ({} if none)."""
    text = br["attrs"].get("run")
    if not text:
        return {}
    try:
        import tomllib
    except ModuleNotFoundError:  # pragma: no cover
        import tomli as tomllib
    try:
        plot = tomllib.loads(text).get("plot", {})
    except (tomllib.TOMLDecodeError, TypeError):
        return {}
    return plot if isinstance(plot, dict) else {}


@dataclass(frozen=True)
class SpecialPoint:
    """A special point of a stored branch: ``name`` as the diagram writes it (``PD2``),
    ``label`` (SN, PD, GR, MS, BP, EP, user events), ``index`` (point index on the branch),
    ``param`` (display unit of the branch's parameter), ``info``, ``stable``, ``monitors``."""

    name: str
    label: str
    index: int
    param: float
    info: str = ""
    stable: bool = False
    monitors: dict = field(default_factory=dict)


class StoredBranch:
    """One branch of a continuation file (see the module docstring).

    ``br["Vavg"]`` is a monitor's array over the points, ``br.param`` the parameter's (in
    ``br.unit``), ``br.stable`` the stability flags; ``br.special`` the special points,
    ``br.point("PD2")`` one of them, ``br.profile("PD2")`` its stored orbit profile."""

    def __init__(self, path, name=None):
        self.path = Path(path)
        self.data = read_branch(self.path, name)
        self.name = self.data["name"]
        attrs = self.data["attrs"]
        self.attrs = attrs
        self.parameter = attrs.get("parameter")
        self.unit = attrs.get("unit", "")
        self.status = int(attrs.get("status", -1))
        self.message = str(attrs.get("message", ""))
        self.signatures = list(self.data["signatures"])
        pts = self.data["points"]
        self._pts = pts
        idx = np.asarray(pts.get("index", ()), dtype=np.int64)
        pos = {int(i): j for j, i in enumerate(idx)}
        names = {j: nm for j, _, nm in point_names(self.data, named="all", end_points=True)}
        self.special = []
        for sp in self.data["special"]:
            j = pos.get(int(sp["index"]))
            if j is None:
                continue
            mons = {m: float(pts[m][j]) for m in self.monitors}
            self.special.append(SpecialPoint(names.get(j, sp["label"]), sp["label"], int(sp["index"]),
                                             float(sp["param"]), str(sp.get("info", "")), bool(pts["stable"][j]), mons))

    # ---- points ---------------------------------------------------------------
    def __len__(self):
        return len(self._pts.get("param", ()))

    @property
    def monitors(self) -> list:
        """Names of the monitors recorded at every point."""
        return monitor_names(self.data)

    @property
    def param(self) -> np.ndarray:
        return np.asarray(self._pts.get("param", ()), float)

    @property
    def stable(self) -> np.ndarray:
        return np.asarray(self._pts.get("stable", ()), bool)

    @property
    def multipliers(self) -> np.ndarray:
        return np.asarray(self._pts.get("multipliers", np.zeros((0, 0))))

    @property
    def index(self) -> np.ndarray:
        return np.asarray(self._pts.get("index", ()), np.int64)

    def __getitem__(self, name) -> np.ndarray:
        if name in (self.parameter, "param"):
            return self.param
        if name not in self._pts:
            raise InputError(f"branch {self.name} has no monitor '{name}'; monitors: {', '.join(self.monitors)}")
        return np.asarray(self._pts[name])

    @property
    def units(self) -> dict:
        """Display unit of every monitor the file records."""
        import json

        raw = self.attrs.get("monitor_units")
        try:
            units = json.loads(raw) if isinstance(raw, (str, bytes)) else {}
        except ValueError:
            units = {}
        return {**units, self.parameter: self.unit}

    # ---- special points and profiles ---------------------------------------------
    def special_points(self, label=None) -> list:
        """Special points, all or those with ``label`` (``"PD"``) or name (``"PD2"``)."""
        return [s for s in self.special if label is None or label in (s.label, s.name)]

    def point(self, name) -> SpecialPoint:
        """The special point named ``name`` (``"PD2"``, ``"SN1"``; ``"#12"`` for point index 12)."""
        for s in self.special:
            if s.name == name or (str(name).startswith("#") and str(s.index) == str(name)[1:]):
                return s
        raise InputError(f"branch {self.name} has no special point '{name}'; "
                         f"special points: {', '.join(s.name for s in self.special) or 'none'}")

    @property
    def profiles(self) -> list:
        """Point indices whose orbit profile is stored."""
        return list(self.data["profiles"])

    def profile(self, point) -> dict:
        """The stored orbit profile of a point (a special point's name or a point index)."""
        index = self.point(point).index if isinstance(point, str) else int(point)
        return read_profile(self.path, self.name, index)

    # ---- tables ---------------------------------------------------------------
    def to_dict(self) -> dict:
        """Column name -> array over the points: the parameter, every monitor, stability, index."""
        cols = {self.parameter: self.param}
        cols.update({m: np.asarray(self._pts[m]) for m in self.monitors})
        cols["stable"] = self.stable
        cols["index"] = self.index
        return cols

    def to_dataframe(self):
        """The points as a pandas DataFrame (pandas must be installed)."""
        return _pandas().DataFrame(self.to_dict())

    def special_dataframe(self):
        """The special points as a pandas DataFrame: name, label, index, parameter, info, stable, monitors."""
        rows = [{"name": s.name, "label": s.label, "index": s.index, self.parameter: s.param, "info": s.info,
                 "stable": s.stable, **s.monitors} for s in self.special]
        return _pandas().DataFrame(rows)

    def __repr__(self):
        return (f"StoredBranch({self.name!r}: {len(self)} points in {self.parameter} [{self.unit}], "
                f"{len(self.special)} special points)")


def _pandas():
    try:
        import pandas
    except ImportError:
        raise InputError("pandas is not installed: pip install pandas (or use to_dict())") from None
    return pandas


def load_branch(path, name=None) -> StoredBranch:
    """A branch of a continuation file (the first, or ``name``)."""
    return StoredBranch(path, name)


def load_branches(path) -> list:
    """Every branch of a continuation file, in the file's order."""
    return [StoredBranch(path, nm) for nm in list_branches(path)]
