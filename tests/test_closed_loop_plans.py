"""Reconfiguration plans that hold in closed loop (issue 12, item 7): the planner's closed-loop
check is the simulated run, a plan it accepts keeps its margin in ``simulate``, and a plan the
rigid sweep admits but the closed loop would break is refused (and the feasibility test says
infeasible, with that reason)."""

from __future__ import annotations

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
