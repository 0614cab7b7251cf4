"""Closed-loop tests of the MPC (issue #5): full-model plant, both backends.

Tolerances: the plant is the full 5N model, the MPC predicts with the reduced model, so the grasp
error stays at integration round-off (bound 1e-9 m); clearances are sampled every plant step,
and runs must stay collision-free with the required margin less 1 mm (the corner cutting between
prediction stages and the RTI linearisation error, both well below 1 mm here).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from npd_mpc.cli import main as cli_main
from npd_mpc.mpc import MpcSettings
from npd_mpc.mpc.backend import Subsolution
from npd_mpc.mpc.controller import MpcController, build_mpc_controller, mode_shares
from npd_mpc.mpc.problem import MpcProblem, arm_x_lower
from npd_mpc.run import run_scenario
from npd_mpc.scenario import load_scenario
from npd_mpc.simulate import simulate

GRASP_TOL = 1e-9  # [m]
CLEARANCE_TOL = 1e-3  # [m]

#: the QPs' wall-time budget at its largest, for tests that assert the exact sequence of step
#: modes: on a loaded machine (or under a mutation tester) a QP stopped by the budget would add
#: a fallback of its own
UNHURRIED = {"qp_budget": 10.0}


@pytest.mark.parametrize("kind", ["mpc-osqp", "mpc-ipopt"])
@pytest.mark.parametrize("name", ["thesis-reconfiguration", "thesis-offset", "four-robots-diagonal"])
def test_thesis_scenarios_are_avoided(name: str, kind: str) -> None:
    sc = load_scenario(name)
    out = run_scenario(sc, kind, figures=False)
    m = out.metrics
    assert m["success"], m["reason"]
    margin = sc.with_strategy(kind).strategy.margin
    assert m["min_clearance"] >= margin - CLEARANCE_TOL
    assert m["max_grasp_error"] <= GRASP_TOL
    assert m["failure_count"] == 0 and not m["safe_stop"]
    st = m["solve_time_ms"]
    assert 0 < st["median"] <= st["p95"] <= st["max"]
    share = m["avoidance_mode_share"]
    assert sum(share.values()) == pytest.approx(1.0)
    if name == "thesis-reconfiguration":
        # a low obstacle under the arms: the platforms move aside with their internal modes
        assert share["rotation"] + share["translation"] > share["lateral"]
    # the object ends near its commanded path end (it was not stopped): measured shortfall
    # <= 1.7e-3 of the commanded travel on all six runs; asserted at 10x (2 %)
    path = out.result.object_path()
    v = sc.command_velocity()
    assert float((path[-1] - path[0]) @ v / np.hypot(*v)) > 0.98 * sc.duration * np.hypot(*v)


def test_bench_standard_within_targets() -> None:
    sc = load_scenario("bench-standard")
    for solver in ("osqp", "ipopt"):
        ctrl = build_mpc_controller(sc, solver)
        team = sc.build_team()
        world = sc.build_world(team)
        res = simulate(team, sc.q0_array(), ctrl, sc.duration, dt=sc.dt,
                       control_period=sc.control_period, world=world)
        assert res.status == "completed"
        assert len(res.control_steps) == 60
        assert res.clearance.min() >= -CLEARANCE_TOL
        assert res.grasp_error.max() <= 4e-11  # measured 3.7e-12 (osqp) / 2.8e-12 m: 10x
        # kept moving: measured 5.994 m of the commanded 6.0; asserted at 10x the shortfall
        assert res.object_path()[-1, 0] - res.object_path()[0, 0] > 5.94


def test_wall_ends_in_a_recorded_safe_stop() -> None:
    sc = load_scenario("wall")
    out = run_scenario(sc, figures=False)
    m = out.metrics
    # ran without contact but did not arrive; the controller's reason is the run's
    assert m["status"] == "stalled" and m["simulator_status"] == "stopped" and not m["success"]
    assert m["safe_stop"] and "blocked" in m["safe_stop_reason"]
    assert m["safe_stop_reason"] in m["reason"]
    assert m["min_clearance"] >= sc.strategy.margin - CLEARANCE_TOL  # stopped in front of it
    assert not m["collided"]
    u = out.result.u
    assert np.all(u[-1] == 0.0)  # the last input is the safe stop


@pytest.mark.parametrize("solver", ["osqp", "ipopt"])
def test_same_scenario_gives_identical_inputs_twice(solver: str) -> None:
    sc = load_scenario("bench-standard")
    team = sc.build_team()
    world = sc.build_world(team)
    runs = []
    for _ in range(2):
        ctrl = build_mpc_controller(sc, solver)
        res = simulate(team, sc.q0_array(), ctrl, 3.5, dt=sc.dt,
                       control_period=sc.control_period, world=world)
        runs.append(res.u)
    assert np.array_equal(runs[0], runs[1])


class _FailingBackend:
    """Wraps a controller's backend so that its subproblems fail on chosen solves (solver
    failure injection), counted from 1 over the control steps' subproblems (the warm-up's,
    outside the steps, are not counted)."""

    def __init__(self, ctrl: MpcController, fail_calls: set[int]) -> None:
        backend = ctrl.backend
        self.ctrl = ctrl
        self.inner = backend
        self.fail_calls = fail_calls
        self.calls = 0
        self._orig = backend._subproblem
        backend._subproblem = self._sub

    def _sub(self, *args, **kwargs):
        if self.ctrl._warming:
            return self._orig(*args, **kwargs)
        self.calls += 1
        if self.calls in self.fail_calls:
            return Subsolution("failed", None, 0, float("inf"), "injected failure")
        return self._orig(*args, **kwargs)


def test_failed_solves_fall_back_then_stop_then_recover() -> None:
    sc = load_scenario("bench-standard")
    team = sc.build_team()
    world = sc.build_world(team)
    # the plain MPC (one candidate): the fallback chain itself (guided: tests/test_mpc_guided.py)
    s = sc.strategy.model_copy(update={"max_fallback_steps": 3, "guided": False, **UNHURRIED})
    ctrl = MpcController(team, s, world, sc.command_velocity(), solver="osqp")
    ctrl.reset(0.0, sc.q0_array())
    # the control steps' subproblems 5..11 fail
    _FailingBackend(ctrl, set(range(5, 12)))
    res = simulate(team, sc.q0_array(), ctrl, 2.0, dt=sc.dt, control_period=sc.control_period,
                   world=world)
    assert res.status == "completed"
    modes = [r["mode"] for r in res.info]
    assert modes[:4] == ["plan"] * 4
    assert modes[4:7] == ["shifted_plan"] * 3
    assert modes[7:11] == ["safe_stop"] * 4
    assert modes[11] == "plan" and ctrl.recoveries == 1
    stop_rows = res.control_steps[7:11]
    assert np.all(res.u[stop_rows] == 0.0)
    summ = ctrl.summary()
    assert summ["failures"] == {"failed": 7}
    assert summ["fallbacks"] == {"shifted_plan": 3, "safe_stop": 4}
    assert res.grasp_error.max() <= GRASP_TOL


def test_every_recovery_from_a_fallback_is_counted() -> None:
    """Two separate failed solves (the 5th and 9th calls), each followed by a good one: two
    fallbacks to the shifted plan, two recoveries."""
    sc = load_scenario("bench-standard")
    team = sc.build_team()
    world = sc.build_world(team)
    s = sc.strategy.model_copy(update={"guided": False, **UNHURRIED})
    ctrl = MpcController(team, s, world, sc.command_velocity(), solver="osqp")
    ctrl.reset(0.0, sc.q0_array())
    _FailingBackend(ctrl, {5, 9})  # the control steps' subproblems 5 and 9
    res = simulate(team, sc.q0_array(), ctrl, 1.5, dt=sc.dt, control_period=sc.control_period,
                   world=world)
    modes = [r["mode"] for r in res.info]
    assert [k for k, m in enumerate(modes) if m != "plan"] == [4, 8]
    assert ctrl.recoveries == 2 and ctrl.summary()["recoveries"] == 2
    assert ctrl.failures == {"failed": 2} and ctrl.fallbacks["shifted_plan"] == 2


def test_controller_info_and_summary_are_json() -> None:
    sc = load_scenario("bench-standard")
    ctrl = build_mpc_controller(sc, "ipopt")
    assert ctrl.name == "mpc-ipopt"
    team = sc.build_team()
    res = simulate(team, sc.q0_array(), ctrl, 0.5, dt=sc.dt, control_period=sc.control_period)
    json.dumps(res.info)
    js = json.loads(json.dumps(ctrl.summary()))
    for key in ("solve_time_ms", "failures", "fallbacks", "avoidance_mode_share"):
        assert key in js
    info = res.info[-1]
    assert info["status"] in ("solved", "inaccurate")
    parts = info["t_clearance_ms"] + info["t_linearise_ms"] + info["t_solve_ms"]
    assert 0 < parts <= info["solve_ms"]  # the step time includes the solve's parts


def test_goal_is_reached_and_run_ends() -> None:
    sc = load_scenario("bench-standard")
    data = sc.model_dump(mode="json", exclude_none=True)
    data["obstacles"] = []
    data["command"]["goal"] = [2.0, 1.0]
    from npd_mpc.scenario import scenario_from_dict

    sc2 = scenario_from_dict(data)
    ctrl = build_mpc_controller(sc2, "osqp")
    team = sc2.build_team()
    res = simulate(team, sc2.q0_array(), ctrl, 6.0, dt=sc2.dt, control_period=sc2.control_period)
    assert res.status == "stopped"  # the controller finished at the goal
    assert np.hypot(*(res.object_path()[-1] - [2.0, 1.0])) < sc2.strategy.goal_tolerance


def test_mode_shares() -> None:
    u = np.zeros((2, 8))
    u[0, 1] = 1.0  # lateral (command along x)
    u[1, 2] = 1.0  # rotation of robot 0
    u[1, 5] = 2.0  # translation of robot 0
    assert mode_shares(u, np.array([1.0, 0.0]), 3) == pytest.approx(
        {"rotation": 0.25, "translation": 0.5, "lateral": 0.25})


def test_plan_cli_writes_and_checks(tmp_path) -> None:
    out = tmp_path / "plan"
    assert cli_main(["plan", "bench-standard", "--solver", "osqp", "--out", str(out),
                     "--iterations", "15"]) == 0
    summary = json.loads((out / "plan.json").read_text())
    assert summary["ok"] and summary["stages"] == 60
    assert summary["replay_min_clearance"] >= -CLEARANCE_TOL
    assert summary["replay_max_grasp_error"] <= 1e-11  # measured 9.4e-13 m: 10x
    assert summary["max_path_gap"] < 1e-4  # the replay follows the plan
    header = (out / "plan.csv").read_text().splitlines()[0].split(",")
    assert header[:3] == ["t", "pc_x", "pc_y"] and header[-1] == "ut3"
    assert (out / "trajectory.csv").exists()


def test_plan_cli_bad_input_is_one_line(tmp_path, capsys) -> None:
    assert cli_main(["plan", "bench-standard", "--iterations", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--iterations" in err[0]
    assert cli_main(["plan", str(tmp_path / "missing.toml")]) == 2


def test_unknown_solver_is_a_clear_error() -> None:
    from npd_mpc.errors import ConfigurationError

    sc = load_scenario("bench-standard")
    with pytest.raises(ConfigurationError, match="osqp, ipopt"):
        build_mpc_controller(sc, "gurobi")
    assert MpcSettings().backend == "osqp"


def _fast_control(name: str = "bench-standard"):
    """The scenario with a control period half the MPC's prediction step (0.05 vs 0.1 s)."""
    sc = load_scenario(name)
    data = sc.model_dump(mode="json", exclude_none=True)
    data["control_period"] = 0.05
    data["strategy"].update(UNHURRIED)
    from npd_mpc.scenario import scenario_from_dict

    return scenario_from_dict(data, name)


