"""Compiled face slopes of a safety law's closed loop (issue 21: planning in real time).

:class:`~safemm.certify.ReturnCertifier` proves a return by stepping a face-wise tube whose
every sub-step bounds the closed loop ``G = T F(x_e + V z, w)`` over boxes: interval
Jacobians from :class:`~safemm.interval.Dual` arithmetic on centred variables, the law's
sample-and-hold error, and point values on the faces (:meth:`ReturnCertifier._slopes`). In
numpy each such call costs 2-4 ms of interpreter overhead whatever the number of boxes,
and a proof makes hundreds of them in sequence.

On a :class:`~safemm.declare.DeclaredSystem` this module runs the same computation
compiled, for two kinds of law (:func:`compiled_loop`):

- a law generated from the model (:class:`~safemm.autolaw.AutoLaw`: an affine feedback
  under a soft clip), written out here as :mod:`safemm.autolaw` writes it;
- any other law written against ``ops`` that can be traced (:func:`trace`): its ``law``
  and ``closed_loop`` become tapes of the operations :class:`~safemm.interval.Dual` and
  ``DUAL_OPS`` would perform on it, in the same order.

Numba interprets the tapes (the system's casadi tape for ``f``, the law's) with the
operations of :mod:`safemm.interval` one for one: ranges, interval derivatives, the
mean-value intersection of centred values, the ``JUMP`` derivative of undecided steps and
selections. It also computes the sample-and-hold bound as :meth:`ReturnCertifier._sampling`
does, the faces as :meth:`ReturnCertifier._slopes` does, and the cell table's query. The
tapes are data, so one compiled interpreter serves every system and law (cached on disk
by numba; nothing is generated per system).

Same results: every operation is the numpy path's, so the bounds agree with it up to the
order of floating-point sums (a few ulps; ``tests/test_certify_kernel.py`` compares both
paths operation by operation, on random boxes of three generated laws and of the boat's
law, and on whole proofs). Both are padded by :data:`safemm.certify.PAD` for rounding.
Where the numpy path would raise (a division by an interval holding 0, ``sqrt``, ``log``
or ``tan`` outside their domains, an operation on constants only) or substitute the hover
state (an input leaving ``U``), the kernel reports it and the caller runs the numpy path,
which does as before.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
from numba import njit

from safemm._kernels import _bound2

__all__ = ["CompiledLoop", "compiled_loop", "SUPPORTED"]

JUMP = 1e300  # safemm.interval.JUMP
TWO_PI = 2.0 * np.pi
HALF_PI = 0.5 * np.pi

# the interpreter's operation codes
(I_INPUT, I_CONST, I_OUTPUT, I_ASSIGN, I_NEG, I_TWICE, I_SQ, I_INV, I_ADD, I_SUB, I_MUL,
 I_DIV, I_SIN, I_COS, I_TAN, I_TANH, I_SQRT, I_EXP, I_LOG, I_ATAN, I_FABS, I_SIGN, I_FMIN,
 I_FMAX, I_LT, I_LE, I_NOT, I_IFZ, I_SOFTCLIP, I_SSAT, I_IFELSE) = range(31)

_CODES = {
    ca.OP_INPUT: I_INPUT, ca.OP_CONST: I_CONST, ca.OP_OUTPUT: I_OUTPUT,
    ca.OP_ASSIGN: I_ASSIGN, ca.OP_NEG: I_NEG, ca.OP_TWICE: I_TWICE, ca.OP_SQ: I_SQ,
    ca.OP_INV: I_INV, ca.OP_ADD: I_ADD, ca.OP_SUB: I_SUB, ca.OP_MUL: I_MUL, ca.OP_DIV: I_DIV,
    ca.OP_SIN: I_SIN, ca.OP_COS: I_COS, ca.OP_TAN: I_TAN, ca.OP_TANH: I_TANH,
    ca.OP_SQRT: I_SQRT, ca.OP_EXP: I_EXP, ca.OP_LOG: I_LOG, ca.OP_ATAN: I_ATAN,
    ca.OP_FABS: I_FABS, ca.OP_SIGN: I_SIGN, ca.OP_FMIN: I_FMIN, ca.OP_FMAX: I_FMAX,
    ca.OP_LT: I_LT, ca.OP_LE: I_LE, ca.OP_NOT: I_NOT, ca.OP_IF_ELSE_ZERO: I_IFZ,
}
SUPPORTED = frozenset(_CODES)
"""casadi operations the compiled interpreter evaluates (those of
:data:`safemm.declare.FIELD_OPS`)."""

# status of a kernel call
OK, RAISES = 0, 1
# the law: an AutoLaw written out (its affine map and soft clip), or traced to tapes
MODE_AUTO, MODE_TRACED = 0, 1

_J = dict(cache=True, error_model="numpy", nogil=True)


# ---------------------------------------------------------------------------------------
# numpy's elementwise semantics on scalars (NaN propagates through min and max)
# ---------------------------------------------------------------------------------------
@njit(**_J)
def _mn(a, b):
    if a != a or b != b:
        return np.nan
    return a if a < b else b


@njit(**_J)
def _mx(a, b):
    if a != a or b != b:
        return np.nan
    return a if a > b else b


@njit(**_J)
def _imul(alo, ahi, blo, bhi):
    p1, p2, p3, p4 = alo * blo, alo * bhi, ahi * blo, ahi * bhi
    return _mn(_mn(p1, p2), _mn(p3, p4)), _mx(_mx(p1, p2), _mx(p3, p4))


@njit(**_J)
def _abs_range(lo, hi):
    amax = _mx(abs(lo), abs(hi))
    if lo <= 0 and hi >= 0:
        return 0.0, amax
    return _mn(abs(lo), abs(hi)), amax


@njit(**_J)
def _has(lo, hi, phase):
    k = math.ceil((lo - phase) / TWO_PI)
    return phase + TWO_PI * k <= hi


@njit(**_J)
def _sin_range(lo, hi):
    mn = -1.0 if _has(lo, hi, -HALF_PI) else _mn(math.sin(lo), math.sin(hi))
    mx = 1.0 if _has(lo, hi, HALF_PI) else _mx(math.sin(lo), math.sin(hi))
    return mn, mx


@njit(**_J)
def _cos_range(lo, hi):
    mn = -1.0 if _has(lo, hi, np.pi) else _mn(math.cos(lo), math.cos(hi))
    mx = 1.0 if _has(lo, hi, 0.0) else _mx(math.cos(lo), math.cos(hi))
    return mn, mx


@njit(**_J)
def _sign(a):
    if a != a:
        return np.nan
    return 1.0 if a > 0 else (-1.0 if a < 0 else 0.0)


@njit(**_J)
def _soft_clip(v, lim, knee):
    a = abs(v)
    r = lim - knee
    out = a if a <= knee else knee + r * math.tanh((a - knee) / r)
    return _sign(v) * out


@njit(**_J)
def _ssat(v, lo_lim, hi_lim):
    """:meth:`safemm.interval._NumpyOps.ssat` on a number."""
    if v >= 0:
        return hi_lim * math.tanh(v / hi_lim)
    return -lo_lim * math.tanh(v / -lo_lim)


@njit(**_J)
def _ssat_slope(v, lo_lim, hi_lim):
    r = hi_lim if v >= 0 else -lo_lim
    t = math.tanh(v / r)
    return 1.0 - t * t


@njit(**_J)
def _soft_clip_slope(v, lim, knee):
    a = abs(v)
    t = math.tanh(_mx(a - knee, 0.0) / (lim - knee))
    return 1.0 if a <= knee else 1.0 - t * t


# ---------------------------------------------------------------------------------------
# Dual registers: range [lo, hi], interval gradient [glo, ghi] (V columns), centre value c
# (when has_c), kind 0 (a constant, value lo) or 1 (a Dual)
# ---------------------------------------------------------------------------------------
@njit(**_J)
def _centre(o, lo, hi, glo, ghi, rad, V):
    """Dual._new with a centre: the range intersected with the mean-value form."""
    c = o[2]
    spread = 0.0
    for j in range(V):
        spread += _mx(abs(glo[j]), abs(ghi[j])) * rad[j]
    pad = 1e-12 * (1.0 + abs(c) + spread)
    o[0] = _mx(o[0], c - spread - pad)
    o[1] = _mn(o[1], c + spread + pad)


@njit(**_J)
def _dual_tape(tp, src, sg_lo, sg_hi, src_c, rad, V, centred,
               reg, g_lo, g_hi, kind, has_c, t_lo, t_hi, res, res_glo, res_ghi):
    """Run the tape ``tp`` (:func:`_encode`, :func:`trace`) on Dual sources (``src`` ``(S, 3)``: lo, hi, c; ``sg_lo, sg_hi``
    ``(S, V)``; ``src_c`` whether each carries a centre) into the outputs ``res`` ``(n,
    2)`` and ``res_glo, res_ghi`` ``(n, V)``. ``centred``: the variables carry radii
    ``rad`` (:func:`safemm.interval.affine_variables`), else none
    (:func:`safemm.interval.variables`). Returns :data:`OK`, or :data:`RAISES` where the
    numpy path raises."""
    code, out, a0, a1, a2, cst, cst2 = tp
    for k in range(code.shape[0]):
        op = code[k]
        o = out[k]
        if op == I_INPUT:
            s = a0[k]
            reg[o, 0], reg[o, 1], reg[o, 2] = src[s, 0], src[s, 1], src[s, 2]
            for j in range(V):
                g_lo[o, j], g_hi[o, j] = sg_lo[s, j], sg_hi[s, j]
            kind[o], has_c[o] = 1, src_c[s]
            continue
        if op == I_CONST:
            reg[o, 0] = reg[o, 1] = reg[o, 2] = cst[k]
            kind[o], has_c[o] = 0, False
            continue
        if op == I_OUTPUT:
            r = a0[k]
            i = a1[k]
            if kind[r] == 0:
                return RAISES  # a constant output: not a Dual (the numpy path stacks it)
            res[i, 0], res[i, 1] = reg[r, 0], reg[r, 1]
            for j in range(V):
                res_glo[i, j], res_ghi[i, j] = g_lo[r, j], g_hi[r, j]
            continue
        x = a0[k]
        if op in (I_ADD, I_SUB, I_MUL, I_DIV, I_FMIN, I_FMAX, I_LT, I_LE):
            y = a1[k]
            if kind[x] == 0 and kind[y] == 0:
                if op == I_ADD:
                    v = reg[x, 0] + reg[y, 0]
                elif op == I_SUB:
                    v = reg[x, 0] - reg[y, 0]
                elif op == I_MUL:
                    v = reg[x, 0] * reg[y, 0]
                elif op == I_DIV:
                    if reg[y, 0] == 0.0:
                        return RAISES
                    v = reg[x, 0] / reg[y, 0]
                else:
                    return RAISES  # a function of constants only: the numpy path fails
                reg[o, 0] = reg[o, 1] = reg[o, 2] = v
                kind[o], has_c[o] = 0, False
                continue
            st = _binary(op, x, y, reg, g_lo, g_hi, kind, has_c, t_lo, t_hi, rad, V, centred, o)
            if st != OK:
                return st
            continue
        if op == I_IFZ or op == I_IFELSE:
            y = a1[k]
            z = a2[k] if op == I_IFELSE else -1
            if kind[x] == 0 and kind[y] == 0 and (z < 0 or kind[z] == 0):
                return RAISES  # no Dual among the operands: the numpy path fails
            _select(x, y, z, reg, g_lo, g_hi, kind, t_lo, t_hi, V, o, has_c)
            continue
        if kind[x] == 0:
            v = reg[x, 0]
            if op == I_ASSIGN:
                pass
            elif op == I_NEG:
                v = -v
            elif op == I_TWICE:
                v = 2.0 * v
            elif op == I_INV:
                if v == 0.0:
                    return RAISES
                v = 1.0 / v
            elif op == I_NOT:
                v = 1.0 - v
            else:
                return RAISES
            reg[o, 0] = reg[o, 1] = reg[o, 2] = v
            kind[o], has_c[o] = 0, False
            continue
        st = _unary(op, x, reg, g_lo, g_hi, has_c, t_lo, t_hi, rad, V, centred, o, kind,
                    cst[k], cst2[k])
        if st != OK:
            return st
    return OK


@njit(**_J)
def _put(o, lo, hi, c, hc, t_lo, t_hi, reg, g_lo, g_hi, kind, has_c, V):
    reg[o, 0], reg[o, 1], reg[o, 2] = lo, hi, c
    for j in range(V):
        g_lo[o, j], g_hi[o, j] = t_lo[j], t_hi[j]
    kind[o], has_c[o] = 1, hc


@njit(**_J)
def _unary(op, x, reg, g_lo, g_hi, has_c, t_lo, t_hi, rad, V, centred, o, kind, k1, k2):
    """A unary operation on the Dual in register ``x`` into ``o`` (``k1, k2``: the
    constants of ``soft_clip`` and ``ssat``)."""
    lo, hi, c = reg[x, 0], reg[x, 1], reg[x, 2]
    hc = has_c[x]
    if op == I_ASSIGN:
        for j in range(V):
            t_lo[j], t_hi[j] = g_lo[x, j], g_hi[x, j]
        _put(o, lo, hi, c, hc, t_lo, t_hi, reg, g_lo, g_hi, kind, has_c, V)
        return OK
    if op == I_NEG or op == I_NOT:
        for j in range(V):
            t_lo[j], t_hi[j] = -g_hi[x, j], -g_lo[x, j]
        if op == I_NEG:
            _put(o, -hi, -lo, -c, hc, t_lo, t_hi, reg, g_lo, g_hi, kind, has_c, V)
        else:  # 1.0 - c: (-c) + 1.0
            _put(o, -hi + 1.0, -lo + 1.0, -c + 1.0, hc, t_lo, t_hi, reg, g_lo, g_hi, kind,
                 has_c, V)
        return OK
    if op == I_TWICE:
        for j in range(V):
            t_lo[j], t_hi[j] = 2.0 * g_lo[x, j], 2.0 * g_hi[x, j]
        _put(o, 2.0 * lo, 2.0 * hi, 2.0 * c, hc, t_lo, t_hi, reg, g_lo, g_hi, kind, has_c, V)
        return OK
    if op == I_INV:
        return _reciprocal_times(x, 1.0, reg, g_lo, g_hi, has_c, t_lo, t_hi, rad, V, centred,
                                 o, kind)
    if op == I_SIGN:
        decided = lo > 0 or hi < 0
        g = 0.0 if decided else JUMP
        for j in range(V):
            t_lo[j], t_hi[j] = -g, g
        _put(o, _sign(lo), _sign(hi), 0.0, False, t_lo, t_hi, reg, g_lo, g_hi, kind, has_c, V)
        return OK
    # _chain(lo', hi', dlo, dhi, point)
    if op == I_SQ:
        a, b = _abs_range(lo, hi)
        nlo, nhi, dlo, dhi = a * a, b * b, 2.0 * lo, 2.0 * hi
        pc = c * c
    elif op == I_SIN:
        nlo, nhi = _sin_range(lo, hi)
        dlo, dhi = _cos_range(lo, hi)
        pc = math.sin(c)
    elif op == I_COS:
        nlo, nhi = _cos_range(lo, hi)
        slo, shi = _sin_range(lo, hi)
        dlo, dhi = -shi, -slo
        pc = math.cos(c)
    elif op == I_TAN:
        if lo <= -HALF_PI or hi >= HALF_PI:
            return RAISES
        nlo, nhi = math.tan(lo), math.tan(hi)
        a, b = _abs_range(nlo, nhi)
        dlo, dhi = 1.0 + a * a, 1.0 + b * b
        pc = math.tan(c)
    elif op == I_TANH:
        nlo, nhi = math.tanh(lo), math.tanh(hi)
        a, b = _abs_range(nlo, nhi)
        dlo, dhi = 1.0 - b * b, 1.0 - a * a
        pc = math.tanh(c)
    elif op == I_SQRT:
        if lo < 0:
            return RAISES
        nlo, nhi = math.sqrt(lo), math.sqrt(hi)
        dlo = 0.5 / _mx(nhi, 1e-300)
        dhi = 0.5 / _mx(nlo, 1e-300) if nlo > 0 else JUMP
        pc = math.sqrt(c) if c >= 0 else np.nan
    elif op == I_EXP:
        nlo, nhi = math.exp(lo), math.exp(hi)
        dlo, dhi = nlo, nhi
        pc = math.exp(c)
    elif op == I_LOG:
        if lo <= 0:
            return RAISES
        nlo, nhi, dlo, dhi = math.log(lo), math.log(hi), 1.0 / hi, 1.0 / lo
        pc = math.log(c) if c > 0 else (-np.inf if c == 0 else np.nan)
    elif op == I_ATAN:
        a, b = _abs_range(lo, hi)
        nlo, nhi = math.atan(lo), math.atan(hi)
        dlo, dhi = 1.0 / (1.0 + b * b), 1.0 / (1.0 + a * a)
        pc = math.atan(c)
    elif op == I_FABS:
        nlo, nhi = _abs_range(lo, hi)
        dlo = 1.0 if lo >= 0 else -1.0
        dhi = -1.0 if hi <= 0 else 1.0
        pc = abs(c)
    elif op == I_SOFTCLIP:  # DUAL_OPS.soft_clip(a, lim = k1, knee = k2)
        nlo, nhi = _soft_clip(lo, k1, k2), _soft_clip(hi, k1, k2)
        s_lo, s_hi = _soft_clip_slope(lo, k1, k2), _soft_clip_slope(hi, k1, k2)
        dhi = 1.0 if (hi >= -k2 and lo <= k2) else _mx(s_lo, s_hi)
        dlo = _mn(s_lo, s_hi)
        pc = _soft_clip(c, k1, k2)
    elif op == I_SSAT:  # DUAL_OPS.ssat(a, lo_lim = k1, hi_lim = k2)
        nlo, nhi = _ssat(lo, k1, k2), _ssat(hi, k1, k2)
        s_lo, s_hi = _ssat_slope(lo, k1, k2), _ssat_slope(hi, k1, k2)
        dlo = _mn(s_lo, s_hi)
        dhi = 1.0 if (lo <= 0 and hi >= 0) else _mx(s_lo, s_hi)
        pc = _ssat(c, k1, k2)
    else:
        return RAISES
    for j in range(V):
        t_lo[j], t_hi[j] = _imul(dlo, dhi, g_lo[x, j], g_hi[x, j])
    _put(o, nlo, nhi, pc, hc, t_lo, t_hi, reg, g_lo, g_hi, kind, has_c, V)
    if hc and centred:
        _centre(reg[o], nlo, nhi, t_lo, t_hi, rad, V)
    return OK


@njit(**_J)
def _reciprocal_times(x, k, reg, g_lo, g_hi, has_c, t_lo, t_hi, rad, V, centred, o, kind):
    """``reciprocal(x) * k`` (``k`` a number: ``1 / x`` is ``k = 1``)."""
    lo, hi, c = reg[x, 0], reg[x, 1], reg[x, 2]
    hc = has_c[x]
    if lo <= 0 and hi >= 0:
        return RAISES
    rlo, rhi = 1.0 / hi, 1.0 / lo
    s_lo, s_hi = _mn(rlo * rlo, rhi * rhi), _mx(rlo * rlo, rhi * rhi)
    for j in range(V):
        t_lo[j], t_hi[j] = _imul(-s_hi, -s_lo, g_lo[x, j], g_hi[x, j])
    _put(o, rlo, rhi, 1.0 / c, hc, t_lo, t_hi, reg, g_lo, g_hi, kind, has_c, V)
    if hc and centred:
        _centre(reg[o], rlo, rhi, t_lo, t_hi, rad, V)
    _scale(o, k, reg, g_lo, g_hi, V)
    return OK


@njit(**_J)
def _scale(o, k, reg, g_lo, g_hi, V):
    """``Dual * k`` in place (no re-centring, as in :meth:`Dual.__mul__`)."""
    if k >= 0:
        reg[o, 0], reg[o, 1], reg[o, 2] = k * reg[o, 0], k * reg[o, 1], k * reg[o, 2]
        for j in range(V):
            g_lo[o, j], g_hi[o, j] = k * g_lo[o, j], k * g_hi[o, j]
    else:
        lo, hi = reg[o, 0], reg[o, 1]
        reg[o, 0], reg[o, 1], reg[o, 2] = k * hi, k * lo, k * reg[o, 2]
        for j in range(V):
            a, b = g_lo[o, j], g_hi[o, j]
            g_lo[o, j], g_hi[o, j] = k * b, k * a


@njit(**_J)
def _mul(x, y, reg, g_lo, g_hi, has_c, t_lo, t_hi, rad, V, centred, o, kind):
    """``x * y`` of two Duals (:meth:`Dual.__mul__`: ``d(ab) = a db + b da``)."""
    xlo, xhi, ylo, yhi = reg[x, 0], reg[x, 1], reg[y, 0], reg[y, 1]
    lo, hi = _imul(xlo, xhi, ylo, yhi)
    for j in range(V):
        p1, q1 = _imul(xlo, xhi, g_lo[y, j], g_hi[y, j])
        p2, q2 = _imul(ylo, yhi, g_lo[x, j], g_hi[x, j])
        t_lo[j], t_hi[j] = p1 + p2, q1 + q2
    c = reg[x, 2] * reg[y, 2]
    hc = has_c[x] and has_c[y]
    _put(o, lo, hi, c, hc, t_lo, t_hi, reg, g_lo, g_hi, kind, has_c, V)
    if hc and centred:
        _centre(reg[o], lo, hi, t_lo, t_hi, rad, V)


@njit(**_J)
def _binary(op, x, y, reg, g_lo, g_hi, kind, has_c, t_lo, t_hi, rad, V, centred, o):
    """A binary operation with at least one Dual operand."""
    kx, ky = kind[x], kind[y]
    if op == I_MUL and (kx == 0 or ky == 0):
        d, k = (y, reg[x, 0]) if kx == 0 else (x, reg[y, 0])
        for j in range(V):
            t_lo[j], t_hi[j] = g_lo[d, j], g_hi[d, j]
        _put(o, reg[d, 0], reg[d, 1], reg[d, 2], has_c[d], t_lo, t_hi, reg, g_lo, g_hi, kind,
             has_c, V)
        _scale(o, k, reg, g_lo, g_hi, V)
        return OK
    if op == I_DIV:
        if ky == 0:  # x * (1 / k)
            for j in range(V):
                t_lo[j], t_hi[j] = g_lo[x, j], g_hi[x, j]
            _put(o, reg[x, 0], reg[x, 1], reg[x, 2], has_c[x], t_lo, t_hi, reg, g_lo, g_hi,
                 kind, has_c, V)
            if reg[y, 0] == 0.0:
                return RAISES
            _scale(o, 1.0 / reg[y, 0], reg, g_lo, g_hi, V)
            return OK
        if kx == 0:  # reciprocal(y) * k
            return _reciprocal_times(y, reg[x, 0], reg, g_lo, g_hi, has_c, t_lo, t_hi, rad, V,
                                     centred, o, kind)
        # x * reciprocal(y), the reciprocal in the scratch register (the last)
        tmp = reg.shape[0] - 1
        st = _reciprocal_times(y, 1.0, reg, g_lo, g_hi, has_c, t_lo, t_hi, rad, V, centred,
                               tmp, kind)
        if st != OK:
            return st
        _mul(x, tmp, reg, g_lo, g_hi, has_c, t_lo, t_hi, rad, V, centred, o, kind)
        return OK
    if op == I_ADD or op == I_SUB:
        sy = 1.0 if op == I_ADD else -1.0
        if ky == 0:  # x + k, x - k (x + (-k))
            k = sy * reg[y, 0]
            for j in range(V):
                t_lo[j], t_hi[j] = g_lo[x, j], g_hi[x, j]
            _put(o, reg[x, 0] + k, reg[x, 1] + k, reg[x, 2] + k, has_c[x], t_lo, t_hi, reg,
                 g_lo, g_hi, kind, has_c, V)
            return OK
        if kx == 0:  # k + y, k - y ((-y) + k)
            k = reg[x, 0]
            if op == I_ADD:
                for j in range(V):
                    t_lo[j], t_hi[j] = g_lo[y, j], g_hi[y, j]
                _put(o, reg[y, 0] + k, reg[y, 1] + k, reg[y, 2] + k, has_c[y], t_lo, t_hi,
                     reg, g_lo, g_hi, kind, has_c, V)
            else:
                for j in range(V):
                    t_lo[j], t_hi[j] = -g_hi[y, j], -g_lo[y, j]
                _put(o, -reg[y, 1] + k, -reg[y, 0] + k, -reg[y, 2] + k, has_c[y], t_lo, t_hi,
                     reg, g_lo, g_hi, kind, has_c, V)
            return OK
        if op == I_ADD:
            lo, hi = reg[x, 0] + reg[y, 0], reg[x, 1] + reg[y, 1]
            c = reg[x, 2] + reg[y, 2]
            for j in range(V):
                t_lo[j], t_hi[j] = g_lo[x, j] + g_lo[y, j], g_hi[x, j] + g_hi[y, j]
        else:  # x + (-y)
            lo, hi = reg[x, 0] + (-reg[y, 1]), reg[x, 1] + (-reg[y, 0])
            c = reg[x, 2] + (-reg[y, 2])
            for j in range(V):
                t_lo[j], t_hi[j] = g_lo[x, j] + (-g_hi[y, j]), g_hi[x, j] + (-g_lo[y, j])
        hc = has_c[x] and has_c[y]
        _put(o, lo, hi, c, hc, t_lo, t_hi, reg, g_lo, g_hi, kind, has_c, V)
        if hc and centred:
            _centre(reg[o], lo, hi, t_lo, t_hi, rad, V)
        return OK
    # the functions of two arguments: constants become Duals like the other operand
    # (safemm.interval._const_like: zero gradient, a centre when the other has one)
    if kx == 0:
        xlo = xhi = xc = reg[x, 0]
        xhc = has_c[y]
    else:
        xlo, xhi, xc, xhc = reg[x, 0], reg[x, 1], reg[x, 2], has_c[x]
    if ky == 0:
        ylo = yhi = yc = reg[y, 0]
        yhc = has_c[x]
    else:
        ylo, yhi, yc, yhc = reg[y, 0], reg[y, 1], reg[y, 2], has_c[y]
    if op == I_MUL:
        _mul(x, y, reg, g_lo, g_hi, has_c, t_lo, t_hi, rad, V, centred, o, kind)
        return OK
    if op == I_LT or op == I_LE:
        if op == I_LT:
            yes, no = xhi < ylo, xlo >= yhi
        else:
            yes, no = xhi <= ylo, xlo > yhi
        g = 0.0 if (yes or no) else JUMP
        for j in range(V):
            t_lo[j], t_hi[j] = -g, g
        _put(o, 1.0 if yes else 0.0, 0.0 if no else 1.0, 0.0, False, t_lo, t_hi, reg, g_lo,
             g_hi, kind, has_c, V)
        return OK
    # fmin, and fmax = -fmin(-x, -y)
    big = op == I_FMAX
    if big:
        first, second = xlo > yhi, ylo > xhi
    else:
        first, second = xhi < ylo, yhi < xlo
    for j in range(V):
        xgl = g_lo[x, j] if kx == 1 else 0.0
        xgh = g_hi[x, j] if kx == 1 else 0.0
        ygl = g_lo[y, j] if ky == 1 else 0.0
        ygh = g_hi[y, j] if ky == 1 else 0.0
        if first:
            t_lo[j], t_hi[j] = xgl, xgh
        elif second:
            t_lo[j], t_hi[j] = ygl, ygh
        elif big:
            t_lo[j], t_hi[j] = -_mx(-xgl, -ygl), -_mn(-xgh, -ygh)
        else:
            t_lo[j], t_hi[j] = _mn(xgl, ygl), _mx(xgh, ygh)
    if big:
        lo, hi, c = -_mn(-xlo, -ylo), -_mn(-xhi, -yhi), -_mn(-xc, -yc)
    else:
        lo, hi, c = _mn(xlo, ylo), _mn(xhi, yhi), _mn(xc, yc)
    hc = xhc and yhc
    _put(o, lo, hi, c, hc, t_lo, t_hi, reg, g_lo, g_hi, kind, has_c, V)
    if hc and centred:
        _centre(reg[o], lo, hi, t_lo, t_hi, rad, V)
    return OK


@njit(**_J)
def _select(x, y, z, reg, g_lo, g_hi, kind, t_lo, t_hi, V, o, has_c):
    """``if_else(x, y, z)``, or ``if_else_zero(x, y)`` for ``z < 0``:
    :func:`safemm.interval._dual_select` of ``y`` and ``z`` (constants as Duals of zero
    gradient)."""
    one = reg[x, 0] >= 1.0
    zero = reg[x, 1] <= 0.0
    ylo, yhi = reg[y, 0], reg[y, 1]
    zlo, zhi = (reg[z, 0], reg[z, 1]) if z >= 0 else (0.0, 0.0)
    if one:
        lo, hi = ylo, yhi
    elif zero:
        lo, hi = zlo, zhi
    else:
        lo, hi = _mn(ylo, zlo), _mx(yhi, zhi)
    jump = 0.0 if (one or zero) else JUMP
    for j in range(V):
        gl = g_lo[y, j] if kind[y] == 1 else 0.0
        gh = g_hi[y, j] if kind[y] == 1 else 0.0
        zgl = g_lo[z, j] if (z >= 0 and kind[z] == 1) else 0.0
        zgh = g_hi[z, j] if (z >= 0 and kind[z] == 1) else 0.0
        if one:
            t_lo[j], t_hi[j] = gl, gh
        elif zero:
            t_lo[j], t_hi[j] = zgl, zgh
        else:
            t_lo[j], t_hi[j] = _mn(gl, zgl) - jump, _mx(gh, zgh) + jump
    _put(o, lo, hi, 0.0, False, t_lo, t_hi, reg, g_lo, g_hi, kind, has_c, V)


@njit(**_J)
def _point_tape(tp, src, reg, res):
    """The tape on numbers (:data:`safemm.interval.NUMPY_OPS`): ``src`` ``(S,)`` into
    ``res`` ``(n,)``."""
    code, out, a0, a1, a2, cst, cst2 = tp
    for k in range(code.shape[0]):
        op = code[k]
        o = out[k]
        x = a0[k]
        if op == I_INPUT:
            reg[o] = src[x]
        elif op == I_CONST:
            reg[o] = cst[k]
        elif op == I_OUTPUT:
            res[a1[k]] = reg[x]
        else:
            a = reg[x]
            b = reg[a1[k]] if a1[k] >= 0 else 0.0
            if op == I_ASSIGN:
                v = a
            elif op == I_NEG:
                v = -a
            elif op == I_TWICE:
                v = 2.0 * a
            elif op == I_SQ:
                v = a * a
            elif op == I_INV:
                v = 1.0 / a
            elif op == I_ADD:
                v = a + b
            elif op == I_SUB:
                v = a - b
            elif op == I_MUL:
                v = a * b
            elif op == I_DIV:
                v = a / b
            elif op == I_SIN:
                v = math.sin(a)
            elif op == I_COS:
                v = math.cos(a)
            elif op == I_TAN:
                v = math.tan(a)
            elif op == I_TANH:
                v = math.tanh(a)
            elif op == I_SQRT:
                v = math.sqrt(a) if a >= 0 else np.nan
            elif op == I_EXP:
                v = math.exp(a)
            elif op == I_LOG:
                v = math.log(a) if a > 0 else (-np.inf if a == 0 else np.nan)
            elif op == I_ATAN:
                v = math.atan(a)
            elif op == I_FABS:
                v = abs(a)
            elif op == I_SIGN:
                v = _sign(a)
            elif op == I_FMIN:
                v = _mn(a, b)
            elif op == I_FMAX:
                v = _mx(a, b)
            elif op == I_LT:
                v = 1.0 if a < b else 0.0
            elif op == I_LE:
                v = 1.0 if a <= b else 0.0
            elif op == I_NOT:
                v = 1.0 if a == 0 else 0.0
            elif op == I_IFZ:
                v = b if a != 0 else 0.0
            elif op == I_IFELSE:
                v = b if a != 0 else reg[a2[k]]
            elif op == I_SOFTCLIP:
                v = _soft_clip(a, cst[k], cst2[k])
            else:  # I_SSAT
                v = _ssat(a, cst[k], cst2[k])
            reg[o] = v


# ---------------------------------------------------------------------------------------
# The law (safemm.autolaw.AutoLaw) and one box's linearisation (ReturnCertifier._linearised)
# ---------------------------------------------------------------------------------------
@njit(**_J)
def _law_dual(src, sg_lo, sg_hi, src_c, n, m, V, rad, K, base, uc, lim, knee, t_lo, t_hi):
    """AutoLaw.law on the Dual states ``src[:n]`` into ``src[n:n + m]``:
    :func:`safemm.autolaw._affine` (``base - K x``, centred), then the soft clip or,
    inside its knee, the identity, plus the centre of ``U``."""
    allc = True
    for j in range(n):
        allc = allc and src_c[j]
    for i in range(m):
        p_lo = 0.0
        p_hi = 0.0
        q_lo = 0.0
        q_hi = 0.0
        acc = 0.0
        for j in range(n):
            a = -K[i, j]
            pos = a if a > 0 else 0.0
            neg = a if a < 0 else 0.0
            p_lo += pos * src[j, 0]
            p_hi += pos * src[j, 1]
            q_lo += neg * src[j, 1]
            q_hi += neg * src[j, 0]
            acc += a * src[j, 2]
        lo = base[i] + p_lo + q_lo
        hi = base[i] + p_hi + q_hi
        for v in range(V):
            gl = 0.0
            gh = 0.0
            gl2 = 0.0
            gh2 = 0.0
            for j in range(n):
                a = -K[i, j]
                pos = a if a > 0 else 0.0
                neg = a if a < 0 else 0.0
                gl += pos * sg_lo[j, v]
                gl2 += neg * sg_hi[j, v]
                gh += pos * sg_hi[j, v]
                gh2 += neg * sg_lo[j, v]
            t_lo[v], t_hi[v] = gl + gl2, gh + gh2
        s = n + i
        src[s, 0], src[s, 1], src[s, 2] = lo, hi, base[i] + acc
        for v in range(V):
            sg_lo[s, v], sg_hi[s, v] = t_lo[v], t_hi[v]
        src_c[s] = allc
        if allc:
            _centre(src[s], lo, hi, t_lo, t_hi, rad, V)
        lo, hi, c = src[s, 0], src[s, 1], src[s, 2]
        kn = knee[i]
        if not (lo >= -kn and hi <= kn):
            # ops.soft_clip: _chain(clip(lo), clip(hi), its slopes' range)
            L = lim[i]
            s_lo, s_hi = _soft_clip_slope(lo, L, kn), _soft_clip_slope(hi, L, kn)
            dhi = 1.0 if (hi >= -kn and lo <= kn) else _mx(s_lo, s_hi)
            dlo = _mn(s_lo, s_hi)
            nlo, nhi = _soft_clip(lo, L, kn), _soft_clip(hi, L, kn)
            for v in range(V):
                t_lo[v], t_hi[v] = _imul(dlo, dhi, sg_lo[s, v], sg_hi[s, v])
                sg_lo[s, v], sg_hi[s, v] = t_lo[v], t_hi[v]
            src[s, 0], src[s, 1], src[s, 2] = nlo, nhi, _soft_clip(c, L, kn)
            if allc:
                _centre(src[s], nlo, nhi, t_lo, t_hi, rad, V)
        src[s, 0] += uc[i]
        src[s, 1] += uc[i]
        src[s, 2] += uc[i]


@njit(**_J)
def _workspace(n, m, p, R):
    V, S = n + p, n + m + p
    nm = max(n, m)
    return (np.zeros((S, 3)), np.zeros((S, V)), np.zeros((S, V)), np.zeros(S, np.bool_),
            np.zeros(V), np.zeros((R, 3)), np.zeros((R, V)), np.zeros((R, V)),
            np.zeros(R, np.int8), np.zeros(R, np.bool_), np.zeros(V), np.zeros(V),
            np.zeros((nm, 2)), np.zeros((nm, V)), np.zeros((nm, V)),
            np.zeros((S, 3)), np.zeros((S, S)), np.zeros((S, S)), np.zeros(S, np.bool_),
            np.zeros(S), np.zeros((R, S)), np.zeros((R, S)), np.zeros(S), np.zeros(S),
            np.zeros((nm, 2)), np.zeros((nm, S)), np.zeros((nm, S)),
            np.zeros((n, n)), np.zeros((m + n, n)), np.zeros(n), np.zeros(S), np.zeros(R))


@njit(**_J)
def _lin_box(zlo, zhi, wlo, whi, xlo, xhi, P, tapes, ws, jgc, jgr, jwc, jwr, res):
    """One box of :meth:`ReturnCertifier._linearised` into ``jgc, jgr`` ``(n, n)``,
    ``jwc, jwr`` ``(n, p)`` and ``res`` ``(n,)``. Returns ``(status, valid)``; where the
    law's inputs leave ``U`` on the box, :data:`RAISES` (the numpy path then evaluates the
    hover state there, as :meth:`ReturnCertifier._linearised` does)."""
    xe, Vm, Va, T, Ta, K, base, uec, uc, lim, knee, ulo, uhi, dt, resid, mode = P
    sys_tp, law_tp, loop_tp = tapes
    src, sg_lo, sg_hi, src_c, rad, reg, g_lo, g_hi, kind, has_c, t_lo, t_hi = ws[:12]
    fo, fo_lo, fo_hi = ws[12:15]
    n, m = K.shape[1], K.shape[0]
    p = wlo.shape[0]
    V = n + p
    # affine_variables over [zlo, zhi] (safemm.interval)
    for j in range(n):
        rad[j] = 0.5 * (zhi[j] - zlo[j])
    for j in range(p):
        rad[n + j] = 0.5 * (whi[j] - wlo[j])
    for i in range(n):
        xc = 0.0
        xr = 0.0
        for j in range(n):
            xc += (0.5 * (zlo[j] + zhi[j])) * Vm[i, j]
            xr += rad[j] * Va[i, j]
        xc = xe[i] + xc
        src[i, 0], src[i, 1], src[i, 2] = xc - xr, xc + xr, xc
        for j in range(V):
            g = Vm[i, j] if j < n else 0.0
            sg_lo[i, j], sg_hi[i, j] = g, g
        src_c[i] = True
    for j in range(p):
        s = n + m + j
        src[s, 0], src[s, 1], src[s, 2] = wlo[j], whi[j], 0.5 * (wlo[j] + whi[j])
        for q in range(V):
            g = 1.0 if q == n + j else 0.0
            sg_lo[s, q], sg_hi[s, q] = g, g
        src_c[s] = True
    # ``centred`` as a value, not a literal, so that both calls share one compilation
    centred = V > 0
    if mode == MODE_AUTO:
        # AutoLaw: its law written out, then the system's tape on (x, u, w)
        _law_dual(src, sg_lo, sg_hi, src_c, n, m, V, rad, K, base, uc, lim, knee, t_lo, t_hi)
        for i in range(m):
            fo[i, 0], fo[i, 1] = src[n + i, 0], src[n + i, 1]
        loop = sys_tp
    else:
        # a traced law: its tape on x for the inputs' check, then the closed loop's tape
        st = _dual_tape(law_tp, src, sg_lo, sg_hi, src_c, rad, V, centred,
                        reg, g_lo, g_hi, kind, has_c, t_lo, t_hi, fo, fo_lo, fo_hi)
        if st != OK:
            return st, False
        loop = loop_tp
    for i in range(m):
        # the inputs must stay inside U on the box (the plant would clip them); where they
        # do not, the numpy path substitutes the hover state (ReturnCertifier._linearised)
        if not (fo[i, 0] >= ulo[i] and fo[i, 1] <= uhi[i]):
            return RAISES, False
    st = _dual_tape(loop, src, sg_lo, sg_hi, src_c, rad, V, centred,
                    reg, g_lo, g_hi, kind, has_c, t_lo, t_hi, fo, fo_lo, fo_hi)
    if st != OK:
        return st, False
    for i in range(n):
        for k in range(V):
            cc = 0.0
            rr = 0.0
            for j in range(n):
                cc += T[i, j] * (0.5 * (fo_lo[j, k] + fo_hi[j, k]))
                rr += Ta[i, j] * (0.5 * (fo_hi[j, k] - fo_lo[j, k]))
            if k < n:
                jgc[i, k], jgr[i, k] = cc, rr
            else:
                jwc[i, k - n], jwr[i, k - n] = cc, rr
    for i in range(n):
        res[i] = 0.0
    if dt > 0:
        st = _sampling(xlo, xhi, wlo, whi, P, tapes, ws, res)
        if st != OK:
            return st, False
    for i in range(n):
        res[i] = res[i] + resid[i]
    return OK, True


@njit(**_J)
def _sampling(xlo, xhi, wlo, whi, P, tapes, ws, res):
    """:meth:`ReturnCertifier._sampling` on one box: the law's range and slope from
    :meth:`AutoLaw.input_bounds` or from its traced tape on plain variables, then the
    system's tape on ``(x, u, w)``."""
    xe, Vm, Va, T, Ta, K, base, uec, uc, lim, knee, ulo, uhi, dt, resid, mode = P
    sys_tp, law_tp, loop_tp = tapes
    kind, has_c = ws[8], ws[9]
    fo = ws[12]
    src2, s2_lo, s2_hi, s2_c, rad2, g2_lo, g2_hi, t2_lo, t2_hi, f2, f2_lo, f2_hi = ws[15:27]
    mm, lu, v = ws[27], ws[28], ws[29]
    reg = ws[5]
    n, m = K.shape[1], K.shape[0]
    p = wlo.shape[0]
    S = n + m + p
    plain = S < 0  # False, as a value (see _lin_box)
    for s in range(S):
        src2[s, 2] = 0.0
        s2_c[s] = False
        for q in range(S):
            g = 1.0 if q == s else 0.0
            s2_lo[s, q], s2_hi[s, q] = g, g
    for j in range(n):
        src2[j, 0] = xlo[j]
        src2[j, 1] = xhi[j]
    if mode == MODE_AUTO:
        for i in range(m):
            # vc = (u_e - c) - (x_c - x_e) K^T, vr = x_r |K|^T, then the saturation's
            # range and its largest slope over [vc - vr, vc + vr]
            d = 0.0
            vr = 0.0
            for j in range(n):
                d += (0.5 * (src2[j, 0] + src2[j, 1]) - xe[j]) * K[i, j]
                vr += (0.5 * (src2[j, 1] - src2[j, 0])) * abs(K[i, j])
            vc = uec[i] - d
            lo, hi = vc - vr, vc + vr
            kn = knee[i]
            L = lim[i]
            near = _mx(_mn(abs(lo), abs(hi)), 0.0)
            if lo <= 0.0 and hi >= 0.0:
                near = 0.0
            th = math.tanh(_mx(near - kn, 0.0) / (L - kn))
            slope = 1.0 if near <= kn else 1.0 - th * th
            src2[n + i, 0] = _soft_clip(lo, L, kn) + uc[i]
            src2[n + i, 1] = _soft_clip(hi, L, kn) + uc[i]
            for j in range(n):
                lu[i, j] = (1.0 + 1e-12) * slope * abs(K[i, j])
    else:
        # the law on plain variables over the box: its range and |du/dx|
        st = _dual_tape(law_tp, src2, s2_lo, s2_hi, s2_c, rad2, S, plain,
                        reg, g2_lo, g2_hi, kind, has_c, t2_lo, t2_hi, f2, f2_lo, f2_hi)
        if st != OK:
            return st
        for i in range(m):
            src2[n + i, 0], src2[n + i, 1] = f2[i, 0], f2[i, 1]
            for j in range(n):
                lu[i, j] = _mx(abs(f2_lo[i, j]), abs(f2_hi[i, j]))
    for j in range(p):
        src2[n + m + j, 0], src2[n + m + j, 1] = wlo[j], whi[j]
    st = _dual_tape(sys_tp, src2, s2_lo, s2_hi, s2_c, rad2, S, plain,
                    reg, g2_lo, g2_hi, kind, has_c, t2_lo, t2_hi, f2, f2_lo, f2_hi)
    if st != OK:
        return st
    any_m = False
    row_max = 0.0
    for i in range(n):
        row = 0.0
        for j in range(n):
            acc = 0.0
            for k in range(m):
                acc += _mx(abs(f2_lo[i, n + k]), abs(f2_hi[i, n + k])) * lu[k, j]
            mm[i, j] = dt * acc
            row += mm[i, j]
            any_m = any_m or mm[i, j] != 0.0
        row_max = _mx(row_max, row)
    if not any_m:
        return OK
    # |x'| <= |F| + M |x'|: the smallest bound solves (I - M) v = |F| (F's range: fo)
    for i in range(n):
        v[i] = _mx(abs(fo[i, 0]), abs(fo[i, 1]))
        for j in range(n):
            lu[m + i, j] = (1.0 if i == j else 0.0) - mm[i, j]
    ok = row_max < 1.0
    if ok:
        _solve(lu[m:m + n], v, n)
        for i in range(n):
            ok = ok and v[i] >= _mx(abs(fo[i, 0]), abs(fo[i, 1])) - 1e-12
    for i in range(n):
        if ok:
            acc = 0.0
            for j in range(n):
                acc += mm[i, j] * v[j]
            res[i] = acc
        else:
            res[i] = np.inf
    return OK


