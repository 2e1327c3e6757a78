"""The geodesic distance of eq. (22) (safemm.distance) and the liveness defect it fixes."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from safemm.box import Box
from safemm.distance import GeodesicDistance
from safemm.loop import run_scenario
from safemm.scenario import ScenarioError, load_scenario, scenario_from_dict, scenario_to_dict

INF = np.inf
SCENARIOS = Path(__file__).parent / "scenarios"


def plane_box(lo, hi, n=4):
    """A box on (x0, x1) with the other components free."""
    return Box(np.r_[lo, [-INF] * (n - 2)], np.r_[hi, [INF] * (n - 2)])


GOAL = plane_box([5.0, -1.0], [6.0, 1.0])
EXTENT = Box(np.array([-1.0, -4.0]), np.array([7.0, 4.0]))


def box_distance(p, lo, hi):
    return np.linalg.norm(np.maximum(np.maximum(lo - p, p - hi), 0.0), axis=-1)


def test_free_plane_is_the_straight_distance():
    field = GeodesicDistance(GOAL, [], (0, 1), EXTENT)
    p = np.random.default_rng(0).uniform([-1, -4], [7, 4], (2000, 2))
    exact = box_distance(p, GOAL.lo[:2], GOAL.hi[:2])
    got = field(p)
    # the 8-neighbour metric overestimates by at most 1 / cos(22.5 deg) - 1 = 8.2 %
    assert np.all(got >= exact - 2 * field.cell)
    assert np.all(got <= 1.083 * exact + 2 * field.cell)
    assert np.all(field(np.array([[5.5, 0.0], [5.1, 0.9]])) == 0.0)
    np.testing.assert_array_equal(field(np.array([[np.nan, 0.0], [5.5, 0.0]])), [np.inf, 0.0])


def test_a_wall_is_walked_around():
    wall = plane_box([2.0, -1.5], [3.0, 10.0])
    field = GeodesicDistance(GOAL, [wall], (0, 1), EXTENT)
    start = np.array([0.0, 0.0])
    # shortest path: to the wall's corner (2, -1.5), along its foot to (3, -1.5), then to
    # the goal's corner (5, -1)
    exact = np.hypot(2.0, 1.5) + 1.0 + np.hypot(2.0, 0.5)
    got = float(field(start))
    assert exact <= got <= 1.083 * exact + 4 * field.cell
    straight = float(box_distance(start, GOAL.lo[:2], GOAL.hi[:2]))
    assert got > straight + 0.5
    # the cost falls along the way around: lower is nearer along the path
    assert field(np.array([0.0, -1.0])) < field(np.array([0.0, 1.0]))
    # and along the wall's face (inside the blocked margin too), never through the wall
    face = field(np.stack([np.full(9, 1.98), np.linspace(2.0, -1.2, 9)], 1))
    assert np.all(np.diff(face) < 0)
    assert float(field(np.array([1.98, 0.0]))) > float(field(np.array([3.02, 0.0]))) + 1.0


def test_boxes_that_constrain_other_states_do_not_block_the_plane():
    fast = Box(np.array([2.0, -10.0, -INF, 5.0]), np.array([3.0, 10.0, INF, INF]))
    free = GeodesicDistance(GOAL, [], (0, 1), EXTENT)
    field = GeodesicDistance(GOAL, [fast], (0, 1), EXTENT)
    assert field.walls == []
    assert float(field(np.zeros(2))) == pytest.approx(float(free(np.zeros(2))))


def test_a_closed_wall_leaves_the_field_finite():
    wall = plane_box([2.0, -20.0], [3.0, 20.0])
    field = GeodesicDistance(GOAL, [wall], (0, 1), EXTENT)
    behind = float(field(np.zeros(2)))
    assert np.isfinite(behind)
    assert behind > float(field(np.array([4.0, 0.0])))
    assert np.all(np.isfinite(field(np.array([[2.5, 0.0], [-50.0, 3.0]]))))


def test_one_dimension():
    goal = Box(np.array([5.0, -INF]), np.array([6.0, INF]))
    field = GeodesicDistance(goal, [], (0,), Box(np.array([0.0]), np.array([6.0])))
    assert float(field(np.array([1.0]))) == pytest.approx(4.0, abs=2 * field.cell)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(dims=(0, 1, 2)), "one or two dims"),
        (dict(dims=(0, 0)), "distinct"),
        (dict(extent=Box(np.array([0.0, -INF]), np.array([1.0, 1.0]))), "finite box"),
        (dict(obstacles=[plane_box([4.0, -2.0], [7.0, 2.0])]), "no free grid cell"),
        (dict(cells=1), "at least 2"),
    ],
)
def test_bad_input_is_named(kwargs, match):
    args = dict(goal=GOAL, obstacles=[], dims=(0, 1), extent=EXTENT) | kwargs
    with pytest.raises(ValueError, match=match):
        GeodesicDistance(args.pop("goal"), args.pop("obstacles"), args.pop("dims"),
                         args.pop("extent"), **args)


def test_scenario_key_is_validated():
    d = scenario_to_dict(load_scenario("car_paper"))
    d["cost"]["distance"] = "geodesc"
    with pytest.raises(ScenarioError, match="did you mean 'geodesic'"):
        scenario_from_dict(d)
    d["cost"]["distance"] = "geodesic"
    d["cost"]["explore_dims"] = [0, 1, 3]
    with pytest.raises(ScenarioError, match="one or two explore dims"):
        scenario_from_dict(d)
    q = scenario_to_dict(load_scenario("quad_paper"))
    q["cost"]["distance"] = "geodesic"
    with pytest.raises(ScenarioError, match="only used by explore = 'info'"):
        scenario_from_dict(q)


def test_the_car_in_front_of_a_block_reaches_the_goal():
    """The liveness defect of issue 8: started at Y = 2.5 (planner seed 3), the car of
    ``car_staggered`` explored 100 steps in front of the first block with the straight
    distance (its local minimum) and never reached the goal. Around the blocks it does."""
    scn = load_scenario(SCENARIOS / "car_staggered.toml")
    x0 = np.array(scn.x0, float)
    x0[1] = 2.5
    scn = dataclasses.replace(scn, seed=3, x0=x0,
                              cost=dataclasses.replace(scn.cost, distance="geodesic"))
    summary = run_scenario(scn, progress=False)
    assert summary["reached_goal"]
    assert summary["safe"]
    assert summary["uncertified_fallback_steps"] == 0
    assert summary["containment"]["violations"] == 0
