"""Scenarios: the built-in files against case_studies.md, round trips, validation errors."""

from __future__ import annotations

import ast
import dataclasses
import json
import math
import tomllib
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

import safemm.scenario as scenario_module
from safemm.box import Box
from safemm.scenario import (
    CostConfig,
    GPConfig,
    PlannerConfig,
    SafetyConfig,
    Scenario,
    ScenarioError,
    _uncovered_point,
    builtin_scenarios,
    load_scenario,
    parse_number,
    scenario_from_dict,
    scenario_to_dict,
    scenario_to_toml,
    validate,
)

PI = math.pi
INF = math.inf

# ---------------------------------------------------------------------------------------
# case_studies.md, written out from its tables
# ---------------------------------------------------------------------------------------

CAR = dict(
    a=(-600.0, 600.0),
    delta=(-PI / 3, PI / 3),
    h=0.05,
    horizon=4,
    substeps=7,
    safe=([-2, -5, -2 * PI, -50], [0, 5, 2 * PI, 50]),
    goal=([5, -5, -2 * PI, -15], [7, 5, 2 * PI, 15]),
    goal_centre=(6, 0, 0, 0),
    unsafe_xy=[
        ((0.5, 2), (2, 3.5)),
        ((0.5, 2), (-3.5, -2)),
        ((3, 4.5), (-1, 1)),
        ((-2, 7), (5, 6)),
        ((-2, 7), (-6, -5)),
    ],
    x0=(-1.5, 0, 0, 0),
    observations={(x, y) for x in (-2, -1, 0) for y in (-2, 0, 2)},
    sigma_f=0.01,
    l=1.5,
    sigma_n=0.001,
    beta=3.0,
    alpha=5.0,
    max_steps=100,
)
QUAD = dict(
    u1=(-40.0, 40.0),
    u2=(-2 * PI, 2 * PI),
    h=0.2,
    horizon=5,
    substeps=8,
    safe=([-5, -30, -2, -30, -2 * PI, -2 * PI], [5, 30, 0, 30, 2 * PI, 2 * PI]),
    goal=([-5, -8, 9, -8, -PI, -PI], [5, 8, 11, 8, PI, PI]),
    goal_centre=(0, 0, 10, 0, 0, 0),
    unsafe_yz=[((-6, -5), (-1, 10)), ((5, 6), (-1, 10)), ((-1, 1), (4, 7))],
    x0=(-3, 0, -0.25, 0, 0, 0),
    observations={-2, -1, 0},
    sigma_f=5.0,
    l=2.0,
    sigma_n=0.1,
    beta=3.0,
)
K = 10.0  # "Physical scale": time stretched by k = 10


def _unsafe_on(s: Scenario, dims: tuple[int, int]) -> list:
    """The unsafe boxes as ((lo, hi) on dims[0], (lo, hi) on dims[1]), other dims free."""
    out = []
    for b in s.unsafe:
        free = [i for i in range(b.dim) if i not in dims]
        assert np.all(b.lo[free] == -INF) and np.all(b.hi[free] == INF)
        out.append(tuple((b.lo[i], b.hi[i]) for i in dims))
    return out


def test_builtin_names_and_stems():
    names = builtin_scenarios()
    assert names == ["boat", "boat_ode", "car", "car_paper", "quad", "quad_paper"]
    for name in names:
        assert load_scenario(name).name == name


def test_car_paper_is_case_study_a():
    s = load_scenario("car_paper")
    assert (s.system, s.plant, s.truth) == ("car", "ode", "reference_ice")
    assert s.input_box == Box([CAR["a"][0], CAR["delta"][0]], [CAR["a"][1], CAR["delta"][1]])
    assert s.input_box == s.system_obj().input_box
    assert (s.h, s.horizon, s.substeps, s.max_steps) == (
        CAR["h"], CAR["horizon"], CAR["substeps"], CAR["max_steps"]
    )  # fmt: skip
    assert s.safe == Box(*CAR["safe"])
    assert s.goal == Box(*CAR["goal"])
    assert tuple(s.goal.center) == CAR["goal_centre"]
    assert _unsafe_on(s, (0, 1)) == CAR["unsafe_xy"]
    assert s.x0 == CAR["x0"]
    assert len(s.initial_observations) == 9
    assert set(s.initial_observations) == CAR["observations"]
    gp = s.gp
    assert (gp.sigma_f, gp.length_scale, gp.sigma_n, gp.beta) == (
        CAR["sigma_f"], CAR["l"], CAR["sigma_n"], CAR["beta"]
    )  # fmt: skip
    assert gp.q == 2 and gp.domain.contains(s.goal.project([0, 1]))
    assert gp.domain.contains(s.safe.project([0, 1]))
    assert s.cost.explore == "info" and s.cost.explore_dims == (0, 1)
    assert s.cost.alpha == CAR["alpha"] and s.cost.goal_dims is None
    assert (s.scene, s.physics_dt, s.truth_seed) == (None, None, None)
    assert s.plane == (0, 1) and s.extra_planes == ((2, 3),)


