"""Compiled Taylor series of CasADi expressions (numba): the general-flow integrator.

A *program* is the algorithm of a CasADi SX function (z, p) -> outputs, one node per
operation (:mod:`hybridcont.simulation.programs` builds it).  :func:`prog_eval`
interprets it in Taylor arithmetic: given the Taylor coefficients of z(t) up to order
k it computes those of every node to order k, with the classical recurrences
(products by convolution; exp, log, sqrt, powers, sin/cos, tan, tanh, atan, asin, erf,
... by the derivative of their differential equation).  For an ODE ``z' = f(z)`` the
coefficients come out order by order: ``z_{k+1} = f_k / (k + 1)``.  Piecewise
operations (fabs, sign, comparisons, if_else, fmin/fmax) are resolved by the value at
the start of the step.

:func:`taylor_advance` takes Taylor steps of degree ``m`` with the step size of Jorba
and Zou (the last two terms of the state and guard series below ``TAYLOR_TOL``
relative), and looks for guard roots on each step's guard polynomials with the same
scan as the exact flow (:func:`hybridcont.simulation.kernels.scan_poly`).  Nothing
here calls Python or CasADi, so a whole simulation of a nonlinear system runs compiled.

Program arrays (stacked over all programs of a system; node indices are local to a
program starting at ``P_START[pid]``):

- ``P_OP``: CasADi operation code, or ``IN_Z`` / ``IN_P`` (input state / parameter
  ``P_A``), ``OP_CONST`` (value ``P_CST``);
- ``P_A``, ``P_B``: argument nodes; ``P_X1``, ``P_X2``: auxiliary rows (the cosine that
  goes with a sine, ``1 + t^2`` for tan, ...);
- ``P_VAR``: 1 if the node depends on the states (else only its order-0 value is kept);
- ``O_NODE[O_START[pid] + j]``: node of output j; ``P_LEN[pid]`` nodes, ``O_LEN[pid]`` outputs.
"""
from __future__ import annotations

import math

import casadi as ca
import numpy as np
from numba import njit

#: decorator of the kernels called only from other kernels (here and in :mod:`.kernels`): no
#: Python entry point and no C callback is compiled for them (each would be compiled,
#: optimised and cached for nothing; calling one from Python raises)
inner = njit(cache=True, no_cpython_wrapper=True, no_cfunc_wrapper=True)

TAYLOR_DEGREE = 20
TAYLOR_TOL = 1e-16

IN_Z = 1000
IN_P = 1001

(OP_ASSIGN, OP_ADD, OP_SUB, OP_MUL, OP_DIV, OP_NEG, OP_EXP, OP_LOG, OP_POW, OP_CONSTPOW, OP_SQRT, OP_SQ, OP_TWICE,
 OP_SIN, OP_COS, OP_TAN, OP_ASIN, OP_ACOS, OP_ATAN, OP_LT, OP_LE, OP_EQ, OP_NE, OP_NOT, OP_AND, OP_OR, OP_FLOOR,
 OP_CEIL, OP_FMOD, OP_FABS, OP_SIGN, OP_COPYSIGN, OP_IF_ELSE_ZERO, OP_ERF, OP_FMIN, OP_FMAX, OP_INV, OP_SINH,
 OP_COSH, OP_TANH, OP_ASINH, OP_ACOSH, OP_ATANH, OP_ATAN2, OP_CONST) = (
    ca.OP_ASSIGN, ca.OP_ADD, ca.OP_SUB, ca.OP_MUL, ca.OP_DIV, ca.OP_NEG, ca.OP_EXP, ca.OP_LOG, ca.OP_POW,
    ca.OP_CONSTPOW, ca.OP_SQRT, ca.OP_SQ, ca.OP_TWICE, ca.OP_SIN, ca.OP_COS, ca.OP_TAN, ca.OP_ASIN, ca.OP_ACOS,
    ca.OP_ATAN, ca.OP_LT, ca.OP_LE, ca.OP_EQ, ca.OP_NE, ca.OP_NOT, ca.OP_AND, ca.OP_OR, ca.OP_FLOOR, ca.OP_CEIL,
    ca.OP_FMOD, ca.OP_FABS, ca.OP_SIGN, ca.OP_COPYSIGN, ca.OP_IF_ELSE_ZERO, ca.OP_ERF, ca.OP_FMIN, ca.OP_FMAX,
    ca.OP_INV, ca.OP_SINH, ca.OP_COSH, ca.OP_TANH, ca.OP_ASINH, ca.OP_ACOSH, ca.OP_ATANH, ca.OP_ATAN2, ca.OP_CONST)