@njit(**_J)
def _solve(a, b, n):
    """``a x = b`` in place (``b`` becomes ``x``) by Gaussian elimination with partial
    pivoting; ``a = I - M`` with ``M >= 0`` and row sums below 1 is strictly diagonally
    dominant, so it never meets a zero pivot."""
    for col in range(n):
        piv = col
        for r in range(col + 1, n):
            if abs(a[r, col]) > abs(a[piv, col]):
                piv = r
        if piv != col:
            for q in range(n):
                a[col, q], a[piv, q] = a[piv, q], a[col, q]
            b[col], b[piv] = b[piv], b[col]
        for r in range(col + 1, n):
            f = a[r, col] / a[col, col]
            for q in range(col, n):
                a[r, q] -= f * a[col, q]
            b[r] -= f * b[col]
    for r in range(n - 1, -1, -1):
        acc = b[r]
        for q in range(r + 1, n):
            acc -= a[r, q] * b[q]
        b[r] = acc / a[r, r]


@njit(**_J)
def _point_loop(x, w, P, tapes, src, reg, g):
    """The closed loop at a point into ``g`` ``(n,)``: :meth:`AutoLaw.law` with numpy,
    then the system's tape, or the traced closed loop's tape."""
    xe, Vm, Va, T, Ta, K, base, uec, uc, lim, knee, ulo, uhi, dt, resid, mode = P
    sys_tp, law_tp, loop_tp = tapes
    n, m = K.shape[1], K.shape[0]
    p = w.shape[0]
    for j in range(n):
        src[j] = x[j]
    for j in range(p):
        src[n + m + j] = w[j]
    if mode != MODE_AUTO:
        _point_tape(loop_tp, src, reg, g)
        return
    for i in range(m):
        v = uec[i]
        for j in range(n):
            if K[i, j] != 0.0:
                v = (x[j] - xe[j]) * (-K[i, j]) + v
        src[n + i] = _soft_clip(v, lim[i], knee[i]) + uc[i]
    _point_tape(sys_tp, src, reg, g)


