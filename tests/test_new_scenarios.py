"""Scenarios the built-ins do not contain (``tests/scenarios/``): a 1.2 m corridor and
staggered blocks for the car on ice fields given as data, staggered shelves and a moved
block for the quadrotor in random winds. In each the fallback branch runs; every run
must be safe with no containment miss."""

import dataclasses
from pathlib import Path

import pytest

from safemm.loop import run_scenario
from safemm.scenario import load_scenario

HERE = Path(__file__).resolve().parent / "scenarios"

# (file, seed) pairs whose runs take the fallback branch (measured with
# benchmarks/eval_scenarios.py)
FALLBACK_RUNS = [("car_corridor", 0), ("car_staggered", 3), ("quad_shelves", 4),
                 ("quad_windy", 2)]


def _run(name, seed):
    scn = dataclasses.replace(load_scenario(HERE / f"{name}.toml"), seed=seed)
    return run_scenario(scn, progress=False)


@pytest.mark.parametrize("name,seed", FALLBACK_RUNS, ids=[f"{n}-{s}" for n, s in FALLBACK_RUNS])
def test_fallback_runs_are_safe(name, seed):
    s = _run(name, seed)
    print(f"\n{name} seed {seed}: {s}")
    assert s["fallback_steps"] > 0
    assert s["safe"] and s["unsafe_entries"] == 0, s
    assert s["containment"]["violations"] == 0, s


@pytest.mark.slow
@pytest.mark.parametrize("name", ["car_corridor", "car_staggered", "quad_shelves", "quad_windy"])
def test_five_seeds_are_safe(name):
    for seed in range(5):
        s = _run(name, seed)
        print(f"\n{name} seed {seed}: reached {s['reached_goal']} steps {s['steps']} "
              f"fallback {s['fallback_steps']} containment {s['containment']}")
        assert s["safe"] and s["containment"]["violations"] == 0, s
        if name.startswith("car"):
            assert s["reached_goal"], s
