"""The C-obstacles and the routing graph of one heading range, and their state at a query time.

:class:`StaticPart` is built once per heading range (and arm posture): the footprint, the static
C-obstacles with their tangent graph, and each moving obstacle's swept C-obstacle in its own
frame. :meth:`StaticPart.at` gives the :class:`Scene` at a time: the moving C-obstacles translated,
the cached edges they cut removed, candidate edges to their corners added (checked lazily, when a
search first uses them). A scene answers the geometric questions of a search: which points are
inside, the free point of a segment, the edges from a start and a target, a shortest free path.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import shapely
from numpy.typing import NDArray

from ..geometry import World
from ..team import Team
from .cspace import CObstacles, dilate
from .footprint import Footprint
from .graph import Edges, Graph, bitangent_matrix, supports
from .homotopy import Frame
from .settings import GuidanceSettings

FloatArray = NDArray[np.float64]

#: A point inside a C-obstacle is moved this far beyond the nearest boundary point [m].
ESCAPE = 1e-3

__all__ = ["ESCAPE", "Scene", "StaticPart"]


@dataclass
class StaticPart:
    """What does not change while the arm postures stay put, for one heading range."""

    footprint: Footprint
    static: CObstacles
    moving: list[tuple[FloatArray, CObstacles]]  # (velocity, C-obstacle at t = 0) per obstacle
    edges: Edges
    edge_tree: Any  # STRtree of the edges' LineStrings (or None)
    ms: float  # wall time of the build [ms]

    @classmethod
    def build(cls, team: Team, world: World, q: FloatArray, heading: float,
              rng: tuple[float, float], clearance: float, settings: GuidanceSettings
              ) -> StaticPart:
        """For the formation at ``q``, travel headings ``heading + rng`` [rad], a 3-D
        ``clearance`` [m]."""
        t0 = time.perf_counter()
        st = settings
        fp = Footprint.build(team, world, q, heading + 0.5 * (rng[0] + rng[1]),
                             0.5 * (rng[1] - rng[0]), st.heading_tolerance)
        pieces = dilate(fp, world.obstacles, clearance, lookahead=st.lookahead,
                        arc_segments=st.arc_segments, orientation=heading)
        moves = np.array([world.obstacles[o].velocity != (0.0, 0.0)
                          for o in pieces.owner.tolist()], dtype=bool)
        fixed = dataclasses.replace(pieces, polys=pieces.polys[~moves], owner=pieces.owner[~moves])
        static = CObstacles.static(fixed, st.closing, st.arc_segments)
        moving = [(np.asarray(world.obstacles[o].velocity, dtype=float),
                   CObstacles.hull(pieces.of(o), o, heading))
                  for o in dict.fromkeys(pieces.owner[moves].tolist())]
        ok = bitangent_matrix(static.nodes, static.cones, static.nodes, static.cones)
        i, j = np.nonzero(np.triu(ok, 1))
        edges = Edges.valid(static.nodes, i, j, static.blocked)
        lines = shapely.linestrings(np.stack([static.nodes[edges.ij[:, 0]],
                                              static.nodes[edges.ij[:, 1]]], axis=1)) \
            if len(edges.w) else np.empty(0, dtype=object)
        tree = shapely.STRtree(lines) if len(lines) else None
        return cls(fp, static, moving, edges, tree, 1e3 * (time.perf_counter() - t0))

    def at(self, t: float) -> Scene:
        """The scene with the moving obstacles' C-obstacles for the window from ``t`` [s]."""
        moving = [c.translated(v * t) if t != 0.0 else c for v, c in self.moving]
        parts = list(self.static.parts)
        owners = list(self.static.owners)
        nodes = [self.static.nodes]
        cones = [self.static.cones]
        hulls: list[Any] = []
        for m in moving:
            parts += list(m.parts)
            owners += m.owners
            nodes.append(m.nodes)
            cones.append(m.cones)
            hulls += list(m.pieces)
        P = np.concatenate(nodes)
        C = np.concatenate(cones)
        mtree = shapely.STRtree(hulls) if hulls else None
        ptree = shapely.STRtree(parts) if parts else None
        scene = Scene(parts, owners, P, C, self.edges, Edges.empty(), self.static, mtree, ptree, t)
        if mtree is not None:
            keep = np.ones(len(self.edges.w), dtype=bool)
            if self.edge_tree is not None:
                keep[self.edge_tree.query(hulls, predicate="intersects")[1]] = False
            vs = len(self.static.nodes)
            ok = bitangent_matrix(P[vs:], C[vs:], P, C)
            ok &= np.arange(len(P))[None, :] < np.arange(vs, len(P))[:, None]
            ii, jj = np.nonzero(ok)
            scene.edges = self.edges.subset(keep)
            scene.extra = Edges.between(P, ii + vs, jj)
        return scene


