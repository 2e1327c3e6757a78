"""Truths given as data in a scenario (``truth = "data"``, ``[truth_data]``)."""

import numpy as np
import pytest

from safemm.loop import build_episode
from safemm.scenario import ScenarioError, load_scenario, scenario_from_dict, scenario_to_dict

GRID = {"kind": "grid", "axes": [[-3.0, 0.0, 3.0, 6.0, 9.0, 13.0]],
        "values": [[3, 5], [1, 5], [4, 4], [4, 1], [5, 3], [3, 6]]}


def _quad(**changes):
    d = scenario_to_dict(load_scenario("quad_paper"))
    d.update(changes)
    return d


def test_a_grid_wind_becomes_the_plants_truth():
    scn = scenario_from_dict(_quad(truth="data", truth_data=GRID))
    ep = build_episode(scn)
    z = np.array([[0.0], [6.0]])
    np.testing.assert_allclose(ep.plant.truth(z), [[1.0, 5.0], [4.0, 1.0]], atol=1e-9)


def test_truth_data_is_validated():
    with pytest.raises(ScenarioError, match="needs a \\[truth_data\\]"):
        scenario_from_dict(_quad(truth="data"))
    with pytest.raises(ScenarioError, match="only used by truth = 'data'"):
        scenario_from_dict(_quad(truth_data=GRID))
    bad = dict(GRID, values=[[1, 2]])
    with pytest.raises(ScenarioError):
        scenario_from_dict(_quad(truth="data", truth_data=bad))
