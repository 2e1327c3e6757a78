"""Errors a new user meets (issue 21): each one line naming the file, the value and the
fix: an import error with its line, a truth of the wrong shape at load time, the reasons
for uncertified returns, unsupported operations, ``controller = "auto"`` on a system that
is not declared."""

import numpy as np
import pytest

from safemm.cli import summary_line
from safemm.reasons import fallback_kind, hint, kind, start_line
from safemm.scenario import ScenarioError, load_scenario

SYSTEM = '''
import numpy as np
from safemm.declare import declare

cart = declare("cart", states={"p": "m", "v": "m/s"}, inputs={"a": "m/s^2"},
               unknowns={"F": ("m/s^2", ("p",))}, input_box=([-2.0], [2.0]),
               f=lambda x, u, w: [x[1], u[0] - 0.8 * x[1] + w[0]])


def force(z):
    return 0.1 * np.asarray(z, float)


def flat(z):
    return 0.1 * np.asarray(z, float)[:, 0]
'''

SCENARIO = '''
name = "cart"
system = "cart.py:cart"
truth = "cart.py:{truth}"
plant = "ode"
h = 0.5
horizon = 4
substeps = 3
max_steps = 30
x0 = [0.0, 0.0]
initial_observations = [-0.5, 0.0, 0.5]
[safe]
lo = [-1.0, -2.0]
hi = [1.5, 2.0]
[goal]
lo = [1.8, -1.0]
hi = [2.6, 1.0]
[gp]
sigma_f = 0.5
length_scale = 1.5
sigma_n = 0.01
domain_lo = [-2.0]
domain_hi = [5.0]
[cost]
explore = "info"
[safety]
controller = "{controller}"
'''


def write(tmp_path, system=SYSTEM, truth="force", controller="auto"):
    (tmp_path / "cart.py").write_text(system)
    path = tmp_path / "cart.toml"
    path.write_text(SCENARIO.format(truth=truth, controller=controller))
    return path


def test_the_shortest_user_system_loads_with_controller_auto(tmp_path):
    scn = load_scenario(write(tmp_path))
    assert scn.safety.controller == "auto" and scn.safety.target is None


def test_an_import_error_names_the_file_and_the_line(tmp_path):
    bad = SYSTEM.replace("def force(z):", "undefined_name + 1\n\n\ndef force(z):")
    with pytest.raises(ScenarioError, match=r"cart\.py, line 10 failed to import: NameError") as e:
        load_scenario(write(tmp_path, system=bad))
    assert "\n" not in str(e.value)
    broken = SYSTEM.replace("def flat(z):", "def flat(z)")
    with pytest.raises(ScenarioError, match=r"cart\.py, line 14 failed to import: SyntaxError"):
        load_scenario(write(tmp_path, system=broken))


def test_a_truth_of_shape_k_is_refused_at_load_time_with_its_file_and_the_fix(tmp_path):
    with pytest.raises(ScenarioError, match=r"cart\.py:flat' returned shape \(3,\)") as e:
        load_scenario(write(tmp_path, truth="flat"))
    assert "must return shape (k, 1)" in str(e.value) and "w[:, None]" in str(e.value)
    assert "\n" not in str(e.value)


def test_controller_auto_needs_a_declared_system():
    import tomllib
    from pathlib import Path

    import safemm
    from safemm.scenario import scenario_from_dict

    data = tomllib.loads((Path(safemm.__file__).parent / "scenarios" / "car.toml").read_text())
    data.setdefault("safety", {})["controller"] = "auto"
    with pytest.raises(ScenarioError, match="not declared with safemm.declare.declare"):
        scenario_from_dict(data)


def test_reasons_are_counted_by_kind_and_come_with_a_fix():
    assert kind("the return tube meets an unsafe box at t = 2.40 s") == \
        "the return tube meets an unsafe box"
    assert kind("the return did not reach the invariant box within 10 s") == \
        "the return did not reach the invariant box within # s"
    why = "no forward-invariant box of the safety law fits the safe box under the current bound"
    assert "widen the safe box" in hint(why)
    line = start_line(np.zeros(2), why)
    assert line.startswith("no return is certified from the start x0 = [0.0, 0.0]: no forward")
    assert "\n" not in line


