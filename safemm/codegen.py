"""Compiled rollout kernels generated from a declared system's graph (issue 12).

:mod:`safemm.declare` compiles a system's casadi ``SX`` graph to an instruction tape and
evaluates its natural interval inclusion with numpy (the specification). This module
writes the same inclusion as numba source, plugs it into the structure-of-arrays rollout
of :mod:`safemm._kernels` (:func:`safemm._kernels.make_block`: the table query, the
enclosure iteration, the contractions and the failure handling are shared with the
hand-written kernels; the generated module supplies only the embedding), and caches the
module on disk keyed by a hash of the graph.

The generated embedding
-----------------------
For a declared system both corners of eq. (10) are the full-box inclusion: the lower
corner is the inclusion's lower bound over the box ``[lo, hi] x {u} x [w_lo, w_hi]``, the
upper corner its upper bound (:meth:`safemm.declare.DeclaredSystem.d`). The generated
function evaluates the tape once per lane, the loop over a block's lanes innermost and
the tape unrolled inside it, with the numpy evaluator's operations one for one: the same
elementary ranges, the same outward rounding (``LIBM_ULPS`` ulps after a library
function, one after ``+ - * /`` and ``sqrt``, by the same ``spacing`` computed from the
bits of the float), the same clipping to closed domains and to the ranges' mathematical
bounds, the same ``0 * inf = 0`` rule and NaN propagation. Three things are computed
differently, none of which changes a result:

- terms that depend on the inputs only (the car's slip angle ``beta``) are evaluated
  once per control step by the numpy evaluator itself (they are not in the lane loop);
- a product or quotient with a point operand (a constant or an input) takes the two
  distinct corner products of the four (the minimum of a repeated value is that value);
- where the numpy path raises (an argument interval leaving an operation's domain, a NaN
  inclusion) the kernel sets that lane's slopes to NaN: an enclosure check with NaN never
  passes (as in numpy), so the sequence comes back uncertified with ``[-inf, inf]``
  boxes, never trusted.

What "same boxes" means
-----------------------
Every operation whose result IEEE 754 fixes (``+ - * /``, ``sqrt``, comparisons,
``fabs``, ``fmin``, ``fmax``) gives the numpy path's bits exactly. Library functions
(``sin``, ``exp``, ``atan``, ...) are numba's (the C library's) in the kernel and numpy's
in the specification; where the two libraries agree on the argument (on this machine
``sin`` and ``cos`` always do, measured; ``tan``, ``atan``, ``exp``, ``tanh``, ``pow``, ...
differ by 1-3 ulps on a few per cent of arguments) the boxes are identical, otherwise an
endpoint may differ by those ulps. Both are sound: each library's error is below the
``LIBM_ULPS`` widening (:data:`safemm.declare.LIBM_ULPS`). The declared car and
quadrotor use ``sin`` and ``cos`` on states and ``tan``/``atan`` on inputs only (the
latter evaluated by numpy, above), so their generated tubes are the numpy path's bit for
bit (``tests/test_codegen.py``).

The cache
---------
A generated module is written once to ``<cache>/kernels/safemm_gen_<key>.py`` (numba's
compiled code then lands beside it, ``cache=True``), where ``<cache>`` is the environment
variable ``SAFEMM_CACHE`` or the user cache directory (``$XDG_CACHE_HOME/safemm``,
default ``~/.cache/safemm``), and ``<key>`` hashes the graph
(:meth:`safemm.declare.DeclaredSystem.graph_hash`) with this generator's and the rollout
skeleton's sources and numba's version (so a change to either never loads stale machine
code). A second process loads the module and numba's cached code without generating or
compiling anything (:attr:`GeneratedKernel.origin`, :data:`STATS`).
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import math
import os
import sys
import tempfile
import threading
import weakref
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType

import casadi as ca
import numba
import numpy as np
from llvmlite import ir as llvm_ir
from numba import njit, types
from numba.extending import intrinsic

from safemm import _kernels
from safemm.declare import (
    _CLIP,
    _CLOSED_DOMAIN,
    _HALF_PI,
    _OP_NAMES,
    _TWO_PI,
    _UNARY_TABLE,
    DOMAIN_SLACK_ULPS,
    LIBM_ULPS,
    DeclaredSystem,
    _Evaluator,
    _Instr,
)

__all__ = ["GeneratedKernel", "applies", "cache_root", "cache_key", "kernel", "run", "source",
           "STATS", "CODEGEN_VERSION"]

CODEGEN_VERSION = 1
"""Bumped when the generated code changes meaning (part of the cache key)."""

STATS = {"generated": 0, "loaded": 0}
"""Modules written (and compiled) by this process, and modules found on disk."""

_LOCK = threading.Lock()
_BY_KEY: dict[str, GeneratedKernel] = {}
_BY_SYSTEM: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


# ---------------------------------------------------------------------------------------
# Runtime helpers of the generated code (numpy's semantics, scalar, inlined)
# ---------------------------------------------------------------------------------------


@intrinsic
def _f2i(typingctx, x):
    """The bits of a float64 as an int64."""
    if not isinstance(x, types.Float):
        return None

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], llvm_ir.IntType(64))

    return types.int64(types.float64), codegen


@intrinsic
def _i2f(typingctx, x):
    """The float64 with the bits of an int64."""
    if not isinstance(x, types.Integer):
        return None

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], llvm_ir.DoubleType())

    return types.float64(types.int64), codegen


@njit(cache=True, error_model="numpy", inline="always")
def _ulp(x):
    """``np.spacing(abs(x))`` for finite ``x`` (from the exponent bits; at the largest
    finite magnitude ``2**971`` where numpy returns inf)."""
    e = (_f2i(x) >> 52) & 0x7FF
    big = _i2f((e - 52) << 52)
    small = _i2f(np.int64(1) << max(e - 1, 0))
    return big if e >= 53 else small


@njit(cache=True, error_model="numpy", inline="always")
def _wlo(x, ulps):
    """The lower endpoint moved down by ``ulps`` ulps (``declare._widen``)."""
    return x - ulps * _ulp(x) if math.isfinite(x) else x


@njit(cache=True, error_model="numpy", inline="always")
def _whi(x, ulps):
    """The upper endpoint moved up by ``ulps`` ulps."""
    return x + ulps * _ulp(x) if math.isfinite(x) else x


@njit(cache=True, error_model="numpy", inline="always")
def _mn(a, b):
    """``np.minimum`` (NaN-propagating)."""
    return a if (a <= b) | (a != a) else b


@njit(cache=True, error_model="numpy", inline="always")
def _mx(a, b):
    """``np.maximum`` (NaN-propagating)."""
    return a if (a >= b) | (a != a) else b


@njit(cache=True, error_model="numpy", inline="always")
def _fmn(a, b):
    """``np.fmin`` (NaN-ignoring)."""
    return a if (a <= b) | (b != b) else b


@njit(cache=True, error_model="numpy", inline="always")
def _fmx(a, b):
    """``np.fmax`` (NaN-ignoring)."""
    return a if (a >= b) | (b != b) else b


@njit(cache=True, error_model="numpy", inline="always")
def _z(p):
    """``0 * inf`` taken as 0 (``declare._imul``)."""
    return 0.0 if p != p else p


@njit(cache=True, error_model="numpy", inline="always")
def _imul(alo, ahi, blo, bhi):
    """``declare._imul``: the four corner products."""
    p0 = _z(alo * blo)
    p1 = _z(alo * bhi)
    p2 = _z(ahi * blo)
    p3 = _z(ahi * bhi)
    return _mn(_mn(p0, p1), _mn(p2, p3)), _mx(_mx(p0, p1), _mx(p2, p3))


@njit(cache=True, error_model="numpy", inline="always")
def _imul_pt(a, blo, bhi):
    """:func:`_imul` with a point first operand (two distinct corners)."""
    p0 = _z(a * blo)
    p1 = _z(a * bhi)
    return _mn(p0, p1), _mx(p0, p1)


@njit(cache=True, error_model="numpy", inline="always")
def _idiv(alo, ahi, blo, bhi):
    """Quotient corners of ``declare._Evaluator._binary`` (divisor excluding 0)."""
    q0 = alo / blo
    q1 = alo / bhi
    q2 = ahi / blo
    q3 = ahi / bhi
    return _mn(_mn(q0, q1), _mn(q2, q3)), _mx(_mx(q0, q1), _mx(q2, q3))


@njit(cache=True, error_model="numpy", inline="always")
def _idiv_pt(alo, ahi, b):
    """:func:`_idiv` by a point divisor."""
    q0 = alo / b
    q2 = ahi / b
    return _mn(q0, q2), _mx(q0, q2)


@njit(cache=True, error_model="numpy", inline="always")
def _has(lo, hi, phase):
    """``declare._has``: whether ``phase + 2 pi k`` lies in ``[lo, hi]``."""
    k = np.ceil((lo - phase) / _TWO_PI)
    hit = phase + _TWO_PI * k <= hi
    return hit | (not math.isfinite(lo)) | (not math.isfinite(hi))


@njit(cache=True, error_model="numpy", inline="always")
def _sin_range(lo, hi):
    s_lo = math.sin(lo)
    s_hi = math.sin(hi)
    mn = -1.0 if _has(lo, hi, -_HALF_PI) else _fmn(s_lo, s_hi)
    mx = 1.0 if _has(lo, hi, _HALF_PI) else _fmx(s_lo, s_hi)
    return mn, mx


@njit(cache=True, error_model="numpy", inline="always")
def _cos_range(lo, hi):
    c_lo = math.cos(lo)
    c_hi = math.cos(hi)
    mn = -1.0 if _has(lo, hi, math.pi) else _fmn(c_lo, c_hi)
    mx = 1.0 if _has(lo, hi, 0.0) else _fmx(c_lo, c_hi)
    return mn, mx


@njit(cache=True, error_model="numpy", inline="always")
def _abs_range(lo, hi):
    amin = 0.0 if (lo <= 0) & (hi >= 0) else _mn(abs(lo), abs(hi))
    return amin, _mx(abs(lo), abs(hi))


@njit(cache=True, error_model="numpy", inline="always")
def _tan_crosses(lo, hi):
    """``declare._tan_crosses``."""
    branch = np.floor((lo + _HALF_PI) / math.pi) != np.floor((hi + _HALF_PI) / math.pi)
    return ((not math.isfinite(lo)) | (not math.isfinite(hi)) | (hi - lo >= math.pi) | branch
            | (math.tan(hi) < math.tan(lo)))


@njit(cache=True, error_model="numpy", inline="always")
def _sign(a):
    """``np.sign`` (NaN stays NaN)."""
    return 1.0 if a > 0 else (-1.0 if a < 0 else (0.0 if a == 0 else a))


# ---------------------------------------------------------------------------------------
# The graph in SSA form
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Node:
    op: int
    args: tuple[int, ...]
    """Node ids (for OP_INPUT: (argument, component))."""
    const: float
    varying: bool
    """Depends on a state or an unknown (else on inputs and constants only)."""


def _ssa(tape):
    """Nodes in tape order (registers renamed to node ids) and the output node of every
    component of ``f``. Repeated sub-expressions (the same operation on the same nodes,
    which casadi keeps apart when ``f`` builds them twice) become one node: the same
    floating-point operations give the same bits."""
    nodes: list[_Node] = []
    seen: dict[tuple, int] = {}
    cur: dict[int, int] = {}
    outputs: dict[int, int] = {}
    for ins in tape:
        if ins.op == ca.OP_OUTPUT:
            outputs[ins.args[1]] = cur[ins.args[0]]
            continue
        if ins.op == ca.OP_INPUT:
            node = _Node(ins.op, ins.args, math.nan, ins.args[0] != 1)
        elif ins.op == ca.OP_CONST:
            node = _Node(ins.op, (), ins.const, False)
        else:
            args = tuple(cur[r] for r in ins.args)
            node = _Node(ins.op, args, ins.const, any(nodes[a].varying for a in args))
        key = (node.op, node.args, "nan" if math.isnan(node.const) else node.const.hex())
        if key not in seen:
            seen[key] = len(nodes)
            nodes.append(node)
        cur[ins.out] = seen[key]
    return nodes, outputs


def _frontier(nodes, outputs):
    """Computed input-only nodes that a varying node or an output reads (evaluated once
    per control step by numpy), in node order."""
    need = set()
    for node in nodes:
        if node.varying and node.op != ca.OP_INPUT:
            need.update(node.args)
    need.update(outputs.values())
    return [k for k in sorted(need)
            if not nodes[k].varying and nodes[k].op not in (ca.OP_INPUT, ca.OP_CONST)]


class _InputTerms:
    """The input-only part of the graph, run by the numpy evaluator: ``(N, D, 2 F)`` lower
    and upper bounds of the ``F`` frontier nodes for every sequence and control step."""

    def __init__(self, system: DeclaredSystem, nodes, frontier):
        keep = set(frontier)
        todo = list(frontier)
        while todo:
            k = todo.pop()
            if nodes[k].op != ca.OP_INPUT:
                for a in nodes[k].args:
                    if a not in keep:
                        keep.add(a)
                        todo.append(a)
        tape = []
        for k in sorted(keep):
            node = nodes[k]
            args = node.args
            tape.append(_Instr(node.op, k, args, node.const, f"node {k}"))
        for j, k in enumerate(frontier):
            tape.append(_Instr(ca.OP_OUTPUT, -1, (k, j), math.nan, ""))
        self.count = len(frontier)
        self._eval = _Evaluator(tuple(tape), len(nodes), system.name)
        self.m = system.m

    def __call__(self, U):
        N, D, m = U.shape
        if self.count == 0:
            return np.zeros((1, 1, 1))
        flat = U.reshape(N * D, m)
        cols = [np.ascontiguousarray(flat[:, j]) for j in range(m)]
        dummy = [np.zeros(N * D)]
        out = self._eval.run([dummy, cols, []], [dummy, cols, []], {}, self.count, False)
        A = np.empty((N * D, 2 * self.count))
        for j, r in enumerate(out):
            A[:, 2 * j] = r.lo
            A[:, 2 * j + 1] = r.hi
        return A.reshape(N, D, 2 * self.count)


# ---------------------------------------------------------------------------------------
# Source generation
# ---------------------------------------------------------------------------------------


def _lit(c: float) -> str:
    """A float literal that parses back to ``c`` exactly."""
    if math.isinf(c):
        return "math.inf" if c > 0 else "(-math.inf)"
    return f"({float(c)!r})"


def _slack(d: float) -> float:
    """``declare._clip_to_domain``'s slack at the bound ``d``."""
    if not math.isfinite(d):
        return 0.0
    tiny = np.finfo(float).tiny
    return float(DOMAIN_SLACK_ULPS * np.spacing(max(abs(d), tiny)))


