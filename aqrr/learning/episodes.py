"""Episode bookkeeping for a batch of seeds: each seed's running episode, the finished episodes' rows (the
columns of episodes.parquet) and the traced trajectories."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

EPISODE_COLUMNS = (
    "seed",
    "episode",
    "return",
    "steps",
    "success",
    "collision",
    "truncated",
    "path_length",
    "epsilon",
    "mean_loss",
    "mean_q",
    "wall_time",
)


class EpisodeBook:
    """Each seed's running episode (return, steps, path, loss, Q), the finished episodes' rows, and the
    traced trajectories. All state is [E] numpy arrays and plain values, so a checkpoint holds it as data."""

    def __init__(self, E: int, traced: dict[int, set[int]] | None = None):
        """`traced`: batch row -> the episodes of it whose trajectories are kept."""
        self.episode = np.zeros(E, np.int64)  # finished episodes
        self.ep_return = np.zeros(E)
        self.ep_steps = np.zeros(E, np.int64)
        self.ep_path = np.zeros(E)
        self.ep_loss = np.zeros(E)
        self.ep_loss_n = np.zeros(E, np.int64)
        self.ep_q = np.zeros(E)
        self.ep_start_step = np.zeros(E, np.int64)
        self.was_done = np.zeros(E, bool)  # the previous step ended an episode: this step is a reset step
        self.finished_at = np.zeros(E, np.int64)  # the lockstep step after a seed's last episode ended
        self.global_step = 0
        self.elapsed = 0.0
        self.checkpoint_level = 0
        self.rows: list[dict] = []
        self.traces: list[dict] = []
        self.open_traces: dict[int, dict] = {}  # batch index -> the trace being recorded
        self.traced = dict(traced or {})

    _SAVED = ("episode", "ep_return", "ep_steps", "ep_path", "ep_loss", "ep_loss_n", "ep_q", "ep_start_step")
    _SAVED += ("was_done", "finished_at", "global_step", "elapsed", "checkpoint_level", "rows", "traces")

    def state_dict(self) -> dict:
        # JSON has string keys only, and so do these checkpoints: open traces go as a list.
        return {**{k: getattr(self, k) for k in self._SAVED}, "open_traces": list(self.open_traces.items())}

    def load_state_dict(self, state: dict) -> None:
        for k in self._SAVED:
            setattr(self, k, state[k])
        self.open_traces = {int(e): tr for e, tr in state["open_traces"]}

    def add_step(self, live, reward, max_q) -> None:
        self.ep_return[live] += reward[live]
        self.ep_steps[live] += 1
        self.ep_q[live] += max_q[live]

    def add_move(self, env, live, prev_pos, new_pos, seeds) -> None:
        """Path length, and the positions of the traced (seed, episode) pairs under way."""
        self.ep_path[live] += np.linalg.norm(new_pos[live] - prev_pos[live], axis=1)
        for e, episodes in self.traced.items():
            if live[e] and int(self.episode[e]) in episodes:
                tr = self.open_traces.setdefault(e, self._new_trace(env, e, seeds[e], prev_pos[e]))
                tr["positions"].append([float(v) for v in new_pos[e]])

    def add_loss(self, learning, loss) -> None:
        self.ep_loss[learning] += loss[learning]
        self.ep_loss_n[learning] += 1

    def end_episodes(self, ended, seeds, info, terminated, truncated, epsilon, wall, has_positions) -> None:
        for e in np.flatnonzero(ended):
            self.rows.append(
                self._row(e, seeds[e], info, terminated, truncated, epsilon, wall, has_positions)
            )
            if e in self.open_traces:
                self.traces.append(self.open_traces.pop(e))
            self.episode[e] += 1
            self.ep_return[e] = self.ep_steps[e] = self.ep_path[e] = self.ep_loss[e] = self.ep_loss_n[e] = 0
            self.ep_q[e] = 0
            self.ep_start_step[e] = self.global_step + 1

    def _new_trace(self, env, e: int, seed: int, start_pos) -> dict:
        count = int(env.obstacle_counts[e])
        return {
            "seed": seed,
            "episode": int(self.episode[e]),
            "global_step_start": int(self.ep_start_step[e]),
            "map_seed": int(env.map_seeds[e]),
            "obstacles": env.obstacles[e, :count].tolist(),
            "start": [float(v) for v in env.starts[e]],
            "goal": [float(v) for v in env.goals[e]],
            "positions": [[float(v) for v in start_pos]],
            "row": e,
        }

    def _row(
        self, e: int, seed: int, info, terminated, truncated, epsilon, wall: float, has_positions
    ) -> dict:
        success = bool(np.asarray(info["success"])[e]) if "success" in info else False
        collision = bool(np.asarray(info["collision"])[e]) if "collision" in info else False
        n = self.ep_loss_n[e]
        return {
            "row": int(e),
            "seed": seed,
            "episode": int(self.episode[e]),
            "return": float(self.ep_return[e]),
            "steps": int(self.ep_steps[e]),
            "success": success,
            "collision": collision,
            "truncated": bool(truncated[e] and not terminated[e]),
            "path_length": float(self.ep_path[e]) if has_positions else math.nan,
            "epsilon": float(epsilon[e]),
            "mean_loss": float(self.ep_loss[e] / n) if n else math.nan,
            "mean_q": float(self.ep_q[e] / self.ep_steps[e]),
            "wall_time": wall,
        }

    def episodes(self) -> pd.DataFrame:
        """The finished episodes, with each one's batch row ("row") before the columns of episodes.parquet."""
        return pd.DataFrame(self.rows, columns=["row", *EPISODE_COLUMNS])
