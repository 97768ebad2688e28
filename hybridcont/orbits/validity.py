"""Validity tests of a signature: where a solution of its BVP stops being a trajectory of the
hybrid system (see :mod:`hybridcont.orbits.driver`).

* ``MS:T@i``: the duration of segment ``i`` (must stay positive);
* ``GR:<exit>@i``: the largest signed guard of ``<exit>`` over segment ``i`` (firing side
  positive; must stay negative), with the known zeros at the segment's ends divided out so
  that a crossing that turns tangential at an end is caught too.  A zero at a segment's start
  is known only where the boundary conditions imply it (:func:`implied_orders`: the exit that
  began the segment, a sticking mode's constraint), never where it holds by coincidence at
  the point the reference is read (a corner of the hybrid structure);
* ``MS:via<j>@i``: the signed guard of the j-th zero-duration visit after segment ``i``
  (must stay positive: the visit still fires at once).

The guards are evaluated on a fixed fine grid of each segment (8 points per mesh interval):
the interpolation from the basis points to it is computed once per mesh, the guards of a mode
in one buffered CasADi call, and the tests of all exits of a segment at once.  Only a maximum
close to zero is refined: by a safeguarded Newton iteration on the collocation polynomial, with
the first two derivatives of the (deflated) guard from one compiled call per iterate.
"""
from __future__ import annotations

import bisect
from collections import OrderedDict

import casadi as ca
import numpy as np

from .sequences import entry_state, exit_chain, exit_index
from .collocation import collocation_scheme, interpolation_matrix, lagrange_coefficients, lagrange_matrix
from .compiled import Buffered, cached_function
from .labels import Change

FINE_PER_INTERVAL = 8
_EPS = float(np.finfo(float).eps)
_KEEP_TAU = 1e-6  # a test this close to zero (relative to its guard's scale) is refined to round-off

__all__ = ["ValidityTests", "implied_orders", "refine_max"]