def test_quad_paper_is_case_study_b():
    s = load_scenario("quad_paper")
    assert (s.system, s.plant, s.truth) == ("quadrotor", "ode", "reference_wind")
    assert s.input_box == Box([QUAD["u1"][0], QUAD["u2"][0]], [QUAD["u1"][1], QUAD["u2"][1]])
    assert s.input_box == s.system_obj().input_box
    assert (s.h, s.horizon, s.substeps, s.max_steps) == (
        QUAD["h"], QUAD["horizon"], QUAD["substeps"], 100
    )  # fmt: skip
    assert s.safe == Box(*QUAD["safe"])
    assert s.goal == Box(*QUAD["goal"])
    assert tuple(s.goal.center) == QUAD["goal_centre"]
    assert _unsafe_on(s, (0, 2)) == QUAD["unsafe_yz"]
    assert s.x0 == QUAD["x0"]
    assert {z for (z,) in s.initial_observations} == QUAD["observations"]
    assert len(s.initial_observations) == 3
    gp = s.gp
    assert (gp.sigma_f, gp.length_scale, gp.sigma_n, gp.beta) == (
        QUAD["sigma_f"], QUAD["l"], QUAD["sigma_n"], QUAD["beta"]
    )  # fmt: skip
    assert (gp.domain_lo, gp.domain_hi) == ((-3.0,), (13.0,))
    assert s.cost.explore == "altitude" and s.cost.altitude_index == 2
    assert s.plane == (0, 2) and s.extra_planes == ((1, 3), (4, 5))


def test_mujoco_car_is_the_paper_car_rescaled():
    paper, s = load_scenario("car_paper"), load_scenario("car")
    assert (s.plant, s.truth, s.scene) == ("mujoco", "scene", "scene_icy_road.xml")
    assert s.system_params == {"a_max": paper.system_obj().params.a_max / K**2}
    assert s.input_box == Box([-6.0, -PI / 3], [6.0, PI / 3])
    assert s.h == pytest.approx(paper.h * K, rel=1e-15)
    speed = np.array([1.0, 1.0, 1.0, 1.0 / K])  # positions and angles stay, speeds / k
    for mine, theirs in ((s.safe, paper.safe), (s.goal, paper.goal)):
        np.testing.assert_allclose(mine.lo, theirs.lo * speed, rtol=1e-15)
        np.testing.assert_allclose(mine.hi, theirs.hi * speed, rtol=1e-15)
    assert s.safe.hi[3] == 5.0 and s.goal.hi[3] == 1.5
    assert s.unsafe == paper.unsafe and s.x0 == paper.x0
    assert s.initial_observations == paper.initial_observations
    assert s.gp == paper.gp and s.cost == paper.cost  # g and positions do not rescale
    assert (s.horizon, s.substeps, s.max_steps) == (paper.horizon, paper.substeps, 100)
    steps = s.h / s.physics_dt
    assert steps == pytest.approx(round(steps), rel=1e-9)
    assert "k = 10" in s.units


def test_mujoco_quad_is_the_paper_quad():
    paper, s = load_scenario("quad_paper"), load_scenario("quad")
    assert (s.plant, s.truth, s.scene, s.physics_dt) == (
        "mujoco", "reference_wind", "scene_wind.xml", 0.001
    )  # fmt: skip
    same = {"name", "description", "plant", "scene", "physics_dt", "planner"}
    for f in dataclasses.fields(Scenario):
        if f.name not in same:
            assert getattr(s, f.name) == getattr(paper, f.name), f.name
    # the planner differs only by the MuJoCo plant's measured model error
    assert dataclasses.replace(s.planner, residual=None) == paper.planner
    assert s.planner.residual is not None

