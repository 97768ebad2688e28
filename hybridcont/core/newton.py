"""Damped Newton iteration with a sparse direct linear solver.

Used by the continuation corrector and by the BVP solvers.  The Jacobian may be
a dense ``numpy`` array or any ``scipy.sparse`` matrix; sparse matrices are
factorised with SuperLU (``scipy.sparse.linalg.splu``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .linalg import LINALG_STATS, factorize

__all__ = ["NewtonResult", "newton", "solve_linear", "LINALG_STATS"]

_EPS = float(np.finfo(float).eps)


@dataclass
class NewtonResult:
    """Outcome of :func:`newton`.

    ``status`` is 0 on convergence, 1 when the iteration limit was reached,
    2 when the linear system was singular, 3 when the iterate diverged
    (non-finite residual or residual growing beyond ``divergence_factor``).
    """

    x: np.ndarray
    converged: bool
    status: int
    iterations: int
    residual_norm: float
    step_norm: float
    message: str
    history: list = field(default_factory=list)
    #: the factorization of the last Newton step's Jacobian (or None) and the max-norm distance
    #: from the point where it was evaluated to ``x``: a caller that needs the same matrix at
    #: ``x`` (the continuation's tangent) may reuse it when that distance is negligible
    lu: object = None
    lu_distance: float = math.inf


def solve_linear(J, rhs):
    """Solve ``J dx = rhs`` (sparse LU for sparse ``J`` with the column ordering of its pattern
    reused, see :mod:`hybridcont.core.linalg`; LAPACK otherwise).

    SuperLU runs with threshold pivoting (``diag_pivot_thresh=0.1``), which keeps
    the fill of bordered collocation systems low.  Raises
    ``np.linalg.LinAlgError`` if ``J`` is (numerically) singular.
    """
    return _factor_solve(J, rhs)[0]


def _factor_solve(J, rhs):
    """(solution, factorization) of ``J dx = rhs``; see :func:`solve_linear`."""
    lu = factorize(J)
    dx = lu.solve(np.asarray(rhs, dtype=float))
    if not np.all(np.isfinite(dx)):
        raise np.linalg.LinAlgError("linear solve produced non-finite values")
    return dx, lu


def newton(
    fun: Callable[[np.ndarray], np.ndarray],
    jac: Callable[[np.ndarray], object],
    x0,
    *,
    tol: float = 1e-10,
    step_tol: float = 1e-12,
    max_iter: int = 20,
    divergence_factor: float = 1e8,
    damping: bool = True,
    predict_converged: bool = False,
) -> NewtonResult:
    """Solve ``fun(x) = 0`` by Newton's method.

    Convergence is declared when the max-norm of the residual is below ``tol``
    *and* the last Newton step is below ``step_tol * (1 + |x|)`` (or the
    residual is below ``tol`` at the initial guess).  With ``damping`` a
    step that increases the residual norm is halved up to 8 times.  With ``predict_converged`` the
    iteration also stops when the residual is below ``tol`` and the next step, predicted from the
    quadratic contraction of the last two full steps (``step_k^2 / step_(k-1)``), would be below the
    step tolerance: the verifying step (and its factorization) is saved; ``lu_distance`` is then
    the last step.
    """
    x = np.array(x0, dtype=float, copy=True)
    r = np.asarray(fun(x), dtype=float)
    rn = float(np.max(np.abs(r))) if r.size else 0.0
    r0 = max(rn, 1e-300)
    history = [rn]
    step = np.inf
    if not np.isfinite(rn):
        return NewtonResult(x, False, 3, 0, rn, step, "residual is not finite at the initial guess", history)
    if rn < tol * 1e-3:
        return NewtonResult(x, True, 0, 0, rn, 0.0, "converged", history)
    prev_step = np.inf
    for it in range(1, max_iter + 1):
        try:
            dx, lu = _factor_solve(jac(x), -r)
        except (np.linalg.LinAlgError, ValueError) as exc:
            return NewtonResult(x, False, 2, it, rn, step, f"singular Jacobian ({exc})", history)
        lam = 1.0
        x_new = x + dx
        r_new = np.asarray(fun(x_new), dtype=float)
        rn_new = float(np.max(np.abs(r_new))) if r_new.size else 0.0
        if damping:
            for _ in range(8):
                if np.isfinite(rn_new) and (rn_new <= rn or rn_new < tol):
                    break
                lam *= 0.5
                x_new = x + lam * dx
                r_new = np.asarray(fun(x_new), dtype=float)
                rn_new = float(np.max(np.abs(r_new)))
        step = (float(np.max(np.abs(dx if lam == 1.0 else lam * dx)))) if dx.size else 0.0
        x, r, rn = x_new, r_new, rn_new
        history.append(rn)
        if not np.isfinite(rn) or rn > divergence_factor * max(r0, 1.0):
            return NewtonResult(x, False, 3, it, rn, step, "Newton iteration diverged", history)
        scale = 1.0 + float(np.max(np.abs(x))) if x.size else 1.0
        step_limit = max(step_tol * scale, 1e3 * _EPS * scale)
        if rn < tol and step <= step_limit or rn < tol * 1e-3:
            return NewtonResult(x, True, 0, it, rn, step, "converged", history, lu, step)
        if rn < tol and it >= 2 and history[-2] < tol:
            return NewtonResult(x, True, 0, it, rn, step, "converged", history, lu, step)
        if (predict_converged and rn < tol and lam == 1.0 and prev_step < np.inf and rn <= 1e-2 * history[-2]
                and step * step <= step_limit * prev_step):
            return NewtonResult(x, True, 0, it, rn, step, "converged", history, lu, step)
        prev_step = step if lam == 1.0 else np.inf
    return NewtonResult(x, False, 1, max_iter, rn, step, f"no convergence in {max_iter} iterations (residual {rn:.3e})", history)