@njit(**_J)
def linearised(zlo, zhi, wlo, whi, xlo, xhi, P, tapes, R, valid, jgc, jgr, jwc, jwr, res):
    """:meth:`ReturnCertifier._linearised` over ``N`` boxes (outputs written in place).
    Returns :data:`OK` or :data:`RAISES`."""
    n, m, p = zlo.shape[1], P[5].shape[0], wlo.shape[1]
    ws = _workspace(n, m, p, R)
    for b in range(zlo.shape[0]):
        st, ok = _lin_box(zlo[b], zhi[b], wlo[b], whi[b], xlo[b], xhi[b], P, tapes, ws,
                          jgc[b], jgr[b], jwc[b], jwr[b], res[b])
        if st != OK:
            return st
        valid[b] = ok
    return OK


@njit(**_J)
def _query(tab1, tab2, qlo, qhi, wlo, whi, ia, ib, ik):
    """The cell-table query of :class:`~safemm.tables.TabulatedBound` over one box
    (:func:`safemm._kernels._bound2`, compiled here once)."""
    _bound2(tab1[0], tab1[1], tab1[2], tab1[3], tab2[0], tab2[1], tab1[4], tab1[5], qlo, qhi,
            wlo, whi, ia, ib, ik)


@njit(**_J)
def slopes(zlo, zhi, a, b, tau, query, tab1, tab2, gpi, P, tapes, R, pad, e_lo, e_hi, xlo, xhi,
           wlo, whi, g_l, g_u, valid):
    """:meth:`ReturnCertifier._slopes` over ``N`` boxes: the enclosures ``[e_lo, e_hi]``
    the slopes ``a, b`` imply over ``tau`` (``(N,)``), their ``x`` hulls, the bound of
    ``w`` over them (``query``: from the cell table ``tab1, tab2`` of a
    :class:`~safemm.tables.TabulatedBound`, :func:`safemm._kernels.table_args`; else
    given in ``wlo, whi``), the verified lower and upper face slopes ``g_l, g_u`` and
    where the law's model holds, all written in place. Returns :data:`OK` or
    :data:`RAISES` (also for a NaN or inverted box, which the table's query refuses)."""
    xe, Vm, Va, T, Ta, K = P[:6]
    n, m, p = zlo.shape[1], K.shape[0], wlo.shape[1]
    ws = _workspace(n, m, p, R)
    jgc, jgr = np.zeros((n, n)), np.zeros((n, n))
    jwc, jwr = np.zeros((n, p)), np.zeros((n, p))
    res = np.zeros(n)
    face, rad, xf, g, wc, wr = (np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n),
                                np.zeros(p), np.zeros(p))
    qlo, qhi = np.zeros(2), np.zeros(2)
    ia, ib, ik = np.zeros(2, np.int64), np.zeros(2, np.int64), np.zeros(2, np.int64)
    psrc, preg = ws[30], ws[31]
    for bx in range(zlo.shape[0]):
        t = tau[bx]
        for j in range(n):
            e_lo[bx, j] = zlo[bx, j] + t * _mn(a[bx, j], 0.0)
            e_hi[bx, j] = zhi[bx, j] + t * _mx(b[bx, j], 0.0)
        for i in range(n):  # ReturnCertifier._x_box
            xc = 0.0
            xr = 0.0
            for j in range(n):
                xc += (0.5 * (e_lo[bx, j] + e_hi[bx, j])) * Vm[i, j]
                xr += (0.5 * (e_hi[bx, j] - e_lo[bx, j])) * Va[i, j]
            xc = xe[i] + xc
            xlo[bx, i], xhi[bx, i] = xc - xr, xc + xr
        if query:
            qlo[1] = 0.0
            qhi[1] = 0.0
            for i in range(gpi.shape[0]):
                qlo[i], qhi[i] = xlo[bx, gpi[i]], xhi[bx, gpi[i]]
                if not qlo[i] <= qhi[i]:
                    return RAISES
            _query(tab1, tab2, qlo, qhi, wlo[bx], whi[bx], ia, ib, ik)
        st, ok = _lin_box(e_lo[bx], e_hi[bx], wlo[bx], whi[bx], xlo[bx], xhi[bx], P, tapes, ws,
                          jgc, jgr, jwc, jwr, res)
        if st != OK:
            return st
        valid[bx] = ok
        for k in range(p):
            wc[k] = 0.5 * (wlo[bx, k] + whi[bx, k])
            wr[k] = 0.5 * (whi[bx, k] - wlo[bx, k])
        for f in range(2 * n):
            i = f % n
            lower = f < n
            for j in range(n):
                face[j] = 0.5 * (e_lo[bx, j] + e_hi[bx, j])
                rad[j] = 0.5 * (e_hi[bx, j] - e_lo[bx, j])
            if lower:
                face[i] = zlo[bx, i] + 0.5 * t * a[bx, i]
                rad[i] = 0.5 * t * abs(a[bx, i])
            else:
                face[i] = zhi[bx, i] + 0.5 * t * b[bx, i]
                rad[i] = 0.5 * t * abs(b[bx, i])
            for k in range(n):
                acc = 0.0
                for j in range(n):
                    acc += face[j] * Vm[k, j]
                xf[k] = xe[k] + acc
            _point_loop(xf, wc, P, tapes, psrc, preg, g)
            gz = 0.0
            for k in range(n):
                gz += g[k] * T[i, k]
            spread = 0.0
            for j in range(n):
                spread += (abs(jgc[i, j]) + jgr[i, j]) * rad[j]
            spread_w = 0.0
            for k in range(p):
                spread_w += (abs(jwc[i, k]) + jwr[i, k]) * wr[k]
            res_z = 0.0
            for j in range(n):
                res_z += res[j] * Ta[i, j]
            if lower:
                g_l[bx, i] = gz - spread - spread_w - res_z
            else:
                g_u[bx, i] = gz + spread + spread_w + res_z
        for i in range(n):
            pd = pad * (1.0 + abs(g_l[bx, i]) + abs(g_u[bx, i]))
            g_l[bx, i] -= pd
            g_u[bx, i] += pd
    return OK


