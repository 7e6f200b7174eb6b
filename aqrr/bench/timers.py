"""The timings behind `aqrr bench`'s figures: the batched-matmul reference, the learner through `train`, the
gradient step alone and its matmul profile, and SB3 DQN. Each returns rates; none prints or judges them."""

from __future__ import annotations

import contextlib
import os
import sys
import time

import torch

from aqrr.learning.variants import preset


def matmul_reference(
    E: int = 100, B: int = 128, width: int = 64, repeats: int = 200, threads: int | None = None
) -> float:
    """FLOP/s of torch.bmm at the learner's own shape ([E, B, 64] @ [E, 64, 64]) with `threads` torch threads
    (None: as set): the attainable rate, so the fastest of five timings (other load on a shared machine only
    ever slows a timing down)."""
    if threads is not None:
        before = torch.get_num_threads()
        torch.set_num_threads(threads)
        try:
            return matmul_reference(E, B, width, repeats)
        finally:
            torch.set_num_threads(before)
    a, b = torch.randn(E, B, width), torch.randn(E, width, width)
    times = _timings(lambda: torch.bmm(a, b), warm=20, repeats=repeats)
    return 2 * E * B * width * width * repeats / min(times)


def _timings(step, warm: int, repeats: int) -> list[float]:
    """Seconds for `repeats` calls of `step`, timed five times, after `warm` untimed calls."""
    for _ in range(warm):
        step()
    times = []
    for _ in range(5):
        t = time.perf_counter()
        for _ in range(repeats):
            out = step()
        if torch.is_tensor(out):
            float(out.sum())  # waits for the device
        times.append(time.perf_counter() - t)
    return times


def learner_timer(
    name: str,
    E: int,
    steps: int,
    device: str = "cpu",
    learning_starts: int | None = None,
    settle: int = 200,
    workers: int = 1,
):
    """A function that times `train` once for preset `name` with E seeds, over `steps` lockstep steps after
    warm-up, and returns (agent-updates/s, target-cache net-rows per update): two runs from the same start,
    one `steps` longer; their difference is timed (runs are deterministic), so start-up and warm-up
    cancel."""
    from aqrr.learning.training import train

    cfg = preset(name)
    if learning_starts is not None:
        cfg = cfg.replace(learning_starts=learning_starts)
    # `settle` steps past learning_starts: every seed is learning (redistribution stores at episode end).
    warm = cfg.learning_starts + settle
    seeds = list(range(E))
    # A throwaway run first. In one process it pays the once-per-process costs (loading the compiled env
    # kernels, torch's first calls), which would otherwise fall in the shorter run only and flatter the
    # difference (by about 40% for a fresh process at E = 50). With workers it starts the worker server;
    # both timed runs then start fresh workers, whose start-up costs cancel.
    train(cfg, seeds, "fixed", device=device, progress=False, max_steps=20, workers=workers)

    def time_once() -> tuple[float, float]:
        t = time.perf_counter()
        r_warm = train(cfg, seeds, "fixed", device=device, progress=False, max_steps=warm, workers=workers)
        t_warm = time.perf_counter() - t
        t = time.perf_counter()
        r_all = train(
            cfg, seeds, "fixed", device=device, progress=False, max_steps=warm + steps, workers=workers
        )
        t_all = time.perf_counter() - t
        updates = r_all.metrics["gradient_steps"] - r_warm.metrics["gradient_steps"]
        cache_rows = r_all.metrics["target_cache_rows"] - r_warm.metrics["target_cache_rows"]
        return updates / max(t_all - t_warm, 1e-9), cache_rows / max(updates, 1)

    return time_once


