"""Tests of hybridcont.orbits.collocation (Gauss-Legendre collocation of ODE segments).

Every test compares against an independent truth: closed-form solutions of
ODEs, a literature value of the van der Pol period, finite differences, exact
polynomials, or sizes derived by hand from the layout.
"""
from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
import scipy.sparse as sp
from scipy.integrate import solve_ivp

from hybridcont.orbits.collocation import (
    SegmentCollocation,
    SparseResidual,
    casadi_to_csc,
    collocation_scheme,
    gauss_legendre,
    lagrange_coefficients,
    lagrange_matrix,
    solve_segment_bvp,
    uniform_mesh,
)
from hybridcont.errors import ConvergenceError, InputError


# ---------------------------------------------------------------------------
# reference ODEs (local to this test file)
# ---------------------------------------------------------------------------
def damped_oscillator():
    """x1' = x2, x2' = -x1 + p x2: harmonic oscillator with unfolding damping p."""
    x = ca.SX.sym("x", 2)
    p = ca.SX.sym("p")
    return ca.Function("osc", [x, p], [ca.vertcat(x[1], -x[0] + p * x[1])])


def van_der_pol():
    x = ca.SX.sym("x", 2)
    mu = ca.SX.sym("mu")
    return ca.Function("vdp", [x, mu], [ca.vertcat(x[1], mu * (1 - x[0] ** 2) * x[1] - x[0])])


def logistic():
    """x' = x (1 - x) (no parameters)."""
    x = ca.SX.sym("x")
    return ca.Function("logistic", [x], [x * (1 - x)])


def logistic_exact(t, x0):
    return 1.0 / (1.0 + (1.0 / x0 - 1.0) * np.exp(-t))


def front():
    """Forced relaxation onto a steep tanh front (time appended as state x2).

    x1' = -(x1 - g(x2)) + g'(x2), x2' = 1 with g(t) = tanh((t - 1/2)/d);
    with x1(0) = g(0), x2(0) = 0 the exact solution is x1 = g(t).
    """
    x = ca.SX.sym("x", 2)
    d = ca.SX.sym("d")
    g = ca.tanh((x[1] - 0.5) / d)
    return ca.Function("front", [x, d], [ca.vertcat(-(x[0] - g) + (1 - g ** 2) / d, 1)])


def solve_logistic_ivp(ncol, ntst, *, x0=0.05, T=8.0):
    seg = SegmentCollocation(logistic(), 1, ntst=ntst, ncol=ncol)
    res = solve_segment_bvp(seg, np.full((seg.npts, 1), 0.5), T, bc=lambda a, b, T_, p: a - x0,
                            phase=None, free_T=False)
    return seg, res


# ---------------------------------------------------------------------------
# reference interval: nodes, weights, bases
# ---------------------------------------------------------------------------
@pytest.mark.parametrize("ncol", [1, 2, 3, 4, 5, 7])
def test_gauss_rule_exact_to_degree_2m_minus_1(ncol):
    z, w = gauss_legendre(ncol)
    assert np.all((z > 0) & (z < 1)) and np.all(np.diff(z) > 0)
    for k in range(2 * ncol):
        assert np.isclose(np.sum(w * z ** k), 1.0 / (k + 1), rtol=1e-13, atol=1e-15)
    # and not exact for degree 2m
    assert abs(np.sum(w * z ** (2 * ncol)) - 1.0 / (2 * ncol + 1)) > 1e-12


