"""The learner's pieces against closed forms, and batched-over-seeds against separate runs."""

import copy
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from aqrr.learning.config import Config
from aqrr.learning.learner import Learner
from aqrr.learning.loop import keep_freed_memory
from aqrr.learning.nets import (
    StackedAdam,
    _weight_grad,
    flatten,
    forward,
    init_params,
    q_values,
    td_loss_grad,
    unflatten,
    with_ones,
)
from aqrr.learning.training import train
from aqrr.learning.variants import PRESETS


def constant_net(learner_params, values):
    """Make a stacked net output the constant Q-values `values` [E, A] whatever the input."""
    with torch.no_grad():
        for p in learner_params:
            p.zero_()
        learner_params[-1][:, 0, :] = torch.as_tensor(values, dtype=torch.float32)


def small_learner(cfg=None, seeds=(0,)):
    cfg = cfg or Config(hidden=(4,), batch_size=2, buffer_size=8, learning_starts=1)
    return Learner(cfg, list(seeds), obs_dim=3, n_actions=3)


def test_initial_weights_depend_only_on_the_seed():
    sizes = (10, 64, 64, 5)
    alone = init_params([7], sizes)
    batch = init_params([3, 7, 11], sizes)
    for a, b in zip(alone, batch, strict=True):
        assert torch.equal(a[0], b[1])
    assert not torch.equal(batch[0][0], batch[0][1])


def test_init_follows_torch_linear_bounds():
    w, b = init_params([0], (100, 50))
    assert w.abs().max() <= 0.1 and w.abs().max() > 0.09
    assert b.abs().max() <= 0.1


def test_averaged_target_with_known_snapshot_outputs():
    learner = small_learner(
        Config(hidden=(4,), avg_k=3, batch_size=2, buffer_size=8, learning_starts=1), seeds=(0, 1)
    )
    values = [
        [[1.0, 2.0, 3.0], [10.0, 20.0, 30.0]],
        [[4.0, 5.0, 6.0], [40.0, 50.0, 60.0]],
        [[7.0, 8.0, 9.0], [70.0, 80.0, 90.0]],
    ]  # [K, E, A]
    with torch.no_grad():
        for s in learner.snapshots:
            s.zero_()
        for k in range(3):
            learner.snapshots[-1][:, k, 0, :] = torch.tensor(values[k])
    x = torch.zeros(2, 2, 3)
    a = torch.tensor([[0, 2], [1, 1]])
    learner.snap_count[:] = torch.tensor([2, 5])  # seed 0 has 2 snapshots so far, seed 1 a full set of K = 3
    q = learner.averaged_target(x, a)
    assert torch.allclose(q[0], torch.tensor([(1 + 4) / 2, (3 + 6) / 2]))
    assert torch.allclose(q[1], torch.tensor([(20 + 50 + 80) / 3] * 2))


def test_double_q_target_takes_action_from_online_and_value_from_target():
    learner = small_learner()
    constant_net(learner.online, [[0.0, 0.0, 5.0]])  # online prefers action 2 ...
    constant_net(
        learner.snapshots, [[100.0, 50.0, -1.0]]
    )  # ... which the target values at -1 (its own max: 100)
    batch = {
        "next_obs": torch.zeros(1, 2, 3),
        "reward": torch.tensor([[1.0, 2.0]]),
        "discount": torch.tensor([[0.5, 0.0]]),
    }
    y = learner.target(batch)
    assert torch.allclose(y, torch.tensor([[1.0 + 0.5 * -1.0, 2.0]]))


