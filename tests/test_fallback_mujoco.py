"""Algorithm 1's fallback branch (line 11) on the real MuJoCo plants, from hard states.

Every solve is refused (the real result with ``feasible=False``) from a given step on, so
the controller shifts its saved plan and then runs ``pi_safe`` for the rest of the run:
the car's brake (``a = -v / h`` held a step) and the quadrotor's station keeping (a
feedback law the plant samples every physics step). Each case runs once, with both
loggers writing to files (rerun in strict mode, camera frames when the plant can render);
the tests then check, per case: no exception, no unsafe entry, no containment violation,
fallback steps taken, the ``.rrd`` verified by ``rerun rrd verify`` and the MCAP read
back with one step record per executed step.

Measured findings are marked ``xfail(strict=True)`` on the single property that fails,
with the measurement in the reason; every other property of those cases is still asserted.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import rerun as rr

from safemm.box import Box
from safemm.logging import McapLogger, RerunLogger, default_blueprint
from safemm.logging.replay import read_run
from safemm.loop import build_episode, run_scenario
from safemm.planner import Planner
from safemm.scenario import load_scenario

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _fake_run import assert_record_equal, mcap_messages, rrd_entities, rrd_rows, rrd_verify

TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class Case:
    scenario: str
    x0: tuple[float, ...]
    shift: bool
    """False: every solve is refused from step 0 (``Pi_0``: only safety actions). True:
    from the step after the first explore step (its plan is shifted, then pi_safe)."""
    steps: int
    logged: bool = True
    frames: bool = False
    """Camera frames too, if the plant can render (about 0.3-0.7 s a frame in software
    EGL: one case per plant, to keep the file's runtime small)."""


CASES = {
    # car (X, Y, psi, v): safe box X in [-2, 0], |Y| <= 5, |v| <= 5; obstacle
    # [0.5, 2] x [2, 3.5], walls |Y| >= 5
    # at 4.8 m/s straight at the obstacle 2.5 m ahead: the brake from the start
    "car_obstacle_brake": Case("car", (-2.0, 2.75, 0.0, 4.8), False, 10),
    # at 4.8 m/s, 0.7 m from the wall, heading 0.3 rad towards it: the brake from the start
    "car_wall_brake": Case("car", (-1.0, 4.3, 0.3, 4.8), False, 10),
    # the same starts, refused after the first explore step (step 1 here: step 0 finds no
    # plan and brakes): its plan is shifted for three steps, then the brake runs
    "car_obstacle_shift": Case("car", (-2.0, 2.75, 0.0, 4.8), True, 10, frames=True),
    "car_wall_shift": Case("car", (-1.0, 4.3, 0.3, 4.8), True, 10),
    # quadrotor (y, vy, z, vz, theta, omega): safe box |y| <= 5, z in [-2, 0]; pillars
    # |y| in [5, 6] for z in [-1, 10]; the wind pushes towards +y
    # 0.7 m from the left pillar, tilted 0.5 rad (accelerating towards it)
    "quad_tilted_at_pillar": Case("quad", (-4.3, 0.0, -0.5, 0.0, 0.5, 0.0), False, 14),
    # 0.7 m from the left pillar, tilted towards it, vy 2.5 m/s away, climbing at 2.5 m/s
    "quad_fast_tilted": Case("quad", (-4.3, 2.5, -0.5, 2.5, 0.5, 0.0), False, 14,
                             frames=True),
    # 0.7 m from the right pillar, drifting towards it at 1 m/s, descending at 2.5 m/s,
    # theta = 2 pi - 0.07 (must behave as -0.07: quad_unwrapped, not logged)
    "quad_wrapped": Case("quad", (4.3, 1.0, -0.5, -2.5, TWO_PI - 0.07, 0.0), False, 14),
    "quad_unwrapped": Case("quad", (4.3, 1.0, -0.5, -2.5, -0.07, 0.0), False, 14,
                           logged=False),
    # 0.7 m from the right pillar, level, drifting towards it at 1 m/s: stopping needs a
    # tilt of about 0.16 rad (1 m/s over 0.7 m against ~0.9 m/s^2 of wind)
    "quad_drift_to_pillar": Case("quad", (4.3, 1.0, -0.5, 0.0, 0.0, 0.0), False, 14),
    # 0.7 m from the right pillar at 3 m/s towards it, climbing at 3 m/s, tilted -0.5:
    # an explore step, then its plan is shifted for four steps, then pi_safe
    "quad_fast_shift": Case("quad", (4.3, 3.0, -1.0, 3.0, -0.5, 0.0), True, 14),
}
LOGGED = [name for name, c in CASES.items() if c.logged]
CAR = [name for name in LOGGED if CASES[name].scenario == "car"]
QUAD = [name for name in LOGGED if CASES[name].scenario == "quad"]
SHIFTED = [name for name in LOGGED if CASES[name].shift]

UNSAFE_FINDINGS: dict[str, str] = {}
"""Cases measured to enter an unsafe box (none since the hover target keeps its
distance from the obstacles: from (4.3, 1.0, -0.5, 0, 0, 0) the vehicle now turns at
y = 4.997 m, 3 mm before the pillar)."""


def _can_render() -> bool:
    from safemm.loop import make_scenario_plant

    scn = load_scenario("car")
    plant = make_scenario_plant(scn, scn.system_obj())
    try:
        plant.reset(np.array(scn.x0, float))
        frame = plant.render()
        return frame is not None and np.asarray(frame).ndim == 3
    except Exception:
        return False
    finally:
        plant.close()


@dataclass
class Run:
    case: Case
    summary: dict
    records: list
    rrd: Path | None
    mcap: Path | None
    frames: bool
    refused_from: int | None
    """The first step whose solves were refused (None: no explore step to shift)."""


def _run(name: str, case: Case, folder: Path, frames: bool) -> Run:
    scn = dataclasses.replace(load_scenario(case.scenario), x0=case.x0)
    if case.scenario == "car":
        # a goal box the braking car cannot stop in by chance (X in [5, 7], |v| <= 1.5
        # would end a run whose shifted plan heads there)
        lo, hi = scn.goal.lo.copy(), scn.goal.hi.copy()
        lo[[0, 1, 3]], hi[[0, 1, 3]] = (6.95, -0.05, -0.01), (7.0, 0.05, 0.01)
        scn = dataclasses.replace(scn, goal=Box(lo, hi))
    real_solve = Planner.solve
    state = {"refuse": not case.shift, "from": 0 if not case.shift else None}

    def solve(self, *a, **kw):
        res = real_solve(self, *a, **kw)
        if state["refuse"]:
            return dataclasses.replace(res, feasible=False, status="infeasible",
                                       violation=max(res.violation, 1.0))
        return res

    records: list = []

    def on_step(rec):
        records.append(rec)
        if rec.mode == "explore" and not state["refuse"]:
            state["refuse"], state["from"] = True, rec.k + 1

    rrd = folder / f"{name}.rrd" if case.logged else None
    mcap = folder / f"{name}.mcap" if case.logged else None

    def loggers(info, gp0):
        if not case.logged:
            return []
        rec = rr.RecordingStream(f"test-fallback-mujoco-{name}")
        rec.save(str(rrd), default_blueprint=default_blueprint(info, gp0))
        return [RerunLogger(rec, frames=frames), McapLogger(mcap, frames=frames)]

    strict = rr.strict_mode()
    rr.set_strict_mode(True)
    try:
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(Planner, "solve", solve)
            summary = run_scenario(scn, loggers=loggers, steps=case.steps, progress=False,
                                   frames=frames and case.logged, on_step=on_step)
    finally:
        rr.set_strict_mode(strict)
    return Run(case, summary, records, rrd, mcap, frames and case.logged, state["from"])


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Each case run once, on first use (``runs(name)``)."""
    folder = tmp_path_factory.mktemp("fallback_mujoco")
    frames = _can_render()
    done: dict[str, Run] = {}

    def get(name: str) -> Run:
        if name not in done:
            done[name] = _run(name, CASES[name], folder, frames and CASES[name].frames)
        return done[name]

    return get


def _unsafe_steps(run: Run) -> list[tuple[int, int]]:
    """``(step, unsafe box index)`` of every path point inside an unsafe box."""
    unsafe = load_scenario(run.case.scenario).unsafe
    out = []
    for r in run.records:
        for i, b in enumerate(unsafe):
            if np.any(np.all((r.plant_path >= b.lo) & (r.plant_path <= b.hi), axis=1)):
                out.append((r.k, i))
    return out


def _maybe_xfail(name: str, findings: dict) -> list:
    if name in findings:
        return [pytest.mark.xfail(reason=findings[name], strict=True)]
    return []


def scn_safe(case):
    return load_scenario(case.scenario).safe


@pytest.mark.parametrize("name", LOGGED)
def test_forced_fallback_runs_to_the_end_and_is_logged(runs, name):
    run = runs(name)
    s, recs, case = run.summary, run.records, run.case
    assert not s["interrupted"] and "error" not in s
    assert s["steps"] == len(recs) > 0
    assert s["fallback_steps"] > 0
    modes = [r.mode for r in recs]
    assert run.refused_from is not None, f"no explore step to shift: {modes}"
    assert set(modes[run.refused_from:]) == {"fallback"}, modes
    assert s["fallback_steps"] == modes.count("fallback")
    # the summary says on how many fallback steps Assumption 1 was taken on trust
    uncertified = sum(r.mode == "fallback" and not r.return_certified for r in recs)
    assert s["uncertified_fallback_steps"] == uncertified
    if not load_scenario(case.scenario).safety.certify:
        assert uncertified == s["fallback_steps"]
    assert s["outside_safe_steps"] == sum(not scn_safe(case).contains(r.x_next) for r in recs)
    # pi_safe ran for many steps after the saved plan's remaining actions
    shifted = (load_scenario(case.scenario).horizon - 1) if case.shift else 0
    assert len(recs) - run.refused_from - shifted >= 5, modes
    for r in recs:
        assert np.all(np.isfinite(r.x_next)) and r.plant_path.shape[1] == len(case.x0)
        np.testing.assert_allclose(r.plant_path[-1], r.x_next)

    rc, out = rrd_verify(run.rrd)
    assert rc == 0, out
    for part in ("tube", "predicted"):  # one row a step, a Clear where nothing is drawn
        rows = [r for r in rrd_rows(run.rrd, f"scene/{part}") if r["step"] is not None]
        assert [r["step"] for r in rows] == list(range(len(recs))), part
    predicted = {r["step"]: r for r in rrd_rows(run.rrd, "scene/predicted")}
    for r in recs:
        assert ("Boxes2D:half_sizes" in predicted[r.k]) == r.containment_checked, r.k

    mrun = read_run(run.mcap)
    assert not mrun.truncated
    assert len(mrun.steps) == len(recs) == len(mcap_messages(run.mcap, "/run/record"))
    assert [r.k for r, _ in mrun.steps] == list(range(len(recs)))
    for live, (back, _) in zip(recs, mrun.steps):
        assert_record_equal(back, dataclasses.replace(live, frame=None))
    assert int(mrun.metadata["summary"]["fallback_steps"]) == s["fallback_steps"]
    if run.frames:
        assert all(r.frame is not None for r in recs)
        assert sorted(mrun.frames) == list(range(len(recs)))
        assert rrd_entities(run.rrd)["camera"]["rows"] == len(recs)


@pytest.mark.parametrize(
    "name", [pytest.param(n, marks=_maybe_xfail(n, UNSAFE_FINDINGS)) for n in LOGGED]
)
def test_forced_fallback_never_enters_an_unsafe_box(runs, name):
    run = runs(name)
    s = run.summary
    hits = _unsafe_steps(run)
    first = next((r for r in run.records if r.unsafe_hit), None)
    detail = None if first is None else (first.k, first.x.tolist(), first.x_next.tolist())
    assert s["safe"] is True and s["unsafe_entries"] == 0, (hits, detail)
    assert hits == [] and not any(r.unsafe_hit for r in run.records)


@pytest.mark.parametrize("name", LOGGED)
def test_forced_fallback_keeps_every_prediction(runs, name):
    run = runs(name)
    missed = [(r.k, r.mode, (np.maximum(r.predicted_lo - r.x_next, 0)
                             + np.maximum(r.x_next - r.predicted_hi, 0)).tolist())
              for r in run.records if r.containment_checked and not r.contained]
    assert run.summary["containment"]["violations"] == 0, missed
    assert missed == []


@pytest.mark.parametrize("name", CAR)
def test_every_car_fallback_step_checks_containment(runs, name):
    """The brake is held a step, so every fallback step has a one-step prediction: the
    shifted plan's tube, or the brake's own rollout once the plan is spent."""
    run = runs(name)
    fb = [r for r in run.records if r.mode == "fallback"]
    assert fb, "no fallback step"
    assert all(r.containment_checked for r in fb), [r.k for r in fb if not r.containment_checked]
    for r in fb:
        assert np.all(np.isfinite(r.predicted_lo)) and np.all(r.predicted_lo <= r.predicted_hi)


@pytest.mark.parametrize("name", QUAD)
def test_quad_law_steps_carry_a_prediction_when_certified(runs, name):
    """With a certifier (or the loop's one-step predictor of the law) the law's fallback
    steps get a one-step prediction, the certificate's box or the law's own sound tube,
    where it can be computed (not, e.g., upside down or with the roll input soft-clipped),
    and the plant ends every such step inside it."""
    ep = build_episode(load_scenario("quad"))
    ep.plant.close()
    if ep.certifier is None and getattr(ep, "predictor", None) is None:
        pytest.skip("the quad scenario has [safety] certify = false and the loop no one-step "
                    "predictor of the law: its fallback steps carry no prediction")
    law = [r for r in runs(name).records if r.mode == "fallback" and r.tube_lo is None]
    assert law, "no step applied the law"
    # the last step of every run is the law near its hover point: it must have one
    assert law[-1].containment_checked, [r.k for r in law if not r.containment_checked]
    assert all(r.contained for r in law if r.containment_checked)


@pytest.mark.parametrize("name", SHIFTED)
def test_fallback_shifts_the_saved_plan_then_applies_pi_safe(runs, name):
    """Line 11: the last new plan's remaining actions are executed in order, then
    ``pi_safe`` (the brake: a = -v / h saturated, delta = 0)."""
    run = runs(name)
    recs, case = run.records, run.case
    assert run.refused_from is not None, f"no explore step: {[r.mode for r in recs]}"
    last = run.refused_from - 1
    assert recs[last].mode == "explore"
    assert all(r.mode == "fallback" for r in recs[last + 1:])
    saved = recs[last].plan_inputs
    horizon = len(saved)
    for i in range(1, horizon):
        np.testing.assert_allclose(recs[last + i].u, saved[i])
        assert recs[last + i].tube_lo is not None  # the shifted plan's tube
    scn = load_scenario(case.scenario)
    for r in recs[last + horizon:]:
        if case.scenario == "car":
            a = np.clip(-r.x[3] / scn.h, scn.input_box.lo[0], scn.input_box.hi[0])
            np.testing.assert_allclose(r.u, [a, 0.0])
        else:
            assert r.tube_lo is None  # the feedback law: no concrete action to roll out


def test_the_brake_stops_the_car_short_of_the_obstacle_and_the_wall(runs):
    ob, wall = runs("car_obstacle_brake"), runs("car_wall_brake")
    for run in (ob, wall):
        assert abs(run.records[-1].x_next[3]) < 1e-3  # at rest
    assert ob.records[-1].x_next[0] < 0.5  # the obstacle starts at X = 0.5
    assert max(p[1] for r in wall.records for p in r.plant_path) < 5.0  # the wall at Y = 5


def test_theta_near_two_pi_behaves_like_its_wrapped_value(runs):
    """The loop measures theta wrapped (``safemm.loop.wrap_state``), and the law wraps it
    too: from theta = 2 pi - 0.07 the quadrotor flies the run it flies from -0.07, which
    the records show in the same chart."""
    a, b = runs("quad_wrapped"), runs("quad_unwrapped")
    assert len(a.records) == len(b.records) == CASES["quad_wrapped"].steps
    assert a.records[0].x[4] == pytest.approx(b.records[0].x[4]) == pytest.approx(-0.07)
    for ra, rb in zip(a.records, b.records):
        np.testing.assert_allclose(ra.u, rb.u, atol=1e-6)
        np.testing.assert_allclose(ra.plant_path, rb.plant_path, atol=1e-6)
        assert np.all(np.abs(ra.x[4]) <= np.pi)
    assert a.summary["unsafe_entries"] == b.summary["unsafe_entries"]
