"""Geometry of the world: ray casting, swept-disc collision, clearance and the exact shortest path.

The world is the square [0, size]^2 with circular obstacles given as rows (x, y, r). Batched functions take
obstacles as an [N, M, 3] array (one padded row set per environment); a padding row has radius 0 and a
centre far outside the square (see ``aqrr.world.maps.PAD_ROW``), so it never hits anything and needs no mask.

``shortest_path`` is the oracle every planned path is measured against: the exact Euclidean shortest path
from start to goal among circles inflated by ``clearance``, inside the square shrunk by ``clearance``
(the robot centre must stay within [clearance, size - clearance]^2). It builds the tangent graph
(point-circle and circle-circle tangent segments plus the arcs between consecutive tangent points on each
circle) and runs Dijkstra on it.

Why the walls need no graph nodes of their own: the square is convex, so a taut string inside it never bends
around a wall; walls only forbid. We drop every segment with an end point outside the shrunk square (a
segment between two points of a convex set stays inside it) and every arc that leaves it. Likewise a corner
where two inflated circles, or a circle and a wall, meet is never reflex seen from free space, so the
shortest path never touches it. Hence the tangent graph with forbidden pieces removed still contains the
optimum, and every path in it is feasible: Dijkstra's answer is exact.
"""

from __future__ import annotations

import heapq
import math

import numpy as np
from numba import njit

WORLD_SIZE = 25.0
TWO_PI = 2.0 * math.pi


# Compiled kernels (numba). At N = 100 a numpy call costs more than its arithmetic, so the env's step is
# written as loops over sub-envs, obstacles and rays around these scalar functions. error_model="numpy" keeps
# IEEE semantics (x / 0 = inf, not an exception). Their arithmetic is the operation order of the numpy code
# they replaced, so results are bit-identical to it (docs/environment.md); no fastmath, so nothing is fused
# or reordered. cache=True stores the machine code next to the sources.
kernel = njit(cache=True, error_model="numpy")


@kernel
def _circle_distance(fx, fy, cc, ux, uy):
    """Distance along the unit ray u to a circle, from an origin at f = origin - centre outside it
    (cc = |f|^2 - r^2 >= 0): NaN when the ray misses it or it lies behind."""
    # The near root -b - sqrt(b^2 - cc) lies ahead of an outside origin exactly when b < 0. Clamping b to 0
    # turns every other case into a negative discriminant: no hit.
    b = np.minimum(fx * ux + fy * uy, 0.0)
    disc = b * b - cc
    return -(b + math.sqrt(disc)) if disc >= 0.0 else math.nan


@kernel
def _wall_distance(px, py, ux, uy, size):
    """Distance along the unit ray u from p inside the square [0, size]^2 to its walls."""
    tx = ((size - px) if ux > 0.0 else px) / abs(ux)  # to the wall ahead, per axis (inf when parallel)
    ty = ((size - py) if uy > 0.0 else py) / abs(uy)
    return np.maximum(np.minimum(tx, ty), 0.0)


@kernel
def ray_length(px, py, ux, uy, cx, cy, r2, size):
    """Distance along the unit ray u from p to the first of the circles (centres cx, cy, squared radii r2,
    all [M]) or to the square's walls; 0 from inside a circle."""
    t = math.nan
    for j in range(len(cx)):
        fx, fy = px - cx[j], py - cy[j]
        cc = (fx * fx + fy * fy) - r2[j]
        if cc < 0.0:
            return 0.0
        t = np.fmin(t, _circle_distance(fx, fy, cc, ux, uy))
    return np.fmin(t, _wall_distance(px, py, ux, uy, size))  # fmin: a NaN (no circle hit) gives way


@kernel
def swept_hit(px, py, vx, vy, cx, cy, reach2):
    """Does the move p -> p + v pass closer than sqrt(reach2) to the centre c? reach2 = (r + robot radius)^2.
    The closest point of the whole segment counts, so a move can never tunnel through an obstacle."""
    wx, wy = cx - px, cy - py
    s = (wx * vx + wy * vy) / (vx * vx + vy * vy)
    s = np.minimum(np.maximum(s, 0.0), 1.0)  # a zero-length move (NaN) hits nothing
    wx -= s * vx
    wy -= s * vy
    return wx * wx + wy * wy < reach2


