"""Closed-loop simulator: grasp keeping, grasp-shape control, the swing, recorded failures."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from npd_mpc import ConstantInput, Controller, FunctionController, Team, simulate

THESIS_Q0 = np.array(
    [
        [-1.5622, 0.2469, 0.0, 0.6, -1.0],
        [-1.9952, -0.5031, 0.0, 0.6, -1.0],
        [-1.1292, -0.5031, 0.0, 0.6, -1.0],
    ]
).reshape(-1)


def _thesis_team() -> Team:
    return Team([(1.0, 0.8)] * 3)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_grasp_is_kept_over_twenty_seconds_with_internal_motion(seed: int) -> None:
    """u_x = 1 and random (smooth, bounded) internal-mode inputs: |h(q) - h(q0)| < 1e-9 m."""
    team = _thesis_team()
    rng = np.random.default_rng(seed)
    amp = rng.uniform(0.05, 0.3, 6)
    freq = rng.uniform(0.3, 1.5, 6)

    def u(t: float, q: np.ndarray) -> np.ndarray:
        return np.r_[1.0, 0.0, amp * np.sin(freq * t)]

    res = simulate(team, THESIS_Q0, FunctionController(u), 20.0, dt=0.01, control_period=0.05)
    assert res.completed, res.reason
    assert res.final_time == pytest.approx(20.0)
    assert np.max(res.grasp_error) < 1e-9
    assert np.ptp(res.q[:, 3]) > 0.1  # the internal modes really moved the arms


def test_grasp_control_never_increases_the_grasp_error() -> None:
    team = _thesis_team()
    q0 = THESIS_Q0.copy()
    q0[2::5] = [0.3, -0.4, 0.9]  # non-parallel headings: a generic shape mode
    h_d = team.grasp_map(q0)
    rng = np.random.default_rng(3)
    q_pert = q0 + rng.normal(scale=0.05, size=q0.shape)
    res = simulate(
        team,
        q_pert,
        ConstantInput([0.3, 0.1, 0.05, -0.05, 0.02, 0.0, 0.0, 0.0]),
        5.0,
        dt=0.01,
        grasp_gain=2.0,
        h_d=h_d,
    )
    assert res.completed, res.reason
    err = res.grasp_error
    assert err[-1] < err[0]  # it decreased ...
    assert np.all(np.diff(err) <= 1e-12)  # ... and never increased (RK4 error far below 1e-12 m)


def test_swing_turns_a_platform_with_x_negative_to_pi() -> None:
    """Thesis Fig. 3.3: with u_x = 1 and X_i < 0, phi_i -> pi (phi = 0 is unstable there)."""
    team = _thesis_team()
    q0 = THESIS_Q0.copy()
    q0[3] = 2.6  # robot 0: X = cos(2.6) + 0.8 cos(1.6) < 0
    q0[2] = 0.05
    assert team.arm_body(q0)[0, 0] < 0
    res = simulate(team, q0, ConstantInput(np.r_[1.0, np.zeros(7)]), 15.0)
    assert res.completed, res.reason
    assert abs(res.q[-1, 2] - np.pi) < 1e-3  # [rad]
    assert np.all(np.abs(res.q[-1, [7, 12]]) < 1e-3)  # the others (X > 0) stay at 0


def test_singularity_stops_the_run_with_a_recorded_reason() -> None:
    team = _thesis_team()
    # u^t on robot 0 drives beta with beta_dot = -X u^t: push X through zero
    res = simulate(team, THESIS_Q0, ConstantInput([0, 0, 0, 0, 0, 2.0, 0, 0]), 10.0)
    assert res.status == "singularity"
    assert "robot 1 reached X_1 = " in res.reason  # robots numbered from 1 in messages
    assert res.final_time < 10.0
    # stopped at the first plant step below the stop tolerance x_tol = 1e-3 m (measured
    # X = 3.2e-3 m, then 4.6e-4 m): the last recorded step is below it, the one before is not
    assert np.abs(res.X[-1, 0]) < 1e-3
    assert np.abs(res.X[-2, 0]) >= 1e-3


class _Raising(Controller):
    name = "raising"

    def __call__(self, t: float, q: np.ndarray) -> np.ndarray:
        if t > 0.5:
            raise RuntimeError("solver exploded")
        return np.r_[1.0, np.zeros(7)]


def test_a_failing_controller_is_recorded_and_the_run_kept() -> None:
    res = simulate(_thesis_team(), THESIS_Q0, _Raising(), 2.0)
    assert res.status == "controller_error"
    assert "solver exploded" in res.reason
    assert 0.5 <= res.final_time <= 0.6
    assert len(res.t) == len(res.q) == len(res.u) == len(res.grasp_error) == len(res.X)


def test_non_finite_inputs_are_recorded() -> None:
    res = simulate(_thesis_team(), THESIS_Q0, ConstantInput(np.r_[np.nan, np.zeros(7)]), 1.0)
    assert res.status == "controller_error" and "finite" in res.reason


def test_csv_has_one_row_per_control_period(tmp_path) -> None:
    team = _thesis_team()
    res = simulate(
        team, THESIS_Q0, ConstantInput(np.r_[1.0, np.zeros(7)]), 1.0, control_period=0.05
    )
    path = res.to_csv(tmp_path / "trajectory.csv")
    with path.open() as fh:
        rows = list(csv.reader(fh))
    header = rows[0]
    assert header[:6] == ["t", "x1", "y1", "phi1", "alpha1", "beta1"]
    assert header[-8:] == ["ux", "uy", "ur1", "ur2", "ur3", "ut1", "ut2", "ut3"]
    assert len(header) == 1 + 15 + 8
    assert len(rows) - 1 == 21  # t = 0, 0.05, ..., 1.0
    assert float(rows[-1][0]) == pytest.approx(1.0)
    assert float(rows[3][1]) == pytest.approx(res.q[10, 0])  # t = 0.10 s is step 10


# ------------------------------------------------------------------ issue 12, item 8
def _world_with_post_at(team: Team, center: list[float]):
    from npd_mpc.geometry import CylinderObstacle, TeamGeometry, World

    return World(team, TeamGeometry.uniform(3),
                 [CylinderObstacle(center=tuple(center), radius=0.2, height=0.1)])


def test_contact_at_t0_is_reported_at_t0() -> None:
    """A post (radius 0.2 m, height 0.1 m) 0.25 m from robot 1's platform axis (radius 0.35 m):
    they overlap by 0.3 m sideways and 0.1 m in height, so the signed distance is -0.1 m (the
    smaller separating translation). The run ends at t = 0 with no step taken, not one step
    later."""
    team = _thesis_team()
    world = _world_with_post_at(team, [THESIS_Q0[0] + 0.25, THESIS_Q0[1]])
    ctrl = ConstantInput(np.r_[1.0, np.zeros(7)])
    res = simulate(team, THESIS_Q0, ctrl, 2.0, world=world, stop_on_collision=True,
                   clearance="minimum")
    assert res.status == "collision" and res.final_time == 0.0 and len(res.t) == 1
    assert res.reason == ("contact (clearance -0.1000 m) at t = 0.000 s: the initial "
                          "configuration")
    assert res.min_clearance == pytest.approx(-0.1, abs=1e-12)
    # without stop_on_collision the contact is recorded and the run goes on
    res = simulate(team, THESIS_Q0, ctrl, 0.5, world=world)
    assert res.status == "completed" and res.clearance[0] == pytest.approx(-0.1, abs=1e-12)


def test_singular_posture_at_t0_stops_at_t0() -> None:
    q0 = THESIS_Q0.copy()
    q0[5 + 3], q0[5 + 4] = np.pi / 2, 0.0  # robot 2: X = (l1 + l2) cos(pi/2) = 0
    res = simulate(_thesis_team(), q0, ConstantInput(np.r_[1.0, np.zeros(7)]), 1.0)
    assert res.status == "singularity" and res.final_time == 0.0
    assert res.reason.startswith("robot 2 has X_2 = 1.10e-16 m (|X| < 0.001 m) at t = 0.000 s")


def test_control_period_must_be_a_multiple_of_dt() -> None:
    from npd_mpc.errors import ConfigurationError
    from npd_mpc.simulate import steps_per_control_period

    assert steps_per_control_period(0.01, 0.05) == 5  # 0.05 / 0.01 = 5.000000000000001
    assert steps_per_control_period(0.01, 0.01) == 1
    assert steps_per_control_period(0.002, 0.1) == 50
    with pytest.raises(ConfigurationError, match=r"^control_period = 0\.047 s is not a whole "
                       r"multiple of dt = 0\.01 s; use control_period = 0\.05 s"):
        steps_per_control_period(0.01, 0.047)
    with pytest.raises(ConfigurationError, match=r"use control_period = 0\.01 s"):
        steps_per_control_period(0.01, 0.004)  # below dt: one step is the nearest
    with pytest.raises(ConfigurationError, match="not a whole multiple"):
        simulate(_thesis_team(), THESIS_Q0, ConstantInput(np.zeros(8)), 1.0,
                 control_period=0.047)


def test_cli_refuses_a_control_period_off_the_dt_grid(tmp_path, capsys) -> None:
    from npd_mpc.cli import main
    from npd_mpc.scenario import load_scenario

    data = load_scenario("thesis-reconfiguration").to_toml().replace(
        "control_period = 0.05", "control_period = 0.047")
    path = tmp_path / "odd.toml"
    path.write_text(data)
    assert main(["run", str(path), "--out", str(tmp_path / "o"), "--no-figures"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "control_period" in err and "0.05 s" in err
