"""Reachable tubes from the embedding system (eqs. (7)-(11)).

For a box ``[x, x_hat]`` of states the embedding system of eq. (10) is

    x'     = d(x,     u, w_lo(x, x_hat), x_hat, w_hi(x, x_hat))
    x_hat' = d(x_hat, u, w_hi(x, x_hat), x,     w_lo(x, x_hat))

where ``[w_lo, w_hi]`` bounds the unknown function ``g`` over the box (from the GP band,
:mod:`safemm.gp`). One trajectory of this 2n-dimensional system over-approximates every
trajectory of eq. (2) that starts in the box (eq. (9)).

Two integrators are offered:

``"certified"`` (default)
    A sound one-step method ("frozen slopes"). For a sub-step of length ``tau`` from the
    box ``B0 = [lo0, hi0]`` it finds an a-priori enclosure ``E`` such that
    ``B0 + [0, tau] * [s_lo, s_hi] ⊆ E`` where ``(s_lo, s_hi) = e(E)`` are the embedding's
    slopes evaluated on ``E``. Because ``d`` is monotone (conditions 2-4 of section IV-A)
    and, for these systems, no ``d_i`` depends on ``x_i`` (``System.diagonal_free``),
    ``s_lo_i <= f_i(x, u, w) <= s_hi_i`` for every ``x`` in ``E`` and every ``w`` in
    ``[w_lo(E), w_hi(E)]``. Every true trajectory therefore stays in
    ``[lo0 + t s_lo, hi0 + t s_hi]`` for ``t`` in ``[0, tau]``, which lies in ``E``: the
    sub-step's end box ``[lo0 + tau s_lo, hi0 + tau s_hi]`` and its enclosure
    ``[lo0 + tau min(s_lo, 0), hi0 + tau max(s_hi, 0)]`` (a box over the whole sub-step,
    which certifies obstacle avoidance *between* the nodes too) are sound. When no
    enclosure is found within ``max_iter`` tries the sequence is flagged uncertified and
    its boxes are set to ``[-inf, inf]`` (never silently trusted).

``"rk4"``
    The paper's fixed-step integration of eq. (10) (one classical Runge-Kutta step per
    sub-interval). Kept for replication; it carries no guarantee and gives no enclosures.

The guarantee is relative to two assumptions, stated here once: (i) the unknown function
lies inside the bound's band (for the GP: ``mean +- beta sd``, :mod:`safemm.gp`), and
(ii) the plant follows eq. (2) up to the ``residual`` given (default 0).

Everything is vectorised over ``N`` candidate input sequences.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from safemm.box import Box, as_vector
from safemm.systems import System
from safemm.tables import TabulatedBound

__all__ = [
    "DisturbanceBound",
    "IntervalBound",
    "Tube",
    "embedding",
    "reach_tube",
    "intersects_any",
    "inside",
    "METHODS",
]

METHODS = ("certified", "rk4")

GUESS_PAD = 0.5
"""First guess of a sub-step's enclosure: the Euler box of the previous slopes widened by
this share of its width on each side (generous, so that it usually verifies at once)."""
CONTRACTIONS = 1
"""Contractions after verification (each re-evaluates the slopes on the verified
candidate, which lies inside the enclosure, so it verifies again). Measured by
``benchmarks/bench_reach.py`` (final box width over the RK4 tube's, median): quadrotor
7.6 / 2.85 / 2.82 in z with 0 / 1 / 3 contractions, car 3.3 / 1.27 / 1.25 in X: one
contraction gets within 2 % of three."""


class DisturbanceBound(Protocol):
    """Bounds ``[w_lo, w_hi]`` of the unknown function over boxes of its inputs."""

    def box_bounds(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``lo, hi`` of shape ``(..., q)`` -> ``w_lo, w_hi`` of shape ``(..., p)``."""
        ...


@dataclass(frozen=True)
class IntervalBound:
    """The unknown function is only known to lie in the constant interval ``[lo, hi]``.

    Useful as a worst case (no learning) and in tests.
    """

    lo: np.ndarray
    """Lower bound of ``w``, shape ``(p,)``."""
    hi: np.ndarray
    """Upper bound of ``w``, shape ``(p,)``."""

    def __post_init__(self) -> None:
        Box(self.lo, self.hi)

    def box_bounds(self, lo, hi):
        shape = np.shape(lo)[:-1] + (np.size(self.lo),)
        return (
            np.broadcast_to(np.asarray(self.lo, float), shape),
            np.broadcast_to(np.asarray(self.hi, float), shape),
        )


@dataclass(frozen=True)
class Tube:
    """Boxes of a reachable tube for ``N`` input sequences.

    ``K = D * substeps`` sub-steps; node ``j`` is at time ``t[j] = j * h / substeps``.
    """

    lo: np.ndarray
    """Lower corners at every sub-step end, shape ``(N, K + 1, n)``; node 0 is the start."""
    hi: np.ndarray
    """Upper corners, shape ``(N, K + 1, n)``."""
    enc_lo: np.ndarray | None
    """Lower corners of the enclosure of each sub-step, ``(N, K, n)`` (certified only)."""
    enc_hi: np.ndarray | None
    """Upper corners of the enclosures, ``(N, K, n)``."""
    certified: np.ndarray
    """Whether each sequence's tube is a sound enclosure, shape ``(N,)`` (always False
    for ``"rk4"``; False for a certified rollout whose enclosure iteration failed)."""
    t: np.ndarray
    """Node times (s), shape ``(K + 1,)``."""
    substeps: int
    """Sub-steps per control step."""
    method: str
    """``"certified"`` or ``"rk4"``."""

    @property
    def step_lo(self) -> np.ndarray:
        """Lower corners at the control-step ends ``d = 0..D``, shape ``(N, D + 1, n)``."""
        return self.lo[:, :: self.substeps]

    @property
    def step_hi(self) -> np.ndarray:
        """Upper corners at the control-step ends, shape ``(N, D + 1, n)``."""
        return self.hi[:, :: self.substeps]

    def path_boxes(self) -> tuple[np.ndarray, np.ndarray]:
        """The boxes that must avoid the unsafe set: the enclosures when certified
        (they contain the nodes), else the nodes. Shapes ``(N, K or K + 1, n)``."""
        if self.enc_lo is not None:
            return self.enc_lo, self.enc_hi
        return self.lo, self.hi

    def select(self, i) -> Tube:
        """The tube of sequence ``i`` (``N = 1``), or of the sequences an index array or
        boolean mask picks.

        The arrays are copies, never views: a selected tube is kept (the plan in force,
        the step record, the return pool) while its batch is not, and a view would keep
        the whole batch alive (measured on version 1: about 4 MB per step, 1.8 GB after
        400 quadrotor steps; ``tests/test_memory.py``).
        """
        sl = slice(i, i + 1) if np.ndim(i) == 0 else np.asarray(i)

        def take(a):
            return np.array(a[sl], copy=True)

        return Tube(
            take(self.lo),
            take(self.hi),
            None if self.enc_lo is None else take(self.enc_lo),
            None if self.enc_hi is None else take(self.enc_hi),
            take(self.certified),
            self.t,
            self.substeps,
            self.method,
        )


def embedding(system: System, bound: DisturbanceBound, lo, hi, u):
    """The embedding vector field ``e`` of eq. (10) at the boxes ``[lo, hi]``.

    Parameters
    ----------
    lo, hi : ndarray, shape (..., n)
    u : ndarray, shape (..., m)

    Returns
    -------
    dlo, dhi : ndarray, shape (..., n)
        ``d(lo, u, w_lo, hi, w_hi)`` and ``d(hi, u, w_hi, lo, w_lo)``.
    """
    idx = list(system.gp_inputs)
    wlo, whi = bound.box_bounds(lo[..., idx], hi[..., idx])
    dlo = system.d(lo, u, wlo, hi, whi)
    dhi = system.d(hi, u, whi, lo, wlo)
    return dlo, dhi


def _check_inputs(system: System, inputs) -> np.ndarray:
    u = np.asarray(inputs, dtype=float)
    if u.ndim == 2:
        u = u[None]
    if u.ndim != 3 or u.shape[-1] != system.m:
        raise ValueError(
            f"inputs must have shape (D, {system.m}) or (N, D, {system.m}), got {np.shape(inputs)}"
        )
    if u.shape[1] == 0:
        raise ValueError("inputs must hold at least one control step (D >= 1)")
    if np.isnan(u).any():
        raise ValueError(f"inputs contain NaN at {np.argwhere(np.isnan(u))[0].tolist()}")
    ub = system.input_box
    out = (u < ub.lo - 1e-9) | (u > ub.hi + 1e-9)
    if out.any():
        i = tuple(np.argwhere(out)[0])
        raise ValueError(
            f"input {system.input_names[i[2]]}={u[i]:g} at sequence {i[0]}, step {i[1]} lies "
            f"outside U = [{ub.lo[i[2]]:g}, {ub.hi[i[2]]:g}]"
        )
    return u


def _slopes(system, bound, lo, hi, u, residual):
    s_lo, s_hi = embedding(system, bound, lo, hi, u)
    if residual is not None:
        s_lo, s_hi = s_lo - residual, s_hi + residual
    return s_lo, s_hi


def _certified_substep(system, bound, lo0, hi0, u, tau, residual, max_iter, s_lo, s_hi):
    """One frozen-slope step (module docstring) from the box ``[lo0, hi0]``.

    ``s_lo, s_hi`` seed the first guess of the enclosure (the slopes at the start box,
    or those verified on the previous sub-step's enclosure). Returns the end box, the
    enclosure, the slopes verified on it and the mask of rows that verified.
    """
    c_lo = lo0 + tau * np.minimum(s_lo, 0.0)
    c_hi = hi0 + tau * np.maximum(s_hi, 0.0)
    pad = GUESS_PAD * (c_hi - c_lo) + 1e-9 * (1.0 + np.abs(c_lo) + np.abs(c_hi))
    e_lo, e_hi = c_lo - pad, c_hi + pad
    n_rows = lo0.shape[0]
    ok = np.zeros(n_rows, dtype=bool)
    # rows that never verify stay frozen at their start box with zero slopes: finite,
    # ordered boxes for every later evaluation (they are flagged and end as [-inf, inf])
    f_lo, f_hi = lo0.copy(), hi0.copy()
    g_lo, g_hi = lo0.copy(), hi0.copy()
    v_lo, v_hi = np.zeros_like(lo0), np.zeros_like(hi0)
    for _ in range(max_iter):
        s_lo, s_hi = _slopes(system, bound, e_lo, e_hi, u, residual)
        c_lo = lo0 + tau * np.minimum(s_lo, 0.0)
        c_hi = hi0 + tau * np.maximum(s_hi, 0.0)
        good = np.all((c_lo >= e_lo) & (c_hi <= e_hi), axis=-1) & ~ok
        if good.any():
            f_lo[good] = lo0[good] + tau * s_lo[good]
            f_hi[good] = hi0[good] + tau * s_hi[good]
            g_lo[good], g_hi[good] = c_lo[good], c_hi[good]
            v_lo[good], v_hi[good] = s_lo[good], s_hi[good]
            ok |= good
        if ok.all():
            break
        # Enlarge the candidate enclosure only where the new candidate pokes out of it,
        # by a fifth of the hull's width on that side; components that already contain
        # their candidate keep their enclosure (widening them would feed back into the
        # slopes of the others).
        bad = ~ok[:, None]
        n_lo = np.minimum(e_lo, c_lo)
        n_hi = np.maximum(e_hi, c_hi)
        pad = 0.2 * (n_hi - n_lo) + 1e-9 * (1.0 + np.abs(n_lo) + np.abs(n_hi))
        e_lo = np.where(bad & (c_lo < e_lo), n_lo - pad, e_lo)
        e_hi = np.where(bad & (c_hi > e_hi), n_hi + pad, e_hi)
    for _ in range(CONTRACTIONS):
        # Contraction: the verified candidate lies inside its enclosure, so the slopes on
        # it are tighter (inclusion monotonicity) and its own candidate lies inside it.
        s_lo, s_hi = _slopes(system, bound, g_lo, g_hi, u, residual)
        c_lo = lo0 + tau * np.minimum(s_lo, 0.0)
        c_hi = hi0 + tau * np.maximum(s_hi, 0.0)
        good = ok & np.all((c_lo >= g_lo) & (c_hi <= g_hi), axis=-1)
        f_lo[good] = lo0[good] + tau * s_lo[good]
        f_hi[good] = hi0[good] + tau * s_hi[good]
        g_lo[good], g_hi[good] = c_lo[good], c_hi[good]
        v_lo[good], v_hi[good] = s_lo[good], s_hi[good]
    return f_lo, f_hi, g_lo, g_hi, v_lo, v_hi, ok


def _rk4_substep(system, bound, lo, hi, u, tau, residual):
    def e(a, b):
        return _slopes(system, bound, a, b, u, residual)

    k1l, k1h = e(lo, hi)
    k2l, k2h = e(lo + 0.5 * tau * k1l, hi + 0.5 * tau * k1h)
    k3l, k3h = e(lo + 0.5 * tau * k2l, hi + 0.5 * tau * k2h)
    k4l, k4h = e(lo + tau * k3l, hi + tau * k3h)
    nlo = lo + tau / 6.0 * (k1l + 2 * k2l + 2 * k3l + k4l)
    nhi = hi + tau / 6.0 * (k1h + 2 * k2h + 2 * k3h + k4h)
    # An RK4 step of the embedding can cross its corners over when it is too coarse;
    # keep the pair a box so that later steps evaluate ordered arguments.
    return np.minimum(nlo, nhi), np.maximum(nlo, nhi)


def _validated(system, box0, inputs, h, substeps, method, residual):
    """The checks of :func:`reach_tube`; returns the inputs ``(N, D, m)``, ``substeps``
    as an int and the residual vector (or None)."""
    if not isinstance(box0, Box):
        raise TypeError(f"box0 must be a Box, got {type(box0).__name__}")
    if box0.dim != system.n:
        raise ValueError(f"box0 has {box0.dim} components, the {system.name} has {system.n}")
    if not np.all(np.isfinite(box0.stacked())):
        raise ValueError(f"box0 must be bounded, got {box0}")
    if not (np.isfinite(h) and h > 0):
        raise ValueError(f"h must be positive and finite, got {h!r}")
    if int(substeps) != substeps or substeps < 1:
        raise ValueError(f"substeps must be a positive integer, got {substeps!r}")
    if method == "certified" and not system.diagonal_free:
        raise ValueError(
            f"the certified integrator needs a diagonal-free decomposition; {system.name} "
            "declares diagonal_free=False (use method='rk4')"
        )
    r = None
    if residual is not None:
        r = as_vector(residual, "residual", system.n)
        if np.any(r < 0):
            raise ValueError(f"residual must be non-negative, got {r.tolist()}")
    u = _check_inputs(system, inputs)
    return u, int(substeps), r


def reach_tube(
    system: System,
    bound: DisturbanceBound,
    box0: Box,
    inputs,
    h: float,
    substeps: int,
    method: str = "certified",
    *,
    residual=None,
    max_iter: int = 8,
    backend: str = "auto",
) -> Tube:
    """Reachable tube of eq. (11) under piecewise-constant inputs.

    Parameters
    ----------
    system : System
        The nominal model; for ``"certified"`` it must be ``diagonal_free``.
    bound : DisturbanceBound
        Bounds of the unknown function over boxes (a :class:`safemm.gp.GPLearner`, or an
        :class:`IntervalBound`).
    box0 : Box
        Initial box ``[x[0], x_hat[0]]`` (a point box for a measured state).
    inputs : array_like, shape (D, m) or (N, D, m)
        ``N`` candidate sequences of ``D`` actions, each held for ``h``; every action
        must lie in ``system.input_box``.
    h : float
        Control step (s).
    substeps : int
        Sub-intervals per control step (the paper's intermediate checks plus one).
    method : {"certified", "rk4"}
        See the module docstring.
    residual : array_like, shape (n,), optional
        Known bound ``r`` on the model error: the plant satisfies
        ``|x' - f(x, u, g(x))| <= r`` componentwise. Widens every slope by ``r``.
    max_iter : int
        Tries to find each sub-step's a-priori enclosure (certified only).
    backend : {"auto", "numpy", "compiled"}
        ``"compiled"`` runs the numba twin of the certified step with a
        :class:`safemm.tables.TabulatedBound`: the hand-written kernel of a built-in
        system (one with a ``kernel()`` method), or for a declared system
        (:mod:`safemm.declare`) with the natural inclusion the kernel generated from its
        graph (:mod:`safemm.codegen`, cached on disk); ``"auto"`` picks it whenever it
        applies. Both give the same boxes as numpy (tested; for a declared graph with
        library functions other than sin and cos on states, up to the libraries' ulps,
        sound either way: :mod:`safemm.codegen`).

    Returns
    -------
    Tube
        Boxes at every sub-step end (and enclosures for ``"certified"``).

    Raises
    ------
    ValueError
        For an unknown method, a box of the wrong dimension, inputs of the wrong shape,
        NaN or outside ``U``, a non-positive ``h``, or ``substeps < 1``.
    """
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {METHODS}")
    u, substeps, r = _validated(system, box0, inputs, h, substeps, method, residual)
    n_seq, n_act, _ = u.shape
    n_sub = n_act * substeps
    tau = h / substeps
    t = np.arange(n_sub + 1) * tau
    if backend not in ("auto", "numpy", "compiled"):
        raise ValueError(f"unknown backend {backend!r}; use 'auto', 'numpy' or 'compiled'")
    tabulated = method == "certified" and isinstance(bound, TabulatedBound)
    compiled_ok = tabulated and hasattr(system, "kernel")
    generated_ok = False
    if tabulated and not compiled_ok and hasattr(system, "graph_hash"):
        from safemm import codegen

        generated_ok = codegen.applies(system)
    if backend == "compiled" and not (compiled_ok or generated_ok):
        raise ValueError(
            "the compiled backend needs method='certified', a TabulatedBound and a built-in "
            "system or a declared one with the natural inclusion"
        )
    if generated_ok and backend != "numpy":
        res = np.zeros(system.n) if r is None else r
        lo, hi, enc_lo, enc_hi, cert = codegen.run(
            system, bound, box0.lo, box0.hi, u, substeps, tau, res, max_iter, GUESS_PAD,
            CONTRACTIONS,
        )
        return Tube(lo, hi, enc_lo, enc_hi, cert, t, substeps, method)
    if compiled_ok and backend != "numpy":
        from safemm import _kernels

        code, prm = system.kernel()
        res = np.zeros(system.n) if r is None else r
        lo, hi, enc_lo, enc_hi, cert = _kernels.run(
            code, prm, system.gp_inputs, bound, box0.lo, box0.hi, u, substeps, tau, res, max_iter,
            GUESS_PAD, CONTRACTIONS,
        )
        return Tube(lo, hi, enc_lo, enc_hi, cert, t, substeps, method)

    lo = np.empty((n_seq, n_sub + 1, system.n))
    hi = np.empty_like(lo)
    lo[:, 0] = box0.lo
    hi[:, 0] = box0.hi
    certified = np.full(n_seq, method == "certified")
    enc_lo = enc_hi = None
    if method == "certified":
        enc_lo = np.empty((n_seq, n_sub, system.n))
        enc_hi = np.empty_like(enc_lo)
    s_lo = s_hi = None
    for j in range(n_sub):
        uj = u[:, j // substeps]
        if method == "certified":
            if j == 0:
                s_lo, s_hi = _slopes(system, bound, lo[:, 0], hi[:, 0], uj, r)
            f_lo, f_hi, g_lo, g_hi, s_lo, s_hi, ok = _certified_substep(
                system, bound, lo[:, j], hi[:, j], uj, tau, r, max_iter, s_lo, s_hi
            )
            certified &= ok
            enc_lo[:, j], enc_hi[:, j] = g_lo, g_hi
        else:
            f_lo, f_hi = _rk4_substep(system, bound, lo[:, j], hi[:, j], uj, tau, r)
        lo[:, j + 1], hi[:, j + 1] = f_lo, f_hi
    if method == "certified" and not certified.all():
        bad = ~certified
        lo[bad, 1:], hi[bad, 1:] = -np.inf, np.inf
        enc_lo[bad], enc_hi[bad] = -np.inf, np.inf
    return Tube(lo, hi, enc_lo, enc_hi, certified, t, substeps, method)


def rollout_scores(system: System, bound, box0: Box, inputs, h: float, substeps: int, spec,
                   *, residual=None, max_iter: int = 8, centres: bool = False):
    """The certified tube of :func:`reach_tube` (compiled backend, a built-in system's
    kernel and a :class:`safemm.tables.TabulatedBound`) scored as it is rolled out,
    without writing the tube: :func:`safemm._kernels.run_scored`.

    ``spec = (t_lo, t_hi, t_w, u_lo, u_hi, u_w, centre, dims, mode, alt)`` is the planner's
    problem: the target box (corners and widths), the unsafe boxes' corners and widths
    (``(U, n)``; ``inf`` width for a free component), the goal centre and the dims of
    eq. (21), ``mode`` 0 for eq. (21) and 1 for the altitude cost of component ``alt``.

    Returns ``(violation, cost, certified, cen)``, each ``(N,)`` but ``cen``: the values
    :func:`safemm._kernels._score` gives on :func:`reach_tube`'s tube of the same inputs,
    bit for bit; ``cen`` (``(N, D + 1, n)`` with ``centres``, else empty) the centres of
    the boxes at the control-step ends. Raises as :func:`reach_tube` does, and
    ``ValueError`` when the compiled kernel does not apply.
    """
    u, substeps, r = _validated(system, box0, inputs, h, substeps, "certified", residual)
    if not (isinstance(bound, TabulatedBound) and hasattr(system, "kernel")):
        raise ValueError(
            "scored rollouts need a TabulatedBound and a built-in system's compiled kernel"
        )
    from safemm import _kernels

    code, prm = system.kernel()
    res = np.zeros(system.n) if r is None else r
    return _kernels.run_scored(
        code, prm, system.gp_inputs, bound, box0.lo, box0.hi, u, substeps, h / substeps, res,
        max_iter, GUESS_PAD, CONTRACTIONS, spec, centres,
    )


def intersects_any(lo, hi, unsafe: tuple[Box, ...] | list[Box]) -> np.ndarray:
    """Whether each box ``[lo, hi]`` meets any unsafe box (Observation 1, eq. (19)).

    ``lo, hi`` have shape ``(..., n)``; returns a bool array of shape ``(...)``.
    """
    lo = np.asarray(lo, float)
    hit = np.zeros(lo.shape[:-1], dtype=bool)
    for ub in unsafe:
        hit |= np.all((lo <= ub.hi) & (ub.lo <= hi), axis=-1)
    return hit


def inside(lo, hi, target: Box) -> np.ndarray:
    """Whether each box ``[lo, hi]`` (shape ``(..., n)``) lies in ``target``."""
    return np.all((target.lo <= lo) & (hi <= target.hi), axis=-1)
