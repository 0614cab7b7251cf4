"""The thesis's claims of 4.1.2-4.1.3 tied to closed loop, with expectations derived independently
of the code under test (DESIGN.md §4.3, §5 written out here; collision times worked by hand).

- the feasibility verdict is about the *slowest* moving robot (max over robots of T1bar + T2bar);
- in closed loop, every moving robot's measured T1, T2 stay below T1bar, T2bar;
- the controller's T1 is the thesis's law: exactly its sampled (zero-order hold) form, and the
  continuous law ln(|Y0 - Yd| / eps1) / (gamma mu') where that law is exact.
"""

from __future__ import annotations

import copy
import math
from typing import Any

import numpy as np
import pytest

from npd_mpc.families import generate
from npd_mpc.feasibility import feasibility_test
from npd_mpc.run import run_scenario
from npd_mpc.scenario import Scenario, load_scenario
from npd_mpc.simulate import simulate
from npd_mpc.strategies import build_controller
from npd_mpc.team import Team
from tests.kinematics_reference import arm_circle, design_bounds


def _thesis_data() -> dict[str, Any]:
    return load_scenario("thesis-reconfiguration").model_dump(mode="json", exclude_none=True)


def _second_obstacle(data: dict[str, Any], center: list[float]) -> dict[str, Any]:
    out = copy.deepcopy(data)
    out["obstacles"].append(dict(out["obstacles"][0], center=center))
    return out


# ----------------------------------------------------------------------------------------------
# the verdict when several robots must move

#: Thesis team, every platform at phi = 0 with the same arm (alpha, beta) = (0.6, -1.0):
#: Y_0 = 0.2531 m for all three, end-effector at y = platform y + Y_0.
THESIS_Y0 = 0.2531078


def test_three_robots_move_and_the_slowest_decides_infeasible() -> None:
    """thesis-reconfiguration plus a second low cylinder (r = 0.2 m) at (7.0, -0.45).

    By hand (speed 1 m/s along +x, platform radius 0.35 m, obstacles only hit platforms; robots
    0-based as ``RobotBound.index``, the printed reason numbers them from 1):
    - robot 0 (platform y = 0.2469) meets obstacle 1 (y = 0.25): it must move its platform up to
      y >= 0.25 + 0.35 + 0.2 + margin 0.05 = 0.85, i.e. (y = y_ee - Y, y_ee = 0.5) Y_d <= -0.35;
    - robots 1, 2 (y = -0.5031) meet obstacle 2 (y = -0.45): down to y <= -1.05, Y_d >= 0.80;
    - Tc: robot 2 (x = -1.1292) touches obstacle 2 first, lateral offset 0.0531 m:
      Tc = 7.0 + 1.1292 - sqrt(0.55^2 - 0.0531^2) = 7.5818 s (robot 1: 8.448 s, robot 0: 9.012 s);
    - §5 with gamma = 2, eps1 = 1e-3, eps2 = 1e-2 at Y_d = -0.35 / 0.80:
      T1bar + T2bar = 2.074 + 5.767 = 7.841 s (robot 0) and 2.308 + 5.041 = 7.349 s (robots 1, 2).
    Only robot 0 is too slow: max = 7.84 s > Tc -> infeasible, while min = 7.35 s < Tc (a verdict
    over the wrong robot would say feasible).
    """
    sc = Scenario.model_validate(_second_obstacle(_thesis_data(), [7.0, -0.45]))
    rep = feasibility_test(sc)
    tc_hand = 7.0 + 1.1292 - math.sqrt(0.55**2 - (0.5031 - 0.45) ** 2)
    assert rep.Tc == pytest.approx(tc_hand, abs=1e-3)  # 7.582 s
    assert sorted(r.index for r in rep.robots) == [0, 1, 2]
    yd = {r.index: r.Y_d for r in rep.robots}
    step = 0.005  # the planner's Y_d resolution [m] (nearest admissible grid point)
    assert -0.35 - step < yd[0] <= -0.35
    assert 0.80 <= yd[1] < 0.80 + step and 0.80 <= yd[2] < 0.80 + step
    # the bounds at the planner's targets, from §5 written out above
    total = {}
    for r in rep.robots:
        t1, t2 = design_bounds(1.0, 0.8, 0.6, -1.0, r.Y_d, 2.0, 1e-3, 1e-2)
        assert r.Y_0 == pytest.approx(THESIS_Y0, abs=1e-6)
        assert (r.T1_bar, r.T2_bar) == pytest.approx((t1, t2), rel=1e-9)
        total[r.index] = t1 + t2
    # the hand numbers at the boundary targets (the planner's grid is within 5 mm of them)
    assert total[0] == pytest.approx(7.841, abs=0.02)
    assert total[1] == pytest.approx(7.349, abs=0.02) and total[2] == pytest.approx(total[1])
    assert min(total.values()) < rep.Tc < max(total.values())  # the case discriminates
    assert rep.T_bar == pytest.approx(max(total.values()), rel=1e-12)
    assert rep.feasible is False
    assert "(robot 1) >" in rep.reason  # printed numbers robots from 1
    d = rep.to_dict()
    assert d["feasible"] is False and len(d["robots"]) == 3


