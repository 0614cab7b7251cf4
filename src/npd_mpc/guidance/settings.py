"""Settings of the guidance layer (nested as ``guidance`` in the MPC settings).

Every field has a default, so ``GuidanceSettings()`` is valid. Units are given per field.
"""

from __future__ import annotations

import math

from pydantic import BaseModel, ConfigDict, Field

__all__ = ["GuidanceSettings"]


class GuidanceSettings(BaseModel):
    """Footprint, dilation, route search and re-plan options of :class:`~.planner.Guidance`."""

    model_config = ConfigDict(extra="forbid")

    # --- footprint / C-obstacles ------------------------------------------------------------
    heading_spread: float = Field(
        default=0.6,
        ge=0.0,
        le=math.pi,
        description="Half-width of the first travel-heading range the formation's footprint "
        "covers, around the travel direction [rad]: a route whose headings (the platforms' "
        "current one, then every segment's) stay within it is valid as the platforms swing to "
        "follow it. A route that turns further is re-planned with C-obstacles for a range grown "
        "to cover its headings.",
    )
    inflation: float = Field(
        default=0.05,
        ge=0.0,
        le=2.0,
        description="Extra clearance added to the margin when dilating obstacles [m]: room for "
        "the local planner's tracking error.",
    )
    closing: float = Field(
        default=0.05,
        ge=0.0,
        le=1.0,
        description="Free gaps narrower than this between C-obstacles are closed (morphological "
        "closing) [m].",
    )
    arc_segments: int = Field(
        default=4,
        ge=1,
        le=32,
        description="Segments per quarter circle of the rounded C-obstacle boundaries (the "
        "polygons circumscribe the true arcs, so they are never smaller).",
    )
    heading_tolerance: float = Field(
        default=0.005,
        gt=0.0,
        le=0.1,
        description="Largest outward error of the sampled heading range (chord sagitta of the "
        "body arcs), added to the dilation so the footprint is never smaller [m].",
    )

    # --- routes ------------------------------------------------------------------------------
    max_routes: int = Field(
        default=3, ge=1, le=20, description="Largest number of detour/direct routes proposed."
    )
    max_blockers: int = Field(
        default=3,
        ge=1,
        le=10,
        description="Blocking C-obstacles (crossed by the straight segment to the target, "
        "nearest first) whose left / right classes are searched.",
    )
    max_speed: float = Field(
        default=2.0,
        gt=0.0,
        description="Object-centre speed the local planner can reach [m/s] (the MPC's u_max): "
        "routes longer than max_speed times the time left are dropped.",
    )
    line_candidate: bool = Field(
        default=True,
        description="Offer the 'line' candidate (runs the analytic feasibility test, tens to "
        "hundreds of ms on the first plan).",
    )
    line_tolerance: float = Field(
        default=0.3,
        gt=0.0,
        description="The 'line' candidate is offered only while the object centre is within "
        "this distance of the commanded line [m].",
    )
    waypoint_tolerance: float = Field(
        default=0.3,
        gt=0.0,
        description="A waypoint counts as reached within this distance of the object centre [m].",
    )

    # --- time / re-planning ------------------------------------------------------------------
    lookahead: float = Field(
        default=3.0,
        ge=0.0,
        description="Moving obstacles are dilated by the region they sweep over this window "
        "from the query time [s].",
    )
    posture_tolerance: float = Field(
        default=0.02,
        gt=0.0,
        description="The footprint is rebuilt when an arm joint or an end-effector offset "
        "changed by more than this since it was built [rad or m].",
    )
    feasibility_period: float = Field(
        default=1.0,
        gt=0.0,
        description="With moving obstacles, the analytic feasibility test of the 'line' "
        "candidate is re-run this often while the arm postures are unchanged [s] (it costs tens "
        "to hundreds of ms; with static obstacles it runs once and only Tc is refreshed).",
    )
