"""Hybrid dynamical systems: states, parameters, modes, guards, transitions.

A :class:`HybridSystem` is the mathematical object every other module works
on.  It is built with a :class:`SystemBuilder`::

    b = SystemBuilder("bouncing_ball")
    x, v = b.states("x v")
    g, e = b.parameters(Parameter("g", 9.81, unit="m/s^2", bounds=(0, None)),
                        Parameter("e", 0.8, bounds=(0, 1)))
    b.mode("flight", [v, -g])
    b.guard("floor", x)
    b.transition("floor", direction=-1, source="flight", target="flight",
                 reset={"v": -e * v})
    system = b.build()

Vector fields, guards and resets are CasADi ``SX`` expressions of the
states and parameters.  A *guard* is a scalar expression ``g(z, p)``; a
transition fires when ``g`` crosses zero in its ``direction`` (+1: from
negative to positive, -1: from positive to negative, 0: either way).  Inside
the source mode the guard is therefore on the non-firing side, which also
defines the mode's domain; extra domain conditions ``h(z, p) >= 0`` can be
declared with :meth:`SystemBuilder.domain` (e.g. the drive-off phase of a
switched forcing, ``s - D T >= 0``), and equality constraints with
``domain(..., equality=True)`` (a sticking phase ``vc = 0``).

**Factor products.**  Modes can be declared as the product of discrete
factors (``b.factor("contact", ["NC", "Ck2", "Ck3"])`` ...).  Mode names are
then the levels joined by ``-`` (``"NC-Vc0-ON"``), the vector field is a
function of a :class:`ModeLevels` mapping, and a transition changes one
factor: ``source={"contact": "NC"}, target={"contact": "Ck2"}`` applies to
every mode whose contact level is NC, whatever the other factors.  Guards,
resets and domains may be callables of the mode levels, so a guard such as
"the interaction force reaches the friction limit" can depend on the contact
and drive state.

The definition is checked by :meth:`SystemBuilder.build`: unknown modes,
levels, states or parameters, expressions that use undeclared symbols, wrong
dimensions, and modes with no way out raise :class:`ProblemDefinitionError`
naming the offending item.  A system with one mode and only a time reset is
a smooth (forced) ODE.
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import Callable, Mapping, Sequence

import casadi as ca
import numpy as np

from ..errors import InputError, ProblemDefinitionError

__all__ = [
    "FlowStructure",
    "ModeFlow",
    "Parameter",
    "State",
    "ModeLevels",
    "Mode",
    "Exit",
    "HybridSystem",
    "SystemBuilder",
]


# --------------------------------------------------------------------------
# declarations
# --------------------------------------------------------------------------
@dataclass(frozen=True)
class Parameter:
    """A named model parameter.

    ``default`` and ``bounds`` are in SI units (``unit`` is the SI unit,
    e.g. ``"N/m"``); ``display_unit`` is what users type and read (e.g.
    ``"kN/m"``).  Bounds are open when ``strict`` (the default) and ``None``
    means unbounded.  ``aliases`` maps another name to ``(unit, to_value)``:
    e.g. a period ``T`` can be given as a frequency ``f`` in Hz with
    ``aliases={"f": ("Hz", lambda f: 1 / f)}``.
    """

    name: str
    default: float | None = None
    unit: str = ""
    bounds: tuple = (None, None)
    display_unit: str | None = None
    description: str = ""
    strict: bool = True
    aliases: Mapping[str, tuple] = field(default_factory=dict)

    @property
    def shown_unit(self) -> str:
        return self.unit if self.display_unit is None else self.display_unit

    def check(self, value: float, *, source: str = "") -> float:
        """Return ``value`` if it lies within the bounds, else raise InputError."""
        from .units import from_si

        where = f" ({source})" if source else ""
        if value is None or not math.isfinite(float(value)):
            raise InputError(f"parameter {self.name}{where}: value {value!r} is not a finite number; give a number"
                             + (f" in {self.shown_unit}" if self.shown_unit else ""))
        lo, hi = self.bounds
        u = self.shown_unit

        def show(x):
            return f"{from_si(x, u):g}{(' ' + u) if u else ''}"

        bad = False
        if lo is not None and (value <= lo if self.strict else value < lo):
            bad = True
        if hi is not None and (value >= hi if self.strict else value > hi):
            bad = True
        if bad:
            lo_s = "-inf" if lo is None else show(lo)
            hi_s = "inf" if hi is None else show(hi)
            br = ("(", ")") if self.strict else ("[", "]")
            raise InputError(f"parameter {self.name}{where} = {show(value)} is out of range "
                             f"{br[0]}{lo_s}, {hi_s}{br[1]}; choose a value inside it")
        return float(value)


@dataclass(frozen=True)
class State:
    """A state variable.  ``periodic=False`` marks a drift coordinate (e.g. the
    capsule position): it does not feed back into the dynamics, is excluded from
    periodicity, Poincare comparisons and stability."""

    name: str
    periodic: bool = True
    description: str = ""


class ModeLevels(Mapping):
    """Read-only mapping factor -> level of one product mode (``m["contact"] == "NC"``)."""

    def __init__(self, levels: Mapping[str, str]):
        self._d = dict(levels)

    def __getitem__(self, k):
        return self._d[k]

    def __iter__(self):
        return iter(self._d)

    def __len__(self):
        return len(self._d)

    def __repr__(self):
        return f"ModeLevels({self._d})"


@dataclass
class Exit:
    """One way out of a mode: guard ``expr`` crossing zero in ``direction``
    leads to mode ``target`` after ``reset`` (state expressions, identity if None)."""

    name: str  # transition name (unique within the source mode)
    guard: str  # guard name
    expr: ca.SX
    direction: int
    target: str
    reset: ca.SX | None  # full state vector after the jump, or None = identity


@dataclass
class Mode:
    name: str
    rhs: ca.SX
    levels: ModeLevels | None = None
    exits: list = field(default_factory=list)
    domain: list = field(default_factory=list)  # expressions h >= 0
    domain_eq: list = field(default_factory=list)  # expressions h == 0
    terminal: bool = False
    outputs: dict = field(default_factory=dict)  # name -> SX scalar


# --------------------------------------------------------------------------
# the system
# --------------------------------------------------------------------------
class HybridSystem:
    """A validated hybrid system with compiled CasADi functions.

    Attributes: ``states`` (list of :class:`State`), ``parameters`` (list of
    :class:`Parameter`), ``modes`` (dict name -> :class:`Mode`), ``z`` and
    ``p`` (the CasADi symbols), ``poincare`` (the name of the transition that
    defines the Poincare section, e.g. the start of each forcing period) and
    ``period`` (an SX expression of the forcing period, or None).
    """

    def __init__(self, name, states, parameters, z, p, modes, *, poincare=None, period=None,
                 output_names=(), factors=None, description="", output_units=None):
        self.name = name
        self.description = description
        self.states = list(states)
        self.parameters = list(parameters)
        self.z = z
        self.p = p
        self.modes = dict(modes)
        self.poincare = poincare
        self.period = period
        self.output_names = list(output_names)
        self.output_units = dict(output_units or {})  # name -> (SI unit, display unit)
        self.factors = dict(factors or {})
        self._fun_cache = {}
        self._num_cache = {}

    # ---- names and vectors ------------------------------------------------
    @property
    def n(self) -> int:
        return len(self.states)

    @property
    def state_names(self) -> list:
        return [s.name for s in self.states]

    @property
    def parameter_names(self) -> list:
        return [q.name for q in self.parameters]

    @property
    def mode_names(self) -> list:
        return list(self.modes)

    @property
    def periodic_mask(self) -> np.ndarray:
        return np.array([s.periodic for s in self.states], dtype=bool)

    def state_index(self, name: str) -> int:
        try:
            return self.state_names.index(name)
        except ValueError:
            raise InputError(f"unknown state '{name}' of system {self.name}; known states: "
                             f"{', '.join(self.state_names)}") from None

    def parameter(self, name: str) -> Parameter:
        for q in self.parameters:
            if q.name == name:
                return q
        raise InputError(f"unknown parameter '{name}' of system {self.name}; known parameters: "
                         f"{', '.join(self.parameter_names)}")

    def mode(self, name: str) -> Mode:
        try:
            return self.modes[name]
        except KeyError:
            raise InputError(f"unknown mode '{name}' of system {self.name}; known modes: "
                             f"{', '.join(self.modes)}") from None

    def param_vector(self, values: Mapping[str, float] | None = None, **kw) -> np.ndarray:
        """Parameter vector in declaration order: defaults overridden by ``values``.

        Unknown names raise InputError; every value is range-checked.
        """
        vals = dict(values or {})
        vals.update(kw)
        for k in vals:
            if k not in self.parameter_names:
                self.parameter(k)  # raises
        out = []
        for q in self.parameters:
            v = vals.get(q.name, q.default)
            if v is None:
                raise InputError(f"parameter {q.name} of system {self.name} has no default; give a value for it")
            out.append(q.check(float(v)))
        return np.array(out, dtype=float)

    def param_dict(self, pvec) -> dict:
        return {q.name: float(v) for q, v in zip(self.parameters, np.asarray(pvec, float))}

    # ---- compiled functions ----------------------------------------------
    def _fun(self, key, builder):
        f = self._fun_cache.get(key)
        if f is None:
            f = builder()
            self._fun_cache[key] = f
        return f

    def rhs_function(self, mode: str) -> ca.Function:
        """CasADi Function (z, p) -> zdot of ``mode``."""
        m = self.mode(mode)
        return self._fun(("rhs", mode), lambda: ca.Function(f"f_{_cname(mode)}", [self.z, self.p], [m.rhs], ["z", "p"], ["zdot"]))

    def guard_function(self, mode: str) -> ca.Function:
        """CasADi Function (z, p) -> (g, dg, ddg): all exit guards of ``mode``,
        their first and second time derivatives along the mode's flow."""
        m = self.mode(mode)

        def build():
            if not m.exits:
                g = ca.SX(0, 1)
            else:
                g = ca.vertcat(*[e.expr for e in m.exits])
            dg = ca.jtimes(g, self.z, m.rhs) if m.exits else ca.SX(0, 1)
            ddg = ca.jtimes(dg, self.z, m.rhs) if m.exits else ca.SX(0, 1)
            return ca.Function(f"g_{_cname(mode)}", [self.z, self.p], [g, dg, ddg], ["z", "p"], ["g", "dg", "ddg"])

        return self._fun(("guard", mode), build)

    def domain_function(self, mode: str) -> ca.Function:
        m = self.mode(mode)

        def build():
            h = ca.vertcat(*m.domain) if m.domain else ca.SX(0, 1)
            he = ca.vertcat(*m.domain_eq) if m.domain_eq else ca.SX(0, 1)
            return ca.Function(f"d_{_cname(mode)}", [self.z, self.p], [h, he])

        return self._fun(("domain", mode), build)

    def reset_function(self, mode: str, exit_index: int) -> ca.Function:
        """CasADi Function (z, p) -> z+ of the given exit."""
        m = self.mode(mode)
        e = m.exits[exit_index]
        r = self.z if e.reset is None else e.reset
        return self._fun(("reset", mode, exit_index), lambda: ca.Function(f"r_{_cname(mode)}_{exit_index}", [self.z, self.p], [r]))

    def output_function(self, mode: str) -> ca.Function:
        """CasADi Function (z, p) -> vector of the named outputs in ``mode``."""
        m = self.mode(mode)

        def build():
            outs = [m.outputs[nm] for nm in self.output_names]
            v = ca.vertcat(*outs) if outs else ca.SX(0, 1)
            return ca.Function(f"o_{_cname(mode)}", [self.z, self.p], [v])

        return self._fun(("out", mode), build)

    def period_function(self) -> ca.Function | None:
        if self.period is None:
            return None
        return self._fun(("period",), lambda: ca.Function("period", [self.p], [self.period]))

    def flow_structure(self) -> "FlowStructure":
        """How each mode's flow can be computed, read from its CasADi expressions (cached).

        The sines and cosines in the vector fields and guards whose arguments ``a(z, p)``
        are affine in the states (a forcing phase, an embedded time) are replaced by the
        states ``u = cos a``, ``v = sin a`` of linear oscillators appended to the state
        (``u' = -a' v``, ``v' = a' u``, valid in every mode where ``a' = da/dt`` does not
        depend on the states).  A mode is then ``"exact"`` when its extended field is affine
        in the extended state and its guards are linear in it (a matrix-exponential flow),
        ``"curved"`` when the extended field is affine but a guard is not (the guards are
        evaluated on the exact flow), and ``"series"`` otherwise (a general field: Taylor
        series integration).  See :class:`FlowStructure`."""
        key = ("flow_structure",)
        fs = self._fun_cache.get(key)
        if fs is None:
            fs = _flow_structure(self)
            self._fun_cache[key] = fs
        return fs

    def is_affine(self, mode: str) -> bool:
        """True if the mode's vector field is affine in z and all its guards are linear in z."""
        key = ("affine", mode)
        if key not in self._fun_cache:
            m = self.mode(mode)
            J = ca.jacobian(m.rhs, self.z)
            ok = not ca.depends_on(J, self.z)
            for e in m.exits:
                if ca.depends_on(ca.jacobian(e.expr, self.z), self.z):
                    ok = False
            self._fun_cache[key] = ok
        return self._fun_cache[key]

    def affine_function(self, mode: str) -> ca.Function:
        """CasADi Function p -> (A, b, C, d) with zdot = A z + b and guards g = C z + d
        (only valid when :meth:`is_affine`)."""
        m = self.mode(mode)

        def build():
            zero = ca.DM.zeros(self.n)
            A = ca.jacobian(m.rhs, self.z)
            b = ca.substitute(m.rhs, self.z, zero)
            if m.exits:
                g = ca.vertcat(*[e.expr for e in m.exits])
                C = ca.jacobian(g, self.z)
                d = ca.substitute(g, self.z, zero)
            else:
                C = ca.SX(0, self.n)
                d = ca.SX(0, 1)
            return ca.Function(f"ab_{_cname(mode)}", [self.p], [ca.densify(A), ca.densify(b), ca.densify(C), ca.densify(d)])

        return self._fun(("affine", mode, "f"), build)

    def affine_numeric(self, mode: str, pvec: np.ndarray):
        """Numeric (A, b, C, d) of an affine mode at parameter vector ``pvec`` (cached)."""
        key = (mode, pvec.tobytes())
        r = self._num_cache.get(key)
        if r is None:
            A, b, C, d = self.affine_function(mode)(pvec)
            r = (np.array(A), np.array(b).ravel(), np.array(C).reshape(-1, self.n), np.array(d).ravel())
            if len(self._num_cache) > 4096:
                self._num_cache.clear()
            self._num_cache[key] = r
        return r

    # ---- mode inference ----------------------------------------------------
    def infer_mode(self, z, pvec, *, tol: float = 1e-12) -> str:
        """The unique mode whose domain contains state ``z``.

        A mode contains ``z`` when every domain condition holds, every equality
        condition holds to ``tol``, and no exit guard is on its firing side (a
        guard at zero counts as firing when its first non-zero time derivative
        points to the firing side).  Raises InputError if no mode or several
        modes qualify.
        """
        z = np.asarray(z, float)
        ok = [m for m in self.modes if self.in_domain(m, z, pvec, tol=tol)]
        if len(ok) == 1:
            return ok[0]
        zs = ", ".join(f"{n}={v:.6g}" for n, v in zip(self.state_names, z))
        if not ok:
            raise InputError(f"the initial state ({zs}) lies in no mode's domain of {self.name}; "
                             f"give the initial mode explicitly or move the state")
        raise InputError(f"the initial state ({zs}) lies in the domains of several modes ({', '.join(ok)}); "
                         f"give the initial mode explicitly")

    def in_domain(self, mode: str, z, pvec, *, tol: float = 1e-12) -> bool:
        h, he = self.domain_function(mode)(z, pvec)
        h = np.array(h).ravel()
        he = np.array(he).ravel()
        if np.any(h < -tol) or np.any(np.abs(he) > tol * 1e3):
            return False
        return self.firing_exit(mode, z, pvec, tol=tol) is None

    def firing_exit(self, mode: str, z, pvec, *, tol: float = 1e-12):
        """Index of an exit of ``mode`` that fires immediately at ``z`` (or None).

        An exit fires when its guard is strictly on the firing side, or at zero
        (|g| <= tol * scale) with its first or second time derivative pointing to
        the firing side.  When several fire, the most violated one is returned.
        """
        m = self.modes[mode]
        if not m.exits:
            return None
        g, dg, ddg = self.guard_function(mode)(z, pvec)
        g = np.array(g).ravel()
        dg = np.array(dg).ravel()
        ddg = np.array(ddg).ravel()
        scale = 1.0 + float(np.max(np.abs(z)))
        return firing_index(g, dg, ddg, [e.direction for e in m.exits], tol, scale)

    def describe(self) -> str:
        lines = [f"system {self.name}: {self.n} states ({', '.join(self.state_names)}), "
                 f"{len(self.parameters)} parameters, {len(self.modes)} modes"]
        for m in self.modes.values():
            ex = ", ".join(f"{e.name}->{e.target}" for e in m.exits)
            lines.append(f"  {m.name}: {ex}")
        return "\n".join(lines)


