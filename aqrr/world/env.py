"""The path-planning environment of the paper (section 4.1), as a gymnasium Env and a native vector env.

Both classes run the same batched numpy core (``_Core``); the single env is the core with N = 1, so the two
agree step for step. Units: metres and radians; angles are counter-clockwise from +x.

Semantics (see docs/environment.md for the full table):

- Each step first turns by ``ACTION_TURNS_DEG[action]`` (positive = left), then moves ``STEP_LENGTH``.
- Collision: the robot disc, swept along the whole move, overlaps an obstacle or leaves the square. The
  move is then cancelled (the robot keeps its previous position but the new heading), the step pays
  ``REWARD_COLLISION`` and, with ``collision_terminates=True`` (default), ends the episode. Without
  termination the robot can turn away on the next step.
- Goal: the centre ends the move within ``GOAL_RADIUS`` of the goal: ``REWARD_GOAL``, terminated.
- Reward = s (d_prev - d_now) / diagonal - 0.01 [turned] - 0.1 [clearance < NEAR_DISTANCE] + terminal, with s
  = ``progress_scale`` (the paper's 10, ``REWARD_PROGRESS_SCALE``) and clearance the edge-to-edge gap between
  the robot disc and the nearest obstacle (walls excluded), taken after the move.
- Truncation: ``truncated`` is True on the step that makes the episode ``max_episode_steps`` long, even if
  that step also terminates (the same rule as gymnasium's TimeLimit, so ``gymnasium.make``'s wrapper and
  the env's own limit agree).
- Vector env: NEXT_STEP autoreset. The step after a sub-env ended returns its reset observation, reward 0,
  terminated/truncated False, ignores its action and sets ``info["autoreset"]``.
- Moving circles (scenarios ``moving_fixed``, ``moving_random``, or a given Map with ``motion``): they move
  every step, collision is tested continuously in each circle's frame, and ``obstacles`` are the circles at
  the current step. ``obs_stack=k`` (any scenario) makes the observation the last k observations side by
  side, oldest first (an episode starts with k copies of its first), so that the agent can see motion.
"""

from __future__ import annotations

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from aqrr.world.dynamics import (  # noqa: F401  (the task's constants, re-exported for users of the env)
    ACTION_TURNS_DEG,
    DIAGONAL,
    GOAL_RADIUS,
    NEAR_DISTANCE,
    OBS_DIM,
    OBS_FIELDS,
    RAY_ANGLES_DEG,
    RAY_RANGE,
    REWARD_COLLISION,
    REWARD_GOAL,
    REWARD_NEAR,
    REWARD_PROGRESS_SCALE,
    REWARD_TURN,
    STEP_LENGTH,
    _Core,
    _observation_space,
)
from aqrr.world.maps import ROBOT_RADIUS
from aqrr.world.scenarios import scenario as get_scenario


def _check_kwargs(scenario, max_episode_steps, render_mode, modes, obs_stack=1):
    get_scenario(scenario)  # an unknown name raises the one-line error
    if max_episode_steps is None or int(max_episode_steps) < 1:
        raise ValueError(f"max_episode_steps must be a positive integer, got {max_episode_steps!r}")
    if isinstance(obs_stack, bool) or not isinstance(obs_stack, int | np.integer) or obs_stack < 1:
        raise ValueError(f"obs_stack must be a positive integer, got {obs_stack!r}")
    if render_mode is not None and render_mode not in modes:
        raise ValueError(f"unknown render_mode {render_mode!r}; allowed: {', '.join(modes)}")


