"""Tests of npd_mpc.geometry (issue #3).

Tolerances: exact computations (closed forms, shapely, FCL on polytope pairs) must agree to
DIST_TOL = 1e-9 m; FCL on curved shapes (cylinder, capsule) only to FCL_CURVED_TOL = 2e-4 m (its
GJK/EPA tolerance, the reason the package does not use FCL's narrow phase); gradients vs central
finite differences (step 1e-6) to 1e-5 absolute.
"""

from __future__ import annotations

import math
import zlib

import fcl
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely.geometry import MultiPoint, Point
from shapely.geometry.polygon import orient

from npd_mpc.errors import GeometryError
from npd_mpc.geometry import (
    BoxObstacle,
    CylinderObstacle,
    ObjectGeometry,
    PolygonObstacle,
    RobotGeometry,
    TeamGeometry,
    World,
)
from npd_mpc.geometry.analytic import core_distance, prism_distance
from npd_mpc.reduced import ReducedModel
from npd_mpc.team import Team

DIST_TOL = 1e-9
FCL_CURVED_TOL = 2e-4
GRAD_TOL = 1e-5


# ---------------------------------------------------------------------------------- helpers
def random_polygon(rng: np.random.Generator, center, radius: float) -> list:
    """Random strictly convex CCW polygon: sorted angles on a jittered circle, convex hull."""
    k = int(rng.integers(3, 8))
    ang = np.sort(rng.uniform(0, 2 * np.pi, k))
    pts = np.c_[np.cos(ang), np.sin(ang)] * radius * rng.uniform(0.6, 1.0, (k, 1)) + center
    hull = MultiPoint([tuple(p) for p in pts]).convex_hull
    if hull.geom_type != "Polygon":
        return random_polygon(rng, center, radius)
    hull = orient(hull, 1.0)  # CCW
    v = list(hull.exterior.coords)[:-1]
    if len(v) < 3:
        return random_polygon(rng, center, radius)
    return v


def shapely_core_sd(a: list, b: list) -> float:
    """Signed distance of convex cores via shapely: origin vs Minkowski difference a - b."""
    m = MultiPoint([(p[0] - r[0], p[1] - r[1]) for p in a for r in b]).convex_hull
    o = Point(0.0, 0.0)
    if m.geom_type == "Polygon" and m.contains(o):
        return -m.exterior.distance(o)
    return m.distance(o)


def reference_prism(sa: tuple, sb: tuple) -> float:
    """Independent signed distance of two rounded prisms: shapely 2-D and the height rule."""
    ca, ra, a0, a1, ssa = sa
    cb, rb, b0, b1, ssb = sb
    d2 = shapely_core_sd(ca, cb) - ra - rb
    g = max(b0 - a1, a0 - b1)
    if d2 > 0 and g > 0:
        d = math.hypot(d2, g)
    elif d2 > 0:
        d = d2
    elif g > 0:
        d = g
    else:
        d = max(d2, g)
    return d - ssa - ssb


def fcl_object(shape: tuple) -> fcl.CollisionObject:
    """An FCL object for a test shape ('cyl', c, r, z0, z1) / ('box', c, (l, w), yaw, z0, z1) /
    ('cap', p0, p1, z, r) / ('poly', verts, z0, z1)."""
    kind = shape[0]
    if kind == "cyl":
        _, c, r, z0, z1 = shape
        return fcl.CollisionObject(
            fcl.Cylinder(r, z1 - z0), fcl.Transform(np.array([c[0], c[1], (z0 + z1) / 2]))
        )
    if kind == "box":
        _, c, (ln, wd), yaw, z0, z1 = shape
        q = np.array([math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)])
        return fcl.CollisionObject(
            fcl.Box(ln, wd, z1 - z0), fcl.Transform(q, np.array([c[0], c[1], (z0 + z1) / 2]))
        )
    if kind == "cap":
        _, p0, p1, z, r = shape
        d = np.subtract(p1, p0)
        ang = math.atan2(d[1], d[0])
        h, cs, sn = math.sqrt(0.5), math.cos(ang / 2), math.sin(ang / 2)
        q = np.array([h * cs, -h * sn, h * cs, h * sn])
        mid = (np.add(p0, p1) / 2).tolist() + [z]
        return fcl.CollisionObject(
            fcl.Capsule(r, float(np.linalg.norm(d))), fcl.Transform(q, np.array(mid))
        )
    _, verts, z0, z1 = shape
    v = np.asarray(verts)
    k = len(v)
    pts = np.vstack([np.c_[v, np.full(k, z0)], np.c_[v, np.full(k, z1)]])
    faces = [k, *range(k - 1, -1, -1), k, *range(k, 2 * k)]
    for i in range(k):
        j = (i + 1) % k
        faces += [4, i, j, k + j, k + i]
    return fcl.CollisionObject(fcl.Convex(pts, k + 2, np.array(faces)), fcl.Transform())


def fcl_distance(s1: tuple, s2: tuple, solver=fcl.GJKSolverType.GST_LIBCCD):
    req = fcl.DistanceRequest(
        enable_nearest_points=True, enable_signed_distance=True, gjk_solver_type=solver
    )
    res = fcl.DistanceResult()
    d = fcl.distance(fcl_object(s1), fcl_object(s2), req, res)
    return d, np.asarray(res.nearest_points[0]), np.asarray(res.nearest_points[1])


