"""The shape of a continuation run: its branches, output and start files, settings objects.

Small pieces of a run file's meaning that both the execution (:mod:`hybridcont.runs.runfile`)
and the checks before the work (:mod:`hybridcont.runs.schema`) need: each ``[[branches]]`` table
merged with the top level (:func:`expand_branches`), the output file (:func:`output_path`), the
start file (:func:`start_file`) and its stored point (:func:`stored_start`), and the settings
objects with the run files' defaults (:func:`run_settings`).
"""
from __future__ import annotations

import copy
from pathlib import Path

from ..errors import InputError

__all__ = ["SETTINGS_CORE", "SETTINGS_ORBIT", "resolve_path", "run_settings", "output_path", "start_file",
           "merge_tables", "expand_branches", "stored_start"]

SETTINGS_CORE = {"ds", "ds_min", "ds_max", "max_steps", "newton_tol", "newton_max_iter", "step_grow",
                 "step_shrink", "fast_iterations", "max_angle", "event_tol", "event_max_iter", "detect_folds"}
SETTINGS_ORBIT = {"ntst", "ncol", "adapt_mesh", "max_restarts", "restart_step", "detect_pd", "detect_ns",
                  "profile_every", "stability_tol", "check_validity"}


def resolve_path(base: Path, p) -> Path:
    """``p`` relative to the folder ``base`` (unless absolute)."""
    p = Path(str(p))
    return p if p.is_absolute() else (base / p)


def run_settings(run: dict, direction=1):
    """(ContinuationSettings, OrbitSettings) of a run's ``[settings]`` (with the run files'
    defaults); both check their values."""
    from ..core.continuation import ContinuationSettings
    from ..orbits.driver import OrbitSettings

    sset = dict(run.get("settings", {}))
    unknown = set(sset) - SETTINGS_CORE - SETTINGS_ORBIT
    if unknown:
        raise InputError(f"run file: unknown setting(s) {', '.join(sorted(unknown))}; allowed: "
                         f"{', '.join(sorted(SETTINGS_CORE | SETTINGS_ORBIT))}")
    core = {k: v for k, v in sset.items() if k in SETTINGS_CORE}
    core.setdefault("ds", 0.05)
    core.setdefault("ds_min", 1e-9)
    core.setdefault("ds_max", 0.5)
    core.setdefault("max_steps", 400)
    core.setdefault("newton_max_iter", 15)
    settings = ContinuationSettings(direction=direction, **core)
    orbit_settings = OrbitSettings(**{k: v for k, v in sset.items() if k in SETTINGS_ORBIT})
    return settings, orbit_settings


def output_path(run: dict, out=None) -> Path:
    """The output file of a run: ``out`` (from --out, relative to the current folder) or the run
    file's ``out`` (relative to the run file)."""
    if out is None and run.get("out") is None:
        raise InputError("no output file: give out = \"FILE.h5\" in the run file or --out FILE.h5")
    if out is not None:
        return resolve_path(Path.cwd(), out)
    return resolve_path(Path(run.get("_path", ".")).parent, run["out"])


def start_file(run: dict) -> Path | None:
    """The file a run starts from (``[start] file``), or None."""
    st = run.get("start", {})
    if not isinstance(st, dict) or "file" not in st:
        return None
    return resolve_path(Path(run.get("_path", ".")).parent, st["file"])


def merge_tables(base, over):
    """``base`` with ``over`` merged in, tables recursively (copies)."""
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = merge_tables(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def expand_branches(run: dict) -> list:
    """A run file with ``[[branches]]`` tables is several runs into one file: each table
    overrides the top-level values (name, start, continuation.direction, ...); a branch's own
    ``switch`` replaces the top-level one."""
    items = run.get("branches")
    if not items:
        return [run]
    if not isinstance(items, list) or not all(isinstance(x, dict) for x in items):
        raise InputError("run file: [[branches]] must be a list of tables")
    base = {k: v for k, v in run.items() if k != "branches"}
    out = []
    for i, it in enumerate(items):
        r = merge_tables({k: v for k, v in base.items() if not ("switch" in it and k == "switch")}, it)
        r.setdefault("name", f"{base.get('name', 'branch')}_{i}")
        out.append(r)
    return out


def stored_start(st: dict, problem, base: Path):
    """The point a ``[start]`` table picks in its start file: (path, branch dict, point index,
    profile), the profile checked against ``problem`` (its states, modes, transitions and
    parameters).  InputError (one line, naming the file) when the point or its profile is
    missing or does not fit the problem."""
    from ..io.hdf5 import read_branch, read_profile
    from ..model.units import from_si, parse_quantity

    path = resolve_path(base, st["file"])
    br = read_branch(path, st.get("branch"))
    label = st.get("label")
    idx = st.get("index")
    if idx is None:
        if label is None:
            raise InputError("start from a file needs 'label' (e.g. \"GR\") or 'index'")
        hits = [s for s in br["special"] if s.get("label") == label]
        if not hits:
            have = sorted({str(s.get("label")) for s in br["special"]})
            raise InputError(f"{path}: branch {br['name']} has no special point '{label}'; it has {', '.join(have) or 'none'}")
        if st.get("param") is not None:  # the point with this label nearest to a parameter value
            q = st["param"]
            pname = br["attrs"].get("parameter")
            if isinstance(q, str) and pname in problem.system.parameter_names:
                par = problem.system.parameter(pname)
                q = from_si(parse_quantity(q, par.unit, name="start.param", display_unit=par.shown_unit), par.shown_unit)
            idx = int(min(hits, key=lambda h: abs(float(h["param"]) - float(q)))["index"])
        else:
            n = int(st.get("occurrence", 1))
            if not 1 <= n <= len(hits):
                raise InputError(f"{path}: only {len(hits)} point(s) labelled {label} on branch {br['name']}; "
                                 f"occurrence must be 1..{len(hits)}")
            idx = int(hits[n - 1]["index"])
    prof = read_profile(path, br["name"], int(idx))
    sys_ = problem.system
    where = f"{path}: the profile of point {idx} of branch {br['name']}"
    if len(prof.get("parameters", ())) != len(sys_.parameter_names):
        raise InputError(f"{where} has {len(prof.get('parameters', ()))} parameters; problem {problem.name} has "
                         f"{len(sys_.parameter_names)}: was it written for another problem?")
    if prof["segments"][0].shape[1] != sys_.n:
        raise InputError(f"{where} has {prof['segments'][0].shape[1]} states; problem {problem.name} has {sys_.n}: "
                         f"was it written for another problem?")
    for m, e in zip(prof["modes"], prof["exits"]):
        if m not in sys_.mode_names:
            raise InputError(f"{where} is in mode '{m}', which problem {problem.name} does not have")
        if e is not None and e not in [x.name for x in sys_.modes[m].exits]:
            raise InputError(f"{where} leaves mode {m} by '{e}', which is not one of its transitions")
    return path, br, int(idx), prof
