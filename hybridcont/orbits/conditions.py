"""Conditions held along two-parameter curves of a signature's orbits, as monitors of the
unknowns ``u`` that the continuation core sees: fold (``fold``), period doubling (``pd``),
grazing of a transition (``graze:<exit>``), and the cusp test on a fold curve.  Each returns
its value and exact gradient (CasADi second derivatives, envelope theorem for grazing)."""
from __future__ import annotations

import casadi as ca
import numpy as np

from ..core.bordered import bordered_solve, initial_borders
from ..errors import InputError
from .collocation import lagrange_matrix
from .validity import refine_max

__all__ = ["Conditions"]


class Conditions:
    """Fold, PD, grazing and cusp conditions of the :class:`~hybridcont.orbits.signature.
    SignatureProblem` ``sp`` (values cached per point in ``sp``'s cache)."""

    def __init__(self, sp):
        self.sp = sp
        self._fold_border = None
        self._pd_border = None
        self._guard_jacobians = {}

    def _to_u(self, gU, gp, sign=1.0):
        sp = self.sp
        return np.concatenate([sign * gU / sp.w, sign * gp[sp.ips] * sp.factors])

    def fold(self, u):
        """g and its gradient: [F_U b; c^T 0] [v; g] = [0; 1]; g = 0 exactly at a fold of the
        orbit branch in the main parameter (F_U singular); dg/dz = -w^T (F_U)_z v with w from the
        transposed system.  The borders b, c are null vectors at the start of the piece."""
        sp = self.sp
        d = sp.cached(u)
        r = d.get("fold")
        if r is not None:
            return r
        U, p = sp.split(u)
        JU = sp.jacobian_U(u)
        if self._fold_border is None:
            self._fold_border = initial_borders(JU)
        v, g, w = bordered_solve(JU, *self._fold_border)
        gU, gp = sp.bvp.fold_gradient(U, p, v, w)
        r = (float(g), self._to_u(gU, gp, -1.0))
        d["fold"] = r
        d["foldvec"] = (v, w)
        return r

    def pd(self, u):
        """Period-doubling condition and its gradient, minimally augmented as the fold condition
        but on the anti-periodic Jacobian (:meth:`HybridOrbitBVP.pd_jacobian`): g = 0 exactly
        where a Floquet multiplier is -1."""
        sp = self.sp
        d = sp.cached(u)
        r = d.get("pd")
        if r is not None:
            return r
        U, p = sp.split(u)
        JA = sp.bvp.compiled.jacobian_U(sp.full(u)["jnz"], anti=True)
        if self._pd_border is None:
            self._pd_border = initial_borders(JA)
        v, g, w = bordered_solve(JA, *self._pd_border)
        gU, gp = sp.bvp.pd_gradient(U, p, v, w)
        r = (float(g), self._to_u(gU, gp, -1.0))
        d["pd"] = r
        return r

    def graze(self, u, exit_name):
        """Grazing condition of transition ``exit_name``: the largest value over the orbit of its
        signed guard (firing side positive; zero where the orbit touches the guard tangentially)
        and its exact gradient.  At an interior maximum only the state at the maximising time
        moves the value to first order (envelope theorem), and that state is the collocation
        polynomial's interpolation of the basis-point states."""
        sp = self.sp
        d = sp.cached(u)
        r = d.get(("graze", exit_name))
        if r is not None:
            return r
        U, p = sp.split(u)
        bvp, sys_ = sp.bvp, sp.system
        data = sp.point(u)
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
            tau = sp.validity_tests.fine[i]
            phi = sgn * sp.validity_tests.guards(i, U, p, data)[0][k]
            j = int(np.argmax(phi))
            t_star, val = refine_max(sys_, c, X, p, sg.mode, k, sgn, tau[max(j - 1, 0)], tau[min(j + 1, len(tau) - 1)],
                                     xatol=1e-13)
            if not val >= phi[j]:
                t_star, val = float(tau[j]), float(phi[j])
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
        jint = int(np.clip(np.searchsorted(c.mesh, t_star, side="right") - 1, 0, c.ntst - 1))
        B = lagrange_matrix(c.scheme.nodes, [(t_star - c.mesh[jint]) / c.h[jint]])[0]
        gU = np.zeros(bvp.n_unknowns)
        n, off = sys_.n, int(bvp.offsets[i])
        for b_, row in zip(B, jint * c.ncol + np.arange(c.ncol + 1)):
            gU[off + row * n: off + (row + 1) * n] += sgn * b_ * gx
        r = (val, self._to_u(gU, sgn * gp))
        d[("graze", exit_name)] = r
        return r

    def cusp(self, u):
        """Cusp test on a fold curve: the normal-form coefficient w^T F_UU[v, v] / (|w| |v|^2)
        with v, w the null vectors of the fold condition; it changes sign where two fold
        curves meet (the orientations of v, w are fixed by the borders, so the sign is too)."""
        sp = self.sp
        d = sp.cached(u)
        if "foldvec" not in d:
            d.pop("fold", None)
            self.fold(u)
        v, w = d["foldvec"]
        U, p = sp.split(u)
        a = sp.bvp.fold_quadratic(U, p, v, w)
        return a / (np.linalg.norm(w) * np.linalg.norm(v) ** 2)