def test_solve_period_holds_the_planned_stage_input() -> None:
    """Default: a solve every prediction step (0.1 s); the call in between applies the plan's
    first-stage input (zero-order hold, as predicted). solve_period = control period solves at
    every call."""
    sc = _fast_control()
    team = sc.build_team()
    world = sc.build_world(team)
    ctrl = build_mpc_controller(sc, "osqp")
    res = simulate(team, sc.q0_array(), ctrl, 2.0, dt=sc.dt, control_period=0.05, world=world)
    modes = [r["mode"] for r in res.info]
    assert modes[0::2] == ["plan"] * 20 and modes[1::2] == ["hold"] * 20
    rows = res.control_steps
    for k in range(1, 40, 2):  # the held input is the one the previous solve applied
        assert np.array_equal(res.u[rows[k]], res.u[rows[k - 1]])
    assert len(ctrl.results) == 20 and ctrl.summary()["mpc_steps"] == 20
    every = MpcController(team, sc.strategy.model_copy(update={"solve_period": 0.05}), world,
                          sc.command_velocity(), solver="osqp")
    res2 = simulate(team, sc.q0_array(), every, 2.0, dt=sc.dt, control_period=0.05, world=world)
    assert all(r["mode"] == "plan" for r in res2.info) and len(every.results) == 40
    assert res.grasp_error.max() <= GRASP_TOL and res.min_clearance > 0.0


