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
in one buffered CasADi call, and the tests of all exits of a segment at once.  Only a maximum
close to zero is refined: by a safeguarded Newton iteration on the collocation polynomial, with
the first two derivatives of the (deflated) guard from one compiled call per iterate.
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from .bvp import _exit_index, exit_chain
from .collocation import _lagrange_coefficients, collocation_scheme, lagrange_matrix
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
        self._seg = []  # per segment: (labels of its guard tests, directions, index of the terminal exit)
        self.tests = []
        for i, sg in enumerate(bvp.signature):
            c = bvp.colls[i]
            tau = np.linspace(0.0, 1.0, FINE_PER_INTERVAL * c.ntst + 1)
            self.fine.append(tau)
            self._interp.append(_interpolation(c, tau))
            self._gfuns.append(_guard_grid_functions(sys_, sg.mode, len(tau)))
            term = _exit_index(sys_, sg.mode, sg.exit)
            exits = sys_.mode(sg.mode).exits
            self.tests.append((Change.duration(i), "duration", i, None, False, False))
            for k, ex in enumerate(exits):
                self.tests.append((Change.guard(ex.name, i), "guard", i, k, None, k == term))
            for j, (m, e) in enumerate(sg.via):
                self.tests.append((Change.visit(j, i), "via", i, (m, e), False, False))
            self._seg.append(([Change.guard(ex.name, i) for ex in exits],
                              np.array([float(ex.direction) for ex in exits]), term))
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
        """Test values at (U, p) from the point's compiled outputs ``data`` (the guard tests of a
        segment are computed together: asking for one gives all of its segment)."""
        bvp = self.bvp
        parts = data.get("parts") or bvp.unpack(U)
        total = None
        out = {}
        for label in (self.labels if labels is None else labels):
            if label in out:
                continue
            _, kind, i, k, _, _ = self._by_label[label]
            X, T = parts[i]
            if kind == "duration":
                out[label] = T
            elif kind == "guard":
                if total is None:
                    total = float(sum(abs(T_) for _, T_ in parts))
                out.update(zip(self._seg[i][0], self._excursions(i, X, T, p, data, total)))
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

    def _excursions(self, i, X, T, p, data, total):
        """Per exit of segment i: max over the segment of the signed guard (firing side
        positive), deflated at the known zeros, normalised for short segments."""
        sys_ = self.system
        sg = self.bvp.signature[i]
        c = self.bvp.colls[i]
        tau = self.fine[i]
        _, direction, term = self._seg[i]
        G, dG0, dG1, ddG0 = self.guards(i, X, p, data)
        ne, K = G.shape
        mid = G[:, K // 2]
        s = np.where(direction != 0, direction, np.where(mid > 0, -1.0, 1.0))
        phi = s[:, None] * G
        entry = np.array([self.entry.get((i, k), 0) for k in range(ne)], dtype=int)
        terminal = np.arange(ne) == term
        div = np.ones((ne, K))
        for e in (1, 2):
            div[entry == e] = tau ** e
        div[terminal] *= 1.0 - tau
        with np.errstate(divide="ignore", invalid="ignore"):
            psi = phi / div
        # limits at the known zeros (the other factor of div is 1 there)
        psi[entry == 1, 0] = (s * dG0 * T)[entry == 1]
        psi[entry == 2, 0] = (0.5 * s * ddG0 * T * T)[entry == 2]
        psi[term, -1] = -s[term] * dG1[term] * T
        deflated = (entry > 0) | terminal
        if np.any(deflated) and abs(T) <= 1e-4 * total:
            # with known zeros divided out, a sample of a just-inserted short segment whose guard
            # value is at the rounding level of the states says nothing (the profile scales like
            # T^order): the analytic limits at the ends and the resolved samples decide
            noise = 1e3 * np.finfo(float).eps * (1.0 + float(np.max(np.abs(X))))
            unresolved = (np.abs(phi) <= noise) & deflated[:, None]
            unresolved[:, 0] &= entry == 0
            unresolved[:, -1] &= ~terminal
            psi[unresolved] = -np.inf
        with np.errstate(invalid="ignore"):
            j = np.argmax(np.where(np.isnan(psi), -np.inf, psi), axis=1)
        best = psi[np.arange(ne), j].astype(float)
        scale = 1.0 + np.max(np.abs(phi), axis=1)
        for k in np.flatnonzero((j > 0) & (j < K - 1) & (np.abs(best) < 0.05 * scale)):
            v = refine_max(sys_, c, X, p, sg.mode, int(k), float(s[k]), tau[j[k] - 1], tau[j[k] + 1],
                           int(entry[k]), bool(terminal[k]), start=tau[j[k]])[1]
            best[k] = max(best[k], v)
        # a short segment's guard profile scales like T^(order of its known zeros): normalise,
        # so that the sign stays well resolved while a newly inserted segment is still tiny
        order = entry + terminal
        return [float(b / max(abs(T), 1e-300) ** o if o else b) for b, o in zip(best, order)]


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


def _polynomial_guard_function(system, mode, ncol):
    """Buffered CasADi Function (basis states of one mesh interval, s, h, tau0, e, t, p) ->
    (psi, dpsi/dtau, d2psi/dtau2) for all exit guards of ``mode`` along the interval's collocation
    polynomial x(s) at tau = tau0 + h s, deflated: psi = g(x) / (tau^e (1 - tau)^t)."""
    def build():
        Sym = ca.SX if isinstance(system.z, ca.SX) else ca.MX
        n = system.n
        C = _lagrange_coefficients(collocation_scheme(ncol).nodes)  # monomial coefficients of the basis
        Xl = Sym.sym("X", n * (ncol + 1))
        s, h, tau0, e, t = (Sym.sym(nm) for nm in ("s", "h", "tau0", "e", "t"))
        p = Sym.sym("p", system.p.shape[0])
        powers = ca.vertcat(*[s ** d for d in range(ncol + 1)])
        basis = ca.mtimes(ca.DM(C.T), powers)  # l_i(s)
        x = ca.mtimes(ca.reshape(Xl, n, ncol + 1), basis)
        gexpr = ca.Function("g", [system.z, system.p], [system.guard_function(mode)(system.z, system.p)[0]])
        tau = tau0 + h * s
        psi = gexpr(x, p) / (tau ** e * (1 - tau) ** t)
        d1 = ca.jacobian(psi, s) / h
        d2 = ca.jacobian(d1, s) / h
        return Buffered(ca.Function("gpoly", [Xl, s, h, tau0, e, t, p], [psi, d1, d2]))

    return cached_function(system, ("validity:poly", mode, ncol), build)


def refine_max(system, c, X, p, mode, k, s, a, b, entry=0, terminal=False, xatol=1e-13, start=None):
    """(tau*, value): the maximum on [a, b] of the signed guard s g_k along the collocation
    polynomial of segment states X, divided by tau^entry (1 - tau)^terminal: Newton's method on
    the derivative (exact first and second derivatives along the polynomial), kept inside the
    bracket that the sign of the derivative narrows, bisection where a Newton step leaves it.
    Only interior points are evaluated (the deflation vanishes at the segment's ends)."""
    f = _polynomial_guard_function(system, mode, c.ncol)
    Xv = np.asarray(X, dtype=float).reshape(-1, c.n) if np.ndim(X) == 1 else np.asarray(X, dtype=float)
    mesh, hs = c.mesh, c.h
    e, t = float(entry), 1.0 if terminal else 0.0

    def ev(x):
        j = int(np.clip(np.searchsorted(mesh, x, side="right") - 1, 0, c.ntst - 1))
        h = hs[j]
        v, d1, d2 = f(Xv[j * c.ncol:(j + 1) * c.ncol + 1].ravel(), (x - mesh[j]) / h, h, mesh[j], e, t, p)
        return s * v[k], s * d1[k], s * d2[k]

    lo, hi = float(a), float(b)
    x = 0.5 * (lo + hi) if start is None else float(start)
    best_x, best_v = x, -np.inf
    for _ in range(40):
        v, d1, d2 = ev(x)
        if v > best_v:
            best_x, best_v = x, v
        if d1 > 0:
            lo = x
        elif d1 < 0:
            hi = x
        else:
            break
        xn = x - d1 / d2 if d2 < 0 else np.nan
        if not lo < xn < hi:
            xn = 0.5 * (lo + hi)
        if abs(xn - x) <= xatol or hi - lo <= xatol:
            if xn != x:
                v, _, _ = ev(xn)
                if v > best_v:
                    best_x, best_v = xn, v
            break
        x = xn
    return float(best_x), float(best_v)