# ---------------------------------------------------------------------------------------
# Round trips
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["car", "car_paper", "quad", "quad_paper"])
def test_round_trip(name, tmp_path):
    s = load_scenario(name)
    d = scenario_to_dict(s)
    text = json.dumps(d, allow_nan=False)  # plain, strict-JSON data for run metadata
    assert scenario_from_dict(json.loads(text)) == s
    assert scenario_from_dict(d) == s
    assert scenario_to_dict(scenario_from_dict(d)) == d
    path = tmp_path / f"{name}.toml"
    path.write_text(scenario_to_toml(s))
    assert load_scenario(path) == s
    assert load_scenario(str(path)) == s


def test_round_trip_of_every_optional_field():
    s = load_scenario("quad_paper")
    s2 = dataclasses.replace(
        s,
        truth="random_wind",
        truth_seed=7,
        seed=3,
        description='a "quoted"\nline',
        unsafe=s.unsafe + (Box([-INF, -INF, 12, -INF, -INF, -INF], [INF, INF, 13, 5, INF, INF]),),
        gp=dataclasses.replace(s.gp, cells=(300,), bound="reference", beta=5.2),
        cost=CostConfig(explore="altitude", goal_dims=(0, 2), altitude_index=2),
        planner=PlannerConfig(
            candidates=64, iterations=3, elite=8, integrator="rk4", residual=(0, 0.1, 0, 0.1, 0, 0)
        ),
    )
    d = scenario_to_dict(s2)
    assert d["unsafe"][-1] == {"dims": [2, 3], "lo": [12.0, "-inf"], "hi": [13.0, 5.0]}
    assert scenario_from_dict(json.loads(json.dumps(d, allow_nan=False))) == s2
    assert scenario_from_dict(tomllib.loads(scenario_to_toml(s2))) == s2


def test_replace_validates_again():
    s = load_scenario("car_paper")
    with pytest.raises(ScenarioError, match="h must be positive"):
        dataclasses.replace(s, h=-0.05)
    with pytest.raises(ScenarioError, match=r"x0\[0\] \(X\)"):
        dataclasses.replace(s, x0=(1.0, 0.0, 0.0, 0.0))
    validate(s)  # idempotent on a valid scenario


def test_quadrotor_observations_may_be_scalars(tmp_path):
    text = _text("quad_paper").replace(
        "initial_observations = [[-2.0], [-1.0], [0.0]]", "initial_observations = [-2, -1, 0]"
    )
    assert _load(tmp_path, text) == load_scenario("quad_paper")


# ---------------------------------------------------------------------------------------
# Numbers written as multiples of pi
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "text, value",
    [
        ("2pi", 2 * PI),
        ("-2pi", -2 * PI),
        ("pi", PI),
        ("-pi/3", -PI / 3),
        ("+pi / 3", PI / 3),
        ("0.5*pi", 0.5 * PI),
        ("3pi/2", 3 * PI / 2),
        ("1e-3", 1e-3),
        ("PI/4", PI / 4),
        ("inf", INF),
        ("-inf", -INF),
        (7, 7.0),
        (0.25, 0.25),
    ],
)
def test_parse_number(text, value):
    assert parse_number(text) == value


@pytest.mark.parametrize(
    "text", ["", "2*", "pi*2", "pipi", "__import__('os')", "pi/0", "inf/2", "nan", "2 pi x"]
)
def test_parse_number_rejects(text):
    with pytest.raises(ScenarioError, match="gp.beta"):
        parse_number(text, "gp.beta")


@pytest.mark.parametrize("value", [True, None, [1.0], {"a": 1}])
def test_parse_number_rejects_types(value):
    with pytest.raises(TypeError, match="must be a number"):
        parse_number(value, "x0[1]")


# ---------------------------------------------------------------------------------------
# Validation errors, each from a user file written to tmp_path
# ---------------------------------------------------------------------------------------


def _text(name: str) -> str:
    return (resources.files("safemm") / "scenarios" / f"{name}.toml").read_text()


def _load(tmp_path, text: str) -> Scenario:
    path = tmp_path / "user.toml"
    path.write_text(text)
    return load_scenario(path)