def test_a_failed_solve_is_retried_at_the_next_call() -> None:
    sc = _fast_control()
    team = sc.build_team()
    world = sc.build_world(team)
    s = sc.strategy.model_copy(update={"guided": False})
    ctrl = MpcController(team, s, world, sc.command_velocity(), solver="osqp")
    ctrl.reset(0.0, sc.q0_array())
    _FailingBackend(ctrl, {3})  # the control steps' third subproblem
    res = simulate(team, sc.q0_array(), ctrl, 1.0, dt=sc.dt, control_period=0.05, world=world)
    modes = [r["mode"] for r in res.info]
    # solves 1, 2 at calls 0, 2; solve 3 (call 4) fails; call 5 solves again instead of holding
    assert modes[:7] == ["plan", "hold", "plan", "hold", "shifted_plan", "plan", "hold"]


def test_between_solves_the_input_of_the_stage_containing_t_is_held() -> None:
    """solve_period = 3 prediction steps (0.3 s) at a 0.05 s control period: the calls between
    two solves apply the accepted plan's input of the stage that contains t (stage 0 for
    t - t_solve < 0.1 s, stage 1 below 0.2 s, stage 2 below 0.3 s), not its first input again;
    the call at t_solve + 0.3 s solves."""
    sc = _fast_control()
    team = sc.build_team()
    world = sc.build_world(team)
    s = sc.strategy.model_copy(update={"solve_period": 0.3})
    ctrl = MpcController(team, s, world, sc.command_velocity(), solver="osqp")
    ctrl.reset(0.0, sc.q0_array())
    step = ctrl.problem.step  # [s] the prediction step (uniform grid)
    assert step == pytest.approx(0.1)
    q = sc.q0_array()
    plans = []
    for k in range(12):
        t = 0.05 * k
        u = ctrl(t, q)
        mode = ctrl.info()["mode"]
        if mode == "plan":
            plans.append((t, ctrl.prediction.u.copy()))
        else:
            assert mode == "hold", (k, mode)
            t_solve, plan_u = plans[-1]
            stage = int(np.floor((t - t_solve) / step + 1e-9))
            assert np.array_equal(u, plan_u[stage]), (k, stage)
    assert [t for t, _ in plans] == pytest.approx([0.0, 0.3])
    # the plan's stages differ, so holding stage 0 throughout would have been caught
    assert not np.allclose(plans[0][1][0], plans[0][1][2], atol=1e-6)