def test_two_robots_move_and_both_fit_feasible() -> None:
    """Obstacle 2 alone (no obstacle in robot 0's path): robots 1 and 2 move, Y_d >= 0.80 each;
    T1bar + T2bar >= 7.35 s (the value at Y_d = 0.80) and <= Tc = 7.58 s -> feasible. Moved 0.6 m closer
    (Tc = 6.98 s) the same two robots are too slow -> infeasible."""
    data = _thesis_data()
    data["obstacles"][0]["center"] = [7.0, -0.45]
    rep = feasibility_test(Scenario.model_validate(data))
    assert sorted(r.index for r in rep.robots) == [1, 2]
    assert all(0.80 <= r.Y_d < 0.85 for r in rep.robots)
    worst = max(sum(design_bounds(1.0, 0.8, 0.6, -1.0, r.Y_d, 2.0, 1e-3, 1e-2))
                for r in rep.robots)
    assert 7.349 - 1e-3 < worst < 7.45  # at least the hand value at Y_d = 0.80 (7.38 measured)
    assert rep.Tc == pytest.approx(7.0 + 1.1292 - math.sqrt(0.55**2 - 0.0531**2), abs=1e-3)
    assert rep.feasible is True and rep.T_bar == pytest.approx(worst, rel=1e-12)
    data["obstacles"][0]["center"] = [6.4, -0.45]
    near = feasibility_test(Scenario.model_validate(data))
    assert near.Tc == pytest.approx(rep.Tc - 0.6, abs=1e-3)
    assert sorted(r.index for r in near.robots) == [1, 2]
    assert near.feasible is False and near.T_bar > near.Tc


# ----------------------------------------------------------------------------------------------
# closed loop: measured T1, T2 against the bounds


def _measured_t1(res: Any, team: Team, i: int, y_d: float, eps1: float) -> float:
    """First recorded time with |Y_i - Y_d| <= eps1 [s]."""
    e = np.abs(np.array([team.arm_body(q)[i, 1] for q in res.q]) - y_d)
    assert (e <= eps1).any(), f"robot {i} never reached Y_d"
    return float(res.t[int(np.argmax(e <= eps1))])


def _measured_times(res: Any, team: Team, robots: list[dict[str, Any]], theta: float,
                    eps1: float, eps2: float, t0: float = 0.0) -> dict[int, tuple[float, float]]:
    """(T1, T2) per moving robot from the recorded plant states (every plant step):
    T1 = first time |Y_i - Y_d| <= eps1; T2 = from then until the first later time
    |phi_i - theta| <= eps2 once u^r_i is off (the controller switches at a control instant)."""
    Y = np.array([team.arm_body(q)[:, 1] for q in res.q])
    out = {}
    rows = set(res.control_steps.tolist())
    for r in robots:
        i = r["robot"] - 1  # to_dict numbers robots from 1
        k1 = int(np.argmax(np.abs(Y[:, i] - r["Y_d"]) <= eps1))
        assert abs(Y[k1, i] - r["Y_d"]) <= eps1, f"robot {i} never reached Y_d"
        ur_off = [k for k in range(k1, len(res.t)) if k in rows and res.u[k, 2 + i] == 0.0]
        assert ur_off, f"robot {i}: u^r never switched off"
        k_off = ur_off[0]
        phi = np.abs((res.q[:, 5 * i + 2] - theta + math.pi) % (2 * math.pi) - math.pi)
        later = np.flatnonzero(phi[k_off:] <= eps2)
        assert later.size, f"robot {i}: heading never settled within eps2"
        out[i] = (res.t[k1] - t0, res.t[k_off + later[0]] - res.t[k1])
    return out


def _small_hole(index: int) -> dict[str, Any]:
    data = generate("small-hole", 0, index).data
    data["strategy"] = {"kind": "reconfiguration"}
    return data


def _variant(gamma: float, mu: float, eps2: float = 1e-2) -> dict[str, Any]:
    data = _thesis_data()
    data["strategy"].update(gamma=gamma, mu=mu, eps2=eps2)
    return data


