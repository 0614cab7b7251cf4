"""Scenario files: schema, loading, validation and writing (TOML; units m, rad, s).

A scenario is a TOML file with top-level ``name``, ``duration`` [s], ``dt`` [s] and
``control_period`` [s], and the tables ``[team]`` (:class:`TeamSpec`), ``[command]``
(:class:`CommandSpec`), ``[[obstacles]]`` (:data:`ObstacleSpec`, any number) and ``[strategy]``
(:data:`StrategySpec`, discriminated on ``kind``). Unknown fields are errors (typos are caught).

:func:`load_scenario` takes a path or the name of a built-in scenario (shipped in
``npd_mpc/scenarios/``) and raises :class:`~npd_mpc.errors.ScenarioError` with one line that names
the file, the field (dotted path such as ``team.q0[1]``) and what was expected.
:meth:`Scenario.model_validate` accepts the same content as a dict (for generated scenarios), and
:meth:`Scenario.to_toml` writes a file that loads back to an equal scenario.
"""

from __future__ import annotations

import difflib
import math
import sys
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal

import numpy as np
from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    TypeAdapter,
    ValidationError,
    model_validator,
)

from .errors import ConfigurationError, GeometryError, ScenarioError
from .mpc.settings import MpcSettings
from .team import FloatArray, Team

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

if TYPE_CHECKING:  # pragma: no cover
    from .geometry import TeamGeometry, World

