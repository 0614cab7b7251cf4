"""World geometry and clearances: bodies and obstacles as vertical extrusions with real
heights, a vectorised bounding-volume broad phase (FCL AABB trees for very large fields), exact
signed distances with witness points, normals and gradients w.r.t. q and the reduced state z,
swept clearances of a translating formation, and its time of first contact.

Submodules: :mod:`.shapes` (validated dataclasses), :mod:`.analytic` (exact 2-D-plus-height signed
distances of the primitive shapes, used instead of FCL's narrow phase), :mod:`.mesh` (triangle-mesh
obstacles, measured by python-fcl), :mod:`.bounds` (the numpy broad phase, per-pair
bounds and time-to-contact search), :mod:`.broadphase` (FCL AABB trees), :mod:`.clearances` (the
result type), :mod:`.world` (:class:`World`), :mod:`.arrays` (a world as arrays for the compiled
kernels) and :mod:`.compiled` (the exact narrow phase and the MPC's clearance rows in numba).
"""

from __future__ import annotations

from .clearances import KINDS, Clearances
from .mesh import MeshObstacle
from .shapes import (
    BoxObstacle,
    CylinderObstacle,
    ObjectGeometry,
    Obstacle,
    PolygonObstacle,
    RobotGeometry,
    TeamGeometry,
)
from .world import World

__all__ = [
    "KINDS",
    "BoxObstacle",
    "Clearances",
    "CylinderObstacle",
    "MeshObstacle",
    "ObjectGeometry",
    "Obstacle",
    "PolygonObstacle",
    "RobotGeometry",
    "TeamGeometry",
    "World",
]