@kernel
def _ray_cast(p, angles, obstacles, size):
    n, k_rays = angles.shape
    out = np.empty((n, k_rays))
    for i in range(n):
        r2 = obstacles[i, :, 2] ** 2
        for k in range(k_rays):
            ux, uy = math.cos(angles[i, k]), math.sin(angles[i, k])
            out[i, k] = ray_length(p[i, 0], p[i, 1], ux, uy, obstacles[i, :, 0], obstacles[i, :, 1], r2, size)
    return out


def ray_cast(origins, angles, obstacles, size=WORLD_SIZE, max_range=np.inf):
    """Ray lengths [N, K] from origins [N, 2] at absolute angles [N, K] (radians) to the first circle of
    obstacles [N, M, 3] or wall, capped at ``max_range``. An origin inside a circle reads 0."""
    p = np.ascontiguousarray(origins, dtype=float).reshape(-1, 2)
    angles = np.ascontiguousarray(angles, dtype=float).reshape(len(p), -1)
    obstacles = np.ascontiguousarray(obstacles, dtype=float).reshape(len(p), -1, 3)
    return np.minimum(_ray_cast(p, angles, obstacles, float(size)), max_range)


def segment_circle_distance(p0, p1, centres):
    """Distance from each segment p0[i]->p1[i] ([S, 2]) to each centre ([S, M, 2] or [M, 2]): [S, M]."""
    p0 = np.asarray(p0, dtype=float)
    v = np.asarray(p1, dtype=float) - p0
    w = np.asarray(centres, dtype=float) - p0[:, None, :]
    vv = np.einsum("si,si->s", v, v)
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.einsum("smi,si->sm", w, v) / vv[:, None]
    s = np.clip(np.nan_to_num(s, nan=0.0), 0.0, 1.0)  # a zero-length segment is its start point
    d = w - s[:, :, None] * v[:, None, :]
    return np.sqrt(np.einsum("smi,smi->sm", d, d))


@kernel
def _swept_collision(p0, p1, obstacles, radius, size):
    out = np.empty(len(p0), dtype=np.bool_)
    for i in range(len(p0)):
        hit = False
        for e in (p0[i, 0], p0[i, 1], p1[i, 0], p1[i, 1]):
            hit |= e < radius or e > size - radius
        vx, vy = p1[i, 0] - p0[i, 0], p1[i, 1] - p0[i, 1]
        for j in range(obstacles.shape[1]):
            reach2 = (obstacles[i, j, 2] + radius) ** 2
            hit |= swept_hit(p0[i, 0], p0[i, 1], vx, vy, obstacles[i, j, 0], obstacles[i, j, 1], reach2)
        out[i] = hit
    return out


def swept_collision(p0, p1, obstacles, radius, size=WORLD_SIZE):
    """Does a disc of ``radius`` moving straight from p0 to p1 ([N, 2]) overlap a circle of obstacles
    [N, M, 3] or leave the square? Touching exactly is not a collision. The square is convex, so its test
    needs only the two end points."""
    p0 = np.ascontiguousarray(p0, dtype=float).reshape(-1, 2)
    p1 = np.ascontiguousarray(p1, dtype=float).reshape(-1, 2)
    obstacles = np.broadcast_to(np.asarray(obstacles, dtype=float), (len(p0), *np.shape(obstacles)[-2:]))
    obstacles = np.ascontiguousarray(obstacles)
    return _swept_collision(p0, p1, obstacles, float(radius), float(size))


def clearance(points, obstacles, radius):
    """Edge-to-edge gap between a disc of ``radius`` at points [N, 2] and the nearest circle: [N].

    Walls do not count (the paper's "near the obstacles" term is about obstacles). Negative = overlap.
    """
    obstacles = np.asarray(obstacles, dtype=float)
    points = np.asarray(points, dtype=float)
    gap = np.hypot(points[:, None, 0] - obstacles[..., 0], points[:, None, 1] - obstacles[..., 1])
    return (gap - obstacles[..., 2]).min(axis=1, initial=np.inf) - radius


