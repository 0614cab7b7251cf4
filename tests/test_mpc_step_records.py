"""What one MPC step decides and records (``MpcController.__call__``), step by step: the safe
stop of a blocked path, the retry of every other candidate when the active one fails, the
fallbacks' counters, the inputs and references each solve is given, the step clock. Each test
states the rule it checks; none compares the controller with its own output."""

from __future__ import annotations

import math
import re
from typing import Any

import numpy as np
import pytest

import npd_mpc.mpc.controller as controller_module
from npd_mpc import families
from npd_mpc.mpc import build_mpc_controller
from npd_mpc.mpc.backend import OK_STATUSES, Subsolution
from npd_mpc.mpc.controller import MpcController
from npd_mpc.mpc.osqp_ import OsqpBackend
from npd_mpc.mpc.problem import MpcProblem
from npd_mpc.mpc.settings import MpcSettings
from npd_mpc.scenario import Scenario, load_scenario, rotate_scenario
from npd_mpc.simulate import simulate

#: OSQP without its wall-clock budget, so that a loaded machine cannot change a step's outcome
UNHURRIED = {"qp_budget": 10.0}


def _with(sc: Scenario, **strategy: Any) -> Scenario:
    return sc.model_copy(update={"strategy": sc.strategy.model_copy(update=strategy)})


class _Recorder:
    """A controller wrapper for ``simulate`` that calls ``before(k)`` ahead of call k (0-based)
    and keeps the MPC's prediction after each call."""

    def __init__(self, ctrl, before=None) -> None:
        self.ctrl, self.before, self.calls = ctrl, before, 0
        self.predictions: list[Any] = []
        self.candidates: list[int] = []  # how many candidates the controller had at each call

    def reset(self, t0, q0) -> None:
        self.ctrl.reset(t0, q0)

    def __call__(self, t, q):
        if self.before is not None:
            self.before(self.calls)
        self.calls += 1
        u = self.ctrl(t, q)
        self.predictions.append(self.ctrl.prediction)
        self.candidates.append(len(self.ctrl.candidates))
        return u

    def __getattr__(self, name):
        return getattr(self.ctrl, name)


def _run(sc: Scenario, ctrl, duration: float | None = None):
    team = sc.build_team()
    return simulate(team, sc.q0_array(), ctrl, sc.duration if duration is None else duration,
                    dt=sc.dt, control_period=sc.control_period, world=sc.build_world(team))


def _fail_when(monkeypatch, flag: dict[str, bool]) -> None:
    """Every OSQP subproblem fails while ``flag["on"]`` (solver failure injection)."""
    orig = OsqpBackend._subproblem

    def sub(self, *args, **kwargs):
        if flag["on"]:
            return Subsolution("failed", None, 0, math.inf, "injected failure")
        return orig(self, *args, **kwargs)

    monkeypatch.setattr(OsqpBackend, "_subproblem", sub)


STOP = (r"path blocked: less than {pct}% of the commanded progress possible for {stall} s up to "
        r"t = (\d+\.\d\d) s \(status (\w+), predicted min clearance ([-\w.]+) m{tail}\)")


@pytest.mark.parametrize("goal", [None, [8.0, 0.0]])
def test_a_blocked_path_is_one_recorded_stop_after_the_stall_time(goal) -> None:
    """The wall (no route round it within reach: one candidate), with the velocity command or a
    goal behind the wall: the run ends with one safe stop, ``stall_time`` after the path was
    first found blocked (not at the first slow step), recorded in the last step's info with the
    reason that names the progress threshold and that no route is within reach."""
    sc = load_scenario("wall")
    if goal is not None:
        data = sc.model_dump(mode="json", exclude_none=True)
        data["command"] = {"velocity": data["command"]["velocity"], "goal": goal}
        sc = Scenario.model_validate(data)
    sc = _with(sc, blocked_progress=0.6, **UNHURRIED)
    s = sc.strategy
    ctrl = build_mpc_controller(sc, "osqp")
    res = _run(sc, ctrl)
    assert res.status == "stopped" and ctrl.done
    last = res.info[-1]
    assert last["mode"] == "safe_stop"
    assert last["safe_stop_reason"] == ctrl.safe_stop_reason
    assert all("safe_stop_reason" not in r for r in res.info[:-1])
    assert ctrl.fallbacks["safe_stop"] == 1 and ctrl.summary()["safe_stop"] is True
    m = re.fullmatch(STOP.format(pct=60, stall=f"{s.stall_time:g}", tail=", no route within reach"),
                     ctrl.safe_stop_reason)
    assert m is not None, ctrl.safe_stop_reason
    assert float(m[1]) == pytest.approx(last["t"], abs=5e-3)
    assert len(ctrl.candidates) == 1
    assert last["t"] - ctrl._stall_since == pytest.approx(s.stall_time, abs=1e-9)
    for r in res.info:
        assert r["route"] == ctrl.candidates[0].label != ""
        assert r["candidates_solved"] == 1