def _edit(name: str, *edits: tuple[str | None, str]) -> str:
    """The built-in file ``name`` with each ``old`` replaced by ``new`` (None: append)."""
    text = _text(name)
    for old, new in edits:
        if old is None:
            text += new
            continue
        assert text.count(old) == 1, f"{old!r} is not once in {name}.toml"
        text = text.replace(old, new)
    return text


EXTRA_UNSAFE = "\n[[unsafe]]\ndims = [0, 1]\nlo = [{}, {}]\nhi = [{}, {}]\n"

CASES = [
    # misspelt or unknown keys, with the suggestion
    ("car_paper", [("horizon = 4", "horizn = 4")], ["'horizn'", "did you mean 'horizon'"]),
    ("car_paper", [("length_scale = 1.5", "lenght_scale = 1.5")], ["'gp.lenght_scale'", "'length_scale'"]),
    ("car_paper", [("alpha = 5.0", "alhpa = 5.0")], ["'cost.alhpa'", "'alpha'"]),
    ("car_paper", [('integrator = "certified"', 'integrater = "certified"')], ["'planner.integrater'", "'integrator'"]),
    ("car", [("a_max = 6.0", "a_maxx = 6.0")], ["'system_params.a_maxx'", "CarParams", "'a_max'"]),
    ("car_paper", [("[safe]                 # (X, Y, psi, v)\nlo", "[safe]\nlow")], ["'safe.low'", "'lo'"]),
    ("car_paper", [("dims = [0, 1]\nlo = [0.5, 2.0]", "dim = [0, 1]\nlo = [0.5, 2.0]")], ["'unsafe[0].dim'", "'dims'"]),
    ("car_paper", [("seed = 0", "colour = 0")], ["'colour'", "known keys"]),
    # missing required keys
    ("car_paper", [("sigma_n = 0.001", "")], ["'gp.sigma_n'", "missing"]),
    ("car_paper", [("\nh = 0.05 ", "\n")], ["'h'", "missing"]),
    ("car_paper", [('explore = "info"       # eq. (22)', "")], ["'cost.explore'", "missing"]),
    # wrong types
    ("car_paper", [("horizon = 4", 'horizon = "4"')], ["horizon", "integer", "'4'"]),
    ("car_paper", [("substeps = 7", "substeps = 7.0")], ["substeps", "integer"]),
    ("car_paper", [("x0 = [-1.5, 0.0, 0.0, 0.0]", "x0 = -1.5")], ["x0 must be a list"]),
    ("car_paper", [("sigma_f = 0.01", 'sigma_f = "small"')], ["gp.sigma_f", "'small'"]),
    ("car_paper", [('system = "car"', "system = 1")], ["system must be a string"]),
    ("car_paper", [('[safe]                 # (X, Y, psi, v)\nlo = [-2.0, -5.0, "-2pi", -50.0]\nhi = [0.0, 5.0, "2pi", 50.0]', ""), ("seed = 0", "seed = 0\nsafe = [1, 2]")], ["safe must be a table", "[1, 2]"]),
    ("car_paper", [("max_steps = 100", "max_steps = true")], ["max_steps", "integer"]),
    # box dimension, inversion
    ("car_paper", [('lo = [-2.0, -5.0, "-2pi", -50.0]', "lo = [-2.0, -5.0, -50.0]")], ["safe.lo", "3 components", "4 (X, Y, psi, v)"]),
    ("car_paper", [('hi = [0.0, 5.0, "2pi", 50.0]', 'hi = [0.0, -6.0, "2pi", 50.0]')], ["safe is inverted", "lo[1] (Y) = -5.0 > hi = -6.0"]),
    ("car_paper", [('lo = [5.0, -5.0, "-2pi", -15.0]', 'lo = [5.0, -5.0, "-2pi", 16.0]')], ["goal is inverted", "(v)"]),
    ("car_paper", [('lo = [-600.0, "-pi/3"]', "lo = [-600.0]")], ["input_box.lo", "2 (a, delta)"]),
    ("car_paper", [("lo = [3.0, -1.0]", "lo = [3.0, 1.5]")], ["unsafe[2] is inverted", "(Y)"]),
    ("car_paper", [("lo = [3.0, -1.0]", "lo = [3.0, -1.0, 0.0]")], ["unsafe[2].lo", "3 components"]),
    ("car_paper", [("dims = [0, 1]\nlo = [3.0", "dims = [0, 4]\nlo = [3.0")], ["unsafe[2].dims", "[4]"]),
    ("car_paper", [("dims = [0, 1]\nlo = [3.0", "dims = [1, 1]\nlo = [3.0")], ["unsafe[2].dims", "repeats"]),
    ("car_paper", [('lo = [-2.0, -5.0, "-2pi", -50.0]', 'lo = [-2.0, -5.0, "-2pie", -50.0]')], ["safe.lo[2]", "'-2pie'"]),
    # start state
    ("car_paper", [("x0 = [-1.5, 0.0, 0.0, 0.0]", "x0 = [-1.5, 0.0, 7.0, 60.0]")], ["outside the safe box", "x0[2] (psi) = 7.0", "x0[3] (v) = 60.0"]),
    ("car_paper", [("x0 = [-1.5, 0.0, 0.0, 0.0]", "x0 = [-1.5, 0.0, 0.0]")], ["x0 has 3 components", "needs 4"]),
    ("car_paper", [("x0 = [-1.5, 0.0, 0.0, 0.0]", "x0 = [-1.5, 0.0, 0.0, nan]")], ["x0[3]", "NaN"]),
    ("car_paper", [(None, EXTRA_UNSAFE.format(-1.6, -0.1, -1.4, 0.1))], ["x0", "lies in unsafe[5]"]),
    ("car_paper", [(None, EXTRA_UNSAFE.format(-1.0, 3.0, -0.5, 4.0))], ["safe box", "overlaps unsafe[5]"]),
    # goal
    ("car_paper", [(None, EXTRA_UNSAFE.format(4.9, -5.1, 7.1, 5.1))], ["goal box", "inside unsafe[5]"]),
    ("car_paper", [(None, EXTRA_UNSAFE.format(4.9, -5.1, 6.0, 5.1) + EXTRA_UNSAFE.format(6.0, -5.1, 7.1, 5.1))], ["goal box", "no point outside the union"]),
    # step lengths
    ("car", [("physics_dt = 0.001", "physics_dt = 0.003")], ["h = 0.5", "physics_dt = 0.003", "whole multiple"]),
    ("car", [("physics_dt = 0.001", "physics_dt = 0.75")], ["whole multiple"]),
    ("car", [("physics_dt = 0.001", "physics_dt = 0.0")], ["physics_dt must be positive"]),
    ("car_paper", [("\nh = 0.05", "\nh = 0.0")], ["h must be positive"]),
    ("car_paper", [("\nh = 0.05", "\nh = inf")], ["h must be finite"]),
    ("car_paper", [("horizon = 4", "horizon = 0")], ["horizon must be positive, got 0"]),
    ("car_paper", [("substeps = 7", "substeps = -1")], ["substeps must be positive, got -1"]),
    ("car_paper", [("max_steps = 100", "max_steps = 0")], ["max_steps must be positive"]),
    ("car_paper", [("seed = 0", "seed = -1")], ["seed must be >= 0"]),
    # GP
    ("car_paper", [("sigma_f = 0.01", "sigma_f = 0.0")], ["gp.sigma_f must be positive"]),
    ("car_paper", [("length_scale = 1.5", "length_scale = -1.5")], ["gp.length_scale must be positive"]),
    ("car_paper", [("sigma_n = 0.001", "sigma_n = 0")], ["gp.sigma_n must be positive"]),
    ("car_paper", [("beta = 3.0", "beta = 0.0")], ["gp.beta must be positive"]),
    ("car_paper", [("domain_lo = [-3.0, -7.0]", "domain_lo = [-3.0]")], ["gp.domain_lo has 1 components", "gp.domain_hi 2"]),
    ("car_paper", [("domain_lo = [-3.0, -7.0]", "domain_lo = [-3.0, 7.0]")], ["gp.domain_lo must be below", "[1]: 7.0 >= 7.0"]),
    ("quad_paper", [("domain_lo = [-3.0] ", "domain_lo = [-3.0, 0.0]"), ("domain_hi = [13.0]", "domain_hi = [13.0, 1.0]")], ["GP inputs are 1 (z)"]),
    ("car_paper", [("[gp]   ", "[gp]\ncells = [100]")], ["gp.cells", "1 entries"]),
    ("car_paper", [("[gp]   ", "[gp]\ncells = 0")], ["gp.cells[0] must be positive"]),
    ("car_paper", [("[-2.0, -2.0], [-2.0, 0.0]", "[-2.0], [-2.0, 0.0]")], ["initial_observations[0]", "1 components", "(X, Y)"]),
    ("quad_paper", [("[[-2.0], [-1.0], [0.0]]", "[[-2.0, 1.0], [-1.0], [0.0]]")], ["initial_observations[0]", "(z)"]),
    # unknown names
    ("car_paper", [('system = "car"', 'system = "bike"')], ["unknown system 'bike'", "quadrotor"]),
    ("car_paper", [('plant = "ode"', 'plant = "mujuco"')], ["unknown plant 'mujuco'", "did you mean 'mujoco'"]),
    ("car_paper", [('truth = "reference_ice"', 'truth = "reference_snow"')], ["unknown truth 'reference_snow'", "'reference_ice'"]),
    ("car_paper", [('bound = "certified"', 'bound = "certifed"')], ["unknown gp.bound 'certifed'", "'certified'"]),
    ("car_paper", [('integrator = "certified"', 'integrator = "rk45"')], ["unknown planner.integrator 'rk45'", "'rk4'"]),
    ("car_paper", [('explore = "info"', 'explore = "information"')], ["unknown cost.explore 'information'", "'info'"]),
    # input box against the system's own
    ("car_paper", [('lo = [-600.0, "-pi/3"]', 'lo = [-700.0, "-pi/3"]')], ["input_box leaves", "a: [-700.0, 600.0] not in [-600.0, 600.0]"]),
    ("car_paper", [('hi = [600.0, "pi/3"]', 'hi = [600.0, 1.0472]')], ["input_box leaves", "delta", "'pi/3'"]),
    ("car", [('lo = [-6.0, "-pi/3"]', 'lo = [-600.0, "-pi/3"]'), ('hi = [6.0, "pi/3"]', 'hi = [600.0, "pi/3"]')], ["input_box leaves", "'a_max': 6.0"]),
    ("car", [("a_max = 6.0", "a_max = -6.0")], ["system_params", "a_max"]),
    # cost, planner
    ("car_paper", [("explore_dims = [0, 1]", "explore_dims = [0, 4]")], ["cost.explore_dims", "[4]"]),
    ("quad_paper", [("altitude_index = 2", "altitude_index = 6")], ["cost.altitude_index = 6"]),
    ("quad_paper", [("altitude_index = 2", "explore_dims = [0, 2]")], ["cost.explore_dims", "only used by explore = 'info'"]),
    ("car", [('integrator = "certified"', "elite = 600")], ["planner.elite = 600 exceeds planner.candidates = 256"]),
    ("car_paper", [('integrator = "certified"', "residual = [0.0, 0.1]")], ["planner.residual has 2 components"]),
    ("car_paper", [('integrator = "certified"', "residual = [0.0, -0.1, 0.0, 0.0]")], ["planner.residual must be non-negative", "[1]"]),
    # plant, truth, scene
    ("car_paper", [('truth = "reference_ice"', 'truth = "reference_wind"')], ["truth = 'reference_wind' does not serve the car", "reference_ice"]),
    ("car", [('truth = "scene"', 'truth = "reference_ice"')], ["does not serve the car on the 'mujoco' plant", "['data', 'scene']"]),
    ("quad_paper", [('truth = "reference_wind"', 'truth = "random_wind"')], ["needs truth_seed"]),
    ("car_paper", [("seed = 0", "seed = 0\ntruth_seed = 4")], ["truth_seed = 4 is only used by truth = 'random_wind'"]),
    ("car_paper", [("seed = 0", 'seed = 0\nscene = "scene_icy_road.xml"')], ["scene = 'scene_icy_road.xml' is only used by the 'mujoco' plant"]),
    ("quad_paper", [("seed = 0", "seed = 0\nphysics_dt = 0.001")], ["physics_dt = 0.001 is only used by the 'mujoco' plant"]),
]  # fmt: skip


