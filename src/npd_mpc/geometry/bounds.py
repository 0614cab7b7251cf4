"""Cheap bounds for the mid phase and the time-to-contact search (rounded prisms, see
:mod:`.analytic`): bounding circles, distance lower bounds, circle entry times, and the exact
first-contact time of a translating footprint by Newton steps from the left. Lengths in metres,
times in seconds, velocities in m/s.
"""

from __future__ import annotations

import math

from .analytic import footprint_distance


def circle_entry(a: tuple, b: tuple, delta: float, wx: float, wy: float) -> float:
    """Earliest s >= 0 at which bounding circle a moved by w s comes within delta of circle b
    (inf if never) [s]."""
    px, py = a[0] - b[0], a[1] - b[1]
    rr = a[2] + b[2] + max(delta, 0.0)
    c = px * px + py * py - rr * rr
    if c <= 0.0:
        return 0.0
    ww = wx * wx + wy * wy
    pw = px * wx + py * wy
    if ww == 0.0 or pw >= 0.0:
        return math.inf
    disc = pw * pw - ww * c
    if disc < 0.0:
        return math.inf
    return max(0.0, (-pw - math.sqrt(disc)) / ww)


def bounds(shapes: list[tuple]) -> list[tuple]:
    """Bounding circle and heights (cx, cy, R, z0, z1, s3) of rounded prisms."""
    out = []
    for core, r2, z0, z1, s3 in shapes:
        k = len(core)
        if k == 1:
            (cx, cy), rad = core[0], r2
        elif k == 2:
            (x0, y0), (x1, y1) = core
            cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
            rad = 0.5 * math.hypot(x1 - x0, y1 - y0) + r2
        else:
            sx = sy = 0.0
            for x, y in core:
                sx += x
                sy += y
            cx, cy = sx / k, sy / k
            rr = 0.0
            for x, y in core:
                e = (x - cx) ** 2 + (y - cy) ** 2
                if e > rr:
                    rr = e
            rad = math.sqrt(rr) + r2
        out.append((cx, cy, rad, z0, z1, s3))
    return out


def cores_apart(a: tuple, b: tuple, ra: float, rb: float) -> bool:
    """True if the bounding circles of two cores (bounds minus the footprint radii) are apart."""
    return math.hypot(a[0] - b[0], a[1] - b[1]) - a[2] - b[2] + ra + rb > 1e-9


def lower_bound(a: tuple, b: tuple) -> float:
    """Lower bound [m] of the signed distance of two rounded prisms from their bounds."""
    dxy = math.hypot(a[0] - b[0], a[1] - b[1]) - a[2] - b[2]
    g = max(b[3] - a[4], a[3] - b[4])
    if dxy > 0.0 and g > 0.0:
        return math.hypot(dxy, g) - a[5] - b[5]
    return max(dxy, g) - a[5] - b[5]


def first_contact(
    core_a: list,
    ra: float,
    core_b: list,
    rb: float,
    delta: float,
    wx: float,
    wy: float,
    horizon: float,
    tol: float,
    max_iter: int = 200,
    s0: float = 0.0,
) -> float:
    """Smallest s >= s0 with footprint distance(a + w s, b) <= delta (+ tol), or inf beyond
    ``horizon`` (Newton from the left; ``s0`` must not be later than the contact)."""
    s = s0
    for _ in range(max_iter):
        moved = [(x + wx * s, y + wy * s) for x, y in core_a]
        d, *_, nx, ny = footprint_distance(moved, ra, core_b, rb)
        f = d - delta
        if f <= tol:
            return s
        slope = nx * wx + ny * wy  # d/ds of the distance (a sub-gradient at kinks)
        if slope >= 0.0:
            return math.inf  # convex and not decreasing: never closer
        s += f / -slope
        if s > horizon:
            return math.inf
    return s  # still conservative (an iterate left of the root)
