"""What both backends share: the per-solve result and the outer (re-linearisation) loop.

A backend solves the MPC problem from a state z0 at time t0: it re-evaluates the linearised
clearances at the current guess, solves one subproblem (a QP for OSQP, an NLP for IPOPT), takes
its solution as the new guess, and repeats up to ``iterations`` times or until the step is below
the tolerance. One iteration per control step is the real-time iteration.
"""

from __future__ import annotations

import math
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Generator
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np

from ..team import FloatArray
from .clearance import ClearanceModel
from .problem import ClearanceRows, MpcProblem, Reference

__all__ = ["Backend", "SolveResult", "StopCount", "Subsolution", "run_phases", "stage_index"]

T = TypeVar("T")

#: Statuses a solve can end with. ``solved`` and ``inaccurate`` give a usable plan.
OK_STATUSES = ("solved", "inaccurate")


@dataclass
class Subsolution:
    """One subproblem's outcome (internal to the backends)."""

    status: str
    w: FloatArray | None
    iterations: int
    violation: float
    detail: str = ""


@dataclass
class StopCount:
    """How many solves ran into their wall-time budget: one object shared by a backend and its
    clones (``copy.copy`` keeps it), so it counts a closed-loop MPC's candidates together."""

    count: int = 0


@dataclass
class SolveResult:
    """Outcome of one MPC solve.

    ``status`` is ``solved``, ``inaccurate`` (usable, looser tolerance), ``failed`` or
    ``infeasible``; ``z`` (H+1, n_z) and ``u`` (H, n_u) the plan (None if unusable); ``slack`` the
    largest clearance slack [m]; ``violation`` the largest constraint violation the solver
    reported; wall times [s] split into clearance evaluation, linearisation and solve.
    """

    status: str
    z: FloatArray | None
    u: FloatArray | None
    iterations: int
    sqp_iterations: int
    cost: float
    violation: float
    slack: float
    min_predicted_clearance: float
    t_clearance: float
    t_linearise: float
    t_solve: float
    detail: str = ""
    #: the clearance rows of the solve, which name :attr:`active_pairs` when first read
    pair_rows: ClearanceRows | None = field(default=None, repr=False)

    @property
    def active_pairs(self) -> list[str]:
        """The pairs with active clearance rows (labels, sorted)."""
        return [] if self.pair_rows is None else self.pair_rows.pair_names()

    @property
    def ok(self) -> bool:
        """True when the plan is usable."""
        return self.status in OK_STATUSES and self.u is not None

    @property
    def wall_time(self) -> float:
        """Total wall time of the solve [s]."""
        return self.t_clearance + self.t_linearise + self.t_solve

    def as_dict(self) -> dict[str, Any]:
        """JSON-serialisable summary (no arrays)."""
        return {
            "status": self.status,
            "iterations": self.iterations,
            "sqp_iterations": self.sqp_iterations,
            "cost": _finite(self.cost),
            "violation": _finite(self.violation),
            "slack": _finite(self.slack),
            "min_predicted_clearance": _finite(self.min_predicted_clearance),
            "t_clearance_ms": 1e3 * self.t_clearance,
            "t_linearise_ms": 1e3 * self.t_linearise,
            "t_solve_ms": 1e3 * self.t_solve,
            "detail": self.detail,
        }


def stage_index(shift: int | np.ndarray, stages: int, horizon: int) -> np.ndarray:
    """For a block of ``stages`` per-stage entries (``horizon`` or ``horizon + 1``), the old
    stage each new stage takes its warm start from: ``shift`` is a number of stages (a uniform
    grid) or the (H,) map of :func:`npd_mpc.mpc.candidates.problem_shift`; clamped at the end."""
    if np.ndim(shift) == 0:
        return np.minimum(np.arange(stages) + int(shift), stages - 1)
    idx = np.asarray(shift, dtype=np.int64).reshape(horizon)
    if stages == horizon + 1:
        idx = np.concatenate([idx, [horizon]])
    return np.minimum(idx[:stages], stages - 1)


def run_phases(gen: Generator[None, None, T]) -> T:
    """Run a phase generator (:meth:`Backend.solve_phases` and the like) to its end; its
    return value."""
    while True:
        try:
            next(gen)
        except StopIteration as done:
            return done.value  # type: ignore[no-any-return]


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


