"""Event-driven simulation of hybrid systems.

The simulator integrates mode by mode and locates every event (a guard
crossing zero in its direction) before switching mode.

**Exact flows.**  When a mode's vector field is affine, ``z' = A z + b``, and
its guards are linear, ``g = C z + d`` (all the capsule's modes), the flow is
the matrix exponential of the augmented matrix ``M = [[A, b], [0, 0]]`` acting
on ``w = (z, 1)``.  The mode is stepped on a grid of spacing ``h`` chosen so
that the degree-``m`` Taylor polynomial of ``exp(M tau h)`` is exact to
rounding (``||(M h)^(m+1)|| / (m+1)! <= 1e-17``, m = 20).  On every grid interval each
guard is therefore *a polynomial in the local time* whose coefficients are one
matrix product away from the state at the interval start.  An interval is
excluded rigorously when ``phi(0) + sum_j>=1 |q_j| < 0`` (``phi`` the guard
signed so that it fires on reaching zero from below); otherwise it is split into
16 sub-intervals, each excluded by the curvature bound ``max(phi_a, phi_b) +
max|phi''| w^2 / 8 < 0`` or searched (a sign change: safeguarded Newton; an
interior maximum: bisection on ``phi'``, a root if the maximum reaches zero).  Tangencies between grid points (grazing) are therefore
found like any other root: a touching double root is a root.  The whole event
loop of systems whose modes and resets are all affine runs in compiled numba
kernels (:mod:`hybridcont.simulation.kernels`); mixed systems use a Python loop that
calls the same kernels for their affine modes.

**General flows.**  Other modes are integrated with scipy's DOP853 (rtol and
atol 1e-12 by default), stepping manually; each step's dense output is
sampled for sign changes of the guards and of their time derivatives
(tangencies) and roots are refined with Brent's method.

After an event the reset is applied and the target mode entered; if one of
its exits fires at once (the capsule stops with a force above the friction
limit and reverses) the chain continues without time passing.  Chains longer
than ``max_chain`` or more than ``zeno_events`` events in a window of
``zeno_window`` time units raise :class:`ZenoError`, with an estimate of the
accumulation time.  Poincare samples are taken each time the system's
Poincare transition fires (the start of a forcing period).
"""
from __future__ import annotations

import math
from collections import OrderedDict, deque
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg as sla

from ..errors import InputError, SimulationLimitError, ZenoError
from ..model.system import HybridSystem, firing_index

__all__ = ["SimulationOptions", "Segment", "SimulationResult", "SteadyState", "simulate", "detect_period",
           "flow_exact", "segment_states", "mode_tables"]

_TAYLOR_DEGREE = 20
_TAYLOR_TOL = 1e-17


@dataclass(frozen=True, kw_only=True)
class SimulationOptions:
    """Settings of :func:`simulate` (keyword-only, validated).

    ``steady_tol`` is the max-norm tolerance on the periodic states at
    Poincare samples for declaring a period-``k`` steady state (``k <=
    max_period``); with ``stop_at_steady`` the run stops once it has been
    confirmed (two repetitions) after at least ``min_periods`` periods.

    ``general`` chooses the integrator of modes without an exact flow: ``"taylor"``
    (compiled Taylor series, see :mod:`.series`; the default) or ``"dop853"`` (scipy's
    DOP853 with a CasADi call per stage, tolerances ``rtol``/``atol``: the slow reference
    path, also the one taken by operations the Taylor interpreter does not know).

    ``max_steps_per_period`` and ``max_events_per_period`` bound the work between two
    Poincare samples (for a system without a section: in the whole run); beyond them
    :func:`simulate` raises :class:`~hybridcont.errors.SimulationLimitError` (a forcing
    period far longer than the model's time scales, a motion needing ever smaller steps).
    """

    max_events: int = 10_000_000
    max_chain: int = 50
    zeno_events: int = 50
    zeno_window: float = 1e-9
    rtol: float = 1e-12
    atol: float = 1e-12
    record: bool = True
    stop_at_steady: bool = False
    steady_tol: float = 1e-9
    max_period: int = 8
    min_periods: int = 10
    guard_tol: float = 1e-12
    max_step: float = math.inf
    max_steps_per_period: int = 5_000_000
    max_events_per_period: int = 1_000_000
    general: str = "taylor"

    def __post_init__(self):
        for name in ("max_events", "max_chain", "zeno_events", "max_period", "min_periods", "max_steps_per_period",
                     "max_events_per_period"):
            if getattr(self, name) < 1:
                raise InputError(f"simulation option {name} must be at least 1")
        for name in ("zeno_window", "rtol", "atol", "steady_tol", "guard_tol", "max_step"):
            if not getattr(self, name) > 0:
                raise InputError(f"simulation option {name} must be positive")
        if self.general not in ("taylor", "dop853"):
            raise InputError(f"simulation option general must be 'taylor' or 'dop853' (got {self.general!r})")


@dataclass
class Segment:
    """A piece of trajectory in one mode: from ``t0`` (state ``z0``) to ``t1``
    (state ``z1``, before the reset of ``exit``).  ``dense`` holds the dense
    output of a general (non-affine) segment."""

    mode: str
    t0: float
    t1: float
    z0: np.ndarray
    z1: np.ndarray
    exit: str | None
    dense: object = None

    @property
    def duration(self):
        return self.t1 - self.t0


@dataclass
class SteadyState:
    """A periodic steady state found at the Poincare section: period ``k``
    (in forcing periods or section returns), max-norm mismatch ``error``,
    and the segments of one orbit period ``segments`` (start ``t_start``)."""

    k: int
    error: float
    t_start: float
    t_end: float
    segments: list
    z_start: np.ndarray
    z_end: np.ndarray

    @property
    def mode_sequence(self):
        return [s.mode for s in self.segments if s.duration > 0]

    @property
    def period(self):
        return self.t_end - self.t_start


