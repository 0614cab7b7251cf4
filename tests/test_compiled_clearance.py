"""The compiled narrow phase and MPC rows (numba, ``npd_mpc.geometry.compiled``) against the
scalar code they replace.

- ``compiled.prism_distance`` vs ``analytic.prism_distance`` (itself checked against shapely and
  closed forms in test_geometry.py) on random rounded prisms of every core class (point, segment,
  3..7-gons) with discs, height intervals and balls, apart, touching and penetrating: distances,
  witness points and normals to 1e-9 m (the two differ only in the rounding of ``hypot``).
- ``ClearanceModel.rows`` with the compiled path vs the world's per-pair path (``narrow_phase=
  "pairs"``) on random worlds: every obstacle shape, cylinder and box platforms, capsule and box
  links, cylinder / box / no object, moving obstacles, with and without platform pairs and
  midpoints, over several calls (so reused rows are compared too): the same rows in the same
  order (active mask, labels), distances, gradients and constants to 1e-9.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from npd_mpc import ReducedModel, Team
from npd_mpc.geometry import (
    BoxObstacle,
    CylinderObstacle,
    ObjectGeometry,
    PolygonObstacle,
    RobotGeometry,
    TeamGeometry,
    World,
    compiled,
)
from npd_mpc.geometry.analytic import convex_hull, prism_distance
from npd_mpc.geometry.arrays import WorldArrays
from npd_mpc.mpc.clearance import ClearanceModel

TOL = 1e-9


def _polygon(rng: np.random.Generator, c: np.ndarray, r: float, k: int) -> list:
    """A random convex CCW polygon with exactly k >= 3 vertices (hull of points on a circle)."""
    while True:
        ang = np.sort(rng.uniform(0.0, 2 * math.pi, k))
        pts = [tuple(c + r * rng.uniform(0.5, 1.0) * np.array([math.cos(a), math.sin(a)]))
               for a in ang]
        hull = convex_hull(pts)
        if len(hull) == k:
            return hull


def _prism(rng: np.random.Generator, kind: int) -> tuple:
    c = rng.uniform(-1.0, 1.0, 2)
    if kind == 1:
        core = [tuple(c)]
    elif kind == 2:
        d = rng.uniform(-0.8, 0.8, 2)
        core = [tuple(c), tuple(c + d)]
    else:
        core = _polygon(rng, c, float(rng.uniform(0.2, 0.9)), kind)
    r = float(rng.choice([0.0, rng.uniform(0.05, 0.5)]))
    z0 = float(rng.uniform(0.0, 1.0))
    z1 = z0 + float(rng.choice([0.0, rng.uniform(0.05, 1.0)]))
    s = float(rng.choice([0.0, 0.0, rng.uniform(0.02, 0.1)]))
    return core, r, z0, z1, s


def _as_arrays(p: tuple) -> tuple:
    core, r, z0, z1, s = p
    return np.asarray(core, dtype=float).reshape(-1, 2), len(core), r, z0, z1, s


@pytest.mark.parametrize("ka", [1, 2, 3, 4, 6])
def test_prism_distance_equals_the_scalar_code(ka: int) -> None:
    rng = np.random.default_rng(ka)
    out = np.zeros(10)
    n_pen = n_vertical = 0
    for trial in range(600):
        a = _prism(rng, ka)
        b = _prism(rng, int(rng.choice([1, 2, 3, 4, 5, 7])))
        if trial % 7 == 0:  # b on the same core as a: full overlap (the penetration paths)
            b = ([(x + 0.0, y + 0.0) for x, y in a[0]],) + b[1:]
        d, pa, pb, n = prism_distance(*a, *b)
        compiled.prism_distance(*_as_arrays(a), *_as_arrays(b), out, True)
        assert out[0] == pytest.approx(d, abs=TOL)
        np.testing.assert_allclose(out[1:4], pa, atol=TOL)
        np.testing.assert_allclose(out[4:7], pb, atol=TOL)
        np.testing.assert_allclose(out[7:10], n, atol=TOL)
        n_pen += d < 0
        n_vertical += n[0] == 0.0 and n[1] == 0.0
    assert n_pen > 20 and n_vertical > 5  # penetrations and vertical normals were covered


def _world(rng: np.random.Generator, n: int, platform_pairs: bool, obj: str) -> World:
    team = Team(link_lengths=rng.uniform(0.6, 1.2, (n, 2)))
    robots = [RobotGeometry(),
              RobotGeometry(platform_shape="box", link_shape="box", platform_size=(0.8, 0.5)),
              RobotGeometry(platform_radius=0.3, arm_height=0.7, link_radius=0.04)]
    geo = TeamGeometry(
        tuple(robots[int(rng.integers(0, 3))] for _ in range(n)),
        None if obj == "none" else (ObjectGeometry() if obj == "cylinder" else
                                    ObjectGeometry(shape="box", size=(0.7, 0.5), yaw=0.4)))
    obs: list = []
    for k in range(9):
        c = tuple(rng.uniform(-1.0, 4.0, 2))
        h = float(rng.choice([0.2, 1.5]))
        v = tuple(rng.uniform(-0.6, 0.6, 2)) if k % 4 == 3 else (0.0, 0.0)
        if k % 3 == 0:
            obs.append(CylinderObstacle(c, float(rng.uniform(0.1, 0.5)), h, velocity=v))
        elif k % 3 == 1:
            obs.append(BoxObstacle(c, tuple(rng.uniform(0.2, 1.0, 2)), float(rng.uniform(-3, 3)),
                                   h, velocity=v))
        else:
            obs.append(PolygonObstacle(_polygon(rng, np.array(c), 0.5, int(rng.integers(3, 7))),
                                       h, velocity=v, bottom=float(rng.choice([0.0, 0.4]))))
    return World(team, geo, obs, platform_pairs=platform_pairs)


def _trajectory(rng: np.random.Generator, z0: np.ndarray, h: int) -> np.ndarray:
    zz = np.tile(z0, (h + 1, 1))
    zz[:, 0] += np.linspace(0.0, 3.5, h + 1)
    zz[:, 1] += 0.6 * np.sin(np.linspace(0.0, 3.0, h + 1) + rng.uniform(0, 6))
    zz[1:, 2:] += 0.1 * rng.standard_normal((h, zz.shape[1] - 2))
    return zz


def _assert_same_rows(a, b, kp: int) -> int:
    """The rows of a and b agree: per block, the same labels in the same order with distances,
    gradients and constants within TOL, except that rows of exactly tied distance (e.g. both
    links of an arm nearest at their shared elbow: the same constraint twice) may come in either
    order, or either one be the K-th row kept. Returns the number of active rows."""
    for k in range(a.active.shape[0]):
        start = 0
        for half in range(a.active.shape[1] // kp):
            cols = np.flatnonzero(a.active[k, half * kp : (half + 1) * kp]) + half * kp
            la = a.labels[k][start : start + cols.size]
            lb = b.labels[k][start : start + cols.size]
            start += cols.size
            np.testing.assert_allclose(a.distance[k, cols], b.distance[k, cols], rtol=0, atol=TOL)
            for j, col in enumerate(cols):
                # (a pair appears twice in a midpoint block: from both adjacent stage points)
                twin = [c for i, c in enumerate(cols) if lb[i] == la[j]
                        and abs(b.distance[k, c] - a.distance[k, col]) <= TOL]
                other = col if la[j] == lb[j] or not twin else twin[0]
                np.testing.assert_allclose(a.grad[k, col], b.grad[k, other], rtol=0, atol=TOL)
                np.testing.assert_allclose(a.offset[k, col], b.offset[k, other], rtol=0, atol=TOL)
        assert start == len(a.labels[k]) == len(b.labels[k])
    return int(a.active.sum())


@pytest.mark.parametrize("seed", range(6))
def test_compiled_rows_equal_the_per_pair_path(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    n = 2 + seed % 3
    world = _world(rng, n, platform_pairs=seed % 2 == 0,
                   obj=("cylinder", "box", "none")[seed % 3])
    q0 = np.zeros((n, 5))
    ang = 2 * math.pi * np.arange(n) / n
    q0[:, 0], q0[:, 1] = 1.4 * np.cos(ang) - 0.9, 1.4 * np.sin(ang)
    q0[:, 2] = ang + math.pi
    q0[:, 3], q0[:, 4] = 0.5, -0.9
    model, z0 = ReducedModel.from_q(world.team, q0.ravel())
    kw = dict(k_pairs=6, cutoff=0.8, robot_pairs=seed % 4 != 1, midpoints=seed % 3 != 2,
              margin=0.02, refresh=3, fresh_stages=2, reuse_radius=0.05)
    fast = ClearanceModel(world, model, **kw)
    ref = ClearanceModel(world, model, narrow_phase="pairs", **kw)
    assert fast._arrays is not None and ref._arrays is None
    h = 12
    zz = _trajectory(rng, z0, h)
    n_rows = 0
    for call in range(4):
        times = 0.2 * call + 0.1 * np.arange(1, h + 1)
        if call:  # the next plan: shifted a little (some rows are reused, some are not)
            zz = zz + 0.03 * rng.standard_normal(zz.shape) * (call % 2)
        a, b = fast.rows(zz, times), ref.rows(zz, times)
        assert np.array_equal(a.active, b.active)
        n_rows += _assert_same_rows(a, b, fast.k_pairs)
    assert n_rows > 20 and fast.reused == ref.reused


def test_body_cores_as_casadi_expressions_are_the_worlds() -> None:
    """WorldArrays.body_expr (what the MPC evaluates for every stage point) gives the cores and
    kinematics of World.body_prisms at random configurations (box / cylinder bodies)."""
    rng = np.random.default_rng(7)
    world = _world(rng, 3, platform_pairs=True, obj="box")
    arrays = WorldArrays(world)
    qq = rng.uniform(-2.0, 2.0, (5, 15))
    cores, kin, _ = arrays.evaluate_bodies(qq)
    for m, q in enumerate(qq):
        for b, (core, *_rest) in enumerate(world.body_prisms(q)):
            np.testing.assert_allclose(cores[m, b, : len(core)], np.asarray(core), atol=1e-12)
            assert arrays.count[b] == len(core)
        kw = world._kinematics(q)
        np.testing.assert_allclose(kin[m], [[k[0], k[1], k[2]] for k in kw], atol=1e-12)
