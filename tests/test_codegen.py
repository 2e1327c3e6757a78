"""Kernels generated from a declared system's graph (safemm.codegen) against the numpy
path of the same system, their soundness, and their disk cache.

What is compared, and why (module docstring of safemm.codegen): the generated embedding
runs the numpy evaluator's operations one for one, so wherever the C library that numba
calls and numpy agree (IEEE ``+ - * /``, ``sqrt``, ``fabs``, ``fmin``, ``fmax``,
comparisons always; ``sin`` and ``cos`` on this machine, checked by ``_LIBM_AGREES``) the
boxes are the numpy path's bit for bit: the declared car, quadrotor and a drag boat, and
a random graph of those operations. Other library functions (``tan``, ``exp``, ``tanh``,
...) differ between the two libraries by 1-3 ulps on some arguments, so a random graph
that uses them gets boxes within a few ulps of numpy's, not inside them; both are sound
(the ``LIBM_ULPS`` widening exceeds either library's error), which Monte Carlo samples
check here for the generated ones.
"""

import json
import math
import os
import subprocess
import sys

import casadi as ca
import numpy as np
import pytest
from numba import njit

from safemm import Box, _kernels, codegen
from safemm.declare import DomainError, declare, declare_car, declare_quadrotor
from safemm.reach import reach_tube
from safemm.systems import CarParams
from safemm.tables import TabulatedBound
from tests._mc import TOL, SineBand, simulate, start_points, tube_violation
from tests.test_declare import casadi_eval, random_boxes, random_expr, samples_in


@njit
def _nb_sin_cos(x):
    out = np.empty((2, x.size))
    for i in range(x.size):
        out[0, i] = math.sin(x[i])
        out[1, i] = math.cos(x[i])
    return out


def _libm_agrees():
    x = np.random.default_rng(0).uniform(-10, 10, 20_000)
    got = _nb_sin_cos(x)
    return bool(np.array_equal(got[0], np.sin(x)) and np.array_equal(got[1], np.cos(x)))


_LIBM_AGREES = _libm_agrees()


def drag_boat_natural():
    """The drag boat of tests/test_declare.py with the natural inclusion (its ``f_v``
    reads ``v`` twice, so "auto" would add the centred form, which is not generated)."""
    return declare(
        "drag_boat_natural",
        states={"x": "m", "y": "m", "v": "m/s", "psi": "rad"},
        inputs={"thrust": "m/s^2", "turn": "rad/s"},
        unknowns={"current": ("m/s", ("y",))},
        input_box=([-1.0, -0.5], [2.0, 0.5]),
        f=lambda x, u, w: [x[2] * ca.cos(x[3]), x[2] * ca.sin(x[3]) + w[0],
                           u[0] - 0.4 * x[2] * ca.fabs(x[2]), u[1]],
        inclusion="natural",
    )


def ieee_system():
    """IEEE-exact operations (and sin, cos) only: a rational field with fmin, fmax,
    fabs, sqrt and a switch; ``f_b`` divides by the state ``a``."""
    def f(x, u, w):
        a, b, c = x[0], x[1], x[2]
        return [ca.fmin(b * c, 1.0) + u[0] * ca.sqrt(1.0 + a * a) - 0.5 * a,
                (u[0] - b) / a + w[0],
                ca.if_else(b > 0, -c, ca.fmax(ca.fabs(c), 0.1)) + ca.cos(b) * w[0] ** 2]

    return declare(
        "ieee3", states={"a": "1", "b": "1", "c": "1"}, inputs={"u": "1"},
        unknowns={"g": ("1", ("a", "b"))}, input_box=([-1.0], [1.0]), f=f,
        inclusion="natural",
    )


def random_natural(seed):
    """A random expression graph of the supported operations (tests/test_declare.py),
    natural inclusion."""
    rng = np.random.default_rng(seed)

    def f(x, u, w):
        leaves = [x[0], x[1], x[2], u[0], w[0]]
        return [random_expr(rng, leaves, 4) for _ in range(3)]

    return declare(
        f"random_natural{seed}", states={"a": "1", "b": "1", "c": "1"}, inputs={"u": "1"},
        unknowns={"g": ("1", ("a",))}, input_box=([-1.0], [1.0]), f=f, inclusion="natural",
    )


def _tables(system, band, dom):
    q = len(system.gp_inputs)
    return TabulatedBound.from_bound(band, Box([-dom] * q, [dom] * q), 41)


