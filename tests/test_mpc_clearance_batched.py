"""The batched clearance rows (one mapped CasADi call and one array bound test for all stage
points) give the rows of the per-point algorithm they replace.

The reference below is that per-point algorithm, written out: per stage point the bounding-circle
test, ``World.clearances_z`` with gradients, the analytic platform discs evaluated point by point,
the K nearest rows, and the midpoint rows from the two adjacent stage points. Values agree to
1e-12 m (the two paths differ only in the summation order of dot products).
"""

from __future__ import annotations

import numpy as np
import pytest

from npd_mpc import ReducedModel, Team
from npd_mpc.geometry import BoxObstacle, CylinderObstacle, RobotGeometry, TeamGeometry, World
from npd_mpc.mpc.clearance import ClearanceModel, pair_label

Q0 = np.array(
    [[-1.5622, 0.2469, 0.0, 0.6, -1.0], [-1.9952, -0.5031, 0.0, 0.6, -1.0],
     [-1.1292, -0.5031, 0.0, 0.6, -1.0]]
).ravel()


def _setup(moving: bool):
    team = Team([(1.0, 0.8)] * 3)
    model, z0 = ReducedModel.from_q(team, Q0)
    vel = (-1.0, 0.5) if moving else (0.0, 0.0)
    obstacles = [
        CylinderObstacle(center=(0.8, 0.6), radius=0.3, height=2.0, velocity=vel),  # tall
        BoxObstacle(center=(-1.0, -1.6), size=(0.6, 0.4), yaw=0.3, height=0.2),  # low
        CylinderObstacle(center=(6.0, 6.0), radius=0.2, height=2.0),  # far from everything
    ]
    world = World(team, TeamGeometry.uniform(3, RobotGeometry()), obstacles)
    return team, model, z0, world


def _path(z0: np.ndarray, h: int, seed: int) -> np.ndarray:
    """A wandering trajectory (H+1, n_z) that passes near and away from the obstacles."""
    rng = np.random.default_rng(seed)
    zz = np.tile(z0, (h + 1, 1))
    zz[:, 0] += np.linspace(0.0, 3.0, h + 1)
    zz[:, 1] += 0.4 * np.sin(np.linspace(0.0, 3.0, h + 1))
    zz[1:, 2:] += 0.05 * rng.standard_normal((h, zz.shape[1] - 2))
    return zz


def _near_reference(cm: ClearanceModel, z: np.ndarray, t: float) -> bool:
    """The per-point bound test: False when no body's circle comes within the cut-off of any
    obstacle's, or only vertically separated by more than the margin."""
    q = cm.model.num["q_of_z"](z)
    for cx, cy, ro, ob, ot in cm._obstacle_circles(t):
        for i, rb, zb, zt in cm._bodies:
            if max(zb - ot, ob - zt) > cm.margin:
                continue
            px, py = (z[0], z[1]) if i < 0 else (q[5 * i], q[5 * i + 1])
            if np.hypot(px - cx, py - cy) - ro - rb < cm.cutoff:
                return True
    return False


