"""The thesis's avoidance strategies in closed loop with the full-model plant."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from npd_mpc.errors import ScenarioError
from npd_mpc.metrics import clearance_split
from npd_mpc.run import run_scenario
from npd_mpc.scenario import Scenario, load_scenario, rotate_scenario
from npd_mpc.strategies import STRATEGY_KINDS, build_controller
from npd_mpc.strategies.base import swept_clearances, wrap
from npd_mpc.strategies.offset import plan_offset
from npd_mpc.strategies.reconfiguration import plan_reconfiguration


def _variant(name: str, **changes: object) -> Scenario:
    data = load_scenario(name).model_dump(mode="json")
    for key, value in changes.items():
        data[key] = value
    return Scenario.model_validate(data)


def test_reconfiguration_keeps_object_path_and_grasp_while_platform_passes() -> None:
    """Thesis Fig. 4.1(c). Object path error < 1e-6 m and grasp error < 1e-9 m (RK4 with
    dt = 10 ms integrates the exact locked modes; measured ~1e-11), platform 1 passes the
    obstacle without contact, phi_i ends within eps2 of 0."""
    sc = load_scenario("thesis-reconfiguration")
    out = run_scenario(sc, figures=False)
    m, res = out.metrics, out.result
    assert m["success"] and not m["collided"]
    assert m["max_object_path_error"] < 1e-6
    assert m["max_object_track_error"] < 1e-6
    assert m["max_grasp_error"] < 1e-9
    assert m["min_clearance"] > 0.0
    assert np.all(np.abs(wrap(res.q[-1, 2::5])) <= sc.strategy.eps2)
    # the platform really passed the obstacle (x = 8) and was moved aside to do it
    x1, y1 = res.q[:, 0], res.q[:, 1]
    assert x1[-1] > 8.0 + 1.0
    passing = np.abs(x1 - 8.0) < 0.2
    assert passing.any() and np.all(np.abs(y1[passing] - 0.25) > 0.55)
    assert abs(y1[0] - 0.25) < 0.55  # it would have hit without moving
    assert m["plan"]["moving_robots"] == [1]  # robot 1 (numbered from 1)
    assert m["feasibility"]["feasible"] is True


def test_reconfiguration_without_admissible_target_is_reported() -> None:
    """A tall obstacle on the object's path: no internal motion avoids it."""
    sc = _variant("thesis-reconfiguration", obstacles=[
        {"shape": "cylinder", "center": [8.0, 0.0], "radius": 0.4, "height": 2.0}])
    team, world = sc.build_team(), sc.build_world()
    with pytest.raises(Exception, match="grasped object itself"):
        plan_reconfiguration(team, sc.q0_array(), world, [1.0, 0.0], sc.duration)
    m = run_scenario(sc, figures=False).metrics
    assert m["status"] == "infeasible" and not m["success"]
    assert "go round as a whole" in m["reason"]
    assert m["feasibility"]["feasible"] is False
    json.dumps(m)  # JSON-ready


DETOURS = [
    # (center, radius, height): tall obstacles across the formation's path, and a low one under
    # the platforms' path (only the platforms can hit it)
    ([8.0, 1.0], 0.5, 2.0),
    ([7.0, -0.9], 0.5, 2.0),
    ([6.0, 0.4], 0.3, 1.5),
    ([9.0, -0.5], 0.3, 0.2),
    ([7.0, 0.6], 0.6, 2.0),
]


@pytest.mark.parametrize("center,radius,height", DETOURS)
def test_potential_field_never_collides_on_detours(center: list, radius: float,
                                                   height: float) -> None:
    sc = _variant("thesis-potential", obstacles=[
        {"shape": "cylinder", "center": center, "radius": radius, "height": height}])
    out = run_scenario(sc, figures=False)
    m = out.metrics
    # the field's guarantee is no contact, not arrival: behind a tall obstacle across the path it
    # may settle in front of it ("stalled", e.g. centre (7, -0.9): 6.7 of 14 m)
    assert not m["collided"] and m["status"] in ("completed", "stalled"), m["reason"]
    assert m["min_clearance"] > 0.0
    obstacle, _ = clearance_split(out.result, sc.build_world())
    assert obstacle.min() >= sc.strategy.margin  # psi stayed bounded: d > margin throughout
    # not vacuous: the straight path would collide, and the formation really went round
    world = sc.build_world()
    assert world.time_to_contact(sc.q0_array(), [1.0, 0.0], horizon=sc.duration) < sc.duration
    assert m["max_object_path_error"] > 0.05
    assert out.result.final_time == pytest.approx(sc.duration, abs=sc.dt)
    assert m["max_grasp_error"] < 1e-9