def test_when_the_active_route_fails_every_other_is_tried_then_the_stop_is_recorded(
        monkeypatch) -> None:
    """bench-standard, guided (several candidates): from call 12 on every solve fails. Before,
    a step solves the active candidate and at most one other; at the first failing call every
    candidate is solved; then the last plan is followed (shifted) for ``max_fallback_steps``
    calls, the team stops, and ``stall_time`` later the stop is recorded — without "no route
    within reach", since routes exist."""
    sc = _with(load_scenario("bench-standard"), max_fallback_steps=3, stall_time=0.5,
               **UNHURRIED)
    s = sc.strategy
    flag = {"on": False}
    _fail_when(monkeypatch, flag)
    first = 12
    rec = _Recorder(build_mpc_controller(sc, "osqp"),
                    before=lambda k: flag.update(on=k >= first))
    res = _run(sc, rec, duration=4.0)
    ctrl, info = rec.ctrl, res.info
    n = rec.candidates
    assert min(n) >= 2 and res.status == "stopped"
    assert [r["mode"] for r in info[:first]] == ["plan"] * first
    assert all(r["status"] in OK_STATUSES for r in info[:first])
    assert any(r["candidates_solved"] < m for r, m in zip(info[:first], n))
    assert info[first]["candidates_solved"] == n[first]
    modes = [r["mode"] for r in info[first:]]
    k = s.max_fallback_steps
    assert modes[:k] == ["shifted_plan"] * k and set(modes[k:]) == {"safe_stop"}
    assert ctrl.failures == {"failed": len(info) - first}
    assert ctrl.fallbacks == {"shifted_plan": k, "safe_stop": len(modes) - k + 1}
    active = info[first - 1]["route"]
    assert active and all(r["route"] == active for r in info[first:])
    # the first shifted step applies the last plan's input of the stage containing t
    plan = rec.predictions[first - 1]
    t = info[first]["t"]
    stage = int(np.flatnonzero(plan.t[:-1] <= t + 1e-9)[-1])
    assert stage >= 1
    assert np.array_equal(res.u[res.control_steps[first]], plan.u[stage])
    m = re.fullmatch(STOP.format(pct=round(100 * s.blocked_progress), stall="0.5", tail=""),
                     ctrl.safe_stop_reason)
    assert m is not None, ctrl.safe_stop_reason
    assert m[2] == "failed"
    assert info[-1]["safe_stop_reason"] == ctrl.safe_stop_reason


@pytest.mark.parametrize("goal", [False, True])
def test_a_single_candidate_failing_from_the_start_stops_without_a_route(monkeypatch,
                                                                          goal: bool) -> None:
    """Plain MPC (one candidate), every solve fails from the first: no plan to follow, so every
    step is a safe stop with zero input, no route is active, and the stop is recorded after
    ``stall_time`` — also with a goal far away (standing still is not arriving)."""
    sc = load_scenario("bench-standard")
    if goal:
        data = sc.model_dump(mode="json", exclude_none=True)
        data["command"] = {"velocity": data["command"]["velocity"], "goal": [20.0, 0.0]}
        sc = Scenario.model_validate(data)
    sc = _with(sc, guided=False, stall_time=0.3, **UNHURRIED)
    _fail_when(monkeypatch, {"on": True})
    ctrl = build_mpc_controller(sc, "osqp")
    res = _run(sc, ctrl, duration=1.0)
    assert res.status == "stopped"
    assert {r["mode"] for r in res.info} == {"safe_stop"}
    assert np.all(res.u[res.control_steps] == 0.0)
    assert all(r["route"] == "" for r in res.info)
    assert ctrl.failures == {"failed": len(res.info)}
    assert ctrl.safe_stop_reason.startswith("path blocked")


