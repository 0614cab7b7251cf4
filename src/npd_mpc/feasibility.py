"""Analytic feasibility test of internal reconfiguration (thesis 4.1.3, DESIGN.md §5).

For every robot the reconfiguration planner moves, with alpha_0, (X_0, Y_0) its arm at T0, commanded
speed s [m/s] and heading theta:

    mu'     = min(X_0, X_i^d)                      smallest X on the arc travelled      [m]
    T1bar   = ln(|Y_0 - Y_i^d| / eps1) / (gamma mu')       (0 if already within eps1)   [s]
    alpha_1 : Y(alpha_1) = Y_i^d + eps1 sign(Y_0 - Y_i^d) on the X > 0 branch
    phibar1 = |phi_0 - theta| + |alpha_0 - alpha_1|   upper bound of |phi_i - theta| at T0+T1 [rad]
    X_2     = X(alpha_1)                           (constant in stage 2)               [m]
    eta     = sin(phibar1) / (phibar1 X_2)         (|sin(phi)/X_2| >= eta |phi| there) [1/m]
    T2bar   = ln(phibar1 / eps2) / (eta s)         (0 if phibar1 <= eps2)               [s]

and the strategy is feasible iff max_i (T1bar_i + T2bar_i) <= Tc, the time of first contact of the
formation carried rigidly along the commanded velocity, and a plan exists: one the planner
admits only if it keeps the margin in the closed-loop run (:func:`plan_reconfiguration`), from a
posture that is not singular (|X_i| >= x_tol for every robot at T0). (The thesis has s = 1, theta = 0 and
phi_0 = 0; the term |phi_0 - theta| keeps the bound valid for a platform not yet aligned, since
the (4.2) term only ever shrinks |phi - theta|.) The test is sufficient, not necessary.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike

from .errors import InfeasibleError
from .strategies.base import ArmCircle, TravelFrame, arm_points, wrap
from .strategies.reconfiguration import (
    ReconfigurationPlan,
    hold_in_closed_loop,
    plan_reconfiguration,
)
from .team import DOF_PER_ROBOT, FloatArray, Team

if TYPE_CHECKING:  # pragma: no cover
    from .geometry import World
    from .scenario import Scenario


@dataclass(frozen=True)
class RobotBound:
    """Bounds of one reconfiguring robot (``index`` 0-based; :meth:`to_dict` and every printed
    table number robots from 1, as the thesis)."""

    index: int
    Y_0: float  # [m]
    Y_d: float  # [m]
    X_d: float  # [m]
    mu: float  # [m] min(X_0, X_d)
    T1_bar: float  # [s]
    T2_bar: float  # [s]
    phi_bar1: float  # [rad]
    eta: float  # [1/m]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (the documented keys first; ``robot`` numbered from 1)."""
        return {"robot": self.index + 1, "Y_d": self.Y_d, "T1_bar": self.T1_bar,
                "T2_bar": self.T2_bar, "phi_bar1": self.phi_bar1, "Y_0": self.Y_0,
                "X_d": self.X_d, "mu": self.mu, "eta": self.eta}


@dataclass
class FeasibilityReport:
    """Verdict of the test: ``feasible``, collision time ``Tc`` [s] (inf: no contact), per robot
    bounds, and ``reason`` (why, in one line)."""

    feasible: bool
    Tc: float
    robots: list[RobotBound] = field(default_factory=list)
    reason: str = ""
    #: the reconfiguration the verdict is about (None when none is admissible; checked in closed
    #: loop when the verdict is feasible, the rigid sweep's plan otherwise); not serialised
    plan: ReconfigurationPlan | None = field(default=None, repr=False, compare=False)

    @property
    def T_bar(self) -> float:
        """Largest T1bar + T2bar over the moving robots [s] (0 if none moves)."""
        return max((r.T1_bar + r.T2_bar for r in self.robots), default=0.0)

    def to_dict(self) -> dict[str, Any]:
        """``{"feasible", "Tc", "robots": [{"robot", "Y_d", "T1_bar", "T2_bar", "phi_bar1"}]}``
        (``Tc`` null when there is no contact; ``robot`` numbered from 1), plus ``reason``."""
        return {
            "feasible": self.feasible,
            "Tc": self.Tc if math.isfinite(self.Tc) else None,
            "robots": [r.to_dict() for r in self.robots],
            "reason": self.reason,
        }