def _diagonal() -> dict[str, Any]:
    data = load_scenario("four-robots-diagonal").model_dump(mode="json", exclude_none=True)
    data["strategy"] = {"kind": "reconfiguration", "gamma": 3.0, "mu": 0.5}
    return data


CLOSED_LOOP_CASES = {
    # N = 3, the thesis scenario at several gains, X-floors and heading tolerances
    "thesis-g1-mu0.3": lambda: _variant(1.0, 0.3),
    "thesis-g2-mu1.0": lambda: _variant(2.0, 1.0),
    "thesis-g4-mu0.3-eps2_3e-3": lambda: _variant(4.0, 0.3, 3e-3),
    # N = 3, three robots move
    "thesis-two-obstacles": lambda: _second_obstacle(_variant(3.0, 0.3), [7.0, -0.45]),
    # N = 4 along 30 degrees at 0.8 m/s
    "four-robots-diagonal": _diagonal,
    # generated, random links, postures and headings: N = 2 (both robots move), N = 4,
    # N = 5 (two move), N = 6 (one / two move)
    "small-hole-s0-0005-N2": lambda: _small_hole(5),
    "small-hole-s0-0037-N4": lambda: _small_hole(37),
    "small-hole-s0-0013-N5": lambda: _small_hole(13),
    "small-hole-s0-0001-N6": lambda: _small_hole(1),
    "small-hole-s0-0022-N6": lambda: _small_hole(22),
}


@pytest.mark.parametrize("case", sorted(CLOSED_LOOP_CASES))
def test_measured_reconfiguration_times_stay_below_the_bounds(case: str) -> None:
    """Full-model plant, reconfiguration controller at its control period: for every moving
    robot T1 <= T1bar and T2 <= T2bar (thesis 4.1.3). No tolerance is needed beyond one plant step
    (the measurement's resolution). Measured on these 15 moving robots: T1 / T1bar = 0.41 .. 0.96,
    T2 / T2bar = 0.02 .. 0.88 (a gain off by a factor 2 breaks T1 <= T1bar on every case)."""
    sc = Scenario.model_validate(CLOSED_LOOP_CASES[case]())
    out = run_scenario(sc, figures=False)
    m, res = out.metrics, out.result
    assert res is not None and m["status"] == "completed", m["reason"]
    assert not m["collided"]
    assert m["max_object_path_error"] < 1e-9  # the object keeps its commanded line
    feas = m["feasibility"]
    assert feas["robots"], "the case must make some robot move"
    st = sc.strategy
    team = sc.build_team()
    theta = math.atan2(*sc.command_velocity()[::-1])
    times = _measured_times(res, team, feas["robots"], theta, st.eps1, st.eps2)
    for r in feas["robots"]:
        t1, t2 = times[r["robot"] - 1]
        assert t1 > 0.2 and t2 >= 0.0  # a real manoeuvre
        assert t1 <= r["T1_bar"] + sc.dt, (case, r["robot"], t1, r["T1_bar"])
        assert t2 <= r["T2_bar"] + sc.dt, (case, r["robot"], t2, r["T2_bar"])


# ----------------------------------------------------------------------------------------------
# T1 is the thesis's law


def _predicted_t1_sampled(R: float, dl: float, alpha0: float, Y_d: float, gamma: float,
                          eps1: float, h: float, dt: float) -> float:
    """T1 of u^r = gamma (Y - Y_d) sampled every h with a zero-order hold, measured every dt.

    Over one hold alpha' = -u^r is constant (beta fixed), so alpha is linear in time and
    Y(t) = R sin(alpha(t) + delta) exactly; the first plant step with |Y - Y_d| <= eps1 is T1.
    """
    m = round(h / dt)
    alpha, k = alpha0, 0
    while k < 100000:
        e = R * math.sin(alpha + dl) - Y_d
        if abs(e) <= eps1:
            return k * dt
        u = gamma * e
        for j in range(1, m + 1):
            if abs(R * math.sin(alpha - u * j * dt + dl) - Y_d) <= eps1:
                return (k + j) * dt
        alpha -= u * m * dt
        k += m
    raise AssertionError("no convergence")


