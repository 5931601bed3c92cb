r"""Compiled posts for any vector field: numba source generated from the CasADi SX instruction list.

The numpy engine evaluates f one instruction at a time on whole arrays (:mod:`designer.npfun`): every
instruction allocates a work array and the RK4/Euler loop around it makes ~10 passes over memory per
step.  Here the same instruction list is printed as Python source — one scalar ``vf(x…, u…, w…)``
with a local variable per work slot — and fused with the integrator and the index-box arithmetic of
:func:`abstraction.transitions._index_box` into one ``prange`` kernel over source states.  The
working set per (state, input) pair is a handful of registers; the kernel writes the index boxes
straight into the abstraction's integer arrays.

*Same arithmetic as the numpy engine.*  Every expression is printed in the evaluation order numpy
uses (``X + (0.5·h)·k1``, ``(h/6)·(k1 + 2k2 + 2k3 + k4)``, ``((c − r) − η − first)/spacing``), numba
runs without fast-math (no reassociation, no FMA contraction) and with numpy's error model (x/0 is
±inf/NaN, not an exception).  +, −, ×, ÷ and sqrt are correctly rounded in IEEE 754, so for models
built from them (affine, polynomial, switched with ``if_else``) the boxes are bit-identical to the
numpy engine's.  Transcendental functions (sin, exp, pow, …) come from the C library here and may come
from numpy's SIMD loops there; they can differ in the last bit, which moves a box edge only when
``(c ± r ± η − first)/spacing`` lies within ~1e−15 of the ±1e−9 tie threshold — and then either
box is sound (the threshold itself is a tolerance).

*Constants are parameters.*  Every constant of f except a power's exponent is read from a vector
``K`` passed to the kernel (:func:`_lift_constants`), so the source depends on the expression graph
alone: the subsystems of a heterogeneous network that differ only in their coefficients share one
compiled kernel instead of compiling one each (7 s per kernel on the 2-core machine).

*Cache.*  The source is hashed with the kernel kind and the generator version.
The post kernel is called through :class:`abstraction._native.NativeKernel`: its machine code is kept
in ``$DBSYNTH_CACHE_DIR`` (default ``~/.cache/dbsynth/kernels``) as a shared library / object file, so a
later process loads it without importing numba (whose import and first dispatch cost 3× the DC-DC work
itself).  Only on a miss (or for ``rows``/``vf``) is the source written there, via a temporary file and
``os.replace`` (concurrent writers of the same kernel write the same bytes), and imported, and numba
compiles it (its own ``cache=True`` cache serves the dispatchers).

*Unsupported operations* (a call to another Function, erfinv, …) make :func:`compile_system` return
``None`` with a one-time warning naming the operation: the caller keeps the numpy engine.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import sys
import tempfile
import warnings
from pathlib import Path

import casadi as ca
import numpy as np

__all__ = ["HAVE_NUMBA", "cache_dir", "generate_field_source", "compile_function", "compile_system",
           "run_post", "rk4_rows", "rk4_margin", "UnsupportedForCodegen"]

from ._native import NativeKernel, num_threads, thread_pool

# numba compiles a kernel on a cache miss; a hit loads its object code without importing numba
# (abstraction._native)
HAVE_NUMBA = importlib.util.find_spec("numba") is not None

_GENERATOR_VERSION = "3"
_OP_NAMES = {getattr(ca, k): k[3:].lower() for k in dir(ca) if k.startswith("OP_")}
_WARNED: set[str] = set()
_LOADED: dict[str, object] = {}

# Scalar forms of the CasADi operations, the same functions (and C's NaN rules) as designer.npfun.
# Comparisons and logic give 0.0/1.0; if_else_zero(c, x) is "c ? x : 0".
_UNARY = {
    ca.OP_NEG: "-{0}", ca.OP_SQRT: "np.sqrt({0})", ca.OP_SQ: "{0} * {0}", ca.OP_EXP: "np.exp({0})",
    ca.OP_LOG: "np.log({0})", ca.OP_SIN: "np.sin({0})", ca.OP_COS: "np.cos({0})", ca.OP_TAN: "np.tan({0})",
    ca.OP_ASIN: "np.arcsin({0})", ca.OP_ACOS: "np.arccos({0})", ca.OP_ATAN: "np.arctan({0})",
    ca.OP_SINH: "np.sinh({0})", ca.OP_COSH: "np.cosh({0})", ca.OP_TANH: "np.tanh({0})",
    ca.OP_FABS: "abs({0})", ca.OP_INV: "1.0 / {0}", ca.OP_TWICE: "2.0 * {0}", ca.OP_ASSIGN: "{0}",
    ca.OP_FLOOR: "np.floor({0})", ca.OP_CEIL: "np.ceil({0})", ca.OP_SIGN: "_sign({0})",
    ca.OP_ASINH: "np.arcsinh({0})", ca.OP_ACOSH: "np.arccosh({0})", ca.OP_ATANH: "np.arctanh({0})",
    ca.OP_LOG1P: "np.log1p({0})", ca.OP_EXPM1: "np.expm1({0})", ca.OP_ERF: "math.erf({0})",
    ca.OP_NOT: "(1.0 if {0} == 0.0 else 0.0)",
}
_BINARY = {
    ca.OP_ADD: "{0} + {1}", ca.OP_SUB: "{0} - {1}", ca.OP_MUL: "{0} * {1}", ca.OP_DIV: "{0} / {1}",
    ca.OP_POW: "{0} ** {1}", ca.OP_CONSTPOW: "{0} ** {1}", ca.OP_FMIN: "_fmin({0}, {1})",
    ca.OP_FMAX: "_fmax({0}, {1})", ca.OP_ATAN2: "np.arctan2({0}, {1})", ca.OP_HYPOT: "np.hypot({0}, {1})",
    ca.OP_COPYSIGN: "np.copysign({0}, {1})", ca.OP_FMOD: "np.fmod({0}, {1})",
    ca.OP_REMAINDER: "{0} - np.rint({0} / {1}) * {1}",
    ca.OP_LT: "(1.0 if {0} < {1} else 0.0)", ca.OP_LE: "(1.0 if {0} <= {1} else 0.0)",
    ca.OP_EQ: "(1.0 if {0} == {1} else 0.0)", ca.OP_NE: "(1.0 if {0} != {1} else 0.0)",
    ca.OP_AND: "(1.0 if ({0} != 0.0 and {1} != 0.0) else 0.0)",
    ca.OP_OR: "(1.0 if ({0} != 0.0 or {1} != 0.0) else 0.0)",
    ca.OP_IF_ELSE_ZERO: "({1} if {0} != 0.0 else 0.0)", ca.OP_PRINTME: "{0}",
}

_PRELUDE = '''"""Generated by dbsynth.abstraction._codegen (do not edit; regenerated from the model)."""
import math

import numba
import numpy as np

_JIT = dict(cache=True, error_model="numpy", nogil=True)
# a call between numba functions is not inlined by LLVM (it costs a tuple return and an error-status
# check per evaluation), so the kernels get the field's statements as text, and the small helpers are
# inlined at numba-IR level
_INL = dict(_JIT, inline="always")


@numba.njit(**_INL)
def _fmin(a, b):
    # C's fmin: a NaN operand is ignored (np.fmin)
    if a != a:
        return b
    if b != b:
        return a
    return a if a <= b else b


@numba.njit(**_INL)
def _fmax(a, b):
    if a != a:
        return b
    if b != b:
        return a
    return a if a >= b else b


@numba.njit(**_INL)
def _sign(a):
    if a > 0.0:
        return 1.0
    if a < 0.0:
        return -1.0
    return a  # ±0 and NaN, as np.sign


@numba.njit(**_INL)
def _finite(a):
    return a - a == 0.0

'''


class UnsupportedForCodegen(Exception):
    """The SX graph has an operation without a scalar numba form (internal; callers fall back)."""

    def __init__(self, op: str):
        super().__init__(op)
        self.op = op


def cache_dir() -> Path:
    """Where generated kernels live: :func:`abstraction._native.cache_dir` (``$DBSYNTH_KERNEL_DIR``,
    ``$DBSYNTH_CACHE_DIR`` or ``~/.cache/dbsynth/kernels``)."""
    from ._native import cache_dir as kernel_dir

    return kernel_dir()


def _const(v: float) -> str:
    if np.isnan(v):
        return "np.nan"
    if np.isinf(v):
        return "np.inf" if v > 0 else "-np.inf"
    return repr(float(v))


def _field_program(fn: ca.Function):
    """``(program, n_in, n_out)``: the SX instruction list of ``fn`` (one input, one output) in SSA form
    — every value its own local ``t<k>``, numbered in order of definition — as ``("i", k, input)``,
    ``("e", k, template, operands)`` and ``("o", row, operand)`` tuples, an operand being ``("t", k)``
    or a constant ``("c", value, is_exponent)`` inlined at its use; raises
    :class:`UnsupportedForCodegen` naming the op.

    Why SSA and constants at their uses: CasADi's work slots and its shared constant nodes (one node
    for every 0.5 of a model) depend on the coefficients' values; so would a source printed from them.
    Here the source depends on the operations alone, and :func:`_lift_constants` can make every
    coefficient a parameter."""
    if fn.n_in() != 1 or fn.n_out() != 1:
        raise ValueError("the code generator expects one input and one output")
    if not fn.is_a("SXFunction"):
        fn = fn.expand()
    sp = fn.sparsity_out(0)
    rows = np.array(sp.row()) + np.repeat(np.arange(sp.size2()), np.diff(sp.colind())) * sp.size1()
    prog: list = []
    slot: dict[int, tuple] = {}        # CasADi work slot -> the operand it holds now
    count = 0
    for k in range(fn.n_instructions()):
        op = fn.instruction_id(k)
        i_in, i_out = fn.instruction_input(k), fn.instruction_output(k)
        if op == ca.OP_CONST:
            slot[i_out[0]] = ("c", float(fn.instruction_constant(k)), False)
        elif op == ca.OP_OUTPUT:
            prog.append(("o", int(rows[i_out[1]]), slot[i_in[0]]))
        elif op == ca.OP_INPUT or op in _UNARY or op in _BINARY:
            if op == ca.OP_INPUT:
                prog.append(("i", count, i_in[1]))
            else:
                ops = [slot[i_in[0]]] if op in _UNARY else [slot[i_in[0]], slot[i_in[1]]]
                if op in (ca.OP_POW, ca.OP_CONSTPOW) and ops[1][0] == "c":
                    # an exponent stays a literal: x ** 3.0 is the model's structure, and LLVM turns
                    # pow(x, 2.0) into x * x only for a literal (as np.power does)
                    ops[1] = ("c", ops[1][1], True)
                prog.append(("e", count, _UNARY[op] if op in _UNARY else _BINARY[op], ops))
            slot[i_out[0]] = ("t", count)
            count += 1
        else:
            raise UnsupportedForCodegen(_OP_NAMES.get(op, f"#{op}"))
    return prog, fn.nnz_in(0), fn.numel_out(0)


def _lift_constants(prog) -> tuple[list, np.ndarray]:
    """``(program, K)``: the program with every constant but the exponents read from the parameter
    vector ``K`` (operand ``("p", j)``: the local ``kc<j>`` holds ``K[j]``, one per use), and K itself.

    Why: a heterogeneous network's subsystems are mostly one model with other coefficients (rooms with
    other walls, pendulums with other masses).  With the coefficients as literals each distinct
    subsystem generated its own source and numba compiled it anew — 7 s per kernel, ≈ 14 s per
    subsystem on the 2-core machine, hours for 10³ subsystems.  As parameters, the source depends on
    the operations only, and one compiled kernel serves every subsystem of that shape.  The arithmetic
    is unchanged: the same doubles enter the same operations in the same order (without fast-math,
    LLVM folds a literal only where the result is exact, e.g. x·2 = x + x)."""
    K: list[float] = []

    def lift(o):
        if o[0] == "c" and not o[2]:
            K.append(o[1])
            return ("p", len(K) - 1)
        return o

    out = []
    for ins in prog:
        if ins[0] == "e":
            out.append(("e", ins[1], ins[2], [lift(o) for o in ins[3]]))
        elif ins[0] == "o":
            out.append(("o", ins[1], lift(ins[2])))
        else:
            out.append(ins)
    return out, np.ascontiguousarray(K, float)


def _unpack_constants(nk: int, indent: str = "    ") -> list[str]:
    """The kernel's first statements: the parameters as locals (loaded once, kept in registers)."""
    return [f"{indent}kc{j} = K[{j}]" for j in range(nk)]


