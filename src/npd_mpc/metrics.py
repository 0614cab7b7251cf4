"""Run metrics: one JSON-ready dict per simulated scenario (:func:`run_metrics`), and the one
definition of a successful run shared by every strategy (:func:`judge_run`)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from .simulate import SimulationResult
from .strategies.base import TravelFrame, wrap
from .team import DOF_PER_ROBOT, FloatArray

#: Largest max_t |h(q) - h(q0)| [m] of a run that kept its grasp. The locked modes keep h exactly;
#: what remains is the plant's RK4 drift (<= 1.1e-5 m over the reference batch, largest for the
#: lateral offset's fast sideways motion; ~1e-11 m otherwise), so 1e-4 m (0.1 mm) separates that
#: drift from a grasp that really changed (the shape modes, a bug) by an order of magnitude.
GRASP_TOLERANCE = 1e-4  # [m]
#: Default arrival tolerance of a velocity command, as a fraction of the commanded travel: a run
#: may end at most a fifth of its travel behind. Measured (families, seed 3): the MPC's runs that
#: ran to the end are <= 10 % short (34 runs), a potential-field detour round one obstacle 13 %
#: (thesis-potential) to 24 % (slower detours in the tests, which then count as stalled), while
#: runs that stop in front of an obstacle are >= 25 % short (298 of the 300 potential-field runs
#: without contact; the MPC's safe stops >= 31 %); the built-in wall scenario is 81 % short.
TRAVEL_TOLERANCE_FRACTION = 0.2
#: Default arrival tolerance of a goal [m] (twice the MPC's default ``goal_tolerance``).
GOAL_TOLERANCE = 0.1  # [m]
#: Simulator statuses that fail a run whatever else happened.
FAILURE_STATUSES = ("collision", "singularity", "non_finite", "controller_error")


def _num(x: float) -> float | None:
    """A float for JSON (None for inf / NaN, which JSON cannot hold)."""
    x = float(x)
    return x if math.isfinite(x) else None


def arrival_tolerance_for(velocity: ArrayLike, duration: float, goal: ArrayLike | None = None,
                      tolerance: float | None = None) -> float:
    """The arrival tolerance [m]: ``tolerance`` if given (the scenario's
    ``command.arrival_tolerance``), else :data:`GOAL_TOLERANCE` for a goal and
    :data:`TRAVEL_TOLERANCE_FRACTION` of the commanded travel (speed x duration) otherwise."""
    if tolerance is not None:
        return float(tolerance)
    if goal is not None:
        return GOAL_TOLERANCE
    return TRAVEL_TOLERANCE_FRACTION * TravelFrame.of(velocity).speed * float(duration)


def command_target(command: Any) -> list[float] | None:
    """The point a scenario's ``[command]`` must reach [m]: its ``goal``, else its last
    waypoint, else None (a velocity command)."""
    if getattr(command, "goal", None) is not None:
        return list(command.goal)
    waypoints = getattr(command, "waypoints", None)
    return list(waypoints[-1]) if waypoints else None


@dataclass(frozen=True)
class Verdict:
    """What :func:`judge_run` decided: ``success``, the run's ``status`` (the simulator's, or
    ``"stalled"`` / ``"grasp_lost"``), a one-line ``reason``, and the arrival figures:
    ``progress`` [m] (along-track progress of the object, or its final distance to the goal),
    ``required`` [m] (commanded travel, or 0 for a goal) and ``tolerance`` [m]."""

    success: bool
    status: str
    reason: str
    arrived: bool
    progress: float
    required: float
    tolerance: float


def judge_run(result: SimulationResult, velocity: ArrayLike, duration: float, *,
              goal: ArrayLike | None = None, arrival_tolerance: float | None = None,
              grasp_tolerance: float = GRASP_TOLERANCE) -> Verdict:
    """Did the run succeed? The one definition for every strategy. A run succeeds iff

    1. the simulator recorded no failure (status not in :data:`FAILURE_STATUSES`: collision,
       singularity, non-finite state, controller error);
    2. no contact: the minimum clearance over the run (platform pairs included) is >= 0 m;
    3. the grasp was kept: max_t |h(q) - h(q0)| <= ``grasp_tolerance`` [m]
       (:data:`GRASP_TOLERANCE`), else status ``"grasp_lost"``;
    4. the object arrived, within ``arrival_tolerance`` [m] (default :func:`arrival_tolerance_for`):
       for a ``goal`` [m], the final distance of the object (end-effectors' centroid) to it is
       <= the tolerance; for a velocity command, the object's along-track progress (along the
       commanded direction) is >= the commanded travel (speed x ``duration``) minus the
       tolerance. Otherwise status ``"stalled"`` (it ran without contact but did not arrive; a
       controller that ended the run early, e.g. the MPC's safe stop, adds its own reason).

    A run that ends early by its controller (status ``"stopped"``) succeeds if it arrived.
    """
    frame = TravelFrame.of(velocity)
    pc = result.object_path()
    tol = arrival_tolerance_for(velocity, duration, goal, arrival_tolerance)
    if goal is not None:
        g = np.asarray(goal, dtype=float).reshape(2)
        progress, required = float(np.hypot(*(pc[-1] - g))), 0.0
        arrived = progress <= tol
        short = (f"ended {progress:.2f} m from the goal ({g[0]:g}, {g[1]:g}) [m] "
                 f"(arrival tolerance {tol:g} m)")
    else:
        progress = float(frame.along(pc[-1] - pc[0]))
        required = frame.speed * float(duration)
        arrived = progress >= required - tol
        short = (f"{required - progress:.1f} m short of the commanded {required:g} m travel "
                 f"(progress {progress:.2f} m, arrival tolerance {tol:g} m)")
    status, reason = result.status, result.reason
    if status in FAILURE_STATUSES:
        return Verdict(False, status, reason, arrived, progress, required, tol)
    if result.min_clearance < 0.0:  # contact the run did not stop at (e.g. stop_on_collision off)
        assert result.clearance is not None
        k = int(np.nanargmin(result.clearance))
        return Verdict(False, "collision", f"contact (clearance {result.clearance[k]:.4f} m) at "
                       f"t = {result.t[k]:.3f} s", arrived, progress, required, tol)
    ge = result.grasp_error
    if not float(np.max(ge)) <= grasp_tolerance:
        k = int(np.argmax(ge > grasp_tolerance)) if np.any(ge > grasp_tolerance) else 0
        return Verdict(False, "grasp_lost", f"grasp error {ge[k]:.2e} m above the tolerance "
                       f"{grasp_tolerance:g} m at t = {result.t[k]:.3f} s", arrived, progress,
                       required, tol)
    if not arrived:
        why = short + (f"; {reason}" if reason else "")
        return Verdict(False, "stalled", why, False, progress, required, tol)
    return Verdict(True, status, reason, True, progress, required, tol)


def run_metrics(result: SimulationResult, scenario_name: str, strategy: str,
                velocity: Any, duration: float, *, goal: ArrayLike | None = None,
                arrival_tolerance: float | None = None) -> dict[str, Any]:
    """Metrics of a run.

    - ``success``, ``status``, ``reason``: :func:`judge_run` (no failure, no contact, grasp kept,
      arrived); ``simulator_status`` is the simulator's own status (``completed``: ran to the
      end; ``stopped``: the controller ended the run). ``arrival``: ``progress`` [m] (along-track,
      or final distance to the goal), ``required`` [m], ``tolerance`` [m], ``arrived``.
    - ``collided``: some clearance < 0 [m]; ``min_clearance`` [m] over time and all bodies
      (platform pairs included; null without obstacles or pairs).
    - ``max_grasp_error`` [m]: max over time of |h(q) - h(q0)|.
    - ``max_object_path_error`` [m]: largest distance of the end-effectors' centroid from the
      commanded straight path (the line through p_c(0) along the commanded velocity);
      ``max_object_track_error`` [m]: from the commanded point p_c(0) + v t.
    - ``min_X`` [m]: smallest body-frame X_i; ``final_heading_error`` [rad]: max_i
      |phi_i - theta| at the end (theta the travel heading).
    - ``final_time``, ``wall_time`` [s].
    """
    frame = TravelFrame.of(velocity)
    pc = result.object_path()
    rel = pc - pc[0]
    path_err = np.abs(rel @ frame.n)
    track = np.hypot(*(rel - np.outer(result.t - result.t[0], frame.speed * frame.d)).T)
    min_clear = result.min_clearance
    phi_end = result.q[-1, 2::DOF_PER_ROBOT]
    v = judge_run(result, velocity, duration, goal=goal, arrival_tolerance=arrival_tolerance)
    return {
        "scenario": scenario_name,
        "strategy": strategy,
        "success": v.success,
        "collided": bool(min_clear < 0.0),
        "status": v.status,
        "reason": v.reason,
        "simulator_status": result.status,
        "arrival": {"arrived": v.arrived, "progress": v.progress, "required": v.required,
                    "tolerance": v.tolerance},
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