@dataclass
class ModeFlow:
    """Flow of one mode in the extended state (see :meth:`HybridSystem.flow_structure`).

    ``kind`` is ``"exact"``, ``"curved"`` or ``"series"``; for the first two ``rhs`` is the
    extended vector field (affine in ``FlowStructure.z_ext``); for ``"exact"`` ``guards``
    are the exit guards in the extended state (linear in it)."""

    kind: str
    rhs: ca.SX | None = None
    guards: ca.SX | None = None


@dataclass
class FlowStructure:
    """The oscillators of a system and the flow of each mode.

    ``phases`` are the arguments a_j(z, p) of the sinusoids replaced by oscillator states;
    the extended state is ``z_ext = (z, u_1, v_1, ..., u_K, v_K)`` with u_j = cos a_j,
    v_j = sin a_j, and ``oscillator_states`` gives them from z (an SX column of length 2K).
    ``modes`` maps mode name -> :class:`ModeFlow`."""

    phases: list
    z_ext: ca.SX
    oscillator_states: ca.SX
    modes: dict

    @property
    def n_oscillators(self) -> int:
        return len(self.phases)


def _flow_structure(system) -> FlowStructure:
    from .expressions import is_affine_in, replay, sinusoid_arguments

    z, p = system.z, system.p
    parts = []
    for m in system.modes.values():
        parts.append(m.rhs)
        parts += [e.expr for e in m.exits]
    found = sinusoid_arguments(ca.vertcat(*parts), z, p) if parts else []
    phases = [a for a in found if is_affine_in(a, z)]
    K = len(phases)
    osc = ca.SX.sym("osc", 2 * K)
    z_ext = ca.vertcat(z, osc)
    osc_states = ca.vertcat(*[f(a) for a in phases for f in (ca.cos, ca.sin)]) if K else ca.SX(0, 1)

    def substituting(good):
        def hook(op, args):
            if op in (ca.OP_SIN, ca.OP_COS):
                for j in good:
                    if ca.is_equal(args[0], phases[j], 50):
                        return osc[2 * j] if op == ca.OP_COS else osc[2 * j + 1]
            return None
        return hook

    modes = {}
    for nm, m in system.modes.items():
        rates = [ca.jtimes(a, z, m.rhs) for a in phases]
        good = [j for j in range(K) if not ca.depends_on(rates[j], z)]
        hook = substituting(good)
        rhs_x = replay(m.rhs, [z, p], [z, p], hook) if K else m.rhs
        if not is_affine_in(rhs_x, z_ext):
            modes[nm] = ModeFlow("series")
            continue
        rows = []
        for j in range(K):
            if j in good:
                rows += [-rates[j] * osc[2 * j + 1], rates[j] * osc[2 * j]]
            else:
                # the mode does not use this oscillator: it stays put (it is set afresh on entry to a mode)
                rows += [ca.SX(0), ca.SX(0)]
        rhs_ext = ca.vertcat(rhs_x, *rows)
        if m.exits:
            g = ca.vertcat(*[e.expr for e in m.exits])
            g_x = replay(g, [z, p], [z, p], hook) if K else g
        else:
            g_x = ca.SX(0, 1)
        if is_affine_in(g_x, z_ext):
            modes[nm] = ModeFlow("exact", rhs_ext, g_x)
        else:
            modes[nm] = ModeFlow("curved", rhs_ext, None)
    return FlowStructure(phases, z_ext, osc_states, modes)