__all__ = [
    "AutoSettings",
    "CommandSpec",
    "ObstacleSpec",
    "OffsetSettings",
    "PotentialSettings",
    "ReconfigurationSettings",
    "RobotSpec",
    "Scenario",
    "StrategySpec",
    "TeamSpec",
    "list_builtin_scenarios",
    "load_scenario",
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
    ``goal`` [m] or ``waypoints`` [m] (used by the MPC; the analytic strategies ignore them)."""

    velocity: Vec2
    goal: Vec2 | None = None
    waypoints: list[Vec2] | None = None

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
        from .geometry import ObjectGeometry, RobotGeometry, TeamGeometry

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
        from .geometry import BoxObstacle, CylinderObstacle, PolygonObstacle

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
        from .geometry import World

        return World(team or self.build_team(), self.team_geometry(), self.build_obstacles())

    def with_strategy(self, kind: str) -> Scenario:
        """A copy whose strategy is ``kind``: that kind's defaults, except for the parameters both
        kinds share (e.g. ``margin``; ``gamma``, ``eps1``, ... between reconfiguration and auto),
        which keep the file's values."""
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
        return dump_toml(self.model_dump(mode="json", exclude_none=True))


def _strategy_from_dict(data: dict[str, Any], source: str) -> Any:
    if data.get("kind") not in STRATEGY_KINDS:
        raise ScenarioError(
            f"{source}: unknown strategy kind {data.get('kind')!r}; expected one of "
            + ", ".join(STRATEGY_KINDS)
        )
    try:
        return _STRATEGY_ADAPTER.validate_python(data)
    except ValidationError as e:
        raise ScenarioError(f"{source}: {_describe(e.errors(include_url=False)[0], data)}") from None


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


# ---------------------------------------------------------------------------------- TOML writer
def _toml_key(k: str) -> str:
    return k if k.replace("_", "").replace("-", "").isalnum() else '"' + k + '"'


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _is_table_list(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)


def dump_toml(data: dict[str, Any], prefix: str = "") -> str:
    """Minimal TOML writer for nested dicts of scalars, arrays, tables and arrays of tables."""
    lines: list[str] = []
    for k, v in data.items():
        if v is None or isinstance(v, dict) or _is_table_list(v):
            continue
        lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
    for k, v in data.items():
        key = f"{prefix}.{_toml_key(k)}" if prefix else _toml_key(k)
        if isinstance(v, dict):
            lines += ["", f"[{key}]", dump_toml(v, key).rstrip("\n")]
        elif _is_table_list(v):
            for item in v:
                lines += ["", f"[[{key}]]", dump_toml(item, key).rstrip("\n")]
    return "\n".join(x for x in lines if x is not None).strip("\n") + "\n"


# ---------------------------------------------------------------------------------- loading
def _builtin_dir() -> Any:
    return resources.files("npd_mpc") / "scenarios"


def list_builtin_scenarios() -> list[str]:
    """Names of the scenarios shipped with the package (``npd-mpc run NAME`` accepts them)."""
    return sorted(p.name[:-5] for p in _builtin_dir().iterdir() if p.name.endswith(".toml"))


def _loc(loc: tuple[Any, ...]) -> str:
    """Dotted field path of a pydantic error location, without union tags."""
    out = ""
    parent: Any = None
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        elif (parent == "strategy" and part in STRATEGY_KINDS) or (
            isinstance(parent, int) and out.startswith("obstacles") and out.count(".") == 0
            and part in ("cylinder", "box", "polygon")
        ) or part.startswith("function-") or part in ("list[...]",):
            pass
        else:
            out += ("." if out else "") + str(part)
        parent = part
    return out


def _model_at(loc: tuple[Any, ...], data: Any) -> Any:
    """The model class that owns field ``loc[-1]`` (for spelling suggestions), or None."""
    if len(loc) == 1:
        return Scenario
    head = loc[0]
    node = data.get(head) if isinstance(data, dict) else None
    if head == "team":
        if len(loc) == 2:
            return TeamSpec
        return RobotSpec if loc[1] == "robots" else None
    if head == "command" and len(loc) == 2:
        return CommandSpec
    if head == "strategy":
        kind = node.get("kind") if isinstance(node, dict) else None
        return _STRATEGY_MODELS.get(str(kind))
    if head == "obstacles" and isinstance(loc[1], int) and isinstance(node, list):
        item = node[loc[1]] if loc[1] < len(node) else {}
        shape = item.get("shape") if isinstance(item, dict) else None
        return {"cylinder": CylinderSpec, "box": BoxSpec, "polygon": PolygonSpec}.get(str(shape))
    return None


_STRATEGY_MODELS: dict[str, Any] = {
    "potential": PotentialSettings, "offset": OffsetSettings,
    "reconfiguration": ReconfigurationSettings, "auto": AutoSettings,
    "mpc": MpcSettings, "mpc-osqp": MpcSettings, "mpc-ipopt": MpcSettings,
}


def _describe(err: Any, data: Any) -> str:
    """One human sentence for one pydantic error."""
    typ, loc, msg = err["type"], tuple(err["loc"]), err["msg"]
    inp = err.get("input")
    if typ == "union_tag_invalid":
        tag = err.get("ctx", {}).get("tag")
        field = "shape" if loc and loc[0] == "obstacles" else "kind"
        what = ", ".join(repr(k) for k in (STRATEGY_KINDS if field == "kind"
                                          else ("cylinder", "box", "polygon")))
        return f"{_loc(loc)}.{field}: unknown {'strategy kind' if field == 'kind' else 'obstacle shape'} {tag!r}; expected one of {what}"  # noqa: E501
    if typ == "union_tag_not_found":
        field = "shape" if loc and loc[0] == "obstacles" else "kind"
        return f"{_loc(loc)}.{field}: missing; every {'[strategy]' if field == 'kind' else '[[obstacles]]'} table needs a {field}"  # noqa: E501
    path = _loc(loc)
    if typ == "missing":
        return f"{path}: missing required field"
    if typ == "extra_forbidden":
        model = _model_at(loc, data)
        hint = ""
        if model is not None:
            close = difflib.get_close_matches(str(loc[-1]), list(model.model_fields), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else \
                f" (allowed: {', '.join(model.model_fields)})"
        return f"{path}: unknown field{hint}"
    if msg.startswith("Value error, "):
        msg = msg[len("Value error, "):]
    if msg.startswith("@"):  # a model validator naming its field
        field, msg = msg[1:].split(": ", 1)
        path = f"{path}.{field}" if path else field
    shown = repr(inp) if not isinstance(inp, (dict, list)) or len(repr(inp)) < 60 else ""
    got = f", got {shown}" if shown and typ not in ("value_error",) else ""
    return f"{path or '(top level)'}: {msg[0].lower() + msg[1:]}{got}"


def scenario_from_dict(data: dict[str, Any], source: str = "<dict>") -> Scenario:
    """Validate ``data`` as a scenario; raise :class:`ScenarioError` (one line naming ``source``)."""
    try:
        sc = Scenario.model_validate(data)
    except ValidationError as e:
        errs = e.errors(include_url=False)
        more = f" (and {len(errs) - 1} more problem{'s' if len(errs) > 2 else ''})" \
            if len(errs) > 1 else ""
        raise ScenarioError(f"{source}: {_describe(errs[0], data)}{more}") from None
    try:
        sc.build_team()
    except ConfigurationError as e:
        raise ScenarioError(f"{source}: team.link_lengths: {e}") from None
    try:
        sc.team_geometry()
    except GeometryError as e:
        raise ScenarioError(f"{source}: team: {e}") from None
    for k in range(len(sc.obstacles)):
        try:
            Scenario.build_obstacles(sc, only=k)
        except GeometryError as e:
            raise ScenarioError(f"{source}: obstacles[{k}]: {e}") from None
    return sc


def load_scenario(path_or_name: str | Path) -> Scenario:
    """Load and validate a scenario file, or a built-in scenario by name.

    Raises :class:`~npd_mpc.errors.ScenarioError` with one line naming the file, the field and
    what was expected.
    """
    p = Path(path_or_name)
    if p.is_file():
        source, text = str(p), None
    else:
        name = str(path_or_name)
        builtin = _builtin_dir() / f"{name.removesuffix('.toml')}.toml"
        if "/" not in name and builtin.is_file():
            source, text = f"<built-in {name.removesuffix('.toml')}>", builtin.read_text()
        else:
            raise ScenarioError(
                f"{path_or_name}: no such scenario file or built-in scenario; built-ins: "
                + ", ".join(list_builtin_scenarios())
            )
    try:
        if text is None:
            text = p.read_text(encoding="utf-8")
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(f"{source}: TOML syntax error: {e}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ScenarioError(f"{source}: cannot read the file: {e}") from None
    return scenario_from_dict(data, source)
