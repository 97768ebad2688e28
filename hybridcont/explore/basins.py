"""Basins of attraction on a grid of initial conditions.

A grid over two of the problem's initial coordinates (the capsule: ``Xr`` and
``Vr``, the other coordinates fixed - capsule at rest at the drive's
switch-on) is simulated point by point to its attractor.

**Batch kernel.**  :func:`classify_points` advances a whole chunk of initial
conditions in one compiled call (:func:`_classify_kernel`); the numeric mode
tables of the parameter vector are built once and shared by every point (and
shipped to workers as plain arrays, so workers need neither CasADi nor the
problem file).  The kernel takes every mode the simulator compiles: exact flows
of affine fields, extended by oscillator states for sinusoidal forcing
(``cos x3`` of a phase state), guards linear or curved, general fields by Taylor
series, resets affine or compiled (:mod:`hybridcont.simulation.kernels`); a grid
point enters it as the kernels' extended state ``(z, oscillator states, 1)``.
Each point is advanced one forcing period at a time with the simulator's own
event loop (:func:`hybridcont.simulation.kernels.run_kernel`), so its trajectory
is the one :func:`hybridcont.simulation.simulator.simulate` computes.  After ``settle`` periods every
Poincare sample is compared with the orbit points of the attractors known so
far (relative max-norm over the periodic states, ``tol``); ``confirm``
consecutive samples within tolerance, following the orbit's own order,
recognise the attractor and stop the point.  Otherwise, after
``min_periods``, the period-``k`` test of the simulator (``steady_tol``,
``k <= max_period``) finds a *new* attractor.  A point that neither is
recognised nor settles within ``max_periods`` is *unresolved* (long
transients, a period above ``max_period``, chaos); a point whose run ends in
Zeno behaviour is *failed*.

**DOP853 fallback.**  A system with a mode the kernels cannot take (an operation
without a Taylor rule, e.g. ``erfinv``; the simulator integrates such modes with
scipy's DOP853) is classified point by point through ``simulate``, one forcing
period per call, with the same recognition and period tests
(:func:`_classify_simulated`); its chunks are small (a few points per task, for
progress and interruption) and workers rebuild the problem from its folder.

**Identification and merging.**  A new attractor is re-simulated (with
segments) from the point's final state to its :class:`SteadyState`; it is
the same as a known attractor when the period ``k``, the cyclic mode
sequence, the problem's headline quantities (its ``summary_keys``, e.g. the
capsule's ``Vavg`` and ``Tc``; :mod:`hybridcont.explore.quantities`) and the
orbit points (up to a cyclic shift) agree within ``merge_tol``.  At the end
attractors get canonical numbers (sorted by the first headline quantity
descending, then ``k``, the other headline quantities, the orbit point), so
the result does not depend on the order in which the grid was visited.

**Files.**  Results stream into HDF5 (:mod:`hybridcont.io.hdf5`), one chunk at a
time; a job interrupted at any moment resumes with ``resume=True`` and gives
the same result as one run.  Layout (group ``/basins``)::

    /basins                 attrs: problem, parameters (JSON, SI), settings (JSON),
                                   x_name, y_name, fixed (JSON), complete, version
    /basins/grid/x, y       grid values (SI; attrs name, unit, display_unit)
    /basins/progress/{index, raw, periods, status}
                            one row per finished point: flat index iy*nx+ix, raw
                            attractor id (discovery order), periods simulated, status
    /basins/raw/{k, points, z_seed, mode_seed, summary}
                            attractors in discovery order (points padded with NaN)
    /basins/attractor_index (ny, nx) canonical attractor number per point,
                            -1 unresolved, -2 failed (written when complete)
    /basins/periods         (ny, nx) periods simulated per point
    /basins/attractors/{id, raw_id, k, share, description, mode_sequence,
                        z_seed, mode_seed, points, summary}
                            summary: the orbit summary (JSON) of each attractor
    /basins/attractors/quantities/<name>
                            each headline quantity (float, NaN where absent; attr unit, as
                            the summary reports it); group attrs names (JSON list, in
                            order), units (JSON)
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from numba import njit

from ..errors import InputError
from ..simulation import kernels as fk
from . import quantities as hq

__all__ = ["BasinSettings", "GridAxis", "BasinJob", "Attractor", "BasinResult", "AttractorSeed",
           "grid_states", "infer_modes", "numeric_tables", "classify_points", "AttractorRegistry",
           "compute_basins", "read_basins", "plot_basins", "attractor_seed", "load_basin_run",
           "UNRESOLVED", "FAILED", "same_cycle", "problem_from_run", "open_run"]

UNRESOLVED = -1
FAILED = -2

# point status codes (kernel output)
PS_KNOWN, PS_NEW, PS_BUDGET, PS_ZENO = 0, 1, 2, 3
_STATUS_NAMES = {PS_KNOWN: "recognised", PS_NEW: "new attractor", PS_BUDGET: "unresolved",
                 PS_ZENO: "failed (Zeno, or more steps/events in a period than the bound)"}


# --------------------------------------------------------------------------
# settings and job description
# --------------------------------------------------------------------------
@dataclass(frozen=True, kw_only=True)
class BasinSettings:
    """Per-point budget and tolerances of a basin computation.

    ``max_periods``: forcing periods simulated at most per point; ``tol``:
    recognition tolerance (relative max-norm at Poincare samples) against
    known attractors' orbit points, checked after ``settle`` periods and
    required for ``confirm`` consecutive samples; ``steady_tol``,
    ``max_period``, ``min_periods``: period detection of new attractors;
    ``merge_tol``: orbit points of two attractors that are the same;
    ``chunk``: points per task; ``seed_points``: a strided subset of the grid
    computed first (serially) to discover the attractors before the rest is
    farmed out."""

    max_periods: int = 300
    tol: float = 1e-3
    settle: int = 2
    confirm: int = 2
    steady_tol: float = 1e-9
    max_period: int = 8
    min_periods: int = 10
    merge_tol: float = 1e-6
    chunk: int = 500
    seed_points: int = 200

    def __post_init__(self):
        for name in ("max_periods", "confirm", "max_period", "min_periods", "chunk"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
                raise InputError(f"basin setting {name} must be an integer of at least 1 (got {v!r})")
        for name in ("settle", "seed_points"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 0:
                raise InputError(f"basin setting {name} must be a non-negative integer (got {v!r})")
        for name in ("tol", "steady_tol", "merge_tol"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (v > 0 and math.isfinite(v)):
                raise InputError(f"basin setting {name} must be a positive number (got {v!r})")

    @classmethod
    def from_dict(cls, d, where="settings"):
        known = {f for f in cls.__dataclass_fields__}
        bad = [k for k in d if k not in known]
        if bad:
            raise InputError(f"{where}: unknown setting(s) {', '.join(bad)}; known: {', '.join(sorted(known))}")
        return cls(**d)


@dataclass
class GridAxis:
    """One grid coordinate: ``name`` (an initial coordinate of the problem), SI ``values``."""

    name: str
    values: np.ndarray
    unit: str = ""  # SI unit
    display_unit: str = ""

    @classmethod
    def linspace(cls, problem, name, lo, hi, n):
        from ..model.units import parse_quantity

        if name not in problem.initial_coordinates:
            raise InputError(f"grid coordinate '{name}' is not an initial coordinate of problem {problem.name}; "
                             f"use one of {', '.join(problem.initial_coordinates)}")
        c = problem.coordinates[name]
        a = parse_quantity(lo, c.unit, name=f"{name} min", display_unit=c.shown_unit)
        b = parse_quantity(hi, c.unit, name=f"{name} max", display_unit=c.shown_unit)
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise InputError(f"grid coordinate {name}: n must be a positive integer (got {n!r})")
        if n > 1 and not b > a:
            raise InputError(f"grid coordinate {name}: max must be above min")
        return cls(name, np.linspace(a, b, int(n)), c.unit, c.shown_unit)


@dataclass
class BasinJob:
    """A basin computation: problem, SI parameter values, two grid axes, fixed coordinates."""

    problem: object
    values: dict
    x: GridAxis
    y: GridAxis
    fixed: dict = field(default_factory=dict)
    settings: BasinSettings = field(default_factory=BasinSettings)

    def __post_init__(self):
        if self.x.name == self.y.name:
            raise InputError(f"the two grid coordinates must differ (both are {self.x.name})")
        for k in self.fixed:
            if k in (self.x.name, self.y.name):
                raise InputError(f"coordinate {k} is a grid coordinate and cannot also be fixed")

    @property
    def pvec(self):
        return self.problem.pvec(self.values)

    @property
    def shape(self):
        return (len(self.y.values), len(self.x.values))

    @property
    def n_points(self):
        return len(self.x.values) * len(self.y.values)


@dataclass
class Attractor:
    """An attractor found on the grid (canonical number ``id``)."""

    id: int
    k: int
    points: np.ndarray  # (k, n) Poincare samples of the orbit
    z_seed: np.ndarray  # a state on the orbit (at a Poincare sample, after immediate transitions)
    mode_seed: str
    summary: dict
    share: float = 0.0
    raw_id: int = -1
    headline: dict = field(default_factory=dict)  # headline quantity -> value (NaN where absent)
    units: dict = field(default_factory=dict)  # headline quantity -> unit

    def quantity(self, name):
        """Headline quantity ``name`` of the attractor (NaN where its summary lacks it)."""
        return float(self.headline.get(name, math.nan))

    @property
    def description(self):
        """The problem's description of the orbit; without one, its period and mode sequence
        (two attractors of a problem without an orbit summary are told apart in legends)."""
        d = self.summary.get("description")
        if d is not None:
            return str(d)
        seq = self.mode_sequence
        what = (" > ".join(seq) if len(seq) <= 6 else f"{len(seq)} mode visits") if seq else ""
        return f"period-{self.k} orbit" + (f" ({what})" if what else "")

    @property
    def mode_sequence(self):
        return list(self.summary.get("mode_sequence", []))

    def label(self):
        parts = [f"A{self.id}: {self.description}"]
        parts += [f"{n} = {v:.4g}" + (f" {self.units[n]}" if self.units.get(n) else "")
                  for n, v in self.headline.items() if math.isfinite(v)]
        if self.k > 1:
            parts.append(f"period {self.k}")
        return ", ".join(parts)


@dataclass
class BasinResult:
    x: GridAxis
    y: GridAxis
    labels: np.ndarray  # (ny, nx): attractor id, UNRESOLVED, FAILED
    periods: np.ndarray  # (ny, nx)
    attractors: list
    values: dict
    settings: BasinSettings
    fixed: dict = field(default_factory=dict)
    problem_path: str = ""
    path: Path | None = None
    quantities: list = field(default_factory=list)  # names of the headline quantities, in order
    units: dict = field(default_factory=dict)

    def shares(self):
        """Share of the grid per attractor id and for 'unresolved' / 'failed'."""
        n = self.labels.size
        out = {a.id: float(np.sum(self.labels == a.id)) / n for a in self.attractors}
        out["unresolved"] = float(np.sum(self.labels == UNRESOLVED)) / n
        out["failed"] = float(np.sum(self.labels == FAILED)) / n
        return out

    def summary(self):
        sh = self.shares()
        return hq.json_safe({
            "grid": {"x": self.x.name, "nx": len(self.x.values), "y": self.y.name, "ny": len(self.y.values)},
            "n_points": int(self.labels.size),
            "quantities": list(self.quantities),
            "units": {n: self.units.get(n, "") for n in self.quantities},
            "attractors": [{"id": a.id, "k": a.k, "quantities": {n: a.quantity(n) for n in self.quantities},
                            "description": a.description, "mode_sequence": a.mode_sequence, "share": sh[a.id]}
                           for a in self.attractors],
            "unresolved_share": sh["unresolved"],
            "failed_share": sh["failed"],
            "mean_periods": float(np.mean(self.periods)) if self.periods.size else 0.0,
        })


# --------------------------------------------------------------------------
# grid states and initial modes
# --------------------------------------------------------------------------
def grid_states(job: BasinJob, tables=None):
    """States of every grid point (N x n, flat index iy*nx + ix) and their initial mode numbers
    (``tables``: the job's :func:`numeric_tables`, built when not given)."""
    prob = job.problem
    pv = job.pvec
    base = dict(job.fixed)
    nm_x, nm_y = job.x.name, job.y.name
    z00 = prob.initial_state({**base, nm_x: 0.0, nm_y: 0.0}, pv)
    zx = prob.initial_state({**base, nm_x: 1.0, nm_y: 0.0}, pv) - z00
    zy = prob.initial_state({**base, nm_x: 0.0, nm_y: 1.0}, pv) - z00  # initial_state is affine
    X, Y = np.meshgrid(job.x.values, job.y.values)  # (ny, nx)
    Z = z00[None, :] + X.reshape(-1, 1) * zx[None, :] + Y.reshape(-1, 1) * zy[None, :]
    Q = infer_modes(prob.system, Z, pv, tables=tables)
    return Z, Q


def infer_modes(system, Z, pvec, *, tol: float = 1e-12, tables=None):
    """Vectorised :meth:`HybridSystem.infer_mode`: mode number (index into ``system.mode_names``)
    of every row of ``Z``.  Guards of the compiled modes (of every kind: linear, curved, general
    fields) are checked with the simulator's compiled ``firing_any`` test on the numeric mode
    tables, guards of modes on the DOP853 fallback with :meth:`HybridSystem.firing_exit`, affine
    domain conditions with one matrix product; rows whose mode is not unique fall back to
    ``infer_mode`` (which raises its InputError)."""
    import casadi as ca

    Z = np.ascontiguousarray(np.atleast_2d(np.asarray(Z, float)))
    N = len(Z)
    names = system.mode_names
    pvec = np.asarray(pvec, float)
    tab = tables if tables is not None else numeric_tables(system, pvec)
    ok = np.empty((len(names), N), dtype=np.bool_)
    _no_exit_fires(Z, tab["EX"], tab["SR"], tab["n_ext"], float(tol), ok)
    for qi, nm in enumerate(names):
        if tab["SR"][0][qi] < 0:  # a mode on the DOP853 fallback: its guards through CasADi
            ok[qi] = [system.firing_exit(nm, z, pvec, tol=tol) is None for z in Z]
        md = system.modes[nm]
        for exprs, eq in ((md.domain, False), (md.domain_eq, True)):
            if not exprs:
                continue
            e = ca.vertcat(*exprs)
            J = ca.jacobian(e, system.z)
            if not ca.depends_on(J, system.z):
                e0, J0 = ca.Function("dom", [system.z, system.p], [e, J])(np.zeros(system.n), pvec)
                vals = np.array(e0).reshape(-1, 1) + np.array(J0) @ Z.T
            else:
                vals = np.array(ca.Function("dom", [system.z, system.p], [e]).map(N)(
                    Z.T, np.tile(pvec[:, None], (1, N)))).reshape(-1, N)
            ok[qi] &= np.all(np.abs(vals) <= tol * 1e3, axis=0) if eq else np.all(vals >= -tol, axis=0)
    count = ok.sum(axis=0)
    Q = np.argmax(ok, axis=0).astype(np.int64)
    for i in np.nonzero(count != 1)[0]:
        Q[i] = names.index(system.infer_mode(Z[i], pvec, tol=tol))
    return Q


@njit(cache=True, inline="always")
def _load_point(Z0, i, w, SR, SC):
    """The kernels' extended state of grid point i: (z, oscillator states, 1)."""
    n = Z0.shape[1]
    w[:] = 0.0
    for r in range(n):
        w[r] = Z0[i, r]
    w[w.shape[0] - 1] = 1.0
    fk.augment(w, SR, SC)


@njit(cache=True)
def _no_exit_fires(Z, EX, SR, n_ext, tol, out):
    """out[q, i]: no exit of compiled mode q fires at once at state Z[i] (modes on the DOP853
    fallback, kind < 0, are left True)."""
    N = Z.shape[0]
    nq = EX[0].shape[0]
    w = np.empty(n_ext + 1)
    SC = fk.scratch(EX, SR, n_ext + 1)
    dfl = np.zeros(max(1, EX[3].shape[1]), dtype=np.bool_)
    for i in range(N):
        _load_point(Z, i, w, SR, SC)
        for q in range(nq):
            out[q, i] = SR[0][q] < 0 or fk.firing_any(q, w, tol, EX, SR, dfl, SC) < 0


def numeric_tables(system, pvec, options=None):
    """The plain-array payload the batch kernel needs (mode tables built once per parameter vector).

    ``compiled`` is False when a mode's field, guard or reset uses an operation the simulator's
    compiled kernels do not know (the simulator's DOP853 fallback): the points are then
    classified through :func:`hybridcont.simulation.simulator.simulate`, a forcing period at a
    time, with the same recognition and period tests (:func:`classify_points`)."""
    from ..simulation.simulator import SimulationOptions, mode_tables

    opts = options or SimulationOptions()
    pf = system.period_function()
    if pf is None or system.poincare is None:
        raise InputError(f"system {system.name} has no forcing period / Poincare section: basins need one")
    tab = mode_tables(system, np.asarray(pvec, float), opts)
    EX, SR = tab.kernel_tables()
    return {"compiled": bool(tab.compiled), "EX": EX, "SR": SR, "n_ext": int(tab.n_ext),
            "mask": np.asarray(tab.mask, dtype=np.bool_), "pvec": np.asarray(pvec, float).copy(),
            "gtol": opts.guard_tol, "max_chain": opts.max_chain, "zeno_n": opts.zeno_events,
            "zeno_window": opts.zeno_window, "max_steps_per_period": opts.max_steps_per_period,
            "max_events_per_period": opts.max_events_per_period}


# --------------------------------------------------------------------------
# the batch kernel
# --------------------------------------------------------------------------
@njit(cache=True)
def _recognise(PZ, j, mask, AZ, AID, ANEXT, tol, prev, count):
    """Poincare sample PZ[j] against the known orbit points AZ (relative max-norm over the
    periodic states, ``tol``), following each orbit's order (ANEXT).  Returns (attractor id or
    -1, prev, count): the id once ``count`` consecutive samples matched (the caller compares
    count with ``confirm``)."""
    n = AZ.shape[1]
    scale = 1.0
    for r in range(n):
        if mask[r]:
            scale = max(scale, 1.0 + abs(PZ[j, r]))
    best = -1
    bd = np.inf
    for m in range(AZ.shape[0]):
        d = 0.0
        for r in range(n):
            if mask[r]:
                d = max(d, abs(PZ[j, r] - AZ[m, r]))
        if d < bd:
            bd = d
            best = m
    if best >= 0 and bd <= tol * scale:
        if count > 0 and ANEXT[prev] == best:
            count += 1
        else:
            count = 1
        return AID[best], best, count
    return -1, prev, 0


@njit(cache=True)
def _classify_kernel(Z0, Q0, EX, SR, mask, gtol, max_chain, zeno_n, zeno_window,
                     AZ, AID, ANEXT, tol, settle, confirm, max_periods, steady_tol, kmax, min_periods,
                     STATUS, LABEL, NPER, ZF, QF, KOUT, PLAST, i_first, max_steps_call, steps_period, events_period):
    """Classify points i_first, i_first + 1, ... until all are done or max_steps_call grid steps
    were spent (the point in progress is finished first); returns the index of the next point.
    Modes of every compiled kind (exact flows, oscillator states, curved guards, Taylor series of
    general fields; affine or compiled resets): the kernels' extended state has n_ext + 1 =
    len(mask) + 1 entries.  A point exceeding steps_period grid steps or events_period events
    in one forcing period is marked PS_ZENO (failed)."""
    N, n = Z0.shape
    nx = mask.shape[0]  # n_ext: states, then the oscillator states
    n1 = nx + 1
    cap = max_periods + max_chain + 8
    PZ = np.empty((cap, nx))
    PT_T = np.empty(cap)
    PT_SEG = np.empty(cap, dtype=np.int64)
    SEG_Q = np.empty(1, dtype=np.int64)
    SEG_T = np.empty((1, 2))
    SEG_Z0 = np.empty((1, nx))
    SEG_Z1 = np.empty((1, nx))
    SEG_X = np.empty(1, dtype=np.int64)
    w = np.empty(n1)
    SC = fk.scratch(EX, SR, n1)
    big = 1 << 62
    WORK = np.zeros(4, dtype=np.int64)
    PEND = np.empty(n1)
    steps_done = 0
    for i in range(i_first, N):
        if steps_done >= max_steps_call:
            return i
        _load_point(Z0, i, w, SR, SC)
        q = Q0[i]
        t = 0.0
        npz = 0
        nev = 0
        status = PS_BUDGET
        label = -1
        kf = 0
        prev = -1
        count = 0
        WORK[:] = 0
        while npz < max_periods:
            while True:
                st, q, t, nseg, npz_new, nev = fk.run_kernel(
                    q, w, t, np.inf, 1, npz, big, nev, EX, SR,
                    gtol, max_chain, zeno_n, zeno_window, False, steady_tol, kmax, 0, mask,
                    False, SEG_Q, SEG_T, SEG_Z0, SEG_Z1, SEG_X, PZ, PT_T, PT_SEG,
                    big, steps_period, events_period, WORK, PEND)
                steps_done += WORK[fk.WK_CALL]
                if st != fk.ST_BUDGET:
                    break
            if st != fk.ST_PERIODS:
                status = PS_ZENO
                break
            npz = npz_new
            if npz > settle:
                label, prev, count = _recognise(PZ, npz - 1, mask, AZ, AID, ANEXT, tol, prev, count)
                if label >= 0 and count >= confirm:
                    status = PS_KNOWN
                    break
            label = -1
            if npz >= min_periods:
                k, err = fk._steady_check(PZ, npz, mask, kmax, steady_tol)
                if k > 0:
                    status = PS_NEW
                    kf = k
                    break
        STATUS[i] = status
        LABEL[i] = label
        NPER[i] = npz
        for r in range(n):
            ZF[i, r] = w[r]
            PLAST[i, r] = PZ[npz - 1, r] if npz > 0 else w[r]
        QF[i] = q
        KOUT[i] = kf
    return N


def _refresh_stale_cache():
    """Numba's on-disk cache of a kernel is keyed on its own file only; these kernels call
    (and inline) the simulator's kernels and Taylor series, so a change there must invalidate
    them.  A fingerprint of those files is kept next to the cache; when it differs the cached
    kernels are flushed (recompiled once)."""
    import hashlib

    from ..simulation import series

    try:
        fp = hashlib.sha1(b"".join(Path(m.__file__).read_bytes() for m in (fk, series))).hexdigest()
        for disp in (_classify_kernel, _no_exit_fires, _recognise):
            cache = getattr(disp, "_cache", None)
            if cache is None or not getattr(cache, "cache_path", None):
                continue
            stamp = Path(cache.cache_path) / f"basins.{disp.__name__}.flowkernels-sha1"
            if not stamp.is_file() or stamp.read_text() != fp:
                cache.flush()
                stamp.write_text(fp)
    except OSError:  # read-only install: numba falls back to its own behaviour
        pass


def _known_arrays(known, n):
    """Stack the orbit points of known attractors: (points M x n, attractor id M, next index M)."""
    rows, ids, nxt = [], [], []
    for aid, pts in known:
        pts = np.atleast_2d(pts)
        k = len(pts)
        base = len(rows)
        for j in range(k):
            rows.append(pts[j])
            ids.append(aid)
            nxt.append(base + (j + 1) % k)
    if not rows:
        return np.zeros((0, n)), np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    return np.array(rows, float), np.array(ids, dtype=np.int64), np.array(nxt, dtype=np.int64)


def classify_points(tables, Z, Q, known, settings: BasinSettings, problem=None):
    """Classify points ``Z`` (initial modes ``Q``) against ``known`` attractors (a list of (id,
    orbit points k x n)).  With compiled tables (every mode in the simulator's kernels) this is
    the batch kernel: pure numerics, no CasADi, usable in any worker.  Otherwise (a mode on the
    simulator's DOP853 fallback) each point is simulated with ``simulate`` a forcing period at a
    time, through the same recognition and period tests; ``problem`` is needed then.

    Returns a dict of arrays: status, label, periods, z_final, q_final, k, p_last."""
    Z = np.ascontiguousarray(np.atleast_2d(Z), dtype=float)
    Q = np.ascontiguousarray(Q, dtype=np.int64)
    N, n = Z.shape
    AZ, AID, ANEXT = _known_arrays(known, n)
    out = {"status": np.empty(N, np.int64), "label": np.empty(N, np.int64), "periods": np.empty(N, np.int64),
           "z_final": np.empty((N, n)), "q_final": np.empty(N, np.int64), "k": np.empty(N, np.int64),
           "p_last": np.empty((N, n))}
    t = tables
    s = settings
    if not t["compiled"]:
        if problem is None:
            raise InputError("basins of a problem with modes on the DOP853 fallback need the problem "
                             "(classify_points(..., problem=...))")
        _classify_simulated(problem.system, t, Z, Q, AZ, AID, ANEXT, s, out)
        return out
    from ..simulation.simulator import CHUNK_STEPS

    i = 0
    while i < N:  # the kernel returns every CHUNK_STEPS grid steps (signals are handled in between)
        i = _classify_kernel(Z, Q, t["EX"], t["SR"], t["mask"], float(t["gtol"]), int(t["max_chain"]),
                             int(t["zeno_n"]), float(t["zeno_window"]), AZ, AID, ANEXT, float(s.tol), int(s.settle),
                             int(s.confirm), int(s.max_periods), float(s.steady_tol), int(s.max_period),
                             int(s.min_periods), out["status"], out["label"], out["periods"], out["z_final"],
                             out["q_final"], out["k"], out["p_last"], i, CHUNK_STEPS, int(t["max_steps_per_period"]),
                             int(t["max_events_per_period"]))
    return out


def _classify_simulated(system, tables, Z, Q, AZ, AID, ANEXT, s: BasinSettings, out):
    """:func:`_classify_kernel` for systems the kernels cannot take whole: every point is
    advanced one forcing period per :func:`simulate` call (its DOP853 fallback for those modes),
    with the kernel's recognition (:func:`_recognise`) and period test."""
    from ..errors import HybridContError
    from ..simulation.simulator import SimulationOptions, simulate

    names = system.mode_names
    pv = tables["pvec"]
    mask = np.ascontiguousarray(tables["mask"][: system.n])
    opts = SimulationOptions(record=False)
    PZ = np.empty((s.max_periods, system.n))
    for i in range(len(Z)):
        z, mode, t = Z[i].copy(), names[int(Q[i])], 0.0
        npz, status, label, kf, prev, count = 0, PS_BUDGET, -1, 0, -1, 0
        while npz < s.max_periods:
            try:
                r = simulate(system, pv, z, periods=1, mode0=mode, t0=t, options=opts)
            except HybridContError:  # Zeno, the step or event bound, a state that blew up
                status = PS_ZENO
                break
            if len(r.poincare_t) != 1:
                status = PS_ZENO
                break
            PZ[npz] = r.poincare_z[-1]
            npz += 1
            z, mode, t = np.asarray(r.z_final, float), r.mode_final, float(r.t_final)
            if npz > s.settle:
                label, prev, count = _recognise(PZ, npz - 1, mask, AZ, AID, ANEXT, float(s.tol), prev, count)
                if label >= 0 and count >= s.confirm:
                    status = PS_KNOWN
                    break
            label = -1
            if npz >= s.min_periods:
                k, _ = fk._steady_check(PZ, npz, mask, int(s.max_period), float(s.steady_tol))
                if k > 0:
                    status, kf = PS_NEW, int(k)
                    break
        out["status"][i], out["label"][i], out["periods"][i], out["k"][i] = status, label, npz, kf
        out["z_final"][i] = z
        out["q_final"][i] = names.index(mode)
        out["p_last"][i] = PZ[npz - 1] if npz else z


_WORKER_PROBLEMS = {}


def _worker_problem(ref):
    """The problem of a chunk classified on the DOP853 fallback: the object itself (in-process)
    or reloaded once per worker from (folder, load options)."""
    from ..model.problem import load_problem

    if not isinstance(ref, tuple):
        return ref
    path, opts = ref
    key = (path, json.dumps(opts, sort_keys=True))
    if key not in _WORKER_PROBLEMS:
        _WORKER_PROBLEMS[key] = load_problem(path, **opts)
    return _WORKER_PROBLEMS[key]


def _chunk_task(payload):
    """Worker entry point (top level, picklable): classify one chunk."""
    import os
    import time

    t0 = time.perf_counter()
    settings = BasinSettings(**payload["settings"])
    prob = _worker_problem(payload["problem"]) if payload.get("problem") is not None else None
    res = classify_points(payload["tables"], payload["Z"], payload["Q"], payload["known"], settings, problem=prob)
    res["index"] = payload["index"]
    res["elapsed"] = time.perf_counter() - t0
    res["worker"] = os.getpid()
    return res


# --------------------------------------------------------------------------
# attractor registry: identification and merging
# --------------------------------------------------------------------------
def _cyclic(seq):
    s = list(seq)
    while len(s) > 1 and s[0] == s[-1]:
        s.pop()
    return s


def same_cycle(a, b):
    """True when mode sequences ``a`` and ``b`` are the same cycle (equal up to a rotation)."""
    a, b = _cyclic(a), _cyclic(b)
    if len(a) != len(b):
        return False
    if not a:
        return True
    return any(a[r:] + a[:r] == b for r in range(len(a)))


def _rel_dist(a, b, mask):
    a = np.asarray(a)[..., mask]
    b = np.asarray(b)[..., mask]
    scale = 1.0 + np.max(np.abs(a), axis=-1)
    return np.max(np.abs(a - b), axis=-1) / scale


@dataclass
class _Raw:
    k: int
    points: np.ndarray
    z_seed: np.ndarray
    mode_seed: str
    summary: dict


class AttractorRegistry:
    """Attractors in discovery order (raw ids); identifies and merges candidates."""

    def __init__(self, problem, pvec, settings: BasinSettings):
        self.problem = problem
        self.system = problem.system
        self.pvec = np.asarray(pvec, float)
        self.settings = settings
        self.mask = np.asarray(self.system.periodic_mask, dtype=bool)
        self.items: list[_Raw] = []

    def known(self):
        return [(i, a.points) for i, a in enumerate(self.items)]

    def quick_match(self, k, p_last):
        """Raw id of a registered period-k attractor with an orbit point within merge_tol of p_last."""
        for i, a in enumerate(self.items):
            if a.k == k and np.min(_rel_dist(a.points, p_last[None, :], self.mask)) <= max(
                    self.settings.merge_tol, 10 * self.settings.steady_tol):
                return i
        return None

    def steady_from(self, z, mode, k):
        """Re-simulate from a state on (or very near) a period-k orbit to its SteadyState."""
        from ..simulation.simulator import SimulationOptions, simulate

        s = self.settings
        opts = SimulationOptions(record=True, stop_at_steady=True, steady_tol=s.steady_tol, max_period=s.max_period,
                                 min_periods=2 * k + 1)
        res = simulate(self.system, self.pvec, z, periods=max(4 * k + 2, 2 * s.max_period + 4) + 40,
                       mode0=mode, options=opts)
        if res.steady is None:
            return None, res
        return res.steady, res

    def match(self, cand: _Raw):
        s = self.settings
        for i, a in enumerate(self.items):
            if a.k != cand.k or not same_cycle(a.summary.get("mode_sequence", []), cand.summary.get("mode_sequence", [])):
                continue
            if not hq.same_quantities(hq.headline_of(self.problem, a.summary)[0],
                                      hq.headline_of(self.problem, cand.summary)[0], 1e3 * s.merge_tol):
                continue
            pts_ok = any(np.max(_rel_dist(np.roll(a.points, r, axis=0), cand.points, self.mask)) <= s.merge_tol
                         for r in range(a.k))
            if pts_ok:
                return i
        return None

    def register(self, z_final, q_final, k, p_last):
        """Raw id of the attractor reached by a point that settled (status new)."""
        i = self.quick_match(k, p_last)
        if i is not None:
            return i
        names = self.system.mode_names
        steady, res = self.steady_from(z_final, names[int(q_final)], int(k))
        if steady is None:
            return None
        kk = steady.k
        pts = res.poincare_z[-kk:].copy()
        cand = _Raw(kk, pts, np.asarray(res.z_final, float).copy(), res.mode_final,
                    _plain(self.problem.summarize(steady, self.pvec)))
        i = self.match(cand)
        if i is not None:
            return i
        self.items.append(cand)
        return len(self.items) - 1


def _plain(d):
    return json.loads(json.dumps(d, default=lambda o: o.item() if hasattr(o, "item") else str(o)))


# --------------------------------------------------------------------------
# HDF5 streaming
# --------------------------------------------------------------------------
_GROUP = "basins"
_FILE_VERSION = 2  # 2: headline quantities in attractors/quantities (1: Vavg, Tc columns)


def _job_attrs(job: BasinJob):
    prob = job.problem
    return {
        "problem": str(prob.path) if prob.path is not None else prob.name,
        "problem_name": prob.name,
        "parameters": json.dumps(job.values, sort_keys=True),
        "settings": json.dumps(asdict(job.settings), sort_keys=True),
        "x_name": job.x.name,
        "y_name": job.y.name,
        "fixed": json.dumps({k: (v if isinstance(v, str) else float(v)) for k, v in job.fixed.items()}, sort_keys=True),
        "version": _FILE_VERSION,
    }


# settings that do not change the result (only how it is scheduled)
_SCHEDULING = ("chunk", "seed_points")


def _check_resume(g, job, path):
    want = _job_attrs(job)
    for key in ("parameters", "x_name", "y_name", "fixed"):
        if str(g.attrs.get(key)) != str(want[key]):
            raise InputError(f"{path}: cannot resume, the file was written for a different job ({key} differs); "
                             f"use another --out or drop --resume")
    s_old = {k: v for k, v in json.loads(g.attrs["settings"]).items() if k not in _SCHEDULING}
    s_new = {k: v for k, v in asdict(job.settings).items() if k not in _SCHEDULING}
    if s_old != s_new:
        raise InputError(f"{path}: cannot resume, the file was written with other settings; use another --out "
                         f"or drop --resume")
    for ax, nm in ((job.x, "x"), (job.y, "y")):
        old = g["grid"][nm][()]
        if old.shape != ax.values.shape or not np.allclose(old, ax.values, rtol=1e-12, atol=0):
            raise InputError(f"{path}: cannot resume, the grid differs; use another --out or drop --resume")


def _write_raw(g, item: _Raw, kmax, n):
    from ..io.hdf5 import append_rows

    rg = g.require_group("raw")
    pts = np.full((kmax, n), np.nan)
    pts[: item.k] = item.points
    append_rows(rg, "k", [item.k], flush=False)
    append_rows(rg, "points", pts[None], flush=False)
    append_rows(rg, "z_seed", item.z_seed[None], flush=False)
    append_rows(rg, "mode_seed", [item.mode_seed], dtype=str, flush=False)
    append_rows(rg, "summary", [json.dumps(item.summary)], dtype=str, flush=True)


def _read_raw(g):
    if "raw" not in g:
        return []
    rg = g["raw"]
    out = []
    for i in range(rg["k"].shape[0]):
        k = int(rg["k"][i])
        out.append(_Raw(k, rg["points"][i][:k].copy(), rg["z_seed"][i].copy(), _s(rg["mode_seed"][i]),
                        json.loads(_s(rg["summary"][i]))))
    return out


def _s(b):
    return b.decode() if isinstance(b, bytes) else str(b)


# --------------------------------------------------------------------------
# the driver
# --------------------------------------------------------------------------
def _canonical(items, counts, problem):
    """Order raw attractors canonically (first headline quantity descending, k, the other headline
    quantities, orbit point); returns (raw ids in canonical order, quantity names, their units)."""
    found = [i for i in range(len(items)) if counts.get(i, 0) > 0]
    heads = {i: hq.headline_of(problem, items[i].summary) for i in found}
    names = hq.quantity_names(problem, [heads[i][0] for i in found])
    scales = hq.scales_of([heads[i][0] for i in found], names)
    units = hq.merge_units(heads[i][1] for i in found)

    def key(i):
        a = items[i]
        p = a.points[np.lexsort(a.points.T[::-1])][0] if len(a.points) else np.zeros(1)
        return hq.canonical_key(heads[i][0], a.k, names, scales) + (tuple(np.round(p, 6)),)

    return sorted(found, key=key), names, {n: units.get(n, "") for n in names}


def compute_basins(job: BasinJob, *, executor=None, out=None, resume: bool = False, progress: bool = True,
                   command: str | None = None) -> BasinResult:
    """Compute the basins of ``job`` (see the module docstring).

    ``executor``: a :mod:`hybridcont.explore.parallel` executor (default: a local process pool on all
    cores; ``"serial"`` for in-process).  ``out``: HDF5 file the results stream into; with
    ``resume`` an existing file of the same job continues where it stopped."""
    from . import parallel

    prob = job.problem
    system = prob.system
    s = job.settings
    pv = job.pvec
    n = system.n
    N = job.n_points
    tables = numeric_tables(system, pv)
    Z, Q = grid_states(job, tables)
    reg = AttractorRegistry(prob, pv, s)
    raw_label = np.full(N, -99, dtype=np.int64)  # -99: not done
    periods = np.zeros(N, dtype=np.int64)

    f = g = None
    if out is not None:
        from ..io.hdf5 import open_output

        out = Path(out)
        if resume and out.is_file():
            import h5py

            try:
                with h5py.File(out, "r") as fr:
                    if _GROUP not in fr:
                        raise InputError(f"{out}: holds no basin computation to resume; drop --resume")
            except OSError as exc:
                raise InputError(f"{out}: not a readable HDF5 file ({exc}); drop --resume or remove the file") from None
            f = open_output(out, problem=prob.name, command=command, mode="a")
            g = f[_GROUP]
            _check_resume(g, job, out)
            reg.items = _read_raw(g)
            if "progress" in g:
                idx = g["progress/index"][()]
                raw_label[idx] = g["progress/raw"][()]
                periods[idx] = g["progress/periods"][()]
            for name in ("attractor_index", "periods", "attractors"):
                if name in g:
                    del g[name]
            g.attrs["complete"] = False
        else:
            f = open_output(out, problem=prob.name, command=command, mode="w")
            g = f.create_group(_GROUP)
            for k, v in _job_attrs(job).items():
                g.attrs[k] = v
            g.attrs["complete"] = False
            gg = g.create_group("grid")
            for ax, nm in ((job.x, "x"), (job.y, "y")):
                ds = gg.create_dataset(nm, data=ax.values)
                ds.attrs["name"] = ax.name
                ds.attrs["unit"] = ax.unit
                ds.attrs["display_unit"] = ax.display_unit
            f.flush()
    n_written_raw = len(reg.items)

    def persist_raw():
        nonlocal n_written_raw
        if g is not None:
            while n_written_raw < len(reg.items):
                _write_raw(g, reg.items[n_written_raw], s.max_period, n)
                n_written_raw += 1

    todo = np.nonzero(raw_label == -99)[0]
    settings_d = asdict(s)

    own = executor is None or isinstance(executor, str)
    ex = parallel.make_executor(executor if isinstance(executor, str) else "process") if own else executor
    # chunk size and seed: the batch kernel takes hundreds of points per task; points simulated
    # through the DOP853 fallback are slow, so their tasks stay small (progress, interruption)
    step = s.chunk if tables["compiled"] else min(s.chunk, _FALLBACK_CHUNK)
    n_seed = s.seed_points if tables["compiled"] else min(s.seed_points, 8 * step)
    ref = None
    if not tables["compiled"]:
        ref = _problem_ref(prob)
        if ref is None and not isinstance(ex, parallel.SerialExecutor):
            if own:  # the workers could not rebuild this problem: classify in this process
                ex.close()
            ex, own = parallel.SerialExecutor(), True

    def payload(idx, local=False):
        return {"tables": tables, "Z": Z[idx], "Q": Q[idx], "known": reg.known(), "settings": settings_d,
                "index": idx, "problem": None if tables["compiled"] else (prob if local or ref is None else ref)}

    def tasks():
        rest = todo
        if n_seed and len(todo) > 2 * n_seed and not reg.items:
            # a scattered subset (a fixed pseudo-random draw: reproducible, not aligned with the rows)
            seed = np.sort(np.random.default_rng(20200505).choice(todo, n_seed, replace=False))
            for a in range(0, len(seed), step):
                yield parallel.Task(payload(seed[a:a + step], local=True), local=True)
            yield parallel.BARRIER
            rest = np.setdiff1d(todo, seed, assume_unique=True)
        for a in range(0, len(rest), step):
            yield parallel.Task(lambda a=a: payload(rest[a:a + step]))

    def on_result(res):
        idx = res["index"]
        lab = np.where(res["status"] == PS_KNOWN, res["label"], UNRESOLVED)
        lab[res["status"] == PS_ZENO] = FAILED
        for j in np.nonzero(res["status"] == PS_NEW)[0]:
            rid = reg.register(res["z_final"][j], res["q_final"][j], res["k"][j], res["p_last"][j])
            lab[j] = UNRESOLVED if rid is None else rid
        persist_raw()
        raw_label[idx] = lab
        periods[idx] = res["periods"]
        if g is not None:
            from ..io.hdf5 import append_rows

            pg = g.require_group("progress")
            append_rows(pg, "index", idx.astype(np.int64), flush=False)
            append_rows(pg, "raw", lab.astype(np.int64), flush=False)
            append_rows(pg, "periods", res["periods"].astype(np.int64), flush=False)
            append_rows(pg, "status", res["status"].astype(np.int8), flush=True)
        return len(idx)

    try:
        if len(todo):
            parallel.run_streaming(ex, _chunk_task, tasks(), on_result, total=len(todo), progress=progress,
                                   desc="basins", unit="pt")
    finally:
        if own:
            ex.close()
        if f is not None and np.any(raw_label == -99):
            f.close()
    result = _finish(job, reg.items, raw_label, periods)
    if f is not None:
        _write_final(g, result)
        f.close()
        result.path = out
    return result


_FALLBACK_CHUNK = 4  # points per task when the points are simulated through the DOP853 fallback
_RELOADABLE = ("effects", "effects_library")  # load options a worker can rebuild from the folder


def _problem_ref(prob):
    """How a worker rebuilds ``prob``: (folder, load options), or None when it cannot (a problem
    built in code, or given Effect objects rather than library names)."""
    opts = getattr(prob, "options", {}) or {}
    if prob.path is None or any(k not in _RELOADABLE and v for k, v in opts.items()):
        return None
    effects = list(opts.get("effects") or [])
    return (str(prob.path), {"effects": effects} if effects else {})


def _finish(job, items, raw_label, periods):
    counts = {i: int(np.sum(raw_label == i)) for i in range(len(items))}
    prob = job.problem
    order, names, units = _canonical(items, counts, prob)
    remap = np.full(len(items) + 3, UNRESOLVED, dtype=np.int64)
    atts = []
    for new, rid in enumerate(order):
        remap[rid] = new
        a = items[rid]
        vals = hq.headline_of(prob, a.summary)[0]
        atts.append(Attractor(new, a.k, a.points, a.z_seed, a.mode_seed, a.summary,
                              counts[rid] / raw_label.size, raw_id=rid,
                              headline={n: vals.get(n, math.nan) for n in names}, units=units))
    labels = np.where(raw_label >= 0, remap[np.clip(raw_label, 0, None)], raw_label)
    ny, nx = job.shape
    return BasinResult(job.x, job.y, labels.reshape(ny, nx), periods.reshape(ny, nx), atts, dict(job.values),
                       job.settings, dict(job.fixed), str(prob.path) if prob.path is not None else prob.name,
                       quantities=names, units=units)


def _write_final(g, result: BasinResult):
    from ..io.hdf5 import str_array

    for name in ("attractor_index", "periods", "attractors"):
        if name in g:
            del g[name]
    ds = g.create_dataset("attractor_index", data=result.labels.astype(np.int32))
    ds.attrs["meaning"] = "canonical attractor number; -1 unresolved (budget, chaos), -2 failed (Zeno)"
    g.create_dataset("periods", data=result.periods.astype(np.int32))
    ag = g.create_group("attractors")
    atts = result.attractors
    n = len(atts[0].z_seed) if atts else 0
    kmax = result.settings.max_period
    pts = np.full((len(atts), kmax, n), np.nan)
    for i, a in enumerate(atts):
        pts[i, : a.k] = a.points
    ag.create_dataset("id", data=np.array([a.id for a in atts], dtype=np.int32))
    ag.create_dataset("raw_id", data=np.array([a.raw_id for a in atts], dtype=np.int32))
    ag.create_dataset("k", data=np.array([a.k for a in atts], dtype=np.int32))
    hq.write_columns(ag.create_group("quantities"), [a.headline for a in atts], result.quantities, result.units)
    ag.create_dataset("share", data=np.array([a.share for a in atts], dtype=float))
    ag.create_dataset("description", data=str_array([a.description for a in atts]))
    ag.create_dataset("mode_sequence", data=str_array([json.dumps(a.mode_sequence) for a in atts]))
    ag.create_dataset("z_seed", data=np.array([a.z_seed for a in atts]).reshape(len(atts), n))
    ag.create_dataset("mode_seed", data=str_array([a.mode_seed for a in atts]))
    ag.create_dataset("points", data=pts)
    ag.create_dataset("summary", data=str_array([json.dumps(a.summary) for a in atts]))
    sh = result.shares()
    g.attrs["unresolved_share"] = sh["unresolved"]
    g.attrs["failed_share"] = sh["failed"]
    g.attrs["version"] = _FILE_VERSION  # a resumed older file now has this layout
    g.attrs["complete"] = True
    g.file.flush()


def read_basins(path) -> BasinResult:
    """Read a finished basin file (``/basins``) back."""

    from ..io.hdf5 import open_existing

    path = Path(path)
    with open_existing(path) as f:
        if _GROUP not in f:
            raise InputError(f"{path} holds no basin computation; was it written by 'hybridcont basins'?")
        g = f[_GROUP]
        if not g.attrs.get("complete", False) or "attractor_index" not in g:
            raise InputError(f"{path}: the basin computation is not complete; finish it with "
                             f"'hybridcont basins ... --out {path} --resume'")
        axes = []
        for nm in ("x", "y"):
            d = g["grid"][nm]
            axes.append(GridAxis(_s(d.attrs["name"]), d[()], _s(d.attrs["unit"]), _s(d.attrs["display_unit"])))
        ag = g["attractors"]
        # files of version 1 (before headline quantities) have no quantities group: none are read
        names, units = hq.read_names(ag["quantities"]) if "quantities" in ag else ([], {})
        cols = {n: ag["quantities"][n][()] for n in names}
        atts = []
        for i in range(ag["id"].shape[0]):
            k = int(ag["k"][i])
            atts.append(Attractor(int(ag["id"][i]), k, ag["points"][i][:k].copy(), ag["z_seed"][i].copy(),
                                  _s(ag["mode_seed"][i]), json.loads(_s(ag["summary"][i])), float(ag["share"][i]),
                                  int(ag["raw_id"][i]), headline={n: float(cols[n][i]) for n in names},
                                  units=units))
        settings = BasinSettings(**json.loads(g.attrs["settings"]))
        return BasinResult(axes[0], axes[1], g["attractor_index"][()].astype(np.int64), g["periods"][()].astype(np.int64),
                           atts, json.loads(g.attrs["parameters"]), settings, json.loads(g.attrs["fixed"]),
                           _s(g.attrs["problem"]), path, quantities=names, units=units)


# --------------------------------------------------------------------------
# continuation seeds
# --------------------------------------------------------------------------
@dataclass
class AttractorSeed:
    """An attractor as a continuation start: parameters, a state on the orbit at a Poincare
    sample (``z0``, mode ``mode0``) and its :class:`SteadyState` (with segments)."""

    attractor: Attractor
    values: dict
    pvec: np.ndarray
    z0: np.ndarray
    mode0: str
    steady: object
    problem: object


def attractor_seed(path, attractor: int, problem=None) -> AttractorSeed:
    """Seed for ``start = {file = PATH, attractor = K}``: attractor ``K`` of a basin file.

    The orbit is re-simulated from its stored state to rebuild the SteadyState (segments of one
    period).  ``problem`` defaults to the problem folder recorded in the file."""
    from ..model.problem import load_problem

    res = read_basins(path)
    ids = [a.id for a in res.attractors]
    if isinstance(attractor, bool) or not isinstance(attractor, (int, np.integer)) or int(attractor) not in ids:
        raise InputError(f"{path}: no attractor {attractor!r}; the file holds attractors "
                         f"{', '.join(map(str, ids)) or 'none'}")
    a = res.attractors[ids.index(int(attractor))]
    prob = problem if problem is not None else load_problem(res.problem_path)
    pv = prob.pvec(res.values)
    reg = AttractorRegistry(prob, pv, res.settings)
    steady, sim = reg.steady_from(a.z_seed, a.mode_seed, a.k)
    if steady is None:
        raise InputError(f"{path}: attractor {attractor} did not re-converge to a periodic orbit "
                         f"(was the file written with another model version?)")
    # the state at the start of the orbit's period
    return AttractorSeed(a, dict(res.values), pv, steady.z_start.copy(), _mode_at(sim, steady), steady, prob)


def _mode_at(sim, steady):
    segs = steady.segments
    for sg in segs:
        if sg.duration > 0:
            return sg.mode
    return segs[0].mode if segs else sim.mode_final


# --------------------------------------------------------------------------
# plots
# --------------------------------------------------------------------------
_COLORS = ["#4c72b0", "#dd8452", "#55a868", "#c44e52", "#8172b3", "#937860", "#da8bc3", "#8c8c8c", "#ccb974",
           "#64b5cd"]


def plot_basins(result: BasinResult, path, problem=None, *, title: str | None = None, orbits: bool = True):
    """PNG basin map (the paper's Fig. 6): each attractor's basin in its colour, unresolved points
    black, failed points white; attractors marked by their Poincare points (and, with the problem
    given, their orbits projected on the grid coordinates)."""
    from matplotlib.colors import ListedColormap

    from ..model.units import from_si
    from ..plot.figures import new_figure, save_figure

    x = from_si(result.x.values, result.x.display_unit)
    y = from_si(result.y.values, result.y.display_unit)
    na = len(result.attractors)
    cols = ["white", "black"] + [_COLORS[i % len(_COLORS)] for i in range(na)]
    cmap = ListedColormap(cols)
    fig, ax = new_figure(figsize=(9, 6.5))
    img = result.labels + 2  # -2 -> 0, -1 -> 1, id -> id + 2
    dx = (x[1] - x[0]) / 2 if len(x) > 1 else 0.5
    dy = (y[1] - y[0]) / 2 if len(y) > 1 else 0.5
    ax.imshow(img, origin="lower", cmap=cmap, vmin=-0.5, vmax=len(cols) - 0.5, interpolation="nearest",
              extent=(x[0] - dx, x[-1] + dx, y[0] - dy, y[-1] + dy), aspect="auto")
    sh = result.shares()
    pv = None
    if problem is not None:
        pv = problem.pvec(result.values)
    from matplotlib.patches import Patch

    handles = []
    for a in result.attractors:
        color = _COLORS[a.id % len(_COLORS)]
        names = [result.x.name, result.y.name]
        where = ""
        if problem is not None and not any(math.isfinite(v) for v in a.headline.values()):
            # no headline quantity tells the attractors apart: say where the orbit crosses the section
            c0 = problem.coordinate_values(a.points[:1], pv, names)
            where = ", at " + ", ".join(
                f"{nm} = {from_si(float(c0[nm][0]), ax_.display_unit):.4g}" + (f" {ax_.display_unit}" if ax_.display_unit
                                                                               else "")
                for nm, ax_ in zip(names, (result.x, result.y)))
        handles.append(Patch(color=color, label=f"{a.label()}{where} ({100 * sh[a.id]:.1f}% of grid)"))
        if problem is None:
            continue
        if orbits:
            try:
                reg = AttractorRegistry(problem, pv, result.settings)
                steady, sim = reg.steady_from(a.z_seed, a.mode_seed, a.k)
                if steady is not None:
                    tt = np.linspace(steady.t_start, steady.t_end, 400 * a.k)
                    Zs, _ = sim.sample(tt)
                    cv = problem.coordinate_values(Zs, pv, names)
                    ax.plot(from_si(cv[names[0]], result.x.display_unit), from_si(cv[names[1]], result.y.display_unit),
                            color="k", lw=2.2)
                    ax.plot(from_si(cv[names[0]], result.x.display_unit), from_si(cv[names[1]], result.y.display_unit),
                            color=color, lw=1.0)
            except Exception:  # the orbit drawing is decoration only
                pass
        cv = problem.coordinate_values(a.points, pv, names)
        ax.plot(from_si(cv[names[0]], result.x.display_unit), from_si(cv[names[1]], result.y.display_unit),
                ls="none", marker="*", ms=16, mfc=color, mec="k", mew=1.2)
        ax.annotate(f"A{a.id}", (from_si(float(cv[names[0]][0]), result.x.display_unit),
                                 from_si(float(cv[names[1]][0]), result.y.display_unit)),
                    xytext=(8, 6), textcoords="offset points", fontsize=10, weight="bold")
    if sh["unresolved"] > 0:
        handles.append(Patch(color="black", label=f"unresolved ({100 * sh['unresolved']:.2f}%)"))
    if sh["failed"] > 0:
        handles.append(Patch(facecolor="white", edgecolor="k", label=f"failed ({100 * sh['failed']:.2f}%)"))
    ax.set_xlim(x[0] - dx, x[-1] + dx)
    ax.set_ylim(y[0] - dy, y[-1] + dy)
    ax.set_xlabel(f"{result.x.name} [{result.x.display_unit}]" if result.x.display_unit else result.x.name)
    ax.set_ylabel(f"{result.y.name} [{result.y.display_unit}]" if result.y.display_unit else result.y.name)
    ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.12), fontsize=8, ncol=1, frameon=False)
    if title:
        ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)


