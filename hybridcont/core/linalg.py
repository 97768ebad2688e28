"""Sparse LU factorizations that reuse the analysis of a recurring sparsity pattern.

Continuation factorizes matrices of one pattern again and again (every Newton step and
tangent of a piece of branch).  :func:`factorize` chooses the column ordering once per pattern
(the given order, which for collocation problems is the chain of collocation blocks with the
border columns last, unless SuperLU's COLAMD fills clearly less) and gives later matrices of
the same pattern to SuperLU already ordered, so only the numeric factorization (with threshold
partial pivoting, ``diag_pivot_thresh=0.1``) is repeated.  SuperLU in block order measured
as fast as KLU (kvxopt, symbolic analysis reused) and MKL Pardiso (pypardiso, numeric phase
only) on the capsule's collocation systems, see the README.  :func:`augment` stacks dense rows under a sparse
matrix (the borders of continuation) with the index arrays of the result computed once per
pattern, so the augmented matrices share one pattern too.

A sparse matrix may carry a declared block structure (:func:`declare_blocks`: local unknowns
that only their block's equations read, as the interior collocation points of a mesh interval);
:func:`augment` and :func:`append_columns` pass it on, and :func:`factorize` then condenses the
blocks (:mod:`hybridcont.core.condensed`) instead of calling SuperLU.

A pattern is recognised by the identity of its index arrays (producers of recurring patterns
hand out the same ``indices``/``indptr`` arrays) and, failing that, by their content.
"""
from __future__ import annotations

import time
from collections import OrderedDict

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .sparse import Determinant, csc_on_pattern, csc_template, perm_sign

__all__ = ["Factorization", "factorize", "augment", "append_columns", "perm_sign", "csc_template", "csc_on_pattern",
           "declare_blocks", "block_structure", "LINALG_STATS", "PIVOT_THRESHOLD", "CONDENSE_MIN"]

#: cumulative time (s) and count of factorizations and solves, for benchmarks
#: (reset with ``LINALG_STATS.update(time=0.0, count=0)``)
LINALG_STATS = {"time": 0.0, "count": 0}

PIVOT_THRESHOLD = 0.1


class _PatternCache:
    """Small LRU of per-pattern data, keyed by the identity (then the content) of index arrays."""

    def __init__(self, size=64):
        self._items = OrderedDict()
        self.size = size

    def get(self, M, extra=()):
        key = (id(M.indptr), id(M.indices), M.shape, extra)
        hit = self._items.get(key)
        if hit is not None and hit[0] is M.indptr and hit[1] is M.indices:
            self._items.move_to_end(key)
            return hit[2]
        for k, (ip, ix, val) in self._items.items():  # same pattern in other arrays
            if k[2:] == (M.shape, extra) and np.array_equal(ip, M.indptr) and np.array_equal(ix, M.indices):
                break
        else:
            return None
        return self.put(M, val, extra)  # later matrices on these arrays are found by identity

    def put(self, M, value, extra=()):
        key = (id(M.indptr), id(M.indices), M.shape, extra)
        self._items[key] = (M.indptr, M.indices, value)
        if len(self._items) > self.size:
            self._items.popitem(last=False)
        return value


_ORDERINGS = _PatternCache()
_AUGMENTS = _PatternCache()
_COLUMNS = _PatternCache()


#: condense declared block structures (False: SuperLU for every sparse matrix, for comparisons)
CONDENSATION = True
#: ... of matrices with at least this many unknowns.  Below it SuperLU: condensation's compiled
#: kernels save ~0.3 ms per factorization at 365 unknowns (the Duffing orbit at ntst = 30), which
#: does not pay their per-process load (~0.3 s) in a run of ~1000 factorizations, nor their
#: first-run compile (~3 s); at 1000 unknowns a factorization saves ~0.7 ms
CONDENSE_MIN = 1000


def declare_blocks(J, structure) -> None:
    """Declare a block structure (:class:`hybridcont.core.sparse.BlockStructure`) of the
    sparse matrix ``J``: local unknowns that occur only in their block's equations and in rows of
    no block.  The declaration travels with ``J`` and with the matrices :func:`augment` and
    :func:`append_columns` derive from it (border rows and columns appended); a square one of
    them is factorized by condensing the blocks (:mod:`hybridcont.core.condensed`) where the
    structure holds and the reduced system is small enough, else by SuperLU."""
    J._hc_blocks = structure


def block_structure(J):
    """The block structure declared for ``J`` (or for the matrix it was derived from), or None."""
    return getattr(J, "_hc_blocks", None)


