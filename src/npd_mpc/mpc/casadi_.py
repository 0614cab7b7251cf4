"""IPOPT backend: the nonlinear programme through CasADi ``nlpsol`` (SX graph), built once.

The dynamics (RK4 of the reduced model), X_i >= mu and the platform-speed / turn-rate /
joint-rate bounds stay nonlinear inside IPOPT. The FCL clearances enter as linear rows whose
coefficients are parameters of the NLP, ``a_k^T z_k + s_k >= margin - d_k + a_k^T zbar_k``,
re-linearised by the outer loop (:class:`~npd_mpc.mpc.backend.Backend`). The cost and the variable
layout are the QP's (:class:`~npd_mpc.mpc.problem.MpcProblem`), so both backends solve the same
problem. Warm start: primal and multipliers of the previous solve, shifted.
"""

from __future__ import annotations

import math
import time
from typing import Any

import casadi as ca
import numpy as np

from ..team import FloatArray
from .backend import Backend, Subsolution, stage_index
from .clearance import ClearanceModel
from .problem import INF, ClearanceRows, MpcProblem, Reference

__all__ = ["IpoptBackend", "nlp_bounds"]

_OK = {"Solve_Succeeded": "solved", "Solved_To_Acceptable_Level": "inaccurate"}
_INFEASIBLE = {"Infeasible_Problem_Detected", "Restoration_Failed"}


