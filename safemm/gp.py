"""Gaussian-process learner of the unknown function ``w = g(z)`` with box bounds.

The embedding system (eq. (10)) needs bounding functions ``gamma(x, x_hat)`` and
``gamma_hat(x, x_hat)`` on the disturbance over a box of GP inputs. With the GP posterior
mean ``mu`` and standard deviation ``sd``, the band is

    h-(z) = mu(z) - beta sd(z),    h+(z) = mu(z) + beta sd(z),

and for a box ``B = [lo, hi]`` of GP inputs the embedding needs
``w_lo <= min_B h-`` and ``w_hi >= max_B h+``. :class:`GPLearner` computes those two
numbers for many boxes at once, in one of two modes:

``"certified"`` (default)
    Sound by construction (relative to the band; derivation in :class:`GPLearner`): the
    band is evaluated exactly on a grid of nodes, and a box gets the extreme of the
    band's piecewise-multilinear interpolant over it, widened by a second-order
    interpolation margin in the kernel's RKHS. O(1) per box.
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
import math
import numbers
from typing import Any

import numpy as np
from numba import njit
from scipy.linalg import LinAlgError, solve_triangular
from sklearn.exceptions import NotFittedError
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel

from safemm.records import GPSnapshot
from safemm.tables import sparse_table as _sparse_table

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

_RHO_SLACK = 1.0 + 1e-9
"""Relative inflation of the cell size in the interpolation margin: absorbs rounding in
node positions."""

_NUM_SLACK = 1e-9
"""Absolute slack, in units of ``(|mu|_H + beta) sqrt(sigma_f)``, added to every certified
margin: absorbs rounding in the tabulated posterior (the posterior sd near a data point is
the square root of a small difference) and in the interpolation weights."""

_ALPHA_REFRESH = 32
"""``alpha`` is updated by the block-inverse formulas and recomputed from the factor
after this many updates that changed the data (O(N^2) once per that many)."""

_END_TOL = 1e-11
"""Cells within which a grid node counts as a box end in a certified query (absorbs
rounding in the box corners' grid coordinates): the end's interpolated value differs from
that node's by at most ``2 _END_TOL fallback_``, far inside the rounding slack."""

_CHUNK = 1 << 22
"""Largest kernel matrix (elements) formed at once when evaluating the posterior."""

_SMALL_BATCH = 16
"""Up to this many query points, :meth:`GPLearner.predict` solves with the compiled
forward substitution; above it, with LAPACK on a contiguous copy of the factor."""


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


# -- compiled triangular kernels on the row-major factor buffer -----------------------------
# ``L`` is a (capacity, capacity) C-ordered buffer whose top-left n x n block holds the lower
# Cholesky factor; rows are contiguous, so both solves stream rows.
@njit(cache=True, fastmath=True)
def _dot(a, b, n):  # pragma: no cover - compiled
    s = 0.0
    for j in range(n):
        s += a[j] * b[j]
    return s


@njit(cache=True)
def _forward(L, n, r, out):  # pragma: no cover - compiled
    """``out[:n] = L[:n, :n]^-1 r[:n]``."""
    for i in range(n):
        out[i] = (r[i] - _dot(L[i], out, i)) / L[i, i]


@njit(cache=True)
def _forward_rows(L, n, R, out):  # pragma: no cover - compiled
    """Row ``m`` of ``out`` is ``L[:n, :n]^-1 R[m, :n]``."""
    for m in range(R.shape[0]):
        o = out[m]
        r = R[m]
        for i in range(n):
            o[i] = (r[i] - _dot(L[i], o, i)) / L[i, i]


@njit(cache=True)
def _backward(L, n, r, out):  # pragma: no cover - compiled
    """``out[:n] = L[:n, :n]^-T r[:n]`` (column-oriented: streams rows of ``L``)."""
    for i in range(n):
        out[i] = r[i]
    for j in range(n - 1, -1, -1):
        a = out[j] / L[j, j]
        out[j] = a
        row = L[j]
        for i in range(j):
            out[i] -= a * row[i]


@njit(cache=True)
def _vt_times(V, n, b, out):  # pragma: no cover - compiled
    """``out = V[:n].T @ b[:n]`` streaming the rows of ``V`` (no BLAS threads)."""
    out[:] = 0.0
    for i in range(n):
        bi = b[i]
        row = V[i]
        for g in range(out.shape[0]):
            out[g] += bi * row[g]


@njit(cache=True)
def _backward_rows(L, n, R, out):  # pragma: no cover - compiled
    """Row ``m`` of ``out`` is ``L[:n, :n]^-T R[m, :n]`` (one pass over ``L``)."""
    k = R.shape[0]
    for m in range(k):
        for i in range(n):
            out[m, i] = R[m, i]
    for j in range(n - 1, -1, -1):
        row = L[j]
        d = row[j]
        for m in range(k):
            o = out[m]
            a = o[j] / d
            o[j] = a
            for i in range(j):
                o[i] -= a * row[i]


@njit(cache=True)
def _remove_row(L, n, j, V, C):  # pragma: no cover - compiled
    """Delete observation ``j`` from the factor of ``K + sigma_n^2 I`` and its solves.

    Rows and columns after ``j`` move up by one; the trailing block gets the rank-one
    update ``L22' L22'^T = L22 L22^T + x x^T`` (``x`` the old column ``j`` below the
    diagonal) by Givens rotations, computed row by row. The same rotations act on the rows
    of ``V = L^-1 K(Z, nodes)`` and ``C = L^-1 W`` (stacked with their row ``j``), so the
    moved rows solve the new factor. Returns the rows left over, ``(e_V, e_C)``: the
    posterior on the nodes changes by ``var += e_V^2``, ``mean -= e_V e_C'``.
    """
    m = n - j - 1
    x = np.empty(m)
    for k in range(m):
        x[k] = L[j + 1 + k, j]
    cs = np.empty(m)
    sn = np.empty(m)
    e = V[j].copy()
    ec = C[j].copy()
    g_n = V.shape[1]
    p = C.shape[1]
    for k in range(m):
        i = j + 1 + k
        row = L[i]
        xi = x[k]
        for t in range(k):
            lv = row[j + 1 + t]
            row[j + 1 + t] = cs[t] * lv + sn[t] * xi
            xi = cs[t] * xi - sn[t] * lv
        d = row[i]
        r = math.hypot(d, xi)
        c_ = d / r
        s_ = xi / r
        cs[k] = c_
        sn[k] = s_
        row[i] = r
        dst = L[i - 1]
        for t in range(j + 1, i + 1):
            dst[t - 1] = row[t]
        if j > 0:
            for t in range(j):
                dst[t] = row[t]
        dst[i] = 0.0
        vr = V[i]
        vd = V[i - 1]
        for g in range(g_n):
            a = vr[g]
            b = e[g]
            vd[g] = c_ * a + s_ * b
            e[g] = c_ * b - s_ * a
        cr = C[i]
        cd = C[i - 1]
        for o in range(p):
            a = cr[o]
            b = ec[o]
            cd[o] = c_ * a + s_ * b
            ec[o] = c_ * b - s_ * a
    for t in range(n):
        L[n - 1, t] = 0.0
    return e, ec


@njit(cache=True, inline="always")
def _range(tab, lev, pos0, pos1, a0, a1, b0, b1, o, lg, pow2m1, is_min):  # pragma: no cover
    """Min (max) of table ``tab`` over the node block ``[a0, a1] x [b0, b1]``."""
    kx = lg[a1 - a0]
    ky = lg[b1 - b0]
    base = kx * lev[0] + ky * lev[1]
    x1 = a1 - pow2m1[kx]
    y1 = b1 - pow2m1[ky]
    v0 = tab[base + a0 * pos0 + b0 * pos1, o]
    v1 = tab[base + x1 * pos0 + b0 * pos1, o]
    v2 = tab[base + a0 * pos0 + y1 * pos1, o]
    v3 = tab[base + x1 * pos0 + y1 * pos1, o]
    if is_min:
        return min(min(v0, v1), min(v2, v3))
    return max(max(v0, v1), max(v2, v3))


@njit(cache=True)
def _query(tmin, tmax, lev, pos, lg, pow2m1, cells, dlo, dhi, inv_h, lo, hi, margin,
           fallback, end_tol, wl, wh):  # pragma: no cover - compiled
    """Certified box bounds (steps 5 and 6 of :class:`GPLearner`), one box at a time.

    1-D inputs come as 2-D with a dummy second axis of one cell (``cells[1] = 0``: a
    single node). Node values are level 0 of the tables. Per box: the interpolant at the
    four corners, on the two pairs of edges (weighted sums of node-row minima) and the
    block of nodes strictly inside.
    """
    nb, p = wl.shape
    q = lo.shape[1]
    t = np.empty((2, 2))  # [end, axis]
    ii = np.zeros((2, 2), np.int64)
    ff = np.zeros((2, 2))
    nin = np.zeros((2, 2), np.int64)  # [axis, lo/hi] nodes strictly inside
    for b in range(nb):
        out = False
        for a in range(2):
            if a < q:
                out = out or lo[b, a] < dlo[a] or hi[b, a] > dhi[a]
                t[0, a] = min(max((lo[b, a] - dlo[a]) * inv_h[a], 0.0), cells[a])
                t[1, a] = min(max((hi[b, a] - dlo[a]) * inv_h[a], 0.0), cells[a])
            else:
                t[0, a] = 0.0
                t[1, a] = 0.0
            for e in range(2):
                i = min(int(math.floor(t[e, a])), max(cells[a] - 1, 0))
                ii[e, a] = i
                ff[e, a] = t[e, a] - i if cells[a] > 0 else 0.0
            nin[a, 0] = min(int(math.floor(t[0, a] + end_tol)) + 1, cells[a])
            nin[a, 1] = int(math.ceil(t[1, a] - end_tol)) - 1
        inner_x = nin[0, 0] <= nin[0, 1]
        inner_y = nin[1, 0] <= nin[1, 1]
        for o in range(p):
            mn = np.inf
            mx = -np.inf
            for is_min in (True, False):
                tab = tmin if is_min else tmax
                best = np.inf if is_min else -np.inf
                # corners: bilinear interpolation of the four nodes around each
                for ex in range(2):
                    for ey in range(2 if cells[1] else 1):
                        v = 0.0
                        for cx in range(2):
                            wx = ff[ex, 0] if cx else 1.0 - ff[ex, 0]
                            for cy in range(2):
                                if cells[1] == 0 and cy == 1:
                                    continue
                                wy = (ff[ey, 1] if cy else 1.0 - ff[ey, 1]) if cells[1] else 1.0
                                v += wx * wy * tab[(ii[ex, 0] + cx) * pos[0]
                                                   + (ii[ey, 1] + cy) * pos[1], o]
                        best = min(best, v) if is_min else max(best, v)
                # x held at an end, y over the inside nodes
                if inner_y:
                    for ex in range(2):
                        v = 0.0
                        for cx in range(2):
                            wx = ff[ex, 0] if cx else 1.0 - ff[ex, 0]
                            a0 = ii[ex, 0] + cx
                            v += wx * _range(tab, lev, pos[0], pos[1], a0, a0, nin[1, 0],
                                             nin[1, 1], o, lg, pow2m1, is_min)
                        best = min(best, v) if is_min else max(best, v)
                # y held at an end, x over the inside nodes
                if inner_x:
                    for ey in range(2 if cells[1] else 1):
                        v = 0.0
                        for cy in range(2):
                            if cells[1] == 0 and cy == 1:
                                continue
                            wy = (ff[ey, 1] if cy else 1.0 - ff[ey, 1]) if cells[1] else 1.0
                            b0 = ii[ey, 1] + cy
                            v += wy * _range(tab, lev, pos[0], pos[1], nin[0, 0], nin[0, 1],
                                             b0, b0, o, lg, pow2m1, is_min)
                        best = min(best, v) if is_min else max(best, v)
                if inner_x and inner_y:
                    v = _range(tab, lev, pos[0], pos[1], nin[0, 0], nin[0, 1], nin[1, 0],
                               nin[1, 1], o, lg, pow2m1, is_min)
                    best = min(best, v) if is_min else max(best, v)
                if is_min:
                    mn = best
                else:
                    mx = best
            mn -= margin[o]
            mx += margin[o]
            if out:
                mn = min(mn, -fallback[o])
                mx = max(mx, fallback[o])
            wl[b, o] = mn
            wh[b, o] = mx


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
        ``E``: bound on ``|phi(z) - I phi(z)|_H`` over the envelope's cells (step 4 below).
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
    **Why the certified bound is sound.** Let ``H`` be the kernel's RKHS,
    ``phi(z) = k(z, .)`` and ``d_k(a, b) = |phi(a) - phi(b)|_H = sqrt(2 sigma_f (1 -
    exp(-r^2 / 2)))`` with ``r`` the length-scale-normalised distance of ``a`` and ``b``.

    1. The posterior mean ``mu = sum_i alpha_i k(z_i, .)``, ``alpha = (K + sigma_n^2 I)^-1 W``,
       lies in ``H`` with ``|mu|_H^2 = alpha' K alpha`` (noise-free ``K``), and
       ``mu(z) = <mu, phi(z)>_H`` is linear in ``phi(z)``: ``|<mu, e>| <= |mu|_H |e|_H``.
    2. The posterior sd is the norm of a projection residual, with noise too: in
       ``H x R^N`` put ``Phi(z) = (phi(z), 0)`` and ``psi_i = (phi(z_i), sigma_n e_i)``;
       then ``<psi_i, psi_j> = K_ij + sigma_n^2 delta_ij``, ``<Phi(z), psi_i> = k(z, z_i)``
       and ``sd(z) = |(I - P) Phi(z)|`` with ``P`` the projection on ``span(psi)``;
       ``I - P`` is a contraction.
    3. On a cell of the grid with corners ``c`` and multilinear weights ``w_c(z) >= 0``
       (summing to 1), let ``I phi(z) = sum_c w_c phi(c)`` and ``e(z) = phi(z) - I phi(z)``.
       Then ``mu(z) = sum_c w_c mu(c) + <mu, e(z)>`` and, by the triangle inequality,
       ``sd(z) <= sum_c w_c sd(c) + |e(z)|``. Hence, with ``I h`` the multilinear
       interpolant of the node values, ``h-(z) >= I h-(z) - (|mu|_H + beta) |e(z)|`` and
       ``h+(z) <= I h+(z) + (|mu|_H + beta) |e(z)|``.
    4. ``|e(z)| <= E``: for the linear interpolant of the ``H``-valued map ``phi`` along one
       axis of cell width ``h_a``, ``|e| <= h_a^2 / 8 sup |d^2 phi / dz_a^2|_H`` (apply the
       scalar error bound to ``<u, phi>`` for the unit ``u`` along ``e``), and
       ``|d^2 phi / dz_a^2|_H^2 = d^4 k / dz_a^2 dz'_a^2 |_(z = z') = 3 sigma_f / l_a^4``;
       in 2-D the tensor-product interpolant adds the two axes' errors. So
       ``E = sqrt(3 sigma_f) / 8 sum_a (h_a / l_a)^2`` (second order in the cell size), or
       ``d_k`` of the cell diagonal if smaller (``|e| <= sum_c w_c d_k(z, c)``).
    5. At every change of the data, ``h-`` and ``h+`` are known exactly at the
       ``cells + 1`` nodes per axis (the posterior on the nodes is updated with the
       factor), and range-min (range-max) sparse tables are built over them. For a box, the
       extreme of the piecewise-multilinear interpolant over it is attained on the
       product of the per-axis sets {box ends, nodes strictly inside}. Grouped by the
       axes held at a box end, those points are bounded (exactly in 1-D) by the block of
       nodes strictly inside, the edges (in 2-D) as weighted sums of the minima of two
       node rows, and the corners by bilinear interpolation, all O(1) from the tables
       (a compiled loop over the boxes). The certified bound is that minus (plus)
       ``margin_``. The planner's cell tables come from the same interpolant
       (:meth:`cell_bounds`).
    6. Outside the domain, ``|mu(z)| = |<mu, phi(z)>_H| <= |mu|_H sqrt(sigma_f)`` and
       ``0 <= sd(z) <= sqrt(sigma_f)``, so ``-fallback_ <= h- <= h+ <= fallback_``. A box
       reaching outside the domain (infinite corners included) gets the min (max) of its
       in-domain bound and this fallback, which is sound for the whole box.

    A tiny rounding slack is added to the margin (``1e-9`` relative to the fallback and
    ``1e-9`` relative on the cell size).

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
    (the same as a fresh fit on them), so the soundness above holds unchanged; what the
    rule gives up is some shrinkage of the band (fewer data), never its enclosure.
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
        mo = self.max_obs
        if mo is not None and (
            isinstance(mo, bool) or not isinstance(mo, numbers.Integral) or mo < 1
        ):
            raise ValueError(f"max_obs must be None or an int >= 1, got {mo!r}")
        nov = self.novelty
        if nov is not None:
            nov = _positive(nov, "novelty", allow_zero=True)
        self._sn = sigma_n
        self._max_obs = None if mo is None else int(mo)
        self._novelty = nov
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
        Z, W = self._check_data(Z, W)
        if self._max_obs is not None and Z.shape[0] > self._max_obs:
            raise ValueError(
                f"fit got {Z.shape[0]} observations, more than max_obs={self._max_obs}; "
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
        z_a = np.asarray(z, dtype=float)
        w_a = np.asarray(w, dtype=float)
        if z_a.ndim <= 1:
            if z_a.size != self._q:
                raise ValueError(
                    f"a single observation z must have q={self._q} components, got shape "
                    f"{z_a.shape}"
                )
            if w_a.ndim > 1 or (fitted and w_a.size != self._p):
                raise ValueError(
                    f"a single observation w must be a vector of p outputs, got shape "
                    f"{w_a.shape}"
                )
            z_a = z_a.reshape(1, self._q)
            w_a = w_a.reshape(1, -1)
        Z, W = self._check_data(z_a, w_a)
        if not fitted:
            return self.fit(Z, W)
        if W.shape[1] != self._p:
            raise ValueError(f"W must have p={self._p} columns like the data, got {W.shape}")
        changed = False
        for i in range(Z.shape[0]):
            changed |= self._add(Z[i], W[i])
        if changed and self.fit_hyperparameters:
            self._rebuild(self.Z_.copy(), self.W_.copy())
        elif changed:
            self._finish()
        return self

    # -- kept data -----------------------------------------------------------------------
    @property
    def Z_(self) -> np.ndarray:
        """Inputs of the kept observations, shape ``(N, q)`` (read-only view)."""
        v = self._Zb[: self._n]
        v.flags.writeable = False
        return v

    @property
    def W_(self) -> np.ndarray:
        """Values of the kept observations, shape ``(N, p)`` (read-only view)."""
        v = self._Wb[: self._n]
        v.flags.writeable = False
        return v

    @property
    def gpr_(self) -> GaussianProcessRegressor:
        """scikit-learn's regressor of the kept data (fitted on first access)."""
        self._check_fitted()
        if self._gpr is None:
            self._gpr = self._sklearn(optimise=False).fit(self.Z_, self.W_)
        return self._gpr

    def _sklearn(self, optimise: bool) -> GaussianProcessRegressor:
        ls = self.length_scale_ if self._q > 1 else float(self.length_scale_[0])
        if optimise:
            kernel = ConstantKernel(self.sigma_f_, (1e-6, 1e6)) * RBF(ls, (1e-3, 1e3))
            return GaussianProcessRegressor(kernel=kernel, alpha=self._sn**2, normalize_y=False)
        kernel = ConstantKernel(self.sigma_f_, "fixed") * RBF(ls, "fixed")
        return GaussianProcessRegressor(
            kernel=kernel, alpha=self._sn**2, optimizer=None, normalize_y=False
        )

    def _not_pd(self, n: int, detail: str = "") -> ValueError:
        return ValueError(
            f"the kernel matrix of {n} observations is not positive definite with "
            f"sigma_n={self._sn}{detail}; increase sigma_n or remove duplicate inputs"
        )

    def _rebuild(self, Z: np.ndarray, W: np.ndarray) -> None:
        """Factor, node posterior and envelope from scratch (after the optional
        scikit-learn hyper-parameter fit)."""
        self._gpr = None
        if self.fit_hyperparameters:
            gpr = self._sklearn(optimise=True)
            try:
                gpr.fit(Z, W)
            except (LinAlgError, np.linalg.LinAlgError) as exc:
                raise self._not_pd(Z.shape[0]) from exc
            self.sigma_f_ = float(gpr.kernel_.k1.constant_value)
            self.length_scale_ = np.broadcast_to(
                np.asarray(gpr.kernel_.k2.length_scale, dtype=float), (self._q,)
            ).copy()
            self._gpr = gpr
        sf, ls, sn2 = self.sigma_f_, self.length_scale_, self._sn**2
        n, p = W.shape
        self._setup_grid()
        try:
            L = np.linalg.cholesky(_rbf(Z, Z, sf, ls) + sn2 * np.eye(n))
        except np.linalg.LinAlgError as exc:
            raise self._not_pd(n) from exc
        V = solve_triangular(L, _rbf(Z, self._grid, sf, ls), lower=True, check_finite=False)
        C = solve_triangular(L, W, lower=True, check_finite=False)
        Linv = solve_triangular(L, np.eye(n), lower=True, check_finite=False)
        limit = None if self._max_obs is None else self._max_obs + 1
        cap = max(16, n + n // 2) if limit is None else min(limit, max(16, n + n // 2))
        self._p = p
        self._cap = 0
        self._n = 0
        self._alloc(cap)
        self._L[:n, :n] = L
        self._Vb[:n] = V
        self._Cb[:n] = C
        self._Zb[:n] = Z
        self._Wb[:n] = W
        self._D[:n] = np.einsum("ij,ij->j", Linv, Linv)  # diag((K + sn^2 I)^-1)
        self._n = n
        self._gmean = V.T @ C
        self._gvar = sf - np.einsum("ij,ij->j", V, V)
        self._finish(fresh_alpha=True)

    def _alloc(self, cap: int) -> None:
        """(Re)allocate the buffers for ``cap`` observations, keeping the first ``_n``."""
        n, g_n = self._n, self._grid.shape[0]
        old = None if self._cap == 0 else (self._L, self._Vb, self._Cb, self._Zb, self._Wb,
                                           self._D)
        self._L = np.zeros((cap, cap))
        self._Vb = np.empty((cap, g_n))
        self._Cb = np.empty((cap, self._p))
        self._Zb = np.empty((cap, self._q))
        self._Wb = np.empty((cap, self._p))
        self._D = np.empty(cap)
        if old is not None:
            self._L[:n, :n] = old[0][:n, :n]
            for new, prev in zip((self._Vb, self._Cb, self._Zb, self._Wb, self._D), old[1:]):
                new[:n] = prev[:n]
        self._cap = cap

    def _add(self, z: np.ndarray, w: np.ndarray) -> bool:
        """The data rule for one observation; returns whether the data changed."""
        self.n_seen_ += 1
        n = self._n
        sf, sn2 = self.sigma_f_, self._sn**2
        kz = _rbf(self._Zb[:n], z[None], sf, self.length_scale_)[:, 0]
        b = np.empty(n)
        _forward(self._L, n, kz, b)
        var_z = sf - float(b @ b)
        s = var_z + sn2
        if not s > 0.0 or not np.isfinite(s):
            raise self._not_pd(n + 1, f" (Schur complement {s:g} at z={z.tolist()})")
        mean_z = b @ self._Cb[:n]
        if (
            self._novelty is not None
            and np.sqrt(max(var_z, 0.0)) <= self._novelty * self._sn
            and np.all(np.abs(w - mean_z) <= self._beta * np.sqrt(s))
        ):
            self.n_skipped_ += 1
            return False
        if n + 1 > self._cap:
            limit = None if self._max_obs is None else self._max_obs + 1
            grow = max(n + 1, n + n // 2)
            self._alloc(grow if limit is None else min(limit, grow))
        a = np.empty(n)
        _backward(self._L, n, b, a)  # a = (K + sn^2 I)^-1 k(Z, z)
        d_new = self._D[:n] + a * a / s
        d_z = 1.0 / s
        full = self._max_obs is not None and n >= self._max_obs
        if full and d_z >= d_new.max():
            self.n_skipped_ += 1  # the newcomer is the most redundant: keep the data
            return False
        ell = np.sqrt(s)
        L = self._L
        L[n, :n] = b
        L[n, n] = ell
        c_z = (w - mean_z) / ell
        self._Cb[n] = c_z
        # block inverse: alpha' = [alpha - a gamma; gamma], gamma = (w - mu(z)) / s
        gamma = (w - mean_z) / s
        self._alpha = np.vstack([self._alpha - np.outer(a, gamma), gamma[None]])
        k_nodes = _rbf(z[None], self._grid, sf, self.length_scale_)[0]
        v_z = np.empty(k_nodes.shape[0])
        _vt_times(self._Vb, n, b, v_z)
        v_z = (k_nodes - v_z) / ell
        self._Vb[n] = v_z
        self._Zb[n] = z
        self._Wb[n] = w
        self._D[:n] = d_new
        self._D[n] = d_z
        self._gmean += np.outer(v_z, c_z)
        self._gvar -= v_z * v_z
        self._n = n + 1
        if full:
            self._drop(int(np.argmax(self._D[: n + 1])))
        return True

    def _drop(self, j: int) -> None:
        """Remove kept observation ``j`` (downdate of the factor and the node posterior)."""
        n = self._n
        e_j = np.zeros(n)
        e_j[j] = 1.0
        y = np.empty(n)
        _forward(self._L, n, e_j, y)
        p_j = np.empty(n)
        _backward(self._L, n, y, p_j)  # column j of P = (K + sn^2 I)^-1
        keep = np.arange(n) != j
        # block inverse: P' = P_-j,-j - p p' / P_jj, so alpha' = alpha_-j - p alpha_j / P_jj
        self._alpha = self._alpha[keep] - np.outer(p_j[keep], self._alpha[j]) / p_j[j]
        self._D[:n] -= p_j * p_j / p_j[j]
        e_v, e_c = _remove_row(self._L, n, j, self._Vb, self._Cb)
        for buf in (self._Zb, self._Wb, self._D):
            buf[j : n - 1] = buf[j + 1 : n]
        self._gvar += e_v * e_v
        self._gmean -= np.outer(e_v, e_c)
        self._n = n - 1
        self.n_dropped_ += 1

    def _finish(self, fresh_alpha: bool = False) -> None:
        """After a change of the data: ``|mu|_H`` and the envelope (and ``alpha`` from
        the factor when ``fresh_alpha`` or after ``_ALPHA_REFRESH`` incremental changes,
        so that its rounding cannot accumulate)."""
        n, p = self._n, self._p
        self._changes = 0 if fresh_alpha else self._changes + 1
        if self._changes >= _ALPHA_REFRESH:
            fresh_alpha = True
            self._changes = 0
        if fresh_alpha:
            sol = np.empty((p, n))
            _backward_rows(self._L, n, np.ascontiguousarray(self._Cb[:n].T), sol)
            self._alpha = sol.T.copy()
        c = self._Cb[:n]
        alpha = self._alpha
        # |mu|_H^2 = alpha' K alpha = W' alpha - sn^2 |alpha|^2 = |C|^2 - sn^2 |alpha|^2
        norm2 = np.einsum("ip,ip->p", c, c) - self._sn**2 * np.einsum("ip,ip->p", alpha, alpha)
        self._Lc = None
        if not self.fit_hyperparameters:
            self._gpr = None
        self.n_obs_ = int(n)
        self.revision_ = getattr(self, "revision_", 0) + 1
        self.rkhs_norm_ = np.sqrt(np.maximum(norm2, 0.0))
        self._build_envelope(self._gmean, np.sqrt(np.maximum(self._gvar, 0.0))[:, None])

    # -- posterior from the factor -------------------------------------------------------
    def _posterior(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean and sd ``(M, p)`` at ``z (M, q)`` from the Cholesky factor (chunked)."""
        n = self._n
        m = z.shape[0]
        p = self._p
        mean = np.empty((m, p))
        sd = np.empty((m, p))
        step = max(1, _CHUNK // max(1, n))
        for s in range(0, m, step):
            ks = _rbf(z[s : s + step], self._Zb[:n], self.sigma_f_, self.length_scale_)
            mean[s : s + step] = ks @ self._alpha
            if ks.shape[0] <= _SMALL_BATCH:
                v = np.empty_like(ks)
                _forward_rows(self._L, n, ks, v)
                ss = np.einsum("ij,ij->i", v, v)
            else:
                if self._Lc is None:
                    self._Lc = np.ascontiguousarray(self._L[:n, :n])
                v = solve_triangular(self._Lc, ks.T, lower=True, check_finite=False)
                ss = np.einsum("ij,ij->j", v, v)
            sd[s : s + step] = np.sqrt(np.maximum(self.sigma_f_ - ss, 0.0))[:, None]
        return mean, sd

    def _grid_axes(self, nodes: np.ndarray) -> list[np.ndarray]:
        return [np.linspace(self._dlo[a], self._dhi[a], nodes[a]) for a in range(self._q)]

    def _setup_grid(self) -> None:
        """Grid nodes, table strides and look-up tables (fixed between fits)."""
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
        """Node values of ``h-``, ``h+``, their sparse tables and the margin (steps 4-5)."""
        self._hlo = mean - self._beta * sd
        self._hhi = mean + self._beta * sd
        self._tables = None  # the sparse tables, built at the first query that needs them
        u = _RHO_SLACK * (self._dhi - self._dlo) / self._cells / self.length_scale_
        second = np.sqrt(3.0 * self.sigma_f_) / 8.0 * float(np.sum(u * u))
        first = float(kernel_metric(np.linalg.norm(u), self.sigma_f_))
        self.interpolation_error_ = min(second, first)
        lip = self.rkhs_norm_ + self._beta
        self.fallback_ = lip * np.sqrt(self.sigma_f_)
        self.margin_ = lip * self.interpolation_error_ + _NUM_SLACK * (
            self.fallback_ + np.sqrt(self.sigma_f_)
        )
        self.covering_radius_ = 0.5 * float(np.linalg.norm(u))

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
        out = a.shape[:-1] + (self._p,)
        if flat.shape[0] == 0:
            return np.empty(out), np.empty(out)
        mean, sd = self._posterior(np.ascontiguousarray(flat))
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
        out = lo.shape[:-1] + (self._p,)
        lo2 = lo.reshape(-1, self._q)
        hi2 = hi.reshape(-1, self._q)
        if mode == "certified":
            wl, wh = self._certified(lo2, hi2)
        else:
            wl, wh = self._reference(lo2, hi2)
        return wl.reshape(out), wh.reshape(out)

    @property
    def _tmin(self) -> np.ndarray:
        """Sparse min table of the node values of ``h-``, flattened to ``(-1, p)``."""
        return self._sparse_tables()[0]

    @property
    def _tmax(self) -> np.ndarray:
        """Sparse max table of the node values of ``h+``, flattened to ``(-1, p)``."""
        return self._sparse_tables()[1]

    def _sparse_tables(self) -> tuple[np.ndarray, np.ndarray]:
        if self._tables is None:
            shape = self.grid_shape_ + (self._p,)
            self._tables = (
                _sparse_table(self._hlo.reshape(shape), np.minimum).reshape(-1, self._p),
                _sparse_table(self._hhi.reshape(shape), np.maximum).reshape(-1, self._p),
            )
        return self._tables

    def _certified(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Interpolant extremes minus/plus the margin (steps 5 and 6); ``(B, q)`` -> ``(B, p)``."""
        tmin, tmax = self._sparse_tables()
        pad = 2 - self._q  # 1-D runs as 2-D with a dummy axis of a single node
        lev = np.concatenate([self._lev_stride, np.zeros(pad, np.intp)]).astype(np.int64)
        pos = np.concatenate([self._pos_stride, np.zeros(pad, np.intp)]).astype(np.int64)
        cells = np.concatenate([self._cells, np.zeros(pad, np.intp)]).astype(np.int64)
        fill = np.zeros(pad)
        wl = np.empty((lo.shape[0], self._p))
        wh = np.empty_like(wl)
        _query(tmin, tmax, lev, pos, self._lg.astype(np.int64),
               self._pow2m1.astype(np.int64), cells, np.concatenate([self._dlo, fill]),
               np.concatenate([self._dhi, fill]), np.concatenate([self._inv_h, fill]),
               np.ascontiguousarray(lo), np.ascontiguousarray(hi), self.margin_,
               self.fallback_, _END_TOL, wl, wh)
        return wl, wh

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
        q = self._q
        lo = np.asarray(lo, dtype=float).reshape(-1)
        hi = np.asarray(hi, dtype=float).reshape(-1)
        cells = np.asarray(cells)
        if cells.ndim > 1 or not np.issubdtype(cells.dtype, np.integer):
            return None
        cells = np.broadcast_to(cells, (q,)).astype(np.intp)
        if lo.shape != (q,) or hi.shape != (q,) or np.any(cells < 1):
            return None
        if not (np.array_equal(lo, self._dlo) and np.array_equal(hi, self._dhi)):
            return None
        if np.any(cells % self._cells):
            return None
        shape = self.grid_shape_ + (self._p,)
        vals = [self._hlo.reshape(shape), self._hhi.reshape(shape)]
        for a in range(q):  # interpolate along each axis in turn (tensor product)
            r = int(cells[a] // self._cells[a])
            if r == 1:
                continue
            m = np.arange(cells[a] + 1)
            i = np.minimum(m // r, self._cells[a] - 1)
            f = ((m - i * r) / r).reshape((-1,) + (1,) * (q - a))
            vals = [np.take(v, i, axis=a) * (1.0 - f) + np.take(v, i + 1, axis=a) * f
                    for v in vals]
        out = []
        for v, fn in zip(vals, (np.minimum, np.maximum)):
            res = None
            for choice in itertools.product((0, 1), repeat=q):
                sl = tuple(slice(1, None) if c else slice(None, -1) for c in choice)
                res = v[sl].copy() if res is None else fn(res, v[sl], out=res)
            out.append(res)
        return out[0] - self.margin_, out[1] + self.margin_

    def _reference(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The reference's grid sampling, vectorised; ``(B, q)`` -> ``(B, p)``."""
        b = lo.shape[0]
        p = self._p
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
            Grid points per axis. By default the envelope's nodes (every ``s``-th node per
            axis for about 200 points in 1-D and at least 30 per axis in 2-D), whose
            posterior is kept up to date anyway: ``O(G)`` instead of ``O(N^2 G)``.

        Returns
        -------
        GPSnapshot
            With ``truth=None`` (the loop fills it in when the truth is known).
        """
        self._check_fitted()
        if grid_cells is None:
            want = _DEFAULT_SNAPSHOT.get(self._q, 20)
            step = np.maximum(1, self._cells // want)
            nodes = self._cells // step + 1
            if np.all(self._cells % step == 0) and np.all(nodes >= want // 2):
                sl = tuple(slice(None, None, int(s)) for s in step)
                g_shape = self.grid_shape_
                grid = self._grid.reshape(g_shape + (self._q,))[sl].reshape(-1, self._q)
                mean = self._gmean.reshape(g_shape + (self._p,))[sl].reshape(-1, self._p)
                sd = np.sqrt(np.maximum(self._gvar, 0.0)).reshape(g_shape)[sl].reshape(-1, 1)
                return GPSnapshot(
                    grid=grid.copy(),
                    grid_shape=tuple(int(n) for n in nodes),
                    mean=mean.copy(),
                    sd=np.repeat(sd, self._p, axis=1),
                    beta=self._beta,
                    truth=None,
                    z_obs=self.Z_.copy(),
                    w_obs=self.W_.copy(),
                )
            grid_cells = want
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
