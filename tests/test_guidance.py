"""The guidance layer (npd_mpc.guidance): route candidates for the object centre.

Expectations are independent of the code under test where possible: routes are checked against
the plan's C-obstacles with plain shapely predicates, and — the physical check — the formation is
carried rigidly along every route (platforms settled to the segment's heading, built here from
the kinematics, not by the guidance code) and ``World.min_clearance`` is evaluated at sampled
points. Tolerances: 1e-9 m for exact symmetry, 1e-6 m for rotated scenarios (floating-point
round-off of GEOS unions), polygonisation bounds stated where used.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely

from npd_mpc.errors import ConfigurationError
from npd_mpc.families import generate
from npd_mpc.geometry import World
from npd_mpc.guidance import Guidance, GuidanceSettings, Route, draw_guidance
from npd_mpc.scenario import load_scenario, rotate_scenario, scenario_from_dict

MARGIN = 0.05  # [m] the local planner's margin used throughout


# ------------------------------------------------------------------------------ helpers
def thesis_with(obstacles: list[dict], duration: float = 16.0, name: str = "t"):
    """The built-in thesis-reconfiguration team with other obstacles (tall ones by default)."""
    data = load_scenario("thesis-reconfiguration").model_dump(mode="json")
    data.update(name=name, duration=duration, obstacles=obstacles)
    return scenario_from_dict(data)


def cylinder(x: float, y: float, r: float, h: float = 2.0) -> dict:
    return {"shape": "cylinder", "center": [x, y], "radius": r, "height": h}


def plan_of(sc, t: float = 0.0, settings: GuidanceSettings | None = None, **kw):
    """The guidance's plan; the visibility-graph routes only (no offset candidate) unless the
    settings say otherwise."""
    settings = settings or GuidanceSettings(offset_candidate=False)
    team = sc.build_team()
    world = sc.build_world(team)
    q = sc.q0_array()
    g = Guidance(team, world, settings, margin=MARGIN, velocity=sc.command_velocity(),
                 duration=sc.duration, **kw)
    return g, g.plan(q, t), team, world, q


def settled(team, q0: np.ndarray, p: np.ndarray, psi: float) -> np.ndarray:
    """q0 translated rigidly so that the end-effectors' centroid is at p, each platform turned
    about its end-effector to the travel heading psi (psi + pi for an arm behind it)."""
    q = np.asarray(q0, float).reshape(-1, 5).copy()
    ee = np.zeros((len(q), 2))
    arm = np.zeros((len(q), 2))
    for i, (x, y, phi, a, b) in enumerate(q):
        l1, l2 = team.l1[i], team.l2[i]
        arm[i] = [l1 * math.cos(a) + l2 * math.cos(a + b), l1 * math.sin(a) + l2 * math.sin(a + b)]
        c, s = math.cos(phi), math.sin(phi)
        ee[i] = [x + c * arm[i, 0] - s * arm[i, 1], y + s * arm[i, 0] + c * arm[i, 1]]
    shift = p - ee.mean(axis=0)
    for i in range(len(q)):
        phi = psi + (math.pi if arm[i, 0] < 0 else 0.0)
        c, s = math.cos(phi), math.sin(phi)
        e = ee[i] + shift
        q[i, :3] = [e[0] - (c * arm[i, 0] - s * arm[i, 1]), e[1] - (s * arm[i, 0] + c * arm[i, 1]),
                    phi]
    return q.reshape(-1)


def physical_clearance(team, world: World, q0, route: Route, spacing: float = 0.1,
                       t: float = 0.0) -> float:
    """Smallest World.min_clearance of the formation carried along the route (obstacles at t)."""
    worst = math.inf
    for a, b in zip(route.points[:-1], route.points[1:]):
        psi = math.atan2(b[1] - a[1], b[0] - a[0])
        m = max(2, int(np.hypot(*(b - a)) / spacing) + 1)
        for u in np.linspace(0.0, 1.0, m):
            worst = min(worst, world.min_clearance(settled(team, q0, a + u * (b - a), psi), t))
    return worst


def crosses_c_obstacles(route: Route, plan) -> bool:
    """Does the polyline enter the interior (1e-6 m inside) of the C-obstacles it was certified
    against, or (3.5 cm inside: the polygonised arcs of different heading ranges are not
    exactly nested, 1/cos(pi/16) - 1 of dilation radii up to 1.75 m) the plan's own?"""
    line = shapely.LineString(route.points)
    return (any(line.intersects(g.buffer(-1e-6)) for g in route.c_obstacles)
            or any(line.intersects(g.buffer(-0.035)) for g in plan.c_obstacles))


