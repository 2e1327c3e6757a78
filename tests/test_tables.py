"""safemm.tables: the fast cell-bound path of TabulatedBound.from_bound against the
generic one (a box query per cell), and the soundness of the tables it builds."""

from __future__ import annotations

import numpy as np
import pytest
from threadpoolctl import threadpool_limits

from safemm.box import Box
from safemm.gp import GPLearner
from safemm.tables import _POOL, TabulatedBound

QUAD = dict(sigma_f=5.0, length_scale=2.0, sigma_n=0.1, domain_lo=-3.0, domain_hi=13.0)
CAR = dict(sigma_f=0.01, length_scale=1.5, sigma_n=0.001, domain_lo=[-3.0, -7.0],
           domain_hi=[8.0, 7.0])


class BoxOnly:
    """A bound that offers only box_bounds: from_bound takes its generic path."""

    def __init__(self, bound):
        self.bound = bound

    def box_bounds(self, lo, hi):
        return self.bound.box_bounds(lo, hi)


@pytest.fixture(autouse=True, scope="module")
def _one_blas_thread():
    with threadpool_limits(1):
        yield


def learner(params, n, seed, **kw):
    rng = np.random.default_rng(seed)
    lo, hi = np.atleast_1d(params["domain_lo"]), np.atleast_1d(params["domain_hi"])
    z = rng.uniform(lo, hi, (n, lo.size))
    scale = np.sqrt(params["sigma_f"])
    w = scale * np.sin(z @ rng.normal(0, 0.8, (lo.size, 2))) + params["sigma_n"] * \
        rng.standard_normal((n, 2))
    return GPLearner(**params, **kw).fit(z, w[:, :1] if lo.size == 2 else w), Box(lo, hi)


@pytest.mark.parametrize("params, cells", [(QUAD, (2000,)), (QUAD, (400,)), (CAR, (120, 120)),
                                           (CAR, (80, 40))],
                         ids=["1d-2000", "1d-400", "2d-120", "2d-80x40"])
def test_fast_cell_bounds_equal_the_generic_path(params, cells):
    gp, dom = learner(params, 60, 1)
    assert gp.cell_bounds(dom.lo, dom.hi, np.array(cells)) is not None
    fast = TabulatedBound.from_bound(gp, dom, cells)
    slow = TabulatedBound.from_bound(BoxOnly(gp), dom, cells)
    assert fast.tmin.shape == slow.tmin.shape and fast.tmin.flags.c_contiguous
    np.testing.assert_allclose(fast.tmin, slow.tmin, rtol=0, atol=1e-12)
    np.testing.assert_allclose(fast.tmax, slow.tmax, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(fast.fallback_lo, slow.fallback_lo)
    np.testing.assert_array_equal(fast.fallback_hi, slow.fallback_hi)


def test_cell_bounds_declines_grids_it_cannot_serve():
    gp, dom = learner(QUAD, 30, 2)  # 400 envelope cells
    assert gp.cell_bounds(dom.lo, dom.hi, 300) is None  # does not refine the envelope
    assert gp.cell_bounds(dom.lo, np.array([12.0]), 400) is None  # another domain
    ref, _ = learner(QUAD, 30, 2, mode="reference")
    assert ref.cell_bounds(dom.lo, dom.hi, 400) is None
    # the generic path still serves them
    tab = TabulatedBound.from_bound(gp, dom, 300)
    assert tab.tmin.shape[1] == 300


@pytest.mark.parametrize("params, cells", [(QUAD, (2000,)), (CAR, (120, 120))],
                         ids=["1d", "2d"])
def test_tables_are_sound_against_dense_sampling(params, cells):
    """Every box query of the fast-path tables encloses the band sampled densely in the
    box (boxes from a fraction of a cell to the whole domain)."""
    gp, dom = learner(params, 80, 3)
    tab = TabulatedBound.from_bound(gp, dom, cells)
    rng = np.random.default_rng(4)
    q = dom.dim
    c = rng.uniform(dom.lo, dom.hi, (300, q))
    half = dom.width * 10.0 ** rng.uniform(-4, -0.5, (300, q))
    lo = np.maximum(c - half, dom.lo)
    hi = np.minimum(c + half, dom.hi)
    wl, wh = tab.box_bounds(lo, hi)
    per = 60 if q == 1 else 15
    s = np.linspace(0.0, 1.0, per)
    idx = np.stack(np.meshgrid(*([np.arange(per)] * q), indexing="ij"), -1).reshape(-1, q)
    pts = lo[:, None, :] + (hi - lo)[:, None, :] * s[idx][None]
    bl, bh = gp.band(pts)
    assert np.all(wl <= bl.min(1)) and np.all(wh >= bh.max(1))
    if q == 1:  # the learner's 1-D query is the interpolant's extreme: tables cover more
        gl, gh = gp.box_bounds(lo, hi)
        assert np.all(wl <= gl + 1e-12) and np.all(wh >= gh - 1e-12)


def test_recycled_buffers_never_overwrite_a_live_table():
    """2-D tables are built into recycled buffers: one still referenced (by a table or a
    view of its array) keeps its values when later tables are built; a dropped one is
    reused."""
    gp, dom = learner(CAR, 40, 5, novelty=None)
    first = TabulatedBound.from_bound(gp, dom, (120, 120))
    keep = first.tmin.copy(), first.tmax.copy()
    view = first.tmax[:, None]  # a view holds its base alive too
    rng = np.random.default_rng(6)
    for _ in range(6):  # more tables than the pool has slots, each after new data
        gp.update(rng.uniform(dom.lo, dom.hi), [0.05])
        other = TabulatedBound.from_bound(gp, dom, (120, 120))
        assert other.tmin is not first.tmin and other.tmax is not first.tmax
    np.testing.assert_array_equal(first.tmin, keep[0])
    np.testing.assert_array_equal(first.tmax, keep[1])
    np.testing.assert_array_equal(view[:, 0], keep[1])
    # once nothing refers to the tables, the next one is built in pooled buffers
    del first, other, view
    again = TabulatedBound.from_bound(gp, dom, (120, 120))
    slots = _POOL[again.tmin.shape]
    assert any(again.tmin is a for a in slots) and any(again.tmax is a for a in slots)
