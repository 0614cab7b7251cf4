"""Team kinematics: closed forms, CasADi/numeric agreement, Jacobians, input validation."""

from __future__ import annotations

import numpy as np
import pytest

from npd_mpc import ConfigurationError, Team
from tests.conftest import random_configuration

EXACT = 1e-12  # [m] closed-form kinematics evaluated two ways
FD_TOL = 1e-6  # central finite differences with step 1e-6


def _manual_ee(q: np.ndarray, ll: np.ndarray) -> np.ndarray:
    out = []
    for i, (x, y, phi, al, be) in enumerate(q.reshape(-1, 5)):
        l1, l2 = ll[i]
        out.append(
            [
                x + l1 * np.cos(phi + al) + l2 * np.cos(phi + al + be),
                y + l1 * np.sin(phi + al) + l2 * np.sin(phi + al + be),
            ]
        )
    return np.array(out)


@pytest.mark.parametrize("n", [2, 3, 5, 12])
def test_kinematics_match_the_closed_forms(n: int) -> None:
    rng = np.random.default_rng(n)
    ll = rng.uniform(0.3, 1.5, (n, 2))
    team = Team(ll)
    for _ in range(20):
        q = random_configuration(rng, ll)
        ee = team.ee_positions(q)
        assert ee.shape == (n, 2)
        assert np.allclose(ee, _manual_ee(q, ll), atol=EXACT)
        XY = team.arm_body(q)
        phi = q[2::5]
        R = np.stack([[np.cos(phi), -np.sin(phi)], [np.sin(phi), np.cos(phi)]])  # (2,2,N)
        world = np.einsum("abn,nb->na", R, XY)
        assert np.allclose(team.platforms(q) + world, ee, atol=EXACT)
        h = team.grasp_map(q)
        assert h.shape == (2 * n - 2,)
        assert np.allclose(h.reshape(-1, 2), ee[:-1] - ee[1:], atol=EXACT)
        assert np.allclose(team.object_center(q), ee.mean(axis=0), atol=EXACT)


@pytest.mark.parametrize("n", [2, 3, 4, 6])
def test_grasp_jacobian_agrees_with_finite_differences(n: int) -> None:
    rng = np.random.default_rng(10 + n)
    ll = rng.uniform(0.3, 1.5, (n, 2))
    team = Team(ll)
    q = random_configuration(rng, ll)
    jac = team.grasp_jacobian(q)
    assert jac.shape == (2 * n - 2, 5 * n)
    eps = 1e-6
    fd = np.column_stack(
        [
            (team.grasp_map(q + eps * e) - team.grasp_map(q - eps * e)) / (2 * eps)
            for e in np.eye(5 * n)
        ]
    )
    assert np.allclose(jac, fd, atol=FD_TOL)


def test_pfaffian_is_the_no_slip_constraint() -> None:
    team = Team([(1.0, 0.8)] * 3)
    q = random_configuration(np.random.default_rng(1), team.link_lengths)
    A = team.pfaffian(q)
    assert A.shape == (3, 15)
    for i in range(3):
        phi = q[5 * i + 2]
        forward = np.zeros(15)
        forward[5 * i : 5 * i + 2] = [np.cos(phi), np.sin(phi)]
        sideways = np.zeros(15)
        sideways[5 * i : 5 * i + 2] = [-np.sin(phi), np.cos(phi)]
        assert np.allclose(A @ forward, 0.0, atol=EXACT)  # rolling is allowed
        assert abs((A @ sideways)[i]) == pytest.approx(1.0)  # sliding is not
    basis = team.nonholonomic_basis(q)
    assert np.allclose(A @ basis, 0.0, atol=EXACT)
    assert np.allclose(basis.T @ basis, np.eye(12), atol=EXACT)


def test_accepts_an_n_by_5_configuration() -> None:
    team = Team([(1.0, 0.8)] * 3)
    q = random_configuration(np.random.default_rng(2), team.link_lengths)
    assert np.array_equal(team.ee_positions(q.reshape(3, 5)), team.ee_positions(q))


@pytest.mark.parametrize(
    ("link_lengths", "match"),
    [
        ([(1.0, 0.8)], "at least 2 robots"),
        ([(1.0, 0.8), (0.0, 0.5)], r"robot 2 .*must be finite and > 0"),
        ([(1.0, 0.8), (1.0, -0.5)], r"robot 2 .*must be finite and > 0"),
        ([(1.0, 0.8), (1.0, float("nan"))], "l2 = nan m"),
        ([(1.0, 0.8, 0.3), (1.0, 0.8, 0.3)], r"\(l1, l2\) pairs"),
        ("abc", "list of"),
    ],
)
def test_bad_teams_are_rejected_with_a_clear_message(link_lengths, match: str) -> None:
    with pytest.raises(ConfigurationError, match=match):
        Team(link_lengths)


@pytest.mark.parametrize(
    ("q", "match"),
    [
        (np.zeros(14), "5N = 15"),
        (np.zeros((3, 4)), "5N = 15"),
        (np.r_[np.zeros(7), np.nan, np.zeros(7)], r"index 7 \(robot 2, coordinate phi\)"),
        (np.r_[np.zeros(14), np.inf], "non-finite"),
    ],
)
def test_bad_configurations_are_rejected_with_a_clear_message(q, match: str) -> None:
    team = Team([(1.0, 0.8)] * 3)
    with pytest.raises(ConfigurationError, match=match):
        team.ee_positions(q)
    with pytest.raises(ValueError):  # ConfigurationError is also a ValueError
        team.grasp_map(q)


def test_robot_inputs_recover_speed_and_rates() -> None:
    team = Team([(1.0, 0.8)] * 2)
    q = np.array([0.0, 0.0, 0.3, 0.5, -0.4, 1.0, 1.0, -1.0, 0.2, 0.1])
    qdot = np.array([np.cos(0.3) * 2.0, np.sin(0.3) * 2.0, 0.1, 0.2, 0.3, 0, 0, -0.5, 0, 0.7])
    inputs = team.robot_inputs(q, qdot)
    assert np.allclose(inputs[0], [2.0, 0.1, 0.2, 0.3])
    assert np.allclose(inputs[1], [0.0, -0.5, 0.0, 0.7])