def test_fallback_steps_say_why(tmp_path):
    class Res:
        def __init__(self, mode, status):
            self.mode, self.status = mode, status

    class Dec:
        tried = (Res("goal", "infeasible"), Res("explore", "return not certified"))

    got = fallback_kind(Dec(), {"the return tube meets an unsafe box": 3, "x": 1})
    assert got == "explore plans' returns not certified: the return tube meets an unsafe box"
    Dec.tried = (Res("goal", "infeasible"), Res("explore", "infeasible"))
    assert "from the start: no forward" in fallback_kind(Dec(), {}, "no forward-invariant box")


def test_a_run_falling_back_on_every_step_says_so_and_why():
    summary = {"scenario": "s", "plant": "ode", "steps": 3, "reached_goal": False,
               "modes": {"goal": 0, "explore": 0, "fallback": 3}, "fallback_steps": 3,
               "uncertified_fallback_steps": 3, "unsafe_entries": 0,
               "uncertified_fallback_reasons": {"no explore plan stays within the sets": 3}}
    line = summary_line(summary)
    assert ("fell back on every step with no certified return, why: no explore plan stays "
            "within the sets (3 steps)") in line


def test_unsupported_operations_in_f_are_named_with_the_supported_list():
    import casadi as ca

    from safemm.declare import declare
    from safemm.interval import NUMPY_OPS

    s = declare("e", states={"p": "m"}, inputs={"a": "1"}, unknowns={"F": ("1", ("p",))},
                input_box=([-1.0], [1.0]), f=lambda x, u, w: [ca.erf(x[0]) + u[0] + w[0]])
    assert s.field_unsupported() == ["erf"]
    with pytest.raises(ValueError, match=r"f uses erf .* the operations they support: \['add'"):
        s.field([np.zeros(1)], [np.zeros(1)], [np.zeros(1)], NUMPY_OPS)


UNSTABLE = SYSTEM + '''

class Push:
    """A law whose linearised closed loop is unstable (a = +p): not certifiable."""

    hold = "continuous"
    sample_dt = 0.01
    equilibrium = np.zeros(2)
    w_nominal = np.zeros(1)

    def law(self, x, ops):
        return (ops.soft_clip(x[0] * 1.0 + x[1] * 0.5, 1.9, 1.5),)

    def closed_loop(self, x, w, ops):
        (a,) = self.law(x, ops)
        return [x[1], a - x[1] * 0.8 + w[0]]

    def __call__(self, x):
        from safemm.interval import NUMPY_OPS
        return np.array([float(self.law(list(np.asarray(x, float)), NUMPY_OPS)[0])])


push = Push()
'''


def test_certify_false_runs_a_law_the_certifier_cannot_treat(tmp_path):
    import dataclasses

    from safemm.loop import build_episode

    path = write(tmp_path, system=UNSTABLE, controller="cart.py:push")
    scn = load_scenario(path)
    with pytest.raises(ValueError, match="linearised closed loop is not stable"):
        build_episode(scn)
    ep = build_episode(dataclasses.replace(scn, safety=dataclasses.replace(scn.safety,
                                                                           certify=False)))
    assert ep.certifier is None and ep.predictor is None


