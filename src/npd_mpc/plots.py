"""Figures of a run: top-view snapshots (thesis Fig. 4.1), time series, and an animated GIF.

Every function draws on an optional matplotlib ``ax`` (``axes`` for the five time-series panels)
and makes its own figure without one: ``plot_*`` return the axes, ``snapshots`` / ``timeseries``
/ ``figure_panels`` / ``animate`` write a file and return its path.

Imported only when figures are requested (matplotlib is slow to import); uses the Agg backend.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib import patches  # noqa: E402
from matplotlib.axes import Axes  # noqa: E402

from .metrics import clearance_split  # noqa: E402
from .scenario import Scenario  # noqa: E402
from .simulate import SimulationResult  # noqa: E402
from .strategies.base import TravelFrame, arm_points, ee_points, wrap  # noqa: E402
from .team import DOF_PER_ROBOT  # noqa: E402

_ROBOT_COLORS = plt.get_cmap("tab10")


def _draw_obstacles(ax: Axes, world: Any, t: float, alpha: float = 1.0, outline: bool = False
                    ) -> None:
    from matplotlib.collections import PolyCollection

    from .geometry import MeshObstacle

    for o in world.obstacles:
        core, r = o.footprint(t)
        low = o.top <= 0.5 * min(rg.arm_height for rg in world.geometry.robots)
        face = "none" if outline else ("#d9a0a0" if low else "#a04040")
        kw: dict[str, Any] = {"facecolor": face, "edgecolor": "#702020", "alpha": alpha,
                              "hatch": "//" if low and not outline else None, "lw": 1.0,
                              "zorder": 6}
        if isinstance(o, MeshObstacle):  # the triangles seen from above, and their hull
            if not outline:
                ax.add_collection(PolyCollection(list(o.triangles_xy(t)), facecolors=face,
                                                 edgecolors="none", alpha=alpha, zorder=6))
            ax.add_patch(patches.Polygon(np.asarray(core), closed=True, fill=False,
                                         ec="#702020", lw=0.8, ls="--", alpha=alpha, zorder=6))
        elif len(core) == 1:
            ax.add_patch(patches.Circle(core[0], r, **kw))
        else:
            ax.add_patch(patches.Polygon(np.asarray(core), closed=True, **kw))


def team_extent(result: SimulationResult, scenario: Scenario, world: Any = None,
                reach: float = 1.0) -> tuple[float, float, float, float]:
    """(x0, x1, y0, y1) [m]: the box the team (platforms, arms, object) occupies over the run,
    padded by a platform radius and 0.5 m, grown by at most ``reach`` [m] to show the obstacles
    next to it: the view of the snapshots, whatever the world's size."""
    q = result.q
    ee = np.asarray(result.team.sym.ee_positions.map(len(q))(q.T))  # (2, K N)
    xs = np.concatenate([q[:, 0::DOF_PER_ROBOT].ravel(), ee[0]])
    ys = np.concatenate([q[:, 1::DOF_PER_ROBOT].ravel(), ee[1]])
    spec = scenario.team
    pad = max(spec.platform_radius, 0.5 * max(spec.platform_size), spec.object_radius) + 0.5
    box = [float(xs.min()) - pad, float(xs.max()) + pad, float(ys.min()) - pad,
           float(ys.max()) + pad]
    near = [box[0] - reach, box[1] + reach, box[2] - reach, box[3] + reach]
    out = list(box)
    for o in (world.obstacles if world is not None else ()):
        core, r = o.footprint(float(result.t[0]))
        ox = [p[0] for p in core]
        oy = [p[1] for p in core]
        lo_x, hi_x, lo_y, hi_y = min(ox) - r, max(ox) + r, min(oy) - r, max(oy) + r
        if hi_x < near[0] or lo_x > near[1] or hi_y < near[2] or lo_y > near[3]:
            continue
        out = [min(out[0], max(lo_x, near[0])), max(out[1], min(hi_x, near[1])),
               min(out[2], max(lo_y, near[2])), max(out[3], min(hi_y, near[3]))]
    return out[0], out[1], out[2], out[3]


