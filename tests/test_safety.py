"""Safety controllers (Assumption 1): from the explore problem's terminal box they keep the
true plant out of every unsafe box and bring it back into the safe box."""

import itertools

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from safemm import Box
from safemm.plants import RandomWind, ReferenceWind, reference_ice
from safemm.safety import Brake, QuadReturn, make_safety
from safemm.scenario import load_scenario


def _closed_loop(system, policy, truth, x0, T, dt):
    """Integrate x' = f(x, policy(x), g(x)) with the policy sampled every dt."""
    gi = list(system.gp_inputs)
    xs, x = [np.asarray(x0, float)], np.asarray(x0, float)
    for _ in range(int(round(T / dt))):
        u = policy(x)
        sol = solve_ivp(lambda t, y: system.f(y, u, truth(y[gi])), (0, dt), x,
                        method="DOP853", rtol=1e-9, atol=1e-11, dense_output=True)
        xs.extend(sol.sol(np.linspace(0, dt, 5)[1:]).T)
        x = sol.y[:, -1]
    return np.array(xs)


RECOVERY = Box([-2.5, -1.0, -1.8, -2.0, -0.2, -0.5], [2.5, 1.0, -0.2, 2.0, 0.2, 0.5])
"""A box of the quadrotor's safe box from which QuadReturn brings the vehicle to rest."""


def _quad_return(wind_ff=(0.0, 0.0), target=None):
    scn = load_scenario("quad_paper")
    system = scn.system_obj()
    return scn, system, make_safety(system, scn.h, scn.input_box, scn.safe, wind_ff=wind_ff,
                                    target=target)


@pytest.mark.parametrize("wind", [ReferenceWind(),
                                  pytest.param(RandomWind(1), marks=pytest.mark.slow),
                                  pytest.param(RandomWind(2), marks=pytest.mark.slow)],
                         ids=["reference", "random1", "random2"])
def test_quad_return_recovers_from_the_box(wind):
    scn, system, policy = _quad_return(wind_ff=tuple(wind(np.array([[-1.0]]))[0]))
    assert isinstance(policy, QuadReturn) and policy.hold == "continuous"
    rng = np.random.default_rng(0)
    corners = np.array(list(itertools.product(*zip(RECOVERY.lo, RECOVERY.hi))))
    starts = list(corners[rng.choice(len(corners), 12, replace=False)])
    starts += list(rng.uniform(RECOVERY.lo, RECOVERY.hi, size=(6, 6)))
    for x0 in starts:
        xs = _closed_loop(system, policy, wind, x0, 10.0, 0.02)
        for b in scn.unsafe:
            assert not np.any(np.all((xs >= b.lo) & (xs <= b.hi), axis=1)), x0
        assert scn.safe.contains(xs[-1]), (x0, xs[-1])
        assert np.all(np.abs(xs[-1][[1, 3, 5]]) < 0.2)  # at rest (tilted against the wind)


def test_quad_return_wraps_the_roll_angle():
    _, _, policy = _quad_return()
    x = np.array([0.5, 0.3, -1.2, 0.1, -0.07, 0.2])
    x_turned = x.copy()
    x_turned[4] = 2 * np.pi - 0.07
    np.testing.assert_allclose(policy(x_turned), policy(x), atol=1e-12)
    x_turned[4] = -0.07 - 4 * np.pi
    np.testing.assert_allclose(policy(x_turned), policy(x), atol=1e-12)
    # at the hover point a roll of -0.07 (or 2 pi - 0.07) is corrected upwards, by a
    # fraction of U, not by a full turn the wrong way
    hover = np.array([0.0, 0.0, -1.0, 0.0, 2 * np.pi - 0.07, 0.0])
    assert 0.0 < policy(hover)[1] < 0.6 * 2 * np.pi


def test_quad_return_closed_loop_form_is_f_of_the_law():
    """The simplified closed loop the certificate integrates is ``f(x, pi(x), w)``."""
    from safemm.interval import NUMPY_OPS

    _, system, policy = _quad_return(wind_ff=(0.9, 5.2))
    rng = np.random.default_rng(3)
    x = rng.uniform([-6, -3, -4, -3, -1.2, -2], [2, 3, 2, 3, 1.2, 2], size=(500, 6))
    w = rng.uniform([-2, 2], [3, 8], size=(500, 2))
    u = np.stack(policy.law(list(x.T), NUMPY_OPS), -1)
    cl = np.stack(policy.closed_loop(list(x.T), list(w.T), NUMPY_OPS), -1)
    np.testing.assert_allclose(cl, system.f(x, u, w), rtol=1e-10, atol=1e-10)


def test_quad_return_inputs_lie_in_U():
    scn, _, policy = _quad_return()
    rng = np.random.default_rng(1)
    for x in rng.uniform(-20, 20, size=(200, 6)):
        assert scn.input_box.contains(policy(x))


def test_quad_return_rejects_a_target_outside_the_safe_box():
    scn = load_scenario("quad_paper")
    with pytest.raises(ValueError, match="outside the safe box"):
        make_safety(scn.system_obj(), scn.h, scn.input_box, scn.safe, target=(0.0, 5.0))


def test_brake_stopping_bounds_the_simulated_speeds():
    scn = load_scenario("car_paper")
    system = scn.system_obj()
    brake = make_safety(system, scn.h, scn.input_box, scn.safe)
    rng = np.random.default_rng(4)
    for v0 in (45.0, 20.0, 2.0):
        for _ in range(5):
            g = rng.uniform(-0.1, 0.3, size=3)  # a piecewise-constant lost share
            bound = brake.stopping(v0, -0.1, 0.3)
            x = np.array([-1.0, 0.0, 0.0, v0])
            for k in range(1, min(len(bound) - 1, 8)):
                u = brake(x)
                gk = g[k % 3]
                sol = solve_ivp(lambda t, y: system.f(y, u, np.array([gk])), (0, scn.h), x,
                                rtol=1e-10, atol=1e-12)
                x = sol.y[:, -1]
                assert abs(x[3]) <= bound[k] + 1e-9, (v0, k, x[3], bound[k])


def test_brake_stops_the_car_and_stays_in_U():
    scn = load_scenario("car_paper")
    system = scn.system_obj()
    brake = make_safety(system, scn.h, scn.input_box, scn.safe)
    assert isinstance(brake, Brake) and brake.hold == "step"
    for v in (-80.0, -5.0, 0.0, 3.0, 40.0, 500.0):
        u = brake(np.array([-1.0, 0.0, 0.0, v]))
        assert scn.input_box.contains(u) and u[1] == 0.0
    ice = reference_ice()
    x = np.array([-1.8, 0.0, 0.0, 10.0])
    for _ in range(6):
        u = brake(x)
        sol = solve_ivp(lambda t, y: system.f(y, u, ice(y[:2])), (0, scn.h), x, rtol=1e-10)
        x = sol.y[:, -1]
    assert abs(x[3]) < 1e-3 and scn.safe.contains(x)


def test_make_safety_rejects_unknown_system():
    class Other:
        name = "boat"

    with pytest.raises(ValueError, match="boat"):
        make_safety(Other(), 0.1, Box([0.0], [1.0]), Box([0.0], [1.0]))