@pytest.mark.slow
def test_a_run_with_no_certified_return_from_its_start_says_why_in_one_line(capsys):
    """The start refusal: one stderr line and an event of the first step; the summary
    counts the uncertified fallback steps' reasons."""
    import dataclasses
    from pathlib import Path

    from safemm.loop import run_scenario

    scn = load_scenario(Path(__file__).parent / "scenarios" / "auto" / "drag_di.toml")
    scn = dataclasses.replace(scn, initial_observations=((3.0,),),
                              gp=dataclasses.replace(scn.gp, sigma_f=30.0))
    events = []
    s = run_scenario(scn, steps=2, progress=False, on_step=lambda r: events.append(r.events))
    err = capsys.readouterr().err
    line = [ln for ln in err.splitlines() if "no return is certified from the start" in ln]
    assert len(line) == 1 and "gp.sigma_f" in line[0]
    assert any("no return is certified from the start" in e for e in events[0])
    assert s["uncertified_fallback_steps"] == 2
    assert sum(s["uncertified_fallback_reasons"].values()) == 2


def test_a_run_with_certify_false_says_so_at_the_start_and_in_the_summary(capsys):
    """``quad_paper`` proves no return (``[safety] certify = false``): one stderr line and
    an event of the first step at the start, ``certify`` false in the summary and on the
    return line of the one-line summary."""
    from safemm.loop import run_scenario
    from safemm.reasons import CERTIFY_OFF

    scn = load_scenario("quad_paper")
    assert scn.safety.certify is False
    events = []
    s = run_scenario(scn, steps=1, progress=False, on_step=lambda r: events.append(r.events))
    err = capsys.readouterr().err
    assert [ln for ln in err.splitlines() if CERTIFY_OFF in ln] == [f"safemm: {CERTIFY_OFF}"]
    assert CERTIFY_OFF in events[0]
    assert s["certify"] is False
    assert "([safety] certify = false: no return is proved)" in summary_line(s)


def test_a_run_that_falls_back_on_every_certified_step_says_why():
    """A boat whose GP prior is too rough to plan with (``length_scale`` 0.3 m, ``sigma_f``
    1) holds its station on every step, each with a certified return: the summary counts
    why it fell back and the one-line summary says that it did so on every step."""
    import dataclasses

    from safemm.loop import run_scenario

    scn = load_scenario("boat_ode")
    scn = dataclasses.replace(scn, gp=dataclasses.replace(scn.gp, sigma_f=1.0,
                                                          length_scale=0.3))
    s = run_scenario(scn, steps=2, progress=False)
    assert s["modes"]["fallback"] == s["steps"] == 2, s
    assert s["uncertified_fallback_steps"] == 0 and s["return_certified_steps"] == 2, s
    assert sum(s["fallback_reasons"].values()) == 2, s
    line = summary_line(s)
    top = next(iter(s["fallback_reasons"]))
    assert f"fell back on every step, why: {top} (2 steps)" in line, line


def test_the_every_step_line_is_not_claimed_when_some_steps_explored():
    s = {"scenario": "x", "plant": "ode", "steps": 3, "reached_goal": False, "safe": True,
         "unsafe_entries": 0, "modes": {"goal": 0, "explore": 1, "fallback": 2},
         "fallback_steps": 2, "uncertified_fallback_steps": 0,
         "fallback_reasons": {"no explore plan stays within the sets (infeasible)": 2}}
    assert "every step" not in summary_line(s)


def test_a_run_that_mostly_falls_back_without_reaching_says_why():
    """Half the steps or more in certified fallback and the goal not reached: the
    one-line summary says how many and why (the most frequent reason)."""
    summary = {"scenario": "x", "plant": "ode", "reached_goal": False, "steps": 10,
               "modes": {"goal": 0, "explore": 4, "fallback": 6}, "fallback_steps": 6,
               "uncertified_fallback_steps": 0, "unsafe_entries": 0,
               "fallback_reasons": {"the brake cannot be shown to stop": 5, "other": 1}}
    line = summary_line(summary)
    assert "fell back on 6 of 10 steps, why: the brake cannot be shown to stop (5 steps)" in line
    reached = dict(summary, reached_goal=True)
    assert "fell back on" not in summary_line(reached)
    # a run that ended before its first step has no counts yet
    assert "fell back on" not in summary_line({"scenario": "x", "fallback_reasons": {"a": 1},
                                                "fallback_steps": 1})
