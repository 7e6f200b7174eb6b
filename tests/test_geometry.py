"""Ray casting, swept collision, clearance and the shortest-path oracle."""

import heapq
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from aqrr.world import geometry as g
from aqrr.world.maps import FIXED_MAP, ROBOT_RADIUS
from aqrr.world.scenarios import make_map

SIZE = g.WORLD_SIZE


# --- ray casting -------------------------------------------------------------------------------------------


def test_ray_cast_hand_cases():
    obstacles = np.array([[[10.0, 5.0, 1.0], [-1000.0, -1000.0, 0.0]]])
    origins = np.array([[5.0, 5.0]])
    angles = np.array([[0.0, math.pi / 2, math.pi, -math.pi / 2]])
    d = g.ray_cast(origins, angles, obstacles)
    np.testing.assert_allclose(d, [[4.0, 20.0, 5.0, 5.0]])
    np.testing.assert_allclose(g.ray_cast(origins, angles, obstacles, max_range=4.5), [[4.0, 4.5, 4.5, 4.5]])
    # Inside a circle: 0. A circle behind the origin is not seen.
    assert g.ray_cast([[10.0, 5.0]], [[0.0]], obstacles)[0, 0] == 0.0
    assert g.ray_cast([[12.0, 5.0]], [[0.0]], obstacles)[0, 0] == pytest.approx(13.0)


def _blocked(p, obstacles):
    return (p < 0).any() or (p > SIZE).any() or (np.hypot(*(p - obstacles[:, :2]).T) < obstacles[:, 2]).any()


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_ray_never_reads_longer_than_the_free_run(seed):
    rng = np.random.default_rng(seed)
    obstacles = np.column_stack([rng.uniform(0, SIZE, (6, 2)), rng.uniform(0.2, 3.0, 6)])
    while True:
        origin = rng.uniform(0, SIZE, 2)
        if not _blocked(origin, obstacles):
            break
    angles = rng.uniform(-math.pi, math.pi, 8)
    d = g.ray_cast(origin[None], angles[None], obstacles[None])[0]
    for a, t in zip(angles, d, strict=True):
        u = np.array([math.cos(a), math.sin(a)])
        # Every point short of the reading is free ...
        for s in np.linspace(0.0, t, 60, endpoint=False):
            assert not _blocked(origin + s * u, obstacles)
        # ... and the reading is tight: just past it the ray is inside an obstacle or outside the square.
        assert _blocked(origin + (t + 1e-6) * u, obstacles)


# --- collision and clearance -------------------------------------------------------------------------------


def test_swept_collision_catches_a_graze_between_two_clear_end_points():
    thin = np.array([[[5.2, 12.8, 0.05]]])
    p0, p1 = np.array([[5.0, 12.5]]), np.array([[5.4, 12.5]])
    assert g.clearance(p0, thin, ROBOT_RADIUS)[0] > 0 and g.clearance(p1, thin, ROBOT_RADIUS)[0] > 0
    assert g.swept_collision(p0, p1, thin, ROBOT_RADIUS)[0]
    assert not g.swept_collision(p0, p0 + [0.0, -0.4], thin, ROBOT_RADIUS)[0]
    # Leaving the square counts; touching a wall exactly does not.
    assert g.swept_collision([[24.5, 5.0]], [[24.9, 5.0]], thin, ROBOT_RADIUS)[0]
    assert not g.swept_collision([[24.3, 5.0]], [[24.7, 5.0]], thin, ROBOT_RADIUS)[0]


@settings(max_examples=80, deadline=None)
@given(
    cx=st.floats(5, 20), cy=st.floats(5, 20), r=st.floats(0.01, 3.0),
    offset=st.floats(-0.999, 0.999), angle=st.floats(-math.pi, math.pi),
)  # fmt: skip
def test_no_tunnelling_through_any_circle(cx, cy, r, offset, angle):
    """A segment whose end points lie outside the inflated circle but whose line passes through it."""
    R = r + ROBOT_RADIUS
    u = np.array([math.cos(angle), math.sin(angle)])
    n = np.array([-u[1], u[0]])
    mid = np.array([cx, cy]) + offset * R * n
    half = R + 0.01
    p0, p1 = mid - half * u, mid + half * u
    obstacles = np.array([[[cx, cy, r]]])
    assert g.clearance(p0[None], obstacles, ROBOT_RADIUS)[0] > 0
    assert g.clearance(p1[None], obstacles, ROBOT_RADIUS)[0] > 0
    assert g.swept_collision(p0[None], p1[None], obstacles, ROBOT_RADIUS)[0]


def test_clearance_is_edge_to_edge():
    obstacles = np.array([[[10.0, 10.0, 1.0], [20.0, 20.0, 2.0]]])
    np.testing.assert_allclose(g.clearance([[10.0, 13.0]], obstacles, 0.3), [1.7])


# --- the oracle --------------------------------------------------------------------------------------------


def _polyline_length(w):
    return float(np.hypot(*np.diff(w, axis=0).T).sum())


