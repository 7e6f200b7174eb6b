"""Closed-form checks of the interval estimates in aqrr.study.stats and aqrr.evaluation.summary."""

import numpy as np
import pytest

from aqrr.evaluation import summary
from aqrr.study import stats


def test_prob_improvement_hand_made():
    # Each x beats each y: 1. Every pair tied: 1/2. x=[1,2] vs y=[2,3]: only (2,2) is a tie -> 0.5/4.
    assert stats.prob_improvement([1, 2, 3], [0, 0, 0]) == 1.0
    assert stats.prob_improvement([0, 0], [1, 5]) == 0.0
    assert stats.prob_improvement([4, 4, 4], [4, 4]) == 0.5
    assert stats.prob_improvement([1, 2], [2, 3]) == pytest.approx(0.125)
    # Against brute force on random data with many ties.
    rng = np.random.default_rng(3)
    x, y = rng.integers(0, 5, 40), rng.integers(0, 5, 30)
    brute = np.mean((x[:, None] > y[None, :]) + 0.5 * (x[:, None] == y[None, :]))
    assert stats.prob_improvement(x, y) == pytest.approx(brute)


def test_prob_improvement_ci_averages_strata():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=50), rng.normal(size=50)
    # Stratum 1: x always wins (P=1); stratum 2: the same sample against itself (P=1/2) -> mean 0.75.
    est = stats.prob_improvement_ci([(a + 100, a), (b, b)])
    assert est.value == pytest.approx(0.75)
    assert est.low <= 0.75 <= est.high
    assert est.high - est.low < 0.25


def test_iqm_known_array():
    # trim_mean(0.25) of 0..7 drops {0,1} and {6,7}: mean(2,3,4,5) = 3.5. An outlier does not move it.
    assert stats.iqm(np.arange(8)) == 3.5
    assert stats.iqm([2, 3, 4, 5, 0, 1, 7, 1e9]) == 3.5
    assert np.isnan(stats.iqm([]))


def test_iqm_ci_is_stratified():
    # A stratum of 100 zeros and one of 100 tens: a stratified resample is always the same multiset, whose
    # IQM (the middle 100 values: 50 zeros, 50 tens) is exactly 5, so the CI collapses onto it. Resampling
    # the 200 values as one pool would move the split between zeros and tens, and the IQM with it.
    est = stats.iqm_ci([np.zeros(100), np.full(100, 10.0)])
    assert (est.value, est.low, est.high, est.n) == (5.0, 5.0, 5.0, 200)
    pooled = stats.iqm_ci([np.r_[np.zeros(100), np.full(100, 10.0)]])
    assert pooled.value == 5.0 and pooled.high - pooled.low > 1.0


def test_cluster_ci_resamples_whole_groups():
    # Two trainings, each with three identical episodes: a resample of trainings is both copies of the
    # first (median 0, probability 1/4), both of the second (median 1, 1/4) or one of each (median 1/2), so
    # the 95% percentile interval is [0, 1]. Resampling the six episodes one by one would give a narrower one.
    est = stats.cluster_ci([np.zeros(3), np.ones(3)], np.median)
    assert (est.value, est.low, est.high, est.n) == (0.5, 0.0, 1.0, 6)
    # Groups that share an offset: the clustered interval is wider than the per-episode one.
    rng = np.random.default_rng(5)
    groups = [rng.normal(0, 0.1, 50) + rng.normal(0, 1) for _ in range(30)]
    clustered = stats.cluster_ci(groups, np.median)
    by_episode = stats.cluster_ci([[x] for x in np.concatenate(groups)], np.median)  # each episode a group
    assert clustered.value == by_episode.value
    assert clustered.high - clustered.low > 3 * (by_episode.high - by_episode.low)
    # NaN dropped, empty groups left out; a single group cannot be resampled.
    est = stats.cluster_ci([np.array([np.nan]), np.array([1.0, 2.0]), np.array([3.0])], stats.iqm)
    assert est.n == 3 and est.value == stats.iqm([1.0, 2.0, 3.0])
    assert np.isnan(stats.cluster_ci([np.array([1.0, 2.0]), np.array([np.nan])], np.median).value)


def test_mean_ci_contains_mean_and_shrinks_with_n():
    rng = np.random.default_rng(2)
    widths = []
    for n in (10, 100, 1000):
        x = rng.normal(5, 2, n)
        est = stats.mean_ci(x)
        assert est.value == pytest.approx(x.mean())
        assert est.low < x.mean() < est.high
        widths.append(est.high - est.low)
    assert widths[0] > widths[1] > widths[2]
    # Width of a 95% CI of a mean is about 2 * 1.96 * sd / sqrt(n).
    assert widths[2] == pytest.approx(2 * 1.96 * 2 / np.sqrt(1000), rel=0.15)


def test_seeded_reproducibility():
    x = np.random.default_rng(4).normal(size=60)
    assert stats.mean_ci(x, seed=7) == stats.mean_ci(x, seed=7)
    assert stats.mean_ci(x, seed=7) != stats.mean_ci(x, seed=8)