@dataclass
class SimulationResult:
    system: HybridSystem
    pvec: np.ndarray
    segments: list
    events: list  # (t, from_mode, exit_name, to_mode)
    poincare_t: np.ndarray
    poincare_z: np.ndarray
    poincare_seg: np.ndarray  # index of the first segment after each sample
    t_final: float
    z_final: np.ndarray
    mode_final: str
    status: int
    message: str
    n_events: int
    steady: SteadyState | None = None
    options: SimulationOptions = field(default_factory=SimulationOptions)

    # ---- dense evaluation --------------------------------------------------
    def sample(self, t):
        """States (len(t) x n) and mode names at times ``t`` (within the recorded run)."""
        if not self.segments:
            raise InputError("this simulation was run with record=False; rerun with record=True to sample it")
        t = np.atleast_1d(np.asarray(t, float))
        starts = np.array([s.t0 for s in self.segments])
        idx = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, len(self.segments) - 1)
        Z = np.empty((t.size, self.system.n))
        modes = np.empty(t.size, dtype=object)
        tab = self._tables()
        for k in np.unique(idx):
            sel = np.nonzero(idx == k)[0]
            seg = self.segments[k]
            Z[sel] = _segment_states(self.system, self.pvec, seg, t[sel], tab if seg.dense is None else None)
            modes[sel] = seg.mode
        return Z, modes

    def _tables(self):
        return _mode_tables(self.system, self.pvec, _h_cap(self.system, self.pvec, self.options),
                            self.options.general == "dop853")

    def outputs(self, t):
        """Named outputs of the system at times ``t``: dict name -> array."""
        names = self.system.output_names
        if not names:
            return {}
        Z, modes = self.sample(t)
        out = {nm: np.empty(len(Z)) for nm in names}
        for md in set(modes):
            sel = np.nonzero(modes == md)[0]
            F = self.system.output_function(md).map(len(sel))
            vals = np.array(F(Z[sel].T, np.tile(self.pvec[:, None], (1, len(sel))))).reshape(len(names), -1)
            for i, nm in enumerate(names):
                out[nm][sel] = vals[i]
        return out


# --------------------------------------------------------------------------
# exact flow of affine modes: tables for the compiled kernels
# --------------------------------------------------------------------------
def flow_exact(A, b, z0, t):
    """Exact solution of z' = A z + b at time(s) ``t`` from z(0) = z0 (matrix exponential)."""
    n = A.shape[0]
    M = np.zeros((n + 1, n + 1))
    M[:n, :n] = A
    M[:n, n] = b
    w0 = np.append(z0, 1.0)
    t = np.atleast_1d(np.asarray(t, float))
    E = sla.expm(M[None, :, :] * t[:, None, None])
    return (E @ w0)[:, :n]


def _taylor_step(M, h_cap):
    """Largest step h <= h_cap with ||(M h)^(m+1)|| / (m+1)! <= _TAYLOR_TOL."""
    m = _TAYLOR_DEGREE
    Mp = np.linalg.matrix_power(M, m + 1)
    nu = float(np.max(np.sum(np.abs(Mp), axis=0)))
    h = (_TAYLOR_TOL * math.factorial(m + 1) / nu) ** (1.0 / (m + 1)) if nu > 0 else math.inf
    return min(h, h_cap)


_SPLIT_GAIN = 4.0  # a slow twin is kept when its step is at least this many times the full one
_SPLIT_MAX_PROJECTOR = 1e6  # ... and its spectral projector is this well conditioned


def _slow_split(M, h_full, h_cap):
    """Slow twin of an affine mode with widely separated time scales: ``(h_s, P_s)`` or None.

    The augmented matrix ``M`` is split at a gap of its spectrum into a slow invariant
    subspace and a fast one whose eigenvalues are all stable; ``P_s`` is the spectral
    projector onto the slow part and ``h_s`` the Taylor step of ``M P_s``.  On the slow
    subspace the flow is exactly ``exp(M t) P_s``, so once the fast part ``(I - P_s) w`` of a
    state has decayed to rounding (it only decays: the fast eigenvalues are stable, and it
    stays zero along the flow because the subspaces are invariant), the event search may
    take the slow steps: the guards' excursion on a step is then the slow flow's alone.
    The cut is the highest gap whose slow step pays (``h_s >= _SPLIT_GAIN h_full``): only the
    fastest group is split off, so the slow twin keeps the time scales that the motion
    resolves (e.g. a contact oscillation) and drops only a fast transient (e.g. a lag)."""
    n1 = M.shape[0]
    if not np.all(np.isfinite(M)) or not h_cap >= _SPLIT_GAIN * h_full:
        return None
    lam = np.linalg.eigvals(M)
    mags = np.sort(np.abs(lam))
    # ||A^k||^(1/k) >= rho(A): the Taylor step of a slow part with spectral radius r is at most
    # c / r (c the constant of _taylor_step); cuts that cannot pay are skipped before any Schur form
    m = _TAYLOR_DEGREE
    c_step = (_TAYLOR_TOL * math.factorial(m + 1)) ** (1.0 / (m + 1))
    for c in range(n1 - 1, 0, -1):
        # a cut at a real gap of the moduli (conjugate pairs stay together), every fast
        # eigenvalue stable; the projector from the ordered real Schur form and a Sylvester
        # equation (defective slow parts, e.g. the Jordan chains of a free mass, are fine)
        if mags[c] <= 2.0 * mags[c - 1] or c_step < _SPLIT_GAIN * h_full * mags[c - 1]:
            continue
        cut = math.sqrt(mags[c - 1] * mags[c]) if mags[c - 1] > 0 else 0.5 * mags[c]
        if np.max(lam[np.abs(lam) > cut].real) >= 0.0:
            continue
        try:
            T, Q, sdim = sla.schur(M, output="real", sort=lambda re, im: math.hypot(re, im) < cut)
            if sdim != c:
                continue
            X = sla.solve_sylvester(T[:c, :c], -T[c:, c:], -T[:c, c:])
        except (np.linalg.LinAlgError, ValueError):
            continue
        Ps = np.zeros((n1, n1))
        Ps[:c, :c] = np.eye(c)
        Ps[:c, c:] = -X
        Ps = Q @ Ps @ Q.T
        if not np.all(np.isfinite(Ps)) or np.max(np.sum(np.abs(np.eye(n1) - Ps), axis=1)) > _SPLIT_MAX_PROJECTOR:
            continue
        hs = _taylor_step(M @ Ps, h_cap)
        if hs >= _SPLIT_GAIN * h_full:
            return hs, Ps
    return None


_SPLITS: OrderedDict = OrderedDict()  # (M, h_full, h_cap) -> _slow_split's result


def _slow_split_cached(M, h_full, h_cap):
    """:func:`_slow_split`, kept per matrix: a mode's matrix often does not depend on the parameter
    that a sweep or a restart moves (the forcing period), so the tables at the next parameter
    vector need no new Schur forms."""
    key = (M.tobytes(), float(h_full), float(h_cap))
    hit = _SPLITS.get(key, _SPLITS)
    if hit is _SPLITS:
        hit = _SPLITS[key] = _slow_split(M, h_full, h_cap)
        if len(_SPLITS) > 512:
            _SPLITS.popitem(last=False)
    return hit


