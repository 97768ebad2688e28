"""The continuation problem of one signature: residual, Jacobian, monitors, validity tests
and bifurcation test functions of a signature's hybrid collocation BVP, in the unknowns
``u = [w U, q]`` that the continuation core sees (see :mod:`hybridcont.orbits.driver`)."""
from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from ..core.bifurcation import ns_test, pd_test
from ..core.bordered import bordered_solve, initial_borders
from ..core.continuation import ContinuationProblem, Monitor, TestFunction
from ..errors import InputError
from .bvp import HybridOrbitBVP, _exit_index, exit_chain
from .floquet import floquet_multipliers
from .labels import Change

__all__ = ["OrbitSettings", "SignatureProblem", "GR_TOL"]

GR_TOL = 1e-9  # a guard above this inside a long segment makes a signature invalid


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


class SignatureProblem:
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
            self._border = initial_borders(JU)
        v, g, w = bordered_solve(JU, *self._border)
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
            self._pd_border = initial_borders(JA)
        v, g, w = bordered_solve(JA, *self._pd_border)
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
            self.tests.append((Change.duration(i), "duration", i, None, False, False))
            for k, ex in enumerate(sys_.mode(sg.mode).exits):
                self.tests.append((Change.guard(ex.name, i), "guard", i, k, None, k == term))
            for j, (m, e) in enumerate(sg.via):
                self.tests.append((Change.visit(j, i), "via", i, (m, e), False, False))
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
            if label.kind == "guard" and label.exit in self.graze:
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
