"""The reproduction's statistics: intervals with a known answer, paired differences, chi-square bounds."""

import numpy as np
import pytest
from scipy import stats

from pmu_emulator.experiment.stats import (
    bootstrap_mean_ci,
    chi2_mean_bounds,
    holm,
    mean_ci,
    paired_difference,
)


def test_mean_ci_matches_the_textbook_t_interval():
    # n = 4, mean 2.5, s = sqrt(5/3); t_{0.975, 3} = 3.182446305
    ci = mean_ci(np.array([1.0, 2.0, 3.0, 4.0]))
    half = 3.182446305284263 * np.sqrt(5.0 / 3.0) / 2.0
    assert ci.estimate == pytest.approx(2.5)
    assert ci.low == pytest.approx(2.5 - half, rel=1e-9)
    assert ci.high == pytest.approx(2.5 + half, rel=1e-9)
    assert ci.contains(ci.estimate)


def test_mean_ci_covers_the_true_mean_about_95_percent_of_the_time():
    rng = np.random.default_rng(1)
    hits = sum(mean_ci(rng.normal(3.0, 2.0, size=20)).contains(3.0) for _ in range(2000))
    # binomial(2000, 0.95): sd ~ 9.7, so +- 4 sd
    assert 1900 - 40 <= hits <= 1900 + 40


def test_bootstrap_interval_is_close_to_the_t_interval_for_normal_data_and_reproducible():
    x = np.random.default_rng(2).normal(0.0, 1.0, size=400)
    t_ci, b_ci = mean_ci(x), bootstrap_mean_ci(x, seed=7)
    assert b_ci.low == pytest.approx(t_ci.low, abs=0.02)
    assert b_ci.high == pytest.approx(t_ci.high, abs=0.02)
    assert bootstrap_mean_ci(x, seed=7) == b_ci


def test_identical_filters_give_zero_difference_and_no_significance():
    a = np.random.default_rng(3).exponential(1e-5, size=30)
    d = paired_difference(a, a.copy())
    assert d.diff.estimate == 0.0 and d.diff.low == 0.0 and d.diff.high == 0.0
    assert d.p_value == 1.0


def test_paired_test_finds_a_shift_that_an_unpaired_view_would_hide():
    rng = np.random.default_rng(4)
    common = rng.lognormal(0.0, 1.0, size=50)  # large run-to-run spread shared by both filters
    a, b = common + 0.05, common + rng.normal(0.0, 0.01, size=50)
    d = paired_difference(a, b)
    assert d.p_value < 1e-6
    assert d.diff.contains(0.05)
    assert stats.ttest_ind(a, b).pvalue > 0.05  # unpaired: not significant


def test_paired_difference_rejects_runs_that_do_not_pair():
    with pytest.raises(ValueError, match="same runs"):
        paired_difference(np.ones(3), np.ones(4))


def test_holm_adjustment_on_a_known_case():
    assert holm([0.01, 0.04, 0.03]) == pytest.approx([0.03, 0.06, 0.06])


def test_chi2_bounds_for_one_sample_are_the_chi2_quantiles():
    low, high = chi2_mean_bounds(4, 1)
    assert low == pytest.approx(stats.chi2.ppf(0.025, 4))
    assert high == pytest.approx(stats.chi2.ppf(0.975, 4))
    low100, high100 = chi2_mean_bounds(4, 100)
    assert low < low100 < 4.0 < high100 < high