def _fixed_batch_learner(name: str, E: int, device: str, replay_fill: int):
    """A Learner for preset `name` with E seeds, all K snapshots in use and replay holding `replay_fill`
    transitions per seed (for the target cache's refresh to cover), and one fixed batch as sampling would
    give it; for timing `Learner.learn` alone."""
    from aqrr.learning.learner import Learner
    from aqrr.learning.replay import with_states

    cfg = preset(name)
    learner = Learner(cfg, list(range(E)), obs_dim=10, n_actions=5, device=device)
    learner.snap_count.fill_(cfg.avg_k)
    for ring in learner.replay.pools:
        ring.size[:] = min(replay_fill, ring.capacity)
    g = torch.Generator().manual_seed(0)
    B = cfg.batch_size
    batch = {
        "obs": torch.rand(E, B, 10, generator=g),
        "next_obs": torch.rand(E, B, 10, generator=g),
        "action": torch.randint(0, 5, (E, B), generator=g),
        "reward": torch.rand(E, B, generator=g),
        "discount": torch.full((E, B), cfg.gamma),
    }
    if cfg.selection == "classified":  # half of each batch from the obstacle pool
        batch["from_obstacle_pool"] = (torch.arange(B) < B // 2).expand(E, B)
    if cfg.target_cache:  # as sampled from the cache
        batch["next_q"] = learner.snapshot_q(batch["next_obs"]).transpose(1, 2)
    batch = {k: v.to(device) for k, v in with_states(batch).items()}  # states: as Ring.gather makes them
    return learner, batch, torch.ones(E, dtype=torch.bool, device=device)


def gradient_step_rate(
    name: str, E: int, steps: int, device: str = "cpu", replay_fill: int = 1000
) -> tuple[float, float]:
    """(gradient steps/s summed over seeds, target-cache net-rows per step) of `Learner.learn` alone for
    preset `name` with E seeds (target passes, loss, gradient, Adam, target sync and the cache's refresh at
    a sync) on one fixed batch, with all K snapshots in use: what `learner_timer` would time if the env,
    acting, storing and replay sampling cost nothing. Replay holds `replay_fill` transitions per seed, for
    the cache's refresh to cover: about what it holds during learner_timer's timed steps. The median of
    five timings of `steps` steps each."""
    learner, batch, active = _fixed_batch_learner(name, E, device, replay_fill)
    times = _timings(lambda: learner.learn(active, batch), warm=3, repeats=steps)
    return E * steps / sorted(times)[2], int(learner.cache_rows.sum()) / (E * (3 + 5 * steps))


@contextlib.contextmanager
def _quiet_native_stderr():
    """Send file descriptor 2 to /dev/null: torch's profiler (kineto) writes "USDT: profiler_start" lines to
    stderr from C++ on every window, with no setting to turn them off. An error raised inside still reaches
    the caller, and is printed after stderr is back."""
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
            yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def matmul_profile(name: str, E: int, steps: int, replay_fill: int = 1000) -> dict:
    """Where `Learner.learn`'s time goes, on the CPU, by torch's profiler on the fixed batch of
    `gradient_step_rate`: the seconds per step spent in its batched matmuls (aten::bmm and aten::baddbmm)
    and in all of its ops, each the median of five windows of `steps` steps, and the FLOPs per step of those
    matmuls as their shapes say (2·n·m·k·p each; the first layer's ones column included, since bmm computes
    it). The profiler adds a little to every op, so the matmuls' share of the step is a slight
    underestimate; their rate is what they ran at inside the step, caches and all."""
    from torch.profiler import ProfilerActivity, profile

    learner, batch, active = _fixed_batch_learner(name, E, "cpu", replay_fill)
    for _ in range(3):
        learner.learn(active, batch)
    windows, profiles = [], []
    with _quiet_native_stderr():
        with profile(activities=[ProfilerActivity.CPU]):  # a process's first profile runs slow: discarded
            learner.learn(active, batch)
        for _ in range(5):
            with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
                for _ in range(steps):
                    learner.learn(active, batch)
            profiles.append(prof)
    for prof in profiles:
        bmm_s = bmm_flops = 0.0
        for ev in prof.key_averages(group_by_input_shape=True):
            if ev.key in ("aten::bmm", "aten::baddbmm"):  # baddbmm's first input is the added term
                (n, m, k), (_, _, p) = ev.input_shapes[ev.key == "aten::baddbmm" :][:2]
                bmm_s += ev.self_cpu_time_total / 1e6
                bmm_flops += 2 * n * m * k * p * ev.count
        all_s = sum(ev.self_cpu_time_total for ev in prof.key_averages()) / 1e6
        windows.append((bmm_s / steps, all_s / steps, bmm_flops / steps))
    bmm_s, all_s, flops = (sorted(column)[2] for column in zip(*windows, strict=True))
    return {"bmm_s_per_step": bmm_s, "ops_s_per_step": all_s, "bmm_flops_per_step": flops}


def sb3_timer(steps: int):
    """A function that times `steps` more env-steps of one SB3 DQN, single seed, on the same env, net, batch
    and update frequency, and returns its env-steps/s; None if stable-baselines3 is absent."""
    try:
        import gymnasium as gym
        from stable_baselines3 import DQN
        from stable_baselines3.common.logger import Logger
    except ImportError:
        return None
    cfg = preset("ddqn")
    env = gym.make("aqrr/PathPlanning-v0", scenario="fixed")
    model = DQN(
        "MlpPolicy",
        env,
        learning_rate=cfg.lr,
        buffer_size=cfg.buffer_size,
        learning_starts=cfg.learning_starts,
        batch_size=cfg.batch_size,
        gamma=cfg.gamma,
        train_freq=1,
        gradient_steps=1,
        target_update_interval=cfg.target_sync,
        policy_kwargs={"net_arch": list(cfg.hidden)},
        device="cpu",
        seed=0,
        verbose=0,
    )
    # SB3's default logger makes an empty SB3-<time> folder in the temp dir at every learn(); log nowhere.
    model.set_logger(Logger(folder=None, output_formats=[]))
    model.learn(total_timesteps=cfg.learning_starts + 100)

    def time_once() -> float:
        t = time.perf_counter()
        model.learn(total_timesteps=steps, reset_num_timesteps=False)
        return steps / (time.perf_counter() - t)

    return time_once
