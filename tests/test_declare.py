"""Declared systems (safemm.declare): the built-ins re-declared with casadi, random
expression graphs against brute-force sampling, clear errors, and Monte Carlo tubes of a
declared system whose vector field depends on its own state."""

import casadi as ca
import numpy as np
import pytest

from safemm import Box
from safemm.declare import DeclaredSystem, DomainError, declare, declare_car, declare_quadrotor
from safemm.reach import reach_tube
from safemm.systems import KinematicBicycle, PlanarQuadrotor
from tests._mc import TOL, SineBand, simulate, start_points, tube_violation

CAR = KinematicBicycle()
QUAD = PlanarQuadrotor()


def drag_boat():
    """A boat with quadratic drag in a current across the river that depends on the
    distance to the bank: ``f_v`` depends on ``v`` and ``f_y`` on ``y`` through the
    current (not diagonal-free in the sense of eq. (10))."""
    return declare(
        "drag_boat",
        states={"x": "m", "y": "m", "v": "m/s", "psi": "rad"},
        inputs={"thrust": "m/s^2", "turn": "rad/s"},
        unknowns={"current": ("m/s", ("y",))},
        input_box=([-1.0, -0.5], [2.0, 0.5]),
        f=lambda x, u, w: [x[2] * ca.cos(x[3]), x[2] * ca.sin(x[3]) + w[0],
                           u[0] - 0.4 * x[2] * ca.fabs(x[2]), u[1]],
    )


def random_boxes(rng, count, n, scale=2.0):
    c = rng.uniform(-scale, scale, size=(count, n))
    r = 10.0 ** rng.uniform(-6, 0.3, size=(count, n))
    return c - r, c + r


def samples_in(rng, lo, hi, k):
    """``k`` random points per box plus its two extreme corners, shape (count, k + 2, n)."""
    t = rng.uniform(size=(lo.shape[0], k, lo.shape[1]))
    pts = lo[:, None] + t * (hi - lo)[:, None]
    return np.concatenate([lo[:, None], pts, hi[:, None]], axis=1)


def casadi_eval(system, x, u, w):
    """The graph evaluated by casadi itself (an oracle independent of the tape)."""
    n_pts = x.shape[0]
    fm = system.function.map(n_pts)
    return np.asarray(fm(x.T, u.T, w.T)).T


def brute_force_violation(system, rng, n_boxes, k, mode):
    """Worst excess of sampled ``f`` values over the inclusion (<= 0: contained), and
    the median ratio of the sampled hull's width to the inclusion's."""
    xl, xh = random_boxes(rng, n_boxes, system.n)
    wl, wh = random_boxes(rng, n_boxes, system.p, 1.0)
    ub = system.input_box
    u = rng.uniform(ub.lo, ub.hi, size=(n_boxes, system.m))
    if mode == "natural":
        lo, hi = system.natural_inclusion(xl, xh, u, wl, wh)
    elif mode == "centred":
        lo, hi = system.centred_inclusion(xl, xh, u, wl, wh)
    else:
        lo, hi = system.inclusion(xl, xh, u, wl, wh)
    xs = samples_in(rng, xl, xh, k)
    ws = samples_in(rng, wl, wh, k)
    us = np.repeat(u[:, None], k + 2, axis=1)
    vals = casadi_eval(system, xs.reshape(-1, system.n), us.reshape(-1, system.m),
                       ws.reshape(-1, system.p)).reshape(n_boxes, k + 2, system.n)
    worst = max(np.max(lo[:, None] - vals), np.max(vals - hi[:, None]))
    width = hi - lo
    hull = vals.max(axis=1) - vals.min(axis=1)
    ok = width > 0
    return worst, float(np.median(hull[ok] / width[ok]))


