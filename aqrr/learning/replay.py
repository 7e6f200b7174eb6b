"""Replay for a batch of seeds: per-seed FIFO rings [E, capacity, ...] of the transitions the episode stager
(aqrr.learning.staging) releases, the target cache beside them, and the three ways of choosing a batch.
"""

from __future__ import annotations

import math
import mmap

import numpy as np
import torch

from aqrr.learning.nets import with_ones
from aqrr.learning.rows import Rows

# Fields of a batch that are views into its "states" (s and s' side by side, ones-extended).
STATE_VIEWS = ("obs", "next_obs")


def with_states(batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """A batch given as obs and next_obs [E, B, D] (tests, the bench) with the "states" field that
    Ring.gather makes: [E, 2B, D + 1], the obs then the next_obs, each with a 1 appended."""
    if "states" in batch:
        return batch
    return {**batch, "states": with_ones(torch.cat([batch["obs"], batch["next_obs"]], dim=1))}


def _state_views(batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Set a batch's "obs" and "next_obs" [E', B, D] as views into its "states" [E', 2B, D + 1]."""
    B = batch["states"].shape[1] // 2
    batch["obs"], batch["next_obs"] = batch["states"][:, :B, :-1], batch["states"][:, B:, :-1]
    return batch


class Ring:
    """Per-seed FIFO ring buffers on the learner's device: one packed float32 row per transition.

    `record` [E, capacity, F] holds, per transition, the reward, the action, the discount, s and s' side by
    side each with a constant 1 appended (the input `nets.forward` takes), and with `next_q_shape` (K, A) the
    target cache: the Q-values of s' under the learner's K target snapshots (`cache_new` for new rows,
    Replay.refresh_cache when a snapshot is taken; `add` leaves them alone). `data` and `states` are views
    of its columns.

    Why one row: a batch reads transitions at random, and each random read costs its own cache misses; one
    200-byte row (`aqrr`) has fewer of them than its fields stored apart. A batch's gather from a full buffer
    took about half the time (0.50 against 0.99 ms at E = 50; docs/learner.md)."""

    def __init__(self, n_envs: int, capacity: int, obs_dim: int, device="cpu", next_q_shape=None, extras=()):
        E, C, D1 = n_envs, capacity, obs_dim + 1
        self.capacity = C
        self.q_cols = math.prod(next_q_shape) if next_q_shape is not None else 0
        # Optional fields after s and s' (see extra_fields), only for the configs that use them: the record of
        # every other config keeps its layout.
        widths = {"immediate": 1, "discount2": 1, "next_obs2": obs_dim}
        self.extra_cols, at = {}, _STATES + 2 * D1
        for name in extras:
            self.extra_cols[name] = (at, at + widths[name])
            at += widths[name]
        self.width = at + self.q_cols
        self.record = _zeros((E, C, self.width), device)
        self.states = self.record[..., _STATES : _STATES + 2 * D1].view(E, C, 2, D1)  # [E, C, (s, s'), D1]
        self.states[..., obs_dim] = 1.0
        self.data = {
            "obs": self.states[:, :, 0, :obs_dim],
            "action": self.record[..., _ACTION],  # as float32: exact for any action index below 2^24
            "reward": self.record[..., _REWARD],
            "next_obs": self.states[:, :, 1, :obs_dim],
            "discount": self.record[..., _DISCOUNT],
        }
        if next_q_shape is not None:
            self.data["next_q"] = self.record[..., self.width - self.q_cols :].view(E, C, *next_q_shape)
        for name, (a, b) in self.extra_cols.items():
            self.data[name] = self.record[..., a] if b == a + 1 else self.record[..., a:b]
        self.ptr = np.zeros(E, np.int64)
        self.size = np.zeros(E, np.int64)

    def add(self, e_idx: np.ndarray, batch: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """Append transitions; e_idx must be seed-major (sorted). Of more than `capacity` new transitions for
        one seed only the newest are kept, so no slot is written twice in one call. Returns the (seed, slot)
        pairs written, seed-major."""
        if len(e_idx) == 0:
            return e_idx, e_idx
        counts = np.bincount(e_idx, minlength=len(self.ptr))
        rank = np.arange(len(e_idx)) - (np.cumsum(counts) - counts)[e_idx]
        keep = rank >= counts[e_idx] - self.capacity
        e, rank = e_idx[keep], rank[keep]
        slot = (self.ptr[e] + rank) % self.capacity
        n, D = len(e), self.states.shape[-1] - 1
        rows = np.empty((n, self.width - self.q_cols), np.float32)  # everything but the target cache
        rows[:, _REWARD] = batch["reward"][keep]
        rows[:, _ACTION] = batch["action"][keep]
        rows[:, _DISCOUNT] = batch["discount"][keep]
        rows[:, _STATES : _STATES + D] = batch["obs"][keep]
        rows[:, _STATES + D + 1 : _STATES + 2 * D + 1] = batch["next_obs"][keep]
        rows[:, [_STATES + D, _STATES + 2 * D + 1]] = 1.0
        for name, (a, b) in self.extra_cols.items():
            rows[:, a:b] = batch[name][keep].reshape(len(e), b - a)
        device = self.record.device
        ti = (torch.from_numpy(e).to(device), torch.from_numpy(slot).to(device))
        self.record[..., : rows.shape[1]][ti] = torch.from_numpy(rows).to(device)
        self.ptr = (self.ptr + counts) % self.capacity
        self.size = np.minimum(self.size + counts, self.capacity)
        return e, slot

    @torch.no_grad()
    def cache_new(self, e: np.ndarray, slot: np.ndarray, snapshot_q) -> np.ndarray:
        """Fill the target cache of the (seed, slot) pairs just written (seed-major), by `snapshot_q` (see
        Replay.add). Returns the net-rows computed per seed [E]."""
        seeds, start, counts = np.unique(e, return_index=True, return_counts=True)
        # [seeds, most written by one seed]; a seed with fewer repeats its last slot (same value, same place).
        pos = start[:, None] + np.minimum(np.arange(counts.max())[None, :], counts[:, None] - 1)
        device = self.record.device
        seeds_t = torch.from_numpy(seeds).to(device)
        slots_t = torch.from_numpy(slot[pos]).to(device)
        x = self.data["next_obs"][seeds_t[:, None], slots_t]
        rows = None if len(seeds) == len(self.ptr) else seeds_t  # all seeds: no copy of their snapshots
        self.data["next_q"][seeds_t[:, None], slots_t] = snapshot_q(x, rows).transpose(1, 2)
        return self.data["next_q"].shape[2] * np.bincount(e, minlength=len(self.ptr))

    def uniform(self, u: torch.Tensor, rows=None) -> torch.Tensor:
        """[E', n] slots drawn uniformly with replacement from the stored transitions of each seed in `rows`
        (a long tensor of seed indices; None = all seeds), from uniforms u [E', n] in [0, 1)."""
        size = torch.from_numpy(np.maximum(self.size, 1)).to(self.record.device)
        size = size if rows is None else size[rows]
        return (u * size[:, None]).long().clamp_max(size[:, None] - 1)

    def gather(self, slots: torch.Tensor, rows=None) -> dict[str, torch.Tensor]:
        """The transitions at `slots` [E', B] of the seeds in `rows`: action, reward and discount [E', B],
        "next_q" [E', B, K, A] with the target cache, and "states" [E', 2B, obs_dim + 1], the B obs then the
        B next_obs, ones-extended ("obs" and "next_obs" are views into it)."""
        E, B = slots.shape
        seeds = torch.arange(E, device=slots.device) if rows is None else rows
        # One flat index into [E·C, width]: index_select is much cheaper than 2-D advanced indexing.
        flat = (seeds[:, None] * self.capacity + slots).view(-1)
        got = self.record.view(-1, self.width).index_select(0, flat).view(E, B, self.width)
        D1 = self.states.shape[-1]
        pair = got[..., _STATES : _STATES + 2 * D1]
        out = {
            "action": got[..., _ACTION].long(),
            "reward": got[..., _REWARD],
            "discount": got[..., _DISCOUNT],
            "states": torch.cat([pair[..., :D1], pair[..., D1:]], dim=1),
        }
        if self.q_cols:
            out["next_q"] = got[..., self.width - self.q_cols :].view(E, B, *self.data["next_q"].shape[2:])
        for name in ("discount2", "next_obs2"):  # the mixed target's second bootstrap
            if name in self.extra_cols:
                a, b = self.extra_cols[name]
                out[name] = got[..., a] if b == a + 1 else got[..., a:b]
        return _state_views(out)

    def state_dict(self) -> dict:
        return {"record": self.record, "ptr": self.ptr, "size": self.size}

    def load_state_dict(self, state: dict) -> None:
        self.record.copy_(state["record"])
        self.ptr, self.size = state["ptr"].copy(), state["size"].copy()


# Ring.record's columns: reward, action, discount, then s and s' (ones-extended), then the target cache.
_REWARD, _ACTION, _DISCOUNT, _STATES = 0, 1, 2, 3


def _zeros(shape: tuple[int, ...], device) -> torch.Tensor:
    """torch.zeros(shape) (float32), on a CPU in memory that Linux is asked to back with transparent huge
    pages (madvise): a batch reads rows at random from up to hundreds of MB, and with 4 KB pages those reads
    miss the TLB too (a batch's gather from a full buffer at E = 100 took 0.84 ms with huge pages, 1.45
    without; docs/learner.md). Where huge pages are off or unknown, plain pages."""
    if torch.device(device).type != "cpu" or not hasattr(mmap, "MADV_HUGEPAGE"):
        return torch.zeros(shape, device=device)
    n = math.prod(shape)
    # Private and anonymous: zero-filled, and never shared with another process (a shared mapping would
    # also be shmem, which the huge-page advice does not cover).
    buf = mmap.mmap(-1, max(4 * n, 1), flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS)
    try:
        buf.madvise(mmap.MADV_HUGEPAGE)
    except OSError:
        pass
    return torch.frombuffer(buf, dtype=torch.float32, count=n).view(shape)  # keeps buf alive


def round_half_up(x: float) -> int:
    """The paper's 'round(l·h)'; half-up, not Python's banker's rounding."""
    return int(math.floor(x + 0.5))


def prioritized_keys(candidates: int, batch: int, top_h: float) -> int:
    """How many uniforms `reward_prioritized` takes: one per candidate outside the top round(batch·h)."""
    return candidates - round_half_up(batch * top_h)


def _descending_stable_order(values: np.ndarray) -> np.ndarray:
    """Per row, the positions of float32 `values` [E, m] by value, highest first, ties in position order:
    torch.sort(descending=True, stable=True) as one integer sort. Each value's bits are mapped to an
    order-preserving unsigned integer (flipped, for descending) above its position, so all keys differ and
    numpy's fast unstable sort gives the stable order."""
    bits = (values + np.float32(0.0)).view(np.uint32)  # + 0.0: -0.0 becomes 0.0, which compares equal
    # Order-preserving: a negative float's bits all flip, a positive one's sign bit only (one xor pass).
    ascending = bits ^ (((bits >> np.uint32(31)) * np.uint32(0x7FFFFFFF)) | np.uint32(0x80000000))
    key = ((~ascending).astype(np.uint64) << np.uint64(32)) | np.arange(values.shape[1], dtype=np.uint64)
    return (np.sort(key, axis=1) & np.uint64(0xFFFFFFFF)).astype(np.int64)


def _ascending_stable_order(u: np.ndarray) -> np.ndarray:
    """np.argsort(u, axis=1, kind="stable") for uniforms u [E, n]. The streams' uniforms are k·2^-53 with
    integer k, so k above the position is a unique integer key and an unstable integer sort gives the stable
    order, about five times faster; any other input takes the argsort itself."""
    pos_bits = max(1, (u.shape[1] - 1).bit_length())
    if pos_bits > 11 or u.size == 0 or not (u.min() >= 0.0 and u.max() < 1.0):  # NaN fails this too
        return np.argsort(u, axis=1, kind="stable")
    scaled = u * 2.0**53
    k = scaled.astype(np.uint64)
    if not (k == scaled).all():
        return np.argsort(u, axis=1, kind="stable")
    key = (k << np.uint64(pos_bits)) | np.arange(u.shape[1], dtype=np.uint64)
    return (np.sort(key, axis=1) & np.uint64((1 << pos_bits) - 1)).astype(np.int64)


def reward_prioritized(rewards: torch.Tensor, batch: int, top_h: float, keys: torch.Tensor) -> torch.Tensor:
    """Positions [E, batch] into a candidate set with stored rewards [E, m] (§3.2.3, step 8): the top
    round(batch·h) by reward, then the rest of the batch uniformly without replacement from the other
    candidates, the ones with the smallest of the uniform `keys` [E, prioritized_keys(m, batch, h)]. Ties
    keep the candidates' draw order (stable sort). On a CPU numpy does it (torch's sorts of rows this short
    cost more), elsewhere torch; the two agree exactly (tested)."""
    n_top = round_half_up(batch * top_h)
    if rewards.device.type != "cpu":
        return prioritized_torch(rewards, batch, n_top, keys)
    order = _descending_stable_order(rewards.numpy())
    fill = _ascending_stable_order(keys.numpy())[:, : batch - n_top]
    picked = np.concatenate([order[:, :n_top], np.take_along_axis(order[:, n_top:], fill, axis=1)], axis=1)
    return torch.from_numpy(picked)


def prioritized_torch(rewards: torch.Tensor, batch: int, n_top: int, keys: torch.Tensor) -> torch.Tensor:
    """reward_prioritized in torch ops, for devices other than the CPU."""
    order = torch.sort(rewards, dim=1, descending=True, stable=True).indices
    top, rest = order[:, :n_top], order[:, n_top:]
    fill = rest.gather(1, keys.argsort(dim=1, stable=True)[:, : batch - n_top])
    return torch.cat([top, fill], dim=1)


def extra_fields(cfg) -> tuple[str, ...]:
    """The optional transition fields a config needs: the immediate reward when selection ranks by it, the
    second bootstrap (s_L and its discount) of the mixed redistribution target."""
    out = ()
    if cfg.selection == "reward_prioritized" and cfg.prio_key == "reward":
        out += ("immediate",)
    if cfg.redistribution == "mixed":
        out += ("discount2", "next_obs2")
    return out


class Replay:
    """The learner's view of replay: store released transitions, and sample a batch by the config's rule."""

    def __init__(self, cfg, n_envs: int, obs_dim: int, device="cpu", next_q_shape=None):
        """`cfg`: a Config, or the Rows (aqrr.learning.rows) of a population whose rows may differ in the
        selection's per-row fields. `next_q_shape` (K, A): the pools keep the learner's target cache (see
        Ring)."""
        self.rows = cfg if isinstance(cfg, Rows) else Rows([cfg] * n_envs)
        cfg = self.cfg = self.rows.base
        self.classified = cfg.selection == "classified"
        extras = extra_fields(cfg)
        if self.classified:
            # ECMS-DDQN: obstacle-related transitions and the rest in two pools, half the capacity each, so
            # that every variant stores the same amount of experience (our choice).
            half = max(cfg.buffer_size // 2, cfg.batch_size)
            self.pools = [Ring(n_envs, half, obs_dim, device, next_q_shape, extras) for _ in range(2)]
            self.pool_loss = torch.ones(2, n_envs, dtype=torch.float64, device=device)
            self.ecms = {
                name: torch.as_tensor(getattr(self.rows, name), dtype=torch.float64, device=device)
                for name in ("ecms_share_min", "ecms_share_max", "ecms_loss_decay")
            }
        else:
            self.pools = [Ring(n_envs, cfg.buffer_size, obs_dim, device, next_q_shape, extras)]

    @property
    def size(self) -> np.ndarray:
        return sum(p.size for p in self.pools)

    def add(self, e_idx: np.ndarray, batch: dict[str, np.ndarray], snapshot_q=None) -> np.ndarray:
        """Store transitions (seed-major e_idx). With the target cache, `snapshot_q(next_obs, rows)` gives
        the Q-values [E', K, n, A] of next_obs [E', n, D] under the K snapshots of the seeds in `rows` (None:
        all), which fill the new rows' cache. Returns the net-rows computed for it per seed [E] (one row
        through one snapshot counts 1)."""
        if not self.classified:
            written = [(self.pools[0], *self.pools[0].add(e_idx, batch))]
        else:
            written = []
            for pool, want in zip(self.pools, (True, False), strict=True):
                sel = batch["obstacle"] == want
                written.append((pool, *pool.add(e_idx[sel], {k: v[sel] for k, v in batch.items()})))
        rows = np.zeros(len(self.pools[0].ptr), np.int64)
        if snapshot_q is not None:
            for ring, e, slot in written:
                if len(e):
                    rows += ring.cache_new(e, slot, snapshot_q)
        return rows

    @torch.no_grad()
    def refresh_cache(self, e: torch.Tensor, k: torch.Tensor, q_of, block: int = 2048) -> np.ndarray:
        """Snapshot k[i] of seed e[i] is new: `q_of(x1)` [E', n, A] gives its Q-values for the ones-extended
        next states x1 [E', n, D + 1] of those seeds; refresh the cache over everything they have stored.
        Returns the net-rows computed per seed [E]."""
        rows = np.zeros(len(self.pools[0].ptr), np.int64)
        e_np = e.cpu().numpy()
        for ring in self.pools:
            size = ring.size[e_np]
            n = int(size.max())
            rows[e_np] += size
            for lo in range(0, n, block):
                slots = torch.arange(lo, min(lo + block, n), device=ring.record.device)
                x1 = ring.states[e[:, None], slots, 1]  # s', ones-extended as stored
                ring.data["next_q"][e[:, None], slots, k[:, None]] = q_of(x1)
        return rows

    def obstacle_share(self) -> torch.Tensor:
        """ECMS rule (our reading of 'updated through the training loss'): the obstacle pool's share of a
        batch is its running TD loss's share of both pools', clipped to [ecms_share_min, ecms_share_max]."""
        share = self.pool_loss[0] / (self.pool_loss[0] + self.pool_loss[1]).clamp_min(1e-12)
        return share.clamp(self.ecms["ecms_share_min"], self.ecms["ecms_share_max"])

    def sample(self, streams, rows=None, drawing=None) -> dict[str, torch.Tensor]:
        """A batch [E', B, ...] for the seeds in `rows` (None = all), by the config's selection rule, from
        each seed's own stream in `streams` (aqrr.learning.streams.SeedStreams). Only the seeds in `drawing`
        ([E] bool, None = all) draw; the other rows hold slot 0 of their seed, for the caller to discard."""
        cfg, B = self.cfg, self.cfg.batch_size

        def draw(n: int) -> torch.Tensor:
            return streams.uniform(n, rows, drawing)

        if cfg.selection == "uniform":
            return self.pools[0].gather(self.pools[0].uniform(draw(B), rows), rows)
        if cfg.selection == "reward_prioritized":
            return self._prioritized(streams, rows, drawing)
        # classified: the first n_obs rows of each seed's batch come from the obstacle pool.
        device = self.pool_loss.device
        pick_rows = slice(None) if rows is None else rows
        obs_size = torch.from_numpy(self.pools[0].size).to(device)[pick_rows]
        rest_size = torch.from_numpy(self.pools[1].size).to(device)[pick_rows]
        n_obs = torch.round(self.obstacle_share()[pick_rows] * B).long()
        n_obs = torch.where(obs_size == 0, 0, torch.where(rest_size == 0, B, n_obs))
        a = self.pools[0].gather(self.pools[0].uniform(draw(B), rows), rows)
        b = self.pools[1].gather(self.pools[1].uniform(draw(B), rows), rows)
        from_obs = torch.arange(B, device=device)[None, :] < n_obs[:, None]
        out = {}
        for k in [k for k in a if k not in STATE_VIEWS]:
            m = from_obs.repeat(1, 2) if k == "states" else from_obs  # states: B obs rows, then B next_obs
            out[k] = torch.where(m.view(m.shape + (1,) * (a[k].dim() - 2)), a[k], b[k])
        out["from_obstacle_pool"] = from_obs
        return _state_views(out)

    def _prioritized(self, streams, rows, drawing) -> dict[str, torch.Tensor]:
        """Reward-prioritized selection (§3.2.3). Rows that differ in c or h differ in how many candidates
        and uniforms they draw: each group of equal (c, h) draws and picks as a batch of its own, and one
        gather then reads every row's batch."""
        ring, B = self.pools[0], self.cfg.batch_size
        key = ring.data["immediate" if "immediate" in ring.data else "reward"]  # Config.prio_key
        if self.rows.uniform("expand_c", "top_h"):
            return ring.gather(self._prioritized_slots(ring, key, self.cfg, streams, rows, drawing), rows)
        idx = np.arange(len(self.rows)) if rows is None else rows.cpu().numpy()
        slots = torch.empty(len(idx), B, dtype=torch.long, device=ring.record.device)
        for cfg, pos in self.rows.grouped(("expand_c", "top_h"), idx):
            part = torch.from_numpy(idx[pos]).to(ring.record.device)
            slots[torch.from_numpy(pos).to(slots.device)] = self._prioritized_slots(
                ring, key, cfg, streams, part, drawing
            )
        return ring.gather(slots, rows)

    @staticmethod
    def _prioritized_slots(ring: Ring, key, cfg, streams, rows, drawing) -> torch.Tensor:
        """The slots [E', B] that reward-prioritized selection with `cfg`'s c and h picks for `rows`."""
        B = cfg.batch_size
        m = math.ceil(B * cfg.expand_c)
        cand = ring.uniform(streams.uniform(m, rows, drawing), rows)
        # Only the candidates' keys: copying out the rows' whole key column first cost more than the rest.
        stored = key.gather(1, cand) if rows is None else key[rows[:, None], cand]
        keys = streams.uniform(prioritized_keys(m, B, cfg.top_h), rows, drawing)
        pick = reward_prioritized(stored, B, cfg.top_h, keys)
        return cand.gather(1, pick)

    @torch.no_grad()
    def observe_td(self, from_obstacle_pool: torch.Tensor | None, td2: torch.Tensor, rows=None) -> None:
        """Feed the squared TD errors [E', B] of the seeds in `rows` (None = all), with the batch's
        "from_obstacle_pool" [E', B], back into the pools' running losses (classified only)."""
        if not self.classified:
            return
        pick_rows = slice(None) if rows is None else rows
        decay = self.ecms["ecms_loss_decay"][pick_rows]
        for i, mask in enumerate((from_obstacle_pool, ~from_obstacle_pool)):
            count = mask.sum(1)
            mean = (td2 * mask).sum(1).double() / count.clamp_min(1)
            old = self.pool_loss[i, pick_rows]
            self.pool_loss[i, pick_rows] = torch.where(count > 0, decay * old + (1 - decay) * mean, old)

    def state_dict(self) -> dict:
        state = {"pools": [p.state_dict() for p in self.pools]}
        if self.classified:
            state["pool_loss"] = self.pool_loss
        return state

    def load_state_dict(self, state: dict) -> None:
        for p, s in zip(self.pools, state["pools"], strict=True):
            p.load_state_dict(s)
        if self.classified:
            self.pool_loss.copy_(state["pool_loss"])