OP_HYPOT, OP_LOG1P, OP_EXPM1, OP_REMAINDER = ca.OP_HYPOT, ca.OP_LOG1P, ca.OP_EXPM1, ca.OP_REMAINDER

#: operations the interpreter knows, and how many auxiliary rows each needs when it depends on the states
AUX_ROWS = {OP_ASSIGN: 0, OP_ADD: 0, OP_SUB: 0, OP_MUL: 0, OP_DIV: 0, OP_NEG: 0, OP_EXP: 0, OP_LOG: 0, OP_POW: 2,
            OP_CONSTPOW: 0, OP_SQRT: 0, OP_SQ: 0, OP_TWICE: 0, OP_SIN: 1, OP_COS: 1, OP_TAN: 1, OP_ASIN: 2,
            OP_ACOS: 2, OP_ATAN: 1, OP_LT: 0, OP_LE: 0, OP_EQ: 0, OP_NE: 0, OP_NOT: 0, OP_AND: 0, OP_OR: 0,
            OP_FLOOR: 0, OP_CEIL: 0, OP_FMOD: 0, OP_FABS: 1, OP_SIGN: 0, OP_COPYSIGN: 0, OP_IF_ELSE_ZERO: 0,
            OP_ERF: 2, OP_FMIN: 0, OP_FMAX: 0, OP_INV: 0, OP_SINH: 1, OP_COSH: 1, OP_TANH: 1, OP_ASINH: 2,
            OP_ACOSH: 2, OP_ATANH: 1, OP_ATAN2: 1, OP_HYPOT: 1, OP_LOG1P: 0, OP_EXPM1: 1, OP_REMAINDER: 0}


@njit(cache=True, inline="always")
def _sgn(x):
    return 1.0 if x >= 0.0 else -1.0


@inner
def _log0(x):
    return math.log(x) if x > 0.0 else (-math.inf if x == 0.0 else math.nan)