def _operand(o) -> str:
    if o[0] == "t":
        return f"t{o[1]}"
    if o[0] == "p":
        return f"kc{o[1]}"
    return f"({_const(o[1])})"     # parenthesized: -2.0 ** t would be -(2.0 ** t)


def _emit(prog, args: list[str], outs: list[str], indent: str) -> list[str]:
    """The field's statements, inlined: input j is the expression ``args[j]`` (evaluated once, as
    the numpy engine evaluates its argument array once), output row k is assigned to ``outs[k]``."""
    lines = []
    done = set()
    for ins in prog:
        if ins[0] == "i":
            lines.append(f"t{ins[1]} = {args[ins[2]]}")
        elif ins[0] == "o":
            lines.append(f"{outs[ins[1]]} = {_operand(ins[2])}")
            done.add(ins[1])
        else:
            lines.append(f"t{ins[1]} = " + ins[2].format(*map(_operand, ins[3])))
    lines += [f"{outs[k]} = 0.0" for k in range(len(outs)) if k not in done]  # structural zeros
    return [indent + line for line in lines]


def generate_field_source(fn: ca.Function, arg_names: list[str], name: str = "vf") -> tuple[str, int]:
    """Source of ``@njit def name(*arg_names) -> tuple`` evaluating the one-input, one-output SX
    Function ``fn`` (input nonzero j is ``arg_names[j]``; the dense output, column-major, is returned
    as a tuple).  Returns ``(source, n_out)``; raises :class:`UnsupportedForCodegen` naming the op."""
    prog, n_in, n_out = _field_program(fn)
    if n_in != len(arg_names):
        raise ValueError(f"{len(arg_names)} argument names for {n_in} inputs")
    outs = [f"o{k}" for k in range(n_out)]
    src = ["@numba.njit(**_JIT)", f"def {name}({', '.join(arg_names)}):"]
    src += _emit(prog, arg_names, outs, "    ")
    src.append(f"    return ({', '.join(outs)}{',' if n_out == 1 else ''})")
    return "\n".join(src) + "\n", n_out


