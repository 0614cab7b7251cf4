"""``npd-mpc batch``: every strategy on seeded scenario families, resumable (see npd_mpc.batch)."""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any

from ..errors import ConfigurationError


def add_parser(subparsers: Any) -> None:
    """Register ``batch``."""
    from ..batch import DEFAULT_STRATEGIES, DEFAULT_TIME_LIMIT
    from ..families import FAMILIES

    p = subparsers.add_parser(
        "batch",
        help="run strategies on seeded scenario families (local workers or a Dask cluster)",
        description="Generate COUNT scenarios (dealt round-robin over the families), run every "
        "strategy on each and store one row per (scenario, strategy) in OUT/batch.sqlite. "
        "Started again with the same arguments, a batch skips the runs already stored.",
    )
    p.add_argument("--family", default="all",
                   help=f"all, or a comma list of: {', '.join(FAMILIES)} (default: all)")
    p.add_argument("--count", type=int, default=20, help="scenarios in all (default: 20)")
    p.add_argument("--seed", type=int, default=0, help="family seed (default: 0)")
    p.add_argument("--strategies", default=",".join(DEFAULT_STRATEGIES),
                   help="comma list of strategy kinds, or all (default: %(default)s)")
    p.add_argument("--workers", type=int, default=None,
                   help="local worker processes (default: the CPU count; 0: in this process)")
    p.add_argument("--scheduler", metavar="ADDRESS", default=None,
                   help="run on the Dask cluster at ADDRESS (e.g. tcp://127.0.0.1:8786) instead")
    p.add_argument("--out", type=Path, default=None, help="output directory (batch.sqlite)")
    p.add_argument("--time-limit", type=float, default=DEFAULT_TIME_LIMIT,
                   help="per-run wall-time limit [s] (default: %(default)s)")
    p.add_argument("--duration", type=float, default=None,
                   help="override every scenario's simulated duration [s]")
    p.add_argument("--retry-failed", action="store_true",
                   help="run again the runs stored as error or timeout")
    p.add_argument("--write-scenarios", type=Path, metavar="DIR", default=None,
                   help="write the generated scenarios as TOML files into DIR (and run only if "
                   "--out is also given)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Handler of ``npd-mpc batch``."""
    from ..batch import BatchConfig, run_batch
    from ..families import generate_batch, write_scenarios

    if args.write_scenarios is not None:
        if args.count < 1:
            raise ConfigurationError(f"--count must be >= 1 scenario, got {args.count}")
        scenarios = generate_batch(args.family, args.count, args.seed, duration=args.duration)
        paths = write_scenarios(scenarios, args.write_scenarios)
        print(f"wrote {len(paths)} scenario files to {args.write_scenarios}")
        if args.out is None:
            return 0
    if args.out is None:
        raise ConfigurationError("--out DIR is required: the directory for batch.sqlite")
    cfg = BatchConfig(
        families=args.family, count=args.count, seed=args.seed, strategies=args.strategies,
        out=args.out, workers=(os.cpu_count() or 1) if args.workers is None else args.workers,
        scheduler=args.scheduler, time_limit=args.time_limit, duration=args.duration,
        retry_failed=args.retry_failed, progress=not args.no_progress,
    )
    s = run_batch(cfg)
    counts = ", ".join(f"{k}: {v}" for k, v in sorted(s.counts.items()))
    print(f"{s.ran} runs now, {s.skipped} already stored, {s.total} in the batch "
          f"({counts}); {s.wall_time:.1f} s -> {s.db}")
    print(f"summarise with: npd-mpc report {cfg.out}")
    return 0