# ---------------------------------------------------------------------------------------
# The built-ins re-declared
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("make,hand", [(declare_car, CAR), (declare_quadrotor, QUAD)])
def test_builtins_redeclared_match_hand_derived(make, hand):
    system = make()
    assert isinstance(system, DeclaredSystem)
    for key in ("name", "state_names", "state_units", "input_names", "input_units",
                "disturbance_names", "gp_inputs", "input_box", "n", "m", "p"):
        assert getattr(system, key) == getattr(hand, key), key
    assert not any(system.self_dependent)
    assert all(system.single_use)
    rng = np.random.default_rng(1)
    n_box = 4000
    lo, hi = random_boxes(rng, n_box, hand.n, 3.0)
    wl, wh = random_boxes(rng, n_box, hand.p, 0.5)
    u = rng.uniform(hand.input_box.lo, hand.input_box.hi, size=(n_box, hand.m))
    x = rng.uniform(lo, hi)
    np.testing.assert_allclose(system.f(x, u, wl), hand.f(x, u, wl), rtol=1e-13, atol=1e-12)
    np.testing.assert_allclose(system.f(x[0], u[0], wl[0]), hand.f(x[0], u[0], wl[0]),
                               rtol=1e-13, atol=1e-12)
    h_lo, h_hi = hand.d(lo, u, wl, hi, wh), hand.d(hi, u, wh, lo, wl)
    d_lo, d_hi = system.d(lo, u, wl, hi, wh), system.d(hi, u, wh, lo, wl)
    # sound relative to the hand-derived (exact-range) decomposition, and as tight up to
    # the outward rounding
    assert np.all(d_lo <= h_lo) and np.all(d_hi >= h_hi)
    excess = (d_hi - d_lo) - (h_hi - h_lo)
    assert np.all(excess <= 1e-12 * (1.0 + np.abs(h_lo) + np.abs(h_hi)))
    worst, _ = brute_force_violation(system, rng, 10_000, 6, "auto")
    assert worst <= 0.0


@pytest.mark.parametrize("make,hand", [(declare_car, CAR), (declare_quadrotor, QUAD)])
def test_builtin_tubes_match_hand_derived(make, hand):
    system = make()
    band = SineBand([0.15] * hand.p, [0.0] * hand.p, 0.05, hand.gp_inputs)
    box0 = Box(np.full(hand.n, -0.05), np.full(hand.n, 0.05))
    rng = np.random.default_rng(4)
    ub = hand.input_box
    seqs = ub.center + 0.3 * (rng.uniform(ub.lo, ub.hi, size=(8, 3, hand.m)) - ub.center)
    a = reach_tube(hand, band, box0, seqs, 0.05, 5, backend="numpy")
    b = reach_tube(system, band, box0, seqs, 0.05, 5)
    assert a.certified.all() and b.certified.all()
    assert np.all(b.lo <= a.lo) and np.all(b.hi >= a.hi)
    np.testing.assert_allclose(b.hi - b.lo, a.hi - a.lo, rtol=1e-9, atol=1e-12)


# ---------------------------------------------------------------------------------------
# Random expression graphs
# ---------------------------------------------------------------------------------------

_UNARY = [
    ca.sin, ca.cos, ca.atan, ca.tanh, ca.erf, ca.asinh, ca.fabs,
    lambda a: ca.exp(ca.tanh(a)),
    lambda a: ca.log(1 + a**2),
    lambda a: ca.sqrt(a**2 + 0.1),
    lambda a: ca.sqrt(ca.fabs(a)),
    lambda a: a**2,
    lambda a: a**3,
    lambda a: (1 + a**2) ** -2,
    lambda a: ca.fabs(a) ** 1.5,
    lambda a: ca.tan(0.9 * ca.atan(a)),
    lambda a: ca.asin(0.99 * ca.tanh(a)),
    lambda a: ca.acos(0.99 * ca.tanh(a)),
    lambda a: ca.atanh(0.9 * ca.tanh(a)),
    lambda a: ca.acosh(1 + a**2),
    lambda a: ca.sinh(2 * ca.tanh(a)),
    lambda a: ca.cosh(2 * ca.tanh(a)),
    lambda a: ca.expm1(ca.tanh(a)),
    lambda a: ca.log1p(a**2),
    lambda a: 1 / (0.5 + a**2),
    lambda a: -a,
]
_BINARY = [
    lambda a, b: a + b,
    lambda a, b: a - b,
    lambda a, b: a * b,
    lambda a, b: a / (1 + b**2),
    lambda a, b: a / (2 + ca.sin(b)),
    ca.fmin,
    ca.fmax,
    lambda a, b: ca.if_else(a < b, a * b, ca.sin(a)),
    lambda a, b: ca.if_else(a <= b, a, b),
    lambda a, b: ca.exp(ca.tanh(a)) ** ca.tanh(b),
    lambda a, b: ca.sign(a) * b,
    lambda a, b: ca.if_else(ca.logic_and(a > 0, b > 0), a, -b),
]


