"""Continuation of hybrid periodic orbits through mode-sequence changes.

This module joins the pieces: the collocation BVP of a signature
(:mod:`hybridcont.orbits.bvp`), Floquet multipliers (:mod:`hybridcont.orbits.floquet`),
bifurcation test functions (:mod:`hybridcont.core.bifurcation`) and the generic
continuation core (:mod:`hybridcont.core.continuation`), which sees only a residual,
a Jacobian, monitors and test functions.

**Unknowns.**  ``u = [w U, q]``: the BVP unknowns ``U`` scaled by ``w =
1/sqrt(len(U))`` (so that a step of the pseudo-arclength moves the parameter
and the profile alike) and the free parameter ``q`` in its display unit (ms,
mN, ...).

**Validity of a signature.**  A solution of the BVP of a signature is a
trajectory of the hybrid system only while

* every segment has a positive duration (test ``MS:T@i``);
* no exit guard of a segment's mode reaches its firing side inside the segment
  (test ``GR:<exit>@i``: the maximum over the segment of the signed guard, with
  the known zeros at the segment's ends divided out, so that a crossing that
  turns tangential at an end is caught too);
* every zero-duration visit still fires at once (test ``MS:via@i``).

These are test functions of the core; when one changes sign the point is
located (GR = grazing of a guard, MS = another mode-sequence change), a point
just beyond it is computed on the old branch, one forcing period is simulated
from its initial state to read the new mode sequence, the new BVP is posed and
converged there, and continuation goes on in the same direction.  Folds (FP,
reported as SN), period doublings (PD) and Neimark-Sacker points (NS) are
detected on every piece.
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from ..core.bifurcation import is_stable, ns_test, pd_test
from ..core.continuation import (ContinuationProblem, ContinuationSettings, HookAction, Monitor, PseudoArclength,
                           TestFunction, iterate)
from ..errors import ConvergenceError, InputError
from .floquet import floquet_multipliers
from ..core.newton import newton
from .bvp import HybridOrbitBVP, _exit_index, exit_chain
from ..simulation.simulator import SimulationOptions, SteadyState, simulate

__all__ = ["OrbitSettings", "OrbitPoint", "OrbitBranch", "continue_orbits", "orbit_from_simulation",
           "period_doubling_start"]


@dataclass(frozen=True, kw_only=True)
class OrbitSettings:
    """Settings of periodic-orbit continuation (the core's settings are separate).

    ntst, ncol: collocation mesh per segment; adapt_mesh: equidistribute the mesh of
    every new signature; max_restarts: mode-sequence changes allowed; restart_step:
    arclength of the step taken beyond a located change; detect_pd, detect_ns;
    profile_every: store the profile every k-th point; check_validity: detect
    mode-sequence changes (switch off when continuing a grazing condition itself)."""

    ntst: int = 10
    ncol: int = 4
    adapt_mesh: bool = False
    max_restarts: int = 60
    restart_step: float = 1e-8
    detect_pd: bool = True
    detect_ns: bool = True
    profile_every: int = 10
    stability_tol: float = 1e-7
    check_validity: bool = True

    def __post_init__(self):
        if self.ntst < 2 or self.ncol < 1 or self.ncol > 8:
            raise InputError("orbit settings: need ntst >= 2 and 1 <= ncol <= 8")
        if self.max_restarts < 0:
            raise InputError("orbit settings: max_restarts must be >= 0")
        if not self.restart_step > 0:
            raise InputError("orbit settings: restart_step must be positive")


@dataclass
class OrbitPoint:
    """A point of a traced orbit branch (all quantities in display units)."""

    index: int
    param: float
    monitors: dict
    multipliers: np.ndarray
    stable: bool
    signature_id: int
    label: str | None
    kind: str | None
    info: str = ""
    U: np.ndarray | None = None
    pvec: np.ndarray | None = None


@dataclass
class OrbitBranch:
    parameter: str
    unit: str
    points: list = field(default_factory=list)
    special: list = field(default_factory=list)  # OrbitPoint with label
    signatures: list = field(default_factory=list)  # Signature per id
    bvps: list = field(default_factory=list)  # HybridOrbitBVP per signature id
    status: int = -1
    message: str = ""

    def monitor(self, name):
        return np.array([p.monitors[name] for p in self.points])

    @property
    def params(self):
        return np.array([p.param for p in self.points])

    @property
    def stable(self):
        return np.array([p.stable for p in self.points])


# --------------------------------------------------------------------------
# the continuation problem of one signature
# --------------------------------------------------------------------------
class _SignatureProblem:
    """Residual, Jacobian, monitors and validity tests of one signature's BVP."""

    def __init__(self, problem, bvp: HybridOrbitBVP, pvec, params, factors, settings: OrbitSettings):
        self.problem = problem
        self.bvp = bvp
        self.system = bvp.system
        self.p0 = np.array(pvec, float)
        self.params = list(params)  # free parameters, the first is the main one
        self.ips = [self.system.parameter_names.index(q) for q in self.params]
        self.ip = self.ips[0]
        self.param = self.params[0]
        self.factors = np.asarray(factors, float)  # SI per display unit of each free parameter
        self.nf = len(self.params)
        self.w = 1.0 / math.sqrt(bvp.n_unknowns)
        self.N = bvp.n_unknowns + self.nf
        self._cache = {}
        self.settings = settings
        self.fold_condition = False
        self.pd_condition = False
        self.graze = []  # transitions whose grazing condition is held (monitors "graze:<exit>")
        self._guard_jacobians = {}
        self._mapped = {}
        self._prepare_validity()

    # ---- coordinates ------------------------------------------------------
    def split(self, u):
        u = np.asarray(u, float)
        U = u[:-self.nf] / self.w
        p = self.p0.copy()
        p[self.ips] = u[-self.nf:] * self.factors
        return U, p

    def join(self, U, pvec):
        return np.concatenate([np.asarray(U, float) * self.w, np.asarray(pvec)[self.ips] / self.factors])

    def _eval(self, u):
        key = u.tobytes()
        r = self._cache.get(key)
        if r is None:
            U, p = self.split(u)
            F, JU, Jp = self.bvp.evaluate(U, p)
            m, mU, mp = self.bvp.monitors(U, p)
            r = (F, JU, Jp, m, mU, mp)
            if len(self._cache) > 256:
                self._cache.clear()
            self._cache[key] = r
        return r

    def residual(self, u):
        key = ("r", u.tobytes())
        r = self._cache.get(key)
        if r is None:
            full = self._cache.get(u.tobytes())
            if full is not None:
                return full[0]
            U, p = self.split(u)
            r = self.bvp.residual(U, p)
            self._cache[key] = r
        return r

    def jacobian(self, u):
        import scipy.sparse as sp

        _, JU, Jp, *_ = self._eval(u)
        return sp.hstack([JU / self.w, sp.csc_matrix(Jp[:, self.ips] * self.factors[None, :])], format="csc")

    # ---- fold condition (minimally augmented) --------------------------------
    def _fold(self, u):
        """g and its gradient: [F_U b; c^T 0] [v; g] = [0; 1]; g = 0 exactly at a fold of the
        orbit branch in the main parameter (F_U singular); dg/dz = -w^T (F_U)_z v with w from the
        transposed system.  The borders b, c are null vectors at the start of the piece."""
        key = ("fold", u.tobytes())
        r = self._cache.get(key)
        if r is not None:
            return r
        U, p = self.split(u)
        JU = self._eval(u)[1]  # cached with the residual's Jacobian
        if getattr(self, "_border", None) is None:
            self._border = _initial_borders(JU)
        v, g, w = _bordered_solve(JU, *self._border)
        gU, gp = self.bvp.fold_gradient(U, p, v, w)
        grad = np.concatenate([-gU / self.w, -gp[self.ips] * self.factors])
        r = (float(g), grad)
        self._cache[key] = r
        self._cache[("foldvec", u.tobytes())] = (v, w)
        return r

    def _pd(self, u):
        """Period-doubling condition and its gradient, minimally augmented as the fold condition
        but on the anti-periodic Jacobian (:meth:`HybridOrbitBVP.pd_jacobian`): g = 0 exactly
        where a Floquet multiplier is -1."""
        key = ("pd", u.tobytes())
        r = self._cache.get(key)
        if r is not None:
            return r
        U, p = self.split(u)
        JA = self.bvp.pd_jacobian(U, p)
        if getattr(self, "_pd_border", None) is None:
            self._pd_border = _initial_borders(JA)
        v, g, w = _bordered_solve(JA, *self._pd_border)
        gU, gp = self.bvp.pd_gradient(U, p, v, w)
        r = (float(g), np.concatenate([-gU / self.w, -gp[self.ips] * self.factors]))
        self._cache[key] = r
        return r

    def _graze(self, u, exit_name):
        """Grazing condition of transition ``exit_name``: the largest value over the orbit of its
        signed guard (firing side positive; zero where the orbit touches the guard tangentially)
        and its exact gradient.  At an interior maximum only the state at the maximising time
        moves the value to first order (envelope theorem), and that state is the collocation
        polynomial's interpolation of the basis-point states."""
        from scipy.optimize import minimize_scalar

        from .collocation import lagrange_matrix

        key = ("graze", exit_name, u.tobytes())
        r = self._cache.get(key)
        if r is not None:
            return r
        U, p = self.split(u)
        bvp, sys_ = self.bvp, self.system
        parts = bvp.unpack(U)
        best = None
        for i, sg in enumerate(bvp.signature):
            exits = sys_.mode(sg.mode).exits
            ks = [k for k, e in enumerate(exits) if e.name == exit_name]
            if not ks:
                continue
            k = ks[0]
            sgn = float(exits[k].direction or 1)
            X, _ = parts[i]
            c = bvp.colls[i]
            tau = self.fine[i]
            phi = sgn * self._guards_on_grid(i, X, p)[0][k]
            j = int(np.argmax(phi))
            gf = sys_.guard_function(sg.mode)

            def neg(t, X=X, c=c, gf=gf, k=k, sgn=sgn):
                return -sgn * float(np.array(gf(c.evaluate(X, [t])[0], p)[0]).ravel()[k])

            res = minimize_scalar(neg, bounds=(tau[max(j - 1, 0)], tau[min(j + 1, len(tau) - 1)]), method="bounded",
                                  options={"xatol": 1e-13})
            t_star, val = (float(res.x), -float(res.fun)) if -res.fun >= phi[j] else (float(tau[j]), float(phi[j]))
            if best is None or val > best[0]:
                best = (val, i, k, t_star, sgn)
        if best is None:
            raise InputError(f"graze:{exit_name}: no segment of the orbit ({bvp.signature.describe()[:80]}) is in a "
                             f"mode with the transition '{exit_name}'; hold the grazing of an exit of a visited mode")
        val, i, k, t_star, sgn = best
        c = bvp.colls[i]
        X, _ = parts[i]
        x = c.evaluate(X, [t_star])[0]
        jf = self._guard_jacobians.get((bvp.signature[i].mode, k))
        if jf is None:
            expr = sys_.mode(bvp.signature[i].mode).exits[k].expr
            jf = ca.Function("gj", [sys_.z, sys_.p], [ca.jacobian(expr, sys_.z), ca.jacobian(expr, sys_.p)])
            self._guard_jacobians[(bvp.signature[i].mode, k)] = jf
        gx, gp = (np.array(a).ravel() for a in jf(x, p))
        jint = int(np.clip(np.searchsorted(c._mesh, t_star, side="right") - 1, 0, c.ntst - 1))
        B = lagrange_matrix(c.scheme.nodes, [(t_star - c._mesh[jint]) / c._h[jint]])[0]
        gU = np.zeros(bvp.n_unknowns)
        n, off = sys_.n, int(bvp.offsets[i])
        for b_, row in zip(B, jint * c.ncol + np.arange(c.ncol + 1)):
            gU[off + row * n: off + (row + 1) * n] += sgn * b_ * gx
        r = (val, np.concatenate([gU / self.w, sgn * gp[self.ips] * self.factors]))
        self._cache[key] = r
        return r

    def _cusp(self, u):
        """Cusp test on a fold curve: the normal-form coefficient w^T F_UU[v, v] / (|w| |v|^2)
        with v, w the null vectors of the fold condition; it changes sign where two fold
        curves meet (the orientations of v, w are fixed by the borders, so the sign is too)."""
        key = u.tobytes()
        vw = self._cache.get(("foldvec", key))
        if vw is None:  # evicted from the cache: recompute
            self._cache.pop(("fold", key), None)
            self._fold(u)
            vw = self._cache[("foldvec", key)]
        v, w = vw
        U, p = self.split(u)
        a = self.bvp.fold_quadratic(U, p, v, w)
        return a / (np.linalg.norm(w) * np.linalg.norm(v) ** 2)

    def monitors(self):
        mons = [Monitor.component(q, j - self.nf) for j, q in enumerate(self.params)]
        if self.fold_condition:
            mons.append(Monitor("fold", lambda u: self._fold(u)[0], lambda u: self._fold(u)[1]))
        if self.pd_condition:
            mons.append(Monitor("pd", lambda u: self._pd(u)[0], lambda u: self._pd(u)[1]))
        for name in self.graze:
            mons.append(Monitor(f"graze:{name}", lambda u, name=name: self._graze(u, name)[0],
                                lambda u, name=name: self._graze(u, name)[1]))
        for k, name in enumerate(self.bvp.monitor_names):
            if name in self.params:
                continue
            mons.append(Monitor(name, (lambda u, k=k: float(self._eval(u)[3][k])),
                                (lambda u, k=k: np.append(self._eval(u)[4][k] / self.w,
                                                          self._eval(u)[5][k, self.ips] * self.factors))))
        return mons

    # ---- stability -------------------------------------------------------
    def multipliers(self, u):
        key = ("mu", u.tobytes())
        mu = self._cache.get(key)
        if mu is None:
            U, p = self.split(u)
            mu = floquet_multipliers(self.bvp, U, p)
            self._cache[key] = mu
        return mu

    # ---- validity tests ----------------------------------------------------
    def _prepare_validity(self):
        """Classify, per segment, which exit guards vanish at the segment's start/end."""
        bvp, sys_ = self.bvp, self.system
        self.fine = []
        self.tests = []  # (label, kind, segment, exit index, entry?, terminal?)
        for i, sg in enumerate(bvp.signature):
            c = bvp.colls[i]
            tau = np.linspace(0.0, 1.0, 8 * c.ntst + 1)
            self.fine.append(tau)
            term = _exit_index(sys_, sg.mode, sg.exit)
            self.tests.append((f"MS:T@{i}", "duration", i, None, False, False))
            for k, ex in enumerate(sys_.mode(sg.mode).exits):
                self.tests.append((f"GR:{ex.name}@{i}", "guard", i, k, None, k == term))
            for j, (m, e) in enumerate(sg.via):
                self.tests.append((f"MS:via{j}@{i}", "via", i, (m, e), False, False))
        # entry flags from the current solution: guards that are zero at a segment start
        self.entry = {}
        self._ref = None

    def set_reference(self, U, p):
        bvp, sys_ = self.bvp, self.system
        parts = bvp.unpack(U)
        for i, sg in enumerate(bvp.signature):
            X, T = parts[i]
            g, dg, _ = sys_.guard_function(sg.mode)(X[0], p)
            g = np.array(g).ravel()
            dg = np.array(dg).ravel() * T
            scale = 1.0 + float(np.max(np.abs(X[0])))
            for k in range(len(g)):
                # order of the known zero of the guard at the segment start (0: none)
                order = 0
                if abs(g[k]) <= 1e-7 * scale:
                    order = 1 if abs(dg[k]) > 1e-6 * scale else 2
                self.entry[(i, k)] = order

    def validity(self, u) -> dict:
        key = ("val", u.tobytes())
        out = self._cache.get(key)
        if out is not None:
            return out
        U, p = self.split(u)
        bvp, sys_ = self.bvp, self.system
        parts = bvp.unpack(U)
        out = {}
        for label, kind, i, k, _, term in self.tests:
            X, T = parts[i]
            sg = bvp.signature[i]
            if kind == "duration":
                out[label] = T
            elif kind == "guard":
                out[label] = self._excursion(i, k, X, T, p, term)
            else:
                m, e = k
                # state after the segment's exit and the visits before this one
                x = X[-1]
                for mm, kk in exit_chain(sys_, sg):
                    if mm == m:
                        break
                    x = np.array(sys_.reset_function(mm, kk)(x, p)).ravel()
                kk = _exit_index(sys_, m, e)
                ex = sys_.mode(m).exits[kk]
                g = float(np.array(sys_.guard_function(m)(x, p)[0]).ravel()[kk])
                s = ex.direction or 1
                out[label] = s * g
        self._cache[key] = out
        return out

    def _excursion(self, i, k, X, T, p, terminal):
        """max over the segment of the signed guard (firing side positive), deflated at known zeros."""
        sys_ = self.system
        sg = self.bvp.signature[i]
        ex = sys_.mode(sg.mode).exits[k]
        c = self.bvp.colls[i]
        tau = self.fine[i]
        g, dg, ddg = self._guards_on_grid(i, X, p)
        g = g[k]
        dg = dg[k] * T  # d/dtau
        ddg = ddg[k] * T * T
        s = ex.direction if ex.direction != 0 else (-1.0 if g[len(g) // 2] > 0 else 1.0)
        phi = s * g
        entry = self.entry.get((i, k), 0)
        div = np.ones_like(tau)
        if entry:
            div = div * tau ** entry
        if terminal:
            div = div * (1.0 - tau)
        with np.errstate(divide="ignore", invalid="ignore"):
            psi = phi / div
        # limits at the known zeros (the other factor of div is 1 there)
        if entry == 1:
            psi[0] = s * dg[0]
        elif entry == 2:
            psi[0] = 0.5 * s * ddg[0]
        if terminal:
            psi[-1] = -s * dg[-1]
        j = int(np.nanargmax(psi))
        best = float(psi[j])
        if 0 < j < len(tau) - 1 and abs(best) < 0.05 * (1.0 + float(np.max(np.abs(phi)))):
            best = self._refine_max(c, X, p, sg.mode, k, s, tau[j - 1], tau[j + 1], entry, terminal, best)
        # a short segment's guard profile scales like T^(order of its known zeros): normalise,
        # so that the sign stays well resolved while a newly inserted segment is still tiny
        order = entry + (1 if terminal else 0)
        return best / max(abs(T), 1e-300) ** order if order else best

    def _guards_on_grid(self, i, X, p):
        """All exit guards of segment i and their time derivatives on its fine grid (cached)."""
        key = ("grid", i, X.tobytes(), p.tobytes())
        r = self._cache.get(key)
        if r is None:
            sg = self.bvp.signature[i]
            c = self.bvp.colls[i]
            tau = self.fine[i]
            Z = c.evaluate(X, tau)
            gf = self._mapped.get((sg.mode, len(tau)))
            if gf is None:
                gf = self.system.guard_function(sg.mode).map(len(tau))
                self._mapped[(sg.mode, len(tau))] = gf
            g, dg, ddg = gf(Z.T, np.tile(p[:, None], (1, len(tau))))
            r = (np.array(g), np.array(dg), np.array(ddg))
            self._cache[key] = r
        return r

    def _refine_max(self, c, X, p, mode, k, s, a, b, entry, terminal, best):
        from scipy.optimize import minimize_scalar

        gf = self.system.guard_function(mode)

        def neg(t):
            z = c.evaluate(X, [t])[0]
            v = s * float(np.array(gf(z, p)[0]).ravel()[k])
            d = (t ** entry if entry else 1.0) * ((1.0 - t) if terminal else 1.0)
            return -v / d

        r = minimize_scalar(neg, bounds=(a, b), method="bounded", options={"xatol": 1e-12})
        return max(best, -float(r.fun))

    def test_functions(self):
        tfs = []
        for label, *_ in (self.tests if self.settings.check_validity else ()):
            if any(label.startswith(f"GR:{name}@") for name in self.graze):
                continue  # held at zero: its own grazing is the curve, not a change of sequence
            tfs.append(TestFunction(label, lambda pt, label=label: float(self.validity(pt.u)[label])))
        if self.settings.detect_pd:
            tfs.append(TestFunction("PD", lambda pt: float(np.real(pd_test(self.multipliers(pt.u))))))
        if self.settings.detect_pd and not self.fold_condition:
            # a real multiplier through +1 where the parameter does not turn: a branch point, e.g.
            # where a period-2 branch merges with the doubled period-1 orbit at the other PD
            def bp_valid(pt):
                t = np.asarray(pt.tangent, float)
                return abs(t[-self.nf]) > 1e-2 * np.linalg.norm(t)

            tfs.append(TestFunction("BP", lambda pt: float(np.real(np.prod(self.multipliers(pt.u) - 1.0))),
                                    validate=bp_valid))
        if self.settings.detect_ns:
            def ns_valid(pt):
                mu = self.multipliers(pt.u)
                return bool(np.any((np.abs(np.abs(mu) - 1.0) < 1e-4) & (np.abs(np.imag(mu)) > 1e-6)))

            tfs.append(TestFunction("NS", lambda pt: float(np.real(ns_test(self.multipliers(pt.u)))), validate=ns_valid))
        if self.fold_condition:
            tfs.append(TestFunction("CP", lambda pt: float(self._cusp(pt.u))))
        return tfs

    def continuation_problem(self):
        return ContinuationProblem(residual=self.residual, jacobian=self.jacobian, monitors=self.monitors(),
                                   name=f"orbits:{self.bvp.signature.describe()[:60]}")


def _initial_borders(J):
    """Borders (b, c) of a minimally augmented condition: approximate left and right null
    vectors of J from one solve of J bordered with random vectors."""
    import scipy.sparse as sp_
    import scipy.sparse.linalg as spla

    n = J.shape[0]
    rng = np.random.default_rng(1)
    r1, r2 = rng.standard_normal(n), rng.standard_normal(n)
    lu0 = spla.splu(sp_.bmat([[J, sp_.csc_matrix(r1[:, None])], [sp_.csr_matrix(r2[None, :]), None]], format="csc"))
    e = np.zeros(n + 1)
    e[-1] = 1.0
    v0 = lu0.solve(e)[:n]
    w0 = lu0.solve(e, trans="T")[:n]
    return w0 / np.linalg.norm(w0), v0 / np.linalg.norm(v0)


def _bordered_solve(J, b, c):
    """[J b; c^T 0] [v; g] = [0; 1] and the transposed system: (v, g, w); g = 0 exactly where
    J is singular, v and w its right and left null vectors there."""
    import scipy.sparse as sp_
    import scipy.sparse.linalg as spla

    n = J.shape[0]
    lu = spla.splu(sp_.bmat([[J, sp_.csc_matrix(b[:, None])], [sp_.csr_matrix(c[None, :]), None]], format="csc"))
    e = np.zeros(n + 1)
    e[-1] = 1.0
    vg = lu.solve(e)
    wh = lu.solve(e, trans="T")
    return vg[:n], float(vg[n]), wh[:n]


# --------------------------------------------------------------------------
# driver
# --------------------------------------------------------------------------
def orbit_from_simulation(problem, pvec, z0, *, periods=300, options=None):
    """Simulate to a periodic steady state; returns the SimulationResult (raises if none)."""
    res = simulate(problem.system, pvec, z0, periods=periods, options=options or SimulationOptions())
    if res.steady is None:
        raise InputError(f"the simulation from the given start reached no periodic steady state in {periods} periods "
                         f"({res.message}); choose another start or more periods")
    return res


def _one_period(problem, pvec, z0, mode0, k=1):
    """Simulate 2k Poincare periods from z0 and return a SteadyState-like record of the
    last k: their start is a real section crossing, so the mode sequence read from them
    starts correctly even when an event moved across the section."""
    res = simulate(problem.system, pvec, z0, periods=2 * k, mode0=mode0,
                   options=SimulationOptions(max_period=1, steady_tol=1e300))
    i0 = int(res.poincare_seg[k - 1])
    i1 = int(res.poincare_seg[2 * k - 1])
    segs = res.segments[i0:i1]  # the transitions right after the last section belong to the next period
    fake = SteadyState(k, 0.0, res.poincare_t[k - 1], res.t_final, segs, res.poincare_z[k - 1].copy(), res.z_final)
    return res, fake


def continue_orbits(problem, pvec, start, *, parameter: str, settings: ContinuationSettings,
                    orbit_settings: OrbitSettings = OrbitSettings(), bounds=None, callback=None, log=None,
                    extra_parameters=(), active=None, events=(), period_k: int = 1, tangent0=None):
    """Trace periodic orbits of ``problem`` in ``parameter`` from ``start``.

    ``start``: a SimulationResult with a steady state, or a tuple ``(bvp, U)``.
    ``bounds``: (lo, hi) of the parameter in its display unit.  ``callback(point,
    branch)`` is called with every :class:`OrbitPoint` (e.g. to write HDF5).
    ``extra_parameters`` are freed too, and as many monitors must then be held
    fixed with ``active={monitor: value}`` (e.g. a grazing condition, or Vavg = 0):
    this is multi-parameter continuation of a condition.  ``events``: user
    :class:`~hybridcont.core.continuation.Event` s on monitors.  Returns an
    :class:`OrbitBranch`.
    """
    from ..model.units import si_factor

    sys_ = problem.system
    params = [parameter] + [q for q in extra_parameters if q != parameter]
    factors = [si_factor(sys_.parameter(q).shown_unit) for q in params]
    unit = sys_.parameter(parameter).shown_unit
    monitors_fn = getattr(problem, "orbit_monitors", None)
    active = dict(active or {})
    if len(active) != len(params) - 1:
        raise InputError(f"{len(params)} free parameters ({', '.join(params)}) need {len(params) - 1} fixed "
                         f"monitor(s), got {len(active)}; add active monitors or free fewer parameters")
    k_per = int(period_k)
    if isinstance(start, tuple):
        bvp, U = start
        k_per = _forcing_periods(sys_, bvp.signature) or k_per
        if not active:
            U = bvp.solve(U, pvec)
    else:
        if start.steady is None:
            raise InputError("the start simulation has no periodic steady state")
        k_per = start.steady.k
        bvp, U0 = HybridOrbitBVP.from_simulation(start, ntst=orbit_settings.ntst, ncol=orbit_settings.ncol,
                                                 monitors=monitors_fn)
        U = bvp.solve(U0, pvec)
    if orbit_settings.adapt_mesh:
        bvp, U = bvp.remesh(U)
        U = bvp.solve(U, pvec)
    branch = OrbitBranch(parameter, unit)
    p_cur = np.array(pvec, float)
    direction = settings.direction
    lo, hi = bounds if bounds is not None else (-math.inf, math.inf)
    core_bounds = dict(settings.bounds)
    core_bounds[parameter] = (lo, hi)
    steps_left = settings.max_steps
    restarts = 0
    history = []  # (signature, parameter) at each restart, against ping-pong between two sequences
    tangent_hint = None if tangent0 is None else np.asarray(tangent0, float)
    while True:
        sp = _SignatureProblem(problem, bvp, p_cur, params, factors, orbit_settings)
        sp.fold_condition = "fold" in active
        sp.pd_condition = "pd" in active
        sp.graze = [k.split(":", 1)[1] for k in active if k.startswith("graze:")]
        sp.set_reference(U, p_cur)
        branch.signatures.append(bvp.signature)
        branch.bvps.append(bvp)
        sid = len(branch.signatures) - 1
        if log:
            log(f"signature {sid}: {len(bvp.signature)} segments: {bvp.signature.describe()}")
        cp = sp.continuation_problem()
        st = _replace(settings, bounds=core_bounds, direction=direction, direction_monitor=parameter,
                      max_steps=max(1, steps_left), detect_branch_points=False,
                      fold_monitors=() if sp.fold_condition else (parameter,))  # on a fold curve: CP
        u0 = sp.join(U, p_cur)
        last = {"pt": None}

        def hook(pt):
            if pt.label and (pt.label.startswith("GR:") or pt.label.startswith("MS:")):
                return HookAction.RESTART
            return None

        try:
            run = iterate(cp, PseudoArclength(), st, u0, test_functions=sp.test_functions(), callback=hook,
                          tangent0=tangent_hint, active=active or None, events=events)
            first = [next(run)]
        except StopIteration:
            first = []
        except ConvergenceError as exc:
            if restarts == 0:
                raise
            # the new piece cannot start (a singular point of the extended system right at the
            # change): the branch ends there, everything computed so far is kept
            branch.status = 2
            branch.message = f"the branch ends at the mode-sequence change at {parameter} = {history[-1][1]:.9g}: {exc}"
            break
        restart = None
        for pt in itertools.chain(first, run):
            op = _record(sp, pt, branch, sid, orbit_settings)
            ends = op.label in ("BP", "SN") and k_per > 1 and _repeats(sys_, sp.bvp, *sp.split(pt.u), k_per)
            if ends:  # through this point the branch would go on as the phase-shifted copy of itself
                op.label, op.info = "BP", f"the period-{k_per} orbit merges with the lower-period orbit (its PD)"
            if callback is not None:
                callback(op, branch)
            if log:
                log(_describe(op, unit))
            last["pt"] = pt
            if pt.label and (pt.label.startswith("GR:") or pt.label.startswith("MS:")):
                restart = pt
            if ends:
                merged = op
                break
        else:
            merged = None
        if merged is not None:
            branch.status = 1
            branch.message = (f"the period-{k_per} orbit has become the lower-period orbit traversed repeatedly at "
                              f"BP ({parameter} = {merged.param:.9g}): the branch ends there")
            break
        steps_left -= max(0, (last["pt"].step if last["pt"] is not None else 0))
        status = run.status
        if status != 4 or restart is None:
            branch.status = status
            branch.message = run.message
            break
        if restarts >= orbit_settings.max_restarts:
            branch.status = 3
            branch.message = f"stopped after {restarts} mode-sequence changes (max_restarts)"
            break
        restarts += 1
        # a point just beyond the change, on the old branch; the step grows until the
        # simulated mode sequence there differs from the old one and its BVP converges
        new = None
        same = None
        mon_old = dict(restart.monitors)
        U_s, p_s = sp.split(restart.u)
        history.append((tuple(bvp.signature), float(restart.u[-sp.nf])))
        beyond = {}  # restart_step factor -> point that far beyond on the old branch (solved once)

        def step(fac, sp=sp, cp=cp, restart=restart):
            if fac not in beyond:
                beyond[fac] = _step_beyond(sp, cp, restart, orbit_settings.restart_step * fac)[0]
            return beyond[fac]

        t_b = np.asarray(restart.tangent, float)  # _step_beyond steps along the restart's tangent
        for fac in (1.0, 10.0, 100.0, 1e3, 1e4):
            u_b = step(fac)
            U_b, p_b = sp.split(u_b)
            # the new mode sequence is read beyond the point along the branch, or - when the branch
            # turns back there (a crossing that becomes tangential and disappears) - from the
            # point's own state with the parameters moved to the other side
            for U_c, p_c in ((U_b, p_b), (U_s, 2 * p_s - p_b)):
                new = _new_signature(problem, sp, U_c, p_c, orbit_settings, monitors_fn, k_per)
                if new is not None and tuple(new[0].signature) == tuple(bvp.signature):
                    if same is None:
                        same = (U_b, p_b)
                    new = None
                    continue
                if new is not None and _plausible(problem, new, params, factors, orbit_settings, bvp.signature,
                                                  mon_old) and not _ping_pong(history, new, sp):
                    break
                new = None
            if new is not None:
                break
        direction = 1 if t_b[-sp.nf] >= 0 else -1  # the main parameter's component
        if new is None and _invalid_beyond(sp, restart, step):
            # near a corner (two events coinciding) the simulated order of the events is decided
            # by the simulation's transient: try the sequences one local change away instead
            new = _neighbour_signature(problem, sp, restart, step, orbit_settings, monitors_fn, params, factors,
                                       mon_old, history, log)
        if new is None and same is not None:
            # a false alarm: beyond the located point the mode sequence is unchanged
            if log:
                log(f"no mode-sequence change beyond {restart.label}; going on")
            U, p_cur = same
            tangent_hint = np.asarray(restart.tangent, float)  # same unknowns: keep the orientation
            continue
        if new is None:
            branch.status = 2
            branch.message = f"could not pose the new mode sequence after {restart.label} (Newton failed)"
            break
        old_len = len(bvp.signature)
        bvp, U, p_cur, k_new = new
        # preferred orientation: where an inserted segment grows, else the old parameter direction
        prefer = np.zeros(bvp.n_unknowns + len(params))
        if len(bvp.signature) > old_len:
            prefer[int(bvp.offsets[k_new]) + bvp.colls[k_new].nx] = 1.0
        else:
            prefer[-len(params)] = direction
        tangent_hint = (_choose_tangent(problem, bvp, U, p_cur, params, factors, orbit_settings,
                                        100 * orbit_settings.restart_step, prefer) if len(params) == 1 else None)
        if steps_left <= 0:
            branch.status = 0
            branch.message = "reached the maximum number of steps"
            break
    return branch


def _repeats(system, bvp, U, p, k, tol=1e-6):
    """True if the period-k orbit (bvp, U) repeats itself after fewer forcing periods: the state
    just after an earlier pass through the Poincare section equals the initial one."""
    if system.poincare is None:
        return False
    per = system.periodic_mask
    parts = bvp.unpack(U)
    z0 = parts[0][0][0]
    sig = bvp.signature
    for i in range(len(sig) - 1):
        passes = _forcing_periods(system, sig[:i + 1])
        if 0 < passes < k and k % passes == 0 and sig[i + 1].mode == sig[0].mode:
            x = parts[i + 1][0][0]
            if np.max(np.abs(x[per] - z0[per])) <= tol * (1.0 + np.max(np.abs(z0[per]))):
                return True
    return False


def _forcing_periods(system, signature):
    """Number of forcing periods of an orbit of ``signature``: how often its transitions pass
    the Poincare section (0 if the system has none)."""
    if system.poincare is None:
        return 0
    return sum(1 for sg in signature for m, k in exit_chain(system, sg)
               if system.mode(m).exits[k].name == system.poincare)


def _plausible(problem, new, params, factors, orbit_settings, old_signature, mon_old):
    """A new signature is accepted when it is a neighbour of the old one (at most two
    segments more or fewer), its converged orbit continues the old one (monitors and free
    parameters close to their values at the change) and it passes its own validity tests
    with a margin: positive durations, zero-duration visits that fire clearly."""
    bvp, U, p, _ = new
    if abs(len(bvp.signature) - len(old_signature)) > 2:
        return False
    sp = _SignatureProblem(problem, bvp, p, params, factors, orbit_settings)
    sp.set_reference(U, p)
    u = sp.join(U, p)
    mons = dict(zip(params, u[-len(params):]))
    mons.update(bvp.monitor_values(U, p))
    for k, v0 in mon_old.items():
        if k in mons and abs(mons[k] - v0) > 1e-2 * (1.0 + abs(v0)):
            return False
    vals = sp.validity(u)
    for label, v in vals.items():
        if label.startswith("MS:T") and not v > 0:
            return False
        if label.startswith("MS:via") and not v > 1e-9:
            return False
    # guard excursions on the firing side, on segments long enough for the sign of the deflated
    # test to be meaningful (on a just-inserted short segment the guard's known zeros at both ends
    # dominate) and not for a segment's own exit guard
    durs = bvp.durations(U)
    long_ = durs > 1e-4 * float(np.sum(np.abs(durs)))
    for label, kind, i, k, _, term in sp.tests:
        if kind == "guard" and not term and long_[i] and vals[label] > _GR_TOL:
            return False
    return True


# a guard excursion above this (firing side, nondimensional) makes a new signature invalid
_GR_TOL = 1e-9


def _invalid_beyond(sp, restart, step):
    """True if the test that located ``restart`` is on its invalid side just beyond it
    (``step(fac)``: the point fac restart steps beyond it on the old branch)."""
    label = restart.label or ""
    if not (label.startswith("GR:") or label.startswith("MS:")):
        return False
    v = sp.validity(step(10.0)).get(label)
    if v is None:
        return False
    return v > 0 if label.startswith("GR:") else v <= 0


def _neighbour_signature(problem, sp, restart, step, orbit_settings, monitors_fn, params, factors, mon_old,
                         history, log=None):
    """The valid orbit of a sequence one local change away from the old one (see
    :mod:`hybridcont.orbits.neighbours`), converged just beyond ``restart``; None if there is none."""
    from .neighbours import neighbour_candidates

    seg = int(restart.label.split("@")[1])
    for fac in (10.0, 100.0, 1e3, 1e4):
        U_b, p_b = sp.split(step(fac))
        best = None
        for name, bvp, U0 in neighbour_candidates(problem, sp.bvp, U_b, p_b, seg, ntst=orbit_settings.ntst,
                                                  ncol=orbit_settings.ncol, monitors=monitors_fn):
            try:
                U1 = bvp.solve(U0, p_b, tol=1e-10, max_iter=30)
            except ConvergenceError:
                continue
            k_new = int(np.argmin(bvp.durations(U1)))
            cand = (bvp, U1, p_b, k_new)
            if not _plausible(problem, cand, params, factors, orbit_settings, sp.bvp.signature, mon_old):
                continue
            if _ping_pong(history, cand, sp):
                continue
            dev = sum(abs(v - mon_old[k]) for k, v in bvp.monitor_values(U1, p_b).items() if k in mon_old)
            if best is None or dev < best[0]:
                best = (dev, name, cand)
        if best is not None:
            if log:
                log(f"new mode sequence from a local change ({best[1]}) at {restart.label}")
            return best[2]
    return None


def _ping_pong(history, new, sp):
    """True if ``new`` returns to a mode sequence left at (nearly) the same parameter value:
    switching back and forth between two sequences at one point makes no progress."""
    bvp, U, p, _ = new
    q = float(p[sp.ips[0]] / sp.factors[0])
    sig = tuple(bvp.signature)
    for old_sig, q_old in history[:-1]:
        if old_sig == sig and abs(q - q_old) <= 1e-6 * (1.0 + abs(q)):
            return True
    return False


def _n_invalid(vals):
    """Number of validity tests on their invalid side (durations and visits must be positive,
    guard excursions negative)."""
    bad = 0
    for label, v in vals.items():
        if label.startswith("GR:"):
            bad += v > 0
        else:
            bad += v <= 0
    return bad


def _choose_tangent(problem, bvp, U, p, params, factors, orbit_settings, delta, prefer):
    """Orientation of the new branch: a trial step each way along the null vector; the way
    on which the new mode sequence stays valid wins (ties: the one closer to ``prefer``)."""
    import scipy.sparse as sp_
    from ..core.continuation import ContinuationPoint

    sp = _SignatureProblem(problem, bvp, p, params, factors, orbit_settings)
    sp.set_reference(U, p)
    cp = sp.continuation_problem()
    u = sp.join(U, p)
    J = cp.jacobian(u)
    rng = np.random.default_rng(0)
    r = rng.standard_normal(J.shape[1])
    try:
        from ..core.newton import solve_linear

        t = solve_linear(sp_.vstack([J, sp_.csr_matrix(r[None, :])], format="csc"),
                         np.append(np.zeros(J.shape[0]), 1.0))
    except np.linalg.LinAlgError:
        return prefer
    t = t / np.linalg.norm(t)
    scores = {}
    for sgn in (1.0, -1.0):
        pt = ContinuationPoint(0, 0, u, sgn * t, {}, 0.0, 0)
        ub, _ = _step_beyond(sp, cp, pt, delta)
        scores[sgn] = _n_invalid(sp.validity(ub))
    pref = 1.0 if prefer is None else (1.0 if float(np.dot(prefer, t)) >= 0 else -1.0)
    if scores[1.0] == scores[-1.0]:
        return pref * t
    return t if scores[1.0] < scores[-1.0] else -t


def _replace(settings, **kw):
    import dataclasses

    return dataclasses.replace(settings, **kw)


def _step_beyond(sp, cp, pt, delta):
    """Solve the old BVP at arclength ``delta`` beyond point ``pt`` along its tangent."""
    t = np.asarray(pt.tangent, float)
    u0 = np.asarray(pt.u, float)

    def fun(u):
        return np.append(cp.residual(u), t @ (u - u0) - delta)

    def jac(u):
        import scipy.sparse as sp_

        return sp_.vstack([cp.jacobian(u), sp_.csr_matrix(t[None, :])], format="csc")

    res = newton(fun, jac, u0 + delta * t, tol=1e-11, max_iter=20)
    return (res.x if res.converged else u0 + delta * t), t


def _new_signature(problem, sp, U, p, orbit_settings, monitors_fn, k_per):
    """Read the mode sequence beyond a change by simulating one orbit period, pose and converge the BVP."""
    bvp_old = sp.bvp
    X0, _ = bvp_old.unpack(U)[0]
    z0 = X0[0].copy()
    mode0 = bvp_old.signature[0].mode
    try:
        res, fake = _one_period(problem, p, z0, mode0, k=k_per)
        from .bvp import signature_from_steady

        sig, times = signature_from_steady(problem.system, fake)
    except Exception as exc:  # e.g. Zeno chatter right at a tangency: the caller steps further
        _LAST_FAILURE[0] = f"{type(exc).__name__}: {exc}"
        return None
    bvp = HybridOrbitBVP(problem.system, sig, ntst=orbit_settings.ntst, ncol=orbit_settings.ncol, monitors=monitors_fn)
    parts = []
    segs = [s for s in fake.segments if s.duration > 0]
    from ..simulation.simulator import _segment_states

    tab = res._tables()
    for c, seg in zip(bvp.colls, segs):
        tt = seg.t0 + c.basis_times() * seg.duration
        Z = _segment_states(problem.system, p, seg, tt, tab if seg.dense is None else None)
        parts.append((Z, seg.duration))
    drift = ~problem.system.periodic_mask
    off = parts[0][0][0].copy()
    parts = [(Z - np.where(drift, off, 0.0)[None, :], T) for Z, T in parts]
    U0 = bvp.pack(parts)
    # the newest (shortest) segment: the one a grazing has just inserted
    durs = bvp.durations(U0)
    k_new = int(np.argmin(durs))
    try:
        U1 = bvp.solve(U0, p, tol=1e-10, max_iter=30)
    except ConvergenceError:
        # near a fold the parameter is a bad coordinate: free it and hold the new
        # segment's duration instead
        U1 = _solve_holding_duration(bvp, U0, p, sp.ip, k_new)
        if U1 is None:
            return None
        U1, p = U1
    if orbit_settings.adapt_mesh:
        bvp, U1 = bvp.remesh(U1)
        try:
            U1 = bvp.solve(U1, p)
        except ConvergenceError:
            return None
    return bvp, U1, p, k_new


def _solve_holding_duration(bvp, U0, p, ip, k):
    """Newton on the BVP with parameter ip free and the duration of segment k fixed."""
    import scipy.sparse as sp_

    T_idx = int(bvp.offsets[k]) + bvp.colls[k].nx
    T_fix = float(U0[T_idx])

    def split(v):
        pp = p.copy()
        pp[ip] = v[-1]
        return v[:-1], pp

    def fun(v):
        U, pp = split(v)
        return np.append(bvp.residual(U, pp), U[T_idx] - T_fix)

    def jac(v):
        U, pp = split(v)
        _, JU, Jp = bvp.evaluate(U, pp)
        row = sp_.csr_matrix(([1.0], ([0], [T_idx])), shape=(1, len(v)))
        return sp_.vstack([sp_.hstack([JU, sp_.csc_matrix(Jp[:, [ip]])]), row], format="csc")

    res = newton(fun, jac, np.append(U0, p[ip]), tol=1e-10, max_iter=30)
    if not res.converged:
        return None
    return split(res.x)


_KIND_LABEL = {"fold": "SN", "terminal": "EP"}
_LAST_FAILURE = [""]


def _record(sp, pt, branch, sid, orbit_settings):
    U, p = sp.split(pt.u)
    mu = sp.multipliers(pt.u)
    stable = bool(is_stable(mu, orbit_settings.stability_tol)) if len(mu) else True
    label, info = None, ""
    if pt.label:
        if pt.label.startswith("FP"):
            label, info = "SN", "fold"
        elif pt.label.startswith("GR:"):
            exit_name, seg = pt.label[3:].split("@")
            label, info = "GR", f"grazing: {exit_name} in segment {seg} ({sp.bvp.signature[int(seg)].mode})"
        elif pt.label.startswith("MS:"):
            what, seg = pt.label[3:].split("@")
            mode = sp.bvp.signature[int(seg)].mode
            label = "MS"
            info = (f"segment {seg} ({mode}) shrinks to zero duration" if what == "T" else
                    f"zero-duration visit after segment {seg} ({mode}) starts to last")
        elif pt.label.startswith("EP"):
            label, info = "EP", "end point"
        elif pt.label == "CP":
            label, info = "CP", "cusp: two fold curves meet (quadratic fold coefficient zero)"
        else:
            label, info = pt.label, pt.kind or ""
    mons = dict(pt.monitors)
    op = OrbitPoint(len(branch.points), float(pt.u[-sp.nf]), mons, np.asarray(mu), stable, sid, label, pt.kind, info)
    keep = label is not None or (len(branch.points) % max(1, orbit_settings.profile_every) == 0)
    if keep:
        op.U, op.pvec = U, p
    branch.points.append(op)
    if label is not None:
        branch.special.append(op)
    return op


def _describe(op, unit):
    mons = ", ".join(f"{k}={v:.6g}" for k, v in op.monitors.items() if k != "period")
    lab = f"  [{op.label}: {op.info}]" if op.label else ""
    mu = np.max(np.abs(op.multipliers)) if len(op.multipliers) else 0.0
    return f"{op.index:5d}  {op.param:.9g} {unit}  {mons}  |mu|max={mu:.4g} {'stable' if op.stable else 'unstable'}{lab}"


# --------------------------------------------------------------------------
# branch switching at a period doubling
# --------------------------------------------------------------------------
def period_doubling_start(problem, bvp: HybridOrbitBVP, U, pvec, *, orbit_settings=OrbitSettings(),
                          k=1, eps=1e-5):
    """Start of the period-2k branch born at a period doubling of the period-k orbit ``(bvp, U)``.

    The doubled orbit (its mode sequence read from two simulated orbit periods) is a solution
    of the period-2k BVP; at the PD point that problem has a branch point, and the new branch
    leaves it along the critical Floquet eigenvector (multiplier -1), with opposite signs in
    the two halves.  That direction is built from two simulations started at the orbit's
    initial state +- eps times the eigenvector (the parameter does not change to first order:
    the tangent is for one free parameter).  Returns ``(bvp2, U2, tangent0)`` for
    :func:`continue_orbits` (``start=(bvp2, U2)``, ``tangent0=...``, ``period_k=2k``)."""
    from .floquet import monodromy

    system = problem.system
    M = monodromy(bvp, U, pvec)
    per = system.periodic_mask
    w, V = np.linalg.eig(M[np.ix_(per, per)])
    j = int(np.argmin(np.abs(w + 1.0)))
    if abs(w[j] + 1.0) > 1e-2:
        raise InputError(f"no Floquet multiplier near -1 at this point (closest {w[j]:.4g}); start from a PD point")
    v = np.zeros(system.n)
    v[per] = np.real(V[:, j])
    v /= np.linalg.norm(v)
    X0, _ = bvp.unpack(U)[0]
    z0 = X0[0].copy()
    mode0 = bvp.signature[0].mode
    monitors_fn = getattr(problem, "orbit_monitors", None)

    def doubled(z):
        res, fake = _one_period(problem, pvec, z, mode0, k=2 * k)
        from .bvp import signature_from_steady

        sig, _ = signature_from_steady(system, fake)
        return res, fake, sig

    res0, fake0, sig0 = doubled(z0)
    bvp2 = HybridOrbitBVP(system, sig0, ntst=orbit_settings.ntst, ncol=orbit_settings.ncol, monitors=monitors_fn)

    def pack(res, fake):
        from ..simulation.simulator import _segment_states

        tab = res._tables()
        segs = [s for s in fake.segments if s.duration > 0]
        parts = []
        for c, seg in zip(bvp2.colls, segs):
            tt = seg.t0 + c.basis_times() * seg.duration
            parts.append((_segment_states(system, pvec, seg, tt, tab), seg.duration))
        drift = ~per
        off = parts[0][0][0].copy()
        return bvp2.pack([(Z - np.where(drift, off, 0.0)[None, :], T) for Z, T in parts])

    U2 = bvp2.solve(pack(res0, fake0), pvec)
    rp, fp, sp_ = doubled(z0 + eps * v)
    rm, fm, sm = doubled(z0 - eps * v)
    if tuple(sp_) != tuple(sig0) or tuple(sm) != tuple(sig0):
        raise InputError("the period-doubled orbit changes its mode sequence within the switching perturbation; "
                         "start from a PD point away from grazing")
    dU = pack(rp, fp) - pack(rm, fm)
    w_scale = 1.0 / math.sqrt(bvp2.n_unknowns)
    t0 = np.append(dU * w_scale, 0.0)
    t0 /= np.linalg.norm(t0)
    return bvp2, U2, t0
