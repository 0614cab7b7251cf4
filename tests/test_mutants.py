"""Small behaviours of decomposition.py and reduced.py that the mutation run (issue 13,
``.mutation/README.md``) found untested: argument checks and their messages, the singular
tolerance, the zero gain, read-only grasp offsets."""

from __future__ import annotations

import numpy as np
import pytest

from npd_mpc import (
    ConfigurationError,
    ReducedModel,
    SingularityError,
    Team,
    decompose,
    grasp_shape_control,
    shape_mode_closed_form,
)
from tests.conftest import random_configuration


def _team_q(n: int = 3, seed: int = 0) -> tuple[Team, np.ndarray]:
    rng = np.random.default_rng(seed)
    team = Team([(1.0, 0.8)] * n)
    return team, random_configuration(rng, team.link_lengths, min_abs_x=0.2)


def test_qdot_names_the_expected_input_length() -> None:
    team, q = _team_q(4)
    with pytest.raises(ConfigurationError,
                       match=r"^u must have 2\+2N = 10 entries \(u_x, u_y, u\^r_1\.\.N, "
                             r"u\^t_1\.\.N\), got shape \(5,\)$"):
        decompose(team, q).qdot(np.zeros(5))


def test_qdot_takes_lambda_h_in_any_shape() -> None:
    """lambda_h is flattened: a column (N-2, 1) gives the same q_dot as a vector (N-2,)."""
    team, q = _team_q(4, seed=3)
    d = decompose(team, q)
    u, lam = np.linspace(-1, 1, team.n_u), np.array([0.3, -0.2])
    assert d.qdot(u, lam.reshape(-1, 1)).shape == (20,)
    assert np.array_equal(d.qdot(u, lam.reshape(-1, 1)), d.qdot(u, lam))


def test_the_offsets_given_stay_the_callers() -> None:
    """ReducedModel keeps a read-only copy of the offsets; the caller's array stays writable and
    later changes to it do not reach the model."""
    team, _ = _team_q(3)
    offsets = np.zeros((3, 2))
    model = ReducedModel(team, offsets)
    offsets[0, 0] = 1.0  # (raised "assignment destination is read-only" before the fix)
    assert model.offsets[0, 0] == 0.0 and not model.offsets.flags.writeable


def test_decompose_uses_the_given_singular_tolerance() -> None:
    """A robot with |X| = 0.2 .. 0.3 m passes the default tolerance (1e-6 m) but not 0.5 m."""
    team, q = _team_q(3, seed=1)
    X = team.arm_body(q)[:, 0]
    decompose(team, q)
    tol = float(np.abs(X).min()) + 1e-3
    with pytest.raises(SingularityError) as info:
        decompose(team, q, singular_tol=tol)
    assert info.value.robot == int(np.argmin(np.abs(X)))


def test_closed_form_shape_mode_is_only_for_three_robots() -> None:
    team, q = _team_q(4)
    with pytest.raises(ConfigurationError,
                       match=r"N = 3 formula; this team has N = 4 \(use decompose\(team, q\)\.xi_h"):
        shape_mode_closed_form(team, q)


def test_grasp_gain_zero_gives_no_shape_input_and_negative_is_refused() -> None:
    team, q = _team_q(4, seed=2)
    d = decompose(team, q)
    h = team.grasp_map(q)
    h_d = h + 0.05
    assert np.all(grasp_shape_control(d, h, h_d, 0.0) == 0.0)
    half = grasp_shape_control(d, h, h_d, 0.5)
    assert np.allclose(grasp_shape_control(d, h, h_d, 2.0), 4.0 * half, rtol=1e-12)
    assert np.abs(half).max() > 1e-3
    with pytest.raises(ConfigurationError, match=r"^grasp gain k must be >= 0, got -1\.0$"):
        grasp_shape_control(d, h, h_d, -1.0)


def test_grasp_offsets_are_read_only() -> None:
    """The reduced model's offsets are its grasp: they cannot be changed behind its back."""
    team, q = _team_q(3)
    model, _ = ReducedModel.from_q(team, q)
    with pytest.raises(ValueError, match="read-only"):
        model.offsets[0, 0] = 1.0
