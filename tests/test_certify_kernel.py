"""The compiled face slopes of generated laws (``safemm._certify_kernel``, issue 21): the
interpreter against :mod:`safemm.interval`'s arithmetic operation by operation, the
certifier's slopes and linearisation against its numpy path, and whole proofs against
the proofs the numpy path gives."""

import casadi as ca
import numpy as np
import pytest

from safemm import _certify_kernel as ck
from safemm.box import Box
from safemm.certify import PAD, ReturnCertifier
from safemm.declare import declare
from safemm.interval import DUAL_OPS, NUMPY_OPS, affine_variables, variables
from safemm.reach import IntervalBound
from safemm.tables import TabulatedBound
from tests.test_autolaw import SYSTEMS, _many_boxes


def _zoo():
    """Every operation the interpreter knows, on three states, one input, one unknown."""

    def f(x, u, w):
        a, b, c = x[0], x[1], x[2]
        return [
            ca.sin(a) * b + ca.cos(b) * w[0] - ca.tanh(c) / (2.0 + ca.cos(a)),
            ca.sqrt(1.0 + a * a) - ca.exp(-b * b) + ca.log(2.0 + ca.sin(c)) + ca.atan(a - c),
            ca.if_else(a < b, a * c, ca.fmax(ca.fabs(c), 0.1)) + ca.fmin(a, 0.5 * b)
            + ca.sign(b) * 0.1 + ca.if_else(ca.logic_not(c <= 0.2), u[0], -u[0])
            + ca.tan(0.5 * ca.tanh(a)) + 2.0 * u[0] ** 2 - 3.0 / (4.0 + b ** 2),
        ]

    return declare("zoo", states={"a": "m", "b": "m", "c": "m/s"}, inputs={"u": "m/s^2"},
                   unknowns={"w": ("m/s^2", ("a",))}, input_box=([-1.0], [1.0]), f=f)


def _sources(duals):
    src = np.stack([np.stack([d.lo, d.hi, d.lo if d.c is None else d.c], -1) for d in duals], 1)
    glo = np.stack([d.glo for d in duals], 1)
    ghi = np.stack([d.ghi for d in duals], 1)
    has_c = np.array([d.c is not None for d in duals])
    return src, glo, ghi, has_c


def _close(x, y):
    x, y = np.asarray(x, float), np.asarray(y, float)
    assert np.array_equal(np.isnan(x), np.isnan(y))
    assert np.array_equal(np.isinf(x), np.isinf(y))
    fin = np.isfinite(y)
    assert np.all(np.abs(x[fin] - y[fin]) <= 1e-12 * (1.0 + np.abs(y[fin])))


