"""The evasive safe stop: what the MPC commands when it has no usable plan and a moving obstacle
is coming.

A safe stop (all inputs zero) keeps the grasp, but a team standing still is only safe from static
obstacles. When the world has moving obstacles and the standing team's clearance would fall below
``margin`` within ``evade_horizon`` [s] (:meth:`~npd_mpc.geometry.world.World.swept_clearances`:
exact for a rigid translation, obstacles moving), the team moves its object at ``evade_speed``
[m/s] instead (inputs ``(u_x, u_y)``, every shape input zero: the locked mode keeps the grasp).
The directions of :data:`DIRECTIONS` are tried nearest the previous evasive one first (no
dithering), else nearest the reverse of the commanded velocity (the way the team came); the
first whose translation for ``evade_horizon`` keeps the margin (static and moving obstacles) is
taken, else the one with the largest clearance, if it beats standing still by 1 mm; a direction
counts only if the reduced model's rollout over the prediction horizon keeps every arm on its
side of its platform with X_i at least ``mu`` (or its start value, when that is lower).
Re-decided every control step, from the state then: the team stops once standing keeps the
margin.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ..team import FloatArray
from .problem import MpcProblem

__all__ = ["DIRECTIONS", "evasive_input"]

#: Directions tried by the evasive stop (unit vectors every 22.5 degrees).
DIRECTIONS = np.array([[math.cos(a), math.sin(a)]
                       for a in np.linspace(0.0, 2.0 * math.pi, 16, endpoint=False)])


def _order(prefer: FloatArray | None) -> np.ndarray:
    """Indices of :data:`DIRECTIONS`, nearest ``prefer`` (a direction, or None) first."""
    if prefer is None or not np.isfinite(prefer).all() or np.hypot(*prefer) == 0.0:
        return np.arange(len(DIRECTIONS))
    return np.argsort(-(DIRECTIONS @ (np.asarray(prefer) / np.hypot(*prefer))), kind="stable")


def evasive_input(world: Any, problem: MpcProblem, q: FloatArray, z: FloatArray, t: float,
                  x_sign: FloatArray, velocity: FloatArray,
                  last: FloatArray | None = None) -> FloatArray | None:
    """The object velocity (u_x, u_y) [m/s] the safe stop should move at, or None to stand still
    (no moving obstacle, standing keeps the margin for ``evade_horizon``, or no direction does
    better). ``q`` (5N,) and ``z`` are the current state, ``x_sign`` each arm's side,
    ``velocity`` the commanded velocity, ``last`` the previous evasive velocity."""
    s = problem.settings
    speed, horizon, margin = float(s.evade_speed), float(s.evade_horizon), float(s.margin)
    if world is None or speed <= 0.0 or not any(o.velocity != (0.0, 0.0) for o in world.obstacles):
        return None
    cutoff = margin + 1.0  # [m] pairs farther apart count as clear (and cost nothing)

    def clearance(v: FloatArray) -> float:
        """Smallest clearance [m] over the next ``horizon`` s translating at ``v``."""
        d = world.swept_clearances(q, np.array([[0.0, 0.0], horizon * v]),
                                   np.array([0.0, horizon]), t0=t, cutoff=cutoff)
        return float(np.min(d, initial=math.inf))

    best_c = clearance(np.zeros(2))
    if best_c >= margin:
        return None
    lower = np.minimum(s.mu, np.abs(problem.arm_x(z)) - 1e-3)
    prefer = last if last is not None else -np.asarray(velocity, dtype=float)
    best: FloatArray | None = None
    for i in _order(prefer):
        v = speed * DIRECTIONS[i]
        c = clearance(v)
        if c <= best_c + 1e-3:
            continue  # not better than standing (or than a direction tried before) by 1 mm
        uu = np.zeros((problem.horizon, problem.model.team.n_u))
        uu[:, :2] = v
        zz = problem.rollout(z, uu)
        if not np.isfinite(zz).all():
            continue
        xs = np.array([problem.arm_x(zk) for zk in zz[1:]]) * x_sign
        if (xs < lower).any():
            continue  # the rollout would fold an arm past mu (or over its platform)
        best_c, best = c, v
        if c >= margin:
            break  # the direction nearest the preferred one that keeps the margin
    return best
