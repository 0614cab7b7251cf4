"""The MPC problem over the reduced locked-mode model, shared by both backends.

Multiple shooting: the decision vector is ``w = [z_0..z_H, u_0..u_{H-1}, s]`` with the reduced
states z_k (2+3N), the mode inputs u_k (2+2N) and K clearance slacks per stage. Stage k lasts
``steps[k]`` seconds (``step`` for the first ``fine_stages`` stages, ``coarse_step`` after: fine
near, coarse far). The cost is quadratic in w; its Hessian has a fixed sparsity pattern whose
values depend on the reference (the route's direction enters the contouring blocks):

    sum_k  omega_k [ w_track |(u_x, u_y)_k - v_ref_k|^2 + w_internal |(u^r, u^t)_k|^2 ]
         + w_rate |u_k - u_{k-1}|^2
         + omega_k [ w_heading sum_i (phi_ik - phi_ref_ik)^2 + (p_k - r_k)' W_k (p_k - r_k)
                     + sum_i m_ik ((alpha_ik - alpha_ref_i)^2 + (beta_ik - beta_ref_i)^2)
                     + w_goal |p_c,k - goal_k|^2 ]
         + w_slack sum s

with omega_k = steps[k] / step (integral weighting on the non-uniform grid), the route's
contouring weight W_k = w_contour n_k n_k' + w_lag t_k t_k' (t_k, n_k the route's tangent and
normal at its reference point r_k), posture weights m_ik (the internal reconfiguration targets of
the "stay on the line" candidate) and the terminal stage's heading and route terms multiplied by
``w_terminal`` (the cost-to-go). The constraints are the initial state, the RK4 dynamics,
s_i X_i >= mu (s_i = +-1: an arm that starts behind its platform stays there, as in the thesis's
swing), joint limits, platform speed / turn rate / joint-rate bounds (functions of z and u), the
clearance rows ``d + grad^T (z_k - zbar_k) + s >= margin`` and a trust region around the
linearisation point.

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
from ..jit import compiled
from ..reduced import ReducedModel
from ..team import FloatArray, NumericFunction, arm_xy
from .settings import MpcSettings

__all__ = ["ClearanceRows", "Layout", "MpcProblem", "QpData", "Reference", "arm_x_lower", "wrap_to"]

INF = 1e20  # "no bound" (OSQP clips to its own infinity)


#: How far [m] below its |X_i| an arm that starts inside the band |X_i| < mu is bounded.
X_BAND_SLACK = 1e-3


def arm_x_lower(x_abs: ArrayLike, mu: float) -> FloatArray:
    """The lower bound on s_i X_i of arms at |X_i| = ``x_abs`` [m]: ``mu``, or for an arm
    closer than mu to X = 0 its |X_i| less :data:`X_BAND_SLACK` (it may not get closer, and need
    not reach mu at once: a start inside the band stays solvable). An arm at or above mu gets
    mu, which it satisfies."""
    a = np.asarray(x_abs, dtype=float)
    return np.where(a >= mu, mu, a - X_BAND_SLACK)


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
        w = np.zeros(self.n_w)
        w[: self.u0] = zz.ravel() if type(zz) is np.ndarray else np.ravel(zz)
        w[self.u0 : self.s0] = uu.ravel() if type(uu) is np.ndarray else np.ravel(uu)
        if ss is not None:
            w[self.s0 :] = np.ravel(ss)
        return w


@dataclass
class Reference:
    """What the cost tracks over the horizon (one solve).

    ``v_ref`` (H, 2) object velocity per stage [m/s]; ``phi_ref`` platform heading targets [rad],
    (N,) for every stage or (H, N) per stage k = 1..H (already unwrapped near the current
    headings); ``u_prev`` (n_u,) the input applied before stage 0 (rate penalty); ``goal``
    (H+1, 2) object-centre positions [m] tracked with ``w_goal`` (or None).

    Guided solves add: ``track`` (H+1, 2) route reference points r_k [m] with ``track_weight``
    (H+1, 2, 2) their contouring weights W_k [1/m^2] (row 0 unused); ``posture`` (H+1, N, 2)
    (alpha, beta) targets [rad] with ``posture_weight`` (H+1, N) [1/rad^2] (0: free);
    ``x_sign`` (N,) the side +-1 each arm keeps (X_i >= mu or X_i <= -mu) and ``x_lower`` (N,)
    the bound on s_i X_i [m] (mu, or less when a robot starts inside the band).
    """

    v_ref: FloatArray
    phi_ref: FloatArray
    u_prev: FloatArray
    goal: FloatArray | None = None
    track: FloatArray | None = None
    track_weight: FloatArray | None = None
    posture: FloatArray | None = None
    posture_weight: FloatArray | None = None
    x_sign: FloatArray | None = None
    x_lower: FloatArray | None = None


@dataclass
class ClearanceRows:
    """Linearised clearance rows, R per stage interval (row block k = 0..H-1 lies between z_k
    and z_{k+1}).

    Row j of block k constrains the linearised distance at ``theta[j] z_k + (1 - theta[j])
    z_{k+1}``: theta = 0 for the stage point z_{k+1}, 0.5 for the midpoint.
    ``distance`` (H, R) [m] at the linearisation point, ``grad`` (H, R, n_z) d(distance)/dz,
    ``active`` (H, R) bool (inactive rows are padding). :attr:`labels` names the pairs of each
    block's active rows (for logs); ``point`` (H+1, n_z) the trajectory the rows were linearised
    at, or ``offset`` (H, R) the constants c of rows ``distance ~ c + grad^T zmix`` when rows
    come from different points. ``label_codes`` (H, R; -1 for none) with ``label_table`` (names
    as an object array, and per column the offset into it) name the rows lazily: the names are
    made only when read (a closed-loop step reads only :meth:`pair_names`).
    """

    distance: FloatArray
    grad: FloatArray
    active: np.ndarray
    theta: FloatArray
    point: FloatArray | None = None
    offset: FloatArray | None = None
    label_codes: np.ndarray | None = None
    label_table: tuple[np.ndarray, np.ndarray] | None = None
    _labels: list[list[str]] | None = field(default=None, repr=False)

    def _coded(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """(name table, table index of each coded row in row-major order, (H, R) coded mask),
        or None when the rows carry no codes."""
        codes, table = self.label_codes, self.label_table
        if codes is None or table is None:
            return None
        tab, off = table
        act = codes >= 0
        return tab, (codes + off)[act], act

    @property
    def labels(self) -> list[list[str]]:
        """Per row block, the labels of its active rows in column order."""
        if self._labels is None:
            self._labels = [[] for _ in range(self.distance.shape[0])]
            coded = self._coded()
            if coded is not None and coded[1].size:
                tab, idx, act = coded
                flat = tab[idx].tolist()
                ends = np.cumsum(act.sum(axis=1)).tolist()
                for k, (a, b) in enumerate(zip([0] + ends[:-1], ends)):
                    self._labels[k] += flat[a:b]
        return self._labels

    def pair_names(self) -> list[str]:
        """The distinct labels of every block's active rows, sorted."""
        coded = self._coded() if self._labels is None else None
        if coded is not None:
            tab, idx, _ = coded
            return sorted(tab[np.unique(idx)].tolist())
        return sorted({lab for stage in self.labels for lab in stage})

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

    def min_predicted(self, zz: FloatArray) -> float:
        """Smallest linearised distance [m] of the active rows at states zz (H+1, n_z): the
        minimum of :meth:`predicted` over the active rows (inf if none)."""
        if not self.active.any():
            return math.inf
        # grad^T z_k and grad^T z_{k+1} of every row: two batched products
        at_k = np.matmul(self.grad, zz[:-1, :, None])[..., 0]
        at_next = np.matmul(self.grad, zz[1:, :, None])[..., 0]
        val = self.constant(zz) + self.theta * at_k + (1.0 - self.theta) * at_next
        return float(val[self.active].min())

    @property
    def min_distance(self) -> float:
        """Smallest active distance [m] (inf if none)."""
        return float(self.distance[self.active].min()) if self.active.any() else math.inf