@njit(**_J)
def eval_dual(tp, R, src, sg_lo, sg_hi, src_c, rad, centred, n):
    """The tape on Dual sources (see :func:`_dual_tape`), for the tests: ``(status, res,
    res_glo, res_ghi)``."""
    V = sg_lo.shape[1]
    reg, g_lo, g_hi = np.zeros((R, 3)), np.zeros((R, V)), np.zeros((R, V))
    kind, has_c = np.zeros(R, np.int8), np.zeros(R, np.bool_)
    t_lo, t_hi = np.zeros(V), np.zeros(V)
    res, r_lo, r_hi = np.zeros((n, 2)), np.zeros((n, V)), np.zeros((n, V))
    st = _dual_tape(tp, src, sg_lo, sg_hi, src_c, rad, V, centred, reg,
                    g_lo, g_hi, kind, has_c, t_lo, t_hi, res, r_lo, r_hi)
    return st, res, r_lo, r_hi


@njit(**_J)
def eval_point(tp, R, src, n):
    """The tape on numbers (see :func:`_point_tape`), for the tests."""
    res = np.zeros(n)
    _point_tape(tp, src, np.zeros(R), res)
    return res


_NO_TABLE = ((np.zeros(2), np.zeros(2), np.ones(2), np.ones(2, np.int64), np.zeros(1),
              np.zeros(1)), (np.zeros((1, 1, 1, 1, 1)), np.zeros((1, 1, 1, 1, 1))))
