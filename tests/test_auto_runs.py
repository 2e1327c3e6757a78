"""The three declared systems of issue 21 run end to end with ``[safety] controller =
"auto"`` and no hand-written law (``tests/scenarios/auto``): safe, every prediction
contained, a certified return on every fallback step. One seed of the double integrator
runs in the default suite; the rest, and the five-seed sweep
(``benchmarks/bench_auto_systems.py``), are slow."""

import dataclasses
from pathlib import Path

import pytest

from safemm.loop import run_scenario
from safemm.scenario import load_scenario

AUTO = Path(__file__).parent / "scenarios" / "auto"


def _run(name, seed=0):
    scn = dataclasses.replace(load_scenario(AUTO / f"{name}.toml"), seed=seed)
    return run_scenario(scn, progress=False)


def _check(s):
    assert s["unsafe_entries"] == 0
    assert s["containment"]["violations"] == 0 and s["containment"]["checked"] == s["steps"]
    assert s["uncertified_fallback_steps"] == 0, s["uncertified_fallback_reasons"]
    assert s["band_violations"] == 0


def test_the_drag_damped_double_integrator_reaches_its_goal_with_a_generated_law():
    s = _run("drag_di")
    _check(s)
    assert s["reached_goal"], s


@pytest.mark.slow
@pytest.mark.parametrize("name", ["rover", "gantry"])
def test_the_other_declared_systems_run_safely_with_a_generated_law(name):
    s = _run(name)
    _check(s)
    assert s["reached_goal"], s
