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
- Reward = 10 (d_prev - d_now) / diagonal - 0.01 [turned] - 0.1 [clearance < NEAR_DISTANCE] + terminal,
  with clearance the edge-to-edge gap between the robot disc and the nearest obstacle (walls excluded),
  taken after the move.
- Truncation: ``truncated`` is True on the step that makes the episode ``max_episode_steps`` long, even if
  that step also terminates (the same rule as gymnasium's TimeLimit, so ``gymnasium.make``'s wrapper and
  the env's own limit agree).
- Vector env: NEXT_STEP autoreset. The step after a sub-env ended returns its reset observation, reward 0,
  terminated/truncated False, ignores its action and sets ``info["autoreset"]``.
"""

from __future__ import annotations

import functools
import math

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from aqrr import scenarios
from aqrr.geometry import WORLD_SIZE, circle_ray_hits, swept_circle_hits, wall_ray_hits
from aqrr.scenarios import MAX_OBSTACLES, PAD_ROW, ROBOT_RADIUS, make_map

ENV_ID = "aqrr/PathPlanning-v0"

DIAGONAL = WORLD_SIZE * math.sqrt(2.0)
STEP_LENGTH = 0.4
GOAL_RADIUS = 0.6
NEAR_DISTANCE = 0.8
RAY_RANGE = 5.0
RAY_ANGLES_DEG = (-60.0, -30.0, 0.0, 30.0, 60.0)
ACTION_TURNS_DEG = (30.0, 15.0, 0.0, -15.0, -30.0)  # 0 = left 30, 1 = left 15, 2 = straight, 3/4 = right
STRAIGHT = ACTION_TURNS_DEG.index(0.0)

REWARD_PROGRESS_SCALE = 10.0
REWARD_TURN = -0.01
REWARD_NEAR = -0.1
REWARD_COLLISION = -1.0
REWARD_GOAL = 10.0

# The observation layout, in the only place it is defined (``observation`` below fills it).
OBS_FIELDS = (
    "ray_m60", "ray_m30", "ray_0", "ray_p30", "ray_p60",  # range / RAY_RANGE, clipped to 1
    "goal_distance",  # distance to goal / DIAGONAL
    "bearing_cos", "bearing_sin",  # of (bearing to goal - heading)
    "x", "y",  # position / WORLD_SIZE
)  # fmt: skip
OBS_DIM = len(OBS_FIELDS)

_TURNS = np.radians(ACTION_TURNS_DEG)
_RAYS = np.radians(RAY_ANGLES_DEG)
_RAY_COS = np.cos(_RAYS)[:, None]
_RAY_SIN = np.sin(_RAYS)[:, None]


def observation(rays, goal_distance, bearing_cos, bearing_sin, x, y) -> np.ndarray:
    """Normalise and pack the features (metres; rays [5, N]) into the [N, OBS_DIM] float32 layout of
    OBS_FIELDS. The clip only absorbs rounding: every feature lies in [-1, 1] by construction."""
    obs = np.empty((len(x), OBS_DIM), dtype=np.float32)
    np.multiply(np.minimum(rays, RAY_RANGE), 1.0 / RAY_RANGE, out=obs[:, 0:5].T)
    np.multiply(goal_distance, 1.0 / DIAGONAL, out=obs[:, 5])
    obs[:, 6] = bearing_cos
    obs[:, 7] = bearing_sin
    np.multiply(x, 1.0 / WORLD_SIZE, out=obs[:, 8])
    np.multiply(y, 1.0 / WORLD_SIZE, out=obs[:, 9])
    return np.clip(obs, -1.0, 1.0, out=obs)


def _observation_space() -> spaces.Box:
    return spaces.Box(-1.0, 1.0, (OBS_DIM,), dtype=np.float32)


class _Core:
    """State and dynamics of N independent sub-envs as arrays.

    Obstacle arrays are [MAX_OBSTACLES, N] (obstacle-major) so that the per-obstacle work broadcasts along
    the contiguous env axis and reductions over obstacles are plain element-wise minima.
    """

    def __init__(self, num_envs: int, scenario: str, max_episode_steps: int, collision_terminates: bool):
        n, m = num_envs, MAX_OBSTACLES
        self.n = n
        self.scenario = scenario
        self.max_episode_steps = int(max_episode_steps)
        self.collision_terminates = bool(collision_terminates)
        self.rngs: list[np.random.Generator | None] = [None] * n
        self.x = np.zeros(n)
        self.y = np.zeros(n)
        self.heading = np.zeros(n)
        self.ch = np.ones(n)  # cos and sin of the heading, shared by the move and the rays
        self.sh = np.zeros(n)
        self.start = np.zeros((n, 2))
        self.goal = np.zeros((n, 2))
        self.ox = np.full((m, n), PAD_ROW[0])
        self.oy = np.full((m, n), PAD_ROW[1])
        self.orad = np.zeros((m, n))
        self.orad2 = np.zeros((m, n))  # r^2
        self.hit_r2 = np.zeros((m, n))  # (r + robot radius)^2
        self.counts = np.zeros(n, dtype=np.int64)
        self.map_seeds = np.full(n, -1, dtype=np.int64)
        self.dist = np.zeros(n)  # distance to goal now
        self.steps = np.zeros(n, dtype=np.int64)
        self.needs_reset = np.zeros(n, dtype=bool)

    # --- reset -------------------------------------------------------------------------------------------
    def reset(self, idx, map_seeds=None, maps=None) -> None:
        """Start new episodes in sub-envs ``idx``. For ``idx[j]``: ``maps[j]`` (a Map) is used as given,
        else ``map_seeds[j]`` (>= 0) forces a random map, else the seed is drawn from the sub-env's own
        generator. ``fixed`` ignores seeds; ``map_seeds`` reads -1 for the fixed and for given maps."""
        obstacles, state, seeds = [], [], []
        for j, i in enumerate(idx):
            forced = None if map_seeds is None else map_seeds[j]
            m = None if maps is None else maps[j]
            if m is not None or self.scenario == "fixed":
                seed = -1
            elif forced is None or forced < 0:
                seed = int(self.rngs[i].integers(0, 2**31))
            else:
                seed = int(forced)
            rows, map_state = _map_record(m if m is not None else make_map(self.scenario, seed))
            obstacles.append(rows)
            state.append(map_state)
            seeds.append(seed)
        obstacles = np.array(obstacles).transpose(2, 1, 0)  # [3, M, k]
        state = np.array(state).T
        self.ox[:, idx], self.oy[:, idx], self.orad[:, idx] = obstacles
        self.orad2[:, idx] = obstacles[2] ** 2
        self.hit_r2[:, idx] = (obstacles[2] + ROBOT_RADIUS) ** 2
        self.start[idx] = state[0:2].T
        self.goal[idx] = state[2:4].T
        self.x[idx], self.y[idx] = state[0], state[1]
        self.heading[idx] = state[4]
        self.ch[idx], self.sh[idx] = np.cos(state[4]), np.sin(state[4])
        self.counts[idx] = state[5]
        self.map_seeds[idx] = seeds
        self.dist[idx] = np.hypot(state[2] - state[0], state[3] - state[1])
        self.steps[idx] = 0
        self.needs_reset[idx] = False

    # --- sensing -----------------------------------------------------------------------------------------
    def sense(self):
        """Observation [N, OBS_DIM] and clearance [N] at the current state."""
        ch, sh = self.ch, self.sh
        ux = ch * _RAY_COS - sh * _RAY_SIN  # heading rotated by each ray angle: [K, N]
        uy = sh * _RAY_COS + ch * _RAY_SIN
        fx = self.x - self.ox
        fy = self.y - self.oy
        d2 = fx * fx + fy * fy
        rays = circle_ray_hits(fx, fy, d2 - self.orad2, ux, uy)
        rays = np.fmin(rays, wall_ray_hits(self.x, self.y, ux, uy))  # fmin: a NaN (no circle) gives way
        clearance = (np.sqrt(d2) - self.orad).min(axis=0) - ROBOT_RADIUS
        gx = self.goal[:, 0] - self.x
        gy = self.goal[:, 1] - self.y
        with np.errstate(invalid="ignore", divide="ignore"):
            inv = 1.0 / self.dist
        bcos = (gx * ch + gy * sh) * inv
        bsin = (ch * gy - sh * gx) * inv
        at_goal = self.dist == 0.0
        if at_goal.any():
            bcos[at_goal], bsin[at_goal] = 1.0, 0.0
        return observation(rays, self.dist, bcos, bsin, self.x, self.y), clearance

    # --- step --------------------------------------------------------------------------------------------
    def step(self, actions):
        actions = np.asarray(actions).reshape(self.n)
        if actions.min() < 0 or actions.max() >= len(_TURNS):
            raise ValueError(f"actions must lie in 0..{len(_TURNS) - 1}, got {actions}")
        auto = self.needs_reset.copy()  # reset() clears needs_reset in place

        heading = np.remainder(self.heading + _TURNS[actions] + math.pi, 2.0 * math.pi) - math.pi
        ch, sh = np.cos(heading), np.sin(heading)
        vx = STEP_LENGTH * ch
        vy = STEP_LENGTH * sh
        x1 = self.x + vx
        y1 = self.y + vy
        collision = swept_circle_hits(self.x, self.y, vx, vy, self.ox, self.oy, self.hit_r2)
        # Leaving [r, 25 - r]^2; the square is convex, so the end point decides.
        half = 0.5 * WORLD_SIZE
        collision |= np.maximum(np.abs(x1 - half), np.abs(y1 - half)) > half - ROBOT_RADIUS

        self.heading, self.ch, self.sh = heading, ch, sh
        self.x = np.where(collision, self.x, x1)
        self.y = np.where(collision, self.y, y1)
        d_prev = self.dist
        self.dist = np.hypot(self.goal[:, 0] - self.x, self.goal[:, 1] - self.y)
        self.steps += 1

        if auto.any():
            self.reset(np.flatnonzero(auto).tolist())
        obs, clearance = self.sense()

        live = ~auto
        success = (self.dist <= GOAL_RADIUS) & ~collision & live
        collision &= live
        near = (clearance < NEAR_DISTANCE) & live
        r_progress = (REWARD_PROGRESS_SCALE / DIAGONAL) * (d_prev - self.dist) * live
        r_turn = np.where((actions != STRAIGHT) & live, REWARD_TURN, 0.0)
        r_near = np.where(near, REWARD_NEAR, 0.0)
        r_terminal = REWARD_GOAL * success + REWARD_COLLISION * collision
        reward = r_progress + r_turn + r_near + r_terminal
        terminated = success | (collision & self.collision_terminates)
        truncated = (self.steps >= self.max_episode_steps) & live
        self.needs_reset = terminated | truncated
        info = {
            "reward_progress": r_progress,
            "reward_turn": r_turn,
            "reward_near": r_near,
            "reward_terminal": r_terminal,
            "success": success,
            "collision": collision,
            "near_obstacle": near,
            "position": self.positions,
            "clearance": clearance,
            "autoreset": auto,
        }
        return obs, reward, terminated, truncated, info

    # --- views -------------------------------------------------------------------------------------------
    @property
    def obstacles(self) -> np.ndarray:
        """[N, MAX_OBSTACLES, 3], padded with PAD_ROW."""
        return np.stack([self.ox.T, self.oy.T, self.orad.T], axis=-1)

    @property
    def positions(self) -> np.ndarray:
        p = np.empty((self.n, 2))
        p[:, 0], p[:, 1] = self.x, self.y
        return p


@functools.lru_cache(maxsize=1024)  # keyed by Map identity: the fixed map and re-used evaluation maps
def _map_record(m: scenarios.Map):
    """A map as padded obstacle rows and (start x, start y, goal x, goal y, heading, obstacle count)."""
    circles = np.asarray(m.obstacles, dtype=float).reshape(-1, 3).tolist()
    k = len(circles)
    if k > MAX_OBSTACLES:
        raise ValueError(f"a map may hold at most {MAX_OBSTACLES} obstacles, got {k}")
    (sx, sy), (gx, gy) = map(float, m.start), map(float, m.goal)
    return circles + [PAD_ROW] * (MAX_OBSTACLES - k), (sx, sy, gx, gy, float(m.heading), k)


def _check_kwargs(scenario, max_episode_steps, render_mode, modes):
    if scenario not in scenarios.SCENARIOS:
        make_map(scenario, 0)  # raises the one-line ValueError
    if max_episode_steps is None or int(max_episode_steps) < 1:
        raise ValueError(f"max_episode_steps must be a positive integer, got {max_episode_steps!r}")
    if render_mode is not None and render_mode not in modes:
        raise ValueError(f"unknown render_mode {render_mode!r}; allowed: {', '.join(modes)}")


class PathPlanningEnv(gymnasium.Env):
    """One robot in the 25 m square. ``reset(options={"map_seed": k})`` forces random map k;
    ``reset(options={"map": aqrr.scenarios.Map(...)})`` runs a given map (any 0..MAX_OBSTACLES circles).

    Attributes: ``obstacles`` (n, 3), ``start``, ``goal``, ``position`` (2,), ``heading`` (radians),
    ``robot_radius``, ``map_seed`` (-1 on ``fixed``).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        scenario: str = "fixed",
        max_episode_steps: int = 1000,
        collision_terminates: bool = True,
        render_mode: str | None = None,
    ):
        _check_kwargs(scenario, max_episode_steps, render_mode, self.metadata["render_modes"])
        self.scenario = scenario
        self.render_mode = render_mode
        self.robot_radius = ROBOT_RADIUS
        self.observation_space = _observation_space()
        self.action_space = spaces.Discrete(len(ACTION_TURNS_DEG))
        self._core = _Core(1, scenario, max_episode_steps, collision_terminates)
        self._trail: list[np.ndarray] = []

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._core.rngs[0] = self.np_random
        options = options or {}
        self._core.reset([0], [options.get("map_seed")], [options.get("map")])
        obs, clearance = self._core.sense()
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
        from aqrr.plotting import render_rgb

        trail = np.array(self._trail)
        return render_rgb(self.obstacles, self.start, self.goal, self.position, self.heading, trail)

    @property
    def obstacles(self) -> np.ndarray:
        return self._core.obstacles[0, : self._core.counts[0]]

    @property
    def start(self) -> np.ndarray:
        return self._core.start[0].copy()

    @property
    def goal(self) -> np.ndarray:
        return self._core.goal[0].copy()

    @property
    def position(self) -> np.ndarray:
        return self._core.positions[0]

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
    ``map_seeds`` [N] (-1 on ``fixed``).
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        num_envs: int = 1,
        scenario: str = "fixed",
        max_episode_steps: int = 1000,
        collision_terminates: bool = True,
        render_mode: str | None = None,
    ):
        _check_kwargs(scenario, max_episode_steps, render_mode, self.metadata["render_modes"])
        self.num_envs = int(num_envs)
        self.scenario = scenario
        self.render_mode = render_mode
        self.robot_radius = ROBOT_RADIUS
        self.single_observation_space = _observation_space()
        self.single_action_space = spaces.Discrete(len(ACTION_TURNS_DEG))
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._core = _Core(self.num_envs, scenario, max_episode_steps, collision_terminates)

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
        return obs, {"map_seed": core.map_seeds.copy(), "position": core.positions, "clearance": clearance}

    def step(self, actions):
        return self._core.step(actions)

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        from aqrr.plotting import render_rgb

        c = self._core
        return tuple(
            render_rgb(self.obstacles[i, : c.counts[i]], c.start[i], c.goal[i], c.positions[i], c.heading[i])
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
        return self._core.start.copy()

    @property
    def goals(self) -> np.ndarray:
        return self._core.goal.copy()

    @property
    def obstacles(self) -> np.ndarray:
        return self._core.obstacles

    @property
    def obstacle_counts(self) -> np.ndarray:
        return self._core.counts.copy()

    @property
    def map_seeds(self) -> np.ndarray:
        return self._core.map_seeds.copy()


def register_envs() -> None:
    """Register ENV_ID (single and vector entry points); safe to call more than once."""
    if ENV_ID in gymnasium.registry:
        return
    gymnasium.register(
        id=ENV_ID,
        entry_point="aqrr.env:PathPlanningEnv",
        vector_entry_point="aqrr.env:PathPlanningVectorEnv",
        max_episode_steps=1000,
    )