def _assert_same(a, b):
    for k in ("lo", "hi", "enc_lo", "enc_hi", "certified"):
        assert np.array_equal(getattr(a, k), getattr(b, k)), k


# ---------------------------------------------------------------------------------------
# Same boxes as the numpy path
# ---------------------------------------------------------------------------------------


# the boat's and the IEEE system's slopes compile a module of their own (25 s and 45 s on
# a cold cache): kept for -m slow; the car's and the quadrotor's run by default
@pytest.mark.parametrize("make", [declare_car, declare_quadrotor,
                                  pytest.param(drag_boat_natural, marks=pytest.mark.slow),
                                  pytest.param(ieee_system, marks=pytest.mark.slow)])
def test_generated_slopes_are_the_numpy_inclusion(make):
    """Both corners on 10^4 random boxes (inputs across U, unknowns' boxes of every
    width) and on point boxes (the middle of the inclusion, as ``d`` returns)."""
    system = make()
    assert codegen.applies(system)
    rng = np.random.default_rng(5)
    n_box = 10_000
    lo, hi = random_boxes(rng, n_box, system.n, 3.0)
    if system.name == "ieee3":
        lo[:, 0], hi[:, 0] = np.abs(lo[:, 0]) + 0.1, np.abs(hi[:, 0]) + 0.1
        lo[:, 0], hi[:, 0] = np.minimum(lo[:, 0], hi[:, 0]), np.maximum(lo[:, 0], hi[:, 0])
    wl, wh = random_boxes(rng, n_box, system.p, 0.5)
    u = rng.uniform(system.input_box.lo, system.input_box.hi, size=(n_box, system.m))
    pts = slice(0, 200)
    hi[pts], wh[pts] = lo[pts], wl[pts]
    g_lo, g_hi = codegen.slopes(system, lo, hi, u, wl, wh)
    d_lo, d_hi = system.d(lo, u, wl, hi, wh), system.d(hi, u, wh, lo, wl)
    if _LIBM_AGREES:
        np.testing.assert_array_equal(g_lo, d_lo)
        np.testing.assert_array_equal(g_hi, d_hi)
    else:  # pragma: no cover - another C library
        np.testing.assert_allclose(g_lo, d_lo, rtol=1e-13)
        np.testing.assert_allclose(g_hi, d_hi, rtol=1e-13)


CASES = {
    "car": (declare_car, SineBand([0.15], [0.0], 0.05, (0, 1)), 4.0,
            Box([-1.55, -0.05, -0.02, 0.0], [-1.45, 0.05, 0.02, 1.0]), 0.05, 7),
    "quadrotor": (declare_quadrotor, SineBand([1.5, 2.0], [0.3, 1.1], 0.4, (2,)), 4.0,
                  Box([-3.05, -0.1, -0.3, -0.1, -0.02, -0.05],
                      [-2.95, 0.1, -0.2, 0.1, 0.02, 0.05]), 0.2, 8),
    "ieee3": (ieee_system, SineBand([0.3], [0.2], 0.05, (0, 1)), 4.0,
              Box([2.0, -0.1, -0.2], [2.1, 0.1, 0.2]), 0.1, 4),
}
# ieee3's and the car's slopes are checked by default (test_generated_slopes_are_the_numpy_
# inclusion); their tubes compile kernels of their own (33 s and 26 s cold), so they run
# with -m slow (the quadrotor's and the boat's tubes stay in the default suite)
TUBE_CASES = [pytest.param(n, marks=pytest.mark.slow) if n in ("ieee3", "car") else n
              for n in sorted(CASES)]


