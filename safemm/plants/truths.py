"""Ground-truth unknown functions ``w = g(z)`` of the two case studies.

The reference code defines its "true" ice and wind maps as Gaussian-process posterior
means through a few anchor points (see ``case_studies.md``). They are computed here with
plain numpy, with hyper-parameters fixed once (they do not follow the learner's), so the
truth does not change when the learner is re-tuned (notes section 7).

Every ground truth is a callable ``z (..., q) -> (..., p)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["AnchorMean", "reference_ice", "ReferenceWind", "RandomWind"]

ICE_ANCHORS = (
    (-2.0, 0.0, -0.01),
    (0.0, 0.0, -0.01),
    (1.0, 0.0, 0.1),
    (2.0, 1.0, 0.2),
    (5.0, 0.0, 0.0),
    (5.0, 5.0, 0.2),
    (5.0, -5.0, -0.01),
    (7.0, 0.0, 0.1),
)
"""``(X, Y, g)`` anchors of the car's ice map (reference code)."""

WIND_G1_ANCHORS = ((-3.0, 3.0), (0.0, 1.0), (2.0, 4.0), (5.0, 4.0), (8.0, 5.0), (10.0, 3.0))
"""``(z, g1)`` anchors of the horizontal wind (reference code), m and m/s^2."""

WIND_G2_ANCHORS = (
    (10.0, 3.0),
    (5.0, 1.0),
    (2.0, 4.0),
    (0.0, 5.0),
    (-2.0, 5.0),
    (-7.0, 1.0),
    (-10.0, 6.0),
)
"""``(z, g2)`` anchors of the vertical wind (reference code), m and m/s^2."""


def _as_points(z, q: int, name: str) -> np.ndarray:
    """``z`` as a float array of shape ``(..., q)``; NaN rejected."""
    a = np.asarray(z, dtype=float)
    if q == 1 and (a.ndim == 0 or a.shape[-1] != 1):
        a = a[..., None]
    if a.ndim == 0 or a.shape[-1] != q:
        raise ValueError(f"{name} expects points of shape (..., {q}), got shape {a.shape}")
    if np.isnan(a).any():
        raise ValueError(f"{name} got NaN in its input points")
    return a


