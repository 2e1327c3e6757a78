"""A brake generated from the declared model (``[safety] controller = "auto-brake"``,
issue 21): built for systems that can stop (laid out unlike the car), refused in one
line for systems that cannot, its stopping regions checked by Monte Carlo (2,000
trajectories each, every unknown function inside the band, the law sampled as the plant
samples it: 0 escapes), and a whole run on the ODE plant with both loggers."""

import dataclasses
import sys
import types
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from safemm.autobrake import BrakeLaw, brake_law, rest_refusal
from safemm.autolaw import AutoLawError
from safemm.box import Box
from safemm.certify import ReturnCertifier
from safemm.declare import declare
from safemm.interval import NUMPY_OPS
from safemm.logging.replay import read_run
from safemm.planner import Planner
from safemm.reach import IntervalBound
from safemm.scenario import load_scenario
from safemm.settle import _settle, settle

BRAKE = Path(__file__).parent / "scenarios" / "brake"
sys.path.insert(0, str(BRAKE))
import systems  # noqa: E402  (tests/scenarios/brake/systems.py)

sys.path.insert(0, str(Path(__file__).parent))
from _fake_run import rrd_verify  # noqa: E402
from _logged_run import run_logged  # noqa: E402

SAFE = {"skid": Box([-2.5, -1.0, -10.0, -10.0], [2.5, 1.0, 10.0, 10.0]),
        "puck": Box([-10.0, -10.0, -2.5, -2.5], [10.0, 10.0, 2.5, 2.5]),
        "sled": Box([-10.0, -2.5], [10.0, 2.5])}
BAND = IntervalBound(np.array([0.0]), np.array([0.5]))
"""The unknown share of push lost, anywhere in [0, 0.5]."""


def _scenario(system, safe, unsafe=()):
    return types.SimpleNamespace(x0=np.zeros(system.n), safe=safe, unsafe=tuple(unsafe),
                                 input_box=system.input_box,
                                 safety=types.SimpleNamespace(target=None))


def _gp(system, w=0.25):
    return types.SimpleNamespace(predict=lambda z: (np.full((len(z), system.p), w),
                                                    np.zeros((len(z), system.p))))


def _law(name):
    system = getattr(systems, name)
    return brake_law(system, _scenario(system, SAFE[name]), _gp(system), sample_dt=0.01)


def test_a_brake_is_generated_for_systems_laid_out_unlike_the_car():
    for name in ("skid", "puck"):
        law = _law(name)
        assert isinstance(law, BrakeLaw) and law.settles
        vel = law.velocity
        assert np.all(law.K[:, ~vel] == 0) and np.all(law.u_e == 0)
        # the linear velocity loop contracts in the law's coordinates
        a_cl = law.A[np.ix_(vel, vel)] - law.B[vel] @ law.K[:, vel]
        assert np.all(np.linalg.eigvals(a_cl).real < 0)
    # the skid's steering does not act on its speed: it stays at rest (the heading frozen)
    assert np.all(_law("skid").K[1] == 0)


