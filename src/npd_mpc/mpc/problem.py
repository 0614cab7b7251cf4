"""The MPC problem over the reduced locked-mode model, shared by both backends.

Multiple shooting: the decision vector is ``w = [z_0..z_H, u_0..u_{H-1}, s]`` with the reduced
states z_k (2+3N), the mode inputs u_k (2+2N) and K clearance slacks per stage. The cost is
quadratic in w (so one constant Hessian ``P``; references enter the linear term ``q``):

    sum_k  w_track |(u_x, u_y)_k - v_ref_k|^2 + w_internal |(u^r, u^t)_k|^2
         + w_rate |u_k - u_{k-1}|^2 + w_heading sum_i (phi_ik - phi_ref_i)^2
         + w_goal |p_c,k - goal_k|^2 + w_slack sum s

The constraints are the initial state, the RK4 dynamics, X_i >= mu, joint limits, platform speed /
turn rate / joint-rate bounds (functions of z and u), the clearance rows
``d + grad^T (z_k - zbar_k) + s >= margin`` and a trust region around the linearisation point.

:class:`MpcProblem` builds the QP of one SQP iteration (linearised around ``(zbar, ubar)``) with a
fixed sparsity pattern: :meth:`MpcProblem.qp` returns matrices that tests can inspect without any
solver, and whose CSC data arrays the OSQP backend hands to ``OSQP.update``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike

from ..errors import ConfigurationError
from ..reduced import ReducedModel
from ..team import FloatArray, NumericFunction, arm_xy
from .settings import MpcSettings

__all__ = ["ClearanceRows", "Layout", "MpcProblem", "QpData", "Reference", "wrap_to"]

INF = 1e20  # "no bound" (OSQP clips to its own infinity)


def wrap_to(angle: ArrayLike, around: ArrayLike) -> FloatArray:
    """``angle`` shifted by multiples of 2 pi to lie within pi of ``around`` [rad]."""
    a = np.asarray(angle, dtype=float)
    c = np.asarray(around, dtype=float)
    return c + (a - c + np.pi) % (2 * np.pi) - np.pi


@dataclass(frozen=True)
class Layout:
    """Index layout of the decision vector w = [Z (H+1)*n_z, U H*n_u, S H*K].

    ``k_pairs`` is the number of clearance rows (and slacks) per stage interval."""

    n_z: int
    n_u: int
    horizon: int
    k_pairs: int

    @property
    def n_w(self) -> int:
        """Number of decision variables."""
        return (self.horizon + 1) * self.n_z + self.horizon * self.n_u + self.horizon * self.k_pairs

    @property
    def u0(self) -> int:
        """Offset of u_0 in w."""
        return (self.horizon + 1) * self.n_z

    @property
    def s0(self) -> int:
        """Offset of the first slack in w."""
        return self.u0 + self.horizon * self.n_u

    def z(self, k: int) -> slice:
        """Slice of z_k in w."""
        return slice(k * self.n_z, (k + 1) * self.n_z)

    def u(self, k: int) -> slice:
        """Slice of u_k in w."""
        return slice(self.u0 + k * self.n_u, self.u0 + (k + 1) * self.n_u)

    def split(self, w: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(Z (H+1, n_z), U (H, n_u), S (H, K)) views of w."""
        h = self.horizon
        zz = w[: self.u0].reshape(h + 1, self.n_z)
        uu = w[self.u0 : self.s0].reshape(h, self.n_u)
        ss = w[self.s0 :].reshape(h, self.k_pairs)
        return zz, uu, ss

    def join(self, zz: FloatArray, uu: FloatArray, ss: FloatArray | None = None) -> FloatArray:
        """Stack (Z, U, S) into w (slacks zero when omitted)."""
        s = np.zeros(self.horizon * self.k_pairs) if ss is None else np.ravel(ss)
        return np.concatenate([np.ravel(zz), np.ravel(uu), s])


@dataclass
class Reference:
    """What the cost tracks over the horizon.

    ``v_ref`` (H, 2) commanded object velocity per stage [m/s]; ``phi_ref`` (N,) platform heading
    targets [rad] (already unwrapped near the current headings); ``goal`` (H+1, 2) object-centre
    positions [m] or None; ``u_prev`` (n_u,) the input applied before stage 0 (rate penalty).
    """

    v_ref: FloatArray
    phi_ref: FloatArray
    u_prev: FloatArray
    goal: FloatArray | None = None


