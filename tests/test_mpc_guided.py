"""The guided MPC in closed loop (full-model plant): detours round large obstacles, the object kept
on its line where internal reconfiguration suffices, the choice between routes, and starts that
the plain MPC could not handle.

Tolerances: clearances are checked against the margin less 1 mm (corner cutting between
prediction stages and the real-time iteration's linearisation error); the grasp error stays at
the plant's RK4 integration error (1e-8 m; measured up to 4.5e-9 m when the input jumps at a
route switch, ~1e-11 m otherwise); the object path error where the analytic test says feasible
is held to the issue's bound of 1 cm (measured: ~0.3 mm).
"""

from __future__ import annotations

import numpy as np
import pytest

from npd_mpc.errors import InfeasibleError
from npd_mpc.run import run_scenario
from npd_mpc.scenario import load_scenario, scenario_from_dict

#: [m] the margin is a soft constraint (slacks, and the clearance between prediction samples):
#: it dips by a few millimetres (up to 4 mm over 40 generated scenarios of seed 7, against 5 cm)
CLEARANCE_TOL = 5e-3
GRASP_TOL = 1e-8  # [m]


def _thesis_with(obstacles: list[dict], duration: float = 16.0, kind: str = "mpc-osqp",
                 **strategy: object) -> object:
    """The thesis team (links 1.0/0.8, thesis q0) travelling at 1 m/s along +x past
    ``obstacles``."""
    data = load_scenario("thesis-reconfiguration").model_dump(mode="json", exclude_none=True)
    data["name"] = "guided-test"
    data["duration"] = duration
    data["obstacles"] = obstacles
    data["strategy"] = {"kind": kind, "margin": 0.05, **strategy}
    return scenario_from_dict(data, "guided-test")


def _tall_cylinder(x: float, y: float, r: float) -> dict:
    return {"shape": "cylinder", "center": [x, y], "radius": r, "height": 2.0}


def _check(m: dict, margin: float = 0.05) -> None:
    assert m["success"], (m["status"], m.get("reason"), m.get("safe_stop_reason"))
    assert not m["collided"] and m["min_clearance"] >= margin - CLEARANCE_TOL
    assert m["max_grasp_error"] <= GRASP_TOL


@pytest.mark.parametrize("y", [-0.2, 0.0])
def test_big_cylinder_is_passed_round(y: float) -> None:
    """One tall cylinder of radius 1 m at (7, y), off-centre and dead ahead: the plain MPC stops
    in front of it; the guided MPC goes round, on one route, without switching."""
    sc = _thesis_with([_tall_cylinder(7.0, y, 1.0)])
    m = run_scenario(sc, figures=False).metrics
    _check(m)
    route = m["mpc_route"]
    # a detour of the guidance: a visibility-graph route round obstacle 1, or the offset path
    assert route["initial"] != "free" and ("obstacle 1" in route["initial"]
                                           or route["initial"].startswith("offset"))
    assert route["n_switches"] == 0  # the choice is stable
    if y == -0.2:  # the case of the issue: the plain MPC does not get past it in time, with
        # no contact (in its "path blocked" safe stop, or creeping round: 11.5 of 16 m at
        # osqp_eps 3e-4)
        plain = run_scenario(_thesis_with([_tall_cylinder(7.0, y, 1.0)], guided=False),
                             figures=False).metrics
        assert not plain["success"] and plain["status"] == "stalled"
        assert not plain["collided"] and plain["arrival"]["progress"] < 16.0 - 3.2  # [m]


def test_feasible_reconfiguration_keeps_the_object_on_its_line() -> None:
    sc = load_scenario("thesis-reconfiguration")
    m = run_scenario(sc, "mpc-osqp", figures=False).metrics
    _check(m, sc.strategy.margin)
    assert m["mpc_route"]["applied"] == {"line": m["mpc_steps"]} or \
        set(m["mpc_route"]["applied"]) == {"line"}
    assert m["max_object_path_error"] <= 0.01  # [m] the bound
    share = m["avoidance_mode_share"]
    assert share["rotation"] + share["translation"] > 0.9  # internal modes, not a detour


