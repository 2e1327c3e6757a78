"""Climbs (:mod:`safemm.climb`): the hover law tracking a reference that accelerates,
brakes and holds, each leg's set certified. The oracle is Monte Carlo: closed-loop
trajectories of eq. (23) under the tracking law, sampled and held every 1 ms (RK4 on
0.25 ms), from states inside the first leg's set, under bang-bang and random winds inside
the band, through every leg and its jumps: none may leave the set of the leg in force."""

import sys
from pathlib import Path

import numpy as np
import pytest

from safemm import Box
from safemm.climb import ClimbDesign, TrackingLaw, climb, set_inside
from safemm.hover import HoverDesign, StationCertifier
from safemm.reach import IntervalBound
from safemm.systems import make_system

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _mc import rk4_held

U = Box(np.array([0.0, -2 * np.pi]), np.array([40.0, 2 * np.pi]))
WIND = np.array([1.0, 2.0])  # m/s^2, the band's centre
H = 0.2
GOAL = Box(np.array([-5.0, -8.0, 9.0, -8.0, -np.pi, -np.pi]),
           np.array([5.0, 8.0, 11.0, 8.0, np.pi, np.pi]))


@pytest.fixture(scope="module")
def sc():
    return StationCertifier(make_system("quadrotor"), U, (), None, design=HoverDesign(),
                            betas=(0.2, 0.3), climb=ClimbDesign())


def _band(b):
    return IntervalBound(WIND - b, WIND + b)


