"""The mean over seeds and its interval (agents.pipelines.common.seed_interval), and the Welch
test of two agents' means over seeds that docs/results.md's orderings over seeds rest on, and
the install a result names (`software_versions`)."""

from __future__ import annotations

import platform
from pathlib import Path

import numpy as np
import pytest
import scipy.stats
import torch

from agents.evaluate import summarize_scores
from agents.pipelines.common import (
    RESULT_PACKAGES,
    cpu_model,
    seed_interval,
    software_versions,
    welch_test,
)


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


def test_the_cpu_model_is_read_from_cpuinfo(tmp_path: Path) -> None:
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text("processor\t: 0\nvendor_id\t: AuthenticAMD\nmodel name\t: AMD EPYC 7B13\n")
    assert cpu_model(cpuinfo) == "AMD EPYC 7B13"
    # Without the file (not Linux), the model is the platform's word or "unknown", never empty.
    assert cpu_model(tmp_path / "missing") == (platform.processor() or "unknown")


def test_software_versions_name_the_installed_packages() -> None:
    versions = software_versions()
    assert versions["torch"] == torch.__version__ and versions["numpy"] == np.__version__
    assert set(RESULT_PACKAGES) <= set(versions) and versions["cpu"]
