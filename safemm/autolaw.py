"""A station-keeping law generated from a declared model (``[safety] controller = "auto"``).

A user who declares ``f(x, u, w)`` with :func:`safemm.declare.declare` need not design a
safety law: :func:`auto_law` builds one from the model and the run's first GP mean,

1. **Target** ``x_e``: ``[safety] target`` if given (all ``n`` states, or one value per
   *position-like* state, whose unit has no ``/s``), else the safe box's centre on the
   position-like states and 0 on the velocity-like ones (units with ``/s``). It must lie
   in the safe box, outside every unsafe box.
2. **Feed-forward** ``w_ff``: the GP's mean of the unknown functions at ``x_e``.
3. **Equilibrium** ``(x_e, u_e)``: ``f(x_e, u_e, w_ff) = 0`` solved by bounded least
   squares for ``u_e`` in ``U`` and the velocity-like states (the position-like ones stay
   at the target; a target of all ``n`` states fixes them all); refused in one line when
   the smallest residual is not 0 (no input holds the system at rest there) or ``u_e``
   lies too near the edge of ``U`` for the feedback to act.
4. **Linearisation** with casadi at ``(x_e, u_e, w_ff)``: ``A = df/dx``, ``B = df/du``,
   ``B_w = df/dw``.
5. **LQR** (``scipy.linalg.solve_continuous_are``) with Bryson weights (``Q = diag(1 /
   s_i^2)``, ``s_i`` the state scale (a quarter of the safe box's width),
   ``R = diag(rho / r_j^2)``, ``r_j`` the input's
   half-range), the weights of the velocity-like states raised until the closed loop
   ``A - B K`` is *well damped*: every pole has ``|Im| <= DAMPING |Re|``. That is what the
   box certificate needs: in the closed loop's real modal coordinates a complex pair
   ``sigma +- i omega`` is the block ``[[sigma, omega], [-omega, sigma]]`` whose Metzler
   part ``[[sigma, |omega|], [|omega|, sigma]]`` is Hurwitz exactly when ``|omega| <
   |sigma|``, so the box embedding of :mod:`safemm.certify` contracts there.
6. **Smooth saturation inside U**: ``u = c + soft_clip(u_e - c - K (x - x_e), l, 0.8 l)``
   per input, ``c`` the centre of ``U`` and ``l = share`` times its half-range: the
   linear law exactly where ``|u - c| <= 0.8 l`` (which holds at ``x_e``), saturating
   smoothly beyond, so the law never leaves ``U``.

The law follows the law protocol of :mod:`safemm.safety` (``law``, ``closed_loop`` written
against ``ops``, so interval evaluation with :data:`~safemm.interval.DUAL_OPS` works,
``equilibrium``, ``w_nominal``, ``hold = "continuous"``, ``sample_dt``, ``state_scale``)
and exposes its design (``A``, ``B``, ``B_w``, ``K``, ``u_e``, ``u_center``, ``u_limit``;
:class:`ModalAutoLaw` also ``coordinates()``) for certificates that use them. It is
certified like any feedback law by :class:`~safemm.certify.ReturnCertifier`; a run takes,
of the designs :data:`CANDIDATES` (input weights, damping bound, coordinates), the one
its certifier certifies from the most probe states (:func:`tuned_auto_law`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import casadi as ca
import numpy as np
from scipy.linalg import solve_continuous_are
from scipy.optimize import least_squares

from safemm.box import Box
from safemm.interval import NUMPY_OPS, Dual

__all__ = ["AutoLaw", "ModalAutoLaw", "AutoLawError", "auto_law", "check_declared",
           "tuned_auto_law", "design", "probe_states", "velocity_like", "default_target",
           "CANDIDATES", "DAMPING", "SHARE", "KNEE"]

DAMPING = 0.8
"""Largest ``|Im| / |Re|`` of a closed-loop pole the design accepts (module docstring)."""
SHARE = 0.98
"""Share of each input's half-range the saturated law may use."""
KNEE = 0.8
"""Share of the saturation limit up to which the law is exactly linear."""
EQ_TOL = 1e-7
"""Largest ``|f(x_e, u_e, w_ff)|`` (relative to the state scale, per second) accepted as an
equilibrium."""


