"""The quadrotor's station keeping and its certified return sets that move with it.

Any hover point is a station point (issue 18): a return set is the certified invariant
ellipsoid (:mod:`safemm.invariant`) of a hover law around the station, valid where the GP
band over the set's own altitudes lies within the band the ellipsoid was certified for,
and clear of every unsafe box. One certificate serves every station:

The hover frame
---------------
At a station with wind feed-forward ``w_ff`` the net acceleration to cancel is
``G = (w1_ff, w2_ff - a_g)``; the trim roll ``theta_e = atan2(w1_ff, a_g - w2_ff)`` points
the thrust along ``-G``, of magnitude ``|G|``. Rotating the plane by ``theta_e``
(``c, s = cos, sin theta_e``): lateral ``b = c dy + s dz``, axial ``a = -s dy + c dz``, and
``phi = theta - theta_e``, eq. (23) becomes exactly

    b'' = -u1 sin(phi) + d_b,        a'' = u1 cos(phi) - |G| + d_a,        phi'' = u2,

with ``d_b = c dw1 + s dw2``, ``d_a = -s dw1 + c dw2`` and ``dw = w - w_ff``: a quadrotor in
still air under gravity ``|G|``. The law cancels the thrust's tilt and is linear in the
normalised coordinates ``zeta = (b, vb, a_a, va, psi, chi)`` (``a_a`` the axial
acceleration command), ``psi = -|G| phi``, ``chi = -|G| omega``::

    a_a = -k_z a - k_v va,          u1 = (|G| + a_a) / cos(phi),
    u2 = (c1 b + c2 vb + c3 psi + c4 chi) / |G|,

so that ``va' = a_a + d_a``, ``a_a' = -k_z va - k_v va'`` and
``chi' = -(c1 b + c2 vb + c3 psi + c4 chi)`` exactly, and
``vb' = (|G| + a_a) tan(psi / |G|) + d_b``, whose linear part ``psi + d_b`` does not depend
on ``|G|``: the poles (all real, so well damped: ``|Im| = 0 < |Re|``) are those of
:class:`HoverDesign` for every station. A set is certified once per band level and range
``[g_lo, g_hi]`` of ``|G|`` (the third disturbance of :class:`NormalisedHover`, an
interval): it holds, in ``zeta``, at every station whose ``|G|`` lies in the range, and in
the states it is its image under the station's (linear) change of coordinates. The
measured band against the set's size is in ``docs/invariant_sets.md``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from safemm.box import Box
from safemm.certify import ReturnCertificate, _failed
from safemm.interval import NUMPY_OPS
from safemm.invariant import InvariantEllipsoid, invariant_ellipsoid
from safemm.reach import intersects_any

__all__ = ["FINE", "HoverDesign", "HoverLaw", "NormalisedHover", "StationCertifier", "band_need",
           "hover_law"]

FINE = (((2.25, 3.0, 3.75, 4.5, 6.0, 8.0), (0.05, 0.1, 0.15, 0.2, 0.25, 0.3)),)
"""The faster pole sets :class:`StationCertifier` certifies beside the base design, each
with its band levels (m/s^2): the lateral poles 1.5 times the base's, the axial twice."""


