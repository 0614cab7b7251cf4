"""Tests of the MPC problem definition (issue #5), inspected without running a solver.

Tolerances: linearisations are checked against the exact function at a perturbation of size
eps = 1e-4; a first-order model leaves a remainder O(eps^2) = 1e-8 times the curvature, so the
error bound is 1e-6 (platform positions, rates) unless stated. Central finite differences of
the clearances (step 1e-6) match gradients to 1e-5 (the geometry layer's own tolerance).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pydantic
import pytest

from npd_mpc import ReducedModel, Team
from npd_mpc.geometry import (
    BoxObstacle,
    CylinderObstacle,
    RobotGeometry,
    TeamGeometry,
    World,
)
from npd_mpc.mpc import MpcSettings
from npd_mpc.mpc.clearance import ClearanceModel
from npd_mpc.mpc.problem import ClearanceRows, MpcProblem, wrap_to

Q0 = np.array(
    [[-1.5622, 0.2469, 0.0, 0.6, -1.0], [-1.9952, -0.5031, 0.0, 0.6, -1.0],
     [-1.1292, -0.5031, 0.0, 0.6, -1.0]]
).ravel()


def _team4() -> tuple[Team, np.ndarray]:
    """Four robots with different link lengths, travelling diagonally (general case)."""
    team = Team([(1.0, 0.8), (0.9, 0.7), (1.1, 0.8), (1.0, 0.6)])
    rng = np.random.default_rng(3)
    q = []
    for i in range(4):
        th = np.pi / 2 * i + 0.3
        ee = 0.5 * np.array([np.cos(th), np.sin(th)])
        phi, al, be = 0.5 + 0.1 * rng.standard_normal(), 0.5, -0.9
        l1, l2 = team.l1[i], team.l2[i]
        bx = l1 * np.cos(al) + l2 * np.cos(al + be)
        by = l1 * np.sin(al) + l2 * np.sin(al + be)
        c, s = np.cos(phi), np.sin(phi)
        p = ee - np.array([c * bx - s * by, s * bx + c * by])
        q.append([p[0], p[1], phi, al, be])
    return team, np.asarray(q).ravel()


@pytest.fixture(scope="module")
def bench():
    team = Team([(1.0, 0.8)] * 3)
    model, z0 = ReducedModel.from_q(team, Q0)
    s = MpcSettings(horizon=8, step=0.1, w_rate=0.01, mu=0.5)
    return team, model, z0, s, MpcProblem(model, s)


def _guess(pr: MpcProblem, z0: np.ndarray, seed: int = 0):
    rng = np.random.default_rng(seed)
    u = np.zeros((pr.horizon, pr.model.n_u))
    u[:, 0] = 1.0
    u[:, 2:] = 0.2 * rng.standard_normal((pr.horizon, pr.model.n_u - 2))
    return pr.rollout(z0, u), u


def test_settings_defaults_and_validation() -> None:
    s = MpcSettings()
    assert s.solver == "osqp" and s.horizon >= 2
    assert MpcSettings(kind="mpc-ipopt").solver == "ipopt"
    assert MpcSettings(kind="mpc-osqp", solver="ipopt").solver == "osqp"
    with pytest.raises(pydantic.ValidationError):
        MpcSettings(horizon_length=3)  # extra fields are rejected
    with pytest.raises(pydantic.ValidationError):
        MpcSettings(alpha_limits=(1.0, -1.0))
    for name, f in MpcSettings.model_fields.items():
        assert f.description, f"{name} has no description"


def test_wrap_to() -> None:
    assert wrap_to(2 * np.pi + 0.1, 0.0) == pytest.approx(0.1)
    assert wrap_to(0.0, 4 * np.pi) == pytest.approx(4 * np.pi)


def test_sparsity_is_fixed_and_rows_padded(bench) -> None:
    _, model, z0, s, pr = bench
    zbar, ubar = _guess(pr, z0)
    ref = pr.reference(z0, [1.0, 0.0])
    empty = ClearanceRows.empty(pr.horizon, pr.layout.k_pairs, model.n_z, np.zeros(pr.layout.k_pairs))
    qp1 = pr.qp(z0, zbar, ubar, ref, empty)
    full = ClearanceRows.empty(pr.horizon, pr.layout.k_pairs, model.n_z, np.zeros(pr.layout.k_pairs))
    full.active[:] = True
    full.distance[:] = 0.3
    full.grad[:] = np.random.default_rng(1).standard_normal(full.grad.shape)
    zbar2, ubar2 = _guess(pr, z0, seed=5)
    qp2 = pr.qp(z0, zbar2, ubar2, ref, full)
    assert qp1.A.shape == qp2.A.shape == (pr.n_rows, pr.layout.n_w)
    assert np.array_equal(qp1.A.indices, qp2.A.indices)
    assert np.array_equal(qp1.A.indptr, qp2.A.indptr)
    rc = qp1.row_blocks["clearance"]
    # inactive clearance rows: zero coefficients, no lower bound
    assert np.all(qp1.A[rc].toarray() [:, : pr.layout.s0] == 0.0)
    assert np.all(qp1.l[rc] <= -1e19)
    assert np.all(np.isfinite(qp2.l[rc]))
    assert np.count_nonzero(qp2.A[rc].toarray()[:, : pr.layout.s0]) > 0


def test_dynamics_rows_match_rk4_to_first_order(bench) -> None:
    _, model, z0, s, pr = bench
    zbar, ubar = _guess(pr, z0)
    ref = pr.reference(z0, [1.0, 0.0])
    qp = pr.qp(z0, zbar, ubar, ref, ClearanceRows.empty(pr.horizon, pr.layout.k_pairs, model.n_z))
    dyn = qp.row_blocks["dynamics"]
    lay = pr.layout
    w0 = lay.join(zbar, ubar)
    r0 = qp.A[dyn] @ w0
    assert np.max(np.abs(r0 - qp.l[dyn])) < 1e-12  # the rollout satisfies its own linearisation
    eps = 1e-4
    dz = eps * np.random.default_rng(2).standard_normal(zbar.shape)
    du = eps * np.random.default_rng(3).standard_normal(ubar.shape)
    zz, uu = zbar + dz, ubar + du
    w = lay.join(zz, uu)
    # A w = c  <=>  z_{k+1} = A_k z_k + B_k u_k + c_k; compare with the exact RK4 step
    lin_next = zz[1:] - (qp.A[dyn] @ w - qp.l[dyn]).reshape(pr.horizon, -1)
    exact = np.array([model.step(zz[k], uu[k], pr.step) for k in range(pr.horizon)])
    assert np.max(np.abs(lin_next - exact)) < 1e-6


def test_rates_are_the_platform_inputs_of_the_full_model(bench) -> None:
    import casadi as ca

    team, model, z0, s, pr = bench
    z = ca.SX.sym("z", model.n_z)
    u = ca.SX.sym("u", model.n_u)
    rates = ca.Function("r", [z, u], [pr.rates_expr(z, u)])
    rng = np.random.default_rng(4)
    for _ in range(5):
        uu = rng.standard_normal(model.n_u)
        zz = z0 + 0.2 * rng.standard_normal(model.n_z)
        q = model.q_from_z(zz)
        qdot = np.asarray(team.num.qdot_locked(q, uu))
        expected = team.robot_inputs(q, qdot).ravel()  # (v, w, alpha_dot, beta_dot) per robot
        got = np.asarray(rates(zz, uu)).ravel()
        assert np.max(np.abs(got - expected)) < 1e-10


def test_rate_and_arm_rows_linearise(bench) -> None:
    import casadi as ca

    _, model, z0, s, pr = bench
    zbar, ubar = _guess(pr, z0)
    qp = pr.qp(z0, zbar, ubar, pr.reference(z0, [1, 0]),
               ClearanceRows.empty(pr.horizon, pr.layout.k_pairs, model.n_z))
    z = ca.SX.sym("z", model.n_z)
    u = ca.SX.sym("u", model.n_u)
    rates = ca.Function("r", [z, u], [pr.rates_expr(z, u)])
    armx = ca.Function("x", [z], [pr.arm_x_expr(z)])
    eps = 1e-4
    rng = np.random.default_rng(7)
    zz = zbar + eps * rng.standard_normal(zbar.shape)
    uu = ubar + eps * rng.standard_normal(ubar.shape)
    w = pr.layout.join(zz, uu)
    rg, rx = qp.row_blocks["rates"], qp.row_blocks["arm_x"]
    lim = pr.rate_limits()
    # rows: lo = -lim - base, so A w - lo - lim... the linear model of g is A w + (lo + lim)
    g_lin = (qp.A[rg] @ w - qp.l[rg] - np.tile(lim, pr.horizon)).reshape(pr.horizon, -1)
    g_ex = np.array([np.asarray(rates(zz[k], uu[k])).ravel() for k in range(pr.horizon)])
    assert np.max(np.abs(g_lin - g_ex)) < 1e-6
    x_lin = (qp.A[rx] @ w - qp.l[rx] + s.mu).reshape(pr.horizon, -1)
    x_ex = np.array([np.asarray(armx(zz[k + 1])).ravel() for k in range(pr.horizon)])
    assert np.max(np.abs(x_lin - x_ex)) < 1e-6


def test_bounds_initial_state_and_trust_region(bench) -> None:
    _, model, z0, s, pr = bench
    zbar, ubar = _guess(pr, z0)
    qp = pr.qp(z0, zbar, ubar, pr.reference(z0, [1, 0]),
               ClearanceRows.empty(pr.horizon, pr.layout.k_pairs, model.n_z))
    box = qp.row_blocks["box"]
    lo, hi = qp.l[box], qp.u[box]
    lay = pr.layout
    assert np.array_equal(lo[lay.z(0)], z0) and np.array_equal(hi[lay.z(0)], z0)
    zlo = lo[: lay.u0].reshape(pr.horizon + 1, -1)[1:]
    zhi = hi[: lay.u0].reshape(pr.horizon + 1, -1)[1:]
    assert np.all(zhi - zlo <= 2 * s.trust_region + 1e-12)
    assert np.all(zlo[:, 3::3] >= s.alpha_limits[0]) and np.all(zhi[:, 4::3] <= s.beta_limits[1])
    assert np.all(lo[lay.s0 :] == 0.0)  # slacks >= 0


def test_cost_matches_the_stage_sum(bench) -> None:
    _, model, z0, s, pr = bench
    zbar, ubar = _guess(pr, z0)
    v = np.array([0.8, -0.3])
    u_prev = np.linspace(-0.1, 0.1, model.n_u)
    ref = pr.reference(z0, v, u_prev)
    rng = np.random.default_rng(9)
    ss = np.abs(rng.standard_normal((pr.horizon, pr.layout.k_pairs)))
    w = pr.layout.join(zbar, ubar, ss)
    heading = np.arctan2(v[1], v[0])
    expected = 0.0
    prev = u_prev
    for k in range(pr.horizon):
        uk = ubar[k]
        expected += s.w_track * np.sum((uk[:2] - v) ** 2) + s.w_internal * np.sum(uk[2:] ** 2)
        expected += s.w_rate * np.sum((uk - prev) ** 2)
        prev = uk
        wz = s.w_heading * (s.w_terminal if k == pr.horizon - 1 else 1.0)
        expected += wz * np.sum((zbar[k + 1, 2::3] - heading) ** 2)
    expected += s.w_slack * ss.sum()
    assert pr.cost(w, ref) == pytest.approx(expected, rel=1e-10)
    eig = np.linalg.eigvalsh(pr.hessian().toarray())
    assert eig.min() > -1e-9  # convex


def test_goal_reference_slows_down_on_arrival(bench) -> None:
    _, model, z0, s, pr = bench
    goal = z0[:2] + np.array([0.25, 0.0])
    ref = pr.reference(z0, [1.0, 0.0], goal=goal)
    assert ref.goal is not None
    travelled = ref.v_ref.sum(axis=0) * pr.step
    assert travelled == pytest.approx([0.25, 0.0], abs=1e-12)
    assert np.all(np.hypot(*ref.v_ref.T) <= 1.0 + 1e-12)
    # the goal's cost term, and only it, is what the goal adds to the cost:
    # w_goal sum_k omega_k |p_c,k - goal_k|^2 over the stage points k = 1..H
    pr = MpcProblem(model, s.model_copy(update={"w_goal": 2.5}))  # (off by default)
    zbar, ubar = _guess(pr, z0)
    w = pr.layout.join(zbar, ubar)
    no_goal = dataclasses.replace(ref, goal=None)
    term = 2.5 * float(np.sum(pr.omega * np.sum((zbar[1:, :2] - ref.goal[1:]) ** 2, axis=1)))
    assert term > 1e-3
    assert pr.cost(w, ref) - pr.cost(w, no_goal) == pytest.approx(term, rel=1e-10)


def _world(team: Team) -> World:
    obstacles = [
        CylinderObstacle(center=(0.3, 0.9), radius=0.3, height=2.0),  # tall: links, object
        BoxObstacle(center=(-1.0, -1.2), size=(0.6, 0.4), yaw=0.3, height=0.2),  # low
    ]
    return World(team, TeamGeometry.uniform(team.n_robots, RobotGeometry()), obstacles)


@pytest.mark.parametrize("case", ["bench", "team4"])
def test_clearance_rows_match_finite_differences(case: str) -> None:
    if case == "bench":
        team, q0 = Team([(1.0, 0.8)] * 3), Q0
    else:
        team, q0 = _team4()
    model, z0 = ReducedModel.from_q(team, q0)
    world = _world(team)
    cm = ClearanceModel(world, model, k_pairs=12, cutoff=3.0, midpoints=True)
    rng = np.random.default_rng(11)
    zz = z0 + 0.05 * rng.standard_normal((4, model.n_z))
    zz[0] = z0
    rows = cm.rows(zz, 0.0 + 0.1 * np.arange(1, len(zz)))
    assert rows.active.any()
    h = 1e-6
    checked = 0
    kp = cm.k_pairs
    for k in range(zz.shape[0] - 1):
        act = list(np.flatnonzero(rows.active[k]))
        for j in act:
            label = rows.labels[k][act.index(j)]
            if rows.theta[j] > 0:
                continue  # midpoint rows: checked below
            zp = zz[k + 1]
            d0 = _distance(world, model, zp, label)
            assert d0 == pytest.approx(rows.distance[k, j], abs=1e-12)
            assert rows.offset[k, j] + rows.grad[k, j] @ zp == pytest.approx(d0, abs=1e-12)
            fd = np.array([
                (_distance(world, model, zp + h * e, label)
                 - _distance(world, model, zp - h * e, label)) / (2 * h)
                for e in np.eye(model.n_z)
            ])
            assert np.max(np.abs(fd - rows.grad[k, j])) < 1e-5, label
            checked += 1
    assert checked >= 6
    # each midpoint row is the affine row of an adjacent stage point, imposed half-way
    mids = 0
    for k in range(zz.shape[0] - 1):
        stage_rows = [(rows.offset[kk, j], rows.grad[kk, j]) for kk in (k - 1, k) if kk >= 0
                      for j in range(kp) if rows.active[kk, j]]
        for j in range(kp, 2 * kp):
            if rows.active[k, j]:
                assert any(c == rows.offset[k, j] and np.array_equal(g, rows.grad[k, j])
                           for c, g in stage_rows)
                zm = 0.5 * (zz[k] + zz[k + 1])
                assert rows.distance[k, j] == pytest.approx(
                    rows.offset[k, j] + rows.grad[k, j] @ zm, abs=1e-12)
                mids += 1
    assert mids >= 6


def test_midpoint_half_spaces_keep_a_passing_disc_clear() -> None:
    """A platform passing a cylinder: the true clearance half-way between two stage points is
    never below the midpoint row's value by more than the motion's second-order term."""
    team = Team([(1.0, 0.8)] * 3)
    model, z0 = ReducedModel.from_q(team, Q0)
    world = World(team, TeamGeometry.uniform(3), [CylinderObstacle((1.0, 0.9), 0.25, 0.2)])
    cm = ClearanceModel(world, model, k_pairs=4, cutoff=2.0, midpoints=True)
    u = np.zeros((12, model.n_u))
    u[:, 0] = 1.0
    pr = MpcProblem(model, MpcSettings(horizon=12), horizon=12)
    zz = pr.rollout(z0, u)
    rows = cm.rows(zz, 0.0 + pr.step * np.arange(1, len(zz)))
    mids = rows.active[:, 4:]
    assert mids.any()
    for k in range(12):
        zm = 0.5 * (zz[k] + zz[k + 1])
        true = world.clearances_z(zm, model).distance
        for j in np.flatnonzero(rows.active[k, 4:]):
            lab = rows.labels[k][list(np.flatnonzero(rows.active[k])).index(4 + j)]
            d = _distance(world, model, zm, lab.removesuffix("@mid"))
            assert d >= rows.distance[k, 4 + j] - 1e-4, lab
        assert true.size


def _distance(world: World, model: ReducedModel, z: np.ndarray, label: str) -> float:
    from npd_mpc.mpc.clearance import pair_label

    res = world.clearances_z(z, model)
    for d, kind, r, o, rp in zip(res.distance, res.kind, res.robot, res.other, res.is_robot_pair):
        if pair_label(str(kind), int(r), int(o), bool(rp)) == label:
            return float(d)
    raise AssertionError(f"pair {label} not found")


def test_far_stages_skip_the_world_and_low_pairs_under_the_arm_are_dropped() -> None:
    team = Team([(1.0, 0.8)] * 3)
    model, z0 = ReducedModel.from_q(team, Q0)
    far = World(team, TeamGeometry.uniform(3), [CylinderObstacle((50.0, 0.0), 0.3, 2.0)])
    cm = ClearanceModel(far, model, k_pairs=4, cutoff=0.75, midpoints=True)
    zz = np.tile(z0, (5, 1))
    rows = cm.rows(zz, 0.0 + 0.1 * np.arange(1, len(zz)))
    assert cm.evaluations == 0
    # only platform-platform pairs (analytic discs) remain; they equal the world's own
    labels = {lab for stage in rows.labels for lab in stage}
    assert labels and all(lab.startswith("platform") and "platform" in lab[9:] for lab in labels)
    res = far.clearances_z(z0, model)
    world_pairs = np.sort(res.distance[res.is_robot_pair])
    stage = rows.distance[0, : cm.k_pairs][rows.active[0, : cm.k_pairs]]
    assert np.allclose(np.sort(stage), world_pairs[world_pairs < 0.75], atol=1e-12)


def test_qp_linearised_clearance_is_first_order(bench) -> None:
    team, model, z0, s, pr = bench
    world = _world(team)
    cm = ClearanceModel(world, model, s.pairs_per_stage, 3.0, midpoints=s.midpoints)
    zbar, ubar = _guess(pr, z0)
    rows = cm.rows(zbar, 0.0 + pr.step * np.arange(1, len(zbar)))
    qp = pr.qp(z0, zbar, ubar, pr.reference(z0, [1, 0]), rows)
    rc = qp.row_blocks["clearance"]
    w = pr.layout.join(zbar, ubar)
    # at the linearisation point the row value + slack equals margin - (lower bound - d) ...
    lhs = qp.A[rc] @ w
    active = rows.active.ravel()
    assert np.allclose((lhs - qp.l[rc])[active], (rows.distance.ravel() - s.margin)[active],
                       atol=1e-10)


@pytest.mark.parametrize("case", ["bench", "four"])
def test_the_compiled_assembly_equals_the_numpy_one(case: str) -> None:
    """MpcProblem.qp assembles the constraint values and bounds in one CasADi function;
    MpcProblem.qp_bounds does the same operations in numpy. Same operations in the same order:
    the values must be equal, not close (three robots, and four with unequal links travelling
    diagonally; clearance rows with midpoints, some inactive; a linearisation point outside
    the joint limits and a start inside the X band)."""
    if case == "bench":
        team, q0 = Team([(1.0, 0.8)] * 3), Q0
    else:
        team, q0 = _team4()
    model, z0 = ReducedModel.from_q(team, q0)
    world = _world(team)
    s = MpcSettings(horizon=6, step=0.1, pairs_per_stage=5, midpoints=True,
                    beta_limits=(-1.0, 1.0))
    pr = MpcProblem(model, s)
    cm = ClearanceModel(world, model, s.pairs_per_stage, 3.0, midpoints=True)
    rng = np.random.default_rng(8)
    for seed in range(3):
        zbar, ubar = _guess(pr, z0, seed)
        zbar[2:, 4] -= 0.3 * seed  # beta below its limit at some stages
        rows = cm.rows(zbar, 0.1 * np.arange(1, pr.horizon + 1))
        rows.active &= rng.random(rows.active.shape) < 0.8
        assert rows.active.any() and not rows.active.all()
        ref = pr.reference(z0, [0.6, 0.4])
        if seed == 2:
            ref.x_sign, ref.x_lower = -np.ones(pr.n), np.full(pr.n, 0.2)
        qp = pr.qp(z0, zbar, ubar, ref, rows, backoff=1e-3)
        a, lo, hi = pr.qp_bounds(z0, zbar, ubar, ref, rows, backoff=1e-3)
        assert np.array_equal(qp.A.data, a)
        assert np.array_equal(qp.l, lo) and np.array_equal(qp.u, hi)


def test_rows_that_do_not_fit_the_pattern_are_refused(bench) -> None:
    """Only the midpoint slots (the last K of a block) may mix z_k in (theta > 0): the QP's
    pattern has no z_k entries for the others."""
    _, model, z0, s, pr = bench
    zbar, ubar = _guess(pr, z0)
    ref = pr.reference(z0, [1.0, 0.0])
    theta = pr.row_theta.copy()
    theta[0] = 0.5
    bad = ClearanceRows.empty(pr.horizon, pr.layout.k_pairs, model.n_z, theta)
    with pytest.raises(ValueError, match="midpoint rows"):
        pr.qp(z0, zbar, ubar, ref, bad)
    with pytest.raises(ValueError, match="midpoint rows"):
        pr.qp_bounds(z0, zbar, ubar, ref, bad)
    ok = ClearanceRows.empty(pr.horizon, pr.layout.k_pairs, model.n_z, pr.row_theta)
    assert pr.qp(z0, zbar, ubar, ref, ok).A.nnz == pr.A_pattern.nnz


def test_min_predicted_and_pair_names_agree_with_their_definitions(bench) -> None:
    """ClearanceRows.min_predicted is the minimum of predicted() over the active rows (inf when
    none; the same sums in another order: 1e-12 m), for rows with their own offsets and for
    rows linearised at one trajectory; pair_names() is the sorted set of labels, which are made
    lazily from the row codes and equal the eager ones."""
    team, model, z0, s, pr = bench
    cm = ClearanceModel(_world(team), model, s.pairs_per_stage, 3.0, midpoints=s.midpoints)
    rng = np.random.default_rng(4)
    for seed in range(3):
        zbar, _ = _guess(pr, z0, seed)
        rows = cm.rows(zbar, 0.1 * np.arange(1, pr.horizon + 1))
        rows.active &= rng.random(rows.active.shape) < 0.7
        zz = zbar + 0.05 * rng.standard_normal(zbar.shape)
        want = float(np.min(rows.predicted(zz)[rows.active]))
        assert rows.min_predicted(zz) == pytest.approx(want, abs=1e-12)
        plain = ClearanceRows(rows.distance, rows.grad, rows.active, rows.theta, point=zbar)
        assert plain.min_predicted(zz) == pytest.approx(
            float(np.min(plain.predicted(zz)[rows.active])), abs=1e-12)
        names = rows.pair_names()
        assert names and names == sorted({lab for stage in rows.labels for lab in stage})
        assert any(n.endswith("@mid") for n in names) == bool(s.midpoints)
    none = ClearanceRows.empty(pr.horizon, pr.layout.k_pairs, model.n_z, pr.row_theta)
    assert none.min_predicted(zbar) == np.inf and none.pair_names() == []
    assert none.labels == [[] for _ in range(pr.horizon)]
