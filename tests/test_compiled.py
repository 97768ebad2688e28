"""Tests of hybridcont.orbits.compiled's assembly helpers against scipy.sparse."""
from __future__ import annotations

import numpy as np


def test_csc_layouts_of_one_pattern_share_their_sort_and_match_scipy():
    """CscLayout: the csc matrix from a nonzero vector equals scipy's coo -> csc of the same
    triplets (duplicate-free random pattern); a second layout of the same pattern reuses the
    first one's arrays, a different pattern does not."""
    import scipy.sparse as sps

    from hybridcont.orbits.compiled import CscLayout

    rng = np.random.default_rng(3)
    flat = rng.choice(40 * 30, size=200, replace=False)
    rows, cols = flat // 30, flat % 30
    vals = rng.standard_normal(200)
    a = CscLayout(rows, cols, (40, 30))
    ref = sps.coo_matrix((vals, (rows, cols)), shape=(40, 30)).toarray()
    assert np.array_equal(a.matrix(vals).toarray(), ref)
    b = CscLayout(rows.copy(), cols.copy(), (40, 30))
    assert b.order is a.order and b.indices is a.indices
    assert np.array_equal(b.matrix(vals).toarray(), ref)
    c = CscLayout(rows[:-1], cols[:-1], (40, 30))
    assert c.order is not a.order
    assert np.array_equal(c.matrix(vals[:-1]).toarray(),
                          sps.coo_matrix((vals[:-1], (rows[:-1], cols[:-1])), shape=(40, 30)).toarray())
