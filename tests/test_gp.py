"""Oracles for safemm.gp: a from-scratch posterior, scikit-learn, brute-force range
queries and dense sampling of the band over random boxes."""

from __future__ import annotations

import inspect
import itertools
import zlib

import numpy as np
import pytest
from sklearn.exceptions import NotFittedError
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel
from threadpoolctl import threadpool_limits

from safemm.gp import GPLearner, kernel_metric
from safemm.tables import sparse_table as _sparse_table

QUAD = dict(sigma_f=5.0, length_scale=2.0, sigma_n=0.1, domain_lo=-3.0, domain_hi=13.0)
CAR = dict(sigma_f=0.01, length_scale=1.5, sigma_n=0.001, domain_lo=[-3.0, -7.0],
           domain_hi=[8.0, 7.0])
QUAD_ANCHORS = np.array([(-3, 3), (0, 1), (2, 4), (5, 4), (8, 5), (10, 3)], dtype=float)


def numpy_posterior(Z, W, z, sigma_f, ls, sigma_n):
    """Textbook GP posterior with dense solves (no Cholesky)."""
    ls = np.broadcast_to(np.asarray(ls, float), (Z.shape[1],))

    def k(a, b):
        d = (a[:, None, :] - b[None, :, :]) / ls
        return sigma_f * np.exp(-0.5 * (d * d).sum(-1))

    K = k(Z, Z) + sigma_n**2 * np.eye(len(Z))
    ks = k(z, Z)
    mean = ks @ np.linalg.solve(K, W)
    var = sigma_f - np.einsum("ij,ji->i", ks, np.linalg.solve(K, ks.T))
    return mean, np.sqrt(np.maximum(var, 0.0))


def smooth_data(rng, n, lo, hi, scale, spread=0.1):
    """``n`` noisy observations of a random smooth function, some inputs outside."""
    lo = np.atleast_1d(lo)
    hi = np.atleast_1d(hi)
    width = hi - lo
    Z = rng.uniform(lo - spread * width, hi + spread * width, (n, lo.size))
    freq = rng.normal(0.0, 1.0, (lo.size, 3))
    phase = rng.uniform(0, 2 * np.pi, 3)
    W = scale * np.sin(Z @ freq + phase)[:, :2] + 0.05 * scale * rng.standard_normal((n, 2))
    return Z, W


def random_boxes(rng, b, lo, hi):
    """Boxes from tiny to larger than the domain, some partly or fully outside."""
    lo = np.atleast_1d(lo)
    hi = np.atleast_1d(hi)
    width = hi - lo
    centre = rng.uniform(lo - 0.25 * width, hi + 0.25 * width, (b, lo.size))
    half = width * 10.0 ** rng.uniform(-6.0, 0.1, (b, lo.size))
    return centre - half, centre + half


@pytest.fixture(autouse=True, scope="module")
def _one_blas_thread():
    """Small dense solves run faster single-threaded on the shared 2-core machine."""
    with threadpool_limits(1):
        yield


# -- posterior ----------------------------------------------------------------------------
@pytest.mark.parametrize(
    "q, p, ls", [(1, 2, 2.0), (2, 1, 1.5), (2, 2, (0.7, 2.5))], ids=["1d", "2d", "2d-ard"]
)
def test_predict_matches_numpy_and_sklearn(q, p, ls):
    rng = np.random.default_rng(1)
    dlo, dhi = np.zeros(q), np.full(q, 10.0)
    Z, W = smooth_data(rng, 40, dlo, dhi, 2.0)
    W = W[:, :p]
    gp = GPLearner(sigma_f=3.0, length_scale=ls, sigma_n=0.05, domain_lo=dlo, domain_hi=dhi,
                   cells=30).fit(Z, W)
    z = rng.uniform(-5, 15, (300, q))
    mean, sd = gp.predict(z)
    assert mean.shape == sd.shape == (300, p)
    m0, s0 = numpy_posterior(Z, W, z, 3.0, ls, 0.05)
    np.testing.assert_allclose(mean, m0, atol=1e-9)
    np.testing.assert_allclose(sd, np.broadcast_to(s0[:, None], sd.shape), atol=1e-9)
    kern = ConstantKernel(3.0, "fixed") * RBF(ls if q > 1 else 2.0, "fixed")
    sk = GaussianProcessRegressor(kern, alpha=0.05**2, optimizer=None).fit(Z, W)
    m1, s1 = sk.predict(z, return_std=True)
    np.testing.assert_allclose(mean, np.reshape(m1, mean.shape), atol=1e-12)
    # the own Cholesky cache behind the envelope and the reference mode
    m2, s2 = gp._factor.posterior(z)
    np.testing.assert_allclose(m2, mean, atol=1e-9)
    np.testing.assert_allclose(s2, sd, atol=1e-9)
    # batch shapes (..., q) -> (..., p)
    mb, sb = gp.predict(z.reshape(3, 100, q))
    np.testing.assert_allclose(mb.reshape(300, p), mean)
    lo, hi = gp.band(z)
    np.testing.assert_allclose(lo, mean - 3.0 * sd)
    np.testing.assert_allclose(hi, mean + 3.0 * sd)
    # |mu|_H^2 = alpha' K alpha from scratch
    Kf = 3.0 * np.exp(-0.5 * (((Z[:, None] - Z[None]) / np.asarray(ls)) ** 2).sum(-1))
    alpha = np.linalg.solve(Kf + 0.05**2 * np.eye(len(Z)), W)
    np.testing.assert_allclose(gp.rkhs_norm_, np.sqrt(np.einsum("ip,ip->p", alpha, Kf @ alpha)),
                               rtol=1e-8)


