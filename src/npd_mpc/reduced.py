"""The reduced locked-mode model: the MPC's prediction model (DESIGN.md §3).

With only the locked modes excited, every end-effector moves with the object, p^e_i = p_c + c_i,
with constant grasp offsets c_i. The reduced state and inputs are

    z = [p_c (2); phi_i, alpha_i, beta_i for each robot]   in R^{2+3N}
    u = [u_x, u_y, u^r_1..u^r_N, u^t_1..u^t_N]            in R^{2+2N}

and the platforms are reconstructed as (x_i, y_i) = p_c + c_i - R(phi_i) (X_i, Y_i). The grasp is
kept exactly by construction.
"""

from __future__ import annotations

from functools import cached_property
from typing import TypeVar

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from .errors import ConfigurationError
from .team import DOF_PER_ROBOT, FloatArray, NumericFunction, Team, arm_xy

#: A CasADi symbol type: the expressions below work on SX and on MX graphs alike.
Sym = TypeVar("Sym", ca.SX, ca.MX)


class ReducedModel:
    """Reduced locked-mode dynamics z_dot = f(z, u) of a team with fixed grasp offsets.

    Parameters
    ----------
    team:
        The team.
    offsets:
        (N, 2) grasp offsets c_i = p^e_i - p_c [m] (constant while only locked modes act).
        Use :meth:`from_q` to take them from a configuration.
    """

    def __init__(self, team: Team, offsets: ArrayLike) -> None:
        off = np.asarray(offsets, dtype=float)
        if off.shape != (team.n_robots, 2) or not np.all(np.isfinite(off)):
            raise ConfigurationError(
                f"grasp offsets must be a finite (N, 2) = ({team.n_robots}, 2) array, "
                f"got shape {off.shape}"
            )
        self.team = team
        self.offsets = off.copy()  # its own, read-only copy (the caller's array stays theirs)
        self.offsets.setflags(write=False)

    @classmethod
    def from_q(cls, team: Team, q: ArrayLike) -> tuple[ReducedModel, FloatArray]:
        """Model whose offsets are the grasp of ``q``, and the reduced state z of ``q``."""
        qq = team.check_q(q)
        ee = team.num.ee_positions(qq).T
        pc = ee.mean(axis=0)
        model = cls(team, ee - pc)
        return model, model.z_from_q(qq)

    # ------------------------------------------------------------------ sizes
    @property
    def n_z(self) -> int:
        """Reduced state dimension 2 + 3N."""
        return 2 + 3 * self.team.n_robots

    @property
    def n_u(self) -> int:
        """Input dimension 2 + 2N."""
        return self.team.n_u

    # ------------------------------------------------------------------ symbolic model
    def dynamics_expr(self, z: Sym, u: Sym) -> Sym:
        """z_dot as a CasADi expression of symbols ``z`` (2+3N) and ``u`` (2+2N)."""
        n = self.team.n_robots
        ux, uy = u[0], u[1]
        rows = [ux, uy]
        for i in range(n):
            phi, al, be = z[2 + 3 * i], z[3 + 3 * i], z[4 + 3 * i]
            bx, _ = arm_xy(self.team.l1[i], self.team.l2[i], al, be)
            ur, ut = u[2 + i], u[2 + n + i]
            rows += [
                (-ca.sin(phi) * ux + ca.cos(phi) * uy) / bx + ur,
                -ur + self.team.l2[i] * ca.cos(al + be) * ut,
                -bx * ut,
            ]
        return ca.vertcat(*rows)

    def q_expr(self, z: Sym) -> Sym:
        """The full configuration q(z) as a CasADi expression."""
        n = self.team.n_robots
        rows = []
        for i in range(n):
            phi, al, be = z[2 + 3 * i], z[3 + 3 * i], z[4 + 3 * i]
            bx, by = arm_xy(self.team.l1[i], self.team.l2[i], al, be)
            c, s = ca.cos(phi), ca.sin(phi)
            x = z[0] + self.offsets[i, 0] - (c * bx - s * by)
            y = z[1] + self.offsets[i, 1] - (s * bx + c * by)
            rows += [x, y, phi, al, be]
        return ca.vertcat(*rows)

    @cached_property
    def sym(self) -> dict[str, ca.Function]:
        """CasADi functions: ``f(z, u) -> z_dot``, ``rk4(z, u, dt) -> z_next``, ``q_of_z(z)``,
        ``dq_dz(z) -> (5N, 2+3N)``."""
        z = ca.SX.sym("z", self.n_z)
        u = ca.SX.sym("u", self.n_u)
        dt = ca.SX.sym("dt")
        f = ca.Function("f", [z, u], [self.dynamics_expr(z, u)], ["z", "u"], ["zdot"])
        k1 = f(z, u)
        k2 = f(z + dt / 2 * k1, u)
        k3 = f(z + dt / 2 * k2, u)
        k4 = f(z + dt * k3, u)
        rk4 = ca.Function(
            "rk4", [z, u, dt], [z + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)], ["z", "u", "dt"], ["z1"]
        )
        qz = self.q_expr(z)
        return {
            "f": f,
            "rk4": rk4,
            "q_of_z": ca.Function("q_of_z", [z], [qz]),
            "dq_dz": ca.Function("dq_dz", [z], [ca.jacobian(qz, z)]),
        }

    @cached_property
    def num(self) -> dict[str, NumericFunction]:
        """Fast numpy evaluations of :attr:`sym` (same keys)."""
        return {k: NumericFunction(v) for k, v in self.sym.items()}

    # ------------------------------------------------------------------ numeric API
    def _check_z(self, z: ArrayLike) -> FloatArray:
        zz = np.asarray(z, dtype=float)
        if zz.shape != (self.n_z,) or not np.all(np.isfinite(zz)):
            raise ConfigurationError(
                f"z must be a finite vector of 2+3N = {self.n_z} entries "
                f"[p_c; (phi, alpha, beta) per robot], got shape {zz.shape}"
            )
        return zz

    def f(self, z: ArrayLike, u: ArrayLike) -> FloatArray:
        """z_dot = f(z, u)."""
        return self.num["f"](self._check_z(z), np.asarray(u, dtype=float))

    def step(self, z: ArrayLike, u: ArrayLike, dt: float) -> FloatArray:
        """One RK4 step of length ``dt`` [s] with ``u`` held constant."""
        return self.num["rk4"](self._check_z(z), np.asarray(u, dtype=float), dt)

    def q_from_z(self, z: ArrayLike) -> FloatArray:
        """The full configuration q (5N,) of reduced state z."""
        return self.num["q_of_z"](self._check_z(z))

    def dq_dz(self, z: ArrayLike) -> FloatArray:
        """Jacobian dq/dz, shape (5N, 2+3N)."""
        return self.num["dq_dz"](self._check_z(z))

    def z_from_q(self, q: ArrayLike) -> FloatArray:
        """Reduced state of q: p_c = mean of end-effectors, and each robot's (phi, alpha, beta)."""
        qq = self.team.check_q(q)
        pc = self.team.num.ee_positions(qq).mean(axis=1)
        angles = qq.reshape(self.team.n_robots, DOF_PER_ROBOT)[:, 2:]
        return np.concatenate([pc, angles.reshape(-1)])