@dataclass(frozen=True, eq=False)
class AnchorMean:
    """Posterior mean of a zero-mean GP (RBF kernel) through fixed anchor points.

    The kernel is ``k(a, b) = sigma_f exp(-|a - b|^2 / (2 l^2))`` with ``sigma_f`` a
    variance, and ``sigma_n^2`` on the diagonal, as in the reference code.

    Parameters
    ----------
    points : array_like, shape (N, q)
        Anchor inputs.
    values : array_like, shape (N,)
        Anchor outputs.
    sigma_f : float
        Signal variance.
    length : float
        Length scale, in the units of ``points``.
    sigma_n : float
        Observation noise standard deviation.
    clip : tuple of float, optional
        ``(lo, hi)`` applied to the mean.
    """

    points: np.ndarray
    values: np.ndarray
    sigma_f: float
    length: float
    sigma_n: float
    clip: tuple[float, float] | None = None
    alpha: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        pts = np.atleast_2d(np.asarray(self.points, dtype=float))
        vals = np.asarray(self.values, dtype=float).reshape(-1)
        if pts.shape[0] != vals.shape[0]:
            raise ValueError(
                f"AnchorMean needs one value per point, got {pts.shape[0]} points and "
                f"{vals.shape[0]} values"
            )
        for name in ("sigma_f", "length"):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise ValueError(f"AnchorMean.{name} must be positive and finite, got {value!r}")
        gram = self._kernel(pts, pts) + self.sigma_n**2 * np.eye(pts.shape[0])
        object.__setattr__(self, "points", pts)
        object.__setattr__(self, "values", vals)
        object.__setattr__(self, "alpha", np.linalg.solve(gram, vals))

    def _kernel(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        sq = ((a[..., None, :] - b) ** 2).sum(axis=-1)
        return self.sigma_f * np.exp(-sq / (2.0 * self.length**2))

    def __call__(self, z) -> np.ndarray:
        """Mean at ``z`` of shape ``(..., q)``; returns shape ``(...,)``."""
        z = _as_points(z, self.points.shape[1], "AnchorMean")
        mean = self._kernel(z, self.points) @ self.alpha
        if self.clip is not None:
            mean = np.clip(mean, *self.clip)
        return mean


class _IceMap:
    """The car's ice map ``g(X, Y)``: ``(..., 2) -> (..., 1)``."""

    def __init__(self) -> None:
        anchors = np.asarray(ICE_ANCHORS)
        self.mean = AnchorMean(anchors[:, :2], anchors[:, 2], 0.01, 1.5, 0.001, (0.0, 0.8))

    def __call__(self, z) -> np.ndarray:
        return self.mean(_as_points(z, 2, "reference_ice"))[..., None]

    def __repr__(self) -> str:
        return "reference_ice()"


def reference_ice() -> _IceMap:
    """The car's ground-truth share of lost acceleration ``g(X, Y)`` (case_studies.md A).

    GP posterior mean through the eight reference anchors with ``sigma_f = 0.01``,
    ``l = 1.5`` m, ``sigma_n = 0.001``, clipped to ``[0, 0.8]``.

    Returns
    -------
    callable
        ``z (..., 2) -> g (..., 1)``.
    """
    return _IceMap()


class ReferenceWind:
    """The quadrotor's ground-truth wind ``(g1(z), g2(z))`` (case_studies.md B), m/s^2.

    GP posterior means through the reference anchors with ``sigma_f = 5``, ``l = 2`` m,
    ``sigma_n = 0.1``. Call with altitudes ``(..., 1)`` (or ``(...,)``); returns ``(..., 2)``.
    """

    def __init__(self) -> None:
        a1, a2 = np.asarray(WIND_G1_ANCHORS), np.asarray(WIND_G2_ANCHORS)
        self.g1 = AnchorMean(a1[:, :1], a1[:, 1], 5.0, 2.0, 0.1)
        self.g2 = AnchorMean(a2[:, :1], a2[:, 1], 5.0, 2.0, 0.1)

    def __call__(self, z) -> np.ndarray:
        z = _as_points(z, 1, "ReferenceWind")
        return np.stack([self.g1(z), self.g2(z)], axis=-1)

    def __repr__(self) -> str:
        return "ReferenceWind()"


class RandomWind:
    """A seeded random smooth altitude profile ``(g1(z), g2(z))`` (m/s^2).

    Each component is ``c + sum_k a_k cos(omega_k z + phi_k)`` (random Fourier features
    of an RBF kernel of length scale ``length``): ``c`` uniform in ``offset``,
    ``omega_k ~ N(0, 1 / length^2)``, ``phi_k`` uniform in ``[0, 2 pi)``, and the
    amplitudes ``a_k`` drawn from a Dirichlet and scaled so that ``sum_k |a_k| =
    amplitude``. The profile therefore stays inside ``offset`` widened by ``amplitude``:
    the defaults bound it to ``[-1, 7]``, the span of the reference wind's anchors.

    Parameters
    ----------
    seed : int or numpy.random.Generator
        Random seed.
    length : float
        Length scale of the profile (m); the reference uses 2.
    amplitude : float
        Bound on the oscillating part (m/s^2).
    offset : tuple of float
        Range of the constant part (m/s^2).
    features : int
        Number of Fourier features per component.
    """

    def __init__(
        self,
        seed,
        *,
        length: float = 2.0,
        amplitude: float = 2.0,
        offset: tuple[float, float] = (1.0, 5.0),
        features: int = 12,
    ) -> None:
        if not np.isfinite(length) or length <= 0:
            raise ValueError(f"RandomWind length must be positive, got {length!r}")
        if not np.isfinite(amplitude) or amplitude < 0:
            raise ValueError(f"RandomWind amplitude must be >= 0, got {amplitude!r}")
        if int(features) < 1:
            raise ValueError(f"RandomWind features must be >= 1, got {features!r}")
        if not offset[0] <= offset[1]:
            raise ValueError(f"RandomWind offset must be (lo, hi) with lo <= hi, got {offset!r}")
        rng = np.random.default_rng(seed)
        k = int(features)
        self.length, self.amplitude, self.offset = float(length), float(amplitude), offset
        self.const = rng.uniform(offset[0], offset[1], size=2)
        self.omega = rng.normal(0.0, 1.0 / length, size=(2, k))
        self.phase = rng.uniform(0.0, 2.0 * np.pi, size=(2, k))
        self.amp = amplitude * rng.dirichlet(np.ones(k), size=2)

    @property
    def bound(self) -> tuple[float, float]:
        """Range guaranteed to contain every value of the profile (m/s^2)."""
        return self.offset[0] - self.amplitude, self.offset[1] + self.amplitude

    def __call__(self, z) -> np.ndarray:
        z = _as_points(z, 1, "RandomWind")
        arg = z[..., None, :] * self.omega + self.phase  # (..., 2, k)
        return self.const + (self.amp * np.cos(arg)).sum(axis=-1)

    def __repr__(self) -> str:
        return f"RandomWind(length={self.length}, amplitude={self.amplitude})"