KIND_CODES = {"exact": 0, "curved": 1, "series": 2}


class _Programs:
    """The parameter-independent part of the tables: the Taylor programs of a system's
    curved guards, general fields, nonlinear resets and oscillator states (built once)."""

    def __init__(self, system, legacy):
        import casadi as ca

        from .programs import ProgramSet, UnsupportedOperation

        fs = system.flow_structure()
        self.structure = fs
        self.K = 0 if legacy else fs.n_oscillators
        names = system.mode_names
        nq = len(names)
        ne_max = max(1, max(len(system.modes[nm].exits) for nm in names))
        self.kind = []
        self.NE = np.array([len(system.modes[nm].exits) for nm in names], dtype=np.int64)
        self.DIRS = np.zeros((nq, ne_max), dtype=np.int64)
        self.TGT = np.zeros((nq, ne_max), dtype=np.int64)
        self.POIN = np.zeros((nq, ne_max), dtype=np.bool_)
        index = {nm: k for k, nm in enumerate(names)}
        for q, nm in enumerate(names):
            for i, e in enumerate(system.modes[nm].exits):
                self.DIRS[q, i] = e.direction
                self.TGT[q, i] = index[e.target]
                self.POIN[q, i] = e.name == system.poincare
        self.pid_flow = np.full(nq, -1, dtype=np.int64)
        self.pid_guard = np.full(nq, -1, dtype=np.int64)
        self.pid_reset = np.full((nq, ne_max), -1, dtype=np.int64)
        self.pid_osc = np.full(1, -1, dtype=np.int64)
        self.reset_jac = {}
        ps = ProgramSet()
        z, p = system.z, system.p
        for q, nm in enumerate(names):
            md = system.modes[nm]
            kind = ("exact" if system.is_affine(nm) else "fallback") if legacy else fs.modes[nm].kind
            guards = ca.vertcat(*[e.expr for e in md.exits]) if md.exits else ca.SX(0, 1)
            try:
                if kind == "curved":
                    self.pid_guard[q] = ps.add(guards, z, p)
                elif kind == "series":
                    self.pid_flow[q] = ps.add(ca.vertcat(md.rhs, guards), z, p)
            except UnsupportedOperation:
                kind = "fallback"
            self.kind.append(kind)
            for i, e in enumerate(md.exits):
                if e.reset is None:
                    continue
                J = ca.jacobian(e.reset, z)
                if not ca.depends_on(J, z):
                    self.reset_jac[(q, i)] = (ca.densify(J), ca.densify(ca.substitute(e.reset, z, ca.DM.zeros(system.n))))
                elif not legacy:
                    try:
                        self.pid_reset[q, i] = ps.add(e.reset, z, p)
                    except UnsupportedOperation:
                        self.kind[q] = "fallback"
        if self.K:
            self.pid_osc[0] = ps.add(fs.oscillator_states, z, p)
        self.KIND = np.array([KIND_CODES.get(k, -1) for k in self.kind], dtype=np.int64)
        self.programs = ps.arrays()
        self.max_length = ps.max_length
        self.compiled = "fallback" not in self.kind and not (legacy and any(
            e.reset is not None and (q, i) not in self.reset_jac
            for q, nm in enumerate(names) for i, e in enumerate(system.modes[nm].exits)))
        # every number the tables need at a parameter vector, from one CasADi call: the
        # extended (A, b, C, d) of the exact-flow modes and the affine resets (J, r0)
        outs, self.slots = [], {}
        for q, nm in enumerate(names):
            if self.kind[q] not in ("exact", "curved"):
                continue
            if legacy:
                zx, rhs = z, system.modes[nm].rhs
                g = ca.vertcat(*[e.expr for e in system.modes[nm].exits]) if system.modes[nm].exits else ca.SX(0, 1)
            else:
                zx, rhs, g = fs.z_ext, fs.modes[nm].rhs, fs.modes[nm].guards
                if g is None:
                    g = ca.SX(0, 1)
            zero = ca.DM.zeros(zx.shape[0])
            self.slots[("mode", q)] = len(outs)
            outs += [ca.densify(ca.jacobian(rhs, zx)), ca.densify(ca.substitute(rhs, zx, zero)),
                     ca.densify(ca.jacobian(g, zx)), ca.densify(ca.substitute(g, zx, zero))]
        for key, (J, r0) in self.reset_jac.items():
            self.slots[("reset",) + key] = len(outs)
            outs += [J, r0]
        # one flat output (column-major blocks): a single conversion to numpy per parameter vector
        self.shapes = [o.shape for o in outs]
        self.offsets = np.cumsum([0] + [r * c for r, c in self.shapes])
        self.numeric = ca.Function("tables", [p], [ca.vertcat(*[ca.vec(o) for o in outs])]) if outs else None

    def values(self, pvec):
        """The blocks of :attr:`numeric` at ``pvec`` as numpy arrays."""
        if self.numeric is None:
            return []
        flat = np.asarray(self.numeric(pvec)).ravel()
        return [flat[a:b].reshape(shape, order="F") for a, b, shape in zip(self.offsets[:-1], self.offsets[1:],
                                                                           self.shapes)]


def _programs(system, legacy=False):
    key = ("_programs", legacy)
    pr = system._fun_cache.get(key)
    if pr is None:
        pr = _Programs(system, legacy)
        system._fun_cache[key] = pr
    return pr


