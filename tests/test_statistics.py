"""Seeds x worlds statistics against closed-form values and scipy's implementations."""

import math

import numpy as np
import pytest
from scipy import stats as scipy_stats

from vla_jax.experiment.statistics import (
    NO_DIFFERENCE, bootstrap_interval, mcnemar, paired_bootstrap, paired_t, resampled_means, seed_summary, verdict,
)


def test_seed_summary_is_the_student_t_interval():
    summary = seed_summary([1.0, 2.0, 3.0])
    # mean 2, sample std 1; with 2 degrees of freedom the t quantile has the closed form
    # t_p = (2p - 1) / sqrt(2 p (1 - p)) (4.3027 at p = 0.975); half-width t / sqrt(3).
    p = 0.975
    half = (2 * p - 1) / math.sqrt(2 * p * (1 - p)) / math.sqrt(3)
    assert (summary.mean, summary.std, summary.n) == (2.0, 1.0, 3)
    np.testing.assert_allclose([summary.low, summary.high], [2 - half, 2 + half], rtol=1e-12)


def test_one_seed_has_an_unknown_spread_not_zero():
    summary = seed_summary([0.7])
    assert summary.mean == 0.7 and math.isnan(summary.std) and math.isnan(summary.low) and math.isnan(summary.high)


def test_two_level_bootstrap_draws_seeds_then_worlds():
    # Seed 0 always succeeds, seed 1 never: a resample's mean is the fraction of draws of seed 0.
    grid = np.array([[1.0] * 4, [0.0] * 4])
    means = resampled_means(grid, resamples=4000, seed=1)
    assert set(np.round(means, 12)) <= {0.0, 0.5, 1.0}  # two seeds drawn: 0, 1 or 2 copies of seed 0
    np.testing.assert_allclose([np.mean(means == 0), np.mean(means == 0.5)], [0.25, 0.5], atol=0.03)
    # One seed: the worlds alone are resampled, so the mean of 4 Bernoulli draws of 3/4.
    one = resampled_means([[1.0, 1.0, 1.0, 0.0]], resamples=4000, seed=2)
    np.testing.assert_allclose(np.mean(one == 1.0), 0.75 ** 4, atol=0.03)


def test_bootstrap_interval_matches_scipy_on_one_world_per_seed():
    values = np.random.default_rng(0).normal(0.3, 0.1, 8)
    ours = bootstrap_interval(values[:, None], resamples=20_000, seed=3)
    reference = scipy_stats.bootstrap((values,), np.mean, confidence_level=0.95, n_resamples=20_000,
                                      method="percentile", rng=np.random.default_rng(4)).confidence_interval
    np.testing.assert_allclose(ours, (reference.low, reference.high), atol=0.004)  # ~0.1 / sqrt(8) / 10


def test_paired_bootstrap_of_a_constant_difference():
    full = np.random.default_rng(0).integers(0, 2, (3, 16)).astype(float)
    test = paired_bootstrap(full + 0.25, full, resamples=999)
    assert (test.difference, test.low, test.high) == pytest.approx((0.25, 0.25, 0.25))
    assert test.p_value == pytest.approx(2 / 1000)  # no resample reaches 0: (0 + 1) / (999 + 1), two-sided
    same = paired_bootstrap(full, full, resamples=999)
    assert same.p_value == 1.0 and verdict(same) == NO_DIFFERENCE


def test_paired_bootstrap_p_value_agrees_with_its_interval():
    rng = np.random.default_rng(5)
    full = (rng.random((5, 64)) < 0.5).astype(float)
    for lift in (0.0, 0.05, 0.15, 0.3):
        arm = np.where(rng.random((5, 64)) < lift, 1.0, full)
        test = paired_bootstrap(arm, full, resamples=4000, seed=6)
        excludes_zero = test.low > 0 or test.high < 0
        if abs(test.p_value - 0.05) > 0.01:  # away from the boundary the two readings agree
            assert (test.p_value < 0.05) == excludes_zero, (lift, test)
        assert verdict(test) == (NO_DIFFERENCE if test.p_value >= 0.05 else "higher")


def test_paired_t_closed_form():
    # differences 1, 2, 3: t = 2 / (1 / sqrt 3); with 2 degrees of freedom the t distribution
    # function is 1/2 + t / (2 sqrt(2 + t^2)), so the two-sided p is 1 - t / sqrt(2 + t^2).
    full = np.array([0.5, 0.25, 0.75])  # exact in binary: a constant shift stays exactly constant
    test = paired_t(full + [1.0, 2.0, 3.0], full)
    t = 2 * math.sqrt(3)
    assert test.difference == pytest.approx(2.0)
    assert test.p_value == pytest.approx(1 - t / math.sqrt(2 + t * t), rel=1e-9)
    assert (test.low, test.high) == pytest.approx((seed_summary([1, 2, 3]).low, seed_summary([1, 2, 3]).high))
    assert paired_t(full, full).p_value == 1.0 and paired_t(full + 0.5, full).p_value == 0.0
    with pytest.raises(ValueError, match="at least two paired seeds"):
        paired_t([1.0], [0.0])


def test_mcnemar_closed_form_and_scipy():
    # One seed, 5 worlds only arm a wins, none only b: p = 2 * (1/2)^5.
    a = np.array([[1, 1, 1, 1, 1, 0, 1]], float)
    b = np.array([[0, 0, 0, 0, 0, 0, 1]], float)
    assert mcnemar(a, b).p_value == pytest.approx(2 * 0.5 ** 5)
    # 7 against 2 discordant pairs, split over two seeds: the pooled exact test,
    # 2 * (C(9,0) + C(9,1) + C(9,2)) / 2^9 = 92 / 512.
    a = np.array([[1, 1, 1, 1, 0, 1], [1, 1, 1, 0, 0, 0]], float)
    b = np.array([[0, 0, 0, 0, 1, 1], [0, 0, 0, 1, 0, 0]], float)
    test = mcnemar(a, b)
    assert test.p_value == pytest.approx(92 / 512)
    assert test.p_value == pytest.approx(scipy_stats.binomtest(7, 9, 0.5).pvalue)
    assert test.difference == pytest.approx((7 - 2) / 12)
    assert mcnemar(b, b).p_value == 1.0


@pytest.mark.parametrize("call, message", [
    (lambda: paired_bootstrap(np.zeros((2, 3)), np.zeros((3, 3))), "same seeds x worlds"),
    (lambda: mcnemar(np.full((1, 2), 0.5), np.zeros((1, 2))), "0 \\(failure\\) or 1"),
    (lambda: seed_summary([]), "non-empty"),
    (lambda: seed_summary([1.0, math.nan]), "finite"),
])
def test_bad_input_is_named(call, message):
    with pytest.raises(ValueError, match=message):
        call()
