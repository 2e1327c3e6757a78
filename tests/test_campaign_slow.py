"""A bigger campaign (slow: ``python -m pytest -m slow tests/test_campaign_slow.py``): 40
full episodes of the built-in car_paper campaign on 2 local Ray workers, then the report.
The claim checked is the safety one: no unsafe entry and no containment violation."""

from pathlib import Path

import pytest

from safemm.campaign.report import write_report
from safemm.campaign.results import ResultStore
from safemm.campaign.runner import run_campaign
from safemm.campaign.spec import load_spec

pytestmark = pytest.mark.slow


def test_forty_episodes_of_the_car_paper_campaign(tmp_path):
    import dataclasses

    spec = load_spec(Path(__file__).resolve().parents[1] / "campaigns" / "car_paper.toml")
    spec = dataclasses.replace(spec, episodes=40)
    run = run_campaign(spec, tmp_path, workers=2, progress=False)
    assert run.ran == 40 and run.errors == 0
    rows = ResultStore(tmp_path).read().to_pylist()
    assert sum(r["unsafe_entries"] for r in rows) == 0
    assert sum(r["containment_violations"] for r in rows) == 0
    _, s = write_report(tmp_path)
    print(f"\ncar_paper x40: success {s['success']}, planning {s['planning_s']}")
    assert s["safety"]["k"] == 40
