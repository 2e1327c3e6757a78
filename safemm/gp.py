"""Gaussian-process learner of the unknown function ``w = g(z)`` with box bounds.

The embedding system (eq. (10)) needs bounding functions ``gamma(x, x_hat)`` and
``gamma_hat(x, x_hat)`` on the disturbance over a box of GP inputs. With the GP posterior
mean ``mu`` and standard deviation ``sd``, the band is

    h-(z) = mu(z) - beta sd(z),    h+(z) = mu(z) + beta sd(z),

and for a box ``B = [lo, hi]`` of GP inputs the embedding needs
``w_lo <= min_B h-`` and ``w_hi >= max_B h+``. :class:`GPLearner` computes those two
numbers for many boxes at once, in one of two modes:

``"certified"`` (default)
    Sound by construction (relative to the band; derivation in
    :mod:`safemm.gp_envelope`): the band is evaluated exactly on a grid of nodes, and a
    box gets the extreme of the band's piecewise-multilinear interpolant over it, widened
    by a second-order interpolation margin in the kernel's RKHS. O(1) per box.
``"reference"``
    The reference code's grid sampling (``reference_points`` per axis inside the box,
    ``min(h-)`` and ``max(h+)``). Kept for replication only: it is **not** sound, it
    under-covers the band on a few per cent of random boxes.

Learning is incremental: an observation extends the Cholesky factor and the posterior on
the grid nodes in ``O(N^2 + N G)`` (no refit). A run of any length keeps a bounded cost
per step by a data rule (observations the GP already predicts within its noise are
skipped; at most ``max_obs`` are kept, the most redundant one is dropped), see
:class:`GPLearner`. The bound is always computed from the posterior conditioned on the
data actually kept.

This module holds the public face (:class:`GPLearner`: parameter and data checks, the
reference bound, snapshots); the factor and the data rule are in :mod:`safemm.gp_factor`,
the envelope grid, its tables and the certified bounds in :mod:`safemm.gp_envelope`.

What the guarantee means
------------------------
Every bound here is relative to the band ``mu -+ beta sd``: the certified bounds enclose
the band over the whole box, nothing more. Whether the band encloses the true ``g`` is a
statistical statement about ``beta``: ``beta = 3`` is a *pointwise* 99.7 % interval under
the GP prior, not a band that holds uniformly over the domain (a uniform 99 % band over
the quadrotor's altitude range needs ``beta`` about 5.2; Lederer, Umlauft & Hirche,
NeurIPS 2019). ``beta`` is therefore a parameter.

Kernel (as in the reference code): ``k(a, b) = sigma_f exp(-|a - b|^2 / (2 l^2))`` where
``sigma_f`` is the signal *variance*; observation noise ``sigma_n^2`` on the diagonal; zero
prior mean; several outputs share inputs and kernel.
"""

from __future__ import annotations

import numbers
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.linalg import LinAlgError
from sklearn.exceptions import NotFittedError
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel

from safemm.gp_envelope import Envelope, NodeGrid, kernel_metric
from safemm.gp_factor import CholeskyFactor, DataRule, not_pd
from safemm.records import GPSnapshot

__all__ = ["GPLearner", "kernel_metric", "BOUND_MODES"]

BOUND_MODES = ("certified", "reference")
"""Accepted values of ``GPLearner.mode`` and of ``box_bounds(..., mode=...)``."""

_DEFAULT_CELLS = {1: 400, 2: 40}
"""Grid cells per axis of the certified envelope when ``cells=None``, by input dimension
(chosen by measurement: see ``benchmarks/bench_gp_bounds.py``; they divide the loop's
default table cells, 2000 and 120, so :meth:`GPLearner.cell_bounds` serves those tables)."""

_DEFAULT_MAX_OBS = 500
"""Default cap on the kept observations, chosen by measurement
(``benchmarks/bench_gp_update.py``): an update at the cap (add, drop, table rebuild)
costs about 1.4 ms in 1-D and 3 ms in 2-D; at 1,000 the drop doubles that."""

_DEFAULT_SNAPSHOT = {1: 200, 2: 60}
"""Grid points per axis of :meth:`GPLearner.snapshot` by input dimension."""


# -- parameter and data checks ----------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class _Params:
    """The constructor arguments of a :class:`GPLearner` after the checks of ``fit``."""

    sigma_f: float
    length_scale: np.ndarray
    sigma_n: float
    beta: float
    dlo: np.ndarray
    dhi: np.ndarray
    cells: np.ndarray
    max_obs: int | None
    novelty: float | None

    @property
    def q(self) -> int:
        """Input dimension."""
        return self.dlo.shape[0]


