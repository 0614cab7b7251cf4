"""The world: the team's bodies and the obstacles, clearances, gradients and time to contact.

Broad phase: python-fcl's ``DynamicAABBTreeCollisionManager``, manager against manager. Every robot
body is an FCL object with its real shape (cylinder / box platform, capsule / box links, cylinder /
box object) moved to the current pose, and every obstacle is registered as its AABB inflated by the
requested cut-off, so the AABB trees report a superset of the pairs closer than the cut-off and far
pairs cost nothing. A mid phase (bounding circle + height interval lower bound per pair) then drops
most remaining candidates before the exact narrow phase.

Narrow phase: the exact 2-D-plus-height computation of :mod:`.analytic`, NOT FCL's distance.
Why (measured with python-fcl 0.7.0.11 on thousands of random poses; see tests/test_geometry.py):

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

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import GeometryError
from ..team import DOF_PER_ROBOT, Team
from .analytic import contact_slack, prism_distance
from .bounds import bounds, circle_entry, cores_apart, first_contact, lower_bound
from .broadphase import FclBroadPhase
from .clearances import Clearances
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
        # bodies: (kind, robot), in the order of every per-pair array
        self.bodies: list[tuple[str, int]] = []
        for i in range(self._n):
            self.bodies += [("platform", i), ("link1", i), ("link2", i)]
        if geometry.object is not None:
            self.bodies.append(("object", -1))
        #: The FCL broad phase (body objects and inflated obstacle proxies).
        self.broadphase = FclBroadPhase(geometry, list(zip(self._l1, self._l2)))
        self._platform_idx = [b for b, (kind, _) in enumerate(self.bodies) if kind == "platform"]
        self._obs_cache_t: float | None = None
        self._obs_cache: list[Prism] = []
        self._obs_bounds: list[tuple] | None = None
        self._obs_bounds_t: float | None = None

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

    def _body_shapes(self, kin: list[tuple]) -> list[Prism]:
        """Rounded-prism description (core, r2, z0, z1, s3) of every body, in ``bodies`` order."""
        shapes: list[Prism] = []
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
                shapes.append(
                    (rectangle(pc, og.size[0], og.size[1], og.yaw), 0.0, og.bottom, og.top, 0.0)
                )
        return shapes

    def _centroid(self, kin: list[tuple]) -> tuple[float, float]:
        return (sum(k[2][0] for k in kin) / self._n, sum(k[2][1] for k in kin) / self._n)

    def _obstacle_shapes(self, t: float) -> list[Prism]:
        """(core, r2, z0, z1, 0.0) of every obstacle at time ``t`` (cached per t)."""
        if self._obs_cache_t is None or (self._moving and t != self._obs_cache_t):
            self._obs_cache = []
            for o in self.obstacles:
                core, r2 = o.footprint(t)
                self._obs_cache.append((core, r2, o.bottom, o.top, 0.0))
            self._obs_cache_t = t
        return self._obs_cache

    def _obstacle_bounds(self, t: float) -> list[tuple]:
        if self._obs_bounds_t != t or self._obs_bounds is None:
            self._obs_bounds = bounds(self._obstacle_shapes(t))
            self._obs_bounds_t = t
        return self._obs_bounds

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
                bp = self.broadphase
                bp.update_bodies(kin, self._centroid(kin))
                bp.update_obstacles(obs, max(cutoff, 0.0) + 1e-6, t, self._moving)
                pairs = bp.candidates()
            else:
                pairs = []
        rows: list[tuple] = []
        bb, ob = bounds(shapes), self._obstacle_bounds(t)
        if cutoff is not None:  # mid phase: bounding circles and heights give a lower bound
            pairs = [(b, o) for b, o in pairs if lower_bound(bb[b], ob[o]) < cutoff]
        for b, o in pairs:
            sa, so = shapes[b], obs[o]
            d, pa, pb, n = prism_distance(
                *sa, *so, disjoint=cores_apart(bb[b], ob[o], sa[1], so[1])
            )
            if cutoff is None or d < cutoff:
                kind, i = self.bodies[b]
                rows.append((d, kind, i, o, False, pa, pb, n, b, -1))
        if self.platform_pairs:
            idx = self._platform_idx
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
        qq = self._check_q(q)
        t = float(t)
        kin = self._kinematics(qq)
        shapes = self._body_shapes(kin)
        obs = self._obstacle_shapes(t)
        best = math.inf
        if self.platform_pairs:
            idx = self._platform_idx
            for u in range(len(idx)):
                for v in range(u + 1, len(idx)):
                    best = min(best, prism_distance(*shapes[idx[u]], *shapes[idx[v]])[0])
        # branch and bound: exact distances in increasing order of their lower bounds
        bb, ob = bounds(shapes), self._obstacle_bounds(t)
        queue = sorted(
            (lower_bound(bb[b], ob[o]), b, o) for b in range(len(bb)) for o in range(len(ob))
        )
        for lb, b, o in queue:
            if lb >= best:
                break
            hint = cores_apart(bb[b], ob[o], shapes[b][1], obs[o][1])
            best = min(best, prism_distance(*shapes[b], *obs[o], disjoint=hint)[0])
        return best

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
            core_a, ra = shapes[b][0], shapes[b][1]
            core_b, rb = obs[k][0], obs[k][1]
            s = first_contact(
                core_a, ra, core_b, rb, delta, wx, wy, min(best, horizon), tol, s0=s_in
            )
            best = min(best, s)
        return best if best <= horizon else math.inf
