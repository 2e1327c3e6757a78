"""Declared systems: dynamics written once with casadi, a sound inclusion derived from the
graph (issue 12).

A user declares states, inputs and unknown functions with names and units, which states
feed each unknown function, the input box ``U`` and the vector field ``f(x, u, w)`` of
eq. (2) as an ordinary Python function of casadi symbols::

    import casadi as ca
    from safemm.declare import declare

    boat = declare(
        "boat",
        states={"x": "m", "y": "m", "psi": "rad"},
        inputs={"v": "m/s", "r": "rad/s"},
        unknowns={"c": ("m/s", ("y",))},            # current, a function of y
        input_box=([0.0, -0.5], [2.0, 0.5]),
        f=lambda x, u, w: [u[0] * ca.cos(x[2]), u[0] * ca.sin(x[2]) + w[0], u[1]],
    )

``f`` is traced once to a casadi ``SX`` graph; its instruction list (every elementary
operation in order) is compiled to a small tape that is evaluated

- on points (:meth:`DeclaredSystem.f`, vectorised over numpy arrays), and
- on boxes (:meth:`DeclaredSystem.inclusion`): an interval inclusion
  ``F([x_lo, x_hi], u, [w_lo, w_hi]) ⊇ {f(x, u, w)}`` built from tight elementary ranges
  (the natural interval extension), optionally intersected with the centred
  (mean-value) form ``f(c) + J(B) (B - c)`` whose interval Jacobian ``J(B)`` comes from
  forward-mode interval derivatives along the same tape.

Soundness rests on three facts. (i) Every elementary range below is the exact range of the
operation over its argument intervals (sin/cos over arbitrary intervals, monotone
functions at their endpoints, even functions through ``|x|``, products from the four
corner products, quotients only for divisors that exclude 0), so by induction over the
tape every register holds an interval containing every value the sub-expression takes on
the box (Moore's inclusion theorem). (ii) Floating-point rounding is made outward: every
result is widened by one ulp per endpoint after the correctly rounded IEEE operations
(``+ - * /`` and ``sqrt``), by ``LIBM_ULPS`` ulps after library functions (exp, log, sin,
tan, pow, ...), whose float64 errors are below that bound; the ranges of sin, cos, tanh,
erf, ... are then clipped to their mathematical bounds (which is still sound). (iii) The
centred form is the mean-value theorem (for Lipschitz operations such as ``fabs``,
``fmin``, ``fmax``, Lebourg's with Clarke gradients, whose hull the interval derivative
encloses); an operation that is discontinuous inside a box (a comparison, ``sign``,
``if_else`` with an undecided condition) gives that box an unbounded derivative, so the
centred form falls back to the natural inclusion there.

Operations outside the supported set, a divisor (or ``log``, ``sqrt``, ``tan``, ...
argument) whose interval leaves the operation's domain, and NaN are errors that name the
operation and the sub-expression.

The inclusion is a *full-box* one: the lower corner bounds ``f_i`` over the whole box,
including ``x_i``. That is what the frozen-slope step of :mod:`safemm.reach` needs, so a
declared system may have ``f_i`` depend on ``x_i`` (drag, friction) and still be
integrated soundly. For a system where no ``f_i`` depends on ``x_i`` (the built-in car and
quadrotor) the full-box bound is exactly the decomposition of eq. (10) evaluated at the
corners, so nothing is lost there.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np
from scipy.special import erf as _np_erf

from safemm.box import Box
from safemm.systems import CarParams, QuadParams, System, _Dims

__all__ = [
    "DeclaredSystem",
    "DomainError",
    "declare",
    "declare_car",
    "declare_quadrotor",
    "load_system",
    "SUPPORTED_OPS",
    "INCLUSIONS",
    "LIBM_ULPS",
]

FIELD_OPS = ("assign", "neg", "twice", "sq", "inv", "add", "sub", "mul", "div", "sin",
             "cos", "tan", "tanh", "sqrt", "exp", "log", "atan", "fabs", "sign", "fmin",
             "fmax", "lt", "le", "not", "if_else_zero")
"""Operations :meth:`DeclaredSystem.field` evaluates (the arithmetic, and the functions
of both :mod:`safemm.interval` ``ops`` namespaces): what a closed loop certified by
:mod:`safemm.certify` may use in ``f``."""

LIBM_ULPS = 4
"""Outward widening, in ulps per endpoint, after a library function (exp, log, sin, cos,
tan, atan, pow, ...). numpy's float64 implementations of these are documented within
4 ulp (most within 1); the correctly rounded ``+ - * /`` and ``sqrt`` are widened by 1."""

INCLUSIONS = ("auto", "natural", "centred", "both")
"""Choices of :attr:`DeclaredSystem.inclusion_mode`."""

_TWO_PI = 2.0 * math.pi
_HALF_PI = 0.5 * math.pi
_OP_NAMES = {getattr(ca, n): n for n in dir(ca) if n.startswith("OP_")}

_UNARY = {
    ca.OP_NEG, ca.OP_TWICE, ca.OP_SQ, ca.OP_SQRT, ca.OP_EXP, ca.OP_EXPM1, ca.OP_LOG,
    ca.OP_LOG1P, ca.OP_SIN, ca.OP_COS, ca.OP_TAN, ca.OP_ASIN, ca.OP_ACOS, ca.OP_ATAN,
    ca.OP_SINH, ca.OP_COSH, ca.OP_TANH, ca.OP_ASINH, ca.OP_ACOSH, ca.OP_ATANH, ca.OP_ERF,
    ca.OP_INV, ca.OP_FABS, ca.OP_SIGN, ca.OP_NOT, ca.OP_ASSIGN,
}
_BINARY = {
    ca.OP_ADD, ca.OP_SUB, ca.OP_MUL, ca.OP_DIV, ca.OP_FMIN, ca.OP_FMAX, ca.OP_POW,
    ca.OP_CONSTPOW, ca.OP_LT, ca.OP_LE, ca.OP_EQ, ca.OP_NE, ca.OP_AND, ca.OP_OR,
    ca.OP_IF_ELSE_ZERO,
}
SUPPORTED_OPS = tuple(sorted(_OP_NAMES[o][3:].lower() for o in _UNARY | _BINARY))
"""Names of the casadi operations the inclusion supports."""

# point evaluation (numpy) and symbolic re-evaluation (casadi, for messages)
_POINT = {
    ca.OP_ASSIGN: (lambda a: a, lambda a: a),
    ca.OP_NEG: (np.negative, lambda a: -a),
    ca.OP_TWICE: (lambda a: 2.0 * a, lambda a: 2 * a),
    ca.OP_SQ: (np.square, lambda a: a * a),
    ca.OP_SQRT: (np.sqrt, ca.sqrt),
    ca.OP_EXP: (np.exp, ca.exp),
    ca.OP_EXPM1: (np.expm1, ca.expm1),
    ca.OP_LOG: (np.log, ca.log),
    ca.OP_LOG1P: (np.log1p, ca.log1p),
    ca.OP_SIN: (np.sin, ca.sin),
    ca.OP_COS: (np.cos, ca.cos),
    ca.OP_TAN: (np.tan, ca.tan),
    ca.OP_ASIN: (np.arcsin, ca.asin),
    ca.OP_ACOS: (np.arccos, ca.acos),
    ca.OP_ATAN: (np.arctan, ca.atan),
    ca.OP_SINH: (np.sinh, ca.sinh),
    ca.OP_COSH: (np.cosh, ca.cosh),
    ca.OP_TANH: (np.tanh, ca.tanh),
    ca.OP_ASINH: (np.arcsinh, ca.asinh),
    ca.OP_ACOSH: (np.arccosh, ca.acosh),
    ca.OP_ATANH: (np.arctanh, ca.atanh),
    ca.OP_ERF: (_np_erf, ca.erf),
    ca.OP_INV: (lambda a: 1.0 / a, lambda a: 1 / a),
    ca.OP_FABS: (np.abs, ca.fabs),
    ca.OP_SIGN: (np.sign, ca.sign),
    ca.OP_NOT: (lambda a: (a == 0).astype(float), ca.logic_not),
    ca.OP_ADD: (np.add, lambda a, b: a + b),
    ca.OP_SUB: (np.subtract, lambda a, b: a - b),
    ca.OP_MUL: (np.multiply, lambda a, b: a * b),
    ca.OP_DIV: (np.divide, lambda a, b: a / b),
    ca.OP_FMIN: (np.fmin, ca.fmin),
    ca.OP_FMAX: (np.fmax, ca.fmax),
    ca.OP_POW: (np.power, ca.power),
    ca.OP_CONSTPOW: (np.power, ca.constpow),
    ca.OP_LT: (lambda a, b: (a < b).astype(float), lambda a, b: a < b),
    ca.OP_LE: (lambda a, b: (a <= b).astype(float), lambda a, b: a <= b),
    ca.OP_EQ: (lambda a, b: (a == b).astype(float), lambda a, b: a == b),
    ca.OP_NE: (lambda a, b: (a != b).astype(float), lambda a, b: a != b),
    ca.OP_AND: (lambda a, b: ((a != 0) & (b != 0)).astype(float), ca.logic_and),
    ca.OP_OR: (lambda a, b: ((a != 0) | (b != 0)).astype(float), ca.logic_or),
    ca.OP_IF_ELSE_ZERO: (lambda c, a: np.where(c != 0, a, 0.0), lambda c, a: ca.if_else(c, a, 0)),
}

# operations that are continuous everywhere (a mean-value form applies with Clarke
# gradients); the others are piecewise constant or switch
_CONTINUOUS = (_UNARY | _BINARY) - {
    ca.OP_SIGN, ca.OP_NOT, ca.OP_LT, ca.OP_LE, ca.OP_EQ, ca.OP_NE, ca.OP_AND, ca.OP_OR,
    ca.OP_IF_ELSE_ZERO,
}


# ---------------------------------------------------------------------------------------
# Outward rounding and elementary ranges
# ---------------------------------------------------------------------------------------


def _widen(lo, hi, ulps):
    """Move ``lo`` down and ``hi`` up by ``ulps`` units in the last place (infinite
    endpoints stay)."""
    if ulps == 0:
        return lo, hi
    with np.errstate(invalid="ignore"):
        slo = np.spacing(np.abs(lo))
        shi = np.spacing(np.abs(hi))
    lo = np.where(np.isfinite(lo), lo - ulps * slo, lo)
    hi = np.where(np.isfinite(hi), hi + ulps * shi, hi)
    return lo, hi


def _abs_range(lo, hi):
    """Range of ``|a|`` over ``[lo, hi]``."""
    amin = np.where((lo <= 0) & (hi >= 0), 0.0, np.minimum(np.abs(lo), np.abs(hi)))
    return amin, np.maximum(np.abs(lo), np.abs(hi))


def _has(lo, hi, phase):
    """Whether ``phase + 2 pi k`` lies in ``[lo, hi]`` for some integer ``k`` (an
    unbounded interval always contains one)."""
    with np.errstate(invalid="ignore"):
        k = np.ceil((lo - phase) / _TWO_PI)
        hit = phase + _TWO_PI * k <= hi
    return hit | ~np.isfinite(lo) | ~np.isfinite(hi)


def _sin_range(lo, hi):
    with np.errstate(invalid="ignore"):
        s_lo, s_hi = np.sin(lo), np.sin(hi)
    mn = np.where(_has(lo, hi, -_HALF_PI), -1.0, np.fmin(s_lo, s_hi))
    mx = np.where(_has(lo, hi, _HALF_PI), 1.0, np.fmax(s_lo, s_hi))
    return mn, mx


def _cos_range(lo, hi):
    with np.errstate(invalid="ignore"):
        c_lo, c_hi = np.cos(lo), np.cos(hi)
    mn = np.where(_has(lo, hi, math.pi), -1.0, np.fmin(c_lo, c_hi))
    mx = np.where(_has(lo, hi, 0.0), 1.0, np.fmax(c_lo, c_hi))
    return mn, mx


def _imul(alo, ahi, blo, bhi):
    """Range of ``a * b`` (corner products; ``0 * inf`` taken as 0, the set-based rule)."""
    ps = []
    with np.errstate(invalid="ignore"):
        for p in (alo * blo, alo * bhi, ahi * blo, ahi * bhi):
            ps.append(np.where(np.isnan(p), 0.0, p))
    return (np.minimum(np.minimum(ps[0], ps[1]), np.minimum(ps[2], ps[3])),
            np.maximum(np.maximum(ps[0], ps[1]), np.maximum(ps[2], ps[3])))


class DomainError(ValueError):
    """An argument interval leaves an operation's domain (a divisor holding 0, ``log`` of
    an interval reaching 0, ``tan`` across a pole, ...)."""


def _inc(fn):
    """Range of a non-decreasing function: its endpoint values."""
    def rng(lo, hi):
        with np.errstate(all="ignore"):
            return fn(lo), fn(hi)
    return rng


def _even(fn):
    """Range of ``fn(|x|)`` for ``fn`` non-decreasing on ``[0, inf)``."""
    def rng(lo, hi):
        amin, amax = _abs_range(lo, hi)
        with np.errstate(all="ignore"):
            return fn(amin), fn(amax)
    return rng


def _even_dec(fn):
    """Range of ``fn(|x|)`` for ``fn`` non-increasing on ``[0, inf)``."""
    def rng(lo, hi):
        amin, amax = _abs_range(lo, hi)
        with np.errstate(all="ignore"):
            return fn(amax), fn(amin)
    return rng


def _dec(fn):
    """Range of a non-increasing function."""
    def rng(lo, hi):
        with np.errstate(all="ignore"):
            return fn(hi), fn(lo)
    return rng


def _const(c):
    def rng(lo, _hi):
        v = np.full(np.shape(lo), float(c))
        return v, v
    return rng


def _neg_of(rng_fn):
    def rng(lo, hi):
        a, b = rng_fn(lo, hi)
        return -b, -a
    return rng


def _tanh_d(lo, hi):
    tmin, tmax = _even(np.tanh)(lo, hi)
    return 1.0 - tmax * tmax, 1.0 - tmin * tmin


def _tan_d(lo, hi):
    with np.errstate(all="ignore"):
        tmin, tmax = _abs_range(np.tan(lo), np.tan(hi))
    return 1.0 + tmin * tmin, 1.0 + tmax * tmax


def _fabs_d(lo, hi):
    return np.where(lo >= 0, 1.0, -1.0), np.where(hi <= 0, -1.0, 1.0)


def _sign_range(lo, hi):
    return np.sign(lo), np.sign(hi)


def _not_range(lo, hi):
    zero = (lo == 0) & (hi == 0)
    excl = (lo > 0) | (hi < 0)
    return np.where(zero, 1.0, 0.0), np.where(excl, 0.0, 1.0)


def _jump_d(lo, hi):
    """Derivative range of a piecewise-constant operation that jumps at 0: zero where the
    interval excludes 0, unbounded where it holds it."""
    at = (lo <= 0) & (hi >= 0)
    return np.where(at, -np.inf, 0.0), np.where(at, np.inf, 0.0)


def _tan_crosses(lo, hi):
    """Whether ``[lo, hi]`` holds a pole ``pi/2 + k pi`` of ``tan``: it does when it is at
    least ``pi`` wide, when the endpoints lie in different branches, or when ``tan`` is
    not ordered at its endpoints (an interval narrower than ``pi`` that crosses one pole
    has ``tan(hi) = tan(hi - pi) < tan(lo)``; this catches a pole missed by rounding)."""
    with np.errstate(all="ignore"):
        branch = np.floor((lo + _HALF_PI) / math.pi) != np.floor((hi + _HALF_PI) / math.pi)
        return (~np.isfinite(lo) | ~np.isfinite(hi) | (hi - lo >= math.pi) | branch
                | (np.tan(hi) < np.tan(lo)))


def _dom(cond_bad, text):
    """Domain check: ``cond_bad(lo, hi)`` marks the boxes outside the domain."""
    return cond_bad, text


# op -> (range, derivative range, ulps, domain check or None)
_UNARY_TABLE = {
    ca.OP_ASSIGN: (lambda lo, hi: (lo, hi), _const(1.0), 0, None),
    ca.OP_NEG: (lambda lo, hi: (-hi, -lo), _const(-1.0), 0, None),
    ca.OP_TWICE: (lambda lo, hi: (2.0 * lo, 2.0 * hi), _const(2.0), 0, None),
    ca.OP_SQ: (_even(np.square), lambda lo, hi: (2.0 * lo, 2.0 * hi), 1, None),
    ca.OP_SQRT: (_inc(np.sqrt), _dec(lambda a: 0.5 / np.sqrt(a)), 1,
                 _dom(lambda lo, hi: lo < 0, "sqrt of an interval reaching below 0")),
    ca.OP_EXP: (_inc(np.exp), _inc(np.exp), LIBM_ULPS, None),
    ca.OP_EXPM1: (_inc(np.expm1), _inc(np.exp), LIBM_ULPS, None),
    ca.OP_LOG: (_inc(np.log), _dec(lambda a: 1.0 / a), LIBM_ULPS,
                _dom(lambda lo, hi: lo <= 0, "log of an interval reaching 0")),
    ca.OP_LOG1P: (_inc(np.log1p), _dec(lambda a: 1.0 / (1.0 + a)), LIBM_ULPS,
                  _dom(lambda lo, hi: lo <= -1, "log1p of an interval reaching -1")),
    ca.OP_SIN: (_sin_range, _cos_range, LIBM_ULPS, None),
    ca.OP_COS: (_cos_range, _neg_of(_sin_range), LIBM_ULPS, None),
    ca.OP_TAN: (_inc(np.tan), _tan_d, LIBM_ULPS,
                _dom(lambda lo, hi: _tan_crosses(lo, hi),
                     "tan of an interval crossing a pole (pi/2 + k pi)")),
    ca.OP_ASIN: (_inc(np.arcsin), _even(lambda a: 1.0 / np.sqrt(1.0 - a * a)), LIBM_ULPS,
                 _dom(lambda lo, hi: (lo < -1) | (hi > 1), "asin outside [-1, 1]")),
    ca.OP_ACOS: (_dec(np.arccos), _neg_of(_even(lambda a: 1.0 / np.sqrt(1.0 - a * a))),
                 LIBM_ULPS, _dom(lambda lo, hi: (lo < -1) | (hi > 1), "acos outside [-1, 1]")),
    ca.OP_ATAN: (_inc(np.arctan), _even_dec(lambda a: 1.0 / (1.0 + a * a)), LIBM_ULPS, None),
    ca.OP_SINH: (_inc(np.sinh), _even(np.cosh), LIBM_ULPS, None),
    ca.OP_COSH: (_even(np.cosh), _inc(np.sinh), LIBM_ULPS, None),
    ca.OP_TANH: (_inc(np.tanh), _tanh_d, LIBM_ULPS, None),
    ca.OP_ASINH: (_inc(np.arcsinh), _even_dec(lambda a: 1.0 / np.sqrt(1.0 + a * a)),
                  LIBM_ULPS, None),
    ca.OP_ACOSH: (_inc(np.arccosh), _dec(lambda a: 1.0 / np.sqrt(a * a - 1.0)), LIBM_ULPS,
                  _dom(lambda lo, hi: lo < 1, "acosh of an interval reaching below 1")),
    ca.OP_ATANH: (_inc(np.arctanh), _even(lambda a: 1.0 / (1.0 - a * a)), LIBM_ULPS,
                  _dom(lambda lo, hi: (lo <= -1) | (hi >= 1), "atanh outside (-1, 1)")),
    ca.OP_ERF: (_inc(_np_erf), _even_dec(lambda a: 2.0 / math.sqrt(math.pi) * np.exp(-a * a)),
                LIBM_ULPS, None),
    ca.OP_INV: (_dec(lambda a: 1.0 / a), _neg_of(_even_dec(lambda a: 1.0 / (a * a))), 1,
                _dom(lambda lo, hi: (lo <= 0) & (hi >= 0), "division by an interval holding 0")),
    ca.OP_FABS: (_abs_range, _fabs_d, 0, None),
    ca.OP_SIGN: (_sign_range, _jump_d, 0, None),
    ca.OP_NOT: (_not_range, _jump_d, 0, None),
}

_CLOSED_DOMAIN = {
    ca.OP_SQRT: (0.0, np.inf), ca.OP_ASIN: (-1.0, 1.0), ca.OP_ACOS: (-1.0, 1.0),
    ca.OP_ACOSH: (1.0, np.inf),
}
"""Closed domains: an argument interval that leaves one by no more than the outward
rounding's slack (:func:`_clip_to_domain`) is clipped to it."""

