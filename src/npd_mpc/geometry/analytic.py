"""Exact signed distances between vertical extrusions ("2-D plus height"), in plain Python floats.

Every body and obstacle of :mod:`npd_mpc.geometry` is a *rounded prism*::

    S = (C (+) D2(r)) x [z0, z1]  (+)  B3(s)

with ``C`` a convex 2-D *core* (a point, a segment, or a CCW convex polygon), ``D2(r)`` a disc of
radius ``r`` (cylinders), ``[z0, z1]`` a vertical interval and ``B3(s)`` a ball of radius ``s``
(capsules: a horizontal segment swept by a ball). The Minkowski difference of two such sets is again
of that form, so their signed distance splits exactly into a 2-D signed distance between convex
polygons and a 1-D interval gap (see :func:`prism_distance`). This is the fallback the package uses
instead of FCL's narrow phase wherever FCL's GJK/EPA is inexact (curved shapes; see ``world.py``).

Conventions: ``d < 0`` is penetration (minus the minimum translation that separates); witness points
``a`` (on the first set) and ``b`` (on the second) satisfy ``a - b = d * n`` with ``n`` the unit
normal pointing from the second set to the first (moving the first set along ``n`` increases ``d``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

Point2 = tuple[float, float]
Core = Sequence[Point2]

_TIE = 1e-12  # [m] two support values closer than this are one feature (parallel edges)
_FACING = 1e-9  # [m] a vertex this far inside an edge's line is not nearest to that edge


def _seg_point(px: float, py: float, ax: float, ay: float, bx: float, by: float) -> tuple:
    """Closest point of segment [a, b] to p: returns (squared distance, cx, cy)."""
    ex, ey = bx - ax, by - ay
    ee = ex * ex + ey * ey
    t = ((px - ax) * ex + (py - ay) * ey) / ee if ee > 0.0 else 0.0
    if t < 0.0:
        t = 0.0
    elif t > 1.0:
        t = 1.0
    cx, cy = ax + t * ex, ay + t * ey
    return (px - cx) ** 2 + (py - cy) ** 2, cx, cy


def _edges(core: Core) -> list[tuple[float, float, float, float]]:
    """Segments of a core (one for a 2-gon, k for a k-gon, none for a point)."""
    k = len(core)
    if k == 1:
        return []
    if k == 2:
        return [(core[0][0], core[0][1], core[1][0], core[1][1])]
    return [(core[i][0], core[i][1], core[(i + 1) % k][0], core[(i + 1) % k][1]) for i in range(k)]


def _closest_disjoint(a: Core, b: Core) -> tuple[float, float, float, float, float]:
    """Distance and witness points (ax, ay, bx, by) of two disjoint convex cores.

    Brute force over vertex-edge pairs (both ways: a's vertices vs b's edges, then b's vertices
    vs a's edges), with the point-segment projection inlined (edges in the order of
    :func:`_edges`, so ties resolve the same way), minus pairs that cannot be nearest:

    - a polygon edge whose line has the vertex more than ``_FACING`` on its inner side: the point
      of a convex polygon nearest to an outside point lies on an edge facing it (at a vertex, on
      one of the two adjacent edges, which then supplies the same point);
    - in the second pass, a vertex of polygon b none of whose two edges faces a vertex of a (then
      all of a is inside both edges' lines, and that vertex is nearest to no point of a).

    The margin keeps touching vertices, whose side is decided by rounding, on every edge they
    might touch."""
    best = math.inf
    wa = wb = (0.0, 0.0)
    kb = len(b)
    facing: list[bool] | None = None
    if kb == 1:  # a's vertices vs the point b
        qx, qy = b[0]
        for px, py in a:
            d2 = (px - qx) ** 2 + (py - qy) ** 2
            if d2 < best:
                best, wa, wb = d2, (px, py), (qx, qy)
    else:
        polygon = kb > 2
        if polygon:
            facing = [False] * kb
        for i in range(kb if polygon else 1):
            sx, sy = b[i]
            tx, ty = b[i + 1] if i + 1 < kb else b[0]
            ex, ey = tx - sx, ty - sy
            ee = ex * ex + ey * ey
            inv = 1.0 / ee if ee > 0.0 else 0.0
            margin = _FACING * math.sqrt(ee) if polygon else math.inf
            for px, py in a:
                if ex * (py - sy) - ey * (px - sx) > margin:
                    continue  # > _FACING inside this edge's line (CCW): it does not face p
                if facing is not None:
                    facing[i] = True
                u = ((px - sx) * ex + (py - sy) * ey) * inv
                if u <= 0.0:
                    cx, cy = sx, sy
                elif u >= 1.0:
                    cx, cy = tx, ty
                else:
                    cx, cy = sx + u * ex, sy + u * ey
                d2 = (px - cx) ** 2 + (py - cy) ** 2
                if d2 < best:
                    best, wa, wb = d2, (px, py), (cx, cy)
    ka = len(a)
    if ka > 1:  # b's vertices vs a's edges (a point a was covered by the first pass)
        verts = b if facing is None else [v for j, v in enumerate(b) if facing[j - 1] or facing[j]]
        polygon = ka > 2
        for i in range(ka if polygon else 1):
            sx, sy = a[i]
            tx, ty = a[i + 1] if i + 1 < ka else a[0]
            ex, ey = tx - sx, ty - sy
            ee = ex * ex + ey * ey
            inv = 1.0 / ee if ee > 0.0 else 0.0
            margin = _FACING * math.sqrt(ee) if polygon else math.inf
            for px, py in verts:
                if ex * (py - sy) - ey * (px - sx) > margin:
                    continue
                u = ((px - sx) * ex + (py - sy) * ey) * inv
                if u <= 0.0:
                    cx, cy = sx, sy
                elif u >= 1.0:
                    cx, cy = tx, ty
                else:
                    cx, cy = sx + u * ex, sy + u * ey
                d2 = (px - cx) ** 2 + (py - cy) ** 2
                if d2 < best:
                    best, wa, wb = d2, (cx, cy), (px, py)
    return math.sqrt(best), wa[0], wa[1], wb[0], wb[1]


def _point_polygon(p: Point2, poly: Core, sign: float, disjoint: bool = False) -> tuple:
    """Point p vs CCW polygon: (d, px, py, wx, wy, nx, ny), n from polygon to point times sign.

    ``disjoint=True`` promises that p is outside (skips the inside test)."""
    px, py = p
    k = len(poly)
    inside = not disjoint
    if inside:
        # p is outside iff it is strictly beyond some edge's line (the sign of the unnormalised
        # distance h * |e| is the sign of h)
        for i in range(k):
            x0, y0 = poly[i]
            x1, y1 = poly[(i + 1) % k]
            if (y1 - y0) * (px - x0) - (x1 - x0) * (py - y0) > 0.0:
                inside = False
                break
    if inside:
        best_pen, best_e = math.inf, 0
        for i in range(k):
            x0, y0 = poly[i]
            x1, y1 = poly[(i + 1) % k]
            ex, ey = x1 - x0, y1 - y0
            h = (ey * (px - x0) - ex * (py - y0)) / math.hypot(ex, ey)  # <= 0: inside
            if -h < best_pen:
                best_pen, best_e = -h, i
        x0, y0 = poly[best_e]
        x1, y1 = poly[(best_e + 1) % k]
        ex, ey = x1 - x0, y1 - y0
        inv = 1.0 / math.hypot(ex, ey)
        ux, uy = ey * inv, -ex * inv
        wx, wy = px + best_pen * ux, py + best_pen * uy
        # the point leaves through the nearest edge: moving it along +u increases d
        return -best_pen, px, py, wx, wy, sign * ux, sign * uy
    d2, wx, wy, near = math.inf, px, py, 0
    for i in range(k):  # closest point of the boundary (_seg_point inlined)
        ax, ay = poly[i]
        bx, by = poly[i + 1] if i + 1 < k else poly[0]
        ex, ey = bx - ax, by - ay
        ee = ex * ex + ey * ey
        t = ((px - ax) * ex + (py - ay) * ey) / ee if ee > 0.0 else 0.0
        if t < 0.0:
            t = 0.0
        elif t > 1.0:
            t = 1.0
        cx, cy = ax + t * ex, ay + t * ey
        e2 = (px - cx) ** 2 + (py - cy) ** 2
        if e2 < d2:
            d2, wx, wy, near = e2, cx, cy, i
    d = math.sqrt(d2)
    if d > 1e-12:
        return d, px, py, wx, wy, sign * (px - wx) / d, sign * (py - wy) / d
    x0, y0 = poly[near]
    x1, y1 = poly[(near + 1) % k]
    inv = 1.0 / math.hypot(x1 - x0, y1 - y0)
    return d, px, py, wx, wy, sign * (y1 - y0) * inv, sign * (x0 - x1) * inv


def _separated(a: Core, b: Core) -> bool:
    """True if some edge normal of a or b separates the two cores (a cheap first pass of the
    separating-axis test: unnormalised normals, stops at the first separating axis)."""
    for p, q in ((a, b), (b, a)):
        k = len(p)
        if k < 2:
            continue
        for i in range(k):  # a 2-gon has the two opposite normals of its segment
            p0x, p0y = p[i]
            p1x, p1y = p[i + 1] if i + 1 < k else p[0]
            ux, uy = p1y - p0y, p0x - p1x  # outward for a CCW polygon, unnormalised
            hp = p0x * ux + p0y * uy
            for qx, qy in q:
                if qx * ux + qy * uy <= hp:
                    break
            else:
                return True
    return False


def core_distance(
    a: Core, b: Core, disjoint: bool = False
) -> tuple[float, float, float, float, float, float, float]:
    """Signed distance of two convex 2-D cores with witnesses and normal.

    ``disjoint=True`` is a promise (e.g. from bounding circles) that the cores are a positive
    distance apart; it skips the penetration (separating-axis) pass.

    Returns ``(d, ax, ay, bx, by, nx, ny)`` [m]; ``a - b = d n``, ``n`` unit, from ``b`` to ``a``.
    Penetration depth is exact (separating-axis test over both cores' edge normals, which are the
    edge normals of the Minkowski difference).
    """
    ka, kb = len(a), len(b)
    if ka == 1 and kb == 1:  # point-point (cylinder-cylinder)
        (ax, ay), (bx, by) = a[0], b[0]
        d = math.hypot(ax - bx, ay - by)
        if d > 1e-12:
            return d, ax, ay, bx, by, (ax - bx) / d, (ay - by) / d
        return d, ax, ay, bx, by, 1.0, 0.0
    if ka == 1 and kb >= 3:
        return _point_polygon(a[0], b, 1.0, disjoint)
    if kb == 1 and ka >= 3:
        d, bx, by, ax, ay, nx, ny = _point_polygon(b[0], a, -1.0, disjoint)
        return d, ax, ay, bx, by, nx, ny
    if disjoint or _separated(a, b):
        d, ax, ay, bx, by = _closest_disjoint(a, b)
        if disjoint or d > 1e-12:
            return d, ax, ay, bx, by, (ax - bx) / d, (ay - by) / d
    # (touching: the normal of the best separating axis below)
    # Separating-axis pass: h_M(m) = h_A(m) + h_B(-m) over the outward edge normals of both cores.
    best = math.inf
    best_sep = -math.inf
    info: tuple | None = None
    sep_n = (1.0, 0.0)
    for owner, p, q in ((0, a, b), (1, b, a)):
        k = len(p)
        if k < 2:
            continue
        for i in range(k):
            p0x, p0y = p[i]
            p1x, p1y = p[(i + 1) % k]
            ex, ey = p1x - p0x, p1y - p0y
            inv = 1.0 / math.hypot(ex, ey)
            ux, uy = ey * inv, -ex * inv  # outward for a CCW polygon (both sides for a 2-gon)
            hp = p0x * ux + p0y * uy
            qmin = math.inf
            for qx, qy in q:
                v = qx * ux + qy * uy
                if v < qmin:
                    qmin = v
            pen = hp - qmin
            if pen < best:
                best = pen
                info = (owner, i, ux, uy, hp, qmin)
            if -pen > best_sep:
                best_sep = -pen
                # normal (from b to a) of this separating axis
                sep_n = (-ux, -uy) if owner == 0 else (ux, uy)
    if info is not None and best > 0.0:
        owner, i, ux, uy, hp, qmin = info
        p, q = (a, b) if owner == 0 else (b, a)
        k = len(p)
        # witness on q: its support along -u (ties -> middle of the overlap of the parallel edges)
        tied = [v for v in q if v[0] * ux + v[1] * uy <= qmin + _TIE]
        if len(tied) == 1:
            wqx, wqy = tied[0]
        else:
            tx, ty = -uy, ux
            p0, p1 = p[i], p[(i + 1) % k]
            ts = [v[0] * tx + v[1] * ty for v in tied]
            lo = max(min(ts), min(p0[0] * tx + p0[1] * ty, p1[0] * tx + p1[1] * ty))
            hi = min(max(ts), max(p0[0] * tx + p0[1] * ty, p1[0] * tx + p1[1] * ty))
            tm = 0.5 * (lo + hi) if lo <= hi else (lo if lo > max(ts) else hi)
            tm = min(max(tm, min(ts)), max(ts))
            v0 = tied[0]
            s = tm - (v0[0] * tx + v0[1] * ty)
            wqx, wqy = v0[0] + s * tx, v0[1] + s * ty
        wpx, wpy = wqx + best * ux, wqy + best * uy  # on p's edge line
        if owner == 0:  # edge of a: a moves along -u
            return -best, wpx, wpy, wqx, wqy, -ux, -uy
        return -best, wqx, wqy, wpx, wpy, ux, uy
    d, ax, ay, bx, by = _closest_disjoint(a, b)
    if d > 1e-12:
        return d, ax, ay, bx, by, (ax - bx) / d, (ay - by) / d
    return d, ax, ay, bx, by, sep_n[0], sep_n[1]


def _project(core: Core, r: float, px: float, py: float) -> tuple[float, float, float]:
    """Projection of p onto the footprint core (+) D(r): (x, y, distance moved)."""
    k = len(core)
    if k >= 3:
        inside = True
        for i in range(k):
            x0, y0 = core[i]
            x1, y1 = core[(i + 1) % k]
            if (x1 - x0) * (py - y0) - (y1 - y0) * (px - x0) < 0.0:
                inside = False
                break
        if inside:
            return px, py, 0.0
    if k == 1:
        cx, cy = core[0]
        d2 = (px - cx) ** 2 + (py - cy) ** 2
    else:
        d2, cx, cy = math.inf, px, py
        for sx, sy, tx, ty in _edges(core):
            e2, ex, ey = _seg_point(px, py, sx, sy, tx, ty)
            if e2 < d2:
                d2, cx, cy = e2, ex, ey
    d = math.sqrt(d2)
    if d <= r:
        return px, py, 0.0
    f = r / d
    return cx + f * (px - cx), cy + f * (py - cy), d - r


def common_point(
    a: Core, ra: float, b: Core, rb: float, x: float, y: float, iters: int = 200
) -> tuple[float, float]:
    """A point of the (non-empty) intersection of two convex footprints, by alternating
    projections from (x, y) [m]; stops when both projections move it by < 1e-13 m."""
    for _ in range(iters):
        x, y, m1 = _project(a, ra, x, y)
        x, y, m2 = _project(b, rb, x, y)
        if m1 < 1e-13 and m2 < 1e-13:
            break
    return x, y


def footprint_distance(
    a: Core, ra: float, b: Core, rb: float, disjoint: bool = False
) -> tuple[float, float, float, float, float, float, float]:
    """Signed distance of 2-D footprints ``a (+) D(ra)`` and ``b (+) D(rb)`` (same return as
    :func:`core_distance`, witnesses on the rounded boundaries)."""
    d, ax, ay, bx, by, nx, ny = core_distance(a, b, disjoint)
    return d - ra - rb, ax - ra * nx, ay - ra * ny, bx + rb * nx, by + rb * ny, nx, ny


def prism_distance(
    a: Core,
    ra: float,
    a0: float,
    a1: float,
    sa: float,
    b: Core,
    rb: float,
    b0: float,
    b1: float,
    sb: float,
    disjoint: bool = False,
) -> tuple[
    float, tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]
]:
    """Exact 3-D signed distance of two rounded prisms (module docstring).

    ``disjoint=True`` promises that the 2-D cores are a positive distance apart (skips the
    penetration pass; see :func:`core_distance`).

    Returns ``(d, p_a, p_b, n)`` with 3-D witness points and unit normal (from b to a) [m].

    With ``d2`` the footprints' 2-D signed distance and ``g = max(b0 - a1, a0 - b1)`` the signed
    vertical gap: separated in both -> ``hypot(d2, g)``; in one -> that one; overlapping in both
    (penetration) -> ``max(d2, g)`` (the cheaper escape, horizontal or vertical). Then subtract the
    balls' radii ``sa + sb``.
    """
    d2, ax, ay, bx, by, nx, ny = core_distance(a, b, disjoint)  # footprint_distance, inlined
    d2 = d2 - ra - rb
    if ra:
        ax, ay = ax - ra * nx, ay - ra * ny
    if rb:
        bx, by = bx + rb * nx, by + rb * ny
    up = (a0 + a1) >= (b0 + b1)  # a is (mostly) above b
    g = a0 - b1 if up else b0 - a1
    if g <= 0.0 and d2 >= g:  # horizontal: overlap in height; witnesses mid-overlap
        zm = 0.5 * (max(a0, b0) + min(a1, b1))
        d, pa, pb, n = d2, (ax, ay, zm), (bx, by, zm), (nx, ny, 0.0)
    else:
        za, zb = (a0, b1) if up else (a1, b0)
        sz = 1.0 if up else -1.0
        if d2 > 0.0 and g > 0.0:
            d = math.hypot(d2, g)
            pa, pb = (ax, ay, za), (bx, by, zb)
            n = (d2 * nx / d, d2 * ny / d, sz * g / d)
        else:  # footprints overlap, vertical gap or vertical escape is the cheaper one
            # horizontal witness: a point of the footprints' overlap. The normal is vertical, so the
            # gradient w.r.t. horizontal motion is exactly zero whichever point is chosen.
            mx, my = common_point(a, ra, b, rb, 0.5 * (ax + bx), 0.5 * (ay + by))
            d, pa, pb, n = g, (mx, my, za), (mx, my, zb), (0.0, 0.0, sz)
    if sa or sb:
        d -= sa + sb
        pa = (pa[0] - sa * n[0], pa[1] - sa * n[1], pa[2] - sa * n[2])
        pb = (pb[0] + sb * n[0], pb[1] + sb * n[1], pb[2] + sb * n[2])
    return d, pa, pb, n


def contact_slack(a0: float, a1: float, sa: float, b0: float, b1: float, sb: float) -> float:
    """For two rounded prisms moving only horizontally: the 2-D footprint distance at which they
    touch, ``inf``-safe: ``s`` if heights overlap, ``sqrt(s^2 - g^2)`` for a gap ``g < s``, and
    ``-inf`` (never touch) if ``g >= s`` (``s = sa + sb``, ``g`` the vertical gap) [m]."""
    g = max(b0 - a1, a0 - b1)
    s = sa + sb
    if g <= 0.0:
        return s
    if g < s:
        return math.sqrt(s * s - g * g)
    return -math.inf


def convex_hull(points: Sequence[Point2]) -> list[Point2]:
    """Counter-clockwise convex hull of 2-D points (Andrew's monotone chain), as a core: collinear
    input gives a segment (its two end points), coincident input a single point."""
    pts = sorted(set(points))
    if len(pts) <= 2:
        return pts

    def cross(o: Point2, a: Point2, b: Point2) -> float:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list[Point2] = []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 1e-15:
            lower.pop()
        lower.append(p)
    upper: list[Point2] = []
    for p in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 1e-15:
            upper.pop()
        upper.append(p)
    hull = lower[:-1] + upper[:-1]
    return hull if len(hull) >= 2 else pts[:1]


def swept_core(core: Core, x0: float, y0: float, x1: float, y1: float) -> list[Point2]:
    """Core of the set a rounded prism sweeps while translating straight from offset (x0, y0) to
    (x1, y1) [m]: the convex hull of the two translates (the disc, height interval and ball are
    unchanged, so the swept set is again a rounded prism)."""
    return convex_hull([(p[0] + x0, p[1] + y0) for p in core] + [(p[0] + x1, p[1] + y1) for p in core])
