"""Truths as data: grid truths interpolate and clamp; GP-prior draws have the kernel's
covariance (checked statistically)."""

import numpy as np
import pytest

from safemm.plants.truthdata import TruthDataError, truth_from_data
from safemm.plants.truths import GridTruth, gp_prior_truth


def test_grid_truth_interpolates_its_nodes_and_clamps_outside():
    z = np.linspace(-2.0, 6.0, 9)
    vals = np.stack([np.sin(z), np.cos(z)], axis=-1)
    g = GridTruth((z,), vals)
    assert np.allclose(g(z[:, None]), vals, atol=1e-12)
    assert g(np.array([100.0])).tolist() == pytest.approx(vals[-1].tolist())
    assert g(np.array([-100.0])).tolist() == pytest.approx(vals[0].tolist())
    mid = g(np.array([[0.5]]))[0]
    assert abs(mid[0] - np.sin(0.5)) < 0.02 and abs(mid[1] - np.cos(0.5)) < 0.02
    x, y = np.linspace(0, 3, 7), np.linspace(-1, 1, 5)
    v = np.add.outer(x, y ** 2)
    g2 = GridTruth((x, y), v, clip=(0.0, 2.0))
    assert g2(np.array([[1.0, 0.5], [3.0, 1.0]]))[:, 0].tolist() == pytest.approx([1.25, 2.0])
    assert g2(np.zeros((3, 4, 2))).shape == (3, 4, 1)


@pytest.mark.parametrize("axes, values, needle", [
    (([0.0, 1.0, 0.5],), [1.0, 2.0, 3.0], "must increase strictly"),
    (([0.0, 1.0],), [1.0, 2.0, 3.0], "values must have shape (2,) + (p,)"),
    (([0.0, 1.0],), [1.0, np.nan], "non-finite"),
])
def test_grid_truth_rejects_bad_data(axes, values, needle):
    with pytest.raises(ValueError) as err:
        GridTruth(axes, values)
    assert needle in str(err.value)


def test_gp_prior_draws_have_the_kernel_covariance_1d():
    """Empirical covariance of 3000 draws at off-grid altitudes 0, l/2, l, 2l against
    sigma_f exp(-d^2 / (2 l^2)): within 4 standard errors."""
    sigma_f, ell, n = 5.0, 2.0, 3000
    pts = np.array([[0.13], [1.13], [2.13], [4.13]])
    w = np.array([gp_prior_truth(s, sigma_f=sigma_f, length_scale=ell, lo=[-3.0], hi=[7.0],
                                 outputs=2)(pts) for s in range(n)])  # (n, 4, 2)
    d = pts[:, 0][:, None] - pts[:, 0][None, :]
    k = sigma_f * np.exp(-d ** 2 / (2 * ell ** 2))
    se = sigma_f * np.sqrt((1 + (k / sigma_f) ** 2) / n)  # sd of a Gaussian covariance estimate
    for j in range(2):  # each output is a draw of the same prior
        x = w[:, :, j]
        assert np.all(np.abs(x.mean(axis=0)) < 4 * np.sqrt(sigma_f / n))
        emp = np.cov(x, rowvar=False)
        assert np.all(np.abs(emp - k) < 4 * se), (emp, k)
    # the two outputs are independent
    assert abs(np.corrcoef(w[:, 0, 0], w[:, 0, 1])[0, 1]) < 4 / np.sqrt(n)


def test_gp_prior_draws_have_the_kernel_covariance_2d():
    sigma_f, ell, n = 0.01, 1.5, 600
    pts = np.array([[0.1, 0.2], [1.6, 0.2], [0.1, 1.7], [1.16, 1.26]])
    w = np.array([gp_prior_truth(s, sigma_f=sigma_f, length_scale=ell, lo=[-1.0, -1.0],
                                 hi=[3.0, 3.0], outputs=1, mean=0.1)(pts)[:, 0] for s in range(n)])
    d2 = ((pts[:, None, :] - pts[None, :, :]) ** 2).sum(-1)
    k = sigma_f * np.exp(-d2 / (2 * ell ** 2))
    se = sigma_f * np.sqrt((1 + (k / sigma_f) ** 2) / n)
    assert np.all(np.abs(w.mean(axis=0) - 0.1) < 4 * np.sqrt(sigma_f / n))
    assert np.all(np.abs(np.cov(w, rowvar=False) - k) < 4 * se)


def test_gp_prior_draw_is_seeded_and_checks_its_arguments():
    a = gp_prior_truth(7, sigma_f=1.0, length_scale=1.0, lo=[0.0], hi=[5.0], outputs=1)
    b = gp_prior_truth(7, sigma_f=1.0, length_scale=1.0, lo=[0.0], hi=[5.0], outputs=1)
    c = gp_prior_truth(8, sigma_f=1.0, length_scale=1.0, lo=[0.0], hi=[5.0], outputs=1)
    z = np.linspace(0, 5, 11)[:, None]
    assert np.array_equal(a(z), b(z)) and not np.allclose(a(z), c(z))
    with pytest.raises(ValueError, match="needs lo < hi"):
        gp_prior_truth(0, sigma_f=1.0, length_scale=1.0, lo=[1.0], hi=[0.0], outputs=1)
    with pytest.raises(ValueError, match="sigma_f must be positive"):
        gp_prior_truth(0, sigma_f=0.0, length_scale=1.0, lo=[0.0], hi=[1.0], outputs=1)


