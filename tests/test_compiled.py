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


def test_collocation_block_by_intervals_equals_the_whole_block_derivative():
    """The collocation block built from one mesh interval's Jacobian: the same residual, the same
    Jacobian pattern (rows, columns in nonzero order) and bit for bit the same nonzeros as CasADi's
    derivative of the whole block, on every mode of the capsule (affine) and of the impact
    oscillator (sinusoidal forcing), at random states, durations, parameters and meshes."""
    import casadi as ca
    from pathlib import Path

    from hybridcont import load_problem
    from hybridcont.orbits.bvp import _coll_cache
    from hybridcont.orbits.compiled import _collocation_block_by_intervals, _pattern

    root = Path(__file__).resolve().parents[1]
    rng = np.random.default_rng(5)
    checked = 0
    for folder in ("problems/capsule", "problems/impact_oscillator"):
        s = load_problem(root / folder).system
        for mode in s.mode_names:
            for ntst, ncol in ((10, 4), (6, 3)):
                c = _coll_cache(s, mode, s.rhs_function(mode), s.n, ntst, ncol, None)
                X, T = ca.SX.sym("X", c.nx), ca.SX.sym("T")
                p, h = ca.SX.sym("p", c.n_params), ca.SX.sym("h", c.ntst)
                r = c.residual(X, T, p, h=h)
                Jx, Jp = ca.jacobian(r, ca.vertcat(X, T)), ca.jacobian(r, p)
                whole = ca.Function("w", [X, T, p, h], [r, Jx.nz[:], Jp.nz[:]])
                blk = _collocation_block_by_intervals(c)
                for a, b in zip(_pattern(Jx) + _pattern(Jp), blk.jx + blk.jp):
                    assert np.array_equal(a, b)
                args = [rng.standard_normal(c.nx), rng.uniform(0.1, 3.0), rng.uniform(0.5, 2.0, c.n_params),
                        np.diff(np.sort(np.r_[0.0, rng.uniform(0.0, 1.0, c.ntst - 1), 1.0]))]
                for a, b in zip(whole(*args), blk.fj(*args)):
                    assert np.array_equal(np.array(a), np.array(b))
                checked += 1
    assert checked >= 2 * 18
