"""Guidance layer: route candidates for the object centre that the whole formation can follow.

Obstacles are dilated by the formation's footprint (with heights: a low obstacle only blocks the
platforms) into configuration-space obstacles of p_c (:mod:`.footprint`, :mod:`.cspace`); a
reduced visibility graph between their corners (:mod:`.graph`, :mod:`.scene`) gives the shortest
routes left and right of each blocking C-obstacle (:mod:`.homotopy`); the analytic feasibility
test adds the "stay on the line" candidate (:mod:`.line`). :class:`Guidance` (:mod:`.planner`)
ties them together; the local MPC tracks one of the :class:`Route` s.

Geometry: shapely 2 (GEOS) — exact convex hulls, buffers, unions and vectorised STRtree
predicates in C, the well-kept reference implementation behind PostGIS and QGIS; graph search:
scipy.sparse.csgraph's Dijkstra. A grid distance field or fast marching would be simpler to
write but loses the thin passages a formation can just pass and costs more per re-plan.
"""

from __future__ import annotations

from .draw import draw_guidance
from .footprint import BodyFootprint, Footprint
from .planner import Guidance, GuidancePlan
from .route import Route, RouteKind
from .settings import GuidanceSettings

__all__ = [
    "BodyFootprint",
    "Footprint",
    "Guidance",
    "GuidancePlan",
    "GuidanceSettings",
    "Route",
    "RouteKind",
    "draw_guidance",
]
