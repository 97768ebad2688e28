"""Bordered linear systems of minimally augmented conditions (folds, period doublings):
``[J b; c^T 0] [v; g] = [0; 1]`` with ``g = 0`` exactly where ``J`` is singular."""
from __future__ import annotations

import numpy as np

from .linalg import append_columns, augment, factorize

__all__ = ["initial_borders", "bordered_solve"]


def initial_borders(J):
    """Borders (b, c) of a minimally augmented condition: approximate left and right null
    vectors of J from one solve of J bordered with random vectors."""
    import scipy.sparse as sp_
    import scipy.sparse.linalg as spla

    n = J.shape[0]
    rng = np.random.default_rng(1)
    r1, r2 = rng.standard_normal(n), rng.standard_normal(n)
    lu0 = spla.splu(sp_.bmat([[J, sp_.csc_matrix(r1[:, None])], [sp_.csr_matrix(r2[None, :]), None]], format="csc"))
    e = np.zeros(n + 1)
    e[-1] = 1.0
    v0 = lu0.solve(e)[:n]
    w0 = lu0.solve(e, trans="T")[:n]
    return w0 / np.linalg.norm(w0), v0 / np.linalg.norm(v0)


def bordered_solve(J, b, c):
    """[J b; c^T 0] [v; g] = [0; 1] and the transposed system: (v, g, w); g = 0 exactly where
    J is singular, v and w its right and left null vectors there.  Sparse ``J`` (csc): the
    bordered matrices of one pattern share index arrays, so their factorizations reuse one
    column ordering (:func:`hybridcont.core.linalg.factorize`)."""
    import scipy.sparse as sp_

    n = J.shape[0]
    if sp_.issparse(J):
        J = J if sp_.isspmatrix_csc(J) else sp_.csc_matrix(J)
        M = augment(append_columns(J, b), np.append(c, 0.0)[None, :])
    else:
        M = np.block([[np.asarray(J, dtype=float), np.asarray(b, dtype=float)[:, None]],
                      [np.asarray(c, dtype=float)[None, :], np.zeros((1, 1))]])
    lu = factorize(M)
    e = np.zeros(n + 1)
    e[-1] = 1.0
    vg = lu.solve(e)
    wh = lu.solve(e, trans=True)
    return vg[:n], float(vg[n]), wh[:n]
