"""The NLP backend's stage-structured methods (``nlp_method`` 'sqp-rti' and 'fatrop').

The same NLP as :class:`~npd_mpc.mpc.casadi_.IpoptBackend` (cost, RK4 dynamics, X_i >= mu, rate
bounds, clearance rows with slacks, trust region), written in the optimal-control form that
structure-exploiting solvers need: variables interleaved stage by stage ``[z_0, (u_0, s_0), z_1,
..., z_H]`` (the slacks of stage interval k are controls of stage k), constraints ordered ``[gap_0,
path_0, gap_1, ..., path_H]`` with ``gap_k = F(z_k, u_k) - z_{k+1}`` (HPIPM; fatrop wants the
opposite sign and no fixed variables: z_0 = z0 is then a path equality of stage 0). A clearance row of interval k
constrains ``theta z_k + (1 - theta) z_{k+1}``; in the path constraints of stage k it is written
with ``z_{k+1} = F(z_k, u_k)``, which the dynamics impose, so the feasible set is unchanged (and a
linearised row is exactly the row of the QP, whose linearised dynamics are imposed too).

- 'sqp-rti': CasADi ``sqpmethod`` with one iteration per solve (the real-time iteration, as
  acados' SQP-RTI), the Gauss-Newton Hessian (the cost's; no constraint curvature) given as
  ``hess_lag``, the QP solved by HPIPM (Riccati recursion: linear in the horizon).
- 'fatrop': CasADi's ``fatrop`` (a stage-structured interior-point method) to convergence.
"""

from __future__ import annotations

import math
import time
from typing import Any

import casadi as ca
import numpy as np

from ..errors import ConfigurationError
from ..team import FloatArray
from .backend import Backend, Subsolution, stage_index
from .casadi_ import nlp_bounds, x_row_bounds
from .clearance import ClearanceModel
from .problem import INF, ClearanceRows, MpcProblem, Reference

__all__ = ["StructuredNlpBackend"]