class PathPlanningEnv(gymnasium.Env):
    """One robot in the 25 m square. ``reset(options={"map_seed": k})`` forces random map k;
    ``reset(options={"map": aqrr.world.maps.Map(...)})`` runs a given map (any 0..MAX_OBSTACLES circles).

    Attributes: ``obstacles`` (n, 3), ``start``, ``goal``, ``position`` (2,), ``heading`` (radians),
    ``robot_radius``, ``map_seed`` (-1 on ``fixed``).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        scenario: str = "fixed",
        max_episode_steps: int = 1000,
        collision_terminates: bool = True,
        progress_scale: float = REWARD_PROGRESS_SCALE,
        render_mode: str | None = None,
        obs_stack: int = 1,
    ):
        _check_kwargs(scenario, max_episode_steps, render_mode, self.metadata["render_modes"], obs_stack)
        self.scenario = scenario
        self.render_mode = render_mode
        self.robot_radius = ROBOT_RADIUS
        self.observation_space = _observation_space(obs_stack)
        self.action_space = spaces.Discrete(len(ACTION_TURNS_DEG))
        self._core = _Core(1, scenario, max_episode_steps, collision_terminates, progress_scale, obs_stack)
        self._trail: list[np.ndarray] = []

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._core.rngs[0] = self.np_random
        options = options or {}
        self._core.reset([0], [options.get("map_seed")], [options.get("map")])
        obs, clearance = self._core.sense()
        obs = self._core.stacked(obs, np.ones(1, dtype=bool))
        self._trail = [self.position]
        info = {"map_seed": self.map_seed, "position": self.position, "clearance": float(clearance[0])}
        return obs[0], info

    def step(self, action):
        obs, reward, terminated, truncated, info = self._core.step(np.asarray([action]))
        info = {k: (v[0].copy() if v.ndim > 1 else v[0].item()) for k, v in info.items() if k != "autoreset"}
        if self.render_mode is not None:
            self._trail.append(info["position"])
        return obs[0], float(reward[0]), bool(terminated[0]), bool(truncated[0]), info

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        from aqrr.world.render import render_rgb

        trail = np.array(self._trail)
        return render_rgb(self.obstacles, self.start, self.goal, self.position, self.heading, trail)

    @property
    def obstacles(self) -> np.ndarray:
        return self._core.obstacles[0, : self._core.counts[0]]

    @property
    def start(self) -> np.ndarray:
        return self._core.start[:, 0].copy()

    @property
    def goal(self) -> np.ndarray:
        return self._core.goal[:, 0].copy()

    @property
    def position(self) -> np.ndarray:
        return self._core.pos[:, 0].copy()

    @property
    def heading(self) -> float:
        return float(self._core.heading[0])

    @property
    def map_seed(self) -> int:
        return int(self._core.map_seeds[0])


class PathPlanningVectorEnv(VectorEnv):
    """N robots as numpy arrays (no per-env loop in ``step`` except for the sub-envs that autoreset).

    ``reset(seed=s)``: sub-env i gets seed s + i (an int) or s[i] (a sequence); each has its own generator.
    ``reset(options={"map_seeds": seeds})`` forces one random map per sub-env (an entry < 0: draw one);
    ``reset(options={"maps": [Map or None, ...]})`` gives maps explicitly.
    Attributes: ``positions`` [N, 2], ``headings`` [N], ``starts``/``goals`` [N, 2], ``obstacles``
    [N, MAX_OBSTACLES, 3] padded with PAD_ROW (radius 0, far outside the square), ``obstacle_counts`` [N],
    ``map_seeds`` [N] (-1 on ``fixed``). ``progress_scale`` is one number, or one per sub-env.
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        num_envs: int = 1,
        scenario: str = "fixed",
        max_episode_steps: int = 1000,
        collision_terminates: bool = True,
        progress_scale: float | np.ndarray = REWARD_PROGRESS_SCALE,
        render_mode: str | None = None,
        obs_stack: int = 1,
    ):
        _check_kwargs(scenario, max_episode_steps, render_mode, self.metadata["render_modes"], obs_stack)
        scales = np.asarray(progress_scale, np.float64)
        if scales.ndim > 1 or (scales.ndim == 1 and len(scales) != int(num_envs)):
            raise ValueError(f"progress_scale must be a number or {int(num_envs)} numbers, got {scales}")
        self.num_envs = int(num_envs)
        self.scenario = scenario
        self.render_mode = render_mode
        self.robot_radius = ROBOT_RADIUS
        self.single_observation_space = _observation_space(obs_stack)
        self.single_action_space = spaces.Discrete(len(ACTION_TURNS_DEG))
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._core = _Core(
            self.num_envs, scenario, max_episode_steps, collision_terminates, progress_scale, obs_stack
        )

    def reset(self, *, seed=None, options=None):
        n, core = self.num_envs, self._core
        if seed is not None:
            seeds = [int(seed) + i for i in range(n)] if np.isscalar(seed) else [int(s) for s in seed]
            if len(seeds) != n:
                raise ValueError(f"reset(seed=...) needs an int or {n} seeds, got {len(seeds)}")
            core.rngs = [seeding.np_random(s)[0] for s in seeds]
            super().reset(seed=seeds[0])
        else:
            core.rngs = [r if r is not None else seeding.np_random()[0] for r in core.rngs]
        options = options or {}
        map_seeds, maps = options.get("map_seeds"), options.get("maps")
        for key, value in (("map_seeds", map_seeds), ("maps", maps)):
            if value is not None and len(value) != n:
                raise ValueError(f"options[{key!r}] needs {n} entries, got {len(value)}")
        core.reset(list(range(n)), None if map_seeds is None else [int(k) for k in map_seeds], maps)
        obs, clearance = core.sense()
        obs = core.stacked(obs, np.ones(n, dtype=bool))
        return obs, {"map_seed": core.map_seeds.copy(), "position": core.positions, "clearance": clearance}

    def step(self, actions):
        return self._core.step(actions)

    def skip_autoreset(self, mask) -> None:
        """Sub-envs in ``mask`` that just ended are not reset by the next step: they go on from where they
        ended, outside any episode. For evaluation, where only a sub-env's first episode counts and each
        reset would draw a new map for nothing (a blocked map takes ~16 ms)."""
        self._core.needs_reset &= ~np.asarray(mask, dtype=bool)

    def state_dict(self) -> dict:
        """Everything a step depends on, as arrays and plain values (for checkpoints that load as data)."""
        return self._core.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self._core.load_state_dict(state)

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        from aqrr.world.render import render_rgb

        c, counts = self._core, self._core.counts
        return tuple(
            render_rgb(self.obstacles[i, : counts[i]], c.start[:, i], c.goal[:, i], c.pos[:, i], c.heading[i])
            for i in range(self.num_envs)
        )

    @property
    def positions(self) -> np.ndarray:
        return self._core.positions

    @property
    def headings(self) -> np.ndarray:
        return self._core.heading.copy()

    @property
    def starts(self) -> np.ndarray:
        return self._core.start.T.copy()

    @property
    def goals(self) -> np.ndarray:
        return self._core.goal.T.copy()

    @property
    def obstacles(self) -> np.ndarray:
        return self._core.obstacles

    @property
    def obstacle_counts(self) -> np.ndarray:
        return self._core.counts

    @property
    def map_seeds(self) -> np.ndarray:
        return self._core.map_seeds.copy()