@pytest.mark.parametrize("ncol", [2, 3, 4, 6])
def test_lagrange_basis_and_derivatives_reproduce_polynomials(ncol):
    sch = collocation_scheme(ncol)
    rng = np.random.default_rng(0)
    c = rng.normal(size=ncol + 1)  # degree-ncol polynomial
    y = np.polynomial.polynomial.polyval(sch.nodes, c)
    pts = rng.uniform(-0.2, 1.2, size=7)
    for d in range(ncol + 2):
        B = lagrange_matrix(sch.nodes, pts, derivative=d)
        exact = np.polynomial.polynomial.polyval(pts, np.polynomial.polynomial.polyder(c, d)) if d <= ncol else 0 * pts
        np.testing.assert_allclose(B @ y, exact, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(sch.L @ y, np.polynomial.polynomial.polyval(sch.z, c), atol=1e-12)
    np.testing.assert_allclose(sch.D @ y, np.polynomial.polynomial.polyval(sch.z, np.polynomial.polynomial.polyder(c)), atol=1e-11)
    assert np.isclose(sch.Dm @ y, np.prod(np.arange(1, ncol + 1)) * c[-1], rtol=1e-10)
    assert sch.nodes[0] == 0.0 and sch.nodes[-1] == 1.0
    # monomial coefficients: the interpolant's coefficients are C @ y, i.e. exactly c
    np.testing.assert_allclose(lagrange_coefficients(sch.nodes) @ y, c, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(lagrange_coefficients(sch.nodes, 1) @ y, np.polynomial.polynomial.polyder(c),
                               rtol=1e-9, atol=1e-9)


def test_invalid_configuration_raises_input_error():
    f = damped_oscillator()
    with pytest.raises(InputError):
        SegmentCollocation(f, 3, ntst=4, ncol=3)
    with pytest.raises(InputError):
        SegmentCollocation(f, 2, ntst=0, ncol=3)
    with pytest.raises(InputError):
        SegmentCollocation(f, 2, ntst=4, ncol=0)
    with pytest.raises(InputError):
        SegmentCollocation(f, 2, ntst=3, ncol=3, mesh=[0, 0.5, 0.4, 1])
    seg = SegmentCollocation(f, 2, ntst=3, ncol=2)
    with pytest.raises(InputError):
        seg.pack(np.zeros((seg.npts + 1, 2)))
    with pytest.raises(InputError):
        seg.residual(ca.MX.sym("X", seg.nx), 1.0)  # parameters missing


# ---------------------------------------------------------------------------
# sizes, layout, symbolic structure
# ---------------------------------------------------------------------------
@pytest.mark.parametrize("n,ntst,ncol", [(1, 1, 1), (2, 5, 3), (3, 7, 4), (2, 12, 2)])
def test_counts_of_unknowns_and_equations(n, ntst, ncol):
    x = ca.SX.sym("x", n)
    p = ca.SX.sym("p", 2)
    f = ca.Function("f", [x, p], [p[0] * x + p[1] * ca.sin(x)])
    seg = SegmentCollocation(f, n, ntst=ntst, ncol=ncol)
    assert seg.npts == ntst * ncol + 1
    assert seg.nx == n * (ntst * ncol + 1)
    assert seg.n_unknowns == n * (ntst * ncol + 1) + 1
    assert seg.n_equations == n * ntst * ncol
    # n + 1 conditions left for boundary + phase conditions
    assert seg.n_unknowns - seg.n_equations == n + 1
    u = ca.MX.sym("u", seg.n_unknowns)
    r = seg.residual(u[: seg.nx], u[seg.nx], ca.DM([1.0, 2.0]))
    assert r.shape == (seg.n_equations, 1)
    J = ca.jacobian(r, u)
    assert J.shape == (seg.n_equations, seg.n_unknowns)
    # block structure: each interval's n*ncol equations depend on n*(ncol+1) states and T only
    assert J.nnz() <= ntst * (n * ncol) * (n * (ncol + 1) + 1)
    assert seg.basis_times().size == seg.npts
    assert seg.collocation_times().size == ntst * ncol
    assert np.isclose(seg.quadrature_weights().sum(), 1.0)


def test_pack_unpack_and_start_end_accessors():
    seg = SegmentCollocation(damped_oscillator(), 2, ntst=4, ncol=3)
    rng = np.random.default_rng(1)
    X = rng.normal(size=(seg.npts, 2))
    u = seg.pack(X, 2.5)
    assert u.shape == (seg.n_unknowns,)
    np.testing.assert_array_equal(u[:2], X[0])  # point-major layout
    X2, T2 = seg.unpack(u)
    np.testing.assert_array_equal(X2, X)
    assert T2 == 2.5
    assert seg.unpack(u[:-1])[1] is None
    Xs = ca.MX.sym("X", seg.nx)
    fse = ca.Function("se", [Xs], [seg.x_start(Xs), seg.x_end(Xs)])
    a, b = fse(u[: seg.nx])
    np.testing.assert_array_equal(np.asarray(a).ravel(), X[0])
    np.testing.assert_array_equal(np.asarray(b).ravel(), X[-1])
    # n x npts matrix input and SX input are accepted as well
    Xm = ca.SX.sym("Xm", 2, seg.npts)
    assert seg.x_end(Xm).shape == (2, 1)
    r_sx = seg.residual(ca.SX.sym("Y", seg.nx), ca.SX.sym("T"), ca.SX.sym("p"))
    assert isinstance(r_sx, ca.SX) and r_sx.shape == (seg.n_equations, 1)


def test_interval_function_is_mapped_not_unrolled():
    """The graph size of the residual must not grow with ntst (one Map call)."""
    f = van_der_pol()
    sizes = []
    for ntst in (5, 50, 200):
        seg = SegmentCollocation(f, 2, ntst=ntst, ncol=4)
        X = ca.MX.sym("X", seg.nx)
        T = ca.MX.sym("T")
        p = ca.MX.sym("p")
        sizes.append(ca.Function("r", [X, T, p], [seg.residual(X, T, p)]).n_nodes())
        assert seg.mapped_function.name().startswith("map")
    assert max(sizes) == min(sizes)


def test_residual_matches_direct_formula_on_nonuniform_mesh():
    """Residual of a known polynomial trajectory compared with a hand computation."""
    mesh = np.array([0.0, 0.1, 0.45, 0.5, 1.0])
    seg = SegmentCollocation(van_der_pol(), 2, ntst=4, ncol=3, mesh=mesh)
    # x(tau) = (tau^3, 1 - tau^2) is represented exactly (degree <= ncol)
    tb = seg.basis_times()
    X = np.c_[tb ** 3, 1 - tb ** 2]
    T, mu = 1.7, 0.3
    r = np.asarray(seg.residual(seg.pack(X), T, mu)).ravel()
    tc = seg.collocation_times()
    x1, x2 = tc ** 3, 1 - tc ** 2
    dx = np.c_[3 * tc ** 2, -2 * tc]
    fx = np.c_[x2, mu * (1 - x1 ** 2) * x2 - x1]
    np.testing.assert_allclose(r, (dx - T * fx).ravel(), atol=1e-12)


def test_mesh_as_symbolic_input_reuses_interval_function():
    seg = SegmentCollocation(van_der_pol(), 2, ntst=4, ncol=3)
    X = ca.MX.sym("X", seg.nx)
    h = ca.MX.sym("h", seg.ntst)
    F = ca.Function("F", [X, h], [seg.residual(X, 1.3, 0.7, h=h)])
    rng = np.random.default_rng(2)
    Xv = rng.normal(size=seg.nx)
    mesh = np.array([0.0, 0.2, 0.3, 0.7, 1.0])
    seg2 = seg.with_mesh(mesh)
    assert seg2.interval_function is seg.interval_function
    assert seg2.mapped_function is seg.mapped_function
    np.testing.assert_allclose(np.asarray(F(Xv, np.diff(mesh))).ravel(),
                               np.asarray(seg2.residual(Xv, 1.3, 0.7)).ravel(), atol=1e-13)
    seg3 = seg.with_mesh(uniform_mesh(6))
    assert seg3.interval_function is seg.interval_function and seg3.ntst == 6


# ---------------------------------------------------------------------------
# Jacobian
# ---------------------------------------------------------------------------
def test_exact_jacobian_matches_finite_differences():
    seg = SegmentCollocation(van_der_pol(), 2, ntst=5, ncol=3, mesh=[0, 0.1, 0.3, 0.6, 0.8, 1.0])
    u = ca.MX.sym("u", seg.n_unknowns + 1)  # [X; T; mu]
    r = seg.residual(u[: seg.nx], u[seg.nx], u[seg.nx + 1])
    sys_ = SparseResidual(r, u)
    rng = np.random.default_rng(3)
    u0 = np.concatenate([rng.normal(size=seg.nx), [6.3, 1.2]])
    J = sys_.jacobian(u0)
    assert sp.isspmatrix_csc(J) and J.shape == (seg.n_equations, seg.n_unknowns + 1)
    Jfd = np.empty(J.shape)
    for k in range(u0.size):
        e = np.zeros_like(u0)
        eps = 1e-6 * max(1.0, abs(u0[k]))
        e[k] = eps
        Jfd[:, k] = (sys_.residual(u0 + e) - sys_.residual(u0 - e)) / (2 * eps)
    Jd = J.toarray()
    assert np.max(np.abs(Jd - Jfd)) <= 1e-6 * np.max(np.abs(Jfd))
    # entries outside the sparsity pattern are really zero
    mask = Jd == 0
    assert np.max(np.abs(Jfd[mask])) < 1e-8


def test_casadi_to_csc_roundtrip():
    rng = np.random.default_rng(4)
    A = sp.random(13, 9, density=0.3, random_state=5, format="csc")
    M = ca.DM(ca.Sparsity(13, 9, A.indptr.tolist(), A.indices.tolist()), A.data.tolist())
    B = casadi_to_csc(M)
    assert sp.isspmatrix_csc(B) and B.nnz == A.nnz
    np.testing.assert_array_equal(B.toarray(), A.toarray())
    D = rng.normal(size=(3, 4))
    np.testing.assert_array_equal(casadi_to_csc(ca.DM(D)).toarray(), D)


# ---------------------------------------------------------------------------
# periodic orbits
# ---------------------------------------------------------------------------
def test_harmonic_oscillator_period_and_states():
    """x'' = -x with amplitude 1 and x2(0) = 0: T = 2 pi, x = (cos t, -sin t).

    The damping p unfolds the family of periodic orbits, so the system with
    the extra amplitude condition is square; the solution must have p = 0.
    """
    seg = SegmentCollocation(damped_oscillator(), 2, ntst=20, ncol=4)
    t = np.linspace(0, 1.1 * 2 * np.pi, 100)  # deliberately wrong period, amplitude and phase
    X0, T0 = seg.initial_guess(t, np.c_[1.2 * np.cos(t / 1.1 + 0.1), -np.sin(t / 1.1 + 0.1)])
    res = solve_segment_bvp(seg, X0, T0, [0.05],
                            phase=lambda X, T, p: seg.x_start(X)[1],
                            extra=lambda X, T, p: seg.x_start(X)[0] - 1.0,
                            free_params=[0])
    assert res.converged
    assert abs(res.T - 2 * np.pi) < 1e-9
    assert abs(res.p[0]) < 1e-10
    tm = seg.mesh * res.T
    Xm = res.X[:: seg.ncol]
    np.testing.assert_allclose(Xm, np.c_[np.cos(tm), -np.sin(tm)], atol=1e-9)  # O(h^8) at mesh points
    tb = seg.basis_times() * res.T
    np.testing.assert_allclose(res.X, np.c_[np.cos(tb), -np.sin(tb)], atol=1e-6)  # O(h^5) in between


def test_harmonic_oscillator_period_superconverges():
    errs = []
    for ntst in (5, 10):
        seg = SegmentCollocation(damped_oscillator(), 2, ntst=ntst, ncol=3)
        t = np.linspace(0, 2 * np.pi, 50)
        X0, T0 = seg.initial_guess(t, np.c_[np.cos(t), -np.sin(t)])
        res = solve_segment_bvp(seg, X0, T0, [0.0], phase=lambda X, T, p: seg.x_start(X)[1],
                                extra=lambda X, T, p: seg.x_start(X)[0] - 1.0, free_params=[0])
        errs.append(abs(res.T - 2 * np.pi))
    assert abs(np.log2(errs[0] / errs[1]) - 6) < 0.5


def test_van_der_pol_limit_cycle_period_with_integral_phase():
    """Period of the van der Pol limit cycle at mu = 1 (T = 6.6632868593231...)."""
    mu = 1.0
    sol = solve_ivp(lambda t, y: [y[1], mu * (1 - y[0] ** 2) * y[1] - y[0]], [0, 40], [2.0, 0.0],
                    rtol=1e-8, atol=1e-10, dense_output=True)
    t = np.linspace(30.0, 30.0 + 6.5, 300)  # period guess off by ~2.5 %
    seg = SegmentCollocation(van_der_pol(), 2, ntst=40, ncol=4)
    X0, T0 = seg.initial_guess(t, sol.sol(t).T)
    res = solve_segment_bvp(seg, X0, T0, [mu])  # periodic bc + integral phase condition
    assert res.converged
    assert abs(res.T - 6.663286859323130) < 1e-8
    # closes, satisfies the phase condition w.r.t. the guess, and is a true solution
    np.testing.assert_allclose(res.X[0], res.X[-1], atol=1e-12)
    assert abs(float(seg.phase_integral(seg.pack(res.X), X0))) < 1e-10
    sim = solve_ivp(lambda t_, y: [y[1], mu * (1 - y[0] ** 2) * y[1] - y[0]], [0, res.T], res.X[0],
                    rtol=1e-11, atol=1e-12)
    np.testing.assert_allclose(sim.y[:, -1], res.X[0], atol=1e-7)


# ---------------------------------------------------------------------------
# convergence orders
# ---------------------------------------------------------------------------
@pytest.mark.parametrize("ncol,ntsts", [(2, (8, 16)), (3, (8, 16)), (4, (8, 16))])
def test_superconvergence_at_mesh_points(ncol, ntsts):
    x0, T = 0.05, 8.0
    errs = []
    for ntst in ntsts:
        seg, res = solve_logistic_ivp(ncol, ntst, x0=x0, T=T)
        errs.append(np.max(np.abs(res.X[::ncol, 0] - logistic_exact(seg.mesh * T, x0))))
    order = np.log2(errs[0] / errs[1])
    assert abs(order - 2 * ncol) < 0.5, (errs, order)


@pytest.mark.parametrize("ncol,ntsts", [(2, (8, 16)), (3, (16, 32)), (4, (16, 32))])
def test_uniform_convergence_order(ncol, ntsts):
    x0, T = 0.05, 8.0
    tau = np.linspace(0, 1, 4001)
    errs = []
    for ntst in ntsts:
        seg, res = solve_logistic_ivp(ncol, ntst, x0=x0, T=T)
        errs.append(np.max(np.abs(seg.evaluate(res.X, tau)[:, 0] - logistic_exact(tau * T, x0))))
    order = np.log2(errs[0] / errs[1])
    assert abs(order - (ncol + 1)) < 0.5, (errs, order)


# ---------------------------------------------------------------------------
# interpolation, evaluation, quadrature, initial guess
# ---------------------------------------------------------------------------
def test_interpolation_of_polynomials_is_exact_on_nonuniform_mesh():
    ncol = 4
    mesh = np.array([0.0, 0.05, 0.3, 0.35, 0.8, 1.0])
    seg = SegmentCollocation(damped_oscillator(), 2, ntst=5, ncol=ncol, mesh=mesh)
    P = lambda t: np.c_[1 - 2 * t + 3 * t ** 4, (t - 0.3) ** 3]
    dP = lambda t: np.c_[-2 + 12 * t ** 3, 3 * (t - 0.3) ** 2]
    X = P(seg.basis_times())
    tau = np.random.default_rng(6).uniform(0, 1, 50)
    np.testing.assert_allclose(seg.evaluate(X, tau), P(tau), atol=1e-13)
    np.testing.assert_allclose(seg.evaluate(X, tau, derivative=1), dP(tau), atol=1e-10)
    np.testing.assert_allclose(seg.evaluate(X, mesh), P(mesh), atol=1e-14)
    # re-interpolation onto another mesh (different ntst) is exact too
    new_mesh = np.array([0.0, 0.5, 0.6, 1.0])
    np.testing.assert_allclose(seg.remesh(X, new_mesh), P(seg.with_mesh(new_mesh).basis_times()), atol=1e-13)
    # the (constant) ncol-th derivative: 4! * 3 for the first component
    np.testing.assert_allclose(seg.ncol_derivative(X)[:, 0], 72.0, rtol=1e-8)


def test_integral_operator_exact_for_polynomials_and_symbolic():
    ncol = 3
    seg = SegmentCollocation(van_der_pol(), 2, ntst=4, ncol=ncol, mesh=[0, 0.2, 0.5, 0.9, 1.0])
    tb = seg.basis_times()
    X = np.c_[tb ** 2, 1 + tb]  # degree <= ncol
    # integrand x1 * x2^3 is degree 5 = 2*ncol - 1 in tau: integral_0^1 t^2 (1+t)^3 dt
    exact = 1 / 3 + 3 / 4 + 3 / 5 + 1 / 6
    Xs = ca.MX.sym("X", seg.nx)
    ps = ca.MX.sym("p")
    expr = seg.integral(lambda x: x[0] * x[1] ** 3, Xs)
    val = float(ca.Function("I", [Xs], [expr])(seg.pack(X)))
    assert abs(val - exact) < 1e-13
    # CasADi Function integrand with parameter, physical-time scaling, vector output
    xs = ca.SX.sym("x", 2)
    qs = ca.SX.sym("q")
    g = ca.Function("g", [xs, qs], [ca.vertcat(qs * xs[0], xs[1])])
    expr2 = seg.integral(g, Xs, ps, T=2.0)
    out = np.asarray(ca.Function("I2", [Xs, ps], [expr2])(seg.pack(X), 5.0)).ravel()
    np.testing.assert_allclose(out, [2.0 * 5.0 / 3.0, 2.0 * 1.5], atol=1e-13)
    # the integral is a symbolic expression: its gradient w.r.t. X equals the quadrature weights at the basis
    grad = ca.Function("gI", [Xs], [ca.jacobian(seg.integral(lambda x: x[0], Xs), Xs)])(seg.pack(X))
    assert np.isclose(np.asarray(grad).sum(), 1.0)


def test_initial_guess_from_samples():
    seg = SegmentCollocation(damped_oscillator(), 2, ntst=6, ncol=3, mesh=[0, 0.1, 0.2, 0.5, 0.6, 0.9, 1.0])
    t = np.linspace(2.0, 5.0, 400)
    x = np.c_[np.sin(t), t ** 2]
    X, T = seg.initial_guess(t, x)
    assert T == pytest.approx(3.0)
    tb = 2.0 + 3.0 * seg.basis_times()
    np.testing.assert_allclose(X, np.c_[np.sin(tb), tb ** 2], atol=1e-8)
    Xl, _ = seg.initial_guess(t, x, kind="linear")
    np.testing.assert_allclose(Xl, np.c_[np.sin(tb), tb ** 2], atol=1e-3)
    with pytest.raises(InputError):
        seg.initial_guess(t[::-1], x)


# ---------------------------------------------------------------------------
# mesh adaptation
# ---------------------------------------------------------------------------
def _solve_front(seg, X0, d):
    g0 = np.tanh(-0.5 / d)
    return solve_segment_bvp(seg, X0, 1.0, [d], bc=lambda a, b, T, p: a - ca.DM([g0, 0.0]),
                             phase=None, free_T=False)


def _front_error(seg, X, d):
    tau = np.linspace(0, 1, 4001)
    return np.max(np.abs(seg.evaluate(X, tau)[:, 0] - np.tanh((tau - 0.5) / d)))


@pytest.mark.parametrize("ncol", [3, 4])
def test_mesh_adaptation_reduces_error_and_equidistributes(ncol):
    d = 0.02
    seg = SegmentCollocation(front(), 2, ntst=20, ncol=ncol)
    tb = seg.basis_times()
    res = _solve_front(seg, np.c_[0 * tb, tb], d)
    err_uniform = _front_error(seg, res.X, d)
    ind = seg.error_indicators(res.X)
    spread_uniform = ind.max() / ind.mean()
    X = res.X
    for _ in range(4):
        seg, X = seg.adapt(X)
        X = _solve_front(seg, X, d).X
    assert seg.ntst == 20 and not np.allclose(seg.mesh, uniform_mesh(20))
    err_adapted = _front_error(seg, X, d)
    ind = seg.error_indicators(X)
    assert err_adapted < 0.01 * err_uniform, (err_uniform, err_adapted)
    assert spread_uniform > 4.0
    assert ind.max() / ind.mean() < 2.5, ind
    # points cluster in the layer: the smallest intervals lie around tau = 1/2
    centers = 0.5 * (seg.mesh[1:] + seg.mesh[:-1])
    assert abs(centers[np.argmin(seg.h)] - 0.5) < 0.1


def test_adapted_mesh_properties_and_periodic_estimate():
    mu = 5.0  # relaxation oscillations: strongly non-uniform derivatives
    sol = solve_ivp(lambda t, y: [y[1], mu * (1 - y[0] ** 2) * y[1] - y[0]], [0, 60], [2.0, 0.0],
                    rtol=1e-9, atol=1e-11, dense_output=True)
    seg = SegmentCollocation(van_der_pol(), 2, ntst=60, ncol=4)
    t = np.linspace(40.0, 40.0 + 11.6, 2000)
    X0, T0 = seg.initial_guess(t, sol.sol(t).T)
    res = solve_segment_bvp(seg, X0, T0, [mu])
    assert abs(res.T - 11.6122842) < 1e-4  # van der Pol period at mu = 5
    new_mesh = seg.adapted_mesh(res.X, periodic=True)
    assert new_mesh[0] == 0.0 and new_mesh[-1] == 1.0 and np.all(np.diff(new_mesh) > 0)
    seg2, X2 = seg.adapt(res.X, periodic=True, ntst=80)
    assert seg2.ntst == 80 and X2.shape == (seg2.npts, 2)
    res2 = solve_segment_bvp(seg2, X2, res.T, [mu])
    ind1 = seg.error_indicators(res.X, periodic=True)
    ind2 = seg2.error_indicators(res2.X, periodic=True)
    assert ind2.max() < ind1.max()
    assert abs(res2.T - res.T) < 1e-4


def test_solve_segment_bvp_rejects_non_square_and_reports_failure():
    seg = SegmentCollocation(damped_oscillator(), 2, ntst=4, ncol=2)
    X0 = np.zeros((seg.npts, 2))
    with pytest.raises(InputError):
        solve_segment_bvp(seg, X0, 1.0, [0.0], free_params=[0])  # one unknown too many
    # van der Pol (mu = 1) from a circle of radius 1 with a wrong period: one Newton
    # iteration is not enough to reach the limit cycle (radius ~2, T ~ 6.66)
    seg = SegmentCollocation(van_der_pol(), 2, ntst=10, ncol=3)
    tb = seg.basis_times() * 5.0
    X0 = np.c_[np.cos(tb), -np.sin(tb)]
    with pytest.raises(ConvergenceError):
        solve_segment_bvp(seg, X0, 5.0, [1.0], max_iter=1)
    res = solve_segment_bvp(seg, X0, 5.0, [1.0], max_iter=1, check=False)
    assert not res.converged and res.newton.iterations == 1


def test_mx_vector_field_gives_same_residual_as_sx():
    x = ca.MX.sym("x", 2)
    mu = ca.MX.sym("mu")
    f_mx = ca.Function("vdp_mx", [x, mu], [ca.vertcat(x[1], mu * (1 - x[0] ** 2) * x[1] - x[0])])
    mesh = [0.0, 0.3, 0.4, 1.0]
    seg_mx = SegmentCollocation(f_mx, 2, ntst=3, ncol=4, mesh=mesh)
    seg_sx = SegmentCollocation(van_der_pol(), 2, ntst=3, ncol=4, mesh=mesh)
    u = np.random.default_rng(7).normal(size=seg_sx.nx)
    np.testing.assert_allclose(np.asarray(seg_mx.residual(u, 2.0, 0.4)),
                               np.asarray(seg_sx.residual(u, 2.0, 0.4)), atol=1e-14)
    F = seg_sx.residual_function()
    np.testing.assert_allclose(np.asarray(F(np.append(u, 2.0), 0.4)),
                               np.asarray(seg_sx.residual(u, 2.0, 0.4)), atol=1e-14)
