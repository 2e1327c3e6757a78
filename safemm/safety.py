"""Safety controllers ``pi_safe`` of Assumption 1, designed to be certified.

A safety controller is a callable ``policy(x) -> u`` with ``u`` in ``U``. Its attribute
``hold`` says how the plant applies it:

- ``"step"``: evaluated once at the step start and held for ``h`` (the car's brake, as in
  the reference);
- ``"continuous"``: a feedback law the plant samples and holds every ``sample_dt``
  (its physics step; the quadrotor's station keeping).

Assumption 1 is not assumed: :func:`safemm.certify.certify_return` proves, from a box of
states and the current disturbance bound, that the closed loop under ``pi_safe`` avoids
every unsafe box for all future time. Each controller here carries what its certificate
needs: :class:`QuadReturn` a closed-loop model whose box Jacobian is enclosed by interval
arithmetic (:mod:`safemm.interval`), :class:`Brake` a stopping-distance bound.

A feedback law of any system is certifiable when it has (as :class:`QuadReturn` does):

- ``law(x, ops) -> (u_1, ..., u_m)`` and ``closed_loop(x, w, ops) -> x'``, written once
  against an ``ops`` namespace (:data:`~safemm.interval.NUMPY_OPS` for points,
  :data:`~safemm.interval.DUAL_OPS` for boxes) with ``x``, ``w`` sequences of components;
- ``equilibrium`` (the state it holds, ``(n,)``) and ``w_nominal`` (the disturbance it is
  designed around, ``(p,)``), ``hold = "continuous"`` and ``sample_dt`` (s, the period at
  which the plant samples it; 0 for a continuous law);
- optionally ``coordinates()`` (``T`` of the error coordinates ``z = T (x - x_e)``),
  ``state_scale`` (typical size of each state), ``domain(lo, hi)`` (boxes on which
  ``closed_loop`` is the closed loop) and ``periodic`` (``(index, period)`` pairs).

On a declared system, a law without ``domain`` or ``input_bounds`` whose two functions use
only arithmetic and ``ops`` (no branch on a value, no numpy call on a state) is traced
once and its proofs run compiled, with the same bounds (:mod:`safemm._certify_kernel`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from safemm.box import Box
from safemm.brake import Brake
from safemm.interval import NUMPY_OPS
from safemm.systems import System

__all__ = ["Brake", "QuadReturn", "make_safety", "user_safety", "wrap_angle"]


def wrap_angle(theta, period: float = 2 * np.pi):
    """``theta`` wrapped into ``[-period / 2, period / 2)`` (rad: ``[-pi, pi)``)."""
    half = 0.5 * period
    return (np.asarray(theta, float) + half) % period - half


@dataclass(frozen=True)
class QuadReturn:
    """Station keeping for the planar quadrotor at a hover point inside the safe box,
    built to be certified (:mod:`safemm.certify`).

    A backstepping design around the trim ``theta_e = atan2(w1_ff, F0)``,
    ``F0 = a_g - w2_ff``, in the error coordinates (``phi = theta - theta_e``,
    ``g = F0 / cos^2 theta_e``, ``ey = Y tanh((y - y_ref) / Y)``,
    ``ez = Z tanh((z - z_ref) / Z)``)::

        e1 = ey                         e5 = ez
        e2 = vy + p1 ey                 e6 = vz + p5 ez
        e3 = -g phi + p1 vy + p2 e2
        e4 = -g omega - (p1 + p2) g phi + p1 p2 vy + p3 e3

    whose linearised closed loop is ``e1' = -p1 e1 + e2``, ..., ``e4' = -p4 e4``,
    ``e5' = -p5 e5 + e6``, ``e6' = -p6 e6``, up to the wind's deviation from the
    feed-forward: upper bidiagonal with positive couplings, so its box embedding is
    exact and contracts (Metzler and Hurwitz), which is what the certificate needs.
    The roll input is the linear law
    ``u2 = (-(p1+p2) g omega - p1 p2 g phi - p3^2 e3 + (p3+p4) e4) / g``, written as
    ``a_phi (phi - phi_c) + a_omega omega`` with the lateral terms' tilt command
    ``phi_c = max_tilt tanh(...)`` bounded (linear near the hover point, so far from it
    the vehicle never tilts over), exact up to 80 % of ``u2_share`` of ``U`` and
    saturating smoothly beyond (``soft_clip``, so it never leaves ``U``);
    the vertical acceleration a smooth saturation
    (``ssat``: ``r tanh(a / r)``, slope 1 at 0) ``a_z = ssat(-p6 e6 - p5 vz)`` into
    ``(-(F0 - m_dn), a_up)`` and the thrust ``u1 = (F0 + a_z) / cos(theta)``, so that
    ``vz' = a_z + g2 - w2_ff`` exactly while ``|theta| < pi/2`` (eq. (23)) and ``u1 > 0``.
    ``theta`` enters wrapped into ``[-pi, pi)``: ``2 pi - 0.07`` is treated as ``-0.07``.

    The wind feed-forward ``(w1_ff, w2_ff)`` is a constant fixed when the controller is
    built (the GP mean at the hover altitude): the law certified is the law applied, for
    the whole run.
    """

    target: np.ndarray
    """Hover point ``(y_ref, z_ref)`` (m)."""
    input_box: Box
    """``U``."""
    a_g: float = 9.81
    """Gravity (m/s^2)."""
    wind_ff: tuple[float, float] = (0.0, 0.0)
    """Constant wind feed-forward ``(w1_ff, w2_ff)`` (m/s^2)."""
    poles: tuple[float, ...] = (0.8, 1.6, 3.2, 6.0, 0.8, 2.4)
    """``p1..p4`` of the lateral and ``p5, p6`` of the vertical error dynamics (1/s)."""
    y_span: float = 2.0
    """``Y``: horizontal error beyond which the position term saturates (m)."""
    max_tilt: float = 0.7
    """Bound on the tilt the lateral terms may command (rad)."""
    u2_share: float = 0.98
    """Share of ``U``'s roll range the law may use: the linear law, exact up to 80 % of
    that, saturates smoothly towards it (``soft_clip``)."""
    z_span: float = 2.0
    """``Z``: vertical error beyond which the position term saturates (m)."""
    m_dn: float = 1.5
    """Thrust kept in reserve when descending: ``F0 + a_z > m_dn`` (m/s^2)."""
    a_up: float = 15.0
    """Bound on the commanded upward acceleration (m/s^2)."""
    sample_dt: float = 0.001
    """Period at which the plant samples and holds the law (s); the certificate accounts
    for it."""
    hold: str = "continuous"
    state_scale: tuple[float, ...] = field(default=(1.0, 1.0, 1.0, 1.0, 0.3, 1.0))
    """Typical size of each state component (state units), which shapes the certified
    invariant box (:mod:`safemm.certify`)."""

    def __post_init__(self) -> None:
        f0 = self.a_g - self.wind_ff[1]
        if not f0 > self.m_dn:
            raise ValueError(
                f"the wind feed-forward w2_ff = {self.wind_ff[1]:g} leaves no thrust margin: "
                f"a_g - w2_ff = {f0:g} must exceed m_dn = {self.m_dn:g}"
            )
        if not 0 < self.u2_share <= 1:
            raise ValueError(f"QuadReturn.u2_share must lie in (0, 1], got {self.u2_share!r}")
        if len(self.poles) != 6 or not all(np.isfinite(p) and p > 0 for p in self.poles):
            raise ValueError(f"QuadReturn.poles must be six positive numbers, got {self.poles!r}")
        for name in ("y_span", "z_span", "max_tilt", "m_dn", "a_up", "sample_dt"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"QuadReturn.{name} must be positive and finite, got {v!r}")

    periodic: tuple = ((4, 2 * np.pi),)
    """Periodic state components ``(index, period)``: the roll (the certificate shifts a
    box by the period nearest its centre)."""

    @property
    def w_nominal(self) -> np.ndarray:
        """The disturbance the law is designed around: the wind feed-forward (m/s^2)."""
        return np.asarray(self.wind_ff, float)

    def domain(self, lo, hi) -> np.ndarray:
        """Where :meth:`closed_loop` is the closed loop, over boxes ``[lo, hi]``
        (``(N, 6)``): ``|theta| < 1.4`` (the thrust's ``1 / cos(theta)``)."""
        lo, hi = np.atleast_2d(lo), np.atleast_2d(hi)
        return (lo[:, 4] > -1.4) & (hi[:, 4] < 1.4)

    @property
    def trim(self) -> float:
        """Trim roll ``theta_e`` that balances the feed-forward wind (rad)."""
        return float(np.arctan2(self.wind_ff[0], self.a_g - self.wind_ff[1]))

    @property
    def equilibrium(self) -> np.ndarray:
        """The hover state the law holds under the feed-forward wind."""
        return np.array([self.target[0], 0.0, self.target[1], 0.0, self.trim, 0.0])

    def coordinates(self) -> np.ndarray:
        """The linear part of the error coordinates ``e = T (x - x_e)`` (``(6, 6)``)."""
        p1, p2, p3, _, p5, _ = self.poles
        g = self._gain()
        t = np.zeros((6, 6))
        t[0, 0] = 1.0
        t[1] = [p1, 1.0, 0, 0, 0, 0]
        t[2] = p2 * t[1] + np.array([0, p1, 0, 0, -g, 0])
        t[3] = p3 * t[2] + np.array([0, p1 * p2, 0, 0, -(p1 + p2) * g, -g])
        t[4, 2] = 1.0
        t[5] = [0, 0, p5, 1.0, 0, 0]
        return t

    def _gain(self) -> float:
        f0 = self.a_g - self.wind_ff[1]
        return f0 / np.cos(self.trim) ** 2

    def _vertical(self, z, vz, ops):
        p5, p6 = self.poles[4], self.poles[5]
        f0 = self.a_g - self.wind_ff[1]
        ez = self.z_span * ops.tanh((z - self.target[1]) * (1.0 / self.z_span))
        e6 = vz + ez * p5
        a_z = ops.ssat(e6 * (-p6) - vz * p5, -(f0 - self.m_dn), self.a_up)
        return a_z, f0

    def law(self, x, ops):
        """The control law on ``x`` (a sequence of six numbers, arrays or
        :class:`~safemm.interval.Dual`, with ``theta`` already wrapped); returns
        ``(u1, u2)``."""
        y, vy, z, vz, th, om = x
        p1, p2, p3, p4 = self.poles[:4]
        a_z, f0 = self._vertical(z, vz, ops)
        u1 = (a_z + f0) / ops.cos(th)
        phi = th - self.trim
        ey = self.y_span * ops.tanh((y - self.target[0]) * (1.0 / self.y_span))
        # the linear law, a_phi phi + a_om omega + (lateral terms), rewritten as
        # a_phi (phi - phi_c) + a_om omega with the tilt command phi_c bounded by max_tilt
        a_phi, a_om, a_y, a_v = self._roll_gains()
        lateral = ey * a_y + vy * a_v
        phi_c = self.max_tilt * ops.tanh(lateral * (-1.0 / (a_phi * self.max_tilt)))
        raw = (phi - phi_c) * a_phi + om * a_om
        lim = self.u2_share * min(-self.input_box.lo[1], self.input_box.hi[1])
        return u1, ops.soft_clip(raw, lim, 0.8 * lim)

    def _roll_gains(self):
        """Coefficients of ``phi``, ``omega``, ``ey``, ``vy`` in the linear roll law."""
        p1, p2, p3, p4 = self.poles[:4]
        g = self._gain()
        # e3 = -g phi + (p1 + p2) vy + p1 p2 ey
        # e4 = -g omega - (p1 + p2) g phi + p1 p2 vy + p3 e3
        # u2 = (-(p1+p2) g omega - p1 p2 g phi - p3^2 e3 + (p3+p4) e4) / g
        e3 = np.array([-g, 0.0, p1 + p2, p1 * p2])  # (phi, omega, vy, ey)
        e4 = np.array([-(p1 + p2) * g, -g, p1 * p2, 0.0]) + p3 * e3
        u2 = (np.array([-p1 * p2 * g, -(p1 + p2) * g, 0.0, 0.0]) - p3 * p3 * e3
              + (p3 + p4) * e4) / g
        return float(u2[0]), float(u2[1]), float(u2[3]), float(u2[2])

    def closed_loop(self, x, w, ops):
        """``x' = f(x, pi(x), w)`` of eq. (23) under this law, in simplified form: the
        thrust's ``1 / cos(theta)`` cancels the body axis' ``cos(theta)``, so
        ``vz' = a_z + w2 - w2_ff`` and ``vy' = -(F0 + a_z) tan(theta) + w1`` (valid for
        ``|theta| < pi/2``; ``tests/test_certify.py`` checks it against
        ``f(x, pi(x), w)``). Writing it so keeps interval evaluation from losing the
        cancellation."""
        y, vy, z, vz, th, om = x
        a_z, f0 = self._vertical(z, vz, ops)
        _, u2 = self.law(x, ops)
        return [vy, -((a_z + f0) * ops.tan(th)) + w[0], vz, a_z + (w[1] - self.wind_ff[1]),
                om, u2]

    def input_range(self, lo, hi):
        """Ranges of the law's ``u1`` and unsaturated ``u2`` over boxes ``[lo, hi]``
        (``(N, 6)``, ``theta`` wrapped, ``|theta| < pi/2``): ``(u_lo, u_hi)`` of shape
        ``(N, 2)``. Where they lie in ``U`` the plant applies the law unclipped."""
        from safemm.interval import DUAL_OPS, variables

        u1, u2 = self.law(variables(lo, hi), DUAL_OPS)
        return np.stack([u1.lo, u2.lo], 1), np.stack([u1.hi, u2.hi], 1)

    def __call__(self, x) -> np.ndarray:
        return self.act(np.asarray(x, float)[None])[0]

    def act(self, x) -> np.ndarray:
        """The inputs the plant applies at the states ``x`` (``(N, 6)``): ``(N, 2)``.

        ``theta`` is wrapped; upside down (``|theta| >= pi/2``, where the thrust law does
        not apply) the vehicle is levelled first with no thrust below 0; elsewhere the law,
        whose inputs leave ``U`` only in states the certificate rejects, clipped to ``U``."""
        x = np.array(x, float)
        x[:, 4] = wrap_angle(x[:, 4])
        lo, hi = self.input_box.lo, self.input_box.hi
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            u1, u2 = self.law(list(x.T), NUMPY_OPS)
        upside = np.abs(x[:, 4]) >= 0.5 * np.pi
        u1 = np.where(upside, max(lo[0], 0.0), np.clip(np.nan_to_num(u1), lo[0], hi[0]))
        u2 = np.where(upside, -8.0 * (2.0 * x[:, 4] + x[:, 5]), np.nan_to_num(u2))
        return np.stack([u1, np.clip(u2, lo[1], hi[1])], axis=1)


def make_safety(system: System, h: float, input_box: Box, safe: Box, *, wind_ff=(0.0, 0.0),
                target=None, sample_dt: float = 0.001):
    """The built-in safety controller of ``system``.

    Parameters
    ----------
    wind_ff : (float, float)
        Quadrotor: constant wind feed-forward (m/s^2).
    target : (float, float), optional
        Quadrotor: hover point ``(y, z)`` (m); default the centre of the safe box's
        ``(y, z)``.
    sample_dt : float
        Quadrotor: period at which the plant samples the law (s).
    """
    if system.name == "car":
        return Brake(h, input_box)
    if system.name == "quadrotor":
        c = safe.center
        tgt = np.array([c[0], c[2]] if target is None else target, float)
        if tgt.shape != (2,) or not np.all(np.isfinite(tgt)):
            raise ValueError(f"the hover target must be two finite numbers (y, z), got {target!r}")
        point = np.array([tgt[0], 0.0, tgt[1], 0.0, 0.0, 0.0])
        if not safe.contains(point):
            raise ValueError(f"the hover target (y, z) = {tgt.tolist()} lies outside the safe box")
        return QuadReturn(tgt, input_box, system.params.a_g,
                          (float(wind_ff[0]), float(wind_ff[1])), sample_dt=float(sample_dt))
    raise ValueError(
        f"no built-in safety controller for system {system.name!r}; name one with "
        "[safety] controller = 'path/to/file.py:attribute' (user_safety)"
    )


def user_safety(obj, system: System, scenario, gp, *, spec: str = "safety.controller"):
    """A user's safety controller, checked against the system and the scenario.

    Parameters
    ----------
    obj : object
        A controller (it has a ``hold`` attribute) or a factory
        ``f(system, scenario, gp) -> controller`` (anything callable without ``hold``).
        A controller is a callable ``x (n,) -> u (m,)`` inside ``U`` with ``hold``:
        ``"continuous"``, a feedback law the plant samples every ``sample_dt`` (s), which
        the certificate needs in the protocol of this module's docstring (``law``,
        ``closed_loop``, ``equilibrium``, ``w_nominal``, ...); or ``"step"``, an action
        evaluated at the step start and held for ``h`` (certifiable only as a brake with
        ``stopping``, otherwise it needs ``[safety] certify = false``).
    system : System
    scenario : Scenario
    gp : GPLearner
        The learner after its first observations (e.g. for a feed-forward).
    spec : str
        The scenario key naming ``obj``, for messages.

    Raises
    ------
    TypeError
        When ``obj`` is neither a controller nor a factory returning one.
    ValueError
        Naming the key, its value and the offending attribute, shape or value.
    """
    name = scenario.safety.controller or type(obj).__name__
    where = f"{spec} = {name!r}"
    if not (hasattr(obj, "hold") or callable(obj)):
        raise TypeError(f"{where} is a {type(obj).__name__}: neither a controller (with a "
                        "'hold' attribute) nor a factory f(system, scenario, gp)")
    ctl = obj if hasattr(obj, "hold") else obj(system, scenario, gp)
    hold = getattr(ctl, "hold", None)
    if not callable(ctl) or hold not in ("step", "continuous"):
        raise TypeError(
            f"{where}: a safety controller is a callable x -> u with hold = 'step' or "
            f"'continuous'; got a {type(ctl).__name__} with hold = {hold!r}"
        )
    n, m, p = system.n, system.m, system.p
    u = np.asarray(ctl(np.asarray(scenario.x0, float)), float)
    if u.shape != (m,):
        raise ValueError(f"{where}: u = pi_safe(x0) has shape {u.shape}, the inputs ({m},)")
    box = scenario.input_box
    if not (np.all(np.isfinite(u)) and box.contains(u)):
        raise ValueError(f"{where}: u = pi_safe(x0) = {u.tolist()} leaves the input box {box!r}")
    if hold == "continuous":
        dt = getattr(ctl, "sample_dt", None)
        if isinstance(dt, bool) or not isinstance(dt, (int, float)) or not (
                np.isfinite(dt) and dt >= 0):
            raise ValueError(f"{where}: sample_dt must be a finite number of seconds >= 0, "
                             f"got {dt!r}")
        if not dt > 0 and scenario.plant == "ode":
            raise ValueError(f"{where}: sample_dt = {dt!r}: the ODE plant samples a law every "
                             "sample_dt, which must be positive")
    if not scenario.safety.certify:
        return ctl
    if hold == "step":
        if not hasattr(ctl, "stopping"):
            raise ValueError(
                f"{where}: a step-held action is certified only as a brake (a stopping "
                "bound); give a feedback law (hold = 'continuous', closed_loop, ...) or set "
                "[safety] certify = false"
            )
        from safemm.brake import brake_refusal

        why = brake_refusal(system, ctl)
        if why is not None:
            raise ValueError(f"{where}: {why}")
        return ctl
    missing = [a for a in ("law", "closed_loop", "equilibrium", "w_nominal")
               if not hasattr(ctl, a)]
    if missing:
        raise ValueError(
            f"{where}: the certificate needs {missing} of the law protocol "
            "(safemm.safety); or set [safety] certify = false"
        )
    for attr, size in (("equilibrium", n), ("w_nominal", p)):
        v = np.asarray(getattr(ctl, attr), float)
        if v.shape != (size,) or not np.all(np.isfinite(v)):
            raise ValueError(f"{where}: {attr} has shape {v.shape}, needs ({size},) finite values")
    xe = np.asarray(ctl.equilibrium, float)
    if not scenario.safe.contains(xe):
        raise ValueError(f"{where}: the equilibrium {xe.tolist()} lies outside the safe box")
    xdot = np.asarray(ctl.closed_loop(list(xe), list(np.asarray(ctl.w_nominal, float)),
                                      NUMPY_OPS), float)
    if xdot.shape != (n,):
        raise ValueError(f"{where}: closed_loop returned shape {xdot.shape}, the states ({n},)")
    return ctl