"""Table arguments of a kernel call whose bound is not tabulated (never read)."""


# ---------------------------------------------------------------------------------------
# Tapes: a declared system's, and a law's traced
# ---------------------------------------------------------------------------------------
def _tape(rows) -> tuple:
    """Rows ``(code, out, a0, a1, a2, c1, c2)`` as the interpreter's arrays."""
    cols = list(zip(*rows)) if rows else [()] * 7
    ints = tuple(np.ascontiguousarray(np.array(c, np.int64).reshape(-1)) for c in cols[:5])
    return ints + tuple(np.ascontiguousarray(np.array(c, float).reshape(-1)) for c in cols[5:])


def _encode(system):
    """The declared system's tape ``(tape, registers)``, or None when it uses an operation
    outside :data:`SUPPORTED`."""
    offset = (0, system.n, system.n + system.m)
    rows = []
    for ins in system._tape:
        if ins.op not in _CODES:
            return None
        code = _CODES[ins.op]
        if code == I_INPUT:
            rows.append((code, ins.out, offset[ins.args[0]] + ins.args[1], -1, -1, 0.0, 0.0))
        elif code == I_CONST:
            rows.append((code, ins.out, -1, -1, -1, float(ins.const), 0.0))
        elif code == I_OUTPUT:
            rows.append((code, ins.out, ins.args[0], ins.args[1], -1, 0.0, 0.0))
        else:
            args = tuple(ins.args) + (-1, -1)
            rows.append((code, ins.out, args[0], args[1], args[2], 0.0, 0.0))
    return _tape(rows), int(system._eval.n_work)