DOMAIN_SLACK_ULPS = 16
"""An argument interval may leave a closed domain ``[a, b]`` by this many ulps of the
bound (``sqrt(1 + x^2 - 1)``-like arguments whose lower end only the outward rounding
moved below the bound) and is then clipped to it: the inclusion bounds the function over
the points where it is defined. Farther out it is a :class:`DomainError`."""


def _clip_to_domain(lo, hi, d_lo, d_hi):
    """Clip ``[lo, hi]`` to ``[d_lo, d_hi]`` where it leaves it by no more than the slack;
    intervals farther out are left for the domain check to reject."""
    tiny = np.finfo(float).tiny
    s_lo = DOMAIN_SLACK_ULPS * np.spacing(max(abs(d_lo), tiny)) if np.isfinite(d_lo) else 0.0
    s_hi = DOMAIN_SLACK_ULPS * np.spacing(max(abs(d_hi), tiny)) if np.isfinite(d_hi) else 0.0
    lo = np.where((lo < d_lo) & (lo >= d_lo - s_lo), d_lo, lo)
    hi = np.where((hi > d_hi) & (hi <= d_hi + s_hi), d_hi, hi)
    return lo, hi


_CLIP = {
    ca.OP_SIN: (-1.0, 1.0), ca.OP_COS: (-1.0, 1.0), ca.OP_TANH: (-1.0, 1.0),
    ca.OP_ERF: (-1.0, 1.0), ca.OP_ATAN: (-_HALF_PI, _HALF_PI), ca.OP_ASIN: (-_HALF_PI, _HALF_PI),
    ca.OP_ACOS: (0.0, math.pi), ca.OP_EXP: (0.0, np.inf), ca.OP_COSH: (1.0, np.inf),
    ca.OP_SQRT: (0.0, np.inf), ca.OP_SQ: (0.0, np.inf), ca.OP_FABS: (0.0, np.inf),
    ca.OP_EXPM1: (-1.0, np.inf), ca.OP_ACOSH: (0.0, np.inf),
}
"""Mathematical bounds of an operation's range, applied after widening (still sound)."""


