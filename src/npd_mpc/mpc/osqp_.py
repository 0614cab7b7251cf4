"""OSQP backend: sequential QPs with a fixed sparsity pattern, set up once and updated per solve.

A solve runs in phases (:meth:`OsqpBackend._subproblem_phases`): the QP assembled (the
linearisation), set up (its vectors and matrix values updated, the KKT matrix refactorised),
then the ADMM iterations, for a comparison in phases of ``alternative_phase_iterations``
(OSQP goes on from its own iterate, so the iterates are those of one solve); the guided MPC
runs a comparison's phases in successive control steps, so that a comparison adds a small,
bounded part of a QP to a step.

OSQP is set up on the first solve; later solves call ``update(q, l, u, Px, Ax)``: the cost
Hessian's values may change from solve to solve (a contouring cost's blocks follow the route),
the constraint matrix's always do, both within the pattern of the first solve (checked; a
different pattern sets OSQP up again). Primal and dual variables are warm-started from the
previous solution shifted by the elapsed stages. ``adaptive_rho_interval`` is fixed
(iteration-based rho adaptation), so runs are deterministic unless the time budget is hit.
With ``osqp_centred`` each QP is solved in coordinates centred at the object's current position
(:meth:`~npd_mpc.mpc.problem.QpData.centred`, :attr:`OsqpBackend.origin`): OSQP's relative
tolerances scale with the magnitude of A w and of the bounds, so in world coordinates (the
default) the same scene 100 m from the origin is solved to a looser tolerance (2.4 cm of
clearance slack on bench-standard moved by (100, 100) m, against none) with other ADMM
iterations.

Real-time budget: each QP may take at most :attr:`OsqpBackend.iteration_cap` ADMM iterations,
a retry from cold duals included (in closed loop ``step_max_iter`` for the active candidate,
``alternative_max_iter`` for a comparison; offline ``osqp_max_iter``), and every QP has
:func:`qp_time_limit` seconds of wall time (``qp_budget`` of the solve period, shared by the
``candidates`` QPs of a closed-loop step). The iteration cap bounds a step deterministically; the
wall-time limit only guards a loaded machine. The solves outside the control steps (a run's
first plan, a new candidate's first solve: :attr:`OsqpBackend.timed` off) have no wall-time
limit, only the iteration cap (``osqp_max_iter``): a first plan of a large team takes longer
than a step's share of the period, and stopped by the wall clock it made runs differ from run to
run. When a solve stops at the budget its iterate is
used only if its primal residual is within ``10 * osqp_eps`` (the clearance rows are backed off
by ``osqp_eps``, so the plan's clearances hold to that order): status ``inaccurate``; otherwise
the solve fails and the controller replays its shifted previous plan or stops safely, except the
active candidate's, which goes on from its iterate up to ``osqp_max_iter`` within the wall-time
budget (rare: the hard steps a fallback would otherwise take).

Accuracy: ``osqp_eps`` (3e-4) with OSQP's duality-gap test off (``osqp_dualgap``) keeps the
slacks, and so the clearances, accurate in fewer ADMM iterations round an obstacle than 1e-3
with the test on (the earlier defaults); at 1e-3 the test is needed.
``osqp_polish`` polishes each answer (exact when OSQP's active-set guess is right).
A QP whose data is non-finite or has a constraint entry beyond
:data:`~npd_mpc.mpc.problem.QP_ENTRY_LIMIT` (a linearisation near an arm singularity) fails before
it reaches OSQP, which could not factorise it.
``benchmarks/osqp_settings.py`` measures both on a run's QPs.
"""

from __future__ import annotations

import math
import time
from collections.abc import Generator

import numpy as np
import osqp
import scipy.sparse as sp

from ..errors import SolverError
from ..team import FloatArray
from .backend import Backend, Subsolution, run_phases, stage_index
from .clearance import ClearanceModel
from .problem import ClearanceRows, MpcProblem, QpData, Reference
from .settings import MpcSettings

