"""Hard QPs per setting, counted over generated scenarios: a screen the machine's noise cannot move.

Usage (from the repository root)::

    .venv/bin/python benchmarks/hard_qps.py --seed 41 --count 10 \\
        --variant default: --variant w_internal-0.3:w_internal=0.3 --out /tmp/hard_qps.md

A batch records each run's step *times*, and whether a run keeps p95 <= 2 x median and
max <= 5 x median (issue 11) moves with the machine's load: of 320 runs, a few change sides
between two batches of the same code (``results/step_tails.md`` takes the noise apart). A
change to the MPC that moves the count by five runs is therefore not seen in one batch. The ADMM
iterations of a run do not depend on the machine (every QP is the same, and so is its count),
unless a QP runs to the wall-time budget ``qp_budget``: they are the part of the tail the
algorithm owns. So every variant runs with ``qp_budget`` = ``--qp-budget`` (10 x the solve
period, its largest) unless it sets its own: with the scenarios' own (1), two runs of seed 7's
80 scenarios differed in one step of 14,228 (1 against 5 iterations), and two runs of
``trust_region = 1.0`` on 80 others in 429 against 471 hard QPs and one arrival. With
``qp_budget`` 10, two runs of the command in ``results/hard_qps.md``, the second while the test
suite ran beside it, gave the same figures in every column but the timed verdicts (which moved
by one or two runs in 80).

Every scenario of ``--family`` (default: all four) x ``--count`` indices x ``--seed`` seeds,
generated as ``npd-mpc batch`` generates it (:mod:`npd_mpc.families`), runs in closed loop with
mpc-osqp under every ``--variant`` (``NAME:KEY=VALUE,...``: strategy settings over the
scenario's; ``NAME:`` alone is the scenario's own), the way a batch runs it
(:func:`npd_mpc.run.run_scenario`, no compilation), ``--workers`` at a time. Reported per
variant:

- runs within both tail targets, on *modelled* step times (:func:`modelled_times`: each step's
  CPU time fitted to its iterations and comparisons, the machine's slow spells left out of the
  fit) and on the measured ones. Checked against the batches of the same code and seeds
  (seeds 7 and 13, 80 runs each): the modelled verdict agreed with the batch's on 79 and 76
  runs, the measured one (this script's own run) on 78 and 76;
- hard QPs, the figure the machine cannot move: steps whose QP took more than ``--hard`` x the
  run's median iterations (and more than 3 x OSQP's check_termination, 15, so that a run of
  5-iteration steps does not call 20 hard), in all and as a share of the steps, and the runs
  with at most 5 % hard steps. The share is a stricter test than the times': a hard step's
  fixed costs (clearances, linearisation) are a median step's, so a 3 x QP is often less than a
  2 x step (in the seed-7 check above, 64 runs had at most 5 % hard steps, 78 kept the times);
- arrivals, the lowest minimum clearance, the runs whose minimum clearance is below their
  scenario's margin, and the total ADMM iterations: the closed loops are a batch's (with
  ``--qp-budget 0``, on seeds 7, 13, 29 and 31, 80 runs each: 315 arrivals, lowest clearance
  0.0357 m and 37 runs below the margin, as in their ``npd-mpc batch``).

``--csv`` writes every run's figures. Only the variants of one run of this script compare. A
change it favours still needs a batch on seeds that chose nothing. It runs 80 scenarios in
about 85 s on 2 cores (a batch of them, with its store and report, about 3 min).
"""

from __future__ import annotations

import argparse
import sys
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
from _report import command, machine, publish
from osqp_settings import parse_variant
from step_tails import watched
from tqdm import tqdm

from npd_mpc import families, jit
from npd_mpc import run as run_module
from npd_mpc.errors import NpdMpcError

#: a step is hard above this many iterations whatever the run's median (3 x check_termination)
HARD_FLOOR = 15
#: the share of hard steps above which a run's p95 step can no longer be held to 2 x its median by
#: the iterations alone (a stricter test than the times': see the module docstring)
HARD_SHARE = 0.05


@dataclass(frozen=True)
class Job:
    """One closed-loop run: a variant's settings on one generated scenario."""

    variant: str
    settings: dict[str, Any]
    family: str
    seed: int
    index: int