def test_kernel_metric_is_rkhs_distance():
    rng = np.random.default_rng(2)
    a, b = rng.normal(size=(2, 50, 2))
    ls = np.array([0.5, 2.0])
    k = lambda x, y: 2.0 * np.exp(-0.5 * (((x - y) / ls) ** 2).sum(-1))  # noqa: E731
    want = np.sqrt(k(a, a) + k(b, b) - 2 * k(a, b))
    got = kernel_metric(np.linalg.norm((a - b) / ls, axis=-1), 2.0)
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("shape", [(37, 1), (13, 21, 2), (1, 6, 1), (64, 1)])
def test_sparse_table_matches_brute_force(shape):
    rng = np.random.default_rng(3)
    v = rng.standard_normal(shape)
    q = len(shape) - 1
    tmin = _sparse_table(v, np.minimum)
    tmax = _sparse_table(v, np.maximum)
    for _ in range(300):
        i = [int(rng.integers(0, n)) for n in shape[:q]]
        j = [int(rng.integers(a, n)) for a, n in zip(i, shape[:q])]
        k = [int(np.floor(np.log2(b - a + 1))) for a, b in zip(i, j)]
        lows, highs = [], []
        for ch in itertools.product((0, 1), repeat=q):
            pos = tuple(a if c == 0 else b - (1 << kk) + 1 for c, a, b, kk in zip(ch, i, j, k))
            lows.append(tmin[tuple(k) + pos])
            highs.append(tmax[tuple(k) + pos])
        block = v[tuple(slice(a, b + 1) for a, b in zip(i, j))].reshape(-1, shape[-1])
        np.testing.assert_array_equal(np.min(lows, axis=0), block.min(0))
        np.testing.assert_array_equal(np.max(highs, axis=0), block.max(0))


# -- certified bounds against dense sampling ---------------------------------------------
def sklearn_band(gp):
    """``z (..., q) -> (h-, h+)`` from a fresh scikit-learn fit on the data the learner
    kept, with its hyper-parameters (independent of the learner's factor and tables)."""
    q, p = gp.Z_.shape[1], gp.W_.shape[1]
    ls = gp.length_scale_ if q > 1 else float(gp.length_scale_[0])
    kern = ConstantKernel(gp.sigma_f_, "fixed") * RBF(ls, "fixed")
    sk = GaussianProcessRegressor(kern, alpha=gp.sigma_n**2, optimizer=None).fit(
        np.array(gp.Z_), np.array(gp.W_))

    def band(z):
        flat = z.reshape(-1, q)
        m, s = sk.predict(flat, return_std=True)
        m = m.reshape(-1, p)
        s = np.broadcast_to(s.reshape(len(flat), -1), m.shape)
        out = z.shape[:-1] + (p,)
        return (m - gp.beta * s).reshape(out), (m + gp.beta * s).reshape(out)

    return band


def sampled_band_extremes(gp, lo, hi, per_axis, refine):
    """Min of h- and max of h+ over a grid of ``per_axis`` points per axis in each box
    (corners included), refined by a local ``refine``-point grid around the sampled
    extremes. Uses a fresh scikit-learn fit on the kept data (independent of the
    learner's factor and tables)."""
    b, q = lo.shape
    lo_c = np.clip(lo, -60.0, 60.0)  # infinite corners: sample a wide finite part
    hi_c = np.clip(hi, -60.0, 60.0)
    s = np.linspace(0.0, 1.0, per_axis)
    idx = np.stack(np.meshgrid(*([np.arange(per_axis)] * q), indexing="ij"), -1).reshape(-1, q)
    pts = lo_c[:, None, :] + (hi_c - lo_c)[:, None, :] * s[idx][None]
    band = sklearn_band(gp)
    hl, hh = band(pts)
    mn, mx = hl.min(1), hh.max(1)
    step = (hi_c - lo_c) / (per_axis - 1)
    r = np.linspace(-1.0, 1.0, refine)
    ridx = np.stack(np.meshgrid(*([np.arange(refine)] * q), indexing="ij"), -1).reshape(-1, q)
    def around(best):
        loc = best[:, None, :] + step[:, None, :] * r[ridx][None]
        return np.clip(loc, lo_c[:, None, :], hi_c[:, None, :])

    for o in range(hl.shape[-1]):
        low = band(around(pts[np.arange(b), np.argmin(hl[..., o], axis=1)]))[0]
        mn[:, o] = np.minimum(mn[:, o], low[..., o].min(1))
        high = band(around(pts[np.arange(b), np.argmax(hh[..., o], axis=1)]))[1]
        mx[:, o] = np.maximum(mx[:, o], high[..., o].max(1))
    return mn, mx, step