def test_potential_slows_down_near_the_obstacle() -> None:
    """Thesis Fig. 4.1(a): the x-velocity dips near the obstacle, is 1 far from it."""
    res = run_scenario(load_scenario("thesis-potential"), figures=False).result
    ux = res.u[:, 0]
    assert ux[0] == pytest.approx(1.0) and ux[-1] == pytest.approx(1.0, abs=1e-3)
    assert ux.min() < 0.8


def test_offset_passes_at_the_planned_offset() -> None:
    sc = load_scenario("thesis-offset")
    team, world = sc.build_team(), sc.build_world()
    off = plan_offset(team, sc.q0_array(), world, [1.0, 0.0], sc.duration, margin=0.05)
    assert off != 0.0
    out = run_scenario(sc, figures=False)
    m, res = out.metrics, out.result
    assert m["success"] and m["lateral_offset"] == pytest.approx(off)
    pc = res.object_path()
    # lateral error decays like exp(-k t): within 1e-3 m of the target after 14 s (e^-14 ~ 1e-6)
    assert pc[-1, 1] - pc[0, 1] == pytest.approx(off, abs=1e-3)
    # the swept formation at that offset keeps the margin; at the next smaller offset it does not
    q = sc.q0_array().copy()
    q[1::5] += off
    assert swept_clearances(world, q, [1.0, 0.0], sc.duration).min() >= 0.05
    q[1::5] -= math.copysign(0.02, off)
    assert swept_clearances(world, q, [1.0, 0.0], sc.duration).min() < 0.05


def test_auto_reconfigures_when_feasible() -> None:
    m = run_scenario(load_scenario("thesis-reconfiguration"), "auto", figures=False).metrics
    assert m["auto_choice"] == "reconfiguration" and m["feasibility"]["feasible"]
    assert m["success"] and m["max_object_path_error"] < 1e-6


def test_auto_goes_round_when_reconfiguration_is_too_slow_or_impossible() -> None:
    near = _variant("thesis-reconfiguration", obstacles=[
        {"shape": "cylinder", "center": [3.0, 0.25], "radius": 0.2, "height": 0.1}])
    m = run_scenario(near, "auto", figures=False).metrics
    assert m["feasibility"]["feasible"] is False and m["feasibility"]["robots"]
    assert m["auto_choice"] == "offset" and m["success"]
    tall = load_scenario("thesis-offset")  # the object itself would hit
    m = run_scenario(tall, "auto", figures=False).metrics
    assert m["auto_choice"] == "offset" and m["success"]
    data = near.model_dump(mode="json")
    data["strategy"] = {"kind": "auto", "fallback": "potential"}
    m = run_scenario(Scenario.model_validate(data), figures=False).metrics
    # the field goes round without contact but slowly: 3.0 of 14 m behind, beyond the default
    # arrival tolerance (20 %)
    assert m["auto_choice"] == "potential" and not m["collided"] and m["status"] == "stalled"