@pytest.mark.parametrize("name", TUBE_CASES)
def test_generated_tubes_are_the_numpy_tubes(name):
    """Tubes of the generated kernel and of the numpy path of the same declared system,
    bit for bit: a partial last block, a residual, a point start box and a box; and with
    sub-steps long enough that some sequences fail certification, the certified ones
    (numpy on those alone: its failed rows are evaluated on, on unset enclosures, which
    the table may reject) and the -inf / inf fill of the failed ones."""
    make, band, dom, box0, h, S = CASES[name]
    system = make()
    table = _tables(system, band, dom)
    rng = np.random.default_rng(2)
    ub = system.input_box
    seqs = rng.uniform(ub.lo, ub.hi, size=(2 * _kernels.BLOCK + 5, 3, system.m))
    if system.name == "quadrotor":
        seqs = np.clip(0.5 * seqs + np.array([10.0, 0.0]), ub.lo, ub.hi)

    def same(a, b):
        if _LIBM_AGREES:
            _assert_same(a, b)
        else:  # pragma: no cover - another C library
            np.testing.assert_allclose(a.hi - a.lo, b.hi - b.lo, rtol=1e-9)

    for start, res in ((box0, None), (Box.point(box0.center), 1e-3)):
        r = None if res is None else np.full(system.n, res)
        a = reach_tube(system, table, start, seqs, h, S, backend="numpy", residual=r)
        b = reach_tube(system, table, start, seqs, h, S, backend="compiled", residual=r)
        assert a.certified.all()
        same(a, b)
    tries = {"car": 3, "quadrotor": 3, "ieee3": 1}[name]
    b = reach_tube(system, table, box0, seqs, h, 1, backend="compiled", max_iter=tries)
    ok = b.certified
    assert ok.any() and not ok.all()
    a = reach_tube(system, table, box0, seqs[ok], h, 1, backend="numpy", max_iter=tries)
    same(a, b.select(ok))
    assert np.all(np.isneginf(b.lo[~ok][:, -1])) and np.all(np.isposinf(b.enc_hi[~ok][:, -1]))


@pytest.mark.slow  # a kernel of its own (30 s cold); the declared boat's oracle runs by default
def test_generated_tube_of_a_random_graph_is_within_ulps_and_sound():
    """A random graph with library functions on states: the generated tube's boxes are
    the numpy path's up to the libraries' ulps (most bit for bit), the same sequences
    certified; its slopes contain casadi's values of f on sampled points of 10^4 boxes."""
    system = random_natural(3)
    used = {codegen._OP_NAMES[ins.op] for ins in system.tape}
    assert used & {"OP_TANH", "OP_EXP", "OP_ATAN", "OP_TAN", "OP_ERF", "OP_ASINH", "OP_POW"}
    rng = np.random.default_rng(7)
    n_box = 10_000
    lo, hi = random_boxes(rng, n_box, system.n, 2.0)
    wl, wh = random_boxes(rng, n_box, system.p, 1.0)
    u = rng.uniform(system.input_box.lo, system.input_box.hi, size=(n_box, system.m))
    g_lo, g_hi = codegen.slopes(system, lo, hi, u, wl, wh)
    d_lo, d_hi = system.d(lo, u, wl, hi, wh), system.d(hi, u, wh, lo, wl)
    scale = np.maximum(np.abs(d_lo), np.abs(d_hi)) + 1e-300
    assert np.max(np.abs(g_lo - d_lo) / scale) < 1e-13
    assert np.max(np.abs(g_hi - d_hi) / scale) < 1e-13
    same = np.mean((g_lo == d_lo) & (g_hi == d_hi))
    xs = samples_in(rng, lo, hi, 6)
    ws = samples_in(rng, wl, wh, 6)
    us = np.repeat(u[:, None], 8, axis=1)
    vals = casadi_eval(system, xs.reshape(-1, 3), us.reshape(-1, 1),
                       ws.reshape(-1, 1)).reshape(n_box, 8, 3)
    worst = max(np.max(g_lo[:, None] - vals), np.max(vals - g_hi[:, None]))
    print(f"\nrandom_natural3: {same:.4f} of the boxes bit for bit; worst excess {worst:.3g}")
    assert worst <= 0.0
    band = SineBand([0.2], [0.0], 0.05, (0,))
    table = _tables(system, band, 4.0)
    box0 = Box([-0.05, 0.1, -0.1], [0.05, 0.2, 0.0])
    seqs = rng.uniform(-1.0, 1.0, size=(_kernels.BLOCK + 3, 3, 1))
    a = reach_tube(system, table, box0, seqs, 0.05, 4, backend="numpy")
    b = reach_tube(system, table, box0, seqs, 0.05, 4, backend="compiled")
    np.testing.assert_array_equal(a.certified, b.certified)
    ok = a.certified
    assert ok.any()
    for k in ("lo", "hi", "enc_lo", "enc_hi"):
        np.testing.assert_allclose(getattr(b, k)[ok], getattr(a, k)[ok], rtol=1e-12, atol=1e-13)


