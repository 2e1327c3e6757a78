"""Certified invariant ellipsoids (:mod:`safemm.invariant`) and the quadrotor's hover law
(:mod:`safemm.hover`), against independent oracles: point evaluations of eq. (23) for the
simplified closed loop, and Monte Carlo closed-loop trajectories of the plant's own
sampling (1 ms hold, RK4 on a 0.25 ms grid) under bang-bang and random winds inside the
certified band."""

import numpy as np
import pytest

from safemm import Box
from safemm.hover import HoverDesign, NormalisedHover, certify_hover, hover_law
from safemm.interval import NUMPY_OPS
from safemm.invariant import InvariantEllipsoid, invariant_ellipsoid

U = Box(np.array([0.0, -2 * np.pi]), np.array([40.0, 2 * np.pi]))
DESIGN = HoverDesign(g_lo=4.5, g_hi=5.25)
BETA = 0.45


def test_simplified_hover_loop_is_eq_23_under_the_law():
    model = NormalisedHover(DESIGN)
    rng = np.random.default_rng(0)
    z = rng.uniform(-0.5, 0.5, size=(500, 6))
    w = np.stack([rng.uniform(-0.3, 0.3, 500), rng.uniform(-0.3, 0.3, 500),
                  rng.uniform(DESIGN.g_lo, DESIGN.g_hi, 500)], 1)
    simple = np.stack(model.closed_loop(list(z.T), list(w.T), NUMPY_OPS), 1)
    u = model.law(list(z.T), list(w.T), NUMPY_OPS)
    full = np.stack(model.open_loop(list(z.T), list(u), list(w.T), NUMPY_OPS), 1)
    assert np.max(np.abs(simple - full)) < 1e-9


def test_hover_law_in_the_states_is_the_normalised_law():
    """The station's law in ``(y, vy, z, vz, theta, omega)`` gives the same thrust and roll
    acceleration as the normalised law at ``zeta = T (x - x_e)``, and the trim holds."""
    law = hover_law((1.5, 4.0), (2.0, 3.0), DESIGN, U)
    xe = law.equilibrium
    rng = np.random.default_rng(1)
    x = xe + rng.uniform(-0.3, 0.3, size=(200, 6))
    u = np.stack(law.law(list(x.T), NUMPY_OPS), 1)
    inside = np.all((u >= U.lo) & (u <= U.hi), axis=1)
    assert inside.sum() > 100
    assert np.allclose(law.act(x)[inside], u[inside], rtol=0, atol=1e-12)
    zeta = (x - xe) @ law.T.T
    model = NormalisedHover(DESIGN)
    un = np.stack(model.law(list(zeta.T), [0.0, 0.0, law.big_g], NUMPY_OPS), 1)
    assert np.max(np.abs(u - un)) < 1e-9
    f = np.stack(law.closed_loop(list(xe[:, None]), [[2.0], [3.0]], NUMPY_OPS), 1)
    assert np.max(np.abs(f)) < 1e-12


@pytest.fixture(scope="module")
def ellipsoid():
    out = certify_hover(DESIGN, BETA, residual=[1e-4, 1e-4, 1e-4])
    assert isinstance(out, InvariantEllipsoid), out
    return out


def _simulate(law, value, x0, dw_fn, seconds, dt=1e-3, sub=4):
    """Eq. (23) under ``law`` sampled and held every ``dt``, RK4 on ``dt / sub``; returns
    the largest ``value(x - x_e)`` (at most 1 in the set) met at the sample times."""
    a_g = law.design.a_g
    wff = np.asarray(law.wind_ff)
    xe = law.equilibrium
    x = x0.copy()
    worst = np.zeros(len(x))
    h = dt / sub

    def f(x, u, w):
        return np.stack([x[:, 1], -u[:, 0] * np.sin(x[:, 4]) + w[:, 0], x[:, 3],
                         u[:, 0] * np.cos(x[:, 4]) - a_g + w[:, 1], x[:, 5], u[:, 1]], 1)

    for k in range(int(round(seconds / dt))):
        u = law.act(x)
        w = wff + dw_fn(k)
        for _ in range(sub):
            k1 = f(x, u, w)
            k2 = f(x + 0.5 * h * k1, u, w)
            k3 = f(x + 0.5 * h * k2, u, w)
            k4 = f(x + h * k3, u, w)
            x = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        worst = np.maximum(worst, value(x - xe))
    return worst


