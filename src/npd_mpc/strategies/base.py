"""Helpers shared by the analytic strategies: the travel frame, arm circles, swept clearances.

The swept clearance of a body is its exact signed distance to an obstacle over a straight
translation: the set a convex rounded prism sweeps along a segment is again a rounded prism whose
core is the convex hull of the core and its translate, so one exact prism distance gives the
minimum over the whole motion (:meth:`npd_mpc.geometry.World.swept_clearances`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from ..errors import ConfigurationError
from ..geometry import World
from ..team import DOF_PER_ROBOT, FloatArray, Team


@dataclass(frozen=True)
class TravelFrame:
    """The commanded direction d (unit), its left normal n, heading theta [rad], speed [m/s]."""

    speed: float
    d: FloatArray
    n: FloatArray
    theta: float

    @classmethod
    def of(cls, velocity: ArrayLike) -> TravelFrame:
        """Frame of a commanded object velocity (u_x, u_y) [m/s] (non-zero)."""
        v = np.asarray(velocity, dtype=float).reshape(-1)
        speed = float(np.hypot(*v[:2])) if v.shape == (2,) else 0.0
        if not speed > 1e-12:
            raise ConfigurationError(
                f"the commanded velocity must be a non-zero (u_x, u_y) pair [m/s], got {velocity!r}"
            )
        d = v / speed
        return cls(speed, d, np.array([-d[1], d[0]]), math.atan2(d[1], d[0]))

    def lateral(self, p: ArrayLike) -> FloatArray:
        """Lateral coordinate(s) n . p [m] of point(s) p (..., 2)."""
        return np.asarray(p, dtype=float) @ self.n

    def along(self, p: ArrayLike) -> FloatArray:
        """Along-track coordinate(s) d . p [m]."""
        return np.asarray(p, dtype=float) @ self.d


def ee_points(team: Team, q: FloatArray) -> FloatArray:
    """End-effector positions (N, 2) [m] (fast path, q already validated)."""
    return np.asarray(team.num.ee_positions(q)).T


def arm_points(team: Team, q: FloatArray) -> FloatArray:
    """Body-frame arm coordinates (X_i, Y_i), shape (N, 2) [m] (fast path)."""
    return np.asarray(team.num.arm_body(q)).T


def wrap(a: ArrayLike) -> FloatArray:
    """Angle(s) wrapped to [-pi, pi)."""
    return (np.asarray(a, dtype=float) + math.pi) % (2 * math.pi) - math.pi


@dataclass(frozen=True)
class ArmCircle:
    """Robot i's end-effector circle at fixed beta (DESIGN.md §4.3, thesis Fig. 4.3).

    X = R cos(alpha + delta), Y = R sin(alpha + delta),
    R^2 = l1^2 + l2^2 + 2 l1 l2 cos(beta), delta = atan2(l2 sin beta, l1 + l2 cos beta).
    """

    l1: float
    l2: float
    beta: float

    @property
    def R(self) -> float:  # noqa: N802 - the thesis's symbol
        """Radius [m]."""
        return math.sqrt(max(self.l1**2 + self.l2**2 + 2 * self.l1 * self.l2 * math.cos(self.beta),
                             0.0))

    @property
    def delta(self) -> float:
        """Phase [rad]."""
        return math.atan2(self.l2 * math.sin(self.beta), self.l1 + self.l2 * math.cos(self.beta))

    def xy(self, alpha: float) -> tuple[float, float]:
        """(X, Y) [m] at shoulder angle alpha."""
        return self.R * math.cos(alpha + self.delta), self.R * math.sin(alpha + self.delta)

    def alpha_of_y(self, y: float) -> float:
        """The alpha with Y(alpha) = y on the X > 0 branch (|y| < R), unwrapped near 0."""
        return math.asin(max(-1.0, min(1.0, y / self.R))) - self.delta


def settled_configuration(team: Team, q: ArrayLike, theta: float) -> FloatArray:
    """q with every platform turned to heading ``theta`` about its fixed end-effector."""
    qq = np.array(team.check_q(q), dtype=float)
    ee = ee_points(team, qq)
    body = arm_points(team, qq)
    c, s = math.cos(theta), math.sin(theta)
    for i in range(team.n_robots):
        j = DOF_PER_ROBOT * i
        X, Y = body[i]
        qq[j] = ee[i, 0] - (c * X - s * Y)
        qq[j + 1] = ee[i, 1] - (s * X + c * Y)
        qq[j + 2] = theta
    return qq


def set_arm(team: Team, q: FloatArray, i: int, alpha: float, theta: float) -> FloatArray:
    """Copy of q with robot i's shoulder at ``alpha``, heading ``theta``, end-effector kept."""
    qq = np.array(q, dtype=float)
    j = DOF_PER_ROBOT * i
    ee = ee_points(team, qq)[i]
    circle = ArmCircle(float(team.l1[i]), float(team.l2[i]), float(qq[j + 4]))
    X, Y = circle.xy(alpha)
    c, s = math.cos(theta), math.sin(theta)
    qq[j : j + 4] = [ee[0] - (c * X - s * Y), ee[1] - (s * X + c * Y), theta, alpha]
    return qq


def swept_clearances(
    world: World, q: ArrayLike, velocity: ArrayLike, duration: float, t0: float = 0.0,
    bodies: ArrayLike | None = None, cutoff: float = math.inf,
) -> FloatArray:
    """Minimum signed distance [m] of every body (rows, ``world.bodies`` order) to every obstacle
    (columns) while the formation at ``q`` translates rigidly with ``velocity`` [m/s] for
    ``duration`` [s] from time ``t0`` (obstacles move with their own velocities). Shape (B, O);
    with a boolean mask ``bodies`` (B,) only those rows are computed (the others are inf).
    Exact where the body stays clear; if some pose penetrates, the value is negative (the
    penetration of the swept set, deeper than any single pose's). Pairs certainly farther than
    ``cutoff`` [m] get a lower bound >= ``cutoff`` instead (cheap; ``>= cutoff`` tests unchanged)."""
    v = np.asarray(velocity, dtype=float)
    return world.swept_clearances(q, np.array([[0.0, 0.0], v * duration]),
                                  np.array([0.0, duration]), t0, bodies, cutoff)


def body_robot(world: World) -> FloatArray:
    """Robot index of every body of ``world`` (-1 for the object), shape (B,)."""
    return np.array([i for _, i in world.bodies], dtype=int)


def platform_pair_clearance(world: World, qs: ArrayLike, robot: int | None = None) -> float:
    """Smallest platform-platform distance [m] at q, or over several configurations qs (K, 5N)
    (only pairs involving ``robot`` if given; inf if there are none)."""
    return float(world.platform_clearances(qs, robot=robot).min())
