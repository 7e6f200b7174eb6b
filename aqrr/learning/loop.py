"""The training loop: every row of a `Training` (aqrr.learning.batch) trained at once, in lockstep, on one
vectorised env, in this process.

`train_batch` reads top to bottom: set up (or resume), then per lockstep step act, step the env, stage and
store transitions, learn, book finished episodes and checkpoint; it returns the rows' result, which
aqrr.learning.batch.settle splits by setting. The bookkeeping lives in `EpisodeBook`
(aqrr.learning.episodes), the checkpoint in `save_checkpoint` and `resume_checkpoint`. The entry point that
checks a training's inputs and may split it over worker processes is aqrr.learning.training; this module
imports neither it nor aqrr.learning.workers.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch
from tqdm import tqdm

from aqrr.errors import ConfigError
from aqrr.learning.batch import RowsResult, Training, refuse_other_run
from aqrr.learning.config import Config
from aqrr.learning.episodes import EpisodeBook
from aqrr.learning.learner import Learner
from aqrr.learning.replay import extra_fields
from aqrr.learning.rows import Rows
from aqrr.learning.rundir import CHECKPOINT, RunDir
from aqrr.learning.staging import EpisodeStager
from aqrr.world import ENV_ID

# What a checkpoint holds changes with the code; --resume refuses another format with a clear line instead of
# failing somewhere inside.
CHECKPOINT_FORMAT = 5


class StoppedEarly(RuntimeError):
    """Raised by train(stop_after_checkpoints=n): the run stopped as if killed right after a checkpoint."""


# --- checks and setup ------------------------------------------------------------------------------------


def make_env(env_id: str, n_envs: int, scenario: str, cfg: Config, progress_scale=None):
    """The vectorised env of a batch; `progress_scale` [n_envs], the rows' own (default: cfg's)."""
    if env_id == ENV_ID:
        from aqrr.world.env import PathPlanningVectorEnv
        from aqrr.world.scenarios import scenario as get_scenario

        get_scenario(scenario)  # an unknown name: the one-line error
        return PathPlanningVectorEnv(
            num_envs=n_envs,
            scenario=scenario,
            max_episode_steps=cfg.max_episode_steps,
            collision_terminates=cfg.collision_terminates,
            progress_scale=cfg.progress_scale if progress_scale is None else progress_scale,
        )
    return gym.make_vec(
        env_id, num_envs=n_envs, vectorization_mode="sync", max_episode_steps=cfg.max_episode_steps
    )


def stager_options(rows: Rows) -> dict:
    """What the stager releases beyond the target's ingredients (aqrr.learning.replay.extra_fields)."""
    return {"immediate": "immediate" in extra_fields(rows.base), "beta": rows.beta}


def env_dims(env) -> tuple[int, int]:
    return int(np.prod(env.single_observation_space.shape)), int(env.single_action_space.n)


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
    rows: Rows
    learner: Learner
    stager: EpisodeStager
    book: EpisodeBook
    run: dict
    rundir: RunDir | None
    can_checkpoint: bool

    def checkpoint(self, obs) -> None:
        save_checkpoint(self.rundir, self.run, self.learner, self.stager, self.book, self.env, obs)


def _start(job: Training, on_episodes):
    """The env, learner, stager and book of a fresh run, or of the checkpointed one in the state directory
    on resume; returns them and the observations to start from. Writes each setting's config.json."""
    keep_freed_memory()
    seeds, rundir, rows = job.seeds, job.rundir, job.rows()
    env = make_env(job.env_id, len(seeds), job.scenario, rows.base, rows.progress_scale)
    obs_dim, n_actions = env_dims(env)
    E, base = len(seeds), rows.base
    run = job.run_record()
    learner = Learner(rows, seeds, obs_dim, n_actions, job.device)
    stager = EpisodeStager(
        E, base.max_episode_steps, obs_dim, base.n_step, rows.gamma, base.redistribution,
        **stager_options(rows),
    )  # fmt: skip
    traced, e = {}, 0
    for setting in job.settings:
        for seed in setting.seeds:
            if seed in setting.trace_seeds:
                traced[e] = {int(k) for k in setting.trace_episodes}
            e += 1
    book = EpisodeBook(E, traced)
    can_checkpoint = rundir is not None and hasattr(env, "state_dict")
    parts = _Parts(env, rows, learner, stager, book, run, rundir, can_checkpoint)

    if job.resume and rundir is not None and rundir.has_checkpoint():
        if not parts.can_checkpoint:
            raise ConfigError(f"--resume: {job.env_id} writes no checkpoints")
        obs = resume_checkpoint(rundir, run, job.device, learner, stager, book, env)
        if on_episodes is not None:  # a worker tells its parent's progress bar what is done already
            on_episodes(int(book.episode.sum()))
    else:
        obs, _ = env.reset(seed=seeds)
    if rundir is not None and not job.resume:
        rundir.clear_checkpoints()  # a later --resume can only continue this run
    for i, setting in enumerate(job.settings):
        if setting.out is not None:
            RunDir(setting.out).write_config(job.setting_record(i))
    return parts, obs


