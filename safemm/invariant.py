"""Robust invariant ellipsoids of a closed loop, certified by interval arithmetic.

A box in the state's own coordinates is a poor invariant set for a feedback law whose
closed loop has integrator chains (the quadrotor's ``y -> vy -> theta -> omega``): the box
embedding replaces the couplings by their absolute values and can grow while the closed
loop contracts. An ellipsoid shaped by the closed loop itself does not have that problem.

The certificate
---------------
Let ``e = x - x_e`` and ``e' = F(x_e + e, w)`` be the closed loop, and ``A = dF/dx``,
``B = dF/dw`` at the equilibrium ``(x_e, w_nom)``. Write
``F(x_e + e, w) = A e + d(e, w)``, ``d = B (w - w_nom) + r(e, w)``. For ``alpha > 0`` and
``W > 0`` let ``X`` solve the Lyapunov equation

    (A + alpha/2 I) X + X (A + alpha/2 I)^T + W / alpha = 0,        P = X^-1,

and ``E = {e : e^T P e <= 1}``. On the boundary, with ``V = e^T P e``,

    V' = 2 e^T P (A e + d) = -alpha V - e^T P W P e / alpha + 2 e^T P d
       <= -alpha V + alpha d^T W^-1 d                    (Cauchy-Schwarz, weight W / alpha)

so ``V' < 0`` there whenever ``d^T W^-1 d < 1``. ``d`` is a sum of terms, each on a
segment: one per disturbance channel (``B_k (w_k - w_nom,k)``, as the channel enters) and
one per component of the remainder (``|r_i| <= D_i``; merged into a channel that enters
that component alone). With ``W = (1 + eps) sum_j g_j g_j^T / t_j`` (``g_j`` the terms'
extremes, any ``t_j > 0`` with ``sum t_j = 1``: the Minkowski sum of the segments lies in
the ellipsoid of ``W / (1 + eps)``), ``d^T W^-1 d <= 1 / (1 + eps) < 1``, and ``E`` is
robustly forward invariant (Nagumo: ``V`` decreases wherever a trajectory would cross
``V = 1``). The weights are searched for the smallest set.

The bounds ``D`` must hold on the set for every admissible ``w``. They are found by a
fixed-point iteration ``D -> X(D) -> D(X)``; each ``D(X)`` is sound:

- the unit ball of ``xi`` (``e = M xi``, ``M = X^(1/2)``) is rotated so that its first
  axes follow the states the closed loop is non-linear in (``split``), and cut along those
  axes only; the cells that meet the ball cover the set. Disturbance components that act
  as parameters (``w_split``) are cut too;
- on a cell with centre ``(e_c, w_c)``, by the mean-value theorem (cells are convex),
  ``r = [F(x_e + e_c, w_c) - A e_c - B (w_c - w_nom)] + (J_e - A)(e - e_c)
  + (J_w - B)(w - w_c)`` with ``J_e``, ``J_w`` in the interval Jacobians over the cell
  (:mod:`safemm.interval`, centred variables);
- added to it: the model residual, and the law's sample-and-hold error (:func:`_sampling`:
  the plant holds ``u = pi(x_k)`` for ``sample_dt``).

The iteration stops when ``D(X) <= D``: the ``X`` built from ``D`` is then certified with
bounds that hold on it. With ``blocks`` the linearisation must not couple the groups
(checked); each group gets its own ellipsoid from its own rows, and their product is
invariant (at the first time a trajectory would leave it, it is on one group's boundary,
where that group's ``V`` decreases, the others being inside theirs, where the bounds
hold). A set grown to ``s^2 X`` solves the equation with ``s^2 W``; it is certified too
when its own terms give ``W' <= s^2 W`` (:func:`_largest_scale`). Floating-point rounding
is not directed; every bound carries a relative pad of 1e-9.

What the certificate rests on: the disturbance ``w`` stays inside ``[w_lo, w_hi]`` (the GP
band over the set) and the plant follows the model up to the residual, as for every other
bound of :mod:`safemm.reach`. The Monte Carlo oracle of ``tests/test_invariant.py`` runs
closed-loop trajectories with the plant's own sampling under bang-bang and random winds.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.linalg as sl

from safemm.interval import DUAL_OPS, NUMPY_OPS, affine_variables, variables

__all__ = ["InvariantEllipsoid", "invariant_ellipsoid"]

PAD = 1e-9
"""Relative pad on every bound (floating-point rounding is not directed)."""


@dataclass(frozen=True)
class InvariantEllipsoid:
    """A certified robust forward-invariant set: the ellipsoid ``{x_e + e : e^T P e <= 1}``,
    or with ``blocks`` the product of one ellipsoid per group (``X`` block-diagonal)."""

    x_e: np.ndarray
    """Centre: the equilibrium, shape ``(n,)``."""
    X: np.ndarray
    """Shape matrix ``P^-1`` (``(n, n)``, state units squared)."""
    alpha: float
    """Decay rate of the Lyapunov equation (1/s)."""
    D: np.ndarray
    """Certified bounds on what the linear model ``A e + B (w - w_nom)`` leaves of each
    component of ``x'`` on the boundary (non-linear remainder, sample-and-hold error,
    residual; state units per second)."""
    w_lo: np.ndarray
    """Lower corner of the disturbance box certified (``(p,)``)."""
    w_hi: np.ndarray
    """Upper corner."""
    u_lo: np.ndarray
    """Lower bounds of the law's inputs over the set (``(m,)``)."""
    u_hi: np.ndarray
    """Upper bounds."""
    cells: int
    """Cells the boundary was cut into."""
    blocks: tuple[tuple[int, ...], ...] = ()
    """Groups of states with an ellipsoid each (``X`` block-diagonal): the set is their
    product; empty: one ellipsoid of all states."""
    grown: tuple = ()
    """The grown sets certified too, ``(s, u_lo, u_hi)`` for ``s^2 X`` (increasing ``s``)
    with the inputs' ranges over each."""

    @property
    def P(self) -> np.ndarray:
        return np.linalg.inv(self.X)

    @property
    def radius(self) -> np.ndarray:
        """Half-widths of the bounding box, ``sqrt(X_ii)`` (state units)."""
        return np.sqrt(np.diag(self.X))

    @property
    def groups(self) -> tuple[tuple[int, ...], ...]:
        return self.blocks or (tuple(range(len(self.x_e))),)

    @cached_property
    def _blocks(self) -> tuple[tuple[list[int], np.ndarray, np.ndarray], ...]:
        """Per group: its indices, ``X_b`` and ``X_b^-1``."""
        out = []
        for b in self.groups:
            xb = self.X[np.ix_(b, b)]
            out.append((list(b), xb, np.linalg.inv(xb)))
        return tuple(out)

    def value(self, e) -> np.ndarray:
        """``max_b e_b^T X_b^-1 e_b`` at the offsets ``e`` (``(N, n)``): at most 1 in the
        set."""
        e = np.atleast_2d(np.asarray(e, float))
        out = np.zeros(len(e))
        for b, _, pb in self._blocks:
            eb = e[:, b]
            out = np.maximum(out, np.einsum("ni,ij,nj->n", eb, pb, eb))
        return out

    def contains(self, x) -> np.ndarray:
        """Whether the points ``x`` (``(N, n)``) lie in the set."""
        return self.value(np.atleast_2d(np.asarray(x, float)) - self.x_e) <= 1.0

    def extent(self, rows: np.ndarray) -> np.ndarray:
        """Half-widths of the set's image under ``e -> rows e`` (``(k, n)``):
        ``sum_b sqrt(r_b X_b r_b^T)``."""
        rows = np.atleast_2d(np.asarray(rows, float))
        out = np.zeros(len(rows))
        for b, xb, _ in self._blocks:
            rb = rows[:, b]
            out += np.sqrt(np.maximum(np.einsum("ki,ij,kj->k", rb, xb, rb), 0))
        return out


