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
_TURN_REWARDS = np.where(np.arange(len(ACTION_TURNS_DEG)) != STRAIGHT, REWARD_TURN, 0.0)
_RAYS = np.radians(RAY_ANGLES_DEG)
_RAY_COS = np.cos(_RAYS)[:, None]
_RAY_SIN = np.sin(_RAYS)[:, None]
# Per-feature factors that normalise float64 features [OBS_DIM, N] in metres (bearings are already unitless).
_OBS_SCALE = np.array([1.0 / RAY_RANGE] * 5 + [1.0 / DIAGONAL, 1.0, 1.0] + [1.0 / WORLD_SIZE] * 2)[:, None]
_HALF = 0.5 * WORLD_SIZE


def observation(features: np.ndarray) -> np.ndarray:
    """Normalise and pack features [OBS_DIM, N] in OBS_FIELDS order (rays and goal distance in metres,
    bearing cos and sin, position in metres; float64, overwritten) into the [N, OBS_DIM] float32 layout.
    The clip only absorbs rounding: every feature lies in [-1, 1] by construction."""
    np.minimum(features[0:5], RAY_RANGE, out=features[0:5])
    obs = np.empty((features.shape[1], OBS_DIM), dtype=np.float32)
    np.multiply(features, _OBS_SCALE, out=obs.T)  # computed in float64, rounded once to float32
    np.maximum(obs, -1.0, out=obs)  # np.clip(obs, -1, 1, out=obs) without its Python-level overhead
    return np.minimum(obs, 1.0, out=obs)


def _observation_space() -> spaces.Box:
    return spaces.Box(-1.0, 1.0, (OBS_DIM,), dtype=np.float32)


# Rows of ``_Core.table`` [_ROWS, N] (one column per sub-env). The first _MAP_ROWS are what a reset writes:
# the padded obstacles as [3, MAX_OBSTACLES, N] (x, y, r), then the state an episode starts from. The rest
# follow from those (obstacle constants, cos and sin of the heading, distance to the goal) and are recomputed
# after each reset for all sub-envs at once.
_M = MAX_OBSTACLES
_X, _Y, _GOAL_X, _GOAL_Y, _START_X, _START_Y, _HEADING, _STEPS, _COUNT = range(3 * _M, 3 * _M + 9)
_MAP_ROWS = _COUNT + 1
_R2, _REACH2 = _MAP_ROWS, _MAP_ROWS + _M  # [M] each: r^2 and (r + robot radius)^2
_COS, _SIN, _DIST = range(_REACH2 + _M, _REACH2 + _M + 3)
_ROWS = _DIST + 1


