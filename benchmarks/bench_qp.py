"""Per-QP time and accuracy of every available QP solver on the MPC's own QPs, side by side.

Usage (from the repository root; the optional solvers are the ``qp`` extra)::

    .venv/bin/pip install -e '.[qp]'
    .venv/bin/python benchmarks/bench_qp.py                       # bench-standard, 20 QPs
    .venv/bin/python benchmarks/bench_qp.py --scenario SCEN.toml --qps 30 --out results/bench_qp.md

The QPs are those of a closed-loop mpc-osqp run on the scenario (every k-th of them, so that they
cover the approach, the avoidance and the way on). Each solver gets every QP cold through
qpsolvers (the form :func:`npd_mpc.mpc.qpsolvers_.to_qpsolvers` builds); "osqp (real time)" is
the package's own warm-started OSQP at its closed-loop tolerance, timed in the loop. Accuracy
against a reference solution (Clarabel at tolerances 1e-10, cross-checked against PIQP when both
are installed): the largest deviation of the first input u_0 (what the controller applies), the
largest primal residual, and the relative cost gap. HiGHS, Clarabel and SCS get ``--cap`` seconds
as their own time limit per QP; any solver is stopped after a QP that took longer than ``--cap``
(its row says so).
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
from _report import command, machine, publish

from npd_mpc.mpc import MpcSettings
from npd_mpc.mpc.controller import MpcController
from npd_mpc.mpc.problem import MpcProblem
from npd_mpc.mpc.qpsolvers_ import available, to_qpsolvers
from npd_mpc.scenario import load_scenario
from npd_mpc.simulate import simulate

ROOT = Path(__file__).resolve().parents[1]
ACCURATE = {"clarabel": dict(tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10),
            "piqp": dict(eps_abs=1e-10, eps_rel=1e-10)}


def record(path: str, n_qps: int) -> tuple[list[Any], list[float], list[np.ndarray], MpcProblem]:
    """QPs of a closed-loop mpc-osqp run: (QpData list, OSQP's in-loop solve times [s], OSQP's
    solutions, the problem)."""
    sc = load_scenario(path)
    team = sc.build_team()
    world = sc.build_world(team)
    st = sc.strategy if isinstance(sc.strategy, MpcSettings) else MpcSettings()
    ctrl = MpcController(team, st, world, sc.command_velocity(), solver="osqp")
    qps: list[Any] = []
    times: list[float] = []
    sols: list[np.ndarray] = []
    from npd_mpc.mpc import osqp_

    # a solve is the QP loaded into OSQP (update, factorisation) and its iterations, which a
    # comparison runs in different control steps: each backend's load time is kept until its
    # iterations
    load, iterate = osqp_.OsqpBackend._load, osqp_.OsqpBackend._iterate
    loaded: dict[int, float] = {}

    def spy_load(self: Any, qp: Any) -> Any:
        t = time.perf_counter()
        out = load(self, qp)
        loaded[id(self)] = time.perf_counter() - t
        return out

    def spy_iterate(self: Any, qp: Any, x0: np.ndarray) -> Any:
        t = time.perf_counter()
        out = iterate(self, qp, x0)
        times.append(time.perf_counter() - t + loaded.pop(id(self), 0.0))
        qps.append(qp)
        sols.append(out[1])
        return out

    osqp_.OsqpBackend._load = spy_load  # type: ignore[method-assign]
    osqp_.OsqpBackend._iterate = spy_iterate  # type: ignore[method-assign]
    try:
        simulate(team, sc.q0_array(), ctrl, sc.duration, dt=sc.dt,
                 control_period=sc.control_period, world=world)
    finally:
        osqp_.OsqpBackend._load = load  # type: ignore[method-assign]
        osqp_.OsqpBackend._iterate = iterate  # type: ignore[method-assign]
    keep = np.unique(np.linspace(0, len(qps) - 1, min(n_qps, len(qps))).astype(int))
    assert ctrl.problem is not None
    return [qps[i] for i in keep], [times[i] for i in keep], [sols[i] for i in keep], ctrl.problem


#: the option that bounds a solver's own run time, where it has one (HiGHS once ran for more
#: than 10 min on one of these QPs); the others are only stopped after a QP that took --cap
TIME_LIMIT_OPTION = {"highs": "time_limit", "clarabel": "time_limit", "scs": "time_limit_secs"}


def solve(prob: Any, solver: str, **opts: Any) -> tuple[np.ndarray | None, float]:
    import qpsolvers

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t = time.perf_counter()
        sol = qpsolvers.solve_problem(prob, solver=solver, verbose=False, **opts)
        dt = time.perf_counter() - t
    return (sol.x if sol.found else None), dt


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default=str(ROOT / "scenarios" / "bench-standard.toml"))
    ap.add_argument("--qps", type=int, default=20)
    ap.add_argument("--cap", type=float, default=2.0, help="seconds per QP before giving up")
    ap.add_argument("--out")
    args = ap.parse_args(argv)
    qps, osqp_times, osqp_sols, pr = record(args.scenario, args.qps)
    lay = pr.layout
    n_box = pr.row_blocks["box"].stop
    probs = [to_qpsolvers(qp, n_box) for qp in qps]
    solvers = [s for s in available() if s != "osqp"]
    ref_name = "clarabel" if "clarabel" in solvers else ("piqp" if "piqp" in solvers else None)
    if ref_name is None:
        print("no accurate interior-point solver installed: pip install -e '.[qp]'", file=sys.stderr)
        return 2
    refs = [solve(p, ref_name, **ACCURATE[ref_name])[0] for p in probs]
    cross = None
    if ref_name == "clarabel" and "piqp" in solvers:
        other = [solve(p, "piqp", **ACCURATE["piqp"])[0] for p in probs]
        cross = max(float(np.max(np.abs(a - b))) for a, b in zip(refs, other)
                    if a is not None and b is not None)

    def u0(w: np.ndarray) -> np.ndarray:
        return w[lay.u(0)]

    def cost(qp: Any, w: np.ndarray) -> float:
        p = qp.P  # the upper triangle: 1/2 w'Pw = 1/2 w'diag w + the strict upper part
        return float(0.5 * w @ (p @ w) + 0.5 * w @ (p @ w - p.diagonal() * w) + qp.q @ w)

    def figures(name: str, xs: list[np.ndarray | None], ts: list[float], note: str = "") -> str:
        ok = [(qp, x, r) for qp, x, r in zip(qps, xs, refs) if x is not None and r is not None]
        if not ok:
            return f"| {name} | - | - | - | - | - | {len(ts)} run, none solved {note}|"
        du = max(float(np.max(np.abs(u0(x) - u0(r)))) for _, x, r in ok)
        res = max(float(np.max(np.maximum(np.maximum(qp.l - qp.A @ x, qp.A @ x - qp.u), 0.0)))
                  for qp, x, _ in ok)
        gap = max(abs(cost(qp, x) - cost(qp, r)) / max(1.0, abs(cost(qp, r))) for qp, x, r in ok)
        ms = np.array(ts) * 1e3
        return (f"| {name} | {np.median(ms):.2f} | {ms.max():.2f} | {du:.1e} | {res:.1e} | "
                f"{gap:.1e} | {len(ok)}/{len(ts)} solved {note}|")

    lines = ["| solver | median per QP [ms] | max per QP [ms] | max abs(u_0 - u_0 ref) | "
             "max constraint violation | max relative cost gap | notes |",
             "|---|---|---|---|---|---|---|",
             figures(f"osqp (real time: warm-started, eps {pr.settings.osqp_eps:g}"
                     f"{', duality-gap test' if pr.settings.osqp_dualgap else ''}, in the loop)",
                     osqp_sols, osqp_times)]
    for name in solvers:
        xs: list[np.ndarray | None] = []
        ts: list[float] = []
        note = ""
        for p in probs:
            try:
                limit = {TIME_LIMIT_OPTION[name]: args.cap} if name in TIME_LIMIT_OPTION else {}
                x, dt = solve(p, name, **limit)
            except Exception as e:  # a solver that cannot take the problem
                note = f"error: {str(e).splitlines()[0][:60]} "
                break
            xs.append(x)
            ts.append(dt)
            if dt > args.cap:
                note = f"stopped after a QP took {dt:.1f} s "
                break
        lines.append(figures(name + " (cold, defaults)", xs, ts, note))
        print(lines[-1], flush=True)
    text = [f"# QP solvers on the MPC's QPs ({Path(args.scenario).stem}, {len(qps)} QPs, "
            f"{lay.n_w} variables, {qps[0].A.shape[0]} rows)", "", f"Machine: {machine()}", "",
            f"Command: `{command('bench_qp.py', argv)}`", "",
            f"Reference: {ref_name} at 1e-10"
            + (f" (max difference to PIQP at 1e-10: {cross:.1e})" if cross is not None else ""),
            "", *lines]
    publish(text, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