class AutoLawError(ValueError):
    """A law cannot be generated from the model; the message says why and what to change."""


def velocity_like(system) -> np.ndarray:
    """Which states are velocity-like: their unit has ``/s`` (``"m/s"``, ``"rad/s"``);
    the others are position-like. ``(n,)`` booleans."""
    return np.array(["/s" in u.replace(" ", "") for u in system.state_units], bool)


def default_target(system, safe: Box, x0) -> np.ndarray:
    """The default station point: the safe box's centre on the position-like states
    (the start's value where the safe box is unbounded), 0 on the velocity-like ones."""
    vel = velocity_like(system)
    c = np.where(np.isfinite(safe.lo) & np.isfinite(safe.hi), 0.5 * (safe.lo + safe.hi),
                 np.asarray(x0, float))
    return np.where(vel, 0.0, c)


def _target(system, scenario) -> np.ndarray:
    """``x_e`` of the scenario (module docstring, step 1)."""
    n = system.n
    vel = velocity_like(system)
    t = scenario.safety.target
    if t is None:
        return default_target(system, scenario.safe, scenario.x0)
    t = np.asarray(t, float)
    pos = np.flatnonzero(~vel)
    if len(t) == n:
        return t
    if len(t) == len(pos):
        x = np.zeros(n)
        x[pos] = t
        return x
    names = [system.state_names[i] for i in pos]
    raise AutoLawError(
        f"safety.target = {t.tolist()} has {len(t)} values; controller = 'auto' needs all "
        f"{n} states {list(system.state_names)} or the {len(pos)} position-like ones {names}"
    )