CASES_1D = [
    ("quad-5", QUAD, 5, 5.0),
    ("quad-40", QUAD, 40, 5.0),
    ("quad-200", QUAD, 200, 5.0),
    ("random-hyper-60", dict(sigma_f=0.7, length_scale=0.4, sigma_n=0.03, domain_lo=-1.0,
                             domain_hi=4.0, cells=300), 60, 1.0),
]
CASES_2D = [
    ("car-5", CAR, 5, 0.2, 1000),
    ("car-40", CAR, 40, 0.2, 1000),
    ("car-200", CAR, 200, 0.2, 400),
    ("ard-30", dict(sigma_f=2.0, length_scale=(0.8, 2.5), sigma_n=0.05, domain_lo=[0.0, -2.0],
                    domain_hi=[5.0, 6.0], cells=(50, 40)), 30, 1.5, 1000),
]


def check_certified(gp, lo, hi, per_axis, refine, label):
    wl, wh = gp.box_bounds(lo, hi)
    mn, mx, step = sampled_band_extremes(gp, lo, hi, per_axis, refine)
    viol = max(float(np.max(wl - mn)), float(np.max(mx - wh)))
    assert np.all(wl <= mn) and np.all(wh >= mx), f"{label}: certified bound violated by {viol}"
    # tightness on boxes inside the domain: gap <= margin + L d_k(cell diagonal)
    # + L d_k(half the sample spacing's diagonal) (the table reads nodes within a cell of
    # the box; the sampled extreme is within half a sample spacing of the true one)
    inside = np.all((lo >= gp._grid.dlo) & (hi <= gp._grid.dhi), axis=1)
    gap = np.concatenate([(mn - wl)[inside], (wh - mx)[inside]])
    lip = gp.rkhs_norm_ + gp.beta
    cell = (gp._grid.dhi - gp._grid.dlo) / gp._grid.cells
    d_cell = kernel_metric(np.linalg.norm(cell / gp.length_scale_), gp.sigma_f_)
    d_samp = kernel_metric(np.linalg.norm(0.5 * step[inside] / gp.length_scale_, axis=1),
                           gp.sigma_f_)
    allowed = gp.margin_ + lip * d_cell + lip * d_samp[:, None]
    assert np.all((mn - wl)[inside] <= allowed + 1e-8), label
    assert np.all((wh - mx)[inside] <= allowed + 1e-8), label
    print(f"\n{label}: {len(lo)} boxes, violations 0 (worst slack {-viol:.3g}); tightness on "
          f"{inside.sum()} in-domain boxes median {np.median(gap):.4f} max {gap.max():.4f} "
          f"(margin {np.round(gp.margin_, 4).tolist()})")


@pytest.mark.parametrize("label, params, n, scale", CASES_1D, ids=[c[0] for c in CASES_1D])
def test_certified_1d_never_violated(label, params, n, scale):
    rng = np.random.default_rng(zlib.crc32(label.encode()))
    Z, W = smooth_data(rng, n, params["domain_lo"], params["domain_hi"], scale)
    gp = GPLearner(**params).fit(Z, W)
    lo, hi = random_boxes(rng, 1000, params["domain_lo"], params["domain_hi"])
    lo[:5, 0] = -np.inf  # a few infinite corners
    hi[5:10, 0] = np.inf
    check_certified(gp, lo, hi, 200, 21, label)


@pytest.mark.parametrize("label, params, n, scale, b", CASES_2D, ids=[c[0] for c in CASES_2D])
def test_certified_2d_never_violated(label, params, n, scale, b):
    rng = np.random.default_rng(zlib.crc32(label.encode()))
    Z, W = smooth_data(rng, n, params["domain_lo"], params["domain_hi"], scale)
    gp = GPLearner(**params).fit(Z, W[:, :1] if label.startswith("car") else W)
    lo, hi = random_boxes(rng, b, params["domain_lo"], params["domain_hi"])
    lo[:5, 1] = -np.inf
    hi[5:10] = np.inf
    check_certified(gp, lo, hi, 30 if n < 100 else 20, 9, label)


def test_certified_on_case_study_truth_data():
    """The quadrotor's g1 anchors (case_studies.md) as data: sound on 1000 boxes."""
    gp = GPLearner(**QUAD).fit(QUAD_ANCHORS[:, :1], QUAD_ANCHORS[:, 1])
    rng = np.random.default_rng(4)
    lo, hi = random_boxes(rng, 1000, -3.0, 13.0)
    check_certified(gp, lo, hi, 200, 21, "quad-anchors")