def to_prism(shape: tuple) -> tuple:
    """The analytic (core, r2, z0, z1, s3) of a test shape."""
    from npd_mpc.geometry.shapes import rectangle

    kind = shape[0]
    if kind == "cyl":
        return ([tuple(shape[1])], shape[2], shape[3], shape[4], 0.0)
    if kind == "box":
        return (rectangle(shape[1], *shape[2], shape[3]), 0.0, shape[4], shape[5], 0.0)
    if kind == "cap":
        return ([tuple(shape[1]), tuple(shape[2])], 0.0, shape[3], shape[3], shape[4])
    return ([tuple(p) for p in shape[1]], 0.0, shape[2], shape[3], 0.0)


def random_shape(rng: np.random.Generator, kind: str) -> tuple:
    c = tuple(rng.uniform(-0.8, 0.8, 2))
    z0 = float(rng.uniform(0.0, 0.6))
    z1 = z0 + float(rng.uniform(0.2, 0.8))
    if kind == "cyl":
        return ("cyl", c, float(rng.uniform(0.1, 0.6)), z0, z1)
    if kind == "box":
        return ("box", c, tuple(rng.uniform(0.2, 1.2, 2)), float(rng.uniform(-3, 3)), z0, z1)
    if kind == "cap":
        d = rng.uniform(-0.6, 0.6, 2)
        return (
            "cap",
            tuple(np.subtract(c, d)),
            tuple(np.add(c, d)),
            z0 + 0.3,
            float(rng.uniform(0.02, 0.2)),
        )
    return ("poly", random_polygon(rng, np.array(c), float(rng.uniform(0.2, 0.7))), z0, z1)


@pytest.fixture(scope="module")
def team3() -> Team:
    return Team(link_lengths=[(1.0, 0.8), (0.9, 0.7), (1.1, 0.9)])


def random_q(rng: np.random.Generator, n: int, spread: float = 2.0) -> np.ndarray:
    q = np.zeros((n, 5))
    q[:, :2] = rng.uniform(-spread, spread, (n, 2))
    q[:, 2] = rng.uniform(-np.pi, np.pi, n)
    q[:, 3] = rng.uniform(-1.5, 1.5, n)
    q[:, 4] = rng.uniform(-2.0, 2.0, n)
    return q.reshape(-1)


def random_obstacles(rng: np.random.Generator, m: int, spread: float = 3.0) -> list:
    obs = []
    for k in range(m):
        c = tuple(rng.uniform(-spread, spread, 2))
        h = float(rng.uniform(0.1, 1.5))
        b = float(rng.choice([0.0, 0.0, rng.uniform(0.0, 0.8)]))
        if k % 3 == 0:
            obs.append(CylinderObstacle(c, float(rng.uniform(0.1, 0.8)), h, bottom=b))
        elif k % 3 == 1:
            obs.append(
                BoxObstacle(
                    c, tuple(rng.uniform(0.2, 1.5, 2)), float(rng.uniform(-3, 3)), h, bottom=b
                )
            )
        else:
            obs.append(PolygonObstacle(random_polygon(rng, np.array(c), 0.7), h, bottom=b))
    return obs


def mixed_geometry(n: int) -> TeamGeometry:
    robots = [
        RobotGeometry(),
        RobotGeometry(platform_shape="box", link_shape="box", platform_size=(0.8, 0.5)),
        RobotGeometry(platform_radius=0.3, arm_height=0.7, link_radius=0.04),
    ]
    return TeamGeometry(tuple(robots[i % 3] for i in range(n)), ObjectGeometry())


# ---------------------------------------------------------------------------------- analytic core
def test_cylinder_cylinder_closed_form() -> None:
    """Two vertical cylinders: hypot(gap_xy, gap_z) when apart, max(...) when penetrating."""
    rng = np.random.default_rng(1)
    n_pen = 0
    for _ in range(3000):
        c1, c2 = rng.uniform(-1, 1, (2, 2))
        r1, r2 = rng.uniform(0.05, 0.8, 2)
        a0, b0 = rng.uniform(0, 1, 2)
        a1, b1 = a0 + rng.uniform(0.1, 1), b0 + rng.uniform(0.1, 1)
        d, pa, pb, n = prism_distance([tuple(c1)], r1, a0, a1, 0.0, [tuple(c2)], r2, b0, b1, 0.0)
        dxy = float(np.linalg.norm(c1 - c2)) - r1 - r2
        dz = max(b0 - a1, a0 - b1)
        ref = (
            math.hypot(dxy, dz)
            if (dxy > 0 and dz > 0)
            else (max(dxy, dz) if (dxy <= 0 and dz <= 0) else (dxy if dxy > 0 else dz))
        )
        n_pen += ref < 0
        assert d == pytest.approx(ref, abs=DIST_TOL)
        np.testing.assert_allclose(np.subtract(pa, pb), d * np.asarray(n), atol=DIST_TOL)
        assert np.linalg.norm(n) == pytest.approx(1.0, abs=1e-12)
    assert n_pen > 300  # penetrating poses are well represented


