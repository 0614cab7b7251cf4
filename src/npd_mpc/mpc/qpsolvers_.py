"""The QP backend with any QP solver that qpsolvers offers (``qp_solver`` in the settings).

Same problem and SQP loop as :class:`~npd_mpc.mpc.osqp_.OsqpBackend`; each QP
``min 1/2 w'Pw + q'w s.t. l <= A w <= u`` is handed to :func:`qpsolvers.solve_problem` in its
form: the identity rows of the ``box`` block become variable bounds, rows with ``l == u``
equalities, the other rows with a finite side inequalities ``G w <= h`` (padding rows with no
finite side are dropped). The solver is set up afresh for every QP (qpsolvers has no update
interface), so this path is for accuracy (offline planning, reference solutions) rather than the
real-time loop, which talks to OSQP directly. The primal guess is passed as ``initvals`` (used
by the solvers that warm-start).

Interior-point solvers (piqp, clarabel, proxqp in its sparse mode, highs) solve these QPs to
~1e-9; OSQP at its real-time tolerance (1e-3) can move the first input by up to ~0.4 from that.
"""

from __future__ import annotations

import math
import time
import warnings
from typing import Any

import numpy as np
import scipy.sparse as sp

from ..errors import ConfigurationError
from ..team import FloatArray
from .backend import Backend, Subsolution
from .clearance import ClearanceModel
from .problem import INF, ClearanceRows, MpcProblem, QpData, Reference

__all__ = ["QpsolversBackend", "available", "check_qp_solver", "to_qpsolvers"]

#: pip package of each qpsolvers solver name (for the "not installed" message)
PACKAGES = {
    "piqp": "piqp", "clarabel": "clarabel", "proxqp": "proxsuite", "highs": "highspy",
    "daqp": "daqp", "qpalm": "qpalm", "quadprog": "quadprog", "scs": "scs", "ecos": "ecos",
    "cvxopt": "cvxopt", "osqp": "osqp", "hpipm": "hpipm_python", "qpoases": "qpoases",
    "gurobi": "gurobipy", "mosek": "mosek", "kvxopt": "kvxopt", "qpax": "qpax", "sip": "sip-python",
}


def available() -> list[str]:
    """QP solvers usable as ``qp_solver``: 'osqp' (direct) and every solver qpsolvers finds
    installed."""
    import qpsolvers

    return ["osqp"] + sorted(s for s in qpsolvers.available_solvers if s != "osqp")


def check_qp_solver(name: str) -> str:
    """``name`` if it is a usable ``qp_solver``, else ValueError with a one-line reason."""
    if name == "osqp":
        return name
    import qpsolvers

    if name in qpsolvers.available_solvers:
        return name
    known = {n.removesuffix("_solve_qp") for n in dir(qpsolvers.solvers) if n.endswith("_solve_qp")}
    if name in known:
        raise ValueError(
            f"QP solver {name!r} is not installed: pip install 'npd_mpc[qp]' (or pip install "
            f"{PACKAGES.get(name, name)}); installed: {', '.join(available())}")
    raise ValueError(f"unknown QP solver {name!r}; use one of {', '.join(available())}")


def to_qpsolvers(qp: QpData, n_box: int | None = None) -> Any:
    """``qp`` as a :class:`qpsolvers.Problem` (full symmetric P; bounds from the first
    ``n_box`` rows, which must be the identity: default all variables)."""
    import qpsolvers

    n = qp.A.shape[1]
    nb = n if n_box is None else int(n_box)
    a = qp.A.tocsr()
    box = a[:nb]
    if box.nnz != nb or not np.array_equal(box.indices, np.arange(nb)) or not np.all(box.data == 1):
        raise ValueError("the first rows of the QP must be the identity (variable bounds)")
    big = 0.5 * INF
    lb = np.where(qp.l[:nb] <= -big, -np.inf, qp.l[:nb])
    ub = np.where(qp.u[:nb] >= big, np.inf, qp.u[:nb])
    rest, lo, hi = a[nb:], qp.l[nb:], qp.u[nb:]
    eq = lo == hi
    up = ~eq & (hi < big)
    down = ~eq & (lo > -big)
    g = sp.vstack([rest[up], -rest[down]], format="csc")
    h = np.concatenate([hi[up], -lo[down]])
    p = qp.P.tocsc()
    if sp.triu(p, k=1).nnz and not sp.tril(p, k=-1).nnz:  # upper triangle: symmetrise
        p = (p + p.T - sp.diags(p.diagonal())).tocsc()
    return qpsolvers.Problem(p, qp.q, g if g.shape[0] else None, h if h.size else None,
                             rest[eq].tocsc() if eq.any() else None,
                             lo[eq] if eq.any() else None, lb, ub)


class QpsolversBackend(Backend):
    """Sequential QPs, each solved by ``settings.qp_solver`` through qpsolvers."""

    name = "osqp"  # the QP backend (strategy mpc-osqp); the QP solver is self.solver

    def __init__(self, problem: MpcProblem, clearance: ClearanceModel, candidates: int = 1) -> None:
        super().__init__(problem, clearance)
        try:
            check_qp_solver(problem.settings.qp_solver)
        except ValueError as e:
            raise ConfigurationError(str(e)) from None
        self.solver = problem.settings.qp_solver
        self.n_box = problem.row_blocks["box"].stop - problem.row_blocks["box"].start

    def solve_qp(self, qp: QpData, x0: FloatArray) -> tuple[str, FloatArray | None, int, float, str]:
        """(status, solution or None, iterations (0: not reported), primal residual, detail)."""
        import qpsolvers

        prob = to_qpsolvers(qp, self.n_box)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # e.g. "solver X ignores the initial values"
            sol = qpsolvers.solve_problem(prob, solver=self.solver, initvals=x0, verbose=False)
        x = sol.x
        if not sol.found or x is None or not np.all(np.isfinite(x)):
            return "failed", None, 0, math.inf, f"{self.solver}: no solution"
        res = float(sol.primal_residual())
        return "solved", np.asarray(x, dtype=float).copy(), 0, res, f"{self.solver}: found"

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
        qp = pr.qp(z0, zbar, ubar, ref, rows, backoff=pr.settings.sample_backoff)
        timing["linearise"] += time.perf_counter() - t
        bad = qp.out_of_range()
        if bad is not None:
            return Subsolution("failed", None, 0, math.inf, bad)
        t = time.perf_counter()
        try:
            status, w, iters, res, detail = self.solve_qp(qp, pr.layout.join(zbar, ubar))
        except Exception as e:  # a solver's own error never ends the run
            status, w, iters, res, detail = "failed", None, 0, math.inf, f"{self.solver}: {e}"
        timing["solve"] += time.perf_counter() - t
        return Subsolution(status, w, iters, res, detail)
