"""Scenarios the built-ins do not contain (``tests/scenarios/``): a 1.2 m corridor and
staggered blocks for the car on ice fields given as data, staggered shelves and a moved
block for the quadrotor in random winds. In three of them the fallback branch runs within
planner seeds 0-4; every run must be safe with no containment miss."""

import dataclasses
from pathlib import Path

import pytest

from safemm.loop import run_scenario
from safemm.scenario import load_scenario

HERE = Path(__file__).resolve().parent / "scenarios"

NAMES = ["car_corridor", "car_staggered", "quad_shelves", "quad_windy"]


def _run(name, seed):
    scn = dataclasses.replace(load_scenario(HERE / f"{name}.toml"), seed=seed)
    return run_scenario(scn, progress=False)


# quad_shelves no longer takes the fallback branch in seeds 0-4 since the loop wraps the
# roll (safemm.loop.wrap_state); test_five_seeds_are_safe still runs it
# quad_windy (52 s) runs with -m slow; the quadrotor's fallback is driven by default in
# tests/test_fallback_mujoco.py and tests/test_hover_loop.py
@pytest.mark.parametrize("name", ["car_corridor", "car_staggered",
                                  pytest.param("quad_windy", marks=pytest.mark.slow)])
def test_fallback_runs_are_safe(name):
    """The first of planner seeds 0-4 whose run takes the fallback branch
    (``benchmarks/eval_scenarios.py`` counts them) is safe, with no containment miss; so
    is every run before it."""
    for seed in range(5):
        s = _run(name, seed)
        print(f"\n{name} seed {seed}: {s}")
        assert s["safe"] and s["unsafe_entries"] == 0, s
        assert s["containment"]["violations"] == 0, s
        if s["fallback_steps"] > 0:
            break
    assert s["fallback_steps"] > 0, f"{name}: no run of seeds 0-4 took the fallback branch"


@pytest.mark.slow
@pytest.mark.parametrize("name", NAMES)
def test_five_seeds_are_safe(name):
    for seed in range(5):
        s = _run(name, seed)
        print(f"\n{name} seed {seed}: reached {s['reached_goal']} steps {s['steps']} "
              f"fallback {s['fallback_steps']} containment {s['containment']}")
        assert s["safe"] and s["containment"]["violations"] == 0, s
        if name.startswith("car"):
            assert s["reached_goal"], s