def reconfiguration_bounds(
    l1: float, l2: float, alpha0: float, beta: float, Y_d: float, *,
    gamma: float, eps1: float, eps2: float, speed: float = 1.0, phi_err0: float = 0.0,
    index: int = 0,
) -> RobotBound:
    """T1bar, T2bar and phibar1 of one robot (module docstring). Angles in rad, lengths in m."""
    circle = ArmCircle(l1, l2, beta)
    X0, Y0 = circle.xy(alpha0)
    a_d = circle.alpha_of_y(Y_d)
    a_d += 2 * math.pi * round((alpha0 - a_d) / (2 * math.pi))
    X_d = circle.xy(a_d)[0]
    mu = min(X0, X_d)
    err = abs(Y0 - Y_d)
    if err <= eps1:
        t1, alpha1 = 0.0, alpha0
    else:
        if mu <= 0.0:
            raise InfeasibleError(
                f"robot {index + 1}: X_0 = {X0:.3f} m, X_d = {X_d:.3f} m; the arc must stay in "
                "X > 0"
            )
        t1 = math.log(err / eps1) / (gamma * mu)
        alpha1 = circle.alpha_of_y(Y_d + eps1 * math.copysign(1.0, Y0 - Y_d))
        alpha1 += 2 * math.pi * round((alpha0 - alpha1) / (2 * math.pi))
    phib = abs(phi_err0) + abs(alpha0 - alpha1)
    X2 = circle.xy(alpha1)[0]
    if phib <= eps2:
        eta, t2 = (1.0 / X2 if X2 > 0 else math.inf), 0.0
    elif phib >= math.pi or X2 <= 0.0:
        eta, t2 = 0.0, math.inf
    else:
        eta = math.sin(phib) / (phib * X2)
        t2 = math.log(phib / eps2) / (eta * speed)
    return RobotBound(index, float(Y0), float(Y_d), float(X_d), float(mu), float(t1), float(t2),
                      float(phib), float(eta))


def feasibility_test(
    scenario_or_team: Scenario | Team,
    q0: ArrayLike | None = None,
    world: World | None = None,
    velocity: ArrayLike | None = None,
    params: dict[str, Any] | None = None,
    *,
    duration: float | None = None,
    plan: ReconfigurationPlan | None = None,
    t0: float = 0.0,
    dt: float | None = None,
    control_period: float | None = None,
    x_tol: float = 1e-3,
) -> FeasibilityReport:
    """Run the test on a scenario, or on ``(team, q0, world, velocity, params)``.

    ``params`` holds ``gamma``, ``eps1``, ``eps2``, ``mu``, ``margin`` (defaults of
    :class:`~npd_mpc.scenario.ReconfigurationSettings` for missing keys); ``duration`` [s] is how
    far ahead obstacles matter (default: the scenario's, else 60 s); ``t0`` [s] the start time
    (moving obstacles are taken there). Without ``plan`` the reconfiguration is planned here
    (:attr:`FeasibilityReport.plan`) and checked on the closed-loop run with the simulator's
    ``dt`` and ``control_period`` [s] (default: the scenario's, else 0.01 / 0.05 s); a plan that
    does not keep the margin there is inadmissible (infeasible, with the reason). A posture with
    some |X_i| < ``x_tol`` [m] at t0 (the simulator's singularity stop) is infeasible.
    """
    from .scenario import ReconfigurationSettings, Scenario

    if isinstance(scenario_or_team, Scenario):
        sc = scenario_or_team
        team = sc.build_team()
        q0 = sc.q0_array()
        world = sc.build_world(team)
        velocity = sc.command_velocity()
        strat = sc.strategy
        given = {k: getattr(strat, k) for k in ("gamma", "eps1", "eps2", "mu", "margin")
                 if hasattr(strat, k)}
        params = {**given, **(params or {})}
        duration = sc.duration if duration is None else duration
        dt = sc.dt if dt is None else dt
        control_period = sc.control_period if control_period is None else control_period
    else:
        team = scenario_or_team
        if q0 is None or world is None or velocity is None:
            raise TypeError("feasibility_test(team, q0, world, velocity, params) needs all four")
    p = ReconfigurationSettings(**{k: v for k, v in (params or {}).items()
                                   if k in ReconfigurationSettings.model_fields and k != "kind"})
    duration = 60.0 if duration is None else float(duration)
    qq = team.check_q(q0)
    frame = TravelFrame.of(velocity)  # type: ignore[arg-type]
    tc = world.time_to_contact(qq, frame.speed * frame.d, t0=t0, horizon=duration)
    X0 = arm_points(team, qq)[:, 0]
    singular = np.flatnonzero(np.abs(X0) < x_tol)
    if singular.size:
        i = int(singular[0])
        return FeasibilityReport(False, tc, [], (
            f"robot {i + 1} has X_{i + 1} = {X0[i]:.2e} m at t = {t0:g} s, within {x_tol:g} m of "
            "the singularity X = 0 of the xi_x/xi_y modes: the formation cannot be driven from "
            "this posture; move the arm first (e.g. with the xi_r / xi_t modes)"))
    planned = plan is None
    if plan is None:
        try:
            plan = plan_reconfiguration(team, qq, world, frame.speed * frame.d, duration,
                                        margin=p.margin, mu=p.mu, t0=t0, closed_loop=False)
        except InfeasibleError as e:
            return FeasibilityReport(False, tc, [], str(e))
    report = _verdict(team, qq, frame, p, plan, tc)
    if planned and report.feasible:  # the bounds hold: does the plan hold in closed loop?
        try:
            held = hold_in_closed_loop(
                team, qq, world, frame.speed * frame.d, duration, plan, margin=p.margin,
                mu=p.mu, t0=t0, gamma=p.gamma, eps1=p.eps1, dt=0.01 if dt is None else dt,
                control_period=0.05 if control_period is None else control_period)
        except InfeasibleError as e:
            return FeasibilityReport(False, tc, report.robots, str(e))
        if held is not plan:
            report = _verdict(team, qq, frame, p, held, tc)
    return report


