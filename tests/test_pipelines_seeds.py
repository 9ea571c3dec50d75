"""The mean over seeds and its interval (agents.pipelines.common.seed_interval), and the Welch
test of two agents' means over seeds that docs/results.md's orderings over seeds rest on."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.stats

from agents.evaluate import summarize_scores
from agents.pipelines.common import seed_interval, welch_test


def test_the_interval_is_students_t_of_the_seed_means() -> None:
    averages = [95.9, 96.1, 74.5, 75.3, 80.6]
    interval = seed_interval(averages)
    low, high = scipy.stats.t.interval(
        0.95, len(averages) - 1, loc=np.mean(averages), scale=scipy.stats.sem(averages)
    )
    assert interval.seeds == 5 and interval.mean == pytest.approx(np.mean(averages))
    assert interval.sd == pytest.approx(np.std(averages, ddof=1))
    assert (interval.low, interval.high) == pytest.approx((low, high))
    wider = seed_interval(averages, confidence=0.99)
    assert wider.low < interval.low and wider.high > interval.high


def test_one_seed_has_no_interval() -> None:
    with pytest.raises(ValueError, match="at least 2 seeds"):
        seed_interval([19.18])


def test_welch_on_seed_means_uses_the_seeds_as_samples() -> None:
    hybrid, gail = [95.9, 96.1, 74.5, 75.3, 80.6], [89.2, 82.3, 78.0, 83.5, 85.5]
    test = welch_test(summarize_scores(hybrid), summarize_scores(gail))
    expected = scipy.stats.ttest_ind(hybrid, gail, equal_var=False)
    assert test.difference == pytest.approx(np.mean(hybrid) - np.mean(gail))
    assert test.t == pytest.approx(expected.statistic)
    assert test.p_value == pytest.approx(expected.pvalue)