def _jacobians(model, lo, hi, wlo, whi):
    """Interval Jacobians and ranges of ``model.closed_loop`` over boxes (plain variables)."""
    n = lo.shape[1]
    var = variables(np.concatenate([lo, wlo], 1), np.concatenate([hi, whi], 1))
    out = model.closed_loop(var[:n], var[n:], DUAL_OPS)
    glo = np.stack([o.glo for o in out], 1)
    ghi = np.stack([o.ghi for o in out], 1)
    flo = np.stack([o.lo for o in out], 1)
    fhi = np.stack([o.hi for o in out], 1)
    return glo, ghi, flo, fhi


def _linearisation(model) -> tuple[np.ndarray, np.ndarray]:
    xe = np.asarray(model.equilibrium, float)[None]
    we = np.asarray(model.w_nominal, float)[None]
    glo, ghi, _, _ = _jacobians(model, xe, xe, we, we)
    g = 0.5 * (glo[0] + ghi[0])
    n = xe.shape[1]
    return g[:, :n], g[:, n:]


def _cells(M: np.ndarray, split, k: int):
    """Cells in rotated unit-ball coordinates covering the unit sphere: ``(V, lo, hi)`` with
    ``e = V z`` and ``z`` in the cells (the first ``len(split)`` axes cut ``k`` times)."""
    n = M.shape[0]
    ns = len(split)
    dirs = M[list(split)].T if ns else np.zeros((n, 0))
    q, _ = np.linalg.qr(np.concatenate([dirs, np.eye(n)], 1))
    v = M @ q[:, :n]
    if ns == 0:
        return v, -np.ones((1, n)), np.ones((1, n))
    edges = np.linspace(-1.0, 1.0, k + 1)
    idx = np.array(list(itertools.product(range(k), repeat=ns)))
    lo = -np.ones((len(idx), n))
    hi = np.ones((len(idx), n))
    lo[:, :ns] = edges[idx]
    hi[:, :ns] = edges[idx + 1]
    near = np.where(lo[:, :ns] > 0, lo[:, :ns], np.where(hi[:, :ns] < 0, hi[:, :ns], 0.0))
    keep = np.sum(near ** 2, 1) <= 1.0
    return v, lo[keep], hi[keep]