class ModeTables:
    """Stacked numeric data of every mode at one parameter vector (see :mod:`.kernels`).

    ``kind[q]`` is the mode's flow ("exact", "curved", "series", or "fallback": scipy's
    DOP853 with CasADi calls, for operations the Taylor interpreter does not know);
    ``compiled`` tells whether the whole event loop runs in the kernels.  The kernels work
    on the extended state ``w = (z, oscillator states, 1)`` of length ``n_ext + 1``.
    With ``legacy`` the modes that are not affine in the original state take the DOP853
    path (the simulator before the compiled general flows; kept for comparison)."""

    def __init__(self, system: HybridSystem, pvec, h_cap, legacy=False):
        from . import kernels as fk

        pr = _programs(system, legacy)
        self.names = system.mode_names
        self.index = {nm: k for k, nm in enumerate(self.names)}
        self.kind = list(pr.kind)
        self.compiled = pr.compiled
        nq = len(self.names)
        n = system.n
        self.n = n
        self.n_ext = n + 2 * pr.K
        n1 = self.n_ext + 1
        m1 = _TAYLOR_DEGREE + 1
        ne_max = max(1, max(len(system.modes[nm].exits) for nm in self.names))
        self.H = np.ones(nq)
        self.PT = np.zeros((nq, m1, n1, n1))
        self.PHI = np.zeros((nq, n1, n1))
        self.G = np.zeros((nq, ne_max, m1, n1))
        # slow twins (see _slow_split): HS[q] = 0 where a mode has none
        self.HS = np.zeros(nq)
        self.PTS = np.zeros((nq, m1, n1, n1))
        self.PHIS = np.zeros((nq, n1, n1))
        self.GS = np.zeros((nq, ne_max, m1, n1))
        self.NE, self.DIRS, self.TGT, self.POIN, self.KIND = pr.NE, pr.DIRS, pr.TGT, pr.POIN, pr.KIND
        self.R = np.repeat(np.repeat(np.eye(n1)[None, None], nq, axis=0), ne_max, axis=1)
        self.affine = np.array([k in ("exact", "curved") for k in self.kind])
        vals = pr.values(np.asarray(pvec, float))
        Ms = np.zeros((nq, n1, n1))
        Cgs = np.zeros((nq, ne_max, n1))
        nx = self.n_ext if not legacy else n
        for (q, i) in pr.reset_jac:
            k = pr.slots[("reset", q, i)]
            self.R[q, i, :n, :n] = vals[k]
            self.R[q, i, :n, n1 - 1] = vals[k + 1].ravel()
        for q, nm in enumerate(self.names):
            ne = int(self.NE[q])
            if not self.affine[q]:
                continue
            k = pr.slots[("mode", q)]
            A, b, C, d = vals[k], vals[k + 1].ravel(), vals[k + 2].reshape(-1, nx), vals[k + 3].ravel()
            M = np.zeros((n1, n1))
            M[:-1, :-1] = A
            M[:-1, -1] = b
            self.H[q] = _taylor_step(M, h_cap)
            Ms[q] = M * self.H[q]
            split = _slow_split_cached(M, self.H[q], h_cap)
            if split is not None:
                hs, Ps = split
                self.HS[q] = hs
                self.PTS[q, 0] = Ps
                Mh = (M @ Ps) * hs
                for j in range(1, m1):
                    self.PTS[q, j] = self.PTS[q, j - 1] @ Mh / j
            if ne and self.kind[q] == "exact":
                Cgs[q, :ne] = np.hstack([C, d[:, None]])
        # Taylor matrices (M h)^j / j! of all modes at once
        self.PT[:, 0] = np.eye(n1)
        for j in range(1, m1):
            self.PT[:, j] = self.PT[:, j - 1] @ Ms / j
        # exp(M h): the Taylor sum is exact to rounding by the choice of h (the step of the
        # grid and the polynomial inside a step are then one and the same flow)
        self.PHI[:] = self.PT.sum(axis=1)
        self.G[:] = np.einsum("qik,qjkl->qijl", Cgs, self.PT)
        self.PHIS[:] = self.PTS.sum(axis=1)
        self.GS[:] = np.einsum("qik,qjkl->qijl", Cgs, self.PTS)
        self.mask = np.concatenate([system.periodic_mask, np.zeros(self.n_ext - n, dtype=bool)])
        self.P = np.asarray(pvec, float).copy()
        self.h_cap = float(h_cap)
        self._sr = (self.KIND, pr.pid_flow, pr.pid_guard, pr.pid_reset, pr.pid_osc, n, pr.K, self.P,
                    float(h_cap) if math.isfinite(h_cap) else 1e300) + tuple(pr.programs) + (
            int(pr.max_length), True if any(k in ("curved", "series") for k in self.kind) else None)
        self.all_affine = bool(self.compiled and pr.K == 0 and all(k == "exact" for k in self.kind)
                               and np.all(pr.pid_reset < 0))
        self._fk = fk

    def kernel_tables(self):
        """(EX, SR): the tuples the kernels take (see :mod:`.kernels`)."""
        return ((self.H, self.PT, self.PHI, self.G, self.NE, self.DIRS, self.TGT, self.R, self.POIN,
                 self.HS, self.PTS, self.PHIS, self.GS), self._sr)

    def kernel_args(self):
        return (self.H, self.PT, self.PHI, self.G, self.NE, self.DIRS, self.HS, self.PTS, self.PHIS, self.GS)

    def augment(self, z):
        """The kernels' extended state (z, oscillator states, 1) of a state z."""
        w = np.zeros(self.n_ext + 1)
        w[:self.n] = z
        w[-1] = 1.0
        self._fk.augment(w, self._sr, self._fk.scratch(*self.kernel_tables(), self.n_ext + 1))
        return w


def mode_tables(system, pvec, options=None) -> ModeTables:
    """The kernels' numeric tables of ``system`` at parameter vector ``pvec`` (cached on the
    system), as :func:`simulate` builds them with ``options``."""
    opts = options or SimulationOptions()
    pvec = np.asarray(pvec, float)
    return _mode_tables(system, pvec, _h_cap(system, pvec, opts), opts.general == "dop853")


def segment_states(result, seg, t):
    """States (len(t) x n) of segment ``seg`` of simulation ``result`` at times ``t`` (clipped to
    the segment): its exact flow, its Taylor steps taken again, or its DOP853 dense output."""
    return _segment_states(result.system, result.pvec, seg, np.atleast_1d(np.asarray(t, float)),
                           result._tables() if seg.dense is None else None)


def _mode_tables(system, pvec, h_cap, legacy=False):
    cache = system._fun_cache.setdefault("_tables", {})
    key = (pvec.tobytes(), h_cap, legacy)
    tab = cache.get(key)
    if tab is None:
        if len(cache) > 256:
            cache.clear()
        tab = ModeTables(system, pvec, h_cap, legacy)
        cache[key] = tab
    return tab


