"""Run files (TOML) for continuation runs, and the run itself.

A run file names the problem, the parameter set, the fixed parameters, the
continuation parameter and its range, the start, monitors and events,
settings and the output file (see README, "Run files").  Every value can be
overridden from the command line with ``--set KEY=VALUE``: ``KEY`` is a
parameter name (``--set Pd=183.3mN``: a fixed parameter), a top-level key
(``--set out=run.h5``) or a dotted path (``--set settings.max_steps=50``,
``--set continuation.range=50ms,80ms``).
"""
from __future__ import annotations

import copy
import math
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..model.problem import load_problem, read_toml
from .layout import SETTINGS_ORBIT as _SETTINGS_ORBIT
from .layout import expand_branches, output_path, run_settings, stored_start
from .layout import resolve_path as _resolve

try:
    import tomllib
except ModuleNotFoundError:  # pragma: no cover
    import tomli as tomllib

__all__ = ["load_run", "run_problem", "apply_overrides", "ResolvedRun", "prepare_run", "execute_run", "run_continuation",
           "expand_branches", "switch_runs", "switch_run"]

_TOP = {"problem", "set", "params", "out", "name", "plot", "options"}  # and the problem's set word (set_label)
_SECTIONS = {"fixed", "continuation", "start", "monitors", "settings", "plot", "switch", "branches"}


def load_run(path) -> dict:
    """Read and check a run file; returns the dict with ``_path`` and ``_text`` added."""
    from ..io.schema import check_run_file

    path = Path(path)
    data = read_toml(path)
    check_run_file(data, path)  # every section's keys and value types (runs/schema.py)
    data["_path"] = str(path.resolve())
    data["_file"] = str(path)  # as given, for messages
    data["_text"] = path.read_text()
    return data


def _parse_literal(text):
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except Exception:
        if "," in text:
            return [t.strip() for t in text.split(",")]
        return text


def apply_overrides(run: dict, overrides, problem=None) -> dict:
    """Apply ``KEY=VALUE`` overrides (see the module docstring)."""
    run = copy.deepcopy(run)
    for item in overrides or ():
        if "=" not in item:
            raise InputError(f"--set {item}: write KEY=VALUE, e.g. --set Pd=183.3mN")
        key, val = item.split("=", 1)
        key = key.strip()
        if "." in key:
            sec, sub = key.split(".", 1)
            if sec not in _SECTIONS:
                raise InputError(f"--set {key}: unknown section '{sec}'; sections: {', '.join(sorted(_SECTIONS))}")
            run.setdefault(sec, {})[sub] = _parse_literal(val)
        elif key in _TOP or (problem is not None and key == problem.set_label):
            run[key] = val
        else:
            if problem is not None:
                problem.parse_parameter(key, val)  # validates
            run.setdefault("fixed", {})[key] = val
    return run


class ResolvedRun:
    """Everything one branch of a run file needs, resolved: the problem, parameter values, the
    continuation parameter and its range, the start, settings, events, the output and the
    directions to trace (``"one"`` or ``"both"``).  ``switched_from`` describes the branch point
    a switched branch starts at; ``switches`` are the follow-up switches of the branch."""

    def __init__(self, run, problem, values, pvec, parameter, bounds, start, settings, orbit_settings, events,
                 extra_parameters, active, out, name, plot_y, period_k, directions="one", switched_from=None):
        self.run = run
        self.problem = problem
        self.values = values
        self.pvec = pvec
        self.parameter = parameter
        self.bounds = bounds
        self.start = start
        self.settings = settings
        self.orbit_settings = orbit_settings
        self.events = events
        self.extra_parameters = extra_parameters
        self.active = active
        self.out = out
        self.name = name
        self.plot_y = plot_y
        self.period_k = period_k
        self.directions = directions
        self.switched_from = switched_from


def run_problem(run: dict):
    """The problem a run (as :func:`load_run` returns it) names, loaded with its options."""
    base = Path(run.get("_path", ".")).parent
    return load_problem(_resolve(base, run["problem"]), **dict(run.get("options", {})))


