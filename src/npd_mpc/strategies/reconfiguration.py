"""Internal reconfiguration (thesis 4.1.2, DESIGN.md §4.3): keep the object on its commanded
straight path and move only the platforms that would hit an obstacle, with their xi^r modes.

The planner (:func:`plan_reconfiguration`) is the "algorithm" the thesis assumes:

1. settle every platform to the travel heading theta (the thesis's phi_i(T0) = 0) and sweep the
   formation along the commanded velocity for the rest of the run (:func:`swept_clearances`);
   robots whose platform or links come closer than ``margin`` to an obstacle must move. If the
   grasped object itself would hit, no reconfiguration helps (:class:`InfeasibleError`).
2. for each such robot, in order, try targets Y_i^d nearest to the current Y_i first, on the arm
   circle of fixed beta_i with X_i^d = sqrt(R_i^2 - Y_i^d^2) >= mu; accept the first whose swept
   bodies clear every obstacle by ``margin`` and whose platform keeps ``margin`` from the other
   platforms at the target and along the way. No admissible target -> :class:`InfeasibleError`.

The controller then applies u = (v, u^r, 0) with u^r_i = gamma (Y_i - Y_i^d) until
|Y_i - Y_i^d| <= eps1, then u^r_i = 0 (latched), after which phi_i -> theta by (4.2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ..errors import InfeasibleError
from ..geometry import World
from ..simulate import Controller
from ..team import DOF_PER_ROBOT, FloatArray, Team
from .base import (
    ArmCircle,
    TravelFrame,
    arm_points,
    body_robot,
    platform_pair_clearance,
    set_arm,
    settled_configuration,
    swept_clearances,
)

_TARGET_STEP = 0.005  # [m] resolution of the Y_i^d search
_PATH_SAMPLES = 8  # intermediate arm poses checked against the other platforms


@dataclass
class ReconfigurationPlan:
    """Which robots move and where: ``Y_d[i]`` [m] (NaN for robots that keep their arm)."""

    moving: list[int]
    Y_d: FloatArray
    X_d: FloatArray
    alpha_d: FloatArray
    q_target: FloatArray  # settled, reconfigured configuration at the start position
    frame: TravelFrame
    clearance: float  # [m] smallest swept clearance of the reconfigured formation
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary."""
        return {
            "moving": self.moving,
            "Y_d": [None if math.isnan(y) else float(y) for y in self.Y_d],
            "clearance": float(self.clearance),
        }


def _robot_sweep(world: World, q: FloatArray, velocity: FloatArray, duration: float, t0: float,
                 owners: FloatArray, i: int, cutoff: float = math.inf) -> float:
    """Smallest swept clearance [m] of robot i's bodies (a bound >= ``cutoff`` if above it)."""
    sw = swept_clearances(world, q, velocity, duration, t0, bodies=owners == i, cutoff=cutoff)
    rows = sw[owners == i]
    return float(rows.min()) if rows.size else math.inf


