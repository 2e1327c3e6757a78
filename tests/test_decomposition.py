"""Decomposition functions of the elementary operations (section IV-A, eq. (16)) against
brute force: dense sampling of ``sin`` / ``cos`` over intervals and enumeration of the
product over boxes."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from safemm.decomposition import cos_range, d_cos, d_linear, d_mul, d_sin, sin_range

N_INTERVALS = 12_000
N_SAMPLES = 2001  # sampling step = width / 2000
CHUNK = 1000
TWO_PI = 2.0 * np.pi


def _random_intervals(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``N_INTERVALS`` intervals ``[lo, hi]`` in [-20, 20] of widths 0 to 8, with some of
    exactly zero and some tiny widths."""
    rng = np.random.default_rng(seed)
    width = rng.uniform(0.0, 8.0, N_INTERVALS)
    width[:200] = 0.0
    width[200:400] = 10.0 ** rng.uniform(-9, -2, 200)
    lo = rng.uniform(-20.0, 20.0 - width)
    return lo, lo + width


def _dense_extremes(fn, lo: np.ndarray, hi: np.ndarray):
    """Min and max of ``fn`` on ``N_SAMPLES`` evenly spaced points of each interval
    (endpoints included exactly), and the sampling step."""
    s = np.linspace(0.0, 1.0, N_SAMPLES)
    mins, maxs = [], []
    for k in range(0, lo.size, CHUNK):
        lw, h = lo[k : k + CHUNK, None], hi[k : k + CHUNK, None]
        t = lw + (h - lw) * s
        t[:, 0], t[:, -1] = lw[:, 0], h[:, 0]
        v = fn(t)
        mins.append(v.min(axis=1))
        maxs.append(v.max(axis=1))
    return np.concatenate(mins), np.concatenate(maxs), (hi - lo) / (N_SAMPLES - 1)


# ---------------------------------------------------------------------------------------
# tight decompositions of sin and cos against dense sampling
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "d_fn, range_fn, fn, seed",
    [(d_sin, sin_range, np.sin, 11), (d_cos, cos_range, np.cos, 12)],
    ids=["sin", "cos"],
)
def test_trig_decomposition_sound_and_tight_against_dense_sampling(d_fn, range_fn, fn, seed):
    lo, hi = _random_intervals(seed)
    smin, smax, step = _dense_extremes(fn, lo, hi)
    lower = d_fn(lo, hi)  # first argument smaller: the minimum over [lo, hi]
    upper = d_fn(hi, lo)  # first argument larger: the maximum over [lo, hi]

    # zero violations: below (above) every sample of the function on the interval
    assert np.count_nonzero(lower > smin) == 0
    assert np.count_nonzero(upper < smax) == 0
    # tight: |fn''| <= 1, so the sampled extreme is within step^2 / 2 of the true one
    bound = 0.5 * step**2 + 1e-15
    assert np.max(smin - lower - bound) <= 0.0
    assert np.max(upper - smax - bound) <= 0.0
    # exact range function agrees with the decomposition
    mn, mx = range_fn(lo, hi)
    np.testing.assert_array_equal(mn, lower)
    np.testing.assert_array_equal(mx, upper)
    # never outside [-1, 1]
    assert np.all(lower >= -1.0) and np.all(upper <= 1.0)
    # the test exercised intervals with and without interior extremes
    interior_min = smin < np.minimum(fn(lo), fn(hi))
    assert 0.2 < np.mean(interior_min) < 0.8


@pytest.mark.parametrize("d_fn, fn", [(d_sin, np.sin), (d_cos, np.cos)], ids=["sin", "cos"])
def test_trig_decomposition_equals_function_on_the_diagonal(d_fn, fn):
    a = np.random.default_rng(13).uniform(-50.0, 50.0, 20_000)
    np.testing.assert_allclose(d_fn(a, a), fn(a), rtol=0, atol=1e-15)


@pytest.mark.parametrize(
    "d_fn, fn, phase, extreme",
    [
        (d_sin, np.sin, 0.5 * np.pi, 1.0),
        (d_sin, np.sin, -0.5 * np.pi, -1.0),
        (d_cos, np.cos, 0.0, 1.0),
        (d_cos, np.cos, np.pi, -1.0),
    ],
    ids=["sin-max", "sin-min", "cos-max", "cos-min"],
)
def test_trig_decomposition_exact_at_critical_points(d_fn, fn, phase, extreme):
    """An interval around ``phase + 2 pi k`` has the extreme exactly +-1; an interval
    strictly between two neighbouring critical points has its endpoint values exactly."""
    rng = np.random.default_rng(14)
    k = rng.integers(-3, 4, 500)
    c = phase + TWO_PI * k
    lo = c - rng.uniform(1e-6, 3.0, 500)
    hi = c + rng.uniform(1e-6, 3.0, 500)
    got = d_fn(hi, lo) if extreme > 0 else d_fn(lo, hi)
    np.testing.assert_array_equal(got, np.full(500, extreme))
    # strictly between the critical point c and the next critical point c + pi
    lo = c + rng.uniform(1e-6, 0.5, 500)
    hi = c + np.pi - rng.uniform(1e-6, 0.5, 500)
    mn = np.minimum(fn(lo), fn(hi))
    mx = np.maximum(fn(lo), fn(hi))
    np.testing.assert_array_equal(d_fn(lo, hi), mn)
    np.testing.assert_array_equal(d_fn(hi, lo), mx)


