"""The MPC's clearance rows per step: the compiled path against the per-pair path, side by side.

Usage (from the repository root)::

    .venv/bin/python benchmarks/bench_clearance.py                      # bench-standard
    .venv/bin/python benchmarks/bench_clearance.py SCEN.toml [SCEN.toml ...] --out FILE

A closed loop of mpc-osqp on each scenario records the arguments of every ``ClearanceModel.rows``
call; the calls are then replayed, in order (so the row reuse between calls behaves as in the
loop), through fresh models with ``narrow_phase="compiled"`` and ``"pairs"``, each replay three
times, keeping per call the fastest of the three (CPU time of the thread: the least disturbed by
other load). Printed per scenario and path: median / p95 / max per call [ms] and the ratio of the
medians. Both paths give the same rows (tests/test_compiled_clearance.py).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from _report import command, load_average, machine, publish

from npd_mpc.mpc import MpcSettings
from npd_mpc.mpc.clearance import ClearanceModel
from npd_mpc.mpc.controller import MpcController
from npd_mpc.scenario import load_scenario
from npd_mpc.simulate import simulate

ROOT = Path(__file__).resolve().parents[1]


def record(path: str) -> tuple[list[tuple[np.ndarray, np.ndarray]], ClearanceModel]:
    sc = load_scenario(path)
    team = sc.build_team()
    world = sc.build_world(team)
    st = sc.strategy if isinstance(sc.strategy, MpcSettings) else MpcSettings()
    ctrl = MpcController(team, st, world, sc.command_velocity(), solver="osqp")
    calls: list[tuple[np.ndarray, np.ndarray]] = []
    orig = ClearanceModel.rows

    def spy(self: ClearanceModel, zz: np.ndarray, times: np.ndarray) -> Any:
        calls.append((np.array(zz), np.array(times, dtype=float)))
        return orig(self, zz, times)

    ClearanceModel.rows = spy  # type: ignore[method-assign]
    try:
        simulate(team, sc.q0_array(), ctrl, sc.duration, dt=sc.dt,
                 control_period=sc.control_period, world=world)
    finally:
        ClearanceModel.rows = orig  # type: ignore[method-assign]
    assert ctrl.backend is not None
    return calls, ctrl.backend.clearance


def replay(calls: list, cm0: ClearanceModel, narrow_phase: str) -> np.ndarray:
    best = None
    for _ in range(3):
        cm = ClearanceModel(cm0.world, cm0.model, cm0.k_pairs, cm0.cutoff, cm0.robot_pairs,
                            cm0.midpoints, cm0.margin, cm0.refresh, cm0.fresh_stages,
                            cm0.reuse_radius, narrow_phase=narrow_phase)
        cm.prepare(calls[0][0].shape[0] - 1)
        ts = []
        for zz, tt in calls:
            t = time.thread_time()
            cm.rows(zz, tt)
            ts.append(time.thread_time() - t)
        arr = np.array(ts) * 1e3
        best = arr if best is None else np.minimum(best, arr)
    assert best is not None
    return best


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenarios", nargs="*", default=[str(ROOT / "scenarios" / "bench-standard.toml")])
    ap.add_argument("--out")
    args = ap.parse_args(argv)
    lines = ["| scenario | N | obstacles | calls | path | median [ms] | p95 [ms] | max [ms] | "
             "compiled / pairs (medians) |", "|---|---|---|---|---|---|---|---|---|"]
    for path in args.scenarios:
        calls, cm0 = record(path)
        res = {p: replay(calls, cm0, p) for p in ("pairs", "compiled")}
        ratio = np.median(res["compiled"]) / np.median(res["pairs"])
        for p, ms in res.items():
            lines.append(f"| {Path(path).stem} | {cm0.model.team.n_robots} | "
                         f"{len(cm0.world.obstacles)} | {len(calls)} | {p} | {np.median(ms):.3f} | "
                         f"{np.percentile(ms, 95):.3f} | {ms.max():.3f} | "
                         f"{ratio:.2f} |")
            print(lines[-1], flush=True)
    publish(["# MPC clearance rows per call: compiled vs per-pair path", "",
             f"Machine: {machine()}; load average at the end {load_average()}; CPU time", "",
             f"Command: `{command('bench_clearance.py', argv)}`", "", *lines], args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