# ---------------------------------------------------------------------------------------
# The tape
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Instr:
    """One instruction of the compiled tape."""

    op: int
    """casadi operation code (``casadi.OP_*``)."""
    out: int
    """Work register written."""
    args: tuple[int, ...]
    """Work registers read (input: ``(argument, component)``; output: the register)."""
    const: float
    """Constant of ``OP_CONST``; the exponent of ``OP_CONSTPOW`` when known, else NaN."""
    text: str
    """The sub-expression, for error messages (at most 80 characters)."""


class _Interval:
    """Interval registers with optional interval gradients (``None`` for zero)."""

    __slots__ = ("lo", "hi", "glo", "ghi")

    def __init__(self, lo, hi, glo=None, ghi=None):
        self.lo, self.hi, self.glo, self.ghi = lo, hi, glo, ghi


def _chain(a: _Interval, lo, hi, dlo, dhi, grad: bool) -> _Interval:
    """Compose ``a`` with a scalar function of range ``[lo, hi]`` and derivative range
    ``[dlo, dhi]`` over ``a``'s interval."""
    if not grad or a.glo is None:
        return _Interval(lo, hi)
    glo, ghi = _imul(dlo[:, None], dhi[:, None], a.glo, a.ghi)
    glo, ghi = _widen(glo, ghi, 1)
    return _Interval(lo, hi, glo, ghi)