def test_boxes_outside_domain_get_the_global_fallback():
    rng = np.random.default_rng(5)
    Z, W = smooth_data(rng, 20, -3.0, 13.0, 4.0)
    gp = GPLearner(**QUAD).fit(Z, W)
    lo = np.array([[-np.inf], [20.0], [-np.inf], [12.0]])
    hi = np.array([[np.inf], [30.0], [-10.0], [14.0]])
    wl, wh = gp.box_bounds(lo, hi)
    fb = (gp.rkhs_norm_ + 3.0) * np.sqrt(5.0)
    np.testing.assert_allclose(wl, np.broadcast_to(-fb, wl.shape), rtol=1e-12)
    np.testing.assert_allclose(wh, np.broadcast_to(fb, wh.shape), rtol=1e-12)
    # the fallback is sound: |h+-| <= (|mu|_H + beta) sqrt(sigma_f) everywhere
    z = np.linspace(-200, 200, 20001)[:, None]
    bl, bh = gp.band(z)
    assert np.all(bl >= -fb) and np.all(bh <= fb)


# -- the reference's sampling under-covers ----------------------------------------------
def test_reference_mode_under_covers_the_band():
    """Replicates notes section 1: the reference's 12-point sampling is not sound."""
    rng = np.random.default_rng(6)
    truth = GPLearner(**QUAD).fit(QUAD_ANCHORS[:, :1], QUAD_ANCHORS[:, 1])
    z = np.concatenate([rng.uniform(-1, 1, 3), rng.uniform(-3, 13, 17)])[:, None]
    w = truth.predict(z)[0] + 0.1 * rng.standard_normal((20, 1))
    gp = GPLearner(**QUAD).fit(z, w)
    lo = rng.uniform(-3, 13, (2000, 1))
    hi = np.minimum(lo + rng.uniform(0, 4, (2000, 1)), 13.0)
    rl, rh = gp.box_bounds(lo, hi, mode="reference")
    cl, ch = gp.box_bounds(lo, hi)
    bl, bh = gp.band((lo + (hi - lo) * np.linspace(0, 1, 400))[..., None])
    under = np.maximum(rl[:, 0] - bl.min(1)[:, 0], bh.max(1)[:, 0] - rh[:, 0])
    rates = {t: float(np.mean(under > t)) for t in (1e-9, 1e-3, 1e-2)}
    print(f"\nreference mode under-covers the band on {rates[1e-9]:.1%} of 2000 random "
          f"intervals (by > 1e-3: {rates[1e-3]:.1%}, > 1e-2: {rates[1e-2]:.1%}), worst "
          f"{under.max():.4f}")
    assert rates[1e-3] > 0.05 and under.max() > 5e-3
    # the certified mode covers every one of them
    assert np.all(cl[:, 0] <= bl.min(1)[:, 0]) and np.all(ch[:, 0] >= bh.max(1)[:, 0])
    # the reference samples inside the box, so it is never below the certified bound
    assert np.all(rl >= cl) and np.all(rh <= ch)


def test_reference_mode_is_the_grid_sampling():
    rng = np.random.default_rng(7)
    Z, W = smooth_data(rng, 15, [0.0, 0.0], [4.0, 4.0], 1.0)
    gp = GPLearner(sigma_f=1.0, length_scale=1.0, sigma_n=0.05, domain_lo=[0, 0],
                   domain_hi=[4, 4], cells=20, reference_points=5).fit(Z, W)
    lo = np.array([[0.5, 1.0], [2.0, -1.0]])
    hi = np.array([[1.5, 3.0], [2.0, 0.5]])
    wl, wh = gp.box_bounds(lo, hi, mode="reference")
    for i in range(2):
        g = np.stack(np.meshgrid(*[np.linspace(lo[i, a], hi[i, a], 5) for a in range(2)]), -1)
        bl, bh = gp.band(g.reshape(-1, 2))
        np.testing.assert_allclose(wl[i], bl.min(0), atol=1e-9)
        np.testing.assert_allclose(wh[i], bh.max(0), atol=1e-9)


# -- updates ---------------------------------------------------------------------------------
@pytest.mark.parametrize("params", [QUAD, CAR], ids=["1d", "2d"])
def test_update_matches_refit_and_shrinks_bounds_near_new_data(params):
    rng = np.random.default_rng(8)
    q = np.atleast_1d(params["domain_lo"]).size
    Z, W = smooth_data(rng, 12, params["domain_lo"], params["domain_hi"], 0.1, spread=0.0)
    W = W[:, :1]
    gp = GPLearner(**params, novelty=None).fit(Z[:8], W[:8])  # keep every observation
    z_new = np.full(q, 2.0)
    box_lo, box_hi = z_new - 0.1, z_new + 0.1
    before = gp.box_bounds(box_lo, box_hi)
    gp.update(z_new, [0.05])
    after = gp.box_bounds(box_lo, box_hi)
    assert after[1][0] - after[0][0] < before[1][0] - before[0][0]
    assert gp.n_obs_ == 9
    gp.update(Z[8:], W[8:])  # several at once
    ref = GPLearner(**params, novelty=None).fit(np.vstack([Z[:8], z_new, Z[8:]]),
                                  np.vstack([W[:8], [[0.05]], W[8:]]))
    # what the tables are built on
    np.testing.assert_allclose(gp._envelope.hlo, ref._envelope.hlo, atol=1e-9)
    np.testing.assert_allclose(gp._envelope.hhi, ref._envelope.hhi, atol=1e-9)
    np.testing.assert_allclose(gp._envelope.tmin, ref._envelope.tmin, atol=1e-9)
    np.testing.assert_allclose(gp._envelope.tmax, ref._envelope.tmax, atol=1e-9)
    np.testing.assert_allclose(gp.rkhs_norm_, ref.rkhs_norm_, rtol=1e-9)
    lo, hi = random_boxes(rng, 200, params["domain_lo"], params["domain_hi"])
    for a, b in zip(gp.box_bounds(lo, hi), ref.box_bounds(lo, hi)):
        np.testing.assert_allclose(a, b, atol=1e-9)
    zz = rng.uniform(-3, 8, (50, q))
    np.testing.assert_allclose(gp.predict(zz)[0], ref.predict(zz)[0], atol=1e-9)


