"""Campaigns: thousands of randomized episodes of a scenario on Ray, one Parquet row per
episode, and a report with exact confidence intervals.

    safemm campaign run campaigns/car_paper.toml --out docs/campaigns/car_paper
    safemm campaign report docs/campaigns/car_paper

Modules: :mod:`~safemm.campaign.spec` (the TOML spec), :mod:`~safemm.campaign.episodes`
(one episode's draws, scenario, plant and row), :mod:`~safemm.campaign.runner` (Ray),
:mod:`~safemm.campaign.results` (Parquet), :mod:`~safemm.campaign.stats`
(Clopper-Pearson), :mod:`~safemm.campaign.record` (re-runs with recordings),
:mod:`~safemm.campaign.report` (HTML), :mod:`~safemm.campaign.cli` (``safemm campaign``).
Truths as data (a drawn ice map painted into the MuJoCo car's road) are a plant concept:
:mod:`safemm.plants.truthdata`.
"""

from safemm.campaign.spec import CampaignSpec, CampaignSpecError, load_spec, spec_from_dict
from safemm.campaign.stats import clopper_pearson

__all__ = ["CampaignSpec", "CampaignSpecError", "load_spec", "spec_from_dict", "clopper_pearson"]
