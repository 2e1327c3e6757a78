"""Reachable tubes (eqs. (9)-(11)) against Monte Carlo trajectories of the true system."""

import numpy as np
import pytest

from safemm import Box
from safemm.reach import IntervalBound, inside, intersects_any, reach_tube
from safemm.systems import KinematicBicycle, PlanarQuadrotor
from safemm.tables import TabulatedBound
from tests._mc import TOL, SineBand, simulate, start_points, tube_violation

QUAD = PlanarQuadrotor()
CAR = KinematicBicycle()

CASES = {
    # system, initial box, h, substeps, D, input scale, band
    "quad": (
        QUAD,
        Box([-3.05, -0.1, -0.3, -0.1, -0.02, -0.05], [-2.95, 0.1, -0.2, 0.1, 0.02, 0.05]),
        0.2,
        8,
        3,
        0.5,
        SineBand([1.5, 2.0], [0.3, 1.1], 0.4, (2,)),
    ),
    "car": (
        CAR,
        Box([-1.55, -0.05, -0.02, 0.0], [-1.45, 0.05, 0.02, 1.0]),
        0.05,
        7,
        3,
        0.3,
        SineBand([0.15], [0.0], 0.05, (0, 1)),
    ),
}


def _sequences(system, D, scale, count, rng):
    ub = system.input_box
    c = ub.center
    return c + scale * (rng.uniform(ub.lo, ub.hi, size=(count, D, system.m)) - c)


def _disturbances(band, system, h, D, rng):
    """Disturbance laws inside the band: both extremes, random bang-bang, smooth random."""
    gi = list(system.gp_inputs)
    T = D * h
    laws = []
    for sgn in (-1.0, 1.0):
        laws.append((lambda t, x, s=sgn: band.centre(x[gi]) + s * band.delta, ()))
    switches = np.sort(rng.uniform(0, T, size=6))
    signs = rng.choice([-1.0, 1.0], size=(7, band.amp.size))

    def bang(t, x):
        k = np.searchsorted(switches, t)
        return band.centre(x[gi]) + signs[k] * band.delta

    laws.append((bang, tuple(switches)))
    freq = rng.uniform(2, 12, size=band.amp.size)
    ph = rng.uniform(0, 2 * np.pi, size=band.amp.size)
    laws.append((lambda t, x: band.centre(x[gi]) + band.delta * np.sin(freq * t + ph), ()))
    return laws


@pytest.mark.parametrize("name", sorted(CASES))
def test_certified_tube_contains_monte_carlo_trajectories(name):
    system, box0, h, S, D, scale, band = CASES[name]
    rng = np.random.default_rng(7)
    seqs = _sequences(system, D, scale, 2, rng)
    tube = reach_tube(system, band, box0, seqs, h, S, "certified", backend="numpy")
    rk4 = reach_tube(system, band, box0, seqs, h, S, "rk4")
    assert tube.certified.all()
    worst, worst_rk4, checked = -np.inf, -np.inf, 0
    starts = start_points(box0, 6, rng)
    for i, seq in enumerate(seqs):
        laws = _disturbances(band, system, h, D, rng)
        for x0 in starts:
            wfun, sw = laws[checked % len(laws)]
            ts, xs = simulate(system, x0, seq, h, wfun, sw)
            worst = max(worst, tube_violation(tube, ts, xs, i))
            worst_rk4 = max(worst_rk4, tube_violation(rk4, ts, xs, i))
            checked += 1
    print(f"\n{name}: {checked} trajectories, worst certified violation {worst:.3g}, "
          f"worst rk4 violation {worst_rk4:.3g}")
    assert worst <= TOL


@pytest.mark.parametrize("name", sorted(CASES))
def test_tube_contains_worst_case_bang_bang_at_box_bounds(name):
    """Disturbance switching between the extremes of the bound over the current box."""
    system, box0, h, S, D, scale, band = CASES[name]
    rng = np.random.default_rng(3)
    seq = _sequences(system, D, scale, 1, rng)
    tube = reach_tube(system, band, box0, seq, h, S, "certified", backend="numpy")
    gi = list(system.gp_inputs)
    T = D * h
    sw = np.sort(rng.uniform(0, T, size=10))
    pick = rng.integers(0, 2, size=11)

    def w(t, x):
        k = np.searchsorted(sw, t)
        lo, hi = band.box_bounds(x[gi], x[gi])
        return np.where(pick[k], hi, lo)

    worst = -np.inf
    for x0 in start_points(box0, 4, rng):
        ts, xs = simulate(system, x0, seq[0], h, w, tuple(sw))
        worst = max(worst, tube_violation(tube, ts, xs, 0))
    assert worst <= TOL


