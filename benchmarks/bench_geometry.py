"""Benchmark of npd_mpc.geometry: one clearance evaluation of a 3-robot team (issue #3).

Run: ``python benchmarks/bench_geometry.py`` (prints the machine and a table in microseconds).

The team holds an object in a symmetric grasp at the centre of a 20 m x 20 m field of random
cylinders, boxes and convex polygons (tall and low). Each figure is the best of 5 repeats of the
mean over a batch of random configurations near the centre (so pairs, cut-offs and the broad phase
see varied poses). "full" = every pair (no broad phase); "cutoff" = only pairs closer than the cut-off
(FCL AABB tree + bounding-circle mid phase).
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np

from npd_mpc.geometry import (
    BoxObstacle,
    CylinderObstacle,
    PolygonObstacle,
    TeamGeometry,
    World,
)
from npd_mpc.reduced import ReducedModel
from npd_mpc.team import Team


def grasp_q(team: Team, radius: float = 1.6) -> np.ndarray:
    """Robots on a circle facing the centre, elbows bent, end-effectors near the centre."""
    q = []
    for i in range(team.n_robots):
        th = 2 * np.pi * i / team.n_robots
        q += [radius * np.cos(th), radius * np.sin(th), th + np.pi, 0.5, -1.0]
    return np.array(q)


def field(rng: np.random.Generator, m: int, half: float = 10.0) -> list:
    obs = []
    for k in range(m):
        c = tuple(rng.uniform(-half, half, 2))
        h = float(rng.choice([0.1, 1.5]))
        if k % 3 == 0:
            obs.append(CylinderObstacle(c, float(rng.uniform(0.2, 0.6)), h))
        elif k % 3 == 1:
            obs.append(
                BoxObstacle(c, tuple(rng.uniform(0.3, 1.2, 2)), float(rng.uniform(-3, 3)), h)
            )
        else:
            ang = np.sort(rng.uniform(0, 2 * np.pi, 5))
            r = float(rng.uniform(0.3, 0.7))
            verts = [(c[0] + r * np.cos(a), c[1] + r * np.sin(a)) for a in ang]
            try:
                obs.append(PolygonObstacle(verts, h))
            except Exception:  # a near-degenerate random polygon: use a cylinder instead
                obs.append(CylinderObstacle(c, r, h))
    return obs


def bench(fn, qs: list, repeats: int = 5) -> float:
    """Best over ``repeats`` of the mean CPU time per call [us] (process time, so that other
    jobs on a shared machine inflate the figures less than wall-clock time would)."""
    best = np.inf
    for _ in range(repeats):
        t = time.process_time()
        for q in qs:
            fn(q)
        best = min(best, (time.process_time() - t) / len(qs))
    return best * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=200, help="configurations per repeat")
    ap.add_argument("--cutoff", type=float, default=1.0, help="cut-off distance [m]")
    args = ap.parse_args()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"machine: processor={platform.processor()!r} ({platform.machine()}), "
        f"cpus: {os.cpu_count()}, python {platform.python_version()}, load average {load:.2f}"
    )
    team = Team(link_lengths=[(1.0, 0.8)] * 3)
    geo = TeamGeometry.uniform(3)
    rng = np.random.default_rng(0)
    q0 = grasp_q(team)
    qs = []
    for _ in range(args.batch):
        q = q0.copy()
        q.reshape(3, 5)[:, :2] += rng.uniform(-3.0, 3.0, 2)  # move the formation
        q += rng.normal(0, 0.05, q.size)
        qs.append(q)
    model, _ = ReducedModel.from_q(team, q0)
    zs = [model.z_from_q(q) for q in qs]
    print(
        f"3 robots, {len(World(team, geo, []).bodies)} bodies, cut-off {args.cutoff} m; "
        "times in microseconds per evaluation"
    )
    head = (
        f"{'obstacles':>9} {'pairs':>6} {'full':>8} {'full+grad':>10} {'cutoff':>8} "
        f"{'cutoff+grad':>12} {'cut+grad_z':>11} {'min_clear':>10} {'in_coll':>8} "
        f"{'pairs<cut':>9}"
    )
    print(head)
    cut = args.cutoff
    for m in (1, 10, 20, 100):
        w = World(team, geo, field(np.random.default_rng(m), m))
        n_pairs = len(w.clearances(qs[0]))
        n_close = np.mean([len(w.clearances(q, cutoff=cut)) for q in qs])
        row = [
            bench(lambda q, w=w: w.clearances(q), qs),
            bench(lambda q, w=w: w.clearances(q, gradients=True), qs),
            bench(lambda q, w=w: w.clearances(q, cutoff=cut), qs),
            bench(lambda q, w=w: w.clearances(q, cutoff=cut, gradients=True), qs),
            bench(lambda z, w=w: w.clearances_z(z, model, cutoff=cut, gradients=True), zs),
            bench(lambda q, w=w: w.min_clearance(q), qs),
            bench(lambda q, w=w: w.in_collision(q), qs),
        ]
        print(
            f"{m:>9} {n_pairs:>6} {row[0]:>8.1f} {row[1]:>10.1f} {row[2]:>8.1f} "
            f"{row[3]:>12.1f} {row[4]:>11.1f} {row[5]:>10.1f} {row[6]:>8.1f} {n_close:>9.1f}"
        )
    w = World(team, geo, field(np.random.default_rng(20), 20))
    t_ttc = bench(lambda q: w.time_to_contact(q, (1.0, 0.0), horizon=60.0), qs[:50])
    print(f"time_to_contact, 20 obstacles, horizon 60 s: {t_ttc:.1f} us")


if __name__ == "__main__":
    main()
