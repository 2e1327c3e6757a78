"""The MuJoCo boat (issue 12's worked example): the MJCF model steps without warnings and
carries the numbers of :class:`safemm.examples.boat.BoatParams`, the scene draws the
scenario's banks and rocks, the plant follows the declared ODE within the scenario's
``residual``, errors name what is missing, a declared system finds its MuJoCo plant, and
the ``boat`` scenario runs with both loggers through a forced fallback (the station
keeping sampled every physics step) and through the CLI."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import rerun as rr

from safemm.examples import boat as example
from safemm.plants import make_plant
from safemm.plants.boat import BoatPlant
from safemm.plants.boat_mismatch import step_mismatch
from safemm.plants.factory import mujoco_plant_factory
from safemm.plants.mjcommon import load_model, mujoco, warning_count
from safemm.plants.paths import models_dir
from safemm.scenario import ScenarioError, load_scenario, validate

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _fake_run import mcap_messages, rrd_entities, rrd_verify

H = 0.5


@pytest.fixture(scope="module")
def plant():
    p = BoatPlant(H)
    yield p
    p.close()


@pytest.mark.parametrize("scene", ["boat.xml", "scene_river.xml"])
def test_model_steps_random_controls_without_warnings(scene):
    model = load_model(scene)
    data = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    lo, hi = model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1]
    for k in range(1000):
        if k % 25 == 0:
            data.ctrl[:] = rng.uniform(lo, hi)
        mujoco.mj_step(model, data)
    assert warning_count(data) == 0
    assert np.all(np.isfinite(data.qpos)) and np.all(np.isfinite(data.sensordata))


def test_model_carries_the_boat_parameters(plant):
    p = example.PARAMS
    model = plant.model
    assert plant.mass == pytest.approx(p.mass)
    assert plant.hull_drag == pytest.approx(p.drag * p.mass)  # 20 N s/m
    assert plant.drag == pytest.approx(p.drag)
    np.testing.assert_allclose(model.actuator_ctrlrange, [[-60, 60], [-60, 60]])
    assert p.mass * p.a_max == pytest.approx(60.0)
    assert plant.dt == pytest.approx(example.PHYSICS_DT)
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
    assert model.nq == model.nv == 2  # slides x and y; no heave, no yaw
    # nothing collides: the water, banks and rocks are drawn, the scenario's boxes avoided
    assert not np.any(model.geom_contype) and not np.any(model.geom_conaffinity)


def test_scene_draws_the_scenarios_banks_and_rocks():
    model = load_model("scene_river.xml")
    scn = load_scenario("boat")
    drawn = {}
    for name in ("bank_south", "bank_north", "rock_0", "rock_1"):
        g = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)
        assert g >= 0, name
        c, s = model.geom_pos[g, :2], model.geom_size[g, :2]
        drawn[name] = (c - s, c + s)
    banks = [b for b in scn.unsafe if np.isinf(b.lo[0])]
    rocks = [b for b in scn.unsafe if np.isfinite(b.lo[0])]
    assert len(banks) == 2 and len(rocks) == 2
    south, north = sorted(banks, key=lambda b: b.lo[1])
    assert drawn["bank_south"][1][1] == pytest.approx(south.hi[1])
    assert drawn["bank_north"][0][1] == pytest.approx(north.lo[1])
    for rock, name in zip(sorted(rocks, key=lambda b: b.lo[1]), ("rock_0", "rock_1")):
        np.testing.assert_allclose(drawn[name][0], rock.lo[:2], atol=1e-9)
        np.testing.assert_allclose(drawn[name][1], rock.hi[:2], atol=1e-9)
    for name, box in (("safe_box", scn.safe), ("goal_box", scn.goal)):
        g = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)
        c, half = model.geom_pos[g, :2], model.geom_size[g, :2]
        np.testing.assert_allclose(c - half, box.lo[:2], atol=1e-9, err_msg=name)
        np.testing.assert_allclose(c + half, box.hi[:2], atol=1e-9, err_msg=name)
    key = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_KEY, "pier")
    np.testing.assert_allclose(model.key_qpos[key], scn.x0[:2])
    np.testing.assert_allclose(model.key_qpos[key], scn.safety.target)


def test_the_boat_scenario_is_boat_ode_on_the_mujoco_plant():
    """The same task: system, truth, start, sets, rocks, pier and step; the plant's own
    keys (plant, scene, physics_dt, residual) differ."""
    a, b = load_scenario("boat"), load_scenario("boat_ode")
    assert (a.plant, b.plant) == ("mujoco", "ode")
    for key in ("system", "truth", "x0", "h", "input_box", "safe", "goal", "unsafe"):
        assert getattr(a, key) == getattr(b, key), key
    assert a.safety.target == b.safety.target and a.safety.controller == b.safety.controller
    assert a.physics_dt == example.PHYSICS_DT


def test_one_step_matches_the_declared_ode_within_the_residual(plant):
    """Monte Carlo over random states on the river, corner and interior inputs and the
    station keeping: the worst deviation over a step stays below ``residual * h``."""
    residual = np.asarray(load_scenario("boat").planner.residual, float)
    rng = np.random.default_rng(7)
    box = plant.system.input_box
    law = example.StationKeeping((0.0, 1.5), box, plant.drag,
                                 float(plant.truth(np.array([[1.5]]))[0, 0]), sample_dt=plant.dt)
    worst = np.zeros(4)
    for k in range(24):
        x0 = np.array([rng.uniform(-3, 10), rng.uniform(0.5, 9.5), rng.uniform(-3, 3),
                       rng.uniform(-3, 3)])
        if k % 4 == 3:
            action = law
        elif k % 2:
            action = np.where(rng.random(2) < 0.5, box.lo, box.hi)
        else:
            action = rng.uniform(box.lo, box.hi)
        rec = step_mismatch(plant, x0, action)
        worst = np.maximum(worst, rec.dev)
        assert rec.obs_err < 1e-9, (k, rec.obs_err)
    assert np.all(worst <= residual * H), (worst, residual * H)
    assert np.all(worst > 0)  # a real integration, not the ODE copied


def test_observation_is_the_current_at_the_step_end(plant):
    plant.reset([2.0, 5.0, 0.5, 0.3])
    out = plant.step(np.array([0.4, -0.2]))
    assert out.z_obs == pytest.approx([out.x[1]])
    assert out.w_obs == pytest.approx(example.river_current(out.z_obs.reshape(1, 1))[0], abs=1e-12)
    assert out.path.shape == (plant.substeps + 1, 4)
    np.testing.assert_allclose(out.path[-1], out.x, atol=1e-12)
    np.testing.assert_allclose(out.path_t[[0, -1]], [0.0, H])


def test_feedback_law_is_sampled_every_physics_step(plant):
    calls = []

    def law(x):
        calls.append(np.array(x))
        return np.array([0.1, 0.0])

    plant.reset([0.0, 1.5, 0.0, 0.0])
    plant.step(law)
    assert len(calls) == plant.substeps == round(H / example.PHYSICS_DT)


def test_missing_mjcf_names_the_path(tmp_path):
    missing = tmp_path / "no_river.xml"
    with pytest.raises(FileNotFoundError, match="no_river.xml"):
        BoatPlant(scene=missing)


def test_missing_names_and_weak_motors_are_errors(tmp_path):
    text = (models_dir() / "boat.xml").read_text()
    cases = {
        "sensor": (text.replace('name="accel"', 'name="imu"'), "'accel'"),
        "numeric": (text.replace('name="hull_drag"', 'name="drag"'), "'hull_drag'"),
        "motor": (text.replace('ctrlrange="-60 60"', 'ctrlrange="-30 30"'), "thrust_x"),
    }
    for what, (xml, match) in cases.items():
        scene = tmp_path / f"{what}.xml"
        scene.write_text(xml)
        with pytest.raises(ValueError, match=match):
            BoatPlant(scene=scene)


def test_a_drag_other_than_the_declared_one_warns(tmp_path):
    scene = tmp_path / "boat.xml"
    scene.write_text((models_dir() / "boat.xml").read_text().replace('data="20"', 'data="30"'))
    with pytest.warns(UserWarning, match="0.75 1/s differs from the declared system's drag 0.5"):
        BoatPlant(scene=scene).close()


def test_plant_refuses_another_system():
    from safemm.systems import make_system

    with pytest.raises(ValueError, match="states"):
        BoatPlant(system=make_system("car"))


def test_declared_system_finds_its_mujoco_plant(tmp_path):
    p = make_plant("mujoco", "boat", h=H, system=example.boat, truth=example.river_current)
    try:
        assert isinstance(p, BoatPlant)
    finally:
        p.close()
    # a user's module may ship the plant next to its system; without one: a clear error
    (tmp_path / "skiff.py").write_text(
        "from safemm.declare import declare\n"
        "from safemm.plants.boat import BoatPlant\n"
        "def f(x, u, w):\n"
        "    return [x[2], x[3], u[0] - 0.5 * (x[2] - w[0]), u[1] - 0.5 * x[3]]\n"
        "skiff = declare('skiff', states={'x': 'm', 'y': 'm', 'vx': 'm/s', 'vy': 'm/s'},\n"
        "                inputs={'ax': 'm/s^2', 'ay': 'm/s^2'}, unknowns={'c': ('m/s', ('y',))},\n"
        "                input_box=([-1.5, -1.5], [1.5, 1.5]), f=f)\n"
    )
    (tmp_path / "skiff_plant.py").write_text(
        (tmp_path / "skiff.py").read_text()
        + "def mujoco_plant(system, *, h, truth=None, scene=None, physics_dt=None):\n"
        "    return BoatPlant(h, system=system, current=truth)\n"
    )
    base = load_scenario("boat")
    with pytest.raises(ScenarioError, match="no MuJoCo plant"):
        validate(dataclasses.replace(base, system=f"{tmp_path / 'skiff.py'}:skiff"))
    own = dataclasses.replace(base, system=f"{tmp_path / 'skiff_plant.py'}:skiff")
    validate(own)
    factory = mujoco_plant_factory(own.system_obj())
    p = factory(own.system_obj(), h=H, truth=example.river_current)
    try:
        assert isinstance(p, BoatPlant) and p.system.name == "skiff"
    finally:
        p.close()


@pytest.fixture(scope="module")
def fallback_run(tmp_path_factory):
    """The boat scenario with every solve refused: the station keeping (a feedback law the
    plant samples every physics step) from a start drifting north and downstream at speed,
    towards the rock at x in [3.5, 5], y in [3.2, 4.7], with both loggers writing files
    (rerun strict) and camera frames."""
    from safemm.logging import McapLogger, RerunLogger, default_blueprint
    from safemm.loop import run_scenario
    from safemm.planner import Planner

    folder = tmp_path_factory.mktemp("boat_fallback")
    scn = dataclasses.replace(load_scenario("boat"), x0=(2.0, 2.0, 1.0, 0.8))
    rrd, mcap = folder / "boat.rrd", folder / "boat.mcap"
    real_solve = Planner.solve

    def refuse(self, *a, **kw):
        res = real_solve(self, *a, **kw)
        return dataclasses.replace(res, feasible=False, status="infeasible",
                                   violation=max(res.violation, 1.0))

    def loggers(info, gp0):
        rec = rr.RecordingStream("test-boat-mujoco")
        rec.save(str(rrd), default_blueprint=default_blueprint(info, gp0))
        return [RerunLogger(rec, frames=True), McapLogger(mcap, frames=True)]

    records = []
    strict = rr.strict_mode()
    rr.set_strict_mode(True)
    try:
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(Planner, "solve", refuse)
            summary = run_scenario(scn, loggers=loggers, steps=6, progress=False, frames=True,
                                   on_step=records.append)
    finally:
        rr.set_strict_mode(strict)
    return summary, records, rrd, mcap, scn


def test_forced_fallback_is_safe_contained_and_logged(fallback_run):
    from safemm.logging.replay import read_run

    summary, records, rrd, mcap, scn = fallback_run
    assert not summary["interrupted"] and "error" not in summary
    assert summary["steps"] == len(records) == 6
    assert summary["fallback_steps"] == 6 and {r.mode for r in records} == {"fallback"}
    assert summary["safe"] is True and summary["unsafe_entries"] == 0
    assert not any(r.unsafe_hit for r in records)
    assert summary["containment"]["violations"] == 0
    assert any(r.containment_checked for r in records)
    assert summary["band_violations"] == 0
    uncertified = sum(not r.return_certified for r in records)
    assert summary["uncertified_fallback_steps"] == uncertified
    assert summary["return_certified_steps"] == len(records) - uncertified > 0
    for r in records:
        assert np.all(np.isfinite(r.u))
        assert r.plant_path.shape == (round(H / example.PHYSICS_DT) + 1, 4)
        for b in scn.unsafe:
            assert not np.any(np.all((r.plant_path >= b.lo) & (r.plant_path <= b.hi), axis=1))
    # the law pulls the boat back towards the pier: slower and nearer at the end
    assert abs(records[-1].x_next[3]) < abs(scn.x0[3])
    rc, out = rrd_verify(rrd)
    assert rc == 0, out
    # the 3-D world: the hull's geoms in its body's frame, posed every step; the camera
    ents = rrd_entities(rrd)
    assert any(e.startswith("world/bodies/boat/") for e in ents), sorted(ents)
    assert ents["world/bodies/boat"]["rows"] >= len(records)
    assert ents["camera"]["rows"] == len(records)
    assert mcap_messages(mcap, "/scene/mujoco") and mcap_messages(mcap, "/tf/mujoco")
    back = read_run(mcap)
    assert not back.truncated and len(back.steps) == len(records)
    assert len(mcap_messages(mcap, "/run/record")) == len(records)
    assert sorted(back.frames) == list(range(len(records)))
    assert back.metadata["run"]["system"] == "boat"


def test_cli_runs_the_boat_scenario(tmp_path):
    rrd, mcap = tmp_path / "b.rrd", tmp_path / "b.mcap"
    proc = subprocess.run(
        [sys.executable, "-m", "safemm.cli", "run", "boat", "--steps", "2", "--no-frames",
         "--rrd", str(rrd), "--mcap", str(mcap), "--summary-json", "-"],
        capture_output=True, text=True, timeout=120, cwd=tmp_path,
        env=dict(os.environ, MUJOCO_GL="egl"),
    )
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout[proc.stdout.index("{"):proc.stdout.rindex("}") + 1])
    assert summary["steps"] == 2 and summary["unsafe_entries"] == 0
    assert rrd.stat().st_size > 0 and mcap.stat().st_size > 0


def _field(msg: dict, path: str):
    """Follow a Foxglove message path such as ``c.mean[:]`` in a decoded JSON message."""
    node = msg
    for part in path.replace("[:]", "").split("."):
        node = node[part]
    return node


def test_foxglove_layout_of_the_boat_reads_the_runs_messages(fallback_run):
    """The shipped layout is the generated one, and every topic and plot path it shows is
    in the boat run's MCAP."""
    from safemm.logging.foxglove_layout import foxglove_layout, layout_path

    _, _, _, mcap, _ = fallback_run
    shipped = json.loads(layout_path("boat").read_text())
    assert shipped == foxglove_layout("boat")  # regenerate: python -m safemm.logging.foxglove_layout
    cfg = shipped["configById"]
    for pid in (i for i in cfg if i.startswith("3D!")):
        for topic in cfg[pid]["topics"]:
            assert mcap_messages(mcap, topic), (pid, topic)
    for pid in (i for i in cfg if i.startswith("Plot!")):
        c = cfg[pid]
        paths = [p for s in c["paths"] for p in (s["value"], s.get("xValuePath")) if p]
        paths += [c["xAxisPath"]["value"]] if c.get("xAxisPath") else []
        for path in paths:
            topic, field = path.split(".", 1)
            msgs = mcap_messages(mcap, topic)
            assert msgs, (pid, topic)
            node = _field(msgs[-1][1], field)
            if path.endswith("[:]"):
                # the certified bounds are those a plan used: none while every solve is refused
                assert isinstance(node, list) and (node or ".bounds." in path), path
            else:
                assert node is None or isinstance(node, (int, float)), path