@pytest.mark.parametrize(
    "kinds",
    [
        ("box", "box"),
        ("poly", "box"),
        ("poly", "poly"),
        ("cyl", "box"),
        ("cyl", "poly"),
        ("cap", "box"),
        ("cap", "poly"),
        ("cap", "cyl"),
        ("cyl", "cyl"),
    ],
)
def test_prism_distance_vs_shapely(kinds: tuple) -> None:
    """Random poses (about half penetrating): analytic vs shapely Minkowski difference."""
    rng = np.random.default_rng(zlib.crc32(repr(kinds).encode()))
    n_pen = 0
    for _ in range(600):
        s1, s2 = random_shape(rng, kinds[0]), random_shape(rng, kinds[1])
        p1, p2 = to_prism(s1), to_prism(s2)
        d, pa, pb, n = prism_distance(*p1, *p2)
        ref = reference_prism(p1, p2)
        n_pen += ref < 0
        assert d == pytest.approx(ref, abs=DIST_TOL), (s1, s2)
        # witnesses: |p1 - p2| = |d|, along the normal, and on the two surfaces
        assert np.linalg.norm(np.subtract(pa, pb)) == pytest.approx(abs(d), abs=DIST_TOL)
        np.testing.assert_allclose(np.subtract(pa, pb), d * np.asarray(n), atol=DIST_TOL)
        for p, prism in ((pa, p1), (pb, p2)):
            dp, *_ = prism_distance([(p[0], p[1])], 0.0, p[2], p[2], 0.0, *prism)
            if abs(n[2]) < 1e-12 or d > 0:  # witnesses are exact except the vertical-escape case
                assert abs(dp) < 1e-8, (s1, s2, p, dp)
    assert n_pen > 60


@pytest.mark.parametrize("solver", [fcl.GJKSolverType.GST_LIBCCD, fcl.GJKSolverType.GST_INDEP])
def test_fcl_exact_on_polytopes(solver) -> None:
    """FCL box/convex-mesh pairs in 3-D (heights differ, penetrations included) agree exactly with
    the analytic form: this checks the 2-D-plus-height rule independently of shapely."""
    rng = np.random.default_rng(7)
    for k in range(800):
        s1 = random_shape(rng, "box")
        s2 = random_shape(rng, "box" if k % 2 else "poly")
        d_fcl, q1, q2 = fcl_distance(s1, s2, solver)
        d, *_ = prism_distance(*to_prism(s1), *to_prism(s2))
        assert d_fcl == pytest.approx(d, abs=1e-7), (s1, s2)
        assert np.linalg.norm(q1 - q2) == pytest.approx(abs(d_fcl), abs=1e-7)


@pytest.mark.parametrize("solver", [fcl.GJKSolverType.GST_LIBCCD, fcl.GJKSolverType.GST_INDEP])
def test_fcl_curved_shapes_only_approximate(solver) -> None:
    """FCL on cylinders / capsules: usually close to the exact value, with errors ~1e-5..1e-4 m (GJK
    tolerance, not settable from python-fcl), the reason for the analytic narrow phase. Its
    |p1 - p2| is consistent with its own (possibly wrong) distance."""
    rng = np.random.default_rng(11)
    errs = []
    for k in range(600):
        s1 = random_shape(rng, ("cyl", "cap")[k % 2])
        s2 = random_shape(rng, ("cyl", "box", "poly")[k % 3])
        d_fcl, q1, q2 = fcl_distance(s1, s2, solver)
        d, *_ = prism_distance(*to_prism(s1), *to_prism(s2))
        errs.append(abs(d_fcl - d))
        assert np.linalg.norm(q1 - q2) == pytest.approx(abs(d_fcl), abs=1e-7)
    errs = np.array(errs)
    assert np.median(errs) < 1e-4
    assert errs.max() > 1e-7  # FCL is measurably inexact here; if this fails FCL was fixed


# A box and a cylinder on the same floor with the same height (coplanar bottoms and tops, which is
# exactly the platform-vs-ground-obstacle situation): FCL (either solver, signed or not, box as a
# primitive or as a convex mesh) returns 1.6619 m, with witness points on the bottom of one and the
# top of the other; the true distance is 1.3274 m. With the arguments swapped FCL is right.
FCL_BAD_BOX = (
    "box",
    (0.7981908306920942, -0.6477387449677983),
    (0.41705376749639334, 0.9975675389299521),
    0.4289494864707546,
    0.0,
    1.0,
)
FCL_BAD_CYL = ("cyl", (-0.9578261896480018, 0.6184645640394515), 0.30220949311752, 0.0, 1.0)