@dataclass(frozen=True)
class HoverDesign:
    """Parameters of the hover law and of its certificate."""

    poles: tuple[float, ...] = (1.5, 2.0, 2.5, 3.0, 3.0, 4.0)
    """Closed-loop poles (1/s, entered positive, placed at ``-p``): four of the lateral
    chain ``b, vb, psi, chi``, two of the axial ``a, va``. Real, so well damped."""
    g_lo: float = 4.0
    """Smallest ``|G|`` certified (m/s^2): ``a_g`` less the strongest vertical wind."""
    g_hi: float = 14.0
    """Largest ``|G|`` certified (m/s^2)."""
    a_g: float = 9.81
    """Gravity (m/s^2)."""
    phi_max: float = 0.6
    """Largest roll from the trim a certified set may hold (rad): the quadrotor stays
    upright, ``|theta| <= |theta_e| + phi_max``."""
    sample_dt: float = 0.001
    """Period at which the plant samples and holds the law (s)."""
    cells: int = 10
    """Cuts per split axis of the certificate's boundary (:mod:`safemm.invariant`)."""
    g_cells: int = 3
    """Cuts of ``[g_lo, g_hi]`` in the certificate."""

    def __post_init__(self) -> None:
        if len(self.poles) != 6 or not all(np.isfinite(p) and p > 0 for p in self.poles):
            raise ValueError(f"HoverDesign.poles must be six positive numbers, got {self.poles!r}")
        if not (0 < self.g_lo < self.g_hi and np.isfinite(self.g_hi)):
            raise ValueError(f"HoverDesign needs 0 < g_lo < g_hi, got {self.g_lo!r}, {self.g_hi!r}")
        for name in ("a_g", "phi_max", "sample_dt"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"HoverDesign.{name} must be positive and finite, got {v!r}")

    @property
    def lateral_gains(self) -> np.ndarray:
        """``(c1, c2, c3, c4)``: ``s^4 + c4 s^3 + c3 s^2 + c2 s + c1 = prod (s + p_i)``."""
        c = np.poly(-np.asarray(self.poles[:4], float))
        return np.array([c[4], c[3], c[2], c[1]])

    @property
    def axial_gains(self) -> tuple[float, float]:
        """``(k_z, k_v)`` with ``s^2 + k_v s + k_z = (s + p5)(s + p6)``."""
        p5, p6 = self.poles[4:]
        return float(p5 * p6), float(p5 + p6)


@dataclass(frozen=True)
class NormalisedHover:
    """The hover closed loop in ``zeta = (b, vb, a_a, va, psi, chi)`` with disturbance
    ``(d_b, d_a, |G|)`` (module docstring): the model :func:`invariant_ellipsoid`
    certifies."""

    design: HoverDesign

    @property
    def equilibrium(self) -> np.ndarray:
        return np.zeros(6)

    @property
    def w_nominal(self) -> np.ndarray:
        return np.array([0.0, 0.0, 0.5 * (self.design.g_lo + self.design.g_hi)])

    def law(self, x, w, ops):
        """``(u1, u2)`` at ``zeta = x`` with ``|G| = w[2]``."""
        b, vb, a_a, va, psi, chi = x
        big = w[2]
        c1, c2, c3, c4 = (float(v) for v in self.design.lateral_gains)
        phi = psi / big
        u1 = (a_a + big) / ops.cos(phi)
        lat = b * c1 + vb * c2 + psi * c3 + chi * c4
        u2 = lat / big
        return u1, u2

    def open_loop(self, x, u, w, ops):
        """Eq. (23) in the hover frame (``phi = -psi / |G|``), ``zeta'`` under ``u``."""
        b, vb, a_a, va, psi, chi = x
        big = w[2]
        kz, kv = self.design.axial_gains
        phi = psi / big
        va_dot = u[0] * ops.cos(phi) - big + w[1]
        return [vb, u[0] * ops.sin(phi) + w[0], va * (-kz) + va_dot * (-kv), va_dot, chi,
                -(u[1] * big)]

    def closed_loop(self, x, w, ops):
        """``zeta'`` under the law, simplified (the thrust's ``1 / cos`` cancels the body
        axis' ``cos``; ``tests/test_invariant.py`` checks it against :meth:`open_loop`)."""
        b, vb, a_a, va, psi, chi = x
        big = w[2]
        kz, kv = self.design.axial_gains
        c1, c2, c3, c4 = (float(v) for v in self.design.lateral_gains)
        phi = psi / big
        va_dot = a_a + w[1]
        return [vb, (a_a + big) * ops.tan(phi) + w[0], va * (-kz) + va_dot * (-kv), va_dot, chi,
                -(b * c1 + vb * c2 + psi * c3 + chi * c4)]