def test_update_without_data_fits_and_fit_replaces():
    gp = GPLearner(**QUAD).update(np.array([1.0]), np.array([2.0, 3.0]))
    assert gp.n_obs_ == 1 and gp.W_.shape == (1, 2)
    gp.fit(QUAD_ANCHORS[:, :1], QUAD_ANCHORS[:, 1])
    assert gp.n_obs_ == 6 and gp.W_.shape == (6, 1)


def test_fit_hyperparameters_changes_kernel_and_stays_sound():
    rng = np.random.default_rng(9)
    Z, W = smooth_data(rng, 30, -3.0, 13.0, 2.0, spread=0.0)
    gp = GPLearner(**QUAD, fit_hyperparameters=True).fit(Z, W[:, :1])
    assert gp.sigma_f_ != 5.0 or gp.length_scale_[0] != 2.0
    gp.update([4.0], [0.3])
    m, _ = gp.predict(Z)
    np.testing.assert_allclose(m[:, 0], gp.gpr_.predict(Z), atol=1e-12)
    np.testing.assert_allclose(gp._factor.posterior(Z)[0], m, atol=1e-9)
    lo, hi = random_boxes(rng, 300, -3.0, 13.0)
    check_certified(gp, lo, hi, 100, 11, "fitted-hyper")


def test_snapshot():
    gp = GPLearner(**CAR).fit([[0.0, 0.0], [1.0, 2.0]], [0.1, 0.2])
    snap = gp.snapshot(grid_cells=7)
    assert snap.grid.shape == (49, 2) and snap.grid_shape == (7, 7)
    m, s = gp.predict(snap.grid)
    np.testing.assert_allclose(snap.mean, m, atol=1e-9)
    np.testing.assert_allclose(snap.sd, s, atol=1e-9)
    assert snap.truth is None and snap.beta == 3.0 and snap.z_obs.shape == (2, 2)
    np.testing.assert_allclose(snap.grid[[0, -1]], [[-3.0, -7.0], [8.0, 7.0]])


