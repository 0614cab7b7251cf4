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
    from npd_mpc.mpc.evasion import evasive_input

    world, pr, q0, z0, sign, cmd = _state()
    args = (world, pr, q0, z0, 0.0, sign, cmd)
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


def _state(sc: Scenario | None = None) -> tuple[Any, ...]:
    """(world, problem, q0, z0, x_sign, command) of ``sc`` (default :func:`_scenario`) at t = 0."""
    from npd_mpc.mpc.controller import MpcController

    sc = sc if sc is not None else _scenario()
    team = sc.build_team()
    world = sc.build_world(team)
    q0 = sc.q0_array()
    ctrl = MpcController(team, sc.strategy, world, sc.command_velocity(), solver="osqp")
    ctrl.reset(0.0, q0)
    assert ctrl.problem is not None and ctrl.model is not None and ctrl._x_sign is not None
    return world, ctrl.problem, q0, ctrl.model.z_from_q(q0), ctrl._x_sign, sc.command_velocity()


def _with_obstacle(center: list[float], velocity: list[float]) -> Scenario:
    data = _scenario().model_dump(mode="json", exclude_none=True)
    data["obstacles"][0].update(center=center, velocity=velocity)
    return Scenario.model_validate(data)


def test_only_a_moving_obstacle_makes_the_team_evade() -> None:
    """An obstacle already inside the margin (0.03 m from the object, margin 0.05 m): static, the
    stop stands (nothing will come closer); moving, it evades; no world, no evasion."""
    from npd_mpc.mpc.evasion import evasive_input

    world, pr, q0, z0, sign, cmd = _state(_with_obstacle([0.2, 0.78], [0.0, 0.0]))
    assert world.min_clearance(q0) < pr.settings.margin
    assert evasive_input(world, pr, q0, z0, 0.0, sign, cmd) is None
    assert evasive_input(None, pr, q0, z0, 0.0, sign, cmd) is None
    world, pr, q0, z0, sign, cmd = _state(_with_obstacle([0.2, 0.78], [0.0, -0.5]))
    assert evasive_input(world, pr, q0, z0, 0.0, sign, cmd) is not None


def test_a_moving_obstacle_beyond_the_cutoff_leaves_the_team_standing() -> None:
    """5 m away at 0.5 m/s: within evade_horizon (3 s) it stays farther than the cut-off, no
    pair is measured and standing counts as clear."""
    from npd_mpc.mpc.evasion import evasive_input

    world, pr, q0, z0, sign, cmd = _state(_with_obstacle([0.2, 6.0], [0.0, -0.5]))
    assert evasive_input(world, pr, q0, z0, 0.0, sign, cmd) is None