def _assert_clears(w, obstacles, clearance, size=SIZE, tol=1e-9):
    obstacles = np.asarray(obstacles, dtype=float).reshape(-1, 3)
    if size is not None:
        assert (w >= clearance - tol).all() and (w <= size - clearance + tol).all()
    d = g.segment_circle_distance(w[:-1], w[1:], obstacles[:, :2])
    assert (d >= obstacles[:, 2] + clearance - tol).all()


def _detour(p, q, centre, R, side):
    """Length of the path p -> tangent -> arc -> tangent -> q around one circle, passing on ``side``
    (+1: left of the direction p -> q)."""

    def tangent_angle(a):
        v = a - centre
        d = math.hypot(*v)
        return math.atan2(v[1], v[0]), math.acos(R / d), math.sqrt(d * d - R * R)

    phi_p, al_p, t_p = tangent_angle(p)
    phi_q, al_q, t_q = tangent_angle(q)
    # Passing on the left of p->q means going clockwise around the circle from p's side.
    a_p, a_q = phi_p - side * al_p, phi_q + side * al_q
    arc = (side * (a_p - a_q)) % (2 * math.pi)
    return t_p + R * arc + t_q


def test_closed_form_single_circle():
    L, r, clearance = 10.0, 1.5, 0.5
    R = r + clearance
    length, w = g.shortest_path([-L, 0.0], [L, 0.0], [[0.0, 0.0, r]], clearance, size=None)
    alpha = math.acos(R / L)
    assert length == pytest.approx(2 * math.sqrt(L * L - R * R) + R * (math.pi - 2 * alpha), rel=1e-12)
    _assert_clears(w, [[0.0, 0.0, r]], clearance, size=None)
    assert _polyline_length(w) == pytest.approx(length, rel=2e-3)
    assert length <= _polyline_length(w)


def test_closed_form_off_centre_and_a_wall_that_forbids_the_short_side():
    start, goal, centre = np.array([5.0, 1.0]), np.array([20.0, 1.0]), np.array([12.5, 1.2])
    r, c = 1.0, ROBOT_RADIUS
    R = r + c
    below = _detour(start, goal, centre, R, side=-1)  # the short way: the centre is above the line
    above = _detour(start, goal, centre, R, side=+1)
    assert below < above
    free, _ = g.shortest_path(start, goal, [[*centre, r]], c, size=None)
    assert free == pytest.approx(below, rel=1e-12)
    # Between the circle and the bottom wall there is no room for the robot: it must go over the top.
    walled, w = g.shortest_path(start, goal, [[*centre, r]], c)
    assert walled == pytest.approx(above, rel=1e-12)
    _assert_clears(w, [[*centre, r]], c)


def test_straight_line_when_free_and_infinite_when_enclosed():
    length, w = g.shortest_path([2.0, 2.0], [5.0, 6.0], [[20.0, 20.0, 1.0]], 0.3)
    assert length == pytest.approx(5.0) and len(w) == 2
    angles = np.linspace(0, 2 * math.pi, 9)[:-1]
    ring = [(12.5 + 3 * math.cos(a), 12.5 + 3 * math.sin(a), 1.5) for a in angles]  # overlapping circles
    assert math.isinf(g.shortest_path([2.0, 2.0], [12.5, 12.5], ring, 0.3)[0])
    assert not g.path_exists([2.0, 2.0], [12.5, 12.5], ring, 0.3)
    assert math.isinf(g.shortest_path([20.0, 20.0], [2.0, 2.0], [[20.0, 20.0, 1.0]], 0.3)[0])  # start inside
    assert math.isinf(g.shortest_path([0.1, 2.0], [5.0, 2.0], [], 0.3)[0])  # start outside the shrunk square


def test_path_exists_agrees_with_the_oracle_on_crowded_maps():
    rng = np.random.default_rng(7)
    for _ in range(40):
        obstacles = np.column_stack([rng.uniform(3, 22, (7, 2)), rng.uniform(1.0, 3.5, 7)])
        start, goal = rng.uniform(0.5, 24.5, 2), rng.uniform(0.5, 24.5, 2)
        exact = math.isfinite(g.shortest_path(start, goal, obstacles, 0.3)[0])
        assert g.path_exists(start, goal, obstacles, 0.3) == exact


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 2**31 + 5])
def test_waypoints_clear_every_inflated_circle(seed):
    m = make_map("random", seed)
    for clearance in (ROBOT_RADIUS, 0.6):
        length, w = g.shortest_path(m.start, m.goal, m.obstacles, clearance)
        assert math.isfinite(length)
        np.testing.assert_allclose(w[0], m.start)
        np.testing.assert_allclose(w[-1], m.goal)
        _assert_clears(w, m.obstacles, clearance)
        assert length <= _polyline_length(w) <= length * 1.002


