"""The feasibility test's edge cases and parameter plumbing (mutation testing, issue 13): every
branch of DESIGN.md §5's bounds, the start time with moving obstacles, the scenario's parameters
reaching the planner and the bounds, how far ahead obstacles count, bad calls, the report's
serialisation and its table. Expected values are worked by hand or from §5 written out in
tests/test_thesis_claims.py."""

from __future__ import annotations

import copy
import math
import re
from typing import Any

import numpy as np
import pytest

from npd_mpc.errors import InfeasibleError
from npd_mpc.feasibility import feasibility_test, format_report, reconfiguration_bounds
from npd_mpc.scenario import Scenario, load_scenario
from tests.kinematics_reference import arm_circle, design_bounds

# the thesis arm: l1 = 1, l2 = 0.8, beta = -1, alpha0 = 0.6 -> X0 = 1.5622, Y0 = 0.2531 m
L1, L2, A0, B = 1.0, 0.8, 0.6, -1.0
R, DELTA = arm_circle(L1, L2, B)
X0, Y0 = R * math.cos(A0 + DELTA), R * math.sin(A0 + DELTA)
TC_ROBOT0 = 8.0 + 1.5622 - math.sqrt(0.55**2 - 0.0031**2)  # thesis scenario [s], by hand


def _thesis() -> dict[str, Any]:
    return load_scenario("thesis-reconfiguration").model_dump(mode="json", exclude_none=True)


def _bounds(alpha0: float = A0, Y_d: float = -0.35, **kw: Any):
    args = {"gamma": 2.0, "eps1": 1e-3, "eps2": 1e-2, **kw}
    return reconfiguration_bounds(L1, L2, alpha0, B, Y_d, **args)


# ----------------------------------------------------------------------------------------------
# reconfiguration_bounds: every branch


def test_bounds_report_mu_eta_and_index() -> None:
    """mu' = min(X0, X_d) and eta = sin(phibar1) / (phibar1 X2) are reported, index defaults to
    0 (DESIGN.md §5 written out)."""
    r = _bounds()
    X_d = math.sqrt(R * R - 0.35**2)
    alpha1 = math.asin((-0.35 + 1e-3) / R) - DELTA
    phib = A0 - alpha1
    X2 = R * math.cos(alpha1 + DELTA)
    assert r.index == 0
    assert r.mu == pytest.approx(min(X0, X_d), rel=1e-12)
    assert r.eta == pytest.approx(math.sin(phib) / (phib * X2), rel=1e-12)
    assert (r.T1_bar, r.T2_bar) == pytest.approx(
        design_bounds(L1, L2, A0, B, -0.35, 2.0, 1e-3, 1e-2), rel=1e-12)


@pytest.mark.parametrize("turns", [-2, -1, 1, 2])
def test_bounds_do_not_depend_on_how_often_the_shoulder_has_turned(turns: int) -> None:
    """alpha0 + 2 pi m is the same arm: the same targets, the same arc (shortest way round), the
    same bounds, for 60 random arms and targets (alpha_1 and alpha_d unwrapped next to alpha0)."""
    rng = np.random.default_rng(100 + turns)
    for _ in range(60):
        l1, l2 = rng.uniform(0.4, 1.5, 2)
        beta = rng.choice([-1, 1]) * rng.uniform(0.2, 2.6)
        R_, d_ = arm_circle(l1, l2, beta)
        if R_ < 0.5:
            continue
        ymax = math.sqrt(R_**2 - 0.3**2)
        y0, yd = rng.uniform(-ymax, ymax, 2)
        a0 = math.asin(y0 / R_) - d_
        kw = {"gamma": 2.0, "eps1": 1e-3, "eps2": 1e-2}
        ref = reconfiguration_bounds(l1, l2, a0, beta, yd, **kw)
        moved = reconfiguration_bounds(l1, l2, a0 + 2 * math.pi * turns, beta, yd, **kw)
        for f in ("Y_0", "X_d", "mu", "T1_bar", "T2_bar", "phi_bar1", "eta"):
            assert getattr(moved, f) == pytest.approx(getattr(ref, f), rel=1e-9, abs=1e-12), f


