"""MJCF models: every scene steps with random controls without MuJoCo warnings, the
generated road matches its generator and the ice map, and bad scenes fail loudly."""

from __future__ import annotations

import numpy as np
import pytest

from safemm.plants import CarPlant, QuadrotorPlant, models_dir, reference_ice
from safemm.plants.icy_road import RoadLayout, icy_road_xml
from safemm.plants.mjcommon import load_model, mujoco, warning_count

SCENES = ["scene_wind.xml", "scene_icy_road.xml", "quadrotor_2d.xml"]


@pytest.mark.parametrize("scene", SCENES)
def test_scene_steps_random_controls_without_warnings(scene):
    model = load_model(scene)
    data = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    lo, hi = model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1]
    for k in range(1000):
        if k % 50 == 0:
            data.ctrl[:] = rng.uniform(lo, hi)
        mujoco.mj_step(model, data)
    assert warning_count(data) == 0
    assert np.all(np.isfinite(data.qpos))


def test_models_dir_holds_the_scenes():
    for name in SCENES + ["car.xml", "README.md"]:
        assert (models_dir() / name).is_file(), name


def test_committed_road_matches_generator():
    text = (models_dir() / "scene_icy_road.xml").read_text()
    assert text == icy_road_xml(RoadLayout()), "run python -m safemm.plants.icy_road"


def test_patches_tile_the_road_with_ice_friction():
    layout = RoadLayout()
    model = load_model("scene_icy_road.xml")
    g_map = reference_ice()
    tyre = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "tyre_fl")
    centres, mus, colliding = [], [], []
    for i in range(layout.nx):
        for j in range(layout.ny):
            gid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f"ice_{i}_{j}")
            centres.append(model.geom_pos[gid].copy())
            mus.append(model.geom_friction[gid, 0])
            colliding.append(model.geom_contype[gid] | model.geom_conaffinity[gid])
            # each patch is a square of the grid spacing: adjacent, never overlapping
            np.testing.assert_allclose(model.geom_size[gid, :2], layout.size / 2)
    centres = np.array(centres)
    expected = layout.mu_dry * (1 - g_map(centres[:, :2])[:, 0])
    np.testing.assert_allclose(mus, expected, atol=1e-6)
    # the patches are the friction map only: the tyres collide with the plane "road"
    assert max(colliding) == 0
    road = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "road")
    assert model.geom_type[road] == mujoco.mjtGeom.mjGEOM_PLANE
    assert model.geom_conaffinity[road] & model.geom_contype[tyre]
    # centres on the grid: a patch's neighbours are exactly one patch size away
    xs, ys = np.unique(centres[:, 0].round(6)), np.unique(centres[:, 1].round(6))
    np.testing.assert_allclose(np.diff(xs), layout.size, atol=1e-6)
    np.testing.assert_allclose(np.diff(ys), layout.size, atol=1e-6)
    assert len(xs) * len(ys) == len(centres)
    np.testing.assert_allclose(centres[:, 2] + layout.thickness / 2, 0.0, atol=1e-9)


def test_quadrotor_model_is_eq_23():
    model = load_model("scene_wind.xml")
    body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "quadrotor")
    assert model.body_subtreemass[body] == pytest.approx(1.0)
    assert model.body_inertia[body][0] == pytest.approx(1.0)
    np.testing.assert_allclose(model.opt.gravity, [0, 0, -9.81])
    np.testing.assert_allclose(model.actuator_ctrlrange, [[-40, 40], [-2 * np.pi, 2 * np.pi]])
    # every non-quadrotor geom is visual only
    for g in range(model.ngeom):
        assert model.geom_contype[g] == 0 and model.geom_conaffinity[g] == 0


def test_car_geometry_matches_the_paper():
    model = load_model("scene_icy_road.xml")
    pos = {
        n: model.body_pos[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n)]
        for n in ("wheel_rl", "wheel_rr", "steer_fl", "steer_fr")
    }
    assert pos["wheel_rl"][0] == pytest.approx(-3.3) and pos["wheel_rr"][0] == pytest.approx(-3.3)
    assert pos["steer_fl"][0] == pytest.approx(2.2) and pos["steer_fr"][0] == pytest.approx(2.2)
    chassis = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "chassis")
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    # the whole car's centre of mass is the bicycle's reference point (the chassis origin)
    np.testing.assert_allclose(data.subtree_com[chassis][:2], data.xpos[chassis][:2], atol=1e-6)


def test_missing_file_names_the_path(tmp_path):
    missing = tmp_path / "nope.xml"
    with pytest.raises(FileNotFoundError, match="nope.xml"):
        QuadrotorPlant(scene=missing)
    with pytest.raises(FileNotFoundError, match="nope.xml"):
        CarPlant(scene=missing)


def test_invalid_file_names_the_path(tmp_path):
    bad = tmp_path / "broken.xml"
    bad.write_text("<mujoco><worldbody><body></mujoco>")
    with pytest.raises(ValueError, match="broken.xml"):
        QuadrotorPlant(scene=bad)


def test_missing_joint_is_named(tmp_path):
    text = (models_dir() / "quadrotor_2d.xml").read_text()
    text = text.replace('name="theta"', 'name="roll"').replace('joint="theta"', 'joint="roll"')
    scene = tmp_path / "renamed.xml"
    scene.write_text(text)
    with pytest.raises(ValueError, match="'theta'"):
        QuadrotorPlant(scene=scene)
    car = (models_dir() / "car.xml").read_text()
    car = car.replace('name="psi"', 'name="yaw"')
    scene = tmp_path / "car_renamed.xml"
    scene.write_text(car)
    with pytest.raises(ValueError, match="'psi'"):
        CarPlant(scene=scene)
