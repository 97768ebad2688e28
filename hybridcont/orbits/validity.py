"""Validity tests of a signature: where a solution of its BVP stops being a trajectory of the
hybrid system (see :mod:`hybridcont.orbits.driver`).

* ``MS:T@i``: the duration of segment ``i`` (must stay positive);
* ``GR:<exit>@i``: the largest signed guard of ``<exit>`` over segment ``i`` (firing side
  positive; must stay negative), with the known zeros at the segment's ends divided out so
  that a crossing that turns tangential at an end is caught too;
* ``MS:via<j>@i``: the signed guard of the j-th zero-duration visit after segment ``i``
  (must stay positive: the visit still fires at once).

The guards are evaluated on a fixed fine grid of each segment (8 points per mesh interval):
the interpolation from the basis points to it is computed once per mesh, the guards of a mode
in one buffered CasADi call; only a maximum close to zero is refined, on the collocation
polynomial.
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from .bvp import _exit_index, exit_chain
from .collocation import lagrange_matrix
from .compiled import Buffered, cached_function
from .labels import Change

FINE_PER_INTERVAL = 8

__all__ = ["ValidityTests", "refine_max"]


class ValidityTests:
    """The validity tests of one signature's BVP.

    ``tests``: ``(label, kind, segment, exit index | via, None, terminal?)`` per test;
    :meth:`set_reference` reads which guards vanish at the segment starts of a solution;
    :meth:`values` evaluates all tests (or the ``labels`` asked) from a point's compiled
    outputs."""

    def __init__(self, bvp):
        self.bvp = bvp
        self.system = bvp.system
        sys_ = self.system
        self.fine = []
        self._interp = []  # per segment: (B, idx) of the interpolation to the fine grid
        self._gfuns = []
        self.tests = []
        for i, sg in enumerate(bvp.signature):
            c = bvp.colls[i]
            tau = np.linspace(0.0, 1.0, FINE_PER_INTERVAL * c.ntst + 1)
            self.fine.append(tau)
            self._interp.append(_interpolation(c, tau))
            self._gfuns.append(_guard_grid_functions(sys_, sg.mode, len(tau)))
            term = _exit_index(sys_, sg.mode, sg.exit)
            self.tests.append((Change.duration(i), "duration", i, None, False, False))
            for k, ex in enumerate(sys_.mode(sg.mode).exits):
                self.tests.append((Change.guard(ex.name, i), "guard", i, k, None, k == term))
            for j, (m, e) in enumerate(sg.via):
                self.tests.append((Change.visit(j, i), "via", i, (m, e), False, False))
        self.labels = [t[0] for t in self.tests]
        self._by_label = {t[0]: t for t in self.tests}
        self.entry = {}  # (segment, exit) -> order of the known zero of the guard at the segment start

    def set_reference(self, U, p):
        """Orders of the known zeros of the guards at the segment starts of the solution U."""
        bvp, sys_ = self.bvp, self.system
        parts = bvp.unpack(U)
        for i, sg in enumerate(bvp.signature):
            X, T = parts[i]
            g, dg, _ = sys_.guard_function(sg.mode)(X[0], p)
            g = np.array(g).ravel()
            dg = np.array(dg).ravel() * T
            scale = 1.0 + float(np.max(np.abs(X[0])))
            for k in range(len(g)):
                order = 0
                if abs(g[k]) <= 1e-7 * scale:
                    order = 1 if abs(dg[k]) > 1e-6 * scale else 2
                self.entry[(i, k)] = order

    def values(self, U, p, data, labels=None) -> dict:
        """Test values at (U, p) from the point's compiled outputs ``data``."""
        bvp = self.bvp
        parts = data.get("parts") or bvp.unpack(U)
        total = float(sum(abs(T) for _, T in parts))
        out = {}
        for label in (self.labels if labels is None else labels):
            _, kind, i, k, _, term = self._by_label[label]
            X, T = parts[i]
            if kind == "duration":
                out[label] = T
            elif kind == "guard":
                out[label] = self._excursion(i, k, X, T, p, term, data, total)
            else:
                out[label] = self._via(bvp.signature[i], k, X, p)
        return out

    def _via(self, sg, mk, X, p):
        sys_ = self.system
        m, e = mk
        x = X[-1]  # state after the segment's exit and the visits before this one
        for mm, kk in exit_chain(sys_, sg):
            if mm == m:
                break
            x = np.array(sys_.reset_function(mm, kk)(x, p)).ravel()
        kk = _exit_index(sys_, m, e)
        ex = sys_.mode(m).exits[kk]
        g = float(np.array(sys_.guard_function(m)(x, p)[0]).ravel()[kk])
        return (ex.direction or 1) * g

    def guards(self, i, X, p, data):
        """(g on the fine grid, dg at tau = 0, dg at tau = 1, ddg at tau = 0) of segment i at
        its states X (cached in the point's ``data``)."""
        grids = data.setdefault("grids", {})
        r = grids.get(i)
        if r is None:
            B, idx = self._interp[i]
            Z = np.einsum("ki,kin->kn", B, X[idx])
            g_all, g_ends = self._gfuns[i]
            K = Z.shape[0]
            (G,) = g_all(Z.ravel(), np.tile(p, K))
            ne = len(G) // K
            G = G.reshape(K, ne).T
            g2, dg2, ddg2 = g_ends(Z[[0, K - 1]].ravel(), np.tile(p, 2))
            dg2 = dg2.reshape(2, ne).T
            r = grids[i] = (G, dg2[:, 0], dg2[:, 1], ddg2.reshape(2, ne).T[:, 0])
        return r

    def _excursion(self, i, k, X, T, p, terminal, data, total):
        """max over the segment of the signed guard (firing side positive), deflated at known zeros."""
        sys_ = self.system
        sg = self.bvp.signature[i]
        ex = sys_.mode(sg.mode).exits[k]
        c = self.bvp.colls[i]
        tau = self.fine[i]
        G, dG0, dG1, ddG0 = self.guards(i, X, p, data)
        g = G[k]
        dg0, dg1 = dG0[k] * T, dG1[k] * T  # d/dtau
        ddg0 = ddG0[k] * T * T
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
            psi[0] = s * dg0
        elif entry == 2:
            psi[0] = 0.5 * s * ddg0
        if terminal:
            psi[-1] = -s * dg1
        if (entry or terminal) and abs(T) <= 1e-4 * total:
            # with known zeros divided out, a sample of a just-inserted short segment whose guard
            # value is at the rounding level of the states says nothing (the profile scales like
            # T^order): the analytic limits at the ends and the resolved samples decide
            noise = 1e3 * np.finfo(float).eps * (1.0 + float(np.max(np.abs(X))))
            unresolved = np.abs(phi) <= noise
            unresolved[0] &= not entry
            unresolved[-1] &= not terminal
            psi[unresolved] = -np.inf
        j = int(np.nanargmax(psi))
        best = float(psi[j])
        if 0 < j < len(tau) - 1 and abs(best) < 0.05 * (1.0 + float(np.max(np.abs(phi)))):
            best = max(best, refine_max(sys_, c, X, p, sg.mode, k, s, tau[j - 1], tau[j + 1], entry, terminal)[1])
        # a short segment's guard profile scales like T^(order of its known zeros): normalise,
        # so that the sign stays well resolved while a newly inserted segment is still tiny
        order = entry + (1 if terminal else 0)
        return best / max(abs(T), 1e-300) ** order if order else best