@pytest.mark.parametrize(
    "base, edits, fragments", CASES, ids=[f"{i:02d}-{c[2][0][:40]}" for i, c in enumerate(CASES)]
)
def test_validation_error_names_the_culprit(tmp_path, base, edits, fragments):
    text = _edit(base, *edits)
    with pytest.raises(ValueError) as err:
        _load(tmp_path, text)
    message = str(err.value)
    assert isinstance(err.value, ScenarioError)
    assert message.startswith(str(tmp_path / "user.toml")), message
    for fragment in fragments:
        assert fragment in message, f"{fragment!r} not in: {message}"


def test_misspelt_key_in_a_user_file_is_not_ignored(tmp_path):
    """A user's own file: a misspelt optional key must fail, naming it and the right key."""
    text = _edit("quad_paper", ("beta = 3.0", "betta = 5.2"))
    expected = r"unknown key 'gp\.betta' in gp; did you mean 'beta'\?"
    with pytest.raises(ScenarioError, match=expected):
        _load(tmp_path, text)


def test_physics_dt_tolerance_accepts_float_rounding(tmp_path):
    # 0.3 / 0.1 = 2.9999999999999996 in floating point: a whole multiple within 1e-9
    assert 0.3 / 0.1 != 3
    h = ("\nh = 0.5 ", "\nh = 0.3 ")
    s = _load(tmp_path, _edit("car", h, ("physics_dt = 0.001", "physics_dt = 0.1")))
    assert (s.h, s.physics_dt) == (0.3, 0.1)
    with pytest.raises(ScenarioError, match="whole multiple"):
        _load(tmp_path, _edit("car", h, ("physics_dt = 0.001", "physics_dt = 0.1000001")))


