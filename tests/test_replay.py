"""Closed-form tests of what replay stores and how batches are chosen."""

import numpy as np
import pytest
import torch

from aqrr.learning.config import Config
from aqrr.learning.replay import Replay, Ring, prioritized_keys, prioritized_torch, reward_prioritized
from aqrr.learning.staging import EpisodeStager, reward_to_go
from aqrr.learning.streams import SeedStreams


def run_episode(stager, length, end, rewards=None, E=1):
    """Push one episode of `length` steps with obs = step index and reward 1 (or `rewards`); the last step
    terminates (end='terminated') or is truncated (end='truncated'). Returns everything released."""
    released = []
    for t in range(length):
        last = t == length - 1
        obs = np.full((E, 1), t, np.float32)
        nxt = np.full((E, 1), t + 1, np.float32)
        r = np.full(E, 1.0 if rewards is None else rewards[t])
        term = np.full(E, last and end == "terminated")
        ended = np.full(E, last)
        stager.push(np.ones(E, bool), obs, np.zeros(E, np.int64), r, nxt, term, np.zeros(E, bool))
        released.append(stager.release(ended))
    e_idx = np.concatenate([e for e, _ in released])
    batch = {k: np.concatenate([b[k] for _, b in released]) for k in released[0][1]}
    return e_idx, batch


@pytest.mark.parametrize("n", [1, 2, 3, 5])
@pytest.mark.parametrize("length", [1, 2, 4, 7])
@pytest.mark.parametrize("end", ["terminated", "truncated"])
def test_n_step_returns_by_formula(n, length, end):
    gamma = 0.5
    rewards = [3.0**t for t in range(length)]  # all different, so a sum over the wrong steps shows
    stager = EpisodeStager(1, 10, 1, n, gamma, "off")
    _, b = run_episode(stager, length, end, rewards)
    steps = b["obs"][:, 0].astype(int)  # obs = the step index
    assert sorted(steps) == list(range(length))  # every step stored exactly once
    for row, t in enumerate(steps):
        m = min(n, length - t)  # the window stops at the episode's end
        assert b["reward"][row] == pytest.approx(sum(gamma**k * rewards[t + k] for k in range(m)))
        assert b["next_obs"][row, 0] == t + m
        reaches_end = t + m == length
        expected_discount = 0.0 if (reaches_end and end == "terminated") else gamma**m
        assert b["discount"][row] == pytest.approx(expected_discount)


def test_n_step_returns_survive_the_ring_wrapping_around():
    """Episodes of two seeds (terminated and truncated ends) through the stager into a ring of 5 slots that
    wraps several times: the ring holds each seed's last 5 transitions, each with the n-step return,
    next state and discount of the formula."""
    gamma, n, cap = 0.5, 3, 5
    episodes = {
        0: [(4, "terminated"), (3, "truncated"), (6, "terminated")],
        1: [(7, "truncated"), (2, "terminated")],
    }
    stager, ring = EpisodeStager(2, 10, 1, n, gamma, "off"), Ring(2, cap, 1)
    expected = {0: [], 1: []}
    for e, eps in episodes.items():
        mask = np.arange(2) == e
        for k, (length, end) in enumerate(eps):
            rewards = [3.0**t + k for t in range(length)]
            for t in range(length):
                last = t == length - 1
                obs, nxt = np.full((2, 1), 100.0 * k + t), np.full((2, 1), 100.0 * k + t + 1)
                term = mask & (last and end == "terminated")
                stager.push(
                    mask, obs, np.zeros(2, np.int64), np.full(2, rewards[t]), nxt, term, np.zeros(2, bool)
                )
                ring.add(*stager.release(mask & last))
            for t in range(length):
                m = min(n, length - t)
                discount = 0.0 if (t + m == length and end == "terminated") else gamma**m
                R = sum(gamma**j * rewards[t + j] for j in range(m))
                expected[e].append((100.0 * k + t, R, 100.0 * k + t + m, discount))
    assert ring.size.tolist() == [cap, cap]
    for e in (0, 1):
        slots = (ring.ptr[e] - cap + np.arange(cap)) % cap  # oldest to newest
        got = zip(
            ring.data["obs"][e, slots, 0].tolist(),
            ring.data["reward"][e, slots].tolist(),
            ring.data["next_obs"][e, slots, 0].tolist(),
            ring.data["discount"][e, slots].tolist(),
            strict=True,
        )
        for g, x in zip(got, sorted(expected[e])[-cap:], strict=True):
            assert g == pytest.approx(x)