# ------------------------------------------------------------------------------ big cylinder
@pytest.mark.parametrize("y", [-0.2, 0.0], ids=["off-centre", "dead-ahead"])
def test_big_cylinder_left_and_right(y):
    sc = thesis_with([cylinder(7.0, y, 1.0)])
    g, plan, team, world, q = plan_of(sc)
    assert plan.reachable
    detours = [r for r in plan.routes if r.kind == "detour"]
    assert {r.label for r in detours} == {"left of obstacle 1", "right of obstacle 1"}
    left = plan.route("left of obstacle 1")
    right = plan.route("right of obstacle 1")
    # left passes above the cylinder (travel along +x), right below
    assert left.points[:, 1].max() > y + 1.0 and right.points[:, 1].min() < y - 1.0
    assert left.signature != right.signature
    end = g.origin + sc.command_velocity() * sc.duration
    for r in detours:
        np.testing.assert_allclose(r.end, end, atol=1e-9)  # reaches the commanded end point
        np.testing.assert_allclose(r.start, team.object_center(q), atol=1e-12)
        assert not crosses_c_obstacles(r, plan)
        assert r.length <= g.settings.max_speed * sc.duration
        # the formation carried along the route keeps the margin
        assert physical_clearance(team, world, q, r) >= MARGIN
    # no line candidate: the object itself would hit the tall cylinder
    assert plan.route("line") is None


def test_route_straight_through_would_collide():
    """Sanity of the physical check: the straight line through the cylinder does collide."""
    sc = thesis_with([cylinder(7.0, -0.2, 1.0)])
    _, plan, team, world, q = plan_of(sc)
    straight = Route("s", "direct", np.array([plan.start, plan.target]))
    assert physical_clearance(team, world, q, straight, spacing=0.2) < 0.0


def test_symmetric_obstacle_equal_routes_in_fixed_order():
    """A team and obstacle mirror-symmetric about the travel line: two routes of equal length."""
    data = load_scenario("thesis-reconfiguration").model_dump(mode="json")
    a, b = 0.6, -1.0
    data["team"]["link_lengths"] = [[1.0, 0.8], [1.0, 0.8]]
    data["team"]["q0"] = [[-1.5, 0.5, 0.0, a, b], [-1.5, -0.5, 0.0, -a, -b]]
    data.update(name="sym", duration=16.0, obstacles=[cylinder(7.0, 0.0, 1.0)])
    sc = scenario_from_dict(data)
    plans = [plan_of(sc)[1] for _ in range(2)]
    for plan in plans:
        assert [r.label for r in plan.routes] == ["left of obstacle 1", "right of obstacle 1"]
        left, right = plan.routes
        assert abs(left.length - right.length) <= 1e-9
        mirrored = right.points * np.array([1.0, -1.0])
        np.testing.assert_allclose(left.points, mirrored, atol=1e-9)
    np.testing.assert_array_equal(plans[0].routes[0].points, plans[1].routes[0].points)


def test_route_blocked_further_on_is_not_best():
    """A wall behind the cylinder closes the left passage: the best route goes right."""
    wall = {"shape": "box", "center": [10.0, 5.0], "size": [0.4, 8.0], "height": 2.0}
    sc = thesis_with([cylinder(7.0, -0.2, 1.0), wall])
    _, plan, team, world, q = plan_of(sc)
    best = plan.best
    assert best is not None and best.label.startswith("right of")
    assert best.points[:, 1].max() < 1.0  # never enters the closed left passage
    for r in plan.routes:
        assert not crosses_c_obstacles(r, plan)
        assert physical_clearance(team, world, q, r, spacing=0.2) >= MARGIN
    # the left way, if offered at all, goes round the wall's far end and is much longer
    for r in plan.routes[1:]:
        assert r.points[:, 1].max() > 9.0 and r.length > best.length + 5.0


