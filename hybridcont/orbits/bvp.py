"""Multi-segment hybrid periodic orbits as CasADi collocation boundary-value problems.

A periodic orbit of a hybrid system visits a cyclic sequence of modes: its
*signature*.  Segment ``i`` is a solution of mode ``m_i`` of unknown duration
``T_i``, discretised by Gauss-Legendre collocation
(:class:`~hybridcont.orbits.collocation.SegmentCollocation`).  The boundary
conditions are those of COCO's ``hspo`` toolbox:

* the guard of the exit that ends segment ``i`` is zero at its end,
  ``h_i(x_i(1), p) = 0``;
* the next segment starts at the reset of this one's end,
  ``x_{i+1}(0) = R_i(x_i(1), p)`` (``x_{S+1} = x_1``: the cycle closes);
* drift coordinates (``State(periodic=False)``, e.g. the capsule position)
  are not periodic: in the closing condition their equation is replaced by
  the anchor ``x_1(0)[drift] = 0``.

A zero-duration visit (the capsule stops while the force exceeds the friction
limit and reverses at once) is not a segment: the exit's reset is composed
with the resets of the modes passed through (``SegmentSpec.via``).

Unknowns ``U = [X_1, T_1, ..., X_S, T_S]`` (``X_i`` point-major basis values,
see :mod:`hybridcont.orbits.collocation`), parameters ``p`` (the full vector).  With
``p`` fixed the system is square: ``S (n ntst ncol)`` collocation equations,
``S`` event conditions and ``S n`` continuity conditions for ``S (n (ntst ncol
+ 1) + 1)`` unknowns.  :class:`HybridOrbitBVP` checks this count and refuses
a problem whose deficit is not zero.  Residual and exact sparse Jacobians
(with respect to ``U`` and to ``p``) come from one CasADi Function.
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from ..core.newton import newton
from ..errors import ConvergenceError, InputError, ProblemDefinitionError
from ..model.system import HybridSystem
from .collocation import SegmentCollocation
from .compiled import Buffered, MonitorContext, SignatureEvaluator, cached_function
from .sequences import (SegmentSpec, Signature, entry_state, exit_chain, exit_index, projection_function,  # noqa: F401
                        signature_from_steady)

__all__ = ["SegmentSpec", "Signature", "HybridOrbitBVP", "MonitorContext", "signature_from_steady",
           "collocation_blocks"]


def collocation_blocks(bvp):
    """The block structure of the BVP's Jacobian for condensation
    (:class:`hybridcont.core.sparse.BlockStructure`): per mesh interval of every segment, its
    ``n ncol`` collocation equations and the ``n (ncol - 1)`` states at its interior basis points,
    which no other equation reads (the boundary conditions read segment ends, mesh points).
    None when the segments' ncol differ or ncol = 1 (no interior points)."""
    from ..core.sparse import BlockStructure

    ncols = {c.ncol for c in bvp.colls}
    if len(ncols) != 1 or min(ncols) < 2:
        return None
    n, m = bvp.n, ncols.pop()
    rows, cols = [], []
    row0 = 0
    for i, c in enumerate(bvp.colls):
        a = int(bvp.offsets[i])
        k = np.arange(c.ntst)[:, None]
        rows.append(row0 + k * (n * m) + np.arange(n * m)[None, :])
        cols.append(a + k * (n * m) + n + np.arange(n * (m - 1))[None, :])  # points k m + 1 .. k m + m - 1
        row0 += c.n_equations + n + 1
    return BlockStructure(np.vstack(rows), np.vstack(cols))


