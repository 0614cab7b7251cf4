"""Run one scenario end to end: build the controller, simulate with the full-model plant and the
geometry layer's clearances, compute metrics and (with ``out_dir``) write the results.

Without ``out_dir`` nothing is written and matplotlib is never imported, so batch evaluation can
call :func:`run_scenario` many times cheaply. With ``out_dir``, the folder is created and checked to
be writable *before* the simulation (:func:`npd_mpc.outputs.prepare_output_dir`), and a failure
while writing is a one-line :class:`~npd_mpc.errors.OutputError`.
"""

from __future__ import annotations

import inspect
import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .errors import InfeasibleError
from .metrics import command_target, run_metrics
from .outputs import prepare_output_dir, writing
from .scenario import Scenario
from .simulate import SimulationResult, simulate
from .strategies import build_controller

log = logging.getLogger(__name__)


@dataclass
class RunOutcome:
    """What :func:`run_scenario` produced: ``metrics`` (JSON-ready), the simulation ``result``
    (None when the strategy found no admissible plan), and the files written."""

    scenario: Scenario
    strategy: str
    metrics: dict[str, Any]
    result: SimulationResult | None
    files: dict[str, Path] = field(default_factory=dict)

    def to_dataframe(self) -> Any:
        """The metrics as a one-row pandas DataFrame (see
        :func:`npd_mpc.tables.outcome_frame`; needs the ``batch`` extra)."""
        from .tables import outcome_frame

        return outcome_frame(self)

    def summary_lines(self) -> list[str]:
        """Three lines for the terminal."""
        m = self.metrics
        verdict = "SUCCESS" if m["success"] else "FAILED"

        def f(key: str, fmt: str) -> str:
            v = m.get(key)
            return "n/a" if v is None else format(v, fmt)

        return [
            f"{m['scenario']} / {m['strategy']}: {verdict} ({m['status']}"
            + (f": {m['reason']}" if m.get("reason") else "") + ")",
            f"min clearance {f('min_clearance', '.4f')} m, max grasp error "
            f"{f('max_grasp_error', '.2e')} m, max object path error "
            f"{f('max_object_path_error', '.2e')} m, min X {f('min_X', '.3f')} m",
            f"simulated {f('final_time', '.2f')} s in {f('wall_time', '.2f')} s wall time",
        ]


def run_scenario(scenario: Scenario, strategy: str | None = None, out_dir: str | Path | None = None,
                 animate: bool = False, progress: bool = False,
                 figures: bool = True) -> RunOutcome:
    """Simulate ``scenario`` with ``strategy`` (default: the file's kind).

    With ``out_dir``, writes ``metrics.json``, ``trajectory.csv`` and (``figures``)
    ``snapshots.png``, ``timeseries.png`` and, with ``animate``, ``animation.gif``.
    An inadmissible plan (:class:`~npd_mpc.errors.InfeasibleError`) is recorded in the metrics
    (``status = "infeasible"``), not raised.
    """
    sc = scenario if strategy is None else scenario.with_strategy(strategy)
    kind = sc.strategy.kind
    out = prepare_output_dir(out_dir) if out_dir is not None else None
    wall0 = time.perf_counter()
    team = sc.build_team()
    world = sc.build_world(team)
    q0 = sc.q0_array()
    controller = build_controller(sc, team=team, world=world)
    result: SimulationResult | None = None
    try:
        result = simulate(
            team, q0, controller, sc.duration, dt=sc.dt, control_period=sc.control_period,
            grasp_gain=sc.team.grasp_gain, world=world, stop_on_collision=True,
            clearance="minimum",
            progress=f"{sc.name}/{kind}" if progress else False,
        )
    except InfeasibleError as e:
        metrics: dict[str, Any] = {
            "scenario": sc.name, "strategy": kind, "success": False, "collided": False,
            "status": "infeasible", "reason": str(e), "min_clearance": None,
            "max_grasp_error": None, "max_object_path_error": None, "min_X": None,
            "final_time": 0.0, "wall_time": time.perf_counter() - wall0,
        }
    else:
        metrics = run_metrics(result, sc.name, kind, sc.command_velocity(), sc.duration,
                              goal=command_target(sc.command),
                              arrival_tolerance=sc.command.arrival_tolerance)
        metrics["wall_time"] = time.perf_counter() - wall0
        summary = getattr(controller, "summary", None)
        if callable(summary):
            metrics.update(summary())
    if kind == "reconfiguration" and "feasibility" not in metrics:
        from .feasibility import feasibility_test

        plan = getattr(controller, "plan", None)
        metrics["feasibility"] = feasibility_test(sc, plan=plan).to_dict() if plan is not None \
            else {"feasible": False, "Tc": None, "robots": [], "reason": metrics["reason"]}
    outcome = RunOutcome(sc, kind, metrics, result)
    if out is not None:
        with writing(out):
            _write(outcome, world, out, figures=figures, animate=animate, progress=progress)
    return outcome


def _write(outcome: RunOutcome, world: Any, out: Path, *, figures: bool, animate: bool,
           progress: bool) -> None:
    """The files of a run into ``out`` (an existing, writable folder)."""
    sc, result = outcome.scenario, outcome.result
    (out / "scenario.toml").write_text(sc.to_toml())
    outcome.files["scenario"] = out / "scenario.toml"
    if result is not None:
        outcome.files["trajectory"] = result.to_csv(out / "trajectory.csv")
        if figures:
            from . import plots

            outcome.files["snapshots"] = plots.snapshots(result, sc, world, out / "snapshots.png")
            outcome.files["timeseries"] = plots.timeseries(result, sc, out / "timeseries.png",
                                                           world)
            if animate:
                log.info("writing %s (about 0.1 s per frame)", out / "animation.gif")
                outcome.files["animation"] = plots.animate(result, sc, world,
                                                           out / "animation.gif",
                                                           progress=progress)
    path = out / "metrics.json"
    path.write_text(json.dumps(outcome.metrics, indent=2) + "\n")
    outcome.files["metrics"] = path
    log.info("wrote %s to %s", ", ".join(p.name for p in outcome.files.values()), out)


def accepts(fn: Any, keyword: str) -> bool:
    """Whether ``fn`` takes the keyword argument ``keyword`` (for optional features of a callee,
    such as a ``progress`` flag, that its version may not have yet)."""
    try:
        params = inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False
    return keyword in params or any(p.kind is p.VAR_KEYWORD for p in params.values())