def test_the_free_candidate_is_given_the_applied_input_the_target_and_its_direction(
        monkeypatch) -> None:
    """Plain MPC with two waypoints at a right angle: every solve's reference is built from the
    input applied at the previous call (the rate penalty's u_prev), the waypoint being
    approached, and a heading pointing at it whenever it is more than 0.5 m away."""
    bench = load_scenario("bench-standard")
    probe = build_mpc_controller(bench, "osqp")
    probe.reset(0.0, bench.q0_array())
    x0, y0 = (float(v) for v in probe.model.z_from_q(bench.q0_array())[:2])
    base = bench.model_dump(mode="json", exclude_none=True)
    base["obstacles"] = []
    base["command"] = {"velocity": [0.7, 0.0],
                       "waypoints": [[x0 + 1.5, y0], [x0 + 1.5, y0 + 1.5]]}
    sc = _with(Scenario.model_validate(base), guided=False, **UNHURRIED)
    seen: list[tuple[np.ndarray, Any, Any, Any]] = []
    orig = MpcProblem.reference

    def spy(self, z, velocity, u_prev=None, goal=None, heading=None, *args, **kwargs):
        seen.append((np.array(z), None if u_prev is None else np.array(u_prev),
                     None if goal is None else np.array(goal), heading))
        return orig(self, z, velocity, u_prev, goal, heading, *args, **kwargs)

    monkeypatch.setattr(MpcProblem, "reference", spy)
    ctrl = build_mpc_controller(sc, "osqp")
    res = _run(sc, ctrl, duration=4.0)
    assert len(seen) >= len(res.info) >= 10
    calls = seen[-len(res.info):]
    wps = np.array(sc.command.waypoints)
    prev = np.zeros(ctrl.team.n_u)
    reached_second = False
    for k, (z, u_prev, goal, heading) in enumerate(calls):
        assert u_prev is not None and np.array_equal(u_prev, prev), k
        prev = res.u[res.control_steps[k]]
        assert goal is not None and min(np.hypot(*(goal - w)) for w in wps) < 1e-12
        reached_second |= bool(np.hypot(*(goal - wps[1])) < 1e-12)
        d = goal - z[:2]
        if np.hypot(*d) > 0.5:
            assert heading == pytest.approx(math.atan2(d[1], d[0]), abs=1e-12), k
    assert reached_second
    assert np.hypot(*(calls[0][2] - wps[0])) < 1e-12  # the first waypoint is approached first


def test_a_controller_called_before_reset_resets_at_that_call() -> None:
    """Called without reset, the controller resets itself at (t, q) of the call: its first
    input is that of a controller reset at (t, q) explicitly."""
    sc = _with(load_scenario("bench-standard"), **UNHURRIED)
    q0 = sc.q0_array()
    lazy = build_mpc_controller(sc, "osqp")
    u_lazy = lazy(0.7, q0)
    explicit = build_mpc_controller(sc, "osqp")
    explicit.reset(0.7, q0)
    u = explicit(0.7, q0)
    assert np.array_equal(u_lazy, u) and np.any(u != 0.0)
    assert lazy.route_log.to_dict() == explicit.route_log.to_dict()


