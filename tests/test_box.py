"""Tests of :class:`safemm.box.Box` and :func:`safemm.box.as_vector` (paper section II,
Observation 1, eq. (19))."""

from __future__ import annotations

import dataclasses
import itertools
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from safemm.box import Box, as_vector

INF = np.inf


# ---------------------------------------------------------------------------------------
# construction and validation
# ---------------------------------------------------------------------------------------


def test_as_vector_scalar_becomes_length_one():
    a = as_vector(3.5, "s")
    assert a.shape == (1,) and a[0] == 3.5


def test_as_vector_copies_its_input():
    src = np.array([1.0, 2.0])
    a = as_vector(src, "v")
    a[0] = 9.0
    assert src[0] == 1.0


def test_as_vector_rejects_matrix():
    with pytest.raises(ValueError, match=r"m must be a 1-D vector, got shape \(2, 2\)"):
        as_vector(np.zeros((2, 2)), "m")


def test_as_vector_rejects_wrong_size():
    with pytest.raises(ValueError, match=r"v must have 3 components, got 2"):
        as_vector([1.0, 2.0], "v", 3)


def test_as_vector_names_nan_components():
    with pytest.raises(ValueError, match=r"v has NaN in component\(s\) \[0, 2\]"):
        as_vector([np.nan, 1.0, np.nan], "v")


def test_as_vector_accepts_infinity():
    a = as_vector([-INF, 0.0, INF], "v", 3)
    assert a.tolist() == [-INF, 0.0, INF]


def test_box_shapes_must_match():
    with pytest.raises(ValueError, match=r"same shape.*\(2,\).*\(3,\)"):
        Box([0.0, 0.0], [1.0, 1.0, 1.0])


def test_box_inverted_names_components_and_values():
    with pytest.raises(ValueError) as info:
        Box([0.0, 2.0, 1.0, -1.0], [1.0, 1.0, 0.5, 1.0])
    msg = str(info.value)
    assert "[1, 2]" in msg
    assert "[1]: lo=2 > hi=1" in msg
    assert "[2]: lo=1 > hi=0.5" in msg
    assert "[0]" not in msg and "[3]:" not in msg


@pytest.mark.parametrize("where", ["lo", "hi"])
def test_box_nan_names_component(where):
    good = [0.0, 0.0, 0.0]
    bad = [0.0, 0.0, np.nan]
    lo, hi = (bad, [1.0, 1.0, 1.0]) if where == "lo" else (good, bad)
    with pytest.raises(ValueError, match=rf"Box {where} has NaN in component\(s\) \[2\]"):
        Box(lo, hi)


def test_box_rejects_non_vector():
    with pytest.raises(ValueError, match="1-D"):
        Box(np.zeros((2, 2)), np.ones((2, 2)))


def test_box_copies_inputs():
    lo = np.array([0.0, 1.0])
    hi = np.array([2.0, 3.0])
    b = Box(lo, hi)
    lo[0] = -5.0
    hi[1] = 10.0
    assert b.lo.tolist() == [0.0, 1.0] and b.hi.tolist() == [2.0, 3.0]


def test_degenerate_box_allowed():
    b = Box([1.0, 2.0], [1.0, 2.0])
    assert b.width.tolist() == [0.0, 0.0]
    assert b == Box.point([1.0, 2.0])


def test_point_box():
    b = Box.point([1.0, -2.0, 3.0])
    assert b.lo.tolist() == [1.0, -2.0, 3.0] and b.hi.tolist() == [1.0, -2.0, 3.0]
    with pytest.raises(ValueError, match="NaN"):
        Box.point([np.nan])


# ---------------------------------------------------------------------------------------
# width and centre
# ---------------------------------------------------------------------------------------


def test_width_center_and_dim_against_componentwise_arithmetic():
    rng = np.random.default_rng(1)
    for _ in range(200):
        n = int(rng.integers(1, 7))
        lo = rng.uniform(-10, 10, n)
        hi = lo + rng.uniform(0, 5, n)
        b = Box(lo, hi)
        assert b.dim == n
        for i in range(n):
            assert b.width[i] == hi[i] - lo[i]
            assert b.center[i] == 0.5 * (lo[i] + hi[i])
            assert b.lo[i] <= b.center[i] <= b.hi[i]


def test_infinite_components():
    b = Box([-INF, -INF, 0.0, 1.0], [INF, 2.0, INF, 3.0])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        width = b.width
        center = b.center
    assert width.tolist() == [INF, INF, INF, 2.0]
    # a free component [-inf, inf] has centre 0; half-infinite ones are centred at infinity
    assert center.tolist() == [0.0, -INF, INF, 2.0]
    assert b.contains([1e300, -1e300, 5.0, 2.0])
    assert not b.contains([0.0, 3.0, 5.0, 2.0])


# ---------------------------------------------------------------------------------------
# contains
# ---------------------------------------------------------------------------------------


