"""Gaussian-process learner of the unknown function ``w = g(z)`` with box bounds.

The embedding system (eq. (10)) needs bounding functions ``gamma(x, x_hat)`` and
``gamma_hat(x, x_hat)`` on the disturbance over a box of GP inputs. With the GP posterior
mean ``mu`` and standard deviation ``sd``, the band is

    h-(z) = mu(z) - beta sd(z),    h+(z) = mu(z) + beta sd(z),

and for a box ``B = [lo, hi]`` of GP inputs the embedding needs
``w_lo <= min_B h-`` and ``w_hi >= max_B h+``. :class:`GPLearner` computes those two
numbers for many boxes at once, in one of two modes:

``"certified"`` (default)
    Sound by construction (relative to the band; derivation in :class:`GPLearner`): a
    tabulated envelope with range-min / range-max sparse tables and a Lipschitz margin in
    the kernel metric. O(1) per box.
``"reference"``
    The reference code's grid sampling (``reference_points`` per axis inside the box,
    ``min(h-)`` and ``max(h+)``). Kept for replication only: it is **not** sound, it
    under-covers the band on a few per cent of random boxes.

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

import itertools
import numbers
from typing import Any

import numpy as np
from scipy.linalg import LinAlgError, solve_triangular
from sklearn.exceptions import NotFittedError
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel

from safemm.records import GPSnapshot
from safemm.tables import sparse_table as _sparse_table

__all__ = ["GPLearner", "kernel_metric", "BOUND_MODES"]

BOUND_MODES = ("certified", "reference")
"""Accepted values of ``GPLearner.mode`` and of ``box_bounds(..., mode=...)``."""

_DEFAULT_CELLS = {1: 4000, 2: 120}
"""Grid cells per axis of the certified envelope when ``cells=None``, by input dimension
(chosen by measurement: see ``benchmarks/bench_gp_bounds.py``)."""

_DEFAULT_SNAPSHOT = {1: 200, 2: 60}
"""Grid points per axis of :meth:`GPLearner.snapshot` by input dimension."""

_RHO_SLACK = 1.0 + 1e-9
"""Relative inflation of the covering radius: absorbs rounding in node positions."""

_NUM_SLACK = 1e-9
"""Absolute slack, in units of ``(|mu|_H + beta) sqrt(sigma_f)``, added to every certified
margin: absorbs rounding in the tabulated posterior (the posterior sd near a data point is
the square root of a small difference)."""

_CHUNK = 1 << 22
"""Largest kernel matrix (elements) formed at once when evaluating the posterior."""


def kernel_metric(r_scaled: Any, sigma_f: float) -> np.ndarray:
    """Kernel metric ``d_k = |k(a, .) - k(b, .)|_H`` of two points.

    ``d_k = sqrt(2 sigma_f (1 - exp(-r^2 / 2)))`` where ``r`` is the distance of the two
    points after dividing each axis by its length scale.

    Parameters
    ----------
    r_scaled : array_like
        Length-scale-normalised distances ``|(a - b) / l|``, any shape.
    sigma_f : float
        Kernel signal variance.

    Returns
    -------
    ndarray
        ``d_k``, same shape as ``r_scaled``.
    """
    r = np.asarray(r_scaled, dtype=float)
    return np.sqrt(2.0 * sigma_f * -np.expm1(-0.5 * r * r))


def _rbf(a: np.ndarray, b: np.ndarray, sigma_f: float, ls: np.ndarray) -> np.ndarray:
    """``k(a_i, b_j)`` for ``a (n, q)``, ``b (m, q)``; returns ``(n, m)``."""
    a = a / ls
    b = b / ls
    d2 = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * (a @ b.T)
    np.maximum(d2, 0.0, out=d2)
    return sigma_f * np.exp(-0.5 * d2)


def _positive(value: Any, name: str, allow_zero: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a real number, got {value!r}")
    v = float(value)
    if not np.isfinite(v) or v < 0.0 or (v == 0.0 and not allow_zero):
        what = "non-negative" if allow_zero else "positive"
        raise ValueError(f"{name} must be finite and {what}, got {value!r}")
    return v


class GPLearner:
    """GP regression of ``w = g(z)`` with certified and reference box bounds.

    Follows scikit-learn's estimator manners: ``__init__`` only stores its arguments
    (checked at :meth:`fit`), learned state ends with ``_``, :meth:`fit` and
    :meth:`update` return ``self``. Predictions come from a wrapped
    :class:`sklearn.gaussian_process.GaussianProcessRegressor`; the envelope tables use
    an own Cholesky cache that agrees with it to rounding.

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
        Grid cells per axis of the certified envelope; ``None`` picks 4000 in 1-D and 120
        per axis in 2-D (chosen by measurement).
    mode : {"certified", "reference"}
        Default mode of :meth:`box_bounds`.
    reference_points : int, default 12
        Sample points per axis inside a box in ``"reference"`` mode (at least 2,
        endpoints included).
    fit_hyperparameters : bool, default False
        If True, maximise the marginal likelihood over ``sigma_f`` and ``length_scale``
        (``sigma_n`` stays fixed) at every :meth:`fit` / :meth:`update`; the values used
        are in ``sigma_f_`` and ``length_scale_``.

    Attributes
    ----------
    n_obs_ : int
        Number of observations.
    Z_ : ndarray, shape (N, q)
        Observation inputs.
    W_ : ndarray, shape (N, p)
        Observed values.
    rkhs_norm_ : ndarray, shape (p,)
        ``|mu|_H = sqrt(alpha' K alpha)`` of each output's posterior mean.
    sigma_f_, length_scale_ : float, ndarray (q,)
        Kernel hyper-parameters in use.
    margin_ : ndarray, shape (p,)
        Certified Lipschitz margin ``(|mu|_H + beta) d_k(rho)`` (plus rounding slack).
    fallback_ : ndarray, shape (p,)
        Global bound ``(|mu|_H + beta) sqrt(sigma_f)`` on ``|h-|`` and ``|h+|``.
    grid_shape_ : tuple of int
        Nodes per axis of the envelope grid (``cells + 1``).
    covering_radius_ : float
        ``rho``: length-scale-normalised distance within which every point of the domain
        has a grid node (half the cell diagonal, slightly inflated for rounding).
    gpr_ : GaussianProcessRegressor
        The fitted scikit-learn model behind :meth:`predict`.

    Notes
    -----
    **Why the certified bound is sound.** Let ``H`` be the kernel's RKHS and
    ``d_k(a, b) = |k(a, .) - k(b, .)|_H = sqrt(2 sigma_f (1 - exp(-r^2 / 2)))`` with ``r``
    the length-scale-normalised distance of ``a`` and ``b``.

    1. The posterior mean ``mu = sum_i alpha_i k(z_i, .)``, ``alpha = (K + sigma_n^2 I)^-1 W``,
       lies in ``H`` with ``|mu|_H^2 = alpha' K alpha`` (noise-free ``K``). By the reproducing
       property and Cauchy-Schwarz, ``|mu(a) - mu(b)| = |<mu, k(a, .) - k(b, .)>_H|
       <= |mu|_H d_k(a, b)``.
    2. The posterior sd is the norm of a projection residual, with noise too: in
       ``H x R^N`` put ``phi(z) = (k(z, .), 0)`` and ``psi_i = (k(z_i, .), sigma_n e_i)``; then
       ``<psi_i, psi_j> = K_ij + sigma_n^2 delta_ij``, ``<phi(z), psi_i> = k(z, z_i)`` and
       ``sd(z) = |(I - P) phi(z)|`` with ``P`` the projection on ``span(psi)``. Since
       ``I - P`` is a contraction, the reverse triangle inequality gives
       ``|sd(a) - sd(b)| <= |phi(a) - phi(b)| = d_k(a, b)``.
    3. Hence ``h-`` and ``h+`` are ``(|mu|_H + beta)``-Lipschitz in ``d_k``.
    4. At every (re)build, ``h-`` and ``h+`` are evaluated on the uniform grid of
       ``cells + 1`` nodes per axis over the domain, and range-min (range-max) sparse
       tables are built over them, so the min (max) over any axis-aligned block of nodes
       is two (four, in 2-D) look-ups.
    5. For a box, take the block of nodes from ``floor`` of its (domain-clipped) lower
       corner to ``ceil`` of its upper corner, in grid units. Every point ``z`` of the box
       inside the domain has a node of that block within half a cell on each axis, i.e.
       within normalised distance ``rho = |h / (2 l)|`` (half a cell in 1-D, half the cell
       diagonal in 2-D), so ``d_k(z, node) <= d_k(rho)`` and
       ``h-(z) >= min_block h- - (|mu|_H + beta) d_k(rho)`` (likewise for ``h+``).
    6. Outside the domain, ``|mu(z)| = |<mu, k(z, .)>_H| <= |mu|_H sqrt(sigma_f)`` and
       ``0 <= sd(z) <= sqrt(sigma_f)``, so ``-fallback_ <= h- <= h+ <= fallback_``. A box
       reaching outside the domain (infinite corners included) gets the min (max) of its
       in-domain table bound and this fallback, which is sound for the whole box.

    A tiny rounding slack is added to the margin (``1e-9`` relative to the fallback and
    ``1e-9`` relative on ``rho``).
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

    # -- parameter and data checks -------------------------------------------------------
    def _check_params(self) -> None:
        sigma_f = _positive(self.sigma_f, "sigma_f")
        sigma_n = _positive(self.sigma_n, "sigma_n")
        beta = _positive(self.beta, "beta", allow_zero=True)
        dlo = np.atleast_1d(np.asarray(self.domain_lo, dtype=float))
        dhi = np.atleast_1d(np.asarray(self.domain_hi, dtype=float))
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
        q = dlo.shape[0]
        ls = np.atleast_1d(np.asarray(self.length_scale, dtype=float))
        if ls.ndim != 1 or ls.shape[0] not in (1, q):
            raise ValueError(
                f"length_scale must be a number or a sequence of q={q} numbers, got "
                f"{self.length_scale!r}"
            )
        if not np.all(np.isfinite(ls) & (ls > 0)):
            raise ValueError(f"length_scale must be finite and positive, got {ls.tolist()}")
        if self.cells is None:
            if q not in _DEFAULT_CELLS:
                raise ValueError(
                    f"no default cells for q={q} inputs; pass cells= explicitly"
                )
            cells = np.full(q, _DEFAULT_CELLS[q], dtype=np.intp)
        else:
            c = np.atleast_1d(np.asarray(self.cells))
            if c.ndim != 1 or c.shape[0] not in (1, q) or not np.issubdtype(c.dtype, np.integer):
                raise ValueError(
                    f"cells must be an int or a sequence of q={q} ints, got {self.cells!r}"
                )
            if np.any(c < 1):
                raise ValueError(f"cells must be at least 1, got {c.tolist()}")
            cells = np.broadcast_to(c, (q,)).astype(np.intp)
        if self.mode not in BOUND_MODES:
            raise ValueError(f"mode must be one of {BOUND_MODES}, got {self.mode!r}")
        rp = self.reference_points
        if isinstance(rp, bool) or not isinstance(rp, numbers.Integral) or rp < 2:
            raise ValueError(f"reference_points must be an int >= 2, got {rp!r}")
        if not isinstance(self.fit_hyperparameters, bool):
            raise TypeError(
                f"fit_hyperparameters must be a bool, got {self.fit_hyperparameters!r}"
            )
        self._sn = sigma_n
        self._beta = beta
        self._dlo = dlo
        self._dhi = dhi
        self._q = q
        self._cells = cells
        self.sigma_f_ = sigma_f
        self.length_scale_ = np.broadcast_to(ls, (q,)).copy()

    def _as_inputs(self, z: Any, name: str) -> np.ndarray:
        """``z`` as a float array ``(..., q)`` with finite entries, else ValueError."""
        a = np.asarray(z, dtype=float)
        if a.ndim == 0 or a.shape[-1] != self._q:
            raise ValueError(
                f"{name} must have shape (..., q) with q={self._q}, got shape {a.shape}"
            )
        if not np.all(np.isfinite(a)):
            bad = np.argwhere(~np.isfinite(a))[:5]
            raise ValueError(
                f"{name} must be finite; non-finite entries at {bad.tolist()}: "
                f"{a[tuple(bad.T)].tolist()}"
            )
        return a

    def _check_data(self, Z: Any, W: Any) -> tuple[np.ndarray, np.ndarray]:
        Z = np.asarray(Z, dtype=float)
        W = np.asarray(W, dtype=float)
        if Z.ndim == 1 and self._q == 1:
            Z = Z[:, None]
        if Z.ndim != 2 or Z.shape[1] != self._q:
            raise ValueError(f"Z must have shape (N, q) with q={self._q}, got {Z.shape}")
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

    def _check_fitted(self) -> None:
        if not hasattr(self, "n_obs_"):
            raise NotFittedError("this GPLearner has no data yet; call fit(Z, W) first")

    # -- learning ------------------------------------------------------------------------
    def fit(self, Z: Any, W: Any) -> GPLearner:
        """Replace the data and rebuild every cache.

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
        """
        self._check_params()
        Z, W = self._check_data(Z, W)
        self._rebuild(Z.copy(), W.copy())
        return self

    def update(self, z: Any, w: Any) -> GPLearner:
        """Append one observation ``z (q,)``, ``w (p,)`` or many ``(N, q)``, ``(N, p)``.

        Without prior data this is :meth:`fit`. The kernel hyper-parameters are re-fitted
        only when ``fit_hyperparameters`` is True.

        Returns
        -------
        GPLearner
            ``self``.
        """
        fitted = hasattr(self, "n_obs_")
        if not fitted:
            self._check_params()
        z_a = np.asarray(z, dtype=float)
        w_a = np.asarray(w, dtype=float)
        if z_a.ndim <= 1:
            if z_a.size != self._q:
                raise ValueError(
                    f"a single observation z must have q={self._q} components, got shape "
                    f"{z_a.shape}"
                )
            if w_a.ndim > 1 or (fitted and w_a.size != self.W_.shape[1]):
                raise ValueError(
                    f"a single observation w must be a vector of p outputs, got shape "
                    f"{w_a.shape}"
                )
            z_a = z_a.reshape(1, self._q)
            w_a = w_a.reshape(1, -1)
        Z, W = self._check_data(z_a, w_a)
        if not fitted:
            self._rebuild(Z.copy(), W.copy())
            return self
        if W.shape[1] != self.W_.shape[1]:
            raise ValueError(
                f"W must have p={self.W_.shape[1]} columns like the data, got {W.shape}"
            )
        self._rebuild(np.vstack([self.Z_, Z]), np.vstack([self.W_, W]), self.n_obs_)
        return self

    def _rebuild(self, Z: np.ndarray, W: np.ndarray, n_old: int = 0) -> None:
        """Fit scikit-learn, the Cholesky cache and the certified envelope tables.

        With ``n_old > 0`` and fixed hyper-parameters, the first ``n_old`` rows of ``Z``
        are the current data: the Cholesky factor and the grid's triangular solves are
        extended by the new rows (``O(N M G)`` for ``M`` new points on ``G`` nodes)
        instead of recomputed (``O(N^2 G)``).
        """
        if self.fit_hyperparameters:
            kernel = ConstantKernel(self.sigma_f_, (1e-6, 1e6)) * RBF(
                self.length_scale_ if self._q > 1 else float(self.length_scale_[0]),
                (1e-3, 1e3),
            )
            gpr = GaussianProcessRegressor(kernel=kernel, alpha=self._sn**2, normalize_y=False)
        else:
            kernel = ConstantKernel(self.sigma_f_, "fixed") * RBF(
                self.length_scale_ if self._q > 1 else float(self.length_scale_[0]), "fixed"
            )
            gpr = GaussianProcessRegressor(
                kernel=kernel, alpha=self._sn**2, optimizer=None, normalize_y=False
            )
        try:
            gpr.fit(Z, W)
        except (LinAlgError, np.linalg.LinAlgError) as exc:
            raise ValueError(
                f"the kernel matrix of {Z.shape[0]} observations is not positive definite "
                f"with sigma_n={self._sn}; increase sigma_n or remove duplicate inputs"
            ) from exc
        if self.fit_hyperparameters:
            self.sigma_f_ = float(gpr.kernel_.k1.constant_value)
            self.length_scale_ = np.broadcast_to(
                np.asarray(gpr.kernel_.k2.length_scale, dtype=float), (self._q,)
            ).copy()
        sf, ls, sn2 = self.sigma_f_, self.length_scale_, self._sn**2
        n = Z.shape[0]
        try:
            if n_old > 0 and not self.fit_hyperparameters:
                # bordered Cholesky: [[L, 0], [b', L22]] with b = L^-1 K12
                L_old = self._L
                k12 = _rbf(Z[:n_old], Z[n_old:], sf, ls)
                b = solve_triangular(L_old, k12, lower=True)
                s22 = _rbf(Z[n_old:], Z[n_old:], sf, ls) + sn2 * np.eye(n - n_old) - b.T @ b
                l22 = np.linalg.cholesky(s22)
                L = np.zeros((n, n))
                L[:n_old, :n_old] = L_old
                L[n_old:, :n_old] = b.T
                L[n_old:, n_old:] = l22
                v_old = self._V[:n_old]
                rhs = _rbf(Z[n_old:], self._grid, sf, ls) - b.T @ v_old
                self._V_append(solve_triangular(l22, rhs, lower=True))
            else:
                L = np.linalg.cholesky(_rbf(Z, Z, sf, ls) + sn2 * np.eye(n))
                self._setup_grid()
                self._V_buf = np.empty((0, self._grid.shape[0]))
                self._V_n = 0
                self._V_append(
                    solve_triangular(L, _rbf(Z, self._grid, sf, ls), lower=True)
                )
        except np.linalg.LinAlgError as exc:
            raise ValueError(
                f"the kernel matrix of {n} observations is not positive definite with "
                f"sigma_n={self._sn}; increase sigma_n or remove duplicate inputs"
            ) from exc
        c = solve_triangular(L, W, lower=True)
        alpha = solve_triangular(L.T, c, lower=False)
        norm2 = np.einsum("ip,ip->p", alpha, _rbf(Z, Z, sf, ls) @ alpha)
        self.gpr_ = gpr
        self.Z_ = Z
        self.W_ = W
        self.n_obs_ = int(n)
        self._L = L
        self._alpha = alpha
        self.rkhs_norm_ = np.sqrt(np.maximum(norm2, 0.0))
        v = self._V
        mean = v.T @ c
        var = sf - np.einsum("ij,ij->j", v, v)
        self._build_envelope(mean, np.sqrt(np.maximum(var, 0.0))[:, None])

    @property
    def _V(self) -> np.ndarray:
        """``L^-1 K(Z, grid)``, shape ``(N, G)``."""
        return self._V_buf[: self._V_n]

    def _V_append(self, rows: np.ndarray) -> None:
        need = self._V_n + rows.shape[0]
        if need > self._V_buf.shape[0]:
            buf = np.empty((max(need, 2 * self._V_buf.shape[0], 16), rows.shape[1]))
            buf[: self._V_n] = self._V_buf[: self._V_n]
            self._V_buf = buf
        self._V_buf[self._V_n : need] = rows
        self._V_n = need

    # -- posterior from the cache --------------------------------------------------------
    def _posterior(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean and sd ``(M, p)`` at ``z (M, q)`` from the Cholesky cache (chunked)."""
        m = z.shape[0]
        p = self._alpha.shape[1]
        mean = np.empty((m, p))
        sd = np.empty((m, p))
        step = max(1, _CHUNK // max(1, self.n_obs_))
        for s in range(0, m, step):
            ks = _rbf(z[s : s + step], self.Z_, self.sigma_f_, self.length_scale_)
            mean[s : s + step] = ks @ self._alpha
            v = solve_triangular(self._L, ks.T, lower=True, check_finite=False)
            var = self.sigma_f_ - np.einsum("ij,ij->j", v, v)
            sd[s : s + step] = np.sqrt(np.maximum(var, 0.0))[:, None]
        return mean, sd

    def _grid_axes(self, nodes: np.ndarray) -> list[np.ndarray]:
        return [np.linspace(self._dlo[a], self._dhi[a], nodes[a]) for a in range(self._q)]

    def _setup_grid(self) -> None:
        """Grid nodes, table strides and the covering radius (fixed between fits)."""
        nodes = self._cells + 1
        axes = self._grid_axes(nodes)
        self._grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, self._q)
        levels = tuple(int(np.floor(np.log2(n))) + 1 for n in nodes)
        dims = levels + tuple(int(n) for n in nodes)
        strides = np.cumprod((1,) + dims[::-1])[:-1][::-1]
        self._lev_stride = strides[: self._q].astype(np.intp)
        self._pos_stride = strides[self._q :].astype(np.intp)
        lengths = np.arange(1, int(nodes.max()) + 1)
        # _lg[d] = floor(log2(d + 1)): the level for a range of d + 1 nodes
        self._lg = np.floor(np.log2(lengths)).astype(np.intp)
        self._pow2m1 = (1 << np.arange(int(self._lg[-1]) + 1, dtype=np.intp)) - 1
        cell = (self._dhi - self._dlo) / self._cells
        self._inv_h = 1.0 / cell
        self.grid_shape_ = tuple(int(n) for n in nodes)

    def _build_envelope(self, mean: np.ndarray, sd: np.ndarray) -> None:
        """Tabulate ``h-``, ``h+`` on the grid and build the sparse tables (step 4)."""
        p = mean.shape[1]
        shape = self.grid_shape_ + (p,)
        self._tmin = _sparse_table((mean - self._beta * sd).reshape(shape), np.minimum).reshape(
            -1, p
        )
        self._tmax = _sparse_table((mean + self._beta * sd).reshape(shape), np.maximum).reshape(
            -1, p
        )
        cell = (self._dhi - self._dlo) / self._cells
        rho = _RHO_SLACK * float(np.sqrt(np.sum((0.5 * cell / self.length_scale_) ** 2)))
        lip = self.rkhs_norm_ + self._beta
        self.fallback_ = lip * np.sqrt(self.sigma_f_)
        self.margin_ = lip * float(kernel_metric(rho, self.sigma_f_)) + _NUM_SLACK * (
            self.fallback_ + np.sqrt(self.sigma_f_)
        )
        self.covering_radius_ = rho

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
        a = self._as_inputs(z, "z")
        flat = a.reshape(-1, self._q)
        p = self.W_.shape[1]
        if flat.shape[0] == 0:
            return np.empty(a.shape[:-1] + (p,)), np.empty(a.shape[:-1] + (p,))
        m = flat.shape[0]
        mean = np.empty((m, p))
        sd = np.empty((m, p))
        step = max(1, _CHUNK // self.n_obs_)  # bounds the (chunk, N) kernel matrix
        for s in range(0, m, step):
            mu, sig = self.gpr_.predict(flat[s : s + step], return_std=True)
            rows = mu.shape[0]
            mean[s : s + rows] = np.reshape(mu, (rows, p))
            sd[s : s + rows] = np.reshape(sig, (rows, -1))
        out = a.shape[:-1] + (p,)
        return mean.reshape(out), sd.reshape(out)

    def band(self, z: Any) -> tuple[np.ndarray, np.ndarray]:
        """The band ``(mu - beta sd, mu + beta sd)``, each of shape ``(..., p)``."""
        mean, sd = self.predict(z)
        return mean - self._beta * sd, mean + self._beta * sd

    def _bad_boxes(self, lo: np.ndarray, hi: np.ndarray) -> ValueError:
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
        lo = np.asarray(lo, dtype=float)
        hi = np.asarray(hi, dtype=float)
        if lo.shape != hi.shape:
            lo, hi = np.broadcast_arrays(lo, hi)
        if lo.ndim == 0 or lo.shape[-1] != self._q:
            raise ValueError(
                f"box corners must have shape (..., q) with q={self._q}, got shape {lo.shape}"
            )
        if not np.all(lo <= hi):  # also catches NaN
            raise self._bad_boxes(lo, hi)
        out = lo.shape[:-1] + (self.W_.shape[1],)
        lo2 = lo.reshape(-1, self._q)
        hi2 = hi.reshape(-1, self._q)
        if mode == "certified":
            wl, wh = self._certified(lo2, hi2)
        else:
            wl, wh = self._reference(lo2, hi2)
        return wl.reshape(out), wh.reshape(out)

    def _certified(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Table look-ups minus/plus the margin (steps 5 and 6); ``(B, q)`` -> ``(B, p)``."""
        outside = (lo < self._dlo) | (hi > self._dhi)
        t_lo = (lo - self._dlo) * self._inv_h
        t_hi = (hi - self._dlo) * self._inv_h
        for t in (t_lo, t_hi):  # the in-domain part (np.clip is slower)
            np.maximum(t, 0.0, out=t)
            np.minimum(t, self._cells, out=t)
        j0 = np.floor(t_lo).astype(np.intp)
        j1 = np.ceil(t_hi).astype(np.intp)
        k = self._lg[j1 - j0]
        j1 -= self._pow2m1[k]
        if self._q == 1:
            base = k[:, 0] * self._lev_stride[0]
            f0 = base + j0[:, 0]
            f1 = base + j1[:, 0]
            # np.take is several times faster than fancy indexing of rows
            wl = np.minimum(np.take(self._tmin, f0, axis=0), np.take(self._tmin, f1, axis=0))
            wh = np.maximum(np.take(self._tmax, f0, axis=0), np.take(self._tmax, f1, axis=0))
        else:
            base = k @ self._lev_stride
            starts = (j0 * self._pos_stride, j1 * self._pos_stride)
            wl = wh = None
            for choice in itertools.product((0, 1), repeat=self._q):
                f = base.copy()
                for a, c in enumerate(choice):
                    f += starts[c][:, a]
                if wl is None:
                    wl = np.take(self._tmin, f, axis=0)
                    wh = np.take(self._tmax, f, axis=0)
                else:
                    np.minimum(wl, np.take(self._tmin, f, axis=0), out=wl)
                    np.maximum(wh, np.take(self._tmax, f, axis=0), out=wh)
        wl -= self.margin_
        wh += self.margin_
        out_any = outside.any(axis=1)
        if out_any.any():
            sel = out_any[:, None]
            wl = np.where(sel, np.minimum(wl, -self.fallback_), wl)
            wh = np.where(sel, np.maximum(wh, self.fallback_), wh)
        return wl, wh

    def _reference(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The reference's grid sampling, vectorised; ``(B, q)`` -> ``(B, p)``."""
        b = lo.shape[0]
        p = self.W_.shape[1]
        r = int(self.reference_points)
        wl = np.tile(-self.fallback_, (b, 1))
        wh = np.tile(self.fallback_, (b, 1))
        finite = np.all(np.isfinite(lo) & np.isfinite(hi), axis=1)
        idx = np.flatnonzero(finite)
        if idx.size == 0:
            return wl, wh
        s = np.linspace(0.0, 1.0, r)
        lo_f, hi_f = lo[idx], hi[idx]
        per_axis = lo_f[:, :, None] + (hi_f - lo_f)[:, :, None] * s  # (B, q, r)
        mesh = np.meshgrid(*([np.arange(r)] * self._q), indexing="ij")
        pts = np.stack(
            [per_axis[:, a, mesh[a].ravel()] for a in range(self._q)], axis=-1
        )  # (B, r^q, q)
        npts = pts.shape[1]
        mean, sd = self._posterior(pts.reshape(-1, self._q))
        mean = mean.reshape(idx.size, npts, p)
        sd = sd.reshape(idx.size, npts, p)
        wl[idx] = (mean - self._beta * sd).min(axis=1)
        wh[idx] = (mean + self._beta * sd).max(axis=1)
        return wl, wh

    def snapshot(self, grid_cells: int | None = None) -> GPSnapshot:
        """The posterior on a grid over the domain, for plotting.

        Parameters
        ----------
        grid_cells : int, optional
            Grid points per axis (200 in 1-D, 60 per axis in 2-D by default).

        Returns
        -------
        GPSnapshot
            With ``truth=None`` (the loop fills it in when the truth is known).
        """
        self._check_fitted()
        if grid_cells is None:
            grid_cells = _DEFAULT_SNAPSHOT.get(self._q, 20)
        if isinstance(grid_cells, bool) or not isinstance(grid_cells, numbers.Integral):
            raise TypeError(f"grid_cells must be an int, got {grid_cells!r}")
        if grid_cells < 2:
            raise ValueError(f"grid_cells must be at least 2, got {grid_cells}")
        axes = self._grid_axes(np.full(self._q, int(grid_cells)))
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, self._q)
        mean, sd = self._posterior(grid)
        return GPSnapshot(
            grid=grid,
            grid_shape=(int(grid_cells),) * self._q,
            mean=mean,
            sd=sd,
            beta=self._beta,
            truth=None,
            z_obs=self.Z_.copy(),
            w_obs=self.W_.copy(),
        )
