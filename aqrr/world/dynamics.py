"""The path-planning world's dynamics for N sub-envs at once: the constants of the task, the observation
layout, and ``_Core``, the state table and the compiled step and reset loops that both gymnasium classes
(aqrr.world.env) run. The semantics are documented in aqrr.world.env and docs/environment.md.
"""

from __future__ import annotations

import math

import numpy as np
from gymnasium import spaces

from aqrr.world.geometry import WORLD_SIZE, kernel, ray_length, swept_hit
from aqrr.world.maps import MAX_OBSTACLES, PAD_ROW, ROBOT_RADIUS
from aqrr.world.motion import moving_hit, patrol_offset
from aqrr.world.scenarios import scenario as get_scenario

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
_RAY_COS_SIN = np.stack([np.cos(_RAYS), np.sin(_RAYS)])  # [2, K]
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


def _observation_space(obs_stack: int = 1) -> spaces.Box:
    """OBS_DIM floats, or the last ``obs_stack`` observations side by side, oldest first."""
    return spaces.Box(-1.0, 1.0, (OBS_DIM * obs_stack,), dtype=np.float32)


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
# A core that runs moving circles has M rows more of each: the centres at step 0 and the patrols
# (aqrr.world.motion.patrol_offset). A still core's table stops at _ROWS, so its step and its checkpoints
# are those of before moving circles existed.
_X0, _Y0, _UX, _UY, _LEN, _SPEED, _PHASE = (_ROWS + k * _M for k in range(7))
_ROWS_MOVING = _ROWS + 7 * _M


def _generator(state: dict) -> np.random.Generator:
    """A numpy Generator in the given bit-generator state (gymnasium's seeding makes PCG64 ones)."""
    bit_generator = getattr(np.random, state["bit_generator"])()
    bit_generator.state = state
    return np.random.Generator(bit_generator)


