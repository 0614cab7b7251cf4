"""Batch throughput: scenario-runs per minute per strategy, 1 and 2 local workers and a local Dask
cluster of 2 workers (issue #6). Prints the machine; writes nothing into the repository.

    .venv/bin/python benchmarks/bench_batch.py                      # defaults below
    .venv/bin/python benchmarks/bench_batch.py --strategies auto,mpc-osqp --runs 40 --mpc-runs 8

For each (mode, strategy) a fresh batch of ``--runs`` scenarios (all families, round-robin, every
scenario's duration set to ``--duration`` s) runs into a temporary directory. Reported:

- ``runs/min``: runs / wall time of the whole batch (process start-up included for local pools;
  the Dask cluster is started before timing, as a user's cluster would be);
- ``runs/min/worker``: 60 / mean wall time of one run measured inside the worker;
- the speed-up of 2 local workers over 1.
"""

from __future__ import annotations

import argparse
import os
import platform
import sqlite3
import tempfile
import time
from pathlib import Path

from npd_mpc.batch import DB_NAME, BatchConfig, run_batch

ANALYTIC = ("auto", "potential", "offset", "reconfiguration")


def bench(strategy: str, runs: int, duration: float, seed: int, workers: int = 1,
          scheduler: str | None = None) -> tuple[float, float, int]:
    """(runs per minute overall, runs per minute per worker, failed runs) of one batch."""
    with tempfile.TemporaryDirectory() as tmp:
        cfg = BatchConfig(families="all", count=runs, seed=seed, strategies=(strategy,),
                          out=Path(tmp), workers=workers, scheduler=scheduler,
                          duration=duration, progress=False)
        t0 = time.perf_counter()
        s = run_batch(cfg)
        wall = time.perf_counter() - t0
        con = sqlite3.connect(Path(tmp) / DB_NAME)
        per_run = [r[0] for r in con.execute("SELECT wall_time FROM runs")]
        failed = con.execute("SELECT COUNT(*) FROM runs WHERE outcome != 'ok'").fetchone()[0]
        con.close()
    assert s.ran == runs
    return 60.0 * runs / wall, 60.0 / (sum(per_run) / len(per_run)), failed


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--strategies", default=",".join(ANALYTIC + ("mpc-osqp",)))
    # analytic runs take ~0.1 s: enough of them that the pool's start-up (~1-2 s of imports per
    # worker, counted in runs/min) does not decide the 2-worker speed-up
    p.add_argument("--runs", type=int, default=120, help="runs per (mode, analytic strategy)")
    p.add_argument("--mpc-runs", type=int, default=24, help="runs per (mode, MPC strategy)")
    p.add_argument("--duration", type=float, default=20.0, help="simulated seconds per scenario")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--modes", default="1,2,dask", help="comma list of 1, 2, dask")
    args = p.parse_args()
    modes = args.modes.split(",")
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
          f"{platform.system()} {platform.release()}, Python {platform.python_version()}")
    print(f"scenarios: all families round-robin, seed {args.seed}, duration {args.duration:g} s")
    cluster = None
    if "dask" in modes:
        from distributed import LocalCluster

        cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                               dashboard_address=None, host="127.0.0.1")
    header = f"{'strategy':<16} {'mode':<8} {'runs':>5} {'runs/min':>9} {'/worker':>9} {'failed':>6}"
    print(header)
    print("-" * len(header))
    try:
        for strategy in args.strategies.split(","):
            n = args.mpc_runs if strategy.startswith("mpc") else args.runs
            rates = {}
            for mode in modes:
                if mode == "dask":
                    rate, per_worker, failed = bench(strategy, n, args.duration, args.seed,
                                                     scheduler=cluster.scheduler_address)
                else:
                    rate, per_worker, failed = bench(strategy, n, args.duration, args.seed,
                                                     workers=int(mode))
                rates[mode] = rate
                label = "dask-2" if mode == "dask" else f"local-{mode}"
                print(f"{strategy:<16} {label:<8} {n:>5} {rate:>9.1f} {per_worker:>9.1f} "
                      f"{failed:>6}", flush=True)
            if "1" in rates and "2" in rates:
                print(f"{strategy:<16} speed-up of 2 local workers over 1: "
                      f"{rates['2'] / rates['1']:.2f}x", flush=True)
    finally:
        if cluster is not None:
            cluster.close()


if __name__ == "__main__":
    main()
