"""One compiled evaluation per point of a signature's collocation BVP.

The BVP of a signature is a chain of blocks that recur across signatures: the collocation
equations of a segment depend only on (mode, ntst, ncol), the boundary conditions at its end
only on (segment spec, next mode, whether the cycle closes there).  Each block is one small
CasADi Function (SX, exact sparse Jacobians computed symbolically once), built the first time it is needed and kept on
the system (``system._fun_cache``), so a new signature met after a restart costs no new
differentiation.  A signature joins its blocks in one MX Function of ``(U, p)`` with flat
numeric outputs, called through CasADi's zero-copy buffers:

* ``residual``: the residual only (chord iterations of the location of special points);
* ``point``: monitors and Floquet ingredients (test functions);
* ``full``: residual, the nonzeros of dF/dU and dF/dp, monitor values, and the
  point outputs (every Newton step and tangent of the continuation);
* ``monitor_gradients``: the monitors' derivatives, a Function of their own built when first
  asked (only a monitor held fixed reads them).

The Jacobian's nonzeros come out in a fixed order; :class:`SignatureEvaluator` knows their
rows and columns and the permutation to compressed-column order, so a ``scipy.sparse``
matrix is filled by one gather without densifying and with the same index arrays at every
point (the linear solver reuses its analysis of the pattern).
"""
from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import casadi as ca
import numpy as np
import scipy.sparse as sp

from ..core.linalg import csc_on_pattern, csc_template
from .collocation import interpolation_matrix
from .sequences import entry_state, exit_index

__all__ = ["SignatureEvaluator", "MonitorContext", "CscLayout", "Buffered", "cached_function"]

def _sym(system):
    return ca.SX if isinstance(system.z, ca.SX) else ca.MX


def cached_function(system, key, build):
    cache = system._fun_cache
    v = cache.get(key)
    if v is None:
        v = build()
        cache[key] = v
    return v


def _pattern(M):
    r, c = M.sparsity().get_triplet()
    return np.asarray(r, dtype=np.int64), np.asarray(c, dtype=np.int64)


@dataclass(frozen=True)
class _Coll:
    fr: ca.Function  # (X, T, p, h) -> r
    fj: ca.Function  # (X, T, p, h) -> r, dr/d[X;T] nonzeros, dr/dp nonzeros
    jx: tuple  # (rows, cols) of dr/d[X;T]
    jp: tuple


@dataclass(frozen=True)
class _Boundary:
    fr: ca.Function  # (xe, xs, p) -> [event; continuity]
    fj: ca.Function  # ... -> r, d/dxe nz, d/dxs nz, d/dp nz
    je: tuple
    js: tuple
    jp: tuple
    ff: ca.Function  # (xe, p) -> vec(Rx), f-, f+, hx (Floquet ingredients)


def collocation_block(system, mode: str, c) -> _Coll:
    def build():
        if c.f.is_a("SXFunction") and c.ncol >= 2:
            return _collocation_block_by_intervals(c)
        Sym = ca.SX if c.f.is_a("SXFunction") else ca.MX
        X = Sym.sym("X", c.nx)
        T = Sym.sym("T")
        p = Sym.sym("p", c.n_params)
        h = Sym.sym("h", c.ntst)
        r = c.residual(X, T, p if c.n_params else None, h=h)
        Jx = ca.jacobian(r, ca.vertcat(X, T))
        Jp = ca.jacobian(r, p)
        fr = ca.Function("coll_r", [X, T, p, h], [r])
        fj = ca.Function("coll_j", [X, T, p, h], [r, Jx.nz[:], Jp.nz[:]])
        return _Coll(fr, fj, _pattern(Jx), _pattern(Jp))

    return cached_function(system, ("compiled:coll", mode, c.ntst, c.ncol), build)


