"""Reconfiguration plans that hold in closed loop (issue 12, item 7): the planner's closed-loop
check is the simulated run, a plan it accepts keeps its margin in ``simulate``, and a plan the
rigid sweep admits but the closed loop would break is refused (and the feasibility test says
infeasible, with that reason)."""

from __future__ import annotations

import dataclasses
import math
import re

import numpy as np
import pytest

from npd_mpc.errors import InfeasibleError
from npd_mpc.families import generate
from npd_mpc.feasibility import feasibility_test
from npd_mpc.run import run_scenario
from npd_mpc.scenario import Scenario, load_scenario
from npd_mpc.simulate import simulate
from npd_mpc.strategies.base import arm_points
from npd_mpc.strategies.reconfiguration import (
    ReconfigurationController,
    ReconfigurationRollout,
    hold_in_closed_loop,
    plan_reconfiguration,
)

#: [m] the rollout and the simulator integrate the same RK4 steps (one compiled, one per block):
#: their states and clearances agree to rounding.
SAME = 1e-9


def _swinging() -> Scenario:
    """thesis-reconfiguration with robot 2's platform turned by 0.4 rad about its end-effector
    (grasp unchanged) and a low post beside its settled path: settled and swept rigidly, the
    formation clears the post by 0.247 m (its settled platform edge at y = -0.853 m, the post's at
    -1.1 m), so no robot needs to move, not even with the sweep margin raised by 0.08 m; but the platform swings back
    to the travel heading (4.2) across the post's side during the first 1.5 s."""
    sc = load_scenario("thesis-reconfiguration")
    team = sc.build_team()
    q = np.array(sc.team.q0, dtype=float)
    ee = np.asarray(team.num.ee_positions(q.reshape(-1))).T[1]
    X, Y = np.asarray(team.num.arm_body(q.reshape(-1)))[:, 1]
    c, s = math.cos(0.4), math.sin(0.4)
    q[1, :3] = [ee[0] - (c * X - s * Y), ee[1] - (s * X + c * Y), 0.4]
    data = sc.model_dump(mode="json")
    data["team"]["q0"] = q.tolist()
    data["obstacles"] = [{"shape": "cylinder", "center": [-0.5, -1.3], "radius": 0.2,
                          "height": 0.1}]
    return Scenario.model_validate(data)


def _run_plan(sc: Scenario, plan, every_step: bool = False):
    team, world = sc.build_team(), sc.build_world()
    s = sc.strategy
    ctrl = ReconfigurationController(team, world, sc.command_velocity(), sc.duration,
                                     gamma=s.gamma, eps1=s.eps1, margin=s.margin, plan=plan)
    return simulate(team, sc.q0_array(), ctrl, sc.duration, dt=sc.dt,
                    control_period=sc.control_period, world=world,
                    clearance="every_step" if every_step else "minimum")


def test_a_plan_the_rigid_sweep_admits_but_the_closed_loop_breaks_is_refused() -> None:
    sc = _swinging()
    team, world, s = sc.build_team(), sc.build_world(), sc.strategy
    rigid = plan_reconfiguration(team, sc.q0_array(), world, sc.command_velocity(), sc.duration,
                                 margin=s.margin, closed_loop=False)
    assert rigid.moving == [] and rigid.clearance == pytest.approx(1.3 - 0.2 - 0.5031 - 0.35)
    # what the thesis's check alone would run: contact
    assert _run_plan(sc, rigid).min_clearance < 0.0
    with pytest.raises(InfeasibleError, match=r"^the reconfiguration the rigid sweep admits "
                       r"\(no robot moving\) does not keep the margin 0\.05 m in closed loop: "
                       r"robot 2's platform to obstacle 1 comes to 0\.0\d+ m at t = "):
        plan_reconfiguration(team, sc.q0_array(), world, sc.command_velocity(), sc.duration,
                             margin=s.margin)
    rep = feasibility_test(sc)
    assert rep.feasible is False and "does not keep the margin 0.05 m in closed loop" in rep.reason
    m = run_scenario(sc, figures=False).metrics
    assert m["status"] == "infeasible" and m["feasibility"]["feasible"] is False
    auto = run_scenario(sc, "auto", figures=False).metrics
    assert auto["auto_choice"] != "reconfiguration" and not auto["collided"]


