"""Compiled face slopes of a generated law's closed loop (issue 21: planning in real time).

:class:`~safemm.certify.ReturnCertifier` proves a return by stepping a face-wise tube whose
every sub-step bounds the closed loop ``G = T F(x_e + V z, w)`` over boxes: interval
Jacobians from :class:`~safemm.interval.Dual` arithmetic on centred variables, the law's
sample-and-hold error, and point values on the faces (:meth:`ReturnCertifier._slopes`). In
numpy each such call costs about a millisecond of interpreter overhead whatever the number
of boxes, and a proof makes hundreds of them in sequence.

For a law generated from a declared model (:class:`~safemm.autolaw.AutoLaw`: an affine
feedback under a soft clip) on a :class:`~safemm.declare.DeclaredSystem`, this module runs
the same computation compiled: the system's instruction tape is interpreted by numba with
the operations of :mod:`safemm.interval` one for one (ranges, interval derivatives, the
mean-value intersection of centred values, the ``JUMP`` derivative of undecided steps and
selections), the law's affine map and soft clip as :mod:`safemm.autolaw` writes them, the
sample-and-hold bound as :meth:`ReturnCertifier._sampling`, and the faces as
:meth:`ReturnCertifier._slopes`. The tape is data, so one compiled interpreter serves every
system (cached on disk by numba; nothing is generated per system).

Same results: every operation is the numpy path's, so the bounds agree with it up to the
order of floating-point sums (a few ulps; ``tests/test_certify_kernel.py`` compares both
paths on random boxes of three generated laws, and the certificates over whole runs). Both
are padded by :data:`safemm.certify.PAD` for rounding. Where the numpy path would raise (a
division by an interval holding 0, ``sqrt``, ``log`` or ``tan`` outside their domains, an
operation on constants only) the kernel reports it and the caller runs the numpy path,
which raises as before.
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
 I_FMAX, I_LT, I_LE, I_NOT, I_IFZ) = range(28)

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
def _dual_tape(code, out, a0, a1, cst, src, sg_lo, sg_hi, src_c, rad, V, centred,
               reg, g_lo, g_hi, kind, has_c, t_lo, t_hi, res, res_glo, res_ghi):
    """Run the tape on Dual sources (``src`` ``(S, 3)``: lo, hi, c; ``sg_lo, sg_hi``
    ``(S, V)``; ``src_c`` whether each carries a centre) into the outputs ``res`` ``(n,
    2)`` and ``res_glo, res_ghi`` ``(n, V)``. ``centred``: the variables carry radii
    ``rad`` (:func:`safemm.interval.affine_variables`), else none
    (:func:`safemm.interval.variables`). Returns :data:`OK`, or :data:`RAISES` where the
    numpy path raises."""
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
        if op == I_IFZ:
            y = a1[k]
            if kind[x] == 0 and kind[y] == 0:
                return RAISES
            _select(x, y, reg, g_lo, g_hi, kind, has_c, t_lo, t_hi, V, o)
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
        st = _unary(op, x, reg, g_lo, g_hi, has_c, t_lo, t_hi, rad, V, centred, o, kind)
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
def _unary(op, x, reg, g_lo, g_hi, has_c, t_lo, t_hi, rad, V, centred, o, kind):
    """A unary operation on the Dual in register ``x`` into ``o``."""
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
def _select(x, y, reg, g_lo, g_hi, kind, has_c, t_lo, t_hi, V, o):
    """``if_else_zero(x, y)``: :func:`safemm.interval._dual_select` of ``y`` and 0."""
    one = reg[x, 0] >= 1.0
    zero = reg[x, 1] <= 0.0
    ylo, yhi = reg[y, 0], reg[y, 1]
    if one:
        lo, hi = ylo, yhi
    elif zero:
        lo, hi = 0.0, 0.0
    else:
        lo, hi = _mn(ylo, 0.0), _mx(yhi, 0.0)
    jump = 0.0 if (one or zero) else JUMP
    for j in range(V):
        gl = g_lo[y, j] if kind[y] == 1 else 0.0
        gh = g_hi[y, j] if kind[y] == 1 else 0.0
        if one:
            t_lo[j], t_hi[j] = gl, gh
        elif zero:
            t_lo[j], t_hi[j] = 0.0, 0.0
        else:
            t_lo[j], t_hi[j] = _mn(gl, 0.0) - jump, _mx(gh, 0.0) + jump
    _put(o, lo, hi, 0.0, False, t_lo, t_hi, reg, g_lo, g_hi, kind, has_c, V)


@njit(**_J)
def _point_tape(code, out, a0, a1, cst, src, reg, res):
    """The tape on numbers (:data:`safemm.interval.NUMPY_OPS`): ``src`` ``(S,)`` into
    ``res`` ``(n,)``."""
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
            else:  # I_IFZ
                v = b if a != 0 else 0.0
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
    return (np.zeros((S, 3)), np.zeros((S, V)), np.zeros((S, V)), np.zeros(S, np.bool_),
            np.zeros(V), np.zeros((R, 3)), np.zeros((R, V)), np.zeros((R, V)),
            np.zeros(R, np.int8), np.zeros(R, np.bool_), np.zeros(V), np.zeros(V),
            np.zeros((n, 2)), np.zeros((n, V)), np.zeros((n, V)),
            np.zeros((S, 3)), np.zeros((S, S)), np.zeros((S, S)), np.zeros(S, np.bool_),
            np.zeros(S), np.zeros((R, S)), np.zeros((R, S)), np.zeros(S), np.zeros(S),
            np.zeros((n, 2)), np.zeros((n, S)), np.zeros((n, S)),
            np.zeros((n, n)), np.zeros((m + n, n)), np.zeros(n), np.zeros(S), np.zeros(R))


@njit(**_J)
def _lin_box(zlo, zhi, wlo, whi, xlo, xhi, P, tape, ws, jgc, jgr, jwc, jwr, res):
    """One box of :meth:`ReturnCertifier._linearised` into ``jgc, jgr`` ``(n, n)``,
    ``jwc, jwr`` ``(n, p)`` and ``res`` ``(n,)``. Returns ``(status, valid)``; where the
    law's inputs leave ``U`` on the box, :data:`RAISES` (the numpy path then evaluates the
    hover state there, as :meth:`ReturnCertifier._linearised` does)."""
    xe, Vm, Va, T, Ta, K, base, uec, uc, lim, knee, ulo, uhi, dt, resid = P
    code, out, a0, a1, cst = tape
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
    _law_dual(src, sg_lo, sg_hi, src_c, n, m, V, rad, K, base, uc, lim, knee, t_lo, t_hi)
    for i in range(m):
        # the soft clip keeps the law inside U (its limit is a share of U's half-range);
        # an input outside it would need the hover-state substitution of the numpy path
        if not (src[n + i, 0] >= ulo[i] and src[n + i, 1] <= uhi[i]):
            return RAISES, False
    # ``centred`` as a value, not a literal, so that both calls share one compilation
    centred = V > 0
    st = _dual_tape(code, out, a0, a1, cst, src, sg_lo, sg_hi, src_c, rad, V, centred,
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
        st = _sampling(xlo, xhi, wlo, whi, P, tape, ws, res)
        if st != OK:
            return st, False
    for i in range(n):
        res[i] = res[i] + resid[i]
    return OK, True


@njit(**_J)
def _sampling(xlo, xhi, wlo, whi, P, tape, ws, res):
    """:meth:`ReturnCertifier._sampling` on one box, the law's range and slope from
    :meth:`AutoLaw.input_bounds`."""
    xe, Vm, Va, T, Ta, K, base, uec, uc, lim, knee, ulo, uhi, dt, resid = P
    code, out, a0, a1, cst = tape
    kind, has_c = ws[8], ws[9]
    fo = ws[12]
    src2, s2_lo, s2_hi, s2_c, rad2, g2_lo, g2_hi, t2_lo, t2_hi, f2, f2_lo, f2_hi = ws[15:27]
    mm, lu, v = ws[27], ws[28], ws[29]
    reg = ws[5]
    n, m = K.shape[1], K.shape[0]
    p = wlo.shape[0]
    S = n + m + p
    for j in range(n):
        src2[j, 0] = xlo[j]
        src2[j, 1] = xhi[j]
    for i in range(m):
        # vc = (u_e - c) - (x_c - x_e) K^T, vr = x_r |K|^T, then the saturation's range
        # and its largest slope over [vc - vr, vc + vr]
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
    for j in range(p):
        src2[n + m + j, 0], src2[n + m + j, 1] = wlo[j], whi[j]
    for s in range(S):
        src2[s, 2] = 0.0
        s2_c[s] = False
        for q in range(S):
            g = 1.0 if q == s else 0.0
            s2_lo[s, q], s2_hi[s, q] = g, g
    plain = S < 0  # False, as a value (see _lin_box)
    st = _dual_tape(code, out, a0, a1, cst, src2, s2_lo, s2_hi, s2_c, rad2, S, plain,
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
def _point_loop(x, w, P, tape, src, reg, g):
    """The closed loop at a point (:meth:`AutoLaw.law` with numpy, then the tape) into
    ``g`` ``(n,)``."""
    xe, Vm, Va, T, Ta, K, base, uec, uc, lim, knee, ulo, uhi, dt, resid = P
    code, out, a0, a1, cst = tape
    n, m = K.shape[1], K.shape[0]
    p = w.shape[0]
    for j in range(n):
        src[j] = x[j]
    for i in range(m):
        v = uec[i]
        for j in range(n):
            if K[i, j] != 0.0:
                v = (x[j] - xe[j]) * (-K[i, j]) + v
        src[n + i] = _soft_clip(v, lim[i], knee[i]) + uc[i]
    for j in range(p):
        src[n + m + j] = w[j]
    _point_tape(code, out, a0, a1, cst, src, reg, g)


@njit(**_J)
def linearised(zlo, zhi, wlo, whi, xlo, xhi, P, tape, R, valid, jgc, jgr, jwc, jwr, res):
    """:meth:`ReturnCertifier._linearised` over ``N`` boxes (outputs written in place).
    Returns :data:`OK` or :data:`RAISES`."""
    n, m, p = zlo.shape[1], P[5].shape[0], wlo.shape[1]
    ws = _workspace(n, m, p, R)
    for b in range(zlo.shape[0]):
        st, ok = _lin_box(zlo[b], zhi[b], wlo[b], whi[b], xlo[b], xhi[b], P, tape, ws,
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
def slopes(zlo, zhi, a, b, tau, query, tab1, tab2, gpi, P, tape, R, pad, e_lo, e_hi, xlo, xhi,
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
        st, ok = _lin_box(e_lo[bx], e_hi[bx], wlo[bx], whi[bx], xlo[bx], xhi[bx], P, tape, ws,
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
            _point_loop(xf, wc, P, tape, psrc, preg, g)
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
def eval_dual(tape, R, src, sg_lo, sg_hi, src_c, rad, centred, n):
    """The tape on Dual sources (see :func:`_dual_tape`), for the tests: ``(status, res,
    res_glo, res_ghi)``."""
    code, out, a0, a1, cst = tape
    V = sg_lo.shape[1]
    reg, g_lo, g_hi = np.zeros((R, 3)), np.zeros((R, V)), np.zeros((R, V))
    kind, has_c = np.zeros(R, np.int8), np.zeros(R, np.bool_)
    t_lo, t_hi = np.zeros(V), np.zeros(V)
    res, r_lo, r_hi = np.zeros((n, 2)), np.zeros((n, V)), np.zeros((n, V))
    st = _dual_tape(code, out, a0, a1, cst, src, sg_lo, sg_hi, src_c, rad, V, centred, reg,
                    g_lo, g_hi, kind, has_c, t_lo, t_hi, res, r_lo, r_hi)
    return st, res, r_lo, r_hi


@njit(**_J)
def eval_point(tape, R, src, n):
    """The tape on numbers (see :func:`_point_tape`), for the tests."""
    code, out, a0, a1, cst = tape
    res = np.zeros(n)
    _point_tape(code, out, a0, a1, cst, src, np.zeros(R), res)
    return res


_NO_TABLE = ((np.zeros(2), np.zeros(2), np.ones(2), np.ones(2, np.int64), np.zeros(1),
              np.zeros(1)), (np.zeros((1, 1, 1, 1, 1)), np.zeros((1, 1, 1, 1, 1))))
"""Table arguments of a kernel call whose bound is not tabulated (never read)."""


# ---------------------------------------------------------------------------------------
# The face of it
# ---------------------------------------------------------------------------------------
class CompiledLoop:
    """A generated law's closed loop, compiled for one :class:`ReturnCertifier` (its
    coordinates ``T``, ``V``). Made by :func:`compiled_loop`."""

    def __init__(self, certifier, tape) -> None:
        law = certifier.safety
        c = np.asarray(law.u_center, float)
        lim = np.asarray(law.u_limit, float)
        from safemm.autolaw import KNEE

        K = np.ascontiguousarray(law.K, float)
        x_e = np.asarray(law.x_e, float)
        n = certifier.system.n
        resid = (np.zeros(n) if certifier.residual is None
                 else np.asarray(certifier.residual, float))
        f = np.ascontiguousarray
        self.P = (f(certifier.x_e, float), f(certifier.V), f(certifier.Va), f(certifier.T),
                  f(certifier.Ta), K, f(law.u_e - c + K @ x_e), f(law.u_e - c), f(c), f(lim),
                  f(KNEE * lim), f(certifier.u_lo, float), f(certifier.u_hi, float),
                  float(getattr(law, "sample_dt", 0.0)), f(resid))
        self.tape, self.R = tape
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
        st = linearised(zlo, zhi, wlo, whi, xlo, xhi, self.P, self.tape, self.R, valid, jgc,
                        jgr, jwc, jwr, res)
        return None if st != OK else (valid, jgc, jgr, jwc, jwr, res)

    def slopes(self, bound, zlo, zhi, a, b, tau, pad):
        """What :meth:`ReturnCertifier._slopes` returns, ``(g_l, g_u, e_lo, e_hi, x_lo,
        x_hi, valid)``, or None where the numpy path raises."""
        from safemm.tables import TabulatedBound

        N, n = zlo.shape
        tau = np.ascontiguousarray(np.broadcast_to(np.asarray(tau, float).reshape(-1), (N,)))
        f = np.ascontiguousarray
        zlo, zhi, a, b = f(zlo, float), f(zhi, float), f(a, float), f(b, float)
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
            c, r = 0.5 * (e_lo + e_hi), 0.5 * (e_hi - e_lo)
            xc = self.P[0] + c @ self.P[1].T
            xr = r @ self.P[2].T
            gi = self.gpi
            wlo, whi = (np.array(v, float) for v in bound.box_bounds(  # writeable copies
                (xc - xr)[:, gi], (xc + xr)[:, gi]))
            tab1, tab2 = _NO_TABLE
        st = slopes(zlo, zhi, a, b, tau, query, tab1, tab2, self.gpi, self.P, self.tape, self.R,
                    float(pad), e_lo, e_hi, xlo, xhi, wlo, whi, g_l, g_u, valid)
        return None if st != OK else (g_l, g_u, e_lo, e_hi, xlo, xhi, valid)

    def _tables(self, bound):
        """The kernels' layout of a tabulated bound (:func:`safemm._kernels.table_args`),
        kept for the last bound."""
        if self._table is None or self._table[0] is not bound:
            from safemm._kernels import table_args

            self._table = (bound, *table_args(bound))
        return self._table[1], self._table[2]


def _encode(system):
    """The declared system's tape as the interpreter's arrays, or None when it uses an
    operation outside :data:`SUPPORTED`."""
    offset = (0, system.n, system.n + system.m)
    rows = []
    for ins in system._tape:
        if ins.op not in _CODES:
            return None
        code = _CODES[ins.op]
        if code == I_INPUT:
            rows.append((code, ins.out, offset[ins.args[0]] + ins.args[1], -1, 0.0))
        elif code == I_CONST:
            rows.append((code, ins.out, -1, -1, float(ins.const)))
        elif code == I_OUTPUT:
            rows.append((code, ins.out, ins.args[0], ins.args[1], 0.0))
        else:
            args = tuple(ins.args) + (-1,)
            rows.append((code, ins.out, args[0], args[1], 0.0))
    cols = list(zip(*rows))
    tape = tuple(np.ascontiguousarray(np.array(c, np.int64)) for c in cols[:4]) + (
        np.ascontiguousarray(np.array(cols[4], float)),)
    return tape, int(system._eval.n_work) + 1


def compiled_loop(certifier) -> CompiledLoop | None:
    """The compiled closed loop of a certifier whose law is an
    :class:`~safemm.autolaw.AutoLaw` of its declared system (no ``domain``, every
    operation of ``f`` in :data:`SUPPORTED`), else None (the numpy path serves it)."""
    from safemm.autolaw import AutoLaw

    law, system = certifier.safety, certifier.system
    if not isinstance(law, AutoLaw) or law.system is not system:
        return None
    if getattr(law, "domain", None) is not None or not hasattr(system, "_tape"):
        return None
    enc = _encode(system)
    return None if enc is None else CompiledLoop(certifier, enc)
