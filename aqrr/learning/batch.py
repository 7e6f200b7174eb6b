"""A training's batch: its settings and their rows (`Training`), and how the batch's rows become each
setting's result and run directory (`settle`).

A row is a (setting, seed) pair. One setting's rows are its seeds; a population's settings may differ in the
per-row fields (aqrr.learning.rows) and train as one batch. aqrr.learning.loop trains a batch; `settle`
splits what it gives by setting, so that each setting's result and files are what it gives trained alone.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from aqrr.errors import ConfigError
from aqrr.learning.config import Config
from aqrr.learning.nets import unflatten
from aqrr.learning.rows import Rows
from aqrr.learning.rundir import RunDir
from aqrr.world import ENV_ID


@dataclass(frozen=True)
class Setting:
    """One setting of a training: its config, its seeds, and its run directory when it writes one."""

    cfg: Config
    seeds: tuple[int, ...]
    out: Path | None = None
    trace_seeds: tuple[int, ...] = ()
    trace_episodes: tuple[int, ...] = ()
    """The (seed, episode) pairs whose trajectories traces.json keeps."""


@dataclass(frozen=True)
class Training:
    """One training's inputs, as aqrr.learning.training.train checked them: every seed of every setting
    trained for its cfg.episodes episodes of `scenario`, each setting's files written into its `out` when
    given, the checkpoint into `state` (a population's: its first setting's run directory).
    `stop_after_checkpoints` and `max_steps` cut it short (tests, benchmarks); `keep_checkpoint` keeps the
    checkpoint of a finished run, which is otherwise removed."""

    settings: tuple[Setting, ...]
    scenario: str = "fixed"
    state: Path | None = None
    device: str = "cpu"
    resume: bool = False
    env_id: str = ENV_ID
    stop_after_checkpoints: int | None = None
    max_steps: int | None = None
    keep_checkpoint: bool = False

    @property
    def cfg(self) -> Config:
        """The first setting's config: the structural fields, which every row shares."""
        return self.settings[0].cfg

    @property
    def seeds(self) -> list[int]:
        """Each row's seed, setting by setting."""
        return [seed for s in self.settings for seed in s.seeds]

    @property
    def row_setting(self) -> np.ndarray:
        """Each row's setting (an index into `settings`)."""
        return np.repeat(np.arange(len(self.settings)), [len(s.seeds) for s in self.settings])

    def rows(self) -> Rows:
        return Rows([s.cfg for s in self.settings for _ in s.seeds])

    @property
    def rundir(self) -> RunDir | None:
        """Where the checkpoint goes."""
        return None if self.state is None else RunDir(self.state)

    def setting_record(self, i: int) -> dict:
        """Setting i's config.json, as that setting trained alone writes it."""
        s = self.settings[i]
        return run_record(s.cfg, list(s.seeds), self.scenario, self.env_id, self.device)

    def run_record(self) -> dict:
        """What a checkpoint is checked against: one setting's record, or a population's list of them."""
        if len(self.settings) == 1:
            return self.setting_record(0)
        return {"population": [self.setting_record(i) for i in range(len(self.settings))]}

    def take_rows(self, lo: int, hi: int, state: Path | None) -> Training:
        """Rows lo..hi-1 as a training of their own (a worker's share), writing no run directory of a
        setting: only its checkpoint, into `state`."""
        settings, at = [], 0
        for s in self.settings:
            seeds = s.seeds[max(lo - at, 0) : max(hi - at, 0)]
            if seeds:
                settings.append(dataclasses.replace(s, seeds=seeds, out=None))
            at += len(s.seeds)
        return dataclasses.replace(self, settings=tuple(settings), state=state, keep_checkpoint=True)

    @property
    def label(self) -> str:
        return progress_label(self.scenario, self.env_id)


@dataclass
class TrainResult:
    """One setting's result."""

    run_dir: Path | None
    episodes: pd.DataFrame
    metrics: dict
    weights: list[torch.Tensor]
    traces: list[dict]


@dataclass
class RowsResult:
    """A batch's result row by row, before `settle` splits it by setting: episodes and traces with a "row"
    column (key), each row's final online net `flat` [E, P] and, per row [E], the lockstep step it finished
    at (or the last step, if it did not finish), its gradient steps and its target-cache net-rows."""

    episodes: pd.DataFrame
    flat: torch.Tensor
    traces: list[dict]
    lockstep: np.ndarray
    grad_steps: np.ndarray
    cache_rows: np.ndarray
    elapsed: float
    finished: bool
    dims: tuple[int, int]
    """The env's observation and action sizes."""


