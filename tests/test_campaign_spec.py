"""Campaign specs: validation errors name the offending key or value; the per-episode
draws are deterministic and respect the safe, goal and observation boxes."""

import dataclasses

import numpy as np
import pytest

from safemm.box import Box
from safemm.campaign.episodes import draw_params, episode_scenario
from safemm.campaign.spec import (
    CampaignSpecError,
    load_spec,
    spec_from_dict,
    spec_from_payload,
    spec_payload,
)


def _spec(**campaign):
    table = {"name": "t", "episodes": 4}
    table.update(campaign)
    return {"scenario": "car_paper", "campaign": table}


@pytest.mark.parametrize(
    "data, needle",
    [
        ({"scenario": "car_paper", "campain": {}}, "unknown key 'campain' in the top level; did you mean 'campaign'?"),
        (_spec(episods=3), "unknown key 'campaign.episods' in campaign; did you mean 'episodes'?"),
        (_spec(start={"lo": [-1.9, 0, 0, 0], "hi": [-1.1, 0, 0, 0], "dimz": [0]}),
         "unknown key 'campaign.start.dimz'"),
        (_spec(truth={"kind": "gp_prior", "sigma": 1.0}), "unknown key 'campaign.truth.sigma'"),
        ({"scenario": "car_paper", "overrides": {"planner": {"candidats": 3}},
          "campaign": {"name": "t", "episodes": 1}}, "unknown key 'overrides.planner.candidats'"),
        (_spec(truth={"kind": "gp_priors"}), "unknown campaign.truth.kind 'gp_priors'"),
        (_spec(truth={"kind": "random_wind"}), "does not serve the car on the 'ode' plant"),
        (_spec(truth={"kind": "base", "mean": 0.1}), "campaign.truth.mean is only used by kind = 'gp_prior'"),
        (_spec(start={"dims": [0], "lo": [-2.5], "hi": [-1.0]}),
         "campaign.start leaves the safe box in X: [-2.5, -1.0] not in [-2.0, 0.0]"),
        (_spec(start={"dims": [0, 7], "lo": [-1, 0], "hi": [-1, 0]}), "index(es) [7] outside the state"),
        (_spec(start={"dims": [0], "lo": [-1.0], "hi": [-1.5]}), "campaign.start is inverted in X"),
        (_spec(episodes=0), "campaign.episodes must be >= 1, got 0"),
        (_spec(name="a b"), "campaign.name = 'a b'"),
        (_spec(obstacles={"shift": [0.1, 0.1]}), "campaign.obstacles.shift has 2 components, needs 4"),
        (_spec(obstacles={"shift": -1.0}), "campaign.obstacles.shift must be >= 0"),
        (_spec(observations={"count": 3, "lo": [0.0, 0.0]}), "needs both lo and hi"),
        (_spec(seed="1"), "campaign.seed must be an integer, got str '1'"),
        ({"scenario": "no_such", "campaign": {"name": "t", "episodes": 1}}, "scenario = 'no_such' is neither"),
        ({"scenario": "car_paper"}, "missing required table [campaign]"),
        ({"scenario": "car_paper", "campaign": {"name": "t"}}, "missing required key(s) ['campaign.episodes']"),
    ],
)
def test_spec_errors_name_the_offending_key(data, needle):
    with pytest.raises(CampaignSpecError) as err:
        spec_from_dict(data)
    assert needle in str(err.value)


def test_mujoco_car_prior_needs_a_clip_below_one():
    data = {"scenario": "car", "campaign": {"name": "t", "episodes": 1, "truth": {"kind": "gp_prior"}}}
    with pytest.raises(CampaignSpecError, match="hi < 1 is needed for the MuJoCo car"):
        spec_from_dict(data)
    data["campaign"]["truth"]["clip"] = [-0.5, 0.9]
    assert spec_from_dict(data).truth.clip == (-0.5, 0.9)


def test_load_spec_resolves_a_relative_scenario_and_prefixes_the_file(tmp_path):
    from safemm.scenario import load_scenario, scenario_to_toml

    scn = dataclasses.replace(load_scenario("quad_paper"), max_steps=7)
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "base.toml").write_text(scenario_to_toml(scn))
    spec_file = tmp_path / "sub" / "c.toml"
    spec_file.write_text('scenario = "base.toml"\n[campaign]\nname = "q"\nepisodes = 2\n'
                         '[campaign.truth]\nkind = "random_wind"\n')
    spec = load_spec(spec_file)
    assert spec.base.max_steps == 7 and spec.truth.kind == "random_wind"
    assert spec.text.startswith('scenario = "base.toml"')
    spec_file.write_text('scenario = "base.toml"\n[campaign]\nname = "q"\nepisodes = 2\nworkers = 3\n')
    with pytest.raises(CampaignSpecError, match=r"c\.toml: unknown key 'campaign\.workers'"):
        load_spec(spec_file)
    with pytest.raises(FileNotFoundError, match="no campaign file"):
        load_spec(tmp_path / "missing.toml")


