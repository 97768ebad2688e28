"""Condensation of local blocks (core/condensed.py) against dense LAPACK and SuperLU.

Truths: numpy's dense ``solve`` and ``slogdet`` on random block-structured systems (collocation
chains with border rows and columns, nested two levels deep, and structures that do not chain);
SuperLU (``linalg.CONDENSATION = False``) on the real bordered systems of the Duffing orbit
and along whole continuation runs (the same points to rounding).  These systems are smaller than
``linalg.CONDENSE_MIN`` (below which ``factorize`` uses SuperLU), so the tests lower it to 0.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp

from hybridcont.core import linalg
from hybridcont.core.condensed import BlockStructure, CondensedFactorization, factorize_condensed, plan
from hybridcont.core.continuation import (ContinuationProblem, ContinuationSettings, Monitor, PseudoArclength,
                                          continuation)
from hybridcont.core.linalg import CONDENSE_MIN, augment, declare_blocks, factorize

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def _condense_every_size(monkeypatch):
    monkeypatch.setattr(linalg, "CONDENSE_MIN", 0)


def chain_system(rng, nb, n, ncol, kg, extra, periodic=True):
    """A collocation-like matrix: nb intervals of n ncol equations on [mesh k, n (ncol - 1) interior
    states, mesh k + 1] and ``extra`` border columns, then boundary rows and kg dense rows."""
    r, l = n * ncol, n * (ncol - 1)
    mesh, local = [], []
    c = 0
    for _ in range(nb):
        mesh.append(list(range(c, c + n)))
        local.append(list(range(c + n, c + n + l)))
        c += n + l
    mesh.append(list(range(c, c + n)))
    par = list(range(c + n, c + n + extra))
    m = c + n + extra
    M = np.zeros((m, m))
    for k in range(nb):
        cc = mesh[k] + local[k] + mesh[k + 1] + par
        M[np.ix_(range(k * r, (k + 1) * r), cc)] = rng.standard_normal((r, len(cc)))
    for j in range(nb * r, m):
        if j < m - kg:
            cc = (mesh[0] if periodic else []) + mesh[-1] + par
            M[j, cc] = rng.standard_normal(len(cc))
        else:
            M[j, :] = rng.standard_normal(m)
    rows = [list(range(k * r, (k + 1) * r)) for k in range(nb)]
    return M, BlockStructure(rows, local)


def check_against_dense(M, f, rng):
    b = rng.standard_normal(M.shape[0])
    B = rng.standard_normal((M.shape[0], 3))
    scale = np.linalg.norm(M, 1) * np.linalg.norm(np.linalg.inv(M), 1)  # condition number
    tol = 1e-14 * scale
    for trans in (False, True):
        A = M.T if trans else M
        x = f.solve(b, trans=trans)
        assert np.linalg.norm(x - np.linalg.solve(A, b)) <= tol * np.linalg.norm(x)
        X = f.solve(B, trans=trans)
        assert np.linalg.norm(X - np.linalg.solve(A, B)) <= tol * np.linalg.norm(X)
    sign, logdet = np.linalg.slogdet(M)
    assert f.sign == sign
    assert f.logabsdet == pytest.approx(logdet, rel=1e-10, abs=1e-9)


@pytest.mark.parametrize("seed", range(12))
def test_random_block_systems_against_dense_lapack(seed):
    rng = np.random.default_rng(seed)
    nb, n, ncol = int(rng.integers(2, 40)), int(rng.integers(1, 4)), int(rng.integers(2, 6))
    M, st = chain_system(rng, nb, n, ncol, kg=int(rng.integers(0, 3)), extra=int(rng.integers(1, 4)),
                         periodic=bool(seed % 2))
    p = plan(sp.csc_matrix(M), st)
    assert p is not None
    f = factorize_condensed(sp.csc_matrix(M), p)
    check_against_dense(M, f, rng)


def test_long_chain_is_condensed_twice_and_matches_superlu():
    rng = np.random.default_rng(7)
    M, st = chain_system(rng, 30, 3, 4, kg=1, extra=2)  # the size of the Duffing w run
    S = sp.csc_matrix(M)
    p = plan(S, st)
    assert p.interface_cols.size == 95 and p.child is not None and p.child.interface_cols.size == 50
    check_against_dense(M, factorize_condensed(S, p), rng)


def test_structure_that_does_not_hold_falls_back_to_superlu():
    rng = np.random.default_rng(3)
    M, st = chain_system(rng, 6, 2, 3, kg=1, extra=1)
    M[0, st.cols[1][0]] = 1.0  # a local unknown of block 1 in an equation of block 0
    S = sp.csc_matrix(M)
    assert plan(S, st) is None
    declare_blocks(S, st)
    f = factorize(S)
    assert not isinstance(f, CondensedFactorization)
    check_against_dense(M, f, rng)


def test_singular_local_block_raises():
    rng = np.random.default_rng(4)
    M, st = chain_system(rng, 5, 2, 3, kg=1, extra=1)
    M[:, st.cols[2][0]] = 0.0
    S = sp.csc_matrix(M)
    S.eliminate_zeros()
    with pytest.raises(np.linalg.LinAlgError):
        factorize_condensed(S, plan(S, st))


def test_declared_structure_travels_through_augment():
    rng = np.random.default_rng(5)
    M, st = chain_system(rng, 8, 2, 4, kg=0, extra=2)
    J = sp.csc_matrix(M[:-1])  # n x (n + 1): continuation's Jacobian, one free direction
    declare_blocks(J, st)
    A = augment(J, rng.standard_normal((1, J.shape[1])))
    f = factorize(A)
    assert isinstance(f, CondensedFactorization)
    check_against_dense(A.toarray(), f, rng)


def _blocks_problem(nb=12):
    """A plain algebraic problem with local unknowns: block k has the unknowns (y_k, z_k) and
    the equations y_k + 0.2 y_k^3 = 0.1 (1 + c_k) a, z_k = y_k + c_k a^3 (nonsingular local
    blocks), the global equation lam = a^2 - mean(z) couples them; lam(a) has two folds."""
    c = np.linspace(0.0, 1.0, nb)
    N = 2 * nb + 2  # [y_1, z_1, ..., y_nb, z_nb, a, lam]

    def residual(u):
        y, z, a, lam = u[0:2 * nb:2], u[1:2 * nb:2], u[-2], u[-1]
        r = np.empty(2 * nb + 1)
        r[0:2 * nb:2] = y + 0.2 * y ** 3 - 0.1 * (1 + c) * a
        r[1:2 * nb:2] = z - y - c * a ** 3
        r[-1] = lam - a * a + np.mean(z)
        return r

    def jacobian(u):
        y, a = u[0:2 * nb:2], u[-2]
        J = sp.lil_matrix((2 * nb + 1, N))
        for k in range(nb):
            J[2 * k, 2 * k] = 1.0 + 0.6 * y[k] ** 2
            J[2 * k, N - 2] = -0.1 * (1 + c[k])
            J[2 * k + 1, 2 * k + 1] = 1.0
            J[2 * k + 1, 2 * k] = -1.0
            J[2 * k + 1, N - 2] = -3 * c[k] * a * a
            J[-1, 2 * k + 1] = 1.0 / nb
        J[-1, N - 2] = -2 * a
        J[-1, N - 1] = 1.0
        return J.tocsc()

    return residual, jacobian, c, N


def test_continuation_core_with_a_declared_structure_traces_the_same_branch():
    """The core stays generic: an algebraic problem whose Jacobian declares its blocks
    (each (y_k, z_k) local to its two equations) gives the same branch and folds as SuperLU."""
    import hybridcont.core.newton as newton_mod
    from scipy.optimize import brentq

    nb = 12
    residual, jacobian, c, N = _blocks_problem(nb)
    st = BlockStructure([[2 * k, 2 * k + 1] for k in range(nb)], [[2 * k, 2 * k + 1] for k in range(nb)])

    def jac_declared(u):
        J = jacobian(u)
        declare_blocks(J, st)
        return J

    def start(a):
        y = np.array([brentq(lambda y: y + 0.2 * y ** 3 - 0.1 * (1 + ck) * a, -10, 10) for ck in c])
        z = y + c * a ** 3
        u = np.empty(N)
        u[0:2 * nb:2], u[1:2 * nb:2], u[-2], u[-1] = y, z, a, a * a - np.mean(z)
        return u

    branches = []
    calls = {"condensed": 0}
    orig = linalg.factorize

    def counting(M):
        f = orig(M)
        calls["condensed"] += isinstance(f, CondensedFactorization)
        return f

    for jac in (jac_declared, jacobian):
        prob = ContinuationProblem(residual=residual, jacobian=jac, monitors=[Monitor.component("lam", N - 1)])
        newton_mod.factorize = counting
        try:
            br = continuation(prob, PseudoArclength(), ContinuationSettings(ds=0.02, ds_max=0.1, max_steps=120,
                                                                            direction=-1), start(-0.5))
        finally:
            newton_mod.factorize = orig
        branches.append(br)
    a, b = branches
    assert calls["condensed"] > 80  # the declared run's Newton steps went through the condensation
    assert len(a.points) == len(b.points) > 20
    for p, q in zip(a.points, b.points):
        assert np.max(np.abs(p.u - q.u)) < 1e-11
    assert [s.label for s in a.special_points] == [s.label for s in b.special_points]
    folds = [s for s in a.special_points if s.label == "FP"]
    assert len(folds) == 2
    for s, t in zip(a.special_points, b.special_points):
        assert s.monitors["lam"] == pytest.approx(t.monitors["lam"], abs=1e-11)
    # the folds of lam(a) = a^2 - mean(y(a)) - mean(c) a^3 (y from its cubic): d lam / da = 0
    def dlam(a, h=1e-6):
        return (start(a + h)[-1] - start(a - h)[-1]) / (2 * h)

    truth = sorted(brentq(dlam, lo, hi) for lo, hi in ((0.0, 0.5), (0.8, 2.0)))
    assert sorted(float(s.u[-2]) for s in folds) == pytest.approx(truth, abs=1e-7)


@pytest.fixture(scope="module")
def duffing_F_runs():
    """The Duffing orbit continued in F from 0 to 2.5 (ntst 30), condensed and by SuperLU."""
    from hybridcont.model.problem import load_problem
    from hybridcont.orbits.bvp import HybridOrbitBVP, SegmentSpec, Signature
    from hybridcont.orbits.driver import OrbitSettings, continue_orbits

    P = load_problem(ROOT / "problems" / "duffing")
    pv = P.pvec(P.parameter_values("benchmark", {"w": 0.5, "F": 0.0}))
    OS = OrbitSettings(ntst=30, ncol=4, detect_pd=False, detect_ns=False)
    out = {}
    for flag in (True, False):
        linalg.CONDENSATION, linalg.CONDENSE_MIN = flag, 0
        try:
            bvp = HybridOrbitBVP(P.system, Signature([SegmentSpec("free", "phase")]), ntst=30, ncol=4,
                                 monitors=P.orbit_monitors)
            tau = bvp.colls[0].basis_times()
            Z = np.zeros((len(tau), 3))
            Z[:, 2] = -math.pi + 2 * math.pi * tau
            U0 = bvp.pack([(Z, 4 * math.pi)])
            mats = []
            import hybridcont.core.newton as newton_mod

            orig = newton_mod.factorize

            def spy(M):
                mats.append(M)
                return orig(M)

            newton_mod.factorize = spy
            try:
                br = continue_orbits(P, pv, (bvp, U0), parameter="F", orbit_settings=OS, bounds=(0.0, 2.5),
                                     settings=ContinuationSettings(ds=0.1, ds_max=0.5, max_steps=100))
            finally:
                newton_mod.factorize = orig
            out[flag] = (br, mats)
        finally:
            linalg.CONDENSATION, linalg.CONDENSE_MIN = True, CONDENSE_MIN
    return out


def test_duffing_bordered_systems_condensed_match_superlu(duffing_F_runs):
    rng = np.random.default_rng(0)
    br, mats = duffing_F_runs[True]
    mats = [M for M in mats if linalg.block_structure(M) is not None]  # the continuation's systems
    assert len(mats) > 20
    for M in mats[::3]:
        p = linalg._condensation_plan(M)
        assert p is not None
        f = factorize_condensed(M, p)
        linalg.CONDENSATION = False
        try:
            g = factorize(M)
        finally:
            linalg.CONDENSATION = True
        assert not isinstance(g, CondensedFactorization)
        b = rng.standard_normal(M.shape[0])
        for trans in (False, True):
            x, y = f.solve(b, trans=trans), g.solve(b, trans=trans)
            assert np.max(np.abs(x - y)) <= 1e-11 * np.max(np.abs(y))
        assert f.sign == g.sign
        assert f.logabsdet == pytest.approx(g.logabsdet, rel=1e-11)


def test_duffing_branch_condensed_equals_superlu_branch(duffing_F_runs):
    a, b = duffing_F_runs[True][0], duffing_F_runs[False][0]
    assert len(a.points) == len(b.points) > 10
    assert [s.label for s in a.special] == [s.label for s in b.special]
    for s, t in zip(a.special, b.special):
        assert s.param == pytest.approx(t.param, rel=1e-12)
    for p, q in zip(a.points, b.points):
        assert p.param == pytest.approx(q.param, rel=1e-12)


def test_below_condense_min_superlu_and_no_compiled_kernels(monkeypatch):
    """Below CONDENSE_MIN a declared structure is factorized by SuperLU (same solution), and a
    whole Duffing continuation (365 unknowns) runs without loading numba at all."""
    import subprocess
    import sys

    rng = np.random.default_rng(3)
    M, st = chain_system(rng, 8, 2, 4, kg=1, extra=2)
    S = sp.csc_matrix(M)
    declare_blocks(S, st)
    monkeypatch.setattr(linalg, "CONDENSE_MIN", M.shape[0] + 1)
    f = factorize(S)
    assert not isinstance(f, CondensedFactorization)
    check_against_dense(M, f, rng)
    monkeypatch.setattr(linalg, "CONDENSE_MIN", M.shape[0])
    assert isinstance(factorize(S), CondensedFactorization)
    code = (
        "import math, sys, numpy as np\n"
        "from hybridcont import load_problem\n"
        "from hybridcont.core.continuation import ContinuationSettings\n"
        "from hybridcont.orbits.bvp import HybridOrbitBVP, SegmentSpec, Signature\n"
        "from hybridcont.orbits.driver import OrbitSettings, continue_orbits\n"
        f"P = load_problem({str(ROOT / 'problems' / 'duffing')!r})\n"
        "pv = P.pvec(P.parameter_values('benchmark', {'w': 0.5, 'F': 0.0}))\n"
        "bvp = HybridOrbitBVP(P.system, Signature([SegmentSpec('free', 'phase')]), ntst=30, ncol=4,\n"
        "                     monitors=P.orbit_monitors)\n"
        "tau = bvp.colls[0].basis_times(); Z = np.zeros((len(tau), 3)); Z[:, 2] = -math.pi + 2 * math.pi * tau\n"
        "br = continue_orbits(P, pv, (bvp, bvp.pack([(Z, 4 * math.pi)])), parameter='F',\n"
        "                     orbit_settings=OrbitSettings(ntst=30, ncol=4), bounds=(0.0, 0.5),\n"
        "                     settings=ContinuationSettings(ds=0.05, ds_max=0.1, max_steps=30))\n"
        "print(len(br.points), 'numba' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert int(out[0]) > 3 and out[1] == "False", out
