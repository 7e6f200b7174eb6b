"""Paired comparisons of two variants over seeds, their bootstrap p-values, and the Holm correction.

Seed s gives every variant of a scenario the same initial network and the same sequence of maps, so two
variants' trainings come in pairs, one per seed. A paired comparison resamples seeds and keeps each pair
together: it removes the between-seed variation both variants share, which an unpaired bootstrap
(`aqrr.study.stats`) counts as noise.

Conventions (as in `aqrr.study.stats`): percentile bootstrap intervals from ``scipy.stats.bootstrap`` with
a seeded generator; a pair is used only where both variants have a value (NaN drops the pair, and the
estimate's ``n`` is the number of pairs left); with fewer than two pairs the estimate is NaN.

The p-value of a comparison against a null value θ0 is the two-sided percentile-bootstrap p read off the
same resamples as the interval, 2 · min(P(θ* ≤ θ0), P(θ* ≥ θ0)), each share counted as (1 + k) / (1 + B)
over the B resamples so that no p is 0, and capped at 1. It is the smallest α at which the percentile
interval of level 1 - α would exclude θ0, so "the 95% CI excludes θ0" and "p < 0.05" agree up to the
interval's interpolation between resamples.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
import scipy.stats

from aqrr.study import stats

ALPHA = 0.05
"""The family-wise error rate of the Holm correction."""


@dataclass(frozen=True)
class Paired:
    """A paired estimate: the statistic on the pairs with its CI (``est.n`` = pairs) and the bootstrap
    distribution the CI and the p-values come from."""

    est: stats.Estimate
    dist: np.ndarray = field(default_factory=lambda: np.empty(0), repr=False, compare=False)

    @property
    def ok(self) -> bool:
        return not np.isnan(self.est.value)

    def p(self, null: float = 0.0) -> float:
        """Two-sided percentile-bootstrap p-value of the null value ``null`` (NaN without an estimate)."""
        return bootstrap_p(self.dist, null) if self.ok else float("nan")

    def p_one_sided(self, null: float, above: bool) -> float:
        """One-sided percentile-bootstrap p of H0: θ ≤ null (``above``, the alternative θ > null) or of
        H0: θ ≥ null (the alternative θ < null), (1 + k) / (1 + B) with k the resamples on H0's side."""
        return one_sided_p(self.dist, null, above) if self.ok else float("nan")

    def tost_p(self, margin: float) -> float:
        """The TOST p of equivalence within ±``margin``: the larger of the two one-sided p-values of
        H0: θ ≤ -margin and H0: θ ≥ +margin. Below α exactly when the (1 - 2α) percentile interval lies
        inside (-margin, +margin)."""
        if not self.ok or not margin > 0:
            return float("nan")
        return max(self.p_one_sided(-margin, True), self.p_one_sided(margin, False))

    def side(self, null: float = 0.0) -> int:
        """+1 where the CI lies above ``null``, -1 where below, 0 where it contains it (or is NaN)."""
        if not self.ok:
            return 0
        return 1 if self.est.low > null else (-1 if self.est.high < null else 0)

    def fmt(self, digits: int = 3, unit: str = "") -> str:
        """'+0.066 [+0.058, +0.074] (100 pairs)': signed, since it is a difference."""
        if not self.ok:
            return f"n/a ({self.est.n} pairs)"
        e, d = self.est, digits
        return f"{e.value:+.{d}f}{unit} [{e.low:+.{d}f}, {e.high:+.{d}f}] ({e.n} pairs)"


NAN = Paired(stats.NAN)


def bootstrap_p(dist: np.ndarray, null: float = 0.0) -> float:
    """2 · min(P(θ* ≤ null), P(θ* ≥ null)) over the resamples ``dist``, each as (1 + k) / (1 + B), capped
    at 1 (see the module's docstring)."""
    d = np.asarray(dist, dtype=float)
    d = d[~np.isnan(d)]
    if not d.size:
        return float("nan")
    below = (1 + np.count_nonzero(d <= null)) / (1 + d.size)
    above = (1 + np.count_nonzero(d >= null)) / (1 + d.size)
    return float(min(1.0, 2 * min(below, above)))