def _rows_kernel(prog, n_in: int, n_out: int, nk: int | None = None) -> str:
    """``rows(Z, out)``: the field on every row of ``Z`` (for tests and point-wise use); with ``nk``
    (a program from :func:`_lift_constants`) ``rows(K, Z, out)``."""
    body = "\n".join(_emit(prog, [f"Z[i, {j}]" for j in range(n_in)], [f"out[i, {k}]" for k in range(n_out)],
                           " " * 8))
    head = "def rows(Z, out):" if nk is None else "def rows(K, Z, out):"
    unpack = "".join(line + "\n" for line in _unpack_constants(nk or 0))
    return f'''

@numba.njit(parallel=True, **_JIT)
{head}
{unpack}    for i in numba.prange(Z.shape[0]):
{body}
'''


def _vec(prefix: str, n: int) -> list[str]:
    return [f"{prefix}{d}" for d in range(n)]


_BLOCK = 128


def _post_kernel(prog, kind: str, n: int, m: int, p: int, nk: int) -> str:
    """The fused post kernel over the slices ``s0 … s0 + count − 1`` (all inputs of each); ``K``: the
    ``nk`` constants of the program (:func:`_lift_constants`).

    The source point of slice s is ``first + spacing·multi`` with ``multi`` the C-order unravel of s
    over ``shp1`` (the grid shape with 1 on translation-invariant axes: those indices are 0, as in
    the numpy engine).  ``kind='rk4'``: ``steps`` RK4 steps of length h, radius ``ru[u]`` (the user
    growth bound, one row per input).  ``kind='euler'``: ``steps`` Euler steps with the ``ok`` checks
    of the derived enclosure (c in K_in; with ``bisim`` the centre's enclosure ⊕ hF in X'), radius
    ``radii[steps − 1, u]``.  Pairs that fail (or whose post is not finite) get ``lo = hi = imax`` and
    ``ok = False``; boxes are clipped to ``[imin, imax]`` like ``np.clip`` before the integer store.

    Layout: one integration is a chain of dependent operations (latency-bound), so the sources are
    taken in blocks of ``_BLOCK`` and each sub-step runs over the whole block: the iterations of that
    innermost loop are independent, which the CPU overlaps (and LLVM may vectorize).  The kernel is
    serial and releases the GIL; the caller runs disjoint slice ranges on threads.  The block's work
    arrays ``C (n, BLOCK)`` float64, ``MI (n, BLOCK)`` int64 and ``OK (BLOCK,)`` bool come from the
    caller: the kernel allocates nothing (it runs without numba's runtime, :mod:`abstraction._native`)."""
    us = [f"U[j, {i}]" for i in range(m)]
    ws = [f"wc[{i}]" for i in range(p)]
    # the body of the per-block loop; locals: c<d> (centre), k1_…k4_/f_ (stages), t<slot> (the field's
    # work slots), blk/nb/i/j/s (loops) — no generated name can collide with another
    I16 = " " * 20

    def call(out: str, arg: list[str]) -> list[str]:
        return _emit(prog, arg + us + ws, _vec(out, n), I16)

    # hF per axis as scalars: ``h * F`` on the array would allocate (the kernel must not: it runs
    # without numba's runtime, and abstraction._native refuses an object that allocates)
    L = _unpack_constants(nk) + ["    M = U.shape[0]", "    hh = 0.5 * h", "    h6 = h / 6"]
    if kind == "euler":
        L += [f"    hF{d} = h * F[{d}]" for d in range(n)]
    L += [
         "    for blk in range(0, count, BLOCK):",
         "        nb = min(BLOCK, count - blk)",
         "        for i in range(nb):",
         "            r_ = s0 + blk + i"]
    for d in range(n - 1, -1, -1):
        L += [f"            MI[{d}, i] = r_ % shp1[{d}]", f"            r_ //= shp1[{d}]"]
    L.append("        for j in range(M):")
    L.append("            for i in range(nb):")
    for d in range(n):
        L.append(f"                C[{d}, i] = first[{d}] + spacing[{d}] * MI[{d}, i]")
    L.append("                OK[i] = True")
    L.append("            for s in range(steps):")
    L.append("                for i in range(nb):")
    for d in range(n):
        L.append(f"{I16}c{d} = C[{d}, i]")
    X = _vec("c", n)
    if kind == "rk4":
        L += call("k1_", X)
        L += call("k2_", [f"c{d} + hh * k1_{d}" for d in range(n)])
        L += call("k3_", [f"c{d} + hh * k2_{d}" for d in range(n)])
        L += call("k4_", [f"c{d} + h * k3_{d}" for d in range(n)])
        for d in range(n):
            L.append(f"{I16}C[{d}, i] = c{d} + h6 * (k1_{d} + 2.0 * k2_{d} + 2.0 * k3_{d} + k4_{d})")
        rad = "ru[j, {d}]"
    else:
        L += call("f_", X)
        L.append(f"{I16}ok = OK[i]")
        for d in range(n):
            L.append(f"{I16}c{d} = c{d} + h * f_{d}")
            L.append(f"{I16}C[{d}, i] = c{d}")
            L.append(f"{I16}ok = ok and c{d} >= Kin_lo[{d}] and c{d} <= Kin_hi[{d}]")
        L.append(f"{I16}if bisim:")
        for d in range(n):
            L.append(f"{I16}    ok = ok and c{d} - radii[s, j, {d}] - hF{d} >= X_lo[{d}] and "
                     f"c{d} + radii[s, j, {d}] + hF{d} <= X_hi[{d}]")
        L.append(f"{I16}OK[i] = ok")
        rad = "radii[steps - 1, j, {d}]"
    L.append("            for i in range(nb):")
    L.append("                ok = OK[i]")
    for d in range(n):
        L.append(f"                c{d} = C[{d}, i]")
        L.append(f"                rr{d} = {rad.format(d=d)}")
        L.append(f"                ok = ok and _finite(c{d}) and _finite(rr{d})")
    L.append("                ok_out[blk + i, j] = ok")
    L.append("                if not ok:")
    L.append("                    for d in range(NDIM):")
    L.append("                        lo_out[blk + i, j, d] = imax")
    L.append("                        hi_out[blk + i, j, d] = imax")
    L.append("                    continue")
    for d in range(n):
        L.append(f"                lo = np.ceil((c{d} - rr{d} - eta[{d}] - first[{d}]) / spacing[{d}] - TOL)")
        L.append(f"                hi = np.floor((c{d} + rr{d} + eta[{d}] - first[{d}]) / spacing[{d}] + TOL)")
        L.append(f"                if rel[{d}]:")
        L.append(f"                    lo = lo - MI[{d}, i]")
        L.append(f"                    hi = hi - MI[{d}, i]")
        L.append(f"                lo_out[blk + i, j, {d}] = min(max(lo, imin), imax)")
        L.append(f"                hi_out[blk + i, j, {d}] = min(max(hi, imin), imax)")
    if kind == "rk4":
        head = ("def post(K, s0, count, shp1, first, spacing, eta, U, wc, h, steps, ru, rel, imin, imax, "
                "lo_out, hi_out, ok_out, C, MI, OK):")
    else:
        head = ("def post(K, s0, count, shp1, first, spacing, eta, U, wc, h, steps, radii, F, Kin_lo, Kin_hi, "
                "X_lo, X_hi, bisim, rel, imin, imax, lo_out, hi_out, ok_out, C, MI, OK):")
    return (f"\nNDIM = {n}\nTOL = 1e-9\nBLOCK = {_BLOCK}\n\n\n@numba.njit(**_JIT)\n{head}\n"
            + "\n".join(x for x in L if x) + "\n")