def test_the_clearance_is_swept_from_now_and_here(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every query translates the team from its current position (displacement 0 at time 0) to
    evade_horizon * v at evade_horizon, from the current time, with a cut-off beyond the margin."""
    from npd_mpc.mpc.evasion import evasive_input

    world, pr, q0, z0, sign, cmd = _state()
    calls: list[tuple[Any, ...]] = []
    real = world.swept_clearances

    def spy(q: Any, disp: Any, times: Any, t0: float = 0.0, cutoff: float = math.inf) -> Any:
        calls.append((np.array(disp), np.array(times), t0, cutoff))
        return real(q, disp, times, t0=t0, cutoff=cutoff)

    monkeypatch.setattr(world, "swept_clearances", spy)
    v = evasive_input(world, pr, q0, z0, 1.25, sign, cmd)
    assert v is not None and len(calls) >= 2
    horizon = pr.settings.evade_horizon
    for disp, times, t0, cutoff in calls:
        assert np.array_equal(disp[0], [0.0, 0.0]) and np.array_equal(times, [0.0, horizon])
        assert t0 == 1.25 and cutoff > pr.settings.margin
    assert np.allclose(calls[-1][0][1], horizon * v, atol=1e-12)  # the direction taken


def test_the_previous_evasive_direction_is_preferred_to_the_way_back() -> None:
    """Straight down (away from the obstacle coming down) keeps the margin as the way back (-x)
    does: with it as the previous evasive direction it is kept; without, the team backs off."""
    from npd_mpc.mpc.evasion import evasive_input

    world, pr, q0, z0, sign, cmd = _state()
    args = (world, pr, q0, z0, 0.0, sign, cmd)
    assert np.allclose(evasive_input(*args), [-0.5, 0.0], atol=1e-12)
    assert np.allclose(evasive_input(*args, last=np.array([0.0, -0.5])), [0.0, -0.5], atol=1e-12)


def test_a_refused_first_direction_does_not_end_the_search(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every translation keeps the margin (0.2 m; standing 0.01 m). The first direction tried
    (the way back) is refused once for each reason in turn (no better than standing, a
    non-finite rollout, an arm folded below mu): the next one in order is taken each time."""
    from npd_mpc.mpc.evasion import evasive_input

    world, pr, q0, z0, sign, cmd = _state()
    order = _order(-np.asarray(cmd, dtype=float))
    first, second = 0.5 * DIRECTIONS[order[0]], 0.5 * DIRECTIONS[order[1]]
    args = (world, pr, q0, z0, 0.0, sign, cmd)

    def clear(q: Any, disp: Any, *a: Any, **k: Any) -> np.ndarray:
        d = np.asarray(disp)[1]
        worse = not np.any(d) or np.allclose(d, pr.settings.evade_horizon * first)
        return np.array([[0.01 if worse else 0.2]])

    monkeypatch.setattr(world, "swept_clearances", clear)
    assert np.allclose(evasive_input(*args), second, atol=1e-12)
    monkeypatch.setattr(world, "swept_clearances", lambda q, disp, *a, **k: np.array(
        [[0.2 if np.any(np.asarray(disp)[1]) else 0.01]]))
    assert np.allclose(evasive_input(*args), first, atol=1e-12)  # nothing refused: the first

    real_rollout, real_x = pr.rollout, pr.arm_x
    seen: list[bool] = []

    def rollout(z: Any, uu: Any) -> Any:
        seen.append(np.allclose(uu[0, :2], first))
        return real_rollout(z, uu)

    monkeypatch.setattr(pr, "rollout", lambda z, uu: real_rollout(z, uu) * (
        np.nan if np.allclose(uu[0, :2], first) else 1.0))
    assert np.allclose(evasive_input(*args), second, atol=1e-12)
    monkeypatch.setattr(pr, "rollout", rollout)
    x_now = real_x(z0)
    monkeypatch.setattr(pr, "arm_x", lambda z: real_x(z) if np.array_equal(z, z0) or not seen[-1]
                        else 0.5 * pr.settings.mu * np.sign(x_now))
    assert np.allclose(evasive_input(*args), second, atol=1e-12)


def test_an_arm_inside_the_band_may_not_fold_further_than_1_mm(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """An arm that starts inside the mu band (X = mu / 2) may end up to 1 mm lower in the rollout
    (0.5 mm: the evasion is taken), not more (2 mm: refused)."""
    from npd_mpc.mpc.evasion import evasive_input

    world, pr, q0, z0, sign, cmd = _state()
    x_now = np.sign(pr.arm_x(z0))
    half = 0.5 * pr.settings.mu
    for drop, taken in ((0.5e-3, True), (2e-3, False)):
        monkeypatch.setattr(pr, "arm_x", lambda z, d=drop: x_now * (
            half if np.array_equal(z, z0) else half - d))
        v = evasive_input(world, pr, q0, z0, 0.0, sign, cmd)
        assert (v is not None) is taken, drop


@pytest.mark.parametrize(("center", "velocity"), [([-3.6, 0.0], [1.0, 0.0]),
                                                  ([0.2, -1.8], [0.0, 1.0])])
def test_an_obstacle_coming_along_an_axis_is_evaded(center: list[float],
                                                    velocity: list[float]) -> None:
    """At 1 m/s along +x from behind the team, and at 1 m/s along +y from below: both moving,
    both evaded."""
    from npd_mpc.mpc.evasion import evasive_input

    world, pr, q0, z0, sign, cmd = _state(_with_obstacle(center, velocity))
    assert evasive_input(world, pr, q0, z0, 0.0, sign, cmd) is not None


def test_the_arm_check_starts_at_the_first_predicted_state(monkeypatch: pytest.MonkeyPatch) -> None:
    """The first direction's rollout folds an arm at its first predicted state only: refused,
    the next direction is taken."""
    from npd_mpc.mpc.evasion import evasive_input

    world, pr, q0, z0, sign, cmd = _state()
    order = _order(-np.asarray(cmd, dtype=float))
    first, second = 0.5 * DIRECTIONS[order[0]], 0.5 * DIRECTIONS[order[1]]
    monkeypatch.setattr(world, "swept_clearances", lambda q, disp, *a, **k: np.array(
        [[0.2 if np.any(np.asarray(disp)[1]) else 0.01]]))
    real_rollout, real_x = pr.rollout, pr.arm_x
    folded: list[np.ndarray] = []

    def rollout(z: Any, uu: Any) -> Any:
        zz = real_rollout(z, uu)
        if np.allclose(uu[0, :2], first):
            folded.append(zz[1].copy())
        return zz

    monkeypatch.setattr(pr, "rollout", rollout)
    monkeypatch.setattr(pr, "arm_x", lambda z: 0.5 * pr.settings.mu * np.sign(real_x(z0)) if any(
        np.array_equal(z, f) for f in folded) else real_x(z))
    assert np.allclose(evasive_input(world, pr, q0, z0, 0.0, sign, cmd), second, atol=1e-12)
    assert folded  # the first direction was tried


def test_the_controller_hands_each_evasion_its_previous_direction(
        failing_solves: None, monkeypatch: pytest.MonkeyPatch) -> None:
    """In the closed loop of the first test, every call of the evasive stop gets the direction
    the previous call returned (None after a standing step): what keeps it from dithering."""
    from npd_mpc.mpc import controller

    real = controller.evasive_input
    calls: list[tuple[Any, Any]] = []

    def spy(*args: Any, **kw: Any) -> Any:
        last = kw["last"] if "last" in kw else (args[7] if len(args) > 7 else None)
        v = real(*args, **kw)
        calls.append((None if last is None else np.array(last), None if v is None else np.array(v)))
        return v

    monkeypatch.setattr(controller, "evasive_input", spy)
    out = run_scenario(_scenario(), "mpc-osqp", figures=False)
    assert out.metrics["evasive_steps"] > 1 and len(calls) > out.metrics["evasive_steps"]
    for (_, before), (last, _) in zip(calls, calls[1:]):
        assert (before is None and last is None) or (
            before is not None and last is not None and np.array_equal(before, last))