_MONOTONE = {
    ca.OP_EXP: ("inc", "math.exp"), ca.OP_EXPM1: ("inc", "math.expm1"),
    ca.OP_LOG: ("inc", "math.log"), ca.OP_LOG1P: ("inc", "math.log1p"),
    ca.OP_TAN: ("inc", "math.tan"), ca.OP_ASIN: ("inc", "math.asin"),
    ca.OP_ACOS: ("dec", "math.acos"), ca.OP_ATAN: ("inc", "math.atan"),
    ca.OP_SINH: ("inc", "math.sinh"), ca.OP_COSH: ("even", "math.cosh"),
    ca.OP_TANH: ("inc", "math.tanh"), ca.OP_ASINH: ("inc", "math.asinh"),
    ca.OP_ACOSH: ("inc", "math.acosh"), ca.OP_ATANH: ("inc", "math.atanh"),
    ca.OP_ERF: ("inc", "math.erf"), ca.OP_SQRT: ("inc", "math.sqrt"),
}
# domain checks: an expression in lo, hi that marks a lane outside the domain
_DOMAIN = {
    ca.OP_SQRT: "{lo} < 0", ca.OP_LOG: "{lo} <= 0", ca.OP_LOG1P: "{lo} <= -1",
    ca.OP_TAN: "_tan_crosses({lo}, {hi})", ca.OP_ASIN: "({lo} < -1) | ({hi} > 1)",
    ca.OP_ACOS: "({lo} < -1) | ({hi} > 1)", ca.OP_ACOSH: "{lo} < 1",
    ca.OP_ATANH: "({lo} <= -1) | ({hi} >= 1)", ca.OP_INV: "({lo} <= 0) & ({hi} >= 0)",
}


