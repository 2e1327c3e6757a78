"""Return sets that move with the vehicle at speed: the hover law tracking a reference.

A station step (:meth:`safemm.hover.StationCertifier.advance`) moves the station while the
vehicle hovers: its sets hold about 0.14 m/s of axial speed, so the quadrotor climbs at
that pace (``docs/invariant_sets.md``). Here the station itself moves (issue 18, item 2):
a reference ``r(t) = (p(t), v(t))`` in ``(y, z)`` whose acceleration ``a`` is held over a
*leg*, and the hover law of :mod:`safemm.hover` tracks it.

Why the hover certificate holds unchanged
-----------------------------------------
In the error ``e = (y - y_r, vy - vy_r, z - z_r, vz - vz_r, theta, omega)`` eq. (23)
reads ``e_vy' = -u1 sin(theta) + (w1 - a1)``, ``e_vz' = u1 cos(theta) - a_g + (w2 - a2)``,
``theta'' = u2``: a quadrotor hovering at the origin in the wind ``w - a``. The hover law
with the feed-forward ``w_ff - a`` (its trim and ``|G|`` computed from
``G = (w1_ff - a1, w2_ff - a2 - a_g)``) therefore has exactly the closed loop of
:class:`~safemm.hover.NormalisedHover`, with the same deviation ``dw = w - w_ff`` as at a
fixed station. So the certified invariant ellipsoid of the ``|G|`` range (and band level)
holds around the moving reference for as long as the leg lasts, provided the wind band
over every altitude the set sweeps during the leg lies within the level.

A climb certificate is a chain of legs, each certified so:

1. the leg of this step, with the acceleration chosen (its set must hold the measured
   state: checked at the state itself);
2. a braking leg, the reference decelerating at ``a_brake`` along its velocity until it
   stops (skipped when it is at rest);
3. a hold at the stopping point: a fixed station, robustly invariant for all time.

Where one leg ends and the next starts the reference's position and speed are continuous
but its acceleration jumps, so the trim and ``|G|`` do: the set of the leg ending must lie
inside the set of the leg starting. That inclusion of one product of ellipsoids in another
is checked soundly (:func:`set_inside`). Every leg's swept set must avoid the unsafe boxes
and stay in the GP's domain. The chain is a plan with a certified return (Algorithm 1's
explore step): when no new leg is certified at a later step, the certificate in force
goes on (its braking and its hold), which is the fallback of line 11.

The certificate rests on the assumptions of :mod:`safemm.hover`: the wind within the band
over the set's altitudes, eq. (23) up to the residual, and the plant sampling the law every
``sample_dt`` (the law is evaluated at the reference of the sample's time).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from safemm.box import Box
from safemm.certify import ReturnCertificate
from safemm.hover import HoverDesign, HoverLaw, hover_law
from safemm.interval import NUMPY_OPS
from safemm.reach import intersects_any

__all__ = ["ClimbDesign", "Leg", "TrackingLaw", "climb", "set_inside"]

_POS = (0, 2)  # y, z in the state
_VEL = (1, 3)  # vy, vz


@dataclass(frozen=True)
class ClimbDesign:
    """The accelerations a climb tries."""

    accels: tuple[float, ...] = (1.0, 0.5, 0.25)
    """Magnitudes of the reference's acceleration over the step's leg (m/s^2), tried in
    eight directions each and ranked by where the reference would stop."""
    brakes: tuple[float, ...] = (1.0, 0.5, 0.25)
    """Decelerations of the braking leg (m/s^2), largest first (the first certified is
    taken)."""
    v_max: float = 2.0
    """Largest reference speed (m/s)."""

    def __post_init__(self) -> None:
        for name in ("accels", "brakes"):
            v = getattr(self, name)
            if not v or not all(np.isfinite(a) and a > 0 for a in v):
                raise ValueError(f"ClimbDesign.{name} must be positive numbers, got {v!r}")
        if not (np.isfinite(self.v_max) and self.v_max > 0):
            raise ValueError(f"ClimbDesign.v_max must be positive, got {self.v_max!r}")


@dataclass(frozen=True, eq=False)
class Leg:
    """One leg of the reference: from ``t0`` to ``t1`` (s, since the certificate's start;
    ``t1`` infinite for the final hold) it starts at ``p0`` (m) with speed ``v0`` (m/s) and
    accelerates at ``a`` (m/s^2). ``law`` is the hover law at the origin of the error
    coordinates (feed-forward ``w_ff - a``); its set is ``ell`` grown by ``scale``."""

    t0: float
    t1: float
    p0: np.ndarray
    v0: np.ndarray
    a: np.ndarray
    law: HoverLaw
    ell: object
    scale: float
    beta: float
    """The band level of ``ell`` (m/s^2, hover frame)."""
    need: float
    """The band over the swept set, rotated into the hover frame (m/s^2): at most
    ``beta``."""

    def reference(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """``(p, v)`` at time ``t`` (clamped to the leg)."""
        s = min(max(t, self.t0), self.t1) - self.t0
        return self.p0 + self.v0 * s + 0.5 * self.a * s * s, self.v0 + self.a * s

    def p_range(self, t_lo: float, t_hi: float) -> tuple[np.ndarray, np.ndarray]:
        """Componentwise range of ``p`` over ``[t_lo, t_hi]`` (within the leg): a
        parabola's, at the ends and its vertex."""
        a, b = max(t_lo, self.t0) - self.t0, min(t_hi, self.t1) - self.t0
        pts = [self.reference(self.t0 + a)[0], self.reference(self.t0 + b)[0]]
        for k in range(2):
            if self.a[k] != 0.0:
                s = -self.v0[k] / self.a[k]
                if a < s < b:
                    pts.append(self.reference(self.t0 + s)[0])
        pts = np.array(pts)
        return pts.min(axis=0), pts.max(axis=0)

    @property
    def half(self) -> np.ndarray:
        """Half-widths of the set's bounding box around the reference (state units)."""
        return self.scale * self.ell.extent(np.linalg.inv(self.law.T))

    def shifted(self, x, t: float) -> np.ndarray:
        """States ``x`` (``(N, 6)``) in the error coordinates at time ``t``."""
        p, v = self.reference(t)
        e = np.array(x, float)
        e[:, list(_POS)] -= p
        e[:, list(_VEL)] -= v
        return e

    def value(self, x, t: float) -> np.ndarray:
        """The set's value at states ``x`` (``(N, 6)``, ``theta`` wrapped) at time ``t``:
        at most ``scale^2`` inside."""
        e = self.shifted(x, t) - self.law.equilibrium
        return self.ell.value(e @ self.law.T.T)

    def box(self, t_lo: float, t_hi: float) -> tuple[np.ndarray, np.ndarray]:
        """A box holding the set over ``[t_lo, t_hi]`` (within the leg)."""
        plo, phi = self.p_range(t_lo, t_hi)
        v_a = self.reference(max(t_lo, self.t0))[1]
        v_b = self.reference(min(t_hi, self.t1))[1]
        lo = self.law.equilibrium - self.half
        hi = self.law.equilibrium + self.half
        lo[list(_POS)] += plo
        hi[list(_POS)] += phi
        lo[list(_VEL)] += np.minimum(v_a, v_b)  # v is linear in t over a leg
        hi[list(_VEL)] += np.maximum(v_a, v_b)
        return lo, hi


