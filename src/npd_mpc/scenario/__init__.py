"""Scenarios: the schema (:mod:`.schema`) and reading / writing TOML files (:mod:`.io`).

``from npd_mpc.scenario import load_scenario, Scenario`` is the usual entry point.
"""

from __future__ import annotations

from .io import dump_toml, list_builtin_scenarios, load_scenario, scenario_from_dict
from .schema import (
    STRATEGY_KINDS,
    AutoSettings,
    BoxSpec,
    CommandSpec,
    CylinderSpec,
    MeshSpec,
    ObstacleSpec,
    OffsetSettings,
    PolygonSpec,
    PotentialSettings,
    ReconfigurationSettings,
    RobotSpec,
    Scenario,
    StrategySpec,
    TeamSpec,
    rotate_scenario,
)

__all__ = [
    "STRATEGY_KINDS",
    "AutoSettings",
    "BoxSpec",
    "CommandSpec",
    "CylinderSpec",
    "MeshSpec",
    "ObstacleSpec",
    "OffsetSettings",
    "PolygonSpec",
    "PotentialSettings",
    "ReconfigurationSettings",
    "RobotSpec",
    "Scenario",
    "StrategySpec",
    "TeamSpec",
    "dump_toml",
    "list_builtin_scenarios",
    "load_scenario",
    "rotate_scenario",
    "scenario_from_dict",
]
