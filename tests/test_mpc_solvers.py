"""The QP and NLP backends as solvers (issue #11): a cost Hessian whose values change from solve
to solve within the fixed pattern, the per-solve budget, QP solvers through qpsolvers.

References are independent of the solvers: equality-constrained QPs solved as one dense KKT
system (numpy), and for the NLP the same problem with the changed Hessian built in from the
start. Tolerances: OSQP at eps 1e-9 with polishing reaches 1e-7 on these; IPOPT 1e-6.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.sparse as sp

from npd_mpc.errors import ConfigurationError, InfeasibleError
from npd_mpc.mpc import MpcSettings
from npd_mpc.mpc.clearance import ClearanceModel
from npd_mpc.mpc.controller import MpcController, make_backend
from npd_mpc.mpc.osqp_ import OsqpBackend, qp_time_limit
from npd_mpc.mpc.problem import MpcProblem, QpData
from npd_mpc.mpc.qpsolvers_ import check_qp_solver, to_qpsolvers
from npd_mpc.reduced import ReducedModel
from npd_mpc.scenario import load_scenario
from npd_mpc.simulate import simulate


def _problem(horizon: int = 6, **settings) -> tuple[MpcProblem, ClearanceModel, np.ndarray]:
    sc = load_scenario("bench-standard")
    st = sc.strategy.model_copy(update=settings)
    team = sc.build_team()
    model, z0 = ReducedModel.from_q(team, sc.q0_array())
    pr = MpcProblem(model, st, horizon=horizon)
    cm = ClearanceModel(sc.build_world(team), model, st.pairs_per_stage, st.cutoff,
                        midpoints=st.midpoints, margin=st.margin)
    return pr, cm, z0


def _equality_qp(rng: np.random.Generator, n: int, m: int, pattern: np.ndarray) -> QpData:
    """min 1/2 w'Pw + q'w s.t. A w = b, with P positive definite on the given upper-triangle
    pattern (values random), the first n rows of A the identity with infinite bounds."""
    iu, ju = np.nonzero(np.triu(pattern))
    vals = np.where(iu == ju, rng.uniform(2.0, 4.0, iu.size) + n, rng.uniform(-1.0, 1.0, iu.size))
    p = sp.csc_matrix((vals, (iu, ju)), shape=(n, n))
    p.sort_indices()
    eq = sp.csc_matrix(rng.standard_normal((m, n)) * (rng.uniform(size=(m, n)) < 0.4))
    a = sp.vstack([sp.identity(n), eq], format="csc")
    a.sort_indices()
    b = rng.standard_normal(m)
    lo = np.concatenate([np.full(n, -1e20), b])
    hi = np.concatenate([np.full(n, 1e20), b])
    return QpData(p, rng.standard_normal(n), a, lo, hi, {"box": slice(0, n)})


def _kkt(qp: QpData, n: int) -> np.ndarray:
    """The exact solution of an equality-constrained QP of :func:`_equality_qp`."""
    p = qp.P.toarray()
    full = p + p.T - np.diag(np.diag(p))
    eq = qp.A.toarray()[n:]
    m = eq.shape[0]
    kkt = np.block([[full, eq.T], [eq, np.zeros((m, m))]])
    return np.linalg.solve(kkt, np.concatenate([-qp.q, qp.l[n:]]))[:n]


def test_osqp_updates_hessian_values_within_the_pattern() -> None:
    """Several QPs on one backend: new P and A values in the same pattern are updated in place
    (no new setup) and solved as if set up afresh; a new pattern sets OSQP up again."""
    pr, cm, _ = _problem(osqp_eps=1e-10, osqp_max_iter=20000)
    be = OsqpBackend(pr, cm)
    be.options.update(polishing=True)
    rng = np.random.default_rng(0)
    n, m = 12, 5
    pattern = (rng.uniform(size=(n, n)) < 0.3) | np.eye(n, dtype=bool)
    pattern = pattern | pattern.T
    solvers = []
    first = _equality_qp(rng, n, m, pattern)
    for k in range(3):
        qp = first if k == 0 else _equality_qp(rng, n, m, pattern)
        # the same pattern, other values: the equality rows keep their pattern too
        qp.A = sp.csc_matrix((first.A.data * rng.uniform(0.5, 1.5, first.A.nnz),
                              first.A.indices, first.A.indptr), shape=first.A.shape)
        status, w, _, _, _ = be.solve_qp(qp, np.zeros(n))
        assert status == "solved"
        np.testing.assert_allclose(w, _kkt(qp, n), atol=1e-7)
        solvers.append(be._solver)
    assert solvers[0] is solvers[1] is solvers[2]  # updated in place, never set up again
    other = pattern.copy()
    other[0, n - 1] = other[n - 1, 0] = not pattern[0, n - 1]
    qp = _equality_qp(rng, n, m, other)
    status, w, _, _, _ = be.solve_qp(qp, np.zeros(n))
    assert status == "solved" and be._solver is not solvers[0]
    np.testing.assert_allclose(w, _kkt(qp, n), atol=1e-7)


def test_ipopt_takes_the_hessian_values_per_solve() -> None:
    """The NLP's Hessian values are parameters: a problem whose cost_hessian() returns other
    values (same pattern) gives the solution of the NLP built with those values."""
    pr, cm, z0 = _problem(w_internal=0.1)
    pr2, cm2, _ = _problem(w_internal=2.0)  # the same pattern and linear term, other values
    assert np.array_equal(pr.P.indices, pr2.P.indices)
    ref = pr.reference(z0, [1.0, 0.0])
    ref.phi_ref = ref.phi_ref + 0.3  # turn the platforms: the internal modes' weight matters
    np.testing.assert_array_equal(pr.q_vector(ref), pr2.q_vector(ref))
    ubar = np.zeros((pr.horizon, pr.model.n_u))
    ubar[:, 0] = 1.0
    zbar = pr.rollout(z0, ubar)
    a = make_backend("ipopt", pr, cm)
    pr.cost_hessian = lambda _ref: pr2.P  # type: ignore[attr-defined]
    got = a.solve(z0, 0.0, ref, zbar, ubar)
    want = make_backend("ipopt", pr2, cm2).solve(z0, 0.0, ref, zbar, ubar)
    plain = make_backend("ipopt", _problem(w_internal=0.1)[0], cm).solve(z0, 0.0, ref, zbar, ubar)
    assert got.ok and want.ok and plain.ok
    np.testing.assert_allclose(got.u, want.u, atol=1e-6)
    assert np.max(np.abs(plain.u - want.u)) > 1e-3  # the values did change the solution


def test_a_centred_qp_has_the_solution_less_the_origin() -> None:
    """QpData.centred(o) is the same QP in w - o: its exact solution (a dense KKT solve, 1e-9)
    plus o is the original's, the finite bounds move by A o and the infinite ones stay."""
    rng = np.random.default_rng(11)
    n, m = 9, 4
    pattern = (rng.uniform(size=(n, n)) < 0.4) | np.eye(n, dtype=bool)
    qp = _equality_qp(rng, n, m, pattern | pattern.T)
    qp.w_bar = rng.standard_normal(n)
    origin = 1e3 * rng.standard_normal(n)
    moved = qp.centred(origin)
    assert np.allclose(_kkt(moved, n) + origin, _kkt(qp, n), rtol=0.0, atol=1e-9)
    assert np.array_equal(moved.l[:n], qp.l[:n]) and np.array_equal(moved.u[:n], qp.u[:n])
    assert np.allclose(moved.l[n:], qp.l[n:] - qp.A.toarray()[n:] @ origin, atol=1e-9)
    assert np.array_equal(moved.w_bar, qp.w_bar - origin)
    assert moved.P is qp.P and moved.A is qp.A  # the matrices (and their patterns) are shared


