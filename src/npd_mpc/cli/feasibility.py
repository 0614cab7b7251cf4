"""``npd-mpc feasibility SCENARIO [--json]``: the analytic reconfiguration feasibility test."""

from __future__ import annotations

import argparse
import json

from .common import echo


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Register ``feasibility``."""
    p = subparsers.add_parser(
        "feasibility", help="analytic feasibility test of internal reconfiguration",
        description="Plan the internal reconfiguration of SCENARIO and compare the bounds "
        "T1bar + T2bar of every moving robot with the collision time Tc (DESIGN.md §5). "
        "Uses the scenario's gamma, eps1, eps2, mu, margin where its strategy has them. "
        "Exit status: 0 feasible, 1 infeasible, 2 bad input (one line on stderr).",
    )
    p.add_argument("scenario", help="scenario file or built-in scenario name")
    p.add_argument("--json", action="store_true",
                   help='print {"feasible", "Tc", "robots": [...]} as JSON (robots numbered from 1)')
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Print the table (or JSON); exit 0 when feasible, 1 when not."""
    from ..feasibility import feasibility_test, format_report
    from ..scenario import load_scenario

    report = feasibility_test(load_scenario(args.scenario))
    if args.json:
        print(json.dumps(report.to_dict(), indent=2))
    else:
        echo(args, format_report(report))
    return 0 if report.feasible else 1
