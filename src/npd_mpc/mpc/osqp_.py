"""OSQP backend: sequential QPs with a fixed sparsity pattern, set up once and updated per solve.

OSQP is set up on the first solve; later solves only call ``update(q, l, u, Ax)`` (P is constant)
and warm-start primal and dual variables from the previous solution shifted by the elapsed stages.
``adaptive_rho_interval`` is fixed (iteration-based rho adaptation), so runs are deterministic.
"""

from __future__ import annotations

import math
import time

import numpy as np
import osqp

from ..errors import SolverError
from ..team import FloatArray
from .backend import Backend, Subsolution, stage_index
from .clearance import ClearanceModel
from .problem import ClearanceRows, MpcProblem, Reference

__all__ = ["OsqpBackend"]

_STATUS = {
    "solved": "solved",
    "solved inaccurate": "inaccurate",
    "primal infeasible": "infeasible",
    "primal infeasible inaccurate": "infeasible",
    "dual infeasible": "failed",
    "dual infeasible inaccurate": "failed",
}


class OsqpBackend(Backend):
    """Sequential quadratic programming with OSQP (one QP per iteration)."""

    name = "osqp"

    def __init__(self, problem: MpcProblem, clearance: ClearanceModel) -> None:
        super().__init__(problem, clearance)
        self._solver: osqp.OSQP | None = None
        self._x: FloatArray | None = None
        self._y: FloatArray | None = None
        s = problem.settings
        self.options = {
            "verbose": False,
            "eps_abs": s.osqp_eps,
            "eps_rel": s.osqp_eps,
            "max_iter": s.osqp_max_iter,
            "rho": s.osqp_rho,
            "scaling": s.osqp_scaling,
            "adaptive_rho": True,
            "adaptive_rho_interval": s.osqp_rho_interval,
            "check_termination": 5,
            "polishing": False,
            "warm_starting": True,
        }

    def reset(self) -> None:
        """Drop the OSQP workspace and warm-start data."""
        self._solver = None
        self._x = self._y = None

    def shift_duals(self, m: int | np.ndarray) -> None:
        """Shift the stored dual variables by ``m`` stages, or by the stage map ``m`` (H,)
        (after the plan was shifted; see :func:`~npd_mpc.mpc.backend.stage_index`)."""
        if self._y is None or (np.ndim(m) == 0 and int(m) <= 0):
            return
        pr = self.problem
        lay = pr.layout
        y = self._y
        h = lay.horizon
        blocks = pr.row_blocks
        box = blocks["box"].start
        segs = [
            (box, h + 1, lay.n_z),
            (box + lay.u0, h, lay.n_u),
            (box + lay.s0, h, lay.k_pairs),
            (blocks["dynamics"].start, h, lay.n_z),
            (blocks["arm_x"].start, h, pr.n),
            (blocks["rates"].start, h, 4 * pr.n),
            (blocks["clearance"].start, h, lay.k_pairs),
        ]
        for start, stages, per in segs:
            seg = y[start : start + stages * per].reshape(stages, per)
            seg[:] = seg[stage_index(m, stages, h)]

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
        t = time.perf_counter()
        # ADMM stops with residuals up to eps_abs: back the clearance rows off by as much
        s = pr.settings
        qp = pr.qp(z0, zbar, ubar, ref, rows, backoff=s.sample_backoff + s.osqp_eps)
        timing["linearise"] += time.perf_counter() - t
        t = time.perf_counter()
        x0 = pr.layout.join(zbar, ubar)
        try:
            if self._solver is None:
                self._solver = osqp.OSQP()
                self._solver.setup(qp.P, qp.q, qp.A, qp.l, qp.u, **self.options)
            else:
                self._solver.update(q=qp.q, l=qp.l, u=qp.u, Px=qp.P.data, Ax=qp.A.data)
            if self._y is not None:
                self._solver.warm_start(x=x0, y=self._y)
            else:
                self._solver.warm_start(x=x0, y=np.zeros(pr.n_rows))
            res = self._solver.solve(raise_error=False)
            if _STATUS.get(str(res.info.status)) != "solved" and self._y is not None:
                # stale duals or an adapted rho can stall ADMM: retry once from the primal guess
                # alone with the initial rho
                self._solver.update_settings(rho=pr.settings.osqp_rho)
                self._solver.warm_start(x=x0, y=np.zeros(pr.n_rows))
                res = self._solver.solve(raise_error=False)
        except Exception as e:  # OSQP raises ValueError on non-finite data
            timing["solve"] += time.perf_counter() - t
            self.reset()
            return Subsolution("failed", None, 0, math.inf, f"OSQP error: {e}")
        timing["solve"] += time.perf_counter() - t
        raw = str(res.info.status)
        status = _STATUS.get(raw)
        prim = float(res.info.prim_res)
        if status is None:  # maximum iterations / time limit / non-convex
            status = "inaccurate" if math.isfinite(prim) and prim < 1e-3 else "failed"
        w = None
        if status in ("solved", "inaccurate") and res.x is not None and np.all(np.isfinite(res.x)):
            w = np.asarray(res.x, dtype=float).copy()
            self._x = w
            self._y = np.asarray(res.y, dtype=float).copy()
        elif status in ("solved", "inaccurate"):
            status = "failed"
        if status not in ("solved", "inaccurate"):
            self._y = None
        return Subsolution(status, w, int(res.info.iter), prim, f"OSQP: {raw}")


def check_osqp() -> None:
    """Raise :class:`SolverError` if OSQP is unusable (import or setup fails)."""
    try:
        osqp.OSQP()
    except Exception as e:  # pragma: no cover - environment problem
        raise SolverError(f"OSQP is not usable ({e}); reinstall it with `pip install osqp`") from e