@dataclass(frozen=True, eq=False)
class AutoLaw:
    """A saturated LQR station-keeping law of a declared system (module docstring).
    Compared by identity."""

    system: object
    """The declared system (:class:`~safemm.declare.DeclaredSystem`)."""
    x_e: np.ndarray
    """Station point (state units), ``(n,)``."""
    u_e: np.ndarray
    """Equilibrium input, ``f(x_e, u_e, w_ff) = 0`` (input units), ``(m,)``."""
    w_ff: np.ndarray
    """Feed-forward of the unknown functions: the GP mean at ``x_e``, ``(p,)``."""
    K: np.ndarray
    """LQR gain (input units per state unit), ``(m, n)``: ``u = u_e - K (x - x_e)``
    before saturation."""
    A: np.ndarray
    """``df/dx`` at ``(x_e, u_e, w_ff)``, ``(n, n)`` (1/s)."""
    B: np.ndarray
    """``df/du`` there, ``(n, m)``."""
    B_w: np.ndarray
    """``df/dw`` there, ``(n, p)``."""
    input_box: Box
    """``U``."""
    sample_dt: float
    """Period at which the plant samples and holds the law (s)."""
    state_scale: tuple = field(default=())
    """Typical size of each state (state units): the LQR's Bryson scale, and the shape of
    the certified invariant box."""
    share: float = SHARE
    """Share of each input's half-range the law may use."""
    hold: str = "continuous"
    """A feedback law the plant samples every ``sample_dt``."""

    @property
    def equilibrium(self) -> np.ndarray:
        """The state the law holds under the feed-forward: ``x_e``."""
        return np.asarray(self.x_e, float)

    @property
    def w_nominal(self) -> np.ndarray:
        """The disturbance the law is designed around: ``w_ff``."""
        return np.asarray(self.w_ff, float)

    @property
    def u_center(self) -> np.ndarray:
        """Centre of ``U``, the saturation's centre."""
        return 0.5 * (self.input_box.lo + self.input_box.hi)

    @property
    def u_limit(self) -> np.ndarray:
        """Saturation limit per input around :attr:`u_center`: ``share`` of the
        half-range; the law is exactly linear within :data:`KNEE` of it."""
        return self.share * 0.5 * (self.input_box.hi - self.input_box.lo)

    @property
    def poles(self) -> np.ndarray:
        """Eigenvalues of the linear closed loop ``A - B K``."""
        return np.linalg.eigvals(self.A - self.B @ self.K)

    def law(self, x, ops):
        """The inputs on ``x`` (a sequence of ``n`` numbers, arrays or
        :class:`~safemm.interval.Dual`, evaluated with ``ops``): ``(u_1, ..., u_m)``."""
        c, lim = self.u_center, self.u_limit
        m = self.K.shape[0]
        if all(isinstance(v, Dual) for v in x):
            vs = _affine(x, -self.K, self.u_e - c + self.K @ self.x_e)
        else:
            dx = [x[j] - float(self.x_e[j]) for j in range(len(self.x_e))]
            vs = []
            for i in range(m):
                v = float(self.u_e[i] - c[i])
                for j, kij in enumerate(self.K[i]):
                    if kij != 0.0:
                        v = dx[j] * float(-kij) + v
                vs.append(v)
        out = []
        for i, v in enumerate(vs):
            knee = KNEE * float(lim[i])
            if isinstance(v, Dual) and np.all((v.lo >= -knee) & (v.hi <= knee)):
                out.append(v + float(c[i]))  # the soft clip is the identity there
            else:
                out.append(ops.soft_clip(v, float(lim[i]), knee) + float(c[i]))
        return tuple(out)

    def input_bounds(self, xlo, xhi):
        """The law over boxes ``[xlo, xhi]`` (``(N, n)``) without interval arithmetic:
        ``(u_lo, u_hi, |du/dx|)`` of shapes ``(N, m)``, ``(N, m)``, ``(N, m, n)``. The
        saturated input is ``sat(v) + c`` with ``v`` affine in ``x``, so its range is the
        saturation (monotone) of ``v``'s exact range, centre ``+-`` ``|K|`` times the
        half-widths, and its slope is at most ``|K|`` times the saturation's largest slope
        over that range (in ``(0, 1]``, falling with ``|v|`` beyond the knee)."""
        xlo, xhi = np.atleast_2d(xlo), np.atleast_2d(xhi)
        c, lim = self.u_center, self.u_limit
        vc = (self.u_e - c) - (0.5 * (xlo + xhi) - self.x_e) @ self.K.T
        vr = (0.5 * (xhi - xlo)) @ np.abs(self.K).T
        lo, hi = vc - vr, vc + vr
        knee = KNEE * lim
        # the saturation's largest slope over [lo, hi]: 1 where the range meets the
        # linear part, else at the end nearer it (the slope falls with |v|)
        near = np.maximum(np.minimum(np.abs(lo), np.abs(hi)), 0.0)
        near = np.where((lo <= 0.0) & (hi >= 0.0), 0.0, near)
        th = np.tanh(np.maximum(near - knee, 0.0) / (lim - knee))
        slope = np.where(near <= knee, 1.0, 1.0 - th * th)
        for i in range(len(c)):
            lo[:, i] = NUMPY_OPS.soft_clip(lo[:, i], float(lim[i]), float(knee[i]))
            hi[:, i] = NUMPY_OPS.soft_clip(hi[:, i], float(lim[i]), float(knee[i]))
        jua = (1.0 + 1e-12) * slope[:, :, None] * np.abs(self.K)[None]
        return lo + c, hi + c, jua

    def affine_clip(self):
        """The law as compiled certificates write it (:mod:`safemm._certify_kernel`):
        ``(K, v0, d, c, lim, knee)`` with input ``i`` equal to ``c_i + soft_clip(v0_i -
        (K x)_i, lim_i, knee_i)`` on boxes (``v0 = u_e - c + K x_e``, the identity inside
        the knee, as :meth:`law`), ``c_i + soft_clip(d_i - (K (x - x_e))_i, lim_i,
        knee_i)`` at points (``d = u_e - c``), and :meth:`input_bounds` as here."""
        c, lim = self.u_center, self.u_limit
        K = np.asarray(self.K, float)
        return (K, self.u_e - c + K @ np.asarray(self.x_e, float), self.u_e - c, c, lim,
                KNEE * lim)

    def open_loop(self, x, u, w, ops):
        """``x' = f(x, u, w)``: the declared field."""
        return self.system.field(list(x), list(u), list(w), ops)

    def closed_loop(self, x, w, ops):
        """``x' = f(x, pi(x), w)``: the declared field under this law."""
        return self.open_loop(x, self.law(x, ops), w, ops)

    def __call__(self, x) -> np.ndarray:
        u = self.law(list(np.asarray(x, float)), NUMPY_OPS)
        return np.clip(np.array([float(v) for v in u]), self.input_box.lo, self.input_box.hi)


