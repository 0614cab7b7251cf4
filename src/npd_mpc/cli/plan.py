"""``npd-mpc plan SCENARIO [--solver osqp|ipopt] [--out DIR] [--iterations N]``."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..scenario import load_scenario
from .common import add_settings_option, echo, parse_settings


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Register ``plan``."""
    p = subparsers.add_parser(
        "plan", help="plan a whole manoeuvre offline with the MPC, replay and check it",
        description="Solve one long-horizon MPC problem for SCENARIO's whole duration (iterated to "
        "convergence), replay the planned inputs open loop in the full-model simulator and check "
        "clearance and grasp error. Writes plan.csv (t, z, u per stage), trajectory.csv (the "
        "replay) and plan.json to DIR. Exit 0 when the replay is collision-free (within 1 mm) "
        "with the grasp kept (1e-6 m), 1 otherwise, 2 bad input.",
    )
    p.add_argument("scenario", help="scenario file or built-in scenario name")
    p.add_argument("--solver", choices=("osqp", "ipopt"),
                   help="backend (default: the scenario's [strategy] solver, else osqp)")
    p.add_argument("--out", type=Path, metavar="DIR",
                   help="output directory (default: out/<scenario-name>-plan-<solver>/, the name "
                   "reduced to a safe file name)")
    p.add_argument("--iterations", type=int, metavar="N",
                   help="SQP / outer iterations (default: [strategy] plan_iterations)")
    add_settings_option(p, "the plan (the MPC's settings)")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Plan, write, print a 3-line summary."""
    from ..errors import ConfigurationError
    from ..mpc.plan import plan_scenario
    from ..outputs import prepare_output_dir
    from ..run import accepts
    from .run import default_out

    if args.iterations is not None and args.iterations < 1:
        raise ConfigurationError(f"--iterations must be >= 1, got {args.iterations}")
    settings = parse_settings(args.settings)
    sc = load_scenario(args.scenario)
    if settings:
        if not str(sc.strategy.kind).startswith("mpc"):
            sc = sc.with_strategy("mpc")  # the MPC's defaults, the file's margin kept
        sc = sc.with_settings(settings)
    solver = args.solver
    out = prepare_output_dir(args.out or default_out(sc.name, f"plan-{solver or 'default'}"))
    # plan_scenario's progress flag is the MPC side's (a bar over the iterations); passed when
    # its version takes it
    extra = {"progress": args.progress} if accepts(plan_scenario, "progress") else {}
    outcome = plan_scenario(sc, solver, out, iterations=args.iterations, **extra)
    echo(args, f"wrote {', '.join(p.name for p in outcome.files.values())} to {out}/",
         *outcome.summary_lines())
    return 0 if outcome.ok else 1
