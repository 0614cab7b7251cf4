"""Body and obstacle descriptions (frozen, validated dataclasses). Lengths in metres, angles in rad.

All shapes are vertical extrusions with real heights (z up, the floor at z = 0), so low obstacles
("holes in the ground", hit only by platforms) and tall ones (which also hit the arm links and the
grasped object) are both expressible. Degenerate input raises :class:`~npd_mpc.errors.GeometryError`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import GeometryError

FloatArray = NDArray[np.float64]


def _positive(owner: str, name: str, value: float) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError) as e:
        raise GeometryError(f"{owner}: {name} must be a number [m], got {value!r}") from e
    if not math.isfinite(v) or v <= 0.0:
        raise GeometryError(f"{owner}: {name} must be finite and > 0 m, got {value!r}")
    return v


def _finite(owner: str, name: str, value: float) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError) as e:
        raise GeometryError(f"{owner}: {name} must be a number, got {value!r}") from e
    if not math.isfinite(v):
        raise GeometryError(f"{owner}: {name} must be finite, got {value!r}")
    return v


def _vec2(owner: str, name: str, value: ArrayLike) -> tuple[float, float]:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as e:
        raise GeometryError(
            f"{owner}: {name} must be an (x, y) pair of numbers, got {value!r}"
        ) from e
    if arr.shape != (2,):
        raise GeometryError(f"{owner}: {name} must be an (x, y) pair, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise GeometryError(f"{owner}: {name} must be finite (no NaN/inf), got {tuple(arr)}")
    return (float(arr[0]), float(arr[1]))


def rectangle(center: Sequence[float], length: float, width: float, yaw: float) -> list:
    """CCW corners [(x, y)] of a ``length`` x ``width`` rectangle rotated by ``yaw`` [rad]."""
    c, s = math.cos(yaw), math.sin(yaw)
    hl, hw = 0.5 * length, 0.5 * width
    cx, cy = center[0], center[1]
    return [
        (cx + c * u - s * v, cy + s * u + c * v)
        for u, v in ((hl, -hw), (hl, hw), (-hl, hw), (-hl, -hw))
    ]


# ---------------------------------------------------------------------------------- robot bodies
@dataclass(frozen=True)
class RobotGeometry:
    """One robot's collision geometry.

    Attributes
    ----------
    platform_shape:
        ``"cylinder"`` (radius ``platform_radius``) or ``"box"`` (``platform_size`` = (length along
        the heading, width)), occupying z in [0, platform_height].
    arm_height:
        z of the arm links' axis [m]. Link 1 runs from the platform centre to the elbow, link 2 from
        the elbow to the end-effector.
    link_radius:
        Capsule radius, or half the side of a square-section box link [m].
    link_shape:
        ``"capsule"`` or ``"box"``.
    """

    platform_shape: Literal["cylinder", "box"] = "cylinder"
    platform_radius: float = 0.35
    platform_size: tuple[float, float] = (0.7, 0.5)
    platform_height: float = 0.3
    arm_height: float = 0.6
    link_radius: float = 0.05
    link_shape: Literal["capsule", "box"] = "capsule"

    def __post_init__(self) -> None:
        who = "RobotGeometry"
        if self.platform_shape not in ("cylinder", "box"):
            raise GeometryError(
                f"{who}: platform_shape must be 'cylinder' or 'box', got {self.platform_shape!r}"
            )
        if self.link_shape not in ("capsule", "box"):
            raise GeometryError(
                f"{who}: link_shape must be 'capsule' or 'box', got {self.link_shape!r}"
            )
        _positive(who, "platform_radius", self.platform_radius)
        size = _vec2(who, "platform_size", self.platform_size)
        _positive(who, "platform_size[0] (length)", size[0])
        _positive(who, "platform_size[1] (width)", size[1])
        object.__setattr__(self, "platform_size", size)
        _positive(who, "platform_height", self.platform_height)
        _positive(who, "link_radius", self.link_radius)
        _finite(who, "arm_height", self.arm_height)
        if self.arm_height - self.link_radius < 0.0:
            raise GeometryError(
                f"{who}: the arm links (arm_height {self.arm_height} m, radius "
                f"{self.link_radius} m) would go below the floor z = 0"
            )


@dataclass(frozen=True)
class ObjectGeometry:
    """The grasped object: centred at the end-effectors' centroid, translating with it (no yaw).

    ``shape`` ``"cylinder"`` (``radius``) or ``"box"`` (``size`` = (x, y) extents, rotated by the
    constant world ``yaw``), occupying z in [bottom, top] [m].
    """

    shape: Literal["cylinder", "box"] = "cylinder"
    radius: float = 0.45
    size: tuple[float, float] = (0.9, 0.9)
    bottom: float = 0.5
    top: float = 0.8
    yaw: float = 0.0

    def __post_init__(self) -> None:
        who = "ObjectGeometry"
        if self.shape not in ("cylinder", "box"):
            raise GeometryError(f"{who}: shape must be 'cylinder' or 'box', got {self.shape!r}")
        _positive(who, "radius", self.radius)
        size = _vec2(who, "size", self.size)
        _positive(who, "size[0]", size[0])
        _positive(who, "size[1]", size[1])
        object.__setattr__(self, "size", size)
        _finite(who, "bottom", self.bottom)
        _finite(who, "top", self.top)
        _finite(who, "yaw", self.yaw)
        if not self.top > self.bottom:
            raise GeometryError(f"{who}: top ({self.top} m) must be above bottom ({self.bottom} m)")


@dataclass(frozen=True)
class TeamGeometry:
    """Per-robot geometry (``robots``, one per robot, may differ) and the grasped object (or None)."""

    robots: tuple[RobotGeometry, ...]
    object: ObjectGeometry | None = field(default_factory=ObjectGeometry)

    def __post_init__(self) -> None:
        robots = tuple(self.robots)
        if not robots or not all(isinstance(r, RobotGeometry) for r in robots):
            raise GeometryError(
                "TeamGeometry: robots must be a non-empty sequence of RobotGeometry"
            )
        object.__setattr__(self, "robots", robots)
        if self.object is not None and not isinstance(self.object, ObjectGeometry):
            raise GeometryError("TeamGeometry: object must be an ObjectGeometry or None")

    @classmethod
    def uniform(
        cls,
        n: int,
        robot: RobotGeometry | None = None,
        object: ObjectGeometry | None = ObjectGeometry(),  # noqa: A002, B008
    ) -> TeamGeometry:
        """``n`` identical robots (default :class:`RobotGeometry`) and the given object."""
        if int(n) < 1:
            raise GeometryError(f"TeamGeometry.uniform: n must be >= 1, got {n}")
        return cls(robots=(robot or RobotGeometry(),) * int(n), object=object)


# ---------------------------------------------------------------------------------- obstacles
class _Obstacle:
    """Shared helpers; each obstacle occupies z in [bottom, bottom + height]."""

    velocity: tuple[float, float]
    bottom: float
    height: float

    @property
    def top(self) -> float:
        """z of the obstacle's top face [m]."""
        return self.bottom + self.height

    def _offset(self, t: float) -> tuple[float, float]:
        return (self.velocity[0] * t, self.velocity[1] * t)

    def _check_common(self, who: str) -> None:
        _positive(who, "height", self.height)
        _finite(who, "bottom", self.bottom)
        object.__setattr__(self, "velocity", _vec2(who, "velocity", self.velocity))


