"""Gauss-Legendre orthogonal collocation of ODE segments in CasADi.

This module discretises one *segment* of a trajectory, i.e. a solution of an
autonomous ODE ``dx/dt = f(x, p)`` on ``t in [0, T]`` with unknown (or fixed)
duration ``T``.  A periodic-orbit BVP of a hybrid system chains several such
segments (one per mode, each with its own ``f_i`` and ``T_i``) and adds
boundary conditions; this module supplies the per-segment pieces, all as
CasADi expressions, so that the assembled BVP has an exact sparse Jacobian.

Time scaling
------------
Time is rescaled per segment to ``tau = t / T in [0, 1]``, so the ODE reads

    dx/dtau = T f(x, p).

Mesh and basis (AUTO / COCO convention)
---------------------------------------
``[0, 1]`` is split by a mesh ``0 = tau_0 < tau_1 < ... < tau_N = 1`` into
``N = ntst`` intervals of lengths ``h_j = tau_{j+1} - tau_j`` (non-uniform
meshes are allowed).  On each interval the solution is a polynomial of degree
``m = ncol``, represented by its values at ``m + 1`` *equispaced basis points*
``tau_j + h_j * s_i``, ``s_i = i / m`` (``i = 0..m``), which include both
interval ends.  Neighbouring intervals share their common end point, so
**continuity is built into the variable layout**: a segment has
``npts = ntst * ncol + 1`` basis points ("mesh values") and there are no
explicit continuity equations.

Variable layout
---------------
The states are stored *point-major*: the flat state vector is
``X = [x(b_0); x(b_1); ...; x(b_{npts-1})]`` with ``x(b_k)`` in ``R^n``
(length ``nx = n * npts``).  In numpy this is ``Xarr.ravel()`` of an
``(npts, n)`` array; in CasADi it is ``reshape(X, n, npts)`` (column ``k`` is
point ``k``).  The unknowns of one segment are ``[X; T]``
(``n_unknowns = nx + 1``); :meth:`SegmentCollocation.pack` and
:meth:`SegmentCollocation.unpack` convert between this flat vector and
``((npts, n) array, T)``.

Collocation equations
---------------------
With ``z_k`` (``k = 1..m``) the Gauss-Legendre points on ``[0, 1]``, the
equations of interval ``j`` are the ODE defects at its collocation points

    (1 / h_j) * sum_i l_i'(z_k) x_{j,i}  -  T f( sum_i l_i(z_k) x_{j,i}, p ) = 0,

where ``l_i`` is the Lagrange basis of the points ``s_i``.  They are built
once as the CasADi Function :attr:`SegmentCollocation.interval_function`
``(xb[n x (m+1)], T, p, h) -> defect[n x m]`` and ``map``-ped over the
intervals (:attr:`SegmentCollocation.mapped_function`); the interval length
``h`` is an input, so the mesh can change without rebuilding anything.  The
residual has ``n_equations = n * ntst * ncol`` entries ordered interval-major,
then collocation point, then component.  Each segment therefore leaves
``n + 1`` degrees of freedom (``n`` for the initial state and one for ``T``)
to be fixed by boundary/phase conditions.

Accuracy: at mesh points the error is ``O(h^(2m))`` (superconvergence of
Gauss collocation); uniformly it is ``O(h^(m+1))``.

Public API
----------
* :func:`gauss_legendre`, :func:`basis_nodes`, :func:`lagrange_matrix`,
  :func:`collocation_scheme` (-> :class:`CollocationScheme`) -- nodes, weights,
  basis and derivative matrices on the reference interval.
* :func:`uniform_mesh`
* :class:`SegmentCollocation` -- sizes, symbolic :meth:`~SegmentCollocation.residual`,
  :meth:`~SegmentCollocation.x_start` / :meth:`~SegmentCollocation.x_end`,
  :meth:`~SegmentCollocation.integral`, :meth:`~SegmentCollocation.phase_integral`,
  numeric :meth:`~SegmentCollocation.evaluate`,
  :meth:`~SegmentCollocation.initial_guess`, mesh adaptation
  (:meth:`~SegmentCollocation.error_indicators`,
  :meth:`~SegmentCollocation.adapted_mesh`, :meth:`~SegmentCollocation.remesh`,
  :meth:`~SegmentCollocation.with_mesh`, :meth:`~SegmentCollocation.adapt`).
* :func:`casadi_to_csc`, :class:`SparseResidual` -- CasADi sparse matrices /
  residual-Jacobian pairs as ``scipy.sparse.csc_matrix`` for
  :func:`hybridcont.core.newton.newton`.
* :func:`solve_segment_bvp` (-> :class:`SegmentBVPResult`) -- a small
  single-segment BVP solver (periodic orbits, initial value problems, ...).

Mesh adaptation
---------------
As in AUTO, the local error of interval ``j`` is estimated from the
``(m+1)``-th derivative of the solution, obtained from the jumps of the
(piecewise constant) ``m``-th derivative of the collocation polynomial
between neighbouring intervals: ``w_j ~ |x^(m+1)|`` and
``e_j = h_j^(m+1) * |w_j|``.  The new mesh equidistributes
``integral |w|^(1/(m+1)) dtau`` so that all ``e_j`` become (roughly) equal;
the solution is then re-interpolated onto the new mesh.
"""
from __future__ import annotations

import inspect
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Callable, Sequence

import casadi as ca
import numpy as np
import numpy.polynomial.polynomial as npoly
import scipy.sparse as sp

