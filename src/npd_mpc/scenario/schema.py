"""The scenario schema: teams, commands, obstacles, strategy tables and :class:`Scenario`
(pydantic models; units m, rad, s). Reading and writing files lives in :mod:`.io`.

A scenario has top-level ``name``, ``duration`` [s], ``dt`` [s] and ``control_period`` [s], and the
tables ``[team]`` (:class:`TeamSpec`), ``[command]`` (:class:`CommandSpec`), ``[[obstacles]]``
(:data:`ObstacleSpec`, any number) and ``[strategy]`` (:data:`StrategySpec`, discriminated on
``kind``). Unknown fields are errors (typos are caught).
"""

from __future__ import annotations

import math
import os
import unicodedata
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal

import numpy as np
from pydantic import (
    AfterValidator,
    Field,
    TypeAdapter,
    ValidationInfo,
    field_validator,
    model_validator,
)

from ..mpc.settings import MpcSettings
from ..team import FloatArray, Team
from ..validated import ValidatedModel

if TYPE_CHECKING:  # pragma: no cover
    from ..geometry import TeamGeometry, World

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
    "rotate_scenario",
]


# ---------------------------------------------------------------------------------- field types
#: Largest magnitude of any number of a scenario's own tables (lengths and positions [m],
#: velocities [m/s], angles [rad], times [s], gains): beyond it squares and products lose meaning
#: long before they overflow.
MAX_MAGNITUDE = 1e6
#: Default bound on the plant steps of one run (``duration / dt``); the environment variable
#: ``NPD_MPC_MAX_STEPS`` changes it.
MAX_PLANT_STEPS = 2_000_000
#: Default bound [MB] on the memory a run's recorded trajectory takes (every plant step holds
#: about 6N + 3 numbers); the environment variable ``NPD_MPC_MAX_MEMORY_MB`` changes it.
MAX_TRAJECTORY_MB = 2048


def _finite(v: float) -> float:
    if not math.isfinite(v):
        raise ValueError(f"expected a finite number, got {v}")
    if abs(v) > MAX_MAGNITUDE:
        raise ValueError(f"expected a number of magnitude at most {MAX_MAGNITUDE:g}, got {v:g}")
    return v


def _row(n: int, what: str) -> Any:
    def check(v: list[float]) -> list[float]:
        if len(v) != n:
            raise ValueError(f"expected {n} numbers {what}, got {len(v)}")
        return v

    return AfterValidator(check)


Finite = Annotated[float, AfterValidator(_finite)]
Positive = Annotated[float, Field(gt=0.0, le=MAX_MAGNITUDE, allow_inf_nan=False)]
NonNegative = Annotated[float, Field(ge=0.0, le=MAX_MAGNITUDE, allow_inf_nan=False)]
Vec2 = Annotated[list[Finite], _row(2, "(x, y)")]
Size2 = Annotated[list[Positive], _row(2, "(length, width) > 0")]
Q0Row = Annotated[list[Finite], _row(5, "[x, y, phi, alpha, beta] (m, m, rad, rad, rad)")]
LinkPair = Annotated[list[Positive], _row(2, "(l1, l2) > 0 m")]


def _pair(v: list[float]) -> tuple[float, float]:
    return (float(v[0]), float(v[1]))


def _limit(env: str, default: float) -> float:
    raw = os.environ.get(env)
    if raw is None:
        return default
    try:
        value = float(raw)
    except ValueError:
        value = float("nan")
    if not value > 0:
        raise ValueError(f"the environment variable {env}={raw!r} must be a number > 0")
    return value