def run_job(job: Job) -> dict[str, Any]:
    """The ADMM iterations of ``job``'s closed-loop steps, its arrival and clearances."""
    sc = families.generate(job.family, job.seed, job.index).scenario()
    sc = sc.with_strategy("mpc-osqp").with_settings(job.settings)
    with watched() as seen, jit.suspended():
        out = run_module.run_scenario(sc, out_dir=None, figures=False)
    ctrl = seen.get("controller")
    steps = [r for r in getattr(ctrl, "results", []) if "solve_cpu_ms" in r]
    its = [int(r["iterations"]) for r in steps]
    m = out.metrics
    return {"variant": job.variant, "id": families.scenario_id(job.family, job.seed, job.index),
            "iterations": its, "cpu_ms": [float(r["solve_cpu_ms"]) for r in steps],
            "candidates": [int(r.get("candidates_solved", 1)) for r in steps],
            "success": bool(m.get("success")),
            "min_clearance": m.get("min_clearance"), "margin": float(sc.strategy.margin)}


def hard_steps(its: list[int], factor: float) -> int:
    """How many of a run's steps took more than ``factor`` x its median iterations (and more
    than :data:`HARD_FLOOR`)."""
    if not its:
        return 0
    a = np.asarray(its, dtype=float)
    return int((a > max(factor * float(np.median(a)), HARD_FLOOR)).sum())


def modelled_times(r: dict[str, Any]) -> np.ndarray:
    """A run's step times [ms] as its iterations and comparisons make them: the CPU time of each
    step fitted as ``a + b * iterations + c * (candidates solved - 1)`` by least squares over
    the run's steps, three times with the steps more than 4 robust standard deviations off the
    fit left out (the machine's slow spells), then evaluated at every step. The machine sets
    a, b and c; which steps are slow, and by how much relative to the median, the iterations do."""
    its = np.asarray(r["iterations"], dtype=float)
    cpu = np.asarray(r["cpu_ms"], dtype=float)
    x = np.stack([np.ones_like(its), its, np.asarray(r["candidates"], dtype=float) - 1.0], 1)
    keep = np.ones(its.size, dtype=bool)
    coef = np.zeros(3)
    for _ in range(3):
        coef = np.linalg.lstsq(x[keep], cpu[keep], rcond=None)[0]
        res = cpu - x @ coef
        keep = np.abs(res) <= 4.0 * 1.4826 * float(np.median(np.abs(res[keep]))) + 1e-9
    return np.asarray(x @ np.maximum(coef, 0.0))


def within_targets(times: np.ndarray) -> bool:
    """p95 <= 2 x median and max <= 5 x median (issue 11)."""
    med = float(np.median(times))
    return bool(np.percentile(times, 95) <= 2.0 * med and times.max() <= 5.0 * med)


