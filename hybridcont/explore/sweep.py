"""Brute-force parameter sweeps (the paper's Fig. 4 dots).

One parameter (e.g. the drive period ``T``) takes the values of a grid; at
each value the system is simulated to its attractor from

- the *up* chain: values ascending, each step starting from the state the
  previous value ended in;
- the *down* chain: the same, values descending;
- every *fixed* initial condition of the run (fresh at each value).

Each simulation drops ``transient`` forcing periods, then looks for a
periodic steady state (period ``k <= max_period``, ``steady_tol``) within
``max_periods`` periods; the orbit found is summarised with
:meth:`Problem.summarize`: its period ``k``, mode sequence, description and the
problem's *headline quantities* (:mod:`hybridcont.explore.quantities`: its
``summary_keys``, e.g. the capsule's ``Vavg`` and ``Tc``, with the units its
summary reports).  A run that does not settle is recorded as *unresolved*,
with the headline quantities of its last 50 periods taken as one orbit (for
the capsule: the mean drift velocity).  Records at one value that reach the
same orbit (same ``k``, cyclic mode sequence, headline quantities and orbit
point within ``merge_tol``) share an attractor number, so coexisting
attractors (multistability) can be counted.

Work is split into tasks run by :mod:`hybridcont.explore.parallel`: the chains in
blocks of ``block`` values (the next block starts from the state the last
one ended in), the fixed initial conditions in blocks of values.  Records
stream into HDF5 as blocks finish; ``resume=True`` continues an interrupted
file.  Layout (group ``/sweep``)::

    /sweep                  attrs: problem, parameter, unit, display_unit, parameters (JSON, SI),
                                   settings (JSON), initial (JSON), units (JSON: unit of each
                                   headline quantity, as the summaries report it), complete
    /sweep/values           parameter grid (SI)
    /sweep/records/{value, source, status, k, description, mode_sequence, headline,
                    z, periods, attractor}
                            one row per simulation; source "up", "down" or "ic<j>";
                            status 0 periodic, 1 unresolved, 2 failed; headline: JSON dict of
                            the headline quantities (null where absent); attractor: number
                            of the distinct attractor at that value (-1 none)
    /sweep/records/quantities/<name>
                            the headline quantities as float columns (NaN where absent),
                            attr unit; group attrs names (JSON list, in order), units (JSON)
                            (written when the sweep completes)
    /sweep/chains/{source, block, z, mode}
                            state each finished chain block ended in (for resume)

:func:`plot_sweep` draws a headline quantity (default: the first; the period
``k`` for a problem without any) against the parameter; :func:`plot_overlay`
draws the same dots over continuation branches given as arrays
(parameter, monitor, stable flag per point), and :func:`match_branches`
tells which branch each simulated attractor lies on.
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..errors import HybridContError, InputError
from . import quantities as hq

__all__ = ["SweepSettings", "SweepJob", "SweepResult", "compute_sweep", "read_sweep", "plot_sweep",
           "plot_overlay", "match_branches", "load_sweep_run", "simulate_to_attractor", "sweep_task",
           "settings_dict", "label_attractors"]

ST_PERIODIC, ST_UNRESOLVED, ST_FAILED = 0, 1, 2


@dataclass(frozen=True, kw_only=True)
class SweepSettings:
    """``transient``: periods dropped at every step; ``max_periods``: periods looked at for a
    periodic steady state after them; ``steady_tol``, ``max_period``: period detection;
    ``merge_tol``: orbit points of records that are the same attractor; ``block``: values per
    task; ``directions``: which chains to run (``up``, ``down``)."""

    transient: int = 200
    max_periods: int = 300
    steady_tol: float = 1e-9
    max_period: int = 8
    merge_tol: float = 1e-6
    block: int = 10
    directions: tuple = ("up", "down")

    def __post_init__(self):
        for name in ("max_periods", "max_period", "block"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise InputError(f"sweep setting {name} must be an integer of at least 1 (got {v!r})")
        v = self.transient
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
            raise InputError(f"sweep setting transient must be a non-negative integer (got {v!r})")
        for name in ("steady_tol", "merge_tol"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (v > 0 and math.isfinite(v)):
                raise InputError(f"sweep setting {name} must be a positive number (got {v!r})")
        dirs = tuple(self.directions)
        if any(d not in ("up", "down") for d in dirs) or len(set(dirs)) != len(dirs):
            raise InputError(f"sweep setting directions must be a list of 'up' and/or 'down' (got {self.directions!r})")
        object.__setattr__(self, "directions", dirs)

    @classmethod
    def from_dict(cls, d, where="settings"):
        known = set(cls.__dataclass_fields__)
        bad = [k for k in d if k not in known]
        if bad:
            raise InputError(f"{where}: unknown setting(s) {', '.join(bad)}; known: {', '.join(sorted(known))}")
        d = dict(d)
        if "directions" in d:
            if isinstance(d["directions"], str):
                d["directions"] = (d["directions"],)
            d["directions"] = tuple(d["directions"])
        return cls(**d)


@dataclass
class SweepJob:
    """A sweep: problem, base SI parameter values, the swept ``parameter`` and its SI ``grid``,
    ``initial`` conditions (dicts of initial coordinates; the first also starts the chains)."""

    problem: object
    values: dict
    parameter: str
    grid: np.ndarray
    initial: list = field(default_factory=lambda: [{}])
    settings: SweepSettings = field(default_factory=SweepSettings)

    def __post_init__(self):
        if self.parameter not in self.problem.system.parameter_names:
            raise InputError(f"swept parameter '{self.parameter}' is not a parameter of problem {self.problem.name}; "
                             f"known: {', '.join(self.problem.system.parameter_names)}")
        self.grid = np.asarray(self.grid, float).ravel()
        if self.grid.size < 1:
            raise InputError("the sweep needs at least one parameter value")
        if not self.initial:
            raise InputError("the sweep needs at least one initial condition")
        q = self.problem.system.parameter(self.parameter)
        for v in self.grid:
            q.check(float(v))
        pv = self.problem.pvec(self.values)
        for ic in self.initial:
            self.problem.initial_state(ic, pv)  # validates names and units now


@dataclass
class SweepResult:
    """The records of a sweep: ``records`` (column name -> array, one row per simulation; column
    ``headline`` holds each record's dict of headline quantities), ``quantities`` (their names, in
    the problem's order) and ``units`` (name -> unit)."""

    parameter: str
    unit: str
    display_unit: str
    grid: np.ndarray
    records: dict  # column name -> array (one row per simulation)
    values: dict
    settings: SweepSettings
    problem_path: str = ""
    path: Path | None = None
    quantities: list = field(default_factory=list)
    units: dict = field(default_factory=dict)

    def quantity(self, name):
        """One float per record: headline quantity ``name`` (NaN where absent), or the period ``k``."""
        if name in self.quantities:
            return hq.columns(self.records.get("headline", []), [name])[name]
        if name == "k":
            return np.asarray(self.records["k"], float)
        raise InputError(f"the sweep has no quantity '{name}'; it has: {', '.join(self.quantities + ['k'])}")

    def default_monitor(self):
        """The quantity plots draw by default: the first headline quantity, else the period k."""
        return self.quantities[0] if self.quantities else "k"

    def unit_of(self, name):
        return self.units.get(name, "")

    def attractors_at(self, value, rtol=1e-12):
        r = self.records
        sel = np.nonzero(np.isclose(r["value"], value, rtol=rtol, atol=0))[0]
        return sel

    def multistable(self):
        """Parameter values (SI) where more than one distinct attractor was found."""
        r = self.records
        out = []
        for v in self.grid:
            sel = np.isclose(r["value"], v, rtol=1e-12, atol=0) & (r["attractor"] >= 0)
            if len(set(r["attractor"][sel].tolist())) > 1:
                out.append(float(v))
        return np.array(out)

    def summary(self):
        from ..model.units import from_si

        r = self.records
        ms = self.multistable()
        per_value = []
        for v in self.grid:
            sel = np.nonzero(np.isclose(r["value"], v, rtol=1e-12, atol=0))[0]
            atts = {}
            for i in sel:
                a = int(r["attractor"][i])
                key = a if a >= 0 else f"unresolved-{r['source'][i]}"
                h = r["headline"][i]
                atts.setdefault(key, {"k": int(r["k"][i]), "quantities": {n: h.get(n) for n in self.quantities},
                                      "description": str(r["description"][i]), "status": int(r["status"][i]),
                                      "sources": []})["sources"].append(str(r["source"][i]))
            per_value.append({"value": from_si(float(v), self.display_unit), "attractors": list(atts.values())})
        return hq.json_safe({
            "parameter": self.parameter,
            "unit": self.display_unit,
            "quantities": list(self.quantities),
            "units": {n: self.unit_of(n) for n in self.quantities},
            "n_values": int(self.grid.size),
            "n_records": int(len(r["value"])),
            "unresolved": int(np.sum(r["status"] == ST_UNRESOLVED)),
            "failed": int(np.sum(r["status"] == ST_FAILED)),
            "multistable_values": [from_si(float(v), self.display_unit) for v in ms],
            "multistable_range": ([from_si(float(ms.min()), self.display_unit), from_si(float(ms.max()), self.display_unit)]
                                  if ms.size else None),
            "per_value": per_value,
        })


# --------------------------------------------------------------------------
# one simulation to the attractor
# --------------------------------------------------------------------------
def _infer(system, z, pv, fallback):
    try:
        return system.infer_mode(z, pv)
    except HybridContError:
        return fallback


def simulate_to_attractor(problem, pvec, z0, settings: SweepSettings, mode0=None):
    """Drop transients, find a periodic steady state, summarise it.

    Returns (record dict, final state, final mode).  Never raises for the dynamics: Zeno
    behaviour is recorded as status failed."""
    from ..simulation.simulator import SimulationOptions, SteadyState, simulate

    sys_ = problem.system
    s = settings
    pv = np.asarray(pvec, float)
    z = np.array(z0, float)
    z[~np.asarray(sys_.periodic_mask, bool)] = 0.0  # drift coordinates restart at 0
    mode = _infer(sys_, z, pv, mode0)
    rec = {"status": ST_FAILED, "k": 0, "headline": hq.headline_of(problem, {})[0], "units": {}, "description": "",
           "mode_sequence": "[]", "z": np.full(sys_.n, np.nan), "periods": 0}
    try:
        if s.transient:
            r0 = simulate(sys_, pv, z, periods=s.transient, mode0=mode, options=SimulationOptions(record=False))
            z, mode = r0.z_final, r0.mode_final
            z = np.array(z, float)
            z[~np.asarray(sys_.periodic_mask, bool)] = 0.0
        opts = SimulationOptions(record=False, stop_at_steady=True, steady_tol=s.steady_tol, max_period=s.max_period,
                                 min_periods=min(s.max_periods, 2 * s.max_period + 1))
        r1 = simulate(sys_, pv, z, periods=s.max_periods, mode0=mode, options=opts)
        rec["periods"] = int(s.transient + len(r1.poincare_t))
        if r1.steady is not None:
            k = r1.steady.k
            opts2 = SimulationOptions(record=True, stop_at_steady=True, steady_tol=s.steady_tol,
                                      max_period=s.max_period, min_periods=2 * k + 1)
            r2 = simulate(sys_, pv, r1.z_final, periods=4 * k + 2 * s.max_period + 8, mode0=r1.mode_final, options=opts2)
            if r2.steady is not None:
                st = problem.summarize(r2.steady, pv)
                vals, units = hq.headline_of(problem, st)
                rec.update(status=ST_PERIODIC, k=int(r2.steady.k), headline=vals, units=units,
                           description=str(st.get("description", "")),
                           mode_sequence=json.dumps(st.get("mode_sequence", [])), z=np.array(r2.steady.z_start))
                return rec, r2.z_final, r2.mode_final
            r1 = r2
        # unresolved: the headline quantities of a recorded window taken as one orbit (the mean drift)
        m = min(50, s.max_periods)
        r3 = simulate(sys_, pv, r1.z_final, periods=m, mode0=r1.mode_final, options=SimulationOptions(record=True))
        if len(r3.poincare_t) >= 2 and problem.orbit_summary is not None:
            i1 = len(r3.poincare_t) - 1
            pseudo = SteadyState(i1, math.nan, r3.poincare_t[0], r3.poincare_t[i1],
                                 r3.segments[r3.poincare_seg[0]:r3.poincare_seg[i1]], r3.poincare_z[0].copy(),
                                 r3.poincare_z[i1].copy())
            st = problem.summarize(pseudo, pv)
            rec["headline"], rec["units"] = hq.headline_of(problem, st)
            rec["description"] = (f"unresolved (no period <= {s.max_period}; last {i1} periods): "
                                  f"{st.get('description', '')}")
        else:
            rec["description"] = f"unresolved (no period <= {s.max_period})"
        rec["status"] = ST_UNRESOLVED
        rec["z"] = np.array(r3.z_final)
        return rec, r3.z_final, r3.mode_final
    except HybridContError as exc:  # Zeno and the like: record, restart the chain from the initial state
        rec["description"] = f"failed: {str(exc).splitlines()[0][:200]}"
        return rec, None, None


# --------------------------------------------------------------------------
# worker tasks
# --------------------------------------------------------------------------
_PROBLEMS = {}


def _worker_problem(path):
    from ..model.problem import load_problem

    prob = _PROBLEMS.get(path)
    if prob is None:
        prob = load_problem(path)
        _PROBLEMS[path] = prob
    return prob


def sweep_task(payload):
    """Worker entry point: a block of a chain or of fixed initial conditions."""
    prob = payload.get("problem_obj") or _worker_problem(payload["problem"])
    settings = SweepSettings(**payload["settings"])
    base = dict(payload["values"])
    name = payload["parameter"]
    out = []
    if payload["kind"] == "chain":
        z, mode = payload["z"], payload["mode"]
        z_ic = payload["z_ic"]
        for v in payload["grid"]:
            vals = {**base, name: float(v)}
            pv = prob.pvec(vals)
            start = z if z is not None else prob.initial_state(z_ic, pv)
            rec, z1, m1 = simulate_to_attractor(prob, pv, start, settings)
            rec.update(value=float(v), source=payload["source"])
            out.append(rec)
            z, mode = (np.array(z1), m1) if z1 is not None else (None, None)
        return {"kind": "chain", "source": payload["source"], "block": payload["block"], "records": out,
                "z": z, "mode": mode}
    for v, ics in payload["items"]:
        vals = {**base, name: float(v)}
        pv = prob.pvec(vals)
        for j in ics:
            rec, _, _ = simulate_to_attractor(prob, pv, prob.initial_state(payload["initial"][j], pv), settings)
            rec.update(value=float(v), source=f"ic{j}")
            out.append(rec)
    return {"kind": "ics", "block": payload["block"], "records": out}


# --------------------------------------------------------------------------
# HDF5
# --------------------------------------------------------------------------
_GROUP = "sweep"
_COLS_NUM = ("value", "status", "k", "periods")
_COLS_STR = ("source", "description", "mode_sequence", "headline")


def _job_attrs(job: SweepJob):
    prob = job.problem
    q = prob.system.parameter(job.parameter)
    return {
        "problem": str(prob.path) if prob.path is not None else prob.name,
        "problem_name": prob.name,
        "parameter": job.parameter,
        "unit": q.unit,
        "display_unit": q.shown_unit,
        "parameters": json.dumps({k: v for k, v in job.values.items() if k != job.parameter}, sort_keys=True),
        "settings": json.dumps(settings_dict(job.settings), sort_keys=True),
        "initial": json.dumps(job.initial, sort_keys=True),
    }


def settings_dict(s):
    """The settings ``s`` as a plain JSON-able dict (stored with every job, compared on resume)."""
    d = asdict(s)
    d["directions"] = list(d["directions"])
    return d


def _append_records(g, recs):
    from ..io.hdf5 import append_rows

    if not recs:
        return
    rg = g.require_group("records")
    for c in _COLS_NUM:
        dt = np.int64 if c in ("status", "k", "periods") else float
        append_rows(rg, c, np.array([r[c] for r in recs], dtype=dt), flush=False)
    for c in _COLS_STR:
        append_rows(rg, c, [_cell(r, c) for r in recs], dtype=str, flush=False)
    _merge_units(g, recs)
    append_rows(rg, "z", np.array([r["z"] for r in recs], float), flush=True)


def _cell(rec, c):
    return hq.encode(rec[c]) if c == "headline" else str(rec[c])


def _merge_units(g, recs):
    """Add the units the records' summaries report to the group's ``units`` attribute."""
    units = _units_attr(g)
    new = hq.merge_units([units] + [r.get("units") for r in recs])
    if new != units:
        g.attrs["units"] = json.dumps(new)


def _units_attr(g):
    v = g.attrs.get("units")
    return json.loads(_s(v)) if v is not None else {}


def _read_records(g):
    if "records" not in g:
        return {}
    rg = g["records"]
    out = {c: rg[c][()] for c in _COLS_NUM + ("z",) if c in rg}
    for c in _COLS_STR:
        if c in rg:
            out[c] = np.array([_s(x) for x in rg[c][()]], dtype=object)
    if "headline" in out:
        out["headline"] = hq.object_array([hq.decode(x) for x in out["headline"]])
    return out


def _s(b):
    return b.decode() if isinstance(b, bytes) else str(b)


def _same_orbit(a_k, a_seq, a_z, b_k, b_seq, b_z, mask, tol, a_h=None, b_h=None):
    from .basins import same_cycle

    if a_k != b_k or not same_cycle(json.loads(a_seq), json.loads(b_seq)):
        return False
    if a_h is not None and b_h is not None and not hq.same_quantities(a_h, b_h, 1e3 * tol):
        return False
    za, zb = np.asarray(a_z)[mask], np.asarray(b_z)[mask]
    return float(np.max(np.abs(za - zb)) / (1.0 + np.max(np.abs(za)))) <= tol


def label_attractors(records, grid, mask, settings, problem, base_values, parameter):
    """Attractor number per record, per parameter value (records reaching the same orbit share it).

    Orbit points of a period-k orbit are compared after shifting by up to k periods: the
    records' z are their orbit's first Poincare point, which depends on where they joined."""
    n = len(records.get("value", []))
    lab = np.full(n, -1, dtype=np.int64)
    if not n:
        return lab
    for v in grid:
        sel = np.nonzero(np.isclose(records["value"], v, rtol=1e-12, atol=0) & (records["status"] == ST_PERIODIC))[0]
        reps = []  # (k, seq, list of orbit points, headline)
        heads = records.get("headline")
        for i in sel:
            k = int(records["k"][i])
            seq = records["mode_sequence"][i]
            z = records["z"][i]
            h = heads[i] if heads is not None else None
            found = -1
            for a, (ka, sa, pts, ha) in enumerate(reps):
                if any(_same_orbit(ka, sa, p, k, seq, z, mask, settings.merge_tol, ha, h) for p in pts):
                    found = a
                    break
            if found < 0:
                pts = [z]
                if k > 1 and problem is not None:
                    pts = _orbit_points(problem, {**base_values, parameter: float(v)}, z, k)
                reps.append((k, seq, pts, h))
                found = len(reps) - 1
            lab[i] = found
    return lab


def _orbit_points(problem, values, z, k):
    from ..simulation.simulator import SimulationOptions, simulate

    try:
        r = simulate(problem.system, problem.pvec(values), z, periods=k, options=SimulationOptions(record=False))
        return [z] + [p for p in r.poincare_z[:k - 1]]
    except HybridContError:
        return [z]


# --------------------------------------------------------------------------
# driver
# --------------------------------------------------------------------------
def compute_sweep(job: SweepJob, *, executor=None, out=None, resume: bool = False, progress: bool = True,
                  command: str | None = None) -> SweepResult:
    """Run the sweep (see the module docstring); results stream into ``out`` (HDF5) if given."""
    from . import parallel

    prob = job.problem
    s = job.settings
    grid = job.grid
    asc = np.sort(grid)
    chains = {"up": asc, "down": asc[::-1]}
    B = s.block
    done_chain = {}  # source -> (last block done, z, mode)
    done_ic = set()  # (value, j)
    f = g = None
    if out is not None:
        from ..io.hdf5 import open_output

        out = Path(out)
        if resume and out.is_file():
            f = open_output(out, problem=prob.name, command=command, mode="a")
            if _GROUP not in f:
                f.close()
                raise InputError(f"{out}: holds no sweep to resume; drop --resume")
            g = f[_GROUP]
            if "records" in g and "value" in g["records"] and "headline" not in g["records"]:
                f.close()
                raise InputError(f"{out}: written by an older hybridcont (Vavg/Tc columns, no headline); "
                                 f"use another --out or drop --resume")
            want = _job_attrs(job)
            for key in ("parameter", "parameters", "settings", "initial"):
                if str(g.attrs.get(key)) != str(want[key]):
                    f.close()
                    raise InputError(f"{out}: cannot resume, the file was written for a different sweep ({key} "
                                     f"differs); use another --out or drop --resume")
            old = g["values"][()]
            if old.shape != grid.shape or not np.allclose(old, grid, rtol=1e-12, atol=0):
                f.close()
                raise InputError(f"{out}: cannot resume, the parameter grid differs; use another --out or drop --resume")
            if "chains" in g:
                cg = g["chains"]
                for i in range(cg["block"].shape[0]):
                    src = _s(cg["source"][i])
                    b = int(cg["block"][i])
                    if src not in done_chain or b > done_chain[src][0]:
                        zz = cg["z"][i]
                        done_chain[src] = (b, None if np.all(np.isnan(zz)) else zz.copy(), _s(cg["mode"][i]))
            recs = _read_records(g)
            for i in range(len(recs.get("value", []))):
                src = recs["source"][i]
                if src.startswith("ic"):
                    done_ic.add((float(recs["value"][i]), int(src[2:])))
            # drop chain records beyond the last checkpoint (a block written but its state not)
            g.attrs["complete"] = False
            if "records" in g and "attractor" in g["records"]:
                del g["records"]["attractor"]
        else:
            f = open_output(out, problem=prob.name, command=command, mode="w")
            g = f.create_group(_GROUP)
            for k, v in _job_attrs(job).items():
                g.attrs[k] = v
            g.attrs["complete"] = False
            ds = g.create_dataset("values", data=grid)
            q = prob.system.parameter(job.parameter)
            ds.attrs["unit"] = q.unit
            f.flush()

    path_str = str(prob.path) if prob.path is not None else None
    base = {k: v for k, v in job.values.items()}
    common = {"problem": path_str, "settings": settings_dict(s), "values": base, "parameter": job.parameter,
              "initial": job.initial}
    ex = executor
    own = ex is None or isinstance(ex, str)
    if own:
        ex = parallel.make_executor(ex if isinstance(ex, str) else "process")
    if path_str is None or isinstance(ex, parallel.SerialExecutor):
        common["problem_obj"] = prob  # in-process: no need to reload by path
    if path_str is None and not isinstance(ex, parallel.SerialExecutor):
        raise InputError("a sweep on worker processes needs a problem loaded from a folder (load_problem)")

    nblocks = int(math.ceil(len(asc) / B))
    next_block = {}
    state = {}
    for d in s.directions:
        if d in done_chain:
            b, z, m = done_chain[d]
            next_block[d] = b + 1
            state[d] = (z, m)
        else:
            next_block[d] = 0
            state[d] = (None, None)
    in_flight = set()
    workers = getattr(ex, "workers", 1)
    # fixed initial conditions: blocks of values (not done yet)
    ic_items = []
    for v in asc:
        js = [j for j in range(len(job.initial)) if (float(v), j) not in done_ic]
        if js:
            ic_items.append((float(v), js))
    ic_blocks = [ic_items[a:a + B] for a in range(0, len(ic_items), B)]
    total = sum(max(0, len(asc) - next_block[d] * B) for d in s.directions) + sum(len(js) for _, js in ic_items)

    def chain_payload(d):
        b = next_block[d]
        z, m = state[d]
        return {**common, "kind": "chain", "source": d, "block": b, "grid": chains[d][b * B:(b + 1) * B],
                "z": z, "mode": m, "z_ic": job.initial[0]}

    def tasks():
        pending_ic = list(range(len(ic_blocks)))
        while True:
            progressed = False
            for d in s.directions:
                if d not in in_flight and next_block[d] < nblocks:
                    in_flight.add(d)
                    progressed = True
                    yield parallel.Task(lambda d=d: chain_payload(d))
            if pending_ic:
                bi = pending_ic.pop(0)
                progressed = True
                yield parallel.Task({**common, "kind": "ics", "block": bi, "items": ic_blocks[bi]})
                continue
            if all(next_block[d] >= nblocks for d in s.directions) and not in_flight:
                return
            if not progressed:
                yield parallel.WAIT

    def on_result(res):
        recs = res["records"]
        if g is not None:
            _append_records(g, recs)
        all_recs.extend(recs)
        if res["kind"] == "chain":
            d = res["source"]
            in_flight.discard(d)
            state[d] = (res["z"], res["mode"])
            if g is not None:
                from ..io.hdf5 import append_rows

                cg = g.require_group("chains")
                zz = np.full(prob.system.n, np.nan) if res["z"] is None else np.asarray(res["z"], float)
                append_rows(cg, "source", [d], dtype=str, flush=False)
                append_rows(cg, "block", [int(res["block"])], flush=False)
                append_rows(cg, "z", zz[None], flush=False)
                append_rows(cg, "mode", [res["mode"] or ""], dtype=str, flush=True)
            next_block[d] = res["block"] + 1
        return len(recs)

    all_recs = []
    try:
        if total:
            parallel.run_streaming(ex, sweep_task, tasks(), on_result, total=total, progress=progress,
                                   desc="sweep", unit="sim", max_in_flight=max(2, workers + 1))
    finally:
        if own:
            ex.close()
        if f is not None and (any(next_block[d] < nblocks for d in s.directions)):
            f.close()
    if g is not None:
        records = _read_records(g)
        units = _units_attr(g)
    else:
        records = _records_from(all_recs, prob.system.n)
        units = hq.merge_units(r.get("units") for r in all_recs)
    records = _dedupe(records)
    mask = np.asarray(prob.system.periodic_mask, bool)
    records["attractor"] = label_attractors(records, asc, mask, s, prob, base, job.parameter)
    q = prob.system.parameter(job.parameter)
    names = hq.quantity_names(prob, records.get("headline", []))
    result = SweepResult(job.parameter, q.unit, q.shown_unit, grid, records, dict(job.values), s,
                         path_str or prob.name, out, names, {n: units.get(n, "") for n in names})
    if g is not None:
        # rewrite the records in canonical order with their attractor numbers
        del g["records"]
        rg = g.create_group("records")
        _write_columns(rg, records, result)
        g.attrs["complete"] = True
        f.flush()
        f.close()
    return result


def _records_from(recs, n):
    out = {c: np.array([r[c] for r in recs], dtype=np.int64 if c in ("status", "k", "periods") else float)
           for c in _COLS_NUM}
    for c in _COLS_STR:
        out[c] = np.array([str(r[c]) for r in recs], dtype=object)
    out["headline"] = hq.object_array([dict(r["headline"]) for r in recs])
    out["z"] = np.array([r["z"] for r in recs], float).reshape(len(recs), n)
    return out


def _dedupe(records):
    """Canonical order (value, source) and one record per (value, source) (a resumed block may repeat)."""
    n = len(records.get("value", []))
    if not n:
        return records
    keys = {}
    for i in range(n):
        keys[(float(records["value"][i]), str(records["source"][i]))] = i
    order = sorted(keys, key=lambda t: (t[0], _source_rank(t[1])))
    idx = np.array([keys[k] for k in order], dtype=np.int64)
    return {c: np.asarray(v)[idx] for c, v in records.items()}


def _source_rank(src):
    if src == "up":
        return (0, 0)
    if src == "down":
        return (1, 0)
    return (2, int(src[2:]) if src[2:].isdigit() else 0)


def _write_columns(rg, records, result):
    from ..io.hdf5 import str_array

    for c in _COLS_NUM:
        rg.create_dataset(c, data=np.asarray(records[c]))
    for c in _COLS_STR:
        rg.create_dataset(c, data=str_array([hq.encode(x) if c == "headline" else x for x in records[c]]))
    rg.create_dataset("z", data=np.asarray(records["z"], float))
    rg.create_dataset("attractor", data=np.asarray(records["attractor"], np.int64))
    hq.write_columns(rg.create_group("quantities"), records["headline"], result.quantities, result.units)


def read_sweep(path) -> SweepResult:

    from ..io.hdf5 import open_existing

    path = Path(path)
    with open_existing(path) as f:
        if _GROUP not in f:
            raise InputError(f"{path} holds no sweep; was it written by 'hybridcont sweep'?")
        g = f[_GROUP]
        if not g.attrs.get("complete", False):
            raise InputError(f"{path}: the sweep is not complete; finish it with 'hybridcont sweep ... --out {path} --resume'")
        recs = _read_records(g)
        if "headline" not in recs:
            raise InputError(f"{path}: written by an older hybridcont (no headline column); run the sweep again")
        recs["attractor"] = g["records"]["attractor"][()]
        sd = json.loads(g.attrs["settings"])
        settings = SweepSettings.from_dict(sd)
        vals = json.loads(g.attrs["parameters"])
        names, units = hq.read_names(g["records"]["quantities"])
        return SweepResult(_s(g.attrs["parameter"]), _s(g.attrs["unit"]), _s(g.attrs["display_unit"]),
                           g["values"][()], recs, vals, settings, _s(g.attrs["problem"]), path, names, units)


# --------------------------------------------------------------------------
# plots
# --------------------------------------------------------------------------
_SOURCE_STYLE = {"up": ("^", "sweep up"), "down": ("v", "sweep down")}
_KIND_PALETTE = ["tab:red", "tab:blue", "tab:green", "tab:orange", "tab:purple", "tab:brown", "tab:pink",
                 "tab:olive", "tab:cyan"]
_OTHER = "0.75"


def _kind(desc, status):
    """What a dot's colour says: the first clause of the orbit's description (up to the first comma,
    e.g. the capsule's "front and back contacts"), or "unresolved"/"failed"."""
    if status == ST_UNRESOLVED:
        return "unresolved"
    if status != ST_PERIODIC:
        return "failed"
    first = str(desc).split(",")[0].strip()
    return first or "periodic"


def _kind_colors(kinds):
    """Colour per kind: periodic kinds in sorted order from the palette (the kinds after the palette's
    length share a light grey), unresolved dark grey, failed black."""
    fixed = {"unresolved": "0.4", "failed": "k"}
    periodic = sorted(k for k in set(kinds) if k not in fixed)
    out = {k: (_KIND_PALETTE[i] if i < len(_KIND_PALETTE) else _OTHER) for i, k in enumerate(periodic)}
    out.update({k: c for k, c in fixed.items() if k in kinds})
    return out


def _monitor(result, monitor):
    return result.default_monitor() if monitor is None else monitor


def _draw_dots(ax, result: SweepResult, monitor=None):
    from ..model.units import from_si

    r = result.records
    x = from_si(np.asarray(r["value"], float), result.display_unit)
    y = result.quantity(_monitor(result, monitor))
    srcs = np.asarray(r["source"]).astype(str)
    kinds = [_kind(d, s) for d, s in zip(r["description"], r["status"])]
    colors = _kind_colors(kinds)
    dot = np.array([colors[k] for k in kinds], dtype=object)
    for src in sorted(set(srcs.tolist()), key=_source_rank):
        marker, label = _SOURCE_STYLE.get(src, ("o", f"initial condition {src[2:]}"))
        sel = srcs == src
        ms = 5 if src in _SOURCE_STYLE else 3.5
        ax.scatter(x[sel], y[sel], c=list(dot[sel]), marker=marker, s=ms ** 2, linewidths=0.3, edgecolors="k",
                   label=label, zorder=3, alpha=0.85 if src in _SOURCE_STYLE else 0.6)
    from matplotlib.lines import Line2D

    handles, labels = ax.get_legend_handles_labels()
    shown = set()
    for k, c in colors.items():
        label = "other orbits" if c == _OTHER else k
        if label not in shown:
            shown.add(label)
            handles.append(Line2D([], [], ls="none", marker="s", color=c, label=label))
    return handles


def plot_sweep(result: SweepResult, path, *, monitor=None, title=None):
    """A headline quantity (default: the first, else the period ``k``) of every attractor found against
    the swept parameter (the paper's Fig. 4 dots), coloured by the first clause of its description."""
    from ..plot.figures import new_figure, save_figure

    fig, ax = new_figure(figsize=(9, 5.5))
    handles = _draw_dots(ax, result, monitor)
    _finish_axes(ax, result, _monitor(result, monitor), handles, title)
    fig.tight_layout()
    return save_figure(fig, path)


def _finish_axes(ax, result, monitor, handles, title):
    ax.set_xlabel(f"{result.parameter} [{result.display_unit}]" if result.display_unit else result.parameter)
    ax.set_ylabel(hq.quantity_label(monitor, result.units) if monitor != "k" else "period k of the orbit")
    ax.grid(alpha=0.3)
    ms = result.multistable()
    if ms.size:
        from ..model.units import from_si

        g = np.sort(np.asarray(result.grid, float))
        half = 0.5 * float(np.min(np.diff(g))) if g.size > 1 else 0.0  # a single value stays visible
        ax.axvspan(from_si(float(ms.min()) - half, result.display_unit), from_si(float(ms.max()) + half,
                   result.display_unit), color="k", alpha=0.07, lw=0, label="coexisting attractors")
        from matplotlib.patches import Patch

        handles.append(Patch(color="k", alpha=0.15, label="several attractors found"))
    ax.legend(handles=handles, fontsize=8, loc="best")
    if title:
        ax.set_title(title, fontsize=10)


def _split_runs(stable):
    """Index ranges of equal stability along a branch (consecutive runs share end points)."""
    stable = np.asarray(stable, bool)
    runs = []
    a = 0
    for i in range(1, len(stable) + 1):
        if i == len(stable) or stable[i] != stable[a]:
            runs.append((a, min(i + 1, len(stable)), bool(stable[a])))
            a = i
    return runs


def _as_branches(branches):
    out = []
    for i, b in enumerate(branches):
        try:
            p = np.asarray(b["parameter"], float).ravel()
            m = np.asarray(b["monitor"], float).ravel()
            st = np.asarray(b.get("stable", np.ones(p.size, bool)), bool).ravel()
        except (KeyError, TypeError, ValueError):
            raise InputError(f"branch {i}: give a dict with arrays parameter, monitor and stable") from None
        if not (p.size == m.size == st.size) or p.size == 0:
            raise InputError(f"branch {i}: parameter, monitor and stable must be non-empty arrays of one length")
        out.append({"parameter": p, "monitor": m, "stable": st, "label": str(b.get("label", f"branch {i}"))})
    return out


def branches_from_file(path, *, monitor=None, parameter=None, unit=None):
    """Continuation branches of a ``hybridcont continue`` file as overlay dicts (SI parameter).

    ``monitor``: the branch monitor to draw (default: the first headline quantity of the problem
    recorded with the branches); ``unit``: the unit the overlay's quantity is in (the sweep's): a
    monitor stored in another unit of the same dimension is converted, one of another dimension
    refused."""
    from ..io.hdf5 import list_branches, read_branch
    from ..model.units import si_factor

    out = []
    for nm in list_branches(path):
        br = read_branch(path, nm)
        par = br["attrs"].get("parameter")
        if parameter is not None and par != parameter:
            continue
        pts = br["points"]
        if monitor is None:
            monitor = _first_headline(path, br)
        if monitor not in pts:
            have = [k for k in pts if k not in ("index", "param", "stable")]
            raise InputError(f"{path}: branch {nm} has no monitor '{monitor}'; it has: {', '.join(have)}")
        factor = _unit_ratio(path, nm, _branch_unit(br, monitor), unit, monitor)
        out.append({"parameter": np.asarray(pts["param"], float) * si_factor(br["attrs"].get("unit", "")),
                    "monitor": np.asarray(pts[monitor], float) * factor,
                    "stable": np.asarray(pts["stable"]).astype(bool), "label": nm})
    if not out:
        raise InputError(f"{path}: no continuation branch in {parameter or 'any parameter'} to overlay")
    return out


def _first_headline(path, br):
    pp = br["attrs"].get("problem_path")
    prob = _worker_problem(pp) if pp else None
    if prob is None or not prob.summary_keys:
        raise InputError(f"{path}: the problem of branch {br['name']} declares no headline quantity; "
                         f"name the monitor to overlay")
    return prob.summary_keys[0]


def _branch_unit(br, monitor):
    mu = br["attrs"].get("monitor_units")
    try:
        return (json.loads(mu) if isinstance(mu, str) else dict(mu or {})).get(monitor)
    except ValueError:
        return None


def _unit_ratio(path, name, have, want, monitor):
    """Factor from the branch's unit ``have`` to ``want`` (1 when either is unknown or they agree)."""
    from ..model.units import si_factor, ureg

    if have is None or want is None or have == want:
        return 1.0
    try:
        reg = ureg()
        same = reg.Unit(have or "").dimensionality == reg.Unit(want or "").dimensionality
    except Exception:  # a unit pint does not know
        same = False
    if not same:
        raise InputError(f"{path}: branch {name} stores {monitor} in {have or 'no unit'}, the sweep in "
                         f"{want or 'no unit'}; overlay a monitor of the same quantity")
    return si_factor(have) / si_factor(want)


def match_branches(result: SweepResult, branches, *, monitor=None, rel_tol=0.02):
    """Which branch each periodic record lies on.

    ``branches``: list of dicts with arrays ``parameter`` (SI, the swept parameter),
    ``monitor`` (same quantity and unit as the records' ``monitor``), ``stable`` (bool per
    point) and an optional ``label``.  Each branch is interpolated (piecewise linear, per
    monotone piece) at the record's parameter value; the record lies on the branch whose
    monitor is closest, if within ``rel_tol`` of the monitor's range.  Returns an array of
    (branch index, stable flag at that point) per record; -1 when on no branch."""
    brs = _as_branches(branches)
    r = result.records
    y = result.quantity(_monitor(result, monitor))
    allm = np.concatenate([b["monitor"] for b in brs] + [y[np.isfinite(y)]])
    span = float(np.ptp(allm)) if allm.size else 1.0
    span = span if span > 0 else 1.0
    out = np.full((len(y), 2), -1, dtype=np.int64)
    for i, (v, yy) in enumerate(zip(np.asarray(r["value"], float), y)):
        if r["status"][i] != ST_PERIODIC or not np.isfinite(yy):
            continue
        best = (math.inf, -1, -1)
        for bi, b in enumerate(brs):
            p, m, st = b["parameter"], b["monitor"], b["stable"]
            for j in range(len(p) - 1):
                lo, hi = min(p[j], p[j + 1]), max(p[j], p[j + 1])
                if not (lo <= v <= hi):
                    continue
                w = 0.0 if hi == lo else (v - p[j]) / (p[j + 1] - p[j])
                mm = m[j] + w * (m[j + 1] - m[j])
                d = abs(mm - yy) / span
                if d < best[0]:
                    best = (d, bi, int(st[j] if w < 0.5 else st[j + 1]))
        if best[0] <= rel_tol:
            out[i] = (best[1], best[2])
    return out


def plot_overlay(result: SweepResult, branches, path, *, monitor=None, title=None, rel_tol=0.02):
    """The sweep's dots over continuation branches (solid: stable, dashed: unstable).

    ``branches``: see :func:`match_branches` (arrays; the reader of continuation HDF5 files
    belongs to the continuation commands).  Dots on a branch get a ring of that branch's
    colour.  Returns (path, matches)."""
    from matplotlib.lines import Line2D

    from ..model.units import from_si
    from ..plot.figures import new_figure, save_figure

    brs = _as_branches(branches)
    monitor = _monitor(result, monitor)
    fig, ax = new_figure(figsize=(9, 5.5))
    colors = ["k", "tab:brown", "tab:cyan", "tab:olive", "tab:pink"]
    extra = []
    for bi, b in enumerate(brs):
        col = colors[bi % len(colors)]
        x = from_si(b["parameter"], result.display_unit)
        for a, e, st in _split_runs(b["stable"]):
            ax.plot(x[a:e], b["monitor"][a:e], color=col, lw=1.6 if st else 1.2, ls="-" if st else "--", zorder=2)
        extra.append(Line2D([], [], color=col, lw=1.5, label=f"{b['label']} (solid stable, dashed unstable)"))
    handles = _draw_dots(ax, result, monitor)
    matches = match_branches(result, brs, monitor=monitor, rel_tol=rel_tol)
    r = result.records
    for bi in range(len(brs)):
        sel = matches[:, 0] == bi
        if np.any(sel):
            ax.scatter(from_si(np.asarray(r["value"], float)[sel], result.display_unit), result.quantity(monitor)[sel],
                       s=90, facecolors="none", edgecolors=colors[bi % len(colors)], linewidths=0.8, zorder=4)
    _finish_axes(ax, result, monitor, extra + handles, title)
    fig.tight_layout()
    return save_figure(fig, path), matches


# --------------------------------------------------------------------------
# run files
# --------------------------------------------------------------------------
_SWEEP_KEYS = {"problem", "set", "parameters", "sweep", "initial", "settings", "output"}


def load_sweep_run(path=None, *, data=None, problem=None, overrides=None, settings_overrides=None):
    """Read a sweep run file (TOML).  Returns (SweepJob, output dict).

    Layout::

        problem = "../"
        surface = "aluminium"
        [parameters]
        Pd = "183.3 mN"
        D = 0.5
        [sweep]
        parameter = "T"
        min = "50 ms"
        max = "200 ms"
        step = "1 ms"                 # or n = 151
        [[initial]]                   # fixed initial conditions (the first also starts the chains)
        Xr = "1 mm"
        [[initial]]
        Xr = "3 mm"
        Vr = "-100 mm/s"
        [settings]                    # SweepSettings fields
        transient = 200
        [output]
        out = "sweep_183mN.h5"
        plot = "sweep_183mN.png"
    """
    from ..model.units import parse_quantity
    from .basins import open_run

    where, data, prob, values = open_run(path, data, problem, overrides, _SWEEP_KEYS)
    sw = data.get("sweep")
    if not isinstance(sw, dict) or "parameter" not in sw:
        raise InputError(f"{where}: needs a [sweep] table with parameter, min, max and step (or n)")
    extra = [k for k in sw if k not in ("parameter", "min", "max", "step", "n", "values")]
    if extra:
        raise InputError(f"{where}: [sweep] has unknown key(s) {', '.join(extra)}")
    name = sw["parameter"]
    if name not in prob.system.parameter_names:
        raise InputError(f"{where}: swept parameter '{name}' is not a parameter of problem {prob.name}; known: "
                         f"{', '.join(prob.system.parameter_names)}")
    q = prob.system.parameter(name)

    def qty(v, what):
        try:
            si = parse_quantity(v, q.unit, name=f"sweep {what}", display_unit=q.shown_unit)
            return si if what == "step" else q.check(si, source=f"sweep {what}")
        except InputError as exc:
            raise InputError(f"{where}: {exc}") from None

    if "values" in sw:
        if not isinstance(sw["values"], list) or not sw["values"]:
            raise InputError(f"{where}: [sweep] values must be a non-empty list")
        grid = np.array([qty(v, "value") for v in sw["values"]])
    else:
        for k in ("min", "max"):
            if k not in sw:
                raise InputError(f"{where}: [sweep] lacks {k}")
        lo, hi = qty(sw["min"], "min"), qty(sw["max"], "max")
        if not hi > lo:
            raise InputError(f"{where}: [sweep] max must be above min")
        if "n" in sw:
            n = sw["n"]
            if isinstance(n, bool) or not isinstance(n, int) or n < 2:
                raise InputError(f"{where}: [sweep] n must be an integer of at least 2")
        elif "step" in sw:
            st = qty(sw["step"], "step")
            if not st > 0:
                raise InputError(f"{where}: [sweep] step must be positive")
            n = int(round((hi - lo) / st)) + 1
            if n > 100_000:
                raise InputError(f"{where}: [sweep] step gives {n} values; use a larger step")
        else:
            raise InputError(f"{where}: [sweep] needs step or n")
        grid = np.linspace(lo, hi, n)
    ics = data.get("initial", [{}])
    if isinstance(ics, dict):
        ics = [ics]
    if not isinstance(ics, list) or not all(isinstance(d, dict) for d in ics):
        raise InputError(f"{where}: [[initial]] entries must be tables of initial coordinates")
    sd = dict(data.get("settings", {}))
    sd.update(settings_overrides or {})
    try:
        settings = SweepSettings.from_dict(sd, where=f"{where} [settings]")
        job = SweepJob(prob, values, name, grid, [dict(d) for d in ics], settings)
    except InputError as exc:
        msg = str(exc)
        raise InputError(msg if msg.startswith(where) else f"{where}: {msg}") from None
    output = data.get("output", {})
    if not isinstance(output, dict):
        raise InputError(f"{where}: [output] must be a table with out and plot")
    return job, output