def test_contains_point_against_componentwise_check():
    rng = np.random.default_rng(2)
    b = Box([-1.0, 0.0, 2.0], [1.0, 0.5, 2.0])
    pts = rng.uniform(-1.5, 2.5, size=(3000, 3))
    # put a third of the points on faces of the box so closedness is exercised
    pts[::3, 2] = 2.0
    pts[1::3, 0] = rng.choice([-1.0, 1.0], size=pts[1::3].shape[0])
    for p in pts:
        expected = all(b.lo[i] <= p[i] <= b.hi[i] for i in range(3))
        assert b.contains(p) == expected


def test_contains_corners_and_center():
    b = Box([-1.0, 0.0], [1.0, 3.0])
    for corner in itertools.product(*zip(b.lo, b.hi)):
        assert b.contains(corner)
    assert b.contains(b.center)
    assert not b.contains([1.0 + 1e-12, 0.0])


def test_contains_box():
    outer = Box([0.0, 0.0], [4.0, 4.0])
    assert outer.contains(Box([1.0, 1.0], [2.0, 2.0]))
    assert outer.contains(outer)
    assert outer.contains(Box([0.0, 4.0], [0.0, 4.0]))
    assert not outer.contains(Box([1.0, 1.0], [5.0, 2.0]))
    assert not outer.contains(Box([-1.0, 1.0], [2.0, 2.0]))
    assert not Box([1.0, 1.0], [2.0, 2.0]).contains(outer)


def test_contains_box_against_corner_points():
    """A box lies in another iff every corner does (boxes are convex hulls of corners)."""
    rng = np.random.default_rng(3)
    for _ in range(500):
        lo1 = rng.integers(-3, 3, 3).astype(float)
        b1 = Box(lo1, lo1 + rng.integers(0, 4, 3))
        lo2 = rng.integers(-3, 3, 3).astype(float)
        b2 = Box(lo2, lo2 + rng.integers(0, 4, 3))
        corners = itertools.product(*zip(b2.lo, b2.hi))
        assert b1.contains(b2) == all(b1.contains(c) for c in corners)


