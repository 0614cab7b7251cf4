"""``auto``: run the feasibility test (DESIGN.md §5); reconfigure internally when it says
feasible, else go round as a whole (``fallback``: lateral offset or potential field)."""

from __future__ import annotations

from typing import Any

from ..feasibility import FeasibilityReport, feasibility_test
from ..geometry import World
from ..simulate import Controller
from ..team import FloatArray, Team
from .offset import OffsetController
from .potential import PotentialController
from .reconfiguration import ReconfigurationController


class AutoController(Controller):
    """Decides at :meth:`reset` and then delegates every step to the chosen controller.

    ``settings`` is an :class:`~npd_mpc.scenario.AutoSettings`.
    """

    name = "auto"

    def __init__(self, team: Team, world: World, velocity: Any, duration: float,
                 settings: Any, *, dt: float = 0.01, control_period: float = 0.05) -> None:
        self.team, self.world, self.velocity, self.duration = team, world, velocity, duration
        self.s = settings
        self.dt, self.control_period = dt, control_period  # the run's (the plan is checked on it)
        self.choice = ""
        self.report: FeasibilityReport | None = None
        self.inner: Controller | None = None

    def reset(self, t0: float, q0: FloatArray) -> None:
        """Test feasibility from ``q0`` and build the chosen controller."""
        s = self.s
        params = {k: getattr(s, k) for k in ("gamma", "eps1", "eps2", "mu", "margin")}
        # the test plans the reconfiguration itself (and reports why when none is admissible)
        self.report = feasibility_test(self.team, q0, self.world, self.velocity, params,
                                       duration=self.duration, t0=t0, dt=self.dt,
                                       control_period=self.control_period)
        plan = self.report.plan
        if plan is not None and self.report.feasible:
            self.choice = "reconfiguration"
            self.inner = ReconfigurationController(
                self.team, self.world, self.velocity, self.duration, gamma=s.gamma, eps1=s.eps1,
                mu=s.mu, margin=s.margin, plan=plan, dt=self.dt,
                control_period=self.control_period)
        elif s.fallback == "offset":
            self.choice = "offset"
            self.inner = OffsetController(self.team, self.world, self.velocity, self.duration,
                                          margin=s.margin, k=s.k, dt=self.dt,
                                          control_period=self.control_period)
        else:
            self.choice = "potential"
            self.inner = PotentialController(self.team, self.world, self.velocity,
                                             margin=s.margin, influence=s.influence, gain=s.gain)
        self.inner.reset(t0, q0)

    def __call__(self, t: float, q: FloatArray) -> FloatArray:
        assert self.inner is not None, "reset() chooses the controller before the first call"
        return self.inner(t, q)

    def info(self) -> dict[str, Any]:
        return self.inner.info() if self.inner is not None else {}

    def summary(self) -> dict[str, Any]:
        """The choice, the feasibility report and the chosen controller's summary."""
        out: dict[str, Any] = {"auto_choice": self.choice}
        if self.report is not None:
            out["feasibility"] = self.report.to_dict()
        inner = getattr(self.inner, "summary", None)
        if callable(inner):
            out.update(inner())
        return out
