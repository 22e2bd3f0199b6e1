"""The statistics of every reported number, against values computed independently."""

import numpy as np
import pytest
from scipy import stats as sps

from toil.stats import clopper_pearson_lower, format_rate, mcnemar_exact, success_summary, wilson_interval


def test_wilson_matches_the_closed_form_and_stays_in_the_unit_interval():
    lo, hi = wilson_interval(48, 50)
    assert lo == pytest.approx(0.8654, abs=1e-4) and hi == pytest.approx(0.9890, abs=1e-4)
    assert wilson_interval(0, 10)[0] == 0.0 and wilson_interval(10, 10)[1] == 1.0
    assert wilson_interval(0, 10)[1] > 0.2  # no success is not certainty of failure
    for k in range(0, 21):
        lo, hi = wilson_interval(k, 20)
        assert 0 <= lo <= k / 20 <= hi <= 1
    with pytest.raises(ValueError):
        wilson_interval(3, 2)


def test_mcnemar_uses_only_discordant_pairs():
    a = np.array([1] * 10 + [1] * 30 + [0] * 10, bool)
    b = np.array([0] * 10 + [1] * 30 + [0] * 10, bool)
    # 10 discordant pairs all one way: p = 2 * 0.5**10
    assert mcnemar_exact(a, b) == pytest.approx(2 * 0.5 ** 10)
    assert mcnemar_exact(a, a) == 1.0
    c = np.array([1, 0] * 10, bool)
    d = np.array([0, 1] * 10, bool)
    assert mcnemar_exact(c, d) == 1.0  # balanced discordance: no evidence
    assert mcnemar_exact(a, b) == mcnemar_exact(b, a)
    p = sps.binomtest(3, 12, 0.5).pvalue
    e = np.array([1] * 3 + [0] * 9, bool)
    assert mcnemar_exact(e, ~e) == pytest.approx(p)
    with pytest.raises(ValueError):
        mcnemar_exact(a, b[:-1])


def test_clopper_pearson_lower_bound():
    # all n successes: the bound solves p**n = 1 - confidence
    assert clopper_pearson_lower(59, 59) == pytest.approx(0.05 ** (1 / 59))
    assert clopper_pearson_lower(0, 10) == 0.0
    assert clopper_pearson_lower(40, 50) < 0.8 < clopper_pearson_lower(400, 500) + 0.05


def test_summary_and_format():
    s = success_summary([True, True, False, True])
    assert s["n_success"] == 3 and s["n_test"] == 4 and s["success_rate"] == 0.75 and len(s["success_ci"]) == 2
    assert format_rate(48, 50) == "0.96 [0.87, 0.99] (48/50)"
