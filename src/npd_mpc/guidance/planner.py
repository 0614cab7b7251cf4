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

Cost: per heading range the static part (:class:`~.scene.StaticPart`: footprint, C-obstacles of
the static obstacles, graph between their corners) is built once and kept until the arm postures
change by more than ``posture_tolerance``. A re-plan translates the moving obstacles' swept
C-obstacles (built once in their own frame), removes the cached edges they cut, adds their
corners, connects the start and target and runs a few Dijkstra searches (scipy.sparse.csgraph).
The line candidate's feasibility test is cached (:mod:`.line`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import ConfigurationError
from ..geometry import World
from ..team import DOF_PER_ROBOT, Team
from .footprint import posture_key
from .homotopy import Frame, barrier_mask, wrap
from .line import LineCandidate
from .route import Route
from .scene import Scene, StaticPart
from .settings import GuidanceSettings

FloatArray = NDArray[np.float64]

#: Heading ranges are grown in steps of this [rad] (so that they can be cached).
RANGE_STEP = 0.1
#: A grown heading range covers the route's headings with this much to spare [rad].
RANGE_PAD = 0.3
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


def _vec2(name: str, value: ArrayLike) -> FloatArray:
    try:
        v = np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError) as e:
        raise ConfigurationError(f"{name} must be an (x, y) pair of numbers, got {value!r}") from e
    if v.shape != (2,) or not np.all(np.isfinite(v)):
        raise ConfigurationError(f"{name} must be a finite (x, y) pair, got {value!r}")
    return v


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
        self._statics: dict[tuple[float, float], StaticPart] = {}
        self._range: tuple[float, float] | None = None  # the heading range to search first
        self._line = LineCandidate(team, world, self.settings, self.feasibility_params)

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
        rel_now = float(wrap(self._current_heading(qq) - self.heading))
        base = self._base_range()
        rng = self._range if self._range is not None else base
        tried: list[tuple[float, float]] = []
        found: dict[tuple[int, ...], Route] = {}
        need: dict[tuple[int, ...], tuple[float, float]] = {}
        target: FloatArray | None = None
        reason = ""
        first_scene: Scene | None = None
        first_frame: Frame | None = None
        while True:
            tried.append(rng)
            sv = self._statics.get(rng)
            if sv is None:
                if len(self._statics) >= MAX_CACHED:
                    self._statics.pop(next(iter(self._statics)))
                sv = self._statics[rng] = StaticPart.build(
                    self.team, self.world, qq, self.heading, rng, self._clearance, self.settings)
                timings["build"] += sv.ms
            t1 = time.perf_counter()
            scene = sv.at(t)
            t2 = time.perf_counter()
            timings["scene"] += 1e3 * (t2 - t1)
            routes, tgt, why, frame = self._search(scene, p, budget)
            timings["search"] += 1e3 * (time.perf_counter() - t2)
            if first_scene is None:
                first_scene, first_frame, target, reason = scene, frame, tgt, why
            missing: list[tuple[float, float]] = []
            for r in routes:
                rel = wrap(np.arctan2(*np.diff(r.points, axis=0).T[::-1]) - self.heading)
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
        line, line_note = self._line_route(qq, p, t, left, first_scene)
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
    def _search(self, scene: Scene, p: FloatArray, budget: float
                ) -> tuple[list[Route], FloatArray | None, str, Frame]:
        """Routes from ``p`` to the current target(s) in the scene, within ``budget`` [m]."""
        start, depth = scene.escape(p)
        legs = self._leg_targets(scene, start, budget)
        if legs is None:
            return [], None, ("the target lies inside the C-obstacles and no free point of the "
                              "commanded line near it is reachable"), scene.frame(p, p, 0)
        target = legs[0]
        graph, pts, checked = scene.graph(start, target)
        edges = graph.edges
        frame = scene.frame(start, target, self.settings.max_blockers)
        ea, eb = pts[edges.ij[:, 0]], pts[edges.ij[:, 1]]
        paths: list[list[int]] = []
        reach = math.inf
        bad = np.zeros(len(edges.w), dtype=bool)
        covered: set[tuple[int, str]] = set()  # (blocker, side) of the paths found so far
        wanted = [(None, "")] + [(k, side) for k in frame.blockers for side in ("left", "right")]
        for k, side in wanted:
            if k is None:
                keep = np.ones(len(edges.w), dtype=bool)
            elif (k, side) in covered:
                continue  # an earlier path is already the shortest on that side
            else:
                keep = barrier_mask(ea, eb, frame, start, target, k, side)
            length, path = scene.path(graph, pts, keep, checked, bad)
            reach = min(reach, length)
            if path and length <= budget + 1e-9 and path not in paths:
                paths.append(path)
                covered |= set(zip(frame.blockers, frame.sides(pts[path])))
        tail: FloatArray | None = None
        if len(legs) > 1:
            tail = self._tail(scene, legs)
            if tail is None:
                return [], target, "a later waypoint cannot be reached", frame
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
            route = Route(label, kind, poly, sig, open_end=not self.targets,
                          direction=target - start)
            if route.length > budget + 1e-9:
                continue
            route.min_gap = -depth if depth > 0 else scene.gap(route.points)
            routes[sig] = route
        out = sorted(routes.values(), key=lambda r: r.length)[: self.settings.max_routes]
        why = "" if out else (
            "no route within reach: the shortest way to the target is longer than the "
            f"{budget:.2f} m drivable in the time left at "
            f"{max(self.settings.max_speed, self.speed):.2f} m/s"
            if math.isfinite(reach) else "no free route to the target")
        return out, target, why, frame

    def _leg_targets(self, scene: Scene, start: FloatArray, budget: float
                     ) -> list[FloatArray] | None:
        """The free target points from the current leg on (None: no free target)."""
        if not self.targets:
            assert self.origin is not None
            end = self.origin + self.velocity * self.duration
            d = self.velocity / self.speed
            far = end + d * (4.0 * self.speed * self.duration + 100.0)
            beyond = scene.free_on(end, far)
            if beyond is not None and np.hypot(*(beyond - start)) <= budget:
                return [beyond]
            before = scene.free_on(end, self.origin)
            return None if before is None else [before]
        out: list[FloatArray] = []
        prev = start
        for tgt in self.targets[self._leg:]:
            free = scene.free_on(tgt, prev)
            if free is None:
                return None
            out.append(free)
            prev = free
        return out

    def _tail(self, scene: Scene, legs: list[FloatArray]) -> FloatArray | None:
        """Shortest polyline through the later legs (from legs[0] on), None if some leg is
        closed."""
        pts_out = [legs[0][None, :]]
        for a, b in zip(legs[:-1], legs[1:]):
            graph, pts, checked = scene.graph(a, b)
            keep = np.ones(len(graph.edges.w), dtype=bool)
            _, path = scene.path(graph, pts, keep, checked, ~keep)
            if not path:
                return None
            pts_out.append(pts[path][1:])
        return np.vstack(pts_out)

    def _line_route(self, q: FloatArray, p: FloatArray, t: float, left: float, scene: Scene
                    ) -> tuple[Route | None, str]:
        """The 'line' candidate (:mod:`.line`) and a note on why there is none."""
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
            return self._line.route(q, p, t, left, self.origin, self.targets[0],
                                    d / dist * self.speed, False, self.heading, scene)
        return self._line.route(q, p, t, left, self.origin,
                                self.origin + self.velocity * self.duration, self.velocity, True,
                                self.heading, scene)


def _sort(routes: list[Route]) -> list[Route]:
    """By cost; routes within 1e-6 m of each other by label (a deterministic order)."""
    out = sorted(routes, key=lambda r: r.cost)
    for _ in range(len(out)):
        for k in range(len(out) - 1):
            if abs(out[k].cost - out[k + 1].cost) < 1e-6 and out[k + 1].label < out[k].label:
                out[k], out[k + 1] = out[k + 1], out[k]
    return out
