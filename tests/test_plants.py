"""Plants: OdePlant against an independent integration, MuJoCo against the ODE, the
observations against the ground truth, and bad input."""

from __future__ import annotations

import numpy as np
import pytest

from safemm.plants import (
    CarPlant,
    OdePlant,
    Plant,
    QuadrotorPlant,
    RandomWind,
    ReferenceWind,
    StepOutcome,
    make_plant,
    reference_ice,
)
from safemm.plants.mjcommon import mujoco
from safemm.plants.truths import ICE_ANCHORS, WIND_G1_ANCHORS, WIND_G2_ANCHORS
from safemm.systems import make_system


def rk4(system, truth, x0, u, h, n):
    """Independent fixed-step classical RK4 of ``x' = f(x, u, g(x))``."""
    gp = list(system.gp_inputs)

    def f(x):
        return system.f(x, u, truth(x[gp]))

    x, dt = np.array(x0, float), h / n
    for _ in range(n):
        k1 = f(x)
        k2 = f(x + dt / 2 * k1)
        k3 = f(x + dt / 2 * k2)
        k4 = f(x + dt * k3)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


@pytest.fixture(scope="module")
def quad():
    plant = QuadrotorPlant()
    yield plant
    plant.close()


@pytest.fixture(scope="module")
def car():
    plant = CarPlant()
    yield plant
    plant.close()


# -- ground truths -----------------------------------------------------------------------


def test_reference_ice_passes_through_its_anchors():
    a = np.asarray(ICE_ANCHORS)
    g = reference_ice()(a[:, :2])[:, 0]
    np.testing.assert_allclose(g, np.clip(a[:, 2], 0, 0.8), atol=2e-3)
    z = np.random.default_rng(0).uniform([-2, -6], [7, 6], size=(500, 2))
    vals = reference_ice()(z)
    assert vals.shape == (500, 1) and vals.min() >= 0 and vals.max() <= 0.8


def test_reference_wind_passes_near_its_anchors():
    wind = ReferenceWind()
    for k, anchors in enumerate((WIND_G1_ANCHORS, WIND_G2_ANCHORS)):
        a = np.asarray(anchors)
        # sigma_n = 0.1 against sigma_f = 5: the mean passes within a few noise levels
        np.testing.assert_allclose(wind(a[:, :1])[:, k], a[:, 1], atol=0.1)
    assert wind(np.zeros((3, 1))).shape == (3, 2)


def test_random_wind_is_seeded_bounded_and_smooth():
    z = np.linspace(-10, 15, 2001)[:, None]
    a, b, c = RandomWind(3)(z), RandomWind(3)(z), RandomWind(4)(z)
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 0.1
    lo, hi = RandomWind(3).bound
    for seed in range(20):
        w = RandomWind(seed)(z)
        assert w.min() >= lo and w.max() <= hi
        # smooth: slope bounded by amplitude * max |omega| (finite differences)
        slope = np.abs(np.diff(w, axis=0) / np.diff(z, axis=0)).max()
        assert slope <= 2.0 * np.abs(RandomWind(seed).omega).max() + 1e-6
    with pytest.raises(ValueError, match="length"):
        RandomWind(0, length=-1.0)


# -- ODE plant ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    "name, truth, x0, u, h",
    [
        ("car", reference_ice(), [-1.5, 0.0, 0.0, 0.0], [400.0, 0.8], 0.05),
        ("quadrotor", ReferenceWind(), [-3.0, 0.0, -0.25, 0.0, 0.0, 0.0], [30.0, 4.0], 0.2),
    ],
)
def test_ode_plant_matches_independent_rk4(name, truth, x0, u, h):
    system = make_system(name)
    plant = OdePlant(system, truth, h, path_points=5)
    plant.reset(x0)
    x = np.array(x0, float)
    for _ in range(3):
        out = plant.step(u)
        x_ref = rk4(system, truth, x, np.asarray(u, float), h, 2000)
        np.testing.assert_allclose(out.x, x_ref, atol=1e-8)
        x = x_ref
        assert out.path.shape == (5, system.n) and out.path_t[-1] == pytest.approx(h)
        np.testing.assert_array_equal(out.path[-1], out.x)
        # noise-free observation: the truth at the step end
        np.testing.assert_allclose(out.w_obs, truth(out.x[list(system.gp_inputs)]), atol=1e-9)


