"""Whole-formation lateral offset: u = (v, -k (y_c - y_c^d)) in the frame of the commanded
direction d (v = commanded speed, y_c = n . p_c the object's lateral coordinate, n the left normal).

The target offset y_c^d is the smallest lateral shift (on the side given by ``side``; ``auto``
takes the smaller one) for which the formation keeps ``margin`` from every obstacle for the rest of
the run (:func:`plan_offset`); 0 if the straight path is already clear.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ..errors import InfeasibleError
from ..geometry import World
from ..simulate import Controller, simulate
from ..team import DOF_PER_ROBOT, FloatArray, Team
from .base import TravelFrame, ee_points, settled_configuration, swept_clearances

_OFFSET_STEP = 0.01  # [m] resolution of the lateral-offset search
_ROLLOUT_DT = 0.05  # [s] step of the closed-loop check of a candidate offset


def shifted(team: Team, q: FloatArray, delta: FloatArray) -> FloatArray:
    """q with every platform translated by ``delta`` (2,) [m]."""
    qq = np.array(q, dtype=float)
    for i in range(team.n_robots):
        qq[DOF_PER_ROBOT * i : DOF_PER_ROBOT * i + 2] += delta
    return qq


def plan_offset(team: Team, q0: ArrayLike, world: World, velocity: ArrayLike, duration: float, *,
                margin: float = 0.05, side: str = "auto", max_offset: float = 10.0,
                k: float = 1.0, t0: float = 0.0) -> float:
    """Smallest lateral offset [m] (positive = left of the travel direction) that clears every
    obstacle by ``margin``: candidates must pass the rigid sweep of the formation at that offset
    (cheap) and then a closed-loop rollout of :class:`OffsetController` (full model, 50 ms steps;
    the platforms trail their end-effectors while the formation moves sideways). Raises
    :class:`InfeasibleError` if none within ``max_offset``."""
    frame = TravelFrame.of(velocity)
    v = frame.speed * frame.d
    q = settled_configuration(team, q0, frame.theta)
    if not world.obstacles:
        return 0.0
    robots = np.array([i >= -1 for _, i in world.bodies])  # every body, the object included

    def swept_ok(off: float) -> bool:
        sw = swept_clearances(world, shifted(team, q, off * frame.n), v, duration, t0)
        return bool(sw[robots].min() >= margin)

    def rollout_ok(off: float) -> bool:
        # the platforms trail their end-effectors while the formation moves sideways, so check
        # the actual closed-loop motion (full model, coarse steps) rather than a rigid sweep
        ctrl = OffsetController(team, None, v, duration, k=k, offset=off)
        res = simulate(team, q0, ctrl, duration, dt=_ROLLOUT_DT, control_period=_ROLLOUT_DT,
                       world=world, t0=t0, stop_on_collision=True)
        return bool(res.completed and res.clearance is not None
                    and res.clearance.min() >= margin)

    def clear(off: float) -> bool:
        return swept_ok(off) and (off == 0.0 or rollout_ok(off))

    if clear(0.0):
        return 0.0
    steps = np.arange(_OFFSET_STEP, max_offset + 1e-12, _OFFSET_STEP)
    signs = {"left": (1.0,), "right": (-1.0,), "auto": (1.0, -1.0)}[side]
    candidates = sorted(((s, sign) for s in steps for sign in signs), key=lambda c: c[0])
    rollouts = 0
    for s, sign in candidates:
        if not swept_ok(sign * s):
            continue
        if rollouts and round(s / _OFFSET_STEP) % 5:  # after a failed rollout, try every 5 cm
            continue
        if rollout_ok(sign * s):
            return float(sign * s)
        rollouts += 1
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
                 max_offset: float = 10.0, offset: float | None = None) -> None:
        self.team, self.world = team, world
        self.velocity = np.asarray(velocity, dtype=float)
        self.frame = TravelFrame.of(self.velocity)
        self.duration = float(duration)
        self.margin, self.k, self.side, self.max_offset = margin, k, side, max_offset
        self.offset = offset
        self.y_target = 0.0

    def reset(self, t0: float, q0: FloatArray) -> None:
        """Choose the offset (if not given) from the initial configuration."""
        if self.offset is None:
            self.offset = 0.0 if self.world is None else plan_offset(
                self.team, q0, self.world, self.velocity, self.duration, margin=self.margin,
                side=self.side, max_offset=self.max_offset, k=self.k, t0=t0)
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