@inner
def _eval0(op, x, y):
    """Value of an elementary operation (order 0)."""
    if op == OP_ASSIGN:
        return x
    if op == OP_ADD:
        return x + y
    if op == OP_SUB:
        return x - y
    if op == OP_MUL:
        return x * y
    if op == OP_DIV:
        return x / y
    if op == OP_NEG:
        return -x
    if op == OP_EXP:
        return math.exp(x)
    if op == OP_LOG:
        return _log0(x)
    if op == OP_POW or op == OP_CONSTPOW:
        if x < 0.0 and y != math.floor(y):
            return math.nan
        if x == 0.0 and y < 0.0:
            return math.inf
        return x ** y
    if op == OP_SQRT:
        return math.sqrt(x) if x >= 0.0 else math.nan
    if op == OP_SQ:
        return x * x
    if op == OP_TWICE:
        return 2.0 * x
    if op == OP_SIN:
        return math.sin(x)
    if op == OP_COS:
        return math.cos(x)
    if op == OP_TAN:
        return math.tan(x)
    if op == OP_ASIN:
        return math.asin(x) if abs(x) <= 1.0 else math.nan
    if op == OP_ACOS:
        return math.acos(x) if abs(x) <= 1.0 else math.nan
    if op == OP_ATAN:
        return math.atan(x)
    if op == OP_LT:
        return 1.0 if x < y else 0.0
    if op == OP_LE:
        return 1.0 if x <= y else 0.0
    if op == OP_EQ:
        return 1.0 if x == y else 0.0
    if op == OP_NE:
        return 1.0 if x != y else 0.0
    if op == OP_NOT:
        return 1.0 if x == 0.0 else 0.0
    if op == OP_AND:
        return 1.0 if (x != 0.0 and y != 0.0) else 0.0
    if op == OP_OR:
        return 1.0 if (x != 0.0 or y != 0.0) else 0.0
    if op == OP_FLOOR:
        return math.floor(x)
    if op == OP_CEIL:
        return math.ceil(x)
    if op == OP_FMOD:
        return x - y * math.trunc(x / y) if y != 0.0 else math.nan
    if op == OP_REMAINDER:
        return x - y * np.rint(x / y) if y != 0.0 else math.nan
    if op == OP_FABS:
        return abs(x)
    if op == OP_SIGN:
        return 0.0 if x == 0.0 else (1.0 if x > 0.0 else -1.0)
    if op == OP_COPYSIGN:
        return math.copysign(x, y)
    if op == OP_IF_ELSE_ZERO:
        return y if x != 0.0 else 0.0
    if op == OP_ERF:
        return math.erf(x)
    if op == OP_FMIN:
        return min(x, y)
    if op == OP_FMAX:
        return max(x, y)
    if op == OP_INV:
        return 1.0 / x
    if op == OP_SINH:
        return math.sinh(x)
    if op == OP_COSH:
        return math.cosh(x)
    if op == OP_TANH:
        return math.tanh(x)
    if op == OP_ASINH:
        return math.asinh(x)
    if op == OP_ACOSH:
        return math.acosh(x) if x >= 1.0 else math.nan
    if op == OP_ATANH:
        return math.atanh(x) if abs(x) < 1.0 else math.nan
    if op == OP_ATAN2:
        return math.atan2(x, y)
    if op == OP_HYPOT:
        return math.hypot(x, y)
    if op == OP_LOG1P:
        return math.log1p(x) if x > -1.0 else math.nan
    if op == OP_EXPM1:
        return math.expm1(x)
    return math.nan


@njit(cache=True, inline="always")
def _conv(W, a, b, k, lo):
    """sum_{i=lo}^{k-lo} W[a, i] W[b, k - i]"""
    s = 0.0
    for i in range(lo, k - lo + 1):
        s += W[a, i] * W[b, k - i]
    return s


@njit(cache=True, inline="always")
def _dconv(W, a, c, k):
    """sum_{i=1}^{k} i W[a, i] W[c, k - i] / k: the k-th coefficient of c' = (...) a' type recurrences"""
    s = 0.0
    for i in range(1, k + 1):
        s += i * W[a, i] * W[c, k - i]
    return s / k


@njit(cache=True, inline="always")
def _divide_rec(W, j, d, num_k, k):
    """c_k of c with c' d = num' type relation: (num_k k - sum_{i=1}^{k-1} i c_i d_{k-i}) / (k d_0)"""
    s = 0.0
    for i in range(1, k):
        s += i * W[j, i] * W[d, k - i]
    return (k * num_k - s) / (k * W[d, 0])


@inner
def _sqrt_rec(W, j, s, k):
    """k-th coefficient (k >= 1) of sqrt of the series in row s, row j holding the lower ones"""
    acc = 0.0
    for i in range(1, k):
        acc += W[j, i] * W[j, k - i]
    return (W[s, k] - acc) / (2.0 * W[j, 0])