def test_the_step_time_is_the_controller_clock_in_ms(monkeypatch) -> None:
    """``solve_ms`` is 1000 x the controller's clock difference over the step: with a clock
    that ticks 1 ms per reading, a whole number of ms; ``solve_cpu_ms`` is the same window on
    the thread's CPU clock (read once at each end: one 0.25 ms tick), and the run summary's
    ``solve_cpu_time_ms`` its statistics."""
    class Clock:
        now = 100.0004  # [s] not a whole number of ms: only a difference of readings is
        cpu = 7.0001  # [s]

        @classmethod
        def perf_counter(cls) -> float:
            cls.now += 1e-3
            return cls.now

        @classmethod
        def thread_time(cls) -> float:
            cls.cpu += 2.5e-4
            return cls.cpu

    monkeypatch.setattr(controller_module, "time", Clock)
    sc = _with(load_scenario("bench-standard"), **UNHURRIED)
    ctrl = build_mpc_controller(sc, "osqp")
    res = _run(sc, ctrl, duration=0.5)
    for r in res.info:
        assert r["solve_ms"] >= 1.0 and r["solve_ms"] == pytest.approx(round(r["solve_ms"]),
                                                                      abs=1e-6)
        assert r["solve_cpu_ms"] == pytest.approx(0.25, abs=1e-9)  # [ms]
    cpu = ctrl.summary()["solve_cpu_time_ms"]
    assert cpu == pytest.approx({"median": 0.25, "p95": 0.25, "max": 0.25}, abs=1e-9)


def test_the_cpu_step_time_is_within_the_wall_step_time() -> None:
    """A thread cannot use more CPU time than the wall time that passes (both clocks read
    round the same window; 0.05 ms allows for the two readings' order and resolution)."""
    sc = _with(load_scenario("bench-standard"), **UNHURRIED)
    ctrl = build_mpc_controller(sc, "osqp")
    res = _run(sc, ctrl, duration=0.3)
    assert res.info
    for r in res.info:
        assert 0.0 < r["solve_cpu_ms"] <= r["solve_ms"] + 0.05  # [ms]


def test_the_guidance_re_plans_every_replan_period() -> None:
    """Guided, 3 s at replan_period = 1 s: the routes are planned at the reset and at t = 1 and
    2 s, three plans."""
    sc = _with(load_scenario("bench-standard"), replan_period=1.0, **UNHURRIED)
    ctrl = build_mpc_controller(sc, "osqp")
    _run(sc, ctrl, duration=3.0)
    assert ctrl.summary()["guidance_time_ms"]["plans"] == 3


def test_travel_along_y_is_not_taken_for_a_stall() -> None:
    """bench-standard without obstacles, turned by 90 degrees (the team travels along +y): the
    MPC's measured speed is that of the object (u_x, u_y), so nothing is taken for a stall."""
    data = load_scenario("bench-standard").model_dump(mode="json", exclude_none=True)
    data["obstacles"] = []  # nothing to avoid: the robots' mode inputs u^r stay near zero
    sc = _with(rotate_scenario(Scenario.model_validate(data), math.pi / 2), stall_time=1.0,
               **UNHURRIED)
    ctrl = build_mpc_controller(sc, "osqp")
    res = _run(sc, ctrl, duration=4.0)
    assert res.status == "completed" and not ctrl.done
    assert ctrl.fallbacks["safe_stop"] == 0 and ctrl.safe_stop_reason in (None, "")
    y = res.u[res.control_steps, 1]
    assert np.median(y) > 0.5 * np.hypot(*sc.command_velocity())


def test_a_step_records_the_plan_it_applies_also_when_it_switches(monkeypatch) -> None:
    """bench-standard, guided: from call 8 on the active route's solves are declared unusable,
    so the controller switches. At every planning step the recorded solve (route, predicted
    clearance, cost) is the one of the applied plan, the switching step included."""
    orig = MpcController._solve_phases
    victim: dict[str, str] = {}
    calls = {"n": 0}

    def unusable(self, c, z, t, target, phased=True):
        yield from orig(self, c, z, t, target, phased)
        if calls["n"] >= 8 and self.active is not None:
            victim.setdefault("label", self.active.label)
            if c.label == victim["label"]:
                c.usable, c.score = False, math.inf

    monkeypatch.setattr(MpcController, "_solve_phases", unusable)
    sc = _with(load_scenario("bench-standard"), **UNHURRIED)
    rec = _Recorder(build_mpc_controller(sc, "osqp"), before=lambda k: calls.update(n=k))
    res = _run(sc, rec, duration=2.0)
    routes = [r["route"] for r in res.info]
    assert victim and routes[7] == victim["label"] and routes[8] != victim["label"]
    for r, p in zip(res.info, rec.predictions):
        if r["mode"] == "plan":
            assert r["route"] == p.route
            assert r["min_predicted_clearance"] == pytest.approx(p.min_clearance, abs=1e-12)
            # the pairs named lazily from the plan's rows: sorted, distinct, platform pairs
            # (the robots are within the cut-off of each other from the start)
            assert p.active_pairs == sorted(set(p.active_pairs))
            assert "platform0-platform1" in p.active_pairs