class _Untraceable(Exception):
    """The law does something a tape cannot record (a branch on a value, an array)."""


class _T:
    """A value of a law being traced: a register of the tape."""

    __slots__ = ("tr", "r")
    __array_ufunc__ = None  # numpy defers to the reflected operations, which refuse arrays

    def __init__(self, tr, r):
        self.tr, self.r = tr, r

    def _bin(self, code, a, b):
        return self.tr.new(code, self.tr.reg(a), self.tr.reg(b))

    def __add__(self, o):
        return self._bin(I_ADD, self, o)

    def __radd__(self, o):
        return self._bin(I_ADD, o, self)

    def __sub__(self, o):
        return self._bin(I_SUB, self, o)

    def __rsub__(self, o):
        return self._bin(I_SUB, o, self)

    def __mul__(self, o):
        return self._bin(I_MUL, self, o)

    def __rmul__(self, o):
        return self._bin(I_MUL, o, self)

    def __truediv__(self, o):
        return self._bin(I_DIV, self, o)

    def __rtruediv__(self, o):
        return self._bin(I_DIV, o, self)

    def __neg__(self):
        return self.tr.new(I_NEG, self.r)

    def __bool__(self):
        raise _Untraceable("a branch on a traced value")


class _Tracer:
    """Records the operations of a law (or closed loop) written against ``ops`` into a
    tape: the operations :class:`~safemm.interval.Dual` and ``DUAL_OPS`` would perform,
    in their order, with Python's numbers folded as Python folds them."""

    def __init__(self):
        self.rows: list = []

    def new(self, code, a0=-1, a1=-1, a2=-1, c1=0.0, c2=0.0) -> _T:
        r = len(self.rows)
        self.rows.append((code, r, a0, a1, a2, float(c1), float(c2)))
        return _T(self, r)

    def reg(self, v) -> int:
        if isinstance(v, _T):
            if v.tr is not self:
                raise _Untraceable("a value of another trace")
            return v.r
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.floating,
                                                                 np.integer)):
            raise _Untraceable(f"a {type(v).__name__} in the law's arithmetic")
        return self.new(I_CONST, c1=float(v)).r

    def traced(self, v) -> int:
        """A register of a Dual operand (a function of numbers only fails in
        ``DUAL_OPS``, so it is not traced)."""
        if not isinstance(v, _T):
            raise _Untraceable("an elementary function of numbers only")
        return self.reg(v)


