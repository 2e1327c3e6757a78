"""The structure-of-arrays rollout (blocks of ``_kernels.BLOCK`` sequences) against the
per-sequence kernel, bit for bit, and against the numpy specification."""

import dataclasses

import numpy as np
import pytest

from safemm import Box, _kernels
from safemm.reach import CONTRACTIONS, GUESS_PAD, reach_tube
from safemm.systems import KinematicBicycle, PlanarQuadrotor
from safemm.tables import TabulatedBound
from tests._mc import SineBand

QUAD = PlanarQuadrotor()
CAR = KinematicBicycle()

# system, GP inputs of the table, band (one output per system disturbance), start box
CASES = {
    "quad-1d": (QUAD, (2,), SineBand([1.5, 2.0], [0.3, 1.1], 0.4, (2,)),
                Box([-3.05, -0.1, -0.3, -0.1, -0.02, -0.05], [-2.95, 0.1, -0.2, 0.1, 0.02, 0.05])),
    "quad-2d": (QUAD, (2, 3), SineBand([1.5, 2.0], [0.3, 1.1], 0.4, (2, 3)),
                Box([-3.05, -0.1, -0.3, -0.1, -0.02, -0.05], [-2.95, 0.1, -0.2, 0.1, 0.02, 0.05])),
    "car-1d": (CAR, (0,), SineBand([0.15], [0.0], 0.05, (0,)),
               Box([-1.55, -0.05, -0.02, 0.0], [-1.45, 0.05, 0.02, 1.0])),
    "car-2d": (CAR, (0, 1), SineBand([0.15], [0.0], 0.05, (0, 1)),
               Box([-1.55, -0.05, -0.02, 0.0], [-1.45, 0.05, 0.02, 1.0])),
}


def _inputs(system, count, D, rng):
    ub = system.input_box
    return rng.uniform(ub.lo, ub.hi, size=(count, D, system.m))


def _both(system, gpi, table, box0, U, S, tau, max_iter, residual=None):
    code, prm = system.kernel()
    res = np.zeros(system.n) if residual is None else np.asarray(residual, float)
    args = (code, prm, gpi, table, box0.lo, box0.hi, U, S, tau, res, max_iter, GUESS_PAD,
            CONTRACTIONS)
    return _kernels.run(*args, layout="aos"), _kernels.run(*args, layout="soa")


def _assert_identical(a, b):
    for name, x, y in zip(("lo", "hi", "enc_lo", "enc_hi", "cert"), a, b):
        assert np.array_equal(x, y), name


@pytest.mark.parametrize("name", sorted(CASES))
@pytest.mark.parametrize("count", [1, _kernels.BLOCK - 1, 2 * _kernels.BLOCK + 5])
@pytest.mark.parametrize("min_lanes", [1, _kernels.SOA_MIN_LANES])
def test_soa_is_bit_identical_to_per_sequence_kernel(name, count, min_lanes, monkeypatch):
    """Also with every partial block run as a block (``min_lanes`` 1: lanes past the
    last sequence repeat it and are not written)."""
    monkeypatch.setattr(_kernels, "SOA_MIN_LANES", min_lanes)
    system, gpi, band, box0 = CASES[name]
    q = len(gpi)
    # a domain the tubes leave for some sequences (the table's fallback is exercised)
    table = TabulatedBound.from_bound(band, Box([-4.0] * q, [3.0] * q), 37)
    rng = np.random.default_rng(count)
    U = _inputs(system, count, 4, rng)
    a, b = _both(system, gpi, table, box0, U, 6, 0.04, 20, residual=np.full(system.n, 1e-3))
    _assert_identical(a, b)


@pytest.mark.parametrize("name", sorted(CASES))
@pytest.mark.parametrize("tau, max_iter", [(0.05, 2), (0.1, 2), (0.2, 3), (0.5, 1), (2.0, 50)])
def test_soa_matches_on_sequences_that_fail_certification(name, tau, max_iter):
    """Long sub-steps and few tries: some lanes of a block fail (at different sub-steps)
    while others go on; the failed ones get the same -inf / inf fill."""
    system, gpi, band, box0 = CASES[name]
    q = len(gpi)
    table = TabulatedBound.from_bound(band, Box([-8.0] * q, [8.0] * q), 64)
    rng = np.random.default_rng(3)
    U = _inputs(system, 3 * _kernels.BLOCK - 7, 3, rng)
    a, b = _both(system, gpi, table, box0, U, 4, tau, max_iter)
    _assert_identical(a, b)
    cert = b[4]
    assert np.all(np.isneginf(b[0][~cert][:, -1])) and np.all(np.isposinf(b[3][~cert][:, -1]))
    assert np.all(np.isfinite(b[0][cert]))