# --------------------------------------------------------------------------
# run files
# --------------------------------------------------------------------------
def problem_from_run(data, path, problem=None):
    """The problem an explore run file names (its ``problem`` key, resolved next to ``path``),
    or ``problem`` when given."""
    from ..model.problem import load_problem

    if problem is not None:
        return problem
    pp = data.get("problem")
    if pp is None:
        raise InputError(f"{path}: no 'problem' key; give the problem folder, e.g. problem = \"problems/capsule\"")
    if not isinstance(pp, str):
        raise InputError(f"{path}: 'problem' must be a path string")
    p = Path(pp)
    if not p.is_absolute():
        cand = (Path(path).parent / p) if path is not None else p
        p = cand if cand.exists() or not p.exists() else p
    return load_problem(p)


def _run_values(data, prob, where, overrides=None):
    params = data.get("parameters", {})
    if not isinstance(params, dict):
        raise InputError(f"{where}: [parameters] must be a table of NAME = value")
    set_name = data.get("set", data.get(prob.set_label))
    if set_name is not None and not isinstance(set_name, str):
        raise InputError(f"{where}: '{prob.set_label}' must be a name")
    ov = {}
    for k, v in params.items():
        if not isinstance(v, (int, float, str)) or isinstance(v, bool):
            raise InputError(f"{where}: parameter {k} = {v!r}; give a number or a string with a unit")
        ov[k] = v
    ov.update(overrides or {})
    try:
        return prob.parameter_values(set_name, ov)
    except InputError as exc:
        raise InputError(f"{where}: {exc}") from None


