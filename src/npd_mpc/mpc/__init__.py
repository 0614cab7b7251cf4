"""Guided MPC over the reduced locked-mode dynamics with OSQP (SQP/RTI) and IPOPT backends.

Modules: :mod:`.settings` (the ``[strategy]`` table), :mod:`.problem` (horizon, cost, linearised
dynamics and constraints, the QP matrices — no solver), :mod:`.references` (what one candidate
tracks: a route with contouring weights, posture targets of the reconfiguration),
:mod:`.clearance` (linearised geometry clearances over the horizon), :mod:`.backend` (per-solve
result, outer loop), :mod:`.osqp_` and :mod:`.casadi_` (the two backends), :mod:`.qpsolvers_`
(the QP backend with any solver qpsolvers offers), :mod:`.structured` (the NLP backend's
stage-structured methods: sqpmethod-RTI with HPIPM, fatrop), :mod:`.candidates` (one local MPC
per route candidate and the choice between them), :mod:`.controller` (closed loop with
guidance, fallbacks and the safe stop), :mod:`.evasion` (the safe stop's evasive motion from a
moving obstacle), :mod:`.plan` (offline long-horizon planning). The route
candidates come from :mod:`npd_mpc.guidance`.

``build_mpc_controller(scenario, solver)`` is the entry point used by the strategies layer.
The heavier classes are imported lazily (``npd_mpc.mpc.MpcProblem`` etc. still work), so that
reading a scenario file only loads :mod:`.settings`.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from .settings import MpcSettings

if TYPE_CHECKING:  # pragma: no cover
    from .backend import SolveResult
    from .casadi_ import IpoptBackend
    from .clearance import ClearanceModel
    from .controller import MpcController, MpcPrediction
    from .osqp_ import OsqpBackend
    from .plan import PlanOutcome, plan_scenario
    from .problem import ClearanceRows, MpcProblem, QpData, Reference
    from .qpsolvers_ import QpsolversBackend
    from .structured import StructuredNlpBackend

__all__ = [
    "ClearanceModel",
    "ClearanceRows",
    "IpoptBackend",
    "MpcController",
    "MpcPrediction",
    "MpcProblem",
    "MpcSettings",
    "OsqpBackend",
    "PlanOutcome",
    "QpData",
    "QpsolversBackend",
    "Reference",
    "SolveResult",
    "StructuredNlpBackend",
    "build_mpc_controller",
    "plan_scenario",
]

_LAZY = {
    "ClearanceModel": "clearance",
    "ClearanceRows": "problem",
    "IpoptBackend": "casadi_",
    "MpcController": "controller",
    "MpcPrediction": "controller",
    "MpcProblem": "problem",
    "OsqpBackend": "osqp_",
    "PlanOutcome": "plan",
    "QpData": "problem",
    "QpsolversBackend": "qpsolvers_",
    "Reference": "problem",
    "SolveResult": "backend",
    "StructuredNlpBackend": "structured",
    "plan_scenario": "plan",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def build_mpc_controller(scenario: Any, solver: str | None = None) -> MpcController:
    """The closed-loop MPC controller for ``scenario`` (solver 'osqp' / 'ipopt', 'mpc-osqp' /
    'mpc-ipopt', or None: the scenario's ``[strategy]`` solver, else osqp)."""
    from .controller import build_mpc_controller as _build

    return _build(scenario, solver)