@inner
def _node_var(op, j, a, b, x1, x2, var_a, var_b, k, W):
    """Coefficient k of state-dependent node j (all nodes before j known to order k)."""
    if k == 0:
        xa = W[a, 0]
        xb = W[b, 0] if b >= 0 else 0.0
        if op == OP_POW and var_b:
            W[x1, 0] = _log0(xa)
            W[x2, 0] = xb * W[x1, 0]
            W[j, 0] = math.exp(W[x2, 0])
            return
        v = _eval0(op, xa, xb)
        W[j, 0] = v
        if op == OP_SIN:
            W[x1, 0] = math.cos(xa)
        elif op == OP_COS:
            W[x1, 0] = math.sin(xa)
        elif op == OP_SINH:
            W[x1, 0] = math.cosh(xa)
        elif op == OP_COSH:
            W[x1, 0] = math.sinh(xa)
        elif op == OP_TAN:
            W[x1, 0] = 1.0 + v * v
        elif op == OP_TANH:
            W[x1, 0] = 1.0 - v * v
        elif op == OP_ATAN:
            W[x1, 0] = 1.0 + xa * xa
        elif op == OP_ATANH:
            W[x1, 0] = 1.0 - xa * xa
        elif op == OP_ASIN or op == OP_ACOS:
            W[x2, 0] = 1.0 - xa * xa
            W[x1, 0] = math.sqrt(W[x2, 0]) if W[x2, 0] >= 0.0 else math.nan
        elif op == OP_ASINH:
            W[x2, 0] = 1.0 + xa * xa
            W[x1, 0] = math.sqrt(W[x2, 0])
        elif op == OP_ACOSH:
            W[x2, 0] = xa * xa - 1.0
            W[x1, 0] = math.sqrt(W[x2, 0]) if W[x2, 0] >= 0.0 else math.nan
        elif op == OP_ERF:
            W[x2, 0] = -xa * xa
            W[x1, 0] = math.exp(W[x2, 0])
        elif op == OP_FABS:
            W[x1, 0] = _sgn(xa)
        elif op == OP_EXPM1:
            W[x1, 0] = math.exp(xa)
        elif op == OP_HYPOT or op == OP_ATAN2:
            W[x1, 0] = xa * xa + xb * xb
        return
    if op == OP_ADD:
        W[j, k] = W[a, k] + W[b, k]
    elif op == OP_SUB:
        W[j, k] = W[a, k] - W[b, k]
    elif op == OP_MUL:
        if not var_b:
            W[j, k] = W[a, k] * W[b, 0]
        elif not var_a:
            W[j, k] = W[a, 0] * W[b, k]
        else:
            W[j, k] = _conv(W, a, b, k, 0)
    elif op == OP_NEG:
        W[j, k] = -W[a, k]
    elif op == OP_ASSIGN:
        W[j, k] = W[a, k]
    elif op == OP_TWICE:
        W[j, k] = 2.0 * W[a, k]
    elif op == OP_SQ:
        W[j, k] = _conv(W, a, a, k, 0)
    elif op == OP_DIV:
        if not var_b:
            W[j, k] = W[a, k] / W[b, 0]
        else:
            s = W[a, k]
            for i in range(1, k + 1):
                s -= W[b, i] * W[j, k - i]
            W[j, k] = s / W[b, 0]
    elif op == OP_INV:
        s = 0.0
        for i in range(1, k + 1):
            s -= W[a, i] * W[j, k - i]
        W[j, k] = s / W[a, 0]
    elif op == OP_SQRT:
        W[j, k] = _sqrt_rec(W, j, a, k)
    elif op == OP_EXP:
        W[j, k] = _dconv(W, a, j, k)
    elif op == OP_EXPM1:
        W[x1, k] = _dconv(W, a, x1, k)
        W[j, k] = W[x1, k]
    elif op == OP_LOG or op == OP_LOG1P:
        s = 0.0
        for i in range(1, k):
            s += i * W[j, i] * W[a, k - i]
        d0 = W[a, 0] if op == OP_LOG else 1.0 + W[a, 0]
        W[j, k] = (W[a, k] - s / k) / d0
    elif op == OP_SIN or op == OP_SINH:
        s = _dconv(W, a, x1, k)
        c = _dconv(W, a, j, k)
        W[j, k] = s
        W[x1, k] = -c if op == OP_SIN else c
    elif op == OP_COS or op == OP_COSH:
        c = _dconv(W, a, x1, k)
        s = _dconv(W, a, j, k)
        W[j, k] = -c if op == OP_COS else c
        W[x1, k] = s
    elif op == OP_TAN or op == OP_TANH:
        W[j, k] = _dconv(W, a, x1, k)
        c2 = _conv(W, j, j, k, 0)
        W[x1, k] = c2 if op == OP_TAN else -c2
    elif op == OP_ATAN or op == OP_ATANH:
        c2 = _conv(W, a, a, k, 0)
        W[x1, k] = c2 if op == OP_ATAN else -c2
        W[j, k] = _divide_rec(W, j, x1, W[a, k], k)
    elif op == OP_ASIN or op == OP_ACOS or op == OP_ASINH or op == OP_ACOSH:
        c2 = _conv(W, a, a, k, 0)
        W[x2, k] = -c2 if (op == OP_ASIN or op == OP_ACOS) else c2
        W[x1, k] = _sqrt_rec(W, x1, x2, k)
        num = -W[a, k] if op == OP_ACOS else W[a, k]
        W[j, k] = _divide_rec(W, j, x1, num, k)
    elif op == OP_ERF:
        W[x2, k] = -_conv(W, a, a, k, 0)
        W[x1, k] = _dconv(W, x2, x1, k)
        W[j, k] = 2.0 / math.sqrt(math.pi) * _dconv(W, a, x1, k)
    elif op == OP_CONSTPOW or (op == OP_POW and not var_b):
        r = W[b, 0]
        s = 0.0
        for i in range(k):
            s += (r * (k - i) - i) * W[a, k - i] * W[j, i]
        W[j, k] = s / (k * W[a, 0])
    elif op == OP_POW:
        s = 0.0
        for i in range(1, k):
            s += i * W[x1, i] * W[a, k - i]
        W[x1, k] = (W[a, k] - s / k) / W[a, 0]
        W[x2, k] = _conv(W, b, x1, k, 0)
        W[j, k] = _dconv(W, x2, j, k)
    elif op == OP_FABS:
        W[j, k] = W[x1, 0] * W[a, k]
    elif op == OP_IF_ELSE_ZERO:
        W[j, k] = W[b, k] if W[a, 0] != 0.0 else 0.0
    elif op == OP_FMIN:
        W[j, k] = W[a, k] if W[a, 0] <= W[b, 0] else W[b, k]
    elif op == OP_FMAX:
        W[j, k] = W[a, k] if W[a, 0] >= W[b, 0] else W[b, k]
    elif op == OP_COPYSIGN:
        W[j, k] = _sgn(W[a, 0]) * _sgn(W[b, 0]) * W[a, k]
    elif op == OP_FMOD:
        W[j, k] = W[a, k] - math.trunc(W[a, 0] / W[b, 0]) * W[b, k]
    elif op == OP_REMAINDER:
        W[j, k] = W[a, k] - np.rint(W[a, 0] / W[b, 0]) * W[b, k]
    elif op == OP_HYPOT:
        W[x1, k] = _conv(W, a, a, k, 0) + _conv(W, b, b, k, 0)
        W[j, k] = _sqrt_rec(W, j, x1, k)
    elif op == OP_ATAN2:
        W[x1, k] = _conv(W, a, a, k, 0) + _conv(W, b, b, k, 0)
        s = 0.0
        for i in range(1, k + 1):
            s += i * (W[b, k - i] * W[a, i] - W[a, k - i] * W[b, i])
        for i in range(1, k):
            s -= i * W[j, i] * W[x1, k - i]
        W[j, k] = s / (k * W[x1, 0])
    else:
        # piecewise constant (sign, floor, ceil, comparisons, logic)
        W[j, k] = 0.0


