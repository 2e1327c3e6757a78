"""Decomposition functions of the elementary operations (paper section IV-A, eq. (16)).

A decomposition function ``d(x, x_hat)`` of ``f`` satisfies ``d(x, x) = f(x)``, is
non-decreasing in ``x`` and non-increasing in ``x_hat``. The *tight* decomposition of a
scalar function equals its exact minimum over ``[x, x_hat]`` when ``x <= x_hat`` and its
exact maximum over ``[x_hat, x]`` when ``x_hat <= x``; evaluated at the lower and upper
corner of a box it gives the exact range.

All functions are vectorised over numpy arrays with broadcasting.
"""

from __future__ import annotations

import numpy as np

__all__ = ["d_mul", "d_sin", "d_cos", "d_linear", "sin_range", "cos_range"]

_TWO_PI = 2.0 * np.pi
_HALF_PI = 0.5 * np.pi


def _contains_critical(lo: np.ndarray, hi: np.ndarray, phase: float) -> np.ndarray:
    """Whether ``phase + 2 pi k`` lies in ``[lo, hi]`` for some integer ``k``."""
    k = np.ceil((lo - phase) / _TWO_PI)
    return phase + _TWO_PI * k <= hi


def sin_range(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact range ``(min, max)`` of ``sin`` over ``[lo, hi]`` (``lo <= hi``).

    The extremes are the endpoint values unless a critical point ``pi/2 + k pi`` lies
    inside, where the range reaches ``+1`` or ``-1``.
    """
    lo = np.asarray(lo, dtype=float)
    hi = np.asarray(hi, dtype=float)
    s_lo, s_hi = np.sin(lo), np.sin(hi)
    mn = np.where(_contains_critical(lo, hi, -_HALF_PI), -1.0, np.minimum(s_lo, s_hi))
    mx = np.where(_contains_critical(lo, hi, _HALF_PI), 1.0, np.maximum(s_lo, s_hi))
    return mn, mx


def cos_range(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact range ``(min, max)`` of ``cos`` over ``[lo, hi]`` (``lo <= hi``)."""
    lo = np.asarray(lo, dtype=float)
    hi = np.asarray(hi, dtype=float)
    c_lo, c_hi = np.cos(lo), np.cos(hi)
    mn = np.where(_contains_critical(lo, hi, np.pi), -1.0, np.minimum(c_lo, c_hi))
    mx = np.where(_contains_critical(lo, hi, 0.0), 1.0, np.maximum(c_lo, c_hi))
    return mn, mx


def _tight(range_fn, a, ah):
    a = np.asarray(a, dtype=float)
    ah = np.asarray(ah, dtype=float)
    lo = np.minimum(a, ah)
    hi = np.maximum(a, ah)
    mn, mx = range_fn(lo, hi)
    return np.where(a <= ah, mn, mx)


def d_sin(a, ah):
    """Tight decomposition of ``sin``: ``min sin`` over ``[a, ah]`` if ``a <= ah``, else
    ``max sin`` over ``[ah, a]`` ([16, eqs. (74)-(75)]).

    Parameters
    ----------
    a, ah : array_like
        Broadcastable arrays of angles (rad).
    """
    return _tight(sin_range, a, ah)


def d_cos(a, ah):
    """Tight decomposition of ``cos``: ``min cos`` over ``[a, ah]`` if ``a <= ah``, else
    ``max cos`` over ``[ah, a]``."""
    return _tight(cos_range, a, ah)


def d_mul(b, bh):
    """Product decomposition ``d_{b1 b2}(b, bh)`` of eq. (16).

    ``min{b1 b2, bh1 b2, b1 bh2, bh1 bh2}`` if ``b <= bh`` componentwise, the maximum of
    the same four products if ``bh <= b``: the exact range of ``b1 * b2`` over the box
    spanned by the two arguments.

    Parameters
    ----------
    b, bh : tuple of two array_like
        ``(b1, b2)`` and ``(bh1, bh2)``; the arrays broadcast together.

    Raises
    ------
    ValueError
        For a pair that is ordered neither way (``b1 < bh1`` and ``b2 > bh2``, or the
        reverse): eq. (16) defines the decomposition on ordered pairs only, which is all
        an embedding system (eq. (7)) evaluates.
    """
    b1, b2 = (np.asarray(v, dtype=float) for v in b)
    c1, c2 = (np.asarray(v, dtype=float) for v in bh)
    lower = (b1 <= c1) & (b2 <= c2)
    upper = (c1 <= b1) & (c2 <= b2)
    if not np.all(lower | upper):
        idx = np.argwhere(~(lower | upper))[0]
        raise ValueError(
            "d_mul needs ordered arguments (b <= bh or bh <= b); first unordered pair at "
            f"index {tuple(int(i) for i in idx)}"
        )
    p1 = b1 * b2
    p2 = c1 * b2
    p3 = b1 * c2
    p4 = c1 * c2
    mn = np.minimum(np.minimum(p1, p2), np.minimum(p3, p4))
    mx = np.maximum(np.maximum(p1, p2), np.maximum(p3, p4))
    return np.where(lower, mn, mx)


def d_linear(c, b, bh):
    """Decomposition of ``c * b`` for a known coefficient ``c``: ``c b`` if ``c >= 0``
    else ``c bh``."""
    c = np.asarray(c, dtype=float)
    return np.where(c >= 0.0, c * np.asarray(b, dtype=float), c * np.asarray(bh, dtype=float))