@pytest.mark.parametrize("centred", [True, False])
def test_the_interpreter_gives_interval_arithmetics_bounds_operation_by_operation(centred):
    """The tape of a system using every supported operation, run by the compiled
    interpreter on Dual boxes (centred, as the certifier's closed loop, and plain, as its
    sample-and-hold bound) and on points, against ``DeclaredSystem.field`` with
    :mod:`safemm.interval`'s operations: the same ranges and interval gradients up to
    rounding, over boxes from thin to wide (where steps and selections are undecided)."""
    system = _zoo()
    tape, R = ck._encode(system)
    R += 1  # the scratch register of a division (CompiledLoop adds it)
    rng = np.random.default_rng(3)
    n, m, p = system.n, system.m, system.p
    for width in (1e-6, 0.05, 0.5, 2.0):
        N = 40
        lo = rng.uniform(-1.5, 1.5, (N, n + m + p))
        hi = lo + width * rng.uniform(0.0, 1.0, lo.shape)
        if centred:
            v = np.eye(n) + 0.3 * rng.normal(size=(n, n))
            xs, ws = affine_variables(lo[:, :n], hi[:, :n], np.zeros(n), v, lo[:, n + m:],
                                      hi[:, n + m:])
            us = [x * 0.5 + 0.1 for x in xs[:m]]  # an input that carries a centre
            duals = [*xs, *us, *ws]
            rad = np.concatenate([0.5 * (hi[:, :n] - lo[:, :n]),
                                  0.5 * (hi[:, n + m:] - lo[:, n + m:])], 1)
        else:
            duals = variables(lo, hi)
            rad = np.zeros((N, n + m + p))
        want = system.field(duals[:n], duals[n:n + m], duals[n + m:], DUAL_OPS)
        src, glo, ghi, has_c = _sources(duals)
        for b in range(N):
            st, res, r_lo, r_hi = ck.eval_dual(tape, R, src[b], glo[b], ghi[b], has_c,
                                               rad[b], centred, n)
            assert st == ck.OK
            _close(res[:, 0], [d.lo[b] for d in want])
            _close(res[:, 1], [d.hi[b] for d in want])
            _close(r_lo, np.stack([d.glo[b] for d in want]))
            _close(r_hi, np.stack([d.ghi[b] for d in want]))
        pts = rng.uniform(-1.5, 1.5, (N, n + m + p))
        with np.errstate(all="ignore"):
            want_pt = np.stack(system.field(list(pts[:, :n].T), list(pts[:, n:n + m].T),
                                            list(pts[:, n + m:].T), NUMPY_OPS), 1)
        for b in range(N):
            _close(ck.eval_point(tape, R, pts[b], n), want_pt[b])


def test_where_interval_arithmetic_raises_the_interpreter_says_so():
    """A division by an interval holding 0 raises in :mod:`safemm.interval`; the
    interpreter reports :data:`RAISES`, so that the certifier runs the numpy path (which
    raises as before) and never returns a bound of its own there."""
    system = declare("div", states={"a": "m", "b": "m/s"}, inputs={"u": "m/s^2"},
                     unknowns={"w": ("m/s^2", ("a",))}, input_box=([-1.0], [1.0]),
                     f=lambda x, u, w: [x[1], u[0] / x[0] + w[0]])
    tape, R = ck._encode(system)
    R += 1  # the scratch register of a division (CompiledLoop adds it)
    duals = variables(np.array([[-0.1, 0.0, 0.0, 0.0]]), np.array([[0.1, 0.1, 0.1, 0.1]]))
    with pytest.raises(ValueError, match="division by an interval holding 0"):
        system.field(duals[:2], duals[2:3], duals[3:], DUAL_OPS)
    src, glo, ghi, has_c = _sources(duals)
    st, *_ = ck.eval_dual(tape, R, src[0], glo[0], ghi[0], has_c, np.zeros(4), False, 2)
    assert st == ck.RAISES


def _both(cert, call):
    compiled = cert._compiled
    assert compiled is not None
    got = call()
    cert._compiled = None
    try:
        want = call()
    finally:
        cert._compiled = compiled
    return got, want


@pytest.mark.parametrize("name", list(SYSTEMS))
def test_compiled_slopes_and_linearisation_equal_the_numpy_path(name):
    """:meth:`ReturnCertifier._slopes` and ``_linearised`` of a generated law, compiled and
    in numpy, on boxes from near the target to far beyond the safe box, slopes of both
    signs, with the band given as an interval and as the cell table the loop builds: the
    same enclosures, hulls, bounds and validity, up to rounding."""
    cert, band, _, _ = _many_boxes(name, 1, 0)
    n = cert.system.n
    rng = np.random.default_rng(7)
    N = 60
    zc = rng.normal(size=(N, n)) * 3.0
    zr = np.abs(rng.normal(size=(N, n))) * np.exp(2.0 * rng.normal(size=(N, 1)))
    a = 3.0 * rng.normal(size=(N, n))
    b = a + np.abs(rng.normal(size=(N, n)))
    dom = Box([-6.0], [6.0])
    table = TabulatedBound.from_bound(band, dom, 64)
    for bound in (band, table):
        for tau in (0.0, np.full((N, 1), 0.2)):
            got, want = _both(cert, lambda: cert._slopes(bound, zc - zr, zc + zr, a, b, tau))
            for x, y in zip(got, want):
                _close(x, y)
        got, want = _both(cert, lambda: cert._linearised(bound, zc - zr, zc + zr))
        for x, y in zip(got, want):
            _close(x, y)


