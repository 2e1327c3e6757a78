"""Distance to the goal around the obstacles: the ``geodesic`` distance of eq. (22).

The explore cost of eq. (22) pulls the plan's boxes towards the goal by the distance
``|C_d - C_goal|`` of their centres. In a straight line, a wall between the vehicle and
the goal is a local minimum of that distance: the car of ``tests/scenarios/car_staggered``
started at ``Y = 2.5`` explored 100 steps in front of a block, certified on every step,
and never reached the goal. :class:`GeodesicDistance` replaces the straight line by the
length of the shortest path to the goal that goes around the unsafe boxes, on the plane
(or line) of the cost's ``explore_dims``, so that the cost decreases along a way around.

It is a cost, not a constraint: it decides which of the certified plans the planner
prefers, never what is certified (the unsafe boxes stay constraints of every plan).
"""

from __future__ import annotations

import numpy as np

from safemm.box import Box

__all__ = ["GeodesicDistance"]

MAX_CELLS = 160_000
"""Most grid cells of a distance field (the field is built once per planner)."""


class GeodesicDistance:
    """Shortest-path distance to a goal box around obstacle boxes, on a grid.

    The plane spanned by ``dims`` is cut into square cells over ``extent`` (padded by a
    tenth of its size on every side). A cell is blocked when its centre lies within half
    a cell diagonal of an obstacle, so that no step between two free neighbours crosses
    an obstacle. Distances between neighbouring free cells (8 neighbours) are their
    centres' distance, and Dijkstra's algorithm from the cells whose centres lie in the
    goal gives every free cell its path length to the goal (0 inside it). Blocked cells
    get the value of their nearest free cell plus the distance to it, and cells
    no path reaches get the largest path length plus their straight-line distance to the
    goal, so that the field is finite everywhere. Queries interpolate bilinearly between
    cell centres; points outside the grid add their distance to it.

    The path lengths overestimate the true (continuous) shortest path by at most the
    8-neighbour grid's metric error (8.2 %) plus the blocked margin around each obstacle
    and a cell; where no obstacle is in the way that path is the straight line to the
    goal (``tests/test_distance.py`` checks both).

    Parameters
    ----------
    goal : Box
        The goal, full state dimension; its components ``dims`` are used.
    obstacles : sequence of Box
        Boxes, full state dimension. Those whose finite (constrained) components all lie
        in ``dims`` are walls of the plane; the others constrain other states as well
        (e.g. a speed) and do not block the plane.
    dims : sequence of int
        One or two state indices.
    extent : Box
        Region of the plane the grid covers, dimension ``len(dims)`` (a point outside it
        is projected onto the padded grid).
    cells : int
        Cells along the longest side of the padded extent.
    """

    def __init__(self, goal: Box, obstacles, dims, extent: Box, *, cells: int = 200) -> None:
        from scipy.ndimage import distance_transform_edt
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import dijkstra

        self.dims = tuple(int(d) for d in dims)
        q = len(self.dims)
        if q not in (1, 2):
            raise ValueError(f"a geodesic distance needs one or two dims, got {list(self.dims)}")
        n = goal.dim
        if any(d < 0 or d >= n for d in self.dims) or len(set(self.dims)) != q:
            raise ValueError(f"dims {list(self.dims)} are not distinct state indices (n = {n})")
        if extent.dim != q:
            raise ValueError(f"extent has {extent.dim} components, dims has {q}")
        if not np.all(np.isfinite(extent.lo) & np.isfinite(extent.hi)) or np.any(
            extent.hi <= extent.lo
        ):
            raise ValueError(
                f"extent must be a finite box of positive width, got [{extent.lo.tolist()}, "
                f"{extent.hi.tolist()}]"
            )
        if int(cells) < 2:
            raise ValueError(f"cells must be at least 2, got {cells!r}")
        size = extent.hi - extent.lo
        lo = extent.lo - 0.1 * np.max(size)
        hi = extent.hi + 0.1 * np.max(size)
        cell = float(np.max(hi - lo)) / int(cells)
        shape = np.maximum(np.ceil((hi - lo) / cell).astype(int), 1)
        if q == 2 and int(np.prod(shape)) > MAX_CELLS:
            cell *= float(np.sqrt(np.prod(shape) / MAX_CELLS))
            shape = np.maximum(np.ceil((hi - lo) / cell).astype(int), 1)
        if q == 1:
            shape = np.array([shape[0], 1])
        self.cell = cell
        self.origin = lo + 0.5 * cell  # centre of cell (0, 0)
        self.shape = tuple(int(s) for s in shape)
        axes = [self.origin[k] + cell * np.arange(self.shape[k]) for k in range(q)]
        if q == 1:
            axes.append(np.zeros(1))
        cx, cy = np.meshgrid(axes[0], axes[1], indexing="ij")
        centres = np.stack([cx, cy], -1)[..., :q]

        glo, ghi = goal.lo[list(self.dims)], goal.hi[list(self.dims)]
        self._glo, self._ghi = glo, ghi
        pad = 0.5 * cell * np.sqrt(q)
        blocked = np.zeros(self.shape, bool)
        self.walls: list[tuple[np.ndarray, np.ndarray]] = []
        others = [d for d in range(n) if d not in self.dims]
        for b in obstacles:
            if b.dim != n:
                raise ValueError(f"obstacle box has {b.dim} components, the goal has {n}")
            if others and not np.all(np.isinf(b.lo[others]) & np.isinf(b.hi[others])):
                continue
            blo, bhi = b.lo[list(self.dims)], b.hi[list(self.dims)]
            self.walls.append((blo, bhi))
            blocked |= np.all((centres >= blo - pad) & (centres <= bhi + pad), axis=-1)
        in_goal = np.all((centres >= glo) & (centres <= ghi), axis=-1)
        sources = np.flatnonzero((in_goal & ~blocked).ravel())
        if len(sources) == 0:
            raise ValueError(
                "the goal has no free grid cell on the plane of dims "
                f"{list(self.dims)} (it lies inside an unsafe box, or is thinner than a "
                f"cell of {cell:g})"
            )

        # 8-neighbour graph of the grid (4 in 1-D and 2-D axis moves, plus diagonals)
        nx, ny = self.shape
        idx = np.arange(nx * ny).reshape(nx, ny)
        rows, cols, wts = [], [], []
        for dx, dy in ((1, 0), (0, 1), (1, 1), (1, -1)):
            a = idx[max(0, -dx): nx - max(0, dx), max(0, -dy): ny - max(0, dy)]
            b = idx[max(0, dx): nx - max(0, -dx), max(0, dy): ny - max(0, -dy)]
            if a.size == 0:
                continue
            rows.append(a.ravel())
            cols.append(b.ravel())
            wts.append(np.full(a.size, cell * np.hypot(dx, dy)))
        rows, cols, wts = np.concatenate(rows), np.concatenate(cols), np.concatenate(wts)
        free = ~blocked.ravel()
        both = free[rows] & free[cols]
        m = nx * ny
        graph = coo_matrix((wts[both], (rows[both], cols[both])), shape=(m, m)).tocsr()
        dist = dijkstra(graph, directed=False, indices=sources, min_only=True)
        reached = np.isfinite(dist)
        # straight-line distance of every cell centre to the goal box
        gap = np.maximum(np.maximum(glo - centres, centres - ghi), 0.0)
        euclid = np.linalg.norm(gap, axis=-1).ravel()
        top = float(np.max(dist[reached]))
        field = np.where(reached, dist, top + euclid)
        # blocked cells: the value of their nearest free cell plus the distance to it (the
        # nearest lies on the same side of the wall for any wall thicker than two cells;
        # a value taken through the wall would make its face a local minimum)
        near_d, near_i = distance_transform_edt(blocked, return_indices=True)
        nearest = np.ravel_multi_index(tuple(near_i), self.shape).ravel()
        field = np.where(free, field, field[nearest] + cell * near_d.ravel())
        self.values = field.reshape(self.shape)
        self.blocked = blocked

    def __call__(self, points) -> np.ndarray:
        """Distance to the goal of ``points`` (``(..., len(dims))``, the plane's
        coordinates), shape ``(...)``; ``inf`` where a point is not finite."""
        p = np.asarray(points, float)
        q = len(self.dims)
        if p.shape[-1:] != (q,):
            raise ValueError(f"points must have {q} components, got shape {p.shape}")
        bad = ~np.all(np.isfinite(p), axis=-1)
        if np.any(bad):
            out = np.full(p.shape[:-1], np.inf)
            out[~bad] = self(p[~bad])
            return out
        g = (p - self.origin) / self.cell
        top = np.array(self.shape[:q], float) - 1.0
        gc = np.clip(g, 0.0, top)
        outside = np.linalg.norm((g - gc) * self.cell, axis=-1)
        i0 = np.minimum(np.floor(gc).astype(int), np.maximum(top.astype(int) - 1, 0))
        t = gc - i0
        v = self.values
        if q == 1:
            i1 = np.minimum(i0[..., 0] + 1, self.shape[0] - 1)
            a, b = v[i0[..., 0], 0], v[i1, 0]
            return a + t[..., 0] * (b - a) + outside
        i1x = np.minimum(i0[..., 0] + 1, self.shape[0] - 1)
        i1y = np.minimum(i0[..., 1] + 1, self.shape[1] - 1)
        x0, y0 = i0[..., 0], i0[..., 1]
        tx, ty = t[..., 0], t[..., 1]
        top_row = v[x0, y0] * (1 - tx) + v[i1x, y0] * tx
        bottom = v[x0, i1y] * (1 - tx) + v[i1x, i1y] * tx
        return top_row * (1 - ty) + bottom * ty + outside