class _TraceOps:
    """``ops`` for tracing: the functions of :data:`safemm.interval.OPS`."""

    def __init__(self, tr: _Tracer):
        self.tr = tr
        for name, code in (("sin", I_SIN), ("cos", I_COS), ("tan", I_TAN), ("tanh", I_TANH),
                           ("sq", I_SQ), ("sqrt", I_SQRT), ("exp", I_EXP), ("log", I_LOG),
                           ("atan", I_ATAN), ("fabs", I_FABS), ("sign", I_SIGN)):
            setattr(self, name, lambda a, code=code: tr.new(code, tr.traced(a)))
        for name, code in (("fmin", I_FMIN), ("fmax", I_FMAX), ("lt", I_LT), ("le", I_LE)):
            setattr(self, name, lambda a, b, code=code: self._two(code, a, b))

    def _two(self, code, a, b):
        if not (isinstance(a, _T) or isinstance(b, _T)):
            raise _Untraceable("a function of numbers only")
        return self.tr.new(code, self.tr.reg(a), self.tr.reg(b))

    def soft_clip(self, a, lim, knee):
        return self.tr.new(I_SOFTCLIP, self.tr.traced(a), c1=float(lim), c2=float(knee))

    def ssat(self, a, lo_lim, hi_lim):
        return self.tr.new(I_SSAT, self.tr.traced(a), c1=float(lo_lim), c2=float(hi_lim))

    def logic_not(self, c):
        return 1.0 - c

    def if_else(self, c, a, b):
        if not any(isinstance(v, _T) for v in (c, a, b)):
            raise _Untraceable("a selection of numbers only")
        tr = self.tr
        return tr.new(I_IFELSE, tr.reg(c), tr.reg(a), tr.reg(b))

    def if_else_zero(self, c, a):
        if not (isinstance(c, _T) or isinstance(a, _T)):
            raise _Untraceable("a selection of numbers only")
        return self.tr.new(I_IFZ, self.tr.reg(c), self.tr.reg(a))


