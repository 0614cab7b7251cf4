"""The "offset" candidate: the path of the thesis's whole-formation lateral offset, as a route.

For a velocity command the analytic offset strategy (:func:`npd_mpc.strategies.offset.plan_offset`)
finds the smallest lateral shift y_d of the commanded line that the formation, driven by the
offset law u = v d - k (y_c - y_d) n, passes with the margin — checked on the closed-loop rollout
with the simulator's own plant and exact clearances, moving obstacles where they will be. Its
object-centre path p_c(t) = p_c(0) + v t d + y_d (1 - exp(-k t)) n is then a route that is known
to be passable at the commanded along-track speed: the local MPC can follow it, or a shorter
route of the visibility graph, whichever its own solves and scores prefer. Computed once, on the
first plan (it is a plan from the start); none for a goal or waypoints, or when the straight line
needs no offset (the line / direct candidates cover it).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..errors import InfeasibleError
from ..geometry import World
from ..team import Team
from .route import Route

FloatArray = NDArray[np.float64]

__all__ = ["OffsetCandidate"]

#: Spacing of the route's samples in time [s] (the exponential is sampled, then straight).
SAMPLE = 0.1  # [s]
#: After this many time constants 1/k the lateral transition counts as finished (e^-6 = 0.25 %).
SETTLED = 6.0


class OffsetCandidate:
    """Plans the lateral offset once and keeps the route (module docstring)."""

    def __init__(self, team: Team, world: World, velocity: FloatArray, duration: float,
                 margin: float, k: float = 1.0) -> None:
        self.team, self.world = team, world
        self.velocity = np.asarray(velocity, dtype=float)
        self.duration, self.margin, self.k = float(duration), float(margin), float(k)
        self._done = False
        self._route: Route | None = None
        self.note = ""

    def route(self, q: FloatArray, t: float) -> Route | None:
        """The offset route from the run's start (planned on the first call, from ``q`` at
        ``t``), or None (see :attr:`note`)."""
        if not self._done:
            self._done = True
            self._route = self._plan(q, t)
        return self._route

    def _plan(self, q: FloatArray, t: float) -> Route | None:
        from ..strategies.offset import plan_offset

        try:
            off = plan_offset(self.team, q, self.world, self.velocity, self.duration,
                              margin=self.margin, k=self.k, t0=t)
        except InfeasibleError as e:
            self.note = str(e)
            return None
        if abs(off) < 1e-9:
            self.note = "the commanded line needs no offset"
            return None
        speed = float(np.hypot(*self.velocity))
        d = self.velocity / speed
        n = np.array([-d[1], d[0]])
        p0 = np.asarray(self.team.num.ee_positions(q), dtype=float).T.mean(axis=0)
        t_set = min(SETTLED / self.k, self.duration)
        ts = np.arange(0.0, t_set + 1e-9, SAMPLE)
        ts = np.append(ts, self.duration) if self.duration > ts[-1] + 1e-9 else ts
        lat = off * (1.0 - np.exp(-self.k * ts))
        pts = p0[None, :] + speed * ts[:, None] * d[None, :] + lat[:, None] * n[None, :]
        side = "left" if off > 0 else "right"
        label = f"offset {abs(off):.2f} m {side}"
        return Route(label, "detour", pts, (), open_end=True, min_gap=math.nan)

    def describe(self) -> dict[str, Any]:
        """What was planned (for logs)."""
        return {"route": None if self._route is None else self._route.label, "note": self.note}
