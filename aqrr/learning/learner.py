"""The DDQN family, trained as a batch of seeds in lockstep.

One learner, orthogonal switches (aqrr.learning.config.Config): n-step returns, the averaged target of K snapshots,
the paper's reward redistribution, and three batch-selection rules. Every tensor carries a leading seed axis
E; seed e sees only its own env, replay, network and optimiser slice, so a batch of E seeds computes E
independent trainings at once. A seed that has not yet stored `learning_starts` transitions, or that has
finished its episodes, is masked out of the update and stays exactly frozen.
"""

from __future__ import annotations

import json
import math
import os
import pickle
import shutil
import threading
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
import pandas as pd
import torch
from tqdm import tqdm

from aqrr.learning.config import Config, ConfigError, check_device
from aqrr.learning.nets import (
    StackedAdam,
    flatten,
    forward,
    init_params,
    q_values,
    td_loss_grad,
    unflatten,
    with_ones,
)
from aqrr.learning.replay import EpisodeStager, Replay, with_states
from aqrr.learning.streams import SeedStreams

PATH_PLANNING = "aqrr/PathPlanning-v0"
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


# Networks evaluated per chunk on a CPU. Timing learn() at E = 100 without the target cache, chunks of 16-33
# seeds (aqrr, K + 1 = 6 nets each) and of 50 (ddqn, 2 each) were the fastest of those tried; 4 seeds, or
# all 100, were slower.
CHUNK_NETS = 128


# What a checkpoint holds changes with the code; --resume refuses another format with a clear line instead of
# failing somewhere inside. 2: replay's states field (s and s' side by side) and Adam's own moment tensors.
# 3: replay as one packed record per transition.
CHECKPOINT_FORMAT = 3


class TrainingDiverged(RuntimeError):
    """The loss became NaN or inf; the last checkpoint is kept."""


class StoppedEarly(RuntimeError):
    """Raised by train(stop_after_checkpoints=n): the run stopped as if killed right after a checkpoint."""