def _collocation_block_by_intervals(c) -> _Coll:
    """The collocation block of an SX vector field from the Jacobian of one mesh interval: the
    interval's equations read only its own ncol + 1 basis points, the duration and p, so the
    block's Jacobian is the interval's (differentiated once, small) at every interval, placed by
    index (the same pattern, nonzero order and values as differentiating the whole block, at
    about half the cost; checked bit for bit on every mode of the shipped problems for ncol >= 2 -
    with ncol = 1 CasADi's derivative of the whole block differs in the last bit of some entries,
    so that case keeps it)."""
    n, m, K = c.n, c.ncol, c.ntst
    X, T = ca.SX.sym("X", c.nx), ca.SX.sym("T")
    p, h = ca.SX.sym("p", c.n_params), ca.SX.sym("h", K)
    xb, Ti, pi, hi = ca.SX.sym("xb", n, m + 1), ca.SX.sym("T"), ca.SX.sym("p", c.n_params), ca.SX.sym("h")
    d = ca.vec(c.interval_function(xb, Ti, pi, hi))
    Ji, Jpi = ca.jacobian(d, ca.vertcat(ca.vec(xb), Ti)), ca.jacobian(d, pi)
    fi = ca.Function("coll_interval_j", [xb, Ti, pi, hi], [d, Ji.nz[:], Jpi.nz[:]])
    (ri, ci), (rpi, cpi) = _pattern(Ji), _pattern(Jpi)
    w = n * (m + 1)  # the interval's state columns; column w is the duration
    Xm = ca.reshape(X, n, c.npts)
    rs, jx, jp = [], [], []
    for k in range(K):
        dk, jk, jpk = fi(Xm[:, k * m:k * m + m + 1], T, p, h[k])
        rs.append(dk)
        jx.append(jk)
        jp.append(jpk)
    k = np.repeat(np.arange(K), len(ri))
    rows = np.tile(ri, K) + k * (n * m)
    cols = np.where(np.tile(ci, K) < w, np.tile(ci, K) + k * (n * m), c.nx)
    order = np.argsort(cols * (n * m * K) + rows, kind="stable")  # compressed-column order
    kp = np.repeat(np.arange(K), len(rpi))
    prow, pcol = np.tile(rpi, K) + kp * (n * m), np.tile(cpi, K)
    porder = np.argsort(pcol * (n * m * K) + prow, kind="stable")
    r = ca.vertcat(*rs)
    jx_nz = ca.vertcat(*jx)[order.tolist()]
    jp_nz = ca.vertcat(*jp)[porder.tolist()] if len(porder) else ca.SX(0, 1)
    fr = ca.Function("coll_r", [X, T, p, h], [r])
    fj = ca.Function("coll_j", [X, T, p, h], [r, jx_nz, jp_nz])
    return _Coll(fr, fj, (rows[order], cols[order]), (prow[porder], pcol[porder]))


def boundary_block(system, sg, next_mode: str, wrap: bool) -> _Boundary:
    """Event and continuity conditions at the end of segment spec ``sg`` (see
    :mod:`hybridcont.orbits.bvp`); ``wrap``: the cycle closes here (drift rows anchored)."""
    def build():
        Sym = _sym(system)
        n, npar = system.n, system.p.shape[0]
        xe, xs, p = Sym.sym("xe", n), Sym.sym("xs", n), Sym.sym("p", npar)
        k = exit_index(system, sg.mode, sg.exit)
        gfun = ca.Function("g", [system.z, system.p], [system.mode(sg.mode).exits[k].expr])
        g = gfun(xe, p)
        xp = entry_state(system, sg, next_mode, xe, p)
        cont = xs - xp
        if wrap:
            drift = ~system.periodic_mask
            cont = ca.vertcat(*[xs[r] if drift[r] else cont[r] for r in range(n)])
        rb = ca.vertcat(g, cont)
        Je, Js, Jp = ca.jacobian(rb, xe), ca.jacobian(rb, xs), ca.jacobian(rb, p)
        fr = ca.Function("bc_r", [xe, xs, p], [rb])
        fj = ca.Function("bc_j", [xe, xs, p], [rb, Je.nz[:], Js.nz[:], Jp.nz[:]])
        fm = system.rhs_function(sg.mode)(xe, p)
        fp = system.rhs_function(next_mode)(xp, p)
        Rx = ca.densify(ca.jacobian(xp, xe))
        hx = ca.densify(ca.jacobian(g, xe))
        ff = ca.Function("bc_floquet", [xe, p], [ca.vec(Rx), fm, fp, ca.vec(hx)])
        return _Boundary(fr, fj, _pattern(Je), _pattern(Js), _pattern(Jp), ff)

    return cached_function(system, ("compiled:bc", sg, next_mode, bool(wrap)), build)