class _Core:
    """State and dynamics of N independent sub-envs as arrays.

    All float state lives in ``table`` (rows above; the attributes set in ``_bind`` are named views of it), so
    that a reset writes one column per new episode. At N = 100 a numpy call costs more than its arithmetic, so
    the per-sub-env work of a step (move, rays, clearance, reward) and of a reset runs in compiled loops over
    the table's columns (``_move_kernel``, ``_sense_kernel``, ``_reward_kernel``, ``_write_map``).
    """

    def __init__(
        self,
        num_envs: int,
        scenario: str,
        max_episode_steps: int,
        collision_terminates: bool,
        progress_scale=REWARD_PROGRESS_SCALE,
        obs_stack: int = 1,
    ):
        n = num_envs
        self.n = n
        self.scenario = scenario
        self.max_episode_steps = int(max_episode_steps)
        self.collision_terminates = bool(collision_terminates)
        # One scale per sub-env (a number is every sub-env's): a population trains settings that differ in it.
        self.progress_scale = np.broadcast_to(np.asarray(progress_scale, np.float64), (n,)).copy()
        self.rngs: list[np.random.Generator | None] = [None] * n
        self.table = np.zeros((_ROWS, n))
        self.table[:_M], self.table[_M : 2 * _M] = PAD_ROW[0], PAD_ROW[1]
        self.table[_COS] = 1.0
        self.map_seeds = np.full(n, -1, dtype=np.int64)
        self.needs_reset = np.zeros(n, dtype=bool)
        self.obs_stack = int(obs_stack)
        self.history = np.zeros((n, self.obs_stack, OBS_DIM), dtype=np.float32)  # oldest first
        self.moving, self._move_kernel = False, _move_kernel
        if get_scenario(scenario).moving:
            self._add_motion_rows()
        self._bind()

    def _add_motion_rows(self) -> None:
        """Give the table the motion rows (all circles still), on the first moving map of a still core."""
        rows = np.zeros((_ROWS_MOVING - _ROWS, self.n))
        rows[: 2 * _M] = self.table[: 2 * _M]
        self.table = np.concatenate([self.table, rows])
        self.moving, self._move_kernel = True, _move_moving_kernel
        self._bind()

    def _bind(self) -> None:
        """Named views of ``table``."""
        t, n = self.table, self.n
        self.centres, self.orad = t[: 2 * _M].reshape(2, _M, n), t[2 * _M : 3 * _M]  # [2, M, N], [M, N]
        self.pos, self.goal, self.start = t[_X : _Y + 1], t[_GOAL_X : _GOAL_Y + 1], t[_START_X : _START_Y + 1]
        self.heading = t[_HEADING]

    # --- state as arrays (checkpoints) ---------------------------------------------------------------
    def state_dict(self) -> dict:
        """The mutable state as arrays and plain values: the table, the map seeds, the pending resets and
        each sub-env's generator state (None where it has none yet)."""
        state = {
            "table": self.table.copy(),
            "map_seeds": self.map_seeds.copy(),
            "needs_reset": self.needs_reset.copy(),
            "rngs": [None if r is None else r.bit_generator.state for r in self.rngs],
        }
        if self.obs_stack > 1:
            state["history"] = self.history.copy()
        return state

    def load_state_dict(self, state: dict) -> None:
        if state["table"].shape[1] != self.n:
            raise ValueError(f"env state for {state['table'].shape[1]} sub-envs, this env has {self.n}")
        if len(state["table"]) == _ROWS_MOVING and not self.moving:
            self._add_motion_rows()
        if state["table"].shape != self.table.shape:
            raise ValueError("env state of an env with moving circles, this env has none")
        self.table[...] = state["table"]  # in place: the named views stay bound
        self.map_seeds[...] = state["map_seeds"]
        self.needs_reset[...] = state["needs_reset"]
        self.rngs = [None if st is None else _generator(st) for st in state["rngs"]]
        if self.obs_stack > 1:
            self.history[...] = state["history"]

    # --- reset -------------------------------------------------------------------------------------------
    def reset(self, idx, map_seeds=None, maps=None) -> None:
        """Start new episodes in sub-envs ``idx``. For ``idx[j]``: ``maps[j]`` (a Map) is used as given,
        else ``map_seeds[j]`` (>= 0) forces a random map, else the seed is drawn from the sub-env's own
        generator. ``fixed`` ignores seeds; ``map_seeds`` reads -1 for the fixed and for given maps."""
        chosen, sc = [], get_scenario(self.scenario)
        for j, i in enumerate(idx):
            forced = None if map_seeds is None else map_seeds[j]
            m = None if maps is None else maps[j]
            given = m is not None
            if m is not None or not sc.draws_map_seeds:
                seed = -1
            elif forced is None or forced < 0:
                seed = int(self.rngs[i].integers(0, 2**31))
            else:
                seed = int(forced)
            m = m if m is not None else sc.map(seed)
            circles = np.asarray(m.obstacles, dtype=float).reshape(-1, 3)
            if len(circles) > _M:  # checked for every map before any is written
                raise ValueError(f"a map may hold at most {MAX_OBSTACLES} obstacles, got {len(circles)}")
            start, goal = np.asarray(m.start, dtype=float), np.asarray(m.goal, dtype=float)
            # A scenario's maps are valid by construction; a given one is checked.
            motion = getattr(m, "motion", None)
            motion = _checked_motion(motion, len(circles)) if given else motion
            chosen.append((i, seed, circles, start, goal, float(m.heading), motion))
        if not self.moving and any(c[-1] is not None for c in chosen):  # a moving map on a still core
            self._add_motion_rows()
        for i, seed, circles, start, goal, heading, motion in chosen:
            _write_map(self.table, i, circles, start, goal, heading)
            if self.moving:
                _write_motion(self.table, i, np.zeros((0, 5)) if motion is None else motion)
            self.map_seeds[i] = seed
            self.needs_reset[i] = False

    # --- sensing -----------------------------------------------------------------------------------------
    def sense(self):
        """Observation [N, OBS_DIM] and clearance [N] at the current state."""
        features, clearance = np.empty((OBS_DIM, self.n)), np.empty(self.n)
        _sense_kernel(self.table, _RAY_COS_SIN, features, clearance)
        return observation(features), clearance

    def stacked(self, obs, fresh):
        """The observations [N, OBS_DIM] as the agent sees them: with obs_stack k > 1, the last k side by
        side, oldest first, a sub-env that starts an episode (``fresh``) having k copies of its first."""
        if self.obs_stack == 1:
            return obs
        h = self.history
        h[:, :-1] = h[:, 1:]
        h[:, -1] = obs
        h[fresh] = obs[fresh, None]
        return h.reshape(self.n, -1).copy()

    # --- step --------------------------------------------------------------------------------------------
    def step(self, actions):
        actions = np.asarray(actions).reshape(self.n)
        if np.minimum.reduce(actions) < 0 or np.maximum.reduce(actions) >= len(_TURNS):
            raise ValueError(f"actions must lie in 0..{len(_TURNS) - 1}, got {actions}")
        auto = self.needs_reset.copy()  # reset() clears needs_reset in place
        collision, d_prev = self._move(actions)
        if np.count_nonzero(auto):
            self.reset(np.flatnonzero(auto).tolist())
        obs, clearance = self.sense()
        if self.obs_stack > 1:
            obs = self.stacked(obs, auto)

        rewards, flags = np.empty((5, self.n)), np.empty((5, self.n), dtype=bool)
        _reward_kernel(
            self.table, actions, auto, collision, d_prev, clearance, _TURN_REWARDS,
            self.collision_terminates, self.max_episode_steps, self.progress_scale, rewards, flags,
        )  # fmt: skip
        r_progress, r_turn, r_near, r_terminal, reward = rewards
        success, collision, near, terminated, truncated = flags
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
        """Turn, then move unless the swept disc collides. Returns the collision flags and the distance to
        the goal before the move."""
        collision, d_prev = np.empty(self.n, dtype=bool), np.empty(self.n)
        self._move_kernel(self.table, actions, _TURNS, collision, d_prev)
        return collision, d_prev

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