def test_contains_dimension_mismatch():
    b = Box([0.0, 0.0], [1.0, 1.0])
    with pytest.raises(ValueError, match="point has 3 components, the box has 2"):
        b.contains([0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="box has 1 components, the box has 2"):
        b.contains(Box([0.0], [1.0]))
    with pytest.raises(ValueError, match="NaN"):
        b.contains([np.nan, 0.0])


# ---------------------------------------------------------------------------------------
# intersects: Observation 1, eq. (19)
# ---------------------------------------------------------------------------------------


def _random_integer_box(rng, n):
    lo = rng.integers(-3, 3, n).astype(float)
    return Box(lo, lo + rng.integers(0, 5, n))


def test_intersects_against_lattice_enumeration():
    """Brute force: boxes with integer corners meet iff a common integer point exists
    (the corner ``max(lo1, lo2)`` of a non-empty intersection is an integer point)."""
    rng = np.random.default_rng(4)
    n = 3
    grid = np.array(list(itertools.product(range(-4, 9), repeat=n)), dtype=float)
    n_true = 0
    for _ in range(600):
        b1 = _random_integer_box(rng, n)
        b2 = _random_integer_box(rng, n)
        in1 = np.all((b1.lo <= grid) & (grid <= b1.hi), axis=1)
        in2 = np.all((b2.lo <= grid) & (grid <= b2.hi), axis=1)
        expected = bool(np.any(in1 & in2))
        n_true += expected
        assert b1.intersects(b2) == expected
        assert b2.intersects(b1) == expected
    # both outcomes were exercised
    assert 50 < n_true < 550


def test_intersects_against_monte_carlo_points():
    """A sampled point lying in both boxes proves they meet; Observation 1's condition
    (eq. (19)): ``(x, x') <=_SE (y', y)``, i.e. ``x <= y'`` and ``y <= x'``."""
    rng = np.random.default_rng(5)
    n = 2
    for _ in range(400):
        lo1 = rng.uniform(-2, 2, n)
        b1 = Box(lo1, lo1 + rng.uniform(0, 2, n))
        lo2 = rng.uniform(-2, 2, n)
        b2 = Box(lo2, lo2 + rng.uniform(0, 2, n))
        pts = rng.uniform(np.minimum(b1.lo, b2.lo), np.maximum(b1.hi, b2.hi), (400, n))
        both = np.all((b1.lo <= pts) & (pts <= b1.hi) & (b2.lo <= pts) & (pts <= b2.hi), 1)
        if np.any(both):
            assert b1.intersects(b2)
        if not b1.intersects(b2):
            assert not np.any(both)
        # the southeast-order form of eq. (19), written out
        se = np.all(b1.lo <= b2.hi) and np.all(b2.lo <= b1.hi)
        assert b1.intersects(b2) == se


def test_intersects_closed_touching_faces_and_free_components():
    a = Box([0.0, 0.0], [1.0, 1.0])
    assert a.intersects(Box([1.0, 1.0], [2.0, 2.0]))
    assert not a.intersects(Box([1.0 + 1e-12, 0.0], [2.0, 2.0]))
    free = Box([-INF, 0.5], [INF, 0.6])
    assert a.intersects(free)
    assert not a.intersects(Box([-INF, 1.5], [INF, 2.0]))


def test_intersects_dimension_mismatch():
    with pytest.raises(ValueError, match="box has 3 components, the box has 2"):
        Box([0.0, 0.0], [1.0, 1.0]).intersects(Box([0.0] * 3, [1.0] * 3))


# ---------------------------------------------------------------------------------------
# stacked form (eq. (1)), hull, project
# ---------------------------------------------------------------------------------------


def test_stacked_round_trip():
    rng = np.random.default_rng(6)
    for _ in range(100):
        n = int(rng.integers(1, 8))
        lo = rng.normal(size=n)
        b = Box(lo, lo + rng.uniform(0, 1, n))
        s = b.stacked()
        assert s.shape == (2 * n,)
        assert s[:n].tolist() == b.lo.tolist() and s[n:].tolist() == b.hi.tolist()
        assert Box.from_stacked(s) == b


def test_from_stacked_errors():
    with pytest.raises(ValueError, match="even length 2n, got 3"):
        Box.from_stacked([0.0, 1.0, 2.0])
    with pytest.raises(ValueError, match=r"inverted in component\(s\) \[1\]"):
        Box.from_stacked([0.0, 2.0, 1.0, 1.0])


def test_hull_against_sampled_points():
    rng = np.random.default_rng(7)
    for _ in range(200):
        b1 = _random_integer_box(rng, 3)
        b2 = _random_integer_box(rng, 3)
        h = b1.hull(b2)
        assert h.contains(b1) and h.contains(b2)
        # smallest: every face of the hull touches one of the two boxes
        for i in range(3):
            assert h.lo[i] in (b1.lo[i], b2.lo[i]) and h.lo[i] == min(b1.lo[i], b2.lo[i])
            assert h.hi[i] == max(b1.hi[i], b2.hi[i])


def test_project():
    b = Box([0.0, 1.0, 2.0, 3.0], [10.0, 11.0, 12.0, 13.0])
    p = b.project([3, 1])
    assert p == Box([3.0, 1.0], [13.0, 11.0])
    assert b.project((2,)) == Box([2.0], [12.0])


# ---------------------------------------------------------------------------------------
# value semantics: frozen, equality, hash
# ---------------------------------------------------------------------------------------


def test_frozen_attributes_and_arrays():
    b = Box([0.0, 0.0], [1.0, 1.0])
    with pytest.raises(dataclasses.FrozenInstanceError):
        b.lo = np.zeros(2)  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        b.hi = np.ones(2)  # type: ignore[misc]
    with pytest.raises(ValueError, match="read-only"):
        b.lo[0] = -1.0
    with pytest.raises(ValueError, match="read-only"):
        b.hi[1] = 5.0
    assert b == Box([0.0, 0.0], [1.0, 1.0])


def test_equality_and_hash():
    a = Box([0.0, 1.0], [2.0, 3.0])
    b = Box(np.array([0, 1]), (2, 3))
    c = Box([0.0, 1.0], [2.0, 3.5])
    assert a == b and hash(a) == hash(b)
    assert a != c
    assert a != Box([0.0, 1.0, 0.0], [2.0, 3.0, 0.0])
    assert (a == "not a box") is False
    assert len({a, b, c}) == 2
    assert {a: 1}[b] == 1


def test_equal_boxes_hash_equal_with_signed_zero():
    """``-0.0 == 0.0``, so boxes differing only in the sign of a zero are equal and must
    hash alike (the hash/eq contract)."""
    a = Box([0.0, -1.0], [0.0, 1.0])
    b = Box([-0.0, -1.0], [-0.0, 1.0])
    assert a == b
    assert hash(a) == hash(b)
    assert len({a, b}) == 1


def test_repr_round_trips_values():
    b = Box([0.5, -INF], [1.5, INF])
    assert repr(b) == "Box(lo=[0.5, -inf], hi=[1.5, inf])"


@settings(deadline=None, max_examples=60)
@given(
    st.lists(
        st.tuples(
            st.floats(-1e6, 1e6, allow_nan=False), st.floats(0.0, 1e6, allow_nan=False)
        ),
        min_size=1,
        max_size=6,
    )
)
def test_property_center_inside_and_stacked_round_trip(comps):
    lo = np.array([c[0] for c in comps])
    hi = lo + np.array([c[1] for c in comps])
    b = Box(lo, hi)
    assert b.contains(b.center)
    assert b.contains(b)
    assert b.intersects(b)
    assert Box.from_stacked(b.stacked()) == b
    assert np.all(b.width >= 0)
