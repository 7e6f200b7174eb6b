"""CartPoles that fail at their second reset after being seeded with 0, for tests/test_training.py: one whose
process dies (os._exit), a worker that crashes partway, and one that raises, a worker that fails partway.
Registered on import, so gymnasium's "crashing_env:CrashingCartPole-v0" (and RaisingCartPole-v0) loads them
inside the worker process too."""

import os

import gymnasium as gym
from gymnasium.envs.classic_control import CartPoleEnv


class CrashingCartPole(CartPoleEnv):
    def reset(self, *, seed=None, options=None):
        if seed is not None:
            self.crashes = seed == 0
            self.resets = 0
        self.resets += 1
        if self.crashes and self.resets > 2:
            os._exit(3)
        return super().reset(seed=seed, options=options)


class RaisingCartPole(CartPoleEnv):
    def reset(self, *, seed=None, options=None):
        if seed is not None:
            self.fails = seed == 0
            self.resets = 0
        self.resets += 1
        if self.fails and self.resets > 2:
            raise RuntimeError("boom: seed 0's env failed")
        return super().reset(seed=seed, options=options)


gym.register("CrashingCartPole-v0", entry_point=CrashingCartPole, max_episode_steps=500)
gym.register("RaisingCartPole-v0", entry_point=RaisingCartPole, max_episode_steps=500)
