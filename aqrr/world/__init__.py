"""The world: geometry, maps, the study's scenarios and the gymnasium environment (numpy/numba, no torch).

The env is registered here, by its entry points' names: importing `aqrr` (a Ray worker does, to read a
task) then costs gymnasium's import, not numba's and the env's.
"""

import gymnasium

ENV_ID = "aqrr/PathPlanning-v0"


def register_envs() -> None:
    """Register ENV_ID (single and vector entry points); safe to call more than once."""
    if ENV_ID in gymnasium.registry:
        return
    gymnasium.register(
        id=ENV_ID,
        entry_point="aqrr.world.env:PathPlanningEnv",
        vector_entry_point="aqrr.world.env:PathPlanningVectorEnv",
        max_episode_steps=1000,
    )