@dataclass
class _V:
    """A value of the generated code: names of its endpoints."""

    lo: str
    hi: str
    point: bool = False
    const: float | None = None


class _Writer:
    """Emits the body of the lane loop, one value per node."""

    def __init__(self):
        self.lines: list[str] = []
        self.tmp = 0
        self.domain = False

    def name(self, stem="t"):
        self.tmp += 1
        return f"{stem}{self.tmp}"

    def emit(self, line):
        self.lines.append(line)

    def pair(self, lo_expr, hi_expr):
        lo, hi = self.name("l"), self.name("h")
        self.emit(f"{lo} = {lo_expr}")
        self.emit(f"{hi} = {hi_expr}")
        return _V(lo, hi)

    def both(self, expr):
        lo, hi = self.name("l"), self.name("h")
        self.emit(f"{lo}, {hi} = {expr}")
        return _V(lo, hi)

    def bad(self, cond):
        self.domain = True
        self.emit(f"bad = bad | ({cond})")

    def widen(self, v: _V, ulps: int) -> _V:
        if ulps == 0:
            return v
        return self.pair(f"_wlo({v.lo}, {float(ulps)!r})", f"_whi({v.hi}, {float(ulps)!r})")

    def clip(self, v: _V, op) -> _V:
        if op not in _CLIP:
            return v
        c_lo, c_hi = _CLIP[op]
        lo = v.lo if math.isinf(c_lo) else f"_mx({v.lo}, {_lit(c_lo)})"
        hi = v.hi if math.isinf(c_hi) else f"_mn({v.hi}, {_lit(c_hi)})"
        if lo == v.lo and hi == v.hi:
            return v
        return self.pair(lo, hi)

    def clip_domain(self, v: _V, d_lo: float, d_hi: float) -> _V:
        lo, hi = v.lo, v.hi
        if math.isfinite(d_lo):
            lo = f"{_lit(d_lo)} if ({v.lo} < {_lit(d_lo)}) & ({v.lo} >= {_lit(d_lo - _slack(d_lo))}) else {v.lo}"
        if math.isfinite(d_hi):
            hi = f"{_lit(d_hi)} if ({v.hi} > {_lit(d_hi)}) & ({v.hi} <= {_lit(d_hi + _slack(d_hi))}) else {v.hi}"
        if lo == v.lo and hi == v.hi:
            return v
        return self.pair(lo, hi)

    # -- operations --------------------------------------------------------------------
    def unary(self, op, a: _V) -> _V:
        if op == ca.OP_ASSIGN:
            return a
        if op == ca.OP_NEG:
            return self.pair(f"-{a.hi}", f"-{a.lo}")
        if op == ca.OP_TWICE:
            return self.pair(f"2.0 * {a.lo}", f"2.0 * {a.hi}")
        if op in _CLOSED_DOMAIN:
            a = self.clip_domain(a, *_CLOSED_DOMAIN[op])
        if op in _DOMAIN:
            self.bad(_DOMAIN[op].format(lo=a.lo, hi=a.hi))
        if op == ca.OP_SQ:
            m = self.both(f"_abs_range({a.lo}, {a.hi})")
            r = self.pair(f"{m.lo} * {m.lo}", f"{m.hi} * {m.hi}")
        elif op == ca.OP_SIN:
            r = self.both(f"_sin_range({a.lo}, {a.hi})")
        elif op == ca.OP_COS:
            r = self.both(f"_cos_range({a.lo}, {a.hi})")
        elif op in _MONOTONE:
            kind, fn = _MONOTONE[op]
            if kind == "inc":
                r = self.pair(f"{fn}({a.lo})", f"{fn}({a.hi})")
            elif kind == "dec":
                r = self.pair(f"{fn}({a.hi})", f"{fn}({a.lo})")
            else:
                m = self.both(f"_abs_range({a.lo}, {a.hi})")
                r = self.pair(f"{fn}({m.lo})", f"{fn}({m.hi})")
        elif op == ca.OP_INV:
            r = self.pair(f"1.0 / {a.hi}", f"1.0 / {a.lo}")
        elif op == ca.OP_FABS:
            r = self.both(f"_abs_range({a.lo}, {a.hi})")
        elif op == ca.OP_SIGN:
            r = self.pair(f"_sign({a.lo})", f"_sign({a.hi})")
        elif op == ca.OP_NOT:
            r = self.pair(f"1.0 if ({a.lo} == 0) & ({a.hi} == 0) else 0.0",
                          f"0.0 if ({a.lo} > 0) | ({a.hi} < 0) else 1.0")
        else:
            raise ValueError(f"no generated code for {_OP_NAMES.get(op, op)}")
        return self.clip(self.widen(r, _UNARY_TABLE[op][2]), op)

    def binary(self, op, a: _V, b: _V, const: float) -> _V:
        if op in (ca.OP_ADD, ca.OP_SUB):
            if op == ca.OP_ADD:
                r = self.pair(f"{a.lo} + {b.lo}", f"{a.hi} + {b.hi}")
            else:
                r = self.pair(f"{a.lo} - {b.hi}", f"{a.hi} - {b.lo}")
            return self.widen(r, 1)
        if op == ca.OP_MUL:
            if a.point:
                r = self.both(f"_imul_pt({a.lo}, {b.lo}, {b.hi})")
            elif b.point:
                r = self.both(f"_imul_pt({b.lo}, {a.lo}, {a.hi})")
            else:
                r = self.both(f"_imul({a.lo}, {a.hi}, {b.lo}, {b.hi})")
            return self.widen(r, 1)
        if op == ca.OP_DIV:
            if b.const is not None:
                if b.const == 0.0:
                    self.bad("True")
            else:
                self.bad(f"({b.lo} <= 0) & ({b.hi} >= 0)")
            if b.point:
                r = self.both(f"_idiv_pt({a.lo}, {a.hi}, {b.lo})")
            else:
                r = self.both(f"_idiv({a.lo}, {a.hi}, {b.lo}, {b.hi})")
            return self.widen(r, 1)
        if op == ca.OP_FMIN:
            return self.pair(f"_mn({a.lo}, {b.lo})", f"_mn({a.hi}, {b.hi})")
        if op == ca.OP_FMAX:
            return self.pair(f"_mx({a.lo}, {b.lo})", f"_mx({a.hi}, {b.hi})")
        if op == ca.OP_CONSTPOW and not math.isnan(const):
            return self.constpow(a, const)
        if op in (ca.OP_POW, ca.OP_CONSTPOW):
            # a^b = exp(b log a) for a > 0 (the numpy evaluator's composition)
            self.bad(f"{a.lo} <= 0")
            la = self.unary(ca.OP_LOG, a)
            return self.unary(ca.OP_EXP, self.binary(ca.OP_MUL, b, la, math.nan))
        if op == ca.OP_IF_ELSE_ZERO:
            t, f = self.truth(a)
            return self.pair(f"{b.lo} if {t} else (0.0 if {f} else _mn({b.lo}, 0.0))",
                             f"{b.hi} if {t} else (0.0 if {f} else _mx({b.hi}, 0.0))")
        if op == ca.OP_LT:
            yes, no = f"{a.hi} < {b.lo}", f"{a.lo} >= {b.hi}"
        elif op == ca.OP_LE:
            yes, no = f"{a.hi} <= {b.lo}", f"{a.lo} > {b.hi}"
        elif op in (ca.OP_EQ, ca.OP_NE):
            same = f"({a.lo} == {a.hi}) & ({b.lo} == {b.hi}) & ({a.lo} == {b.lo})"
            apart = f"({a.hi} < {b.lo}) | ({b.hi} < {a.lo})"
            yes, no = (same, apart) if op == ca.OP_EQ else (apart, same)
        elif op in (ca.OP_AND, ca.OP_OR):
            at, af = self.truth(a)
            bt, bf = self.truth(b)
            if op == ca.OP_AND:
                yes, no = f"{at} & {bt}", f"{af} | {bf}"
            else:
                yes, no = f"{at} | {bt}", f"{af} & {bf}"
        else:
            raise ValueError(f"no generated code for {_OP_NAMES.get(op, op)}")
        return self.pair(f"1.0 if ({yes}) else 0.0", f"0.0 if ({no}) else 1.0")

    def truth(self, a: _V):
        """Names of "surely true" and "surely false" for a condition's interval."""
        t, f = self.name("yes"), self.name("no")
        self.emit(f"{t} = ({a.lo} > 0) | ({a.hi} < 0)")
        self.emit(f"{f} = ({a.lo} == 0) & ({a.hi} == 0)")
        return t, f

    def constpow(self, a: _V, p: float) -> _V:
        """``declare._pow_range`` and its widening."""

        def power(x):
            if p == 2.0:
                return f"{x} * {x}"
            if p == -1.0:
                return f"1.0 / {x}"
            if p == 0.5:
                return f"math.sqrt({x})"
            if p == 1.0:
                return x
            return f"math.pow({x}, {p!r})"

        if p == 0.0:
            r = _V("1.0", "1.0")
        elif float(p).is_integer():
            k = int(p)
            if k < 0:
                self.bad(f"({a.lo} <= 0) & ({a.hi} >= 0)")
            if k % 2 == 0:
                m = self.both(f"_abs_range({a.lo}, {a.hi})")
                r = (self.pair(power(m.lo), power(m.hi)) if k > 0
                     else self.pair(power(m.hi), power(m.lo)))
            else:
                r = (self.pair(power(a.lo), power(a.hi)) if k > 0
                     else self.pair(power(a.hi), power(a.lo)))
        else:
            if p > 0:
                a = self.clip_domain(a, 0.0, math.inf)
                self.bad(f"{a.lo} < 0")
                r = self.pair(power(a.lo), power(a.hi))
            else:
                self.bad(f"{a.lo} <= 0")
                r = self.pair(power(a.hi), power(a.lo))
        return self.widen(r, LIBM_ULPS)