def _moved(dx: float, dy: float, guided: bool):
    """bench-standard (plain or guided MPC) with the whole scene moved by (dx, dy) [m]."""
    from npd_mpc.scenario import scenario_from_dict

    d = load_scenario("bench-standard").model_dump()
    for q in d["team"]["q0"]:
        q[0] += dx
        q[1] += dy
    for ob in d["obstacles"]:
        ob["center"] = [ob["center"][0] + dx, ob["center"][1] + dy]
    d["strategy"].update(guided=guided, qp_budget=10.0, osqp_centred=True)  # no wall-time stops
    return scenario_from_dict(d)


@pytest.mark.parametrize("guided", [False, True])
def test_the_closed_loop_does_not_depend_on_where_the_origin_is(guided: bool) -> None:
    """bench-standard, and the same scene 1118 m away (moved by (1000, -500) m): the same ADMM
    iterations at every step and the same applied inputs (to 1e-6; positions of 1e3 m carry
    1e-13 m rounding), with osqp_centred: OSQP solves each QP about the object's position. In
    world coordinates (the default) its relative tolerances loosen with the distance (the
    plain run took 405 against 910 ADMM iterations over 6 s, and its plans used 1.2 cm of
    clearance slack against 1 mm)."""
    runs = []
    for dx, dy in ((0.0, 0.0), (1000.0, -500.0)):
        sc = _moved(dx, dy, guided)
        team = sc.build_team()
        world = sc.build_world(team)
        ctrl = MpcController(team, sc.strategy, world, sc.command_velocity(), solver="osqp")
        simulate(team, sc.q0_array(), ctrl, 2.5, dt=sc.dt, control_period=sc.control_period,
                 world=world)
        runs.append(ctrl)
    near, far = runs
    iters = [[r.get("iterations") for r in c.results] for c in runs]
    assert iters[0] == iters[1]
    if guided:  # the comparisons ran too, and the same in both
        assert any(r.get("candidates_solved", 1) > 1 for r in near.results)
        assert [r.get("route") for r in near.results] == [r.get("route") for r in far.results]
    else:  # round the obstacle, where the tolerance told
        assert max(i for i in iters[0] if i is not None) > 15
    assert np.allclose(np.asarray(near.applied), np.asarray(far.applied), rtol=0.0, atol=1e-6)


def test_budget_stops_fall_back_or_keep_a_feasible_iterate() -> None:
    """A QP that needs more ADMM iterations than allowed ends at the budget: its iterate is kept
    only if the constraints hold to 10 eps ('inaccurate'), else the solve fails."""
    pr, cm, z0 = _problem(osqp_max_iter=10, osqp_eps=1e-7)
    be = OsqpBackend(pr, cm)
    rng = np.random.default_rng(1)
    n = 12
    pattern = np.eye(n, dtype=bool) | (rng.uniform(size=(n, n)) < 0.3)
    qp = _equality_qp(rng, n, 5, pattern | pattern.T)
    status, w, iters, res, detail = be.solve_qp(qp, np.zeros(n))
    assert iters == 10 and "maximum iterations" in detail and be.budget_stops == 1
    assert res > be.accept_residual and status == "failed" and w is None
    # a looser tolerance, from near the solution: the constraints hold, the iterate is kept
    pr, cm, z0 = _problem(osqp_max_iter=10, osqp_eps=1e-3)
    be = OsqpBackend(pr, cm)
    status, w, iters, res, detail = be.solve_qp(qp, _kkt(qp, n) + 1e-4)
    assert res <= be.accept_residual and w is not None and status in ("solved", "inaccurate")