def test_fixed_map_waypoints_clear():
    length, w = g.shortest_path(FIXED_MAP.start, FIXED_MAP.goal, FIXED_MAP.obstacles, ROBOT_RADIUS)
    assert math.isfinite(length)  # a failed search returns no waypoints, which would clear trivially
    np.testing.assert_allclose(w[0], FIXED_MAP.start)
    np.testing.assert_allclose(w[-1], FIXED_MAP.goal)
    _assert_clears(w, FIXED_MAP.obstacles, ROBOT_RADIUS)


# --- agreement with a fine-grid A* -------------------------------------------------------------------------

# 16-connected moves: every (di, dj) with |di|, |dj| <= 2 that is not a multiple of a shorter move.
_MOVES = [(a, b) for a in range(-2, 3) for b in range(-2, 3) if (a, b) != (0, 0) and math.gcd(a, b) == 1]


def grid_astar(start, goal, obstacles, clearance, h=0.2, size=SIZE):
    """Shortest 16-connected path on an h-spaced lattice over [clearance, size - clearance]^2. Every move is
    checked exactly against the inflated circles, so the result is a feasible path (never shorter than the
    true optimum). Start and goal connect to lattice nodes within two cells by free straight segments."""
    obstacles = np.asarray(obstacles, dtype=float).reshape(-1, 3)
    c, R = obstacles[:, :2], obstacles[:, 2] + clearance
    coords = np.arange(clearance, size - clearance + 1e-9, h)
    n = len(coords)
    X, Y = np.meshgrid(coords, coords, indexing="ij")
    pts = np.column_stack([X.ravel(), Y.ravel()])

    def seg_free(P, Q):
        return (g.segment_circle_distance(P, Q, c) >= R).all(axis=1)

    node_free = (np.hypot(pts[:, None, 0] - c[:, 0], pts[:, None, 1] - c[:, 1]) >= R).all(axis=1)
    edge_free = {}
    for di, dj in _MOVES:
        ii, jj = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
        ti, tj = ii + di, jj + dj
        ok = (ti >= 0) & (ti < n) & (tj >= 0) & (tj < n)
        src = (ii * n + jj)[ok]
        dst = (ti * n + tj)[ok]
        good = node_free[src] & node_free[dst]
        good[good] = seg_free(pts[src[good]], pts[dst[good]])
        free = np.zeros(n * n, dtype=bool)
        free[src[good]] = True
        edge_free[(di, dj)] = free

    def attach(p):
        i0, j0 = np.round((np.asarray(p) - clearance) / h).astype(int)
        near = [(i, j) for i in range(i0 - 2, i0 + 3) for j in range(j0 - 2, j0 + 3)]
        idx = np.array([i * n + j for i, j in near if 0 <= i < n and 0 <= j < n])
        idx = idx[node_free[idx]]
        P = np.broadcast_to(np.asarray(p, dtype=float), (len(idx), 2))
        idx = idx[seg_free(P, pts[idx])]
        return {int(k): float(np.hypot(*(pts[k] - p))) for k in idx}

    from_start, to_goal = attach(start), attach(goal)
    goal = np.asarray(goal, dtype=float)
    heur = np.hypot(pts[:, 0] - goal[0], pts[:, 1] - goal[1])
    dist = dict(from_start)
    heap = [(d + heur[k], d, k) for k, d in from_start.items()]
    heapq.heapify(heap)
    best = math.inf
    steps = {m: h * math.hypot(*m) for m in _MOVES}
    done = set()
    while heap:
        f, d, k = heapq.heappop(heap)
        if f >= best:
            break
        if k in done:
            continue
        done.add(k)
        if k in to_goal:
            best = min(best, d + to_goal[k])
        i, j = divmod(k, n)
        for m in _MOVES:
            if edge_free[m][k]:
                t = (i + m[0]) * n + j + m[1]
                nd = d + steps[m]
                if nd < dist.get(t, math.inf):
                    dist[t] = nd
                    heapq.heappush(heap, (nd + heur[t], nd, t))
    return best


@pytest.mark.parametrize("seed", [11, 23, 28])  # maps whose straight line is blocked (detour about 4%)
def test_oracle_agrees_with_grid_astar(seed):
    m = make_map("random", seed)
    exact, _ = g.shortest_path(m.start, m.goal, m.obstacles, ROBOT_RADIUS)
    assert exact > 1.03 * np.hypot(*(m.goal - m.start))
    astar = grid_astar(m.start, m.goal, m.obstacles, ROBOT_RADIUS)
    assert exact <= astar + 1e-9  # A* returns a feasible path: never shorter than the optimum
    assert astar <= exact * 1.04  # 16-connected moves deviate from a straight line by < 2.7%


def test_oracle_agrees_with_grid_astar_on_the_fixed_map():
    exact, _ = g.shortest_path(FIXED_MAP.start, FIXED_MAP.goal, FIXED_MAP.obstacles, ROBOT_RADIUS)
    astar = grid_astar(FIXED_MAP.start, FIXED_MAP.goal, FIXED_MAP.obstacles, ROBOT_RADIUS)
    assert exact <= astar + 1e-9
    assert astar <= exact * 1.04