def test_dead_end_left_passage_dropped():
    """The left passage ends in a 30 m barrier: going round it is out of reach in 16 s."""
    barrier = {"shape": "box", "center": [10.0, 16.0], "size": [0.4, 30.0], "height": 2.0}
    sc = thesis_with([cylinder(7.0, -0.2, 1.0), barrier])
    _, plan, *_ = plan_of(sc)
    assert [r.label[:8] for r in plan.routes] == ["right of"]


# ------------------------------------------------------------------------------ heights
def test_low_obstacle_dilates_by_platforms_only():
    """A 0.1 m obstacle only the platforms can hit: its C-obstacle is the union of the discs
    around (centre - platform offset) over the heading range, and a tall one dilates more."""
    centre = np.array([7.0, 3.0])
    r_o = 0.3
    narrow = GuidanceSettings(heading_spread=0.1, offset_candidate=False)  # a tight footprint: a sharp comparison
    low = plan_of(thesis_with([cylinder(*centre, r_o, h=0.1)]), settings=narrow)
    tall = plan_of(thesis_with([cylinder(*centre, r_o, h=2.0)]), settings=narrow)
    g, plan, team, world, q = low
    c_low = shapely.union_all(plan.c_obstacles)
    c_tall = shapely.union_all(tall[1].c_obstacles)
    # independent: platform offsets from p_c at sampled headings of the range searched
    lo, hi = plan.heading_ranges[0]
    r_p = 0.35  # the scenario's platform_radius [m]
    clearance = MARGIN + g.settings.inflation
    pc = team.object_center(q)
    discs = []
    for psi in plan.heading + np.linspace(lo, hi, 41):
        qs = settled(team, q, pc, psi).reshape(-1, 5)
        for x, y in qs[:, :2]:
            discs.append(shapely.Point(centre - (np.array([x, y]) - pc)).buffer(
                r_o + r_p + clearance, quad_segs=64))
    expected = shapely.union_all(discs)
    # every disc is inside (the C-obstacle is never smaller) ...
    assert expected.buffer(-1e-3).within(c_low)
    # ... and larger only by what the construction adds on purpose: the convex hull of each
    # platform's arc over the range (its sagitta rho (1 - cos((hi - lo) / 2))), the
    # circumscribed arcs (1/cos(pi/16) - 1 of the 0.75 m radius, 15 mm) and the 5 mm heading
    # tolerance, 30 mm in all; no link or object contribution (those would add decimetres)
    rho = float(np.hypot(*team.arm_body(q).T).max())
    slack = (rho * (1.0 - math.cos(0.5 * (hi - lo)))
             + (r_o + r_p + clearance) * (1.0 / math.cos(math.pi / 16) - 1.0) + 0.006)
    assert slack < 0.035 and c_low.within(expected.buffer(slack))
    # the tall obstacle also blocks the links and the object: a strictly larger C-obstacle
    assert c_low.within(c_tall.buffer(1e-9))
    assert c_tall.area > 1.2 * c_low.area


def test_clearance_need_matches_the_exact_prism_distance():
    """Two rounded prisms whose footprints are ``need`` apart are exactly ``clearance`` apart in
    3-D (npd_mpc.geometry.analytic.prism_distance); None only when heights keep them apart."""
    from npd_mpc.geometry.analytic import prism_distance
    from npd_mpc.guidance.cspace import clearance_need

    rng = np.random.default_rng(3)
    checked = 0
    for _ in range(200):
        z0 = float(rng.uniform(0.0, 1.0))
        z1 = z0 + float(rng.uniform(0.0, 0.5))
        ball = float(rng.choice([0.0, rng.uniform(0.01, 0.1)]))
        bottom = float(rng.uniform(0.0, 1.0))
        top = bottom + float(rng.uniform(0.05, 1.0))
        clearance = float(rng.uniform(0.01, 0.2))
        need = clearance_need(z0, z1, ball, bottom, top, clearance)
        # discs of radius 0.3 and 0.2 whose rims are `need` apart (or touching, if None)
        gap = 0.0 if need is None else need
        d = prism_distance([(0.0, 0.0)], 0.3, z0, z1, ball,
                           [(0.5 + gap, 0.0)], 0.2, bottom, top, 0.0)[0]
        if need is None:
            assert d >= clearance - 1e-12  # heights alone keep them apart
        else:
            assert d == pytest.approx(clearance, abs=1e-9)
            checked += 1
    assert checked > 50


