"""``[safety] controller = "auto"`` (issue 21, ``safemm.autolaw``): a law generated from
three declared systems the project has never seen, none shaped like the car, quadrotor or
boat; Monte Carlo oracles of its certificates; the refusals, one line each."""

import types

import numpy as np
import pytest

from safemm.autolaw import AutoLawError, auto_law, velocity_like
from safemm.box import Box
from safemm.certify import ReturnCertifier
from safemm.declare import declare
from safemm.interval import DUAL_OPS, variables
from safemm.reach import IntervalBound

DRAG = 0.8


def drag_di():
    """A drag-damped double integrator pushed by an unknown force field F(p)."""
    return declare("drag_di", states={"p": "m", "v": "m/s"}, inputs={"a": "m/s^2"},
                   unknowns={"F": ("m/s^2", ("p",))}, input_box=([-2.0], [2.0]),
                   f=lambda x, u, w: [x[1], u[0] - DRAG * x[1] + w[0]])


def rover():
    """An omnidirectional rover laid out (vx, vy, x, y) on ground whose traction is
    unknown: the wheels slip sideways with an acceleration k(x) (m/s^2) that depends on
    where the rover is, and rolling resistance damps both axes."""
    return declare("rover", states={"vx": "m/s", "vy": "m/s", "x": "m", "y": "m"},
                   inputs={"ax": "m/s^2", "ay": "m/s^2"}, unknowns={"k": ("m/s^2", ("x",))},
                   input_box=([-2.0, -2.0], [2.0, 2.0]),
                   f=lambda x, u, w: [u[0] - 0.5 * x[0], u[1] - 0.5 * x[1] + w[0],
                                      x[0], x[1]])


def gantry():
    """Three states: a trolley at commanded speed along its rail and a hoisted load with
    drag under an unknown draught g(x)."""
    return declare("gantry", states={"x": "m", "z": "m", "vz": "m/s"},
                   inputs={"ux": "m/s", "az": "m/s^2"}, unknowns={"g": ("m/s^2", ("x",))},
                   input_box=([-1.0, -2.0], [1.0, 2.0]),
                   f=lambda x, u, w: [u[0], x[2], u[1] - 0.6 * x[2] + w[0]])


SYSTEMS = {"drag_di": (drag_di, [0.0, 0.0], [-1.0, -2.0], [1.5, 2.0], 0.1),
           "rover": (rover, [0.0] * 4, [-2.0, -2.0, -1.0, -1.0], [2.0, 2.0, 1.5, 1.0], 0.2),
           "gantry": (gantry, [0.0] * 3, [-1.0, -1.0, -2.0], [1.5, 1.0, 2.0], 0.2)}
"""name -> (system, x0, safe lo, safe hi, GP mean of the unknown at the target)."""


def _setup(name, target=None):
    make, x0, lo, hi, w = SYSTEMS[name]
    system = make()
    scn = types.SimpleNamespace(
        x0=np.array(x0), safe=Box(lo, hi), unsafe=(), input_box=system.input_box,
        safety=types.SimpleNamespace(target=target))
    gp = types.SimpleNamespace(predict=lambda z: (np.full((len(z), system.p), w),
                                                  np.zeros((len(z), system.p))))
    return system, scn, gp


@pytest.mark.parametrize("name", list(SYSTEMS))
def test_the_generated_law_is_well_damped_inside_U_and_exact_near_the_target(name):
    system, scn, gp = _setup(name)
    law = auto_law(system, scn, gp)
    poles = law.poles
    assert np.all(poles.real < 0) and np.all(np.abs(poles.imag) <= 0.8 * -poles.real)
    # an equilibrium of f under the feed-forward
    assert np.max(np.abs(system.f(law.x_e, law.u_e, law.w_ff))) < 1e-6
    assert np.allclose(law.x_e[velocity_like(system)], 0.0, atol=1e-6)
    rng = np.random.default_rng(0)
    x = law.x_e + rng.uniform(-50, 50, (500, system.n))
    u = np.array([law(xi) for xi in x])
    assert np.all(u > system.input_box.lo) and np.all(u < system.input_box.hi)
    # the linearisation the law exposes is the Jacobian of its closed loop at x_e
    pt = np.concatenate([law.x_e, law.w_ff])[None]
    var = variables(pt, pt)
    out = law.closed_loop(var[:system.n], var[system.n:], DUAL_OPS)
    jac = np.stack([o.glo[0, :system.n] for o in out])
    assert np.allclose(jac, law.A - law.B @ law.K, atol=1e-9)