def test_target_sync_every_c_steps_fills_snapshots_in_turn():
    cfg = Config(hidden=(4,), avg_k=2, target_sync=3, batch_size=2, buffer_size=8, learning_starts=1)
    learner = small_learner(cfg)
    batch = {
        "obs": torch.randn(1, 2, 3, generator=torch.Generator().manual_seed(0)),
        "action": torch.tensor([[0, 1]]),
        "reward": torch.ones(1, 2),
        "next_obs": torch.randn(1, 2, 3, generator=torch.Generator().manual_seed(1)),
        "discount": torch.full((1, 2), 0.5),
    }
    active = torch.tensor([True])
    initial = learner.flat.detach().clone()
    for step in range(1, 7):
        learner.learn(active, batch)
        if step == 3:
            assert torch.equal(learner.snap_flat[0, 1], learner.flat[0].detach())
            assert torch.equal(learner.snap_flat[0, 0], initial[0])
    assert learner.snap_count.item() == 3  # initial + syncs at steps 3 and 6
    # Compare whole parameter vectors: a single layer can stay put when its ReLUs are dead for the batch.
    assert not torch.equal(learner.snap_flat[0, 1], learner.flat[0].detach())  # still the step-3 copy
    assert torch.equal(learner.snap_flat[0, 0], learner.flat[0].detach())  # step 6 overwrote the oldest


@pytest.mark.parametrize("compact_grads", [False, True])
def test_stacked_adam_matches_torch_adam_per_seed_with_masks(compact_grads):
    torch.manual_seed(0)
    E = 8
    params = [torch.randn(E, 4, 2), torch.randn(E, 1, 2)]
    refs = [[p[e].clone().requires_grad_() for p in params] for e in range(E)]
    opts = [torch.optim.Adam(r, lr=0.01, fused=True) for r in refs]
    adam = StackedAdam(params, lr=0.01)
    masks = [
        [1, 1, 0, 1, 1, 1, 1, 1],  # one seed out: every row updated in place, the frozen one put back
        [1, 0, 0, 0, 0, 1, 0, 0],  # most out: only the active rows are updated
        [1, 1, 1, 1, 1, 1, 1, 1],
        [0, 1, 1, 1, 1, 1, 1, 0],
        [1, 1, 1, 1, 0, 0, 0, 1],
    ]  # seeds start and pause at different times
    for mask in masks:
        grads = [torch.randn_like(p) for p in params]
        on = torch.tensor(mask, dtype=torch.bool)
        adam.step([g[on] for g in grads] if compact_grads else grads, on)
        for e in range(E):
            if mask[e]:
                for r, g in zip(refs[e], grads, strict=True):
                    r.grad = g[e].clone()
                opts[e].step()
    for e in range(E):  # bit for bit: the same kernel on the same numbers
        for p, r in zip(params, refs[e], strict=True):
            assert torch.equal(p[e], r.detach())


# Which of 5 seeds learn at each step. One seed out: all computed, its update discarded. Most out: the active
# ones computed alone.
MASKS = [
    [1, 1, 1, 1, 1],
    [1, 0, 1, 1, 1],
    [0, 1, 0, 0, 1],
    [1, 1, 1, 1, 1],
    [0, 0, 1, 0, 0],
    [1, 1, 1, 0, 1],
]


def _together_and_alone(selection: str = "uniform"):
    cfg = Config(
        hidden=(8, 8),
        avg_k=2,
        target_sync=2,
        batch_size=4,
        buffer_size=16,
        learning_starts=1,
        selection=selection,
    )
    seeds = [3, 4, 5, 6, 7]
    together = Learner(cfg, seeds, obs_dim=3, n_actions=2)
    together.chunk = 2
    return together, [Learner(cfg, [s], obs_dim=3, n_actions=2) for s in seeds]


def test_batched_learning_equals_separate_learners():
    """E seeds in one learner, some sitting steps out, against E lone learners fed the same batches (given,
    so no selection rule is involved: the next test samples)."""
    together, alone = _together_and_alone()
    g = torch.Generator().manual_seed(0)
    for mask in MASKS:
        batch = {
            "obs": torch.randn(5, 4, 3, generator=g),
            "action": torch.randint(0, 2, (5, 4), generator=g),
            "reward": torch.randn(5, 4, generator=g),
            "next_obs": torch.randn(5, 4, 3, generator=g),
            "discount": torch.rand(5, 4, generator=g),
        }
        active = torch.tensor(mask, dtype=torch.bool)
        loss = together.learn(active, batch)
        for e, single in enumerate(alone):
            if mask[e]:
                one = {k: v[e : e + 1] for k, v in batch.items()}
                single_loss = single.learn(torch.ones(1, dtype=torch.bool), one)
                assert torch.allclose(loss[e], single_loss[0], atol=1e-6)
            else:
                assert loss[e] == 0
    for e, single in enumerate(alone):
        assert together.grad_steps[e] == single.grad_steps[0] == sum(m[e] for m in MASKS)
        assert torch.allclose(together.flat[e], single.flat[0], atol=1e-6)
        assert torch.allclose(together.snap_flat[e], single.snap_flat[0], atol=1e-6)