__all__ = ["OsqpBackend", "qp_time_limit"]

_OSQP_INFTY = float(getattr(getattr(osqp, "ext_builtin", None), "OSQP_INFTY", 1e30))

_STATUS = {
    "solved": "solved",
    "solved inaccurate": "inaccurate",
    "primal infeasible": "infeasible",
    "primal infeasible inaccurate": "infeasible",
    "dual infeasible": "failed",
    "dual infeasible inaccurate": "failed",
}


#: OSQP's answers at its iteration limit (the second when its looser test holds there)
_PHASE_STOPS = ("maximum iterations reached", "solved inaccurate")

#: OSQP's own default time limit [s] (none in practice)
NO_TIME_LIMIT = 1e10
#: OSQP's status when a solve ran into its wall-time limit
TIME_STOP = "run time limit reached"


def qp_time_limit(settings: MpcSettings, candidates: int = 1) -> float:
    """Wall-time budget of one QP solve [s]: ``qp_budget`` of the closed-loop solve period
    (``solve_period``, default the prediction step), shared by ``candidates`` QPs per step."""
    period = settings.solve_period or settings.step
    return float(settings.qp_budget) * float(period) / max(int(candidates), 1)


def upper_csc(m: sp.spmatrix) -> sp.csc_matrix:
    """The upper triangle of ``m`` as CSC with sorted indices (``m`` itself if it is one)."""
    m = m.tocsc() if not sp.isspmatrix_csc(m) else m
    rows = m.indices
    cols = np.repeat(np.arange(m.shape[1]), np.diff(m.indptr))
    if np.all(rows <= cols) and m.has_sorted_indices:
        return m
    u = sp.triu(m, format="csc")
    u.sort_indices()
    return u


