"""The sensitivity study's switches, each in closed form: the consistent target of a 4-step episode by hand,
selection ranked by the immediate reward, snapshots every `snapshot_every` gradient steps, the progress
reward's scale; and that each switch's default is today's behaviour bit for bit."""

import numpy as np
import pandas as pd
import pytest
import torch

from aqrr.commands.cli import _parse_overrides
from aqrr.errors import ConfigError
from aqrr.learning.config import Config
from aqrr.learning.learner import Learner
from aqrr.learning.replay import Replay
from aqrr.learning.staging import EpisodeStager
from aqrr.learning.training import train
from aqrr.learning.variants import preset
from aqrr.world.env import DIAGONAL, PathPlanningVectorEnv

SMALL = dict(learning_starts=16, batch_size=8, buffer_size=64, max_episode_steps=40, target_sync=5)


def _run_episode(stager: EpisodeStager, rewards, terminated: bool):
    """Push one seed's episode of len(rewards) steps (obs t, next obs t + 1); everything it released."""
    parts = []
    for t, r in enumerate(rewards):
        last = t == len(rewards) - 1
        stager.push(
            np.ones(1, bool),
            np.full((1, 1), t, np.float32),
            np.zeros(1, np.int64),
            np.array([r]),
            np.full((1, 1), t + 1, np.float32),
            np.array([terminated and last]),
            np.zeros(1, bool),
        )
        parts.append(stager.release(np.array([last]))[1])
    return {k: np.concatenate([b[k] for b in parts]) for k in parts[0]}


@pytest.mark.parametrize("terminated", [True, False])
def test_consistent_target_of_a_four_step_episode_by_hand(terminated):
    gamma = 0.5
    batch = _run_episode(EpisodeStager(1, 10, 1, 1, gamma, "consistent"), [1.0, 2.0, 3.0, 4.0], terminated)
    # r'_t: 1 + .5·2 + .25·3 + .125·4 = 3.25; 2 + .5·3 + .25·4 = 4.5; 3 + .5·4 = 5; 4
    assert np.allclose(batch["reward"], [3.25, 4.5, 5.0, 4.0])
    # No γQ̂(s') on top: a terminated episode bootstraps nowhere; a truncated one from its last
    # observation s_4, discounted by γ^(4 - t).
    want = [0.0] * 4 if terminated else [0.0625, 0.125, 0.25, 0.5]
    assert np.allclose(batch["discount"], want)
    assert list(batch["next_obs"][:, 0]) == [4.0] * 4


def test_paper_and_off_are_unchanged_beside_consistent():
    """'paper' keeps Formula 9's bootstrap from s_{t+1}; 'off' stores r_t."""
    paper = _run_episode(EpisodeStager(1, 10, 1, 1, 0.5, "paper"), [1.0, 2.0, 3.0, 4.0], False)
    off = _run_episode(EpisodeStager(1, 10, 1, 1, 0.5, "off"), [1.0, 2.0, 3.0, 4.0], False)
    assert np.allclose(paper["reward"], [3.25, 4.5, 5.0, 4.0]) and np.allclose(paper["discount"], 0.5)
    assert list(paper["next_obs"][:, 0]) == [1, 2, 3, 4]
    assert np.allclose(off["reward"], [1, 2, 3, 4]) and list(off["next_obs"][:, 0]) == [1, 2, 3, 4]


def test_consistent_takes_one_step_transitions_only():
    with pytest.raises(ConfigError, match="takes n_step=1"):
        Config(redistribution="consistent", n_step=3)


