"""Problems: a hybrid system plus its physical reading.

A :class:`Problem` wraps a :class:`~hybridcont.model.system.HybridSystem` with
everything users see: named parameter sets (e.g. the capsule's ``aluminium``
and ``intestine``), physical *coordinates* (SI expressions of states and
parameters, with the units users type and read), the model time unit in
seconds, which coordinates form an initial condition, how modes are
classified (contact, motion, drive ...), and a problem-specific summary of a
periodic orbit (for the capsule: average velocity Vavg and contact time Tc),
and optionally its measurement model (:class:`~hybridcont.model.measurement.Measurement`:
the recorded channels, the conditions a record sets, the drive channel and the
effects library that ``synth``, ``compare``, ``fit`` and ``diagnose`` read).

**Problem files.**  A problem is a folder holding ``problem.py``, which
defines ``build_problem(**options) -> Problem``, optionally ``monitors.py``
defining ``orbit_monitors(ctx)`` (monitor functions of periodic orbits, see
:class:`hybridcont.orbits.bvp.MonitorContext`), and usually a
``parameters.toml`` with parameter sets::

    [sets.aluminium]
    Mc = "82.42 g"
    k1 = "0.04 kN/m"

:func:`load_problem` imports the file and calls ``build_problem``.

**What plots and summaries show** is declared by the problem, never assumed by
the package.  ``summary_keys`` names the headline scalars of ``orbit_summary``
(the capsule: ``("Vavg", "Tc")``): ``simulate`` prints them, sweeps, basins and
regions store them as columns.  ``plot_spec`` (every key optional; unknown keys
are refused) says what the figures draw:

* ``panels``: time-history panels, ``[("coord", NAME) | ("output", NAME), ...]``
  (default: the first three coordinates);
* ``shade``: mode-tag levels shaded in time histories and coloured in phase
  portraits, ``{factor: {level: (label, colour)}}``;
* ``phase``: the two coordinates of the phase portrait (default: the first two);
* ``phase_lines``: reference lines of the phase portrait,
  ``[(axis, value, label, colour), ...]`` with ``axis`` ``"x"`` or ``"y"`` and
  ``value`` the SI value of that coordinate as a CasADi expression of the
  parameters (or a number), e.g. the capsule's constraints ``G2`` and ``-G3``;
* ``histories``: the coordinates of displacement histories and orbit profiles
  (default: the first two coordinates);
* ``relative``: those of them drawn from their value at the window's start
  (default: the coordinates that depend on a drift state, e.g. a position that
  grows from period to period);
* ``diagram``: the monitors drawn against the continuation parameter when the
  user names none (default: the first monitors of the branch);
* ``time_unit``: the unit time axes are labelled in (``"ms"``, ``"s"``; ``""``
  for the model's own time).  Default: model time when ``time_unit`` is the
  number 1, else ms or s by the forcing period;
* ``regions``: named region classifiers of ``plot --regions``
  (:mod:`hybridcont.explore.regions`) by the sign of a headline quantity,
  ``{name: {"quantity": Q, "positive": ..., "negative": ..., "zero": ...,
  "both": ..., "tol": ...}}`` (all but ``quantity`` optional): the class
  names of attractors with Q > tol, Q < -tol, |Q| <= tol and of samples
  where positive and negative ones coexist; ``tol`` in Q's unit.  The
  capsule's ``progression``: ``{"quantity": "Vavg", "positive": "forward",
  "negative": "backward", "zero": "none", "tol": 1e-3}``.  Without a
  declaration ``sign:Q`` classifies by any headline quantity Q.
"""
from __future__ import annotations

import importlib.util
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping

import casadi as ca
import numpy as np

from ..errors import HybridContError, InputError, ProblemDefinitionError
from .system import HybridSystem
from .units import parse_quantity

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover
    import tomli as tomllib

__all__ = ["Coordinate", "Problem", "load_problem", "read_parameter_file", "read_toml", "user_code_error"]


