"""Nonholonomic passive decomposition: the properties of DESIGN.md §2, for N in {2, 3, 4, 6}."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from npd_mpc import SingularityError, Team, decompose, grasp_shape_control, shape_mode_closed_form
from tests.conftest import random_configuration

EXACT = 1e-9  # exact kinematics (closed forms evaluated in floating point)
FD = 1e-6  # central differences, step 1e-6


def _ee_jacobian(team: Team, q: np.ndarray) -> np.ndarray:
    """d(p^e)/dq (2N, 5N), from finite differences of the end-effector map."""
    eps = 1e-6
    cols = [
        (team.ee_positions(q + eps * e) - team.ee_positions(q - eps * e)).reshape(-1) / (2 * eps)
        for e in np.eye(team.n_q)
    ]
    return np.column_stack(cols)


team_and_q = st.tuples(st.sampled_from([2, 3, 4, 6]), st.integers(0, 2**31 - 1))


def _sample(n: int, seed: int) -> tuple[Team, np.ndarray]:
    rng = np.random.default_rng(seed)
    ll = rng.uniform(0.3, 1.5, (n, 2))
    return Team(ll), random_configuration(rng, ll, min_abs_x=0.2)


@given(team_and_q)
def test_locked_modes_respect_both_constraints(args: tuple[int, int]) -> None:
    team, q = _sample(*args)
    d = decompose(team, q)
    A, J = team.pfaffian(q), team.grasp_jacobian(q)
    n = team.n_robots
    assert d.locked.shape == (5 * n, 2 + 2 * n)
    assert d.xi_x.shape == d.xi_y.shape == (5 * n,)
    assert d.xi_r.shape == d.xi_t.shape == (n, 5 * n)
    scale = max(1.0, np.abs(d.locked).max())
    assert np.abs(A @ d.locked).max() <= EXACT * scale
    assert np.abs(J @ d.locked).max() <= EXACT * scale


@given(team_and_q)
def test_object_modes_move_every_end_effector_at_unit_speed(args: tuple[int, int]) -> None:
    team, q = _sample(*args)
    d = decompose(team, q)
    n = team.n_robots
    Je = team.sym.ee_positions.jacobian()  # CasADi Jacobian of the one kinematics definition
    jac = np.asarray(Je(q, 0)).reshape(2, n, -1, order="F").transpose(1, 0, 2).reshape(2 * n, -1)
    assert np.allclose(jac, _ee_jacobian(team, q), atol=FD)
    assert np.allclose(jac @ d.xi_x, np.tile([1.0, 0.0], n), atol=EXACT)
    assert np.allclose(jac @ d.xi_y, np.tile([0.0, 1.0], n), atol=EXACT)


@given(team_and_q)
def test_internal_modes_keep_the_end_effectors_fixed(args: tuple[int, int]) -> None:
    team, q = _sample(*args)
    d = decompose(team, q)
    jac = _ee_jacobian(team, q)
    for i in range(team.n_robots):
        r, t = d.xi_r[i], d.xi_t[i]
        assert np.allclose(jac @ r, 0.0, atol=FD)
        assert np.allclose(jac @ t, 0.0, atol=FD)
        # only robot i's block moves
        others = np.ones(team.n_q, bool)
        others[5 * i : 5 * i + 5] = False
        assert np.all(r[others] == 0.0) and np.all(t[others] == 0.0)
        # xi_r: platform spins in place; absolute arm posture (phi + alpha, beta) fixed
        x, y, phi, al, be = r[5 * i : 5 * i + 5]
        assert (x, y, be) == (0.0, 0.0, 0.0) and phi == 1.0 and phi + al == 0.0
        # xi_t: platform translates along its heading, no turning
        x, y, phi, _, _ = t[5 * i : 5 * i + 5]
        heading = q[5 * i + 2]
        assert phi == 0.0
        assert abs(-np.sin(heading) * x + np.cos(heading) * y) <= EXACT


@given(team_and_q)
def test_the_three_distributions_split_d(args: tuple[int, int]) -> None:
    team, q = _sample(*args)
    d = decompose(team, q)
    n = team.n_robots
    A, J = team.pfaffian(q), team.grasp_jacobian(q)
    assert d.xi_h.shape == (5 * n, n - 2)
    assert d.xi_c.shape == (5 * n, n)
    # shape modes: in D and in row(dh/dq) (orthogonal to null(dh/dq))
    assert np.abs(A @ d.xi_h).max(initial=0.0) <= EXACT
    null_j = np.linalg.svd(J)[2][2 * n - 2 :].T
    assert np.abs(null_j.T @ d.xi_h).max(initial=0.0) <= EXACT
    # quotient: in D, orthogonal to locked and shape
    assert np.abs(A @ d.xi_c).max() <= EXACT
    assert np.abs(d.xi_c.T @ d.locked).max() <= EXACT * max(1.0, np.abs(d.locked).max())
    assert np.abs(d.xi_c.T @ d.xi_h).max(initial=0.0) <= EXACT
    # dims 2+2N, N-2, N and together they span the 4N-dimensional D
    stacked = np.column_stack([d.locked, d.xi_h, d.xi_c])
    assert np.linalg.matrix_rank(d.locked) == 2 + 2 * n
    assert np.linalg.matrix_rank(stacked) == 4 * n
    basis = team.nonholonomic_basis(q)
    assert np.allclose(basis @ (basis.T @ stacked), stacked, atol=EXACT)


def test_shape_mode_matches_the_thesis_closed_form_for_three_robots() -> None:
    rng = np.random.default_rng(3)
    for _ in range(50):
        ll = rng.uniform(0.3, 1.5, (3, 2))
        team = Team(ll)
        q = random_configuration(rng, ll)
        cf = shape_mode_closed_form(team, q)
        xi_h = decompose(team, q).xi_h[:, 0]
        assert abs(abs(cf @ xi_h) / np.linalg.norm(cf) - 1.0) <= EXACT  # same line


def test_singular_arm_raises_a_dedicated_error() -> None:
    team = Team([(1.0, 0.8)] * 3)
    q = random_configuration(np.random.default_rng(4), team.link_lengths)
    # robot 1: choose beta so that X_1 = l1 cos(a) + l2 cos(a + b) = 0 with alpha = pi/2 (cos = 0)
    q[5 + 3], q[5 + 4] = np.pi / 2, 0.0
    with pytest.raises(SingularityError, match=r"robot 2 has X_2 = ") as info:  # 1-based in messages
        decompose(team, q)
    assert info.value.robot == 1
    assert abs(info.value.X) < 1e-12


def test_qdot_is_the_velocity_law() -> None:
    team = Team([(1.0, 0.8), (0.9, 0.7), (1.1, 0.6), (0.8, 0.8)])
    rng = np.random.default_rng(5)
    q = random_configuration(rng, team.link_lengths)
    d = decompose(team, q)
    u = rng.normal(size=team.n_u)
    lam = rng.normal(size=2)
    expected = u[0] * d.xi_x + u[1] * d.xi_y + u[2:6] @ d.xi_r + u[6:10] @ d.xi_t + d.xi_h @ lam
    assert np.allclose(d.qdot(u, lam), expected, atol=EXACT)
    assert np.allclose(team.num.qdot_locked(q, u), d.qdot(u), atol=EXACT)


def test_grasp_shape_control_decreases_the_grasp_potential() -> None:
    team = Team([(1.0, 0.8)] * 3)
    rng = np.random.default_rng(6)
    q = random_configuration(rng, team.link_lengths)
    d = decompose(team, q)
    h = team.grasp_map(q)
    h_d = h + rng.normal(scale=0.1, size=h.shape)
    lam = grasp_shape_control(d, h, h_d, gain=2.0)
    dvarphi = (h - h_d) @ (team.grasp_jacobian(q) @ (d.xi_h @ lam))
    assert dvarphi < 0.0
    assert dvarphi == pytest.approx(
        -2.0 * np.sum(((team.grasp_jacobian(q) @ d.xi_h).T @ (h - h_d)) ** 2)
    )