def test_closing_merges_only_narrow_gaps():
    from npd_mpc.guidance.cspace import CObstacles, Pieces

    def parts(gap: float) -> int:
        a = shapely.box(0.0, 0.0, 1.0, 1.0)
        b = shapely.box(1.0 + gap, 0.0, 2.0 + gap, 1.0)
        return len(CObstacles.static(Pieces(np.array([a, b], dtype=object),
                                            np.array([0, 1])), 0.05, 4).parts)

    assert parts(0.03) == 1 and parts(0.08) == 2


# ------------------------------------------------------------------------------ line candidate
def test_feasible_reconfiguration_gives_line_candidate():
    sc = load_scenario("thesis-reconfiguration")
    g, plan, team, world, q = plan_of(sc)
    line = plan.route("line")
    assert line is not None and line.kind == "line" and plan.best is line
    report = line.reconfiguration
    assert report is not None and report.feasible and report.T_bar <= report.Tc
    assert report.plan is not None and report.plan.moving == [0]  # platform 1 swings aside
    assert np.isfinite(report.plan.Y_d[0]) and np.isnan(report.plan.Y_d[1:]).all()
    # the commanded line from p_c(0) along the velocity, usable beyond its end
    p0 = team.object_center(q)
    np.testing.assert_allclose(line.start, p0, atol=1e-12)
    np.testing.assert_allclose(line.end, p0 + sc.command_velocity() * sc.duration, atol=1e-12)
    assert line.open_end
    np.testing.assert_allclose(line.point(line.length + 3.0), line.end + [3.0, 0.0], atol=1e-12)
    # the low obstacle also has detours in both classes, free of the C-obstacles
    detours = [r for r in plan.routes if r.kind == "detour"]
    assert len(detours) >= 2 and len({r.signature for r in detours}) == len(detours)
    # a re-plan re-uses the report (only Tc refreshed, from the current time)
    again = g.plan(q, 0.5).route("line")
    assert again is not None and again.reconfiguration.T_bar == report.T_bar


def test_clear_path_gives_line_without_moving_robots():
    sc = thesis_with([cylinder(7.0, 6.0, 0.5)], duration=10.0)
    _, plan, *_ = plan_of(sc)
    assert [r.kind for r in plan.routes] == ["line"]  # the free straight segment is the line
    assert plan.routes[0].reconfiguration.robots == []


def test_wall_no_route_within_reach():
    sc = load_scenario("wall")
    _, plan, *_ = plan_of(sc)
    assert not plan.reachable and plan.routes == []
    assert "no route within reach" in plan.reason


def test_arm_behind_platform():
    """thesis-swing: robot 0 holds the object behind its platform (X_0 < 0); settled, it trails
    at psi + pi. Both detours keep the formation (so settled) clear of a big cylinder."""
    data = load_scenario("thesis-swing").model_dump(mode="json")
    data.update(duration=16.0, obstacles=[cylinder(7.0, -0.2, 1.0)])
    sc = scenario_from_dict(data)
    assert sc.build_team().arm_body(sc.q0_array())[0, 0] < 0.0
    _, plan, team, world, q = plan_of(sc)
    assert {r.label for r in plan.routes} == {"left of obstacle 1", "right of obstacle 1"}
    for r in plan.routes:
        assert physical_clearance(team, world, q, r, spacing=0.2) >= MARGIN


def test_footprint_rebuilt_only_when_postures_change():
    sc = thesis_with([cylinder(7.0, -0.2, 1.0)])
    g, plan, team, world, q = plan_of(sc)
    assert plan.timings["build"] > 0.0
    moved = q.copy()
    moved[0::5] += 0.5  # a rigid translation: same postures, no rebuild
    assert g.plan(moved, 0.5).timings["build"] == 0.0
    bent = q.copy()
    bent[3] += 0.01  # below posture_tolerance (0.02 rad)
    assert g.plan(bent, 0.6).timings["build"] == 0.0
    bent[3] += 0.2  # robot 0's shoulder turned: the footprint is rebuilt
    again = g.plan(bent, 0.7)
    assert again.timings["build"] > 0.0 and again.routes


