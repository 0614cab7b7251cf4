"""Benchmark of the MPC backends against do-mpc on scenarios/bench-standard.toml.

Usage (from the repository root; do-mpc is the optional ``bench`` extra)::

    .venv/bin/pip install -e '.[bench]'
    .venv/bin/python benchmarks/bench_mpc.py                  # osqp, ipopt, ipopt:sqp-rti, do-mpc
    .venv/bin/python benchmarks/bench_mpc.py --scaling        # + step time vs N and horizon
    .venv/bin/python benchmarks/bench_mpc.py --clock cpu      # CPU time of the main thread
    .venv/bin/python benchmarks/bench_mpc.py --out results/bench_mpc.md

Backends: ``osqp`` (the QP backend, OSQP direct), ``osqp:NAME`` (the QP backend with qp_solver
NAME through qpsolvers), ``ipopt`` (the NLP backend, IPOPT), ``ipopt:sqp-rti`` / ``ipopt:fatrop``
(nlp_method), ``do-mpc``; a suffix ``@plain`` runs the MPC without the guidance layer (one
candidate, so one QP / NLP per step: the per-solve figure; the guided MPC solves the active
candidate and one other in turn, and its guidance re-plans are timed apart). ``--clock cpu`` times with the main thread's CPU clock instead of the
wall clock (both for this package's steps and do-mpc's), which a loaded machine disturbs less.

Every backend runs the same closed loop: 60 control steps of 0.1 s, the full 5N model as the plant
(RK4 at 0.01 s), the MPC predicting with the reduced model over 20 x 0.1 s. For do-mpc the
problem is written the way its users would: the reduced model as a do-mpc ``Model``, the stage
cost as ``lterm``, X_i >= mu and |platform_i(z) - c| - (r_o + r_p) >= 0 as nonlinear constraints
(the clearance soft, with do-mpc's own slack penalty), IPOPT with do-mpc's default collocation.
Printed: per-step time (the whole MPC step: references, rollout, clearance rows, linearisation,
solve) median / p95 / max [ms] and their ratios, closed-loop min clearance [m] and max grasp error
[m], each backend's median relative to do-mpc's, the split of a step (clearance rows /
linearisation / solver / other, medians), and the same statistics of each step's fastest
repeat (per-step minima over the ``--repeat`` runs, with whether every repeat took the same
ADMM / IPOPT iterations: where it did, what is left of the tail is the algorithm's).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
from _report import load_average, machine, publish

from npd_mpc.mpc import MpcSettings
from npd_mpc.mpc.controller import MpcController
from npd_mpc.reduced import ReducedModel
from npd_mpc.scenario import Scenario, load_scenario, scenario_from_dict
from npd_mpc.simulate import Controller, simulate

ROOT = Path(__file__).resolve().parents[1]


class DoMpcController(Controller):
    """do-mpc's MPC on the reduced model (the baseline a user would otherwise write)."""

    name = "do-mpc"

    def __init__(self, scenario: Scenario) -> None:
        import do_mpc

        self.scenario = scenario
        self.team = scenario.build_team()
        s: MpcSettings = scenario.strategy  # type: ignore[assignment]
        self.settings = s
        model, z0 = ReducedModel.from_q(self.team, scenario.q0_array())
        self.rmodel = model
        n = self.team.n_robots
        m = do_mpc.model.Model("continuous", "SX")
        z = m.set_variable("_x", "z", shape=(model.n_z, 1))
        u = m.set_variable("_u", "u", shape=(model.n_u, 1))
        m.set_rhs("z", model.dynamics_expr(z, u))
        v = scenario.command_velocity()
        phi = ca.vertcat(*[z[2 + 3 * i] for i in range(n)])
        heading = math.atan2(v[1], v[0])
        internal = u[2:]
        m.set_expression(
            "lterm",
            s.w_track * ((u[0] - v[0]) ** 2 + (u[1] - v[1]) ** 2)
            + s.w_internal * ca.sumsqr(internal)
            + s.w_heading * ca.sumsqr(phi - heading),
        )
        m.set_expression("mterm", s.w_heading * s.w_terminal * ca.sumsqr(phi - heading))
        q = model.q_expr(z)
        r_p = scenario.team.platform_radius
        for k, o in enumerate(scenario.obstacles):
            c = np.asarray(o.center, dtype=float)
            r_o = float(getattr(o, "radius", 0.0))
            for i in range(n):
                d = ca.sqrt((q[5 * i] - c[0]) ** 2 + (q[5 * i + 1] - c[1]) ** 2)
                m.set_expression(f"clear_{k}_{i}", -(d - (r_o + r_p)))
        for i in range(n):
            al, be = z[3 + 3 * i], z[4 + 3 * i]
            xi = self.team.l1[i] * ca.cos(al) + self.team.l2[i] * ca.cos(al + be)
            m.set_expression(f"armx_{i}", -xi)
        m.setup()
        mpc = do_mpc.controller.MPC(m)
        mpc.settings.n_horizon = s.horizon
        mpc.settings.t_step = s.step
        mpc.settings.store_full_solution = False
        mpc.settings.nlpsol_opts = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": 0}
        mpc.set_objective(lterm=m.aux["lterm"], mterm=m.aux["mterm"])
        mpc.set_rterm(u=0.0)
        ulim = np.concatenate([[s.u_max, s.u_max], np.full(model.n_u - 2, s.u_internal_max)])
        mpc.bounds["lower", "_u", "u"] = -ulim
        mpc.bounds["upper", "_u", "u"] = ulim
        for k in range(len(scenario.obstacles)):
            for i in range(n):
                mpc.set_nl_cons(f"clear_{k}_{i}", m.aux[f"clear_{k}_{i}"], ub=-s.margin,
                                soft_constraint=True, penalty_term_cons=s.w_slack)
        for i in range(n):
            mpc.set_nl_cons(f"armx_{i}", m.aux[f"armx_{i}"], ub=-s.mu)
        mpc.setup()
        self.mpc = mpc
        self.z0 = z0
        self.times: list[float] = []

    def reset(self, t0: float, q0: np.ndarray) -> None:
        self.mpc.x0 = self.z0
        self.mpc.set_initial_guess()
        self.times = []

    def __call__(self, t: float, q: np.ndarray) -> np.ndarray:
        z = self.rmodel.z_from_q(q)
        t1 = time.perf_counter()
        u = self.mpc.make_step(z.reshape(-1, 1))
        self.times.append(time.perf_counter() - t1)
        return np.asarray(u, dtype=float).ravel()

    def summary(self) -> dict[str, Any]:
        return _stats(np.array(self.times) * 1e3)