@pytest.mark.parametrize("name", sorted(CASES))
def test_compiled_backend_matches_numpy(name):
    system, box0, h, S, D, scale, band = CASES[name]
    q = len(system.gp_inputs)
    dom = Box([-4.0] * q, [8.0] * q)
    table = TabulatedBound.from_bound(band, dom, 48)
    rng = np.random.default_rng(11)
    seqs = _sequences(system, D, 1.0, 64, rng)
    a = reach_tube(system, table, box0, seqs, h, S, backend="numpy")
    b = reach_tube(system, table, box0, seqs, h, S, backend="compiled")
    np.testing.assert_array_equal(a.certified, b.certified)
    ok = a.certified
    np.testing.assert_allclose(a.lo[ok], b.lo[ok], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(a.hi[ok], b.hi[ok], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(a.enc_lo[ok], b.enc_lo[ok], rtol=1e-12, atol=1e-12)
    assert np.all(np.isinf(b.lo[~ok][:, -1]))


def test_table_bound_is_sound_and_close():
    band = SineBand([1.5, 2.0], [0.3, 1.1], 0.4, (2,))
    table = TabulatedBound.from_bound(band, Box([-3.0], [13.0]), 400)
    rng = np.random.default_rng(5)
    lo = rng.uniform(-4, 14, size=(4000, 1))
    hi = lo + rng.exponential(1.0, size=(4000, 1))
    tl, th = table.box_bounds(lo, hi)
    el, eh = band.box_bounds(lo, hi)
    assert np.all(tl <= el + 1e-12) and np.all(th >= eh - 1e-12)
    inside_dom = ((lo >= -3) & (hi <= 13))[:, 0]
    assert np.max(el[inside_dom] - tl[inside_dom]) < 0.1


def test_wider_band_gives_wider_tube():
    system, box0, h, S, D, scale, _ = CASES["quad"]
    seq = _sequences(system, D, scale, 1, np.random.default_rng(0))
    narrow = reach_tube(system, IntervalBound([0.0, 0.0], [0.1, 0.1]), box0, seq, h, S)
    wide = reach_tube(system, IntervalBound([-1.0, -1.0], [1.0, 1.0]), box0, seq, h, S)
    assert np.all(wide.lo[0, -1] <= narrow.lo[0, -1]) and np.all(wide.hi[0, -1] >= narrow.hi[0, -1])
    assert np.sum(wide.hi[0, -1] - wide.lo[0, -1]) > np.sum(narrow.hi[0, -1] - narrow.lo[0, -1])


def test_shapes_and_step_nodes():
    system, box0, h, S, D, scale, band = CASES["car"]
    seqs = _sequences(system, D, scale, 5, np.random.default_rng(0))
    tube = reach_tube(system, band, box0, seqs, h, S)
    K = D * S
    assert tube.lo.shape == (5, K + 1, 4) and tube.enc_lo.shape == (5, K, 4)
    assert tube.step_lo.shape == (5, D + 1, 4)
    np.testing.assert_allclose(tube.t[-1], D * h)
    np.testing.assert_array_equal(tube.lo[:, 0], np.broadcast_to(box0.lo, (5, 4)))
    # every node box lies in the enclosures on both sides
    assert np.all(inside(tube.lo[:, 1:], tube.hi[:, 1:], Box(np.full(4, -np.inf), np.full(4, np.inf))))
    assert np.all(tube.enc_lo <= tube.lo[:, 1:] + 1e-15) and np.all(tube.enc_hi >= tube.hi[:, 1:] - 1e-15)
    one = tube.select(2)
    assert one.lo.shape == (1, K + 1, 4)


def test_observation_1_helpers():
    u = (Box([0.0, 0.0], [1.0, 1.0]),)
    lo = np.array([[1.0, 1.0], [1.01, 0.0], [-1.0, -1.0]])
    hi = np.array([[2.0, 2.0], [2.0, 1.0], [-0.5, 3.0]])
    np.testing.assert_array_equal(intersects_any(lo, hi, u), [True, False, False])
    np.testing.assert_array_equal(inside(lo, hi, Box([-1.0, -1.0], [2.0, 3.0])), [True, True, True])


def test_uncertified_sequences_are_flagged_not_trusted():
    system, box0, h, S, D, scale, _ = CASES["quad"]
    seq = _sequences(system, D, scale, 1, np.random.default_rng(0))
    huge = IntervalBound([-1e6, -1e6], [1e6, 1e6])
    tube = reach_tube(system, huge, box0, seq, 2.0, 1, max_iter=1)
    assert not tube.certified[0]
    assert np.all(np.isinf(tube.hi[0, -1]))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(method="euler"), "unknown method"),
        (dict(inputs=np.zeros((3, 3))), "shape"),
        (dict(inputs=np.full((2, 2), np.nan)), "NaN"),
        (dict(inputs=np.array([[100.0, 0.0]])), "u1=100 .*outside U"),
        (dict(h=-0.1), "h must be positive"),
        (dict(substeps=0), "substeps"),
        (dict(box0=Box([0.0], [1.0])), "components"),
        (dict(residual=[-1.0] * 6), "non-negative"),
        (dict(backend="gpu"), "unknown backend"),
    ],
)
def test_bad_input(kwargs, match):
    args = dict(
        system=QUAD,
        bound=IntervalBound([0.0, 0.0], [0.1, 0.1]),
        box0=Box.point(np.zeros(6)),
        inputs=np.zeros((2, 2)),
        h=0.2,
        substeps=2,
    )
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        reach_tube(**args)