def test_a_robot_already_at_its_target_has_no_stage_one() -> None:
    """|Y0 - Y_d| <= eps1: T1bar = 0 and alpha_1 = alpha_0, so phibar1 is the initial heading
    error alone; at |phibar1| = eps2 the heading is settled too (T2bar = 0, eta = 1 / X0), above
    it stage 2 alone: T2bar = ln(phibar1 / eps2) X0 sin-corrected, and at phibar1 = pi no eta > 0
    exists (T2bar = inf, eta = 0)."""
    same = _bounds(Y_d=Y0 + 0.5e-3)
    assert same.T1_bar == 0.0 and same.T2_bar == 0.0 and same.phi_bar1 == 0.0
    at_tol = _bounds(Y_d=Y0, phi_err0=1e-2)
    assert at_tol.T1_bar == 0.0 and at_tol.T2_bar == 0.0 and at_tol.phi_bar1 == 1e-2
    assert at_tol.eta == pytest.approx(1.0 / X0, rel=1e-12)
    a_short = math.acos(0.8 / R) - DELTA  # the same arm turned to X = 0.8 m (< 1 m)
    short = _bounds(alpha0=a_short, Y_d=R * math.sin(a_short + DELTA), phi_err0=5e-3)
    assert short.T2_bar == 0.0 and short.eta == pytest.approx(1.0 / 0.8, rel=1e-12)
    turned = _bounds(Y_d=Y0, phi_err0=-0.3)
    eta = math.sin(0.3) / (0.3 * X0)
    assert turned.T1_bar == 0.0 and turned.phi_bar1 == pytest.approx(0.3, abs=1e-15)
    assert turned.eta == pytest.approx(eta, rel=1e-12)
    assert turned.T2_bar == pytest.approx(math.log(0.3 / 1e-2) / eta, rel=1e-12)
    back = _bounds(Y_d=Y0, phi_err0=math.pi)
    assert back.T2_bar == math.inf and back.eta == 0.0


def test_an_arm_behind_the_platform_never_settles() -> None:
    """X0 < 0 (end-effector behind the platform): phi -> pi, not the travel heading (swing,
    thesis Fig. 3.3), so T2bar = inf even with the arm already at its target; and an arc that
    starts at X < 0 is refused (InfeasibleError naming the robot and X)."""
    a_back = math.pi - DELTA - 0.3  # X = R cos(pi - 0.3) < 0
    Xb, Yb = R * math.cos(a_back + DELTA), R * math.sin(a_back + DELTA)
    assert Xb < 0
    r = reconfiguration_bounds(L1, L2, a_back, B, Yb, gamma=2.0, eps1=1e-3, eps2=1e-2,
                               phi_err0=0.1)
    assert r.T1_bar == 0.0 and r.T2_bar == math.inf
    settled = reconfiguration_bounds(L1, L2, a_back, B, Yb, gamma=2.0, eps1=1e-3, eps2=1e-2)
    assert settled.T2_bar == 0.0 and settled.eta == math.inf
    with pytest.raises(InfeasibleError, match=r"robot 5: X_0 = -1\.5\d\d m, X_d = .* X > 0"):
        reconfiguration_bounds(L1, L2, a_back, B, 0.0, gamma=2.0, eps1=1e-3, eps2=1e-2,
                               index=4)


def test_a_platform_not_yet_aligned_adds_its_heading_error() -> None:
    """phibar1 = |phi_0 - theta| + |alpha_0 - alpha_1| (module docstring of feasibility.py): the
    thesis scenario with platform 1 turned by 0.2 rad."""
    data = _thesis()
    data["team"]["q0"][0][2] = 0.2
    rep = feasibility_test(Scenario.model_validate(data))
    r = rep.robots[0]
    alpha1 = math.asin((r.Y_d + 1e-3) / R) - DELTA
    assert r.phi_bar1 == pytest.approx(0.2 + A0 - alpha1, rel=1e-12)


# ----------------------------------------------------------------------------------------------
# feasibility_test: time, parameters, horizon, calls


def test_moving_obstacles_are_taken_at_the_start_time() -> None:
    """A low cylinder in robot 0's lane coming at 1 m/s from x = 20 m: by hand the gap closes at
    2 m/s, Tc(t0) = (20 - t0 + 1.5622 - sqrt(0.55^2 - 0.0031^2)) / 2 [s] after t0."""
    data = _thesis()
    data["obstacles"][0].update(center=[20.0, 0.25], velocity=[-1.0, 0.0])
    sc = Scenario.model_validate(data)
    team = sc.build_team()
    world = sc.build_world(team)
    gap = 1.5622 - math.sqrt(0.55**2 - 0.0031**2)
    default = feasibility_test(team, sc.q0_array(), world, [1.0, 0.0], {}, duration=20.0)
    assert default.Tc == pytest.approx((20.0 + gap) / 2, abs=1e-3)  # t0 = 0 by default
    later = feasibility_test(team, sc.q0_array(), world, [1.0, 0.0], {}, duration=20.0, t0=3.0)
    assert later.Tc == pytest.approx((17.0 + gap) / 2, abs=1e-3)