@pytest.mark.parametrize("kind", ["potential", "offset", "reconfiguration", "auto"])
def test_rotated_scenario_gives_the_rotated_result(kind: str) -> None:
    """Rotational symmetry: rotating the scenario by 2.2 rad rotates the trajectory. Tolerance
    1e-6 m / rad (only floating-point rounding differs)."""
    name = {"potential": "thesis-potential", "offset": "thesis-offset"}.get(
        kind, "thesis-reconfiguration")
    sc = load_scenario(name)
    ang = 2.2
    a = run_scenario(sc, kind, figures=False)
    b = run_scenario(rotate_scenario(sc, ang), kind, figures=False)
    assert a.metrics["success"] and b.metrics["success"]
    qa, qb = a.result.q, b.result.q
    assert qa.shape == qb.shape
    c, s = math.cos(ang), math.sin(ang)
    xa, ya = qa[:, 0::5], qa[:, 1::5]
    np.testing.assert_allclose(qb[:, 0::5], c * xa - s * ya, atol=1e-6)
    np.testing.assert_allclose(qb[:, 1::5], s * xa + c * ya, atol=1e-6)
    np.testing.assert_allclose(wrap(qb[:, 2::5] - qa[:, 2::5] - ang), 0.0, atol=1e-6)
    np.testing.assert_allclose(qb[:, 3:5], qa[:, 3:5], atol=1e-6)
    for key in ("min_clearance", "max_object_path_error", "final_heading_error"):
        assert b.metrics[key] == pytest.approx(a.metrics[key], abs=1e-6)


def test_any_n_and_direction_four_robots_diagonal() -> None:
    sc = load_scenario("four-robots-diagonal")
    assert sc.n_robots == 4 and sc.command.velocity[1] != 0.0
    m = run_scenario(sc, figures=False).metrics
    assert m["auto_choice"] == "reconfiguration" and m["success"]
    assert m["max_object_path_error"] < 1e-6 and m["max_grasp_error"] < 1e-9


def test_two_robots_reconfigure() -> None:
    """N = 2: the obstacle is under platform 2's path, travel along -y."""
    data = {
        "name": "two", "duration": 12.0,
        "team": {"link_lengths": [[1.0, 0.8], [0.9, 0.7]],
                 "q0": [[0.0, 0.0, 0.0, 0.6, -1.0], [0.0, 0.0, 0.0, 0.5, -0.9]]},
        "command": {"velocity": [0.0, -1.0]},
        "obstacles": [{"shape": "box", "center": [0.0, 0.0], "size": [0.4, 0.4],
                       "height": 0.1}],
        "strategy": {"kind": "reconfiguration"},
    }
    # place the robots: heading -pi/2, grasp 1 m apart across the travel direction
    from npd_mpc.strategies.base import set_arm
    from npd_mpc.team import Team

    team = Team(data["team"]["link_lengths"])
    q = np.zeros(10)
    for i, (ex, a, b) in enumerate([(-0.5, 0.6, -1.0), (0.5, 0.5, -0.9)]):
        q[5 * i + 4] = b
        q[5 * i : 5 * i + 2] = [ex, 0.0]  # temporary; set_arm keeps the end-effector
        q[5 * i + 2] = -math.pi / 2
        q[5 * i + 3] = a
        ee = team.ee_positions(q)[i]
        q[5 * i : 5 * i + 2] += np.array([ex, 0.0]) - ee
        q = set_arm(team, q, i, a, -math.pi / 2)
    q[1::5] += 0.0
    data["team"]["q0"] = q.reshape(2, 5).tolist()
    xe = team.ee_positions(q)
    assert np.allclose(xe[:, 1], 0.0)
    plat = team.platforms(q)
    data["obstacles"][0]["center"] = [float(plat[1, 0]), -7.0]
    sc = Scenario.model_validate(data)
    m = run_scenario(sc, figures=False).metrics
    assert m["plan"]["moving_robots"] == [2], m  # the second robot (numbered from 1)
    assert m["success"] and m["max_object_path_error"] < 1e-6 and m["max_grasp_error"] < 1e-9


def test_build_controller_override_and_unknown_kind() -> None:
    sc = load_scenario("thesis-reconfiguration")
    assert build_controller(sc).name == "reconfiguration"
    assert build_controller(sc, "potential").name == "potential"
    assert build_controller(sc, "offset").name == "offset"
    with pytest.raises(ScenarioError, match="unknown strategy kind"):
        build_controller(sc, "warp")
    assert {"potential", "offset", "reconfiguration", "auto", "mpc", "mpc-osqp",
            "mpc-ipopt"} == set(STRATEGY_KINDS)