def certify_hover(design: HoverDesign, beta: float, *, residual=None) -> InvariantEllipsoid | str:
    """The hover law's invariant ellipsoid in ``zeta`` for hover-frame disturbances
    ``|d_b|, |d_a| <= beta`` (m/s^2) and ``|G|`` in ``[g_lo, g_hi]``; ``residual`` the model
    error on ``(vy, vz, omega)'`` (m/s^2, rad/s^2), mapped into the hover frame."""
    model = NormalisedHover(design)
    lo = np.array([-beta, -beta, design.g_lo])
    hi = np.array([beta, beta, design.g_hi])
    res = None
    if residual is not None:
        r = np.asarray(residual, float)
        rv = float(r[0] + r[1])
        kv = design.axial_gains[1]
        res = np.array([0.0, rv, kv * rv, rv, 0.0, design.g_hi * float(r[2])])
    scale = np.array([1.0, 1.0, 3.0, 1.0, design.g_hi * 0.3, design.g_hi])
    out = invariant_ellipsoid(model, lo, hi, split=(2, 4), cells=design.cells,
                              w_split=(2,), w_cells=design.g_cells, blocks=((0, 1, 4, 5), (2, 3)),
                              scale=scale,
                              sample_dt=design.sample_dt, residual=res)
    if isinstance(out, str):
        return out
    if out.radius[4] / design.g_lo > design.phi_max:
        return (f"the set's roll {out.radius[4] / design.g_lo:.3g} rad exceeds phi_max = "
                f"{design.phi_max:g}")
    return out


@dataclass(frozen=True)
class HoverLaw:
    """The hover law at one station, in the states ``(y, vy, z, vz, theta, omega)``: a
    safety controller of :mod:`safemm.safety` (``hold = "continuous"``)."""

    station: tuple[float, float]
    """Hover point ``(y_s, z_s)`` (m)."""
    wind_ff: tuple[float, float]
    """Wind feed-forward ``(w1_ff, w2_ff)`` (m/s^2)."""
    design: HoverDesign
    input_box: Box
    """``U``."""
    hold: str = "continuous"
    periodic: tuple = ((4, 2 * np.pi),)
    state_scale: tuple[float, ...] = field(default=(1.0, 1.0, 1.0, 1.0, 0.3, 1.0))

    @property
    def sample_dt(self) -> float:
        return self.design.sample_dt

    @property
    def station_text(self) -> str:
        """``"(y, z) = (..., ...) m"``, for events."""
        return f"(y, z) = ({self.station[0]:.3g}, {self.station[1]:.3g}) m"

    @cached_property
    def big_g(self) -> float:
        """``|G|`` (m/s^2)."""
        return float(np.hypot(self.wind_ff[0], self.design.a_g - self.wind_ff[1]))

    @cached_property
    def trim(self) -> float:
        """``theta_e`` (rad)."""
        return float(np.arctan2(self.wind_ff[0], self.design.a_g - self.wind_ff[1]))

    @property
    def equilibrium(self) -> np.ndarray:
        return np.array([self.station[0], 0.0, self.station[1], 0.0, self.trim, 0.0])

    @property
    def w_nominal(self) -> np.ndarray:
        return np.asarray(self.wind_ff, float)

    @cached_property
    def T(self) -> np.ndarray:
        """``zeta = T (x - x_e)`` (``(6, 6)``)."""
        c, s, g = np.cos(self.trim), np.sin(self.trim), self.big_g
        t = np.zeros((6, 6))
        t[0, [0, 2]] = c, s
        t[1, [1, 3]] = c, s
        kz, kv = self.design.axial_gains
        t[3, [1, 3]] = -s, c
        t[2, [0, 2]] = kz * s, -kz * c  # a_a = -k_z a - k_v va
        t[2] += -kv * t[3]
        t[4, 4] = -g
        t[5, 5] = -g
        t.flags.writeable = False
        return t

    def domain(self, lo, hi) -> np.ndarray:
        """Boxes (``(N, 6)``) on which the law is defined: ``|theta - theta_e| < 1.4``."""
        lo, hi = np.atleast_2d(lo), np.atleast_2d(hi)
        return (lo[:, 4] - self.trim > -1.4) & (hi[:, 4] - self.trim < 1.4)

    def _zeta(self, x, ops):
        y, vy, z, vz, th, om = x
        c, s, g = np.cos(self.trim), np.sin(self.trim), self.big_g
        kz, kv = self.design.axial_gains
        dy, dz = y - self.station[0], z - self.station[1]
        va = vy * (-s) + vz * c
        a_a = (dy * (-s) + dz * c) * (-kz) + va * (-kv)
        return [dy * c + dz * s, vy * c + vz * s, a_a, va, (th - self.trim) * (-g), om * (-g)]

    def law(self, x, ops):
        """``(u1, u2)`` at ``x`` (``theta`` wrapped), written against ``ops``."""
        zeta = self._zeta(x, ops)
        model = NormalisedHover(self.design)
        return model.law(zeta, [0.0, 0.0, self.big_g], ops)

    def closed_loop(self, x, w, ops):
        """Eq. (23) under the law (``x'``), for the sound one-step tubes of
        :class:`~safemm.certify.ReturnCertifier`."""
        u1, u2 = self.law(x, ops)
        th = x[4]
        return [x[1], -(u1 * ops.sin(th)) + w[0], x[3], u1 * ops.cos(th) - self.design.a_g + w[1],
                x[5], u2]

    def __call__(self, x) -> np.ndarray:
        return self.act(np.asarray(x, float)[None])[0]

    def act(self, x) -> np.ndarray:
        """The inputs the plant applies at the states ``x`` (``(N, 6)``): the law, which
        stays inside ``U`` on every certified set; elsewhere clipped to ``U``, and far from
        the trim (``|theta - theta_e| >= 1.2``, where the thrust law does not apply) the
        vehicle levelled with the least thrust."""
        x = np.array(x, float)
        x[:, 4] = (x[:, 4] + np.pi) % (2 * np.pi) - np.pi
        lo, hi = self.input_box.lo, self.input_box.hi
        with np.errstate(all="ignore"):
            u1, u2 = self.law(list(x.T), NUMPY_OPS)
        phi = (x[:, 4] - self.trim + np.pi) % (2 * np.pi) - np.pi
        far = np.abs(phi) >= 1.2
        u1 = np.where(far, max(lo[0], 0.0), np.nan_to_num(u1))
        u2 = np.where(far, -8.0 * (2.0 * phi + x[:, 5]), np.nan_to_num(u2))
        return np.stack([np.clip(u1, lo[0], hi[0]), np.clip(u2, lo[1], hi[1])], axis=1)