def test_usable_looking_plans_all_refused_count_as_blocked_and_the_retry_keeps_the_goal(
        monkeypatch) -> None:
    """bench-standard, guided, with a goal ahead: from call 8 on every candidate's plan is
    declared unusable after a solve that succeeded (as a route that makes too little progress
    is): each such call solves every candidate again, giving the free candidate the goal, and is
    counted as a "blocked" failure."""
    orig = MpcController._solve_phases
    calls = {"n": 0}

    def unusable(self, c, z, t, target, phased=True):
        yield from orig(self, c, z, t, target, phased)
        if calls["n"] >= 8:
            c.usable, c.score = False, math.inf

    goals: list[Any] = []
    ref = MpcProblem.reference

    def spy(self, z, velocity, u_prev=None, goal=None, heading=None, *args, **kwargs):
        goals.append(goal)
        return ref(self, z, velocity, u_prev, goal, heading, *args, **kwargs)

    monkeypatch.setattr(MpcController, "_solve_phases", unusable)
    monkeypatch.setattr(MpcProblem, "reference", spy)
    data = load_scenario("bench-standard").model_dump(mode="json", exclude_none=True)
    data["command"] = {"velocity": data["command"]["velocity"], "goal": [8.0, 0.0]}
    sc = _with(Scenario.model_validate(data), max_fallback_steps=2, **UNHURRIED)
    rec = _Recorder(build_mpc_controller(sc, "osqp"), before=lambda k: calls.update(n=k))
    res = _run(sc, rec, duration=2.0)
    ctrl = rec.ctrl
    assert {c.kind for c in ctrl.candidates} >= {"free", "detour"}
    failing = res.info[8:]
    assert failing and all(r["status"] in OK_STATUSES for r in failing)
    assert [r["candidates_solved"] for r in failing] == rec.candidates[8:]
    assert ctrl.failures == {"blocked": len(failing)}
    assert goals and all(g is not None for g in goals)  # the free candidate was solved, with it


def test_an_alternative_better_by_less_than_the_switch_margin_does_not_take_over(
        monkeypatch) -> None:
    """bench-standard, guided: every alternative compared with the active route is made to
    arrive 0.5 x switch_margin earlier than it — not enough to switch (hysteresis), so the
    route applied never changes."""
    orig = MpcController._solve_phases

    def slightly_better(self, c, z, t, target, phased=True):
        yield from orig(self, c, z, t, target, phased)
        act = self.active
        if act is not None and c is not act and c.kind != "free" and c.usable and act.usable:
            c.score = act.score - 0.5 * self.settings.switch_margin

    monkeypatch.setattr(MpcController, "_solve_phases", slightly_better)
    sc = _with(load_scenario("bench-standard"), **UNHURRIED)
    ctrl = build_mpc_controller(sc, "osqp")
    res = _run(sc, ctrl, duration=3.0)
    assert any(r["candidates_solved"] >= 2 for r in res.info)  # alternatives were compared
    assert len({r["route"] for r in res.info}) == 1
    assert ctrl.summary()["mpc_route"]["switches"] == []


