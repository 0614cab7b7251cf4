"""The MPC never applies a plan that predicts contact (README "MPC", ``mpc/controller.py``
docstring): a solve whose clearance slack exceeds ``max_violation`` counts as failed; the
controller replays the shifted previous plan for at most ``max_fallback_steps`` control steps,
then commands a safe stop (all inputs zero), and records all of it.

Written against the documented per-step records only (``mode`` in plan / shifted_plan /
safe_stop / hold, ``status``, ``slack``; the simulator's ``info`` rows and applied inputs;
``fallbacks`` and ``failures`` counters), so that it holds for any controller that keeps them.
"""

from __future__ import annotations

import numpy as np

from npd_mpc.mpc.controller import build_mpc_controller
from npd_mpc.scenario import load_scenario, scenario_from_dict
from npd_mpc.simulate import simulate


def _overtaking_wall():
    """bench-standard's team commanded at 1 m/s along +x towards a tall wall (2 m high, 30 m wide)
    that comes at it with 3 m/s: faster than the MPC's speed bound u_max = 2 m/s, so from some
    instant on every plan, the best one included, predicts contact (slack of 0.1 .. 0.9 m)."""
    data = load_scenario("bench-standard").model_dump(mode="json", exclude_none=True)
    data["obstacles"] = [{"shape": "box", "center": [8.5, 0.0], "size": [0.4, 30.0],
                          "height": 2.0, "velocity": [-3.0, 0.0]}]
    data["duration"] = 3.2
    data["strategy"]["max_fallback_steps"] = 2
    # the QPs' wall-time budget at its largest: on a loaded machine (or under a mutation
    # tester's trampolines) a QP stopped by it fails before the first rejection and the
    # sequence below starts one step into the fallbacks
    data["strategy"]["qp_budget"] = 10.0
    return scenario_from_dict(data, "overtaking-wall")


def test_a_plan_that_predicts_contact_is_never_applied() -> None:
    sc = _overtaking_wall()
    s = sc.strategy
    team = sc.build_team()
    ctrl = build_mpc_controller(sc, "osqp")
    res = simulate(team, sc.q0_array(), ctrl, sc.duration, dt=sc.dt,
                   control_period=sc.control_period, world=sc.build_world(team))
    assert res.completed, res.reason
    rows = res.info  # one per control step, aligned with res.control_steps
    assert len(rows) == len(res.control_steps)
    modes = [r["mode"] for r in rows]
    rejected = [k for k, r in enumerate(rows)
                if r.get("slack") is not None and r["slack"] > s.max_violation]
    # the scenario discriminates: plans first, then solves whose best plan predicts contact
    assert modes[0] == "plan" and len(rejected) >= 3
    for k, r in enumerate(rows):
        u = res.u[res.control_steps[k]]
        if r["mode"] == "plan":  # every applied plan kept its clearance slack within bounds
            assert r["slack"] is not None and r["slack"] <= s.max_violation, (k, r)
        elif r["mode"] == "safe_stop":
            assert np.all(u == 0.0), (k, u)
        elif r["mode"] == "hold":  # holds the input of the accepted plan before it
            assert k > 0 and modes[k - 1] in ("plan", "hold"), (k, modes[k - 1])
        else:
            assert r["mode"] == "shifted_plan", (k, r["mode"])
    for k in rejected:
        assert modes[k] in ("shifted_plan", "safe_stop"), (k, rows[k])
    # the first rejection falls back to the previous plan, and after max_fallback_steps
    # consecutive rejections the controller stops safely
    first = rejected[0]
    assert modes[first] == "shifted_plan"
    run = rejected[: s.max_fallback_steps + 1]
    assert run == list(range(first, first + s.max_fallback_steps + 1))
    assert modes[run[-1]] == "safe_stop"
    assert ctrl.fallbacks["shifted_plan"] >= 1 and ctrl.fallbacks["safe_stop"] >= 1
    assert sum(ctrl.failures.values()) >= len(rejected)
    # each failed step is counted under its cause: the solver's status when it gave no usable
    # plan, "slack" for a plan predicting more clearance slack than max_violation, else
    # "blocked" (a usable plan that makes too little progress); a stop of a blocked path that
    # ends the run is no failure
    causes = _causes(rows, s.max_violation)
    assert ctrl.failures == causes
    assert causes.get("slack", 0) == len(rejected)


def _causes(rows, max_violation: float) -> dict[str, int]:
    failed = [r for r in rows[:-1] if r["mode"] in ("shifted_plan", "safe_stop")]
    if rows[-1]["mode"] in ("shifted_plan", "safe_stop") and "safe_stop_reason" not in rows[-1]:
        failed.append(rows[-1])
    causes: dict[str, int] = {}
    for r in failed:
        key = r["status"] if r["status"] not in ("solved", "inaccurate") else (
            "slack" if r["slack"] is not None and r["slack"] > max_violation else "blocked")
        causes[key] = causes.get(key, 0) + 1
    return causes


def test_an_inaccurate_plan_that_predicts_contact_is_refused_for_its_slack(monkeypatch) -> None:
    """The same run with every solve reported "inaccurate" (usable, looser tolerance): the plans
    that predict contact are still refused, and counted under their cause, "slack"."""
    import dataclasses

    from npd_mpc.mpc.osqp_ import OsqpBackend

    orig = OsqpBackend._subproblem

    def inaccurate(self, *args, **kwargs):
        sub = orig(self, *args, **kwargs)
        return dataclasses.replace(sub, status="inaccurate") if sub.status == "solved" else sub

    monkeypatch.setattr(OsqpBackend, "_subproblem", inaccurate)
    sc = _overtaking_wall()
    team = sc.build_team()
    ctrl = build_mpc_controller(sc, "osqp")
    res = simulate(team, sc.q0_array(), ctrl, sc.duration, dt=sc.dt,
                   control_period=sc.control_period, world=sc.build_world(team))
    rows = res.info
    assert {r["status"] for r in rows if r["mode"] == "plan"} == {"inaccurate"}
    assert ctrl.failures == _causes(rows, sc.strategy.max_violation)
    assert ctrl.failures.get("slack", 0) >= 3 and "inaccurate" not in ctrl.failures