@pytest.mark.parametrize("name", list(SYSTEMS))
def test_compiled_proofs_certify_what_the_numpy_proofs_certify(name, monkeypatch):
    """Whole return proofs of a generated law with the compiled slopes and without:
    the same boxes certified, the same reasons, and tubes equal up to rounding."""
    cert, band, lo, hi = _many_boxes(name, 12, 5, t_max=8.0)
    got = cert.certify(band, lo, hi)
    monkeypatch.setattr(ReturnCertifier, "COMPILED", False)
    ref = ReturnCertifier(cert.system, cert.safety, (), cert.safe, tau=cert.tau,
                          t_max=cert.t_max)
    assert ref._compiled is None
    want = ref.certify(band, lo, hi)
    assert any(c.certified for c in want)
    for g, w in zip(got, want):
        assert (g.certified, g.reason) == (w.certified, w.reason)
        if w.certified:
            assert g.t.shape == w.t.shape
            for x, y in ((g.lo, w.lo), (g.hi, w.hi), (g.enc_lo, w.enc_lo), (g.enc_hi, w.enc_hi)):
                np.testing.assert_allclose(x, y, rtol=1e-9, atol=1e-12)


def _traced_dual(fn, lo, hi, n):
    """``fn(x, ops)`` traced and run by the interpreter on the plain Dual variables of the
    boxes ``[lo, hi]``, against ``fn`` on :class:`~safemm.interval.Dual`."""
    tape, R = ck.trace(fn, n, 0, 0, False)
    duals = variables(lo, hi)
    want = list(fn(duals, DUAL_OPS))
    src, glo, ghi, has_c = _sources(duals)
    for b in range(len(lo)):
        st, res, r_lo, r_hi = ck.eval_dual(tape, R + 1, src[b], glo[b], ghi[b], has_c,
                                           np.zeros(n), False, len(want))
        assert st == ck.OK
        _close(res[:, 0], [d.lo[b] for d in want])
        _close(res[:, 1], [d.hi[b] for d in want])
        _close(r_lo, np.stack([d.glo[b] for d in want]))
        _close(r_hi, np.stack([d.ghi[b] for d in want]))
        pts = np.random.default_rng(b).uniform(lo[b], hi[b])
        with np.errstate(all="ignore"):
            _close(ck.eval_point(tape, R + 1, pts, len(want)),
                   [float(v) for v in fn(list(pts), NUMPY_OPS)])


def test_a_traced_law_gives_its_own_dual_arithmetic():
    """A hand-written law is traced (its operations on ``ops`` and numbers, in Python's
    order): the tape run by the interpreter gives what the law gives on Duals and on
    points, including the functions only laws use (``soft_clip``, ``ssat``, a three-way
    ``if_else``) and numbers on either side of every operator."""

    def law(x, ops):
        a, b, c = x
        s = ops.soft_clip(a * 2.0 - b, 1.5, 1.2)
        t = ops.ssat(0.5 - c / (3.0 + b * b), -0.7, 0.9)
        u = ops.if_else(ops.lt(a, b), s * t, 1.0 - ops.fmin(c, 0.2))
        v = ops.if_else_zero(ops.logic_not(ops.le(c, 0.0)), 2.0 / (2.5 + a)) + ops.fmax(0.1, a)
        return u - 0.3, -v * 1.5 + ops.tanh(s) * ops.sq(t)

    rng = np.random.default_rng(11)
    for width in (1e-6, 0.1, 1.0):
        lo = rng.uniform(-1.0, 1.0, (30, 3))
        _traced_dual(law, lo, lo + width * rng.uniform(0.0, 1.0, lo.shape), 3)


