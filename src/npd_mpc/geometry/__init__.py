"""World geometry and clearances (issue #3): bodies and obstacles as vertical extrusions with real
heights, FCL broad phase, exact signed distances with witness points, normals and gradients w.r.t.
q and the reduced state z, and the time of first contact of a rigidly translating formation.

Submodules: :mod:`.shapes` (validated dataclasses), :mod:`.analytic` (exact 2-D-plus-height signed
distances), :mod:`.world` (:class:`World`, :class:`Clearances`).
"""

from __future__ import annotations

from .shapes import (
    BoxObstacle,
    CylinderObstacle,
    Obstacle,
    ObjectGeometry,
    PolygonObstacle,
    RobotGeometry,
    TeamGeometry,
)
from .world import KINDS, Clearances, World

__all__ = [
    "KINDS",
    "BoxObstacle",
    "Clearances",
    "CylinderObstacle",
    "ObjectGeometry",
    "Obstacle",
    "PolygonObstacle",
    "RobotGeometry",
    "TeamGeometry",
    "World",
]