def _display_value(problem, pname, v):
    """A range/start value: number in the display unit, or a string with a unit."""
    from ..model.units import from_si

    q = problem.system.parameter(pname)
    if isinstance(v, str):
        _, si = problem.parse_parameter(pname, v) if pname in problem.system.parameter_names else (None, None)
        from ..model.units import parse_quantity

        si = parse_quantity(v, q.unit, name=pname, display_unit=q.shown_unit)
        return from_si(si, q.shown_unit)
    return float(v)


def prepare_run(run: dict, *, out=None, log=None) -> ResolvedRun:
    """Resolve a run dict: load the problem, parameters, start (simulating if needed)."""
    from ..core.continuation import Event

    base = Path(run.get("_path", ".")).parent
    prob = load_problem(_resolve(base, run["problem"]), **dict(run.get("options", {})))
    set_name = run.get("set", run.get(prob.set_label))
    pfile = _resolve(base, run["params"]) if run.get("params") else None
    fixed = dict(run.get("fixed", {}))
    values = prob.parameter_values(set_name, fixed, parameter_file=pfile)
    cont = dict(run.get("continuation", {}))
    if "parameter" not in cont:
        raise InputError("run file: [continuation] needs 'parameter' (the continuation parameter, e.g. \"T\")")
    pname = cont["parameter"]
    pname = prob.parse_parameter(pname, values[pname])[0] if pname in prob.system.parameter_names else pname
    if pname not in prob.system.parameter_names:
        raise InputError(f"run file: unknown continuation parameter '{pname}'; known: {', '.join(prob.system.parameter_names)}")
    rng = cont.get("range")
    if rng is None:
        bounds = (-math.inf, math.inf)
    else:
        if not isinstance(rng, (list, tuple)) or len(rng) != 2:
            raise InputError("run file: continuation.range must be [lo, hi] (numbers in the display unit or strings with units)")
        bounds = tuple(sorted(_display_value(prob, pname, v) for v in rng))
    # both directions through the start unless one is given (a switched branch: one, see below)
    direction = cont.get("direction", "both")
    directions = "one"
    if isinstance(direction, str):
        if direction.lower() == "both":
            direction, directions = 1, "both"
        else:
            direction = {"up": 1, "down": -1, "+": 1, "-": -1}.get(direction.lower())
    if direction not in (1, -1):
        raise InputError("run file: continuation.direction must be \"up\", \"down\", \"both\", 1 or -1")
    extra = list(cont.get("extra_parameters", []))
    active = {k: float(v) for k, v in dict(cont.get("active", {})).items()}
    # the start value of the continuation parameter must lie in the range
    from ..model.units import from_si

    q = prob.system.parameter(pname)
    st0 = dict(run.get("start", {}))
    from_file = "file" in st0 and "attractor" not in st0
    v0 = from_si(values[pname], q.shown_unit)
    if not from_file and not (bounds[0] <= v0 <= bounds[1]):
        raise InputError(f"run file: the start value {pname} = {v0:g} {q.shown_unit} lies outside the range "
                         f"[{bounds[0]:g}, {bounds[1]:g}]; set it in [fixed] or change the range")
    pvec = prob.pvec(values)
    settings, orbit_settings = run_settings(run, direction)
    mons = dict(run.get("monitors", {}))
    events = []
    for ev in mons.get("events", []) if isinstance(mons.get("events", []), list) else [
            {"monitor": k, "value": v} for k, v in mons.get("events", {}).items()]:
        if not isinstance(ev, dict) or "monitor" not in ev:
            raise InputError("run file: monitors.events entries need 'monitor' and 'value' (and optional 'label')")
        lab = ev.get("label") or (f"{ev['monitor']}0" if float(ev.get("value", 0.0)) == 0.0 else f"{ev['monitor']}={ev['value']}")
        events.append(Event(lab, ev["monitor"], float(ev.get("value", 0.0))))
    free = {pname, *extra}
    start = _start(run, prob, pvec, base, log, [k for k in fixed if prob.parse_parameter(k, fixed[k])[0] not in free])
    if isinstance(start, tuple):
        v_file = from_si(start[2][prob.system.parameter_names.index(pname)], q.shown_unit)
        if not (bounds[0] <= v_file <= bounds[1]):
            raise InputError(f"run file: the stored start point has {pname} = {v_file:g} {q.shown_unit}, outside the "
                             f"range [{bounds[0]:g}, {bounds[1]:g}]; change the range")
    out_path = output_path(run, out)
    name = run.get("name") or Path(run.get("_path", "run")).stem
    plot_y = run.get("plot", {}).get("y") if isinstance(run.get("plot"), dict) else None  # None: the problem's
    period_k = int(run.get("start", {}).get("period_k", 1))
    switched_from = None
    if isinstance(start, tuple) and len(start) == 6:  # a switched branch: the other way is its mirror image
        switched_from = start[5]
        directions = "one"
    return ResolvedRun(run, prob, values, pvec, pname, bounds, start, settings, orbit_settings, events, extra,
                       active, out_path, name, plot_y, period_k, directions, switched_from)


