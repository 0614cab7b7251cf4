"""The reconfiguration controller's parameters: its defaults are the scenario schema's and the
simulator's, every parameter reaches the planner at reset, and ``info`` counts the robots still
moving (mutants that survived in ``ReconfigurationController``)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

import npd_mpc.strategies.reconfiguration as rc
from npd_mpc.scenario import ReconfigurationSettings, load_scenario
from npd_mpc.simulate import simulate


def _parts():
    sc = load_scenario("thesis-reconfiguration")
    return sc, sc.build_team(), sc.build_world()


def test_defaults_are_the_schemas_and_the_simulators() -> None:
    sc, team, world = _parts()
    c = rc.ReconfigurationController(team, world, [1, 0], 14.0)
    d = ReconfigurationSettings()
    assert (c.gamma, c.eps1, c.mu, c.margin) == (d.gamma, d.eps1, d.mu, d.margin)
    assert (c.dt, c.control_period) == (sc.dt, sc.control_period) == (0.01, 0.05)
    assert c.velocity.dtype == float and c.plan is None


def test_reset_plans_with_every_parameter(monkeypatch: pytest.MonkeyPatch) -> None:
    sc, team, world = _parts()
    calls: list[dict[str, Any]] = []
    real = rc.plan_reconfiguration

    def spy(*a: Any, **k: Any) -> Any:
        calls.append(k)
        return real(*a, **k)

    monkeypatch.setattr(rc, "plan_reconfiguration", spy)
    c = rc.ReconfigurationController(team, world, sc.command_velocity(), sc.duration, gamma=3.0,
                                     eps1=2e-3, mu=0.25, margin=0.04, dt=0.02,
                                     control_period=0.04)
    c.reset(0.3, sc.q0_array())
    assert calls == [{"margin": 0.04, "mu": 0.25, "t0": 0.3, "gamma": 3.0, "eps1": 2e-3,
                      "dt": 0.02, "control_period": 0.04}]


def test_info_counts_the_robots_still_moving() -> None:
    sc, team, world = _parts()
    c = rc.ReconfigurationController(team, world, sc.command_velocity(), sc.duration)
    c.reset(0.0, sc.q0_array())
    assert c.plan is not None and c.plan.moving == [0]
    assert c.info() == {"reconfiguring": 1}
    res = simulate(team, sc.q0_array(), c, sc.duration, dt=sc.dt,
                   control_period=sc.control_period, world=world)
    assert res.completed and c.info() == {"reconfiguring": 0}
    switch = c.summary()["switch_times"]
    assert switch[1] is None and switch[2] is None and 0.0 < switch[0] < sc.duration
    assert np.all(np.isfinite(res.q))