def firing_index(g, dg, ddg, dirs, tol, scale):
    """Index of the guard (values g, first and second time derivatives dg, ddg, crossing
    directions dirs) that fires at once, or None: strictly on its firing side, or at zero
    (within tol * scale) with its first, else its second, derivative pointing there.  When
    several fire, the most violated one wins."""
    best, best_v = None, 0.0
    for i in range(len(dirs)):
        for s in ((1, -1) if dirs[i] == 0 else (dirs[i],)):
            v = s * g[i]
            if v > tol * scale:
                score = v
            elif v >= -tol * scale:
                d1, d2 = s * dg[i], s * ddg[i]
                if d1 > tol * scale or (abs(d1) <= tol * scale and d2 > tol * scale):
                    score = 0.0
                else:
                    continue
            else:
                continue
            if best is None or score > best_v:
                best, best_v = i, score
    return best


def _cname(s: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in s)


# --------------------------------------------------------------------------
# the builder
# --------------------------------------------------------------------------
class SystemBuilder:
    """Collects the declarations of a hybrid system; :meth:`build` validates them."""

    def __init__(self, name: str, *, description: str = ""):
        self.name = name
        self.description = description
        self._states: list[State] = []
        self._zsyms: list = []
        self._params: list[Parameter] = []
        self._psyms: list = []
        self._factors: dict[str, list[str]] = {}
        self._plain_modes: dict[str, object] = {}
        self._product_rhs = None
        self._guards: dict[str, object] = {}
        self._transitions: list[dict] = []
        self._domains: list[tuple] = []
        self._outputs: dict[str, object] = {}
        self._output_units: dict[str, tuple] = {}
        self._terminal: set = set()
        self._poincare = None
        self._period = None

    # ---- symbols -------------------------------------------------------------
    def states(self, *specs):
        """Declare states: names (``"x v"`` or ``"x", "v"``) or :class:`State` objects.

        Returns the CasADi symbols (a single symbol if one state is declared)."""
        items = []
        for s in specs:
            if isinstance(s, State):
                items.append(s)
            elif isinstance(s, str):
                items += [State(n) for n in s.replace(",", " ").split()]
            else:
                raise ProblemDefinitionError(f"system {self.name}: a state must be a name or a State, got {s!r}")
        syms = []
        for st in items:
            if st.name in [x.name for x in self._states] or st.name in [q.name for q in self._params]:
                raise ProblemDefinitionError(f"system {self.name}: name '{st.name}' declared twice; use unique names")
            self._states.append(st)
            sym = ca.SX.sym(st.name)
            self._zsyms.append(sym)
            syms.append(sym)
        return syms[0] if len(syms) == 1 else syms

    def parameters(self, *params: Parameter):
        """Declare parameters; returns their CasADi symbols."""
        syms = []
        for q in params:
            if not isinstance(q, Parameter):
                raise ProblemDefinitionError(f"system {self.name}: parameters must be Parameter objects, got {q!r}")
            if q.name in [x.name for x in self._states] or q.name in [x.name for x in self._params]:
                raise ProblemDefinitionError(f"system {self.name}: name '{q.name}' declared twice; use unique names")
            if q.default is not None:
                try:
                    q.check(q.default, source="default")
                except InputError as exc:
                    raise ProblemDefinitionError(f"system {self.name}: {exc}") from None
            self._params.append(q)
            sym = ca.SX.sym(q.name)
            self._psyms.append(sym)
            syms.append(sym)
        return syms[0] if len(syms) == 1 else syms

    # ---- modes -----------------------------------------------------------
    def factor(self, name: str, levels: Sequence[str]):
        """Declare a discrete factor; the modes are the product of all factors."""
        if self._plain_modes:
            raise ProblemDefinitionError(f"system {self.name}: cannot mix plain modes and factors; declare either")
        if name in self._factors:
            raise ProblemDefinitionError(f"system {self.name}: factor '{name}' declared twice")
        levels = list(levels)
        if len(set(levels)) != len(levels) or not levels:
            raise ProblemDefinitionError(f"system {self.name}: factor '{name}' needs distinct, non-empty levels")
        self._factors[name] = levels

    def vector_field(self, fun: Callable[[ModeLevels], Sequence]):
        """Vector field of the product modes: ``fun(levels) -> list of expressions``."""
        self._product_rhs = fun

    def mode(self, name: str, rhs, *, terminal: bool = False):
        """Declare a plain mode with vector field ``rhs`` (list or SX column)."""
        if self._factors:
            raise ProblemDefinitionError(f"system {self.name}: cannot mix plain modes and factors; declare either")
        if name in self._plain_modes:
            raise ProblemDefinitionError(f"system {self.name}: mode '{name}' declared twice")
        self._plain_modes[name] = rhs
        if terminal:
            self._terminal.add(name)

    def terminal(self, *modes):
        """Allow the named modes to have no way out (e.g. a plain autonomous ODE)."""
        self._terminal.update(modes)

    def guard(self, name: str, expr):
        """Declare a guard: a scalar expression, or a callable of the mode levels."""
        if name in self._guards:
            raise ProblemDefinitionError(f"system {self.name}: guard '{name}' declared twice")
        self._guards[name] = expr

    def transition(self, guard: str, *, direction: int, source, target, reset=None, name: str | None = None):
        """Declare a transition.

        ``source``/``target``: mode names for plain systems; for factor systems a
        dict of factor levels (``source={"contact": "NC"}``, ``target={"contact":
        "Ck2"}``), the other factors being kept.  ``reset``: dict state name ->
        expression (or callable of levels), identity for the others.
        """
        if direction not in (-1, 0, 1):
            raise ProblemDefinitionError(f"system {self.name}: transition on guard '{guard}': direction must be -1, 0 or +1")
        self._transitions.append(dict(guard=guard, direction=direction, source=source, target=target,
                                      reset=reset or {}, name=name or guard))

    def domain(self, where, expr, *, equality: bool = False):
        """Extra domain condition ``expr >= 0`` (or ``== 0``) of the modes matching ``where``
        (a mode name, or a dict of factor levels)."""
        self._domains.append((where, expr, equality))

    def output(self, name: str, expr, *, unit: str = "", display_unit: str | None = None):
        """A named output: expression of states and parameters (or callable of the mode levels),
        in SI ``unit``; ``display_unit`` is what plots and summaries show."""
        if name in self._outputs:
            raise ProblemDefinitionError(f"system {self.name}: output '{name}' declared twice")
        self._outputs[name] = expr
        self._output_units[name] = (unit, unit if display_unit is None else display_unit)

    def poincare_section(self, transition: str):
        """Name the transition whose firings define the Poincare section (e.g. a new forcing period)."""
        self._poincare = transition

    def forcing_period(self, expr):
        """Expression of the forcing period (in the model's time units)."""
        self._period = expr

    # ---- build -------------------------------------------------------------
    def _check_symbols(self, expr, what):
        z = ca.vertcat(*self._zsyms) if self._zsyms else ca.SX(0, 1)
        p = ca.vertcat(*self._psyms) if self._psyms else ca.SX(0, 1)
        names = {s.name() for s in self._zsyms} | {s.name() for s in self._psyms}
        known = ca.vertcat(z, p)
        for v in ca.symvar(expr):
            # depends_on is the reliable test: the symbol must be one of ours
            if not ca.depends_on(v, known) or v.name() not in names:
                raise ProblemDefinitionError(f"system {self.name}: {what} uses symbol '{v.name()}', which is neither "
                                             f"a declared state nor a declared parameter; declare it")

    def _as_col(self, v, what, size=None):
        try:
            if isinstance(v, (list, tuple)):
                col = ca.vertcat(*[ca.SX(x) if isinstance(x, (int, float)) else x for x in v])
            else:
                col = ca.SX(v) if isinstance(v, (int, float, np.ndarray)) else v
                if isinstance(col, (ca.MX,)):
                    raise ProblemDefinitionError(f"system {self.name}: {what} is an MX expression; build it from the builder's SX symbols")
                if not isinstance(col, ca.SX):
                    col = ca.SX(col)
        except ProblemDefinitionError:
            raise
        except Exception as exc:
            raise ProblemDefinitionError(f"system {self.name}: {what} is not a CasADi expression ({exc})") from None
        if col.shape[1] != 1 and col.shape[0] == 1:
            col = col.T
        if size is not None and col.shape != (size, 1):
            raise ProblemDefinitionError(f"system {self.name}: {what} has shape {col.shape[0]}x{col.shape[1]}, "
                                         f"expected {size} entries (one per state)")
        self._check_symbols(col, what)
        return col

    def _resolve(self, obj, levels, what):
        if callable(obj) and not isinstance(obj, (ca.SX, ca.MX, ca.DM)):
            try:
                return obj(levels)
            except KeyError as exc:
                raise ProblemDefinitionError(f"system {self.name}: {what} refers to unknown factor {exc}") from None
        return obj

    def _matches(self, where, mode_name, levels):
        if isinstance(where, str):
            return where == mode_name
        if isinstance(where, Mapping):
            return all(levels is not None and levels.get(k) == v for k, v in where.items())
        if callable(where):
            return bool(where(levels))
        raise ProblemDefinitionError(f"system {self.name}: cannot match modes with {where!r}")

    def _check_where(self, where, what):
        if isinstance(where, str):
            names = self._mode_names()
            if where not in names:
                raise ProblemDefinitionError(f"system {self.name}: {what} names unknown mode '{where}'; known modes: {', '.join(names)}")
        elif isinstance(where, Mapping):
            for k, v in where.items():
                if k not in self._factors:
                    raise ProblemDefinitionError(f"system {self.name}: {what} names unknown factor '{k}'; factors: {', '.join(self._factors)}")
                if v not in self._factors[k]:
                    raise ProblemDefinitionError(f"system {self.name}: {what} names unknown level '{v}' of factor '{k}'; levels: {', '.join(self._factors[k])}")

    def _mode_names(self):
        if self._factors:
            return ["-".join(c) for c in itertools.product(*self._factors.values())]
        return list(self._plain_modes)

    def build(self) -> HybridSystem:
        """Validate the declarations and return the :class:`HybridSystem`."""
        if not self._states:
            raise ProblemDefinitionError(f"system {self.name}: no states declared; declare them with states(...)")
        n = len(self._states)
        z = ca.vertcat(*self._zsyms)
        p = ca.vertcat(*self._psyms) if self._psyms else ca.SX(0, 1)
        modes: dict[str, Mode] = {}
        if self._factors:
            if self._product_rhs is None:
                raise ProblemDefinitionError(f"system {self.name}: factors declared but no vector_field(...)")
            for combo in itertools.product(*self._factors.values()):
                lv = ModeLevels(dict(zip(self._factors, combo)))
                nm = "-".join(combo)
                rhs = self._as_col(self._resolve(self._product_rhs, lv, f"vector field of mode {nm}"), f"vector field of mode {nm}", n)
                modes[nm] = Mode(nm, rhs, lv)
        else:
            if not self._plain_modes:
                raise ProblemDefinitionError(f"system {self.name}: no modes declared; declare one with mode(...) or factor(...)")
            for nm, rhs in self._plain_modes.items():
                modes[nm] = Mode(nm, self._as_col(rhs, f"vector field of mode {nm}", n))
        for t in self._terminal:
            if t not in modes:
                raise ProblemDefinitionError(f"system {self.name}: terminal mode '{t}' is not a mode")
            modes[t].terminal = True

        # transitions
        for tr in self._transitions:
            g = tr["guard"]
            if g not in self._guards:
                raise ProblemDefinitionError(f"system {self.name}: transition '{tr['name']}' uses unknown guard '{g}'; "
                                             f"declared guards: {', '.join(self._guards) or 'none'}")
            for key in tr["reset"]:
                if key not in [s.name for s in self._states]:
                    raise ProblemDefinitionError(f"system {self.name}: reset of transition '{tr['name']}' sets unknown state '{key}'")
            src, tgt = tr["source"], tr["target"]
            self._check_where(src, f"transition '{tr['name']}' (source)")
            if self._factors:
                if not isinstance(tgt, Mapping):
                    raise ProblemDefinitionError(f"system {self.name}: transition '{tr['name']}': target must be a dict of factor levels")
                self._check_where(tgt, f"transition '{tr['name']}' (target)")
            else:
                self._check_where(tgt, f"transition '{tr['name']}' (target)")
            matched = False
            for nm, m in modes.items():
                if not self._matches(src, nm, m.levels):
                    continue
                matched = True
                if self._factors:
                    lv = dict(m.levels)
                    lv.update(tgt)
                    target = "-".join(lv[f] for f in self._factors)
                else:
                    target = tgt
                what = f"guard '{g}' in mode {nm}"
                gexpr = self._as_col(self._resolve(self._guards[g], m.levels, what), what)
                if gexpr.shape != (1, 1):
                    raise ProblemDefinitionError(f"system {self.name}: {what} must be scalar, got shape {gexpr.shape}")
                reset = None
                if tr["reset"]:
                    comps = list(self._zsyms)
                    for key, val in tr["reset"].items():
                        w = f"reset of state {key} in transition '{tr['name']}' from mode {nm}"
                        v = self._as_col(self._resolve(val, m.levels, w), w)
                        if v.shape != (1, 1):
                            raise ProblemDefinitionError(f"system {self.name}: {w} must be scalar")
                        comps[[s.name for s in self._states].index(key)] = v
                    reset = ca.vertcat(*comps)
                if any(e.name == tr["name"] for e in m.exits):
                    raise ProblemDefinitionError(f"system {self.name}: two transitions named '{tr['name']}' leave mode {nm}; name them apart")
                m.exits.append(Exit(tr["name"], g, gexpr, tr["direction"], target, reset))
            if not matched:
                raise ProblemDefinitionError(f"system {self.name}: transition '{tr['name']}' matches no mode")

        # domains: explicit ones plus the non-firing side of every exit guard
        for where, expr, eq in self._domains:
            self._check_where(where, "domain condition")
            for nm, m in modes.items():
                if self._matches(where, nm, m.levels):
                    what = f"domain condition of mode {nm}"
                    h = self._as_col(self._resolve(expr, m.levels, what), what)
                    for k in range(h.shape[0]):
                        (m.domain_eq if eq else m.domain).append(h[k])

        # outputs
        out_names = list(self._outputs)
        for nm, m in modes.items():
            for on, oe in self._outputs.items():
                what = f"output '{on}' in mode {nm}"
                v = self._as_col(self._resolve(oe, m.levels, what), what)
                if v.shape != (1, 1):
                    raise ProblemDefinitionError(f"system {self.name}: {what} must be scalar")
                m.outputs[on] = v

        for nm, m in modes.items():
            if not m.exits and not m.terminal:
                raise ProblemDefinitionError(f"system {self.name}: mode {nm} has no way out (no transition leaves it); "
                                             f"add a transition or declare it terminal")
        if self._poincare is not None:
            if not any(e.name == self._poincare for m in modes.values() for e in m.exits):
                raise ProblemDefinitionError(f"system {self.name}: Poincare section '{self._poincare}' is not a transition")
        period = None
        if self._period is not None:
            period = self._as_col(self._period, "forcing period")
            if ca.depends_on(period, z):
                raise ProblemDefinitionError(f"system {self.name}: the forcing period may depend on parameters only")
        return HybridSystem(self.name, self._states, self._params, z, p, modes, poincare=self._poincare,
                            period=period, output_names=out_names, factors=self._factors, description=self.description,
                            output_units=self._output_units)