def test_generated_boat_tubes_contain_monte_carlo_trajectories():
    """A declared system whose f_v depends on v (the full-box inclusion), through the
    generated kernel: DOP853 trajectories with disturbances inside the band (extremes,
    bang-bang, smooth) and bang-bang inputs stay in every box and enclosure."""
    system = drag_boat_natural()
    band = SineBand([0.4], [0.2], 0.1, system.gp_inputs)
    table = _tables(system, band, 3.0)
    box0 = Box([-0.05, -0.05, 0.9, -0.03], [0.05, 0.05, 1.1, 0.03])
    h, S, D = 0.25, 6, 4
    rng = np.random.default_rng(9)
    ub = system.input_box
    seqs = rng.uniform(ub.lo, ub.hi, size=(3, D, system.m))
    seqs[2] = np.where(np.arange(D)[:, None] % 2 == 0, ub.hi, ub.lo)
    tube = reach_tube(system, table, box0, seqs, h, S, backend="compiled")
    assert tube.certified.all()
    gi = list(system.gp_inputs)
    worst, checked = -np.inf, 0
    switches = np.sort(rng.uniform(0, D * h, size=6))
    signs = rng.choice([-1.0, 1.0], size=7)
    laws = [(lambda t, x, s=s: band.centre(x[gi]) + s * band.delta, ()) for s in (-1.0, 1.0)]
    laws.append((lambda t, x: band.centre(x[gi]) + signs[np.searchsorted(switches, t)]
                 * band.delta, tuple(switches)))
    laws.append((lambda t, x: band.centre(x[gi]) + band.delta * np.sin(7.0 * t), ()))
    for i, seq in enumerate(seqs):
        for x0 in start_points(box0, 4, rng):
            wfun, sw = laws[checked % len(laws)]
            ts, xs = simulate(system, x0, seq, h, wfun, sw)
            worst = max(worst, tube_violation(tube, ts, xs, i))
            checked += 1
    print(f"\ngenerated drag boat: {checked} trajectories, worst violation {worst:.3g}")
    assert worst <= TOL


def test_domain_violation_gives_uncertified_sequences():
    """Where the numpy path raises (a divisor's interval holding 0), the generated kernel
    returns the sequence uncertified with [-inf, inf] boxes, never a finite box."""
    system = ieee_system()
    band = SineBand([0.3], [0.2], 0.05, (0, 1))
    table = _tables(system, band, 4.0)
    box0 = Box([-0.05, -0.1, -0.2], [0.05, 0.1, 0.2])  # a holds 0: f_b divides by it
    seqs = np.random.default_rng(0).uniform(-1, 1, size=(5, 2, 1))
    with pytest.raises(DomainError, match="division"):
        reach_tube(system, table, box0, seqs, 0.1, 4, backend="numpy")
    t = reach_tube(system, table, box0, seqs, 0.1, 4, backend="compiled")
    assert not t.certified.any()
    assert np.all(np.isneginf(t.lo[:, 1:])) and np.all(np.isposinf(t.enc_hi))


# ---------------------------------------------------------------------------------------
# Backend choice
# ---------------------------------------------------------------------------------------


def test_reach_uses_the_generated_kernel_for_declared_systems(monkeypatch):
    system = declare_quadrotor()
    band, box0 = CASES["quadrotor"][1], CASES["quadrotor"][3]
    table = _tables(system, band, 4.0)
    calls = []
    real = codegen.run

    def spy(*args, **kw):
        calls.append(args[0])
        return real(*args, **kw)

    monkeypatch.setattr(codegen, "run", spy)
    seqs = np.full((2, 2, 2), [10.0, 0.0])
    reach_tube(system, table, box0, seqs, 0.2, 4)
    assert calls == [system]
    reach_tube(system, band, box0, seqs, 0.2, 4)  # not a table: numpy
    reach_tube(system, table, box0, seqs, 0.2, 4, "rk4")
    assert calls == [system]
    centred = declare("c", states={"x": "1"}, inputs={"u": "1"}, unknowns={"g": ("1", ("x",))},
                      input_box=([-1.0], [1.0]),
                      f=lambda x, u, w: [x[0] * ca.sin(x[0]) + u[0] + w[0]])
    assert not codegen.applies(centred)  # auto: x used twice, the centred form is needed
    one = SineBand([0.1], [0.0], 0.05, (0,))
    tab1 = TabulatedBound.from_bound(one, Box([-4.0], [4.0]), 16)
    t = reach_tube(centred, tab1, Box([0.0], [0.1]), np.zeros((1, 2, 1)), 0.1, 2)
    assert t.certified.all() and calls == [system]
    with pytest.raises(ValueError, match="compiled backend"):
        reach_tube(centred, tab1, Box([0.0], [0.1]), np.zeros((1, 2, 1)), 0.1, 2,
                   backend="compiled")
    with pytest.raises(ValueError, match="no generated kernel"):
        codegen.kernel(centred)