#: Largest constraint-matrix entry of a QP handed to a solver. The rows are unit-scale (the
#: entries of normal QPs stay below ~1e2 on the generated families); a linearisation point near
#: an arm singularity (X_i = 0, where a heading rate grows like 1/X_i) gives dynamics entries of
#: 1e7-1e10, which OSQP cannot factorise (it prints "KKT matrix is not quasidefinite") and no
#: solver answers to any use: such a QP fails at once.
QP_ENTRY_LIMIT = 1e6


@dataclass
class QpData:
    """One QP  min 1/2 w'Pw + q'w  s.t.  l <= A w <= u  (P upper-triangular CSC)."""

    P: sp.csc_matrix
    q: FloatArray
    A: sp.csc_matrix
    l: FloatArray  # noqa: E741 - OSQP's name for the lower bounds
    u: FloatArray
    row_blocks: dict[str, slice]
    #: the linearisation point as a decision vector (slacks zero), when the QP has one
    w_bar: FloatArray | None = None

    def out_of_range(self, limit: float = QP_ENTRY_LIMIT) -> str | None:
        """Why the QP is not worth a solver's time, or None: a non-finite entry, or a
        constraint-matrix entry beyond ``limit`` (:data:`QP_ENTRY_LIMIT`)."""
        a = self.A.data
        big = float(np.abs(a).max()) if a.size else 0.0  # nan or inf when an entry is
        if not (math.isfinite(big) and np.isfinite(self.P.data).all()
                and np.isfinite(self.q).all()):
            return "QP data not finite (the linearisation point left the model's range)"
        if big > limit:
            k = int(np.argmax(np.abs(a)))
            row = int(self.A.indices[k])  # CSC: the row of data entry k
            block = next((name for name, sl in self.row_blocks.items()
                          if sl.start <= row < sl.stop), "constraint")
            return (f"linearisation out of range: a {block} row has an entry of {big:.3g} "
                    f"(> {limit:g}): the plan's rollout nears an arm singularity X_i = 0")
        return None

    def centred(self, origin: FloatArray) -> QpData:
        """The same QP in the variables w' = w - ``origin``: the linear term q + H origin (H the
        full Hessian of the upper triangle P), the finite bounds less A origin. Its solution is
        the original's less ``origin``, with the same duals and residuals. A solver with relative
        tolerances (OSQP's ``eps_rel``) is then as accurate wherever the world's origin is."""
        p = self.P
        h_o = p @ origin + p.T @ origin - p.diagonal() * origin
        shift = self.A @ origin
        lo = np.where(self.l > -INF, self.l - shift, self.l)  # "no bound" stays
        hi = np.where(self.u < INF, self.u - shift, self.u)
        w_bar = None if self.w_bar is None else self.w_bar - origin
        return QpData(p, self.q + h_o, self.A, lo, hi, self.row_blocks, w_bar)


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
    """The MPC problem of one team and grasp (fixed horizon, step lengths and settings).

    Parameters
    ----------
    model: the reduced model (its offsets fix the grasp).
    settings: horizon, step lengths, weights, limits.
    horizon, step: override ``settings.horizon`` / ``settings.step`` (e.g. for offline planning);
        an override of either gives a uniform grid unless ``steps`` is given.
    steps: the stage lengths (H,) [s] explicitly (then ``horizon`` and ``step`` follow from it).
    """

    def __init__(
        self,
        model: ReducedModel,
        settings: MpcSettings,
        *,
        horizon: int | None = None,
        step: float | None = None,
        steps: ArrayLike | None = None,
    ) -> None:
        self.model = model
        self.settings = settings
        self.team = model.team
        self.n = self.team.n_robots
        if steps is not None:
            hs = np.asarray(steps, dtype=float).reshape(-1)
        elif horizon is not None or step is not None:
            hs = np.full(int(horizon if horizon is not None else settings.horizon),
                         float(step if step is not None else settings.step))
        else:
            hs = settings.stage_steps()
        if hs.size < 2 or not np.all(hs > 0) or not np.all(np.isfinite(hs)):
            raise ConfigurationError(
                f"MPC horizon must have >= 2 stages of positive length [s], got {hs.tolist()}"
            )
        #: length of each stage [s] (H,)
        self.steps = hs
        self.horizon = int(hs.size)
        #: the first (finest) stage length [s]; the cost weights are per this step
        self.step = float(hs[0])
        #: time of each stage point z_0..z_H from the start of the horizon [s] (H+1,)
        self.stage_times = np.concatenate([[0.0], np.cumsum(hs)])
        #: integral weight of stage k, steps[k] / step (H,)
        self.omega = hs / self.step
        rows = settings.pairs_per_stage * (2 if settings.midpoints else 1)
        self.layout = Layout(model.n_z, model.n_u, self.horizon, rows)
        #: weight of z_k in each clearance row of a stage interval (0: the stage point z_{k+1},
        #: 0.5: the midpoint rows, which come last; as :attr:`ClearanceModel.theta`)
        self.row_theta = np.zeros(rows)
        if settings.midpoints:
            self.row_theta[settings.pairs_per_stage :] = 0.5
        self._build_functions()
        self._build_pattern()
        self._build_assembly()
        self._build_cost()

    @property
    def uniform(self) -> bool:
        """True when every stage has the same length."""
        return bool(np.all(self.steps == self.steps[0]))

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

    def arm_x(self, z: ArrayLike) -> FloatArray:
        """Body-frame X_i (N,) [m] of reduced state z."""
        zz = np.asarray(z, dtype=float)
        al, be = zz[3::3][: self.n], zz[4::3][: self.n]
        return self.team.l1 * np.cos(al) + self.team.l2 * np.cos(al + be)

    def rate_limits(self) -> FloatArray:
        """Bounds on |v_i|, |w_i|, |alpha_dot_i|, |beta_dot_i| stacked like :meth:`rates_expr`."""
        s = self.settings
        return np.tile([s.v_max, s.w_max, s.joint_rate_max, s.joint_rate_max], self.n)

    def _build_functions(self) -> None:
        nz, nu, h = self.model.n_z, self.model.n_u, self.horizon
        z = ca.SX.sym("z", nz)
        u = ca.SX.sym("u", nu)
        dt = ca.SX.sym("dt")
        f_next = self.model.sym["rk4"](z, u, dt)
        ja = ca.jacobian(f_next, z)
        jb = ca.jacobian(f_next, u)
        g = self.rates_expr(z, u)
        gz = ca.jacobian(g, z)
        gu = ca.jacobian(g, u)
        x = self.arm_x_expr(z)
        dx = ca.jacobian(x, z)
        self.sp_a, self.sp_b = ja.sparsity(), jb.sparsity()
        self.sp_gz, self.sp_gu, self.sp_dx = gz.sparsity(), gu.sparsity(), dx.sparsity()
        # each Jacobian's structural nonzeros as one column, in CasADi's nonzero order, and
        # the affine parts of the linearised rows (dynamics c = F - A z - B u, rates
        # g - Gz z - Gu u, arm X - dX z), so that one mapped call gives every stage's numbers
        cols = [ca.SX(m.nz[:]) if m.nnz() else ca.SX(0, 1) for m in (ja, jb, gz, gu, dx)]
        stage_out = [f_next - ca.mtimes(ja, z) - ca.mtimes(jb, u), cols[0], cols[1],
                     g - ca.mtimes(gz, z) - ca.mtimes(gu, u), cols[2], cols[3]]
        state_out = [x - ca.mtimes(dx, z), cols[4]]
        stage = ca.Function("mpc_stage", [z, u, dt], stage_out)
        state = ca.Function("mpc_state", [z], state_out)
        self.stage_fn = stage
        self.state_fn = state
        self._stage_mapped = compiled(stage.map(h))
        self._state_mapped = compiled(state.map(h))
        self._stage_map = NumericFunction(self._stage_mapped)
        self._state_map = NumericFunction(self._state_mapped)
        zs = ca.MX.sym("z0", nz)
        us = ca.MX.sym("U", nu, h)
        hs = ca.MX.sym("h", 1, h)
        roll = self.model.sym["rk4"].mapaccum("roll", h)
        self._roll = NumericFunction(
            compiled(ca.Function("rollout", [zs, us, hs], [roll(zs, us, hs)]).expand())
        )
        #: robot of each nonzero of dX/dz (to flip the sign of an arm's X row)
        self._dx_robot = np.asarray(self.sp_dx.get_triplet()[0], dtype=np.int64)

    def rollout(self, z0: ArrayLike, uu: ArrayLike) -> FloatArray:
        """States z_0..z_H (H+1, n_z) of the reduced model under inputs ``uu`` (H, n_u)."""
        z0 = np.asarray(z0, dtype=float)
        out = np.asarray(self._roll(z0, np.asarray(uu, dtype=float).T, self.steps))
        return np.vstack([z0, out.reshape(-1, self.horizon).T])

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
        # s_i X_i >= lower at z_1..z_H
        r_x = pat.add_rows("arm_x", h * n)
        xr, xc = (np.asarray(v) for v in self.sp_dx.get_triplet())
        pat.add(r_x + ks[:, None] * n + xr[None, :], (ks[:, None] + 1) * nz + xc[None, :])
        # platform speed, turn rate, joint rates at (z_k, u_k), k = 0..H-1
        r_g = pat.add_rows("rates", h * 4 * n)
        gzr, gzc = (np.asarray(v) for v in self.sp_gz.get_triplet())
        pat.add(r_g + ks[:, None] * 4 * n + gzr[None, :], ks[:, None] * nz + gzc[None, :])
        gur, guc = (np.asarray(v) for v in self.sp_gu.get_triplet())
        pat.add(r_g + ks[:, None] * 4 * n + gur[None, :], lay.u0 + ks[:, None] * nu + guc[None, :])
        # clearance rows (R per stage interval k), dense in z_{k+1} and, for the midpoint rows
        # (theta > 0), in z_k, plus their slack
        r_c = pat.add_rows("clearance", h * kp)
        rows = (r_c + np.arange(h * kp)).reshape(h, kp)
        mid = self.row_theta > 0
        zk = np.repeat(rows[:, mid].ravel(), nz)
        pat.add(zk, (np.repeat(ks, int(mid.sum()) * nz) * nz + np.tile(np.arange(nz), zk.size // nz)))
        pat.add(np.repeat(rows.ravel(), nz),
                (np.repeat(ks, kp * nz) + 1) * nz + np.tile(np.arange(nz), h * kp))
        pat.add(rows.ravel(), lay.s0 + np.arange(h * kp))
        self.A_pattern, self._perm = pat.finish(lay.n_w)
        self.row_blocks = pat.blocks
        self.n_rows = pat.n_rows
        self._ones_head = np.ones(lay.n_w + h * nz)  # the box rows and z_{k+1} in the dynamics
        self._ones_tail = np.ones(h * kp)  # the slacks in the clearance rows
        # the bounds that do not depend on the linearisation point
        s = self.settings
        zlim = np.full((2, h + 1, nz), INF)
        zlim[0] *= -1.0
        for j, (lo_j, hi_j) in ((3, s.alpha_limits), (4, s.beta_limits)):
            zlim[0, 1:, j::3][:, :n] = lo_j
            zlim[1, 1:, j::3][:, :n] = hi_j
        self._zlim = zlim
        self._ulim = np.concatenate([[s.u_max, s.u_max], np.full(nu - 2, s.u_internal_max)])
        self._rate_lim = self.rate_limits()[None, :]
        self._slack_lo, self._slack_hi = np.zeros(h * kp), np.full(h * kp, INF)

    def _build_assembly(self) -> None:
        """One CasADi function (vector operations in CasADi's MX machine around the compiled
        stage functions) from the linearisation point and the clearance rows to the QP's
        constraint values in CSC order and its bounds: what :meth:`qp` would otherwise assemble
        in some forty numpy calls. The same operations in the same order as :meth:`_a_values`
        and the bounds of :meth:`qp_bounds` (checked to be identical in the tests)."""
        lay, n, s = self.layout, self.n, self.settings
        h, nz, nu, kp = lay.horizon, lay.n_z, lay.n_u, lay.k_pairs
        zb = ca.MX.sym("zbar", nz, h + 1)
        ub = ca.MX.sym("ubar", nu, h)
        z0 = ca.MX.sym("z0", nz)
        grad = ca.MX.sym("grad", nz, h * kp)  # column k R + r: row r of stage interval k
        act = ca.MX.sym("active", 1, h * kp)  # 1 / 0
        lo_c = ca.MX.sym("lo_c", h * kp)  # the clearance rows' lower bounds where active
        sign = ca.MX.sym("sign", n)
        lower = ca.MX.sym("lower", n)
        theta = ca.MX.sym("theta", 1, kp)
        steps = ca.DM(self.steps).T
        c_dyn, a_nz, b_nz, g0, gz_nz, gu_nz = self._stage_mapped(zb[:, :h], ub, steps)
        x0, dx_nz = self._state_mapped(zb[:, 1:])
        tr = float(s.trust_region)
        zlim_lo, zlim_hi = ca.DM(self._zlim[0].T), ca.DM(self._zlim[1].T)
        zlo = ca.fmax(zb - tr, zlim_lo)
        zhi = ca.fmax(ca.fmin(zb + tr, zlim_hi), zlo)
        zlo = ca.horzcat(z0, zlo[:, 1:])
        zhi = ca.horzcat(z0, zhi[:, 1:])
        ulim = ca.repmat(ca.DM(self._ulim), 1, h)
        ulo = ca.fmax(ub - tr, -ulim)
        uhi = ca.fmax(ca.fmin(ub + tr, ulim), ulo)
        x_lo = ca.repmat(lower, 1, h) - ca.repmat(sign, 1, h) * x0
        rlim = ca.repmat(ca.DM(self._rate_lim.ravel()), 1, h)
        inf_x, inf_c = ca.DM.ones(h * n) * INF, ca.DM.ones(h * kp) * INF
        lo = ca.vertcat(ca.vec(zlo), ca.vec(ulo), ca.DM(self._slack_lo), ca.vec(c_dyn),
                        ca.vec(x_lo), ca.vec(-rlim - g0), lo_c)
        hi = ca.vertcat(ca.vec(zhi), ca.vec(uhi), ca.DM(self._slack_hi), ca.vec(c_dyn),
                        inf_x, ca.vec(rlim - g0), inf_c)
        masked = grad * ca.repmat(act, nz, 1)
        mid_cols = [k * kp + r for k in range(h) for r in range(kp) if self.row_theta[r] > 0]
        th_all = ca.repmat(theta, 1, h)
        th_mid = th_all[:, mid_cols]
        th_next = 1.0 - th_all
        dx_sign = sign[self._dx_robot.tolist()]
        vals = ca.vertcat(
            ca.DM(self._ones_head), -ca.vec(a_nz), -ca.vec(b_nz),
            ca.vec(dx_nz * ca.repmat(dx_sign, 1, h)), ca.vec(gz_nz), ca.vec(gu_nz),
            ca.vec(ca.repmat(th_mid, nz, 1) * masked[:, mid_cols]),
            ca.vec(ca.repmat(th_next, nz, 1) * masked), ca.DM(self._ones_tail),
        )
        a_data = vals[self._perm.tolist()]
        fn = ca.Function("mpc_assembly", [zb, ub, z0, grad, act, lo_c, sign, lower, theta],
                         [a_data, lo, hi])
        self._assembly = NumericFunction(fn)

    def _check_theta(self, clear: ClearanceRows) -> np.ndarray:
        """The midpoint slots (theta > 0 allowed there only), after checking ``clear``."""
        mid = self.row_theta > 0
        if clear.theta.shape != self.row_theta.shape or (clear.theta[~mid] != 0.0).any():
            raise ValueError(
                f"clearance rows with theta {clear.theta.tolist()} do not fit this problem's "
                f"rows (theta may be > 0 only where it is {self.row_theta.tolist()}: the "
                "midpoint rows, last); build them with the ClearanceModel of the same settings "
                "(pairs_per_stage, midpoints)"
            )
        return mid

    def _a_values(
        self, stage: tuple, state: tuple, clear: ClearanceRows, x_sign: FloatArray,
    ) -> FloatArray:
        _, a_nz, b_nz, _, gz_nz, gu_nz = stage
        _, dx_nz = state
        mid = self._check_theta(clear)
        grad = clear.grad * clear.active[:, :, None]
        th = clear.theta[None, :, None]
        vals = np.concatenate(
            [
                self._ones_head,
                -a_nz.T.ravel(),
                -b_nz.T.ravel(),
                (dx_nz * x_sign[self._dx_robot][:, None]).T.ravel(),
                gz_nz.T.ravel(),
                gu_nz.T.ravel(),
                (th[:, mid] * grad[:, mid]).ravel(),
                ((1.0 - th) * grad).ravel(),
                self._ones_tail,
            ]
        )
        return vals[self._perm]

    # ------------------------------------------------------------------ cost
    def _build_cost(self) -> None:
        """The Hessian's fixed pattern (upper triangle): the diagonal, the input-rate couplings
        of consecutive stages and the (x, y) coupling of p_c at every stage point."""
        s, lay = self.settings, self.layout
        h, nu, nz = lay.horizon, lay.n_u, lay.n_z
        diag = np.arange(lay.n_w)
        # (the rate couplings only when they are weighted: a stage-structured solver such as
        # HPIPM cannot couple inputs of consecutive stages)
        rate_i = np.concatenate([lay.u(k - 1).start + np.arange(nu) for k in range(1, h)]) \
            if h > 1 and s.w_rate > 0 else np.zeros(0, dtype=np.int64)
        rate_j = rate_i + nu
        pxy_i = np.arange(h + 1) * nz
        rows = np.concatenate([diag, rate_i, pxy_i])
        cols = np.concatenate([diag, rate_j, pxy_i + 1])
        slot = np.arange(1, rows.size + 1, dtype=float)
        pat = sp.csc_matrix((slot, (rows, cols)), shape=(lay.n_w, lay.n_w))
        pat.sort_indices()
        self._p_perm = pat.data.astype(np.int64) - 1
        self._p_counts = (lay.n_w, rate_i.size, pxy_i.size)
        self.P_pattern = sp.csc_matrix(
            (np.ones(pat.nnz), pat.indices, pat.indptr), shape=pat.shape)
        self._rate_off = np.full(rate_i.size, -2.0 * s.w_rate)
        prox = np.zeros(lay.n_w)
        prox[lay.z(1).start : lay.s0] = 2.0 * s.w_prox
        self.prox = prox
        default = Reference(np.zeros((h, 2)), np.zeros(self.n), np.zeros(nu))
        #: the Hessian's upper triangle for a plain velocity-tracking reference (no route)
        self.P = self.cost_hessian(default)
        self.P_qp = self.cost_hessian(default, proximal=True)
        self._p_cols = np.repeat(np.arange(lay.n_w), np.diff(self.P_pattern.indptr))
        self._p_rows = self.P_pattern.indices.astype(np.int64)
        self._p_half = np.where(self._p_rows == self._p_cols, 0.5, 1.0)
        #: the proximal term's share of the QP Hessian's data (pattern :attr:`P_pattern`)
        self._prox_data = np.concatenate(
            [prox, np.zeros(rate_i.size + pxy_i.size)])[self._p_perm]
        self._hessian: sp.csc_matrix | None = None
        self._cost_cache: tuple[Reference, tuple] | None = None

    def _weights(self) -> _CostWeights:
        """The cost's reference-independent arrays (:class:`_CostWeights`), derived once."""
        w = self.__dict__.get("_cw")
        if w is None:
            w = self._cw = _CostWeights.of(self)
        return w

    def _diag_and_xy(self, ref: Reference) -> tuple[FloatArray, FloatArray]:
        """Half the Hessian's diagonal (n_w,) and the (x, y) couplings (H+1,) for ``ref``."""
        lay, n, cw = self.layout, self.n, self._weights()
        h = lay.horizon
        diag = (cw.diag_goal if ref.goal is not None else cw.diag).copy()
        zz = diag[: lay.u0].reshape(h + 1, lay.n_z)
        if ref.track is not None and ref.track_weight is not None:
            tw = np.asarray(ref.track_weight, dtype=float)
            wt = cw.ws0
            zz[:, 0] += wt * tw[:, 0, 0]
            zz[:, 1] += wt * tw[:, 1, 1]
            xy = wt * tw[:, 0, 1]
        else:
            xy = np.zeros(h + 1)
        if ref.posture_weight is not None:
            pw = np.asarray(ref.posture_weight, dtype=float)
            wt = cw.omega0[:, None] * pw
            zz[:, 3 + 3 * np.arange(n)] += wt
            zz[:, 4 + 3 * np.arange(n)] += wt
        return diag, xy

    def cost_hessian(self, ref: Reference, proximal: bool = False) -> sp.csc_matrix:
        """Upper triangle of the cost Hessian for ``ref`` (pattern :attr:`P_pattern`); with
        ``proximal`` the QP's, which adds the proximal term ``w_prox`` on z_1..z_H and u."""
        diag, xy = self._diag_and_xy(ref)
        d = 2.0 * diag + (self.prox if proximal else 0.0)
        vals = np.concatenate([d, self._rate_off, 2.0 * xy])[self._p_perm]
        return _with_data(self.P_pattern, vals)

    def hessian(self, ref: Reference | None = None) -> sp.csc_matrix:
        """The full symmetric cost Hessian (of ``ref``; default: plain velocity tracking)."""
        if ref is not None:
            p = self.cost_hessian(ref)
            return (p + p.T - sp.diags(p.diagonal())).tocsc()
        if self._hessian is None:
            self._hessian = (self.P + self.P.T - sp.diags(self.P.diagonal())).tocsc()
        return self._hessian

    def _posture_targets(self, ref: Reference) -> FloatArray | None:
        if ref.posture is None or ref.posture_weight is None:
            return None
        return np.nan_to_num(np.asarray(ref.posture, dtype=float))

    def q_vector(self, ref: Reference) -> FloatArray:
        """Linear cost term of the QP for references ``ref``."""
        s, lay, n, cw = self.settings, self.layout, self.n, self._weights()
        h = lay.horizon
        q = cw.q.copy()  # the slacks' w_slack; zero elsewhere
        uu = q[lay.u0 : lay.s0].reshape(h, lay.n_u)
        uu[:, :2] -= cw.q_track * np.asarray(ref.v_ref)
        uu[0, :] -= 2.0 * s.w_rate * np.asarray(ref.u_prev)
        zz = q[: lay.u0].reshape(h + 1, lay.n_z)
        phi = np.asarray(ref.phi_ref, dtype=float)  # (N,) or (H, N): broadcast by the product
        zz[1:, 2 : 2 + 3 * n : 3] -= cw.q_heading * phi
        if ref.goal is not None and s.w_goal > 0:
            zz[1:, :2] -= 2.0 * s.w_goal * self.omega[:, None] * np.asarray(ref.goal)[1:]
        if ref.track is not None and ref.track_weight is not None:
            wt = cw.ws0[:, None, None] * np.asarray(ref.track_weight)
            zz[:, :2] -= 2.0 * np.einsum("kij,kj->ki", wt, np.asarray(ref.track, dtype=float))
        post = self._posture_targets(ref)
        if post is not None:
            wt = cw.omega0[:, None] * np.asarray(ref.posture_weight)
            zz[:, 3 + 3 * np.arange(n)] -= 2.0 * wt * post[:, :, 0]
            zz[:, 4 + 3 * np.arange(n)] -= 2.0 * wt * post[:, :, 1]
        return q

    def cost_constant(self, ref: Reference) -> float:
        """Constant part of the cost (so that :meth:`cost` is the full stage sum)."""
        s, n, h, cw = self.settings, self.n, self.horizon, self._weights()
        c = s.w_track * float((self.omega[:, None] * np.asarray(ref.v_ref) ** 2).sum())
        c += s.w_rate * float((np.asarray(ref.u_prev) ** 2).sum())
        phi = np.asarray(ref.phi_ref, dtype=float)  # (N,) or (H, N): broadcast by the product
        if phi.shape not in ((n,), (h, n)):
            phi = np.broadcast_to(phi, (h, n))
        c += s.w_heading * float((cw.ws[:, None] * phi**2).sum())
        if ref.goal is not None and s.w_goal > 0:
            c += s.w_goal * float(np.sum(self.omega[:, None] * np.asarray(ref.goal)[1:] ** 2))
        if ref.track is not None and ref.track_weight is not None:
            wt = cw.ws0[:, None, None] * np.asarray(ref.track_weight)
            r = np.asarray(ref.track, dtype=float)
            c += float(np.einsum("ki,kij,kj->", r, wt, r))
        post = self._posture_targets(ref)
        if post is not None:
            wt = cw.omega0[:, None] * np.asarray(ref.posture_weight)
            c += float(np.sum(wt[:, :, None] * post**2))
        return c

    def _cost_terms(self, ref: Reference) -> tuple[sp.csc_matrix, FloatArray]:
        """(upper-triangular Hessian, linear term) of the cost for ``ref``; kept
        for the last reference object, which :meth:`qp` and then :meth:`cost` of the same
        solve ask for (a reference is not changed once it is solved for)."""
        hit = self._cost_cache
        if hit is not None and hit[0] is ref:
            return hit[1]
        if _has_guidance(ref):
            terms = (self.cost_hessian(ref), self.q_vector(ref))
        else:
            terms = (self.P, self.q_vector(ref))
        self._cost_cache = (ref, terms)
        return terms

    def cost(self, w: FloatArray, ref: Reference) -> float:
        """Full cost of decision vector ``w``."""
        p, q = self._cost_terms(ref)
        # 1/2 w'Hw with H = P + P' - diag(P) from the upper triangle P alone: the sum over
        # P's nonzeros of p_ij w_i w_j, the diagonal ones halved
        quad = float(p.data @ (self._p_half * w[self._p_rows] * w[self._p_cols]))
        return quad + float(q @ w) + self.cost_constant(ref)

    # ------------------------------------------------------------------ the QP
    def evaluate(self, zz: FloatArray, uu: FloatArray) -> tuple[tuple, tuple]:
        """Stage values and Jacobians at (Z, U): (c, A_nz, B_nz, g0, Gz_nz, Gu_nz) with the
        dynamics' affine part c = F - A z - B u and the rates' g0 = g - Gz z - Gu u, and
        (X0, dX_nz) with X0 = X - dX z, each (len, H)."""
        stage = self._stage_map.call_all(zz[:-1].T, uu.T, self.steps)
        state = self._state_map.call_all(zz[1:].T)
        return stage, state

    def x_bounds(self, z0: ArrayLike, ref: Reference | None = None) -> tuple[FloatArray, FloatArray]:
        """(sign s_i, lower bound on s_i X_i) per robot: from ``ref`` when it carries them, else
        the side each arm is on at ``z0`` and mu — or, for an arm that starts closer than mu to
        X = 0, its starting |X_i| (less 1 mm): it may not get closer, and need not reach mu at
        once (a start inside the band stays solvable)."""
        if ref is not None and ref.x_sign is not None and ref.x_lower is not None:
            return np.asarray(ref.x_sign, dtype=float), np.asarray(ref.x_lower, dtype=float)
        x0 = self.arm_x(z0)
        sign = np.where(x0 < 0.0, -1.0, 1.0)
        return sign, arm_x_lower(np.abs(x0), self.settings.mu)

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
        s = self.settings
        z0 = np.asarray(z0, dtype=float)
        sign, lower = self.x_bounds(z0, ref)
        # clearance rows: grad^T zmix + s >= margin - d + grad^T zmix_bar
        lo_c = np.where(clear.active, s.margin + backoff - clear.constant(zbar), -INF).ravel()
        h, kp, nz = self.horizon, self.layout.k_pairs, self.layout.n_z
        self._check_theta(clear)
        a_data, lo, hi = self._assembly.call_all(
            zbar.T, ubar.T, z0, clear.grad.reshape(h * kp, nz).T,
            clear.active.ravel().astype(float), lo_c, sign, lower, clear.theta)
        a_mat = _with_data(self.A_pattern, a_data)
        p_cost, q_cost = self._cost_terms(ref)
        p_mat = _with_data(p_cost, p_cost.data + self._prox_data) if _has_guidance(ref) \
            else self.P_qp
        w_bar = self.layout.join(zbar, ubar)
        qv = q_cost - self.prox * w_bar
        return QpData(p_mat, qv, a_mat, lo, hi, self.row_blocks, w_bar)

    def qp_bounds(
        self, z0: ArrayLike, zbar: FloatArray, ubar: FloatArray, ref: Reference,
        clear: ClearanceRows, backoff: float = 0.0,
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(constraint values in CSC order, lower and upper bounds) of :meth:`qp`, assembled
        with numpy: the reference the compiled assembly is tested against."""
        s = self.settings
        z0 = np.asarray(z0, dtype=float)
        stage, state = self.evaluate(zbar, ubar)
        c_dyn, _, _, g0, _, _ = stage
        x0, _ = state
        tr = s.trust_region
        # boxes: the trust region within the joint limits (a linearisation point outside them
        # may move back), the initial state fixed
        zlo = np.maximum(zbar - tr, self._zlim[0])
        zhi = np.maximum(np.minimum(zbar + tr, self._zlim[1]), zlo)
        zlo[0] = zhi[0] = z0
        ulo = np.maximum(ubar - tr, -self._ulim)
        uhi = np.maximum(np.minimum(ubar + tr, self._ulim), ulo)
        # dynamics z_{k+1} - A z_k - B u_k = c_k; s_i X_i >= lower_i linearised at zbar_{1..H}
        dyn = c_dyn.T.ravel()
        sign, lower = self.x_bounds(z0, ref)
        x_lo = (lower[None, :] - sign[None, :] * x0.T).ravel()
        # rate bounds -lim <= g0 + Gz z + Gu u <= lim
        base = g0.T
        lo_c = np.where(clear.active, s.margin + backoff - clear.constant(zbar), -INF).ravel()
        n_x, n_c = x_lo.size, lo_c.size
        lo = np.concatenate([zlo.ravel(), ulo.ravel(), self._slack_lo, dyn, x_lo,
                             (-self._rate_lim - base).ravel(), lo_c])
        hi = np.concatenate([zhi.ravel(), uhi.ravel(), self._slack_hi, dyn, np.full(n_x, INF),
                             (self._rate_lim - base).ravel(), np.full(n_c, INF)])
        return self._a_values(stage, state, clear, sign), lo, hi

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
        target is ``heading`` [rad] if given, else the direction of travel (turned by pi for an
        arm behind its platform, X_i < 0, which travels backwards as in the thesis's swing)."""
        z0 = np.asarray(z0, dtype=float)
        v = np.asarray(velocity, dtype=float).reshape(2)
        speed = math.hypot(v[0], v[1])
        h = self.horizon
        if goal is None:
            v_ref = np.repeat(v[None, :], h, axis=0)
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
                sp_k = min(speed, r / self.steps[k]) if r > 1e-9 else 0.0
                v_ref[k] = dd / r * sp_k if r > 1e-9 else 0.0
                pos = pos + v_ref[k] * self.steps[k]
            goal_path[h] = pos
            if dist > 1e-9:
                v = d / dist * speed
        if heading is None:
            heading = math.atan2(v[1], v[0]) if speed > 1e-9 else None
        phis = z0[2::3][: self.n]
        if heading is None:
            phi_ref = phis.copy()
        else:
            back = np.where(self.arm_x(z0) < 0.0, np.pi, 0.0)
            phi_ref = wrap_to(heading + back, phis)
        up = np.zeros(self.model.n_u) if u_prev is None else np.asarray(u_prev, dtype=float)
        return Reference(v_ref=v_ref, phi_ref=phi_ref, u_prev=up, goal=goal_path)


@dataclass(frozen=True)
class _CostWeights:
    """The parts of the cost terms that do not depend on the reference, derived once per
    problem from its settings and stage grid (the same arithmetic, to the bit, as computing
    them on every QP): the state weights, half the Hessian's diagonal without the route and
    posture terms (with and without the goal term), the linear term's slack entries, and weight
    columns."""

    ws: FloatArray  # (H,): integral weight of each stage point z_1..z_H (that of the stage
    #                 leading to it), with the terminal multiplier w_terminal on the last one

    diag: FloatArray  # (n_w,)
    diag_goal: FloatArray  # (n_w,), with the goal term
    q: FloatArray  # (n_w,): w_slack on the slacks, zero elsewhere
    q_track: FloatArray  # (H, 1): 2 w_track omega_k
    q_heading: FloatArray  # (H, 1): 2 w_heading ws_k
    ws0: FloatArray  # (H+1,): 0, then the state weights ws_1..ws_H
    omega0: FloatArray  # (H+1,): 0, then omega_1..omega_H

    @staticmethod
    def of(problem: MpcProblem) -> _CostWeights:
        s, lay, n = problem.settings, problem.layout, problem.n
        h, nu = lay.horizon, lay.n_u
        omega = problem.omega
        ws = omega.copy()
        ws[-1] *= s.w_terminal
        bases = []
        for goal in (False, True):
            diag = np.zeros(lay.n_w)
            uu = diag[lay.u0 : lay.s0].reshape(h, nu)
            uu[:, :2] += s.w_track * omega[:, None]
            uu[:, 2:] += s.w_internal * omega[:, None]
            uu += s.w_rate
            uu[:-1] += s.w_rate
            zz = diag[: lay.u0].reshape(h + 1, lay.n_z)
            zz[1:, 2 + 3 * np.arange(n)] += s.w_heading * ws[:, None]
            if goal:
                zz[1:, :2] += s.w_goal * omega[:, None]
            bases.append(diag)
        q = np.zeros(lay.n_w)
        q[lay.s0 :] = s.w_slack
        out = _CostWeights(
            ws=ws, diag=bases[0], diag_goal=bases[1], q=q,
            q_track=2.0 * s.w_track * omega[:, None],
            q_heading=2.0 * s.w_heading * ws[:, None],
            ws0=np.concatenate([[0.0], ws]), omega0=np.concatenate([[0.0], omega]),
        )
        for a in vars(out).values():
            a.flags.writeable = False
        return out


def _with_data(pattern: sp.csc_matrix, data: FloatArray) -> sp.csc_matrix:
    """A CSC matrix with ``pattern``'s structure (its very index arrays, which the OSQP backend
    recognises without comparing them) and the values ``data``."""
    m = sp.csc_matrix.__new__(sp.csc_matrix)  # no format check: the pattern's own is valid
    m.__dict__.update(pattern.__dict__)
    m.data = np.asarray(data, dtype=float)
    if m.data.shape != pattern.data.shape:
        raise ValueError(f"{m.data.size} values for a pattern of {pattern.nnz} nonzeros")
    return m


def _has_guidance(ref: Reference) -> bool:
    """True when ``ref`` changes the Hessian (route, posture or goal terms)."""
    return ref.track_weight is not None or ref.posture_weight is not None or ref.goal is not None
