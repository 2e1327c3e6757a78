"""The MPC of eq. (12): plans are only ever feasible when their own sound rollout says so."""

import dataclasses

import numpy as np
import pytest

from safemm import Box
from safemm.gp import GPLearner
from safemm.planner import CostSpec, Planner, SearchConfig
from safemm.plants import ReferenceWind
from safemm.reach import IntervalBound, reach_tube
from safemm.scenario import load_scenario
from safemm.tables import TabulatedBound


def _quad_setup(band=None):
    scn = load_scenario("quad_paper")
    system = scn.system_obj()
    g = scn.gp
    gp = GPLearner(sigma_f=g.sigma_f, length_scale=g.length_scale, sigma_n=g.sigma_n,
                   beta=g.beta, domain_lo=g.domain_lo, domain_hi=g.domain_hi)
    z = np.linspace(-2.0, 12.0, 30)[:, None]
    gp.fit(z, ReferenceWind()(z))
    bound = band or TabulatedBound.from_bound(gp, Box(g.domain_lo, g.domain_hi), 2000)
    planner = Planner(system, scn.h, scn.horizon, scn.substeps, scn.goal, scn.safe,
                      scn.unsafe, scn.input_box, CostSpec(explore="altitude"),
                      SearchConfig(candidates=256, iterations=5), seed=1)
    return scn, system, gp, bound, planner


def _independent_check(scn, system, bound, x, inputs, target):
    """Re-derive feasibility with the numpy rollout and Box methods only."""
    tube = reach_tube(system, bound, Box.point(x), inputs, scn.h, scn.substeps, backend="numpy")
    final = Box(tube.lo[0, -1], tube.hi[0, -1])
    ok = bool(tube.certified[0]) and target.contains(final)
    for j in range(tube.enc_lo.shape[1]):
        e = Box(tube.enc_lo[0, j], tube.enc_hi[0, j])
        ok &= not any(e.intersects(u) for u in scn.unsafe)
    return ok


def test_feasible_plans_are_certified_by_an_independent_rollout():
    scn, system, gp, bound, planner = _quad_setup()
    x = np.array([0.0, 0.0, 5.0, 0.0, 0.0, 0.0])  # well informed GP all the way up
    x[0] = -3.0
    res = planner.solve(x, bound, "goal")
    assert res.feasible and res.status == "certified" and res.violation == 0.0
    assert _independent_check(scn, system, bound, x, res.inputs, scn.goal)
    res = planner.solve(np.array(scn.x0), bound, "explore")
    assert res.feasible
    assert _independent_check(scn, system, bound, np.array(scn.x0), res.inputs, scn.safe)
    assert res.tube.lo.shape == (1, scn.horizon * scn.substeps + 1, 6)
    assert res.inputs.shape == (scn.horizon, 2) and scn.input_box.contains(res.inputs.min(0))


def test_wide_band_makes_both_problems_infeasible():
    scn, system, gp, _, planner = _quad_setup()
    wide = IntervalBound([-30.0, -30.0], [30.0, 30.0])
    for mode in ("goal", "explore"):
        res = planner.solve(np.array(scn.x0), wide, mode)
        assert not res.feasible and res.cost == np.inf and res.violation > 0
        assert res.status in ("infeasible", "uncertified")
        assert not _independent_check(scn, system, wide, np.array(scn.x0), res.inputs,
                                      scn.goal if mode == "goal" else scn.safe)


def test_compiled_scoring_matches_numpy_scoring():
    scn, system, gp, bound, planner = _quad_setup()
    rng = np.random.default_rng(0)
    U = rng.uniform(scn.input_box.lo, scn.input_box.hi, size=(200, scn.horizon, 2))
    x = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    for mode in ("goal", "explore"):
        tube, viol, cost = planner.evaluate(x, bound, U, mode)
        target = scn.goal if mode == "goal" else scn.safe
        v_np = planner.violation(tube, target)
        np.testing.assert_allclose(viol, v_np, rtol=1e-9, atol=1e-12)
        feas = viol <= 0
        c_np = np.full(len(U), np.inf)
        if feas.any():
            c_np[feas] = planner.objective(tube.select(feas), mode, None)
        np.testing.assert_allclose(cost, c_np, rtol=1e-9)


def test_violation_is_zero_exactly_for_feasible_tubes():
    scn, system, gp, bound, planner = _quad_setup()
    rng = np.random.default_rng(3)
    U = rng.uniform(scn.input_box.lo, scn.input_box.hi, size=(64, scn.horizon, 2)) * 0.3
    U[:, :, 0] += 9.81 * 0.7
    x = np.array(scn.x0)
    tube, viol, _ = planner.evaluate(x, bound, U, "explore")
    for i in range(len(U)):
        ok = _independent_check(scn, system, bound, x, U[i], scn.safe)
        assert ok == (viol[i] <= 0), i


def test_planner_rejects_bad_configuration():
    scn, system, gp, bound, planner = _quad_setup()
    with pytest.raises(ValueError, match="goal box has 2 components"):
        dataclasses.replace(planner, goal=Box([0, 0], [1, 1]))
    with pytest.raises(ValueError, match="explore cost"):
        dataclasses.replace(planner, cost=CostSpec(explore="fun"))
    with pytest.raises(ValueError, match="mode"):
        planner.solve(np.array(scn.x0), bound, "wander")
    with pytest.raises(ValueError, match="plan must have shape"):
        planner.solve(np.array(scn.x0), bound, "goal", warm=np.zeros((2, 2)))
    with pytest.raises(ValueError, match="state"):
        planner.solve(np.zeros(4), bound, "goal")
