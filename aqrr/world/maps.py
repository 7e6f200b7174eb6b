"""The maps of the paper's two scenarios: the fixed map (Fig. 5) and the random map generator (Fig. 8).
Which scenarios the study runs, and how each uses these maps, is declared in aqrr.world.scenarios.

A random map is a pure function of its seed (``numpy.random.default_rng(map_seed)``), so evaluation maps can
be named by seed. Training draws seeds in [0, 2**31); held-out evaluation uses seeds >= 2**31.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from aqrr.errors import ConfigError
from aqrr.world.geometry import WORLD_SIZE, kernel, path_exists, shortest_path
from aqrr.world.motion import patrol_offset, segment_distance

ROBOT_RADIUS = 0.3
MAX_OBSTACLES = 7
# Padding row for fixed-size obstacle arrays: radius 0, far outside the square, so it never hits anything.
PAD_ROW = (-1000.0, -1000.0, 0.0)

# Fixed map (our choice of circles; the paper gives only a picture). Its exact shortest path for the robot
# (circles inflated by the robot radius) is 4.9% longer than the straight line; tests hold it to >= 3%.
FIXED_START = (2.0, 2.0)
FIXED_GOAL = (23.0, 23.0)
FIXED_OBSTACLES = (
    (6.0, 4.5, 2.0),
    (9.0, 9.5, 2.5),
    (18.5, 12.5, 1.5),
    (17.5, 19.5, 2.5),
    (22.5, 18.0, 1.5),
)

# Random-map rules (docs/environment.md says which come from the paper, the issue, or us).
N_OBSTACLES = (5, 7)  # inclusive (paper)
RADIUS_RANGE = (1.0, 2.5)  # m (issue #2)
MIN_GAP = 1.0  # m between obstacle edges, and from an obstacle to a wall (ours; the robot is 0.6 m wide)
CENTRE_Y_RANGE = (6.0, 19.0)  # obstacle centres lie between the start and goal regions (ours)
START_REGION = ((2.0, 23.0), (19.0, 23.0))  # (x range, y range): the upper region (y: issue #2, x: ours)
GOAL_REGION = ((2.0, 23.0), (2.0, 6.0))  # the lower region
POINT_CLEARANCE = 1.5  # m from start/goal to any obstacle edge (issue #2)
# The blocked scenario's maps: the straight line must be blocked enough that the shortest path is at least
# this much longer (the fixed map's is 1.049); issue #34 (sensitivity study).
BLOCKED_MIN_DETOUR = 1.03


@dataclass(frozen=True, eq=False)
class Map:
    """One map. Arrays are read-only: maps are cached and shared."""

    obstacles: np.ndarray  # (n, 3) rows (x, y, r)
    start: np.ndarray  # (2,)
    goal: np.ndarray  # (2,)
    heading: float  # initial heading, radians, counter-clockwise from +x
    motion: np.ndarray | None = None
    """(n, 5) rows (ux, uy, length, speed, phase), one per circle, speed 0 for a still one (see
    aqrr.world.motion.patrol_offset); None: all are still. ``obstacles`` are the circles at step 0."""

    def obstacles_at(self, t: float) -> np.ndarray:
        """The circles at time t (steps since the episode began)."""
        if self.motion is None:
            return self.obstacles
        out = np.array(self.obstacles, dtype=float)
        for j, (ux, uy, length, speed, phase) in enumerate(self.motion):
            d = patrol_offset(length, speed, phase, float(t))
            out[j, 0], out[j, 1] = out[j, 0] + d * ux, out[j, 1] + d * uy
        return out

    def patrols(self) -> dict[int, np.ndarray]:
        """Each patrolling circle's segment, by circle index: the ends of the line its centre runs along,
        a (2, 2) array (none on a still map)."""
        if self.motion is None:
            return {}
        ends = {j: _patrol_ends(self.obstacles, self.motion, j) for j in range(len(self.motion))}
        return {j: np.reshape(e, (2, 2)) for j, e in ends.items() if self.motion[j, 3] > 0.0}


def _frozen(a) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


FIXED_MAP = Map(
    obstacles=_frozen(FIXED_OBSTACLES),
    start=_frozen(FIXED_START),
    goal=_frozen(FIXED_GOAL),
    heading=math.atan2(FIXED_GOAL[1] - FIXED_START[1], FIXED_GOAL[0] - FIXED_START[0]),
)


def random_map(map_seed: int | None) -> Map:
    """The random map of ``map_seed``, an integer >= 0 (a pure function of it)."""
    if map_seed is None or int(map_seed) < 0:
        raise ValueError("a random map needs an integer map_seed >= 0")
    return _random_map(int(map_seed))


# Map generation: a compiled loop (aqrr.world.geometry.kernel) reads a map seed's uniform draws in order and
# proposes a candidate, which path_exists then accepts or rejects. Candidates come in batches: the rest of a
# batch is dropped once a circle set (or a point) is complete.
CIRCLE_BATCH = 24  # (radius, x, y) triples per batch
POINT_BATCH = 8  # (x, y) pairs per batch
_OUT = 3 * MAX_OBSTACLES + 5  # a candidate: n circle rows (x, y, r), start, goal, ..., heading last


@kernel
def _candidate(u, pos, out):
    """The next candidate map from the uniforms u[pos:] into out [_OUT]: its n circles as rows (x, y, r),
    then start and goal, and the heading in the last slot. Returns (n, the position after its draws),
    (-1, pos) when u runs out before the candidate is complete, or (-2, pos) when a placement fails 1000
    batches in a row.

    Circles: greedy sequential placement; each uniform candidate is kept when it keeps MIN_GAP to every
    circle kept before it, and its centre's range keeps MIN_GAP to the side walls. Start and goal: the first
    draw in their region that keeps POINT_CLEARANCE to every obstacle edge.
    """
    (r0, r1), (y0, y1), (lo, hi) = RADIUS_RANGE, CENTRE_Y_RANGE, N_OBSTACLES
    if pos + 2 > len(u):
        return -1, pos
    u_count, u_heading = u[pos], u[pos + 1]
    at = pos + 2
    n = lo + int(u_count * (hi - lo + 1))
    kept = 0
    for _ in range(1000):
        if at + 3 * CIRCLE_BATCH > len(u):
            return -1, pos
        for j in range(at, at + 3 * CIRCLE_BATCH, 3):
            r = r0 + (r1 - r0) * u[j]
            margin = r + MIN_GAP
            x = margin + u[j + 1] * (WORLD_SIZE - 2.0 * margin)
            y = y0 + (y1 - y0) * u[j + 2]
            free = True
            for q in range(kept):
                if math.hypot(x - out[3 * q], y - out[3 * q + 1]) < margin + out[3 * q + 2]:
                    free = False
                    break
            if free:
                out[3 * kept], out[3 * kept + 1], out[3 * kept + 2] = x, y, r
                kept += 1
                if kept == n:
                    break
        at += 3 * CIRCLE_BATCH
        if kept == n:
            break
    if kept < n:
        return -2, pos
    for slot, ((x0, x1), (py0, py1)) in enumerate((START_REGION, GOAL_REGION)):
        placed = False
        for _ in range(1000):
            if at + 2 * POINT_BATCH > len(u):
                return -1, pos
            for j in range(at, at + 2 * POINT_BATCH, 2):
                x = x0 + (x1 - x0) * u[j]
                y = py0 + (py1 - py0) * u[j + 1]
                placed = True
                for q in range(n):
                    if math.hypot(x - out[3 * q], y - out[3 * q + 1]) < out[3 * q + 2] + POINT_CLEARANCE:
                        placed = False
                        break
                if placed:
                    out[3 * n + 2 * slot], out[3 * n + 2 * slot + 1] = x, y
                    break
            at += 2 * POINT_BATCH
            if placed:
                break
        if not placed:
            return -2, pos
    out[_OUT - 1] = math.pi * (2.0 * u_heading - 1.0)
    return n, at


# 16384: more than a 100-seed x 100-episode training draws, so the next training in the same process (a
# sweep's worker runs cell after cell, all on the same seeds' maps) finds every map already drawn.
@functools.lru_cache(maxsize=16384)
def _random_map(map_seed: int) -> Map:
    # The usual draws: count and heading, one batch of circles, one each for start and goal.
    return _draw_random_map(map_seed, first_draws=2 + 3 * CIRCLE_BATCH + 4 * POINT_BATCH)


@functools.lru_cache(maxsize=16384)
def _blocked_map(map_seed: int) -> Map:
    return _draw_random_map(map_seed, 2 + 3 * CIRCLE_BATCH + 4 * POINT_BATCH, min_detour=BLOCKED_MIN_DETOUR)


def blocked_map(map_seed: int | None) -> Map:
    """The blocked map of ``map_seed``: the random-map rules, and the robot's shortest path at least
    BLOCKED_MIN_DETOUR times the straight line (candidates of the seed's stream are drawn until one is)."""
    if map_seed is None or int(map_seed) < 0:
        raise ValueError("a blocked map needs an integer map_seed >= 0")
    return _blocked_map(int(map_seed))


def detour(m: Map) -> float:
    """The robot's exact shortest path on `m` over the straight line from start to goal (1: unblocked)."""
    return shortest_path(m.start, m.goal, m.obstacles, ROBOT_RADIUS)[0] / float(np.hypot(*(m.goal - m.start)))


def _draw_random_map(
    map_seed: int, first_draws: int, min_detour: float | None = None, motion: Motion | None = None
) -> Map:
    """The random map of ``map_seed``, drawing ``first_draws`` uniforms first and more as needed: the map is
    the same for any ``first_draws`` (a generator's doubles form one stream however the calls split it).
    With ``min_detour``, a candidate is also rejected unless its detour is at least that. With ``motion``,
    an accepted candidate's motion is drawn next from the same stream (MOTION_DRAWS uniforms), and the
    candidate is rejected unless it fits (motion_fits)."""
    rng = np.random.Generator(np.random.PCG64(map_seed))  # = np.random.default_rng(map_seed)
    u = rng.random(first_draws)
    out, pos = np.empty(_OUT), 0
    while True:
        n, after = _candidate(u, pos, out)
        if n == -1:  # more draws, continuing the same stream, and the same candidate again
            u = np.concatenate([u, rng.random(256)])
            continue
        if n == -2:  # pragma: no cover
            raise RuntimeError(f"random map {map_seed}: a placement failed 1000 batches in a row")
        pos = after
        k = 3 * n
        # One read-only array holds the circles, the start and the goal (views of it).
        values = out[: k + 4].copy()
        values.setflags(write=False)
        circles, start, goal = values[:k].reshape(n, 3), values[k : k + 2], values[k + 2 :]
        # Accept only maps where the robot can reach the goal (the oracle's existence answer).
        if path_exists(start, goal, circles, clearance=ROBOT_RADIUS):
            m = Map(circles, start, goal, float(out[_OUT - 1]))
            if motion is not None:
                while pos + MOTION_DRAWS > len(u):
                    u = np.concatenate([u, rng.random(256)])
                rows = np.empty((n, 5))
                fits = _motion_candidate(u[pos : pos + MOTION_DRAWS], circles, start, goal, motion.share,
                                         motion.speed, motion.length, rows)  # fmt: skip
                pos += MOTION_DRAWS
                if not fits:
                    continue
                rows.setflags(write=False)
                m = Map(circles, start, goal, m.heading, rows)
            if min_detour is None or detour(m) >= min_detour:
                return m


# --- moving circles (docs/environment.md, "Moving obstacles") ---------------------------------------------

MOTION_MODELS = ("patrol",)
MOTION_TRIES = 8  # draws of a moving circle's patrol before its map is redrawn
MOTION_DRAWS = MAX_OBSTACLES + 4 * MOTION_TRIES * MAX_OBSTACLES  # uniforms a candidate motion reads


@dataclass(frozen=True)
class Motion:
    """How a moving scenario's circles move: its switches."""

    model: str = "patrol"
    """'patrol': back and forth along a straight segment at a constant speed (the only model so far)."""
    share: float = 0.5
    """Of a map's circles, the share that moves: round(share x n), at least one (circles are tried in a
    random order; one whose patrol does not fit stays still)."""
    speed: tuple[float, float] = (0.05, 0.3)
    """m per step, uniform in this range (the robot moves STEP_LENGTH = 0.4)."""
    length: tuple[float, float] = (2.0, 5.0)
    """The patrol segment, m, uniform in this range; its direction is uniform, and where on its cycle the
    circle starts (the phase) too."""

    def __post_init__(self):
        if self.model not in MOTION_MODELS:
            raise ConfigError(f"unknown motion {self.model!r}; choose one of: {', '.join(MOTION_MODELS)}")
        if not 0.0 < self.share <= 1.0:
            raise ConfigError(f"motion share must lie in (0, 1], got {self.share}")
        if not 0.0 < self.speed[0] <= self.speed[1]:
            raise ConfigError(f"motion speed must be a range 0 < lo <= hi, got {self.speed}")
        if not self.speed[1] <= self.length[0] <= self.length[1]:  # at most one reversal per step
            raise ConfigError(f"motion length must be a range from at least the top speed, got {self.length}")


MOVING_RANDOM_MOTION = Motion()

# The fixed map with three of its five circles patrolling (our choice): circle 0 swings away from the straight
# line near the start and back, circle 2 patrols across the straight line into the gap between circles 1 and
# 3, circle 4 patrols along the right wall. Each keeps the random maps' gaps (tests check it).
_S = 1.0 / math.sqrt(1.25)
MOVING_FIXED_MOTION = (
    (_S, -0.5 * _S, 3.0, 0.1, 0.0),
    (0.0, 0.0, 0.0, 0.0, 0.0),
    (-1.0, 0.0, 5.0, 0.2, 0.0),
    (0.0, 0.0, 0.0, 0.0, 0.0),
    (0.0, -1.0, 4.0, 0.05, 0.0),
)
MOVING_FIXED_MOTION_RULES = Motion(share=0.6, speed=(0.05, 0.2), length=(3.0, 5.0))  # what the rows above are
MOVING_FIXED_MAP = Map(FIXED_MAP.obstacles, FIXED_MAP.start, FIXED_MAP.goal, FIXED_MAP.heading,
                       _frozen(MOVING_FIXED_MOTION))  # fmt: skip


@kernel
def _patrol_ends(circles, motion, j):
    """The ends (ax, ay, bx, by) of circle j's patrol segment (both its centre when it is still)."""
    x, y = circles[j, 0], circles[j, 1]
    ux, uy, length, speed, phase = motion[j, 0], motion[j, 1], motion[j, 2], motion[j, 3], motion[j, 4]
    if speed == 0.0:
        return x, y, x, y
    back = length - abs(length - phase)  # how far from the segment's first end the circle starts
    ax, ay = x - back * ux, y - back * uy
    return ax, ay, ax + length * ux, ay + length * uy


@kernel
def _patrol_fits(circles, motion, start, goal, j):
    """Whether the area circle j sweeps (its patrol segment inflated by its radius) keeps MIN_GAP to the
    walls and to the area every other circle sweeps, and POINT_CLEARANCE to the start and the goal."""
    r = circles[j, 2]
    ax, ay, bx, by = _patrol_ends(circles, motion, j)
    if motion[j, 3] > 0.0:
        for e in (ax, ay, bx, by):
            if e < r + MIN_GAP or e > WORLD_SIZE - r - MIN_GAP:
                return False
        for px, py in ((start[0], start[1]), (goal[0], goal[1])):
            if segment_distance(ax, ay, bx, by, px, py, px, py) < r + POINT_CLEARANCE:
                return False
    for k in range(len(circles)):
        if k != j and (motion[j, 3] > 0.0 or motion[k, 3] > 0.0):
            cx, cy, dx, dy = _patrol_ends(circles, motion, k)
            if segment_distance(ax, ay, bx, by, cx, cy, dx, dy) < r + circles[k, 2] + MIN_GAP:
                return False
    return True


@kernel
def motion_fits(circles, motion, start, goal):
    """Whether every circle's patrol fits (_patrol_fits). Then at every time the circles are disjoint and
    inside the square, with the start and the goal free, so a path exists at every time (see path_exists)."""
    for j in range(len(circles)):
        if not _patrol_fits(circles, motion, start, goal, j):
            return False
    return True


@kernel
def _motion_candidate(u, circles, start, goal, share, speed, length, out):
    """A motion for the circles from the uniforms u [MOTION_DRAWS] into out [n, 5], or False when fewer
    than round(share x n) circles (at least one) find a patrol that fits (the map is then redrawn).

    Circles are tried in the order of u[j] (a random order), until that many move. Circle j draws
    (direction, length, speed, phase) from u[MAX_OBSTACLES + 4 (MOTION_TRIES j + k):][:4], tries k = 0, 1,
    ..., until its patrol fits beside the others as they are then (the patrols placed before it, the other
    circles still, each of which is checked against it in its turn); after MOTION_TRIES it stays still."""
    n = len(circles)
    moving = max(1, int(share * n + 0.5))
    order = np.argsort(u[:n])
    out[:, :] = 0.0
    placed = 0
    for j in order:
        for k in range(MOTION_TRIES):
            at = MAX_OBSTACLES + 4 * (MOTION_TRIES * j + k)
            angle = 2.0 * math.pi * u[at]
            seg = length[0] + (length[1] - length[0]) * u[at + 1]
            out[j, 0], out[j, 1], out[j, 2] = math.cos(angle), math.sin(angle), seg
            out[j, 3], out[j, 4] = speed[0] + (speed[1] - speed[0]) * u[at + 2], 2.0 * seg * u[at + 3]
            if _patrol_fits(circles, out, start, goal, j):
                placed += 1
                break
            out[j, :] = 0.0
        if placed == moving:
            return True
    return False


def moving_random_map(map_seed: int | None, motion: Motion = MOVING_RANDOM_MOTION) -> Map:
    """The moving random map of ``map_seed``: a random map under the random rules whose circles move as
    ``motion`` says. A patrol that would sweep over the start or the goal, or come within MIN_GAP of another
    circle's or a wall, is drawn again (MOTION_TRIES times, then another circle is tried); a map where too
    few circles find one is redrawn. A pure function of the seed."""
    if map_seed is None or int(map_seed) < 0:
        raise ValueError("a moving random map needs an integer map_seed >= 0")
    return _moving_random_map(int(map_seed), motion)


@functools.lru_cache(maxsize=16384)
def _moving_random_map(map_seed: int, motion: Motion) -> Map:
    first = 2 * (2 + 3 * CIRCLE_BATCH + 4 * POINT_BATCH + MOTION_DRAWS)  # room for a redraw
    return _draw_random_map(map_seed, first, motion=motion)


def padded_obstacles(obstacles: np.ndarray, rows: int = MAX_OBSTACLES) -> np.ndarray:
    """(n, 3) obstacles as a (rows, 3) array filled up with PAD_ROW."""
    out = np.tile(np.asarray(PAD_ROW, dtype=float), (rows, 1))
    out[: len(obstacles)] = obstacles
    return out