def _rk4_loop(prog, n: int, m: int, p: int, nk: int, head: str, start: list[str], each, finish: list[str]) -> str:
    """A kernel ``head`` running ``steps`` RK4 steps of length h from every row of ``X (k, n)`` under that
    row's ``U (k, m)`` and ``W (k, p)``, held constant — the arithmetic of
    :func:`designer.integrate.rk4_step`, in its order, with the state in registers ``c<d>`` — with the
    statements ``start`` before the steps, ``each(indent)`` after every step and ``finish`` after the last
    (indented for the row loop); serial, GIL released, allocates nothing."""
    I12 = " " * 12
    us = [f"U[i, {j}]" for j in range(m)]
    ws = [f"W[i, {j}]" for j in range(p)]

    def call(out: str, arg: list[str]) -> list[str]:
        return _emit(prog, arg + us + ws, _vec(out, n), I12)

    X = _vec("c", n)
    L = _unpack_constants(nk) + ["    hh = 0.5 * h", "    h6 = h / 6", "    for i in range(X.shape[0]):"]
    L += [f"        c{d} = X[i, {d}]" for d in range(n)]
    L += start
    L.append("        for s in range(steps):")
    L += call("k1_", X)
    L += call("k2_", [f"c{d} + hh * k1_{d}" for d in range(n)])
    L += call("k3_", [f"c{d} + hh * k2_{d}" for d in range(n)])
    L += call("k4_", [f"c{d} + h * k3_{d}" for d in range(n)])
    L += [f"{I12}c{d} = c{d} + h6 * (k1_{d} + 2.0 * k2_{d} + 2.0 * k3_{d} + k4_{d})" for d in range(n)]
    L += each(I12)
    L += finish
    return f"\n\n@numba.njit(**_JIT)\n{head}\n" + "\n".join(x for x in L if x) + "\n"