@njit(cache=True)
def prog_eval(pid, kmax, ode, nrhs, Z, P, W, OUT, P_OP, P_A, P_B, P_X1, P_X2, P_CST, P_VAR, P_START, P_LEN, O_NODE,
              O_START, O_LEN):
    """Taylor coefficients 0..kmax of the outputs of program pid into OUT[:, :kmax+1].

    Inputs: Z[i, :] the coefficients of state i (with ``ode``: only Z[:, 0] is given and
    Z[i, k+1] = OUT[i, k] / (k + 1) is filled for the first ``nrhs`` outputs, i.e. the
    program's first outputs are the vector field), P the parameter vector."""
    s0 = P_START[pid]
    nn = P_LEN[pid]
    o0 = O_START[pid]
    no = O_LEN[pid]
    for k in range(kmax + 1):
        for jj in range(nn):
            g = s0 + jj
            op = P_OP[g]
            if op < 0:  # an auxiliary row, filled by its node
                continue
            if op == IN_Z:
                W[jj, k] = Z[P_A[g], k]
                continue
            if not P_VAR[g]:
                if k == 0:
                    if op == IN_P:
                        v = P[P_A[g]]
                    elif op == OP_CONST:
                        v = P_CST[g]
                    else:
                        b = P_B[g]
                        v = _eval0(op, W[P_A[g], 0], W[b, 0] if b >= 0 else 0.0)
                    W[jj, 0] = v
                    for kk in range(1, kmax + 1):
                        W[jj, kk] = 0.0
                continue
            a = P_A[g]
            b = P_B[g]
            _node_var(op, jj, a, b, P_X1[g], P_X2[g], P_VAR[s0 + a] != 0, b >= 0 and P_VAR[s0 + b] != 0, k, W)
        for o in range(no):
            OUT[o, k] = W[O_NODE[o0 + o], k]
        if ode and k < kmax:
            for i in range(nrhs):
                Z[i, k + 1] = OUT[i, k] / (k + 1)


