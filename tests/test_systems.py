"""The case-study systems (section V) and their decomposition functions (section IV-A,
eqs. (16), (24)): the paper's equations written out independently, the four conditions of
a decomposition function by finite differences, and the bounds of the decomposition
against sampled states, disturbances and brute-force ranges."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from safemm.box import Box
from safemm.systems import (
    SYSTEMS,
    CarParams,
    KinematicBicycle,
    PlanarQuadrotor,
    QuadParams,
    System,
    make_system,
)

CAR = KinematicBicycle()
QUAD = PlanarQuadrotor()


@dataclasses.dataclass(frozen=True)
class _Sampling:
    """Ranges of random states and disturbances for one system."""

    x_lo: tuple[float, ...]
    """Lower end of the state centres, one per state component."""
    x_hi: tuple[float, ...]
    """Upper end of the state centres."""
    x_width: tuple[float, ...]
    """Largest box width per state component."""
    w_lo: float
    """Lower end of the disturbance values."""
    w_hi: float
    """Upper end of the disturbance values."""
    w_width: float
    """Largest disturbance box width."""


SAMPLING = {
    "car": _Sampling(
        x_lo=(-5.0, -5.0, -2 * np.pi, -20.0),
        x_hi=(5.0, 5.0, 2 * np.pi, 20.0),
        x_width=(2.0, 2.0, 3.0, 10.0),
        w_lo=-0.2,
        w_hi=1.0,
        w_width=0.6,
    ),
    "quadrotor": _Sampling(
        x_lo=(-5.0, -10.0, -5.0, -10.0, -np.pi, -5.0),
        x_hi=(5.0, 10.0, 5.0, 10.0, np.pi, 5.0),
        x_width=(2.0, 4.0, 2.0, 4.0, 3.0, 3.0),
        w_lo=-10.0,
        w_hi=10.0,
        w_width=6.0,
    ),
}
SYSTEM_LIST = [CAR, QUAD]
IDS = ["car", "quadrotor"]


def _inputs(system, rng, k):
    """``k`` random inputs in ``U``, a tenth of them on its corners or at zero."""
    box = system.input_box
    u = rng.uniform(box.lo, box.hi, (k, system.m))
    c = k // 10
    u[:c] = np.where(rng.random((c, system.m)) < 0.5, box.lo, box.hi)
    u[c : 2 * c] = 0.0
    return u


def _ordered(system, rng, k):
    """``k`` random ordered pairs ``x <= xh``, ``w <= wh`` (some widths zero) and inputs."""
    s = SAMPLING[system.name]
    x = rng.uniform(s.x_lo, s.x_hi, (k, system.n))
    dx = rng.uniform(0.0, 1.0, (k, system.n)) * np.array(s.x_width)
    dx[rng.random((k, system.n)) < 0.1] = 0.0
    w = rng.uniform(s.w_lo, s.w_hi, (k, system.p))
    dw = rng.uniform(0.0, s.w_width, (k, system.p))
    dw[rng.random((k, system.p)) < 0.1] = 0.0
    return x, x + dx, w, w + dw, _inputs(system, rng, k)


# ---------------------------------------------------------------------------------------
# the paper's equations, written out one scalar at a time
# ---------------------------------------------------------------------------------------


def _car_paper(x, u, w, l_f=2.2, l_r=3.3):
    """Eqs. (13)-(15)."""
    X, Y, psi, v = x
    a, delta = u
    beta = math.atan(l_r / (l_f + l_r) * math.tan(delta))  # eq. (14)
    return [
        v * math.cos(psi + beta),
        v * math.sin(psi + beta),
        v / l_r * math.sin(beta),
        (1.0 - w[0]) * a,  # eq. (15)
    ]


def _quad_paper(x, u, w, a_g=9.81):
    """Eq. (23)."""
    y, vy, z, vz, theta, omega = x
    u1, u2 = u
    return [vy, -u1 * math.sin(theta) + w[0], vz, u1 * math.cos(theta) - a_g + w[1], omega, u2]


@pytest.mark.parametrize("system, paper", [(CAR, _car_paper), (QUAD, _quad_paper)], ids=IDS)
def test_f_matches_paper_equations(system, paper):
    rng = np.random.default_rng(21)
    x, _, w, _, u = _ordered(system, rng, 500)
    got = system.f(x, u, w)
    assert got.shape == (500, system.n)
    expected = np.array([paper(x[k], u[k], w[k]) for k in range(500)])
    np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-12)


def test_car_f_uses_its_parameters():
    params = CarParams(l_f=1.0, l_r=2.0, a_max=6.0, delta_max=0.5)
    system = KinematicBicycle(params)
    rng = np.random.default_rng(22)
    x, _, w, _, u = _ordered(system, rng, 200)
    expected = np.array([_car_paper(x[k], u[k], w[k], l_f=1.0, l_r=2.0) for k in range(200)])
    np.testing.assert_allclose(system.f(x, u, w), expected, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(system.slip(u[:, 1]), np.arctan(2.0 / 3.0 * np.tan(u[:, 1])))


def test_quad_f_uses_its_parameters():
    system = PlanarQuadrotor(QuadParams(a_g=1.62))
    rng = np.random.default_rng(23)
    x, _, w, _, u = _ordered(system, rng, 200)
    expected = np.array([_quad_paper(x[k], u[k], w[k], a_g=1.62) for k in range(200)])
    np.testing.assert_allclose(system.f(x, u, w), expected, rtol=1e-12, atol=1e-12)


# ---------------------------------------------------------------------------------------
# condition 1: d(x, u, w, x, w) = f(x, u, w)
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("system", SYSTEM_LIST, ids=IDS)
def test_decomposition_equals_f_on_the_diagonal(system):
    rng = np.random.default_rng(24)
    x, _, w, _, u = _ordered(system, rng, 5000)
    np.testing.assert_allclose(system.d(x, u, w, x, w), system.f(x, u, w), rtol=0, atol=1e-12)


# ---------------------------------------------------------------------------------------
# conditions 2-4 by finite differences at ordered points
# ---------------------------------------------------------------------------------------

STEP = 1e-3
SLACK = -1e-9


def _slopes(system, args, which, j, sign, lower):
    """One-sided difference quotients of every ``d_i`` for a step ``sign * STEP`` in
    component ``j`` of argument ``which`` (0: x, 2: w, 3: xh, 4: wh), times ``sign`` so
    that a positive value means non-decreasing; only at the points where the step keeps
    the pair ordered (where the embedding evaluates ``d``), which are returned too."""
    moved = [a.copy() for a in args]
    moved[which][:, j] += sign * STEP
    x, _, w, xh, wh = moved
    if lower:
        ok = np.all(x <= xh, axis=1) & np.all(w <= wh, axis=1)
    else:
        ok = np.all(xh <= x, axis=1) & np.all(wh <= w, axis=1)
    base = [a[ok] for a in args]
    moved = [a[ok] for a in moved]
    return sign * (system.d(*moved) - system.d(*base)) / STEP


@pytest.mark.parametrize("lower", [True, False], ids=["x<=xh", "xh<=x"])
@pytest.mark.parametrize("system", SYSTEM_LIST, ids=IDS)
def test_decomposition_sign_conditions(system, lower):
    """dd_i/dx_j >= 0 (j != i), dd_i/dxh_j <= 0, dd_i/dw_k >= 0, dd_i/dwh_k <= 0, with the
    step taken in both directions wherever the perturbed point stays ordered."""
    rng = np.random.default_rng(25 if lower else 26)
    lo, hi, wlo, whi, u = _ordered(system, rng, 3000)
    args = (lo, u, wlo, hi, whi) if lower else (hi, u, whi, lo, wlo)
    n_checked = 0
    # (argument, its size, expected sign): conditions 2, 3 and 4 of section IV-A
    conditions = ((0, system.n, 1), (3, system.n, -1), (2, system.p, 1), (4, system.p, -1))
    for which, size, expected_sign in conditions:
        for j in range(size):
            for sign in (1.0, -1.0):
                q = expected_sign * _slopes(system, args, which, j, sign, lower)
                if which == 0:  # condition 2 holds for i != j only
                    q = np.delete(q, j, axis=1)
                n_checked += q.size
                assert q.size > 0
                worst = q.min()
                assert worst >= SLACK, (which, j, sign, worst)
    assert n_checked > 100_000


@pytest.mark.parametrize("system", SYSTEM_LIST, ids=IDS)
def test_diagonal_free(system):
    """``d_i`` does not change when ``x_i`` or ``xh_i`` change, nor (for the components
    ``g`` depends on) when ``w`` or ``wh`` change."""
    assert system.diagonal_free
    rng = np.random.default_rng(27)
    lo, hi, wlo, whi, u = _ordered(system, rng, 2000)
    for lower in (True, False):
        args = (lo, u, wlo, hi, whi) if lower else (hi, u, whi, lo, wlo)
        base = system.d(*args)
        for i in range(system.n):
            # move x_i and xh_i to new, still ordered, values
            new_lo = lo.copy()
            new_hi = hi.copy()
            new_lo[:, i] = lo[:, i] - rng.uniform(0, 3, lo.shape[0])
            new_hi[:, i] = hi[:, i] + rng.uniform(0, 3, lo.shape[0])
            moved = (new_lo, u, wlo, new_hi, whi) if lower else (new_hi, u, whi, new_lo, wlo)
            np.testing.assert_array_equal(system.d(*moved)[:, i], base[:, i])
        moved_w = (
            (lo, u, wlo - 1.0, hi, whi + 1.0) if lower else (hi, u, whi + 1.0, lo, wlo - 1.0)
        )
        changed = np.any(system.d(*moved_w) != base, axis=0)
        assert changed.any()  # the unknown function does enter the dynamics
        for i in system.gp_inputs:
            assert not changed[i], f"d_{i} depends on w = g(x_{i})"


# ---------------------------------------------------------------------------------------
# the decomposition bounds f over boxes (the embedding's one-step containment)
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("system", SYSTEM_LIST, ids=IDS)
def test_decomposition_bounds_f_over_random_boxes(system):
    rng = np.random.default_rng(28)
    n_boxes, per_box = 600, 24
    lo, hi, wlo, whi, u = _ordered(system, rng, n_boxes)
    lower = system.d(lo, u, wlo, hi, whi)
    upper = system.d(hi, u, whi, lo, wlo)
    # random points, plus the two corners, in every box
    s = rng.uniform(0, 1, (n_boxes, per_box, system.n))
    s[:, 0], s[:, 1] = 0.0, 1.0
    sw = rng.uniform(0, 1, (n_boxes, per_box, system.p))
    sw[:, 0], sw[:, 1] = 0.0, 1.0
    x = lo[:, None] + (hi - lo)[:, None] * s
    w = wlo[:, None] + (whi - wlo)[:, None] * sw
    fx = system.f(x, u[:, None], w)
    assert fx.shape == (n_boxes, per_box, system.n)
    assert n_boxes * per_box >= 10_000
    # d and f round differently (e.g. (sin(beta) / l_r) v against (v / l_r) sin(beta)),
    # so equality at the corners holds to rounding only
    tol = 1e-12 * (1.0 + np.abs(fx))
    assert np.count_nonzero(lower[:, None] > fx + tol) == 0
    assert np.count_nonzero(fx > upper[:, None] + tol) == 0


def _car_component_ranges(lo, hi, wlo, whi, u, n_psi=401):
    """Brute-force range of each ``f_i`` of the car over the box: dense in ``psi``, the
    endpoints in ``v`` and ``w`` (in which ``f`` is linear)."""
    psi = np.linspace(lo[2], hi[2], n_psi)
    v = np.array([lo[3], hi[3]])
    w = np.array([wlo[0], whi[0]])
    P, V, W = np.meshgrid(psi, v, w, indexing="ij")
    x = np.stack([np.zeros_like(P), np.zeros_like(P), P, V], axis=-1).reshape(-1, 4)
    fx = CAR.f(x, u, W.reshape(-1, 1))
    step = (hi[2] - lo[2]) / (n_psi - 1)
    return fx.min(0), fx.max(0), max(abs(lo[3]), abs(hi[3])) * step**2 / 2


def _quad_component_ranges(lo, hi, wlo, whi, u, n_theta=401):
    """Brute-force range of each ``f_i`` of the quadrotor over the box: dense in
    ``theta``, the endpoints in the components ``f`` is linear in."""
    th = np.linspace(lo[4], hi[4], n_theta)
    corners = np.array(np.meshgrid(*zip(lo, hi), *zip(wlo, whi), indexing="ij"))
    corners = corners.reshape(8, -1).T
    x = np.repeat(corners[:, :6], n_theta, axis=0)
    x[:, 4] = np.tile(th, corners.shape[0])
    w = np.repeat(corners[:, 6:], n_theta, axis=0)
    fx = QUAD.f(x, u, w)
    step = (hi[4] - lo[4]) / (n_theta - 1)
    return fx.min(0), fx.max(0), abs(u[0]) * step**2 / 2


@pytest.mark.parametrize(
    "system, ranges", [(CAR, _car_component_ranges), (QUAD, _quad_component_ranges)], ids=IDS
)
def test_decomposition_is_the_exact_range_of_each_component(system, ranges):
    """Each ``f_i`` of both systems is a product of independent factors, so the
    decomposition of eqs. (16) and (24) at the box corners is its exact range: the
    brute-force extremes approach it within the sampling error."""
    rng = np.random.default_rng(29)
    lo, hi, wlo, whi, u = _ordered(system, rng, 150)
    lower = system.d(lo, u, wlo, hi, whi)
    upper = system.d(hi, u, whi, lo, wlo)
    for k in range(lo.shape[0]):
        mn, mx, tol = ranges(lo[k], hi[k], wlo[k], whi[k], u[k])
        tol += 1e-9
        assert np.all(lower[k] <= mn + 1e-12) and np.all(mx <= upper[k] + 1e-12)
        assert np.all(mn - lower[k] <= tol), (k, mn - lower[k], tol)
        assert np.all(upper[k] - mx <= tol), (k, upper[k] - mx, tol)


# ---------------------------------------------------------------------------------------
# vectorisation
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("system", SYSTEM_LIST, ids=IDS)
def test_f_and_d_broadcast(system):
    rng = np.random.default_rng(30)
    lo, hi, wlo, whi, u = _ordered(system, rng, 5)
    # one state and input against several disturbances, and the reverse
    out = system.f(lo[0], u[0], wlo[:, None, :])
    assert out.shape == (5, 1, system.n)
    for k in range(5):
        np.testing.assert_array_equal(out[k, 0], system.f(lo[0], u[0], wlo[k]))
    out = system.f(lo[:, None, :], u[None, :3, :], wlo[0])
    assert out.shape == (5, 3, system.n)
    np.testing.assert_array_equal(out[4, 2], system.f(lo[4], u[2], wlo[0]))
    out = system.d(lo[:, None], u[None, :3], wlo[0], hi[:, None], whi[0])
    assert out.shape == (5, 3, system.n)
    np.testing.assert_array_equal(out[1, 2], system.d(lo[1], u[2], wlo[0], hi[1], whi[0]))
    assert system.f(lo[0], u[0], wlo[0]).shape == (system.n,)
    assert system.d(lo[0], u[0], wlo[0], hi[0], whi[0]).shape == (system.n,)


# ---------------------------------------------------------------------------------------
# names, units, input boxes, parameters, factory
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("system, n, m, p", [(CAR, 4, 2, 1), (QUAD, 6, 2, 2)], ids=IDS)
def test_dimensions_names_and_units(system, n, m, p):
    assert isinstance(system, System)
    assert (system.n, system.m, system.p) == (n, m, p)
    assert len(system.state_names) == len(system.state_units) == n
    assert len(system.input_names) == len(system.input_units) == m
    assert len(system.disturbance_names) == p
    assert len(set(system.state_names)) == n
    assert system.input_box.dim == m
    assert all(0 <= i < n for i in system.gp_inputs)


def test_car_tables_follow_the_paper():
    assert CAR.state_names == ("X", "Y", "psi", "v")
    assert CAR.state_units == ("m", "m", "rad", "m/s")
    assert CAR.input_names == ("a", "delta")
    assert CAR.input_units == ("m/s^2", "rad")
    assert CAR.gp_inputs == (0, 1)  # g(X, Y)
    assert CAR.input_box == Box([-600.0, -np.pi / 3], [600.0, np.pi / 3])


def test_quad_tables_follow_the_paper():
    assert QUAD.state_names == ("y", "vy", "z", "vz", "theta", "omega")
    assert QUAD.state_units == ("m", "m/s", "m", "m/s", "rad", "rad/s")
    assert QUAD.input_names == ("u1", "u2")
    assert QUAD.input_units == ("m/s^2", "rad/s^2")
    assert QUAD.disturbance_names == ("g1", "g2")
    assert QUAD.gp_inputs == (2,)  # g(z)
    assert QUAD.input_box == Box([-40.0, -2 * np.pi], [40.0, 2 * np.pi])


def test_make_system_builds_and_overrides():
    car = make_system("car", a_max=6.0)
    assert isinstance(car, KinematicBicycle)
    assert car.input_box == Box([-6.0, -np.pi / 3], [6.0, np.pi / 3])
    quad = make_system("quadrotor", u1_max=20.0, u2_max=1.0)
    assert isinstance(quad, PlanarQuadrotor)
    assert quad.input_box == Box([-20.0, -1.0], [20.0, 1.0])
    assert make_system("car") == CAR and make_system("quadrotor") == QUAD
    assert sorted(SYSTEMS) == ["car", "quadrotor"]


def test_make_system_errors():
    with pytest.raises(ValueError, match=r"unknown system 'boat'.*\['car', 'quadrotor'\]"):
        make_system("boat")
    with pytest.raises(TypeError, match="l_q"):
        make_system("car", l_q=1.0)
    with pytest.raises(ValueError, match=r"QuadParams\.a_g"):
        make_system("quadrotor", a_g=-1.0)


@pytest.mark.parametrize("field", ["l_f", "l_r", "a_max", "delta_max"])
@pytest.mark.parametrize("bad", [0.0, -1.0, np.inf, np.nan])
def test_car_params_validation(field, bad):
    with pytest.raises(ValueError, match=rf"CarParams\.{field} must be positive and finite"):
        CarParams(**{field: bad})


@pytest.mark.parametrize("bad", [np.pi / 2, 2.0])
def test_car_params_steering_below_right_angle(bad):
    with pytest.raises(ValueError, match=r"CarParams\.delta_max must be below pi/2"):
        CarParams(delta_max=bad)


@pytest.mark.parametrize("field", ["a_g", "u1_max", "u2_max"])
@pytest.mark.parametrize("bad", [0.0, -1.0, np.inf, np.nan])
def test_quad_params_validation(field, bad):
    with pytest.raises(ValueError, match=rf"QuadParams\.{field} must be positive and finite"):
        QuadParams(**{field: bad})


def test_params_defaults_and_frozen():
    car = CarParams()
    assert (car.l_f, car.l_r, car.a_max, car.delta_max) == (2.2, 3.3, 600.0, np.pi / 3)
    quad = QuadParams()
    assert (quad.a_g, quad.u1_max, quad.u2_max) == (9.81, 40.0, 2 * np.pi)
    with pytest.raises(dataclasses.FrozenInstanceError):
        car.l_f = 1.0  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        quad.a_g = 1.0  # type: ignore[misc]
    assert dataclasses.replace(car, a_max=6.0).a_max == 6.0
