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
over every altitude the set sweeps during the leg lies within the level. Alternatively
the law keeps the wind's own feed-forward and the reference's acceleration is carried as
one more disturbance (the deviation the law meets is ``dw - a``): then every leg of a
chain shares one trim and one set, and nothing jumps where legs meet
(:func:`_chain_carried`, tried first for each candidate).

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
from functools import cached_property

import numpy as np

from safemm.box import Box
from safemm.certify import ReturnCertificate
from safemm.hover import HoverDesign, HoverLaw, band_need, hover_law

__all__ = ["ClimbDesign", "Leg", "TrackingLaw", "climb", "set_inside"]

_POS = (0, 2)  # y, z in the state
_VEL = (1, 3)  # vy, vz


@dataclass(frozen=True)
class ClimbDesign:
    """The accelerations a climb tries."""

    accels: tuple[float, ...] = (1.0, 0.5, 0.25, 0.12, 0.06, 0.03)
    """Magnitudes of the reference's acceleration over the step's leg (m/s^2), tried in
    eight directions each and ranked by where the reference would stop."""
    brakes: tuple[float, ...] = (1.0, 0.5, 0.25, 0.12, 0.06, 0.03)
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

    @cached_property
    def half(self) -> np.ndarray:
        """Half-widths of the set's bounding box around the reference (state units)."""
        return self.scale * _extent(self.ell, self.law)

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
        sa, sb = max(t_lo, self.t0) - self.t0, min(t_hi, self.t1) - self.t0
        v_a, v_b = self.v0 + self.a * sa, self.v0 + self.a * sb
        lo = self.law.equilibrium - self.half
        hi = self.law.equilibrium + self.half
        lo[list(_POS)] += plo
        hi[list(_POS)] += phi
        lo[list(_VEL)] += np.minimum(v_a, v_b)  # v is linear in t over a leg
        hi[list(_VEL)] += np.maximum(v_a, v_b)
        return lo, hi


def _extent(ell, law: HoverLaw) -> np.ndarray:
    """Half-widths of ``ell``'s set in the states under ``law``'s coordinates (unscaled),
    kept on ``ell`` by the law's trim, ``|G|`` and axial gains (which fix ``law.T``): the
    legs of a climb's candidates share a few laws."""
    memo = ell.__dict__.setdefault("_extent_memo", {})
    key = (law.trim, law.big_g, law.design.axial_gains)
    out = memo.get(key)
    if out is None:
        if len(memo) > 4096:
            memo.clear()
        out = memo[key] = ell.extent(np.linalg.inv(law.T))
        out.flags.writeable = False
    return out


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
        """The leg in force at ``t``; at a leg's end (within 1 ns, the rounding of a sample
        time ``t0 + k dt``) the next one."""
        for leg in self.legs:
            if t < leg.t1 - 1e-9:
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
        """The law at the certificate's start (``t = 0``)."""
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
    if (a.law is b.law and a.ell is b.ell and a.scale <= b.scale
            and np.array_equal(pa, pb) and np.array_equal(va, vb)):
        return True  # one set (a chain with one trim)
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


BAND_GRID = 1e-3
"""Grid the GP inputs of a band query are rounded out to (m): one climb asks for the band
over many nearly equal altitude ranges, and a query over the rounded (larger) range is a
sound stand-in for every range inside it."""


class _Bands:
    """The GP band over boxes of states for one climb, each query's GP inputs rounded
    outward by one to two :data:`BAND_GRID` cells, so that nearly equal queries share
    one answer (the band over a superset: sound)."""

    def __init__(self, sc, bound) -> None:
        self.gi = list(sc.system.gp_inputs)
        self.bound = bound
        self.memo: dict = {}

    def __call__(self, lo, hi):
        k_lo = np.floor(np.asarray(lo, float)[self.gi] / BAND_GRID) - 1.0
        k_hi = np.ceil(np.asarray(hi, float)[self.gi] / BAND_GRID) + 1.0
        key = (tuple(k_lo), tuple(k_hi))
        out = self.memo.get(key)
        if out is None:
            qlo, qhi = k_lo * BAND_GRID, k_hi * BAND_GRID
            wlo, whi = self.bound.box_bounds(qlo[None], qhi[None])
            out = (np.asarray(wlo, float)[0], np.asarray(whi, float)[0])
            self.memo[key] = out
        return out