_HEADER = '''"""Generated by safemm.codegen (version {version}) from the graph of the declared
system {name!r}; do not edit. Cache key {key}."""

import math

import numpy as np
from numba import njit, prange

from safemm._kernels import BLOCK, _unscored, make_block
from safemm.codegen import (
    _abs_range,
    _cos_range,
    _fmn,
    _fmx,
    _idiv,
    _idiv_pt,
    _imul,
    _imul_pt,
    _mn,
    _mx,
    _sign,
    _sin_range,
    _tan_crosses,
    _whi,
    _wlo,
)

KEY = {key!r}
NAUX = {naux}
'''

_DRIVERS = '''

@njit(cache=True, error_model="numpy", inline="always")
def _pre(prm, A, seq, d, ub, aux):
    for k in range(NAUX):
        for lane in range(BLOCK):
            aux[k, lane] = A[seq[lane], d, k]


_block = make_block(_emb, _pre, NAUX, tag="k" + KEY[:24])


@njit(cache=True, error_model="numpy", parallel=True)
def rollout(prm, gpi, tab1, tab2, A, x0lo, x0hi, U, S, tau, res, max_iter, guess_pad,
            contractions, out_lo, out_hi, enc_lo, enc_hi, cert):
    spec, viol, cost, cen = _unscored()
    for t in prange((U.shape[0] + BLOCK - 1) // BLOCK):
        _block(t * BLOCK, prm, gpi, tab1, tab2, A, x0lo, x0hi, U, S, tau, res, max_iter,
               guess_pad, contractions, out_lo, out_hi, enc_lo, enc_hi, cert, spec, viol,
               cost, cen)


@njit(cache=True, error_model="numpy")
def slopes(xlo, xhi, u, wlo, whi, A, res, out_lo, out_hi):
    """Both corners for every box of ``(N, n)`` arrays (``A``: ``(N, 1, 2 NAUX)``), the
    slopes the rollout uses; for tests."""
    N, n = xlo.shape
    m = u.shape[1]
    p = wlo.shape[1]
    lo = np.empty((n, BLOCK))
    hi = np.empty((n, BLOCK))
    ub = np.empty((m, BLOCK))
    bl = np.empty((max(p, 1), BLOCK))
    bh = np.empty((max(p, 1), BLOCK))
    aux = np.zeros((NAUX, BLOCK))
    slo = np.empty((n, BLOCK))
    shi = np.empty((n, BLOCK))
    seq = np.empty(BLOCK, np.int64)
    prm = np.zeros(1)
    for s0 in range(0, N, BLOCK):
        for lane in range(BLOCK):
            s = min(s0 + lane, N - 1)
            seq[lane] = s
            for i in range(n):
                lo[i, lane] = xlo[s, i]
                hi[i, lane] = xhi[s, i]
            for k in range(m):
                ub[k, lane] = u[s, k]
            for k in range(p):
                bl[k, lane] = wlo[s, k]
                bh[k, lane] = whi[s, k]
        _pre(prm, A, seq, 0, ub, aux)
        _emb(prm, lo, hi, ub, aux, bl, bh, res, slo, shi)
        for lane in range(min(BLOCK, N - s0)):
            for i in range(n):
                out_lo[s0 + lane, i] = slo[i, lane]
                out_hi[s0 + lane, i] = shi[i, lane]
'''