_BASIN_KEYS = {"problem", "set", "parameters", "grid", "fixed", "settings", "output"}


def open_run(path, data, problem, overrides, keys):
    """Common start of the basin and sweep run files: (where, data, problem, parameter values);
    unknown top-level keys are refused."""
    from ..model.problem import read_toml

    where = str(path) if path is not None else "run"
    if data is None:
        data = read_toml(path)
    from ..io.schema import check_explore_file

    prob = problem_from_run(data, path, problem)
    check_explore_file(data, where, kind="basins" if "grid" in keys else "sweep", set_label=prob.set_label)
    return where, data, prob, _run_values(data, prob, where, overrides)


def load_basin_run(path=None, *, data=None, problem=None, overrides=None, settings_overrides=None) -> tuple:
    """Read a basin run file (TOML).  Returns (BasinJob, output dict with 'out' and 'plot').

    Layout::

        problem = "../"                 # problem folder, relative to this file
        surface = "aluminium"           # the problem's parameter-set word (or set = ...)
        [parameters]
        Pd = "172.4 mN"
        T = "72.2 ms"
        D = 0.5
        [grid]
        x = {name = "Xr", min = "-1 mm", max = "5 mm", n = 200}
        y = {name = "Vr", min = "-150 mm/s", max = "150 mm/s", n = 200}
        [fixed]                         # other initial coordinates (default 0: capsule at rest, t = 0)
        Vc = 0
        [settings]                      # BasinSettings fields
        max_periods = 300
        [output]
        out = "basins_72p2.h5"          # relative to the current directory
        plot = "basins_72p2.png"
    """
    where, data, prob, values = open_run(path, data, problem, overrides, _BASIN_KEYS)
    grid = data.get("grid")
    if not isinstance(grid, dict) or "x" not in grid or "y" not in grid:
        raise InputError(f"{where}: needs a [grid] table with x = {{name, min, max, n}} and y = {{...}}")
    axes = []
    for key in ("x", "y"):
        spec = grid[key]
        if not isinstance(spec, dict):
            raise InputError(f"{where}: grid.{key} must be a table {{name = ..., min = ..., max = ..., n = ...}}")
        missing = [m for m in ("name", "min", "max", "n") if m not in spec]
        if missing:
            raise InputError(f"{where}: grid.{key} lacks {', '.join(missing)}")
        extra = [m for m in spec if m not in ("name", "min", "max", "n")]
        if extra:
            raise InputError(f"{where}: grid.{key} has unknown key(s) {', '.join(extra)}")
        try:
            axes.append(GridAxis.linspace(prob, spec["name"], spec["min"], spec["max"], spec["n"]))
        except InputError as exc:
            raise InputError(f"{where}: {exc}") from None
    fixed = data.get("fixed", {})
    if not isinstance(fixed, dict):
        raise InputError(f"{where}: [fixed] must be a table of coordinate = value")
    for k in fixed:
        if k not in prob.initial_coordinates:
            raise InputError(f"{where}: fixed coordinate '{k}' is not an initial coordinate; use "
                             f"{', '.join(prob.initial_coordinates)}")
    sd = dict(data.get("settings", {}))
    sd.update(settings_overrides or {})
    try:
        settings = BasinSettings.from_dict(sd, where=f"{where} [settings]")
        job = BasinJob(prob, values, axes[0], axes[1], dict(fixed), settings)
    except InputError as exc:
        msg = str(exc)
        raise InputError(msg if msg.startswith(where) else f"{where}: {msg}") from None
    output = data.get("output", {})
    if not isinstance(output, dict):
        raise InputError(f"{where}: [output] must be a table with out and plot")
    return job, output


_refresh_stale_cache()