def trace(fn, n: int, m: int, p: int, with_w: bool):
    """The tape ``(tape, registers)`` of ``fn(x, ops)`` (or ``fn(x, w, ops)`` when
    ``with_w``), its ``x`` the sources ``0 .. n-1`` and its ``w`` the sources
    ``n + m ..``, or None when it cannot be traced."""
    tr = _Tracer()
    xs = [tr.new(I_INPUT, j) for j in range(n)]
    ws = [tr.new(I_INPUT, n + m + j) for j in range(p)]
    try:
        out = list(fn(xs, ws, _TraceOps(tr)) if with_w else fn(xs, _TraceOps(tr)))
        regs = [tr.reg(v) for v in out]
    except Exception:  # anything the tracer cannot follow: the numpy path serves the law
        return None
    rows = tr.rows + [(I_OUTPUT, -1, r, i, -1, 0.0, 0.0) for i, r in enumerate(regs)]
    return _tape(rows), len(tr.rows)


_NO_TABLE = ((np.zeros(2), np.zeros(2), np.ones(2), np.ones(2, np.int64), np.zeros(1),
              np.zeros(1)), (np.zeros((1, 1, 1, 1, 1)), np.zeros((1, 1, 1, 1, 1))))
"""Table arguments of a kernel call whose bound is not tabulated (never read)."""

_NO_TAPE = _tape([])
"""The tape of a part the mode does not use."""


# ---------------------------------------------------------------------------------------
# The face of it
# ---------------------------------------------------------------------------------------
def _own(a, dtype=float) -> np.ndarray:
    """``a`` as a writeable C-contiguous array (a copy when it is not): numba compiles
    a readonly or strided argument apart, about 45 s a signature."""
    return np.require(a, dtype, ["C", "W"])


class CompiledLoop:
    """A law's closed loop, compiled for one :class:`ReturnCertifier` (its coordinates
    ``T``, ``V``). Made by :func:`compiled_loop`."""

    def __init__(self, certifier, mode, tapes, R) -> None:
        law = certifier.safety
        n, m = certifier.system.n, certifier.system.m
        f = _own
        if mode == MODE_AUTO:
            auto = tuple(f(v) for v in law.affine_clip())
        else:
            auto = (np.zeros((m, n)),) + tuple(np.zeros(m) for _ in range(5))
        resid = (np.zeros(n) if certifier.residual is None
                 else np.asarray(certifier.residual, float))
        self.P = (f(certifier.x_e, float), f(certifier.V), f(certifier.Va), f(certifier.T),
                  f(certifier.Ta), *auto, f(certifier.u_lo, float), f(certifier.u_hi, float),
                  float(getattr(law, "sample_dt", 0.0)), f(resid), int(mode))
        self.mode = mode
        self._x_box = certifier._x_box  # the enclosures' x hulls, for a bound not tabulated
        self.tapes, self.R = tapes, int(R) + 1
        self.p = certifier.system.p
        self.gpi = np.asarray(certifier.system.gp_inputs, np.int64)
        self._table = None

    def linearised(self, zlo, zhi, wlo, whi, xlo, xhi):
        """``(valid, jgc, jgr, jwc, jwr, res)`` of :meth:`ReturnCertifier._linearised`,
        or None where the numpy path raises."""
        N, n = zlo.shape
        p = wlo.shape[1]
        valid = np.zeros(N, bool)
        jgc, jgr = np.zeros((N, n, n)), np.zeros((N, n, n))
        jwc, jwr = np.zeros((N, n, p)), np.zeros((N, n, p))
        res = np.zeros((N, n))
        zlo, zhi, wlo, whi, xlo, xhi = (_own(v) for v in (zlo, zhi, wlo, whi, xlo, xhi))
        st = linearised(zlo, zhi, wlo, whi, xlo, xhi, self.P, self.tapes, self.R, valid, jgc,
                        jgr, jwc, jwr, res)
        return None if st != OK else (valid, jgc, jgr, jwc, jwr, res)
    def slopes(self, bound, zlo, zhi, a, b, tau, pad):
        """What :meth:`ReturnCertifier._slopes` returns, ``(g_l, g_u, e_lo, e_hi, x_lo,
        x_hi, valid)``, or None where the numpy path raises."""
        from safemm.tables import TabulatedBound

        N, n = zlo.shape
        tau = _own(np.broadcast_to(np.asarray(tau, float).reshape(-1), (N,)))
        f = _own
        zlo, zhi, a, b = f(zlo), f(zhi), f(a), f(b)
        p = self.p
        e_lo, e_hi, xlo, xhi = (np.empty((N, n)) for _ in range(4))
        g_l, g_u = np.empty((N, n)), np.empty((N, n))
        valid = np.zeros(N, bool)
        query = (isinstance(bound, TabulatedBound) and bound.fallback_lo.shape == (p,)
                 and bound.q == len(self.gpi))
        if query:
            tab1, tab2 = self._tables(bound)
            wlo, whi = np.empty((N, p)), np.empty((N, p))
        else:
            # the bound's own query over the enclosures' hulls, then the kernel
            e_lo = zlo + tau[:, None] * np.minimum(a, 0.0)
            e_hi = zhi + tau[:, None] * np.maximum(b, 0.0)
            x_lo, x_hi = self._x_box(e_lo, e_hi)
            gi = self.gpi
            wlo, whi = (np.array(v, float) for v in bound.box_bounds(  # writeable copies
                x_lo[:, gi], x_hi[:, gi]))
            tab1, tab2 = _NO_TABLE
        st = slopes(zlo, zhi, a, b, tau, query, tab1, tab2, self.gpi, self.P, self.tapes, self.R,
                    float(pad), e_lo, e_hi, xlo, xhi, wlo, whi, g_l, g_u, valid)
        return None if st != OK else (g_l, g_u, e_lo, e_hi, xlo, xhi, valid)

    def _tables(self, bound):
        """The kernels' layout of a tabulated bound (:func:`safemm._kernels.table_args`),
        kept for the last bound."""
        if self._table is None or self._table[0] is not bound:
            from safemm._kernels import table_args

            tab1, tab2 = table_args(bound)
            # owned and contiguous, as the dummy tables are: one compilation serves both
            self._table = (bound, tuple(_own(t, t.dtype) for t in tab1),
                           tuple(_own(t) for t in tab2))
        return self._table[1], self._table[2]


def compiled_loop(certifier) -> CompiledLoop | None:
    """The compiled closed loop of a certifier's feedback law on a declared system, else
    None (the numpy path serves it):

    - an :class:`~safemm.autolaw.AutoLaw` of its own system: its law written out from
      :meth:`~safemm.autolaw.AutoLaw.affine_clip` (not imported here: the generated laws
      use the certifier, which uses this module);
    - any other law without a ``domain`` or ``input_bounds`` whose ``law`` and
      ``closed_loop`` (``open_loop`` under the law when it has one) trace to tapes
      (:func:`trace`: arithmetic and the ``ops`` functions, no branch on a value).

    Every operation of the system's ``f`` must be in :data:`SUPPORTED`."""
    law, system = certifier.safety, certifier.system
    if not hasattr(system, "_tape") or getattr(law, "domain", None) is not None:
        return None
    enc = _encode(system)
    if enc is None:
        return None
    sys_tp, r_sys = enc
    n, m, p = system.n, system.m, system.p
    if hasattr(law, "affine_clip"):  # a generated law (safemm.autolaw.AutoLaw)
        if getattr(law, "system", None) is not system:
            return None
        return CompiledLoop(certifier, MODE_AUTO, (sys_tp, _NO_TAPE, _NO_TAPE), r_sys)
    if hasattr(law, "input_bounds"):
        return None
    law_t = trace(law.law, n, m, p, False)
    open_loop = getattr(law, "open_loop", None)
    if open_loop is not None:
        def loop(x, w, ops):
            return open_loop(x, list(law.law(x, ops)), w, ops)
    else:
        loop = law.closed_loop
    loop_t = trace(loop, n, m, p, True)
    if law_t is None or loop_t is None:
        return None
    return CompiledLoop(certifier, MODE_TRACED, (sys_tp, law_t[0], loop_t[0]),
                        max(r_sys, law_t[1], loop_t[1]))
