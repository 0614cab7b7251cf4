"""A picture of a guidance plan: C-obstacles, obstacles, routes, start and target."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
import shapely

from ..geometry import World

if TYPE_CHECKING:  # pragma: no cover
    from .planner import GuidancePlan

__all__ = ["draw_guidance"]


def _fill(ax: Any, geom: Any, **kw: Any) -> None:
    """Fill every polygon of ``geom`` (holes left open)."""
    from matplotlib.patches import PathPatch
    from matplotlib.path import Path

    for poly in shapely.get_parts(geom):
        if poly.geom_type != "Polygon" or poly.is_empty:
            continue
        rings = [np.asarray(poly.exterior.coords)] + [np.asarray(r.coords) for r in poly.interiors]
        verts = np.concatenate(rings)
        codes = np.concatenate([[Path.MOVETO] + [Path.LINETO] * (len(r) - 2) + [Path.CLOSEPOLY]
                                for r in rings])
        ax.add_patch(PathPatch(Path(verts, codes), **kw))
        kw.pop("label", None)


def draw_guidance(plan: GuidancePlan, world: World, ax: Any = None) -> Any:
    """Draw ``plan`` over ``world`` (obstacles at the plan's time) on a matplotlib axis (a new
    figure if None); returns the axis. matplotlib is imported here, not with the package."""
    import matplotlib.pyplot as plt

    if ax is None:
        _, ax = plt.subplots(figsize=(8, 6))
    label: str | None = "C-obstacles"
    for g in plan.c_obstacles:
        _fill(ax, g, facecolor="tab:orange", alpha=0.25, edgecolor="tab:orange", lw=0.8,
              label=label)
        label = None
    label = "obstacles"
    for o in world.obstacles:
        core, radius = o.footprint(plan.t)
        foot = shapely.MultiPoint(core).convex_hull
        foot = foot.buffer(radius, quad_segs=16) if radius > 0 else foot
        _fill(ax, foot, facecolor="0.35", alpha=0.9, edgecolor="k", lw=0.8, label=label)
        label = None
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for k, r in enumerate(plan.routes):
        style = "--" if r.kind == "line" else "-"
        ax.plot(r.points[:, 0], r.points[:, 1], style, color=colours[k % len(colours)], lw=2,
                label=f"{k + 1}. {r.label} ({r.cost:.1f} m)")
    ax.plot(*plan.start, "ko", ms=6, label="start (p_c)")
    if plan.target is not None:
        ax.plot(*plan.target, "k*", ms=12, label="target")
    if not plan.routes:
        ax.set_title(f"no route: {plan.reason}", fontsize=9)
    ax.set_aspect("equal", adjustable="datalim")
    ax.autoscale_view()
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(loc="best", fontsize=8)
    return ax