@dataclass(frozen=True)
class Coordinate:
    """A physical quantity: SI ``expr`` of the states and parameters (the
    system's ``z`` and ``p`` symbols), its SI ``unit`` and ``display_unit``."""

    name: str
    expr: object
    unit: str = ""
    display_unit: str | None = None
    description: str = ""

    @property
    def shown_unit(self):
        return self.unit if self.display_unit is None else self.display_unit


@dataclass
class Problem:
    """A hybrid system with its physical reading (see the module docstring)."""

    system: HybridSystem
    name: str = ""
    parameter_sets: dict = field(default_factory=dict)
    set_label: str = "params"
    default_set: str | None = None
    time_unit: object = 1.0  # seconds per model time unit: number or SX of p
    coordinates: dict = field(default_factory=dict)  # name -> Coordinate
    initial_coordinates: tuple = ()  # names that define an initial state (others default to 0)
    initial_defaults: dict = field(default_factory=dict)
    mode_tags: Callable | None = None  # mode name -> dict of tags
    orbit_summary: Callable | None = None  # (problem, steady, pvec) -> dict
    orbit_monitors: Callable | None = None  # (MonitorContext) -> {name: (expr, display unit)}
    plot_spec: dict = field(default_factory=dict)  # see the module docstring
    summary_keys: tuple = ()  # headline scalars of orbit_summary (printed, stored by sweeps and basins)
    user_parameters: tuple = ()  # parameters listed first in help texts
    path: Path | None = None
    options: dict = field(default_factory=dict)
    measurement: object = None  # a hybridcont.model.measurement.Measurement (what the rig records)

    def __post_init__(self):
        if not self.name:
            self.name = self.system.name
        sys_ = self.system
        if not self.coordinates:  # no physical reading declared: the states are the coordinates
            self.coordinates = {n: Coordinate(n, sys_.z[i], description=f"state {n}")
                                for i, n in enumerate(sys_.state_names)}
        for nm in self.initial_coordinates:
            if nm not in self.coordinates:
                raise ProblemDefinitionError(f"problem {self.name}: initial coordinate '{nm}' is not a coordinate")
        for sname, vals in self.parameter_sets.items():
            for k in vals:
                if k not in sys_.parameter_names:
                    raise ProblemDefinitionError(f"problem {self.name}: parameter set '{sname}' sets unknown parameter '{k}'")
        unknown = set(self.plot_spec) - _PLOT_KEYS
        if unknown:
            raise ProblemDefinitionError(f"problem {self.name}: unknown plot_spec key(s) {', '.join(sorted(unknown))}; "
                                         f"allowed: {', '.join(sorted(_PLOT_KEYS))}")
        for key in ("phase", "histories", "relative"):
            for nm in self.plot_spec.get(key, ()):
                if nm not in self.coordinates:
                    raise ProblemDefinitionError(f"problem {self.name}: plot_spec['{key}'] names '{nm}', which is not "
                                                 f"a coordinate; coordinates: {', '.join(self.coordinates)}")
        for kind, nm in self.plot_spec.get("panels", ()):
            known = self.coordinates if kind == "coord" else sys_.output_names if kind == "output" else None
            if known is None or nm not in known:
                raise ProblemDefinitionError(f"problem {self.name}: plot_spec panel ({kind!r}, {nm!r}) is neither a "
                                             f"coordinate ('coord') nor an output ('output') of the problem")
        _check_regions_spec(self)
        self._fcache = {}
        if self.measurement is not None:
            from .measurement import Measurement

            if not isinstance(self.measurement, Measurement):
                raise ProblemDefinitionError(f"problem {self.name}: measurement must be a Measurement "
                                             f"(hybridcont.model.measurement), got {type(self.measurement).__name__}")
            self.measurement.validate(self)

    # ---- parameters ----------------------------------------------------------
    def parameter_values(self, set_name: str | None = None, overrides: Mapping[str, object] | None = None,
                         *, parameter_file: str | Path | None = None) -> dict:
        """SI parameter values: defaults < parameter set < parameter file < overrides.

        ``overrides`` values may be numbers (SI) or strings with units
        ("172.4mN"); an alias such as ``f`` for the period is converted.
        Every value is range-checked (InputError on a bad value)."""
        sys_ = self.system
        vals = {q.name: q.default for q in sys_.parameters}
        name = set_name if set_name is not None else self.default_set
        if name is not None:
            if name not in self.parameter_sets:
                known = ", ".join(self.parameter_sets) or "none"
                raise InputError(f"unknown {self.set_label} '{name}' for problem {self.name}; known: {known}")
            vals.update(self.parameter_sets[name])
        if parameter_file is not None:
            vals.update(read_parameter_file(parameter_file, self))
        for k, v in (overrides or {}).items():
            pname, val = self.parse_parameter(k, v)
            vals[pname] = val
        for q in sys_.parameters:
            if vals.get(q.name) is None:
                raise InputError(f"parameter {q.name} of problem {self.name} has no value; give it with --{q.name} VALUE")
            q.check(float(vals[q.name]))
        return {k: float(v) for k, v in vals.items()}

    def parse_parameter(self, key: str, value):
        """Map a user-given (name, value) to (parameter name, SI value); handles aliases."""
        sys_ = self.system
        for q in sys_.parameters:
            if q.name == key:
                v = parse_quantity(value, q.unit, name=key, display_unit=q.shown_unit) if isinstance(value, str) else float(value)
                return q.name, q.check(v)
            if key in q.aliases:
                unit, conv = q.aliases[key]
                v = parse_quantity(value, unit, name=key) if isinstance(value, str) else float(value)
                if not (math.isfinite(v) and v != 0):
                    raise InputError(f"{key} = {value} cannot be converted to {q.name}; give a non-zero finite value")
                return q.name, q.check(float(conv(v)), source=f"from {key}")
        names = list(sys_.parameter_names) + [a for q in sys_.parameters for a in q.aliases]
        raise InputError(f"unknown parameter '{key}' of problem {self.name}; known: {', '.join(names)}")

    def pvec(self, values: Mapping[str, float]) -> np.ndarray:
        return self.system.param_vector(values)

    # ---- coordinates ---------------------------------------------------------
    def _coord_fun(self, names):
        key = tuple(names)
        f = self._fcache.get(key)
        if f is None:
            sys_ = self.system
            exprs = [ca.SX(self.coordinates[n].expr) if isinstance(self.coordinates[n].expr, (int, float))
                     else self.coordinates[n].expr for n in names]
            f = ca.Function("coords", [sys_.z, sys_.p], [ca.vertcat(*exprs)])
            self._fcache[key] = f
        return f

    def coordinate_values(self, Z, pvec, names=None) -> dict:
        """SI values of coordinates at states ``Z`` (one per row, or a single state)."""
        names = list(self.coordinates) if names is None else list(names)
        Z = np.atleast_2d(np.asarray(Z, float))
        f = self._coord_fun(names).map(len(Z))
        vals = np.array(f(Z.T, np.tile(np.asarray(pvec, float)[:, None], (1, len(Z))))).reshape(len(names), len(Z))
        return {n: vals[i] for i, n in enumerate(names)}

    def seconds(self, pvec) -> float:
        """Seconds per model time unit."""
        tu = self.time_unit
        if isinstance(tu, (int, float)):
            return float(tu)
        return float(ca.Function("tu", [self.system.p], [tu])(pvec))

    def initial_state(self, spec: Mapping[str, object], pvec) -> np.ndarray:
        """Model state from physical initial coordinates (names of ``initial_coordinates``;
        values SI numbers or strings with units; unspecified ones take their defaults)."""
        sys_ = self.system
        names = list(self.initial_coordinates)
        if not names:
            names = list(sys_.state_names)
        vals = {n: float(self.initial_defaults.get(n, 0.0)) for n in names}
        for k, v in spec.items():
            if k not in names:
                allowed = ", ".join(names)
                raise InputError(f"unknown initial coordinate '{k}' for problem {self.name}; use {allowed}")
            if isinstance(v, str):
                c = self.coordinates.get(k)
                unit = c.unit if c else ""
                disp = c.shown_unit if c else ""
                vals[k] = parse_quantity(v, unit, name=k, display_unit=disp)
            else:
                vals[k] = float(v)
        if not self.initial_coordinates:
            return np.array([vals[n] for n in sys_.state_names])
        f = self._coord_fun(names)
        J = np.array(ca.Function("J", [sys_.z, sys_.p], [ca.jacobian(f(sys_.z, sys_.p), sys_.z)])(np.zeros(sys_.n), pvec))
        c0 = np.array(f(np.zeros(sys_.n), pvec)).ravel()
        if J.shape[0] != sys_.n or abs(np.linalg.det(J)) < 1e-300:
            raise ProblemDefinitionError(f"problem {self.name}: initial coordinates {names} do not determine the state")
        rhs = np.array([vals[n] for n in names]) - c0
        return np.linalg.solve(J, rhs)

    # ---- what figures and summaries show (see the module docstring) ----------
    def phase_coordinates(self) -> list:
        """The two coordinates of phase portraits (fewer if the problem has fewer)."""
        return list(self.plot_spec.get("phase") or [c for c in self.coordinates][:2])

    def history_coordinates(self) -> list:
        """Coordinates of displacement histories and orbit profiles."""
        return list(self.plot_spec.get("histories") or list(self.coordinates)[:2])

    def relative_coordinates(self) -> list:
        """Coordinates drawn from their value at a window's start: declared, or those that
        depend on a drift state (a state that is not periodic over an orbit)."""
        if "relative" in self.plot_spec:
            return list(self.plot_spec["relative"])
        sys_ = self.system
        drift = [i for i, per in enumerate(sys_.periodic_mask) if not per]
        out = []
        for nm, c in self.coordinates.items():
            expr = ca.SX(c.expr) if isinstance(c.expr, (int, float)) else c.expr
            if drift and any(ca.depends_on(expr, sys_.z[i]) for i in drift):
                out.append(nm)
        return out

    def phase_lines(self, pvec) -> list:
        """Reference lines of phase portraits: (axis, SI value, label, colour)."""
        out = []
        for axis, value, label, colour in self.plot_spec.get("phase_lines", ()):
            if isinstance(value, (int, float)):
                v = float(value)
            else:
                v = float(ca.Function("line", [self.system.p], [value])(pvec))
            out.append((axis, v, label, colour))
        return out

    def diagram_monitors(self, available) -> list:
        """Monitors drawn against the continuation parameter when none is named."""
        avail = list(available)
        chosen = [m for m in self.plot_spec.get("diagram", ()) if m in avail]
        return chosen or avail[:1]

    def time_axis(self, pvec) -> tuple:
        """(factor, unit): model time times ``factor`` is time in ``unit`` ('' = model time)."""
        unit = self.plot_spec.get("time_unit")
        tu = self.time_unit
        if unit is None:
            if isinstance(tu, (int, float)) and float(tu) == 1.0:
                return 1.0, ""
            pf = self.system.period_function()
            period_s = float(pf(pvec)) * self.seconds(pvec) if pf is not None else 1.0
            unit = "ms" if period_s < 1.0 else "s"
        if unit == "":
            return 1.0, ""
        from .units import si_factor

        return self.seconds(pvec) / si_factor(unit), unit

    def headline(self, summary: Mapping) -> dict:
        """The headline scalars of an orbit summary: ``summary_keys``, or (none declared) every
        finite number the summary holds."""
        keys = self.summary_keys or [k for k, v in summary.items()
                                     if isinstance(v, (int, float)) and not isinstance(v, bool)
                                     and k not in _GENERIC_SUMMARY]
        return {k: summary[k] for k in keys if k in summary}

    def title_parameters(self) -> list:
        """Parameters named in plot titles: ``user_parameters``, or, when the problem lists none,
        all of its parameters (at most eight)."""
        return list(self.user_parameters) or list(self.system.parameter_names)[:8]

    def tags(self, mode: str) -> dict:
        if self.mode_tags is None:
            lv = self.system.modes[mode].levels
            return dict(lv) if lv is not None else {"mode": mode}
        return self.mode_tags(mode)

    def summarize(self, steady, pvec) -> dict:
        """Summary of a periodic steady state (generic part plus the problem's own)."""
        sec = self.seconds(pvec)
        out = {
            "period_k": steady.k,
            "steady_error": steady.error,
            "orbit_period_s": steady.period * sec,
            "mode_sequence": _compress(steady.mode_sequence),
        }
        if self.orbit_summary is not None:
            out.update(self.orbit_summary(self, steady, pvec))
        return out