def _step_limits(duration: float, dt: float, n_robots: int) -> None:
    """Refuse a run whose plant steps or recorded trajectory would exceed the limits."""
    steps = duration / dt
    max_steps = _limit("NPD_MPC_MAX_STEPS", MAX_PLANT_STEPS)
    if steps > max_steps:
        raise ValueError(
            f"@dt: duration / dt = {steps:.3g} plant steps, more than the limit of {max_steps:.0f} "
            "(NPD_MPC_MAX_STEPS); raise dt, shorten duration, or set the environment variable "
            "NPD_MPC_MAX_STEPS to a larger number")
    mb = steps * (6 * n_robots + 3) * 8 / 1e6
    max_mb = _limit("NPD_MPC_MAX_MEMORY_MB", MAX_TRAJECTORY_MB)
    if mb > max_mb:
        raise ValueError(
            f"@dt: the trajectory of {steps:.3g} plant steps of {n_robots} robots would take "
            f"about {mb:.0f} MB, more than the limit of {max_mb:.0f} MB (NPD_MPC_MAX_MEMORY_MB); "
            "raise dt, shorten duration, or set the environment variable NPD_MPC_MAX_MEMORY_MB")


class _Spec(ValidatedModel):
    pass


def _d(text: str, default: Any = ...) -> Any:
    """A field with a description (shown as a comment by ``npd-mpc scenarios --show``)."""
    return Field(default, description=text)


# ---------------------------------------------------------------------------------- team
class RobotSpec(_Spec):
    """Per-robot geometry override (entries of ``team.robots``); unset fields take the team's."""

    platform_shape: Literal["cylinder", "box"] | None = _d(
        "Platform shape of this robot: 'cylinder' or 'box'.", None)
    platform_radius: Positive | None = _d("Platform radius [m] (cylinder platforms).", None)
    platform_size: Size2 | None = _d(
        "Platform (length along the heading, width) [m] (box platforms).", None)
    platform_height: Positive | None = _d("Platform height [m].", None)
    arm_height: Positive | None = _d("Height of the arm links' axis [m].", None)
    link_radius: Positive | None = _d("Radius of the arm links [m].", None)


class TeamSpec(_Spec):
    """The robots, their initial configuration and their collision geometry.

    ``link_lengths`` has one ``[l1, l2]`` pair per robot (N >= 2), ``q0`` one row
    ``[x, y, phi, alpha, beta]`` per robot. Geometry fields apply to every robot unless
    ``robots`` (a list of N :class:`RobotSpec`) overrides them per robot.
    """

    link_lengths: Annotated[list[LinkPair], Field(min_length=2)] = _d(
        "One [l1, l2] pair of arm link lengths [m] per robot (N >= 2 robots).")
    q0: list[Q0Row] = _d(
        "Initial configuration, one [x, y, phi, alpha, beta] row per robot [m, m, rad, rad, rad].")
    platform_shape: Literal["cylinder", "box"] = _d(
        "Platform shape: 'cylinder' or 'box'.", "cylinder")
    platform_radius: Positive = _d("Platform radius [m] (cylinder platforms).", 0.35)
    platform_size: Size2 = _d(
        "Platform (length along the heading, width) [m] (box platforms only).", [0.7, 0.5])
    platform_height: Positive = _d("Platform height [m].", 0.3)
    arm_height: Positive = _d("Height of the arm links' axis [m].", 0.6)
    link_radius: Positive = _d("Radius of the arm links [m].", 0.05)
    object_shape: Literal["cylinder", "box", "none"] = _d(
        "Shape of the carried object: 'cylinder', 'box' or 'none'.", "cylinder")
    object_radius: Positive = _d("Object radius [m] (cylinder objects).", 0.45)
    object_size: Size2 = _d("Object (length, width) [m] (box objects only).", [0.9, 0.9])
    object_bottom: NonNegative = _d("Height of the object's underside [m].", 0.5)
    object_top: Positive = _d("Height of the object's top [m] (above object_bottom).", 0.8)
    grasp_gain: NonNegative = _d("Grasp-shape control gain k [1/s] (0: off).", 0.0)
    robots: list[RobotSpec] | None = _d(
        "Per-robot geometry overrides ([[team.robots]] tables, one per robot).", None)

    @model_validator(mode="after")
    def _consistent(self) -> TeamSpec:
        n = len(self.link_lengths)
        if len(self.q0) != n:
            raise ValueError(
                f"@q0: {len(self.q0)} rows but link_lengths has {n} pairs; give one "
                "[x, y, phi, alpha, beta] row per robot"
            )
        if self.robots is not None and len(self.robots) != n:
            raise ValueError(f"@robots: {len(self.robots)} entries; expected one per robot ({n})")
        if self.object_top <= self.object_bottom:
            raise ValueError(
                f"@object_top: {self.object_top:g} m must be above object_bottom "
                f"({self.object_bottom:g} m)"
            )
        return self


