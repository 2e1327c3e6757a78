"""A brake generated from a declared model (``[safety] controller = "auto-brake"``).

Where ``"auto"`` (:mod:`safemm.autolaw`) holds the system at one station, a brake stops
it wherever it is: the velocity-like states (units with ``/s``,
:func:`~safemm.autolaw.velocity_like`) are driven to 0 and the position-like ones are left
free. :func:`brake_law` builds it from the declared ``f``; it applies only to systems
that *can stop*:

1. **Rest input** ``u_r``: the input in ``U`` that holds the system at rest at one point
   (bounded least squares at the safe box's centre, the GP mean fed forward), then
   checked: ``f(p, 0, u_r, w)`` must simplify to 0 (casadi) for every position ``p`` and
   every value ``w`` of the unknown functions, or, where it does not simplify (a
   saturation), be 0 at random samples and then be proved 0 over each stopping region by
   the certificate (:func:`rest_refusal`). A system whose unknown
   acts at rest (a force field, a draught: ``v' = u + F(p)``) cannot be held at rest by
   any brake for every ``F`` in the GP band, and is refused in one line naming the state
   and the expression (use ``"auto"`` there).
2. **Gain**: LQR on the velocity-like subsystem ``(A_vv, B_v)`` of the linearisation at
   that point (:func:`~safemm.autolaw.design`, Bryson weights, any stable poles: step 4
   checks what the certificate needs), gentler until its fastest pole is within
   :data:`BANDWIDTH` of the plant's sampling rate; the position
   columns of ``K`` are 0, so an input that does not act on a velocity (a steering angle)
   stays at its rest value.
3. **Saturation** as in ``"auto"``: ``u = c + soft_clip(u_r - c - K_v v)`` inside ``U``;
   at ``v = 0`` it is exactly ``u_r`` (the soft clip is the identity inside its knee).
4. **Coordinates** ``z_s = T_v v`` in which the linear velocity loop ``A_vv - B_v K_v``
   has a Hurwitz Metzler part (the identity when it has one already, else its real modal
   basis), and a shape ``s > 0`` with ``M s < 0`` (``M`` that Metzler part), the box
   ``|z_s| <= sigma s`` contracting at every scale ``sigma``; and the round scale
   ``|L v|_2`` (``L^T L`` the loop's Lyapunov matrix), which a rotation between the
   velocities does not enlarge.

The brake is certified by :mod:`safemm.settle` (its stopping regions, sound for every
unknown function inside the GP band). It is a :class:`~safemm.autolaw.AutoLaw` (the
law protocol of :mod:`safemm.safety`, sampled every ``sample_dt``) with
:attr:`BrakeLaw.settles` set, which tells :class:`~safemm.certify.ReturnCertifier` to
certify its stopping regions instead of an invariant box.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np
from scipy.linalg import solve_continuous_lyapunov
from scipy.optimize import least_squares

from safemm.autolaw import (
    KNEE,
    SHARE,
    AutoLaw,
    AutoLawError,
    _jacobians,
    _state_scale,
    check_declared,
    default_target,
    design,
    velocity_like,
)
from safemm.certify import real_eigenbasis

__all__ = ["BrakeLaw", "brake_law", "rest_refusal"]

NAME = "auto-brake"
"""The ``[safety] controller`` value of this module."""
ROUNDINGS = (None, 12, 9, 6)
"""Decimals the least-squares rest input is rounded to before the symbolic rest check
(None: as solved, components below ``1e-9`` of ``U``'s half-range set to 0)."""


@dataclass(frozen=True, eq=False)
class BrakeLaw(AutoLaw):
    """A saturated LQR brake on the velocity-like states of a declared system (module
    docstring). ``x_e`` is the linearisation point (the position-like states there do
    not enter the law), ``u_e`` the rest input ``u_r``. Compared by identity."""

    velocity: np.ndarray | None = None
    """Which states are velocity-like (driven to 0), ``(n,)`` booleans."""
    coords: np.ndarray | None = None
    """``T_v``: the contraction coordinates ``z_s = T_v v`` of the velocity-like states,
    ``(n_v, n_v)`` (1 per state unit)."""
    shape: np.ndarray | None = None
    """``s``: the contracting box ``|z_s| <= sigma s``'s shape, ``(n_v,)`` positive."""
    round_coords: np.ndarray | None = None
    """``L`` of the round scale ``sigma = |L v|_2`` (``(n_v, n_v)``, ``L^T L`` the
    Lyapunov matrix of the linear velocity loop): for velocities a coupling rotates,
    which a box's scale cannot follow (:mod:`safemm.settle`)."""
    rest_symbolic: bool = True
    """Whether rest is proved symbolically for every ``p`` and ``w``; else the certificate
    proves it over each stopping region (:func:`rest_refusal`)."""

    settles = True
    """Certified by its stopping regions (:mod:`safemm.settle`), not an invariant box."""

    @property
    def rest_input(self) -> np.ndarray:
        """``u_r``: the input at rest, ``(m,)``."""
        return np.asarray(self.u_e, float)


REST_SAMPLES = 256
"""Random ``(p, w)`` at which a field that is not 0 at rest symbolically is evaluated."""
REST_W = 10.0
"""Range ``[-REST_W, REST_W]`` of each unknown's samples."""


def rest_refusal(system, u_r, velocity, safe=None) -> str | None:
    """None when rest under ``u_r`` holds for every position ``p`` and every ``w``, or may
    hold; else the first component that does not, in one line (:func:`_rest`)."""
    return _rest(system, u_r, velocity, safe)[0]


def _rest(system, u_r, velocity, safe):
    """``(reason, symbolic)``: whether rest under ``u_r`` holds, and how.

    ``f(p, 0, u_r, w)`` is simplified by casadi; a component that is structurally 0 holds
    everywhere (``symbolic``). One that is not (a saturation ``fmin(fmax(a, -a_max),
    a_max)`` at ``a = 0``) is evaluated at :data:`REST_SAMPLES` random points (positions in
    ``safe`` where it is bounded, else in +-10; unknowns in +-:data:`REST_W`): any value
    not 0 refuses, naming the expression; all 0 leaves it to the certificate, which proves
    rest over each stopping region by interval arithmetic (:mod:`safemm.settle`)."""
    xs = ca.SX.sym("x", system.n)
    ws = ca.SX.sym("w", system.p)
    vel = np.asarray(velocity, bool)
    x_rest = ca.vertcat(*[ca.SX(0) if vel[i] else xs[i] for i in range(system.n)])
    f = system.function(x_rest, ca.DM(np.asarray(u_r, float)), ws)
    simple = [ca.simplify(f[i]) for i in range(system.n)]
    left = [i for i in range(system.n) if not simple[i].is_zero()]
    if not left:
        return None, True
    rng = np.random.default_rng(0)
    lo = np.full(system.n, -10.0) if safe is None else np.where(np.isfinite(safe.lo), safe.lo, -10.0)
    hi = np.full(system.n, 10.0) if safe is None else np.where(np.isfinite(safe.hi), safe.hi, 10.0)
    fn = ca.Function("rest", [xs, ws], [f])
    px = lo[:, None] + rng.random((system.n, REST_SAMPLES)) * (hi - lo)[:, None]
    pw = REST_W * (2.0 * rng.random((system.p, REST_SAMPLES)) - 1.0)
    vals = np.array(fn.map(REST_SAMPLES)(px, pw), float)
    for i in left:
        if np.all(vals[i] == 0.0):
            continue
        e, name = simple[i], system.state_names[i]
        if ca.depends_on(e, ws):
            return (f"the unknown {list(system.disturbance_names)} acts at rest: {name}' = {e} "
                    f"at zero velocity, so no brake holds the {system.name} at rest for every "
                    "value in the GP band; use controller = 'auto' (a station-keeping law)"), False
        return (f"no constant input holds the {system.name} at rest everywhere: {name}' = {e} "
                "at zero velocity; use controller = 'auto' (a station-keeping law)"), False
    return None, False


def _rest_input(system, x_r, w_ff, box, scale, vel, safe):
    """``(u_r, symbolic)`` (module docstring, step 1; ``symbolic`` as :func:`_rest`)."""
    c = 0.5 * (box.lo + box.hi)
    half = 0.5 * (box.hi - box.lo)
    sol = least_squares(lambda u: system.f(x_r, u, w_ff) / scale, c, bounds=(box.lo, box.hi),
                        xtol=1e-15, ftol=1e-15, gtol=1e-15)
    why = None
    for dec in ROUNDINGS:
        u = np.where(np.abs(sol.x) <= 1e-9 * half, 0.0, sol.x) if dec is None else np.round(
            sol.x, dec)
        why, symbolic = _rest(system, u, vel, safe)
        if why is None:
            break
    if why is not None:
        raise AutoLawError(f"controller = {NAME!r}: {why}")
    off = np.abs(u - c) / (SHARE * half)
    if np.any(off >= KNEE):
        j = int(np.argmax(off))
        raise AutoLawError(
            f"controller = {NAME!r}: rest needs {system.input_names[j]} = {u[j]:.4g}, within "
            f"{100 * (1 - KNEE):.0f} % of the edge of U [{box.lo[j]:g}, {box.hi[j]:g}]: no "
            "authority is left to brake; widen the input box"
        )
    return u, symbolic


def _contraction(a_cl, scale_v):
    """``(T_v, s)`` of the module docstring (step 4) for the linear velocity loop
    ``a_cl``; :class:`AutoLawError` when no real basis makes its Metzler part Hurwitz."""
    def metzler(m):
        out = np.abs(m)
        np.fill_diagonal(out, np.diag(m))
        return out

    nv = len(a_cl)
    candidates = [np.eye(nv)]
    lam, vec = np.linalg.eig(a_cl)
    v = real_eigenbasis(lam, vec)
    v = v / np.max(np.abs(v) / scale_v[:, None], axis=0)
    candidates.append(np.linalg.inv(v))
    for t in candidates:
        m = metzler(t @ a_cl @ np.linalg.inv(t))
        if np.max(np.linalg.eigvals(m).real) < -1e-9:
            s = np.linalg.solve(-m, np.abs(t) @ scale_v)
            if np.all(s > 0):
                return t, s
    raise AutoLawError(
        f"controller = {NAME!r}: the brake's velocity loop (poles "
        f"{np.round(np.linalg.eigvals(a_cl), 4).tolist()}) has no contracting box in the "
        "states' or its modal coordinates; use controller = 'auto'"
    )


BANDWIDTH = 0.1
"""Largest ``sample_dt |pole|`` of the brake's linear velocity loop: the plant holds the
law for ``sample_dt``, and the certificate's sample-and-hold error grows with the loop's
speed (a gain faster than the samples cannot be shown to brake)."""


def _sampled_gain(a_vv, b_v, scale_v, input_range, rho, dt):
    """The LQR gain of the velocity loop (any stable poles: step 4 checks what the
    certificate needs), its input weight raised 4-fold until the fastest pole is within
    :data:`BANDWIDTH` ``/ dt`` (at most 12 times)."""
    for _ in range(13):
        k_v = design(a_vv, b_v, scale_v, input_range, np.ones(len(a_vv), bool), rho, np.inf,
                     name=NAME)
        fastest = float(np.max(np.abs(np.linalg.eigvals(a_vv - b_v @ k_v))))
        if dt <= 0 or fastest * dt <= BANDWIDTH:
            return k_v
        rho *= 4.0
    return k_v


def brake_law(system, scenario, gp, *, sample_dt: float = 0.01, rho: float = 1.0) -> BrakeLaw:
    """The ``[safety] controller = "auto-brake"`` law of ``system`` (module docstring).

    Raises
    ------
    AutoLawError
        In one line naming the value and what to change: a system not declared, no
        velocity-like state, a system that cannot be held at rest (its unknown acts at
        rest), a rest input at the edge of ``U``, a velocity loop that is not
        stabilisable or has no contracting box.
    """
    check_declared(system, NAME)
    vel = velocity_like(system)
    if not vel.any():
        raise AutoLawError(
            f"controller = {NAME!r}: no state of {system.name!r} is velocity-like (a unit with "
            f"'/s', states {list(system.state_units)}): there is nothing to brake; use "
            "controller = 'auto'"
        )
    scale = _state_scale(system, scenario)
    x_r = default_target(system, scenario.safe, scenario.x0)
    gi = list(system.gp_inputs)
    w_ff = np.asarray(gp.predict(x_r[gi][None])[0], float).reshape(system.p)
    box = scenario.input_box
    u_r, symbolic = _rest_input(system, x_r, w_ff, box, scale, vel, scenario.safe)
    a, b, bw = _jacobians(system, x_r, u_r, w_ff)
    iv = np.flatnonzero(vel)
    a_vv, b_v = a[np.ix_(iv, iv)], b[iv]
    k_v = _sampled_gain(a_vv, b_v, scale[iv], SHARE * 0.5 * (box.hi - box.lo), rho,
                        float(sample_dt))
    gain = np.zeros((system.m, system.n))
    gain[:, iv] = k_v
    a_cl = a_vv - b_v @ k_v
    t_v, s = _contraction(a_cl, scale[iv])
    # the round scale: A_cl^T P + P A_cl = -diag(1 / s_v^2), P = L^T L
    p_mat = solve_continuous_lyapunov(a_cl.T, -np.diag(1.0 / scale[iv] ** 2))
    round_coords = np.linalg.cholesky(0.5 * (p_mat + p_mat.T)).T
    return BrakeLaw(system, x_r, u_r, w_ff, gain, a, b, bw, box, float(sample_dt),
                    tuple(float(v) for v in scale), velocity=vel, coords=t_v, shape=s,
                    round_coords=round_coords, rest_symbolic=symbolic)