def test_without_redistribution_transitions_enter_after_n_minus_1_steps():
    stager = EpisodeStager(1, 10, 1, 3, 0.9, "off")
    counts = []
    for t in range(5):
        stager.push(
            np.ones(1, bool),
            np.zeros((1, 1)),
            np.zeros(1, np.int64),
            np.ones(1),
            np.zeros((1, 1)),
            np.zeros(1, bool),
            np.zeros(1, bool),
        )
        e, _ = stager.release(np.array([t == 4]))
        counts.append(len(e))
    assert counts == [0, 0, 1, 1, 3]


def test_reward_to_go_is_lfilters_result_bit_for_bit():
    """The compiled recursion replaced scipy.signal.lfilter (the study's runs were trained with lfilter): the
    same float64 sums, on the env's reward scale and on wilder ones, for episodes of 1 to 1000 steps."""
    from scipy.signal import lfilter

    rng = np.random.default_rng(0)
    for length in (1, 2, 3, 17, 1000):
        for rewards in (
            rng.choice([-1.0, -0.01, 0.0, 0.2, 1.0], size=length) * rng.uniform(0.5, 2.0, size=length),
            rng.normal(0.0, 1e3, size=length),
        ):
            for gamma in (0.6, 0.99, 0.5):
                want = lfilter([1.0], [1.0, -gamma], rewards[::-1])[::-1]
                assert np.array_equal(reward_to_go(rewards, gamma), want)


def test_redistribution_of_a_four_step_episode_by_hand():
    gamma = 0.5
    rewards = [1.0, 2.0, 3.0, 4.0]
    # r'_3 = 4, r'_2 = 3 + 0.5*4 = 5, r'_1 = 2 + 0.5*5 = 4.5, r'_0 = 1 + 0.5*4.5 = 3.25
    expected = [3.25, 4.5, 5.0, 4.0]
    assert np.allclose(reward_to_go(np.array(rewards), gamma), expected)
    stager = EpisodeStager(1, 10, 1, 1, gamma, "paper")
    released = []
    for t, r in enumerate(rewards):
        stager.push(
            np.ones(1, bool),
            np.full((1, 1), t),
            np.zeros(1, np.int64),
            np.array([r]),
            np.full((1, 1), t + 1),
            np.array([t == 3]),
            np.zeros(1, bool),
        )
        released.append(
            len(stager.release(np.array([t == 3]))[0]) if t < 3 else stager.release(np.array([True]))
        )
    assert released[:3] == [0, 0, 0]  # nothing enters before the episode ends
    _, b = released[3]
    assert np.allclose(b["reward"], expected)
    # Formula 9 literally: y = r' + γ Q̂(s') — the bootstrap stays on (except at the terminal step).
    assert np.allclose(b["discount"], [gamma, gamma, gamma, 0.0])


def test_redistribution_per_seed_with_a_truncated_and_a_terminated_episode():
    """Two seeds at once: seed 0's 3-step episode is truncated (its last step still bootstraps), seed 1's
    2-step episode terminates. Each seed's r' uses its own rewards only, and enters replay when its own
    episode ends."""
    gamma = 0.5
    stager = EpisodeStager(2, 10, 1, 1, gamma, "paper")
    rewards = {0: [1.0, 2.0, 3.0], 1: [4.0, 5.0]}
    released = []
    for t in range(3):
        live = np.array([True, t < 2])
        stager.push(
            live,
            np.full((2, 1), t),
            np.zeros(2, np.int64),
            np.array([rewards[0][t], rewards[1][t] if t < 2 else 0.0]),
            np.full((2, 1), t + 1),
            np.array([False, t == 1]),  # seed 0's end at t = 2 is a truncation
            np.zeros(2, bool),
        )
        released.append(stager.release(np.array([t == 2, t == 1])))
    assert [len(e) for e, _ in released] == [0, 2, 3]
    (e1, b1), (e0, b0) = released[1], released[2]
    assert list(e1) == [1, 1] and list(e0) == [0, 0, 0]
    # r'_t = r_t + Σ γ^k r_{t+k}: seed 1: 4 + 0.5·5, 5; seed 0: 1 + 0.5·2 + 0.25·3, 2 + 0.5·3, 3
    assert np.allclose(b1["reward"], [6.5, 5.0]) and np.allclose(b0["reward"], [2.75, 3.5, 3.0])
    assert np.allclose(b1["discount"], [gamma, 0.0])  # termination: no bootstrap
    assert np.allclose(b0["discount"], [gamma, gamma, gamma])  # truncation: bootstrap from the last s'
    assert list(b0["next_obs"][:, 0]) == [1, 2, 3]