def one_sided_p(dist: np.ndarray, null: float, above: bool) -> float:
    """(1 + k) / (1 + B): k the resamples at or below ``null`` where the alternative is θ > null
    (``above``), at or above it where the alternative is θ < null."""
    d = np.asarray(dist, dtype=float)
    d = d[~np.isnan(d)]
    if not d.size:
        return float("nan")
    k = np.count_nonzero(d <= null) if above else np.count_nonzero(d >= null)
    return float((1 + k) / (1 + d.size))


def pairs(x: pd.Series, y: pd.Series) -> tuple[np.ndarray, np.ndarray]:
    """The values of x and y on the seeds (index) both have, with neither NaN, in seed order."""
    both = pd.concat({"x": x.astype(float), "y": y.astype(float)}, axis=1, join="inner").dropna()
    both = both.sort_index()
    return both["x"].to_numpy(), both["y"].to_numpy()


def _bootstrap(
    samples: tuple[np.ndarray, ...],
    statistic: Callable[..., np.ndarray],
    *,
    confidence: float,
    n_resamples: int,
    seed: int,
) -> Paired:
    n = samples[0].size
    if n < 2:
        return Paired(stats.Estimate(float("nan"), float("nan"), float("nan"), n))
    res = scipy.stats.bootstrap(
        samples,
        statistic,
        n_resamples=n_resamples,
        batch=max(1, min(n_resamples, 10_000_000 // n)),
        vectorized=True,
        paired=len(samples) > 1,
        axis=-1,
        confidence_level=confidence,
        method="percentile",
        rng=np.random.default_rng(seed),
    )
    value = float(statistic(*samples, axis=-1))
    ci = res.confidence_interval
    return Paired(
        stats.Estimate(value, float(ci.low), float(ci.high), n), np.asarray(res.bootstrap_distribution)
    )


def difference(
    x: pd.Series,
    y: pd.Series,
    *,
    confidence: float = stats.CONFIDENCE,
    n_resamples: int = stats.N_RESAMPLES,
    seed: int = 0,
) -> Paired:
    """Mean over seeds of the per-seed difference x - y (per-training values indexed by seed), with a
    bootstrap CI that resamples the differences, i.e. the seeds with their pairs kept."""
    a, b = pairs(x, y)
    return _bootstrap((a - b,), _mean, confidence=confidence, n_resamples=n_resamples, seed=seed)


def ratio_pct(
    x: pd.Series,
    y: pd.Series,
    *,
    confidence: float = stats.CONFIDENCE,
    n_resamples: int = stats.N_RESAMPLES,
    seed: int = 0,
) -> Paired:
    """100 · (mean x / mean y - 1) over the seeds both have, with a bootstrap CI that resamples seeds and
    keeps each seed's x and y together (the paired form of `stats.ratio_ci`)."""
    a, b = pairs(x, y)
    return _bootstrap((a, b), _pct, confidence=confidence, n_resamples=n_resamples, seed=seed)


def _mean(d, axis=-1):
    return np.mean(d, axis=axis)


def _pct(a, b, axis=-1):
    return 100 * (np.mean(a, axis=axis) / np.mean(b, axis=axis) - 1)


def holm(pvalues: Sequence[float]) -> np.ndarray:
    """Holm's step-down adjusted p-values (NaN stays NaN and is not counted among the m tests): sorted
    ascending, the i-th of m becomes max over j <= i of min(1, (m - j + 1) p_(j)). A hypothesis is
    rejected at family-wise level α where its adjusted p is below α."""
    p = np.asarray(pvalues, dtype=float)
    out = np.full(p.shape, np.nan)
    idx = np.flatnonzero(~np.isnan(p))
    if not idx.size:
        return out
    order = idx[np.argsort(p[idx], kind="stable")]
    m = order.size
    scaled = np.minimum(1.0, (m - np.arange(m)) * p[order])
    out[order] = np.maximum.accumulate(scaled)
    return out
