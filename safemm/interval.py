"""Interval arithmetic with interval derivatives (forward mode), for closed-loop inclusions.

A :class:`Dual` holds, for a batch of ``N`` boxes, an interval enclosing the range of a
function over each box and an interval enclosing every partial derivative of it over the
box. A control law written once against an ``ops`` namespace (:data:`NUMPY_OPS` for
points, :data:`DUAL_OPS` for boxes) thus gives both its value at points and a sound
enclosure of its Jacobian over boxes: the mean-value (centred) inclusion that keeps the
stabilising effect of feedback (:mod:`safemm.certify`).

Soundness: every operation returns an interval that contains the exact range of the
result over the box, and a derivative interval that contains the exact derivative at
every point of the box (chain and product rules applied to enclosures). Floating-point
rounding is not directed; :mod:`safemm.certify` pads its slopes by a relative 1e-9.

Centred values: variables made by :func:`affine_variables` also carry the value at the
box's centre ``c`` and the variables' radii ``r``. Every operation then intersects its
natural range with the mean-value form ``f(c) + [f'] (v - c)``, i.e.
``f(c) +- sum_j max(|glo_j|, |ghi_j|) r_j`` (sound: the gradient interval encloses the
gradient at every point of the convex box). That keeps correlations that the natural
range loses: a linear combination of states that are themselves linear in the
variables gets its exact range, not the sum of its terms' ranges, and a saturation
downstream sees the tight range (its derivative interval then stays thin).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Dual", "NUMPY_OPS", "DUAL_OPS", "OPS", "affine_variables", "imul", "variables"]


def imul(alo, ahi, blo, bhi):
    """Range of ``a * b`` over ``a in [alo, ahi]``, ``b in [blo, bhi]`` (elementwise)."""
    p1, p2, p3, p4 = alo * blo, alo * bhi, ahi * blo, ahi * bhi
    return (np.minimum(np.minimum(p1, p2), np.minimum(p3, p4)),
            np.maximum(np.maximum(p1, p2), np.maximum(p3, p4)))


@dataclass(frozen=True)
class Dual:
    """Interval value ``[lo, hi]`` (shape ``(N,)``) and interval gradient ``[glo, ghi]``
    (shape ``(N, V)``, one column per variable); optionally the value ``c`` at the
    variables' centre and their radii ``r`` (``(N, V)``), for the centred ranges of the
    module docstring."""

    lo: np.ndarray
    hi: np.ndarray
    glo: np.ndarray
    ghi: np.ndarray
    c: np.ndarray | None = None
    r: np.ndarray | None = None

    def _new(self, lo, hi, glo, ghi, c, o=None) -> Dual:
        """A result of this operand (and ``o``): its range tightened by the mean-value form
        when centres are known."""
        r = self.r if self.r is not None else getattr(o, "r", None)
        if c is None or r is None or (isinstance(o, Dual) and o.c is None):
            return Dual(lo, hi, glo, ghi)
        spread = np.einsum("nj,nj->n", np.maximum(np.abs(glo), np.abs(ghi)), r)
        # a relative 1e-12 covers the rounding of the centre value
        pad = 1e-12 * (1.0 + np.abs(c) + spread)
        lo = np.maximum(lo, c - spread - pad)
        hi = np.minimum(hi, c + spread + pad)
        return Dual(lo, hi, glo, ghi, c, r)

    # -- arithmetic ---------------------------------------------------------------------
    def __add__(self, o):
        if isinstance(o, Dual):
            c = None if self.c is None or o.c is None else self.c + o.c
            return self._new(self.lo + o.lo, self.hi + o.hi, self.glo + o.glo,
                             self.ghi + o.ghi, c, o)
        return Dual(self.lo + o, self.hi + o, self.glo, self.ghi,
                    None if self.c is None else self.c + o, self.r)

    __radd__ = __add__

    def __neg__(self):
        return Dual(-self.hi, -self.lo, -self.ghi, -self.glo,
                    None if self.c is None else -self.c, self.r)

    def __sub__(self, o):
        return self + (-o)

    def __rsub__(self, o):
        return (-self) + o

    def __mul__(self, o):
        if isinstance(o, Dual):
            lo, hi = imul(self.lo, self.hi, o.lo, o.hi)
            # d(ab) = a db + b da, each factor enclosed over the box
            a1, b1 = imul(self.lo[:, None], self.hi[:, None], o.glo, o.ghi)
            a2, b2 = imul(o.lo[:, None], o.hi[:, None], self.glo, self.ghi)
            c = None if self.c is None or o.c is None else self.c * o.c
            return self._new(lo, hi, a1 + a2, b1 + b2, c, o)
        k = float(o)
        c = None if self.c is None else k * self.c
        if k >= 0:
            return Dual(k * self.lo, k * self.hi, k * self.glo, k * self.ghi, c, self.r)
        return Dual(k * self.hi, k * self.lo, k * self.ghi, k * self.glo, c, self.r)

    __rmul__ = __mul__

    def __truediv__(self, o):
        if isinstance(o, Dual):
            return self * o.reciprocal()
        return self * (1.0 / float(o))

    def __rtruediv__(self, o):
        return self.reciprocal() * float(o)

    def reciprocal(self) -> Dual:
        """``1 / a`` for an interval that excludes 0 (a ``ValueError`` otherwise)."""
        if np.any((self.lo <= 0) & (self.hi >= 0)):
            i = int(np.argmax((self.lo <= 0) & (self.hi >= 0)))
            raise ValueError(
                f"division by an interval holding 0: [{self.lo[i]:g}, {self.hi[i]:g}] at box {i}"
            )
        lo, hi = 1.0 / self.hi, 1.0 / self.lo
        # d(1/a) = -da / a^2, with 1/a^2 in [lo^2, hi^2] (same sign throughout)
        s_lo, s_hi = np.minimum(lo * lo, hi * hi), np.maximum(lo * lo, hi * hi)
        glo, ghi = imul(-s_hi[:, None], -s_lo[:, None], self.glo, self.ghi)
        return self._new(lo, hi, glo, ghi, None if self.c is None else 1.0 / self.c)

    def _chain(self, lo, hi, dlo, dhi, point=None) -> Dual:
        """Compose with a scalar function of range ``[lo, hi]`` and derivative range
        ``[dlo, dhi]`` over this interval; ``point`` evaluates it at the centre value."""
        glo, ghi = imul(dlo[:, None], dhi[:, None], self.glo, self.ghi)
        c = None if self.c is None or point is None else point(self.c)
        return self._new(lo, hi, glo, ghi, c)


def _abs_range(lo, hi):
    """Range of ``|a|`` over ``[lo, hi]``."""
    amin = np.where((lo <= 0) & (hi >= 0), 0.0, np.minimum(np.abs(lo), np.abs(hi)))
    return amin, np.maximum(np.abs(lo), np.abs(hi))


def _has(lo, hi, phase):
    """Whether ``phase + 2 pi k`` lies in ``[lo, hi]`` for some integer ``k``."""
    k = np.ceil((lo - phase) / (2 * np.pi))
    return phase + 2 * np.pi * k <= hi


def _sin_range(lo, hi):
    mn = np.where(_has(lo, hi, -0.5 * np.pi), -1.0, np.minimum(np.sin(lo), np.sin(hi)))
    mx = np.where(_has(lo, hi, 0.5 * np.pi), 1.0, np.maximum(np.sin(lo), np.sin(hi)))
    return mn, mx


def _cos_range(lo, hi):
    mn = np.where(_has(lo, hi, np.pi), -1.0, np.minimum(np.cos(lo), np.cos(hi)))
    mx = np.where(_has(lo, hi, 0.0), 1.0, np.maximum(np.cos(lo), np.cos(hi)))
    return mn, mx


class _DualOps:
    """Elementary functions on :class:`Dual` (tight ranges, sound derivative ranges)."""

    @staticmethod
    def soft_clip(a: Dual, lim: float, knee: float) -> Dual:
        """Soft clip on a :class:`Dual`: monotone, slope 1 inside ``[-knee, knee]`` and
        ``sech^2`` of the distance beyond it outside."""
        lo, hi = _soft_clip(a.lo, lim, knee), _soft_clip(a.hi, lim, knee)
        s_lo, s_hi = _soft_clip_slope(a.lo, lim, knee), _soft_clip_slope(a.hi, lim, knee)
        touches = (a.hi >= -knee) & (a.lo <= knee)
        dhi = np.where(touches, 1.0, np.maximum(s_lo, s_hi))
        dlo = np.minimum(s_lo, s_hi)
        return a._chain(lo, hi, dlo, dhi, lambda v: _soft_clip(v, lim, knee))

    @staticmethod
    def sin(a: Dual) -> Dual:
        lo, hi = _sin_range(a.lo, a.hi)
        dlo, dhi = _cos_range(a.lo, a.hi)
        return a._chain(lo, hi, dlo, dhi, np.sin)

    @staticmethod
    def cos(a: Dual) -> Dual:
        lo, hi = _cos_range(a.lo, a.hi)
        slo, shi = _sin_range(a.lo, a.hi)
        return a._chain(lo, hi, -shi, -slo, np.cos)

    @staticmethod
    def tan(a: Dual) -> Dual:
        """``tan`` on intervals inside ``(-pi/2, pi/2)`` (a ``ValueError`` otherwise)."""
        if np.any((a.lo <= -0.5 * np.pi) | (a.hi >= 0.5 * np.pi)):
            i = int(np.argmax((a.lo <= -0.5 * np.pi) | (a.hi >= 0.5 * np.pi)))
            raise ValueError(f"tan over [{a.lo[i]:g}, {a.hi[i]:g}] leaves (-pi/2, pi/2)")
        lo, hi = np.tan(a.lo), np.tan(a.hi)
        tmin, tmax = _abs_range(lo, hi)
        return a._chain(lo, hi, 1.0 + tmin * tmin, 1.0 + tmax * tmax, np.tan)

    @staticmethod
    def tanh(a: Dual) -> Dual:
        lo, hi = np.tanh(a.lo), np.tanh(a.hi)
        tmin, tmax = _abs_range(lo, hi)
        return a._chain(lo, hi, 1.0 - tmax * tmax, 1.0 - tmin * tmin, np.tanh)

    @staticmethod
    def ssat(a: Dual, lo_lim: float, hi_lim: float) -> Dual:
        """Smooth saturation :func:`ssat` into ``(lo_lim, hi_lim)`` (``lo_lim < 0 < hi_lim``)."""
        # piecewise r tanh(a / r), r = hi_lim above 0 and -lo_lim below: monotone, slope 1
        # at 0, slope sech^2(a / r) elsewhere
        r_lo, r_hi = -float(lo_lim), float(hi_lim)
        lo = np.where(a.lo >= 0, r_hi * np.tanh(a.lo / r_hi), r_lo * np.tanh(a.lo / r_lo))
        hi = np.where(a.hi >= 0, r_hi * np.tanh(a.hi / r_hi), r_lo * np.tanh(a.hi / r_lo))

        def slope(v):
            r = np.where(v >= 0, r_hi, r_lo)
            t = np.tanh(v / r)
            return 1.0 - t * t

        s_lo, s_hi = slope(a.lo), slope(a.hi)
        dlo = np.minimum(s_lo, s_hi)
        dhi = np.where((a.lo <= 0) & (a.hi >= 0), 1.0, np.maximum(s_lo, s_hi))
        return a._chain(lo, hi, dlo, dhi, lambda v: _NumpyOps.ssat(v, lo_lim, hi_lim))

    @staticmethod
    def sq(a: Dual) -> Dual:
        """``a^2`` (tighter than ``a * a``, which treats the factors as independent)."""
        lo, hi = _abs_range(a.lo, a.hi)
        return a._chain(lo * lo, hi * hi, 2.0 * a.lo, 2.0 * a.hi, np.square)

    @staticmethod
    def sqrt(a: Dual) -> Dual:
        """``sqrt`` on intervals inside ``[0, inf)`` (a ``ValueError`` otherwise)."""
        if np.any(a.lo < 0):
            i = int(np.argmax(a.lo < 0))
            raise ValueError(f"sqrt over [{a.lo[i]:g}, {a.hi[i]:g}] leaves [0, inf)")
        lo, hi = np.sqrt(a.lo), np.sqrt(a.hi)
        with np.errstate(divide="ignore"):
            return a._chain(lo, hi, 0.5 / np.maximum(hi, 1e-300),
                            np.where(lo > 0, 0.5 / np.maximum(lo, 1e-300), JUMP), np.sqrt)

    @staticmethod
    def exp(a: Dual) -> Dual:
        lo, hi = np.exp(a.lo), np.exp(a.hi)
        return a._chain(lo, hi, lo, hi, np.exp)

    @staticmethod
    def log(a: Dual) -> Dual:
        """``log`` on intervals inside ``(0, inf)`` (a ``ValueError`` otherwise)."""
        if np.any(a.lo <= 0):
            i = int(np.argmax(a.lo <= 0))
            raise ValueError(f"log over [{a.lo[i]:g}, {a.hi[i]:g}] leaves (0, inf)")
        return a._chain(np.log(a.lo), np.log(a.hi), 1.0 / a.hi, 1.0 / a.lo, np.log)

    @staticmethod
    def atan(a: Dual) -> Dual:
        smin, smax = _abs_range(a.lo, a.hi)
        return a._chain(np.arctan(a.lo), np.arctan(a.hi), 1.0 / (1.0 + smax * smax),
                        1.0 / (1.0 + smin * smin), np.arctan)

    @staticmethod
    def fabs(a: Dual) -> Dual:
        """``|a|``: Lipschitz, its Clarke derivative hull ``[-1, 1]`` where ``a`` may be 0."""
        lo, hi = _abs_range(a.lo, a.hi)
        dlo = np.where(a.lo >= 0, 1.0, -1.0)
        dhi = np.where(a.hi <= 0, -1.0, 1.0)
        return a._chain(lo, hi, dlo, dhi, np.abs)

    @staticmethod
    def sign(a: Dual) -> Dual:
        return _step(a, np.sign(a.lo), np.sign(a.hi), (a.lo > 0) | (a.hi < 0))

    @staticmethod
    def fmin(a, b) -> Dual:
        """``min(a, b)``: Lipschitz; the hull of both gradients where either may be the
        smaller (Clarke)."""
        like = a if isinstance(a, Dual) else b
        a, b = _as_dual(a, like), _as_dual(b, like)
        # strictly apart: at a tie the Clarke gradient holds both (Lebourg's theorem)
        first = (a.hi < b.lo)[:, None]
        second = (b.hi < a.lo)[:, None]
        glo = np.where(first, a.glo, np.where(second, b.glo, np.minimum(a.glo, b.glo)))
        ghi = np.where(first, a.ghi, np.where(second, b.ghi, np.maximum(a.ghi, b.ghi)))
        lo, hi = np.minimum(a.lo, b.lo), np.minimum(a.hi, b.hi)
        c = None if a.c is None or b.c is None else np.minimum(a.c, b.c)
        return a._new(lo, hi, glo, ghi, c, b)

    @staticmethod
    def fmax(a, b) -> Dual:
        like = a if isinstance(a, Dual) else b
        a, b = _as_dual(a, like), _as_dual(b, like)
        return -_DualOps.fmin(-a, -b)

    @staticmethod
    def lt(a, b) -> Dual:
        """``1.0`` where ``a < b``, else ``0.0`` (a comparison: piecewise constant)."""
        like = a if isinstance(a, Dual) else b
        a, b = _as_dual(a, like), _as_dual(b, like)
        yes, no = a.hi < b.lo, a.lo >= b.hi
        return _step(a, np.where(yes, 1.0, 0.0), np.where(no, 0.0, 1.0), yes | no)

    @staticmethod
    def le(a, b) -> Dual:
        like = a if isinstance(a, Dual) else b
        a, b = _as_dual(a, like), _as_dual(b, like)
        yes, no = a.hi <= b.lo, a.lo > b.hi
        return _step(a, np.where(yes, 1.0, 0.0), np.where(no, 0.0, 1.0), yes | no)

    @staticmethod
    def if_else(c, a, b) -> Dual:
        """``a`` where the condition ``c`` (a comparison's 0 or 1) holds, else ``b``."""
        like = next(v for v in (c, a, b) if isinstance(v, Dual))
        return _dual_select(_as_dual(c, like), _as_dual(a, like), _as_dual(b, like))

    @staticmethod
    def logic_not(c) -> Dual:
        """``1 - c`` of a condition (casadi's ``not``)."""
        return 1.0 - c

    @staticmethod
    def if_else_zero(c, a) -> Dual:
        """casadi's ``if_else_zero``: ``a`` where ``c`` holds, else 0."""
        return _DualOps.if_else(c, a, 0.0)


JUMP = 1e300
"""Derivative bound given where a discontinuous operation (``sign``, a comparison,
``if_else`` with an undecided condition) may jump inside a box: effectively unbounded, so
every mean-value form over that box is vacuous and the natural range stands (sound)."""


def _const_like(a: Dual, v) -> Dual:
    """The number ``v`` as a :class:`Dual` shaped like ``a`` (zero gradient)."""
    v = np.broadcast_to(np.asarray(v, float), a.lo.shape).copy()
    z = np.zeros_like(a.glo)
    return Dual(v, v, z, z, None if a.c is None else v, a.r)


def _as_dual(a, like: Dual) -> Dual:
    return a if isinstance(a, Dual) else _const_like(like, a)


def _step(a: Dual, lo, hi, decided) -> Dual:
    """A piecewise-constant result ``[lo, hi]``: zero derivative where ``decided``, else
    :data:`JUMP`."""
    g = np.where(decided[:, None], 0.0, JUMP) * np.ones_like(a.glo)
    return Dual(np.asarray(lo, float), np.asarray(hi, float), -g, g)


def _dual_select(c: Dual, a: Dual, b: Dual) -> Dual:
    """``a`` where the condition ``c`` (values in {0, 1}) is 1, ``b`` where it is 0; where
    undecided the hull of both with a :data:`JUMP` derivative."""
    one = c.lo >= 1.0
    zero = c.hi <= 0.0
    lo = np.where(one, a.lo, np.where(zero, b.lo, np.minimum(a.lo, b.lo)))
    hi = np.where(one, a.hi, np.where(zero, b.hi, np.maximum(a.hi, b.hi)))
    jump = np.where(one | zero, 0.0, JUMP)[:, None]
    glo = np.where(one[:, None], a.glo, np.where(zero[:, None], b.glo,
                                                   np.minimum(a.glo, b.glo) - jump))
    ghi = np.where(one[:, None], a.ghi, np.where(zero[:, None], b.ghi,
                                                   np.maximum(a.ghi, b.ghi) + jump))
    return Dual(lo, hi, glo, ghi)


def _soft_clip(v, lim, knee):
    """Identity on ``[-knee, knee]``, then ``knee + (lim - knee) tanh((|v| - knee) / (lim -
    knee))`` with the sign of ``v``: C1, monotone, values in ``(-lim, lim)``."""
    a = np.abs(v)
    r = lim - knee
    out = np.where(a <= knee, a, knee + r * np.tanh((a - knee) / r))
    return np.sign(v) * out


def _soft_clip_slope(v, lim, knee):
    a = np.abs(v)
    t = np.tanh(np.maximum(a - knee, 0.0) / (lim - knee))
    return np.where(a <= knee, 1.0, 1.0 - t * t)


class _NumpyOps:
    """The same functions on points (numpy arrays)."""

    @staticmethod
    def soft_clip(a, lim: float, knee: float):
        """:func:`_soft_clip`: exact inside ``[-knee, knee]``, saturating smoothly to ``lim``."""
        return _soft_clip(np.asarray(a, float), float(lim), float(knee))

    sin = staticmethod(np.sin)
    cos = staticmethod(np.cos)
    tan = staticmethod(np.tan)
    tanh = staticmethod(np.tanh)

    sq = staticmethod(np.square)
    sqrt = staticmethod(np.sqrt)
    exp = staticmethod(np.exp)
    log = staticmethod(np.log)
    atan = staticmethod(np.arctan)
    fabs = staticmethod(np.abs)
    sign = staticmethod(np.sign)
    fmin = staticmethod(np.minimum)
    fmax = staticmethod(np.maximum)

    @staticmethod
    def lt(a, b):
        return np.less(a, b).astype(float)

    @staticmethod
    def le(a, b):
        return np.less_equal(a, b).astype(float)

    @staticmethod
    def if_else(c, a, b):
        return np.where(np.asarray(c) != 0, a, b)

    @staticmethod
    def logic_not(c):
        return (np.asarray(c) == 0).astype(float)

    @staticmethod
    def if_else_zero(c, a):
        return np.where(np.asarray(c) != 0, a, 0.0)

    @staticmethod
    def ssat(a, lo_lim: float, hi_lim: float):
        """Smooth saturation: ``hi_lim tanh(a / hi_lim)`` for ``a >= 0``, else
        ``-lo_lim tanh(a / -lo_lim)``; values in ``(lo_lim, hi_lim)``, slope 1 at 0."""
        a = np.asarray(a, float)
        return np.where(a >= 0, hi_lim * np.tanh(a / hi_lim), -lo_lim * np.tanh(a / -lo_lim))


OPS = ("soft_clip", "ssat", "sin", "cos", "tan", "tanh", "sq", "sqrt", "exp", "log", "atan",
       "fabs", "sign", "fmin", "fmax", "lt", "le", "logic_not", "if_else", "if_else_zero")
"""The functions both ``ops`` namespaces provide (laws call them as ``ops.<name>``)."""

NUMPY_OPS = _NumpyOps()
"""Elementary functions for point evaluation."""
DUAL_OPS = _DualOps()
"""Elementary functions for box evaluation (:class:`Dual`)."""


def variables(lo: np.ndarray, hi: np.ndarray) -> list[Dual]:
    """One :class:`Dual` per column of the boxes ``[lo, hi]`` (shape ``(N, V)``), each
    with the unit gradient of its own variable."""
    lo = np.asarray(lo, float)
    hi = np.asarray(hi, float)
    n_box, n_var = lo.shape
    out = []
    for j in range(n_var):
        g = np.zeros((n_box, n_var))
        g[:, j] = 1.0
        out.append(Dual(lo[:, j], hi[:, j], g, g))
    return out


def affine_variables(zlo: np.ndarray, zhi: np.ndarray, base: np.ndarray, v: np.ndarray,
                     wlo: np.ndarray, whi: np.ndarray) -> tuple[list[Dual], list[Dual]]:
    """Centred :class:`Dual` variables for states ``x = base + V z`` over boxes
    ``z in [zlo, zhi]`` (``(N, n)``) and extra variables ``w in [wlo, whi]`` (``(N, p)``).

    The gradients are taken with respect to ``(z, w)``: each ``x_i`` has the exact
    gradient ``V[i]`` and the exact range ``base_i + V[i] zc +- |V[i]| zr`` (the hull of the
    parallelotope); every later operation is intersected with its mean-value form
    (module docstring). Returns ``(x_vars, w_vars)``."""
    zlo, zhi = np.asarray(zlo, float), np.asarray(zhi, float)
    wlo, whi = np.asarray(wlo, float), np.asarray(whi, float)
    v = np.asarray(v, float)
    n_box, n = zlo.shape
    p = wlo.shape[1]
    zc, zr = 0.5 * (zlo + zhi), 0.5 * (zhi - zlo)
    wc, wr = 0.5 * (wlo + whi), 0.5 * (whi - wlo)
    rad = np.concatenate([zr, wr], 1)
    xc = base + zc @ v.T
    xr = zr @ np.abs(v).T
    xs = []
    for i in range(v.shape[0]):
        g = np.zeros((n_box, n + p))
        g[:, :n] = v[i]
        xs.append(Dual(xc[:, i] - xr[:, i], xc[:, i] + xr[:, i], g, g, xc[:, i], rad))
    ws = []
    for j in range(p):
        g = np.zeros((n_box, n + p))
        g[:, n + j] = 1.0
        ws.append(Dual(wlo[:, j], whi[:, j], g, g, wc[:, j], rad))
    return xs, ws
