"""The guided MPC's comparisons spread over control steps (MpcController._compare).

A candidate solved only for comparison runs in phases, one per control step: its reference,
rollout and clearance rows; its linearisation; its QP set up in OSQP (matrix update,
factorisation); its ADMM iterations, ``alternative_phase_iterations`` at a time, and its score.
So a step carries the active candidate's whole solve plus at most one phase of one comparison,
which bounds the step time (issue #11). A switch that
a comparison wins applies the active candidate's plan (solved in that step) once; the next step
solves the new route in full and applies it.
"""

from __future__ import annotations

import math
from collections import defaultdict
from typing import Any

import numpy as np
import pytest

from npd_mpc.mpc.clearance import ClearanceModel
from npd_mpc.mpc.controller import MpcController, build_mpc_controller
from npd_mpc.mpc.osqp_ import OsqpBackend
from npd_mpc.scenario import Scenario, load_scenario
from npd_mpc.simulate import simulate


def _scenario(tall: bool = False) -> Scenario:
    """bench-standard; ``tall``: its obstacle replaced by a tall cylinder on the line (the
    object must pass it on the left or the right: both detours stay candidates)."""
    sc = load_scenario("bench-standard")
    # the largest wall-time budget (1 s a QP): a loaded machine does not change the outcome
    sc = sc.model_copy(update={"strategy": sc.strategy.model_copy(update={"qp_budget": 10.0})})
    if not tall:
        return sc
    data = sc.model_dump(mode="json", exclude_none=True)
    data["obstacles"] = [{"shape": "cylinder", "center": [4.0, 0.0], "radius": 0.4,
                          "height": 2.0}]
    return Scenario.model_validate(data)


class _Spy:
    """Records, per control call, which backend did which phase of work."""

    def __init__(self, monkeypatch, ctrl: MpcController, before=None) -> None:
        self.ctrl, self.before = ctrl, before
        # the objects themselves are kept (not only their ids, which Python reuses once an
        # object is freed, as a dropped candidate's are)
        self.calls: list[list[tuple[Any, str]]] = []
        self.owner: dict[int, tuple[Any, Any]] = {}  # id(clearance model) -> (it, its backend)
        self.times: list[float] = []
        self.predictions: list[Any] = []
        self.active: list[str] = []
        events: list[tuple[Any, str]] = []
        self._events = events
        rows, load, iterate = ClearanceModel.rows, OsqpBackend._load, OsqpBackend._iterate
        run = OsqpBackend._run
        #: each phase of a comparison's iterations: (backend, ADMM iterations, OSQP status)
        self.admm: list[list[tuple[Any, int, str]]] = []
        admm: list[tuple[Any, int, str]] = []
        self._admm = admm
        replan = MpcController._replan
        quiet = {"on": False}  # a guidance re-plan's warm-up solves are timed apart

        def spy_replan(c, *a, **k):
            quiet["on"] = True
            try:
                return replan(c, *a, **k)
            finally:
                quiet["on"] = False

        def note(who: Any, what: str) -> None:
            if not quiet["on"]:
                events.append((who, what))

        def spy_rows(cm, *a, **k):
            note(cm, "rows")
            return rows(cm, *a, **k)

        def spy_load(b, *a, **k):
            note(b, "load")
            return load(b, *a, **k)

        def spy_iterate(b, *a, **k):
            note(b, "iterate")
            return iterate(b, *a, **k)

        def spy_run(b):
            out = run(b)
            if b.phase_iterations and not b.retry and not quiet["on"]:  # a comparison's phase
                note(b, "admm")
                admm.append((b, out[1], out[0]))
            return out

        monkeypatch.setattr(MpcController, "_replan", spy_replan)

        monkeypatch.setattr(ClearanceModel, "rows", spy_rows)
        monkeypatch.setattr(OsqpBackend, "_load", spy_load)
        monkeypatch.setattr(OsqpBackend, "_iterate", spy_iterate)
        monkeypatch.setattr(OsqpBackend, "_run", spy_run)

    def reset(self, t0, q0) -> None:
        self.ctrl.reset(t0, q0)

    def __call__(self, t, q):
        if self.before is not None:
            self.before(len(self.calls))
        self._events.clear()
        self._admm.clear()
        u = self.ctrl(t, q)
        self.admm.append(list(self._admm))
        for c in self.ctrl.candidates:
            self.owner[id(c.backend.clearance)] = (c.backend.clearance, c.backend)
        self.calls.append(list(self._events))
        self.times.append(t)
        self.predictions.append(self.ctrl.prediction)
        self.active.append(self.ctrl.active.label if self.ctrl.active is not None else "")
        return u

    def __getattr__(self, name):
        return getattr(self.ctrl, name)

    def work(self, k: int) -> dict[int, list[str]]:
        """Call k's phases per backend."""
        out: dict[int, list[str]] = defaultdict(list)
        for who, what in self.calls[k]:
            backend = self.owner[id(who)][1] if id(who) in self.owner else who
            out[id(backend)].append(what)
        return out