def _affine(xs, a, base) -> list[Dual]:
    """``base_i + sum_j a_ij x_j`` (``a`` of shape ``(m, n)``) over
    :class:`~safemm.interval.Dual` values in one pass: the range and gradient of each term
    taken from the endpoint its coefficient's sign selects (exact for a linear map), then
    intersected with the mean-value form when the values carry centres
    (:meth:`~safemm.interval.Dual._new`), as the chain of ``*`` and ``+`` would."""
    a = np.asarray(a, float)
    base = np.asarray(base, float)
    pos, neg = np.maximum(a, 0.0), np.minimum(a, 0.0)
    lo_s, hi_s = np.stack([v.lo for v in xs]), np.stack([v.hi for v in xs])
    glo_s, ghi_s = np.stack([v.glo for v in xs]), np.stack([v.ghi for v in xs])
    # ranges of unbounded states overflow to -inf / +inf: the sound outward result
    with np.errstate(over="ignore"):
        lo = base[:, None] + pos @ lo_s + neg @ hi_s
        hi = base[:, None] + pos @ hi_s + neg @ lo_s
    glo = np.einsum("ij,jnv->inv", pos, glo_s) + np.einsum("ij,jnv->inv", neg, ghi_s)
    ghi = np.einsum("ij,jnv->inv", pos, ghi_s) + np.einsum("ij,jnv->inv", neg, glo_s)
    r = next((v.r for v in xs if v.r is not None), None)
    c = None
    if all(v.c is not None for v in xs):
        c = base[:, None] + a @ np.stack([v.c for v in xs])
    return [Dual(lo[i], hi[i], glo[i], ghi[i], None, r)._new(
        lo[i], hi[i], glo[i], ghi[i], None if c is None else c[i]) for i in range(len(a))]


@dataclass(frozen=True, eq=False)
class ModalAutoLaw(AutoLaw):
    """An :class:`AutoLaw` certified in its closed loop's real modal coordinates (without
    them, :class:`~safemm.certify.ReturnCertifier` searches coordinates from the
    eigenvectors; which certifies more depends on the system: :func:`tuned_auto_law`
    tries both)."""

    def coordinates(self) -> np.ndarray:
        """``T`` of the closed loop's real modal coordinates ``z = T (x - x_e)``: one row
        per real pole, two per complex pair (real and imaginary parts), each mode scaled
        to the state scale. There the linearisation is block diagonal with blocks ``[l]``
        and ``[[s, w], [-w, s]]`` whose Metzler parts are Hurwitz when ``|w| < |s|``
        (module docstring, step 5), so the box embedding contracts near ``x_e``."""
        from safemm.certify import real_eigenbasis

        lam, vec = np.linalg.eig(self.A - self.B @ self.K)
        sc = np.asarray(self.state_scale or np.ones(len(lam)), float)
        v = real_eigenbasis(lam, vec)
        v = v / np.max(np.abs(v) / sc[:, None], axis=0)
        return np.linalg.inv(v)