class _Core:
    """State and dynamics of N independent sub-envs as arrays.

    All float state lives in ``table`` (rows above; the attributes set in ``_bind`` are named views of it), so
    that a reset is one column write per new episode. Obstacle arrays are [MAX_OBSTACLES, N] (obstacle-major)
    so that the per-obstacle work broadcasts along the contiguous env axis and reductions over obstacles are
    element-wise; x and y are stacked on a leading axis ([2, ...]) so that one numpy call does both. At
    N = 100 a numpy call costs more than its arithmetic, so the step is written to make few calls.
    """

    def __init__(self, num_envs: int, scenario: str, max_episode_steps: int, collision_terminates: bool):
        n = num_envs
        self.n = n
        self.scenario = scenario
        self.max_episode_steps = int(max_episode_steps)
        self.collision_terminates = bool(collision_terminates)
        self.rngs: list[np.random.Generator | None] = [None] * n
        self.table = np.zeros((_ROWS, n))
        self.table[:_M], self.table[_M : 2 * _M] = PAD_ROW[0], PAD_ROW[1]
        self.table[_COS] = 1.0
        self.map_seeds = np.full(n, -1, dtype=np.int64)
        self.needs_reset = np.zeros(n, dtype=bool)
        self._bind()

    def _bind(self) -> None:
        """Named views of ``table`` and scratch buffers (made again after unpickling: pickle copies views)."""
        t, n, k = self.table, self.n, len(_RAYS)
        self.centres, self.orad = t[: 2 * _M].reshape(2, _M, n), t[2 * _M : 3 * _M]  # [2, M, N], [M, N]
        self.orad2, self.reach2 = t[_R2 : _R2 + _M], t[_REACH2 : _REACH2 + _M]
        self.pos, self.goal, self.start = t[_X : _Y + 1], t[_GOAL_X : _GOAL_Y + 1], t[_START_X : _START_Y + 1]
        self.heading, self.cs, self.dist, self.steps = t[_HEADING], t[_COS : _SIN + 1], t[_DIST], t[_STEPS]
        self._ray_work = np.empty((2, _M, k, n))  # for circle_ray_hits
        # cos and sin of the ray angles, spread to [2, K, N] so that rotating the heading needs no broadcast
        self._ray_cos = np.broadcast_to(_RAY_COS, (2, k, n)).copy()
        self._ray_sin = np.broadcast_to(_RAY_SIN, (2, k, n)).copy()

    # What pickling keeps; _bind() makes the rest.
    _STATE = ("n", "scenario", "max_episode_steps", "collision_terminates", "rngs", "map_seeds")
    _STATE += ("needs_reset",)

    def __getstate__(self):
        return {k: self.__dict__[k] for k in (*self._STATE, "table")}

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._bind()

    # --- reset -------------------------------------------------------------------------------------------
    def reset(self, idx, map_seeds=None, maps=None) -> None:
        """Start new episodes in sub-envs ``idx``. For ``idx[j]``: ``maps[j]`` (a Map) is used as given,
        else ``map_seeds[j]`` (>= 0) forces a random map, else the seed is drawn from the sub-env's own
        generator. ``fixed`` ignores seeds; ``map_seeds`` reads -1 for the fixed and for given maps."""
        columns, seeds = [], []
        for j, i in enumerate(idx):
            forced = None if map_seeds is None else map_seeds[j]
            m = None if maps is None else maps[j]
            if m is not None or self.scenario == "fixed":
                seed = -1
            elif forced is None or forced < 0:
                seed = int(self.rngs[i].integers(0, 2**31))
            else:
                seed = int(forced)
            columns.append(_map_column(m if m is not None else make_map(self.scenario, seed)))
            seeds.append(seed)
        # Column by column: for the few envs of an autoreset this beats fancy indexing.
        for i, column, seed in zip(idx, columns, seeds, strict=True):
            self.table[:_MAP_ROWS, i] = column
            self.map_seeds[i] = seed
            self.needs_reset[i] = False
        # The derived rows, for every sub-env at once: the others get again what they already hold.
        np.multiply(self.orad, self.orad, out=self.orad2)
        np.add(self.orad, ROBOT_RADIUS, out=self.reach2)
        np.multiply(self.reach2, self.reach2, out=self.reach2)
        np.cos(self.heading, out=self.cs[0])
        np.sin(self.heading, out=self.cs[1])
        g = self.goal - self.pos
        np.hypot(g[0], g[1], out=self.dist)

    # --- sensing -----------------------------------------------------------------------------------------
    def sense(self):
        """Observation [N, OBS_DIM] and clearance [N] at the current state."""
        with np.errstate(divide="ignore", invalid="ignore"):
            return self._sense()

    def _sense(self):
        n, p, cs, dist = self.n, self.pos, self.cs, self.dist
        features = np.empty((OBS_DIM, n))
        # Ray directions [2, K, N]: the heading (ch, sh) rotated by each ray angle.
        u = np.empty((2, len(_RAYS), n))
        np.copyto(u, cs[:, None, :])
        c, s = u * self._ray_cos, u * self._ray_sin  # (ch cos, sh cos), (ch sin, sh sin)
        np.subtract(c[0], s[1], out=u[0])
        np.add(c[1], s[0], out=u[1])
        f = p[:, None, :] - self.centres  # [2, M, N]
        d2 = f * f
        d2 = np.add(d2[0], d2[1], out=d2[0])
        rays = circle_ray_hits(f, d2 - self.orad2, u, self._ray_work)
        np.fmin(rays, wall_ray_hits(p, u), out=features[0:5])  # fmin: a NaN (no circle) gives way
        gap = np.sqrt(d2, out=d2)
        gap -= self.orad
        clearance = np.minimum.reduce(gap, axis=0)
        clearance -= ROBOT_RADIUS
        features[5] = dist
        g = self.goal - p
        gc, cg = g * cs, cs * g[::-1]  # (gx ch, gy sh), (ch gy, sh gx)
        bearing = features[6:8]
        np.add(gc[0], gc[1], out=bearing[0])
        np.subtract(cg[0], cg[1], out=bearing[1])
        bearing *= 1.0 / dist
        if np.count_nonzero(dist) < n:  # at the goal the bearing is undefined: read it as straight ahead
            at_goal = dist == 0.0
            bearing[0, at_goal], bearing[1, at_goal] = 1.0, 0.0
        features[8:10] = p
        return observation(features), clearance

    # --- step --------------------------------------------------------------------------------------------
    def step(self, actions):
        actions = np.asarray(actions).reshape(self.n)
        if np.minimum.reduce(actions) < 0 or np.maximum.reduce(actions) >= len(_TURNS):
            raise ValueError(f"actions must lie in 0..{len(_TURNS) - 1}, got {actions}")
        auto = self.needs_reset.copy()  # reset() clears needs_reset in place
        with np.errstate(divide="ignore", invalid="ignore"):
            collision, moved, d_prev = self._move(actions)
            if np.count_nonzero(auto):
                self.reset(np.flatnonzero(auto).tolist())
            obs, clearance = self._sense()

        live = ~auto
        success = self.dist <= GOAL_RADIUS
        success &= moved
        success &= live
        collision &= live
        near = clearance < NEAR_DISTANCE
        near &= live
        r_progress = np.subtract(d_prev, self.dist, out=d_prev)
        r_progress *= REWARD_PROGRESS_SCALE / DIAGONAL
        r_progress *= live
        r_turn = _TURN_REWARDS[actions]
        np.copyto(r_turn, 0.0, where=auto)
        r_near = np.where(near, REWARD_NEAR, 0.0)
        r_terminal = REWARD_GOAL * success + REWARD_COLLISION * collision
        reward = r_progress + r_turn
        reward += r_near
        reward += r_terminal
        terminated = success | collision if self.collision_terminates else success.copy()
        truncated = self.steps >= self.max_episode_steps
        truncated &= live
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

    def _move(self, actions):
        """Turn, then move unless the swept disc collides. Returns the collision flags, their negation and
        the distance to the goal before the move."""
        heading, p = self.heading, self.pos
        heading += _TURNS[actions]
        heading += math.pi
        np.remainder(heading, 2.0 * math.pi, out=heading)
        heading -= math.pi
        np.cos(heading, out=self.cs[0])
        np.sin(heading, out=self.cs[1])
        v = STEP_LENGTH * self.cs
        end = p + v
        collision = swept_circle_hits(p, v, self.centres, self.reach2)
        # Leaving [r, 25 - r]^2; the square is convex, so the end point decides.
        off = np.abs(end - _HALF)
        collision |= np.maximum(off[0], off[1]) > _HALF - ROBOT_RADIUS
        moved = ~collision
        np.copyto(p, end, where=moved)
        d_prev = self.dist.copy()
        g = self.goal - p
        np.hypot(g[0], g[1], out=self.dist)
        self.steps += 1
        return collision, moved, d_prev

    # --- views -------------------------------------------------------------------------------------------
    @property
    def obstacles(self) -> np.ndarray:
        """[N, MAX_OBSTACLES, 3], padded with PAD_ROW."""
        return np.stack([self.centres[0].T, self.centres[1].T, self.orad.T], axis=-1)

    @property
    def positions(self) -> np.ndarray:
        return self.pos.T.copy()

    @property
    def counts(self) -> np.ndarray:
        return self.table[_COUNT].astype(np.int64)


# A map's column of the table's first _MAP_ROWS rows before its obstacles go in: padding rows, zeros.
_EMPTY_COLUMN = np.zeros(_MAP_ROWS)
_EMPTY_COLUMN[: 3 * _M].reshape(3, _M)[:] = np.array(PAD_ROW)[:, None]


@functools.lru_cache(maxsize=1024)  # keyed by Map identity: the fixed map and re-used evaluation maps
def _map_column(m: scenarios.Map) -> np.ndarray:
    """A map as the first _MAP_ROWS rows of its sub-env's column of ``_Core.table`` (read-only)."""
    circles = np.asarray(m.obstacles, dtype=float).reshape(-1, 3)
    k = len(circles)
    if k > _M:
        raise ValueError(f"a map may hold at most {MAX_OBSTACLES} obstacles, got {k}")
    column = _EMPTY_COLUMN.copy()
    column[: 3 * _M].reshape(3, _M)[:, :k] = circles.T
    column[_X : _Y + 1] = column[_START_X : _START_Y + 1] = m.start
    column[_GOAL_X : _GOAL_Y + 1] = m.goal
    column[_HEADING], column[_COUNT] = m.heading, k
    column.setflags(write=False)
    return column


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
