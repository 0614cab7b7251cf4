"""Mesh obstacles: triangle meshes (STL, OBJ, anything trimesh reads), measured with python-fcl.

A :class:`MeshObstacle` is a set of triangles placed in the world (metres; z up, the floor at
z = 0). It is split into connected parts, and each part is measured by python-fcl:

- a **convex** part (every face on its convex hull) as an ``fcl.Convex`` (GJK, and EPA when it
  penetrates). FCL's witness points are not trusted blindly (DESIGN.md §7: nearest points are wrong
  for some pairs, and GJK stops at an internal tolerance on curved shapes), so the value reported
  is the largest of three *lower bounds* of the true signed distance:

  1. the support-function gap along FCL's normal, ``min_a n.a - max_m n.m`` (a valid lower bound
     for *any* unit ``n``, and equal to the signed distance at the right one), computed exactly
     from the body's rounded prism and the mesh's vertices, for both argument orders of
     ``fcl.distance`` (one of them is right where the other is not);
  2. the same along the reversed normal;
  3. the exact analytic distance (:func:`~.analytic.prism_distance`) to the part's *enclosing
     prism* (convex hull of its footprint times its height range), which contains the part: exact
     for extruded shapes (a box or a faceted cylinder as a mesh), a bound otherwise.

  The result is never above the true distance and, measured against exact references in
  ``tests/test_mesh.py``, within 1e-9 m for polytope bodies and a few 1e-6 m for curved ones.
  A convex part that *is* its enclosing prism (a box, a faceted cylinder: any extruded convex
  polygon) skips FCL: bound 3 is then the exact distance.
- a **non-convex** part as an ``fcl.BVHModel`` (a bounding-volume tree of triangles, GJK per
  triangle): clear distances as FCL gives them, lowered to the exact support gap to the nearest
  triangle FCL reports, along its normal. GJK alone overestimates curved bodies' distances by up
  to ~3e-5 m; with the gap, the tests find at most 3e-7 m above the exact value and up to 2e-4 m
  below it (conservative). Exception: a body face exactly coplanar with a mesh face and touching
  it vertically (gap 0) was seen 6e-5 m above.
  FCL's BVH distance cannot measure penetration (it returns -1 and arbitrary points when the
  body crosses the surface, and a positive distance to the surface when the body is wholly
  inside a closed mesh), so a body that crosses the surface, or whose centre lies inside a
  closed part (generalised winding number), is given the signed distance to the part's convex
  hull, capped at 0: the sign is exact, the depth an estimate.

Outside the narrow phase a mesh behaves like its enclosing prism (:meth:`MeshObstacle.footprint`):
the broad phase, the simulator's compiled clearance bounds and the offset strategy's lateral
sweep use it, which keeps every bound a bound (conservative for meshes that are not extruded
shapes). Meshes move with a constant ``velocity`` like the other obstacles (no rotation).

Loading files needs trimesh (the ``mesh`` extra); meshes given as arrays need only python-fcl.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property, lru_cache
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import GeometryError
from .analytic import convex_hull, prism_distance, swept_core
from .shapes import _finite, _Obstacle, _positive, _vec2

FloatArray = NDArray[np.float64]
#: A rounded prism (see :mod:`.analytic`): (core vertices, disc radius, z0, z1, ball radius).
Prism = tuple
#: (signed distance [m], witness on the body, witness on the mesh, unit normal mesh -> body)
PairDistance = tuple[float, tuple[float, float, float], tuple[float, float, float],
                     tuple[float, float, float]]

_H = math.sqrt(0.5)
_ON_HULL = 1e-9  # [m] relative to the mesh size: a face this close to a hull facet lies on it

__all__ = ["MeshObstacle", "fcl_body"]


def _fcl() -> Any:
    import fcl

    return fcl


def require_trimesh() -> Any:
    """The trimesh module, or a one-line error naming the extra that installs it."""
    from ..extras import require

    return require("trimesh", "mesh", "reading mesh files (shape = \"mesh\")")


@lru_cache(maxsize=32)
def _read_mesh(path: str, mtime: float) -> tuple[FloatArray, NDArray[np.int64]]:
    """(vertices, faces) of a mesh file, read once per (path, modification time)."""
    trimesh = require_trimesh()
    try:
        mesh = trimesh.load(path, force="mesh")
    except Exception as e:  # trimesh raises many kinds for unreadable files
        raise GeometryError(f"{path}: cannot read the mesh ({type(e).__name__}: {e})") from None
    faces = getattr(mesh, "faces", None)
    if faces is None or len(faces) == 0:
        raise GeometryError(f"{path}: the file holds no triangles (an empty or point-cloud mesh)")
    v = np.array(mesh.vertices, dtype=float)
    f = np.array(faces, dtype=np.int64)
    v.flags.writeable = False
    f.flags.writeable = False
    return v, f


# ---------------------------------------------------------------------------------- FCL bodies
def fcl_body(prism: Prism) -> Any:
    """An ``fcl.CollisionObject`` of exactly the set a body prism describes: a cylinder (point
    core, disc), a capsule (segment core at one height, ball) or an extruded convex polygon
    (polygon core, ``fcl.Convex``)."""
    fcl = _fcl()
    core, r2, z0, z1, s3 = prism
    k = len(core)
    if k == 1 and r2 > 0.0 and s3 == 0.0 and z1 > z0:
        (x, y), = core
        return fcl.CollisionObject(fcl.Cylinder(r2, z1 - z0),
                                   fcl.Transform(np.array([x, y, 0.5 * (z0 + z1)])))
    if k == 2 and r2 == 0.0 and s3 > 0.0 and z0 == z1:
        (x0, y0), (x1, y1) = core
        ang = math.atan2(y1 - y0, x1 - x0)
        cs, sn = math.cos(ang / 2), math.sin(ang / 2)  # FCL capsule axis z -> horizontal at ang
        quat = np.array([_H * cs, -_H * sn, _H * cs, _H * sn])
        return fcl.CollisionObject(
            fcl.Capsule(s3, math.hypot(x1 - x0, y1 - y0)),
            fcl.Transform(quat, np.array([0.5 * (x0 + x1), 0.5 * (y0 + y1), z0])))
    if k >= 3 and r2 == 0.0 and s3 == 0.0 and z1 > z0:
        pts = np.array([(x, y, z) for z in (z0, z1) for x, y in core], dtype=float)
        faces = [k, *range(k - 1, -1, -1), k, *range(k, 2 * k)]
        for i in range(k):
            j = (i + 1) % k
            faces += [4, i, j, k + j, k + i]
        return fcl.CollisionObject(fcl.Convex(pts, k + 2, np.array(faces)), fcl.Transform())
    raise GeometryError(f"no FCL shape for the body prism {prism!r}")


def _support(prism: Prism, n: Sequence[float]) -> float:
    """max over the prism of n . x (support function), exact."""
    core, r2, z0, z1, s3 = prism
    nx, ny, nz = n
    h = max(nx * x + ny * y for x, y in core)
    return h + r2 * math.hypot(nx, ny) + max(nz * z0, nz * z1) + s3 * math.sqrt(nx * nx + ny * ny + nz * nz)


# ---------------------------------------------------------------------------------- parts
def _components(faces: NDArray[np.int64], n_vertices: int) -> list[NDArray[np.int64]]:
    """Face index arrays of the connected parts (faces sharing a vertex are connected)."""
    parent = np.arange(n_vertices)

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = int(parent[a])
        return a

    for f in faces.tolist():
        r = [find(v) for v in f]
        for x in r[1:]:
            if x != r[0]:
                parent[x] = r[0]
    roots = np.array([find(int(f[0])) for f in faces])
    return [np.flatnonzero(roots == r) for r in np.unique(roots)]


def _closed(faces: NDArray[np.int64]) -> bool:
    """Every edge shared by exactly two faces (a closed surface: inside is well defined)."""
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    return bool(np.all(counts == 2))


def _winding(p: FloatArray, tri: FloatArray) -> float:
    """Generalised winding number of the closed triangle soup ``tri`` (F, 3, 3) at point p:
    about +-1 inside, 0 outside (Jacobson et al. 2013, solid angles by Van Oosterom-Strackee)."""
    a, b, c = (tri[:, k, :] - p for k in range(3))
    la, lb, lc = (np.linalg.norm(x, axis=1) for x in (a, b, c))
    det = np.einsum("ij,ij->i", a, np.cross(b, c))
    den = (la * lb * lc + np.einsum("ij,ij->i", a, b) * lc + np.einsum("ij,ij->i", b, c) * la
           + np.einsum("ij,ij->i", c, a) * lb)
    return float(np.sum(np.arctan2(det, den)) / (2.0 * math.pi))


class _Part:
    """One connected part of a mesh: its vertices, whether it is convex, its FCL geometry, its
    enclosing prism and (closed non-convex parts) its triangles for the inside test."""

    def __init__(self, vertices: FloatArray, faces: NDArray[np.int64]) -> None:
        from scipy.spatial import ConvexHull, QhullError

        used = np.unique(faces)
        self.vertices = vertices[used]
        remap = np.full(vertices.shape[0], -1)
        remap[used] = np.arange(used.size)
        self.faces = remap[faces]
        scale = max(1.0, float(np.abs(self.vertices).max()))
        try:
            hull = ConvexHull(self.vertices)
        except QhullError:  # flat or degenerate (a single wall as a sheet): joggled hull
            hull = ConvexHull(self.vertices, qhull_options="QJ")
        self._hull = hull
        planes = hull.equations  # (H, 4): a . x + b <= 0 inside
        tri = self.vertices[self.faces]
        centroids = tri.mean(axis=1)
        # convex iff every face lies on the hull boundary (its centroid on some hull facet)
        on = (centroids @ planes[:, :3].T + planes[:, 3]).max(axis=1)
        self.convex = bool(np.all(on >= -_ON_HULL * scale)) and _closed(self.faces)
        self.closed = self.convex or _closed(self.faces)
        self.triangles = tri if (self.closed and not self.convex) else None
        xy = [(float(x), float(y)) for x, y in self.vertices[:, :2]]
        self.core = convex_hull(xy)
        self.z0 = float(self.vertices[:, 2].min())
        self.z1 = float(self.vertices[:, 2].max())
        # a convex part that IS its enclosing prism (a box, a faceted cylinder, any extruded
        # convex polygon): every corner of the prism is a vertex of the part
        corners = np.array([(x, y, z) for z in (self.z0, self.z1) for x, y in self.core])
        gaps = np.abs(corners[:, None, :] - self.vertices[None, :, :]).max(axis=2).min(axis=1)
        self.extruded = self.convex and bool(np.all(gaps <= _ON_HULL * scale))

    @cached_property
    def hull_geometry(self) -> Any:
        """The part's convex hull as an ``fcl.Convex``."""
        fcl = _fcl()
        s = self._hull.simplices
        faces = np.column_stack([np.full(len(s), 3), s]).ravel()
        return fcl.Convex(self.vertices, len(s), faces)

    @cached_property
    def geometry(self) -> Any:
        """``fcl.Convex`` (convex parts) or ``fcl.BVHModel`` (the triangles)."""
        if self.convex:
            return self.hull_geometry
        fcl = _fcl()
        m = fcl.BVHModel()
        m.beginModel(self.vertices.shape[0], self.faces.shape[0])
        m.addSubModel(self.vertices, self.faces)
        m.endModel()
        return m

    def hull_prism(self, ox: float, oy: float) -> Prism:
        """The enclosing prism (footprint hull x [z0, z1]) moved by (ox, oy)."""
        return ([(x + ox, y + oy) for x, y in self.core], 0.0, self.z0, self.z1, 0.0)

    def gap(self, body: Prism, n: Any, ox: float, oy: float) -> float:
        """min over the body of n.x minus max over the part of n.x: a lower bound of the signed
        distance for every unit n (from the part to the body)."""
        h_part = float((self.vertices @ np.asarray(n)).max()) + n[0] * ox + n[1] * oy
        return -_support(body, (-n[0], -n[1], -n[2])) - h_part


