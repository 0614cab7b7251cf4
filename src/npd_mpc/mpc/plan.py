"""Offline planning: one long-horizon MPC solve for the whole manoeuvre, replayed and checked.

The horizon covers the scenario's duration (``ceil(duration / step)`` stages of ``step``); the
backend iterates to convergence (``plan_iterations`` SQP / outer iterations) from a
route-following initial guess of each guidance candidate in turn. The planned inputs are then
replayed open loop (piecewise constant over each step) in the simulator with the full 5N model,
and the replay is checked: minimum clearance against the margin, grasp error, and the distance
between the planned and the replayed object path.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigurationError
from ..reduced import ReducedModel
from ..simulate import Controller, SimulationResult, simulate
from ..team import FloatArray
from .backend import SolveResult
from .clearance import ClearanceModel
from .controller import _clone, _solver_name, make_backend
from .problem import MpcProblem, Reference
from .references import posture_targets, route_reference, route_speed
from .settings import MpcSettings

__all__ = ["PlanOutcome", "PlannedInputs", "plan_scenario"]

#: Longest offline horizon (stages); longer manoeuvres need a larger step.
MAX_PLAN_STAGES = 400


class PlannedInputs(Controller):
    """Replays planned inputs ``u`` (H, n_u), each held for ``step`` [s]; zero afterwards."""

    name = "plan-replay"

    def __init__(self, u: FloatArray, step: float, t0: float = 0.0) -> None:
        self.u = np.asarray(u, dtype=float)
        self.step = float(step)
        self.t0 = float(t0)

    def __call__(self, t: float, q: FloatArray) -> FloatArray:
        k = int(math.floor((t - self.t0) / self.step + 1e-9))
        if k >= len(self.u):
            return np.zeros(self.u.shape[1])
        return self.u[max(k, 0)]


@dataclass
class PlanOutcome:
    """A plan, its replay and the checks."""

    solve: SolveResult
    t: FloatArray
    z: FloatArray
    u: FloatArray
    replay: SimulationResult
    checks: dict[str, Any]
    files: dict[str, Path] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        """True when the plan solved and its replay is collision-free with the grasp kept."""
        return bool(self.checks["ok"])

    def summary_lines(self) -> list[str]:
        """Three lines for the terminal."""
        c = self.checks
        return [
            f"plan {c['scenario']} / {c['solver']}: {'OK' if c['ok'] else 'FAILED'} "
            f"(route {c.get('route', 'free')}, status {c['status']}, {c['sqp_iterations']} "
            f"iterations, {c['stages']} stages, {c['solve_time_s']:.2f} s)",
            f"replay: min clearance {c['replay_min_clearance']:.4f} m (margin "
            f"{c['margin']:g} m), max grasp error "
            f"{c['replay_max_grasp_error']:.2e} m, plan-replay object path gap "
            f"{c['max_path_gap']:.2e} m",
            f"object travelled {c['object_travel']:.3f} m; max slack {c['max_slack']:.2e} m",
        ]


def plan_scenario(
    scenario: Any,
    solver: str | None = None,
    out_dir: str | Path | None = None,
    *,
    iterations: int | None = None,
    clearance_tolerance: float = 1e-3,
    grasp_tolerance: float = 1e-6,
    progress: bool | Callable[[str], None] | None = None,
) -> PlanOutcome:
    """Plan ``scenario``'s whole manoeuvre offline, replay it, check it and (``out_dir``) write
    ``plan.csv`` (t, z, u per stage), ``trajectory.csv`` (the replay) and ``plan.json``.

    With guidance (``[strategy] guided``, the default) the guidance layer's candidates are
    planned in turn — the "stay on the line" reconfiguration first, then the routes, shortest
    first, then plain velocity tracking — each from its own route-following initial guess, and
    the first whose replay holds is kept (else the one whose replay came closest).
    ``checks["ok"]`` means: solved, the replay ran to the end with every clearance >= the
    margin less ``clearance_tolerance`` [m] and the grasp error <= ``grasp_tolerance`` [m].
    ``progress``: True for a progress bar over the candidates' iterations (tqdm, on stderr),
    or a callable that receives a line per candidate tried.
    """
    st = getattr(scenario, "strategy", None)
    if not isinstance(st, MpcSettings) and hasattr(scenario, "with_strategy"):
        scenario = scenario.with_strategy("mpc")  # the MPC's defaults, the file's margin kept
        st = scenario.strategy
    settings = st if isinstance(st, MpcSettings) else MpcSettings()
    name = _solver_name(solver if solver is not None else
                        (st.kind if isinstance(st, MpcSettings) else None), settings)
    stages = int(math.ceil(scenario.duration / settings.step - 1e-9))
    if stages > MAX_PLAN_STAGES:
        raise ConfigurationError(
            f"the plan would need {stages} stages of {settings.step:g} s for {scenario.duration:g} "
            f"s (at most {MAX_PLAN_STAGES}); raise [strategy] step or shorten the duration"
        )
    stages = max(stages, 2)
    team = scenario.build_team()
    world = scenario.build_world(team)
    q0 = scenario.q0_array()
    model, z0 = ReducedModel.from_q(team, q0)
    problem = MpcProblem(model, settings, horizon=stages, step=settings.step)
    clear = ClearanceModel(world, model, settings.pairs_per_stage, settings.cutoff + settings.margin,
                           settings.robot_pairs, settings.midpoints, settings.margin)
    template = make_backend(name, problem, clear, realtime=False)
    v = scenario.command_velocity()
    candidates = _candidates(scenario, settings, team, world, problem, q0, z0, v)
    n_iter = iterations if iterations is not None else settings.plan_iterations
    t_grid = np.arange(stages + 1, dtype=np.float64) * problem.step
    best: PlanOutcome | None = None
    tried: list[dict[str, Any]] = []
    bar = None
    if progress is True:
        from tqdm.auto import tqdm

        bar = tqdm(total=n_iter * len(candidates), desc="plan", unit="it", leave=False)
    for k, (label, ref) in enumerate(candidates):
        if callable(progress):
            progress(f"planning candidate {k + 1}/{len(candidates)}: {label}")
        if bar is not None:
            bar.set_description(f"plan: {label}")
        backend = template if k == 0 else _clone(template)
        ubar = np.zeros((stages, model.n_u))
        ubar[:, :2] = ref.v_ref
        zbar = problem.rollout(z0, ubar)
        done = [0]

        def tick(it: int, step: float, done: list[int] = done) -> None:
            if bar is not None:
                bar.update(it - done[0])
                done[0] = it

        res = backend.solve(z0, 0.0, ref, zbar, ubar, n_iter, settings.tolerance, callback=tick)
        if bar is not None:
            bar.update(n_iter - done[0])  # converged early: the rest of this candidate's share
        outcome = _replay(scenario, settings, name, team, world, q0, problem, res, t_grid,
                          clearance_tolerance, grasp_tolerance)
        outcome.checks["route"] = label
        tried.append({"route": label, "status": res.status, "ok": outcome.ok,
                      "replay_min_clearance": outcome.checks["replay_min_clearance"]})
        if best is None or _better(outcome, best):
            best = outcome
        if outcome.ok:
            break
    if bar is not None:
        bar.close()
    assert best is not None
    best.checks["candidates"] = tried
    if out_dir is not None:
        best.files = write_plan(best, Path(out_dir))
    return best


def _candidates(scenario: Any, settings: MpcSettings, team: Any, world: Any,
                problem: MpcProblem, q0: FloatArray, z0: FloatArray, v: FloatArray
                ) -> list[tuple[str, Reference]]:
    """(label, reference) of every candidate to plan, in the order they are tried."""
    goal = getattr(scenario.command, "goal", None)
    free = ("free", problem.reference(z0, v, None, goal))
    if not settings.guided or not world.obstacles:
        return [free]
    from ..guidance import Guidance

    waypoints = getattr(scenario.command, "waypoints", None)
    guidance = Guidance(team, world, settings.guidance, margin=settings.margin, velocity=v,
                        duration=scenario.duration, goal=goal, waypoints=waypoints,
                        feasibility_params={"mu": settings.mu, "margin": settings.margin})
    routes = sorted(guidance.plan(q0, 0.0).routes, key=lambda r: (r.kind != "line", r.length))
    speed = float(np.hypot(*v))
    sign, lower = problem.x_bounds(z0)
    out = []
    for r in routes:
        w_c = settings.w_line_contour if r.kind == "line" else settings.w_contour
        posture = posture_targets(r, q0, settings, 0.0) if r.kind == "line" else None
        ref = route_reference(problem, z0, 0.0, r, route_speed(r, speed, settings),
                              np.zeros(problem.model.n_u), w_contour=w_c, w_lag=settings.w_lag,
                              x_sign=sign, x_lower=lower,
                              end="stop" if goal is not None or waypoints else "continue",
                              posture=posture)
        out.append((r.label, ref))
    return out + [free]


def _better(a: PlanOutcome, b: PlanOutcome) -> bool:
    """Whether plan ``a`` is preferable to ``b``: ok first, then the larger replay clearance."""
    if a.ok != b.ok:
        return a.ok
    return a.checks["replay_min_clearance"] > b.checks["replay_min_clearance"]


def _replay(scenario: Any, settings: MpcSettings, name: str, team: Any, world: Any,
            q0: FloatArray, problem: MpcProblem, res: SolveResult, t: FloatArray,
            clearance_tolerance: float, grasp_tolerance: float) -> PlanOutcome:
    """Replay a solve's plan open loop with the full model and check it."""
    stages = problem.horizon
    if not res.ok:
        u_plan = np.zeros((stages, problem.model.n_u))
        z_plan = problem.rollout(problem.model.z_from_q(q0), u_plan)
    else:
        u_plan, z_plan = res.u, res.z  # type: ignore[assignment]
    replay = simulate(team, q0, PlannedInputs(u_plan, problem.step), stages * problem.step,
                      dt=scenario.dt, control_period=problem.step, world=world)
    path = replay.object_path()
    idx = np.clip(np.rint(t / replay.dt).astype(int), 0, len(path) - 1)
    gap = float(np.max(np.hypot(*(path[idx] - z_plan[:, :2]).T)))
    min_clear = float(np.nanmin(replay.clearance)) if replay.clearance is not None else math.inf
    max_grasp = float(np.max(replay.grasp_error))
    checks: dict[str, Any] = {
        "scenario": scenario.name,
        "solver": name,
        "status": res.status,
        "detail": res.detail,
        "stages": stages,
        "step": problem.step,
        "sqp_iterations": res.sqp_iterations,
        "solver_iterations": res.iterations,
        "cost": res.cost if math.isfinite(res.cost) else None,
        "max_slack": res.slack if math.isfinite(res.slack) else None,
        "solve_time_s": res.wall_time,
        "replay_status": replay.status,
        "replay_min_clearance": min_clear,
        "replay_max_grasp_error": max_grasp,
        "max_path_gap": gap,
        "object_travel": float(np.hypot(*(path[-1] - path[0]))),
        "margin": settings.margin,
        "clearance_tolerance": clearance_tolerance,
        "grasp_tolerance": grasp_tolerance,
    }
    checks["ok"] = bool(
        res.ok and replay.status == "completed"
        and min_clear >= settings.margin - clearance_tolerance and max_grasp <= grasp_tolerance
    )
    return PlanOutcome(res, t, z_plan, u_plan, replay, checks)


def write_plan(outcome: PlanOutcome, out: Path) -> dict[str, Path]:
    """Write plan.csv, trajectory.csv (the replay) and plan.json into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    n = outcome.replay.team.n_robots
    header = ["t", "pc_x", "pc_y"]
    for i in range(1, n + 1):
        header += [f"phi{i}", f"alpha{i}", f"beta{i}"]
    header += ["ux", "uy"] + [f"ur{i}" for i in range(1, n + 1)] + [f"ut{i}" for i in range(1, n + 1)]
    plan_csv = out / "plan.csv"
    with plan_csv.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        for k, tk in enumerate(outcome.t):
            uk = outcome.u[k] if k < len(outcome.u) else np.full(outcome.u.shape[1], np.nan)
            w.writerow([f"{tk:.6g}"] + [repr(float(x)) for x in outcome.z[k]]
                       + ["" if math.isnan(x) else repr(float(x)) for x in uk])
    files = {"plan": plan_csv, "trajectory": outcome.replay.to_csv(out / "trajectory.csv")}
    summary = dict(outcome.checks)
    summary["solve"] = outcome.solve.as_dict()
    (out / "plan.json").write_text(json.dumps(summary, indent=2) + "\n")
    files["summary"] = out / "plan.json"
    return files
