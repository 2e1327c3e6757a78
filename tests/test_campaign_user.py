"""Campaigns of user systems (issue 21): a declared system with its law generated
(``controller = "auto"``) serves truths drawn from the GP prior and its base truth; a
worker's failed warm-up is one line."""

import dataclasses
from pathlib import Path

import pytest

from safemm.campaign.runner import _root_cause
from safemm.campaign.spec import CampaignSpecError, load_spec, spec_from_dict

AUTO = Path(__file__).parent / "scenarios" / "auto"


def test_a_declared_system_serves_gp_prior_truths():
    spec = load_spec(AUTO / "campaign.toml")
    assert spec.truth.kind == "gp_prior" and spec.base.safety.controller == "auto"
    assert spec.episodes == 50


def test_a_truth_kind_a_user_plant_cannot_serve_is_named_with_the_choices():
    data = {"scenario": "boat", "campaign": {"name": "b", "episodes": 2,
                                             "truth": {"kind": "gp_prior"}}}
    with pytest.raises(CampaignSpecError, match=r"does not serve the boat on the 'mujoco' "
                                                r"plant; use one of \['base'\]"):
        spec_from_dict(data)


def test_a_remote_traceback_is_reduced_to_its_error_line():
    text = ("ray::Worker.__init__() (pid=1, ip=1)\n  File \"x.py\", line 3, in f\n    g()\n"
            "ValueError: truth = 'data' needs [truth_data]\n\nDuring handling...\n"
            "RuntimeError: worker died\n")
    assert _root_cause(RuntimeError(text)) == "RuntimeError: worker died"
    assert _root_cause(RuntimeError("a\nValueError: bad\n  tail")) == "ValueError: bad"


@pytest.mark.slow
def test_an_episode_of_a_declared_system_with_a_prior_truth_runs():
    from safemm.campaign.episodes import run_episode

    spec = load_spec(AUTO / "campaign.toml")
    spec = dataclasses.replace(spec, base=dataclasses.replace(spec.base, max_steps=3))
    row = run_episode(spec, 0)
    assert row["status"] == "ok", row["error"]
    assert row["unsafe_entries"] == 0


@pytest.mark.slow
def test_a_worker_warms_up_a_declared_system_whose_truth_is_data(tmp_path):
    """The warm-up builds the scenario's own plant: a user system with ``truth = "data"``
    (it crashed on a plant without a truth)."""
    from safemm.campaign.runner import EpisodeWorker
    from safemm.campaign.spec import spec_payload

    text = (AUTO / "drag_di.toml").read_text().replace('truth = "systems.py:force"',
                                                       'truth = "data"')
    text += ('\n[truth_data]\nkind = "grid"\naxes = [[-2.0, 0.0, 2.0, 5.0]]\n'
             'values = [[0.1], [0.0], [-0.1], [0.2]]\n')
    (tmp_path / "systems.py").write_text((AUTO / "systems.py").read_text())
    (tmp_path / "di.toml").write_text(text)
    spec = spec_from_dict({"scenario": "di.toml", "overrides": {"max_steps": 2},
                           "campaign": {"name": "d", "episodes": 2}}, base_dir=tmp_path)
    worker = EpisodeWorker(spec_payload(spec))
    assert worker.warmup_s > 0