def test_the_retry_from_cold_duals_shares_the_iteration_cap() -> None:
    """A solve that fails from the stored duals (here: its first OSQP run is made to report
    'primal infeasible' after ``used`` iterations) is retried from cold duals with the iterations
    left of ``iteration_cap``, if at least a quarter of it is left; a backend told not to retry
    (a comparison) never is. The reported iterations are the sum of both runs."""
    pr, cm, z0 = _problem(osqp_eps=1e-6)
    rng = np.random.default_rng(5)
    n = 14
    pattern = np.eye(n, dtype=bool) | (rng.uniform(size=(n, n)) < 0.3)
    qp = _equality_qp(rng, n, 6, pattern | pattern.T)
    for used, retry, retried in ((30, True, True), (80, True, False), (30, False, False)):
        be = OsqpBackend(pr, cm)
        be.iteration_cap, be.retry = 100, retry
        be.solve_qp(qp, np.zeros(n))  # set up; its duals are stored
        real, runs = be._run, []

        def run(real=real, runs=runs, be=be, used=used):
            runs.append(int(be._solver.settings.max_iter))
            if len(runs) == 1:
                return "primal infeasible", used, float("inf"), None, None
            return real()

        be._run = run
        status, w, iters, res, detail = be.solve_qp(qp, np.zeros(n))
        if retried:
            assert runs == [100, 70] and status == "solved" and 30 < iters <= 100
            np.testing.assert_allclose(w, _kkt(qp, n), atol=1e-4)
        else:
            assert runs == [100] and status == "infeasible" and iters == used and w is None
        assert int(be._solver.settings.max_iter) == 100  # restored for the next solve


def test_a_solve_stopped_by_the_step_budget_goes_on_when_nothing_is_usable() -> None:
    """The active candidate's QP that stops at ``iteration_cap`` with its constraints not
    holding to 10 eps goes on from where it stopped, up to ``rescue_cap`` in all (the answer
    is then OSQP's solution, to its tolerance); a comparison's (no retry) stops there."""
    pr, cm, z0 = _problem(osqp_eps=1e-7, osqp_max_iter=4000)
    rng = np.random.default_rng(1)
    n = 12
    pattern = np.eye(n, dtype=bool) | (rng.uniform(size=(n, n)) < 0.3)
    qp = _equality_qp(rng, n, 5, pattern | pattern.T)
    exact = _kkt(qp, n)
    active = OsqpBackend(pr, cm)
    active.iteration_cap = 10
    status, w, iters, res, detail = active.solve_qp(qp, np.zeros(n))
    assert active.rescues == 1 and 10 < iters <= 4000 and status == "solved"
    np.testing.assert_allclose(w, exact, atol=1e-4)
    compare = OsqpBackend(pr, cm)
    compare.iteration_cap, compare.retry = 10, False
    status, w, iters, res, detail = compare.solve_qp(qp, np.zeros(n))
    assert compare.rescues == 0 and iters == 10 and status == "failed" and w is None


def test_a_comparison_iterates_in_phases_that_continue_one_solve() -> None:
    """A comparison's QP (no retry) with ``phase_iterations`` set runs its ADMM iterations that
    many at a time, pausing between them; OSQP goes on from its own iterate, so the answer, its
    iterations and the stored duals are those of the same QP solved in one phase (to 1e-12:
    the same arithmetic). The iteration cap is back for the next solve, also when the
    comparison is dropped between phases."""
    pr, cm, z0 = _problem(osqp_eps=1e-12)  # beyond reach in 60 iterations: all are run
    rng = np.random.default_rng(3)
    n = 14
    pattern = np.eye(n, dtype=bool) | (rng.uniform(size=(n, n)) < 0.3)
    qp = _equality_qp(rng, n, 6, pattern | pattern.T)
    answers = []
    for chunk in (0, 10, 7):
        be = OsqpBackend(pr, cm)
        be.iteration_cap, be.retry, be.phase_iterations = 60, False, chunk
        be._load(qp)
        runs, real = [], be._run

        def run(real=real, runs=runs, be=be):
            out = real()
            runs.append(out[1])
            return out

        be._run = run
        phases = be._iterate_phases(qp, np.zeros(n))
        pauses = 0
        while True:
            try:
                next(phases)
                pauses += 1
            except StopIteration as done:
                status, w, iters, prim, detail = done.value
                break
        # stopped by the cap, never by a phase's end
        assert detail in ("OSQP: maximum iterations reached", "OSQP: solved inaccurate")
        assert iters == 60 and sum(runs) == 60
        if chunk:
            assert max(runs) <= chunk and pauses == len(runs) - 1 == math.ceil(60 / chunk) - 1
        else:
            assert pauses == 0 and runs == [60]
        assert int(be._solver.settings.max_iter) == 60
        answers.append((w, be._y, prim))
    for w, y, prim in answers[1:]:
        np.testing.assert_allclose(w, answers[0][0], rtol=0, atol=1e-12)
        np.testing.assert_allclose(y, answers[0][1], rtol=0, atol=1e-12)
        assert math.isclose(prim, answers[0][2], rel_tol=1e-9)
    # dropped after its first phase: the cap is restored for the backend's next solve
    be = OsqpBackend(pr, cm)
    be.iteration_cap, be.retry, be.phase_iterations = 60, False, 10
    be._load(qp)
    phases = be._iterate_phases(qp, np.zeros(n))
    next(phases)
    assert int(be._solver.settings.max_iter) == 10
    phases.close()
    assert int(be._solver.settings.max_iter) == 60
    # the active candidate's solve (with its retry) is never split
    be.retry = True
    phases = be._iterate_phases(qp, np.zeros(n))
    with pytest.raises(StopIteration):
        next(phases)


def test_a_closed_loop_step_stops_at_step_max_iter() -> None:
    """bench-standard, plain MPC with a tight OSQP tolerance (1e-6) and step_max_iter = 12 (and
    no room to go on: osqp_max_iter = 12 too): no step's QP takes more than 12 ADMM iterations; a step that stops there without its
    constraints holding to 10 eps fails and replays its shifted plan, then stops safely (the
    iterate kept when they hold: test_budget_stops_fall_back_or_keep_a_feasible_iterate); the
    run completes without contact."""
    sc = load_scenario("bench-standard")
    # (the largest wall-time budget, 1 s a QP: a loaded machine does not change the outcome)
    st = sc.strategy.model_copy(update={"guided": False, "osqp_eps": 1e-6, "step_max_iter": 12,
                                        "osqp_max_iter": 12, "qp_budget": 10.0})
    team = sc.build_team()
    world = sc.build_world(team)
    ctrl = MpcController(team, st, world, sc.command_velocity(), solver="osqp")
    res = simulate(team, sc.q0_array(), ctrl, 3.0, dt=sc.dt, control_period=sc.control_period,
                   world=world)
    steps = [r for r in ctrl.results if "iterations" in r]
    assert steps and max(r["iterations"] for r in steps) <= 12
    assert any(r["status"] == "failed" and r["iterations"] == 12 for r in steps)  # stopped
    for r in steps:
        assert r["mode"] == ("plan" if r["status"] in ("solved", "inaccurate") else
                             "shifted_plan" if r["mode"] != "safe_stop" else "safe_stop")
    assert res.status == "completed" and float(np.min(res.clearance)) > 0.0