@dataclass(frozen=True)
class _CentredObstacle(_Obstacle):
    """An obstacle placed by its ``center`` (x, y) [m] at t = 0."""

    center: tuple[float, float]

    def position_at(self, t: float = 0.0) -> tuple[float, float]:
        """Centre at time ``t`` [s]: center + velocity t."""
        dx, dy = self._offset(t)
        return (self.center[0] + dx, self.center[1] + dy)


@dataclass(frozen=True)
class CylinderObstacle(_CentredObstacle):
    """Vertical cylinder: ``center`` (x, y) [m] at t = 0, ``radius`` [m], ``height`` [m] (z in
    [bottom, bottom + height]), constant ``velocity`` [m/s]."""

    center: tuple[float, float]
    radius: float
    height: float
    velocity: tuple[float, float] = (0.0, 0.0)
    bottom: float = 0.0

    def __post_init__(self) -> None:
        who = "CylinderObstacle"
        object.__setattr__(self, "center", _vec2(who, "center", self.center))
        _positive(who, "radius", self.radius)
        self._check_common(who)

    def footprint(self, t: float = 0.0) -> tuple[list, float]:
        """(core vertices, disc radius) of the 2-D footprint at time ``t``: the centre and radius."""
        return [self.position_at(t)], float(self.radius)


