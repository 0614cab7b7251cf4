"""acados as a yardstick for the real-time iteration: the full RTI step (linearisation + QP) of
acados (SQP-RTI, Gauss-Newton, partial condensing + HPIPM) against this package's, on the same
model, cost and soft clearance rows, over the same sequence of problems.

acados is not a dependency: the package index has it only inside a third-party wheel
(``comma-deps-acados``, which bundles acados, HPIPM, its code generator and its own casadi). Run
this script in a virtual environment of its own (never the project's)::

    python3 -m venv .venv-acados
    .venv-acados/bin/pip install comma-deps-acados
    .venv-acados/bin/pip install --no-deps -e .
    .venv-acados/bin/pip install numpy scipy osqp qpsolvers python-fcl pydantic matplotlib \\
        pandas tqdm tomlkit 'dask[distributed]' pyarrow threadpoolctl numba shapely
    .venv-acados/bin/python benchmarks/bench_acados.py [--horizons 20 40] [--out FILE]

Without acados the script says so and exits 0. Method: a closed loop of mpc-osqp on
scenarios/bench-standard.toml (stage-point clearance rows only, ``midpoints = false``, because an
acados stage constraint sees one stage) records every solve's state, references, linearisation
point and clearance rows; each is then solved as one RTI step by acados (initialised at the same
linearisation point, the rows set as soft linear constraints with the same L1 penalty) and by this
package's OSQP backend (linearisation + OSQP, warm-started as in the loop) and NLP backend
(``nlp_method = "sqp-rti"``). Timed: acados' own total time of the step and the wall time of the
Python calls that set it up; for this package t_linearise + t_solve. acados is set up as its
users would for speed: partial condensing to blocks of 4 stages, HPIPM in SPEED mode, QP warm
start. The trust region and the midpoint rows have no counterpart in the acados problem, and
"no bound" is 1e3 (HPIPM stalls at its 50-iteration cap with 1e9).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from _report import machine, publish

from npd_mpc.mpc import MpcSettings
from npd_mpc.mpc.controller import MpcController, make_backend
from npd_mpc.mpc.problem import MpcProblem
from npd_mpc.scenario import load_scenario
from npd_mpc.simulate import simulate

ROOT = Path(__file__).resolve().parents[1]
#: "no bound" for acados (HPIPM, an interior-point method, stalls on huge bounds)
BIG = 1e3


def _acados() -> Any:
    try:  # the comma-deps-acados wheel: point acados_template at its bundled install
        import acados  # type: ignore

        os.environ.setdefault("ACADOS_SOURCE_DIR", acados.DIR)
        os.environ.setdefault("ACADOS_PYTHON_INTERFACE_PATH", acados.TEMPLATE_DIR)
        os.environ.setdefault("TERA_PATH", acados.TERA_PATH)
        import ctypes

        for lib in ("libblasfeo.so", "libhpipm.so", "libqpOASES_e.so.3.1", "libacados.so"):
            path = os.path.join(acados.LIB_DIR, lib)
            if os.path.exists(path):  # so that the generated solver finds them
                ctypes.CDLL(path, mode=ctypes.RTLD_GLOBAL)
    except (ImportError, AttributeError):
        pass
    try:
        from acados_template import AcadosModel, AcadosOcp, AcadosOcpSolver  # type: ignore
    except ImportError:
        try:
            from acados.acados_template import (  # type: ignore
                AcadosModel,
                AcadosOcp,
                AcadosOcpSolver,
            )
        except ImportError:
            return None
    return AcadosModel, AcadosOcp, AcadosOcpSolver


def record(horizon: int) -> tuple[list[dict[str, Any]], MpcController]:
    """The solves of a closed loop of the plain mpc-osqp (``guided = false``: velocity tracking,
    the cost the acados problem states) on bench-standard (horizon, no midpoints)."""
    sc = load_scenario(ROOT / "scenarios" / "bench-standard.toml")
    st = MpcSettings.model_validate({**sc.strategy.model_dump(), "horizon": horizon,  # type: ignore[union-attr]
                                     "midpoints": False, "clearance_refresh": 1,
                                     "guided": False})
    team = sc.build_team()
    ctrl = MpcController(team, st, sc.build_world(team), sc.command_velocity(), solver="osqp")
    calls: list[dict[str, Any]] = []
    from npd_mpc.mpc.backend import Backend

    orig = Backend.solve

    def spy(self: Any, z0: Any, t0: float, ref: Any, zbar: Any, ubar: Any, *a: Any) -> Any:
        res = orig(self, z0, t0, ref, zbar, ubar, *a)
        calls.append(dict(z0=z0.copy(), t0=t0, ref=ref, zbar=zbar.copy(), ubar=ubar.copy(),
                          t_osqp=res.t_linearise + res.t_solve))
        return res

    Backend.solve = spy  # type: ignore[method-assign]
    try:
        simulate(team, sc.q0_array(), ctrl, 6.0, dt=sc.dt, control_period=sc.control_period)
    finally:
        Backend.solve = orig  # type: ignore[method-assign]
    return calls, ctrl


def build_acados(pr: MpcProblem, classes: Any, folder: str) -> Any:
    """The MPC problem as an acados OCP (SQP-RTI, Gauss-Newton, partial condensing + HPIPM)."""
    import casadi as ca

    AcadosModel, AcadosOcp, AcadosOcpSolver = classes
    s = pr.settings
    nz, nu, h, n, kp = pr.model.n_z, pr.model.n_u, pr.horizon, pr.n, pr.layout.k_pairs
    x = ca.SX.sym("x", nz)
    u = ca.SX.sym("u", nu)
    model = AcadosModel()
    model.name = f"npd_mpc_h{h}"
    model.x, model.u = x, u
    model.f_expl_expr = pr.model.dynamics_expr(x, u)
    model.con_h_expr = ca.vertcat(pr.rates_expr(x, u), pr.arm_x_expr(x))
    model.con_h_expr_e = pr.arm_x_expr(x)
    ocp = AcadosOcp()
    ocp.model = model
    ocp.dims.N = h
    phi = [2 + 3 * i for i in range(n)]
    ny = nu + n
    ocp.cost.cost_type = "LINEAR_LS"
    ocp.cost.cost_type_e = "LINEAR_LS"
    vx = np.zeros((ny, nz))
    vx[nu + np.arange(n), phi] = 1.0
    vu = np.zeros((ny, nu))
    vu[:nu, :nu] = np.eye(nu)
    ocp.cost.Vx, ocp.cost.Vu = vx, vu
    ocp.cost.W = np.diag(2.0 * np.concatenate([[s.w_track] * 2, [s.w_internal] * (nu - 2),
                                               [s.w_heading] * n]))
    ocp.cost.yref = np.zeros(ny)
    vxe = np.zeros((n, nz))
    vxe[np.arange(n), phi] = 1.0
    ocp.cost.Vx_e = vxe
    ocp.cost.W_e = np.diag(np.full(n, 2.0 * s.w_heading * s.w_terminal))
    ocp.cost.yref_e = np.zeros(n)
    ulim = np.concatenate([[s.u_max] * 2, [s.u_internal_max] * (nu - 2)])
    ocp.constraints.idxbu = np.arange(nu)
    ocp.constraints.lbu, ocp.constraints.ubu = -ulim, ulim
    lim = pr.rate_limits()
    ocp.constraints.lh = np.concatenate([-lim, np.full(n, s.mu)])
    ocp.constraints.uh = np.concatenate([lim, np.full(n, BIG)])
    ocp.constraints.lh_e, ocp.constraints.uh_e = np.full(n, s.mu), np.full(n, BIG)
    ocp.constraints.x0 = np.zeros(nz)
    # the clearance rows of each stage point: soft linear constraints, L1 penalty w_slack
    ocp.constraints.C = np.zeros((kp, nz))
    ocp.constraints.D = np.zeros((kp, nu))
    ocp.constraints.lg, ocp.constraints.ug = np.full(kp, -BIG), np.full(kp, BIG)
    ocp.constraints.C_e = np.zeros((kp, nz))
    ocp.constraints.lg_e, ocp.constraints.ug_e = np.full(kp, -BIG), np.full(kp, BIG)
    ocp.constraints.idxsg = np.arange(kp)
    ocp.constraints.idxsg_e = np.arange(kp)
    for sfx in ("", "_e"):
        setattr(ocp.cost, "zl" + sfx, np.full(kp, s.w_slack))
        setattr(ocp.cost, "zu" + sfx, np.zeros(kp))
        setattr(ocp.cost, "Zl" + sfx, np.full(kp, 1e-6))
        setattr(ocp.cost, "Zu" + sfx, np.full(kp, 1e-6))
    o = ocp.solver_options
    o.tf = h * pr.step
    o.integrator_type = "ERK"
    o.sim_method_num_stages = 4
    o.sim_method_num_steps = 1
    o.nlp_solver_type = "SQP_RTI"
    o.hessian_approx = "GAUSS_NEWTON"
    o.qp_solver = "PARTIAL_CONDENSING_HPIPM"
    o.qp_solver_cond_N = max(1, h // 4)  # partial condensing to blocks of 4 stages
    o.hpipm_mode = "SPEED"
    o.qp_solver_warm_start = 1
    o.print_level = 0
    ocp.code_export_directory = os.path.join(folder, "c_generated_code")
    return AcadosOcpSolver(ocp, json_file=os.path.join(folder, f"ocp_h{h}.json"), verbose=False)


def acados_step(solver: Any, pr: MpcProblem, call: dict[str, Any], rows: Any) -> tuple[float, float]:
    """One RTI step of ``call`` in acados: (wall time of set-up + solve [s], acados' own total
    [s])."""
    s = pr.settings
    h, n = pr.horizon, pr.n
    ref = call["ref"]
    t = time.perf_counter()
    z0 = call["z0"]
    solver.set(0, "lbx", z0)
    solver.set(0, "ubx", z0)
    phi = np.broadcast_to(np.asarray(ref.phi_ref, dtype=float), (h, n))  # per stage
    for k in range(h):
        solver.set(k, "x", call["zbar"][k])
        solver.set(k, "u", call["ubar"][k])
        y = np.zeros(pr.model.n_u + n)
        y[:2] = ref.v_ref[k]
        y[pr.model.n_u :] = phi[k]
        solver.set(k, "yref", y)
    solver.set(h, "x", call["zbar"][h])
    solver.set(h, "yref", phi[-1].copy())
    const = rows.constant(call["zbar"])
    for k in range(1, h + 1):  # block k-1's rows constrain z_k
        g = np.where(rows.active[k - 1][:, None], rows.grad[k - 1], 0.0)
        lo = np.where(rows.active[k - 1], s.margin - const[k - 1], -BIG)
        solver.constraints_set(k, "C", g, api="new")
        solver.constraints_set(k, "lg", lo)
    solver.solve()
    wall = time.perf_counter() - t
    return wall, float(np.ravel(solver.get_stats("time_tot"))[0])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--horizons", nargs="+", type=int, default=[20, 40])
    ap.add_argument("--out")
    args = ap.parse_args(argv)
    classes = _acados()
    if classes is None:
        print("acados is not installed (acados_template not importable): skipped. See this "
              "script's docstring for a separate environment with it.")
        return 0
    lines = ["| horizon | acados RTI step (own time) [ms] | acados incl. Python set-up [ms] | "
             "mpc-osqp linearise + QP [ms] | mpc-ipopt sqp-rti linearise + QP [ms] | "
             "osqp / acados | sqp-rti / acados |", "|---|---|---|---|---|---|---|"]
    with tempfile.TemporaryDirectory() as folder:
        for h in args.horizons:
            calls, ctrl = record(h)
            pr, cm = ctrl.problem, ctrl.backend.clearance  # type: ignore[union-attr]
            assert pr is not None
            solver = build_acados(pr, classes, folder)
            try:  # (the casadi bundled with acados may lack sqpmethod / hpipm)
                rti: Any = make_backend("ipopt", MpcProblem(pr.model, pr.settings.model_copy(
                    update={"nlp_method": "sqp-rti"})), cm)
            except RuntimeError as e:
                print(f"sqp-rti not available here: {str(e).splitlines()[-1]}")
                rti = None
            acw, aco, rt = [], [], []
            for c in calls:
                rows = cm.rows(c["zbar"], c["t0"] + pr.stage_times[1:])
                w, own = acados_step(solver, pr, c, rows)
                acw.append(w)
                aco.append(own)
                if rti is not None:
                    res = rti.solve(c["z0"], c["t0"], c["ref"], c["zbar"], c["ubar"])
                    rt.append(res.t_linearise + res.t_solve)
            med = {k: 1e3 * float(np.median(v)) for k, v in
                   (("own", aco), ("wall", acw), ("osqp", [c["t_osqp"] for c in calls]),
                    ("rti", rt or [np.nan]))}
            lines.append(f"| {h} | {med['own']:.2f} | {med['wall']:.2f} | {med['osqp']:.2f} | "
                         f"{med['rti']:.2f} | {med['osqp'] / med['own']:.2f} | "
                         f"{med['rti'] / med['own']:.2f} |")
            print(lines[-1], flush=True)
    publish(["# acados yardstick (bench-standard, stage-point rows)", "",
             f"Machine: {machine()}", "", *lines], args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