class _Evaluator:
    """Runs a tape on intervals (with or without gradients)."""

    def __init__(self, tape: tuple[_Instr, ...], n_work: int, system_name: str):
        self.tape = tape
        self.n_work = n_work
        self.system_name = system_name

    def _fail(self, ins: _Instr, what: str, lo, hi, bad):
        i = int(np.argmax(bad))
        raise DomainError(
            f"{self.system_name}: {what} in {ins.text!r} ({_OP_NAMES[ins.op]}): argument "
            f"interval [{lo[i]:.6g}, {hi[i]:.6g}] at box {i}"
        )

    def run(self, args_lo, args_hi, grad_cols, n_out, grad: bool):
        """``args_lo/hi``: three lists (x, u, w) of ``(N,)`` arrays; ``grad_cols``: for
        each (argument, component) with a gradient, its column. Returns the output
        registers."""
        n_box = args_lo[0][0].shape[0]
        n_var = len(grad_cols)
        reg: list[_Interval | None] = [None] * self.n_work
        out: list[_Interval | None] = [None] * n_out
        for ins in self.tape:
            op = ins.op
            if op == ca.OP_INPUT:
                arg, comp = ins.args
                lo, hi = args_lo[arg][comp], args_hi[arg][comp]
                g = None
                if grad and (arg, comp) in grad_cols:
                    g = np.zeros((n_box, n_var))
                    g[:, grad_cols[(arg, comp)]] = 1.0
                reg[ins.out] = _Interval(lo, hi, g, g)
            elif op == ca.OP_CONST:
                v = np.full(n_box, ins.const)
                reg[ins.out] = _Interval(v, v)
            elif op == ca.OP_OUTPUT:
                out[ins.args[1]] = reg[ins.args[0]]
            elif op in _UNARY_TABLE:
                reg[ins.out] = self._unary(ins, reg[ins.args[0]], grad, n_box, n_var)
            else:
                reg[ins.out] = self._binary(ins, reg[ins.args[0]], reg[ins.args[1]], grad,
                                            n_box, n_var)
        return out

    def _unary(self, ins, a: _Interval, grad, n_box, n_var) -> _Interval:
        rng, drng, ulps, dom = _UNARY_TABLE[ins.op]
        if ins.op in _CLOSED_DOMAIN:
            a = _Interval(*_clip_to_domain(a.lo, a.hi, *_CLOSED_DOMAIN[ins.op]), a.glo, a.ghi)
        if dom is not None:
            with np.errstate(all="ignore"):
                bad = dom[0](a.lo, a.hi)
            if np.any(bad):
                self._fail(ins, dom[1], a.lo, a.hi, bad)
        lo, hi = _widen(*rng(a.lo, a.hi), ulps)
        if ins.op in _CLIP:
            c_lo, c_hi = _CLIP[ins.op]
            lo, hi = np.maximum(lo, c_lo), np.minimum(hi, c_hi)
        if not grad or a.glo is None:
            return _Interval(lo, hi)
        dlo, dhi = drng(a.lo, a.hi)
        dlo, dhi = _widen(np.broadcast_to(dlo, lo.shape), np.broadcast_to(dhi, lo.shape), ulps)
        dlo = np.where(np.isnan(dlo), -np.inf, dlo)
        dhi = np.where(np.isnan(dhi), np.inf, dhi)
        return _chain(a, lo, hi, dlo, dhi, grad)

    def _binary(self, ins, a: _Interval, b: _Interval, grad, n_box, n_var) -> _Interval:
        op = ins.op
        g = grad and (a.glo is not None or b.glo is not None)
        if g:
            zero = np.zeros((n_box, n_var))
            aglo, aghi = (zero, zero) if a.glo is None else (a.glo, a.ghi)
            bglo, bghi = (zero, zero) if b.glo is None else (b.glo, b.ghi)
        if op == ca.OP_ADD or op == ca.OP_SUB:
            if op == ca.OP_SUB:
                b = _Interval(-b.hi, -b.lo, None if b.glo is None else -b.ghi,
                              None if b.glo is None else -b.glo)
                if g:
                    bglo, bghi = -bghi, -bglo
            lo, hi = _widen(a.lo + b.lo, a.hi + b.hi, 1)
            if not g:
                return _Interval(lo, hi)
            return _Interval(lo, hi, *_widen(aglo + bglo, aghi + bghi, 1))
        if op == ca.OP_MUL:
            lo, hi = _widen(*_imul(a.lo, a.hi, b.lo, b.hi), 1)
            if not g:
                return _Interval(lo, hi)
            l1, h1 = _imul(a.lo[:, None], a.hi[:, None], bglo, bghi)
            l2, h2 = _imul(b.lo[:, None], b.hi[:, None], aglo, aghi)
            return _Interval(lo, hi, *_widen(l1 + l2, h1 + h2, 1))
        if op == ca.OP_DIV:
            bad = (b.lo <= 0) & (b.hi >= 0)
            if np.any(bad):
                self._fail(ins, "division by an interval holding 0", b.lo, b.hi, bad)
            # quotient corners (one rounding each, tighter than a * (1/b))
            qs = [a.lo / b.lo, a.lo / b.hi, a.hi / b.lo, a.hi / b.hi]
            lo = np.minimum(np.minimum(qs[0], qs[1]), np.minimum(qs[2], qs[3]))
            hi = np.maximum(np.maximum(qs[0], qs[1]), np.maximum(qs[2], qs[3]))
            lo, hi = _widen(lo, hi, 1)
            if not g:
                return _Interval(lo, hi)
            # d(a / b) = da / b - a db / b^2: the gradient of a * (1 / b)
            inv = self._unary(_Instr(ca.OP_INV, 0, (0,), math.nan, ins.text), b, grad,
                              n_box, n_var)
            prod = self._binary(_Instr(ca.OP_MUL, 0, (0, 0), math.nan, ins.text), a, inv,
                                grad, n_box, n_var)
            return _Interval(lo, hi, prod.glo, prod.ghi)
        if op == ca.OP_FMIN or op == ca.OP_FMAX:
            if op == ca.OP_FMIN:
                lo, hi = np.minimum(a.lo, b.lo), np.minimum(a.hi, b.hi)
                a_only, b_only = a.hi < b.lo, b.hi < a.lo
            else:
                lo, hi = np.maximum(a.lo, b.lo), np.maximum(a.hi, b.hi)
                a_only, b_only = a.lo > b.hi, b.lo > a.hi
            if not g:
                return _Interval(lo, hi)
            ao, bo = a_only[:, None], b_only[:, None]
            glo = np.where(ao, aglo, np.where(bo, bglo, np.minimum(aglo, bglo)))
            ghi = np.where(ao, aghi, np.where(bo, bghi, np.maximum(aghi, bghi)))
            return _Interval(lo, hi, glo, ghi)
        if op == ca.OP_CONSTPOW and not math.isnan(ins.const):
            return self._constpow(ins, a, ins.const, grad, n_box, n_var)
        if op in (ca.OP_POW, ca.OP_CONSTPOW):
            # a^b = exp(b log a) for a > 0
            bad = a.lo <= 0
            if np.any(bad):
                self._fail(ins, "power with a variable exponent of a base reaching 0",
                           a.lo, a.hi, bad)
            t = ins.text
            la = self._unary(_Instr(ca.OP_LOG, 0, (0,), math.nan, t), a, grad, n_box, n_var)
            m = self._binary(_Instr(ca.OP_MUL, 0, (0, 0), math.nan, t), b, la, grad, n_box, n_var)
            return self._unary(_Instr(ca.OP_EXP, 0, (0,), math.nan, t), m, grad, n_box, n_var)
        # logical and switching operations: values in {0, 1} (or a hull with 0)
        a_true, a_false = (a.lo > 0) | (a.hi < 0), (a.lo == 0) & (a.hi == 0)
        b_true, b_false = (b.lo > 0) | (b.hi < 0), (b.lo == 0) & (b.hi == 0)
        if op == ca.OP_LT:
            yes, no = a.hi < b.lo, a.lo >= b.hi
        elif op == ca.OP_LE:
            yes, no = a.hi <= b.lo, a.lo > b.hi
        elif op == ca.OP_EQ:
            yes = (a.lo == a.hi) & (b.lo == b.hi) & (a.lo == b.lo)
            no = (a.hi < b.lo) | (b.hi < a.lo)
        elif op == ca.OP_NE:
            no = (a.lo == a.hi) & (b.lo == b.hi) & (a.lo == b.lo)
            yes = (a.hi < b.lo) | (b.hi < a.lo)
        elif op == ca.OP_AND:
            yes, no = a_true & b_true, a_false | b_false
        elif op == ca.OP_OR:
            yes, no = a_true | b_true, a_false & b_false
        elif op == ca.OP_IF_ELSE_ZERO:
            lo = np.where(a_true, b.lo, np.where(a_false, 0.0, np.minimum(b.lo, 0.0)))
            hi = np.where(a_true, b.hi, np.where(a_false, 0.0, np.maximum(b.hi, 0.0)))
            if not g:
                return _Interval(lo, hi)
            und = ~(a_true | a_false)
            glo = np.where(a_true[:, None], bglo, 0.0)
            ghi = np.where(a_true[:, None], bghi, 0.0)
            glo = np.where(und[:, None], -np.inf, glo)
            ghi = np.where(und[:, None], np.inf, ghi)
            return _Interval(lo, hi, glo, ghi)
        else:  # pragma: no cover - the tape holds only checked operations
            raise ValueError(f"unsupported operation {_OP_NAMES[op]}")
        lo = np.where(yes, 1.0, 0.0)
        hi = np.where(no, 0.0, 1.0)
        if not g:
            return _Interval(lo, hi)
        und = (~(yes | no))[:, None]
        glo = np.where(und, -np.inf, 0.0) + np.zeros((n_box, n_var))
        ghi = np.where(und, np.inf, 0.0) + np.zeros((n_box, n_var))
        return _Interval(lo, hi, glo, ghi)

    def _constpow(self, ins, a: _Interval, p: float, grad, n_box, n_var) -> _Interval:
        """``a ** p`` for a constant exponent ``p``."""
        lo, hi = _pow_range(a.lo, a.hi, p, lambda what, bad: self._fail(ins, what, a.lo, a.hi, bad))
        lo, hi = _widen(lo, hi, LIBM_ULPS)
        if not grad or a.glo is None:
            return _Interval(lo, hi)
        if p == 0.0:
            z = np.zeros((n_box, n_var))
            return _Interval(lo, hi, z, z)

        def unbounded(_what, bad):
            raise _Unbounded(bad)

        try:
            dlo, dhi = _pow_range(a.lo, a.hi, p - 1.0, unbounded)
            dlo, dhi = _widen(*_imul(np.full(n_box, p), np.full(n_box, p), dlo, dhi), LIBM_ULPS)
        except _Unbounded as e:
            dlo, dhi = _pow_range(np.where(e.bad, 1.0, a.lo), np.where(e.bad, 1.0, a.hi),
                                  p - 1.0, unbounded)
            dlo, dhi = _widen(*_imul(np.full(n_box, p), np.full(n_box, p), dlo, dhi), LIBM_ULPS)
            dlo, dhi = np.where(e.bad, -np.inf, dlo), np.where(e.bad, np.inf, dhi)
        return _chain(a, lo, hi, dlo, dhi, grad)


class _Unbounded(Exception):
    """A derivative range that is unbounded on some boxes (``bad``)."""

    def __init__(self, bad):
        super().__init__("unbounded derivative")
        self.bad = bad