class MonitorContext:
    """Symbolic access to a BVP's unknowns, for monitor functions:
    ``param(name)``, ``start(i)``, ``end(i)``, ``T(i)``, ``total_time``,
    ``values(i)`` (``n x npts`` basis values), ``index(state)``, ``modes``."""

    def __init__(self, bvp, U, p):
        self.bvp = bvp
        self.system = bvp.system
        self.U = U
        self.p = p
        self.modes = bvp.signature.modes
        self.S = bvp.S

    def param(self, name):
        return self.p[self.system.parameter_names.index(name)]

    def index(self, state):
        return self.system.state_index(state)

    def values(self, i):
        return self.bvp._X(self.U, i)

    def fine_values(self, i, per_interval: int = 8):
        """``n x K`` states of segment ``i`` on a uniform grid of ``per_interval`` points per mesh
        interval (the collocation polynomials; for extrema that do not fall on basis points)."""
        c = self.bvp.colls[i]
        return ca.mtimes(self.values(i), interpolation_matrix(c, np.linspace(0.0, 1.0, per_interval * c.ntst + 1)))

    def start(self, i):
        return self.values(i)[:, 0]

    def end(self, i):
        X = self.values(i)
        return X[:, X.shape[1] - 1]

    def T(self, i):
        return self.bvp._T(self.U, i)

    @property
    def total_time(self):
        return sum(self.T(i) for i in range(self.S))


class _Monitors:
    """A BVP's monitor functions (``monitors_fn(ctx)`` with ctx a :class:`MonitorContext`, plus
    ``period``): ``f`` (U, p) -> values, and their exact derivatives from :meth:`derivatives`,
    differentiated the first time they are asked.  SX where the monitors' expressions allow it."""

    def __init__(self, bvp, monitors_fn, Sym):
        N, npar = bvp.n_unknowns, bvp.np
        for S in dict.fromkeys((Sym, ca.MX)):
            try:
                U, p = S.sym("U", N), S.sym("p", npar)
                ctx = MonitorContext(bvp, U, p)
                mons = dict(monitors_fn(ctx)) if monitors_fn is not None else {}
                mons.setdefault("period", (ctx.total_time, ""))
                names = list(mons)
                m = ca.vertcat(*[S(mons[k][0]) if not isinstance(mons[k][0], S) else mons[k][0] for k in names])
                f = ca.Function("mon", [U, p], [m])
            except (RuntimeError, NotImplementedError, TypeError):
                if S is ca.MX:
                    raise
                continue
            self.U, self.p, self.m, self.f = U, p, m, f
            self.names = names
            self.units = {k: mons[k][1] for k in names}
            self._derivatives = None
            return
        raise AssertionError("unreachable")

    def derivatives(self):
        """(Buffered (U, p) -> (nonzeros of dM/dU, dense dM/dp), (rows, cols) of dM/dU's nonzeros)."""
        if self._derivatives is None:
            mU, mp = ca.jacobian(self.m, self.U), ca.jacobian(self.m, self.p)
            f = Buffered(ca.Function("mon_jac", [self.U, self.p], [mU.nz[:], ca.densify(mp)]))
            self._derivatives = (f, _pattern(mU))
        return self._derivatives


class Buffered:
    """A CasADi Function called through its zero-copy buffers: inputs U, p (numpy), outputs
    numpy vectors (fresh copies)."""

    def __init__(self, f: ca.Function):
        self.f = f
        self._ins = [np.zeros(f.nnz_in(i)) for i in range(f.n_in())]
        self._outs = [np.zeros(f.nnz_out(i)) for i in range(f.n_out())]
        self._buf, self._call = f.buffer()
        for i, a in enumerate(self._ins):
            self._buf.set_arg(i, memoryview(a))
        for i, a in enumerate(self._outs):
            self._buf.set_res(i, memoryview(a))

    def __call__(self, *args):
        for a, v in zip(self._ins, args):
            a[:] = v
        self._call()
        return [o.copy() for o in self._outs]

    def buffers(self):
        """(inputs, outputs, call): the numpy buffers bound to the Function and the call that
        reads the inputs and overwrites the outputs, for a caller that changes few inputs
        between many calls (the outputs are overwritten by the next call)."""
        return self._ins, self._outs, self._call


