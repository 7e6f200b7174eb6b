"""Per-training measures beside `aqrr.evaluation.summary.per_training`'s, for the reports only.

`summary.per_training` (the train stage's summary) gives the paper's literal figures: means over all of
a training's last episodes, whatever their outcome. A training that collides early has short episodes, so
its literal average steps look efficient; the measures here separate outcome from efficiency:

- ``success_steps``: mean steps of the last episodes that reached the goal (NaN where none did), and
  ``successes``, how many did (``success`` in `summary.per_training` is their share);
- ``reward_per_step_pooled``: the last episodes' total return over their total steps. The paper's reward per
  step (``average_reward_per_step``) is the mean of per-episode ratios, where an early collision (-1 over 3
  steps) weighs as much as a long episode; the ratio of sums weighs each step alike. The reports give both;
- ``success_return_std``: the std of the returns of the last episodes that reached the goal (NaN with fewer
  than two): stability without the mix of successes and failures, whose std falls as the success rate rises;
- ``episodes_to_streak``: the testable analogue of the paper's "average time" (Formula 12, the time until
  the agent reaches the target): the number of episodes a training takes until it has reached the goal in
  `STREAK` consecutive episodes, the episode that completes the run counted. A training that never does is
  *censored* at its episode count (the horizon, 100 in the study), with ``streak_censored`` True, so a mean
  over trainings is a restricted mean: a lower bound on the uncensored one, and a difference between two
  variants is pulled towards 0 where many trainings are censored.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

from aqrr.evaluation import summary

STREAK = 5
"""Consecutive successful episodes the time analogue waits for."""


def episodes_to_streak(success, streak: int = STREAK) -> tuple[int, bool]:
    """(episodes until the first run of ``streak`` successes ends, censored): the 1-based position of the
    episode that completes the first such run, or (number of episodes, True) where there is none."""
    s = np.asarray(success, dtype=bool)
    if s.size >= streak:
        runs = np.convolve(s.astype(int), np.ones(streak, int), mode="valid")
        hit = np.flatnonzero(runs == streak)
        if hit.size:
            return int(hit[0] + streak), False
    return int(s.size), True


def per_training(episodes: pd.DataFrame, last: int = 10, streak: int = STREAK) -> pd.DataFrame:
    """`summary.per_training`'s columns, unchanged, and after them ``success_steps``,
    ``reward_per_step_pooled``, ``success_return_std``, ``successes``, ``episodes_to_streak`` and
    ``streak_censored`` (see the module's docstring). One row per seed."""
    base = summary.per_training(episodes, last)
    ep = episodes.sort_values(["seed", "episode"])
    tail = ep.groupby("seed", group_keys=False).tail(last)
    won = tail[tail["success"].astype(bool)]
    streaks = {
        seed: episodes_to_streak(g["success"].to_numpy(), streak) for seed, g in ep.groupby("seed", sort=True)
    }
    extra = pd.DataFrame(
        {
            "success_steps": won.groupby("seed")["steps"].mean(),
            "reward_per_step_pooled": tail.groupby("seed")["return"].sum()
            / tail.groupby("seed")["steps"].sum().clip(lower=1),
            "success_return_std": won.groupby("seed")["return"]
            .std(ddof=0)
            .where(won.groupby("seed")["return"].count() >= 2),
            "successes": tail.groupby("seed")["success"].sum().astype(int),
            "episodes_to_streak": pd.Series({k: v[0] for k, v in streaks.items()}, dtype=float),
            "streak_censored": pd.Series({k: v[1] for k, v in streaks.items()}, dtype=bool),
        }
    )
    return base.join(extra.reindex(base.index))


def per_training_greedy(eval_table: pd.DataFrame) -> pd.DataFrame:
    """Per seed: the share of evaluation maps reached and the mean optimality ratio where reached."""
    g = eval_table.groupby("seed")
    return pd.DataFrame(
        {
            "greedy_success": g["success"].mean().astype(float),
            "greedy_optimality": g["optimality_ratio"].mean(),
        }
    )


def load_cell(path: Path, last: int) -> tuple[pd.DataFrame, dict, int, pd.DataFrame | None]:
    """(per-training frame, timing, evaluation maps per training, evaluation table) of one finished sweep
    cell (docs/sweep.md): `per_training` joined with `per_training_greedy` where the cell was evaluated."""
    from aqrr.learning.rundir import SWEEP_MARKER, RunDir

    d = RunDir(path)
    if not (path / SWEEP_MARKER).is_file():
        raise FileNotFoundError(f"no finished cell at {path} (no {SWEEP_MARKER}); run its sweep first")
    frame, maps, table = per_training(d.read_episodes(), last), 0, None
    if d.has_eval():
        table = d.read_eval()[0]
        frame = frame.join(per_training_greedy(table))
        maps = int(table.groupby("seed")["map_seed"].nunique().max())
    m = json.loads((path / SWEEP_MARKER).read_text())
    timing = {
        # A group's cells share its training's time (aqrr.sweep.groups): each counts its share.
        "cell_s": float(m.get("train_s", np.nan)) / m.get("group_size", 1) + float(m.get("eval_s", np.nan)),
        "started": float(m.get("started_at", np.nan)),
        "finished": float(m.get("finished_at", np.nan)),
    }
    return frame, timing, maps, table
