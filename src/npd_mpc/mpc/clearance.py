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

    def _near(self, z: FloatArray, t: float) -> bool:
        """False when no body can be within the cut-off of any obstacle (bounding circles), or
        only vertically separated by more than the margin (such a pair can never bind)."""
        q = self.model.num["q_of_z"](z)
        for cx, cy, ro, ob, ot in self._obstacle_circles(t):
            for i, rb, zb, zt in self._bodies:
                if max(zb - ot, ob - zt) > self.margin:
                    continue
                px, py = (z[0], z[1]) if i < 0 else (q[5 * i], q[5 * i + 1])
                if math.hypot(px - cx, py - cy) - ro - rb < self.cutoff:
                    return True
        return False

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
        p, nz = len(pairs), self.model.n_z
        d = np.empty((zz.shape[0], p))
        g = np.empty((zz.shape[0], p, nz))
        for k, z in enumerate(zz):
            out = np.asarray(fn(z))
            d[k] = out[:p]
            g[k] = out[p:].reshape(nz, p).T
        return d, g, pairs

    # ------------------------------------------------------------------ rows
    def reset(self) -> None:
        """Forget the rows kept for reuse (a new run)."""
        self._cache = {}

    def rows(self, zz: FloatArray, t0: float, step: float) -> ClearanceRows:
        """Rows for the stage intervals of the predicted states ``zz`` (H+1, n_z) from ``t0`` [s].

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
        discs = self.disc_pair_rows(zz[1:]) if self._disc_pairs is not None else None
        stage_cands: list[tuple[list, list, list]] = []
        for k in range(h):
            t = t0 + (k + 1) * step
            z = zz[k + 1]
            cand = self._cached_query(old, z, t, k + 1 <= self.fresh_stages)
            if discs is not None:
                d, g, pairs = discs
                near = np.flatnonzero(d[k] < self.cutoff)
                cand = (cand[0] + [float(d[k, j] - g[k, j] @ z) for j in near],
                        cand[1] + [g[k, j] for j in near],
                        cand[2] + [f"platform{pairs[j][0]}-platform{pairs[j][1]}" for j in near])
            stage_cands.append(cand)
            self._fill(out, k, 0, cand, z)
        if self.midpoints:
            # midpoint rows reuse the affine rows (supporting half-spaces) of the two adjacent
            # stage points, imposed half-way: no extra geometry query
            for k in range(h):
                prev = stage_cands[k - 1] if k > 0 else ([], [], [])
                cur = stage_cands[k]
                cand = (prev[0] + cur[0], prev[1] + cur[1],
                        [f"{lab}@mid" for lab in prev[2] + cur[2]])
                self._fill(out, k, kp, cand, 0.5 * (zz[k] + zz[k + 1]))
        return out

    def _cached_query(self, old: dict, z: FloatArray, t: float, fresh: bool) -> tuple:
        key = round(t * 1e6)
        hit = None if fresh or self.refresh <= 1 else old.get(key)
        if hit is not None:
            zp, cand, age = hit
            if age + 1 < self.refresh and float(np.max(np.abs(z - zp))) <= self.reuse_radius:
                self._cache[key] = (zp, cand, age + 1)
                self.reused += 1
                return cand
        cand = self._query(z, t)
        self._cache[key] = (z.copy(), cand, 0)
        return cand

    def _query(self, z: FloatArray, t: float) -> tuple[list, list, list]:
        """(constants c, gradients, labels) of the obstacle pairs near z at time t, with
        distance ~ c + grad^T z."""
        if not self._near(z, t):
            return [], [], []
        res = self._obstacle_world.clearances_z(  # type: ignore[union-attr]
            z, self.model, t=t, cutoff=self.cutoff, gradients=True
        )
        self.evaluations += 1
        if not len(res):
            return [], [], []
        g = res.grad_z
        keep = np.linalg.norm(g, axis=1) > 1e-12
        if not self.robot_pairs:
            keep &= ~res.is_robot_pair
        idx = np.flatnonzero(keep)
        labels = [
            pair_label(str(res.kind[j]), int(res.robot[j]), int(res.other[j]),
                       bool(res.is_robot_pair[j]))
            for j in idx
        ]
        consts = (res.distance[idx] - g[idx] @ z).tolist()
        return consts, list(g[idx]), labels

    def _fill(self, out: ClearanceRows, k: int, col: int, cand: tuple[list, list, list],
              z: FloatArray) -> None:
        consts, grads, labels = cand
        if not consts:
            return
        c = np.asarray(consts)
        g = np.asarray(grads)
        dist = c + g @ z
        order = np.argsort(dist, kind="stable")[: self.k_pairs]
        m = order.size
        out.distance[k, col : col + m] = dist[order]
        out.grad[k, col : col + m] = g[order]
        out.offset[k, col : col + m] = c[order]  # type: ignore[index]
        out.active[k, col : col + m] = True
        out.labels[k] += [labels[j] for j in order]
