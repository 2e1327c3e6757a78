"""Cell tables of a disturbance bound: O(1) box queries for the compiled rollout.

:class:`TabulatedBound` takes any sound :class:`~safemm.reach.DisturbanceBound` (the GP's
certified box bound), evaluates it once on every cell of a uniform grid over a domain of
the GP inputs, and stores range-minimum / range-maximum sparse tables of those cell
bounds. A box query returns the minimum (maximum) of the cell bounds over the cells that
cover the box. It is sound whenever the cell bounds are: every point of the box lies in
one of those cells, and each cell's bound holds over the whole cell. Boxes that are not
inside the domain get the underlying bound's global value (its bound over ``[-inf, inf]``).

The tables are rebuilt after every GP update: a bound that offers ``cell_bounds(lo, hi,
cells)`` (the GP learner does) returns every cell's bound at once, otherwise one
vectorised ``box_bounds`` call covers all cells. The 2-D sparse tables are built by a
compiled kernel into buffers recycled from earlier tables that nothing references any
more (see :func:`_table_buffer`), which halves the rebuild's memory traffic.
"""

from __future__ import annotations

import sys
import threading
from dataclasses import dataclass

import numpy as np
from numba import njit

from safemm.box import Box

__all__ = ["TabulatedBound", "sparse_table"]


def sparse_table(values: np.ndarray, fn: np.ufunc) -> np.ndarray:
    """q-dimensional sparse table of ``values (G_1, ..., G_q, p)`` under ``fn``.

    Returns shape ``(L_1, ..., L_q, G_1, ..., G_q, p)`` with ``L_a = floor(log2 G_a) + 1``:
    entry ``[k_1..k_q, i_1..i_q]`` is ``fn`` over the block ``i_a <= j_a < i_a + 2^k_a``
    (valid where ``i_a + 2^k_a <= G_a``; other entries hold harmless partial reductions
    that queries never read). Level ``k`` along an axis combines two blocks of level
    ``k - 1``, axis by axis, in place.
    """
    q = values.ndim - 1
    g = values.shape[:q]
    levels = tuple(int(np.floor(np.log2(n))) + 1 for n in g)
    out = np.empty(levels + values.shape)
    out[(0,) * q] = values
    for a in range(q):
        n = g[a]
        ax = 2 * a  # data axis a in a view that keeps the level axes before a
        for k in range(1, levels[a]):
            s = 1 << (k - 1)
            prev = out[tuple(slice(None) if b < a else (k - 1 if b == a else 0) for b in range(q))]
            cur = out[tuple(slice(None) if b < a else (k if b == a else 0) for b in range(q))]
            head = [slice(None)] * prev.ndim
            tail = [slice(None)] * prev.ndim
            rest = [slice(None)] * prev.ndim
            head[ax] = slice(0, n - s)
            tail[ax] = slice(s, n)
            rest[ax] = slice(n - s, n)
            fn(prev[tuple(head)], prev[tuple(tail)], out=cur[tuple(head)])
            cur[tuple(rest)] = prev[tuple(rest)]
    return out


@njit(cache=True)
def _sparse_tables_2d(vlo, vhi, tmin, tmax):  # pragma: no cover - compiled
    """:func:`sparse_table` of ``vlo`` under min into ``tmin`` and of ``vhi`` under max
    into ``tmax`` (2-D, the same entries, partial ones included), on contiguous rows."""
    gx, gy, p = vlo.shape
    lx, ly = tmin.shape[0], tmin.shape[1]
    r = gy * p
    a_min = tmin.reshape(lx, ly, gx, r)
    a_max = tmax.reshape(lx, ly, gx, r)
    src_lo = vlo.reshape(gx, r)
    src_hi = vhi.reshape(gx, r)
    for i in range(gx):
        a_min[0, 0, i, :] = src_lo[i]
        a_max[0, 0, i, :] = src_hi[i]
    for kx in range(1, lx):
        s = 1 << (kx - 1)
        for i in range(gx):
            i2 = i + s if i + s < gx else i
            pm = a_min[kx - 1, 0, i]
            qm = a_min[kx - 1, 0, i2]
            om = a_min[kx, 0, i]
            px = a_max[kx - 1, 0, i]
            qx = a_max[kx - 1, 0, i2]
            ox = a_max[kx, 0, i]
            for t in range(r):
                om[t] = min(pm[t], qm[t])
                ox[t] = max(px[t], qx[t])
    for kx in range(lx):
        for ky in range(1, ly):
            sp = (1 << (ky - 1)) * p
            for i in range(gx):
                pm = a_min[kx, ky - 1, i]
                om = a_min[kx, ky, i]
                px = a_max[kx, ky - 1, i]
                ox = a_max[kx, ky, i]
                for t in range(r - sp):
                    om[t] = min(pm[t], pm[t + sp])
                    ox[t] = max(px[t], px[t + sp])
                for t in range(r - sp, r):
                    om[t] = pm[t]
                    ox[t] = px[t]