# ----------------------------------------------------------------------------------------------------------
# Exact shortest path among circles


def _tangent_candidates(start, goal, c, R):
    """All point-circle and circle-circle tangent segments.

    Returns end points P, Q [S, 2] and, for each end, the circle index (-1 start, -2 goal) and the angle of
    the tangent point seen from that circle's centre.
    """
    parts = []  # (P, Q, circle_p, angle_p, circle_q, angle_q)
    n = len(R)
    idx = np.arange(n)
    for p, tag in ((start, -1), (goal, -2)):
        d = np.hypot(*(p - c).T)
        ok = d > R
        phi = np.arctan2(p[1] - c[ok, 1], p[0] - c[ok, 0])
        alpha = np.arccos(R[ok] / d[ok])
        for sign in (1.0, -1.0):
            ang = phi + sign * alpha
            T = c[ok] + R[ok, None] * np.stack([np.cos(ang), np.sin(ang)], axis=1)
            P = np.broadcast_to(p, T.shape)
            parts.append((P, T, np.full(len(T), tag), np.zeros(len(T)), idx[ok], ang))
    if n >= 2:
        i, j = np.triu_indices(n, 1)
        dv = c[j] - c[i]
        d = np.hypot(dv[:, 0], dv[:, 1])
        theta = np.arctan2(dv[:, 1], dv[:, 0])
        # Outer tangents share the normal n on both circles; inner ones use n on i and -n on j.
        for ratio, flip in (((R[i] - R[j]) / d, 0.0), ((R[i] + R[j]) / d, math.pi)):
            ok = np.abs(ratio) < 1.0
            beta = np.arccos(ratio[ok])
            for sign in (1.0, -1.0):
                ai = theta[ok] + sign * beta
                aj = ai + flip
                Ti = c[i[ok]] + R[i[ok], None] * np.stack([np.cos(ai), np.sin(ai)], axis=1)
                Tj = c[j[ok]] + R[j[ok], None] * np.stack([np.cos(aj), np.sin(aj)], axis=1)
                parts.append((Ti, Tj, i[ok], ai, j[ok], aj))
    return [np.concatenate(col) for col in zip(*parts, strict=True)]


def _arc_blockers(c, R, lo, hi):
    """Per circle, the centre angles of the parts of its boundary that lie inside another circle or outside
    the box. An arc between two free tangent points is blocked iff it contains one of these angles."""
    n = len(R)
    blockers = [[] for _ in range(n)]
    for k in range(n):
        for j in range(n):
            if j == k:
                continue
            d = math.hypot(c[j, 0] - c[k, 0], c[j, 1] - c[k, 1])
            if abs(R[k] - R[j]) < d < R[k] + R[j]:
                blockers[k].append(math.atan2(c[j, 1] - c[k, 1], c[j, 0] - c[k, 0]))
        x, y = c[k]
        for gap, ang in ((x - lo, math.pi), (hi - x, 0.0), (y - lo, -0.5 * math.pi), (hi - y, 0.5 * math.pi)):
            if gap < R[k]:
                blockers[k].append(ang)
    return blockers


def _arc_points(centre, radius, a0, delta, step):
    """Vertices after the start of a polyline that follows an arc from angle a0 by delta (signed) and stays
    outside the circle: its edges are tangent to the circle (a circumscribed polygon)."""
    m = max(1, math.ceil(abs(delta) / step))
    h = delta / m
    mids = a0 + h * (np.arange(m) + 0.5)
    rr = radius / math.cos(0.5 * h)
    pts = centre + rr * np.stack([np.cos(mids), np.sin(mids)], axis=1)
    end = centre + radius * np.array([math.cos(a0 + delta), math.sin(a0 + delta)])
    return np.vstack([pts, end])