class IpoptBackend(Backend):
    """Nonlinear MPC with IPOPT (exact dynamics, linearised clearances as parameters)."""

    name = "ipopt"

    def __init__(self, problem: MpcProblem, clearance: ClearanceModel, candidates: int = 1,
                 realtime: bool = True) -> None:
        super().__init__(problem, clearance)
        from .osqp_ import qp_time_limit

        #: wall-time cap of one NLP solve [s] in closed loop: ten times the QP backend's budget,
        #: a safety net against runaway solves (an infeasible start took seconds per step)
        self.time_limit = 10 * qp_time_limit(problem.settings, candidates) if realtime else None
        self._build()
        self._lam_g: FloatArray | None = None
        self._lam_x: FloatArray | None = None

    def _build(self) -> None:
        pr = self.problem
        s = pr.settings
        lay = pr.layout
        h, nz, kp, n = lay.horizon, lay.n_z, lay.k_pairs, pr.n
        w = ca.SX.sym("w", lay.n_w)
        qv = ca.SX.sym("qv", lay.n_w)
        grad = ca.SX.sym("grad", nz * kp * h)
        zs = [w[lay.z(k)] for k in range(h + 1)]
        us = [w[lay.u(k)] for k in range(h)]
        ss = w[lay.s0 :]
        # the cost Hessian's nonzeros (upper triangle, the fixed pattern problem.P_pattern) are
        # parameters: the guided references change them from solve to solve
        pu = pr.P_pattern
        self._p_pattern = pu
        pv = ca.SX.sym("pv", pu.nnz)
        rows = pu.indices
        cols = np.repeat(np.arange(pu.shape[1]), np.diff(pu.indptr))
        half = np.where(rows == cols, 0.5, 1.0)
        obj = ca.dot(pv, ca.DM(half) * w[rows.tolist()] * w[cols.tolist()]) + ca.dot(qv, w)
        rk4 = pr.model.sym["rk4"]
        dyn, xs, rates, clear = [], [], [], []
        for k in range(h):
            dyn.append(zs[k + 1] - rk4(zs[k], us[k], float(pr.steps[k])))
            xs.append(pr.arm_x_expr(zs[k + 1]))
            rates.append(pr.rates_expr(zs[k], us[k]))
            gk = ca.reshape(grad[k * kp * nz : (k + 1) * kp * nz], nz, kp).T  # (R, n_z)
            th = ca.DM(self.clearance.theta)
            mixed = ca.mtimes(gk, zs[k]) * th + ca.mtimes(gk, zs[k + 1]) * (1 - th)
            clear.append(mixed + ss[k * kp : (k + 1) * kp])
        g = ca.vertcat(*dyn, *xs, *rates, *clear)
        self._g_blocks = {
            "dynamics": slice(0, h * nz),
            "arm_x": slice(h * nz, h * nz + h * n),
            "rates": slice(h * nz + h * n, h * nz + h * n + 4 * h * n),
            "clearance": slice(h * (nz + 5 * n), h * (nz + 5 * n) + h * kp),
        }
        self.n_g = int(g.shape[0])
        opts: dict[str, Any] = {
            "expand": True,
            "print_time": False,
            "error_on_fail": False,
            "ipopt": {
                "print_level": 0,
                "max_iter": s.ipopt_max_iter,
                "tol": s.ipopt_tol,
                "acceptable_tol": max(1e-4, 10 * s.ipopt_tol),
                "acceptable_iter": 5,
                "sb": "yes",
                "mu_strategy": "adaptive",
                "warm_start_init_point": "no",
                **({"max_wall_time": self.time_limit} if self.time_limit else {}),
            },
        }
        nlp = {"x": w, "p": ca.vertcat(qv, grad, pv), "f": obj, "g": g}
        self.solver = ca.nlpsol("mpc_ipopt", "ipopt", nlp, opts)
        warm = dict(opts)
        warm["ipopt"] = dict(opts["ipopt"])
        warm["ipopt"].update(
            {
                "warm_start_init_point": "yes",
                "warm_start_bound_push": 1e-6,
                "warm_start_mult_bound_push": 1e-6,
                "warm_start_slack_bound_push": 1e-6,
                "mu_init": 1e-4,
            }
        )
        self.solver_warm = ca.nlpsol("mpc_ipopt_warm", "ipopt", nlp, warm)
        lim = pr.rate_limits()
        self._lbg_fixed = np.concatenate(
            [np.zeros(h * nz), np.full(h * n, s.mu), np.tile(-lim, h)]
        )
        self._ubg_fixed = np.concatenate([np.zeros(h * nz), np.full(h * n, INF), np.tile(lim, h)])

    def _hessian_values(self, ref: Reference) -> FloatArray:
        """The cost Hessian's upper-triangle values for this solve (``problem.cost_hessian``,
        in the pattern ``problem.P_pattern`` the NLP was built with)."""
        return self.problem.cost_hessian(ref).data

    def reset(self) -> None:
        """Forget the warm start."""
        self._lam_g = self._lam_x = None

    def shift_duals(self, m: int | np.ndarray) -> None:
        """Shift the stored multipliers by ``m`` stages, or by the stage map ``m`` (H,) (the
        primal guess is passed per solve; see :func:`~npd_mpc.mpc.backend.stage_index`)."""
        if self._lam_g is None or (np.ndim(m) == 0 and int(m) <= 0):
            return
        pr = self.problem
        lay = pr.layout
        h = lay.horizon
        per = {"dynamics": lay.n_z, "arm_x": pr.n, "rates": 4 * pr.n, "clearance": lay.k_pairs}
        for name, sl in self._g_blocks.items():
            seg = self._lam_g[sl].reshape(h, per[name])
            seg[:] = seg[stage_index(m, h, h)]
        if self._lam_x is not None:
            lx = self._lam_x
            for start, stages, width in (
                (0, h + 1, lay.n_z),
                (lay.u0, h, lay.n_u),
                (lay.s0, h, lay.k_pairs),
            ):
                seg = lx[start : start + stages * width].reshape(stages, width)
                seg[:] = seg[stage_index(m, stages, h)]

    def _bounds(
        self, z0: FloatArray, zbar: FloatArray, ubar: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        return nlp_bounds(self.problem, z0, zbar, ubar)

    def _subproblem(
        self,
        z0: FloatArray,
        zbar: FloatArray,
        ubar: FloatArray,
        ref: Reference,
        rows: ClearanceRows,
        timing: dict[str, float],
    ) -> Subsolution:
        pr = self.problem
        s = pr.settings
        lay = pr.layout
        t = time.perf_counter()
        grad = np.where(rows.active[:, :, None], rows.grad, 0.0)
        lo_c = s.margin + s.sample_backoff - rows.constant(zbar)
        lo_c = np.where(rows.active, lo_c, -INF)
        p = np.concatenate([pr.q_vector(ref), grad.ravel(), self._hessian_values(ref)])
        lbx, ubx = self._bounds(z0.copy(), zbar.copy(), ubar)
        lbg = np.concatenate([self._lbg_fixed, lo_c.ravel()])
        ubg = np.concatenate([self._ubg_fixed, np.full(lo_c.size, INF)])
        xl, xu = x_row_bounds(pr, z0, ref)  # s_i X_i >= lower_i as bounds on X_i
        rx = self._g_blocks["arm_x"]
        lbg[rx], ubg[rx] = np.tile(xl, lay.horizon), np.tile(xu, lay.horizon)
        x0 = lay.join(zbar, ubar)
        timing["linearise"] += time.perf_counter() - t
        t = time.perf_counter()
        args: dict[str, Any] = {"x0": x0, "p": p, "lbx": lbx, "ubx": ubx, "lbg": lbg, "ubg": ubg}
        solver = self.solver
        if self._lam_g is not None and self._lam_x is not None:
            args["lam_g0"] = self._lam_g
            args["lam_x0"] = self._lam_x
            solver = self.solver_warm
        try:
            sol = solver(**args)
            stats = solver.stats()
        except RuntimeError as e:
            timing["solve"] += time.perf_counter() - t
            self.reset()
            return Subsolution("failed", None, 0, math.inf, f"IPOPT error: {e}")
        timing["solve"] += time.perf_counter() - t
        raw = str(stats.get("return_status", "unknown"))
        self.time_stops.count += raw == "Maximum_WallTime_Exceeded"
        iters = int(stats.get("iter_count", 0))
        x = np.asarray(sol["x"]).ravel()
        gval = np.asarray(sol["g"]).ravel()
        viol = float(
            max(
                np.max(np.maximum(lbg - gval, 0.0), initial=0.0),
                np.max(np.maximum(gval - ubg, 0.0), initial=0.0),
                np.max(np.maximum(lbx - x, 0.0), initial=0.0),
                np.max(np.maximum(x - ubx, 0.0), initial=0.0),
            )
        )
        if raw in _OK:
            status = _OK[raw]
        elif raw in _INFEASIBLE:
            status = "infeasible"
        elif raw in ("Maximum_Iterations_Exceeded", "Maximum_WallTime_Exceeded",
                     "Maximum_CpuTime_Exceeded") and viol < 1e-4:
            status = "inaccurate"
        else:
            status = "failed"
        if status in ("solved", "inaccurate") and np.all(np.isfinite(x)):
            self._lam_g = np.asarray(sol["lam_g"]).ravel().copy()
            self._lam_x = np.asarray(sol["lam_x"]).ravel().copy()
            return Subsolution(status, x, iters, viol, f"IPOPT: {raw}")
        self.reset()
        return Subsolution("failed" if status != "infeasible" else status, None, iters, viol,
                           f"IPOPT: {raw}")


def x_row_bounds(pr: MpcProblem, z0: FloatArray, ref: Reference) -> tuple[FloatArray, FloatArray]:
    """Bounds (lower, upper) on every X_i (N,) from the problem's s_i X_i >= lower_i: X_i >=
    lower_i for an arm in front of its platform, X_i <= -lower_i for one behind it."""
    sign, lower = pr.x_bounds(z0, ref)
    return np.where(sign > 0, lower, -INF), np.where(sign > 0, INF, -lower)


def nlp_bounds(pr: MpcProblem, z0: FloatArray, zbar: FloatArray,
               ubar: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Variable bounds (layout order) of the NLP: the trust region around ``zbar`` intersected
    with the joint limits, z_0 fixed, input bounds, slacks >= 0."""
    s = pr.settings
    lay = pr.layout
    zbar = np.array(zbar, dtype=float)
    tr = max(s.trust_region, 1e-6)
    zlo, zhi = zbar - tr, zbar + tr
    for i in range(pr.n):
        a, b = 3 + 3 * i, 4 + 3 * i
        zlo[1:, a] = np.maximum(zlo[1:, a], s.alpha_limits[0])
        zhi[1:, a] = np.minimum(zhi[1:, a], s.alpha_limits[1])
        zlo[1:, b] = np.maximum(zlo[1:, b], s.beta_limits[0])
        zhi[1:, b] = np.minimum(zhi[1:, b], s.beta_limits[1])
    zhi = np.maximum(zhi, zlo)
    zlo[0] = zhi[0] = z0
    ulim = np.concatenate([[s.u_max, s.u_max], np.full(lay.n_u - 2, s.u_internal_max)])
    lbx = np.concatenate([zlo.ravel(), np.tile(-ulim, lay.horizon),
                          np.zeros(lay.horizon * lay.k_pairs)])
    ubx = np.concatenate([zhi.ravel(), np.tile(ulim, lay.horizon),
                          np.full(lay.horizon * lay.k_pairs, INF)])
    return lbx, ubx