def _condensation_plan(M):
    """The condensation plan of square csc M (None: no declared structure, or it does not pay
    or hold: factorize by SuperLU).  Plans are kept per structure and pattern arrays."""
    structure = getattr(M, "_hc_blocks", None)
    if structure is None or not CONDENSATION or M.shape[0] < CONDENSE_MIN:
        return None
    key = (id(M.indptr), id(M.indices), M.shape)
    hit = structure.plans.get(key)
    if hit is None or hit[0] is not M.indptr or hit[1] is not M.indices:
        from .condensed import plan

        hit = structure.plans[key] = (M.indptr, M.indices, plan(M, structure))
    return hit[2]


class Factorization(Determinant):
    """LU factors of a square matrix: ``solve(b, trans=False)``, ``sign`` and ``logabsdet``
    of the determinant."""

    def __init__(self, lu, perm=None, dense=False):
        self._lu = lu
        self._perm = perm  # column permutation applied before SuperLU (None: none)
        self._dense = dense
        self._det = None

    def solve(self, b, trans=False):
        b = np.asarray(b, dtype=float)
        t0 = time.perf_counter()
        try:
            if self._dense:
                import scipy.linalg as sla

                return sla.lu_solve(self._lu, b, trans=1 if trans else 0, check_finite=False)
            if self._perm is None:
                return self._lu.solve(b, trans="T" if trans else "N")
            if trans:  # (A P)^T y = P^T b  <=>  A^T y = b
                return self._lu.solve(b[self._perm] if b.ndim == 1 else b[self._perm, :], trans="T")
            z = self._lu.solve(b)
            x = np.empty_like(z)
            x[self._perm] = z
            return x
        finally:
            LINALG_STATS["time"] += time.perf_counter() - t0

    def _det_parts(self):
        if self._det is None:
            self._det = self._compute_det_parts()
        return self._det

    def _compute_det_parts(self):
        if self._dense:
            lu, piv = self._lu
            d = np.diag(lu)
            sign = -1 if np.count_nonzero(piv != np.arange(piv.size)) % 2 else 1
        else:
            d = self._lu.U.diagonal()
            sign = perm_sign(self._lu.perm_r) * perm_sign(self._lu.perm_c)
            if self._perm is not None:
                sign *= perm_sign(self._perm)
        return d, sign


def factorize(M) -> Factorization:
    """LU of ``M`` (sparse: SuperLU with the column ordering of its pattern reused; dense:
    LAPACK).  Raises ``np.linalg.LinAlgError`` when ``M`` is exactly singular."""
    t0 = time.perf_counter()
    try:
        if not sp.issparse(M):
            import warnings

            import scipy.linalg as sla

            M = np.asarray(M, dtype=float)
            if not np.all(np.isfinite(M)):
                raise np.linalg.LinAlgError("matrix has non-finite entries")
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", sla.LinAlgWarning)
                f = Factorization(sla.lu_factor(M, check_finite=False), dense=True)
            if f.singular:
                raise np.linalg.LinAlgError("matrix is singular")
            return f
        M = M if sp.isspmatrix_csc(M) and M.dtype == float else sp.csc_matrix(M, dtype=float)
        cplan = _condensation_plan(M)
        if cplan is not None:
            from .condensed import factorize_condensed

            return factorize_condensed(M, cplan)
        order = _ORDERINGS.get(M)
        try:
            if order is None:
                kind, f, gather = _choose_ordering(M)
                _ORDERINGS.put(M, (kind, None, gather))
            elif order[0] == "natural":
                f = Factorization(spla.splu(M, permc_spec="NATURAL", diag_pivot_thresh=PIVOT_THRESHOLD))
            else:
                perm, gather, template = order[2]
                Mp = csc_on_pattern(template, M.data[gather])
                f = Factorization(spla.splu(Mp, permc_spec="NATURAL", diag_pivot_thresh=PIVOT_THRESHOLD), perm)
        except RuntimeError as exc:  # "Factor is exactly singular"
            raise np.linalg.LinAlgError(str(exc)) from exc
        return f
    finally:
        LINALG_STATS["time"] += time.perf_counter() - t0
        LINALG_STATS["count"] += 1


