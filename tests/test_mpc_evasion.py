"""The evasive safe stop (npd_mpc.mpc.evasion): with no usable plan, a team standing still in a
moving obstacle's way moves its object out of the way (grasp kept) instead of waiting to be hit.

Every QP is made to fail (the backend's subproblem is replaced), so the controller is in its safe
stop from the first step; the obstacle (a tall cylinder, 0.5 m/s) comes down onto the object.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from npd_mpc.mpc import osqp_
from npd_mpc.mpc.backend import Subsolution
from npd_mpc.mpc.evasion import DIRECTIONS, _order
from npd_mpc.run import run_scenario
from npd_mpc.scenario import Scenario, load_scenario


def _scenario(**strategy: Any) -> Scenario:
    data = load_scenario("bench-standard").model_dump(mode="json", exclude_none=True)
    data["name"] = "evade"
    data["duration"] = 4.0
    # the object is the disc of radius 0.45 m round (0, 0); the team spans x in [-2.35, 0.45]
    data["obstacles"] = [{"shape": "cylinder", "center": [0.2, 1.8], "radius": 0.3,
                          "height": 1.0, "velocity": [0.0, -0.5]}]
    data["strategy"].update(guided=False, margin=0.05, **strategy)
    return Scenario.model_validate(data)


@pytest.fixture
def failing_solves(monkeypatch: pytest.MonkeyPatch) -> None:
    def fail(self: Any, *args: Any) -> Subsolution:
        return Subsolution("failed", None, 0, math.inf, "forced")

    def fail_phases(self: Any, *args: Any) -> Any:
        return fail(self)
        yield  # a generator, as the phased solve is

    monkeypatch.setattr(osqp_.OsqpBackend, "_subproblem", fail)
    monkeypatch.setattr(osqp_.OsqpBackend, "_subproblem_phases", fail_phases)


def test_a_standing_team_is_hit_and_an_evading_one_is_not(failing_solves: None) -> None:
    still = run_scenario(_scenario(evade_speed=0.0), "mpc-osqp", figures=False)
    assert still.metrics["collided"] is True and still.metrics["evasive_steps"] == 0
    assert np.abs(np.diff(still.result.object_path(), axis=0)).max() < 1e-9  # it stood still

    out = run_scenario(_scenario(), "mpc-osqp", figures=False)
    m = out.metrics
    # the margin kept to within the 0.1 s between decisions (0.07 m measured) [m]
    assert m["collided"] is False and m["min_clearance"] > 0.05 - 5e-3
    assert m["evasive_steps"] > 0 and m["failure_count"] > 0  # every step still failed
    assert m["max_grasp_error"] < 1e-6  # the locked mode keeps the grasp [m]
    path = out.result.object_path()
    # away from the obstacle's line (x = 0.2 m, 0.3 m radius), back the way the team came
    assert path[-1, 0] < path[0, 0] - 0.5
    # straight back (the preferred direction keeps the margin: taken, though a diagonal one
    # would keep more)
    assert abs(path[-1, 1] - path[0, 1]) < 0.01
    # and it stops once standing keeps the margin (13 steps, 0.65 m measured), not running on
    assert m["evasive_steps"] <= 20 and path[-1, 0] > path[0, 0] - 1.0
    speeds = np.hypot(*np.diff(path, axis=0).T) / np.diff(out.result.t[: len(path)])
    assert speeds.max() <= 0.5 + 1e-3  # at most evade_speed [m/s]


def test_without_moving_obstacles_the_safe_stop_stands_still(failing_solves: None) -> None:
    sc = _scenario()
    data = sc.model_dump(mode="json", exclude_none=True)
    data["obstacles"][0]["velocity"] = [0.0, 0.0]
    data["obstacles"][0]["center"] = [0.2, 0.9]  # 0.15 m from the object: standing is safe
    out = run_scenario(Scenario.model_validate(data), "mpc-osqp", figures=False)
    assert out.metrics["evasive_steps"] == 0 and out.metrics["collided"] is False
    assert np.abs(np.diff(out.result.object_path(), axis=0)).max() < 1e-9


def test_directions_are_tried_nearest_the_preferred_first() -> None:
    order = _order(np.array([-1.0, 0.0]))
    assert np.allclose(DIRECTIONS[order[0]], [-1.0, 0.0])
    assert {tuple(np.round(DIRECTIONS[i], 6)) for i in order[1:3]} == {
        (round(-math.cos(math.pi / 8), 6), round(math.sin(math.pi / 8), 6)),
        (round(-math.cos(math.pi / 8), 6), round(-math.sin(math.pi / 8), 6))}
    assert np.allclose(DIRECTIONS[order[-1]], [1.0, 0.0])
    assert list(_order(None)) == list(range(len(DIRECTIONS)))


def test_a_direction_that_would_fold_an_arm_is_not_taken(monkeypatch: pytest.MonkeyPatch) -> None:
    """The arm check: the same state, once as it is (a direction is found) and once with every
    predicted state but the current one reporting arms folded below mu (none is taken)."""
    from npd_mpc.mpc.controller import MpcController
    from npd_mpc.mpc.evasion import evasive_input

    sc = _scenario()
    team = sc.build_team()
    world = sc.build_world(team)
    q0 = sc.q0_array()
    ctrl = MpcController(team, sc.strategy, world, sc.command_velocity(), solver="osqp")
    ctrl.reset(0.0, q0)
    pr = ctrl.problem
    assert pr is not None and ctrl.model is not None and ctrl._x_sign is not None
    z0 = ctrl.model.z_from_q(q0)
    args = (world, pr, q0, z0, 0.0, ctrl._x_sign, sc.command_velocity())
    v = evasive_input(*args)
    assert v is not None and np.hypot(*v) == pytest.approx(0.5, abs=1e-12)
    x_now = pr.arm_x(z0)
    real = pr.arm_x
    monkeypatch.setattr(pr, "arm_x", lambda z: real(z) if np.array_equal(z, z0)
                        else 0.5 * pr.settings.mu * np.sign(x_now))
    assert evasive_input(*args) is None
    monkeypatch.setattr(pr, "arm_x", real)
    # no direction better than standing (every translation as close as standing): stand still
    monkeypatch.setattr(world, "swept_clearances", lambda *a, **k: np.array([[0.01]]))
    assert evasive_input(*args) is None
    # standing keeps the margin (0.1 m > 0.05) though moving would gain more: stand still

    def farther_when_moving(q: Any, disp: Any, *a: Any, **k: Any) -> np.ndarray:
        return np.array([[0.1 if not np.any(disp) else 0.5]])

    monkeypatch.setattr(world, "swept_clearances", farther_when_moving)
    assert evasive_input(*args) is None