def test_time_limit_from_the_solve_period_and_candidates() -> None:
    st = MpcSettings(step=0.1, qp_budget=0.5)
    assert qp_time_limit(st) == pytest.approx(0.05)
    assert qp_time_limit(st, candidates=2) == pytest.approx(0.025)
    assert qp_time_limit(st.model_copy(update={"solve_period": 0.2})) == pytest.approx(0.1)


def test_a_start_outside_the_limits_is_refused_at_once() -> None:
    """A start the MPC's limits exclude (here a shoulder beyond alpha_limits) would make every QP
    infeasible: it is refused at once with one line, not stepped through the iteration cap.
    (thesis-swing's arm behind its platform is not such a start: see test_mpc_guided.py.)"""
    sc = load_scenario("thesis-swing").with_strategy("mpc-osqp")
    st = sc.strategy.model_copy(update={"alpha_limits": (-2.0, 2.0)})
    team = sc.build_team()
    ctrl = MpcController(team, st, sc.build_world(team), sc.command_velocity())
    with pytest.raises(InfeasibleError, match=r"robot 1 starts with alpha = 2\.5 rad outside"):
        ctrl(0.0, sc.q0_array())


def test_qpsolvers_form_of_the_qp_is_the_same_problem() -> None:
    """to_qpsolvers: bounds from the identity rows, equalities, one-sided rows; solved by the
    OSQP that qpsolvers drives (always installed) it gives the dense KKT solution."""
    import qpsolvers

    rng = np.random.default_rng(3)
    n = 10
    pattern = np.eye(n, dtype=bool) | (rng.uniform(size=(n, n)) < 0.3)
    qp = _equality_qp(rng, n, 4, pattern | pattern.T)
    prob = to_qpsolvers(qp, n)
    assert prob.A.shape == (4, n) and prob.G is None and np.all(np.isinf(prob.lb))
    sol = qpsolvers.solve_problem(prob, solver="osqp", eps_abs=1e-10, eps_rel=1e-10,
                                  max_iter=50000, polishing=True)
    np.testing.assert_allclose(sol.x, _kkt(qp, n), atol=1e-6)
    # a one-sided row and a finite bound become G rows and bounds
    qp.l[0], qp.u[1] = -0.5, 0.25
    qp.A = sp.vstack([qp.A, sp.csc_matrix(np.ones((1, n)))], format="csc")
    qp.l, qp.u = np.append(qp.l, -1e20), np.append(qp.u, 3.0)
    prob = to_qpsolvers(qp, n)
    assert prob.G.shape == (1, n) and prob.h[0] == 3.0
    assert prob.lb[0] == -0.5 and prob.ub[1] == 0.25


def test_unknown_or_missing_qp_solver_is_a_clear_error() -> None:
    assert check_qp_solver("osqp") == "osqp"
    with pytest.raises(ValueError, match="unknown QP solver 'nosuch'"):
        check_qp_solver("nosuch")
    with pytest.raises(ValueError, match="qp_solver"):
        MpcSettings(qp_solver="nosuch")
    import qpsolvers

    missing = [s for s in ("gurobi", "mosek", "qpoases", "hpipm") if s not in
               qpsolvers.available_solvers]
    if missing:
        with pytest.raises(ValueError, match="not installed: pip install"):
            check_qp_solver(missing[0])
    pr, cm, _ = _problem()
    # settings that skipped validation (model_construct) still get a clear error from the backend
    pr.settings = MpcSettings.model_construct(**{**dict(pr.settings), "qp_solver": "nosuch"})
    with pytest.raises(ConfigurationError, match="unknown QP solver"):
        make_backend("osqp", pr, cm)


def _near_obstacle() -> tuple[MpcProblem, ClearanceModel, np.ndarray, object, np.ndarray,
                              np.ndarray]:
    """bench-standard's problem (horizon 12) at a state where the obstacle's rows are active."""
    pr, cm, z0 = _problem(horizon=12)
    z0 = z0.copy()
    z0[0] += 1.9  # the obstacle at x = 3 is within the horizon
    ref = pr.reference(z0, [1.0, 0.0])
    ubar = np.zeros((pr.horizon, pr.model.n_u))
    ubar[:, 0] = 1.0
    return pr, cm, z0, ref, pr.rollout(z0, ubar), ubar


def test_sqp_rti_step_is_the_qp_solution() -> None:
    """nlp_method 'sqp-rti' (sqpmethod, one Gauss-Newton iteration, HPIPM on the stage-structured
    form) takes the step of the QP the OSQP backend solves: the same linearisation, cost and
    clearance rows (OSQP at 1e-9 with polishing as the reference)."""
    pr, cm, z0, ref, zbar, ubar = _near_obstacle()
    rows = cm.rows(zbar, pr.stage_times[1:])
    assert rows.active.any()
    rti = make_backend("ipopt", MpcProblem(pr.model, pr.settings.model_copy(
        update={"nlp_method": "sqp-rti"}), horizon=12), cm)
    qp = OsqpBackend(MpcProblem(pr.model, pr.settings.model_copy(
        update={"osqp_eps": 1e-9, "osqp_max_iter": 100000, "osqp_dualgap": True}),
        horizon=12), cm)
    qp.options.update(polishing=True)
    a = rti.solve(z0, 0.0, ref, zbar, ubar, iterations=1)
    b = qp.solve(z0, 0.0, ref, zbar, ubar, iterations=1)
    assert a.ok and b.ok and a.sqp_iterations == b.sqp_iterations == 1
    np.testing.assert_allclose(a.u, b.u, atol=1e-4)
    np.testing.assert_allclose(a.z, b.z, atol=1e-4)