@dataclass
class Scene:
    """The C-obstacles and the graph at one query time ``t`` [s]."""

    parts: list[Any]  # components: the static ones, then the moving ones
    owners: list[tuple[int, ...]]
    nodes: FloatArray
    cones: FloatArray
    edges: Edges  # checked: free of every C-obstacle
    extra: Edges  # unchecked candidates (to and between the moving obstacles' corners)
    static: CObstacles
    moving_tree: Any  # STRtree of the moving obstacles' C-obstacles at this time (or None)
    parts_tree: Any
    t: float

    def blocked(self, lines: Any) -> NDArray[np.bool_]:
        """(E,) True where a segment (shapely LineStrings) enters a C-obstacle."""
        out = self.static.blocked(lines)
        if self.moving_tree is not None and len(lines):
            out[self.moving_tree.query(lines, predicate="intersects")[0]] = True
        return out

    def inside(self, p: FloatArray) -> list[int]:
        """The components whose interior contains point ``p``."""
        if self.parts_tree is None:
            return []
        return self.parts_tree.query(shapely.Point(p), predicate="within").tolist()

    def escape(self, p: FloatArray) -> tuple[FloatArray, float]:
        """``p`` itself if free, else the nearest point just outside the C-obstacles around it,
        and the depth [m] (0 if free)."""
        inside = set(self.inside(p))
        if not inside:
            return p, 0.0
        pt = shapely.Point(p)
        out, depth = p, 0.0
        for _ in range(8):
            merged = shapely.union_all([self.parts[k] for k in inside])
            near = np.asarray(shapely.shortest_line(merged.boundary, pt).coords[0])
            depth = float(np.hypot(*(near - p)))
            out = near + (near - p) / max(depth, 1e-300) * ESCAPE
            more = set(self.inside(out)) - inside
            if not more:
                return out, depth
            inside |= more
        return out, depth

    def free_on(self, a: FloatArray, b: FloatArray) -> FloatArray | None:
        """The free point of segment a -> b nearest to ``a`` (``a`` itself if free), None if
        the whole segment is inside C-obstacles."""
        if not self.inside(a):
            return a
        seg = shapely.LineString([a, b])
        hits = self.parts_tree.query(seg, predicate="intersects")
        free = shapely.difference(seg, shapely.union_all([self.parts[k] for k in hits]))
        best: FloatArray | None = None
        for g in shapely.get_parts(free):
            if g.length <= 0.0:
                continue
            for c in (g.coords[0], g.coords[-1]):
                c = np.asarray(c)
                if best is None or np.hypot(*(c - a)) < np.hypot(*(best - a)):
                    best = c
        if best is None:
            return None
        step = (b - a) / max(float(np.hypot(*(b - a))), 1e-300) * ESCAPE
        return best + step if np.hypot(*(best - b)) > ESCAPE else best

    def gap(self, points: FloatArray) -> float:
        """Smallest distance [m] of the polyline ``points`` to the C-obstacles."""
        if not self.parts:
            return math.inf
        line = shapely.LineString(points)
        return float(shapely.distance(line, np.asarray(self.parts, dtype=object)).min())

    def graph(self, a: FloatArray, b: FloatArray) -> tuple[Graph, FloatArray, NDArray[np.bool_]]:
        """The graph with the free points ``a`` (node V) and ``b`` (V + 1) joined to the
        corners that could be tangent points (and to each other) by free edges; its node
        positions, and which edges are checked (the candidates to moving corners are not)."""
        n = len(self.nodes)
        pts = np.vstack([self.nodes, a, b])
        ii, jj = [], []
        for k, x in ((n, a), (n + 1, b)):
            if n:
                dx = x[0] - self.nodes[:, 0]
                dy = x[1] - self.nodes[:, 1]
                idx = np.flatnonzero(supports(self.cones, dx, dy) & ((dx != 0.0) | (dy != 0.0)))
                ii.append(np.full(len(idx), k))
                jj.append(idx)
        ii.append(np.array([n]))
        jj.append(np.array([n + 1]))
        conn = Edges.valid(pts, np.concatenate(ii).astype(np.int64),
                           np.concatenate(jj).astype(np.int64), self.blocked)
        edges = Edges.concat([self.edges, conn, self.extra])
        checked = np.zeros(len(edges.w), dtype=bool)
        checked[: len(self.edges.w) + len(conn.w)] = True
        return Graph(n + 2, edges), pts, checked

    def path(self, graph: Graph, pts: FloatArray, keep: NDArray[np.bool_],
             checked: NDArray[np.bool_], bad: NDArray[np.bool_]) -> tuple[float, list[int]]:
        """Shortest path from node V to V + 1 over the free edges where ``keep`` (lazy collision
        checking: the unchecked edges of each candidate path are tested, the blocked ones
        dropped and the search repeated; ``checked`` and ``bad`` are updated in place)."""
        n = graph.n - 2
        while True:
            length, path = graph.shortest(n, n + 1, keep & ~bad)
            if not path:
                return length, path
            ids = graph.path_edges(path)
            todo = ids[~checked[ids]]
            if not len(todo):
                return length, path
            ij = graph.edges.ij[todo]
            hit = self.blocked(shapely.linestrings(np.stack([pts[ij[:, 0]], pts[ij[:, 1]]],
                                                            axis=1)))
            checked[todo] = True
            bad[todo[hit]] = True
            if not hit.any():
                return length, path

    def frame(self, start: FloatArray, target: FloatArray, max_blockers: int) -> Frame:
        """The classification frame: the components the straight segment start -> target
        crosses (nearest first, at most ``max_blockers``) with a reference point at the middle
        of the longest piece of the segment inside each, a point inside every other one."""
        blockers: list[tuple[float, int, FloatArray]] = []
        if np.hypot(*(target - start)) > 0 and self.parts_tree is not None:
            seg = shapely.LineString([start, target])
            for k in self.parts_tree.query(seg, predicate="intersects").tolist():
                bits = [g for g in shapely.get_parts(shapely.intersection(seg, self.parts[k]))
                        if g.length > 0]
                if bits:
                    g = max(bits, key=lambda g: g.length)
                    mid = np.asarray(g.interpolate(0.5, normalized=True).coords[0])
                    blockers.append((float(seg.project(shapely.Point(mid))), k, mid))
            blockers.sort(key=lambda b: b[0])
        return self._frame(blockers[:max_blockers])

    def _frame(self, blockers: Sequence[tuple[float, int, FloatArray]]) -> Frame:
        refs = np.array([np.asarray(shapely.get_coordinates(
            shapely.point_on_surface(g)))[0] for g in self.parts]).reshape(-1, 2)
        blocking = np.zeros(len(self.parts), dtype=bool)
        for _, k, mid in blockers:
            refs[k] = mid
            blocking[k] = True
        return Frame(refs, blocking, [k for _, k, _ in blockers], list(self.owners))
