"""Floquet stability of hybrid periodic orbits.

The monodromy matrix is the product of segment transfer matrices with
saltation matrices at the events (as in COCO's ``hspo``):

    M = S_S Phi_S ... S_1 Phi_1,
    S_i = R_x + (f+ - R_x f-) h_x / (h_x f-),

``Phi_i`` the transfer matrix of segment ``i`` over its duration (the matrix
exponential ``exp(A T_i)`` for affine modes, the variational equation
integrated along the collocation solution otherwise), ``h`` the guard that
ends the segment, ``R`` the (composite) reset, ``f-`` / ``f+`` the vector
fields before and after.  When the next mode has equality constraints (the
capsule's sticking: ``vc = 0``), the projection onto them is part of ``R``:
the flow's state dimension drops while stuck, and multipliers 0 appear.

Multipliers are the eigenvalues of ``M`` on the periodic states (drift
coordinates excluded), with the trivial multiplier (eigenvector along the
vector field, present for autonomous and clock-forced systems) removed.
"""
from __future__ import annotations

import casadi as ca
import numpy as np
import scipy.linalg as sla

from ..core.linalg import factorize
from .bvp import HybridOrbitBVP
from .compiled import Buffered, cached_function
from .sequences import exit_chain, exit_index, projection_function

__all__ = ["monodromy", "floquet_multipliers", "saltation_matrix", "all_affine"]


def _fn(system, key, build):
    f = system._fun_cache.get(key)
    if f is None:
        f = build()
        system._fun_cache[key] = f
    return f


def _jac_fun(system, mode):
    return _fn(system, ("jac_rhs", mode), lambda: ca.Function(
        "jf", [system.z, system.p], [ca.jacobian(system.mode(mode).rhs, system.z)]))


def _composite_reset(system, sg, x, pvec, next_mode):
    """(x+, dx+/dx) of segment spec sg's exit (and via visits, and projection)."""
    chain = exit_chain(system, sg)
    J = np.eye(system.n)
    xc = np.asarray(x, float)
    for m, i in chain:
        ex = system.mode(m).exits[i]
        Rf = _fn(system, ("reset_jac", m, i), lambda m=m, i=i, ex=ex: ca.Function(
            "rj", [system.z, system.p],
            [ex.reset if ex.reset is not None else system.z,
             ca.jacobian(ex.reset if ex.reset is not None else system.z, system.z)]))
        xn, Jr = Rf(xc, pvec)
        J = np.array(Jr) @ J
        xc = np.array(xn).ravel()
    proj = projection_function(system, next_mode)
    if proj is not None:
        Pf = _fn(system, ("proj_jac", next_mode), lambda: ca.Function(
            "pj", [system.z, system.p], [proj(system.z, system.p), ca.jacobian(proj(system.z, system.p), system.z)]))
        xn, Jp = Pf(xc, pvec)
        J = np.array(Jp) @ J
        xc = np.array(xn).ravel()
    return xc, J


def saltation_matrix(system, sg, x_minus, pvec, next_mode):
    """Saltation matrix of the event ending segment spec ``sg`` at state ``x_minus``."""
    k = exit_index(system, sg.mode, sg.exit)
    gfun = _fn(system, ("guard_grad", sg.mode, k), lambda: ca.Function(
        "hg", [system.z, system.p], [ca.jacobian(system.mode(sg.mode).exits[k].expr, system.z)]))
    hx = np.array(gfun(x_minus, pvec)).ravel()
    fm = np.array(system.rhs_function(sg.mode)(x_minus, pvec)).ravel()
    xp, Rx = _composite_reset(system, sg, x_minus, pvec, next_mode)
    fp = np.array(system.rhs_function(next_mode)(xp, pvec)).ravel()
    return _saltation(Rx, fm, fp, hx)


