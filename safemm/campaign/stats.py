"""Rates with exact (Clopper-Pearson) confidence intervals, and the campaign's figures."""

from __future__ import annotations

import math

from scipy.stats import beta as _beta

__all__ = ["clopper_pearson", "rate"]


def clopper_pearson(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Exact two-sided confidence interval of a binomial proportion from ``k`` successes
    in ``n`` trials: ``[B(a/2; k, n-k+1), B(1-a/2; k+1, n-k)]`` with ``B`` the beta
    quantile and ``a = 1 - confidence`` (0 and 1 at the ends ``k = 0``, ``k = n``).

    ``clopper_pearson(0, 1000)`` is ``(0, 0.00368)``: no failure in 1,000 episodes bounds
    the failure rate by 0.37 % at 95 %.

    Raises
    ------
    ValueError
        If ``n < 1``, ``k`` is outside ``[0, n]`` or ``confidence`` outside ``(0, 1)``.
    """
    if isinstance(k, bool) or isinstance(n, bool) or int(k) != k or int(n) != n:
        raise ValueError(f"k and n must be integers, got k={k!r}, n={n!r}")
    k, n = int(k), int(n)
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    if not 0 <= k <= n:
        raise ValueError(f"k must lie in [0, n={n}], got {k}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence!r}")
    a = 1.0 - confidence
    lo = 0.0 if k == 0 else float(_beta.ppf(a / 2.0, k, n - k + 1))
    hi = 1.0 if k == n else float(_beta.ppf(1.0 - a / 2.0, k + 1, n - k))
    return lo, hi


def rate(k: int, n: int, confidence: float = 0.95) -> dict:
    """``{"k", "n", "rate", "lo", "hi"}`` with the Clopper-Pearson interval (NaN when
    ``n == 0``)."""
    if n == 0:
        return {"k": 0, "n": 0, "rate": math.nan, "lo": math.nan, "hi": math.nan}
    lo, hi = clopper_pearson(k, n, confidence)
    return {"k": int(k), "n": int(n), "rate": k / n, "lo": lo, "hi": hi}
