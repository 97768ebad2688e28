"""Regions of a two-parameter plane, classified by simulation.

The curves of a two-parameter run (fold curves, a ``Vavg = 0`` curve, ...)
bound regions of the parameter plane with different dynamics.  This module
finds out which: it samples the plot window on a coarse ``nx`` x ``ny`` grid
and at every sample finds the attractors by simulation, with the machinery
of :mod:`hybridcont.explore.sweep`:

- *chains* along each axis of the grid (``chains = ("x", "y")``): every row
  (and column) of samples is visited upwards and downwards, each sample
  starting from the state the previous one ended in - this follows an
  attractor across a hysteresis window up to the bifurcation where it is
  lost, the way a sweep finds coexisting attractors;
- every *initial condition* of the job (a list of initial coordinates,
  default: the problem's default initial state) simulated afresh at each
  sample.

Each simulation drops ``transient`` periods and looks for a periodic steady
state (:func:`hybridcont.explore.sweep.simulate_to_attractor`) and records the
orbit's period, description and headline quantities (the problem's
``summary_keys``, :mod:`hybridcont.explore.quantities`); records at one sample
that reach the same orbit (period, cyclic mode sequence, headline quantities,
orbit point within ``merge_tol``, up to a shift along a period-k orbit) are one
attractor.  Rows and columns run as tasks on any executor of
:mod:`hybridcont.explore.parallel`, with a tqdm bar.

The attractors found are then *classified* per sample by a named classifier
(:func:`classifier_for`; classifying is instant, so several classifiers share
one sampling):

- ``multistability``: the number of distinct periodic attractors:
  ``monostable`` (1), ``bistable`` (2), ``multistable`` (3 or more);
- ``sign:<quantity>``, for any headline quantity: the signs of the
  attractors' values of it (a value within ``tol`` of zero, in the
  quantity's own unit, counts as zero): ``<q> > 0``, ``<q> < 0``, ``<q> = 0``,
  ``<q> of both signs`` (positive and negative attractors coexist),
  ``<q> > 0 or <q> = 0``, ``<q> < 0 or <q> = 0``;
- a sign classifier the problem declares by name in ``plot_spec["regions"]``
  with its own class names, e.g. the capsule's ``progression``::

      "regions": {"progression": {"quantity": "Vavg", "positive": "forward",
                                  "negative": "backward", "zero": "none",
                                  "both": "both", "tol": 1e-3}}

  gives ``forward``, ``backward``, ``none``, ``both``, ``forward or none``,
  ``backward or none`` by the sign of Vavg with tolerance 1e-3 mm/s.

The tolerance is, in this order: the one given (``--vtol``), the declared
``tol``, else 1e-6 of the largest magnitude of the quantity over the plane.

A sample where no simulation settled on a periodic orbit is ``unresolved``.
Samples of one class that are grid neighbours (4-connectivity) form a
*region*; every region gets one label, placed at its sample nearest to the
region's centroid.

**Files.**  The sampling is stored in HDF5 (by default in the continuation
file itself, group ``/regions/<x>_<y>``), so re-plots and other classifiers
are instant; a job with other settings, grid, window or initial conditions
replaces it.  Layout::

    /regions/<x>_<y>            attrs: problem, x, y, units (JSON: SI unit and display unit of x
                                       and y), parameters (JSON, SI), settings (JSON), initial
                                       (JSON), chains (JSON), complete
    /regions/<x>_<y>/grid/x, y  sample values (SI)
    /regions/<x>_<y>/records/{ix, iy, source, status, k, description, mode_sequence,
                              headline, z, periods, attractor}
                                one row per simulation; headline: JSON dict of the headline
                                quantities (null where absent); attractor: number of the
                                distinct attractor at that sample (-1: none)
    /regions/<x>_<y>/records/quantities/<name>
                                the headline quantities as float columns, attr unit; group
                                attrs names (JSON list), units (JSON)
    /regions/<x>_<y>/n_attractors   (ny, nx) distinct periodic attractors per sample
    /regions/<x>_<y>/n_unresolved   (ny, nx) simulations that did not settle
    /regions/<x>_<y>/classes/<classifier>   (ny, nx) class number (attrs names: JSON list;
                                for sign classifiers quantity, unit, tol)
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError
from . import quantities as hq

__all__ = ["RegionJob", "RegionResult", "Multistability", "SignClassifier", "classifier_for", "classifier_names",
           "classify", "compute_regions", "read_regions", "region_labels", "job_from_branches", "plot_regions"]

UNRESOLVED = "unresolved"


# --------------------------------------------------------------------------
# classifiers: list of attractor dicts at one sample -> class name
# --------------------------------------------------------------------------
@dataclass(frozen=True)
class Multistability:
    """The number of coexisting periodic attractors."""

    name: str = "multistability"
    names: tuple = ("monostable", "bistable", "multistable")
    colors: tuple = ("#9ecae1", "#fdae6b", "#e6550d")
    description: str = "number of coexisting periodic attractors"

    def __call__(self, atts, tol=None):
        n = len(atts)
        return self.names[0] if n == 1 else self.names[1] if n == 2 else self.names[2]

    def resolve_tol(self, result, tol):
        return None


@dataclass(frozen=True)
class SignClassifier:
    """The signs of the attractors' values of a headline ``quantity``: class ``positive``,
    ``negative``, ``zero`` (within ``tol`` of zero, in the quantity's unit), ``both`` (positive and
    negative coexist), ``"<positive> or <zero>"``, ``"<negative> or <zero>"``."""

    name: str
    quantity: str
    positive: str = ""
    negative: str = ""
    zero: str = ""
    both: str = ""
    tol: float | None = None

    def __post_init__(self):
        q = self.quantity
        for attr, default in (("positive", f"{q} > 0"), ("negative", f"{q} < 0"), ("zero", f"{q} = 0"),
                              ("both", f"{q} of both signs")):
            if not getattr(self, attr):
                object.__setattr__(self, attr, default)

    @property
    def names(self):
        return (self.positive, self.negative, self.zero, self.both, f"{self.positive} or {self.zero}",
                f"{self.negative} or {self.zero}")

    colors = ("#a1d99b", "#fc9272", "#d9d9d9", "#9e9ac8", "#c7e9c0", "#fcbba1")

    @property
    def description(self):
        return f"sign of {self.quantity} of the attractor(s)"

    def resolve_tol(self, result, tol):
        """The tolerance used: ``tol`` given, else the declared one, else 1e-6 of the largest |value|."""
        if tol is not None:
            return float(tol)
        if self.tol is not None:
            return float(self.tol)
        vals = [abs(a["quantities"].get(self.quantity, math.nan)) for row in result.attractors for lst in row
                for a in lst]
        vals = [v for v in vals if math.isfinite(v)]
        return 1e-6 * max(vals) if vals else 0.0

    def __call__(self, atts, tol=0.0):
        signs = set()
        for a in atts:
            v = a["quantities"].get(self.quantity, math.nan)
            if not math.isfinite(v):
                continue
            signs.add(1 if v > tol else -1 if v < -tol else 0)
        if not signs:
            return UNRESOLVED
        if 1 in signs and -1 in signs:
            return self.both
        if signs == {1}:
            return self.positive
        if signs == {-1}:
            return self.negative
        if signs == {0}:
            return self.zero
        return self.names[4] if 1 in signs else self.names[5]


def classifier_names(problem, quantities=None) -> list:
    """Names ``classify`` accepts for ``problem``: multistability, the problem's declared region
    classifiers, ``sign:<q>`` for each headline quantity (``quantities``, default its summary_keys)."""
    qs = list(quantities) if quantities is not None else list(getattr(problem, "summary_keys", ()) or ())
    declared = list(_declared(problem))
    return ["multistability"] + declared + [f"sign:{q}" for q in qs]


def _declared(problem):
    return (getattr(problem, "plot_spec", None) or {}).get("regions", {}) if problem is not None else {}


def classifier_for(name, problem=None, quantities=None):
    """The classifier called ``name`` (see the module docstring).  ``quantities``: the headline
    quantities the sampling holds; None (before sampling) accepts ``sign:<q>`` for any q of a problem
    that declares no summary_keys but has an orbit summary."""
    if name == "multistability":
        return Multistability()
    decl = _declared(problem)
    if name in decl:
        d = dict(decl[name])
        return SignClassifier(name, d.pop("quantity"), **d)
    known = quantities
    if known is None and problem is not None:
        known = list(problem.summary_keys) or (None if problem.orbit_summary is not None else [])
    if isinstance(name, str) and name.startswith("sign:") and name[5:]:
        q = name[5:]
        if known is None or q in known:
            return SignClassifier(name, q)
        if not known:
            raise InputError(f"region classifier '{name}': problem {getattr(problem, 'name', '')} has no headline "
                             f"quantities (no summary_keys or orbit_summary); use multistability")
        raise InputError(f"region classifier '{name}': '{q}' is not a headline quantity; known: {', '.join(known)}")
    names = classifier_names(problem, known if known is not None else ["<quantity>"])
    raise InputError(f"unknown region classifier '{name}'; known: {', '.join(names)}")


# --------------------------------------------------------------------------
# job and result
# --------------------------------------------------------------------------
@dataclass
class RegionJob:
    """A sampling: ``problem``, base SI parameter values, the plane's parameters ``x`` and ``y``
    with their SI sample values ``xs`` and ``ys``, ``initial`` conditions (dicts of initial
    coordinates; the first also starts the chains), ``chains`` (axes along which chains run) and
    :class:`~hybridcont.explore.sweep.SweepSettings` (``block`` is not used; ``directions`` gives the
    chains' directions)."""

    problem: object
    values: dict
    x: str
    y: str
    xs: np.ndarray
    ys: np.ndarray
    initial: list = field(default_factory=lambda: [{}])
    chains: tuple = ("x", "y")
    settings: object = None

    def __post_init__(self):
        from .sweep import SweepSettings

        if self.settings is None:
            self.settings = SweepSettings()
        names = self.problem.system.parameter_names
        for nm in (self.x, self.y):
            if nm not in names:
                raise InputError(f"'{nm}' is not a parameter of problem {self.problem.name}; regions are sampled in "
                                 f"a plane of two parameters; known: {', '.join(names)}")
        if self.x == self.y:
            raise InputError(f"the plane needs two different parameters (got {self.x} twice)")
        self.xs = np.asarray(self.xs, float).ravel()
        self.ys = np.asarray(self.ys, float).ravel()
        if self.xs.size < 2 or self.ys.size < 2:
            raise InputError("the region grid needs at least 2 samples on each axis")
        for nm, vals in ((self.x, self.xs), (self.y, self.ys)):
            q = self.problem.system.parameter(nm)
            for v in vals:
                q.check(float(v))
        self.chains = tuple(self.chains)
        if any(c not in ("x", "y") for c in self.chains):
            raise InputError(f"chains must be a list of 'x' and/or 'y' (got {list(self.chains)})")
        if not self.initial and not self.chains:
            raise InputError("the region job needs initial conditions or chains")
        if not self.initial:
            self.initial = [{}]
        pv = self.problem.pvec(self.values)
        for ic in self.initial:
            self.problem.initial_state(ic, pv)  # validates names and units now

    def attrs(self):
        from .sweep import settings_dict

        prob = self.problem
        qx, qy = (prob.system.parameter(n) for n in (self.x, self.y))
        return {
            "problem": str(prob.path) if prob.path is not None else prob.name,
            "problem_name": prob.name,
            "x": self.x, "y": self.y,
            "units": json.dumps({self.x: [qx.unit, qx.shown_unit], self.y: [qy.unit, qy.shown_unit]}),
            "parameters": json.dumps({k: v for k, v in sorted(self.values.items()) if k not in (self.x, self.y)}),
            "settings": json.dumps(settings_dict(self.settings), sort_keys=True),
            "initial": json.dumps(self.initial, sort_keys=True),
            "chains": json.dumps(list(self.chains)),
        }


@dataclass
class RegionResult:
    """Attractors found at every sample: ``records`` (one row per simulation, columns as in the
    file; ``headline`` holds dicts), ``attractors[iy][ix]`` (list of dicts k, quantities (name ->
    value), description, sources), the headline ``quantities`` (names) and their ``units``;
    ``problem`` (when known) gives the classifiers it declares."""

    x: str
    y: str
    units: dict  # name -> (SI unit, display unit)
    xs: np.ndarray
    ys: np.ndarray
    records: dict
    attractors: list
    n_unresolved: np.ndarray
    attrs: dict = field(default_factory=dict)
    path: Path | None = None
    quantities: list = field(default_factory=list)
    quantity_units: dict = field(default_factory=dict)
    problem: object = None

    @property
    def n_attractors(self):
        return np.array([[len(a) for a in row] for row in self.attractors], dtype=np.int64)

    def display(self, which):
        from ..model.units import from_si

        name = self.x if which == "x" else self.y
        return from_si(self.xs if which == "x" else self.ys, self.units[name][1])


def _attractor_lists(records, nx, ny):
    """Distinct attractors per sample from the records' attractor numbers."""
    out = [[[] for _ in range(nx)] for _ in range(ny)]
    n_unres = np.zeros((ny, nx), dtype=np.int64)
    n = len(records.get("ix", []))
    for i in range(n):
        ix, iy, a = int(records["ix"][i]), int(records["iy"][i]), int(records["attractor"][i])
        if a < 0:
            if int(records["status"][i]) != 0:
                n_unres[iy, ix] += 1
            continue
        lst = out[iy][ix]
        while len(lst) <= a:
            lst.append(None)
        if lst[a] is None:
            lst[a] = {"k": int(records["k"][i]), "quantities": dict(records["headline"][i]),
                      "description": str(records["description"][i]), "sources": []}
        lst[a]["sources"].append(str(records["source"][i]))
    for row in out:
        for j, lst in enumerate(row):
            row[j] = [a for a in lst if a is not None]
    return out, n_unres


def classify(result: RegionResult, classifier: str, *, tol=None, problem=None):
    """Class number per sample ((ny, nx) int, -1 unresolved) and the class names.

    ``classifier``: a name :func:`classifier_for` knows (the problem: ``problem``, else the
    result's); ``tol``: the tolerance of sign classifiers in the quantity's unit (default: the
    declared one, else 1e-6 of the quantity's largest magnitude over the plane)."""
    fn = classifier_for(classifier, problem if problem is not None else result.problem, result.quantities)
    tol = fn.resolve_tol(result, tol)
    names = list(fn.names)
    ny, nx = len(result.ys), len(result.xs)
    codes = np.full((ny, nx), -1, dtype=np.int64)
    for iy in range(ny):
        for ix in range(nx):
            atts = result.attractors[iy][ix]
            if not atts:
                continue
            c = fn(atts, tol)
            if c == UNRESOLVED:
                continue
            if c not in names:
                names.append(c)
            codes[iy, ix] = names.index(c)
    return codes, names


def region_labels(result: RegionResult, codes, names):
    """Connected regions (4-neighbours) of equal class: a list of dicts with class, number of
    samples, and the label position (display units): the region's sample nearest its centroid."""
    from scipy import ndimage

    xd, yd = result.display("x"), result.display("y")
    sx = float(np.ptp(xd)) or 1.0
    sy = float(np.ptp(yd)) or 1.0
    regions = []
    for c in sorted(set(codes.ravel().tolist())):
        lab, n = ndimage.label(codes == c)
        for r in range(1, n + 1):
            iy, ix = np.nonzero(lab == r)
            cx, cy = xd[ix].mean() / sx, yd[iy].mean() / sy
            j = int(np.argmin((xd[ix] / sx - cx) ** 2 + (yd[iy] / sy - cy) ** 2))
            regions.append({"class": UNRESOLVED if c < 0 else names[c], "code": int(c), "samples": int(len(ix)),
                            "label_at": [float(xd[ix[j]]), float(yd[iy[j]])], "label_index": [int(ix[j]), int(iy[j])]})
    return regions


# --------------------------------------------------------------------------
# computation
# --------------------------------------------------------------------------
def _group_name(x, y):
    return f"{x}_{y}"


def _label_sample(recs, idx, xv, base, job, mask):
    """Attractor numbers of the records ``idx`` of one sample (sweep's merging rules)."""
    from .sweep import label_attractors

    sub = {c: np.asarray(recs[c])[idx] for c in ("status", "k", "mode_sequence", "headline")}
    sub["z"] = np.asarray(recs["z"])[idx]
    sub["value"] = np.full(len(idx), xv)
    return label_attractors(sub, [xv], mask, job.settings, job.problem, base, job.x)


_COLS_INT = ("ix", "iy", "status", "k", "periods", "attractor")
_COLS_STR = ("source", "description", "mode_sequence", "headline")


def compute_regions(job: RegionJob, *, executor=None, progress: bool = True) -> RegionResult:
    """Simulate every sample of ``job`` (see the module docstring); returns the attractors found."""
    from . import parallel
    from .sweep import settings_dict, sweep_task

    prob = job.problem
    s = job.settings
    xs, ys = job.xs, job.ys
    nx, ny = xs.size, ys.size
    path_str = str(prob.path) if prob.path is not None else None
    sd = settings_dict(s)
    ex = executor
    own = ex is None or isinstance(ex, str)
    if own:
        ex = parallel.make_executor(ex if isinstance(ex, str) else "process")
    in_process = path_str is None or isinstance(ex, parallel.SerialExecutor) or bool(prob.options)
    if in_process and not isinstance(ex, parallel.SerialExecutor):
        if own:
            ex.close()
        ex = parallel.SerialExecutor()
        own = True

    def base(axis, other):
        """Base values of a row (axis 'x': y fixed at ``other``) or a column."""
        fixed = job.y if axis == "x" else job.x
        return {**job.values, fixed: float(other)}

    common = {"problem": path_str, "settings": sd}
    if in_process:
        common["problem_obj"] = prob
    payloads = []
    for axis in job.chains:
        grid, others = (xs, ys) if axis == "x" else (ys, xs)
        name = job.x if axis == "x" else job.y
        asc = np.sort(grid)
        for d in s.directions:
            g = asc if d == "up" else asc[::-1]
            for io, ov in enumerate(others):
                payloads.append({**common, "kind": "chain", "source": f"{axis}-{d}", "block": (axis, io),
                                 "grid": g, "z": None, "mode": None, "z_ic": job.initial[0], "parameter": name,
                                 "values": base(axis, ov)})
    for iy, yv in enumerate(ys):
        payloads.append({**common, "kind": "ics", "block": ("ics", iy), "parameter": job.x, "values": base("x", yv),
                         "initial": job.initial, "items": [(float(v), list(range(len(job.initial)))) for v in xs]})
    total = sum(len(p["grid"]) if p["kind"] == "chain" else len(p["items"]) * len(job.initial) for p in payloads)

    rows = []

    def on_result(res):
        axis, io = res["block"]
        for r in res["records"]:
            if axis == "y":
                ix, iy = io, int(np.argmin(np.abs(ys - r["value"])))
            else:
                ix, iy = int(np.argmin(np.abs(xs - r["value"]))), io
            rows.append({**r, "ix": ix, "iy": iy})
        return len(res["records"])

    try:
        parallel.run_streaming(ex, sweep_task, iter(payloads), on_result, total=total, progress=progress,
                               desc="regions", unit="sim")
    finally:
        if own:
            ex.close()
    rows.sort(key=lambda r: (r["iy"], r["ix"], r["source"]))
    recs = {c: np.array([r[c] for r in rows], dtype=np.int64) for c in _COLS_INT if c != "attractor"}
    for c in _COLS_STR:
        recs[c] = np.array([str(r[c]) for r in rows], dtype=object)
    recs["headline"] = hq.object_array([dict(r["headline"]) for r in rows])
    units = hq.merge_units(r.get("units") for r in rows)
    names = hq.quantity_names(prob, recs["headline"])
    recs["z"] = np.array([r["z"] for r in rows], float).reshape(len(rows), prob.system.n)
    recs["attractor"] = np.full(len(rows), -1, dtype=np.int64)
    mask = np.asarray(prob.system.periodic_mask, bool)
    for iy in range(ny):
        for ix in range(nx):
            idx = np.nonzero((recs["ix"] == ix) & (recs["iy"] == iy))[0]
            if idx.size:
                recs["attractor"][idx] = _label_sample(recs, idx, float(xs[ix]), base("x", ys[iy]), job, mask)
    atts, n_unres = _attractor_lists(recs, nx, ny)
    qx, qy = (prob.system.parameter(n) for n in (job.x, job.y))
    return RegionResult(job.x, job.y, {job.x: (qx.unit, qx.shown_unit), job.y: (qy.unit, qy.shown_unit)}, xs, ys,
                        recs, atts, n_unres, attrs=job.attrs(), quantities=names,
                        quantity_units={n: units.get(n, "") for n in names}, problem=prob)



# --------------------------------------------------------------------------
# HDF5
# --------------------------------------------------------------------------
def write_regions(path, result: RegionResult, classes=None):
    """Store ``result`` in ``/regions/<x>_<y>`` of ``path`` (replacing an older sampling), with
    ``classes`` (dict classifier -> (codes, names)) in ``classes/``."""
    import h5py

    from ..io.hdf5 import str_array

    path = Path(path)
    try:
        f = h5py.File(path, "a")
    except OSError as exc:
        raise InputError(f"cannot write the regions into {path} ({exc}); give another file with --regions-file") from None
    with f:
        root = f.require_group("regions")
        name = _group_name(result.x, result.y)
        if name in root:
            del root[name]
        g = root.create_group(name)
        for k, v in result.attrs.items():
            g.attrs[k] = v
        gg = g.create_group("grid")
        gg.create_dataset("x", data=result.xs)
        gg.create_dataset("y", data=result.ys)
        rg = g.create_group("records")
        r = result.records
        for c in _COLS_INT:
            rg.create_dataset(c, data=np.asarray(r[c], np.int64))
        for c in _COLS_STR:
            rg.create_dataset(c, data=str_array([hq.encode(v) if c == "headline" else v for v in r[c]]))
        rg.create_dataset("z", data=np.asarray(r["z"], float))
        hq.write_columns(rg.create_group("quantities"), r["headline"], result.quantities, result.quantity_units)
        g.create_dataset("n_attractors", data=result.n_attractors)
        g.create_dataset("n_unresolved", data=result.n_unresolved)
        _store_classes(g.create_group("classes"), classes or {})
        g.attrs["complete"] = True
    result.path = path
    return path


def add_classes(path, result: RegionResult, classes):
    """Store class arrays next to an existing sampling (replacing older ones of those names)."""
    import h5py

    with h5py.File(path, "a") as f:
        g = f["regions"][_group_name(result.x, result.y)]
        _store_classes(g.require_group("classes"), classes)


def _store_classes(cg, classes):
    """``classes``: classifier name -> (codes, names[, info dict stored as attributes])."""
    for cname, item in classes.items():
        codes, names = item[0], item[1]
        if cname in cg:
            del cg[cname]
        ds = cg.create_dataset(cname, data=np.asarray(codes, np.int64))
        ds.attrs["names"] = json.dumps(list(names))
        for k, v in (item[2] if len(item) > 2 else {}).items():
            ds.attrs[k] = "" if v is None else v


def read_regions(path, x, y, *, expect: dict | None = None, problem=None):
    """The stored sampling of the plane (x, y) in ``path``, or None if there is none, it is
    incomplete, or its attributes differ from ``expect`` (a job's :meth:`RegionJob.attrs`)."""
    import h5py

    path = Path(path)
    if not path.is_file():
        return None
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise InputError(f"{path}: not a readable HDF5 file ({exc})") from None
    with f:
        name = _group_name(x, y)
        if "regions" not in f or name not in f["regions"]:
            return None
        g = f["regions"][name]
        attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in g.attrs.items()}
        if not attrs.get("complete", False):
            return None
        if expect is not None:
            for k, v in expect.items():
                if k in ("problem", "problem_name"):
                    continue
                if str(attrs.get(k)) != str(v):
                    return None
        xs, ys = g["grid"]["x"][()], g["grid"]["y"][()]
        rg = g["records"]
        if "headline" not in rg or "quantities" not in rg:
            return None  # written by an older hybridcont: sample again
        recs = {c: rg[c][()] for c in _COLS_INT + ("z",)}
        for c in _COLS_STR:
            recs[c] = np.array([v.decode() if isinstance(v, bytes) else str(v) for v in rg[c][()]], dtype=object)
        recs["headline"] = hq.object_array([hq.decode(v) for v in recs["headline"]])
        names, qunits = hq.read_names(rg["quantities"])
    units = {k: tuple(v) for k, v in json.loads(attrs["units"]).items()}
    atts, n_unres = _attractor_lists(recs, xs.size, ys.size)
    return RegionResult(attrs["x"], attrs["y"], units, xs, ys, recs, atts, n_unres, attrs=attrs, path=path,
                        quantities=names, quantity_units=qunits, problem=problem)


