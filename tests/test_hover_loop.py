"""The quadrotor's station return sets (``[safety] returns = "stations"``,
:mod:`safemm.hover`) in the loop, on the ODE and the MuJoCo plant, with both loggers.

Every solve and station step is refused, so the run falls back from its first step: the certificate in
force is the start's (the vehicle starts at rest at its station's trim, with a GP whose
band is narrow enough for a certified hover set), the loop applies *that certificate's*
hover law, and every step's prediction is the set's box. Checked per plant: no unsafe
entry, every step certified and contained, positive thrust, the ``.rrd`` verified and the
MCAP read back with a record per step."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest

from safemm import climb as climb_module
from safemm.hover import HoverLaw, StationCertifier
from safemm.logging.replay import read_run
from safemm.loop import build_episode
from safemm.planner import Planner
from safemm.scenario import load_scenario

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _fake_run import rrd_verify
from _logged_run import run_logged

STEPS = 6


def _scenario(name: str):
    s = load_scenario(name)
    s = dataclasses.replace(s, name=f"{name}_stations",
                            gp=dataclasses.replace(s.gp, sigma_n=0.001),
                            safety=dataclasses.replace(s.safety, certify=True,
                                                       returns="stations"))
    ep = build_episode(s)
    ep.plant.close()
    w = ep.gp.predict(np.array([[-1.0]]))[0][0]
    trim = float(np.arctan2(w[0], s.system_obj().params.a_g - w[1]))
    return dataclasses.replace(s, x0=(-3.0, 0.0, -1.0, 0.0, trim, 0.0))


@pytest.fixture(scope="module", params=["quad_paper", "quad"])
def run(request, tmp_path_factory):
    scn = _scenario(request.param)
    folder = tmp_path_factory.mktemp("hover_loop")
    rrd, mcap = folder / "run.rrd", folder / "run.mcap"
    real_solve = Planner.solve

    def refuse(self, *a, **kw):
        res = real_solve(self, *a, **kw)
        return dataclasses.replace(res, feasible=False, status="infeasible",
                                   violation=max(res.violation, 1.0))

    summary, records, laws = run_logged(
        scn, rrd, mcap, STEPS, [(Planner, "solve", refuse),
         # no station step or climb either (tests/test_station_steps.py drives those): the
         # fallback
         (StationCertifier, "advance", lambda self, *a, **kw: (None, "refused")),
         (climb_module, "climb", lambda *a, **kw: (None, "refused"))],
        f"test-hover-loop-{request.param}")
    return scn, summary, records, laws, rrd, mcap


def test_station_fallback_applies_the_certificates_law_and_stays_in_its_set(run):
    scn, s, recs, laws, _, _ = run
    assert not s["interrupted"] and "error" not in s
    assert s["steps"] == len(recs) == STEPS
    assert s["fallback_steps"] == STEPS
    assert s["uncertified_fallback_steps"] == 0
    assert all(r.return_certified for r in recs)
    assert s["unsafe_entries"] == 0 and s["safe"] is True
    # every step predicted by the station's set, and the plant inside it
    assert all(r.containment_checked for r in recs)
    assert s["containment"]["violations"] == 0
    # the law applied is the start certificate's station law, not the scenario's pi_safe
    assert all(isinstance(a, HoverLaw) for a in laws)
    assert {a.station for a in laws} == {(scn.x0[0], scn.x0[2])}
    # a physical thrust: positive at every state the plant passed through
    for r, a in zip(recs, laws):
        u = a.act(r.plant_path)
        assert np.all(u[:, 0] > 0), r.k


def test_station_fallback_is_logged(run):
    _, s, recs, _, rrd, mcap = run
    rc, out = rrd_verify(rrd)
    assert rc == 0, out
    back = read_run(mcap)
    assert not back.truncated
    assert len(back.steps) == len(recs)
    assert int(back.metadata["summary"]["fallback_steps"]) == s["fallback_steps"]