def test_truth_from_data_builds_each_kind():
    g = truth_from_data({"kind": "grid", "axes": [[0.0, 5.0, 10.0]], "values": [[1, 2], [3, 4], [5, 6]]},
                        q=1, p=2)
    assert g(np.array([5.0])).tolist() == pytest.approx([3.0, 4.0])
    a = truth_from_data({"kind": "anchors", "length_scale": 2.0,
                         "outputs": [{"points": [[0.0], [4.0]], "values": [1.0, 3.0]},
                                     {"points": [[2.0]], "values": [5.0]}]}, q=1, p=2)
    assert a(np.array([0.0]))[0] == pytest.approx(1.0, abs=0.05)
    assert a(np.array([2.0]))[1] == pytest.approx(5.0, abs=0.05)
    d = truth_from_data({"kind": "gp_prior", "seed": 3, "sigma_f": 0.01, "length_scale": 1.5,
                         "lo": [-3.0, -7.0], "hi": [8.0, 7.0], "clip": [0.0, 0.8]}, q=2, p=1)
    assert d(np.zeros((5, 2))).shape == (5, 1)


@pytest.mark.parametrize("data, needle", [
    ({"kind": "grid", "axes": [[0.0, 1.0]], "valus": [1, 2]}, "unknown key 'truth_data.valus'"),
    ({"kind": "table"}, "unknown truth_data.kind 'table'"),
    ({"kind": "grid", "axes": [[0.0, 1.0], [0.0, 1.0]], "values": [1, 2]}, "truth_data.axes has 2 axes, the GP inputs are 1"),
    ({"kind": "grid", "axes": [[0.0, 1.0]], "values": [[1, 2, 3], [1, 2, 3]]}, "truth_data.values"),
    ({"kind": "anchors", "length_scale": 1.0, "outputs": [{"points": [[0.0]], "values": [1.0]}]},
     "truth_data.outputs has 1 entries, the unknown function has 2 outputs"),
    ({"kind": "gp_prior", "seed": -1, "sigma_f": 1.0, "length_scale": 1.0, "lo": [0.0], "hi": [1.0]},
     "truth_data.seed must be >= 0"),
])
def test_truth_from_data_errors_name_the_key(data, needle):
    with pytest.raises(TruthDataError) as err:
        truth_from_data(data, q=1, p=2)
    assert needle in str(err.value)


def test_paint_ice_gives_the_mujoco_car_the_drawn_map():
    from safemm.plants import CarPlant
    from safemm.plants.truthdata import paint_ice

    plant = CarPlant(0.5)
    try:
        g = gp_prior_truth(11, sigma_f=0.01, length_scale=1.5, lo=[-6.0, -10.0], hi=[11.0, 10.0],
                           outputs=1, clip=(-0.5, 0.5))
        painted = paint_ice(plant, g)
        x0, y0, s, nx, ny = plant.grid
        assert painted.shape == (nx, ny)
        centres = np.array([[x0 + s * 10.5, y0 + s * 20.5], [x0 + s * 40.5, y0 + s * 3.5]])
        assert np.allclose(plant.truth(centres), g(centres), atol=1e-12)
        # a measurement anywhere on a patch is the patch centre's value
        assert np.allclose(plant.observe_at(centres[0] + 0.1), g(centres[0]), atol=1e-12)
        with pytest.raises(ValueError, match=r"g = 1\.2 >= 1 .*clip the truth"):
            paint_ice(plant, GridTruth(([-6.0, 10.0], [-7.0, 7.0]), np.full((2, 2), 1.2)))
    finally:
        plant.close()


def test_shifted_pillars_move_their_markers():
    import mujoco

    from safemm.campaign.episodes import draw_params, episode_plant, episode_scenario
    from safemm.campaign.spec import spec_from_dict

    spec = spec_from_dict({"scenario": "quad", "campaign": {"name": "q", "episodes": 1,
                                                            "obstacles": {"shift": 0.3}}})
    p = draw_params(spec, 0)
    plant = episode_plant(spec, p, episode_scenario(spec, p))
    try:
        gid = mujoco.mj_name2id(plant.model, mujoco.mjtObj.mjOBJ_GEOM, "pillar_middle")
        # scene: pillar_middle at (x, y, z) = (0, 0, 5.5); state (y, z) -> world (y, z)
        assert plant.model.geom_pos[gid, 1:] == pytest.approx([p.unsafe_shift[2][0], 5.5 + p.unsafe_shift[2][2]])
        assert p.unsafe_shift[2][0] != 0.0
    finally:
        plant.close()