def _monte_carlo(law, lo, hi, band=BAND, scale=None, n=2000, t_end=10.0, sub=2, seed=0):
    """Escapes from the stopping regions of the box ``[lo, hi]``: ``n`` states of the box
    (its corners first), each under its own unknown function g(x) inside the band, the
    law held over every ``sample_dt`` (RK4, ``sub`` steps a sample), checked at every
    sample. Returns ``(escapes, largest final speed)``."""
    system = law.system
    cert = ReturnCertifier(system, law, (), Box(np.full(system.n, -np.inf),
                                                 np.full(system.n, np.inf)))
    if scale is None:  # the box scale, then the round one where it fails
        (why, rlo, rhi), = settle(law, band, lo[None], hi[None],
                                  sampling_gain=cert._sampling_gain)
    else:
        (why, rlo, rhi), = _settle(law, band, lo[None], hi[None], scale,
                                   cert._sampling_gain, None)
    assert not why, why
    rng = np.random.default_rng(seed)
    k = np.arange(2 ** system.n)[:, None] >> np.arange(system.n) & 1
    x = lo + rng.random((n, system.n)) * (hi - lo)
    x[:len(k)] = np.where(k == 1, hi, lo)
    freq, phase = 3.0 * rng.random(n), 6.3 * rng.random(n)
    gi = list(system.gp_inputs)

    glo, ghi = float(band.lo[0]), float(band.hi[0])

    def g(x):  # inside the band
        return (glo + (ghi - glo) * (0.5 + 0.5 * np.sin(freq * x[:, gi[0]] + phase)))[:, None]

    def f(x, u):
        out = system.field(list(x.T), list(u.T), list(g(x).T), NUMPY_OPS)
        return np.stack(np.broadcast_arrays(*out), axis=-1)

    dt = law.sample_dt / sub
    escapes = 0
    for _ in range(int(round(t_end / law.sample_dt))):
        u = np.stack(np.broadcast_arrays(*law.law(list(x.T), NUMPY_OPS)), axis=-1)
        for _ in range(sub):
            k1 = f(x, u)
            k2 = f(x + 0.5 * dt * k1, u)
            k3 = f(x + 0.5 * dt * k2, u)
            k4 = f(x + dt * k3, u)
            x = x + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        inside = np.all((x[:, None] >= rlo[None] - 1e-12) & (x[:, None] <= rhi[None] + 1e-12),
                        axis=2).any(axis=1)
        escapes += int(np.sum(~inside))
    return escapes, float(np.max(np.abs(x[:, law.velocity])))


@pytest.mark.parametrize("name, lo, hi, g_hi, scale", [
    ("skid", [1.0, -0.2, 0.0, 0.0], [1.5, 0.2, 0.2, 0.2], 0.5, None),
    ("puck", [0.0, 0.0, 0.8, -0.6], [0.2, 0.2, 1.2, -0.2], 0.5, None),
    ("sled", [0.0, 1.0], [0.1, 1.2], 0.95, None),  # a saturated push: it slows at a rate
    ("puck", [0.0, 0.0, 1.5, 0.0], [0.1, 0.1, 1.6, 0.1], 0.7, "round"),
])
def test_the_stopping_regions_hold_every_trajectory_of_a_monte_carlo(name, lo, hi, g_hi,
                                                                      scale):
    band = IntervalBound(np.array([0.0]), np.array([g_hi]))
    escapes, speed = _monte_carlo(_law(name), np.array(lo), np.array(hi), band, scale)
    assert escapes == 0
    assert speed < 0.05  # the oracle ran until the brake had all but stopped


def test_systems_that_cannot_stop_are_refused_in_one_line():
    force = declare("pushed", states={"p": "m", "v": "m/s"}, inputs={"a": "m/s^2"},
                    unknowns={"F": ("m/s^2", ("p",))}, input_box=([-2.0], [2.0]),
                    f=lambda x, u, w: [x[1], u[0] - 0.8 * x[1] + w[0]])
    swing = declare("swing", states={"th": "rad", "om": "rad/s"}, inputs={"tau": "1/s^2"},
                    unknowns={"d": ("1/s^2", ("th",))}, input_box=([-20.0], [20.0]),
                    f=lambda x, u, w: [x[1], u[0] - 9.81 * ca.sin(x[0]) - (1 + w[0]) * x[1]])
    crawl = declare("crawl", states={"x": "m"}, inputs={"u": "m/s"},
                    unknowns={"g": ("1", ("x",))}, input_box=([-1.0], [1.0]),
                    f=lambda x, u, w: [(1 - w[0]) * u[0]])
    cases = [(force, "the unknown ['F'] acts at rest: v' = "),
             (swing, "no constant input holds the swing at rest everywhere: om' = "),
             (crawl, "no state of 'crawl' is velocity-like")]
    for system, msg in cases:
        safe = Box(np.full(system.n, -2.0), np.full(system.n, 2.0))
        with pytest.raises(AutoLawError, match="controller = 'auto-brake'") as exc:
            brake_law(system, _scenario(system, safe), _gp(system, 0.0))
        assert msg in str(exc.value) and "\n" not in str(exc.value)
    rest = [True, False, False, False]
    assert rest_refusal(systems.skid, [0.0, 0.0], rest) is None
    # the symbolic rest check: a push held at rest moves the cart, for some g
    assert rest_refusal(systems.skid, [0.5, 0.0], rest).startswith("the unknown ['g'] acts")