def test_the_arm_bound_rises_towards_mu_and_never_creeps_down() -> None:
    """The lower bound on |X_i| the plans keep (mu = 0.3 m): for an arm inside the band, its
    |X_i| less 1 mm, rising as the arm moves out, up to mu; never lowered by an arm found just
    under it (the plans press arms against it, and a bound taken afresh from |X_i| each step let
    them creep towards X = 0 by up to 1 mm a step); lowered to |X_i| less 1 mm only for an arm
    found more than X_FLOOR_DIP (5 mm) under it. Exact arithmetic on the given |X|, so 1e-12."""
    from npd_mpc.mpc.controller import X_FLOOR_DIP

    ctrl = build_mpc_controller(load_scenario("bench-standard").with_settings({"mu": 0.3}), "osqp")
    mu = ctrl.settings.mu
    assert mu == pytest.approx(0.3) and X_FLOOR_DIP == pytest.approx(5e-3)
    steps = [  # |X| of three arms, and the bound expected after it
        ([0.20, 0.50, 0.2995], [0.199, mu, 0.2985]),  # inside the band; outside; just inside
        ([0.25, 0.2995, 0.2990], [0.249, mu, 0.2985]),  # risen; a 0.5 mm dip under mu; moving in
        ([0.245, 0.2990, 0.2970], [0.249, mu, 0.2985]),  # all moving in, < 5 mm: it holds
        ([0.245, 0.2900, 0.3100], [0.249, 0.289, mu]),  # 10 mm under: follows; out: mu
        ([0.40, 0.2995, 0.3000], [mu, 0.2985, mu]),  # out: mu; rising back towards mu
    ]
    ctrl._x_floor = None
    for x_abs, expected in steps:
        ctrl._update_x_floor(np.array(x_abs))
        assert ctrl._x_floor == pytest.approx(expected, abs=1e-12), x_abs


