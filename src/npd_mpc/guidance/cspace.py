"""Configuration-space obstacles of the object centre p_c (shapely polygons).

p_c is in collision with obstacle ``O`` (clearance below ``m``) when some body ``B`` of the
footprint, placed at ``p_c + B``, comes within ``m`` of ``O``. Bodies and obstacles are rounded
prisms (:mod:`npd_mpc.geometry.analytic`): core ⊕ disc, times a height interval, plus a ball. For a
body whose height interval (widened by its ball) overlaps the obstacle's within the clearance, the
3-D distance is at least ``m`` exactly when the 2-D footprints are at least

    need = s + m                    (heights overlap, s the ball radius), or
    need = sqrt((s + m)^2 - g^2)    (vertical gap 0 < g < s + m)

apart (the same split as :func:`~npd_mpc.geometry.analytic.prism_distance`); bodies with
``g >= s + m`` can never touch the obstacle (a low obstacle only blocks the platforms). The
C-obstacle of that pair is the convex set ``(core_O ⊕ -hull(B)) ⊕ D(r_O + r_B + need)`` (a
*piece*); the static C-obstacles are the union of their pieces, with free gaps narrower than
``closing`` between two components filled (morphological closing of those components). A moving
obstacle is first swept over the look-ahead window (its core and its translate by ``v *
lookahead``, convex hull) in its own frame, and its C-obstacle is the convex hull of its pieces:
built once, translated to the query time. Edges are tested against the small convex pieces (and
the closing's fills), not the union, which keeps every shapely predicate cheap.

Why shapely 2 (GEOS): exact convex hulls, buffers, unions and vectorised predicates on arrays of
geometries with an STRtree, all in C and well maintained (the reference implementation behind
PostGIS / QGIS); scipy's ConvexHull or a grid distance field would be hand-wiring what GEOS does
exactly, and a grid loses the thin passages the formation can just pass.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import shapely
from numpy.typing import NDArray

from ..geometry.shapes import Obstacle

if TYPE_CHECKING:  # pragma: no cover
    from ..geometry.mesh import MeshObstacle
from .footprint import Footprint
from .graph import corner_cones

FloatArray = NDArray[np.float64]

#: Edges are tested against the C-obstacles shrunk by this much [m], so a route may touch a
#: C-obstacle's boundary (the shortest routes do, at their corners) but not cross it.
EDGE_EPS = 1e-6

__all__ = ["CObstacles", "Pieces", "clearance_need", "dilate"]


def clearance_need(z0: float, z1: float, ball: float, bottom: float, top: float,
                   clearance: float) -> float | None:
    """Footprint distance [m] a body (z in [z0, z1], ball radius ``ball``) must keep from an
    obstacle (z in [bottom, top]) for a 3-D clearance of at least ``clearance``; None if the
    heights alone keep them that far apart."""
    g = max(bottom - z1, z0 - top)
    s = ball + clearance
    if g <= 0.0:
        return s
    if g < s:
        return math.sqrt(s * s - g * g)
    return None


def _circumscribed(radius: Any, arc_segments: int) -> Any:
    """Buffer distance whose polygonal arcs (``arc_segments`` per quarter circle, vertices on the
    circle) enclose the true circle of ``radius`` (only positive radii are enlarged)."""
    f = 1.0 / math.cos(math.pi / (4.0 * arc_segments))
    r = np.asarray(radius, dtype=float)
    return np.where(r > 0.0, r * f, r)


@dataclass
class Pieces:
    """Convex C-obstacle pieces (shapely polygons, ``polys``) and the obstacle each belongs to."""

    polys: Any
    owner: NDArray[np.int64]

    def of(self, o: int) -> Any:
        """The pieces of obstacle ``o``."""
        return self.polys[self.owner == o]


def dilate(
    footprint: Footprint,
    obstacles: Sequence[Obstacle | MeshObstacle],
    clearance: float,
    *,
    lookahead: float,
    arc_segments: int,
    orientation: float = 0.0,
) -> Pieces:
    """The C-obstacle pieces of every (body, obstacle) pair that heights allow to touch, for a
    3-D clearance ``clearance`` [m]; moving obstacles swept over ``lookahead`` [s] from t = 0.
    The polygons of round pieces (a point dilated) have a vertex at angle ``orientation``
    [rad] (the travel heading: the pieces then turn with the scenario)."""
    coords: list[FloatArray] = []
    owners: list[int] = []
    radii: list[float] = []
    for o, ob in enumerate(obstacles):
        core, r_o = ob.footprint(0.0)
        c = np.asarray(core, dtype=float).reshape(-1, 2)
        if ob.velocity != (0.0, 0.0) and lookahead > 0.0:
            c = np.concatenate([c, c + np.asarray(ob.velocity) * lookahead])
        for body in footprint.bodies:
            need = clearance_need(body.z0, body.z1, body.ball, ob.bottom, ob.top, clearance)
            if need is None:
                continue
            coords.append((c[:, None, :] - body.points[None, :, :]).reshape(-1, 2))
            owners.append(o)
            radii.append(r_o + body.radius + need)
    if not coords:
        return Pieces(np.empty(0, dtype=object), np.empty(0, dtype=np.int64))
    sizes = [len(c) for c in coords]
    pts = shapely.multipoints(np.concatenate(coords),
                              indices=np.repeat(np.arange(len(sizes)), sizes))
    hulls = shapely.convex_hull(pts)
    dist = _circumscribed(radii, arc_segments)
    polys = shapely.buffer(hulls, dist, quad_segs=arc_segments)
    # GEOS starts the circle of a point at angle 0: start it at the travel heading instead, so
    # that the result turns with the scenario (and is mirror-symmetric about the travel line),
    # and every heading range gives the same polygon (nested C-obstacles)
    dots = np.flatnonzero(shapely.get_type_id(hulls) == 0)
    if len(dots):
        k = 4 * arc_segments
        ang = orientation + 2.0 * math.pi * np.arange(k) / k
        ring = np.stack([np.cos(ang), np.sin(ang)], axis=1)
        xy = shapely.get_coordinates(hulls[dots])
        polys[dots] = shapely.polygons(xy[:, None, :] + dist[dots, None, None] * ring[None])
    keep = ~shapely.is_empty(polys)
    return Pieces(polys[keep], np.asarray(owners, dtype=np.int64)[keep])


def _close(parts: list[Any], closing: float, arc_segments: int) -> tuple[list[Any], list[Any]]:
    """Merge the components closer than ``closing`` [m] to each other by a morphological closing
    of each such group; returns the new components and the fills that were added."""
    if closing <= 0.0 or len(parts) < 2:
        return parts, []
    tree = shapely.STRtree(parts)
    a, b = tree.query(parts, predicate="dwithin", distance=closing)
    root = list(range(len(parts)))

    def find(k: int) -> int:
        while root[k] != k:
            root[k] = root[root[k]]
            k = root[k]
        return k

    for i, j in zip(a.tolist(), b.tolist()):
        if i != j:
            root[find(i)] = find(j)
    groups: dict[int, list[int]] = {}
    for k in range(len(parts)):
        groups.setdefault(find(k), []).append(k)
    out: list[Any] = []
    fills: list[Any] = []
    r = 0.5 * closing
    for members in groups.values():
        if len(members) == 1:
            out.append(parts[members[0]])
            continue
        g = shapely.union_all([parts[k] for k in members])
        closed = shapely.buffer(shapely.buffer(g, r, quad_segs=arc_segments), -r,
                                quad_segs=arc_segments)
        fill = shapely.difference(closed, g)
        merged = shapely.union(closed, g)
        fills += [f for f in shapely.get_parts(fill) if f.area > 0.0]
        out += [m for m in shapely.get_parts(merged) if m.area > 0.0]
    return out, fills


@dataclass
class CObstacles:
    """Disjoint C-obstacle components with their corners, ready for routing.

    ``parts``: the components (shapely polygons); ``owners``: per part the obstacle indices it
    contains; ``nodes`` (V, 2): the convex corners of every ring (where a shortest path may
    bend), with ``cones`` (V, 4) their unit incoming and outgoing edge directions
    (:func:`~.graph.corner_cones`); ``pieces``: convex pieces (and fills) whose union is the
    parts, shrunk by :data:`EDGE_EPS`, in an STRtree for the edge tests.
    """

    parts: Any
    owners: list[tuple[int, ...]]
    nodes: FloatArray
    cones: FloatArray
    pieces: Any = field(repr=False)
    tree: Any = field(repr=False)
    parts_tree: Any = field(repr=False)

    @classmethod
    def build(cls, parts: Sequence[Any], owners: list[tuple[int, ...]], pieces: Any
              ) -> CObstacles:
        """From the components, their owners and the (unshrunk) pieces."""
        arr = np.asarray(list(parts), dtype=object)
        nodes, prev, nxt = convex_corners(arr)
        shrunk = shapely.buffer(np.asarray(list(pieces), dtype=object), -EDGE_EPS, quad_segs=1)
        shrunk = shrunk[~shapely.is_empty(shrunk)] if len(shrunk) else shrunk
        return cls(arr, owners, nodes, corner_cones(nodes, prev, nxt), shrunk,
                   shapely.STRtree(shrunk) if len(shrunk) else None,
                   shapely.STRtree(arr) if len(arr) else None)

    @classmethod
    def static(cls, pieces: Pieces, closing: float, arc_segments: int) -> CObstacles:
        """The union of ``pieces``, components closer than ``closing`` [m] closed together."""
        if not len(pieces.polys):
            return cls.build([], [], [])
        union = shapely.union_all(pieces.polys)
        parts = [p for p in shapely.get_parts(union) if p.area > 0.0]
        parts, fills = _close(parts, closing, arc_segments)
        owners: list[tuple[int, ...]] = [() for _ in parts]
        if parts:
            tree = shapely.STRtree(parts)
            k_piece, k_part = tree.query(shapely.point_on_surface(pieces.polys),
                                         predicate="intersects")
            found: dict[int, set[int]] = {}
            for a, b in zip(k_piece.tolist(), k_part.tolist()):
                found.setdefault(b, set()).add(int(pieces.owner[a]))
            owners = [tuple(sorted(found.get(k, ()))) for k in range(len(parts))]
        return cls.build(parts, owners, list(pieces.polys) + fills)

    @classmethod
    def hull(cls, pieces: Any, owner: int, orientation: float = 0.0, sides: int = 24
             ) -> CObstacles:
        """One convex component around ``pieces`` (a moving obstacle): the polygon of ``sides``
        supporting lines of their convex hull (normals every 2 pi / sides from ``orientation``
        [rad]), which contains the hull and has few corners to route around."""
        pts = shapely.get_coordinates(shapely.convex_hull(shapely.GeometryCollection(list(pieces))))
        h = circumscribed(pts, orientation, sides)
        return cls.build([h], [(owner,)], [h])

    def translated(self, offset: FloatArray) -> CObstacles:
        """The same components moved by ``offset`` (2,) [m] (moving obstacles)."""
        off = np.asarray(offset, dtype=float)
        parts = shapely.transform(self.parts, lambda xy: xy + off)
        pieces = shapely.transform(self.pieces, lambda xy: xy + off)
        return CObstacles(parts, self.owners, self.nodes + off, self.cones, pieces,
                          shapely.STRtree(pieces) if len(pieces) else None,
                          shapely.STRtree(parts) if len(parts) else None)

    def blocked(self, lines: Any) -> NDArray[np.bool_]:
        """(E,) True where a segment of ``lines`` (shapely LineStrings) enters the C-obstacles'
        interior (touching a boundary is allowed)."""
        out = np.zeros(len(lines), dtype=bool)
        if self.tree is not None and len(lines):
            out[self.tree.query(lines, predicate="intersects")[0]] = True
        return out


def circumscribed(points: FloatArray, orientation: float, sides: int) -> Any:
    """The convex polygon bounded by the ``sides`` supporting lines of ``points`` (M, 2) with
    outward normals at ``orientation + 2 pi k / sides``: it contains their convex hull and
    exceeds it by at most 1/cos(pi / sides) - 1 of its width."""
    ang = orientation + 2.0 * math.pi * np.arange(sides) / sides
    n = np.stack([np.cos(ang), np.sin(ang)], axis=1)  # (K, 2)
    h = (points @ n.T).max(axis=0)  # (K,) support values
    n2, h2 = np.roll(n, -1, axis=0), np.roll(h, -1)
    det = n[:, 0] * n2[:, 1] - n[:, 1] * n2[:, 0]
    x = (h * n2[:, 1] - h2 * n[:, 1]) / det
    y = (n[:, 0] * h2 - n2[:, 0] * h) / det
    return shapely.Polygon(np.stack([x, y], axis=1))


def convex_corners(parts: Any) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Convex corners of every ring of the polygons ``parts`` (the material on the left of the
    oriented ring and a strict left turn): positions, previous and next ring vertices."""
    rows: list[FloatArray] = []
    prevs: list[FloatArray] = []
    nexts: list[FloatArray] = []
    if len(parts):
        oriented = shapely.orient_polygons(parts, exterior_cw=False)
        for poly in oriented:
            for ring in [poly.exterior, *poly.interiors]:
                v = np.asarray(ring.coords)[:-1]
                if len(v) < 3:
                    continue
                a, b = np.roll(v, 1, axis=0), np.roll(v, -1, axis=0)
                e1, e2 = v - a, b - v
                cross = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
                scale = np.hypot(*e1.T) * np.hypot(*e2.T)
                keep = cross > 1e-9 * scale
                rows.append(v[keep])
                prevs.append(a[keep])
                nexts.append(b[keep])
    if not rows:
        z = np.empty((0, 2))
        return z, z.copy(), z.copy()
    return np.concatenate(rows), np.concatenate(prevs), np.concatenate(nexts)