def test_a_stopping_region_that_reaches_an_unsafe_box_or_a_model_error_is_refused():
    law = _law("skid")
    wall = Box([-np.inf, -np.inf, 1.0, -np.inf], [np.inf, np.inf, 2.0, np.inf])
    safe = SAFE["skid"]
    lo, hi = np.array([[1.5, -0.05, 0.0, -0.05]]), np.array([[1.6, 0.05, 0.1, 0.05]])
    hit = ReturnCertifier(law.system, law, (wall,), safe).certify(BAND, lo, hi)[0]
    assert not hit and "meets an unsafe box" in hit.reason
    far = ReturnCertifier(law.system, law, (), safe).certify(BAND, lo, hi)[0]
    assert far and far.final.hi[2] > 1.0  # the stop reaches past the wall's near face
    out = ReturnCertifier(law.system, law, (), safe, residual=np.full(4, 0.01)).certify(
        BAND, lo, hi)[0]
    assert not out and "model-error bound" in out.reason
    # the brake cannot stop where the band lets the unknown take all of its push
    gone = ReturnCertifier(law.system, law, (), safe).certify(
        IntervalBound(np.array([0.0]), np.array([1.5])), lo, hi)[0]
    assert not gone and "cannot be shown to stop" in gone.reason


def test_a_run_with_a_generated_brake_reaches_its_goal_safely_with_both_loggers(tmp_path):
    scn = load_scenario(BRAKE / "skid.toml")
    rrd, mcap = tmp_path / "skid.rrd", tmp_path / "skid.mcap"
    s, records, _ = run_logged(scn, rrd, mcap, scn.max_steps, (), "skid_brake")
    assert s["reached_goal"], s
    assert s["unsafe_entries"] == 0 and s["band_violations"] == 0
    assert s["containment"]["violations"] == 0 and s["containment"]["checked"] == s["steps"]
    assert s["uncertified_fallback_steps"] == 0, s["uncertified_fallback_reasons"]
    rc, out = rrd_verify(rrd)
    assert rc == 0, out
    assert len(read_run(mcap).steps) == len(records)


def test_the_generated_brake_stops_the_cart_when_explore_plans_are_refused(tmp_path):
    """Three steps of plans, then every solve refused: the run falls back on the last
    certified plan and then the brake, whose stopping region holds the cart (containment
    checked on every step), logged to both files."""
    scn = load_scenario(BRAKE / "skid.toml")
    real_solve = Planner.solve
    calls = []

    def refuse_later(self, *a, **kw):
        res = real_solve(self, *a, **kw)
        calls.append(1)
        if len(calls) <= 6:  # an explore and a goal solve a step
            return res
        return dataclasses.replace(res, feasible=False, status="infeasible",
                                   violation=max(res.violation, 1.0))

    rrd, mcap = tmp_path / "stop.rrd", tmp_path / "stop.mcap"
    s, records, actions = run_logged(scn, rrd, mcap, 12, [(Planner, "solve", refuse_later)],
                                     "skid_brake_stop")
    assert s["fallback_steps"] >= 8 and s["uncertified_fallback_steps"] == 0
    assert s["unsafe_entries"] == 0 and s["safe"] is True
    assert all(r.containment_checked for r in records)
    assert s["containment"]["violations"] == 0
    assert any(isinstance(a, BrakeLaw) for a in actions)  # the brake itself ran
    assert abs(records[-1].x_next[0]) < 0.05  # and stopped the cart
    rc, out = rrd_verify(rrd)
    assert rc == 0, out
    back = read_run(mcap)
    assert not back.truncated and len(back.steps) == len(records)


