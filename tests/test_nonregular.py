"""Non-regular points of the decomposition: all platform headings parallel (every built-in start).

What holds there (checked below against the shape distribution computed from its definition,
D ∩ row(dh/dq), by a null space in tests/kinematics_reference.py):

- A vector of row(dh/dq) is J^T lam; it lies in D iff each robot's end-effector "force"
  mu_i = lam_i - lam_{i-1} is along its heading t_i, mu_i = s_i t_i, with sum_i s_i t_i = 0: two
  equations on s in R^N. With two independent headings they have rank 2 and the shape distribution
  has dimension N - 2 (the thesis's count); with all headings parallel the rank drops to 1 and it
  has dimension N - 1: 1 for N = 2 (generically none), 2 for N = 3, N - 1 for any N.
- ``decompose`` keeps N - 2 of those directions in ``xi_h`` (an SVD null basis of the headings, so
  which ones is LAPACK's choice); the remaining one lies in ``xi_c`` (quotient, input held at 0).
  The thesis's closed form for N = 3 vanishes identically there (every sin(phi_j - phi_k) = 0).
- Grasp-shape control from a perturbed start at parallel headings: the first RK4 step moves along
  the chosen xi_h, whose heading rows differ from robot to robot, so the headings spread (~3e-4 rad
  after 10 ms) and the run leaves the non-regular set at once; from then on the shape distribution
  has its generic dimension N - 2. The potential 1/2 |h - h_d|^2 never increases (d/dt =
  -k |(dh/dq xi_h)^T (h - h_d)|^2 <= 0 holds for any subset of the shape directions).
  At rest the component of h - h_d that the shape modes reach, (dh/dq xi_h)^T (h - h_d), is
  driven to zero within ~0.1 s (LaSalle) and the rest of the error stays: the shape modes reach
  only N - 2 of the 2N - 2 directions of h (the quotient modes, held at zero, reach the others).
  Measured for a 3 cm perturbation, k = 2: 0.1032 -> 0.1020 m (N = 3), 0.2192 -> 0.2148 m (N = 4).
  In motion (u_x = 1) the headings re-align by (4.2), each at its own rate 1/X_i; the ratios of
  their tiny differences turn the shape direction, which keeps reaching new parts of the error:
  it keeps falling slowly (N = 3: 0.1032 -> 0.1003 m in 5 s, 0.0983 m in 10 s). Near parallel
  headings the shape direction is set by differences of ~1e-4 rad: it is well defined (the
  distribution is regular) but ill-conditioned, and at exactly parallel headings the N - 2
  directions ``xi_h`` keeps are not the limit of the neighbouring ones.
"""

from __future__ import annotations

import numpy as np
import pytest

from npd_mpc import ConstantInput, Team, decompose, shape_mode_closed_form
from npd_mpc import simulate as run_sim
from tests.kinematics_reference import Reference

THESIS_Q0 = np.array([[-1.5622, 0.2469, 0.0, 0.6, -1.0],
                      [-1.9952, -0.5031, 0.0, 0.6, -1.0],
                      [-1.1292, -0.5031, 0.0, 0.6, -1.0]]).reshape(-1)
LINKS3 = np.array([(1.0, 0.8)] * 3)
EXACT = 1e-9


def _ring(n: int, heading: float) -> np.ndarray:
    """N robots gripping a disc of radius 0.45 m at equal angles, arms (0.6, -1.0), all platforms
    at ``heading`` [rad] (parallel)."""
    links = np.array([(1.0, 0.8)] * n)
    X = links[0, 0] * np.cos(0.6) + links[0, 1] * np.cos(-0.4)
    Y = links[0, 0] * np.sin(0.6) + links[0, 1] * np.sin(-0.4)
    c, s = np.cos(heading), np.sin(heading)
    ang = 2 * np.pi * np.arange(n) / n
    ee = 0.45 * np.column_stack([np.cos(ang), np.sin(ang)])
    return np.array([[e[0] - (c * X - s * Y), e[1] - (s * X + c * Y), heading, 0.6, -1.0]
                     for e in ee]).reshape(-1)


@pytest.mark.parametrize("n", [2, 3, 4, 6])
@pytest.mark.parametrize("heading", [0.0, 0.7])
def test_parallel_headings_add_one_shape_direction_and_xi_c_holds_it(n: int,
                                                                     heading: float) -> None:
    links = np.array([(1.0, 0.8)] * n)
    team, ref = Team(links), Reference(links)
    q = _ring(n, heading)
    d = decompose(team, q)
    S = ref.shape_space(q)
    assert S.shape[1] == n - 1  # not the generic N - 2
    assert d.xi_h.shape == (5 * n, n - 2)
    if n > 2:  # every column of xi_h is a shape direction
        assert np.allclose(S @ (S.T @ d.xi_h), d.xi_h, atol=EXACT)
    # the missing direction lies in the quotient basis: S is inside span(xi_h, xi_c)
    B = np.column_stack([d.xi_h, d.xi_c])
    assert np.allclose(B @ np.linalg.lstsq(B, S, rcond=None)[0], S, atol=EXACT)
    # away from parallel the dimension is the generic N - 2 again, and xi_h spans it
    q2 = q.copy()
    q2[2::5] += np.linspace(-0.3, 0.4, n)
    S2, d2 = ref.shape_space(q2), decompose(team, q2)
    assert S2.shape[1] == n - 2
    if n > 2:
        assert np.allclose(S2 @ (S2.T @ d2.xi_h), d2.xi_h, atol=EXACT)
        assert np.linalg.matrix_rank(d2.xi_h.T @ S2) == n - 2