# ------------------------------------------------------------------------------ invariances
def test_rotated_scenario_rotates_routes():
    sc = thesis_with([cylinder(7.0, -0.2, 1.0)])
    base = plan_of(sc)[1]
    for angle in (0.7, -2.3):
        rot = plan_of(rotate_scenario(sc, angle))[1]
        c, s = math.cos(angle), math.sin(angle)
        R = np.array([[c, -s], [s, c]])
        assert [r.label for r in rot.routes] == [r.label for r in base.routes]
        for r0, r1 in zip(base.routes, rot.routes):
            np.testing.assert_allclose(r1.points, r0.points @ R.T, atol=1e-6)


# ------------------------------------------------------------------------------ families
@pytest.mark.parametrize("seed,index,n", [(1, 4, 2), (1, 1, 6)])
def test_clutter_with_moving_obstacles(seed, index, n):
    sc = generate("clutter", seed, index).scenario()
    assert sc.n_robots == n and any(o.velocity != [0.0, 0.0] for o in sc.obstacles)
    g, plan, team, world, q = plan_of(sc)
    assert plan.routes, plan.reason
    for t in (0.0, 1.0):
        p = plan if t == 0.0 else g.plan(q, t)
        for r in p.routes:
            if r.kind != "line":
                assert not crosses_c_obstacles(r, p)
                assert r.min_gap >= 0.0
                lo, hi = r.headings
                seg = np.diff(r.points, axis=0)
                rel = (np.arctan2(seg[:, 1], seg[:, 0]) - p.heading + math.pi) % (2 * math.pi) - math.pi
                assert lo - 1e-9 <= p.heading + rel.min() and p.heading + rel.max() <= hi + 1e-9


# ------------------------------------------------------------------------------ targets
def test_goal_and_waypoints():
    sc = thesis_with([cylinder(7.0, -0.2, 1.0)])
    goal = np.array([14.0, 1.0])
    _, plan, *_ = plan_of(sc, goal=goal)
    assert plan.routes and all(not r.open_end for r in plan.routes)
    for r in plan.routes:
        np.testing.assert_allclose(r.end, goal, atol=1e-9)
        np.testing.assert_allclose(r.point(r.length + 5.0), goal, atol=1e-12)  # clamped
    wp = np.array([4.0, -4.0])
    _, plan, *_ = plan_of(sc, goal=goal, waypoints=[wp])
    assert plan.routes and plan.route("line") is None
    for r in plan.routes:
        assert np.min(np.hypot(*(r.points - wp).T)) <= 1e-9
        np.testing.assert_allclose(r.end, goal, atol=1e-9)


def test_target_inside_c_obstacle_moves_beyond_it():
    """The commanded end point lies in an obstacle: plan to the free point of the line beyond."""
    sc = thesis_with([cylinder(10.0, 0.0, 0.8)], duration=10.0)
    g, plan, team, world, q = plan_of(sc)
    end = g.origin + sc.command_velocity() * sc.duration
    assert plan.target[0] > end[0] + 0.8 and abs(plan.target[1] - end[1]) < 1e-9
    assert not any(c.contains(shapely.Point(plan.target)) for c in plan.c_obstacles)
    detours = [r for r in plan.routes if r.kind != "line"]
    assert detours
    for r in detours:  # on the commanded line, beyond the obstacle (a route certified for a
        # wider heading range ends beyond that range's larger C-obstacle)
        assert abs(r.end[1] - end[1]) < 1e-9 and r.end[0] >= plan.target[0] - 1e-9


def test_start_inside_c_obstacle_escapes():
    """Closer than margin + inflation (but not touching): the route first leaves the C-obstacle."""
    sc = thesis_with([cylinder(1.2, 0.0, 0.3)], duration=10.0)
    g, plan, team, world, q = plan_of(sc, settings=GuidanceSettings(inflation=0.5,
                                                                    offset_candidate=False))
    assert world.min_clearance(q) > 0.0
    assert any(c.contains(shapely.Point(plan.start)) for c in plan.c_obstacles)
    detours = [r for r in plan.routes if r.kind != "line"]
    assert detours and all(r.min_gap < 0.0 for r in detours)
    np.testing.assert_allclose(detours[0].start, plan.start, atol=1e-12)