def _saltation(Rx, fm, fp, hx):
    """S = R_x + (f+ - R_x f-) h_x / (h_x f-), unbounded (reported as such) at a grazing."""
    denom = float(hx @ fm)
    if abs(denom) < 1e-14 * (1 + np.linalg.norm(hx) * np.linalg.norm(fm)):
        # grazing: the saltation matrix is unbounded; report it as such
        return Rx + np.outer(fp - Rx @ fm, hx) * np.sign(denom or 1.0) * 1e14
    return Rx + np.outer(fp - Rx @ fm, hx) / denom


def _transfer(bvp: HybridOrbitBVP, T, pvec, i, data):
    """Transfer matrix of segment i: exp(A T) of an affine mode, else from the linearised
    collocation equations already assembled in the point's Jacobian (as COCO's coll): with
    dX = [dx0; dX_rest], R_x0 dx0 + R_rest dX_rest = 0, so dx(1) = -E_last R_rest^-1 R_x0 dx0.
    The collocation equations of mesh interval j involve only its own basis points, so R_rest is
    block bidiagonal and the elimination runs interval by interval (AUTO's condensation): the
    interval transfers dx_(j+1)/dx_j come from dense solves of the ntst square blocks, and their
    product is the segment's transfer (:func:`_interval_product`)."""
    system = bvp.system
    sg = bvp.signature[i]
    if system.is_affine(sg.mode):
        A = system.affine_numeric(sg.mode, pvec)[0]
        return sla.expm(A * T)
    n = system.n
    lay = _interval_layout(bvp, i)
    if lay is not None:
        take, flat, K, m = lay
        a = bvp.compiled.coll_slices[i][0]
        Phi, ok = _interval_product(np.asarray(data["jnz"], dtype=float), a, take, flat, K, m, n)
        if ok and np.all(np.isfinite(Phi)):
            return Phi
    J0, JR = bvp.compiled.collocation_jacobian(data["jnz"], i)
    sol = factorize(JR).solve(-J0.toarray())
    return sol[-n:, :]


def _interval_product(jnz, a, take, flat, K, m, n):
    """The product of the interval transfers of one segment: the K blocks ``(m, m + n)`` of its
    collocation Jacobian (columns: the interval's first basis point, then its other m points)
    gathered from the nonzeros ``jnz[a + take]``, each solved for its last point as a function of
    its first (all K in one batched LAPACK call), the transfers multiplied in order.  (Phi, False)
    if a block is singular.  numpy, not a compiled kernel: as fast at these block sizes, and
    nothing to compile on a first run."""
    blocks = np.zeros(K * m * (m + n))
    blocks[flat] = jnz[a + take]
    blocks = blocks.reshape(K, m, m + n)
    try:
        X = np.linalg.solve(blocks[:, :, n:], -blocks[:, :, :n])
    except np.linalg.LinAlgError:
        return np.eye(n), False
    Phi = X[0, m - n:, :]
    for k in range(1, K):
        Phi = X[k, m - n:, :] @ Phi
    return Phi, True


def _interval_layout(bvp, i):
    """Where segment i's collocation Jacobian nonzeros go in the ntst dense interval blocks
    ``(m, m + n)`` (m = ncol n equations of interval j in the columns of its ncol + 1 basis
    points): (nonzero positions, flat positions, ntst, m), once per collocation block; None if
    a nonzero lies outside its interval's block (then the sparse path is taken)."""
    a, b, block, nr, nc = bvp.compiled.coll_slices[i]
    c = bvp.colls[i]

    def build():
        n = bvp.system.n
        m, K = c.ncol * n, c.ntst
        r, col = block.jx
        take = np.flatnonzero(col < c.nx)  # not the duration's column
        j = r[take] // m
        lr, lc = r[take] - j * m, col[take] - j * m
        if nr != K * m or np.any(lc < 0) or np.any(lc >= m + n):
            return None
        return take, (j * m + lr) * (m + n) + lc, K, m

    return cached_function(bvp.system, ("floquet:intervals", id(block)), build)


