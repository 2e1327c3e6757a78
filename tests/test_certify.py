"""Certified return sets (:mod:`safemm.certify`) and their interval arithmetic
(:mod:`safemm.interval`), against independent oracles: sampled values and finite
differences for the inclusions, Monte Carlo closed-loop trajectories (fine time grid,
disturbances inside the band, bang-bang included) for the certificates."""

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from safemm import Box
from safemm.certify import ReturnCertifier, certify_return
from safemm.interval import DUAL_OPS, NUMPY_OPS, affine_variables, variables
from safemm.loop import _bound_for, build_episode
from safemm.reach import IntervalBound, intersects_any
from safemm.safety import QuadReturn, make_safety
from safemm.scenario import load_scenario
from tests._mc import rk4_held


def _expr(x, ops):
    """A composition of every elementary operation of :mod:`safemm.interval`."""
    a, b, c = x
    return [
        ops.sin(a) * ops.cos(b) + ops.tanh(c * 2.0) - a * b,
        ops.ssat(a * 3.0 + c, -1.5, 2.5) / (ops.cos(b * 0.5) + 1.5),
        ops.tan(b * 0.4) * (c - a) * (-0.7),
        ops.soft_clip(a * 4.0 - b, 3.0, 2.0),
    ]


def test_dual_encloses_values_and_derivatives():
    rng = np.random.default_rng(0)
    lo = rng.uniform(-2, 1.5, size=(300, 3))
    hi = lo + rng.uniform(0, 1.5, size=(300, 3))
    out = _expr(variables(lo, hi), DUAL_OPS)
    s = rng.uniform(size=(300, 40, 3))
    pts = lo[:, None] + s * (hi - lo)[:, None]
    vals = np.stack(_expr(list(np.moveaxis(pts, -1, 0)), NUMPY_OPS), -1)  # (300, 40, 3)
    eps = 1e-6
    worst_v = worst_g = 0.0
    for k, o in enumerate(out):
        worst_v = max(worst_v, float(np.max(o.lo[:, None] - vals[..., k])),
                      float(np.max(vals[..., k] - o.hi[:, None])))
        for j in range(3):
            d = np.zeros(3)
            d[j] = eps
            fp = _expr(list(np.moveaxis(pts + d, -1, 0)), NUMPY_OPS)[k]
            fm = _expr(list(np.moveaxis(pts - d, -1, 0)), NUMPY_OPS)[k]
            fd = (fp - fm) / (2 * eps)
            worst_g = max(worst_g, float(np.max(o.glo[:, None, j] - fd)),
                          float(np.max(fd - o.ghi[:, None, j])))
    assert worst_v <= 1e-12
    assert worst_g <= 1e-5  # finite-difference error only


def test_centred_variables_enclose_the_parallelotope_and_are_tighter():
    """Centred variables over ``x = base + V z`` (:func:`affine_variables`): sampled
    points of the parallelotope stay inside every output range, finite differences in
    ``z`` inside the gradient intervals, and the ranges are never wider than the plain
    variables' over the parallelotope's hull (strictly narrower on a correlated one)."""
    rng = np.random.default_rng(3)
    n_box = 200
    v = rng.normal(size=(3, 3))
    base = rng.uniform(-0.5, 0.5, size=3)
    zlo = rng.uniform(-0.6, 0.3, size=(n_box, 3))
    zhi = zlo + rng.uniform(0, 0.5, size=(n_box, 3))
    xs, _ = affine_variables(zlo, zhi, base, v, np.zeros((n_box, 0)), np.zeros((n_box, 0)))
    out = _expr(xs, DUAL_OPS)
    hull = _expr(variables(np.stack([x.lo for x in xs], 1), np.stack([x.hi for x in xs], 1)),
                 DUAL_OPS)
    zs = zlo[:, None] + rng.uniform(size=(n_box, 40, 3)) * (zhi - zlo)[:, None]
    zs[:, :8] = np.where(rng.uniform(size=(n_box, 8, 3)) < 0.5, zlo[:, None], zhi[:, None])

    def f(z):
        return np.stack(_expr(list(np.moveaxis(base + z @ v.T, -1, 0)), NUMPY_OPS), -1)

    vals = f(zs)
    eps = 1e-6
    for k, o in enumerate(out):
        assert np.all(vals[..., k] >= o.lo[:, None] - 1e-12)
        assert np.all(vals[..., k] <= o.hi[:, None] + 1e-12)
        assert np.all(o.lo >= hull[k].lo - 1e-12) and np.all(o.hi <= hull[k].hi + 1e-12)
        for j in range(3):
            d = np.zeros(3)
            d[j] = eps
            fd = (f(zs + d)[..., k] - f(zs - d)[..., k]) / (2 * eps)
            assert np.all(fd >= o.glo[:, None, j] - 1e-5)
            assert np.all(fd <= o.ghi[:, None, j] + 1e-5)
    # x0 - x1 with x0 = x1 = z0: exactly 0 with centres, [-2r, 2r] on the hull
    same = np.array([[1.0, 0, 0], [1.0, 0, 0], [0, 0, 1.0]])
    xs, _ = affine_variables(zlo, zhi, np.zeros(3), same, np.zeros((n_box, 0)),
                             np.zeros((n_box, 0)))
    diff = xs[0] - xs[1]
    assert np.all(np.abs(diff.lo) <= 1e-9) and np.all(np.abs(diff.hi) <= 1e-9)


