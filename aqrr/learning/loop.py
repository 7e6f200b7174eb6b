"""The training loop: every seed of a `Training` trained at once, in lockstep, on one vectorised env, in
this process.

`train_batch` reads top to bottom: set up (or resume), then per lockstep step act, step the env, stage and
store transitions, learn, book finished episodes and checkpoint; at the end write the run directory
(aqrr.learning.rundir). The bookkeeping lives in `EpisodeBook` (aqrr.learning.episodes), the checkpoint in
`save_checkpoint` and `resume_checkpoint`. The entry point that checks a training's inputs and may split it
over worker processes is aqrr.learning.training; this module imports neither it nor aqrr.learning.workers.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
import pandas as pd
import torch
from tqdm import tqdm

from aqrr.errors import ConfigError
from aqrr.learning.config import Config
from aqrr.learning.episodes import EpisodeBook
from aqrr.learning.learner import Learner
from aqrr.learning.replay import extra_fields
from aqrr.learning.rundir import CHECKPOINT, RunDir
from aqrr.learning.staging import EpisodeStager
from aqrr.world import ENV_ID

# What a checkpoint holds changes with the code; --resume refuses another format with a clear line instead of
# failing somewhere inside.
CHECKPOINT_FORMAT = 4


class StoppedEarly(RuntimeError):
    """Raised by train(stop_after_checkpoints=n): the run stopped as if killed right after a checkpoint."""


@dataclass(frozen=True)
class Training:
    """One training's inputs, as aqrr.learning.training.train checked them: every seed of `seeds` trained for
    cfg.episodes episodes of `scenario`, its files written into `out` when given. `stop_after_checkpoints`
    and `max_steps` cut it short (tests, benchmarks); `keep_checkpoint` keeps the checkpoint of a finished
    run, which is otherwise removed."""

    cfg: Config
    seeds: list[int]
    scenario: str = "fixed"
    out: Path | None = None
    device: str = "cpu"
    resume: bool = False
    trace_seeds: tuple = ()
    trace_episodes: tuple = ()
    env_id: str = ENV_ID
    stop_after_checkpoints: int | None = None
    max_steps: int | None = None
    keep_checkpoint: bool = False

    @property
    def rundir(self) -> RunDir | None:
        return None if self.out is None else RunDir(self.out)

    def run_record(self) -> dict:
        return run_record(self.cfg, self.seeds, self.scenario, self.env_id, self.device)

    @property
    def label(self) -> str:
        return progress_label(self.scenario, self.env_id)


@dataclass
class TrainResult:
    run_dir: Path | None
    episodes: pd.DataFrame
    metrics: dict
    weights: list[torch.Tensor]
    traces: list[dict]


# --- checks and setup ------------------------------------------------------------------------------------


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


def make_env(env_id: str, n_envs: int, scenario: str, cfg: Config):
    if env_id == ENV_ID:
        from aqrr.world.env import PathPlanningVectorEnv
        from aqrr.world.scenarios import scenario as get_scenario

        get_scenario(scenario)  # an unknown name: the one-line error
        return PathPlanningVectorEnv(
            num_envs=n_envs,
            scenario=scenario,
            max_episode_steps=cfg.max_episode_steps,
            collision_terminates=cfg.collision_terminates,
            progress_scale=cfg.progress_scale,
        )
    return gym.make_vec(
        env_id, num_envs=n_envs, vectorization_mode="sync", max_episode_steps=cfg.max_episode_steps
    )


def stager_options(cfg: Config) -> dict:
    """What the stager releases beyond the target's ingredients (aqrr.learning.replay.extra_fields)."""
    return {"immediate": "immediate" in extra_fields(cfg), "beta": cfg.beta}


def env_dims(env) -> tuple[int, int]:
    return int(np.prod(env.single_observation_space.shape)), int(env.single_action_space.n)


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


def keep_freed_memory() -> None:
    """Have glibc's malloc keep freed memory for reuse instead of handing it back to the OS.

    Every gradient step allocates and frees the same temporaries of a few MB. glibc maps blocks above an
    adaptive threshold afresh and trims the heap's free top, so a new process kept taking fresh pages and
    their page faults: a new worker's gradient step at E = 50 ran about 30% slower than the same step in a
    process that had trained before (whose thresholds had grown). Fixed thresholds (blocks under 32 MB from
    the heap, never trimmed below 1 GB) remove the difference. The setting is process-wide and stays after
    `train` returns; memory use grows only by the step's peak temporaries, and results do not change.
    Without glibc this does nothing."""
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c"))
        mallopt = libc.mallopt
    except (OSError, AttributeError, TypeError):
        return
    M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
    mallopt(M_MMAP_THRESHOLD, 32 << 20)  # glibc's largest allowed value
    mallopt(M_TRIM_THRESHOLD, 1 << 30)