def random_expr(rng, leaves, depth):
    if depth == 0 or rng.random() < 0.15:
        if rng.random() < 0.2:
            return float(rng.uniform(-2, 2))
        return leaves[rng.integers(len(leaves))]
    if rng.random() < 0.5:
        return _UNARY[rng.integers(len(_UNARY))](random_expr(rng, leaves, depth - 1))
    op = _BINARY[rng.integers(len(_BINARY))]
    return op(random_expr(rng, leaves, depth - 1), random_expr(rng, leaves, depth - 1))


def random_system(seed):
    rng = np.random.default_rng(seed)

    def f(x, u, w):
        leaves = [x[0], x[1], x[2], u[0], w[0]]
        return [random_expr(rng, leaves, 4) for _ in range(3)]

    return declare(
        f"random{seed}",
        states={"a": "1", "b": "1", "c": "1"},
        inputs={"u": "1"},
        unknowns={"g": ("1", ("a",))},
        input_box=([-1.0], [1.0]),
        f=f,
    )


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("mode", ["natural", "centred", "auto"])
def test_random_graphs_contain_brute_force_samples(seed, mode):
    system = random_system(seed)
    rng = np.random.default_rng(100 + seed)
    worst, ratio = brute_force_violation(system, rng, 10_000, 6, mode)
    print(f"\nrandom{seed} {mode}: worst excess {worst:.3g}, median sampled/inclusion "
          f"width {ratio:.3f}, ops {len(system._tape)}")
    assert worst <= 0.0


def test_random_graphs_use_many_operations():
    """The six graphs exercise most of the supported operations (so the test above is
    not passing on a trivial subset)."""
    used = set()
    for seed in range(6):
        used |= {ins.op for ins in random_system(seed)._tape}
    names = {n for n in dir(ca) if n.startswith("OP_") and getattr(ca, n) in used}
    assert len(names) >= 25, sorted(names)


def test_tape_point_evaluation_matches_casadi():
    system = random_system(3)
    rng = np.random.default_rng(0)
    x = rng.uniform(-2, 2, size=(500, 3))
    u = rng.uniform(-1, 1, size=(500, 1))
    w = rng.uniform(-1, 1, size=(500, 1))
    np.testing.assert_allclose(system.f(x, u, w), casadi_eval(system, x, u, w),
                               rtol=1e-12, atol=1e-12)


def test_centred_form_is_tighter_on_repeated_variables():
    """``x - x^2 / 4`` uses ``x`` twice: on narrow boxes the centred form beats the
    natural extension, and ``auto`` takes the intersection there."""
    s = declare("rep", states={"x": "1"}, inputs={}, unknowns={}, input_box=([], []),
                f=lambda x, u, w: [x[0] - x[0] ** 2 / 4])
    assert s.single_use == (False,)
    lo = np.array([[0.9], [1.9]])
    hi = lo + 0.02
    u, w = np.zeros((2, 0)), np.zeros((2, 0))
    n_lo, n_hi = s.natural_inclusion(lo, hi, u, w, w)
    c_lo, c_hi = s.centred_inclusion(lo, hi, u, w, w)
    a_lo, a_hi = s.inclusion(lo, hi, u, w, w)
    assert np.all(c_hi - c_lo < 0.6 * (n_hi - n_lo))
    np.testing.assert_array_equal(a_lo, np.maximum(n_lo, c_lo))
    np.testing.assert_array_equal(a_hi, np.minimum(n_hi, c_hi))
    xs = np.linspace(lo, hi, 1001)
    vals = xs - xs**2 / 4
    assert np.all(vals >= a_lo) and np.all(vals <= a_hi)