def test_dual_refuses_a_divisor_holding_zero():
    x = variables(np.array([[-1.0]]), np.array([[1.0]]))[0]
    with pytest.raises(ValueError, match="holding 0"):
        x.reciprocal()
    with pytest.raises(ValueError, match="leaves"):
        DUAL_OPS.tan(x * 2.0)


# -- the car's brake -------------------------------------------------------------------------

def _band_truth(gp, rng, bang):
    """A truth inside the GP's pointwise band: mean + beta sd times a random smooth (or
    bang-bang) field in [-1, 1]."""
    a, b, ph = rng.normal(0, 2, size=3)

    def truth(z):
        z = np.atleast_2d(z)
        m, sd = gp.predict(z)
        s = np.sin(a * z[:, :1] + b * z[:, 1:2] + ph)
        if bang:
            s = np.sign(s)
        return m + gp.beta * sd * 0.999 * s

    return truth


@pytest.mark.parametrize("name", ["car_paper", "car"])
def test_brake_certificates_hold_for_monte_carlo_trajectories(name):
    """200 states of each certified box, the step-held brake on eq. (13)-(15) with a
    truth inside the band: every state lies in the certificate's box at every step end,
    and in its stopping region all the time; no unsafe box is met."""
    scn = load_scenario(name)
    ep = build_episode(scn)
    bound = _bound_for(ep)
    system, brake = ep.system, ep.controller.safety
    cert = ReturnCertifier(system, brake, scn.unsafe, scn.safe)
    v = 30.0 if name == "car_paper" else 3.0
    centres = [(-1.0, 0.0, 0.0, v / 3), (0.0, 0.5, 0.3, v), (2.0, 0.0, -0.2, 0.8 * v),
               (-1.5, 3.0, 1.0, -v / 2)]
    half = np.array([0.1, 0.1, 0.05, 0.1 * v])
    lo = np.array(centres) - half
    hi = np.array(centres) + half
    certs = cert.certify(bound, lo, hi)
    assert sum(c.certified for c in certs) >= 3, [c.reason for c in certs]
    rng = np.random.default_rng(1)
    worst = 0.0
    for c, blo, bhi in zip(certs, lo, hi):
        if not c.certified:
            continue
        for trial in range(200):
            truth = _band_truth(ep.gp, rng, bang=trial % 2 == 1)
            x = rng.uniform(blo, bhi)
            for k in range(1, min(len(c.t), 12)):
                u = brake(x)
                sol = solve_ivp(lambda t, y: system.f(y, u, truth(y[:2])[0]), (0, scn.h), x,
                                method="DOP853", rtol=1e-10, atol=1e-12, dense_output=True)
                path = sol.sol(np.linspace(0, scn.h, 11)).T
                worst = max(worst, float(np.max(c.final.lo - path)), float(np.max(path - c.final.hi)))
                assert not np.any(intersects_any(path, path, scn.unsafe))
                x = sol.y[:, -1]
                worst = max(worst, float(np.max(c.lo[k] - x)), float(np.max(x - c.hi[k])))
    assert worst <= 1e-9, worst