def source(system: DeclaredSystem, key: str = "") -> str:
    """The numba source of ``system``'s generated rollout module (see the module
    docstring)."""
    nodes, outputs = _ssa(system.tape)
    frontier = _frontier(nodes, outputs)
    w = _Writer()
    vals: dict[int, _V] = {}
    slot = {k: j for j, k in enumerate(frontier)}
    for k, node in enumerate(nodes):
        if node.op == ca.OP_INPUT:
            arg, comp = node.args
            if arg == 0:
                vals[k] = _V(f"x{comp}l", f"x{comp}h")
            elif arg == 1:
                vals[k] = _V(f"u{comp}", f"u{comp}", point=True)
            else:
                vals[k] = _V(f"w{comp}l", f"w{comp}h")
        elif node.op == ca.OP_CONST:
            vals[k] = _V(_lit(node.const), _lit(node.const), point=True, const=node.const)
        elif k in slot:
            j = slot[k]
            vals[k] = w.pair(f"aux[{2 * j}, lane]", f"aux[{2 * j + 1}, lane]")
        elif node.varying:
            a = [vals[i] for i in node.args]
            vals[k] = (w.unary(node.op, a[0]) if len(a) == 1
                       else w.binary(node.op, a[0], a[1], node.const))
    n, m, p = system.n, system.m, system.p
    body = [f"x{i}l = lo[{i}, lane]" for i in range(n)]
    body += [f"x{i}h = hi[{i}, lane]" for i in range(n)]
    body += [f"u{k} = ub[{k}, lane]" for k in range(m)]
    body += [f"w{k}l = wlo[{k}, lane]" for k in range(p)]
    body += [f"w{k}h = whi[{k}, lane]" for k in range(p)]
    body.append("bad = False")
    body += w.lines
    point = " & ".join([f"(x{i}l == x{i}h)" for i in range(n)]
                       + [f"(w{k}l == w{k}h)" for k in range(p)])
    body.append(f"pt = {point}")
    for i in range(n):
        v = vals[outputs[i]]
        body.append(f"o{i}l = math.nan if bad else {v.lo}")
        body.append(f"o{i}h = math.nan if bad else {v.hi}")
        # a point box in x and w: the decomposition on a point is the middle (declare.d)
        body.append(f"mid{i} = 0.5 * o{i}l + 0.5 * o{i}h")
        body.append(f"slo[{i}, lane] = (mid{i} if pt else o{i}l) - res[{i}]")
        body.append(f"shi[{i}, lane] = (mid{i} if pt else o{i}h) + res[{i}]")
    emb = ["", "", '@njit(cache=True, error_model="numpy", inline="always")',
           "def _emb(prm, lo, hi, ub, aux, wlo, whi, res, slo, shi):",
           f'    """Both corners of eq. (10) for {system.name!r}, every lane of a block."""',
           "    for lane in range(BLOCK):"]
    emb += ["        " + line for line in body]
    head = _HEADER.format(version=CODEGEN_VERSION, name=system.name, key=key,
                          naux=2 * len(frontier))
    return head + "\n".join(emb) + "\n" + _DRIVERS


