"""The thesis's avoidance strategies as :class:`~npd_mpc.simulate.Controller` objects, and the
registry that builds the controller of a scenario (:func:`build_controller`).

Kinds: ``potential`` (whole-formation potential field, :mod:`.potential`), ``offset`` (lateral
offset, :mod:`.offset`), ``reconfiguration`` (internal reconfiguration, :mod:`.reconfiguration`),
``auto`` (feasibility test, then one of those, :mod:`.auto`) and the MPC kinds ``mpc``,
``mpc-osqp``, ``mpc-ipopt`` (:mod:`npd_mpc.mpc`, imported lazily).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from ..errors import ScenarioError
from ..scenario import STRATEGY_KINDS
from ..simulate import Controller

if TYPE_CHECKING:  # pragma: no cover
    from ..geometry import World
    from ..scenario import Scenario
    from ..team import Team

__all__ = ["STRATEGY_KINDS", "build_controller"]

_MPC_SOLVER = {"mpc": None, "mpc-osqp": "osqp", "mpc-ipopt": "ipopt"}


def build_controller(scenario: Scenario, kind: str | None = None, *, team: Team | None = None,
                     world: World | None = None) -> Controller:
    """The controller of ``kind`` (default: the scenario's strategy kind) for ``scenario``.

    A ``kind`` different from the file's uses that kind's defaults (keeping the file's
    ``margin``). ``team`` / ``world`` may be passed to reuse already-built objects.
    """
    if kind is not None and kind not in STRATEGY_KINDS:
        raise ScenarioError(f"--strategy {kind}: unknown strategy kind; expected one of "
                            + ", ".join(STRATEGY_KINDS))
    sc = scenario if kind is None else scenario.with_strategy(kind)
    s = sc.strategy
    if s.kind in _MPC_SOLVER:
        mpc = importlib.import_module("npd_mpc.mpc")
        solver = _MPC_SOLVER[s.kind] or getattr(s, "solver", None)
        return mpc.build_mpc_controller(sc, solver)
    team = team or sc.build_team()
    world = world or sc.build_world(team)
    v = sc.command_velocity()
    if s.kind == "potential":
        from .potential import PotentialController

        return PotentialController(team, world, v, margin=s.margin, influence=s.influence,
                                   gain=s.gain, max_push=s.max_push)
    if s.kind == "offset":
        from .offset import OffsetController

        return OffsetController(team, world, v, sc.duration, margin=s.margin, k=s.k,
                                side=s.side, max_offset=s.max_offset, dt=sc.dt,
                                control_period=sc.control_period)
    if s.kind == "reconfiguration":
        from .reconfiguration import ReconfigurationController

        return ReconfigurationController(team, world, v, sc.duration, gamma=s.gamma, eps1=s.eps1,
                                         mu=s.mu, margin=s.margin, dt=sc.dt,
                                         control_period=sc.control_period)
    from .auto import AutoController

    return AutoController(team, world, v, sc.duration, s, dt=sc.dt,
                          control_period=sc.control_period)
