"""Hyperrectangles ``[lo, hi]`` (paper section II) as a small frozen value type."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["Box", "as_vector"]


def as_vector(value: Any, name: str, size: int | None = None) -> np.ndarray:
    """Return ``value`` as a finite-or-infinite 1-D float array, never NaN.

    Parameters
    ----------
    value : array_like
        The vector to check.
    name : str
        Name used in error messages.
    size : int, optional
        Required length.

    Raises
    ------
    ValueError
        If the array is not 1-D, has the wrong length or holds NaN.
    """
    a = np.array(value, dtype=float)
    if a.ndim == 0:
        a = a.reshape(1)
    if a.ndim != 1:
        raise ValueError(f"{name} must be a 1-D vector, got shape {a.shape}")
    if size is not None and a.shape[0] != size:
        raise ValueError(f"{name} must have {size} components, got {a.shape[0]}: {a.tolist()}")
    nan = np.flatnonzero(np.isnan(a))
    if nan.size:
        raise ValueError(f"{name} has NaN in component(s) {nan.tolist()}: {a.tolist()}")
    return a


@dataclass(frozen=True, eq=False)
class Box:
    """The hyperrectangle ``[lo, hi] = {z : lo <= z <= hi}`` (paper section II).

    Components may be infinite (a free coordinate is ``[-inf, inf]``); NaN is rejected.

    Parameters
    ----------
    lo, hi : array_like, shape (n,)
        Lower and upper corners, ``lo <= hi`` componentwise.

    Raises
    ------
    ValueError
        If the shapes differ, a component is NaN, or ``lo > hi`` in some component; the
        message names the offending components and their values.
    """

    lo: np.ndarray
    hi: np.ndarray

    def __init__(self, lo: Any, hi: Any) -> None:
        lo_a = as_vector(lo, "Box lo")
        hi_a = as_vector(hi, "Box hi")
        if lo_a.shape != hi_a.shape:
            raise ValueError(
                f"Box lo and hi must have the same shape, got {lo_a.shape} and {hi_a.shape}"
            )
        bad = np.flatnonzero(lo_a > hi_a)
        if bad.size:
            pairs = ", ".join(f"[{i}]: lo={lo_a[i]:g} > hi={hi_a[i]:g}" for i in bad)
            raise ValueError(f"Box is inverted in component(s) {bad.tolist()} ({pairs})")
        lo_a.setflags(write=False)
        hi_a.setflags(write=False)
        object.__setattr__(self, "lo", lo_a)
        object.__setattr__(self, "hi", hi_a)

    # -- construction -------------------------------------------------------------------
    @classmethod
    def point(cls, x: Any) -> Box:
        """The degenerate box ``[x, x]``."""
        x = as_vector(x, "Box point")
        return cls(x, x)

    @classmethod
    def from_stacked(cls, a: Any) -> Box:
        """Box ``[[a]]`` from the stacked form ``a = (x, x_hat)`` of eq. (1)."""
        a = as_vector(a, "stacked box")
        if a.shape[0] % 2:
            raise ValueError(f"a stacked box has even length 2n, got {a.shape[0]}")
        n = a.shape[0] // 2
        return cls(a[:n], a[n:])

    def stacked(self) -> np.ndarray:
        """The stacked form ``(lo, hi)`` in R^{2n} of eq. (1)."""
        return np.concatenate([self.lo, self.hi])

    # -- properties ---------------------------------------------------------------------
    @property
    def dim(self) -> int:
        """Number of components ``n``."""
        return int(self.lo.shape[0])

    @property
    def width(self) -> np.ndarray:
        """``hi - lo``, shape (n,)."""
        return self.hi - self.lo

    @property
    def center(self) -> np.ndarray:
        """``(lo + hi) / 2``, shape (n,); a free component ``[-inf, inf]`` has centre 0."""
        with np.errstate(invalid="ignore"):
            c = 0.5 * (self.lo + self.hi)
        return np.where(np.isnan(c), 0.0, c)

    # -- relations ----------------------------------------------------------------------
    def _check_dim(self, n: int, what: str) -> None:
        if n != self.dim:
            raise ValueError(f"{what} has {n} components, the box has {self.dim}")

    def contains(self, other: Box | Any) -> bool:
        """Whether a point, or a whole box, lies in this box (closed)."""
        if isinstance(other, Box):
            self._check_dim(other.dim, "box")
            return bool(np.all(self.lo <= other.lo) and np.all(other.hi <= self.hi))
        p = as_vector(other, "point")
        self._check_dim(p.shape[0], "point")
        return bool(np.all(self.lo <= p) and np.all(p <= self.hi))

    def intersects(self, other: Box) -> bool:
        """Whether the closed boxes meet: Observation 1, eq. (19).

        ``[x, x'] ∩ [y, y'] != ∅  <=>  (x, x') <=_SE (y', y)``, i.e. ``x <= y'`` and
        ``y <= x'`` componentwise.
        """
        self._check_dim(other.dim, "box")
        return bool(np.all(self.lo <= other.hi) and np.all(other.lo <= self.hi))

    def hull(self, other: Box) -> Box:
        """Smallest box containing both."""
        self._check_dim(other.dim, "box")
        return Box(np.minimum(self.lo, other.lo), np.maximum(self.hi, other.hi))

    def project(self, dims: Any) -> Box:
        """The box of the components ``dims``."""
        idx = np.asarray(dims, dtype=int)
        return Box(self.lo[idx], self.hi[idx])

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Box):
            return NotImplemented
        return bool(np.array_equal(self.lo, other.lo) and np.array_equal(self.hi, other.hi))

    def __hash__(self) -> int:
        # adding 0.0 maps -0.0 to 0.0, so boxes that compare equal hash alike
        return hash(((self.lo + 0.0).tobytes(), (self.hi + 0.0).tobytes()))

    def __repr__(self) -> str:
        return f"Box(lo={self.lo.tolist()}, hi={self.hi.tolist()})"