# ---------------------------------------------------------------------------------------
# Cache, loading and running
# ---------------------------------------------------------------------------------------


def applies(system) -> bool:
    """Whether a generated kernel reproduces ``system``'s certified rollout: a declared
    system whose inclusion is the natural one for every component (``inclusion_mode``
    ``"natural"``, or ``"auto"`` with every component single-use, as the built-ins) and
    whose unknown functions are fed by at most two states (the cell tables)."""
    if not isinstance(system, DeclaredSystem) or len(system.gp_inputs) > 2:
        return False
    mode = system.inclusion_mode
    return mode == "natural" or (mode == "auto" and all(system.single_use))


def cache_root() -> Path:
    """``$SAFEMM_CACHE`` or ``$XDG_CACHE_HOME/safemm`` (default ``~/.cache/safemm``)."""
    env = os.environ.get("SAFEMM_CACHE")
    if env:
        return Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "safemm"


def _file_digest(path: str) -> str:
    with open(path, "rb") as fh:
        return hashlib.sha256(fh.read()).hexdigest()


_SOURCES = None


def cache_key(system: DeclaredSystem) -> str:
    """Hash of the graph (:meth:`~safemm.declare.DeclaredSystem.graph_hash`) with this
    generator's and the rollout skeleton's sources, the block width and numba's
    version."""
    global _SOURCES
    if _SOURCES is None:
        _SOURCES = (_file_digest(__file__), _file_digest(_kernels.__file__))
    text = json.dumps({"graph": system.graph_hash(), "codegen": CODEGEN_VERSION,
                       "sources": _SOURCES, "block": _kernels.BLOCK,
                       "numba": numba.__version__})
    return hashlib.sha256(text.encode()).hexdigest()