# -- bad input -------------------------------------------------------------------------------
def test_bad_boxes_raise_naming_the_values():
    gp = GPLearner(**CAR).fit([[0.0, 0.0], [1.0, 2.0]], [0.1, 0.2])
    with pytest.raises(ValueError, match=r"inverted.*lo=\[2\.5\].*hi=\[1\.0\]"):
        gp.box_bounds([[0.0, 2.5]], [[1.0, 1.0]])
    with pytest.raises(ValueError, match="NaN"):
        gp.box_bounds([[0.0, np.nan]], [[1.0, 1.0]])
    with pytest.raises(ValueError, match=r"q=2.*\(3, 1\)"):
        gp.box_bounds(np.zeros((3, 1)), np.ones((3, 1)))
    with pytest.raises(ValueError, match="mode"):
        gp.box_bounds([0.0, 0.0], [1.0, 1.0], mode="exact")
    with pytest.raises(ValueError, match="finite"):
        gp.predict([[0.0, np.inf]])
    with pytest.raises(ValueError, match="q=2"):
        gp.predict([1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="p=1"):
        gp.update([[0.0, 1.0]], [[1.0, 2.0]])
    with pytest.raises(ValueError, match="q=2"):
        gp.update([0.0], [1.0])
    # the single-box form works and has shape (p,)
    wl, wh = gp.box_bounds([0.0, 0.0], [1.0, 1.0])
    assert wl.shape == wh.shape == (1,) and wl[0] < wh[0]


@pytest.mark.parametrize(
    "change, match",
    [
        (dict(sigma_f=0.0), "sigma_f"),
        (dict(sigma_f=-1.0), "sigma_f"),
        (dict(sigma_n=0.0), "sigma_n"),
        (dict(length_scale=(1.0, 2.0)), "length_scale"),
        (dict(length_scale=-1.0), "length_scale"),
        (dict(beta=-1.0), "beta"),
        (dict(domain_lo=14.0), "domain_lo"),
        (dict(domain_hi=np.inf), "finite"),
        (dict(cells=0), "cells"),
        (dict(cells=2.5), "cells"),
        (dict(mode="exact"), "mode"),
        (dict(reference_points=1), "reference_points"),
        (dict(max_obs=0), "max_obs"),
        (dict(max_obs=2.5), "max_obs"),
        (dict(novelty=-1.0), "novelty"),
    ],
)
def test_bad_parameters_raise_at_fit(change, match):
    gp = GPLearner(**{**QUAD, **change})
    with pytest.raises((ValueError, TypeError), match=match):
        gp.fit([[0.0], [1.0]], [0.0, 1.0])


def test_bad_data_and_unfitted():
    gp = GPLearner(**QUAD)
    with pytest.raises(NotFittedError):
        gp.box_bounds([0.0], [1.0])
    with pytest.raises(NotFittedError):
        gp.predict([[0.0]])
    with pytest.raises(ValueError, match="rows like Z"):
        gp.fit([[0.0], [1.0]], [0.0, 1.0, 2.0])
    with pytest.raises(ValueError, match=r"W must be finite.*\[1\]"):
        gp.fit([[0.0], [1.0]], [0.0, np.nan])
    with pytest.raises(ValueError, match="0 rows"):
        gp.fit(np.zeros((0, 1)), np.zeros((0, 1)))
    with pytest.raises(ValueError, match=r"fit got 3 observations, more than max_obs=2"):
        GPLearner(**QUAD, max_obs=2).fit([[0.0], [1.0], [2.0]], [0.0, 1.0, 2.0])


# -- incremental updates and the data rule -----------------------------------------------
def sklearn_posterior(gp, z):
    """Mean and sd ``(M, p)`` of scikit-learn refitted from scratch on the kept data."""
    q, p = gp.Z_.shape[1], gp.W_.shape[1]
    ls = gp.length_scale_ if q > 1 else float(gp.length_scale_[0])
    kern = ConstantKernel(gp.sigma_f_, "fixed") * RBF(ls, "fixed")
    sk = GaussianProcessRegressor(kern, alpha=gp.sigma_n**2, optimizer=None).fit(
        np.array(gp.Z_), np.array(gp.W_))
    m, s = sk.predict(z, return_std=True)
    m = m.reshape(len(z), p)
    return m, np.broadcast_to(s.reshape(len(z), -1), m.shape)


def assert_matches_refit(gp, rng, tol=1e-9):
    """The learner's posterior (queries and the grid behind the tables) equals a
    scikit-learn refit and a fresh GPLearner fit on the data it kept."""
    lo, hi = np.atleast_1d(gp.domain_lo), np.atleast_1d(gp.domain_hi)
    z = rng.uniform(lo - 0.2 * (hi - lo), hi + 0.2 * (hi - lo), (300, lo.size))
    m0, s0 = sklearn_posterior(gp, z)
    for chunk in (z[:5], z):  # both solve paths (compiled few-point, LAPACK batch)
        m, s = gp.predict(chunk)
        np.testing.assert_allclose(m, m0[: len(chunk)], rtol=0, atol=tol)
        np.testing.assert_allclose(s, s0[: len(chunk)], rtol=0, atol=tol)
    snap = gp.snapshot()  # the node posterior the envelope is built from
    m1, s1 = sklearn_posterior(gp, snap.grid)
    np.testing.assert_allclose(snap.mean, m1, rtol=0, atol=tol)
    np.testing.assert_allclose(snap.sd, s1, rtol=0, atol=tol)
    args = {k: getattr(gp, k) for k in inspect.signature(GPLearner).parameters}
    fresh = GPLearner(**args).fit(np.array(gp.Z_), np.array(gp.W_))
    np.testing.assert_allclose(gp.rkhs_norm_, fresh.rkhs_norm_, rtol=1e-8)
    np.testing.assert_allclose(gp._envelope.hlo, fresh._envelope.hlo, rtol=0, atol=tol)
    np.testing.assert_allclose(gp._envelope.hhi, fresh._envelope.hhi, rtol=0, atol=tol)
    np.testing.assert_allclose(gp.margin_, fresh.margin_, rtol=1e-8)


UPDATE_CASES = [
    ("1d", QUAD, 5.0, 2),
    ("2d", CAR, 0.1, 1),
    ("2d-ard", dict(sigma_f=2.0, length_scale=(0.8, 2.5), sigma_n=0.05, domain_lo=[0.0, -2.0],
                    domain_hi=[5.0, 6.0], cells=(25, 20)), 1.5, 2),
]


@pytest.mark.parametrize("label, params, scale, p", UPDATE_CASES,
                         ids=[c[0] for c in UPDATE_CASES])
def test_incremental_posterior_equals_sklearn_refit(label, params, scale, p):
    """400 one-at-a-time updates and a batch, every one kept: the bordered factor and node
    posterior equal a from-scratch scikit-learn fit to 1e-9."""
    rng = np.random.default_rng(zlib.crc32(label.encode()))
    Z, W = smooth_data(rng, 425, params["domain_lo"], params["domain_hi"], scale)
    W = W[:, :p]
    gp = GPLearner(**params, novelty=None, max_obs=None).fit(Z[:5], W[:5])
    for i in range(5, 405):
        gp.update(Z[i], W[i])
    gp.update(Z[405:], W[405:])
    assert gp.n_obs_ == 425 and gp.n_seen_ == 425 and gp.n_skipped_ == gp.n_dropped_ == 0
    np.testing.assert_array_equal(gp.Z_, Z)
    assert_matches_refit(gp, rng)


def test_update_does_not_refit_sklearn(monkeypatch):
    gp = GPLearner(**QUAD, novelty=None).fit(QUAD_ANCHORS[:, :1], QUAD_ANCHORS[:, 1])

    def refuse(*args, **kwargs):
        raise AssertionError("update refitted scikit-learn")

    monkeypatch.setattr(GaussianProcessRegressor, "fit", refuse)
    gp.update([4.5], [2.0])
    gp.update(np.array([[6.5], [7.5]]), np.array([3.0, 3.5]))
    assert gp.n_obs_ == 9
    with pytest.raises(AssertionError, match="refitted"):
        gp.gpr_  # noqa: B018 - scikit-learn's model is fitted only when asked for


def test_skip_rule_keeps_only_informative_observations():
    rng = np.random.default_rng(10)
    z = np.linspace(0.0, 5.0, 40)[:, None]
    gp = GPLearner(**QUAD).fit(z, np.sin(z) + 0.1 * rng.standard_normal((40, 1)))
    probe = np.array([[2.5]])
    m, s = gp.predict(probe)
    assert s[0, 0] < 0.1  # denser than the noise: the GP predicts g(2.5) within it
    before = gp.box_bounds([2.0], [3.0])
    rev = gp.revision_
    gp.update([2.5], m[0] + 0.1)  # within beta sqrt(sd^2 + sn^2) of the mean: skipped
    assert gp.n_obs_ == 40 and gp.n_skipped_ == 1 and gp.n_seen_ == 41
    assert gp.revision_ == rev  # the posterior did not change: tables built on it stay valid
    np.testing.assert_array_equal(gp.box_bounds([2.0], [3.0]), before)
    np.testing.assert_array_equal(gp.predict(probe)[0], m)
    gp.update([2.5], m[0] + 1.0)  # a surprise: kept
    assert gp.n_obs_ == 41 and gp.revision_ == rev + 1
    far = gp.predict([[11.0]])
    gp.update([11.0], far[0][0])  # predicted exactly, but uncertain there: kept
    assert gp.n_obs_ == 42 and gp.n_skipped_ == 1
    keep_all = GPLearner(**QUAD, novelty=None).fit(z, np.sin(z))
    keep_all.update([2.5], keep_all.predict(probe)[0][0])
    assert keep_all.n_obs_ == 41


def test_cap_drops_the_most_redundant_observation():
    z = np.array([[0.0], [0.05], [3.0], [6.0], [9.0]])
    w = np.array([1.0, 1.02, -0.5, 0.7, 0.2])
    gp = GPLearner(**QUAD, novelty=None, max_obs=5).fit(z, w)
    gp.update([12.0], [0.4])
    kept = sorted(np.array(gp.Z_)[:, 0].tolist())
    assert gp.n_obs_ == 5 and gp.n_dropped_ == 1 and 12.0 in kept
    assert (0.0 in kept) != (0.05 in kept)  # one of the near-duplicate pair went
    assert_matches_refit(gp, np.random.default_rng(11))
    # a newcomer more redundant than every kept point (between two close ones) is itself
    # the one left out
    gp = GPLearner(**QUAD, novelty=None, max_obs=5).fit(
        [[0.0], [3.0], [6.0], [11.9], [12.1]], [1.0, -0.5, 0.7, 0.4, 0.41])
    before = np.array(gp.Z_)
    gp.update([12.0], [0.405])
    assert gp.n_obs_ == 5 and gp.n_skipped_ == 1 and gp.n_dropped_ == 0
    np.testing.assert_array_equal(gp.Z_, before)
    assert_matches_refit(gp, np.random.default_rng(12))


@pytest.mark.parametrize("q", [1, 2], ids=["1d", "2d"])
def test_long_stream_stays_bounded_and_sound(q):
    """A long stream (3000 observations, a random walk over the domain as in a run): the
    rule bounds the data, the posterior is still exactly that of the kept data after
    hundreds of drops, and the certified bound holds against a dense sampling of the
    band of the GP actually used (scikit-learn on the kept data)."""
    rng = np.random.default_rng(12 + q)
    params, scale, cap = (QUAD, 5.0, None) if q == 1 else (CAR, 0.1, 120)
    lo, hi = np.atleast_1d(params["domain_lo"]), np.atleast_1d(params["domain_hi"])
    freq = rng.normal(0.0, 0.7, (q, 1))
    steps = rng.normal(0.0, 0.05 * (hi - lo), (3000, q))
    walk = np.cumsum(steps, axis=0)
    span = hi - lo  # reflect the walk into the domain
    zz = lo + span - np.abs(np.mod(walk - lo, 2 * span) - span)
    ww = scale * np.sin(zz @ freq) + params["sigma_n"] * rng.standard_normal((3000, 1))
    gp = GPLearner(**params, max_obs=cap).fit(zz[:3], ww[:3])
    sizes = []
    for i in range(3, 3000):
        gp.update(zz[i], ww[i])
        sizes.append(gp.n_obs_)
    print(f"\n{q}-D stream of 3000: kept {gp.n_obs_}, skipped {gp.n_skipped_}, dropped "
          f"{gp.n_dropped_}, size after 500/1000/2000 steps {sizes[497]}/{sizes[997]}/"
          f"{sizes[1997]}")
    assert gp.n_seen_ == 3000
    assert gp.n_obs_ + gp.n_skipped_ + gp.n_dropped_ == 3000
    if q == 1:  # the skip rule alone: sd <= sigma_n packs the interval with few points
        assert gp.n_obs_ < 150 and gp.n_skipped_ > 2500
    else:  # the cap: full, and every later informative observation replaced one
        assert max(sizes) == gp.n_obs_ == cap and gp.n_dropped_ > 300
    assert_matches_refit(gp, rng)
    blo, bhi = random_boxes(rng, 400 if q == 1 else 200, lo, hi)
    check_certified(gp, blo, bhi, 200 if q == 1 else 20, 21 if q == 1 else 9,
                    f"stream-{q}d")


def test_certified_query_is_the_interpolant_extreme():
    """1-D: the query is exactly the extreme of the piecewise-linear interpolant of the
    node values over the box, minus (plus) the margin. 2-D: it lies below the
    interpolant's minimum (dense sampling) and above the block-of-nodes bound."""
    rng = np.random.default_rng(13)
    gp = GPLearner(**QUAD).fit(*smooth_data(rng, 30, -3.0, 13.0, 5.0))
    nodes = np.linspace(-3.0, 13.0, gp.grid_shape_[0])
    lo, hi = random_boxes(rng, 300, -3.0, 13.0)
    lo, hi = np.clip(lo, -3.0, 13.0), np.clip(hi, -3.0, 13.0)
    wl, wh = gp.box_bounds(lo, hi)
    for b in range(len(lo)):
        pts = np.concatenate([[lo[b, 0], hi[b, 0]],
                              nodes[(nodes > lo[b, 0]) & (nodes < hi[b, 0])]])
        il = np.stack([np.interp(pts, nodes, gp._envelope.hlo[:, o]) for o in range(2)], -1)
        ih = np.stack([np.interp(pts, nodes, gp._envelope.hhi[:, o]) for o in range(2)], -1)
        np.testing.assert_allclose(wl[b], il.min(0) - gp.margin_, rtol=0, atol=1e-12)
        np.testing.assert_allclose(wh[b], ih.max(0) + gp.margin_, rtol=0, atol=1e-12)
    gp2 = GPLearner(**CAR).fit(*smooth_data(rng, 40, CAR["domain_lo"], CAR["domain_hi"], 0.1))
    shape = gp2.grid_shape_
    ax = [np.linspace(CAR["domain_lo"][a], CAR["domain_hi"][a], shape[a]) for a in range(2)]
    hl = gp2._envelope.hlo[:, 0].reshape(shape)
    lo, hi = random_boxes(rng, 200, CAR["domain_lo"], CAR["domain_hi"])
    lo = np.clip(lo, CAR["domain_lo"], CAR["domain_hi"])
    hi = np.clip(hi, CAR["domain_lo"], CAR["domain_hi"])
    wl = gp2.box_bounds(lo, hi)[0][:, 0] + gp2.margin_[0]
    s = np.linspace(0.0, 1.0, 41)
    for b in range(len(lo)):
        gx, gy = np.meshgrid(lo[b, 0] + (hi[b, 0] - lo[b, 0]) * s,
                             lo[b, 1] + (hi[b, 1] - lo[b, 1]) * s, indexing="ij")
        fx = np.interp(gx.ravel(), ax[0], np.arange(shape[0]))
        fy = np.interp(gy.ravel(), ax[1], np.arange(shape[1]))
        i = np.minimum(fx.astype(int), shape[0] - 2)
        j = np.minimum(fy.astype(int), shape[1] - 2)
        tx, ty = fx - i, fy - j
        interp = ((1 - tx) * (1 - ty) * hl[i, j] + tx * (1 - ty) * hl[i + 1, j]
                  + (1 - tx) * ty * hl[i, j + 1] + tx * ty * hl[i + 1, j + 1])
        assert wl[b] <= interp.min() + 1e-12
        block = hl[int(np.floor(fx.min())):int(np.ceil(fx.max())) + 1,
                   int(np.floor(fy.min())):int(np.ceil(fy.max())) + 1].min()
        assert wl[b] >= block - 1e-12
