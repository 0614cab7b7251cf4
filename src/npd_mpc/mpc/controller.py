"""The closed-loop MPC controller: real-time iterations with fallback and a safe stop.

Every ``solve_period`` (default: the prediction step) the measured configuration q (from the
full-model plant) is mapped to the reduced state z, the previous plan is shifted by the elapsed
time and rolled out from z as the linearisation point, and the backend solves (one SQP iteration
by default: real-time iteration). Calls in between (a control period shorter than the step) hold
the current stage's planned input, as the prediction model does. The active candidate's QP may
take ``step_max_iter`` ADMM iterations (a deterministic step budget; ``qp_budget`` bounds its
wall time on a loaded machine).

Failure handling: a solve that fails, is infeasible, or whose clearance slack exceeds
``max_violation`` (contact predicted) never raises. The controller replays the shifted previous
plan for at most ``max_fallback_steps`` control steps, then commands a safe stop (all inputs zero:
every mode halts and the grasp is kept; when a moving obstacle would come within ``margin`` of the
standing team, the evasive stop of :mod:`.evasion` moves the object out of its way instead), and
returns to the solver's plans as soon as a solve succeeds. A plan that keeps the object still for
``stall_time`` while motion is commanded (a blocked path) ends the run in a recorded safe stop
(``done``).
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Generator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ..errors import ConfigurationError, InfeasibleError
from ..reduced import ReducedModel
from ..simulate import Controller
from ..team import FloatArray, Team
from .backend import Backend, SolveResult
from .candidates import (
    SLACK_PENALTY,
    Candidate,
    Chooser,
    RouteLog,
    planned_progress,
    problem_shift,
)
from .clearance import ClearanceModel
from .evasion import evasive_input
from .problem import MpcProblem, Reference, arm_x_lower
from .references import posture_targets, route_reference, route_speed
from .settings import MpcSettings

__all__ = ["MpcController", "MpcPrediction", "build_mpc_controller", "make_backend"]

SOLVERS = ("osqp", "ipopt")


def make_backend(name: str, problem: MpcProblem, clearance: ClearanceModel,
                 candidates: int = 1, realtime: bool = True) -> Backend:
    """The backend ``name`` ('osqp' or 'ipopt') for ``problem``; the QP backend solves with
    ``settings.qp_solver`` (OSQP directly, or another solver through qpsolvers), the NLP backend
    with ``settings.nlp_method``. ``candidates``: QPs per closed-loop step (they share the time
    budget); ``realtime=False`` (offline planning): no wall-time budget."""
    if name == "osqp":
        if problem.settings.qp_solver != "osqp":
            from .qpsolvers_ import QpsolversBackend

            return QpsolversBackend(problem, clearance, candidates)
        from .osqp_ import OsqpBackend

        return OsqpBackend(problem, clearance, candidates, realtime=realtime)
    if name == "ipopt":
        if problem.settings.nlp_method != "ipopt":
            from .structured import StructuredNlpBackend

            return StructuredNlpBackend(problem, clearance)
        from .casadi_ import IpoptBackend

        return IpoptBackend(problem, clearance, candidates, realtime=realtime)
    raise ConfigurationError(f"unknown MPC solver {name!r}; use one of {', '.join(SOLVERS)}")


def _solver_name(solver: str | None, settings: MpcSettings) -> str:
    if solver is None:
        return settings.solver
    name = solver.removeprefix("mpc-")
    if name == "mpc":
        return settings.solver
    if name not in SOLVERS:
        raise ConfigurationError(
            f"unknown MPC solver {solver!r}; use one of osqp, ipopt (or mpc-osqp, mpc-ipopt)"
        )
    return name


class MpcController(Controller):
    """Receding-horizon MPC over the locked modes, guided by route candidates.

    Parameters
    ----------
    team: the team. settings: the [strategy] table. world: obstacles (None: free space).
    velocity: commanded object velocity (2,) [m/s].
    goal, waypoints: optional object-centre targets [m] (waypoints first, then the goal).
    duration: how long the command lasts [s] (the guidance layer plans to the end of the
        commanded travel; default 60 s).
    solver: 'osqp' or 'ipopt' (default: ``settings.solver``).

    With ``settings.guided`` (default) the guidance layer (:mod:`npd_mpc.guidance`) proposes
    routes in distinct homotopy classes and, when the analytic feasibility test says internal
    reconfiguration suffices, the "stay on the line" candidate with its posture targets; one
    local MPC per candidate is solved: the active one in full every solve, one other in turn for
    comparison, spread over control steps (its reference, rollout and clearance rows; its
    linearisation; its QP set up; its iterations, ``alternative_phase_iterations`` a step:
    :meth:`_compare`), so that a step carries one whole QP and a small part of another. The
    best usable one is applied
    (:class:`~npd_mpc.mpc.candidates.Chooser`); a switch won by a comparison, which started from
    an earlier state, applies the active plan once more and the new route's own plan from the
    next solve. When the active candidate fails, every other one is solved at once. Without
    guidance, or when no route is usable, the MPC tracks the commanded velocity ("free").
    """

    def __init__(
        self,
        team: Team,
        settings: MpcSettings,
        world: Any | None,
        velocity: ArrayLike,
        *,
        goal: ArrayLike | None = None,
        waypoints: ArrayLike | None = None,
        duration: float | None = None,
        solver: str | None = None,
    ) -> None:
        self.team = team
        self.settings = settings
        self.world = world
        self.velocity = np.asarray(velocity, dtype=float).reshape(2)
        self.speed = float(np.hypot(*self.velocity))
        targets = ([] if waypoints is None else
                   list(np.asarray(waypoints, dtype=float).reshape(-1, 2)))
        if goal is not None:
            targets.append(np.asarray(goal, float).reshape(2))
        self.targets = targets
        self.goal = None if goal is None else np.asarray(goal, float).reshape(2)
        self.waypoints = None if waypoints is None else np.asarray(waypoints, float).reshape(-1, 2)
        self.duration = 60.0 if duration is None else float(duration)
        self.solver = _solver_name(solver, settings)
        self.name = f"mpc-{self.solver}"
        self.model: ReducedModel | None = None
        self._q0: FloatArray | None = None
        self.problem: MpcProblem | None = None
        self.backend: Backend | None = None  # the template; every candidate has a clone
        self.guidance: Any = None
        self._reset_state()

    # ------------------------------------------------------------------ state
    def _reset_state(self) -> None:
        self.done = False
        self._plan_u: FloatArray | None = None
        self._plan_t = 0.0
        self._u_prev = np.zeros(self.team.n_u)
        self._fallback_steps = 0
        self._last_mode = ""
        self._stall_since: float | None = None
        self._target_idx = 0
        self._heading: float | None = None
        if self.targets:
            start = (self.model.z_from_q(self._q0)[:2]
                     if self._q0 is not None and self.model is not None else np.zeros(2))
            d = self.targets[0] - start
            self._heading = float(np.arctan2(d[1], d[0])) if np.hypot(*d) > 0 else None
        self._info: dict[str, Any] = {}
        self.results: list[dict[str, Any]] = []
        self.applied: list[FloatArray] = []
        self.fallbacks = {"shifted_plan": 0, "safe_stop": 0}
        self.failures: dict[str, int] = {}
        self.recoveries = 0
        self.safe_stop_reason = ""
        #: safe-stop steps that moved away from a moving obstacle (npd_mpc.mpc.evasion)
        self.evasions = 0
        self._evading: FloatArray | None = None
        self.candidates: list[Candidate] = []
        self.active: Candidate | None = None
        #: the candidate solved with the active one's budget this step (:meth:`_budget_owner`,
        #: set by :meth:`_schedule`)
        self._owner: Candidate | None = None
        self._turn = 0
        self._last_replan = -math.inf
        self.route_log = RouteLog()
        self.guidance_ms: list[float] = []
        self.prediction: MpcPrediction | None = None
        self._x_sign: FloatArray | None = None
        #: per robot, the lower bound on s_i X_i the plans keep (:meth:`_update_x_floor`)
        self._x_floor: FloatArray | None = None
        self._pending: list[tuple[Candidate, Generator[None, None, None]]] = []
        self._waited = 0  # steps in a row the comparisons waited (comparison_wait_iterations)
        self._deferred_why = ""  # why the active candidate was chosen, until its plan applies
        self._warming = False
        self._now = 0.0
        self._t0 = 0.0
        self._pc = np.zeros(2)

    def reset(self, t0: float, q0: FloatArray) -> None:
        """Fix the grasp from ``q0``, build the problem and backend (once per grasp) and the
        guidance; plan the first routes."""
        model, z0 = ReducedModel.from_q(self.team, q0)
        if self.model is None or not np.allclose(model.offsets, self.model.offsets, atol=1e-12):
            self.model = model
            self.problem = MpcProblem(model, self.settings)
            clear = ClearanceModel(
                self.world, model, self.settings.pairs_per_stage,
                self.settings.cutoff + self.settings.margin, self.settings.robot_pairs,
                self.settings.midpoints, self.settings.margin, self.settings.clearance_refresh,
                self.settings.fresh_stages, self.settings.reuse_radius,
            )
            self.backend = make_backend(self.solver, self.problem, clear,
                                        candidates=self.settings.candidates_per_step)
        self.guidance = None  # the guidance plans from this start (its commanded line, origin)
        assert self.backend is not None and self.problem is not None
        self.backend.reset()
        self.backend.clearance.reset()
        self._q0 = np.asarray(q0, dtype=float).copy()
        self._reset_state()
        self._plan_t = self._t0 = t0
        x0 = self.problem.arm_x(z0)
        bad = np.flatnonzero(np.abs(x0) < _SINGULAR_X)
        if bad.size:
            i = int(bad[0])
            raise InfeasibleError(
                f"robot {i + 1} starts with its end-effector at X = {x0[i]:.2e} m in its body "
                "frame, at the singularity X = 0 of the object modes: the MPC cannot move the "
                f"object from there; start with |X| >= mu = {self.settings.mu} m"
            )
        qq = np.asarray(q0, dtype=float).reshape(-1, 5)
        for j, (name, (lo, hi)) in enumerate((("alpha", self.settings.alpha_limits),
                                              ("beta", self.settings.beta_limits))):
            out = np.flatnonzero((qq[:, 3 + j] < lo - 1e-9) | (qq[:, 3 + j] > hi + 1e-9))
            if out.size:
                i = int(out[0])
                raise InfeasibleError(
                    f"robot {i + 1} starts with {name} = {qq[i, 3 + j]:.4g} rad outside the "
                    f"MPC's {name}_limits [{lo:g}, {hi:g}] rad: widen [strategy] "
                    f"{name}_limits or start inside them"
                )
        self._x_sign = np.where(x0 < 0.0, -1.0, 1.0)
        self._update_x_floor(np.abs(x0))
        self.candidates = [self._new_candidate("free", "free")]
        self._now = t0
        if self.settings.guided and self.world is not None and len(self.world.obstacles):
            self._replan(t0, np.asarray(q0, dtype=float), force=True)
        else:
            self._warm_up(self.candidates, z0, t0)

    # ------------------------------------------------------------------ candidates
    def _new_candidate(self, label: str, kind: str, route: Any = None) -> Candidate:
        assert self.backend is not None
        backend = self.backend if not self.candidates else _clone(self.backend)
        return Candidate(label=label, kind=kind, backend=backend, route=route)

    def _make_guidance(self) -> Any:
        from ..guidance import Guidance

        s = self.settings
        params = {"mu": s.mu, "margin": s.margin}
        assert self.world is not None  # guidance runs only with obstacles
        return Guidance(self.team, self.world, s.guidance, margin=s.margin,
                        velocity=self.velocity, duration=self.duration, goal=self.goal,
                        waypoints=self.waypoints, feasibility_params=params)

    def _replan(self, t: float, q: FloatArray, force: bool = False) -> None:
        """Ask the guidance layer for routes; keep the candidates (and their warm starts) whose
        route label survives, add new ones, drop the rest — except the free one and the active
        one, which stays as long as its own MPC finds it usable (the analytic test behind the
        line candidate is sufficient, not necessary: re-run mid-manoeuvre it may say no)."""
        if not force and t - self._last_replan < self.settings.replan_period - 1e-9:
            return
        if self.guidance is None:
            self.guidance = self._make_guidance()
        t_start = time.perf_counter()
        plan = self.guidance.plan(q, t)
        self._last_replan = t
        old = {c.label: c for c in self.candidates}
        kept: list[Candidate] = []
        for route in plan.routes:
            c = old.get(route.label)
            if c is not None and (route.kind == "line" or self._route_gap(c, route) < ROUTE_MATCH):
                old.pop(route.label)
            else:
                c = self._same_route(route, old) if route.kind != "line" else None
            if c is None:
                c = self._new_candidate(route.label, route.kind, route)
            elif c is self.active and c.kind == "line":
                kept.append(c)  # keep the line and its posture targets as first planned
                continue
            c.route, c.kind = route, route.kind
            c.speed = route_speed(route, self.speed, self.settings)
            c.posture = (posture_targets(route, self._q0, self.settings, self._t0)
                         if route.kind == "line" and self._q0 is not None else None)
            kept.append(c)
        act = self.active
        if (act is not None and act.kind != "free" and act.label in old
                and (act.kind == "line" or not plan.routes)):
            # withdrawn (the line's analytic test re-run mid-manoeuvre, or no route within the
            # time left near the end), but kept while its own MPC finds it usable
            kept.append(old.pop(act.label))
        free = old.pop("free", None)
        kept.append(free if free is not None else self._new_candidate("free", "free"))
        fresh = [c for c in kept if c.evaluations == 0]
        self.candidates = kept
        assert self.model is not None
        self._warm_up(fresh, self.model.z_from_q(q), t)
        self.guidance_ms.append(1e3 * (time.perf_counter() - t_start))

    def _same_route(self, route: Any, old: dict[str, Candidate]) -> Candidate | None:
        """The unmatched detour candidate whose route ``route`` continues (a re-plan may name
        the same homotopy class differently once other obstacles come into view): the nearest
        one within ``ROUTE_MATCH`` metres over the next stretch, which keeps its name, plan
        and warm start."""
        best, best_d = None, ROUTE_MATCH
        for c in old.values():
            d = self._route_gap(c, route)
            if d < best_d:
                best, best_d = c, d
        if best is not None:
            old.pop(best.label)
        return best

    @staticmethod
    def _route_gap(c: Candidate, route: Any) -> float:
        """Largest distance [m] of ``route``'s next stretch from candidate ``c``'s route (inf
        when ``c`` has none or is the line)."""
        if c.route is None or c.kind == "line" or not hasattr(c.route, "distance"):
            return math.inf
        return float(np.max(c.route.distance(_stretch(route))))

    def _warm_up(self, fresh: list[Candidate], z: FloatArray, t: float) -> None:
        """Solve each new candidate once, so that its solver set-up (allocation, first
        factorisation) happens here, outside the control steps (the run's first plan with up to
        ``warm_up_iterations`` SQP iterations: the real-time iteration then starts from a
        converged plan, as SQP-RTI is initialised); the plan is kept as its warm start only."""
        target = self._target(z[:2])
        self._warming = True  # outside the control steps: the offline iteration cap
        try:
            for c in fresh:
                self._solve(c, z, t, target)
        finally:
            self._warming = False
        if self.active is None and fresh:  # the first plan: choose now, not in the first step
            s = self.settings
            self.active, _ = Chooser(s.switch_margin, s.switch_confirm).choose(
                None, fresh, self.candidates)

    def _reference(self, c: Candidate, z: FloatArray, target: FloatArray | None) -> Reference:
        pr, s = self.problem, self.settings
        assert pr is not None and self._x_sign is not None and self._x_floor is not None
        sign, lower = self._x_sign, self._x_floor
        if c.route is None:
            ref = pr.reference(z, self.velocity, self._u_prev, target, self._heading)
        else:
            w_c = s.w_line_contour if c.kind == "line" else s.w_contour
            s_now = c.route.project(z[:2])  # the object's progress, for both
            ref = route_reference(
                pr, z, self._now, c.route, self._carrot_speed(c, z, s_now), self._u_prev,
                w_contour=w_c, w_lag=s.w_lag, s0=s_now,
                x_sign=sign, x_lower=lower, end="stop" if self.targets else "continue",
                posture=c.posture,
            )
        ref.x_sign, ref.x_lower = sign, lower
        return ref

    def _update_x_floor(self, x_abs: FloatArray) -> None:
        """Set the lower bound on each arm's |X_i| the plans keep from its |X_i| now
        (:func:`~npd_mpc.mpc.problem.arm_x_lower`, the offline plans' rule: mu; for an arm
        closer than mu to X = 0, a start inside the band, |X_i| less 1 mm), which only rises
        from step to step, up to mu. A bound taken afresh from |X_i| at every step would let an
        arm the plans press against it creep towards the singularity by up to 1 mm a step (17 mm
        in 1.5 s measured). An arm found more than ``X_FLOOR_DIP`` below its bound (after
        fallback steps) is taken where it is, so that the plans stay feasible."""
        fresh = arm_x_lower(x_abs, self.settings.mu)
        floor = self._x_floor
        if floor is None or floor.shape != fresh.shape:
            self._x_floor = fresh
            return
        self._x_floor = np.where(x_abs < floor - X_FLOOR_DIP, fresh, np.maximum(floor, fresh))

    def _near(self, c: Candidate) -> bool:
        """Whether candidate ``c``'s route passes within ``switch_reach`` of the object centre
        (only such routes are solved for comparison)."""
        if c.route is None or self.model is None or not hasattr(c.route, "distance"):
            return True
        return float(c.route.distance(self._pc)) <= self.settings.switch_reach

    def _solve(self, c: Candidate, z: FloatArray, t: float, target: FloatArray | None) -> None:
        """Solve candidate ``c`` from (z, t) and score it (the active one with the full
        iteration budget, the others with ``alternative_max_iter``)."""
        for _ in self._solve_phases(c, z, t, target, phased=False):
            pass

    def _solve_phases(self, c: Candidate, z: FloatArray, t: float, target: FloatArray | None,
                      phased: bool = True) -> Generator[None, None, None]:
        """:meth:`_solve` as a generator that pauses between the backend's phases (the
        reference, rollout and clearance rows; the QP set up; its iterations): a comparison
        spread over control steps (:meth:`_compare`). ``phased=False``: one phase."""
        pr, s = self.problem, self.settings
        assert pr is not None
        if hasattr(c.backend, "iteration_cap"):
            owner = self.active if self._warming else self._owner
            compare_only = owner is not None and c is not owner
            c.backend.iteration_cap = (s.alternative_max_iter if compare_only else
                                       s.osqp_max_iter if self._warming else s.step_max_iter)
            c.backend.retry = not compare_only  # type: ignore[attr-defined]
            c.backend.phase_iterations = (  # type: ignore[attr-defined]
                s.alternative_phase_iterations if compare_only else 0)
            # before the first step and for a new candidate the iteration cap alone bounds the
            # solve: a wall-time stop there made runs differ from run to run
            c.backend.timed = not self._warming  # type: ignore[attr-defined]
        ref = self._reference(c, z, target)
        default = np.zeros((pr.horizon, self.team.n_u))
        default[:, :2] = ref.v_ref
        index = None if c.plan_u is None else problem_shift(pr, t - c.plan_t)
        ubar = c.guess(t, pr, default, index)
        shift = getattr(c.backend, "shift_duals", None)
        if shift is not None and index is not None:
            shift(index)
        try:
            zbar = pr.rollout(z, ubar)
            if not np.isfinite(zbar).all():
                raise FloatingPointError("non-finite rollout")
            iters = s.ipopt_outer if self.solver == "ipopt" else s.sqp_iterations
            if self._warming and self.active is None and self.solver != "ipopt":
                iters = max(iters, s.warm_up_iterations)  # a converged plan to start from
            if phased:
                res = yield from c.backend.solve_phases(z, t, ref, zbar, ubar, iters, s.tolerance)
            else:
                res = c.backend.solve(z, t, ref, zbar, ubar, iters, s.tolerance)
        except Exception as e:  # a failed solve never ends the run
            res = SolveResult(
                "failed", None, None, 0, 0, math.inf, math.inf, math.inf, math.nan, 0.0, 0.0, 0.0,
                detail=f"{type(e).__name__}: {e}",
            )
        c.result, c.ref, c.solved_at = res, ref, t
        c.evaluations += 1
        ok = res.ok and res.slack <= s.max_violation
        progress = planned_progress(pr, res.u, ref.v_ref) if ok else 0.0  # type: ignore[arg-type]
        c.usable = ok and (progress >= s.blocked_progress or c.kind == "free")
        if ok:
            c.plan_u, c.plan_z, c.plan_t = res.u, res.z, t
        c.score = self._score(c, res, ref) if c.usable else math.inf

    def _budget_owner(self) -> Candidate | None:
        """The candidate a control step solves with the active one's budget (``step_max_iter``,
        a retry; the others get a comparison's): the active one; when a re-plan withdrew its
        route, the candidate the chooser ranks first among the usable ones by their last solves
        (else the guidance's first route), so that one candidate, not none, gets the full
        budget; None before the first plan (all do). Chosen once per step, before its solves."""
        act = self.active
        if act is None or act in self.candidates or not self.candidates:
            return act
        usable = [c for c in self.candidates if c.usable and c.result is not None]
        return min(usable, key=Chooser.rank) if usable else self.candidates[0]

    def _compare(self, due: list[Candidate], solved: list[Candidate], z: FloatArray, t: float,
                 target: FloatArray | None) -> list[Candidate]:
        """Advance the comparisons in flight by one phase each (starting the ``due`` ones when
        none is in flight), so that a comparison adds one phase of work to a control step,
        not a whole QP; returns the candidates whose comparison finished now. A comparison of
        a candidate that left the candidates, became the active one or was solved in full
        this step (``solved``) is dropped."""
        keep = {id(c) for c in self.candidates if c is not self.active} - {id(c) for c in solved}
        live = [(c, g) for c, g in self._pending if id(c) in keep]
        for c, g in self._pending:
            if id(c) not in keep:
                g.close()
        if not live:
            live = [(c, self._solve_phases(c, z, t, target)) for c in due]
        finished = []
        for c, g in live:
            try:
                next(g)
            except StopIteration:
                finished.append(c)
        self._pending = [(c, g) for c, g in live if c not in finished]
        return finished

    def _comparisons_wait(self, full: list[Candidate], due: list[Candidate]) -> bool:
        """Whether this step's comparisons wait (do not advance, and none starts): the
        active candidate alone was solved in full, its QP took more than
        ``comparison_wait_iterations`` ADMM iterations (a hard QP: the step has no time to
        spare), and they have waited fewer than ``comparison_max_wait`` steps in a row. (When
        other candidates were solved in full, :meth:`_compare` runs to drop their comparisons.)"""
        s = self.settings
        act = self.active
        hard = (s.comparison_wait_iterations > 0 and bool(self._pending or due)
                and len(full) == 1 and full[0] is act and act is not None
                and hasattr(act.backend, "phase_iterations")  # the OSQP backend's phased QPs
                and act.result is not None
                and act.result.iterations > s.comparison_wait_iterations)
        if hard and self._waited < s.comparison_max_wait:
            self._waited += 1
            return True
        self._waited = 0
        return False

    def _carrot_speed(self, c: Candidate, z: FloatArray, s_now: Any = None) -> float:
        """The speed of the candidate's reference point along its route [m/s]: its route speed,
        raised (up to ``route_speed_max`` times the command and 0.95 u_max) when the rest of the
        route could not be covered in the time left at that speed (it catches up after being
        held back). ``s_now``: the route's arc length at the object centre, when known."""
        s = self.settings
        left = self._t0 + self.duration - self._now
        if s_now is None:
            s_now = c.route.project(z[:2])
        rest = float(c.route.length) - float(np.asarray(s_now).reshape(()))
        need = rest / left if left > 1e-6 else 0.0
        cap = max(min(s.route_speed_max * self.speed, 0.95 * s.u_max), self.speed)
        return float(min(max(c.speed, need), cap))

    def _score(self, c: Candidate, res: SolveResult, ref: Reference) -> float:
        """Estimated arrival time [s] at the end of the candidate's route from the plan's last
        state at the commanded speed (the same for every route, so a longer route costs more),
        plus SLACK_PENALTY per metre of slack."""
        pr = self.problem
        assert pr is not None and res.z is not None
        t_h = float(pr.stage_times[-1])
        slack = SLACK_PENALTY * max(res.slack, 0.0)
        if c.route is None:
            return math.inf  # "free" only when nothing else is usable
        s_h = float(np.asarray(c.route.project(res.z[-1, :2])).reshape(()))
        rest = max(float(c.route.length) - s_h, 0.0)
        return t_h + rest / max(self.speed, 1e-6) + slack

    def _schedule(self) -> tuple[list[Candidate], list[Candidate]]:
        """(the candidates to solve in full now, the comparisons to start). In full: all when
        none is active (or the active one was not usable last time); when a re-plan withdrew
        the active one's route, the candidate that takes over its budget
        (:meth:`_budget_owner`); else the active one.
        Comparisons: up to ``candidates_per_step - 1`` others that are due, unless the active
        one is the usable line candidate or a comparison is still in flight
        (:meth:`_compare`). An alternative whose last comparison would not have made it a
        switch (not usable, or not earlier than the active one by ``switch_margin``) waits
        twice as many solves before the next one (at most ``MAX_BACKOFF``); one that would is
        compared again as soon as possible (the switch needs ``switch_confirm`` wins in a
        row)."""
        act = self.active
        self._owner = owner = self._budget_owner()  # once per step, before its solves
        if owner is not act:
            # its route withdrawn by a re-plan: the candidate that takes over its budget alone
            # (the others are solved afresh in the same step only if that one fails)
            assert owner is not None
            return [owner], []
        if act is None or act not in self.candidates or not act.usable:
            return list(self.candidates), []
        if act.kind == "line" or self.settings.candidates_per_step < 2:
            return [act], []
        others = [c for c in self.candidates if c is not act and c.kind != "free"
                  and self._near(c)]
        for c in others:
            c.wait -= 1
        due = [c for c in others if c.wait <= 0]
        out: list[Candidate] = []
        if any(c in self.candidates and c is not act for c, _ in self._pending):
            return [act], out
        for _ in range(self.settings.candidates_per_step - 1):
            if not due:
                break
            self._turn = (self._turn + 1) % len(due)
            out.append(due.pop(self._turn))
        return [act], out

    def _back_off(self, evaluated: list[Candidate]) -> None:
        """After a step's comparisons: set when each compared alternative is due again."""
        act = self.active
        if act is None:
            return
        for c in evaluated:
            if c is act:
                continue
            lost = not c.usable or c.score > act.score - self.settings.switch_margin
            c.backoff = min(2 * c.backoff, MAX_BACKOFF) if lost else 1
            c.wait = c.backoff

    # ------------------------------------------------------------------ helpers
    def _target(self, pc: FloatArray) -> FloatArray | None:
        tol = self.settings.goal_tolerance
        while self._target_idx < len(self.targets) - 1 and np.hypot(
            *(self.targets[self._target_idx] - pc)
        ) < max(tol, float(np.hypot(*self.velocity)) * self.settings.step):
            self._target_idx += 1
        return self.targets[self._target_idx] if self.targets else None

    def _shifted_plan(self, t: float) -> FloatArray:
        assert self.problem is not None and self._plan_u is not None
        return self._plan_u[problem_shift(self.problem, t - self._plan_t)]

    # ------------------------------------------------------------------ the step
    def _held_input(self, t: float) -> FloatArray | None:
        """The last plan's input of the stage containing ``t`` when no solve is due (the last
        call solved successfully and less than ``solve_period`` has passed), else None."""
        if self._plan_u is None or self._fallback_steps or self._last_mode != "plan":
            return None
        assert self.problem is not None
        period = self.settings.solve_period or self.problem.step
        elapsed = t - self._plan_t
        if elapsed >= period - 1e-9:
            return None
        return self._shifted_plan(t)[0].copy()

    def __call__(self, t: float, q: FloatArray) -> FloatArray:
        if self.model is None or self.problem is None or self.backend is None:
            self.reset(t, q)
        held = self._held_input(t)
        if held is not None:  # between solves: zero-order hold of the plan, as predicted
            self._u_prev = held.copy()
            self.applied.append(held.copy())
            self._info = {"mode": "hold"}
            return held
        pr, s = self.problem, self.settings
        assert pr is not None and self.model is not None
        self._now = t
        if self.settings.guided and self.guidance is not None:
            self._replan(t, q)  # timed separately (guidance_time_ms)
        t_call, t_cpu = time.perf_counter(), time.thread_time()
        stops = self._time_stops()
        z = self.model.z_from_q(q)
        self._update_x_floor(np.abs(pr.arm_x(z)))
        self._pc = z[:2]
        target = self._target(z[:2])
        if target is not None:
            d = target - z[:2]
            if np.hypot(*d) > 0.5:  # far enough for a stable travel direction [m]
                self._heading = float(np.arctan2(d[1], d[0]))
        full, due = self._schedule()
        for c in full:
            self._solve(c, z, t, target)
        waited = self._comparisons_wait(full, due)
        finished = [] if waited else self._compare(due, full, z, t, target)
        # (a comparison competes only with an active candidate usable now: when that fails,
        # every other candidate is solved afresh below)
        evaluated = full + finished if any(c.usable for c in full) else list(full)
        chosen, why = Chooser(s.switch_margin, s.switch_confirm).choose(
            self.active, evaluated, self.candidates)
        if chosen is None and len(full) < len(self.candidates):
            rest = [c for c in self.candidates if c not in full]
            self._compare([], self.candidates, z, t, target)  # drop the comparisons in flight
            for c in rest:  # the active one failed: try every other candidate now
                self._solve(c, z, t, target)
            evaluated = full + rest
            chosen, why = Chooser(s.switch_margin, s.switch_confirm).choose(
                self.active, evaluated, self.candidates)
        # a comparison that finished now started from an earlier state: a switch to it applies
        # the active candidate's plan (solved now) once; the next solve solves it in full
        applied = chosen
        if (chosen is not None and chosen.solved_at < t - 1e-9 and self.active in full
                and self.active is not None and self.active.usable):
            applied = self.active
        res = (applied or self.active or self.candidates[0]).result
        assert res is not None
        mode = "plan"
        if chosen is not None and applied is not None:
            self._evading = None
            if self._fallback_steps:
                self.recoveries += 1
            self._fallback_steps = 0
            self.active = chosen
            self._back_off(evaluated)
            self._plan_u, self._plan_t = applied.plan_u, t
            u = applied.plan_u[0].copy()  # type: ignore[index]
            # the route log records the plans applied (a deferred switch when it is applied)
            self.route_log.apply(applied.label, t,
                                 (why or self._deferred_why) if applied is chosen else "")
            self._deferred_why = "" if applied is chosen else why
            self._set_prediction(applied, t)
        else:
            key = res.status if res.status not in ("solved", "inaccurate") else (
                "slack" if res.ok and res.slack > s.max_violation else "blocked")
            self.failures[key] = self.failures.get(key, 0) + 1
            self._fallback_steps += 1
            if self._plan_u is not None and self._fallback_steps <= s.max_fallback_steps:
                mode = "shifted_plan"
                u = self._shifted_plan(t)[0].copy()
            else:
                mode = "safe_stop"
                u = np.zeros(self.team.n_u)
                self._plan_u = None
                assert self._x_sign is not None
                evade = evasive_input(self.world, pr, np.asarray(q, dtype=float), z, t,
                                      self._x_sign, np.asarray(self.velocity, dtype=float),
                                      self._evading)
                if evade is not None:
                    u[:2] = evade
                    self.evasions += 1
                self._evading = evade
            self.fallbacks[mode] += 1
        ref = (applied or self.active or self.candidates[0]).ref
        assert ref is not None
        # blocked path: (almost) no progress planned or made while motion is commanded
        speed = float(np.hypot(u[0], u[1]))
        commanded = float(np.hypot(*ref.v_ref[0]))
        blocked = speed < s.stall_speed
        if applied is not None and commanded > 0:
            blocked = blocked or planned_progress(pr, applied.plan_u, ref.v_ref) < s.blocked_progress  # type: ignore[arg-type]
        if commanded > s.stall_speed and blocked:
            if self._stall_since is None:
                self._stall_since = t
            elif t - self._stall_since >= s.stall_time - 1e-9:
                self.done = True
                mode = "safe_stop"
                u = np.zeros(self.team.n_u)
                self.fallbacks["safe_stop"] += 1
                self.safe_stop_reason = (
                    f"path blocked: less than {100 * s.blocked_progress:.0f}% of the commanded "
                    f"progress possible for {s.stall_time:g} s up to t = {t:.2f} s (status "
                    f"{res.status}, predicted min clearance {res.min_predicted_clearance:.3f} m"
                    f"{', no route within reach' if len(self.candidates) == 1 else ''})"
                )
        else:
            self._stall_since = None
        if target is not None and self._target_idx == len(self.targets) - 1:
            z_goal = target - z[:2]
            if np.hypot(*z_goal) < s.goal_tolerance and speed < s.stall_speed:
                self.done = True
        self._u_prev = u.copy()
        self._last_mode = mode
        self.applied.append(u.copy())
        info = res.as_dict()
        # the whole MPC step (references, rollouts, clearances, linearisation, every candidate's
        # solve, the choice, fallback logic): what a control loop waits for; the guidance
        # layer's re-plans are timed apart (guidance_time_ms)
        shown = applied or self.active
        # solve_cpu_ms: the same window on this thread's CPU clock (what the step costs
        # whatever else the machine runs; the solvers run in this thread)
        info.update({"mode": mode, "solve_ms": 1e3 * (time.perf_counter() - t_call),
                     "solve_cpu_ms": 1e3 * (time.thread_time() - t_cpu),
                     "route": shown.label if shown is not None else "",
                     "candidates_solved": len(evaluated),
                     # the comparisons did not advance: the active QP was hard
                     "comparisons_waited": waited,
                     # solves this step cut by the wall-time budget (qp_budget): where the
                     # run's iterates, and so its outcome, can depend on the machine's load
                     "time_stops": self._time_stops() - stops})
        if mode == "safe_stop" and self.safe_stop_reason:
            info["safe_stop_reason"] = self.safe_stop_reason
        self._info = info
        self.results.append(info)
        return u

    def _time_stops(self) -> int:
        """Solves stopped by the wall-time budget so far, over every candidate's backend (they
        share the count)."""
        return 0 if self.backend is None else self.backend.time_stops.count

    def _set_prediction(self, c: Candidate, t: float) -> None:
        pr = self.problem
        assert pr is not None and c.result is not None
        self.prediction = MpcPrediction(
            t=t + pr.stage_times, z=c.result.z, u=c.result.u,  # type: ignore[arg-type]
            route=c.label, min_clearance=c.result.min_predicted_clearance, result=c.result,
        )

    def info(self) -> dict[str, Any]:
        """Diagnostics of the last step (status, solve times, slack, fallback mode, route)."""
        return dict(self._info)

    def summary(self) -> dict[str, Any]:
        """Run-level metrics: solve-time statistics, failure counts, modes used for avoidance,
        the routes used (``mpc_route``) and the guidance layer's time."""
        times, cpu = (np.array([[r["solve_ms"], r["solve_cpu_ms"]] for r in self.results]).T
                      if self.results else (np.zeros(1), np.zeros(1)))
        parts = {
            k: float(np.median([r[f"t_{k}_ms"] for r in self.results])) if self.results else 0.0
            for k in ("clearance", "linearise", "solve")
        }
        share = mode_shares(np.asarray(self.applied), self.velocity, self.team.n_robots)
        g = np.array(self.guidance_ms) if self.guidance_ms else np.zeros(0)
        return {
            "solver": self.solver,
            "solve_time_ms": {
                "median": float(np.median(times)),
                "p95": float(np.percentile(times, 95)),
                "max": float(np.max(times)),
            },
            # the step times on the thread's CPU clock: their tails do not move with the load
            "solve_cpu_time_ms": {
                "median": float(np.median(cpu)),
                "p95": float(np.percentile(cpu, 95)),
                "max": float(np.max(cpu)),
            },
            "solve_time_split_median_ms": parts,
            "mpc_steps": len(self.results),
            # steps with a solve cut by the wall-time budget: 0 means the run repeats exactly
            # whatever the load (the iteration budgets are deterministic)
            "time_stop_steps": int(sum(r.get("time_stops", 0) > 0 for r in self.results)),
            "candidates_per_step": float(np.mean([r.get("candidates_solved", 1)
                                                  for r in self.results])) if self.results else 0.0,
            "failures": dict(sorted(self.failures.items())),
            "failure_count": int(sum(self.failures.values())),
            "fallbacks": dict(self.fallbacks),
            "recoveries": self.recoveries,
            "safe_stop": bool(self.fallbacks["safe_stop"]),
            "evasive_steps": self.evasions,
            "safe_stop_reason": self.safe_stop_reason,
            "avoidance_mode_share": share,
            "mpc_route": self.route_log.to_dict(),
            "guidance_time_ms": {
                "plans": int(g.size),
                "median": float(np.median(g)) if g.size else 0.0,
                "max": float(np.max(g)) if g.size else 0.0,
                "total": float(np.sum(g)) if g.size else 0.0,
            },
            "max_slack": float(max((r["slack"] or 0.0) for r in self.results))
            if self.results
            else 0.0,
        }


@dataclass
class MpcPrediction:
    """The MPC's last applied plan: stage times ``t`` (H+1,) [s], predicted reduced states ``z``
    (H+1, 2+3N), inputs ``u`` (H, 2+2N), the candidate ``route`` it belongs to, the clearance
    pairs with active rows (``active_pairs``) and the smallest predicted clearance [m]."""

    t: FloatArray
    z: FloatArray
    u: FloatArray
    route: str
    min_clearance: float
    #: the solve the plan comes from (names :attr:`active_pairs` when they are first read)
    result: SolveResult | None = field(default=None, repr=False)

    @property
    def active_pairs(self) -> list[str]:
        """The pairs with active clearance rows in the plan's solve (labels, sorted)."""
        return [] if self.result is None else self.result.active_pairs


_SINGULAR_X = 1e-3  # [m] |X_i| below which the object modes are singular at the start
#: Most solves an alternative that lost its comparisons clearly waits before the next one.
MAX_BACKOFF = 16
#: How far [m] an arm may be found below its |X_i| bound before the bound follows it down.
X_FLOOR_DIP = 5e-3
#: Largest distance [m] between two routes of consecutive plans that count as the same route.
ROUTE_MATCH = 1.0
#: Length [m] of the stretch of a route compared by the match.
ROUTE_MATCH_STRETCH = 8.0


def _stretch(route: Any) -> FloatArray:
    """Points along the first ``ROUTE_MATCH_STRETCH`` metres of ``route``."""
    s = np.linspace(0.0, min(float(route.length), ROUTE_MATCH_STRETCH), 17)
    return np.asarray(route.point(s), dtype=float)


def _clone(backend: Backend) -> Backend:
    """A backend for another candidate: the same problem and compiled solver, its own warm
    start and clearance-row cache."""
    b = copy.copy(backend)
    b.clearance = copy.copy(backend.clearance)
    b.clearance.reset()
    b.reset()
    return b


def mode_shares(u: FloatArray, velocity: FloatArray, n: int) -> dict[str, float]:
    """Shares of sum |u^r|, sum |u^t| and |lateral object speed| (perpendicular to the command)
    in their total over the applied inputs (each a fraction in [0, 1]; 0 if all vanish)."""
    if u.size == 0:
        return {"rotation": 0.0, "translation": 0.0, "lateral": 0.0}
    v = np.asarray(velocity, float)
    nv = float(np.hypot(*v))
    perp = np.array([-v[1], v[0]]) / nv if nv > 0 else np.array([0.0, 1.0])
    lat = float(np.sum(np.abs(u[:, :2] @ perp)))
    rot = float(np.sum(np.abs(u[:, 2 : 2 + n])))
    tra = float(np.sum(np.abs(u[:, 2 + n : 2 + 2 * n])))
    tot = lat + rot + tra
    if tot <= 0:
        return {"rotation": 0.0, "translation": 0.0, "lateral": 0.0}
    return {"rotation": rot / tot, "translation": tra / tot, "lateral": lat / tot}


def build_mpc_controller(scenario: Any, solver: str | None = None) -> MpcController:
    """The MPC controller of ``scenario`` (a :class:`npd_mpc.scenario.Scenario`).

    Settings come from ``scenario.strategy`` when it is an MPC table, else the defaults; ``solver``
    ('osqp', 'ipopt', 'mpc-osqp', 'mpc-ipopt') overrides the table's solver.
    """
    st = getattr(scenario, "strategy", None)
    settings = st if isinstance(st, MpcSettings) else MpcSettings()
    team = scenario.build_team()
    world = scenario.build_world(team)
    cmd = scenario.command
    return MpcController(
        team,
        settings,
        world,
        scenario.command_velocity(),
        goal=getattr(cmd, "goal", None),
        waypoints=getattr(cmd, "waypoints", None),
        duration=scenario.duration,
        solver=solver if solver is not None else (st.kind if isinstance(st, MpcSettings) else None),
    )
