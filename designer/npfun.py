"""Vectorized numpy evaluation of an SX ``casadi.Function`` (one input vector, one output vector).

CasADi's virtual machine evaluates an SX function point by point; on 10⁵–10⁷ points (grids, sampled
falsification, closed-loop simulation of a whole network) it is the bottleneck.  This module walks
the function's instruction list once, at construction, and then evaluates each instruction on whole
numpy arrays: the same arithmetic, vectorized over the batch — including comparisons, logic and
``if_else`` (switched models), fmin/fmax with C's NaN rule, atan2, hypot, fmod, erf.  An operation
without a numpy form (e.g. a call to another Function) falls back to ``casadi.Function.map`` and
warns once per operation, naming it.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

__all__ = ["NumpyFunction"]

def _erf(a):
    from scipy.special import erf

    return erf(a)


def _erfinv(a):
    from scipy.special import erfinv

    return erfinv(a)


def _remainder(a, b):
    # C's remainder(): a − n·b with n = a/b rounded half to even (np.remainder is Python's modulo)
    return a - np.round(a / b) * b


def _truth(a):
    return np.asarray(a) != 0


_UNARY = {
    ca.OP_NEG: np.negative, ca.OP_SQRT: np.sqrt, ca.OP_SQ: np.square, ca.OP_EXP: np.exp, ca.OP_LOG: np.log,
    ca.OP_SIN: np.sin, ca.OP_COS: np.cos, ca.OP_TAN: np.tan, ca.OP_ASIN: np.arcsin, ca.OP_ACOS: np.arccos,
    ca.OP_ATAN: np.arctan, ca.OP_SINH: np.sinh, ca.OP_COSH: np.cosh, ca.OP_TANH: np.tanh, ca.OP_FABS: np.abs,
    ca.OP_INV: np.reciprocal, ca.OP_TWICE: lambda a: 2.0 * a, ca.OP_ASSIGN: lambda a: a,
    ca.OP_FLOOR: np.floor, ca.OP_CEIL: np.ceil, ca.OP_SIGN: np.sign,
    ca.OP_ASINH: np.arcsinh, ca.OP_ACOSH: np.arccosh, ca.OP_ATANH: np.arctanh, ca.OP_LOG1P: np.log1p,
    ca.OP_EXPM1: np.expm1, ca.OP_ERF: _erf, ca.OP_ERFINV: _erfinv,
    ca.OP_NOT: lambda a: (~_truth(a)).astype(float),
}
# fmin/fmax follow C (a NaN operand is ignored), as CasADi does; comparisons and logic give 0.0/1.0;
# if_else_zero(c, x) is "c ? x : 0" (if_else(c, a, b) in SX is if_else_zero(c, a) + if_else_zero(!c, b)).
_BINARY = {
    ca.OP_ADD: np.add, ca.OP_SUB: np.subtract, ca.OP_MUL: np.multiply, ca.OP_DIV: np.divide,
    ca.OP_POW: np.power, ca.OP_CONSTPOW: np.power, ca.OP_FMIN: np.fmin, ca.OP_FMAX: np.fmax,
    ca.OP_ATAN2: np.arctan2, ca.OP_HYPOT: np.hypot, ca.OP_COPYSIGN: np.copysign, ca.OP_FMOD: np.fmod,
    ca.OP_REMAINDER: _remainder,
    ca.OP_LT: lambda a, b: np.less(a, b).astype(float), ca.OP_LE: lambda a, b: np.less_equal(a, b).astype(float),
    ca.OP_EQ: lambda a, b: np.equal(a, b).astype(float), ca.OP_NE: lambda a, b: np.not_equal(a, b).astype(float),
    ca.OP_AND: lambda a, b: (_truth(a) & _truth(b)).astype(float),
    ca.OP_OR: lambda a, b: (_truth(a) | _truth(b)).astype(float),
    ca.OP_IF_ELSE_ZERO: lambda c, x: np.where(_truth(c), x, 0.0),
    ca.OP_PRINTME: lambda a, _b: a,
}
_OP_NAMES = {getattr(ca, k): k[3:].lower() for k in dir(ca) if k.startswith("OP_")}
_WARNED: set[str] = set()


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
        self.fallback: str | None = None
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
                self.fallback = _OP_NAMES.get(op, f"#{op}")
                break
        self.prog = prog if supported else None
        if self.prog is None and self.fallback not in _WARNED:
            import warnings

            _WARNED.add(self.fallback)
            warnings.warn(f"CasADi operation '{self.fallback}' has no vectorized numpy form: f is evaluated point "
                          "by point (slow on large grids)", RuntimeWarning, stacklevel=3)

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
