"""Algorithm 1 in closed loop against the plants."""

import dataclasses

import numpy as np
import pytest

from safemm import Box
from safemm.loop import SAFETY, SafeController, run_scenario
from safemm.scenario import load_scenario

MODES = ("goal", "explore", "fallback")


def _check_records(records, scn):
    for r in records:
        assert r.mode in MODES
        assert r.plant_path.shape[1] == len(scn.x0)
        np.testing.assert_allclose(r.plant_path[-1], r.x_next)
        if r.containment_checked:
            assert np.all(r.predicted_lo <= r.predicted_hi)
        for b in scn.unsafe:
            assert not np.any(np.all((r.plant_path >= b.lo) & (r.plant_path <= b.hi), axis=1))


# quad_paper's budget is its max_steps: over planner seeds 0-39, 37 runs reach its goal
# (median 47 steps); the shipped seed 0 needs 86
@pytest.mark.parametrize("name, budget", [("car_paper", 30), ("quad_paper", 100)])
def test_paper_scenarios_reach_the_goal_safely(name, budget):
    scn = load_scenario(name)
    records = []
    s = run_scenario(scn, steps=budget, progress=False, on_step=records.append)
    print(f"\n{name}: {s}")
    assert s["reached_goal"], s
    assert s["unsafe_entries"] == 0
    assert s["containment"]["violations"] == 0 and s["containment"]["checked"] > 0
    # the explore phase is visible: the goal is not feasible from the first step
    assert s["modes"]["explore"] >= 1 and s["first_goal_step"] >= 1
    assert s["modes"]["goal"] >= 1
    assert scn.goal.contains(records[-1].x_next)
    _check_records(records, scn)
    # the learner got one observation per step at most
    assert s["gp_size"] <= len(scn.initial_observations) + s["steps"]


def test_fallback_branch_keeps_the_car_safe():
    """A band so wide that no plan is certified: every step falls back to the saved plan
    (Pi_0: all safety actions), the brake, and the car never enters an unsafe box."""
    scn = load_scenario("car_paper")
    scn = dataclasses.replace(scn, gp=dataclasses.replace(scn.gp, beta=2000.0),
                              x0=(-1.0, 0.0, 0.0, 20.0))
    records = []
    s = run_scenario(scn, steps=6, progress=False, on_step=records.append)
    assert s["modes"]["fallback"] == 6 and s["unsafe_entries"] == 0
    assert records[0].u[0] == pytest.approx(-20.0 / scn.h)  # a = -v / h, within U here
    assert abs(records[-1].x_next[3]) < 1e-6  # stopped
    assert scn.safe.contains(records[-1].x_next)
    assert all(r.containment_checked and r.contained for r in records)


def test_fallback_shifts_the_saved_plan_then_uses_the_safety_controller():
    """Explore once with a normal band, then make every problem infeasible: the saved
    explore plan is executed action by action (line 11), then pi_safe takes over."""
    scn = load_scenario("quad_paper")
    records = []
    state = {"k": 0}

    def on_step(rec):
        records.append(rec)

    from safemm import loop as L

    orig = L.Planner.solve

    def solve(self, x, bound, mode, **kw):
        res = orig(self, x, bound, mode, **kw)
        if state["k"] >= 2:  # after two steps nothing is feasible any more
            res = dataclasses.replace(res, feasible=False, status="infeasible")
        if mode == "explore":
            state["k"] += 1
        return res

    L.Planner.solve = solve
    try:
        s = run_scenario(scn, steps=10, progress=False, on_step=on_step)
    finally:
        L.Planner.solve = orig
    modes = [r.mode for r in records]
    assert modes[:2] == ["explore", "explore"] and set(modes[2:]) == {"fallback"}
    saved = records[1].plan_inputs
    for i in range(1, 5):  # the saved plan's remaining actions, in order
        np.testing.assert_allclose(records[1 + i].u, saved[i])
    # the safety feedback law drives steps 6-9: checked against its sound one-step tube
    # wherever that tube certifies (not from every state: a fast descent's may not)
    law_steps = records[6:]
    assert all(r.mode == "fallback" for r in law_steps)
    assert any(r.containment_checked for r in law_steps)
    assert all(r.contained for r in law_steps if r.containment_checked)
    assert s["unsafe_entries"] == 0
    assert s["containment"]["violations"] == 0


def test_controller_starts_from_all_safety_actions():
    scn = load_scenario("car_paper")
    from safemm.loop import build_episode

    ep = build_episode(scn)
    assert ep.controller.plan == [SAFETY] * scn.horizon
    assert isinstance(ep.controller, SafeController)


@pytest.mark.parametrize("name, budget", [("quad", 100), ("car", 30)])
def test_mujoco_scenarios_reach_the_goal_safely(name, budget):
    scn = load_scenario(name)
    s = run_scenario(scn, steps=budget, progress=False, frames=False)
    print(f"\n{name} (mujoco): {s}")
    assert s["plant"] == "mujoco"
    assert s["reached_goal"] and s["unsafe_entries"] == 0
    assert s["containment"]["violations"] == 0 and s["containment"]["checked"] > 0
    assert s["modes"]["explore"] >= 1


def test_interrupted_run_still_closes_loggers():
    scn = load_scenario("car_paper")
    events = []

    class Probe:
        def begin(self, info, gp):
            events.append("begin")

        def log_step(self, record, gp):
            events.append("step")
            if record.k == 1:
                raise KeyboardInterrupt

        def end(self, summary):
            events.append(("end", summary["interrupted"], summary["steps"]))

    with pytest.raises(KeyboardInterrupt):
        run_scenario(scn, loggers=[Probe()], steps=10, progress=False)
    assert events[0] == "begin" and events[-1][0] == "end" and events[-1][1] is True