def test_potential_terms_meet_the_thesis_conditions() -> None:
    """f >= 0, 0 beyond the influence distance with a continuous slope there (C^1), unbounded as
    d -> margin, and |f'| grows with f (so psi >= M implies |dpsi| >= |u| for M large enough)."""
    from npd_mpc.strategies.potential import potential_terms

    d = np.linspace(0.05 + 1e-4, 1.5, 2000)
    f, fp = potential_terms(d, margin=0.05, influence=1.0, gain=0.7)
    assert np.all(f >= 0.0) and np.all(f[d >= 1.0] == 0.0) and np.all(fp[d >= 1.0] == 0.0)
    inside = d < 1.0
    assert np.all(fp[inside] < 0.0)
    assert abs(fp[inside][-1]) < 1e-3  # slope -> 0 at the influence distance
    order = np.argsort(f[inside])
    assert np.all(np.diff(np.abs(fp[inside][order])) >= -1e-12)
    assert f[0] > 1e3
    # central differences agree with f' (step 1e-4 of the distance to the pole: truncation
    # error ~1e-8 relative)
    h = 1e-4 * (d[inside] - 0.05)
    fd = (potential_terms(d[inside] + h, 0.05, 1.0, 0.7)[0]
          - potential_terms(d[inside] - h, 0.05, 1.0, 0.7)[0]) / (2 * h)
    np.testing.assert_allclose(fd, fp[inside], rtol=1e-5, atol=1e-6)


def test_run_without_out_dir_does_not_import_matplotlib() -> None:
    import subprocess
    import sys

    code = ("import sys; from npd_mpc.scenario import load_scenario; "
            "from npd_mpc.run import run_scenario; "
            "o = run_scenario(load_scenario('thesis-reconfiguration'), figures=False); "
            "assert o.metrics['success']; print('matplotlib' in sys.modules)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "False"


def test_swing_of_thesis_fig_3_3() -> None:
    """X_1 < 0 under u_x = 1 alone: phi_1 leaves the unstable phi = 0 and settles at pi (within
    0.01 rad after 10 s: the rate near pi is 1/|X_1| ~ 1.3 1/s); the others stay at 0."""
    sc = load_scenario("thesis-swing")
    res = run_scenario(sc, figures=False).result
    assert res.X[0, 0] < 0.0 < res.X[0, 1]
    phi = res.q[:, 2::5]
    assert abs(phi[-1, 0] - math.pi) < 0.01
    np.testing.assert_allclose(phi[-1, 1:], 0.0, atol=1e-9)
    assert np.all(np.diff(phi[:, 0]) >= 0.0)  # a monotone swing, no oscillation


def test_swept_clearance_is_the_minimum_over_the_motion() -> None:
    """The hull-of-two-poses sweep equals the minimum of the geometry layer's clearances over
    densely sampled poses (to the sampling error, 5 mm steps) and is never above it."""
    sc = _variant("thesis-reconfiguration", obstacles=[
        {"shape": "box", "center": [4.0, 0.9], "size": [0.6, 0.4], "yaw": 0.4, "height": 2.0},
        {"shape": "cylinder", "center": [6.0, -1.0], "radius": 0.3, "height": 0.1,
         "velocity": [-0.2, 0.1]}])
    world = sc.build_world()
    q = sc.q0_array()
    v = np.array([0.9, 0.2])
    sw = swept_clearances(world, q, v, 8.0)
    ts = np.linspace(0.0, 8.0, 1601)
    dense = np.full(sw.shape, np.inf)
    for t in ts:
        qt = q.copy()
        qt[0::5] += v[0] * t
        qt[1::5] += v[1] * t
        c = world.clearances(qt, t)
        for d, kind, robot, other, pair in zip(c.distance, c.kind, c.robot, c.other,
                                               c.is_robot_pair):
            if pair:
                continue
            b = world.bodies.index((str(kind), int(robot)))
            dense[b, other] = min(dense[b, other], d)
    assert np.all(sw <= dense + 1e-9)
    apart = dense > 0.0  # when some pose penetrates, the sweep reports a (deeper) penetration
    np.testing.assert_allclose(sw[apart], dense[apart], atol=5e-3)
    assert np.all(sw[~apart] < 0.0)
    assert apart.any() and (~apart).any()