def test_a_run_of_a_system_that_cannot_stop_is_refused_before_it_starts(tmp_path):
    """The double integrator's unknown force acts at rest: ``safemm run`` with
    ``controller = "auto-brake"`` exits 2 with one line naming it, and writes no step."""
    import subprocess

    auto = Path(__file__).parent / "scenarios" / "auto"
    text = (auto / "drag_di.toml").read_text().replace('controller = "auto"',
                                                        'controller = "auto-brake"')
    scn = tmp_path / "drag_di_brake.toml"
    scn.write_text(text.replace('"systems.py:', f'"{auto}/systems.py:'))
    out = subprocess.run([sys.executable, "-m", "safemm.cli", "run", "--scenario", str(scn),
                          "--no-rrd", "--no-mcap", "--no-progress"], capture_output=True,
                         text=True, timeout=300, cwd=tmp_path)
    assert out.returncode == 2, out.stdout + out.stderr
    lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, out.stderr
    assert "controller = 'auto-brake'" in lines[0] and "the unknown ['F'] acts at rest" in lines[0]


def test_a_rest_casadi_does_not_simplify_is_proved_over_each_stopping_region():
    """The sled's saturated push is 0 at rest only through fmin/fmax: the law leaves rest
    to the certificate, which proves it by interval arithmetic where the band keeps the
    saturation's limit positive, and refuses where it does not (a limit that turns
    negative only for g > 21, beyond the design's samples)."""
    law = _law("sled")
    assert not law.rest_symbolic
    lo, hi = np.array([[0.0, 1.0]]), np.array([[0.1, 1.2]])
    cert = ReturnCertifier(law.system, law, (), SAFE["sled"])
    assert cert.certify(IntervalBound(np.array([0.0]), np.array([0.95])), lo, hi)[0]
    odd = declare("odd_sled", states={"x": "m", "v": "m/s"}, inputs={"a": "m/s^2"},
                  unknowns={"g": ("1", ("x",))}, input_box=([-3.0], [3.0]),
                  f=lambda x, u, w: [x[1], ca.fmin(ca.fmax(u[0], -(1.0 - ca.fmax(w[0] - 20.0, 0))),
                                                   1.0 - ca.fmax(w[0] - 20.0, 0)) - 0.1 * x[1]])
    law = brake_law(odd, _scenario(odd, SAFE["sled"]), _gp(odd, 0.0))
    cert = ReturnCertifier(odd, law, (), SAFE["sled"])
    assert cert.certify(IntervalBound(np.array([0.0]), np.array([0.5])), lo, hi)[0]
    c = cert.certify(IntervalBound(np.array([0.0]), np.array([30.0])), lo, hi)[0]
    assert not c and "rest is not proved" in c.reason


def test_a_rotating_coupling_is_certified_with_the_round_scale():
    """The puck's table turns its velocity. From 1 m/s the box scale's stopping region
    reaches an unsafe box 3 m ahead (the coupling costs it contraction); the round scale's
    is about half as long and clears it (its Monte Carlo is above)."""
    law = _law("puck")
    wall = Box([3.0, -np.inf, -np.inf, -np.inf], [3.5, np.inf, np.inf, np.inf])
    cert = ReturnCertifier(law.system, law, (wall,), SAFE["puck"])
    band = IntervalBound(np.array([0.0]), np.array([0.7]))
    lo, hi = np.array([[0.0, 0.0, 1.0, 0.0]]), np.array([[0.1, 0.1, 1.1, 0.1]])
    box = _settle(law, band, lo, hi, "box", cert._sampling_gain, (wall,))[0]
    assert "meets an unsafe box" in box[0]
    c = cert.certify(band, lo, hi)[0]
    assert c and c.final.hi[0] < 3.0