def test_the_thesis_closed_form_vanishes_at_parallel_headings() -> None:
    """Every built-in start has phi_1 = phi_2 = phi_3: the thesis's xi^h is the zero vector there,
    while the shape distribution is 2-dimensional (above)."""
    team = Team([(1.0, 0.8)] * 3)
    assert np.all(shape_mode_closed_form(team, THESIS_Q0) == 0.0)
    assert Reference(team.link_lengths).shape_space(THESIS_Q0).shape[1] == 2


def _perturbed(q0: np.ndarray, seed: int) -> np.ndarray:
    """q0 moved by 3 cm / 0.03 rad in every coordinate but the headings (kept parallel)."""
    p = np.random.default_rng(seed).normal(scale=0.03, size=q0.shape)
    p[2::5] = 0.0
    return q0 + p


def _reachable(ref: Reference, q: np.ndarray, h_d: np.ndarray) -> float:
    """|S^T dh/dq^T (h - h_d)|: the part of the grasp error the shape modes S act on [m]."""
    S = ref.shape_space(q)
    return float(np.linalg.norm(S.T @ ref.grasp_jacobian(q).T @ (ref.h(q) - h_d)))


@pytest.mark.parametrize("n", [3, 4])
def test_grasp_control_from_a_perturbed_parallel_start_at_rest(n: int) -> None:
    """Module docstring: never increasing, the reachable part driven to 0, the rest kept.

    Measured (3 cm perturbation, k = 2, no other input): the error falls from 0.1032 to 0.1020 m
    (N = 3) and from 0.2192 to 0.2148 m (N = 4) within 0.1 s, then stays. Tolerances: its
    increments are round-off, <= 2e-16 m measured (asserted <= 1e-14); the reachable part falls
    from ~1e-1 to 2e-14 m (asserted < 1e-9)."""
    links = np.array([(1.0, 0.8)] * n)
    team, ref = Team(links), Reference(links)
    q0 = THESIS_Q0 if n == 3 else _ring(n, 0.0)
    h_d = ref.h(q0)
    start = _perturbed(q0, seed=n)
    assert ref.shape_space(start).shape[1] == n - 1  # starts on the non-regular set
    res = run_sim(team, start, ConstantInput(np.zeros(2 + 2 * n)), 2.0, dt=0.01,
                  grasp_gain=2.0, h_d=h_d)
    assert res.completed, res.reason
    err = res.grasp_error
    assert np.max(np.diff(err)) <= 1e-14  # never increases
    # after one plant step the headings are no longer parallel: a regular point
    assert np.ptp(res.q[1, 2::5]) > 1e-5
    assert ref.shape_space(res.q[1]).shape[1] == n - 2
    # the reachable part of the error is driven to zero ...
    assert _reachable(ref, start, h_d) > 1e-2 and _reachable(ref, res.q[-1], h_d) < 1e-9
    # ... and the rest is left: the error levels off near its start
    assert 0.95 * err[0] < err[-1] < err[0] - 1e-3
    assert abs(err[-1] - err[20]) < 1e-9


def test_grasp_control_from_a_perturbed_parallel_start_in_motion() -> None:
    """With u_x = 1 the headings converge back towards parallel by (4.2), each at its own rate
    1/X_i: the ratios of their (1e-4 rad) differences change, and with them the shape direction,
    which keeps reaching new parts of the error: it keeps falling, slowly (measured 0.1032 ->
    0.1003 m in 5 s, 0.0983 m in 10 s), never increasing (increments <= -6e-13 m measured,
    asserted <= 1e-14)."""
    team, ref = Team(LINKS3), Reference(LINKS3)
    h_d = ref.h(THESIS_Q0)
    start = _perturbed(THESIS_Q0, seed=3)
    res = run_sim(team, start, ConstantInput(np.r_[1.0, np.zeros(7)]), 5.0, dt=0.01,
                  grasp_gain=2.0, h_d=h_d)
    assert res.completed, res.reason
    err = res.grasp_error
    assert np.max(np.diff(err)) <= 1e-14
    assert err[-1] < err[10] - 1e-3  # still falling after the first 0.1 s
    assert np.ptp(res.q[-1, 2::5]) < np.ptp(res.q[10, 2::5])  # re-aligning (3.3e-4 -> 2.0e-4)
