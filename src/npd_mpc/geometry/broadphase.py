"""FCL broad phase: the robots' bodies and the obstacles in two ``DynamicAABBTreeCollisionManager``s.

Every robot body is an FCL object with its real shape (cylinder / box platform, capsule / box links,
cylinder / box object) moved to the pose of each query; every obstacle is registered as its AABB
inflated by the requested margin, so manager-vs-manager collision reports a superset of the
(body, obstacle) pairs closer than the margin, and far pairs cost nothing. Lengths in metres.

:class:`~npd_mpc.geometry.World` uses it only with ``broadphase="fcl"`` or for fields of at least
``World.FCL_MIN_OBSTACLES`` obstacles: below that, moving the FCL objects alone costs more than the
numpy bounds of :class:`~.bounds.PairBounds` for every pair.
"""

from __future__ import annotations

import math
from typing import Any

import fcl
import numpy as np

from .shapes import TeamGeometry

_H = math.sqrt(0.5)


class FclBroadPhase:
    """Body objects and inflated obstacle proxies, built once and moved per query.

    Parameters
    ----------
    geometry:
        The team's geometry; ``link_lengths`` the (l1, l2) per robot [m]. Body order: per robot
        platform, link1, link2; then the object (if any) — the order of :attr:`World.bodies`.
    """

    def __init__(self, geometry: TeamGeometry, link_lengths: list[tuple[float, float]]) -> None:
        self.geometry = geometry
        self.bodies: list[Any] = []
        for rg, (l1, l2) in zip(geometry.robots, link_lengths):
            if rg.platform_shape == "cylinder":
                g: Any = fcl.Cylinder(rg.platform_radius, rg.platform_height)
            else:
                g = fcl.Box(rg.platform_size[0], rg.platform_size[1], rg.platform_height)
            self.bodies.append(fcl.CollisionObject(g))
            for ll in (l1, l2):
                if rg.link_shape == "capsule":
                    g = fcl.Capsule(rg.link_radius, ll)
                else:
                    g = fcl.Box(ll, 2 * rg.link_radius, 2 * rg.link_radius)
                self.bodies.append(fcl.CollisionObject(g))
        og = geometry.object
        if og is not None:
            h = og.top - og.bottom
            if og.shape == "cylinder":
                g = fcl.Cylinder(og.radius, h)
                quat = np.array([1.0, 0.0, 0.0, 0.0])
            else:
                g = fcl.Box(og.size[0], og.size[1], h)
                quat = np.array([math.cos(og.yaw / 2), 0.0, 0.0, math.sin(og.yaw / 2)])
            self.bodies.append(fcl.CollisionObject(g, fcl.Transform(quat, np.zeros(3))))
        self._body_keys: dict[float, list[int]] = {}
        self._body_manager: Any = None
        self._obs_manager: Any = None
        self._obs_proxies: list[Any] = []
        self._obs_keys: dict[float, list[int]] = {}
        self._margin: float | None = None
        self._t: float | None = None

    def update_bodies(self, kin: list[tuple], centroid: tuple[float, float]) -> None:
        """Move the body objects: ``kin`` per robot (c, elbow, ee, phi, phi+alpha, phi+alpha+beta),
        ``centroid`` the object centre (x, y) [m]."""
        objs = self.bodies
        keys: dict[float, list[int]] = {}
        j = 0
        for i, rg in enumerate(self.geometry.robots):
            c, e, ee, phi, a1, a2 = kin[i]
            o = objs[j]
            o.setTranslation(np.array([c[0], c[1], 0.5 * rg.platform_height]))
            if rg.platform_shape == "box":
                o.setQuatRotation(np.array([math.cos(phi / 2), 0.0, 0.0, math.sin(phi / 2)]))
            keys.setdefault(c[0], []).append(j)
            for k, (p0, p1, ang) in enumerate(((c, e, a1), (e, ee, a2))):
                o = objs[j + 1 + k]
                mx = 0.5 * (p0[0] + p1[0])
                o.setTranslation(np.array([mx, 0.5 * (p0[1] + p1[1]), rg.arm_height]))
                cs, sn = math.cos(ang / 2), math.sin(ang / 2)
                if rg.link_shape == "capsule":  # FCL capsule axis z -> horizontal at angle ang
                    o.setQuatRotation(np.array([_H * cs, -_H * sn, _H * cs, _H * sn]))
                else:
                    o.setQuatRotation(np.array([cs, 0.0, 0.0, sn]))
                keys.setdefault(mx, []).append(j + 1 + k)
            j += 3
        og = self.geometry.object
        if og is not None:
            objs[j].setTranslation(np.array([centroid[0], centroid[1], 0.5 * (og.bottom + og.top)]))
            keys.setdefault(centroid[0], []).append(j)
        # keys: the x coordinate FCL stores (getTranslation returns the exact double)
        self._body_keys = keys
        if self._body_manager is None:
            self._body_manager = fcl.DynamicAABBTreeCollisionManager()
            self._body_manager.registerObjects(objs)
            self._body_manager.setup()
        else:
            self._body_manager.update()

    def update_obstacles(self, shapes: list[tuple], margin: float, t: float, moving: bool) -> None:
        """Obstacles (``shapes`` = rounded prisms at time ``t``) as boxes = their AABB inflated by
        ``margin`` [m] on every side; rebuilt when the margin changes, moved when ``t`` changes
        and some obstacle is ``moving``."""
        rebuild = self._margin != margin
        if not rebuild and (self._t == t or not moving):
            return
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
            self._obs_keys.setdefault(float(o.getTranslation()[0]), []).append(k)
        if rebuild:
            self._obs_manager = fcl.DynamicAABBTreeCollisionManager()
            self._obs_manager.registerObjects(self._obs_proxies)
            self._obs_manager.setup()
        else:
            self._obs_manager.update()
        self._margin, self._t = margin, t

    def candidates(self) -> list[tuple[int, int]]:
        """Sorted (body, obstacle) index pairs whose AABBs overlap (after both updates)."""
        found: set[tuple[int, int]] = set()
        bkeys, okeys = self._body_keys, self._obs_keys

        # python-fcl hands the callback fresh wrapper objects, so objects are identified by the x
        # coordinate of their translation (distinct in practice; equal ones only enlarge the set,
        # which the mid and narrow phases then filter). One array index is ~2x cheaper than tuple().
        def callback(o1: Any, o2: Any, _: Any) -> bool:
            k1, k2 = o1.getTranslation()[0], o2.getTranslation()[0]
            for kb, ko in ((k1, k2), (k2, k1)):  # either order (a superset is harmless)
                for b in bkeys.get(kb, ()):
                    for o in okeys.get(ko, ()):
                        found.add((b, o))
            return False

        self._body_manager.collide(self._obs_manager, None, callback)
        return sorted(found)