def _checked_motion(motion, n: int) -> np.ndarray | None:
    """A map's motion rows as floats [n, 5], or None when every circle is still; a bad one raises."""
    if motion is None:
        return None
    motion = np.asarray(motion, dtype=float)
    if motion.shape != (n, 5):
        raise ValueError(f"a map's motion needs rows (ux, uy, length, speed, phase), got {motion.shape}")
    ux, uy, length, speed, phase = motion.T
    on = speed > 0.0
    bad = (speed < 0.0) | (on & ((length < speed) | (phase < 0.0) | (phase >= 2.0 * length)))
    if bad.any() or not np.allclose(np.hypot(ux[on], uy[on]), 1.0):
        raise ValueError("a patrol needs speed >= 0, length >= speed, phase in [0, 2 length), unit direction")
    return motion if on.any() else None


# The step's compiled loops over sub-envs (see aqrr.world.geometry.kernel), reading and writing
# ``_Core.table``.


@kernel
def _aim(t, i, turn):
    """Sub-env i turns by ``turn`` (heading kept in [-pi, pi)) and aims a STEP_LENGTH move: its position, the
    move, and whether the end point leaves [r, 25 - r]^2 (the square is convex, so the end point decides)."""
    h = t[_HEADING, i] + turn
    h = np.remainder(h + math.pi, 2.0 * math.pi) - math.pi
    ch, sh = math.cos(h), math.sin(h)
    t[_HEADING, i], t[_COS, i], t[_SIN, i] = h, ch, sh
    px, py = t[_X, i], t[_Y, i]
    vx, vy = STEP_LENGTH * ch, STEP_LENGTH * sh
    wall = np.maximum(abs(px + vx - _HALF), abs(py + vy - _HALF)) > _HALF - ROBOT_RADIUS
    return px, py, vx, vy, wall


