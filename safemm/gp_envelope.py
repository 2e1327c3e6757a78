"""The certified envelope of the GP band: grid, node band, margin, sparse tables, box bounds.

With the GP posterior mean ``mu`` and standard deviation ``sd``, the band is
``h-(z) = mu(z) - beta sd(z)``, ``h+(z) = mu(z) + beta sd(z)``. :class:`NodeGrid` is the
grid of nodes over the domain, :class:`Envelope` holds the band's values at the nodes (the
posterior there comes from :class:`safemm.gp_factor.CholeskyFactor`), the interpolation
margin and the fallback, the range-min (range-max) sparse tables over the nodes, and
answers certified box bounds (:meth:`Envelope.certified`, the ``"certified"`` mode of
:meth:`safemm.gp.GPLearner.box_bounds`) and cell tables (:meth:`Envelope.cell_bounds`).
``margin_`` and ``fallback_`` below are the attributes of :class:`safemm.gp.GPLearner`
(:attr:`Envelope.margin`, :attr:`Envelope.fallback`).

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
   (:meth:`Envelope.cell_bounds`).
6. Outside the domain, ``|mu(z)| = |<mu, phi(z)>_H| <= |mu|_H sqrt(sigma_f)`` and
   ``0 <= sd(z) <= sqrt(sigma_f)``, so ``-fallback_ <= h- <= h+ <= fallback_``. A box
   reaching outside the domain (infinite corners included) gets the min (max) of its
   in-domain bound and this fallback, which is sound for the whole box.

A tiny rounding slack is added to the margin (``1e-9`` relative to the fallback and
``1e-9`` relative on the cell size).
"""

from __future__ import annotations

import itertools
import math
from typing import Any

import numpy as np
from numba import njit

from safemm.tables import sparse_table as _sparse_table

__all__ = ["Envelope", "NodeGrid", "kernel_metric"]

_RHO_SLACK = 1.0 + 1e-9
"""Relative inflation of the cell size in the interpolation margin: absorbs rounding in
node positions."""

_NUM_SLACK = 1e-9
"""Absolute slack, in units of ``(|mu|_H + beta) sqrt(sigma_f)``, added to every certified
margin: absorbs rounding in the tabulated posterior (the posterior sd near a data point is
the square root of a small difference) and in the interpolation weights."""

_END_TOL = 1e-11
"""Cells within which a grid node counts as a box end in a certified query (absorbs
rounding in the box corners' grid coordinates): the end's interpolated value differs from
that node's by at most ``2 _END_TOL fallback_``, far inside the rounding slack."""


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


@njit(cache=True, inline="always")
def _box_ends(lo, hi, b, dlo, dhi, inv_h, cells, end_tol, t, ii, ff, nin):  # pragma: no cover
    """Grid coordinates of the ends of box ``b``, per axis: ``t[end, axis]``, the cell
    ``ii`` and the fraction ``ff`` in it of each end, and ``nin[axis]`` the first and last
    node strictly inside. Returns whether the box reaches outside the domain."""
    q = lo.shape[1]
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
    return out


@njit(cache=True)
def _query(tmin, tmax, lev, pos, lg, pow2m1, cells, dlo, dhi, inv_h, lo, hi, margin,
           fallback, end_tol, wl, wh):  # pragma: no cover - compiled
    """Certified box bounds (steps 5 and 6 of the module docstring), one box at a time.

    1-D inputs come as 2-D with a dummy second axis of one cell (``cells[1] = 0``: a
    single node). Node values are level 0 of the tables. Per box: the interpolant at the
    four corners, on the two pairs of edges (weighted sums of node-row minima) and the
    block of nodes strictly inside.
    """
    nb, p = wl.shape
    t = np.empty((2, 2))  # [end, axis]
    ii = np.zeros((2, 2), np.int64)
    ff = np.zeros((2, 2))
    nin = np.zeros((2, 2), np.int64)  # [axis, lo/hi] nodes strictly inside
    for b in range(nb):
        out = _box_ends(lo, hi, b, dlo, dhi, inv_h, cells, end_tol, t, ii, ff, nin)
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


