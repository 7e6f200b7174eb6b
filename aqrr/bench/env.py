"""Throughput of the vector env: ``benchmark_env`` (env-steps/s) and ``benchmark_maps`` (map generation)."""

from __future__ import annotations

import statistics
import time

import numpy as np

from aqrr.world import maps
from aqrr.world.env import PathPlanningVectorEnv
from aqrr.world.scenarios import SCENARIOS


def benchmark_env(
    num_envs: int = 100,
    scenario: str = "random",
    steps: int = 2000,
    seed: int = 0,
    repeats: int = 3,
    collision_terminates: bool = True,
) -> dict:
    """Aggregated env-steps/s (num_envs * steps / seconds, median of ``repeats``) under uniformly random
    actions, autoresets included. Random actions end episodes after about 20 steps, so on ``random`` the
    map generation of the resets weighs a lot; ``collision_terminates=False`` measures the stepping alone
    (episodes then end only by truncation or by luck at the goal)."""
    env = PathPlanningVectorEnv(
        num_envs=num_envs, scenario=scenario, collision_terminates=collision_terminates
    )
    actions = np.random.default_rng(seed).integers(0, env.single_action_space.n, size=(steps, num_envs))
    rates, cpu_rates, resets = [], [], 0
    for rep in range(repeats):
        env.reset(seed=seed + rep * num_envs)
        resets = 0
        t0, c0 = time.perf_counter(), time.process_time()
        for a in actions:
            resets += int(env.step(a)[4]["autoreset"].sum())
        rates.append(num_envs * steps / (time.perf_counter() - t0))
        cpu_rates.append(num_envs * steps / (time.process_time() - c0))
    return {
        "scenario": scenario,
        "collision_terminates": collision_terminates,
        "num_envs": num_envs,
        "steps": steps,
        "repeats": repeats,
        "env_steps_per_s": statistics.median(rates),
        "env_steps_per_s_all": rates,
        # Per second of this process's CPU time: what wall time would be on an idle machine (shared boxes).
        "env_steps_per_cpu_s": statistics.median(cpu_rates),
        "resets_per_1000_env_steps": 1000.0 * resets / (num_envs * steps),
        "n_obstacles": maps.MAX_OBSTACLES,  # obstacle slots every step is computed against
    }


def benchmark_maps(n_maps: int = 2000, first_seed: int = 2**40) -> dict:
    """Mean time to generate one accepted random map, bypassing the cache (seeds no one else uses)."""
    generate = maps._random_map.__wrapped__
    t0, c0 = time.perf_counter(), time.process_time()
    for s in range(first_seed, first_seed + n_maps):
        generate(s)
    seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {
        "n_maps": n_maps,
        "ms_per_map": 1000.0 * seconds / n_maps,
        "cpu_ms_per_map": 1000.0 * cpu / n_maps,
    }


def detour_summary(scenario: str, map_seeds) -> dict:
    """The detour (shortest path / straight line) over the maps of `map_seeds`: mean, percentiles, max, and
    the share at least BLOCKED_MIN_DETOUR (docs/environment.md, "Blocked maps")."""
    import numpy as np

    from aqrr.world.scenarios import make_map

    d = np.array([maps.detour(make_map(scenario, s)) for s in map_seeds])
    q10, q50, q90 = np.quantile(d, [0.1, 0.5, 0.9])
    return {
        "scenario": scenario,
        "maps": len(d),
        "mean": float(d.mean()),
        "p10": float(q10),
        "p50": float(q50),
        "p90": float(q90),
        "max": float(d.max()),
        "share_at_least_min_detour": float((d >= maps.BLOCKED_MIN_DETOUR).mean()),
        "share_unblocked": float((d <= 1.0 + 1e-12).mean()),
    }


def main(argv=None) -> int:
    import argparse

    p = argparse.ArgumentParser(
        prog="python -m aqrr.bench.env",
        description="The vector env's env-steps/s (100 sub-envs, random actions, autoresets) on every "
        "scenario and without resets, then map generation's time per map. What each figure means: "
        "docs/speed.md.",
    )
    p.add_argument("--detours", action="store_true", help="print the maps' detour statistics instead")
    if p.parse_args(argv).detours:
        print(detour_summary("random", range(2000)))
        print(detour_summary("blocked", range(300)))
        return 0
    for sc in SCENARIOS:
        print(benchmark_env(scenario=sc))
    print(benchmark_env(scenario="random", collision_terminates=False))
    print(benchmark_maps())
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
