"""Success per family of the MPC with and without the guidance layer, side by side in one run.

Usage (from the repository root)::

    .venv/bin/python benchmarks/guided_vs_plain.py --count 320 --seed 0 --workers 2 \\
        --out results/guided_vs_plain.md

Every scenario of the seeded families (``npd_mpc.families.generate_batch``) runs with
``mpc-osqp`` twice: ``guided = false`` (the plain MPC tracking the commanded velocity, what the
package had before the guidance layer) and the default guided MPC, both judged by the same
definition of success (arrival, no contact, grasp kept). Printed / written: success per family
and overall with 95 % Wilson intervals, the median of the per-run median step time [ms], the
runs in which the wall-time budget (``qp_budget``) cut a solve short, and, for the guided MPC,
the routes it started on. This is a benchmark, not a test: its figures depend on the machine
(stated in the output). Only the wall-time stops make a run's outcome depend on the machine's
load (the iteration budgets are deterministic), so the runs that failed with such stops are
listed by name: on a slower or busier host, those are the ones to suspect of a changed outcome.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import sys
import time
from collections import Counter, defaultdict
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

VARIANTS = {"plain": {"guided": False}, "guided": {}}


def _run(job: tuple[dict[str, Any], str, str]) -> dict[str, Any]:
    data, sid, variant = job
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from npd_mpc import jit
    from npd_mpc.run import run_scenario
    from npd_mpc.scenario import scenario_from_dict

    sc = scenario_from_dict(data, sid).with_strategy("mpc-osqp")
    sc = sc.model_copy(update={"strategy": sc.strategy.model_copy(update=VARIANTS[variant])})
    with jit.suspended():  # as in a batch: runs too short to earn a compilation back
        m = run_scenario(sc, figures=False).metrics
    route = (m.get("mpc_route") or {}).get("initial", "")
    return {"id": sid, "family": sid.rsplit("-s", 1)[0], "variant": variant,
            "success": bool(m["success"]), "status": m["status"],
            "collided": bool(m["collided"]), "min_clearance": float(m["min_clearance"]),
            "step_ms": (m.get("solve_time_ms") or {}).get("median", math.nan),
            "time_stop_steps": int(m.get("time_stop_steps", 0)),
            "route": route.split(" ")[0] if route else ""}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=80, help="scenarios in all (round-robin)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--family", default="all")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, help="write the tables as Markdown to this file")
    args = ap.parse_args(argv)
    from npd_mpc.families import generate_batch
    from npd_mpc.report import wilson

    gens = generate_batch(args.family, args.count, args.seed)
    jobs = [(g.data, g.scenario_id, v) for g in gens for v in VARIANTS]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(args.workers) as pool:
        rows = list(tqdm(pool.map(_run, jobs, chunksize=1), total=len(jobs), desc="runs",
                         unit="run"))
    wall = time.perf_counter() - t0
    by: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        by[(r["variant"], r["family"])].append(r)
        by[(r["variant"], "all")].append(r)
    fams = sorted({r["family"] for r in rows}) + ["all"]
    lines = [
        f"# Guided against plain MPC (mpc-osqp), {args.count} scenarios, seed {args.seed}",
        "",
        f"Machine: {platform.machine()}, {os.cpu_count()} CPUs, {platform.system()} "
        f"{platform.release()}, Python {sys.version.split()[0]}; {args.workers} workers, "
        f"{wall:.0f} s wall time.",
        "",
        f"Command: `python benchmarks/guided_vs_plain.py --count {args.count} --seed "
        f"{args.seed} --family {args.family} --workers {args.workers}`",
        "",
        "| family | plain MPC success | guided MPC success | plain contacts | guided contacts "
        "| step median [ms] plain / guided | runs with wall-time stops plain / guided |",
        "|---|---|---|---|---|---|---|",
    ]
    for f in fams:
        cells = []
        for v in VARIANTS:
            rs = by[(v, f)]
            k, n = sum(r["success"] for r in rs), len(rs)
            lo, hi = wilson(k, n)
            cells.append(f"{k}/{n} = {100 * k / n:.1f} % [{100 * lo:.0f}, {100 * hi:.0f}]")
        contacts = [str(sum(r["collided"] for r in by[(v, f)])) for v in VARIANTS]
        steps = [f"{np.nanmedian([r['step_ms'] for r in by[(v, f)]]):.1f}" for v in VARIANTS]
        stopped = [str(sum(r["time_stop_steps"] > 0 for r in by[(v, f)])) for v in VARIANTS]
        lines.append(f"| {f} | {cells[0]} | {cells[1]} | {contacts[0]} | {contacts[1]} | "
                     f"{' / '.join(steps)} | {' / '.join(stopped)} |")
    status = {v: Counter(r["status"] for r in by[(v, "all")]) for v in VARIANTS}
    lines += ["", "Outcomes: " + "; ".join(f"{v}: {dict(c)}" for v, c in status.items()),
              "", "Routes the guided MPC started on: "
              + str(dict(Counter(r["route"] for r in by[("guided", "all")]))), ""]
    touched = sorted((r["variant"], r["id"], r["min_clearance"]) for r in rows if r["collided"])
    if touched:
        lines += ["Contacts (variant, scenario, min clearance [m]): "
                  + ", ".join(f"{v} {i} ({c:+.4f})" for v, i, c in touched), ""]
    cut = sorted((r["variant"], r["id"], r["time_stop_steps"]) for r in rows
                 if r["time_stop_steps"] > 0 and not r["success"])
    lines += ["Failed runs with wall-time stops (variant, scenario, steps cut): "
              + (", ".join(f"{v} {i} ({k})" for v, i, k in cut) if cut else "none"), ""]
    text = "\n".join(lines)
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
