"""npd_mpc — cooperative grasping and obstacle avoidance for nonholonomic mobile manipulators.

The package implements the thesis "Cooperative Grasping Control of Multiple Nonholonomic Mobile
Manipulators with Obstacle Avoidance" (team kinematics, nonholonomic passive decomposition,
grasp-shape control, the avoidance strategies and the feasibility test) and an MPC planner over the
reduced locked-mode dynamics with FCL clearance constraints.

Layout: :mod:`.team` (kinematics), :mod:`.decomposition` (NPD), :mod:`.reduced` (prediction
model), :mod:`.simulate` (closed loop), :mod:`.geometry` (FCL clearances), :mod:`.scenario`
(TOML files), :mod:`.strategies` (thesis controllers), :mod:`.feasibility`, :mod:`.mpc`,
:mod:`.batch`, :mod:`.cli`.
"""

from __future__ import annotations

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

__version__ = "0.1.0"

__all__ = [
    "ConfigurationError",
    "ConstantInput",
    "Controller",
    "Decomposition",
    "FunctionController",
    "GeometryError",
    "InfeasibleError",
    "NpdMpcError",
    "ReducedModel",
    "ScenarioError",
    "SimulationResult",
    "SingularityError",
    "SolverError",
    "Team",
    "__version__",
    "decompose",
    "grasp_shape_control",
    "shape_mode_closed_form",
    "simulate",
]
