"""CasADi SX functions as programs for the compiled Taylor interpreter (:mod:`.series`).

:meth:`ProgramSet.add` walks the algorithm of an SX function (z, p) -> outputs and
writes one node per operation (registers renamed so that every node keeps its own
Taylor coefficients), with the auxiliary rows some operations need.  All programs of
a system are stacked into one set of arrays (:meth:`ProgramSet.arrays`), the form the
kernels take.
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from ..model.expressions import BINARY_OPS, instructions
from . import series as ts

__all__ = ["ProgramSet", "UnsupportedOperation"]


class UnsupportedOperation(Exception):
    """An expression uses an operation the Taylor interpreter does not know (e.g. a call)."""


class ProgramSet:
    def __init__(self):
        self.op, self.a, self.b, self.x1, self.x2, self.cst, self.var = [], [], [], [], [], [], []
        self.start, self.length = [], []
        self.onode, self.ostart, self.olen = [], [], []

    def __len__(self):
        return len(self.start)

    def add(self, expr, z, p) -> int:
        """Add the program of the SX column ``expr`` (a function of states z and parameters p); returns its id."""
        e = ca.densify(ca.SX(expr))
        if e.shape[1] != 1:
            e = ca.vec(e)
        f = ca.Function("prog", [z, p], [e], {"cse": True})
        ops, A, B, X1, X2, C, V = [], [], [], [], [], [], []
        reg = {}

        def node(op, a=-1, b=-1, c=0.0, var=False):
            ops.append(op), A.append(a), B.append(b), X1.append(-1), X2.append(-1), C.append(c), V.append(var)
            return len(ops) - 1

        outs = [None] * e.shape[0]
        for op, o, i, const in instructions(f):
            if op == ca.OP_INPUT:
                reg[o[0]] = node(ts.IN_Z, i[1], var=True) if i[0] == 0 else node(ts.IN_P, i[1])
            elif op == ca.OP_OUTPUT:
                outs[o[1]] = reg[i[0]]
            elif op == ca.OP_CONST:
                reg[o[0]] = node(ts.OP_CONST, c=float(const))
            else:
                if op not in ts.AUX_ROWS:
                    raise UnsupportedOperation(f"operation {op} of CasADi")
                a = reg[i[0]]
                b = reg[i[1]] if op in BINARY_OPS else -1
                var = V[a] or (b >= 0 and V[b])
                reg[o[0]] = node(op, a, b, var=var)
        zero = None
        for k, nd in enumerate(outs):
            if nd is None:
                if zero is None:
                    zero = node(ts.OP_CONST, c=0.0)
                outs[k] = zero
        # auxiliary rows of state-dependent nodes
        for j in range(len(ops)):
            if ops[j] in (ts.IN_Z, ts.IN_P, ts.OP_CONST) or not V[j]:
                continue
            naux = ts.AUX_ROWS[ops[j]]
            if ops[j] == ts.OP_POW and not (B[j] >= 0 and V[B[j]]):
                naux = 0
            for slot in range(naux):
                r = node(-1)
                (X1 if slot == 0 else X2)[j] = r
        pid = len(self.start)
        self.start.append(len(self.op))
        self.length.append(len(ops))
        self.op += ops
        self.a += A
        self.b += B
        self.x1 += X1
        self.x2 += X2
        self.cst += C
        self.var += V
        self.ostart.append(len(self.onode))
        self.olen.append(len(outs))
        self.onode += outs
        return pid

    @property
    def max_length(self) -> int:
        return max(self.length, default=1)

    def arrays(self):
        i64 = np.int64
        return (np.array(self.op or [0], i64), np.array(self.a or [0], i64), np.array(self.b or [0], i64),
                np.array(self.x1 or [0], i64), np.array(self.x2 or [0], i64), np.array(self.cst or [0.0], float),
                np.array(self.var or [0], np.int8), np.array(self.start or [0], i64), np.array(self.length or [0], i64),
                np.array(self.onode or [0], i64), np.array(self.ostart or [0], i64), np.array(self.olen or [0], i64))
