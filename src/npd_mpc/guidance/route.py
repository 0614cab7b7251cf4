"""A route for the object centre: a polyline with arc-length queries, vectorised in numpy."""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import ConfigurationError

if TYPE_CHECKING:  # pragma: no cover
    from ..feasibility import FeasibilityReport

FloatArray = NDArray[np.float64]

RouteKind = Literal["line", "direct", "detour"]

__all__ = ["Route", "RouteKind", "tangent_weights"]


def tangent_weights(tang: FloatArray, w_normal: float, w_tangent: float) -> FloatArray:
    """(K, 2, 2) weight matrices ``w_normal`` n n' + ``w_tangent`` t t' of unit tangents ``tang``
    (K, 2), n = t turned by +90 degrees (a route's cross-track and along-track weights)."""
    nrm = np.empty_like(tang)
    nrm[:, 0], nrm[:, 1] = -tang[:, 1], tang[:, 0]
    return (w_normal * nrm[:, :, None] * nrm[:, None, :]
            + w_tangent * tang[:, :, None] * tang[:, None, :])


@dataclass(eq=False)
class Route:
    """A route candidate for p_c.

    Attributes
    ----------
    label:
        What it is, e.g. ``"line"``, ``"direct"``, ``"left of obstacle 3"``,
        ``"left of obstacle 3, right of obstacles 4+5"`` (the world's obstacles numbered from 1, in file order).
    kind:
        ``"line"`` (the commanded straight line, internal reconfiguration where needed),
        ``"direct"`` (the straight segment to the target, C-free) or ``"detour"``.
    points:
        (M, 2) vertices [m], M >= 2, no repeated consecutive points.
    signature:
        Homotopy signature within one plan: per C-obstacle component of
        :attr:`GuidancePlan.c_obstacles` (in that order) the route's winding class about a point
        inside it; equal for routes of one plan that can be deformed into each other in free
        space. ``()`` for the line candidate (it may pass through C-obstacles).
    open_end:
        True for a velocity command: :meth:`point`, :meth:`tangent`, :meth:`heading` and
        :meth:`project` continue straight along the last segment for s > length (the route is
        usable beyond its end). False (a goal): they clamp at the end.
    reconfiguration:
        The :class:`~npd_mpc.feasibility.FeasibilityReport` of the line candidate (its ``plan``:
        ``moving``, ``Y_d``, ``alpha_d``; ``T_bar``, ``Tc``), else None.
    min_gap:
        Smallest distance of the polyline to the C-obstacles [m] (0 where it touches or
        crosses them; negative, minus the depth, when it starts inside one).
    headings:
        (low, high) travel headings [rad] the C-obstacles the route was certified against were
        built for (the platforms' headings along the route lie within).
    c_obstacles:
        Those C-obstacle components (shapely polygons; the line candidate: the plan's). A
        route does not enter them; it may touch them (shortest routes bend at their corners).
    cost:
        What the routes are sorted by [m]: the length still to drive (for the line: along the
        line from the current projection, plus the cross-track distance).
    """

    label: str
    kind: RouteKind
    points: FloatArray
    signature: tuple[int, ...] = ()
    open_end: bool = True
    reconfiguration: FeasibilityReport | None = field(default=None, repr=False)
    min_gap: float = math.inf
    cost: float = math.nan
    headings: tuple[float, float] = (-math.pi, math.pi)
    c_obstacles: list[Any] = field(default_factory=list, repr=False)
    direction: FloatArray | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        p = np.asarray(self.points, dtype=float).reshape(-1, 2)
        if p.shape[0] < 1 or not np.all(np.isfinite(p)):
            raise ConfigurationError(f"route {self.label!r}: points must be finite (M, 2) [m]")
        keep = np.ones(len(p), dtype=bool)
        keep[1:] = np.any(np.abs(np.diff(p, axis=0)) > 1e-12, axis=1)
        p = p[keep]
        if p.shape[0] == 1:  # a point: extend along the given direction by a zero-length stub
            d = np.array([1.0, 0.0]) if self.direction is None else np.asarray(self.direction, float)
            d = d / max(float(np.hypot(*d)), 1e-300)
            p = np.vstack([p, p[0] + 1e-9 * d])
        self.points = p
        seg = np.diff(p, axis=0)
        self._seg_len = np.hypot(seg[:, 0], seg[:, 1])
        self._tan = seg / self._seg_len[:, None]
        self._s0 = np.concatenate([[0.0], np.cumsum(self._seg_len)])
        # the single-point queries' operands, split by coordinate (the control step's path)
        self._ax, self._ay = p[:-1, 0].copy(), p[:-1, 1].copy()
        self._tx, self._ty = self._tan[:, 0].copy(), self._tan[:, 1].copy()
        self._hi = self._seg_len.copy()
        if self.open_end:
            self._hi[-1] = np.inf
        self._s0_list = self._s0.tolist()
        if math.isnan(self.cost):
            self.cost = self.length

    # ------------------------------------------------------------------ geometry
    @property
    def length(self) -> float:
        """Length of the polyline [m]."""
        return float(self._s0[-1])

    @property
    def start(self) -> FloatArray:
        """First point [m]."""
        return self.points[0].copy()

    @property
    def end(self) -> FloatArray:
        """Last point [m]."""
        return self.points[-1].copy()

    def _clamp(self, s: FloatArray) -> FloatArray:
        # np.minimum(np.maximum(.)) is np.clip without its Python-level overhead
        return np.minimum(np.maximum(s, 0.0), np.inf if self.open_end else self.length)

    def _segment(self, s: FloatArray) -> NDArray[np.int64]:
        j = np.searchsorted(self._s0, s, side="right") - 1
        return np.minimum(np.maximum(j, 0), len(self._seg_len) - 1)

    def point(self, s: ArrayLike) -> FloatArray:
        """Point(s) at arc length(s) ``s`` [m]: shape (2,) for a scalar, (K, 2) for (K,)."""
        if isinstance(s, float):  # one arc length (a float or numpy float64): the same arithmetic
            ss = min(max(s, 0.0), math.inf if self.open_end else self.length)
            j = min(max(bisect.bisect_right(self._s0_list, ss) - 1, 0), len(self._seg_len) - 1)
            return self.points[j] + (ss - self._s0[j]) * self._tan[j]
        return self.frame(s)[0]

    def tangent(self, s: ArrayLike) -> FloatArray:
        """Unit tangent(s) at ``s`` [m] (of the segment that starts at or before s)."""
        ss = self._clamp(np.asarray(s, dtype=float))
        return self._tan[self._segment(ss)]

    def frame(self, s: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """(:meth:`point`, :meth:`tangent`) at arc length(s) ``s`` [m], from one segment
        search."""
        p, tan, _ = self.segment_frame(np.asarray(s, dtype=float))
        return p, tan

    def segment_frame(self, s: FloatArray) -> tuple[FloatArray, FloatArray, NDArray[np.int64]]:
        """:meth:`frame` at arc lengths ``s`` [m], and the segment index of each (for the
        per-segment quantities of :meth:`segment_weights` and :meth:`segment_headings`)."""
        ss = self._clamp(s)
        j = self._segment(ss)
        tan = self._tan[j]
        return self.points[j] + (ss - self._s0[j])[..., None] * tan, tan, j

    def segment_weights(self, w_normal: float, w_tangent: float) -> FloatArray:
        """Per segment (S, 2, 2): ``w_normal`` n n' + ``w_tangent`` t t' (t its unit tangent,
        n = t turned by +90 degrees); kept for the last pair of weights."""
        hit = self.__dict__.get("_weights")
        if hit is not None and hit[0] == (w_normal, w_tangent):
            return hit[1]  # type: ignore[no-any-return]
        out = tangent_weights(self._tan, w_normal, w_tangent)
        self._weights = ((w_normal, w_tangent), out)
        return out

    @property
    def segment_headings(self) -> FloatArray:
        """Heading of each segment's tangent (S,) [rad]."""
        hit = self.__dict__.get("_headings")
        if hit is None:
            hit = self._headings = np.arctan2(self._tan[:, 1], self._tan[:, 0])
        return hit  # type: ignore[no-any-return]

    def heading(self, s: ArrayLike) -> FloatArray:
        """Heading(s) of the tangent at ``s`` [rad]."""
        t = self.tangent(s)
        return np.arctan2(t[..., 1], t[..., 0])

    def project(self, p: ArrayLike) -> Any:
        """Arc length(s) [m] of the nearest route point to ``p``: a float for (2,), an array for
        (K, 2).
        With ``open_end`` the last segment continues beyond the end."""
        pts = np.asarray(p, dtype=float)
        if pts.shape == (2,):  # one point: the same arithmetic without the (K, S, 2) arrays
            rx, ry = pts[0] - self._ax, pts[1] - self._ay
            u = np.minimum(np.maximum(rx * self._tx + ry * self._ty, 0.0), self._hi)
            dx, dy = rx - u * self._tx, ry - u * self._ty
            j = int(np.argmin(dx * dx + dy * dy))
            return float(self._s0[j] + u[j])
        single = pts.ndim == 1
        P = pts.reshape(-1, 2)
        a = self.points[:-1]
        rel = P[:, None, :] - a[None, :, :]  # (K, S, 2)
        u = np.einsum("ksi,si->ks", rel, self._tan)
        u = np.clip(u, 0.0, self._hi)
        d = rel - u[..., None] * self._tan[None, :, :]
        dist = np.einsum("ksi,ksi->ks", d, d)
        j = np.argmin(dist, axis=1)
        s = self._s0[j] + u[np.arange(len(j)), j]
        return float(s[0]) if single else s

    def distance(self, p: ArrayLike) -> Any:
        """Distance(s) [m] of ``p`` (2,) or (K, 2) to the route (its extension with open_end): a
        float or a (K,) array."""
        pts = np.asarray(p, dtype=float)
        if pts.shape == (2,):  # one point: the same arithmetic without the (K, S) arrays
            rx, ry = pts[0] - self._ax, pts[1] - self._ay
        else:
            rx, ry = pts[:, :1] - self._ax, pts[:, 1:] - self._ay  # (K, S)
        # each segment's nearest point (project's), the nearest of them
        u = np.minimum(np.maximum(rx * self._tx + ry * self._ty, 0.0), self._hi)
        dx, dy = rx - u * self._tx, ry - u * self._ty
        d = np.sqrt((dx * dx + dy * dy).min(axis=-1))
        return float(d) if pts.ndim == 1 else d

    def extended(self, length: float) -> Route:
        """A copy whose last segment is longer by ``length`` [m] (>= 0)."""
        if not (length >= 0.0 and math.isfinite(length)):
            raise ConfigurationError(f"extended: length must be finite and >= 0 m, got {length}")
        pts = self.points.copy()
        pts[-1] = pts[-1] + length * self._tan[-1]
        return Route(self.label, self.kind, pts, self.signature, self.open_end,
                     self.reconfiguration, self.min_gap, self.cost + length, self.headings,
                     self.c_obstacles)

    def sample(self, spacing: float) -> FloatArray:
        """Points every ``spacing`` [m] along the route (both ends and every vertex included)."""
        if not spacing > 0.0:
            raise ConfigurationError(f"sample: spacing must be > 0 m, got {spacing}")
        s = np.concatenate([np.linspace(a, b, max(2, math.ceil((b - a) / spacing) + 1))
                            for a, b in zip(self._s0[:-1], self._s0[1:])])
        return self.point(np.unique(s))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary (label, kind, length, cost, min_gap, points)."""
        return {"label": self.label, "kind": self.kind, "length": self.length,
                "cost": self.cost, "min_gap": self.min_gap,
                "points": self.points.tolist()}