def test_gp_domain_that_misses_the_start_warns(tmp_path):
    text = _edit("car_paper", ("domain_lo = [-3.0, -7.0]", "domain_lo = [-1.0, -7.0]"))
    with pytest.warns(UserWarning, match="x0's GP inputs"):
        _load(tmp_path, text)


def test_bad_toml_names_the_file(tmp_path):
    with pytest.raises(ScenarioError, match="user.toml: not valid TOML"):
        _load(tmp_path, _text("car_paper") + "\nh = = 0.1\n")


def test_missing_file_and_unknown_name(tmp_path):
    missing = tmp_path / "nowhere" / "car.toml"
    with pytest.raises(FileNotFoundError, match="nowhere/car.toml"):
        load_scenario(missing)
    with pytest.raises(FileNotFoundError, match="did you mean 'car_paper'"):
        load_scenario("car_papr")
    with pytest.raises(TypeError, match="name or a path"):
        load_scenario(3)


def test_python_construction_checks_types():
    s = load_scenario("car_paper")
    with pytest.raises(TypeError, match="safe must be a Box"):
        dataclasses.replace(s, safe=([-2, -5, -7, -50], [0, 5, 7, 50]))
    with pytest.raises(TypeError, match="gp must be a GPConfig"):
        dataclasses.replace(s, gp={"sigma_f": 1.0})
    with pytest.raises(ScenarioError, match="system_params.mass"):
        dataclasses.replace(s, system_params={"mass": 1.0})
    gp = GPConfig(sigma_f=1, length_scale=2, sigma_n=0.1, domain_lo=[0], domain_hi=[1])
    assert isinstance(gp.sigma_f, float) and gp.domain_lo == (0.0,) and gp.cells is None