def _run(sc: Scenario, ctrl, duration: float):
    team = sc.build_team()
    world = sc.build_world(team)
    return simulate(team, sc.q0_array(), ctrl, duration, dt=sc.dt,
                    control_period=sc.control_period, world=world)


@pytest.mark.parametrize("tall, wait", [(False, None), (True, None), (True, (1, 1))])
def test_a_step_carries_one_whole_solve_and_at_most_one_comparison_phase(monkeypatch, tall,
                                                                          wait) -> None:
    """``wait`` = (comparison_wait_iterations, comparison_max_wait): with (1, 1) every step
    whose active QP took more than one iteration makes the comparisons wait, one step in a row
    at most; a step that waited carries no comparison phase, and the others carry them in
    order. (With None, the scenario's own: only a hard QP makes them wait.)"""
    sc = _scenario(tall)
    if wait is not None:
        sc = sc.with_settings({"comparison_wait_iterations": wait[0],
                               "comparison_max_wait": wait[1]})
    spy = _Spy(monkeypatch, build_mpc_controller(sc, "osqp"))
    res = _run(sc, spy, 6.0)
    assert res.status == "completed"
    st = sc.strategy
    waited = [bool(r["comparisons_waited"]) for r in res.info]
    if wait is not None:
        runs = "".join("w" if w else "." for w in waited).split(".")
        assert sum(waited) >= 10 and max(len(r) for r in runs) == wait[1], runs
    else:
        assert not any(w for w, r in zip(waited, res.info)
                       if r["iterations"] <= st.comparison_wait_iterations)
    chunk, cap = st.alternative_phase_iterations, st.alternative_max_iter
    whole = ["rows", "load", "iterate"]
    started: dict[int, int] = {}
    loaded: dict[int, int] = {}
    done: dict[int, int] = {}  # ADMM iterations so far
    finished = split = 0
    step = -1  # the steps in which the comparisons advanced (not those where they waited)
    for k, info in enumerate(res.info):
        work = spy.work(k)
        full = [b for b, w in work.items() if w == whole]
        parts = {b: w for b, w in work.items() if w != whole}
        assert len(parts) <= 1 and all(len(w) == 1 for w in parts.values()), (k, work)
        if len(full) > 1:  # every candidate solved: the active one was not usable
            assert info["candidates_solved"] == len(full) and not parts
        if info["comparisons_waited"]:  # the active QP was hard: no comparison phase
            assert not parts and info["candidates_solved"] == len(full), (k, work)
            assert info["iterations"] > st.comparison_wait_iterations
            continue
        step += 1
        counted = info["candidates_solved"] - len(full)
        for b, (what,) in parts.items():
            if what == "rows":
                started[b], done[b] = step, 0
                assert counted == 0
            elif what == "load":  # the linearisation in the step between
                assert started.get(b) == step - 2 and counted == 0
                loaded[b] = step
            else:  # iterations, at most ``chunk`` a step, up to the cap
                ((its, raw),) = [(n, r) for who, n, r in spy.admm[k] if id(who) == b]
                assert loaded[b] == step - 1 - done[b] // chunk
                assert its <= chunk and done[b] + its <= cap
                done[b] += its
                stopped = raw in ("maximum iterations reached", "solved inaccurate")
                # it goes on only when a phase's iterations, not convergence, stopped it
                assert bool(counted) == (done[b] == cap or not stopped or its < chunk), (k, raw)
                if counted:
                    split += done[b] > chunk
                    finished += 1
                    del started[b], loaded[b]
    # the bench's detours are compared all along (comparisons that wait take longer, and a
    # re-plan every second restarts one that has not finished)
    assert finished >= (5 if wait is None else 1), finished
    # and at least one comparison's iterations took several steps
    assert split >= (1 if wait is None else 0), split


