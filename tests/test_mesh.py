"""Mesh obstacles (npd_mpc.geometry.mesh): python-fcl's distances cross-checked against the exact
analytic primitives and against independent references.

Tolerances (what the methods give, measured):
- a convex mesh that is an extruded polygon (box, faceted cylinder) is measured by the analytic
  routine: identical to the primitive (1e-12 m);
- FCL's own convex distance, bracketed by the exact support-gap lower bound and FCL's witness
  distance: width <= 2e-6 m (GJK's internal tolerance on curved bodies; 1e-12 on polytopes);
- a faceted cylinder (n facets, inscribed) against the cylinder: within the faceting error
  r (1 - cos(pi / n)), and never closer;
- non-convex meshes (FCL's BVH, GJK per triangle, lowered by the exact support gap): at most
  1e-6 m above and 3e-4 m below the union of the primitives.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from npd_mpc import Team
from npd_mpc.errors import GeometryError, ScenarioError
from npd_mpc.geometry import (
    BoxObstacle,
    CylinderObstacle,
    MeshObstacle,
    RobotGeometry,
    TeamGeometry,
    World,
)
from npd_mpc.geometry.analytic import prism_distance
from npd_mpc.geometry.shapes import rectangle

ROOT = Path(__file__).resolve().parents[1]
Q0 = np.array([[-1.5622, 0.2469, 0.0, 0.6, -1.0],
               [-1.9952, -0.5031, 0.0, 0.6, -1.0],
               [-1.1292, -0.5031, 0.0, 0.6, -1.0]]).ravel()


def prism_mesh(polygon: list[tuple[float, float]], z0: float, z1: float,
               fan: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and faces of a polygon (CCW) extruded over [z0, z1]; caps fanned from ``fan``."""
    k = len(polygon)
    v = np.array([(x, y, z) for z in (z0, z1) for x, y in polygon], dtype=float)
    faces = []
    for j in range(1, k - 1):
        a, b = (fan + j) % k, (fan + j + 1) % k
        faces += [(fan, b, a), (k + fan, k + a, k + b)]
    for i in range(k):
        j = (i + 1) % k
        faces += [(i, j, k + j), (i, k + j, k + i)]
    return v, np.array(faces)


def box_mesh(center, size, yaw, height) -> MeshObstacle:
    v, f = prism_mesh(rectangle(center, size[0], size[1], yaw), 0.0, height)
    return MeshObstacle(v, f)


def tilted_box(angle: float, center=(3.0, 0.0)) -> MeshObstacle:
    """A 1.0 x 0.6 x 0.4 box turned by ``angle`` about the x axis: a truly 3-D convex mesh."""
    v, f = prism_mesh(rectangle((0.0, 0.0), 1.0, 0.6, 0.0), -0.2, 0.2)
    c, s = math.cos(angle), math.sin(angle)
    v = v @ np.array([[1, 0, 0], [0, c, s], [0, -s, c]])
    return MeshObstacle.placed(v, f, center=center)


def random_poses(rng: np.random.Generator, n: int, spread: float = 2.5) -> list[np.ndarray]:
    out = []
    for _ in range(n):
        q = Q0.copy()
        q[0::5] += rng.uniform(1.5, 6.0)
        q[1::5] += rng.uniform(-spread, spread)
        q[2::5] += rng.uniform(-1.0, 1.0, 3)
        q[3::5] += rng.uniform(-0.5, 0.5, 3)
        out.append(q)
    return out


@pytest.fixture(scope="module")
def team() -> Team:
    return Team(link_lengths=[(1.0, 0.8)] * 3)


def mixed_geometry() -> TeamGeometry:
    return TeamGeometry(robots=(RobotGeometry(), RobotGeometry(platform_shape="box"),
                                RobotGeometry(link_shape="box")))


