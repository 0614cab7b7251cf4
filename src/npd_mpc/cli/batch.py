"""``npd-mpc batch``: every strategy on seeded scenario families, resumable (see npd_mpc.batch)."""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any

from ..errors import ConfigurationError
from .common import add_settings_option, echo, parse_settings


def add_parser(subparsers: Any) -> None:
    """Register ``batch``."""
    from ..batch import DEFAULT_STRATEGIES, DEFAULT_TIME_LIMIT
    from ..families import FAMILIES

    p = subparsers.add_parser(
        "batch",
        help="run strategies on seeded scenario families (local workers or a Dask cluster)",
        description="Generate COUNT scenarios (dealt round-robin over the families), run every "
        "strategy on each and store one row per (scenario, strategy) in OUT/batch.sqlite. "
        "Started again with the same arguments, a batch skips the runs already stored; with other "
        "arguments it refuses, unless --extend adds scenarios or strategies. One batch at a time "
        "per folder (OUT/batch.lock). Exit status: 0 done, 2 bad input or the batch could not "
        "go on (one line on stderr; the runs stored so far are kept).",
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
                   help="per-run wall-time limit [s] (default: %(default)s); local workers stuck "
                   "in a solver call are killed shortly after it")
    p.add_argument("--duration", type=float, default=None,
                   help="override every scenario's simulated duration [s]")
    add_settings_option(p, "every run of the strategies that have it (part of the batch's "
                        "identity, like --seed)")
    p.add_argument("--retry-failed", action="store_true",
                   help="run again the runs stored as error or timeout")
    p.add_argument("--extend", action="store_true",
                   help="add scenarios (a larger --count) or strategies to the batch in OUT "
                   "(same --family, --seed, --duration, --time-limit); recorded as a new part "
                   "of the batch")
    p.add_argument("--write-scenarios", type=Path, metavar="DIR", default=None,
                   help="write the generated scenarios as TOML files into DIR (and run only if "
                   "--out is also given)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Handler of ``npd-mpc batch``."""
    from ..batch import BatchConfig, run_batch
    from ..families import generate_batch, write_scenarios
    from ..outputs import prepare_output_dir

    if args.write_scenarios is not None:
        if args.count < 1:
            raise ConfigurationError(f"--count must be >= 1 scenario, got {args.count}")
        scenarios = generate_batch(args.family, args.count, args.seed, duration=args.duration)
        folder = prepare_output_dir(args.write_scenarios, "--write-scenarios DIR")
        paths = write_scenarios(scenarios, folder)
        echo(args, f"wrote {len(paths)} scenario files to {folder}")
        if args.out is None:
            return 0
    if args.out is None:
        raise ConfigurationError("--out DIR is required: the directory for batch.sqlite")
    cfg = BatchConfig(
        families=args.family, count=args.count, seed=args.seed, strategies=args.strategies,
        out=args.out, workers=(os.cpu_count() or 1) if args.workers is None else args.workers,
        scheduler=args.scheduler, time_limit=args.time_limit, duration=args.duration,
        retry_failed=args.retry_failed, progress=args.progress, extend=args.extend,
        settings=parse_settings(args.settings),
    )
    s = run_batch(cfg)
    counts = ", ".join(f"{k}: {v}" for k, v in sorted(s.counts.items()))
    echo(args, f"{s.ran} runs now, {s.skipped} already stored, {s.total} in the batch "
         f"({counts}); {s.wall_time:.1f} s -> {s.db}", f"summarise with: npd-mpc report {cfg.out}")
    return 0