class _Chain:
    """Legs being built for one candidate: each certified in turn (``bound`` a
    :class:`_Bands`)."""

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
        wlo, whi = self.bound(ref, ref)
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
            off_range = False
            need_seen: dict = {}  # per pole set
            for beta, ell, dgl in levels:
                if beta < need_seen.get(dgl.poles, 0.0):
                    continue  # a larger set of these poles only widens the band over it
                for scale, u_lo, u_hi in [(1.0, ell.u_lo, ell.u_hi), *ell.grown]:
                    if sc._inputs_reason(u_lo, u_hi):
                        break
                    leg, reason, need = self._try(t0, t1, p0, v0, a, ff0, dgl, beta, ell,
                                                  scale, holds, after)
                    if leg is not None:
                        return leg, ""
                    if i == order[0] or "|G|" not in reason:
                        why = reason
                    off_range |= "|G|" in reason
                    if need is not None:
                        need_seen[dgl.poles] = max(need_seen.get(dgl.poles, 0.0), need)
                        break
            if not off_range:
                break  # the other ranges are only for a |G| the feed-forward moved
        return None, why

    def _try(self, t0, t1, p0, v0, a, ff0, dg, beta, ell, scale, holds, after):
        """One level and scale: ``(leg, reason, need)``, ``need`` None when a larger
        scale may do (the set did not hold the state or the set before), else the band
        this level's set needs (infinite when no larger set can do better: it would meet
        the same unsafe box or region)."""
        sc = self.sc
        t_end = t1 if np.isfinite(t1) else t0

        def make(ff):
            law = hover_law((0.0, 0.0), ff - a, dg, sc.input_box)
            return Leg(t0, t1, p0, v0, a, law, ell, scale, beta, 0.0)

        ff = ff0
        for _ in range(3):
            lo, hi = make(ff).box(t0, t_end)
            wlo, whi = self.bound(lo, hi)
            if not np.all(np.isfinite(wlo) & np.isfinite(whi)):
                return None, "the GP has no bound over the leg's altitudes", np.inf
            new = 0.5 * (wlo + whi)
            if np.allclose(new, ff, atol=1e-9):
                break
            ff = new
        leg = make(ff)
        lo, hi = leg.box(t0, t_end)
        wlo, whi = self.bound(lo, hi)
        if not np.all(np.isfinite(wlo) & np.isfinite(whi)):
            return None, "the GP has no bound over the leg's altitudes", np.inf
        if not dg.g_lo <= leg.law.big_g <= dg.g_hi:
            return None, (f"|G| = {leg.law.big_g:.3g} m/s^2 of the leg leaves the certified "
                          f"[{dg.g_lo:g}, {dg.g_hi:g}]"), 0.0
        need = band_need(leg.law.trim, wlo, whi, ff)
        if need > beta:
            return None, f"the band over the leg's set needs {need:.3g} m/s^2", float(need)
        if holds is not None:
            if not leg.value(holds[None], t0)[0] <= scale * scale * (1.0 - 1e-9):
                return None, "the leg's set does not hold the state", None
        elif after is not None and not set_inside(after, leg, t0):
            return None, "the set of the leg before does not fit in this leg's set", None
        why = sc.clearance(lo, hi, "the leg's set")
        if why:
            return None, why, np.inf
        return Leg(t0, t1, p0, v0, a, leg.law, ell, scale, beta, float(need)), "", None