def _sample(law: TrackingLaw, n, rng):
    """States inside the first leg's set at ``t = 0``: half on its blocks' boundaries."""
    leg = law.legs[0]
    ell = leg.ell
    zeta = np.zeros((n, 6))
    for b in ell.groups:
        b = list(b)
        chol = np.linalg.cholesky(ell.X[np.ix_(b, b)])
        d = rng.normal(size=(n, len(b)))
        d /= np.linalg.norm(d, axis=1)[:, None]
        rad = np.where(np.arange(n) < n // 2, 1.0 - 1e-6, rng.uniform(0, 1, n) ** (1 / len(b)))
        zeta[:, b] = leg.scale * (d * rad[:, None]) @ chol.T
    x = leg.law.equilibrium + zeta @ np.linalg.inv(leg.law.T).T
    x[:, [0, 2]] += leg.p0
    x[:, [1, 3]] += leg.v0
    return x


def _oracle(law: TrackingLaw, amp, n, hold_s=1.0, seed=3, dt=1e-3, sub=4):
    """The largest ``value / scale^2`` of the leg in force met at the 1 ms samples (at
    most 1 inside), over the legs and ``hold_s`` of the final hold, with winds
    ``WIND + dw``, ``|dw_i| <= amp``."""
    rng = np.random.default_rng(seed)
    x = _sample(law, n, rng)
    a_g = law.design.a_g
    signs = rng.choice([-1.0, 1.0], size=(n, 80, 2))
    period = rng.integers(50, 400, size=n)
    bang = np.arange(n) < 3 * n // 4
    h = dt / sub

    def f(x, u, w):
        return np.stack([x[:, 1], -u[:, 0] * np.sin(x[:, 4]) + w[:, 0], x[:, 3],
                         u[:, 0] * np.cos(x[:, 4]) - a_g + w[:, 1], x[:, 5], u[:, 1]], 1)

    steps = int(round((law.legs[-1].t0 + hold_s) / dt))
    worst = 0.0
    for k in range(steps):
        t = k * dt
        u = law.act_at(x, t)
        sw = signs[np.arange(n), np.minimum(k // period, 79)]
        rnd = rng.uniform(-1, 1, size=(n, 2))
        w = WIND + amp * np.where(bang[:, None], sw, rnd)
        x = rk4_held(f, x, u, w, h, sub)
        leg = law.leg_at(t + dt)
        worst = max(worst, float(np.max(leg.value(x, t + dt))) / leg.scale ** 2)
    return worst


def _hover_state(sc, z=5.0):
    law = sc.designs[0]
    trim = np.arctan2(WIND[0], law.a_g - WIND[1])
    return np.array([0.0, 0.0, z, 0.0, trim, 0.0])


def test_a_climb_from_rest_accelerates_towards_the_goal_brakes_and_holds(sc):
    x = _hover_state(sc)
    cert, why = climb(sc, _band(0.05), x, x[[0, 2]], np.zeros(2), GOAL, H)
    assert cert is not None and cert.certified, why
    law = cert.controller
    assert isinstance(law, TrackingLaw)
    assert [leg.t1 for leg in law.legs][-1] == np.inf and len(law.legs) == 3
    assert law.legs[0].a[1] > 0  # upwards, to the goal
    assert np.allclose(law.reference(law.legs[-1].t0)[1], 0.0, atol=1e-9)  # stopped
    # each leg's set holds the one before where they meet
    for a, b in zip(law.legs, law.legs[1:]):
        assert set_inside(a, b, b.t0)
        # legs end on the plant's samples
        assert abs(b.t0 / law.sample_dt - round(b.t0 / law.sample_dt)) < 1e-6
    # the boxes hold the sets: at the step's end the reference is inside the box
    lo, hi = cert.box_at(H)
    p, v = law.reference(H)
    assert lo[2] < p[1] < hi[2] and lo[3] < v[1] < hi[3]


def test_monte_carlo_oracle_never_leaves_a_climb(sc):
    """2,100 trajectories through climbs, under winds inside the band: none leaves the set
    in force. Two climbs whose legs each feed their acceleration forward (the band's need,
    0.199 m/s^2, is at the certified level's 0.2, so nothing is left to carry), from rest
    and from a reference already moving up at 0.3 m/s, with grown sets where the trim
    jumps; and one whose legs share one trim and carry the reference's acceleration as a
    disturbance (a narrow band)."""
    x = _hover_state(sc)
    # accelerations small enough to carry
    gentle = StationCertifier(make_system("quadrotor"), U, (), None, design=HoverDesign(),
                              betas=(0.2, 0.3), climb=ClimbDesign(accels=(0.1,), brakes=(0.1,)))
    for c, b, v0, shared in ((sc, 0.18, np.zeros(2), False),
                             (sc, 0.18, np.array([0.0, 0.3]), False),
                             (gentle, 0.05, np.zeros(2), True)):
        xs = x.copy()
        xs[[1, 3]] = v0
        cert, why = climb(c, _band(b), xs, xs[[0, 2]], v0, GOAL, H)
        assert cert is not None, why
        law = cert.controller
        assert (len({id(leg.law) for leg in law.legs}) == 1) == shared
        assert law.legs[0].a[1] > 0
        worst = _oracle(law, b, 700)
        assert worst <= 1.0 + 1e-7, f"left the set: V = {worst}"


def test_monte_carlo_oracle_of_a_climb_can_fail(sc):
    """Under twice the band the same oracle sees trajectories leave: it is not blind."""
    x = _hover_state(sc)
    cert, why = climb(sc, _band(0.18), x, x[[0, 2]], np.zeros(2), GOAL, H)
    assert cert is not None, why
    assert _oracle(cert.controller, 0.36, 200) > 1.0


def test_the_clocked_policy_is_the_law_at_the_sample_times(sc):
    x = _hover_state(sc)
    cert, _ = climb(sc, _band(0.05), x, x[[0, 2]], np.zeros(2), GOAL, H)
    law = cert.controller
    pol = law.clocked(0.1)
    for k in range(5):
        t = 0.1 + k * law.sample_dt
        assert np.allclose(pol(x), law.act_at(x[None], t)[0])
    assert np.allclose(law.at(0.3)(x), law.act_at(x[None], 0.3)[0])


def test_a_climb_is_refused_with_a_reason(sc):
    x = _hover_state(sc)
    cert, why = climb(sc, _band(2.0), x, x[[0, 2]], np.zeros(2), GOAL, H)
    assert cert is None and "no climb is certified" in why and "band" in why
    wall = Box(np.array([-np.inf, -np.inf, 5.3, -np.inf, -np.inf, -np.inf]),
               np.array([np.inf, np.inf, 6.0, np.inf, np.inf, np.inf]))
    walled = StationCertifier(make_system("quadrotor"), U, (wall,), None, design=HoverDesign(),
                              betas=(0.2, 0.3), climb=ClimbDesign())
    cert, why = climb(walled, _band(0.05), x, x[[0, 2]], np.zeros(2), GOAL, H)
    # below a ceiling the climb may hold or creep, but no leg's set meets the wall
    if cert is not None:
        for leg in cert.controller.legs:
            lo, hi = leg.box(leg.t0, leg.t1 if np.isfinite(leg.t1) else leg.t0)
            assert hi[2] < 5.3
    off = StationCertifier(make_system("quadrotor"), U, (), None, design=HoverDesign(),
                           betas=(0.2,))
    assert climb(off, _band(0.05), x, x[[0, 2]], np.zeros(2), GOAL, H) == (None, "climbing is off")
    with pytest.raises(ValueError, match="finite state"):
        climb(sc, _band(0.05), np.full(6, np.nan), x[[0, 2]], np.zeros(2), GOAL, H)
    cert, why = climb(sc, _band(0.05), x, x[[0, 2]], np.zeros(2), GOAL, 0.2005)
    assert cert is None and "whole number" in why
    with pytest.raises(ValueError, match="accels"):
        ClimbDesign(accels=())


def test_band_queries_are_rounded_outward(sc):
    """The shared band queries of a climb hold the band over the exact box."""
    from safemm.climb import _Bands

    class Sloped:
        """A band that widens with the box (so rounding inwards would show)."""

        def box_bounds(self, lo, hi):
            return WIND - 0.1 - (hi - lo), WIND + 0.1 + (hi - lo) + 0.01 * hi

    bands = _Bands(sc, Sloped())
    rng = np.random.default_rng(0)
    for _ in range(200):
        z = rng.uniform(-3, 3)
        lo = np.zeros(6)
        hi = np.zeros(6)
        lo[2], hi[2] = z, z + rng.uniform(0, 0.5)
        wlo, whi = bands(lo, hi)
        elo, ehi = Sloped().box_bounds(lo[[2]][None], hi[[2]][None])
        assert np.all(wlo <= elo[0]) and np.all(ehi[0] <= whi)


def test_climbs_are_ranked_around_the_unsafe_boxes():
    """Under a pillar the distance to the goal goes round it: a point beside the pillar
    is nearer than one right under it at the same height."""
    from safemm.climb import _navigation

    pillar = Box(np.array([-1.0, -np.inf, 4.0, -np.inf, -np.inf, -np.inf]),
                 np.array([1.0, np.inf, 7.0, np.inf, np.inf, np.inf]))
    region = Box(np.array([-5.0, -30, -3.0, -30, -7, -7]), np.array([5.0, 30, 13.0, 30, 7, 7]))
    walled = StationCertifier(make_system("quadrotor"), U, (pillar,), region,
                              design=HoverDesign(), betas=(0.2,), climb=ClimbDesign())
    nav = _navigation(walled, GOAL)
    assert nav(np.array([0.0, 3.5])) > nav(np.array([3.0, 3.5])) + 0.5  # 6.47 against 5.5
    assert nav(np.array([0.0, 9.5])) == 0.0
    assert nav(np.array([0.0, 0.0])) > nav(np.array([0.0, 8.0]))
