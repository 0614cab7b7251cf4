"""Candidates of the guided MPC and the choice between them (DESIGN.md §9).

A :class:`Candidate` is one local MPC problem: the same :class:`~npd_mpc.mpc.problem.MpcProblem`
with its own references (a route from the guidance layer, the "stay on the line"
reconfiguration, or — the last resort — plain velocity tracking), its own backend instance (so
its own warm start and factorisation) and its own last plan.

:class:`Chooser` applies the best feasible candidate and keeps the choice stable:

- a candidate is *usable* when its last solve succeeded with clearance slack within the limit
  and its plan makes progress (at least ``blocked_progress`` of its own reference);
- the "line" candidate (internal reconfiguration keeps the object on its commanded line) wins
  whenever it is usable;
- otherwise routes compete on their estimated arrival time (horizon time plus the rest of the
  route at the route speed, plus a penalty on any slack); the active route is kept unless
  another is better by ``switch_margin`` seconds on ``switch_confirm`` consecutive evaluations,
  or the active one is not usable;
- "free" (no route) is used only when nothing else is usable.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..team import FloatArray
from .backend import Backend, SolveResult
from .problem import MpcProblem, Reference
from .references import PostureTargets

__all__ = ["Candidate", "Chooser", "RouteLog"]

#: Seconds of estimated arrival time charged per metre of clearance slack.
SLACK_PENALTY = 100.0  # [s/m]


@dataclass
class Candidate:
    """One local MPC problem of the guided MPC (module docstring)."""

    label: str
    kind: str  # "line" | "direct" | "detour" | "free"
    backend: Backend
    route: Any = None  # a guidance Route (None for "free")
    speed: float = 0.0  # route speed [m/s]
    posture: PostureTargets | None = None
    plan_u: FloatArray | None = None  # inputs of the last usable plan
    plan_z: FloatArray | None = None
    plan_t: float = 0.0  # when that plan was made [s]
    result: SolveResult | None = None
    ref: Reference | None = None
    solved_at: float = -math.inf  # the time of the state the last solve started from [s]
    score: float = math.inf
    usable: bool = False
    better_count: int = 0  # consecutive evaluations beating the active one
    evaluations: int = 0
    backoff: int = 1  # solves between comparisons (doubles while it loses clearly)
    wait: int = 0  # solves until its next comparison

    def guess(self, t: float, problem: MpcProblem, default: FloatArray,
              index: np.ndarray | None = None) -> FloatArray:
        """Inputs (H, n_u) to linearise at, at time ``t``: the last plan shifted by the elapsed
        time onto the stage grid (each new stage takes the planned input of the old stage that
        contains its start; ``index``: that map, :func:`problem_shift`, when already known), or
        ``default`` when there is none."""
        if self.plan_u is None:
            return default
        return self.plan_u[problem_shift(problem, t - self.plan_t) if index is None else index]

    def forget(self) -> None:
        """Drop the plan and the warm start (the candidate starts cold next time)."""
        self.plan_u = self.plan_z = None
        self.backend.reset()
        self.backend.clearance.reset()


def problem_shift(problem: MpcProblem, elapsed: float) -> np.ndarray:
    """For each stage k of a plan made ``elapsed`` [s] ago, the index of the old stage that
    contains the new stage's start (clamped to the last one), (H,) ints."""
    starts = problem.stage_times[:-1] + elapsed
    idx = np.searchsorted(problem.stage_times, starts + 1e-9, side="right") - 1
    return np.minimum(np.maximum(idx, 0), problem.horizon - 1)


def planned_progress(problem: MpcProblem, u: FloatArray, v_ref: FloatArray) -> float:
    """Fraction of the reference's travel over the horizon that the plan ``u`` makes (1 = all),
    measured along the reference's overall direction; 1 when the reference stands still."""
    h = problem.steps[:, None]
    want = (v_ref * h).sum(axis=0)
    ww = float(want @ want)
    if ww < 1e-12:
        return 1.0
    return float((u[:, :2] * h).sum(axis=0) @ want) / ww


@dataclass
class RouteLog:
    """Which candidate was applied when: the ``mpc_route`` entry of a run's metrics."""

    initial: str = ""
    current: str = ""
    switches: list[dict[str, Any]] = field(default_factory=list)
    applied: dict[str, int] = field(default_factory=dict)

    def apply(self, label: str, t: float, why: str) -> None:
        """Record that ``label``'s plan is applied at ``t`` [s]."""
        if not self.initial:
            self.initial = label
        elif label != self.current:
            self.switches.append({"t": round(float(t), 6), "from": self.current, "to": label,
                                  "why": why})
        self.current = label
        self.applied[label] = self.applied.get(label, 0) + 1

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: initial and final route, the switches, solves applied per route."""
        total = sum(self.applied.values())
        return {"initial": self.initial, "final": self.current, "switches": self.switches,
                "n_switches": len(self.switches), "applied": dict(self.applied),
                "share": {k: v / total for k, v in self.applied.items()} if total else {}}


class Chooser:
    """The choice between candidates with hysteresis (module docstring)."""

    def __init__(self, switch_margin: float, switch_confirm: int) -> None:
        self.switch_margin = float(switch_margin)
        self.switch_confirm = int(switch_confirm)

    @staticmethod
    def rank(c: Candidate) -> tuple[int, float]:
        """Sort key: line before routes before free, then the score."""
        order = {"line": 0, "direct": 1, "detour": 1, "free": 2}.get(c.kind, 1)
        return (order, c.score)

    def choose(self, active: Candidate | None, evaluated: list[Candidate],
               candidates: list[Candidate]) -> tuple[Candidate | None, str]:
        """The candidate to apply now and why (``""`` when the active one is kept)."""
        usable = [c for c in candidates if c.usable and c.result is not None
                  and c in evaluated]
        if not usable:
            return None, "no usable plan"
        best = min(usable, key=self.rank)
        if active is None or active not in candidates:
            for c in candidates:
                c.better_count = 0
            return best, "start" if active is None else "route withdrawn"
        if not active.usable or active not in evaluated:
            for c in candidates:
                c.better_count = 0
            return best, f"{active.label} not usable"
        if best is active:
            return active, ""
        if self.rank(best)[0] < self.rank(active)[0]:
            return best, f"{best.kind} candidate usable"
        if best.score < active.score - self.switch_margin:
            best.better_count += 1
            if best.better_count >= self.switch_confirm:
                for c in candidates:
                    c.better_count = 0
                return best, (f"{best.label} faster by {active.score - best.score:.2f} s")
        else:
            best.better_count = 0
        return active, ""