@njit(cache=True)
def prog_eval0(pid, Z, P, W, OUT, P_OP, P_A, P_B, P_X1, P_X2, P_CST, P_VAR, P_START, P_LEN, O_NODE, O_START, O_LEN):
    """Order 0 of :func:`prog_eval` (``kmax = 0``, no ODE): the outputs' values OUT[:, 0] from
    the states Z[:, 0], the same operations in the same order (auxiliary rows are not
    filled), without the Taylor recurrences (resets and oscillator states need no more, and
    a system whose modes are all exact flows then never compiles them)."""
    s0 = P_START[pid]
    nn = P_LEN[pid]
    o0 = O_START[pid]
    no = O_LEN[pid]
    for jj in range(nn):
        g = s0 + jj
        op = P_OP[g]
        if op < 0:
            continue
        if op == IN_Z:
            W[jj, 0] = Z[P_A[g], 0]
            continue
        if not P_VAR[g]:
            if op == IN_P:
                W[jj, 0] = P[P_A[g]]
            elif op == OP_CONST:
                W[jj, 0] = P_CST[g]
            else:
                b = P_B[g]
                W[jj, 0] = _eval0(op, W[P_A[g], 0], W[b, 0] if b >= 0 else 0.0)
            continue
        a = P_A[g]
        b = P_B[g]
        xa = W[a, 0]
        xb = W[b, 0] if b >= 0 else 0.0
        if op == OP_POW and b >= 0 and P_VAR[s0 + b] != 0:
            W[jj, 0] = math.exp(xb * _log0(xa))  # as _node_var: exp(b log a)
        else:
            W[jj, 0] = _eval0(op, xa, xb)
    for o in range(no):
        OUT[o, 0] = W[O_NODE[o0 + o], 0]