def test_sin_cos_ranges_over_arbitrary_intervals():
    s = declare("trig", states={"x": "rad"}, inputs={}, unknowns={}, input_box=([], []),
                f=lambda x, u, w: [ca.sin(x[0])])
    rng = np.random.default_rng(2)
    c = rng.uniform(-50, 50, size=(20000, 1))
    r = 10.0 ** rng.uniform(-8, 1, size=(20000, 1))
    e = np.zeros((20000, 0))
    lo, hi = s.natural_inclusion(c - r, c + r, e, e, e)
    xs = np.linspace(c - r, c + r, 801)
    vals = np.sin(xs)
    assert np.all(vals >= lo) and np.all(vals <= hi)
    # tight: within rounding of the sampled extremes (the grid holds the critical point
    # to within its spacing, where sin is flat to second order)
    gap = (hi - lo) - (vals.max(axis=0) - vals.min(axis=0))
    assert np.all(gap <= 2e-5 * (2 * r) ** 2 + 1e-14)
    assert np.all(lo >= -1.0) and np.all(hi <= 1.0)


# ---------------------------------------------------------------------------------------
# Errors
# ---------------------------------------------------------------------------------------

BASE = {"states": {"x": "m", "v": "m/s"}, "inputs": {"a": "m/s^2"},
        "unknowns": {"g": ("1", ("x",))}, "input_box": ([-1.0], [1.0])}


def test_unsupported_operation_is_named():
    with pytest.raises(ValueError, match=r"operation\(s\) \['floor'\].*supported: "):
        declare("bad", **BASE, f=lambda x, u, w: [x[1], ca.floor(x[0]) + u[0]])
    with pytest.raises(ValueError, match=r"\['atan2'\]"):
        declare("bad", **BASE, f=lambda x, u, w: [x[1], ca.atan2(x[0], x[1])])


def test_division_by_interval_holding_zero():
    s = declare("div", **BASE, f=lambda x, u, w: [x[1], u[0] / x[0] + w[0]])
    lo, hi = np.array([[0.5, 0.0]]), np.array([[1.0, 1.0]])
    u, w = np.array([[1.0]]), np.array([[0.0]])
    f_lo, f_hi = s.natural_inclusion(lo, hi, u, w, w)
    assert f_lo[0, 1] <= 1.0 and f_hi[0, 1] >= 2.0
    with pytest.raises(DomainError, match=r"division by an interval holding 0 in '\(a/x\)'.*"
                                          r"\[-0.5, 1\] at box 0"):
        s.natural_inclusion(np.array([[-0.5, 0.0]]), hi, u, w, w)
    with pytest.raises(DomainError, match="division by an interval holding 0"):
        s.centred_inclusion(np.array([[-0.5, 0.0]]), hi, u, w, w)


@pytest.mark.parametrize("expr,message", [
    (lambda x: ca.sqrt(x[0]), "sqrt of an interval reaching below 0"),
    (lambda x: ca.log(x[0]), "log of an interval reaching 0"),
    (lambda x: ca.tan(x[0] + 1.0), r"tan of an interval crossing a pole"),
    (lambda x: x[0] ** -3, r"division by an interval holding 0 in '\(1./\(x\*sq\(x\)\)\)'"),
    (lambda x: x[0] ** -2.5, r"x\*\*-2.5 of an interval reaching 0"),
    (lambda x: x[0] ** 1.5 * x[1], r"x\*\*1.5 of an interval reaching below 0"),
    (lambda x: ca.asin(2 * x[0]), r"asin outside \[-1, 1\]"),
])
def test_domain_errors(expr, message):
    s = declare("dom", **BASE, f=lambda x, u, w: [x[1], expr(x)])
    lo, hi = np.array([[-0.1, 1.0]]), np.array([[0.8, 2.0]])
    z = np.zeros((1, 1))
    with pytest.raises(DomainError, match=message):
        s.natural_inclusion(lo, hi, z, z, z)


