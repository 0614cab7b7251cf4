"""What every benchmark script's report shares: the machine line and printing / writing it.

The scripts run as ``python benchmarks/NAME.py`` (this folder first on ``sys.path``)."""

from __future__ import annotations

import os
import platform
import sys
from pathlib import Path


def machine() -> str:
    """'CPU, N CPUs, OS release, Python version' of this machine."""
    return (f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
            f"{platform.system()} {platform.release()}, Python {platform.python_version()}")


def load_average() -> str:
    """The 1 / 5 / 15 min load averages, or 'n/a'."""
    return ", ".join(f"{v:.2f}" for v in os.getloadavg()) if hasattr(os, "getloadavg") else "n/a"


def command(script: str, argv: list[str] | None) -> str:
    """The command line that made a report, for the report."""
    args = " ".join(argv if argv is not None else sys.argv[1:])
    return f".venv/bin/python benchmarks/{script} {args}".strip()


def publish(lines: list[str], out: str | None) -> str:
    """Print the report (``lines`` joined) and write it to ``out`` when given; returns it."""
    text = "\n".join(lines) + "\n"
    print(text)
    if out:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(text)
    return text