class Backend(ABC):
    """Outer loop shared by the OSQP (SQP) and IPOPT backends."""

    name = "backend"

    def __init__(self, problem: MpcProblem, clearance: ClearanceModel) -> None:
        self.problem = problem
        self.clearance = clearance
        clearance.prepare(problem.horizon)
        #: solves (OSQP runs, a retry or rescue apart; IPOPT solves) stopped by the wall-time
        #: budget: the one place where a closed-loop run's iterates depend on the machine
        self.time_stops = StopCount()

    @abstractmethod
    def _subproblem(
        self,
        z0: FloatArray,
        zbar: FloatArray,
        ubar: FloatArray,
        ref: Reference,
        rows: ClearanceRows,
        timing: dict[str, float],
    ) -> Subsolution:
        """Solve one subproblem around (zbar, ubar); add 'linearise' / 'solve' times to timing."""

    def _subproblem_phases(
        self,
        z0: FloatArray,
        zbar: FloatArray,
        ubar: FloatArray,
        ref: Reference,
        rows: ClearanceRows,
        timing: dict[str, float],
    ) -> Generator[None, None, Subsolution]:
        """:meth:`_subproblem` in phases (a generator that pauses between them and returns the
        :class:`Subsolution`); by default one phase. The QP backend pauses between setting the
        QP up (linearisation, matrix update, factorisation) and its iterations."""
        return self._subproblem(z0, zbar, ubar, ref, rows, timing)
        yield  # pragma: no cover - makes this a generator

    def reset(self) -> None:  # noqa: B027 - optional hook
        """Forget warm-start data (a new run)."""

    def solve(
        self,
        z0: FloatArray,
        t0: float,
        ref: Reference,
        zbar: FloatArray,
        ubar: FloatArray,
        iterations: int = 1,
        tolerance: float = 1e-4,
        callback: Callable[[int, float], None] | None = None,
    ) -> SolveResult:
        """Solve from state ``z0`` at time ``t0`` [s], starting at the guess (zbar, ubar): every
        phase of :meth:`solve_phases` at once (the arguments are described there)."""
        return run_phases(self.solve_phases(z0, t0, ref, zbar, ubar, iterations, tolerance,
                                            callback, phased=False))

    def solve_phases(
        self,
        z0: FloatArray,
        t0: float,
        ref: Reference,
        zbar: FloatArray,
        ubar: FloatArray,
        iterations: int = 1,
        tolerance: float = 1e-4,
        callback: Callable[[int, float], None] | None = None,
        phased: bool = True,
    ) -> Generator[None, None, SolveResult]:
        """Solve from state ``z0`` at time ``t0`` [s], starting at the guess (zbar, ubar), as a
        generator that pauses after each phase (the clearance rows; then the subproblem's
        phases) and returns the :class:`SolveResult`: the guided MPC spreads the solves it
        only compares over several control steps. :meth:`solve` runs every phase at once.

        ``zbar`` (H+1, n_z) should start at z0 (a rollout of ``ubar`` is a good guess).
        ``callback(iteration, step)`` is called after each outer iteration (progress display).
        ``phased=False``: the subproblem in one phase (:meth:`_subproblem`).
        """
        pr = self.problem
        lay = pr.layout
        timing = {"clearance": 0.0, "linearise": 0.0, "solve": 0.0}
        total_iter = 0
        status, detail, violation = "failed", "", math.inf
        w_best: FloatArray | None = None
        rows = None
        sqp = 0
        for _ in range(iterations):
            sqp += 1
            t = time.perf_counter()
            rows = self.clearance.rows(zbar, t0 + pr.stage_times[1:])
            timing["clearance"] += time.perf_counter() - t
            yield
            if phased:
                sub = yield from self._subproblem_phases(z0, zbar, ubar, ref, rows, timing)
            else:
                sub = self._subproblem(z0, zbar, ubar, ref, rows, timing)
            total_iter += sub.iterations
            status, detail, violation = sub.status, sub.detail, sub.violation
            if sub.status not in OK_STATUSES or sub.w is None:
                break
            w_best = sub.w
            if sqp == iterations and callback is None:
                break  # the last iteration: its step is not needed
            zz, uu, _ = lay.split(sub.w)
            step = max(float(np.abs(zz - zbar).max()), float(np.abs(uu - ubar).max()))
            zbar, ubar = zz.copy(), uu.copy()
            if callback is not None:
                callback(sqp, step)
            if step < tolerance:
                break
        if w_best is None or rows is None:
            return SolveResult(
                status=status if status not in OK_STATUSES else "failed",
                z=None,
                u=None,
                iterations=total_iter,
                sqp_iterations=sqp,
                cost=math.inf,
                violation=violation,
                slack=math.inf,
                min_predicted_clearance=math.nan,
                t_clearance=timing["clearance"],
                t_linearise=timing["linearise"],
                t_solve=timing["solve"],
                detail=detail,
            )
        zz, uu, ss = lay.split(w_best)
        min_pred = rows.min_predicted(zz)
        return SolveResult(
            status=status,
            z=zz.copy(),
            u=uu.copy(),
            iterations=total_iter,
            sqp_iterations=sqp,
            cost=pr.cost(w_best, ref),
            violation=violation,
            slack=float(ss.max(initial=0.0)),
            min_predicted_clearance=min_pred,
            t_clearance=timing["clearance"],
            t_linearise=timing["linearise"],
            t_solve=timing["solve"],
            detail=detail,
            pair_rows=rows,
        )