# --------------------------------------------------------------------------
# jobs from continuation files
# --------------------------------------------------------------------------
def _curve_xy(br, x, y):
    """Display-unit arrays of the parameters x and y along a branch (None if it lacks one)."""
    pts = br["points"]
    par = br["attrs"].get("parameter")

    def col(nm):
        if nm == par:
            return np.asarray(pts["param"], float)
        return np.asarray(pts[nm], float) if nm in pts else None

    return col(x), col(y)


def plane_of(branches, x=None, y=None):
    """The plane's parameters: ``x`` defaults to the branches' continuation parameter, ``y`` to
    their first extra parameter (two-parameter runs record it)."""
    br = branches[0]
    par = br["attrs"].get("parameter")
    x = x or par
    if y is None:
        extra = br["attrs"].get("extra_parameters", "[]")
        try:
            extra = json.loads(extra) if isinstance(extra, str) else list(extra)
        except ValueError:
            extra = []
        cands = [e for e in extra if e != x] + ([par] if par != x else [])
        if not cands:
            raise InputError(f"branch {br['name']} is a one-parameter run; give the plane's second parameter with --y")
        y = cands[0]
    return x, y


def job_from_branches(path, *, x=None, y=None, branch=None, grid=(12, 12), xrange=None, yrange=None, initial=None,
                      chains=("x", "y"), settings=None, pad=0.1):
    """A :class:`RegionJob` over the window of the curves of a continuation file.

    ``xrange``/``yrange``: (min, max), numbers in the display unit or strings with units (default: the curves' extent padded by
    ``pad`` of its span each side, within the parameters' bounds).  The problem and the other
    parameters are those stored with the first branch.  Returns (job, branches)."""
    from ..io.hdf5 import read_branches
    from ..model.problem import load_problem
    from ..model.units import to_si

    brs = read_branches(path, branch)
    x, y = plane_of(brs, x, y)
    attrs = brs[0]["attrs"]
    ppath = attrs.get("problem_path")
    if not ppath:
        raise InputError(f"{path}: branch {brs[0]['name']} does not record its problem folder")
    options = {}
    run_text = attrs.get("run", "")
    if run_text:
        try:
            import tomllib

            options = dict(tomllib.loads(run_text).get("options", {}))
        except Exception:
            options = {}
    prob = load_problem(ppath, **options)
    values = json.loads(attrs["parameters"]) if isinstance(attrs.get("parameters"), str) else dict(attrs["parameters"])
    values = {k: float(v) for k, v in values.items()}
    curves = [c for c in (_curve_xy(b, x, y) for b in brs) if c[0] is not None and c[1] is not None and c[0].size]
    if not curves and (xrange is None or yrange is None):
        raise InputError(f"{path}: no branch records both {x} and {y}; give --xrange and --yrange")

    def window(i, given, name):
        q = prob.system.parameter(name)
        if given is not None:
            from ..model.units import from_si, parse_quantity

            lo, hi = (from_si(parse_quantity(str(v), q.unit, name=f"range of {name}", display_unit=q.shown_unit),
                              q.shown_unit) for v in given)
        else:
            v = np.concatenate([c[i] for c in curves])
            v = v[np.isfinite(v)]
            lo, hi = float(v.min()), float(v.max())
            span = (hi - lo) or max(abs(hi), 1.0) * 0.1
            lo, hi = lo - pad * span, hi + pad * span
            blo, bhi = q.bounds if q.bounds is not None else (None, None)
            f = to_si(1.0, q.shown_unit)
            eps = 1e-9 * (hi - lo)
            if blo is not None:
                lo = max(lo, blo / f + eps)
            if bhi is not None:
                hi = min(hi, bhi / f - eps)
        if not hi > lo:
            raise InputError(f"the window of {name} is empty ({lo:g} .. {hi:g})")
        return lo, hi

    (xlo, xhi), (ylo, yhi) = window(0, xrange, x), window(1, yrange, y)
    nx, ny = grid
    qx, qy = prob.system.parameter(x), prob.system.parameter(y)
    xs = np.array([to_si(v, qx.shown_unit) for v in np.linspace(xlo, xhi, nx)])
    ys = np.array([to_si(v, qy.shown_unit) for v in np.linspace(ylo, yhi, ny)])
    job = RegionJob(prob, values, x, y, xs, ys, initial=list(initial) if initial else [{}], chains=chains,
                    settings=settings)
    return job, brs