def test_trig_decomposition_full_period_and_wide_intervals():
    lo = np.array([-20.0, 0.0, 3.0, -7.5])
    hi = lo + np.array([TWO_PI, 8.0, 7.0, 6.5])
    for d_fn in (d_sin, d_cos):
        np.testing.assert_array_equal(d_fn(lo, hi), -np.ones(4))
        np.testing.assert_array_equal(d_fn(hi, lo), np.ones(4))


@settings(deadline=None, max_examples=300)
@given(
    st.floats(-20.0, 20.0),
    st.floats(-20.0, 20.0),
    st.floats(0.0, 4.0),
    st.sampled_from(["sin", "cos"]),
)
def test_trig_decomposition_monotone(a, ah, delta, which):
    """Non-decreasing in the first argument, non-increasing in the second, across the
    switch from minimum to maximum at ``a == ah``."""
    d_fn = d_sin if which == "sin" else d_cos
    base = float(d_fn(a, ah))
    assert float(d_fn(a + delta, ah)) >= base - 1e-12
    assert float(d_fn(a, ah + delta)) <= base + 1e-12


def test_trig_decomposition_broadcasts():
    a = np.linspace(-3.0, 3.0, 3)[:, None]
    ah = np.linspace(-4.0, 5.0, 4)
    for d_fn in (d_sin, d_cos):
        out = d_fn(a, ah)
        assert out.shape == (3, 4)
        for i, j in itertools.product(range(3), range(4)):
            assert out[i, j] == d_fn(float(a[i, 0]), float(ah[j]))
        assert np.ndim(d_fn(0.1, 0.2)) == 0
        assert d_fn(np.zeros((2, 1, 3)), np.ones((5, 1))).shape == (2, 5, 3)


# ---------------------------------------------------------------------------------------
# product decomposition d_{b1 b2} of eq. (16)
# ---------------------------------------------------------------------------------------

_VALUES = (-3.0, -1.0, 0.0, 1.0, 2.5)


def _sign(v: float) -> int:
    return int(np.sign(v))


def _brute_product_range(b1, b2, c1, c2, n=41):
    """Min and max of ``t1 * t2`` over a grid (corners included) of the box spanned by
    ``(b1, b2)`` and ``(c1, c2)``."""
    t1 = np.linspace(min(b1, c1), max(b1, c1), n)
    t2 = np.linspace(min(b2, c2), max(b2, c2), n)
    prod = t1[:, None] * t2[None, :]
    return prod.min(), prod.max()


def test_d_mul_all_sign_cases_both_orders_against_brute_force():
    seen = {"lower": set(), "upper": set()}
    n_unordered = 0
    for b1, b2, c1, c2 in itertools.product(_VALUES, repeat=4):
        lower = b1 <= c1 and b2 <= c2
        upper = c1 <= b1 and c2 <= b2
        if not (lower or upper):
            n_unordered += 1
            with pytest.raises(ValueError, match="ordered arguments"):
                d_mul((b1, b2), (c1, c2))
            continue
        mn, mx = _brute_product_range(b1, b2, c1, c2)
        got = float(d_mul((b1, b2), (c1, c2)))
        signs = tuple(_sign(v) for v in (b1, b2, c1, c2))
        if lower:  # b <= bh: the minimum over the box
            assert got == mn, (b1, b2, c1, c2)
            seen["lower"].add(signs)
        if upper:  # bh <= b: the maximum (both when b == bh, where min == max)
            assert got == mx, (b1, b2, c1, c2)
            seen["upper"].add(signs)
    # every ordered sign pattern (6 per factor, 36 per order) was exercised
    assert len(seen["lower"]) == 36 and len(seen["upper"]) == 36
    assert n_unordered > 0