class ValidityTests:
    """The validity tests of one signature's BVP.

    ``tests``: ``(label, kind, segment, exit index | via, None, terminal?)`` per test;
    :meth:`set_reference` reads which guards vanish at the segment starts of a solution;
    :meth:`values` evaluates all tests of a point from one compiled call (the guards of every
    segment on its fine grid, their derivatives at the segment ends, the guards of the
    zero-duration visits) and one vectorised pass over the grids."""

    def __init__(self, bvp):
        self.bvp = bvp
        self.system = bvp.system
        sys_ = self.system
        self.fine = []
        self.tests = []
        rows = []  # per (segment, exit): (segment, exit index, direction, terminal?)
        self._seg_rows = []  # per segment: slice of its rows
        for i, sg in enumerate(bvp.signature):
            c = bvp.colls[i]
            self.fine.append(np.linspace(0.0, 1.0, FINE_PER_INTERVAL * c.ntst + 1))
            term = exit_index(sys_, sg.mode, sg.exit)
            exits = sys_.mode(sg.mode).exits
            self.tests.append((Change.duration(i), "duration", i, None, False, False))
            r0 = len(rows)
            for k, ex in enumerate(exits):
                self.tests.append((Change.guard(ex.name, i), "guard", i, k, None, k == term))
                rows.append((i, k, float(ex.direction), k == term))
            self._seg_rows.append(slice(r0, len(rows)))
            for j, (m, e) in enumerate(sg.via):
                self.tests.append((Change.visit(j, i), "via", i, (m, e), False, False))
        self.labels = [t[0] for t in self.tests]
        self._by_label = {t[0]: t for t in self.tests}
        self._rows = rows
        self._row_seg = np.array([r[0] for r in rows], dtype=int)
        self._row_dir = np.array([r[2] for r in rows])
        self._row_term = np.array([r[3] for r in rows], dtype=bool)
        self._guard_labels = [Change.guard(sys_.mode(bvp.signature[i].mode).exits[k].name, i) for i, k, _, _ in rows]
        self._row_of = {label: r for r, label in enumerate(self._guard_labels)}
        self._via_labels = [t[0] for t in self.tests if t[1] == "via"]
        self._dur_labels = [(t[0], t[2]) for t in self.tests if t[1] == "duration"]
        self._fun = None  # the compiled evaluation of all guards of a point, built when first needed
        self.entry = {}  # (segment, exit) -> order of the known zero of the guard at the segment start
        self._row_entry = np.zeros(len(rows), dtype=int)
        self._div = None  # (the _row_entry it is for, grid points per row, deflation divisor)

    def set_reference(self, U, p):
        """Orders of the known zeros of the guards at the segment starts of the solution U.

        A zero is known only where the boundary conditions imply it (:func:`implied_orders`):
        the guard, composed with the map from the previous segment's end to this segment's start
        (the exit's reset, the resets of the zero-duration visits, the projection onto the
        entered mode's equality constraints, the anchor of the drift coordinates at the Poincare
        section), vanishes on the surface the previous segment ends on (its exit guard and its
        mode's equality constraints).  A guard that is zero at a start by coincidence (a segment
        of zero duration at a corner, whose start is its end) is not divided out: its test then
        follows the guard continuously as the corner is left."""
        bvp, sys_ = self.bvp, self.system
        parts = bvp.unpack(U)
        S = len(bvp.signature)
        # restarts pose one candidate's problem several times (plausibility, orientation, the
        # new piece) at the same orbit: the orders found are kept per boundary and state
        memo = cached_function(sys_, ("validity:implied_orders",), OrderedDict)
        pb = np.asarray(p, dtype=float).tobytes()
        for i, sg in enumerate(bvp.signature):
            if not sys_.mode(sg.mode).exits:
                continue
            xe = parts[(i - 1) % S][0][-1]
            key = (bvp.signature[(i - 1) % S], sg.mode, i == 0, np.asarray(xe, dtype=float).tobytes(), pb)
            orders = memo.get(key)
            if orders is None:
                orders = memo[key] = implied_orders(sys_, bvp.signature[(i - 1) % S], sg.mode, i == 0, xe, p)
                if len(memo) > 256:
                    memo.popitem(last=False)
            for k, order in enumerate(orders):
                self.entry[(i, k)] = order
        self._row_entry = np.array([self.entry.get((i, k), 0) for i, k, _, _ in self._rows], dtype=int)

    # ---- evaluation -------------------------------------------------------------------
    def _compiled(self):
        if self._fun is None:
            # it depends only on the signature and each segment's mesh (the fine grids follow
            # from them): a signature met again (restart candidates, pieces of a run) reuses it
            bvp = self.bvp
            key = ("validity:function", bvp.signature,
                   tuple((c.ntst, c.ncol, np.asarray(c.h, dtype=float).tobytes()) for c in bvp.colls))
            self._fun = cached_function(self.system, key, lambda: _validity_function(bvp, self.fine))
        return self._fun

    def grid(self, U, p, data):
        """(G, dg0, dg1, ddg0, via): the guards of every (segment, exit) row on its segment's
        fine grid (rows x K; segments with fewer grid points padded with NaN), their first time
        derivatives at both ends and second at the start (per unit time), and the signed guards
        of the zero-duration visits (cached in the point's ``data``)."""
        r = data.get("validity_grid")
        if r is None:
            G, ends, via = self._compiled()(U, p)
            R = len(self._rows)
            K = max(len(t) for t in self.fine)
            Gm = np.full((R, K), np.nan)
            pos = 0
            for i, sl in enumerate(self._seg_rows):
                ne, Ki = sl.stop - sl.start, len(self.fine[i])
                Gm[sl, :Ki] = G[pos:pos + ne * Ki].reshape(Ki, ne).T
                pos += ne * Ki
            E = ends.reshape(3, R)
            r = data["validity_grid"] = (Gm, E[0], E[1], E[2], via)
        return r

    def guards(self, i, U, p, data):
        """(g on the fine grid, dg at tau = 0, dg at tau = 1, ddg at tau = 0) of segment i's exits."""
        G, dg0, dg1, ddg0, _ = self.grid(U, p, data)
        sl = self._seg_rows[i]
        return G[sl, :len(self.fine[i])], dg0[sl], dg1[sl], ddg0[sl]

    def values(self, U, p, data, labels=None) -> dict:
        """Test values at (U, p): all, or at least those among ``labels``.  The guards of every
        row come from one compiled call and one vectorised pass (kept in the point's ``data``);
        the refinement of a near-zero maximum, the costly part, is done per row when its test is
        first asked (a trial point of a location asks for the located test alone), with the same
        arithmetic whichever rows are asked.  Every test that costs nothing more (durations,
        visits, guard rows without or with a finished refinement) is returned as well."""
        bvp = self.bvp
        parts = data.get("parts") or bvp.unpack(U)
        out = {label: parts[i][1] for label, i in self._dur_labels}
        G, dG0, dG1, ddG0, via = self.grid(U, p, data)
        if self._rows:
            ex = data.get("validity_excursions")
            if ex is None or ex["entry"] is not self._row_entry:  # (a new reference: known zeros changed)
                ex = data["validity_excursions"] = self._excursion_grid(parts, G, dG0, dG1, ddG0)
            if labels is None:
                rows = range(len(self._rows))
            else:  # the rows asked and all that cost nothing more (no refinement, or done)
                rows = sorted({self._row_of[k] for k in labels if k in self._row_of} | ex["done"].keys())
            for r in rows:
                out[self._guard_labels[r]] = self._excursion(ex, r, parts, p)
        out.update(zip(self._via_labels, via.tolist()))
        return out

    def _excursion_grid(self, parts, G, dG0, dG1, ddG0):
        """The guard test of each (segment, exit) row is the max over the segment of the signed
        guard (firing side positive), deflated at the known zeros, normalised for short
        segments.  This is its vectorised part over all rows: per row the largest grid value,
        where it lies, and whether it needs refinement (:meth:`_excursion`)."""
        R, K = G.shape
        seg = self._row_seg
        T = np.array([parts[i][1] for i in range(len(parts))])[seg]
        total = float(sum(abs(T_) for _, T_ in parts))
        entry, terminal = self._row_entry, self._row_term
        Kseg, div = self._deflation(R, K)
        mid = G[np.arange(R), Kseg // 2]
        direction = self._row_dir
        s = np.where(direction != 0, direction, np.where(mid > 0, -1.0, 1.0))
        phi = s[:, None] * G
        with np.errstate(divide="ignore", invalid="ignore"):
            psi = phi / div
        last = Kseg - 1
        # limits at the known zeros (the other factor of div is 1 there)
        psi[entry == 1, 0] = (s * dG0 * T)[entry == 1]
        psi[entry == 2, 0] = (0.5 * s * ddG0 * T * T)[entry == 2]
        psi[terminal, last[terminal]] = (-s * dG1 * T)[terminal]
        X_abs = {i: float(np.max(np.abs(parts[i][0]))) for i in set(seg.tolist())}
        short = ((entry > 0) | terminal) & (np.abs(T) <= 1e-4 * total)
        for r in np.flatnonzero(short):
            # with known zeros divided out, a sample of a just-inserted short segment whose guard
            # value is at the rounding level of the states says nothing (the profile scales like
            # T^order): the analytic limits at the ends and the resolved samples decide
            noise = 1e3 * _EPS * (1.0 + X_abs[seg[r]])
            unresolved = np.abs(phi[r]) <= noise
            unresolved[0] &= not entry[r]
            unresolved[last[r]] &= not terminal[r]
            psi[r, unresolved] = -np.inf
        psi[np.isnan(psi)] = -np.inf
        j = np.argmax(psi, axis=1)
        best = psi[np.arange(R), j]
        with np.errstate(invalid="ignore"):
            scale = 1.0 + np.nanmax(np.abs(phi), axis=1)
        # a maximum at an end of the grid whose guard still rises into the segment there has an
        # interior peak before the first (after the last) grid point: refined like any other
        # (a grazing just inside a segment's end would otherwise be seen only when the end
        # value itself crosses zero)
        # (at the end, the slope of the deflated guard psi = phi / tau^entry: phi' - entry phi; a
        # guard on its valid side falling into the end may still have psi rising to it, whose
        # maximum over the last grid cell is then the end value itself)
        phi_end = phi[np.arange(R), last]
        rising0 = (j == 0) & (entry == 0) & (s * dG0 > 0)
        rising1 = (j == last) & ~terminal & (s * dG1 * T - entry * phi_end < 0)
        near = np.abs(best) < 0.05 * scale
        long_ = np.abs(T) > 1e-4 * total  # a just-inserted short segment: its ends decide (see above)
        rising0 &= long_
        rising1 &= long_
        refine = (((j > 0) & (j < last)) | rising0 | rising1) & near
        # a short segment's guard profile scales like T^(order of its known zeros): normalise,
        # so that the sign stays well resolved while a newly inserted segment is still tiny
        order = entry + terminal
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            denom = np.maximum(np.abs(T), 1e-300) ** order
            plain = np.where(order > 0, best / denom, best).tolist()
        done = {int(r): plain[r] for r in np.flatnonzero(~refine)}  # the rows without refinement
        return dict(s=s, j=j, best=best, scale=scale, last=last, rising=rising0 | rising1,
                    refine=refine, X_abs=X_abs, order=order, denom=denom, entry=entry, done=done)

    def _deflation(self, R, K):
        """(grid points per row, the divisor tau^entry (1 - tau)^terminal on each row's grid):
        fixed by the fine grids and the known zeros, computed once per reference."""
        d = self._div
        if d is None or d[0] is not self._row_entry:
            seg, entry, terminal = self._row_seg, self._row_entry, self._row_term
            Kseg = np.array([len(self.fine[i]) for i in seg])
            tau = np.full((R, K), np.nan)
            for i in set(seg.tolist()):
                tau[seg == i, :len(self.fine[i])] = self.fine[i]
            div = np.ones((R, K))
            for e in (1, 2):
                div[entry == e] = tau[entry == e] ** e
            div[terminal] *= 1.0 - tau[terminal]
            d = self._div = (self._row_entry, Kseg, div)
        return d[1], d[2]

    def _excursion(self, ex, r, parts, p):
        """The test value of row r from :meth:`_excursion_grid`'s data (refined if needed)."""
        done = ex["done"]
        v = done.get(r)
        if v is not None:
            return v
        best = ex["best"][r]
        entry, terminal = self._row_entry[r], self._row_term[r]
        if ex["refine"][r]:
            j, last, scale, s = int(ex["j"][r]), int(ex["last"][r]), float(ex["scale"][r]), float(ex["s"][r])
            i, k = self._rows[r][0], self._rows[r][1]
            c, tf = self.bvp.colls[i], self.fine[i]
            a, b = tf[max(j - 1, 0)], tf[min(j + 1, last)]
            t_r, v = refine_max(self.system, c, parts[i][0], p, self.bvp.signature[i].mode, k, s,
                                a, b, int(entry), bool(terminal),
                                start=0.5 * (a + b) if ex["rising"][r] else tf[j],
                                value_only=_KEEP_TAU * scale)
            if (entry or terminal) and abs(v * t_r ** entry * (1.0 - t_r) ** terminal) \
                    <= 1e3 * _EPS * (1.0 + ex["X_abs"][i]):
                # the search ran into a deflated end where the guard itself is at the rounding level
                # of the states: its deflated value there is noise (1e19 seen), the end's analytic
                # limit among the grid values stands for it
                pass
            else:
                best = max(best, v)
        if ex["order"][r] > 0:  # normalised as in _excursion_grid
            with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
                best = np.float64(best) / ex["denom"][r]
        done[r] = v = float(best)
        return v


ZERO_TOL = 1e-7  # a guard value below this (relative to the state's size) may be a known zero
SPAN_TOL = 1e-6  # a gradient this close (relative) to the span of the constraints' is implied by them


def implied_orders(system, prev, mode, at_section, x_end, p):
    """Per exit guard of ``mode``: the order (0, 1, 2) of the zero at the start of a segment in
    ``mode`` that follows a segment ``prev`` (a :class:`SegmentSpec`) ending at ``x_end``, as far
    as the boundary conditions imply it.

    With ``phi`` the map from ``prev``'s end to the start (see :func:`_entry_function`) and
    ``C`` the constraints that hold at ``prev``'s end (its exit guard, its mode's equality
    constraints), the guard has a known zero there when ``g(phi(x)) = 0`` and the gradient of
    ``g o phi`` lies in the span of the gradients of ``C`` (then ``g o phi`` vanishes to first
    order on the surface ``C = 0`` itself, not only at this point); order 2 when its time
    derivative along the mode's flow, ``dg o phi``, passes the same test.  A zero that holds at
    this point only (a corner of the hybrid structure) has a gradient off that span."""
    g, Jg, Jg0, dg, Jdg, Jdg0, C = (np.array(v, dtype=float) for v in
                                    _entry_function(system, prev, mode, at_section)(x_end, p))
    g, dg = g.ravel(), dg.ravel()
    Jg, Jg0, Jdg, Jdg0 = (np.atleast_2d(M).reshape(len(g), -1) for M in (Jg, Jg0, Jdg, Jdg0))
    C = C.reshape(-1, len(x_end))
    Q = np.zeros((len(x_end), 0))
    if C.size:
        _, sv, Vt = np.linalg.svd(C, full_matrices=False)
        Q = Vt[sv > 1e-10 * max(float(sv[0]), 1e-300)].T
    scale = 1.0 + float(np.max(np.abs(x_end)))

    def on_surface(val, grad, grad0, tol):
        n0 = float(np.linalg.norm(grad0))  # the size of the function's own gradient at the start
        if abs(val) > tol * max(1.0, n0) * scale:
            return False
        r = grad - Q @ (Q.T @ grad)
        return bool(np.linalg.norm(r) <= SPAN_TOL * max(float(np.linalg.norm(grad)), 1e-9 * n0, 1e-300))

    orders = []
    for k in range(len(g)):
        order = 0
        if on_surface(g[k], Jg[k], Jg0[k], ZERO_TOL):
            order = 2 if on_surface(dg[k], Jdg[k], Jdg0[k], 10 * ZERO_TOL) else 1
        orders.append(order)
    return orders


def _entry_function(system, prev, mode, at_section):
    """CasADi Function (x at the end of segment ``prev``, p) -> (g, d(g o phi)/dx, dg/dz, dg',
    d(dg' o phi)/dx, d(dg')/dz, C'): the exit guards g of ``mode`` and their time derivatives
    dg' along its flow at the start z = phi(x) of the next segment, with their gradients through
    phi and at z, and the gradients C' of the constraints holding at x.  phi is the BVP's
    continuity condition: the resets of ``prev``'s exit chain, the projection onto ``mode``'s
    equality constraints, and at the Poincare section (``at_section``) the drift coordinates
    anchored at 0."""
    def build():
        z, pp = system.z, system.p
        x = entry_state(system, prev, mode, z, pp)
        if at_section:
            x = x * ca.DM(system.periodic_mask.astype(float))
        g, dg, _ = system.guard_function(mode)(z, pp)
        gphi, dgphi, _ = system.guard_function(mode)(x, pp)
        pm = system.mode(prev.mode)
        cons = [pm.exits[exit_index(system, prev.mode, prev.exit)].expr] + list(pm.domain_eq)
        C = ca.jacobian(ca.vertcat(*cons), z)
        out = [gphi, ca.jacobian(gphi, z), ca.substitute(ca.jacobian(g, z), z, x),
               dgphi, ca.jacobian(dgphi, z), ca.substitute(ca.jacobian(dg, z), z, x), C]
        return ca.Function("entry", [z, pp], out)

    return cached_function(system, ("validity:entry", prev, mode, bool(at_section)), build)


def _validity_function(bvp, fine):
    """Buffered CasADi Function (U, p) -> (guards of every segment on its fine grid, per segment
    ``vec`` of exits x points; [dg at tau = 0; dg at tau = 1; ddg at tau = 0] of all rows; the
    signed guards of the zero-duration visits).  The interpolation to the fine grids is a fixed
    sparse matrix per segment; the guard functions of a mode are mapped over the grid."""
    sys_ = bvp.system
    n = sys_.n
    U = ca.MX.sym("U", bvp.n_unknowns)
    p = ca.MX.sym("p", bvp.np)
    Gs, d0, d1, dd0, vias = [], [], [], [], []
    for i, sg in enumerate(bvp.signature):
        c = bvp.colls[i]
        a = int(bvp.offsets[i])
        K = len(fine[i])
        X = ca.reshape(U[a:a + c.nx], n, c.npts)  # column j: the state at basis point j
        W = interpolation_matrix(c, fine[i])
        Z = ca.mtimes(X, W)  # n x K: the states on the fine grid
        g_map, g_ends = _guard_grid_functions(sys_, sg.mode, K)
        if sys_.mode(sg.mode).exits:
            Gs.append(ca.vec(g_map(Z, p)))
            _, dg, ddg = g_ends(ca.horzcat(Z[:, 0], Z[:, K - 1]), p)
            d0.append(dg[:, 0])
            d1.append(dg[:, 1])
            dd0.append(ddg[:, 0])
        x = X[:, c.npts - 1]
        chain = exit_chain(sys_, sg)
        for j, (m, e) in enumerate(sg.via):
            mm, kk = chain[j]
            x = sys_.reset_function(mm, kk)(x, p)
            k = exit_index(sys_, m, e)
            ex = sys_.mode(m).exits[k]
            vias.append((ex.direction or 1) * sys_.guard_function(m)(x, p)[0][k])
    cat = lambda xs: ca.vertcat(*xs) if xs else ca.MX(0, 1)  # noqa: E731
    f = ca.Function("validity", [U, p], [cat(Gs), ca.vertcat(cat(d0), cat(d1), cat(dd0)), cat(vias)])
    return Buffered(f)






def _guard_grid_functions(system, mode, K):
    """CasADi Functions of a mode's guards: all exit guards at K states (an n x K matrix, p
    shared), and the guards with their first two time derivatives at 2 states."""
    def build():
        gf = system.guard_function(mode)
        g_only = ca.Function("g", [system.z, system.p], [gf(system.z, system.p)[0]])
        return g_only.map("g_grid", "serial", K, [1], []), gf.map("g_ends", "serial", 2, [1], [])

    return cached_function(system, ("validity:grid", mode, K), build)


def _polynomial_guard_function(system, mode, ncol):
    """Buffered CasADi Function (basis states of one mesh interval, s, h, tau0, e, t, p) ->
    (psi, dpsi/dtau, d2psi/dtau2) for all exit guards of ``mode`` along the interval's collocation
    polynomial x(s) at tau = tau0 + h s, deflated: psi = g(x) / (tau^e (1 - tau)^t)."""
    def build():
        Sym = ca.SX if isinstance(system.z, ca.SX) else ca.MX
        n = system.n
        C = lagrange_coefficients(collocation_scheme(ncol).nodes)  # monomial coefficients of the basis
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


def refine_max(system, c, X, p, mode, k, s, a, b, entry=0, terminal=False, xatol=1e-13, start=None,
               value_only=None):
    """(tau*, value): the maximum on [a, b] of the signed guard s g_k along the collocation
    polynomial of segment states X, divided by tau^entry (1 - tau)^terminal: Newton's method on
    the derivative (exact first and second derivatives along the polynomial), kept inside the
    bracket that the sign of the derivative narrows, bisection where a Newton step leaves it.
    Only interior points are evaluated (the deflation vanishes at the segment's ends).

    ``value_only`` (a threshold): only the maximum's value is wanted, not tau* to ``xatol``:
    once the value is above the threshold in magnitude, stop as soon as the gain the Newton step
    predicts, d1^2 / (2 |d2|), is at the rounding level of the value (the value is then exact to
    rounding although tau* is known only to about the square root of it; near the maximum the
    derivative's rounding noise would otherwise keep Newton from reaching ``xatol`` and leave
    the bracket to shrink by bisection, ~35 calls).  A value below the threshold (a test near
    its zero, whose sign and location are decided at rounding level) is refined to ``xatol``."""
    ins, outs, call = _polynomial_guard_function(system, mode, c.ncol).buffers()
    Xv = np.asarray(X, dtype=float).reshape(-1, c.n) if np.ndim(X) == 1 else np.asarray(X, dtype=float)
    mesh, hs, ncol, last = c.mesh.tolist(), c.h.tolist(), c.ncol, c.ntst - 1
    ins[4][:] = float(entry)
    ins[5][:] = 1.0 if terminal else 0.0
    ins[6][:] = p
    interval = [-1]

    def ev(x):
        # the compiled call through its buffers; only the interval's data change with it
        j = min(max(bisect.bisect_right(mesh, x) - 1, 0), last)
        if j != interval[0]:
            interval[0] = j
            ins[0][:] = Xv[j * ncol:(j + 1) * ncol + 1].ravel()
            ins[2][0], ins[3][0] = hs[j], mesh[j]
        ins[1][0] = (x - mesh[j]) / hs[j]
        call()
        return s * float(outs[0][k]), s * float(outs[1][k]), s * float(outs[2][k])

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
        if value_only is not None and abs(v) > value_only and d2 < 0 and d1 * d1 <= -8.0 * d2 * _EPS * abs(v):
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