# ---------------------------------------------------------------------------------------
# The cache
# ---------------------------------------------------------------------------------------


def test_graph_change_gives_a_new_cache_key():
    a, b = declare_car(), declare_car()
    assert a.graph_hash() == b.graph_hash() and codegen.cache_key(a) == codegen.cache_key(b)
    c = declare_car(CarParams(l_r=1.4))
    assert c.graph_hash() != a.graph_hash() and codegen.cache_key(c) != codegen.cache_key(a)
    assert declare_quadrotor().graph_hash() != a.graph_hash()
    # names and units are not part of the graph
    boat = drag_boat_natural()
    renamed = declare("other", states={"p": "ft", "q": "ft", "r": "1", "s": "1"},
                      inputs={"i": "1", "j": "1"}, unknowns={"k": ("1", ("q",))},
                      input_box=([-1.0, -0.5], [2.0, 0.5]), inclusion="natural",
                      f=lambda x, u, w: [x[2] * ca.cos(x[3]), x[2] * ca.sin(x[3]) + w[0],
                                         u[0] - 0.4 * x[2] * ca.fabs(x[2]), u[1]])
    assert renamed.graph_hash() == boat.graph_hash()
    changed = declare("other", states={"p": "ft", "q": "ft", "r": "1", "s": "1"},
                      inputs={"i": "1", "j": "1"}, unknowns={"k": ("1", ("q",))},
                      input_box=([-1.0, -0.5], [2.0, 0.5]), inclusion="natural",
                      f=lambda x, u, w: [x[2] * ca.cos(x[3]), x[2] * ca.sin(x[3]) + w[0],
                                         u[0] - 0.41 * x[2] * ca.fabs(x[2]), u[1]])
    assert changed.graph_hash() != boat.graph_hash()


def test_cache_is_written_once_and_reused(tmp_path, monkeypatch):
    monkeypatch.setenv("SAFEMM_CACHE", str(tmp_path))
    monkeypatch.setattr(codegen, "_BY_KEY", {})
    system = ieee_system()
    before = dict(codegen.STATS)
    k1 = codegen.kernel(system)
    assert k1.origin == "generated" and k1.path.parent == tmp_path / "kernels"
    assert codegen.STATS["generated"] == before["generated"] + 1
    assert k1.module.KEY == codegen.cache_key(system)
    meta = json.loads(k1.path.with_suffix(".json").read_text())
    assert meta["graph_hash"] == system.graph_hash() and meta["key"] == k1.key
    stamp = os.stat(k1.path).st_mtime_ns
    assert codegen.kernel(system) is k1  # memory
    # a new process (memory cleared): found on disk, not written again
    monkeypatch.setattr(codegen, "_BY_KEY", {})
    again = ieee_system()
    k2 = codegen.kernel(again)
    assert k2.origin == "disk" and k2.path == k1.path
    assert os.stat(k2.path).st_mtime_ns == stamp
    assert codegen.STATS["generated"] == before["generated"] + 1
    assert codegen.STATS["loaded"] == before["loaded"] + 1
    # a damaged file is regenerated
    k2.path.write_text("broken")
    monkeypatch.setattr(codegen, "_BY_KEY", {})
    k3 = codegen.kernel(ieee_system())
    assert k3.origin == "generated" and f"KEY = {k3.key!r}" in k3.path.read_text()


_CHILD = """
import json, sys
import numpy as np
from safemm import Box, codegen
from safemm.declare import declare_quadrotor
from safemm.reach import reach_tube
from safemm.tables import TabulatedBound
from tests._mc import SineBand
system = declare_quadrotor()
table = TabulatedBound.from_bound(SineBand([1.5, 2.0], [0.3, 1.1], 0.4, (2,)),
                                  Box([-4.0], [4.0]), 41)
t = reach_tube(system, table, Box.point(np.zeros(6)), np.full((3, 2, 2), [10.0, 0.0]), 0.2, 4)
k = codegen.kernel(system)
stats = k.module.rollout.stats
print(json.dumps({"origin": k.origin, "hits": sum(stats.cache_hits.values()),
                  "misses": sum(stats.cache_misses.values()), "cert": bool(t.certified.all()),
                  "stats": codegen.STATS}))
"""