def test_with_no_usable_plan_the_stall_check_reads_the_active_routes_speed(monkeypatch) -> None:
    """bench-standard, guided: the first candidate's route is made unusable from call 6 (the
    controller switches to another), every route from call 10; the first candidate's reference
    is made to stand still, the others from their stage 1 on. With no usable plan the stall check
    reads the commanded speed of the active route at stage 0, which moves: the team stands, and
    the stop is recorded after stall_time."""
    orig = MpcController._solve_phases
    calls = {"n": 0}

    def patched(self, c, z, t, target, phased=True):
        yield from orig(self, c, z, t, target, phased)
        first = self.candidates[0]
        if calls["n"] >= 10 or (calls["n"] >= 6 and c is first):
            c.usable, c.score = False, math.inf
        if c is first and c is not self.active and c.ref is not None:
            c.ref.v_ref = np.zeros_like(c.ref.v_ref)
        elif calls["n"] >= 10 and c.ref is not None:  # only stage 0's commanded speed is read
            c.ref.v_ref[1:] = 0.0

    monkeypatch.setattr(MpcController, "_solve_phases", patched)
    sc = _with(load_scenario("bench-standard"), max_fallback_steps=2, stall_time=0.3,
               **UNHURRIED)
    rec = _Recorder(build_mpc_controller(sc, "osqp"), before=lambda k: calls.update(n=k))
    res = _run(sc, rec, duration=3.0)
    ctrl = rec.ctrl
    assert res.info[5]["route"] == ctrl.candidates[0].label != res.info[9]["route"]
    assert ctrl.active is not ctrl.candidates[0]
    assert res.status == "stopped" and ctrl.safe_stop_reason.startswith("path blocked")


def test_a_switch_chosen_among_fresh_solves_is_applied_at_once(monkeypatch) -> None:
    """bench-standard, guided, ``switch_confirm = 1``: at call 8 every candidate's plan is made
    unusable (a fallback step); at call 9 every candidate is solved afresh (the active one was
    not usable), the active one is usable again but scored far worse, so another is chosen.
    That choice was solved in this very step: its plan is applied now (a switch is deferred only
    when it was won by a comparison that started in an earlier step), and the step records it."""
    orig = MpcController._solve_phases
    state = {"k": -1, "victim": ""}

    def rigged(self, c, z, t, target, phased=True):
        yield from orig(self, c, z, t, target, phased)
        if state["k"] == 8:
            c.usable, c.score = False, math.inf
        elif state["k"] == 9 and c.label == state["victim"]:
            c.score += 1e3  # usable, but far behind every other candidate

    def before(k):
        state["k"] = k
        if k == 8:
            state["victim"] = rec.ctrl.active.label

    monkeypatch.setattr(MpcController, "_solve_phases", rigged)
    sc = _with(load_scenario("bench-standard"), switch_confirm=1, **UNHURRIED)
    rec = _Recorder(build_mpc_controller(sc, "osqp"), before=before)
    res = _run(sc, rec, duration=1.2)
    info = res.info
    assert state["victim"] and info[8]["mode"] != "plan"
    assert info[9]["candidates_solved"] == len(rec.ctrl.candidates) > 1
    assert info[9]["mode"] == "plan" and info[9]["route"] != state["victim"]
    assert rec.predictions[9].route == info[9]["route"]


def test_the_first_step_starts_from_a_converged_plan() -> None:
    """The first plan (outside the control steps) runs up to ``warm_up_iterations`` SQP
    iterations per candidate, so the first closed-loop step's QP is a warm one: on a generated
    small-hole scenario (seed 7, index 4; guided, several candidates) the first step takes a few
    ADMM iterations, against the whole 150-iteration step budget when the warm-up linearises
    once (the real-time iteration started from a first linearisation)."""
    sc = Scenario.model_validate(families.generate("small-hole", 7, 4).data)
    team = sc.build_team()
    world = sc.build_world(team)
    first: dict[int, int] = {}
    default = MpcSettings().warm_up_iterations
    for w in (1, default):
        # qp_budget 10: no wall-time stop, whatever the machine's load
        st = MpcSettings(warm_up_iterations=w, qp_budget=10.0)
        ctrl = MpcController(team, st, world, sc.command_velocity(), solver="osqp")
        ctrl(0.0, sc.q0_array())
        warmed = [c.result.sqp_iterations for c in ctrl.candidates if c.result is not None]
        assert len(warmed) == len(ctrl.candidates) > 1 and max(warmed) <= w
        if w > 1:
            assert max(warmed) > 1  # more than one linearisation before the first step
        first[w] = int(ctrl.results[0]["iterations"])
    assert default == 10
    assert first[1] > 50 and first[10] <= 15, first

