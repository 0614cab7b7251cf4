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

from .. import jit
from ..geometry import compiled
from ..geometry.arrays import WorldArrays
from ..reduced import ReducedModel
from ..team import FloatArray, NumericFunction
from .problem import ClearanceRows

__all__ = ["ClearanceModel", "pair_label"]

#: A stage point's candidate rows: constants c (m,), gradients (m, n_z) and pair codes (m,) of
#: ``distance ~ c + grad^T z``.
Candidates = tuple[FloatArray, FloatArray, np.ndarray]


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
    narrow_phase: ``"compiled"`` (default): every stage point of a call in one compiled query
        (:mod:`npd_mpc.geometry.compiled`, needs numba); ``"pairs"``: the world's own per-pair
        query, stage point by stage point (the reference the compiled path is tested against;
        also used without numba and when the world has obstacle types the compiled path does not
        know).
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
        narrow_phase: str = "compiled",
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
        self._labels: dict[tuple, str] = {}
        self._maps: dict[tuple[str, int], NumericFunction] = {}
        self._obstacle_world = None
        self._arrays: WorldArrays | None = None
        self._names: dict[int, str] = {}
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
            if narrow_phase not in ("compiled", "pairs"):
                raise ValueError(
                    f"narrow_phase must be 'compiled' or 'pairs', got {narrow_phase!r}")
            arrays = WorldArrays(self._obstacle_world)
            if narrow_phase == "compiled" and arrays.supported and compiled.AVAILABLE:
                self._arrays = arrays
            # obstacle bounding circles at t = 0 and their velocities (moving ones translate)
            circ0 = np.array(self._obstacle_circles_at(0.0), dtype=float).reshape(-1, 5)
            self._circ0 = circ0
            self._circ_static_all: FloatArray | None = None  # circ0 broadcast over the stages
            self._circ_vel = np.array([o.velocity for o in world.obstacles],
                                      dtype=float).reshape(-1, 2)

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
        """Bounding circle and heights (cx, cy, R, bottom, top) of every obstacle at ``t``."""
        static = self._static_circles
        if static is not None:
            return static
        return self._obstacle_circles_at(t)

    def _obstacle_circles_at(self, t: float) -> list[tuple[float, float, float, float, float]]:
        out = []
        for o in self.world.obstacles:  # type: ignore[union-attr]
            core, r2 = o.footprint(t)
            pts = np.asarray(core, dtype=float)
            c = pts.mean(axis=0)
            out.append((float(c[0]), float(c[1]),
                        float(np.max(np.hypot(*(pts - c).T))) + float(r2), o.bottom, o.top))
        return out

    def _circles_all(self, times: FloatArray) -> FloatArray:
        """(M, O, 5) :meth:`_obstacle_circles` at every time: moving obstacles' circles are
        translated by velocity * t (their shapes only translate)."""
        c0 = self._circ0
        if self._static_circles is not None:
            hit = self._circ_static_all
            if hit is None or hit.shape[0] != len(times):
                hit = self._circ_static_all = np.broadcast_to(c0, (len(times),) + c0.shape)
            return hit
        out = np.repeat(c0[None], len(times), axis=0)
        out[:, :, 0:2] += self._circ_vel[None] * np.asarray(times, dtype=float)[:, None, None]
        return out

    def _near_all(self, zz: FloatArray, qq: FloatArray, times: FloatArray) -> np.ndarray:
        """For every point zz[k] (configuration qq[k]) at times[k], (M,) bool: False when no body
        can be within the cut-off of any obstacle (bounding circles), or only vertically separated
        by more than the margin (such a pair can never bind)."""
        m = zz.shape[0]
        if not len(self.world.obstacles):  # type: ignore[union-attr]
            return np.zeros(m, dtype=bool)
        cols, thr = self._near_tables
        ref = np.concatenate([zz[:, :2], qq], axis=1)[:, cols]  # (M, 2, B) reference points
        circ = self._circles_all(times)  # (M, O, 5)
        d = np.hypot(ref[:, None, 0, :] - circ[:, :, 0:1], ref[:, None, 1, :] - circ[:, :, 1:2])
        return np.asarray((d < thr).any(axis=(1, 2)))

    @cached_property
    def _near_tables(self) -> tuple[np.ndarray, FloatArray]:
        """Columns of (z[:2], q) holding each body class's reference point (2, B), and the (O, B)
        thresholds cutoff + R_o + R_b of :meth:`_near_all` (-inf where the heights are apart by
        more than the margin)."""
        rob = self._body_robot
        cols = np.stack([np.where(rob < 0, 0, 2 + 5 * np.maximum(rob, 0)),
                         np.where(rob < 0, 1, 3 + 5 * np.maximum(rob, 0))])
        c0 = self._circ0
        zb, zt = self._body_z[:, 0], self._body_z[:, 1]
        vertical = np.maximum(zb[None, :] - c0[:, 4:5], c0[:, 3:4] - zt[None, :])
        thr = self.cutoff + c0[:, 2:3] + self._body_r[None, :]
        return cols, np.where(vertical <= self.margin, thr, -np.inf)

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
        d = self._disc_expr(q)
        fn = ca.Function("disc_pairs", [z], [ca.vertcat(d, ca.vec(ca.jacobian(d, z)))])
        return NumericFunction(fn), pairs

    def _disc_expr(self, q: ca.SX) -> ca.SX:
        """Distances of every platform-disc pair (i < j) at configuration q [m]."""
        assert self._disc_radii is not None
        n = self.model.team.n_robots
        return ca.vertcat(*[
            ca.sqrt((q[5 * i] - q[5 * j]) ** 2 + (q[5 * i + 1] - q[5 * j + 1]) ** 2 + 1e-18)
            - self._disc_radii[i] - self._disc_radii[j]
            for i in range(n) for j in range(i + 1, n)
        ])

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

    def prepare(self, horizon: int) -> None:
        """Build everything :meth:`rows` needs for ``horizon`` stage points (the mapped stage
        function, the compiled kernels, the label table), so that the first call is as fast as
        the others."""
        if self.world is None:
            return
        self._stage_map(int(horizon))
        if self._arrays is not None:
            compiled.warm_up(self.model.n_z)
        n = self.model.team.n_robots
        self._label_table(self._n_pair_codes + n * n)
        if self._disc_pairs is not None:
            _ = self._disc_codes
        if len(self.world.obstacles):
            _ = self._near_tables
        _ = self._none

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
        r = self.rows_per_stage
        out = ClearanceRows(np.full((h, r), np.inf), np.zeros((h, r, n_z)),
                            np.zeros((h, r), dtype=bool), self.theta)
        out.point = np.array(zz, dtype=float, order="C")
        out.offset = np.zeros((h, r))
        if self.world is None:
            return out
        pts = out.point[1:]  # (the reuse cache keeps views of this copy)
        times = np.asarray(times, dtype=float).reshape(h)
        # everything smooth in z for every stage point in one mapped call: q, dq/dz, the bodies'
        # cores and kinematics, the platform discs
        outs = self._stage_map(h).call_all(pts.T)
        qq = outs[0].T
        near = self._near_all(pts, qq, times)
        keys = [round(t * 1e6) for t in times.tolist()]
        cands = self._reuse(keys, pts)
        todo = [k for k in range(h) if cands[k] is None and near[k]]
        for k in range(h):
            if cands[k] is None and not near[k]:
                cands[k] = self._none
                self._cache[keys[k]] = (pts[k], self._none, 0)
        if todo:
            self.evaluations += len(todo)
            if self._arrays is not None:
                fresh = self._query_batch(np.array(todo, dtype=np.int64), pts, times, outs)
            else:
                fresh = [self._query(pts[k], float(times[k]), qq[k], True) for k in todo]
            for k, cand in zip(todo, fresh):
                cands[k] = cand
                self._cache[keys[k]] = (pts[k], cand, 0)
        stage_c, stage_g, stage_l, stage_k = self._stack(cands)  # type: ignore[arg-type]
        nd = len(self._disc_pairs[1]) if self._disc_pairs is not None else 0
        if self._arrays is not None:
            sel = np.full((h, r), -1, dtype=np.int64)
            disc_d = outs[-2].T if nd else np.zeros((h, 0))
            disc_g = outs[-1].reshape(nd, h, n_z) if nd else np.zeros((0, h, n_z))
            compiled.assemble_rows(
                stage_c, stage_g, stage_l, stage_k, np.ascontiguousarray(disc_d), disc_g,
                self._disc_codes if nd else np.zeros(0, np.int64), self.cutoff, out.point,
                self.k_pairs, self.midpoints, out.distance, out.grad, out.offset, out.active, sel)
            out.label_codes = sel
            out.label_table = self._label_table(int(sel.max()))
            return out
        if nd:
            # platform discs for every stage point (never reused), after each stage's pairs
            d = outs[-2].T  # (H, P)
            ks, js = np.nonzero(d < self.cutoff)
            if ks.size:
                gk = outs[-1].reshape(nd, h, n_z)[js, ks]
                stage_c = np.concatenate([stage_c, d[ks, js] - np.einsum("pn,pn->p", gk, pts[ks])])
                stage_g = np.concatenate([stage_g, gk])
                stage_l = np.concatenate([stage_l, self._disc_codes[js]])
                stage_k = np.concatenate([stage_k, ks])
                order = np.argsort(stage_k, kind="stable")
                stage_c, stage_g = stage_c[order], stage_g[order]
                stage_l, stage_k = stage_l[order], stage_k[order]
        if not stage_k.size:
            return out
        self._fill_all(out, 0, stage_c, stage_g, stage_l, stage_k, pts, "")
        if self.midpoints:
            # midpoint rows reuse the affine rows (supporting half-spaces) of the two adjacent
            # stage points, imposed half-way: block k gets stage k-1's rows, then stage k's
            prev = stage_k + 1 < h
            blk = np.concatenate([stage_k[prev] + 1, stage_k])
            order = np.argsort(blk, kind="stable")
            mids = 0.5 * (zz[:-1] + zz[1:])
            self._fill_all(out, self.k_pairs, np.concatenate([stage_c[prev], stage_c])[order],
                           np.concatenate([stage_g[prev], stage_g])[order],
                           np.concatenate([stage_l[prev], stage_l])[order], blk[order], mids,
                           "@mid")
        return out

    def _reuse(self, keys: list[int], pts: FloatArray) -> list[Candidates | None]:
        """Per stage point, the previous call's rows if they may be reused (see :meth:`rows`),
        else None; starts this call's cache."""
        old, self._cache = self._cache, {}
        h = len(keys)
        cands: list[Candidates | None] = [None] * h
        if self.refresh <= 1 or not old:
            return cands
        hits = [(k, old[key]) for k, key in enumerate(keys)
                if k + 1 > self.fresh_stages and key in old]
        hits = [(k, hit) for k, hit in hits if hit[2] + 1 < self.refresh]
        if not hits:
            return cands
        ks = [k for k, _ in hits]
        moved = np.abs(pts[ks] - np.array([hit[0] for _, hit in hits])).max(axis=1)
        for (k, (zp, cand, age)), dz in zip(hits, moved.tolist()):
            if dz <= self.reuse_radius:
                self._cache[keys[k]] = (zp, cand, age + 1)
                self.reused += 1
                cands[k] = cand
        return cands

    def _label_table(self, top: int) -> tuple[np.ndarray, np.ndarray]:
        """(labels of the pair codes 0..L-1 then their midpoint labels, as an object array;
        the column offsets 0 / L into it), L > top, grown when needed."""
        hit = self.__dict__.get("_tab")
        if hit is None or top >= hit[2]:
            n = self.model.team.n_robots
            size = min(max(2 * top + 2, 64), self._n_pair_codes + n * n)
            names = [self._name(c) for c in range(size)]
            tab = np.array(names + [x + "@mid" for x in names], dtype=object)
            off = np.zeros(self.rows_per_stage, dtype=np.int64)
            off[self.k_pairs :] = size
            hit = self._tab = (tab, off, size)
        return hit[0], hit[1]

    def _stage_map(self, h: int) -> NumericFunction:
        """The stage function (q, dq/dz, [bodies], [discs] of one z) mapped over h points."""
        key = ("stage", h)
        fn = self._maps.get(key)
        if fn is None:
            if len(self._maps) > 16:
                self._maps.clear()
            z = ca.SX.sym("z", self.model.n_z)
            q = self.model.q_expr(z)
            outs = [q, ca.jacobian(q, z)]
            if self._arrays is not None:
                outs += list(self._arrays.body_expr(q))
            if self._disc_radii is not None:
                d = self._disc_expr(q)
                outs += [d, ca.jacobian(d, z)]
            # dense outputs: no densifying MX layer around the compiled map
            stage = ca.Function("clearance_stage", [z], [ca.densify(o) for o in outs])
            fn = self._maps[key] = NumericFunction(jit.compiled(stage.map(h)))
        return fn

    @cached_property
    def _disc_codes(self) -> np.ndarray:
        dp = self._disc_pairs
        assert dp is not None
        n = self.model.team.n_robots
        return np.array([self._n_pair_codes + u * n + v for u, v in dp[1]], dtype=np.int64)

    @cached_property
    def _none(self) -> Candidates:
        nz = self.model.n_z
        return (np.empty(0), np.empty((0, nz)), np.empty(0, dtype=np.int64))

    @cached_property
    def _n_pair_codes(self) -> int:
        """Label codes: body b, obstacle o -> b * O + o; platform pair (u, v) -> this + u N + v."""
        w = self._obstacle_world
        return len(w.bodies) * len(w.obstacles)  # type: ignore[union-attr]

    def _stack(self, cands: list[Candidates]) -> tuple[FloatArray, FloatArray, np.ndarray,
                                                        np.ndarray]:
        sizes = [len(c[0]) for c in cands]
        if not sum(sizes):
            nz = self.model.n_z
            return np.empty(0), np.empty((0, nz)), np.empty(0, np.int64), np.empty(0, np.int64)
        return (np.concatenate([c[0] for c in cands]), np.concatenate([c[1] for c in cands]),
                np.concatenate([c[2] for c in cands]),
                np.repeat(np.arange(len(cands)), sizes))

    def _query_batch(self, todo: np.ndarray, pts: FloatArray, times: FloatArray,
                     outs: tuple[FloatArray, ...]) -> list[Candidates]:
        """:meth:`_query` of the stage points ``todo`` in one compiled call
        (:func:`~npd_mpc.geometry.compiled.stage_pairs`; ``outs``: the stage function's values at
        every stage point, :meth:`_stage_map`)."""
        w = self._arrays
        assert w is not None
        h = pts.shape[0]
        nz = self.model.n_z
        cores, kin, cen = w.unpack(outs[2], outs[3], outs[4], h)
        jac = np.ascontiguousarray(outs[1].reshape(-1, h, nz).transpose(1, 0, 2))
        lim = self.cutoff + 1e-9
        thr, vok = w._thresholds(lim)
        if w.o_moving.any():
            oc = np.ascontiguousarray(w.obstacle_cores(times))
            ocen = w.o_centre0[None] + w.o_vel[None] * times[:, None, None]
        else:
            oc, ocen = w.o_static[None], w.o_centre0[None]
        pu, pv, bu, bv, rsum = w._pair_arrays
        pairs = bool(w.world.platform_pairs) and pu.size > 0
        st, c, g, code = compiled.stage_pairs(
            todo.astype(np.int64), np.ascontiguousarray(cores), w.count, w.r, w.z0, w.z1, w.s,
            w.kind_code, w.bodies_robot, np.ascontiguousarray(cen), np.ascontiguousarray(kin),
            jac, pts, oc, w.o_count, w.o_r, w.o_z0, w.o_z1, np.ascontiguousarray(ocen), thr,
            vok, bu, bv, pairs, lim + rsum, self.cutoff, self._n_pair_codes)
        cuts = np.searchsorted(st, todo)
        ends = np.append(cuts[1:], st.size)
        return [(c[i:j], g[i:j], code[i:j]) if j > i else self._none
                for i, j in zip(cuts.tolist(), ends.tolist())]

    def _query(self, z: FloatArray, t: float, q: FloatArray,
               near: bool) -> Candidates:
        """(constants c (m,), gradients (m, n_z), label codes (m,)) of the obstacle pairs near z
        at time t, with distance ~ c + grad^T z: the world's per-pair query; ``q`` is the
        configuration of z and ``near`` its bound test (:meth:`_near_all`)."""
        if not near:
            return self._none
        # World.clearances_z without its per-call conversions (q comes from the mapped call)
        res = self._obstacle_world.clearances(  # type: ignore[union-attr]
            q, t=t, cutoff=self.cutoff, gradients=True
        )
        if not len(res):
            return self._none
        assert res.grad_q is not None
        g = res.grad_q @ self.model.num["dq_dz"](z)
        keep = np.linalg.norm(g, axis=1) > 1e-12
        if not self.robot_pairs:
            keep &= ~res.is_robot_pair
        idx = np.flatnonzero(keep)
        w = self._obstacle_world
        n_o, n = len(w.obstacles), self.model.team.n_robots  # type: ignore[union-attr]
        bodies = w.bodies  # type: ignore[union-attr]
        codes = np.array([
            self._n_pair_codes + int(res.robot[j]) * n + int(res.other[j]) if res.is_robot_pair[j]
            else bodies.index((str(res.kind[j]), int(res.robot[j]))) * n_o + int(res.other[j])
            for j in idx], dtype=np.int64)
        gi = g[idx]
        return res.distance[idx] - gi @ z, gi, codes

    def _name(self, code: int) -> str:
        """Label of a pair code (see :attr:`_n_pair_codes`)."""
        lab = self._names.get(code)
        if lab is None:
            w = self._obstacle_world
            base = self._n_pair_codes
            if code >= base:
                u, v = divmod(code - base, self.model.team.n_robots)
                lab = pair_label("platform", u, v, True)
            else:
                b, o = divmod(code, len(w.obstacles))  # type: ignore[union-attr]
                kind, robot = w.bodies[b]  # type: ignore[union-attr]
                lab = pair_label(kind, robot, o, False)
            lab = self._names[code] = lab
        return lab

    def _fill_all(self, out: ClearanceRows, col: int, c: FloatArray, g: FloatArray,
                  codes: np.ndarray, blocks: np.ndarray, points: FloatArray, suffix: str) -> None:
        """Rows of every block at once: per block (``blocks``, ascending, candidates in their
        order) the K smallest linearised distances at ``points[block]`` (stable order)."""
        if not blocks.size:
            return
        dist = c + np.einsum("pn,pn->p", g, points[blocks])
        order = np.lexsort((np.arange(blocks.size), dist, blocks))
        bs = blocks[order]
        rank = np.arange(bs.size) - np.searchsorted(bs, bs, side="left")
        keep = rank < self.k_pairs
        o, b, r = order[keep], bs[keep], rank[keep] + col
        out.distance[b, r] = dist[o]
        out.grad[b, r] = g[o]
        out.offset[b, r] = c[o]  # type: ignore[index]
        out.active[b, r] = True
        names = self._name
        cuts = np.searchsorted(b, np.arange(out.distance.shape[0] + 1))
        lab = codes[o].tolist()
        for k in np.flatnonzero(np.diff(cuts)).tolist():
            out.labels[k] += [names(x) + suffix for x in lab[cuts[k] : cuts[k + 1]]]
