"""Why a closed-loop QP is hard for OSQP: its hard QPs replayed from other warm starts.

Usage (from the repository root)::

    .venv/bin/python benchmarks/osqp_warm_starts.py                  # bench-standard
    .venv/bin/python benchmarks/osqp_warm_starts.py --id corridor-s0-0011 --id clutter-s0-0063 \\
        --out results/osqp_warm_starts.md

Each scenario (a file, or a batch ID ``family-sS-NNNN`` of :mod:`npd_mpc.families`) runs in
closed loop with mpc-osqp as its strategy table says, the way ``npd-mpc batch`` runs it
(``--set NAME=VALUE`` overrides a setting, e.g. ``--set guided=false`` for the plain MPC). Every QP of the active candidate's closed-loop
steps is recorded with the warm start the backend gave it (primal guess, shifted duals) and the
ADMM step rho its OSQP workspace had then (OSQP adapts rho inside a solve and the workspace keeps
it from step to step). A QP is *hard* when it took more than ``--hard`` ADMM iterations.

Each hard QP is then solved again in a fresh OSQP workspace with the loop's options and rho, in
one solve: from the loop's own warm start ("replayed": the loop's count is lower where a solve
stopped at ``step_max_iter`` was retried from cold duals there), and from other starts:

- the exact primal solution ``x*`` with the loop's duals, the loop's primal guess with the exact
  duals ``y*``, and both (the exact solution: OSQP at 1e-9 with polishing);
- the loop's guess with only the last stage's input taken from ``x*`` (the input the shifted plan
  appends by repeating the old last one);
- the loop's warm start with rho 10x and 1/10x the loop's;
- a cold start ("cold": zero primal guess and duals, the settings' initial rho ``osqp_rho``):
  where it takes about as many iterations as the loop's warm start, the QP is hard for ADMM
  itself, not for want of a better warm start.

The mean iterations over the hard QPs, and in brackets how many of them each start makes easy
(``--hard`` iterations or fewer), tell where the iterations go: a start that makes most of them
easy names what the warm start lacks. The last column is what stopping a hard QP early would
apply: the largest error of the first input (the one the controller applies, in its own units,
m/s and rad/s) after ``--hard`` iterations from the loop's warm start, against ``x*``, median and
largest over the hard QPs. An open-loop analysis: a change it suggests still needs a
closed-loop batch on scenarios the reference batch does not hold.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from dataclasses import dataclass
from typing import Any

import numpy as np
import osqp
from _report import command, machine, publish
from _scenarios import add_arguments, scenarios

from npd_mpc import jit
from npd_mpc.errors import NpdMpcError
from npd_mpc.mpc import osqp_
from npd_mpc.run import run_scenario
from npd_mpc.scenario import Scenario

STARTS = ("replayed", "x*", "y*", "x*, y*", "last input*", "rho x10", "rho /10", "cold")


@dataclass
class Recorded:
    """One closed-loop QP of the active candidate, with its warm start and OSQP's rho then."""

    qp: Any
    x0: np.ndarray
    y0: np.ndarray
    iters: int
    rho: float
    #: the settings' initial rho (``osqp_rho``), a cold start's
    rho_init: float


def _rho(backend: Any) -> float:
    """The ADMM step rho of the backend's OSQP workspace (its initial setting when this OSQP
    version does not tell)."""
    ext = getattr(getattr(backend, "_solver", None), "_solver", None)
    try:
        return float(ext.get_settings().rho)  # type: ignore[union-attr]
    except AttributeError:
        return float(backend.options["rho"])


def record(sc: Scenario) -> tuple[list[Recorded], dict[str, Any], Any]:
    """The active candidate's closed-loop QPs of an mpc-osqp run of ``sc``, run as a batch runs
    it (:func:`npd_mpc.run.run_scenario`, no compilation): (records, the backend's OSQP options,
    the problem's layout or None when no QP was solved)."""
    recs: list[Recorded] = []
    options: dict[str, Any] = {}
    layout: list[Any] = []
    iterate = osqp_.OsqpBackend._iterate

    def spy(self: Any, qp: Any, x0: np.ndarray) -> Any:
        y0 = np.zeros(qp.A.shape[0]) if self._y is None else self._y.copy()
        rho = _rho(self)
        out = iterate(self, qp, x0)
        # the active candidate's closed-loop solves: timed, with a retry (not a comparison's,
        # not the warm-up's)
        if self.timed and self.retry:
            options.update({k: v for k, v in self.options.items() if k != "rho"},
                           time_limit=1e10, max_iter=self.rescue_cap)
            seen, x_seen = self.as_solved(qp, x0)  # about the backend's origin, as OSQP saw it
            kept = dataclasses.replace(seen, P=seen.P.copy(), A=seen.A.copy(),
                                       q=seen.q.copy(), l=seen.l.copy(), u=seen.u.copy())
            recs.append(Recorded(kept, np.array(x_seen, copy=True), y0, int(out[2]), rho,
                                 float(self.problem.settings.osqp_rho)))
            layout[:] = [self.problem.layout]
        return out

    osqp_.OsqpBackend._iterate = spy  # type: ignore[method-assign]
    try:
        with jit.suspended():
            run_scenario(sc, out_dir=None, figures=False)
    finally:
        osqp_.OsqpBackend._iterate = iterate  # type: ignore[method-assign]
    return recs, options, layout[0] if layout else None