# ---------------------------------------------------------------------------------------
# The goal-coverage test against brute force
# ---------------------------------------------------------------------------------------


def test_goal_coverage_matches_brute_force():
    """Boxes with integer corners cover an integer goal iff they cover every half-integer
    point of it (membership is constant on each open unit cell)."""
    rng = np.random.default_rng(0)
    covered_seen = uncovered_seen = 0
    for _ in range(400):
        goal_lo = rng.integers(0, 3, size=2)
        goal = Box(goal_lo, goal_lo + rng.integers(1, 4, size=2))
        boxes = []
        for _ in range(rng.integers(1, 6)):
            lo = rng.integers(-1, 5, size=2)
            boxes.append(Box(lo, lo + rng.integers(1, 5, size=2)))
        grid = [np.arange(goal.lo[i] + 0.5, goal.hi[i], 1.0) for i in range(2)]
        points = np.array(np.meshgrid(*grid)).reshape(2, -1).T
        brute = all(any(b.contains(p) for b in boxes) for p in points)
        point = _uncovered_point(goal, boxes)
        assert (point is None) == brute
        if point is not None:
            assert goal.contains(point) and not any(b.contains(point) for b in boxes)
        covered_seen += brute
        uncovered_seen += not brute
    assert covered_seen > 20 and uncovered_seen > 20