def test_brake_near_an_obstacle_is_not_certified():
    scn = load_scenario("car_paper")
    ep = build_episode(scn)
    c = certify_return(ep.system, ep.controller.safety, _bound_for(ep),
                       Box([2.6, -0.2, -0.05, 25.0], [2.8, 0.2, 0.05, 30.0]), unsafe=scn.unsafe)
    assert not c and "unsafe" in c.reason


# -- the quadrotor's station keeping ----------------------------------------------------------

def _quad_certifier(dw):
    scn = load_scenario("quad_paper")
    system = scn.system_obj()
    wff = (0.95, 5.26)
    policy = make_safety(system, scn.h, scn.input_box, scn.safe, wind_ff=wff, target=(-3.0, -1.0))
    bound = IntervalBound(np.array(wff) - dw, np.array(wff) + dw)
    return scn, system, policy, ReturnCertifier(system, policy, scn.unsafe, scn.safe), bound


@pytest.mark.parametrize("dw", [0.01, 0.02])
def test_quad_invariant_box_holds_for_sampled_law_and_bang_bang_wind(dw):
    """Where the certificate claims an invariant box (a narrow band; 0.02 m/s^2 was
    refused before the centred variables and the fixed-point shape), 200 states of it
    under the law sampled every millisecond and a bang-bang wind inside the band stay in
    it for 10 s (RK4 at 0.25 ms between samples)."""
    scn, system, policy, cert, bound = _quad_certifier(dw)
    inv = cert.invariant_box(bound)
    assert inv is not None
    r, xlo, xhi = inv
    rng = np.random.default_rng(2)
    # states of the box [-r, r] in the certificate's coordinates z = T (x - x_e)
    z = rng.uniform(-r, r, size=(200, 6))
    z[:12] = np.sign(rng.normal(size=(12, 6))) * r  # corners
    x = cert.x_e + z @ cert.V.T
    w_lo, w_hi = bound.lo, bound.hi
    switch = rng.uniform(0.05, 0.5, size=(200, 2))
    sign = rng.choice([-1.0, 1.0], size=(200, 2))
    dt, sub = policy.sample_dt, 4
    worst = 0.0
    for k in range(int(10.0 / dt)):
        u = np.stack(policy.law(list(x.T), NUMPY_OPS), -1)  # inside U here (certified)
        t = k * dt
        flip = np.floor(t / switch) % 2 == 1
        w = np.where((sign > 0) ^ flip, w_hi, w_lo)
        x = rk4_held(system.f, x, u, w, dt / sub, sub)
        if k % 10 == 0:
            z = (x - cert.x_e) @ cert.T.T
            worst = max(worst, float(np.max(np.abs(z) / r)) - 1.0)
            assert np.all((x >= xlo - 1e-12) & (x <= xhi + 1e-12))
    assert worst <= 1e-9, worst


def test_quad_certificate_is_refused_with_the_papers_band():
    """Measured limit (docs/limitations.md): with a band of 0.3 m/s^2 no invariant box of the station
    keeping fits, and certificates say so instead of passing."""
    scn, system, policy, cert, bound = _quad_certifier(0.3)
    assert cert.invariant_box(bound) is None
    c = cert.certify(bound, policy.equilibrium[None] - 0.01, policy.equilibrium[None] + 0.01)[0]
    assert not c and "invariant" in c.reason


def test_certify_return_rejects_bad_input():
    scn = load_scenario("car_paper")
    ep = build_episode(scn)
    with pytest.raises(ValueError, match="components"):
        certify_return(ep.system, ep.controller.safety, _bound_for(ep), Box([0.0], [1.0]))
    with pytest.raises(TypeError, match="cannot certify"):
        certify_return(ep.system, lambda x: np.zeros(2), _bound_for(ep),
                       Box(np.zeros(4), np.ones(4)))
    cert = ReturnCertifier(ep.system, ep.controller.safety, scn.unsafe, scn.safe)
    with pytest.raises(ValueError, match="ordered"):
        cert.certify(_bound_for(ep), np.ones((1, 4)), np.zeros((1, 4)))