# --------------------------------------------------------------------------
# general flows
# --------------------------------------------------------------------------
def _advance_general(system, mode, pvec, z0, t0, t_rem, dirs, deflate, opts, work=None, on_limit=None):
    from scipy.integrate import DOP853
    from scipy.optimize import brentq

    from .signals import checkpoint

    f = system.rhs_function(mode)
    gf = system.guard_function(mode)
    ne = len(dirs)

    def rhs(t, z):
        return np.array(f(z, pvec)).ravel()

    t_bound = t0 + t_rem if math.isfinite(t_rem) else t0 + 1e12
    solver = DOP853(rhs, t0, np.asarray(z0, float), t_bound, rtol=opts.rtol, atol=opts.atol,
                    max_step=opts.max_step if math.isfinite(opts.max_step) else np.inf)
    sgn = np.where(dirs == 0, 1.0, dirs).astype(float)

    def gvals(z):
        g, dg, _ = gf(z, pvec)
        return np.array(g).ravel(), np.array(dg).ravel()

    pieces = []
    nsub = 8
    while True:
        t_old = solver.t
        msg = solver.step()
        checkpoint()  # see .signals
        if work is not None:
            work[0] += 1
            if work[0] > opts.max_steps_per_period:
                raise on_limit(solver.t)
        if solver.status == "failed":
            raise InputError(f"integration failed in mode {mode} at t={solver.t:.6g} ({msg}); check the model")
        dense = solver.dense_output()
        pieces.append(dense)
        if ne:
            ts = np.linspace(t_old, solver.t, nsub + 1)
            zs = dense(ts)
            G = np.empty((nsub + 1, ne))
            D = np.empty((nsub + 1, ne))
            for j in range(nsub + 1):
                G[j], D[j] = gvals(zs[:, j])
            best = None
            for i in range(ne):
                for j in range(nsub):
                    ta, tb = ts[j], ts[j + 1]
                    ga, gb = G[j, i], G[j + 1, i]
                    if deflate[i] and ta == t0:
                        ga = 0.0
                    s_list = (sgn[i],) if dirs[i] != 0 else ((-np.sign(gb) if ga == 0 else -np.sign(ga)) or 1.0,)
                    s = s_list[0]
                    pa, pb = s * ga, s * gb
                    root = None
                    if deflate[i] and ta == t0 and pb >= 0:
                        # the guard just crossed is zero at t0 and moved to its non-firing side
                        # (else it would have fired at once): a re-crossing lies after phi's minimum
                        from scipy.optimize import minimize_scalar

                        fn = lambda tt, i=i, s=s: s * gvals(dense(tt))[0][i]
                        mn = minimize_scalar(fn, bounds=(ta, tb), method="bounded", options={"xatol": 1e-14})
                        if mn.fun < 0:
                            root = brentq(fn, mn.x, tb, xtol=1e-14, rtol=4 * np.finfo(float).eps)
                    elif pa < 0 <= pb or (pa == 0 and pb >= 0 and not (deflate[i] and ta == t0)):
                        fn = lambda tt, i=i, s=s: s * gvals(dense(tt))[0][i]
                        root = ta if pa == 0 else brentq(fn, ta, tb, xtol=1e-14, rtol=4 * np.finfo(float).eps)
                    elif pa < 0 and pb < 0 and s * D[j, i] > 0 > s * D[j + 1, i]:
                        # a maximum of phi inside: tangency check
                        fd = lambda tt, i=i, s=s: s * gvals(dense(tt))[1][i]
                        tm = brentq(fd, ta, tb, xtol=1e-14, rtol=4 * np.finfo(float).eps)
                        if s * gvals(dense(tm))[0][i] >= -opts.guard_tol:
                            fn = lambda tt, i=i, s=s: s * gvals(dense(tt))[0][i]
                            root = brentq(fn, ta, tm, xtol=1e-14, rtol=4 * np.finfo(float).eps) if fn(ta) < 0 <= fn(tm) else tm
                    if root is not None:
                        if best is None or root < best[0]:
                            best = (root, i)
                        break
            if best is not None:
                tr, i = best
                return tr - t0, i, dense(tr), _Dense(pieces, t0, tr)
        if solver.status == "finished":
            return solver.t - t0, None, solver.y.copy(), _Dense(pieces, t0, solver.t)


class _Dense:
    """Piecewise dense output of a general segment."""

    def __init__(self, pieces, t0, t1):
        self.pieces = pieces
        self.t0, self.t1 = t0, t1
        self.ends = np.array([p.t_max for p in pieces])

    def __call__(self, t):
        t = np.atleast_1d(t)
        out = np.empty((len(t), self.pieces[0].n if hasattr(self.pieces[0], "n") else len(self.pieces[0](self.t0))))
        idx = np.clip(np.searchsorted(self.ends, t), 0, len(self.pieces) - 1)
        for k in np.unique(idx):
            sel = idx == k
            out[sel] = self.pieces[k](t[sel]).T
        return out


def _segment_states(system, pvec, seg: Segment, t, tab=None):
    t = np.clip(t, seg.t0, seg.t1)
    if seg.dense is not None:
        return seg.dense(t)
    if tab is not None:
        from . import kernels as fk

        order = np.argsort(t)
        out = np.empty((t.size, system.n))
        q = tab.index[seg.mode]
        dts = np.ascontiguousarray(t[order] - seg.t0)
        if tab.kind[q] == "series":
            EX, SR = tab.kernel_tables()
            fk.sample_series(q, np.asarray(seg.z0, float), dts, EX, SR, out)
        else:
            fk.sample_segment(q, tab.augment(seg.z0), dts, tab.H, tab.PT, tab.PHI, tab.HS, tab.PTS, tab.PHIS, out)
        res = np.empty_like(out)
        res[order] = out
        return res
    A, b, _, _ = system.affine_numeric(seg.mode, pvec)
    return flow_exact(A, b, seg.z0, t - seg.t0)


# --------------------------------------------------------------------------
# period detection
# --------------------------------------------------------------------------
def detect_period(P, *, tol, max_period=8, confirm=2):
    """Smallest k <= max_period with |P[-1] - P[-1-k]| <= tol (and ``confirm``-1 earlier repeats).

    ``P`` holds Poincare samples of the periodic states, one per row.  A k is not taken
    while the lag-d mismatches of a proper divisor d of k still fall steadily (by more than
    1e-3 of themselves per d samples, twice in a row): the samples are then approaching a
    period-d orbit with alternating deviations (a multiplier near -1 makes lag-2d samples
    agree long before lag-d ones), and the run is not steady yet.
    Returns (k, error) or (None, smallest mismatch found)."""
    P = np.asarray(P, float)
    N = len(P)
    best = math.inf
    for k in range(1, max_period + 1):
        if N < confirm * k + 1:
            break
        err = 0.0
        for c in range(confirm):
            err = max(err, _mismatch(P, N - 1 - c * k, k))
        best = min(best, err)
        if err <= tol:
            if any(_still_falling(P, N, d) for d in range(1, k) if k % d == 0):
                return None, best
            return k, err
    return None, best