@pytest.mark.parametrize("selection", ["uniform", "reward_prioritized", "classified"])
def test_batched_sampling_and_learning_equal_separate_learners(selection):
    """As above, but each batch is drawn from replay by the selection rule, from each seed's own stream: E
    seeds sampled together draw what E lone learners holding the same transitions draw."""
    together, alone = _together_and_alone(selection)
    rng = np.random.default_rng(0)
    n = 12  # transitions per seed
    data = {
        "obs": rng.standard_normal((5 * n, 3)).astype(np.float32),
        "action": rng.integers(0, 2, 5 * n),
        "reward": rng.standard_normal(5 * n).astype(np.float32),
        "next_obs": rng.standard_normal((5 * n, 3)).astype(np.float32),
        "discount": rng.random(5 * n).astype(np.float32),
        "obstacle": rng.random(5 * n) < 0.4,
    }
    together.store(np.repeat(np.arange(5), n), data)
    for e, single in enumerate(alone):
        single.store(np.zeros(n, np.int64), {k: v[e * n : (e + 1) * n] for k, v in data.items()})
    for mask in MASKS:
        loss = together.learn(torch.tensor(mask, dtype=torch.bool))
        for e, single in enumerate(alone):
            if mask[e]:
                single_loss = single.learn(torch.ones(1, dtype=torch.bool))
                assert torch.allclose(loss[e], single_loss[0], atol=1e-6)
    for e, single in enumerate(alone):
        assert torch.allclose(together.flat[e], single.flat[0], atol=1e-6)
        assert torch.allclose(together.snap_flat[e], single.snap_flat[0], atol=1e-6)


def test_masked_seed_stays_frozen():
    cfg = Config(hidden=(4,), batch_size=2, buffer_size=8, learning_starts=1)
    learner = Learner(cfg, [0, 1], obs_dim=3, n_actions=3)
    before = [p.detach().clone() for p in learner.online]
    batch = {
        "obs": torch.randn(2, 2, 3, generator=torch.Generator().manual_seed(0)),
        "action": torch.zeros(2, 2, dtype=torch.long),
        "reward": torch.ones(2, 2),
        "next_obs": torch.randn(2, 2, 3, generator=torch.Generator().manual_seed(1)),
        "discount": torch.ones(2, 2),
    }
    learner.learn(torch.tensor([True, False]), batch)
    assert not torch.equal(learner.flat[0], torch.cat([b[0].flatten() for b in before]))
    for p, b in zip(learner.online, before, strict=True):
        assert torch.equal(p[1], b[1])
    assert learner.grad_steps.tolist() == [1, 0]


def test_hand_written_backward_matches_autograd():
    sizes = (3, 8, 8, 4)
    flat = flatten(init_params([0, 1, 2], sizes)).requires_grad_()
    g = torch.Generator().manual_seed(0)
    x, y = torch.randn(3, 16, 3, generator=g), torch.randn(3, 16, generator=g)
    action = torch.randint(0, 4, (3, 16), generator=g)
    q = q_values(unflatten(flat, sizes), x).gather(2, action[..., None])[..., 0]
    assert (q_values(unflatten(flat, sizes)[:2], x)[..., :8] <= 0).any()  # some ReLUs are off
    ((q - y) ** 2).mean(1).sum().backward()
    td2, grad = td_loss_grad(flat.detach(), sizes, with_ones(x), action, y)
    assert torch.allclose(td2, ((q - y) ** 2).detach(), atol=1e-6)
    assert torch.allclose(grad, flat.grad, atol=1e-6)
    fast = forward(flat.detach(), sizes, with_ones(x))
    assert torch.allclose(fast, q_values(unflatten(flat, sizes), x), atol=1e-6)