_REQUEST: Any = None


def _request() -> Any:
    global _REQUEST
    if _REQUEST is None:
        fcl = _fcl()
        _REQUEST = fcl.DistanceRequest(enable_nearest_points=True, enable_signed_distance=True)
    return _REQUEST


def _on_body(body: Prism, p: FloatArray) -> float:
    """|signed distance| of point p to the body (to tell FCL's two witness points apart)."""
    z = float(p[2])
    return abs(prism_distance([(float(p[0]), float(p[1]))], 0.0, z, z, 0.0, *body)[0])


def _fcl_pair(body: Prism, body_obj: Any, geometry: Any, ox: float, oy: float, swap: bool
              ) -> tuple[float, FloatArray, FloatArray, int]:
    """FCL's signed distance, witness points (on the body, on the mesh part) and the index of
    the nearest triangle (BVH models; -1 otherwise)."""
    fcl = _fcl()
    part = fcl.CollisionObject(geometry, fcl.Transform(np.array([ox, oy, 0.0])))
    res = fcl.DistanceResult()
    objs = (part, body_obj) if swap else (body_obj, part)
    d = float(fcl.distance(objs[0], objs[1], _request(), res))
    p, q = (np.array(x, dtype=float) for x in res.nearest_points)
    if _on_body(body, q) < _on_body(body, p):  # python-fcl may return them in either order
        p, q = q, p
    return d, p, q, max(int(res.b1), int(res.b2))


