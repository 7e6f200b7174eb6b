"""Drawing maps and paths onto a matplotlib axis, and the env's ``rgb_array`` frames.

Only the object-oriented matplotlib API is used (Figure + Agg canvas), so importing this module never
changes the global backend.
"""

from __future__ import annotations

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Rectangle

from aqrr.world.geometry import WORLD_SIZE

OBSTACLE_COLOR = "#7a7a7a"
START_COLOR = "#f2c200"  # yellow start, red goal, as in the paper's figures
GOAL_COLOR = "#d62728"


def draw_map(
    ax,
    map_or_obstacles,
    start=None,
    goal=None,
    *,
    size: float = WORLD_SIZE,
    goal_radius: float | None = 0.6,
    obstacle_color: str = OBSTACLE_COLOR,
    marker_size: float = 0.5,
):
    """Draw the square, the obstacles and start/goal markers.

    ``map_or_obstacles`` is an ``aqrr.world.maps.Map`` (its start and goal are used unless given) or an
    (n, 3) array of circles; rows with radius <= 0 (padding) are skipped. ``goal_radius`` draws the goal
    region as a dashed circle (None: none).
    """
    if hasattr(map_or_obstacles, "obstacles"):
        start = map_or_obstacles.start if start is None else start
        goal = map_or_obstacles.goal if goal is None else goal
        obstacles = map_or_obstacles.obstacles
    else:
        obstacles = map_or_obstacles
    obstacles = np.asarray(obstacles, dtype=float).reshape(-1, 3)
    ax.add_patch(Rectangle((0.0, 0.0), size, size, fill=False, edgecolor="black", linewidth=1.0))
    for x, y, r in obstacles[obstacles[:, 2] > 0]:
        ax.add_patch(Circle((x, y), r, facecolor=obstacle_color, edgecolor="black", linewidth=0.8))
    if start is not None:
        ax.add_patch(Circle(tuple(start), marker_size, facecolor=START_COLOR, edgecolor="black", zorder=3))
    if goal is not None:
        ax.add_patch(Circle(tuple(goal), marker_size, facecolor=GOAL_COLOR, edgecolor="black", zorder=3))
        if goal_radius:
            ax.add_patch(Circle(tuple(goal), goal_radius, fill=False, linestyle="--", edgecolor=GOAL_COLOR))
    ax.set_xlim(0, size)
    ax.set_ylim(0, size)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    return ax


def draw_paths(ax, paths, labels=None, colors=None, **line_kwargs):
    """Draw each path (a [K, 2] array of positions) as a line; add a legend when labels are given."""
    paths = list(paths)
    labels = [None] * len(paths) if labels is None else list(labels)
    colors = [None] * len(paths) if colors is None else list(colors)
    kwargs = {"linewidth": 1.6} | line_kwargs
    for path, label, color in zip(paths, labels, colors, strict=True):
        path = np.asarray(path, dtype=float).reshape(-1, 2)
        ax.plot(path[:, 0], path[:, 1], label=label, color=color, **kwargs)
    if any(label is not None for label in labels):
        ax.legend(loc="best", fontsize="small")
    return ax


def draw_robot(ax, position, heading, radius, color="#1f77b4"):
    """The robot disc with a heading tick."""
    x, y = position
    ax.add_patch(Circle((x, y), radius, facecolor=color, edgecolor="black", zorder=4))
    tip = (x + 2 * radius * np.cos(heading), y + 2 * radius * np.sin(heading))
    ax.plot([x, tip[0]], [y, tip[1]], color="black", zorder=5)
    return ax


def render_rgb(obstacles, start, goal, position, heading, trail=None, radius=0.3, pixels=400) -> np.ndarray:
    """One frame as a [pixels, pixels, 3] uint8 array, drawn off-screen on an Agg canvas."""
    fig = Figure(figsize=(4, 4), dpi=pixels / 4)
    FigureCanvasAgg(fig)
    ax = fig.add_axes((0.0, 0.0, 1.0, 1.0))
    draw_map(ax, obstacles, start, goal)
    if trail is not None and len(trail) > 1:
        draw_paths(ax, [trail], colors=["#1f77b4"], linewidth=1.0)
    draw_robot(ax, position, heading, radius)
    ax.set_axis_off()
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