# --- checkpoints -----------------------------------------------------------------------------------------


def save_checkpoint(rundir: RunDir, run: dict, learner: Learner, stager, book: EpisodeBook, env, obs) -> None:
    rundir.write_checkpoint(
        {
            "format": CHECKPOINT_FORMAT,
            "run": run,
            "learner": learner.state_dict(),
            "stager": stager.state_dict(),
            "book": book.state_dict(),
            "env": env.state_dict(),
            "obs": obs,
        }
    )


def resume_checkpoint(rundir: RunDir, run: dict, device, learner: Learner, stager, book: EpisodeBook, env):
    """Load the checkpoint in `rundir` into the given objects; returns the observations to continue from."""
    path = rundir / CHECKPOINT
    ckpt = rundir.read_checkpoint(device)
    if not isinstance(ckpt, dict) or ckpt.get("format", 1) != CHECKPOINT_FORMAT:
        found = ckpt.get("format", 1) if isinstance(ckpt, dict) else "unknown"
        raise ConfigError(
            f"--resume: {path} was written by another version of aqrr (checkpoint format {found}, this "
            f"version reads {CHECKPOINT_FORMAT}); train again without --resume"
        )
    refuse_other_run(ckpt["run"], run, rundir.path)
    learner.load_state_dict(ckpt["learner"])
    stager.load_state_dict(ckpt["stager"])
    book.load_state_dict(ckpt["book"])
    env.load_state_dict(ckpt["env"])
    return ckpt["obs"]


@dataclass
class _Parts:
    """What one batch's training is made of, as `_start` sets it up."""

    env: object
    learner: Learner
    stager: EpisodeStager
    book: EpisodeBook
    run: dict
    rundir: RunDir | None
    can_checkpoint: bool

    def checkpoint(self, obs) -> None:
        save_checkpoint(self.rundir, self.run, self.learner, self.stager, self.book, self.env, obs)


def _start(job: Training, on_episodes):
    """The env, learner, stager and book of a fresh run, or of the checkpointed one in the run directory on
    resume; returns them and the observations to start from. Writes config.json."""
    keep_freed_memory()
    cfg, seeds, rundir = job.cfg, job.seeds, job.rundir
    env = make_env(job.env_id, len(seeds), job.scenario, cfg)
    obs_dim, n_actions = env_dims(env)
    E = len(seeds)
    run = job.run_record()
    learner = Learner(cfg, seeds, obs_dim, n_actions, job.device)
    stager = EpisodeStager(
        E, cfg.max_episode_steps, obs_dim, cfg.n_step, cfg.gamma, cfg.redistribution, **stager_options(cfg)
    )
    traced = [seeds.index(s) for s in job.trace_seeds if s in seeds]
    book = EpisodeBook(E, traced, (int(e) for e in job.trace_episodes))
    parts = _Parts(env, learner, stager, book, run, rundir, rundir is not None and hasattr(env, "state_dict"))

    if job.resume and rundir is not None and rundir.has_checkpoint():
        if not parts.can_checkpoint:
            raise ConfigError(f"--resume: {job.env_id} writes no checkpoints")
        obs = resume_checkpoint(rundir, run, job.device, learner, stager, book, env)
        if on_episodes is not None:  # a worker tells its parent's progress bar what is done already
            on_episodes(int(book.episode.sum()))
    else:
        obs, _ = env.reset(seed=seeds)
    if rundir is not None:
        if not job.resume:
            rundir.clear_checkpoints()  # a later --resume can only continue this run
        rundir.write_config(run)
    return parts, obs


# --- the loop --------------------------------------------------------------------------------------------


def train_batch(job: Training, progress: bool = True, on_episodes=None) -> TrainResult:
    """Train every seed of `job` as one batch in this process; `on_episodes(n)` is told of every n episodes
    finished (a worker's progress, for its parent's bar).

    Writes, when job.out is given, the run directory's training files (aqrr.learning.rundir) and a
    checkpoint every `cfg.checkpoint_every` episodes. With job.resume a checkpoint in it is continued, and
    the result is identical to an uninterrupted run. Only the path-planning env checkpoints: others write
    no checkpoint and cannot resume."""
    p, obs = _start(job, on_episodes)
    return _run_loop(p, obs, job, progress, on_episodes)