def test_the_plan_sees_a_crossing_obstacle_where_it_is_at_the_start_time() -> None:
    """A low cylinder crossing the path downwards at 0.5 m/s from (6, 5.25): started at t0 = 0
    the formation passes x = 6 (t = 6.5 .. 8.7 s) while it is still above y = 0.9 m, clear of
    every platform; started at t0 = 3 s it arrives when the cylinder is in the lanes, so robots
    must move, and Tc is finite."""
    data = _thesis()
    data["obstacles"][0].update(center=[6.0, 5.25], velocity=[0.0, -0.5])
    sc = Scenario.model_validate(data)
    team = sc.build_team()
    world = sc.build_world(team)
    now = feasibility_test(team, sc.q0_array(), world, [1.0, 0.0], {}, duration=20.0)
    assert now.robots == [] and now.Tc == math.inf and now.feasible is True
    later = feasibility_test(team, sc.q0_array(), world, [1.0, 0.0], {}, duration=20.0, t0=3.0)
    assert 0 in [r.index for r in later.robots]
    assert later.plan is not None and 0 in later.plan.moving
    assert 6.5 < later.Tc < 7.5


def test_the_scenarios_parameters_reach_the_planner_and_the_bounds() -> None:
    """eps1, eps2, gamma from the file shape the bounds (§5 written out); margin widens the
    clearance the target must keep (platform y >= 0.25 + 0.55 + margin: Y_d <= -0.40 for
    margin 0.1; the planner's closed-loop check may ask a little more); mu = 1.56 m leaves |Y_d| <= 0.266 m on the X >= mu arc, which cannot clear:
    infeasible with the planner's reason."""
    data = _thesis()
    data["strategy"].update(gamma=3.0, eps1=4e-3, eps2=3e-2, margin=0.1)
    rep = feasibility_test(Scenario.model_validate(data))
    r = rep.robots[0]
    assert -0.45 < r.Y_d <= -0.40
    assert (r.T1_bar, r.T2_bar) == pytest.approx(
        design_bounds(L1, L2, A0, B, r.Y_d, 3.0, 4e-3, 3e-2), rel=1e-12)
    data = _thesis()
    data["strategy"]["mu"] = 1.56
    tight = feasibility_test(Scenario.model_validate(data))
    assert tight.feasible is False and tight.robots == []
    assert "mu = 1.56" in tight.reason and tight.Tc == pytest.approx(TC_ROBOT0, abs=1e-3)


def test_params_may_carry_other_strategy_fields() -> None:
    """The team form takes an auto/reconfiguration [strategy] table as params: 'kind' and the
    other kinds' fields are ignored, the reconfiguration fields used."""
    sc = load_scenario("thesis-reconfiguration")
    team = sc.build_team()
    params = {"kind": "auto", "fallback": "offset", "gamma": 4.0}
    rep = feasibility_test(team, sc.q0_array(), sc.build_world(team), [1.0, 0.0], params,
                           duration=14.0)
    r = rep.robots[0]
    assert r.T1_bar == pytest.approx(design_bounds(L1, L2, A0, B, r.Y_d, 4.0, 1e-3, 1e-2)[0],
                                      rel=1e-12)


def test_obstacles_count_only_as_far_ahead_as_the_run_goes() -> None:
    """The obstacle moved to x = 30 m: robot 0 reaches it after 31.0 s. The scenario lasts 14 s,
    so nobody moves (feasible, Tc = inf); with duration = 40 s it counts; the team form's default
    horizon is 60 s (an obstacle reached after 59.5 s counts, after 60.5 s not)."""
    data = _thesis()
    data["obstacles"][0]["center"] = [30.0, 0.25]
    sc = Scenario.model_validate(data)
    short = feasibility_test(sc)
    assert short.feasible is True and short.robots == [] and short.Tc == math.inf
    assert short.reason == "no robot needs to move: the straight path clears every obstacle"
    assert short.to_dict()["Tc"] is None
    long = feasibility_test(sc, duration=40.0)
    assert [r.index for r in long.robots] == [0]
    assert long.Tc == pytest.approx(30.0 + 1.5622 - math.sqrt(0.55**2 - 0.0031**2), abs=1e-3)
    team = sc.build_team()
    for x, seen in ((59.5 - 1.5622 + 0.55, True), (60.5 - 1.5622 + 0.55, False)):
        data["obstacles"][0]["center"] = [x, 0.25]
        far = Scenario.model_validate(data)
        rep = feasibility_test(team, far.q0_array(), far.build_world(team), [1.0, 0.0], {})
        assert bool(rep.Tc < math.inf) is seen and bool(rep.robots) is seen


