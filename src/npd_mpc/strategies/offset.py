"""Whole-formation lateral offset: u = (v, -k (y_c - y_c^d)) in the frame of the commanded
direction d (v = commanded speed, y_c = n . p_c the object's lateral coordinate, n the left normal).

The target offset y_c^d is the smallest lateral shift (on the side given by ``side``; ``auto``
takes the smaller one) for which the formation keeps ``margin`` from every obstacle for the rest of
the run (:func:`plan_offset`); 0 if the straight path is already clear.
"""

from __future__ import annotations

import math
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from ..errors import InfeasibleError
from ..geometry import World
from ..geometry.sweep import LateralSweep
from ..simulate import Controller, steps_per_control_period
from ..team import FloatArray, Team
from .base import TravelFrame, ee_points, settled_configuration
from .rollout import Rollout, RolloutCheck, StepCheck

_OFFSET_STEP = 0.01  # [m] resolution of the lateral-offset search


def _law(q: ca.SX, aux: ca.SX, p: ca.SX, sym: Any, n: int) -> tuple[ca.SX, ca.SX]:
    """:meth:`OffsetController.__call__` in CasADi: p = (k, v_x, v_y, n_x, n_y, y_target)."""
    pc = ca.sum2(sym.ee_positions(q)) / n
    lat = -p[0] * (p[3] * pc[0] + p[4] * pc[1] - p[5])
    return ca.vertcat(p[1] + lat * p[3], p[2] + lat * p[4], ca.DM.zeros(2 * n)), aux


class OffsetRollout:
    """Closed-loop rollouts of :class:`OffsetController` (no world in the loop: the law only
    needs q) on the simulator's plant (:mod:`.rollout`: the law and the plant compiled into one
    CasADi evaluation per chunk of control periods, every plant step of ``dt`` checked):
    the same run as :func:`~npd_mpc.simulate.simulate` with ``dt`` and ``control_period``.
    """

    def __init__(self, team: Team, world: World, velocity: ArrayLike, duration: float, *,
                 k: float = 1.0, t0: float = 0.0, dt: float = 0.01, control_period: float = 0.05,
                 x_tol: float = 1e-3) -> None:
        self.team, self.world, self.k, self.t0, self.dt = team, world, float(k), float(t0), dt
        self.frame = TravelFrame.of(velocity)
        self.ratio = steps_per_control_period(dt, control_period)
        self.n_steps = int(math.ceil(duration / dt - 1e-9))  # as simulate
        self.x_tol = x_tol
        self.steps = StepCheck(team, world, dt)
        n = team.n_robots
        self._roll = Rollout(team, dt, self.ratio, self.n_steps, "offset",
                             lambda q, a, p: _law(q, a, p, team.sym, n), 0, 6)

    def check(self, q0: FloatArray, offset: float, margin: float) -> RolloutCheck:
        """Roll out to ``offset`` [m] from ``q0``: ok iff the run reaches its end with every
        body-obstacle clearance >= ``margin`` [m], every platform pair >= min(margin, its
        clearance at T0) and no singularity."""
        w, team, n = self.world, self.team, self.team.n_robots
        q = team.check_q(q0)
        c0 = w.min_clearance_obstacles(q, self.t0)
        if c0 < margin:
            return RolloutCheck(False, c0, self.t0, "at the start, " + self.steps.what(q, self.t0))
        plat0 = float(w.platform_clearances(q[None, :])[0])
        pair_margin = min(margin, plat0)
        fr = self.frame
        y = float(fr.lateral(ee_points(team, q).mean(axis=0))) + offset
        params = np.array([self.k, *(fr.speed * fr.d), *fr.n, y])
        robots = np.arange(n)
        lower = min(c0, plat0)
        for done, qs, xs, _ in self._roll.chunks(q, params):
            ts = self.t0 + self.dt * np.arange(done + 1, done + len(qs) + 1)
            bad = ~np.isfinite(qs).all(axis=1) | (np.abs(xs) < self.x_tol).any(axis=1)
            if bad.any():  # stops the run: never "completed"
                return RolloutCheck(False, math.nan, float(ts[int(np.argmax(bad))]),
                                    "a singular arm (|X_i| < x_tol) or a non-finite state")
            fail, low = self.steps.check(qs, ts, margin, pair_margin, robots, obj=True)
            if fail is not None:
                return fail
            lower = min(lower, low)
        return RolloutCheck(True, lower)

    def clears(self, q0: FloatArray, offset: float, margin: float) -> bool:
        """True if :meth:`check` passes."""
        return self.check(q0, offset, margin).ok