def _positive(value: Any, name: str, allow_zero: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a real number, got {value!r}")
    v = float(value)
    if not np.isfinite(v) or v < 0.0 or (v == 0.0 and not allow_zero):
        what = "non-negative" if allow_zero else "positive"
        raise ValueError(f"{name} must be finite and {what}, got {value!r}")
    return v


def _check_domain(domain_lo: Any, domain_hi: Any) -> tuple[np.ndarray, np.ndarray]:
    dlo = np.atleast_1d(np.asarray(domain_lo, dtype=float))
    dhi = np.atleast_1d(np.asarray(domain_hi, dtype=float))
    if dlo.ndim != 1 or dlo.shape != dhi.shape:
        raise ValueError(
            f"domain_lo and domain_hi must be vectors of one length q, got shapes "
            f"{dlo.shape} and {dhi.shape}"
        )
    if not (np.all(np.isfinite(dlo)) and np.all(np.isfinite(dhi))):
        raise ValueError(
            f"domain_lo and domain_hi must be finite, got {dlo.tolist()} and {dhi.tolist()}"
        )
    bad = np.flatnonzero(~(dlo < dhi))
    if bad.size:
        raise ValueError(
            f"domain_lo must be below domain_hi in every component; component(s) "
            f"{bad.tolist()} have lo={dlo[bad].tolist()} >= hi={dhi[bad].tolist()}"
        )
    return dlo, dhi


def _check_cells(cells: Any, q: int) -> np.ndarray:
    if cells is None:
        if q not in _DEFAULT_CELLS:
            raise ValueError(
                f"no default cells for q={q} inputs; pass cells= explicitly"
            )
        return np.full(q, _DEFAULT_CELLS[q], dtype=np.intp)
    c = np.atleast_1d(np.asarray(cells))
    if c.ndim != 1 or c.shape[0] not in (1, q) or not np.issubdtype(c.dtype, np.integer):
        raise ValueError(
            f"cells must be an int or a sequence of q={q} ints, got {cells!r}"
        )
    if np.any(c < 1):
        raise ValueError(f"cells must be at least 1, got {c.tolist()}")
    return np.broadcast_to(c, (q,)).astype(np.intp)


def _checked_params(est: GPLearner) -> _Params:
    """The arguments of ``est`` checked and converted, else TypeError or ValueError."""
    sigma_f = _positive(est.sigma_f, "sigma_f")
    sigma_n = _positive(est.sigma_n, "sigma_n")
    beta = _positive(est.beta, "beta", allow_zero=True)
    dlo, dhi = _check_domain(est.domain_lo, est.domain_hi)
    q = dlo.shape[0]
    ls = np.atleast_1d(np.asarray(est.length_scale, dtype=float))
    if ls.ndim != 1 or ls.shape[0] not in (1, q):
        raise ValueError(
            f"length_scale must be a number or a sequence of q={q} numbers, got "
            f"{est.length_scale!r}"
        )
    if not np.all(np.isfinite(ls) & (ls > 0)):
        raise ValueError(f"length_scale must be finite and positive, got {ls.tolist()}")
    cells = _check_cells(est.cells, q)
    if est.mode not in BOUND_MODES:
        raise ValueError(f"mode must be one of {BOUND_MODES}, got {est.mode!r}")
    rp = est.reference_points
    if isinstance(rp, bool) or not isinstance(rp, numbers.Integral) or rp < 2:
        raise ValueError(f"reference_points must be an int >= 2, got {rp!r}")
    if not isinstance(est.fit_hyperparameters, bool):
        raise TypeError(
            f"fit_hyperparameters must be a bool, got {est.fit_hyperparameters!r}"
        )
    mo = est.max_obs
    if mo is not None and (
        isinstance(mo, bool) or not isinstance(mo, numbers.Integral) or mo < 1
    ):
        raise ValueError(f"max_obs must be None or an int >= 1, got {mo!r}")
    nov = est.novelty
    if nov is not None:
        nov = _positive(nov, "novelty", allow_zero=True)
    return _Params(
        sigma_f=sigma_f,
        length_scale=np.broadcast_to(ls, (q,)).copy(),
        sigma_n=sigma_n,
        beta=beta,
        dlo=dlo,
        dhi=dhi,
        cells=cells,
        max_obs=None if mo is None else int(mo),
        novelty=nov,
    )


def _as_inputs(z: Any, name: str, q: int) -> np.ndarray:
    """``z`` as a float array ``(..., q)`` with finite entries, else ValueError."""
    a = np.asarray(z, dtype=float)
    if a.ndim == 0 or a.shape[-1] != q:
        raise ValueError(
            f"{name} must have shape (..., q) with q={q}, got shape {a.shape}"
        )
    if not np.all(np.isfinite(a)):
        bad = np.argwhere(~np.isfinite(a))[:5]
        raise ValueError(
            f"{name} must be finite; non-finite entries at {bad.tolist()}: "
            f"{a[tuple(bad.T)].tolist()}"
        )
    return a


def _check_data(Z: Any, W: Any, q: int) -> tuple[np.ndarray, np.ndarray]:
    Z = np.asarray(Z, dtype=float)
    W = np.asarray(W, dtype=float)
    if Z.ndim == 1 and q == 1:
        Z = Z[:, None]
    if Z.ndim != 2 or Z.shape[1] != q:
        raise ValueError(f"Z must have shape (N, q) with q={q}, got {Z.shape}")
    if W.ndim == 1:
        W = W[:, None]
    if W.ndim != 2 or W.shape[0] != Z.shape[0]:
        raise ValueError(
            f"W must have shape (N, p) or (N,) with N={Z.shape[0]} rows like Z, got "
            f"{W.shape}"
        )
    if Z.shape[0] == 0:
        raise ValueError("at least one observation is needed, got Z with 0 rows")
    for arr, nm in ((Z, "Z"), (W, "W")):
        if not np.all(np.isfinite(arr)):
            rows = np.flatnonzero(~np.all(np.isfinite(arr), axis=1))[:5]
            raise ValueError(
                f"{nm} must be finite; bad row(s) {rows.tolist()}: {arr[rows].tolist()}"
            )
    return Z, W


def _as_observations(z: Any, w: Any, q: int, p: int | None) -> tuple[np.ndarray, np.ndarray]:
    """The argument of :meth:`GPLearner.update` as ``(N, q)``, ``(N, p)`` (``p`` None
    before the first fit)."""
    z_a = np.asarray(z, dtype=float)
    w_a = np.asarray(w, dtype=float)
    if z_a.ndim <= 1:
        if z_a.size != q:
            raise ValueError(
                f"a single observation z must have q={q} components, got shape "
                f"{z_a.shape}"
            )
        if w_a.ndim > 1 or (p is not None and w_a.size != p):
            raise ValueError(
                f"a single observation w must be a vector of p outputs, got shape "
                f"{w_a.shape}"
            )
        z_a = z_a.reshape(1, q)
        w_a = w_a.reshape(1, -1)
    Z, W = _check_data(z_a, w_a, q)
    if p is not None and W.shape[1] != p:
        raise ValueError(f"W must have p={p} columns like the data, got {W.shape}")
    return Z, W


def _as_boxes(lo: Any, hi: Any, q: int) -> tuple[np.ndarray, np.ndarray, tuple[int, ...]]:
    """Box corners as ``(B, q)`` arrays and the batch shape, else ValueError."""
    lo = np.asarray(lo, dtype=float)
    hi = np.asarray(hi, dtype=float)
    if lo.shape != hi.shape:
        lo, hi = np.broadcast_arrays(lo, hi)
    if lo.ndim == 0 or lo.shape[-1] != q:
        raise ValueError(
            f"box corners must have shape (..., q) with q={q}, got shape {lo.shape}"
        )
    if not np.all(lo <= hi):  # also catches NaN
        raise _bad_boxes(lo, hi)
    return lo.reshape(-1, q), hi.reshape(-1, q), lo.shape[:-1]


def _bad_boxes(lo: np.ndarray, hi: np.ndarray) -> ValueError:
    nan = np.isnan(lo) | np.isnan(hi)
    if nan.any():
        idx = np.argwhere(nan)[:5]
        return ValueError(
            f"box corners hold NaN at index(es) {idx.tolist()}: lo="
            f"{lo[tuple(idx.T)].tolist()}, hi={hi[tuple(idx.T)].tolist()}"
        )
    idx = np.argwhere(lo > hi)[:5]
    return ValueError(
        f"inverted boxes (lo > hi) at index(es) {idx.tolist()}: lo="
        f"{lo[tuple(idx.T)].tolist()}, hi={hi[tuple(idx.T)].tolist()}"
    )


# -- scikit-learn's model -----------------------------------------------------------------
def _sklearn(sigma_f: float, length_scale: np.ndarray, sigma_n: float,
             optimise: bool) -> GaussianProcessRegressor:
    ls = length_scale if length_scale.shape[0] > 1 else float(length_scale[0])
    if optimise:
        kernel = ConstantKernel(sigma_f, (1e-6, 1e6)) * RBF(ls, (1e-3, 1e3))
        return GaussianProcessRegressor(kernel=kernel, alpha=sigma_n**2, normalize_y=False)
    kernel = ConstantKernel(sigma_f, "fixed") * RBF(ls, "fixed")
    return GaussianProcessRegressor(
        kernel=kernel, alpha=sigma_n**2, optimizer=None, normalize_y=False
    )


def _fit_kernel(
    Z: np.ndarray, W: np.ndarray, sigma_f: float, length_scale: np.ndarray, sigma_n: float
) -> tuple[GaussianProcessRegressor, float, np.ndarray]:
    """scikit-learn's regressor of ``Z``, ``W`` with ``sigma_f`` and ``length_scale``
    (starting from the given ones) maximising the marginal likelihood (``sigma_n``
    fixed), and those two values."""
    gpr = _sklearn(sigma_f, length_scale, sigma_n, optimise=True)
    try:
        gpr.fit(Z, W)
    except (LinAlgError, np.linalg.LinAlgError) as exc:
        raise not_pd(Z.shape[0], sigma_n) from exc
    ls = np.broadcast_to(
        np.asarray(gpr.kernel_.k2.length_scale, dtype=float), (length_scale.shape[0],)
    ).copy()
    return gpr, float(gpr.kernel_.k1.constant_value), ls


# -- the reference bound and snapshots ------------------------------------------------------
def _reference_bounds(
    posterior: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
    lo: np.ndarray,
    hi: np.ndarray,
    points: int,
    beta: float,
    fallback: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """The reference's grid sampling, vectorised; ``(B, q)`` -> ``(B, p)``."""
    b, q = lo.shape
    r = points
    wl = np.tile(-fallback, (b, 1))
    wh = np.tile(fallback, (b, 1))
    finite = np.all(np.isfinite(lo) & np.isfinite(hi), axis=1)
    idx = np.flatnonzero(finite)
    if idx.size == 0:
        return wl, wh
    s = np.linspace(0.0, 1.0, r)
    lo_f, hi_f = lo[idx], hi[idx]
    per_axis = lo_f[:, :, None] + (hi_f - lo_f)[:, :, None] * s  # (B, q, r)
    mesh = np.meshgrid(*([np.arange(r)] * q), indexing="ij")
    pts = np.stack(
        [per_axis[:, a, mesh[a].ravel()] for a in range(q)], axis=-1
    )  # (B, r^q, q)
    npts = pts.shape[1]
    mean, sd = posterior(pts.reshape(-1, q))
    p = mean.shape[1]
    mean = mean.reshape(idx.size, npts, p)
    sd = sd.reshape(idx.size, npts, p)
    wl[idx] = (mean - beta * sd).min(axis=1)
    wh[idx] = (mean + beta * sd).max(axis=1)
    return wl, wh


def _snapshot(grid: NodeGrid, factor: CholeskyFactor, beta: float,
              grid_cells: int | None) -> GPSnapshot:
    """:meth:`GPLearner.snapshot`: the node posterior (subsampled) or the posterior on a
    grid of ``grid_cells`` points per axis."""
    q, p = grid.q, factor.p
    if grid_cells is None:
        want = _DEFAULT_SNAPSHOT.get(q, 20)
        step = np.maximum(1, grid.cells // want)
        nodes = grid.cells // step + 1
        if np.all(grid.cells % step == 0) and np.all(nodes >= want // 2):
            sl = tuple(slice(None, None, int(s)) for s in step)
            g_shape = grid.shape
            pts = grid.points.reshape(g_shape + (q,))[sl].reshape(-1, q)
            mean = factor.node_mean.reshape(g_shape + (p,))[sl].reshape(-1, p)
            sd = np.sqrt(np.maximum(factor.node_var, 0.0)).reshape(g_shape)[sl].reshape(-1, 1)
            return GPSnapshot(
                grid=pts.copy(),
                grid_shape=tuple(int(n) for n in nodes),
                mean=mean.copy(),
                sd=np.repeat(sd, p, axis=1),
                beta=beta,
                truth=None,
                z_obs=factor.Z.copy(),
                w_obs=factor.W.copy(),
            )
        grid_cells = want
    if isinstance(grid_cells, bool) or not isinstance(grid_cells, numbers.Integral):
        raise TypeError(f"grid_cells must be an int, got {grid_cells!r}")
    if grid_cells < 2:
        raise ValueError(f"grid_cells must be at least 2, got {grid_cells}")
    axes = grid.axes(np.full(q, int(grid_cells)))
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, q)
    mean, sd = factor.posterior(pts)
    return GPSnapshot(
        grid=pts,
        grid_shape=(int(grid_cells),) * q,
        mean=mean,
        sd=sd,
        beta=beta,
        truth=None,
        z_obs=factor.Z.copy(),
        w_obs=factor.W.copy(),
    )


class GPLearner:
    """GP regression of ``w = g(z)`` with certified and reference box bounds.

    Follows scikit-learn's estimator manners: ``__init__`` only stores its arguments
    (checked at :meth:`fit`), learned state ends with ``_``, :meth:`fit` and
    :meth:`update` return ``self``. The posterior comes from an own Cholesky factor that
    :meth:`update` extends (or, under the data rule, shrinks) in ``O(N^2 + N G)``;
    scikit-learn's :class:`~sklearn.gaussian_process.GaussianProcessRegressor` on the same
    data agrees with it to rounding (``gpr_``, fitted on demand) and maximises the marginal
    likelihood when ``fit_hyperparameters`` is True.

    Parameters
    ----------
    sigma_f : float
        Kernel signal variance (units of ``w`` squared), ``k(z, z) = sigma_f``.
    length_scale : float or sequence of float, length q
        RBF length scale(s) (units of ``z``).
    sigma_n : float
        Observation noise standard deviation (units of ``w``), positive.
    beta : float, default 3.0
        Band half-width in posterior standard deviations. ``3`` is a pointwise 99.7 %
        interval, not a uniform one (see the module docstring).
    domain_lo, domain_hi : float or sequence of float, length q
        Corners of the tabulated domain of GP inputs (units of ``z``); they fix the input
        dimension ``q``. Inputs outside are fine; boxes reaching outside get the global
        fallback bound.
    cells : int, sequence of int (length q) or None
        Grid cells per axis of the certified envelope (the posterior is kept exactly on
        its ``G = prod(cells + 1)`` nodes, at ``O(N G)`` per update); ``None`` picks 400 in
        1-D and 40 per axis in 2-D (chosen by measurement).
    mode : {"certified", "reference"}
        Default mode of :meth:`box_bounds`.
    reference_points : int, default 12
        Sample points per axis inside a box in ``"reference"`` mode (at least 2,
        endpoints included).
    fit_hyperparameters : bool, default False
        If True, maximise the marginal likelihood over ``sigma_f`` and ``length_scale``
        (``sigma_n`` stays fixed) with scikit-learn at every :meth:`fit` / :meth:`update`
        and rebuild the factor from scratch (``O(N^3)``: not for real-time loops); the
        values used are in ``sigma_f_`` and ``length_scale_``.
    max_obs : int or None, default 500
        Most observations kept (the data rule below); None keeps every one. :meth:`fit`
        refuses more.
    novelty : float or None, default 1.0
        Skip threshold of the data rule, in units of ``sigma_n`` (None: never skip).

    Attributes
    ----------
    n_obs_ : int
        Number of observations kept (the posterior is conditioned on exactly these).
    n_seen_, n_skipped_, n_dropped_ : int
        Observations passed to :meth:`fit` and :meth:`update` since the last fit, those
        the data rule skipped, and those it dropped to stay within ``max_obs``.
    revision_ : int
        Incremented on every change of the posterior (a fit, an accepted observation, a
        drop); unchanged when the data rule skips an observation, so that a caller may
        keep tables built from the previous posterior (:func:`safemm.loop.run_scenario`).
    Z_ : ndarray, shape (N, q)
        Inputs of the kept observations (a read-only view).
    W_ : ndarray, shape (N, p)
        Their observed values (a read-only view).
    rkhs_norm_ : ndarray, shape (p,)
        ``|mu|_H = sqrt(alpha' K alpha)`` of each output's posterior mean.
    sigma_f_, length_scale_ : float, ndarray (q,)
        Kernel hyper-parameters in use.
    interpolation_error_ : float
        ``E``: bound on ``|phi(z) - I phi(z)|_H`` over the envelope's cells (step 4).
    margin_ : ndarray, shape (p,)
        Certified margin ``(|mu|_H + beta) E`` (plus rounding slack).
    fallback_ : ndarray, shape (p,)
        Global bound ``(|mu|_H + beta) sqrt(sigma_f)`` on ``|h-|`` and ``|h+|``.
    grid_shape_ : tuple of int
        Nodes per axis of the envelope grid (``cells + 1``).
    covering_radius_ : float
        Half the cell diagonal in length-scale units (every point of the domain has a
        node within it); informational.
    gpr_ : GaussianProcessRegressor
        scikit-learn's model of the kept data with the hyper-parameters in use (fitted on
        first access after a change; the optimised model when ``fit_hyperparameters``).

    Notes
    -----
    **Why the certified bound is sound**: see the derivation (steps 1 to 6) in the
    docstring of :mod:`safemm.gp_envelope`, which implements the envelope.

    **Incremental updates.** The learner keeps the lower Cholesky factor ``L`` of
    ``K + sigma_n^2 I``, ``C = L^-1 W``, ``V = L^-1 K(Z, nodes)`` and the posterior on the
    nodes. A new observation borders ``L`` with ``b = L^-1 k(Z, z)`` and appends a row to
    ``C`` and ``V`` (``O(N^2 + N G)``); dropping observation ``j`` moves the rows after it
    up and re-triangularises the trailing block with Givens rotations that also act on
    the rows of ``C`` and ``V`` (``O(N^2 + N G)``). Nothing is refitted.

    **The data rule (bounded cost per step).** :meth:`update` handles each observation
    ``(z, w)`` in turn, with ``sd(z)`` and ``mu(z)`` of the current posterior:

    * *skip* it when the GP already predicts it within its noise: ``sd(z) <= novelty
      sigma_n`` and ``|w - mu(z)| <= beta sqrt(sd(z)^2 + sigma_n^2)`` in every output
      (it would shrink no variance by more than a factor ``1 / (1 + novelty^2)`` and
      moves the mean by less than ``beta`` of its predictive sd);
    * otherwise keep it; when that would make ``max_obs + 1`` observations, drop the most
      redundant of them, the one with the smallest leave-one-out predictive variance
      ``1 / [(K + sigma_n^2 I)^-1]_jj`` (the newcomer itself, i.e. skip it, if that is
      the one).

    So ``N <= max_obs`` always and an update costs at most ``O(max_obs^2 + max_obs G)``.
    The rule only chooses *which* data the GP is conditioned on: the posterior, the band
    and every certified bound are those of the GP conditioned on exactly ``Z_``, ``W_``
    (the same as a fresh fit on them), so the soundness derivation holds unchanged; what
    the rule gives up is some shrinkage of the band (fewer data), never its enclosure.
    """

    def __init__(
        self,
        *,
        sigma_f: float,
        length_scale: float | Any,
        sigma_n: float,
        beta: float = 3.0,
        domain_lo: Any,
        domain_hi: Any,
        cells: int | Any | None = None,
        mode: str = "certified",
        reference_points: int = 12,
        fit_hyperparameters: bool = False,
        max_obs: int | None = _DEFAULT_MAX_OBS,
        novelty: float | None = 1.0,
    ) -> None:
        self.sigma_f = sigma_f
        self.length_scale = length_scale
        self.sigma_n = sigma_n
        self.beta = beta
        self.domain_lo = domain_lo
        self.domain_hi = domain_hi
        self.cells = cells
        self.mode = mode
        self.reference_points = reference_points
        self.fit_hyperparameters = fit_hyperparameters
        self.max_obs = max_obs
        self.novelty = novelty

    def _check_params(self) -> None:
        self._params = _checked_params(self)
        self.sigma_f_ = self._params.sigma_f
        self.length_scale_ = self._params.length_scale.copy()

    def _check_fitted(self) -> None:
        if not hasattr(self, "n_obs_"):
            raise NotFittedError("this GPLearner has no data yet; call fit(Z, W) first")

    # -- learning ------------------------------------------------------------------------
    def fit(self, Z: Any, W: Any) -> GPLearner:
        """Replace the data and rebuild every cache (no data rule: all rows are kept).

        Parameters
        ----------
        Z : array_like, shape (N, q) (or (N,) when q = 1)
            Observation inputs.
        W : array_like, shape (N, p) or (N,)
            Observed values of ``g``.

        Returns
        -------
        GPLearner
            ``self``.

        Raises
        ------
        ValueError
            On bad shapes or values, more than ``max_obs`` rows, or a kernel matrix that is
            not positive definite.
        """
        self._check_params()
        Z, W = _check_data(Z, W, self._params.q)
        max_obs = self._params.max_obs
        if max_obs is not None and Z.shape[0] > max_obs:
            raise ValueError(
                f"fit got {Z.shape[0]} observations, more than max_obs={max_obs}; "
                f"raise max_obs (or pass None) or feed the rest through update()"
            )
        self.n_seen_ = int(Z.shape[0])
        self.n_skipped_ = 0
        self.n_dropped_ = 0
        self._rebuild(Z, W)
        return self

    def update(self, z: Any, w: Any) -> GPLearner:
        """Add one observation ``z (q,)``, ``w (p,)`` or many ``(N, q)``, ``(N, p)``.

        Each observation goes through the data rule (class docstring): it is skipped when
        the GP already predicts it within its noise, and at ``max_obs`` observations the
        most redundant one is dropped. Without prior data this is :meth:`fit`. The kernel
        hyper-parameters are re-fitted only when ``fit_hyperparameters`` is True.

        Returns
        -------
        GPLearner
            ``self``.

        Raises
        ------
        ValueError
            On bad shapes or values, or when the bordered kernel matrix is not positive
            definite to working precision.
        """
        fitted = hasattr(self, "n_obs_")
        if not fitted:
            self._check_params()
        Z, W = _as_observations(z, w, self._params.q, self._factor.p if fitted else None)
        if not fitted:
            return self.fit(Z, W)
        changed = False
        for i in range(Z.shape[0]):
            changed |= self._add(Z[i], W[i])
        if changed and self.fit_hyperparameters:
            self._rebuild(self.Z_.copy(), self.W_.copy())
        elif changed:
            self._finish()
        return self

    def _add(self, z: np.ndarray, w: np.ndarray) -> bool:
        """The data rule for one observation; returns whether the data changed."""
        self.n_seen_ += 1
        outcome = self._factor.offer(z, w)  # "skip", "keep" or "drop"
        self.n_skipped_ += int(outcome == "skip")
        self.n_dropped_ += int(outcome == "drop")
        return outcome != "skip"

    def _rebuild(self, Z: np.ndarray, W: np.ndarray) -> None:
        """Grid, factor, node posterior and envelope from scratch (after the optional
        scikit-learn hyper-parameter fit)."""
        par = self._params
        self._gpr = None
        if self.fit_hyperparameters:
            self._gpr, self.sigma_f_, self.length_scale_ = _fit_kernel(
                Z, W, self.sigma_f_, self.length_scale_, par.sigma_n
            )
        self._grid = NodeGrid(par.dlo, par.dhi, par.cells)
        self.grid_shape_ = self._grid.shape
        rule = DataRule(novelty=par.novelty, beta=par.beta, max_obs=par.max_obs)
        self._factor = CholeskyFactor(Z, W, self._grid.points, self.sigma_f_,
                                      self.length_scale_, par.sigma_n, rule)
        self._finish(fresh_alpha=True)

    def _finish(self, fresh_alpha: bool = False) -> None:
        """After a change of the data: ``|mu|_H`` and the envelope (and ``alpha`` from
        the factor when ``fresh_alpha`` or after ``_ALPHA_REFRESH`` incremental changes,
        so that its rounding cannot accumulate: :meth:`CholeskyFactor.refresh`)."""
        factor = self._factor
        norm2 = factor.refresh(fresh_alpha)
        if not self.fit_hyperparameters:
            self._gpr = None
        self.n_obs_ = int(factor.n)
        self.revision_ = getattr(self, "revision_", 0) + 1
        self.rkhs_norm_ = np.sqrt(np.maximum(norm2, 0.0))
        sd = np.sqrt(np.maximum(factor.node_var, 0.0))[:, None]
        env = Envelope(self._grid, factor.node_mean, sd, self._params.beta, self.rkhs_norm_,
                       self.sigma_f_, self.length_scale_)
        self._envelope = env
        self.interpolation_error_, self.covering_radius_ = (env.interpolation_error,
                                                            env.covering_radius)
        self.fallback_, self.margin_ = env.fallback, env.margin

    # -- kept data -----------------------------------------------------------------------
    @property
    def Z_(self) -> np.ndarray:
        """Inputs of the kept observations, shape ``(N, q)`` (read-only view)."""
        return self._factor.Z

    @property
    def W_(self) -> np.ndarray:
        """Values of the kept observations, shape ``(N, p)`` (read-only view)."""
        return self._factor.W

    @property
    def gpr_(self) -> GaussianProcessRegressor:
        """scikit-learn's regressor of the kept data (fitted on first access)."""
        self._check_fitted()
        if self._gpr is None:
            self._gpr = _sklearn(self.sigma_f_, self.length_scale_, self._params.sigma_n,
                                 optimise=False).fit(self.Z_, self.W_)
        return self._gpr

    # -- queries -------------------------------------------------------------------------
    def predict(self, z: Any) -> tuple[np.ndarray, np.ndarray]:
        """Posterior mean and standard deviation.

        Parameters
        ----------
        z : array_like, shape (..., q)
            GP inputs (finite; may lie outside the domain).

        Returns
        -------
        mean, sd : ndarray, shape (..., p)
        """
        self._check_fitted()
        q = self._params.q
        a = _as_inputs(z, "z", q)
        flat = a.reshape(-1, q)
        out = a.shape[:-1] + (self._factor.p,)
        if flat.shape[0] == 0:
            return np.empty(out), np.empty(out)
        mean, sd = self._factor.posterior(np.ascontiguousarray(flat))
        return mean.reshape(out), sd.reshape(out)

    def band(self, z: Any) -> tuple[np.ndarray, np.ndarray]:
        """The band ``(mu - beta sd, mu + beta sd)``, each of shape ``(..., p)``."""
        mean, sd = self.predict(z)
        return mean - self._params.beta * sd, mean + self._params.beta * sd

    def box_bounds(
        self, lo: Any, hi: Any, mode: str | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Bounds of the band over boxes of GP inputs: the ``gamma``, ``gamma_hat`` of eq. (10).

        Parameters
        ----------
        lo, hi : array_like, shape (..., q)
            Box corners (broadcast together), ``lo <= hi``; infinite entries allowed.
        mode : {"certified", "reference"}, optional
            Defaults to the learner's ``mode``. ``"certified"`` guarantees
            ``w_lo <= min_box (mu - beta sd)`` and ``w_hi >= max_box (mu + beta sd)``;
            ``"reference"`` samples ``reference_points`` per axis (not sound). Both are
            relative to the band, not to the true ``g`` (see the module docstring). Boxes
            reaching outside the domain (or with infinite corners) get the global fallback
            ``-+ fallback_``.

        Returns
        -------
        w_lo, w_hi : ndarray, shape (..., p)

        Raises
        ------
        ValueError
            On NaN, inverted boxes (``lo > hi``) or a last dimension other than q.
        """
        self._check_fitted()
        mode = self.mode if mode is None else mode
        if mode not in BOUND_MODES:
            raise ValueError(f"mode must be one of {BOUND_MODES}, got {mode!r}")
        lo2, hi2, batch = _as_boxes(lo, hi, self._params.q)
        if mode == "certified":
            wl, wh = self._envelope.certified(lo2, hi2)
        else:
            wl, wh = _reference_bounds(self._factor.posterior, lo2, hi2,
                                       int(self.reference_points), self._params.beta,
                                       self.fallback_)
        out = batch + (self._factor.p,)
        return wl.reshape(out), wh.reshape(out)

    def cell_bounds(
        self, lo: Any, hi: Any, cells: Any
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """Certified bounds of every cell of a uniform grid at once.

        The fast path of :meth:`safemm.tables.TabulatedBound.from_bound`: when the grid
        covers exactly the envelope's domain and splits every envelope cell into a whole
        number of cells per axis, each grid cell lies in one envelope cell, where the
        interpolant is multilinear, so its extreme over the grid cell is at the grid
        cell's corners: the bound is the interpolant at the grid nodes (one small matrix
        product per axis), the extreme over each cell's corners, minus (plus)
        ``margin_``. The same values as :meth:`box_bounds` on each cell, to rounding.

        Parameters
        ----------
        lo, hi : array_like, shape (q,)
            Corners of the gridded region.
        cells : int or sequence of int, length q
            Cells per axis of the grid.

        Returns
        -------
        (w_lo, w_hi) or None
            Arrays of shape ``(*cells, p)``; None when the learner is not in
            ``"certified"`` mode or the grid does not refine the envelope's.
        """
        self._check_fitted()
        if self.mode != "certified":
            return None
        return self._envelope.cell_bounds(lo, hi, cells)

    def snapshot(self, grid_cells: int | None = None) -> GPSnapshot:
        """The posterior on a grid over the domain, for plotting.

        Parameters
        ----------
        grid_cells : int, optional
            Grid points per axis. By default the envelope's nodes (every ``s``-th node per
            axis for about 200 points in 1-D and at least 30 per axis in 2-D), whose
            posterior is kept up to date anyway: ``O(G)`` instead of ``O(N^2 G)``.

        Returns
        -------
        GPSnapshot
            With ``truth=None`` (the loop fills it in when the truth is known).
        """
        self._check_fitted()
        return _snapshot(self._grid, self._factor, self._params.beta, grid_cells)