def _on_samples(dur: float, dt: float) -> float:
    """``dur`` rounded up to whole samples of ``dt``: a leg whose acceleration is fed
    forward must end on a sample of the plant (``h`` is a whole number of them), so that
    no held input of one leg's law is applied under the next leg's reference (between
    samples neither certificate would cover it)."""
    return max(1, int(np.ceil(dur / dt - 1e-9))) * dt


def _chain(sc, bound, x, p0, v0, a, h, brakes):
    """The legs of one candidate acceleration ``a`` (each leg feeding its acceleration
    forward), or ``(None, reason)``. The braking legs end on the plant's samples
    (:func:`_on_samples`): their deceleration is ``speed / duration``, at most the brake's."""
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
            dur = _on_samples(speed / brake, sc.design.sample_dt)
            leg, why = ch.leg(t, t + dur, p1, v1, -(speed / dur) * v1 / speed, after=first)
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


def _plan(p0, v0, a, h, brake):
    """The reference's legs ``(t0, t1, p, v, acc)``: ``a`` for ``h``, then braking at
    ``brake`` to rest (none when it is at rest, or ``brake`` None), then the hold."""
    p1 = p0 + v0 * h + 0.5 * a * h * h
    v1 = v0 + a * h
    speed = float(np.linalg.norm(v1))
    out = [(0.0, h, p0, v0, a)]
    t, p = h, p1
    if speed > 1e-9 and brake is not None:
        dur = speed / brake
        acc = -brake * v1 / speed
        out.append((t, t + dur, p1, v1, acc))
        t, p = t + dur, p1 + v1 * dur + 0.5 * acc * dur * dur
    out.append((t, np.inf, p, np.zeros(2), np.zeros(2)))
    return out, speed


def _chain_carried(sc, bound, x, p0, v0, a, h, brakes):
    """The legs of one candidate acceleration ``a`` with one trim for the whole chain: the
    law's feed-forward is the wind's alone, and the reference's acceleration is carried as
    a disturbance. In the error coordinates the hover law then meets the deviation
    ``dw - a``, so ``|d_b| <= |c a_1 + s a_2| + |c| dw_1 + |s| dw_2`` (and ``d_a`` alike)
    must lie within the level over every leg's swept set. The legs share one set, so where
    they meet nothing jumps. ``(legs, "")`` or ``(None, reason)``."""
    ref = np.zeros(6)
    ref[list(_POS)] = p0
    wlo, whi = bound(ref, ref)
    if not np.all(np.isfinite(wlo) & np.isfinite(whi)):
        return None, "the GP has no bound at the reference"
    ff = 0.5 * (wlo + whi)
    g0 = float(np.hypot(ff[0], sc.design.a_g - ff[1]))
    dg, levels = sc._levels_for(g0)
    if dg is None:
        return None, (f"|G| = {g0:.3g} m/s^2 at the reference lies outside the certified "
                      f"[{sc.design.g_lo:g}, {sc.design.g_hi:g}]")
    trim = hover_law((0.0, 0.0), ff, dg, sc.input_box).trim  # the poles do not move it
    why = f"no band level is certified for |G| in [{dg.g_lo:g}, {dg.g_hi:g}]"
    plans = [_plan(p0, v0, a, h, b)[0] for b in brakes]
    for beta, ell, dgl in levels:
        law = hover_law((0.0, 0.0), ff, dgl, sc.input_box)
        for scale, u_lo, u_hi in [(1.0, ell.u_lo, ell.u_hi), *ell.grown]:
            if sc._inputs_reason(u_lo, u_hi):
                break
            first = Leg(*plans[0][0], law, ell, scale, beta, 0.0)
            if not first.value(x[None], 0.0)[0] <= scale * scale * (1.0 - 1e-9):
                why = "the set does not hold the state"
                continue
            grew = False
            seen: dict = {}  # the step's leg is every brake's first: checked once
            for brake, plan in zip(brakes, plans):
                legs, bad = [], ""
                for piece in plan:
                    key = (piece[0], piece[1], *piece[2], *piece[3], *piece[4])
                    if key not in seen:
                        seen[key] = _carried_leg(sc, bound, ff, trim, piece, law, ell, scale,
                                                 beta)
                    leg, bad, over = seen[key]
                    if leg is None:
                        grew |= over
                        break
                    legs.append(leg)
                if not bad:
                    return legs, ""
                why = f"braking at {brake:g} m/s^2: {bad}"
                if len(plan) == 2:
                    break  # at rest after the step: no brake to vary
            if grew:
                break  # a larger set only widens the band over it
    return None, why


