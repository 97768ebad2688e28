"""Pieces shared by the factorizations of :mod:`hybridcont.core.linalg` (SuperLU) and
:mod:`hybridcont.core.condensed` (block condensation): the determinant's sign and log from a
factorization's triangular factors, the sign of a permutation, csc matrices made on a fixed
pattern without scipy's index scans, and the block structure a matrix may declare (here, not in
condensed, so that declaring one does not load the compiled kernels)."""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

__all__ = ["Determinant", "perm_sign", "csc_template", "csc_on_pattern", "BlockStructure"]


class Determinant:
    """``sign``, ``logabsdet`` and ``singular`` of a factorized matrix from its ``_det_parts()``:
    (the diagonal of its triangular factors, the sign of its permutations)."""

    @property
    def sign(self) -> int:
        d, sign = self._det_parts()
        return int(sign * (-1 if np.count_nonzero(d < 0) % 2 else 1))

    @property
    def logabsdet(self) -> float:
        d, _ = self._det_parts()
        return float(np.sum(np.log(np.abs(d))))

    @property
    def singular(self) -> bool:
        d, _ = self._det_parts()
        return bool(np.any(d == 0))


def perm_sign(perm) -> int:
    """Sign of a permutation given as an index array: (-1)^(n - #cycles).

    Cycles are counted by labelling every element with the smallest index of
    its cycle (pointer doubling, O(n log n), vectorised).
    """
    perm = np.asarray(perm, dtype=np.int64)
    n = perm.size
    label = np.arange(n)
    jump = perm.copy()
    for _ in range(max(1, int(n).bit_length())):
        label = np.minimum(label, label[jump])
        jump = jump[jump]
    cycles = int(np.count_nonzero(label == np.arange(n)))
    return -1 if (n - cycles) % 2 else 1


def csc_template(indices, indptr, shape) -> sp.csc_matrix:
    """A csc matrix on the given index arrays with its pattern flags (sorted indices, canonical
    format) computed once: the template of :func:`csc_on_pattern`."""
    M = sp.csc_matrix(shape, dtype=float)
    M.data, M.indices, M.indptr = np.zeros(len(indices)), indices, indptr
    M.has_sorted_indices, M.has_canonical_format  # noqa: B018  (computed and kept by scipy)
    return M


def csc_on_pattern(template, data) -> sp.csc_matrix:
    """The csc matrix with ``template``'s index arrays and pattern flags and the values ``data``,
    without scipy's constructor and its index scans (on the small systems of continuation they
    cost more than the numerical work); the index arrays are shared, not copied."""
    M = object.__new__(type(template))
    M.__dict__.update(template.__dict__)
    M.data = data
    return M


class BlockStructure:
    """Local blocks of a matrix pattern: ``rows`` ``(nb, r)`` and ``cols`` ``(nb, l)`` integer
    arrays, ``l <= r``: block b's unknowns ``cols[b]`` occur only in its equations ``rows[b]``
    and in rows that belong to no block.  Matrices derived from the pattern by appending rows
    or columns at the end keep the structure (the new rows are global, the new columns interface)."""

    def __init__(self, rows, cols):
        rows = np.asarray(rows, dtype=np.int64)
        cols = np.asarray(cols, dtype=np.int64)
        if rows.ndim != 2 or cols.ndim != 2 or rows.shape[0] != cols.shape[0] or cols.shape[1] > rows.shape[1]:
            raise ValueError(f"block structure: rows {rows.shape} and cols {cols.shape} must be (nb, r) and "
                             "(nb, l) with l <= r")
        for name, a in (("rows", rows), ("cols", cols)):
            if a.size and len(np.unique(a)) != a.size:
                raise ValueError(f"block structure: {name} of the blocks overlap")
        self.rows = rows
        self.cols = cols
        self.plans = {}  # per pattern of a matrix with this structure: its plan (see linalg)

    @property
    def shape(self):
        return self.rows.shape[0], self.rows.shape[1], self.cols.shape[1]
