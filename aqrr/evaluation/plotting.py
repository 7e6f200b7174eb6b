"""The figures the train notebook and the report share: learning curves and paths on a map, drawn onto a
given axis (the report's own figures of a whole study are in aqrr.study.reproduction.figures).

Only the object-oriented matplotlib API is used on the axes, as in aqrr.world.render.
"""

from __future__ import annotations

import numpy as np

from aqrr.evaluation.summary import mean_band
from aqrr.learning import variants


def plot_learning_curves(ax, runs: dict, seed: int = 0, n_resamples: int = 2000):
    """Return per episode: mean over seeds with a 95% bootstrap band, one line per variant (Figs. 6/9)."""
    for v, episodes in runs.items():
        wide = episodes.pivot(index="seed", columns="episode", values="return").to_numpy()
        mean, low, high = mean_band(wide, seed=seed, n_resamples=n_resamples)
        x = np.arange(wide.shape[1])
        ax.plot(x, mean, color=variants.color(v), label=variants.label(v), lw=1.3)
        ax.fill_between(x, low, high, color=variants.color(v), alpha=0.2, lw=0)
    ax.set_xlabel("episode")
    ax.set_ylabel("return (sum of rewards)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return ax


def shortest(m) -> tuple[float, np.ndarray]:
    from aqrr.world.geometry import shortest_path
    from aqrr.world.maps import ROBOT_RADIUS

    # The robot is a disc: its centre's shortest path keeps one radius away from every obstacle.
    length, waypoints = shortest_path(m.start, m.goal, m.obstacles, clearance=ROBOT_RADIUS)
    return float(length), np.asarray(waypoints, dtype=float)


def plot_paths_on_map(ax, m, paths: dict[str, np.ndarray], title: str | None = None):
    """One map, one path per variant, and the exact shortest path (dashed black)."""
    from aqrr.world.render import draw_map, draw_paths

    draw_map(ax, m)
    length, wp = shortest(m)
    ax.plot(wp[:, 0], wp[:, 1], "k--", lw=1, label=f"shortest ({length:.1f} m)")
    draw_paths(
        ax,
        list(paths.values()),
        labels=[variants.label(v) for v in paths],
        colors=[variants.color(v) for v in paths],
    )
    if title:
        ax.set_title(title, fontsize=9)
    return ax
