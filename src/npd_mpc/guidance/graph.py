"""Reduced visibility (tangent) graph between C-obstacle corners, and its shortest paths.

Shortest paths among polygonal obstacles are polylines that bend only at convex corners of the
obstacles and leave and enter each corner along a supporting line (tangent). So the graph keeps
only the convex corners as nodes and only *bitangent* edges (at both ends the corner's two ring
neighbours lie on one side of the edge's line), then tests those few candidates against the
obstacles with shapely's vectorised STRtree predicates; this is exact (the same shortest paths as
the full visibility graph) and typically cuts the candidate edges by two orders of magnitude.
Shortest paths are scipy.sparse.csgraph's Dijkstra on the undirected edge list.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import shapely
from numpy.typing import NDArray
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: Normalised cross-product tolerance of the tangent test (collinear neighbours count as tangent).
TANGENT_TOL = 1e-9

__all__ = ["Edges", "Graph", "bitangent_matrix", "corner_cones", "crosses_ray", "shortest_path", "supports", "tangent_at"]


def _cross(ax: FloatArray, ay: FloatArray, bx: FloatArray, by: FloatArray) -> FloatArray:
    return ax * by - ay * bx


def corner_cones(p: FloatArray, prev: FloatArray, nxt: FloatArray) -> FloatArray:
    """Per convex corner (V, 2) the unit incoming and outgoing edge directions (V, 4): a line
    along d supports the corner iff d or -d lies between them, i.e. iff
    ``cross(e_in, d) * cross(d, e_out) >= 0``."""
    e1 = p - prev
    e2 = nxt - p
    e1 = e1 / np.hypot(e1[:, 0], e1[:, 1])[:, None]
    e2 = e2 / np.hypot(e2[:, 0], e2[:, 1])[:, None]
    return np.concatenate([e1, e2], axis=1)


def supports(cone: FloatArray, dx: FloatArray, dy: FloatArray) -> NDArray[np.bool_]:
    """(E,) Does the line along (dx, dy) (E,) support the corners of ``cone`` (E, 4)?"""
    c1 = cone[:, 0] * dy - cone[:, 1] * dx
    c2 = dx * cone[:, 3] - dy * cone[:, 2]
    return c1 * c2 >= -TANGENT_TOL * (dx * dx + dy * dy)


def tangent_at(p: FloatArray, prev: FloatArray, nxt: FloatArray, d: FloatArray) -> NDArray[np.bool_]:
    """(E,) True where the line through corner(s) ``p`` (E, 2) along ``d`` (E, 2) supports the
    corner: its ring neighbours ``prev``, ``nxt`` lie on one side (or on the line)."""
    return supports(corner_cones(p, prev, nxt), d[:, 0], d[:, 1])


def bitangent_matrix(a: FloatArray, cone_a: FloatArray, b: FloatArray, cone_b: FloatArray
                     ) -> NDArray[np.bool_]:
    """(A, B) True where the segment from corner ``a[k]`` to corner ``b[m]`` is tangent at both
    (``cone_*``: :func:`corner_cones`); dense broadcasting, no gathers."""
    dx = b[None, :, 0] - a[:, None, 0]
    dy = b[None, :, 1] - a[:, None, 1]
    tol = TANGENT_TOL * (dx * dx + dy * dy)
    ok = ((cone_a[:, None, 0] * dy - cone_a[:, None, 1] * dx)
          * (dx * cone_a[:, None, 3] - dy * cone_a[:, None, 2]) >= -tol)
    ok &= ((cone_b[None, :, 0] * dy - cone_b[None, :, 1] * dx)
           * (dx * cone_b[None, :, 3] - dy * cone_b[None, :, 2]) >= -tol)
    ok &= (dx != 0.0) | (dy != 0.0)
    return ok


def crosses_ray(a: FloatArray, b: FloatArray, origin: FloatArray, direction: FloatArray
                ) -> NDArray[np.bool_]:
    """(E,) True where segment a->b (E, 2) meets the ray ``origin + t direction``, t >= 0."""
    e = b - a
    w = np.asarray(direction, dtype=float)
    denom = _cross(e[:, 0], e[:, 1], w[0], w[1])
    oa = np.asarray(origin, dtype=float) - a
    with np.errstate(divide="ignore", invalid="ignore"):
        u = _cross(oa[:, 0], oa[:, 1], w[0], w[1]) / denom
        t = _cross(oa[:, 0], oa[:, 1], e[:, 0], e[:, 1]) / denom
    return (denom != 0.0) & (u >= 0.0) & (u <= 1.0) & (t >= 0.0)


@dataclass
class Edges:
    """Undirected edges ``ij`` (E, 2) between node indices with their lengths ``w`` (E,) [m]."""

    ij: IntArray
    w: FloatArray

    @classmethod
    def empty(cls) -> Edges:
        """No edges."""
        return cls(np.empty((0, 2), dtype=np.int64), np.empty(0))

    @classmethod
    def concat(cls, parts: Sequence[Edges]) -> Edges:
        """All edges of ``parts``."""
        parts = [p for p in parts if len(p.w)]
        if not parts:
            return cls.empty()
        return cls(np.concatenate([p.ij for p in parts]), np.concatenate([p.w for p in parts]))

    def subset(self, keep: NDArray[np.bool_]) -> Edges:
        """The edges where ``keep`` is True."""
        return Edges(self.ij[keep], self.w[keep])

    @classmethod
    def between(cls, points: FloatArray, i: IntArray, j: IntArray) -> Edges:
        """The pairs (i, j) of ``points`` with their lengths, unchecked."""
        d = points[j] - points[i]
        return cls(np.stack([i, j], axis=1).astype(np.int64).reshape(-1, 2),
                   np.hypot(d[:, 0], d[:, 1]))

    @classmethod
    def valid(cls, points: FloatArray, i: IntArray, j: IntArray,
              blocked: Callable[[object], NDArray[np.bool_]]) -> Edges:
        """The pairs (i, j) of ``points`` whose segments ``blocked`` (shapely LineStrings ->
        bool) does not reject."""
        if not len(i):
            return cls.empty()
        segs = np.stack([points[i], points[j]], axis=1)
        lines = shapely.linestrings(segs)
        ok = ~blocked(lines)
        d = segs[ok, 1] - segs[ok, 0]
        return cls(np.stack([i[ok], j[ok]], axis=1).astype(np.int64), np.hypot(d[:, 0], d[:, 1]))


class Graph:
    """The undirected graph of ``edges`` over ``n`` nodes as one CSR matrix (both directions), so
    that searches with different edge subsets only change the weights (removed edges: inf)."""

    def __init__(self, n: int, edges: Edges) -> None:
        self.n = n
        self.edges = edges
        e = len(edges.w)
        rows = np.concatenate([edges.ij[:, 0], edges.ij[:, 1]])
        cols = np.concatenate([edges.ij[:, 1], edges.ij[:, 0]])
        order = np.argsort(rows, kind="stable")
        self._edge_of = np.concatenate([np.arange(e), np.arange(e)])[order]
        indptr = np.searchsorted(rows[order], np.arange(n + 1)).astype(np.int32)
        self._w = np.concatenate([edges.w, edges.w])[order]
        self._matrix = csr_matrix((self._w.copy(), cols[order].astype(np.int32), indptr),
                                  shape=(n, n))

    def path_edges(self, path: list[int]) -> IntArray:
        """Indices in ``edges`` of the consecutive node pairs of ``path`` (the shortest edge of a
        pair if there are several)."""
        if not hasattr(self, "_keys"):
            e = self.edges.ij
            keys = np.concatenate([e[:, 0] * self.n + e[:, 1], e[:, 1] * self.n + e[:, 0]])
            ids = np.concatenate([np.arange(len(e)), np.arange(len(e))])
            w = np.concatenate([self.edges.w, self.edges.w])
            order = np.lexsort((w, keys))  # by key, then shortest first
            self._keys, self._ids = keys[order], ids[order]
        p = np.asarray(path, dtype=np.int64)
        pos = np.searchsorted(self._keys, p[:-1] * self.n + p[1:])
        return self._ids[pos]

    def shortest(self, source: int, target: int, keep: NDArray[np.bool_] | None = None
                 ) -> tuple[float, list[int]]:
        """(length [m], node list) of the shortest path from ``source`` to ``target`` using only
        the edges where ``keep`` (all if None); ``(inf, [])`` if there is none."""
        if not len(self._w):
            return float("inf"), []
        m = self._matrix
        m.data[:] = self._w if keep is None else np.where(keep[self._edge_of], self._w, np.inf)
        dist, pred = dijkstra(m, directed=True, indices=source, return_predecessors=True)
        if not np.isfinite(dist[target]):
            return float("inf"), []
        path = [target]
        while path[-1] != source:
            path.append(int(pred[path[-1]]))
        return float(dist[target]), path[::-1]


def shortest_path(n: int, edges: Edges, source: int, target: int,
                  keep: NDArray[np.bool_] | None = None) -> tuple[float, list[int]]:
    """(length [m], node list) of the shortest path from ``source`` to ``target`` over the
    ``edges`` (where ``keep``), ``(inf, [])`` if there is none."""
    return Graph(n, edges).shortest(source, target, keep)