class SignatureEvaluator:
    """The compiled evaluation of one signature's BVP (see the module docstring).

    ``residual(U, p)``, ``full(U, p)`` and ``point(U, p)`` return dicts of numpy arrays;
    ``jacobian_U(jnz)`` / ``jacobian_p(jpnz)`` turn the nonzeros into ``csc_matrix``;
    ``layout`` describes where each block's outputs are."""

    def __init__(self, bvp, monitors_fn):
        system = bvp.system
        self.system = system
        self.memo = {}  # data derived from this evaluator by its users (kept as long as it lives)
        n, S, N = bvp.n, bvp.S, bvp.n_unknowns
        npar = bvp.np
        self.N, self.np = N, npar
        U = ca.MX.sym("U", N)
        p = ca.MX.sym("p", npar)
        r_parts, rj_parts, jnz, jpnz, rows, cols, prow, pcol = [], [], [], [], [], [], [], []
        floq = []
        self.floq_slices = []
        self.wrap_flip = None
        self.coll_slices = []  # per segment: (start, stop) of its collocation block in the nonzeros, the block, shape
        row0 = 0
        nzpos = 0
        fpos = 0
        sig = bvp.signature
        for i, sg in enumerate(sig):
            c = bvp.colls[i]
            a = int(bvp.offsets[i])
            X, T = U[a:a + c.nx], U[a + c.nx]
            h = ca.DM(c.h)
            cb = collocation_block(system, sg.mode, c)
            r_parts.append(cb.fr(X, T, p, h))
            rc, jx, jp = cb.fj(X, T, p, h)
            rj_parts.append(rc)
            jnz.append(jx)
            jpnz.append(jp)
            rows.append(row0 + cb.jx[0])
            cols.append(a + cb.jx[1])
            prow.append(row0 + cb.jp[0])
            pcol.append(cb.jp[1])
            self.coll_slices.append((nzpos, nzpos + len(cb.jx[0]), cb, c.n_equations, c.nx + 1))
            nzpos += len(cb.jx[0])
            row0 += c.n_equations
            j = (i + 1) % S
            wrap = j == 0
            bb = boundary_block(system, sg, sig[j].mode, wrap)
            xe = X[c.nx - n:c.nx]
            b = int(bvp.offsets[j])
            xs = U[b:b + n]
            r_parts.append(bb.fr(xe, xs, p))
            rb, je, js, jpb = bb.fj(xe, xs, p)
            rj_parts.append(rb)
            jnz += [je, js]
            rows += [row0 + bb.je[0], row0 + bb.js[0]]
            cols += [a + c.nx - n + bb.je[1], b + bb.js[1]]
            if wrap:
                # the anti-periodic closing condition x_0(0) = -R(x_end) (period doubling): the
                # continuity rows' derivative with respect to the end state changes sign
                drift = ~system.periodic_mask
                er = bb.je[0]
                flip = (er >= 1) & ~drift[np.clip(er - 1, 0, n - 1)]
                self.wrap_flip = nzpos + np.flatnonzero(flip)
            nzpos += len(bb.je[0]) + len(bb.js[0])
            jpnz.append(jpb)
            prow.append(row0 + bb.jp[0])
            pcol.append(bb.jp[1])
            row0 += n + 1
            floq += list(bb.ff(xe, p))
            self.floq_slices.append(fpos)
            fpos += n * n + 3 * n
        self.n_equations = row0
        # the monitors read the mode sequence and the segments' layout only (not the exits or
        # visits): signatures that differ in an event share their monitor Function
        mkey = ("compiled:monitors", tuple(sg.mode for sg in sig),
                tuple((c.ntst, c.ncol, np.asarray(c.h, dtype=float).tobytes()) for c in bvp.colls), monitors_fn)
        try:
            hash(mkey)
        except TypeError:  # monitors not hashable: no reuse
            mkey = None
        build = lambda: _Monitors(bvp, monitors_fn, _sym(system))  # noqa: E731
        self.monitors = build() if mkey is None else cached_function(system, mkey, build)
        self.monitor_names = self.monitors.names
        self.monitor_units = dict(self.monitors.units)
        m = self.monitors.f(U, p)
        r = ca.vertcat(*r_parts)
        rj = ca.vertcat(*rj_parts)
        Fq = ca.vertcat(*floq)
        self._residual = Buffered(ca.Function("sig_r", [U, p], [r]))
        self._point = Buffered(ca.Function("sig_pt", [U, p], [m, Fq]))
        self._full = Buffered(ca.Function("sig_full", [U, p], [rj, ca.vertcat(*jnz), ca.vertcat(*jpnz), m, Fq]))
        self._csc_U = CscLayout(np.concatenate(rows), np.concatenate(cols), (row0, N))
        self._csc_p = CscLayout(np.concatenate(prow), np.concatenate(pcol), (row0, npar))
        self.jac_rows = np.concatenate(rows)
        self.jac_cols = np.concatenate(cols)
        self.pjac_rows = np.concatenate(prow)
        self.pjac_cols = np.concatenate(pcol)

    # ---- evaluations --------------------------------------------------------
    def residual(self, U, p) -> np.ndarray:
        return self._residual(U, p)[0]

    def point(self, U, p) -> dict:
        m, Fq = self._point(U, p)
        return {"m": m, "floquet": Fq}

    def full(self, U, p) -> dict:
        r, jnz, jpnz, m, Fq = self._full(U, p)
        return {"r": r, "jnz": jnz, "jpnz": jpnz, "m": m, "floquet": Fq}

    # ---- assembly -------------------------------------------------------------
    def jacobian_U(self, jnz, *, anti=False) -> sp.csc_matrix:
        """dF/dU as csc from the nonzeros; ``anti``: with the anti-periodic closing condition."""
        if anti:
            jnz = jnz.copy()
            jnz[self.wrap_flip] *= -1.0
        return self._csc_U.matrix(jnz)

    def jacobian_p(self, jpnz) -> sp.csc_matrix:
        return self._csc_p.matrix(jpnz)

    def monitor_gradients(self, U, p):
        """(dM/dU dense, dM/dp dense) at (U, p): one call of the monitors' derivative Function,
        built the first time it is asked (a run holds no monitor fixed mostly: never)."""
        f, (r, c) = self.monitors.derivatives()
        mU, mp = f(U, p)
        nm = len(self.monitor_names)
        G = np.zeros((nm, self.N))
        G[r, c] = mU
        return G, mp.reshape(self.np, nm).T

    def collocation_jacobian(self, jnz, i) -> tuple:
        """(d/dx_0, d/dX_rest) of the collocation equations of segment i, as csc matrices from
        the nonzeros (x_0 the state at the segment's start, X_rest the later basis points; the
        layouts are computed once per segment, so the matrices of one segment share a pattern)."""
        a, b, block, nr, nc = self.coll_slices[i]

        def build():  # per collocation block (mode, mesh size): segments of one block share arrays
            r, c = block.jx
            n, nx = self.system.n, nc - 1
            first = np.flatnonzero(c < n)
            rest = np.flatnonzero((c >= n) & (c < nx))
            return (first, CscLayout(r[first], c[first], (nr, n)), rest, CscLayout(r[rest], c[rest] - n, (nr, nx - n)))

        first, L0, rest, LR = cached_function(self.system, ("compiled:coll_layout", id(block)), build)
        v = jnz[a:b]
        return L0.matrix(v[first]), LR.matrix(v[rest])

    def floquet_parts(self, Fq, i):
        """(Rx, f-, f+, hx) at the end of segment i."""
        n = self.system.n
        a = self.floq_slices[i]
        Rx = Fq[a:a + n * n].reshape(n, n).T
        fm = Fq[a + n * n:a + n * n + n]
        fp = Fq[a + n * n + n:a + n * n + 2 * n]
        hx = Fq[a + n * n + 2 * n:a + n * n + 3 * n]
        return Rx, fm, fp, hx


