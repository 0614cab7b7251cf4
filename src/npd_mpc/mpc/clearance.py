"""Linearised clearances over the horizon from the geometry layer (DESIGN.md §7).

For each predicted stage k = 1..H (and, optionally, each midpoint between stages) the world is
queried at the predicted state (at time t0 + k * step, so moving obstacles are where they will
be) with a cut-off; the K nearest pairs with a horizontal gradient become the rows
``d + grad^T (z - zbar) >= margin - s`` of the QP / NLP. Pairs that are only vertically separated
(a low obstacle under an arm) have a zero gradient and are skipped: no input changes them. Fewer
than K pairs leave padded, inactive rows.

Corner cutting between samples: with ``midpoints`` the rows of each stage point are also
imposed half-way to its neighbours (a supporting half-space of a convex obstacle keeps every point
beyond it clear), which bounds the dip between samples without extra queries.

Pair selection near the horizon: a stage whose formation bounding circle is farther than the
cut-off from every obstacle's bounding circle is not queried at all. Platform-platform pairs of
cylindrical platforms are exact disc distances evaluated for the whole horizon in one CasADi call;
other platform shapes use the world's own platform pairs.
"""

from __future__ import annotations

import math
from functools import cached_property
from typing import Any

import casadi as ca
import numpy as np

from ..reduced import ReducedModel
from ..team import FloatArray, NumericFunction
from .problem import ClearanceRows

__all__ = ["ClearanceModel", "pair_label"]


def pair_label(kind: str, robot: int, other: int, is_robot_pair: bool) -> str:
    """Short name of a pair, e.g. ``platform1-obstacle0`` or ``platform0-platform2``."""
    body = "object" if kind == "object" else f"{kind}{robot}"
    return f"{body}-platform{other}" if is_robot_pair else f"{body}-obstacle{other}"


