"""Certified return sets: Assumption 1 proved, not assumed.

Theorem 1 of the paper needs, from wherever a plan may end, a safety controller
``pi_safe`` that keeps the system out of every unsafe box for all future time
(Assumption 1). :func:`certify_return` proves it for a box of states ``B`` and the
current disturbance bound ``[w_lo, w_hi]`` (the GP band), with the same kind of sound
reachability as the planner:

Feedback laws (``hold = "continuous"``, e.g. :class:`~safemm.safety.QuadReturn`)
    The closed loop ``x' = F(x, w) = f(x, pi(x), w)`` is integrated in coordinates
    ``z = T (x - x_e)``: the law's own error coordinates (``coordinates()``), in which its
    linearisation at the hover state ``x_e`` is upper bidiagonal with positive couplings,
    or, for a law without them, a search from its eigenvectors. The step is sound and
    *face-wise* (Müller's theorem): over a sub-step of length ``tau`` the lower face ``i``
    moves with slope ``a_i`` when ``a_i <= G_i(z, w)`` for every ``z`` whose ``i``-th
    component lies in the band the face sweeps and whose other components lie in the
    sub-step's enclosure ``E``, and every ``w`` in the bound over ``E`` (likewise the upper
    faces with ``b_i >=``). ``G_i`` is enclosed by the mean-value form
    ``G_i(p) + J(E) (z - p)``, ``J = T (dF/dx) T^-1`` enclosed over ``E`` by interval
    arithmetic with interval derivatives (:mod:`safemm.interval`). Evaluating each face
    with its own coordinate fixed keeps the stabilising diagonal of the feedback, which an
    interval of ``pi_safe`` over the whole box loses: in the state's own coordinates the
    box embedding of a PD-controlled double integrator has a growing width mode
    (``w'' = -k_d w' + k_p w``), so its boxes cannot shrink. The tube ends certified when a
    node box lies inside a box ``Z_inv`` around ``x_e`` on whose faces the field points
    inwards for every admissible ``w`` (Nagumo's condition, checked on faces cut into
    parts: ``Z_inv`` is forward invariant), and ``Z_inv`` lies in the safe box and avoids
    the unsafe boxes. The plant samples the law every ``sample_dt``; the error this
    makes, ``|pi(x_k) - pi(x(t))| <= |d pi / dx| sample_dt |x'|``, is added to the slopes.
    The law's inputs must stay unclipped inside ``U`` on every box.

Step-held brakes (``hold = "step"``, :class:`~safemm.safety.Brake`)
    The car comes to rest: :meth:`~safemm.safety.Brake.stopping` bounds the speed at
    every step end and the distance travelled, with the heading frozen; the region swept
    (the box widened by the stopping distance along the heading range) holds every future
    state, and is found self-consistently with the bound of ``g`` over itself.

Brakes generated from a declared model (:class:`~safemm.autobrake.BrakeLaw`, ``settles``)
    Velocity-like states driven to 0, positions free: the closed loop has a rest set, no
    invariant box. :mod:`safemm.settle` bounds the scale of the velocities by shells in
    which it provably contracts, and the positions' creep by its integral; the stopping
    regions hold every future state.

The certificates hold under the two assumptions of :mod:`safemm.reach`: the unknown
function lies inside the bound's band, and the plant follows eq. (2) up to the
``residual``. Every enclosure (not samples) is checked against every unsafe box.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from safemm.box import Box, as_vector
from safemm.interval import DUAL_OPS, NUMPY_OPS, affine_variables, imul, variables
from safemm.reach import DisturbanceBound, intersects_any

__all__ = ["ReturnCertificate", "ReturnCertifier", "certify_return", "real_eigenbasis"]

_COORDINATES: dict = {}
"""Coordinates found by :meth:`ReturnCertifier._setup_law`, by linearisation (the search
takes about a second; a run builds one certifier, tests and campaigns many)."""

SLACK = 0.3
"""Share of the largest row's disturbance added to every row when shaping the invariant
box, so that rows the disturbance does not reach directly keep a margin."""
FACE_SPLITS = 3
"""Parts each face of a candidate invariant box is cut into, per coordinate."""
PAD = 1e-9
"""Relative pad on every slope (floating-point rounding is not directed)."""
INVARIANT_SCALES = tuple(float(s) for s in 8.0 * 0.85 ** np.arange(14) if s >= 1.0)
"""Multiples of the smallest certified invariant box tried, largest first."""
SEED_SHARES = (1.0, 0.5, 0.25, 0.1)
"""Extents along one state, in its ``state_scale``, that seed a larger invariant box
(:meth:`ReturnCertifier._seeded_invariant`), largest first."""
INVARIANT_SLACK = 0.05
"""Share of the largest row's ``d`` added to every row in the invariant box's fixed-point
iteration (``ReturnCertifier.invariant_box``), so that rows without a disturbance of their
own keep a strict margin."""


@dataclass(frozen=True)
class ReturnCertificate:
    """Outcome of :func:`certify_return` for one box."""

    certified: bool
    """Whether every state of the box provably avoids every unsafe box for all time."""
    reason: str
    """Why not (empty when certified)."""
    t: np.ndarray
    """Node times from the box (s), shape ``(K + 1,)``."""
    lo: np.ndarray
    """Lower corners of the boxes holding every state at the node times, ``(K + 1, n)``."""
    hi: np.ndarray
    """Upper corners, ``(K + 1, n)``."""
    enc_lo: np.ndarray
    """Lower corners of the enclosures of every interval between nodes, ``(K, n)``."""
    enc_hi: np.ndarray
    """Upper corners, ``(K, n)``."""
    final: Box | None
    """A box holding every state after the last node (the invariant box, or the car's
    rest region)."""
    controller: object | None = None
    """The safety controller the certificate holds for, when it is not the scenario's own
    (a station's hover law, :mod:`safemm.hover`)."""

    def __bool__(self) -> bool:
        return bool(self.certified)

    def box_at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """A box holding every state at time ``t >= 0`` after the box (s)."""
        if t < 0:
            raise ValueError(f"t must be non-negative, got {t!r}")
        k = int(np.searchsorted(self.t, t - 1e-12))
        if k < len(self.t) and abs(self.t[k] - t) <= 1e-9:
            return self.lo[k], self.hi[k]
        if k >= len(self.t):
            if self.final is None:
                raise ValueError("the certificate holds no box after its last node")
            return self.final.lo, self.final.hi
        return self.enc_lo[k - 1], self.enc_hi[k - 1]


def real_eigenbasis(lam, vec) -> np.ndarray:
    """A real basis from an eigendecomposition (``np.linalg.eig``: eigenvalues ``lam``,
    eigenvectors ``vec`` in columns), ``(n, n)``: the real eigenvectors, and the real and
    imaginary parts of each complex pair, ordered by the eigenvalues' real parts."""
    n = len(lam)
    cols, k, order = [], 0, np.argsort(lam.real + 1e-9 * lam.imag)
    while len(cols) < n:
        i = order[k]
        if abs(lam[i].imag) > 1e-9:
            cols += [vec[:, i].real, vec[:, i].imag]
            k += 2
        else:
            cols.append(vec[:, i].real)
            k += 1
    return np.stack(cols[:n], axis=1)


def _box_inward(m, d, r) -> bool:
    """``M r + d <= 0`` with the relative :data:`PAD` to spare: the whole-box Nagumo
    condition of :meth:`ReturnCertifier._box_condition`."""
    return bool(np.all(m @ r + d <= -PAD * (1.0 + np.abs(m) @ r + d)))


NOT_NEEDED = "not proved: a box of a better rank was certified first"
"""The reason of a box left unproved by :meth:`ReturnCertifier.certify`'s ``rank``."""


def _failed(n: int, reason: str) -> ReturnCertificate:
    e = np.zeros((0, n))
    return ReturnCertificate(False, reason, np.zeros(1), e, e, e, e, None)


class ReturnCertifier:
    """Certifies return sets of one safety controller against one scenario's sets.

    Parameters
    ----------
    system : System
    safety : callable
        ``pi_safe`` (:mod:`safemm.safety`): a :class:`~safemm.safety.QuadReturn`-like law
        (``closed_loop``, ``law``, ``equilibrium``, ``sample_dt``) or a
        :class:`~safemm.safety.Brake`-like step action (``stopping``).
    unsafe : tuple of Box
    safe : Box
        The safe box; the feedback law's invariant box must lie in it.
    residual : array_like, shape (n,), optional
        Model-error bound (as for :func:`safemm.reach.reach_tube`).
    tau : float
        Sub-step of the closed-loop tube (s).
    t_max : float
        Longest return considered (s); a box that needs longer is not certified.
    """

    COMPILED = True
    """Whether a law's closed loop runs compiled where it can (:mod:`safemm._certify_kernel`:
    a generated law, or a law traced to tapes, on a declared system); the bounds are the
    numpy path's, which serves every other law."""

    def __init__(self, system, safety, unsafe, safe: Box, *, residual=None, tau: float = 0.05,
                 t_max: float = 10.0, coordinates: str = "law") -> None:
        self.system = system
        self.safety = safety
        self.unsafe = tuple(unsafe)
        self.safe = safe
        self.residual = None if residual is None else as_vector(residual, "residual", system.n)
        if not (np.isfinite(tau) and tau > 0):
            raise ValueError(f"tau must be positive, got {tau!r}")
        if not (np.isfinite(t_max) and t_max > 0):
            raise ValueError(f"t_max must be positive, got {t_max!r}")
        self.tau = float(tau)
        self.t_max = float(t_max)
        self.kind = "settle" if getattr(safety, "settles", False) else (
            "law" if hasattr(safety, "closed_loop") else
            "brake" if hasattr(safety, "stopping") else None
        )
        if self.kind is None:
            raise TypeError(
                f"cannot certify {type(safety).__name__}: a safety controller needs a "
                "closed_loop model (feedback law) or a stopping bound (brake)"
            )
        if self.kind == "brake":
            from safemm.brake import brake_refusal

            why = brake_refusal(system, safety)
            if why is not None:
                raise ValueError(why)
        if coordinates not in ("law", "identity"):
            raise ValueError(f"coordinates must be 'law' or 'identity', got {coordinates!r}")
        self.coordinates = coordinates
        self._inv: list = []
        self._compiled = None
        self._last_seeded = None
        self.reasons: dict = {}
        """Reasons of the boxes not certified so far, counted by kind
        (:func:`safemm.reasons.kind`)."""
        if self.kind == "law":
            self._setup_law()

    # -- feedback laws ------------------------------------------------------------------
    def _field(self, x, w):
        """Point evaluation of the closed loop, ``x`` ``(N, n)``, ``w`` ``(N, p)``."""
        out = self.safety.closed_loop(list(x.T), list(w.T), NUMPY_OPS)
        return np.stack(np.broadcast_arrays(*out), axis=-1)

    def _setup_law(self) -> None:
        """Coordinates ``z = T (x - x_e)`` for the law's certificate.

        The linear estimate of the smallest invariant box under a disturbance bound
        ``dw`` is ``r = (-M)^-1 |T J_w| dw`` in ``z`` (``M`` the Metzler part of
        ``T A T^-1``, ``A`` the linearisation at the hover state ``x_e``; ``M`` Hurwitz
        makes the box embedding contract), and its image in the states is ``|T^-1| r``.
        ``T`` is the law's own error coordinates when it declares them
        (``coordinates()``, as :class:`~safemm.safety.QuadReturn` does), the identity for
        ``coordinates="identity"``, and otherwise chosen to make that image small relative
        to ``state_scale``: from the eigenvectors of ``A``, a derivative-free search
        (Powell) over ``T``. Any invertible ``T`` is sound; the choice only decides how
        tight the certificates are."""
        from scipy.optimize import minimize

        n = self.system.n
        xe = np.asarray(self.safety.equilibrium, float)
        we = np.asarray(self.safety.w_nominal, float)
        (jxl, jxh), (jwl, jwh) = self._jac(xe[None], xe[None], we[None], we[None])
        a = 0.5 * (jxl[0] + jxh[0])
        jw = 0.5 * (jwl[0] + jwh[0])
        sc = np.asarray(getattr(self.safety, "state_scale", np.ones(n)), float)
        dw = np.ones(jw.shape[1])
        eye = np.eye(n, dtype=bool)
        # linear model of the sample-and-hold error: |e| <= dt |df/du| |dpi/dx| |A| |x - x_e|
        self.x_e = xe
        s_lin = self._sampling_gain(xe[None], xe[None], we[None], we[None])[0] @ np.abs(a)
        self.s_lin = s_lin

        def metzler(t, v):
            g = t @ a @ v
            return np.where(eye, g, np.abs(g)) + np.abs(t) @ s_lin @ np.abs(v)

        def shaping(t):
            """The disturbance the invariant box is shaped for, in ``z``: the band's
            channels at the equilibrium plus ``SLACK`` of the largest on every row, or,
            where no channel acts there (``J_w = 0`` at ``x_e``: the unknown enters through
            a state that vanishes at rest), a small one on every state (its scale only
            normalises ``T``'s rows)."""
            d = np.abs(t @ jw) @ dw
            top = float(np.max(d)) if d.size else 0.0
            if not top > 0:
                d = 1e-3 * (np.abs(t) @ sc)
                top = float(np.max(d))
            return d + SLACK * top

        def hull(t_flat):
            t = t_flat.reshape(n, n)
            try:
                v = np.linalg.inv(t)
            except np.linalg.LinAlgError:
                return 1e9
            m = metzler(t, v)
            if not np.all(np.isfinite(m)) or np.max(np.linalg.eigvals(m).real) >= -1e-3:
                return 1e9
            r = -np.linalg.solve(m, shaping(t))
            if np.any(r < 0):
                return 1e9
            return float(np.max((np.abs(v) @ r) / sc))

        lam, vec = np.linalg.eig(a)
        if np.max(lam.real) >= 0:
            raise ValueError(
                "the safety law's linearised closed loop is not stable: eigenvalues "
                f"{np.round(lam, 3).tolist()}"
            )
        vec = real_eigenbasis(lam, vec)
        key = (type(self.safety).__name__, self.coordinates, np.round(a, 6).tobytes(),
               np.round(jw, 6).tobytes(), sc.tobytes())
        t = _COORDINATES.get(key)
        if t is None:
            if self.coordinates == "identity":
                # the state's own coordinates: no contraction, but tight short tubes
                t = np.eye(n)
            elif hasattr(self.safety, "coordinates"):
                # the law's own error coordinates, designed for this
                t = np.asarray(self.safety.coordinates(), float)
            else:
                v0 = vec / np.max(np.abs(vec) / sc[:, None], axis=0)
                t0 = np.linalg.inv(v0)
                t0 = t0 / np.linalg.norm(t0 * sc[None, :], axis=1)[:, None]
                res = minimize(hull, t0.ravel(), method="Powell",
                               options={"maxfev": 6000, "xtol": 1e-4, "ftol": 1e-6})
                t = res.x.reshape(n, n) if res.fun < hull(t0.ravel()) else t0
            if self.coordinates == "law" and hull(t.ravel()) >= 1e9:
                raise ValueError(
                    "no coordinates found in which the safety law's box embedding contracts "
                    f"(closed-loop eigenvalues {np.round(lam, 3).tolist()})"
                )
            # rows scaled so that the linear estimate of the invariant box is the unit cube
            # (the estimate's image in the states does not depend on this scaling)
            if self.coordinates == "law":
                v = np.linalg.inv(t)
                r = -np.linalg.solve(metzler(t, v), shaping(t))
                t = t / r[:, None]
            _COORDINATES[key] = t
        v = np.linalg.inv(t)
        self.metzler = metzler(t, v)
        self.eigenvalues = lam
        self.hull_per_dw = hull(t.ravel())
        self.x_e = xe
        self.V = v
        self.T = t
        self.Va = np.abs(v)
        self.Ta = np.abs(t)
        self.u_lo, self.u_hi = self.system.input_box.lo, self.system.input_box.hi
        from safemm._certify_kernel import compiled_loop

        # the closed loop compiled where it can be (same bounds; safemm._certify_kernel)
        self._compiled = compiled_loop(self) if self.COMPILED else None

    def _jac(self, xlo, xhi, wlo, whi):
        """Interval Jacobians of the closed loop over boxes: ``((Jx_lo, Jx_hi), (Jw_lo,
        Jw_hi))`` with shapes ``(N, n, n)`` and ``(N, n, p)``, and also the value ranges."""
        n = xlo.shape[1]
        var = variables(np.concatenate([xlo, wlo], 1), np.concatenate([xhi, whi], 1))
        return self._loop_jacobians(var[:n], var[n:])

    def _loop_jacobians(self, xs, ws, out=None):
        """The closed loop on the :class:`~safemm.interval.Dual` variables ``xs``, ``ws``
        (or its values ``out`` there): its Jacobians split into the state and ``w``
        columns, its ranges kept in ``self._last_range``."""
        n = len(xs)
        if out is None:
            out = self.safety.closed_loop(xs, ws, DUAL_OPS)
        glo = np.stack([o.glo for o in out], axis=1)
        ghi = np.stack([o.ghi for o in out], axis=1)
        self._last_range = (np.stack([o.lo for o in out], 1), np.stack([o.hi for o in out], 1))
        return (glo[:, :, :n], ghi[:, :, :n]), (glo[:, :, n:], ghi[:, :, n:])

    def _jac_z(self, zlo, zhi, wlo, whi):
        """Interval Jacobians of the closed loop ``F(x_e + V z, w)`` with respect to ``z``
        and ``w`` over boxes ``[zlo, zhi]`` x ``[wlo, whi]``: ``((Jz_lo, Jz_hi), (Jw_lo,
        Jw_hi))``, with the value ranges in ``self._last_range``. Evaluated with centred
        variables (:func:`~safemm.interval.affine_variables`), so the law's inputs keep
        their correlation across the box in ``z`` instead of being bounded over the
        box's hull in ``x`` (where the roll law's range would reach its soft clip and
        its slope interval would drop to 0)."""
        return self._loop_jacobians(*affine_variables(zlo, zhi, self.x_e, self.V, wlo, whi))

    def _jac_z_open(self, zlo, zhi, wlo, whi):
        """:meth:`_jac_z` and :meth:`_valid` in one evaluation of the law, for a law with
        ``open_loop(x, u, w, ops)`` (``x' = f(x, u, w)``, the closed loop being
        ``open_loop(x, law(x), w)``) and no ``domain``: the inputs' ranges are those
        :meth:`_valid` checks (the law does not depend on ``w``, whose variables add
        nothing to them). None when the law has no ``open_loop`` or an input leaves ``U``
        on some box (then the two are evaluated apart, the boxes where the model does
        not hold replaced by the hover state)."""
        open_loop = getattr(self.safety, "open_loop", None)
        if open_loop is None or getattr(self.safety, "domain", None) is not None:
            return None
        xs, ws = affine_variables(zlo, zhi, self.x_e, self.V, wlo, whi)
        u = self.safety.law(xs, DUAL_OPS)
        if not self._in_u(u, len(zlo)).all():
            return None
        return self._loop_jacobians(xs, ws, open_loop(xs, list(u), ws, DUAL_OPS))

    def _x_box(self, zlo, zhi):
        c = 0.5 * (zlo + zhi)
        r = 0.5 * (zhi - zlo)
        xc = self.x_e + c @ self.V.T
        xr = r @ self.Va.T
        return xc - xr, xc + xr

    def _valid(self, zlo, zhi, xlo, xhi) -> np.ndarray:
        """Where the law's closed-loop model holds on the boxes (``z`` and their ``x``
        hulls): inside the law's ``domain`` (the quadrotor: ``|theta| < 1.4``) and with the
        law's inputs inside ``U`` (so that the plant applies them unclipped). The inputs'
        ranges come from centred variables over the box in ``z``
        (:func:`~safemm.interval.affine_variables`): the natural range over the ``x`` hull
        intersected with the mean-value form at every operation."""
        domain = getattr(self.safety, "domain", None)
        in_domain = np.ones(len(xlo), bool) if domain is None else np.asarray(domain(xlo, xhi), bool)
        ok = in_domain.copy()
        if in_domain.any():
            i = np.flatnonzero(in_domain)
            xs, _ = affine_variables(zlo[i], zhi[i], self.x_e, self.V,
                                     np.zeros((len(i), 0)), np.zeros((len(i), 0)))
            ok[i] = self._in_u(self.safety.law(xs, DUAL_OPS), len(i))
        return ok

    def _in_u(self, u, n_box: int) -> np.ndarray:
        """Per box (``n_box`` of them), whether every input's range
        (:class:`~safemm.interval.Dual` values ``u``) lies inside ``U``."""
        good = np.ones(n_box, bool)
        for k, uk in enumerate(u):
            good &= (uk.lo >= self.u_lo[k]) & (uk.hi <= self.u_hi[k])
        return good

    def _linearised(self, bound, zlo, zhi):
        """What every mean-value form over boxes ``[zlo, zhi]`` (coordinates ``z``)
        needs: the boxes' ``x`` hulls, the bound of ``w`` over them, where the law's model
        holds, the interval Jacobian of ``G = T F(x_e + V z, w)`` in ``z`` and in ``w``
        (centred variables, :meth:`_jac_z`; boxes where the model does not hold are
        replaced by the hover state, their rows are then unused) and the residual in
        ``x`` (the law's sample-and-hold error plus the model error).

        Returns ``(xlo, xhi, wlo, whi, valid, jgc, jgr, jwc, jwr, res)``: centre and radius
        of ``dG/dz`` ``(N, n, n)`` and of ``dG/dw`` ``(N, n, p)``, and ``res`` ``(N, n)``."""
        xlo, xhi = self._x_box(zlo, zhi)
        gi = list(self.system.gp_inputs)
        wlo, whi = (np.asarray(v, float) for v in bound.box_bounds(xlo[:, gi], xhi[:, gi]))
        got = None if self._compiled is None else self._compiled.linearised(
            zlo, zhi, wlo, whi, xlo, xhi)
        if got is not None:
            return (xlo, xhi, wlo, whi, *got)
        jac = self._jac_z_open(zlo, zhi, wlo, whi)
        if jac is not None:
            valid = np.ones(len(zlo), bool)
            (jzl, jzh), (jwl, jwh) = jac
        else:
            valid = self._valid(zlo, zhi, xlo, xhi)
            (jzl, jzh), (jwl, jwh) = self._jac_z(np.where(valid[:, None], zlo, 0.0),
                                                 np.where(valid[:, None], zhi, 0.0), wlo, whi)
        fr_lo, fr_hi = self._last_range
        jgc = np.einsum("ij,njk->nik", self.T, 0.5 * (jzl + jzh))
        jgr = np.einsum("ij,njk->nik", self.Ta, 0.5 * (jzh - jzl))
        jwc = np.einsum("ij,njk->nik", self.T, 0.5 * (jwl + jwh))
        jwr = np.einsum("ij,njk->nik", self.Ta, 0.5 * (jwh - jwl))
        res = self._sampling(np.where(valid[:, None], xlo, self.x_e),
                             np.where(valid[:, None], xhi, self.x_e), wlo, whi, fr_lo, fr_hi)
        if self.residual is not None:
            res = res + self.residual
        return xlo, xhi, wlo, whi, valid, jgc, jgr, jwc, jwr, res

    def _slopes(self, bound, zlo, zhi, a, b, tau):
        """Verified face slopes. Returns ``(a_star, b_star, E_lo, E_hi, x_lo, x_hi, ok)``:
        lower bounds of ``G_i`` on the lower faces swept with slopes ``a`` and upper bounds
        on the upper faces swept with ``b``, over the enclosure ``E`` they imply."""
        if self._compiled is not None:
            got = self._compiled.slopes(bound, zlo, zhi, a, b, tau, PAD)
            if got is not None:
                return got
        e_lo = zlo + tau * np.minimum(a, 0.0)
        e_hi = zhi + tau * np.maximum(b, 0.0)
        xlo, xhi, wlo, whi, valid, jgc, jgr, jwc, jwr, res = self._linearised(bound, e_lo, e_hi)
        jga = np.abs(jgc) + jgr
        jgwa = np.abs(jwc) + jwr
        wc, wr = 0.5 * (wlo + whi), 0.5 * (whi - wlo)
        res_z = res @ self.Ta.T
        n_box, n = zlo.shape
        ec, er = 0.5 * (e_lo + e_hi), 0.5 * (e_hi - e_lo)
        faces = np.repeat(ec[:, None, :], 2 * n, axis=1)  # (N, 2n, n): lower faces then upper
        rad = np.repeat(er[:, None, :], 2 * n, axis=1)
        idx = np.arange(n)
        faces[:, idx, idx] = zlo + 0.5 * tau * a
        rad[:, idx, idx] = 0.5 * tau * np.abs(a)
        faces[:, n + idx, idx] = zhi + 0.5 * tau * b
        rad[:, n + idx, idx] = 0.5 * tau * np.abs(b)
        xf = self.x_e + faces @ self.V.T
        g = self._field(xf.reshape(-1, n), np.repeat(wc, 2 * n, axis=0)).reshape(n_box, 2 * n, n)
        gz = g @ self.T.T
        spread_l = np.einsum("nij,nij->ni", jga, rad[:, :n])
        spread_u = np.einsum("nij,nij->ni", jga, rad[:, n:])
        spread_w = np.einsum("nik,nk->ni", jgwa, wr)
        g_l = gz[:, idx, idx] - spread_l - spread_w - res_z
        g_u = gz[:, n + idx, idx] + spread_u + spread_w + res_z
        pad = PAD * (1.0 + np.abs(g_l) + np.abs(g_u))
        return g_l - pad, g_u + pad, e_lo, e_hi, xlo, xhi, valid

    def _sampling_gain(self, xlo, xhi, wlo, whi):
        """``dt |df/du| |dpi/dx|`` over boxes, shape ``(N, n, n)``: the sample-and-hold
        error of the law is at most this times ``|x'|`` (``dt = sample_dt``). A law with
        ``input_bounds(xlo, xhi) -> (u_lo, u_hi, |du/dx|)`` gives its range and slope over
        the boxes itself; otherwise they come from interval arithmetic."""
        dt = float(getattr(self.safety, "sample_dt", 0.0))
        n, m = xlo.shape[1], self.system.m
        if dt <= 0:
            return np.zeros((len(xlo), n, n))
        bounds = getattr(self.safety, "input_bounds", None)
        if bounds is not None:
            # the law's own range and slope bound over the boxes (AutoLaw: exact)
            ulo, uhi, jua = bounds(xlo, xhi)
        else:
            u = self.safety.law(variables(xlo, xhi), DUAL_OPS)
            jua = np.stack([np.maximum(np.abs(ui.glo), np.abs(ui.ghi)) for ui in u], axis=1)
            ulo = np.stack([ui.lo for ui in u], 1)
            uhi = np.stack([ui.hi for ui in u], 1)
        var = variables(np.concatenate([xlo, ulo, wlo], 1), np.concatenate([xhi, uhi, whi], 1))
        f = self.system.field(var[:n], var[n:n + m], var[n + m:], DUAL_OPS)
        dfa = np.stack([np.maximum(np.abs(fi.glo[:, n:n + m]), np.abs(fi.ghi[:, n:n + m]))
                        for fi in f], axis=1)  # (N, n, m)
        return dt * np.einsum("nim,nmj->nij", dfa, jua)

    def _sampling(self, xlo, xhi, wlo, whi, fr_lo, fr_hi):
        """Bound on ``|f(x, pi(x_k), w) - f(x, pi(x), w)|`` for a law sampled every
        ``sample_dt``, shape ``(N, n)``. The held input's state ``x_k`` lies within
        ``sample_dt max|x'|`` of ``x(t)`` on a segment inside the box (boxes are convex),
        so by the mean-value theorem the error is at most ``M |x'|`` with
        ``M = dt |df/du| |dpi/dx|``, and ``|x'| <= |F| + M |x'|``: the smallest such bound
        solves ``(I - M) v = |F|`` (non-negative when ``M``'s row sums are below 1; checked,
        else the bound is infinite)."""
        mm = self._sampling_gain(xlo, xhi, wlo, whi)
        if not mm.any():
            return np.zeros_like(xlo)
        fa = np.maximum(np.abs(fr_lo), np.abs(fr_hi))
        eye = np.eye(xlo.shape[1])
        try:
            v = np.linalg.solve(eye - mm, fa[..., None])[..., 0]
        except np.linalg.LinAlgError:
            return np.full_like(xlo, np.inf)
        ok = np.all(v >= fa - 1e-12, axis=1) & (np.max(np.sum(mm, axis=2), axis=1) < 1.0)
        res = np.einsum("nij,nj->ni", mm, v)
        return np.where(ok[:, None], res, np.inf)

    def _box_condition(self, bound, r):
        """The box embedding's linear bound on ``[-r, r]`` (coordinates ``z``): ``(M, d)``
        with ``G(z, w) <= M z + d`` on every upper face and ``>= M z - d`` on every lower
        face, or None where the law's model does not hold on the box.

        By the mean-value theorem around ``(0, w_c)`` over the box (both convex),
        ``G(z, w) = G(0, w_c) + J_z z + J_w (w - w_c)`` with ``J`` in the box's interval
        Jacobian (centred variables, :meth:`_jac_z`). On the face ``z_i = r_i`` that gives
        ``G_i <= M_ii r_i + sum_{j != i} M_ij r_j + d_i`` with ``M_ii = sup J_ii``,
        ``M_ij = sup |J_ij|`` (the Metzler bound) and ``d_i = |G_i(0, w_c)| + sup |J_w|_i
        w_r`` plus the law's sample-and-hold error and the model residual, mapped to
        ``z``. ``M r + d <= 0`` is therefore Nagumo's condition for the whole box."""
        n = self.system.n
        _, _, wlo, whi, valid, jgc, jgr, jwc, jwr, res = self._linearised(bound, -r[None], r[None])
        if not valid[0]:
            return None
        gc, gr = jgc[0], jgr[0]
        m = np.where(np.eye(n, dtype=bool), gc + gr, np.abs(gc) + gr)
        wc, wr = 0.5 * (wlo + whi), 0.5 * (whi - wlo)
        g0 = self.T @ self._field(self.x_e[None], wc)[0]
        gw = np.abs(jwc[0]) + jwr[0]
        res = res[0]
        d = np.abs(g0) + gw @ wr[0] + self.Ta @ res
        return m, d

    def _holds(self, bound, r) -> bool:
        """Whether ``[-r, r]`` is certified forward invariant: the whole-box condition of
        :meth:`_box_condition`, or else Nagumo's condition on subdivided faces."""
        cond = self._box_condition(bound, r)
        if cond is None:
            return False
        if _box_inward(*cond, r):
            return True
        return self._inward(bound, r)

    def invariant_box(self, bound) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """A box ``[-r, r]`` (in the coordinates ``z``) that is forward invariant under the
        closed loop for every ``w`` in ``bound``, lies in the safe box and avoids the
        unsafe boxes; ``(r, x_lo, x_hi)`` or None.

        The smallest box is found by a fixed-point iteration on the box embedding's
        linear bound (:meth:`_box_condition`): ``r <- (-M(r))^-1 (d(r) + s max d(r))``
        with ``M(r)`` and ``d(r)`` taken over the current box (``s`` =
        :data:`INVARIANT_SLACK` keeps the condition strict on rows without a
        disturbance), until ``M(r) r + d(r) <= 0`` holds. Then the largest multiple of
        it among :data:`INVARIANT_SCALES` that still passes is taken: a larger target
        for the return tubes. Every box returned passes :meth:`_holds`."""
        for b, cached in self._inv:
            if b is bound:
                return cached
        out = None
        r0 = self._smallest_invariant(bound)
        if r0 is not None:
            for s in INVARIANT_SCALES:
                zhi = s * r0
                cand = self._fits(zhi)
                if cand is not None and self._holds(bound, zhi):
                    out = cand
                    break
        if out is not None:
            out = self._seeded_invariant(bound, out)
            self._last_seeded = out[0]
        # the bound objects are kept with their result so that an id is never reused
        self._inv = [*self._inv[-7:], (bound, out)]
        return out

    def _fits(self, r):
        """``(r, x_lo, x_hi)`` when the box ``[-r, r]`` (coordinates ``z``) lies in the safe
        box and avoids the unsafe boxes, else None."""
        xlo, xhi = self._x_box(-r[None], r[None])
        xlo, xhi = xlo[0], xhi[0]
        if not (np.all((xlo >= self.safe.lo) & (xhi <= self.safe.hi))
                and not intersects_any(xlo[None], xhi[None], self.unsafe)[0]):
            return None
        return r, xlo, xhi

    def _seeded_invariant(self, bound, best):
        """A larger target than ``best`` (``(r, x_lo, x_hi)``, certified), when one holds.

        A state the band does not reach (the boat's ``y``: the current pushes along ``x``
        only) keeps the smallest box tiny along it, and every return must then converge to
        it. For each state ``j`` and ``k`` in :data:`SEED_SHARES` (largest first), the
        fixed point of :meth:`invariant_box`'s iteration is taken with a fictitious extra
        disturbance ``c |T| e_j`` on the face condition (``c`` from the linear estimate so
        that the box reaches ``k`` times ``j``'s ``state_scale``): a box wide along ``j``
        and only as wide elsewhere as the band over it needs, with a strict margin on every
        face. Each box kept passes :meth:`_holds` and :meth:`_fits`; the one of the largest
        ``sum_j log(half-width_j / state_scale_j)`` is returned. The last bound's box is
        tried first: when it holds under this bound too it is returned without a search."""
        n = self.system.n
        sc = np.asarray(getattr(self.safety, "state_scale", np.ones(n)), float)

        def size(c):
            return float(np.sum(np.log(np.maximum(0.5 * (c[2] - c[1]), 1e-300) / sc)))

        out, top = best, size(best)
        last = self._last_seeded
        if last is not None:
            # the last bound's seeded box, when it still holds under this one (the GP
            # changes a little per step): no search
            cand = self._fits(last)
            if cand is not None and size(cand) > top and self._holds(bound, last):
                return cand
        cond = self._box_condition(bound, best[0])
        if cond is None:
            return best
        for j in range(n):
            try:
                v = -np.linalg.solve(cond[0], self.Ta[:, j])
            except np.linalg.LinAlgError:
                continue
            ext = (self.Va @ v)[j]
            if not (np.isfinite(ext) and ext > 0):
                continue
            for k in SEED_SHARES:
                if 0.5 * (best[2][j] - best[1][j]) >= k * sc[j]:
                    break
                r = self._fixed_point(bound, best[0], self.Ta[:, j] * (k * sc[j] / ext))
                cand = None if r is None else self._fits(r)
                if cand is not None and self._holds(bound, r):
                    if size(cand) > top:
                        out, top = cand, size(cand)
                    break
        return out

    def _fixed_point(self, bound, r, extra=None) -> np.ndarray | None:
        """:meth:`_smallest_invariant`'s iteration from ``r`` (``r`` only grows), with
        ``extra`` (``(n,)``, ``>= 0``) added to the face condition's disturbance."""
        extra = 0.0 if extra is None else extra
        for _ in range(80):
            cond = self._box_condition(bound, r)
            if cond is None:
                return None
            m, d = cond
            if np.max(np.linalg.eigvals(m).real) >= 0:
                return None
            if _box_inward(m, d + extra, r):
                return r
            try:
                r_new = -np.linalg.solve(m, d + extra + INVARIANT_SLACK * np.max(d) + 1e-12)
            except np.linalg.LinAlgError:
                return None
            if np.any(r_new <= 0) or not np.all(np.isfinite(r_new)):
                return None
            if np.all(r_new <= r):
                # settled without a strict margin: more rounds change nothing
                return None
            r = np.maximum(r_new, r)
        return None

    def _smallest_invariant(self, bound) -> np.ndarray | None:
        """The fixed point of :meth:`invariant_box`, or None when the iteration diverges
        (``M`` not Hurwitz, the box leaving the law's domain, or no convergence)."""
        return self._fixed_point(bound, np.full(self.system.n, 1e-6))

    def _inward(self, bound, r, splits: int = FACE_SPLITS) -> bool:
        """Nagumo's condition on the box ``[-r, r]`` (coordinates ``z``): on every face the
        field points inwards for every admissible ``w``. Each face is cut into ``splits``
        parts along every other coordinate and bounded by the mean-value form on each part
        (the linear part is exact on any part, the nonlinear remainder shrinks with it)."""
        n = self.system.n
        grid = np.stack(np.meshgrid(*[np.arange(splits)] * (n - 1), indexing="ij"), -1)
        grid = grid.reshape(-1, n - 1)
        width = 2 * r / splits
        flo, fhi, comp, sign = [], [], [], []
        for i in range(n):
            others = [j for j in range(n) if j != i]
            lo = np.empty((len(grid), n))
            hi = np.empty((len(grid), n))
            lo[:, others] = -r[others] + grid * width[others]
            hi[:, others] = lo[:, others] + width[others]
            for sg, face in ((1.0, -r[i]), (-1.0, r[i])):
                lo_f, hi_f = lo.copy(), hi.copy()
                lo_f[:, i] = hi_f[:, i] = face
                flo.append(lo_f)
                fhi.append(hi_f)
                comp.append(np.full(len(grid), i))
                sign.append(np.full(len(grid), sg))
        flo, fhi = np.vstack(flo), np.vstack(fhi)
        comp, sign = np.concatenate(comp), np.concatenate(sign)
        g_lo, g_hi, valid = self._mv_component(bound, flo, fhi, comp)
        worst = np.where(sign > 0, g_lo, -g_hi)
        return bool(np.all(valid) and np.all(worst >= 0))

    def _mv_component(self, bound, zlo, zhi, comp):
        """Bounds of ``G_c(z, w) = (T F(x_e + V z, w))_c`` over boxes ``[zlo, zhi]`` (one
        component ``c = comp[k]`` per box) and every ``w`` in the bound: the mean-value
        form around the box's centre (Jacobian in ``z`` from centred variables), with the
        law's sample-and-hold error and the model residual added. Returns
        ``(lower, upper, valid)``."""
        _, _, wlo, whi, valid, jgc, jgr, jwc, jwr, res = self._linearised(bound, zlo, zhi)
        rows = np.arange(len(comp))
        jg = np.abs(jgc[rows, comp]) + jgr[rows, comp]
        jwg = np.abs(jwc[rows, comp]) + jwr[rows, comp]
        t_c, ta_c = self.T[comp], self.Ta[comp]
        zc, zr = 0.5 * (zlo + zhi), 0.5 * (zhi - zlo)
        wc, wr = 0.5 * (wlo + whi), 0.5 * (whi - wlo)
        xc = np.where(valid[:, None], self.x_e + zc @ self.V.T, self.x_e)
        gc = np.einsum("mi,mi->m", t_c, self._field(xc, wc))
        spread = (np.einsum("mk,mk->m", jg, zr) + np.einsum("mk,mk->m", jwg, wr)
                  + np.einsum("mi,mi->m", ta_c, res))
        pad = PAD * (1.0 + np.abs(gc) + spread)
        return gc - spread - pad, gc + spread + pad, valid

    STALL_WINDOW = 20
    """Sub-steps of ``tau`` (as time) over which a return tube's approach to the
    invariant box is measured to refuse, early, one that would not arrive within
    ``t_max``."""

    STALL_MARGIN = 2.0
    """A tube is refused as stalled only when it would not arrive even at this many times
    its measured rate of approach (the approach is measured on nodes up to
    ``TAU_GROWTH tau`` apart)."""

    TAU_GROWTH = 2.0
    """Longest sub-step of a terminal return tube, in ``tau``s (:meth:`_certify_law`)."""

    @staticmethod
    def _excess(zlo, zhi, r_inv) -> np.ndarray:
        """How far each box ``[zlo, zhi]`` pokes out of ``[-r_inv, r_inv]``, relative to
        ``r_inv``, its worst face (0 inside)."""
        out = np.maximum(zhi - r_inv, 0.0) + np.maximum(-r_inv - zlo, 0.0)
        return np.max(out / np.maximum(r_inv, 1e-12), axis=1)

    def _substep(self, bound, zl, zh, tau, short=None):
        """One sub-step of the face-wise tube from the boxes ``[zl, zh]`` (coordinates
        ``z``), of ``tau`` (a number, or one per box, shape ``(N, 1)``): verified slopes
        ``(fa, fb)`` with their enclosure. Returns ``(ok, fa, fb, x_lo, x_hi, valid)``,
        ``ok`` where slopes were verified, ``x_lo, x_hi`` the enclosure's ``x`` hull. The
        slopes are grown for 10 rounds at most, 3 for the boxes in ``short``; each box's
        result depends on that box alone."""
        short = np.zeros(len(zl), bool) if short is None else np.asarray(short, bool)
        zero = np.zeros_like(zl)
        a0, b0, *_ = self._slopes(bound, zl, zh, zero, zero, 0.0)
        # widened by half the rate at which the box grows (none when it shrinks: faces
        # moving towards each other need no margin beyond the 10 %)
        spread = np.maximum(b0 - a0, 0.0)
        a = a0 - 0.5 * spread - 0.1 * np.abs(a0) - 1e-6
        b = b0 + 0.5 * spread + 0.1 * np.abs(b0) + 1e-6
        # first guess: the slopes on the start box, widened; verified and grown below
        ok = np.zeros(len(zl), bool)
        fa, fb = a.copy(), b.copy()
        f_xlo, f_xhi = self._x_box(zl, zh)
        f_valid = np.ones(len(zl), bool)

        def take(rows, src, a_, b_, xlo_, xhi_, valid_):
            """Verified slopes for ``rows``, with their enclosure (from ``src``)."""
            fa[rows], fb[rows] = a_[src], b_[src]
            f_xlo[rows], f_xhi[rows] = xlo_[src], xhi_[src]
            f_valid[rows] = valid_[src]

        for it in range(10):
            gl, gu, _, _, xlo, xhi, valid = self._slopes(bound, zl, zh, a, b, tau)
            # a box of ``short`` is out after its third round, whatever the others need
            good = (~ok & ~(short & (it > 2)) & np.all(gl >= a, axis=1)
                    & np.all(gu <= b, axis=1))
            if good.any():
                take(good, good, a, b, xlo, xhi, valid)
                ok |= good
            if np.all(ok | (short & (it >= 2))):
                break
            grow_a = gl < a
            grow_b = gu > b
            a = np.where(grow_a, gl - 0.2 * np.abs(gl - a) - 1e-9, a)
            b = np.where(grow_b, gu + 0.2 * np.abs(gu - b) + 1e-9, b)
        # one contraction: the verified bounds as the next slopes, verified again
        gl, gu, *_ = self._slopes(bound, zl, zh, fa, fb, tau)
        gl2, gu2, _, _, xlo2, xhi2, valid2 = self._slopes(bound, zl, zh, gl, gu, tau)
        tight = ok & np.all(gl2 >= gl, axis=1) & np.all(gu2 <= gu, axis=1)
        take(tight, tight, gl, gu, xlo2, xhi2, valid2)
        # Faces that move towards each other (a contracting box) overshoot: the bound
        # over the band a face sweeps falls as the slope grows, so the bounds gl of
        # valid slopes verify slopes beyond the best valid ones and gl2 = bound(gl)
        # falls back below them. gl2 is then tried as a whole, verified again.
        rest = np.flatnonzero(ok & ~tight)
        if len(rest):
            gl3, gu3, _, _, xlo3, xhi3, valid3 = self._slopes(
                bound, zl[rest], zh[rest], gl2[rest], gu2[rest],
                tau[rest] if np.ndim(tau) else tau)
            good = (np.all(gl3 >= gl2[rest], axis=1) & np.all(gu3 <= gu2[rest], axis=1)
                    & np.all(gl2[rest] >= fa[rest], axis=1)
                    & np.all(gu2[rest] <= fb[rest], axis=1))
            take(rest[good], good, gl2[rest], gu2[rest], xlo3, xhi3, valid3)
        return ok, fa, fb, f_xlo, f_xhi, f_valid

    def _certify_law(self, bound, lo, hi, *, tau=None, k_max=None,
                     terminal=True, rank=None) -> list[ReturnCertificate]:
        """The feedback law's certificates (``terminal``: the tube must reach the invariant
        box and avoid the unsafe boxes), or, without ``terminal``, just its sound tube
        over ``k_max`` sub-steps of ``tau``. ``rank`` (see :meth:`certify`): stop once
        a box of the best rank still open is certified.

        A terminal tube's sub-step adapts (:data:`TAU_GROWTH`): it doubles, up to
        ``TAU_GROWTH`` times ``tau``, after a sub-step that every box passed, and a
        sub-step that a box fails at more than ``tau`` is done again at half of it, so a
        box is refused only at ``tau`` itself. Every sub-step's enclosure is verified for
        the sub-step it covers, whatever its length: the tube is sound for any schedule."""
        n = self.system.n
        n_box = len(lo)
        inv = self.invariant_box(bound) if terminal else None
        if terminal and inv is None:
            return [_failed(n, "no forward-invariant box of the safety law fits the safe box "
                               "under the current bound") for _ in range(n_box)]
        r_inv = inv[0] if terminal else None
        # periodic components (the quadrotor's roll): certify the box shifted by the
        # multiple of the period nearest its centre
        shift = np.zeros((n_box, n))
        for i, period in getattr(self.safety, "periodic", ()):
            shift[:, i] = period * np.round(0.5 * (lo[:, i] + hi[:, i]) / period)
        xlo0, xhi0 = lo - shift, hi - shift
        c = 0.5 * (xlo0 + xhi0) - self.x_e
        r = 0.5 * (xhi0 - xlo0)
        zc = c @ self.T.T
        zr = r @ self.Ta.T
        zlo, zhi = zc - zr, zc + zr
        base = self.tau if tau is None else float(tau)
        k_max = int(np.ceil(self.t_max / base)) if k_max is None else int(k_max)
        t_end = k_max * base
        top = base * (self.TAU_GROWTH if terminal else 1.0)
        step = np.full(n_box, base)  # each box's next sub-step
        now = np.zeros(n_box)
        # each box's tube: node times, node boxes and the enclosures between them
        times = [[0.0] for _ in range(n_box)]
        nodes = [[(xlo0[i], xhi0[i])] for i in range(n_box)]
        encs: list[list] = [[] for _ in range(n_box)]
        active = np.ones(n_box, bool)
        done = np.zeros(n_box, bool)
        reason = np.array([""] * n_box, dtype=object)
        # a box already inside the invariant box needs no tube
        if terminal:
            inside = np.all((zlo >= -r_inv) & (zhi <= r_inv), axis=1)
            done |= inside
            active &= ~inside
            e0 = self._excess(zlo, zhi, r_inv)
            excess = [[float(e0[i])] for i in range(n_box)]
        while True:
            active &= now < t_end - 1e-9 * base
            if not active.any():
                break
            ia = np.flatnonzero(active)
            zl, zh = zlo[ia], zhi[ia]
            tau_k = np.minimum(step[ia], t_end - now[ia])
            longer = tau_k > base * (1.0 + 1e-9)
            ok, fa, fb, f_xlo, f_xhi, f_valid = self._substep(bound, zl, zh, tau_k[:, None],
                                                              short=longer)
            nlo = zl + tau_k[:, None] * fa
            nhi = zh + tau_k[:, None] * fb
            bad_inv = np.any(nlo > nhi, axis=1)
            ex_lo, ex_hi = f_xlo + shift[ia], f_xhi + shift[ia]
            hit = intersects_any(ex_lo, ex_hi, self.unsafe) if terminal else np.zeros(len(ia), bool)
            fail = ~ok | ~f_valid | bad_inv | hit
            # a box that fails a longer sub-step does it again at half of it: only a
            # sub-step of tau itself refuses
            again = longer & fail
            step[ia[again]] = np.maximum(base, 0.5 * tau_k[again])
            moved = ~again
            t_next = now[ia] + tau_k
            for j in np.flatnonzero(moved & fail):
                reason[ia[j]] = (
                    "no enclosure verified for a return sub-step" if not ok[j] else
                    "the return leaves the law's domain (its model's domain, or an input "
                    "leaves U)" if not f_valid[j] else
                    "the return tube inverted" if bad_inv[j] else
                    f"the return tube meets an unsafe box at t = {t_next[j]:.2f} s"
                )
            active[ia[moved & fail]] = False
            adv = moved & ~fail
            ra = ia[adv]
            step[ra] = np.minimum(top, 2.0 * tau_k[adv])
            now[ra] = t_next[adv]
            zlo[ra], zhi[ra] = nlo[adv], nhi[adv]
            xn_lo, xn_hi = self._x_box(nlo[adv], nhi[adv])
            enc_lo, enc_hi = ex_lo[adv], ex_hi[adv]  # the enclosures, shifted back
            for j, i in enumerate(ra):
                times[i].append(float(now[i]))
                nodes[i].append((xn_lo[j], xn_hi[j]))
                encs[i].append((enc_lo[j], enc_hi[j]))
            if not terminal:
                continue
            arrived = np.all((nlo[adv] >= -r_inv) & (nhi[adv] <= r_inv), axis=1)
            done[ra[arrived]] = True
            active[ra[arrived]] = False
            ex = self._excess(zlo[ra], zhi[ra], r_inv)
            for j, i in enumerate(ra):
                excess[i].append(float(ex[j]))
                if active[i] and self._stalled(times[i], excess[i], t_end):
                    reason[i] = (f"the return did not reach the invariant box: its tube "
                                 f"stalls outside it (extrapolated, not within "
                                 f"{self.t_max:g} s)")
                    active[i] = False
            if rank is not None and done.any():
                open_ = done | active
                if open_.any() and done[open_ & (rank == rank[open_].min())].any():
                    reason[active] = NOT_NEEDED
                    active[:] = False
        if not terminal:
            done |= ~np.array([bool(r) for r in reason])
        out = []
        for i in range(n_box):
            if not done[i]:
                out.append(_failed(n, reason[i] or f"the return did not reach the invariant "
                                                    f"box within {self.t_max:g} s"))
                continue
            sh = shift[i]
            final = Box(inv[1] + sh, inv[2] + sh) if terminal else None
            e = np.zeros((0, n))
            out.append(ReturnCertificate(
                True, "", np.array(times[i]),
                np.array([b[0] for b in nodes[i]]) + sh, np.array([b[1] for b in nodes[i]]) + sh,
                np.array([b[0] for b in encs[i]]) if encs[i] else e,
                np.array([b[1] for b in encs[i]]) if encs[i] else e, final,
            ))
        return out

    def _stalled(self, times, excess, t_end) -> bool:
        """Whether a tube (its node ``times`` and their ``excess``) whose approach to the
        invariant box, extrapolated linearly from its worst over the last
        ``STALL_WINDOW`` sub-steps of ``tau`` (as time) at ``STALL_MARGIN`` times its
        rate, would not arrive by ``t_end``:
        refused now (refusing is sound; the approach of a contracting tube slows, it
        does not speed up, unless the closed loop oscillates)."""
        window = self.STALL_WINDOW * self.tau
        now = times[-1]
        if now < window - 1e-9 * self.tau or excess[-1] <= 0:
            return False
        first = int(np.searchsorted(times, now - window - 1e-9 * self.tau))
        rate = (max(excess[first:]) - excess[-1]) / (now - times[first])
        return self.STALL_MARGIN * rate * (t_end - now) < excess[-1]

    # -- brakes -------------------------------------------------------------------------
    def _certify_brake(self, bound, lo, hi) -> list[ReturnCertificate]:
        """All boxes at once: the bound of ``g`` is queried for every box's stopping region
        together, until each region is self-consistent (its bound lies inside the one its
        stopping distance assumed)."""
        n = self.system.n
        brake = self.safety
        gi = list(self.system.gp_inputs)
        n_box = len(lo)
        res = None
        if self.residual is not None:
            # the MuJoCo car's residual is relative to the speed (models/README.md)
            res = (float(self.residual[3]), float(max(self.residual[0], self.residual[1])))
        # the residual may carry the speed across zero (|v_{k+1}| <= w |v_k| + r_v h |v_k|):
        # the swept region reckons with a reversal whenever w_lo - r_v h < 0
        rev = 0.0 if res is None else res[0] * brake.h
        v_max = np.maximum(np.abs(lo[:, 3]), np.abs(hi[:, 3]))
        w_lo, w_hi = (np.asarray(v, float)[:, 0] for v in bound.box_bounds(lo[:, gi], hi[:, gi]))
        out: list = [None] * n_box
        state: list = [None] * n_box
        todo = np.arange(n_box)
        for _ in range(6):
            if not len(todo):
                break
            reg_lo = np.empty((len(todo), n))
            reg_hi = np.empty((len(todo), n))
            keep = []
            for j, i in enumerate(todo):
                speeds = brake.stopping(v_max[i], w_lo[i], w_hi[i], res)
                if speeds is None:
                    out[i] = _failed(n, f"the brake cannot be shown to stop with g in "
                                        f"[{w_lo[i]:.3g}, {w_hi[i]:.3g}]")
                    reg_lo[j], reg_hi[j] = lo[i], hi[i]
                    continue
                per = brake.h * speeds * (1.0 + (0.0 if res is None else res[1]))
                reg_lo[j], reg_hi[j] = self._swept(lo[i], hi[i], per, w_lo[i] - rev, np.sum(per))
                state[i] = (speeds, per, reg_lo[j], reg_hi[j])
                keep.append(j)
            keep = np.array(keep, int)
            if not len(keep):
                break
            nlo, nhi = (np.asarray(v, float)[:, 0]
                        for v in bound.box_bounds(reg_lo[keep][:, gi], reg_hi[keep][:, gi]))
            nxt = []
            for j, a, b in zip(keep, nlo, nhi):
                i = todo[j]
                if a >= w_lo[i] and b <= w_hi[i]:
                    out[i] = self._brake_certificate(lo[i], hi[i], w_lo[i] - rev, *state[i])
                else:
                    w_lo[i], w_hi[i] = min(w_lo[i], a), max(w_hi[i], b)
                    nxt.append(i)
            todo = np.array(nxt, int)
        for i in todo:
            out[i] = _failed(n, "the brake's stopping region did not settle")
        return out

    def _brake_certificate(self, lo, hi, w_lo, speeds, per, region_lo, region_hi):
        n = self.system.n
        if intersects_any(region_lo[None], region_hi[None], self.unsafe)[0]:
            return _failed(n, "the car's stopping region meets an unsafe box")
        # boxes at the step ends: travelled so far along the frozen heading
        k = len(per)
        cum = np.concatenate([[0.0], np.cumsum(per[:-1])])
        nodes = [self._swept(lo, hi, per, w_lo, c) for c in cum]
        nodes_lo = np.array([b[0] for b in nodes])
        nodes_hi = np.array([b[1] for b in nodes])
        nodes_lo[0], nodes_hi[0] = lo, hi
        vb = speeds[:k]
        nodes_lo[1:, 3], nodes_hi[1:, 3] = -vb[1:], vb[1:]
        enc_lo = np.repeat(region_lo[None], k - 1, 0)
        enc_hi = np.repeat(region_hi[None], k - 1, 0)
        return ReturnCertificate(True, "", self.safety.h * np.arange(k), nodes_lo, nodes_hi,
                                 enc_lo, enc_hi, Box(region_lo, region_hi))

    @staticmethod
    def _swept(lo, hi, per, w_lo, dist):
        """The box holding a brake's states after travelling at most ``dist`` (m) from
        ``[lo, hi]`` along the frozen heading: forward in the sign of ``v``, and backward
        only as far as the steps after the first may carry it when the band lets ``g``
        go below 0 (the speed can then change sign, with ``|v_{k+1}| <= |w_lo| |v_k|``)."""
        back = float(min(dist, np.sum(per[1:]))) if w_lo < 0 else 0.0
        s_lo = -back if lo[3] >= 0 else -dist
        s_hi = dist if hi[3] > 0 else back
        clo, chi = _cos_sin_range(lo[2], hi[2], "cos")
        slo, shi = _cos_sin_range(lo[2], hi[2], "sin")
        dx_lo, dx_hi = imul(np.array(s_lo), np.array(s_hi), np.array(clo), np.array(chi))
        dy_lo, dy_hi = imul(np.array(s_lo), np.array(s_hi), np.array(slo), np.array(shi))
        r_lo, r_hi = lo.copy(), hi.copy()
        r_lo[0] += float(dx_lo)
        r_hi[0] += float(dx_hi)
        r_lo[1] += float(dy_lo)
        r_hi[1] += float(dy_hi)
        v_max = max(abs(lo[3]), abs(hi[3]))
        r_lo[3] = min(lo[3], 0.0) if w_lo >= 0 else -v_max
        r_hi[3] = max(hi[3], 0.0) if w_lo >= 0 else v_max
        return r_lo, r_hi

    # -- brakes generated from a declared model ------------------------------------------
    def _certify_settle(self, bound, lo, hi, sets: bool = True) -> list[ReturnCertificate]:
        """The stopping regions of a :class:`~safemm.autobrake.BrakeLaw`
        (:func:`safemm.settle.settle`): certified when every region avoids the unsafe
        boxes (``sets``; without, only that the brake stops); the certificate's ``final``
        is the regions' hull (every state after the box)."""
        from safemm.settle import settle

        n = self.system.n
        got = settle(self.safety, bound, lo, hi, unsafe=self.unsafe if sets else None,
                     sampling_gain=self._sampling_gain, residual=self.residual)
        out = []
        e = np.zeros((0, n))
        for i, (why, rlo, rhi) in enumerate(got):
            if why:
                out.append(_failed(n, why))
                continue
            final = Box(np.minimum(rlo.min(axis=0), lo[i]), np.maximum(rhi.max(axis=0), hi[i]))
            out.append(ReturnCertificate(True, "", np.zeros(1), lo[i][None], hi[i][None], e, e,
                                         final))
        return out

    def tube(self, bound, x, t: float) -> tuple[np.ndarray, np.ndarray] | None:
        """A sound box of the states ``t`` seconds after the point ``x`` under a feedback
        law (no invariance required), or None when the tube cannot be computed. For a
        generated brake (``settles``) the hull of its stopping regions, which holds every
        state after ``x`` whatever ``t``."""
        if self.kind == "settle":
            got = self._certify_settle(bound, np.asarray(x, float)[None],
                                       np.asarray(x, float)[None], sets=False)[0]
            return (got.final.lo, got.final.hi) if got.certified else None
        if self.kind != "law":
            raise TypeError("tube() is for feedback laws; a brake's step is a held input")
        k = max(1, int(np.ceil(t / self.tau)))
        x = np.asarray(x, float)[None]
        c = self._certify_law(bound, x, x, tau=t / k, k_max=k, terminal=False)[0]
        if not c.certified or len(c.t) != k + 1:
            return None
        return c.lo[-1], c.hi[-1]

    # -- entry point --------------------------------------------------------------------
    @property
    def ranks(self) -> bool:
        """Whether :meth:`certify` takes ``rank`` (a feedback law's proofs)."""
        return self.kind == "law"

    def certify(self, bound: DisturbanceBound, lo, hi, *, rank=None) -> list[ReturnCertificate]:
        """Certificates of the boxes ``[lo, hi]`` (shape ``(N, n)``).

        ``rank`` (``(N,)`` integers, a feedback law only): the caller needs one certified
        box of the best rank that can be certified. Proofs stop as soon as a box is
        certified whose rank is the best among the boxes still open (certified or still
        being proved); the boxes then unproved are returned uncertified with the reason
        :data:`NOT_NEEDED` (not counted in :attr:`reasons`)."""
        lo = np.atleast_2d(np.asarray(lo, float))
        hi = np.atleast_2d(np.asarray(hi, float))
        n = self.system.n
        if lo.shape != hi.shape or lo.shape[1] != n:
            raise ValueError(f"boxes must have shape (N, {n}), got {lo.shape} and {hi.shape}")
        if np.isnan(lo).any() or np.isnan(hi).any() or np.any(lo > hi):
            raise ValueError("boxes must be ordered and free of NaN")
        out: list[ReturnCertificate | None] = [None] * len(lo)
        finite = np.all(np.isfinite(lo) & np.isfinite(hi), axis=1)
        for i in np.flatnonzero(~finite):
            out[i] = _failed(n, "the box is unbounded")
        if rank is not None:
            rank = np.asarray(rank)
            if rank.shape != (len(lo),) or not np.issubdtype(rank.dtype, np.integer):
                raise ValueError(f"rank must be {len(lo)} integers, one per box, got shape "
                                 f"{rank.shape} of {rank.dtype}")
            if self.kind != "law":
                raise TypeError("rank is for a feedback law's proofs; a brake's are not "
                                "stepped")
        idx = np.flatnonzero(finite)
        if len(idx):
            if self.kind == "law":
                r = None if rank is None else rank[idx]
                got = self._certify_law(bound, lo[idx], hi[idx], rank=r)
            elif self.kind == "settle":
                got = self._certify_settle(bound, lo[idx], hi[idx])
            else:
                got = self._certify_brake(bound, lo[idx], hi[idx])
            for i, c in zip(idx, got):
                out[i] = c
        from safemm.reasons import kind

        for c in out:  # the reasons counted by kind (safemm.reasons), for the run's summary
            if not c.certified and c.reason != NOT_NEEDED:
                k = kind(c.reason)
                self.reasons[k] = self.reasons.get(k, 0) + 1
        return out


def _cos_sin_range(lo: float, hi: float, which: str) -> tuple[float, float]:
    """Range of ``cos`` or ``sin`` over ``[lo, hi]``."""
    from safemm.interval import _cos_range, _sin_range

    fn = _cos_range if which == "cos" else _sin_range
    a, b = fn(np.array([lo]), np.array([hi]))
    return float(a[0]), float(b[0])


def certify_return(system, pi_safe, bound: DisturbanceBound, box: Box, *, unsafe=(),
                   safe: Box | None = None, residual=None, tau: float = 0.05,
                   t_max: float = 10.0) -> ReturnCertificate:
    """Prove that ``pi_safe`` keeps every state of ``box`` out of every unsafe box for all
    future time (Assumption 1 from ``box``), for every unknown function inside ``bound``.

    Parameters
    ----------
    system : System
    pi_safe : callable
        A safety controller of :mod:`safemm.safety`.
    bound : DisturbanceBound
        Current bounds of the unknown function (e.g. the GP's certified tables).
    box : Box
        The states to certify (e.g. a plan's final box).
    unsafe : tuple of Box
    safe : Box, optional
        Safe box in which a feedback law's invariant box must lie (default: unbounded).
    residual : array_like, optional
        Model-error bound (see :class:`ReturnCertifier`).
    tau, t_max : float
        Sub-step and longest return (s).

    Returns
    -------
    ReturnCertificate
        Truthy when certified; its ``lo, hi, enc_lo, enc_hi, final`` hold every future
        state. See the module docstring for the method and why it is sound.
    """
    if not isinstance(box, Box):
        raise TypeError(f"box must be a Box, got {type(box).__name__}")
    if box.dim != system.n:
        raise ValueError(f"box has {box.dim} components, the {system.name} has {system.n}")
    if safe is None:
        safe = Box(np.full(system.n, -np.inf), np.full(system.n, np.inf))
    cert = ReturnCertifier(system, pi_safe, unsafe, safe, residual=residual, tau=tau, t_max=t_max)
    return cert.certify(bound, box.lo[None], box.hi[None])[0]