def test_constant_data_and_nans():
    est = stats.mean_ci([1.0] * 20)
    assert (est.value, est.low, est.high) == (1.0, 1.0, 1.0)
    est = stats.mean_ci([1.0, np.nan, 3.0])  # NaN dropped
    assert est.value == 2.0 and est.n == 2
    assert np.isnan(stats.mean_ci([np.nan, 1.0]).value)  # one observation cannot be resampled
    assert stats.NAN.fmt() == "n/a"


def test_ratio_ci():
    est = stats.ratio_ci([2.0, 2.0, 2.0], [1.0, 1.0, 1.0])
    assert (est.value, est.low, est.high) == (2.0, 2.0, 2.0)
    rng = np.random.default_rng(6)
    x, y = rng.normal(3, 0.3, 200), rng.normal(2, 0.2, 200)
    est = stats.ratio_ci(x, y)
    assert est.value == pytest.approx(x.mean() / y.mean())
    assert est.low < est.value < est.high
    # Delta method: sd of the ratio ≈ 1.5 * sqrt((0.1)^2 + (0.1)^2) / sqrt(200) = 0.015, so the 95% CI is
    # about 0.059 wide.
    assert est.high - est.low == pytest.approx(2 * 1.96 * 1.5 * np.sqrt(0.02 / 200), rel=0.2)


def test_mean_band():
    x = np.array([[0.0, 1.0, 2.0], [2.0, 3.0, 4.0]])
    mean, low, high = summary.mean_band(x)
    np.testing.assert_allclose(mean, [1.0, 2.0, 3.0])
    assert np.all(low <= mean) and np.all(mean <= high)
    assert np.all(low >= x.min(axis=0)) and np.all(high <= x.max(axis=0))


def test_bad_confidence():
    with pytest.raises(ValueError, match="confidence"):
        stats.mean_ci([1, 2, 3], confidence=95)


def _seeded_pairs(n=40):
    """Two variants' per-training values that share a large per-seed effect, indexed by seed."""
    import pandas as pd

    rng = np.random.default_rng(8)
    shared = rng.normal(0, 1.0, n)
    x = pd.Series(3.3 + shared + rng.normal(0, 0.1, n), index=pd.RangeIndex(n, name="seed"))
    y = pd.Series(3.0 + shared + rng.normal(0, 0.1, n), index=pd.RangeIndex(n, name="seed"))
    return x, y


def test_paired_difference_is_scipys_bootstrap_of_the_differences():
    import scipy.stats

    from aqrr.study import paired

    x, y = _seeded_pairs()
    got = paired.difference(x, y, n_resamples=1999, seed=3)
    d = (x - y).to_numpy()
    want = scipy.stats.bootstrap(
        (d,), np.mean, n_resamples=1999, method="percentile", rng=np.random.default_rng(3)
    )
    assert got.est.value == pytest.approx(d.mean())
    assert (got.est.low, got.est.high) == (want.confidence_interval.low, want.confidence_interval.high)
    assert got.est.n == 40
    np.testing.assert_array_equal(np.sort(got.dist), np.sort(want.bootstrap_distribution))
    # The shared per-seed effect cancels in the pairs: the paired interval is far narrower than the
    # unpaired one of the same difference of means.
    unpaired = stats.bootstrap_ci([x, y], lambda a, b, axis=-1: a.mean(axis) - b.mean(axis), seed=3)
    assert got.est.high - got.est.low < (unpaired.high - unpaired.low) / 5


def test_paired_ratio_is_scipys_paired_bootstrap():
    import scipy.stats

    from aqrr.study import paired

    x, y = _seeded_pairs()
    got = paired.ratio_pct(x, y, n_resamples=999, seed=5)
    want = scipy.stats.bootstrap(
        (x.to_numpy(), y.to_numpy()),
        lambda a, b, axis: 100 * (a.mean(axis) / b.mean(axis) - 1),
        paired=True,
        vectorized=True,
        n_resamples=999,
        method="percentile",
        rng=np.random.default_rng(5),
    )
    assert got.est.value == pytest.approx(100 * (x.mean() / y.mean() - 1))
    assert (got.est.low, got.est.high) == (want.confidence_interval.low, want.confidence_interval.high)


def test_paired_p_value_agrees_with_the_interval():
    from aqrr.study import paired

    x, y = _seeded_pairs()
    est = paired.difference(x, y, n_resamples=1999)
    assert est.side(0.0) == 1 and est.p(0.0) < 0.05
    # A null value at the interval's edge has a p near 0.05; one at its centre a p near 1.
    assert est.p(est.est.low) == pytest.approx(0.05, abs=0.005)
    assert est.p(est.est.value) > 0.9
    again = paired.difference(x, y, n_resamples=1999)  # seeded: the same every time
    assert again.est == est.est and np.array_equal(again.dist, est.dist)
