"""A :class:`~.world.World` as arrays for the compiled kernels of :mod:`.compiled`: per-body and
per-obstacle constants, the bodies' cores as CasADi expressions of q (evaluated for every stage
point of an MPC horizon in one mapped call), the obstacles' cores at many times, and the
broad-phase thresholds."""

from __future__ import annotations

import functools
import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..team import DOF_PER_ROBOT
from .shapes import BoxObstacle, CylinderObstacle, PolygonObstacle

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

__all__ = ["WorldArrays"]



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


class WorldArrays:
    """A :class:`~.world.World`'s bodies and obstacles as arrays (rounded prisms, see
    :mod:`.analytic`): per body ``count`` (core vertices), ``r`` (disc radius), ``z0``, ``z1``,
    ``s`` (ball radius), ``kind_code`` (0 platform, 1 link1, 2 link2, 3 object),
    ``bodies_robot``; per obstacle ``o_count``, ``o_r``, ``o_z0``, ``o_z1`` and the cores at
    t = 0 (``o_static``); bounding radii ``radius`` / ``o_radius`` (inflated by 1e-12 relative).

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
        self.bodies_robot = np.array([i for _, i in self.bodies], dtype=np.int64)
        codes = {"platform": 0, "link1": 1, "link2": 2, "object": 3}
        self.kind_code = np.array([codes[k] for k, _ in self.bodies], dtype=np.int64)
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

def _rectangle_expr(centre: tuple, length: float, width: float, c: Any, s: Any) -> list:
    """:func:`.shapes.rectangle` with cos / sin of the yaw given (CasADi or floats)."""
    hl, hw = 0.5 * length, 0.5 * width
    cx, cy = centre
    return [(cx + c * u - s * v, cy + s * u + c * v)
            for u, v in ((hl, -hw), (hl, hw), (-hl, hw), (-hl, -hw))]