# ------------------------------------------------------------------------------ Route
def test_route_queries_vectorised_and_clamped():
    r = Route("x", "detour", np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 4.0]]), open_end=False)
    assert r.length == 7.0
    s = np.array([-1.0, 0.0, 1.5, 3.0, 5.0, 7.0, 9.0])
    np.testing.assert_allclose(r.point(s), [[0, 0], [0, 0], [1.5, 0], [3, 0], [3, 2], [3, 4],
                                            [3, 4]])
    np.testing.assert_allclose(r.heading(s), [0, 0, 0, math.pi / 2, math.pi / 2, math.pi / 2,
                                              math.pi / 2])
    np.testing.assert_allclose(r.project([[1.0, -2.0], [5.0, 2.0], [3.0, 10.0]]), [1.0, 5.0, 7.0])
    assert r.project([1.0, 0.5]) == pytest.approx(1.0)
    o = Route("y", "detour", r.points, open_end=True)
    np.testing.assert_allclose(o.point(9.0), [3.0, 6.0])
    assert o.project([3.0, 10.0]) == pytest.approx(13.0)
    e = r.extended(2.0)
    assert e.length == pytest.approx(9.0) and np.allclose(e.end, [3.0, 6.0])


@pytest.mark.parametrize("open_end", [False, True])
def test_one_point_queries_are_the_vectorised_ones_bit_for_bit(open_end):
    """project / point / distance of one point or one arc length take a path of their own (the
    control step's); it must give the vectorised answer exactly, not just closely (the closed
    loop's iterates depend on it), at vertices, beyond both ends and off the polyline."""
    rng = np.random.default_rng(11)
    pts = np.cumsum(rng.normal(size=(9, 2)), axis=0)
    r = Route("x", "detour", pts, open_end=open_end)
    probes = np.vstack([pts, pts + rng.normal(size=pts.shape) * 1e-7,
                        rng.normal(size=(40, 2)) * 4.0 + pts.mean(axis=0),
                        pts[-1] + 5.0 * (pts[-1] - pts[-2]), pts[0] - 5.0 * (pts[1] - pts[0])])
    batch = r.project(probes)
    q = r.point(r.project(probes[None, 0]))  # (1,) -> (1, 2): the vectorised path
    assert q.shape == (1, 2)
    for p, s_batch in zip(probes, batch):
        s = r.project(p)
        assert isinstance(s, float) and s == s_batch
        assert np.array_equal(r.point(s), r.point(np.array([s]))[0])
        assert r.distance(p) == r.distance(p[None, :])[0]
    for s in [-1.0, 0.0, *r._s0.tolist(), r.length + 2.0, np.float64(1.3)]:  # numpy's too
        assert np.array_equal(r.point(s), r.point(np.array([s]))[0])
    assert r.distance(pts[3]) == 0.0
    # frame: point and tangent from one segment search, the same arrays to the bit
    ss = np.concatenate([[-1.0, r.length + 2.0], r._s0, rng.uniform(0.0, r.length, 30)])
    p_f, t_f = r.frame(ss)
    assert np.array_equal(p_f, r.point(ss)) and np.array_equal(t_f, r.tangent(ss))
    # segment_frame: the same, and per-segment weights / headings indexed by its segments are
    # the per-point formulas' values to the bit (the guided references use them)
    p_s, t_s, seg = r.segment_frame(ss)
    assert np.array_equal(p_s, p_f) and np.array_equal(t_s, t_f)
    nrm = np.stack([-t_f[:, 1], t_f[:, 0]], axis=1)
    tw = 7.0 * nrm[:, :, None] * nrm[:, None, :] + 0.5 * t_f[:, :, None] * t_f[:, None, :]
    assert np.array_equal(r.segment_weights(7.0, 0.5)[seg], tw)
    assert np.array_equal(r.segment_headings[seg], r.heading(ss))
    # a new pair of weights is not the cached one: W t = w_tangent t, W n = w_normal n
    w2 = r.segment_weights(2.0, 3.0)[seg]
    np.testing.assert_allclose(np.einsum("kij,kj->ki", w2, t_f), 3.0 * t_f, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.einsum("kij,kj->ki", w2, nrm), 2.0 * nrm, rtol=0, atol=1e-12)