def test_narrow_weight_gradient_is_the_product_and_the_same_for_a_seed_alone():
    """The output layer's weight gradient is computed as (dᵀ act)ᵀ for speed. At the study's shapes (batch
    128, 64 hidden units, 5 actions) it is actᵀ d up to rounding (bit for bit on some CPUs, not all), and a
    seed's gradient is bitwise the same alone as among others, so results never depend on the batch."""
    g = torch.Generator().manual_seed(3)
    act, d = torch.rand(6, 128, 64, generator=g), torch.randn(6, 128, 5, generator=g)
    narrow = _weight_grad(act, d)
    assert torch.allclose(narrow, torch.bmm(act.transpose(1, 2), d), rtol=1e-5, atol=1e-5)
    for e in (0, 5):
        assert torch.equal(_weight_grad(act[e : e + 1], d[e : e + 1]), narrow[e : e + 1])
    wide = torch.randn(6, 128, 64, generator=g)  # the plain product, as for the hidden layers
    assert torch.equal(_weight_grad(act, wide), torch.bmm(act.transpose(1, 2), wide))


def test_keep_freed_memory_does_nothing_without_glibc(monkeypatch):
    import ctypes

    def no_libc(name):
        raise OSError(f"cannot load {name}")

    monkeypatch.setattr(ctypes, "CDLL", no_libc)
    keep_freed_memory()  # no error: the tuning is optional


def test_chunking_seeds_changes_no_result():
    """An update taken a few seeds at a time equals the whole batch at once, bit for bit."""
    cfg = Config(hidden=(8, 8), avg_k=3, target_sync=2, batch_size=4, buffer_size=16, learning_starts=1)
    whole, chunked = Learner(cfg, [0, 1, 2, 3, 4], 3, 2), Learner(cfg, [0, 1, 2, 3, 4], 3, 2)
    whole.chunk, chunked.chunk = 5, 2
    g = torch.Generator().manual_seed(1)
    for mask in [[1, 1, 1, 1, 1], [1, 0, 1, 1, 0], [1, 1, 1, 1, 1], [1, 1, 0, 1, 1]] * 2:
        batch = {
            "obs": torch.randn(5, 4, 3, generator=g),
            "action": torch.randint(0, 2, (5, 4), generator=g),
            "reward": torch.randn(5, 4, generator=g),
            "next_obs": torch.randn(5, 4, 3, generator=g),
            "discount": torch.rand(5, 4, generator=g),
        }
        active = torch.tensor(mask, dtype=torch.bool)
        assert torch.equal(whole.learn(active, batch), chunked.learn(active, batch))
    assert torch.equal(whole.flat, chunked.flat) and torch.equal(whole.snap_flat, chunked.snap_flat)


def test_q_values_is_each_seeds_own_mlp():
    # Seed e's Q is relu(relu(x W0 + b0) W1 + b1) W2 + b2 with its own weights, row by row, for [E, B, in]
    # inputs (acting) and for inputs with a further leading dim, which go through matmul instead of baddbmm.
    sizes = (3, 5, 4, 2)
    params = init_params([0, 1], sizes)
    x = torch.randn(2, 7, 3, generator=torch.Generator().manual_seed(0))

    def by_hand(e, rows):
        h = rows
        for i in range(3):
            h = h @ params[2 * i][e] + params[2 * i + 1][e][0]
            h = torch.relu(h) if i < 2 else h
        return h

    q = q_values(params, x)
    assert q.shape == (2, 7, 2)
    for e in range(2):
        assert torch.allclose(q[e], by_hand(e, x[e]), atol=1e-6)
    assert not torch.allclose(q[0], q[1])  # the seeds' own weights, not one net's
    four_d = q_values([p[:, None] for p in params], x[:, None].expand(2, 3, 7, 3))
    assert four_d.shape == (2, 3, 7, 2) and torch.allclose(four_d, q[:, None].expand(2, 3, 7, 2), atol=1e-6)


def _episodes(result):
    return result.episodes.drop(columns=["wall_time"])