@dataclass
class ClearanceRows:
    """Linearised clearance rows, R per stage interval (row block k = 0..H-1 lies between z_k
    and z_{k+1}).

    Row j of block k constrains the linearised distance at ``theta[j] z_k + (1 - theta[j])
    z_{k+1}``: theta = 0 for the stage point z_{k+1}, 0.5 for the midpoint.
    ``distance`` (H, R) [m] at the linearisation point, ``grad`` (H, R, n_z) d(distance)/dz,
    ``active`` (H, R) bool (inactive rows are padding). ``labels`` names the pairs (for logs);
    ``point`` (H+1, n_z) the trajectory the rows were linearised at, or ``offset`` (H, R) the
    constants c of rows ``distance ~ c + grad^T zmix`` when rows come from different points.
    """

    distance: FloatArray
    grad: FloatArray
    active: np.ndarray
    theta: FloatArray
    labels: list[list[str]] = field(default_factory=list)
    point: FloatArray | None = None
    offset: FloatArray | None = None

    @classmethod
    def empty(cls, horizon: int, rows: int, n_z: int, theta: ArrayLike | None = None) -> ClearanceRows:
        """No active clearance row."""
        th = np.zeros(rows) if theta is None else np.asarray(theta, dtype=float)
        return cls(
            np.full((horizon, rows), np.inf),
            np.zeros((horizon, rows, n_z)),
            np.zeros((horizon, rows), dtype=bool),
            th,
        )

    def mixed(self, zz: FloatArray) -> FloatArray:
        """theta z_k + (1 - theta) z_{k+1} for every row: (H, R, n_z)."""
        th = self.theta[None, :, None]
        return th * zz[:-1, None, :] + (1.0 - th) * zz[1:, None, :]

    def linear_offset(self, zz: FloatArray) -> FloatArray:
        """grad^T (mixed point of zz) per row, (H, R)."""
        return np.einsum("hrn,hrn->hr", self.grad, self.mixed(zz))

    def constant(self, zbar: FloatArray) -> FloatArray:
        """c (H, R) of the affine rows  distance(z) ~ c + grad^T zmix: ``offset`` when the rows
        carry their own linearisation points, else from ``point`` (or ``zbar``)."""
        if self.offset is not None:
            return self.offset
        base = zbar if self.point is None else self.point
        return self.distance - self.linear_offset(base)

    def predicted(self, zz: FloatArray) -> FloatArray:
        """Linearised distances (H, R) [m] at states zz (H+1, n_z)."""
        return self.constant(zz) + self.linear_offset(zz)

    @property
    def min_distance(self) -> float:
        """Smallest active distance [m] (inf if none)."""
        return float(self.distance[self.active].min()) if self.active.any() else math.inf


@dataclass
class QpData:
    """One QP  min 1/2 w'Pw + q'w  s.t.  l <= A w <= u  (P upper-triangular CSC)."""

    P: sp.csc_matrix
    q: FloatArray
    A: sp.csc_matrix
    l: FloatArray  # noqa: E741 - OSQP's name for the lower bounds
    u: FloatArray
    row_blocks: dict[str, slice]


class _Pattern:
    """COO triplets in a fixed order, mapped once onto the CSC data order."""

    def __init__(self) -> None:
        self.rows: list[np.ndarray] = []
        self.cols: list[np.ndarray] = []
        self.n_rows = 0
        self.blocks: dict[str, slice] = {}

    def add_rows(self, name: str, n: int) -> int:
        start = self.n_rows
        self.n_rows += n
        self.blocks[name] = slice(start, self.n_rows)
        return start

    def add(self, rows: ArrayLike, cols: ArrayLike) -> None:
        r = np.asarray(rows, dtype=np.int64).ravel()
        c = np.asarray(cols, dtype=np.int64).ravel()
        self.rows.append(r)
        self.cols.append(c)

    def finish(self, n_cols: int) -> tuple[sp.csc_matrix, np.ndarray]:
        rows = np.concatenate(self.rows)
        cols = np.concatenate(self.cols)
        slot = np.arange(1, rows.size + 1, dtype=float)
        m = sp.coo_matrix((slot, (rows, cols)), shape=(self.n_rows, n_cols)).tocsc()
        if m.nnz != rows.size:
            raise RuntimeError("internal error: duplicate entries in the QP pattern")
        m.sort_indices()
        perm = m.data.astype(np.int64) - 1
        return m, perm