_PLOT_KEYS = {"panels", "shade", "phase", "phase_lines", "histories", "relative", "diagram", "time_unit", "regions"}
_REGION_KEYS = {"quantity", "positive", "negative", "zero", "both", "tol"}


def _check_regions_spec(problem):
    """plot_spec["regions"]: {name: {quantity, positive, negative, zero, both, tol}} (see the module docstring)."""
    spec = problem.plot_spec.get("regions", {})
    where = f"problem {problem.name}: plot_spec['regions']"
    if not isinstance(spec, Mapping):
        raise ProblemDefinitionError(f"{where} must be a dict name -> {{'quantity': ..., ...}}")
    for name, d in spec.items():
        if not isinstance(name, str) or not name or name == "multistability" or name.startswith("sign:"):
            raise ProblemDefinitionError(f"{where}: {name!r} is not a valid classifier name (multistability and "
                                         f"sign:<quantity> are built in)")
        if not isinstance(d, Mapping) or "quantity" not in d:
            raise ProblemDefinitionError(f"{where}['{name}'] must be a dict with at least 'quantity'")
        bad = set(d) - _REGION_KEYS
        if bad:
            raise ProblemDefinitionError(f"{where}['{name}']: unknown key(s) {', '.join(sorted(bad))}; "
                                         f"allowed: {', '.join(sorted(_REGION_KEYS))}")
        q = d["quantity"]
        if problem.summary_keys and q not in problem.summary_keys:
            raise ProblemDefinitionError(f"{where}['{name}']: quantity '{q}' is not one of summary_keys "
                                         f"({', '.join(problem.summary_keys)})")
        for k in ("quantity", "positive", "negative", "zero", "both"):
            if k in d and not (isinstance(d[k], str) and d[k]):
                raise ProblemDefinitionError(f"{where}['{name}']: {k} must be a non-empty string")
        tol = d.get("tol")
        if tol is not None and (isinstance(tol, bool) or not isinstance(tol, (int, float))
                                or not (math.isfinite(tol) and tol >= 0)):
            raise ProblemDefinitionError(f"{where}['{name}']: tol must be a non-negative number (got {tol!r})")