def test_fatrop_solves_the_ipopt_nlp() -> None:
    """nlp_method 'fatrop' (the stage-structured NLP) converges to IPOPT's solution."""
    pr, cm, z0, ref, zbar, ubar = _near_obstacle()
    fat = make_backend("ipopt", MpcProblem(pr.model, pr.settings.model_copy(
        update={"nlp_method": "fatrop"}), horizon=12), cm)
    ipo = make_backend("ipopt", pr, cm)
    a = fat.solve(z0, 0.0, ref, zbar, ubar)
    b = ipo.solve(z0, 0.0, ref, zbar, ubar)
    assert a.ok and b.ok
    np.testing.assert_allclose(a.u, b.u, atol=1e-4)
    assert a.cost == pytest.approx(b.cost, abs=1e-4)  # both to tolerance 1e-6


def test_sqp_rti_refuses_input_rate_weights() -> None:
    """HPIPM's stage structure cannot couple consecutive inputs: w_rate > 0 is a clear error."""
    from npd_mpc.mpc.structured import StructuredNlpBackend

    pr, cm, _ = _problem()
    pr2 = MpcProblem(pr.model, pr.settings.model_copy(update={"nlp_method": "sqp-rti",
                                                               "w_rate": 0.01}))
    with pytest.raises(ConfigurationError, match="w_rate = 0"):
        StructuredNlpBackend(pr2, cm)


def test_a_failed_refactorisation_is_reported_not_solved_stale() -> None:
    """OSQP's update prints "KKT matrix is not quasidefinite" and carries on with its old
    factorisation; the backend reads the exit flag, sets OSQP up afresh, and a problem that is
    not convex then fails the solve instead of returning the stale QP's solution."""
    rng = np.random.default_rng(5)
    pattern = np.eye(6, dtype=bool)
    pattern[0, 1] = pattern[1, 0] = True
    good = _equality_qp(rng, 6, 2, pattern)
    pr, cm, _ = _problem()
    be = OsqpBackend(pr, cm)
    status, w, *_ = be.solve_qp(good, np.zeros(6))
    assert status == "solved" and np.allclose(w, _kkt(good, 6), atol=1e-2)
    bad_p = good.P.copy()
    bad_p.data[-1] = -1e6  # an indefinite Hessian in the same pattern
    bad = QpData(bad_p, good.q, good.A, good.l, good.u, good.row_blocks)
    assert be._update(bad.q, bad.l, bad.u, bad.P.data, bad.A.data) is False
    with pytest.raises(Exception):  # noqa: B017 - OSQP's setup refuses it (exit code 4, non-convex)
        be.solve_qp(bad, np.zeros(6))


@pytest.mark.parametrize("guided", [False, True])
def test_sqp_rti_in_closed_loop(guided: bool) -> None:
    """The structured NLP backend in the controller: its multipliers shift by the stage map of a
    re-solve, and the guided controller clones it per candidate."""
    from npd_mpc.simulate import simulate

    sc = load_scenario("bench-standard")
    st = MpcSettings.model_validate({**sc.strategy.model_dump(), "nlp_method": "sqp-rti",
                                     "guided": guided})
    team = sc.build_team()
    world = sc.build_world(team)
    ctrl = MpcController(team, st, world, sc.command_velocity(), solver="ipopt")
    res = simulate(team, sc.q0_array(), ctrl, 0.6, dt=sc.dt, control_period=sc.control_period,
                   world=world)
    assert res.status == "completed", res.reason
    assert all(r["mode"] == "plan" for r in res.info)


@pytest.mark.parametrize("shift", ["one", "two", "map"])
def test_duals_shift_block_by_block(shift: str) -> None:
    """OsqpBackend.shift_duals moves each row block's duals by stages (the box rows of z over
    H+1 stages, of u and the slacks over H; dynamics, arm, rates and clearance rows over H),
    the last stage repeated: checked against a per-row rebuild from the row blocks (a uniform
    shift of one and two stages, and the stage map of a non-uniform grid), exactly, twice in a
    row (the second from the gather index kept for the first)."""
    pr, cm, _ = _problem()
    lay, h = pr.layout, pr.horizon
    m = {"one": 1, "two": 2, "map": np.array([0, 2, 3, 3, 5, 5])}[shift]
    old = {1: np.arange(h) + 1, 2: np.arange(h) + 2}.get(m if np.ndim(m) == 0 else -1, m)
    be = OsqpBackend(pr, cm)
    rng = np.random.default_rng(2)
    blocks = pr.row_blocks
    box = blocks["box"].start
    segs = [(box, h + 1, lay.n_z), (box + lay.u0, h, lay.n_u), (box + lay.s0, h, lay.k_pairs),
            (blocks["dynamics"].start, h, lay.n_z), (blocks["arm_x"].start, h, pr.n),
            (blocks["rates"].start, h, 4 * pr.n), (blocks["clearance"].start, h, lay.k_pairs)]
    assert sum(st * per for _, st, per in segs) == pr.n_rows
    for _ in range(2):
        y = rng.standard_normal(pr.n_rows)
        want = y.copy()
        for start, stages, per in segs:
            src = np.concatenate([old, [h]]) if stages == h + 1 else old
            for k in range(stages):
                j = min(int(src[k]), stages - 1)
                want[start + k * per : start + (k + 1) * per] = y[start + j * per : start + (j + 1) * per]
        be._y = y.copy()
        be.shift_duals(m)
        assert np.array_equal(be._y, want)
    be._y = y.copy()
    be.shift_duals(0)
    assert np.array_equal(be._y, y)