# --------------------------------------------------------------------------
# plot
# --------------------------------------------------------------------------
_UNRESOLVED_COLOR = "#636363"
_CURVE_COLORS = ["k", "tab:blue", "tab:red", "tab:purple", "tab:brown", "tab:cyan"]
_EXTRA_COLORS = ["#e7ba52", "#8ca252", "#bd9e39", "#ad494a", "#a55194"]


def _edges(v):
    v = np.asarray(v, float)
    mid = 0.5 * (v[1:] + v[:-1])
    return np.concatenate([[v[0] - (mid[0] - v[0])], mid, [v[-1] + (v[-1] - mid[-1])]])


def plot_regions(result: RegionResult, classifications, png, *, branches=(), title=None):
    """One panel per classifier: samples shaded by class, one label per connected region, the
    curves on top (stable solid, unstable dashed, special points marked).

    ``classifications``: dict classifier -> (codes, names[, info]); a classifier's colours follow
    its class order (:class:`SignClassifier`: positive green, negative red, zero grey, ...).
    Returns (path, regions per classifier)."""
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    from ..plot.figures import draw_branch, new_figure, save_figure

    items = list(classifications.items())
    fig, axes = new_figure(1, len(items), figsize=(7.2 * len(items), 5.6), squeeze=False)
    xd, yd = result.display("x"), result.display("y")
    xu, yu = result.units[result.x][1], result.units[result.y][1]
    out = {}
    for ax, (cname, item) in zip(axes[0], items):
        codes, names = item[0], item[1]
        info = item[2] if len(item) > 2 else {}
        try:
            fn = classifier_for(cname, result.problem, result.quantities)
        except InputError:
            fn = None
        palette = list(fn.colors) if fn is not None else []
        allnames = [UNRESOLVED] + list(names)
        cols = [_UNRESOLVED_COLOR] + [palette[i] if i < len(palette) else _EXTRA_COLORS[i % len(_EXTRA_COLORS)]
                                      for i in range(len(names))]
        cmap = ListedColormap(cols)
        ax.pcolormesh(_edges(xd), _edges(yd), codes + 1, cmap=cmap, vmin=-0.5, vmax=len(allnames) - 0.5, alpha=0.45,
                      shading="flat", zorder=0)
        XX, YY = np.meshgrid(xd, yd)
        ax.scatter(XX.ravel(), YY.ravel(), c=[cols[c + 1] for c in codes.ravel()], s=10, edgecolors="k",
                   linewidths=0.3, zorder=1)
        for bi, br in enumerate(branches):
            try:
                draw_branch(ax, br, result.x, result.y, color=_CURVE_COLORS[bi % len(_CURVE_COLORS)],
                            name=br["name"])
            except InputError:
                continue
        regions = region_labels(result, codes, names)
        for r in regions:
            ax.annotate(r["class"], r["label_at"], ha="center", va="center", fontsize=8, zorder=5,
                        bbox={"boxstyle": "round,pad=0.2", "fc": "white", "ec": "0.5", "alpha": 0.8})
        present = sorted(set(codes.ravel().tolist()))
        curves, _ = ax.get_legend_handles_labels()
        handles = [Patch(color=cols[c + 1], alpha=0.6, label=allnames[c + 1]) for c in present] + curves
        handles += [ax.plot([], [], "k-", label="stable")[0], ax.plot([], [], "k--", label="unstable")[0]]
        ax.legend(handles=handles, fontsize=7, loc="best", framealpha=0.8)
        ax.set_xlim(_edges(xd)[0], _edges(xd)[-1])
        ax.set_ylim(_edges(yd)[0], _edges(yd)[-1])
        ax.set_xlabel(f"{result.x} [{xu}]" if xu else result.x)
        ax.set_ylabel(f"{result.y} [{yu}]" if yu else result.y)
        ax.set_title(f"{cname}: {_describe(fn, info, result)}", fontsize=9)
        out[cname] = regions
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return save_figure(fig, png), out