def _mismatch(P, i, lag):
    a, b = P[i], P[i - lag]
    return float(np.max(np.abs(a - b))) / (1.0 + float(np.max(np.abs(a))))


def _still_falling(P, N, d):
    """True if the lag-d mismatches at the last three lag-d steps fall by more than 1e-3 each."""
    if N < 3 * d + 1:
        return False
    m0, m1, m2 = (_mismatch(P, N - 1 - j * d, d) for j in range(3))
    return m1 - m0 > 1e-3 * m1 and m2 - m1 > 1e-3 * m2


# --------------------------------------------------------------------------
# the driver
# --------------------------------------------------------------------------
def simulate(system: HybridSystem, pvec, z0, *, t_end: float = math.inf, periods: int | None = None,
             mode0: str | None = None, t0: float = 0.0, options: SimulationOptions | None = None,
             progress=None) -> SimulationResult:
    """Simulate ``system`` at parameter vector ``pvec`` from state ``z0``.

    ``progress``, if given, is called now and then with the number of Poincare
    samples (forcing periods) done so far.  Stops after ``t_end`` time units or ``periods`` Poincare samples (whichever
    comes first), at a confirmed steady state when ``options.stop_at_steady``,
    or after ``options.max_events`` events.  ``mode0`` defaults to the mode
    inferred from ``z0`` (:meth:`HybridSystem.infer_mode`).  Raises
    :class:`ZenoError` on infinitely many events in finite time.
    """
    opts = options or SimulationOptions()
    pvec = np.asarray(pvec, float)
    z = np.array(z0, dtype=float).ravel()
    if z.size != system.n:
        raise InputError(f"initial state has {z.size} entries, system {system.name} has {system.n} states "
                         f"({', '.join(system.state_names)})")
    if not np.all(np.isfinite(z)):
        raise InputError("initial state is not finite; give finite values")
    if periods is None and not math.isfinite(t_end):
        raise InputError("give a final time or a number of periods to simulate")
    if periods is not None and system.poincare is None:
        raise InputError(f"system {system.name} has no Poincare section, so 'periods' has no meaning; give t_end instead")
    mode = mode0 if mode0 is not None else system.infer_mode(z, pvec)
    system.mode(mode)
    tab = _mode_tables(system, pvec, _h_cap(system, pvec, opts), opts.general == "dop853")
    t_stop = t0 + t_end if math.isfinite(t_end) else math.inf
    _check_time_resolution(system, tab, pvec, t0, t_stop, periods)
    if tab.compiled:
        run = _run_compiled(system, tab, pvec, z, tab.index[mode], t0, t_stop, periods, opts, progress)
    else:
        from .signals import keep_signals

        with keep_signals():  # a Ctrl-C that a CasADi call of the DOP853 loop swallows still ends it
            run = _run_python(system, tab, pvec, z, mode, t0, t_stop, periods, opts, progress)
    segments, pt, pz, pseg, t, z, mode, status, message, n_events = run
    res = SimulationResult(system, pvec, segments, [], np.array(pt), np.array(pz).reshape(-1, system.n),
                           np.array(pseg, dtype=int), t, z, mode, status, message, n_events, None, opts)
    res.events = [(sg.t1, sg.mode, sg.exit, segments[k + 1].mode if k + 1 < len(segments) else mode)
                  for k, sg in enumerate(segments) if sg.exit is not None]
    mask = system.periodic_mask
    if len(pt) >= 2:
        k, err = detect_period(res.poincare_z[:, mask], tol=opts.steady_tol, max_period=opts.max_period)
        if k is not None:
            i1 = len(pt) - 1
            i0 = i1 - k
            segs = segments[pseg[i0]:pseg[i1]] if opts.record else []
            res.steady = SteadyState(k, err, pt[i0], pt[i1], segs, res.poincare_z[i0].copy(), res.poincare_z[i1].copy())
        else:
            res.message += (f"; no periodic steady state of period <= {opts.max_period} to "
                            f"{opts.steady_tol:g} (mismatch {err:.3g})")
    return res


def _h_cap(system, pvec, opts):
    """Largest step of the exact-flow grids and of Taylor steps: half a forcing period (or one time unit)."""
    pf = system.period_function()
    return min(opts.max_step, 0.5 * float(pf(pvec)) if pf is not None else 1.0)