def _choose_ordering(M):
    """The column ordering of M's pattern, chosen once: the given order (for continuation of
    collocation problems the chain of collocation blocks, border columns last, which keeps the
    factors nearly block-banded) unless COLAMD's fills clearly less."""
    natural = spla.splu(M, permc_spec="NATURAL", diag_pivot_thresh=PIVOT_THRESHOLD)
    # no ordering fills less than nothing: L + U hold at least M's nonzeros and L's unit
    # diagonal, so where the given order is within 1.5 times that, COLAMD cannot beat the test
    if natural.L.nnz + natural.U.nnz <= 1.5 * (M.nnz + M.shape[0]):
        return ("natural", Factorization(natural), None)
    colamd = spla.splu(M, diag_pivot_thresh=PIVOT_THRESHOLD)
    if natural.L.nnz + natural.U.nnz <= 1.5 * (colamd.L.nnz + colamd.U.nnz):
        return ("natural", Factorization(natural), None)
    perm = np.asarray(colamd.perm_c, dtype=np.int64)
    return ("colamd", Factorization(colamd), _column_gather(M, perm))


def _column_gather(M, perm):
    """(perm, data gather index, csc template) of M[:, perm] for M's pattern."""
    counts = np.diff(M.indptr)[perm]
    indptr = np.concatenate([[0], np.cumsum(counts)]).astype(M.indptr.dtype)
    starts = M.indptr[perm]
    gather = np.repeat(starts - indptr[:-1], counts) + np.arange(indptr[-1])
    return perm, gather, csc_template(M.indices[gather], indptr, M.shape)


def augment(J, rows):
    """``[J; rows]`` as csc (``J`` sparse ``(n, N)``, ``rows`` dense ``(k, N)``), the index
    arrays of the result computed once per pattern of ``J`` and ``k``."""
    rows = np.atleast_2d(np.asarray(rows, dtype=float))
    k = rows.shape[0]
    if not sp.isspmatrix_csc(J) or not J.has_sorted_indices:
        return sp.vstack([sp.csr_matrix(J), sp.csr_matrix(rows)], format="csc")
    lay = _AUGMENTS.get(J, (k,))
    if lay is None:
        n, N = J.shape
        counts = np.diff(J.indptr) + k
        indptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        pos_J = np.repeat(indptr[:-1] - J.indptr[:-1], np.diff(J.indptr)) + np.arange(J.indptr[-1])
        pos_R = (indptr[1:, None] - k + np.arange(k)[None, :]).ravel()  # column-major: (N, k)
        indices = np.empty(indptr[-1], dtype=np.int64)
        indices[pos_J] = J.indices
        indices[pos_R] = np.tile(n + np.arange(k), N)
        idx_dtype = np.int32 if indptr[-1] < 2 ** 31 - 1 else np.int64
        template = csc_template(indices.astype(idx_dtype), indptr.astype(idx_dtype), (n + k, N))
        lay = _AUGMENTS.put(J, (template, pos_J, pos_R), (k,))
    template, pos_J, pos_R = lay
    data = np.empty(len(template.indices))
    data[pos_J] = J.data
    data[pos_R] = rows.T.ravel()
    M = csc_on_pattern(template, data)
    M._hc_blocks = getattr(J, "_hc_blocks", None)  # the appended rows are global rows of the same blocks
    return M


def append_columns(J, cols):
    """``[J, cols]`` as csc (``J`` sparse ``(n, N)``, ``cols`` dense ``(n, k)`` or ``(n,)``), the
    index arrays of the result computed once per pattern of ``J`` and ``k`` (so that
    :func:`augment` and :func:`factorize` recognise the bordered matrices as one pattern)."""
    cols = np.asarray(cols, dtype=float)
    cols = cols[:, None] if cols.ndim == 1 else cols
    k = cols.shape[1]
    if not sp.isspmatrix_csc(J) or not J.has_sorted_indices:
        return sp.hstack([sp.csc_matrix(J), sp.csc_matrix(cols)], format="csc")
    n, N = J.shape
    lay = _COLUMNS.get(J, (k,))
    if lay is None:
        nnz = J.indptr[-1]
        indptr = np.concatenate([J.indptr[:N + 1], nnz + n * np.arange(1, k + 1)])
        indices = np.concatenate([J.indices[:nnz], np.tile(np.arange(n), k)])
        idx_dtype = np.int32 if indptr[-1] < 2 ** 31 - 1 else np.int64
        lay = _COLUMNS.put(J, (indices.astype(idx_dtype), indptr.astype(idx_dtype)), (k,))
    indices, indptr = lay
    M = sp.csc_matrix((n, N + k), dtype=float)
    M.data, M.indices, M.indptr = np.concatenate([J.data[:J.indptr[-1]], cols.T.ravel()]), indices, indptr
    M._hc_blocks = getattr(J, "_hc_blocks", None)  # the appended columns are interface unknowns
    return M