class _SideScan:
    """Which lateral offsets ``sign * j * step`` (j = 0..n) pass the rigid sweep, found without
    testing every j: per (body, obstacle) pair the blocked offsets form one interval (the swept
    distance is convex in the shift, :mod:`npd_mpc.geometry.sweep`), inside a window known in
    closed form; a blocked j jumps to the end of its pair's interval by bisection. Gives exactly
    the j a test of every grid point would pass."""

    def __init__(self, sweep: LateralSweep, sign: float, steps: FloatArray, margin: float) -> None:
        self.sweep, self.sign, self.margin = sweep, sign, margin
        self.s = np.concatenate([[0.0], steps])  # offset magnitude of grid index j [m]
        self.n = len(steps)
        h = float(steps[0]) if len(steps) else _OFFSET_STEP
        self.active: list[tuple[int, int, int]] = []  # (pair, first j, last j) that may block
        for p in range(len(sweep.pairs)):
            win = sweep.window(p, margin)
            if win is None:
                continue
            lo, hi = sorted((sign * win[0], sign * win[1]))  # in terms of the magnitude
            j0, j1 = max(0, math.floor(lo / h) - 1), min(self.n, math.ceil(hi / h) + 1)
            if j0 <= j1:
                self.active.append((p, j0, j1))
        self._cache: dict[tuple[int, int], bool] = {}

    def _blocks(self, p: int, j: int) -> bool:
        key = (p, j)
        hit = self._cache.get(key)
        if hit is None:
            hit = self._cache[key] = self.sweep.distance(p, self.sign * self.s[j]) < self.margin
        return hit

    def next_clear(self, j: int, stride: int = 1) -> int | None:
        """Smallest j' >= j (a multiple of ``stride``) whose offset passes, None beyond the grid."""
        while j <= self.n:
            if j % stride:
                j += stride - j % stride
                continue
            blocker = next(((p, j1) for p, j0, j1 in self.active
                            if j0 <= j <= j1 and self._blocks(p, j)), None)
            if blocker is None:
                return j
            p, j1 = blocker
            lo, hi = j, j1 + 1  # blocked at lo; certainly clear at hi (outside the window)
            while hi - lo > 1:
                mid = (lo + hi) // 2
                if self._blocks(p, mid):
                    lo = mid
                else:
                    hi = mid
            j = hi
        return None


