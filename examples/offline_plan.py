"""Plan a whole manoeuvre offline with the MPC, replay it on the full plant and check it.

    python examples/offline_plan.py                         # thesis-reconfiguration, OSQP
    python examples/offline_plan.py --duration 3 --out out/plan
"""

from __future__ import annotations

import argparse

import npd_mpc as npd


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="thesis-reconfiguration")
    p.add_argument("--solver", default="osqp", choices=["osqp", "ipopt"])
    p.add_argument("--duration", type=float, default=None, help="override the duration [s]")
    p.add_argument("--out", default=None, help="write plan.csv, trajectory.csv, plan.json here")
    args = p.parse_args(argv)
    sc = npd.load_scenario(args.scenario)
    if args.duration is not None:
        sc = npd.Scenario.model_validate(sc.model_dump() | {"duration": args.duration})
    plan = npd.plan_scenario(sc, args.solver, out_dir=args.out)
    print(f"{sc.name}: {len(plan.t) - 1} stages of {plan.t[1] - plan.t[0]:g} s, "
          f"solver {args.solver}")
    for key, value in plan.checks.items():
        print(f"  {key}: {value}")
    return 0 if plan.checks.get("ok") else 1


if __name__ == "__main__":
    raise SystemExit(main())
