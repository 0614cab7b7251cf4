"""MPC over the reduced locked-mode dynamics with OSQP (SQP/RTI) and IPOPT backends.

``build_mpc_controller(scenario, solver)`` is the entry point used by the strategies layer.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from .settings import MpcSettings

if TYPE_CHECKING:  # pragma: no cover
    from ..simulate import Controller

__all__ = ["MpcSettings", "build_mpc_controller"]


def build_mpc_controller(scenario: Any, solver: str | None = None) -> Controller:
    """The closed-loop MPC controller for ``scenario`` (solver 'osqp' / 'ipopt' or from settings)."""
    from .controller import build_mpc_controller as _build

    return _build(scenario, solver)