def test_a_switch_won_by_a_comparison_applies_at_the_next_solve(monkeypatch) -> None:
    """A tall cylinder on the line, so that both detours stay candidates. From call 2 the
    active route's score is made 100 s worse (early: a comparison takes six steps, and the
    detours retire once the cylinder is passed): the next comparisons win, and once
    ``switch_confirm`` of them have, the controller switches. In that step the
    old route's plan (solved then) is applied and recorded; the next step solves the new route
    and applies its fresh plan; the route log records the switch then, with its reason."""
    orig = MpcController._score
    state: dict[str, Any] = {"n": 0, "victim": None}

    def score(self, c, res, ref):
        value = orig(self, c, res, ref)
        if state["n"] >= 2 and self.active is not None:
            state["victim"] = state["victim"] or self.active.label
            if c.label == state["victim"]:
                value += 100.0
        return value

    monkeypatch.setattr(MpcController, "_score", score)
    sc = _scenario(tall=True)
    ctrl = build_mpc_controller(sc, "osqp")
    spy = _Spy(monkeypatch, ctrl, before=lambda k: state.update(n=k))
    res = _run(sc, spy, 4.0)
    victim = state["victim"]
    assert victim is not None
    k = next(i for i, a in enumerate(spy.active) if i >= 2 and a != victim)
    new = spy.active[k]
    info, pred = res.info[k], spy.predictions[k]
    assert info["mode"] == "plan" and info["route"] == victim == pred.route
    assert math.isclose(pred.t[0], spy.times[k])
    assert np.array_equal(res.u[res.control_steps[k]], pred.u[0])
    nxt = res.info[k + 1]
    assert nxt["route"] == new == spy.predictions[k + 1].route
    assert math.isclose(spy.predictions[k + 1].t[0], spy.times[k + 1])
    switch = next(s for s in ctrl.route_log.switches if s["from"] == victim)
    assert switch["to"] == new and math.isclose(switch["t"], spy.times[k + 1], abs_tol=1e-6)
    assert "faster by" in switch["why"]


def test_comparisons_are_solved_towards_the_same_goal_as_the_active_candidate(monkeypatch) -> None:
    """With a goal, a candidate solved only for comparison gets the step's target like the
    active one (its reference must head for the same goal, or its score compares unlike
    plans): every solve started in a control call receives that call's target."""
    sc = _scenario(tall=True)
    data = sc.model_dump(mode="json", exclude_none=True)
    data["command"] = {"velocity": data["command"]["velocity"], "goal": [9.0, 0.0]}
    sc = Scenario.model_validate(data)
    seen: list[tuple[int, bool, Any]] = []
    calls = {"k": 0}
    orig = MpcController._solve_phases

    def spy(self, c, z, t, target, phased=True):
        seen.append((calls["k"], c is self.active and not phased, target))
        return orig(self, c, z, t, target, phased)

    monkeypatch.setattr(MpcController, "_solve_phases", spy)
    ctrl = build_mpc_controller(sc, "osqp")
    orig_call = ctrl.__call__

    class _Counting:
        def reset(self, t0, q0):
            ctrl.reset(t0, q0)

        def __call__(self, t, q):
            calls["k"] += 1
            return orig_call(t, q)

        def __getattr__(self, name):
            return getattr(ctrl, name)

    _run(sc, _Counting(), 3.0)
    compared = [(k, tg) for k, active, tg in seen if not active]
    assert compared, "no comparison was started"
    per_call: dict[int, list[Any]] = defaultdict(list)
    for k, _, tg in seen:
        per_call[k].append(tg)
    for k, targets in per_call.items():
        assert all(tg is not None for tg in targets), k
        assert all(np.array_equal(tg, targets[0]) for tg in targets), k