def _pow_range(lo, hi, p, fail):
    """Exact range of ``x ** p`` over ``[lo, hi]`` for a constant ``p``; ``fail(what,
    bad)`` is called for boxes outside the domain."""
    if p == 0.0:
        one = np.ones_like(lo)
        return one, one
    integer = float(p).is_integer()
    if integer:
        k = int(p)
        if k < 0:
            bad = (lo <= 0) & (hi >= 0)
            if np.any(bad):
                fail(f"x**{k} of an interval holding 0", bad)
        with np.errstate(all="ignore"):
            if k % 2 == 0:
                amin, amax = _abs_range(lo, hi)
                return (amin**k, amax**k) if k > 0 else (amax**k, amin**k)
            return (lo**k, hi**k) if k > 0 else (hi**k, lo**k)
    if p > 0:
        lo, hi = _clip_to_domain(lo, hi, 0.0, np.inf)
    bad = lo < 0 if p > 0 else lo <= 0
    if np.any(bad):
        fail(f"x**{p:g} of an interval reaching below 0" if p > 0
             else f"x**{p:g} of an interval reaching 0", bad)
    with np.errstate(all="ignore"):
        return (lo**p, hi**p) if p > 0 else (hi**p, lo**p)


# ---------------------------------------------------------------------------------------
# The declared system
# ---------------------------------------------------------------------------------------


def _names(value, what) -> tuple[str, ...]:
    names = tuple(value)
    for s in names:
        if not isinstance(s, str) or not s.isidentifier():
            raise ValueError(f"{what} names must be identifiers, got {s!r}")
    if len(set(names)) != len(names):
        dup = sorted({s for s in names if names.count(s) > 1})
        raise ValueError(f"duplicate {what} names: {dup}")
    return names