class NodeGrid:
    """The envelope's grid: ``cells + 1`` nodes per axis over ``[dlo, dhi]`` (fixed
    between fits), with the table strides and look-up tables of the compiled query.

    Parameters
    ----------
    dlo, dhi : ndarray, shape (q,)
        Corners of the domain (checked by the caller).
    cells : ndarray of int, shape (q,)
        Grid cells per axis.
    """

    def __init__(self, dlo: np.ndarray, dhi: np.ndarray, cells: np.ndarray) -> None:
        self.dlo = dlo
        self.dhi = dhi
        self.cells = cells
        self.q = dlo.shape[0]
        nodes = cells + 1
        axes = self.axes(nodes)
        self.points = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, self.q)
        """The nodes, shape ``(G, q)``, row-major (first axis slowest)."""
        levels = tuple(int(np.floor(np.log2(n))) + 1 for n in nodes)
        dims = levels + tuple(int(n) for n in nodes)
        strides = np.cumprod((1,) + dims[::-1])[:-1][::-1]
        self.lev_stride = strides[: self.q].astype(np.intp)
        self.pos_stride = strides[self.q :].astype(np.intp)
        lengths = np.arange(1, int(nodes.max()) + 1)
        # lg[d] = floor(log2(d + 1)): the level for a range of d + 1 nodes
        self.lg = np.floor(np.log2(lengths)).astype(np.intp)
        self.pow2m1 = (1 << np.arange(int(self.lg[-1]) + 1, dtype=np.intp)) - 1
        cell = (self.dhi - self.dlo) / self.cells
        self.inv_h = 1.0 / cell
        self.shape = tuple(int(n) for n in nodes)
        """Nodes per axis."""

    def axes(self, nodes: np.ndarray) -> list[np.ndarray]:
        """``nodes[a]`` equally spaced points over the domain on each axis ``a``."""
        return [np.linspace(self.dlo[a], self.dhi[a], nodes[a]) for a in range(self.q)]