def test_stager_keeps_seeds_apart():
    stager = EpisodeStager(2, 10, 1, 2, 1.0, "off")
    for t in range(3):
        mask = np.array([True, t < 2])  # seed 1 pushes only twice, then its episode ends
        stager.push(
            mask,
            np.full((2, 1), t),
            np.zeros(2, np.int64),
            np.array([1.0, 10.0]),
            np.full((2, 1), t + 1),
            np.array([False, t == 1]),
            np.zeros(2, bool),
        )
        e, b = stager.release(np.array([False, t == 1]))
        if t == 1:
            assert list(e) == [0, 1, 1] and list(b["reward"]) == [2.0, 20.0, 10.0]
            assert list(b["discount"]) == [1.0, 0.0, 0.0]


def test_ring_wraps_around_fifo():
    ring = Ring(2, capacity=5, obs_dim=1)

    def batch(values):
        v = np.asarray(values, np.float32)
        return {
            "obs": v[:, None],
            "action": np.zeros(len(v), np.int64),
            "reward": v,
            "next_obs": v[:, None],
            "discount": v,
            "obstacle": np.zeros(len(v), bool),
        }

    ring.add(np.array([0, 0, 0, 0, 1]), batch([0, 1, 2, 3, 100]))
    ring.add(np.array([0, 0, 0]), batch([4, 5, 6]))
    assert ring.size.tolist() == [5, 1]
    assert ring.ptr.tolist() == [2, 1]
    assert sorted(ring.data["reward"][0].tolist()) == [2, 3, 4, 5, 6]  # 0 and 1 were overwritten first
    assert ring.data["reward"][0].tolist() == [5, 6, 2, 3, 4]
    ring.add(np.zeros(12, np.int64), batch(np.arange(10, 22)))  # more than the capacity in one call
    assert sorted(ring.data["reward"][0].tolist()) == [17, 18, 19, 20, 21]
    assert ring.data["reward"][1, 0] == 100


def test_ring_memory_is_zeroed_and_outlives_its_mapping():
    import gc

    from aqrr.learning.replay import _zeros

    t = _zeros((3, 4, 5), "cpu")
    gc.collect()  # the mapping has no other reference: the tensor must keep it alive
    assert t.shape == (3, 4, 5) and t.dtype == torch.float32 and not t.any()
    t[1] = 2.0
    assert float(t.sum()) == 40.0


def test_ring_gather_returns_what_add_stored_and_leaves_the_cache_columns():
    ring = Ring(2, capacity=4, obs_dim=2, next_q_shape=(2, 3))
    ring.data["next_q"][1, 2] = 7.0  # as the learner's target cache would write it
    batch = {
        "obs": np.array([[1, 2], [3, 4]], np.float32),
        "action": np.array([4, 3]),
        "reward": np.array([0.5, -1.0], np.float32),
        "next_obs": np.array([[5, 6], [7, 8]], np.float32),
        "discount": np.array([0.6, 0.0], np.float32),
        "obstacle": np.zeros(2, bool),
    }
    ring.add(np.array([1, 1]), batch)
    ring.add(np.array([1]), {k: v[:1] for k, v in batch.items()})  # slot 2 now: its cached Q stays
    got = ring.gather(torch.tensor([[0, 0], [1, 2]]))
    assert got["action"].dtype == torch.int64 and got["action"][1].tolist() == [3, 4]
    assert torch.equal(got["reward"][1], torch.tensor([-1.0, 0.5]))
    assert torch.equal(got["discount"][1], torch.tensor([0.0, 0.6]))
    # the obs rows, then the next_obs rows, ones-extended
    assert got["states"][1].tolist() == [[3, 4, 1], [1, 2, 1], [7, 8, 1], [5, 6, 1]]
    assert torch.equal(got["obs"], got["states"][:, :2, :2])
    assert torch.equal(got["next_obs"], got["states"][:, 2:, :2])
    assert (got["next_q"][1, 1] == 7.0).all() and (got["next_q"][1, 0] == 0.0).all()
    assert got["states"][0].tolist() == [[0, 0, 1]] * 4  # seed 0 stored nothing: zeros, with the ones