@dataclass(frozen=True, eq=False)
class DeclaredSystem(_Dims):
    """A system of eq. (2) declared by names, units and a casadi vector field.

    Satisfies the :class:`safemm.systems.System` protocol. Built once: ``f`` is traced to
    an ``SX`` graph in ``__post_init__`` and never called again. Compared by identity.
    Usually made with :func:`declare`.
    """

    name: str
    """Short identifier (file-name safe)."""
    state_names: tuple[str, ...]
    """Names of the ``n`` states."""
    state_units: tuple[str, ...]
    """Units of the states (e.g. ``"m"``, ``"rad"``, ``"m/s"``)."""
    input_names: tuple[str, ...]
    """Names of the ``m`` inputs."""
    input_units: tuple[str, ...]
    """Units of the inputs."""
    disturbance_names: tuple[str, ...]
    """Names of the ``p`` unknown functions ``w = g(x)``."""
    disturbance_units: tuple[str, ...]
    """Units of the unknown functions' values."""
    unknown_inputs: tuple[tuple[str, ...], ...]
    """For each unknown function, the names of the states it depends on."""
    input_box: Box
    """The input constraint set ``U`` (input units)."""
    dynamics: Callable
    """``f(x, u, w) -> sequence of n expressions``: the vector field (state units per
    second), written with casadi operations on the ``SX`` column vectors ``x`` (n),
    ``u`` (m), ``w`` (p)."""
    params: object = None
    """Parameters of the user's choosing, kept for code that reads them (the built-in
    safety controllers read ``params`` of the car and quadrotor); not used here."""
    inclusion_mode: str = "auto"
    """Box inclusion used by :meth:`d`: ``"natural"`` (the interval extension of the
    graph), ``"centred"`` (mean-value form), ``"both"`` (their intersection) or
    ``"auto"``: natural for each output whose expression uses every state and unknown at
    most once (then the natural extension is the exact range up to rounding, Moore's
    theorem, and nothing is tighter), both otherwise."""
    planes: tuple = ()
    """Pairs of states (names or indices) that plots draw, the first as the scene (e.g.
    ``(("x", "y"), ("vx", "vy"))``); empty: the first two states, then the rest in pairs
    (:func:`safemm.scenario.system_planes`)."""

    gp_inputs: tuple[int, ...] = field(init=False)
    """Indices of the states feeding any unknown function (the GP's inputs, sorted); a
    function fed by fewer states is bounded over this larger set, which is sound."""
    diagonal_free: bool = field(init=False)
    """Always True: :meth:`d` bounds ``f`` over the whole box (see the
    :class:`~safemm.systems.System` protocol), which the certified integrator needs."""
    self_dependent: tuple[bool, ...] = field(init=False)
    """Whether ``f_i`` depends structurally on ``x_i`` (directly or through an unknown
    function fed by ``x_i``): where True, the classical eq. (10) would evaluate ``f_i``
    on a face; the full-box bound used here is sound for the frozen-slope step."""
    single_use: tuple[bool, ...] = field(init=False)
    """Whether the expression of ``f_i`` reaches every state and unknown by at most one
    path of the graph (then its natural inclusion is exact up to rounding)."""
    function: ca.Function = field(init=False, repr=False)
    """The traced graph, ``casadi.Function(name, [x, u, w], [f])``."""
    _tape: tuple[_Instr, ...] = field(init=False, repr=False)
    _eval: _Evaluator = field(init=False, repr=False)
    affine_in_w: bool = field(init=False)
    """Whether ``f`` is affine in the unknown functions, ``f = f0(x, u) + G(x, u) w``
    (then :meth:`unknown_from_derivative` recovers ``w`` from a measured ``x'``)."""
    _split: ca.Function | None = field(init=False, repr=False)
    _memo: list = field(init=False, repr=False)
    """The last box :meth:`d` bounded and its inclusion (the embedding of eq. (10) asks
    for both corners of the same box in two calls)."""

    def __post_init__(self) -> None:
        for what in ("state", "input", "disturbance"):
            names = _names(getattr(self, f"{what}_names"), what)
            units = tuple(getattr(self, f"{what}_units"))
            if len(units) != len(names) or not all(isinstance(s, str) for s in units):
                raise ValueError(
                    f"{self.name}: {len(names)} {what} names need as many unit strings, got "
                    f"{units!r}"
                )
            object.__setattr__(self, f"{what}_names", names)
            object.__setattr__(self, f"{what}_units", units)
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"a system needs a non-empty name, got {self.name!r}")
        if not self.state_names:
            raise ValueError(f"{self.name}: at least one state is needed")
        if not isinstance(self.input_box, Box):
            raise TypeError(f"{self.name}: input_box must be a Box, got {type(self.input_box).__name__}")
        if self.input_box.dim != len(self.input_names):
            raise ValueError(
                f"{self.name}: input_box has {self.input_box.dim} components, the inputs "
                f"{list(self.input_names)} are {len(self.input_names)}"
            )
        if not np.all(np.isfinite(self.input_box.stacked())):
            raise ValueError(f"{self.name}: input_box must be bounded, got {self.input_box}")
        if self.inclusion_mode not in INCLUSIONS:
            raise ValueError(
                f"{self.name}: inclusion_mode must be one of {INCLUSIONS}, got {self.inclusion_mode!r}"
            )
        feeds = tuple(tuple(s) for s in self.unknown_inputs)
        if len(feeds) != len(self.disturbance_names):
            raise ValueError(
                f"{self.name}: {len(self.disturbance_names)} unknown functions need as many "
                f"input lists, got {len(feeds)}"
            )
        gp = set()
        for k, states in enumerate(feeds):
            if not states:
                raise ValueError(
                    f"{self.name}: unknown function {self.disturbance_names[k]!r} is fed by no state"
                )
            for s in states:
                if s not in self.state_names:
                    raise ValueError(
                        f"{self.name}: unknown function {self.disturbance_names[k]!r} is fed by "
                        f"{s!r}, which is not a state (states: {list(self.state_names)})"
                    )
                gp.add(self.state_names.index(s))
        object.__setattr__(self, "unknown_inputs", feeds)
        object.__setattr__(self, "gp_inputs", tuple(sorted(gp)))
        object.__setattr__(self, "diagonal_free", True)
        object.__setattr__(self, "_memo", [])
        self._trace()

    # -- tracing --------------------------------------------------------------------------
    def _trace(self) -> None:
        n, p = self.n, self.p
        # one symbol per component, named as declared (the names appear in messages)
        xs, us, ws = (ca.vertcat(*[ca.SX.sym(s) for s in names]) if names else ca.SX(0, 1)
                      for names in (self.state_names, self.input_names, self.disturbance_names))
        if not callable(self.dynamics):
            raise TypeError(f"{self.name}: dynamics must be callable f(x, u, w)")
        try:
            out = self.dynamics(xs, us, ws)
        except (TypeError, RuntimeError, NotImplementedError) as e:
            raise ValueError(
                f"{self.name}: tracing f(x, u, w) with casadi symbols failed ({e}); write f "
                "with casadi operations (ca.sin, ca.fmin, ca.if_else, ...), not Python "
                "branches on symbols, math or numpy"
            ) from e
        if isinstance(out, ca.SX):
            expr = out
        else:
            try:
                parts = list(out)
                for i, e in enumerate(parts):
                    if isinstance(e, ca.SX) and e.numel() != 1:
                        raise ValueError(
                            f"{self.name}: f's component {i} has shape {e.shape}, a scalar is needed"
                        )
                expr = ca.vertcat(*[ca.SX(e) if not isinstance(e, ca.SX) else e for e in parts])
            except (TypeError, NotImplementedError, RuntimeError) as e:
                raise ValueError(
                    f"{self.name}: f must return n = {n} casadi expressions, got "
                    f"{type(out).__name__} ({e})"
                ) from e
        if expr.numel() != n or (expr.shape[1] != 1 and expr.shape[0] != 1):
            raise ValueError(
                f"{self.name}: f returns {expr.numel()} components (shape {expr.shape}), the "
                f"system has n = {n} states {list(self.state_names)}"
            )
        expr = ca.densify(ca.reshape(expr, n, 1))
        try:
            fun = ca.Function(self.name, [xs, us, ws], [expr], ["x", "u", "w"], ["f"])
        except RuntimeError as e:
            raise ValueError(
                f"{self.name}: f uses symbols other than x, u and w ({str(e).splitlines()[-1]})"
            ) from e
        object.__setattr__(self, "function", fun)
        tape, n_work = self._compile(fun, xs, us, ws)
        object.__setattr__(self, "_tape", tape)
        object.__setattr__(self, "_eval", _Evaluator(tape, n_work, self.name))
        jac_x = ca.jacobian(expr, xs).sparsity()
        jac_w = ca.jacobian(expr, ws).sparsity()
        dx = np.array(ca.DM(jac_x, 1)) != 0
        dw = np.array(ca.DM(jac_w, 1)) != 0 if p else np.zeros((n, 0), bool)
        feeds = np.zeros((p, n), bool)
        for k, states in enumerate(self.unknown_inputs):
            for s in states:
                feeds[k, self.state_names.index(s)] = True
        through_w = (dw.astype(int) @ feeds.astype(int)) > 0 if p else np.zeros((n, n), bool)
        own = tuple(bool(dx[i, i] or through_w[i, i]) for i in range(n))
        object.__setattr__(self, "self_dependent", own)
        gain = ca.jacobian(expr, ws)
        affine = p > 0 and not ca.depends_on(gain, ws)
        object.__setattr__(self, "affine_in_w", bool(affine))
        split = None
        if affine:
            f0 = ca.substitute(expr, ws, ca.DM.zeros(p))
            split = ca.Function(f"{self.name}_affine", [xs, us], [f0, ca.densify(gain)])
        object.__setattr__(self, "_split", split)
        object.__setattr__(self, "single_use", self._single_use(tape, n))

    def _compile(self, fun: ca.Function, xs, us, ws):
        """The instruction list as a tape, checked: supported operations, finite
        constants; a sub-expression text per instruction for messages."""
        n_work = int(fun.sz_w())
        sym: list = [None] * n_work
        known: list = [math.nan] * n_work
        args = (xs, us, ws)
        tape = []
        unsupported = []
        for k in range(fun.n_instructions()):
            op = int(fun.instruction_id(k))
            ins_in = tuple(int(i) for i in fun.instruction_input(k))
            ins_out = [int(i) for i in fun.instruction_output(k)]
            if op == ca.OP_INPUT:
                sym[ins_out[0]] = args[ins_in[0]][ins_in[1]]
                known[ins_out[0]] = math.nan
                tape.append(_Instr(op, ins_out[0], ins_in, math.nan, str(sym[ins_out[0]])))
                continue
            if op == ca.OP_OUTPUT:
                tape.append(_Instr(op, -1, (ins_in[0], ins_out[1]), math.nan, ""))
                continue
            if op == ca.OP_CONST:
                c = float(fun.instruction_constant(k))
                if not np.isfinite(c):
                    raise ValueError(f"{self.name}: f holds the constant {c!r}; constants must be finite")
                sym[ins_out[0]] = ca.SX(c)
                known[ins_out[0]] = c
                tape.append(_Instr(op, ins_out[0], (), c, repr(c)))
                continue
            if op not in _POINT:
                unsupported.append(_OP_NAMES.get(op, str(op))[3:].lower())
                continue
            operands = [sym[i] for i in ins_in]
            if any(o is None for o in operands):
                unsupported.append(_OP_NAMES.get(op, str(op))[3:].lower())
                continue
            e = _POINT[op][1](*operands)
            const = known[ins_in[1]] if op == ca.OP_CONSTPOW else math.nan
            text = str(e)
            tape.append(_Instr(op, ins_out[0], ins_in, const,
                               text if len(text) <= 80 else text[:77] + "..."))
            sym[ins_out[0]] = e
            known[ins_out[0]] = math.nan
        if unsupported:
            raise ValueError(
                f"{self.name}: f uses operation(s) {sorted(set(unsupported))} that the interval "
                f"inclusion does not support; supported: {', '.join(SUPPORTED_OPS)}"
            )
        return tuple(tape), n_work

    def _single_use(self, tape, n) -> tuple[bool, ...]:
        """Path counts from every state and unknown to every output (capped at 2)."""
        n_var = self.n + self.p
        cnt: dict[int, np.ndarray] = {}
        single = [True] * n
        for ins in tape:
            if ins.op == ca.OP_INPUT:
                v = np.zeros(n_var, int)
                arg, comp = ins.args
                if arg == 0:
                    v[comp] = 1
                elif arg == 2:
                    v[self.n + comp] = 1
                cnt[ins.out] = v
            elif ins.op == ca.OP_CONST:
                cnt[ins.out] = np.zeros(n_var, int)
            elif ins.op == ca.OP_OUTPUT:
                single[ins.args[1]] = bool(np.all(cnt[ins.args[0]] <= 1))
            else:
                cnt[ins.out] = np.minimum(sum(cnt[i] for i in ins.args), 2)
        return tuple(single)

    # -- the graph ------------------------------------------------------------------------
    @property
    def tape(self) -> tuple[_Instr, ...]:
        """The checked instruction list of ``f`` (casadi's, in order: inputs, constants,
        operations, outputs), as the inclusion evaluates it; read by
        :mod:`safemm.codegen`."""
        return self._tape

    def graph_hash(self) -> str:
        """SHA-256 of the graph: the dimensions and every instruction (operation,
        registers, constants to the bit). Two systems with the same hash have the same
        inclusion; names, units, ``U`` and ``params`` do not enter it."""
        parts = [f"safemm-graph-1 n={self.n} m={self.m} p={self.p}"]
        for ins in self._tape:
            const = "" if math.isnan(ins.const) else float(ins.const).hex()
            parts.append(f"{ins.op} {ins.out} {','.join(map(str, ins.args))} {const}")
        return hashlib.sha256("\n".join(parts).encode()).hexdigest()

    # -- System protocol (n, m, p from safemm.systems._Dims) ------------------------------
    def _columns(self, x, u, w):
        x, u, w = np.asarray(x, float), np.asarray(u, float), np.asarray(w, float)
        for a, k, what in ((x, self.n, "x"), (u, self.m, "u"), (w, self.p, "w")):
            if a.ndim == 0 or a.shape[-1] != k:
                raise ValueError(f"{self.name}: {what} must have shape (..., {k}), got {a.shape}")
        shape = np.broadcast_shapes(x.shape[:-1], u.shape[:-1], w.shape[:-1])
        cols = []
        for a in (x, u, w):
            a = np.broadcast_to(a, shape + a.shape[-1:]).reshape(
                int(np.prod(shape, dtype=int)), a.shape[-1])
            cols.append([a[:, j] for j in range(a.shape[-1])])
        return cols, shape

    def f(self, x, u, w):
        """Vector field ``f(x, u, w)``; shapes ``(..., n)``, ``(..., m)``, ``(..., p)``
        broadcasting together; returns ``(..., n)``."""
        if np.ndim(x) == 1 and np.ndim(u) == 1 and np.ndim(w) == 1:
            return np.asarray(self.function(x, u, w), float).reshape(self.n)
        cols, shape = self._columns(x, u, w)
        reg: list = [None] * self._eval.n_work
        out = [None] * self.n
        with np.errstate(all="ignore"):
            for ins in self._tape:
                if ins.op == ca.OP_INPUT:
                    reg[ins.out] = cols[ins.args[0]][ins.args[1]]
                elif ins.op == ca.OP_CONST:
                    reg[ins.out] = ins.const
                elif ins.op == ca.OP_OUTPUT:
                    out[ins.args[1]] = reg[ins.args[0]]
                else:
                    reg[ins.out] = _POINT[ins.op][0](*(reg[i] for i in ins.args))
        n_pts = int(np.prod(shape)) if shape else 1
        res = np.stack([np.broadcast_to(np.asarray(o, float), (n_pts,)) for o in out], axis=-1)
        return res.reshape(shape + (self.n,))

    def field(self, x, u, w, ops):
        """``f`` on sequences of numbers, arrays or :class:`~safemm.interval.Dual` (the
        form :mod:`safemm.certify` evaluates a closed loop with): the tape run with the
        values' own arithmetic and ``ops``'s elementary functions
        (:data:`~safemm.interval.NUMPY_OPS`, :data:`~safemm.interval.DUAL_OPS`).

        Raises
        ------
        ValueError
            When the graph uses a function ``ops`` does not provide.
        """
        src = (list(x), list(u), list(w))
        reg: list = [None] * self._eval.n_work
        out: list = [None] * self.n
        arith = {
            ca.OP_ASSIGN: lambda a: a, ca.OP_NEG: lambda a: -a, ca.OP_TWICE: lambda a: 2.0 * a,
            ca.OP_SQ: getattr(ops, "sq", lambda a: a * a), ca.OP_INV: lambda a: 1.0 / a,
            ca.OP_ADD: lambda a, b: a + b, ca.OP_SUB: lambda a, b: a - b,
            ca.OP_MUL: lambda a, b: a * b, ca.OP_DIV: lambda a, b: a / b,
        }
        for ins in self._tape:
            if ins.op == ca.OP_INPUT:
                reg[ins.out] = src[ins.args[0]][ins.args[1]]
            elif ins.op == ca.OP_CONST:
                reg[ins.out] = ins.const
            elif ins.op == ca.OP_OUTPUT:
                out[ins.args[1]] = reg[ins.args[0]]
            elif ins.op in arith:
                reg[ins.out] = arith[ins.op](*(reg[i] for i in ins.args))
            else:
                name = _OP_NAMES[ins.op][3:].lower()
                fn = getattr(ops, "logic_not" if name == "not" else name, None)
                if fn is None:
                    raise ValueError(
                        f"{self.name}: f uses {name} ({ins.text!r}), which laws and closed "
                        f"loops cannot evaluate; the operations they support: "
                        f"{sorted(set(FIELD_OPS))}"
                    )
                reg[ins.out] = fn(*(reg[i] for i in ins.args))
        return out

    def field_unsupported(self) -> list[str]:
        """The operations of ``f`` that :meth:`field` cannot evaluate (empty: a closed
        loop of this system can be certified by :mod:`safemm.certify`)."""
        names = {_OP_NAMES[ins.op][3:].lower() for ins in self._tape
                 if ins.op not in (ca.OP_INPUT, ca.OP_CONST, ca.OP_OUTPUT)}
        return sorted(names - set(FIELD_OPS))

    def unknown_from_derivative(self, x, u, xdot, min_gain: float = 1e-6):
        """Recover ``w`` from a measured state derivative: the least-squares solution of
        ``G(x, u) w = x' - f0(x, u)`` for ``f`` affine in ``w``.

        Parameters
        ----------
        x : ndarray, shape (n,)
        u : ndarray, shape (m,)
        xdot : ndarray, shape (n,)
        min_gain : float
            Smallest singular value of ``G`` for ``w`` to count as observed (units of
            ``x'`` per unit of ``w``); below it (the car at ``a = 0``) returns None.

        Returns
        -------
        w : ndarray, shape (p,) or None

        Raises
        ------
        ValueError
            When ``f`` is not affine in ``w`` (no closed-form observation model).
        """
        if self._split is None:
            raise ValueError(
                f"{self.name}: f is not affine in the unknown functions "
                f"{list(self.disturbance_names)}; give the plant an observation model"
            )
        f0, gain = (np.asarray(a, float) for a in self._split(np.asarray(x, float),
                                                               np.asarray(u, float)))
        gain = gain.reshape(self.n, self.p)
        if np.linalg.svd(gain, compute_uv=False).min() < min_gain:
            return None
        rhs = np.asarray(xdot, float).reshape(self.n) - f0.reshape(self.n)
        return np.linalg.lstsq(gain, rhs, rcond=None)[0]

    def _run(self, x_lo, x_hi, u, w_lo, w_hi, grad):
        (xl, ul, wl), shape = self._columns(x_lo, u, w_lo)
        (xh, _, wh), _ = self._columns(x_hi, u, w_hi)
        for a, b, what in ((xl, xh, "x"), (wl, wh, "w")):
            for j, (lo, hi) in enumerate(zip(a, b)):
                if np.isnan(lo).any() or np.isnan(hi).any():
                    raise ValueError(f"{self.name}: NaN in the {what} box, component {j}")
                if np.any(lo > hi):
                    i = int(np.argmax(lo > hi))
                    raise ValueError(
                        f"{self.name}: inverted {what} box, component {j}: [{lo[i]:g}, {hi[i]:g}]"
                    )
        for j, col in enumerate(ul):
            if np.isnan(col).any():
                raise ValueError(f"{self.name}: NaN in input {self.input_names[j]}")
        cols = {(0, j): j for j in range(self.n)}
        cols.update({(2, k): self.n + k for k in range(self.p)})
        out = self._eval.run([xl, ul, wl], [xh, ul, wh], cols, self.n, grad)
        return out, shape, (xl, xh, ul, wl, wh)

    def natural_inclusion(self, x_lo, x_hi, u, w_lo, w_hi):
        """Natural interval extension of ``f`` over ``[x_lo, x_hi] x {u} x [w_lo, w_hi]``.

        Returns ``(f_lo, f_hi)`` of shape ``(..., n)`` with ``f_lo <= f(x, u, w) <= f_hi``
        for every ``x`` and ``w`` in the boxes (module docstring).

        Raises
        ------
        DomainError
            When an argument interval leaves an operation's domain (naming it).
        ValueError
            For NaN, inverted boxes or a NaN result.
        """
        out, shape, _ = self._run(x_lo, x_hi, u, w_lo, w_hi, grad=False)
        return self._stack(out, shape)

    def centred_inclusion(self, x_lo, x_hi, u, w_lo, w_hi):
        """Centred (mean-value) form ``F(c) + J(B) (B - c)``, ``c`` the box's midpoint,
        ``J(B)`` the interval Jacobian in ``(x, w)`` from forward-mode interval
        derivatives; unbounded where an operation is discontinuous inside the box."""
        out, shape, (xl, xh, ul, wl, wh) = self._run(x_lo, x_hi, u, w_lo, w_hi, grad=True)
        c = [0.5 * lo + 0.5 * hi for lo, hi in zip(xl + wl, xh + wh)]
        c = [np.where(np.isfinite(v), v, 0.0) for v in c]
        cx, cw = c[:self.n], c[self.n:]
        ctr = self._eval.run([cx, ul, cw], [cx, ul, cw], {}, self.n, False)
        dev_lo = np.stack([lo - v for lo, v in zip(xl + wl, c)], axis=-1)
        dev_hi = np.stack([hi - v for hi, v in zip(xh + wh, c)], axis=-1)
        dev_lo, dev_hi = _widen(dev_lo, dev_hi, 1)
        los, his = [], []
        for i in range(self.n):
            r = out[i]
            lo, hi = ctr[i].lo, ctr[i].hi
            if r.glo is not None:
                plo, phi = _imul(r.glo, r.ghi, dev_lo, dev_hi)
                for j in range(plo.shape[1]):
                    # interval sum, each partial sum rounded outward
                    lo, hi = _widen(lo + plo[:, j], hi + phi[:, j], 1)
            los.append(np.where(np.isnan(lo), -np.inf, lo))
            his.append(np.where(np.isnan(hi), np.inf, hi))
        res_lo = np.stack(los, axis=-1).reshape(shape + (self.n,))
        res_hi = np.stack(his, axis=-1).reshape(shape + (self.n,))
        return res_lo, res_hi

    def _stack(self, out, shape):
        lo = np.stack([o.lo for o in out], axis=-1)
        hi = np.stack([o.hi for o in out], axis=-1)
        if np.isnan(lo).any() or np.isnan(hi).any():
            i = int(np.argwhere(np.isnan(lo) | np.isnan(hi))[0, 1])
            raise ValueError(f"{self.name}: the inclusion of f_{i} ({self.state_names[i]}) is NaN")
        return lo.reshape(shape + (self.n,)), hi.reshape(shape + (self.n,))

    def inclusion(self, x_lo, x_hi, u, w_lo, w_hi):
        """The box inclusion chosen by :attr:`inclusion_mode`: ``(f_lo, f_hi)``, shape
        ``(..., n)``, containing ``f(x, u, w)`` for every ``x`` in ``[x_lo, x_hi]`` and
        ``w`` in ``[w_lo, w_hi]``."""
        mode = self.inclusion_mode
        if mode == "centred":
            return self.centred_inclusion(x_lo, x_hi, u, w_lo, w_hi)
        lo, hi = self.natural_inclusion(x_lo, x_hi, u, w_lo, w_hi)
        if mode == "natural" or (mode == "auto" and all(self.single_use)):
            return lo, hi
        c_lo, c_hi = self.centred_inclusion(x_lo, x_hi, u, w_lo, w_hi)
        use = np.ones(self.n, bool) if mode == "both" else ~np.array(self.single_use)
        return (np.where(use, np.maximum(lo, c_lo), lo), np.where(use, np.minimum(hi, c_hi), hi))

    def d(self, x, u, w, xh, wh):
        """Decomposition-style access to :meth:`inclusion`, as :mod:`safemm.reach` calls it.

        For ``x <= xh`` (the lower corner of eq. (10)) returns the lower bound of ``f``
        over the box ``[x, xh] x [w, wh]``, for ``xh <= x`` the upper bound over
        ``[xh, x] x [wh, w]``. The bound holds over the whole box (including ``x_i``), so
        the frozen-slope step's ``s_lo <= f <= s_hi`` on the enclosure is sound; with the
        natural inclusion (isotone) it is also non-decreasing in ``x`` and ``w`` and
        non-increasing in ``xh`` and ``wh`` (conditions 2-4 of section IV-A), and equals
        ``f`` on points up to the outward rounding.
        """
        x, xh = np.asarray(x, float), np.asarray(xh, float)
        w, wh = np.asarray(w, float), np.asarray(wh, float)
        key = (np.minimum(x, xh), np.maximum(x, xh), np.asarray(u, float),
               np.minimum(w, wh), np.maximum(w, wh))
        memo = self._memo
        if memo and all(a.shape == b.shape and np.array_equal(a, b) for a, b in zip(memo[0], key)):
            lo, hi = memo[1]
        else:
            lo, hi = self.inclusion(*key)
            memo[:] = [tuple(np.array(a, copy=True) for a in key), (lo, hi)]
        x_le, x_ge = np.all(x <= xh, axis=-1), np.all(xh <= x, axis=-1)
        if not np.all(x_le | x_ge):
            idx = tuple(int(i) for i in np.argwhere(~(x_le | x_ge))[0])
            raise ValueError(
                f"{self.name}: d needs ordered arguments (x <= xh or xh <= x); first unordered "
                f"pair at index {idx}"
            )
        # a point box in x is ordered both ways: the order of w decides, and on a point in
        # both the decomposition is f itself (condition 1), the middle of the inclusion
        w_lt = np.all(w <= wh, axis=-1) & np.any(w < wh, axis=-1)
        w_gt = np.all(wh <= w, axis=-1) & np.any(wh < w, axis=-1)
        point = x_le & x_ge
        lower = (x_le & ~point) | (point & w_lt)
        upper = (x_ge & ~point) | (point & w_gt)
        mid = 0.5 * lo + 0.5 * hi
        return np.where(lower[..., None], lo, np.where(upper[..., None], hi, mid))