def test_same_seeds_identical_different_seeds_differ_cartpole():
    cfg = PRESETS["aqrr"].replace(episodes=6, learning_starts=50, max_episode_steps=200)
    a = train(cfg, [0, 1], env_id="CartPole-v1", progress=False)
    b = train(cfg, [0, 1], env_id="CartPole-v1", progress=False)
    c = train(cfg, [2, 3], env_id="CartPole-v1", progress=False)
    assert _episodes(a).equals(_episodes(b))
    for p, q in zip(a.weights, b.weights, strict=True):
        assert torch.equal(p, q)
    assert not np.array_equal(a.episodes["return"].to_numpy(), c.episodes["return"].to_numpy())
    assert not torch.equal(a.weights[0], c.weights[0])


def test_one_update_matches_a_plain_torch_double_dqn():
    """Our stacked learner against a textbook nn.Sequential + torch.optim.Adam Double DQN on one batch."""
    cfg = Config(
        hidden=(16, 16), batch_size=8, buffer_size=16, learning_starts=1, gamma=0.9, target_sync=1000
    )
    ours = Learner(cfg, [7], obs_dim=4, n_actions=3)
    net = torch.nn.Sequential(
        torch.nn.Linear(4, 16),
        torch.nn.ReLU(),
        torch.nn.Linear(16, 16),
        torch.nn.ReLU(),
        torch.nn.Linear(16, 3),
    )
    with torch.no_grad():
        for layer, (w, b) in zip(
            net[::2], zip(ours.online[::2], ours.online[1::2], strict=True), strict=True
        ):
            layer.weight.copy_(w[0].T)
            layer.bias.copy_(b[0, 0])

    target_net = copy.deepcopy(net)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    g = torch.Generator().manual_seed(0)
    for _ in range(3):
        s, s2 = torch.randn(8, 4, generator=g), torch.randn(8, 4, generator=g)
        a, r = torch.randint(0, 3, (8,), generator=g), torch.randn(8, generator=g)
        done = torch.rand(8, generator=g) < 0.3
        with torch.no_grad():
            a2 = net(s2).argmax(1)
            y = r + cfg.gamma * (~done) * target_net(s2).gather(1, a2[:, None])[:, 0]
        loss = torch.nn.functional.mse_loss(net(s).gather(1, a[:, None])[:, 0], y)
        opt.zero_grad()
        loss.backward()
        opt.step()
        batch = {
            "obs": s[None],
            "action": a[None],
            "reward": r[None],
            "next_obs": s2[None],
            "discount": (cfg.gamma * (~done).float())[None],
        }
        our_loss = ours.learn(torch.ones(1, dtype=torch.bool), batch)
        assert our_loss[0].item() == pytest.approx(loss.item(), rel=1e-5)
    for layer, (w, b) in zip(net[::2], zip(ours.online[::2], ours.online[1::2], strict=True), strict=True):
        assert torch.allclose(layer.weight.T, w[0], atol=1e-6)
        assert torch.allclose(layer.bias, b[0, 0], atol=1e-6)


def test_package_exports_the_learner_api():
    import aqrr

    assert aqrr.PRESETS["aqrr"].avg_k == 5 and aqrr.train is train
    assert isinstance(aqrr.Config(), Config)
    # aqrr.evaluate is the module aqrr.evaluation.greedy, reachable without importing it by name (a fresh
    # interpreter: here other tests have imported it already)
    code = "import aqrr; assert callable(aqrr.evaluate.evaluate)"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True).returncode == 0


# --- the target cache --------------------------------------------------------------------------------


@pytest.mark.parametrize("threads", [1, 2, 4])
def test_a_row_gets_the_same_q_alone_as_inside_a_batch(threads):
    """forward() computes fewer than four rows as four (its output layer fewer than 16 as 16, or one net's
    fewer than 64 as 64), and `import aqrr` puts MKL on its AVX2 branch, so a row's Q is bitwise
    independent of its batch, wherever it sits and however many nets share the call: the property the
    target cache and the seeds' independence of their batch-mates rest on (on an AMD EPYC, MKL's default
    kernels round the output layer's rows by their place in the call, and one to three rows differently;
    the transposed output layer rounds fewer than 16 rows differently, and with t threads a lone net's
    fewer than 12·t; docs/learner.md, "Matmul rounding")."""
    sizes = (10, 64, 64, 5)
    flat = flatten(init_params(range(6), sizes))
    x = with_ones(torch.rand(6, 300, 10, generator=torch.Generator().manual_seed(0)))
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        whole = forward(flat, sizes, x)
        torch.set_num_threads(threads)
        for rows in (slice(0, 1), slice(7, 9), slice(3, 6), slice(2, 10), slice(10, 138), slice(1, 257)):
            assert torch.equal(forward(flat, sizes, x[:, rows]), whole[:, rows])
            for nets in (slice(0, 1), slice(4, 6)):
                assert torch.equal(forward(flat[nets], sizes, x[nets, rows]), whole[nets, rows])
    finally:
        torch.set_num_threads(before)