def _affine_matrices(bvp):
    """(segments with an affine mode, p -> their matrices A stacked ``(k, n, n)``): one buffered
    CasADi call per point for all of them, the Function kept per mode sequence."""
    system = bvp.system
    modes = tuple(sg.mode for sg in bvp.signature)

    def build():
        affine = [i for i, m in enumerate(modes) if system.is_affine(m)]
        if not affine:
            return [], None
        n = system.n
        fs = {m: system.affine_function(m) for m in {modes[i] for i in affine}}
        # vec of a dense A is column-major: the transposes' vecs give row-major A
        out = ca.vertcat(*[ca.vec(fs[modes[i]](system.p)[0].T) for i in affine])
        f = Buffered(ca.Function("affine_A", [system.p], [out]))
        k = len(affine)
        return affine, lambda p: f(p)[0].reshape(k, n, n)

    return cached_function(system, ("floquet:affine_A", modes), build)


def all_affine(bvp):
    """True if every mode the orbit visits is affine (transfer matrices are matrix exponentials)."""
    return all(bvp.system.is_affine(m) for m in bvp.signature.modes)


def _point_data(bvp, U, pvec, data):
    """The compiled outputs the monodromy reads (the Jacobian's nonzeros if a segment is not affine)."""
    if data is None or (not all_affine(bvp) and "jnz" not in data):
        data = bvp.point_data(U, pvec) if all_affine(bvp) else bvp._full(U, pvec)
    return data


def monodromy(bvp: HybridOrbitBVP, U, pvec, data=None) -> np.ndarray:
    """Monodromy matrix (n x n) of the orbit U, starting at the start of segment 1, from the
    outputs of the compiled evaluation (``data``: the point's, evaluated if not given)."""
    system = bvp.system
    pvec = np.asarray(pvec, float)
    data = _point_data(bvp, U, pvec, data)
    M = np.eye(system.n)
    durations = bvp.durations(U)
    affine, A_of = _affine_matrices(bvp)
    if affine:  # the matrix exponentials of all affine segments in one (stacked) call
        exps = sla.expm(A_of(pvec) * durations[affine][:, None, None])
        exps = dict(zip(affine, exps))
    for i in range(bvp.S):
        Phi = exps[i] if i in affine else _transfer(bvp, durations[i], pvec, i, data)
        S = _saltation(*bvp.compiled.floquet_parts(data["floquet"], i))
        M = S @ Phi @ M
    return M


def floquet_multipliers(bvp: HybridOrbitBVP, U, pvec, *, return_trivial=False, data=None):
    """Non-trivial Floquet multipliers (sorted by decreasing modulus).

    The trivial multiplier is the eigenvalue whose eigenvector is best aligned
    with the vector field at the orbit's start; with ``return_trivial`` it is
    returned as well, as ``(multipliers, trivial)``."""
    system = bvp.system
    pvec = np.asarray(pvec, float)
    data = _point_data(bvp, U, pvec, data)
    M = monodromy(bvp, U, pvec, data)
    per = system.periodic_mask
    Mp = M[np.ix_(per, per)]
    w, V = np.linalg.eig(Mp)
    # the field after the closing event (the compiled f+ of the last segment) is the field at the
    # orbit's start in the periodic coordinates (a field does not depend on drift coordinates)
    f0 = bvp.compiled.floquet_parts(data["floquet"], bvp.S - 1)[2][per]
    f0 = f0 / (np.linalg.norm(f0) or 1.0)
    align = np.abs(np.conj(V).T @ f0) / np.maximum(np.linalg.norm(V, axis=0), 1e-300)
    # prefer eigenvalues near 1 among the well aligned ones
    score = align - 10.0 * np.minimum(np.abs(w - 1.0), 1.0)
    k = int(np.argmax(score))
    trivial = w[k]
    rest = np.delete(w, k)
    rest = rest[np.argsort(-np.abs(rest))]
    return (rest, trivial) if return_trivial else rest