def _verdict(team: Team, qq: FloatArray, frame: TravelFrame, p: Any, plan: ReconfigurationPlan,
             tc: float) -> FeasibilityReport:
    """The bounds of ``plan``'s moving robots against ``tc`` [s]."""
    robots: list[RobotBound] = []
    try:
        for i in plan.moving:
            j = DOF_PER_ROBOT * i
            robots.append(reconfiguration_bounds(
                float(team.l1[i]), float(team.l2[i]), float(qq[j + 3]), float(qq[j + 4]),
                float(plan.Y_d[i]), gamma=p.gamma, eps1=p.eps1, eps2=p.eps2, speed=frame.speed,
                phi_err0=float(wrap(qq[j + 2] - frame.theta)), index=i,
            ))
    except InfeasibleError as e:
        return FeasibilityReport(False, tc, robots, str(e), plan=plan)
    report = FeasibilityReport(True, tc, robots, plan=plan)
    if not robots:
        report.reason = "no robot needs to move: the straight path clears every obstacle"
    else:
        worst = max(robots, key=lambda r: r.T1_bar + r.T2_bar)
        report.feasible = bool(report.T_bar <= tc)
        rel = "<=" if report.feasible else ">"
        report.reason = (f"T1bar + T2bar = {report.T_bar:.3f} s (robot {worst.index + 1}) {rel} "
                         f"Tc = {tc:.3f} s")
    return report


def format_report(report: FeasibilityReport) -> str:
    """A plain-text table of the report (robots numbered from 1)."""
    lines = [f"feasible: {'yes' if report.feasible else 'no'}   Tc = "
             f"{report.Tc:.3f} s" if math.isfinite(report.Tc) else
             f"feasible: {'yes' if report.feasible else 'no'}   Tc = inf (no contact)"]
    if report.robots:
        lines.append(f"{'robot':>5} {'Y_0 [m]':>9} {'Y_d [m]':>9} {'T1bar [s]':>10} "
                     f"{'T2bar [s]':>10} {'phibar1 [rad]':>14}")
        for r in report.robots:
            lines.append(f"{r.index + 1:>5} {r.Y_0:>9.4f} {r.Y_d:>9.4f} {r.T1_bar:>10.3f} "
                         f"{r.T2_bar:>10.3f} {r.phi_bar1:>14.4f}")
    lines.append(report.reason)
    return "\n".join(lines)


__all__ = ["FeasibilityReport", "RobotBound", "feasibility_test", "format_report",
           "reconfiguration_bounds"]