# ---------------------------------------------------------------------------------- command
class CommandSpec(_Spec):
    """The commanded object motion: constant ``velocity`` [m/s] (non-zero), and optionally a
    ``goal`` [m] or ``waypoints`` [m] (used by the MPC; the analytic strategies ignore them).

    ``arrival_tolerance`` [m]: how close a run must come to arriving to succeed
    (:func:`npd_mpc.metrics.judge_run`): the final distance to the goal (or the last waypoint),
    or the shortfall of the object's along-track progress against the commanded travel
    (speed x duration). Default: 0.1 m for a goal, 20 % of the commanded travel otherwise."""

    velocity: Vec2 = _d("Commanded object velocity (u_x, u_y) [m/s], non-zero.")
    goal: Vec2 | None = _d("Goal of the object centre (x, y) [m] (MPC only).", None)
    waypoints: list[Vec2] | None = _d("Waypoints of the object centre [m] (MPC only).", None)
    arrival_tolerance: Positive | None = _d(
        "How far short of the commanded travel (velocity command) or from the goal a run may "
        "end and still count as arrived [m] (default: 20 % of the travel; 0.1 m for a goal).",
        None)

    @model_validator(mode="after")
    def _nonzero(self) -> CommandSpec:
        if math.hypot(*self.velocity) < 1e-9:
            raise ValueError("@velocity: must be non-zero [m/s]: it sets the direction of travel")
        return self


# ---------------------------------------------------------------------------------- obstacles
class _ObstacleBase(_Spec):
    height: Positive = _d("Vertical extent [m], from bottom (low obstacles only hit platforms).")
    velocity: Vec2 = _d("Constant drift velocity (vx, vy) [m/s].", [0.0, 0.0])
    bottom: NonNegative = _d("Height of the obstacle's underside [m].", 0.0)


class CylinderSpec(_ObstacleBase):
    """A vertical cylinder: ``center`` [m], ``radius`` [m]."""

    shape: Literal["cylinder"] = _d("Obstacle shape: 'cylinder', 'box' or 'polygon'.")
    center: Vec2 = _d("Centre (x, y) at t = 0 [m].")
    radius: Positive = _d("Radius [m].")


class BoxSpec(_ObstacleBase):
    """A box: ``center`` [m], ``size`` = (length, width) [m], ``yaw`` [rad]."""

    shape: Literal["box"] = _d("Obstacle shape: 'cylinder', 'box' or 'polygon'.")
    center: Vec2 = _d("Centre (x, y) at t = 0 [m].")
    size: Size2 = _d("(length, width) [m].")
    yaw: Finite = _d("Rotation of the length axis from the x axis [rad].", 0.0)


class PolygonSpec(_ObstacleBase):
    """An extruded convex polygon with counter-clockwise or clockwise ``vertices`` [m]."""

    shape: Literal["polygon"] = _d("Obstacle shape: 'cylinder', 'box' or 'polygon'.")
    vertices: Annotated[list[Vec2], Field(min_length=3)] = _d(
        "Vertices (x, y) of a convex polygon at t = 0 [m], in either order.")


class MeshSpec(_Spec):
    """A triangle mesh read from ``file`` (STL, OBJ, ...; a path relative to the scenario file's
    folder; needs the ``mesh`` extra), scaled by ``scale``, turned by ``yaw`` [rad] about its xy
    bounding-box centre, which goes to ``center`` [m]; its lowest point at ``bottom`` [m] and its
    z-extent scaled to ``height`` [m] if given (default: the mesh's own)."""

    shape: Literal["mesh"]
    file: Annotated[str, Field(min_length=1)]
    center: Vec2
    yaw: Finite = 0.0
    scale: Positive = 1.0
    height: Positive | None = None  # [m] default: the mesh's own z-extent (times scale)
    velocity: Vec2 = [0.0, 0.0]  # [m/s] constant drift
    bottom: NonNegative = 0.0  # [m]

    @field_validator("file")
    @classmethod
    def _relative_to_scenario(cls, v: str, info: ValidationInfo) -> str:
        base = (info.context or {}).get("base_dir")
        p = Path(v).expanduser()
        return str(Path(base) / p) if base is not None and not p.is_absolute() else str(p)


