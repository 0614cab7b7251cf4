"""The scenario schema: teams, commands, obstacles, strategy tables and :class:`Scenario`
(pydantic models; units m, rad, s). Reading and writing files lives in :mod:`.io`.

A scenario has top-level ``name``, ``duration`` [s], ``dt`` [s] and ``control_period`` [s], and the
tables ``[team]`` (:class:`TeamSpec`), ``[command]`` (:class:`CommandSpec`), ``[[obstacles]]``
(:data:`ObstacleSpec`, any number) and ``[strategy]`` (:data:`StrategySpec`, discriminated on
``kind``). Unknown fields are errors (typos are caught).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Annotated, Any, Literal

import numpy as np
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, TypeAdapter, model_validator

from ..mpc.settings import MpcSettings
from ..team import FloatArray, Team

if TYPE_CHECKING:  # pragma: no cover
    from ..geometry import TeamGeometry, World

__all__ = [
    "STRATEGY_KINDS",
    "AutoSettings",
    "BoxSpec",
    "CommandSpec",
    "CylinderSpec",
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
def _finite(v: float) -> float:
    if not math.isfinite(v):
        raise ValueError(f"expected a finite number, got {v}")
    return v


def _row(n: int, what: str) -> Any:
    def check(v: list[float]) -> list[float]:
        if len(v) != n:
            raise ValueError(f"expected {n} numbers {what}, got {len(v)}")
        return v

    return AfterValidator(check)


Finite = Annotated[float, AfterValidator(_finite)]
Positive = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]
NonNegative = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]
Vec2 = Annotated[list[Finite], _row(2, "(x, y)")]
Size2 = Annotated[list[Positive], _row(2, "(length, width) > 0")]
Q0Row = Annotated[list[Finite], _row(5, "[x, y, phi, alpha, beta] (m, m, rad, rad, rad)")]
LinkPair = Annotated[list[Positive], _row(2, "(l1, l2) > 0 m")]


def _pair(v: list[float]) -> tuple[float, float]:
    return (float(v[0]), float(v[1]))


class _Spec(BaseModel):
    model_config = ConfigDict(extra="forbid")


# ---------------------------------------------------------------------------------- team
class RobotSpec(_Spec):
    """Per-robot geometry override (entries of ``team.robots``); unset fields take the team's."""

    platform_shape: Literal["cylinder", "box"] | None = None
    platform_radius: Positive | None = None  # [m]
    platform_size: Size2 | None = None  # [m] (length along the heading, width)
    platform_height: Positive | None = None  # [m]
    arm_height: Positive | None = None  # [m] height of the arm links' axis
    link_radius: Positive | None = None  # [m]


class TeamSpec(_Spec):
    """The robots, their initial configuration and their collision geometry.

    ``link_lengths`` has one ``[l1, l2]`` pair per robot (N >= 2), ``q0`` one row
    ``[x, y, phi, alpha, beta]`` per robot. Geometry fields apply to every robot unless
    ``robots`` (a list of N :class:`RobotSpec`) overrides them per robot.
    """

    link_lengths: Annotated[list[LinkPair], Field(min_length=2)]  # [m]
    q0: list[Q0Row]
    platform_shape: Literal["cylinder", "box"] = "cylinder"
    platform_radius: Positive = 0.35  # [m]
    platform_size: Size2 = [0.7, 0.5]  # [m] box platforms only
    platform_height: Positive = 0.3  # [m]
    arm_height: Positive = 0.6  # [m]
    link_radius: Positive = 0.05  # [m]
    object_shape: Literal["cylinder", "box", "none"] = "cylinder"
    object_radius: Positive = 0.45  # [m]
    object_size: Size2 = [0.9, 0.9]  # [m] box objects only
    object_bottom: NonNegative = 0.5  # [m]
    object_top: Positive = 0.8  # [m]
    grasp_gain: NonNegative = 0.0  # grasp-shape control gain k (0: off)
    robots: list[RobotSpec] | None = None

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
                f"@object_top: {self.object_top} m must be above object_bottom "
                f"({self.object_bottom} m)"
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

    velocity: Vec2
    goal: Vec2 | None = None
    waypoints: list[Vec2] | None = None
    arrival_tolerance: Positive | None = None  # [m]

    @model_validator(mode="after")
    def _nonzero(self) -> CommandSpec:
        if math.hypot(*self.velocity) < 1e-9:
            raise ValueError("@velocity: must be non-zero [m/s]: it sets the direction of travel")
        return self


