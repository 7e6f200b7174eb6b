"""The two scenarios of the paper: the ``fixed`` map (Fig. 5) and the ``random`` map generator (Fig. 8).

A random map is a pure function of its seed (``numpy.random.default_rng(map_seed)``), so evaluation maps can
be named by seed. Training draws seeds in [0, 2**31); held-out evaluation uses seeds >= 2**31.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from aqrr.geometry import WORLD_SIZE, path_exists

SCENARIOS = ("fixed", "random")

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


@dataclass(frozen=True, eq=False)
class Map:
    """One map. Arrays are read-only: maps are cached and shared."""

    obstacles: np.ndarray  # (n, 3) rows (x, y, r)
    start: np.ndarray  # (2,)
    goal: np.ndarray  # (2,)
    heading: float  # initial heading, radians, counter-clockwise from +x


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


def make_map(scenario: str, map_seed: int | None = None) -> Map:
    """The map of ``scenario``; ``fixed`` ignores ``map_seed``, ``random`` needs an integer seed >= 0."""
    if scenario == "fixed":
        return FIXED_MAP
    if scenario == "random":
        if map_seed is None:
            raise ValueError("scenario 'random' needs an integer map_seed")
        return _random_map(int(map_seed))
    raise ValueError(f"unknown scenario {scenario!r}; allowed: {', '.join(SCENARIOS)}")


# Map generation works on a handful of circles, where plain Python beats numpy's per-call overhead.


class _Uniforms:
    """The generator's uniform draws, served in blocks from one buffer: ``take(n)`` returns exactly what
    ``rng.random(n).tolist()`` would (a generator's doubles form one stream however they are split into
    calls), at the cost of one numpy call per map instead of one per block."""

    __slots__ = ("rng", "buf", "pos")

    def __init__(self, rng: np.random.Generator, first: int):
        self.rng, self.buf, self.pos = rng, rng.random(first).tolist(), 0

    def take(self, n: int) -> list[float]:
        pos, end = self.pos, self.pos + n
        if end > len(self.buf):
            self.buf = self.buf[pos:] + self.rng.random(max(n, 64)).tolist()
            pos, end = 0, n
        self.pos = end
        return self.buf[pos:end]


def _place_circles(u: _Uniforms, n: int, batch: int = 24) -> list[tuple[float, float, float]]:
    """Greedy sequential placement: each uniform candidate is kept when it keeps MIN_GAP to every circle
    kept before it; the range of its centre keeps MIN_GAP to the side walls. Candidates come in batches of
    ``batch`` (radius, x, y) triples; the rest of the batch is dropped once ``n`` circles are placed."""
    (r0, r1), (y0, y1) = RADIUS_RANGE, CENTRE_Y_RANGE
    dr, dy, hypot = r1 - r0, y1 - y0, math.hypot  # locals: this loop is most of a map's cost
    kept: list[tuple[float, float, float]] = []
    for _ in range(1000):
        draws = u.take(3 * batch)
        for j in range(0, 3 * batch, 3):
            r = r0 + dr * draws[j]
            margin = r + MIN_GAP
            x = margin + draws[j + 1] * (WORLD_SIZE - 2.0 * margin)
            y = y0 + dy * draws[j + 2]
            for a, b, c in kept:
                if hypot(x - a, y - b) < margin + c:
                    break
            else:
                kept.append((x, y, r))
                if len(kept) == n:
                    return kept
    raise RuntimeError("could not place the obstacles")  # pragma: no cover


def _place_point(u: _Uniforms, region, circles, batch: int = 8) -> tuple[float, float]:
    """First uniform draw in ``region`` that keeps POINT_CLEARANCE to every obstacle edge (in batches of
    ``batch`` (x, y) pairs, like ``_place_circles``)."""
    (x0, x1), (y0, y1) = region
    dx, dy, hypot = x1 - x0, y1 - y0, math.hypot
    for _ in range(1000):
        draws = u.take(2 * batch)
        for j in range(0, 2 * batch, 2):
            x = x0 + dx * draws[j]
            y = y0 + dy * draws[j + 1]
            for a, b, c in circles:
                if hypot(x - a, y - b) < c + POINT_CLEARANCE:
                    break
            else:
                return x, y
    raise RuntimeError("could not place a start or goal")  # pragma: no cover


@functools.lru_cache(maxsize=8192)
def _random_map(map_seed: int) -> Map:
    rng = np.random.Generator(np.random.PCG64(map_seed))  # = np.random.default_rng(map_seed)
    # One buffer covers the usual draws: count and heading, one batch of circles, one each for start and goal.
    u = _Uniforms(rng, 2 + 3 * 24 + 2 * 8 + 2 * 8)
    lo, hi = N_OBSTACLES
    while True:
        u_count, u_heading = u.take(2)
        circles = _place_circles(u, lo + int(u_count * (hi - lo + 1)))
        start = _place_point(u, START_REGION, circles)
        goal = _place_point(u, GOAL_REGION, circles)
        heading = math.pi * (2.0 * u_heading - 1.0)
        # Accept only maps where the robot can reach the goal (the oracle's existence answer).
        if path_exists(start, goal, circles, clearance=ROBOT_RADIUS):
            # One read-only array holds the circles, the start and the goal (views of it).
            k = 3 * len(circles)
            values = _frozen([v for circle in circles for v in circle] + [*start, *goal])
            return Map(values[:k].reshape(-1, 3), values[k : k + 2], values[k + 2 :], heading)


def padded_obstacles(obstacles: np.ndarray, rows: int = MAX_OBSTACLES) -> np.ndarray:
    """(n, 3) obstacles as a (rows, 3) array filled up with PAD_ROW."""
    out = np.tile(np.asarray(PAD_ROW, dtype=float), (rows, 1))
    out[: len(obstacles)] = obstacles
    return out
