"""Do reconfiguration plans hold in closed loop? (issue 12, item 7). Prints the machine and a
table; writes nothing into the repository.

    .venv/bin/python benchmarks/closed_loop_plans.py                     # 80 scenarios over all families, seed 3
    .venv/bin/python benchmarks/closed_loop_plans.py --count 20 --seed 5 --strategies reconfiguration

For every generated scenario (``npd_mpc.families.generate_batch``; never seed 0, the reference
batch) and strategy, one run through :func:`npd_mpc.run.run_scenario` (no files). Reported per
strategy: runs, successes, runs that made contact, runs that ended below the strategy's margin
(no contact), refused plans (``status`` infeasible), plans whose certified closed-loop clearance
bound exceeds the simulated minimum (must be 0), the mean wall time of a run and the mean time
of the planning step (``plan_reconfiguration`` alone for ``reconfiguration``, the feasibility test,
which plans, for ``auto``) [ms]. For ``auto``: how often it chose reconfiguration.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from collections import defaultdict
from typing import Any

import numpy as np

from npd_mpc.families import generate_batch
from npd_mpc.feasibility import feasibility_test
from npd_mpc.run import run_scenario
from npd_mpc.strategies.reconfiguration import plan_reconfiguration


def _plan_time(sc: Any, kind: str) -> float:
    """Wall time [s] of the planning step alone (the exception of a refused plan included)."""
    team, world, q0 = sc.build_team(), sc.build_world(), sc.q0_array()
    s = sc.with_strategy(kind).strategy
    t = time.perf_counter()
    if kind == "auto":
        feasibility_test(sc.with_strategy(kind))
    else:
        try:
            kw: dict[str, Any] = {"margin": s.margin, "mu": s.mu}
            import inspect

            params = inspect.signature(plan_reconfiguration).parameters
            for k, v in (("gamma", s.gamma), ("eps1", s.eps1), ("dt", sc.dt),
                         ("control_period", sc.control_period)):
                if k in params:
                    kw[k] = v
            plan_reconfiguration(team, q0, world, sc.command_velocity(), sc.duration, **kw)
        except Exception:  # noqa: BLE001 - a refused plan is timed as well
            pass
    return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--families", default="all")
    ap.add_argument("--count", type=int, default=80, help="scenarios in all (round robin over the families)")
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--strategies", default="reconfiguration,auto")
    ap.add_argument("--list", action="store_true", help="also list the runs that made contact")
    a = ap.parse_args()
    print(f"machine: {platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}")
    scenarios = generate_batch(a.families, a.count, a.seed)
    stats: dict[str, dict[str, Any]] = defaultdict(lambda: defaultdict(float))
    contacts: list[str] = []
    for g in scenarios:
        sc = g.scenario()
        for kind in a.strategies.split(","):
            st = stats[kind]
            out = run_scenario(sc, kind)
            m = out.metrics
            margin = sc.with_strategy(kind).strategy.margin
            st["runs"] += 1
            st["success"] += bool(m["success"])
            st["wall"] += m["wall_time"]
            st["plan"] += _plan_time(sc, kind)
            st["infeasible"] += m["status"] == "infeasible"
            if m.get("collided"):
                st["contact"] += 1
                contacts.append(f"{g.scenario_id}/{kind}: {m['reason']}")
            elif m.get("min_clearance") is not None and m["min_clearance"] < margin - 1e-9:
                st["below_margin"] += 1
            cl = (m.get("plan") or {}).get("closed_loop_clearance")
            if cl is not None and m.get("min_clearance") is not None:
                st["bound_above_run"] += cl > m["min_clearance"] + 1e-9  # must stay 0
            if kind == "auto":
                st["chose_reconfiguration"] += m.get("auto_choice") == "reconfiguration"
            st["min_clearance"] = min(st.get("min_clearance", np.inf),
                                      m["min_clearance"] if m.get("min_clearance") is not None
                                      else np.inf)
    print(f"{len(scenarios)} scenarios ({a.families}, round robin over the families, seed {a.seed})\n")
    print("| strategy | runs | success | contact | below margin | refused | auto chose reconf. "
          "| certified bound above the run | run [ms] | planning [ms] |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for kind, st in stats.items():
        n = st["runs"]
        print(f"| {kind} | {n:.0f} | {st['success']:.0f} | {st['contact']:.0f} | "
              f"{st['below_margin']:.0f} | {st['infeasible']:.0f} | "
              f"{st['chose_reconfiguration']:.0f} | {st['bound_above_run']:.0f} | "
              f"{1e3 * st['wall'] / n:.1f} | "
              f"{1e3 * st['plan'] / n:.1f} |")
    if a.list and contacts:
        print("\ncontacts:\n" + "\n".join(contacts))


if __name__ == "__main__":
    main()