def _gp_band_case():
    from safemm.gp import GPLearner
    from safemm.plants import ReferenceWind

    gp = GPLearner(sigma_f=5.0, length_scale=2.0, sigma_n=0.1, beta=3.0,
                   domain_lo=[-3.0], domain_hi=[13.0])
    z = np.array([[-2.0], [-1.0], [0.0], [1.5]])
    gp.fit(z, ReferenceWind()(z))
    return gp


@pytest.mark.parametrize("backend", ["numpy", "compiled"])
def test_tube_contains_trajectories_driven_by_the_gp_band(backend):
    """The quadrotor with the wind anywhere in the GP's band ``mean +- beta sd`` at the
    current altitude (extremes and bang-bang between them): the certified tube on the
    GP's certified bound (through its cell tables) contains every trajectory."""
    gp = _gp_band_case()
    table = TabulatedBound.from_bound(gp, Box([-3.0], [13.0]), 2000)
    system = QUAD
    box0 = Box([-3.02, -0.05, -0.27, -0.05, -0.01, -0.02], [-2.98, 0.05, -0.23, 0.05, 0.01, 0.02])
    rng = np.random.default_rng(21)
    seqs = _sequences(system, 4, 0.5, 2, rng) + np.array([6.0, 0.0])
    seqs = np.clip(seqs, system.input_box.lo, system.input_box.hi)
    tube = reach_tube(system, table, box0, seqs, 0.2, 8, backend=backend)
    assert tube.certified.all()
    worst = -np.inf
    for i in range(len(seqs)):
        sw = np.sort(rng.uniform(0, 0.8, size=8))
        pick = rng.integers(0, 2, size=(9, 2))
        laws = [
            (lambda t, x: gp.band(x[2:3])[0], ()),
            (lambda t, x: gp.band(x[2:3])[1], ()),
            (lambda t, x: np.where(pick[np.searchsorted(sw, t)], *gp.band(x[2:3])[::-1]), tuple(sw)),
        ]
        for j, x0 in enumerate(start_points(box0, 3, rng)[::4]):
            wfun, s = laws[j % 3]
            ts, xs = simulate(system, x0, seqs[i], 0.2, lambda t, x, f=wfun: np.ravel(f(t, x)), s)
            worst = max(worst, tube_violation(tube, ts, xs, i))
    print(f"\nGP band ({backend}): worst violation {worst:.3g}")
    assert worst <= TOL
