"""A time-aware path for maps with moving circles: the fewest steps to the goal, knowing how every circle
moves. The static oracle (aqrr.world.geometry.shortest_path on the circles at step 0) ignores time; on a
moving map its path may run into a circle that arrives, and the robot must wait or detour.

The search is approximate (docs/environment.md, "Moving obstacles"): a breadth-first search over
(x, y, t) in which every step the robot either moves STEP_LENGTH along one of ``directions`` headings or
waits. A real robot cannot wait, nor turn more than 30 degrees a step; it can circle on the spot, which the
wait stands in for. States are merged per ``cell`` x ``cell`` square and step (the first to arrive in a
square keeps its exact position), so the answer can be a little longer than the true optimum of this
relaxation. Every move is tested exactly (aqrr.world.motion.moving_hit, as the env does), so the path is
collision-free. Its length is counted as STEP_LENGTH per step, waits included: the distance a robot that
always moves travels in that time.
"""

from __future__ import annotations

import math

import numpy as np

from aqrr.world.dynamics import GOAL_RADIUS, STEP_LENGTH
from aqrr.world.geometry import WORLD_SIZE, kernel
from aqrr.world.maps import ROBOT_RADIUS, Map
from aqrr.world.motion import moving_hit, patrol_offset


@kernel
def _expand(xs, ys, t, circles, motion, clearance, dx, dy, cell, cells, seen, out_x, out_y, out_parent):
    """Every legal successor at step t + 1 of the states (xs, ys) at step t, one per cell not seen at t + 1
    (seen [cells^2] holds the last step a cell was reached at). Returns how many were written."""
    n, lo, hi = len(circles), clearance, WORLD_SIZE - clearance
    cx, cy, reach2 = np.empty(n), np.empty(n), np.empty(n)
    for j in range(n):
        d = patrol_offset(motion[j, 2], motion[j, 3], motion[j, 4], t)
        cx[j], cy[j] = circles[j, 0] + d * motion[j, 0], circles[j, 1] + d * motion[j, 1]
        reach2[j] = (circles[j, 2] + clearance) ** 2
    count = 0
    for s in range(len(xs)):
        px, py = xs[s], ys[s]
        near = np.zeros(n, dtype=np.bool_)  # only circles within a step's reach of p can be hit
        for j in range(n):
            reach = circles[j, 2] + clearance + STEP_LENGTH + motion[j, 3] + 1e-6
            near[j] = (px - cx[j]) ** 2 + (py - cy[j]) ** 2 < reach * reach
        for k in range(len(dx)):
            ex, ey = px + dx[k], py + dy[k]
            if not (lo <= ex <= hi and lo <= ey <= hi):
                continue
            c = int(ex / cell) * cells + int(ey / cell)
            if seen[c] == t + 1:
                continue
            hit = False
            for j in range(n):
                if near[j] and moving_hit(
                    px, py, dx[k], dy[k], cx[j], cy[j], motion[j, 0], motion[j, 1],
                    motion[j, 2], motion[j, 3], motion[j, 4], t, reach2[j],
                ):  # fmt: skip
                    hit = True
                    break
            if not hit:
                seen[c] = t + 1
                out_x[count], out_y[count], out_parent[count] = ex, ey, s
                count += 1
    return count


def time_aware_path(
    m: Map,
    *,
    clearance: float = ROBOT_RADIUS,
    goal_radius: float = GOAL_RADIUS,
    cell: float = 0.1,
    directions: int = 72,
    max_steps: int = 1000,
) -> tuple[int, np.ndarray]:
    """The fewest steps from ``m.start`` to within ``goal_radius`` of ``m.goal`` among ``m``'s circles as
    they move (``m.motion``), with the robot's centre kept ``clearance`` from every circle and inside the
    square shrunk by it. Returns ``(steps, positions [steps + 1, 2])``, a wait repeating a position;
    ``(-1, empty)`` when no path arrives within ``max_steps``. Its length is ``STEP_LENGTH * steps``."""
    circles = np.ascontiguousarray(np.asarray(m.obstacles, dtype=float).reshape(-1, 3))
    motion = np.zeros((len(circles), 5)) if m.motion is None else np.asarray(m.motion, dtype=float)
    angles = 2.0 * math.pi * np.arange(directions) / directions
    dx = np.concatenate([[0.0], STEP_LENGTH * np.cos(angles)])  # the wait first
    dy = np.concatenate([[0.0], STEP_LENGTH * np.sin(angles)])
    cells = math.ceil(WORLD_SIZE / cell) + 1
    seen = np.full(cells * cells, -1, dtype=np.int64)
    start, goal = np.asarray(m.start, dtype=float), np.asarray(m.goal, dtype=float)
    gap = np.hypot(*(start - circles[:, :2]).T) - circles[:, 2]
    if (gap < clearance).any() or not (clearance <= start.min() and start.max() <= WORLD_SIZE - clearance):
        return -1, np.zeros((0, 2))
    layers = [(np.array([start[0]]), np.array([start[1]]), np.array([-1]))]
    for t in range(max_steps):
        xs, ys, _ = layers[-1]
        room = len(xs) * len(dx)
        out = np.empty(room), np.empty(room), np.empty(room, dtype=np.int64)  # x, y, parent
        k = _expand(xs, ys, float(t), circles, motion, clearance, dx, dy, cell, cells, seen, *out)
        if k == 0:
            break
        layers.append(tuple(a[:k] for a in out))
        arrived = np.flatnonzero(np.hypot(out[0][:k] - goal[0], out[1][:k] - goal[1]) <= goal_radius)
        if len(arrived):
            return t + 1, _trace(layers, int(arrived[0]))
    return -1, np.zeros((0, 2))


def _trace(layers, s) -> np.ndarray:
    """The positions from the start to state s of the last layer, following the parents back."""
    out = []
    for xs, ys, parent in reversed(layers):
        out.append((xs[s], ys[s]))
        s = parent[s]
    return np.array(out[::-1])