def _draw_team(ax: Axes, result: SimulationResult, scenario: Scenario, k: int, alpha: float,
               label: bool = False) -> None:
    team = result.team
    q = result.q[k]
    ee = ee_points(team, q)
    elbows = np.asarray(team.num.elbows(q)).T
    spec = scenario.team
    for i in range(team.n_robots):
        j = DOF_PER_ROBOT * i
        x, y, phi = q[j], q[j + 1], q[j + 2]
        color = _ROBOT_COLORS(i % 10)
        over = spec.robots[i] if spec.robots is not None else None
        shape = (over.platform_shape if over and over.platform_shape else spec.platform_shape)
        if shape == "cylinder":
            r = over.platform_radius if over and over.platform_radius else spec.platform_radius
            ax.add_patch(patches.Circle((x, y), r, fill=False, ec=color, alpha=alpha, lw=1.2,
                                        zorder=3))
        else:
            size = over.platform_size if over and over.platform_size else spec.platform_size
            c, s = np.cos(phi), np.sin(phi)
            corners = np.array([[a, b] for a, b in ((0.5, -0.5), (0.5, 0.5), (-0.5, 0.5),
                                                     (-0.5, -0.5))]) * np.asarray(size)
            pts = corners @ np.array([[c, s], [-s, c]]) + [x, y]
            ax.add_patch(patches.Polygon(pts, closed=True, fill=False, ec=color, alpha=alpha,
                                         lw=1.2, zorder=3))
        ax.plot([x, x + 0.3 * np.cos(phi)], [y, y + 0.3 * np.sin(phi)], color=color,
                alpha=alpha, lw=1.0, zorder=3)
        ax.plot([x, elbows[i, 0], ee[i, 0]], [y, elbows[i, 1], ee[i, 1]], "-o", color=color,
                alpha=alpha, lw=1.5, ms=2.5, zorder=4, label=f"robot {i + 1}" if label else None)
    if spec.object_shape != "none":
        pc = ee.mean(axis=0)
        if spec.object_shape == "cylinder":
            ax.add_patch(patches.Circle(pc, spec.object_radius, fc="#8080c0", ec="#303070",
                                        alpha=0.35 * alpha, zorder=2))
        else:
            w, h = spec.object_size
            ax.add_patch(patches.Rectangle((pc[0] - w / 2, pc[1] - h / 2), w, h, fc="#8080c0",
                                           ec="#303070", alpha=0.35 * alpha, zorder=2))


def _snapshot_indices(result: SimulationResult, count: int) -> list[int]:
    return sorted(set(np.linspace(0, len(result.t) - 1, count).round().astype(int).tolist()))


def draw_snapshots(ax: Axes, result: SimulationResult, scenario: Scenario, world: Any,
                   count: int = 8) -> list[int]:
    """Draw ``count`` regular snapshots and the object's path on ``ax``, zoomed to the team's
    neighbourhood (:func:`team_extent`; obstacles beyond it are clipped); returns the indices."""
    idx = _snapshot_indices(result, count)
    moving = any(o.velocity != (0.0, 0.0) for o in world.obstacles)
    for n, k in enumerate(idx):
        a = 0.35 + 0.65 * n / max(1, len(idx) - 1)
        _draw_team(ax, result, scenario, k, a, label=(n == len(idx) - 1))
        if moving:
            _draw_obstacles(ax, world, float(result.t[k]), alpha=a, outline=True)
    _draw_obstacles(ax, world, float(result.t[0]))
    pc = result.object_path()
    ax.plot(pc[:, 0], pc[:, 1], "k--", lw=1.0, label="object path", zorder=5)
    for i in range(result.team.n_robots):
        ax.plot(result.q[:, DOF_PER_ROBOT * i], result.q[:, DOF_PER_ROBOT * i + 1], ":",
                color=_ROBOT_COLORS(i % 10), lw=0.8, zorder=2)
    x0, x1, y0, y1 = team_extent(result, scenario, world)
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    return idx


def _figure_of(ax: Axes | None, figsize: tuple[float, float]) -> tuple[Any, Axes, bool]:
    """(figure, axes, whether this call created the figure)."""
    if ax is not None:
        return ax.get_figure(), ax, False
    fig, new = plt.subplots(figsize=figsize)
    return fig, new, True


def _finish(fig: Any, path: str | Path | None, own: bool, dpi: int) -> Path | None:
    if path is None:
        return None
    path = Path(path)
    if own:
        fig.tight_layout()
    fig.savefig(path, dpi=dpi, bbox_inches="tight")
    if own:
        plt.close(fig)
    return path


def plot_snapshots(result: SimulationResult, scenario: Scenario, world: Any, count: int = 8,
                   ax: Axes | None = None) -> Axes:
    """Top view: platforms, arms, object and obstacles at ``count`` regular instants, and the
    object's path (thesis Fig. 4.1), with title and legend, on ``ax`` (default: a new figure)."""
    _, ax, _ = _figure_of(ax, (11, 4.5))
    idx = draw_snapshots(ax, result, scenario, world, count)
    times = ", ".join(f"{result.t[k]:.1f}" for k in idx)
    ax.set_title(f"{scenario.name} / {scenario.strategy.kind}: snapshots at t = {times} s",
                 fontsize=10)
    ax.legend(loc="upper left", fontsize=8, ncols=2)
    return ax