def test_when_the_active_candidate_fails_only_fresh_plans_are_applied(monkeypatch) -> None:
    """A tall cylinder on the line (two detours stay candidates). From call 10 on, in every step
    where a comparison finishes usable, the active candidate's solve is made unusable: the step
    then solves the other candidates afresh and applies one of those, never the comparison that
    finished (solved from an earlier state)."""
    orig = MpcController._compare
    state = {"n": 0, "failed": 0}

    def compare(self, due, full, z, t, target):
        finished = orig(self, due, full, z, t, target)
        if state["n"] >= 10 and any(c.usable for c in finished):
            for c in full:
                c.usable = False
            state["failed"] += 1
        return finished

    monkeypatch.setattr(MpcController, "_compare", compare)
    sc = _scenario(tall=True)
    ctrl = build_mpc_controller(sc, "osqp")
    plans = []

    class Counting:
        def reset(self, t0, q0):
            ctrl.reset(t0, q0)

        def __call__(self, t, q):
            u = ctrl(t, q)
            if state["n"] >= 10 and ctrl.info()["mode"] == "plan":
                plans.append((t, ctrl.active.solved_at))
            state["n"] += 1
            return u

        def __getattr__(self, name):
            return getattr(ctrl, name)

    _run(sc, Counting(), 4.0)
    assert state["failed"] >= 2 and len(plans) >= 10
    for t, solved_at in plans:
        assert math.isclose(solved_at, t, abs_tol=1e-9), (t, solved_at)


def test_when_the_active_route_is_withdrawn_one_candidate_gets_the_full_budget(monkeypatch) -> None:
    """A tall cylinder on the line (two detours and the free candidate). At call 3 the active
    route is withdrawn, as a re-plan does when the guidance no longer offers it: that step first
    solves the best-ranked usable candidate (a detour before the free one) with the active
    candidate's budget (step_max_iter and the retry), and the others, if at all, with a
    comparison's (alternative_max_iter, no retry). Before, every remaining candidate was solved
    with a comparison's budget, none with the active one's, and in clutter they could all fail
    at the comparison cap for many steps in a row (safe stops)."""
    state: dict[str, Any] = {"n": 0, "withdrawn": None, "budgets": []}
    schedule, solve = MpcController._schedule, MpcController._solve

    def withdrawing(self):
        if state["n"] == 3 and self.active is not None and len(self.candidates) >= 3:
            state["withdrawn"] = self.active
            self.candidates = [c for c in self.candidates if c is not self.active]
        return schedule(self)

    def recording(self, c, z, t, target):
        solve(self, c, z, t, target)
        if state["n"] == 3 and not self._warming:
            state["budgets"].append((c, c.backend.iteration_cap, c.backend.retry))

    monkeypatch.setattr(MpcController, "_schedule", withdrawing)
    monkeypatch.setattr(MpcController, "_solve", recording)
    sc = _scenario(tall=True)
    ctrl = build_mpc_controller(sc, "osqp")
    spy = _Spy(monkeypatch, ctrl, before=lambda k: state.update(n=k))
    _run(sc, spy, 0.6)
    st = ctrl.settings
    assert state["withdrawn"] is not None
    (first, cap, retry), *rest = state["budgets"]
    assert first is not state["withdrawn"] and first.kind != "free"
    assert (cap, retry) == (st.step_max_iter, True)
    assert all((c, b) == (st.alternative_max_iter, False) for _, c, b in rest)
    # it found a usable plan, so the step solved no other candidate
    assert first.usable and not rest and ctrl.active is not state["withdrawn"]