def test_the_rollout_is_the_simulated_run() -> None:
    """four-robots-diagonal, the plan of the rigid sweep: the simulator ends at 0.0492 m against
    the 0.05 m margin; the rollout fails at the same first step below the margin, with the
    same clearance."""
    sc = load_scenario("four-robots-diagonal")
    team, world, s = sc.build_team(), sc.build_world(), sc.strategy
    v = sc.command_velocity()
    rigid = plan_reconfiguration(team, sc.q0_array(), world, v, sc.duration, margin=s.margin,
                                 closed_loop=False)
    res = _run_plan(sc, rigid, every_step=True)
    assert res.status == "completed" and 0.0 < res.min_clearance < s.margin
    k = int(np.argmax(res.clearance < s.margin))
    roll = ReconfigurationRollout(team, world, v, sc.duration, gamma=s.gamma, eps1=s.eps1,
                                  dt=sc.dt, control_period=sc.control_period)
    check = roll.check(sc.q0_array(), rigid.Y_d, s.margin)
    assert not check.ok
    assert check.t == pytest.approx(res.t[k], abs=1e-12)
    assert check.clearance == pytest.approx(res.clearance[k], abs=SAME)
    assert "robot 1's platform" in roll.steps.explain(check)


def test_four_robots_diagonal_keeps_its_margin() -> None:
    sc = load_scenario("four-robots-diagonal")
    m = run_scenario(sc, figures=False).metrics
    assert m["success"] and m["auto_choice"] == "reconfiguration"
    assert m["min_clearance"] >= sc.strategy.margin
    plan = m["plan"]
    assert plan["sweep_margin"] > sc.strategy.margin  # found by the raised-margin search
    assert sc.strategy.margin <= plan["closed_loop_clearance"] <= m["min_clearance"] + SAME


@pytest.mark.parametrize("family,seed,index", [
    ("small-hole", 0, 2),   # contact -0.0003 m in the reference batch; now raised margin
    ("small-hole", 3, 0),   # feasible, two robots in the reference of seed 3
    ("corridor", 3, 2),     # feasible, Tc = inf
    ("clutter", 3, 61),
])
def test_accepted_plans_keep_their_margin_in_simulate(family: str, seed: int, index: int) -> None:
    """The guarantee: every clearance of the simulated run (platform pairs included) stays at or
    above the margin, and above the plan's certified lower bound."""
    sc = generate(family, seed, index).scenario().with_strategy("reconfiguration")
    out = run_scenario(sc, figures=False)
    m = out.metrics
    assert m["status"] != "infeasible", m["reason"]
    assert m["plan"]["moving_robots"]
    assert m["min_clearance"] >= sc.strategy.margin, m["min_clearance"]
    assert m["plan"]["closed_loop_clearance"] <= m["min_clearance"] + SAME


def test_the_refusal_says_what_was_tried_word_for_word() -> None:
    """hold_in_closed_loop's message when no raised sweep margin holds either: the first plan's
    failure, every raised margin tried and the best clearance reached, the way out."""
    sc = _swinging()
    team, world, s = sc.build_team(), sc.build_world(), sc.strategy
    rigid = plan_reconfiguration(team, sc.q0_array(), world, sc.command_velocity(), sc.duration,
                                 margin=s.margin, closed_loop=False)
    with pytest.raises(InfeasibleError) as err:
        hold_in_closed_loop(team, sc.q0_array(), world, sc.command_velocity(), sc.duration, rigid)
    m = re.fullmatch(
        r"the reconfiguration the rigid sweep admits \(no robot moving\) does not keep the margin "
        r"0\.05 m in closed loop: robot 2's platform to obstacle 1 comes to (0\.0\d{3}) m at "
        r"t = \d+\.\d\d s, nor with the sweep margin raised by 0\.01, 0\.02, 0\.04, 0\.08 m "
        r"\(best (0\.0\d{3}) m\); go round as a whole \(strategy 'offset' or 'potential'\)",
        str(err.value))
    assert m is not None, str(err.value)
    first, best = float(m[1]), float(m[2])
    assert 0.0 < first <= best < s.margin


