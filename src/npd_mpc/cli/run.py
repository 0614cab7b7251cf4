"""``npd-mpc run SCENARIO [--strategy KIND] [--out DIR] [--animate] [--json]``."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ..errors import ScenarioError
from ..scenario import STRATEGY_KINDS, load_scenario
from .common import add_settings_option, echo, parse_settings


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Register ``run``."""
    p = subparsers.add_parser(
        "run", help="simulate a scenario and write metrics, trajectory and figures",
        description="Simulate SCENARIO (a TOML file or a built-in name, see `npd-mpc scenarios`) "
        "with the full-model plant and write metrics.json, trajectory.csv, snapshots.png and "
        "timeseries.png to DIR. Exit status: 0 success, 1 the run failed (recorded in "
        "metrics.json), 2 bad input.",
    )
    p.add_argument("scenario", help="scenario file or built-in scenario name")
    p.add_argument("--strategy", metavar="KIND",
                   help="override the file's strategy kind (" + ", ".join(STRATEGY_KINDS) + ")")
    p.add_argument("--out", type=Path, metavar="DIR",
                   help="output directory (default: out/<scenario-name>-<strategy>/, the name "
                   "reduced to a safe file name)")
    add_settings_option(p, "this run")
    p.add_argument("--animate", action="store_true", help="also write animation.gif")
    p.add_argument("--no-figures", action="store_true", help="write only metrics and trajectory")
    p.add_argument("--json", action="store_true",
                   help="print the metrics as JSON on stdout (and nothing else there)")
    p.set_defaults(func=main)


def default_out(name: str, suffix: str) -> Path:
    """``out/<name>-<suffix>``, ``name`` reduced to a safe file name (never outside ``out/``)."""
    from ..outputs import safe_file_name

    return Path("out") / safe_file_name(f"{safe_file_name(name, 'scenario name')}-{suffix}")


def main(args: argparse.Namespace) -> int:
    """Run and print where things went and a 3-line summary (or the metrics JSON); exit 0 on
    success, 1 otherwise."""
    from ..run import run_scenario

    if args.strategy is not None and args.strategy not in STRATEGY_KINDS:
        raise ScenarioError(f"--strategy {args.strategy}: unknown strategy kind; expected one of "
                            + ", ".join(STRATEGY_KINDS))
    settings = parse_settings(args.settings)
    sc = load_scenario(args.scenario)
    if args.strategy is not None:
        sc = sc.with_strategy(args.strategy)
    sc = sc.with_settings(settings)
    kind = sc.strategy.kind
    out = args.out or default_out(sc.name, kind)
    outcome = run_scenario(sc, None, out_dir=out, animate=args.animate,
                           progress=args.progress, figures=not args.no_figures)
    if args.json:
        print(json.dumps(outcome.metrics, indent=2))
    else:
        echo(args, f"wrote {', '.join(p.name for p in outcome.files.values())} to {out}/",
             *outcome.summary_lines())
    return 0 if outcome.metrics["success"] else 1
