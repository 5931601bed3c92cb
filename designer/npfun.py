"""Vectorized numpy evaluation of an SX ``casadi.Function`` (one input vector, one output vector).

CasADi's virtual machine evaluates an SX function point by point; on 10⁵–10⁷ points (grids, sampled
falsification, closed-loop simulation of a whole network) it is the bottleneck.  This module walks
the function's instruction list once, at construction, and then evaluates each instruction on whole
numpy arrays: the same arithmetic, vectorized over the batch.  Unsupported operations fall back to
``casadi.Function.map``.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

__all__ = ["NumpyFunction"]

_UNARY = {
    ca.OP_NEG: np.negative, ca.OP_SQRT: np.sqrt, ca.OP_SQ: np.square, ca.OP_EXP: np.exp, ca.OP_LOG: np.log,
    ca.OP_SIN: np.sin, ca.OP_COS: np.cos, ca.OP_TAN: np.tan, ca.OP_ASIN: np.arcsin, ca.OP_ACOS: np.arccos,
    ca.OP_ATAN: np.arctan, ca.OP_SINH: np.sinh, ca.OP_COSH: np.cosh, ca.OP_TANH: np.tanh, ca.OP_FABS: np.abs,
    ca.OP_INV: np.reciprocal, ca.OP_TWICE: lambda a: 2.0 * a, ca.OP_ASSIGN: lambda a: a,
    ca.OP_FLOOR: np.floor, ca.OP_CEIL: np.ceil, ca.OP_SIGN: np.sign,
}
_BINARY = {
    ca.OP_ADD: np.add, ca.OP_SUB: np.subtract, ca.OP_MUL: np.multiply, ca.OP_DIV: np.divide,
    ca.OP_POW: np.power, ca.OP_CONSTPOW: np.power, ca.OP_FMIN: np.minimum, ca.OP_FMAX: np.maximum,
    ca.OP_ATAN2: np.arctan2,
}


class NumpyFunction:
    """``F(Z)`` with ``Z`` of shape ``(k, n_in)`` returns ``(k, n_out)`` (dense output)."""

    def __init__(self, fn: ca.Function):
        if fn.n_in() != 1 or fn.n_out() != 1:
            raise ValueError("NumpyFunction expects one input and one output")
        if not fn.is_a("SXFunction"):
            fn = fn.expand()
        self.fn = fn
        self.n_in = fn.nnz_in(0)
        sp = fn.sparsity_out(0)
        self.n_out = fn.numel_out(0)
        self.rows = np.array(sp.row()) + np.repeat(np.arange(sp.size2()), np.diff(sp.colind())) * sp.size1()
        self.sz_w = fn.sz_w()
        prog = []
        supported = True
        for k in range(fn.n_instructions()):
            op = fn.instruction_id(k)
            i_in, i_out = fn.instruction_input(k), fn.instruction_output(k)
            if op == ca.OP_CONST:
                prog.append(("c", i_out[0], fn.instruction_constant(k)))
            elif op == ca.OP_INPUT:
                prog.append(("i", i_out[0], i_in[1]))
            elif op == ca.OP_OUTPUT:
                prog.append(("o", i_out[1], i_in[0]))
            elif op in _UNARY:
                prog.append(("u", i_out[0], _UNARY[op], i_in[0]))
            elif op in _BINARY:
                prog.append(("b", i_out[0], _BINARY[op], i_in[0], i_in[1]))
            else:
                supported = False
                break
        self.prog = prog if supported else None

    def __call__(self, Z: np.ndarray) -> np.ndarray:
        Z = np.asarray(Z, float).reshape(-1, self.n_in)
        k = Z.shape[0]
        if self.prog is None:
            return np.asarray(self.fn.map(k)(Z.T), float).T.reshape(k, self.n_out)
        w: list = [None] * self.sz_w
        out = np.zeros((k, self.n_out))
        nz = np.empty((len(self.rows), k)) if len(self.rows) else None
        with np.errstate(all="ignore"):
            for ins in self.prog:
                t = ins[0]
                if t == "i":
                    w[ins[1]] = Z[:, ins[2]]
                elif t == "c":
                    w[ins[1]] = ins[2]
                elif t == "u":
                    w[ins[1]] = ins[2](w[ins[3]])
                elif t == "b":
                    w[ins[1]] = ins[2](w[ins[3]], w[ins[4]])
                else:
                    nz[ins[1]] = w[ins[2]]
        if nz is not None:
            out[:, self.rows] = nz.T
        return out