def shortest_path(start, goal, obstacles, clearance=0.0, size=WORLD_SIZE, arc_step_deg=5.0):
    """Exact shortest path for a point among circles inflated by ``clearance``, inside [clearance, size -
    clearance]^2 (``size=None``: no walls).

    Returns ``(length, waypoints)``: the exact length (``inf`` and an empty [0, 2] array when start and goal
    are not connected or not free) and a polyline [K, 2] from start to goal. Arcs are drawn as circumscribed
    polygons with at most ``arc_step_deg`` per edge, so the polyline itself clears every inflated circle; it
    is a hair longer than ``length``, which counts the arcs exactly.
    """
    start = np.asarray(start, dtype=float).reshape(2)
    goal = np.asarray(goal, dtype=float).reshape(2)
    obs = np.asarray(obstacles, dtype=float).reshape(-1, 3)
    obs = obs[obs[:, 2] > 0.0]
    c, R = obs[:, :2], obs[:, 2] + clearance
    lo, hi = (clearance, size - clearance) if size is not None else (-np.inf, np.inf)
    eps = 1e-9 * (size or 1.0)
    none = (math.inf, np.zeros((0, 2)))

    def free_points(pts):
        inside_box = ((pts >= lo - eps) & (pts <= hi + eps)).all(axis=1)
        if len(R) == 0:
            return inside_box
        d = np.hypot(pts[:, None, 0] - c[:, 0], pts[:, None, 1] - c[:, 1])
        return inside_box & (d >= R - eps).all(axis=1)

    def free_segments(P, Q):
        ok = free_points(P) & free_points(Q)
        if len(R):
            ok &= (segment_circle_distance(P, Q, c) >= R - eps).all(axis=1)
        return ok

    if not free_points(np.stack([start, goal])).all():
        return none
    if free_segments(start[None], goal[None])[0]:
        return float(np.hypot(*(goal - start))), np.stack([start, goal])

    P, Q, ci_p, ang_p, ci_q, ang_q = _tangent_candidates(start, goal, c, R)
    ok = free_segments(P, Q)
    P, Q, ci_p, ang_p, ci_q, ang_q = P[ok], Q[ok], ci_p[ok], ang_p[ok], ci_q[ok], ang_q[ok]
    S = len(P)

    # Nodes: 0 = start, 1 = goal, then one node per circle end of each free segment.
    def node_ids(ci, offset):
        ids = offset + np.arange(S)
        return np.where(ci == -1, 0, np.where(ci == -2, 1, ids))

    u, v = node_ids(ci_p, 2), node_ids(ci_q, 2 + S)
    n_nodes = 2 + 2 * S
    node_circle = np.concatenate([[-1, -2], ci_p, ci_q])
    node_angle = np.mod(np.concatenate([[0.0, 0.0], ang_p, ang_q]), TWO_PI)
    seg_len = np.hypot(*(Q - P).T)

    adj = [[] for _ in range(n_nodes)]  # (neighbour, length, edge): edge >= 0 segment, < 0 arc
    for a, b, w in zip(u.tolist(), v.tolist(), seg_len.tolist(), strict=True):
        adj[a].append((b, w, 0))
        adj[b].append((a, w, 0))
    arcs = _add_arcs(adj, node_circle, node_angle, c, R, lo, hi)
    dist, prev = _dijkstra(adj)
    if not math.isfinite(dist[1]):
        return none
    xy = np.concatenate([[start, goal], P, Q])
    return dist[1], _waypoints(prev, xy, arcs, c, R, math.radians(arc_step_deg))


def _add_arcs(adj, node_circle, node_angle, c, R, lo, hi) -> list:
    """Add to `adj` the free arcs between neighbouring nodes on each circle. Arc k >= 1 is arcs[k] = (circle,
    ccw start angle, ccw delta, from node, to node); its edge id is -k."""
    arcs = [None]
    blockers = _arc_blockers(c, R, lo, hi)
    for k in range(len(R)):
        nodes = np.flatnonzero(node_circle == k)
        if len(nodes) < 2:
            continue
        nodes = nodes[np.argsort(node_angle[nodes], kind="stable")]
        a0 = node_angle[nodes]
        delta = np.mod(np.roll(a0, -1) - a0, TWO_PI)
        blocked = np.zeros(len(nodes), dtype=bool)
        for bang in blockers[k]:
            rel = np.mod(bang - a0, TWO_PI)
            blocked |= (rel > 0.0) & (rel < delta)
        for s in np.flatnonzero(~blocked).tolist():
            a, b = int(nodes[s]), int(nodes[(s + 1) % len(nodes)])
            arcs.append((k, float(a0[s]), float(delta[s]), a, b))
            w = float(R[k] * delta[s])
            adj[a].append((b, w, -(len(arcs) - 1)))
            adj[b].append((a, w, -(len(arcs) - 1)))
    return arcs