def _rk4_rows_kernel(prog, n: int, m: int, p: int, nk: int) -> str:
    """``rk4_rows(K, X, U, W, h, steps, out)`` (``K``: the program's constants): ``steps`` RK4 steps of
    length h from every row of ``X (k, n)`` under that row's ``U (k, m)`` and ``W (k, p)``, held
    constant, into ``out (k, n)`` (may be X).  The
    arithmetic of :func:`designer.integrate.rk4_step`, in its order, with the state in registers
    (the numpy form makes ~10 passes over k rows per stage); serial, GIL released, allocates nothing."""
    return _rk4_loop(prog, n, m, p, nk, "def rk4_rows(K, X, U, W, h, steps, out):", [], lambda ind: [],
                     [f"        out[i, {d}] = c{d}" for d in range(n)])


def _rk4_margin_kernel(prog, n: int, m: int, p: int, nk: int) -> str:
    """``rk4_margin(K, X, U, W, h, steps, lo, hi, HL, HH, low)``: the ``steps`` RK4 steps of
    :func:`_rk4_rows_kernel` from every row of ``X``, and after each step (and at the start) the
    state's margin in the region "box [lo, hi] minus the boxes [HL_b, HH_b]"; ``low (k,)`` gets the
    smallest.  The margin is :func:`abstraction.verification.box_margin` with r = 0, the same
    differences, min and max in its order (a state that is not finite — a trajectory that blew up —
    counts as −inf: outside every region, and the minimum then stays −inf)."""

    def room(ind: str) -> list[str]:
        # a state that is not finite is outside (box_margin gives −inf or NaN there, the caller's −inf);
        # else box part: min over axes of min(x − lo, hi − x); each hole: max over axes of
        # max(HL − x, x − HH); the margin: the min of all of them (no NaN can arise from finite x)
        fin = " and ".join(f"_finite(c{d})" for d in range(n))
        L = [f"{ind}if not ({fin}):",
             f"{ind}    mg = -np.inf",
             f"{ind}else:",
             f"{ind}    mg = min(c0 - lo[0], hi[0] - c0)"]
        L += [f"{ind}    mg = min(mg, min(c{d} - lo[{d}], hi[{d}] - c{d}))" for d in range(1, n)]
        L += [f"{ind}    for b in range(HL.shape[0]):",
              f"{ind}        hm = max(HL[b, 0] - c0, c0 - HH[b, 0])"]
        L += [f"{ind}        hm = max(hm, max(HL[b, {d}] - c{d}, c{d} - HH[b, {d}]))" for d in range(1, n)]
        L += [f"{ind}        mg = min(mg, hm)",
              f"{ind}if mg < best:",
              f"{ind}    best = mg"]
        return L

    return _rk4_loop(prog, n, m, p, nk, "def rk4_margin(K, X, U, W, h, steps, lo, hi, HL, HH, low):",
                     ["        best = np.inf"] + room("        "), room, ["        low[i] = best"])