def test_box_mesh_equals_the_box_obstacle(team: Team) -> None:
    """An extruded convex mesh is its enclosing prism: the analytic routine, to 1e-12 m, with the
    same witness points and gradients."""
    rng = np.random.default_rng(0)
    mesh = box_mesh((3.0, 0.5), (1.0, 0.6), 0.3, 0.4)
    assert mesh.parts[0].convex and mesh.parts[0].extruded
    box = BoxObstacle(center=(3.0, 0.5), size=(1.0, 0.6), yaw=0.3, height=0.4)
    wm, wb = (World(team, mixed_geometry(), [o]) for o in (mesh, box))
    for q in random_poses(rng, 40):
        cm, cb = wm.clearances(q, gradients=True), wb.clearances(q, gradients=True)
        np.testing.assert_allclose(cm.distance, cb.distance, atol=1e-12)
        np.testing.assert_allclose(cm.grad_q, cb.grad_q, atol=1e-12)
        assert wm.min_clearance(q) == pytest.approx(wb.min_clearance(q), abs=1e-12)


def _on_surface(mesh: MeshObstacle, body: tuple, d: float, upper: float) -> None:
    """FCL's bracket: lower <= upper and the gap is GJK's tolerance at most."""
    assert d <= upper + 1e-12
    assert upper - d <= 2e-6, (d, upper)


def test_fcl_convex_distance_is_bracketed_on_a_box_mesh(team: Team) -> None:
    """FCL's own convex distance (forced, bracket): lower bound within 2e-6 m of FCL's witness
    distance, and the analytic box distance lies in the bracket."""
    rng = np.random.default_rng(1)
    mesh = box_mesh((3.0, 0.5), (1.0, 0.6), 0.3, 0.4)
    box = BoxObstacle(center=(3.0, 0.5), size=(1.0, 0.6), yaw=0.3, height=0.4)
    world = World(team, mixed_geometry(), [box])
    hull = world.obstacle_prisms()[0]
    checked = 0
    for q in random_poses(rng, 15):
        for body in world.body_prisms(q):
            exact = prism_distance(*body, *hull)[0]
            lower, upper = mesh.bracket(body)
            assert lower <= exact + 1e-9
            if exact > 1e-3:
                assert upper >= exact - 1e-9
                assert upper - lower <= 2e-6, (exact, lower, upper)
                checked += 1
    assert checked > 50


def test_faceted_cylinder_within_its_faceting_error(team: Team) -> None:
    n, r = 96, 0.4
    poly = [(2.0 + r * math.cos(2 * math.pi * k / n), 0.3 + r * math.sin(2 * math.pi * k / n))
            for k in range(n)]
    v, f = prism_mesh(poly, 0.0, 0.5)
    mesh = MeshObstacle(v, f)
    cyl = CylinderObstacle(center=(2.0, 0.3), radius=r, height=0.5)
    facet = r * (1 - math.cos(math.pi / n))
    wm, wc = (World(team, mixed_geometry(), [o]) for o in (mesh, cyl))
    for q in random_poses(np.random.default_rng(2), 30):
        dm, dc = wm.clearances(q).distance, wc.clearances(q).distance
        assert np.all(dm >= dc - 1e-9)  # the inscribed mesh is inside the cylinder
        assert np.all(dm - dc <= facet + 1e-9), (dm - dc).max()


