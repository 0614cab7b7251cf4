"""Nonholonomic passive decomposition (NPD) of the team's velocity space (DESIGN.md §2).

    D = (D ∩ Δ⊤)  ⊕  (D ∩ Δ⊥)  ⊕  D^c
        locked        shape          quotient       dims 2+2N, N-2, N

``D = null(A(q))`` is the no-slip distribution, ``Δ⊤ = null(dh/dq)`` keeps the grasp,
``Δ⊥ = row(dh/dq)`` changes it. The locked modes have closed forms (generated in CasADi by
:mod:`npd_mpc.team`); the shape and quotient bases are computed numerically for any N.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property, lru_cache

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from .errors import ConfigurationError, SingularityError
from .team import DOF_PER_ROBOT, FloatArray, NumericFunction, Team

#: |X_i| below this [m] is treated as the xi_x/xi_y singularity.
SINGULAR_X_TOL = 1e-6


@lru_cache(maxsize=32)
def _parts(team: Team) -> NumericFunction:
    """One fused evaluation of locked modes, dh/dq, shape generators and (X_i, Y_i) (~4 us)."""
    q = ca.SX.sym("q", team.n_q)
    s = team.sym
    return NumericFunction(
        ca.Function(
            "npd_parts",
            [q],
            [s.locked_modes(q), s.grasp_jacobian(q), s.shape_generators(q), s.arm_body(q)],
        )
    )


@dataclass(frozen=True)
class Decomposition:
    """The NPD at one configuration. All mode vectors live in R^{5N}.

    Attributes
    ----------
    q: the configuration (5N,).
    xi_x, xi_y: (5N,) object translation along world x / y at unit speed.
    xi_r: (N, 5N) row i spins platform i in place (arm posture and end-effector fixed).
    xi_t: (N, 5N) row i drives platform i along its heading (end-effector fixed).
    xi_h: (5N, N-2) orthonormal basis of the shape distribution D ∩ row(dh/dq).
    xi_c: (5N, N) orthonormal basis of the quotient distribution (complement of locked ⊕ shape
        in D); computed on first access.
    X: (N,) body-frame arm coordinate X_i [m].
    grasp_jacobian: (2N-2, 5N) dh/dq at q.

    At configurations where all platform headings are parallel, D ∩ row(dh/dq) has dimension
    N-1 instead of N-2 (the generic value); ``xi_h`` then holds N-2 of those directions and the
    remaining one lies in ``xi_c``.
    """

    q: FloatArray
    locked: FloatArray
    xi_h: FloatArray
    X: FloatArray
    grasp_jacobian: FloatArray

    @property
    def n_robots(self) -> int:
        """Number of robots N."""
        return self.X.shape[0]

    @property
    def xi_x(self) -> FloatArray:
        """(5N,) locked mode moving every end-effector at (1, 0) m/s."""
        return self.locked[:, 0]

    @property
    def xi_y(self) -> FloatArray:
        """(5N,) locked mode moving every end-effector at (0, 1) m/s."""
        return self.locked[:, 1]

    @property
    def xi_r(self) -> FloatArray:
        """(N, 5N) row i: robot i spins in place, arm posture and end-effector fixed."""
        return self.locked[:, 2 : 2 + self.n_robots].T

    @property
    def xi_t(self) -> FloatArray:
        """(N, 5N) row i: robot i drives along its heading, end-effector fixed."""
        return self.locked[:, 2 + self.n_robots :].T

    @cached_property
    def nonholonomic_basis(self) -> FloatArray:
        """Orthonormal basis (5N, 4N) of D = null(A(q)), closed form per robot."""
        n = self.n_robots
        phi = self.q[2::DOF_PER_ROBOT]
        basis = np.zeros((DOF_PER_ROBOT * n, 4 * n))
        idx = DOF_PER_ROBOT * np.arange(n)
        col = 4 * np.arange(n)
        basis[idx, col] = np.cos(phi)
        basis[idx + 1, col] = np.sin(phi)
        for k in range(3):
            basis[idx + 2 + k, col + 1 + k] = 1.0
        return basis

    @cached_property
    def xi_c(self) -> FloatArray:
        """(5N, N) orthonormal basis of the quotient distribution."""
        basis = self.nonholonomic_basis
        coords = basis.T @ np.column_stack([self.locked, self.xi_h])  # (4N, 3N) in D's coordinates
        _, _, vt = np.linalg.svd(coords.T)  # the last N right singular vectors span the complement
        return basis @ vt[3 * self.n_robots :].T

    def qdot(self, u: ArrayLike, lambda_h: ArrayLike | None = None) -> FloatArray:
        """Velocity law (thesis 3.6) with the quotient inputs held at zero.

        q_dot = lambda_h xi_h + u_x xi_x + u_y xi_y + sum_i u^r_i xi^r_i + sum_i u^t_i xi^t_i.
        """
        uu = np.asarray(u, dtype=float)
        n = self.n_robots
        if uu.shape != (2 + 2 * n,):
            raise ConfigurationError(
                f"u must have 2+2N = {2 + 2 * n} entries (u_x, u_y, u^r_1..N, u^t_1..N), "
                f"got shape {uu.shape}"
            )
        qd = self.locked @ uu
        if lambda_h is not None and self.xi_h.shape[1] > 0:
            qd = qd + self.xi_h @ np.asarray(lambda_h, dtype=float).reshape(-1)
        return qd


def check_singularity(X: FloatArray, tol: float = SINGULAR_X_TOL) -> None:
    """Raise :class:`SingularityError` for the first robot with |X_i| < ``tol``."""
    bad = np.flatnonzero(np.abs(X) < tol)
    if bad.size:
        i = int(bad[0])
        raise SingularityError(i, float(X[i]), tol)


def shape_basis(generators: FloatArray, phi: FloatArray) -> FloatArray:
    """Orthonormal basis (5N, N-2) of D ∩ row(dh/dq).

    A vector J^T lam (J = dh/dq) lies in D iff each robot's end-effector "force"
    mu_i = lam_i - lam_{i-1} is along its heading t_i: mu_i = s_i t_i, and sum_i mu_i = 0. So the
    distribution is {G s : sum_i s_i t_i = 0} with G = ``generators`` (5N, N). For N = 3 the null
    vector is s_i = sin(phi_j - phi_k), the thesis's closed form.
    """
    n = phi.shape[0]
    if n <= 2:
        return np.zeros((generators.shape[0], 0))
    heading = np.vstack([np.cos(phi), np.sin(phi)])  # (2, N)
    _, _, vt = np.linalg.svd(heading)
    vecs = generators @ vt[2:].T
    if n == 3:  # one vector: normalising is cheaper than a QR (hot path of the simulator)
        return vecs / np.linalg.norm(vecs)
    return np.linalg.qr(vecs)[0]


def decompose(team: Team, q: ArrayLike, *, singular_tol: float = SINGULAR_X_TOL) -> Decomposition:
    """Nonholonomic passive decomposition of the team's velocity space at ``q``.

    Raises :class:`SingularityError` when some |X_i| < ``singular_tol`` [m] (xi_x, xi_y blow up).
    """
    qq = team.check_q(q)
    locked, jac, gens, body = _parts(team).call_all(qq)
    X = body[0]
    check_singularity(X, singular_tol)
    xi_h = shape_basis(gens, qq[2::DOF_PER_ROBOT])
    return Decomposition(q=qq, locked=locked, xi_h=xi_h, X=X, grasp_jacobian=jac)


def shape_mode_closed_form(team: Team, q: ArrayLike) -> FloatArray:
    """The thesis's closed-form shape vector for N = 3 (DESIGN.md §2), shape (15,).

    Robot i's block, (i, j, k) cyclic, S = sin(phi_j - phi_k):
    [cos(phi_i) S, sin(phi_i) S, -Y_i S, -Y_i S, -l2_i sin(alpha_i + beta_i) S].
    """
    if team.n_robots != 3:
        raise ConfigurationError(
            f"the closed-form shape mode is the thesis's N = 3 formula; this team has "
            f"N = {team.n_robots} (use decompose(team, q).xi_h for any N)"
        )
    qq = team.check_q(q)
    Y = team.arm_body(qq)[:, 1]
    out = np.zeros(15)
    for i in range(3):
        j, k = (i + 1) % 3, (i + 2) % 3
        phi_i, al, be = qq[5 * i + 2], qq[5 * i + 3], qq[5 * i + 4]
        S = np.sin(qq[5 * j + 2] - qq[5 * k + 2])
        out[5 * i : 5 * i + 5] = [
            np.cos(phi_i) * S,
            np.sin(phi_i) * S,
            -Y[i] * S,
            -Y[i] * S,
            -team.l2[i] * np.sin(al + be) * S,
        ]
    return out


def grasp_shape_control(
    decomposition: Decomposition, h: ArrayLike, h_d: ArrayLike, gain: float
) -> FloatArray:
    """Shape-mode input lambda_h = -k (dh/dq xi_h)^T (h - h_d)  (DESIGN.md §2), shape (N-2,).

    With this input d/dt 1/2 |h - h_d|^2 = -k |(dh/dq xi_h)^T (h - h_d)|^2 <= 0.
    """
    if gain < 0:
        raise ConfigurationError(f"grasp gain k must be >= 0, got {gain}")
    err = np.asarray(h, dtype=float) - np.asarray(h_d, dtype=float)
    return -gain * (decomposition.grasp_jacobian @ decomposition.xi_h).T @ err


def mode_velocity(
    team: Team, q: ArrayLike, u: ArrayLike, lambda_h: ArrayLike | None = None
) -> FloatArray:
    """q_dot of the velocity law (thesis 3.6) at ``q``; see :meth:`Decomposition.qdot`."""
    return decompose(team, q).qdot(u, lambda_h)