def declare(
    name: str,
    *,
    states: Mapping[str, str],
    inputs: Mapping[str, str],
    unknowns: Mapping[str, tuple[str, Sequence[str]]],
    input_box,
    f: Callable,
    inclusion: str = "auto",
    params: object = None,
    planes: Sequence = (),
) -> DeclaredSystem:
    """Declare a system of eq. (2) (a :class:`DeclaredSystem`).

    Parameters
    ----------
    name : str
        Short identifier.
    states, inputs : mapping of str to str
        Names to units, in order (``{"x": "m", "v": "m/s"}``).
    unknowns : mapping of str to (unit, sequence of state names)
        Each unknown function's unit and the states that feed it.
    input_box : Box or (lo, hi)
        The input constraint set ``U`` (input units).
    f : callable
        ``f(x, u, w)`` on casadi ``SX`` column vectors, returning ``n`` expressions.
    inclusion : {"auto", "natural", "centred", "both"}
        See :attr:`DeclaredSystem.inclusion_mode`.
    params : object, optional
        Kept as :attr:`DeclaredSystem.params`.
    planes : sequence of pairs of state names or indices, optional
        :attr:`DeclaredSystem.planes`: the state pairs plots draw.

    Raises
    ------
    ValueError
        For unsupported operations, wrong dimensions, an unknown function fed by a state
        that does not exist, non-finite constants, or a malformed declaration.
    """
    box = input_box if isinstance(input_box, Box) else Box(*input_box)
    unk = dict(unknowns)
    for k, v in unk.items():
        if not (isinstance(v, tuple | list) and len(v) == 2 and isinstance(v[0], str)):
            raise ValueError(
                f"{name}: unknown function {k!r} must be declared as (unit, states), got {v!r}"
            )
        if isinstance(v[1], str):
            raise ValueError(
                f"{name}: unknown function {k!r}: its states must be a sequence of names, got "
                f"the string {v[1]!r} (write ({v[1]!r},))"
            )
    return DeclaredSystem(
        name=name,
        state_names=tuple(states),
        state_units=tuple(states.values()),
        input_names=tuple(inputs),
        input_units=tuple(inputs.values()),
        disturbance_names=tuple(unk),
        disturbance_units=tuple(v[0] for v in unk.values()),
        unknown_inputs=tuple(tuple(v[1]) for v in unk.values()),
        input_box=box,
        dynamics=f,
        inclusion_mode=inclusion,
        params=params,
        planes=tuple(tuple(p) for p in planes),
    )