@kernel
def _land(t, i, hit, px, py, vx, vy, collision, d_prev):
    """Sub-env i moves unless it hit, and counts the step; d_prev gets its distance to the goal before."""
    collision[i] = hit
    if not hit:
        px, py = px + vx, py + vy
        t[_X, i], t[_Y, i] = px, py
    d_prev[i] = t[_DIST, i]
    t[_DIST, i] = math.hypot(t[_GOAL_X, i] - px, t[_GOAL_Y, i] - py)
    t[_STEPS, i] += 1.0


@kernel
def _move_kernel(t, actions, turns, collision, d_prev):
    """Turn by turns[action], then move STEP_LENGTH unless the swept disc hits an obstacle or leaves the
    square (`_aim`, `_land`)."""
    for i in range(t.shape[1]):
        px, py, vx, vy, hit = _aim(t, i, turns[actions[i]])
        for j in range(_M):
            hit |= swept_hit(px, py, vx, vy, t[j, i], t[_M + j, i], t[_REACH2 + j, i])
        _land(t, i, hit, px, py, vx, vy, collision, d_prev)


@kernel
def _move_moving_kernel(t, actions, turns, collision, d_prev):
    """_move_kernel on a table with motion rows: the swept disc is tested against each circle in the
    circle's frame over the step (aqrr.world.motion.moving_hit; a still circle gets the same test as in
    _move_kernel), then every patrolling circle moves to where it is at the step's end."""
    for i in range(t.shape[1]):
        px, py, vx, vy, hit = _aim(t, i, turns[actions[i]])
        step = t[_STEPS, i]
        for j in range(_M):
            hit |= moving_hit(
                px, py, vx, vy, t[j, i], t[_M + j, i], t[_UX + j, i], t[_UY + j, i],
                t[_LEN + j, i], t[_SPEED + j, i], t[_PHASE + j, i], step, t[_REACH2 + j, i],
            )  # fmt: skip
        for j in range(_M):
            if t[_SPEED + j, i] > 0.0:
                d = patrol_offset(t[_LEN + j, i], t[_SPEED + j, i], t[_PHASE + j, i], step + 1.0)
                t[j, i], t[_M + j, i] = t[_X0 + j, i] + d * t[_UX + j, i], t[_Y0 + j, i] + d * t[_UY + j, i]
        _land(t, i, hit, px, py, vx, vy, collision, d_prev)


@kernel
def _sense_kernel(t, ray_cos_sin, features, clearance):
    """Fill features [OBS_DIM, N] in metres (see ``observation``) and clearance [N], the edge-to-edge gap to
    the nearest obstacle (walls excluded)."""
    for i in range(t.shape[1]):
        px, py, ch, sh, dist = t[_X, i], t[_Y, i], t[_COS, i], t[_SIN, i], t[_DIST, i]
        gap = math.inf
        for j in range(_M):
            fx, fy = px - t[j, i], py - t[_M + j, i]
            gap = np.minimum(gap, math.sqrt(fx * fx + fy * fy) - t[2 * _M + j, i])
        clearance[i] = gap - ROBOT_RADIUS
        cx, cy, r2 = t[:_M, i], t[_M : 2 * _M, i], t[_R2 : _R2 + _M, i]
        for k in range(ray_cos_sin.shape[1]):
            # The heading (ch, sh) rotated by the ray's angle.
            ux = ch * ray_cos_sin[0, k] - sh * ray_cos_sin[1, k]
            uy = sh * ray_cos_sin[0, k] + ch * ray_cos_sin[1, k]
            features[k, i] = ray_length(px, py, ux, uy, cx, cy, r2, WORLD_SIZE)
        features[5, i] = dist
        gx, gy = t[_GOAL_X, i] - px, t[_GOAL_Y, i] - py
        if dist == 0.0:  # at the goal the bearing is undefined: read it as straight ahead
            features[6, i], features[7, i] = 1.0, 0.0
        else:
            inv = 1.0 / dist
            features[6, i], features[7, i] = (gx * ch + gy * sh) * inv, (ch * gy - sh * gx) * inv
        features[8, i], features[9, i] = px, py


