"""Clopper-Pearson intervals against known values."""

import pytest

from safemm.campaign.stats import clopper_pearson, rate


@pytest.mark.parametrize("k, n, lo, hi", [
    (0, 1000, 0.0, 0.003682084),      # 1 - 0.025^(1/1000): "0 in 1,000 is at most 0.37 %"
    (1000, 1000, 0.996317916, 1.0),
    (5, 10, 0.187086028, 0.812913972),  # R: binom.test(5, 10)
    (1, 10, 0.002528579, 0.445016117),  # R: binom.test(1, 10)
    (0, 10, 0.0, 1 - 0.025 ** 0.1),     # closed form at k = 0
    (10, 10, 0.025 ** 0.1, 1.0),
    (1, 1, 0.025, 1.0),
])
def test_clopper_pearson_known_values(k, n, lo, hi):
    got = clopper_pearson(k, n)
    assert got[0] == pytest.approx(lo, abs=1e-8)
    assert got[1] == pytest.approx(hi, abs=1e-8)


def test_clopper_pearson_other_confidence_and_errors():
    lo, hi = clopper_pearson(0, 100, confidence=0.99)
    assert lo == 0.0 and hi == pytest.approx(1 - 0.005 ** (1 / 100), abs=1e-12)
    for bad in [(-1, 10), (11, 10), (0, 0), (1.5, 10)]:
        with pytest.raises(ValueError):
            clopper_pearson(*bad)
    with pytest.raises(ValueError, match="confidence"):
        clopper_pearson(1, 2, confidence=1.0)
    r = rate(3, 4)
    assert r["rate"] == 0.75 and r["lo"] < 0.75 < r["hi"]