def _start(run, prob, pvec, base, log, fixed_names=()):
    from ..simulation.simulator import SimulationOptions, simulate

    st = dict(run.get("start", {}))
    if "file" in st and "attractor" in st:
        return _start_from_attractor(st, prob, pvec, base, log)
    if "file" in st:
        return _start_from_file(st, prob, pvec, base, fixed_names)
    x0 = st.get("x0", {})
    if not isinstance(x0, dict):
        raise InputError("run file: start.x0 must be a table, e.g. x0 = {Xr = \"1mm\", Vr = \"0\"}")
    z0 = prob.initial_state({k: (v if isinstance(v, str) else float(v)) for k, v in x0.items()}, pvec)
    periods = int(st.get("periods", 300))
    if log:
        log(f"simulating {periods} periods from the start state to reach the orbit")
    opts = SimulationOptions(max_period=int(st.get("max_period", 8)))
    mode0 = st.get("mode")
    if mode0 is not None and mode0 not in prob.system.mode_names:
        raise InputError(f"start.mode = {mode0!r}: no such mode; modes: {', '.join(prob.system.mode_names)}")
    res = settle(prob, pvec, simulate(prob.system, pvec, z0, periods=periods, mode0=mode0, options=opts), periods, opts)
    if res.steady is None:
        raise InputError(f"start: the simulation from x0 reached no periodic steady state in {periods} periods "
                         f"({res.message}); change start.x0 or start.periods")
    if log:
        sm = prob.summarize(res.steady, pvec)
        log(f"start orbit: period {res.steady.k}; " + sm.get("description", "") +
            f"; {len(sm['mode_sequence'])} modes")
    return res


def settle(prob, pvec, res, periods, options, rounds=5):
    """A steady state of period k whose Poincare samples nearly repeat after a divisor d of k as
    well is, as a rule, a period-d orbit approached with alternating deviations (a multiplier near
    -1: the samples two periods apart agree long before neighbouring ones do).  Simulate on from
    the end state while that mismatch keeps falling; a genuine period-k orbit keeps it."""
    from ..simulation.simulator import simulate

    per = prob.system.periodic_mask
    last = None
    for _ in range(rounds):
        stt = res.steady
        if stt is None or stt.k == 1:
            return res
        P = np.asarray(res.poincare_z)[:, per]
        scale = 1.0 + float(np.max(np.abs(P[-1])))
        mism = [float(np.max(np.abs(P[-1] - P[-1 - d]))) / scale for d in range(1, stt.k)
                if stt.k % d == 0 and len(P) > d]
        m = min(mism) if mism else math.inf
        if m > 1e-4 or (last is not None and m > 0.5 * last):
            return res
        last = m
        res = simulate(prob.system, pvec, res.z_final, periods=periods, mode0=res.mode_final, options=options)
    return res