def _jacobians(system, x, u, w):
    """``(A, B, B_w)`` of the declared graph at a point (casadi)."""
    xs, us, ws = (ca.SX.sym(s, k) for s, k in (("x", system.n), ("u", system.m),
                                                ("w", system.p)))
    f = system.function(xs, us, ws)
    jac = ca.Function("autolaw_jacobians", [xs, us, ws],
                      [ca.jacobian(f, xs), ca.jacobian(f, us), ca.jacobian(f, ws)])
    a, b, bw = (np.array(ca.DM(v), float).reshape(s) for v, s in zip(
        jac(x, u, w), ((system.n, system.n), (system.n, system.m), (system.n, system.p))))
    return a, b, bw


def _equilibrium(system, x_t, free, w_ff, box: Box, scale):
    """``(x_e, u_e)``: ``u_e`` in ``U`` and the ``free`` states (the velocity-like ones,
    unless the target fixes all) with ``f(x_e, u_e, w_ff) = 0``, the other states at the
    target ``x_t`` (module docstring, step 3): bounded least squares from ``u`` at the
    centre of ``U`` and the free states at 0."""
    c = 0.5 * (box.lo + box.hi)
    m, free = system.m, np.flatnonzero(free)

    def split(v):
        x = np.array(x_t, float)
        x[free] = v[m:]
        return x, v[:m]

    def res(v):
        x, u = split(v)
        return system.f(x, u, w_ff) / scale

    lo = np.concatenate([box.lo, np.full(len(free), -np.inf)])
    hi = np.concatenate([box.hi, np.full(len(free), np.inf)])
    v0 = np.concatenate([c, np.zeros(len(free))])
    sol = least_squares(res, v0, bounds=(lo, hi), xtol=1e-15, ftol=1e-15, gtol=1e-15)
    r = res(sol.x)
    x_e, u_e = split(sol.x)
    if not np.all(np.isfinite(r)) or np.max(np.abs(r)) > EQ_TOL:
        i = int(np.argmax(np.abs(np.nan_to_num(r, nan=np.inf))))
        raise AutoLawError(
            f"controller = 'auto': no input in U holds the {system.name} at rest at the target "
            f"{np.round(x_t, 6).tolist()} under the GP mean w = {np.round(w_ff, 6).tolist()}: "
            f"the smallest |f| leaves {system.state_names[i]}' = {float(r[i] * scale[i]):.4g}; "
            "set [safety] target to a state where f(x, u, w) = 0 for some u in U"
        )
    lim = SHARE * 0.5 * (box.hi - box.lo)
    off = np.abs(u_e - c) / lim
    if np.any(off >= KNEE):
        j = int(np.argmax(off))
        raise AutoLawError(
            f"controller = 'auto': holding the {system.name} at the target needs "
            f"{system.input_names[j]} = {u_e[j]:.4g}, within {100 * (1 - KNEE):.0f} % of the "
            f"edge of U [{box.lo[j]:g}, {box.hi[j]:g}]: no authority is left for the feedback; "
            "move [safety] target or widen the input box"
        )
    return x_e, u_e


def _lqr(a, b, q, r):
    p = solve_continuous_are(a, b, q, r)
    return np.linalg.solve(r, b.T @ p)


def _damped(poles, damping: float) -> bool:
    # (damping 0: real poles, up to the eigensolver's rounding)
    return bool(np.all(poles.real < 0)
                and np.all(np.abs(poles.imag) <= (damping + 1e-9) * -poles.real))