ObstacleSpec = Annotated[CylinderSpec | BoxSpec | PolygonSpec | MeshSpec,
                         Field(discriminator="shape")]


# ---------------------------------------------------------------------------------- strategies
class PotentialSettings(_Spec):
    """Whole-formation potential field (thesis 4.1): u_v = u - (dpsi/dp_c)^T.

    psi = sum over (body, obstacle) pairs that can touch (overlapping heights) of
    ``gain * (influence - d)^2 / (d - margin)`` for clearance d < influence, 0 beyond.
    """

    kind: Literal["potential"] = _d("Strategy kind.", "potential")
    margin: NonNegative = _d("Clearance psi keeps [m] (psi -> inf as d -> margin).", 0.05)
    influence: Positive = _d("Clearance beyond which an obstacle has no effect [m].", 1.0)
    gain: Positive = _d("Scale of psi [m/s].", 1.0)
    max_push: Positive = _d(
        "|dpsi/dp_c| is capped at max_push * |u| [-] (>= 1 keeps the bound).", 3.0)


class OffsetSettings(_Spec):
    """Whole-formation lateral offset: u = (v, -k (y_c - y_c^d)) in the travel frame."""

    kind: Literal["offset"] = _d("Strategy kind.", "offset")
    margin: NonNegative = _d("Clearance the offset path keeps from every obstacle [m].", 0.05)
    k: Positive = _d("Lateral gain [1/s].", 1.0)
    side: Literal["auto", "left", "right"] = _d(
        "Side to pass on: 'left', 'right' or 'auto' (the smaller offset).", "auto")
    max_offset: Positive = _d("Largest lateral offset searched [m].", 10.0)


class ReconfigurationSettings(_Spec):
    """Internal reconfiguration (thesis 4.1.2, DESIGN.md §4.3)."""

    kind: Literal["reconfiguration"] = _d("Strategy kind.", "reconfiguration")
    gamma: Positive = _d("Gain of u^r_i = gamma (Y_i - Y_i^d) [1/(m s)].", 2.0)
    eps1: Positive = _d("u^r_i is switched off when |Y_i - Y_i^d| <= eps1 [m].", 1e-3)
    eps2: Positive = _d("phi_i counts as settled when |phi_i - theta| <= eps2 [rad].", 1e-2)
    mu: Positive = _d("Every target keeps X_i^d >= mu [m].", 0.3)
    margin: NonNegative = _d("Clearance the reconfigured formation keeps [m].", 0.05)


class AutoSettings(ReconfigurationSettings):
    """Feasibility test first: reconfigure if feasible, else go round as a whole."""

    kind: Literal["auto"] = _d("Strategy kind.", "auto")  # type: ignore[assignment]
    fallback: Literal["offset", "potential"] = _d(
        "Whole-formation strategy used when reconfiguration is infeasible.", "offset")
    k: Positive = _d("Offset lateral gain [1/s] (fallback offset).", 1.0)
    influence: Positive = _d("Potential influence [m] (fallback potential).", 1.0)
    gain: Positive = _d("Potential gain [m/s] (fallback potential).", 1.0)


StrategySpec = Annotated[
    PotentialSettings | OffsetSettings | ReconfigurationSettings | AutoSettings | MpcSettings,
    Field(discriminator="kind"),
]

_STRATEGY_ADAPTER: TypeAdapter[Any] = TypeAdapter(StrategySpec)

#: Every strategy kind a scenario may name.
STRATEGY_KINDS: tuple[str, ...] = (
    "potential", "offset", "reconfiguration", "auto", "mpc", "mpc-osqp", "mpc-ipopt",
)