def _polytope_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Independent reference: distance of two disjoint convex hulls by a QP over convex weights
    (SLSQP), for polytope bodies."""
    from scipy.optimize import minimize

    na, nb = len(a), len(b)

    def f(w: np.ndarray) -> float:
        d = w[:na] @ a - w[na:] @ b
        return float(d @ d)

    def g(w: np.ndarray) -> np.ndarray:
        d = w[:na] @ a - w[na:] @ b
        return np.concatenate([2 * a @ d, -2 * b @ d])

    cons = [{"type": "eq", "fun": lambda w: w[:na].sum() - 1, "jac": lambda w: np.r_[np.ones(na), np.zeros(nb)]},
            {"type": "eq", "fun": lambda w: w[na:].sum() - 1, "jac": lambda w: np.r_[np.zeros(na), np.ones(nb)]}]
    w0 = np.r_[np.full(na, 1 / na), np.full(nb, 1 / nb)]
    res = minimize(f, w0, jac=g, bounds=[(0, 1)] * (na + nb), constraints=cons, method="SLSQP",
                   options={"ftol": 1e-16, "maxiter": 500})
    return math.sqrt(max(res.fun, 0.0))


def _body_points(body: tuple) -> np.ndarray:
    core, r2, z0, z1, s3 = body
    assert r2 == 0.0 and s3 == 0.0
    return np.array([(x, y, z) for z in (z0, z1) for x, y in core])


def test_tilted_box_against_an_independent_qp(team: Team) -> None:
    """A truly 3-D convex mesh (FCL path) against a QP reference, for box platforms and box
    links (polytopes): 1e-6 m; curved bodies: FCL's bracket (2e-6 m) with a rigorous lower
    bound."""
    mesh = tilted_box(0.5)
    assert mesh.convex and not mesh.parts[0].extruded
    geo = TeamGeometry(robots=(RobotGeometry(platform_shape="box", link_shape="box"),) * 3)
    world = World(team, geo, [mesh])
    verts = mesh.vertices
    compared = 0
    for q in random_poses(np.random.default_rng(3), 12, spread=1.5):
        for b, body in enumerate(world.body_prisms(q)):
            d = mesh.distance(body)[0]
            if world.bodies[b][0] == "object":
                lower, upper = mesh.bracket(body)
                assert lower == pytest.approx(d, abs=1e-12)
                if d > 1e-3:
                    assert upper - d <= 2e-6
                continue
            if d > 1e-3:
                ref = _polytope_distance(_body_points(body), verts)
                assert d == pytest.approx(ref, abs=1e-6), (world.bodies[b], d, ref)
                compared += 1
    assert compared > 20


def l_shape() -> MeshObstacle:
    """A non-convex L (union of [0,2]x[0,1] and [0,1]x[0,2], 0.45 m high) as one closed mesh."""
    poly = [(0.0, 0.0), (2.0, 0.0), (2.0, 1.0), (1.0, 1.0), (1.0, 2.0), (0.0, 2.0)]
    v, f = prism_mesh(poly, 0.0, 0.45, fan=3)  # fanned from the reflex corner
    return MeshObstacle.placed(v, f, center=(4.0, 0.0))


def test_non_convex_mesh_matches_the_union_of_its_boxes(team: Team) -> None:
    mesh = l_shape()
    assert not mesh.convex and mesh.parts[0].closed
    boxes = [BoxObstacle(center=(4.0, -0.5), size=(2.0, 1.0), height=0.45),
             BoxObstacle(center=(3.5, 0.5), size=(1.0, 1.0), height=0.45)]  # the same L
    wm = World(team, mixed_geometry(), [mesh], platform_pairs=False)
    wb = World(team, mixed_geometry(), boxes, platform_pairs=False)
    clear = inside = 0
    for q in random_poses(np.random.default_rng(4), 40, spread=2.0):
        dm = wm.clearances(q).distance
        db = wb.clearances(q).distance.reshape(-1, 2).min(axis=1)
        for a, b in zip(dm, db):
            if b > 1e-3:
                assert -3e-4 <= a - b <= 1e-6, (a, b)
                clear += 1
            elif b < -1e-3:
                assert a < 0.0  # penetration: the sign is exact (the depth an estimate)
                inside += 1
    assert clear > 100 and inside > 0


def test_a_body_wholly_inside_a_closed_mesh_is_penetrating() -> None:
    mesh = l_shape()  # the L covers [3, 5] x [-1, 0] at z in [0, 0.45]
    small = ([(4.0, -0.5)], 0.1, 0.1, 0.3, 0.0)  # a cylinder inside, touching no face
    assert mesh.distance(small)[0] < 0.0
    outside = ([(4.0, 1.5)], 0.1, 0.1, 0.3, 0.0)  # in the notch of the L: outside
    assert 0.4 - 3e-4 <= mesh.distance(outside)[0] <= 0.4 + 1e-6


def test_mesh_gradients_match_finite_differences(team: Team) -> None:
    world = World(team, mixed_geometry(), [tilted_box(0.4, center=(2.2, 0.2))], platform_pairs=False)
    q = Q0 + np.tile([0.6, 0.0, 0.0, 0.0, 0.0], 3)
    res = world.clearances(q, gradients=True, cutoff=1.5)
    assert len(res) > 0
    h = 1e-6
    for k in range(len(res)):
        fd = np.zeros(q.size)
        for j in range(q.size):
            dq = np.zeros(q.size)
            dq[j] = h
            up = world.clearances(q + dq, cutoff=3.0)
            dn = world.clearances(q - dq, cutoff=3.0)
            row = [(c.robot == res.robot[k]) & (c.kind == res.kind[k]) for c in (up, dn)]
            fd[j] = (up.distance[row[0]][0] - dn.distance[row[1]][0]) / (2 * h)
        np.testing.assert_allclose(res.grad_q[k], fd, atol=2e-3)


def test_swept_and_time_to_contact_match_the_primitive(team: Team) -> None:
    """Swept clearances (Lipschitz refinement, 1e-4 m) and time to contact (conservative
    advancement, tol 1e-4 m at 1 m/s) of a box mesh against the box obstacle, never above the
    exact values."""
    mesh = box_mesh((6.0, 1.6), (1.0, 0.6), 0.3, 0.4)
    box = BoxObstacle(center=(6.0, 1.6), size=(1.0, 0.6), yaw=0.3, height=0.4)
    wm, wb = (World(team, mixed_geometry(), [o]) for o in (mesh, box))
    disp = [[0.0, 0.0], [4.0, 0.5], [9.0, 0.5]]
    sm, sb = wm.swept_clearances(Q0, disp), wb.swept_clearances(Q0, disp)
    clear = sb > 0
    assert np.all(sm[clear] <= sb[clear] + 1e-12)
    assert np.all(sb[clear] - sm[clear] <= 1e-4)
    assert np.all(sm[~clear] < 0)
    tm, tb = wm.time_to_contact(Q0, [1.0, 0.2]), wb.time_to_contact(Q0, [1.0, 0.2])
    assert math.isfinite(tb)
    assert tb - 1e-3 <= tm <= tb + 1e-12


def test_a_moving_mesh_is_the_static_mesh_shifted(team: Team) -> None:
    v, f = tilted_box(0.3).vertices, tilted_box(0.3).faces
    moving = MeshObstacle(v, f, velocity=(-0.5, 0.1))
    shifted = MeshObstacle(v + np.array([-1.0, 0.2, 0.0]), f)
    wm, ws = World(team, mixed_geometry(), [moving]), World(team, mixed_geometry(), [shifted])
    q = Q0 + np.tile([1.0, 0.0, 0.0, 0.0, 0.0], 3)
    np.testing.assert_allclose(wm.clearances(q, t=2.0).distance, ws.clearances(q).distance,
                               atol=1e-12)


def test_bad_meshes_are_one_line_errors() -> None:
    v, f = prism_mesh(rectangle((0, 0), 1, 1, 0), 0.0, 1.0)
    with pytest.raises(GeometryError, match="outside 0..7"):
        MeshObstacle(v, f + 1)
    with pytest.raises(GeometryError, match="flat in z"):
        MeshObstacle.placed(v * np.array([1, 1, 0]), f)
    with pytest.raises(GeometryError, match="not found"):
        MeshObstacle.from_file("no/such/file.stl", center=(0, 0))


def test_mesh_scenario_loads_relative_paths_and_runs(tmp_path: Path) -> None:
    pytest.importorskip("trimesh")
    from npd_mpc.run import run_scenario
    from npd_mpc.scenario import load_scenario

    (tmp_path / "meshes").mkdir()
    (tmp_path / "meshes" / "rock.stl").write_bytes((ROOT / "scenarios" / "rock.stl").read_bytes())
    text = (ROOT / "scenarios" / "mesh-rock.toml").read_text()
    (tmp_path / "s.toml").write_text(text.replace('"rock.stl"', '"meshes/rock.stl"'))
    sc = load_scenario(tmp_path / "s.toml")
    world = sc.build_world()
    rock = world.obstacles[0]
    assert isinstance(rock, MeshObstacle) and rock.convex
    assert rock.height == pytest.approx(0.12) and rock.bottom == 0.0
    assert rock.position_at() == pytest.approx((8.0, 0.25), abs=0.05)
    out = run_scenario(sc.model_copy(update={"duration": 9.0}))
    assert out.metrics["success"] and out.metrics["min_clearance"] > 0.0
    (tmp_path / "bad.toml").write_text(text.replace('"rock.stl"', '"missing.stl"'))
    with pytest.raises(ScenarioError, match=r"obstacles\[0\]: mesh file .*missing.stl not found"):
        load_scenario(tmp_path / "bad.toml")


@pytest.mark.parametrize("convex", [True, False], ids=["convex", "non-convex"])
@pytest.mark.parametrize("body", [([(0.0, 0.0)], 0.35, 0.0, 0.3, 0.0),  # a cylinder platform
                                  ([(0.0, 0.0), (1.0, 0.3)], 0.0, 0.6, 0.6, 0.05)],  # a capsule
                         ids=["cylinder", "capsule"])
def test_mesh_swept_distance_bounds_dense_samples(convex: bool, body: tuple) -> None:
    """The swept distance is never above any pose's distance along the motion (up to the BVH
    distance's own scatter, 5e-6 m, for the non-convex mesh) and close below the densest
    samples: convex, 1e-5 m (the golden-section bracket and the evaluations' accuracy);
    non-convex, the branch and bound's 1e-4 m plus the samples' spacing (2 mm: 1 mm)."""
    mesh = tilted_box(0.5, center=(2.0, 0.9)) if convex else l_shape()
    segs = [((0.0, 0.0), (2.0, 0.2)), ((2.0, 0.2), (5.0, -0.3))]
    got = mesh.swept_distance(body, segs)
    samples = []
    for a, b in segs:
        for u in np.linspace(0.0, 1.0, 1500):
            p = (a[0] + u * (b[0] - a[0]), a[1] + u * (b[1] - a[1]))
            samples.append(mesh.distance(body, shift=(-p[0], -p[1]))[0])
    lowest = min(samples)
    assert got <= lowest + (1e-9 if convex else 5e-6)
    assert got >= lowest - (1e-5 if convex else 1e-3 + 1e-4)
    # a finite cutoff: the same verdict against it
    for cut in (lowest - 0.05, lowest + 0.05):
        assert (mesh.swept_distance(body, segs, cutoff=cut) >= cut) == (got >= cut)


def test_time_to_contact_with_a_3d_mesh_is_not_late(team: Team) -> None:
    mesh = tilted_box(0.5, center=(4.0, 0.0))
    world = World(team, mixed_geometry(), [mesh], platform_pairs=False)
    v = np.array([1.0, 0.0])
    tc = world.time_to_contact(Q0, v, tol=1e-4)
    assert math.isfinite(tc)
    shifted = lambda s: Q0 + np.tile([s * v[0], s * v[1], 0.0, 0.0, 0.0], 3)  # noqa: E731
    assert world.min_clearance(shifted(tc)) <= 1e-4 + 1e-9
    assert all(world.min_clearance(shifted(s)) > 0.0 for s in np.linspace(0.0, tc - 1e-3, 40))


def test_packaged_mesh_files_match_the_top_level_ones() -> None:
    packaged = {p.name: p.read_bytes()
                for p in (ROOT / "src" / "npd_mpc" / "scenarios").glob("*.stl")}
    top = {p.name: p.read_bytes() for p in (ROOT / "scenarios").glob("*.stl")}
    assert packaged == top and "rock.stl" in top


def test_simulator_minimum_mode_is_exact_with_a_mesh(team: Team) -> None:
    """The simulator's compiled per-step bound uses the mesh's enclosing prism: the minimum
    clearance of the cheap mode equals the every-step one."""
    from npd_mpc import ConstantInput, simulate

    world = World(team, mixed_geometry(), [tilted_box(0.5, center=(4.0, 1.2))])
    u = ConstantInput([1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    runs = [simulate(team, Q0, u, 6.0, world=world, clearance=mode)
            for mode in ("every_step", "minimum")]
    assert math.isfinite(runs[0].min_clearance)
    assert runs[1].min_clearance == pytest.approx(runs[0].min_clearance, abs=1e-12)


def test_a_rotated_mesh_scenario_rotates_the_mesh() -> None:
    pytest.importorskip("trimesh")
    from npd_mpc.scenario import load_scenario, rotate_scenario

    sc = load_scenario("mesh-rock")
    angle = 0.7
    rot = rotate_scenario(sc, angle)
    a = sc.build_world().obstacles[0].vertices
    b = rot.build_world().obstacles[0].vertices
    c, s = math.cos(angle), math.sin(angle)
    expected = np.column_stack([a[:, :2] @ np.array([[c, s], [-s, c]]), a[:, 2]])
    np.testing.assert_allclose(b, expected, atol=1e-12)