def _carried_leg(sc, bound, ff, trim, piece, law, ell, scale, beta):
    """One leg ``piece = (t0, t1, p, v, acc)`` of a carried chain: ``(leg, "", False)``, or
    ``(None, reason, over)`` with ``over`` when the band and the acceleration exceed the
    level (a larger set would only widen the band)."""
    t0, t1, p, v, acc = piece
    alone = band_need(trim, ff, ff, ff, acc)  # no band: before any band query
    if alone > beta:
        return None, f"the reference's acceleration alone needs {alone:.3g} m/s^2", True
    leg = Leg(t0, t1, p, v, acc, law, ell, scale, beta, 0.0)
    lo, hi = leg.box(t0, t1 if np.isfinite(t1) else t0)
    blo, bhi = bound(lo, hi)
    if not np.all(np.isfinite(blo) & np.isfinite(bhi)):
        return None, "the GP has no bound over the leg's altitudes", False
    need = band_need(trim, blo, bhi, ff, acc)
    if need > beta:
        return None, f"the band and the reference's acceleration need {need:.3g} m/s^2", True
    why = sc.clearance(lo, hi, "the set")
    if why:
        return None, why, False
    return Leg(t0, t1, p, v, acc, law, ell, scale, beta, float(need)), "", False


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


NAV_CELL = 0.1
"""Cell of the grid of :func:`_navigation` (m)."""


def _navigation(sc, goal: Box):
    """Distance to the goal box on ``(y, z)`` around the unsafe boxes: shortest paths on a
    grid of ``NAV_CELL`` (8 neighbours) over the region, the unsafe boxes grown by the
    smallest certified set's half-widths; straight-line distance where the grid does not
    reach (no region, or a point off it). Only the ranking of climbs uses it: every leg is
    still certified against the unsafe boxes themselves."""
    key = (id(goal), tuple(goal.lo), tuple(goal.hi))
    cache = sc.__dict__.setdefault("_nav", {})
    if key in cache:
        return cache[key]
    glo, ghi = goal.lo[list(_POS)], goal.hi[list(_POS)]

    def straight(p):
        return float(np.linalg.norm(np.maximum(np.maximum(glo - p, p - ghi), 0.0)))

    region = sc.region
    if region is None or not np.all(np.isfinite(region.lo[list(_POS)])) or not np.all(
            np.isfinite(region.hi[list(_POS)])):
        cache[key] = straight
        return straight
    lo, hi = region.lo[list(_POS)], region.hi[list(_POS)]
    shape = np.maximum(np.ceil((hi - lo) / NAV_CELL).astype(int), 1) + 1
    ys = lo[0] + NAV_CELL * np.arange(shape[0])
    zs = lo[1] + NAV_CELL * np.arange(shape[1])
    yy, zz = np.meshgrid(ys, zs, indexing="ij")
    # half the smallest set's lateral half-width (b, in the hover frame) on both axes
    sets = [ell for lv in sc.levels for _, ell, _ in lv]
    grow = 0.5 * min((float(ell.radius[0]) for ell in sets), default=0.0)
    free = np.ones(shape, bool)
    for ub in sc.unsafe:
        ulo, uhi = ub.lo[list(_POS)] - grow, ub.hi[list(_POS)] + grow
        free &= ~((yy >= ulo[0]) & (yy <= uhi[0]) & (zz >= ulo[1]) & (zz <= uhi[1]))
    dist = np.full(shape, np.inf)
    inside = ((yy >= glo[0]) & (yy <= ghi[0]) & (zz >= glo[1]) & (zz <= ghi[1])) & free
    if not inside.any():
        cache[key] = straight
        return straight
    import heapq

    dist[inside] = 0.0
    heap = [(0.0, int(i), int(j)) for i, j in np.argwhere(inside)]
    heapq.heapify(heap)
    steps = [(di, dj, NAV_CELL * float(np.hypot(di, dj))) for di in (-1, 0, 1)
             for dj in (-1, 0, 1) if di or dj]
    while heap:
        d, i, j = heapq.heappop(heap)
        if d > dist[i, j]:
            continue
        for di, dj, c in steps:
            a, b = i + di, j + dj
            if 0 <= a < shape[0] and 0 <= b < shape[1] and free[a, b] and d + c < dist[a, b]:
                dist[a, b] = d + c
                heapq.heappush(heap, (d + c, a, b))

    far = float(np.max(dist[np.isfinite(dist)]))

    def nav(p):
        """Bilinear in the grid's distances (the corners that are finite)."""
        q = (np.asarray(p, float) - lo) / NAV_CELL
        i, j = np.floor(q).astype(int)
        fy, fz = q - (i, j)
        num = den = 0.0
        for a, b, wgt in ((i, j, (1 - fy) * (1 - fz)), (i + 1, j, fy * (1 - fz)),
                          (i, j + 1, (1 - fy) * fz), (i + 1, j + 1, fy * fz)):
            if 0 <= a < shape[0] and 0 <= b < shape[1] and np.isfinite(dist[a, b]):
                num += wgt * dist[a, b]
                den += wgt
        if den > 1e-9:
            return num / den
        return straight(p) + far

    cache[key] = nav
    return nav


