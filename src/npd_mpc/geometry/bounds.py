"""Cheap bounds for the broad phase and the time-to-contact search (rounded prisms, see
:mod:`.analytic`): bounding circles, distance lower bounds (per pair, and for all pairs at once in
numpy: :class:`PairBounds`), circle entry times, and the exact first-contact time of a translating
footprint by Newton steps from the left. Lengths in metres, times in seconds, velocities in m/s.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .analytic import footprint_distance


def circle_entry(a: tuple, b: tuple, delta: float, wx: float, wy: float) -> float:
    """Earliest s >= 0 at which bounding circle a moved by w s comes within delta of circle b
    (inf if never) [s]."""
    px, py = a[0] - b[0], a[1] - b[1]
    rr = a[2] + b[2] + max(delta, 0.0)
    c = px * px + py * py - rr * rr
    if c <= 0.0:
        return 0.0
    ww = wx * wx + wy * wy
    pw = px * wx + py * wy
    if ww == 0.0 or pw >= 0.0:
        return math.inf
    disc = pw * pw - ww * c
    if disc < 0.0:
        return math.inf
    return max(0.0, (-pw - math.sqrt(disc)) / ww)


def bounds(shapes: list[tuple]) -> list[tuple]:
    """Bounding circle and heights (cx, cy, R, z0, z1, s3) of rounded prisms."""
    out = []
    for core, r2, z0, z1, s3 in shapes:
        k = len(core)
        if k == 1:
            (cx, cy), rad = core[0], r2
        elif k == 2:
            (x0, y0), (x1, y1) = core
            cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
            rad = 0.5 * math.hypot(x1 - x0, y1 - y0) + r2
        else:
            sx = sy = 0.0
            for x, y in core:
                sx += x
                sy += y
            cx, cy = sx / k, sy / k
            rr = 0.0
            for x, y in core:
                e = (x - cx) ** 2 + (y - cy) ** 2
                if e > rr:
                    rr = e
            rad = math.sqrt(rr) + r2
        out.append((cx, cy, rad, z0, z1, s3))
    return out


def cores_apart(a: tuple, b: tuple, ra: float, rb: float) -> bool:
    """True if the bounding circles of two cores (bounds minus the footprint radii) are apart."""
    return math.hypot(a[0] - b[0], a[1] - b[1]) - a[2] - b[2] + ra + rb > 1e-9


def lower_bound(a: tuple, b: tuple) -> float:
    """Lower bound [m] of the signed distance of two rounded prisms from their bounds."""
    dxy = math.hypot(a[0] - b[0], a[1] - b[1]) - a[2] - b[2]
    g = max(b[3] - a[4], a[3] - b[4])
    if dxy > 0.0 and g > 0.0:
        return math.hypot(dxy, g) - a[5] - b[5]
    return max(dxy, g) - a[5] - b[5]


def first_contact(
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
    s0: float = 0.0,
) -> float:
    """Smallest s >= s0 with footprint distance(a + w s, b) <= delta (+ tol), or inf beyond
    ``horizon`` (Newton from the left; ``s0`` must not be later than the contact)."""
    s = s0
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


class PairBounds:
    """Vectorised lower bounds of every (body, obstacle) distance: the package's broad phase.

    A broad phase only has to report a superset of the close pairs cheaply; this one does it with
    bounding volumes evaluated for all pairs at once in numpy: the distance of the bounding-circle
    centres (one complex subtraction and ``abs`` per pair) against precomputed thresholds that
    fold in the circles' radii, the exact vertical gap of the height intervals and the balls'
    radii. Everything that does not depend on the pose is computed once. For the teams and fields
    here (10 bodies, up to a few hundred obstacles) that is several times cheaper than moving FCL
    objects and colliding AABB trees. The few pairs that pass are then refined one by one
    (:meth:`refine`: the exact lower bound of :func:`lower_bound`). Lengths in metres, times in
    seconds.

    Parameters
    ----------
    bodies, obstacles:
        Rounded prisms ``(core, r2, z0, z1, s3)`` (see :mod:`.analytic`) of the bodies in any pose
        and of the obstacles at t = 0; only their radii and heights are kept.
    velocities:
        (O, 2) obstacle velocities [m/s] (bounding circles move with them).
    """

    #: [m] slack added to every comparison of a bound, so rounding never drops a pair
    SLACK = 1e-9

    def __init__(self, bodies: list[tuple], obstacles: list[tuple], velocities: np.ndarray) -> None:
        bb = bounds(bodies)
        ob = bounds(obstacles)
        n_b, n_o = len(bb), len(ob)
        rad_b = np.array([b[2] for b in bb], dtype=float).reshape(n_b, 1)
        rad_o = np.array([o[2] for o in ob], dtype=float).reshape(1, n_o)
        #: (B,) bounding-circle radii of the bodies' footprints [m]
        self.radius_body = rad_b.ravel()
        c0 = np.array([o[:2] for o in ob], dtype=float).reshape(n_o, 2)
        vel = np.asarray(velocities, dtype=float).reshape(n_o, 2)
        self._c0 = c0[:, 0] + 1j * c0[:, 1]
        self._vel = vel[:, 0] + 1j * vel[:, 1]
        self.moving = bool(np.any(vel != 0.0))
        z0b = np.array([b[3] for b in bb]).reshape(n_b, 1)
        z1b = np.array([b[4] for b in bb]).reshape(n_b, 1)
        z0o = np.array([o[3] for o in ob]).reshape(1, n_o)
        z1o = np.array([o[4] for o in ob]).reshape(1, n_o)
        gap = np.maximum(z0o - z1b, z0b - z1o)  # signed vertical gap of every pair
        balls = np.array([b[5] for b in bb]).reshape(n_b, 1) + np.array(
            [o[5] for o in ob]
        ).reshape(1, n_o)
        rsum = rad_b + rad_o
        discs = np.array([s[1] for s in bodies], dtype=float).reshape(n_b, 1) + np.array(
            [s[1] for s in obstacles], dtype=float
        ).reshape(1, n_o)
        # coarse bound max(|c_b - c_o| - rsum, gap) - balls: folded into two (B, O) arrays
        self._rsum_balls = rsum + balls
        self._gap_balls = gap - balls
        self._apart_at = rsum - discs + 1e-9  # centre distance above which the cores are apart
        self._thresholds: dict[float, np.ndarray] = {}  # per cut-off: see below()
        # flat Python lists for the per-pair refinement
        self._n_o = n_o
        self._rad_o = rad_o.ravel().tolist()
        self._rsum = rsum.ravel().tolist()
        self._gap = gap.ravel().tolist()
        self._balls = balls.ravel().tolist()
        self._discs = discs.ravel().tolist()

    def centres(self, t: float) -> np.ndarray:
        """(O,) obstacle bounding-circle centres at time ``t`` [s], as complex x + iy."""
        return self._c0 + t * self._vel if self.moving else self._c0

    def distances(self, centres: np.ndarray, t: float) -> np.ndarray:
        """(B, O) distances of the body bounding-circle ``centres`` ((B,) complex) to the
        obstacles' at time ``t``."""
        return np.abs(np.subtract.outer(centres, self.centres(t)))

    def coarse(self, dist: np.ndarray) -> np.ndarray:
        """(B, O) lower bounds [m] from :meth:`distances` (circle gap or vertical gap, the larger;
        :meth:`refine` adds the diagonal case)."""
        return np.maximum(dist - self._rsum_balls, self._gap_balls)

    def refined_min_expr(self, bodies: list[tuple], t: Any) -> Any:
        """CasADi expression of the smallest per-pair lower bound of :meth:`refine` (or
        :meth:`refine_segment`) over every pair, for one pose: ``bodies`` per body either
        ``(x, y)`` (its bounding-circle centre) or ``(ax, ay, bx, by)`` (a capsule link's
        segment), as CasADi scalars; ``t`` the time [s]. Never above the exact distance. Built
        with matrix operations (one (B, O) block per body kind), not pair by pair."""
        import casadi as ca

        n_o = self._n_o
        if n_o == 0:
            return ca.inf
        if self.moving:  # obstacle centres at time t
            c0, vel = self._c0.tolist(), self._vel.tolist()
            ox = ca.horzcat(*[c.real + t * w.real for c, w in zip(c0, vel)])
            oy = ca.horzcat(*[c.imag + t * w.imag for c, w in zip(c0, vel)])
        else:
            ox, oy = ca.DM(self._c0.real).T, ca.DM(self._c0.imag).T
        rsum = np.asarray(self._rsum).reshape(-1, n_o)
        gap = np.asarray(self._gap).reshape(-1, n_o)
        balls = np.asarray(self._balls).reshape(-1, n_o)
        rad_o = np.asarray(self._rad_o).reshape(1, n_o)
        mins = []
        for kind in (2, 4):
            rows = [b for b, g in enumerate(bodies) if len(g) == kind]
            if not rows:
                continue
            k = len(rows)
            cols = [ca.vertcat(*[bodies[b][c] for b in rows]) for c in range(kind)]
            OX, OY = ca.repmat(ox, k, 1), ca.repmat(oy, k, 1)
            if kind == 2:
                BX, BY = ca.repmat(cols[0], 1, n_o), ca.repmat(cols[1], 1, n_o)
                dxy = ca.sqrt((BX - OX) ** 2 + (BY - OY) ** 2) - ca.DM(rsum[rows])
            else:
                AX, AY = ca.repmat(cols[0], 1, n_o), ca.repmat(cols[1], 1, n_o)
                EX, EY = ca.repmat(cols[2] - cols[0], 1, n_o), ca.repmat(cols[3] - cols[1], 1, n_o)
                u = ((OX - AX) * EX + (OY - AY) * EY) / (EX * EX + EY * EY)
                u = ca.fmin(ca.fmax(u, 0.0), 1.0)
                dxy = ca.sqrt((OX - AX - u * EX) ** 2 + (OY - AY - u * EY) ** 2) - ca.DM(
                    np.repeat(rad_o, k, axis=0))
            g = gap[rows]
            pos = ca.DM((g > 0.0).astype(float))
            gd = ca.DM(g)
            lb = pos * ca.sqrt(ca.fmax(dxy, 0.0) ** 2 + gd * gd) + (1 - pos) * ca.fmax(dxy, gd)
            mins.append(ca.mmin(lb - ca.DM(balls[rows])))
        return ca.mmin(ca.vertcat(*mins))

    def below(self, dist: np.ndarray, limit: float) -> np.ndarray:
        """Ascending flat indices ``body * O + obstacle`` of the pairs whose coarse bound is below
        ``limit`` [m] (one comparison per pair; the thresholds of a few limits are kept)."""
        thr = self._thresholds.get(limit)
        if thr is None:
            if len(self._thresholds) >= 8:
                self._thresholds.clear()
            lim = limit + self.SLACK
            thr = np.where(self._gap_balls < lim, self._rsum_balls + lim, -np.inf)
            self._thresholds[limit] = thr
        return (dist < thr).ravel().nonzero()[0]

    def apart(self, dist: np.ndarray) -> np.ndarray:
        """(B, O) True where the two cores are certainly disjoint (bounding circles apart)."""
        return dist > self._apart_at

    def refine(self, k: int, dist: float) -> tuple[float, bool]:
        """For flat pair index ``k`` at centre distance ``dist`` [m]: the lower bound of
        :func:`lower_bound` [m] and whether the cores are certainly disjoint (the ``disjoint``
        promise of :func:`~.analytic.prism_distance`)."""
        dxy = dist - self._rsum[k]
        g = self._gap[k]
        if g > 0.0:
            lb = math.hypot(dxy, g) if dxy > 0.0 else g
        else:
            lb = dxy if dxy > g else g
        return lb - self._balls[k], dxy + self._discs[k] > 1e-9

    def refine_segment(
        self, k: int, centre: complex, ax: float, ay: float, bx: float, by: float
    ) -> tuple[float, bool]:
        """:meth:`refine` for a body whose footprint is the segment a-b (a capsule link; core
        radius 0): the same bound with the distance of the obstacle's circle ``centre`` to the
        segment in place of the circle gap (never weaker, much tighter for long links)."""
        cx, cy = centre.real, centre.imag
        ex, ey = bx - ax, by - ay
        ee = ex * ex + ey * ey
        u = ((cx - ax) * ex + (cy - ay) * ey) / ee if ee > 0.0 else 0.0
        u = 0.0 if u < 0.0 else (1.0 if u > 1.0 else u)
        dxy = math.hypot(cx - ax - u * ex, cy - ay - u * ey) - self._rad_o[k % self._n_o]
        g = self._gap[k]
        if g > 0.0:
            lb = math.hypot(dxy, g) if dxy > 0.0 else g
        else:
            lb = dxy if dxy > g else g
        return lb - self._balls[k], dxy + self._discs[k] > 1e-9
