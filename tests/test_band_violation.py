"""An observation outside the band the planner used, on the MuJoCo boat with both loggers:
a gust of the river's current (+1.5 m/s for one step, about five times the band's
half-width) that the GP's band did not allow.

The guarantees computed under that band rest on an assumption the observation falsified,
so the run drops them (``SafeController.void``): the certificate in force and any goal
plan. Until a plan certified under the new band is in force, fallback steps count as
uncertified and say why, and the summary names the first violation. Measured before the
change, the same run reported all of its fallback steps as certified.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest

import safemm.loop as loop_mod
from safemm.cli import summary_line
from safemm.logging.replay import read_run
from safemm.loop import SAFETY, build_episode
from safemm.scenario import load_scenario

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _fake_run import rrd_verify
from _logged_run import run_logged

GUST_STEP = 3
GUST = 1.5  # m/s of extra current along x, for one step
STEPS = 16
_REAL_PLANT = loop_mod.make_scenario_plant


def _gusty_plant(scn, system):
    """The scenario's MuJoCo boat, its current raised by :data:`GUST` during step
    :data:`GUST_STEP` (a physical force on the hull: the plant's own water model)."""
    plant = _REAL_PLANT(scn, system)
    current, step = plant.current, plant.step
    done = {"steps": 0}

    def gusty(z):
        c = np.asarray(current(z), float)
        return c + GUST if done["steps"] == GUST_STEP else c

    def counted(u):
        out = step(u)
        done["steps"] += 1
        return out

    plant.current, plant.step = gusty, counted
    return plant


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    scn = dataclasses.replace(load_scenario("boat"), name="boat_gust")
    folder = tmp_path_factory.mktemp("band_violation")
    rrd, mcap = folder / "run.rrd", folder / "run.mcap"
    summary, records, _ = run_logged(
        scn, rrd, mcap, STEPS,
        [(loop_mod, "make_scenario_plant", _gusty_plant)],
        "test-band-violation")
    return summary, records, rrd, mcap


def test_the_gust_is_seen_outside_the_band_and_named_in_the_summary(run):
    summary, recs, _, _ = run
    assert recs[GUST_STEP].band_violation
    assert not any(r.band_violation for r in recs[:GUST_STEP])
    assert any(e.startswith("BAND:") and "dropped" in e for e in recs[GUST_STEP].events)
    assert summary["band_violations"] >= 1
    assert summary["first_band_violation_step"] == GUST_STEP
    line = summary_line(summary)
    assert f"from step {GUST_STEP}" in line and "band assumption failed" in line


def test_no_fallback_step_after_it_claims_the_dropped_certificate(run):
    summary, recs, _, _ = run
    assert recs[GUST_STEP].return_certified in (True, None)  # planned under the old band
    after = []
    for r in recs[GUST_STEP + 1:]:
        if r.mode != "fallback":
            break  # a plan certified under the new band (or a goal plan) is in force
        after.append(r)
    assert after, "no fallback step followed the gust: the path is not driven"
    assert all(r.return_certified is False for r in after)
    reasons = summary["uncertified_fallback_reasons"]
    dropped = [k for k in reasons if "outside the band" in k and "dropped" in k]
    assert dropped and reasons[dropped[0]] >= len(after)
    assert summary["uncertified_fallback_steps"] >= len(after)


def test_the_run_is_logged_with_the_violation(run):
    summary, recs, rrd, mcap = run
    rc, out = rrd_verify(rrd)
    assert rc == 0, out
    back = read_run(mcap)
    assert not back.truncated and len(back.steps) == len(recs)
    assert any(e.startswith("BAND:") for e in back.steps[GUST_STEP][0].events)
    assert int(back.metadata["summary"]["first_band_violation_step"]) == GUST_STEP


def test_void_drops_a_goal_plan_and_the_certificate():
    ep = build_episode(load_scenario("boat_ode"))
    ctl = ep.controller
    assert ctl.certificate is not None
    ctl.plan, ctl.committed = [np.zeros(2)] * ctl.planner.horizon, True
    ctl.void("an observation outside the band dropped the certificate in force")
    assert ctl.certificate is None and not ctl.committed
    assert ctl.plan == [SAFETY] * ctl.planner.horizon
    ep.plant.close()
