"""Vectorised exact narrow phase: signed distances, witness points, normals and q-gradients of
many rounded-prism pairs at once, in numpy (the MPC evaluates every stage point of its horizon in
one call, :class:`WorldArrays`).

:func:`prism_distances` is :func:`.analytic.prism_distance` written over arrays of pairs,
operation by operation: the same formulas in the same order, the features (vertex-edge pairs,
edges) enumerated in the scalar code's order with the first minimum winning, so the values agree
with the scalar code to the last bits up to the rounding of the library's ``hypot`` / ``cos`` /
``sin`` (the tests ask 1e-9 m on random worlds). The pairs the array path does not decide go to
the scalar code: cores the separating-axis (or inside) test does not prove apart (penetration,
touching), and footprints that overlap with a vertical gap (their horizontal witness comes from
alternating projections; with ``skip_vertical`` they are returned with their exact distance, the
vertical normal and no witness, which is all a horizontal gradient needs: zero).

Why numpy (and not numba or CasADi): the cost of one call is a fixed number (~150) of array
operations whatever the number of pairs, so the whole horizon (a few hundred pairs) costs about as
much as a handful of scalar pair distances; there is no new dependency and no JIT warm-up (numba
would compile for seconds in every process: every batch worker and test worker); and the
floating-point operations are the scalar code's, so "exact as the per-pair path" is checkable to
1e-9. CasADi's SX graphs evaluate both sides of every branch and have no first-minimum argmin, so
the feature selection (and its tie rule) would not be the scalar code's.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..team import DOF_PER_ROBOT
from .analytic import _FACING, prism_distance
from .shapes import BoxObstacle, CylinderObstacle, PolygonObstacle

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

__all__ = ["PairDistances", "Prisms", "WorldArrays", "prism_distances"]

_TOUCH = 1e-12  # [m] the scalar code's threshold below which cores count as touching


@dataclass
class Prisms:
    """P rounded prisms ``(C (+) D2(r)) x [z0, z1] (+) B3(s)`` as arrays (see :mod:`.analytic`):
    ``verts`` (P, V, 2) the cores' vertices [m] (CCW polygons, 2 for a segment, 1 for a point;
    padded), ``count`` (P,) how many are used, ``r``, ``z0``, ``z1``, ``s`` (P,) [m]."""

    verts: FloatArray
    count: IntArray
    r: FloatArray
    z0: FloatArray
    z1: FloatArray
    s: FloatArray

    @classmethod
    def from_list(cls, prisms: list[tuple]) -> Prisms:
        """From ``(core, r, z0, z1, s)`` tuples (the scalar code's form)."""
        p = len(prisms)
        v = max((len(c) for c, *_ in prisms), default=1)
        verts = np.zeros((p, v, 2))
        count = np.zeros(p, dtype=np.int64)
        for k, (core, *_rest) in enumerate(prisms):
            verts[k, : len(core)] = np.asarray(core, dtype=float).reshape(-1, 2)
            count[k] = len(core)
        rest = np.array([t[1:] for t in prisms], dtype=float).reshape(p, 4)
        return cls(verts, count, rest[:, 0].copy(), rest[:, 1].copy(), rest[:, 2].copy(),
                   rest[:, 3].copy())

    def __len__(self) -> int:
        return int(self.count.shape[0])

    def core(self, k: int) -> list[tuple[float, float]]:
        """Core of prism ``k`` as a list of (x, y) (the scalar code's form)."""
        return [(float(x), float(y)) for x, y in self.verts[k, : self.count[k]]]

    def as_tuple(self, k: int) -> tuple:
        """Prism ``k`` as the scalar code's ``(core, r, z0, z1, s)``."""
        return (self.core(k), float(self.r[k]), float(self.z0[k]), float(self.z1[k]),
                float(self.s[k]))


@dataclass
class PairDistances:
    """Result of :func:`prism_distances` (P pairs): ``distance`` (P,) [m], witness points
    ``p_a``, ``p_b`` (P, 3) [m] and unit normal ``normal`` (P, 3) from b to a, as the scalar code
    returns them; ``vertical`` (P,) marks pairs left without witnesses (``skip_vertical``: the
    normal is vertical, ``p_a`` / ``p_b`` are NaN); ``scalar`` (P,) the pairs the scalar code
    computed."""

    distance: FloatArray
    p_a: FloatArray
    p_b: FloatArray
    normal: FloatArray
    vertical: BoolArray
    scalar: BoolArray


def _next_index(count: IntArray, v: int) -> IntArray:
    """(P, v): index of the vertex after each one (wrapping at ``count``)."""
    nxt = np.arange(1, v + 1)[None, :]
    return np.where(nxt < count[:, None], nxt, 0)


def _gather(verts: FloatArray, idx: IntArray) -> FloatArray:
    return np.take_along_axis(verts, idx[:, :, None], axis=1)


def _separated(a: FloatArray, ka: IntArray, b: FloatArray, kb: IntArray) -> BoolArray:
    """:func:`.analytic._separated` for every pair: some edge normal of a or b separates."""
    out = np.zeros(a.shape[0], dtype=bool)
    for p, kp, q, kq in ((a, ka, b, kb), (b, kb, a, ka)):
        vp, vq = p.shape[1], q.shape[1]
        p1 = _gather(p, _next_index(kp, vp))
        ux = p1[:, :, 1] - p[:, :, 1]
        uy = p[:, :, 0] - p1[:, :, 0]
        hp = p[:, :, 0] * ux + p[:, :, 1] * uy
        qv = q[:, None, :, 0] * ux[:, :, None] + q[:, None, :, 1] * uy[:, :, None]
        qv = np.where(np.arange(vq)[None, None, :] < kq[:, None, None], qv, np.inf)
        axis = (np.arange(vp)[None, :] < kp[:, None]) & (kp[:, None] >= 2)
        out |= np.any(axis & (qv.min(axis=2) > hp), axis=1)
    return out


def _closest_disjoint(
    a: FloatArray, ka: IntArray, b: FloatArray, kb: IntArray
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """:func:`.analytic._closest_disjoint` for every pair: (d, ax, ay, bx, by)."""
    p, va, vb = a.shape[0], a.shape[1], b.shape[1]
    jr_a = np.arange(va)
    jr_b = np.arange(vb)
    # pass 1: edges of b (one for a point or a segment) against the vertices of a
    tb = _gather(b, _next_index(kb, vb))
    ex, ey = tb[:, :, 0] - b[:, :, 0], tb[:, :, 1] - b[:, :, 1]
    ee = ex * ex + ey * ey
    inv = np.divide(1.0, ee, out=np.zeros_like(ee), where=ee > 0.0)
    poly_b = kb > 2
    margin = np.where(poly_b[:, None], _FACING * np.sqrt(ee), np.inf)
    px, py = a[:, None, :, 0], a[:, None, :, 1]  # (P, 1, VA)
    sx, sy = b[:, :, None, 0], b[:, :, None, 1]  # (P, VB, 1)
    e3x, e3y = ex[:, :, None], ey[:, :, None]
    n_edges_b = np.where(poly_b, kb, 1)
    valid1 = ((jr_b[None, :, None] < n_edges_b[:, None, None])
              & (jr_a[None, None, :] < ka[:, None, None])
              & ~(e3x * (py - sy) - e3y * (px - sx) > margin[:, :, None]))
    facing = valid1.any(axis=2)  # (P, VB), meaningful for polygons b
    u = ((px - sx) * e3x + (py - sy) * e3y) * inv[:, :, None]
    cx1 = np.where(u <= 0.0, sx, np.where(u >= 1.0, tb[:, :, None, 0], sx + u * e3x))
    cy1 = np.where(u <= 0.0, sy, np.where(u >= 1.0, tb[:, :, None, 1], sy + u * e3y))
    d1 = np.where(valid1, (px - cx1) ** 2 + (py - cy1) ** 2, np.inf)
    # pass 2: edges of a (none for a point) against the vertices of b that some edge of b facing
    # a vertex of a is adjacent to (all of them unless b is a polygon)
    ta = _gather(a, _next_index(ka, va))
    fx, fy = ta[:, :, 0] - a[:, :, 0], ta[:, :, 1] - a[:, :, 1]
    ff = fx * fx + fy * fy
    inva = np.divide(1.0, ff, out=np.zeros_like(ff), where=ff > 0.0)
    poly_a = ka > 2
    margin_a = np.where(poly_a[:, None], _FACING * np.sqrt(ff), np.inf)
    prev = np.where(jr_b[None, :] == 0, kb[:, None] - 1, jr_b[None, :] - 1)
    adjacent = facing | np.take_along_axis(facing, np.maximum(prev, 0), axis=1)
    vert_ok = (jr_b[None, :] < kb[:, None]) & np.where(poly_b[:, None], adjacent, True)
    qx, qy = b[:, None, :, 0], b[:, None, :, 1]  # (P, 1, VB)
    s2x, s2y = a[:, :, None, 0], a[:, :, None, 1]  # (P, VA, 1)
    f3x, f3y = fx[:, :, None], fy[:, :, None]
    n_edges_a = np.where(poly_a, ka, 1)
    valid2 = ((jr_a[None, :, None] < n_edges_a[:, None, None]) & (ka[:, None, None] > 1)
              & vert_ok[:, None, :]
              & ~(f3x * (qy - s2y) - f3y * (qx - s2x) > margin_a[:, :, None]))
    u2 = ((qx - s2x) * f3x + (qy - s2y) * f3y) * inva[:, :, None]
    cx2 = np.where(u2 <= 0.0, s2x, np.where(u2 >= 1.0, ta[:, :, None, 0], s2x + u2 * f3x))
    cy2 = np.where(u2 <= 0.0, s2y, np.where(u2 >= 1.0, ta[:, :, None, 1], s2y + u2 * f3y))
    d2 = np.where(valid2, (qx - cx2) ** 2 + (qy - cy2) ** 2, np.inf)
    # first minimum over pass 1 (edge-major) then pass 2, as the scalar loops update on "<"
    dd = np.concatenate([d1.reshape(p, -1), d2.reshape(p, -1)], axis=1)
    k = np.argmin(dd, axis=1)[:, None]
    best = np.take_along_axis(dd, k, axis=1)[:, 0]
    shape1, shape2 = (p, vb, va), (p, va, vb)
    wax = np.concatenate([np.broadcast_to(px, shape1).reshape(p, -1), cx2.reshape(p, -1)], axis=1)
    way = np.concatenate([np.broadcast_to(py, shape1).reshape(p, -1), cy2.reshape(p, -1)], axis=1)
    wbx = np.concatenate([cx1.reshape(p, -1), np.broadcast_to(qx, shape2).reshape(p, -1)], axis=1)
    wby = np.concatenate([cy1.reshape(p, -1), np.broadcast_to(qy, shape2).reshape(p, -1)], axis=1)

    def pick(arr: FloatArray) -> FloatArray:
        return np.take_along_axis(arr, k, axis=1)[:, 0]

    return np.sqrt(best), pick(wax), pick(way), pick(wbx), pick(wby)


def _point_polygon(
    px: FloatArray, py: FloatArray, poly: FloatArray, k: IntArray
) -> tuple[BoolArray, FloatArray, FloatArray, FloatArray]:
    """:func:`.analytic._point_polygon` outside the polygon: (outside, d, wx, wy)."""
    v = poly.shape[1]
    x0, y0 = poly[:, :, 0], poly[:, :, 1]
    nxt = _gather(poly, _next_index(k, v))
    x1, y1 = nxt[:, :, 0], nxt[:, :, 1]
    valid = np.arange(v)[None, :] < k[:, None]
    pxc, pyc = px[:, None], py[:, None]
    outside = np.any(valid & ((y1 - y0) * (pxc - x0) - (x1 - x0) * (pyc - y0) > 0.0), axis=1)
    ex, ey = x1 - x0, y1 - y0
    ee = ex * ex + ey * ey
    t = np.divide((pxc - x0) * ex + (pyc - y0) * ey, ee, out=np.zeros_like(ee), where=ee > 0.0)
    t = np.where(t < 0.0, 0.0, np.where(t > 1.0, 1.0, t))
    cx, cy = x0 + t * ex, y0 + t * ey
    e2 = np.where(valid, (pxc - cx) ** 2 + (pyc - cy) ** 2, np.inf)
    i = np.argmin(e2, axis=1)[:, None]
    d = np.sqrt(np.take_along_axis(e2, i, axis=1)[:, 0])
    return (outside, d, np.take_along_axis(cx, i, axis=1)[:, 0],
            np.take_along_axis(cy, i, axis=1)[:, 0])


def _segment_point(seg: FloatArray, q: FloatArray) -> tuple[FloatArray, ...]:
    """:func:`.analytic.core_distance` of segments seg (P, >=2, 2) and points q (P, 2): the
    separating test (the segment's two normals), then the vertex-vertex pass and the projection
    onto the segment, first minimum winning: (d, ax, ay, bx, by, nx, ny, ok)."""
    a0x, a0y, a1x, a1y = seg[:, 0, 0], seg[:, 0, 1], seg[:, 1, 0], seg[:, 1, 1]
    qx, qy = q[:, 0], q[:, 1]
    ux, uy = a1y - a0y, a0x - a1x
    vx, vy = a0y - a1y, a1x - a0x
    sep = ((qx * ux + qy * uy > a0x * ux + a0y * uy)
           | (qx * vx + qy * vy > a1x * vx + a1y * vy))
    d0 = (a0x - qx) ** 2 + (a0y - qy) ** 2
    d1 = (a1x - qx) ** 2 + (a1y - qy) ** 2
    ex, ey = a1x - a0x, a1y - a0y
    ee = ex * ex + ey * ey
    inv = np.divide(1.0, ee, out=np.zeros_like(ee), where=ee > 0.0)
    u = ((qx - a0x) * ex + (qy - a0y) * ey) * inv
    cx = np.where(u <= 0.0, a0x, np.where(u >= 1.0, a1x, a0x + u * ex))
    cy = np.where(u <= 0.0, a0y, np.where(u >= 1.0, a1y, a0y + u * ey))
    dp = (qx - cx) ** 2 + (qy - cy) ** 2
    one = d1 < d0
    best = np.where(one, d1, d0)
    proj = dp < best
    ax = np.where(proj, cx, np.where(one, a1x, a0x))
    ay = np.where(proj, cy, np.where(one, a1y, a0y))
    d = np.sqrt(np.where(proj, dp, best))
    good = sep & (d > _TOUCH)
    safe = np.where(good, d, 1.0)
    return d, ax, ay, qx, qy, (ax - qx) / safe, (ay - qy) / safe, good


def _core_distances(a: Prisms, b: Prisms) -> tuple[FloatArray, ...]:
    """(d, ax, ay, bx, by, nx, ny, ok) of :func:`.analytic.core_distance` for every pair; ``ok``
    False where the scalar code must decide (touching or penetrating cores)."""
    p = len(a)
    ka, kb = a.count, b.count
    out = np.zeros((7, p))
    ok = np.zeros(p, dtype=bool)
    pp = (ka == 1) & (kb == 1)
    pg = (ka == 1) & (kb >= 3)
    gp = (kb == 1) & (ka >= 3)
    sp = (ka == 2) & (kb == 1)
    gen = ~(pp | pg | gp | sp)
    if sp.any():  # segment-point (capsule link vs cylinder)
        d, ax, ay, bx, by, nx, ny, good = _segment_point(a.verts[sp], b.verts[sp, 0])
        out[:, sp] = (d, ax, ay, bx, by, nx, ny)
        ok[sp] = good
    if pp.any():  # point-point (cylinder-cylinder)
        ax, ay = a.verts[pp, 0, 0], a.verts[pp, 0, 1]
        bx, by = b.verts[pp, 0, 0], b.verts[pp, 0, 1]
        d = np.hypot(ax - bx, ay - by)
        far = d > _TOUCH
        safe = np.where(far, d, 1.0)
        out[:, pp] = (d, ax, ay, bx, by, np.where(far, (ax - bx) / safe, 1.0),
                      np.where(far, (ay - by) / safe, 0.0))
        ok[pp] = True
    for sel, point, poly, sign in ((pg, a, b, 1.0), (gp, b, a, -1.0)):
        if not sel.any():
            continue
        px, py = point.verts[sel, 0, 0], point.verts[sel, 0, 1]
        outside, d, wx, wy = _point_polygon(px, py, poly.verts[sel], poly.count[sel])
        good = outside & (d > _TOUCH)
        safe = np.where(good, d, 1.0)
        nx, ny = sign * (px - wx) / safe, sign * (py - wy) / safe
        if sign > 0:
            out[:, sel] = (d, px, py, wx, wy, nx, ny)
        else:
            out[:, sel] = (d, wx, wy, px, py, nx, ny)
        ok[sel] = good
    if gen.any():
        av, bv = a.verts[gen], b.verts[gen]
        kag, kbg = ka[gen], kb[gen]
        d, ax, ay, bx, by = _closest_disjoint(av, kag, bv, kbg)
        good = _separated(av, kag, bv, kbg) & (d > _TOUCH)
        safe = np.where(good, d, 1.0)
        out[:, gen] = (d, ax, ay, bx, by, (ax - bx) / safe, (ay - by) / safe)
        ok[gen] = good
    return (*out, ok)


def prism_distances(a: Prisms, b: Prisms, skip_vertical: bool = False) -> PairDistances:
    """:func:`.analytic.prism_distance` of the pairs (a[k], b[k]), k = 0..P-1 (module docstring).

    With ``skip_vertical``, pairs whose footprints overlap with a vertical gap (the distance is
    the gap, the normal vertical) get no witness points (NaN) instead of the scalar code's point
    of the footprints' overlap."""
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        # (pairs the arrays cannot decide carry inf / NaN until the scalar code replaces them)
        return _prism_distances(a, b, skip_vertical)


def _prism_distances(a: Prisms, b: Prisms, skip_vertical: bool) -> PairDistances:
    p = len(a)
    d, ax, ay, bx, by, nx, ny, ok = _core_distances(a, b)
    ra, rb = a.r, b.r
    d2 = d - ra - rb
    ax, ay = ax - ra * nx, ay - ra * ny
    bx, by = bx + rb * nx, by + rb * ny
    up = (a.z0 + a.z1) >= (b.z0 + b.z1)
    g = np.where(up, a.z0 - b.z1, b.z0 - a.z1)
    horiz = (g <= 0.0) & (d2 >= g)
    diag = ~horiz & (d2 > 0.0) & (g > 0.0)
    vert = ~horiz & ~diag
    za, zb = np.where(up, a.z0, a.z1), np.where(up, b.z1, b.z0)
    sz = np.where(up, 1.0, -1.0)
    zm = 0.5 * (np.maximum(a.z0, b.z0) + np.minimum(a.z1, b.z1))
    dd = np.hypot(d2, g)
    safe = np.where(diag, dd, 1.0)
    dist = np.where(horiz, d2, np.where(diag, dd, g))
    n = np.empty((p, 3))
    n[:, 0] = np.where(horiz, nx, np.where(diag, d2 * nx / safe, 0.0))
    n[:, 1] = np.where(horiz, ny, np.where(diag, d2 * ny / safe, 0.0))
    n[:, 2] = np.where(horiz, 0.0, np.where(diag, sz * g / safe, sz))
    pa = np.empty((p, 3))
    pb = np.empty((p, 3))
    pa[:, 0], pa[:, 1], pa[:, 2] = ax, ay, np.where(horiz, zm, za)
    pb[:, 0], pb[:, 1], pb[:, 2] = bx, by, np.where(horiz, zm, zb)
    pa[vert] = np.nan
    pb[vert] = np.nan
    sa, sb = a.s, b.s
    dist = dist - (sa + sb)
    pa -= sa[:, None] * n
    pb += sb[:, None] * n
    scalar = ~ok | (vert if not skip_vertical else np.zeros(p, dtype=bool))
    vertical = vert & ok & skip_vertical
    for k in np.flatnonzero(scalar):
        dk, pak, pbk, nk = prism_distance(*a.as_tuple(k), *b.as_tuple(k))
        dist[k], pa[k], pb[k], n[k] = dk, pak, pbk, nk
        vertical[k] = skip_vertical and nk[0] == 0.0 and nk[1] == 0.0
    return PairDistances(dist, pa, pb, n, vertical, scalar)


# ---------------------------------------------------------------------------------- the world
_KNOWN_OBSTACLES = (CylinderObstacle, BoxObstacle, PolygonObstacle)
_RECT = ((0.5, -0.5), (0.5, 0.5), (-0.5, 0.5), (-0.5, -0.5))  # rectangle()'s corner order


def _rectangles(cx: FloatArray, cy: FloatArray, length: Any, width: Any,
                yaw: Any) -> FloatArray:
    """:func:`.shapes.rectangle` for arrays of centres (and yaws): (..., 4, 2)."""
    if np.ndim(yaw) == 0:  # one yaw: the scalar code's math.cos / math.sin
        c, s = math.cos(float(yaw)), math.sin(float(yaw))
    else:
        c, s = np.cos(yaw), np.sin(yaw)
    hl, hw = 0.5 * np.asarray(length, dtype=float), 0.5 * np.asarray(width, dtype=float)
    out = np.empty(np.shape(cx) + (4, 2))
    for j, (fu, fv) in enumerate(_RECT):
        u, v = hl * (2 * fu), hw * (2 * fv)  # +-hl, +-hw exactly
        out[..., j, 0] = cx + c * u - s * v
        out[..., j, 1] = cy + s * u + c * v
    return out


@dataclass
class BatchClearances:
    """Clearances of several configurations at once (what :meth:`World.clearances` returns per
    configuration, stacked): ``stage`` (P,) which configuration, ``body`` (P,) the body index in
    ``World.bodies``, ``other`` (P,) the obstacle (or the other robot for platform pairs),
    ``is_robot_pair`` (P,), ``distance`` (P,) [m], ``p_body`` (P, 3), ``normal`` (P, 3) and
    ``grad_q`` (P, 5N). Ordered by configuration, then as :meth:`World.clearances` orders them.
    ``vertical`` marks pairs whose normal is vertical (zero gradient; no witness points with
    ``skip_vertical``)."""

    stage: IntArray
    body: IntArray
    other: IntArray
    is_robot_pair: BoolArray
    distance: FloatArray
    p_body: FloatArray
    normal: FloatArray
    grad_q: FloatArray
    vertical: BoolArray


class WorldArrays:
    """A :class:`~.world.World`'s bodies and obstacles as prism arrays, queried for many
    configurations at once: :meth:`clearances` is :meth:`World.clearances` with a cut-off and
    gradients over M configurations and times in one vectorised call.

    ``supported`` is False when some obstacle is not a cylinder, box or polygon (then use the
    world's own per-pair queries)."""

    def __init__(self, world: Any) -> None:
        self.world = world
        team = world.team
        self.n = int(team.n_robots)
        self.l1 = np.asarray(team.l1, dtype=float)
        self.l2 = np.asarray(team.l2, dtype=float)
        geo = world.geometry
        self.bodies: list[tuple[str, int]] = list(world.bodies)
        #: per body: its kind and robot (-1: the object)
        self.bodies_kind = np.array([k for k, _ in self.bodies], dtype="<U8")
        self.bodies_robot = np.array([i for _, i in self.bodies], dtype=np.int64)
        self.supported = all(isinstance(o, _KNOWN_OBSTACLES) for o in world.obstacles)
        nb = len(self.bodies)
        robots = geo.robots
        # per body: core size, disc radius, heights, ball radius, bounding radius
        count = np.zeros(nb, dtype=np.int64)
        r = np.zeros(nb)
        z0 = np.zeros(nb)
        z1 = np.zeros(nb)
        s = np.zeros(nb)
        rad = np.zeros(nb)
        for b, (kind, i) in enumerate(self.bodies):
            if kind == "object":
                og = geo.object
                box = og.shape != "cylinder"
                count[b], r[b] = (4, 0.0) if box else (1, og.radius)
                z0[b], z1[b] = og.bottom, og.top
                rad[b] = 0.5 * math.hypot(*og.size) if box else og.radius
                continue
            rg = robots[i]
            if kind == "platform":
                box = rg.platform_shape != "cylinder"
                count[b], r[b] = (4, 0.0) if box else (1, rg.platform_radius)
                z0[b], z1[b] = 0.0, rg.platform_height
                rad[b] = 0.5 * math.hypot(*rg.platform_size) if box else rg.platform_radius
                continue
            ll = float(self.l1[i] if kind == "link1" else self.l2[i])
            h, lr = rg.arm_height, rg.link_radius
            if rg.link_shape == "capsule":
                count[b], z0[b], z1[b], s[b] = 2, h, h, lr
                rad[b] = 0.5 * ll
            else:
                count[b], z0[b], z1[b] = 4, h - lr, h + lr
                rad[b] = math.hypot(0.5 * ll, lr)
        self.count, self.r, self.z0, self.z1, self.s = count, r, z0, z1, s
        self.radius = rad * (1.0 + 1e-12) + 1e-12
        self.v_body = int(count.max()) if nb else 1
        self.platforms = [b for b, (kind, _) in enumerate(self.bodies) if kind == "platform"]
        self.platform_pairs = [(u, v) for u in range(self.n) for v in range(u + 1, self.n)]
        # obstacles: vertex templates exactly as their footprint(t) computes them
        obs = world.obstacles
        self.n_obs = len(obs)
        self.o_count = np.array([len(o.footprint(0.0)[0]) for o in obs], dtype=np.int64)
        self.v_obs = int(self.o_count.max()) if self.n_obs else 1
        self.o_r = np.array([o.footprint(0.0)[1] for o in obs], dtype=float)
        self.o_z0 = np.array([o.bottom for o in obs], dtype=float)
        self.o_z1 = np.array([o.top for o in obs], dtype=float)
        self.o_vel = np.array([o.velocity for o in obs], dtype=float).reshape(self.n_obs, 2)
        self.o_moving = np.any(self.o_vel != 0.0, axis=1)
        static = np.zeros((self.n_obs, self.v_obs, 2))
        for k, o in enumerate(obs):
            core = o.footprint(0.0)[0]
            static[k, : len(core)] = np.asarray(core, dtype=float)
        self.o_static = static
        centre = np.array([static[k, : self.o_count[k]].mean(axis=0) for k in range(self.n_obs)])
        self.o_centre0 = centre.reshape(self.n_obs, 2)
        self.o_radius = np.array(
            [np.max(np.hypot(*(static[k, : self.o_count[k]] - centre[k]).T)) + self.o_r[k]
             for k in range(self.n_obs)]).reshape(self.n_obs) * (1.0 + 1e-12) + 1e-12

    # ------------------------------------------------------------------ configurations
    def body_expr(self, q: Any) -> tuple[Any, Any, Any]:
        """CasADi expressions of the bodies at configuration ``q`` (SX, 5N): the core vertices
        (B * V * 2, body-major, padded with zeros), the kinematics (N * 6: platform centre,
        elbow, end-effector per robot) and the bounding-circle centres (B * 2), computed as
        ``World.body_prisms`` computes them (same operations; libm's cos / sin)."""
        import casadi as ca

        n, v = self.n, self.v_body
        verts: list[Any] = [0.0] * (len(self.bodies) * v * 2)
        cen: list[Any] = [0.0] * (len(self.bodies) * 2)
        kin: list[Any] = []
        pts = []
        for i in range(n):
            x, y, phi, al, be = (q[DOF_PER_ROBOT * i + k] for k in range(DOF_PER_ROBOT))
            a1 = phi + al
            a2 = a1 + be
            ex, ey = x + self.l1[i] * ca.cos(a1), y + self.l1[i] * ca.sin(a1)
            px, py = ex + self.l2[i] * ca.cos(a2), ey + self.l2[i] * ca.sin(a2)
            pts.append(((x, y), (ex, ey), (px, py), phi, a1, a2))
            kin += [x, y, ex, ey, px, py]

        def put(b: int, core: list, centre: tuple) -> None:
            for j, (cx, cy) in enumerate(core):
                verts[(b * v + j) * 2] = cx
                verts[(b * v + j) * 2 + 1] = cy
            cen[2 * b], cen[2 * b + 1] = centre

        geo = self.world.geometry
        for b, (kind, i) in enumerate(self.bodies):
            if kind == "object":
                og = geo.object
                sx: Any = 0.0
                sy: Any = 0.0
                for j in range(n):  # the scalar code's summation order
                    sx = sx + pts[j][2][0]
                    sy = sy + pts[j][2][1]
                pc = (sx / n, sy / n)
                put(b, [pc] if og.shape == "cylinder" else
                    _rectangle_expr(pc, og.size[0], og.size[1], math.cos(og.yaw),
                                    math.sin(og.yaw)), pc)
                continue
            rg = geo.robots[i]
            c, e, ee, phi, a1, a2 = pts[i]
            if kind == "platform":
                if rg.platform_shape == "cylinder":
                    put(b, [c], c)
                else:
                    put(b, _rectangle_expr(c, rg.platform_size[0], rg.platform_size[1],
                                           ca.cos(phi), ca.sin(phi)), c)
                continue
            p0, p1, ang, ll = (c, e, a1, self.l1[i]) if kind == "link1" else (e, ee, a2, self.l2[i])
            mid = (0.5 * (p0[0] + p1[0]), 0.5 * (p0[1] + p1[1]))
            if rg.link_shape == "capsule":
                put(b, [p0, p1], mid)
            else:
                put(b, _rectangle_expr(mid, float(ll), 2 * rg.link_radius, ca.cos(ang),
                                       ca.sin(ang)), mid)
        return ca.vertcat(*verts), ca.vertcat(*kin), ca.vertcat(*cen)

    def _bodies_fn(self, m: int) -> Any:
        """:meth:`body_expr` as a numeric function mapped over m configurations."""
        cache = self.__dict__.setdefault("_fns", {})
        fn = cache.get(m)
        if fn is None:
            import casadi as ca

            from ..team import NumericFunction

            if len(cache) > 8:
                cache.clear()
            q = ca.SX.sym("q", DOF_PER_ROBOT * self.n)
            one = ca.Function("bodies", [q], list(self.body_expr(q)))
            fn = cache[m] = NumericFunction(one.map(m))
        return fn

    def evaluate_bodies(self, qq: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(cores (M, B, V, 2), kinematics (M, N, 3, 2), centres (M, B, 2)) at configurations
        qq (M, 5N): :meth:`body_expr` evaluated for all of them in one call."""
        qq = np.asarray(qq, dtype=float).reshape(-1, DOF_PER_ROBOT * self.n)
        m = qq.shape[0]
        verts, kin, cen = self._bodies_fn(m).call_all(qq.T)
        return self.unpack(verts, kin, cen, m)

    def unpack(self, verts: FloatArray, kin: FloatArray, cen: FloatArray,
               m: int) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Reshape the outputs of :meth:`body_expr` mapped over m points (each (len, m))."""
        nb = len(self.bodies)
        return (verts.reshape(nb, self.v_body, 2, m).transpose(3, 0, 1, 2),
                kin.reshape(self.n, 3, 2, m).transpose(3, 0, 1, 2),
                cen.reshape(nb, 2, m).transpose(2, 0, 1))

    def obstacle_cores(self, times: FloatArray) -> FloatArray:
        """(M, O, V, 2) the obstacles' core vertices at times (M,) [s], exactly as their
        ``footprint(t)`` computes them."""
        m = times.shape[0]
        if not self.o_moving.any():
            return np.broadcast_to(self.o_static, (m,) + self.o_static.shape)
        out = np.repeat(self.o_static[None], m, axis=0)
        for k in np.flatnonzero(self.o_moving):
            o = self.world.obstacles[k]
            dx, dy = o.velocity[0] * times, o.velocity[1] * times
            if isinstance(o, CylinderObstacle):
                out[:, k, 0, 0], out[:, k, 0, 1] = o.center[0] + dx, o.center[1] + dy
            elif isinstance(o, BoxObstacle):
                out[:, k, :4] = _rectangles(o.center[0] + dx, o.center[1] + dy, o.size[0],
                                            o.size[1], o.yaw)
            else:
                kk = self.o_count[k]
                out[:, k, :kk, 0] = self.o_static[k, :kk, 0][None, :] + dx[:, None]
                out[:, k, :kk, 1] = self.o_static[k, :kk, 1][None, :] + dy[:, None]
        return out

    def _body_prisms(self, cores: FloatArray, m_idx: IntArray, b_idx: IntArray) -> Prisms:
        return Prisms(cores[m_idx, b_idx], self.count[b_idx], self.r[b_idx], self.z0[b_idx],
                      self.z1[b_idx], self.s[b_idx])

    # ------------------------------------------------------------------ the query
    def clearances(
        self,
        qq: FloatArray | None,
        times: FloatArray,
        cutoff: float,
        platform_pairs: bool = True,
        skip_vertical: bool = True,
        bodies: tuple[FloatArray, FloatArray, FloatArray] | None = None,
    ) -> BatchClearances:
        """Every pair closer than ``cutoff`` [m] at each configuration ``qq[m]`` (M, 5N) and time
        ``times[m]`` [s], with q-gradients: :meth:`World.clearances` (``gradients=True``) of each
        configuration, stacked. Platform pairs only if the world has them and
        ``platform_pairs``. ``bodies`` may pass :meth:`evaluate_bodies` of ``qq`` when the caller
        has it already (then ``qq`` may be None)."""
        times = np.asarray(times, dtype=float).reshape(-1)
        m = times.shape[0]
        if bodies is None:
            assert qq is not None
            bodies = self.evaluate_bodies(qq)
        cores, kin, centres = bodies
        lim = float(cutoff) + 1e-9
        parts: list[tuple] = []
        if self.n_obs and m:
            if self.o_moving.any():
                ocen = self.o_centre0[None] + self.o_vel[None] * times[:, None, None]
            else:
                ocen = np.broadcast_to(self.o_centre0, (m, self.n_obs, 2))
            # lower bound of every (configuration, body, obstacle) pair from the bounding
            # circles and the vertical gap, never above the exact distance:
            # max(|c_b - c_o| - R_b - R_o, gap) - s_b < cutoff
            thr, vok = self._thresholds(lim)
            near = np.hypot(centres[:, :, None, 0] - ocen[:, None, :, 0],
                            centres[:, :, None, 1] - ocen[:, None, :, 1]) < thr
            mi, bi, oi = np.nonzero(near & vok)
            if mi.size:
                oc = self.obstacle_cores(times)
                a = self._body_prisms(cores, mi, bi)
                bp = Prisms(oc[mi, oi], self.o_count[oi], self.o_r[oi], self.o_z0[oi],
                            self.o_z1[oi], np.zeros(mi.size))
                res = prism_distances(a, bp, skip_vertical)
                keep = np.flatnonzero(res.distance < cutoff)
                parts.append((mi[keep], bi[keep], oi[keep], np.zeros(keep.size, bool),
                              res.distance[keep], res.p_a[keep], res.p_b[keep],
                              res.normal[keep], res.vertical[keep], np.full(keep.size, -1)))
        if platform_pairs and self.world.platform_pairs and self.platform_pairs and m:
            pu, pv, bu, bv, rsum = self._pair_arrays
            c = kin[:, :, 0]
            dxy = np.hypot(c[:, pu, 0] - c[:, pv, 0], c[:, pu, 1] - c[:, pv, 1])
            mi, ji = np.nonzero(dxy < lim + rsum)
            if mi.size:
                a = self._body_prisms(cores, mi, bu[ji])
                bp = self._body_prisms(cores, mi, bv[ji])
                res = prism_distances(a, bp, skip_vertical)
                keep = np.flatnonzero(res.distance < cutoff)
                parts.append((mi[keep], bu[ji][keep], pv[ji][keep], np.ones(keep.size, bool),
                              res.distance[keep], res.p_a[keep], res.p_b[keep],
                              res.normal[keep], res.vertical[keep], bv[ji][keep]))
        if not parts:
            z = np.zeros(0, dtype=np.int64)
            return BatchClearances(z, z, z, np.zeros(0, bool), np.zeros(0), np.zeros((0, 3)),
                                   np.zeros((0, 3)), np.zeros((0, DOF_PER_ROBOT * self.n)),
                                   np.zeros(0, bool))
        if len(parts) == 1:
            st, body, other, robot_pair, dist, pa, pb, nrm, vert, body2 = parts[0]
        else:
            cols = [np.concatenate([p[j] for p in parts]) for j in range(10)]
            order = np.argsort(cols[0], kind="stable")  # by configuration; obstacle pairs first
            st, body, other, robot_pair, dist, pa, pb, nrm, vert, body2 = (x[order] for x in cols)
        grad = self._gradients(kin, st, body, pa, nrm, 1.0)
        if robot_pair.any():
            sel = np.flatnonzero(robot_pair)
            grad[sel] += self._gradients(kin, st[sel], body2[sel], pb[sel], nrm[sel], -1.0)
        return BatchClearances(st, body, other, robot_pair, dist, pa, nrm, grad, vert)

    def _thresholds(self, lim: float) -> tuple[FloatArray, BoolArray]:
        """(B, O) bounding-circle thresholds lim + R_b + R_o + s_b and the vertical test
        gap - s_b < lim of every (body, obstacle) pair."""
        hit = self.__dict__.get("_thr")
        if hit is None or hit[0] != lim:
            gap = np.maximum(self.o_z0[None, :] - self.z1[:, None],
                             self.z0[:, None] - self.o_z1[None, :])
            thr = lim + self.radius[:, None] + self.o_radius[None, :] + self.s[:, None]
            hit = self._thr = (lim, thr, gap - self.s[:, None] < lim)
        return hit[1], hit[2]

    @functools.cached_property
    def _pair_arrays(self) -> tuple[IntArray, IntArray, IntArray, IntArray, FloatArray]:
        pu = np.array([u for u, _ in self.platform_pairs], dtype=np.int64)
        pv = np.array([v for _, v in self.platform_pairs], dtype=np.int64)
        plat = np.array(self.platforms, dtype=np.int64)
        bu, bv = plat[pu], plat[pv]
        return pu, pv, bu, bv, self.radius[bu] + self.radius[bv]

    def _gradients(self, kin: tuple, st: IntArray, body: IntArray, p: FloatArray,
                   nrm: FloatArray, sign: float) -> FloatArray:
        """sign * n^T J_p per pair (P, 5N): ``World._grad_row`` over arrays."""
        c, e, ee = kin[:, :, 0], kin[:, :, 1], kin[:, :, 2]
        n = self.n
        g = np.zeros((st.size, DOF_PER_ROBOT * n))
        if not st.size:
            return g
        nx, ny = nrm[:, 0], nrm[:, 1]
        flat = (nx == 0.0) & (ny == 0.0)
        kinds = self.bodies_kind[body]
        robot = self.bodies_robot[body]
        rows = np.arange(st.size)
        is_obj = kinds == "object"
        sel = np.flatnonzero(~is_obj & ~flat)
        if sel.size:
            i = robot[sel]
            cc = c[st[sel], i]
            px, py = p[sel, 0], p[sel, 1]
            rc = -nx[sel] * (py - cc[:, 1]) + ny[sel] * (px - cc[:, 0])
            base = DOF_PER_ROBOT * i
            r = rows[sel]
            g[r, base] = sign * nx[sel]
            g[r, base + 1] = sign * ny[sel]
            g[r, base + 2] = sign * rc
            arm = kinds[sel] != "platform"
            g[r[arm], base[arm] + 3] = sign * rc[arm]
            l2 = kinds[sel] == "link2"
            if l2.any():
                s2 = sel[l2]
                el = e[st[s2], robot[s2]]
                g[rows[s2], DOF_PER_ROBOT * robot[s2] + 4] = sign * (
                    -nx[s2] * (p[s2, 1] - el[:, 1]) + ny[s2] * (p[s2, 0] - el[:, 0]))
        sel = np.flatnonzero(is_obj & ~flat)
        if sel.size:
            w = sign / n
            mx, my = nx[sel], ny[sel]
            for j in range(n):
                cj, ej, eej = c[st[sel], j], e[st[sel], j], ee[st[sel], j]
                rc = -mx * (eej[:, 1] - cj[:, 1]) + my * (eej[:, 0] - cj[:, 0])
                b = DOF_PER_ROBOT * j
                r = rows[sel]
                g[r, b] = w * mx
                g[r, b + 1] = w * my
                g[r, b + 2] = w * rc
                g[r, b + 3] = w * rc
                g[r, b + 4] = w * (-mx * (eej[:, 1] - ej[:, 1]) + my * (eej[:, 0] - ej[:, 0]))
        return g


def _rectangle_expr(centre: tuple, length: float, width: float, c: Any, s: Any) -> list:
    """:func:`.shapes.rectangle` with cos / sin of the yaw given (CasADi or floats)."""
    hl, hw = 0.5 * length, 0.5 * width
    cx, cy = centre
    return [(cx + c * u - s * v, cy + s * u + c * v)
            for u, v in ((hl, -hw), (hl, hw), (-hl, hw), (-hl, -hw))]
