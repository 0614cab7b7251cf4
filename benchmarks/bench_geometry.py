"""Benchmark of npd_mpc.geometry: one clearance evaluation of a 3-robot team (issue #3).

Run: ``python benchmarks/bench_geometry.py`` (prints the machine and a table in microseconds);
``--broadphase fcl`` times the FCL AABB-tree broad phase instead of the numpy bounds, and
``--scaling`` times both on large fields (the crossover behind ``World.FCL_MIN_OBSTACLES``).

The team holds an object in a symmetric grasp at the centre of a 20 m x 20 m field of random
cylinders, boxes and convex polygons (tall and low). Each figure is the best of 5 repeats of the
mean over a batch of random configurations near the centre (so pairs, cut-offs and the broad phase
see varied poses). Columns: "full" = every pair exactly (no broad phase); "cutoff" = only pairs
closer than the cut-off (broad phase + exact narrow phase), "+grad" with gradients w.r.t. q,
"cut+z"/"cut+grad_z" the same through the reduced state z (``clearances_z``); "min_clear" =
``min_clearance`` (branch and bound), "bound5" = ``clearance_bounds`` of 5 poses (one control
period of the simulator's "minimum" clearance mode) per pose, "in_coll" = ``in_collision``;
"swept" = ``swept_clearances`` of one straight 3 m translation (all bodies x obstacles, exact).
"""

from __future__ import annotations

import argparse
import importlib.metadata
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


def machine() -> str:
    """CPU model, cores, Python / numpy / python-fcl versions and the load average."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    try:
        fcl_version = importlib.metadata.version("python-fcl")
    except importlib.metadata.PackageNotFoundError:
        fcl_version = "?"
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return (
        f"machine: {cpu} ({platform.machine()}), cpus: {os.cpu_count()}, "
        f"python {platform.python_version()}, numpy {np.__version__}, python-fcl {fcl_version}, "
        f"load average {load:.2f}"
    )


def configurations(team: Team, batch: int, rng: np.random.Generator) -> list:
    """``batch`` formations moved around the centre with small joint noise."""
    q0 = grasp_q(team)
    qs = []
    for _ in range(batch):
        q = q0.copy()
        q.reshape(3, 5)[:, :2] += rng.uniform(-3.0, 3.0, 2)  # move the formation
        q += rng.normal(0, 0.05, q.size)
        qs.append(q)
    return qs


def scaling(team: Team, geo: TeamGeometry, qs: list, cut: float) -> None:
    """clearances(cutoff) with the numpy bounds vs FCL's AABB trees on growing fields at the
    density of the 20-obstacle field (so the number of close pairs stays about the same)."""
    print(f"\nscaling, clearances(cutoff={cut}) [us]: obstacles, bounds, fcl")
    for m in (100, 400, 1600, 3200, 6400):
        obs = field(np.random.default_rng(m), m, half=10.0 * np.sqrt(m / 20))
        worlds = [World(team, geo, obs, broadphase=bp) for bp in ("bounds", "fcl")]
        row = [bench(lambda q, w=w: w.clearances(q, cutoff=cut), qs[:50], 3) for w in worlds]
        print(f"{m:>9} {row[0]:>8.1f} {row[1]:>8.1f}", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=200, help="configurations per repeat")
    ap.add_argument("--cutoff", type=float, default=1.0, help="cut-off distance [m]")
    ap.add_argument("--broadphase", default="auto", choices=("auto", "bounds", "fcl"))
    ap.add_argument("--scaling", action="store_true", help="also time large fields, bounds vs FCL")
    args = ap.parse_args()
    print(machine())
    team = Team(link_lengths=[(1.0, 0.8)] * 3)
    geo = TeamGeometry.uniform(3)
    qs = configurations(team, args.batch, np.random.default_rng(0))
    model, _ = ReducedModel.from_q(team, grasp_q(team))
    zs = [model.z_from_q(q) for q in qs]
    print(
        f"3 robots, {len(World(team, geo, []).bodies)} bodies, cut-off {args.cutoff} m, "
        f"broad phase {args.broadphase}; times in microseconds per evaluation"
    )
    cols = ("full", "full+grad", "cutoff", "cutoff+grad", "cut+z", "cut+grad_z", "min_clear",
            "bound5", "in_coll", "swept")
    print(f"{'obstacles':>9} {'pairs':>6} " + " ".join(f"{c:>{max(len(c), 7)}}" for c in cols)
          + f" {'pairs<cut':>9}")
    cut = args.cutoff
    for m in (1, 10, 20, 100):
        w = World(team, geo, field(np.random.default_rng(m), m), broadphase=args.broadphase)
        n_pairs = len(w.clearances(qs[0]))
        n_close = np.mean([len(w.clearances(q, cutoff=cut)) for q in qs])
        few = qs[: max(1, len(qs) // 10)]  # the exact all-pairs queries are slow
        row = [
            bench(lambda q, w=w: w.clearances(q), few),
            bench(lambda q, w=w: w.clearances(q, gradients=True), few),
            bench(lambda q, w=w: w.clearances(q, cutoff=cut), qs),
            bench(lambda q, w=w: w.clearances(q, cutoff=cut, gradients=True), qs),
            bench(lambda z, w=w: w.clearances_z(z, model, cutoff=cut), zs),
            bench(lambda z, w=w: w.clearances_z(z, model, cutoff=cut, gradients=True), zs),
            bench(lambda q, w=w: w.min_clearance(q), qs),
            # the simulator's per-step query in its "minimum" clearance mode: compiled bounds of
            # one control period (5 poses), per pose
            bench(lambda q, w=w: w.clearance_bounds(np.tile(q, (5, 1)), 0.0), qs) / 5,
            bench(lambda q, w=w: w.in_collision(q), qs),
            bench(lambda q, w=w: w.swept_clearances(q, [[0.0, 0.0], [3.0, 0.0]]), few),
        ]
        print(f"{m:>9} {n_pairs:>6} "
              + " ".join(f"{x:>{max(len(c), 7)}.1f}" for x, c in zip(row, cols))
              + f" {n_close:>9.1f}", flush=True)
    w = World(team, geo, field(np.random.default_rng(20), 20), broadphase=args.broadphase)
    t_ttc = bench(lambda q: w.time_to_contact(q, (1.0, 0.0), horizon=60.0), qs[:50])
    print(f"time_to_contact, 20 obstacles, horizon 60 s: {t_ttc:.1f} us")
    if args.scaling:
        scaling(team, geo, qs, cut)


if __name__ == "__main__":
    main()