_POOL: dict[tuple[int, ...], list[np.ndarray]] = {}
_POOL_SLOTS = 4
_POOL_LOCK = threading.Lock()
_FREE_REFS = 3
"""References to a pooled array that nobody else holds: the pool's list, the loop
variable and ``sys.getrefcount``'s argument."""


def _table_buffer(shape: tuple[int, ...]) -> np.ndarray:
    """An uninitialised float array of ``shape``, recycled when possible.

    Up to ``_POOL_SLOTS`` arrays per shape are remembered; one is handed out again only
    when its reference count shows that only the pool holds it (no table, view or other
    name refers to it any more), so a live table is never overwritten. A fresh array
    costs the kernel's zeroing of new pages on top of the writes.
    """
    with _POOL_LOCK:
        slots = _POOL.setdefault(shape, [])
        for arr in slots:
            if sys.getrefcount(arr) <= _FREE_REFS:
                return arr
        arr = np.empty(shape)
        if len(slots) < _POOL_SLOTS:
            slots.append(arr)
        return arr


def _tables(wlo: np.ndarray, whi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sparse min table of ``wlo`` and max table of ``whi`` (as :func:`sparse_table`)."""
    if wlo.ndim != 3:
        return sparse_table(wlo, np.minimum), sparse_table(whi, np.maximum)
    levels = tuple(int(np.floor(np.log2(n))) + 1 for n in wlo.shape[:2])
    shape = levels + wlo.shape
    tmin = _table_buffer(shape)
    tmax = _table_buffer(shape)
    _sparse_tables_2d(np.ascontiguousarray(wlo), np.ascontiguousarray(whi), tmin, tmax)
    return tmin, tmax


@dataclass(frozen=True, eq=False)
class TabulatedBound:
    """Range tables of a disturbance bound over a uniform cell grid (1-D or 2-D inputs).

    Build with :meth:`from_bound`. Satisfies the ``DisturbanceBound`` protocol.
    """

    origin: np.ndarray
    """Lower corner of the domain, shape ``(q,)``."""
    top: np.ndarray
    """Upper corner of the domain, shape ``(q,)``."""
    cell: np.ndarray
    """Cell size per axis, shape ``(q,)``."""
    cells: np.ndarray
    """Number of cells per axis (int), shape ``(q,)``."""
    tmin: np.ndarray
    """Sparse min table: 1-D ``(L, G, p)``; 2-D ``(Lx, Ly, Gx, Gy, p)``."""
    tmax: np.ndarray
    """Sparse max table, same shape."""
    fallback_lo: np.ndarray
    """Global lower bound used outside the domain, shape ``(p,)``."""
    fallback_hi: np.ndarray
    """Global upper bound, shape ``(p,)``."""

    @classmethod
    def from_bound(cls, bound, domain: Box, cells) -> TabulatedBound:
        """Tabulate ``bound`` on ``cells`` cells per axis over ``domain``.

        Parameters
        ----------
        bound : DisturbanceBound
            Anything with ``box_bounds(lo, hi)``; if it also has ``cell_bounds(lo, hi,
            cells)`` returning the bounds of all cells of the grid (or None when it cannot
            serve that grid), that is used instead of a box query per cell.
        domain : Box
            Bounded 1-D or 2-D domain of the bound's inputs.
        cells : int or sequence of int
            Cells per axis, in [1, 65535].

        Returns
        -------
        TabulatedBound
        """
        q = domain.dim
        if q not in (1, 2):
            raise ValueError(f"tables support 1-D or 2-D inputs, got a {q}-D domain")
        if not np.all(np.isfinite(domain.stacked())) or np.any(domain.width <= 0):
            raise ValueError(f"the tabulated domain must be bounded with positive width: {domain}")
        cells = np.broadcast_to(np.asarray(cells, dtype=int), (q,)).copy()
        if np.any(cells < 1) or np.any(cells >= 1 << 16):
            raise ValueError(f"cells must be in [1, 65535] per axis, got {cells.tolist()}")
        cell = domain.width / cells
        fast = getattr(bound, "cell_bounds", None)
        res = fast(domain.lo, domain.hi, cells) if callable(fast) else None
        if res is None:
            axes = [domain.lo[i] + cell[i] * np.arange(cells[i] + 1) for i in range(q)]
            if q == 1:
                lo = axes[0][:-1, None]
                hi = axes[0][1:, None]
            else:
                gx, gy = np.meshgrid(axes[0], axes[1], indexing="ij")
                lo = np.stack([gx[:-1, :-1], gy[:-1, :-1]], axis=-1)
                hi = np.stack([gx[1:, 1:], gy[1:, 1:]], axis=-1)
            wlo, whi = bound.box_bounds(lo, hi)
        else:
            wlo, whi = res
        glo, ghi = bound.box_bounds(np.full(q, -np.inf), np.full(q, np.inf))
        wlo, whi = np.asarray(wlo, float), np.asarray(whi, float)
        # 1-D: (L, G, p); 2-D: (Lx, Ly, Gx, Gy, p)
        tmin, tmax = _tables(wlo, whi)
        return cls(
            domain.lo.copy(),
            domain.hi.copy(),
            cell,
            cells,
            np.ascontiguousarray(tmin),
            np.ascontiguousarray(tmax),
            np.asarray(glo, float).reshape(-1),
            np.asarray(ghi, float).reshape(-1),
        )

    @property
    def q(self) -> int:
        """Input dimension."""
        return int(self.origin.shape[0])

    def _index(self, lo, hi):
        # Cell indices covering [lo, hi]; the 1e-9 cell nudges make rounding conservative.
        # Unbounded boxes (+-inf or near-max floats) overflow to +-inf here, which the
        # clipping below takes to the first or last cell: expected, not worth a warning.
        with np.errstate(over="ignore"):
            f_lo = (lo - self.origin) / self.cell - 1e-9
            f_hi = (hi - self.origin) / self.cell + 1e-9
        inside = np.all((lo >= self.origin) & (hi <= self.top), axis=-1)
        i0 = np.clip(np.floor(np.nan_to_num(f_lo)), 0, self.cells - 1).astype(int)
        i1 = np.clip(np.floor(np.nan_to_num(f_hi)), 0, self.cells - 1).astype(int)
        i1 = np.maximum(i0, i1)
        k = np.floor(np.log2(i1 - i0 + 1)).astype(int)
        return i0, i1, k, inside

    def box_bounds(self, lo, hi):
        """Bounds over boxes ``[lo, hi]`` of shape ``(..., q)`` -> ``(..., p)`` each."""
        lo = np.asarray(lo, float)
        hi = np.asarray(hi, float)
        if lo.shape != hi.shape or lo.shape[-1] != self.q:
            raise ValueError(f"boxes must have shape (..., {self.q}), got {lo.shape} and {hi.shape}")
        bad = np.isnan(lo) | np.isnan(hi) | (lo > hi)
        if bad.any():
            i = tuple(np.argwhere(bad)[0])
            raise ValueError(f"invalid box at {i}: lo={lo[i]!r}, hi={hi[i]!r}")
        i0, i1, k, inside = self._index(lo, hi)
        if self.q == 1:
            a, b, kk = i0[..., 0], i1[..., 0], k[..., 0]
            j = b - (1 << kk) + 1
            wlo = np.minimum(self.tmin[kk, a], self.tmin[kk, j])
            whi = np.maximum(self.tmax[kk, a], self.tmax[kk, j])
        else:
            ax, ay = i0[..., 0], i0[..., 1]
            kx, ky = k[..., 0], k[..., 1]
            bx = i1[..., 0] - (1 << kx) + 1
            by = i1[..., 1] - (1 << ky) + 1
            t, s = self.tmin, self.tmax
            wlo = np.minimum(
                np.minimum(t[kx, ky, ax, ay], t[kx, ky, bx, ay]),
                np.minimum(t[kx, ky, ax, by], t[kx, ky, bx, by]),
            )
            whi = np.maximum(
                np.maximum(s[kx, ky, ax, ay], s[kx, ky, bx, ay]),
                np.maximum(s[kx, ky, ax, by], s[kx, ky, bx, by]),
            )
        wlo = np.where(inside[..., None], wlo, self.fallback_lo)
        whi = np.where(inside[..., None], whi, self.fallback_hi)
        return wlo, whi