def band_need(trim: float, wlo, whi, ff, acc=(0.0, 0.0)) -> float:
    """The band over a set in the hover frame of the trim ``trim`` (m/s^2), which must lie
    within the set's level: with the wind in ``[wlo, whi]`` and the feed-forward ``ff``,
    ``dw = max(|wlo - ff|, |whi - ff|)`` per channel and ``|d_b| <= |c a_1 + s a_2| +
    |c| dw_1 + |s| dw_2`` (``d_a`` alike), ``acc`` the reference's acceleration when it
    is carried as a disturbance (:func:`safemm.climb._chain_carried`; else zero)."""
    c, s = np.cos(trim), np.sin(trim)
    dw = np.maximum(np.abs(np.asarray(wlo) - ff), np.abs(np.asarray(whi) - ff))
    lat, ax = abs(c * acc[0] + s * acc[1]), abs(-s * acc[0] + c * acc[1])
    return float(max(lat + abs(c) * dw[0] + abs(s) * dw[1], ax + abs(s) * dw[0] + abs(c) * dw[1]))


def hover_law(station, wind_ff, design: HoverDesign, input_box: Box) -> HoverLaw:
    """A :class:`HoverLaw` (its numbers as plain floats)."""
    return HoverLaw((float(station[0]), float(station[1])),
                    (float(wind_ff[0]), float(wind_ff[1])), design, input_box)


def _cache_path(design: HoverDesign, beta: float, residual) -> Path:
    """Where the certificate of ``(design, beta, residual)`` is kept: its key hashes them
    with this module's and :mod:`safemm.invariant`'s sources."""
    from safemm import invariant
    from safemm.codegen import cache_root

    h = hashlib.sha256()
    for mod in (invariant.__file__, __file__):
        with open(mod, "rb") as fh:
            h.update(fh.read())
    h.update(repr((design, float(beta), None if residual is None
                   else np.asarray(residual, float).tolist())).encode())
    return cache_root() / "hover" / f"{h.hexdigest()[:32]}.npz"


