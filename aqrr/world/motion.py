"""Moving circles (docs/environment.md, "Moving obstacles"): the patrol model and the continuous collision
test in a moving circle's frame, compiled like the kernels of aqrr.world.geometry, which they build on.

A moving circle patrols a segment at a constant speed, reversing at its ends; its motion is a row (ux, uy,
length, speed, phase): the unit direction, the segment's length, metres per step, and the distance already
travelled along the out-and-back cycle [0, 2 length) at step 0. Its centre at (real) time t is its centre at
step 0 plus patrol_offset(...) u, a closed form of t: no state accumulates, so a checkpoint or a time-aware
search needs only t.
"""

from __future__ import annotations

import math

import numpy as np

from aqrr.world.geometry import kernel, swept_hit


@kernel
def patrol_offset(length, speed, phase, t):
    """How far along u a patrolling circle is at time t (steps) from where it was at t = 0."""
    if speed == 0.0:
        return 0.0  # a still circle (length 0 would divide by zero below)
    s = np.remainder(phase + speed * t, 2.0 * length)
    return (length - abs(length - s)) - (length - abs(length - phase))


@kernel
def moving_hit(px, py, vx, vy, cx, cy, ux, uy, length, speed, phase, t, reach2):
    """Does the move p -> p + v during step t -> t + 1 come closer than sqrt(reach2) to a circle that is at
    c at time t and patrols (ux, uy, length, speed, phase)? Tested continuously in the circle's frame: on
    each piece of the step where the circle moves straight (at most two, as length >= speed), the robot's
    motion relative to it is a segment, and swept_hit takes that segment's closest point."""
    if speed == 0.0:
        return swept_hit(px, py, vx, vy, cx, cy, reach2)
    s = phase + speed * t
    tau = (math.floor(s / length) + 1.0) * length - s  # distance to the next reversal ...
    tau = np.minimum(tau / speed, 1.0)  # ... as a fraction of the step
    base = patrol_offset(length, speed, phase, t)
    a, oa = 0.0, 0.0  # piece start (fraction of the step) and the circle's offset there
    hit = False
    for b in (tau, 1.0):
        if b <= a:
            continue
        ob = patrol_offset(length, speed, phase, t + b) - base
        qx, qy = px + a * vx - oa * ux, py + a * vy - oa * uy  # robot relative to the circle's motion
        wx = (b - a) * vx - (ob - oa) * ux
        wy = (b - a) * vy - (ob - oa) * uy
        hit |= swept_hit(qx, qy, wx, wy, cx, cy, reach2)
        a, oa = b, ob
    return hit


@kernel
def segment_distance(ax, ay, bx, by, cx, cy, dx, dy):
    """Distance between the segments a-b and c-d (either may be a point)."""
    # Two segments that cross are at distance 0; otherwise the closest pair includes an end point.
    e1x, e1y, e2x, e2y = bx - ax, by - ay, dx - cx, dy - cy
    den = e1x * e2y - e1y * e2x
    if den != 0.0:
        s = ((cx - ax) * e2y - (cy - ay) * e2x) / den
        u = ((cx - ax) * e1y - (cy - ay) * e1x) / den
        if 0.0 <= s <= 1.0 and 0.0 <= u <= 1.0:
            return 0.0
    best = math.inf
    ends = ((ax, ay, cx, cy, e2x, e2y), (bx, by, cx, cy, e2x, e2y), (cx, cy, ax, ay, e1x, e1y),
            (dx, dy, ax, ay, e1x, e1y))  # fmt: skip
    for px, py, qx, qy, vx, vy in ends:  # each end point against the other segment (from q along v)
        vv = vx * vx + vy * vy
        f = 0.0 if vv == 0.0 else np.minimum(np.maximum(((px - qx) * vx + (py - qy) * vy) / vv, 0.0), 1.0)
        best = np.minimum(best, math.hypot(px - qx - f * vx, py - qy - f * vy))
    return best
