"""An independent numpy restatement of DESIGN.md for the tests: the kinematics, the grasp map, the
locked modes, the shape distribution (from its definition D ∩ row(dh/dq), by a null space), an RK4
step of the velocity law (thesis 3.6) (§1-§2), and the reconfiguration bounds (§4.3, §5). Nothing
here calls npd_mpc, so tests can compare the package against it."""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg import null_space, orth


class Reference:
    """Team of N robots with link lengths ``links`` (N, 2); q is (5N,) [x, y, phi, alpha, beta]."""

    def __init__(self, links: np.ndarray) -> None:
        self.l1, self.l2 = np.asarray(links, float).T
        self.n = len(self.l1)

    def blocks(self, q: np.ndarray) -> tuple[np.ndarray, ...]:
        x, y, phi, al, be = np.asarray(q, float).reshape(self.n, 5).T
        return x, y, phi, al, be

    def arm(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(X_i, Y_i): end-effector in the body frame."""
        _, _, _, al, be = self.blocks(q)
        return (self.l1 * np.cos(al) + self.l2 * np.cos(al + be),
                self.l1 * np.sin(al) + self.l2 * np.sin(al + be))

    def ee(self, q: np.ndarray) -> np.ndarray:
        """(N, 2) end-effectors p^e_i = (x_i, y_i) + R(phi_i) (X_i, Y_i)."""
        x, y, phi, _, _ = self.blocks(q)
        X, Y = self.arm(q)
        c, s = np.cos(phi), np.sin(phi)
        return np.column_stack([x + c * X - s * Y, y + s * X + c * Y])

    def h(self, q: np.ndarray) -> np.ndarray:
        """Grasp map [p^e_1 - p^e_2; ...; p^e_{N-1} - p^e_N] (2N-2,)."""
        p = self.ee(q)
        return (p[:-1] - p[1:]).reshape(-1)

    def ee_jacobian(self, q: np.ndarray) -> np.ndarray:
        """d p^e / dq (2N, 5N), written out per robot."""
        _, _, phi, al, be = self.blocks(q)
        X, Y = self.arm(q)
        out = np.zeros((2 * self.n, 5 * self.n))
        for i in range(self.n):
            c, s = np.cos(phi[i]), np.sin(phi[i])
            rot = np.array([[c, -s], [s, c]])
            cols = [
                [1.0, 0.0],
                [0.0, 1.0],
                [-s * X[i] - c * Y[i], c * X[i] - s * Y[i]],
                rot @ [-Y[i], X[i]],
                rot @ [-self.l2[i] * np.sin(al[i] + be[i]), self.l2[i] * np.cos(al[i] + be[i])],
            ]
            out[2 * i : 2 * i + 2, 5 * i : 5 * i + 5] = np.array(cols).T
        return out

    def grasp_jacobian(self, q: np.ndarray) -> np.ndarray:
        je = self.ee_jacobian(q)
        return np.vstack([je[2 * k : 2 * k + 2] - je[2 * k + 2 : 2 * k + 4]
                          for k in range(self.n - 1)])

    def d_basis(self, q: np.ndarray) -> np.ndarray:
        """A basis (5N, 4N) of D = null(A(q)): drive along the heading, phi, alpha, beta."""
        _, _, phi, _, _ = self.blocks(q)
        out = np.zeros((5 * self.n, 4 * self.n))
        for i in range(self.n):
            out[5 * i, 4 * i], out[5 * i + 1, 4 * i] = np.cos(phi[i]), np.sin(phi[i])
            for k in range(3):
                out[5 * i + 2 + k, 4 * i + 1 + k] = 1.0
        return out

    def locked(self, q: np.ndarray) -> np.ndarray:
        """(5N, 2+2N) columns xi_x, xi_y, xi_r_1..N, xi_t_1..N (DESIGN.md §2 closed forms)."""
        _, _, phi, al, be = self.blocks(q)
        X, Y = self.arm(q)
        n = self.n
        out = np.zeros((5 * n, 2 + 2 * n))
        for i in range(n):
            c, s = np.cos(phi[i]), np.sin(phi[i])
            dx, dy = c * X[i] - s * Y[i], s * X[i] + c * Y[i]
            b = slice(5 * i, 5 * i + 5)
            out[b, 0] = [c * dx / X[i], s * dx / X[i], -s / X[i], 0.0, 0.0]
            out[b, 1] = [c * dy / X[i], s * dy / X[i], c / X[i], 0.0, 0.0]
            out[b, 2 + i] = [0.0, 0.0, 1.0, -1.0, 0.0]
            l1l2 = self.l1[i] * self.l2[i]
            out[b, 2 + n + i] = [-l1l2 * c * np.sin(be[i]), -l1l2 * s * np.sin(be[i]), 0.0,
                                 self.l2[i] * np.cos(al[i] + be[i]), -X[i]]
        return out

    def shape_space(self, q: np.ndarray) -> np.ndarray:
        """Orthonormal basis of D ∩ row(dh/dq): D a = J^T b, i.e. null([D, -J^T])."""
        D, J = self.d_basis(q), self.grasp_jacobian(q)
        ns = null_space(np.hstack([D, -J.T]))
        v = D @ ns[: D.shape[1]]
        return orth(v) if v.size else np.zeros((5 * self.n, 0))

    def qdot(self, q: np.ndarray, u: np.ndarray, gain: float = 0.0,
             h_d: np.ndarray | None = None) -> np.ndarray:
        """Velocity law (3.6) with lambda_h = -k (J xi_h)^T (h - h_d): the shape part is
        -k P J^T (h - h_d), P the orthogonal projector onto the shape distribution."""
        qd = self.locked(q) @ np.asarray(u, float)
        if gain > 0 and self.n > 2:
            S = self.shape_space(q)
            qd = qd - gain * S @ (S.T @ (self.grasp_jacobian(q).T @ (self.h(q) - h_d)))
        return qd

    def rk4(self, q: np.ndarray, u: np.ndarray, dt: float, gain: float = 0.0,
            h_d: np.ndarray | None = None) -> np.ndarray:
        k1 = self.qdot(q, u, gain, h_d)
        k2 = self.qdot(q + 0.5 * dt * k1, u, gain, h_d)
        k3 = self.qdot(q + 0.5 * dt * k2, u, gain, h_d)
        k4 = self.qdot(q + dt * k3, u, gain, h_d)
        return q + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


# DESIGN.md §4.3 / §5


def arm_circle(l1: float, l2: float, beta: float) -> tuple[float, float]:
    """Radius R and phase delta of the arm circle: X = R cos(alpha + delta), Y = R sin(...)."""
    R = math.sqrt(l1 * l1 + l2 * l2 + 2 * l1 * l2 * math.cos(beta))
    return R, math.atan2(l2 * math.sin(beta), l1 + l2 * math.cos(beta))


def design_bounds(l1: float, l2: float, alpha0: float, beta: float, Y_d: float, gamma: float,
                   eps1: float, eps2: float, speed: float = 1.0) -> tuple[float, float]:
    """T1bar, T2bar of DESIGN.md §5 for a platform aligned with the travel direction."""
    R, dl = arm_circle(l1, l2, beta)
    X0, Y0 = R * math.cos(alpha0 + dl), R * math.sin(alpha0 + dl)
    X_d = math.sqrt(R * R - Y_d * Y_d)
    mu = min(X0, X_d)
    if abs(Y0 - Y_d) <= eps1:
        return 0.0, 0.0
    t1 = math.log(abs(Y0 - Y_d) / eps1) / (gamma * mu)
    alpha1 = math.asin((Y_d + eps1 * math.copysign(1.0, Y0 - Y_d)) / R) - dl
    phib = abs(alpha0 - alpha1)
    X2 = R * math.cos(alpha1 + dl)
    eta = math.sin(phib) / (phib * X2)
    t2 = math.log(phib / eps2) / (eta * speed) if phib > eps2 else 0.0
    return t1, t2