_LAYOUTS: OrderedDict = OrderedDict()  # pattern digest -> (order, indices, indptr, template)
_LAYOUTS_SIZE = 128


class CscLayout:
    """Compressed-column layout of a fixed pattern given by (rows, cols) of a nonzero vector:
    ``matrix(values)`` gathers the values into csc order (shared index arrays).  Layouts of one
    pattern share their arrays (a signature's problem is set up again at restarts and pieces: the
    sort is done once per pattern)."""

    def __init__(self, rows, cols, shape):
        rows = np.ascontiguousarray(rows, dtype=np.int64)
        cols = np.ascontiguousarray(cols, dtype=np.int64)
        combined = cols * max(int(shape[0]), 1) + rows  # column-major position of each nonzero
        w = np.arange(len(combined), dtype=np.int64) % 8191 + 1
        key = (tuple(int(n) for n in shape), len(rows), int(combined.sum()), int(combined @ w))
        hit = _LAYOUTS.get(key)
        if hit is not None and not (np.array_equal(rows[hit[0]], hit[1])
                                    and np.array_equal(cols[hit[0]], np.repeat(np.arange(shape[1]), np.diff(hit[2])))):
            hit = None  # another pattern with the same fingerprint
        if hit is None:
            # by column, then row (a stable sort of the combined key: the blocks come nearly sorted)
            order = np.argsort(combined, kind="stable")
            idx_dtype = np.int32 if max(shape) < 2 ** 31 - 1 and len(rows) < 2 ** 31 - 1 else np.int64
            indices = rows[order].astype(idx_dtype)
            indptr = np.concatenate([[0], np.cumsum(np.bincount(cols, minlength=shape[1]))]).astype(idx_dtype)
            hit = _LAYOUTS[key] = (order, indices, indptr, csc_template(indices, indptr, shape))
            if len(_LAYOUTS) > _LAYOUTS_SIZE:
                _LAYOUTS.popitem(last=False)
        else:
            _LAYOUTS.move_to_end(key)
        self.order, self.indices, self.indptr, self._template = hit
        self.shape = shape

    def matrix(self, values) -> sp.csc_matrix:
        return csc_on_pattern(self._template, np.asarray(values)[self.order])