def test_d_mul_random_boxes_against_sampled_products():
    rng = np.random.default_rng(15)
    n = 10_000
    lo = rng.uniform(-5.0, 5.0, (n, 2))
    hi = lo + rng.uniform(0.0, 6.0, (n, 2))
    hi[:500] = lo[:500]  # degenerate boxes
    lower = d_mul((lo[:, 0], lo[:, 1]), (hi[:, 0], hi[:, 1]))
    upper = d_mul((hi[:, 0], hi[:, 1]), (lo[:, 0], lo[:, 1]))
    s = rng.uniform(0.0, 1.0, (n, 64, 2))
    corners = np.array(list(itertools.product((0.0, 1.0), repeat=2)))
    s = np.concatenate([s, np.broadcast_to(corners, (n, 4, 2))], axis=1)
    pts = lo[:, None, :] + (hi - lo)[:, None, :] * s
    prod = pts[..., 0] * pts[..., 1]
    assert np.count_nonzero(lower[:, None] > prod) == 0
    assert np.count_nonzero(upper[:, None] < prod) == 0
    # a bilinear function attains its range at the corners, which are sampled
    np.testing.assert_allclose(lower, prod.min(axis=1), rtol=0, atol=1e-12)
    np.testing.assert_allclose(upper, prod.max(axis=1), rtol=0, atol=1e-12)
    # on the diagonal it is the product
    np.testing.assert_array_equal(d_mul((lo[:, 0], lo[:, 1]), (lo[:, 0], lo[:, 1])), lo.prod(1))


def test_d_mul_unordered_error_names_first_index():
    b = (np.array([0.0, 0.0, 0.0, 1.0]), np.array([0.0, 0.0, 2.0, 0.0]))
    bh = (np.array([1.0, 1.0, 1.0, 0.0]), np.array([1.0, 1.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match=r"first unordered pair at index \(2,\)"):
        d_mul(b, bh)
    with pytest.raises(ValueError, match=r"b <= bh or bh <= b"):
        d_mul((0.0, 1.0), (1.0, 0.0))


@settings(deadline=None, max_examples=300)
@given(
    st.lists(st.floats(-10.0, 10.0), min_size=2, max_size=2),
    st.lists(st.floats(0.0, 5.0), min_size=2, max_size=2),
    st.integers(0, 3),
    st.floats(0.0, 2.0),
)
def test_d_mul_monotone(lo, width, which, delta):
    """Non-decreasing in ``b``, non-increasing in ``bh`` (moves that keep the order)."""
    lo = np.array(lo)
    hi = lo + np.array(width)
    base_lower = float(d_mul(tuple(lo), tuple(hi)))
    base_upper = float(d_mul(tuple(hi), tuple(lo)))
    i = which % 2
    if which < 2:  # widen the box: the lower bound may only fall, the upper only rise
        lo2 = lo.copy()
        lo2[i] -= delta
        assert float(d_mul(tuple(lo2), tuple(hi))) <= base_lower + 1e-12
        assert float(d_mul(tuple(hi), tuple(lo2))) >= base_upper - 1e-12
    else:
        hi2 = hi.copy()
        hi2[i] += delta
        assert float(d_mul(tuple(lo), tuple(hi2))) <= base_lower + 1e-12
        assert float(d_mul(tuple(hi2), tuple(lo))) >= base_upper - 1e-12


def test_d_mul_broadcasts():
    rng = np.random.default_rng(16)
    b1 = rng.uniform(-2, 0, (3, 1))
    b2 = -1.0
    c1 = rng.uniform(0, 2, (1, 4))
    c2 = rng.uniform(0, 2, (3, 4))
    out = d_mul((b1, b2), (c1, c2))
    assert out.shape == (3, 4)
    for i, j in itertools.product(range(3), range(4)):
        mn, _ = _brute_product_range(b1[i, 0], b2, c1[0, j], c2[i, j], n=2)
        assert out[i, j] == mn
    assert np.ndim(d_mul((1.0, 2.0), (3.0, 4.0))) == 0


# ---------------------------------------------------------------------------------------
# linear decomposition with a known coefficient
# ---------------------------------------------------------------------------------------


def test_d_linear_against_interval_extremes():
    rng = np.random.default_rng(17)
    c = np.concatenate([rng.uniform(-3, 3, 3000), np.zeros(100), [-1e-300, 1e-300]])
    n = c.size
    lo = rng.uniform(-10, 10, n)
    hi = lo + rng.uniform(0, 5, n)
    t = lo[:, None] + (hi - lo)[:, None] * np.linspace(0.0, 1.0, 11)
    vals = c[:, None] * t
    np.testing.assert_allclose(d_linear(c, lo, hi), vals.min(axis=1), rtol=1e-15, atol=0)
    np.testing.assert_allclose(d_linear(c, hi, lo), vals.max(axis=1), rtol=1e-15, atol=0)
    assert np.all(d_linear(c, lo, hi) <= vals.min(axis=1))
    assert np.all(d_linear(c, hi, lo) >= vals.max(axis=1))
    np.testing.assert_array_equal(d_linear(c, lo, lo), c * lo)


def test_d_linear_broadcasts():
    c = np.array([-1.0, 2.0])
    out = d_linear(c, np.zeros((3, 1)), np.ones((3, 1)))
    assert out.shape == (3, 2)
    np.testing.assert_array_equal(out, np.tile([-1.0, 0.0], (3, 1)))
