"""`aqrr cartpole`: its greedy evaluation and its plumbing. The full budget (several minutes) is not run here:
it is a benchmark-like command, and its measured results are in docs/learner.md ("Beyond path planning")."""

import json

import gymnasium as gym
import numpy as np
import pytest
import torch

from aqrr.commands.cartpole import CARTPOLE, greedy_returns, solve_cartpole
from aqrr.commands.cli import main
from aqrr.errors import ConfigError
from aqrr.learning.nets import init_params, q_values


def test_greedy_returns_are_each_seeds_mean_over_its_own_seeded_episodes():
    """Against a plain loop over single envs: sub-env j is seeded 1000 + j and plays training seed
    j // episodes, and a return stops counting at its episode's end."""
    n_seeds, episodes = 3, 4
    weights = init_params([5, 6, 7], (4, *CARTPOLE.hidden, 2))
    got = greedy_returns(weights, n_seeds, episodes, seed=1000)
    want = np.zeros((n_seeds, episodes))
    for j in range(n_seeds * episodes):
        seed_weights = [w[j // episodes : j // episodes + 1] for w in weights]
        env = gym.make("CartPole-v1")
        obs, _ = env.reset(seed=1000 + j)
        done = False
        while not done:
            with torch.no_grad():
                x = torch.as_tensor(obs, dtype=torch.float32).view(1, 1, -1)
                action = int(q_values(seed_weights, x).argmax(-1))
            obs, reward, terminated, truncated, _ = env.step(action)
            want[j // episodes, j % episodes] += reward
            done = terminated or truncated
    np.testing.assert_array_equal(got, want.mean(axis=1))
    assert len(set(want.ravel())) > 1  # the episodes differ, so a wrong seeding or grouping would show


def test_cartpole_command_reports_every_seed_and_exits_1_when_not_solved(capsys):
    """Two episodes end before learning starts (1,000 stored transitions), so the nets are untrained and far
    from 475; the verdict and the exit code must say so. Two workers, and the thread count is restored."""
    threads = torch.get_num_threads()
    code = main(["cartpole", "--seeds", "3", "--episodes", "2", "--workers", "2", "--json"])
    captured = capsys.readouterr()
    out = json.loads(captured.out)
    assert "train CartPole-v1 (2 workers)" in captured.err  # the progress bar names the env, not a scenario
    assert torch.get_num_threads() == threads
    assert out["seeds"] == 3 and out["episodes"] == 2 and out["workers"] == 2
    assert len(out["greedy_returns"]) == 3 and all(8 <= r <= 500 for r in out["greedy_returns"])
    assert out["median_greedy_return"] == float(np.median(out["greedy_returns"]))
    assert 3 * 2 * 8 <= out["env_steps"] < 1000  # every episode lasts at least 8 steps
    assert out["solved"] is False and code == 1


def test_cartpole_command_prints_a_summary_and_rejects_bad_input(capsys):
    assert main(["cartpole", "--seeds", "1", "--episodes", "1", "--workers", "1"]) == 1
    with pytest.raises(ConfigError, match="must be > 0"):
        solve_cartpole(2, 1, workers=0, progress=False)
    captured = capsys.readouterr()
    assert "train CartPole-v1" in captured.err
    text = captured.out
    assert "ddqn on CartPole-v1, 1 seeds x 1 episodes" in text and "not solved (needs >= 475)" in text
    with pytest.raises(SystemExit) as exited:
        main(["cartpole", "--seeds", "0"])
    assert exited.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--seeds" in err and "must be > 0" in err
