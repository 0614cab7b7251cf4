"""Compare strategies on built-in scenarios: one table row per (scenario, strategy) run.

    python examples/compare_strategies.py                       # the thesis scenarios, 14 s each
    python examples/compare_strategies.py --duration 4 --strategies offset,reconfiguration

Needs the ``batch`` extra (pandas): ``pip install 'npd_mpc[batch]'``.
"""

from __future__ import annotations

import argparse

import npd_mpc as npd


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenarios", default="thesis-potential,thesis-offset,thesis-reconfiguration",
                   help="comma-separated scenario files or built-in names")
    p.add_argument("--strategies", default="potential,offset,reconfiguration,auto",
                   help="comma-separated strategy kinds")
    p.add_argument("--duration", type=float, default=None, help="override every duration [s]")
    args = p.parse_args(argv)
    df = npd.compare(args.scenarios.split(","), args.strategies, duration=args.duration)
    cols = ["scenario", "strategy", "success", "status", "min_clearance",
            "max_object_path_error", "final_time"]
    print(df[cols].to_string(index=False, float_format=lambda v: f"{v:.4g}"))
    print()
    print(df.groupby("strategy")["success"].agg(["sum", "count"]).rename(
        columns={"sum": "successes", "count": "runs"}).to_string())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