def _oracle(ell, design, wind_ff, n, seconds, *, scale=1.0, band=None, seed=7):
    """Closed-loop trajectories from states on the boundary of every block (half of them)
    and inside the station's set grown by ``scale``, under bang-bang winds (switching every
    0.1-0.5 s, three quarters of them) and random ones whose hover-frame components stay
    within ``band`` (default: the certified band), with the plant's 1 ms sample-and-hold.
    Returns the largest ``value / scale^2`` met (at most 1 inside the set)."""
    from safemm.hover import StationCertifier

    law = hover_law((0.0, 5.0), wind_ff, design, U)
    t, _, _ = StationCertifier.station_set(law, ell, scale)
    rng = np.random.default_rng(seed)
    zeta = np.zeros((n, 6))
    for b in ell.groups:
        b = list(b)
        L = np.linalg.cholesky(ell.X[np.ix_(b, b)])
        d = rng.normal(size=(n, len(b)))
        d /= np.linalg.norm(d, axis=1)[:, None]
        rad = np.where(np.arange(n) < n // 2, 1.0 - 1e-6, rng.uniform(0, 1, n) ** (1 / len(b)))
        zeta[:, b] = scale * (d * rad[:, None]) @ L.T
    x0 = law.equilibrium + zeta @ np.linalg.inv(t).T
    c, s = abs(np.cos(law.trim)), abs(np.sin(law.trim))
    beta = float(ell.w_hi[0]) if band is None else band
    amp = beta / (c + s) * (1 - 1e-6)  # |d_b|, |d_a| <= (c + s) |dw|_inf <= beta
    signs = rng.choice([-1.0, 1.0], size=(n, 60, 2))
    period = rng.integers(100, 500, size=n)
    noise = rng.uniform(-1, 1, size=(n, 2))
    bang = np.arange(n) < 3 * n // 4

    def dw(k):
        idx = np.minimum(k // period, 59)
        sw = signs[np.arange(n), idx]
        rnd = np.clip(noise + 0.3 * rng.uniform(-1, 1, size=(n, 2)), -1, 1)
        return amp * np.where(bang[:, None], sw, rnd)

    worst = _simulate(law, lambda e: ell.value(e @ t.T), x0, dw, seconds=seconds)
    return float(np.max(worst)) / scale ** 2


def test_monte_carlo_oracle_never_leaves_the_certified_set(ellipsoid):
    """2,000 trajectories for 2 s at a station with a tilted trim (``|G| = 4.9``, the
    range's low end, where the tilt per unit of lateral force is largest): none leaves."""
    worst = _oracle(ellipsoid, DESIGN, (1.0, 5.0), 2000, 2.0)
    assert worst <= 1.0 + 1e-7, f"left the set: V = {worst}"


def test_monte_carlo_oracle_never_leaves_a_set_of_the_faster_poles():
    """The faster pole set of ``safemm.hover.FINE`` on a range between two cuts (where
    :class:`~safemm.hover.StationCertifier` certifies again): 2,000 trajectories for 2 s,
    none leaves; its set is lower than the base design's at the same band."""
    import dataclasses

    from safemm.hover import FINE, StationCertifier

    poles, betas = FINE[0]
    fine = HoverDesign(poles=poles, g_lo=4.875, g_hi=5.625)
    beta = max(betas)
    ell = certify_hover(fine, beta, residual=[1e-4, 1e-4, 1e-4])
    assert isinstance(ell, InvariantEllipsoid), ell
    assert ell.u_lo[0] > 0.0 and np.all(np.abs([ell.u_lo[1], ell.u_hi[1]]) < 2 * np.pi)
    worst = _oracle(ell, fine, (1.6, 4.8), 2000, 2.0, seed=11)
    assert worst <= 1.0 + 1e-7, f"left the set: V = {worst}"
    base = dataclasses.replace(fine, poles=HoverDesign().poles)
    ell_base = certify_hover(base, beta, residual=[1e-4, 1e-4, 1e-4])
    heights = []
    for d, e in ((fine, ell), (base, ell_base)):
        _, lo, hi = StationCertifier.station_set(hover_law((0.0, 0.5), (1.6, 4.8), d, U), e)
        heights.append(hi[2] - lo[2])
    assert heights[0] < 0.7 * heights[1], heights


def test_monte_carlo_oracle_can_fail():
    """The same oracle under three times the certified band does see trajectories leave:
    it is not blind."""
    ell = certify_hover(DESIGN, BETA, residual=[1e-4, 1e-4, 1e-4])
    assert _oracle(ell, DESIGN, (1.0, 5.0), 200, 2.0, band=3 * BETA) > 1.0


@pytest.mark.slow
def test_monte_carlo_oracle_sweep_10000():
    """10,000 trajectories over |G| ranges, band levels and the grown sets certified: none
    leaves its set."""
    import dataclasses

    cases = [((4.5, 5.25), 0.45, (1.0, 5.0)), ((6.0, 7.0), 0.4, (3.0, 3.6)),
             ((9.0, 11.0), 0.55, (-4.0, -0.2)), ((5.25, 6.0), 0.3, (2.0, 4.5))]
    total = 0
    for (g_lo, g_hi), beta, ff in cases:
        d = dataclasses.replace(HoverDesign(), g_lo=g_lo, g_hi=g_hi)
        ell = certify_hover(d, beta, residual=[1e-4, 1e-4, 1e-4])
        assert isinstance(ell, InvariantEllipsoid), ell
        g = float(np.hypot(ff[0], 9.81 - ff[1]))
        assert g_lo <= g <= g_hi
        for scale in [1.0] + [s for s, _, _ in ell.grown][-1:]:
            worst = _oracle(ell, d, ff, 2500, 3.0, scale=scale, seed=int(100 * beta))
            total += 2500
            assert worst <= 1.0 + 1e-7, (g_lo, beta, scale, worst)
    assert total >= 10_000


def test_certificate_inputs_within_u_and_upright(ellipsoid):
    assert ellipsoid.u_lo[0] > 0.0
    assert ellipsoid.u_hi[0] < 40.0
    assert np.all(np.abs([ellipsoid.u_lo[1], ellipsoid.u_hi[1]]) < 2 * np.pi)
    assert ellipsoid.radius[4] / DESIGN.g_lo <= DESIGN.phi_max


class _Pendulum:
    """A damped pendulum under a PD law, disturbed by a torque: a second system shape."""

    equilibrium = np.zeros(2)
    w_nominal = np.zeros(1)

    def law(self, x, w, ops):
        return (x[0] * -4.0 + x[1] * -3.0,)

    def open_loop(self, x, u, w, ops):
        return [x[1], -(ops.sin(x[0]) * 9.81) + u[0] + w[0]]

    def closed_loop(self, x, w, ops):
        return self.open_loop(x, self.law(x, w, ops), w, ops)


def test_generic_ellipsoid_holds_for_a_pendulum_by_monte_carlo():
    ell = invariant_ellipsoid(_Pendulum(), [-0.5], [0.5], split=(0,), cells=8)
    assert isinstance(ell, InvariantEllipsoid), ell
    rng = np.random.default_rng(3)
    p = ell.P
    L = np.linalg.cholesky(ell.X)
    d = rng.normal(size=(2000, 2))
    x = (d / np.linalg.norm(d, axis=1)[:, None]) @ L.T * (1 - 1e-9)
    h = 1e-3
    sgn = rng.choice([-1.0, 1.0], size=2000)
    worst = 0.0
    for k in range(4000):
        if k % 300 == 0:
            sgn = rng.choice([-1.0, 1.0], size=2000)
        w = 0.5 * sgn
        u = -4.0 * x[:, 0] - 3.0 * x[:, 1]

        def f(y):
            return np.stack([y[:, 1], -9.81 * np.sin(y[:, 0]) + u + w], 1)

        k1 = f(x)
        k2 = f(x + 0.5 * h * k1)
        k3 = f(x + 0.5 * h * k2)
        k4 = f(x + h * k3)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        worst = max(worst, float(np.max(np.einsum("ni,ij,nj->n", x, p, x))))
    assert worst <= 1.0 + 1e-7


def test_refusals_name_the_reason():
    class Unstable(_Pendulum):
        def law(self, x, w, ops):
            return (x[0] * 20.0,)

    assert "not stable" in invariant_ellipsoid(Unstable(), [-0.1], [0.1])
    with pytest.raises(ValueError, match="contain the nominal"):
        invariant_ellipsoid(_Pendulum(), [0.1], [0.2])
    with pytest.raises(ValueError, match="shape"):
        invariant_ellipsoid(_Pendulum(), [-0.1, 0.0], [0.1, 0.0])
    with pytest.raises(ValueError, match="poles"):
        HoverDesign(poles=(1.0, 2.0))


@pytest.fixture(scope="module")
def stations():
    from safemm.hover import StationCertifier
    from safemm.systems import make_system

    unsafe = (Box(np.array([2.0, -np.inf, -np.inf, -np.inf, -np.inf, -np.inf]),
                  np.array([3.0, np.inf, 20.0, np.inf, np.inf, np.inf])),)
    return StationCertifier(make_system("quadrotor"), U, unsafe, None,
                            design=HoverDesign(), betas=(0.2, 0.3))


def test_every_g_lies_well_inside_a_certified_range_and_narrow_bands_get_the_faster_poles(
        stations):
    """The ranges of ``|G|`` overlap (the cuts' ranges and those from middle to middle):
    every ``|G|`` of the design but its ends lies at least 0.125 m/s^2 inside one (the
    range chosen), so a station at a cut keeps its set when its feed-forward moves ``|G|``
    a little. Each range has the base design's levels, then the faster poles', each
    rising in band."""
    from safemm.hover import FINE

    d = stations.design
    for g in np.linspace(d.g_lo + 0.125, d.g_hi - 0.125, 400):
        dg, levels = stations._levels_for(g)
        assert dg is not None and levels, g
        assert min(g - dg.g_lo, dg.g_hi - g) >= 0.125 - 1e-9, (g, dg)
    assert stations._levels_for(d.g_hi + 0.1) == (None, [])
    fine = tuple(float(p) for p in FINE[0][0])
    for lv in stations.levels:
        poles = [e[2].poles for e in lv]
        k = poles.index(fine)
        assert set(poles[:k]) == {d.poles} and set(poles[k:]) == {fine}
        for part in (lv[:k], lv[k:]):
            assert [b for b, _, _ in part] == sorted(b for b, _, _ in part)
        assert lv[k][0] == min(FINE[0][1])
    assert stations.certified_band == 0.3


def test_station_certificates_follow_the_band_and_the_obstacles(stations):
    """A hover box is certified where the band is narrow enough and its station's set is
    clear of the unsafe box; refused, with the reason, otherwise. The certificate holds the
    station's own law, and its set contains the box."""
    from safemm.reach import IntervalBound

    narrow = IntervalBound(np.array([0.9, 3.9]), np.array([1.1, 4.1]))
    wide = IntervalBound(np.array([0.0, 3.0]), np.array([2.0, 5.0]))
    box = np.array([-1.0, 0.0, 5.0, 0.0, 0.2, 0.0])
    d = np.array([0.02, 0.02, 0.02, 0.02, 0.01, 0.02])
    ok = stations.certify(narrow, (box - d)[None], (box + d)[None])[0]
    assert ok.certified, ok.reason
    law = ok.controller
    assert law.station == (-1.0, 5.0)
    assert np.allclose(law.wind_ff, [1.0, 4.0])
    assert np.all(ok.final.lo <= box - d) and np.all(box + d <= ok.final.hi)
    assert "needs" in stations.certify(wide, (box - d)[None], (box + d)[None])[0].reason
    near = box.copy()
    near[0] = 1.6
    hit = stations.certify(narrow, (near - d)[None], (near + d)[None])[0]
    assert not hit.certified and "unsafe" in hit.reason
    fast = box.copy()
    fast[1] = 3.0
    assert "does not fit" in stations.certify(narrow, (fast - d)[None], (fast + d)[None])[0].reason
    # theta one turn up is the same hover state: certified in the box's own chart
    turn = box.copy()
    turn[4] += 2 * np.pi
    c = stations.certify(narrow, (turn - d)[None], (turn + d)[None])[0]
    assert c.certified and c.final.lo[4] > np.pi