def summarise(rows: list[dict[str, Any]], factor: float) -> dict[str, Any]:
    """One variant's figures (module docstring) from its runs ``rows``."""
    steps = sum(len(r["iterations"]) for r in rows)
    hard = [hard_steps(r["iterations"], factor) for r in rows]
    clear = [r["min_clearance"] for r in rows if r["min_clearance"] is not None]
    return {
        "runs": len(rows), "steps": steps, "hard": sum(hard),
        "share": sum(hard) / steps if steps else 0.0,
        "runs_ok": sum(h <= HARD_SHARE * len(r["iterations"]) for h, r in zip(hard, rows)),
        "within_model": sum(within_targets(modelled_times(r)) for r in rows if r["iterations"]),
        "within_measured": sum(within_targets(np.asarray(r["cpu_ms"])) for r in rows
                               if r["iterations"]),
        "arrived": sum(r["success"] for r in rows),
        "lowest": min(clear) if clear else float("nan"),
        "below": sum(r["min_clearance"] is not None and r["min_clearance"] < r["margin"]
                     for r in rows),
        "iterations": sum(sum(r["iterations"]) for r in rows),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--family", default="all", help="families, comma-separated (default: all)")
    ap.add_argument("--seed", type=int, action="append", default=[],
                    help="family seed (repeatable; default 41)")
    ap.add_argument("--count", type=int, default=10, help="scenarios per family and seed")
    ap.add_argument("--variant", action="append", default=[], metavar="NAME:KEY=VALUE,...",
                    help="strategy settings to compare (repeatable; default: 'default:', the "
                    "scenarios' own)")
    ap.add_argument("--hard", type=float, default=3.0,
                    help="a QP is hard above this many times its run's median iterations")
    ap.add_argument("--qp-budget", type=float, default=10.0,
                    help="qp_budget of every variant that does not set it (default 10, its "
                    "largest: a QP that runs to the wall-time budget makes a run depend on the "
                    "machine; 0: the scenarios' own)")
    ap.add_argument("--workers", type=int, default=2, help="runs at a time (processes)")
    ap.add_argument("--out", help="write the Markdown table here too")
    ap.add_argument("--csv", help="write one row per run here (variant, id, steps, hard QPs, "
                    "median and max iterations, arrival, min clearance)")
    args = ap.parse_args(argv)
    if args.count < 1 or args.workers < 1:
        raise SystemExit("--count and --workers: at least 1")
    try:
        fams = families.parse_families(args.family)
    except NpdMpcError as e:
        raise SystemExit(f"--family: {e}") from None
    variants = [parse_variant(v) for v in args.variant or ["default:"]]
    if args.qp_budget > 0:
        variants = [(name, {"qp_budget": args.qp_budget, **over}) for name, over in variants]
    seeds = args.seed or [41]
    jobs = [Job(name, over, f, s, i) for name, over in variants for s in seeds for f in fams
            for i in range(args.count)]
    rows: list[dict[str, Any]] = []
    try:
        with ProcessPoolExecutor(max_workers=args.workers) as pool:
            for row in tqdm(pool.map(run_job, jobs), total=len(jobs), desc="runs", unit="run"):
                rows.append(row)
    except NpdMpcError as e:  # a setting the scenarios reject
        print(f"error: {e}", file=sys.stderr)
        return 2
    lines = [
        f"# Hard QPs per setting ({len(jobs) // len(variants)} generated scenarios: "
        f"{', '.join(fams)} x {args.count} x seed {', '.join(map(str, seeds))})", "",
        f"Machine: {machine()} (the counts do not depend on it)", "",
        f"Command: `{command('hard_qps.py', argv)}`", "",
        f"A QP is hard above {args.hard:g} x its run's median ADMM iterations (and above "
        f"{HARD_FLOOR}). 'Modelled' step times: each run's CPU times fitted to its iterations "
        "and comparisons; 'runs with <= 5 % hard steps' is a stricter test than the times' "
        "(a hard step's fixed costs are a median step's). Arrivals and clearances are the "
        "closed loops'. See the script's docstring.", "",
        "| variant | settings | runs | within both targets: modelled / measured | steps | hard "
        "QPs (share of steps) | runs with <= 5 % hard steps | arrived | lowest min clearance [m] "
        "| runs below their margin | ADMM iterations |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, over in variants:
        s = summarise([r for r in rows if r["variant"] == name], args.hard)
        shown = ", ".join(f"{k}={v}" for k, v in over.items()) or "the scenarios' own"
        lines.append(f"| {name} | {shown} | {s['runs']} | {s['within_model']} / "
                     f"{s['within_measured']} | {s['steps']} | {s['hard']} "
                     f"({100 * s['share']:.1f} %) | {s['runs_ok']} | {s['arrived']} | "
                     f"{s['lowest']:.4f} | {s['below']} | {s['iterations']} |")
    publish(lines, args.out)
    if args.csv:
        write_runs(rows, args.hard, args.csv)
    return 0


def write_runs(rows: list[dict[str, Any]], factor: float, path: str) -> None:
    """One CSV row per run (pandas: the package's table library)."""
    import pandas as pd

    table = pd.DataFrame([{
        "variant": r["variant"], "id": r["id"], "steps": len(r["iterations"]),
        "hard_qps": hard_steps(r["iterations"], factor),
        "within_modelled": within_targets(modelled_times(r)) if r["iterations"] else None,
        "median_iterations": float(np.median(r["iterations"])) if r["iterations"] else None,
        "max_iterations": max(r["iterations"], default=None), "success": r["success"],
        "min_clearance_m": r["min_clearance"]} for r in rows])
    table.to_csv(path, index=False)


if __name__ == "__main__":
    sys.exit(main())