@dataclass(frozen=True, eq=False)
class TrackingLaw:
    """The hover law tracking the legs' reference: a safety controller
    (``hold = "continuous"``) whose inputs depend on the time since its certificate's
    start. The loop applies :meth:`clocked`, which the plant samples every
    ``sample_dt``."""

    legs: tuple[Leg, ...]
    design: HoverDesign
    input_box: Box
    hold: str = "continuous"
    periodic: tuple = ((4, 2 * np.pi),)
    state_scale: tuple[float, ...] = field(default=(1.0, 1.0, 1.0, 1.0, 0.3, 1.0))

    @property
    def sample_dt(self) -> float:
        return self.design.sample_dt

    @property
    def station(self) -> tuple[float, float]:
        """Where the reference stops (m): the final hold's station."""
        p = self.legs[-1].p0
        return float(p[0]), float(p[1])

    @property
    def station_text(self) -> str:
        p, v, a = self.legs[0].p0, self.legs[0].v0, self.legs[0].a
        return (f"climb: reference (y, z) = ({p[0]:.3g}, {p[1]:.3g}) m, "
                f"(vy, vz) = ({v[0]:.3g}, {v[1]:.3g}) m/s, accelerating at "
                f"({a[0]:.3g}, {a[1]:.3g}) m/s^2, stopping at "
                f"({self.station[0]:.3g}, {self.station[1]:.3g}) m")

    def leg_at(self, t: float) -> Leg:
        for leg in self.legs:
            if t < leg.t1:
                return leg
        return self.legs[-1]

    def reference(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        return self.leg_at(t).reference(t)

    def act_at(self, x, t: float) -> np.ndarray:
        """The inputs at states ``x`` (``(N, 6)``) at time ``t``: the leg's hover law on
        the error coordinates (:meth:`HoverLaw.act`, which clips to ``U`` only off the
        certified sets)."""
        leg = self.leg_at(t)
        return leg.law.act(leg.shifted(np.atleast_2d(x), t))

    def at(self, t: float):
        """The law frozen at time ``t``: a callable of the state (for records)."""
        return _Frozen(self, float(t))

    def clocked(self, t0: float):
        """A policy for one plant step from time ``t0``: its ``k``-th call is the law at
        ``t0 + k sample_dt`` (the plants call it once per sample, in order)."""
        return _Clocked(self, float(t0))

    def __call__(self, x) -> np.ndarray:
        return self.act_at(np.asarray(x, float)[None], 0.0)[0]


class _Frozen:
    hold = "continuous"

    def __init__(self, law: TrackingLaw, t: float) -> None:
        self.law, self.t = law, t

    def __call__(self, x) -> np.ndarray:
        return self.law.act_at(np.asarray(x, float)[None], self.t)[0]


class _Clocked:
    hold = "continuous"

    def __init__(self, law: TrackingLaw, t0: float) -> None:
        self.law, self.t0, self.k = law, t0, 0

    def __call__(self, x) -> np.ndarray:
        t = self.t0 + self.k * self.law.sample_dt
        self.k += 1
        return self.law.act_at(np.asarray(x, float)[None], t)[0]


def set_inside(a: Leg, b: Leg, t: float, margin: float = 1e-9) -> bool:
    """Whether the set of leg ``a`` at time ``t`` lies inside that of leg ``b`` (both
    references at the same point then).

    Sound: with ``zeta_a = s_a L_a u`` (``L_a`` the Cholesky factors of ``a``'s blocks,
    ``|u_j| <= 1`` per block ``j``), the offset in ``b``'s coordinates is
    ``zeta_b = T_b (x_ea - x_eb) + (T_b T_a^-1) zeta_a``; on ``b``'s block ``k`` with factor
    ``L_k``, ``|L_k^-1 zeta_b,k| <= |L_k^-1 (T_b d)_k| + s_a sum_j ||L_k^-1 M_kj L_a,j||_2``
    (triangle inequality, spectral norms), which must not exceed ``s_b``."""
    pa, va = a.reference(t)
    pb, vb = b.reference(t)
    d = np.zeros(6)
    d[list(_POS)] = pa - pb
    d[list(_VEL)] = va - vb
    d += a.law.equilibrium - b.law.equilibrium
    ta, tb = a.law.T, b.law.T
    m = tb @ np.linalg.inv(ta)
    off = tb @ d
    la = {g: np.linalg.cholesky(a.ell.X[np.ix_(g, g)]) for g in a.ell.groups}
    for gk in b.ell.groups:
        lk = np.linalg.cholesky(b.ell.X[np.ix_(gk, gk)])
        lk_inv = np.linalg.inv(lk)
        r = float(np.linalg.norm(lk_inv @ off[list(gk)]))
        for gj, lj in la.items():
            r += a.scale * float(np.linalg.norm(lk_inv @ m[np.ix_(gk, gj)] @ lj, 2))
        if not r * (1.0 + margin) + margin <= b.scale:
            return False
    return True


def _wrap(x) -> np.ndarray:
    x = np.array(x, float)
    x[4] = (x[4] + np.pi) % (2 * np.pi) - np.pi
    return x


class _Chain:
    """Legs being built for one candidate: each certified in turn."""

    def __init__(self, sc, bound) -> None:
        self.sc, self.bound = sc, bound

    def leg(self, t0, t1, p0, v0, a, *, holds=None, after: Leg | None = None):
        """The leg certified with the smallest band level and scale that fits: its set
        over the leg holds the state ``holds`` at ``t0`` (or the set of ``after``), its
        band over the swept set lies within its level, and the swept set avoids the
        unsafe boxes and stays in the region. Returns ``(leg, reason)``."""
        sc = self.sc
        p0, v0, a = (np.asarray(v, float) for v in (p0, v0, a))
        ref = np.zeros(6)
        ref[list(_POS)] = p0
        wlo, whi = sc._band(self.bound, ref, ref)
        if not np.all(np.isfinite(wlo) & np.isfinite(whi)):
            return None, "the GP has no bound at the reference"
        ff0 = 0.5 * (wlo + whi)
        g0 = float(np.hypot(ff0[0] - a[0], sc.design.a_g - ff0[1] + a[1]))
        dg, _ = sc._levels_for(g0)
        if dg is None:
            return None, (f"|G| = {g0:.3g} m/s^2 of the leg lies outside the certified "
                          f"[{sc.design.g_lo:g}, {sc.design.g_hi:g}]")
        # the feed-forward over the swept set moves |G|: the range at the reference
        # first, then its neighbours
        order = sorted(range(len(sc.designs)), key=lambda i: abs(
            0.5 * (sc.designs[i].g_lo + sc.designs[i].g_hi) - g0))
        why = f"no band level is certified for |G| in [{dg.g_lo:g}, {dg.g_hi:g}]"
        for i in order[:3]:
            dg, levels = sc.designs[i], sc.levels[i]
            for beta, ell in levels:
                for scale, u_lo, u_hi in [(1.0, ell.u_lo, ell.u_hi), *ell.grown]:
                    if sc._inputs_reason(u_lo, u_hi):
                        break
                    leg, reason, stop = self._try(t0, t1, p0, v0, a, ff0, dg, beta, ell,
                                                  scale, holds, after)
                    if leg is not None:
                        return leg, ""
                    if i == order[0] or "|G|" not in reason:
                        why = reason
                    if stop:
                        break
        return None, why

    def _try(self, t0, t1, p0, v0, a, ff0, dg, beta, ell, scale, holds, after):
        sc = self.sc
        t_end = t1 if np.isfinite(t1) else t0

        def make(ff):
            law = hover_law((0.0, 0.0), ff - a, dg, sc.input_box)
            return Leg(t0, t1, p0, v0, a, law, ell, scale, beta, 0.0)

        ff = ff0
        for _ in range(3):
            lo, hi = make(ff).box(t0, t_end)
            wlo, whi = sc._band(self.bound, lo, hi)
            if not np.all(np.isfinite(wlo) & np.isfinite(whi)):
                return None, "the GP has no bound over the leg's altitudes", True
            new = 0.5 * (wlo + whi)
            if np.allclose(new, ff, atol=1e-9):
                break
            ff = new
        leg = make(ff)
        lo, hi = leg.box(t0, t_end)
        wlo, whi = sc._band(self.bound, lo, hi)
        if not np.all(np.isfinite(wlo) & np.isfinite(whi)):
            return None, "the GP has no bound over the leg's altitudes", True
        if not dg.g_lo <= leg.law.big_g <= dg.g_hi:
            return None, (f"|G| = {leg.law.big_g:.3g} m/s^2 of the leg leaves the certified "
                          f"[{dg.g_lo:g}, {dg.g_hi:g}]"), True
        c, s = abs(np.cos(leg.law.trim)), abs(np.sin(leg.law.trim))
        dw = np.maximum(np.abs(wlo - ff), np.abs(whi - ff))
        need = max(c * dw[0] + s * dw[1], s * dw[0] + c * dw[1])
        if need > beta:
            return None, f"the band over the leg's set needs {need:.3g} m/s^2", True
        if holds is not None:
            if not leg.value(holds[None], t0)[0] <= scale * scale * (1.0 - 1e-9):
                return None, "the leg's set does not hold the state", False
        elif after is not None and not set_inside(after, leg, t0):
            return None, "the set of the leg before does not fit in this leg's set", False
        if sc.region is not None and not (np.all(lo >= sc.region.lo)
                                          and np.all(hi <= sc.region.hi)):
            return None, "the leg's set leaves the region of the GP's domain", True
        if intersects_any(lo[None], hi[None], sc.unsafe)[0]:
            return None, "the leg's set meets an unsafe box", True
        return Leg(t0, t1, p0, v0, a, leg.law, ell, scale, beta, float(need)), "", True


def _chain(sc, bound, x, p0, v0, a, h, brakes):
    """The legs of one candidate acceleration ``a``, or ``(None, reason)``."""
    ch = _Chain(sc, bound)
    first, why = ch.leg(0.0, h, p0, v0, a, holds=x)
    if first is None:
        return None, why
    p1, v1 = first.reference(h)
    speed = float(np.linalg.norm(v1))
    last_why = why
    for brake in (brakes if speed > 1e-9 else (None,)):
        legs = [first]
        t = h
        if brake is not None:
            dur = speed / brake
            leg, why = ch.leg(t, t + dur, p1, v1, -brake * v1 / speed, after=first)
            if leg is None:
                last_why = f"braking at {brake:g} m/s^2: {why}"
                continue
            legs.append(leg)
            t += dur
        p_stop, _ = legs[-1].reference(t)
        hold, why = ch.leg(t, np.inf, p_stop, np.zeros(2), np.zeros(2), after=legs[-1])
        if hold is None:
            last_why = f"holding at the stop: {why}"
            continue
        legs.append(hold)
        return legs, ""
    return None, last_why


def _certificate(law: TrackingLaw, h: float) -> ReturnCertificate:
    """The boxes of the moving set at the step nodes (and between them), until the hold."""
    t_hold = law.legs[-1].t0
    k = max(1, int(np.ceil(t_hold / h - 1e-9)))
    t = h * np.arange(k + 1)
    lo, hi, elo, ehi = [], [], [], []

    def over(a, b):
        boxes = [leg.box(a, b) for leg in law.legs if leg.t0 <= b and a <= leg.t1]
        return (np.min([bx[0] for bx in boxes], axis=0), np.max([bx[1] for bx in boxes], axis=0))

    for i, ti in enumerate(t):
        b = over(ti, ti)
        lo.append(b[0])
        hi.append(b[1])
        if i:
            e = over(t[i - 1], ti)
            elo.append(e[0])
            ehi.append(e[1])
    hold = law.legs[-1]
    flo, fhi = hold.box(hold.t0, hold.t0)
    return ReturnCertificate(True, "", t, np.array(lo), np.array(hi), np.array(elo),
                             np.array(ehi), Box(flo, fhi), controller=law)


def climb(sc, bound, x, p0, v0, goal: Box, h: float, design: ClimbDesign | None = None
          ) -> tuple[ReturnCertificate | None, str]:
    """The climb certificate from the reference ``(p0, v0)`` (``(y, z)`` m and m/s) at
    the measured state ``x``: the candidate acceleration whose reference stops nearest the
    goal box (``goal``, on ``(y, z)``) among those whose chain of legs (module docstring)
    is certified, with ``sc`` a :class:`~safemm.hover.StationCertifier` and ``h`` the
    step (s). ``(None, reason)`` when no candidate is certified."""
    design = design or ClimbDesign()
    x = _wrap(x)
    if x.shape != (6,) or not np.all(np.isfinite(x)):
        raise ValueError(f"climb needs a finite state of 6 components, got {x!r}")
    p0, v0 = np.asarray(p0, float), np.asarray(v0, float)
    glo, ghi = goal.lo[list(_POS)], goal.hi[list(_POS)]

    def gap(p):
        return float(np.linalg.norm(np.maximum(np.maximum(glo - p, p - ghi), 0.0)))

    b0 = design.brakes[-1]
    cand = []
    dirs = np.arange(8) * (np.pi / 4)
    for a in [np.zeros(2)] + [m * np.array([np.cos(d), np.sin(d)])
                             for m in design.accels for d in dirs]:
        v1 = v0 + a * h
        sp = float(np.linalg.norm(v1))
        if sp > design.v_max:
            continue
        p1 = p0 + v0 * h + 0.5 * a * h * h
        stop = p1 + (v1 * sp / (2 * b0) if sp > 0 else 0.0)
        cand.append((gap(stop), float(np.linalg.norm(a)), tuple(a)))
    cand.sort()
    why = "no acceleration is certified"
    for _, _, a in cand:
        legs, reason = _chain(sc, bound, x, p0, v0, np.array(a), h, design.brakes)
        if legs is not None:
            law = TrackingLaw(tuple(legs), sc.designs[0], sc.input_box)
            return _certificate(law, h), ""
        why = reason
    return None, f"no climb is certified (last: {why})"


def law_inputs(law: TrackingLaw, x, t: float) -> np.ndarray:
    """The law's inputs at ``x`` (``(N, 6)``) at time ``t`` without clipping (for tests):
    the leg's hover law on the error coordinates."""
    leg = law.leg_at(t)
    e = leg.shifted(np.atleast_2d(x), t)
    e[:, 4] = (e[:, 4] + np.pi) % (2 * np.pi) - np.pi
    u1, u2 = leg.law.law(list(e.T), NUMPY_OPS)
    return np.stack([np.broadcast_to(u1, len(e)), np.broadcast_to(u2, len(e))], axis=1)