def test_bad_step_limit():
    with pytest.raises(ValueError, match="step limit"):
        run_scenario(load_scenario("car_paper"), steps=0, progress=False)


def test_start_outside_the_safe_box_is_rejected():
    scn = load_scenario("car_paper")
    with pytest.raises(ValueError, match="x0"):
        dataclasses.replace(scn, x0=(3.0, 0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="goal"):
        dataclasses.replace(scn, goal=Box([3.2, -0.5, -1, -1], [4.3, 0.5, 1, 1]))


def test_a_plant_that_cannot_render_only_loses_the_frames():
    from safemm.loop import make_scenario_plant

    scn = load_scenario("car_paper")
    plant = make_scenario_plant(scn, scn.system_obj())

    def broken():
        raise RuntimeError("no EGL display")

    plant.render = broken
    records = []
    with pytest.warns(RuntimeWarning, match="no EGL display"):
        s = run_scenario(scn, plant=plant, steps=2, frames=True, progress=False,
                         on_step=records.append)
    assert s["steps"] == 2 and all(r.frame is None for r in records)


def test_explore_plans_end_in_the_terminal_box_when_one_is_given():
    term = Box([-4.5, -4.0, -2.0, -8.0, -1.0, -4.0], [4.5, 4.0, 0.0, 8.0, 1.0, 4.0])
    scn = dataclasses.replace(load_scenario("quad_paper"), terminal=term)
    records = []
    run_scenario(scn, steps=3, progress=False, on_step=records.append)
    explore = [r for r in records if r.mode == "explore"]
    assert explore
    for r in explore:
        assert term.contains(Box(r.tube_lo[-1], r.tube_hi[-1]))
    with pytest.raises(ValueError, match="terminal"):
        dataclasses.replace(scn, terminal=Box([-9.0] * 6, [9.0] * 6))


def test_the_bound_is_rebuilt_exactly_when_the_gp_changes(monkeypatch):
    """The tables of the GP bound are rebuilt after an accepted observation and reused
    after a skipped one (``GPLearner.revision_``); a stale table would be unsound."""
    import safemm.loop as loop_mod

    scn = load_scenario("quad_paper")
    built = []
    real = loop_mod._bound_for

    def counting(ep):
        built.append(ep.gp.revision_)
        return real(ep)

    monkeypatch.setattr(loop_mod, "_bound_for", counting)
    sizes = []
    s = run_scenario(scn, steps=25, progress=False, on_step=lambda rec: sizes.append(rec.gp_size))
    # one build before the loop, then one per change of the posterior, never a repeat
    assert built == sorted(set(built))
    changes = sum(a != b for a, b in zip([sizes[0], *sizes], sizes))  # kept-count changes
    assert changes + 1 <= len(built) < 1 + s["steps"]  # some steps skipped, none missed


def test_an_interrupt_while_the_loggers_begin_still_ends_them():
    """Ctrl-C during a logger's ``begin`` (the run's first moments) still ends every
    logger that started, with an interrupted summary, so no file is left without one."""
    calls = []

    class Probe:
        def __init__(self, name, fail=False):
            self.name, self.fail = name, fail

        def begin(self, info, gp):
            calls.append((self.name, "begin"))
            if self.fail:
                raise KeyboardInterrupt

        def log_step(self, record, gp):
            calls.append((self.name, "step"))

        def end(self, summary):
            calls.append((self.name, "end", summary["interrupted"]))

    scn = load_scenario("car_paper")
    with pytest.raises(KeyboardInterrupt):
        run_scenario(scn, loggers=[Probe("a"), Probe("b", fail=True), Probe("c")],
                     steps=3, progress=False)
    assert calls == [("a", "begin"), ("b", "begin"), ("a", "end", True), ("b", "end", True)]


def test_wrap_state_wraps_only_the_periodic_components():
    from safemm.loop import wrap_state
    from safemm.systems import make_system

    quad, car = make_system("quadrotor"), make_system("car")
    x = np.array([7.0, 1.0, -7.0, 2.0, 2 * np.pi - 0.07, 9.0])
    np.testing.assert_allclose(wrap_state(quad, x), [7.0, 1.0, -7.0, 2.0, -0.07, 9.0])
    xs = np.array([[0.0, 0.0, -3 * np.pi, 5.0], [0.0, 0.0, np.pi, 5.0]])
    np.testing.assert_allclose(wrap_state(car, xs)[:, 2], [-np.pi, -np.pi])

    class Plain:
        pass

    np.testing.assert_array_equal(wrap_state(Plain(), x), x)


def test_containment_compares_angles_by_the_nearest_turn():
    """A certificate's box from an earlier step's chart (theta near pi) and a state
    measured in the next chart (theta wrapped past -pi) are the same physical state."""
    from safemm.loop import align_periodic
    from safemm.systems import make_system

    quad = make_system("quadrotor")
    box_centre = np.array([0.0, 0.0, 0.0, 0.0, 3.1, 0.0])
    x = np.array([0.5, 0.0, 0.0, 0.0, 3.2 - 2 * np.pi, 0.0])
    np.testing.assert_allclose(align_periodic(quad, x, box_centre), [0.5, 0, 0, 0, 3.2, 0])
    np.testing.assert_allclose(align_periodic(quad, x, np.zeros(6)), x)
