"""Interval estimates for the study: means, IQMs and probabilities of improvement with bootstrap CIs.

Everything goes through ``scipy.stats.bootstrap`` with a seeded generator, so a report is reproducible.
rliable would cover the same ground but ignores its seed and does not import beside pandas 3.

Conventions:
- CIs are percentile bootstrap intervals (95% by default). BCa is undefined when every value is equal
  (a success rate of 1.0 over all seeds is common here); percentile intervals stay defined.
- "Stratified" means every stratum (a scenario) is resampled on its own and the statistic is computed on
  the pooled resample, as in Agarwal et al. (2021). "Clustered" (`cluster_ci`) means whole groups of
  dependent observations (a training's episodes on many maps) are resampled, not the observations.
- NaN values are dropped before anything is computed (an optimality ratio is NaN for a failed episode).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import scipy.stats

from aqrr.evaluation.summary import CONFIDENCE

N_RESAMPLES = 5000


@dataclass(frozen=True)
class Estimate:
    """A point estimate with its confidence interval [low, high] and the sample size it came from."""

    value: float
    low: float
    high: float
    n: int

    def fmt(self, digits: int = 3) -> str:
        """'0.105 [0.101, 0.109]' -- the form every table in the report uses."""
        if np.isnan(self.value):
            return "n/a"
        return f"{self.value:.{digits}f} [{self.low:.{digits}f}, {self.high:.{digits}f}]"

    def __str__(self) -> str:
        return self.fmt()

    def contains(self, x: float) -> bool:
        return bool(self.low <= x <= self.high)


NAN = Estimate(float("nan"), float("nan"), float("nan"), 0)


def _clean(x) -> np.ndarray:
    a = np.asarray(x, dtype=float).ravel()
    return a[~np.isnan(a)]


def bootstrap_ci(
    samples: Sequence,
    statistic: Callable[..., np.ndarray],
    *,
    confidence: float = CONFIDENCE,
    n_resamples: int = N_RESAMPLES,
    seed: int = 0,
) -> Estimate:
    """Percentile bootstrap CI of ``statistic(*samples, axis=-1)``, each sample resampled independently.

    ``statistic`` must be vectorised: it receives arrays with the resamples on the leading axes and the
    observations on the last axis. Samples with fewer than two observations are dropped (scipy cannot
    resample them); with none left the result is NaN.
    """
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    clean = [_clean(s) for s in samples]
    clean = [s for s in clean if s.size >= 2]
    if not clean:
        return NAN
    value = float(statistic(*clean, axis=-1))
    n = int(sum(s.size for s in clean))
    # Keep each vectorised call near 1e7 numbers so a 10,000-observation pool fits in memory.
    batch = max(1, min(n_resamples, 10_000_000 // n))
    res = scipy.stats.bootstrap(
        tuple(clean),
        statistic,
        n_resamples=n_resamples,
        batch=batch,
        vectorized=True,
        paired=False,
        axis=-1,
        confidence_level=confidence,
        method="percentile",
        rng=np.random.default_rng(seed),
    )
    return Estimate(value, float(res.confidence_interval.low), float(res.confidence_interval.high), n)


def _pooled(*samples):
    # scipy hands every stratum with the same leading (resample) axes; join them along the observations.
    return np.concatenate(samples, axis=-1)


def _mean(*samples, axis=-1):
    return np.mean(_pooled(*samples), axis=-1)


def _iqm(*samples, axis=-1):
    return scipy.stats.trim_mean(_pooled(*samples), 0.25, axis=-1)


def mean_ci(x, **kw) -> Estimate:
    """Mean of ``x`` with a bootstrap CI (one stratum)."""
    return bootstrap_ci([x], _mean, **kw)


def iqm(x) -> float:
    """Interquartile mean: the mean of the middle 50% (scipy's trim_mean with 25% cut from each end)."""
    a = _clean(x)
    return float(scipy.stats.trim_mean(a, 0.25)) if a.size else float("nan")


def iqm_ci(strata: Sequence, **kw) -> Estimate:
    """IQM of the pooled strata with a stratified bootstrap CI. Pass ``[x]`` for a single stratum."""
    return bootstrap_ci(list(strata), _iqm, **kw)


def cluster_ci(
    groups: Sequence,
    statistic: Callable[[np.ndarray], float],
    *,
    confidence: float = CONFIDENCE,
    n_resamples: int = N_RESAMPLES,
    seed: int = 0,
) -> Estimate:
    """``statistic`` of the pooled groups with a percentile bootstrap CI that resamples whole groups.

    For observations that come in dependent groups, e.g. one training's greedy episodes on every evaluation
    map: resampling the episodes one by one would treat a training's hundred episodes as a hundred
    independent draws and give too narrow an interval. Here the unit of resampling is the group (the
    training), as for every other interval in the report. ``statistic`` takes one 1-D array. Empty groups
    (after dropping NaN) are left out; with fewer than two left the result is NaN.
    """
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    clean = [g for g in (_clean(g) for g in groups) if g.size]
    if len(clean) < 2:
        return NAN

    def stat(picked):  # one resample of group indices (scipy calls it once per resample)
        return statistic(np.concatenate([clean[int(k)] for k in picked]))

    res = scipy.stats.bootstrap(
        (np.arange(len(clean)),),
        stat,
        n_resamples=n_resamples,
        vectorized=False,
        confidence_level=confidence,
        method="percentile",
        rng=np.random.default_rng(seed),
    )
    value = float(statistic(np.concatenate(clean)))
    n = int(sum(g.size for g in clean))
    return Estimate(value, float(res.confidence_interval.low), float(res.confidence_interval.high), n)


def prob_improvement(x, y) -> float:
    """P(X > Y) for one draw from each sample, counting ties as 1/2 (the Mann-Whitney U statistic / nm)."""
    x, y = _clean(x), _clean(y)
    if not x.size or not y.size:
        return float("nan")
    return float(_poi(x, y))


def _poi(x, y, axis=-1):
    # Ranks of the pooled sample give U = (sum of x's midranks) - n(n+1)/2; midranks make a tie count 1/2.
    n, m = x.shape[-1], y.shape[-1]
    ranks = scipy.stats.rankdata(np.concatenate([x, y], axis=-1), axis=-1)
    u = ranks[..., :n].sum(axis=-1) - n * (n + 1) / 2
    return u / (n * m)


def prob_improvement_ci(pairs: Sequence[tuple], **kw) -> Estimate:
    """P(X > Y) averaged over strata, with a stratified bootstrap CI.

    ``pairs`` is a list of (x, y) per stratum (e.g. one per scenario); every x and y is resampled on its
    own, and the statistic is the mean over strata of each stratum's P(X > Y), as rliable defines it.
    """
    pairs = [(_clean(x), _clean(y)) for x, y in pairs]
    pairs = [(x, y) for x, y in pairs if x.size >= 2 and y.size >= 2]
    if not pairs:
        return NAN
    flat = [a for xy in pairs for a in xy]

    def stat(*s, axis=-1):
        return np.mean([_poi(s[2 * i], s[2 * i + 1]) for i in range(len(pairs))], axis=0)

    value = float(np.mean([_poi(x, y) for x, y in pairs]))
    est = bootstrap_ci(flat, stat, **kw)
    return Estimate(value, est.low, est.high, est.n)


def ratio_ci(x, y, **kw) -> Estimate:
    """mean(x) / mean(y) with a bootstrap CI, x and y resampled independently (e.g. variant vs DDQN)."""

    def stat(a, b, axis=-1):
        return np.mean(a, axis=-1) / np.mean(b, axis=-1)

    return bootstrap_ci([x, y], stat, **kw)
