"""The world: the team's bodies and the obstacles, clearances, gradients and time to contact.

Broad phase: :class:`~.bounds.PairBounds`, a vectorised bounding-volume test of all (body,
obstacle) pairs at once in numpy (bounding circle of each footprint, exact vertical gap of the
height intervals, ball radii) giving a lower bound of every pair's distance; only pairs whose bound
is below the cut-off (or, for :meth:`World.min_clearance`, below the best distance found so far,
branch and bound) reach the narrow phase. For the sizes here it is several times cheaper than
python-fcl's ``DynamicAABBTreeCollisionManager`` (moving 10 FCL objects alone costs more than the
whole numpy test); the FCL manager (:mod:`.broadphase`) is still available with
``World(..., broadphase="fcl")`` and is used automatically above :attr:`World.FCL_MIN_OBSTACLES`
obstacles, where its AABB tree wins (measured with benchmarks/bench_geometry.py).

Narrow phase: for the primitive obstacles (cylinder, box, polygon) the exact 2-D-plus-height
computation of :mod:`.analytic`, NOT FCL's distance; for mesh obstacles
(:class:`~.mesh.MeshObstacle`, arbitrary triangles that no analytic routine covers) python-fcl's
convex / BVH distance, guarded by exact lower bounds (see :mod:`.mesh`). Why not FCL everywhere (measured with python-fcl 0.7.0.11 on thousands of random poses; see tests/test_geometry.py):

- Curved shapes (cylinder, capsule): distances off by ~1e-5..4e-4 m (GJK stops at an internal
  tolerance python-fcl does not expose), penetration depths by ~1e-6 m (EPA tolerance).
- Box vs cylinder with coplanar bottoms/tops (exactly a platform on the floor next to a floor-standing
  obstacle): occasionally grossly wrong, e.g. 1.662 m reported for a true 1.327 m, with witness
  points on the bottom of one shape and the top of the other; the same pair with the arguments
  swapped is right, and a convex-mesh box fails the same way (``test_fcl_box_cylinder_regression``).
  The error is an overestimate, i.e. in the unsafe direction.
- ``gjk_solver_type`` (GST_LIBCCD vs GST_INDEP) makes no difference: python-fcl 0.7 returns
  bit-identical distances for both.
- Polytope pairs (box / convex mesh) are exact (1e-15), and |p1 - p2| always equals FCL's own |d|.

All bodies here are vertical extrusions, so the analytic form is exact for every pair (checked
against closed forms, shapely, and FCL where FCL is exact), and it also gives a well-defined unit
normal when the witness points coincide (touching), which FCL's nearest points cannot.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import GeometryError
from ..team import DOF_PER_ROBOT, Team
from .analytic import contact_slack, prism_distance, swept_core
from .bounds import PairBounds, bounds, circle_entry, first_contact
from .clearances import Clearances
from .mesh import MeshObstacle
from .shapes import (
    BoxObstacle,
    CylinderObstacle,
    Obstacle,
    PolygonObstacle,
    TeamGeometry,
    rectangle,
)

FloatArray = NDArray[np.float64]
#: A rounded prism (see :mod:`.analytic`): (core vertices, disc radius, z0, z1, ball radius).
Prism = tuple[list, float, float, float, float]

_SLACK = PairBounds.SLACK
_INF = math.inf


class World:
    """Robots' bodies and obstacles, built once; queried per configuration.

    Parameters
    ----------
    team:
        The team (link lengths).
    geometry:
        Per-robot bodies and the grasped object (``len(geometry.robots) == team.n_robots``).
    obstacles:
        :class:`CylinderObstacle`, :class:`BoxObstacle`, :class:`PolygonObstacle`,
        :class:`~.mesh.MeshObstacle` (static or with a constant velocity).
    platform_pairs:
        Also report platform-platform pairs (robots must not hit each other).
    broadphase:
        How :meth:`clearances` with a cut-off and :meth:`in_collision` find the candidate pairs:
        ``"bounds"`` (vectorised bounding volumes, :class:`~.bounds.PairBounds`), ``"fcl"``
        (python-fcl AABB trees, then the same bounds on the pairs it reports) or ``"auto"`` (FCL
        from :attr:`FCL_MIN_OBSTACLES` obstacles on). The results are identical; only the time
        differs.
    """

    #: With ``broadphase="auto"``, use FCL's AABB trees from this many obstacles on. Below it the
    #: numpy bounds are faster (``benchmarks/bench_geometry.py --scaling``, 3 robots, fields at
    #: the 20-obstacle density, cut-off 1 m: bounds vs FCL 38 vs 71 us at 100 obstacles, 189 vs
    #: 234 us at 3200, 329 vs 240 us at 6400).
    FCL_MIN_OBSTACLES = 5000

    def __init__(
        self,
        team: Team,
        geometry: TeamGeometry,
        obstacles: Sequence[Obstacle | MeshObstacle] = (),
        platform_pairs: bool = True,
        broadphase: Literal["auto", "bounds", "fcl"] = "auto",
    ) -> None:
        if len(geometry.robots) != team.n_robots:
            raise GeometryError(
                f"geometry has {len(geometry.robots)} robots but the team has {team.n_robots}"
            )
        obs = tuple(obstacles)
        for k, o in enumerate(obs):
            if not isinstance(o, (CylinderObstacle, BoxObstacle, PolygonObstacle, MeshObstacle)):
                raise GeometryError(f"obstacle {k} is not an obstacle shape: {o!r}")
        if broadphase not in ("auto", "bounds", "fcl"):
            raise GeometryError(
                f"broadphase must be 'auto', 'bounds' or 'fcl', got {broadphase!r}"
            )
        self.team = team
        self.geometry = geometry
        self.obstacles = obs
        self.platform_pairs = bool(platform_pairs)
        self._n = team.n_robots
        self._l1 = [float(v) for v in team.l1]
        self._l2 = [float(v) for v in team.l2]
        self._moving = any(o.velocity != (0.0, 0.0) for o in obs)
        # bodies: (kind, robot), in the order of every per-pair array
        self.bodies: list[tuple[str, int]] = []
        for i in range(self._n):
            self.bodies += [("platform", i), ("link1", i), ("link2", i)]
        if geometry.object is not None:
            self.bodies.append(("object", -1))
        self._platform_idx = [b for b, (kind, _) in enumerate(self.bodies) if kind == "platform"]
        self._platform_pairs = [
            (u, v, self._platform_idx[u], self._platform_idx[v])
            for u in range(self._n)
            for v in range(u + 1, self._n)
        ]
        # cylinder-cylinder platform pairs in closed form (min_clearance): (r_u, r_v, -min(h))
        robots = geometry.robots
        self._platform_cyl = [
            (robots[u].platform_radius, robots[v].platform_radius,
             -min(robots[u].platform_height, robots[v].platform_height))
            if robots[u].platform_shape == robots[v].platform_shape == "cylinder" else None
            for u, v, _, _ in self._platform_pairs
        ]
        # obstacles: static prisms once; moving ones per query time (see _obstacle_prism)
        self._obs_static: list[Prism] = []
        for o in obs:
            core, r2 = o.footprint(0.0)
            self._obs_static.append((core, r2, o.bottom, o.top, 0.0))
        self._obs_is_moving = [o.velocity != (0.0, 0.0) for o in obs]
        self._obs_t: float | None = None
        self._obs_at_t: dict[int, Prism] = {}
        #: Vectorised bounding-volume broad phase (every query; min_clearance's branch and bound).
        self.bounds = PairBounds(
            self._body_shapes(self._kinematics(np.zeros(DOF_PER_ROBOT * self._n))),
            self._obs_static,
            np.array([o.velocity for o in obs], dtype=float).reshape(len(obs), 2),
        )
        self._radius = self.bounds.radius_body.tolist()
        self._n_obs = len(obs)
        self._kind_of = np.array([kind for kind, _ in self.bodies], dtype="<U8")
        # capsule links (footprint = a segment): (robot, 0 | 1) for the tighter segment bound
        self._segment: list[tuple[int, int] | None] = [
            (i, ("link1", "link2").index(kind))
            if kind in ("link1", "link2") and geometry.robots[i].link_shape == "capsule"
            else None
            for kind, i in self.bodies
        ]
        #: Per obstacle: a :class:`~.mesh.MeshObstacle`, measured by python-fcl (see :mod:`.mesh`).
        self._is_mesh = [isinstance(o, MeshObstacle) for o in obs]
        self._any_mesh = any(self._is_mesh)
        self._use_fcl = broadphase == "fcl" or (
            broadphase == "auto" and len(obs) >= self.FCL_MIN_OBSTACLES
        )

    @functools.cached_property
    def broadphase(self) -> Any:
        """The FCL broad phase (body objects and inflated obstacle proxies), built on first use
        (only with ``broadphase="fcl"`` or very large fields)."""
        from .broadphase import FclBroadPhase

        return FclBroadPhase(self.geometry, list(zip(self._l1, self._l2)))

    def _pair_distance(self, sa: Prism, o: int, t: float, hint: bool = False,
                       shift: tuple[float, float] = (0.0, 0.0)) -> tuple:
        """(d, p_body, p_other, n) of body prism ``sa`` and obstacle ``o`` at time ``t`` (moved
        by ``shift`` [m]): the analytic prism distance, or python-fcl's for a mesh."""
        if self._is_mesh[o]:
            mesh = self.obstacles[o]
            assert isinstance(mesh, MeshObstacle)
            return mesh.distance(sa, t, shift)
        ob = self._obstacle_prism(o, t)
        if shift != (0.0, 0.0):
            ob = ([(x + shift[0], y + shift[1]) for x, y in ob[0]], *ob[1:])
        return prism_distance(*sa, *ob, disjoint=hint)

    # ------------------------------------------------------------------ validation & kinematics
    def _check_q(self, q: ArrayLike) -> FloatArray:
        arr = np.asarray(q, dtype=float)
        if arr.shape != (DOF_PER_ROBOT * self._n,):
            if arr.shape == (self._n, DOF_PER_ROBOT):
                arr = arr.reshape(-1)
            else:
                raise GeometryError(
                    f"q must have 5N = {DOF_PER_ROBOT * self._n} entries, got shape {arr.shape}"
                )
        if not math.isfinite(arr.sum()) and not np.all(np.isfinite(arr)):
            k = int(np.argwhere(~np.isfinite(arr))[0, 0])
            raise GeometryError(
                f"q has a non-finite entry {arr[k]} at index {k} (robot {k // DOF_PER_ROBOT + 1}); "
                "positions must be finite"
            )
        return arr

    @staticmethod
    def _check_t(t: float, name: str = "time t") -> float:
        t = float(t)
        if not math.isfinite(t):
            raise GeometryError(f"{name} must be finite, got {t}")
        return t

    def _kinematics(self, q: FloatArray) -> list[tuple]:
        """Per robot: (c, e, ee, phi, alpha+phi, alpha+beta+phi) with 2-D points as tuples."""
        return self._pose(q)[0]

    def _pose(self, q: FloatArray) -> tuple[list[tuple], NDArray[np.complex128]]:
        """:meth:`_kinematics` and the (B,) bounding-circle centres x + iy of the bodies (platform
        centre, link midpoints, object centre), in ``bodies`` order, in one pass."""
        kin = []
        pts: list[float] = []
        ql = q.tolist()
        cos, sin = math.cos, math.sin
        sx = sy = 0.0
        for i in range(self._n):
            x, y, phi, al, be = ql[5 * i : 5 * i + 5]
            a1 = phi + al
            a2 = a1 + be
            l1, l2 = self._l1[i], self._l2[i]
            ex, ey = x + l1 * cos(a1), y + l1 * sin(a1)
            px, py = ex + l2 * cos(a2), ey + l2 * sin(a2)
            kin.append(((x, y), (ex, ey), (px, py), phi, a1, a2))
            pts += (x, y, 0.5 * (x + ex), 0.5 * (y + ey), 0.5 * (ex + px), 0.5 * (ey + py))
            sx += px
            sy += py
        if self.geometry.object is not None:
            pts += (sx / self._n, sy / self._n)
        return kin, np.array(pts).view(np.complex128)

    def _body_prism(self, b: int, kin: list[tuple]) -> Prism:
        """Rounded-prism description (core, r2, z0, z1, s3) of body ``b`` at kinematics ``kin``."""
        kind, i = self.bodies[b]
        if kind == "object":
            og = self.geometry.object
            assert og is not None
            pc = self._centroid(kin)
            if og.shape == "cylinder":
                return ([pc], og.radius, og.bottom, og.top, 0.0)
            return (rectangle(pc, og.size[0], og.size[1], og.yaw), 0.0, og.bottom, og.top, 0.0)
        rg = self.geometry.robots[i]
        c, e, ee, phi, a1, a2 = kin[i]
        if kind == "platform":
            if rg.platform_shape == "cylinder":
                return ([c], rg.platform_radius, 0.0, rg.platform_height, 0.0)
            core = rectangle(c, rg.platform_size[0], rg.platform_size[1], phi)
            return (core, 0.0, 0.0, rg.platform_height, 0.0)
        if kind == "link1":
            p0, p1, ang, ll = c, e, a1, self._l1[i]
        else:
            p0, p1, ang, ll = e, ee, a2, self._l2[i]
        r, h = rg.link_radius, rg.arm_height
        if rg.link_shape == "capsule":
            return ([p0, p1], 0.0, h, h, r)
        mid = (0.5 * (p0[0] + p1[0]), 0.5 * (p0[1] + p1[1]))
        return (rectangle(mid, ll, 2 * r, ang), 0.0, h - r, h + r, 0.0)

    def _body_shapes(self, kin: list[tuple]) -> list[Prism]:
        """Rounded prisms of every body, in ``bodies`` order."""
        return [self._body_prism(b, kin) for b in range(len(self.bodies))]

    def _centroid(self, kin: list[tuple]) -> tuple[float, float]:
        return (sum(k[2][0] for k in kin) / self._n, sum(k[2][1] for k in kin) / self._n)

    def _obstacle_prism(self, o: int, t: float) -> Prism:
        """Rounded prism of obstacle ``o`` at time ``t`` (static ones built once, moving ones
        built on demand and kept for the latest ``t``)."""
        if not self._obs_is_moving[o]:
            return self._obs_static[o]
        if t != self._obs_t:
            self._obs_t, self._obs_at_t = t, {}
        prism = self._obs_at_t.get(o)
        if prism is None:
            ob = self.obstacles[o]
            core, r2 = ob.footprint(t)
            prism = self._obs_at_t[o] = (core, r2, ob.bottom, ob.top, 0.0)
        return prism

    def _obstacle_shapes(self, t: float) -> list[Prism]:
        if not self._moving:
            return self._obs_static
        return [self._obstacle_prism(o, t) for o in range(len(self.obstacles))]

    def body_prisms(self, q: ArrayLike) -> list[Prism]:
        """The bodies at ``q`` as rounded prisms ``(core, r2, z0, z1, s3)`` (see
        :mod:`.analytic`), in :attr:`bodies` order: the exact sets every query measures."""
        return self._body_shapes(self._kinematics(self._check_q(q)))

    def obstacle_prisms(self, t: float = 0.0) -> list[Prism]:
        """The obstacles at time ``t`` [s] as rounded prisms (see :meth:`body_prisms`); a mesh
        obstacle as its enclosing prism (footprint hull x height range), which contains it."""
        return list(self._obstacle_shapes(self._check_t(t)))

    # ------------------------------------------------------------------ gradients
    def _grad_row(
        self, g: FloatArray, sign: float, b: int, nx: float, ny: float, p: tuple, kin: list[tuple]
    ) -> None:
        """Add sign * n^T J_p (material point p of body b) to the row g (5N,)."""
        kind, i = self.bodies[b]
        if kind == "object":
            w = sign / self._n
            for j in range(self._n):
                c, e, ee = kin[j][0], kin[j][1], kin[j][2]
                rc = -nx * (ee[1] - c[1]) + ny * (ee[0] - c[0])
                g[5 * j] += w * nx
                g[5 * j + 1] += w * ny
                g[5 * j + 2] += w * rc
                g[5 * j + 3] += w * rc
                g[5 * j + 4] += w * (-nx * (ee[1] - e[1]) + ny * (ee[0] - e[0]))
            return
        c, e = kin[i][0], kin[i][1]
        rc = -nx * (p[1] - c[1]) + ny * (p[0] - c[0])  # n . perp(p - c)
        g[5 * i] += sign * nx
        g[5 * i + 1] += sign * ny
        g[5 * i + 2] += sign * rc
        if kind == "link1":
            g[5 * i + 3] += sign * rc
        elif kind == "link2":
            g[5 * i + 3] += sign * rc
            g[5 * i + 4] += sign * (-nx * (p[1] - e[1]) + ny * (p[0] - e[0]))

    # ------------------------------------------------------------------ queries
    def _candidates(
        self, kin: list[tuple], cen: NDArray[np.complex128], t: float, limit: float
    ) -> tuple[list, list]:
        """Flat pair indices ``b * O + o`` (ascending) whose lower bound is below ``limit`` [m]
        (all pairs for ``limit = inf``), and per pair whether the cores are certainly apart."""
        pb = self.bounds
        if limit == _INF:
            dist = pb.distances(cen, t)
            return list(range(dist.size)), pb.apart(dist).ravel().tolist()
        if self._use_fcl:
            bp = self.broadphase
            bp.update_bodies(kin, self._centroid(kin))
            bp.update_obstacles(self._obstacle_shapes(t), max(limit, 0.0) + 1e-6, t, self._moving)
            n_o = len(self.obstacles)
            cb, co = cen.tolist(), pb.centres(t).tolist()
            pairs = bp.candidates()
            flat = [b * n_o + o for b, o in pairs]
            dists = [abs(cb[b] - co[o]) for b, o in pairs]
        else:
            dist = pb.distances(cen, t)
            keep = pb.below(dist, limit)
            flat, dists = keep.tolist(), dist.ravel()[keep].tolist()
        out, apart = [], []
        lim = limit + _SLACK
        oc = pb.centres(t)
        for k, dk in zip(flat, dists):
            lb, hint = self._refine(k, dk, kin, oc)
            if lb < lim:
                out.append(k)
                apart.append(hint)
        return out, apart

    def _refine(
        self, k: int, dist: float, kin: list[tuple], oc: NDArray[np.complex128]
    ) -> tuple[float, bool]:
        """Per-pair lower bound and disjointness promise of flat pair ``k`` (centre distance
        ``dist``; ``oc`` the obstacle centres): :meth:`PairBounds.refine`, or its segment form for
        capsule links."""
        b, o = divmod(k, self._n_obs)
        seg = self._segment[b]
        if seg is None:
            return self.bounds.refine(k, dist)
        ends = kin[seg[0]]
        (ax, ay), (bx, by) = ends[seg[1]], ends[seg[1] + 1]
        return self.bounds.refine_segment(k, complex(oc[o]), ax, ay, bx, by)

    def _platform_bound(self, kin: list[tuple], u: int, v: int, bu: int, bv: int) -> float:
        """Lower bound of a platform pair's distance (both on the floor: footprints only)."""
        (xu, yu), (xv, yv) = kin[u][0], kin[v][0]
        return math.hypot(xu - xv, yu - yv) - self._radius[bu] - self._radius[bv]

    def clearances(
        self,
        q: ArrayLike,
        t: float = 0.0,
        cutoff: float | None = None,
        gradients: bool = False,
        platform_pairs: bool | None = None,
    ) -> Clearances:
        """Signed distances of every body-obstacle pair and every platform pair at q, time t [s].

        With ``cutoff`` [m], only pairs with distance < cutoff are returned (the broad phase skips
        far pairs). ``gradients=True`` fills ``grad_q`` (P, 5N): d(distance)/dq = n^T (J_body -
        J_other) at the witness points. Rows: body-obstacle pairs ordered by (body, obstacle),
        then platform pairs ordered by (robot, other); ``platform_pairs=False`` leaves those out
        (default: the world's :attr:`platform_pairs`).
        """
        qq = self._check_q(q)
        t = self._check_t(t)
        if cutoff is None:
            limit = _INF
        else:
            limit = float(cutoff)
            if math.isnan(limit):
                raise GeometryError("cutoff must be a number [m] or None, got NaN")
        kin, cen = self._pose(qq)
        rows: list[tuple] = []
        n_o = len(self.obstacles)
        if n_o:
            flat, apart = self._candidates(kin, cen, t, limit)
            shapes: dict[int, Prism] = {}
            bodies = self.bodies
            for k, hint in zip(flat, apart):
                b, o = divmod(k, n_o)
                sa = shapes.get(b)
                if sa is None:
                    sa = shapes[b] = self._body_prism(b, kin)
                if self._any_mesh and self._is_mesh[o]:
                    d, pa, pb, n = self._pair_distance(sa, o, t)
                else:
                    d, pa, pb, n = prism_distance(*sa, *self._obstacle_prism(o, t), disjoint=hint)
                if d < limit or limit == _INF:
                    kind, i = bodies[b]
                    rows.append((d, kind, i, o, False, pa, pb, n, b, -1))
        if self.platform_pairs and platform_pairs is not False:
            for u, v, bu, bv in self._platform_pairs:
                if limit != _INF and self._platform_bound(kin, u, v, bu, bv) >= limit + _SLACK:
                    continue
                d, pa, pb, n = prism_distance(*self._body_prism(bu, kin), *self._body_prism(bv, kin))
                if d < limit or limit == _INF:
                    rows.append((d, "platform", u, v, True, pa, pb, n, bu, bv))
        return self._assemble(rows, kin, gradients)

    def _assemble(self, rows: list[tuple], kin: list[tuple], gradients: bool) -> Clearances:
        p = len(rows)
        if p:  # one array per dtype, the fields are column views
            flat: list[float] = []
            for r in rows:
                flat.append(r[0])
                flat += r[5]
                flat += r[6]
                flat += r[7]
            num = np.array(flat).reshape(p, 10)
            ids = np.array([(r[2], r[3], r[4], r[8]) for r in rows], dtype=int)
            res = Clearances(
                distance=num[:, 0],
                kind=self._kind_of[ids[:, 3]],
                robot=ids[:, 0],
                other=ids[:, 1],
                is_robot_pair=ids[:, 2] != 0,
                p_body=num[:, 1:4],
                p_other=num[:, 4:7],
                normal=num[:, 7:10],
            )
        else:
            res = Clearances(
                distance=np.empty(0),
                kind=np.empty(0, dtype="<U8"),
                robot=np.empty(0, dtype=int),
                other=np.empty(0, dtype=int),
                is_robot_pair=np.empty(0, dtype=bool),
                p_body=np.empty((0, 3)),
                p_other=np.empty((0, 3)),
                normal=np.empty((0, 3)),
            )
        if gradients:
            g = np.zeros((p, DOF_PER_ROBOT * self._n))
            for k, r in enumerate(rows):
                n = r[7]
                if n[0] == 0.0 and n[1] == 0.0:
                    continue  # vertical normal: horizontal motion does not change the distance
                self._grad_row(g[k], 1.0, r[8], n[0], n[1], r[5], kin)
                if r[9] >= 0:
                    self._grad_row(g[k], -1.0, r[9], n[0], n[1], r[6], kin)
            res.grad_q = g
        return res

    def clearances_z(
        self,
        z: ArrayLike,
        model: Any,
        t: float = 0.0,
        cutoff: float | None = None,
        gradients: bool = False,
    ) -> Clearances:
        """:meth:`clearances` at q = model.q_from_z(z) (a :class:`~npd_mpc.reduced.ReducedModel`);
        with ``gradients`` also ``grad_z = grad_q @ model.dq_dz(z)`` (P, 2+3N)."""
        zz = np.asarray(z, dtype=float)
        if not math.isfinite(zz.sum()) and not np.all(np.isfinite(zz)):
            raise GeometryError("z must be finite (no NaN/inf)")
        res = self.clearances(model.q_from_z(zz), t=t, cutoff=cutoff, gradients=gradients)
        if gradients:
            assert res.grad_q is not None
            # nothing close (common far from obstacles): skip the Jacobian
            res.grad_z = res.grad_q @ model.dq_dz(zz) if len(res) else np.zeros((0, zz.size))
        return res

    def min_clearance(self, q: ArrayLike, t: float = 0.0) -> float:
        """Smallest signed distance over all pairs [m] (inf if there are none).

        Branch and bound: exact distances in increasing order of the pairs' lower bounds, stopping
        when no remaining bound is below the best distance found."""
        kin, cen = self._pose(self._check_q(q))
        best = self._min_obstacle(kin, cen, self._check_t(t), _INF)
        return self._min_platform(kin, best) if self.platform_pairs else best

    def min_clearance_split(self, q: ArrayLike, t: float = 0.0) -> tuple[float, float]:
        """(smallest body-obstacle clearance, smallest platform-pair clearance) [m] at q, time t
        [s]; inf where there is no such pair (as :meth:`min_clearance`, per group)."""
        kin, cen = self._pose(self._check_q(q))
        obstacle = self._min_obstacle(kin, cen, self._check_t(t), _INF)
        return obstacle, self._min_platform(kin, _INF) if self.platform_pairs else _INF

    def _min_obstacle(
        self, kin: list[tuple], cen: NDArray[np.complex128], t: float, best: float
    ) -> float:
        """min(best, smallest body-obstacle distance) by branch and bound [m]."""
        n_o = len(self.obstacles)
        if not n_o:
            return best
        pb = self.bounds
        dist = pb.distances(cen, t)
        lbc = pb.coarse(dist).ravel()
        dist = dist.ravel()
        oc = pb.centres(t)
        k = int(lbc.argmin())
        if lbc[k] < best:  # the most promising pair first: a tight bound for the others
            b, o = divmod(k, n_o)
            hint = self._refine(k, float(dist[k]), kin, oc)[1]
            d = self._pair_distance(self._body_prism(b, kin), o, t, hint)[0]
            best = min(best, d)
        cand = (lbc < best).nonzero()[0]
        if cand.size > 1:
            cand = cand[np.argsort(lbc[cand], kind="stable")]
        shapes: dict[int, Prism] = {}
        for k, coarse, dk in zip(cand.tolist(), lbc[cand].tolist(), dist[cand].tolist()):
            if coarse >= best:
                break
            lb, hint = self._refine(k, dk, kin, oc)
            if lb >= best:
                continue
            b, o = divmod(k, n_o)
            sa = shapes.get(b)
            if sa is None:
                sa = shapes[b] = self._body_prism(b, kin)
            if self._any_mesh and self._is_mesh[o]:
                d = self._pair_distance(sa, o, t)[0]
            else:
                d = prism_distance(*sa, *self._obstacle_prism(o, t), disjoint=hint)[0]
            if d < best:
                best = d
        return best

    def _min_platform(self, kin: list[tuple], best: float) -> float:
        """min(best, smallest platform-pair distance) [m]."""
        for (u, v, bu, bv), cyl in zip(self._platform_pairs, self._platform_cyl):
            if cyl is not None:  # exactly what prism_distance computes for two cylinders
                (xu, yu), (xv, yv) = kin[u][0], kin[v][0]
                d = max(math.hypot(xu - xv, yu - yv) - cyl[0] - cyl[1], cyl[2])
            elif self._platform_bound(kin, u, v, bu, bv) < best:
                d = prism_distance(*self._body_prism(bu, kin), *self._body_prism(bv, kin))[0]
            else:
                continue
            if d < best:
                best = d
        return best

    #: Above this many (body, obstacle) pairs :meth:`obstacle_clearance_bounds` evaluates the
    #: broad phase pose by pose instead of compiling one CasADi expression of every pair.
    COMPILED_BOUND_PAIRS = 4000

    @functools.cached_property
    def _bounds_fn(self) -> Any:
        """The refined broad-phase lower bound of the body-obstacle clearance at one (q, t),
        compiled: ~3 us against ~60 us of small numpy operations for a single pose."""
        import casadi as ca

        q, t = ca.SX.sym("q", DOF_PER_ROBOT * self._n), ca.SX.sym("t")
        centres: list[tuple[Any, ...]] = []  # (x, y) circle centres or (ax, ay, bx, by) segments
        sx: Any = 0.0
        sy: Any = 0.0
        for i in range(self._n):
            x, y, phi, al, be = (q[DOF_PER_ROBOT * i + k] for k in range(DOF_PER_ROBOT))
            a1, a2 = phi + al, phi + al + be
            ex, ey = x + self._l1[i] * ca.cos(a1), y + self._l1[i] * ca.sin(a1)
            px, py = ex + self._l2[i] * ca.cos(a2), ey + self._l2[i] * ca.sin(a2)
            links = [(x, y, ex, ey), (ex, ey, px, py)]
            centres.append((x, y))
            for k, (x0, y0, x1, y1) in enumerate(links):  # capsules: their segment (tighter)
                seg = self._segment[3 * i + 1 + k] is not None
                centres.append((x0, y0, x1, y1) if seg else (0.5 * (x0 + x1), 0.5 * (y0 + y1)))
            sx, sy = sx + px, sy + py
        if self.geometry.object is not None:
            centres.append((sx / self._n, sy / self._n))
        lb = self.bounds.refined_min_expr(centres, t) - _SLACK
        return ca.Function("clearance_bound", [q, t], [lb])

    def _bounds_block(self, k: int) -> Any:
        """:attr:`_bounds_fn` mapped over k poses: (5N, k) configurations, (k,) times -> (k,)."""
        from ..team import NumericFunction

        cache = self.__dict__.setdefault("_bounds_blocks", {})
        fn = cache.get(k)
        if fn is None:
            if len(cache) >= 8:
                cache.clear()
            fn = cache[k] = NumericFunction(self._bounds_fn.map(k))
        return fn

    def clearance_bounds(self, qs: ArrayLike, times: ArrayLike | float = 0.0) -> tuple[FloatArray, FloatArray]:
        """(:meth:`obstacle_clearance_bounds`, :meth:`platform_clearances`) of K poses: the
        per-step query of the simulator's ``"minimum"`` clearance mode."""
        Q = np.asarray(qs, dtype=float).reshape(-1, DOF_PER_ROBOT * self._n)
        return self.obstacle_clearance_bounds(Q, times), self.platform_clearances(Q)

    def obstacle_clearance_bounds(self, qs: ArrayLike, times: ArrayLike | float = 0.0) -> FloatArray:
        """(K,) lower bounds [m] of the smallest body-obstacle clearance at K configurations ``qs``
        (K, 5N) and times ``times`` (K,) [s]: the broad phase's per-pair bound (bounding circles,
        segments for capsule links, height intervals), minimised over the pairs. Never above the
        exact value (:meth:`min_clearance_obstacles`): a pose whose bound is above some level
        cannot come closer, so callers evaluate the exact clearance only where it matters
        (``inf`` without obstacles). Compiled for all K at once; for worlds above
        :attr:`COMPILED_BOUND_PAIRS` pairs, the coarse circle bound pose by pose."""
        Q = np.asarray(qs, dtype=float).reshape(-1, DOF_PER_ROBOT * self._n)
        ts = np.broadcast_to(np.asarray(times, dtype=float), (Q.shape[0],))
        if len(self.bodies) * self._n_obs <= self.COMPILED_BOUND_PAIRS:
            return self._bounds_block(Q.shape[0])(Q.T, ts).reshape(-1).copy()
        pb = self.bounds
        out = np.array([pb.coarse(pb.distances(self._pose(q)[1], float(t))).min()
                        for q, t in zip(Q, ts)])
        return out - _SLACK

    def platform_clearances(self, qs: ArrayLike, robot: int | None = None) -> FloatArray:
        """(K,) exact smallest platform-pair distance [m] at K configurations ``qs`` (K, 5N), the
        platform part of :meth:`min_clearance` (``inf`` without platform pairs). Cylinder pairs
        are evaluated for all K at once in closed form, other pairs pose by pose; with ``robot``
        only the pairs of that robot."""
        Q = np.asarray(qs, dtype=float).reshape(-1, DOF_PER_ROBOT * self._n)
        out = np.full(Q.shape[0], np.inf)
        if not (self.platform_pairs and self._platform_pairs):
            return out
        pairs = [(pair, c) for pair, c in zip(self._platform_pairs, self._platform_cyl)
                 if robot is None or robot in pair[:2]]
        cyl = [(u, v, c) for (u, v, _, _), c in pairs if c is not None]
        if cyl:
            c = Q[:, 0::5] + 1j * Q[:, 1::5]
            iu, iv = [u for u, _, _ in cyl], [v for _, v, _ in cyl]
            rsum = np.array([a + b for _, _, (a, b, _) in cyl])
            floor = np.array([h for _, _, (_, _, h) in cyl])
            d = np.maximum(np.abs(c[:, iu] - c[:, iv]) - rsum, floor)
            out = d.min(axis=1)
        others = [pair for pair, c in pairs if c is None]
        if others:  # some box platforms: exact, pose by pose
            for k, q in enumerate(Q):
                kin = self._kinematics(q)
                for u, v, bu, bv in others:
                    if self._platform_bound(kin, u, v, bu, bv) < out[k]:
                        d = prism_distance(*self._body_prism(bu, kin), *self._body_prism(bv, kin))[0]
                        out[k] = min(out[k], d)
        return out

    def min_clearance_obstacles(self, q: ArrayLike, t: float = 0.0) -> float:
        """Smallest body-obstacle signed distance [m] at ``q``, time ``t`` [s] (inf without
        obstacles): :meth:`min_clearance` without the platform pairs."""
        kin, cen = self._pose(self._check_q(q))
        return self._min_obstacle(kin, cen, self._check_t(t), _INF)

    def min_clearance_z(self, z: ArrayLike, model: Any, t: float = 0.0) -> float:
        """:meth:`min_clearance` at q = model.q_from_z(z) (a
        :class:`~npd_mpc.reduced.ReducedModel`) [m]."""
        zz = np.asarray(z, dtype=float)
        if not math.isfinite(zz.sum()) and not np.all(np.isfinite(zz)):
            raise GeometryError("z must be finite (no NaN/inf)")
        return self.min_clearance(model.q_from_z(zz), t)

    def in_collision(self, q: ArrayLike, t: float = 0.0) -> bool:
        """True if any pair penetrates (signed distance < 0); stops at the first one found."""
        qq = self._check_q(q)
        t = self._check_t(t)
        kin, cen = self._pose(qq)
        n_o = len(self.obstacles)
        if n_o:
            flat, apart = self._candidates(kin, cen, t, 0.0)
            for k, hint in zip(flat, apart):
                b, o = divmod(k, n_o)
                sa = self._body_prism(b, kin)
                if self._pair_distance(sa, o, t, hint)[0] < 0.0:
                    return True
        if self.platform_pairs:
            for u, v, bu, bv in self._platform_pairs:
                if self._platform_bound(kin, u, v, bu, bv) < _SLACK:
                    sa, sb = self._body_prism(bu, kin), self._body_prism(bv, kin)
                    if prism_distance(*sa, *sb)[0] < 0.0:
                        return True
        return False

    def swept_clearances(
        self,
        q: ArrayLike,
        displacements: ArrayLike,
        times: ArrayLike | None = None,
        t0: float = 0.0,
        bodies: ArrayLike | None = None,
        cutoff: float = _INF,
    ) -> FloatArray:
        """Exact minimum signed distance [m] of every body to every obstacle while the formation at
        ``q`` translates rigidly along a polyline, shape (B, O) (rows in :attr:`bodies` order).

        The formation is at ``q`` shifted by ``displacements[k]`` (K, 2) [m] at time ``t0 +
        times[k]`` [s] and moves straight (at constant velocity) between samples; obstacles move
        with their own velocities. Relative to an obstacle, a body then sweeps one straight
        segment per interval, and the set a rounded prism sweeps along a segment is again a
        rounded prism (core: the convex hull of the core and its translate,
        :func:`~.analytic.swept_core`), so each interval costs one exact prism distance.

        Parameters
        ----------
        q:
            Configuration (5N,) at displacement (0, 0) (``displacements[0]`` is usually 0).
        displacements:
            (K, 2) rigid translations [m], K >= 1 (K = 1: a single pose, no motion).
        times:
            (K,) times [s] after ``t0``; needed only if some obstacle moves.
        t0:
            Time [s] at which the obstacles are taken (``times`` are relative to it).
        bodies:
            Optional boolean mask (B,): only those rows are computed, the others are ``inf``.
        cutoff:
            Pairs whose bounding capsules (body circle swept along the motion, obstacle circle)
            stay at least ``cutoff`` [m] apart get that lower bound (>= ``cutoff``) instead of
            the exact value, so ``result >= cutoff`` tests are unchanged and far pairs cost
            nothing. Default: every pair exact.

        Exact where the body stays clear; if some pose penetrates, the value is negative (the
        penetration of the swept set, at least as deep as any single pose's). Mesh obstacles:
        a lower bound of the smallest distance over the motion, tight to ~1e-6 m for convex
        parts (see :meth:`~.mesh.MeshObstacle.swept_distance`), and below a finite ``cutoff``
        only a bound below it. Platform pairs are
        unaffected by a rigid translation and are not part of the result.
        """
        kin = self._kinematics(self._check_q(q))
        t0 = self._check_t(t0, "t0")
        disp = np.asarray(displacements, dtype=float)
        if disp.ndim != 2 or disp.shape[1] != 2 or disp.shape[0] < 1:
            raise GeometryError(
                f"displacements must be a (K, 2) array with K >= 1 [m], got shape {disp.shape}"
            )
        if not np.all(np.isfinite(disp)):
            raise GeometryError("displacements must be finite (no NaN/inf)")
        if times is None:
            if self._moving:
                raise GeometryError("times are needed when some obstacle moves (a (K,) array [s])")
            ts = np.zeros(disp.shape[0])
        else:
            ts = np.asarray(times, dtype=float)
            if ts.shape != (disp.shape[0],) or not np.all(np.isfinite(ts)):
                raise GeometryError(
                    f"times must be a finite ({disp.shape[0]},) array [s], got shape {ts.shape}"
                )
        n_b = len(self.bodies)
        mask = np.ones(n_b, dtype=bool) if bodies is None else np.asarray(bodies, dtype=bool)
        if mask.shape != (n_b,):
            raise GeometryError(f"bodies must be a boolean mask of shape ({n_b},), got {mask.shape}")
        shapes = self._body_shapes(kin)
        obstacles = self._obstacle_shapes(t0)
        out = np.full((n_b, len(obstacles)), np.inf)
        rows = np.flatnonzero(mask).tolist()
        circles = bounds(shapes) if cutoff < _INF else []
        obs_circles = bounds(obstacles) if cutoff < _INF else []
        swept: dict[tuple[float, float], tuple[list, dict]] = {}  # per obstacle velocity
        for k, (core_b, rb, b0, b1, sb) in enumerate(obstacles):
            vel = self.obstacles[k].velocity
            entry = swept.get(vel)
            if entry is None:
                rel = (disp - np.outer(ts, vel)).tolist()  # translation relative to the obstacle
                segs = list(zip(rel[:-1], rel[1:])) or [(rel[0], rel[0])]
                entry = swept[vel] = (segs, {})
            segs, cores = entry
            for b in rows:
                _, ra, a0, a1, sa = shapes[b]
                if circles:  # bounding capsule of the motion vs the obstacle's circle
                    lb = min(_capsule_bound(circles[b], obs_circles[k], x0, y0, x1, y1)
                             for (x0, y0), (x1, y1) in segs)
                    if lb >= cutoff:
                        out[b, k] = lb
                        continue
                if self._is_mesh[k]:
                    out[b, k] = self._mesh_swept(k, shapes[b], segs, t0, cutoff)
                    continue
                body_cores = cores.get(b)
                if body_cores is None:
                    body_cores = cores[b] = [swept_core(shapes[b][0], x0, y0, x1, y1)
                                             for (x0, y0), (x1, y1) in segs]
                best = _INF
                for core in body_cores:
                    d = prism_distance(core, ra, a0, a1, sa, core_b, rb, b0, b1, sb)[0]
                    if d < best:
                        best = d
                out[b, k] = best
        return out

    def time_to_contact(
        self,
        q: ArrayLike,
        velocity: ArrayLike,
        t0: float = 0.0,
        horizon: float = 60.0,
        tol: float = 1e-4,
    ) -> float:
        """First time [s] after ``t0`` at which a body touches an obstacle while the formation at
        ``q`` translates rigidly with ``velocity`` (vx, vy) [m/s] and the obstacles move with their
        own velocities; ``inf`` if not within ``horizon`` [s].

        Exact per pair up to ``tol`` [m] and never later than the true contact: the footprints'
        signed distance along a straight relative motion is convex in time, so Newton steps from
        the left never overshoot the root. Platform pairs are unaffected by a rigid translation
        and are ignored. Returns 0.0 if a body already touches an obstacle.
        """
        qq = self._check_q(q)
        v = np.asarray(velocity, dtype=float)
        if v.shape != (2,) or not np.all(np.isfinite(v)):
            raise GeometryError(f"velocity must be a finite (vx, vy) pair [m/s], got {velocity!r}")
        if not (math.isfinite(t0) and horizon >= 0 and tol > 0):
            raise GeometryError("t0 must be finite, horizon >= 0 and tol > 0")
        kin = self._kinematics(qq)
        shapes = self._body_shapes(kin)
        obs = self._obstacle_shapes(float(t0))
        bb, ob = bounds(shapes), bounds(obs)
        # Bounding circles give, per pair, the earliest time contact is possible at all; pairs are
        # then refined in that order and the search stops as soon as no pair can beat the best.
        queue = []
        for b, (_, _, a0, a1, sa) in enumerate(shapes):
            for k, (_, _, b0, b1, sb) in enumerate(obs):
                delta = contact_slack(a0, a1, sa, b0, b1, sb)
                if delta == -math.inf:
                    continue  # vertically clear: a horizontal motion can never make contact
                wx = v[0] - self.obstacles[k].velocity[0]
                wy = v[1] - self.obstacles[k].velocity[1]
                s_in = circle_entry(bb[b], ob[k], delta, wx, wy)
                if s_in <= horizon:
                    queue.append((s_in, b, k, delta, wx, wy))
        queue.sort()
        best = math.inf
        for s_in, b, k, delta, wx, wy in queue:
            if s_in >= best:
                break
            if self._is_mesh[k]:
                best = min(best, self._mesh_contact(k, shapes[b], t0, wx, wy, s_in,
                                                    min(best, horizon), tol))
                continue
            core_a, ra = shapes[b][0], shapes[b][1]
            core_b, rb = obs[k][0], obs[k][1]
            s = first_contact(
                core_a, ra, core_b, rb, delta, wx, wy, min(best, horizon), tol, s0=s_in
            )
            best = min(best, s)
        return best if best <= horizon else math.inf

    #: Mesh obstacles: time to contact takes at most this many advancement steps.
    MESH_MAX_STEPS = 400

    def _mesh_swept(self, k: int, prism: Prism, segs: list, t0: float, cutoff: float) -> float:
        """:meth:`~.mesh.MeshObstacle.swept_distance` of body ``prism`` along the relative
        polyline ``segs`` [m] to mesh ``k`` at ``t0`` [s]."""
        mesh = self.obstacles[k]
        assert isinstance(mesh, MeshObstacle)
        return mesh.swept_distance(prism, segs, t0, cutoff)

    def _mesh_contact(self, k: int, prism: Prism, t0: float, wx: float, wy: float, s: float,
                      limit: float, tol: float) -> float:
        """First time [s] >= ``s`` at which body ``prism`` moving with relative velocity (wx, wy)
        [m/s] comes within ``tol`` [m] of mesh ``k`` (inf if not before ``limit``), by
        conservative advancement: the distance d falls at most |w| per second, so s += d / |w|
        never passes the contact."""
        from .mesh import fcl_body

        mesh = self.obstacles[k]
        assert isinstance(mesh, MeshObstacle)
        obj = fcl_body(prism)
        speed = math.hypot(wx, wy)
        for _ in range(self.MESH_MAX_STEPS):
            d = mesh.distance(prism, t0, (-wx * s, -wy * s), obj)[0]
            if d <= tol:
                return s
            if speed == 0.0:
                return _INF
            s += d / speed
            if s > limit:
                return _INF
        return s  # still approaching after MESH_MAX_STEPS steps: a time no later than contact


def _capsule_bound(a: tuple, b: tuple, x0: float, y0: float, x1: float, y1: float) -> float:
    """Lower bound [m] of the distance between bounding volume ``a`` (cx, cy, R, z0, z1, s3 of
    :func:`~.bounds.bounds`) translated along the segment (x0, y0) -> (x1, y1) and ``b``."""
    ax, ay = a[0] + x0, a[1] + y0
    ex, ey = x1 - x0, y1 - y0
    ee = ex * ex + ey * ey
    u = ((b[0] - ax) * ex + (b[1] - ay) * ey) / ee if ee > 0.0 else 0.0
    u = 0.0 if u < 0.0 else (1.0 if u > 1.0 else u)
    dxy = math.hypot(b[0] - ax - u * ex, b[1] - ay - u * ey) - a[2] - b[2]
    g = max(b[3] - a[4], a[3] - b[4])
    if dxy > 0.0 and g > 0.0:
        return math.hypot(dxy, g) - a[5] - b[5]
    return max(dxy, g) - a[5] - b[5]
