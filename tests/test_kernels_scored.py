"""The fused rollout-and-score kernel (``_kernels.run_scored``) against the rollout that
writes its tube followed by the separate scoring pass (``_kernels.run`` + ``_score``),
bit for bit, and the planner's use of it against :meth:`Planner.evaluate`."""

import numpy as np
import pytest

from safemm import Box, _kernels
from safemm.loop import _bound_for, build_episode
from safemm.reach import CONTRACTIONS, GUESS_PAD, reach_tube, rollout_scores
from safemm.scenario import load_scenario
from safemm.tables import TabulatedBound
from tests.test_kernels_soa import CASES, _inputs


def _problem(system, mode, rng):
    """A target box around the start, two unsafe boxes (one with free components, one
    with a zero width component) and a goal centre: a scoring problem of ``mode``."""
    n = system.n
    t_lo = np.full(n, -np.inf)
    t_hi = np.full(n, np.inf)
    t_lo[:2], t_hi[:2] = [-3.5, -0.6], [-1.0, 0.6]
    u_lo = np.array([np.full(n, -np.inf), np.full(n, -np.inf)])
    u_hi = np.array([np.full(n, np.inf), np.full(n, np.inf)])
    u_lo[0, :2], u_hi[0, :2] = [-2.8, 0.05], [-2.6, 0.4]
    u_lo[1, :2], u_hi[1, :2] = [-2.7, -0.3], [-2.7, -0.1]
    centre = rng.uniform(-1.0, 1.0, n)
    dims = np.array([0, 1], np.int64)
    return (t_lo, t_hi, t_hi - t_lo, u_lo, u_hi, u_hi - u_lo, centre, dims, mode, 2)


def _reference(system, gpi, table, box0, U, S, tau, max_iter, spec):
    code, prm = system.kernel()
    lo, hi, el, eh, cert = _kernels.run(code, prm, gpi, table, box0.lo, box0.hi,
                                        U, S, tau, np.zeros(system.n), max_iter, GUESS_PAD,
                                        CONTRACTIONS)
    viol = np.empty(len(U))
    cost = np.empty(len(U))
    t_lo, t_hi, t_w, u_lo, u_hi, u_w, centre, dims, mode, alt = spec
    _kernels._score(lo, hi, el, eh, cert, t_lo, t_hi, t_w, u_lo, u_hi, u_w, centre, dims, S,
                    mode, alt, viol, cost)
    with np.errstate(invalid="ignore"):  # -inf + inf in the failed sequences' boxes
        cen = 0.5 * (lo[:, ::S] + hi[:, ::S])
    return viol, cost, cert, cen


@pytest.mark.parametrize("name", sorted(CASES))
@pytest.mark.parametrize("count", [1, _kernels.BLOCK - 1, 2 * _kernels.BLOCK + 5])
@pytest.mark.parametrize("mode", [0, 1])
def test_scored_matches_rollout_then_score(name, count, mode):
    """Same violation, cost, certified flags and step centres, bit for bit, with some
    sequences failing certification (``max_iter = 1``), partial blocks, and the unsafe
    boxes met by some candidates."""
    system, gpi, band, box0 = CASES[name]
    q = len(gpi)
    table = TabulatedBound.from_bound(band, Box([-8.0] * q, [8.0] * q), 32)
    rng = np.random.default_rng(count + 7 * mode)
    U = _inputs(system, count, 3, rng)
    S, tau = 4, 0.03
    spec = _problem(system, mode, rng)
    for max_iter in (1, 8):
        ref = _reference(system, gpi, table, box0, U, S, tau, max_iter, spec)
        code, prm = system.kernel()
        got = _kernels.run_scored(code, prm, gpi, table, box0.lo, box0.hi, U, S, tau,
                                  np.zeros(system.n), max_iter, GUESS_PAD, CONTRACTIONS, spec,
                                  centres=True)
        np.testing.assert_array_equal(got[0], ref[0])
        np.testing.assert_array_equal(got[2], ref[2])
        ok = ref[2]
        # the cost of a failed sequence is never used (its violation exceeds 1e6)
        np.testing.assert_array_equal(got[1][ok], ref[1][ok])
        np.testing.assert_array_equal(got[3][ok], ref[3][ok])
        assert np.all(got[0][~ok] > 1e6)
    assert np.any(ref[0] > 0) and np.any((ref[0] > 0) & ok)  # violations the boxes cause


