"""LU factorization by condensation of local blocks (AUTO's condensation of collocation blocks,
stated for any sparse matrix).

A *block structure* of a square sparse matrix ``M`` names groups of local unknowns: block ``b``
has the equations ``rows[b]`` (``r`` of them) and the unknowns ``cols[b]`` (``l <= r``), and the
local unknowns of ``b`` occur only in its own equations and in *global* rows (rows of no block,
e.g. the dense border rows of continuation).  The other unknowns are the *interface* (for
collocation: the mesh-point states, the periods and parameters).

Factorization, block by block (all blocks in one compiled loop): LU with partial pivoting of the
``r x l`` local block, applied to the block's interface columns; the ``l`` pivot rows express the
local unknowns by the interface ones, the other ``r - l`` rows become equations in the interface
unknowns alone.  Those condensed rows and the global rows (with the local unknowns eliminated
from them too) form the reduced system of the interface unknowns, factorized densely by LAPACK.
In the block order ``M~ = [A11 A12; A21 A22]`` (pivot rows and local columns first) this is the
exact block LU ``det M~ = det A11 det S`` with the Schur complement ``S = A22 - A21 A11^-1 A12``,
so solutions agree with any other direct solver to rounding; solves with ``M`` and ``M^T`` and
the determinant's sign come from the same factors.

:func:`plan` checks a pattern against a structure once (and returns None when the structure does
not hold or the reduced system would be too large for a dense LU: callers then use SuperLU);
:func:`factorize_condensed` does the numeric work.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from numba import njit
from scipy.linalg.lapack import dgetrf, dgetrs

from .sparse import BlockStructure, Determinant, csc_template, perm_sign

__all__ = ["BlockStructure", "CondensedPlan", "CondensedFactorization", "plan", "factorize_condensed",
           "DENSE_MAX"]

#: largest reduced system factorized densely (a LAPACK LU of 300 unknowns is ~0.4 ms; beyond
#: that SuperLU on the whole sparse matrix is the better choice)
DENSE_MAX = 300


class CondensedPlan:
    """Gather and scatter indices of one pattern for :func:`factorize_condensed`, the pattern
    of its reduced system and how that is factorized (``child``: its own plan, condensed again;
    else dense LAPACK)."""

    def __init__(self, m, structure, A_idx, B_idx, B_col, glob_rows, GL_idx, GL_row, D_idx, local_cols,
                 interface_cols, SB_pos, SGL_pos, SD_pos, S_rows, S_cols, S_template):
        self.m = m
        self.structure = structure
        self.A_idx, self.B_idx, self.B_col = A_idx, B_idx, B_col
        self.glob_rows = glob_rows  # rows of no block (reduced rows nb * (r - l) + j)
        self.GL_idx, self.GL_row = GL_idx, GL_row  # global rows touching local unknowns
        self.D_idx = D_idx  # global rows' interface entries
        self.local_cols = local_cols  # (nb, l)
        self.interface_cols = interface_cols  # (g,) columns of the reduced system, in order
        self.SB_pos, self.SGL_pos, self.SD_pos = SB_pos, SGL_pos, SD_pos  # where entries go in S's data
        self.S_rows, self.S_cols, self.S_template = S_rows, S_cols, S_template
        self.child = None  # plan of the reduced system (condensed again), or None (dense LAPACK)
        self.args = ()  # the index arrays of _factor (the last level's point into the dense S)


def plan(M, structure: BlockStructure, dense_max: int = DENSE_MAX):
    """The condensation plan of the square csc pattern of ``M`` under ``structure`` (its block
    rows and columns index the leading rows and columns of ``M``), or None when the structure
    does not hold for this pattern or the reduced system (after condensing again where its own
    blocks allow, see :func:`_next_structure`) exceeds ``dense_max`` unknowns."""
    m = M.shape[0]
    if M.shape[1] != m:
        return None
    nb, r, l = structure.shape
    R, L = structure.rows, structure.cols
    if nb == 0 or l == 0 or (R.size and R.max() >= m) or (L.size and L.max() >= m):
        return None
    g = m - nb * l
    indptr = np.asarray(M.indptr, dtype=np.int64)
    indices = np.asarray(M.indices, dtype=np.int64)
    row_block = np.full(m, -1, dtype=np.int64)
    row_block[R.ravel()] = np.repeat(np.arange(nb), r)
    row_pos = np.full(m, -1, dtype=np.int64)
    row_pos[R.ravel()] = np.tile(np.arange(r), nb)
    col_block = np.full(m, -1, dtype=np.int64)
    col_block[L.ravel()] = np.repeat(np.arange(nb), l)
    col_pos = np.full(m, -1, dtype=np.int64)
    col_pos[L.ravel()] = np.tile(np.arange(l), nb)
    interface = np.flatnonzero(col_block < 0)
    gpos = np.full(m, -1, dtype=np.int64)
    gpos[interface] = np.arange(interface.size)
    glob_rows = np.flatnonzero(row_block < 0)

    # every nonzero: (row, col, data index)
    cols = np.repeat(np.arange(m), np.diff(indptr))
    rows = indices
    didx = np.arange(indices.size)
    rb, cb = row_block[rows], col_block[cols]
    if np.any((cb >= 0) & (rb >= 0) & (rb != cb)):
        return None  # a local unknown in another block's equations
    # local block entries
    sel = (cb >= 0) & (rb == cb)
    A_idx = np.full((nb, r, l), -1, dtype=np.int64)
    A_idx[rb[sel], row_pos[rows[sel]], col_pos[cols[sel]]] = didx[sel]
    # interface entries of block rows: per block, its interface columns (padded with -1)
    sel = (rb >= 0) & (cb < 0)
    keys = rb[sel] * m + gpos[cols[sel]]
    uk = np.unique(keys)
    kb, kc = uk // m, uk % m
    width = int(np.max(np.bincount(kb, minlength=nb))) if uk.size else 0
    B_col = np.full((nb, max(width, 1)), -1, dtype=np.int64)
    start = np.searchsorted(kb, np.arange(nb))
    slot = np.arange(uk.size) - start[kb]
    B_col[kb, slot] = kc
    B_idx = np.full((nb, r, B_col.shape[1]), -1, dtype=np.int64)
    B_idx[rb[sel], row_pos[rows[sel]], slot[np.searchsorted(uk, keys)]] = didx[sel]
    # global rows: reduced row nb (r - l) + j
    nred = nb * (r - l)
    red_of_glob = np.full(m, -1, dtype=np.int64)
    red_of_glob[glob_rows] = nred + np.arange(glob_rows.size)
    sel = (rb < 0) & (cb < 0)
    D_idx, D_row, D_col = didx[sel], red_of_glob[rows[sel]], gpos[cols[sel]]
    sel = (rb < 0) & (cb >= 0)
    gl = np.unique(rows[sel])
    GL_idx = np.full((nb, gl.size, l), -1, dtype=np.int64)
    GL_idx[cb[sel], np.searchsorted(gl, rows[sel]), col_pos[cols[sel]]] = didx[sel]
    GL_row = red_of_glob[gl]

    # the reduced system's pattern (csc order) and where each contribution goes in its data
    red_rows = np.arange(nb)[:, None] * (r - l) + np.arange(r - l)[None, :]
    eb = np.broadcast_to(red_rows[:, :, None], (nb, r - l, B_col.shape[1]))
    ec = np.broadcast_to(B_col[:, None, :], eb.shape)
    touches = (GL_idx >= 0).any(axis=2)  # (nb, kg): global row q reads block b's locals
    gb = np.broadcast_to(GL_row[None, :, None], (nb, gl.size, B_col.shape[1]))
    gc = np.broadcast_to(B_col[:, None, :], gb.shape)
    gmask = (gc >= 0) & touches[:, :, None]
    keys_B = np.where(ec >= 0, ec * g + eb, -1)
    keys_GL = np.where(gmask, gc * g + gb, -1)
    keys_D = D_col * g + D_row
    allk = np.unique(np.concatenate([keys_B[keys_B >= 0], keys_GL[keys_GL >= 0], keys_D]))

    def pos(k):
        out = np.searchsorted(allk, np.maximum(k, 0))
        return np.where(k >= 0, out, -1).astype(np.int64)

    S_rows, S_cols = allk % g, allk // g
    S_indptr = np.concatenate([[0], np.cumsum(np.bincount(S_cols, minlength=g))]).astype(np.int32)
    S_template = csc_template(S_rows.astype(np.int32), S_indptr, (g, g))
    out = CondensedPlan(m, structure, A_idx, B_idx, B_col, glob_rows, GL_idx, GL_row, D_idx, L, interface,
                        pos(keys_B), pos(keys_GL), pos(keys_D), S_rows, S_cols,
                        S_template)
    if g > DENSE_LEVEL:
        nxt = _next_structure(out, nb, r, l, g)
        child = plan(S_template, nxt, dense_max) if nxt is not None else None
        if child is None and g > dense_max:
            return None
        out.child = child
    if out.child is None:  # the last level: contributions go straight into the dense (Fortran) S
        def dense(pos):
            return np.where(pos >= 0, S_cols[np.maximum(pos, 0)] * g + S_rows[np.maximum(pos, 0)], -1)

        out.args = (A_idx, B_idx, B_col, GL_idx, dense(out.SB_pos), dense(out.SGL_pos), D_idx, dense(out.SD_pos),
                    g * g)
    else:
        out.args = (A_idx, B_idx, B_col, GL_idx, out.SB_pos, out.SGL_pos, D_idx, out.SD_pos, S_rows.size)
    return out


#: a reduced system of at most this many unknowns is factorized densely, not condensed again
DENSE_LEVEL = 64


def _next_structure(p, nb, r, l, g):
    """Blocks of the reduced system: pairs of consecutive blocks (b, b + 1) with the interface
    unknowns that only their condensed rows read (for collocation: the mesh point between two
    intervals), as AUTO eliminates mesh points pairwise.  None when no pair qualifies."""
    if r == l:
        return None
    touch = np.zeros((nb, g), dtype=bool)
    b_idx = np.repeat(np.arange(nb), p.B_col.shape[1])
    c_idx = p.B_col.ravel()
    ok = c_idx >= 0
    touch[b_idx[ok], c_idx[ok]] = True
    count = touch.sum(axis=0)
    pairs, excl = [], []
    b = 0
    while b + 1 < nb:
        both = np.flatnonzero(touch[b] & touch[b + 1] & (count == 2))
        if both.size:
            pairs.append(b)
            excl.append(both)
            b += 2
        else:
            b += 1
    if not pairs:
        return None
    sizes = np.array([e.size for e in excl])
    l2 = int(np.bincount(sizes).argmax())
    keep = [k for k in range(len(pairs)) if sizes[k] == l2]
    if l2 > 2 * (r - l) or not keep:
        return None
    red = np.arange(nb)[:, None] * (r - l) + np.arange(r - l)[None, :]
    rows = np.array([np.concatenate([red[pairs[k]], red[pairs[k] + 1]]) for k in keep])
    cols = np.array([excl[k] for k in keep])
    return BlockStructure(rows, cols)


@njit(cache=True)
def eliminate(A, B, perm):
    """Gaussian elimination with partial pivoting of the ``r x l`` matrix ``A`` (``l <= r``) in
    place: its first l rows become U, the multipliers are stored below the diagonal, and the row
    operations (swaps recorded in ``perm``) are applied to ``B`` (``r x w``).  False if a column
    has no pivot (then A and B are partly eliminated)."""
    r, l = A.shape
    w = B.shape[1]
    for j in range(l):
        p = j
        amax = abs(A[j, j])
        for i in range(j + 1, r):
            a = abs(A[i, j])
            if a > amax:
                amax = a
                p = i
        if amax == 0.0:
            return False
        if p != j:
            for c in range(l):
                t = A[j, c]
                A[j, c] = A[p, c]
                A[p, c] = t
            for c in range(w):
                t = B[j, c]
                B[j, c] = B[p, c]
                B[p, c] = t
            t2 = perm[j]
            perm[j] = perm[p]
            perm[p] = t2
        piv = A[j, j]
        for i in range(j + 1, r):
            f = A[i, j] / piv
            A[i, j] = f
            if f != 0.0:
                for c in range(j + 1, l):
                    A[i, c] -= f * A[j, c]
                for c in range(w):
                    B[i, c] -= f * B[j, c]
    return True


@njit(cache=True)
def _factor(data, A_idx, B_idx, B_col, GL_idx, SB_pos, SGL_pos, D_idx, SD_pos, nS):
    nb, r, l = A_idx.shape
    w = B_idx.shape[2]
    kg = GL_idx.shape[1]
    A = np.zeros((nb, r, l))
    B = np.zeros((nb, r, w))
    W = np.zeros((nb, kg, l))
    perm = np.empty((nb, r), dtype=np.int64)
    sdata = np.zeros(nS)
    singular = False
    for b in range(nb):
        for i in range(r):
            perm[b, i] = i
            for j in range(l):
                k = A_idx[b, i, j]
                if k >= 0:
                    A[b, i, j] = data[k]
            for j in range(w):
                k = B_idx[b, i, j]
                if k >= 0:
                    B[b, i, j] = data[k]
        if not eliminate(A[b], B[b], perm[b]):  # LU with partial pivoting of the r x l block, applied to B
            singular = True
            break
        # condensed rows: B[l:] = B2 - L2 Y, rows b (r - l) + i of the reduced system
        for i in range(r - l):
            for c in range(w):
                k = SB_pos[b, i, c]
                if k >= 0:
                    sdata[k] += B[b, l + i, c]
        # global rows with local unknowns: W = M[g, L_b] U^-1, S[g, C_b] -= W Y
        for q in range(kg):
            for j in range(l):
                k = GL_idx[b, q, j]
                v = data[k] if k >= 0 else 0.0
                for i in range(j):
                    v -= W[b, q, i] * A[b, i, j]
                W[b, q, j] = v / A[b, j, j]
            for c in range(w):
                k = SGL_pos[b, q, c]
                if k >= 0:
                    v = 0.0
                    for j in range(l):
                        v += W[b, q, j] * B[b, j, c]
                    sdata[k] -= v
    for k in range(D_idx.size):
        sdata[SD_pos[k]] += data[D_idx[k]]
    return A, B, W, perm, sdata, singular


@njit(cache=True)
def _forward(A, W, perm, R, GL_row, glob_rows, rhs, red):
    """Local forward substitution: c (nb, l) and the reduced right-hand side ``red``."""
    nb, r, l = A.shape
    kg = W.shape[1]
    nrhs = rhs.shape[1]
    c = np.zeros((nb, l, nrhs))
    nred = nb * (r - l)
    for j in range(glob_rows.size):
        for s in range(nrhs):
            red[nred + j, s] = rhs[glob_rows[j], s]
    v = np.empty(r)
    for b in range(nb):
        for s in range(nrhs):
            for i in range(r):
                v[i] = rhs[R[b, perm[b, i]], s]
            for j in range(l):
                for i in range(j + 1, r):
                    v[i] -= A[b, i, j] * v[j]
            for j in range(l):
                c[b, j, s] = v[j]
            for i in range(r - l):
                red[b * (r - l) + i, s] = v[l + i]
            for q in range(kg):
                t = 0.0
                for j in range(l):
                    t += W[b, q, j] * v[j]
                red[GL_row[q], s] -= t
    return c


@njit(cache=True)
def _back(A, B, B_col, L, interface, c, xg, x):
    nb, r, l = A.shape
    w = B.shape[2]
    nrhs = xg.shape[1]
    for k in range(interface.size):
        for s in range(nrhs):
            x[interface[k], s] = xg[k, s]
    v = np.empty(l)
    for b in range(nb):
        for s in range(nrhs):
            for j in range(l):
                t = c[b, j, s]
                for q in range(w):
                    col = B_col[b, q]
                    if col >= 0:
                        t -= B[b, j, q] * xg[col, s]
                v[j] = t
            for j in range(l - 1, -1, -1):
                t = v[j]
                for q in range(j + 1, l):
                    t -= A[b, j, q] * v[q]
                v[j] = t / A[b, j, j]
            for j in range(l):
                x[L[b, j], s] = v[j]


@njit(cache=True)
def _forward_t(A, B, B_col, L, interface, rhs, red):
    """Transposed solve, first half: z = U^-T f1 per block, red = f2 - sum Y^T z."""
    nb, r, l = A.shape
    w = B.shape[2]
    nrhs = rhs.shape[1]
    z = np.zeros((nb, l, nrhs))
    for k in range(interface.size):
        for s in range(nrhs):
            red[k, s] = rhs[interface[k], s]
    for b in range(nb):
        for s in range(nrhs):
            for j in range(l):
                t = rhs[L[b, j], s]
                for i in range(j):
                    t -= A[b, i, j] * z[b, i, s]
                z[b, j, s] = t / A[b, j, j]
            for q in range(w):
                col = B_col[b, q]
                if col >= 0:
                    t = 0.0
                    for j in range(l):
                        t += B[b, j, q] * z[b, j, s]
                    red[col, s] -= t
    return z


@njit(cache=True)
def _back_t(A, W, perm, R, GL_row, glob_rows, z, y2, y):
    """Transposed solve, second half: y1 = L1^-T (z - L2^T y_cond - W^T y_glob)."""
    nb, r, l = A.shape
    kg = W.shape[1]
    nrhs = y2.shape[1]
    nred = nb * (r - l)
    for j in range(glob_rows.size):
        for s in range(nrhs):
            y[glob_rows[j], s] = y2[nred + j, s]
    v = np.empty(l)
    for b in range(nb):
        for s in range(nrhs):
            for j in range(l):
                t = z[b, j, s]
                for i in range(r - l):
                    t -= A[b, l + i, j] * y2[b * (r - l) + i, s]
                for q in range(kg):
                    t -= W[b, q, j] * y2[GL_row[q], s]
                v[j] = t
            for j in range(l - 1, -1, -1):
                t = v[j]
                for i in range(j + 1, l):
                    t -= A[b, i, j] * v[i]
                v[j] = t
            for i in range(l):
                y[R[b, perm[b, i]], s] = v[i]
            for i in range(r - l):
                y[R[b, perm[b, l + i]], s] = y2[b * (r - l) + i, s]


class _DenseLU:
    """LAPACK LU of a small dense matrix (the last reduced system)."""

    def __init__(self, S):
        lu, piv, info = dgetrf(S, overwrite_a=1)
        if info > 0:
            raise np.linalg.LinAlgError("matrix is singular (the reduced system)")
        self._lu, self._piv = lu, piv

    def solve(self, b, trans=False):
        x, info = dgetrs(self._lu, self._piv, b, trans=1 if trans else 0)
        return x

    def _det_parts(self):
        swaps = np.count_nonzero(self._piv != np.arange(self._piv.size))
        return np.diag(self._lu), -1 if swaps % 2 else 1


class CondensedFactorization(Determinant):
    """Factors of a matrix condensed by :func:`factorize_condensed`: ``solve(b, trans=False)``
    (``b`` of shape ``(m,)`` or ``(m, k)``), ``sign``, ``logabsdet`` and ``singular`` as
    :class:`hybridcont.core.linalg.Factorization`."""

    def __init__(self, plan_, A, B, W, perm, child):
        self._p = plan_
        self._A, self._B, self._W, self._perm = A, B, W, perm
        self._child = child  # factorization of the reduced system
        self._det = None

    def solve(self, b, trans=False):
        p = self._p
        b = np.asarray(b, dtype=float)
        one = b.ndim == 1
        rhs = b.reshape(p.m, -1)
        g = p.interface_cols.size
        red = np.empty((g, rhs.shape[1]))
        x = np.empty((p.m, rhs.shape[1]))
        R, L = p.structure.rows, p.structure.cols
        if not trans:
            c = _forward(self._A, self._W, self._perm, R, p.GL_row, p.glob_rows, rhs, red)
            xg = self._child.solve(red)
            _back(self._A, self._B, p.B_col, L, p.interface_cols, c, np.ascontiguousarray(xg).reshape(g, -1), x)
        else:
            z = _forward_t(self._A, self._B, p.B_col, L, p.interface_cols, rhs, red)
            y2 = self._child.solve(red, trans=True)
            _back_t(self._A, self._W, self._perm, R, p.GL_row, p.glob_rows, z, np.ascontiguousarray(y2).reshape(g, -1), x)
        return x[:, 0] if one else x

    def _det_parts(self):
        """(diagonal of all U factors, sign of all permutations)."""
        if self._det is None:
            p = self._p
            nb, r, l = p.structure.shape
            rows = np.take_along_axis(p.structure.rows, self._perm, axis=1)
            row_order = np.concatenate([rows[:, :l].ravel(), rows[:, l:].ravel(), p.glob_rows])
            col_order = np.concatenate([p.local_cols.ravel(), p.interface_cols])
            dc, sc = self._child._det_parts()
            d = np.concatenate([np.diagonal(self._A[:, :l, :], axis1=1, axis2=2).ravel(), dc])
            self._det = (d, perm_sign(row_order) * perm_sign(col_order) * sc)
        return self._det



def _factorize(data, p):
    A, B, W, perm, sdata, singular = _factor(data, *p.args)
    if singular:
        raise np.linalg.LinAlgError("matrix is singular (a local block has no pivot)")
    if p.child is not None:
        child = _factorize(sdata, p.child)
    else:
        g = p.interface_cols.size
        child = _DenseLU(sdata.reshape(g, g, order="F"))
    return CondensedFactorization(p, A, B, W, perm, child)


def factorize_condensed(M, plan_: CondensedPlan) -> CondensedFactorization:
    """Condensed LU of the csc matrix ``M`` on the pattern of ``plan_``; raises
    ``np.linalg.LinAlgError`` when a local block or the reduced system is exactly singular."""
    data = np.asarray(M.data, dtype=float)
    if not np.all(np.isfinite(data)):
        raise np.linalg.LinAlgError("matrix has non-finite entries")
    return _factorize(data, plan_)


def warm_up() -> None:
    """Load the compiled kernels (numba's one-time cost per process, ~0.3 s) on a tiny system, so
    that a timed run does not pay it at its first factorization (benchmarks call this in setup)."""
    M = np.array([[1.0, 2.0, 0.0, 1.0], [3.0, 1.0, 0.0, 1.0], [0.0, 0.0, 2.0, 1.0], [0.0, 1.0, 1.0, 1.0]])
    S = sp.csc_matrix(M)
    p = plan(S, BlockStructure([[0, 1], [2, 3]], [[0], [2]]))
    f = factorize_condensed(S, p)
    f.solve(np.ones(4))
    f.solve(np.ones(4), trans=True)