def test_payload_round_trip_keeps_the_key():
    spec = spec_from_dict(_spec(start={"dims": [1], "lo": [-1.0], "hi": [1.0]},
                                truth={"kind": "gp_prior", "mean": 0.05}, obstacles={"shift": 0.2}))
    again = spec_from_payload(spec_payload(spec))
    assert again.key == spec.key
    assert draw_params(again, 3) == draw_params(spec, 3)
    other = spec_from_dict(_spec(start={"dims": [1], "lo": [-1.0], "hi": [0.5]}))
    assert other.key != spec.key


def test_draws_are_deterministic_and_independent_per_quantity():
    a = spec_from_dict(_spec(start={"dims": [0, 1], "lo": [-1.9, -1.0], "hi": [-1.1, 1.0]},
                             truth={"kind": "gp_prior"}, obstacles={"shift": 0.3}))
    b = spec_from_dict(_spec(start={"dims": [0, 1], "lo": [-1.9, -1.0], "hi": [-1.1, 1.0]},
                             truth={"kind": "gp_prior"}))
    p0, p1 = draw_params(a, 0), draw_params(a, 1)
    assert p0 == draw_params(a, 0) and p0 != p1
    q0 = draw_params(b, 0)
    # switching the obstacle shifts off leaves the start, truth and planner draws alone
    assert (q0.x0, q0.truth_seed, q0.seed) == (p0.x0, p0.truth_seed, p0.seed)
    assert all(v == 0.0 for s in q0.unsafe_shift for v in s)


def test_starts_and_observations_stay_in_their_boxes():
    spec = spec_from_dict(_spec(start={"dims": [0, 1, 3], "lo": [-1.9, -1.0, -0.5], "hi": [-1.1, 1.0, 0.5]},
                                observations={"count": 6}))
    for i in range(50):
        p = draw_params(spec, i)
        x = np.array(p.x0)
        assert -1.9 <= x[0] <= -1.1 and -1.0 <= x[1] <= 1.0 and -0.5 <= x[3] <= 0.5 and x[2] == 0.0
        z = np.array(p.observations)
        assert z.shape == (6, 2)
        assert np.all(z >= [-2.0, -5.0]) and np.all(z <= [0.0, 5.0])  # safe box on (X, Y)


@pytest.mark.parametrize("name", ["car_paper", "quad_paper"])
def test_obstacle_shifts_keep_start_and_goal_clear(name):
    spec = spec_from_dict({"scenario": name, "campaign": {"name": "t", "episodes": 1,
                                                          "obstacles": {"shift": 0.4}}})
    base = spec.base
    moved_any = np.zeros(len(base.unsafe), bool)
    for i in range(60):
        p = draw_params(spec, i)
        scn = episode_scenario(spec, p)  # validates: x0 clear, goal not covered
        for k, (b, s) in enumerate(zip(scn.unsafe, p.unsafe_shift)):
            s = np.asarray(s)
            assert np.all(np.abs(s) <= 0.4)
            free = np.isinf(base.unsafe[k].lo)
            assert np.all(s[free] == 0.0)
            moved_any[k] |= bool(np.any(s != 0))
            for clear in (base.safe, base.goal):
                assert not (np.all(b.lo < clear.hi) and np.all(clear.lo < b.hi)), (i, k)
            assert isinstance(b, Box)
    assert moved_any.all()  # every box can move (away from the boxes it touches)


@pytest.mark.parametrize("name", ["car_paper", "quad_paper", "car", "quad"])
def test_builtin_campaign_specs_load_and_draw_valid_episodes(name):
    from pathlib import Path

    spec = load_spec(Path(__file__).resolve().parents[1] / "campaigns" / f"{name}.toml")
    assert spec.name == name and spec.base.name == name and spec.truth.kind == "gp_prior"
    assert spec.episodes >= (1000 if name.endswith("_paper") else 200)
    for i in range(5):
        scn = episode_scenario(spec, draw_params(spec, i))
        assert spec.base.safe.contains(np.array(scn.x0))