def test_offline_plans_and_the_closed_loop_bound_an_arm_by_one_rule() -> None:
    """The first bound the controller takes and the offline plans' (MpcProblem.x_bounds) are
    the same for arms inside the band, at mu, just above it (0.5 mm: the rules differed there,
    the offline one allowing 0.5 mm under mu) and far out (mu = 0.3 m). Exact arithmetic, 1e-12."""
    sc = load_scenario("bench-standard")
    ctrl = build_mpc_controller(sc.with_settings({"mu": 0.3}), "osqp")
    x_abs = np.array([0.2, 0.2995, 0.3, 0.3005, 0.31, 0.8])
    expected = [0.199, 0.2985, 0.3, 0.3, 0.3, 0.3]
    assert arm_x_lower(x_abs, 0.3) == pytest.approx(expected, abs=1e-12)
    ctrl._x_floor = None
    ctrl._update_x_floor(x_abs)
    assert ctrl._x_floor == pytest.approx(expected, abs=1e-12)
    # the offline rule on the bench's start, with mu set 0.5 mm under robot 0's |X_0|
    q0 = sc.q0_array()
    ctrl.reset(0.0, q0)
    assert ctrl.model is not None and ctrl.problem is not None
    z = ctrl.model.z_from_q(q0)
    x0 = np.abs(ctrl.problem.arm_x(z))
    near = ctrl.settings.model_copy(update={"mu": float(x0[0]) - 5e-4})
    lower = MpcProblem(ctrl.model, near).x_bounds(z)[1]
    assert lower[0] == pytest.approx(near.mu, abs=1e-12)
    assert lower == pytest.approx(arm_x_lower(x0, near.mu), abs=1e-12)


def test_an_arm_the_plans_press_against_mu_stays_there_in_closed_loop() -> None:
    """A generated run (small-hole, seed 7, #4: 4 robots, every arm starts outside the band,
    |X_i| >= 0.55 m) whose plans drive an arm to mu = 0.3 m and hold it there: over the whole run
    the plant's |X_i| stays within 1 mm of mu (measured 0.2998 m: the RTI linearisation's
    error). With the bound taken afresh from |X_i| at each step the arm crept to 0.2918 m."""
    from npd_mpc import families
    from npd_mpc.scenario import Scenario

    sc = Scenario.model_validate(families.generate("small-hole", 7, 4).data)
    mu = sc.with_strategy("mpc-osqp").strategy.mu
    out = run_scenario(sc, "mpc-osqp", figures=False)
    x = np.abs(np.asarray(out.result.X))
    assert out.metrics["success"], out.metrics["reason"]
    assert x[0].min() > mu + 0.2  # a start outside the band: its bound is mu throughout
    assert x.min() < mu + 1e-3  # the plans do press an arm against mu
    assert x.min() >= mu - 1e-3


@pytest.mark.parametrize("solver", ["osqp", "ipopt"])
def test_steps_whose_solves_hit_the_wall_time_budget_are_recorded(solver: str) -> None:
    """A solve cut by the wall-time budget (qp_budget) is the one way a run's iterates depend on
    the machine's load: each step records how many of its solves were (``time_stops``), and the run
    how many steps had one (``time_stop_steps``). With a 10 us budget every step's solve is cut
    (the plan before the first step has none); with the largest budget (1 s a QP, against a
    few ms) none is."""
    sc = load_scenario("bench-standard")
    team = sc.build_team()
    world = sc.build_world(team)
    counts = {}
    for budget in (1e-4, 10.0):
        ctrl = MpcController(team, sc.strategy.model_copy(update={"qp_budget": budget}), world,
                             sc.command_velocity(), solver=solver)
        simulate(team, sc.q0_array(), ctrl, 0.5, dt=sc.dt, control_period=0.1, world=world)
        steps = [r for r in ctrl.results if "solve_ms" in r]
        assert len(steps) == 5
        counts[budget] = ([r["time_stops"] for r in steps], ctrl.summary()["time_stop_steps"])
    assert all(k >= 1 for k in counts[1e-4][0]) and counts[1e-4][1] == 5
    assert counts[10.0] == ([0] * 5, 0)