def _convex_distance(part: _Part, geometry: Any, body: Prism, body_obj: Any, ox: float,
                     oy: float) -> tuple[PairDistance, float]:
    """The best lower bound of the signed distance to a convex set (see the module docstring),
    and FCL's upper bound |p_body - p_mesh| when clear (inf otherwise)."""
    d, pa, pb, n = prism_distance(*body, *part.hull_prism(ox, oy))
    best: PairDistance = (d, pa, pb, n)
    upper = math.inf
    for swap in (False, True):
        dd, p, q, _ = _fcl_pair(body, body_obj, geometry, ox, oy, swap)
        u = p - q
        length = float(np.linalg.norm(u))
        if dd > 0.0:
            upper = min(upper, length)
        if length < 1e-12:
            continue
        for sign in (1.0, -1.0):
            nn = sign * u / length
            g = part.gap(body, nn, ox, oy)
            if g > best[0]:
                best = (g, tuple(p.tolist()), tuple(q.tolist()), tuple(nn.tolist()))
    return best, upper


# ---------------------------------------------------------------------------------- obstacle
@dataclass(frozen=True, eq=False)
class MeshObstacle(_Obstacle):
    """A triangle mesh obstacle: ``vertices`` (V, 3) [m] at t = 0 in the world frame, ``faces``
    (F, 3) vertex indices, constant ``velocity`` [m/s]; ``name`` names it in messages (the file).

    ``bottom`` and ``height`` [m] are its z-extent. Build one from a file with
    :meth:`from_file`, or from arrays placed in the world with :meth:`placed`.
    """

    vertices: FloatArray
    faces: NDArray[np.int64]
    velocity: tuple[float, float] = (0.0, 0.0)
    name: str = "mesh"

    def __post_init__(self) -> None:
        who = f"MeshObstacle {self.name}"
        try:
            v = np.array(self.vertices, dtype=float)
            f = np.array(self.faces, dtype=np.int64)
        except (TypeError, ValueError) as e:
            raise GeometryError(f"{who}: vertices must be (V, 3) numbers and faces (F, 3) "
                                "indices") from e
        if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] < 4:
            raise GeometryError(f"{who}: need >= 4 vertices as (x, y, z) rows, got shape {v.shape}")
        if not np.all(np.isfinite(v)):
            raise GeometryError(f"{who}: vertices must be finite (no NaN/inf)")
        if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] < 1:
            raise GeometryError(f"{who}: faces must be (F, 3) vertex indices, got shape {f.shape}")
        if f.min() < 0 or f.max() >= v.shape[0]:
            raise GeometryError(f"{who}: a face refers to a vertex outside 0..{v.shape[0] - 1}")
        v.flags.writeable = False
        f.flags.writeable = False
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "faces", f)
        object.__setattr__(self, "bottom", float(v[:, 2].min()))
        object.__setattr__(self, "height", float(v[:, 2].max() - v[:, 2].min()))
        self._check_common(who)

    # ---------------------------------------------------------------- construction
    @classmethod
    def placed(cls, vertices: ArrayLike, faces: ArrayLike, center: ArrayLike | None = None,
               yaw: float = 0.0, scale: float = 1.0, height: float | None = None,
               bottom: float = 0.0, velocity: ArrayLike = (0.0, 0.0), name: str = "mesh"
               ) -> MeshObstacle:
        """A mesh given in its own frame, placed in the world: scaled by ``scale``, turned by
        ``yaw`` [rad] about the centre of its xy bounding box, that centre moved to ``center``
        [m] (default: where it is), z scaled to ``height`` [m] if given (default: the mesh's own
        z-extent) and shifted so that its lowest point is at ``bottom`` [m] (default: the floor)."""
        who = f"MeshObstacle {name}"
        v = np.array(vertices, dtype=float)
        if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] < 4 or not np.all(np.isfinite(v)):
            raise GeometryError(f"{who}: need >= 4 finite vertices as (x, y, z) rows")
        v = v * _positive(who, "scale", scale)
        lo, hi = v.min(axis=0), v.max(axis=0)
        mid = 0.5 * (lo[:2] + hi[:2])
        c, s = math.cos(_finite(who, "yaw", yaw)), math.sin(yaw)
        xy = (v[:, :2] - mid) @ np.array([[c, s], [-s, c]])
        xy += np.asarray(_vec2(who, "center", center) if center is not None else mid)
        extent = float(hi[2] - lo[2])
        if extent <= 0.0:
            raise GeometryError(f"{who}: the mesh is flat in z (zero height); an obstacle needs "
                                "a vertical extent")
        z = v[:, 2] - lo[2]
        if height is not None:
            z = z * (_positive(who, "height", height) / extent)
        z = z + _finite(who, "bottom", bottom)
        return cls(np.column_stack([xy, z]), np.asarray(faces), _vec2(who, "velocity", velocity),
                   name)

    @classmethod
    def from_file(cls, path: str | Path, center: ArrayLike | None = None, yaw: float = 0.0,
                  scale: float = 1.0, height: float | None = None, bottom: float = 0.0,
                  velocity: ArrayLike = (0.0, 0.0)) -> MeshObstacle:
        """Read an STL / OBJ / PLY / ... file with trimesh (the ``mesh`` extra) and place it as
        :meth:`placed` does. Several bodies in one file become the parts of one obstacle."""
        p = Path(path)
        if not p.is_file():
            raise GeometryError(f"mesh file {p} not found (relative paths are taken from the "
                                "scenario file's folder)")
        v, f = _read_mesh(str(p.resolve()), p.stat().st_mtime)
        return cls.placed(v, f, center, yaw, scale, height, bottom, velocity, name=p.name)

    # ---------------------------------------------------------------- geometry
    @cached_property
    def parts(self) -> list[_Part]:
        """The connected parts (built on first use)."""
        return [_Part(self.vertices, self.faces[idx])
                for idx in _components(self.faces, self.vertices.shape[0])]

    @cached_property
    def _core(self) -> list[tuple[float, float]]:
        return convex_hull([(float(x), float(y)) for x, y in self.vertices[:, :2]])

    @property
    def convex(self) -> bool:
        """True if every part is convex."""
        return all(p.convex for p in self.parts)

    def position_at(self, t: float = 0.0) -> tuple[float, float]:
        """Centre of the footprint's vertices at time ``t`` [s] (moves with the mesh)."""
        dx, dy = self._offset(t)
        cx = sum(p[0] for p in self._core) / len(self._core)
        cy = sum(p[1] for p in self._core) / len(self._core)
        return (cx + dx, cy + dy)

    def footprint(self, t: float = 0.0) -> tuple[list, float]:
        """(CCW convex hull of the footprint at time ``t``, 0.0): with ``bottom`` and ``top``, the
        enclosing prism every bound uses."""
        dx, dy = self._offset(t)
        return [(x + dx, y + dy) for x, y in self._core], 0.0

    def triangles_xy(self, t: float = 0.0) -> FloatArray:
        """(F, 3, 2) the triangles projected on the floor at time ``t`` (for drawing)."""
        dx, dy = self._offset(t)
        return self.vertices[self.faces][:, :, :2] + np.array([dx, dy])

    def distance(self, body: Prism, t: float = 0.0, shift: tuple[float, float] = (0.0, 0.0),
                 body_obj: Any = None) -> PairDistance:
        """Signed distance of a body (rounded prism, see :mod:`.analytic`) to the mesh at time
        ``t`` [s], the mesh moved by an extra ``shift`` [m]: ``(d, p_body, p_mesh, n)``, ``n``
        the unit normal from the mesh to the body (see the module docstring for the accuracy)."""
        dx, dy = self._offset(t)
        ox, oy = dx + shift[0], dy + shift[1]
        if body_obj is None:
            body_obj = fcl_body(body)
        best: PairDistance | None = None
        for part in self.parts:
            r = self._part_distance(part, body, body_obj, ox, oy)
            if best is None or r[0] < best[0]:
                best = r
        assert best is not None
        return best

    def _part_distance(self, part: _Part, body: Prism, body_obj: Any, ox: float, oy: float
                       ) -> PairDistance:
        if part.extruded:  # exactly its enclosing prism: the analytic routine, exact
            return prism_distance(*body, *part.hull_prism(ox, oy))
        if part.convex:
            return _convex_distance(part, part.geometry, body, body_obj, ox, oy)[0]
        return self._bvh_distance(part, body, body_obj, ox, oy)

    def swept_distance(self, body: Prism, segments: Sequence[tuple[Sequence[float],
                       Sequence[float]]], t: float = 0.0, cutoff: float = math.inf,
                       tol: float = 1e-6, max_steps: int = 400) -> float:
        """Smallest signed distance [m] of the body to the mesh (at time ``t``) while the body
        translates along the polyline ``segments`` ((x0, y0) -> (x1, y1) offsets [m], relative
        to the mesh); never above the true value. Per part:

        - extruded convex parts: the exact analytic swept distance (the swept body is again a
          rounded prism);
        - convex parts: the distance is convex along a straight translation, so a
          golden-section search brackets the closest offset to ``tol`` [m]; the minimum is then
          bounded below by the bracket's best value minus its length (1-Lipschitz), and by the
          support gap of the swept body (body + segment) along FCL's normals;
        - non-convex parts: branch and bound over sub-segments, each bounded below by the
          larger of the Lipschitz bound (f0 + f1 - L) / 2 and the exact swept distance to the
          part's enclosing prism, halving the lowest until it is within 1e-4 m of the best
          sample (at most ``max_steps`` evaluations, then the bound as it stands).

        With a finite ``cutoff`` a pair certainly at least that far apart returns a bound >=
        ``cutoff`` without the search, and a search stops once the pair is certainly closer."""
        dx, dy = self._offset(t)
        core, r2, z0, z1, s3 = body
        segs = [((float(a[0]), float(a[1])), (float(b[0]), float(b[1]))) for a, b in segments]
        body_obj = fcl_body(body)
        best = math.inf
        for part in self.parts:
            hull = part.hull_prism(dx, dy)
            swept_hull = [prism_distance(swept_core(core, a[0], a[1], b[0], b[1]), r2, z0, z1, s3,
                                         *hull)[0] for a, b in segs]
            if part.extruded or min(swept_hull) >= cutoff:
                best = min(best, min(swept_hull))
                continue

            def f(p: tuple[float, float], part: _Part = part) -> PairDistance:
                return self._part_distance(part, body, body_obj, dx - p[0], dy - p[1])

            if part.convex:
                for (a, b), lb_hull in zip(segs, swept_hull):
                    best = min(best, self._convex_swept(part, body, a, b, f, lb_hull, dx, dy,
                                                        tol, cutoff))
            else:
                best = min(best, self._bvh_swept(part, body, segs, f, swept_hull, dx, dy,
                                                 cutoff, max_steps))
        return best

    @staticmethod
    def _convex_swept(part: _Part, body: Prism, a: tuple[float, float], b: tuple[float, float],
                      f: Any, lb_hull: float, dx: float, dy: float, tol: float, cutoff: float
                      ) -> float:
        ex, ey = b[0] - a[0], b[1] - a[1]
        length = math.hypot(ex, ey)

        def at(u: float) -> PairDistance:
            return f((a[0] + u * ex, a[1] + u * ey))

        lo, hi = 0.0, 1.0
        phi = 0.5 * (math.sqrt(5.0) - 1.0)
        u1, u2 = hi - phi * (hi - lo), lo + phi * (hi - lo)
        r1, r2 = at(u1), at(u2)
        while (hi - lo) * length > tol and not (cutoff < math.inf and
                                                 min(r1[0], r2[0]) < cutoff):
            if r1[0] <= r2[0]:
                hi, u2, r2 = u2, u1, r1
                u1 = hi - phi * (hi - lo)
                r1 = at(u1)
            else:
                lo, u1, r1 = u1, u2, r2
                u2 = lo + phi * (hi - lo)
                r2 = at(u2)
        ends = [at(0.0), at(1.0)]
        cands = [r1, r2, *ends]
        d_best = min(c[0] for c in cands)
        if d_best < cutoff < math.inf:
            return min(d_best, lb_hull)  # certainly below the cutoff
        # a lower bound of the minimum over the whole segment: the minimiser of the convex
        # distance stays in the bracket [lo, hi] and the distance is 1-Lipschitz in the offset;
        # and the swept body's support gap along the normals found
        bound = max(lb_hull, min(r1[0], r2[0]) - (hi - lo) * length)
        for c in cands:
            n = c[3]
            h_body = _support(body, (-n[0], -n[1], -n[2])) + max(
                -(n[0] * a[0] + n[1] * a[1]), -(n[0] * b[0] + n[1] * b[1]))
            h_part = float((part.vertices @ np.asarray(n)).max()) + n[0] * dx + n[1] * dy
            bound = max(bound, -h_body - h_part)
        return min(bound, d_best)

    @staticmethod
    def _bvh_swept(part: _Part, body: Prism, segs: list, f: Any, swept_hull: list[float],
                   dx: float, dy: float, cutoff: float, max_steps: int) -> float:
        import heapq

        core, r2, z0, z1, s3 = body
        hull = part.hull_prism(dx, dy)

        def hull_bound(a: tuple, b: tuple) -> float:
            return prism_distance(swept_core(core, a[0], a[1], b[0], b[1]), r2, z0, z1, s3,
                                  *hull)[0]

        heap: list[tuple[float, tuple, tuple, float, float]] = []
        best = math.inf
        for (a, b), lbh in zip(segs, swept_hull):
            fa, fb = f(a)[0], f(b)[0]
            best = min(best, fa, fb)
            lb = max(0.5 * (fa + fb - math.hypot(b[0] - a[0], b[1] - a[1])), lbh)
            heapq.heappush(heap, (lb, a, b, fa, fb))
        for _ in range(max_steps):
            lb, a, b, fa, fb = heap[0]
            if lb >= cutoff or best - lb <= 1e-4 or best < cutoff < math.inf:
                break
            if best < 0.0 and best - lb <= 0.05 * -best:
                break  # penetrating: the depth to 5 %
            heapq.heappop(heap)
            m = (0.5 * (a[0] + b[0]), 0.5 * (a[1] + b[1]))
            fm = f(m)[0]
            best = min(best, fm)
            half = 0.5 * math.hypot(b[0] - a[0], b[1] - a[1])
            for p0, p1, f0, f1 in ((a, m, fa, fm), (m, b, fm, fb)):
                lbi = max(0.5 * (f0 + f1 - half), hull_bound(p0, p1))
                heapq.heappush(heap, (lbi, p0, p1, f0, f1))
        return min(best, heap[0][0])

    def bracket(self, body: Prism, t: float = 0.0) -> tuple[float, float]:
        """(lower, upper) bounds of a clear body's distance to a convex mesh [m]: the value
        :meth:`distance` reports and FCL's |p_body - p_mesh| (for tests and diagnostics)."""
        if not self.convex or len(self.parts) != 1:
            raise GeometryError("bracket needs a mesh of one convex part")
        dx, dy = self._offset(t)
        part = self.parts[0]
        best, upper = _convex_distance(part, part.geometry, body, fcl_body(body), dx, dy)
        return best[0], upper

    @staticmethod
    def _bvh_distance(part: _Part, body: Prism, body_obj: Any, ox: float, oy: float
                      ) -> PairDistance:
        d, p, q, tri = _fcl_pair(body, body_obj, part.geometry, ox, oy, False)
        inside = False
        if d > 0.0 and part.triangles is not None:
            core, _, z0, z1, _ = body
            cx = sum(x for x, _ in core) / len(core) - ox
            cy = sum(y for _, y in core) / len(core) - oy
            inside = abs(_winding(np.array([cx, cy, 0.5 * (z0 + z1)]), part.triangles)) > 0.5
        if d > 0.0 and not inside:
            u = p - q
            length = float(np.linalg.norm(u))
            if length <= 1e-12:
                return d, tuple(p.tolist()), tuple(q.tolist()), (0.0, 0.0, 1.0)
            n = u / length
            if 0 <= tri < part.faces.shape[0]:  # the support gap to FCL's nearest triangle
                corners = part.vertices[part.faces[tri]] + np.array([ox, oy, 0.0])
                g = -_support(body, (-n[0], -n[1], -n[2])) - float((corners @ n).max())
                d = min(d, max(g, 0.0))
            return d, tuple(p.tolist()), tuple(q.tolist()), tuple(n.tolist())
        # crossing the surface or inside: the convex hull's signed distance, capped at 0
        r = _convex_distance(part, part.hull_geometry, body, body_obj, ox, oy)[0]
        return (min(r[0], 0.0), r[1], r[2], r[3])