# ---------------------------------------------------------------------------------------
# Documentation: docs/scenario_schema.md and the field docstrings
# ---------------------------------------------------------------------------------------

DOCS = Path(__file__).resolve().parents[1] / "docs" / "scenario_schema.md"


def test_schema_doc_example_loads(tmp_path):
    text = DOCS.read_text()
    example = text.split("```toml\n", 1)[1].split("```", 1)[0]
    s = _load(tmp_path, example)
    assert (s.name, s.truth, s.truth_seed, s.gp.beta) == ("my_quad", "random_wind", 3, 5.2)
    assert s.initial_observations == ((-2.0,), (-1.0,), (0.0,))
    assert s.input_box == s.system_obj().input_box and s.planner.candidates == 256


def test_schema_doc_lists_every_key():
    text = DOCS.read_text()
    classes = (Scenario, GPConfig, CostConfig, PlannerConfig, SafetyConfig)
    keys = {f.name for cls in classes for f in dataclasses.fields(cls)}
    keys -= {"gp", "cost", "planner", "safety", "unsafe"}  # documented as tables
    keys |= {"dims", "lo", "hi"}
    missing = sorted(k for k in keys if f"| `{k}` |" not in text)
    assert not missing, f"docs/scenario_schema.md does not document {missing}"
    for table in ("`[gp]`", "`[cost]`", "`[planner]`", "`[safety]`", "`[[unsafe]]`"):
        assert f"| {table} |" in text


def test_every_field_has_a_docstring():
    tree = ast.parse(Path(scenario_module.__file__).read_text())
    wanted = {"Scenario", "GPConfig", "CostConfig", "PlannerConfig"}
    for node in tree.body:
        if isinstance(node, ast.ClassDef) and node.name in wanted:
            wanted.discard(node.name)
            body = node.body
            for i, stmt in enumerate(body):
                if isinstance(stmt, ast.AnnAssign):
                    nxt = body[i + 1] if i + 1 < len(body) else None
                    documented = (
                        isinstance(nxt, ast.Expr)
                        and isinstance(nxt.value, ast.Constant)
                        and isinstance(nxt.value.value, str)
                        and nxt.value.value.strip()
                    )
                    assert documented, f"{node.name}.{stmt.target.id} has no docstring"
    assert not wanted


def test_cells_integer_applies_to_every_axis(tmp_path):
    s = _load(tmp_path, _edit("car_paper", ("[gp]   ", "[gp]\ncells = 150\n#")))
    assert s.gp.cells == (150, 150)


def test_unsafe_box_without_dims_is_full_dimensional(tmp_path):
    extra = '\n[[unsafe]]\nlo = [3.0, -1.0, 12.0, -1.0, "-pi", -1.0]\nhi = [4.0, 1.0, 13.0, 1.0, "pi", 1.0]\n'
    s = _load(tmp_path, _edit("quad_paper", (None, extra)))
    assert s.unsafe[-1] == Box([3, -1, 12, -1, -PI, -1], [4, 1, 13, 1, PI, 1])
    assert scenario_to_dict(s)["unsafe"][-1]["dims"] == [0, 1, 2, 3, 4, 5]


@pytest.mark.parametrize("change, match", [
    ({"h": 1e300}, r"h = 1e\+300 s is longer than 3600 s"),
    ({"horizon": 100_000}, r"horizon = 100000, substeps = 8 and 1024 candidates need 146\.5 GiB"),
    ({"substeps": 50_000}, r"substeps = 50000 .* GiB of tubes"),
])
def test_sizes_a_run_cannot_hold_are_refused_up_front(change, match):
    """A control step beyond an hour, or a search whose tubes would not fit in memory, is
    an error naming the values when the scenario loads, not an overflow, a hang or a
    MemoryError during the run."""
    scn = load_scenario("quad_paper")
    with pytest.raises(ScenarioError, match=match):
        validate(dataclasses.replace(scn, **change))


def test_gp_tables_of_too_many_cells_are_refused():
    scn = load_scenario("car_paper")
    with pytest.raises(ScenarioError, match=r"gp\.cells = \[5000, 5000\] makes 25,000,000"):
        validate(dataclasses.replace(scn, gp=dataclasses.replace(scn.gp, cells=(5000, 5000))))
