"""A small seeded batch (every family, several strategies) and its report.

    python examples/batch_and_report.py --out out/example-batch            # 8 scenarios
    python examples/batch_and_report.py --count 4 --duration 4 --out /tmp/b

Writes ``batch.sqlite``, ``summary.md``, ``runs.csv``, ``runs.parquet`` and ``figures/`` into
``--out``; needs the ``batch`` extra.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from npd_mpc.batch import BatchConfig, run_batch
from npd_mpc.report import load_runs, paired_comparison, write_report


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=Path("out/example-batch"))
    p.add_argument("--count", type=int, default=8, help="scenarios (dealt over the families)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--strategies", default="offset,reconfiguration,auto")
    p.add_argument("--duration", type=float, default=None, help="override every duration [s]")
    p.add_argument("--workers", type=int, default=0, help="local processes (0: this process)")
    p.add_argument("--no-figures", action="store_true")
    args = p.parse_args(argv)
    summary = run_batch(BatchConfig(families="all", count=args.count, seed=args.seed,
                                    strategies=args.strategies.split(","), out=args.out,
                                    workers=args.workers, duration=args.duration,
                                    progress=False))
    print(f"{summary.ran} runs now, {summary.skipped} already stored, {summary.failures} failed")
    files = write_report(args.out, figures=not args.no_figures)
    print(f"wrote {files.summary}, {files.csv} and {len(files.figures)} figures")
    df, _ = load_runs(args.out)
    print(df.groupby("strategy")["success"].mean().to_string())
    pairs = paired_comparison(df)
    if pairs is not None:
        print(pairs[pairs.family == "all"].to_string(index=False))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
