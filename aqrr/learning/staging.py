"""The episode stager: each seed's running episode, turned into the transitions replay stores.

What is stored is already the learning target's ingredients: (s, a, R, s_boot, discount), where
`discount = γ^m · (1 − terminated)` so that the target is simply y = R + discount · Q̂(s_boot, a'). R and m
come from `stored_returns` (n-step returns) and the redistribution modes of `EpisodeStager.release`, the
one place where the targets' rewards are computed.
"""

from __future__ import annotations

import numpy as np

from aqrr.learning.rows import power
from aqrr.world.geometry import kernel


def reward_to_go(rewards: np.ndarray, gamma: float) -> np.ndarray:
    """r'_t = r_t + Σ_{k=1}^{T-1-t} γ^k r_{t+k} over one episode (paper Formulas 7 and 8), float64.

    The backward recursion r'_t = r_t + γ r'_{t+1}, compiled: it gives scipy.signal.lfilter's sums bit for
    bit (tested), without importing scipy.signal, which took a third of the learner's import time in every
    train stage's kernel and worker server."""
    out = np.empty(len(rewards))
    _reward_to_go(np.asarray(rewards, np.float64), float(gamma), out)
    return out


@kernel
def _reward_to_go(rewards, gamma, out):
    acc = 0.0
    for t in range(rewards.shape[0] - 1, -1, -1):
        acc = rewards[t] + gamma * acc
        out[t] = acc


def stored_returns(rewards, lengths, terminated_at_end, e_idx, t_idx, n_step, gamma):
    """n-step returns of transitions (e_idx[i], t_idx[i]) of the episodes staged in `rewards` [E, T], with
    each seed's discount `gamma` [E] (or one number for all).

    The sum stops at the episode's last staged step (lengths[e] steps are staged): a transition whose window
    reaches the end of an episode gets a shorter return m < n. Returns (R, m, ends_in_termination), with
    ends_in_termination true when the window reaches the last step of an episode that terminated — then no
    bootstrap. A truncated episode bootstraps from its last observation.
    """
    k = np.arange(n_step)
    idx = t_idx[:, None] + k[None, :]
    inside = idx < lengths[e_idx][:, None]
    r = rewards[e_idx[:, None], np.minimum(idx, rewards.shape[1] - 1)]
    g = np.broadcast_to(np.asarray(gamma, np.float64), lengths.shape)[e_idx]
    R = np.where(inside, r * power(g[:, None], k[None, :]), 0.0).sum(axis=1)
    m = inside.sum(axis=1)
    reaches_end = t_idx + m == lengths[e_idx]
    return R, m, reaches_end & terminated_at_end[e_idx]