def test_declaration_errors():
    f = lambda x, u, w: [x[1], u[0] + w[0]]  # noqa: E731
    with pytest.raises(ValueError, match=r"unknown function 'g' is fed by 'y', which is not a state"):
        declare("bad", **{**BASE, "unknowns": {"g": ("1", ("y",))}}, f=f)
    with pytest.raises(ValueError, match=r"states must be a sequence of names.*\('x',\)"):
        declare("bad", **{**BASE, "unknowns": {"g": ("1", "x")}}, f=f)
    with pytest.raises(ValueError, match=r"f returns 3 components .* n = 2 states"):
        declare("bad", **BASE, f=lambda x, u, w: [x[1], u[0], w[0]])
    with pytest.raises(ValueError, match=r"component 1 has shape \(2, 1\)"):
        declare("bad", **BASE, f=lambda x, u, w: [x[1], x])
    with pytest.raises(ValueError, match=r"input_box has 2 components, the inputs \['a'\] are 1"):
        declare("bad", **{**BASE, "input_box": ([-1.0, 0.0], [1.0, 1.0])}, f=f)
    with pytest.raises(ValueError, match=r"constant nan"):
        declare("bad", **BASE, f=lambda x, u, w: [x[1], u[0] * float("nan")])
    with pytest.raises(ValueError, match="symbols other than x, u and w"):
        y = ca.SX.sym("y")
        declare("bad", **BASE, f=lambda x, u, w: [x[1], y])
    with pytest.raises(ValueError, match=r"write f with casadi operations.*ca.if_else"):
        declare("bad", **BASE, f=lambda x, u, w: [x[1], u[0] if x[0] > 0 else -u[0]])
    with pytest.raises(ValueError, match="duplicate state names"):
        DeclaredSystem("bad", ("x", "x"), ("m", "m"), ("a",), ("1",), ("g",), ("1",),
                       (("x",),), Box([-1.0], [1.0]), f)
    with pytest.raises(ValueError, match="inclusion_mode must be one of"):
        declare("bad", **BASE, f=f, inclusion="tight")


def test_nan_in_box_and_unordered_corners():
    s = declare("ok", **BASE, f=lambda x, u, w: [x[1], u[0] + w[0]])
    z = np.zeros((1, 1))
    with pytest.raises(ValueError, match="NaN in the x box, component 0"):
        s.natural_inclusion(np.array([[np.nan, 0.0]]), np.array([[1.0, 1.0]]), z, z, z)
    with pytest.raises(ValueError, match="inverted x box, component 1"):
        s.natural_inclusion(np.array([[0.0, 2.0]]), np.array([[1.0, 1.0]]), z, z, z)
    with pytest.raises(ValueError, match="d needs ordered arguments"):
        s.d(np.array([0.0, 2.0]), np.zeros(1), np.zeros(1), np.array([1.0, 1.0]), np.ones(1))


def test_d_on_points_is_f():
    s = drag_boat()
    rng = np.random.default_rng(0)
    x = rng.uniform(-2, 2, size=(50, 4))
    u = rng.uniform(s.input_box.lo, s.input_box.hi, size=(50, 2))
    w = rng.uniform(-1, 1, size=(50, 1))
    np.testing.assert_allclose(s.d(x, u, w, x, w), s.f(x, u, w), rtol=1e-14, atol=1e-15)


# ---------------------------------------------------------------------------------------
# Monte Carlo tubes of a declared, self-dependent system
# ---------------------------------------------------------------------------------------


def _laws(band, system, T, rng):
    """Disturbances inside the band: both extremes, random bang-bang, smooth random."""
    gi = list(system.gp_inputs)
    laws = [(lambda t, x, s=s: band.centre(x[gi]) + s * band.delta, ()) for s in (-1.0, 1.0)]
    switches = np.sort(rng.uniform(0, T, size=6))
    signs = rng.choice([-1.0, 1.0], size=(7, band.amp.size))
    laws.append((lambda t, x: band.centre(x[gi]) + signs[np.searchsorted(switches, t)]
                 * band.delta, tuple(switches)))
    freq = rng.uniform(2, 12, size=band.amp.size)
    laws.append((lambda t, x: band.centre(x[gi]) + band.delta * np.sin(freq * t), ()))
    return laws


