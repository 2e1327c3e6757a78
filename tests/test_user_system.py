"""A user system first-class in scenarios (issue 12): a declared system, its safety law
and its ground truth written to a temporary folder and named by a scenario file, run end
to end through ``safemm run --scenario``; and the errors a user meets (missing file,
missing attribute, wrong type, wrong dimensions), each naming the offending value."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from safemm.scenario import ScenarioError, load_scenario, system_planes

CART = '''
import numpy as np
from safemm.declare import declare
from safemm.interval import NUMPY_OPS

cart = declare(
    "cart", states={"p": "m", "v": "m/s"}, inputs={"a": "m/s^2"},
    unknowns={"c": ("m/s^2", ("p",))}, input_box=([-3.0], [3.0]),
    f=lambda x, u, w: [x[1], u[0] + w[0]],
)
NUMBER = 3


def make_cart(gain=1.0):
    return cart


def push(z):
    """Ground truth: a force that grows along the track (m/s^2)."""
    return 0.2 + 0.1 * np.asarray(z, float)


def push_wrong(z):
    return np.zeros((len(np.atleast_2d(z)), 2))


class HoldStation:
    """a = soft_clip(-k_p (p - p_r) - k_d v - c_ff): certifiable station keeping."""

    hold = "continuous"
    sample_dt = 0.01

    def __init__(self, p_ref, c_ff, k_p=1.0, k_d=2.0):
        self.p_ref, self.c_ff, self.k_p, self.k_d = p_ref, c_ff, k_p, k_d
        self.equilibrium = np.array([p_ref, 0.0])
        self.w_nominal = np.array([c_ff])

    def coordinates(self):
        return np.array([[1.0, 0.0], [1.0, 1.0]])

    def law(self, x, ops):
        p, v = x
        raw = (p - self.p_ref) * (-self.k_p) + v * (-self.k_d) - self.c_ff
        return (ops.soft_clip(raw, 2.9, 2.3),)

    def closed_loop(self, x, w, ops):
        (a,) = self.law(x, ops)
        return [x[1], a + w[0]]

    def __call__(self, x):
        return np.array([float(self.law(list(np.asarray(x, float)), NUMPY_OPS)[0])])


def hold_station(system, scenario, gp):
    c_ff = float(gp.predict(np.array([[0.0]]))[0][0, 0])
    return HoldStation(0.0, c_ff)


def wrong_inputs(system, scenario, gp):
    law = HoldStation(0.0, 0.0)
    law.__class__ = type("Wide", (HoldStation,), {"__call__": lambda self, x: np.zeros(3)})
    return law
'''

SCENARIO = '''
name = "cart_user"
system = "{system}"
plant = "ode"
truth = "{truth}"
h = 0.5
horizon = 4
substeps = 3
max_steps = 12
x0 = [0.0, 0.0]
initial_observations = [-0.5, 0.0, 0.5]

[safe]
lo = [-1.0, -2.0]
hi = [0.5, 2.0]

[goal]
lo = [1.0, -0.5]
hi = [2.0, 0.5]

[gp]
sigma_f = 1.0
length_scale = 2.0
sigma_n = 0.01
domain_lo = [-2.0]
domain_hi = [4.0]

[cost]
explore = "info"
explore_dims = [0]

[planner]
candidates = 64
iterations = 3
elite = 8
polish_candidates = 128
polish_iterations = 2

[safety]
controller = "{controller}"
tau = 0.1
t_max = 10.0

[[unsafe]]
dims = [0]
lo = [3.0]
hi = [4.0]
'''


def write(tmp_path, system="models/cart.py:cart", truth="models/cart.py:push",
          controller="models/cart.py:hold_station", name="x.toml"):
    (tmp_path / "models").mkdir(exist_ok=True)
    (tmp_path / "models" / "cart.py").write_text(CART)
    path = tmp_path / name
    path.write_text(SCENARIO.format(system=system, truth=truth, controller=controller))
    return path


def test_user_system_loads_relative_to_the_scenario_file(tmp_path, monkeypatch):
    path = write(tmp_path)
    monkeypatch.chdir("/")  # the specs are resolved from the file's folder, not the cwd
    s = load_scenario(path)
    system = s.system_obj()
    assert system.name == "cart" and system.state_names == ("p", "v")
    assert s.system_obj() is system  # one object per spec: declared systems compare by identity
    assert s.system.endswith("models/cart.py:cart") and os.path.isabs(s.system.split(":")[0])
    assert system_planes(system) == ((0, 1), ())
    assert s.plane == (0, 1)


def test_user_system_runs_end_to_end_through_the_cli(tmp_path):
    path = write(tmp_path)
    rrd, mcap = tmp_path / "run.rrd", tmp_path / "run.mcap"
    env = dict(os.environ, MUJOCO_GL="egl")
    out = subprocess.run(
        [sys.executable, "-m", "safemm.cli", "run", "--scenario", str(path), "--summary-json",
         "-", "--rrd", str(rrd), "--mcap", str(mcap), "--steps", "12"],
        capture_output=True, text=True, env=env, cwd=tmp_path, timeout=600,
    )
    assert out.returncode == 0, out.stderr
    start = out.stdout.index("{")
    summary = json.loads(out.stdout[start:out.stdout.rindex("}") + 1])
    assert summary["system"] == "cart" and summary["scenario"] == "cart_user"
    assert 1 <= summary["steps"] <= 12
    assert summary["unsafe_entries"] == 0 and summary["safe"]
    assert summary["containment"]["violations"] == 0
    assert summary["return_certified_steps"] > 0
    assert summary["uncertified_fallback_steps"] == 0
    assert sum(summary["modes"].values()) == summary["steps"]
    assert len(summary["final_state"]) == 2 and np.all(np.isfinite(summary["final_state"]))
    assert rrd.stat().st_size > 0 and mcap.stat().st_size > 0


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"system": "models/none.py:cart"}, r"system = .*none\.py:cart.*no file"),
        ({"system": "models/cart.py:kart"}, r"system = .*has no attribute 'kart'; did you mean 'cart'"),
        ({"system": "models/cart.py:NUMBER"}, r"system = .*NUMBER.* is a int, not a system"),
        ({"system": "no_such_module_xyz:cart"}, r"cannot import 'no_such_module_xyz'"),
        ({"system": "cart"}, r"unknown system 'cart'.*'module:attribute'"),
        ({"truth": "models/cart.py:push_wrong"}, r"truth = .*push_wrong.* shape \(3, 2\).*expected \(3, 1\)"),
        ({"truth": "models/cart.py:NUMBER"}, r"truth = .*NUMBER.* not a function"),
        ({"truth": "reference_wind"}, r"truth = 'reference_wind' is a built-in truth"),
        ({"controller": "models/cart.py:NUMBER"}, r"safety.controller = .*NUMBER.* is a int"),
        ({"controller": "models/cart.py:nope"}, r"safety.controller = .*has no attribute 'nope'"),
    ],
)
def test_user_errors_name_the_offending_value(tmp_path, kw, match):
    path = write(tmp_path, **kw)
    with pytest.raises(ScenarioError, match=match):
        load_scenario(path)


def test_a_user_system_needs_a_safety_controller(tmp_path):
    path = write(tmp_path)
    text = path.read_text().replace('controller = "models/cart.py:hold_station"\n', "")
    path.write_text(text)
    with pytest.raises(ScenarioError, match="no built-in safety controller.*controller ="):
        load_scenario(path)


def test_system_params_reach_a_user_factory(tmp_path):
    path = write(tmp_path, system="models/cart.py:make_cart")
    text = path.read_text().replace("[safe]", "[system_params]\ngain = 2.0\n\n[safe]")
    path.write_text(text)
    assert load_scenario(path).system_obj().name == "cart"
    path.write_text(text.replace("gain = 2.0", "weight = 2.0"))
    with pytest.raises(ScenarioError, match=r"system_params \{'weight': 2.0\}.*failed"):
        load_scenario(path)


def test_bad_controllers_exit_2_with_one_line(tmp_path):
    path = write(tmp_path, controller="models/cart.py:wrong_inputs")
    out = subprocess.run(
        [sys.executable, "-m", "safemm.cli", "run", "--scenario", str(path), "--no-rrd",
         "--no-mcap"], capture_output=True, text=True, cwd=tmp_path, timeout=300,
        env=dict(os.environ, MUJOCO_GL="egl"),
    )
    assert out.returncode == 2, out.stderr
    lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
    assert lines[-1].startswith("safemm: error:") and "wrong_inputs" in lines[-1]
    assert "shape (3,)" in lines[-1]
    missing = write(tmp_path, system="models/gone.py:cart", name="y.toml")
    out = subprocess.run(
        [sys.executable, "-m", "safemm.cli", "run", "--scenario", str(missing), "--no-rrd",
         "--no-mcap"], capture_output=True, text=True, cwd=tmp_path, timeout=300,
    )
    assert out.returncode == 2
    assert [ln for ln in out.stderr.splitlines() if ln.strip()] == [
        ln for ln in out.stderr.splitlines() if ln.startswith("safemm: error:")
    ] and "gone.py" in out.stderr


def test_planes_of_a_declared_system(tmp_path):
    from safemm.declare import declare

    def make(planes):
        return declare("b", states={"x": "m", "y": "m", "vx": "m/s", "vy": "m/s"},
                       inputs={"a": "1"}, unknowns={"c": ("1", ("y",))}, input_box=([-1], [1]),
                       f=lambda x, u, w: [x[2], x[3], u[0] + w[0], -x[3]], planes=planes)

    assert system_planes(make((("x", "y"), ("vx", "vy")))) == ((0, 1), ((2, 3),))
    assert system_planes(make(((1, 0),))) == ((1, 0), ())
    assert system_planes(make(())) == ((0, 1), ((2, 3),))
    with pytest.raises(ScenarioError, match="'z' is not a state"):
        system_planes(make((("x", "z"),)))
    with pytest.raises(ScenarioError, match="repeats a state"):
        system_planes(make((("x", "x"),)))


def test_the_boat_example_declares_and_certifies():
    """The worked example loads as a built-in scenario: its system, truth and law."""
    s = load_scenario("boat_ode")
    boat = s.system_obj()
    assert boat.name == "boat" and boat.gp_inputs == (1,)
    assert s.plane == (0, 1) and s.extra_planes == ((2, 3),)
    from safemm.loop import build_episode

    ep = build_episode(s)
    law = ep.controller.safety
    assert law.hold == "continuous" and ep.plant.policy_dt == law.sample_dt
    assert ep.controller.certificate is not None  # the start is a certified return set
    np.testing.assert_allclose(law.w_nominal, ep.plant.truth(np.array([[1.5]]))[0], atol=0.05)


def test_the_boat_law_certifies_a_return_from_downstream_of_the_pier():
    """The station keeping's first poles are at most the drag (``StationKeeping``
    docstring): from rest 3 m downstream of the pier, where its inputs saturate, the
    return still certifies (with ``p1 = 0.8 > d`` its tube grew without bound in ``vx``)."""
    from safemm.loop import _bound_for, build_episode

    ep = build_episode(load_scenario("boat_ode"))
    law = ep.controller.safety
    assert law.poles[0] <= law.drag and law.poles[2] <= law.drag
    c, r = np.array([3.0, 1.5, 0.0, 0.0]), 0.15
    cert = ep.certifier.certify(_bound_for(ep), (c - r)[None], (c + r)[None])[0]
    assert cert.certified, cert.reason


def test_the_boat_reaches_the_dock_safely_with_every_return_certified():
    """``boat_ode`` end to end (planner seed 4, docs/user_systems.md, "Measured: the boat"): the dock
    is reached without an unsafe entry, a containment miss or an observation outside the
    band, and every step that is not part of the goal plan has a certified return."""
    import dataclasses

    from safemm.loop import run_scenario

    scn = dataclasses.replace(load_scenario("boat_ode"), seed=4)
    summary = run_scenario(scn, progress=False)
    assert summary["reached_goal"], summary
    assert summary["safe"] and summary["unsafe_entries"] == 0, summary
    assert summary["uncertified_fallback_steps"] == 0, summary
    assert summary["containment"]["violations"] == 0, summary
    assert summary["band_violations"] == 0, summary
    assert summary["steps"] < scn.max_steps, summary
