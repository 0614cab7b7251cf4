"""The guidance layer: route candidates for the object centre in distinct homotopy classes.

:class:`Guidance` is built once per run. :meth:`Guidance.plan` takes the current configuration
and time and returns a :class:`GuidancePlan`: routes for p_c from its current position to the
target, sorted by cost —

- ``"direct"``: the straight segment, when it is free of C-obstacles;
- ``"detour"``: for each C-obstacle the straight segment crosses (nearest first, up to
  ``max_blockers``), the shortest route left of it and the shortest route right of it (found by
  forbidding the graph edges that cross a barrier ray from a point of the obstacle on the
  segment, perpendicular to the segment, to the other side), deduplicated by homotopy signature;
- ``"line"``: the commanded straight line from the run's start, when the thesis's analytic
  feasibility test (:func:`npd_mpc.feasibility.feasibility_test`) says internal reconfiguration
  suffices (its report, with the plan's ``moving``, ``Y_d``, ``alpha_d``, ``T_bar``, ``Tc``, rides
  on the route).

The target is the end point of the commanded travel (``p_c(0) + v * duration``; inside a
C-obstacle: the nearest free point of the commanded line beyond it if it can be reached in the time
left, else the nearest before it), or the waypoints in order and then the goal. Routes longer than
``max_speed`` times the time left are dropped, so a dead end yields no route and
:attr:`GuidancePlan.reachable` is False. Planning to the target (not to the obstacle) is what keeps
a route that is blocked further on from being proposed.

Headings: C-obstacles are built for a range of travel headings (relative to the travel direction
psi_0), first ``+- heading_spread``. A route is *certified* when its headings — the platforms'
current one, then every segment's — lie in the range its C-obstacles were built for (the
platforms swing between consecutive headings, so the whole interval counts). A route that turns
further is planned again with C-obstacles for the range grown to cover it (snapped outward to
``RANGE_STEP``, with ``RANGE_PAD`` to spare), until every route is certified or
:data:`MAX_RANGES` ranges were tried; a route keeps the narrowest range that certified it. The
next plan starts from the last range if it covers the routes kept (or from the narrowest one that
does, when that is narrower by more than ``RANGE_PAD`` on a side), so a re-plan usually searches
one range, already built.

Cost: per heading range the static part (footprint, C-obstacles of the static obstacles, graph
between their corners) is built once and kept until the arm postures change by more than
``posture_tolerance``. A re-plan translates the moving obstacles' swept C-obstacles (built once in
their own frame), removes the cached edges they cut, adds their corners, connects the start and
target and runs a few Dijkstra searches (scipy.sparse.csgraph).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import shapely
from numpy.typing import ArrayLike, NDArray

from ..errors import ConfigurationError
from ..feasibility import FeasibilityReport, feasibility_test
from ..geometry import World
from ..team import DOF_PER_ROBOT, Team
from .cspace import CObstacles, dilate
from .footprint import Footprint, posture_key
from .graph import Edges, Graph, bitangent_matrix, crosses_ray, supports
from .route import Route, RouteKind
from .settings import GuidanceSettings

FloatArray = NDArray[np.float64]

#: A start inside a C-obstacle is moved this far beyond the nearest boundary point [m].
ESCAPE = 1e-3
#: Heading ranges are grown in steps of this [rad] (so that they can be cached).
RANGE_STEP = 0.1
#: A grown heading range covers the route's headings with this much to spare [rad].
RANGE_PAD = 0.25
#: Largest number of heading ranges searched per plan.
MAX_RANGES = 4
#: Heading ranges whose static part is kept (the oldest is dropped).
MAX_CACHED = 6

__all__ = ["Guidance", "GuidancePlan"]


@dataclass
class GuidancePlan:
    """What :meth:`Guidance.plan` returns.

    ``routes``: candidates sorted by :attr:`Route.cost` (empty if nothing is reachable);
    ``reachable``: some route (or the line) reaches the target in the time left; ``reason``: why
    not; ``target`` (2,) [m] the point planned to (None if there is none); ``start`` (2,) [m] p_c
    at the plan; ``t`` [s]; ``time_ms`` the wall time of the call [ms], ``timings`` its parts [ms]
    (``build``: footprint, C-obstacles and graph when (re)built; ``scene``: moving obstacles;
    ``search``; ``line``: the feasibility test); ``c_obstacles`` the C-obstacle components
    (shapely polygons: the static ones, then the moving ones for the window from ``t``) for the
    first heading range searched (``heading_ranges[0]``, relative to ``heading`` [rad]), the
    narrowest: a route certified for a wider range avoids that range's C-obstacles
    (:attr:`Route.c_obstacles`), which contain these up to the polygonisation of their arcs
    (1/cos(pi / (4 arc_segments)) - 1 of the dilation radius); ``c_owners`` the obstacle
    indices in each; ``heading_ranges`` the heading ranges searched.
    """

    routes: list[Route]
    reachable: bool
    reason: str
    target: FloatArray | None
    start: FloatArray
    t: float
    time_ms: float
    timings: dict[str, float]
    c_obstacles: list[Any] = field(repr=False)
    c_owners: list[tuple[int, ...]] = field(repr=False)
    heading: float = 0.0
    heading_spread: float = 0.0
    heading_ranges: list[tuple[float, float]] = field(default_factory=list)

    @property
    def best(self) -> Route | None:
        """The cheapest route, or None."""
        return self.routes[0] if self.routes else None

    def route(self, label: str) -> Route | None:
        """The route with that label, or None."""
        return next((r for r in self.routes if r.label == label), None)


@dataclass
class _Static:
    """Everything that does not change while the arm postures stay put."""

    footprint: Footprint
    static: CObstacles
    moving: list[tuple[FloatArray, CObstacles]]  # (velocity, hull at t = 0) per moving obstacle
    edges: Edges
    edge_tree: Any
    ms: float


@dataclass
class _Scene:
    """The C-obstacles and the graph at one query time."""

    parts: list[Any]
    owners: list[tuple[int, ...]]
    nodes: FloatArray
    cones: FloatArray
    edges: Edges  # checked: free of every C-obstacle
    extra: Edges  # unchecked candidates (to and between the moving obstacles' corners)
    static: CObstacles
    moving_tree: Any  # STRtree of the moving obstacles' hulls at this time (or None)
    parts_tree: Any
    t: float

    def blocked(self, lines: Any) -> NDArray[np.bool_]:
        """(E,) True where a segment enters a C-obstacle (static or moving)."""
        out = self.static.blocked(lines)
        if self.moving_tree is not None and len(lines):
            out[self.moving_tree.query(lines, predicate="intersects")[0]] = True
        return out

    def inside(self, p: FloatArray) -> list[int]:
        """The components whose interior contains point ``p``."""
        if self.parts_tree is None:
            return []
        return self.parts_tree.query(shapely.Point(p), predicate="within").tolist()


@dataclass
class _Frame:
    """What routes are classified by: a reference point inside every component (on the straight
    segment for the blocking ones), which components block (nearest first) and their owners."""

    refs: FloatArray
    blocking: NDArray[np.bool_]
    blockers: list[int]
    owners: list[tuple[int, ...]]

    def classify(self, poly: FloatArray) -> tuple[tuple[int, ...], str, RouteKind]:
        """(signature, label, kind) of a polyline: its winding class about every reference
        point (floor(theta / 2 pi) for a blocking component: -1 passes left of it, 0 right;
        else the turns relative to the straight segment between its end points)."""
        if not len(self.refs):
            return (), "direct", "direct"
        rel = poly[None, :, :] - self.refs[:, None, :]
        ang = np.arctan2(rel[..., 1], rel[..., 0])
        theta = _wrap(np.diff(ang, axis=1)).sum(axis=1)
        base = _wrap(ang[:, -1] - ang[:, 0])
        cls = np.where(self.blocking, np.floor(theta / (2 * math.pi)),
                       np.round((theta - base) / (2 * math.pi))).astype(int)
        sig = tuple(cls.tolist())
        if not self.blockers:  # "direct": the straight segment itself
            kind: RouteKind = "direct" if len(poly) == 2 else "detour"
            return sig, kind, kind
        sides = ["left" if cls[k] == -1 else "right" if cls[k] == 0 else "around"
                 for k in self.blockers]
        label = ", ".join(f"{side} of {_names(self.owners[k])}"
                          for side, k in zip(sides, self.blockers))
        return sig, label, "detour"


def _vec2(name: str, value: ArrayLike) -> FloatArray:
    try:
        v = np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError) as e:
        raise ConfigurationError(f"{name} must be an (x, y) pair of numbers, got {value!r}") from e
    if v.shape != (2,) or not np.all(np.isfinite(v)):
        raise ConfigurationError(f"{name} must be a finite (x, y) pair, got {value!r}")
    return v


def _wrap(a: Any) -> Any:
    return (np.asarray(a) + math.pi) % (2.0 * math.pi) - math.pi


def _names(owners: tuple[int, ...]) -> str:
    if len(owners) == 1:
        return f"obstacle {owners[0]}"
    return "obstacles " + "+".join(str(o) for o in owners)


class Guidance:
    """Route candidates for the object centre (module docstring).

    Parameters
    ----------
    team, world:
        The team and its world (bodies with heights, obstacles, possibly moving).
    settings:
        :class:`GuidanceSettings` (None: the defaults).
    margin:
        Clearance every body must keep from every obstacle [m] (the local planner's margin);
        obstacles are dilated by ``margin + settings.inflation``.
    velocity:
        Commanded object velocity (u_x, u_y) [m/s], non-zero; its direction is the travel heading
        the footprint is built around (with a goal: the direction to the first target).
    duration:
        Length of the run [s]: the target of a velocity command is ``p_c(0) + velocity *
        duration``, and routes must be drivable in ``duration - t`` at ``settings.max_speed``.
    goal, waypoints:
        Object-centre targets [m]: the waypoints in order, then the goal (replaces the velocity
        target).
    feasibility_params:
        ``gamma``, ``eps1``, ``eps2``, ``mu``, ``margin`` of the analytic test (the
        reconfiguration settings' defaults for missing keys; ``margin`` defaults to ``margin``).
    origin:
        p_c at t = 0 [m] (start of the commanded line); default: p_c at the first :meth:`plan`.
    """

    def __init__(
        self,
        team: Team,
        world: World,
        settings: GuidanceSettings | None = None,
        *,
        margin: float,
        velocity: ArrayLike,
        duration: float,
        goal: ArrayLike | None = None,
        waypoints: ArrayLike | None = None,
        feasibility_params: dict[str, Any] | None = None,
        origin: ArrayLike | None = None,
    ) -> None:
        if not isinstance(team, Team):
            raise ConfigurationError("guidance: team must be a Team")
        if not isinstance(world, World) or world.team.n_robots != team.n_robots:
            raise ConfigurationError("guidance: world must be a World built for this team")
        self.team = team
        self.world = world
        self.settings = settings if settings is not None else GuidanceSettings()
        if not isinstance(self.settings, GuidanceSettings):
            raise ConfigurationError("guidance: settings must be a GuidanceSettings")
        try:
            self.margin = float(margin)
            self.duration = float(duration)
        except (TypeError, ValueError) as e:
            raise ConfigurationError(
                f"guidance: margin [m] and duration [s] must be numbers, got {margin!r}, "
                f"{duration!r}") from e
        if not math.isfinite(self.margin):
            raise ConfigurationError(f"guidance: margin must be finite [m], got {margin!r}")
        if not (math.isfinite(self.duration) and self.duration > 0.0):
            raise ConfigurationError(f"guidance: duration must be > 0 s, got {duration!r}")
        self.velocity = _vec2("guidance: velocity", velocity)
        self.speed = float(np.hypot(*self.velocity))
        if not self.speed > 1e-12:
            raise ConfigurationError(
                f"guidance: the commanded velocity must be non-zero [m/s], got {velocity!r}")
        targets: list[FloatArray] = []
        if waypoints is not None:
            try:
                w = np.asarray(waypoints, dtype=float)
            except (TypeError, ValueError) as e:
                raise ConfigurationError("guidance: waypoints must be (x, y) pairs [m]") from e
            if w.size and (w.ndim != 2 or w.shape[1] != 2 or not np.all(np.isfinite(w))):
                raise ConfigurationError(
                    f"guidance: waypoints must be a list of finite (x, y) pairs, got shape {w.shape}")
            targets += list(w.reshape(-1, 2))
        if goal is not None:
            targets.append(_vec2("guidance: goal", goal))
        self.targets = targets
        self.feasibility_params = {"margin": self.margin, **(feasibility_params or {})}
        self.origin = None if origin is None else _vec2("guidance: origin", origin)
        self._clearance = self.margin + self.settings.inflation
        self._leg = 0
        self._key: FloatArray | None = None
        self._statics: dict[tuple[float, float], _Static] = {}
        self._range: tuple[float, float] | None = None  # the heading range to search first
        self._feas: tuple[FeasibilityReport, float, FloatArray] | None = None
        self._moving = any(o.velocity != (0.0, 0.0) for o in world.obstacles)

    # ------------------------------------------------------------------ static part
    @property
    def heading(self) -> float:
        """Travel heading the footprint is centred on [rad]."""
        if self.targets and self.origin is not None:
            d = self.targets[0] - self.origin
            if np.hypot(*d) > 1e-9:
                return float(math.atan2(d[1], d[0]))
        return float(math.atan2(self.velocity[1], self.velocity[0]))

    def _base_range(self) -> tuple[float, float]:
        s = self.settings.heading_spread
        return (-s, s)

    def _build(self, q: FloatArray, rng: tuple[float, float]) -> _Static:
        t0 = time.perf_counter()
        st = self.settings
        fp = Footprint.build(self.team, self.world, q, self.heading + 0.5 * (rng[0] + rng[1]),
                             0.5 * (rng[1] - rng[0]), st.heading_tolerance)
        pieces = dilate(fp, self.world.obstacles, self._clearance, lookahead=st.lookahead,
                        arc_segments=st.arc_segments, orientation=self.heading)
        moves = np.array([self.world.obstacles[o].velocity != (0.0, 0.0)
                          for o in pieces.owner.tolist()], dtype=bool)
        fixed = dataclasses.replace(pieces, polys=pieces.polys[~moves], owner=pieces.owner[~moves])
        static = CObstacles.static(fixed, st.closing, st.arc_segments)
        moving = [(np.asarray(self.world.obstacles[o].velocity, dtype=float),
                   CObstacles.hull(pieces.of(o), o, self.heading))
                  for o in dict.fromkeys(pieces.owner[moves].tolist())]
        ok = bitangent_matrix(static.nodes, static.cones, static.nodes, static.cones)
        i, j = np.nonzero(np.triu(ok, 1))
        edges = Edges.valid(static.nodes, i, j, static.blocked)
        lines = shapely.linestrings(np.stack([static.nodes[edges.ij[:, 0]],
                                              static.nodes[edges.ij[:, 1]]], axis=1)) \
            if len(edges.w) else np.empty(0, dtype=object)
        tree = shapely.STRtree(lines) if len(lines) else None
        return _Static(fp, static, moving, edges, tree, 1e3 * (time.perf_counter() - t0))

    def _scene(self, sv: _Static, t: float) -> _Scene:
        """The static C-obstacles and graph with the moving obstacles at time ``t``."""
        moving = [c.translated(v * t) if t != 0.0 else c for v, c in sv.moving]
        parts = list(sv.static.parts)
        owners = list(sv.static.owners)
        nodes = [sv.static.nodes]
        cones = [sv.static.cones]
        hulls: list[Any] = []
        for m in moving:
            parts += list(m.parts)
            owners += m.owners
            nodes.append(m.nodes)
            cones.append(m.cones)
            hulls += list(m.pieces)
        P = np.concatenate(nodes)
        C = np.concatenate(cones)
        mtree = shapely.STRtree(hulls) if hulls else None
        ptree = shapely.STRtree(parts) if parts else None
        scene = _Scene(parts, owners, P, C, sv.edges, Edges.empty(), sv.static, mtree, ptree, t)
        if mtree is not None:
            keep = np.ones(len(sv.edges.w), dtype=bool)
            if sv.edge_tree is not None:
                keep[sv.edge_tree.query(hulls, predicate="intersects")[1]] = False
            vs = len(sv.static.nodes)
            ok = bitangent_matrix(P[vs:], C[vs:], P, C)
            ok &= np.arange(len(P))[None, :] < np.arange(vs, len(P))[:, None]
            ii, jj = np.nonzero(ok)
            scene.edges = sv.edges.subset(keep)
            scene.extra = Edges.between(P, ii + vs, jj)
        return scene

    # ------------------------------------------------------------------ plan
    def plan(self, q: ArrayLike, t: float = 0.0) -> GuidancePlan:
        """Route candidates from configuration ``q`` (5N,) at time ``t`` [s]."""
        t_start = time.perf_counter()
        qq = self.team.check_q(q)
        try:
            t = float(t)
        except (TypeError, ValueError) as e:
            raise ConfigurationError(f"guidance: time t must be a number [s], got {t!r}") from e
        if not math.isfinite(t):
            raise ConfigurationError(f"guidance: time t must be finite [s], got {t}")
        timings = {"build": 0.0, "scene": 0.0, "search": 0.0}
        key = posture_key(self.team, qq)
        if self._key is None or float(np.abs(key - self._key).max()) > self.settings.posture_tolerance:
            self._key = key
            self._statics.clear()
        p = np.asarray(self.team.num.ee_positions(qq), dtype=float).T.mean(axis=0)
        if self.origin is None:
            self.origin = p.copy()
        left = max(self.duration - t, 0.0)
        budget = max(self.settings.max_speed, self.speed) * left
        while (self._leg < len(self.targets) - 1
               and np.hypot(*(self.targets[self._leg] - p)) < self.settings.waypoint_tolerance):
            self._leg += 1
        rel_now = float(_wrap(self._current_heading(qq) - self.heading))
        base = self._base_range()
        rng = self._range if self._range is not None else base
        tried: list[tuple[float, float]] = []
        found: dict[tuple[int, ...], Route] = {}
        need: dict[tuple[int, ...], tuple[float, float]] = {}
        target: FloatArray | None = None
        reason = ""
        first_scene: _Scene | None = None
        first_frame: _Frame | None = None
        while True:
            tried.append(rng)
            sv = self._statics.get(rng)
            if sv is None:
                if len(self._statics) >= MAX_CACHED:
                    self._statics.pop(next(iter(self._statics)))
                sv = self._statics[rng] = self._build(qq, rng)
                timings["build"] += sv.ms
            t1 = time.perf_counter()
            scene = self._scene(sv, t)
            t2 = time.perf_counter()
            timings["scene"] += 1e3 * (t2 - t1)
            routes, tgt, why, frame = self._search(scene, p, budget)
            timings["search"] += 1e3 * (time.perf_counter() - t2)
            if first_scene is None:
                first_scene, first_frame, target, reason = scene, frame, tgt, why
            missing: list[tuple[float, float]] = []
            for r in routes:
                rel = _wrap(np.arctan2(*np.diff(r.points, axis=0).T[::-1]) - self.heading)
                lo = min(rel_now, float(rel.min()))
                hi = max(rel_now, float(rel.max()))
                # classified in the first (narrowest) range's frame, so classes and labels
                # agree between ranges
                assert first_frame is not None
                r.signature, r.label, r.kind = first_frame.classify(r.points)
                if lo >= rng[0] - 1e-9 and hi <= rng[1] + 1e-9:
                    r.headings = (self.heading + rng[0], self.heading + rng[1])
                    r.c_obstacles = scene.parts
                    if r.signature not in found:
                        found[r.signature] = r
                        need[r.signature] = (lo, hi)
                elif r.signature not in found:
                    missing.append((lo, hi))
            if not missing or len(tried) >= MAX_RANGES:
                break
            grown = self._grow(rng, min(m[0] for m in missing), max(m[1] for m in missing))
            if grown == rng:
                break
            rng = grown
        kept = sorted(found.values(), key=lambda r: r.length)[: self.settings.max_routes]
        routes = list(kept)
        if kept:  # the next plan starts from a range that covers these routes: the last one
            # searched, or a narrower one when that is narrower by more than RANGE_PAD a side
            lo = min(need[r.signature][0] for r in kept)
            hi = max(need[r.signature][1] for r in kept)
            tight = self._grow(base, lo, hi) if (lo < base[0] or hi > base[1]) else base
            wide = rng if (lo >= rng[0] and hi <= rng[1]) else tight
            loose = (tight[0] - wide[0] > RANGE_PAD + 1e-9 or wide[1] - tight[1] > RANGE_PAD + 1e-9)
            self._range = tight if loose else wide
        assert first_scene is not None
        if not routes and not reason:
            reason = ("every route turns further than the heading ranges searched "
                      f"({', '.join(f'[{a:.1f}, {b:.1f}]' for a, b in tried)} rad)")
        t3 = time.perf_counter()
        line, line_note = self._line(qq, p, t, left, first_scene)
        timings["line"] = 1e3 * (time.perf_counter() - t3)
        if line is not None:
            routes = [r for r in routes if not (r.kind == "direct" and float(
                np.max(line.distance(r.points))) <= self.settings.line_tolerance)]
            routes.append(line)
        routes = _sort(routes)
        if not routes:
            reason = reason or "no route reaches the target"
            if line_note:
                reason = f"{reason}; no line candidate: {line_note}"
        return GuidancePlan(
            routes=routes, reachable=bool(routes), reason="" if routes else reason,
            target=target, start=p, t=t, time_ms=1e3 * (time.perf_counter() - t_start),
            timings=timings, c_obstacles=first_scene.parts, c_owners=first_scene.owners,
            heading=self.heading, heading_spread=self.settings.heading_spread,
            heading_ranges=tried,
        )

    @staticmethod
    def _grow(rng: tuple[float, float], lo: float, hi: float) -> tuple[float, float]:
        """``rng`` grown to cover [lo, hi] with :data:`RANGE_PAD` to spare (larger C-obstacles
        make the re-planned route turn further), snapped outward to :data:`RANGE_STEP`, capped
        at +- pi."""
        a = min(rng[0], math.floor((lo - RANGE_PAD) / RANGE_STEP) * RANGE_STEP)
        b = max(rng[1], math.ceil((hi + RANGE_PAD) / RANGE_STEP) * RANGE_STEP)
        return (round(max(a, -math.pi), 6), round(min(b, math.pi), 6))

    def _current_heading(self, q: FloatArray) -> float:
        """The travel heading the platforms are settled to now (circular mean) [rad]."""
        arm = np.asarray(self.team.num.arm_body(q), dtype=float).T
        phi = q[2::DOF_PER_ROBOT] - np.where(arm[:, 0] < 0.0, math.pi, 0.0)
        return float(math.atan2(np.sin(phi).mean(), np.cos(phi).mean()))

    # ------------------------------------------------------------------ search
    def _search(self, scene: _Scene, p: FloatArray, budget: float
                ) -> tuple[list[Route], FloatArray | None, str, _Frame]:
        """Routes from ``p`` to the current target(s) in the scene, within ``budget`` [m]."""
        start, depth = self._escape(scene, p)
        legs = self._leg_targets(scene, start, budget)
        if legs is None:
            return [], None, ("the target lies inside the C-obstacles and no free point of the "
                              "commanded line near it is reachable"), self._frame(scene, [])
        target = legs[0]
        pts = np.vstack([scene.nodes, start, target])
        graph, checked = self._graph(scene, pts, start, target)
        edges = graph.edges
        # blocking components: crossed by the straight segment, nearest first
        blockers: list[tuple[float, int, FloatArray]] = []
        if np.hypot(*(target - start)) > 0 and scene.parts_tree is not None:
            seg = shapely.LineString([start, target])
            for k in scene.parts_tree.query(seg, predicate="intersects").tolist():
                piece = shapely.intersection(seg, scene.parts[k])
                bits = [g for g in shapely.get_parts(piece) if g.length > 0]
                if not bits:
                    continue
                g = max(bits, key=lambda g: g.length)
                mid = np.asarray(g.interpolate(0.5, normalized=True).coords[0])
                blockers.append((float(seg.project(shapely.Point(mid))), k, mid))
            blockers.sort(key=lambda b: b[0])
            blockers = blockers[: self.settings.max_blockers]
        d = target - start
        d = d / max(float(np.hypot(*d)), 1e-300)
        left_normal = np.array([-d[1], d[0]])
        ea, eb = pts[edges.ij[:, 0]], pts[edges.ij[:, 1]]
        masks: list[NDArray[np.bool_]] = [np.ones(len(edges.w), dtype=bool)]
        for _, _, mid in blockers:
            masks.append(~crosses_ray(ea, eb, mid, -left_normal))  # left of it
            masks.append(~crosses_ray(ea, eb, mid, left_normal))  # right of it
        paths: list[list[int]] = []
        reach = math.inf
        bad = np.zeros(len(edges.w), dtype=bool)
        for m in masks:
            length, path = self._path(graph, pts, scene, m, checked, bad)
            reach = min(reach, length)
            if path and length <= budget + 1e-9 and path not in paths:
                paths.append(path)
        tail: FloatArray | None = None
        if len(legs) > 1:
            tail = self._tail(scene, legs)
            if tail is None:
                return [], target, "a later waypoint cannot be reached", self._frame(scene, [])
        frame = self._frame(scene, blockers)
        routes: dict[tuple[int, ...], Route] = {}
        for path in paths:
            poly = pts[path]
            if tail is not None:
                poly = np.vstack([poly, tail[1:]])
            if depth > 0.0:
                poly = np.vstack([p, poly])
            sig, label, kind = frame.classify(poly)
            if sig in routes:
                continue
            route = Route(label, kind, poly, sig, open_end=not self.targets, direction=d)
            if route.length > budget + 1e-9:
                continue
            route.min_gap = -depth if depth > 0 else self._gap(scene, route)
            routes[sig] = route
        out = sorted(routes.values(), key=lambda r: r.length)[: self.settings.max_routes]
        why = "" if out else (
            "no route within reach: the shortest way to the target is longer than the "
            f"{budget:.2f} m drivable in the time left at "
            f"{max(self.settings.max_speed, self.speed):.2f} m/s"
            if math.isfinite(reach) else "no free route to the target")
        return out, target, why, frame

    def _graph(self, scene: _Scene, pts: FloatArray, a: FloatArray, b: FloatArray
               ) -> tuple[Graph, NDArray[np.bool_]]:
        """The scene's graph plus the free edges from the free points ``a`` (index V) and ``b``
        (V + 1) to the corners that could be tangent points, and which edges are checked (the
        candidates to the moving obstacles' corners are not)."""
        n = len(scene.nodes)
        ii, jj = [], []
        for k, x in ((n, a), (n + 1, b)):
            if n:
                dx = x[0] - scene.nodes[:, 0]
                dy = x[1] - scene.nodes[:, 1]
                ok = supports(scene.cones, dx, dy) & ((dx != 0.0) | (dy != 0.0))
                idx = np.flatnonzero(ok)
                ii.append(np.full(len(idx), k))
                jj.append(idx)
        ii.append(np.array([n]))
        jj.append(np.array([n + 1]))
        conn = Edges.valid(pts, np.concatenate(ii).astype(np.int64),
                           np.concatenate(jj).astype(np.int64), scene.blocked)
        edges = Edges.concat([scene.edges, conn, scene.extra])
        checked = np.zeros(len(edges.w), dtype=bool)
        checked[: len(scene.edges.w) + len(conn.w)] = True
        return Graph(n + 2, edges), checked

    @staticmethod
    def _path(graph: Graph, pts: FloatArray, scene: _Scene, keep: NDArray[np.bool_],
              checked: NDArray[np.bool_], bad: NDArray[np.bool_]) -> tuple[float, list[int]]:
        """Shortest path from node V to V + 1 over the edges ``keep`` that are free (lazy
        collision checking: the unchecked edges of each candidate path are tested, the blocked
        ones dropped and the search repeated; ``checked`` and ``bad`` are updated in place)."""
        n = graph.n - 2
        while True:
            length, path = graph.shortest(n, n + 1, keep & ~bad)
            if not path:
                return length, path
            ids = graph.path_edges(path)
            todo = ids[~checked[ids]]
            if not len(todo):
                return length, path
            ij = graph.edges.ij[todo]
            hit = scene.blocked(shapely.linestrings(np.stack([pts[ij[:, 0]], pts[ij[:, 1]]],
                                                             axis=1)))
            checked[todo] = True
            bad[todo[hit]] = True
            if not hit.any():
                return length, path

    def _escape(self, scene: _Scene, p: FloatArray) -> tuple[FloatArray, float]:
        """``p`` itself if free, else the nearest point just outside the C-obstacles around it,
        and the depth [m] (0 if free)."""
        inside = set(scene.inside(p))
        if not inside:
            return p, 0.0
        pt = shapely.Point(p)
        out, depth = p, 0.0
        for _ in range(8):
            merged = shapely.union_all([scene.parts[k] for k in inside])
            near = np.asarray(shapely.shortest_line(merged.boundary, pt).coords[0])
            depth = float(np.hypot(*(near - p)))
            out = near + (near - p) / max(depth, 1e-300) * ESCAPE
            more = set(scene.inside(out)) - inside
            if not more:
                return out, depth
            inside |= more
        return out, depth

    def _free_on(self, scene: _Scene, a: FloatArray, b: FloatArray) -> FloatArray | None:
        """The free point of segment a -> b nearest to ``a`` (``a`` itself if free), None if
        the whole segment is inside C-obstacles."""
        if not scene.inside(a):
            return a
        seg = shapely.LineString([a, b])
        hits = scene.parts_tree.query(seg, predicate="intersects")
        free = shapely.difference(seg, shapely.union_all([scene.parts[k] for k in hits]))
        best: FloatArray | None = None
        for g in shapely.get_parts(free):
            if g.length <= 0.0:
                continue
            for c in (g.coords[0], g.coords[-1]):
                c = np.asarray(c)
                if best is None or np.hypot(*(c - a)) < np.hypot(*(best - a)):
                    best = c
        if best is None:
            return None
        step = (b - a) / max(float(np.hypot(*(b - a))), 1e-300) * ESCAPE
        return best + step if np.hypot(*(best - b)) > ESCAPE else best

    def _leg_targets(self, scene: _Scene, start: FloatArray, budget: float
                     ) -> list[FloatArray] | None:
        """The free target points from the current leg on (None: no free target)."""
        if not self.targets:
            assert self.origin is not None
            end = self.origin + self.velocity * self.duration
            d = self.velocity / self.speed
            far = end + d * (4.0 * self.speed * self.duration + 100.0)
            beyond = self._free_on(scene, end, far)
            if beyond is not None and np.hypot(*(beyond - start)) <= budget:
                return [beyond]
            before = self._free_on(scene, end, self.origin)
            return None if before is None else [before]
        out: list[FloatArray] = []
        prev = start
        for tgt in self.targets[self._leg:]:
            free = self._free_on(scene, tgt, prev)
            if free is None:
                return None
            out.append(free)
            prev = free
        return out

    def _tail(self, scene: _Scene, legs: list[FloatArray]) -> FloatArray | None:
        """Shortest polyline through the later legs (from legs[0] on), None if some leg is
        closed."""
        pts_out = [legs[0][None, :]]
        for a, b in zip(legs[:-1], legs[1:]):
            pts = np.vstack([scene.nodes, a, b])
            graph, checked = self._graph(scene, pts, a, b)
            keep = np.ones(len(graph.edges.w), dtype=bool)
            _, path = self._path(graph, pts, scene, keep, checked, ~keep)
            if not path:
                return None
            pts_out.append(pts[path][1:])
        return np.vstack(pts_out)

    @staticmethod
    def _frame(scene: _Scene, blockers: Sequence[tuple[float, int, FloatArray]]) -> _Frame:
        """The classification frame of a scene with these blockers (nearest first)."""
        refs = np.array([np.asarray(shapely.get_coordinates(
            shapely.point_on_surface(g)))[0] for g in scene.parts]).reshape(-1, 2)
        blocking = np.zeros(len(scene.parts), dtype=bool)
        for _, k, mid in blockers:
            refs[k] = mid
            blocking[k] = True
        return _Frame(refs, blocking, [k for _, k, _ in blockers], list(scene.owners))

    @staticmethod
    def _gap(scene: _Scene, route: Route) -> float:
        """Smallest distance [m] of the route's polyline to the scene's C-obstacles."""
        if not scene.parts:
            return math.inf
        line = shapely.LineString(route.points)
        return float(shapely.distance(line, np.asarray(scene.parts, dtype=object)).min())

    # ------------------------------------------------------------------ the line candidate
    def _line(self, q: FloatArray, p: FloatArray, t: float, left: float, scene: _Scene
              ) -> tuple[Route | None, str]:
        """The 'line' candidate and a note on why there is none."""
        if not self.settings.line_candidate:
            return None, "line_candidate is off"
        if len(self.targets) > 1:
            return None, "waypoints: no single commanded line"
        assert self.origin is not None
        if self.targets:
            d = self.targets[0] - self.origin
            dist = float(np.hypot(*d))
            if dist <= 1e-9:
                return None, "at the goal"
            v = d / dist * self.speed
            end = self.targets[0]
        else:
            v = self.velocity
            end = self.origin + self.velocity * self.duration
        if left <= 0.0:
            return None, "no time left"
        line = Route("line", "line", np.vstack([self.origin, end]), (), open_end=not self.targets,
                     direction=v / self.speed)
        off = float(line.distance(p))
        if off > self.settings.line_tolerance:
            return None, f"the object centre is {off:.2f} m off the commanded line"
        along = float(line.project(p))
        sweep = left if not self.targets else min(left, max(line.length - along, 0.0) / self.speed)
        report = self._feasibility(q, v, t, sweep)
        if not report.feasible:
            return None, report.reason
        line.reconfiguration = report
        line.headings = (self.heading, self.heading)
        line.c_obstacles = scene.parts
        line.cost = max(line.length - along, 0.0) + off
        line.min_gap = self._gap(scene, line)
        return line, ""

    def _feasibility(self, q: FloatArray, v: FloatArray, t: float, sweep: float
                     ) -> FeasibilityReport:
        """The analytic test from (q, t), cached (it costs tens to hundreds of ms).

        While the arm postures are those of the test (no reconfiguration started), only Tc is
        refreshed (``World.time_to_contact``, cheap): same posture on the same line, same plan
        and T_bar, so the verdict turns infeasible when starting now would be too late. With
        moving obstacles the whole test is re-run every ``feasibility_period``. Once the postures
        changed (the reconfiguration is under way, or done), the report is kept as it was: its
        plan is what the local planner is executing.
        """
        cached = self._feas
        if cached is not None:
            report, t_test, key = cached
            moved = float(np.abs(posture_key(self.team, q) - key).max()) \
                > self.settings.posture_tolerance
            if moved:
                return report
            if not (self._moving and t - t_test >= self.settings.feasibility_period):
                if not report.robots:
                    return report
                tc = self.world.time_to_contact(q, v, t0=t, horizon=max(sweep, 0.0))
                ok = bool(report.T_bar <= tc)
                rel = "<=" if ok else ">"
                return dataclasses.replace(
                    report, Tc=tc, feasible=ok,
                    reason=f"T1bar + T2bar = {report.T_bar:.3f} s {rel} Tc = {tc:.3f} s "
                    f"(Tc at t = {t:.2f} s)")
        report = feasibility_test(self.team, q, self.world, v, self.feasibility_params,
                                  duration=max(sweep, 1e-6), t0=t)
        self._feas = (report, t, posture_key(self.team, q))
        return report


def _sort(routes: list[Route]) -> list[Route]:
    """By cost; routes within 1e-6 m of each other by label (a deterministic order)."""
    out = sorted(routes, key=lambda r: r.cost)
    for _ in range(len(out)):
        for k in range(len(out) - 1):
            if abs(out[k].cost - out[k + 1].cost) < 1e-6 and out[k + 1].label < out[k].label:
                out[k], out[k + 1] = out[k + 1], out[k]
    return out
