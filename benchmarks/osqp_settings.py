"""Screen OSQP settings on the QPs of a closed-loop MPC run, replayed in one OSQP workspace.

Usage (from the repository root)::

    .venv/bin/python benchmarks/osqp_settings.py                        # bench-standard, plain MPC
    .venv/bin/python benchmarks/osqp_settings.py --family clutter --seed 7 --index 0 \\
        --variant gap-on:check_dualgap=true --variant rho-int-100:adaptive_rho_interval=100

A closed-loop mpc-osqp run (without the guidance layer: one QP per step, so one OSQP workspace)
is recorded: every QP of the active candidate with the warm start the backend gave it (primal
guess and shifted duals). Each variant of the OSQP settings then replays the same sequence the
way :class:`~npd_mpc.mpc.osqp_.OsqpBackend` runs it (set up once, then ``update_data_vec`` /
``update_data_mat``, the recorded warm start, ``solve``), so the adapted rho carries over from
QP to QP as in the loop, each QP with the iteration cap it had; the unchanged settings
reproduce the recorded iteration counts (except where the backend retried a QP from cold
duals or let it go on past the step's cap, which the replay does not do). Per variant: the QPs
whose answer OSQP polished (with ``polishing`` on), ADMM iterations (median / p95 / max over the
QPs, and those of the QPs that took more than twice the median in the recording: the hard
steps), CPU time per solve (polishing included),
and accuracy against the exact QP solution (OSQP at 1e-9 with polishing) over the QPs the
variant solved (OSQP's 'solved' or 'solved inaccurate'; the others are counted): the largest
deviation of the first input u_0, the largest violation of a clearance row's (backed-off)
bound, and the largest slack.

An open-loop screen: in closed loop a different answer changes the next state, so a variant
that looks good here still needs ``benchmarks/bench_mpc.py`` and a batch on scenarios the
reference batch does not hold (the duality-gap test is the example: at eps 1e-3, off, the hard
steps take half the iterations here, but in closed loop the guided MPC then touched obstacles,
with polishing too: OSQP's polish fails on most QPs round the obstacle, where ADMM's active-set
guess is wrong; at eps 3e-4, off, the slacks are smaller than at 1e-3 with it on, in fewer
iterations, which 320 generated runs of four other seeds confirmed in closed loop: the defaults
since then).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import osqp
import scipy.sparse as sp
from _report import command, machine, publish

from npd_mpc import families
from npd_mpc.errors import NpdMpcError
from npd_mpc.mpc import MpcSettings, osqp_
from npd_mpc.mpc.controller import MpcController
from npd_mpc.scenario import Scenario, load_scenario
from npd_mpc.simulate import simulate

ROOT = Path(__file__).resolve().parents[1]
#: the variants replayed when none is given
DEFAULT_VARIANTS = (
    "as-in-loop:",
    "gap-on:check_dualgap=true",
    "eps-1e-3:eps_abs=1e-3,eps_rel=1e-3",
    "eps-1e-3-gap-on:eps_abs=1e-3,eps_rel=1e-3,check_dualgap=true",  # the defaults before
    "polish:polishing=true",
    "rho-int-100:adaptive_rho_interval=100",
    "alpha-1.4:alpha=1.4",
)


@dataclass
class Recorded:
    """One QP of the loop with the warm start it was solved from."""

    qp: Any
    x0: np.ndarray
    y0: np.ndarray | None
    iters: int
    cap: int  # the ADMM iterations it was allowed (the warm-up's, or step_max_iter)


def record(sc: Scenario, steps: int | None) -> tuple[list[Recorded], dict[str, Any], Any]:
    """The QPs of a closed-loop plain mpc-osqp run on ``sc``: (records, the backend's OSQP
    options, the problem)."""
    team = sc.build_team()
    world = sc.build_world(team)
    st = sc.strategy if isinstance(sc.strategy, MpcSettings) else MpcSettings()
    st = MpcSettings.model_validate({**st.model_dump(), "guided": False})
    ctrl = MpcController(team, st, world, sc.command_velocity(), solver="osqp")
    recs: list[Recorded] = []
    options: dict[str, Any] = {}
    iterate = osqp_.OsqpBackend._iterate

    def spy(self: Any, qp: Any, x0: np.ndarray) -> Any:
        y0 = None if self._y is None else self._y.copy()
        out = iterate(self, qp, x0)
        options.update({k: v for k, v in self.options.items() if k != "max_iter"},
                       time_limit=1e10)  # no wall-time stops in the replay
        # as OSQP saw it (about the backend's origin), and a copy: the problem may reuse its
        # arrays for the next QP
        seen, x_seen = self.as_solved(qp, x0)
        kept = dataclasses.replace(seen, P=seen.P.copy(), A=seen.A.copy(), q=seen.q.copy(),
                                   l=seen.l.copy(), u=seen.u.copy())
        recs.append(Recorded(kept, np.array(x_seen, copy=True), y0, int(out[2]),
                             self.iteration_cap))
        return out

    osqp_.OsqpBackend._iterate = spy  # type: ignore[method-assign]
    try:
        duration = sc.duration if steps is None else steps * sc.control_period
        simulate(team, sc.q0_array(), ctrl, duration, dt=sc.dt, control_period=sc.control_period,
                 grasp_gain=sc.team.grasp_gain, world=world)
    finally:
        osqp_.OsqpBackend._iterate = iterate  # type: ignore[method-assign]
    return recs, options, ctrl.problem


def _value(text: str) -> Any:
    """'true' / 'false', an integer or a float."""
    low = text.strip().lower()
    if low in ("true", "false"):
        return low == "true"
    for kind in (int, float):
        try:
            return kind(low)
        except ValueError:
            pass
    raise ValueError(f"{text!r} is not true, false or a number")


def parse_variant(spec: str) -> tuple[str, dict[str, Any]]:
    """'name:key=value,key=value' -> (name, {key: value}) (an empty list: the loop's options)."""
    name, _, rest = spec.partition(":")
    over: dict[str, Any] = {}
    for item in filter(None, (s.strip() for s in rest.split(","))):
        key, eq, val = item.partition("=")
        try:
            if not eq:
                raise ValueError("write key=value pairs, e.g. alpha=1.4")
            over[key.strip()] = _value(val)
        except ValueError as e:
            raise SystemExit(f"--variant {spec!r}: {e}") from None
    return name or spec, over


def exact_solution(qp: Any) -> np.ndarray:
    """The QP's solution to 1e-9 (OSQP with polishing)."""
    m = osqp.OSQP()
    m.setup(qp.P, qp.q, qp.A, np.maximum(qp.l, -1e30), np.minimum(qp.u, 1e30), verbose=False,
            eps_abs=1e-9, eps_rel=1e-9, polishing=True, max_iter=200000)
    return np.asarray(m.solve(raise_error=False).x)


def replay(recs: list[Recorded], options: dict[str, Any]) -> tuple[np.ndarray, ...]:
    """(iterations, CPU seconds, solutions, solved, polished) of the recorded sequence under
    ``options`` (``solved``: OSQP's status 'solved' or 'solved inaccurate'; ``polished``: the
    answer is the polished one, with ``polishing`` on)."""
    m: osqp.OSQP | None = None
    its, secs, sols, ok, polished = [], [], [], [], []
    for r in recs:
        qp = r.qp
        lo, hi = np.maximum(qp.l, -1e30), np.minimum(qp.u, 1e30)
        cap = int(options.get("max_iter", r.cap))
        if m is None:
            m = osqp.OSQP()  # copies: the wrapper's update() writes into the matrices it holds
            m.setup(qp.P.copy(), qp.q, qp.A.copy(), lo, hi, **{**options, "max_iter": cap})
        else:
            m.update(q=qp.q, l=lo, u=hi, Px=qp.P.data, Ax=qp.A.data)
            if int(m.settings.max_iter) != cap:
                m.update_settings(max_iter=cap)
        m.warm_start(x=r.x0, y=r.y0 if r.y0 is not None else np.zeros(qp.A.shape[0]))
        t = time.thread_time()
        res = m.solve(raise_error=False)
        secs.append(time.thread_time() - t)
        its.append(int(res.info.iter))
        sols.append(np.array(res.x, copy=True))
        ok.append(str(res.info.status) in ("solved", "solved inaccurate"))
        polished.append(int(getattr(res.info, "status_polish", 0)) == 1)
    return np.array(its), np.array(secs), np.array(sols), np.array(ok), np.array(polished)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default=str(ROOT / "scenarios" / "bench-standard.toml"),
                    help="scenario file (ignored with --family)")
    ap.add_argument("--family", help="a generated scenario instead: family name")
    ap.add_argument("--seed", type=int, default=7, help="family seed (with --family)")
    ap.add_argument("--index", type=int, default=0, help="scenario index (with --family)")
    ap.add_argument("--steps", type=int, help="control steps to record (default: the duration)")
    ap.add_argument("--variant", action="append", metavar="NAME:KEY=VALUE,...",
                    help="OSQP settings over the loop's (repeatable; default: a few)")
    ap.add_argument("--out", help="write the Markdown table here too")
    args = ap.parse_args(argv)
    variants = [parse_variant(spec) for spec in args.variant or DEFAULT_VARIANTS]
    try:
        if args.family:
            gen = families.generate(args.family, args.seed, args.index)
            sc = Scenario.model_validate(gen.data).with_strategy("mpc-osqp")
        else:
            sc = load_scenario(args.scenario)
    except NpdMpcError as e:
        print(e, file=sys.stderr)
        return 2
    recs, options, pr = record(sc, args.steps)
    if not recs:
        print("the run solved no QP", file=sys.stderr)
        return 2
    lay = pr.layout
    exact = [exact_solution(r.qp) for r in recs]
    rec_its = np.array([r.iters for r in recs])
    hard = rec_its > 2 * np.median(rec_its)
    clear = recs[0].qp.row_blocks["clearance"]
    lines = ["| variant | settings | QPs not solved | QPs polished | iterations: median / p95 / "
             "max | hard QPs: mean iterations "
             "| CPU per solve: median / p95 [ms] | max abs(u_0 - exact) | max clearance-row "
             "violation [mm] | max slack [mm] (exact) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for name, over in variants:
        try:
            its, secs, sols, ok, polished = replay(recs, {**options, **over})
        except (TypeError, ValueError) as e:  # an unknown or invalid OSQP setting
            print(f"--variant {name}: {e}", file=sys.stderr)
            return 2
        # accuracy over the QPs this variant solved (to OSQP's tolerance or 10x it)
        kept = [(r, x, e) for r, x, e, k in zip(recs, sols, exact, ok) if k]
        du = max((float(np.abs(x[lay.u(0)] - e[lay.u(0)]).max()) for _, x, e in kept),
                 default=np.nan)
        viol = max((float(np.maximum(r.qp.l[clear] - r.qp.A[clear] @ x, 0.0).max())
                    for r, x, _ in kept), default=np.nan)
        slack = max((float(x[lay.s0:].max(initial=0.0)) for _, x, _ in kept), default=np.nan)
        slack_exact = max((float(e[lay.s0:].max(initial=0.0)) for _, _, e in kept),
                          default=np.nan)
        ms = secs * 1e3
        text = ", ".join(f"{k}={v}" for k, v in over.items()) or "the loop's"
        hard_txt = f"{its[hard].mean():.1f}" if hard.any() else "-"
        lines.append(
            f"| {name} | {text} | {len(recs) - len(kept)} | {int(polished.sum())} | "
            f"{np.median(its):.0f} / {np.percentile(its, 95):.0f} / "
            f"{its.max()} | {hard_txt} | {np.median(ms):.2f} / {np.percentile(ms, 95):.2f} | "
            f"{du:.3f} | {viol * 1e3:.2f} | {slack * 1e3:.2f} ({slack_exact * 1e3:.2f}) |")
        print(lines[-1], flush=True)
    nnz = sp.csc_matrix(recs[0].qp.A).nnz
    text = [f"# OSQP settings replayed on {sc.name}'s QPs (plain MPC, {len(recs)} QPs, "
            f"{lay.n_w} variables, {recs[0].qp.A.shape[0]} rows, {nnz} nonzeros in A)", "",
            f"Machine: {machine()}, OSQP {osqp.__version__}", "",
            f"Command: `{command('osqp_settings.py', argv)}`", "",
            f"Recorded in the loop: iterations median {np.median(rec_its):.0f}, max "
            f"{rec_its.max()}; {int(hard.sum())} hard QPs (more than twice the median). The "
            "loop's OSQP options: " + ", ".join(f"{k}={v}" for k, v in sorted(options.items())
                                                 if k not in ("verbose", "time_limit")),
            "", *lines, "",
            "An open-loop screen (see the module docstring): check a promising variant in "
            "closed loop."]
    publish(text, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
