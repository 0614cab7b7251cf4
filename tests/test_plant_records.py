"""What the plant records, step by step, against an independent RK4 of DESIGN.md §1-§2
(``tests/kinematics_reference.py``): the states and the grasp error |h(q_k) - h_d| of every step,
on runs whose grasp error is non-zero and changes at every step, through both plant paths
(compiled CasADi blocks without grasp control, numpy RK4 with it).

Tolerances: both sides evaluate the same formulas in a different order, so they agree to
round-off (measured <= 7e-16 m on the grasp error, <= 4e-16 on q); asserted at 1e-14, which is
still > 1000 times below the smallest change of the grasp error between two steps (4e-11 m in the
compiled run, 1.5e-9 m under grasp control): a value recorded one step early or late, or scaled,
cannot pass.
"""

from __future__ import annotations

import numpy as np

from npd_mpc import ConstantInput, FunctionController, Team, simulate
from tests.kinematics_reference import Reference

LINKS = np.array([(1.0, 0.8)] * 3)
THESIS_Q0 = np.array([[-1.5622, 0.2469, 0.0, 0.6, -1.0],
                      [-1.9952, -0.5031, 0.0, 0.6, -1.0],
                      [-1.1292, -0.5031, 0.0, 0.6, -1.0]]).reshape(-1)
ROUND_OFF = 1e-14  # [m] / [m, rad]: 15x the measured disagreement


def _u_of_t(t: float) -> np.ndarray:
    """Smooth internal motion on every robot that keeps X_i >= 0.8 m over 5 s."""
    return np.array([0.8, 0.3, 0.6 * np.sin(t), -0.5 * np.cos(0.7 * t), 0.4 * np.cos(t),
                     0.05 * np.sin(2 * t), -0.03, 0.02])


def test_compiled_plant_records_the_grasp_error_of_each_step() -> None:
    """Locked modes only (the compiled path), RK4 at a coarse dt = 0.05 s so that the integrator's
    own drift of h moves the grasp error at every step (4e-11 .. 2e-9 m per step), and a desired
    grasp 9.3 mm away from h(q0): the recorded error starts at that known 9.27e-3 m and follows
    |h(q_k) - h_d| of the reference integration step for step."""
    team, ref = Team(LINKS), Reference(LINKS)
    h_d = ref.h(THESIS_Q0) + np.array([0.006, -0.004, 0.003, 0.005])
    dt, period = 0.05, 0.25
    res = simulate(team, THESIS_Q0, FunctionController(lambda t, q: _u_of_t(t)), 5.0, dt=dt,
                   control_period=period, h_d=h_d)
    assert res.completed, res.reason
    assert len(res.t) == 101
    q, expected_q = THESIS_Q0.copy(), [THESIS_Q0.copy()]
    for k in range(100):
        q = ref.rk4(q, _u_of_t(period * (k // 5)), dt)  # u held over each control period
        expected_q.append(q)
    eq = np.array(expected_q)
    expected = np.array([np.linalg.norm(ref.h(x) - h_d) for x in eq])
    assert abs(expected[0] - np.linalg.norm([0.006, -0.004, 0.003, 0.005])) < ROUND_OFF  # 9.27 mm
    assert np.min(np.abs(np.diff(expected))) > 1e-11  # it changes at every step
    assert np.abs(res.q - eq).max() <= ROUND_OFF
    assert np.abs(res.grasp_error - expected).max() <= ROUND_OFF
    assert np.abs(res.X - np.array([ref.arm(x)[0] for x in eq])).max() <= ROUND_OFF


def test_grasp_controlled_plant_records_the_grasp_error_of_each_step() -> None:
    """A perturbed start (5 cm / 0.05 rad) at non-parallel headings under grasp-shape control
    (k = 2): the states follow the reference RK4 of q_dot = locked u - k P J^T (h - h_d) (P the
    projector onto D ∩ row(dh/dq), computed from its definition), and the recorded error is
    |h(q_k) - h_d| of each step: 0.0884 m at the start, falling to 0.0701 m in 3 s."""
    team, ref = Team(LINKS), Reference(LINKS)
    q0 = THESIS_Q0.copy()
    q0[2::5] = [0.3, -0.4, 0.9]
    h_d = ref.h(q0)
    q_pert = q0 + np.random.default_rng(3).normal(scale=0.05, size=q0.shape)
    u = np.array([0.3, 0.1, 0.05, -0.05, 0.02, 0.0, 0.0, 0.0])
    res = simulate(team, q_pert, ConstantInput(u), 3.0, dt=0.01, grasp_gain=2.0, h_d=h_d)
    assert res.completed, res.reason
    q, expected_q = q_pert.copy(), [q_pert.copy()]
    for _ in range(len(res.t) - 1):
        q = ref.rk4(q, u, 0.01, gain=2.0, h_d=h_d)
        expected_q.append(q)
    eq = np.array(expected_q)
    expected = np.array([np.linalg.norm(ref.h(x) - h_d) for x in eq])
    assert np.min(np.abs(np.diff(expected))) > 1e-9
    assert abs(expected[0] - 0.0884) < 1e-4 and abs(expected[-1] - 0.0701) < 1e-4
    assert np.abs(res.q - eq).max() <= ROUND_OFF
    assert np.abs(res.grasp_error - expected).max() <= ROUND_OFF