def plan_reconfiguration(
    team: Team,
    q0: ArrayLike,
    world: World,
    velocity: ArrayLike,
    duration: float,
    *,
    margin: float = 0.05,
    mu: float = 0.3,
    t0: float = 0.0,
) -> ReconfigurationPlan:
    """Choose the robots that must move and their Y_i^d (module docstring).

    ``duration`` [s] is how long the formation travels (the sweep length); ``margin`` [m] the
    clearance to keep; ``mu`` [m] the smallest admissible X_i^d. Raises :class:`InfeasibleError`
    with the reason when no admissible reconfiguration exists.
    """
    frame = TravelFrame.of(velocity)
    v = frame.speed * frame.d
    q = settled_configuration(team, q0, frame.theta)
    owners = body_robot(world)
    sweep = swept_clearances(world, q, v, duration, t0, cutoff=margin)  # only < margin matters
    if not sweep.size:
        n = team.n_robots
        nan = np.full(n, np.nan)
        return ReconfigurationPlan([], nan, nan.copy(), nan.copy(), q, frame, math.inf)
    if np.any(owners == -1):
        obj = float(sweep[owners == -1].min())
        if obj < margin:
            raise InfeasibleError(
                f"the grasped object itself comes within {obj:.4f} m of an obstacle (margin "
                f"{margin} m): internal reconfiguration cannot avoid it; go round as a whole "
                "(strategy 'offset' or 'potential')"
            )
    per_robot = [float(sweep[owners == i].min()) for i in range(team.n_robots)]
    moving = [i for i, c in enumerate(per_robot) if c < margin]
    n = team.n_robots
    Y_d, X_d, alpha_d = np.full(n, np.nan), np.full(n, np.nan), np.full(n, np.nan)
    body = arm_points(team, q)
    for i in moving:
        j = DOF_PER_ROBOT * i
        circle = ArmCircle(float(team.l1[i]), float(team.l2[i]), float(q[j + 4]))
        R = circle.R
        if R <= mu:
            raise InfeasibleError(
                f"robot {i} (0-based) must move but its arm circle radius R = {R:.3f} m is not "
                f"above mu = {mu} m: no target keeps X_i^d >= mu; lower mu or change beta_{i}"
            )
        y_max = math.sqrt(R * R - mu * mu)
        y0 = float(body[i, 1])
        grid = np.arange(-y_max, y_max + 1e-12, _TARGET_STEP)
        grid = grid[np.argsort(np.abs(grid - y0), kind="stable")]
        alpha0 = float(q[j + 3])
        chosen = None
        for y in grid:
            a = circle.alpha_of_y(float(y))
            a += 2 * math.pi * round((alpha0 - a) / (2 * math.pi))  # shortest way round
            qc = set_arm(team, q, i, a, frame.theta)
            if _robot_sweep(world, qc, v, duration, t0, owners, i, cutoff=margin) < margin:
                continue
            path = [set_arm(team, q, i, alpha0 + s * (a - alpha0), frame.theta)
                    for s in np.linspace(0.0, 1.0, _PATH_SAMPLES + 1)[1:]]
            if platform_pair_clearance(world, np.array(path), i) >= margin:
                chosen = (float(y), a, qc)
                break
        if chosen is None:
            raise InfeasibleError(
                f"robot {i} (0-based) must move, but no target Y_{i}^d on its arm circle "
                f"(|Y| <= {y_max:.3f} m for X >= mu = {mu} m) clears the obstacles by {margin} m "
                "without driving its platform into another; go round as a whole "
                "(strategy 'offset' or 'potential')"
            )
        Y_d[i], alpha_d[i], q = chosen[0], chosen[1], chosen[2]
        X_d[i] = circle.xy(chosen[1])[0]
    final = float(swept_clearances(world, q, v, duration, t0)[owners >= 0].min())
    return ReconfigurationPlan(moving, Y_d, X_d, alpha_d, q, frame, final)


class ReconfigurationController(Controller):
    """u = (v, u^r, 0) with u^r_i = gamma (Y_i - Y_i^d) until |Y_i - Y_i^d| <= eps1, then 0.

    Parameters
    ----------
    team, world: the team and its world (obstacles).
    velocity: commanded object velocity (u_x, u_y) [m/s].
    duration: how long the formation travels [s] (sweep length of the planner).
    gamma [1/(m s)], eps1 [m], mu [m], margin [m]: see
        :class:`~npd_mpc.scenario.ReconfigurationSettings`.
    plan: a precomputed :class:`ReconfigurationPlan` (else planned at :meth:`reset`).
    """

    name = "reconfiguration"

    def __init__(self, team: Team, world: World, velocity: ArrayLike, duration: float, *,
                 gamma: float = 2.0, eps1: float = 1e-3, mu: float = 0.3, margin: float = 0.05,
                 plan: ReconfigurationPlan | None = None) -> None:
        self.team, self.world = team, world
        self.velocity = np.asarray(velocity, dtype=float)
        self.duration = float(duration)
        self.gamma, self.eps1, self.mu, self.margin = gamma, eps1, mu, margin
        self.plan = plan
        self._active = np.zeros(team.n_robots, dtype=bool)
        self._switch: list[float | None] = [None] * team.n_robots

    def reset(self, t0: float, q0: FloatArray) -> None:
        """Plan (if no plan was given) and arm the moving robots."""
        if self.plan is None:
            self.plan = plan_reconfiguration(
                self.team, q0, self.world, self.velocity, self.duration,
                margin=self.margin, mu=self.mu, t0=t0,
            )
        self._active[:] = False
        self._active[self.plan.moving] = True
        self._switch = [None] * self.team.n_robots

    def __call__(self, t: float, q: FloatArray) -> FloatArray:
        assert self.plan is not None, "reset() plans before the first call"
        u = np.zeros(self.team.n_u)
        u[:2] = self.velocity
        Y = arm_points(self.team, q)[:, 1]
        for i in np.flatnonzero(self._active):
            err = Y[i] - self.plan.Y_d[i]
            if abs(err) <= self.eps1:
                self._active[i] = False
                self._switch[i] = t
                continue
            u[2 + i] = self.gamma * err
        return u

    def info(self) -> dict[str, Any]:
        return {"reconfiguring": int(self._active.sum())}

    def summary(self) -> dict[str, Any]:
        """Plan and switching times, merged into the run's metrics."""
        out: dict[str, Any] = {}
        if self.plan is not None:
            out["plan"] = self.plan.to_dict()
            out["switch_times"] = [None if s is None else float(s) for s in self._switch]
        return out