# ---------------------------------------------------------------------------------- scenario
class Scenario(_Spec):
    """A complete scenario (see the module docstring)."""

    name: Annotated[str, Field(min_length=1)] = _d(
        "Scenario name (default output folders are named after it).")
    duration: Positive = _d("Simulated time [s].")
    dt: Positive = _d("Plant RK4 integration step [s].", 0.01)
    control_period: Positive = _d("Period of the controller [s] (a multiple of dt).", 0.05)
    team: TeamSpec = _d("The robots, their initial configuration and geometry.")
    command: CommandSpec = _d("The commanded object motion.")
    obstacles: list[ObstacleSpec] = _d("Obstacles ([[obstacles]] tables, any number).", [])
    strategy: StrategySpec = Field(default_factory=ReconfigurationSettings,
                                   description="The avoidance strategy and its parameters.")

    @field_validator("name")
    @classmethod
    def _printable(cls, v: str) -> str:
        bad = [c for c in v if unicodedata.category(c) in ("Cc", "Cf", "Zl", "Zp")]
        if bad:
            raise ValueError(f"must not contain control characters (found {bad[0]!r})")
        return v

    @model_validator(mode="after")
    def _periods(self) -> Scenario:
        if self.control_period < self.dt:
            raise ValueError(
                f"@control_period: {self.control_period:g} s must be >= dt ({self.dt:g} s)"
            )
        from ..errors import ConfigurationError
        from ..simulate import steps_per_control_period

        try:
            steps_per_control_period(self.dt, self.control_period)
        except ConfigurationError as e:
            raise ValueError(f"@control_period: {e}") from None
        _step_limits(self.duration, self.dt, len(self.team.link_lengths))
        return self

    # ---------------------------------------------------------------- helpers
    @property
    def n_robots(self) -> int:
        """Number of robots N."""
        return len(self.team.link_lengths)

    def build_team(self) -> Team:
        """The :class:`~npd_mpc.team.Team` of ``team.link_lengths``."""
        return Team(link_lengths=self.team.link_lengths)

    def q0_array(self) -> FloatArray:
        """The initial configuration, stacked (5N,)."""
        return np.asarray(self.team.q0, dtype=float).reshape(-1)

    def command_velocity(self) -> FloatArray:
        """Commanded object velocity (u_x, u_y) [m/s], shape (2,)."""
        return np.asarray(self.command.velocity, dtype=float)

    def team_geometry(self) -> TeamGeometry:
        """The collision geometry of the team and the grasped object."""
        from ..geometry import ObjectGeometry, RobotGeometry, TeamGeometry

        t = self.team
        base: dict[str, Any] = {
            "platform_shape": t.platform_shape,
            "platform_radius": t.platform_radius,
            "platform_size": tuple(t.platform_size),
            "platform_height": t.platform_height,
            "arm_height": t.arm_height,
            "link_radius": t.link_radius,
        }
        robots = []
        for i in range(self.n_robots):
            kw = dict(base)
            if t.robots is not None:
                for key, val in t.robots[i].model_dump(exclude_none=True).items():
                    kw[key] = tuple(val) if isinstance(val, list) else val
            robots.append(RobotGeometry(**kw))
        obj = None
        if t.object_shape != "none":
            obj = ObjectGeometry(
                shape=t.object_shape, radius=t.object_radius, size=_pair(t.object_size),
                bottom=t.object_bottom, top=t.object_top,
            )
        return TeamGeometry(robots=tuple(robots), object=obj)

    def build_obstacles(self, only: int | None = None) -> list:
        """The geometry layer's obstacle objects, in file order (just number ``only`` if given)."""
        from ..geometry import BoxObstacle, CylinderObstacle, MeshObstacle, PolygonObstacle

        out: list = []
        for o in self.obstacles if only is None else [self.obstacles[only]]:
            if isinstance(o, MeshSpec):
                out.append(MeshObstacle.from_file(o.file, center=_pair(o.center), yaw=o.yaw,
                                                  scale=o.scale, height=o.height, bottom=o.bottom,
                                                  velocity=_pair(o.velocity)))
                continue
            common: dict[str, Any] = {"height": o.height, "velocity": _pair(o.velocity),
                                      "bottom": o.bottom}
            if isinstance(o, CylinderSpec):
                out.append(CylinderObstacle(center=_pair(o.center), radius=o.radius, **common))
            elif isinstance(o, BoxSpec):
                out.append(BoxObstacle(center=_pair(o.center), size=_pair(o.size), yaw=o.yaw,
                                       **common))
            else:
                out.append(PolygonObstacle(vertices=tuple(_pair(v) for v in o.vertices), **common))
        return out

    def build_world(self, team: Team | None = None) -> World:
        """The :class:`~npd_mpc.geometry.World` (team geometry + obstacles, platform pairs on)."""
        from ..geometry import World

        return World(team or self.build_team(), self.team_geometry(), self.build_obstacles())

    def with_strategy(self, kind: str) -> Scenario:
        """A copy whose strategy is ``kind``: that kind's defaults, except for the parameters both
        kinds share (e.g. ``margin``; ``gamma``, ``eps1``, ... between reconfiguration and auto),
        which keep the file's values."""
        from .io import _strategy_from_dict

        if kind == self.strategy.kind:
            return self
        if kind not in STRATEGY_KINDS:
            return self.model_copy(update={"strategy": _strategy_from_dict({"kind": kind},
                                                                           f"--strategy {kind}")})
        new_fields = set(_STRATEGY_MODELS[kind].model_fields)
        old = self.strategy.model_dump(exclude_unset=False)
        data: dict[str, Any] = {k: v for k, v in old.items() if k in new_fields and k != "kind"}
        data["kind"] = kind
        return self.model_copy(update={"strategy": _strategy_from_dict(data, f"--strategy {kind}")})

    def with_settings(self, settings: Mapping[str, Any], source: str = "--set") -> Scenario:
        """A copy whose strategy has ``settings`` set (name -> value; a dotted name such as
        ``guidance.replan_margin`` reaches a nested table), validated as the file's
        ``[strategy]`` table is: :class:`~npd_mpc.errors.ScenarioError` names an unknown setting
        or a bad value."""
        from .io import apply_settings

        if not settings:
            return self
        return self.model_copy(update={"strategy": apply_settings(self.strategy, settings, source)})

    def to_toml(self, comments: bool = False) -> str:
        """The scenario as TOML text that :func:`load_scenario` reads back to an equal scenario;
        with ``comments``, every field is preceded by a comment with its description."""
        from .io import dump_toml

        return dump_toml(self.model_dump(mode="json", exclude_none=True),
                         self if comments else None)