def test_uniform_samples_only_stored_slots():
    ring = Ring(3, capacity=100, obs_dim=1)
    ring.size[:] = [1, 7, 100]
    slots = ring.uniform(torch.rand(3, 5000, generator=torch.Generator().manual_seed(0), dtype=torch.float64))
    for e, size in enumerate([1, 7, 100]):
        assert slots[e].min() >= 0 and slots[e].max() == size - 1
    assert len(torch.unique(slots[1])) == 7


def _keys(rewards, batch, h, seed):
    shape = (rewards.shape[0], prioritized_keys(rewards.shape[1], batch, h))
    return torch.rand(shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)


def test_reward_prioritized_top_k_and_fill():
    rewards = torch.tensor([[5.0, 1.0, 9.0, 3.0, 7.0, 2.0], [0.0, 0.0, 1.0, 0.0, 0.0, 2.0]])
    pick = reward_prioritized(rewards, batch=4, top_h=0.5, keys=_keys(rewards, 4, 0.5, 0))
    assert pick.shape == (2, 4)
    assert pick[0, :2].tolist() == [2, 4]  # the two highest rewards, in order
    assert pick[1, :2].tolist() == [5, 2]
    for row in range(2):
        assert len(set(pick[row].tolist())) == 4  # the fill is without replacement, disjoint from the top
    assert set(pick[0, 2:].tolist()) <= {0, 1, 3, 5}


def test_reward_prioritized_proportions_and_determinism():
    rewards = torch.arange(12.0).repeat(2000, 1)  # m = 12 candidates, batch 8, h = 0.5: top 4, fill 4 of 8
    pick = reward_prioritized(rewards, batch=8, top_h=0.5, keys=_keys(rewards, 8, 0.5, 1))
    assert (pick[:, :4] == torch.tensor([11, 10, 9, 8])).all()
    counts = torch.bincount(pick[:, 4:].flatten(), minlength=12).float() / 2000
    assert torch.allclose(counts[:8], torch.full((8,), 0.5), atol=0.04)  # each rest candidate: 4/8
    assert (counts[8:] == 0).all()
    again = reward_prioritized(rewards, batch=8, top_h=0.5, keys=_keys(rewards, 8, 0.5, 1))
    assert torch.equal(pick, again)


@pytest.mark.parametrize("h,expected_top", [(0.0, 0), (1.0, 8), (0.25, 2), (0.3125, 3)])  # 8*0.3125 = 2.5
def test_reward_prioritized_extremes_and_half_up(h, expected_top):
    rewards = torch.arange(12.0)[None]  # candidate i has reward i
    keys = _keys(rewards, 8, h, 0)
    pick = reward_prioritized(rewards, batch=8, top_h=h, keys=keys)
    top = list(range(11, 11 - expected_top, -1))
    assert pick[0, :expected_top].tolist() == top
    # The fill: the rest of the candidates (by reward, descending) taken in the order of their keys.
    rest = list(range(11 - expected_top, -1, -1))
    fill = [rest[i] for i in np.argsort(keys[0].numpy(), kind="stable")[: 8 - expected_top]]
    assert pick[0, expected_top:].tolist() == fill
    assert len(set(pick[0].tolist())) == 8  # without replacement