def test_the_closed_loop_check_uses_its_parameters_and_the_sweep_cache() -> None:
    """four-robots-diagonal: the rigid plan breaks the margin in closed loop, the sweep margin
    raised by 0.01 m holds. Its defaults are the scenario's settings (same plan as with them
    given), the gain gamma reaches the rollout (another gamma, another closed-loop clearance),
    and the re-plan adds to the rigid plan's sweep cache rather than starting a new one."""
    sc = load_scenario("four-robots-diagonal")
    team, world, s = sc.build_team(), sc.build_world(), sc.strategy
    args = (team, sc.q0_array(), world, sc.command_velocity(), sc.duration)
    assert (s.margin, s.mu, s.gamma, s.eps1, sc.dt, sc.control_period) == (
        0.05, 0.3, 2.0, 1e-3, 0.01, 0.05)

    def rigid():
        return plan_reconfiguration(*args, margin=s.margin, closed_loop=False)

    r = rigid()
    cached = len(r.sweep_cache)
    held = hold_in_closed_loop(*args, r)
    assert held is not r and held.notes == ["sweep margin raised by 0.01 m to hold in closed loop"]
    assert held.sweep_margin == pytest.approx(0.06, abs=1e-12)
    assert held.sweep_cache is r.sweep_cache and len(held.sweep_cache) > cached
    given = hold_in_closed_loop(*args, rigid(), margin=0.05, mu=0.3, t0=0.0, gamma=2.0,
                                eps1=1e-3, dt=0.01, control_period=0.05)
    assert given.closed_loop_clearance == pytest.approx(held.closed_loop_clearance, abs=1e-12)
    assert np.array_equal(given.Y_d, held.Y_d, equal_nan=True)
    fast = hold_in_closed_loop(*args, rigid(), gamma=4.0)
    # [m] measured 0.0539 (gamma = 2) and 0.0505 (gamma = 4)
    assert abs(fast.closed_loop_clearance - held.closed_loop_clearance) > 1e-3
    # eps1 reaches the rollout: stopping 2 cm short of the targets needs 0.02 m more sweep margin
    # (measured 0.0511 m in closed loop)
    coarse = hold_in_closed_loop(*args, rigid(), eps1=0.02)
    assert coarse.notes == ["sweep margin raised by 0.02 m to hold in closed loop"]
    assert abs(coarse.closed_loop_clearance - held.closed_loop_clearance) > 1e-3


def test_a_plan_is_checked_at_the_sweep_margin_it_was_planned_with() -> None:
    """A plan swept with margin + 0.01 m is checked as it is (no re-plan) and noted as raised by
    0.01 m; a plan that says nothing of its sweep (NaN, e.g. made by hand) is checked as it is
    and not noted."""
    sc = load_scenario("four-robots-diagonal")
    team, world, s = sc.build_team(), sc.build_world(), sc.strategy
    args = (team, sc.q0_array(), world, sc.command_velocity(), sc.duration)
    held = plan_reconfiguration(*args, margin=s.margin)
    assert held.sweep_margin == pytest.approx(0.06, abs=1e-12)
    again = dataclasses.replace(held, closed_loop_clearance=None, notes=[])
    out = hold_in_closed_loop(*args, again)
    assert out is again
    assert out.notes == ["sweep margin raised by 0.01 m to hold in closed loop"]
    assert out.closed_loop_clearance == pytest.approx(held.closed_loop_clearance, abs=1e-12)
    by_hand = dataclasses.replace(held, sweep_margin=math.nan, closed_loop_clearance=None,
                                  notes=[])
    out = hold_in_closed_loop(*args, by_hand)
    assert out is by_hand and out.notes == []
    assert out.closed_loop_clearance == pytest.approx(held.closed_loop_clearance, abs=1e-12)


def _crossing() -> Scenario:
    """thesis-reconfiguration with a low cylinder crossing the path downwards at 0.5 m/s from
    (6, 5.25): where it is when the formation passes x = 6 depends on the start time."""
    data = load_scenario("thesis-reconfiguration").model_dump(mode="json")
    data["obstacles"][0].update(center=[6.0, 5.25], velocity=[0.0, -0.5])
    return Scenario.model_validate(data)


def test_the_closed_loop_check_runs_from_the_start_time() -> None:
    """The check rolls out from t0 (default 0): its clearance is the rollout's from that start,
    and it differs between starts (measured 0.166, 0.096, 0.054 m for t0 = 0, 1, 3 s)."""
    sc = _crossing()
    team, world = sc.build_team(), sc.build_world()
    q0, v = sc.q0_array(), sc.command_velocity()
    seen = []
    for t0 in (None, 1.0, 3.0):
        start = 0.0 if t0 is None else t0
        rigid = plan_reconfiguration(team, q0, world, v, 20.0, t0=start, closed_loop=False)
        kw = {} if t0 is None else {"t0": t0}
        held = hold_in_closed_loop(team, q0, world, v, 20.0, rigid, **kw)
        roll = ReconfigurationRollout(team, world, v, 20.0, t0=start)
        expected = roll.check(q0, held.Y_d, 0.05)
        assert expected.ok
        assert held.closed_loop_clearance == pytest.approx(expected.clearance, abs=1e-12)
        seen.append(held.closed_loop_clearance)
    assert min(abs(a - b) for a, b in [(seen[0], seen[1]), (seen[1], seen[2]),
                                       (seen[0], seen[2])]) > 1e-2