class MpcProblem:
    """The MPC problem of one team and grasp (fixed horizon, step and settings).

    Parameters
    ----------
    model: the reduced model (its offsets fix the grasp).
    settings: horizon, step, weights, limits.
    horizon, step: override ``settings.horizon`` / ``settings.step`` (e.g. for offline planning).
    """

    def __init__(
        self,
        model: ReducedModel,
        settings: MpcSettings,
        *,
        horizon: int | None = None,
        step: float | None = None,
    ) -> None:
        self.model = model
        self.settings = settings
        self.team = model.team
        self.n = self.team.n_robots
        self.horizon = int(horizon if horizon is not None else settings.horizon)
        self.step = float(step if step is not None else settings.step)
        if self.horizon < 2 or not self.step > 0:
            raise ConfigurationError(
                f"MPC horizon must be >= 2 and step > 0 s, got {self.horizon}, {self.step}"
            )
        #: time of each stage point z_0..z_H from the start of the horizon [s] (H+1,)
        self.stage_times = self.step * np.arange(self.horizon + 1, dtype=float)
        rows = settings.pairs_per_stage * (2 if settings.midpoints else 1)
        self.layout = Layout(model.n_z, model.n_u, self.horizon, rows)
        self._build_functions()
        self._build_pattern()
        self._build_cost()

    # ------------------------------------------------------------------ symbolic pieces
    def rates_expr(self, z: ca.SX, u: ca.SX) -> ca.SX:
        """(v_i, w_i, alpha_dot_i, beta_dot_i) per robot (4N,) as functions of (z, u)."""
        zdot = self.model.dynamics_expr(z, u)
        q = self.model.q_expr(z)
        rows = []
        for i in range(self.n):
            pos = q[5 * i : 5 * i + 2]
            phi = z[2 + 3 * i]
            vel = ca.jtimes(pos, z, zdot)
            rows += [
                ca.cos(phi) * vel[0] + ca.sin(phi) * vel[1],
                zdot[2 + 3 * i],
                zdot[3 + 3 * i],
                zdot[4 + 3 * i],
            ]
        return ca.vertcat(*rows)

    def arm_x_expr(self, z: ca.SX) -> ca.SX:
        """Body-frame X_i of every arm (N,) [m]."""
        xs = []
        for i in range(self.n):
            bx, _ = arm_xy(self.team.l1[i], self.team.l2[i], z[3 + 3 * i], z[4 + 3 * i])
            xs.append(bx)
        return ca.vertcat(*xs)

    def rate_limits(self) -> FloatArray:
        """Bounds on |v_i|, |w_i|, |alpha_dot_i|, |beta_dot_i| stacked like :meth:`rates_expr`."""
        s = self.settings
        return np.tile([s.v_max, s.w_max, s.joint_rate_max, s.joint_rate_max], self.n)

    def _build_functions(self) -> None:
        nz, nu, h = self.model.n_z, self.model.n_u, self.horizon
        z = ca.SX.sym("z", nz)
        u = ca.SX.sym("u", nu)
        f_next = self.model.sym["rk4"](z, u, self.step)
        ja = ca.jacobian(f_next, z)
        jb = ca.jacobian(f_next, u)
        g = self.rates_expr(z, u)
        gz = ca.jacobian(g, z)
        gu = ca.jacobian(g, u)
        x = self.arm_x_expr(z)
        dx = ca.jacobian(x, z)
        self.sp_a, self.sp_b = ja.sparsity(), jb.sparsity()
        self.sp_gz, self.sp_gu, self.sp_dx = gz.sparsity(), gu.sparsity(), dx.sparsity()
        # each Jacobian's structural nonzeros as one column, in CasADi's nonzero order
        cols = [ca.SX(m.nz[:]) if m.nnz() else ca.SX(0, 1) for m in (ja, jb, gz, gu, dx)]
        stage_out = ca.vertcat(f_next, cols[0], cols[1], g, cols[2], cols[3])
        state_out = ca.vertcat(x, cols[4])
        stage = ca.Function("mpc_stage", [z, u], [stage_out])
        state = ca.Function("mpc_state", [z], [state_out])
        self._sizes = [nz, ja.nnz(), jb.nnz(), 4 * self.n, gz.nnz(), gu.nnz()]
        self._state_sizes = [self.n, dx.nnz()]
        self.stage_fn = stage
        self.state_fn = state
        self._stage_map = NumericFunction(stage.map(h))
        self._state_map = NumericFunction(state.map(h))
        zs = ca.MX.sym("z0", nz)
        us = ca.MX.sym("U", nu, h)
        roll = self.model.sym["rk4"].mapaccum("roll", h)
        self._roll = NumericFunction(
            ca.Function("rollout", [zs, us], [roll(zs, us, self.step)]).expand()
        )

    def rollout(self, z0: ArrayLike, uu: ArrayLike) -> FloatArray:
        """States z_0..z_H (H+1, n_z) of the reduced model under inputs ``uu`` (H, n_u)."""
        z0 = np.asarray(z0, dtype=float)
        out = np.asarray(self._roll(z0, np.asarray(uu, dtype=float).T))
        return np.vstack([z0, out.T])

    # ------------------------------------------------------------------ pattern
    def _build_pattern(self) -> None:
        lay = self.layout
        nz, nu, h, kp, n = lay.n_z, lay.n_u, lay.horizon, lay.k_pairs, self.n
        pat = _Pattern()
        # identity rows on every variable: initial state, state and input boxes, slacks >= 0
        r0 = pat.add_rows("box", lay.n_w)
        pat.add(r0 + np.arange(lay.n_w), np.arange(lay.n_w))
        # dynamics z_{k+1} - A_k z_k - B_k u_k = c_k
        r_dyn = pat.add_rows("dynamics", h * nz)
        ks = np.arange(h)
        pat.add(r_dyn + np.arange(h * nz), nz + np.arange(h * nz))
        ar, ac = (np.asarray(v) for v in self.sp_a.get_triplet())
        pat.add(r_dyn + ks[:, None] * nz + ar[None, :], ks[:, None] * nz + ac[None, :])
        br, bc = (np.asarray(v) for v in self.sp_b.get_triplet())
        pat.add(r_dyn + ks[:, None] * nz + br[None, :], lay.u0 + ks[:, None] * nu + bc[None, :])
        # X_i >= mu at z_1..z_H
        r_x = pat.add_rows("arm_x", h * n)
        xr, xc = (np.asarray(v) for v in self.sp_dx.get_triplet())
        pat.add(r_x + ks[:, None] * n + xr[None, :], (ks[:, None] + 1) * nz + xc[None, :])
        # platform speed, turn rate, joint rates at (z_k, u_k), k = 0..H-1
        r_g = pat.add_rows("rates", h * 4 * n)
        gzr, gzc = (np.asarray(v) for v in self.sp_gz.get_triplet())
        pat.add(r_g + ks[:, None] * 4 * n + gzr[None, :], ks[:, None] * nz + gzc[None, :])
        gur, guc = (np.asarray(v) for v in self.sp_gu.get_triplet())
        pat.add(r_g + ks[:, None] * 4 * n + gur[None, :], lay.u0 + ks[:, None] * nu + guc[None, :])
        # clearance rows (R per stage interval k), dense in z_k and z_{k+1}, plus their slack
        r_c = pat.add_rows("clearance", h * kp)
        rows = r_c + np.arange(h * kp)
        zcols = np.tile(np.arange(nz), h * kp)
        pat.add(np.repeat(rows, nz), np.repeat(ks, kp * nz) * nz + zcols)
        pat.add(np.repeat(rows, nz), (np.repeat(ks, kp * nz) + 1) * nz + zcols)
        pat.add(rows, lay.s0 + np.arange(h * kp))
        self.A_pattern, self._perm = pat.finish(lay.n_w)
        self.row_blocks = pat.blocks
        self.n_rows = pat.n_rows

    def _a_values(
        self, stage: list[FloatArray], state: list[FloatArray], clear: ClearanceRows
    ) -> FloatArray:
        lay = self.layout
        _, a_nz, b_nz, _, gz_nz, gu_nz = stage
        _, dx_nz = state
        grad = np.where(clear.active[:, :, None], clear.grad, 0.0)
        th = clear.theta[None, :, None]
        vals = np.concatenate(
            [
                np.ones(lay.n_w),
                np.ones(lay.horizon * lay.n_z),
                -a_nz.T.ravel(),
                -b_nz.T.ravel(),
                dx_nz.T.ravel(),
                gz_nz.T.ravel(),
                gu_nz.T.ravel(),
                (th * grad).ravel(),
                ((1.0 - th) * grad).ravel(),
                np.ones(lay.horizon * lay.k_pairs),
            ]
        )
        return vals[self._perm]

    # ------------------------------------------------------------------ cost
    def _build_cost(self) -> None:
        s, lay, n = self.settings, self.layout, self.n
        diag = np.zeros(lay.n_w)
        rate = s.w_rate
        off = []  # (i, j, value) of the upper triangle, i < j
        for k in range(lay.horizon):
            iu = lay.u(k).start
            diag[iu : iu + 2] += s.w_track
            diag[iu + 2 : iu + lay.n_u] += s.w_internal
            diag[iu : iu + lay.n_u] += rate * (2.0 if k < lay.horizon - 1 else 1.0)
            if k > 0 and rate > 0:
                prev = lay.u(k - 1).start
                off += [(prev + j, iu + j, -rate) for j in range(lay.n_u)]
        for k in range(1, lay.horizon + 1):
            wz = s.w_heading * (s.w_terminal if k == lay.horizon else 1.0)
            iz = lay.z(k).start
            diag[iz + 2 + 3 * np.arange(n)] += wz
            diag[iz : iz + 2] += s.w_goal
        self.cost_diag = diag
        rows = list(range(lay.n_w)) + [a for a, _, _ in off]
        cols = list(range(lay.n_w)) + [b for _, b, _ in off]
        vals = list(2.0 * diag) + [2.0 * v for _, _, v in off]
        self.P = sp.csc_matrix((vals, (rows, cols)), shape=(lay.n_w, lay.n_w))
        self.P.sort_indices()
        self._hessian: sp.csc_matrix | None = None
        prox = np.zeros(lay.n_w)
        prox[lay.z(1).start : lay.s0] = 2.0 * s.w_prox
        self.prox = prox
        #: the QP's Hessian: cost + proximal term on z_1..z_H and u (same sparsity as P)
        self.P_qp = (self.P + sp.diags(prox)).tocsc()
        self.P_qp.sort_indices()

    def hessian(self) -> sp.csc_matrix:
        """The full symmetric cost Hessian (``P`` holds its upper triangle)."""
        if self._hessian is None:
            self._hessian = (self.P + self.P.T - sp.diags(self.P.diagonal())).tocsc()
        return self._hessian

    def q_vector(self, ref: Reference) -> FloatArray:
        """Linear cost term of the QP for references ``ref``."""
        s, lay, n = self.settings, self.layout, self.n
        q = np.zeros(lay.n_w)
        uu = q[lay.u0 : lay.s0].reshape(lay.horizon, lay.n_u)
        uu[:, :2] -= 2.0 * s.w_track * np.asarray(ref.v_ref)
        uu[0, :] -= 2.0 * s.w_rate * np.asarray(ref.u_prev)
        zz = q[: lay.u0].reshape(lay.horizon + 1, lay.n_z)
        wz = np.full(lay.horizon, s.w_heading)
        wz[-1] *= s.w_terminal
        zz[1:, 2 + 3 * np.arange(n)] -= 2.0 * wz[:, None] * np.asarray(ref.phi_ref)[None, :]
        if ref.goal is not None and s.w_goal > 0:
            zz[1:, :2] -= 2.0 * s.w_goal * np.asarray(ref.goal)[1:]
        q[lay.s0 :] = s.w_slack
        return q

    def cost_constant(self, ref: Reference) -> float:
        """Constant part of the cost (so that :meth:`cost` is the full stage sum)."""
        s = self.settings
        c = s.w_track * float(np.sum(np.asarray(ref.v_ref) ** 2))
        c += s.w_rate * float(np.sum(np.asarray(ref.u_prev) ** 2))
        wz = np.full(self.horizon, s.w_heading)
        wz[-1] *= s.w_terminal
        c += float(np.sum(wz) * np.sum(np.asarray(ref.phi_ref) ** 2))
        if ref.goal is not None and s.w_goal > 0:
            c += s.w_goal * float(np.sum(np.asarray(ref.goal)[1:] ** 2))
        return c

    def cost(self, w: FloatArray, ref: Reference) -> float:
        """Full cost of decision vector ``w``."""
        return float(0.5 * w @ (self.hessian() @ w) + self.q_vector(ref) @ w + self.cost_constant(ref))

    # ------------------------------------------------------------------ the QP
    def evaluate(self, zz: FloatArray, uu: FloatArray) -> tuple[list, list]:
        """Stage values and Jacobians at (Z, U): (F, A_nz, B_nz, g, Gz_nz, Gu_nz), (X, dX_nz),
        each (len, H)."""
        out = np.asarray(self._stage_map(zz[:-1].T, uu.T)).reshape(-1, self.horizon, order="F")
        st = np.asarray(self._state_map(zz[1:].T)).reshape(-1, self.horizon, order="F")
        cut = np.cumsum([0] + self._sizes)
        stage = [out[cut[j] : cut[j + 1]] for j in range(len(self._sizes))]
        cut2 = np.cumsum([0] + self._state_sizes)
        state = [st[cut2[j] : cut2[j + 1]] for j in range(len(self._state_sizes))]
        return stage, state

    def qp(
        self,
        z0: ArrayLike,
        zbar: FloatArray,
        ubar: FloatArray,
        ref: Reference,
        clear: ClearanceRows,
        backoff: float = 0.0,
    ) -> QpData:
        """The QP of one SQP iteration linearised at ``(zbar (H+1, n_z), ubar (H, n_u))``.

        ``backoff`` [m] tightens the clearance rows (e.g. by the QP solver's tolerance)."""
        s, lay, n = self.settings, self.layout, self.n
        h, nu, kp = lay.horizon, lay.n_u, lay.k_pairs
        z0 = np.asarray(z0, dtype=float)
        stage, state = self.evaluate(zbar, ubar)
        f_next, a_nz, b_nz, g, gz_nz, gu_nz = stage
        xval, dx_nz = state
        lo = np.full(self.n_rows, -INF)
        hi = np.full(self.n_rows, INF)
        tr = s.trust_region
        # boxes
        zlo = zbar - tr
        zhi = zbar + tr
        for i in range(n):
            a, b = 3 + 3 * i, 4 + 3 * i
            zlo[1:, a] = np.maximum(zlo[1:, a], s.alpha_limits[0])
            zhi[1:, a] = np.minimum(zhi[1:, a], s.alpha_limits[1])
            zlo[1:, b] = np.maximum(zlo[1:, b], s.beta_limits[0])
            zhi[1:, b] = np.minimum(zhi[1:, b], s.beta_limits[1])
        zhi = np.maximum(zhi, zlo)  # a linearisation point outside the limits: allow moving back
        zlo[0] = zhi[0] = z0
        ulim = np.concatenate([[s.u_max, s.u_max], np.full(nu - 2, s.u_internal_max)])
        ulo = np.maximum(ubar - tr, -ulim)
        uhi = np.minimum(ubar + tr, ulim)
        uhi = np.maximum(uhi, ulo)
        box = self.row_blocks["box"]
        lo[box] = np.concatenate([zlo.ravel(), ulo.ravel(), np.zeros(h * kp)])
        hi[box] = np.concatenate([zhi.ravel(), uhi.ravel(), np.full(h * kp, INF)])
        # dynamics: c_k = F(zbar_k, ubar_k) - A zbar_k - B ubar_k
        a_mats = _batched_matvec(self.sp_a, a_nz, zbar[:-1])
        b_mats = _batched_matvec(self.sp_b, b_nz, ubar)
        c = f_next.T - a_mats - b_mats
        dyn = self.row_blocks["dynamics"]
        lo[dyn] = hi[dyn] = c.ravel()
        # X_i >= mu (linearised at zbar_{1..H})
        dxz = _batched_matvec(self.sp_dx, dx_nz, zbar[1:])
        rx = self.row_blocks["arm_x"]
        lo[rx] = (s.mu - xval.T + dxz).ravel()
        # rate bounds
        gzz = _batched_matvec(self.sp_gz, gz_nz, zbar[:-1])
        guu = _batched_matvec(self.sp_gu, gu_nz, ubar)
        lim = self.rate_limits()[None, :]
        base = g.T - gzz - guu
        rg = self.row_blocks["rates"]
        lo[rg] = (-lim - base).ravel()
        hi[rg] = (lim - base).ravel()
        # clearance rows: grad^T zmix + s >= margin - d + grad^T zmix_bar
        rc = self.row_blocks["clearance"]
        lo_c = s.margin + backoff - clear.constant(zbar)
        lo[rc] = np.where(clear.active, lo_c, -INF).ravel()
        ax = self._a_values(stage, state, clear)
        a_mat = sp.csc_matrix(
            (ax, self.A_pattern.indices, self.A_pattern.indptr), shape=self.A_pattern.shape
        )
        qv = self.q_vector(ref) - self.prox * self.layout.join(zbar, ubar)
        return QpData(self.P_qp, qv, a_mat, lo, hi, self.row_blocks)

    # ------------------------------------------------------------------ references
    def reference(
        self,
        z0: ArrayLike,
        velocity: ArrayLike,
        u_prev: ArrayLike | None = None,
        goal: ArrayLike | None = None,
        heading: float | None = None,
    ) -> Reference:
        """References for state ``z0``: track ``velocity`` (2,) [m/s]; when ``goal`` (2,) [m] is
        given, head for it at most at |velocity| and slow down on arrival. The platforms' heading
        target is ``heading`` [rad] if given, else the direction of travel."""
        z0 = np.asarray(z0, dtype=float)
        v = np.asarray(velocity, dtype=float).reshape(2)
        speed = float(np.hypot(*v))
        h = self.horizon
        if goal is None:
            v_ref = np.tile(v, (h, 1))
            goal_path = None
        else:
            g = np.asarray(goal, dtype=float).reshape(2)
            d = g - z0[:2]
            dist = float(np.hypot(*d))
            v_ref = np.zeros((h, 2))
            goal_path = np.zeros((h + 1, 2))
            pos = z0[:2].copy()
            for k in range(h):
                goal_path[k] = pos
                dd = g - pos
                r = float(np.hypot(*dd))
                sp_k = min(speed, r / self.step) if r > 1e-9 else 0.0
                v_ref[k] = dd / r * sp_k if r > 1e-9 else 0.0
                pos = pos + v_ref[k] * self.step
            goal_path[h] = pos
            if dist > 1e-9:
                v = d / dist * speed
        if heading is None:
            heading = math.atan2(v[1], v[0]) if speed > 1e-9 else None
        phis = z0[2::3][: self.n]
        phi_ref = phis.copy() if heading is None else wrap_to(np.full(self.n, heading), phis)
        up = np.zeros(self.model.n_u) if u_prev is None else np.asarray(u_prev, dtype=float)
        return Reference(v_ref=v_ref, phi_ref=phi_ref, u_prev=up, goal=goal_path)


_SCATTER: dict[tuple, tuple[np.ndarray, FloatArray]] = {}


def _scatter(pattern: ca.Sparsity) -> tuple[np.ndarray, FloatArray]:
    """(column of each nonzero, 0/1 matrix adding each nonzero into its row) of ``pattern``,
    built once per pattern."""
    key = (pattern.size1(), pattern.size2(), tuple(pattern.colind()), tuple(pattern.row()))
    hit = _SCATTER.get(key)
    if hit is None:
        if len(_SCATTER) > 256:
            _SCATTER.clear()
        rows, cols = (np.asarray(v) for v in pattern.get_triplet())
        scatter = np.zeros((rows.size, pattern.size1()))
        scatter[np.arange(rows.size), rows] = 1.0
        hit = _SCATTER[key] = (cols, scatter)
    return hit


def _batched_matvec(pattern: ca.Sparsity, nz: FloatArray, x: FloatArray) -> FloatArray:
    """For each stage k: (sparse matrix with nonzeros nz[:, k]) @ x[k]; returns (H, rows)."""
    cols, scatter = _scatter(pattern)
    return (nz.T * x[:, cols]) @ scatter