def test_scored_without_unsafe_boxes_or_target_components():
    """No unsafe box and a target free in every component: every certified sequence is
    feasible, every failed one is not."""
    system, gpi, band, box0 = CASES["car-2d"]
    table = TabulatedBound.from_bound(band, Box([-8.0, -8.0], [8.0, 8.0]), 32)
    U = _inputs(system, 40, 3, np.random.default_rng(2))
    n = system.n
    free = np.full(n, np.inf)
    spec = (-free, free, free + free, np.zeros((0, n)), np.zeros((0, n)), np.zeros((0, n)),
            np.zeros(n), np.array([0], np.int64), 1, 0)
    ref = _reference(system, gpi, table, box0, U, 4, 0.03, 2, spec)
    got = rollout_scores(system, table, box0, U, 0.12, 4, spec, max_iter=2)
    np.testing.assert_array_equal(got[0], ref[0])
    assert 0 < got[2].sum() < len(U)
    np.testing.assert_array_equal(got[0] <= 0, got[2])


def test_rollout_scores_checks_its_arguments():
    system, gpi, band, box0 = CASES["quad-1d"]
    table = TabulatedBound.from_bound(band, Box([-8.0], [8.0]), 8)
    spec = _problem(system, 0, np.random.default_rng(0))
    U = _inputs(system, 3, 2, np.random.default_rng(0))
    with pytest.raises(ValueError, match="outside U"):
        rollout_scores(system, table, box0, U * 10, 0.2, 4, spec)
    with pytest.raises(ValueError, match="box0 has 4 components"):
        rollout_scores(system, table, Box(np.zeros(4), np.ones(4)), U, 0.2, 4, spec)
    with pytest.raises(ValueError, match="TabulatedBound"):
        rollout_scores(system, band, box0, U, 0.2, 4, spec)


@pytest.mark.parametrize("name", ["car_paper", "quad_paper", "car_corridor"])
def test_planner_scores_match_evaluate(name):
    """The solve loop's fused scores are :meth:`Planner.evaluate`'s, and the tubes it
    rolls out again for the kept candidates are the batch's, bit for bit, in both modes
    (the information cost of eq. (22) from the kernel's centres included)."""
    path = f"tests/scenarios/{name}.toml" if name == "car_corridor" else name
    scn = load_scenario(path)
    ep = build_episode(scn)
    bound = _bound_for(ep)
    x = np.array(scn.x0, float)

    def sd(z):
        return ep.gp.predict(z)[1]

    rng = np.random.default_rng(4)
    ub = scn.input_box
    batch = rng.uniform(ub.lo, ub.hi, size=(70, scn.horizon, ep.system.m))
    batch[:35] = 0.3 * batch[:35] + 0.7 * ub.center
    for mode in ("goal", "explore"):
        tube, viol, cost = ep.planner.evaluate(x, bound, batch, mode, sd)
        v2, c2, tubes = ep.planner._score_batch(x, bound, batch, mode, sd)
        np.testing.assert_array_equal(v2, viol)
        np.testing.assert_array_equal(c2, cost)
        idx = np.array([0, 3, 69])
        again = tubes(idx)
        for a, b in ((again.lo, tube.lo), (again.hi, tube.hi), (again.enc_lo, tube.enc_lo),
                     (again.enc_hi, tube.enc_hi), (again.certified, tube.certified)):
            np.testing.assert_array_equal(a, b[idx])
    assert np.any(np.isfinite(cost))


def test_scored_tube_is_reach_tube():
    """The tube the planner re-rolls comes from :func:`reach_tube`: same as numpy's
    specification on a certified sequence."""
    scn = load_scenario("quad_paper")
    ep = build_episode(scn)
    bound = _bound_for(ep)
    x = np.array(scn.x0, float)
    batch = np.broadcast_to(scn.input_box.center + np.array([10.0, 0.0]),
                            (4, scn.horizon, 2)).copy()
    _, _, tubes = ep.planner._score_batch(x, bound, batch, "explore")
    t = tubes(np.array([1]))
    spec = reach_tube(ep.system, bound, Box.point(x), batch[1:2], scn.h, scn.substeps,
                      backend="numpy", residual=ep.planner.residual)
    np.testing.assert_array_equal(t.certified, spec.certified)
    np.testing.assert_allclose(t.lo, spec.lo, rtol=1e-12, atol=1e-12)