def test_a_singular_start_posture_is_infeasible_with_its_contact_time() -> None:
    """Robot 1's arm turned to X = 5e-4 m (< x_tol = 1e-3 m, the simulator's singularity stop),
    platform kept: no plan, no bounds; Tc is still the thesis's 9.012 s (the platform is where it
    was; the low obstacle meets platforms only)."""
    data = _thesis()
    a = math.acos(5e-4 / R) - DELTA
    data["team"]["q0"][0][3] = a
    rep = feasibility_test(Scenario.model_validate(data))
    assert rep.feasible is False and rep.robots == [] and rep.plan is None
    assert rep.Tc == pytest.approx(TC_ROBOT0, abs=1e-3)
    assert re.fullmatch(r"robot 1 has X_1 = 5\.00e-04 m at t = 0 s, within 0\.001 m of the "
                        r"singularity X = 0 of the xi_x/xi_y modes: the formation cannot be "
                        r"driven from this posture; move the arm first \(e\.g\. with the xi_r / "
                        r"xi_t modes\)", rep.reason), rep.reason
    loose = feasibility_test(Scenario.model_validate(data), x_tol=1e-4)
    assert loose.reason != rep.reason


@pytest.mark.parametrize("missing", ["q0", "world", "velocity"])
def test_the_team_form_needs_all_four(missing: str) -> None:
    sc = load_scenario("thesis-reconfiguration")
    team = sc.build_team()
    args = {"q0": sc.q0_array(), "world": sc.build_world(team), "velocity": [1.0, 0.0]}
    args[missing] = None
    with pytest.raises(TypeError, match=r"^feasibility_test\(team, q0, world, velocity, params\) "
                                        r"needs all four$"):
        feasibility_test(team, args["q0"], args["world"], args["velocity"], {})


# ----------------------------------------------------------------------------------------------
# the report: reason, dict, table


def test_report_reason_dict_and_table() -> None:
    """Feasible thesis scenario: the reason names the slowest robot and both times with '<=';
    to_dict has exactly the documented keys (plus reason) per robot; format_report prints one
    header and one row per robot with the report's numbers, and the verdict line."""
    rep = feasibility_test(load_scenario("thesis-reconfiguration"))
    r = rep.robots[0]
    assert rep.feasible is True
    assert rep.reason == f"T1bar + T2bar = {r.T1_bar + r.T2_bar:.3f} s (robot 1) <= Tc = " \
                         f"{rep.Tc:.3f} s"
    d = rep.to_dict()
    assert set(d) == {"feasible", "Tc", "robots", "reason"} and d["reason"] == rep.reason
    assert d["Tc"] == rep.Tc
    assert d["robots"][0] == {"robot": 1, "Y_d": r.Y_d, "T1_bar": r.T1_bar, "T2_bar": r.T2_bar,
                              "phi_bar1": r.phi_bar1, "Y_0": r.Y_0, "X_d": r.X_d, "mu": r.mu,
                              "eta": r.eta}
    lines = format_report(rep).split("\n")
    assert lines[0] == f"feasible: yes   Tc = {rep.Tc:.3f} s"
    assert lines[1].split() == ["robot", "Y_0", "[m]", "Y_d", "[m]", "T1bar", "[s]", "T2bar",
                                "[s]", "phibar1", "[rad]"]
    row = lines[2].split()
    assert row[0] == "1" and [float(v) for v in row[1:]] == pytest.approx(
        [r.Y_0, r.Y_d, r.T1_bar, r.T2_bar, r.phi_bar1], abs=1e-3)
    assert lines[3] == rep.reason and len(lines) == 4


def test_report_table_of_an_infeasible_and_of_a_clear_run() -> None:
    data = _thesis()
    data["obstacles"].append(dict(data["obstacles"][0], center=[7.0, -0.45]))
    rep = feasibility_test(Scenario.model_validate(data))
    assert re.fullmatch(r"T1bar \+ T2bar = 7\.853 s \(robot 1\) > Tc = 7\.582 s", rep.reason)
    text = format_report(rep)
    assert text.startswith("feasible: no   Tc = 7.582 s\n") and len(text.split("\n")) == 6
    clear = copy.deepcopy(data)
    clear["obstacles"] = []
    rep = feasibility_test(Scenario.model_validate(clear))
    assert format_report(rep).split("\n") == [
        "feasible: yes   Tc = inf (no contact)",
        "no robot needs to move: the straight path clears every obstacle"]
    rep.feasible = False
    assert format_report(rep).startswith("feasible: no   Tc = inf (no contact)")