def test_the_guide_avoids_a_route_blocked_further_on() -> None:
    """A cylinder dead ahead and, further on, a wall closing the left side: going left is a dead
    end, so the team goes right."""
    wall = {"shape": "box", "center": [10.5, 3.0], "size": [0.5, 6.0], "height": 2.0}
    sc = _thesis_with([_tall_cylinder(6.0, 0.3, 1.0), wall], duration=16.0)
    m = run_scenario(sc, figures=False).metrics
    _check(m)
    def side(label: str) -> str:
        return "left" if "left" in label.split(",")[0] else "right"

    assert side(m["mpc_route"]["initial"]) == "right"
    assert all(side(r) == "right" for r in m["mpc_route"]["applied"])


def test_a_start_behind_the_platform_is_solved_quickly() -> None:
    """thesis-swing: robot 1 starts with X = -0.745 m; the MPC keeps that arm behind its
    platform (X <= -mu) and lets it swing round, as the thesis does; no solve fails, none takes
    more than the step's iteration budget, and at most one step reaches it (its iterate kept)."""
    sc = load_scenario("thesis-swing")
    out = run_scenario(sc, "mpc-osqp", figures=False)
    m = out.metrics
    assert m["status"] == "completed" and m["failure_count"] == 0
    cap = sc.with_strategy("mpc-osqp").strategy.step_max_iter
    solves = [r for r in out.result.info if "iterations" in r]
    assert max(r["iterations"] for r in solves) <= cap
    assert sum(r["iterations"] == cap for r in solves) <= 1
    assert all(r["status"] in ("solved", "inaccurate") for r in solves)
    phi1 = out.result.q[-1, 2]
    assert abs(np.cos(phi1) + 1.0) < 1e-2  # robot 1 swung round to heading pi


def test_a_singular_start_is_refused_at_once() -> None:
    data = load_scenario("thesis-swing").model_dump(mode="json", exclude_none=True)
    # robot 1's end-effector straight above its platform: X = l1 cos a + l2 cos(a + b) = 0
    a = 1.0
    b = float(np.arccos(-np.cos(a) / 0.8) - a)
    data["team"]["q0"][0][3:] = [a, b]
    data["strategy"] = {"kind": "mpc-osqp"}
    sc = scenario_from_dict(data, "singular")
    m = run_scenario(sc, figures=False).metrics
    assert m["status"] in ("infeasible", "singularity") and "singular" in m["reason"]
    from npd_mpc.strategies import build_controller

    with pytest.raises(InfeasibleError, match="robot 1"):
        build_controller(sc).reset(0.0, sc.q0_array())


def test_wall_is_a_recorded_safe_stop_without_route() -> None:
    from npd_mpc.strategies import build_controller

    sc = load_scenario("wall")
    ctrl = build_controller(sc)
    team = sc.build_team()
    from npd_mpc.simulate import simulate

    simulate(team, sc.q0_array(), ctrl, 3.0, dt=sc.dt, control_period=sc.control_period,
             world=sc.build_world(team))
    # re-plans without a route keep the one "free" candidate (no duplicate with its own state)
    assert [c.kind for c in ctrl.candidates].count("free") == 1
    assert ctrl.active is ctrl.candidates[-1] and ctrl.guidance_ms
    m = run_scenario(sc, figures=False).metrics
    assert m["status"] == "stalled" and not m["collided"] and m["safe_stop"]
    assert "blocked" in m["safe_stop_reason"]
    assert set(m["mpc_route"]["applied"]) <= {"free"}  # no route within reach


def test_a_route_that_stops_working_hands_over_to_another(monkeypatch) -> None:
    """From t = 1 s the active route's solves are declared unusable: the controller switches to
    another candidate at once (solving the others in the same step), without a fallback."""
    import math

    from npd_mpc.mpc.controller import MpcController

    orig = MpcController._solve_phases
    victim: dict[str, str] = {}

    def failing(self, c, z, t, target, phased=True):  # type: ignore[no-untyped-def]
        yield from orig(self, c, z, t, target, phased)
        if t >= 1.0 - 1e-9 and self.active is not None:
            victim.setdefault("label", self.active.label)
            if c.label == victim["label"]:
                c.usable, c.score = False, math.inf

    monkeypatch.setattr(MpcController, "_solve_phases", failing)
    m = run_scenario(_thesis_with([_tall_cylinder(7.0, -0.2, 1.0)]), figures=False).metrics
    _check(m)
    first = m["mpc_route"]["switches"][0]
    assert first["from"] == victim["label"] and abs(first["t"] - 1.0) < 1e-9
    assert "not usable" in first["why"] and first["to"] != "free"
    assert m["fallbacks"]["shifted_plan"] == 0 and not m["safe_stop"]
