"""The "stay on the line" candidate: the commanded straight line, offered when the thesis's
analytic feasibility test (:func:`npd_mpc.feasibility.feasibility_test`) says internal
reconfiguration suffices (or that no robot needs to move). The report rides on the route: its
``plan`` (``moving``, ``Y_d``, ``alpha_d``) and ``T_bar``, ``Tc`` are the references the local
planner needs to reconfigure in time. Only the public API of the test is used, so changes to the
reconfiguration planner flow through.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..feasibility import FeasibilityReport, feasibility_test
from ..geometry import World
from ..team import Team
from .footprint import posture_key
from .route import Route
from .scene import Scene
from .settings import GuidanceSettings

FloatArray = NDArray[np.float64]

__all__ = ["LineCandidate"]


class LineCandidate:
    """Builds the line candidate and caches the (costly) feasibility test.

    The test runs on the first request. While the arm postures are those of the test (no
    reconfiguration started), later requests only refresh Tc (``World.time_to_contact``, cheap):
    same posture on the same line means the same plan and T_bar, so the verdict turns infeasible
    once starting now would be too late. With moving obstacles the whole test is re-run every
    ``feasibility_period``. Once the postures changed (the reconfiguration is under way, or done)
    the report is kept as it was: its plan is what the local planner is executing.
    """

    def __init__(self, team: Team, world: World, settings: GuidanceSettings,
                 params: dict[str, Any]) -> None:
        self.team, self.world, self.settings, self.params = team, world, settings, params
        self._moving = any(o.velocity != (0.0, 0.0) for o in world.obstacles)
        self._cache: tuple[FeasibilityReport, float, FloatArray] | None = None

    def route(self, q: FloatArray, p: FloatArray, t: float, left: float, origin: FloatArray,
              end: FloatArray, velocity: FloatArray, open_end: bool, heading: float,
              scene: Scene) -> tuple[Route | None, str]:
        """The line ``origin -> end`` travelled at ``velocity`` [m/s] for the formation at ``q``
        (object centre ``p``) at time ``t`` with ``left`` [s] to go, or None and why not."""
        if left <= 0.0:
            return None, "no time left"
        speed = float(np.hypot(*velocity))
        line = Route("line", "line", np.vstack([origin, end]), (), open_end=open_end,
                     direction=velocity / speed)
        off = float(line.distance(p))
        if off > self.settings.line_tolerance:
            return None, f"the object centre is {off:.2f} m off the commanded line"
        along = float(line.project(p))
        sweep = left if open_end else min(left, max(line.length - along, 0.0) / speed)
        report = self.report(q, velocity, t, sweep)
        if not report.feasible:
            return None, report.reason
        line.reconfiguration = report
        line.headings = (heading, heading)
        line.c_obstacles = scene.parts
        line.cost = max(line.length - along, 0.0) + off
        line.min_gap = scene.gap(line.points)
        return line, ""

    def report(self, q: FloatArray, v: FloatArray, t: float, sweep: float) -> FeasibilityReport:
        """The feasibility report from (q, t) for travel at ``v`` [m/s] over ``sweep`` [s]
        (cached, see the class docstring)."""
        cached = self._cache
        if cached is not None:
            report, t_test, key = cached
            moved = float(np.abs(posture_key(self.team, q) - key).max()) \
                > self.settings.posture_tolerance
            if moved:
                return report
            if not (self._moving and t - t_test >= self.settings.feasibility_period):
                if not report.robots:
                    return report
                tc = self.world.time_to_contact(q, v, t0=t, horizon=max(sweep, 0.0))
                ok = bool(report.T_bar <= tc)
                rel = "<=" if ok else ">"
                return dataclasses.replace(
                    report, Tc=tc, feasible=ok,
                    reason=f"T1bar + T2bar = {report.T_bar:.3f} s {rel} Tc = {tc:.3f} s "
                    f"(Tc at t = {t:.2f} s)")
        report = feasibility_test(self.team, q, self.world, v, self.params,
                                  duration=max(sweep, 1e-6), t0=t)
        self._cache = (report, t, posture_key(self.team, q))
        return report