@pytest.mark.parametrize(("gamma", "obstacles"), [(1.0, 1), (2.0, 1), (5.0, 1), (3.0, 2)])
def test_t1_is_the_sampled_control_law_exactly(gamma: float, obstacles: int) -> None:
    """thesis-reconfiguration (robot 0 from Y = 0.2531 to Y_d ~ -0.354 m; with the second obstacle
    robots 1, 2 as well, to Y_d ~ 0.801 m): each robot's measured T1 equals the step-by-step
    prediction of u^r = gamma (Y - Y_d) under the controller's zero-order hold (0.05 s), exactly
    (to the plant step of 0.01 s; the plant integrates alpha exactly), whatever the other robots
    do; u^r is switched off at the first control instant with |Y - Y_d| <= eps1 and stays off,
    and that instant is the recorded switch time."""
    data = _variant(gamma, 0.3)
    if obstacles == 2:
        data = _second_obstacle(data, [7.0, -0.45])
    sc = Scenario.model_validate(data)
    out = run_scenario(sc, figures=False)
    res, robots = out.result, out.metrics["feasibility"]["robots"]
    assert res is not None and len(robots) == (1 if obstacles == 1 else 3)
    team = sc.build_team()
    R, dl = arm_circle(1.0, 0.8, -1.0)
    h = sc.control_period
    for r in robots:
        i = r["robot"] - 1  # to_dict numbers robots from 1
        t1 = _measured_t1(res, team, i, r["Y_d"], 1e-3)
        pred = _predicted_t1_sampled(R, dl, 0.6, r["Y_d"], gamma, 1e-3, h, sc.dt)
        assert t1 == pytest.approx(pred, abs=1e-9), i
        t_off = math.ceil(pred / h - 1e-9) * h  # the first control instant at or after T1
        assert out.metrics["switch_times"][i] == pytest.approx(t_off, abs=1e-9)
        ur = res.u[:, 2 + i]
        assert np.all(ur[res.t >= t_off - 1e-9] == 0.0) and np.all(ur[res.t < t_off - 1e-9] != 0.0)


def test_t1_matches_the_analytic_law_where_it_is_exact() -> None:
    """(Y - Y_d)' = -gamma X (Y - Y_d) integrates to T1 = ln(|Y0 - Y_d| / eps1) / (gamma X) when X is
    constant on the arc: T1bar (with gamma' = gamma min(X0, X_d)) is then exact. On the arm
    circle X = sqrt(R^2 - Y^2) is stationary at Y = 0, so a short arc across the top has X constant
    to |Y|^2 / (2 R^2) relative: with Y from -0.0175 to ~+0.0175 m and R = 1.58 m, 6e-5.

    Robot 0 of the thesis team with its arm turned to Y0 = -0.0175 m (end-effector kept) and a low
    cylinder 3 cm into the margin of its platform's path: it must shift by ~3 cm. Sampled at
    h = 1 ms (dt = control period), the hold makes the decay faster by gamma X h / 2 = 1.6e-3
    relative and the measurement resolution is h / T1 = 0.9e-3: together with the X variation the
    relative gap to the law is below 2.6e-3 (measured: -7.5e-4), asserted at 3e-3.
    """
    data = _thesis_data()
    team = Team([(1.0, 0.8)] * 3)
    q0 = np.array(data["team"]["q0"], dtype=float)
    R, dl = arm_circle(1.0, 0.8, -1.0)
    y0 = -0.0175
    ee = team.ee_positions(q0.reshape(-1))[0]  # robot 0 (x, y)
    q0[0, 3] = math.asin(y0 / R) - dl
    q0[0, :2] = ee - [R * math.cos(q0[0, 3] + dl), y0]  # phi = 0: platform = ee - (X, Y)
    data["team"]["q0"] = q0.tolist()
    clear = 0.35 + 0.2 + 0.05  # platform + obstacle radii + margin [m]
    data["obstacles"][0]["center"] = [6.0, q0[0, 1] + clear - 0.03]
    data.update(dt=1e-3, control_period=1e-3)
    sc = Scenario.model_validate(data)
    team = sc.build_team()
    ctrl = build_controller(sc, team=team)
    # stage 1 only (1.3 s): the plan sweeps the scenario's 14 s, the run stops after T1
    res = simulate(team, sc.q0_array(), ctrl, 1.3, dt=sc.dt, control_period=sc.control_period)
    assert res.completed, res.reason
    robots = feasibility_test(sc, plan=ctrl.plan).to_dict()["robots"]  # type: ignore[attr-defined]
    assert [r["robot"] for r in robots] == [1]
    r = robots[0]
    assert r["Y_0"] == pytest.approx(y0, abs=1e-12)
    assert 0.0 < r["Y_d"] < 0.02  # the arc crosses the top of the circle: |Y| <= 0.02 m on it
    t1 = _measured_t1(res, team, 0, r["Y_d"], 1e-3)
    x_d = math.sqrt(R * R - r["Y_d"] ** 2)
    mu = min(math.sqrt(R * R - y0 * y0), x_d)
    law = math.log(abs(y0 - r["Y_d"]) / 1e-3) / (2.0 * mu)
    assert r["T1_bar"] == pytest.approx(law, rel=1e-12)
    assert t1 == pytest.approx(law, rel=3e-3)