@pytest.mark.slow  # the numpy path; the generated path's oracle is in test_codegen.py
def test_declared_boat_tubes_contain_monte_carlo_trajectories():
    system = drag_boat()
    assert system.self_dependent == (False, True, True, False)
    band = SineBand([0.4], [0.2], 0.1, system.gp_inputs)
    box0 = Box([-0.05, -0.05, 0.9, -0.03], [0.05, 0.05, 1.1, 0.03])
    h, S, D = 0.25, 6, 4
    rng = np.random.default_rng(9)
    ub = system.input_box
    seqs = rng.uniform(ub.lo, ub.hi, size=(3, D, system.m))
    seqs[2] = np.where(np.arange(D)[:, None] % 2 == 0, ub.hi, ub.lo)  # bang-bang inputs
    tube = reach_tube(system, band, box0, seqs, h, S)
    assert tube.certified.all()
    worst, checked = -np.inf, 0
    for i, seq in enumerate(seqs):
        laws = _laws(band, system, D * h, rng)
        for x0 in start_points(box0, 6, rng):
            wfun, sw = laws[checked % len(laws)]
            ts, xs = simulate(system, x0, seq, h, wfun, sw)
            worst = max(worst, tube_violation(tube, ts, xs, i))
            checked += 1
    # worst case against the bound over the current box (bang-bang at its extremes)
    gi = list(system.gp_inputs)
    sw = np.sort(rng.uniform(0, D * h, size=10))
    pick = rng.integers(0, 2, size=11)

    def w_box(t, x):
        lo, hi = band.box_bounds(x[gi], x[gi])
        return np.where(pick[np.searchsorted(sw, t)], hi, lo)

    for x0 in start_points(box0, 4, rng):
        ts, xs = simulate(system, x0, seqs[2], h, w_box, tuple(sw))
        worst = max(worst, tube_violation(tube, ts, xs, 2))
        checked += 1
    width = tube.hi[:, -1] - tube.lo[:, -1]
    print(f"\ndrag boat: {checked} trajectories, worst violation {worst:.3g}, final widths "
          f"{np.round(width.max(axis=0), 3).tolist()}")
    assert worst <= TOL


# ---------------------------------------------------------------------------------------
# Plants and user files
# ---------------------------------------------------------------------------------------


def test_ode_plant_of_declared_car_matches_builtin():
    from safemm.plants import make_plant

    steps = [np.array([3.0, 0.2]), np.array([-2.0, -0.1]), np.array([0.0, 0.3])]
    runs = []
    for system in (KinematicBicycle(CAR.params), declare_car(CAR.params)):
        plant = make_plant("ode", "car", h=0.1, system=system)
        plant.reset([0.0, 0.0, 0.1, 2.0])
        runs.append([plant.step(u) for u in steps])
    for a, b in zip(*runs):
        np.testing.assert_allclose(b.path, a.path, rtol=1e-9, atol=1e-10)
        assert (a.w_obs is None) == (b.w_obs is None)
        if a.w_obs is not None:
            np.testing.assert_allclose(b.w_obs, a.w_obs, rtol=1e-8, atol=1e-10)
    assert runs[1][2].w_obs is None  # a = 0: the ice is not observable


def test_unknown_from_derivative_needs_affine_w():
    s = declare("sq", **BASE, f=lambda x, u, w: [x[1], u[0] * w[0] ** 2])
    assert not s.affine_in_w
    with pytest.raises(ValueError, match="not affine in the unknown functions"):
        s.unknown_from_derivative(np.zeros(2), np.ones(1), np.zeros(2))
    boat = drag_boat()
    assert boat.affine_in_w
    x, u, w = np.array([0.0, 1.0, 1.2, 0.3]), np.array([0.5, 0.1]), np.array([0.37])
    np.testing.assert_allclose(boat.unknown_from_derivative(x, u, boat.f(x, u, w)), w)


