"""Incremental Cholesky factor of the GP's kernel matrix, the data rule and the posterior.

:class:`CholeskyFactor` keeps the lower Cholesky factor ``L`` of ``K + sigma_n^2 I`` of the
kept observations, ``C = L^-1 W``, ``V = L^-1 K(Z, nodes)``, ``alpha = (K + sigma_n^2 I)^-1
W``, the diagonal ``D`` of ``(K + sigma_n^2 I)^-1`` and the posterior mean and variance on
the nodes of the envelope grid (:mod:`safemm.gp_envelope`). A new observation borders ``L``
(:meth:`CholeskyFactor.offer`, ``O(N^2 + N G)``); dropping one re-triangularises the
trailing block with Givens rotations (:meth:`CholeskyFactor.drop`, ``O(N^2 + N G)``). The
data rule that decides between the two is documented in :class:`safemm.gp.GPLearner`.

Kernel (as in the reference code): ``k(a, b) = sigma_f exp(-|a - b|^2 / (2 l^2))`` where
``sigma_f`` is the signal *variance*; observation noise ``sigma_n^2`` on the diagonal; zero
prior mean; several outputs share inputs and kernel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy.linalg import solve_triangular

__all__ = ["CholeskyFactor", "DataRule", "not_pd"]

_ALPHA_REFRESH = 32
"""``alpha`` is updated by the block-inverse formulas and recomputed from the factor
after this many updates that changed the data (O(N^2) once per that many)."""

_CHUNK = 1 << 22
"""Largest kernel matrix (elements) formed at once when evaluating the posterior."""

_SMALL_BATCH = 16
"""Up to this many query points, :meth:`CholeskyFactor.posterior` (behind
:meth:`safemm.gp.GPLearner.predict`) solves with the compiled forward substitution; above
it, with LAPACK on a contiguous copy of the factor."""


def _rbf(a: np.ndarray, b: np.ndarray, sigma_f: float, ls: np.ndarray) -> np.ndarray:
    """``k(a_i, b_j)`` for ``a (n, q)``, ``b (m, q)``; returns ``(n, m)``."""
    a = a / ls
    b = b / ls
    d2 = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * (a @ b.T)
    np.maximum(d2, 0.0, out=d2)
    return sigma_f * np.exp(-0.5 * d2)


def not_pd(n: int, sigma_n: float, detail: str = "") -> ValueError:
    """The error for a kernel matrix of ``n`` observations that is not positive definite."""
    return ValueError(
        f"the kernel matrix of {n} observations is not positive definite with "
        f"sigma_n={sigma_n}{detail}; increase sigma_n or remove duplicate inputs"
    )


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


@dataclass(frozen=True)
class DataRule:
    """Parameters of the data rule (:class:`safemm.gp.GPLearner`).

    Attributes
    ----------
    novelty : float or None
        Skip threshold in units of ``sigma_n`` (None: never skip).
    beta : float
        Band half-width in posterior standard deviations (the skip test on the residual).
    max_obs : int or None
        Most observations kept (None: no cap).
    """

    novelty: float | None
    beta: float
    max_obs: int | None


class CholeskyFactor:
    """Incremental Cholesky factor of ``K + sigma_n^2 I`` and the posterior on a node set.

    Built from scratch on the data ``Z (N, q)``, ``W (N, p)``; then :meth:`offer` applies
    the data rule to one more observation, bordering the factor, and :meth:`drop` removes
    one, each in ``O(N^2 + N G)`` for ``G`` nodes. After a change, :meth:`refresh` brings
    ``alpha`` up to date and returns ``|mu|_H^2``.

    Parameters
    ----------
    Z, W : ndarray, shapes (N, q) and (N, p)
        The observations (checked by the caller).
    nodes : ndarray, shape (G, q)
        Points where the posterior is kept up to date.
    sigma_f : float
        Kernel signal variance.
    length_scale : ndarray, shape (q,)
        RBF length scales.
    sigma_n : float
        Observation noise standard deviation.
    rule : DataRule
        The data rule's parameters.

    Raises
    ------
    ValueError
        When ``K + sigma_n^2 I`` is not positive definite.
    """

    def __init__(
        self,
        Z: np.ndarray,
        W: np.ndarray,
        nodes: np.ndarray,
        sigma_f: float,
        length_scale: np.ndarray,
        sigma_n: float,
        rule: DataRule,
    ) -> None:
        sf, ls, sn2 = sigma_f, length_scale, sigma_n**2
        n, p = W.shape
        try:
            L = np.linalg.cholesky(_rbf(Z, Z, sf, ls) + sn2 * np.eye(n))
        except np.linalg.LinAlgError as exc:
            raise not_pd(n, sigma_n) from exc
        V = solve_triangular(L, _rbf(Z, nodes, sf, ls), lower=True, check_finite=False)
        C = solve_triangular(L, W, lower=True, check_finite=False)
        Linv = solve_triangular(L, np.eye(n), lower=True, check_finite=False)
        limit = None if rule.max_obs is None else rule.max_obs + 1
        cap = max(16, n + n // 2) if limit is None else min(limit, max(16, n + n // 2))
        self.sigma_f = sf
        self.length_scale = ls
        self.sigma_n = sigma_n
        self.rule = rule
        self.nodes = nodes
        self.p = p
        self.q = Z.shape[1]
        self._limit = limit
        self._cap = 0
        self.n = 0
        self._alloc(cap)
        self.L[:n, :n] = L
        self._Vb[:n] = V
        self._Cb[:n] = C
        self._Zb[:n] = Z
        self._Wb[:n] = W
        self._D[:n] = np.einsum("ij,ij->j", Linv, Linv)  # diag((K + sn^2 I)^-1)
        self.n = n
        self.node_mean = V.T @ C
        self.node_var = sf - np.einsum("ij,ij->j", V, V)
        self.alpha: np.ndarray | None = None
        self._changes = 0
        self._Lc: np.ndarray | None = None

    @property
    def Z(self) -> np.ndarray:
        """Inputs of the kept observations, shape ``(N, q)`` (read-only view)."""
        v = self._Zb[: self.n]
        v.flags.writeable = False
        return v

    @property
    def W(self) -> np.ndarray:
        """Values of the kept observations, shape ``(N, p)`` (read-only view)."""
        v = self._Wb[: self.n]
        v.flags.writeable = False
        return v

    def _alloc(self, cap: int) -> None:
        """(Re)allocate the buffers for ``cap`` observations, keeping the first ``n``."""
        n, g_n = self.n, self.nodes.shape[0]
        old = None if self._cap == 0 else (self.L, self._Vb, self._Cb, self._Zb, self._Wb,
                                           self._D)
        self.L = np.zeros((cap, cap))
        self._Vb = np.empty((cap, g_n))
        self._Cb = np.empty((cap, self.p))
        self._Zb = np.empty((cap, self.q))
        self._Wb = np.empty((cap, self.p))
        self._D = np.empty(cap)
        if old is not None:
            self.L[:n, :n] = old[0][:n, :n]
            for new, prev in zip((self._Vb, self._Cb, self._Zb, self._Wb, self._D), old[1:]):
                new[:n] = prev[:n]
        self._cap = cap

    def offer(self, z: np.ndarray, w: np.ndarray) -> str:
        """The data rule for one observation ``z (q,)``, ``w (p,)``.

        Returns
        -------
        str
            ``"skip"`` (the data are unchanged), ``"keep"`` (bordered in) or ``"drop"``
            (bordered in, then the most redundant observation dropped).

        Raises
        ------
        ValueError
            When the bordered matrix is not positive definite to working precision.
        """
        n = self.n
        sf, sn2 = self.sigma_f, self.sigma_n**2
        kz = _rbf(self._Zb[:n], z[None], sf, self.length_scale)[:, 0]
        b = np.empty(n)
        _forward(self.L, n, kz, b)
        var_z = sf - float(b @ b)
        s = var_z + sn2
        if not s > 0.0 or not np.isfinite(s):
            raise not_pd(n + 1, self.sigma_n, f" (Schur complement {s:g} at z={z.tolist()})")
        mean_z = b @ self._Cb[:n]
        rule = self.rule
        if (
            rule.novelty is not None
            and np.sqrt(max(var_z, 0.0)) <= rule.novelty * self.sigma_n
            and np.all(np.abs(w - mean_z) <= rule.beta * np.sqrt(s))
        ):
            return "skip"
        if n + 1 > self._cap:
            grow = max(n + 1, n + n // 2)
            self._alloc(grow if self._limit is None else min(self._limit, grow))
        a = np.empty(n)
        _backward(self.L, n, b, a)  # a = (K + sn^2 I)^-1 k(Z, z)
        d_new = self._D[:n] + a * a / s
        d_z = 1.0 / s
        full = rule.max_obs is not None and n >= rule.max_obs
        if full and d_z >= d_new.max():
            return "skip"  # the newcomer is the most redundant: keep the data
        self._border(z, w, b, a, s, mean_z)
        self._D[:n] = d_new
        self._D[n] = d_z
        self.n = n + 1
        if full:
            self.drop(int(np.argmax(self._D[: n + 1])))
            return "drop"
        return "keep"

    def _border(self, z: np.ndarray, w: np.ndarray, b: np.ndarray, a: np.ndarray, s: float,
                mean_z: np.ndarray) -> None:
        """Append observation ``n`` to the factor, ``C``, ``V``, ``alpha`` and the node
        posterior (``b = L^-1 k(Z, z)``, ``a = L^-T b``, ``s`` the Schur complement)."""
        n = self.n
        ell = np.sqrt(s)
        L = self.L
        L[n, :n] = b
        L[n, n] = ell
        c_z = (w - mean_z) / ell
        self._Cb[n] = c_z
        # block inverse: alpha' = [alpha - a gamma; gamma], gamma = (w - mu(z)) / s
        gamma = (w - mean_z) / s
        self.alpha = np.vstack([self.alpha - np.outer(a, gamma), gamma[None]])
        k_nodes = _rbf(z[None], self.nodes, self.sigma_f, self.length_scale)[0]
        v_z = np.empty(k_nodes.shape[0])
        _vt_times(self._Vb, n, b, v_z)
        v_z = (k_nodes - v_z) / ell
        self._Vb[n] = v_z
        self._Zb[n] = z
        self._Wb[n] = w
        self.node_mean += np.outer(v_z, c_z)
        self.node_var -= v_z * v_z

    def drop(self, j: int) -> None:
        """Remove kept observation ``j`` (downdate of the factor and the node posterior)."""
        n = self.n
        e_j = np.zeros(n)
        e_j[j] = 1.0
        y = np.empty(n)
        _forward(self.L, n, e_j, y)
        p_j = np.empty(n)
        _backward(self.L, n, y, p_j)  # column j of P = (K + sn^2 I)^-1
        keep = np.arange(n) != j
        # block inverse: P' = P_-j,-j - p p' / P_jj, so alpha' = alpha_-j - p alpha_j / P_jj
        self.alpha = self.alpha[keep] - np.outer(p_j[keep], self.alpha[j]) / p_j[j]
        self._D[:n] -= p_j * p_j / p_j[j]
        e_v, e_c = _remove_row(self.L, n, j, self._Vb, self._Cb)
        for buf in (self._Zb, self._Wb, self._D):
            buf[j : n - 1] = buf[j + 1 : n]
        self.node_var += e_v * e_v
        self.node_mean -= np.outer(e_v, e_c)
        self.n = n - 1

    def refresh(self, fresh_alpha: bool = False) -> np.ndarray:
        """After a change of the data: ``alpha`` from the factor when ``fresh_alpha`` or
        after ``_ALPHA_REFRESH`` incremental changes (so that its rounding cannot
        accumulate); returns ``|mu|_H^2`` of each output, shape ``(p,)``."""
        n, p = self.n, self.p
        self._changes = 0 if fresh_alpha else self._changes + 1
        if self._changes >= _ALPHA_REFRESH:
            fresh_alpha = True
            self._changes = 0
        if fresh_alpha:
            sol = np.empty((p, n))
            _backward_rows(self.L, n, np.ascontiguousarray(self._Cb[:n].T), sol)
            self.alpha = sol.T.copy()
        c = self._Cb[:n]
        alpha = self.alpha
        # |mu|_H^2 = alpha' K alpha = W' alpha - sn^2 |alpha|^2 = |C|^2 - sn^2 |alpha|^2
        norm2 = np.einsum("ip,ip->p", c, c) - self.sigma_n**2 * np.einsum("ip,ip->p", alpha, alpha)
        self._Lc = None
        return norm2

    def posterior(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean and sd ``(M, p)`` at ``z (M, q)`` from the Cholesky factor (chunked)."""
        n = self.n
        m = z.shape[0]
        p = self.p
        mean = np.empty((m, p))
        sd = np.empty((m, p))
        step = max(1, _CHUNK // max(1, n))
        for s in range(0, m, step):
            ks = _rbf(z[s : s + step], self._Zb[:n], self.sigma_f, self.length_scale)
            mean[s : s + step] = ks @ self.alpha
            if ks.shape[0] <= _SMALL_BATCH:
                v = np.empty_like(ks)
                _forward_rows(self.L, n, ks, v)
                ss = np.einsum("ij,ij->i", v, v)
            else:
                if self._Lc is None:
                    self._Lc = np.ascontiguousarray(self.L[:n, :n])
                v = solve_triangular(self._Lc, ks.T, lower=True, check_finite=False)
                ss = np.einsum("ij,ij->j", v, v)
            sd[s : s + step] = np.sqrt(np.maximum(self.sigma_f - ss, 0.0))[:, None]
        return mean, sd