class ClearanceModel:
    """Turns the world's clearances at the predicted states into linear rows.

    Parameters
    ----------
    world: a :class:`npd_mpc.geometry.World` (or None: no obstacles, no rows).
    model: the reduced model the MPC predicts with.
    k_pairs: rows per stage point K.
    cutoff: pairs farther than this [m] are ignored (should exceed margin + the distance a body
        can travel in one SQP step).
    robot_pairs: keep platform-platform pairs.
    midpoints: also rows half-way between stages (then 2K rows per stage interval): the affine
        rows of the two adjacent stage points imposed at the midpoint. For a convex obstacle a
        row is a supporting half-space of the inflated obstacle, so it keeps the midpoint clear
        too (to first order in the body's motion); no extra query is made.
    margin: the required clearance [m] (pairs vertically apart by more can never bind).
    refresh, fresh_stages, reuse_radius: reuse of rows between calls (see :meth:`rows`);
        ``refresh = 1`` queries every point on every call.
    """

    def __init__(
        self,
        world: Any | None,
        model: ReducedModel,
        k_pairs: int,
        cutoff: float,
        robot_pairs: bool = True,
        midpoints: bool = False,
        margin: float = 0.0,
        refresh: int = 1,
        fresh_stages: int = 3,
        reuse_radius: float = 0.05,
    ) -> None:
        self.world = world
        self.model = model
        self.k_pairs = int(k_pairs)
        self.cutoff = float(cutoff)
        self.robot_pairs = bool(robot_pairs) and world is not None and world.platform_pairs
        self.midpoints = bool(midpoints)
        self.margin = float(margin)
        self.evaluations = 0
        self.reused = 0
        self.refresh = int(refresh)
        self.fresh_stages = int(fresh_stages)
        self.reuse_radius = float(reuse_radius)
        self._cache: dict[int, tuple] = {}
        self._circles_at: dict[float, FloatArray] = {}  # moving obstacles' circles per time
        self._labels: dict[tuple, str] = {}
        self._maps: dict[tuple[str, int], NumericFunction] = {}
        self._obstacle_world = None
        self._disc_radii: FloatArray | None = None
        if world is not None:
            from ..geometry import World

            shapes = [r.platform_shape for r in world.geometry.robots]
            if self.robot_pairs and all(s == "cylinder" for s in shapes):
                self._disc_radii = np.array([r.platform_radius for r in world.geometry.robots])
                self._obstacle_world = World(
                    world.team, world.geometry, world.obstacles, platform_pairs=False
                )
            elif not self.robot_pairs and world.platform_pairs:
                self._obstacle_world = World(
                    world.team, world.geometry, world.obstacles, platform_pairs=False
                )
            else:
                self._obstacle_world = world
            self._bodies = self._body_circles()
            self._static_circles = None
            if all(tuple(o.velocity) == (0.0, 0.0) for o in world.obstacles):
                self._static_circles = self._obstacle_circles(0.0)
            # the bounding-circle test of every (body, obstacle) pair as arrays: body radius,
            # which robot's platform centre (-1: the object centre p_c), and whether the pair's
            # height intervals overlap within the margin (else it can never bind)
            self._body_r = np.array([b[1] for b in self._bodies])
            self._body_robot = np.array([b[0] for b in self._bodies], dtype=int)
            self._body_z = np.array([(b[2], b[3]) for b in self._bodies]).reshape(-1, 2)

    # ------------------------------------------------------------------ layout
    @property
    def rows_per_stage(self) -> int:
        """R = K (stage points) or 2K (stage points and midpoints)."""
        return self.k_pairs * (2 if self.midpoints else 1)

    @property
    def theta(self) -> FloatArray:
        """Weight of z_k in each row of a block (0: stage point z_{k+1}; 0.5: midpoint)."""
        th = np.zeros(self.rows_per_stage)
        th[self.k_pairs :] = 0.5
        return th

    # ------------------------------------------------------------------ cheap bounds
    def _body_circles(self) -> list[tuple[int, float, float, float]]:
        """Per body class: (robot (-1: object), radius around the platform / object centre [m],
        z bottom, z top [m]). The arm's circle covers both links whatever the joints."""
        geo = self.world.geometry  # type: ignore[union-attr]
        team = self.model.team
        out = []
        for i, rg in enumerate(geo.robots):
            pr = (rg.platform_radius if rg.platform_shape == "cylinder"
                  else 0.5 * math.hypot(*rg.platform_size))
            out.append((i, pr, 0.0, rg.platform_height))
            reach = float(team.l1[i] + team.l2[i]) + rg.link_radius
            out.append((i, reach, rg.arm_height - rg.link_radius, rg.arm_height + rg.link_radius))
        og = geo.object
        if og is not None:
            r = og.radius if og.shape == "cylinder" else 0.5 * math.hypot(*og.size)
            out.append((-1, r, og.bottom, og.top))
        return out

    def _obstacle_circles(self, t: float) -> list[tuple[float, float, float, float, float]]:
        static = self._static_circles
        if static is not None:
            return static
        out = []
        for o in self.world.obstacles:  # type: ignore[union-attr]
            core, r2 = o.footprint(t)
            pts = np.asarray(core, dtype=float)
            c = pts.mean(axis=0)
            out.append((float(c[0]), float(c[1]),
                        float(np.max(np.hypot(*(pts - c).T))) + float(r2), o.bottom, o.top))
        return out

    def _circle_array(self, t: float) -> FloatArray:
        """:meth:`_obstacle_circles` at ``t`` as an (O, 5) array, kept per time for moving
        obstacles (the stage times of consecutive calls recur)."""
        if self._static_circles is not None:
            arr = self.__dict__.get("_static_array")
            if arr is None:
                arr = self._static_array = np.array(self._static_circles, dtype=float).reshape(-1, 5)
            return arr
        arr = self._circles_at.get(t)
        if arr is None:
            if len(self._circles_at) > 4096:
                self._circles_at.clear()
            arr = np.array(self._obstacle_circles(t), dtype=float).reshape(-1, 5)
            self._circles_at[t] = arr
        return arr

    def _near_all(self, zz: FloatArray, qq: FloatArray, times: FloatArray) -> np.ndarray:
        """For every point zz[k] (configuration qq[k]) at times[k], (M,) bool: False when no body
        can be within the cut-off of any obstacle (bounding circles), or only vertically separated
        by more than the margin (such a pair can never bind)."""
        m = zz.shape[0]
        if not len(self.world.obstacles):  # type: ignore[union-attr]
            return np.zeros(m, dtype=bool)
        circ = np.stack([self._circle_array(float(t)) for t in times])  # (M, O, 5)
        rob = self._body_robot
        px = np.where(rob < 0, zz[:, :1], qq[:, 5 * np.maximum(rob, 0)])  # (M, B)
        py = np.where(rob < 0, zz[:, 1:2], qq[:, 5 * np.maximum(rob, 0) + 1])
        zb, zt = self._body_z[:, 0], self._body_z[:, 1]
        ob, ot = circ[:, :, 3], circ[:, :, 4]  # (M, O)
        vertical = np.maximum(zb[None, None, :] - ot[:, :, None], ob[:, :, None] - zt[None, None, :])
        d = (np.hypot(px[:, None, :] - circ[:, :, 0:1], py[:, None, :] - circ[:, :, 1:2])
             - circ[:, :, 2:3] - self._body_r[None, None, :])
        return np.any((vertical <= self.margin) & (d < self.cutoff), axis=(1, 2))

    def _mapped(self, name: str, m: int) -> NumericFunction:
        """The reduced model's function ``name`` mapped over m points (one call for all)."""
        fn = self._maps.get((name, m))
        if fn is None:
            if len(self._maps) > 16:
                self._maps.clear()
            fn = self._maps[(name, m)] = NumericFunction(self.model.sym[name].map(m))
        return fn

    # ------------------------------------------------------------------ platform discs
    @cached_property
    def _disc_pairs(self) -> tuple[NumericFunction, list[tuple[int, int]]] | None:
        if self._disc_radii is None:
            return None
        n = self.model.team.n_robots
        z = ca.SX.sym("z", self.model.n_z)
        q = self.model.q_expr(z)
        pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
        d = ca.vertcat(*[
            ca.sqrt((q[5 * i] - q[5 * j]) ** 2 + (q[5 * i + 1] - q[5 * j + 1]) ** 2 + 1e-18)
            - self._disc_radii[i] - self._disc_radii[j]
            for i, j in pairs
        ])
        fn = ca.Function("disc_pairs", [z], [ca.vertcat(d, ca.vec(ca.jacobian(d, z)))])
        return NumericFunction(fn), pairs

    def disc_pair_rows(self, zz: FloatArray) -> tuple[FloatArray, FloatArray, list[tuple[int, int]]]:
        """Platform-disc distances (M, P) [m] and gradients (M, P, n_z) at states zz (M, n_z)."""
        dp = self._disc_pairs
        assert dp is not None
        fn, pairs = dp
        p, nz, m = len(pairs), self.model.n_z, zz.shape[0]
        key = ("disc", m)
        mapped = self._maps.get(key)
        if mapped is None:
            mapped = self._maps[key] = NumericFunction(fn.function.map(m))
        out = np.asarray(mapped(np.asarray(zz, dtype=float).T)).reshape(p * (1 + nz), m)
        d = out[:p].T.copy()
        g = out[p:].reshape(nz, p, m).transpose(2, 1, 0).copy()
        return d, g, pairs

    # ------------------------------------------------------------------ rows
    def reset(self) -> None:
        """Forget the rows kept for reuse (a new run)."""
        self._cache = {}

    def rows(self, zz: FloatArray, times: FloatArray) -> ClearanceRows:
        """Rows for the stage intervals of the predicted states ``zz`` (H+1, n_z); ``times`` (H,)
        are the absolute times [s] of the stage points ``zz[1:]`` (moving obstacles are taken
        there; the stage lengths need not be equal).

        With ``refresh`` > 1, a point whose rows were computed by the previous call at the same
        time [s] and within ``reuse_radius`` of it (every entry of z) keeps those affine rows
        (they are exact at their own linearisation point) for up to ``refresh`` calls, except the
        first ``fresh_stages`` stages, which are always queried."""
        h = zz.shape[0] - 1
        n_z = zz.shape[1]
        kp = self.k_pairs
        out = ClearanceRows.empty(h, self.rows_per_stage, n_z, self.theta)
        out.labels = [[] for _ in range(h)]
        out.point = zz.copy()
        out.offset = np.zeros((h, self.rows_per_stage))
        if self.world is None:
            return out
        old, self._cache = self._cache, {}
        pts = np.asarray(zz[1:], dtype=float)
        times = np.asarray(times, dtype=float).reshape(h)
        # the configurations of every stage point and the bounding-circle test, one call each
        qq = np.asarray(self._mapped("q_of_z", h)(pts.T)).reshape(-1, h).T
        near = self._near_all(pts, qq, times)
        discs = self.disc_pair_rows(pts) if self._disc_pairs is not None else None
        stage_cands: list[tuple[FloatArray, FloatArray, list[str]]] = []
        for k in range(h):
            t = float(times[k])
            z = zz[k + 1]
            cand = self._cached_query(old, z, t, k + 1 <= self.fresh_stages, qq[k], bool(near[k]))
            if discs is not None:
                d, g, pairs = discs
                sel = np.flatnonzero(d[k] < self.cutoff)
                if sel.size:
                    gk = g[k, sel]
                    cand = (np.concatenate([cand[0], d[k, sel] - gk @ z]),
                            np.concatenate([cand[1], gk]),
                            cand[2] + [f"platform{pairs[j][0]}-platform{pairs[j][1]}" for j in sel])
            stage_cands.append(cand)
            self._fill(out, k, 0, cand, z)
        if self.midpoints:
            # midpoint rows reuse the affine rows (supporting half-spaces) of the two adjacent
            # stage points, imposed half-way: no extra geometry query
            for k in range(h):
                cur = stage_cands[k]
                if k > 0 and len(stage_cands[k - 1][0]):
                    prev = stage_cands[k - 1]
                    cand = (np.concatenate([prev[0], cur[0]]), np.concatenate([prev[1], cur[1]]),
                            prev[2] + cur[2])
                else:
                    cand = cur
                self._fill(out, k, kp, cand, 0.5 * (zz[k] + zz[k + 1]), "@mid")
        return out

    def _cached_query(self, old: dict, z: FloatArray, t: float, fresh: bool,
                      q: FloatArray, near: bool) -> tuple:
        key = round(t * 1e6)
        hit = None if fresh or self.refresh <= 1 else old.get(key)
        if hit is not None:
            zp, cand, age = hit
            if age + 1 < self.refresh and float(np.max(np.abs(z - zp))) <= self.reuse_radius:
                self._cache[key] = (zp, cand, age + 1)
                self.reused += 1
                return cand
        cand = self._query(z, t, q, near)
        self._cache[key] = (z.copy(), cand, 0)
        return cand

    def _query(self, z: FloatArray, t: float, q: FloatArray,
               near: bool) -> tuple[FloatArray, FloatArray, list[str]]:
        """(constants c (m,), gradients (m, n_z), labels) of the obstacle pairs near z at time t,
        with distance ~ c + grad^T z; ``q`` is the configuration of z and ``near`` its bound test
        (:meth:`_near_all`)."""
        nz = self.model.n_z
        none: tuple[FloatArray, FloatArray, list[str]] = (np.empty(0), np.empty((0, nz)), [])
        if not near:
            return none
        # World.clearances_z without its per-call conversions (q comes from the mapped call)
        res = self._obstacle_world.clearances(  # type: ignore[union-attr]
            q, t=t, cutoff=self.cutoff, gradients=True
        )
        self.evaluations += 1
        if not len(res):
            return none
        assert res.grad_q is not None
        g = res.grad_q @ self.model.num["dq_dz"](z)
        keep = np.linalg.norm(g, axis=1) > 1e-12
        if not self.robot_pairs:
            keep &= ~res.is_robot_pair
        idx = np.flatnonzero(keep)
        labels = [self._label(str(res.kind[j]), int(res.robot[j]), int(res.other[j]),
                              bool(res.is_robot_pair[j])) for j in idx]
        gi = g[idx]
        return res.distance[idx] - gi @ z, gi, labels

    def _label(self, kind: str, robot: int, other: int, is_robot_pair: bool) -> str:
        key = (kind, robot, other, is_robot_pair)
        lab = self._labels.get(key)
        if lab is None:
            lab = self._labels[key] = pair_label(kind, robot, other, is_robot_pair)
        return lab

    def _fill(self, out: ClearanceRows, k: int, col: int,
              cand: tuple[FloatArray, FloatArray, list[str]], z: FloatArray,
              suffix: str = "") -> None:
        c, g, labels = cand
        if not len(c):
            return
        dist = c + g @ z
        order = np.argsort(dist, kind="stable")[: self.k_pairs]
        m = order.size
        out.distance[k, col : col + m] = dist[order]
        out.grad[k, col : col + m] = g[order]
        out.offset[k, col : col + m] = c[order]  # type: ignore[index]
        out.active[k, col : col + m] = True
        out.labels[k] += [labels[j] + suffix for j in order.tolist()]