def snapshots(result: SimulationResult, scenario: Scenario, world: Any, path: str | Path,
              count: int = 8, ax: Axes | None = None) -> Path:
    """:func:`plot_snapshots` saved to ``path`` (PNG); returns the path."""
    own = ax is None
    ax = plot_snapshots(result, scenario, world, count, ax)
    saved = _finish(ax.get_figure(), path, own, 120)
    assert saved is not None
    return saved


def figure_panels(panels: list[tuple[str, SimulationResult, Scenario, Any]],
                  path: str | Path, count: int = 8, axes: Sequence[Axes] | None = None
                  ) -> Path:
    """Several runs' snapshots stacked, one panel each (e.g. thesis Fig. 4.1 (a), (b), (c)), on
    ``axes`` (one per panel; default: a new figure), saved to ``path``."""
    own = axes is None
    if axes is None:
        _, axs = plt.subplots(len(panels), 1, figsize=(11, 3.6 * len(panels)), squeeze=False)
        axes = list(axs[:, 0])
    axes = list(axes)
    for ax, (title, result, scenario, world) in zip(axes, panels):
        draw_snapshots(ax, result, scenario, world, count)
        ax.set_title(title, fontsize=10)
    axes[0].legend(loc="upper left", fontsize=8, ncols=2)
    saved = _finish(axes[0].get_figure(), path, own, 110)
    assert saved is not None
    return saved


def timeseries(result: SimulationResult, scenario: Scenario, path: str | Path,
               world: Any = None, axes: Sequence[Axes] | None = None) -> Path:
    """:func:`plot_timeseries` saved to ``path`` (PNG); returns the path."""
    own = axes is None
    axs = plot_timeseries(result, scenario, world, axes)
    if own:
        fig = axs[0].get_figure()
        assert fig is not None
        fig.suptitle(f"{scenario.name} / {scenario.strategy.kind}", fontsize=10)
    saved = _finish(axs[0].get_figure(), path, own, 110)
    assert saved is not None
    return saved


def plot_timeseries(result: SimulationResult, scenario: Scenario, world: Any = None,
                    axes: Sequence[Axes] | None = None) -> list[Axes]:
    """phi_i - theta, Y_i, the commanded object velocity (travel frame), the minimum clearance and
    the grasp error over time, on five ``axes`` (default: a new figure); returns the axes."""
    frame = TravelFrame.of(scenario.command_velocity())
    t = result.t
    n = result.team.n_robots
    Y = np.array([arm_points(result.team, q)[:, 1] for q in result.q])
    if axes is None:
        _, axs_ = plt.subplots(5, 1, figsize=(8, 10), sharex=True)
        axs = list(axs_)
    else:
        axs = list(axes)
        if len(axs) != 5:
            raise ValueError(f"plot_timeseries draws 5 panels; got {len(axs)} axes")
    for i in range(n):
        c = _ROBOT_COLORS(i % 10)
        axs[0].plot(t, wrap(result.q[:, DOF_PER_ROBOT * i + 2] - frame.theta), color=c,
                    label=f"robot {i + 1}")
        axs[1].plot(t, Y[:, i], color=c)
    axs[0].set_ylabel("phi_i - theta [rad]")
    axs[0].legend(fontsize=8, ncols=min(n, 5))
    axs[1].set_ylabel("Y_i [m]")
    axs[2].plot(t, result.u[:, :2] @ frame.d, label="along d")
    axs[2].plot(t, result.u[:, :2] @ frame.n, label="lateral")
    axs[2].set_ylabel("(u_x, u_y) [m/s]")
    axs[2].legend(fontsize=8)
    if world is not None and (world.obstacles or world.platform_pairs):
        obst, pairs = clearance_split(result, world)
        if world.obstacles:
            axs[3].plot(t, obst, color="k", label="bodies-obstacles")
        if world.platform_pairs:
            axs[3].plot(t, pairs, color="tab:gray", ls="-.", label="platform pairs")
        margin = getattr(scenario.strategy, "margin", None)
        if margin:
            axs[3].axhline(margin, color="r", ls="--", lw=0.8, label=f"margin {margin} m")
        axs[3].legend(fontsize=8)
        axs[3].axhline(0.0, color="r", lw=0.8)
        finite = np.concatenate([obst[np.isfinite(obst)], pairs[np.isfinite(pairs)]])
        if finite.size:  # zoom on the interesting range: contact to 1.5 m
            axs[3].set_ylim(min(-0.05, float(finite.min()) - 0.05),
                            min(1.5, float(finite.max()) + 0.1))
    elif result.clearance is not None:
        axs[3].plot(t, result.clearance, color="k")
        margin = getattr(scenario.strategy, "margin", None)
        if margin:
            axs[3].axhline(margin, color="r", ls="--", lw=0.8, label=f"margin {margin} m")
            axs[3].legend(fontsize=8)
        axs[3].axhline(0.0, color="r", lw=0.8)
    axs[3].set_ylabel("min clearance [m]")
    axs[4].semilogy(t, np.maximum(result.grasp_error, 1e-16), color="k")
    axs[4].set_ylabel("|h(q) - h(q0)| [m]")
    axs[4].set_xlabel("t [s]")
    for ax in axs:
        ax.grid(alpha=0.3)
    return axs


