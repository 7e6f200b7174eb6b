"""The train notebook's summary of one stage: per-training means of the last episodes and the learning
curve's band. The reports build on these (`aqrr.study.trainings`, the report's figures); they live here
because a train stage imports nothing of a study.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

CONFIDENCE = 0.95
"""The level of every interval, here and in the study."""


def _scipy_stats():
    """scipy.stats, imported on first use: `per_training` needs none of it, and the import took about
    1.7 s of every train stage's start on the AMD machine."""
    import scipy.stats

    return scipy.stats


def mean_band(x: np.ndarray, *, confidence: float = CONFIDENCE, n_resamples: int = 2000, seed: int = 0):
    """Per-column mean and percentile bootstrap band of a [seeds, T] array (learning-curve bands): every
    column's seeds resampled by ``scipy.stats.bootstrap``, all columns in one vectorised call.

    Returns (mean, low, high), each of shape [T]. With a single seed the band collapses onto the mean.
    """
    x = np.asarray(x, dtype=float)
    mean = np.nanmean(x, axis=0)
    if x.shape[0] < 2:
        return mean, mean.copy(), mean.copy()
    res = _scipy_stats().bootstrap(
        (x,),
        lambda a, axis: np.nanmean(a, axis=axis),
        n_resamples=n_resamples,
        batch=max(1, min(n_resamples, 10_000_000 // x.size)),
        vectorized=True,
        axis=0,
        confidence_level=confidence,
        method="percentile",
        rng=np.random.default_rng(seed),
    )
    return mean, res.confidence_interval.low, res.confidence_interval.high


def per_training(episodes: pd.DataFrame, last: int = 10) -> pd.DataFrame:
    """One row per training (seed): means over its last ``last`` episodes of return, steps, reward per step,
    and the standard deviation of its return there (the paper's "stability" in late training)."""
    ep = episodes.sort_values(["seed", "episode"])
    tail = ep.groupby("seed", group_keys=False).tail(last)
    tail = tail.assign(reward_per_step=tail["return"] / tail["steps"].clip(lower=1))
    g = tail.groupby("seed")
    return pd.DataFrame(
        {
            "average_return": g["return"].mean(),
            "average_steps": g["steps"].mean(),
            "average_reward_per_step": g["reward_per_step"].mean(),
            "return_std": g["return"].std(ddof=0),
            "success": g["success"].mean(),
        }
    )