def test_the_polished_answer_is_the_exact_qp_solution() -> None:
    """osqp_polish (off by default): a QP near the obstacle, at the default osqp_eps (3e-4, the
    duality-gap test off), is answered with its exact solution (unpolished OSQP at 1e-9 as the
    reference; 1e-6 fits a direct KKT solve against ADMM at 1e-9) and counted as polished;
    without polishing the answer is only eps-accurate ADMM (the first input off by more than
    1e-3)."""
    pr, cm, z0, ref, zbar, ubar = _near_obstacle()
    assert not pr.settings.osqp_polish and not pr.settings.osqp_dualgap
    exact = OsqpBackend(MpcProblem(pr.model, pr.settings.model_copy(
        update={"osqp_eps": 1e-9, "osqp_max_iter": 100000, "osqp_dualgap": True}),
        horizon=12), cm)
    want = exact.solve(z0, 0.0, ref, zbar, ubar, iterations=1)
    admm = OsqpBackend(pr, cm)
    assert not admm.options["polishing"] and not admm.options["check_dualgap"]
    loose = admm.solve(z0, 0.0, ref, zbar, ubar, iterations=1)
    assert want.ok and loose.ok and admm.polished == exact.polished == 0
    assert np.max(np.abs(loose.u[0] - want.u[0])) > 1e-3
    polish = OsqpBackend(MpcProblem(pr.model, pr.settings.model_copy(
        update={"osqp_polish": True}), horizon=12), cm)
    assert polish.options["polishing"]
    got = polish.solve(z0, 0.0, ref, zbar, ubar, iterations=1)
    assert got.ok and polish.polished == 1
    np.testing.assert_allclose(got.u, want.u, atol=1e-6)
    np.testing.assert_allclose(got.z, want.z, atol=1e-6)
    # the duality-gap test is OSQP's setting
    assert OsqpBackend(MpcProblem(pr.model, pr.settings.model_copy(
        update={"osqp_dualgap": True}), horizon=12), cm).options["check_dualgap"]


def test_osqp_alpha_reaches_the_workspace_and_changes_the_iterations() -> None:
    """osqp_alpha is OSQP's relaxation parameter: the default is OSQP's own (1.6), a value set
    in the settings is the workspace's, and on a QP near the obstacle it changes how many ADMM
    iterations OSQP takes (a relaxation that did nothing would not), both answers solved."""
    pr, cm, z0, ref, zbar, ubar = _near_obstacle()
    assert pr.settings.osqp_alpha == 1.6
    iters = {}
    for alpha in (1.6, 1.0):
        be = OsqpBackend(MpcProblem(pr.model, pr.settings.model_copy(
            update={"osqp_alpha": alpha}), horizon=12), cm)
        res = be.solve(z0, 0.0, ref, zbar, ubar, iterations=1)
        assert res.ok and be._solver is not None
        assert be._solver.settings.alpha == pytest.approx(alpha, abs=1e-12)
        iters[alpha] = res.iterations
    assert iters[1.6] != iters[1.0], iters


def test_scaled_termination_reaches_the_workspace_and_changes_the_iterations() -> None:
    """osqp_scaled_termination is OSQP's scaled_termination: set in the settings, it is the
    workspace's, and on a QP near the obstacle the test on the equilibrated residuals stops at
    another iteration than the test on the original's, both answers solved."""
    pr, cm, z0, ref, zbar, ubar = _near_obstacle()
    iters = {}
    for scaled in (False, True):
        be = OsqpBackend(MpcProblem(pr.model, pr.settings.model_copy(
            update={"osqp_scaled_termination": scaled}), horizon=12), cm)
        res = be.solve(z0, 0.0, ref, zbar, ubar, iterations=1)
        assert res.ok and be._solver is not None
        assert bool(be._solver.settings.scaled_termination) is scaled
        iters[scaled] = res.iterations
    assert iters[False] != iters[True], iters