class EpisodeStager:
    """Holds each seed's current episode (numpy, [E, T, ...]) until its transitions may be stored.

    Without redistribution a transition is released as soon as its n-step window is complete (every step,
    after the first n-1); with it, the whole episode is released when it ends, since r' needs the future.
    `immediate=True` releases each transition's immediate reward r_t too ("immediate"), for selection
    that ranks by it (Config.prio_key = 'reward'). Under 'mixed' redistribution (weight `beta`) each
    transition also carries a second bootstrap, "next_obs2" (s_L) and "discount2" (see `release`).
    `gamma` and `beta` are one number, or one per seed [E] (a population's rows, aqrr.learning.rows).
    """

    def __init__(
        self,
        n_envs: int,
        max_steps: int,
        obs_dim: int,
        n_step: int,
        gamma,
        redistribution: str,
        immediate: bool = False,
        beta=0.0,
    ):
        E, T = n_envs, max_steps
        self.n_step, self.redistribution, self.immediate = n_step, redistribution, immediate
        self.gamma = np.broadcast_to(np.asarray(gamma, np.float64), (E,)).copy()
        self.beta = np.broadcast_to(np.asarray(beta, np.float64), (E,)).copy()
        self.obs = np.zeros((E, T, obs_dim), np.float32)
        self.next_obs = np.zeros((E, T, obs_dim), np.float32)
        self.action = np.zeros((E, T), np.int64)
        self.reward = np.zeros((E, T), np.float64)
        self.obstacle = np.zeros((E, T), bool)
        self.terminated = np.zeros(E, bool)  # the episode's last step terminated
        self.length = np.zeros(E, np.int64)
        self.released = np.zeros(E, np.int64)

    def push(self, mask, obs, action, reward, next_obs, terminated, obstacle) -> None:
        e = np.flatnonzero(mask)
        t = self.length[e]
        self.obs[e, t] = obs[e]
        self.next_obs[e, t] = next_obs[e]
        self.action[e, t] = action[e]
        self.reward[e, t] = reward[e]
        self.obstacle[e, t] = obstacle[e]
        self.terminated[e] = terminated[e]
        self.length[e] += 1

    def release(self, ended: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Transitions ready to store, seed-major: (e_idx, fields). Ended episodes are flushed and cleared."""
        whole_episodes = self.redistribution != "off"
        if whole_episodes:
            upto = np.where(ended, self.length, self.released)
        else:
            upto = np.where(ended, self.length, np.maximum(self.released, self.length - self.n_step + 1))
        counts = upto - self.released
        e_idx = np.repeat(np.arange(len(counts)), counts)
        starts = np.cumsum(counts) - counts
        t_idx = self.released[e_idx] + np.arange(len(e_idx)) - starts[e_idx]
        r_t = self.reward[e_idx, t_idx].copy() if self.immediate or self.redistribution == "mixed" else None
        if whole_episodes:
            for e in np.flatnonzero(ended):
                L = self.length[e]
                self.reward[e, :L] = reward_to_go(self.reward[e, :L], self.gamma[e])
        if self.redistribution == "consistent":
            # y = r'_t, bootstrapping only from the last observation of a truncated episode, γ^(L-t) away.
            R, m = self.reward[e_idx, t_idx], self.length[e_idx] - t_idx
            no_boot = (self.terminated & ended)[e_idx]
        elif self.redistribution == "mixed":
            return e_idx, self._mixed(ended, upto, e_idx, t_idx, r_t)
        else:
            R, m, no_boot = stored_returns(
                self.reward, self.length, self.terminated & ended, e_idx, t_idx, self.n_step, self.gamma
            )
        last = t_idx + m - 1
        out = {
            "obs": self.obs[e_idx, t_idx],
            "action": self.action[e_idx, t_idx],
            "reward": R.astype(np.float32),
            "next_obs": self.next_obs[e_idx, last],
            "discount": np.where(no_boot, 0.0, power(self.gamma[e_idx], m)).astype(np.float32),
            "obstacle": self.obstacle[e_idx, t_idx],
        }
        if self.immediate:
            out["immediate"] = r_t.astype(np.float32)
        self._clear(ended, upto)
        return e_idx, out

    def _mixed(self, ended, upto, e_idx, t_idx, r_t) -> dict[str, np.ndarray]:
        """y = β (r'_t + γ^(L-t) [truncated] Q̂(s_L)) + (1 - β)(r_t + γ [t < L-1 or truncated] Q̂(s_{t+1})):
        stored as R = β r'_t + (1 - β) r_t with two bootstraps, s_{t+1} ("next_obs", "discount") and s_L
        ("next_obs2", "discount2"). β = 0 is the one-step DDQN target, β = 1 the consistent one."""
        beta, gamma = self.beta[e_idx], self.gamma[e_idx]
        L = self.length[e_idx]
        truncated = ~(self.terminated & ended)[e_idx]
        terminal_step = (t_idx == L - 1) & ~truncated
        out = {
            "obs": self.obs[e_idx, t_idx],
            "action": self.action[e_idx, t_idx],
            "reward": (beta * self.reward[e_idx, t_idx] + (1.0 - beta) * r_t).astype(np.float32),
            "next_obs": self.next_obs[e_idx, t_idx],
            "discount": np.where(terminal_step, 0.0, (1.0 - beta) * gamma).astype(np.float32),
            "next_obs2": self.next_obs[e_idx, L - 1],
            "discount2": np.where(truncated, beta * power(gamma, L - t_idx), 0.0).astype(np.float32),
            "obstacle": self.obstacle[e_idx, t_idx],
        }
        if self.immediate:
            out["immediate"] = r_t.astype(np.float32)
        self._clear(ended, upto)
        return out

    def _clear(self, ended, upto) -> None:
        self.released = np.where(ended, 0, upto)
        self.length[ended] = 0
        self.terminated[ended] = False

    def state_dict(self) -> dict:  # the running episodes; gamma and beta come from the config
        return {
            k: v for k, v in vars(self).items() if isinstance(v, np.ndarray) and k not in ("gamma", "beta")
        }

    def load_state_dict(self, state: dict) -> None:
        for k, v in state.items():
            getattr(self, k)[...] = v