def design(a, b, state_scale, input_range, velocity, rho: float = 1.0,
           damping: float = DAMPING, name: str = "auto"):
    """The LQR gain ``K`` (``(m, n)``) with well-damped poles (module docstring, step 5).

    ``Q = diag(1 / s^2)``, ``R = rho diag(1 / r^2)``; while a pole has ``|Im| > damping
    |Re|`` the velocity-like states' weights are multiplied by 4 (more damping), up to 12
    times, then the position-like ones divided by 4. Raises :class:`AutoLawError`, naming
    ``controller = name``, when the pair ``(A, B)`` is not stabilisable or no weights give
    well-damped poles."""
    s = np.asarray(state_scale, float)
    q0 = 1.0 / s ** 2
    r = rho * np.diag(1.0 / np.asarray(input_range, float) ** 2)
    vel = np.asarray(velocity, bool)
    if not vel.any():
        vel = np.ones_like(vel)
    last = None
    for k in range(25):
        q = q0 * np.where(vel, 4.0 ** min(k, 12), 1.0) * np.where(vel, 1.0, 0.25 ** max(k - 12, 0))
        try:
            gain = _lqr(a, b, np.diag(q), r)
        except (np.linalg.LinAlgError, ValueError) as exc:
            raise AutoLawError(
                f"controller = {name!r}: the linearisation at the target is not stabilisable "
                f"(the Riccati equation has no solution: {exc}); the system needs inputs that "
                "reach every state near the target, or a hand-written law"
            ) from exc
        poles = np.linalg.eigvals(a - b @ gain)
        last = poles
        if np.max(poles.real) >= -1e-6:
            raise AutoLawError(
                f"controller = {name!r}: the linearisation at the target is not stabilisable "
                f"(closed-loop poles {np.round(poles, 4).tolist()}); the system needs inputs "
                "that reach every state near the target, or a hand-written law"
            )
        if _damped(poles, damping):
            return gain
    raise AutoLawError(
        f"controller = {name!r}: no LQR weights gave well-damped poles (|Im| <= {damping} |Re|); "
        f"the last were {np.round(last, 4).tolist()}; write the law by hand"
    )


def _state_scale(system, scenario) -> np.ndarray:
    """A typical size per state: a quarter of the safe box's width where it is bounded,
    else 1 (state units)."""
    w = scenario.safe.hi - scenario.safe.lo
    return np.where(np.isfinite(w) & (w > 0), 0.25 * w, 1.0)


def check_declared(system, name: str) -> None:
    """Raise :class:`AutoLawError` (naming ``controller = name``) unless ``system`` is
    declared with :func:`safemm.declare.declare` and its ``f`` uses only operations a
    certified closed loop evaluates."""
    if not hasattr(system, "function") or not hasattr(system, "field"):
        raise AutoLawError(
            f"controller = {name!r} needs a system declared with safemm.declare.declare; "
            f"{system.name!r} is a {type(system).__name__}"
        )
    bad = system.field_unsupported() if hasattr(system, "field_unsupported") else []
    if bad:
        from safemm.declare import FIELD_OPS

        raise AutoLawError(
            f"controller = {name!r}: f of {system.name!r} uses {bad}, which a certified closed "
            f"loop cannot evaluate; rewrite f with {sorted(FIELD_OPS)}"
        )


def auto_law(system, scenario, gp, *, sample_dt: float = 0.01, rho: float = 1.0,
             damping: float = DAMPING, modal: bool = False) -> AutoLaw:
    """The ``[safety] controller = "auto"`` law of ``system`` in ``scenario`` (module
    docstring), fed forward with the GP's mean at the target.

    Raises
    ------
    AutoLawError
        In one line naming the value and what to change: a system that is not declared,
        a target outside the safe box or inside an unsafe one, no equilibrium input in
        ``U``, a linearisation that is not stabilisable.
    """
    check_declared(system, "auto")
    x_t = _target(system, scenario)
    full = scenario.safety.target is not None and len(scenario.safety.target) == system.n
    free = np.zeros(system.n, bool) if full else velocity_like(system)
    gi = list(system.gp_inputs)
    scale = _state_scale(system, scenario)
    box = scenario.input_box
    # the feed-forward at the target; the free states moved by the solve are re-read once
    w_ff = np.asarray(gp.predict(x_t[gi][None])[0], float).reshape(system.p)
    x_e, u_e = _equilibrium(system, x_t, free, w_ff, box, scale)
    if not np.allclose(x_e[gi], x_t[gi]):
        w_ff = np.asarray(gp.predict(x_e[gi][None])[0], float).reshape(system.p)
        x_e, u_e = _equilibrium(system, x_t, free, w_ff, box, scale)
    if not scenario.safe.contains(x_e):
        raise AutoLawError(
            f"controller = 'auto': the target {np.round(x_e, 6).tolist()} lies outside the safe "
            f"box {scenario.safe!r}; set [safety] target inside it"
        )
    for b in scenario.unsafe:
        if b.contains(x_e):
            raise AutoLawError(
                f"controller = 'auto': the target {np.round(x_e, 6).tolist()} lies in the "
                f"unsafe box {b!r}; set [safety] target outside it"
            )
    a, b, bw = _jacobians(system, x_e, u_e, w_ff)
    gain = design(a, b, scale, SHARE * 0.5 * (box.hi - box.lo), velocity_like(system), rho,
                  damping)
    cls = ModalAutoLaw if modal else AutoLaw
    return cls(system, x_e, u_e, w_ff, gain, a, b, bw, box, float(sample_dt),
               tuple(float(v) for v in scale))