def _solver(qp: Any, options: dict[str, Any], rho: float) -> osqp.OSQP:
    m = osqp.OSQP()
    m.setup(qp.P, qp.q, qp.A, np.maximum(qp.l, -1e30), np.minimum(qp.u, 1e30),
            **{**options, "rho": rho})
    return m


def exact(qp: Any) -> tuple[np.ndarray, np.ndarray] | None:
    """(x, y) of the QP to 1e-9 (OSQP with polishing), or None when OSQP does not solve it."""
    m = _solver(qp, {"verbose": False, "eps_abs": 1e-9, "eps_rel": 1e-9, "polishing": True,
                     "max_iter": 200000}, 0.1)
    res = m.solve(raise_error=False)
    if str(res.info.status) != "solved":
        return None
    return np.array(res.x, copy=True), np.array(res.y, copy=True)


def starts(r: Recorded, x: np.ndarray, y: np.ndarray, last: slice
           ) -> dict[str, tuple[np.ndarray, np.ndarray, float]]:
    """Per start of :data:`STARTS`: (primal guess, duals, rho)."""
    x_last = r.x0.copy()
    x_last[last] = x[last]
    return {"replayed": (r.x0, r.y0, r.rho), "x*": (x, r.y0, r.rho), "y*": (r.x0, y, r.rho),
            "x*, y*": (x, y, r.rho), "last input*": (x_last, r.y0, r.rho),
            "rho x10": (r.x0, r.y0, 10 * r.rho), "rho /10": (r.x0, r.y0, r.rho / 10),
            "cold": (np.zeros_like(r.x0), np.zeros_like(r.y0), r.rho_init)}


def analyse(sc: Scenario, hard: int) -> dict[str, Any]:
    """The row of one scenario: QPs, hard QPs, and per start the iterations of the hard ones."""
    recs, options, lay = record(sc)
    its = np.array([r.iters for r in recs], dtype=int)
    row: dict[str, Any] = {"name": sc.name, "qps": len(recs),
                           "median": float(np.median(its)) if its.size else float("nan"),
                           "hard": 0, "unsolved": 0, "loop": [], "first_input": [],
                           **{s: [] for s in STARTS}}
    if lay is None:
        return row
    last, first = lay.u(lay.horizon - 1), lay.u(0)
    for r in recs:
        if r.iters <= hard:
            continue
        sol = exact(r.qp)
        if sol is None:  # no exact answer to start from: counted apart
            row["unsolved"] += 1
            continue
        row["hard"] += 1
        row["loop"].append(r.iters)
        for name, (x0, y0, rho) in starts(r, *sol, last).items():
            m = _solver(r.qp, options, rho)
            m.warm_start(x=x0, y=y0)
            row[name].append(int(m.solve(raise_error=False).info.iter))
        m = _solver(r.qp, {**options, "max_iter": hard}, r.rho)
        m.warm_start(x=r.x0, y=r.y0)
        early = m.solve(raise_error=False).x
        row["first_input"].append(float(np.abs(early[first] - sol[0][first]).max()))
    return row


def _cell(values: list[int], hard: int) -> str:
    if not values:
        return "-"
    v = np.array(values)
    return f"{v.mean():.0f} ({int((v <= hard).sum())})"


def _error_cell(values: list[float]) -> str:
    if not values:
        return "-"
    return f"{np.median(values):.3f} / {np.max(values):.3f}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(ap)
    ap.add_argument("--hard", type=int, default=40,
                    help="a QP is hard above this many ADMM iterations (default 40)")
    ap.add_argument("--out", help="write the Markdown report here too")
    args = ap.parse_args(argv)
    try:
        chosen = scenarios(args)
    except NpdMpcError as e:
        print(e, file=sys.stderr)
        return 2
    head = ("| scenario | closed-loop QPs (median iterations) | hard QPs | in the loop | "
            + " | ".join(STARTS) + f" | first input after {args.hard}: error, median / max |")
    lines = [head, "|" + "---|" * (5 + len(STARTS))]
    for sc in chosen:
        row = analyse(sc, args.hard)
        hard_txt = f"{row['hard']}" + (f" (+{row['unsolved']} unsolved)" if row["unsolved"] else "")
        lines.append(f"| {row['name']} | {row['qps']} ({row['median']:.0f}) | {hard_txt} | "
                     f"{_cell(row['loop'], args.hard)} | "
                     + " | ".join(_cell(row[s], args.hard) for s in STARTS)
                     + f" | {_error_cell(row['first_input'])} |")
        print(lines[-1], flush=True)
    text = [f"# Where the hard closed-loop QPs' ADMM iterations go (more than {args.hard})", "",
            f"Machine: {machine()}, OSQP {osqp.__version__}", "",
            f"Command: `{command('osqp_warm_starts.py', argv)}`", "",
            "Per scenario, the active candidate's closed-loop QPs; for the hard ones, the mean "
            "ADMM iterations in the loop and from each start (in brackets: how many of them "
            f"take {args.hard} or fewer from that start). 'replayed' is the loop's own warm "
            "start and rho in a fresh workspace, in one solve (the loop's count is lower where "
            "a solve stopped at step_max_iter was retried from cold duals); x*, y*: the "
            "exact primal solution / duals; 'last input*': the loop's guess with the last "
            "stage's input from x*; rho x10, /10: the loop's warm start with another rho; cold: "
            "zero primal guess and duals, the initial rho. 'first input after "
            f"{args.hard}': the largest error of the applied input (m/s, rad/s) after "
            f"{args.hard} iterations from the loop's warm start, against x*. See the "
            "script's docstring.", "", *lines]
    publish(text, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