def test_ode_plant_noise_and_unmeasurable_car():
    system = make_system("quadrotor")
    plant = OdePlant(system, ReferenceWind(), 0.2, obs_noise=0.1, seed=1)
    plant.reset([0, 0, 0, 0, 0, 0])
    errs = [plant.observe_at([0.5]) - ReferenceWind()(np.array([0.5])) for _ in range(400)]
    assert np.std(errs) == pytest.approx(0.1, rel=0.15)
    car = OdePlant(make_system("car"), reference_ice(), 0.05)
    car.reset([0, 0, 0, 1.0])
    out = car.step([0.0, 0.2])
    assert out.z_obs is None and out.w_obs is None


@pytest.mark.parametrize("kind", ["ode", "mujoco"])
@pytest.mark.parametrize("name", ["car", "quadrotor"])
def test_bad_controls_raise(kind, name, car, quad):
    plant = {"car": car, "quadrotor": quad}[name] if kind == "mujoco" else make_plant(
        "ode", name, h=0.05
    )
    plant.reset(np.zeros(plant.system.n))
    m = plant.system.m
    first = plant.system.input_names[0]
    with pytest.raises(ValueError, match=f"NaN: {plant.system.input_names[1]}=nan"):
        plant.step([0.0, np.nan])
    with pytest.raises(ValueError, match=first):
        plant.step([plant.system.input_box.hi[0] * 1.01] + [0.0] * (m - 1))
    with pytest.raises(ValueError, match=plant.system.input_names[1]):
        plant.step([0.0, np.inf])
    with pytest.raises(ValueError, match="components"):
        plant.step([0.0] * (m + 1))
    with pytest.raises(ValueError, match="x0"):
        plant.reset([np.nan] * plant.system.n)


def test_plants_satisfy_the_protocol(car, quad):
    for plant in (car, quad, make_plant("ode", "quadrotor", h=0.2)):
        assert isinstance(plant, Plant)


def test_h_must_be_whole_number_of_physics_steps():
    with pytest.raises(ValueError, match="whole number"):
        QuadrotorPlant(h=0.2005)
    with pytest.raises(ValueError, match="whole number"):
        CarPlant(h=0.5, physics_dt=0.0007)


def test_make_plant_kinds_and_errors():
    assert isinstance(make_plant("ode", "car", h=0.05), OdePlant)
    with pytest.raises(ValueError, match="kind"):
        make_plant("gazebo", "car", h=0.05)
    with pytest.raises(ValueError, match="system"):
        make_plant("ode", "boat", h=0.05)
    with pytest.raises(ValueError, match="scene"):
        make_plant("ode", "car", h=0.05, scene="x.xml")
    with pytest.raises(ValueError, match="truth"):
        make_plant("mujoco", "car", h=0.5, truth=reference_ice())
    wind = RandomWind(0)
    q = make_plant("mujoco", "quadrotor", h=0.2, truth=wind)
    np.testing.assert_allclose(q.truth(np.array([[1.0]])), wind(np.array([[1.0]])))
    q.close()


# -- MuJoCo quadrotor ---------------------------------------------------------------------


@pytest.mark.parametrize("wind", [ReferenceWind(), RandomWind(7)])
def test_quadrotor_matches_ode_and_observes_the_wind(quad, wind):
    quad.wind = wind
    ode = OdePlant(quad.system, wind, quad.h)
    x0 = np.array([-3.0, 0.0, -0.25, 0.0, 0.0, 0.0])
    quad.reset(x0)
    ode.reset(x0)
    rng = np.random.default_rng(5)
    box = quad.system.input_box
    for _ in range(10):  # 2 s
        u = rng.uniform(box.lo, box.hi)
        a, b = quad.step(u), ode.step(u)
        assert isinstance(a, StepOutcome)
        np.testing.assert_allclose(a.x, b.x, atol=1e-3, rtol=0)
        np.testing.assert_allclose(a.w_obs, wind(a.z_obs), atol=1e-3)
        assert a.path.shape == (quad.substeps + 1, 6)
        np.testing.assert_array_equal(a.path[-1], a.x)
    assert quad.warnings == 0
    quad.wind = ReferenceWind()


# -- MuJoCo car ---------------------------------------------------------------------------