def _block_cells(X, blocks, split, k):
    """Cells covering the product of the blocks' unit balls (each cut along its own split
    states): ``(V, lo, hi)`` with ``e = V z``, ``V`` block-diagonal."""
    n = X.shape[0]
    v = np.zeros((n, n))
    per = []
    for b in blocks:
        b = list(b)
        lam, vec = np.linalg.eigh(X[np.ix_(b, b)])
        m = vec @ np.diag(np.sqrt(np.maximum(lam, 0.0))) @ vec.T
        vb, lo_b, hi_b = _cells(m, [b.index(j) for j in split if j in b], k)
        v[np.ix_(b, b)] = vb
        per.append((b, lo_b, hi_b))
    idx = np.array(list(itertools.product(*[range(len(p[1])) for p in per])))
    lo = np.empty((len(idx), n))
    hi = np.empty((len(idx), n))
    for c, (b, lo_b, hi_b) in enumerate(per):
        lo[:, b] = lo_b[idx[:, c]]
        hi[:, b] = hi_b[idx[:, c]]
    return v, lo, hi


def _remainder(model, A, B, X, w_lo, w_hi, split, k, sample_dt, residual, w_split=(),
               w_cells=1, blocks=None):
    """Sound bounds ``D`` of the module docstring over the set of ``X`` (its blocks'
    product), and the law's input ranges over the cells; None where the model is not defined on a
    cell (e.g. a division by an interval holding 0). The disturbance box is cut
    ``w_cells`` times along each axis of ``w_split`` (parameters whose effect interval
    arithmetic would otherwise overestimate), and every state cell is paired with every
    disturbance cell; the mean-value form is taken about each pair's centre."""
    n = A.shape[0]
    xe = np.asarray(model.equilibrium, float)
    v, lo, hi = _block_cells(X, blocks or (tuple(range(n)),), split, k)
    wl, wh = _w_cells(w_lo, w_hi, w_split, w_cells)
    n_w = len(wl)
    lo, hi = np.repeat(lo, n_w, 0), np.repeat(hi, n_w, 0)
    W_lo, W_hi = np.tile(wl, (len(lo) // n_w, 1)), np.tile(wh, (len(lo) // n_w, 1))
    N = len(lo)
    try:
        with np.errstate(all="ignore"):
            xs, ws = affine_variables(lo, hi, xe, v, W_lo, W_hi)
            out = model.closed_loop(xs, ws, DUAL_OPS)
            u = model.law(xs, ws, DUAL_OPS)
    except (ValueError, ZeroDivisionError):
        return None
    glo = np.stack([o.glo for o in out], 1)
    ghi = np.stack([o.ghi for o in out], 1)
    av = A @ v
    dz = np.maximum(np.abs(glo[:, :, :n] - av), np.abs(ghi[:, :, :n] - av))
    jw = np.maximum(np.abs(glo[:, :, n:] - B), np.abs(ghi[:, :, n:] - B))
    zc, zr = 0.5 * (lo + hi), 0.5 * (hi - lo)
    wc, wr = 0.5 * (W_lo + W_hi), 0.5 * (W_hi - W_lo)
    xc = xe + zc @ v.T
    with np.errstate(all="ignore"):
        fc = model.closed_loop(list(xc.T), list(wc.T), NUMPY_OPS)
    fc = np.stack(np.broadcast_arrays(*fc), -1)
    # what the linear model A e + B (w - w_nom) leaves, about each cell's centre
    rc = fc - (xc - xe) @ A.T - (wc - np.asarray(model.w_nominal, float)) @ B.T
    d = np.abs(rc) + np.einsum("nij,nj->ni", dz, zr) + np.einsum("nij,nj->ni", jw, wr)
    if residual is not None:
        d = d + residual
    if sample_dt > 0:
        groups = blocks or (tuple(range(n)),)
        dw = np.maximum(np.abs(w_lo - np.asarray(model.w_nominal, float)),
                        np.abs(w_hi - np.asarray(model.w_nominal, float)))
        d = d + _sampling(model, A, B, X, groups, dw, v, xs, ws, out, u, sample_dt, n,
                          np.max(d, 0))
    if not np.all(np.isfinite(d)):
        return None
    d = d * (1.0 + PAD) + PAD
    u_lo = np.min(np.stack([ui.lo for ui in u], 1), 0)
    u_hi = np.max(np.stack([ui.hi for ui in u], 1), 0)
    return np.max(d, 0), u_lo, u_hi, N


def _w_cells(w_lo, w_hi, w_split, k):
    """The disturbance box cut ``k`` times along each axis of ``w_split``: ``(lo, hi)``."""
    if not len(w_split) or k <= 1:
        return w_lo[None], w_hi[None]
    edges = [np.linspace(w_lo[j], w_hi[j], k + 1) for j in w_split]
    idx = np.array(list(itertools.product(range(k), repeat=len(w_split))))
    lo = np.tile(w_lo, (len(idx), 1))
    hi = np.tile(w_hi, (len(idx), 1))
    for c, j in enumerate(w_split):
        lo[:, j] = edges[c][idx[:, c]]
        hi[:, j] = edges[c][idx[:, c] + 1]
    return lo, hi


def _extent(rows, X, groups):
    """``max |rows e|`` over the product of the groups' ellipsoids, per row (``(k, n)``)."""
    out = np.zeros(len(rows))
    for b in groups:
        b = list(b)
        rb = rows[:, b]
        out += np.sqrt(np.maximum(np.einsum("ki,ij,kj->k", rb, X[np.ix_(b, b)], rb), 0.0))
    return out


def _sampling(model, A, B, X, groups, dw, v, xs, ws, out, u, dt, n, r_ns):
    """The sample-and-hold error per component over the cells, ``(N, n)``.

    The plant holds ``u = pi(x_k)`` for ``dt``: the error in ``x'`` is
    ``f(x, pi(x_k), w) - f(x, pi(x), w)``, at most ``|df/du| |pi(x_k) - pi(x)|`` (mean
    value in ``u``, over the cell). Both states lie in the invariant set (convex), so
    ``pi(x_k) - pi(x) = grad pi(xi) . (x_k - x)`` with ``xi`` in it and
    ``x_k - x = -dt v``, ``v`` an average of ``x'`` over the hold: in the convex hull of
    ``x'`` over the set. With ``grad pi(xi) = g_c + dg`` (``g_c`` the centre of the cell's
    interval gradient, ``|dg|`` its radius... over the whole set: the hull of all cells)
    and ``x' = A e + B (w - w_nom) + r + S`` (``r`` the remainder bounded over every cell,
    ``S`` this error),

        |Delta u| <= dt (ext(g_c A) + |g_c B| dw + |g_c| (r + S) + |dg| (|x'| + S)),

    ``ext`` the exact extent of a linear function over the set. The inequality is linear
    in ``S`` and solved (``S`` infinite when its gain is not below 1)."""
    m = len(u)
    vinv = np.linalg.inv(v)
    # dpi/dx = (dpi/dz) V^-1 over the whole set: the hull of the cells' intervals
    g_lo = np.stack([np.min(ui.glo[:, :n], 0) for ui in u])
    g_hi = np.stack([np.max(ui.ghi[:, :n], 0) for ui in u])
    gz_c, gz_r = 0.5 * (g_lo + g_hi), 0.5 * (g_hi - g_lo)
    g_c = gz_c @ vinv
    g_r = np.abs(gz_c @ vinv - g_c) + gz_r @ np.abs(vinv)
    fa = np.max(np.stack([np.maximum(np.abs(o.lo), np.abs(o.hi)) for o in out], 1), 0)
    ulo = np.stack([ui.lo for ui in u], 1)
    uhi = np.stack([ui.hi for ui in u], 1)
    xlo = np.stack([x.lo for x in xs], 1)
    xhi = np.stack([x.hi for x in xs], 1)
    wlo = np.stack([w.lo for w in ws], 1)
    whi = np.stack([w.hi for w in ws], 1)
    var = variables(np.concatenate([xlo, ulo, wlo], 1), np.concatenate([xhi, uhi, whi], 1))
    f = model.open_loop(var[:n], var[n:n + m], var[n + m:], DUAL_OPS)
    dfu = np.stack([np.maximum(np.abs(fi.glo[:, n:n + m]), np.abs(fi.ghi[:, n:n + m]))
                    for fi in f], 1)  # (N, n, m)
    a = (_extent(g_c @ A, X, groups) + np.abs(g_c @ B) @ dw + np.abs(g_c) @ r_ns
         + g_r @ fa)  # (m,)
    k = np.abs(g_c) + g_r  # (m, n): |Delta u| <= dt (a + k S)
    mm = dt * dfu  # (N, n, m)
    gain = np.einsum("nim,mj->nij", mm, k)
    if np.any(np.sum(gain, 2) >= 1.0):
        return np.full((len(xlo), n), np.inf)
    rhs = mm @ a
    return np.linalg.solve(np.eye(n) - gain, rhs[..., None])[..., 0]


def _solve(A, alpha, g, t, eps):
    """``X`` of ``(A + alpha/2) X + X (A + alpha/2)^T + W / alpha = 0`` with
    ``W = (1 + eps) sum_j g_j g_j^T / t_j`` (the columns ``g_j`` of ``g``), or None."""
    n = A.shape[0]
    w = (1.0 + eps) * (g / t) @ g.T + 1e-12 * np.eye(n)
    x = sl.solve_continuous_lyapunov(A + 0.5 * alpha * np.eye(n), -w / alpha)
    x = 0.5 * (x + x.T)
    return x if np.all(np.isfinite(x)) and np.min(np.linalg.eigvalsh(x)) > 0 else None


def _shape(A, alpha, g, t, sc, eps, rounds: int = 3):
    """The ellipsoid ``X`` of :func:`_solve` for the terms ``g``, with the weights ``t``
    (``sum t = 1``: any choice is sound) searched, term by term, for the smallest
    ``max(radius / scale)``; returns ``(X, t)``, ``X`` None when none is positive."""

    def size(x):
        return np.inf if x is None else float(np.max(np.sqrt(np.diag(x)) / sc))

    best_x = _solve(A, alpha, g, t, eps)
    best = size(best_x)
    if g.shape[1] < 2:
        return best_x, t
    for _ in range(rounds):
        improved = False
        for i in range(g.shape[1]):
            for f in (0.25, 0.5, 2.0, 4.0):
                t2 = t.copy()
                t2[i] *= f
                t2 /= np.sum(t2)
                x2 = _solve(A, alpha, g, t2, eps)
                s2 = size(x2)
                if s2 < best * (1 - 1e-6):
                    best, best_x, t, improved = s2, x2, t2, True
        if not improved:
            break
    return best_x, t


def _terms(Bd, r, rows):
    """The columns ``g_j`` of the disturbance's sum on the rows ``rows``: one per
    disturbance channel (``B_k dw_k``, as the exogenous input enters) and one per row
    with a remainder (``r_i e_i``, merged into a channel that enters that row alone);
    zero columns dropped."""
    cols = [Bd[rows][:, k].copy() for k in range(Bd.shape[1])]
    for i, ri in enumerate(r[rows]):
        # a remainder along a channel that enters this row alone widens that segment
        # (two segments along one direction sum exactly); otherwise a term of its own
        along = [c for c in cols if c[i] != 0 and np.count_nonzero(c) == 1]
        if along:
            along[0][i] += np.sign(along[0][i]) * ri
            continue
        e = np.zeros(len(rows))
        e[i] = ri
        cols.append(e)
    g = np.stack(cols, 1) if cols else np.zeros((len(rows), 0))
    keep = np.any(np.abs(g) > 0, axis=0)
    return g[:, keep]


def _largest_scale(model, A, B, X, r, ts, bd, groups, eps, scales, args):
    """The ``s`` of ``scales`` (tried in order, up to the first failure) for which the set
    grown to ``s^2 X`` is certified too, with the input ranges over it:
    ``((s, u_lo, u_hi), ...)``.

    ``s^2 X`` solves the Lyapunov equation with ``s^2 W``; the grown set's terms ``g'``
    (the disturbance channels and the remainder rows over the grown set) with the
    certified set's weights give ``W'``, and ``W' <= s^2 W`` (positive semidefinite
    difference) means the sum of the terms lies in the ellipsoid the equation needs, so
    the Young bound of the module docstring holds on the grown boundary."""
    w_lo, w_hi, split, cells, sample_dt, res, w_split, w_cells = args
    grown = []
    base = [(list(b), (1.0 + eps) * (g / t) @ g.T + 1e-12 * np.eye(len(b)))
            for b, t, g in ((b, t, _terms(bd, r, list(b))) for b, t in zip(groups, ts))]
    for s in scales:
        out = _remainder(model, A, B, (s * s) * X, w_lo, w_hi, split, cells, sample_dt, res,
                         w_split, w_cells, groups)
        if out is None:
            break
        rn, u_lo, u_hi, _ = out
        ok = True
        for (rows, w), t in zip(base, ts):
            g2 = _terms(bd, rn, rows)
            if g2.shape[1] != len(t):
                ok = False
                break
            w2 = (1.0 + eps) * (g2 / t) @ g2.T + 1e-12 * np.eye(len(rows))
            if np.min(np.linalg.eigvalsh(s * s * w - w2)) < 0:
                ok = False
                break
        if not ok:
            break
        grown.append((float(s), u_lo, u_hi))
    return (tuple(grown),)


def invariant_ellipsoid(model, w_lo, w_hi, *, split=(), cells: int = 6, w_split=(),
                        w_cells: int = 1, blocks=None, scale=None, sample_dt: float = 0.0,
                        residual=None, alphas: int = 12, max_iter: int = 30,
                        eps: float = 0.02, max_size: float = 50.0, first: bool = True,
                        scales=(1.5, 2.0, 3.0, 4.0, 6.0, 8.0)):
    """The smallest certified robust forward-invariant set of ``model``'s closed loop found
    (module docstring): an ellipsoid, or with ``blocks`` a product of ellipsoids, one per
    group of states whose linearisation is decoupled from the others'.

    Parameters
    ----------
    model : object
        ``closed_loop(x, w, ops)``, ``law(x, w, ops)``, ``open_loop(x, u, w, ops)``,
        ``equilibrium`` (``(n,)``) and ``w_nominal`` (``(p,)``).
    w_lo, w_hi : array_like, shape (p,)
        The box of disturbances certified (it contains ``w_nominal``).
    split : sequence of int
        States the closed loop is non-linear in; the boundary is cut along them.
    cells : int
        Cuts per split axis.
    w_split, w_cells : sequence of int, int
        Disturbance components (parameters) whose box is cut ``w_cells`` times.
    blocks : sequence of sequence of int, optional
        A partition of the states. The linearisation must not couple two groups (checked);
        each group gets its own ellipsoid, and each is certified on its boundary with the
        others anywhere in theirs: the product is then invariant (at the first time a
        trajectory would leave it, it is on one group's boundary, where that group's ``V``
        decreases). Coupling through the non-linear remainder is bounded as the rest.
    scale : array_like, shape (n,), optional
        Typical size of each state: the set kept is the one of smallest
        ``max(radius / scale)``; a candidate beyond ``max_size`` is abandoned.
    sample_dt : float
        Period at which the plant samples the law (s).
    residual : array_like, shape (n,), optional
        Model-error bound on ``x'`` (state units per second).
    first : bool
        Return the first set certified (the decay rates are tried best first by the size
        of the linear ellipsoid) instead of the smallest over all tried.
    scales : sequence of float
        Growth factors of the certified set tried, smallest first (:func:`_largest_scale`):
        those certified are kept in ``grown``.

    Returns
    -------
    InvariantEllipsoid or str
        The set, or why none was found.
    """
    xe = np.asarray(model.equilibrium, float)
    n = len(xe)
    w_lo = np.asarray(w_lo, float)
    w_hi = np.asarray(w_hi, float)
    wn = np.asarray(model.w_nominal, float)
    if w_lo.shape != wn.shape or w_hi.shape != wn.shape:
        raise ValueError(f"w_lo, w_hi must have shape {wn.shape}, got {w_lo.shape}, {w_hi.shape}")
    if np.any(w_lo > wn) or np.any(wn > w_hi):
        raise ValueError(f"the disturbance box [{w_lo.tolist()}, {w_hi.tolist()}] must "
                         f"contain the nominal {wn.tolist()}")
    groups = tuple(tuple(int(j) for j in b) for b in (blocks or (range(n),)))
    if sorted(j for b in groups for j in b) != list(range(n)):
        raise ValueError(f"blocks {groups} must partition the {n} states")
    sc = np.ones(n) if scale is None else np.asarray(scale, float)
    res = None if residual is None else np.asarray(residual, float)
    A, B = _linearisation(model)
    lam = np.linalg.eigvals(A)
    if np.max(lam.real) >= 0:
        return ("the law's linearised closed loop is not stable: eigenvalues "
                f"{np.round(lam, 3).tolist()}")
    mask = np.zeros((n, n), bool)
    for b in groups:
        mask[np.ix_(b, b)] = True
    if np.any(np.abs(A[~mask]) > 1e-9 * (1.0 + np.max(np.abs(A)))):
        return f"the linearised closed loop couples the blocks {groups}"
    dw = np.maximum(np.abs(w_lo - wn), np.abs(w_hi - wn))
    bd = B * dw  # column k: how the k-th disturbance channel enters, at its extreme

    def ellipse(ab, alpha, g, scb, weights=None):
        t = np.linalg.norm(g / scb[:, None], axis=0)
        return _shape(ab, alpha, g, t / np.sum(t), scb, eps)[0 if weights is None else slice(None)]

    # each group's decay rates, best first by the size of its linear ellipsoid
    choices = []
    for b in groups:
        rows = list(b)
        ab = A[np.ix_(rows, rows)]
        g0 = _terms(bd, np.full(n, 1e-9) * sc, rows)
        rate = float(np.min(-np.linalg.eigvals(ab).real))
        cand = []
        for alpha in np.linspace(0.1, 1.9, alphas) * rate:
            xb = ellipse(ab, alpha, g0, sc[rows])
            if xb is not None:
                cand.append((float(np.max(np.sqrt(np.diag(xb)) / sc[rows])), alpha))
        choices.append([a for _, a in sorted(cand)[:4]] or [rate])
    combos = sorted(itertools.product(*[range(len(c)) for c in choices]), key=sum)[:6]
    best, why = None, "the remainder bound did not settle for any decay rate"
    for combo in combos:
        al = [choices[g][i] for g, i in enumerate(combo)]
        r = np.full(n, 1e-9) * sc
        r0 = None
        for _ in range(max_iter):
            x = np.zeros((n, n))
            ts = []
            for g, b in enumerate(groups):
                rows = list(b)
                xb, tb = ellipse(A[np.ix_(rows, rows)], al[g], _terms(bd, r, rows), sc[rows],
                                 weights=True)
                if xb is None:
                    x = None
                    break
                x[np.ix_(rows, rows)] = xb
                ts.append(tb)
            if x is None:
                break
            size = float(np.max(np.sqrt(np.diag(x)) / sc))
            if size > max_size or (best is not None and size > best[0] * 4):
                break
            out = _remainder(model, A, B, x, w_lo, w_hi, split, cells, sample_dt, res,
                             w_split, w_cells, groups)
            if out is None:
                why = "the law's model is not defined on the set (it leaves its domain)"
                break
            rn, u_lo, u_hi, n_cells = out
            if r0 is None:
                r0 = rn
            elif np.any(rn > 4.0 * r0 + 1e-9 * sc):
                why = "the remainder bound grows without settling"
                break
            if np.all(rn <= r):
                if best is None or size < best[0]:
                    grow = _largest_scale(model, A, B, x, r, ts, bd, groups, eps, scales,
                                          (w_lo, w_hi, split, cells, sample_dt, res, w_split,
                                           w_cells))
                    best = (size, InvariantEllipsoid(
                        xe, x, float(al[0]), r, w_lo, w_hi, u_lo, u_hi, n_cells,
                        groups if len(groups) > 1 else (), *grow))
                break
            r = np.maximum(r, rn) * 1.01
        if first and best is not None:
            break
    return best[1] if best is not None else why