def _dijkstra(adj) -> tuple[list[float], list[tuple[int, int]]]:
    """Distances from node 0 over the graph `adj` (lists of (neighbour, length, edge)), stopping at node 1,
    and each reached node's (previous node, edge)."""
    dist = [math.inf] * len(adj)
    prev = [(-1, 0)] * len(adj)
    dist[0] = 0.0
    heap = [(0.0, 0)]
    while heap:
        d0, a = heapq.heappop(heap)
        if d0 > dist[a]:
            continue
        if a == 1:
            break
        for b, w, e in adj[a]:
            nd = d0 + w
            if nd < dist[b]:
                dist[b] = nd
                prev[b] = (a, e)
                heapq.heappush(heap, (nd, b))
    return dist, prev


def _waypoints(prev, xy, arcs, c, R, arc_step) -> np.ndarray:
    """The polyline from node 0 (start) to node 1 (goal) along `prev`: segment ends as they are, arcs as
    circumscribed polygons (see shortest_path)."""
    pieces, node = [], 1
    while node != 0:
        a, e = prev[node]
        if e == 0:
            pieces.append(xy[node][None])
        else:
            k, a0, delta, na, nb = arcs[-e]
            sign = 1.0 if (na, nb) == (a, node) else -1.0
            start_angle = a0 if sign > 0 else a0 + delta
            pieces.append(_arc_points(c[k], R[k], start_angle, sign * delta, arc_step))
        node = a
    return np.vstack([xy[0][None]] + pieces[::-1])


@kernel
def _existence_shortcut(start, goal, obstacles, clearance, lo, hi):
    """path_exists's cheap part: 0 when start or goal is not free, 1 when the theorem answers yes, 2 when
    the full oracle must decide."""
    for px, py in ((start[0], start[1]), (goal[0], goal[1])):
        if not (lo <= px <= hi and lo <= py <= hi):
            return 0
        for j in range(len(obstacles)):
            x, y, r = obstacles[j, 0], obstacles[j, 1], obstacles[j, 2]
            if r > 0 and math.hypot(px - x, py - y) < r + clearance:
                return 0
    for k in range(len(obstacles)):
        x, y, r = obstacles[k, 0], obstacles[k, 1], obstacles[k, 2]
        if r <= 0:
            continue
        R = r + clearance
        if not (lo < x - R and x + R < hi and lo < y - R and y + R < hi):
            return 2
        for j in range(k):
            if obstacles[j, 2] > 0:
                R2 = obstacles[j, 2] + clearance
                if math.hypot(x - obstacles[j, 0], y - obstacles[j, 1]) <= R + R2:
                    return 2
    return 1


def path_exists(start, goal, obstacles, clearance=0.0, size=WORLD_SIZE) -> bool:
    """Whether ``shortest_path`` finds a path, answered cheaply where a theorem allows.

    When the inflated circles are pairwise disjoint and each lies strictly inside the shrunk square, the
    free space (a square minus disjoint discs in its interior) is connected, so a path exists iff start and
    goal are free. Otherwise the full oracle decides.
    """
    lo, hi = (clearance, size - clearance) if size is not None else (-math.inf, math.inf)
    answer = _existence_shortcut(
        np.asarray(start, dtype=float).reshape(2),
        np.asarray(goal, dtype=float).reshape(2),
        np.asarray(obstacles, dtype=float).reshape(-1, 3),
        float(clearance),
        float(lo),
        float(hi),
    )
    if answer < 2:
        return bool(answer)
    return math.isfinite(shortest_path(start, goal, obstacles, clearance, size)[0])