@pytest.mark.parametrize("open_end", [False, True])
def test_distance_is_to_the_nearest_route_point(open_end):
    """distance(p) = |p - point(project(p))| (to rounding, 1e-12 m), for one point and for many,
    on and off the polyline, at vertices and beyond both ends (beyond the last only with
    open_end)."""
    rng = np.random.default_rng(5)
    pts = np.cumsum(rng.normal(size=(7, 2)), axis=0)
    r = Route("x", "detour", pts, open_end=open_end)
    probes = np.vstack([pts, rng.normal(size=(50, 2)) * 3.0 + pts.mean(axis=0),
                        pts[-1] + 4.0 * (pts[-1] - pts[-2]), pts[0] - 4.0 * (pts[1] - pts[0])])
    near = r.point(r.project(probes))
    want = np.hypot(*(probes - near).T)
    np.testing.assert_allclose(r.distance(probes), want, rtol=0, atol=1e-12)
    beyond = float(r.distance(probes[-2]))
    assert (beyond < 1e-9) == open_end  # on the last segment's extension
    assert r.distance(pts[2]) == 0.0


# ------------------------------------------------------------------------------ errors, drawing
def test_bad_input_clear_errors():
    sc = thesis_with([cylinder(7.0, -0.2, 1.0)])
    team = sc.build_team()
    world = sc.build_world(team)
    with pytest.raises(ConfigurationError, match="non-zero"):
        Guidance(team, world, margin=MARGIN, velocity=[0.0, 0.0], duration=5.0)
    with pytest.raises(ConfigurationError, match="duration"):
        Guidance(team, world, margin=MARGIN, velocity=[1.0, 0.0], duration=-1.0)
    with pytest.raises(ConfigurationError, match="goal"):
        Guidance(team, world, margin=MARGIN, velocity=[1.0, 0.0], duration=5.0, goal=[1.0])
    g = Guidance(team, world, margin=MARGIN, velocity=[1.0, 0.0], duration=5.0)
    with pytest.raises(ConfigurationError, match="5N"):
        g.plan(np.zeros(7))
    with pytest.raises(ConfigurationError, match="finite"):
        g.plan(sc.q0_array(), float("nan"))
    with pytest.raises(ValueError):
        GuidanceSettings(max_routes=0)
    with pytest.raises(ValueError):
        GuidanceSettings(unknown=1.0)


def test_draw_guidance(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    _, plan, team, world, q = plan_of(load_scenario("thesis-reconfiguration"))
    ax = draw_guidance(plan, world)
    labels = ax.get_legend_handles_labels()[1]
    assert "C-obstacles" in labels and "obstacles" in labels
    assert any(lab.startswith("1. line") for lab in labels)
    ax.figure.savefig(tmp_path / "g.png")
    assert (tmp_path / "g.png").stat().st_size > 0


def test_offset_candidate_is_the_offset_strategys_path() -> None:
    """For a velocity command the guidance also offers the thesis's lateral-offset path: the
    offset plan_offset finds (checked on its closed-loop rollout), approached as
    y_d (1 - exp(-k t)) at the commanded along-track speed; none for a goal."""
    from npd_mpc.strategies.offset import plan_offset

    sc = thesis_with([cylinder(7.0, -0.2, 1.0)], duration=16.0)
    g, plan, team, world, q = plan_of(sc, settings=GuidanceSettings())
    offs = [r for r in plan.routes if r.label.startswith("offset")]
    assert len(offs) == 1
    route = offs[0]
    y_d = plan_offset(team, q, world, sc.command_velocity(), sc.duration, margin=MARGIN)
    assert route.label == f"offset {abs(y_d):.2f} m {'left' if y_d > 0 else 'right'}"
    p0 = route.points[0]
    for t in (0.0, 1.0, 3.0, 16.0):  # along +x at 1 m/s, lateral y_d (1 - e^-t)
        x = p0[0] + t
        s_ = route.project([x, p0[1] + y_d * (1 - math.exp(-t))])
        assert route.point(s_) == pytest.approx([x, p0[1] + y_d * (1 - math.exp(-t))], abs=2e-3)
    # a goal: no offset candidate (the strategy follows a velocity command)
    g2 = Guidance(team, world, GuidanceSettings(), margin=MARGIN, velocity=[1.0, 0.0],
                  duration=16.0, goal=[16.0, 0.0])
    assert not any(r.label.startswith("offset") for r in g2.plan(q, 0.0).routes)
