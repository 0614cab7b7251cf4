"""The closed-loop MPC controller: real-time iterations with fallback and a safe stop.

Every ``solve_period`` (default: the prediction step) the measured configuration q (from the
full-model plant) is mapped to the reduced state z, the previous plan is shifted by the elapsed
time and rolled out from z as the linearisation point, and the backend solves (one SQP iteration
by default: real-time iteration). Calls in between (a control period shorter than the step) hold
the current stage's planned input, as the prediction model does.

Failure handling: a solve that fails, is infeasible, or whose clearance slack exceeds
``max_violation`` (contact predicted) never raises. The controller replays the shifted previous
plan for at most ``max_fallback_steps`` control steps, then commands a safe stop (all inputs zero:
every mode halts and the grasp is kept), and returns to the solver's plans as soon as a solve
succeeds. A plan that keeps the object still for ``stall_time`` while motion is commanded (a
blocked path) ends the run in a recorded safe stop (``done``).
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ..errors import ConfigurationError
from ..reduced import ReducedModel
from ..simulate import Controller
from ..team import FloatArray, Team
from .backend import Backend, SolveResult
from .clearance import ClearanceModel
from .problem import MpcProblem
from .settings import MpcSettings

__all__ = ["MpcController", "build_mpc_controller", "make_backend"]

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
    """Receding-horizon MPC over the locked modes.

    Parameters
    ----------
    team: the team. settings: the [strategy] table. world: obstacles (None: free space).
    velocity: commanded object velocity (2,) [m/s].
    goal, waypoints: optional object-centre targets [m] (waypoints first, then the goal).
    solver: 'osqp' or 'ipopt' (default: ``settings.solver``).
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
        solver: str | None = None,
    ) -> None:
        self.team = team
        self.settings = settings
        self.world = world
        self.velocity = np.asarray(velocity, dtype=float).reshape(2)
        targets = ([] if waypoints is None else
                   list(np.asarray(waypoints, dtype=float).reshape(-1, 2)))
        if goal is not None:
            targets.append(np.asarray(goal, float).reshape(2))
        self.targets = targets
        self.solver = _solver_name(solver, settings)
        self.name = f"mpc-{self.solver}"
        self.model: ReducedModel | None = None
        self._q0: FloatArray | None = None
        self.problem: MpcProblem | None = None
        self.backend: Backend | None = None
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

    def reset(self, t0: float, q0: FloatArray) -> None:
        """Fix the grasp from ``q0`` and build the problem and backend (once per grasp)."""
        model, _ = ReducedModel.from_q(self.team, q0)
        if self.model is None or not np.allclose(model.offsets, self.model.offsets, atol=1e-12):
            self.model = model
            self.problem = MpcProblem(model, self.settings)
            clear = ClearanceModel(
                self.world, model, self.settings.pairs_per_stage,
                self.settings.cutoff + self.settings.margin, self.settings.robot_pairs,
                self.settings.midpoints, self.settings.margin, self.settings.clearance_refresh,
                self.settings.fresh_stages, self.settings.reuse_radius,
            )
            self.backend = make_backend(self.solver, self.problem, clear)
        assert self.backend is not None
        self.backend.reset()
        self.backend.clearance.reset()
        self._q0 = np.asarray(q0, dtype=float).copy()
        self._reset_state()
        self._plan_t = t0

    # ------------------------------------------------------------------ helpers
    def _target(self, pc: FloatArray) -> FloatArray | None:
        tol = self.settings.goal_tolerance
        while self._target_idx < len(self.targets) - 1 and np.hypot(
            *(self.targets[self._target_idx] - pc)
        ) < max(tol, float(np.hypot(*self.velocity)) * self.settings.step):
            self._target_idx += 1
        return self.targets[self._target_idx] if self.targets else None

    def _guess(self, t: float) -> FloatArray:
        h, nu = self.problem.horizon, self.team.n_u  # type: ignore[union-attr]
        if self._plan_u is None:
            u = np.zeros((h, nu))
            u[:, :2] = self.velocity
            return u
        # the previous plan's inputs at the new stage times (linear between its stages, so a
        # control period shorter than the prediction step shifts by a fraction of a stage)
        m = (t - self._plan_t) / self.problem.step  # type: ignore[union-attr]
        pos = np.clip(m + np.arange(h), 0.0, h - 1.0)
        i0 = np.floor(pos + 1e-9).astype(int)
        i1 = np.minimum(i0 + 1, h - 1)
        f = np.clip(pos - i0, 0.0, 1.0)[:, None]
        return (1.0 - f) * self._plan_u[i0] + f * self._plan_u[i1]

    def _shift_count(self, t: float) -> int:
        return int(np.floor((t - self._plan_t) / self.problem.step + 0.5))  # type: ignore[union-attr]

    # ------------------------------------------------------------------ the step
    def _held_input(self, t: float) -> FloatArray | None:
        """The last plan's input of the stage containing ``t`` when no solve is due (the last
        call solved successfully and less than ``solve_period`` has passed), else None."""
        if self._plan_u is None or self._fallback_steps or self._last_mode != "plan":
            return None
        step = self.settings.step
        period = self.settings.solve_period or step
        elapsed = t - self._plan_t
        if elapsed >= period - 1e-9:
            return None
        return self._plan_u[min(int(elapsed / step + 1e-9), len(self._plan_u) - 1)].copy()

    def __call__(self, t: float, q: FloatArray) -> FloatArray:
        if self.model is None or self.problem is None or self.backend is None:
            self.reset(t, q)
        held = self._held_input(t)
        if held is not None:  # between solves: zero-order hold of the plan, as predicted
            self._u_prev = held.copy()
            self.applied.append(held.copy())
            self._info = {"mode": "hold"}
            return held
        t_call = time.perf_counter()
        pr, be, s = self.problem, self.backend, self.settings
        assert pr is not None and be is not None and self.model is not None
        z = self.model.z_from_q(q)
        target = self._target(z[:2])
        if target is not None:
            d = target - z[:2]
            if np.hypot(*d) > 0.5:  # far enough for a stable travel direction [m]
                self._heading = float(np.arctan2(d[1], d[0]))
        ref = pr.reference(z, self.velocity, self._u_prev, target, self._heading)
        ubar = self._guess(t)
        shift = getattr(be, "shift_duals", None)
        if shift is not None:
            shift(self._shift_count(t))
        try:
            zbar = pr.rollout(z, ubar)
            if not np.all(np.isfinite(zbar)):
                raise FloatingPointError("non-finite rollout")
            iters = s.ipopt_outer if self.solver == "ipopt" else s.sqp_iterations
            res = be.solve(z, t, ref, zbar, ubar, iters, s.tolerance)
        except Exception as e:  # a failed solve never ends the run
            res = SolveResult(
                "failed", None, None, 0, 0, math.inf, math.inf, math.inf, math.nan, 0.0, 0.0, 0.0,
                detail=f"{type(e).__name__}: {e}",
            )
        ok = res.ok and res.slack <= s.max_violation
        mode = "plan"
        if ok:
            if self._fallback_steps:
                self.recoveries += 1
            self._fallback_steps = 0
            self._plan_u = res.u
            self._plan_t = t
            u = res.u[0].copy()  # type: ignore[index]
        else:
            key = res.status if res.status != "solved" and res.status != "inaccurate" else "slack"
            self.failures[key] = self.failures.get(key, 0) + 1
            self._fallback_steps += 1
            if self._plan_u is not None and self._fallback_steps <= s.max_fallback_steps:
                mode = "shifted_plan"
                u = self._guess(t)[0]
            else:
                mode = "safe_stop"
                u = np.zeros(self.team.n_u)
                self._plan_u = None
            self.fallbacks[mode] += 1
        # blocked path: (almost) no progress planned or made while motion is commanded
        speed = float(np.hypot(u[0], u[1]))
        commanded = float(np.hypot(*ref.v_ref[0]))
        blocked = speed < s.stall_speed
        if ok and commanded > 0:
            want = ref.v_ref.sum(axis=0)
            planned = float(res.u[:, :2].sum(axis=0) @ want) / float(want @ want)  # type: ignore[index]
            blocked = blocked or planned < s.blocked_progress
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
                    f"{res.status}, predicted min clearance {res.min_predicted_clearance:.3f} m)"
                )
        else:
            self._stall_since = None
        if target is not None and self._target_idx == len(self.targets) - 1:
            if np.hypot(*(target - z[:2])) < s.goal_tolerance and speed < s.stall_speed:
                self.done = True
        self._u_prev = u.copy()
        self._last_mode = mode
        self.applied.append(u.copy())
        info = res.as_dict()
        # the whole MPC step (references, rollout, clearances, linearisation, solve, fallback
        # logic): what a control loop waits for
        info.update({"mode": mode, "solve_ms": 1e3 * (time.perf_counter() - t_call)})
        if mode == "safe_stop" and self.safe_stop_reason:
            info["safe_stop_reason"] = self.safe_stop_reason
        self._info = info
        self.results.append(info)
        return u

    def info(self) -> dict[str, Any]:
        """Diagnostics of the last step (status, solve times, slack, fallback mode)."""
        return dict(self._info)

    def summary(self) -> dict[str, Any]:
        """Run-level metrics: solve-time statistics, failure counts, modes used for avoidance."""
        times = np.array([r["solve_ms"] for r in self.results]) if self.results else np.zeros(1)
        parts = {
            k: float(np.median([r[f"t_{k}_ms"] for r in self.results])) if self.results else 0.0
            for k in ("clearance", "linearise", "solve")
        }
        share = mode_shares(np.asarray(self.applied), self.velocity, self.team.n_robots)
        return {
            "solver": self.solver,
            "solve_time_ms": {
                "median": float(np.median(times)),
                "p95": float(np.percentile(times, 95)),
                "max": float(np.max(times)),
            },
            "solve_time_split_median_ms": parts,
            "mpc_steps": len(self.results),
            "failures": dict(sorted(self.failures.items())),
            "failure_count": int(sum(self.failures.values())),
            "fallbacks": dict(self.fallbacks),
            "recoveries": self.recoveries,
            "safe_stop": bool(self.fallbacks["safe_stop"]),
            "safe_stop_reason": self.safe_stop_reason,
            "avoidance_mode_share": share,
            "max_slack": float(max((r["slack"] or 0.0) for r in self.results))
            if self.results
            else 0.0,
        }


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
        solver=solver if solver is not None else (st.kind if isinstance(st, MpcSettings) else None),
    )
