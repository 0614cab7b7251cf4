"""MPC (both backends) against the thesis's analytic strategy ``auto`` on the thesis scenarios,
with the analytic feasibility test's verdict (DESIGN.md §5).

Usage (from the repository root)::

    .venv/bin/python benchmarks/mpc_vs_auto.py --out results/mpc_vs_auto.md

For each scenario: the feasibility test (feasible, T_bar, Tc), then closed-loop runs (full-model
plant, stop on collision) of ``auto``, ``mpc-osqp`` and ``mpc-ipopt``, reporting success, minimum
clearance, max grasp error, max object path error and the MPC's median solve time. The check the
issue asks for: where the test says feasible, the MPC avoids the obstacle too.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import sys
from pathlib import Path

from npd_mpc.feasibility import feasibility_test
from npd_mpc.run import run_scenario
from npd_mpc.scenario import load_scenario

DEFAULT = ["thesis-reconfiguration", "thesis-offset", "thesis-potential", "four-robots-diagonal"]


def _f(v: object, fmt: str) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return format(v, fmt)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenarios", nargs="*", default=DEFAULT)
    ap.add_argument("--strategies", nargs="+", default=["auto", "mpc-osqp", "mpc-ipopt"])
    ap.add_argument("--out", help="write the table as Markdown to this file")
    args = ap.parse_args(argv)
    lines = [
        "# MPC against the analytic strategy `auto` on the thesis scenarios", "",
        f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs. "
        "Command: `.venv/bin/python benchmarks/mpc_vs_auto.py --out results/mpc_vs_auto.md`", "",
        "| scenario | test feasible | T_bar [s] | Tc [s] | strategy | success | min clearance [m] "
        "| max grasp error [m] | max path error [m] | median solve [ms] | failures | status |",
        "|" + "---|" * 12,
    ]
    agree = []
    for name in args.scenarios:
        sc = load_scenario(name)
        try:
            rep = feasibility_test(sc)
            feas, tbar, tc = rep.feasible, getattr(rep, "T_bar", None), rep.Tc
        except Exception as e:  # noqa: BLE001 - a scenario the test cannot assess
            feas, tbar, tc = None, None, None
            print(f"{name}: feasibility test not applicable ({e})", file=sys.stderr)
        for kind in args.strategies:
            m = run_scenario(sc, kind, figures=False).metrics
            st = m.get("solve_time_ms") or {}
            lines.append(
                f"| {name} | {'-' if feas is None else ('yes' if feas else 'no')} | "
                f"{_f(tbar, '.2f')} | {_f(tc, '.2f')} | {kind} | {'yes' if m['success'] else 'no'} "
                f"| {_f(m.get('min_clearance'), '.4f')} | {_f(m.get('max_grasp_error'), '.1e')} | "
                f"{_f(m.get('max_object_path_error'), '.3f')} | {_f(st.get('median'), '.1f')} | "
                f"{m.get('failure_count', '-')} | {m['status']} |"
            )
            print(lines[-1], flush=True)
            if kind.startswith("mpc") and feas:
                agree.append(bool(m["success"]))
    lines += ["", f"Where the analytic test says feasible, the MPC avoided the obstacle in "
              f"{sum(agree)} of {len(agree)} runs."]
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