@pytest.mark.parametrize("solver", ["osqp", "piqp"])
def test_a_qp_out_of_range_fails_without_reaching_the_solver(
        solver: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """A linearisation near an arm singularity gives constraint entries of 1e7-1e10 (seen on
    generated scenarios in comparison candidates), which OSQP cannot factorise (it prints to
    stdout): such a QP fails at once with a detail naming the row block; entries up to the limit
    and finite data pass."""
    from npd_mpc.mpc.problem import QP_ENTRY_LIMIT
    from npd_mpc.mpc.qpsolvers_ import QpsolversBackend

    if solver != "osqp":
        pytest.importorskip(solver)
    rng = np.random.default_rng(3)
    good = _equality_qp(rng, 6, 2, np.eye(6, dtype=bool))
    good.row_blocks["dynamics"] = slice(6, 8)
    assert good.out_of_range() is None
    a = good.A.copy()
    row_of = a.indices
    k = int(np.flatnonzero(row_of >= 6)[0])  # an entry of a 'dynamics' row
    a.data[k] = QP_ENTRY_LIMIT  # at the limit: still passes
    assert QpData(good.P, good.q, a, good.l, good.u, good.row_blocks).out_of_range() is None
    a.data[k] = -3e10
    bad = QpData(good.P, good.q, a, good.l, good.u, good.row_blocks)
    why = bad.out_of_range()
    assert why is not None and "dynamics row" in why and "3e+10" in why
    nan_q = QpData(good.P, np.full(6, np.nan), good.A, good.l, good.u, good.row_blocks)
    assert "not finite" in (nan_q.out_of_range() or "")
    # a non-finite entry of P or A is caught too (A's through its largest magnitude)
    for bad_entry in (np.inf, -np.inf, np.nan):
        p_bad, a_bad = good.P.copy(), good.A.copy()
        p_bad.data[0] = bad_entry
        a_bad.data[-1] = bad_entry
        for qp_bad in (QpData(p_bad, good.q, good.A, good.l, good.u, good.row_blocks),
                       QpData(good.P, good.q, a_bad, good.l, good.u, good.row_blocks)):
            assert "not finite" in (qp_bad.out_of_range() or ""), bad_entry

    pr, cm, _ = _problem(qp_solver=solver)
    be = OsqpBackend(pr, cm) if solver == "osqp" else QpsolversBackend(pr, cm)
    monkeypatch.setattr(pr, "qp", lambda *args, **kw: bad)
    called = []
    monkeypatch.setattr(be, "solve_qp", lambda *args: called.append(1))
    if solver == "osqp":
        monkeypatch.setattr(be, "_load", lambda *args: called.append(1))
    timing = {"linearise": 0.0, "solve": 0.0}
    sub = be._subproblem(None, np.zeros((1, 1)), np.zeros((1, 1)), None, None, timing)
    assert sub.status == "failed" and sub.w is None and "dynamics row" in sub.detail
    assert called == []


def test_each_shift_gets_its_own_gather_index_and_no_duals_is_a_no_op() -> None:
    """One backend shifting by one stage, then by a stage map, then by one again: each result is
    the one a fresh backend gives for that shift alone (the gather indices are kept per shift);
    with no stored duals a shift does nothing."""
    pr, cm, _ = _problem()
    rng = np.random.default_rng(4)
    y = rng.standard_normal(pr.n_rows)
    shifts = (1, np.array([0, 2, 3, 3, 5, 5]), 1)
    want = []
    for m in shifts:
        fresh = OsqpBackend(pr, cm)
        fresh._y = y.copy()
        fresh.shift_duals(m)
        want.append(fresh._y)
    be = OsqpBackend(pr, cm)
    for m, w in zip(shifts, want):
        be._y = y.copy()
        be.shift_duals(m)
        assert np.array_equal(be._y, w)
    assert not np.array_equal(want[0], want[1])
    empty = OsqpBackend(pr, cm)
    empty.shift_duals(1)
    assert empty._y is None


class _ScriptedOsqp:
    """Stands in for the OSQP workspace in OsqpBackend._iterate: records the settings updates
    and warm starts; the runs' outcomes come from a script (see _scripted)."""

    def __init__(self, cap: int, time_limit: float) -> None:
        from types import SimpleNamespace

        self.settings = SimpleNamespace(max_iter=cap, rho=0.37, time_limit=time_limit)
        self.warm: list[tuple[np.ndarray, np.ndarray]] = []

    def update_settings(self, **kw: object) -> None:
        for k, v in kw.items():
            setattr(self.settings, k, v)

    def warm_start(self, x: np.ndarray, y: np.ndarray) -> None:
        self.warm.append((np.array(x, copy=True), np.array(y, copy=True)))


def _scripted(outcomes: list[tuple[str, int, float]], y_stored: np.ndarray | None = None,
              x_value: float = 0.5) -> tuple[OsqpBackend, _ScriptedOsqp, list[dict], object]:
    """A backend (iteration_cap 100, rescue_cap 400) whose OSQP runs return ``outcomes``
    (status, iterations, primal residual) in turn, with every primal entry ``x_value``,
    recording each run's settings."""
    from types import SimpleNamespace

    pr, cm, _ = _problem()
    be = OsqpBackend(pr, cm)
    be.iteration_cap, be.rescue_cap = 100, 400
    fake = _ScriptedOsqp(100, be.time_limit)
    be._solver = fake  # type: ignore[assignment]
    be._y = None if y_stored is None else y_stored.copy()
    runs: list[dict] = []
    n = pr.layout.n_w

    def run() -> tuple:
        raw, iters, prim = outcomes[len(runs)]
        runs.append(dict(vars(fake.settings)))
        return raw, iters, prim, np.full(n, x_value), np.full(pr.n_rows, 0.25)

    be._run = run  # type: ignore[method-assign]
    qp = SimpleNamespace(A=SimpleNamespace(shape=(pr.n_rows, n)))
    return be, fake, runs, qp


def test_the_first_run_starts_from_the_stored_duals_or_from_zero() -> None:
    pr, _, _ = _problem()
    y = np.random.default_rng(3).standard_normal(pr.n_rows)
    x0 = np.full(pr.layout.n_w, 0.1)
    for stored in (y, None):
        be, fake, runs, qp = _scripted([("solved", 7, 1e-9)], stored)
        status, w, iters, prim, _ = be._iterate(qp, x0)
        assert status == "solved" and iters == 7 and len(runs) == 1
        assert np.array_equal(fake.warm[0][0], x0)
        assert np.array_equal(fake.warm[0][1], y if stored is not None else np.zeros(pr.n_rows))
        assert np.array_equal(be._y, np.full(pr.n_rows, 0.25))  # the answer's duals are kept


def test_the_retry_starts_cold_with_the_initial_rho_and_what_is_left() -> None:
    """A run that fails from stored duals after 30 (then 75) of 100 iterations is retried from
    the same primal guess and zero duals, with the initial rho, the iterations left (70, then
    exactly a quarter: 25) and the wall time left; the settings are restored afterwards and the
    reported iterations are the sum."""
    pr, _, _ = _problem()
    x0 = np.full(pr.layout.n_w, 0.1)
    for used in (30, 75):
        be, fake, runs, qp = _scripted([("primal infeasible", used, math.inf),
                                        ("solved", 12, 1e-9)], np.ones(pr.n_rows))
        status, w, iters, prim, _ = be._iterate(qp, x0)
        assert status == "solved" and iters == used + 12 and len(runs) == 2
        retry = runs[1]
        assert retry["max_iter"] == 100 - used and retry["rho"] == pr.settings.osqp_rho
        assert 0 < retry["time_limit"] < be.time_limit
        assert np.array_equal(fake.warm[1][0], x0)
        assert np.array_equal(fake.warm[1][1], np.zeros(pr.n_rows))
        assert fake.settings.max_iter == 100 and fake.settings.time_limit == be.time_limit


def test_the_rescue_goes_on_to_rescue_cap_and_is_counted() -> None:
    """Stopped at iteration_cap with the constraints not holding to 10 eps (no stored duals, so
    no retry): the same run goes on for rescue_cap minus the iterations used, within the wall
    time left; settings restored, iterations summed, every rescue counted."""
    be, fake, runs, qp = _scripted([("maximum iterations reached", 100, 1.0), ("solved", 40, 1e-9),
                                    ("maximum iterations reached", 100, 1.0), ("solved", 5, 1e-9)])
    x0 = np.zeros(be.problem.layout.n_w)
    status, w, iters, prim, _ = be._iterate(qp, x0)
    assert status == "solved" and iters == 140 and be.rescues == 1
    assert runs[1]["max_iter"] == 300 and 0 < runs[1]["time_limit"] < be.time_limit
    assert fake.settings.max_iter == 100 and fake.settings.time_limit == be.time_limit
    be._y = None  # (no retry from cold duals on the second solve either)
    assert be._iterate(qp, x0)[2] == 105 and be.rescues == 2
    assert be.budget_stops == 0  # both ended solved


def test_an_iterate_within_the_accepted_residual_is_kept_and_budget_stops_counted() -> None:
    """At the cap with the primal residual exactly 10 osqp_eps: kept ('inaccurate'), no rescue;
    each such stop counts."""
    pr, _, _ = _problem()
    acc = 10.0 * pr.settings.osqp_eps
    be, fake, runs, qp = _scripted([("maximum iterations reached", 100, acc)] * 2)
    x0 = np.zeros(pr.layout.n_w)
    for k in (1, 2):
        status, w, iters, prim, _ = be._iterate(qp, x0)
        assert np.array_equal(be._y, np.full(pr.n_rows, 0.25))  # its duals kept for the next
        be._y = None
        assert status == "inaccurate" and w is not None and iters == 100
        assert be.rescues == 0 and be.budget_stops == k and len(runs) == k


def test_a_wall_time_stop_counts_and_a_non_finite_answer_fails() -> None:
    """OSQP stopped by its time limit with the constraints not holding: failed, counted as a
    budget stop, not rescued (the time is gone); 'solved', or stopped within the accepted
    residual, with a non-finite primal: failed, and the stored duals dropped."""
    be, fake, runs, qp = _scripted([("run time limit reached", 60, 1.0)])
    x0 = np.zeros(be.problem.layout.n_w)
    status, w, iters, prim, detail = be._iterate(qp, x0)
    assert status == "failed" and w is None and iters == 60 and len(runs) == 1
    assert be.budget_stops == 1 and be.rescues == 0 and "time limit" in detail
    assert be._y is None  # no duals kept from a failed solve
    be, fake, runs, qp = _scripted([("solved", 5, 1e-9)], np.ones(be.problem.n_rows),
                                   x_value=math.nan)
    status, w, iters, prim, _ = be._iterate(qp, x0)
    assert status == "failed" and w is None and be._y is None
    acc = 10.0 * be.problem.settings.osqp_eps  # a kept iterate, were it finite
    be, fake, runs, qp = _scripted([("maximum iterations reached", 100, acc)], x_value=math.nan)
    status, w, iters, prim, _ = be._iterate(qp, x0)
    assert status == "failed" and w is None and be._y is None


def test_an_untimed_solve_has_no_wall_time_limit_and_a_timed_one_gets_it_back() -> None:
    """``timed = False`` (the solves before the first step and of new candidates): OSQP runs
    with no time limit, a retry gets what is left of none; the next timed solve runs with
    ``time_limit`` again."""
    from npd_mpc.mpc.osqp_ import NO_TIME_LIMIT

    pr, _, _ = _problem()
    x0 = np.zeros(pr.layout.n_w)
    be, fake, runs, qp = _scripted([("primal infeasible", 30, math.inf), ("solved", 12, 1e-9),
                                    ("solved", 5, 1e-9)], np.ones(pr.n_rows))
    assert be.timed and be.time_limit < 1.0
    be.timed = False
    assert be._iterate(qp, x0)[0] == "solved"
    assert runs[0]["time_limit"] == NO_TIME_LIMIT
    assert 0.99 * NO_TIME_LIMIT < runs[1]["time_limit"] <= NO_TIME_LIMIT  # the retry
    assert fake.settings.time_limit == NO_TIME_LIMIT
    be.timed = True
    assert be._iterate(qp, x0)[0] == "solved" and runs[2]["time_limit"] == be.time_limit


def test_the_first_plan_is_solved_by_iterations_not_by_the_wall_clock(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A run's first plan (and a new candidate's first solve) is bounded by the iteration cap
    alone: with a wall-time budget far too short for any QP (qp_budget 1e-4 of 0.1 s: 10 us)
    it still converges, with the same ADMM iterations in two controllers (a wall-time stop
    there made batch runs differ from run to run); the control steps have the budget."""
    sc = load_scenario("bench-standard")
    team = sc.build_team()
    world = sc.build_world(team)
    seen: list[tuple[bool, float, str, int]] = []
    for guided in (False, True):
        st = sc.strategy.model_copy(update={"guided": guided, "qp_budget": 1e-4})
        first: list[list[tuple[str, int]]] = []
        for _ in range(2):
            ctrl = MpcController(team, st, world, sc.command_velocity(), solver="osqp")
            log: list[tuple[str, int]] = []
            orig = OsqpBackend._iterate

            def spy(be, qp, x0, ctrl=ctrl, log=log, orig=orig):  # type: ignore[no-untyped-def]
                out = orig(be, qp, x0)
                seen.append((ctrl._warming, float(be._solver.settings.time_limit), out[0],
                             out[2]))
                if ctrl._warming:
                    log.append((out[0], out[2]))
                return out

            monkeypatch.setattr(OsqpBackend, "_iterate", spy)
            ctrl(0.0, sc.q0_array())
            ctrl(0.1, sc.q0_array())
            monkeypatch.undo()
            first.append(log)
        assert first[0] and first[0] == first[1]
        assert all(status == "solved" for status, _ in first[0])
    warm = [s for s in seen if s[0]]
    steps = [s for s in seen if not s[0]]
    assert warm and all(limit >= 1e9 for _, limit, _, _ in warm)
    assert steps and all(limit < 1e-4 for _, limit, _, _ in steps)