@pytest.mark.parametrize("preset_value", [None, "AUTO"])
def test_import_aqrr_puts_mkl_on_its_avx2_branch_unless_told_otherwise(preset_value):
    env = {k: v for k, v in os.environ.items() if k != "MKL_CBWR"}
    if preset_value is not None:
        env["MKL_CBWR"] = preset_value
    code = "import os, aqrr; print(os.environ['MKL_CBWR'])"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    assert out.stdout.strip() == (preset_value or "AVX2")


def _cache_holds_every_snapshot_q(learner):
    """Every stored slot's cached Q equals its snapshots' Q computed now, bit for bit."""
    for ring in learner.replay.pools:
        for e in range(len(ring.size)):
            n = int(ring.size[e])
            if n == 0:
                continue
            fresh = learner.snapshot_q(ring.data["next_obs"][e : e + 1, :n], torch.tensor([e]))[0]
            assert torch.equal(ring.data["next_q"][e, :n], fresh.transpose(0, 1))


@pytest.mark.parametrize("name", ["aqrr", "ecms_ddqn"])
def test_target_cache_stays_equal_to_the_snapshots(name):
    """Slots are overwritten (the buffer of 40 wraps many times) and snapshots turn over every few steps;
    ecms_ddqn keeps a cache in each of its two pools."""
    # The study's net (10-64-64-5), at which a row's Q does not depend on its batch (see nets.forward).
    cfg = PRESETS[name].replace(avg_k=3, learning_starts=16, batch_size=8, buffer_size=40, target_sync=5)
    learner = Learner(cfg, [0, 1, 2], obs_dim=10, n_actions=5)
    g = np.random.default_rng(0)
    active = torch.ones(3, dtype=torch.bool)
    for step in range(120):
        n = g.integers(0, 4, size=3)  # 0..3 transitions per seed and step, as at episode ends
        e_idx = np.repeat(np.arange(3), n)
        batch = {
            "obs": g.normal(size=(len(e_idx), 10)).astype(np.float32),
            "action": g.integers(0, 5, len(e_idx)),
            "reward": g.normal(size=len(e_idx)).astype(np.float32),
            "next_obs": g.normal(size=(len(e_idx), 10)).astype(np.float32),
            "discount": np.full(len(e_idx), 0.6, np.float32),
            "obstacle": g.random(len(e_idx)) < 0.5,
        }
        learner.store(e_idx, batch)
        if (learner.replay.size >= cfg.learning_starts).all():
            learner.learn(active)
        if step % 10 == 9:
            _cache_holds_every_snapshot_q(learner)
    assert int(learner.snap_count.min()) > cfg.avg_k  # the oldest snapshots were overwritten
    assert int(learner.replay.pools[-1].ptr.min()) < int(learner.replay.pools[-1].size.min())  # wrapped


@pytest.mark.parametrize("name", list(PRESETS))
def test_target_cache_changes_no_result(name):
    """Training with the cache equals training without it, bit for bit: weights and every episode."""
    base = PRESETS[name].replace(
        episodes=12, learning_starts=64, batch_size=32, buffer_size=300, target_sync=20, max_episode_steps=200
    )
    cached = train(base, [0, 1, 2], scenario="random", progress=False)
    plain = train(base.replace(target_cache=False), [0, 1, 2], scenario="random", progress=False)
    assert cached.metrics["gradient_steps"] > 300  # the buffer of 300 wrapped around
    assert _episodes(cached).equals(_episodes(plain))
    for p, q in zip(cached.weights, plain.weights, strict=True):
        assert torch.equal(p, q)