def _describe(fn, info, result):
    """Panel title: what the classifier looks at, with the tolerance and its unit."""
    if fn is None:
        return ""
    text = fn.description
    if info.get("quantity"):
        unit = info.get("unit") or ""
        text += f", tolerance {info.get('tol', 0):.3g}" + (f" {unit}" if unit else "")
    return text


def classes_for(result: RegionResult, classifiers, *, tol=None, problem=None) -> dict:
    """classifier -> (codes, names, info) for each of ``classifiers``; info (stored with the classes
    and in the summary): for sign classifiers ``quantity``, ``unit`` and the ``tol`` used."""
    out = {}
    for c in classifiers:
        fn = classifier_for(c, problem if problem is not None else result.problem, result.quantities)
        codes, names = classify(result, c, tol=tol, problem=problem)
        info = {}
        if isinstance(fn, SignClassifier):
            info = {"quantity": fn.quantity, "unit": result.quantity_units.get(fn.quantity, ""),
                    "tol": fn.resolve_tol(result, tol)}
        out[c] = (codes, names, info)
    return out


def summary(result: RegionResult, classifications, regions=None):
    """JSON-ready summary: grid, window, per classifier the share of each class and the regions."""
    xd, yd = result.display("x"), result.display("y")
    out = {"x": result.x, "y": result.y, "units": {k: v[1] for k, v in result.units.items()},
           "grid": [int(xd.size), int(yd.size)], "window": {result.x: [float(xd[0]), float(xd[-1])],
                                                            result.y: [float(yd[0]), float(yd[-1])]},
           "simulations": int(len(result.records.get("ix", []))),
           "unresolved_samples": int(np.sum((result.n_attractors == 0))),
           "samples_with_unresolved_runs": int(np.sum(result.n_unresolved > 0)),
           "max_attractors": int(result.n_attractors.max()) if result.n_attractors.size else 0,
           "stored_in": str(result.path) if result.path else None, "classifiers": {}}
    out["quantities"] = list(result.quantities)
    out["quantity_units"] = {n: result.quantity_units.get(n, "") for n in result.quantities}
    for cname, item in classifications.items():
        codes, names = item[0], item[1]
        n = codes.size
        shares = {UNRESOLVED if c < 0 else names[c]: float(np.sum(codes == c)) / n
                  for c in sorted(set(codes.ravel().tolist()))}
        regs = (regions or {}).get(cname) or region_labels(result, codes, names)
        out["classifiers"][cname] = {"shares": shares, "regions": regs, **(item[2] if len(item) > 2 else {})}
    return hq.json_safe(out)