CANDIDATES = tuple((rho, damping, modal) for modal in (False, True)
                   for rho, damping in ((1.0, DAMPING), (4.0, DAMPING), (1.0, 0.0), (4.0, 0.0),
                                        (16.0, 0.0), (16.0, DAMPING)))
"""``(rho, damping, modal)`` of the designs :func:`tuned_auto_law` compares: input
weights (larger: gentler gains, later saturation), the damping bound (0: real poles) and
the certificate's coordinates (:class:`ModalAutoLaw`, or the certifier's search)."""


def probe_states(law: AutoLaw, scenario) -> np.ndarray:
    """The states a design is scored on: the start, and points at rest on the segments
    from the target towards each face of the region explore plans may end in (the GP's
    domain on its inputs, the safe box on the other states) along every position-like
    state, at 1/4, 1/2 and 3/4 of the way, outside every unsafe box; ``(N, n)``."""
    system = law.system
    x_e = law.equilibrium
    lo, hi = scenario.safe.lo.copy(), scenario.safe.hi.copy()
    gi = list(system.gp_inputs)
    lo[gi], hi[gi] = scenario.gp.domain_lo, scenario.gp.domain_hi  # as planner.region
    pts = [np.asarray(scenario.x0, float)]
    for j in np.flatnonzero(~velocity_like(system)):
        for face in (lo[j], hi[j]):
            if not np.isfinite(face):
                continue
            for s in (0.25, 0.5, 0.75):
                x = x_e.copy()
                x[j] = x_e[j] + s * (face - x_e[j])
                if not any(b.contains(x) for b in scenario.unsafe):
                    pts.append(x)
    return np.array(pts)


def tuned_auto_law(system, scenario, gp, certify, *, sample_dt: float = 0.01):
    """The design of :data:`CANDIDATES` whose certificate holds from the most
    :func:`probe_states` (the first among equals): ``certify(law, states) -> (N,)``
    booleans (the run's :class:`~safemm.certify.ReturnCertifier` under its first bound;
    a design it cannot certify at all, e.g. whose box embedding does not contract,
    raises ``ValueError`` and is never taken). Returns ``(law, certified)``, ``certified``
    the probe count of the chosen design. Errors of the model (no equilibrium, not
    stabilisable) are raised at once."""
    best, best_n, errors, refused = None, -2, [], None
    for rho, damping, modal in CANDIDATES:
        try:
            law = auto_law(system, scenario, gp, sample_dt=sample_dt, rho=rho, damping=damping,
                           modal=modal)
        except AutoLawError as exc:
            if "well-damped" in str(exc):
                errors.append(exc)
                continue
            raise
        try:
            n_ok = int(np.sum(certify(law, probe_states(law, scenario))))
        except ValueError as exc:  # the certifier cannot treat this design at all
            n_ok, refused = -1, exc
        if n_ok > best_n:
            best, best_n = law, n_ok
        if n_ok == len(probe_states(law, scenario)):
            break  # every probe certified: no design can do better
    if best is None:
        raise errors[-1]
    if best_n < 0:
        raise AutoLawError(f"controller = 'auto': no design of safemm.autolaw.CANDIDATES can be "
                           f"certified: {refused}; write the law by hand or set [safety] "
                           "certify = false")
    return best, best_n
