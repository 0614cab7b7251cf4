"""Benchmark of npd_mpc.guidance: first-plan and re-plan times of the guidance layer.

Run: ``python benchmarks/bench_guidance.py [--count 40] [--seed 7] [--replans 20]`` (prints the
machine and Markdown tables in milliseconds).

Scenarios: ``npd_mpc.families.generate_batch("all", count, seed)`` (the four families, dealt
round-robin). Per scenario a fresh :class:`~npd_mpc.guidance.Guidance` is built and timed on its
first :meth:`~npd_mpc.guidance.Guidance.plan` (footprint, C-obstacles, graph, routes and the
analytic feasibility test of the line candidate); then the formation is carried rigidly along
the best route (platforms settled to the route heading) at the commanded speed, one re-plan every
``--period`` seconds of scenario time, and each re-plan is timed. "first w/o line" is the first
plan of another fresh instance with ``line_candidate=False``: without the feasibility test, which
is the analytic module's cost, not the guidance layer's. Figures are wall-clock times on a possibly shared machine: compare them only
with figures taken in the same run.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import math
import os
import platform
import time
from collections import defaultdict

import numpy as np

from npd_mpc.families import generate_batch
from npd_mpc.guidance import Guidance, GuidanceSettings
from npd_mpc.team import Team

MARGIN = 0.05  # [m]


def carried(team: Team, q0: np.ndarray, p: np.ndarray, psi: float) -> np.ndarray:
    """q0 translated so that p_c = p, platforms turned about their end-effectors to heading psi
    (psi + pi for an arm behind its platform)."""
    q = np.array(q0, dtype=float).reshape(-1, 5)
    ee = team.ee_positions(q0)
    arm = team.arm_body(q0)
    shift = p - ee.mean(axis=0)
    for i in range(team.n_robots):
        phi = psi + (math.pi if arm[i, 0] < 0.0 else 0.0)
        c, s = math.cos(phi), math.sin(phi)
        e = ee[i] + shift
        q[i, :3] = [e[0] - (c * arm[i, 0] - s * arm[i, 1]), e[1] - (s * arm[i, 0] + c * arm[i, 1]),
                    phi]
    return q.reshape(-1)


def stats(xs: list[float]) -> str:
    a = np.asarray(xs, dtype=float)
    if not a.size:
        return "–"
    return f"{np.median(a):.1f} / {np.percentile(a, 95):.1f} / {a.max():.1f}"


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if "model name" in line)
    except (OSError, StopIteration):
        pass
    import shapely

    return (f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, "
            f"shapely {shapely.__version__} (GEOS {shapely.geos_version_string}), "
            f"scipy {importlib.metadata.version('scipy')}, numpy {np.__version__}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--count", type=int, default=40, help="scenarios in all (default 40)")
    ap.add_argument("--seed", type=int, default=7, help="family seed (default 7)")
    ap.add_argument("--replans", type=int, default=20, help="re-plans per scenario (default 20)")
    ap.add_argument("--period", type=float, default=0.1, help="re-plan period [s] (default 0.1)")
    args = ap.parse_args()

    rows: dict[tuple[str, int], dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    totals: dict[str, list[float]] = defaultdict(list)
    t_all = time.perf_counter()
    for gs in generate_batch("all", args.count, args.seed):
        sc = gs.scenario()
        team = sc.build_team()
        world = sc.build_world(team)
        q0 = sc.q0_array()
        v = sc.command_velocity()
        team.ee_positions(q0), team.arm_body(q0), world.min_clearance(q0)  # warm (compiled) kinematics
        bare = Guidance(team, world, GuidanceSettings(line_candidate=False), margin=MARGIN,
                        velocity=v, duration=sc.duration)
        t0, c0 = time.perf_counter(), time.thread_time()
        bare.plan(q0, 0.0)
        first_bare = 1e3 * (time.perf_counter() - t0)
        first_bare_cpu = 1e3 * (time.thread_time() - c0)
        g = Guidance(team, world, margin=MARGIN, velocity=v, duration=sc.duration)
        t0, c0 = time.perf_counter(), time.thread_time()
        plan = g.plan(q0, 0.0)
        first = 1e3 * (time.perf_counter() - t0)
        first_cpu = 1e3 * (time.thread_time() - c0)
        re: list[float] = []
        re_cpu: list[float] = []
        route = plan.best
        speed = float(np.hypot(*v))
        for k in range(1, args.replans + 1):
            t = k * args.period
            if route is not None:
                s = min(speed * t, route.length)
                q = carried(team, q0, route.point(s), float(route.heading(s)))
            else:
                q = q0
            t1, c1 = time.perf_counter(), time.thread_time()
            g.plan(q, t)
            re.append(1e3 * (time.perf_counter() - t1))
            re_cpu.append(1e3 * (time.thread_time() - c1))
        key = (gs.family, team.n_robots)
        for d in (rows[key], totals):
            d["first"].append(first)
            d["first_no_line"].append(first_bare)
            d["first_no_line_cpu"].append(first_bare_cpu)
            d["first_cpu"].append(first_cpu)
            d["replan"] += re
            d["replan_cpu"] += re_cpu
            d["routes"].append(len(plan.routes))
            d["reachable"].append(float(plan.reachable))
    wall = time.perf_counter() - t_all

    print(f"Machine: {machine()}")
    print(f"Scenarios: generate_batch('all', {args.count}, {args.seed}); {args.replans} re-plans "
          f"each, every {args.period} s; margin {MARGIN} m, default GuidanceSettings; "
          f"total {wall:.1f} s\n")
    print("Wall-clock [ms], median / p95 / max; CPU = this thread's CPU time [ms] (less "
          "sensitive to other load on the machine).\n")
    print("| family | N | scenarios | first plan | first CPU | first w/o line | "
          "first w/o line CPU | re-plan | re-plan CPU | routes (mean) | reachable |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")

    def row(name: str, n: str, d: dict[str, list[float]]) -> None:
        print(f"| {name} | {n} | {len(d['first'])} | {stats(d['first'])} | "
              f"{stats(d['first_cpu'])} | {stats(d['first_no_line'])} | "
              f"{stats(d['first_no_line_cpu'])} | {stats(d['replan'])} | "
              f"{stats(d['replan_cpu'])} | {np.mean(d['routes']):.1f} | "
              f"{np.mean(d['reachable']):.0%} |")

    for (fam, n), d in sorted(rows.items()):
        row(fam, str(n), d)
    by_n: dict[int, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    for (_, n), d in rows.items():
        for k, v in d.items():
            by_n[n][k] += v
    for n, d in sorted(by_n.items()):
        row("all families", str(n), d)
    row("**all**", "2–6", totals)


if __name__ == "__main__":
    main()
