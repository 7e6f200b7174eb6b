"""aqrr: a reproduction of AQRR-DDQN (CMC 2024) for 2D robot path planning.

Importing the package registers the gymnasium environment ``aqrr/PathPlanning-v0``.
"""

from aqrr.env import register_envs as _register_envs

_register_envs()