@kernel
def _reward_kernel(
    t, actions, auto, collision, d_prev, clearance, turn_rewards, terminates, max_steps, scale, r, f
):
    """The step's reward and flags, from the move's collision flags and the goal distance before it.

    Rows of r [5, N]: progress scale (d_prev - d_now) / diagonal (scale [N]: each sub-env's own), turn
    (REWARD_TURN unless straight), near (REWARD_NEAR when the clearance is under NEAR_DISTANCE), terminal
    (REWARD_GOAL on success, REWARD_COLLISION on a collision), and their sum. Rows of f [5, N]: success,
    collision, near, terminated, truncated. A sub-env that only autoreset this step (auto) gets zeros and
    False everywhere.
    """
    for i in range(t.shape[1]):
        live = not auto[i]
        success = t[_DIST, i] <= GOAL_RADIUS and not collision[i] and live
        hit = collision[i] and live
        near = clearance[i] < NEAR_DISTANCE and live
        progress = (d_prev[i] - t[_DIST, i]) * (scale[i] / DIAGONAL) * (1.0 if live else 0.0)
        turn = turn_rewards[actions[i]] if live else 0.0
        near_r = REWARD_NEAR if near else 0.0
        terminal = REWARD_GOAL * (1.0 if success else 0.0) + REWARD_COLLISION * (1.0 if hit else 0.0)
        r[0, i], r[1, i], r[2, i], r[3, i] = progress, turn, near_r, terminal
        r[4, i] = progress + turn + near_r + terminal
        f[0, i], f[1, i], f[2, i] = success, hit, near
        f[3, i] = success or (hit and terminates)
        f[4, i] = t[_STEPS, i] >= max_steps and live


@kernel
def _write_map(t, i, circles, start, goal, heading):
    """Sub-env i's column of the table for a new episode on a map: its circles padded with PAD_ROW to
    MAX_OBSTACLES, the start state, and the rows that follow from them."""
    for j in range(_M):
        x, y, r = (circles[j, 0], circles[j, 1], circles[j, 2]) if j < len(circles) else PAD_ROW
        t[j, i], t[_M + j, i], t[2 * _M + j, i] = x, y, r
        reach = r + ROBOT_RADIUS
        t[_R2 + j, i], t[_REACH2 + j, i] = r * r, reach * reach
    t[_X, i], t[_Y, i] = t[_START_X, i], t[_START_Y, i] = start[0], start[1]
    t[_GOAL_X, i], t[_GOAL_Y, i] = goal[0], goal[1]
    t[_HEADING, i], t[_STEPS, i], t[_COUNT, i] = heading, 0.0, len(circles)
    t[_COS, i], t[_SIN, i] = math.cos(heading), math.sin(heading)
    t[_DIST, i] = math.hypot(goal[0] - start[0], goal[1] - start[1])


@kernel
def _write_motion(t, i, motion):
    """Sub-env i's motion rows for a new episode, after _write_map: the circles at step 0 and their patrols
    (motion [n, 5], or no rows when every circle is still)."""
    for j in range(_M):
        t[_X0 + j, i], t[_Y0 + j, i] = t[j, i], t[_M + j, i]  # as _write_map wrote them (padded)
        for k, row in enumerate((_UX, _UY, _LEN, _SPEED, _PHASE)):
            t[row + j, i] = motion[j, k] if j < len(motion) else 0.0