@dataclass(frozen=True)
class BoxObstacle(_CentredObstacle):
    """Box: ``center`` (x, y) [m] at t = 0, ``size`` (length along yaw, width) [m], ``yaw`` [rad],
    ``height`` [m] (z in [bottom, bottom + height]), constant ``velocity`` [m/s]."""

    center: tuple[float, float]
    size: tuple[float, float]
    yaw: float = 0.0
    height: float = 1.0
    velocity: tuple[float, float] = (0.0, 0.0)
    bottom: float = 0.0

    def __post_init__(self) -> None:
        who = "BoxObstacle"
        object.__setattr__(self, "center", _vec2(who, "center", self.center))
        size = _vec2(who, "size", self.size)
        _positive(who, "size[0] (length)", size[0])
        _positive(who, "size[1] (width)", size[1])
        object.__setattr__(self, "size", size)
        _finite(who, "yaw", self.yaw)
        self._check_common(who)

    def footprint(self, t: float = 0.0) -> tuple[list, float]:
        """(CCW corner list, 0.0) of the footprint at time ``t``."""
        return rectangle(self.position_at(t), self.size[0], self.size[1], self.yaw), 0.0


@dataclass(frozen=True)
class PolygonObstacle(_Obstacle):
    """Extruded convex polygon: ``vertices`` [(x, y)] at t = 0 (>= 3, strictly convex, CW or CCW;
    stored CCW), ``height`` [m] (z in [bottom, bottom + height]), constant ``velocity`` [m/s]."""

    vertices: tuple[tuple[float, float], ...]
    height: float
    velocity: tuple[float, float] = (0.0, 0.0)
    bottom: float = 0.0

    def __post_init__(self) -> None:
        who = "PolygonObstacle"
        try:
            v = np.asarray(self.vertices, dtype=float)
        except (TypeError, ValueError) as e:
            raise GeometryError(f"{who}: vertices must be a list of (x, y) pairs") from e
        if v.ndim != 2 or v.shape[1] != 2 or v.shape[0] < 3:
            raise GeometryError(f"{who}: need >= 3 vertices as (x, y) pairs, got shape {v.shape}")
        if not np.all(np.isfinite(v)):
            raise GeometryError(f"{who}: vertices must be finite (no NaN/inf)")
        k = v.shape[0]
        scale = max(1.0, float(np.abs(v).max()))
        for i in range(k):
            for j in range(i + 1, k):
                if np.linalg.norm(v[i] - v[j]) <= 1e-9 * scale:
                    raise GeometryError(f"{who}: vertices {i} and {j} are repeated ({tuple(v[i])})")
        edges = np.roll(v, -1, axis=0) - v
        nxt = np.roll(edges, -1, axis=0)
        cross = edges[:, 0] * nxt[:, 1] - edges[:, 1] * nxt[:, 0]
        tol = 1e-12 * scale * scale
        if np.all(cross < -tol):
            v = v[::-1].copy()
        elif not np.all(cross > tol):
            bad = int(np.argmin(np.abs(cross)) if np.any(np.abs(cross) <= tol) else 0)
            raise GeometryError(
                f"{who}: the polygon must be strictly convex with vertices in order (CW or CCW); "
                f"the turn at vertex {(bad + 1) % k} is "
                + ("collinear (remove that vertex)" if abs(cross[bad]) <= tol else "reflex")
            )
        # total turning of a simple convex polygon is exactly one revolution
        ang = np.arctan2(edges[:, 1], edges[:, 0])
        turn = np.mod(np.diff(np.concatenate([ang, ang[:1]])) + np.pi, 2 * np.pi) - np.pi
        if abs(abs(turn.sum()) - 2 * np.pi) > 1e-6:
            raise GeometryError(f"{who}: the vertices wind more than once (self-intersecting)")
        object.__setattr__(self, "vertices", tuple((float(x), float(y)) for x, y in v))
        self._check_common(who)

    def position_at(self, t: float = 0.0) -> tuple[float, float]:
        """Vertex centroid at time ``t`` [s] (reference point moving with the polygon)."""
        dx, dy = self._offset(t)
        cx = sum(p[0] for p in self.vertices) / len(self.vertices)
        cy = sum(p[1] for p in self.vertices) / len(self.vertices)
        return (cx + dx, cy + dy)

    def footprint(self, t: float = 0.0) -> tuple[list, float]:
        """(CCW vertex list at time ``t``, 0.0)."""
        dx, dy = self._offset(t)
        return [(x + dx, y + dy) for x, y in self.vertices], 0.0


Obstacle = CylinderObstacle | BoxObstacle | PolygonObstacle
