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

__all__ = [
    "AnchorMean", "reference_ice", "ReferenceWind", "RandomWind", "GridTruth", "gp_prior_truth",
]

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


# ---------------------------------------------------------------------------------------
# Truths as data: values on a grid, smoothly interpolated, and draws from a GP prior
# ---------------------------------------------------------------------------------------


def _check_axis(axis, i: int) -> np.ndarray:
    a = np.asarray(axis, dtype=float).reshape(-1)
    if a.size < 2:
        raise ValueError(f"GridTruth axis {i} needs at least 2 points, got {a.size}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"GridTruth axis {i} holds a non-finite value: {a.tolist()}")
    if not np.all(np.diff(a) > 0):
        raise ValueError(f"GridTruth axis {i} must increase strictly, got {a.tolist()}")
    return a


@dataclass(frozen=True, eq=False)
class GridTruth:
    """A ground truth given as data: values on a rectangular grid of GP inputs,
    interpolated smoothly (cubic splines through the nodes, C2 between them).

    Outside the grid each input is clamped to the grid's range (the truth continues as
    its value on the boundary). Axes with fewer than 4 nodes use the highest spline
    degree they allow. Works for ``q = 1`` (quadrotor: altitude) and ``q = 2`` (car:
    ``(X, Y)``), any number ``p`` of outputs.

    Parameters
    ----------
    axes : sequence of array_like
        ``q`` strictly increasing node coordinates (unit of the GP inputs, m).
    values : array_like, shape (n_1, ..., n_q, p) or (n_1, ..., n_q) for p = 1
        The truth at the nodes (unit of ``w``).
    clip : tuple of float, optional
        ``(lo, hi)`` applied to the interpolated values (unit of ``w``).
    label : str
        Shown by ``repr``.
    """

    axes: tuple[np.ndarray, ...]
    """Node coordinates per GP input, each strictly increasing (m)."""
    values: np.ndarray
    """Node values, shape ``(n_1, ..., n_q, p)`` (unit of ``w``)."""
    clip: tuple[float, float] | None = None
    """Bounds ``(lo, hi)`` on the interpolated truth (unit of ``w``); None: none."""
    label: str = "grid"
    """Name shown by ``repr`` (e.g. the prior draw it came from)."""
    _splines: tuple = field(init=False, repr=False)

    def __post_init__(self) -> None:
        from scipy.interpolate import RectBivariateSpline, make_interp_spline

        axes = tuple(_check_axis(a, i) for i, a in enumerate(self.axes))
        if len(axes) not in (1, 2):
            raise ValueError(f"GridTruth supports 1 or 2 GP inputs, got {len(axes)} axes")
        shape = tuple(a.size for a in axes)
        vals = np.asarray(self.values, dtype=float)
        if vals.shape == shape:
            vals = vals[..., None]
        if vals.ndim != len(axes) + 1 or vals.shape[:-1] != shape:
            raise ValueError(
                f"GridTruth values must have shape {shape} + (p,) for axes of sizes {shape}, "
                f"got {vals.shape}"
            )
        if not np.all(np.isfinite(vals)):
            raise ValueError("GridTruth values hold a non-finite number")
        if self.clip is not None and not self.clip[0] <= self.clip[1]:
            raise ValueError(f"GridTruth clip must be (lo, hi) with lo <= hi, got {self.clip!r}")
        deg = [min(3, a.size - 1) for a in axes]
        if len(axes) == 1:
            splines = tuple(
                make_interp_spline(axes[0], vals[:, j], k=deg[0]) for j in range(vals.shape[-1])
            )
        else:
            splines = tuple(
                RectBivariateSpline(axes[0], axes[1], vals[..., j], kx=deg[0], ky=deg[1], s=0)
                for j in range(vals.shape[-1])
            )
        object.__setattr__(self, "axes", axes)
        object.__setattr__(self, "values", vals)
        object.__setattr__(self, "_splines", splines)

    @property
    def q(self) -> int:
        """Number of GP inputs."""
        return len(self.axes)

    @property
    def p(self) -> int:
        """Number of outputs."""
        return int(self.values.shape[-1])

    @property
    def lo(self) -> np.ndarray:
        """Lower corner of the grid (m)."""
        return np.array([a[0] for a in self.axes])

    @property
    def hi(self) -> np.ndarray:
        """Upper corner of the grid (m)."""
        return np.array([a[-1] for a in self.axes])

    def __call__(self, z) -> np.ndarray:
        """The truth at ``z`` of shape ``(..., q)``; returns shape ``(..., p)``."""
        z = _as_points(z, self.q, "GridTruth")
        zc = np.clip(z, self.lo, self.hi)
        flat = zc.reshape(-1, self.q)
        if self.q == 1:
            out = np.stack([s(flat[:, 0]) for s in self._splines], axis=-1)
        else:
            out = np.stack([s.ev(flat[:, 0], flat[:, 1]) for s in self._splines], axis=-1)
        out = out.reshape(z.shape[:-1] + (self.p,))
        if self.clip is not None:
            out = np.clip(out, *self.clip)
        return out

    def __repr__(self) -> str:
        return f"GridTruth({self.label}, nodes {tuple(a.size for a in self.axes)}, p={self.p})"


def _rbf_factor(axis: np.ndarray, length: float) -> np.ndarray:
    """A lower-triangular ``L`` with ``L L' = exp(-(a_i - a_j)^2 / (2 l^2)) + eps I``:
    Cholesky with the smallest jitter ``eps`` (from 1e-12) that succeeds."""
    d = axis[:, None] - axis[None, :]
    k = np.exp(-(d * d) / (2.0 * length**2))
    eye = np.eye(axis.size)
    for eps in (1e-12, 1e-11, 1e-10, 1e-9, 1e-8, 1e-7, 1e-6):
        try:
            return np.linalg.cholesky(k + eps * eye)
        except np.linalg.LinAlgError:
            continue
    raise np.linalg.LinAlgError(
        f"the RBF Gram matrix of {axis.size} nodes at length scale {length} is not positive "
        "definite even with jitter 1e-6"
    )


def gp_prior_truth(
    seed,
    *,
    sigma_f: float,
    length_scale: float,
    lo,
    hi,
    outputs: int,
    mean: float = 0.0,
    step: float | None = None,
    clip: tuple[float, float] | None = None,
) -> GridTruth:
    """A function drawn from the GP prior ``GP(mean, k)``, ``k(a, b) = sigma_f exp(-|a -
    b|^2 / (2 l^2))`` (the learner's kernel, ``sigma_f`` a variance), as a :class:`GridTruth`.

    The draw is exact on a regular grid of spacing ``step`` over ``[lo, hi]``: the RBF
    kernel on a product grid is the Kronecker product of the 1-D kernels, so with ``L_i``
    the Cholesky factor of axis ``i``'s Gram matrix the node values are ``mean +
    sqrt(sigma_f) (L_1 (x) ... (x) L_q) xi`` with ``xi`` standard normal (computed as
    ``L_1 Xi L_2'`` in 2-D). Between the nodes the cubic spline interpolates; at the
    default spacing ``l / 8`` it departs from an exact draw by about 1e-3 standard
    deviations. The outputs are independent draws with the same kernel, as in the learner.

    Parameters
    ----------
    seed : int or numpy.random.Generator
        Random seed.
    sigma_f : float
        Signal variance (unit of ``w`` squared).
    length_scale : float
        Length scale ``l`` (unit of the GP inputs, m).
    lo, hi : array_like, shape (q,)
        Corners of the sampled region (m); outside it the truth is clamped.
    outputs : int
        Number of outputs ``p``.
    mean : float
        Constant prior mean (unit of ``w``); the learner's prior mean is 0.
    step : float, optional
        Grid spacing (m); default ``length_scale / 8``.
    clip : tuple of float, optional
        Bounds on the truth (unit of ``w``); None draws exactly from the prior.

    Returns
    -------
    GridTruth
    """
    if not (np.isfinite(sigma_f) and sigma_f > 0):
        raise ValueError(f"gp_prior_truth sigma_f must be positive, got {sigma_f!r}")
    if not (np.isfinite(length_scale) and length_scale > 0):
        raise ValueError(f"gp_prior_truth length_scale must be positive, got {length_scale!r}")
    lo = np.atleast_1d(np.asarray(lo, float))
    hi = np.atleast_1d(np.asarray(hi, float))
    if lo.shape != hi.shape or lo.ndim != 1 or not np.all(lo < hi):
        raise ValueError(f"gp_prior_truth needs lo < hi of equal length, got {lo} and {hi}")
    if int(outputs) < 1:
        raise ValueError(f"gp_prior_truth outputs must be >= 1, got {outputs!r}")
    step = length_scale / 8.0 if step is None else float(step)
    if not (np.isfinite(step) and step > 0):
        raise ValueError(f"gp_prior_truth step must be positive, got {step!r}")
    axes = [np.linspace(a, b, max(4, int(np.ceil((b - a) / step)) + 1)) for a, b in zip(lo, hi)]
    if np.prod([a.size for a in axes]) > 4_000_000:
        raise ValueError(
            f"gp_prior_truth grid of {[a.size for a in axes]} nodes is too large; raise step"
        )
    factors = [_rbf_factor(a, float(length_scale)) for a in axes]
    rng = np.random.default_rng(seed)
    shape = tuple(a.size for a in axes)
    xi = rng.standard_normal(shape + (int(outputs),))
    if len(axes) == 1:
        vals = factors[0] @ xi
    elif len(axes) == 2:
        vals = np.einsum("ia,abk,jb->ijk", factors[0], xi, factors[1])
    else:
        raise ValueError(f"gp_prior_truth supports 1 or 2 GP inputs, got {len(axes)}")
    vals = float(mean) + np.sqrt(float(sigma_f)) * vals
    label = f"GP prior draw, sigma_f={sigma_f:g}, l={length_scale:g}"
    return GridTruth(tuple(axes), vals, clip=clip, label=label)
