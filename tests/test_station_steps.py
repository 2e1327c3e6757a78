"""Station steps (:meth:`safemm.hover.StationCertifier.advance`): the quadrotor's return
sets move with it. With a goal above and no goal plan found, each step the controller holds
the vehicle by the law of a station nearer the goal whose certified invariant set holds the
measured state, so every step after the first has a certified return.

Driven on the ODE and the MuJoCo plant with both loggers, under a constant wind (the point
is the mechanism, not the wind's shape) and ``gp.novelty = 0.2``, so that the GP keeps the
observations of each new altitude. Checked: the station climbs, every step after the first
is certified and inside its predicted set, no unsafe entry, positive thrust on every state
the plant passed through, and the logs read back. The unit tests check what a step
returns, and that no step is taken when none is certified."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest

from safemm import climb as climb_module
from safemm.box import Box
from safemm.hover import HoverLaw, StationCertifier
from safemm.logging.replay import read_run
from safemm.loop import _bound_for, build_episode
from safemm.planner import Planner
from safemm.scenario import load_scenario

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _fake_run import rrd_verify
from _logged_run import run_logged

HERE = Path(__file__).resolve().parent

STEPS = 12


def _scenario(name: str, climb: bool = False):
    s = load_scenario(name)
    return dataclasses.replace(
        s, name=f"{name}_station_steps", truth=f"{HERE / '_const_wind.py'}:wind",
        gp=dataclasses.replace(s.gp, novelty=0.2),
        safety=dataclasses.replace(s.safety, certify=True, returns="stations", climb=climb))


def _logged(name, climb, tmp_path_factory, extra=()):
    scn = _scenario(name, climb)
    folder = tmp_path_factory.mktemp("station_steps")
    rrd, mcap = folder / "run.rrd", folder / "run.mcap"
    real_solve = Planner.solve

    def no_goal(self, x, bound, mode, *a, **kw):
        # no goal plan (the goal is 10 m up; a plan found early would end the run)
        res = real_solve(self, x, bound, mode, *a, **kw)
        if mode == "goal":
            res = dataclasses.replace(res, feasible=False, status="infeasible",
                                      violation=max(res.violation, 1.0))
        return res

    summary, records, laws = run_logged(
        scn, rrd, mcap, STEPS, [(Planner, "solve", no_goal), *extra],
        f"test-station-steps-{name}-{'climb' if climb else 'hover'}")
    return scn, summary, records, laws, rrd, mcap


@pytest.fixture(scope="module", params=["quad_paper", "quad"])
def run(request, tmp_path_factory):
    return _logged(request.param, False, tmp_path_factory)


@pytest.fixture(scope="module", params=["quad_paper", "quad"])
def climbing(request, tmp_path_factory):
    return _logged(request.param, True, tmp_path_factory)


CLIMBS = 7


@pytest.fixture(scope="module", params=["quad_paper", "quad"])
def braking(request, tmp_path_factory):
    """Climbs certified for the first ``CLIMBS`` steps, then refused (and station steps
    too, and the explore MPC): the certificate in force goes on, braking and holding."""
    real = climb_module.climb
    calls = {"n": 0}

    def climb(*a, **kw):
        calls["n"] += 1
        return real(*a, **kw) if calls["n"] <= CLIMBS else (None, "refused")

    def refuse(self, *a, **kw):
        return None, "refused"

    return _logged(request.param, True, tmp_path_factory,
                   [(climb_module, "climb", climb), (StationCertifier, "advance", refuse)])


def test_a_refused_climb_falls_back_on_the_certified_brake_and_hold(braking):
    """Algorithm 1's fallback through a climb: once no new climb is certified, the law of
    the certificate in force goes on (its braking leg, then its hold), every step
    certified and inside its predicted set, and the vehicle comes to rest."""
    scn, s, recs, laws, _, _ = braking
    assert not s["interrupted"] and "error" not in s
    assert s["steps"] == len(recs) == STEPS
    modes = [r.mode for r in recs]
    tail = len(modes) - max(k for k, m in enumerate(modes) if m == "explore") - 1
    assert tail >= STEPS - CLIMBS - 1
    assert all(r.return_certified for r in recs[1:])
    assert all(r.containment_checked for r in recs[1:])
    assert s["containment"]["violations"] == 0
    assert s["unsafe_entries"] == 0 and s["safe"] is True
    tracking = [a for a in laws if not isinstance(a, HoverLaw)]
    # the fallback steps apply the last climb's law, its clock running on
    last = tracking[-1]
    assert all(a.law is last.law for a in tracking[-tail - 1:])
    assert [a.t0 for a in tracking[-tail - 1:]] == pytest.approx(
        [scn.h * k for k in range(tail + 1)])
    assert abs(recs[-1].x_next[3]) < 0.1  # at rest at the end


@pytest.fixture(scope="module")
def holding(tmp_path_factory):
    """Climbs whose every acceleration is refused: only the rest candidate is certified,
    so each climb holds the vehicle where it is."""
    real_carried, real_chain = climb_module._chain_carried, climb_module._chain

    def refused(real):
        def chain(sc, bound, x, p0, v0, a, h, brakes):
            if np.any(a):
                return None, "the test refuses every acceleration"
            return real(sc, bound, x, p0, v0, a, h, brakes)
        return chain

    return _logged("quad_paper", True, tmp_path_factory,
                   [(climb_module, "_chain_carried", refused(real_carried)),
                    (climb_module, "_chain", refused(real_chain))])


def test_a_run_that_only_holds_says_why_in_its_summary(holding):
    """Certified on every step but standing still: the summary counts the steps that only
    hold, with why the climb nearest the goal was refused, and its one line says so."""
    from safemm.cli import summary_line

    scn, s, recs, _, _, _ = holding
    assert not s["interrupted"] and s["safe"] is True
    assert all(r.return_certified for r in recs[1:])
    held = [r for r in recs if r.mode == "explore"]
    assert len(held) >= STEPS - 2
    assert s["held_steps"] == len(held)
    assert s["held_reasons"] == {
        "the climb nearest the goal was refused: the test refuses every acceleration":
            len(held)}
    line = summary_line(s)
    assert "did not reach the goal" in line
    assert (f"held its station on {len(held)} steps, why: the climb nearest the goal was "
            "refused: the test refuses every acceleration") in line
    assert abs(recs[-1].x_next[2] - scn.x0[2]) < 0.1
    assert all("holding: the climb nearest the goal was refused: the test refuses every "
               "acceleration" in r.events for r in held)


def test_stations_climb_with_a_certified_return_on_every_step(run):
    scn, s, recs, laws, _, _ = run
    assert not s["interrupted"] and "error" not in s
    assert s["steps"] == len(recs) == STEPS
    # the start is off its trim (at rest, level): only its own step is uncertified
    assert s["uncertified_fallback_steps"] <= 1
    assert all(r.return_certified for r in recs[1:])
    steps = [r for r in recs if any("station step to" in e for e in r.events)]
    assert len(steps) >= STEPS // 2
    assert all(r.mode == "explore" for r in steps)
    stations = [a.station for a in laws if isinstance(a, HoverLaw)]
    assert stations[-1][1] > scn.x0[2] + 0.1  # climbed
    assert recs[-1].x_next[2] > scn.x0[2] + 0.05
    assert s["unsafe_entries"] == 0 and s["safe"] is True
    assert all(r.containment_checked for r in recs[1:])
    assert s["containment"]["violations"] == 0
    for r, a in zip(recs, laws):
        assert isinstance(a, HoverLaw)
        u = a.act(r.plant_path)
        assert np.all(u[:, 0] > 0), r.k
        # upright: within the set's roll of the trim
        assert np.all(np.abs(r.plant_path[:, 4] - a.trim) < a.design.phi_max), r.k


def test_climbs_track_a_moving_reference_with_a_certified_return_on_every_step(climbing):
    """With ``[safety] climb`` (the default) the station moves at speed
    (:mod:`safemm.climb`): every step after the first is a certified climb, every state is
    inside its predicted set, the thrust is positive and the roll within ``phi_max`` of the
    leg's trim on every state the plant passed through, and it climbs faster than the
    station steps of the same scenario."""
    scn, s, recs, laws, _, _ = climbing
    assert not s["interrupted"] and "error" not in s
    assert s["steps"] == len(recs) == STEPS
    assert s["uncertified_fallback_steps"] <= 1
    assert all(r.return_certified for r in recs[1:])
    climbs = [r for r in recs if any(e.startswith("climb:") for e in r.events)]
    assert len(climbs) >= STEPS - 2 and all(r.mode == "explore" for r in climbs)
    assert s["unsafe_entries"] == 0 and s["safe"] is True
    assert all(r.containment_checked for r in recs[1:])
    assert s["containment"]["violations"] == 0
    for r, a in zip(recs, laws):
        if isinstance(a, HoverLaw):  # the start station's law, or a station step's
            continue
        law = a.law
        ts = a.t0 + np.linspace(0.0, scn.h, len(r.plant_path))
        for x, t in zip(r.plant_path, ts):
            u = law.act_at(x[None], t)[0]
            assert u[0] > 0, r.k
            assert abs(x[4] - law.leg_at(t).law.trim) < law.design.phi_max, r.k
    # measured: 0.48-0.51 m in the 12 steps, and 0.28-0.30 m/s over the last 4 (the
    # station steps of the same runs: 0.27 m, 0.10 m/s)
    assert recs[-1].x_next[2] > scn.x0[2] + 0.4
    assert (recs[-1].x_next[2] - recs[-5].x_next[2]) / (4 * scn.h) > 0.2


def test_station_steps_are_logged(run):
    _, s, recs, _, rrd, mcap = run
    rc, out = rrd_verify(rrd)
    assert rc == 0, out
    back = read_run(mcap)
    assert not back.truncated
    assert len(back.steps) == len(recs)
    assert int(back.metadata["summary"]["return_certified_steps"]) == s["return_certified_steps"]
    assert sum(r.mode == "explore" for r, _ in back.steps) == s["modes"]["explore"]
    assert [r.solver_status for r, _ in back.steps] == [r.solver_status for r in recs]


@pytest.fixture(scope="module")
def hovering():
    """An episode of ``quad_paper`` under the constant wind, its bound, its certifier, and
    a state at rest at the trim of its start station."""
    scn = _scenario("quad_paper")
    ep = build_episode(scn)
    ep.plant.close()
    law = ep.controller.safety
    return ep, _bound_for(ep), ep.certifier, law.equilibrium


def test_a_station_step_holds_the_state_and_nears_the_goal(hovering):
    ep, bound, cert, x = hovering
    here = (x[0], x[2])
    c, why = cert.advance(bound, x, here, ep.planner.goal)
    assert c is not None, why
    law = c.controller
    assert isinstance(law, HoverLaw)
    assert law.station != here
    assert law.station[1] > here[1]  # the goal is above
    # the state lies in the new station's set, and the set's box holds it
    assert c.final.contains(x)
    assert np.all(c.lo[0] <= x) and np.all(x <= c.hi[0])


def test_no_station_step_when_none_is_certified(hovering):
    ep, bound, cert, x = hovering
    here = (x[0], x[2])
    # a state far off the trim (rolled by 1 rad) lies in no station's set
    far = x.copy()
    far[4] += 1.0
    c, why = cert.advance(bound, far, here, ep.planner.goal, held=False)
    assert c is None and "no station nearer the goal holds the state" in why
    # at a goal it already holds, no step is taken
    inside = Box(np.array([-10.0, -1.0, -10.0, -1.0, -np.pi, -np.pi]),
                 np.array([10.0, 1.0, 10.0, 1.0, np.pi, np.pi]))
    c, why = cert.advance(bound, x, here, inside)
    assert c is None and "goal box already" in why
    with pytest.raises(ValueError, match="finite state"):
        cert.advance(bound, np.full(6, np.nan), here, ep.planner.goal)


@pytest.mark.parametrize("text, expect", [("0.2", 0.2), ('"none"', None), ("1", 1.0)])
def test_gp_novelty_is_read_from_the_scenario_file(tmp_path, text, expect):
    src = (Path(__file__).resolve().parents[1] / "safemm" / "scenarios" / "quad_paper.toml")
    body = src.read_text().replace('bound = "certified"', f'bound = "certified"\nnovelty = {text}')
    path = tmp_path / "q.toml"
    path.write_text(body)
    assert load_scenario(path).gp.novelty == expect
    ep = build_episode(load_scenario(path))
    ep.plant.close()
    assert ep.gp.novelty == expect


def test_gp_novelty_refuses_a_word_it_does_not_know(tmp_path):
    from safemm.scenario import ScenarioError

    src = (Path(__file__).resolve().parents[1] / "safemm" / "scenarios" / "quad_paper.toml")
    body = src.read_text().replace('bound = "certified"', 'bound = "certified"\nnovelty = "all"')
    path = tmp_path / "q.toml"
    path.write_text(body)
    with pytest.raises(ScenarioError, match="gp.novelty = 'all'"):
        load_scenario(path)