def _start_from_attractor(st, prob, pvec, base, log):
    """Start from attractor k of a basin file (``hybridcont basins --out``): re-simulated to its
    periodic orbit at the run's parameters (which may differ slightly from the file's)."""
    from ..explore.basins import attractor_seed
    from ..simulation.simulator import SimulationOptions, simulate

    seed = attractor_seed(_resolve(base, st["file"]), st["attractor"], problem=prob)
    periods = int(st.get("periods", 300))
    res = simulate(prob.system, pvec, seed.z0, periods=periods, mode0=seed.mode0,
                   options=SimulationOptions(max_period=int(st.get("max_period", 8))))
    if res.steady is None:
        raise InputError(f"start: attractor {st['attractor']} of {st['file']} reached no periodic steady state at "
                         f"the run's parameters in {periods} periods; check [fixed] against the basin file")
    if log:
        log(f"start orbit: attractor {st['attractor']} of {st['file']} ({seed.attractor.description})")
    return res


def _start_from_file(st, prob, pvec, base, fixed_names=()):
    """Start from a labelled point of an earlier continuation file (its stored profile)."""
    from ..orbits.bvp import HybridOrbitBVP, SegmentSpec, Signature

    path, br, idx, prof = stored_start(st, prob, base)
    sig = Signature(SegmentSpec(m, e, tuple(tuple(v) for v in via)) for m, e, via in
                    zip(prof["modes"], prof["exits"], prof["vias"]))
    if prof["mesh"] is not None:
        ntst = [len(m) - 1 for m in prof["mesh"]]
        ncol = [int(round((len(X) - 1) / (len(m) - 1))) for X, m in zip(prof["segments"], prof["mesh"])]
    else:  # an older file without meshes: uniform meshes of 4 collocation points
        ntst, ncol = [max(1, (len(X) - 1) // 4) for X in prof["segments"]], 4
    bvp = HybridOrbitBVP(prob.system, sig, ntst=ntst, ncol=ncol, meshes=prof["mesh"],
                         monitors=getattr(prob, "orbit_monitors", None))
    U = bvp.pack(list(zip(prof["segments"], prof["durations"])))
    p_file = np.array(prof["parameters"], float)
    # parameters: the file's values, except those the run fixes explicitly
    names = prob.system.parameter_names
    pv = p_file.copy()
    for nm in fixed_names:
        key = prob.parse_parameter(nm, 1.0)[0] if nm not in names else nm
        pv[names.index(key)] = pvec[names.index(key)]
    switch = st.get("switch")
    if switch is not None:
        if switch not in ("period_doubling", "pd", "PD"):
            raise InputError(f"start.switch = {switch!r}: only \"period_doubling\" is known")
        from ..orbits.driver import OrbitSettings, period_doubling_start
        from ..orbits.restarts import forcing_periods

        U = bvp.solve(U, pv)
        k = forcing_periods(prob.system, sig) or int(st.get("period_k", 1))
        bvp2, U2, t0 = period_doubling_start(prob, bvp, U, pv, orbit_settings=OrbitSettings(
            ntst=max(ntst) if isinstance(ntst, list) else ntst, ncol=max(ncol)), k=k)
        k2 = forcing_periods(prob.system, bvp2.signature) or 2 * k
        q = float(prof.get("param", float("nan")))
        where = f"PD of the period-{k} branch {br['name']} at {q:.9g}"
        return (bvp2, U2, pv, t0, k2, f"the period-{k2} branch emanates from the {where}")
    return (bvp, U, pv)


def _switch_specs(run: dict) -> list:
    """The switches of a run: a ``[switch]`` table, or a list of them (``[[switch]]``: a chain,
    each switching at a special point of the branch the one before started)."""
    sw = run.get("switch")
    if not sw:
        return []
    specs = [sw] if isinstance(sw, dict) else list(sw)
    if not all(isinstance(x, dict) for x in specs):
        raise InputError("run file: switch must be a table ([switch]) or a list of tables ([[switch]])")
    for x in specs:
        if x.get("at", "PD") != "PD":
            raise InputError(f"[switch] at = {x.get('at')!r}: only \"PD\" (period doubling) is supported")
    return specs


def switch_runs(run: dict, out) -> list:
    """The follow-up runs of a run's switches, in order: branch switching at a PD of the branch
    before (``occurrence`` along it, or the PD nearest to ``param``), continued as branch
    ``name`` in the same file, with its own ``direction``, ``range`` and ``settings`` (default:
    the run's).  The period k of the branch switched from is read from its mode sequence, so a
    chain of switches follows a period-doubling cascade (period 2k from period k)."""
    follow = []
    prev = run
    for j, sw in enumerate(_switch_specs(run)):
        new = copy.deepcopy({k: v for k, v in run.items() if k not in ("switch", "branches")})
        start = {"file": str(Path(out).resolve()), "branch": prev.get("name"), "label": "PD",
                 "switch": "period_doubling"}
        if sw.get("param") is not None:
            start["param"] = sw["param"]
        else:
            start["occurrence"] = int(sw.get("occurrence", 1))
        new["start"] = start
        new["name"] = sw.get("name", f"{prev.get('name', 'branch')}_switched")
        cont = dict(new.get("continuation", {}))
        cont.pop("direction", None)
        for key in ("direction", "range"):
            if key in sw:
                cont[key] = sw[key]
        new["continuation"] = cont
        if "settings" in sw:
            st = dict(new.get("settings", {}))
            st.update(sw["settings"])
            new["settings"] = st
        follow.append(new)
        prev = new
    return follow


def switch_run(run: dict, out) -> dict | None:
    """The first follow-up run of a run's ``[switch]`` (see :func:`switch_runs`), or None."""
    follow = switch_runs(run, out)
    return follow[0] if follow else None


def run_continuation(run, *, overrides=(), out=None, log=None, command=None, check=None) -> list:
    """Everything a run file asks for, in order: its branch (or each of its ``[[branches]]``),
    each followed by the branches of its switches (``[switch]``, or a chain ``[[switch]]``),
    all written into one HDF5 file.  ``run``: a run-file path or a dict as :func:`load_run`
    returns; ``overrides``: ``KEY=VALUE`` strings as for
    ``--set``.  Returns a list of (:class:`ResolvedRun`, OrbitBranch).  The CLI's
    ``continue`` and the Python API (:func:`hybridcont.continue_run`) both call this.

    Before any work the run is validated and its outputs checked and locked
    (:func:`hybridcont.runs.schema.check_before_work`); ``check(run, problem, outputs)``, if
    given, adds the caller's own checks (the CLI's plot path) at that point."""
    from ..io.outputs import held_outputs, release_outputs_since
    from .schema import check_before_work

    if not isinstance(run, dict):
        run = load_run(run)
    prob = run_problem(run)
    run = apply_overrides(run, overrides, prob)
    locks = held_outputs()
    try:
        outs = check_before_work(run, prob, out=out, log=log)
        if check is not None:
            check(run, prob, outs)
        return _run_branches(run, out, log, command)
    finally:
        release_outputs_since(locks)  # the outputs are written: others may write them now


def _run_branches(run, out, log, command) -> list:
    """Every branch of a run file: the ``[[branches]]`` (or the run itself) and, after each, its
    switches.  Returns ``[(ResolvedRun, OrbitBranch)]`` in order of computation.  A switch whose
    branch has no such PD is skipped (with the rest of its chain): the branch's ``notes`` say so,
    with its coverage, so that a PD the run should have met is told from one that is not there."""
    done = []
    for sub in expand_branches(run):
        if log and "branches" in run:
            log(f"branch {sub.get('name')}")
        rr = prepare_run(sub, out=out, log=log)
        done.append((rr, execute_run(rr, log=log, command=command, append=bool(done))))
        branch = done[-1][1]
        for follow in switch_runs(sub, rr.out):
            pds = [s for s in branch.special if s.label == "PD"]
            want = int(follow["start"].get("occurrence", 1))
            if not pds or ("param" not in follow["start"] and want > len(pds)):
                cov = branch.coverage
                how = ", ".join(f"{e['direction']}: {e['reason']}" for e in cov["ends"])
                note = (f"switch to {follow['name']} skipped: the branch {done[-1][0].name} has "
                        f"{len(pds) or 'no'} period-doubling point{'s' if len(pds) != 1 else ''}"
                        f"{f' (occurrence {want} asked)' if pds else ''} in {done[-1][0].parameter} {_span(branch)} "
                        f"({'complete' if cov['complete'] else 'incomplete'}: {how})")
                branch.notes.append(note)
                if log:
                    log(note)
                break  # the rest of the chain starts from the branch that is not there
            if log:
                log(f"switching to the period-doubled branch {follow['name']} at a PD of {done[-1][0].name}")
            rr = prepare_run(follow, out=str(rr.out), log=log)
            branch = execute_run(rr, log=log, command=command, append=True)
            done.append((rr, branch))
    return done


def _span(branch):
    q = branch.params
    return f"{q.min():.9g}..{q.max():.9g}" if len(q) else "(no points)"


def execute_run(cr: ResolvedRun, *, log=None, command=None, append=False):
    """Run the continuation, writing the branch to HDF5 point by point; returns the OrbitBranch.
    A branch traced both ways is stored along its arclength once done (or interrupted)."""
    from ..io.hdf5 import BranchWriter, open_output
    from ..orbits.driver import continue_orbits
    from ..status import Status

    start = cr.start
    pvec = cr.pvec
    tangent0 = None
    period_k = cr.period_k
    if isinstance(start, tuple):
        if len(start) == 6:  # branch switching: (bvp, U, p, tangent, period, where)
            bvp, U, pv_file, tangent0, period_k, _ = start
        else:
            bvp, U, pv_file = start
        pvec = pv_file
        start = (bvp, U)
    q = cr.problem.system.parameter(cr.parameter)
    settings_json = {"core": {k: getattr(cr.settings, k) for k in ("ds", "ds_min", "ds_max", "max_steps", "newton_tol",
                                                                     "event_tol", "direction")},
                     "orbit": {k: getattr(cr.orbit_settings, k) for k in sorted(_SETTINGS_ORBIT)},
                     "directions": cr.directions}
    f = open_output(cr.out, problem=cr.problem.name, command=command, mode="a" if append else "w")
    halves = ([], [])

    def on_point(op, br):
        halves[op.half].append(op.index)
        writer.point(op, br)

    def store_order():
        if halves[1]:
            writer.reorder(list(reversed(halves[1])) + halves[0])

    try:
        writer = BranchWriter(f, cr.name, parameter=cr.parameter, unit=q.shown_unit, attrs={
            "parameters": cr.problem.system.param_dict(pvec),
            "parameter_names": cr.problem.system.parameter_names,
            "settings": settings_json, "run": cr.run.get("_text", ""),
            "problem_path": str(cr.problem.path) if cr.problem.path else "",
            "bounds": list(cr.bounds), "extra_parameters": cr.extra_parameters, "active": cr.active,
            "monitor_units": {n: cr.problem.system.parameter(n).shown_unit
                              for n in [cr.parameter, *cr.extra_parameters]},
            "switched_from": cr.switched_from or ""})
        branch = None
        try:
            # the writer stores points in batches: a line is printed once what it reports is in the file
            said = (lambda m: writer.say(log, m)) if log else None
            branch = continue_orbits(cr.problem, pvec, start, parameter=cr.parameter, settings=cr.settings,
                                     orbit_settings=cr.orbit_settings, bounds=cr.bounds, callback=on_point, log=said,
                                     extra_parameters=cr.extra_parameters, active=cr.active, events=cr.events,
                                     period_k=period_k, tangent0=tangent0, directions=cr.directions,
                                     switched_from=cr.switched_from)
            store_order()
            writer.set_attrs(coverage=branch.coverage)
            writer.close(branch.status, branch.message)
        except KeyboardInterrupt:
            store_order()
            writer.close(Status.INTERRUPTED, "interrupted by the user; the points so far are stored")
            raise
        except Exception as exc:
            store_order()
            writer.close(Status.FAILED, f"failed: {type(exc).__name__}: {exc}")
            raise
    finally:
        f.close()
    return branch