def test_fcl_box_cylinder_regression() -> None:
    """Documents the FCL failure the package works around, and checks the workaround."""
    exact = 1.3273605367811752
    box_poly = shapely_core_sd(to_prism(FCL_BAD_BOX)[0], [FCL_BAD_CYL[1]]) - FCL_BAD_CYL[2]
    assert box_poly == pytest.approx(exact, abs=1e-9)  # shapely agrees on the true distance
    d_fcl, *_ = fcl_distance(FCL_BAD_BOX, FCL_BAD_CYL)
    # FCL overestimates by 0.33 m (unsafe direction); if this ever fails, FCL was fixed
    assert abs(d_fcl - exact) > 0.3
    d_swapped, *_ = fcl_distance(FCL_BAD_CYL, FCL_BAD_BOX)
    assert d_swapped == pytest.approx(exact, abs=1e-6)
    d, *_ = prism_distance(*to_prism(FCL_BAD_BOX), *to_prism(FCL_BAD_CYL))
    assert d == pytest.approx(exact, abs=1e-12)
    # the same pair through the World: a box platform of robot 0 against a cylinder obstacle
    (cx, cy), (ln, wd), yaw = FCL_BAD_BOX[1], FCL_BAD_BOX[2], FCL_BAD_BOX[3]
    team = Team(link_lengths=[(1.0, 0.8)] * 2)
    rg = RobotGeometry(
        platform_shape="box", platform_size=(ln, wd), platform_height=1.0, arm_height=3.0
    )
    world = World(
        team,
        TeamGeometry.uniform(2, rg, object=None),
        [CylinderObstacle(FCL_BAD_CYL[1], FCL_BAD_CYL[2], 1.0)],
        platform_pairs=False,
    )
    q = np.array([cx, cy, yaw, 0.3, 0.3, 20.0, 0.0, 0.0, 0.3, 0.3])
    c = world.clearances(q, cutoff=2.0)
    assert c.kind[0] == "platform" and c.robot[0] == 0
    assert c.distance[0] == pytest.approx(exact, abs=1e-12)


@settings(max_examples=300, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    kinds=st.tuples(
        st.sampled_from(["cyl", "box", "cap", "poly"]), st.sampled_from(["cyl", "box", "poly"])
    ),
)
def test_prism_distance_symmetric(seed: int, kinds: tuple) -> None:
    """sd(A, B) = sd(B, A), with swapped witnesses and the opposite normal."""
    rng = np.random.default_rng(seed)
    p1, p2 = to_prism(random_shape(rng, kinds[0])), to_prism(random_shape(rng, kinds[1]))
    d, pa, pb, n = prism_distance(*p1, *p2)
    d2, qa, qb, m = prism_distance(*p2, *p1)
    assert d == pytest.approx(d2, abs=DIST_TOL)
    if abs(d) > 1e-9:
        np.testing.assert_allclose(np.subtract(pa, pb), -np.subtract(qa, qb), atol=1e-8)
    assert d == pytest.approx(reference_prism(p1, p2), abs=DIST_TOL)


def test_core_distance_touching_and_near_touching() -> None:
    """Cores translated to touch (and 1e-7 m apart / into each other) along random directions:
    the exact distance, with and without the ``disjoint`` promise where it holds, vs shapely.
    Touching vertices sit on an edge's line up to rounding, the hard case for edge pruning."""
    rng = np.random.default_rng(17)
    for _ in range(300):
        ka = int(rng.integers(2, 4))
        a = random_polygon(rng, (0.0, 0.0), 1.0) if ka == 3 else [
            tuple(rng.uniform(-1, 1, 2)), tuple(rng.uniform(-1, 1, 2))
        ]
        b = random_polygon(rng, (3.0, 0.0), 1.0)
        d, ax, ay, bx, by, nx, ny = core_distance(a, b)
        assert d > 0
        for gap in (0.0, 1e-7, -1e-7):
            s = d - gap  # move a along -n (towards b) by s: distance becomes gap
            moved = [(x - s * nx, y - s * ny) for x, y in a]
            got = core_distance(moved, b)[0]
            assert got == pytest.approx(shapely_core_sd(moved, b), abs=DIST_TOL)
            if gap >= 0:  # along the witness normal the separation shrinks by exactly s
                assert got == pytest.approx(gap, abs=DIST_TOL)
            if gap > 0:
                assert core_distance(moved, b, disjoint=True)[0] == pytest.approx(gap, abs=DIST_TOL)
                assert core_distance(b, moved, disjoint=True)[0] == pytest.approx(gap, abs=DIST_TOL)


def test_core_distance_touching_has_normal() -> None:
    d, *_, nx, ny = core_distance(
        [(0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)],
        [(1.0, 0.2), (2.0, 0.2), (2.0, 0.8), (1.0, 0.8)],
    )
    assert d == pytest.approx(0.0, abs=1e-15)
    assert (nx, ny) == pytest.approx((-1.0, 0.0))


# ---------------------------------------------------------------------------------- the world
def test_world_pairs_vs_reference(team3: Team) -> None:
    """All pairs of random worlds (mixed body shapes, random obstacles) vs the shapely reference."""
    rng = np.random.default_rng(3)
    n_pairs = n_pen = 0
    for _ in range(40):
        obs = random_obstacles(rng, 8)
        world = World(team3, mixed_geometry(3), obs)
        q = random_q(rng, 3)
        c = world.clearances(q)
        bodies = world.body_prisms(q)
        oshapes = world.obstacle_prisms(0.0)
        assert len(c) == len(bodies) * len(obs) + 3
        for k in range(len(c)):
            if c.is_robot_pair[k]:
                plat = [b for b, (kd, _) in enumerate(world.bodies) if kd == "platform"]
                ref = reference_prism(bodies[plat[c.robot[k]]], bodies[plat[c.other[k]]])
            else:
                b = world.bodies.index((c.kind[k], c.robot[k]))
                ref = reference_prism(bodies[b], oshapes[c.other[k]])
            assert c.distance[k] == pytest.approx(ref, abs=DIST_TOL)
            n_pairs += 1
            n_pen += ref < 0
        np.testing.assert_allclose(
            np.linalg.norm(c.p_body - c.p_other, axis=1), np.abs(c.distance), atol=DIST_TOL
        )
        np.testing.assert_allclose(
            c.p_body - c.p_other, c.distance[:, None] * c.normal, atol=DIST_TOL
        )
        assert c.min == pytest.approx(c.distance[c.argmin()])
    assert n_pairs > 3000 and n_pen > 50