def animate(result: SimulationResult, scenario: Scenario, world: Any, path: str | Path,
            fps: int = 15, max_frames: int = 120, ax: Axes | None = None,
            progress: bool = False) -> Path:
    """An animated GIF of the run (matplotlib's PillowWriter) drawn on ``ax`` (default: a new
    figure), zoomed to the team's neighbourhood; artists are updated, not redrawn.
    ``progress``: a progress bar over the frames (tqdm, on stderr)."""
    from matplotlib.animation import FuncAnimation, PillowWriter

    team = result.team
    n = team.n_robots
    idx = _snapshot_indices(result, min(max_frames, len(result.t)))
    pc = result.object_path()
    fig, ax, own = _figure_of(ax, (9, 4))
    x0, x1, y0, y1 = team_extent(result, scenario, world)
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    obstacle_patches: list[Any] = []
    for o in world.obstacles:
        core, r = o.footprint(0.0)
        low = o.top <= 0.5 * min(rg.arm_height for rg in world.geometry.robots)
        kw = {"fc": "#d9a0a0" if low else "#a04040", "ec": "#702020", "zorder": 6}
        patch = (patches.Circle(core[0], r, **kw) if len(core) == 1
                 else patches.Polygon(np.asarray(core), closed=True, **kw))
        obstacle_patches.append(ax.add_patch(patch))
    spec = scenario.team
    radius = spec.platform_radius
    bases = [patches.Circle((0, 0), radius, fill=False, ec=_ROBOT_COLORS(i % 10), lw=1.2,
                            zorder=3) for i in range(n)]
    for b in bases:
        ax.add_patch(b)
    arms = [ax.plot([], [], "-o", color=_ROBOT_COLORS(i % 10), lw=1.5, ms=2.5, zorder=4)[0]
            for i in range(n)]
    heads = [ax.plot([], [], color=_ROBOT_COLORS(i % 10), lw=1.0, zorder=4)[0] for i in range(n)]
    obj = patches.Circle((0, 0), spec.object_radius, fc="#8080c0", ec="#303070", alpha=0.4,
                         zorder=2)
    ax.add_patch(obj)
    obj.set_visible(spec.object_shape != "none")
    trail = ax.plot([], [], "k--", lw=1.0)[0]
    title = ax.set_title("", fontsize=9)

    def draw(k: int) -> list:
        q = result.q[k]
        ee = ee_points(team, q)
        el = np.asarray(team.num.elbows(q)).T
        for i in range(n):
            x, y, phi = q[DOF_PER_ROBOT * i : DOF_PER_ROBOT * i + 3]
            bases[i].set_center((x, y))
            arms[i].set_data([x, el[i, 0], ee[i, 0]], [y, el[i, 1], ee[i, 1]])
            heads[i].set_data([x, x + 0.3 * np.cos(phi)], [y, y + 0.3 * np.sin(phi)])
        obj.set_center(tuple(ee.mean(axis=0)))
        trail.set_data(pc[: k + 1, 0], pc[: k + 1, 1])
        for o, patch in zip(world.obstacles, obstacle_patches):
            core, _ = o.footprint(float(result.t[k]))
            if len(core) == 1:
                patch.set_center(core[0])
            else:
                patch.set_xy(np.asarray(core))
        title.set_text(f"{scenario.name} / {scenario.strategy.kind}   t = {result.t[k]:.2f} s")
        return []

    anim = FuncAnimation(fig, draw, frames=idx, blit=False)
    path = Path(path)
    from tqdm.auto import tqdm

    with tqdm(total=len(idx), desc=path.name, unit="frame", disable=not progress,
              leave=False) as bar:
        anim.save(path, writer=PillowWriter(fps=fps), dpi=72,
                  progress_callback=lambda i, n: bar.update(1))
    if own:
        plt.close(fig)
    return path
