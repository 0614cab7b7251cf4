"""Reduced locked-mode model: agreement with the full model, z <-> q maps, Jacobians."""

from __future__ import annotations

import numpy as np
import pytest

from npd_mpc import ConfigurationError, FunctionController, ReducedModel, Team, simulate
from tests.conftest import random_configuration
from tests.kinematics_reference import Reference

EXACT = 1e-12


def _inputs(n: int, seed: int):
    """Smooth, time-varying mode inputs (u_x, u_y, u^r, u^t) that keep the arms away from X = 0."""
    rng = np.random.default_rng(seed)
    amp = np.r_[0.8, 0.5, rng.uniform(0.05, 0.2, 2 * n)]
    freq = rng.uniform(0.2, 1.0, 2 + 2 * n)
    phase = rng.uniform(0, 2 * np.pi, 2 + 2 * n)
    base = np.r_[0.5, 0.0, np.zeros(2 * n)]
    return lambda t, q=None: base + amp * np.sin(freq * t + phase)


@pytest.mark.parametrize("n", [3, 4])
def test_reduced_and_full_model_agree_over_ten_seconds(n: int) -> None:
    """Same piecewise-constant inputs, RK4 at 5 ms in both coordinates (different coordinates, so
    different O(dt^4) truncation errors): measured 8.8e-13 (N = 3) and 3.6e-12 (N = 4) over the
    10 s; asserted at 10x the larger, 4e-11."""
    rng = np.random.default_rng(n)
    team = Team(rng.uniform(0.7, 1.2, (n, 2)))
    q0 = np.empty((n, 5))
    for i in range(n):
        q0[i] = [rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(-0.3, 0.3), 0.4, -0.9]
    q0 = q0.reshape(-1)
    u_of_t = _inputs(n, seed=n)
    dt = 0.005
    full = simulate(team, q0, FunctionController(u_of_t), 10.0, dt=dt, control_period=dt)
    assert full.completed, full.reason
    model, z = ReducedModel.from_q(team, q0)
    worst = 0.0
    for k in range(len(full.t) - 1):
        z = model.step(z, u_of_t(full.t[k]), dt)
        worst = max(worst, np.abs(model.q_from_z(z) - full.q[k + 1]).max())
    assert full.t[-1] == pytest.approx(10.0)
    assert worst < 4e-11


def test_z_and_q_maps_round_trip() -> None:
    rng = np.random.default_rng(1)
    team = Team(rng.uniform(0.4, 1.4, (5, 2)))
    q = random_configuration(rng, team.link_lengths)
    model, z = ReducedModel.from_q(team, q)
    assert z.shape == (2 + 15,)
    assert np.allclose(z[:2], team.object_center(q), atol=EXACT)
    assert np.allclose(model.q_from_z(z), q, atol=1e-12)
    assert np.allclose(model.z_from_q(model.q_from_z(z)), z, atol=1e-12)
    # the reconstructed end-effectors sit at p_c + c_i
    assert np.allclose(team.ee_positions(model.q_from_z(z)), z[:2] + model.offsets, atol=1e-12)


def test_dq_dz_agrees_with_finite_differences() -> None:
    """dq/dz (CasADi's Jacobian) against central differences of q(z), step 1e-6: measured
    2.6e-10 (truncation + round-off of the differences); asserted at 1e-8."""
    rng = np.random.default_rng(2)
    team = Team(rng.uniform(0.4, 1.4, (3, 2)))
    q = random_configuration(rng, team.link_lengths)
    model, z = ReducedModel.from_q(team, q)
    eps = 1e-6
    fd = np.column_stack(
        [
            (model.q_from_z(z + eps * e) - model.q_from_z(z - eps * e)) / (2 * eps)
            for e in np.eye(model.n_z)
        ]
    )
    assert np.allclose(model.dq_dz(z), fd, atol=1e-8)


@pytest.mark.parametrize("n", [2, 3, 5])
def test_reduced_dynamics_is_the_full_velocity_law_in_reduced_coordinates(n: int) -> None:
    """The reduced flow is the full model's: at q = q(z), the full velocity law (thesis 3.6,
    DESIGN.md §2 closed forms written out in tests/kinematics_reference.py, not the package's)
    gives q_dot; then
    - z_dot = f(z, u) has p_c_dot = (u_x, u_y) and the (phi, alpha, beta) rows of q_dot;
    - q(z) moved along f reproduces q_dot (central differences of q_from_z, step 1e-6);
    - that q_dot keeps the wheels from slipping and the grasp fixed: A(q) q_dot = 0 and
      dh/dq q_dot = 0 (from the reference's own A and dh/dq).
    Tolerances: 1e-9 for closed forms evaluated two ways, 1e-7 for the differences."""
    rng = np.random.default_rng(20 + n)
    links = rng.uniform(0.4, 1.4, (n, 2))
    team, ref = Team(links), Reference(links)
    for _ in range(5):
        q = random_configuration(rng, links, min_abs_x=0.3)
        model, z = ReducedModel.from_q(team, q)
        u = rng.normal(size=model.n_u)
        qdot = ref.qdot(q, u)
        zdot = model.f(z, u)
        assert np.allclose(zdot[:2], u[:2], atol=1e-12)
        angles = qdot.reshape(n, 5)[:, 2:].reshape(-1)
        assert np.allclose(zdot[2:], angles, atol=1e-9)
        eps = 1e-6
        moved = (model.q_from_z(z + eps * zdot) - model.q_from_z(z - eps * zdot)) / (2 * eps)
        assert np.allclose(moved, qdot, atol=1e-7)
        A = np.zeros((n, 5 * n))
        for i in range(n):
            A[i, 5 * i : 5 * i + 2] = np.sin(q[5 * i + 2]), -np.cos(q[5 * i + 2])
        assert np.abs(A @ qdot).max() <= 1e-9 * max(1.0, np.abs(qdot).max())
        assert np.abs(ref.grasp_jacobian(q) @ qdot).max() <= 1e-9 * max(1.0, np.abs(qdot).max())


def test_bad_reduced_inputs_raise() -> None:
    team = Team([(1.0, 0.8)] * 3)
    with pytest.raises(ConfigurationError, match=r"\(3, 2\)"):
        ReducedModel(team, np.zeros((2, 2)))
    model = ReducedModel(team, np.zeros((3, 2)))
    with pytest.raises(ConfigurationError, match="2\\+3N = 11"):
        model.q_from_z(np.zeros(10))