def test_what_a_tape_cannot_record_is_not_traced():
    """A law that branches on a value, calls numpy on its states or raises is served by
    the numpy path (no tape)."""

    def branch(x, ops):
        return (x[0] if x[0] > 0 else -x[0],)

    def numpy_call(x, ops):
        return (np.tanh(x[0]),)

    def pure_number(x, ops):
        return (ops.sin(0.3) * x[0],)

    for fn in (branch, numpy_call, pure_number):
        assert ck.trace(fn, 2, 0, 0, False) is None


def test_the_boats_hand_written_law_runs_compiled_with_the_numpy_paths_bounds():
    """The boat's station keeping (:mod:`safemm.examples.boat`, written against ``ops``)
    is traced: its slopes, linearisation and whole proofs equal the numpy path's."""
    from safemm.examples.boat import StationKeeping, boat
    from safemm.scenario import load_scenario

    scn = load_scenario("boat_ode")
    law = StationKeeping(tuple(scn.safety.target), scn.input_box, boat.params.drag, 0.4)
    cert = ReturnCertifier(boat, law, scn.unsafe, scn.safe, tau=scn.safety.tau,
                           t_max=scn.safety.t_max)
    system = boat
    assert cert._compiled is not None and cert._compiled.mode == ck.MODE_TRACED
    band = IntervalBound(np.array([0.3]), np.array([0.5]))
    rng = np.random.default_rng(2)
    N, n = 40, system.n
    zc = rng.normal(size=(N, n))
    zr = np.abs(rng.normal(size=(N, n))) * np.exp(rng.normal(size=(N, 1)))
    a = rng.normal(size=(N, n))
    b = a + np.abs(rng.normal(size=(N, n)))
    got, want = _both(cert, lambda: cert._slopes(band, zc - zr, zc + zr, a, b, np.full((N, 1), 0.3)))
    for x, y in zip(got, want):
        _close(x, y)
    centre = np.array([[2.0, 1.5, 0.3, 0.3], [1.0, 2.5, 0.3, 0.3], [3.0, 2.0, 0.3, 0.3]])
    lo, hi = centre - [0.1, 0.1, 0.05, 0.05], centre + [0.1, 0.1, 0.05, 0.05]
    got, want = _both(cert, lambda: cert.certify(band, lo, hi))
    assert any(c.certified for c in want)
    for g, w in zip(got, want):
        assert (g.certified, g.reason) == (w.certified, w.reason)
        if w.certified:
            np.testing.assert_allclose(g.lo, w.lo, rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(g.hi, w.hi, rtol=1e-9, atol=1e-12)


def test_only_laws_of_their_own_declared_system_without_a_domain_are_compiled():
    """A generated law certified for another system object, or a law with a ``domain``
    (checked by the numpy path), is served by the numpy path."""
    cert, band, lo, hi = _many_boxes("drag_di", 1, 0)
    assert cert._compiled is not None and cert._compiled.mode == ck.MODE_AUTO and PAD > 0
    other = SYSTEMS["drag_di"][0]()
    foreign = ReturnCertifier(other, cert.safety, (), Box([-1.0, -2.0], [1.5, 2.0]), tau=0.1)
    assert foreign._compiled is None

    class Domained:
        """The generated law with a domain."""

        def __init__(self, law):
            self._law = law
            for k in ("equilibrium", "w_nominal", "sample_dt", "state_scale", "hold"):
                setattr(self, k, getattr(law, k))

        def law(self, x, ops):
            return self._law.law(x, ops)

        def closed_loop(self, x, w, ops):
            return self._law.closed_loop(x, w, ops)

        def domain(self, xlo, xhi):
            return np.ones(len(xlo), bool)

    domained = ReturnCertifier(cert.system, Domained(cert.safety), (),
                               Box([-1.0, -2.0], [1.5, 2.0]), tau=0.1)
    assert domained._compiled is None
    assert isinstance(band, IntervalBound)