def plan_offset(team: Team, q0: ArrayLike, world: World, velocity: ArrayLike, duration: float, *,
                margin: float = 0.05, side: str = "auto", max_offset: float = 10.0,
                k: float = 1.0, t0: float = 0.0, dt: float = 0.01,
                control_period: float = 0.05) -> float:
    """Smallest lateral offset [m] (positive = left of the travel direction, on a 1 cm grid) that
    clears every obstacle by ``margin``: candidates must pass the rigid sweep of the formation at
    that offset (exact, :class:`~npd_mpc.geometry.sweep.LateralSweep`) and then the closed-loop
    rollout of :class:`OffsetController` on the simulator's plant with ``dt`` and
    ``control_period`` [s] (:class:`OffsetRollout`; the platforms trail their end-effectors
    while the formation moves sideways, and turn to the travel heading), so the accepted offset
    keeps ``margin`` in that run. After a failed rollout only every 5th cm is rolled out. Raises
    :class:`InfeasibleError` if none within ``max_offset``."""
    frame = TravelFrame.of(velocity)
    v = frame.speed * frame.d
    q = settled_configuration(team, q0, frame.theta)
    if not world.obstacles:
        return 0.0
    sweep = LateralSweep(world, q, v, duration, frame.n, t0)  # every body, the object included
    steps = np.arange(_OFFSET_STEP, max_offset + 1e-12, _OFFSET_STEP)
    signs = {"left": (1.0,), "right": (-1.0,), "auto": (1.0, -1.0)}[side]
    scans = [_SideScan(sweep, sign, steps, margin) for sign in signs]
    # the platforms trail their end-effectors while the formation moves sideways, so check the
    # actual closed-loop motion (the simulator's run) rather than a rigid sweep
    rollout = OffsetRollout(team, world, v, duration, k=k, t0=t0, dt=dt,
                            control_period=control_period)
    qq = team.check_q(q0)

    def rollout_ok(off: float) -> bool:
        return rollout.clears(qq, off, margin)

    rollouts = 0
    if scans[0].next_clear(0) == 0:
        if rollout_ok(0.0):
            return 0.0
        rollouts = 1
    # candidates in order of magnitude, left before right at equal magnitude
    nxt = [scan.next_clear(1) for scan in scans]
    while True:
        live = [(j, order) for order, j in enumerate(nxt) if j is not None]
        if not live:
            break
        j, order = min(live)
        stride = 5 if rollouts else 1
        if j % stride:  # after a failed rollout, try every 5 cm
            nxt[order] = scans[order].next_clear(j, stride)
            continue
        off = float(signs[order] * steps[j - 1])
        if rollout_ok(off):
            return off
        rollouts += 1
        nxt[order] = scans[order].next_clear(j + 1, 5)
    raise InfeasibleError(
        f"no lateral offset within {max_offset} m ({side} side) lets the formation pass every "
        f"obstacle with margin {margin} m; raise max_offset or the gain k (={k} 1/s), or try "
        "side = 'left'/'right'"
    )


class OffsetController(Controller):
    """Drive along the commanded direction while steering the object to the lateral offset."""

    name = "offset"

    def __init__(self, team: Team, world: World | None, velocity: ArrayLike, duration: float, *,
                 margin: float = 0.05, k: float = 1.0, side: str = "auto",
                 max_offset: float = 10.0, offset: float | None = None, dt: float = 0.01,
                 control_period: float = 0.05) -> None:
        self.team, self.world = team, world
        self.velocity = np.asarray(velocity, dtype=float)
        self.frame = TravelFrame.of(self.velocity)
        self.duration = float(duration)
        self.margin, self.k, self.side, self.max_offset = margin, k, side, max_offset
        self.offset = offset
        self.dt, self.control_period = dt, control_period  # the run's (the plan is checked on it)
        self.y_target = 0.0

    def reset(self, t0: float, q0: FloatArray) -> None:
        """Choose the offset (if not given) from the initial configuration."""
        if self.offset is None:
            self.offset = 0.0 if self.world is None else plan_offset(
                self.team, q0, self.world, self.velocity, self.duration, margin=self.margin,
                side=self.side, max_offset=self.max_offset, k=self.k, t0=t0, dt=self.dt,
                control_period=self.control_period)
        pc = ee_points(self.team, q0).mean(axis=0)
        self.y_target = float(self.frame.lateral(pc)) + self.offset

    def __call__(self, t: float, q: FloatArray) -> FloatArray:
        pc = ee_points(self.team, q).mean(axis=0)
        lat = -self.k * (float(self.frame.lateral(pc)) - self.y_target)
        u = np.zeros(self.team.n_u)
        u[:2] = self.frame.speed * self.frame.d + lat * self.frame.n
        return u

    def summary(self) -> dict[str, Any]:
        """The chosen lateral offset [m]."""
        return {"lateral_offset": None if self.offset is None or not math.isfinite(self.offset)
                else float(self.offset)}
