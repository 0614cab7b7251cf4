"""References of the guided MPC: what one candidate's problem tracks over the horizon.

A *route* (from :mod:`npd_mpc.guidance`) is a polyline for the object centre p_c. Its reference
at one solve, from the current state z at time t:

- the progress point: s_0 = the route's arc length nearest to p_c, and the reference points
  r_k = route(s_0 + v_r t_k) at the stage times t_k, so the carrot moves at the route speed v_r
  from where the object is (no wind-up when it was held back);
- contouring weights W_k = w_contour n_k n_k' + w_lag t_k t_k' (t_k, n_k the route's tangent and
  normal at r_k): cross-track error is expensive, lag cheap;
- velocity v_r t_k per stage and the platforms' heading along the route (turned by pi for an arm
  behind its platform, which travels backwards as in the thesis's swing).

The route speed v_r is the commanded speed stretched by how much longer the route is than its
straight chord (so the commanded progress is kept), at most ``route_speed_max``.

The "stay on the line" candidate tracks the commanded line with the heavy ``w_line_contour`` and
adds posture references from the analytic reconfiguration plan (DESIGN.md §4.3, §9): each robot
that must move drives its shoulder to alpha_i^d and keeps beta_i; every other robot keeps its
posture. The posture weights start at ``start`` [s] (the plan's own timing: at once, which is no
later than Tc - T1bar - T2bar).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike

from ..guidance.route import Route, tangent_weights
from ..team import FloatArray
from .problem import MpcProblem, Reference, wrap_to
from .settings import MpcSettings

__all__ = ["PostureTargets", "RouteLike", "posture_targets", "route_reference", "route_speed"]


class RouteLike(Protocol):
    """What the references need of a route (:class:`npd_mpc.guidance.Route`)."""

    @property
    def length(self) -> float: ...  # [m]

    def project(self, p: ArrayLike) -> float | FloatArray: ...

    def point(self, s: ArrayLike) -> FloatArray: ...

    def tangent(self, s: ArrayLike) -> FloatArray: ...


@dataclass(frozen=True)
class PostureTargets:
    """Internal-mode references: (alpha, beta) targets (N, 2) [rad] and per-robot weights (N,)
    [1/rad^2], active from time ``start`` [s]."""

    targets: FloatArray
    weights: FloatArray
    start: float = 0.0


def route_reference(
    problem: MpcProblem,
    z: FloatArray,
    t: float,
    route: RouteLike,
    speed: float,
    u_prev: FloatArray,
    *,
    w_contour: float,
    w_lag: float,
    x_sign: FloatArray,
    x_lower: FloatArray,
    end: str = "continue",
    posture: PostureTargets | None = None,
    s0: float | None = None,
) -> Reference:
    """The :class:`~npd_mpc.mpc.problem.Reference` of one candidate (module docstring).

    ``speed`` [m/s] is the route speed v_r; ``end`` = "continue" (a velocity command: the route
    goes on straight past its end) or "stop" (a goal: the carrot stops at the end, and the
    velocity reference slows down to reach it exactly). ``s0``: the route's arc length at
    ``z``'s object centre (``route.project``), when the caller has it already."""
    h = problem.horizon
    times = problem.stage_times  # (H+1,)
    at = route.project(np.asarray(z[:2], dtype=float)) if s0 is None else s0
    s = (at if isinstance(at, float) else float(np.asarray(at).reshape(()))) + speed * times
    if end == "stop":
        s = np.minimum(s, route.length)
    if isinstance(route, Route):  # per-segment weights and headings, from one segment search
        r, tang, seg = route.segment_frame(s)
        tw = route.segment_weights(w_contour, w_lag)[seg]
        heading = route.segment_headings[seg[1:]]  # (H,)
    else:
        r = np.asarray(route.point(s), dtype=float).reshape(h + 1, 2)
        tang = np.asarray(route.tangent(s), dtype=float).reshape(h + 1, 2)
        tw = tangent_weights(tang, w_contour, w_lag)
        heading = np.arctan2(tang[1:, 1], tang[1:, 0])  # (H,)
    # stage velocities: the carrot's displacement over each stage (exact on straight pieces,
    # slows to the goal with end = "stop")
    v_ref = (r[1:] - r[:-1]) / problem.steps[:, None]
    n = problem.n
    phis = np.asarray(z[2::3][:n], dtype=float)
    back = np.where(np.asarray(x_sign) < 0.0, math.pi, 0.0)
    # unwrapped stage by stage so that a turning route stays continuous: the first stage next
    # to the current headings, each later one within pi of the one before
    target = heading[:, None] + back[None, :]  # (H, N)
    first = wrap_to(target[0], phis)
    steps = wrap_to(target[1:] - target[:-1], 0.0)
    phi_ref = np.empty_like(target)
    phi_ref[0] = first
    phi_ref[1:] = first[None, :] + np.cumsum(steps, axis=0)
    ref = Reference(v_ref=v_ref, phi_ref=phi_ref, u_prev=np.asarray(u_prev, dtype=float),
                    track=r, track_weight=tw, x_sign=np.asarray(x_sign, dtype=float),
                    x_lower=np.asarray(x_lower, dtype=float))
    if posture is not None:
        tk = t + times
        on = (tk >= posture.start - 1e-9).astype(float)
        ref.posture = np.broadcast_to(posture.targets, (h + 1, n, 2)).copy()
        ref.posture_weight = on[:, None] * np.asarray(posture.weights, dtype=float)[None, :]
    return ref


def route_speed(route: Any, speed: float, settings: MpcSettings) -> float:
    """The route speed v_r [m/s]: the commanded ``speed`` stretched by the route's length over
    its chord (so that following the route keeps the commanded progress), at most
    ``route_speed_max`` times the command and 0.95 u_max; never below the command."""
    pts = np.asarray(route.points, dtype=float)
    chord = float(np.hypot(*(pts[-1] - pts[0])))
    stretch = float(route.length) / chord if chord > 1e-9 else 1.0
    cap = max(min(settings.route_speed_max * speed, 0.95 * settings.u_max), speed)
    return float(min(max(speed * stretch, speed), cap))


def posture_targets(route: Any, q0: ArrayLike, settings: MpcSettings, start: float
                    ) -> PostureTargets | None:
    """The "stay on the line" candidate's posture references from its reconfiguration plan
    (``route.reconfiguration.plan``): the moving robots' shoulders to alpha_i^d with
    ``w_posture``, every elbow and the other robots' shoulders held at ``q0``'s with
    ``w_posture_hold`` (the moving robots' elbows with ``w_posture``). None if no robot moves."""
    plan = getattr(getattr(route, "reconfiguration", None), "plan", None)
    if plan is None or not plan.moving:
        return None
    qq = np.asarray(q0, dtype=float).reshape(-1, 5)
    targets = qq[:, 3:5].copy()
    weights = np.full(len(qq), settings.w_posture_hold)
    for i in plan.moving:
        targets[i, 0] = float(plan.alpha_d[i])
        weights[i] = settings.w_posture
    return PostureTargets(targets, weights, start=float(start))