def cached_hover(design: HoverDesign, beta: float, *, residual=None):
    """:func:`certify_hover`, kept on disk (``$SAFEMM_CACHE/hover``): the certificate is a
    pure function of its arguments and the two modules' sources, which its key hashes."""
    path = _cache_path(design, beta, residual)
    if path.exists():
        try:
            with np.load(path, allow_pickle=False) as f:
                if "reason" in f:
                    return str(f["reason"])
                return InvariantEllipsoid(
                    f["x_e"], f["X"], float(f["alpha"]), f["D"], f["w_lo"], f["w_hi"],
                    f["u_lo"], f["u_hi"], int(f["cells"]),
                    tuple(tuple(int(j) for j in np.flatnonzero(f["labels"] == g))
                          for g in range(int(f["labels"].max()) + 1)),
                    tuple((float(a), lo, hi) for a, lo, hi in
                          zip(f["grown_s"], f["grown_lo"], f["grown_hi"])))
        except (OSError, ValueError, KeyError):
            pass
    out = certify_hover(design, beta, residual=residual)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp.npz")
        if isinstance(out, str):
            np.savez(tmp, reason=np.array(out))
        else:
            np.savez(tmp, x_e=out.x_e, X=out.X, alpha=out.alpha, D=out.D, w_lo=out.w_lo,
                     w_hi=out.w_hi, u_lo=out.u_lo, u_hi=out.u_hi, cells=out.cells,
                     grown_s=np.array([g[0] for g in out.grown], float),
                     grown_lo=np.array([g[1] for g in out.grown], float).reshape(-1, 2),
                     grown_hi=np.array([g[2] for g in out.grown], float).reshape(-1, 2),
                     labels=np.array([next(g for g, b in enumerate(out.groups) if j in b)
                                      for j in range(len(out.x_e))], dtype=int))
        os.replace(tmp, path)
    except OSError:
        pass
    return out


