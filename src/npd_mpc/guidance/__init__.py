"""Guidance layer: route candidates for the object centre that the whole formation can follow.

Obstacles are dilated by the formation's footprint (with heights: a low obstacle only blocks the
platforms) into configuration-space obstacles of p_c (:mod:`.cspace`, shapely); a reduced
visibility graph between their corners (:mod:`.graph`) gives the shortest routes left and right of
each blocking C-obstacle; the analytic feasibility test adds the "stay on the line" candidate
(:mod:`.planner`). The local MPC tracks one of the :class:`Route` s.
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
