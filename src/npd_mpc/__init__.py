"""npd_mpc — cooperative grasping and obstacle avoidance for nonholonomic mobile manipulators.

The package implements the thesis "Cooperative Grasping Control of Multiple Nonholonomic Mobile
Manipulators with Obstacle Avoidance" (Hyunsoo Yang, Seoul National University: team kinematics,
nonholonomic passive decomposition, grasp-shape control, the avoidance strategies and the
feasibility test) and an MPC planner over the reduced locked-mode dynamics with clearance
constraints. Units everywhere: m, rad, s.

Scenarios (the usual entry point)::

    import npd_mpc as npd

    sc = npd.load_scenario("thesis-reconfiguration")     # a TOML file or a built-in name
    out = npd.run_scenario(sc, "auto")                   # -> RunOutcome (metrics, result)
    out.metrics["success"], out.result.min_clearance
    out.result.to_dataframe()                            # the time series (pandas)
    df = npd.compare(["thesis-offset", "wall"], ["offset", "mpc-osqp"])   # one row per run
    report = npd.feasibility_test(sc)                    # the thesis's analytic test
    plan = npd.plan_scenario(sc, "osqp")                 # offline MPC plan, replayed and checked
    ctrl = npd.build_controller(sc, "mpc-osqp")          # a Controller for npd.simulate

- :func:`load_scenario` (:mod:`.scenario`): read and validate a scenario file or built-in;
  :class:`Scenario` the validated model.
- :func:`run_scenario` (:mod:`.run`): simulate a scenario with the full 5N-dimensional plant,
  compute metrics, optionally write files; returns a :class:`RunOutcome`.
- :func:`compare` (:mod:`.tables`): every strategy on every scenario, one DataFrame row per run
  (the metrics columns).
- :func:`build_controller` (:mod:`.strategies`): the controller of a strategy kind.
- :func:`plan_scenario` (:mod:`.mpc`): an offline MPC plan of the whole manoeuvre.
- :func:`feasibility_test` (:mod:`.feasibility`): the thesis's analytic feasibility test.
- :func:`simulate` (:mod:`.simulate`) with any :class:`Controller`; :class:`SimulationResult`
  (``to_dataframe()``, ``to_csv()``).
- The model: :class:`Team` (kinematics), :func:`decompose` (NPD), :class:`ReducedModel`.
- Geometry: :class:`World` with :class:`CylinderObstacle`, :class:`BoxObstacle`,
  :class:`PolygonObstacle` (exact analytic distances) and :class:`MeshObstacle` (python-fcl).
- Figures: :mod:`.plots` (every function takes an optional matplotlib ``ax``), batch reports:
  :mod:`.report`.

``compare``, ``to_dataframe()`` and the batch report need pandas (``pip install
'npd_mpc[batch]'``); mesh files need trimesh (``'npd_mpc[mesh]'``). Names other than the model
classes are imported on first use, so ``import npd_mpc`` stays cheap.

Layout: :mod:`.team` (kinematics), :mod:`.decomposition` (NPD), :mod:`.reduced` (prediction
model), :mod:`.simulate` (closed loop), :mod:`.geometry` (bodies, obstacles, clearances),
:mod:`.scenario` (TOML files), :mod:`.strategies` (thesis controllers), :mod:`.feasibility`,
:mod:`.mpc`, :mod:`.run`, :mod:`.metrics`, :mod:`.tables`, :mod:`.plots`, :mod:`.batch`,
:mod:`.report`, :mod:`.cli`, :mod:`.errors` (one exception tree), :mod:`.extras` (optional
dependencies).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from .decomposition import Decomposition, decompose, grasp_shape_control, shape_mode_closed_form
from .errors import (
    ConfigurationError,
    GeometryError,
    InfeasibleError,
    NpdMpcError,
    ScenarioError,
    SingularityError,
    SolverError,
)
from .reduced import ReducedModel
from .simulate import ConstantInput, Controller, FunctionController, SimulationResult, simulate
from .team import Team

if TYPE_CHECKING:  # pragma: no cover
    from .feasibility import FeasibilityReport, feasibility_test
    from .geometry import (
        BoxObstacle,
        CylinderObstacle,
        MeshObstacle,
        PolygonObstacle,
        TeamGeometry,
        World,
    )
    from .mpc import MpcSettings, plan_scenario
    from .run import RunOutcome, run_scenario
    from .scenario import Scenario, load_scenario
    from .strategies import build_controller
    from .tables import compare

__version__ = "0.1.0"

#: Lazily imported names -> the module that defines them.
_LAZY = {
    "load_scenario": "scenario", "Scenario": "scenario",
    "run_scenario": "run", "RunOutcome": "run",
    "compare": "tables",
    "build_controller": "strategies",
    "plan_scenario": "mpc", "MpcSettings": "mpc",
    "feasibility_test": "feasibility", "FeasibilityReport": "feasibility",
    "World": "geometry", "TeamGeometry": "geometry", "CylinderObstacle": "geometry",
    "BoxObstacle": "geometry", "PolygonObstacle": "geometry", "MeshObstacle": "geometry",
}

__all__ = [
    "BoxObstacle",
    "ConfigurationError",
    "ConstantInput",
    "Controller",
    "CylinderObstacle",
    "Decomposition",
    "FeasibilityReport",
    "FunctionController",
    "GeometryError",
    "InfeasibleError",
    "MeshObstacle",
    "MpcSettings",
    "NpdMpcError",
    "PolygonObstacle",
    "ReducedModel",
    "RunOutcome",
    "Scenario",
    "ScenarioError",
    "SimulationResult",
    "SingularityError",
    "SolverError",
    "Team",
    "TeamGeometry",
    "World",
    "__version__",
    "build_controller",
    "compare",
    "decompose",
    "feasibility_test",
    "grasp_shape_control",
    "load_scenario",
    "plan_scenario",
    "run_scenario",
    "shape_mode_closed_form",
    "simulate",
]


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