def _run_loop(p: _Parts, obs, job: Training, progress: bool, on_episodes) -> TrainResult:
    """The lockstep loop over every seed of the batch until each has run cfg.episodes episodes."""
    cfg, seeds, max_steps, stop_after = job.cfg, job.seeds, job.max_steps, job.stop_after_checkpoints
    env, learner, stager, book, E = p.env, p.learner, p.stager, p.book, len(seeds)
    positions = getattr(env, "positions", None)
    prev_pos = None if positions is None else positions.copy()
    has_positions = positions is not None  # envs without positions (e.g. CartPole) get NaN path lengths
    bar = tqdm(
        total=E * cfg.episodes,
        initial=int(book.episode.sum()),
        disable=not progress,
        desc=f"train {job.label}",
        unit="ep",
        smoothing=0.05,
    )
    t0 = time.perf_counter() - book.elapsed
    checkpoints_written = 0

    while (active := book.episode < cfg.episodes).any() and (
        max_steps is None or book.global_step < max_steps
    ):
        epsilon = cfg.epsilon(book.episode)
        action, max_q = learner.act(obs, epsilon)
        next_obs, reward, terminated, truncated, info = env.step(action)
        terminated, truncated = np.asarray(terminated, bool), np.asarray(truncated, bool)
        # Under NEXT_STEP autoreset the step after an episode's end only resets: never store or count it.
        live = active & ~book.was_done
        done = terminated | truncated
        no_flags = np.zeros(E, bool)
        obstacle = np.asarray(info.get("near_obstacle", no_flags)) | np.asarray(
            info.get("collision", no_flags)
        )
        stager.push(live, obs, action, reward, next_obs, terminated, obstacle)
        ended = live & done
        learner.store(*stager.release(ended))

        book.add_step(live, reward, max_q)
        if has_positions:
            new_pos = env.positions
            book.add_move(env, live, prev_pos, new_pos, seeds)
            prev_pos = new_pos.copy()

        learning = live & (learner.replay.size >= cfg.learning_starts)
        if learning.any():
            book.add_loss(
                learning, learner.learn(torch.from_numpy(learning).to(learner.device)).cpu().numpy()
            )

        wall = time.perf_counter() - t0
        book.end_episodes(ended, seeds, info, terminated, truncated, epsilon, wall, has_positions)
        bar.update(int(ended.sum()))
        if on_episodes is not None and ended.any():
            on_episodes(int(ended.sum()))
        book.was_done = done & live
        book.global_step += 1
        obs = next_obs

        level = int(book.episode.min()) // cfg.checkpoint_every
        if p.can_checkpoint and level > book.checkpoint_level and (book.episode < cfg.episodes).any():
            book.checkpoint_level = level
            book.elapsed = time.perf_counter() - t0
            p.checkpoint(obs)
            checkpoints_written += 1
            if stop_after is not None and checkpoints_written >= stop_after:
                bar.close()
                raise StoppedEarly(f"stopped after {checkpoints_written} checkpoint(s), as asked")
    bar.close()
    book.elapsed = time.perf_counter() - t0
    return _finish(p, obs, job)


def _finish(p: _Parts, obs, job: Training) -> TrainResult:
    """The run's result; with a run directory, the training files, and the last checkpoint unless the run
    finished and job.keep_checkpoint is off (a finished run has nothing to resume)."""
    cfg, seeds = job.cfg, job.seeds
    learner, book, rundir, E = p.learner, p.book, p.rundir, len(seeds)
    episodes = book.episodes()
    grad_steps = int(learner.grad_steps.sum())
    metrics = summarise(episodes, book.elapsed, book.global_step, grad_steps, E, learner.cache_rows)
    weights = learner.weights()
    traces = book.sorted_traces(seeds)
    if rundir is not None:
        keep = job.keep_checkpoint or (book.episode < cfg.episodes).any()  # max_steps stopped it early
        if p.can_checkpoint and keep:
            p.checkpoint(obs)
        write_outputs(rundir, episodes, weights, traces, metrics, seeds, cfg, *env_dims(p.env))
        if not keep:
            rundir.clear_checkpoints()
    return TrainResult(None if rundir is None else rundir.path, episodes, metrics, weights, traces)


def write_outputs(rundir: RunDir, episodes, weights, traces, metrics, seeds, cfg, obs_dim, n_actions) -> None:
    rundir.write_episodes(episodes)
    rundir.write_weights(seeds, cfg.to_dict(), obs_dim, n_actions, weights)
    rundir.write_traces(traces)
    rundir.write_metrics(metrics)


def summarise(
    episodes: pd.DataFrame, elapsed: float, lockstep_steps: int, gradient_steps: int, E: int, cache_rows: int
) -> dict:
    last = episodes[episodes["episode"] >= episodes["episode"].max() - 9]
    return {
        "n_seeds": E,
        "episodes": int(episodes["episode"].max()) + 1 if len(episodes) else 0,
        "wall_time_s": elapsed,
        "wall_time_per_training_s": elapsed / E,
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