def _pair_key(c, k: int) -> tuple:
    return (str(c.kind[k]), int(c.robot[k]), int(c.other[k]), bool(c.is_robot_pair[k]))


def test_body_kinematics_match_team(team3: Team) -> None:
    """The world's link end points and object centre are the Team's elbows / end-effectors."""
    rng = np.random.default_rng(4)
    world = World(team3, mixed_geometry(3), [])
    for _ in range(20):
        q = random_q(rng, 3)
        kin = world._kinematics(q)
        np.testing.assert_allclose([k[0] for k in kin], team3.platforms(q), atol=1e-12)
        np.testing.assert_allclose([k[1] for k in kin], team3.elbows(q), atol=1e-12)
        np.testing.assert_allclose([k[2] for k in kin], team3.ee_positions(q), atol=1e-12)
        shapes = world.body_prisms(q)
        assert shapes[-1][0][0] == pytest.approx(tuple(team3.object_center(q)), abs=1e-12)


def test_cutoff_is_subset_of_full(team3: Team) -> None:
    """Broad phase with cut-off returns exactly the pairs of the full query with d < cutoff."""
    rng = np.random.default_rng(5)
    world = World(team3, mixed_geometry(3), random_obstacles(rng, 30, spread=6.0))
    for cutoff in (0.0, 0.3, 1.0, 0.3):
        for _ in range(30):
            q = random_q(rng, 3, spread=4.0)
            full = world.clearances(q)
            cut = world.clearances(q, cutoff=cutoff, gradients=True)
            want = {
                _pair_key(full, k): full.distance[k]
                for k in range(len(full))
                if full.distance[k] < cutoff
            }
            got = {_pair_key(cut, k): cut.distance[k] for k in range(len(cut))}
            assert got.keys() == want.keys()
            for k, v in got.items():
                assert v == pytest.approx(want[k], abs=1e-12)
            assert world.in_collision(q) == (full.min < 0)
            assert world.min_clearance(q) == pytest.approx(full.min)


def test_infinite_cutoff_is_everything(team3: Team) -> None:
    rng = np.random.default_rng(8)
    world = World(team3, mixed_geometry(3), random_obstacles(rng, 5))
    q = random_q(rng, 3)
    np.testing.assert_array_equal(
        world.clearances(q, cutoff=math.inf).distance, world.clearances(q).distance
    )


def test_cutoff_moving_obstacles_other_team_sizes() -> None:
    """Broad phase follows moving obstacles over time; works for N = 2 and N = 4 teams."""
    rng = np.random.default_rng(6)
    for n in (2, 4):
        team = Team(link_lengths=rng.uniform(0.5, 1.2, (n, 2)))
        obs = [
            CylinderObstacle(
                tuple(rng.uniform(-6, 6, 2)), 0.4, 1.0, velocity=tuple(rng.uniform(-1, 1, 2))
            )
            for _ in range(10)
        ] + random_obstacles(rng, 10, spread=5.0)
        world = World(team, mixed_geometry(n), obs)
        for _ in range(40):
            q = random_q(rng, n, spread=3.0)
            t = float(rng.uniform(0.0, 5.0))
            full = world.clearances(q, t=t)
            cut = world.clearances(q, t=t, cutoff=0.5)
            want = {_pair_key(full, k) for k in range(len(full)) if full.distance[k] < 0.5}
            assert {_pair_key(cut, k) for k in range(len(cut))} == want
            assert len(full) == len(world.bodies) * len(obs) + n * (n - 1) // 2


def test_broadphase_fcl_and_bounds_agree() -> None:
    """The FCL AABB trees and the numpy bounds report the same pairs, bit for bit (static and
    moving obstacles), and min_clearance / in_collision agree with the full query."""
    rng = np.random.default_rng(13)
    team = Team(link_lengths=rng.uniform(0.5, 1.2, (3, 2)))
    obs = random_obstacles(rng, 25, spread=5.0) + [
        CylinderObstacle(tuple(rng.uniform(-5, 5, 2)), 0.4, 1.0, velocity=(0.3, -0.2)),
        BoxObstacle(tuple(rng.uniform(-5, 5, 2)), (0.6, 0.9), 0.4, 1.5, velocity=(-0.5, 0.1)),
    ]
    worlds = [World(team, mixed_geometry(3), obs, broadphase=bp) for bp in ("bounds", "fcl")]
    for _ in range(40):
        q = random_q(rng, 3, spread=3.5)
        t = float(rng.uniform(0.0, 6.0))
        for cutoff in (0.0, 0.4, 1.2):
            a, b = (w.clearances(q, t, cutoff=cutoff, gradients=True) for w in worlds)
            np.testing.assert_array_equal(a.distance, b.distance)
            np.testing.assert_array_equal(a.other, b.other)
            np.testing.assert_array_equal(a.grad_q, b.grad_q)
        full = worlds[0].clearances(q, t)
        for w in worlds:
            assert w.min_clearance(q, t) == full.min
            assert w.in_collision(q, t) == (full.min < 0)
    with pytest.raises(GeometryError, match="broadphase"):
        World(team, mixed_geometry(3), obs, broadphase="octree")  # type: ignore[arg-type]