GO_ROUND = r"; go round as a whole \(strategy 'offset' or 'potential'\)"


def _swinging_refusal(rigid_margin: float, margin: float) -> str:
    """hold_in_closed_loop's refusal of _swinging's rigid plan swept with ``rigid_margin``."""
    sc = _swinging()
    team, world = sc.build_team(), sc.build_world()
    args = (team, sc.q0_array(), world, sc.command_velocity(), sc.duration)
    rigid = plan_reconfiguration(*args, margin=rigid_margin, closed_loop=False)
    with pytest.raises(InfeasibleError) as err:
        hold_in_closed_loop(*args, rigid, margin=margin)
    return str(err.value)


def test_a_re_plan_the_sweep_cannot_find_ends_the_search_and_is_said() -> None:
    """_swinging with a 0.23 m margin: the rigid plan and the one raised by 0.01 m fail in
    closed loop (the swinging platform comes to 0.166 m of its neighbour), at +0.02 m robot 2
    must move and no target clears: the refusal says both, and the way out once."""
    text = _swinging_refusal(rigid_margin=0.23, margin=0.23)
    m = re.fullmatch(
        r"the reconfiguration the rigid sweep admits \(no robot moving\) does not keep the margin "
        r"0\.23 m in closed loop: robot 2's platform to robot 3's platform comes to (0\.\d{4}) m "
        r"at t = \d+\.\d\d s, nor with the sweep margin raised by 0\.01 m \(best (0\.\d{4}) m\)"
        r"; with the sweep margin raised by 0\.02 m: robot 2 must move, but no target Y_2\^d on "
        r"its arm circle \(\|Y\| <= \d\.\d{3} m for X >= mu = 0\.3 m\) clears the obstacles by "
        r"0\.25 m without driving its platform into another" + GO_ROUND, text)
    assert m is not None, text
    assert float(m[1]) <= float(m[2]) < 0.23


def test_a_plan_swept_with_the_largest_raise_is_refused_without_re_plans() -> None:
    """A rigid plan swept with margin + 0.08 m (the largest raise) that fails in closed loop:
    nothing more is tried, and the refusal says no raise."""
    text = _swinging_refusal(rigid_margin=0.13, margin=0.05)
    assert re.fullmatch(
        r"the reconfiguration the rigid sweep admits \(no robot moving\) does not keep the margin "
        r"0\.05 m in closed loop: robot 2's platform to obstacle 1 comes to 0\.0\d{3} m at "
        r"t = \d+\.\d\d s" + GO_ROUND, text), text


def test_a_singular_start_fails_every_plan_without_a_clearance() -> None:
    """Robot 1's arm straight ahead of its platform (X_1 = 0): every plan tried fails at the
    start with no clearance to report, and the refusal says so."""
    sc = load_scenario("thesis-reconfiguration")
    team, world = sc.build_team(), sc.build_world()
    q = sc.q0_array().copy()
    q[3] = math.pi / 2 - math.atan2(team.l2[0] * math.sin(q[4]),
                                    team.l1[0] + team.l2[0] * math.cos(q[4]))
    assert abs(arm_points(team, q)[0, 0]) < 1e-12
    args = (team, q, world, sc.command_velocity(), sc.duration)
    rigid = plan_reconfiguration(*args, closed_loop=False)
    with pytest.raises(InfeasibleError) as err:
        hold_in_closed_loop(*args, rigid)
    assert re.fullmatch(
        r"the reconfiguration the rigid sweep admits \(robot 1 to Y\^d = [-\d.]+ m\) does not "
        r"keep the margin 0\.05 m in closed loop: a singular arm \(\|X_i\| < x_tol\) at "
        r"t = 0\.00 s, nor with the sweep margin raised by 0\.01, 0\.02, 0\.04, 0\.08 m "
        r"\(none with a finite clearance\)" + GO_ROUND, str(err.value)), str(err.value)