@dataclass
class GeneratedKernel:
    """A loaded generated module."""

    key: str
    """Its cache key (:func:`cache_key`)."""
    path: Path
    """The generated source file."""
    module: ModuleType
    """The module (``rollout``, ``slopes``, ``KEY``, ``NAUX``)."""
    origin: str
    """``"generated"`` (written by this process) or ``"disk"`` (found in the cache)."""
    inputs: _InputTerms
    """The input-only terms, evaluated by the numpy tape."""


def _load(path: Path, name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def _write(path: Path, text: str) -> None:
    """Write atomically (a concurrent reader sees the whole file or none)."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.stem, suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def kernel(system: DeclaredSystem) -> GeneratedKernel:
    """The generated kernel of ``system``: from memory, from the disk cache, or generated
    now (written once; numba compiles it at the first rollout and caches the machine code
    beside it).

    Raises
    ------
    ValueError
        When ``system`` is not one the generated kernel applies to (:func:`applies`).
    """
    found = _BY_SYSTEM.get(system)
    if found is not None:
        return found
    if not applies(system):
        raise ValueError(
            f"{getattr(system, 'name', system)!r}: no generated kernel (a declared system "
            "with the natural inclusion and at most two GP inputs is needed)"
        )
    key = cache_key(system)
    with _LOCK:
        found = _BY_KEY.get(key)
        if found is None:
            found = _load_or_generate(system, key)
            _BY_KEY[key] = found
        _BY_SYSTEM[system] = found
    return found


def _load_or_generate(system: DeclaredSystem, key: str) -> GeneratedKernel:
    folder = cache_root() / "kernels"
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        folder = Path(tempfile.gettempdir()) / f"safemm-{os.getuid()}" / "kernels"
        folder.mkdir(parents=True, exist_ok=True)
    name = f"safemm_gen_{key[:24]}"
    path = folder / f"{name}.py"
    origin = "disk"
    if not path.is_file() or f"KEY = {key!r}" not in path.read_text():
        _write(path, source(system, key))
        meta = {"key": key, "graph_hash": system.graph_hash(), "system": system.name,
                "codegen_version": CODEGEN_VERSION}
        _write(folder / f"{name}.json", json.dumps(meta, indent=1) + "\n")
        origin = "generated"
        STATS["generated"] += 1
    else:
        STATS["loaded"] += 1
    module = _load(path, name)
    nodes, outputs = _ssa(system.tape)
    inputs = _InputTerms(system, nodes, _frontier(nodes, outputs))
    return GeneratedKernel(key, path, module, origin, inputs)


def run(system: DeclaredSystem, table, x0lo, x0hi, U, substeps, tau, residual, max_iter,
        guess_pad, contractions):
    """The generated certified rollout of ``system`` (the arguments and results of
    :func:`safemm._kernels.run`)."""
    k = kernel(system)
    U = np.ascontiguousarray(U, dtype=np.float64)
    A = k.inputs(U)
    tab1, tab2 = _kernels.table_args(table)
    out_lo, out_hi, enc_lo, enc_hi, cert = _kernels.outputs(U.shape[0], U.shape[1] * substeps,
                                                            x0lo.shape[0])
    k.module.rollout(np.zeros(1), np.asarray(system.gp_inputs, dtype=np.int64), tab1, tab2, A,
                     np.asarray(x0lo, float), np.asarray(x0hi, float), U, int(substeps),
                     float(tau), np.asarray(residual, float), int(max_iter), float(guess_pad),
                     int(contractions), out_lo, out_hi, enc_lo, enc_hi, cert)
    return out_lo, out_hi, enc_lo, enc_hi, cert


def slopes(system: DeclaredSystem, x_lo, x_hi, u, w_lo, w_hi, residual=None):
    """Both corners of eq. (10) as the generated rollout computes them, for ``(N, n)``
    boxes, ``(N, m)`` inputs and ``(N, p)`` bounds of the unknowns (the twin of
    ``system.d(x_lo, u, w_lo, x_hi, w_hi)`` and ``system.d(x_hi, u, w_hi, x_lo, w_lo)``)."""
    k = kernel(system)
    x_lo, x_hi, u, w_lo, w_hi = (np.ascontiguousarray(a, dtype=np.float64)
                                 for a in (x_lo, x_hi, u, w_lo, w_hi))
    N = x_lo.shape[0]
    A = k.inputs(u[:, None, :])
    res = np.zeros(system.n) if residual is None else np.asarray(residual, float)
    lo = np.empty((N, system.n))
    hi = np.empty((N, system.n))
    if system.p == 0:
        w_lo = w_hi = np.zeros((N, 0))
    k.module.slopes(x_lo, x_hi, u, w_lo, w_hi, A, res, lo, hi)
    return lo, hi