def test_second_process_loads_the_compiled_code_from_the_cache():
    """After one process has compiled a generated kernel, another loads the module and
    numba's machine code from the cache: no generation, no compilation (numba's cache
    hit counter, no timing)."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    runs = []
    for _ in range(2):
        out = subprocess.run([sys.executable, "-c", _CHILD], capture_output=True, text=True,
                             cwd=root, timeout=900, env=dict(os.environ))
        assert out.returncode == 0, out.stderr
        runs.append(json.loads(out.stdout.strip().splitlines()[-1]))
    second = runs[1]
    assert second["origin"] == "disk" and second["stats"]["generated"] == 0
    assert second["hits"] >= 1 and second["misses"] == 0 and second["cert"]


def test_generated_source_is_plain_numba():
    src = codegen.source(declare_car(), "abc")
    compile(src, "<generated>", "exec")
    assert "KEY = 'abc'" in src and "for lane in range(BLOCK):" in src
    assert "make_block(_emb, _pre, NAUX, tag=\"k\" + KEY[:24])" in src
    # the car's input-only terms (beta, sin(beta)) are not in the lane loop
    emb = src[src.index("def _emb"):src.index("def _pre")]
    assert "math.tan" not in emb and "math.atan" not in emb


def test_every_block_compiles_under_a_name_of_its_own():
    """numba names a compiled function by its qualified name and a per-process counter.
    Every block is a closure of ``make_block``, so two blocks compiled in different
    processes could get one symbol, and a process loading both from the cache ran one
    system's embedding for the other (a 4-state rover gave boxes with two states at 0
    after a 2-state system's kernel was loaded). Each block, and the closures it calls,
    carries its tag in its name."""
    names = set()
    for blk in (_kernels._block_car, _kernels._block_quad, _kernels._block_car_scored,
                _kernels._block_quad_scored, codegen.kernel(ieee_system()).module._block):
        names.add(blk.py_func.__qualname__)
    assert len(names) == 5
    gen = codegen.kernel(ieee_system())
    assert gen.module._block.py_func.__qualname__.endswith("_k" + gen.key[:24])


_ONE = """
import json, sys
import numpy as np
from pathlib import Path
from safemm.loop import build_episode, _bound_for
from safemm.scenario import load_scenario
out = {}
for name in sys.argv[1:]:
    ep = build_episode(load_scenario(Path("tests/scenarios/auto") / f"{name}.toml"))
    ep.plant.close()
    U = ep.planner.input_box
    rng = np.random.default_rng(0)
    seq = U.lo + rng.uniform(size=(8, ep.planner.horizon, len(U.lo))) * (U.hi - U.lo)
    t = ep.planner.rollout(np.array(ep.info.x0, float), _bound_for(ep), seq)
    out[name] = [t.lo[:, -1].tolist(), t.hi[:, -1].tolist()]
print(json.dumps(out))
"""


@pytest.mark.slow
def test_kernels_compiled_in_two_processes_load_side_by_side(tmp_path):
    """Two declared systems' kernels compiled by two processes into one cache (after a
    third system's run has cached the shared functions, so that both compile the same
    sequence of functions), then loaded by a fourth: each gives the boxes its own process
    gave. Before the blocks' tags, the rover's boxes came out of the 2-state kernel."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, SAFEMM_CACHE=str(tmp_path), NUMBA_CACHE_DIR=str(tmp_path / "nb"))

    def run(*names):
        out = subprocess.run([sys.executable, "-c", _ONE, *names], capture_output=True,
                             text=True, cwd=root, timeout=1200, env=env)
        assert out.returncode == 0, out.stderr
        return json.loads(out.stdout.strip().splitlines()[-1])

    run("gantry")  # the shared functions compiled and cached: the next two compile alike
    alone = {**run("drag_di"), **run("rover")}
    both = run("drag_di", "rover")
    for name in ("drag_di", "rover"):
        np.testing.assert_array_equal(np.array(both[name]), np.array(alone[name]))