def test_selection_ranks_by_the_immediate_reward_when_asked():
    """Immediate rewards [1, 5, 1, 1] redistribute (γ = 1) to r' = [8, 7, 2, 1]: the top candidate by the
    stored r' is slot 0, by the immediate reward slot 1."""
    base = Config(
        redistribution="paper",
        gamma=1.0,
        selection="reward_prioritized",
        batch_size=1,
        buffer_size=4,
        learning_starts=1,
        expand_c=4.0,
        top_h=1.0,
        target_cache=False,
    )
    picks = {}
    for key in ("stored", "reward"):
        cfg = base.replace(prio_key=key)
        stager = EpisodeStager(1, 10, 1, 1, cfg.gamma, cfg.redistribution, immediate=key == "reward")
        batch = _run_episode(stager, [1.0, 5.0, 1.0, 1.0], True)
        replay = Replay(cfg, 1, 1)
        replay.add(np.zeros(4, np.int64), batch)
        assert np.allclose(replay.pools[0].data["reward"][0].numpy(), [8, 7, 2, 1])
        if key == "reward":
            assert np.allclose(replay.pools[0].data["immediate"][0].numpy(), [1, 5, 1, 1])

        class _Streams:  # four candidates, drawn as slots 0..3 in order
            def uniform(self, n, rows=None, drawing=None):
                return torch.tensor([[0.0, 0.25, 0.5, 0.75][:n] + [0.0] * max(0, n - 4)])

        picks[key] = replay.sample(_Streams())["obs"][0, 0, 0].item()
    assert picks == {"stored": 0.0, "reward": 1.0}  # the obs of slot t is t


def _learner_after(steps: int, **cfg_fields) -> Learner:
    cfg = Config(avg_k=3, batch_size=2, buffer_size=8, learning_starts=1, hidden=(4,), **cfg_fields)
    learner = Learner(cfg, [0], obs_dim=2, n_actions=2)
    batch = {
        "obs": torch.zeros(1, 2, 2),
        "next_obs": torch.ones(1, 2, 2),
        "action": torch.zeros(1, 2, dtype=torch.long),
        "reward": torch.ones(1, 2),
        "discount": torch.full((1, 2), 0.5),
    }
    for _ in range(steps):
        learner.learn(torch.ones(1, dtype=torch.bool), batch)
    return learner


def test_snapshots_every_snapshot_every_gradient_steps():
    # The initial copy is snapshot 1; then one per snapshot_every (here 2) steps, not per target_sync (10).
    assert int(_learner_after(7, target_sync=10, snapshot_every=2).snap_count[0]) == 1 + 3
    assert int(_learner_after(7, target_sync=10).snap_count[0]) == 1
    assert int(_learner_after(10, target_sync=10).snap_count[0]) == 2
    with pytest.raises(ConfigError, match="snapshot_every must be None or an integer >= 1"):
        Config(snapshot_every=0)


@pytest.mark.parametrize(
    "field, value", [("snapshot_every", 5), ("prio_key", "stored"), ("progress_scale", 10.0)]
)
def test_each_default_is_todays_training_bit_for_bit(field, value):
    """The default (None: every target sync; 'stored'; 10) and the explicit value of today's behaviour
    train the same bits (SMALL's target_sync is 5)."""
    cfg = preset("aqrr").replace(episodes=4, **SMALL)
    a = train(cfg, [0, 1], scenario="random", progress=False)
    b = train(cfg.replace(**{field: value}), [0, 1], scenario="random", progress=False)
    pd.testing.assert_frame_equal(a.episodes.drop(columns="wall_time"), b.episodes.drop(columns="wall_time"))
    assert all(torch.equal(x, y) for x, y in zip(a.weights, b.weights, strict=True))


def test_prio_key_reward_trains_differently_under_redistribution():
    cfg = preset("aqrr").replace(episodes=6, **SMALL)
    a = train(cfg, [0], scenario="fixed", progress=False)
    b = train(cfg.replace(prio_key="reward"), [0], scenario="fixed", progress=False)
    assert not all(torch.equal(x, y) for x, y in zip(a.weights, b.weights, strict=True))


def test_progress_scale_scales_the_progress_reward_only():
    rewards = {}
    for scale in (0.0, 1.0, 10.0):
        env = PathPlanningVectorEnv(num_envs=1, scenario="fixed", progress_scale=scale)
        env.reset(seed=0)
        start = np.linalg.norm(env.goals[0] - env.positions[0])
        _, _, _, _, info = env.step(np.array([2]))
        moved = start - np.linalg.norm(env.goals[0] - env.positions[0])
        rewards[scale] = (info["reward_progress"][0], info["reward_turn"][0], info["reward_near"][0])
        assert rewards[scale][0] == pytest.approx(scale * moved / DIAGONAL, rel=1e-12, abs=1e-15)
    assert rewards[0.0][0] == 0.0 and rewards[1.0][1:] == rewards[10.0][1:]
    with pytest.raises(ConfigError, match="progress_scale must be a finite number >= 0"):
        Config(progress_scale=-1.0)