def climb(sc, bound, x, p0, v0, goal: Box, h: float, design: ClimbDesign | None = None
          ) -> tuple[ReturnCertificate | None, str]:
    """The climb certificate from the reference ``(p0, v0)`` (``(y, z)`` m and m/s) at
    the measured state ``x``: the candidate acceleration whose reference stops nearest the
    goal box (``goal``, on ``(y, z)``) among those whose chain of legs (module docstring)
    is certified, with ``sc`` a :class:`~safemm.hover.StationCertifier` and ``h`` the
    step (s). ``design`` None: ``sc.climb_design``; ``(None, "climbing is off")`` when
    that is None too. ``(None, reason)`` when no candidate is certified. A certified
    climb comes with ``""`` when it is the candidate ranked first, else with why that one
    was refused (the run's summary counts it for the steps that only hold)."""
    design = design or getattr(sc, "climb_design", None)
    if design is None:
        return None, "climbing is off"
    x = _wrap(x)
    if x.shape != (6,) or not np.all(np.isfinite(x)):
        raise ValueError(f"climb needs a finite state of 6 components, got {x!r}")
    p0, v0 = np.asarray(p0, float), np.asarray(v0, float)
    dt = sc.design.sample_dt
    if not abs(h / dt - round(h / dt)) <= 1e-6:
        return None, (f"no climb: the step h = {h:g} s is not a whole number of the law's "
                      f"samples ({dt:g} s), so legs cannot end on them")
    gap = _navigation(sc, goal)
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
    bound = _Bands(sc, bound)
    why = first = "no acceleration is certified"
    for rank, (_, _, a) in enumerate(cand):
        a = np.array(a)
        # one trim for the chain first (no jumps, so no grown sets); else each leg's own
        legs, reason = _chain_carried(sc, bound, x, p0, v0, a, h, design.brakes)
        if legs is None:
            legs, reason = _chain(sc, bound, x, p0, v0, a, h, design.brakes)
        if legs is not None:
            law = TrackingLaw(tuple(legs), sc.designs[0], sc.input_box)
            return _certificate(law, h), ("" if rank == 0 else
                                          f"the climb nearest the goal was refused: {first}")
        if rank == 0:
            first = reason
        why = reason
    return None, f"no climb is certified (last: {why})"