def test_min_clearance_split(team3: Team) -> None:
    """Per group (body-obstacle, platform pairs) the minimum of the full query, exactly."""
    rng = np.random.default_rng(18)
    for geo in (mixed_geometry(3), TeamGeometry.uniform(3)):
        world = World(team3, geo, random_obstacles(rng, 12, spread=4.0))
        for _ in range(30):
            q = random_q(rng, 3, spread=3.0)
            c = world.clearances(q)
            want = (c.distance[~c.is_robot_pair].min(), c.distance[c.is_robot_pair].min())
            assert world.min_clearance_split(q) == want
            assert world.min_clearance(q) == min(want)
    lone = World(team3, TeamGeometry.uniform(3), [], platform_pairs=False)
    assert lone.min_clearance_split(random_q(rng, 3)) == (math.inf, math.inf)


def test_min_clearance_z_and_empty_grad_z(team3: Team) -> None:
    rng = np.random.default_rng(14)
    world = World(team3, mixed_geometry(3), random_obstacles(rng, 8))
    model, z = ReducedModel.from_q(team3, random_q(rng, 3))
    assert world.min_clearance_z(z, model) == world.clearances_z(z, model).min
    far = world.clearances_z(z, model, cutoff=-10.0, gradients=True)
    assert len(far) == 0 and far.grad_z is not None and far.grad_z.shape == (0, 2 + 3 * 3)


def _sampled_sweep(world: World, q, disp, times, t0: float, steps: int = 400) -> np.ndarray:
    """Minimum over densely sampled poses of the polyline (body-obstacle rows only, (B, O))."""
    n_b, n_o = len(world.bodies), len(world.obstacles)
    best = np.full((n_b, n_o), np.inf)
    for m in range(len(disp) - 1):
        for s in np.linspace(0.0, 1.0, steps):
            d = (1 - s) * disp[m] + s * disp[m + 1]
            tk = t0 + (1 - s) * times[m] + s * times[m + 1]
            qt = np.asarray(q, dtype=float).reshape(-1, 5).copy()
            qt[:, :2] += d
            c = world.clearances(qt.reshape(-1), tk)
            rows = ~c.is_robot_pair
            b = [world.bodies.index((str(k), int(i))) for k, i in zip(c.kind[rows], c.robot[rows])]
            np.minimum.at(best, (np.array(b), c.other[rows]), c.distance[rows])
    return best


def test_swept_clearances_vs_sampling(team3: Team) -> None:
    """The swept clearance is a lower bound of every sampled pose, and tight: within the sampling
    resolution of the sampled minimum (exact where the body stays clear)."""
    rng = np.random.default_rng(15)
    for trial in range(4):
        obs = random_obstacles(rng, 4, spread=3.0)
        if trial % 2:
            obs.append(CylinderObstacle((2.0, -1.0), 0.4, 1.0, velocity=(-0.4, 0.3)))
        world = World(team3, mixed_geometry(3), obs)
        q = random_q(rng, 3, spread=1.0)
        disp = np.array([[0.0, 0.0], [1.5, 0.4], [2.5, -0.6]])
        times = np.array([0.0, 2.0, 3.5])
        mask = np.arange(len(world.bodies)) % 3 != 1
        sw = world.swept_clearances(q, disp, times, t0=0.5, bodies=mask)
        assert sw.shape == (len(world.bodies), len(obs))
        assert np.all(np.isinf(sw[~mask]))
        ref = _sampled_sweep(world, q, disp, times, 0.5)
        step = 1.5 / 400  # [m] largest relative motion between samples (speeds here < 1 m/s)
        assert np.all(sw[mask] <= ref[mask] + 1e-9)
        clear = ref[mask] > 0
        np.testing.assert_allclose(sw[mask][clear], ref[mask][clear], atol=step)


def test_swept_clearances_single_pose_and_errors(team3: Team) -> None:
    rng = np.random.default_rng(16)
    obs = random_obstacles(rng, 5)
    world = World(team3, mixed_geometry(3), obs)
    q = random_q(rng, 3)
    c = world.clearances(q)
    sw = world.swept_clearances(q, [[0.0, 0.0]])
    rows = ~c.is_robot_pair
    b = [world.bodies.index((str(k), int(i))) for k, i in zip(c.kind[rows], c.robot[rows])]
    np.testing.assert_allclose(sw[b, c.other[rows]], c.distance[rows], atol=1e-12)
    # a static world needs no times; the straight sweep is never above either end pose
    sw2 = world.swept_clearances(q, [[0.0, 0.0], [1.0, 0.5]])
    assert np.all(sw2 <= sw + 1e-12)
    moving = World(team3, mixed_geometry(3), [CylinderObstacle((3, 0), 0.3, 1.0, (0.1, 0))])
    with pytest.raises(GeometryError, match="times"):
        moving.swept_clearances(q, [[0.0, 0.0], [1.0, 0.0]])
    with pytest.raises(GeometryError, match="displacements"):
        world.swept_clearances(q, [1.0, 0.0])
    with pytest.raises(GeometryError, match="times"):
        world.swept_clearances(q, [[0.0, 0.0], [1.0, 0.0]], times=[0.0])
    with pytest.raises(GeometryError, match="mask"):
        world.swept_clearances(q, [[0.0, 0.0], [1.0, 0.0]], bodies=[True])


