"""`aqrr cartpole`: the learner beyond path planning, `ddqn` trained on CartPole-v1 through make_vec.

The paper says it tested on CartPole-v1. This command shows the `ddqn` preset solving it within a fixed budget
(docs/learner.md, "Beyond path planning"): the median of 8 training seeds must reach a greedy return of at
least 475 (gymnasium's threshold for CartPole-v1), each seed judged on its final weights over 10 greedy
episodes. It is a benchmark-like command, not a test: at 5 to 15 minutes on the development machine
(docs/learner.md) it would push CI past its 20 minutes on a slow host. CI checks its plumbing at a tiny
budget instead.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from aqrr.learning.variants import preset

CARTPOLE = preset("ddqn").replace(
    gamma=0.99, lr=5e-4, episodes=500, eps_decay_episodes=250, target_sync=250, max_episode_steps=500,
    learning_starts=1000, buffer_size=250_000, target_cache=False,
)  # fmt: skip
# gamma 0.99: the paper's 0.6 is for path planning. The buffer holds a whole training, so that the failures
# of early episodes are not forgotten once the policy is good (docs/learner.md says how this budget was
# chosen). target_cache=False: with one snapshot and a buffer of up to 125k transitions per seed, each sync's
# refresh evaluates more rows (size / 250 per step) than the 128 next states per step it saves; the same bits
# either way (checked over the first 20,000 steps, which took 149 s without it and 177 s with it, back to
# back on a slow AMD host; ad hoc).
SOLVED = 475.0  # gymnasium's reward_threshold for CartPole-v1
SEEDS = 8
EVAL_EPISODES = 10
EVAL_SEED = 1000


def greedy_returns(weights, n_seeds: int, episodes: int, seed: int) -> np.ndarray:
    """Mean greedy return per training seed over `episodes` CartPole episodes, all in one vector env.

    Sub-env j (seeded seed + j) plays training seed j // episodes; a return counts up to its episode's end."""
    import gymnasium as gym

    from aqrr.learning.nets import q_values

    env = gym.make_vec("CartPole-v1", num_envs=n_seeds * episodes, vectorization_mode="sync")
    obs, _ = env.reset(seed=seed)
    total = np.zeros(n_seeds * episodes)
    running = np.ones(n_seeds * episodes, bool)
    while running.any():
        with torch.no_grad():
            x = torch.as_tensor(obs, dtype=torch.float32).view(n_seeds, episodes, -1)
            action = q_values(weights, x).argmax(-1).view(-1).numpy()
        obs, reward, terminated, truncated, _ = env.step(action)
        total += reward * running
        running &= ~(terminated | truncated)
    env.close()
    return total.reshape(n_seeds, episodes).mean(axis=1)


def solve_cartpole(
    seeds: int = SEEDS, episodes: int | None = None, workers: int = 2, progress: bool = True
) -> dict:
    """Train `seeds` seeds (0 .. seeds - 1) of the budget above and judge their final weights greedily.

    Each worker runs one torch thread, as the documented results were measured: float sums may round
    differently with more, and CartPole's final weights are sensitive to that. `episodes` overrides the
    budget's 500 (for a quick check of the plumbing; the verdict then says little)."""
    from aqrr.errors import ConfigError
    from aqrr.learning.training import train

    if seeds < 1 or workers < 1 or (episodes is not None and episodes < 1):
        raise ConfigError(f"seeds, episodes and workers must be > 0, got {seeds}, {episodes}, {workers}")
    cfg = CARTPOLE if episodes is None else CARTPOLE.replace(episodes=episodes)
    workers = min(workers, seeds)
    before = torch.get_num_threads()
    torch.set_num_threads(workers)  # train gives each of its workers get_num_threads() // workers threads
    start = time.perf_counter()
    try:
        result = train(cfg, list(range(seeds)), env_id="CartPole-v1", progress=progress, workers=workers)
    finally:
        torch.set_num_threads(before)
    wall = time.perf_counter() - start
    returns = greedy_returns(result.weights, seeds, EVAL_EPISODES, EVAL_SEED)
    median = float(np.median(returns))
    return {
        "seeds": seeds,
        "episodes": cfg.episodes,
        "env_steps": int(result.episodes["steps"].sum()),
        "train_seconds": round(wall, 1),
        "workers": workers,
        "greedy_returns": [float(r) for r in returns],
        "median_greedy_return": median,
        "threshold": SOLVED,
        "solved": median >= SOLVED,
    }
