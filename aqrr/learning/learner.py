"""The DDQN family's algorithm for a batch of seeds in lockstep: acting, the target, learning, target sync.

One learner, orthogonal switches (aqrr.learning.config.Config): n-step returns, the averaged target of K
snapshots, the paper's reward redistribution, and three batch-selection rules. Every tensor carries a
leading seed axis E; seed e sees only its own env, replay, network and optimiser slice, so a batch of E seeds
computes E independent trainings at once. A seed that has not yet stored `learning_starts` transitions, or
that has finished its episodes, is masked out of the update and stays exactly frozen.

The loop that drives it is aqrr.learning.loop.
"""

from __future__ import annotations

import numpy as np
import torch

from aqrr.learning.config import Config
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
from aqrr.learning.replay import Replay, with_states
from aqrr.learning.rows import Rows
from aqrr.learning.streams import SeedStreams

# Networks evaluated per chunk on a CPU. Timing learn() at E = 100 without the target cache, chunks of 16-33
# seeds (aqrr, K + 1 = 6 nets each) and of 50 (ddqn, 2 each) were the fastest of those tried; 4 seeds, or
# all 100, were slower.
CHUNK_NETS = 128


class TrainingDiverged(RuntimeError):
    """The loss became NaN or inf; the last checkpoint is kept."""


class Learner:
    """Networks, averaged-target snapshots, optimiser and replay of E seeds. `cfg` is one Config for all
    of them, or the Rows of a population (aqrr.learning.rows), one config per seed (row)."""

    def __init__(self, cfg: Config | Rows, seeds, obs_dim: int, n_actions: int, device="cpu"):
        self.rows = cfg if isinstance(cfg, Rows) else Rows([cfg] * len(seeds))
        self.cfg, self.device = self.rows.base, torch.device(device)
        cfg = self.cfg
        self.seeds = [int(s) for s in seeds]
        E, K = len(seeds), cfg.avg_k
        self.sizes = (obs_dim, *cfg.hidden, n_actions)
        self.flat = flatten(init_params(seeds, self.sizes, device))
        # Snapshots [E, K, P]: the initial target copy is the first; each target sync adds one.
        self.snap_flat = self.flat[:, None].repeat(1, K, 1)
        self.snap_count = torch.ones(E, dtype=torch.long, device=device)
        self.grad_steps = torch.zeros(E, dtype=torch.long, device=device)
        self.opt = StackedAdam([self.flat], self.rows.lr)
        self.snapshot_period = torch.as_tensor(self.rows.snapshot_period, device=device)
        self.replay = Replay(self.rows, E, obs_dim, device, (K, n_actions) if cfg.target_cache else None)
        # Net-rows evaluated per seed to keep the target cache (one row through one snapshot counts 1): for
        # the bench's FLOP count, since the cache's cost depends on how full replay is.
        self.cache_rows = np.zeros(E, np.int64)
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

    def _online_rows(self, rows) -> torch.Tensor:
        return self.flat if rows is None else self.flat[rows]

    @torch.no_grad()
    def target(self, batch: dict[str, torch.Tensor], rows=None, next_online_q: torch.Tensor | None = None):
        """Double-Q: y = R + discount · Q̂(s', argmax_a Q_online(s', a)), discount = γ^m (1 − terminated),
        plus discount2 · Q̂(s_L, ...) likewise for a batch with the mixed target's second bootstrap.
        A batch sampled with the target cache carries the snapshots' Q-values as "next_q". `next_online_q`
        [E', B, A] is Q_online(s'), when the caller computed it already."""
        if next_online_q is None:
            next_online_q = forward(self._online_rows(rows), self.sizes, with_ones(batch["next_obs"]))
        y = batch["reward"] + batch["discount"] * self.averaged_target(
            batch["next_obs"], next_online_q.argmax(-1), rows, batch.get("next_q")
        )
        if "next_obs2" in batch:  # the mixed target's second bootstrap, from s_L (not cached)
            q2 = forward(self._online_rows(rows), self.sizes, with_ones(batch["next_obs2"]))
            y = y + batch["discount2"] * self.averaged_target(batch["next_obs2"], q2.argmax(-1), rows)
        return y

    # --- the target cache ----------------------------------------------------------------------------
    # Snapshots are frozen, so each one's Q of a stored s' never changes: replay keeps it (Replay's target
    # cache), computed once when the transition is stored (under all K snapshots) or when a snapshot is taken
    # (that snapshot, over everything stored), instead of K forward passes on every batch. forward() makes a
    # row's result independent of the batch it is computed in, so cached and uncached targets agree bit for
    # bit on the CPU.
    @torch.no_grad()
    def store(self, e_idx: np.ndarray, batch: dict[str, np.ndarray]) -> None:
        """Add released transitions (seed-major) to replay, with their cached snapshot Q-values."""
        self.cache_rows += self.replay.add(e_idx, batch, self.snapshot_q if self.cfg.target_cache else None)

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
        self._sync(active & (self.grad_steps % self.snapshot_period == 0))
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
            snapshot = self.snap_flat[e, k]
            self.cache_rows += self.replay.refresh_cache(e, k, lambda x1: forward(snapshot, self.sizes, x1))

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
        self.cache_rows = np.asarray(state["cache_rows"], np.int64).copy()
