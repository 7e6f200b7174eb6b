"""Greedy evaluation: every seed's final policy on a list of maps, all in one batched rollout."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from aqrr.errors import ConfigError
from aqrr.learning.config import check_device
from aqrr.learning.nets import q_values
from aqrr.learning.rundir import CONFIG, RunDir

EVAL_MAPS = 100
"""Held-out maps a scenario that draws maps is evaluated on unless told otherwise (params.yaml: eval.maps)."""


@dataclass
class EvalResult:
    table: pd.DataFrame
    """One row per (seed, map_seed): seed, map_seed (-1 = fixed map), success, collision, truncated, steps,
    return, path_length, shortest_path, optimality_ratio (path_length / shortest_path; NaN unless success).
    On a moving scenario also time_aware_path (aqrr.world.timed.time_aware_path's length; NaN where it finds
    none) and time_aware_ratio (path_length / time_aware_path; NaN unless success; the search merges states
    per cell, so it can dip a little under 1). There shortest_path is the static oracle's on the circles at
    step 0, and optimality_ratio no lower bound: circles may move out of the way. Still scenarios: the
    columns before these only."""
    paths: list[np.ndarray]
    """Robot positions [steps + 1, 2] of each row's rollout, in table order."""


def load_weights(run_dir: str | Path, device="cpu") -> dict:
    """A run's final networks, loaded as data (RunDir.read_weights)."""
    check_device(str(device))
    return RunDir(run_dir).read_weights(device)


def run_scenario(run_dir) -> str:
    """The scenario a run was trained on, from its run record."""
    path = Path(run_dir) / CONFIG
    if not path.exists():
        raise ConfigError(f"{run_dir} is not a run directory (no {CONFIG})")
    try:
        return RunDir(run_dir).read_config()["scenario"]
    except (ConfigError, KeyError, TypeError):
        raise ConfigError(f"{path} is not a run record of aqrr train (no scenario in it)") from None


def evaluate(
    run_dir,
    scenario: str | None = None,
    map_seeds=None,
    device: str = "cpu",
    max_steps: int | None = None,
    weights: dict | None = None,
    training_maps: bool = False,
) -> EvalResult:
    """Run every seed's greedy policy once on each map of `scenario` (default: the run's own). A scenario
    that draws maps runs on `map_seeds`, by default its first EVAL_MAPS held-out maps; seeds that training
    draws from too (below 2**31) only with training_maps=True."""
    from aqrr.world.env import REWARD_PROGRESS_SCALE, PathPlanningVectorEnv
    from aqrr.world.geometry import shortest_path
    from aqrr.world.scenarios import HELD_OUT_BASE
    from aqrr.world.scenarios import scenario as get_scenario

    scenario = scenario or run_scenario(run_dir)
    sc = get_scenario(scenario)
    if sc.draws_map_seeds and map_seeds is None:
        map_seeds = sc.eval_map_seeds(EVAL_MAPS)
    if sc.draws_map_seeds and not map_seeds:
        raise ConfigError(f"scenario {scenario!r} needs map seeds to evaluate on")
    map_list = [int(m) for m in map_seeds] if sc.draws_map_seeds else [-1]
    seen = [m for m in map_list if m < HELD_OUT_BASE] if sc.draws_map_seeds else []
    if seen and not training_maps:
        raise ConfigError(
            f"map seed {seen[0]} is in the training range [0, 2**31): pass training_maps=True to evaluate "
            f"on training maps, or use held-out ones (aqrr.world.scenarios: eval_map_seeds)"
        )
    w = weights if weights is not None else load_weights(run_dir, device)
    params = [p.to(device) for p in w["params"]]
    seeds, cfg = w["seeds"], w["config"]
    E, M = len(seeds), len(map_list)
    max_steps = max_steps or cfg["max_episode_steps"]

    env = PathPlanningVectorEnv(
        num_envs=E * M,
        scenario=scenario,
        max_episode_steps=max_steps,
        collision_terminates=cfg["collision_terminates"],
        progress_scale=cfg.get("progress_scale", REWARD_PROGRESS_SCALE),  # runs from before the field
    )
    options = {"map_seeds": np.tile(map_list, E)} if sc.draws_map_seeds else None
    obs, _ = env.reset(seed=0, options=options)  # the map seed fixes the map; the env seed is then unused
    running = np.ones(E * M, bool)
    result = {
        k: np.zeros(E * M, dtype)
        for k, dtype in (
            ("success", bool),
            ("collision", bool),
            ("truncated", bool),
            ("steps", int),
            ("return", float),
        )
    }
    track = [env.positions.copy()]
    while running.any():
        with torch.no_grad():
            x = torch.as_tensor(obs, device=device).view(E, M, -1)
            action = q_values(params, x).argmax(-1).view(-1).cpu().numpy()
        obs, reward, terminated, truncated, info = env.step(action)
        result["return"][running] += reward[running]
        result["steps"][running] += 1
        track.append(np.where(running[:, None], env.positions, track[-1]))
        done = running & (terminated | truncated)
        result["success"][done] = np.asarray(info["success"])[done]
        result["collision"][done] = np.asarray(info["collision"])[done]
        result["truncated"][done] = (truncated & ~terminated)[done]
        running &= ~done
        # What a finished sub-env does next is never read, and its reset would draw a map.
        env.skip_autoreset(~running)
    track = np.stack(track, axis=1)  # [E*M, T+1, 2]
    paths = [track[i, : result["steps"][i] + 1] for i in range(E * M)]
    path_length = np.array([np.linalg.norm(np.diff(p, axis=0), axis=1).sum() for p in paths])

    radius = env.robot_radius
    shortest = {}
    for m in map_list:
        the_map = sc.map(None if m < 0 else m)
        shortest[m] = shortest_path(the_map.start, the_map.goal, the_map.obstacles, radius)[0]
    table = pd.DataFrame(
        {
            "seed": np.repeat(seeds, M),
            "map_seed": np.tile(map_list, E),
            **result,
            "path_length": path_length,
            "shortest_path": [shortest[m] for m in np.tile(map_list, E)],
        }
    )
    ratio = table["path_length"] / table["shortest_path"]
    table["optimality_ratio"] = np.where(table["success"], ratio, math.nan)
    if sc.moving:  # still scenarios keep exactly the columns above
        timed = {
            m: time_aware_length(sc.map(None if m < 0 else m), radius, max_steps)
            for m in dict.fromkeys(map_list)
        }
        table["time_aware_path"] = [timed[m] for m in np.tile(map_list, E)]
        ratio = table["path_length"] / table["time_aware_path"]
        table["time_aware_ratio"] = np.where(table["success"], ratio, math.nan)
    return EvalResult(table, paths)


def time_aware_length(the_map, radius: float, max_steps: int) -> float:
    """The length of the time-aware path on a moving map (STEP_LENGTH a step, waits included), or NaN where
    none reaches the goal within max_steps; about 1.5 s a map, so evaluate computes it once per map."""
    from aqrr.world import timed
    from aqrr.world.dynamics import STEP_LENGTH

    steps, _ = timed.time_aware_path(the_map, clearance=radius, max_steps=max_steps)
    return STEP_LENGTH * steps if steps >= 0 else math.nan
