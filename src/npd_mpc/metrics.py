"""Run metrics: one JSON-ready dict per simulated scenario (see :func:`run_metrics`)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .simulate import SimulationResult
from .strategies.base import TravelFrame, wrap
from .team import DOF_PER_ROBOT, FloatArray


def _num(x: float) -> float | None:
    """A float for JSON (None for inf / NaN, which JSON cannot hold)."""
    x = float(x)
    return x if math.isfinite(x) else None


def run_metrics(result: SimulationResult, scenario_name: str, strategy: str,
                velocity: Any, duration: float) -> dict[str, Any]:
    """Metrics of a run.

    - ``success``: no collision, no failure, ran to the end (``duration``).
    - ``collided``: some clearance < 0 [m]; ``min_clearance`` [m] over time and all bodies
      (platform pairs included; null without obstacles or pairs).
    - ``max_grasp_error`` [m]: max over time of |h(q) - h(q0)|.
    - ``max_object_path_error`` [m]: largest distance of the end-effectors' centroid from the
      commanded straight path (the line through p_c(0) along the commanded velocity);
      ``max_object_track_error`` [m]: from the commanded point p_c(0) + v t.
    - ``min_X`` [m]: smallest body-frame X_i; ``final_heading_error`` [rad]: max_i
      |phi_i - theta| at the end (theta the travel heading).
    - ``final_time``, ``wall_time`` [s]; ``status`` and ``reason`` of the simulator.
    """
    frame = TravelFrame.of(velocity)
    pc = result.object_path()
    rel = pc - pc[0]
    path_err = np.abs(rel @ frame.n)
    track = np.hypot(*(rel - np.outer(result.t - result.t[0], frame.speed * frame.d)).T)
    min_clear = result.min_clearance
    collided = bool(min_clear < 0.0)
    ran_to_end = result.final_time >= result.t[0] + duration - 0.5 * result.dt
    phi_end = result.q[-1, 2::DOF_PER_ROBOT]
    return {
        "scenario": scenario_name,
        "strategy": strategy,
        "success": bool(result.status == "completed" and not collided and ran_to_end),
        "collided": collided,
        "status": result.status,
        "reason": result.reason,
        "min_clearance": _num(min_clear),
        "max_grasp_error": float(np.max(result.grasp_error)),
        "max_object_path_error": float(np.max(path_err)),
        "max_object_track_error": float(np.max(track)),
        "min_X": float(np.min(result.X)),
        "final_heading_error": float(np.max(np.abs(wrap(phi_end - frame.theta)))),
        "final_time": float(result.final_time),
        "wall_time": float(result.wall_time),
        "n_robots": int(result.team.n_robots),
    }


def clearance_split(result: SimulationResult, world: Any) -> tuple[FloatArray, FloatArray]:
    """Per step: the smallest body-obstacle clearance and the smallest platform-pair clearance
    [m] (inf where there is none)."""
    obst = np.full(len(result.t), np.inf)
    pairs = np.full(len(result.t), np.inf)
    for k, q in enumerate(result.q):
        obst[k], pairs[k] = world.min_clearance_split(q, float(result.t[k]))
    return obst, pairs