class OsqpBackend(Backend):
    """Sequential quadratic programming with OSQP (one QP per iteration).

    ``candidates``: how many QPs one closed-loop step solves (each with its own backend), which
    divides the time budget (:func:`qp_time_limit`); ``realtime=False`` (offline planning): no
    time budget, only ``osqp_max_iter``."""

    name = "osqp"

    def __init__(self, problem: MpcProblem, clearance: ClearanceModel, candidates: int = 1,
                 realtime: bool = True) -> None:
        super().__init__(problem, clearance)
        self._solver: osqp.OSQP | None = None
        self._pattern: tuple[np.ndarray, ...] | None = None
        self._pattern_of: tuple[np.ndarray, ...] = ()
        self._y: FloatArray | None = None
        #: the point the loaded QP is solved about, as a decision vector (the object's position
        #: at the linearisation point in every stage's position entries, zero elsewhere): OSQP
        #: sees w - origin; None for a QP without a linearisation point
        self.origin: FloatArray | None = None
        self._shift_perms: dict[int | bytes, np.ndarray] = {}
        s = problem.settings
        self.time_limit = qp_time_limit(s, candidates) if realtime else NO_TIME_LIMIT
        self.options = {
            "verbose": False,
            "eps_abs": s.osqp_eps,
            "eps_rel": s.osqp_eps,
            "max_iter": s.osqp_max_iter,
            "time_limit": self.time_limit,
            "rho": s.osqp_rho,
            "alpha": s.osqp_alpha,
            "scaling": s.osqp_scaling,
            "adaptive_rho": True,
            "adaptive_rho_interval": s.osqp_rho_interval,
            "check_termination": 5,
            "polishing": s.osqp_polish,
            "check_dualgap": s.osqp_dualgap,
            "scaled_termination": s.osqp_scaled_termination,
            "warm_starting": True,
        }
        #: largest primal residual of an iterate accepted when the budget runs out
        self.accept_residual = 10.0 * s.osqp_eps
        #: solves that stopped at the iteration or time budget (accepted or not)
        self.budget_stops = 0
        #: ADMM iterations the next solve may take, a retry included (the closed-loop MPC sets
        #: ``step_max_iter`` for the active candidate, ``alternative_max_iter`` for the ones it
        #: only compares)
        self.iteration_cap = int(s.osqp_max_iter)
        #: whether a solve that fails from the stored duals is retried from cold duals (within
        #: what is left of the iterations and the time), and one stopped by ``iteration_cap``
        #: without a usable iterate goes on up to ``rescue_cap`` (the active candidate's, and
        #: offline solves; not a comparison's)
        self.retry = True
        #: the most ADMM iterations a solve stopped by ``iteration_cap`` may go on to
        self.rescue_cap = int(s.osqp_max_iter)
        #: ADMM iterations per phase of a phased solve without a retry (a comparison: the
        #: closed-loop MPC sets ``alternative_phase_iterations``); 0: all in one phase
        self.phase_iterations = 0
        #: whether the next solve has the wall-time budget ``time_limit`` (the closed-loop MPC
        #: lifts it for the solves before the first step and of new candidates, which the
        #: iteration cap bounds: a wall-time stop would make the run depend on the machine)
        self.timed = realtime
        #: solves that went on past ``iteration_cap``
        self.rescues = 0
        #: OSQP solves whose answer was polished (``osqp_polish``): exact QP solutions
        self.polished = 0

    def reset(self) -> None:
        """Drop the OSQP workspace and warm-start data."""
        self._solver = None
        self._pattern = None
        self._y = None
        self.origin = None

    def shift_duals(self, m: int | np.ndarray) -> None:
        """Shift the stored dual variables by ``m`` stages, or by the stage map ``m`` (H,)
        (after the plan was shifted; see :func:`~npd_mpc.mpc.backend.stage_index`)."""
        if self._y is None or (np.ndim(m) == 0 and int(m) <= 0):
            return
        key = int(m) if np.ndim(m) == 0 else np.asarray(m, dtype=np.int64).tobytes()
        perm = self._shift_perms.get(key)
        if perm is None or perm.size != self._y.size:
            if len(self._shift_perms) > 64:
                self._shift_perms.clear()
            perm = self._shift_perms[key] = self._shift_perm(m, self._y.size)
        self._y = self._y[perm]

    def _shift_perm(self, m: int | np.ndarray, size: int) -> np.ndarray:
        """The gather index of :meth:`shift_duals` (each row block's stages taken from the old
        stages of :func:`~npd_mpc.mpc.backend.stage_index`), over the ``size`` rows."""
        pr = self.problem
        lay = pr.layout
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
        index = {stages: stage_index(m, stages, h) for stages in (h, h + 1)}
        perm = np.arange(size)
        for start, stages, per in segs:
            perm[start : start + stages * per] = (
                start + (index[stages][:, None] * per + np.arange(per)[None, :]).ravel())
        return perm

    # ------------------------------------------------------------------ the QP
    def _load(self, qp: QpData) -> None:
        """Set OSQP up with ``qp``, or update its vectors and matrix values in place when the
        sparsity pattern is the one it was set up with."""
        pr = self.problem
        self.origin = origin = self._origin_of(qp)
        if origin is not None:
            qp = qp.centred(origin)
        own = qp.P.indices is pr.P_pattern.indices and qp.A.indices is pr.A_pattern.indices
        p = qp.P if own else upper_csc(qp.P)  # the problem's own patterns are upper / CSC
        a = qp.A if own or sp.isspmatrix_csc(qp.A) else qp.A.tocsc()
        pattern = (p.indptr, p.indices, a.indptr, a.indices)
        if self._solver is not None and self._pattern is not None and all(
            x is y or (x.shape == y.shape and np.array_equal(x, y))
            for x, y in zip(pattern, self._pattern_of)
        ):
            if self._update(qp.q, qp.l, qp.u, p.data, a.data):
                return
            self._y = None  # the update's refactorisation failed: set OSQP up afresh
        if self._solver is not None:  # a new pattern: start over (warm start kept)
            self._y = None
        self._solver = osqp.OSQP()
        self._solver.setup(p, qp.q, a, qp.l, qp.u, **self.options)
        self._pattern = tuple(np.array(x, copy=True) for x in pattern)
        # compared by identity first: the problem's own pattern arrays are never changed
        self._pattern_of = pattern if own else self._pattern

    def _origin_of(self, qp: QpData) -> FloatArray | None:
        """:attr:`origin` for ``qp``: the object's position at its linearisation point (stage
        0) in the position entries of every stage; None when ``osqp_centred`` is off or the QP
        has no linearisation point."""
        lay = self.problem.layout
        if (not self.problem.settings.osqp_centred or qp.w_bar is None
                or qp.w_bar.shape != (lay.n_w,)):
            return None
        origin = np.zeros(lay.n_w)
        origin[: lay.u0].reshape(lay.horizon + 1, lay.n_z)[:, :2] = qp.w_bar[:2]
        return origin

    def as_solved(self, qp: QpData, x0: FloatArray) -> tuple[QpData, FloatArray]:
        """``qp`` (the one loaded last) and a primal guess as OSQP solves them, about
        :attr:`origin` (for replaying a loop's QPs in a workspace of one's own)."""
        if self.origin is None:
            return qp, x0
        return qp.centred(self.origin), self._local(x0)

    def _local(self, x0: FloatArray) -> FloatArray:
        """A primal guess in world coordinates, in OSQP's (less :attr:`origin`)."""
        return x0 if self.origin is None else x0 - self.origin

    def _update(self, q: FloatArray, lo: FloatArray, hi: FloatArray, px: FloatArray,
                ax: FloatArray) -> bool:
        """Update OSQP's data in place; False when its KKT refactorisation failed (OSQP's own
        ``update`` only prints that and carries on with a stale factorisation, so the exit flag
        is read from the extension object, where this version of the wrapper has it)."""
        solver = self._solver
        assert solver is not None
        ext = getattr(solver, "_solver", None)
        if ext is None or not hasattr(ext, "update_data_mat"):
            solver.update(q=q, l=lo, u=hi, Px=px, Ax=ax)
            return True
        inf = _OSQP_INFTY
        ext.update_data_vec(q=q, l=np.maximum(lo, -inf), u=np.minimum(hi, inf))
        flag = ext.update_data_mat(P_x=px, P_i=None, A_x=ax, A_i=None)
        return not flag

    def _run(self) -> tuple[str, int, float, FloatArray | None, FloatArray | None]:
        """One OSQP solve from the warm start: (status, iterations, primal residual, x, y),
        read from the extension object where this version of the wrapper has it (the
        wrapper's ``solve`` copies every info field into a namespace first)."""
        solver = self._solver
        assert solver is not None
        ext = getattr(solver, "_solver", None)
        if ext is None or not hasattr(ext, "solution") or not hasattr(ext, "info"):
            res = solver.solve(raise_error=False)
            info = res.info
            x, y = res.x, res.y
        else:
            ext.solve()
            info = ext.info
            x, y = ext.solution.x, ext.solution.y
        self.polished += int(getattr(info, "status_polish", 0)) == 1
        raw = str(info.status)
        # cut by the wall-time limit (which counts the update and factorisation before the
        # iterations): OSQP answers 'solved' or 'solved inaccurate' there when a test holds
        limit = float(solver.settings.time_limit)
        if raw == TIME_STOP or (limit < NO_TIME_LIMIT and float(info.run_time) >= limit):
            self.time_stops.count += 1
        return raw, int(info.iter), float(info.prim_res), x, y

    def solve_qp(self, qp: QpData, x0: FloatArray) -> tuple[str, FloatArray | None, int, float, str]:
        """Solve ``qp`` from the primal guess ``x0`` (and the stored duals) within the budget:
        (status, solution or None, iterations, primal residual, detail)."""
        self._load(qp)
        return self._iterate(qp, x0)

    def _iterate(self, qp: QpData, x0: FloatArray) -> tuple[str, FloatArray | None, int, float, str]:
        """The iterations of :meth:`solve_qp` on the loaded ``qp``."""
        t_start = time.perf_counter()
        solver = self._solver
        assert solver is not None
        n_rows = qp.A.shape[0]
        limit = self._start(qp, x0, self.iteration_cap)
        raw, iters, prim, x, y = self._run()
        left = limit - (time.perf_counter() - t_start)
        spare = self.iteration_cap - iters
        if (_STATUS.get(raw) != "solved" and self._y is not None and self.retry
                and left > 0.25 * limit and spare >= 0.25 * self.iteration_cap):
            # stale duals or an adapted rho can stall ADMM: retry once from the primal guess
            # alone with the initial rho, within what is left of the budget
            solver.update_settings(rho=self.problem.settings.osqp_rho, time_limit=left,
                                   max_iter=spare)
            solver.warm_start(x=self._local(x0), y=np.zeros(n_rows))
            raw, more, prim, x, y = self._run()
            solver.update_settings(time_limit=limit, max_iter=self.iteration_cap)
            iters += more
        left = limit - (time.perf_counter() - t_start)
        if (raw == "maximum iterations reached" and self.retry and left > 0
                and not (math.isfinite(prim) and prim <= self.accept_residual)
                and self.rescue_cap > iters):
            # stopped by the step's budget with no iterate to keep: go on from where it stopped
            # (OSQP continues from its last iterate) up to rescue_cap iterations in all, within
            # the wall-time budget, rather than fall back (a safe stop can leave the team in a
            # moving obstacle's way; handing the duals to the next step's QP instead, after one
            # fallback step, was measured and dropped: see MpcSettings.step_max_iter)
            solver.update_settings(max_iter=self.rescue_cap - iters, time_limit=left)
            raw, more, prim, x, y = self._run()
            solver.update_settings(time_limit=limit, max_iter=self.iteration_cap)
            iters += more
            self.rescues += 1
        return self._outcome(raw, iters, prim, x, y)

    def _start(self, qp: QpData, x0: FloatArray, max_iter: int) -> float:
        """Set the next OSQP run's iteration limit and wall-time limit (none when the solve is
        untimed) and warm-start it from ``x0`` and the stored duals; returns the time limit."""
        solver = self._solver
        assert solver is not None
        limit = self.time_limit if self.timed else NO_TIME_LIMIT
        if int(solver.settings.max_iter) != max_iter:
            solver.update_settings(max_iter=max_iter)
        if float(solver.settings.time_limit) != limit:
            solver.update_settings(time_limit=limit)
        solver.warm_start(x=self._local(x0),
                          y=self._y if self._y is not None else np.zeros(qp.A.shape[0]))
        return limit

    def _iterate_phases(self, qp: QpData, x0: FloatArray
                        ) -> Generator[None, None, tuple[str, FloatArray | None, int, float, str]]:
        """:meth:`_iterate` in phases of :attr:`phase_iterations` ADMM iterations (a generator
        that pauses between them): OSQP goes on from its own iterate, so the iterates are those
        of one solve (one phase when ``phase_iterations`` is 0 or the solve has a retry)."""
        chunk, cap = self.phase_iterations, self.iteration_cap
        if self.retry or chunk <= 0 or chunk >= cap:
            return self._iterate(qp, x0)
        solver = self._solver
        assert solver is not None
        self._start(qp, x0, chunk)
        try:
            raw, iters, prim, x, y = self._run()
            allowed = chunk
            # stopped by the phase's iterations ('solved inaccurate' too: OSQP's answer at its
            # iteration limit when the looser test holds), not by convergence: go on
            while raw in _PHASE_STOPS and iters == allowed < cap:
                yield
                allowed = min(allowed + chunk, cap)
                solver.update_settings(max_iter=allowed - iters)
                raw, more, prim, x, y = self._run()
                iters += more
        finally:  # also when the comparison is dropped between phases
            solver.update_settings(max_iter=cap)
        return self._outcome(raw, iters, prim, x, y)

    def _outcome(self, raw: str, iters: int, prim: float, x: FloatArray | None,
                 y: FloatArray | None) -> tuple[str, FloatArray | None, int, float, str]:
        """(status, solution or None, iterations, primal residual, detail) of OSQP's answer
        (status ``raw``), keeping its duals for the next solve's warm start when it is used."""
        status = _STATUS.get(raw)
        if status is None:  # maximum iterations / time limit / non-convex
            self.budget_stops += raw in ("maximum iterations reached", TIME_STOP)
            ok = math.isfinite(prim) and prim <= self.accept_residual
            status = "inaccurate" if ok else "failed"
        w = None
        if status in ("solved", "inaccurate") and x is not None and np.isfinite(x).all():
            w = np.array(x, dtype=float)
            if self.origin is not None:
                w += self.origin  # back to world coordinates
            self._y = np.array(y, dtype=float)
        elif status in ("solved", "inaccurate"):
            status = "failed"
        if status not in ("solved", "inaccurate"):
            self._y = None
        return status, w, iters, prim, f"OSQP: {raw}"

    def _subproblem(
        self,
        z0: FloatArray,
        zbar: FloatArray,
        ubar: FloatArray,
        ref: Reference,
        rows: ClearanceRows,
        timing: dict[str, float],
    ) -> Subsolution:
        return run_phases(self._subproblem_phases(z0, zbar, ubar, ref, rows, timing))

    def _subproblem_phases(
        self,
        z0: FloatArray,
        zbar: FloatArray,
        ubar: FloatArray,
        ref: Reference,
        rows: ClearanceRows,
        timing: dict[str, float],
    ) -> Generator[None, None, Subsolution]:
        """Phases: the QP assembled (the linearisation); set up in OSQP (update,
        factorisation); its ADMM iterations, :attr:`phase_iterations` at a time when that is
        set (a comparison), else all at once."""
        pr = self.problem
        t = time.perf_counter()
        # ADMM stops with residuals up to eps_abs: back the clearance rows off by as much
        s = pr.settings
        qp = pr.qp(z0, zbar, ubar, ref, rows, backoff=s.sample_backoff + s.osqp_eps)
        timing["linearise"] += time.perf_counter() - t
        bad = qp.out_of_range()
        if bad is not None:  # OSQP would fail to factorise it (and print to stdout)
            return Subsolution("failed", None, 0, math.inf, bad)
        yield
        t = time.perf_counter()
        try:
            self._load(qp)
            timing["solve"] += time.perf_counter() - t
            yield
            t = time.perf_counter()
            x0 = qp.w_bar if qp.w_bar is not None else pr.layout.join(zbar, ubar)
            phases = self._iterate_phases(qp, x0)
            try:
                while True:  # timed phase by phase: not the control steps between them
                    try:
                        next(phases)
                    except StopIteration as done:
                        status, w, iters, prim, detail = done.value
                        break
                    timing["solve"] += time.perf_counter() - t
                    yield
                    t = time.perf_counter()
            finally:  # a comparison dropped between phases restores the iteration cap now
                phases.close()
        except Exception as e:  # OSQP raises ValueError on non-finite data
            timing["solve"] += time.perf_counter() - t
            self.reset()
            return Subsolution("failed", None, 0, math.inf, f"OSQP error: {e}")
        timing["solve"] += time.perf_counter() - t
        return Subsolution(status, w, iters, prim, detail)


def check_osqp() -> None:
    """Raise :class:`SolverError` if OSQP is unusable (import or setup fails)."""
    try:
        osqp.OSQP()
    except Exception as e:  # pragma: no cover - environment problem
        raise SolverError(f"OSQP is not usable ({e}); reinstall it with `pip install osqp`") from e