def _interpolation(c, tau):
    """(B, idx): the states at ``tau`` are ``einsum("ki,kin->kn", B, X[idx])`` (as
    :meth:`SegmentCollocation.evaluate`, whose arithmetic it repeats), computed once per mesh."""
    j = np.clip(np.searchsorted(c.mesh, tau, side="right") - 1, 0, c.ntst - 1)
    s = (tau - c.mesh[j]) / c.h[j]
    B = lagrange_matrix(c.scheme.nodes, s)
    idx = j[:, None] * c.ncol + np.arange(c.ncol + 1)[None, :]
    return B, idx


def _guard_grid_functions(system, mode, K):
    """Buffered CasADi Functions of a mode's guards: all exit guards at K states (z_1..z_K, p
    repeated), and the guards with their first two time derivatives at 2 states."""
    def build():
        gf = system.guard_function(mode)
        g_only = ca.Function("g", [system.z, system.p], [gf(system.z, system.p)[0]])
        return Buffered(g_only.map(K)), Buffered(gf.map(2))

    return cached_function(system, ("validity:guards", mode, K), build)


def refine_max(system, c, X, p, mode, k, s, a, b, entry=0, terminal=False, xatol=1e-12):
    """(tau*, value): the maximum on [a, b] of the signed guard s g_k along the collocation
    polynomial of segment states X, divided by tau^entry (1 - tau)^terminal (bounded Brent)."""
    from scipy.optimize import minimize_scalar

    gf = system.guard_function(mode)

    def neg(t):
        z = c.evaluate(X, [t])[0]
        v = s * float(np.array(gf(z, p)[0]).ravel()[k])
        d = (t ** entry if entry else 1.0) * ((1.0 - t) if terminal else 1.0)
        return -v / d

    r = minimize_scalar(neg, bounds=(a, b), method="bounded", options={"xatol": xatol})
    return float(r.x), -float(r.fun)