def _run_compiled(system, tab, pvec, z, q, t, t_stop, periods, opts, progress=None):
    from . import kernels as fk

    n = system.n
    nx = tab.n_ext
    w = tab.augment(z)
    names = tab.names
    mask = tab.mask
    EX, SR = tab.kernel_tables()
    exit_names = [[e.name for e in system.modes[nm].exits] + [None] for nm in names]  # [-1]: no exit
    cap_seg = 4096 if opts.record else 1
    cap_p = 1024
    SEG_Q = np.empty(cap_seg, dtype=np.int64)
    SEG_T = np.empty((cap_seg, 2))
    SEG_Z0 = np.empty((cap_seg, nx))
    SEG_Z1 = np.empty((cap_seg, nx))
    SEG_X = np.empty(cap_seg, dtype=np.int64)
    PZ = np.empty((cap_p, nx))
    PT_T = np.empty(cap_p)
    PT_SEG = np.empty(cap_p, dtype=np.int64)
    segments, pt, pz, pseg = [], [], [], []
    n_events = 0
    max_periods = -1 if periods is None else int(periods)
    seg_offset = 0
    WORK = np.zeros(4, dtype=np.int64)
    PEND = np.empty(nx + 1)
    steps_period, events_period = _work_bounds(system, opts)
    while True:
        # keep the Poincare history needed for steady-state checks at the start of the buffer
        keep = min(len(pz), 2 * opts.max_period + 2)
        if keep:
            PZ[:keep] = np.array(pz[-keep:])
        npz0 = keep
        done_periods = len(pt)
        mp = -1 if max_periods < 0 else max(0, max_periods - done_periods)
        st, q, t, nseg, npz, n_events = fk.run_kernel(
            q, w, t, t_stop, mp, npz0, opts.max_events, n_events, EX, SR, opts.guard_tol, opts.max_chain,
            opts.zeno_events,
            opts.zeno_window, opts.stop_at_steady, opts.steady_tol, opts.max_period,
            max(0, opts.min_periods - done_periods), mask, opts.record, SEG_Q, SEG_T, SEG_Z0, SEG_Z1, SEG_X,
            PZ, PT_T, PT_SEG, CHUNK_STEPS, steps_period, events_period, WORK, PEND)
        if opts.record and nseg:
            # one copy per kernel call; the segments hold rows of it
            Z0, Z1, TT = SEG_Z0[:nseg, :n].copy(), SEG_Z1[:nseg, :n].copy(), SEG_T[:nseg].tolist()
            for k, (qk, xk) in enumerate(zip(SEG_Q[:nseg].tolist(), SEG_X[:nseg].tolist())):
                segments.append(Segment(names[qk], TT[k][0], TT[k][1], Z0[k], Z1[k], exit_names[qk][xk]))
        for k in range(npz0, npz):
            pt.append(PT_T[k])
            pz.append(PZ[k].copy())
            pseg.append(seg_offset + PT_SEG[k])
        seg_offset += nseg
        if progress is not None:
            progress(len(pt))
        if st == fk.ST_FULL or st == fk.ST_BUDGET:
            continue
        break
    mode = names[q]
    z = w[:n].copy()
    if st == fk.ST_CHAIN:
        raise ZenoError(f"more than {opts.max_chain} transitions at t={t:.12g} without time passing (around mode "
                        f"{mode}); the model chatters between modes (Zeno). Check the guards and domains of these modes"
                        f"{_coarse_time_hint(system, tab, pvec, t)}", t_accumulation=t)
    if st == fk.ST_WINDOW:
        ev = [sg.t1 for sg in segments[-opts.zeno_events:]] if segments else [t]
        raise ZenoError(*_zeno_message(deque(ev), mode, "?"))
    if st in (fk.ST_STEPS, fk.ST_PEREVENTS):
        raise _limit_error(system, pvec, opts, st == fk.ST_STEPS, mode, t)
    if st == fk.ST_FAIL:
        raise _blowup_error(mode, t)
    pz = [x[:n] for x in pz]
    status, message = {fk.ST_TIME: (0, "reached the final time"),
                       fk.ST_PERIODS: (0, f"simulated {periods} periods"),
                       fk.ST_STEADY: (1, "periodic steady state reached"),
                       fk.ST_EVENTS: (2, f"stopped after {n_events} events (max_events)")}[st]
    return segments, pt, pz, pseg, t, z, mode, status, message, n_events