@pytest.mark.parametrize("name, tau, max_iter", [("quad-1d", 0.2, 3), ("car-2d", 0.05, 2)])
def test_soa_has_mixed_failures_in_one_block(name, tau, max_iter):
    system, gpi, band, box0 = CASES[name]
    q = len(gpi)
    table = TabulatedBound.from_bound(band, Box([-8.0] * q, [8.0] * q), 64)
    U = _inputs(system, 2 * _kernels.BLOCK, 3, np.random.default_rng(3))
    a, b = _both(system, gpi, table, box0, U, 4, tau, max_iter)
    _assert_identical(a, b)
    cert = b[4]
    assert cert.any() and not cert.all()
    failed_at = np.argmax(np.isinf(b[2][~cert]).any(axis=2), axis=1)
    assert np.unique(failed_at).size > 1


@pytest.mark.parametrize("big", [1e150, 1e300])
def test_huge_fallback_gives_identical_boxes(big, monkeypatch):
    """Outside the table's domain the fallback is enormous (the boxes blow up, up to
    overflow): both layouts agree."""
    monkeypatch.setattr(_kernels, "SOA_MIN_LANES", 1)
    system, gpi, band, box0 = CASES["quad-1d"]
    table = TabulatedBound.from_bound(band, Box([5.0], [6.0]), 8)
    table = dataclasses.replace(table, fallback_lo=np.full_like(table.fallback_lo, -big),
                                fallback_hi=np.full_like(table.fallback_hi, big))
    U = _inputs(system, _kernels.BLOCK + 3, 2, np.random.default_rng(0))
    for tau, max_iter in ((0.5, 4), (0.05, 1)):
        a, b = _both(system, gpi, table, box0, U, 2, tau, max_iter)
        _assert_identical(a, b)


@pytest.mark.parametrize("name", ["quad-1d", "car-2d"])
def test_soa_matches_numpy_specification(name):
    system, gpi, band, box0 = CASES[name]
    q = len(gpi)
    table = TabulatedBound.from_bound(band, Box([-4.0] * q, [8.0] * q), 48)
    rng = np.random.default_rng(11)
    seqs = _inputs(system, 2 * _kernels.BLOCK + 1, 3, rng)
    h, S = (0.2, 8) if system is QUAD else (0.05, 7)
    a = reach_tube(system, table, box0, seqs, h, S, backend="numpy")
    code, prm = system.kernel()
    b = _kernels.run(code, prm, system.gp_inputs, table, box0.lo, box0.hi, seqs, S, h / S,
                     np.zeros(system.n), 20, GUESS_PAD, CONTRACTIONS, layout="soa")
    np.testing.assert_array_equal(a.certified, b[4])
    ok = a.certified
    assert ok.any()
    np.testing.assert_allclose(a.lo[ok], b[0][ok], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(a.hi[ok], b[1][ok], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(a.enc_lo[ok], b[2][ok], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(a.enc_hi[ok], b[3][ok], rtol=1e-12, atol=1e-12)
    assert np.all(np.isinf(b[0][~ok][:, -1]))


def test_unknown_layout():
    system, gpi, band, box0 = CASES["car-2d"]
    table = TabulatedBound.from_bound(band, Box([-4.0, -4.0], [8.0, 8.0]), 8)
    code, prm = system.kernel()
    with pytest.raises(ValueError, match="unknown layout"):
        _kernels.run(code, prm, gpi, table, box0.lo, box0.hi, np.zeros((1, 1, 2)), 1, 0.01,
                     np.zeros(4), 5, GUESS_PAD, CONTRACTIONS, layout="gpu")


@pytest.mark.parametrize("name, tau, max_iter", [("quad-1d", 0.2, 3), ("car-2d", 0.05, 2)])
def test_numpy_path_survives_failing_sequences_and_agrees(name, tau, max_iter):
    """The numpy specification with a table and sequences that fail certification: no
    ``invalid box`` from the failed rows (they are frozen at a finite box), the same
    certified set as the compiled kernel, the same boxes for the certified sequences and
    the same [-inf, inf] fill for the failed ones."""
    from safemm.reach import reach_tube

    system, gpi, band, box0 = CASES[name]
    q = len(gpi)
    table = TabulatedBound.from_bound(band, Box([-8.0] * q, [8.0] * q), 64)
    U = _inputs(system, 2 * _kernels.BLOCK, 3, np.random.default_rng(3))
    h = 4 * tau
    spec = reach_tube(system, table, box0, U, h, 4, backend="numpy", max_iter=max_iter)
    fast = reach_tube(system, table, box0, U, h, 4, backend="compiled", max_iter=max_iter)
    assert 0 < spec.certified.sum() < len(U)  # mixed: the case this test is about
    np.testing.assert_array_equal(spec.certified, fast.certified)
    c = spec.certified
    np.testing.assert_allclose(spec.lo[c], fast.lo[c], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(spec.hi[c], fast.hi[c], rtol=1e-12, atol=1e-12)
    assert np.all(np.isneginf(spec.lo[~c][:, -1])) and np.all(np.isposinf(spec.hi[~c][:, -1]))
