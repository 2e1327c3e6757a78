"""Long validation campaigns, excluded from the default run: ``python -m pytest -m slow``.

Closed loops over several seeds and random wind fields, and a denser Monte Carlo check of
the certified tubes.
"""

import dataclasses

import numpy as np
import pytest

from safemm import Box
from safemm.loop import run_scenario
from safemm.reach import reach_tube
from safemm.scenario import load_scenario
from tests._mc import TOL, SineBand, simulate, start_points, tube_violation

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("name, seeds, budget", [("car_paper", range(5), 40),
                                                  ("quad_paper", range(3), 100)])
def test_closed_loop_over_seeds(name, seeds, budget):
    for seed in seeds:
        scn = dataclasses.replace(load_scenario(name), seed=seed)
        s = run_scenario(scn, steps=budget, progress=False)
        print(f"\n{name} seed {seed}: {s['steps']} steps, modes {s['modes']}, "
              f"solve median {s['solve_time_s']['median'] * 1e3:.1f} ms")
        assert s["unsafe_entries"] == 0 and s["containment"]["violations"] == 0
        assert s["reached_goal"]


@pytest.mark.parametrize("wind_seed", [1, 2, 3])
def test_quadrotor_in_random_winds_stays_safe(wind_seed):
    """Other wind fields than the reference one: the guarantee must not depend on it."""
    scn = dataclasses.replace(load_scenario("quad_paper"), truth="random_wind",
                              truth_seed=wind_seed)
    s = run_scenario(scn, steps=60, progress=False)
    print(f"\nrandom wind {wind_seed}: {s}")
    assert s["unsafe_entries"] == 0 and s["containment"]["violations"] == 0


def test_dense_monte_carlo_of_the_quadrotor_tube():
    from safemm.systems import PlanarQuadrotor

    system = PlanarQuadrotor()
    band = SineBand([2.0, 2.5], [0.2, 1.3], 0.6, (2,))
    box0 = Box([-3.1, -0.2, -0.4, -0.2, -0.05, -0.1], [-2.9, 0.2, -0.1, 0.2, 0.05, 0.1])
    rng = np.random.default_rng(99)
    worst = -np.inf
    for _ in range(4):
        seq = rng.uniform(system.input_box.lo, system.input_box.hi, size=(1, 5, 2)) * 0.6
        tube = reach_tube(system, band, box0, seq, 0.2, 8)
        for x0 in start_points(box0, 20, rng):
            sw = np.sort(rng.uniform(0, 1.0, size=12))
            signs = rng.choice([-1.0, 1.0], size=(13, 2))
            def w(t, x):
                return band.centre(x[2:3]) + signs[np.searchsorted(sw, t)] * band.delta
            ts, xs = simulate(system, x0, seq[0], 0.2, w, tuple(sw))
            worst = max(worst, tube_violation(tube, ts, xs, 0))
    print(f"\ndense Monte Carlo: worst violation {worst:.3g}")
    assert worst <= TOL
