"""Walking CasADi SX expression graphs: replay with substitutions, sinusoid detection.

CasADi substitutes symbols, not sub-expressions.  :func:`replay` re-evaluates the
algorithm of an SX function instruction by instruction on SX inputs, letting a hook
replace the value of any operation (e.g. ``cos(x3)`` by a new symbol ``u``).  It is
the basis of the classification of modes (:meth:`HybridSystem.flow_structure`): a
mode whose field is affine once the sinusoids of its phase states are replaced by
the states of a linear oscillator has an exact flow.
"""
from __future__ import annotations

import casadi as ca

__all__ = ["BINARY_OPS", "instructions", "replay", "sinusoid_arguments", "is_affine_in", "depends"]

BINARY_OPS = frozenset({ca.OP_ADD, ca.OP_SUB, ca.OP_MUL, ca.OP_DIV, ca.OP_POW, ca.OP_CONSTPOW, ca.OP_LT, ca.OP_LE,
                        ca.OP_EQ, ca.OP_NE, ca.OP_AND, ca.OP_OR, ca.OP_FMIN, ca.OP_FMAX, ca.OP_FMOD, ca.OP_COPYSIGN,
                        ca.OP_IF_ELSE_ZERO, ca.OP_ATAN2, ca.OP_HYPOT, ca.OP_REMAINDER})


def _column(expr):
    e = ca.SX(expr)
    if e.shape[1] != 1:
        e = ca.vec(e)
    return ca.densify(e)


def instructions(fun: ca.Function):
    """The algorithm of an SX function: list of (op, output, inputs, constant)."""
    out = []
    for k in range(fun.n_instructions()):
        op = fun.instruction_id(k)
        const = fun.instruction_constant(k) if op == ca.OP_CONST else None
        out.append((op, list(fun.instruction_output(k)), list(fun.instruction_input(k)), const))
    return out


def replay(exprs, syms, values, hook=None):
    """Re-evaluate the SX column ``exprs`` (a function of the symbol vectors ``syms``) on
    ``values`` (SX vectors of the same sizes).  ``hook(op, args)`` may return a replacement
    for an operation's result (or None to keep it).  Returns an SX column."""
    e = _column(exprs)
    f = ca.Function("replay", list(syms), [e], {"cse": False})
    work = {}
    rows = [ca.SX(0)] * e.shape[0]
    for op, o, i, const in instructions(f):
        if op == ca.OP_INPUT:
            work[o[0]] = values[i[0]][i[1]]
        elif op == ca.OP_OUTPUT:
            rows[o[1]] = work[i[0]]
        elif op == ca.OP_CONST:
            work[o[0]] = ca.SX(const)
        else:
            args = [work[r] for r in (i if op in BINARY_OPS else i[:1])]
            val = hook(op, args) if hook is not None else None
            if val is None:
                val = ca.SX.binary(op, args[0], args[1]) if op in BINARY_OPS else ca.SX.unary(op, args[0])
            work[o[0]] = val
    return ca.vertcat(*rows) if rows else ca.SX(0, 1)


def depends(expr, sym) -> bool:
    return bool(ca.depends_on(ca.SX(expr), sym))


def is_affine_in(expr, sym) -> bool:
    """True if ``expr`` is affine in the symbol vector ``sym``."""
    e = _column(expr)
    if e.shape[0] == 0:
        return True
    return not ca.depends_on(ca.jacobian(e, sym), sym)


def sinusoid_arguments(exprs, z, p):
    """Arguments (SX scalars) of the sin and cos operations in ``exprs`` that depend on the
    states ``z``, without repeats (structurally equal arguments are one)."""
    found = []

    def hook(op, args):
        if op in (ca.OP_SIN, ca.OP_COS) and ca.depends_on(args[0], z):
            if not any(ca.is_equal(args[0], a, 20) for a in found):
                found.append(args[0])
        return None

    replay(exprs, [z, p], [z, p], hook)
    return found
