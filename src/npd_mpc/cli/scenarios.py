"""``npd-mpc scenarios``: list the built-in scenarios (``--show NAME`` prints one)."""

from __future__ import annotations

import argparse


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Register ``scenarios``."""
    p = subparsers.add_parser("scenarios", help="list the built-in scenarios",
                              description="List the scenarios shipped with the package.")
    p.add_argument("--show", metavar="NAME",
                   help="print one scenario (built-in name or file) as TOML, every field with "
                   "its value (defaults included) and a comment saying what it is")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Print one line per built-in scenario: name, robots, strategy, obstacles, duration."""
    from ..scenario import list_builtin_scenarios, load_scenario

    if args.show:
        print(load_scenario(args.show).to_toml(comments=True), end="")
        return 0
    names = list_builtin_scenarios()
    width = max((len(n) for n in names), default=4)
    print(f"{'name':<{width}}  N  strategy         obstacles  duration")
    for n in names:
        sc = load_scenario(n)
        print(f"{n:<{width}}  {sc.n_robots:<2} {sc.strategy.kind:<16} {len(sc.obstacles):<10} "
              f"{sc.duration:g} s")
    return 0