class HybridOrbitBVP:
    """The collocation BVP of a hybrid periodic orbit with a given signature.

    ``ntst`` and ``ncol`` may be numbers or per-segment lists; ``meshes`` per
    segment (default uniform).  Main methods: :meth:`residual`,
    :meth:`jacobian` (sparse, w.r.t. U), :meth:`jacobian_p` (dense columns,
    w.r.t. the named parameters), :meth:`solve` (Newton), :meth:`from_simulation`,
    :meth:`unpack` / :meth:`pack`, :meth:`states_at` (dense evaluation).
    """

    def __init__(self, system: HybridSystem, signature, *, ntst=10, ncol=4, meshes=None, monitors=None):
        self.system = system
        self.signature = Signature(signature).validate(system)
        S = self.S = len(self.signature)
        n = self.n = system.n
        nt = list(ntst) if isinstance(ntst, (list, tuple)) else [int(ntst)] * S
        nc = list(ncol) if isinstance(ncol, (list, tuple)) else [int(ncol)] * S
        if len(nt) != S or len(nc) != S:
            raise InputError(f"ntst and ncol need one value per segment ({S})")
        meshes = meshes or [None] * S
        self.colls = []
        for i, sg in enumerate(self.signature):
            f = system.rhs_function(sg.mode)
            self.colls.append(_coll_cache(system, sg.mode, f, n, nt[i], nc[i], meshes[i]))
        self.offsets = np.cumsum([0] + [c.n_unknowns for c in self.colls])
        self.n_unknowns = int(self.offsets[-1])
        self.np = len(system.parameters)
        self._monitor_fun = monitors
        self._build(monitors)

    # ---- layout ------------------------------------------------------------
    def _X(self, U, i):
        c = self.colls[i]
        a = int(self.offsets[i])
        return ca.reshape(U[a:a + c.nx], n_rows(c), c.npts)

    def _T(self, U, i):
        return U[int(self.offsets[i]) + self.colls[i].nx]

    def unpack(self, U):
        """List of (X (npts x n), T) per segment."""
        U = np.asarray(U, float)
        return [c.unpack(U[self.offsets[i]:self.offsets[i + 1]]) for i, c in enumerate(self.colls)]

    def pack(self, parts):
        return np.concatenate([c.pack(X, T) for c, (X, T) in zip(self.colls, parts)])

    def durations(self, U):
        U = np.asarray(U, float)
        return np.array([U[self.offsets[i] + c.nx] for i, c in enumerate(self.colls)])

    # ---- equations ---------------------------------------------------------
    def _build(self, monitors):
        """The compiled evaluation (:mod:`hybridcont.orbits.compiled`) from cached blocks; the
        symbolic residual (for second derivatives) is built only when a condition needs it."""

        # the evaluator depends only on the signature, each segment's mesh and the monitors: a
        # signature met again (restarts try candidates, a run traces several pieces) reuses it
        key = ("compiled:signature", self.signature,
               tuple((c.ntst, c.ncol, np.asarray(c.h, dtype=float).tobytes()) for c in self.colls), monitors)
        try:
            hash(key)
        except TypeError:  # monitors not hashable: no reuse
            self.compiled = SignatureEvaluator(self, monitors)
        else:
            self.compiled = cached_function(self.system, key, lambda: SignatureEvaluator(self, monitors))
        self.n_equations = self.compiled.n_equations
        if self.n_equations != self.n_unknowns:
            raise ProblemDefinitionError(
                f"periodic-orbit BVP of {self.system.name}: {self.n_equations} equations for {self.n_unknowns} "
                f"unknowns with the parameters fixed; the deficit must be 0 (one continuation parameter is freed by "
                f"the caller)")
        self.monitor_names = self.compiled.monitor_names
        self.monitor_units = self.compiled.monitor_units
        self._symbolic_cache = None
        self._last = (None, None)

    def _symbolic(self):
        """(U, p, r, r_anti): MX symbols and the residual (with the closing condition made
        anti-periodic in r_anti, see :meth:`pd_jacobian`), for exact second derivatives."""
        if self._symbolic_cache is not None:
            return self._symbolic_cache
        sys_ = self.system
        n, S = self.n, self.S
        U = ca.MX.sym("U", self.n_unknowns)
        p = ca.MX.sym("p", self.np)
        eqs, eqs_anti = [], []
        drift = ~sys_.periodic_mask
        for i, sg in enumerate(self.signature):
            c = self.colls[i]
            X = self._X(U, i)
            T = self._T(U, i)
            eqs.append(c.residual(ca.vec(X), T, p))
            xe = X[:, c.npts - 1]
            k = exit_index(sys_, sg.mode, sg.exit)
            g = ca.Function("g", [sys_.z, sys_.p], [sys_.mode(sg.mode).exits[k].expr])
            eqs.append(g(xe, p))
            j = (i + 1) % S
            xp = entry_state(sys_, sg, self.signature[j].mode, xe, p)  # resets, then the projection (sticking)
            xs = self._X(U, j)[:, 0]
            cont = xs - xp
            anti = cont
            if j == 0:
                rows, rows_anti = [], []
                for r in range(n):
                    rows.append(xs[r] if drift[r] else cont[r])
                    rows_anti.append(xs[r] if drift[r] else xs[r] + xp[r])
                cont, anti = ca.vertcat(*rows), ca.vertcat(*rows_anti)
            eqs_anti += eqs[len(eqs_anti):] + [anti]
            eqs.append(cont)
        self._symbolic_cache = (U, p, ca.vertcat(*eqs), ca.vertcat(*eqs_anti))
        return self._symbolic_cache

    def _full(self, U, pvec):
        """The compiled full evaluation at (U, p), kept for the last point asked."""
        U = np.asarray(U, float)
        pvec = np.asarray(pvec, float)
        key = (U.tobytes(), pvec.tobytes())
        if self._last[0] != key:
            self._last = (key, self.compiled.full(U, pvec))
        return self._last[1]

    def pd_jacobian(self, U, pvec):
        """dF/dU with the wrap-around condition made anti-periodic (x_0(0) = -R(x_end) to first
        order): singular exactly when the orbit has the Floquet multiplier -1 (a period
        doubling), with the critical eigenvector, event-time shifts included, as null vector."""
        return self.compiled.jacobian_U(self._full(U, pvec)["jnz"], anti=True)

    def pd_gradient(self, U, pvec, v, w):
        """Gradient with respect to (U, p) of w^T (pd_jacobian) v (exact, as fold_gradient)."""
        return self._jacobian_form_gradient("_PG", 3, U, pvec, v, w)

    def fold_gradient(self, U, pvec, v, w):
        """Gradient with respect to (U, p) of w^T (dF/dU) v: the exact second derivatives that
        the minimally augmented fold condition needs."""
        return self._jacobian_form_gradient("_FG", 2, U, pvec, v, w)

    def _jacobian_form_gradient(self, attr, which, U, pvec, v, w):
        """Gradient with respect to (U, p) of w^T (dr/dU) v (one CasADi reverse sweep over a forward
        directional derivative), its Function built once and kept in ``attr``."""
        if getattr(self, attr, None) is None:
            sym = self._symbolic()
            Us, ps, r = sym[0], sym[1], sym[which]
            vs = ca.MX.sym("v", self.n_unknowns)
            ws = ca.MX.sym("w", self.n_equations)
            sval = ca.dot(ws, ca.jtimes(r, Us, vs))
            f = ca.Function(attr.strip("_").lower(), [Us, ps, vs, ws], [ca.gradient(sval, Us), ca.gradient(sval, ps)])
            setattr(self, attr, _Expanding(f))
        gU, gp = getattr(self, attr)(U, pvec, v, w)
        return gU, gp

    def fold_quadratic(self, U, pvec, v, w):
        """w^T (d^2F/dU^2)[v, v]: at a fold (v, w the right and left null vectors of dF/dU)
        the quadratic coefficient of the normal form, which vanishes at a cusp (exact second
        directional derivative from CasADi, forward over forward)."""
        if getattr(self, "_FQ", None) is None:
            Us, ps, r, _ = self._symbolic()
            vs = ca.MX.sym("v", self.n_unknowns)
            ws = ca.MX.sym("w", self.n_equations)
            d2 = ca.jtimes(ca.jtimes(r, Us, vs), Us, vs)
            self._FQ = _Expanding(ca.Function("foldquad", [Us, ps, vs, ws], [ca.dot(ws, d2)]))
        return float(self._FQ(U, pvec, v, w)[0][0])

    def residual(self, U, pvec):
        return self.compiled.residual(np.asarray(U, float), np.asarray(pvec, float))

    def evaluate(self, U, pvec):
        """(residual, sparse dF/dU, dense dF/dp)."""
        d = self._full(U, pvec)
        return d["r"], self.compiled.jacobian_U(d["jnz"]), self.compiled.jacobian_p(d["jpnz"]).toarray()

    def monitors(self, U, pvec):
        """(values, dM/dU dense, dM/dp dense) of the monitor functions."""
        mU, mp = self.compiled.monitor_gradients(np.asarray(U, float), np.asarray(pvec, float))
        return self.point_data(U, pvec)["m"], mU, mp

    def point_data(self, U, pvec):
        """Monitors, guards on the fine grids and Floquet ingredients (no Jacobians), or the
        full evaluation where it is at hand."""
        U = np.asarray(U, float)
        pvec = np.asarray(pvec, float)
        if self._last[0] == (U.tobytes(), pvec.tobytes()):
            return self._last[1]
        return self.compiled.point(U, pvec)

    def monitor_values(self, U, pvec) -> dict:
        return dict(zip(self.monitor_names, self.point_data(U, pvec)["m"]))

    def solve(self, U0, pvec, *, tol=1e-10, max_iter=25):
        """Newton with the parameters fixed; returns U (raises ConvergenceError)."""
        res = newton(lambda U: self.residual(U, pvec), lambda U: self.compiled.jacobian_U(self._full(U, pvec)["jnz"]),
                     U0, tol=tol, max_iter=max_iter)
        if not res.converged:
            raise ConvergenceError(f"periodic-orbit Newton solve did not converge ({res.message}); "
                                   f"start closer to an orbit or refine the mesh (ntst)")
        return res.x

    # ---- initial guesses -----------------------------------------------------
    @classmethod
    def from_simulation(cls, result, *, ntst=10, ncol=4, monitors=None):
        """BVP and initial guess U0 from a simulated steady state (``result.steady``)."""
        if result.steady is None:
            raise InputError("the simulation reached no periodic steady state; simulate longer or from another state")
        sig, times = signature_from_steady(result.system, result.steady)
        bvp = cls(result.system, sig, ntst=ntst, ncol=ncol, monitors=monitors)
        parts = []
        for c, (t0, t1) in zip(bvp.colls, times):
            tau = c.basis_times()
            tt = t0 + tau * (t1 - t0)
            # sample strictly inside the segment so that each piece is in its own mode
            tt = np.clip(tt, t0, t1)
            Z = _sample_in_segment(result, t0, t1, tt)
            parts.append((Z, t1 - t0))
        U0 = bvp.pack(parts)
        drift = ~result.system.periodic_mask
        if np.any(drift):  # anchor drift coordinates at 0
            X0, _ = parts[0]
            off = X0[0, drift].copy()
            parts = [(X - np.where(drift, off, 0.0)[None, :], T) for X, T in parts]
            U0 = bvp.pack(parts)
        return bvp, U0

    def states_at(self, U, i, tau):
        """States of segment i at rescaled times tau (array) -> (len(tau), n)."""
        X, _ = self.unpack(U)[i]
        return self.colls[i].evaluate(X, np.atleast_1d(tau))

    def remesh(self, U, *, ntst=None):
        """A new BVP with meshes adapted to U (error equidistribution) and U on them."""
        parts = self.unpack(U)
        new_colls, new_parts = [], []
        for c, (X, T) in zip(self.colls, parts):
            c2, X2 = c.adapt(X, ntst=ntst)
            new_colls.append(c2)
            new_parts.append((X2, T))
        bvp = HybridOrbitBVP.__new__(HybridOrbitBVP)
        bvp.system, bvp.signature, bvp.S, bvp.n = self.system, self.signature, self.S, self.n
        bvp.colls = new_colls
        bvp.offsets = np.cumsum([0] + [c.n_unknowns for c in new_colls])
        bvp.n_unknowns = int(bvp.offsets[-1])
        bvp.np = self.np
        bvp._monitor_fun = self._monitor_fun
        bvp._build(self._monitor_fun)
        return bvp, bvp.pack(new_parts)


