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
"""The box of the quadrotor's safe box from which QuadReturn is verified here (README)."""


@pytest.mark.parametrize("wind", [ReferenceWind(), RandomWind(1), RandomWind(2)],
                         ids=["reference", "random1", "random2"])
def test_quad_return_recovers_from_the_verified_box(wind):
    scn = load_scenario("quad_paper")
    system = scn.system_obj()
    policy = make_safety(system, scn.h, scn.input_box, scn.safe, wind=wind)
    assert isinstance(policy, QuadReturn) and policy.hold == "continuous"
    rng = np.random.default_rng(0)
    corners = np.array(list(itertools.product(*zip(RECOVERY.lo, RECOVERY.hi))))
    starts = list(corners[rng.choice(len(corners), 12, replace=False)])
    starts += list(rng.uniform(RECOVERY.lo, RECOVERY.hi, size=(6, 6)))
    for x0 in starts:
        xs = _closed_loop(system, policy, wind, x0, 8.0, 0.02)
        for b in scn.unsafe:
            assert not np.any(np.all((xs >= b.lo) & (xs <= b.hi), axis=1)), x0
        assert scn.safe.contains(xs[-1]), (x0, xs[-1])
        assert np.all(np.abs(xs[-1][[1, 3, 5]]) < 0.2)  # at rest (tilted against the wind)


def test_quad_return_inputs_lie_in_U():
    scn = load_scenario("quad_paper")
    policy = make_safety(scn.system_obj(), scn.h, scn.input_box, scn.safe)
    rng = np.random.default_rng(1)
    for x in rng.uniform(-20, 20, size=(200, 6)):
        assert scn.input_box.contains(policy(x))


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
