"""``npd-mpc report DIR``: summary.md, runs.csv (and Parquet) and figures of a batch."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any


def add_parser(subparsers: Any) -> None:
    """Register ``report``."""
    p = subparsers.add_parser(
        "report", help="summarise a batch: summary.md, runs.csv, runs.parquet, figures",
        description="Read DIR/batch.sqlite (made by `npd-mpc batch --out DIR`; opened read-only, "
        "never changed) and write summary.md, runs.csv, runs.parquet and figures/ into DIR.",
    )
    p.add_argument("dir", type=Path, help="the batch's output directory")
    p.add_argument("--no-figures", action="store_true", help="skip the figures")
    p.add_argument("--no-parquet", action="store_true", help="skip runs.parquet")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Handler of ``npd-mpc report``."""
    from ..report import write_report
    from .common import echo

    files = write_report(args.dir, figures=not args.no_figures, parquet=not args.no_parquet)
    written = [files.summary, files.csv] + ([files.parquet] if files.parquet else [])
    echo(args, "wrote " + ", ".join(str(p) for p in written) + f" and {len(files.figures)} figures")
    return 0
