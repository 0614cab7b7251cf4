"""Whose is a run's step-time tail, the algorithm's or the machine's: runs repeated, per-step minima.

Usage (from the repository root)::

    .venv/bin/python benchmarks/step_tails.py                          # bench-standard
    .venv/bin/python benchmarks/step_tails.py --id clutter-s0-0063 --id corridor-s0-0011 \\
        --repeat 3 --out results/step_tails.md

Each scenario (a file, or a batch ID ``family-sS-NNNN``; ``--set NAME=VALUE`` overrides a
setting) runs ``--repeat`` times in closed loop with mpc-osqp, the way ``npd-mpc batch`` runs it
(:func:`npd_mpc.run.run_scenario`, no compilation), in rounds: every scenario once, then every
scenario again, so that a slow spell of the machine does not fall on all of one scenario's
repeats. The tail targets of a step's CPU time are
p95 <= 2 x median and max <= 5 x median (issue 11).

The runs are deterministic: every repeat solves the same QPs with the same ADMM iterations (the
script checks the iteration sequences and says when they differ, e.g. when a wall-time limit
struck). So a step's CPU time differs between repeats only by what the machine does to it (other
tenants of the host, caches, clock frequency), and the minimum over the repeats is the step's own
cost with most of that taken out. Reported per scenario:

- the ratios of each repeat (what one batch run records) and of the per-step minima;
- the steps above 2 x median of the minima, as a share of the steps (more than 5 % puts the p95
  above 2 x median), with their median ADMM iterations against the median step's: a share above
  5 % is a stretch of hard QPs, not a few outliers, and only cheaper (or capped) QPs there
  lower it; and which steps they are (the run's MPC steps from 0, in runs of consecutive
  steps): a stretch from step 0 is the start, where the team gathers speed;
- the machine's noise floor: the run's hardest active QP solved again and again from its warm
  start in one OSQP workspace for ``--floor`` seconds, p95 / median of identical work.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import osqp
from _report import command, load_average, machine, publish
from _scenarios import add_arguments, scenarios

from npd_mpc import jit
from npd_mpc import run as run_module
from npd_mpc.errors import NpdMpcError
from npd_mpc.mpc import osqp_
from npd_mpc.scenario import Scenario

#: the tail targets: p95 and max of a run's step times over its median
P95_TARGET, MAX_TARGET = 2.0, 5.0


@contextlib.contextmanager
def watched() -> Iterator[dict[str, Any]]:
    """While open, the controller :func:`npd_mpc.run.run_scenario` builds (``"controller"``)
    and the hardest active-candidate QP it solves in a step (``"qp"``: the QP, primal guess,
    duals, OSQP options, iterations)."""
    seen: dict[str, Any] = {}
    build, iterate = run_module.build_controller, osqp_.OsqpBackend._iterate

    def spy_build(*args: Any, **kwargs: Any) -> Any:
        seen["controller"] = build(*args, **kwargs)
        return seen["controller"]

    def spy_iterate(self: Any, qp: Any, x0: np.ndarray) -> Any:
        y0 = np.zeros(qp.A.shape[0]) if self._y is None else self._y.copy()
        out = iterate(self, qp, x0)
        if self.timed and self.retry and out[2] > seen.get("qp", (0,) * 5)[4]:
            seen["qp"] = (qp, np.array(x0, copy=True), y0, dict(self.options), int(out[2]))
        return out

    run_module.build_controller = spy_build  # type: ignore[assignment]
    osqp_.OsqpBackend._iterate = spy_iterate  # type: ignore[method-assign]
    try:
        yield seen
    finally:
        run_module.build_controller = build  # type: ignore[assignment]
        osqp_.OsqpBackend._iterate = iterate  # type: ignore[method-assign]


def noise_floor(recorded: tuple[Any, ...], seconds: float) -> float:
    """p95 / median of the CPU time of one QP solved again and again from the same warm start
    (the loop's options, no wall-time limit) for ``seconds``."""
    qp, x0, y0, options, _ = recorded
    m = osqp.OSQP()
    m.setup(qp.P, qp.q, qp.A, np.maximum(qp.l, -1e30), np.minimum(qp.u, 1e30),
            **{**options, "time_limit": 1e10})
    times: list[float] = []
    end = time.perf_counter() + seconds
    while time.perf_counter() < end or len(times) < 20:
        m.warm_start(x=x0, y=y0)
        t = time.thread_time()
        m.solve(raise_error=False)
        times.append(time.thread_time() - t)
    t_arr = np.array(times)
    return float(np.percentile(t_arr, 95) / np.median(t_arr))


def ratios(t: np.ndarray) -> tuple[float, float, float]:
    """(median [ms], p95 / median, max / median) of step times ``t``."""
    med = float(np.median(t))
    return med, float(np.percentile(t, 95)) / med, float(t.max()) / med


def run_once(sc: Scenario) -> tuple[np.ndarray, np.ndarray, tuple[Any, ...] | None]:
    """One closed-loop run of ``sc``: its steps' CPU times [ms], their ADMM iterations, and
    its hardest active QP (None when it solved none)."""
    with watched() as seen, jit.suspended():
        run_module.run_scenario(sc, out_dir=None, figures=False)
    steps = [r for r in seen["controller"].results if "solve_cpu_ms" in r]
    return (np.array([r["solve_cpu_ms"] for r in steps]),
            np.array([r["iterations"] for r in steps], dtype=int), seen.get("qp"))


def analyse(sc: Scenario, runs: list[tuple[np.ndarray, np.ndarray, tuple[Any, ...] | None]],
            floor_s: float) -> dict[str, Any]:
    """One scenario's row from its repeated ``runs`` (:func:`run_once`): their per-step minima
    and the noise floor."""
    times = [t for t, _, _ in runs]
    iters = [i for _, i, _ in runs]
    hardest = next((q for _, _, q in runs if q is not None), None)
    n = min(len(t) for t in times)
    deterministic = all(len(i) == len(iters[0]) and (i == iters[0]).all() for i in iters)
    t_min = np.min([t[:n] for t in times], axis=0)
    med, p95, mx = ratios(t_min)
    slow = t_min > P95_TARGET * med
    its = iters[0][:n]
    return {
        "name": sc.name, "robots": sc.build_team().n_robots, "steps": n,
        "deterministic": deterministic, "each": [ratios(t)[1:] for t in times],
        "median": med, "p95": p95, "max": mx, "slow_share": float(slow.mean()),
        "slow_its": float(np.median(its[slow])) if slow.any() else float("nan"),
        "median_its": float(np.median(its)),
        "slow_steps": stretches(np.flatnonzero(slow)),
        "floor": noise_floor(hardest, floor_s) if hardest is not None else float("nan"),
    }


def stretches(steps: np.ndarray) -> str:
    """Step indices as runs of consecutive steps, e.g. ``0-14, 39-45, 62``."""
    if steps.size == 0:
        return ""
    cuts = np.flatnonzero(np.diff(steps) > 1) + 1
    return ", ".join(f"{g[0]}" if g.size == 1 else f"{g[0]}-{g[-1]}"
                     for g in np.split(steps, cuts))


def within(p95: float, mx: float) -> bool:
    """Both tail targets met."""
    return p95 <= P95_TARGET and mx <= MAX_TARGET


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(ap)
    ap.add_argument("--repeat", type=int, default=3, help="closed-loop runs per scenario (>= 2)")
    ap.add_argument("--floor", type=float, default=3.0,
                    help="seconds of the noise-floor measurement per scenario (default 3)")
    ap.add_argument("--out", help="write the Markdown report here too")
    args = ap.parse_args(argv)
    if args.repeat < 2:
        print("--repeat: at least 2 runs, to take per-step minima over", file=sys.stderr)
        return 2
    try:
        chosen = scenarios(args)
    except NpdMpcError as e:
        print(e, file=sys.stderr)
        return 2
    lines = ["| scenario | N | steps | same iterations in every repeat | each repeat: p95 / "
             "median, max / median | per-step minima: median [ms], p95 / median, max / median "
             "| within both targets: repeats / minima | steps above 2 x median (iterations: "
             "theirs / median step's; which) | noise floor: p95 / median of one QP |",
             "|" + "---|" * 9]
    # the repeats in rounds over the scenarios, so that a slow spell of the machine (minutes on a
    # shared host) falls on different scenarios' repeats rather than on all of one scenario's
    runs: list[list[Any]] = [[] for _ in chosen]
    for _ in range(args.repeat):
        for sc, done in zip(chosen, runs):
            done.append(run_once(sc))
    rows = []
    for sc, done in zip(chosen, runs):
        r = analyse(sc, done, args.floor)
        rows.append(r)
        each = "; ".join(f"{a:.2f}, {b:.2f}" for a, b in r["each"])
        n_ok = sum(within(a, b) for a, b in r["each"])
        slow = (f"{100 * r['slow_share']:.1f} % ({r['slow_its']:.0f} / {r['median_its']:.0f}; "
                f"steps {r['slow_steps']})" if r["slow_share"] else "none")
        lines.append(
            f"| {r['name']} | {r['robots']} | {r['steps']} | "
            f"{'yes' if r['deterministic'] else 'no'} | {each} | {r['median']:.2f}, "
            f"{r['p95']:.2f}, {r['max']:.2f} | {n_ok} of {len(r['each'])} / "
            f"{'yes' if within(r['p95'], r['max']) else 'no'} | {slow} | {r['floor']:.2f} |")
        print(lines[-1], flush=True)
    text = ["# Step-time tails: the algorithm's or the machine's (runs repeated, per-step minima)",
            "", f"Machine: {machine()}, OSQP {osqp.__version__}; load average at start "
            f"{load_average()}", "", f"Command: `{command('step_tails.py', argv)}`", "",
            f"Each scenario ran {args.repeat} times (in rounds over the scenarios) with mpc-osqp "
            "as a batch runs it; step "
            "times are the MPC step's CPU time. The per-step minimum over the repeats is the "
            "step's cost with most of the machine's noise taken out (the repeats solve the same "
            "QPs with the same iterations). Targets: p95 <= 2 x median, max <= 5 x median. "
            "'Steps above 2 x median': of the per-step minima; more than 5 % of them puts the "
            "p95 above the target; 'which' numbers the run's MPC steps from 0. Noise floor: the run's hardest QP solved again and again "
            "from its warm start. See the script's docstring.", "", *lines]
    publish(text, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