def test_car_lost_share_depends_on_position_not_on_command():
    plant = CarPlant(h=0.05)
    z0 = np.array([2.0, 1.0])  # the iciest spot, g about 0.2
    obs = []
    for delta in (-np.pi / 3, -0.5, 0.0, 0.5, np.pi / 3):
        for a in (-6.0, -3.0, -0.5, 0.5, 3.0, 6.0):
            plant.reset([z0[0], z0[1], 0.3, 0.0])
            plant.step([0.0, delta])  # let the steering settle at rest
            out = plant.step([a, delta])
            assert out.w_obs is not None, (a, delta)
            assert np.abs(out.z_obs - z0).max() < 0.02
            obs.append(out.w_obs[0])
            # measured 2e-9: the servos track v_ref = v0 + int (1 - g) a to 0.16 % a step
            assert abs(out.w_obs[0] - plant.truth(out.z_obs)[0]) <= 1e-4
    obs = np.array(obs)
    # X = 2 is a patch edge: the observations come from two neighbouring patches
    assert obs.max() - obs.min() <= 0.02
    assert plant.truth(z0)[0] > 0.15
    assert plant.warnings == 0
    plant.close()


def test_car_follows_the_bicycle_on_a_moderate_manoeuvre(car):
    """Speeds up to 2 m/s, steering jumps up to 0.3 rad, 2 s without restarting the
    bicycle. Measured on this manoeuvre: 9.7e-4 m (X), 2.1e-4 m (Y), 7e-5 rad (psi),
    1e-4 m/s (v); the X error is the first-order position update of MuJoCo's
    semi-implicit Euler (``a dt t / 2``). Tolerances about twice the measurement."""
    ode = OdePlant(car.system, car.truth, car.h, path_points=car.substeps + 1)
    x0 = np.array([-1.5, 0.0, 0.0, 0.0])
    car.reset(x0)
    ode.reset(x0)
    worst = np.zeros(4)
    for u in [(3.0, 0.3), (1.0, 0.6), (-1.0, 0.3), (-2.0, 0.0)]:
        a, b = car.step(u), ode.step(u)
        worst = np.maximum(worst, np.abs(a.path - b.path).max(axis=0))
        if a.w_obs is not None:
            assert abs(a.w_obs[0] - car.truth(a.z_obs)[0]) <= 1e-4
    assert np.all(worst <= [2e-3, 5e-4, 2e-4, 3e-4]), worst
    assert car.warnings == 0


def test_car_follows_the_bicycle_over_the_whole_input_box(car):
    """Full steering swings (-pi/3 <-> pi/3) at speeds up to 5 m/s with the extreme
    accelerations, the bicycle restarted from the car at every step (the planner's
    per-step prediction). Measured: 1.4e-3 m (X), 1.5e-3 m (Y), 2.9e-4 rad (psi),
    9.5e-3 m/s (v: the servos' residual of 0.16 % of the 7 m/s velocity jump in the first
    physics step after a swing). ``python -m safemm.plants.mismatch --manoeuvres 60``:
    worst 1.7e-3 m, 1.7e-3 m, 3e-4 rad, 9.6e-3 m/s."""
    ode = OdePlant(car.system, car.truth, car.h, path_points=car.substeps + 1)
    car.reset([0.0, 0.5, 0.4, 4.0])
    worst, fastest = np.zeros(4), 0.0
    top = np.pi / 3
    for u in [(2.0, top), (0.0, -top), (-6.0, top), (6.0, -top), (-4.0, 0.0), (-6.0, top)]:
        a = car.step(u)
        ode.reset(a.path[0])
        b = ode.step(u)
        worst = np.maximum(worst, np.abs(a.path - b.path).max(axis=0))
        fastest = max(fastest, np.abs(a.path[:, 3]).max())
        if a.w_obs is not None:
            assert abs(a.w_obs[0] - car.truth(a.z_obs)[0]) <= 1e-4
    assert fastest > 4.9
    assert np.all(worst <= [3e-3, 3e-3, 6e-4, 0.02]), worst
    assert car.warnings == 0