class StationCertifier:
    """Certified return sets at stations that move with the vehicle.

    Parameters
    ----------
    system : PlanarQuadrotor
    input_box : Box
        ``U``: every set's inputs must lie in it.
    unsafe : tuple of Box
    region : Box or None
        Where return sets may lie (the GP's domain on ``z``); None: anywhere.
    design : HoverDesign
        The law; its ``[g_lo, g_hi]`` is cut at ``g_splits`` into ranges certified apart,
        and certified again on ranges from the middle of one to the middle of the next, so
        that every ``|G|`` lies well inside some range: a station near a cut keeps its set
        when its feed-forward moves ``|G|`` a little.
    betas : sequence of float
        Band levels certified at construction (m/s^2, hover frame), smallest first.
    g_splits : sequence of float
        Where ``[g_lo, g_hi]`` is cut (m/s^2).
    residual : array_like, shape (6,), optional
        Model-error bound on ``x'`` (the MuJoCo quadrotor's).
    step_radii : sequence of float
        Distances of the stations a station step tries (m, :meth:`advance`), largest
        first.
    climb : ClimbDesign or None
        With a :class:`~safemm.climb.ClimbDesign`, the station moves at speed
        (:func:`safemm.climb.climb`) before station steps are tried; None: station steps
        only.
    fine : sequence of (poles, betas)
        Faster pole sets of the same law (``HoverDesign.poles``), each certified at its own
        band levels: where the GP has learned, a narrow band is held by a smaller set, so
        the band over the set's altitudes grows less with the wind's gradient
        (``docs/invariant_sets.md``, "Pole sets"). Their roll acceleration leaves ``U``
        at the wide bands, which the base design's slower poles hold.
    """

    kind = "station"

    def __init__(self, system, input_box: Box, unsafe, region: Box | None = None, *,
                 design: HoverDesign | None = None, betas=(0.25, 0.3, 0.35, 0.4, 0.45, 0.5, 0.55, 0.6),
                 g_splits=(4.5, 5.25, 6.0, 7.0, 9.0, 11.0), residual=None,
                 step_radii=(2.0, 1.4, 1.0, 0.7, 0.5, 0.35, 0.25, 0.18, 0.12, 0.08, 0.05, 0.035,
                             0.025, 0.015, 0.01), climb=None, fine=FINE) -> None:
        import time

        self.system = system
        self.input_box = input_box
        self.unsafe = tuple(unsafe)
        self.region = region
        self.design = design or HoverDesign()
        res = None if residual is None else np.asarray(residual, float)[[1, 3, 5]]
        d = self.design
        edges = [d.g_lo, *[g for g in g_splits if d.g_lo < g < d.g_hi], d.g_hi]
        mids = [0.5 * (a + b) for a, b in zip(edges, edges[1:])]
        ranges = sorted([*zip(edges, edges[1:]), *zip(mids, mids[1:])])
        self.designs = [dataclasses.replace(d, g_lo=a, g_hi=b) for a, b in ranges]
        # (poles, band levels): the base design's, then the faster ones (HoverDesign checks
        # each pole set)
        families = [(d.poles, tuple(betas))] + [
            (dataclasses.replace(d, poles=tuple(float(p) for p in poles)).poles, tuple(fb))
            for poles, fb in fine]
        for _, fb in families:
            for beta in fb:
                if not (np.isfinite(beta) and beta > 0):
                    raise ValueError(f"band levels must be positive, got {beta!r}")
        # per G range: [(beta, set, design)], the base design's levels first, then each
        # faster pole set's, each in increasing beta (measured: the faster poles tried
        # first slowed the climbs under constant and gradient winds, docs/invariant_sets.md)
        self.levels: list[list[tuple[float, InvariantEllipsoid, HoverDesign]]] = []
        self.refused: list[tuple[float, float, str]] = []
        # the reasons of refused boxes, counted by kind (safemm.reasons), for the summary
        self.reasons: dict = {}
        self.timings: list[tuple[float, float, float]] = []
        for base in self.designs:
            lv = []
            for rank, (poles, fbetas) in enumerate(families):
                dg = dataclasses.replace(base, poles=poles)
                for beta in sorted(float(b) for b in fbetas):
                    t0 = time.perf_counter()
                    out = cached_hover(dg, beta, residual=res)
                    self.timings.append((dg.g_lo, beta, time.perf_counter() - t0))
                    reason = (out if isinstance(out, str)
                              else self._inputs_reason(out.u_lo, out.u_hi))
                    if reason:
                        # a wider band needs a larger set: none is tried past the first refusal
                        self.refused.append((dg.g_lo, beta, reason))
                        break
                    lv.append((rank, beta, out, dg))
            lv.sort(key=lambda e: (e[0], e[1]))
            self.levels.append([(beta, ell, dg) for _, beta, ell, dg in lv])
        self._verts = np.array(np.meshgrid(*[[0, 1]] * 6, indexing="ij")).reshape(6, -1).T
        # the station steps tried by :meth:`advance` (m), largest first
        self.climb_design = climb
        self.step_radii = tuple(float(r) for r in step_radii)
        if not self.step_radii or not all(np.isfinite(r) and r > 0 for r in self.step_radii):
            raise ValueError(f"step_radii must be positive numbers, got {step_radii!r}")

    def _inputs_reason(self, u_lo, u_hi) -> str:
        """Why the law's inputs over a set (ranges ``u_lo``, ``u_hi``) leave ``U`` (the
        thrust also below 0), or ``""``."""
        lo, hi = self.input_box.lo, self.input_box.hi
        if u_lo[0] < max(lo[0], 0.0) or u_hi[0] > hi[0]:
            return (f"thrust over the set [{u_lo[0]:.3g}, {u_hi[0]:.3g}] leaves "
                    f"U's [{max(lo[0], 0.0):.3g}, {hi[0]:.3g}]")
        if u_lo[1] < lo[1] or u_hi[1] > hi[1]:
            return (f"roll acceleration over the set [{u_lo[1]:.3g}, {u_hi[1]:.3g}] "
                    f"leaves U's [{lo[1]:.3g}, {hi[1]:.3g}]")
        return ""

    @property
    def certified_band(self) -> float:
        """The widest band level certified on every ``|G|`` range (m/s^2), 0 when none."""
        return min(max((b for b, _, _ in lv), default=0.0) for lv in self.levels)

    def clearance(self, lo, hi, what: str) -> str:
        """Why the box ``[lo, hi]`` holding ``what`` (a set, in words) may not be a return
        set: it leaves the region of the GP's domain, or meets an unsafe box; ``""`` when
        neither."""
        if self.region is not None and not (np.all(lo >= self.region.lo)
                                            and np.all(hi <= self.region.hi)):
            return f"{what} leaves the region of the GP's domain"
        if intersects_any(np.asarray(lo)[None], np.asarray(hi)[None], self.unsafe)[0]:
            return f"{what} meets an unsafe box"
        return ""

    def _levels_for(self, g: float):
        """``(range, levels)``: the base design of the ``|G|`` range that holds ``g``
        farthest inside (relative to its width) and its ``[(beta, set, design)]``;
        ``(None, [])`` outside every range."""
        best, out = -1.0, (None, [])
        for dg, lv in zip(self.designs, self.levels):
            depth = min(g - dg.g_lo, dg.g_hi - g) / (dg.g_hi - dg.g_lo)
            if depth >= 0 and depth > best:
                best, out = depth, (dg, lv)
        return out

    @staticmethod
    def station_set(law: HoverLaw, ell: InvariantEllipsoid, scale: float = 1.0):
        """``(T, lo, hi)``: the station's set is ``{x : ell.value(T (x - x_e)) <= scale^2}``
        in the states; ``[lo, hi]`` its bounding box."""
        t = law.T
        r = scale * ell.extent(np.linalg.inv(t))
        xe = law.equilibrium
        return t, xe - r, xe + r

    def _band(self, bound, lo, hi):
        gi = list(self.system.gp_inputs)
        wlo, whi = (np.asarray(v, float)[0] for v in bound.box_bounds(lo[gi][None], hi[gi][None]))
        return wlo, whi

    def _try(self, bound, lo, hi, station=None):
        """The certificate of the box ``[lo, hi]`` (one, wrapped chart) at ``station``
        (``(y, z)``; None: the box's centre), or a reason."""
        centre = 0.5 * (lo + hi)
        if station is None:
            station = (centre[0], centre[2])
        at = np.array([station[0], 0.0, station[1], 0.0, 0.0, 0.0])
        wlo, whi = self._band(bound, at, at)
        if not np.all(np.isfinite(wlo) & np.isfinite(whi)):
            return None, "the GP has no bound at the station"
        ff0 = 0.5 * (wlo + whi)
        why = "no band level is certified"
        g0 = float(np.hypot(ff0[0], self.design.a_g - ff0[1]))
        dg, levels = self._levels_for(g0)
        if dg is None:
            return None, (f"|G| = {g0:.3g} m/s^2 at the station lies outside the certified "
                          f"[{self.design.g_lo:g}, {self.design.g_hi:g}]")
        if not levels:
            return None, f"no band level is certified for |G| in [{dg.g_lo:g}, {dg.g_hi:g}]"
        rank = 0  # the reason kept is that of the set that passed the most checks

        def keep(reason: str, r: int) -> None:
            nonlocal why, rank
            if r >= rank:
                why, rank = reason, r

        for beta, ell, dgl in levels:
            for scale, u_lo, u_hi in [(1.0, ell.u_lo, ell.u_hi), *ell.grown]:
                if self._inputs_reason(u_lo, u_hi):
                    keep("no certified set that holds the box keeps the inputs in U", 1)
                    break
                cert, reason, stop = self._at(bound, lo, hi, station, ff0, dgl, beta, ell,
                                              scale, levels)
                keep(reason, 2 if "does not fit" in reason else 3)
                if cert is not None:
                    return cert, ""
                if stop:
                    break
        return None, why

    def _at(self, bound, lo, hi, station, ff0, dg, beta, ell, scale, levels):
        """The station's set of level ``beta`` grown by ``scale``: ``(certificate, reason,
        stop)``, ``stop`` when a larger scale of this level cannot do better (the band it
        needs only grows with the set)."""
        law = hover_law(station, ff0, dg, self.input_box)
        e = (lo + self._verts * (hi - lo) - law.equilibrium) @ law.T.T
        if np.any(ell.value(e) > 4.0 * scale * scale):
            # far outside the set at the first feed-forward: its fixed point moves the trim
            # by a little, not this much (a filter only: the check below decides)
            return None, "the box does not fit the station's certified set", False
        ff = ff0
        for _ in range(3):
            law = hover_law(station, ff, dg, self.input_box)
            t, slo, shi = self.station_set(law, ell, scale)
            wlo, whi = self._band(bound, slo, shi)
            if not np.all(np.isfinite(wlo) & np.isfinite(whi)):
                return None, "the GP has no bound over the set's altitudes", True
            new = 0.5 * (wlo + whi)
            if np.allclose(new, ff, atol=1e-9):
                break
            ff = new
        law = hover_law(station, ff, dg, self.input_box)
        t, slo, shi = self.station_set(law, ell, scale)
        e = (lo + self._verts * (hi - lo) - law.equilibrium) @ t.T
        if not np.all(ell.value(e) <= scale * scale * (1.0 - 1e-9)):
            return None, "the box does not fit the station's certified set", False
        if not dg.g_lo <= law.big_g <= dg.g_hi:
            return None, (f"|G| = {law.big_g:.3g} m/s^2 leaves the certified "
                          f"[{dg.g_lo:g}, {dg.g_hi:g}]"), True
        need = band_need(law.trim, wlo, whi, ff)
        if need > beta:
            return None, (f"the band over the set needs {need:.3g} m/s^2 (certified up to "
                          f"{max(b for b, _, _ in levels):g})"), True
        why = self.clearance(slo, shi, "the station's set")
        if why:
            return None, why, True
        cert = ReturnCertificate(True, "", np.zeros(1), slo[None], shi[None],
                                 np.zeros((0, 6)), np.zeros((0, 6)), Box(slo, shi),
                                 controller=law)
        return cert, "", True

    def certify(self, bound, lo, hi) -> list[ReturnCertificate]:
        """Certificates of the boxes ``[lo, hi]`` (``(N, 6)``, ``theta`` in the wrapped
        chart): each box must lie in the certified set of the hover law at its centre."""
        lo = np.atleast_2d(np.asarray(lo, float))
        hi = np.atleast_2d(np.asarray(hi, float))
        out = []
        for i in range(len(lo)):
            if not (np.all(np.isfinite(lo[i])) and np.all(np.isfinite(hi[i]))):
                out.append(_failed(6, "the box is unbounded"))
                continue
            shift = 2 * np.pi * np.round(0.5 * (lo[i, 4] + hi[i, 4]) / (2 * np.pi))
            blo, bhi = lo[i].copy(), hi[i].copy()
            blo[4] -= shift
            bhi[4] -= shift
            cert, why = self._try(bound, blo, bhi)
            if cert is None:
                self._count(why)
                out.append(_failed(6, why))
                continue
            if shift:
                sh = np.zeros(6)
                sh[4] = shift
                fin = Box(cert.final.lo + sh, cert.final.hi + sh)
                cert = ReturnCertificate(True, "", cert.t, cert.lo + sh, cert.hi + sh,
                                         cert.enc_lo, cert.enc_hi, fin, controller=cert.controller)
            out.append(cert)
        return out

    def _count(self, why: str) -> None:
        from safemm.reasons import kind

        k = kind(why)
        self.reasons[k] = self.reasons.get(k, 0) + 1

    def advance(self, bound, x, station, goal: Box, *, held: bool = True
                ) -> tuple[ReturnCertificate | None, str]:
        """A station step (safe-set expansion, Berkenkamp et al. 2017): the certificate of
        the station nearest ``goal`` among ``station + r (cos a, sin a)`` (``r`` in
        ``step_radii``, eight directions ``a``) whose certified set holds the measured
        state ``x``, when it is nearer the goal than ``station`` is (or ``station`` itself
        when no certified set holds the vehicle, ``held`` False); else ``(None, reason)``.

        The vehicle is then held by that station's law, and stays in its set for all time
        (the set is robustly invariant under the band, :mod:`safemm.invariant`): a plan of
        no actions whose return set holds the present state, Algorithm 1's explore step
        with the certified law as its whole plan. The GP learns on the way, so the stations
        whose bands are certified move with it.
        """
        x = np.asarray(x, float)
        if x.shape != (6,) or not np.all(np.isfinite(x)):
            raise ValueError(f"advance needs a finite state of 6 components, got {x!r}")
        here = np.asarray(station, float)
        x = x.copy()
        x[4] = (x[4] + np.pi) % (2 * np.pi) - np.pi
        glo, ghi = goal.lo[[0, 2]], goal.hi[[0, 2]]

        def gap(p):
            return float(np.linalg.norm(np.maximum(np.maximum(glo - p, p - ghi), 0.0)))

        d0 = gap(here)
        cand = []
        for r in self.step_radii:
            for a in np.arange(8) * (np.pi / 4):
                p = here + r * np.array([np.cos(a), np.sin(a)])
                d = gap(p)
                if d < d0 - 1e-9:
                    cand.append((d, -p[1], tuple(p)))
        if not held:
            # no certified set holds the vehicle yet (a start off its trim): its own station
            cand.append((d0, 0.0, tuple(here)))
        if not cand:
            return None, "the station is in the goal box already"
        cand.sort()
        why = "no station nearer the goal holds the state"
        for _, _, p in cand:
            cert, reason = self._try(bound, x, x, p)
            if cert is not None:
                return cert, ""
            why = reason
        return None, f"no station nearer the goal holds the state (last: {why})"