def _stats(ms: np.ndarray) -> dict[str, Any]:
    return {
        "solve_time_ms": {
            "median": float(np.median(ms)),
            "p95": float(np.percentile(ms, 95)),
            "max": float(np.max(ms)),
        }
    }


def pooled(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Figures of repeated runs of one backend: step-time statistics over all their steps, worst
    clearance and grasp error."""
    ms = np.concatenate([r["times_ms"] for r in runs])
    out = dict(runs[0])
    n = min(len(r["times_ms"]) for r in runs)
    # each step's fastest repeat: the same closed loop (the same QPs, where `same_loop`), so
    # what is left of its tail is the algorithm's, not a slow spell of the machine's
    t_min = np.min([r["times_ms"][:n] for r in runs], axis=0)
    its = [r["iterations"] for r in runs]
    out["minima"] = {
        "median_ms": float(np.median(t_min)), "p95_ms": float(np.percentile(t_min, 95)),
        "max_ms": float(t_min.max()),
        "same_loop": all(i is not None and len(i) == len(its[0]) and (i == its[0]).all()
                         for i in its),
    }
    if runs[0]["split"]:
        out["split"] = {k: float(np.median([r["split"][k] for r in runs])) for k in runs[0]["split"]}
    out.update(
        steps=int(ms.size), median_ms=float(np.median(ms)), p95_ms=float(np.percentile(ms, 95)),
        max_ms=float(ms.max()), min_clearance=min(r["min_clearance"] for r in runs),
        grasp_error=max(r["grasp_error"] for r in runs), failures=sum(r["failures"] for r in runs),
        status=",".join(sorted({r["status"] for r in runs})),
        candidates=float(np.mean([r.get("candidates", 1.0) for r in runs])),
        guidance_ms=runs[0].get("guidance_ms", {}),
    )
    return out


def _settings(scenario: Scenario, backend: str) -> tuple[str, MpcSettings]:
    """(solver, settings) of a backend name such as 'osqp', 'osqp:piqp', 'ipopt:sqp-rti';
    a suffix '@plain' turns the guidance off (one candidate per step: the per-solve figure)."""
    name, _, mode = backend.partition("@")
    solver, _, variant = name.partition(":")
    st: MpcSettings = scenario.strategy  # type: ignore[assignment]
    if variant:
        key = "qp_solver" if solver == "osqp" else "nlp_method"
        st = MpcSettings.model_validate({**st.model_dump(), key: variant})
    if mode == "plain":
        st = MpcSettings.model_validate({**st.model_dump(), "guided": False})
    return solver, st


def run(scenario: Scenario, backend: str, steps: int) -> dict[str, Any]:
    """Closed loop of ``steps`` control periods with ``backend``; returns the figures."""
    team = scenario.build_team()
    world = scenario.build_world(team)
    if backend == "do-mpc":
        ctrl: Any = DoMpcController(scenario)
    else:
        solver, st = _settings(scenario, backend)
        ctrl = MpcController(team, st, world, scenario.command_velocity(), solver=solver)
    res = simulate(team, scenario.q0_array(), ctrl, steps * scenario.control_period,
                   dt=scenario.dt, control_period=scenario.control_period, world=world)
    out = ctrl.summary()
    split = {}
    iterations = None
    if backend == "do-mpc":
        times = np.array(ctrl.times) * 1e3
    else:
        times = np.array([r["solve_ms"] for r in ctrl.results])
        iterations = np.array([r.get("iterations", -1) for r in ctrl.results])
        parts = {k: np.array([r[f"t_{k}_ms"] for r in ctrl.results])
                 for k in ("clearance", "linearise", "solve")}
        parts["other"] = times - sum(parts.values())
        split = {k: float(np.median(v)) for k, v in parts.items()}
    return {
        "split": split,
        "times_ms": times,
        "iterations": iterations,
        "backend": backend,
        "status": res.status,
        "steps": len(res.control_steps),
        "median_ms": out["solve_time_ms"]["median"],
        "p95_ms": out["solve_time_ms"]["p95"],
        "max_ms": out["solve_time_ms"]["max"],
        "min_clearance": float(np.min(res.clearance)),
        "grasp_error": float(np.max(res.grasp_error)),
        "failures": out.get("failure_count", 0),
        "x_progress": float(res.object_path()[-1, 0] - res.object_path()[0, 0]),
        "candidates": out.get("candidates_per_step", 1.0),
        "guidance_ms": (out.get("guidance_time_ms") or {}),
    }


def ring_scenario(base: Scenario, n: int, horizon: int) -> Scenario:
    """``base`` with N robots on a ring (end-effectors >= 0.8 m apart, same arm posture) and the
    given horizon; the obstacle keeps its place in the path."""
    alpha, beta = 0.6, -1.0
    l1, l2 = 1.0, 0.8
    bx = l1 * math.cos(alpha) + l2 * math.cos(alpha + beta)
    by = l1 * math.sin(alpha) + l2 * math.sin(alpha + beta)
    rad = max(0.45, 0.8 / (2 * math.sin(math.pi / n)))
    q0 = []
    for i in range(n):
        th = 2 * math.pi * i / n
        ex, ey = rad * math.cos(th) - 0.2, rad * math.sin(th) - 0.15
        q0.append([ex - bx, ey - by, 0.0, alpha, beta])
    data = base.model_dump(mode="json", exclude_none=True)
    data["name"] = f"bench-ring-{n}-h{horizon}"
    data["team"]["link_lengths"] = [[l1, l2]] * n
    data["team"]["q0"] = q0
    data["strategy"]["horizon"] = horizon
    return scenario_from_dict(data)


def table(rows: list[dict[str, Any]], ref: float | None) -> str:
    head = ("| backend | steps | QPs / NLPs per step | median [ms] | p95 [ms] | max [ms] "
            "| p95 / median | max / median | median / do-mpc | guidance re-plans: median / max "
            "[ms] | min clearance [m] | max grasp error [m] | failures | status |")
    lines = [head, "|" + "---|" * 14]
    for r in rows:
        ratio = f"{r['median_ms'] / ref:.3f}" if ref else "-"
        g = r.get("guidance_ms") or {}
        gtxt = f"{g['median']:.1f} / {g['max']:.1f} ({g['plans']})" if g.get("plans") else "-"
        lines.append(
            f"| {r['backend']} | {r['steps']} | {r.get('candidates', 1.0):.2f} | "
            f"{r['median_ms']:.2f} | {r['p95_ms']:.2f} | "
            f"{r['max_ms']:.2f} | {r['p95_ms'] / r['median_ms']:.2f} | "
            f"{r['max_ms'] / r['median_ms']:.2f} | {ratio} | {gtxt} | {r['min_clearance']:.5f} | "
            f"{r['grasp_error']:.2e} | {r['failures']} | {r['status']} |"
        )
    return "\n".join(lines)


def minima_table(rows: list[dict[str, Any]]) -> str:
    """Median and tail of each step's fastest repeat (:func:`pooled`'s ``minima``)."""
    lines = ["| backend | median [ms] | p95 / median | max / median | the same iterations in every repeat |",
             "|---|---|---|---|---|"]
    for r in rows:
        m = r["minima"]
        same = "yes" if m["same_loop"] else "no" if r["iterations"] is not None else "-"
        lines.append(f"| {r['backend']} | {m['median_ms']:.2f} | {m['p95_ms'] / m['median_ms']:.2f} "
                     f"| {m['max_ms'] / m['median_ms']:.2f} | {same} |")
    return "\n".join(lines)


def split_table(rows: list[dict[str, Any]]) -> str:
    """Where a step goes (medians over the steps of each part, so they need not add up)."""
    lines = ["| backend | clearance rows [ms] | linearisation [ms] | solver [ms] | other [ms] |",
             "|---|---|---|---|---|"]
    for r in rows:
        sp = r.get("split")
        if sp:
            lines.append(f"| {r['backend']} | {sp['clearance']:.2f} | {sp['linearise']:.2f} | "
                         f"{sp['solve']:.2f} | {sp['other']:.2f} |")
    return "\n".join(lines)


#: what the per-step minima table shows
MINIMA_TEXT = ("Each step's fastest repeat (per-step minima over the runs, as "
               "`benchmarks/step_tails.py` takes them): where every repeat solved the same QPs, "
               "what is left of the tail is the algorithm's; the table above pools every step "
               "of every repeat, the machine's slow spells included. The targets are judged on "
               "the table above.")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default=str(ROOT / "scenarios" / "bench-standard.toml"))
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--repeat", type=int, default=3,
                    help="closed-loop runs per backend, interleaved (statistics pool all steps)")
    ap.add_argument("--backends", nargs="+",
                    default=["osqp", "osqp@plain", "ipopt", "ipopt@plain", "ipopt:sqp-rti@plain",
                             "do-mpc"],
                    help="backends: osqp, ipopt, osqp:<qp solver>, ipopt:<nlp method>; suffix "
                    "@plain for the MPC without guidance (one candidate per step)")
    ap.add_argument("--clock", choices=["wall", "cpu"], default="wall",
                    help="time steps with the wall clock or the main thread's CPU clock")
    ap.add_argument("--scaling", action="store_true", help="also time N = 3, 6, 12 and H = 10, 20, 40")
    ap.add_argument("--out", help="also write the tables as Markdown to this file")
    args = ap.parse_args(argv)
    if args.clock == "cpu":  # every step timer in this process reads time.perf_counter
        time.perf_counter = time.thread_time  # type: ignore[assignment]
    sc = load_scenario(args.scenario)
    host = f"{machine()}; load average at start {load_average()}"
    print(f"machine: {host}")
    backends = list(args.backends)
    if "do-mpc" in backends:
        try:
            import do_mpc  # noqa: F401
        except ImportError:
            print("do-mpc is not installed: `.venv/bin/pip install -e '.[bench]'`", file=sys.stderr)
            backends.remove("do-mpc")
    # repeats interleave the backends, so a change of machine load hits all of them alike
    per: dict[str, list[dict[str, Any]]] = {b: [] for b in backends}
    for rep in range(args.repeat):
        for b in backends:
            per[b].append(run(sc, b, args.steps))
            print(f"  {b} (run {rep + 1}): median {per[b][-1]['median_ms']:.2f} ms", flush=True)
    rows = [pooled(per[b]) for b in backends]
    ref = next((r["median_ms"] for r in rows if r["backend"] == "do-mpc"), None)
    cmd = "benchmarks/bench_mpc.py " + " ".join(argv if argv is not None else sys.argv[1:])
    text = [f"# MPC benchmark ({sc.name}, {args.steps} closed-loop steps x {args.repeat} runs)",
            "", f"Machine: {host}; clock: {args.clock}", "",
            f"Command: `.venv/bin/python {cmd.strip()}`", "", table(rows, ref), "",
            "Where a step goes (medians):", "", split_table(rows), "",
            MINIMA_TEXT, "", minima_table(rows)]
    if args.scaling:
        configs = [(3, 20), (6, 20), (12, 20), (3, 10), (3, 40)]
        mine = [b for b in args.backends if b != "do-mpc"]
        sper: dict[str, list[dict[str, Any]]] = {}
        for rep in range(args.repeat):  # interleaved as above
            for n, h in configs:
                s2 = ring_scenario(sc, n, h)
                for b in mine:
                    r = run(s2, b, min(args.steps, 30))
                    r["backend"] = f"{b} N={n} H={h}"
                    sper.setdefault(r["backend"], []).append(r)
                    print(f"  {r['backend']} (run {rep + 1}): median {r['median_ms']:.2f} ms",
                          flush=True)
        srows = [pooled(v) for v in sper.values()]
        text += ["", f"## Step time against N and horizon (ring formations, 30 steps x "
                 f"{args.repeat} runs)", "", table(srows, None), "", split_table(srows), "",
                 MINIMA_TEXT, "", minima_table(srows)]
        for b in [b for b in args.backends if b != "do-mpc"]:
            ring = [r for r in srows if r["backend"].startswith(b + " N=3")]
            med = {r["backend"].split(" ")[-1]: r["median_ms"] for r in ring}
            low = {r["backend"].split(" ")[-1]: r["minima"]["median_ms"] for r in ring}
            if {"H=10", "H=20", "H=40"} <= med.keys():
                text += ["", f"{b}: median step H = 10 -> 20 -> 40: x{med['H=20'] / med['H=10']:.2f}"
                         f", x{med['H=40'] / med['H=20']:.2f} per doubling (per-step minima: "
                         f"x{low['H=20'] / low['H=10']:.2f}, x{low['H=40'] / low['H=20']:.2f})"]
    publish(text, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