def _run_python(system, tab, pvec, z, mode, t, t_stop, periods, opts, progress=None):
    """Event loop for systems with modes the kernels cannot integrate (operations the Taylor
    interpreter does not know, or ``general="dop853"``): those take scipy's DOP853, the
    others still use the compiled flows."""
    from . import kernels as fk

    EX, SR = tab.kernel_tables()
    segments, pt, pz, pseg = [], [], [], []
    recent = deque(maxlen=opts.zeno_events)
    n_events = 0
    status, message = 0, "reached the final time"
    mask = system.periodic_mask
    dirs_of = {md: np.array([e.direction for e in m.exits], dtype=np.int64) for md, m in system.modes.items()}
    gt = opts.guard_tol
    steps_period, events_period = _work_bounds(system, opts)
    work = [0, 0]  # grid steps and events since the last Poincare sample

    def firing_and_deflate(md, zz):
        q = tab.index[md]
        ne = len(dirs_of[md])
        dfl = np.zeros(max(ne, 1), dtype=np.bool_)
        if tab.KIND[q] >= 0:
            i = fk.firing_any(q, tab.augment(zz), gt, EX, SR, dfl, fk.scratch(EX, SR, tab.n_ext + 1))
            return (None if i < 0 else int(i)), dfl
        if not ne:
            return None, dfl
        g, dg, ddg = system.guard_function(md)(zz, pvec)
        g = np.array(g).ravel()
        scale = 1.0 + float(np.max(np.abs(zz)))
        dfl[:ne] = np.abs(g) <= 1e3 * gt * scale
        return firing_index(g, np.array(dg).ravel(), np.array(ddg).ravel(), dirs_of[md], gt, scale), dfl

    def fire_chain(md, zz, tt):
        nonlocal n_events
        chain = 0
        while True:
            i, dfl = firing_and_deflate(md, zz)
            if i is None:
                return md, zz, dfl
            chain += 1
            if chain > opts.max_chain:
                raise ZenoError(f"more than {opts.max_chain} transitions at t={tt:.12g} without time passing (around "
                                f"mode {md}); the model chatters between modes (Zeno). Check the guards and domains "
                                f"of these modes", t_accumulation=tt)
            ex = system.modes[md].exits[i]
            zn = _apply_reset(system, md, i, zz, pvec)
            if opts.record:
                segments.append(Segment(md, tt, tt, zz.copy(), zz.copy(), ex.name))
            n_events += 1
            if ex.name == system.poincare:
                pt.append(tt)
                pz.append(zn.copy())
                pseg.append(len(segments))
            md, zz = ex.target, zn

    mode, z, deflate = fire_chain(mode, z, t)
    while True:
        if periods is not None and len(pt) >= periods:
            status, message = 0, f"simulated {periods} periods"
            break
        if t >= t_stop:
            break
        if n_events >= opts.max_events:
            status, message = 2, f"stopped after {n_events} events (max_events)"
            break
        q = tab.index[mode]
        dirs = dirs_of[mode]
        dense = None
        if tab.KIND[q] >= 0:
            w_cur = tab.augment(z)
            w_end = np.empty_like(w_cur)
            scale = float(np.max(1.0 + np.abs(w_cur[:-1])))
            dfl, dt = deflate, 0.0
            while True:
                cost = fk.SERIES_STEP_COST if tab.KIND[q] == fk.KIND_SERIES else 1
                budget = max(1, min(CHUNK_STEPS // cost, steps_period + 1 - work[0]))
                slack = fk.END_SLACK * max(1.0, abs(t_stop)) if math.isfinite(t_stop) else 0.0
                dt_k, ei, ns = fk.advance_any(q, w_cur, t_stop - t - dt + slack, dfl, gt * scale, EX, SR, w_end,
                                              budget, fk.scratch(EX, SR, tab.n_ext + 1))
                dt += dt_k
                work[0] += ns
                if ei == -3:
                    raise _blowup_error(mode, t + dt)
                if ei != -2:
                    break
                if work[0] > steps_period:
                    raise _limit_error(system, pvec, opts, True, mode, t + dt)
                w_cur, dfl = w_end.copy(), np.zeros_like(deflate)
            z1 = w_end[:system.n]
            ei = None if ei < 0 else int(ei)
        else:
            dt, ei, z1, dense = _advance_general(system, mode, pvec, z, t, t_stop - t, dirs, deflate[:len(dirs)], opts,
                                                 work, lambda tt: _limit_error(system, pvec, opts, True, mode, tt))
        t1 = min(t + dt, t_stop) if ei is not None else (t_stop if math.isfinite(t_stop) else t + dt)
        if opts.record:
            segments.append(Segment(mode, t, t1, z.copy(), np.asarray(z1, float).copy(),
                                    system.modes[mode].exits[ei].name if ei is not None else None, dense))
        t = t1
        if ei is None:
            z = np.asarray(z1, float)
            break
        ex = system.modes[mode].exits[ei]
        zn = _apply_reset(system, mode, ei, np.asarray(z1, float), pvec)
        n_events += 1
        work[1] += 1
        recent.append(t)
        if len(recent) == recent.maxlen and recent[-1] - recent[0] < opts.zeno_window:
            raise ZenoError(*_zeno_message(recent, mode, ex.name))
        if work[1] > events_period:
            raise _limit_error(system, pvec, opts, False, mode, t)
        mode, z = ex.target, zn
        if ex.name == system.poincare:
            work[0] = work[1] = 0
            pt.append(t)
            pz.append(z.copy())
            pseg.append(len(segments))
            if progress is not None:
                progress(len(pt))
            if opts.stop_at_steady and len(pt) >= opts.min_periods:
                k, _ = detect_period(np.array(pz)[:, mask], tol=opts.steady_tol, max_period=opts.max_period)
                if k is not None:
                    status, message = 1, "periodic steady state reached"
                    break
        mode, z, deflate = fire_chain(mode, z, t)
    return segments, pt, pz, pseg, t, z, mode, status, message, n_events


CHUNK_STEPS = 200_000  # grid steps per kernel call: the kernels return to Python this often (signals)


def _check_time_resolution(system, tab, pvec, t0, t_stop, periods):
    """Refuse up front a run whose times cannot be told apart at the model's own time scale:
    where the spacing of floating-point numbers at the final time exceeds the shortest grid
    step of the exact-flow modes (e.g. a forcing period of 1e30 s), no step would move the
    time and no event could be placed (the run would only end at the step bound)."""
    pf = system.period_function()
    span = t_stop
    if not math.isfinite(span):
        if periods is None or pf is None:
            return
        span = t0 + periods * abs(float(pf(pvec)))
    span = max(abs(t0), abs(span))
    h = _fastest_step(tab)
    if h is None or not math.isfinite(span):
        return
    if np.spacing(span) > h:
        per = f"a forcing period of {float(pf(pvec)):.3g} time units" if pf is not None else f"a final time of {span:.3g}"
        raise SimulationLimitError(
            f"cannot simulate to t = {span:.3g}: at that time floating-point numbers are {np.spacing(span):.3g} "
            f"apart, coarser than the model's fastest time scale ({h:.3g} time units, mode "
            f"{tab.names[int(np.argmin(np.where(tab.affine, tab.H, np.inf)))]}); {per} is far beyond the model's "
            f"time scales: shorten it (check its unit)")


def _coarse_time_hint(system, tab, pvec, t):
    """A note for an error at time ``t`` where floating-point times are coarse against the
    model's fastest time scale (more than 1e-9 of it): there the cause is more likely a forcing
    period or final time far beyond the model's time scales than the model itself."""
    h = _fastest_step(tab)
    if h is None or not math.isfinite(t) or np.spacing(abs(t)) <= 1e-9 * h:
        return ""
    pf = system.period_function()
    per = f" (the forcing period is {float(pf(pvec)):.3g} time units)" if pf is not None else ""
    return (f"; but at t={t:.3g} floating-point times are only {np.spacing(abs(t)):.3g} apart, against the model's "
            f"fastest time scale of {h:.3g}{per}: a forcing period or final time far beyond the "
            f"model's time scales is the likely cause (check its unit)")


def _fastest_step(tab):
    """The shortest grid step of the exact-flow modes (the model's fastest time scale), or None."""
    steps = [tab.H[q] for q in range(len(tab.names)) if tab.affine[q]]
    return min(steps) if steps else None


def _work_bounds(system, opts):
    """(grid steps, events) allowed between two Poincare samples (in the whole run without a section)."""
    return int(opts.max_steps_per_period), int(opts.max_events_per_period)


def _limit_error(system, pvec, opts, steps, mode, t):
    pf = system.period_function()
    per = f" (forcing period {float(pf(pvec)):.6g} time units)" if pf is not None and system.poincare else ""
    within = "within one forcing period" if system.poincare else "in this run"
    if steps:
        what = f"more than {opts.max_steps_per_period} integration steps {within}"
        cause = (f"the period is far longer than the model's time scales{per}" if system.poincare
                 else "the final time is far longer than the model's time scales")
        fix = "shorten it, or raise SimulationOptions.max_steps_per_period"
    else:
        what = f"more than {opts.max_events_per_period} events {within}"
        cause = f"the motion switches modes ever faster{per}"
        fix = "check the guards and resets, or raise SimulationOptions.max_events_per_period"
    return SimulationLimitError(f"simulation stopped at t = {t:.6g} in mode {mode}: {what}; {cause}; {fix}")


def _blowup_error(mode, t):
    return InputError(f"the state stopped being finite at t = {t:.6g} in mode {mode} (the solution blows up, or the "
                      f"vector field is undefined there); check the model and its parameters")


def _apply_reset(system, mode, i, z, pvec):
    ex = system.modes[mode].exits[i]
    if ex.reset is None:
        return z.copy()
    return np.array(system.reset_function(mode, i)(z, pvec)).ravel()


def _zeno_message(recent, mode, name):
    tt = np.array(recent)
    d = np.diff(tt)
    d = d[d > 0]
    est, t_acc = "", None
    if d.size >= 3:
        r = d[-1] / d[-2] if d[-2] > 0 else 0
        if 0 < r < 1:
            t_acc = tt[-1] + d[-1] * r / (1 - r)
            est = f"; events accumulate at t = {t_acc:.12g}"
    return (f"Zeno behaviour: {len(tt)} events within {tt[-1] - tt[0]:.3g} time units up to t = {tt[-1]:.12g} "
            f"(mode {mode}, transition {name}){est}; the model has infinitely many events in finite time - "
            f"add a sticking mode or a restitution threshold"), t_acc