def rotate_scenario(scenario: Scenario, angle: float, name: str | None = None) -> Scenario:
    """The same scenario turned by ``angle`` [rad] about the world origin (positions, headings,
    velocities, obstacle shapes). By rotational symmetry its results are the rotated results."""
    c, s = math.cos(angle), math.sin(angle)

    def rot(v: list[float]) -> list[float]:
        return [c * v[0] - s * v[1], s * v[0] + c * v[1]]

    data = scenario.model_dump(mode="json")
    data["name"] = name or f"{scenario.name}-rot{math.degrees(angle):g}"
    data["team"]["q0"] = [rot(r[:2]) + [r[2] + angle, r[3], r[4]] for r in data["team"]["q0"]]
    cmd = data["command"]
    cmd["velocity"] = rot(cmd["velocity"])
    if cmd.get("goal") is not None:
        cmd["goal"] = rot(cmd["goal"])
    if cmd.get("waypoints") is not None:
        cmd["waypoints"] = [rot(w) for w in cmd["waypoints"]]
    for o in data["obstacles"]:
        o["velocity"] = rot(o["velocity"])
        if "center" in o:
            o["center"] = rot(o["center"])
        if "yaw" in o:
            o["yaw"] = o["yaw"] + angle
        if "vertices" in o:
            o["vertices"] = [rot(v) for v in o["vertices"]]
    return Scenario.model_validate(data)

_STRATEGY_MODELS: dict[str, Any] = {
    "potential": PotentialSettings, "offset": OffsetSettings,
    "reconfiguration": ReconfigurationSettings, "auto": AutoSettings,
    "mpc": MpcSettings, "mpc-osqp": MpcSettings, "mpc-ipopt": MpcSettings,
}