def _field_rows_kernel(prog, n_in: int, n_out: int, nk: int) -> str:
    """``field_rows(KM, Z, out)``: the field on every row of ``Z (k, n_in)`` into ``out (k, n_out)``,
    row i with the constants ``KM[i] (nk,)`` — so one call evaluates every subsystem of one shape, each
    with its own coefficients (the closed loop's vector field); serial, GIL released, allocates nothing."""
    body = _emit(prog, [f"Z[i, {j}]" for j in range(n_in)], [f"out[i, {k}]" for k in range(n_out)], " " * 8)
    unpack = [f"        kc{j} = KM[i, {j}]" for j in range(nk)]
    return ("\n\n@numba.njit(**_JIT)\ndef field_rows(KM, Z, out):\n    for i in range(Z.shape[0]):\n"
            + "\n".join(unpack + body) + "\n")


def rk4_margin(kern, X: np.ndarray, U: np.ndarray, W: np.ndarray, h: float, steps: int, form) -> np.ndarray:
    """``kern.rk4_margin`` over the rows of ``X (k, n)``: the smallest margin, in the region of
    :func:`abstraction.verification.box_form` ``form``, of the RK4 trajectory sampled at its start and
    after each of ``steps`` steps of length h (threads as :func:`rk4_rows`)."""
    from ._affine_kernels import parallel_rows

    X = np.ascontiguousarray(X, float)
    k, n = X.shape
    U = np.ascontiguousarray(np.broadcast_to(U, (k, U.shape[-1])), float)
    W = np.ascontiguousarray(np.broadcast_to(W, (k, W.shape[-1])), float)
    lo, hi, holes = form
    lo = np.ascontiguousarray(np.broadcast_to(lo, (n,)), float)
    hi = np.ascontiguousarray(np.broadcast_to(hi, (n,)), float)
    HL = np.ascontiguousarray(np.reshape([b[0] for b in holes], (len(holes), n)), float)
    HH = np.ascontiguousarray(np.reshape([b[1] for b in holes], (len(holes), n)), float)
    low = np.empty(k)
    parallel_rows(lambda a, b: kern.rk4_margin(X[a:b], U[a:b], W[a:b], float(h), int(steps), lo, hi, HL, HH,
                                               low[a:b]), k, max(1, min(num_threads(), k // 4096)))
    return low


def rk4_rows(kern, X: np.ndarray, U: np.ndarray, W: np.ndarray, h: float, steps: int,
             out: np.ndarray | None = None) -> np.ndarray:
    """``kern.rk4_rows`` over the rows of ``X (k, n)`` (``U (k, m)``, ``W (k, p)``), split into contiguous
    ranges of ≥ 4096 rows over :func:`num_threads` threads; returns ``out`` (a new array unless given)."""
    from ._affine_kernels import parallel_rows

    X = np.ascontiguousarray(X, float)
    U = np.ascontiguousarray(np.broadcast_to(U, (X.shape[0], U.shape[-1])), float)
    W = np.ascontiguousarray(np.broadcast_to(W, (X.shape[0], W.shape[-1])), float)
    out = np.empty_like(X) if out is None else out
    k = X.shape[0]
    parallel_rows(lambda a, b: kern.rk4_rows(X[a:b], U[a:b], W[a:b], float(h), int(steps), out[a:b]), k,
                  max(1, min(num_threads(), k // 4096)))
    return out


def run_post(kern, n_slices: int, step: int, args: tuple, lo_arr, hi_arr, valid) -> None:
    """Run ``kern.post`` over all slices in calls of ``step`` slices, each call split over
    :func:`abstraction._native.num_threads` threads (the kernel releases the GIL; the ranges are
    disjoint rows of the output arrays; each call gets its own block work arrays)."""
    T = num_threads()
    n = lo_arr.shape[-1]

    def job(a: int, b: int) -> None:
        kern.post(a, b - a, *args, lo_arr[a:b], hi_arr[a:b], valid[a:b],
                  np.empty((n, _BLOCK)), np.empty((n, _BLOCK), np.int64), np.empty(_BLOCK, np.bool_))

    pool = thread_pool(T) if T > 1 and n_slices > 1 else None
    for s in range(0, n_slices, step):
        e = min(s + step, n_slices)
        if pool is None:
            job(s, e)
        else:
            cut = np.linspace(s, e, T + 1).astype(np.int64)
            list(pool.map(job, cut[:-1], cut[1:]))


def _load(key: str, source: str):
    """Write ``source`` to the cache dir (atomically; only if absent) and import it as a module."""
    if key in _LOADED:
        return _LOADED[key]
    d = cache_dir()
    d.mkdir(parents=True, exist_ok=True)
    path = d / f"dbsynth_k_{key}.py"
    # an unchanged file keeps its mtime, which numba's cache index checks: write only when absent or stale
    if not path.exists() or path.read_text() != source:
        fd, tmp = tempfile.mkstemp(dir=d, prefix=f".{path.stem}.", suffix=".tmp")
        with os.fdopen(fd, "w") as fh:
            fh.write(source)
        os.replace(tmp, path)
    name = f"_dbsynth_kernel_{key}"
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    _LOADED[key] = mod
    return mod


def _key(structural: str, kind: str, source: str) -> str:
    h = hashlib.sha256()
    import importlib.metadata

    for part in (structural, kind, source, _GENERATOR_VERSION, importlib.metadata.version("numba") if HAVE_NUMBA
                 else ""):
        h.update(part.encode())
        h.update(b"\0")
    return h.hexdigest()[:24]


def _warn_once(op: str, what: str, message: str | None = None) -> None:
    if op in _WARNED:
        return
    _WARNED.add(op)
    warnings.warn(message or f"CasADi operation '{op}' has no compiled (numba) form: {what} uses the numpy engine",
                  RuntimeWarning, stacklevel=4)


def compile_function(fn: ca.Function, structural: str = ""):
    """A loaded module with ``vf`` (scalar) and ``rows(Z, out)`` for the SX Function ``fn`` (one
    input, one output), or ``None`` (warned once) when an operation has no compiled form."""
    if not HAVE_NUMBA:
        return None
    n_in = fn.nnz_in(0)
    try:
        prog, _, n_out = _field_program(fn)
        src, _ = generate_field_source(fn, [f"az{j}" for j in range(n_in)])
    except UnsupportedForCodegen as e:
        _warn_once(e.op, f"function {fn.name()!r}")
        return None
    source = _PRELUDE + "\n\n" + src + _rows_kernel(prog, n_in, n_out)
    return _load(_key(structural, "rows", source), source)


class _WithConstants:
    """A compiled kernel with the system's constants ``K`` as its first argument, bound."""

    __slots__ = ("kernel", "K")

    def __init__(self, kernel, K: np.ndarray):
        self.kernel, self.K = kernel, K

    def __call__(self, *args):
        return self.kernel(self.K, *args)


_NATIVE: dict[tuple[str, str], NativeKernel] = {}   # one per generated source and kernel, shared by systems


def _native_kernel(key: str, source: str, name: str) -> NativeKernel:
    """The :class:`NativeKernel` ``name`` of the generated module ``(key, source)``, made once per process:
    every system of that shape shares its loaded object code."""
    nk = _NATIVE.get((key, name))
    if nk is None:
        nk = _NATIVE[(key, name)] = NativeKernel(lambda: getattr(_load(key, source), name), key, name)
    return nk


class _SystemKernels:
    """The compiled kernels of one system, its constants bound: ``post`` and ``rk4_rows`` called
    through their cached object code (:class:`abstraction._native.NativeKernel`), ``rows`` through
    the generated module, which is imported only when asked for, on a cache miss, or on a fallback.

    ``post`` comes from the module of the post's kind; ``rk4_rows`` from a module of its own, so the
    'euler' abstraction and the 'rk4' static check of one shape compile it once."""

    def __init__(self, key: str, source: str, rk4_key: str, rk4_source: str, K: np.ndarray):
        self.key, self.source, self.K = key, source, K
        self.post = _WithConstants(_native_kernel(key, source, "post"), K)
        self.rk4_rows = _WithConstants(_native_kernel(rk4_key, rk4_source, "rk4_rows"), K)
        self.rk4_margin = _WithConstants(_native_kernel(rk4_key, rk4_source, "rk4_margin"), K)
        # the constants per row, not bound: one call serves every system of this shape
        self.shape_key = rk4_key
        self.field_rows = _native_kernel(rk4_key, rk4_source, "field_rows")

    @property
    def module(self):
        return _load(self.key, self.source)

    @property
    def rows(self):
        return _WithConstants(self.module.rows, self.K)


def compile_system(system, kind: str):
    """The fused post kernel of ``system`` (``kind``: ``'rk4'`` or ``'euler'``; an object with ``.post``,
    ``.rk4_rows`` and ``.rows``, the system's constants bound), or ``None`` (warned once, naming the
    operation) when f has an operation without a compiled form.  Systems whose fields differ only in
    their coefficients share the generated source and its compiled code (:func:`_lift_constants`)."""
    if kind not in ("rk4", "euler"):
        raise ValueError(f"kind must be 'rk4' or 'euler', got {kind!r}")
    if not HAVE_NUMBA:
        return None
    n, m, p = system.n, system.m, system.p
    z = ca.vertcat(system.x, system.u, system.w)
    zs = ca.SX.sym("z", z.numel())
    fn = ca.Function("fz", [zs], [ca.densify(ca.substitute(system.f, z, zs))])
    try:
        prog, _, n_out = _field_program(fn)
    except UnsupportedForCodegen as e:
        _warn_once(e.op, f"system {system.name!r}")
        return None
    if n_out != n:
        raise ValueError(f"system {system.name!r}: f has {n_out} outputs, expected {n}")
    prog, K = _lift_constants(prog)
    nk = K.size
    source = _PRELUDE + _rows_kernel(prog, n + m + p, n, nk) + _post_kernel(prog, kind, n, m, p, nk)
    rk4_source = (_PRELUDE + _rk4_rows_kernel(prog, n, m, p, nk) + _rk4_margin_kernel(prog, n, m, p, nk)
                  + _field_rows_kernel(prog, n + m + p, n, nk))
    try:
        cache_dir().mkdir(parents=True, exist_ok=True)
        if not os.access(cache_dir(), os.W_OK):
            raise PermissionError(13, "Permission denied")
        # the keys hash the sources alone: the constants are arguments, not code
        return _SystemKernels(_key("system", kind, source), source, _key("system", "rk4_rows", rk4_source),
                              rk4_source, K)
    except OSError as e:  # an unwritable cache dir costs speed, not the result
        _warn_once("cache-dir", "", f"kernel cache dir {cache_dir()} is not writable ({e.strerror}): the numpy "
                   "engine is used — set DBSYNTH_CACHE_DIR to a writable folder")
        return None
