"""The operations users write (issue 21) on interval ``Dual``s: every range holds the
sampled values, every gradient hull bounds the slopes between sampled points (the
mean-value theorem the certifier relies on; Lebourg's for the Lipschitz ``fabs``, ``fmin``,
``fmax``), and a discontinuous operation's jump makes its derivative unbounded."""

import numpy as np
import pytest

from safemm.interval import DUAL_OPS, NUMPY_OPS, OPS, variables

CASES = {
    "sq": lambda o, x, y: o.sq(x - y),
    "sqrt": lambda o, x, y: o.sqrt(o.sq(x) + 0.1),
    "exp": lambda o, x, y: o.exp(x) * 0.5,
    "log": lambda o, x, y: o.log(o.sq(x) + 1.0),
    "atan": lambda o, x, y: o.atan(x * 2.0 + y),
    "fabs": lambda o, x, y: o.fabs(x - y),
    "fmin": lambda o, x, y: o.fmin(x, y * 0.5),
    "fmax": lambda o, x, y: o.fmax(x, 0.3),
    "if_else": lambda o, x, y: o.if_else(o.lt(x, y), x * 2.0, y - 1.0),
    "le": lambda o, x, y: o.if_else_zero(o.logic_not(o.le(x, 0.2)), x),
    "sign": lambda o, x, y: o.sign(x) * y,
    "div": lambda o, x, y: 1.0 / (o.sq(y) + 1.0) + x,
}


@pytest.mark.parametrize("name", list(CASES))
def test_ranges_and_gradient_hulls_hold_for_sampled_points(name):
    fn = CASES[name]
    rng = np.random.default_rng(0)
    for _ in range(100):
        lo = rng.uniform(-2, 2, (1, 2))
        hi = lo + rng.uniform(0, 1.5, (1, 2))
        x, y = variables(lo, hi)
        d = fn(DUAL_OPS, x, y)
        p, q = rng.uniform(lo, hi, (400, 2)), rng.uniform(lo, hi, (400, 2))
        v, w = fn(NUMPY_OPS, p[:, 0], p[:, 1]), fn(NUMPY_OPS, q[:, 0], q[:, 1])
        assert np.all(v >= d.lo[0] - 1e-12) and np.all(v <= d.hi[0] + 1e-12)
        lip = np.maximum(np.abs(d.glo[0]), np.abs(d.ghi[0]))
        assert np.all(np.abs(w - v) <= np.abs(q - p) @ lip + 1e-9)


def test_both_namespaces_provide_every_listed_operation():
    for name in OPS:
        assert callable(getattr(DUAL_OPS, name)) and callable(getattr(NUMPY_OPS, name)), name


def test_a_jump_inside_a_box_makes_the_derivative_unbounded():
    x, = variables(np.array([[-1.0]]), np.array([[1.0]]))
    assert DUAL_OPS.sign(x).ghi[0, 0] >= 1e300
    assert DUAL_OPS.lt(x, 0.0).ghi[0, 0] >= 1e300
    x, = variables(np.array([[0.5]]), np.array([[1.0]]))
    assert DUAL_OPS.sign(x).ghi[0, 0] == 0.0