def _fd_check(f, x: np.ndarray, grad: np.ndarray, d0: np.ndarray) -> int:
    """Compare grad (P, n) with central differences of f; skip kinks (one-sided FD disagree)."""
    h = 1e-6
    checked = 0
    for j in range(x.size):
        e = np.zeros_like(x)
        e[j] = h
        dp, dm = f(x + e), f(x - e)
        fd = (dp - dm) / (2 * h)
        smooth = np.abs((dp - d0) - (d0 - dm)) / h < 1e-3
        np.testing.assert_allclose(grad[smooth, j], fd[smooth], atol=GRAD_TOL)
        checked += int(smooth.sum())
    return checked


def test_gradients_q_finite_differences(team3: Team) -> None:
    rng = np.random.default_rng(9)
    checked = 0
    for _ in range(12):
        world = World(team3, mixed_geometry(3), random_obstacles(rng, 6))
        q = random_q(rng, 3)
        c = world.clearances(q, gradients=True)
        checked += _fd_check(lambda x, w=world: w.clearances(x).distance, q, c.grad_q, c.distance)
    assert checked > 5000


def test_gradients_z_finite_differences(team3: Team) -> None:
    rng = np.random.default_rng(10)
    checked = 0
    for _ in range(8):
        world = World(team3, mixed_geometry(3), random_obstacles(rng, 6))
        model, z = ReducedModel.from_q(team3, random_q(rng, 3))
        c = world.clearances_z(z, model, gradients=True)
        assert c.grad_z is not None and c.grad_z.shape == (len(c), 2 + 3 * 3)
        checked += _fd_check(
            lambda x, w=world, m=model: w.clearances_z(x, m).distance, z, c.grad_z, c.distance
        )
    assert checked > 2000


def test_low_obstacle_only_platforms(team3: Team) -> None:
    """A hole-in-the-ground obstacle (0.1 m) under the whole formation: only platforms can hit it."""
    q = np.array([0, 0, 0, 0.3, 0.4, 1.2, 1.5, -1, 0.2, 0.3, -0.5, 1.8, 0.5, -0.2, 0.5])
    geo = TeamGeometry.uniform(3)
    low = World(team3, geo, [BoxObstacle((0.5, 1.0), (6.0, 6.0), 0.0, 0.1)])
    c = low.clearances(q)
    assert np.all(c.distance[c.kind == "platform"][~c.is_robot_pair[c.kind == "platform"]] < 0)
    arm = c.distance[(c.kind == "link1") | (c.kind == "link2")]
    np.testing.assert_allclose(arm, 0.6 - 0.05 - 0.1, atol=DIST_TOL)  # passing above
    assert c.distance[c.kind == "object"][0] == pytest.approx(0.5 - 0.1)
    tall = World(team3, geo, [BoxObstacle((0.5, 1.0), (6.0, 6.0), 0.0, 2.0)])
    ct = tall.clearances(q)
    assert np.all(ct.distance[~ct.is_robot_pair] < 0)  # everything penetrates a tall block


def test_time_to_contact_vs_stepping(team3: Team) -> None:
    rng = np.random.default_rng(12)
    for trial in range(6):
        obs = random_obstacles(rng, 4, spread=2.0)
        obs = [
            CylinderObstacle(
                (o.center[0] + 6.0, o.center[1]),
                o.radius,
                o.height,
                velocity=(-0.2 * (trial % 2), 0.05),
                bottom=o.bottom,
            )
            if isinstance(o, CylinderObstacle)
            else o
            for o in obs
        ]
        world = World(team3, mixed_geometry(3), obs)
        q = random_q(rng, 3, spread=0.6)
        q.reshape(3, 5)[:, 0] -= 4.0
        v = np.array([1.0, rng.uniform(-0.2, 0.2)])
        tol = 1e-4
        tc = world.time_to_contact(q, v, horizon=12.0, tol=tol)
        assert math.isfinite(tc)

        def gap(t: float, q=q, v=v, world=world) -> float:
            qt = q.reshape(3, 5).copy()
            qt[:, :2] += v * t
            c = world.clearances(qt.reshape(-1), t=t, cutoff=0.5)
            return float(np.min(c.distance[~c.is_robot_pair], initial=np.inf))

        # at tc the formation is within tol of contact, and stepping finds no contact before it
        assert -1e-9 <= gap(tc) <= tol + 1e-9
        steps = np.arange(0.0, tc, 4e-3)
        assert all(gap(t) > 0.0 for t in steps)