def test_cli_reads_the_new_fields():
    cfg = _parse_overrides(
        Config(),
        [
            ("snapshot_every", "20"),
            ("prio_key", "reward"),
            ("progress_scale", "1"),
            ("redistribution", "consistent"),
        ],
    )
    assert (cfg.snapshot_every, cfg.prio_key, cfg.progress_scale, cfg.redistribution) == (
        20,
        "reward",
        1.0,
        "consistent",
    )
    assert _parse_overrides(cfg, [("snapshot_every", "none")]).snapshot_every is None
    with pytest.raises(ConfigError, match="snapshot_every: cannot read 'x' as an int or none"):
        _parse_overrides(cfg, [("snapshot_every", "x")])


@pytest.mark.parametrize("terminated", [True, False])
def test_mixed_target_of_a_four_step_episode_by_hand(terminated):
    gamma, beta, rewards = 0.5, 0.25, [1.0, 2.0, 3.0, 4.0]
    b = _run_episode(EpisodeStager(1, 10, 1, 1, gamma, "mixed", beta=beta), rewards, terminated)
    togo = np.array([3.25, 4.5, 5.0, 4.0])
    assert np.allclose(b["reward"], beta * togo + (1 - beta) * np.array(rewards))
    # The one-step part bootstraps from s_{t+1} with weight (1 - β) γ, except the terminal step.
    assert list(b["next_obs"][:, 0]) == [1, 2, 3, 4]
    assert np.allclose(b["discount"], [(1 - beta) * gamma] * 3 + [0.0 if terminated else (1 - beta) * gamma])
    # The consistent part bootstraps from s_L only after a truncation, with weight β γ^(L - t).
    assert list(b["next_obs2"][:, 0]) == [4, 4, 4, 4]
    want2 = [0.0] * 4 if terminated else [beta * gamma**k for k in (4, 3, 2, 1)]
    assert np.allclose(b["discount2"], want2)


def _targets(redistribution: str, beta: float, terminated: bool) -> torch.Tensor:
    """The learner's targets of a 4-step episode's transitions stored under `redistribution`."""
    cfg = Config(
        redistribution=redistribution,
        beta=beta,
        gamma=0.5,
        hidden=(4,),
        batch_size=4,
        buffer_size=8,
        learning_starts=1,
    )
    stager = EpisodeStager(1, 10, 1, 1, cfg.gamma, redistribution, beta=beta)
    b = _run_episode(stager, [1.0, -2.0, 0.5, 4.0], terminated)
    learner = Learner(cfg, [3], obs_dim=1, n_actions=2)
    batch = {k: torch.as_tensor(v)[None] for k, v in b.items() if k != "obstacle"}
    return learner.target({**batch, "action": batch["action"].long()})


@pytest.mark.parametrize("terminated", [True, False])
def test_mixed_at_beta_0_is_ddqn_and_at_beta_1_is_consistent(terminated):
    assert torch.equal(_targets("mixed", 0.0, terminated), _targets("off", 0.0, terminated))
    assert torch.equal(_targets("mixed", 1.0, terminated), _targets("consistent", 0.0, terminated))
    assert not torch.allclose(_targets("mixed", 0.5, terminated), _targets("off", 0.0, terminated))
    with pytest.raises(ConfigError, match="beta must be in"):
        Config(redistribution="mixed", beta=1.5)


@pytest.mark.parametrize("selection", ["uniform", "reward_prioritized", "classified"])
def test_mixed_and_consistent_train_under_every_selection(selection):
    for mode in ("mixed", "consistent"):
        cfg = preset("ddqn").replace(
            redistribution=mode, selection=selection, prio_key="reward", episodes=3, **SMALL
        )
        res = train(cfg, [0, 1], scenario="random", progress=False)
        assert len(res.episodes) == 6 and np.isfinite(res.episodes["mean_loss"].dropna()).all()