class Envelope:
    """The band ``h-``, ``h+`` at the grid nodes and the certified bounds built on it.

    Steps 4 to 6 of the module docstring: the margin and the fallback at construction,
    the sparse tables at the first query that needs them.

    Parameters
    ----------
    grid : NodeGrid
    mean, sd : ndarray, shapes (G, p) and (G, 1)
        Posterior mean and standard deviation at the nodes.
    beta : float
        Band half-width in posterior standard deviations.
    rkhs_norm : ndarray, shape (p,)
        ``|mu|_H`` of each output's posterior mean.
    sigma_f : float
        Kernel signal variance.
    length_scale : ndarray, shape (q,)
        RBF length scales.
    """

    def __init__(self, grid: NodeGrid, mean: np.ndarray, sd: np.ndarray, beta: float,
                 rkhs_norm: np.ndarray, sigma_f: float, length_scale: np.ndarray) -> None:
        self.grid = grid
        self.p = mean.shape[1]
        self.hlo = mean - beta * sd
        """Node values of ``h-``, shape ``(G, p)``."""
        self.hhi = mean + beta * sd
        """Node values of ``h+``, shape ``(G, p)``."""
        self._tables: tuple[np.ndarray, np.ndarray] | None = None
        u = _RHO_SLACK * (grid.dhi - grid.dlo) / grid.cells / length_scale
        second = np.sqrt(3.0 * sigma_f) / 8.0 * float(np.sum(u * u))
        first = float(kernel_metric(np.linalg.norm(u), sigma_f))
        self.interpolation_error = min(second, first)
        """``E``, the bound on ``|phi(z) - I phi(z)|_H`` over the cells (step 4)."""
        lip = rkhs_norm + beta
        self.fallback = lip * np.sqrt(sigma_f)
        """``(|mu|_H + beta) sqrt(sigma_f)``, bounds ``|h-|`` and ``|h+|`` (step 6)."""
        self.margin = lip * self.interpolation_error + _NUM_SLACK * (
            self.fallback + np.sqrt(sigma_f)
        )
        """``(|mu|_H + beta) E`` plus rounding slack (steps 3 and 4)."""
        self.covering_radius = 0.5 * float(np.linalg.norm(u))
        """Half the cell diagonal in length-scale units."""

    @property
    def tmin(self) -> np.ndarray:
        """Sparse min table of the node values of ``h-``, flattened to ``(-1, p)``."""
        return self.sparse_tables()[0]

    @property
    def tmax(self) -> np.ndarray:
        """Sparse max table of the node values of ``h+``, flattened to ``(-1, p)``."""
        return self.sparse_tables()[1]

    def sparse_tables(self) -> tuple[np.ndarray, np.ndarray]:
        """``(tmin, tmax)``, built at the first call after a change of the data."""
        if self._tables is None:
            shape = self.grid.shape + (self.p,)
            self._tables = (
                _sparse_table(self.hlo.reshape(shape), np.minimum).reshape(-1, self.p),
                _sparse_table(self.hhi.reshape(shape), np.maximum).reshape(-1, self.p),
            )
        return self._tables

    def certified(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Interpolant extremes minus/plus the margin (steps 5 and 6); ``(B, q)`` -> ``(B, p)``."""
        g = self.grid
        tmin, tmax = self.sparse_tables()
        pad = 2 - g.q  # 1-D runs as 2-D with a dummy axis of a single node
        lev = np.concatenate([g.lev_stride, np.zeros(pad, np.intp)]).astype(np.int64)
        pos = np.concatenate([g.pos_stride, np.zeros(pad, np.intp)]).astype(np.int64)
        cells = np.concatenate([g.cells, np.zeros(pad, np.intp)]).astype(np.int64)
        fill = np.zeros(pad)
        wl = np.empty((lo.shape[0], self.p))
        wh = np.empty_like(wl)
        _query(tmin, tmax, lev, pos, g.lg.astype(np.int64),
               g.pow2m1.astype(np.int64), cells, np.concatenate([g.dlo, fill]),
               np.concatenate([g.dhi, fill]), np.concatenate([g.inv_h, fill]),
               np.ascontiguousarray(lo), np.ascontiguousarray(hi), self.margin,
               self.fallback, _END_TOL, wl, wh)
        return wl, wh

    def cell_bounds(
        self, lo: Any, hi: Any, cells: Any
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """Certified bounds of every cell of a uniform grid over ``[lo, hi]`` with
        ``cells`` per axis, or None when that grid does not refine the envelope's (see
        :meth:`safemm.gp.GPLearner.cell_bounds`)."""
        g = self.grid
        q = g.q
        lo = np.asarray(lo, dtype=float).reshape(-1)
        hi = np.asarray(hi, dtype=float).reshape(-1)
        cells = np.asarray(cells)
        if cells.ndim > 1 or not np.issubdtype(cells.dtype, np.integer):
            return None
        cells = np.broadcast_to(cells, (q,)).astype(np.intp)
        if lo.shape != (q,) or hi.shape != (q,) or np.any(cells < 1):
            return None
        if not (np.array_equal(lo, g.dlo) and np.array_equal(hi, g.dhi)):
            return None
        if np.any(cells % g.cells):
            return None
        shape = g.shape + (self.p,)
        vals = [self.hlo.reshape(shape), self.hhi.reshape(shape)]
        for a in range(q):  # interpolate along each axis in turn (tensor product)
            r = int(cells[a] // g.cells[a])
            if r == 1:
                continue
            m = np.arange(cells[a] + 1)
            i = np.minimum(m // r, g.cells[a] - 1)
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
        return out[0] - self.margin, out[1] + self.margin