class Learner:
    """Networks, averaged-target snapshots, optimiser and replay of E seeds."""

    def __init__(self, cfg: Config, seeds, obs_dim: int, n_actions: int, device="cpu"):
        self.cfg, self.device = cfg, torch.device(device)
        self.seeds = [int(s) for s in seeds]
        E, K = len(seeds), cfg.avg_k
        self.sizes = (obs_dim, *cfg.hidden, n_actions)
        self.flat = flatten(init_params(seeds, self.sizes, device))
        # Snapshots [E, K, P]: the initial target copy is the first; each target sync adds one.
        self.snap_flat = self.flat[:, None].repeat(1, K, 1)
        self.snap_count = torch.ones(E, dtype=torch.long, device=device)
        self.grad_steps = torch.zeros(E, dtype=torch.long, device=device)
        self.opt = StackedAdam([self.flat], cfg.lr)
        self.replay = Replay(cfg, E, obs_dim, device, (K, n_actions) if cfg.target_cache else None)
        # Net-rows evaluated to keep the target cache (one row through one snapshot counts 1): for the bench's
        # FLOP count, since the cache's cost depends on how full replay is.
        self.cache_rows = 0
        self.streams = SeedStreams(seeds, self.device)
        self.n_actions = n_actions
        # Seeds per chunk of an update: on a CPU a chunk's activations (the online net and, without the
        # target cache, the K snapshots on s'; the online net on s) fit in the core's cache; a GPU takes all
        # seeds at once. Chunking changes no result, only the speed.
        nets = 2 if cfg.target_cache else K + 1
        self.chunk = E if self.device.type == "cuda" else max(1, CHUNK_NETS // nets)

    @property
    def online(self) -> list[torch.Tensor]:
        return unflatten(self.flat, self.sizes)

    @property
    def snapshots(self) -> list[torch.Tensor]:
        return unflatten(self.snap_flat, self.sizes)

    # --- acting --------------------------------------------------------------------------------------
    @torch.no_grad()
    def act(self, obs: np.ndarray, epsilon: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """ε-greedy actions [E] and max_a Q(s, a) [E] for observations [E, obs_dim]."""
        x = torch.as_tensor(obs, dtype=torch.float32, device=self.device)[:, None, :]
        q = q_values(self.online, x)[:, 0]
        u = self.streams.uniform(2)
        explore = u[:, 0] < torch.as_tensor(epsilon, device=self.device)
        random_action = (u[:, 1] * self.n_actions).long().clamp_max(self.n_actions - 1)
        action = torch.where(explore, random_action, q.argmax(1))
        return action.cpu().numpy(), q.max(1).values.cpu().numpy()

    # --- the target ----------------------------------------------------------------------------------
    # `rows` selects the seeds taking part: a long tensor of seed indices, a slice (one chunk of `learn`), or
    # None for all; the batch holds those seeds' rows, in that order.
    @torch.no_grad()
    def snapshot_q(self, next_obs: torch.Tensor, rows=None) -> torch.Tensor:
        """Q [E', K, B, A] of each seed's K snapshots (valid or not) for its observations [E', B, D]."""
        E, B, D = next_obs.shape
        K = self.cfg.avg_k
        snaps = self.snap_flat if rows is None else self.snap_flat[rows]
        x1 = with_ones(next_obs)[:, None].expand(E, K, B, D + 1).reshape(E * K, B, D + 1)
        return forward(snaps.reshape(E * K, -1), self.sizes, x1).view(E, K, B, -1)

    @torch.no_grad()
    def averaged_target(
        self, next_obs: torch.Tensor, next_action: torch.Tensor, rows=None, next_q: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Q̂(s', a') averaged over each seed's valid snapshots (Formula 5); K = 1 is the plain target net.
        `next_q` [E', B, K, A] are the snapshots' Q-values from the target cache; None computes them."""
        E, B, _ = next_obs.shape
        K = self.cfg.avg_k
        q = self.snapshot_q(next_obs, rows) if next_q is None else next_q.transpose(1, 2)
        # contiguous: the weighted sum below then adds in the same order on both paths, bit for bit.
        q = q.gather(3, next_action[:, None, :, None].expand(E, K, B, 1))[..., 0].contiguous()
        count = self.snap_count if rows is None else self.snap_count[rows]
        n_valid = count.clamp_max(K)
        weight = (torch.arange(K, device=self.device)[None, :] < n_valid[:, None]) / n_valid[:, None]
        return (q * weight[:, :, None]).sum(1)

    @torch.no_grad()
    def target(self, batch: dict[str, torch.Tensor], rows=None, next_online_q: torch.Tensor | None = None):
        """Double-Q: y = R + discount · Q̂(s', argmax_a Q_online(s', a)), discount = γ^m (1 − terminated).
        A batch sampled with the target cache carries the snapshots' Q-values as "next_q". `next_online_q`
        [E', B, A] is Q_online(s'), when the caller computed it already."""
        if next_online_q is None:
            online = self.flat if rows is None else self.flat[rows]
            next_online_q = forward(online, self.sizes, with_ones(batch["next_obs"]))
        return batch["reward"] + batch["discount"] * self.averaged_target(
            batch["next_obs"], next_online_q.argmax(-1), rows, batch.get("next_q")
        )

    # --- the target cache ----------------------------------------------------------------------------
    # Snapshots are frozen, so each one's Q of a stored s' never changes: the cache computes it once, when the
    # transition is stored (under all K snapshots) or when a snapshot is taken (that snapshot, over everything
    # stored), instead of K forward passes on every batch. forward() makes a row's result independent of the
    # batch it is computed in, so cached and uncached targets agree bit for bit on the CPU.
    @torch.no_grad()
    def store(self, e_idx: np.ndarray, batch: dict[str, np.ndarray]) -> None:
        """Add released transitions (seed-major) to replay, with their cached snapshot Q-values."""
        for ring, e, slot in self.replay.add(e_idx, batch):
            if self.cfg.target_cache and len(e):
                self._cache_new(ring, e, slot)

    def _cache_new(self, ring, e: np.ndarray, slot: np.ndarray) -> None:
        seeds, start, counts = np.unique(e, return_index=True, return_counts=True)
        # [seeds, most written by one seed]; a seed with fewer repeats its last slot (same value, same place).
        pos = start[:, None] + np.minimum(np.arange(counts.max())[None, :], counts[:, None] - 1)
        seeds_t = torch.from_numpy(seeds).to(self.device)
        slots_t = torch.from_numpy(slot[pos]).to(self.device)
        x = ring.data["next_obs"][seeds_t[:, None], slots_t]
        rows = None if len(seeds) == len(self.seeds) else seeds_t  # all seeds: no copy of their snapshots
        ring.data["next_q"][seeds_t[:, None], slots_t] = self.snapshot_q(x, rows).transpose(1, 2)
        self.cache_rows += self.cfg.avg_k * len(e)

    def _refresh_cache(self, e: torch.Tensor, k: torch.Tensor, block: int = 2048) -> None:
        """Snapshot k[i] of seed e[i] is new: its Q over all of the seed's stored next states."""
        for ring in self.replay.pools:
            size = ring.size[e.cpu().numpy()]
            n = int(size.max())
            self.cache_rows += int(size.sum())
            for lo in range(0, n, block):
                slots = torch.arange(lo, min(lo + block, n), device=self.device)
                x1 = ring.states[e[:, None], slots, 1]  # s', ones-extended as stored
                q = forward(self.snap_flat[e, k], self.sizes, x1)
                ring.data["next_q"][e[:, None], slots, k[:, None]] = q

    # --- learning ------------------------------------------------------------------------------------
    @torch.no_grad()
    def learn(self, active: torch.Tensor, batch: dict[str, torch.Tensor] | None = None) -> torch.Tensor:
        """One gradient step for the seeds in `active` [E] bool; returns their losses [E] (0 elsewhere).

        The loss is Σ_e MSE_e over the active seeds, so each seed's gradient is its own batch-mean MSE's.
        `batch` ([E, B, ...], for tests) replaces sampling from replay. The seeds are taken `self.chunk` at a
        time (target, loss and gradient), then one Adam step updates all of them.
        """
        n_on, E = int(active.sum()), len(active)
        # Seeds sitting this step out are usually a few on a reset step: computing them too and discarding
        # their update costs less than copying the others out. Many (finished, or not yet started) are left
        # out of the computation altogether.
        rows = None if 4 * n_on >= 3 * E else torch.nonzero(active).flatten()
        if batch is None:
            batch = self.replay.sample(self.streams, rows, drawing=active if rows is None else None)
        else:
            batch = with_states(batch)
            if rows is not None:
                batch = {k: v[rows] for k, v in batch.items()}
        td2, grads = [], []
        for lo in range(0, batch["obs"].shape[0], self.chunk):
            part = slice(lo, lo + self.chunk)
            seeds = part if rows is None else rows[part]
            chunk = {k: v[part] for k, v in batch.items()}
            td2_part, grad = td_loss_grad(
                self.flat[seeds],
                self.sizes,
                chunk["states"],  # s then s': one online pass gives the loss and the double-Q argmax
                chunk["action"],
                lambda next_online_q, chunk=chunk, seeds=seeds: self.target(chunk, seeds, next_online_q),
            )
            td2.append(td2_part)
            grads.append(grad)
        td2 = torch.cat(td2)
        pool_mask = batch.get("from_obstacle_pool")  # classified only
        if rows is None and n_on < E:  # from here on, only the active seeds' results
            rows = torch.nonzero(active).flatten()
            td2 = td2[rows]
            pool_mask = None if pool_mask is None else pool_mask[rows]
        per_seed = td2.mean(1)
        if not bool(torch.isfinite(per_seed).all()):
            bad = torch.nonzero(~torch.isfinite(per_seed)).flatten()
            bad = (bad if rows is None else rows[bad]).tolist()
            raise TrainingDiverged(f"loss is NaN or inf for seed(s) {[self.seeds[e] for e in bad]}")
        self.opt.step([grads], active)  # the chunks' gradients, unstacked
        self.grad_steps += active.long()
        self._sync(active & (self.grad_steps % self.cfg.target_sync == 0))
        self.replay.observe_td(pool_mask, td2, rows)
        loss = torch.zeros(E, device=self.device)
        loss[active] = per_seed
        return loss

    @torch.no_grad()
    def _sync(self, due: torch.Tensor) -> None:
        """Target sync = a new snapshot, written over the oldest of the K."""
        e = torch.nonzero(due).flatten()
        if len(e) == 0:
            return
        k = self.snap_count[e] % self.cfg.avg_k
        self.snap_flat[e, k] = self.flat[e]
        self.snap_count[e] += 1
        if self.cfg.target_cache:
            self._refresh_cache(e, k)

    def weights(self) -> list[torch.Tensor]:
        return unflatten(self.flat.clone(), self.sizes)

    def state_dict(self) -> dict:
        return {
            "online": self.flat,
            "snapshots": self.snap_flat,
            "snap_count": self.snap_count,
            "grad_steps": self.grad_steps,
            "opt": self.opt.state_dict(),
            "replay": self.replay.state_dict(),
            "streams": self.streams.state_dict(),
            "cache_rows": self.cache_rows,
        }

    def load_state_dict(self, state: dict) -> None:
        self.flat.copy_(state["online"])
        self.snap_flat.copy_(state["snapshots"])
        self.snap_count.copy_(state["snap_count"])
        self.grad_steps.copy_(state["grad_steps"])
        self.opt.load_state_dict(state["opt"])
        self.replay.load_state_dict(state["replay"])
        self.streams.load_state_dict(state["streams"])
        self.cache_rows = state["cache_rows"]


# --- the training loop -----------------------------------------------------------------------------


@dataclass
class TrainResult:
    run_dir: Path | None
    episodes: pd.DataFrame
    metrics: dict
    weights: list[torch.Tensor]
    traces: list[dict]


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


def make_env(env_id: str, n_envs: int, scenario: str, cfg: Config):
    if env_id == PATH_PLANNING:
        from aqrr.world.env import PathPlanningVectorEnv
        from aqrr.world.maps import SCENARIOS

        if scenario not in SCENARIOS:
            raise ConfigError(f"unknown scenario {scenario!r}; choose one of: {', '.join(SCENARIOS)}")
        return PathPlanningVectorEnv(
            num_envs=n_envs,
            scenario=scenario,
            max_episode_steps=cfg.max_episode_steps,
            collision_terminates=cfg.collision_terminates,
        )
    return gym.make_vec(
        env_id, num_envs=n_envs, vectorization_mode="sync", max_episode_steps=cfg.max_episode_steps
    )


def check_seeds(seeds) -> list[int]:
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ConfigError("seeds must be a non-empty list of integers")
    if len(set(seeds)) != len(seeds):
        raise ConfigError("seeds must be distinct")
    if min(seeds) < 0 or max(seeds) >= 2**32:
        raise ConfigError("seeds must be in [0, 2**32)")
    return seeds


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


def _clear_checkpoints(out: Path) -> None:
    """A fresh run replaces the checkpoints an earlier run left in `out`, so that a later --resume can only
    continue this one (a stale shards/ would also claim another worker count)."""
    (out / "checkpoint.pt").unlink(missing_ok=True)
    shutil.rmtree(out / "shards", ignore_errors=True)


def _refuse_other_run(saved: dict, run: dict, out: Path) -> None:
    """--resume continues only the run it was started as: name the fields of `run` that `saved` differs in."""
    if saved != run:
        diff = sorted(k for k in run if saved.get(k) != run[k])
        if "config" in diff:
            diff += [k for k in run["config"] if saved.get("config", {}).get(k) != run["config"][k]]
        raise ConfigError(f"--resume: {out} holds a run with a different setup ({', '.join(diff)})")


def _run_record(cfg: Config, seeds, scenario: str, env_id: str, device: str) -> dict:
    """What defines a run: config.json, and what --resume checks a checkpoint against."""
    return {"config": cfg.to_dict(), "seeds": seeds, "scenario": scenario, "env_id": env_id, "device": device}


def _atomic_write(path: Path, write) -> None:
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    os.replace(tmp, path)


class _Loop:
    """The loop's own counters, all [E] numpy arrays or plain lists, so a checkpoint can hold them."""

    def __init__(self, E: int):
        self.episode = np.zeros(E, np.int64)  # finished episodes
        self.ep_return = np.zeros(E)
        self.ep_steps = np.zeros(E, np.int64)
        self.ep_path = np.zeros(E)
        self.ep_loss = np.zeros(E)
        self.ep_loss_n = np.zeros(E, np.int64)
        self.ep_q = np.zeros(E)
        self.ep_start_step = np.zeros(E, np.int64)
        self.was_done = np.zeros(E, bool)  # the previous step ended an episode: this step is a reset step
        self.global_step = 0
        self.elapsed = 0.0
        self.checkpoint_level = 0
        self.rows: list[dict] = []
        self.traces: list[dict] = []
        self.open_traces: dict[int, dict] = {}


def train(
    cfg: Config,
    seeds,
    scenario: str = "fixed",
    out: str | Path | None = None,
    device: str = "cpu",
    resume: bool = False,
    progress: bool = True,
    trace_seeds=(),
    trace_episodes=(),
    env_id: str = PATH_PLANNING,
    stop_after_checkpoints: int | None = None,
    max_steps: int | None = None,
    workers: int = 1,
    _on_episodes=None,
) -> TrainResult:
    """Train every seed in `seeds` for cfg.episodes episodes of `scenario`, all at once.

    Writes, when `out` is given: config.json, episodes.parquet, weights.pt, checkpoint.pt, metrics.json and
    traces.json (the positions of the traced (seed, episode) pairs). With resume=True a checkpoint in `out`
    is continued, and the result is identical to an uninterrupted run. `stop_after_checkpoints` stops early
    after that many checkpoints (to test resuming); `max_steps` stops after that many lockstep steps
    (benchmarks; the result then covers only the finished episodes).

    `workers` > 1 splits the seeds into that many contiguous groups, each trained as its own batch in its
    own process (see `_train_sharded`); since every seed's training is independent of its batch-mates, the
    result is the same as with one worker, only the wall-clock fields differ.
    """
    seeds = check_seeds(seeds)
    check_device(device)
    if not isinstance(workers, int) or workers < 1:
        raise ConfigError(f"workers must be an integer >= 1, got {workers!r}")
    workers = min(workers, len(seeds))
    out = Path(out) if out is not None else None
    check_out(out)
    if resume and out is not None:
        _check_resume_layout(out, workers)
    if workers > 1:
        probe = make_env(env_id, 1, scenario, cfg)  # bad input fails here, before any worker starts
        dims = (int(np.prod(probe.single_observation_space.shape)), int(probe.single_action_space.n))
        shard_args = dict(
            cfg=cfg,
            scenario=scenario,
            device=device,
            resume=resume,
            trace_seeds=trace_seeds,
            trace_episodes=trace_episodes,
            env_id=env_id,
            stop_after_checkpoints=stop_after_checkpoints,
            max_steps=max_steps,
        )
        return _train_sharded(seeds, out, workers, dims, progress, shard_args)
    keep_freed_memory()
    env = make_env(env_id, len(seeds), scenario, cfg)
    obs_dim = int(np.prod(env.single_observation_space.shape))
    n_actions = int(env.single_action_space.n)
    E = len(seeds)
    run = _run_record(cfg, seeds, scenario, env_id, device)
    ckpt_path = out / "checkpoint.pt" if out is not None else None

    learner = Learner(cfg, seeds, obs_dim, n_actions, device)
    stager = EpisodeStager(E, cfg.max_episode_steps, obs_dim, cfg.n_step, cfg.gamma, cfg.redistribution)
    loop = _Loop(E)
    trace_seeds = {seeds.index(s) for s in trace_seeds if s in seeds}
    trace_episodes = set(int(e) for e in trace_episodes)

    if resume and ckpt_path is not None and ckpt_path.exists():
        ckpt = torch.load(ckpt_path, weights_only=False, map_location=device)
        if ckpt.get("format", 1) != CHECKPOINT_FORMAT:
            raise ConfigError(
                f"--resume: {ckpt_path} was written by another version of aqrr (checkpoint format "
                f"{ckpt.get('format', 1)}, this version reads {CHECKPOINT_FORMAT}); "
                "train again without --resume"
            )
        _refuse_other_run(ckpt["run"], run, out)
        learner.load_state_dict(ckpt["learner"])
        stager.load_state_dict(ckpt["stager"])
        loop = ckpt["loop"]
        env = pickle.loads(ckpt["env"])
        obs = ckpt["obs"]
        if _on_episodes is not None:  # a worker tells its parent's progress bar what is done already
            _on_episodes(int(loop.episode.sum()))
    else:
        obs, _ = env.reset(seed=seeds)
    if out is not None:
        if not resume:
            _clear_checkpoints(out)
        out.mkdir(parents=True, exist_ok=True)
        _atomic_write(out / "config.json", lambda p: p.write_text(json.dumps(run, indent=2)))

    positions = getattr(env, "positions", None)
    prev_pos = None if positions is None else positions.copy()
    has_positions = positions is not None  # envs without positions (e.g. CartPole) get NaN path lengths
    bar = tqdm(
        total=E * cfg.episodes,
        initial=int(loop.episode.sum()),
        disable=not progress,
        desc=f"train {_task(scenario, env_id)}",
        unit="ep",
        smoothing=0.05,
    )
    t0 = time.perf_counter() - loop.elapsed
    checkpoints_written = 0

    def save_checkpoint() -> None:
        loop.elapsed = time.perf_counter() - t0
        state = {
            "format": CHECKPOINT_FORMAT,
            "run": run,
            "learner": learner.state_dict(),
            "stager": stager.state_dict(),
            "loop": loop,
            "env": pickle.dumps(env),
            "obs": obs,
        }
        _atomic_write(ckpt_path, lambda p: torch.save(state, p))

    while (active := loop.episode < cfg.episodes).any() and (
        max_steps is None or loop.global_step < max_steps
    ):
        epsilon = cfg.epsilon(loop.episode)
        action, max_q = learner.act(obs, epsilon)
        next_obs, reward, terminated, truncated, info = env.step(action)
        terminated, truncated = np.asarray(terminated, bool), np.asarray(truncated, bool)
        # Under NEXT_STEP autoreset the step after an episode's end only resets: never store or count it.
        live = active & ~loop.was_done
        done = terminated | truncated
        obstacle = np.asarray(info.get("near_obstacle", np.zeros(E, bool))) | np.asarray(
            info.get("collision", np.zeros(E, bool))
        )
        stager.push(live, obs, action, reward, next_obs, terminated, obstacle)
        ended = live & done
        learner.store(*stager.release(ended))

        loop.ep_return[live] += reward[live]
        loop.ep_steps[live] += 1
        loop.ep_q[live] += max_q[live]
        if has_positions:
            new_pos = env.positions
            loop.ep_path[live] += np.linalg.norm(new_pos[live] - prev_pos[live], axis=1)
            for e in trace_seeds:
                if live[e] and int(loop.episode[e]) in trace_episodes:
                    tr = loop.open_traces.setdefault(e, _new_trace(env, e, seeds[e], loop, prev_pos[e]))
                    tr["positions"].append([float(v) for v in new_pos[e]])
            prev_pos = new_pos.copy()

        learning = live & (learner.replay.size >= cfg.learning_starts)
        if learning.any():
            loss = learner.learn(torch.from_numpy(learning).to(learner.device)).cpu().numpy()
            loop.ep_loss[learning] += loss[learning]
            loop.ep_loss_n[learning] += 1

        for e in np.flatnonzero(ended):
            wall = time.perf_counter() - t0
            row = _episode_row(loop, e, seeds[e], info, terminated, truncated, epsilon, wall, has_positions)
            loop.rows.append(row)
            if e in loop.open_traces:
                loop.traces.append(loop.open_traces.pop(e))
            loop.episode[e] += 1
            loop.ep_return[e] = loop.ep_steps[e] = loop.ep_path[e] = loop.ep_loss[e] = loop.ep_loss_n[e] = 0
            loop.ep_q[e] = 0
            loop.ep_start_step[e] = loop.global_step + 1
        bar.update(int(ended.sum()))
        if _on_episodes is not None and ended.any():
            _on_episodes(int(ended.sum()))
        loop.was_done = done & live
        loop.global_step += 1
        obs = next_obs

        level = int(loop.episode.min()) // cfg.checkpoint_every
        if ckpt_path is not None and level > loop.checkpoint_level and (loop.episode < cfg.episodes).any():
            loop.checkpoint_level = level
            save_checkpoint()
            checkpoints_written += 1
            if stop_after_checkpoints is not None and checkpoints_written >= stop_after_checkpoints:
                bar.close()
                raise StoppedEarly(f"stopped after {checkpoints_written} checkpoint(s), as asked")
    bar.close()

    loop.elapsed = time.perf_counter() - t0
    episodes = pd.DataFrame(loop.rows, columns=list(EPISODE_COLUMNS)).sort_values(["seed", "episode"])
    episodes = episodes.reset_index(drop=True)
    metrics = summarise(
        episodes, loop.elapsed, loop.global_step, int(learner.grad_steps.sum()), E, learner.cache_rows
    )
    weights = learner.weights()
    # In seed order (then episode), not in the order the episodes ended, which depends on the batch.
    traces = sorted(loop.traces, key=lambda t: (seeds.index(t["seed"]), t["episode"]))
    if out is not None:
        save_checkpoint()
        _write_outputs(out, episodes, weights, traces, metrics, seeds, cfg, obs_dim, n_actions)
    return TrainResult(out, episodes, metrics, weights, traces)


def _write_outputs(out: Path, episodes, weights, traces, metrics, seeds, cfg, obs_dim, n_actions) -> None:
    _atomic_write(out / "episodes.parquet", lambda p: episodes.to_parquet(p, index=False))
    _atomic_write(
        out / "weights.pt",
        lambda p: torch.save(
            {
                "seeds": seeds,
                "config": cfg.to_dict(),
                "obs_dim": obs_dim,
                "n_actions": n_actions,
                "params": weights,
            },
            p,
        ),
    )
    _atomic_write(out / "traces.json", lambda p: p.write_text(json.dumps(traces)))
    _atomic_write(out / "metrics.json", lambda p: p.write_text(json.dumps(metrics, indent=2)))


# --- several worker processes ------------------------------------------------------------------------
# Python's own overhead (dispatching small tensor ops, the loop) is a large part of a lockstep step and holds
# the GIL, so threads cannot use the second core; processes can. Each worker trains a contiguous group of
# the seeds as one batch, writes a run directory of its own under out/shards/<k>/ (its checkpoint included),
# and sends its result back; the parent merges them in seed order.


def _check_resume_layout(out: Path, workers: int) -> None:
    """--resume must use the worker count the checkpoints were written with: each worker's checkpoint holds
    only its own group of seeds."""
    if not out.exists():
        return
    shards = sorted(p for p in (out / "shards").glob("*") if (p / "checkpoint.pt").exists())
    found = len(shards) if shards else (1 if (out / "checkpoint.pt").exists() else None)
    if found is not None and found != workers:
        raise ConfigError(
            f"--resume: {out} was checkpointed by {found} worker(s); resume it with --workers {found}"
        )


def _shard_main(k: int, queue, threads: int, args: dict) -> None:
    torch.set_num_threads(threads)
    # tqdm otherwise makes a multiprocessing lock (a named semaphore) even for a disabled bar; a worker that
    # is terminated, when another one fails, would leave it behind, and Python warns of it at exit.
    tqdm.set_lock(threading.RLock())
    try:
        result = train(**args, progress=False, _on_episodes=lambda n: queue.put(("episodes", k, n)))
        # As bytes: a queue would pass tensors as shared-memory handles, which die with this process.
        queue.put(("done", k, pickle.dumps(result)))
    except BaseException as exc:  # sent to the parent, which re-raises it
        queue.put(("error", k, (exc, traceback.format_exc())))


def _task(scenario: str, env_id: str) -> str:
    """What a progress bar names: the scenario on the path-planning env, else the env (a scenario means
    nothing to CartPole)."""
    return scenario if env_id == PATH_PLANNING else env_id


def stop_worker_server() -> None:
    """Stop the processes that `train(..., workers > 1)` leaves running in this process for the next such
    call: multiprocessing's forkserver and its resource tracker (which the queue's locks registered with).

    A Jupyter kernel (papermill's too) with either still running is killed at shutdown before multiprocessing
    removes its temp dir, which left a /tmp/pymp-* folder per train stage; the train notebook calls this once
    it has trained. A script needs nothing: its exit stops them. A later `train(..., workers > 1)` starts them
    anew. Both stops are private methods, present in CPython since 3.8."""
    from multiprocessing import forkserver, resource_tracker

    for server in (forkserver._forkserver, resource_tracker._resource_tracker):
        stop = getattr(server, "_stop", None)
        if stop is not None:
            stop()


def _train_sharded(seeds, out, workers: int, dims, progress: bool, shard_args: dict) -> TrainResult:
    """train() with the seeds split over `workers` processes; `shard_args` are train's other arguments."""
    import multiprocessing as mp
    import queue as queue_module

    # forkserver: workers fork from a clean server that imported aqrr once (fast, and safe with torch's
    # OpenMP pool, which a plain fork of a busy parent is not).
    if "forkserver" in mp.get_all_start_methods():
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload(["aqrr.learning.learner"])
    else:
        ctx = mp.get_context("spawn")
    cfg = shard_args["cfg"]
    groups = [g.tolist() for g in np.array_split(np.array(seeds), workers)]
    threads = max(1, torch.get_num_threads() // workers)
    t0 = time.perf_counter()
    if out is not None:
        run = _run_record(cfg, seeds, *(shard_args[k] for k in ("scenario", "env_id", "device")))
        saved = out / "config.json"
        if shard_args["resume"] and saved.exists():  # checked here, before config.json is rewritten
            _refuse_other_run(json.loads(saved.read_text()), json.loads(json.dumps(run)), out)
        elif not shard_args["resume"]:
            _clear_checkpoints(out)
        out.mkdir(parents=True, exist_ok=True)
        _atomic_write(saved, lambda p: p.write_text(json.dumps(run, indent=2)))
    queue = ctx.Queue()
    procs = []
    for k, group in enumerate(groups):
        args = {**shard_args, "seeds": group, "out": None if out is None else out / "shards" / str(k)}
        procs.append(ctx.Process(target=_shard_main, args=(k, queue, threads, args), daemon=True))
        procs[-1].start()
    bar = tqdm(
        total=len(seeds) * cfg.episodes,
        disable=not progress,
        desc=f"train {_task(shard_args['scenario'], shard_args['env_id'])} ({workers} workers)",
        unit="ep",
        smoothing=0.05,
    )
    results, errors = {}, []
    try:
        while len(results) + len(errors) < workers:
            try:
                kind, k, payload = queue.get(timeout=1.0)
            except queue_module.Empty:
                kind = None
            if kind == "episodes":
                bar.update(payload)
            elif kind == "done":
                results[k] = pickle.loads(payload)
            elif kind == "error":
                errors.append(payload)
                if not isinstance(payload[0], StoppedEarly):
                    break  # a real failure: stop the other workers (their checkpoints stay as written)
            # Checked after every message, not only when none came for a second: the other workers' progress
            # messages would otherwise keep a dead worker from ever being noticed.
            dead = [k for k, p in enumerate(procs) if p.exitcode not in (None, 0) and k not in results]
            if dead and queue.empty():
                raise RuntimeError(f"training worker(s) {dead} died (exit code {procs[dead[0]].exitcode})")
    finally:
        bar.close()
        # Unless every worker has reported (done, or stopped early as asked), the others are stopped: after a
        # failure, a dead worker, or an interrupt, waiting for them would mean waiting for their whole run.
        reported = len(results) + len(errors) == workers
        for p in procs:
            if p.is_alive() and not reported:
                p.terminate()
            p.join()
    if errors:
        exc, tb = errors[0]
        if isinstance(exc, (ConfigError, TrainingDiverged, StoppedEarly)):
            raise exc
        raise RuntimeError(f"a training worker failed:\n{tb}")
    parts = [results[k] for k in range(workers)]
    episodes = pd.concat([r.episodes for r in parts]).sort_values(["seed", "episode"]).reset_index(drop=True)
    weights = [torch.cat(ws) for ws in zip(*(r.weights for r in parts), strict=True)]
    traces = [t for r in parts for t in r.traces]
    elapsed = time.perf_counter() - t0
    if shard_args["resume"]:  # as with one worker, the wall time includes the interrupted part
        elapsed = max(elapsed, max(r.metrics["wall_time_s"] for r in parts))
    metrics = summarise(
        episodes,
        elapsed,
        max(r.metrics["lockstep_steps"] for r in parts),
        sum(r.metrics["gradient_steps"] for r in parts),
        len(seeds),
        sum(r.metrics["target_cache_rows"] for r in parts),
    )
    if out is not None:
        _write_outputs(out, episodes, weights, traces, metrics, seeds, cfg, *dims)
    return TrainResult(out, episodes, metrics, weights, traces)


def _new_trace(env, e: int, seed: int, loop: _Loop, start_pos) -> dict:
    count = int(env.obstacle_counts[e])
    return {
        "seed": seed,
        "episode": int(loop.episode[e]),
        "global_step_start": int(loop.ep_start_step[e]),
        "map_seed": int(env.map_seeds[e]),
        "obstacles": env.obstacles[e, :count].tolist(),
        "start": [float(v) for v in env.starts[e]],
        "goal": [float(v) for v in env.goals[e]],
        "positions": [[float(v) for v in start_pos]],
    }


def _episode_row(
    loop: _Loop, e: int, seed: int, info, terminated, truncated, epsilon, wall: float, has_positions: bool
) -> dict:
    success = bool(np.asarray(info["success"])[e]) if "success" in info else False
    collision = bool(np.asarray(info["collision"])[e]) if "collision" in info else False
    n = loop.ep_loss_n[e]
    return {
        "seed": seed,
        "episode": int(loop.episode[e]),
        "return": float(loop.ep_return[e]),
        "steps": int(loop.ep_steps[e]),
        "success": success,
        "collision": collision,
        "truncated": bool(truncated[e] and not terminated[e]),
        "path_length": float(loop.ep_path[e]) if has_positions else math.nan,
        "epsilon": float(epsilon[e]),
        "mean_loss": float(loop.ep_loss[e] / n) if n else math.nan,
        "mean_q": float(loop.ep_q[e] / loop.ep_steps[e]),
        "wall_time": wall,
    }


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
