"""Nonholonomic passive decomposition: the properties of DESIGN.md §2, for N in {2, 3, 4, 6}."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from npd_mpc import SingularityError, Team, decompose, grasp_shape_control, shape_mode_closed_form
from npd_mpc.decomposition import mode_velocity
from tests.conftest import random_configuration
from tests.kinematics_reference import Reference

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


@pytest.mark.parametrize("n", [3, 4])
def test_qdot_is_the_velocity_law(n: int) -> None:
    """d.qdot(u, lam) against the velocity law written out independently: the DESIGN.md §2 closed
    forms of the locked modes (tests/kinematics_reference.py) times u, plus a shape part that lies
    in D ∩ row(dh/dq) (computed from its definition by a null space), has the length |lam| of an
    orthonormal basis combination and changes the grasp at the rate dh/dq of it."""
    rng = np.random.default_rng(5)
    links = np.array([(1.0, 0.8), (0.9, 0.7), (1.1, 0.6), (0.8, 0.8)])[:n]
    team, ref = Team(links), Reference(links)
    for _ in range(6):
        q = random_configuration(rng, links)
        d = decompose(team, q)
        u = rng.normal(size=team.n_u)
        lam = rng.normal(size=n - 2)
        locked = ref.locked(q) @ u
        scale = max(1.0, np.abs(locked).max())
        assert np.abs(d.qdot(u) - locked).max() <= EXACT * scale
        assert np.abs(mode_velocity(team, q, u) - locked).max() <= EXACT * scale
        assert np.abs(team.num.qdot_locked(q, u) - locked).max() <= EXACT * scale
        shape = d.qdot(u, lam) - d.qdot(u)
        assert np.allclose(mode_velocity(team, q, u, lam) - locked, shape, atol=EXACT * scale)
        S = ref.shape_space(q)  # (5N, N-2) at these generic headings
        assert S.shape[1] == n - 2
        assert np.allclose(S @ (S.T @ shape), shape, atol=EXACT)  # in the shape distribution
        assert np.linalg.norm(shape) == pytest.approx(np.linalg.norm(lam), rel=1e-9)
        assert np.allclose(d.xi_h.T @ shape, lam, atol=EXACT)  # lam are its coordinates
        # it changes the grasp: h(q + tau v) - h(q - tau v) over 2 tau is dh/dq v != 0
        tau = 1e-6
        dh = (ref.h(q + tau * shape) - ref.h(q - tau * shape)) / (2 * tau)
        assert np.linalg.norm(dh) > 0.1 * np.linalg.norm(lam)


def test_grasp_shape_control_is_steepest_descent_of_the_grasp_potential() -> None:
    """lambda_h = -k grad_lambda varphi(h(q + xi_h lambda)) at lambda = 0, varphi = 1/2 |h - h_d|^2,
    with the gradient taken by central differences of the grasp map itself (not dh/dq): the
    control is the gradient descent of the potential within the shape modes, so varphi decreases
    at the rate -k |grad|^2 (also checked by differences along the resulting velocity).
    Differences with step 1e-6 on a potential of size ~1e-2: accurate to ~1e-9."""
    team = Team([(1.0, 0.8)] * 4)
    rng = np.random.default_rng(6)
    k = 2.0
    for _ in range(5):
        q = random_configuration(rng, team.link_lengths)
        d = decompose(team, q)
        h = team.grasp_map(q)
        h_d = h + rng.normal(scale=0.1, size=h.shape)

        def varphi(qq: np.ndarray, h_d: np.ndarray = h_d) -> float:
            return 0.5 * float(np.sum((team.grasp_map(qq) - h_d) ** 2))

        eps = 1e-6
        grad = np.array([(varphi(q + eps * c) - varphi(q - eps * c)) / (2 * eps)
                         for c in d.xi_h.T])
        lam = grasp_shape_control(d, h, h_d, gain=k)
        assert np.allclose(lam, -k * grad, atol=1e-8)
        v = d.xi_h @ lam
        rate = (varphi(q + eps * v) - varphi(q - eps * v)) / (2 * eps)
        assert rate == pytest.approx(-k * float(grad @ grad), rel=1e-6)
        assert rate < 0.0
