"""The world: the team's bodies and the obstacles, clearances, gradients and time to contact.

Broad phase: python-fcl's ``DynamicAABBTreeCollisionManager``. Every robot body is an FCL object
(cylinder / box platform, capsule / box links, cylinder / box object) moved to the current pose, and
every obstacle is registered as its AABB inflated by the requested cut-off, so the AABB tree reports
a superset of the pairs closer than the cut-off and far pairs cost nothing.

Narrow phase: the exact 2-D-plus-height computation of :mod:`.analytic`, NOT FCL's distance. Reason
(measured on thousands of random poses, see tests/test_geometry.py and the report): python-fcl 0.7
(both GST_LIBCCD and GST_INDEP) returns distances off by up to ~1e-4 m whenever a curved shape
(cylinder, capsule) is involved (GJK stops at its internal tolerance, which python-fcl does not
expose), and penetration depths off by ~1e-6 m (EPA tolerance); only polytope pairs (box / convex
mesh) are exact. All bodies here are vertical extrusions, so the analytic form is exact for every
pair and also gives a well-defined unit normal when the witness points coincide (touching), which
FCL's nearest points cannot. The tests cross-check it against FCL (exact pairs), closed forms and
shapely.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import fcl
import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import GeometryError
from ..team import DOF_PER_ROBOT, Team
from .analytic import contact_slack, footprint_distance, prism_distance
from .shapes import (
    BoxObstacle,
    CylinderObstacle,
    Obstacle,
    PolygonObstacle,
    TeamGeometry,
    rectangle,
)

FloatArray = NDArray[np.float64]

#: Body kinds, in the order of :attr:`World.bodies` for each robot.
KINDS = ("platform", "link1", "link2", "object")
_H = math.sqrt(0.5)


@dataclass
class Clearances:
    """Signed distances over body pairs (arrays of length P, one entry per pair).

    Attributes
    ----------
    distance:
        Signed distance [m]; negative = penetration depth.
    kind:
        Body kind of the robot side: ``"platform"``, ``"link1"``, ``"link2"`` or ``"object"``.
    robot:
        Robot index of the body (-1 for the object).
    other:
        Obstacle index, or the other robot's index for platform pairs.
    is_robot_pair:
        True for platform-platform pairs.
    p_body, p_other:
        Witness points (P, 3) [m] on the body and on the other; ``p_body - p_other = distance *
        normal``.
    normal:
        Unit normal (P, 3) pointing from the other to the body (moving the body along it increases
        the distance).
    grad_q:
        d(distance)/dq, (P, 5N), or None if gradients were not requested.
    grad_z:
        d(distance)/dz, (P, 2+3N) (from :meth:`World.clearances_z`), else None.
    """

    distance: FloatArray
    kind: NDArray[np.str_]
    robot: NDArray[np.int_]
    other: NDArray[np.int_]
    is_robot_pair: NDArray[np.bool_]
    p_body: FloatArray
    p_other: FloatArray
    normal: FloatArray
    grad_q: FloatArray | None = None
    grad_z: FloatArray | None = None

    def __len__(self) -> int:
        return int(self.distance.shape[0])

    @property
    def min(self) -> float:
        """Smallest signed distance [m] (inf if there is no pair)."""
        return float(self.distance.min()) if len(self) else math.inf

    def argmin(self) -> int:
        """Index of the closest pair; raises ValueError if there is no pair."""
        if not len(self):
            raise ValueError("no pairs: nothing within the cut-off (min is inf)")
        return int(np.argmin(self.distance))


class World:
    """Robots' bodies and obstacles, built once; queried per configuration.

    Parameters
    ----------
    team:
        The team (link lengths).
    geometry:
        Per-robot bodies and the grasped object (``len(geometry.robots) == team.n_robots``).
    obstacles:
        :class:`CylinderObstacle`, :class:`BoxObstacle`, :class:`PolygonObstacle` (static or with a
        constant velocity).
    platform_pairs:
        Also report platform-platform pairs (robots must not hit each other).
    """

    def __init__(
        self,
        team: Team,
        geometry: TeamGeometry,
        obstacles: Sequence[Obstacle] = (),
        platform_pairs: bool = True,
    ) -> None:
        if len(geometry.robots) != team.n_robots:
            raise GeometryError(
                f"geometry has {len(geometry.robots)} robots but the team has {team.n_robots}"
            )
        obs = tuple(obstacles)
        for k, o in enumerate(obs):
            if not isinstance(o, (CylinderObstacle, BoxObstacle, PolygonObstacle)):
                raise GeometryError(f"obstacle {k} is not an obstacle shape: {o!r}")
        self.team = team
        self.geometry = geometry
        self.obstacles = obs
        self.platform_pairs = bool(platform_pairs)
        self._n = team.n_robots
        self._l1 = [float(v) for v in team.l1]
        self._l2 = [float(v) for v in team.l2]
        self._moving = any(o.velocity != (0.0, 0.0) for o in obs)
        # bodies: (kind, robot); FCL objects for the broad phase
        self.bodies: list[tuple[str, int]] = []
        self._fcl_bodies: list[Any] = []
        for i, rg in enumerate(geometry.robots):
            if rg.platform_shape == "cylinder":
                g: Any = fcl.Cylinder(rg.platform_radius, rg.platform_height)
            else:
                g = fcl.Box(rg.platform_size[0], rg.platform_size[1], rg.platform_height)
            self.bodies.append(("platform", i))
            self._fcl_bodies.append(fcl.CollisionObject(g))
            for kind, ll in (("link1", self._l1[i]), ("link2", self._l2[i])):
                if rg.link_shape == "capsule":
                    g = fcl.Capsule(rg.link_radius, ll)
                else:
                    g = fcl.Box(ll, 2 * rg.link_radius, 2 * rg.link_radius)
                self.bodies.append((kind, i))
                self._fcl_bodies.append(fcl.CollisionObject(g))
        og = geometry.object
        if og is not None:
            h = og.top - og.bottom
            g = fcl.Cylinder(og.radius, h) if og.shape == "cylinder" else fcl.Box(*og.size, h)
            self.bodies.append(("object", -1))
            self._fcl_bodies.append(fcl.CollisionObject(g))
        self._body_keys: dict[tuple, list[int]] = {}
        self._body_manager: Any = None
        self._obs_manager: Any = None
        self._obs_proxies: list[Any] = []
        self._obs_keys: dict[tuple, list[int]] = {}
        self._proxy_margin: float | None = None
        self._proxy_t: float | None = None
        self._obs_cache_t: float | None = None
        self._obs_cache: list[tuple] = []

    # ------------------------------------------------------------------ validation & kinematics
    def _check_q(self, q: ArrayLike) -> FloatArray:
        arr = np.asarray(q, dtype=float)
        if arr.shape == (self._n, DOF_PER_ROBOT):
            arr = arr.reshape(-1)
        if arr.shape != (DOF_PER_ROBOT * self._n,):
            raise GeometryError(
                f"q must have 5N = {DOF_PER_ROBOT * self._n} entries, got shape {arr.shape}"
            )
        if not np.all(np.isfinite(arr)):
            k = int(np.argwhere(~np.isfinite(arr))[0, 0])
            raise GeometryError(
                f"q has a non-finite entry {arr[k]} at index {k} (robot {k // DOF_PER_ROBOT}); "
                "positions must be finite"
            )
        return arr

    def _kinematics(self, q: FloatArray) -> list[tuple]:
        """Per robot: (c, e, ee, phi, alpha+phi, alpha+beta+phi) with 2-D points as tuples."""
        out = []
        ql = q.tolist()
        for i in range(self._n):
            x, y, phi, al, be = ql[5 * i : 5 * i + 5]
            a1, a2 = phi + al, phi + al + be
            ex, ey = x + self._l1[i] * math.cos(a1), y + self._l1[i] * math.sin(a1)
            px, py = ex + self._l2[i] * math.cos(a2), ey + self._l2[i] * math.sin(a2)
            out.append(((x, y), (ex, ey), (px, py), phi, a1, a2))
        return out

    def _body_shapes(self, kin: list[tuple]) -> list[tuple]:
        """Rounded-prism description (core, r2, z0, z1, s3) of every body, in ``bodies`` order."""
        shapes = []
        for i, rg in enumerate(self.geometry.robots):
            c, e, ee, phi, a1, a2 = kin[i]
            if rg.platform_shape == "cylinder":
                shapes.append(([c], rg.platform_radius, 0.0, rg.platform_height, 0.0))
            else:
                core = rectangle(c, rg.platform_size[0], rg.platform_size[1], phi)
                shapes.append((core, 0.0, 0.0, rg.platform_height, 0.0))
            r, h = rg.link_radius, rg.arm_height
            for p0, p1, ang, ll in ((c, e, a1, self._l1[i]), (e, ee, a2, self._l2[i])):
                if rg.link_shape == "capsule":
                    shapes.append(([p0, p1], 0.0, h, h, r))
                else:
                    mid = (0.5 * (p0[0] + p1[0]), 0.5 * (p0[1] + p1[1]))
                    shapes.append((rectangle(mid, ll, 2 * r, ang), 0.0, h - r, h + r, 0.0))
        og = self.geometry.object
        if og is not None:
            pc = self._centroid(kin)
            if og.shape == "cylinder":
                shapes.append(([pc], og.radius, og.bottom, og.top, 0.0))
            else:
                shapes.append((rectangle(pc, og.size[0], og.size[1], og.yaw), 0.0, og.bottom,
                               og.top, 0.0))
        return shapes

    def _centroid(self, kin: list[tuple]) -> tuple[float, float]:
        return (sum(k[2][0] for k in kin) / self._n, sum(k[2][1] for k in kin) / self._n)

    def _obstacle_shapes(self, t: float) -> list[tuple]:
        """(core, r2, z0, z1, 0.0) of every obstacle at time ``t`` (cached per t)."""
        if self._obs_cache_t is None or (self._moving and t != self._obs_cache_t):
            self._obs_cache = []
            for o in self.obstacles:
                core, r2 = o.footprint(t)
                self._obs_cache.append((core, r2, o.bottom, o.top, 0.0))
            self._obs_cache_t = t
        return self._obs_cache

    # ------------------------------------------------------------------ broad phase (FCL)
    def _update_fcl_bodies(self, kin: list[tuple], shapes: list[tuple]) -> None:
        b = 0
        for i, rg in enumerate(self.geometry.robots):
            c, e, ee, phi, a1, a2 = kin[i]
            o = self._fcl_bodies[b]
            o.setTranslation(np.array([c[0], c[1], 0.5 * rg.platform_height]))
            if rg.platform_shape == "box":
                o.setQuatRotation(np.array([math.cos(phi / 2), 0.0, 0.0, math.sin(phi / 2)]))
            for k, (p0, p1, ang) in enumerate(((c, e, a1), (e, ee, a2))):
                o = self._fcl_bodies[b + 1 + k]
                o.setTranslation(
                    np.array([0.5 * (p0[0] + p1[0]), 0.5 * (p0[1] + p1[1]), rg.arm_height])
                )
                cs, sn = math.cos(ang / 2), math.sin(ang / 2)
                if rg.link_shape == "capsule":  # FCL capsule axis z -> horizontal at angle ang
                    o.setQuatRotation(np.array([_H * cs, -_H * sn, _H * cs, _H * sn]))
                else:
                    o.setQuatRotation(np.array([cs, 0.0, 0.0, sn]))
            b += 3
        og = self.geometry.object
        if og is not None:
            pc = self._centroid(kin)
            o = self._fcl_bodies[b]
            o.setTranslation(np.array([pc[0], pc[1], 0.5 * (og.bottom + og.top)]))
            if og.shape == "box":
                o.setQuatRotation(np.array([math.cos(og.yaw / 2), 0, 0, math.sin(og.yaw / 2)]))
        self._body_keys = {}
        for j, o in enumerate(self._fcl_bodies):
            self._body_keys.setdefault(tuple(o.getTranslation()), []).append(j)
        if self._body_manager is None:
            self._body_manager = fcl.DynamicAABBTreeCollisionManager()
            self._body_manager.registerObjects(self._fcl_bodies)
            self._body_manager.setup()
        else:
            self._body_manager.update()

    def _update_obstacle_proxies(self, margin: float, t: float) -> None:
        """Obstacles as boxes = their AABB at time t inflated by ``margin`` on every side."""
        rebuild = self._proxy_margin != margin
        if not rebuild and (self._proxy_t == t or not self._moving):
            return
        shapes = self._obstacle_shapes(t)
        if rebuild:
            self._obs_proxies = []
        for k, (core, r2, z0, z1, _) in enumerate(shapes):
            xs = [p[0] for p in core]
            ys = [p[1] for p in core]
            lo = (min(xs) - r2 - margin, min(ys) - r2 - margin, z0 - margin)
            hi = (max(xs) + r2 + margin, max(ys) + r2 + margin, z1 + margin)
            centre = np.array([(lo[j] + hi[j]) / 2 for j in range(3)])
            if rebuild:
                g = fcl.Box(*(hi[j] - lo[j] for j in range(3)))
                self._obs_proxies.append(fcl.CollisionObject(g, fcl.Transform(centre)))
            else:
                self._obs_proxies[k].setTranslation(centre)
        self._obs_keys = {}
        for k, o in enumerate(self._obs_proxies):
            self._obs_keys.setdefault(tuple(o.getTranslation()), []).append(k)
        if rebuild:
            self._obs_manager = fcl.DynamicAABBTreeCollisionManager()
            self._obs_manager.registerObjects(self._obs_proxies)
            self._obs_manager.setup()
        else:
            self._obs_manager.update()
        self._proxy_margin, self._proxy_t = margin, t

    def _candidates(self, margin: float, t: float) -> list[tuple[int, int]]:
        """(body, obstacle) pairs whose AABBs are within ``margin`` (FCL AABB tree)."""
        self._update_obstacle_proxies(margin, t)
        found: set[tuple[int, int]] = set()
        bkeys, okeys = self._body_keys, self._obs_keys

        # python-fcl hands the callback fresh wrapper objects, so pairs are identified by the
        # objects' translations (distinct per object in practice; equal ones only enlarge the set).
        def callback(o1: Any, o2: Any, _: Any) -> bool:
            k1, k2 = tuple(o1.getTranslation()), tuple(o2.getTranslation())
            if k1 in okeys and k2 in bkeys:
                k1, k2 = k2, k1
            for b in bkeys.get(k1, ()):
                for o in okeys.get(k2, ()):
                    found.add((b, o))
            return False

        self._body_manager.collide(self._obs_manager, None, callback)
        return sorted(found)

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
    def clearances(
        self,
        q: ArrayLike,
        t: float = 0.0,
        cutoff: float | None = None,
        gradients: bool = False,
    ) -> Clearances:
        """Signed distances of every body-obstacle pair and every platform pair at q, time t [s].

        With ``cutoff`` [m], only pairs with distance < cutoff are returned (FCL broad phase skips
        far pairs). ``gradients=True`` fills ``grad_q`` (P, 5N): d(distance)/dq = n^T (J_body -
        J_other) at the witness points.
        """
        qq = self._check_q(q)
        t = float(t)
        if not math.isfinite(t):
            raise GeometryError(f"time t must be finite, got {t}")
        kin = self._kinematics(qq)
        shapes = self._body_shapes(kin)
        obs = self._obstacle_shapes(t)
        if cutoff is None:
            pairs: list[tuple[int, int]] = [
                (b, o) for b in range(len(shapes)) for o in range(len(obs))
            ]
        else:
            cutoff = float(cutoff)
            if math.isnan(cutoff):
                raise GeometryError("cutoff must be a number [m] or None, got NaN")
            if obs:
                self._update_fcl_bodies(kin, shapes)
                pairs = self._candidates(max(cutoff, 0.0) + 1e-6, t)
            else:
                pairs = []
        rows: list[tuple] = []
        for b, o in pairs:
            sa, so = shapes[b], obs[o]
            d, pa, pb, n = prism_distance(*sa, *so)
            if cutoff is None or d < cutoff:
                kind, i = self.bodies[b]
                rows.append((d, kind, i, o, False, pa, pb, n, b, -1))
        if self.platform_pairs:
            idx = [b for b, (kind, _) in enumerate(self.bodies) if kind == "platform"]
            for u in range(len(idx)):
                for v in range(u + 1, len(idx)):
                    d, pa, pb, n = prism_distance(*shapes[idx[u]], *shapes[idx[v]])
                    if cutoff is None or d < cutoff:
                        rows.append((d, "platform", u, v, True, pa, pb, n, idx[u], idx[v]))
        return self._assemble(rows, kin, gradients)

    def _assemble(self, rows: list[tuple], kin: list[tuple], gradients: bool) -> Clearances:
        p = len(rows)
        res = Clearances(
            distance=np.array([r[0] for r in rows], dtype=float),
            kind=np.array([r[1] for r in rows], dtype="<U8"),
            robot=np.array([r[2] for r in rows], dtype=int),
            other=np.array([r[3] for r in rows], dtype=int),
            is_robot_pair=np.array([r[4] for r in rows], dtype=bool),
            p_body=np.array([r[5] for r in rows], dtype=float).reshape(p, 3),
            p_other=np.array([r[6] for r in rows], dtype=float).reshape(p, 3),
            normal=np.array([r[7] for r in rows], dtype=float).reshape(p, 3),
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
        if not np.all(np.isfinite(zz)):
            raise GeometryError("z must be finite (no NaN/inf)")
        res = self.clearances(model.q_from_z(zz), t=t, cutoff=cutoff, gradients=gradients)
        if gradients:
            assert res.grad_q is not None
            res.grad_z = res.grad_q @ model.dq_dz(zz)
        return res

    def min_clearance(self, q: ArrayLike, t: float = 0.0) -> float:
        """Smallest signed distance over all pairs [m] (inf if there are none)."""
        return self.clearances(q, t).min

    def in_collision(self, q: ArrayLike, t: float = 0.0) -> bool:
        """True if any pair penetrates (signed distance < 0); uses the broad phase."""
        return len(self.clearances(q, t, cutoff=0.0)) > 0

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
        best = math.inf
        for core_a, ra, a0, a1, sa in shapes:
            for k, (core_b, rb, b0, b1, sb) in enumerate(obs):
                delta = contact_slack(a0, a1, sa, b0, b1, sb)
                if delta == -math.inf:
                    continue  # vertically clear: a horizontal motion can never make contact
                wx = v[0] - self.obstacles[k].velocity[0]
                wy = v[1] - self.obstacles[k].velocity[1]
                s = _first_contact(core_a, ra, core_b, rb, delta, wx, wy, min(best, horizon), tol)
                best = min(best, s)
                if best == 0.0:
                    return 0.0
        return best if best <= horizon else math.inf


def _first_contact(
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
) -> float:
    """Smallest s >= 0 with footprint distance(a + w s, b) <= delta (+ tol), or inf beyond horizon."""
    s = 0.0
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
