"""CartPole whose process dies (os._exit) at its second reset after being seeded with 0: a worker that crashes
partway, for tests/test_training.py. Registered on import, so gymnasium's "crashing_env:CrashingCartPole-v0"
loads it inside the worker process too."""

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


gym.register("CrashingCartPole-v0", entry_point=CrashingCartPole, max_episode_steps=500)