def check_out(out: Path | None, what: str = "--out", file: bool = False) -> None:
    """A directory (or, with file=True, a file) we may create or write: the nearest existing of it (for a
    file, of its parents) must be a directory."""
    if out is None:
        return
    for p in out.parents if file else (out, *out.parents):
        if p.exists():
            if not p.is_dir():
                raise ConfigError(f"{what} {out}: {p} is a file, not a directory")
            return


def run_record(cfg: Config, seeds, scenario: str, env_id: str, device: str) -> dict:
    """What defines a run: config.json, and what --resume checks a checkpoint against."""
    return {"config": cfg.to_dict(), "seeds": seeds, "scenario": scenario, "env_id": env_id, "device": device}


def refuse_other_run(saved: dict, run: dict, out: Path) -> None:
    """--resume continues only the run it was started as: name the fields of `run` that `saved` differs in."""
    if saved != run:
        diff = sorted(k for k in run if saved.get(k) != run[k])
        if "config" in diff:
            diff += [k for k in run["config"] if saved.get("config", {}).get(k) != run["config"][k]]
        raise ConfigError(f"--resume: {out} holds a run with a different setup ({', '.join(diff)})")


def progress_label(scenario: str, env_id: str) -> str:
    """What a progress bar names: the scenario on the path-planning env, else the env (a scenario means
    nothing to CartPole)."""
    return scenario if env_id == ENV_ID else env_id


def settle(job: Training, res: RowsResult) -> list[TrainResult]:
    """Each setting's result from the batch's rows, and its run directory's training files when it has one:
    the files, and their bits, that the setting trained alone writes (the wall-clock fields aside). The
    checkpoint goes unless the run was cut short or job.keep_checkpoint."""
    out, row_setting = [], job.row_setting
    obs_dim, n_actions = res.dims
    sizes = (obs_dim, *job.cfg.hidden, n_actions)
    for i, setting in enumerate(job.settings):
        idx = np.flatnonzero(row_setting == i)
        seeds, mine = list(setting.seeds), set(idx.tolist())
        episodes = res.episodes[res.episodes["row"].isin(idx)].drop(columns="row")
        episodes = episodes.sort_values(["seed", "episode"]).reset_index(drop=True)
        weights = unflatten(res.flat[torch.from_numpy(idx)], sizes)
        traces = sorted(
            ({k: v for k, v in t.items() if k != "row"} for t in res.traces if t["row"] in mine),
            key=lambda t: (seeds.index(t["seed"]), t["episode"]),
        )
        metrics = summarise(
            episodes,
            res.elapsed,
            int(res.lockstep[idx].max()),
            int(res.grad_steps[idx].sum()),
            len(idx),
            int(res.cache_rows[idx].sum()),
            rows_in_batch=len(row_setting),
        )
        if setting.out is not None:
            rundir = RunDir(setting.out)
            write_outputs(rundir, episodes, weights, traces, metrics, seeds, setting.cfg, obs_dim, n_actions)
        out.append(TrainResult(setting.out, episodes, metrics, weights, traces))
    if job.rundir is not None and res.finished and not job.keep_checkpoint:
        job.rundir.clear_checkpoints()
    return out


def write_outputs(rundir: RunDir, episodes, weights, traces, metrics, seeds, cfg, obs_dim, n_actions) -> None:
    rundir.write_episodes(episodes)
    rundir.write_weights(seeds, cfg.to_dict(), obs_dim, n_actions, weights)
    rundir.write_traces(traces)
    rundir.write_metrics(metrics)


def summarise(
    episodes: pd.DataFrame,
    elapsed: float,
    lockstep_steps: int,
    gradient_steps: int,
    E: int,
    cache_rows: int,
    rows_in_batch: int | None = None,
) -> dict:
    """A setting's metrics.json. Its wall time is its batch's; per training, over the batch's rows (a
    population's settings share the time)."""
    last = episodes[episodes["episode"] >= episodes["episode"].max() - 9]
    return {
        "n_seeds": E,
        "episodes": int(episodes["episode"].max()) + 1 if len(episodes) else 0,
        "wall_time_s": elapsed,
        "wall_time_per_training_s": elapsed / (rows_in_batch or E),
        "lockstep_steps": lockstep_steps,
        "env_steps": int(episodes["steps"].sum()),
        "gradient_steps": gradient_steps,
        "target_cache_rows": cache_rows,
        "last10_return_mean": float(last["return"].mean()),
        "last10_steps_mean": float(last["steps"].mean()),
        "last10_reward_per_step_mean": float((last["return"] / last["steps"]).mean()),
        "last10_success_rate": float(last["success"].mean()),
        "last10_collision_rate": float(last["collision"].mean()),
    }