def test_reward_prioritized_compiled_equals_torch():
    """The CPU path against the torch path (the one other devices take), ties included: rewards from a
    few values, repeated candidates as sampling with replacement gives, -0.0 beside 0.0, and extremes."""
    g = torch.Generator().manual_seed(3)
    rewards = torch.randint(-3, 4, (50, 192), generator=g).float() / 2
    rewards[:, 100:] = rewards[:, :92]
    rewards[0] = -0.0
    rewards[1, ::2] = 0.0
    rewards[1, 1::4] = -0.0
    rewards[2, :4] = torch.tensor([float("inf"), -float("inf"), 3.0e38, -1.0e-45])
    rewards[3] = torch.randn(192, generator=g)
    for h in (0.0, 0.5, 0.3125, 1.0):
        keys = _keys(rewards, 128, h, 4)
        n_top = round(128 * h + 1e-9)
        compiled = reward_prioritized(rewards, batch=128, top_h=h, keys=keys)
        assert torch.equal(compiled, prioritized_torch(rewards, 128, n_top, keys))


def test_reward_prioritized_fill_order_equals_stable_argsort():
    """The fill's integer-key sort against numpy's stable argsort: ties among the uniforms, the streams'
    own uniforms, and inputs that are not k·2^-53 (which take the argsort)."""
    from aqrr.learning.replay import _ascending_stable_order
    from aqrr.learning.streams import SeedStreams

    g = np.random.default_rng(5)
    cases = [
        SeedStreams(range(40)).uniform(128).numpy(),
        g.integers(0, 4, (40, 128)) * 2.0**-53,  # many ties, tiny values
        np.floor(g.random((40, 128)) * 8) / 8,  # ties at exact binary fractions
        g.random((40, 128)) / 3,  # not multiples of 2^-53 in general: the fallback
        np.where(g.random((40, 128)) < 0.1, np.nan, -g.random((40, 128))),  # outside [0, 1): the fallback
        np.zeros((3, 1)),
    ]
    for u in cases:
        assert np.array_equal(_ascending_stable_order(u), np.argsort(u, axis=1, kind="stable"))


def _batch(obstacle, reward):
    n = len(reward)
    return {
        "obs": np.zeros((n, 1), np.float32),
        "action": np.zeros(n, np.int64),
        "reward": np.asarray(reward, np.float32),
        "next_obs": np.zeros((n, 1), np.float32),
        "discount": np.ones(n, np.float32),
        "obstacle": np.asarray(obstacle),
    }


def test_classified_routing_and_share():
    cfg = Config(selection="classified", batch_size=10, buffer_size=40, learning_starts=1)
    replay = Replay(cfg, n_envs=2, obs_dim=1)
    # Seed 0: 3 obstacle transitions (reward -1) and 5 others (reward +1); seed 1: others only.
    e = np.array([0] * 8 + [1] * 4)
    obstacle = [True, False, True, False, False, True, False, False] + [False] * 4
    reward = [-1.0 if o else 1.0 for o in obstacle]
    replay.add(e, _batch(obstacle, reward))
    assert replay.pools[0].size.tolist() == [3, 0] and replay.pools[1].size.tolist() == [5, 4]
    assert (replay.pools[0].data["reward"][0, :3] == -1).all()
    assert replay.size.tolist() == [8, 4]
    replay.pool_loss[:] = torch.tensor([[3.0, 3.0], [1.0, 1.0]], dtype=torch.float64)  # share 0.75
    assert torch.allclose(replay.obstacle_share(), torch.tensor([0.75, 0.75], dtype=torch.float64))
    b = replay.sample(SeedStreams([0, 1]))
    assert (b["reward"][0] == -1).sum() == 8  # round(0.75 * 10) rows from the obstacle pool
    assert (b["reward"][1] == 1).all()  # an empty obstacle pool gives the whole batch to the other
    replay.pool_loss[:] = torch.tensor([[100.0, 100.0], [1.0, 1.0]], dtype=torch.float64)
    assert replay.obstacle_share()[0] == pytest.approx(0.9)  # clipped


def test_classified_running_loss_follows_td_errors():
    cfg = Config(selection="classified", batch_size=4, buffer_size=40, learning_starts=1, ecms_loss_decay=0.5)
    replay = Replay(cfg, n_envs=1, obs_dim=1)
    replay.observe_td(torch.tensor([[True, True, False, False]]), torch.tensor([[4.0, 2.0, 1.0, 1.0]]))
    assert replay.pool_loss[:, 0].tolist() == [0.5 * 1 + 0.5 * 3.0, 0.5 * 1 + 0.5 * 1.0]
