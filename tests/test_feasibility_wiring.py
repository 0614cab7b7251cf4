"""The feasibility test's closed-loop step is wired to the scenario (issue 13, item 4: the
mutants that survived in ``feasibility_test``'s closed-loop branch).

The closed-loop check itself is tested in ``test_closed_loop_plans.py`` on real runs; here spies
stand in for the planner and the check so that each parameter the scenario sets is seen to reach
them (a mutation that drops one — the default would be used instead — fails), and each of the
check's three answers (the plan holds, another plan holds, none holds) is seen in the report."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest

import npd_mpc.feasibility as feas
from npd_mpc.errors import InfeasibleError
from npd_mpc.scenario import Scenario, load_scenario

#: every value differs from its default (ReconfigurationSettings, the simulator's dt / period)
SETTINGS = {"gamma": 3.0, "eps1": 2e-3, "eps2": 2e-2, "mu": 0.25, "margin": 0.04}
DT, PERIOD, T0 = 0.02, 0.04, 0.3


def _scenario() -> Scenario:
    data = load_scenario("thesis-reconfiguration").model_dump(mode="json")
    data["strategy"].update(SETTINGS)
    data["dt"], data["control_period"] = DT, PERIOD
    return Scenario.model_validate(data)


def _spy(monkeypatch: pytest.MonkeyPatch, name: str, answer: Any = None) -> list[dict[str, Any]]:
    """Record the keyword arguments of ``feasibility.<name>``; ``answer(real, *a, **kw)`` gives
    the result (default: the real function's)."""
    real = getattr(feas, name)
    calls: list[dict[str, Any]] = []

    def spy(*args: Any, **kwargs: Any) -> Any:
        calls.append(kwargs)
        return (answer or (lambda f, *a, **k: f(*a, **k)))(real, *args, **kwargs)

    monkeypatch.setattr(feas, name, spy)
    return calls


def test_the_scenarios_parameters_reach_the_planner_and_the_closed_loop_check(
        monkeypatch: pytest.MonkeyPatch) -> None:
    planned = _spy(monkeypatch, "plan_reconfiguration")
    checked = _spy(monkeypatch, "hold_in_closed_loop")
    rep = feas.feasibility_test(_scenario(), t0=T0)
    assert rep.feasible, rep.reason
    assert len(planned) == 1 and len(checked) == 1
    assert planned[0] == {"margin": 0.04, "mu": 0.25, "t0": T0, "closed_loop": False}
    assert checked[0] == {"margin": 0.04, "mu": 0.25, "t0": T0, "gamma": 3.0, "eps1": 2e-3,
                          "dt": DT, "control_period": PERIOD}
    # explicit dt / control_period win over the scenario's
    checked.clear()
    feas.feasibility_test(_scenario(), t0=T0, dt=0.005, control_period=0.05)
    assert (checked[0]["dt"], checked[0]["control_period"]) == (0.005, 0.05)


def test_without_a_scenario_the_simulators_defaults_are_used(
        monkeypatch: pytest.MonkeyPatch) -> None:
    sc = _scenario()
    checked = _spy(monkeypatch, "hold_in_closed_loop")
    rep = feas.feasibility_test(sc.build_team(), sc.q0_array(), sc.build_world(),
                                sc.command_velocity(), SETTINGS, duration=sc.duration)
    assert rep.feasible, rep.reason
    assert (checked[0]["dt"], checked[0]["control_period"]) == (0.01, 0.05)
    assert checked[0]["gamma"] == 3.0 and checked[0]["eps1"] == 2e-3


def test_a_plan_the_closed_loop_refuses_makes_the_verdict_infeasible(
        monkeypatch: pytest.MonkeyPatch) -> None:
    admitted = feas.feasibility_test(_scenario())
    assert admitted.feasible and admitted.robots

    def refuse(real: Any, *a: Any, **k: Any) -> Any:
        raise InfeasibleError("the closed loop comes to 0.01 m")

    _spy(monkeypatch, "hold_in_closed_loop", refuse)
    rigid: list[Any] = []
    _spy(monkeypatch, "plan_reconfiguration",
         lambda real, *a, **k: rigid.append(real(*a, **k)) or rigid[-1])
    rep = feas.feasibility_test(_scenario())
    assert rep.feasible is False
    assert rep.reason == "the closed loop comes to 0.01 m"
    assert rep.Tc == admitted.Tc and np.isfinite(rep.Tc)
    # the bounds of the rigid sweep's plan, which held before the closed-loop check refused it
    assert [r.index for r in rep.robots] == admitted.plan.moving == rigid[0].moving
    assert [r.Y_d for r in rep.robots] == [rigid[0].Y_d[i] for i in rigid[0].moving]
    assert sum(r.T1_bar + r.T2_bar for r in rep.robots) > 0
    assert rep.plan is None  # no plan is admissible


def test_the_verdict_is_about_the_plan_that_held_in_closed_loop(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """When the check hands back another plan (a raised sweep margin), the bounds and the plan of
    the report are that plan's."""
    admitted = feas.feasibility_test(_scenario())
    (moving,) = admitted.plan.moving
    held_y = admitted.plan.Y_d.copy()
    held_y[moving] -= 0.1 * np.sign(held_y[moving])  # a smaller move: shorter T1bar

    def other(real: Any, team: Any, q0: Any, world: Any, v: Any, T: float, plan: Any,
              **k: Any) -> Any:
        return dataclasses.replace(plan, Y_d=held_y, closed_loop_clearance=0.06)

    _spy(monkeypatch, "hold_in_closed_loop", other)
    rep = feas.feasibility_test(_scenario())
    assert rep.plan is not None and rep.plan.closed_loop_clearance == 0.06
    assert [r.Y_d for r in rep.robots] == [held_y[moving]]
    assert rep.robots[0].T1_bar != admitted.robots[0].T1_bar
    assert rep.feasible == (rep.T_bar <= rep.Tc)
    assert f"(robot {moving + 1})" in rep.reason


def test_a_given_plan_whose_bounds_cannot_be_computed_is_infeasible_with_the_reason() -> None:
    """thesis-swing (robot 1's arm behind its platform, X_1 = -0.745 m) with a given plan that
    moves robots 2 and 1: robot 2's bounds are computed, robot 1's arc would cross X = 0; the
    report is infeasible, keeps robot 2's bounds, says why and keeps the plan it is about."""
    rec = feas.feasibility_test(load_scenario("thesis-reconfiguration")).plan
    plan = dataclasses.replace(rec, moving=[1, 0], Y_d=np.array([0.3, -0.4, np.nan]))
    rep = feas.feasibility_test(load_scenario("thesis-swing"), plan=plan)
    assert rep.feasible is False
    assert rep.Tc == float("inf")  # no obstacle
    assert [r.index for r in rep.robots] == [1] and rep.robots[0].Y_d == -0.4
    assert rep.reason == "robot 1: X_0 = -0.745 m, X_d = 1.554 m; the arc must stay in X > 0"
    assert rep.plan is plan