def test_time_to_contact_simple_cases(team3: Team) -> None:
    geo = TeamGeometry.uniform(3, object=None)
    q = np.array([0, 0, 0, 0.0, 0.0, 0, 3, 0, 0, 0, 0, -3, 0, 0, 0], dtype=float)
    # platform radius 0.35 at x=0 vs cylinder r=0.5 at x=10: contact after 9.15 m
    world = World(team3, geo, [CylinderObstacle((10.0, 0.0), 0.5, 0.2)])
    assert world.time_to_contact(q, (1.0, 0.0), tol=1e-9) == pytest.approx(9.15, abs=1e-6)
    assert world.time_to_contact(q, (-1.0, 0.0)) == math.inf
    assert world.time_to_contact(q, (0.5, 0.0), horizon=10.0) == math.inf
    # obstacle coming towards the formation at 1 m/s: half the time
    moving = World(team3, geo, [CylinderObstacle((10.0, 0.0), 0.5, 0.2, velocity=(-1.0, 0.0))])
    assert moving.time_to_contact(q, (1.0, 0.0), tol=1e-9) == pytest.approx(4.575, abs=1e-6)
    assert moving.obstacles[0].position_at(2.0) == (8.0, 0.0)
    # an obstacle floating above everything is never hit
    above = World(team3, geo, [CylinderObstacle((10.0, 0.0), 0.5, 1.0, bottom=2.0)])
    assert above.time_to_contact(q, (1.0, 0.0)) == math.inf


def test_moving_obstacle_clearance(team3: Team) -> None:
    geo = TeamGeometry.uniform(3)
    world = World(team3, geo, [CylinderObstacle((5.0, 0.0), 0.5, 1.0, velocity=(-1.0, 0.0))])
    q = np.array([0, 0, 0, 0.0, 0.0, 0, 3, 0, 0, 0, 0, -3, 0, 0, 0], dtype=float)
    d0 = world.clearances(q, t=0.0, cutoff=10.0).distance
    d2 = world.clearances(q, t=2.0, cutoff=10.0).distance
    c_full = world.clearances(q, t=2.0)
    assert c_full.distance[0] == pytest.approx(3.0 - 0.5 - 0.35)
    assert d2.min() < d0.min()


@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda: CylinderObstacle((0, 0), 0.0, 1.0), "radius"),
        (lambda: CylinderObstacle((0, 0), -1.0, 1.0), "radius"),
        (lambda: CylinderObstacle((0, 0), 1.0, 0.0), "height"),
        (lambda: CylinderObstacle((np.nan, 0), 1.0, 1.0), "finite"),
        (lambda: CylinderObstacle((0, 0), 1.0, 1.0, velocity=(np.inf, 0)), "velocity"),
        (lambda: BoxObstacle((0, 0), (1.0, 0.0), 0.0, 1.0), "size"),
        (lambda: BoxObstacle((0, 0), (1.0, 1.0), np.nan, 1.0), "yaw"),
        (lambda: PolygonObstacle([(0, 0), (1, 0), (1, 1), (0.9, 0.2)], 1.0), "convex"),
        (lambda: PolygonObstacle([(0, 0), (1, 0), (1, 0), (0, 1)], 1.0), "repeated"),
        (lambda: PolygonObstacle([(0, 0), (1, 0), (2, 0), (0, 1)], 1.0), "collinear"),
        (lambda: PolygonObstacle([(0, 0), (1, 0)], 1.0), ">= 3"),
        (
            lambda: PolygonObstacle(
                [(math.cos(a), math.sin(a)) for a in np.arange(5) * 4 * np.pi / 5], 1.0
            ),
            "self-intersecting",
        ),
        (lambda: PolygonObstacle([(0, 0), (1, 0), (0, np.nan)], 1.0), "finite"),
        (lambda: RobotGeometry(platform_radius=0.0), "platform_radius"),
        (lambda: RobotGeometry(link_radius=-0.1), "link_radius"),
        (lambda: RobotGeometry(platform_shape="sphere"), "platform_shape"),
        (lambda: ObjectGeometry(bottom=0.8, top=0.5), "top"),
        (lambda: ObjectGeometry(size=(0.0, 1.0)), "size"),
    ],
)
def test_degenerate_inputs(make, match: str) -> None:
    with pytest.raises(GeometryError, match=match):
        make()


def test_degenerate_world_inputs(team3: Team) -> None:
    with pytest.raises(GeometryError, match="robots"):
        World(team3, TeamGeometry.uniform(2), [])
    world = World(team3, TeamGeometry.uniform(3), [CylinderObstacle((0, 0), 1.0, 1.0)])
    q = np.zeros(15)
    q[4] = np.nan
    with pytest.raises(GeometryError, match="non-finite"):
        world.clearances(q)
    with pytest.raises(GeometryError, match="5N"):
        world.clearances(np.zeros(14))


def test_polygon_orientation_normalised() -> None:
    cw = PolygonObstacle([(0, 0), (0, 1), (1, 1), (1, 0)], 1.0)
    assert cw.vertices == ((1.0, 0.0), (1.0, 1.0), (0.0, 1.0), (0.0, 0.0))
    assert cw.top == 1.0 and cw.position_at(1.0) == (0.5, 0.5)


def test_empty_world(team3: Team) -> None:
    world = World(team3, TeamGeometry.uniform(3), [], platform_pairs=False)
    c = world.clearances(np.zeros(15), cutoff=1.0, gradients=True)
    assert len(c) == 0 and c.min == math.inf and c.grad_q.shape == (0, 15)
    with pytest.raises(ValueError):
        c.argmin()
    assert world.time_to_contact(np.zeros(15), (1.0, 0.0)) == math.inf