# --------------------------------------------------------------------------
# one call: sample (or reuse the stored sampling), classify, plot
# --------------------------------------------------------------------------
def regions_for_file(path, classifiers, png, *, x=None, y=None, branch=None, grid=(12, 12), xrange=None, yrange=None,
                     initial=None, chains=("x", "y"), settings=None, store=None, recompute=False, executor=None,
                     progress=True, vtol=None, title=None, log=None):
    """Regions of the plane of a two-parameter continuation file ``path``, drawn to ``png``.

    The sampling is read from ``store`` (default: ``path``) if one of the same job is there
    (unless ``recompute``), else computed and stored.  ``vtol``: the tolerance of sign
    classifiers, in their quantity's unit (default: declared, else automatic; see the module
    docstring).  Returns the summary (see :func:`summary`) with ``plot``, ``recomputed`` and
    ``seconds``."""
    import time

    classifiers = list(classifiers)
    if not classifiers:
        raise InputError("give at least one region classifier")
    if vtol is not None and (isinstance(vtol, bool) or not (isinstance(vtol, (int, float)) and math.isfinite(vtol)
                                                         and vtol >= 0)):
        raise InputError(f"the sign tolerance (vtol) must be a non-negative number (got {vtol!r})")
    job, brs = job_from_branches(path, x=x, y=y, branch=branch, grid=grid, xrange=xrange, yrange=yrange,
                                 initial=initial, chains=chains, settings=settings)
    for c in classifiers:  # before any simulation
        classifier_for(c, job.problem)
    store = Path(store) if store else Path(path)
    t0 = time.perf_counter()
    res = None if recompute else read_regions(store, job.x, job.y, expect=job.attrs(), problem=job.problem)
    fresh = res is None
    if fresh:
        if log:
            log(f"regions: simulating {job.xs.size} x {job.ys.size} samples of ({job.x}, {job.y}), "
                f"{len(job.initial)} initial condition(s), chains along {', '.join(job.chains) or 'none'}")
        res = compute_regions(job, executor=executor, progress=progress)
    elif log:
        log(f"regions: using the sampling stored in {store}")
    classes = classes_for(res, classifiers, tol=vtol)
    if fresh:
        write_regions(store, res, classes)
    else:
        add_classes(store, res, classes)
    res.path = store
    who = ", ".join(f"{k} = {_show(job.problem, k, v)}" for k, v in job.values.items()
                    if k in job.problem.title_parameters() and k not in (job.x, job.y))
    title = title or f"{job.problem.name}: regions in ({job.x}, {job.y})" + (f" at {who}" if who else "")
    png, regs = plot_regions(res, classes, png, branches=brs, title=title)
    out = summary(res, classes, regs)
    out.update(plot=str(png), recomputed=fresh, seconds=time.perf_counter() - t0)
    return out


def _show(problem, name, value):
    from ..model.units import from_si

    q = problem.system.parameter(name)
    return f"{from_si(value, q.shown_unit):.6g} {q.shown_unit}".strip()