def test_car_tyres_carry_the_weight_through_steering_swings():
    """The tyre contacts stay closed and carry the car's weight while the hub servos
    swing the velocity (frictional contacts under stiff servos lifted the car)."""
    plant = CarPlant(h=0.002, obs_window=0.001)
    weight = -plant.model.opt.gravity[2] * plant.model.body_subtreemass[0]
    force = np.zeros(6)
    plant.reset([0.0, 0.0, 0.2, 5.0])
    for k in range(150):
        plant.step([6.0 if k < 75 else -6.0, np.pi / 3 if (k // 25) % 2 else -np.pi / 3])
        assert plant.data.ncon >= 4, k  # 5 or more on patch edges
        total = 0.0
        for i in range(plant.data.ncon):
            mujoco.mj_contactForce(plant.model, plant.data, i, force)
            total += force[0]
        assert 0.7 * weight <= total <= 1.3 * weight, (k, total / weight)
    assert plant.warnings == 0
    plant.close()


def test_car_straight_line_is_exact_on_dry_and_ice(car):
    """Measured: v within 5e-5 m/s; X within 1.5e-3 m, the first-order position update
    ``a dt t / 2`` of MuJoCo's semi-implicit Euler."""
    ode = OdePlant(car.system, car.truth, car.h, path_points=car.substeps + 1)
    for x0 in ([-1.5, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 1.0]):
        car.reset(x0)
        ode.reset(x0)
        for u in [(6.0, 0.0), (-4.0, 0.0)]:
            a, b = car.step(u), ode.step(u)
            np.testing.assert_allclose(a.x, b.x, atol=2e-3)
            assert abs(a.x[3] - b.x[3]) <= 2e-4


def test_lower_friction_patch_lowers_the_acceleration(car):
    x0 = np.array([-1.0, 0.0, 0.0, 0.0])  # dry road (g = 0 here)
    car.reset(x0)
    dry = car.step([4.0, 0.0]).x[3]
    ids = np.unique(car.patch_at(np.stack(np.meshgrid(
        np.linspace(-1.2, 0.5, 40), np.linspace(-0.3, 0.3, 10)), -1).reshape(-1, 2)))
    saved = car.model.geom_friction[ids].copy()
    try:
        car.model.geom_friction[ids, 0] = 0.5 * car.mu_dry
        assert car.truth([[-0.5, 0.0]])[0, 0] == pytest.approx(0.5)
        car.reset(x0)
        out = car.step([4.0, 0.0])
        icy = out.x[3]
        assert icy == pytest.approx(0.5 * dry, rel=0.02)
        assert out.w_obs[0] == pytest.approx(0.5, abs=1e-3)
    finally:
        car.model.geom_friction[ids] = saved


def test_patch_lookup_is_the_patch_under_each_tyre(car):
    car.reset([1.3, 0.4, 0.9, 0.0])
    tyres = {mujoco.mj_name2id(car.model, mujoco.mjtObj.mjOBJ_GEOM, f"tyre_{w}") for w in
             ("fl", "fr", "rl", "rr")}
    road = mujoco.mj_name2id(car.model, mujoco.mjtObj.mjOBJ_GEOM, "road")
    half = car.grid[2] / 2
    seen = 0
    for i in range(car.data.ncon):
        c = car.data.contact[i]
        assert {c.geom1, c.geom2} <= tyres | {road} and road in (c.geom1, c.geom2)
        patch = car.patch_at(c.pos[:2])
        # the patch box returned by the lookup holds the contact point
        assert np.all(np.abs(c.pos[:2] - car.model.geom_pos[patch][:2]) <= half + 1e-9)
        assert car.truth(c.pos[:2])[0] == pytest.approx(
            1 - car.model.geom_friction[patch, 0] / car.mu_dry
        )
        seen += 1
    assert seen == 4


def test_car_state_conventions(car):
    car.reset([1.0, -2.0, 0.7, -1.5])
    np.testing.assert_allclose(car.state, [1.0, -2.0, 0.7, -1.5], atol=1e-9)
    out = car.step([0.0, 0.0])
    # rolling backwards along the heading
    assert out.x[3] < 0 and out.x[0] < 1.0 and out.x[1] < -2.0
    assert out.z_obs is None


# -- rendering ----------------------------------------------------------------------------


@pytest.mark.parametrize("which", ["car", "quad"])
def test_render_returns_a_frame(which, car, quad):
    plant = car if which == "car" else quad
    plant.reset(np.zeros(plant.system.n))
    try:
        frame = plant.render()
    except (RuntimeError, mujoco.FatalError) as err:  # no usable GL backend here
        pytest.skip(f"offscreen rendering unavailable: {err}")
    assert frame.shape == (360, 480, 3) and frame.dtype == np.uint8
    assert frame.std() > 5.0
    assert OdePlant(make_system("car"), reference_ice(), 0.05).render() is None


def test_models_dir_search_order(tmp_path, monkeypatch):
    from safemm.plants.paths import models_dir

    monkeypatch.setenv("SAFEMM_MODELS", str(tmp_path))
    assert models_dir() == tmp_path
    monkeypatch.setenv("SAFEMM_MODELS", str(tmp_path / "missing"))
    assert (models_dir() / "scene_wind.xml").is_file()  # falls back to the repository's