# --- the loop --------------------------------------------------------------------------------------------


def train_batch(job: Training, progress: bool = True, on_episodes=None) -> RowsResult:
    """Train every row of `job` as one batch in this process; `on_episodes(n)` is told of every n episodes
    finished (a worker's progress, for its parent's bar). `settle` turns the result into each setting's.

    Writes a checkpoint every `cfg.checkpoint_every` episodes when job.state is given. With job.resume a
    checkpoint there is continued, and the result is identical to an uninterrupted run. Only the
    path-planning env checkpoints: others write no checkpoint and cannot resume."""
    p, obs = _start(job, on_episodes)
    return _run_loop(p, obs, job, progress, on_episodes)


def _run_loop(p: _Parts, obs, job: Training, progress: bool, on_episodes) -> RowsResult:
    """The lockstep loop over every row of the batch until each has run its cfg.episodes episodes."""
    seeds, max_steps, stop_after = job.seeds, job.max_steps, job.stop_after_checkpoints
    env, rows, learner, stager, book, E = p.env, p.rows, p.learner, p.stager, p.book, len(seeds)
    episodes, checkpoint_every = rows.episodes, rows.base.checkpoint_every
    positions = getattr(env, "positions", None)
    prev_pos = None if positions is None else positions.copy()
    has_positions = positions is not None  # envs without positions (e.g. CartPole) get NaN path lengths
    bar = tqdm(
        total=int(episodes.sum()),
        initial=int(book.episode.sum()),
        disable=not progress,
        desc=f"train {job.label}",
        unit="ep",
        smoothing=0.05,
    )
    t0 = time.perf_counter() - book.elapsed
    checkpoints_written = 0

    while (active := book.episode < episodes).any() and (max_steps is None or book.global_step < max_steps):
        epsilon = rows.epsilon(book.episode)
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

        learning = live & (learner.replay.size >= rows.learning_starts)
        if learning.any():
            book.add_loss(
                learning, learner.learn(torch.from_numpy(learning).to(learner.device)).cpu().numpy()
            )

        wall = time.perf_counter() - t0
        book.end_episodes(ended, seeds, info, terminated, truncated, epsilon, wall, has_positions)
        book.finished_at[ended & (book.episode >= episodes)] = book.global_step + 1
        bar.update(int(ended.sum()))
        if on_episodes is not None and ended.any():
            on_episodes(int(ended.sum()))
        book.was_done = done & live
        book.global_step += 1
        obs = next_obs

        # A checkpoint each time every row still training has finished another checkpoint_every episodes.
        unfinished = book.episode < episodes
        level = int(book.episode[unfinished].min()) // checkpoint_every if unfinished.any() else 0
        if p.can_checkpoint and level > book.checkpoint_level:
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


def _finish(p: _Parts, obs, job: Training) -> RowsResult:
    """The batch's result, row by row; the last checkpoint stays unless the run finished and
    job.keep_checkpoint is off (a finished run has nothing to resume)."""
    learner, book, rows = p.learner, p.book, p.rows
    finished = bool((book.episode >= rows.episodes).all())  # max_steps may have stopped it early
    if p.can_checkpoint and (job.keep_checkpoint or not finished):
        p.checkpoint(obs)
    lockstep = np.where(book.episode >= rows.episodes, book.finished_at, book.global_step)
    return RowsResult(
        episodes=book.episodes(),
        flat=learner.flat.clone(),
        traces=book.traces,
        lockstep=lockstep,
        grad_steps=learner.grad_steps.cpu().numpy(),
        cache_rows=learner.cache_rows.copy(),
        elapsed=book.elapsed,
        finished=finished,
        dims=env_dims(p.env),
    )