def test_certificate_box_at_times():
    scn = load_scenario("car_paper")
    ep = build_episode(scn)
    c = certify_return(ep.system, ep.controller.safety, _bound_for(ep),
                       Box([-1.2, -0.1, -0.05, 9.0], [-1.0, 0.1, 0.05, 10.0]), unsafe=scn.unsafe)
    assert c
    lo, hi = c.box_at(0.0)
    np.testing.assert_array_equal(lo, c.lo[0])
    lo, hi = c.box_at(1e6)
    np.testing.assert_array_equal(lo, c.final.lo)
    with pytest.raises(ValueError, match="non-negative"):
        c.box_at(-1.0)


def test_a_terminal_box_that_cannot_be_certified_is_refused(tmp_path):
    import dataclasses
    import subprocess
    import sys

    from safemm.scenario import scenario_to_toml

    scn = load_scenario("car_paper")
    # a terminal box whose fast states cannot brake before the obstacle at X = 0.5
    bad = dataclasses.replace(scn, terminal=Box([-0.5, -1.0, -0.1, 40.0], [0.0, 1.0, 0.1, 50.0]))
    with pytest.raises(ValueError, match="cannot be certified"):
        build_episode(bad)
    path = tmp_path / "bad_terminal.toml"
    path.write_text(scenario_to_toml(bad))
    proc = subprocess.run([sys.executable, "-m", "safemm.cli", "run", "--scenario", str(path), "--no-mcap", "--no-rrd",
                           "--steps", "1"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc.stderr
    lines = [ln for ln in proc.stderr.strip().splitlines() if ln.strip()]
    assert "cannot be certified" in lines[-1] and "Traceback" not in proc.stderr


def test_quad_return_is_a_certifiable_law():
    assert isinstance(_quad_certifier(0.01)[2], QuadReturn)


def test_mujoco_car_error_while_braking_scales_with_speed():
    """The brake certificate reads the MuJoCo car's residual as proportional to the speed
    (its hub servos hold it at rest). Checked on the plant: braking from several speeds,
    each step's deviation from eqs. (13)-(15) restarted at the step start stays within
    ``r h |v_k|``."""
    scn = load_scenario("car")
    ep = build_episode(scn)
    plant, system, brake = ep.plant, ep.system, ep.controller.safety
    r = np.asarray(scn.planner.residual)
    for v0, psi in ((4.5, 0.0), (2.0, 0.6), (-1.5, -0.3)):
        x = plant.reset(np.array([-1.5, 0.5, psi, v0]))
        for _ in range(6):
            u = brake(x)
            sol = solve_ivp(lambda t, y: system.f(y, u, plant.truth(y[:2][None])[0]),
                            (0, scn.h), x, rtol=1e-10, atol=1e-12)
            x_next = plant.step(u).x
            dev = np.abs(x_next - sol.y[:, -1])
            allowed = r * scn.h * abs(x[3]) + 1e-9
            assert np.all(dev[[0, 1, 3]] <= allowed[[0, 1, 3]]), (v0, x, dev, allowed)
            x = x_next
    plant.close()


# -- a law of a user's own system ------------------------------------------------------------

class _HoldStation:
    """Station keeping of a declared double integrator with an unknown force ``c(p)``:
    ``a = -k_p (p - p_ref) - k_d v - c_nominal``, inside ``U`` on the boxes certified."""

    hold = "continuous"
    sample_dt = 0.0

    def __init__(self, p_ref, c_nominal, k_p=2.0, k_d=3.0):
        self.p_ref, self.c_nominal, self.k_p, self.k_d = p_ref, c_nominal, k_p, k_d
        self.equilibrium = np.array([p_ref, 0.0])
        self.w_nominal = np.array([c_nominal])

    def law(self, x, ops):
        p, v = x
        return ((p - self.p_ref) * (-self.k_p) + v * (-self.k_d) - self.c_nominal,)

    def closed_loop(self, x, w, ops):
        (a,) = self.law(x, ops)
        return [x[1], a + w[0]]

    def __call__(self, x):
        return np.array([self.law(list(np.asarray(x, float)), NUMPY_OPS)[0]])


@pytest.mark.parametrize("count", [60, pytest.param(200, marks=pytest.mark.slow)])
def test_a_declared_system_with_its_own_law_is_certified_and_holds(count):
    """The certificate is not the quadrotor's: a system declared with casadi and a law
    written against the ``ops`` protocol (:mod:`safemm.safety`) get a certified return
    whose boxes hold ``count`` Monte Carlo trajectories (bang-bang force inside the band,
    8 of them from corners of the start box, DOP853 with ``max_step = 0.01``: about 0.5 s
    each), and a box that reaches an unsafe one is refused."""
    declare = pytest.importorskip("safemm.declare").declare
    system = declare(
        "cart", states={"p": "m", "v": "m/s"}, inputs={"a": "m/s^2"},
        unknowns={"c": ("m/s^2", ("p",))}, input_box=([-4.0], [4.0]),
        f=lambda x, u, w: [x[1], u[0] + w[0]],
    )
    law = _HoldStation(p_ref=0.0, c_nominal=0.3)
    bound = IntervalBound(np.array([0.25]), np.array([0.35]))
    wall = Box([0.9, -np.inf], [1.2, np.inf])
    start = Box([0.3, -0.3], [0.5, 0.0])
    cert = certify_return(system, law, bound, start, unsafe=(wall,))
    assert cert, cert.reason
    assert not intersects_any(cert.enc_lo, cert.enc_hi, (wall,)).any()
    rng = np.random.default_rng(5)
    x0 = start.lo + rng.uniform(size=(count, 2)) * (start.hi - start.lo)
    x0[:8] = np.where(rng.uniform(size=(8, 2)) < 0.5, start.lo, start.hi)
    period = rng.uniform(0.1, 1.0, size=count)
    t_end = float(cert.t[-1]) + 3.0
    grid = np.linspace(0.0, t_end, 1201)
    for j in range(count):
        def rhs(t, x, j=j):
            c = 0.35 if np.floor(t / period[j]) % 2 == 0 else 0.25
            return [x[1], law(x)[0] + c]

        sol = solve_ivp(rhs, (0.0, t_end), x0[j], method="DOP853", t_eval=grid,
                        rtol=1e-10, atol=1e-12, max_step=0.01)
        for t, x in zip(sol.t, sol.y.T):
            lo, hi = cert.box_at(t)
            assert np.all(x >= lo - 1e-9) and np.all(x <= hi + 1e-9), (j, t, x, lo, hi)
    near = Box([0.8, 0.3], [0.85, 0.4])  # moving towards the wall, inputs inside U
    refused = certify_return(system, law, bound, near, unsafe=(wall,))
    assert not refused and "unsafe" in refused.reason


def test_seeded_invariant_box_of_the_boat_is_larger_and_holds():
    """The boat's current pushes along ``x`` only, so its smallest invariant box is tiny
    in ``y`` and every return had to converge to it (15-26 s). The seeded box
    (``ReturnCertifier._seeded_invariant``) is wide along ``y`` and as wide elsewhere as
    the band needs. Oracle: 300 states of it (its corners among them) under the law
    sampled every ``sample_dt``, a bang-bang current inside the band and RK4 between
    samples, stay in it for 20 s."""
    ep = build_episode(load_scenario("boat_ode"))
    ep.plant.close()
    law, system = ep.controller.safety, ep.system
    c_ff = float(law.w_nominal[0])
    bound = IntervalBound(np.array([c_ff - 0.03]), np.array([c_ff + 0.03]))
    cert = ReturnCertifier(system, law, ep.info.unsafe, ep.info.safe)
    small = cert._smallest_invariant(bound)
    inv = cert.invariant_box(bound)
    assert small is not None and inv is not None
    r, xlo, xhi = inv
    slo, shi = cert._x_box(-small[None], small[None])
    assert (xhi[1] - xlo[1]) > 10 * (shi[0, 1] - slo[0, 1])  # y: far wider
    assert np.all(xlo >= ep.info.safe.lo) and np.all(xhi <= ep.info.safe.hi)
    rng = np.random.default_rng(11)
    z = rng.uniform(-r, r, size=(300, 4))
    z[:16] = np.array(np.meshgrid(*[[-1.0, 1.0]] * 4, indexing="ij")).reshape(4, -1).T * r
    x = cert.x_e + z @ cert.V.T
    switch = rng.uniform(0.1, 2.0, size=300)
    sign = rng.choice([-1.0, 1.0], size=300)
    dt, sub = law.sample_dt, 4
    worst = -1.0
    for k in range(int(20.0 / dt)):
        u = np.stack(law.law(list(x.T), NUMPY_OPS), -1)
        flip = np.floor(k * dt / switch) % 2 == 1
        w = np.where((sign > 0) ^ flip, bound.hi[0], bound.lo[0])[:, None]
        x = rk4_held(system.f, x, u, w, dt / sub, sub)
        if k % 5 == 0:
            zz = (x - cert.x_e) @ cert.T.T
            worst = max(worst, float(np.max(np.abs(zz) / r)) - 1.0)
            assert np.all((x >= xlo - 1e-12) & (x <= xhi + 1e-12)), k
    assert worst <= 1e-9, worst
    # the corners reach the boundary's neighbourhood: the oracle is not idle
    assert worst > -0.5


class _DampedStation:
    """``a = -2 p - 3 v`` on a cart with an unknown drag ``c(p) v``: the unknown enters
    through ``v``, so ``J_w = 0`` at the equilibrium."""

    hold = "continuous"
    sample_dt = 0.0
    equilibrium = np.array([0.0, 0.0])
    w_nominal = np.array([0.5])

    def law(self, x, ops):
        p, v = x
        return (p * (-2.0) + v * (-3.0),)

    def closed_loop(self, x, w, ops):
        (a,) = self.law(x, ops)
        return [x[1], a - x[1] * w[0]]

    def __call__(self, x):
        return np.array([self.law(list(np.asarray(x, float)), NUMPY_OPS)[0]])


def test_a_law_whose_band_vanishes_at_rest_is_certified_and_holds():
    """The certifier shaped its coordinates by the band's channels at the equilibrium and
    divided by zero when none acted there (issue 21's note): the drag ``c(p) v`` vanishes at
    rest. Now certified, and 40 Monte Carlo trajectories (bang-bang drag in the band) stay
    in the certificate's boxes."""
    declare = pytest.importorskip("safemm.declare").declare
    system = declare(
        "cart_drag", states={"p": "m", "v": "m/s"}, inputs={"a": "m/s^2"},
        unknowns={"c": ("1/s", ("p",))}, input_box=([-4.0], [4.0]),
        f=lambda x, u, w: [x[1], u[0] - x[1] * w[0]],
    )
    law = _DampedStation()
    bound = IntervalBound(np.array([0.3]), np.array([0.7]))
    start = Box([0.3, -0.3], [0.5, 0.0])
    with np.errstate(all="raise"):
        cert = certify_return(system, law, bound, start)
    assert cert, cert.reason
    rng = np.random.default_rng(8)
    x0 = start.lo + rng.uniform(size=(40, 2)) * (start.hi - start.lo)
    x0[:4] = np.array([[0.3, -0.3], [0.3, 0.0], [0.5, -0.3], [0.5, 0.0]])
    period = rng.uniform(0.1, 1.0, size=40)
    t_end = float(cert.t[-1]) + 5.0
    grid = np.linspace(0.0, t_end, 301)
    for j in range(40):
        def rhs(t, x, j=j):
            c = 0.7 if np.floor(t / period[j]) % 2 == 0 else 0.3
            return [x[1], law(x)[0] - x[1] * c]

        sol = solve_ivp(rhs, (0.0, t_end), x0[j], method="DOP853", t_eval=grid,
                        rtol=1e-10, atol=1e-12, max_step=0.01)
        for t, x in zip(sol.t, sol.y.T):
            lo, hi = cert.box_at(t)
            assert np.all(x >= lo - 1e-9) and np.all(x <= hi + 1e-9), (j, t, x, lo, hi)
