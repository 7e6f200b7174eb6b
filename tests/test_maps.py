"""The fixed map and the random map generator."""

import math

import numpy as np
import pytest

from aqrr.world import geometry as g
from aqrr.world import maps as sc
from aqrr.world.maps import ROBOT_RADIUS
from aqrr.world.scenarios import SCENARIOS, make_map

SEEDS = list(range(150)) + [2**31, 2**31 + 1, 2**40 + 3]


def test_same_seed_same_map_and_a_pure_function_of_the_seed():
    a, b = make_map("random", 123), make_map("random", 123)
    assert a is b  # cached
    fresh = sc._random_map.__wrapped__(123)  # regenerated from scratch
    for m in (b, fresh):
        np.testing.assert_array_equal(a.obstacles, m.obstacles)
        np.testing.assert_array_equal(a.start, m.start)
        np.testing.assert_array_equal(a.goal, m.goal)
        assert a.heading == m.heading
    assert not np.array_equal(make_map("random", 124).obstacles, a.obstacles)


def test_a_map_does_not_depend_on_how_its_draws_are_split():
    """Drawing 3 uniforms at first (so the compiled placement runs out and is fed more many times) gives
    the same maps as the usual first block."""
    for seed in range(200):
        a, b = sc._random_map(seed), sc._draw_random_map(seed, first_draws=3)
        assert np.array_equal(a.obstacles, b.obstacles) and a.heading == b.heading
        assert np.array_equal(a.start, b.start) and np.array_equal(a.goal, b.goal)


def test_maps_are_read_only():
    m = make_map("random", 5)
    with pytest.raises(ValueError):
        m.obstacles[0, 0] = 1.0
    with pytest.raises(ValueError):
        sc.FIXED_MAP.start[0] = 1.0


@pytest.mark.parametrize("seed", SEEDS)
def test_random_map_rules(seed):
    m = make_map("random", seed)
    obs = m.obstacles
    lo, hi = sc.N_OBSTACLES
    assert lo <= len(obs) <= hi
    x, y, r = obs.T
    assert ((r >= sc.RADIUS_RANGE[0]) & (r <= sc.RADIUS_RANGE[1])).all()
    # Never overlapping, with gaps wide enough for the robot, between circles and to the walls.
    d = np.hypot(x[:, None] - x, y[:, None] - y) - r[:, None] - r
    np.fill_diagonal(d, np.inf)
    assert d.min() >= sc.MIN_GAP
    walls = np.minimum.reduce([x - r, g.WORLD_SIZE - x - r, y - r, g.WORLD_SIZE - y - r])
    assert walls.min() >= sc.MIN_GAP
    assert sc.MIN_GAP > 2 * ROBOT_RADIUS
    for p, ((x0, x1), (y0, y1)) in ((m.start, sc.START_REGION), (m.goal, sc.GOAL_REGION)):
        assert x0 <= p[0] <= x1 and y0 <= p[1] <= y1
        assert (np.hypot(*(p - obs[:, :2]).T) - r).min() >= sc.POINT_CLEARANCE
    assert -math.pi <= m.heading < math.pi


@pytest.mark.parametrize("seed", SEEDS[::5])
def test_every_accepted_map_has_a_path(seed):
    m = make_map("random", seed)
    length, w = g.shortest_path(m.start, m.goal, m.obstacles, ROBOT_RADIUS)
    assert math.isfinite(length) and len(w) >= 2


def test_random_headings_and_positions_vary():
    maps = [make_map("random", s) for s in range(60)]
    headings = np.array([m.heading for m in maps])
    assert headings.min() < -2 and headings.max() > 2
    counts = {len(m.obstacles) for m in maps}
    lo, hi = sc.N_OBSTACLES
    assert counts == set(range(lo, hi + 1))


def test_fixed_map():
    m = make_map("fixed", None)
    assert make_map("fixed", 99) is m  # ignores the seed
    np.testing.assert_array_equal(m.start, [2.0, 2.0])
    np.testing.assert_array_equal(m.goal, [23.0, 23.0])
    assert len(m.obstacles) == 5
    assert m.heading == pytest.approx(math.pi / 4)


def test_fixed_map_blocking_ratio():
    m = sc.FIXED_MAP
    straight = float(np.hypot(*(m.goal - m.start)))
    length, _ = g.shortest_path(m.start, m.goal, m.obstacles, ROBOT_RADIUS)
    assert length >= 1.03 * straight
    assert length == pytest.approx(1.0487 * straight, abs=1e-3 * straight)  # quoted in docs/environment.md
    # The straight line itself collides.
    pts = m.start + np.linspace(0, 1, 200)[:, None] * (m.goal - m.start)
    assert (g.clearance(pts, np.broadcast_to(m.obstacles, (200, 5, 3)), ROBOT_RADIUS) < 0).any()


def test_unknown_scenario_and_missing_seed():
    with pytest.raises(ValueError, match="choose one of: fixed, random"):
        make_map("maze", 0)
    with pytest.raises(ValueError, match="map_seed"):
        make_map("random", None)
    assert tuple(SCENARIOS)[:2] == ("fixed", "random")


def test_padded_obstacles():
    p = sc.padded_obstacles(sc.FIXED_MAP.obstacles)
    assert p.shape == (sc.MAX_OBSTACLES, 3)
    np.testing.assert_array_equal(p[:5], sc.FIXED_MAP.obstacles)
    assert (p[5:, 2] == 0).all() and (p[5:, :2] < -100).all()


def test_every_goal_disc_is_free_so_the_shortest_path_to_it_is_the_one_to_the_goal_less_its_radius():
    # The report's goal-disc ratio takes the shortest path to the goal disc as the one to the goal's centre
    # less GOAL_RADIUS. That holds when no point of the disc is within the robot's radius of an obstacle or a
    # wall (the straight last GOAL_RADIUS into the centre is then always free).
    from aqrr.world.env import GOAL_RADIUS

    for m in [make_map("fixed")] + [make_map("random", s) for s in SEEDS]:
        x, y, r = m.obstacles.T
        edge = (np.hypot(x - m.goal[0], y - m.goal[1]) - r).min()
        wall = min(m.goal.min(), g.WORLD_SIZE - m.goal.max())
        assert min(edge, wall) > GOAL_RADIUS + ROBOT_RADIUS


def test_blocked_maps_are_random_maps_whose_straight_line_is_blocked():
    from aqrr.world import maps

    seen = [make_map("blocked", s) for s in range(12)]
    for m in seen:
        assert maps.detour(m) >= maps.BLOCKED_MIN_DETOUR
        assert 5 <= len(m.obstacles) <= 7 and 19.0 <= m.start[1] <= 23.0 and 2.0 <= m.goal[1] <= 6.0
    again = make_map("blocked", 3)
    assert again is seen[3] or np.array_equal(again.obstacles, seen[3].obstacles)
    assert maps._blocked_map.__wrapped__(3).obstacles.tolist() == seen[3].obstacles.tolist()  # seed-pure
    # A random map that already meets the rule is its own blocked map (the first candidate is accepted).
    s = next(s for s in range(100) if maps.detour(make_map("random", s)) >= maps.BLOCKED_MIN_DETOUR)
    assert make_map("blocked", s).obstacles.tolist() == make_map("random", s).obstacles.tolist()
    with pytest.raises(ValueError, match="map_seed"):
        make_map("blocked", None)