def _reference_rows(cm: ClearanceModel, zz: np.ndarray, t0: float, step: float):
    """The per-point algorithm: (distance, grad, active, labels) of every row block."""
    h, nz, kp = zz.shape[0] - 1, zz.shape[1], cm.k_pairs
    r = cm.rows_per_stage
    dist, grad = np.full((h, r), np.inf), np.zeros((h, r, nz))
    active = np.zeros((h, r), dtype=bool)
    labels: list[list[str]] = [[] for _ in range(h)]
    fn, pairs = cm._disc_pairs
    p = len(pairs)
    cands = []
    for k in range(h):
        z, t = zz[k + 1], t0 + (k + 1) * step
        c, g, lab = [], [], []
        if _near_reference(cm, z, t):
            res = cm._obstacle_world.clearances_z(z, cm.model, t=t, cutoff=cm.cutoff,
                                                  gradients=True)
            for j in range(len(res)):
                if np.linalg.norm(res.grad_z[j]) > 1e-12:
                    c.append(res.distance[j] - res.grad_z[j] @ z)
                    g.append(res.grad_z[j])
                    lab.append(pair_label(str(res.kind[j]), int(res.robot[j]),
                                          int(res.other[j]), bool(res.is_robot_pair[j])))
        out = np.asarray(fn(z))
        dd, gg = out[:p], out[p:].reshape(nz, p).T
        for j in np.flatnonzero(dd < cm.cutoff):
            c.append(dd[j] - gg[j] @ z)
            g.append(gg[j])
            lab.append(f"platform{pairs[j][0]}-platform{pairs[j][1]}")
        cands.append((c, g, lab))

    def fill(k, col, cand, z, suffix=""):
        c, g, lab = cand
        if not c:
            return
        c, g = np.asarray(c), np.asarray(g)
        d = c + g @ z
        order = np.argsort(d, kind="stable")[:kp]
        m = order.size
        dist[k, col: col + m], grad[k, col: col + m] = d[order], g[order]
        active[k, col: col + m] = True
        labels[k] += [lab[j] + suffix for j in order]

    for k in range(h):
        fill(k, 0, cands[k], zz[k + 1])
    for k in range(h):
        prev = cands[k - 1] if k > 0 else ([], [], [])
        cur = cands[k]
        fill(k, kp, (prev[0] + cur[0], prev[1] + cur[1], prev[2] + cur[2]),
             0.5 * (zz[k] + zz[k + 1]), "@mid")
    return dist, grad, active, labels


@pytest.mark.parametrize("moving", [False, True])
@pytest.mark.parametrize("seed", [0, 1])
def test_batched_rows_equal_the_per_point_algorithm(moving: bool, seed: int) -> None:
    _, model, z0, world = _setup(moving)
    cm = ClearanceModel(world, model, k_pairs=12, cutoff=0.8, midpoints=True, margin=0.02)
    zz = _path(z0, 12, seed)
    rows = cm.rows(zz, 0.35 + 0.1 * np.arange(1, len(zz)))
    dist, grad, active, labels = _reference_rows(cm, zz, 0.35, 0.1)
    assert np.array_equal(rows.active, active)
    assert rows.labels == labels
    assert np.allclose(rows.distance[active], dist[active], rtol=0.0, atol=1e-12)
    assert np.allclose(rows.grad, grad, rtol=0.0, atol=1e-12)
    # the path meets obstacles (obstacle rows), and rows are padded where fewer pairs are near
    assert any("obstacle" in lab for stage in labels for lab in stage)
    assert cm.evaluations > 0 and not active.all()


@pytest.mark.parametrize("moving", [False, True])
def test_array_bound_test_equals_the_per_point_one(moving: bool) -> None:
    _, model, z0, world = _setup(moving)
    cm = ClearanceModel(world, model, k_pairs=4, cutoff=0.5, margin=0.02)
    rng = np.random.default_rng(5)
    pts = z0 + np.concatenate([rng.uniform(-3.0, 3.0, (60, 2)),
                               0.3 * rng.standard_normal((60, model.n_z - 2))], axis=1)
    times = rng.uniform(0.0, 2.0, 60)
    qq = np.array([model.q_from_z(z) for z in pts])
    got = cm._near_all(pts, qq, times)
    want = np.array([_near_reference(cm, z, float(t)) for z, t in zip(pts, times)])
    assert np.array_equal(got, want)
    assert want.any() and not want.all()


def test_mapped_platform_discs_equal_one_point_at_a_time() -> None:
    _, model, z0, world = _setup(False)
    cm = ClearanceModel(world, model, k_pairs=4, cutoff=0.8)
    zz = _path(z0, 7, 2)
    d, g, pairs = cm.disc_pair_rows(zz)
    fn, _ = cm._disc_pairs
    p, nz = len(pairs), model.n_z
    for k, z in enumerate(zz):
        out = np.asarray(fn(z))
        assert np.array_equal(d[k], out[:p])
        assert np.array_equal(g[k], out[p:].reshape(nz, p).T)
    assert np.any(np.abs(g) > 0)