# ---------------------------------------------------------------------------------- obstacles
class _ObstacleBase(_Spec):
    height: Positive  # [m] vertical extent, from ``bottom``
    velocity: Vec2 = [0.0, 0.0]  # [m/s] constant drift
    bottom: NonNegative = 0.0  # [m]


class CylinderSpec(_ObstacleBase):
    """A vertical cylinder: ``center`` [m], ``radius`` [m]."""

    shape: Literal["cylinder"]
    center: Vec2
    radius: Positive


class BoxSpec(_ObstacleBase):
    """A box: ``center`` [m], ``size`` = (length, width) [m], ``yaw`` [rad]."""

    shape: Literal["box"]
    center: Vec2
    size: Size2
    yaw: Finite = 0.0


class PolygonSpec(_ObstacleBase):
    """An extruded convex polygon with counter-clockwise or clockwise ``vertices`` [m]."""

    shape: Literal["polygon"]
    vertices: Annotated[list[Vec2], Field(min_length=3)]


ObstacleSpec = Annotated[CylinderSpec | BoxSpec | PolygonSpec, Field(discriminator="shape")]


# ---------------------------------------------------------------------------------- strategies
class PotentialSettings(_Spec):
    """Whole-formation potential field (thesis 4.1): u_v = u - (dpsi/dp_c)^T.

    psi = sum over (body, obstacle) pairs that can touch (overlapping heights) of
    ``gain * (influence - d)^2 / (d - margin)`` for clearance d < influence, 0 beyond.
    """

    kind: Literal["potential"] = "potential"
    margin: NonNegative = 0.05  # [m] clearance that psi keeps (psi -> inf as d -> margin)
    influence: Positive = 1.0  # [m] clearance beyond which an obstacle has no effect
    gain: Positive = 1.0  # [m/s] scale of psi
    max_push: Positive = 3.0  # [-] |dpsi/dp_c| is capped at max_push * |u| (>= 1 keeps the bound)


class OffsetSettings(_Spec):
    """Whole-formation lateral offset: u = (v, -k (y_c - y_c^d)) in the travel frame."""

    kind: Literal["offset"] = "offset"
    margin: NonNegative = 0.05  # [m] clearance the offset path keeps from every obstacle
    k: Positive = 1.0  # [1/s] lateral gain
    side: Literal["auto", "left", "right"] = "auto"  # auto: the smaller offset
    max_offset: Positive = 10.0  # [m] largest lateral offset searched


class ReconfigurationSettings(_Spec):
    """Internal reconfiguration (thesis 4.1.2, DESIGN.md §4.3)."""

    kind: Literal["reconfiguration"] = "reconfiguration"
    gamma: Positive = 2.0  # [1/(m s)] gain of u^r_i = gamma (Y_i - Y_i^d)
    eps1: Positive = 1e-3  # [m] u^r_i is switched off when |Y_i - Y_i^d| <= eps1
    eps2: Positive = 1e-2  # [rad] phi_i counts as settled when |phi_i - theta| <= eps2
    mu: Positive = 0.3  # [m] every target keeps X_i^d >= mu
    margin: NonNegative = 0.05  # [m] clearance the reconfigured formation keeps


class AutoSettings(ReconfigurationSettings):
    """Feasibility test first: reconfigure if feasible, else go round as a whole."""

    kind: Literal["auto"] = "auto"  # type: ignore[assignment]
    fallback: Literal["offset", "potential"] = "offset"
    k: Positive = 1.0  # [1/s] offset gain (fallback offset)
    influence: Positive = 1.0  # [m] potential influence (fallback potential)
    gain: Positive = 1.0  # [m/s] potential gain (fallback potential)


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

    name: Annotated[str, Field(min_length=1)]
    duration: Positive  # [s]
    dt: Positive = 0.01  # [s] plant integration step
    control_period: Positive = 0.05  # [s]
    team: TeamSpec
    command: CommandSpec
    obstacles: list[ObstacleSpec] = []
    strategy: StrategySpec = Field(default_factory=ReconfigurationSettings)

    @model_validator(mode="after")
    def _periods(self) -> Scenario:
        if self.control_period < self.dt:
            raise ValueError(
                f"@control_period: {self.control_period} s must be >= dt ({self.dt} s)"
            )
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
        from ..geometry import BoxObstacle, CylinderObstacle, PolygonObstacle

        out: list = []
        for o in self.obstacles if only is None else [self.obstacles[only]]:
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

    def to_toml(self) -> str:
        """The scenario as TOML text that :func:`load_scenario` reads back to an equal scenario."""
        from .io import dump_toml

        return dump_toml(self.model_dump(mode="json", exclude_none=True))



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