USER_FILE = '''
import casadi as ca
from safemm.declare import declare

def make():
    return declare(
        "unicycle",
        states={"px": "m", "py": "m", "psi": "rad"},
        inputs={"v": "m/s", "r": "rad/s"},
        unknowns={"drift": ("m/s", ("py",))},
        input_box=([0.0, -1.0], [1.0, 1.0]),
        f=lambda x, u, w: [u[0] * ca.cos(x[2]), u[0] * ca.sin(x[2]) + w[0], u[1]],
    )

unicycle = make()
'''


def test_user_system_from_a_file_runs_on_the_ode_plant(tmp_path):
    from safemm.declare import load_system
    from safemm.plants import make_plant

    path = tmp_path / "my_system.py"
    path.write_text(USER_FILE)
    for attr in ("unicycle", "make"):
        system = load_system(f"{path}:{attr}")
        assert system.name == "unicycle" and system.gp_inputs == (1,)
    plant = make_plant("ode", system.name, h=0.2, system=system,
                       truth=lambda z: 0.1 * np.sin(np.asarray(z)[..., :1]))
    plant.reset([0.0, 0.5, 0.0])
    out = plant.step(np.array([1.0, 0.0]))
    assert out.x[0] == pytest.approx(0.2, rel=1e-9)
    np.testing.assert_allclose(out.w_obs, 0.1 * np.sin(out.x[1:2]), rtol=1e-9)
    band = SineBand([0.1], [0.0], 0.0, system.gp_inputs)
    tube = reach_tube(system, band, Box.point([0.0, 0.5, 0.0]), np.array([[1.0, 0.0]]), 0.2, 4)
    assert tube.certified.all()
    assert np.all(tube.lo[0, -1] - TOL <= out.x) and np.all(out.x <= tube.hi[0, -1] + TOL)
    with pytest.raises(ValueError, match="has no attribute 'boat'"):
        load_system(f"{path}:boat")
    with pytest.raises(ValueError, match="no file"):
        load_system(f"{tmp_path / 'missing.py'}:unicycle")
    with pytest.raises(ValueError, match="is a int, not a system"):
        load_system(f"{_int_file(tmp_path)}:answer")
    assert load_system("safemm.declare:declare_car").name == "car"
    with pytest.raises(ValueError, match="cannot import 'safemm.nothing'"):
        load_system("safemm.nothing:car")
    with pytest.raises(ValueError, match="module:attribute"):
        load_system("unicycle")
    with pytest.raises(ValueError, match="truth"):
        make_plant("ode", system.name, h=0.2, system=system)


def _int_file(tmp_path):
    p = tmp_path / "not_a_system.py"
    p.write_text("answer = 42\n")
    return p


def test_field_matches_the_builtin_quadrotor_on_duals():
    """``field`` on :class:`~safemm.interval.Dual` (what the certifier evaluates) equals
    the built-in's hand-written ``field``."""
    from safemm.interval import DUAL_OPS, NUMPY_OPS, variables

    declared = declare_quadrotor(QUAD.params)
    rng = np.random.default_rng(3)
    lo = rng.uniform(-1, 1, size=(50, 10))
    hi = lo + rng.uniform(0, 0.2, size=(50, 10))
    var = variables(lo, hi)
    a = QUAD.field(var[:6], var[6:8], var[8:], DUAL_OPS)
    b = declared.field(var[:6], var[6:8], var[8:], DUAL_OPS)
    for fa, fb in zip(a, b):
        np.testing.assert_allclose(fb.lo, fa.lo, rtol=1e-14, atol=1e-14)
        np.testing.assert_allclose(fb.ghi, fa.ghi, rtol=1e-14, atol=1e-14)
    x = rng.uniform(-1, 1, size=(6, 20))
    np.testing.assert_allclose(np.array(declared.field(x, x[:2], x[:2], NUMPY_OPS)),
                               np.array(QUAD.field(x, x[:2], x[:2], NUMPY_OPS)), rtol=1e-14)
    # atan is supported now (issue 21): the car's field through ops equals its f
    car = declare_car()
    xc = rng.uniform(-0.3, 0.3, size=(7, 20))
    got = np.array(car.field(xc[:4], xc[4:6], xc[6:], NUMPY_OPS))
    np.testing.assert_allclose(got.T, car.f(xc[:4].T, xc[4:6].T, xc[6:].T), rtol=1e-12)