def n_rows(c):
    return c.n


def _sample_in_segment(result, t0, t1, tt):
    """Sample the simulated trajectory on [t0, t1] using that segment only."""
    from ..simulation.simulator import segment_states

    segs = [s for s in result.segments if s.t0 == t0 and s.t1 == t1 and s.duration > 0]
    if not segs:
        Z, _ = result.sample(tt)
        return Z
    seg = segs[-1]
    return segment_states(result, seg, tt)




class _Expanding:
    """A CasADi Function called through buffers, evaluated as MX for its first ``after`` calls and
    then as its SX expansion (when the graph expands): the expansion costs about as much as 150
    MX calls on the capsule's 2060 unknowns and evaluates 4-5 times faster, so only Functions
    that are called often are expanded."""

    def __init__(self, f, after=64):
        self._f, self._after, self._calls = f, after, 0
        self._buffered = Buffered(f)

    def __call__(self, *args):
        self._calls += 1
        if self._calls == self._after:
            try:
                self._buffered = Buffered(self._f.expand())
            except RuntimeError:
                pass
        return self._buffered(*args)


def _coll_cache(system, mode, f, n, ntst, ncol, mesh):
    """Share the interval Functions between BVPs of the same system: kept on the system
    (its cache of compiled functions), so they live and die with it."""
    key = ("collocation", mode, ntst, ncol)
    base = system._fun_cache.get(key)
    if base is None:
        base = SegmentCollocation(f, n, ntst=ntst, ncol=ncol)
        system._fun_cache[key] = base
    if mesh is None:
        return base
    return base.with_mesh(mesh)