from ..core.newton import NewtonResult, newton
from ..errors import ConvergenceError, InputError

__all__ = [
    "CollocationScheme",
    "gauss_legendre",
    "basis_nodes",
    "lagrange_coefficients",
    "lagrange_matrix",
    "collocation_scheme",
    "uniform_mesh",
    "SegmentCollocation",
    "casadi_to_csc",
    "SparseResidual",
    "SegmentBVPResult",
    "solve_segment_bvp",
]

MAX_NCOL = 10


# ---------------------------------------------------------------------------
# Reference-interval nodes and bases
# ---------------------------------------------------------------------------
def _check_ncol(ncol) -> int:
    if not isinstance(ncol, (int, np.integer)) or isinstance(ncol, bool) or not 1 <= ncol <= MAX_NCOL:
        raise InputError(f"ncol must be an integer in 1..{MAX_NCOL}, got {ncol!r}; use e.g. ncol=4")
    return int(ncol)


def gauss_legendre(ncol: int) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Legendre points and weights on ``[0, 1]``.

    Returns ``(z, w)`` with ``ncol`` increasing points ``z`` in ``(0, 1)`` and
    positive weights ``w`` summing to 1; the rule is exact for polynomials of
    degree ``2 * ncol - 1``.
    """
    ncol = _check_ncol(ncol)
    x, w = np.polynomial.legendre.leggauss(ncol)
    return 0.5 * (x + 1.0), 0.5 * w


def basis_nodes(ncol: int) -> np.ndarray:
    """The ``ncol + 1`` equispaced basis points ``s_i = i / ncol`` on ``[0, 1]``."""
    ncol = _check_ncol(ncol)
    return np.linspace(0.0, 1.0, ncol + 1)


def lagrange_coefficients(nodes, derivative: int = 0) -> np.ndarray:
    """Monomial coefficients ``C[:, i]`` (lowest degree first) of the Lagrange polynomials of
    ``nodes`` (or of their ``derivative``-th derivatives); computed once per node set."""
    return _basis_coefficients(tuple(float(x) for x in np.asarray(nodes, dtype=float).ravel()), int(derivative))


@lru_cache(maxsize=128)
def _basis_coefficients(nodes: tuple, derivative: int) -> np.ndarray:
    nodes = np.asarray(nodes, dtype=float)
    k = nodes.size
    C = np.empty((k, k))
    for i in range(k):
        others = np.delete(nodes, i)
        c = npoly.polyfromroots(others) if others.size else np.ones(1)
        C[:, i] = c / np.prod(nodes[i] - others)
    if derivative:
        C = npoly.polyder(C, derivative, axis=0) if derivative < C.shape[0] else np.zeros((1, C.shape[1]))
    C.setflags(write=False)
    return C


def lagrange_matrix(nodes, points, *, derivative: int = 0) -> np.ndarray:
    """Matrix ``B[k, i] = l_i^(d)(points[k])`` of the Lagrange basis of ``nodes``.

    ``derivative`` is the order ``d`` of the derivative (0 = values).  So the
    interpolant of values ``y`` at ``nodes`` has ``d``-th derivative ``B @ y``
    at ``points``.  The basis coefficients are computed once per node set.
    """
    if derivative < 0:
        raise InputError(f"derivative order must be >= 0, got {derivative}")
    C = lagrange_coefficients(nodes, derivative)
    pts = np.atleast_1d(np.asarray(points, dtype=float))
    return npoly.polyval(pts, C, tensor=True).T.reshape(pts.size, C.shape[1])


@dataclass(frozen=True)
class CollocationScheme:
    """Reference-interval data of Gauss collocation with ``ncol`` points.

    Attributes
    ----------
    ncol : number of collocation points ``m`` (polynomial degree ``m``).
    nodes : ``(m+1,)`` equispaced basis points on ``[0, 1]`` (both ends included).
    z, w : ``(m,)`` Gauss-Legendre points and weights on ``[0, 1]``.
    L : ``(m, m+1)`` basis values at the collocation points, ``L[k, i] = l_i(z_k)``.
    D : ``(m, m+1)`` basis derivatives at the collocation points, ``D[k, i] = l_i'(z_k)``.
    Dm : ``(m+1,)`` coefficients of the (constant) ``m``-th derivative, ``l_i^(m)``.
    """

    ncol: int
    nodes: np.ndarray
    z: np.ndarray
    w: np.ndarray
    L: np.ndarray
    D: np.ndarray
    Dm: np.ndarray


@lru_cache(maxsize=None)
def collocation_scheme(ncol: int) -> CollocationScheme:
    """Nodes, weights and basis matrices of ``ncol``-point Gauss collocation (cached)."""
    ncol = _check_ncol(ncol)
    nodes = basis_nodes(ncol)
    z, w = gauss_legendre(ncol)
    L = lagrange_matrix(nodes, z)
    D = lagrange_matrix(nodes, z, derivative=1)
    Dm = lagrange_matrix(nodes, [0.5], derivative=ncol)[0]
    for a in (nodes, z, w, L, D, Dm):
        a.setflags(write=False)
    return CollocationScheme(ncol, nodes, z, w, L, D, Dm)


def uniform_mesh(ntst: int) -> np.ndarray:
    """Uniform mesh ``linspace(0, 1, ntst + 1)``."""
    return np.linspace(0.0, 1.0, int(ntst) + 1)


def _check_mesh(mesh, ntst: int) -> np.ndarray:
    mesh = np.array(mesh, dtype=float).ravel()
    if mesh.size != ntst + 1:
        raise InputError(f"mesh must have ntst+1 = {ntst + 1} points, got {mesh.size}")
    if not np.all(np.isfinite(mesh)) or mesh[0] != 0.0 or mesh[-1] != 1.0 or np.any(np.diff(mesh) <= 0):
        raise InputError("mesh must be strictly increasing from 0 to 1; normalise it with (t - t[0]) / (t[-1] - t[0])")
    mesh.setflags(write=False)
    return mesh


# ---------------------------------------------------------------------------
# Sparse conversions
# ---------------------------------------------------------------------------
def casadi_to_csc(M, sparsity: ca.Sparsity | None = None) -> sp.csc_matrix:
    """Convert a CasADi sparse matrix (``DM``) to ``scipy.sparse.csc_matrix``.

    Uses the compressed-column storage of the sparsity pattern directly
    (``Sparsity.get_ccs``) and the nonzeros, so no dense intermediate is formed.
    Structural zeros of the CasADi pattern are kept as explicit entries.
    ``sparsity`` may be given to reuse a known pattern (then ``M`` may also be
    the plain vector of nonzeros).
    """
    if sparsity is None:
        if not isinstance(M, ca.DM):
            M = ca.DM(M)
        sparsity = M.sparsity()
        data = np.asarray(M.nonzeros(), dtype=float)
    else:
        data = np.asarray(M.nonzeros() if isinstance(M, ca.DM) else M, dtype=float).ravel()
    colind, row = sparsity.get_ccs()
    return sp.csc_matrix(
        (data, np.asarray(row, dtype=np.int64), np.asarray(colind, dtype=np.int64)),
        shape=(sparsity.size1(), sparsity.size2()),
    )


class SparseResidual:
    """Numeric residual and exact sparse Jacobian of a CasADi expression.

    ``SparseResidual(expr, unknowns, parameters=None)`` compiles
    ``(unknowns, parameters) -> (expr, d expr / d unknowns)`` into one CasADi
    Function.  :meth:`residual` returns a 1-D numpy array and :meth:`jacobian`
    a ``scipy.sparse.csc_matrix`` (the pattern is computed once).  The pair
    ``(self.residual, self.jacobian)`` can be handed to
    :func:`hybridcont.core.newton.newton` (with the parameters bound).
    """

    def __init__(self, expr, unknowns, parameters=None, *, name: str = "residual"):
        expr = ca.vec(expr)
        unknowns = ca.vec(unknowns)
        self._has_par = parameters is not None
        ins = [unknowns] + ([ca.vec(parameters)] if self._has_par else [])
        names = ["u"] + (["q"] if self._has_par else [])
        self.function = ca.Function(name, ins, [expr], names, ["r"])
        self.jacobian_function = ca.Function(name + "_jac", ins, [ca.jacobian(expr, unknowns)], names, ["J"])
        self._jsp = self.jacobian_function.sparsity_out(0)
        self.shape = (self._jsp.size1(), self._jsp.size2())

    def _args(self, u, q):
        args = [ca.DM(np.asarray(u, dtype=float).ravel())]
        if self._has_par:
            args.append(ca.DM(np.asarray(q, dtype=float).ravel()))
        return args

    def residual(self, u, q=None) -> np.ndarray:
        return np.asarray(self.function(*self._args(u, q))).ravel()

    def jacobian(self, u, q=None) -> sp.csc_matrix:
        return casadi_to_csc(self.jacobian_function(*self._args(u, q)), self._jsp)


# ---------------------------------------------------------------------------
# Segment collocation
# ---------------------------------------------------------------------------
def _n_params(f: ca.Function) -> int:
    return f.nnz_in(1) if f.n_in() >= 2 else 0


def _build_interval_function(f: ca.Function, n: int, npar: int, ncol: int) -> ca.Function:
    sch = collocation_scheme(ncol)
    Sym = ca.SX if f.is_a("SXFunction") else ca.MX
    xb = Sym.sym("xb", n, ncol + 1)
    T = Sym.sym("T")
    p = Sym.sym("p", npar)
    h = Sym.sym("h")
    xc = ca.mtimes(xb, ca.DM(sch.L.T))  # n x m, states at collocation points
    dxc = ca.mtimes(xb, ca.DM(sch.D.T)) / h  # n x m, d/dtau at collocation points
    fm = f.map(ncol)
    fargs = [xc, p] if f.n_in() >= 2 else [xc]
    fc = fm(*fargs)
    if isinstance(fc, (list, tuple)):
        fc = fc[0]
    defect = dxc - T * fc
    return ca.Function("coll_interval", [xb, T, p, h], [defect], ["xb", "T", "p", "h"], ["defect"])


class SegmentCollocation:
    """Gauss-Legendre collocation of one ODE segment ``dx/dtau = T f(x, p)``.

    Parameters
    ----------
    f : casadi.Function
        Vector field ``(x[n], p[np]) -> xdot[n]`` (a Function of ``x`` only is
        accepted for parameter-free fields; then ``p`` is ignored).
    n : int
        State dimension.
    ntst : int (keyword)
        Number of mesh intervals.
    ncol : int (keyword)
        Number of Gauss collocation points per interval (1..10; 4 is usual).
    mesh : array (keyword, optional)
        ``ntst + 1`` strictly increasing points from 0 to 1 (default uniform).

    See the module docstring for the variable layout and the equations.
    Instances are immutable: mesh changes return a new object
    (:meth:`with_mesh`, :meth:`adapt`) that shares the interval Function.
    """

    def __init__(self, f: ca.Function, n: int, *, ntst: int, ncol: int, mesh=None,
                 _interval_function: ca.Function | None = None, _mapped: ca.Function | None = None):
        if not isinstance(f, ca.Function):
            raise InputError("f must be a casadi.Function (x[n], p[np]) -> xdot[n]")
        if not isinstance(n, (int, np.integer)) or n < 1:
            raise InputError(f"state dimension n must be a positive integer, got {n!r}")
        if not isinstance(ntst, (int, np.integer)) or isinstance(ntst, bool) or ntst < 1:
            raise InputError(f"ntst must be a positive integer, got {ntst!r}")
        if f.n_in() not in (1, 2) or f.n_out() < 1:
            raise InputError(f"f must have inputs (x, p) and output xdot; it has {f.n_in()} inputs and {f.n_out()} outputs")
        if f.size_in(0) != (n, 1) or f.size_out(0) != (n, 1):
            raise InputError(f"f must map a column x[{n}] to xdot[{n}]; got x{f.size_in(0)} -> xdot{f.size_out(0)}")
        self.f = f
        self.n = int(n)
        self.ntst = int(ntst)
        self.ncol = _check_ncol(ncol)
        self.n_params = _n_params(f)
        self.scheme = collocation_scheme(self.ncol)
        self.npts = self.ntst * self.ncol + 1
        self.nx = self.n * self.npts
        self.n_unknowns = self.nx + 1
        self.n_equations = self.n * self.ntst * self.ncol
        self._mesh = _check_mesh(uniform_mesh(self.ntst) if mesh is None else mesh, self.ntst)
        self._h = np.diff(self._mesh)
        self._h.setflags(write=False)
        if _interval_function is None:
            _interval_function = _build_interval_function(f, self.n, self.n_params, self.ncol)
        self.interval_function: ca.Function = _interval_function
        self.mapped_function: ca.Function = _mapped if _mapped is not None else _interval_function.map(self.ntst)
        m = self.ncol
        self._block_index = (np.arange(self.ntst)[:, None] * m + np.arange(m + 1)[None, :]).ravel()
        self._colloc_cache = None

    # ----------------------------------------------------------------- mesh
    @property
    def mesh(self) -> np.ndarray:
        """Mesh points ``tau_0 = 0 < ... < tau_ntst = 1`` (read-only array)."""
        return self._mesh

    @property
    def h(self) -> np.ndarray:
        """Interval lengths ``diff(mesh)``."""
        return self._h

    def __repr__(self) -> str:
        return (f"SegmentCollocation(n={self.n}, ntst={self.ntst}, ncol={self.ncol}, "
                f"n_unknowns={self.n_unknowns}, n_equations={self.n_equations})")

    def basis_times(self, mesh=None) -> np.ndarray:
        """Rescaled times ``tau`` of the ``npts`` basis points (for ``mesh``, default own)."""
        mesh = self._mesh if mesh is None else np.asarray(mesh, dtype=float)
        h = np.diff(mesh)
        t = (mesh[:-1, None] + h[:, None] * self.scheme.nodes[None, :-1]).ravel()
        return np.append(t, mesh[-1])

    def collocation_times(self) -> np.ndarray:
        """Rescaled times of the ``ntst * ncol`` collocation points."""
        return (self._mesh[:-1, None] + self._h[:, None] * self.scheme.z[None, :]).ravel()

    def quadrature_weights(self) -> np.ndarray:
        """Gauss weights ``h_j w_k`` of the collocation points (sum 1); exact to degree ``2 ncol - 1``."""
        return (self._h[:, None] * self.scheme.w[None, :]).ravel()

    def _colloc_matrices(self):
        """Sparse ``(ntst*ncol, npts)`` matrices: values and d/dtau at collocation points."""
        if self._colloc_cache is None:
            m, N = self.ncol, self.ntst
            rows = (np.arange(N)[:, None, None] * m + np.arange(m)[None, :, None]) * np.ones((1, 1, m + 1))
            cols = (np.arange(N)[:, None, None] * m + np.arange(m + 1)[None, None, :]) * np.ones((1, m, 1))
            Lv = np.broadcast_to(self.scheme.L[None], (N, m, m + 1))
            Dv = self.scheme.D[None] / self._h[:, None, None]
            shape = (N * m, self.npts)
            C = sp.csr_matrix((Lv.ravel(), (rows.ravel(), cols.ravel())), shape=shape)
            Dc = sp.csr_matrix((Dv.ravel(), (rows.ravel(), cols.ravel())), shape=shape)
            self._colloc_cache = (C, Dc)
        return self._colloc_cache

    # --------------------------------------------------------------- layout
    def pack(self, X, T=None) -> np.ndarray:
        """Flat vector ``[vec(X); T]`` from an ``(npts, n)`` array (``T`` omitted if None)."""
        X = np.asarray(X, dtype=float)
        if X.ndim == 1 and self.n == 1:
            X = X[:, None]
        if X.shape != (self.npts, self.n):
            raise InputError(f"states must be an array of shape (npts, n) = {(self.npts, self.n)}, got {X.shape}")
        u = X.ravel()
        return u.copy() if T is None else np.append(u, float(T))

    def unpack(self, u) -> tuple[np.ndarray, float | None]:
        """Inverse of :meth:`pack`: ``(X (npts, n), T)``; ``T`` is None for a states-only vector."""
        u = np.asarray(u, dtype=float).ravel()
        if u.size == self.nx:
            return u.reshape(self.npts, self.n).copy(), None
        if u.size == self.nx + 1:
            return u[:-1].reshape(self.npts, self.n).copy(), float(u[-1])
        raise InputError(f"segment vector must have length nx = {self.nx} or nx + 1 = {self.nx + 1}, got {u.size}")

    def _as_matrix(self, X):
        """Symbolic/numeric states as an ``n x npts`` CasADi matrix (column = basis point)."""
        if isinstance(X, np.ndarray):
            X = np.asarray(X, dtype=float)
            if X.shape == (self.npts, self.n):
                return ca.DM(X.T)
            X = ca.DM(X.ravel())
        elif not isinstance(X, (ca.MX, ca.SX, ca.DM)):
            X = ca.DM(np.asarray(X, dtype=float).ravel())
        if X.shape == (self.n, self.npts):
            return X
        if X.numel() == self.nx and (X.size1() == 1 or X.size2() == 1):
            return ca.reshape(ca.vec(X), self.n, self.npts)
        raise InputError(f"states must be a vector of length {self.nx} or an {self.n} x {self.npts} matrix, got {X.shape}")

    def x_start(self, X):
        """State at ``tau = 0`` (``n x 1``) of the flat (or ``n x npts``) states ``X``."""
        return self._as_matrix(X)[:, 0]

    def x_end(self, X):
        """State at ``tau = 1`` (``n x 1``)."""
        return self._as_matrix(X)[:, self.npts - 1]

    # ------------------------------------------------------------ equations
    def residual(self, X, T, p=None, *, h=None):
        """Collocation defects (column of length :attr:`n_equations`).

        ``X`` is the flat state vector (length ``nx``) or an ``n x npts``
        matrix, ``T`` the duration, ``p`` the parameters (MX/SX/DM/numbers).
        ``h`` are the interval lengths (``1 x ntst``; default: this mesh as a
        constant; pass a symbol to make the mesh an input of the caller's
        Function).  One call of :attr:`mapped_function` is emitted.
        """
        Xm = self._as_matrix(X)
        XB = Xm[:, self._block_index.tolist()]
        if p is None:
            if self.n_params:
                raise InputError(f"the vector field has {self.n_params} parameters; pass p")
            p = ca.DM.zeros(0, 1)
        hrow = ca.DM(self._h).T if h is None else ca.reshape(h, 1, self.ntst)
        R = self.mapped_function(XB, T, p, hrow)
        return ca.vec(R)

    def residual_function(self) -> ca.Function:
        """CasADi Function ``(u[n_unknowns], p) -> r[n_equations]`` with ``u = [X; T]``."""
        Sym = ca.MX
        u = Sym.sym("u", self.n_unknowns)
        p = Sym.sym("p", self.n_params)
        r = self.residual(u[: self.nx], u[self.nx], p)
        return ca.Function("coll_residual", [u, p], [r], ["u", "p"], ["r"])

    def collocation_values(self, X):
        """States at all collocation points, ``n x (ntst*ncol)`` (symbolic if ``X`` is)."""
        C, _ = self._colloc_matrices()
        return ca.mtimes(self._as_matrix(X), ca.DM(C.T.tocsc()))

    def integral(self, g, X, p=None, *, T=None):
        """Gauss quadrature of ``integral_0^1 g(x(tau), p) dtau`` (symbolic).

        ``g`` is a CasADi Function ``(x[n]) -> y`` or ``(x[n], p) -> y``, or a
        Python callable ``g(x)`` / ``g(x, p)`` on a symbolic column ``x``.
        Returns ``y``-shaped column.  With ``T`` the integral is over physical
        time, ``integral_0^T g dt = T * integral_0^1 g dtau`` (so
        ``integral(lambda x: x, X, T=T) / T`` is the average state).  Exact for
        integrands that are polynomials of degree ``<= 2 ncol - 1`` in ``tau``
        on each interval.
        """
        Xc = self.collocation_values(X)
        ncp = self.ntst * self.ncol
        if not isinstance(g, ca.Function):
            Sym = ca.SX if isinstance(X, ca.SX) else ca.MX
            xs = Sym.sym("x", self.n)
            try:
                nargs = len(inspect.signature(g).parameters)
            except (TypeError, ValueError):
                nargs = 1
            if nargs >= 2:
                if p is None:
                    npar = self.n_params
                elif isinstance(p, (ca.MX, ca.SX, ca.DM)):
                    npar = p.numel()
                else:
                    npar = np.asarray(p, dtype=float).size
                ps = Sym.sym("p", npar)
                g = ca.Function("g", [xs, ps], [ca.vec(g(xs, ps))])
            else:
                g = ca.Function("g", [xs], [ca.vec(g(xs))])
        if g.nnz_in(0) != self.n:
            raise InputError(f"integrand must take x[{self.n}], it takes {g.size_in(0)}")
        gm = g.map(ncp)
        args = [Xc] if g.n_in() == 1 else [Xc, p if p is not None else ca.DM.zeros(g.nnz_in(1), 1)]
        G = gm(*args)
        if isinstance(G, (list, tuple)):
            G = G[0]
        val = ca.mtimes(G, ca.DM(self.quadrature_weights()))
        return val if T is None else T * val

    def phase_integral(self, X, X_ref):
        """Integral phase condition ``integral_0^1 <x - x_ref, x_ref'> dtau`` (symbolic scalar).

        ``X_ref`` is a numeric reference solution on this mesh (``(npts, n)``
        array or flat vector), e.g. the previous point on a branch or the
        initial guess; ``x_ref'`` is its ``tau``-derivative.
        """
        C, Dc = self._colloc_matrices()
        Xr = self._values(X_ref)
        xr_c = C @ Xr  # (ncp, n)
        dxr_c = Dc @ Xr
        wts = self.quadrature_weights()
        a = (C.T @ (dxr_c * wts[:, None]))  # (npts, n): linear functional on X
        const = float(np.sum(wts * np.sum(xr_c * dxr_c, axis=1)))
        Xm = self._as_matrix(X)
        return ca.dot(ca.vec(Xm), ca.DM(a.ravel())) - const

    # -------------------------------------------------------------- numeric
    def _values(self, X) -> np.ndarray:
        if isinstance(X, (ca.DM,)):
            X = np.asarray(X)
        X = np.asarray(X, dtype=float)
        if X.ndim == 1 and X.size == self.nx + 1:
            X = X[:-1]
        if X.size != self.nx:
            raise InputError(f"numeric states must have npts*n = {self.nx} values, got {X.size}")
        return X.reshape(self.npts, self.n)

    def evaluate(self, X, tau, *, derivative: int = 0) -> np.ndarray:
        """Piecewise polynomial (or its ``derivative``-th ``tau``-derivative) at ``tau``.

        ``X`` are numeric states (``(npts, n)`` array or flat vector, ``[X; T]``
        accepted); returns an array ``(len(tau), n)``.  Points outside
        ``[0, 1]`` are extrapolated from the first/last interval.
        """
        Xv = self._values(X)
        tau = np.atleast_1d(np.asarray(tau, dtype=float)).ravel()
        j = np.clip(np.searchsorted(self._mesh, tau, side="right") - 1, 0, self.ntst - 1)
        s = (tau - self._mesh[j]) / self._h[j]
        B = lagrange_matrix(self.scheme.nodes, s, derivative=derivative)  # (K, m+1)
        if derivative:
            B = B / self._h[j][:, None] ** derivative
        idx = j[:, None] * self.ncol + np.arange(self.ncol + 1)[None, :]
        return np.einsum("ki,kin->kn", B, Xv[idx])

    def initial_guess(self, t, x, *, kind: str = "cubic") -> tuple[np.ndarray, float]:
        """States on this mesh and duration from samples of a trajectory.

        ``t`` (increasing, length K) and ``x`` (``(K, n)``, or ``(K,)`` for
        ``n = 1``) are e.g. the output of a simulation; ``T = t[-1] - t[0]``
        and ``x`` is interpolated (``kind`` = ``"cubic"`` spline or
        ``"linear"``) at the basis points ``t[0] + T * tau``.
        Returns ``(X (npts, n), T)``.
        """
        t = np.asarray(t, dtype=float).ravel()
        x = np.asarray(x, dtype=float)
        if x.ndim == 1:
            x = x[:, None]
        if x.shape[0] != t.size and x.shape[1] == t.size:
            x = x.T
        if x.shape != (t.size, self.n):
            raise InputError(f"samples x must have shape (len(t), n) = {(t.size, self.n)}, got {x.shape}")
        if t.size < 2 or np.any(np.diff(t) <= 0):
            raise InputError("sample times t must be strictly increasing (remove duplicate event times)")
        T = float(t[-1] - t[0])
        tq = t[0] + T * self.basis_times()
        tq[-1] = t[-1]
        if kind == "linear" or t.size < 4:
            X = np.column_stack([np.interp(tq, t, x[:, i]) for i in range(self.n)])
        elif kind == "cubic":
            from scipy.interpolate import CubicSpline
            X = CubicSpline(t, x, axis=0)(tq)
        else:
            raise InputError(f"kind must be 'cubic' or 'linear', got {kind!r}")
        return X, T

    # -------------------------------------------------------- adaptation
    def ncol_derivative(self, X) -> np.ndarray:
        """``(ntst, n)``: the (constant) ``ncol``-th ``tau``-derivative on each interval."""
        return ncol_derivative(self._values(X), self._mesh, self.ncol)

    def _higher_derivative(self, X, periodic: bool) -> np.ndarray:
        """``(ntst, n)`` estimate of ``|x^(ncol+1)|`` per interval from derivative jumps."""
        return higher_derivative(self._values(X), self._mesh, self.ncol, periodic=periodic)

    def error_indicators(self, X, *, periodic: bool = False) -> np.ndarray:
        """``(ntst,)`` local error estimates ``h_j^(ncol+1) |x^(ncol+1)|_2`` per interval.

        ``periodic=True`` also uses the derivative jump across ``tau = 1 ~ 0``
        (for closed orbits of a single segment).
        """
        w = np.linalg.norm(self._higher_derivative(X, periodic), axis=1)
        return self._h ** (self.ncol + 1) * w

    def adapted_mesh(self, X, *, ntst: int | None = None, periodic: bool = False,
                     density_floor: float = 1e-3) -> np.ndarray:
        """New mesh that equidistributes the error of the solution ``X``.

        The mesh density is ``rho_j = |x^(ncol+1)|^(1/(ncol+1))`` (constant per
        interval, floored at ``density_floor`` times its mean so that no
        interval becomes arbitrarily long); the new points divide
        ``integral rho dtau`` into ``ntst`` (default: current) equal parts.
        """
        ntst = self.ntst if ntst is None else int(ntst)
        if ntst < 1:
            raise InputError(f"ntst must be a positive integer, got {ntst}")
        w = np.linalg.norm(self._higher_derivative(X, periodic), axis=1)
        rho = w ** (1.0 / (self.ncol + 1))
        mean = float(np.sum(rho * self._h))
        if not np.isfinite(mean) or mean <= 0.0:
            return uniform_mesh(ntst)
        rho = np.maximum(rho, density_floor * mean)
        cum = np.concatenate([[0.0], np.cumsum(rho * self._h)])
        targets = np.linspace(0.0, cum[-1], ntst + 1)
        new = np.interp(targets, cum, self._mesh)
        new[0], new[-1] = 0.0, 1.0
        # guard against coincident points from round-off
        if np.any(np.diff(new) <= 0):
            new = np.maximum.accumulate(new)
            new = 0.999 * new + 0.001 * uniform_mesh(ntst)
        return new

    def remesh(self, X, mesh) -> np.ndarray:
        """Interpolate the numeric solution ``X`` to the basis points of ``mesh``.

        ``mesh`` may have a different number of intervals; returns an array
        ``((len(mesh)-1) * ncol + 1, n)``.
        """
        mesh = np.asarray(mesh, dtype=float)
        _check_mesh(mesh, mesh.size - 1)
        return self.evaluate(X, self.basis_times(mesh))

    def with_mesh(self, mesh) -> "SegmentCollocation":
        """Same discretisation on another mesh (shares the interval Function;
        the mapped Function too when ``ntst`` is unchanged)."""
        mesh = np.asarray(mesh, dtype=float)
        ntst = mesh.size - 1
        mapped = self.mapped_function if ntst == self.ntst else None
        return SegmentCollocation(self.f, self.n, ntst=ntst, ncol=self.ncol, mesh=mesh,
                                  _interval_function=self.interval_function, _mapped=mapped)

    def adapt(self, X, *, ntst: int | None = None, periodic: bool = False,
              density_floor: float = 1e-3) -> tuple["SegmentCollocation", np.ndarray]:
        """Adapt the mesh to ``X``: returns ``(new_segment, X_on_new_mesh)``."""
        mesh = self.adapted_mesh(X, ntst=ntst, periodic=periodic, density_floor=density_floor)
        return self.with_mesh(mesh), self.remesh(X, mesh)


def ncol_derivative(X, mesh, ncol: int) -> np.ndarray:
    """``(ntst, n)``: the (constant) ``ncol``-th ``tau``-derivative on each interval of the
    collocation polynomial with values ``X`` (``ntst * ncol + 1`` rows) at the basis points of
    ``mesh``."""
    mesh = np.asarray(mesh, dtype=float)
    N, m = mesh.size - 1, int(ncol)
    h = np.diff(mesh)
    idx = (np.arange(N)[:, None] * m + np.arange(m + 1)[None, :]).ravel()
    blocks = np.asarray(X, dtype=float)[idx].reshape(N, m + 1, -1)
    return np.einsum("i,jin->jn", collocation_scheme(m).Dm, blocks) / h[:, None] ** m


def higher_derivative(X, mesh, ncol: int, *, periodic: bool = False) -> np.ndarray:
    """``(ntst, n)`` estimate of ``|x^(ncol+1)|`` per interval from the jumps of
    :func:`ncol_derivative` between neighbouring intervals (AUTO's and COCO's estimate);
    ``periodic`` also uses the jump across ``tau = 1 ~ 0``."""
    mesh = np.asarray(mesh, dtype=float)
    D = ncol_derivative(X, mesh, ncol)
    if D.shape[0] == 1:
        return np.zeros_like(D)
    h = np.diff(mesh)
    jumps = np.abs(np.diff(D, axis=0)) / (0.5 * (h[:-1] + h[1:]))[:, None]  # at mesh points 1..N-1
    if periodic:
        j0 = np.abs(D[0] - D[-1]) / (0.5 * (h[0] + h[-1]))
        left = np.vstack([j0, jumps])
        right = np.vstack([jumps, j0])
    else:
        left = np.vstack([jumps[:1], jumps])
        right = np.vstack([jumps, jumps[-1:]])
    return 0.5 * (left + right)


# ---------------------------------------------------------------------------
# Single-segment BVP solver
# ---------------------------------------------------------------------------
@dataclass
class SegmentBVPResult:
    """Solution of :func:`solve_segment_bvp`.

    ``X`` is the ``(npts, n)`` array of states on ``segment.mesh``, ``T`` the
    duration, ``p`` the full parameter vector (free entries updated).
    """

    segment: SegmentCollocation
    X: np.ndarray
    T: float
    p: np.ndarray
    converged: bool
    newton: NewtonResult
    extra: dict = field(default_factory=dict)


def solve_segment_bvp(segment: SegmentCollocation, X0, T0: float, p0=None, *,
                      bc: str | Callable | None = "periodic",
                      phase: str | Callable | None = "integral",
                      extra: Callable | None = None,
                      free_T: bool = True,
                      free_params: Sequence[int] = (),
                      tol: float = 1e-10, max_iter: int = 30,
                      check: bool = True) -> SegmentBVPResult:
    """Pose and solve a single-segment BVP by Newton's method with the exact sparse Jacobian.

    Unknowns: ``[X; T (if free_T); p[free_params]]``.  Equations (stacked):

    * the collocation defects of ``segment``;
    * ``bc``: ``"periodic"`` (``x(1) - x(0)``), ``None``, or a callable
      ``bc(x0, x1, T, p)`` returning a CasADi expression;
    * ``phase``: ``"integral"`` (``integral <x - x0, x0'> = 0`` with the initial
      guess ``X0`` as reference), ``None``, or a callable ``phase(X, T, p)``
      on the flat symbolic states;
    * ``extra``: optional callable ``extra(X, T, p)`` (e.g. an amplitude
      condition that fixes a free parameter).

    The system must be square.  ``X0`` is an ``(npts, n)`` array on
    ``segment.mesh``.  Raises :class:`~hybridcont.errors.ConvergenceError` if
    Newton fails and ``check`` is true.
    """
    seg = segment
    X0 = seg._values(X0)
    p0 = np.zeros(seg.n_params) if p0 is None else np.asarray(p0, dtype=float).ravel().copy()
    if p0.size != seg.n_params:
        raise InputError(f"p0 must have {seg.n_params} entries, got {p0.size}")
    free_params = [int(i) for i in free_params]
    if any(i < 0 or i >= seg.n_params for i in free_params) or len(set(free_params)) != len(free_params):
        raise InputError(f"free_params must be distinct indices in 0..{seg.n_params - 1}, got {free_params}")

    nz = seg.nx + (1 if free_T else 0) + len(free_params)
    z = ca.MX.sym("z", nz)
    X = z[: seg.nx]
    T = z[seg.nx] if free_T else ca.DM(float(T0))
    q = ca.MX.sym("q", seg.n_params)  # fixed parameters (numeric values bound later)
    if free_params:
        k0 = seg.nx + (1 if free_T else 0)
        parts = []
        for i in range(seg.n_params):
            parts.append(z[k0 + free_params.index(i)] if i in free_params else q[i])
        p = ca.vertcat(*parts)
    else:
        p = q

    eqs = [seg.residual(X, T, p if seg.n_params else None)]
    x0s, x1s = seg.x_start(X), seg.x_end(X)
    if bc == "periodic":
        eqs.append(x1s - x0s)
    elif callable(bc):
        eqs.append(ca.vec(bc(x0s, x1s, T, p)))
    elif bc is not None:
        raise InputError(f"bc must be 'periodic', None or a callable, got {bc!r}")
    if phase == "integral":
        eqs.append(seg.phase_integral(X, X0))
    elif callable(phase):
        eqs.append(ca.vec(phase(X, T, p)))
    elif phase is not None:
        raise InputError(f"phase must be 'integral', None or a callable, got {phase!r}")
    if extra is not None:
        eqs.append(ca.vec(extra(X, T, p)))
    r = ca.vertcat(*eqs)
    if r.numel() != nz:
        raise InputError(
            f"BVP is not square: {r.numel()} equations for {nz} unknowns "
            f"(free_T={free_T}, {len(free_params)} free parameters); adjust bc/phase/extra or free_params")

    system = SparseResidual(r, z, q)
    z0 = seg.pack(X0)
    if free_T:
        z0 = np.append(z0, float(T0))
    z0 = np.concatenate([z0, p0[free_params]])
    res = newton(lambda u: system.residual(u, p0), lambda u: system.jacobian(u, p0), z0,
                 tol=tol, max_iter=max_iter)
    if check and not res.converged:
        raise ConvergenceError(
            f"segment BVP did not converge: {res.message}; improve the initial guess or refine the mesh (ntst)")
    zs = res.x
    Xs = zs[: seg.nx].reshape(seg.npts, seg.n)
    Ts = float(zs[seg.nx]) if free_T else float(T0)
    ps = p0.copy()
    if free_params:
        ps[free_params] = zs[nz - len(free_params):]
    return SegmentBVPResult(seg, Xs, Ts, ps, bool(res.converged), res,
                            {"n_unknowns": nz, "jacobian_nnz": int(system.jacobian_function.nnz_out(0))})


# --------------------------------------------------------------------------
# interpolation of a segment's collocation polynomials to other points
# --------------------------------------------------------------------------
_WEIGHTS: dict = {}


def interpolation_weights(c, tau):
    """(B, idx) for a :class:`SegmentCollocation` ``c`` and points ``tau`` in [0, 1]: the states
    at ``tau`` are ``einsum("ki,kin->kn", B, X[idx])`` (as :meth:`SegmentCollocation.evaluate`,
    whose arithmetic it repeats)."""
    tau = np.asarray(tau, float)
    j = np.clip(np.searchsorted(c.mesh, tau, side="right") - 1, 0, c.ntst - 1)
    s = (tau - c.mesh[j]) / c.h[j]
    B = lagrange_matrix(c.scheme.nodes, s)
    idx = j[:, None] * c.ncol + np.arange(c.ncol + 1)[None, :]
    return B, idx


def interpolation_matrix(c, tau):
    """The (npts x K) CasADi matrix W with states_at_tau = X W (X: n x npts basis values of ``c``),
    computed once per mesh and grid."""
    tau = np.asarray(tau, float)
    key = (c.ncol, c.mesh.tobytes(), tau.tobytes())
    W = _WEIGHTS.get(key)
    if W is None:
        B, idx = interpolation_weights(c, tau)
        K, m1 = B.shape
        W = ca.DM(sp.csc_matrix((B.ravel(), (idx.ravel(), np.repeat(np.arange(K), m1))), shape=(c.npts, K)))
        if len(_WEIGHTS) > 256:
            _WEIGHTS.clear()
        _WEIGHTS[key] = W
    return W
