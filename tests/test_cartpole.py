"""The learner is not tied to the path-planning env: `ddqn` solves CartPole-v1 through gymnasium.make_vec.

The budget (documented in docs/learner.md): 8 seeds x 500 episodes, ε decaying over 250 episodes, γ = 0.99
(the paper's 0.6 is for path planning), Adam lr 5e-4, target sync every 250 gradient steps, a buffer that
holds a whole training (250k), no target cache; everything else is the `ddqn` preset. About 0.8 M env steps
in all, on two worker processes; several minutes on this 2-core machine, hence `slow`.
"""

import gymnasium as gym
import numpy as np
import pytest
import torch

from aqrr.config import preset
from aqrr.learner import train
from aqrr.nets import q_values

CARTPOLE = preset("ddqn").replace(
    gamma=0.99, lr=5e-4, episodes=500, eps_decay_episodes=250, target_sync=250, max_episode_steps=500,
    learning_starts=1000, buffer_size=250_000, target_cache=False,
)  # fmt: skip
# target_cache=False: with one snapshot and a buffer of up to 125k transitions per seed, each sync's refresh
# evaluates more rows (size / 250 per step) than the 128 next states per step it saves; the same bits either
# way (checked over the first 20,000 steps, which took 149 s without it and 177 s with it, back to back on a
# slow AMD host; ad hoc). The whole test took 692 s without it, against 737 s with it in a run at another
# time.


def greedy_returns(weights, n_seeds: int, episodes: int, seed: int) -> np.ndarray:
    """Mean greedy return per training seed over `episodes` CartPole episodes, all in one vector env."""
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
    return total.reshape(n_seeds, episodes).mean(axis=1)


@pytest.fixture
def one_thread():
    """The budget was measured with one torch thread; float sums may round differently with more."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.mark.slow
def test_ddqn_solves_cartpole(one_thread):
    """Judged on the final weights, so DQN's late collapses count against it: the median training must
    solve it (greedy return >= 475, gymnasium's threshold for CartPole-v1), not the best one."""
    result = train(CARTPOLE, list(range(8)), env_id="CartPole-v1", progress=False, workers=2)
    returns = greedy_returns(result.weights, 8, episodes=10, seed=1000)
    assert np.median(returns) >= 475, returns