_GENERIC_SUMMARY = {"period_k", "steady_error", "orbit_period_s"}


def _compress(seq):
    out = []
    for m in seq:
        if not out or out[-1] != m:
            out.append(m)
    return out


# --------------------------------------------------------------------------
# files
# --------------------------------------------------------------------------
def read_toml(path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise InputError(f"file {path} does not exist; check the path")
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{path}: not valid TOML ({exc}); fix the file") from None


def read_parameter_file(path, problem: Problem) -> dict:
    """Read a parameter file: a TOML table ``[parameters]`` (or top-level keys) of
    values with units, e.g. ``mu = 0.31`` or ``k1 = "0.04 kN/m"``.  Returns SI values."""
    data = read_toml(path)
    table = data.get("parameters", data)
    if not isinstance(table, dict):
        raise InputError(f"{path}: [parameters] must be a table of name = value")
    out = {}
    for k, v in table.items():
        if isinstance(v, dict):
            continue
        if not isinstance(v, (int, float, str)):
            raise InputError(f"{path}: parameter {k} has value {v!r}; give a number or a string with a unit")
        try:
            name, val = problem.parse_parameter(k, v if isinstance(v, str) else float(v))
        except InputError as exc:
            raise InputError(f"{path}: {exc}") from None
        out[name] = val
    return out


def parameter_sets_from_toml(path, system: HybridSystem) -> dict:
    """Parameter sets from ``[sets.NAME]`` tables of a TOML file (values with units)."""
    data = read_toml(path)
    sets = data.get("sets", {})
    out = {}
    for sname, table in sets.items():
        vals = {}
        for k, v in table.items():
            q = system.parameter(k)
            vals[k] = parse_quantity(v, q.unit, name=f"{sname}.{k}", display_unit=q.shown_unit) if isinstance(v, str) else float(v)
        out[sname] = vals
    return out


#: folders of the problems loaded in this process: frames of files inside them are the user's code
_PROBLEM_FOLDERS: set = set()
_PACKAGE_DIR = Path(__file__).resolve().parents[1]


def _frames(tb):
    out = []
    while tb is not None:
        out.append((tb.tb_frame.f_code.co_filename, tb.tb_lineno, tb.tb_frame.f_code.co_name))
        tb = tb.tb_next
    return out


def _in_folder(filename, folders) -> bool:
    try:
        f = Path(filename).resolve()
    except (OSError, ValueError):
        return False
    return any(d == f.parent or d in f.parents for d in folders)


def _source_line(filename, lineno) -> str:
    import linecache

    return linecache.getline(filename, lineno).strip()


def _describe_user_frame(exc, filename, lineno, func) -> str:
    src = _source_line(filename, lineno)
    what = f"{type(exc).__name__}: {exc}".strip().rstrip(":")
    where = f"{filename}, line {lineno}" + (f", in {func}" if func and func != "<module>" else "")
    first = what.splitlines()[0] if what else type(exc).__name__
    return f"{where}: {first}" + (f" [{src}]" if src else "")


def user_code_error(exc, folders=None, *, strict: bool = True) -> str | None:
    """The one-line report of an exception raised by a user's problem code, or None.

    Looks through the traceback for the innermost frame in a loaded problem's folder
    (``problem.py``, ``monitors.py``, ``effects.py`` ...) and names that file and line, with its
    source text.  With ``strict`` (used for errors after loading), the exception counts as the
    user's only when no frame of hybridcont itself lies deeper (else it is hybridcont's bug)."""
    folders = {Path(d).resolve() for d in (folders if folders is not None else _PROBLEM_FOLDERS)}
    if not folders:
        return None
    frames = _frames(exc.__traceback__)
    if isinstance(exc, SyntaxError) and exc.filename and _in_folder(exc.filename, folders):
        return (f"{exc.filename}, line {exc.lineno}: SyntaxError: {exc.msg}"
                + (f" [{exc.text.strip()}]" if exc.text else ""))
    idx = [i for i, (fn, _, _) in enumerate(frames) if _in_folder(fn, folders)]
    if not idx:
        return None
    i = idx[-1]
    if strict and any(_in_folder(fn, {_PACKAGE_DIR}) for fn, _, _ in frames[i + 1:]):
        return None
    return _describe_user_frame(exc, *frames[i])


def _user_error(exc, file, what):
    folder = {file.parent.resolve()}
    msg = user_code_error(exc, folder, strict=False)
    if msg is None:
        msg = f"{file}: {type(exc).__name__}: {exc}".splitlines()[0]
    return ProblemDefinitionError(f"{what}: {msg}; fix the problem file")


def load_problem(path, **options) -> Problem:
    """Load a problem folder (or its ``problem.py``) and build it with ``options``.

    An error in the problem's own code (while importing the file, in ``build_problem``, in
    ``monitors.py``) is a :class:`ProblemDefinitionError` naming the user's file and line."""
    import inspect

    p = Path(path)
    file = p / "problem.py" if p.is_dir() else p
    if not file.is_file():
        raise InputError(f"no problem file at {file}; give a folder holding problem.py (e.g. problems/capsule)")
    _PROBLEM_FOLDERS.add(file.parent.resolve())
    modname = f"hybridcont_problem_{abs(hash(str(file.resolve())))}"
    spec = importlib.util.spec_from_file_location(modname, file)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[modname] = mod
    try:
        spec.loader.exec_module(mod)
    except HybridContError:
        raise
    except Exception as exc:
        raise _user_error(exc, file, "cannot load the problem file") from None
    build = getattr(mod, "build_problem", None)
    if build is None or not callable(build):
        raise ProblemDefinitionError(f"{file}: defines no build_problem(**options) function; add one returning a Problem")
    try:
        inspect.signature(build).bind(**options)
    except TypeError as exc:
        raise InputError(f"{file}: build_problem() does not accept these options ({exc}); "
                         f"options given: {', '.join(options) or 'none'}") from None
    except ValueError:  # no signature (a builtin): let the call decide
        pass
    try:
        prob = build(**options)
    except HybridContError:
        raise
    except Exception as exc:
        raise _user_error(exc, file, "build_problem() failed") from None
    if not isinstance(prob, Problem):
        raise ProblemDefinitionError(f"{file}: build_problem() returned {type(prob).__name__}, not a Problem")
    prob.path = file.parent
    mon_file = file.parent / "monitors.py"
    if prob.orbit_monitors is None and mon_file.is_file():
        mspec = importlib.util.spec_from_file_location(modname + "_monitors", mon_file)
        mmod = importlib.util.module_from_spec(mspec)
        try:
            mspec.loader.exec_module(mmod)
        except HybridContError:
            raise
        except Exception as exc:
            raise _user_error(exc, mon_file, "cannot load monitors.py") from None
        prob.orbit_monitors = getattr(mmod, "orbit_monitors", None)
    if prob.orbit_monitors is None:
        prob.orbit_monitors = default_orbit_monitors(prob)
    return prob


def default_orbit_monitors(problem: Problem):
    """The monitors of a problem folder without ``monitors.py``: the largest and the smallest
    value over the orbit of every coordinate that does not depend on a drift state (as AUTO
    prints MAX/MIN of each component), ``<name>_max`` / ``<name>_min`` in the coordinate's
    display unit, taken on the collocation polynomials at 32 points per mesh interval (exact at
    segment ends; inside within 1 - cos(pi / (32 ntst)) of the orbit's extent plus the collocation
    error).  None when every coordinate drifts."""
    from .units import si_factor

    drift = set(problem.relative_coordinates())
    names = [n for n in problem.coordinates if n not in drift]
    if not names:
        return None
    units = [problem.coordinates[n].shown_unit for n in names]
    factors = [1.0 / si_factor(u) for u in units]

    def orbit_monitors(ctx):
        f = problem._coord_fun(names)
        cols = []
        for i in range(ctx.S):
            X = ctx.fine_values(i, 32)
            npts = X.shape[1]
            cols.append(f.map(npts)(X, ca.repmat(ctx.p, 1, npts)))
        C = ca.horzcat(*cols)
        out = {}
        for j, (n, u) in enumerate(zip(names, units)):
            out[f"{n}_max"] = (ca.mmax(C[j, :]) * factors[j], u)
            out[f"{n}_min"] = (ca.mmin(C[j, :]) * factors[j], u)
        return out

    return orbit_monitors