class StructuredNlpBackend(Backend):
    """The MPC NLP in stage-interleaved form, solved by sqpmethod-RTI + HPIPM or fatrop."""

    name = "ipopt"  # the NLP backend (strategy mpc-ipopt); the method is self.method

    def __init__(self, problem: MpcProblem, clearance: ClearanceModel) -> None:
        super().__init__(problem, clearance)
        self.method = problem.settings.nlp_method
        if self.method == "sqp-rti" and problem.settings.w_rate > 0:
            raise ConfigurationError(
                "nlp_method 'sqp-rti' solves its QPs with HPIPM, whose stage structure cannot "
                f"couple the inputs of consecutive stages: set w_rate = 0 (is "
                f"{problem.settings.w_rate:g}) or use nlp_method 'ipopt' or 'fatrop'")
        self._build()
        self._lam_g: FloatArray | None = None
        self._lam_x: FloatArray | None = None

    # ------------------------------------------------------------------ the NLP
    def _build(self) -> None:
        pr = self.problem
        s = pr.settings
        lay = pr.layout
        h, nz, nu, kp, n = lay.horizon, lay.n_z, lay.n_u, lay.k_pairs, pr.n
        nc = nu + kp  # controls of a stage: inputs and slacks
        # structured order: position of each layout variable
        perm = np.zeros(lay.n_w, dtype=np.int64)
        for k in range(h + 1):
            perm[lay.z(k)] = k * (nz + nc) + np.arange(nz)
        for k in range(h):
            perm[lay.u(k)] = k * (nz + nc) + nz + np.arange(nu)
            perm[lay.s0 + k * kp : lay.s0 + (k + 1) * kp] = k * (nz + nc) + nz + nu + np.arange(kp)
        self.perm = perm  # w_structured[perm] = w_layout
        ws = ca.SX.sym("w", lay.n_w)
        w = ws[perm.tolist()]  # the layout vector as a function of the structured one
        qv = ca.SX.sym("qv", lay.n_w)
        grad = ca.SX.sym("grad", nz * kp * h)
        pu = pr.P_pattern
        self._p_pattern = pu
        pv = ca.SX.sym("pv", pu.nnz)
        rows = pu.indices
        cols = np.repeat(np.arange(pu.shape[1]), np.diff(pu.indptr))
        half = np.where(rows == cols, 0.5, 1.0)
        obj = ca.dot(pv, ca.DM(half) * w[rows.tolist()] * w[cols.tolist()]) + ca.dot(qv, w)
        zs = [w[lay.z(k)] for k in range(h + 1)]
        us = [w[lay.u(k)] for k in range(h)]
        ss = [w[lay.s0 + k * kp : lay.s0 + (k + 1) * kp] for k in range(h)]
        rk4 = pr.model.sym["rk4"]
        th = ca.DM(self.clearance.theta)
        g, lbg, ubg, ng = [], [], [], []
        lim = pr.rate_limits()
        self._clear_rows: list[slice] = []
        x_rows: list[np.ndarray] = []  # the rows of X_1..X_H, stage by stage
        count = 0
        # fatrop takes no fixed variables: the initial state is an equality of stage 0
        fix0 = self.method == "fatrop"
        z0p = ca.SX.sym("z0", nz)
        for k in range(h):
            f = rk4(zs[k], us[k], float(pr.steps[k]))
            # the gap: F - z_{k+1} for HPIPM's QP form, z_{k+1} - F for fatrop
            g.append(zs[k + 1] - f if fix0 else f - zs[k + 1])
            lbg.append(np.zeros(nz))
            ubg.append(np.zeros(nz))
            count += nz
            path = []
            if k == 0 and fix0:
                path.append(zs[0] - z0p)
                lbg.append(np.zeros(nz))
                ubg.append(np.zeros(nz))
            if k >= 1:
                x_rows.append(np.arange(count, count + n))  # (after the dynamics rows)
                path.append(pr.arm_x_expr(zs[k]))
                lbg.append(np.full(n, s.mu))
                ubg.append(np.full(n, INF))
            path.append(pr.rates_expr(zs[k], us[k]))
            lbg.append(-lim)
            ubg.append(lim)
            gk = ca.reshape(grad[k * kp * nz : (k + 1) * kp * nz], nz, kp).T  # (R, n_z)
            path.append(ca.mtimes(gk, zs[k]) * th + ca.mtimes(gk, f) * (1 - th) + ss[k])
            lbg.append(np.zeros(kp))  # (replaced per solve)
            ubg.append(np.full(kp, INF))
            width = (n if k >= 1 else (nz if fix0 else 0)) + 4 * n + kp
            self._clear_rows.append(slice(count + width - kp, count + width))
            count += width
            ng.append(width)
            g += path
        x_rows.append(np.arange(count, count + n))
        g.append(pr.arm_x_expr(zs[h]))
        lbg.append(np.full(n, s.mu))
        ubg.append(np.full(n, INF))
        ng.append(n)
        self._lbg = np.concatenate(lbg)
        self._ubg = np.concatenate(ubg)
        self._clear_idx = np.concatenate([np.arange(sl.start, sl.stop) for sl in self._clear_rows])
        self._x_idx = np.concatenate(x_rows)
        params = ca.vertcat(qv, grad, pv, z0p) if fix0 else ca.vertcat(qv, grad, pv)
        self._fix0 = fix0
        nlp = {"x": ws, "p": params, "f": obj, "g": ca.vertcat(*g)}
        self.n_g = int(nlp["g"].shape[0])
        dims = {"N": h, "nx": [nz] * (h + 1), "nu": [nc] * h + [0], "ng": ng}
        if self.method == "sqp-rti":
            # Gauss-Newton: the Hessian of the Lagrangian is the cost's (constant given pv)
            lam_f = ca.SX.sym("lam_f")
            lam_g = ca.SX.sym("lam_g", self.n_g)
            hess = ca.hessian(obj, ws)[0] * lam_f  # (symmetric, as sqpmethod requires)
            hess_fn = ca.Function("hess_gn", [ws, nlp["p"], lam_f, lam_g], [hess])
            opts: dict[str, Any] = {
                "qpsol": "hpipm",
                "qpsol_options": {**dims, "error_on_fail": False,
                                  "hpipm": {"iter_max": 50, "mode": "speed"}},
                "max_iter": 1,
                "min_iter": 1,
                "max_iter_ls": 0,
                "hess_lag": hess_fn,
                "print_header": False,
                "print_iteration": False,
                "print_status": False,
                "print_time": False,
                "error_on_fail": False,
                "expand": True,
            }
            self.solver = ca.nlpsol("mpc_rti", "sqpmethod", nlp, opts)
        else:
            opts = {
                "structure_detection": "manual",
                **dims,
                "expand": True,
                "print_time": False,
                "error_on_fail": False,
                "fatrop": {"print_level": 0, "max_iter": s.ipopt_max_iter, "tol": s.ipopt_tol},
            }
            self.solver = ca.nlpsol("mpc_fatrop", "fatrop", nlp, opts)

    def reset(self) -> None:
        """Forget the warm start."""
        self._lam_g = self._lam_x = None

    def shift_duals(self, m: int | np.ndarray) -> None:
        """Shift the stored multipliers by ``m`` stages, or by the stage map ``m`` (H,) (see
        :func:`~npd_mpc.mpc.backend.stage_index`)."""
        if np.ndim(m) == 0 and int(m) <= 0:
            return
        lay = self.problem.layout
        h = lay.horizon
        if self._lam_x is not None:
            per = lay.n_z + lay.n_u + lay.k_pairs
            body = self._lam_x[: h * per].reshape(h, per)
            body[:] = body[stage_index(m, h, h)]
        if self._lam_g is not None:  # stage 0 has no arm rows: shift stages 1.. by blocks
            self._lam_g = None  # (rows per stage differ at stage 0; start the duals afresh)

    def _bounds(self, z0: FloatArray, zbar: FloatArray, ubar: FloatArray) -> tuple[FloatArray, FloatArray]:
        lbx, ubx = nlp_bounds(self.problem, z0, zbar, ubar)
        out_l = np.empty_like(lbx)
        out_u = np.empty_like(ubx)
        out_l[self.perm], out_u[self.perm] = lbx, ubx
        return out_l, out_u

    def _hessian_values(self, ref: Reference) -> FloatArray:
        pr = self.problem
        return pr.cost_hessian(ref).data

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
        p = np.concatenate([pr.q_vector(ref), grad.ravel(), self._hessian_values(ref)]
                           + ([z0] if self._fix0 else []))
        lbx, ubx = self._bounds(z0.copy(), zbar.copy(), ubar)
        if self._fix0:  # z_0 by its equality row: free in the bounds
            lbx[: lay.n_z], ubx[: lay.n_z] = -INF, INF
        lbg = self._lbg.copy()
        lbg[self._clear_idx] = lo_c.ravel()
        ubg = self._ubg.copy()
        xl, xu = x_row_bounds(pr, z0, ref)  # s_i X_i >= lower_i as bounds on X_i
        lbg[self._x_idx], ubg[self._x_idx] = np.tile(xl, lay.horizon), np.tile(xu, lay.horizon)
        x0 = np.empty(lay.n_w)
        x0[self.perm] = lay.join(zbar, ubar)
        timing["linearise"] += time.perf_counter() - t
        t = time.perf_counter()
        if self.method == "fatrop":  # fatrop takes infinite bounds as numbers: pass inf
            lbg, ubg = _inf(lbg), _inf(ubg)
            lbx, ubx = _inf(lbx), _inf(ubx)
        lam_x = self._lam_x if self._lam_x is not None else np.zeros(lay.n_w)
        lam_g = self._lam_g if self._lam_g is not None else np.zeros(self.n_g)
        try:
            sol = self.solver(x0=x0, p=p, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg, lam_x0=lam_x,
                              lam_g0=lam_g)
            stats = self.solver.stats()
        except RuntimeError as e:
            timing["solve"] += time.perf_counter() - t
            self.reset()
            return Subsolution("failed", None, 0, math.inf, f"{self.method} error: {e}")
        timing["solve"] += time.perf_counter() - t
        raw = str(stats.get("return_status", "unknown"))
        xs = np.asarray(sol["x"]).ravel()
        gval = np.asarray(sol["g"]).ravel()
        viol = float(max(np.max(np.maximum(lbg - gval, 0.0), initial=0.0),
                         np.max(np.maximum(gval - ubg, 0.0), initial=0.0),
                         np.max(np.maximum(lbx - xs, 0.0), initial=0.0),
                         np.max(np.maximum(xs - ubx, 0.0), initial=0.0)))
        iters = int(stats.get("iter_count", 1))
        if self.method == "sqp-rti":
            # one iteration is the method: usable when the QP was solved (the step is a QP
            # solution of the linearised problem, its constraint violation is second order)
            qp_ok = "error" not in raw.lower() and "infeasib" not in raw.lower()
            status = "solved" if qp_ok and np.all(np.isfinite(xs)) else "failed"
        elif stats.get("success", False):
            status = "solved"
        elif "Infeasible" in raw:
            status = "infeasible"
        else:
            status = "inaccurate" if viol < 1e-4 and np.all(np.isfinite(xs)) else "failed"
        if status in ("solved", "inaccurate"):
            self._lam_g = np.asarray(sol["lam_g"]).ravel().copy()
            self._lam_x = np.asarray(sol["lam_x"]).ravel().copy()
            return Subsolution(status, xs[self.perm].copy(), iters, viol, f"{self.method}: {raw}")
        self.reset()
        return Subsolution(status, None, iters, viol, f"{self.method}: {raw}")


def _inf(b: FloatArray) -> FloatArray:
    """``b`` with the "no bound" values (|b| >= INF / 2) as +-inf."""
    return np.where(np.abs(b) >= 0.5 * INF, np.copysign(np.inf, b), b)