def declare_car(params: CarParams | None = None) -> DeclaredSystem:
    """The kinematic bicycle of eqs. (13)-(15) declared (same names, units, ``U`` and
    unknown function as :class:`safemm.systems.KinematicBicycle`; its inclusion is the
    decomposition of eq. (16) at the corners, up to the outward rounding)."""
    p = params or CarParams()

    def f(x, u, w):
        beta = ca.atan(p.l_r / (p.l_f + p.l_r) * ca.tan(u[1]))  # eq. (14)
        return [x[3] * ca.cos(x[2] + beta), x[3] * ca.sin(x[2] + beta),
                x[3] / p.l_r * ca.sin(beta), (1 - w[0]) * u[0]]  # eqs. (13), (15)

    return declare(
        "car",
        states={"X": "m", "Y": "m", "psi": "rad", "v": "m/s"},
        inputs={"a": "m/s^2", "delta": "rad"},
        unknowns={"g": ("1", ("X", "Y"))},
        input_box=([-p.a_max, -p.delta_max], [p.a_max, p.delta_max]),
        f=f,
        params=p,
    )


def declare_quadrotor(params: QuadParams | None = None) -> DeclaredSystem:
    """The planar quadrotor of eq. (23) declared (as
    :class:`safemm.systems.PlanarQuadrotor`; its inclusion is eq. (24) at the corners, up
    to the outward rounding)."""
    p = params or QuadParams()
    return declare(
        "quadrotor",
        states={"y": "m", "vy": "m/s", "z": "m", "vz": "m/s", "theta": "rad", "omega": "rad/s"},
        inputs={"u1": "m/s^2", "u2": "rad/s^2"},
        unknowns={"g1": ("m/s^2", ("z",)), "g2": ("m/s^2", ("z",))},
        input_box=([-p.u1_max, -p.u2_max], [p.u1_max, p.u2_max]),
        f=lambda x, u, w: [x[1], -u[0] * ca.sin(x[4]) + w[0], x[3],
                           u[0] * ca.cos(x[4]) - p.a_g + w[1], x[5], u[1]],  # eq. (23)
        params=p,
    )


def load_system(spec: str) -> System:
    """Load a user system named ``"module:attribute"`` or ``"path/to/file.py:attribute"``.

    The attribute is a system (a :class:`DeclaredSystem` or any object satisfying the
    :class:`~safemm.systems.System` protocol) or a callable without arguments that returns
    one. A relative file path is taken from the working directory.

    Raises
    ------
    ValueError
        For a malformed spec, a missing file or module, a missing attribute, or an object
        that is not a system; the message names the spec.
    """
    if not isinstance(spec, str) or ":" not in spec:
        raise ValueError(f"a user system is named 'module:attribute' or 'file.py:attribute', got {spec!r}")
    where, attr = spec.rsplit(":", 1)
    if not where or not attr.isidentifier():
        raise ValueError(f"a user system is named 'module:attribute' or 'file.py:attribute', got {spec!r}")
    if where.endswith(".py") or "/" in where or "\\" in where:
        path = Path(where).expanduser().resolve()
        if not path.is_file():
            raise ValueError(f"system {spec!r}: no file {str(path)!r}")
        name = f"safemm_user_{path.stem}_{abs(hash(str(path))):x}"
        loader = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(loader)
        loader.loader.exec_module(module)
    else:
        try:
            module = importlib.import_module(where)
        except ImportError as e:
            raise ValueError(f"system {spec!r}: cannot import {where!r} ({e})") from e
    if not hasattr(module, attr):
        public = sorted(k for k in vars(module) if not k.startswith("_"))
        raise ValueError(f"system {spec!r}: {where!r} has no attribute {attr!r} (it has {public})")
    obj = getattr(module, attr)
    if callable(obj) and not isinstance(obj, System):
        obj = obj()
    if not isinstance(obj, System):
        raise ValueError(
            f"system {spec!r} is a {type(obj).__name__}, not a system (declare one with "
            "safemm.declare.declare)"
        )
    return obj