def _simulate(system, law, x, w_fn, t_end, dt):
    """The plant: the law sampled and held every ``sample_dt``, RK4 at ``dt``; states at
    every sample, ``(K + 1, N, n)``."""
    out = [x.copy()]
    k_in = int(round(law.sample_dt / dt))
    for _ in range(int(round(t_end / law.sample_dt))):
        u = np.stack([law(xi) for xi in x]) if len(x) < 50 else _law_batch(law, x)
        for _ in range(k_in):
            def f(y):
                return system.f(y, u, w_fn(y))
            k1 = f(x)
            k2 = f(x + 0.5 * dt * k1)
            k3 = f(x + 0.5 * dt * k2)
            k4 = f(x + dt * k3)
            x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        out.append(x.copy())
    return np.array(out)


def _law_batch(law, x):
    from safemm.interval import NUMPY_OPS

    u = law.law(list(x.T), NUMPY_OPS)
    return np.clip(np.stack(u, 1), law.input_box.lo, law.input_box.hi)


@pytest.mark.parametrize("name", list(SYSTEMS))
def test_monte_carlo_oracle_of_the_generated_laws_certificates(name):
    """2,000 trajectories from the certified boxes under a time-varying unknown inside
    the band: every state lies in the certificate's node boxes and, after them, in its
    invariant box; 0 escapes."""
    system, scn, gp = _setup(name)
    # one of safemm.autolaw.CANDIDATES: gentle gains, real poles
    law = auto_law(system, scn, gp, rho=16.0, damping=0.0, modal=True)
    band = IntervalBound(law.w_ff - 0.05, law.w_ff + 0.05)
    cert = ReturnCertifier(system, law, (), scn.safe, tau=0.1, t_max=20.0)
    rng = np.random.default_rng(1)
    half = 0.05 * (scn.safe.hi - scn.safe.lo)
    centres = law.x_e + rng.uniform(-0.3, 0.3, (8, system.n)) * (scn.safe.hi - scn.safe.lo)
    certs = cert.certify(band, centres - half, centres + half)
    ok = [i for i, c in enumerate(certs) if c.certified]
    assert len(ok) >= 4, [c.reason for c in certs]
    per = -(-2000 // len(ok))
    escapes = 0
    for i in ok:
        c = certs[i]
        x0 = rng.uniform(centres[i] - half, centres[i] + half, (per, system.n))
        a = rng.uniform(-1, 1, (per, 1))
        ph = rng.uniform(0, 6.3, (per, 1))
        gi = list(system.gp_inputs)

        def w_fn(y, a=a, ph=ph):
            return law.w_ff + 0.05 * np.clip(a * np.sin(3.0 * y[:, gi[:1]] + ph), -1, 1)

        t_end = float(c.t[-1]) + 2.0
        path = _simulate(system, law, x0, w_fn, t_end, law.sample_dt / 2)
        times = law.sample_dt * np.arange(len(path))
        for k, t in enumerate(times):
            blo, bhi = c.box_at(float(t)) if t <= c.t[-1] + 1e-12 else (c.final.lo, c.final.hi)
            bad = np.any(path[k] < blo - 1e-7, axis=1) | np.any(path[k] > bhi + 1e-7, axis=1)
            escapes += int(np.sum(bad))
            path[k][bad] = np.nan  # counted once
    assert escapes == 0


def test_refusals_are_one_line_naming_the_value_and_the_fix():
    system, scn, gp = _setup("drag_di", target=[2.0])  # outside the safe box
    with pytest.raises(AutoLawError, match=r"target \[2.0, 0.0\] lies outside the safe box"):
        auto_law(system, scn, gp)
    system, scn, gp = _setup("drag_di", target=[1.0, 2.0, 3.0])
    with pytest.raises(AutoLawError, match="has 3 values; controller = 'auto' needs all 2"):
        auto_law(system, scn, gp)
    pushed = declare("pushed", states={"p": "m", "v": "m/s"}, inputs={"a": "m/s^2"},
                     unknowns={"F": ("m/s^2", ("p",))}, input_box=([-1.0], [1.0]),
                     f=lambda x, u, w: [x[1], u[0] + 5.0 + w[0]])
    _, scn, gp = _setup("drag_di")
    with pytest.raises(AutoLawError, match=r"no input in U holds the pushed at rest") as e:
        auto_law(pushed, scn, gp)
    assert "\n" not in str(e.value) and "[safety] target" in str(e.value)
    blind = declare("blind", states={"p": "m", "v": "m/s"}, inputs={"a": "m/s^2"},
                    unknowns={"F": ("m/s^2", ("p",))}, input_box=([-1.0], [1.0]),
                    f=lambda x, u, w: [x[1], -x[1]])
    with pytest.raises(AutoLawError, match="not stabilisable") as e:
        auto_law(blind, scn, gp)
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("name", list(SYSTEMS))
def test_the_one_pass_law_on_boxes_equals_the_chained_operations(name):
    """``AutoLaw.law`` on Duals (``_affine``, the soft clip skipped inside its knee)
    gives the same ranges and gradients as ``(x_j - x_e_j) * -K_ij + ...`` chained."""
    from safemm.interval import affine_variables

    system, scn, gp = _setup(name)
    law = auto_law(system, scn, gp)
    rng = np.random.default_rng(0)
    n = system.n
    for scale in (0.01, 1.0):
        lo = law.x_e + scale * rng.uniform(-1, 0, (40, n))
        hi = lo + scale * rng.uniform(0, 1, (40, n))
        zr = 0.3 * scale * np.ones((40, n))
        v = rng.normal(size=(n, n))
        for xs in (variables(lo, hi),
                   affine_variables(-zr, zr, law.x_e, v, np.zeros((40, 0)), np.zeros((40, 0)))[0]):
            c, lim = law.u_center, law.u_limit
            for i, f in enumerate(law.law(xs, DUAL_OPS)):
                r = float(law.u_e[i] - c[i])
                for j, k in enumerate(law.K[i]):
                    r = (xs[j] - float(law.x_e[j])) * float(-k) + r
                r = DUAL_OPS.soft_clip(r, float(lim[i]), 0.8 * float(lim[i])) + float(c[i])
                for a, b in ((f.lo, r.lo), (f.hi, r.hi), (f.glo, r.glo), (f.ghi, r.ghi)):
                    assert np.allclose(a, b, atol=1e-9)


def _many_boxes(name, count, seed, t_max=20.0):
    """A generated law's certifier (returns of ``t_max`` s) and ``count`` boxes of 5 % of
    the safe box scattered over its middle 80 %."""
    system, scn, gp = _setup(name)
    law = auto_law(system, scn, gp, rho=16.0, damping=0.0, modal=True)
    band = IntervalBound(law.w_ff - 0.05, law.w_ff + 0.05)
    cert = ReturnCertifier(system, law, (), scn.safe, tau=0.1, t_max=t_max)
    rng = np.random.default_rng(seed)
    width = scn.safe.hi - scn.safe.lo
    centres = scn.safe.lo + width * rng.uniform(0.1, 0.9, (count, system.n))
    return cert, band, centres - 0.05 * width, centres + 0.05 * width


@pytest.mark.parametrize("name", list(SYSTEMS))
def test_ranked_proofs_find_the_first_certified_box_of_the_full_proof(name):
    """``rank`` stops the proofs once the best open rank is certified: the first
    certified box in rank order is the full proof's, with the same certificate; the
    boxes left unproved say so and are not counted as refusals."""
    from safemm.certify import NOT_NEEDED

    cert, band, lo, hi = _many_boxes(name, 12, 3)
    full = cert.certify(band, lo, hi)
    if not any(c.certified for c in full):
        pytest.fail(f"no box certified: {[c.reason for c in full]}")
    before = dict(cert.reasons)
    rank = np.arange(len(lo))[::-1]  # the last box is the best
    part = cert.certify(band, lo, hi, rank=rank)
    order = np.argsort(rank)
    first_full = next(i for i in order if full[i].certified)
    first_part = next(i for i in order if part[i].certified)
    assert first_part == first_full
    np.testing.assert_array_equal(part[first_part].lo, full[first_full].lo)
    np.testing.assert_array_equal(part[first_part].hi, full[first_full].hi)
    for p, f in zip(part, full):
        assert not p.certified or f.certified  # a ranked proof proves nothing new
        assert p.certified or p.reason == NOT_NEEDED or p.reason == f.reason
    with pytest.raises(ValueError, match="rank must be 12 integers, one per box, got shape"):
        cert.certify(band, lo, hi, rank=np.arange(3))
    skipped = sum(p.reason == NOT_NEEDED for p in part)
    refused = sum(not p.certified and p.reason != NOT_NEEDED for p in part)
    assert sum(cert.reasons.values()) - sum(before.values()) == refused
    print(f"\n{name}: {skipped} of {len(lo)} boxes left unproved by the ranked proof")


@pytest.mark.parametrize("name", list(SYSTEMS))
def test_a_return_that_cannot_arrive_in_time_is_refused_early(name):
    """Returns of at most 3 s from boxes across the safe box: a tube whose approach to
    the invariant box, extrapolated from its last 2 s, cannot arrive by then is refused
    with the stall reason; every box the full proof (the check off) certifies is still
    certified."""
    cert, band, lo, hi = _many_boxes(name, 40, 5, t_max=3.0)
    with_check = cert.certify(band, lo, hi)
    cert.STALL_WINDOW = 10_000
    without = cert.certify(band, lo, hi)
    ok_with = np.array([c.certified for c in with_check])
    ok_without = np.array([c.certified for c in without])
    assert np.array_equal(ok_with, ok_without)
    stalled = [c for c in with_check if "stalls outside" in c.reason]
    late = [c for c in without if "did not reach the invariant box within 3 s" in c.reason]
    print(f"\n{name}: {ok_with.sum()} of {len(lo)} certified; {len(stalled)} refused as "
          f"stalled, {len(late)} without the check after the full 3 s")
    assert stalled and len(stalled) <= len(late)
    from safemm.reasons import hint, kind

    assert "t_max" in hint(stalled[0].reason)
    assert kind(stalled[0].reason) == ("the return did not reach the invariant box: its tube "
                                       "stalls outside it (extrapolated, not within # s)")


@pytest.mark.parametrize("name", list(SYSTEMS))
def test_the_laws_input_bounds_hold_and_match_interval_arithmetic(name):
    """``AutoLaw.input_bounds`` (the sample-and-hold term's range and slope of the law,
    without interval arithmetic) against the law's interval evaluation over boxes that
    reach into the saturation, and the range against the law at random points."""
    cert, _, lo, hi = _many_boxes(name, 20, 7)
    law = cert.safety
    # and small boxes far out along random directions, where the law saturates
    rng = np.random.default_rng(1)
    width = hi[0] - lo[0]
    far = law.equilibrium + rng.choice([-1.0, 1.0], (20, len(width))) * rng.uniform(
        2.0, 40.0, (20, 1)) * width
    lo, hi = np.vstack([lo, far - 0.02 * width]), np.vstack([hi, far + 0.02 * width])
    ulo, uhi, jua = law.input_bounds(lo, hi)
    u = law.law(variables(lo, hi), DUAL_OPS)
    np.testing.assert_allclose(ulo, np.stack([ui.lo for ui in u], 1), rtol=0, atol=1e-12)
    np.testing.assert_allclose(uhi, np.stack([ui.hi for ui in u], 1), rtol=0, atol=1e-12)
    slope = np.stack([np.maximum(np.abs(ui.glo), np.abs(ui.ghi)) for ui in u], axis=1)
    assert np.all(jua >= slope - 1e-12)
    np.testing.assert_allclose(jua, slope, rtol=1e-9, atol=1e-12)
    assert np.any(slope < 0.99 * np.abs(law.K)[None]), "no box reached the saturation"
    for i in range(len(lo)):
        pts = rng.uniform(lo[i], hi[i], (100, len(lo[i])))
        up = np.array([law(p) for p in pts])
        assert np.all(up >= ulo[i] - 1e-12) and np.all(up <= uhi[i] + 1e-12)


@pytest.mark.parametrize("name", list(SYSTEMS))
def test_one_evaluation_of_the_law_gives_the_two_evaluations_results(name, monkeypatch):
    """The certifier's linearisation with the law evaluated once (``open_loop``) equals,
    to the bit, the one with the input check and the closed loop evaluated apart."""
    cert, band, lo, hi = _many_boxes(name, 16, 11)
    z_lo = (lo - cert.x_e) @ cert.T.T
    z_hi = (hi - cert.x_e) @ cert.T.T
    zlo, zhi = np.minimum(z_lo, z_hi), np.maximum(z_lo, z_hi)
    assert cert._jac_z_open(zlo, zhi, *band.box_bounds(lo[:, :1], hi[:, :1])) is not None
    once = cert._linearised(band, zlo, zhi)
    monkeypatch.setattr(ReturnCertifier, "_jac_z_open", lambda self, *a: None)
    apart = cert._linearised(band, zlo, zhi)
    for a, b in zip(once, apart):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("name", list(SYSTEMS))
def test_a_boxs_adaptive_tube_does_not_depend_on_the_others_in_the_batch(name):
    """Each box's sub-steps adapt on their own (``ReturnCertifier.TAU_GROWTH``): the
    certificates of boxes proved together are those of the boxes proved one at a time
    (the same sub-steps; the boxes up to the rounding of batched products, 1e-16), and
    some sub-step of a certified tube is longer than ``tau``."""
    cert, band, lo, hi = _many_boxes(name, 6, 13, t_max=10.0)
    together = cert.certify(band, lo, hi)
    assert any(c.certified for c in together), [c.reason for c in together]
    longer = False
    for i, c in enumerate(together):
        alone = cert.certify(band, lo[i:i + 1], hi[i:i + 1])[0]
        assert alone.certified == c.certified and alone.reason == c.reason
        if c.certified:
            np.testing.assert_array_equal(alone.t, c.t)
            np.testing.assert_allclose(alone.lo, c.lo, rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(alone.hi, c.hi, rtol=1e-12, atol=1e-12)
            longer |= bool(np.any(np.diff(c.t) > cert.tau * (1 + 1e-9)))
    assert longer, "no sub-step grew: the schedule is not exercised"
