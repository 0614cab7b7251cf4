"""The fast paths of issue #6 give the same answers as the direct computations they replace:
the compiled plant block, the "minimum" clearance mode of the simulator, the vectorised and
compiled clearance bounds, the swept-clearance cut-off, the lateral sweep and the jump search of
the offset planner. Exact kinematics and geometry are compared to 1e-9 (1e-12 where the same
floating-point operations run in a different order)."""

from __future__ import annotations

import numpy as np
import pytest

from npd_mpc import ConstantInput, Team, simulate
from npd_mpc.errors import ConfigurationError, InfeasibleError
from npd_mpc.families import generate_batch
from npd_mpc.geometry import CylinderObstacle, World
from npd_mpc.geometry.sweep import LateralSweep
from npd_mpc.scenario import scenario_from_dict
from npd_mpc.strategies import build_controller
from npd_mpc.strategies.base import TravelFrame, settled_configuration
from npd_mpc.strategies.offset import _OFFSET_STEP, OffsetController, OffsetRollout, plan_offset
from tests.test_geometry import mixed_geometry, random_obstacles, random_q


def _scenarios(count: int, seed: int = 7) -> list:
    return [scenario_from_dict(g.data, g.scenario_id)
            for g in generate_batch(("small-hole", "large-obstacle", "corridor", "clutter"),
                                    count, seed, duration=12.0)]


# ------------------------------------------------------------------------------- plant
def test_compiled_plant_block_matches_numpy_rk4() -> None:
    """One compiled control period (5 RK4 steps) equals RK4 stepped through numpy (1e-12)."""
    team = Team([(1.0, 0.8), (0.9, 0.7), (1.1, 0.9), (0.8, 0.6)])
    rng = np.random.default_rng(3)
    q0 = random_q(rng, 4, spread=1.0)
    q0[3::5] = rng.uniform(-0.8, 0.8, 4)  # X_i > 0 (away from the xi_x singularity)
    q0[4::5] = rng.uniform(0.2, 1.2, 4)
    u = rng.normal(size=team.n_u) * 0.3
    res = simulate(team, q0, ConstantInput(u), 1.0, dt=0.01, control_period=0.05)
    q, dt = q0.copy(), 0.01
    f = team.num.qdot_locked
    for k in range(100):
        k1 = f(q, u)
        k2 = f(q + 0.5 * dt * k1, u)
        k3 = f(q + 0.5 * dt * k2, u)
        k4 = f(q + dt * k3, u)
        q = q + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        np.testing.assert_allclose(res.q[k + 1], q, rtol=0, atol=1e-12)
    h0 = team.grasp_map(q0)
    np.testing.assert_allclose(res.grasp_error[-1], np.linalg.norm(team.grasp_map(q) - h0),
                               atol=1e-12)
    np.testing.assert_allclose(res.X[-1], team.arm_body(q)[:, 0], atol=1e-12)


def test_run_length_not_a_multiple_of_the_control_period() -> None:
    team = Team([(1.0, 0.8)] * 3)
    q0 = np.tile([0.0, 0.0, 0.0, 0.4, 0.6], 3)
    q0[0::5] = [0.0, 1.5, 3.0]
    res = simulate(team, q0, ConstantInput(np.r_[0.2, 0.0, np.zeros(6)]), 0.237, dt=0.01,
                   control_period=0.05)
    assert len(res.t) == 25 and res.completed  # ceil(0.237 / 0.01) = 24 steps
    np.testing.assert_allclose(res.t[-1], 0.24, atol=1e-12)
    assert res.u.shape == (25, team.n_u)


# ------------------------------------------------------------------------------- clearances
@pytest.mark.parametrize("seed", range(4))
def test_clearance_bounds_never_exceed_the_exact_values(seed: int) -> None:
    """Compiled and numpy bounds are lower bounds of the exact body-obstacle clearance, and the
    platform part is exact (mixed cylinder/box platforms, capsule/box links, moving obstacles)."""
    rng = np.random.default_rng(seed)
    n = 3 + seed % 2
    team = Team([(1.0, 0.8), (0.9, 0.7), (1.1, 0.9), (0.8, 0.9)][:n])
    obstacles = random_obstacles(rng, 12)
    if seed % 2:
        obstacles[0] = CylinderObstacle((0.5, 0.5), 0.3, 1.0, velocity=(0.3, -0.2))
    world = World(team, mixed_geometry(n), obstacles)
    qs = np.array([random_q(rng, n) for _ in range(60)])
    ts = rng.uniform(0.0, 5.0, 60)
    lb_c, plat_c = world.clearance_bounds(qs, ts)
    lb_n = world.obstacle_clearance_bounds(qs, ts)
    plat_n = world.platform_clearances(qs)
    for q, t, a, b, pc, pn in zip(qs, ts, lb_c, lb_n, plat_c, plat_n):
        obst, pair = world.min_clearance_split(q, float(t))
        assert a <= obst + 1e-12 and b <= obst + 1e-12
        assert pc == pytest.approx(pair, abs=1e-9) and pn == pytest.approx(pair, abs=1e-9)
        assert world.min_clearance_obstacles(q, float(t)) == obst
        assert min(obst, pair) == world.min_clearance(q, float(t))
    assert np.mean(lb_c >= lb_n - 1e-12) == 1.0  # the refined (segment) bound is never weaker


def test_platform_clearances_of_one_robot() -> None:
    rng = np.random.default_rng(11)
    team = Team([(1.0, 0.8)] * 4)
    world = World(team, mixed_geometry(4), [])
    qs = np.array([random_q(rng, 4, spread=1.2) for _ in range(20)])
    for q in qs:
        c = world.clearances(q)
        for i in range(4):
            mask = c.is_robot_pair & ((c.robot == i) | (c.other == i))
            assert world.platform_clearances(q, robot=i)[0] == pytest.approx(
                c.distance[mask].min(), abs=1e-9)


@pytest.mark.parametrize("kind", ["potential", "offset"])
def test_minimum_clearance_mode_gives_the_exact_minimum(kind: str) -> None:
    """Same run in both modes: identical trajectory, same minimum clearance (to 1e-12); steps the
    "minimum" mode skipped are above that minimum; contact stops at the same step."""
    checked = 0
    for sc in _scenarios(6, seed=5):
        sc = sc.with_strategy(kind)
        team = sc.build_team()
        world = sc.build_world(team)
        runs = []
        try:
            for mode in ("every_step", "minimum"):
                ctrl = build_controller(sc, team=team, world=world)
                runs.append(simulate(team, sc.q0_array(), ctrl, sc.duration, dt=sc.dt,
                                     control_period=sc.control_period, world=world,
                                     stop_on_collision=True, clearance=mode))
        except InfeasibleError:
            continue
        checked += 1
        full, lazy = runs
        assert full.status == lazy.status and len(full.t) == len(lazy.t)
        np.testing.assert_array_equal(full.q, lazy.q)
        assert not np.isnan(full.clearance).any()
        assert lazy.min_clearance == pytest.approx(full.min_clearance, abs=1e-12)
        known = ~np.isnan(lazy.clearance)
        np.testing.assert_allclose(lazy.clearance[known], full.clearance[known], atol=1e-12)
        assert np.all(full.clearance[~known] >= lazy.min_clearance)
    assert checked >= 4


def test_stop_clearance_stops_at_the_first_step_below_it() -> None:
    team = Team([(1.0, 0.8)] * 3)
    q0 = np.tile([0.0, 0.0, 0.0, 0.4, 0.6], 3)
    q0[1::5] = [0.0, 1.6, 3.2]
    world = World(team, _cyl_geometry(3), [CylinderObstacle((3.0, 0.0), 0.3, 1.0)])
    u = np.r_[0.5, 0.0, np.zeros(6)]
    full = simulate(team, q0, ConstantInput(u), 8.0, world=world)
    for stop in (0.0, 0.2):
        for mode in ("every_step", "minimum"):
            res = simulate(team, q0, ConstantInput(u), 8.0, world=world, stop_on_collision=True,
                           stop_clearance=stop, clearance=mode)
            first = int(np.argmax(full.clearance < stop))
            assert res.status == "collision" and len(res.t) == first + 1
            assert res.clearance[-1] == pytest.approx(full.clearance[first], abs=1e-12)
    with pytest.raises(ConfigurationError, match="clearance must be"):
        simulate(team, q0, ConstantInput(u), 1.0, world=world, clearance="sometimes")  # type: ignore[arg-type]


def _cyl_geometry(n: int):
    from npd_mpc.geometry import ObjectGeometry, RobotGeometry, TeamGeometry

    return TeamGeometry(tuple(RobotGeometry() for _ in range(n)), ObjectGeometry())


# ------------------------------------------------------------------------------- sweeps
def test_swept_cutoff_keeps_every_value_below_it() -> None:
    for sc in _scenarios(8, seed=9):
        world = sc.build_world()
        q = sc.q0_array()
        v = sc.command_velocity()
        exact = world.swept_clearances(q, np.array([[0.0, 0.0], v * sc.duration]),
                                       np.array([0.0, sc.duration]))
        for cutoff in (0.05, 0.5):
            cut = world.swept_clearances(q, np.array([[0.0, 0.0], v * sc.duration]),
                                         np.array([0.0, sc.duration]), cutoff=cutoff)
            below = exact < cutoff
            np.testing.assert_array_equal(cut[below], exact[below])
            assert np.all(cut[~below] >= cutoff) and np.all(cut <= exact + 1e-12)


def test_lateral_sweep_distances_windows_and_convexity() -> None:
    """At shift s the sweep equals the world's swept clearance of the shifted formation; outside
    its window a pair keeps the margin; along s the distance is convex (sampled)."""
    for sc in _scenarios(6, seed=13):
        team = sc.build_team()
        world = sc.build_world(team)
        frame = TravelFrame.of(sc.command_velocity())
        q = settled_configuration(team, sc.q0_array(), frame.theta)
        v = frame.speed * frame.d
        sweep = LateralSweep(world, q, v, sc.duration, frame.n)
        n_o = len(world.obstacles)
        for s in (-1.3, 0.0, 0.77):
            qs = q.copy()
            qs[0::5] += s * frame.n[0]
            qs[1::5] += s * frame.n[1]
            ref = world.swept_clearances(qs, np.array([[0.0, 0.0], v * sc.duration]),
                                         np.array([0.0, sc.duration]))
            got = np.array([sweep.distance(p, s) for p in range(len(sweep.pairs))])
            want = np.array([ref[p.body, p.obstacle] for p in sweep.pairs])
            np.testing.assert_allclose(got, want, atol=1e-9)
        assert len(sweep.pairs) == len(world.bodies) * n_o
        grid = np.linspace(-4.0, 4.0, 81)
        for p in range(len(sweep.pairs)):
            d = np.array([sweep.distance(p, s) for s in grid])
            assert np.all(d[1:-1] <= 0.5 * (d[:-2] + d[2:]) + 1e-9)  # convex
            win = sweep.window(p, 0.05)
            outside = np.ones_like(grid, bool) if win is None else (grid <= win[0]) | (grid >= win[1])
            assert np.all(d[outside] >= 0.05)


def _plan_offset_by_grid(team, q0, world, velocity, duration, margin=0.05, max_offset=10.0):
    """The reference: test every 1 cm of offset (both sides) with the world's swept clearance,
    rolling out the candidates as plan_offset does."""
    frame = TravelFrame.of(velocity)
    v = frame.speed * frame.d
    q = settled_configuration(team, q0, frame.theta)
    motion = np.array([[0.0, 0.0], v * duration]), np.array([0.0, duration])

    def swept_ok(off: float) -> bool:
        qs = q.copy()
        qs[0::5] += off * frame.n[0]
        qs[1::5] += off * frame.n[1]
        return bool(world.swept_clearances(qs, *motion).min() >= margin)

    # platform pairs start >= margin apart here, so "every clearance >= margin" is the rule
    assert world.platform_clearances(np.asarray(q0)[None, :])[0] >= margin

    def rollout_ok(off: float) -> bool:  # the simulator's run (dt 0.01 s, control 0.05 s)
        ctrl = OffsetController(team, None, v, duration, offset=off)
        res = simulate(team, q0, ctrl, duration, dt=0.01, control_period=0.05, world=world,
                       stop_on_collision=True, stop_clearance=margin, clearance="minimum")
        return bool(res.completed and res.min_clearance >= margin)

    rollouts = 0
    if swept_ok(0.0):
        if rollout_ok(0.0):
            return 0.0
        rollouts = 1
    steps = np.arange(_OFFSET_STEP, max_offset + 1e-12, _OFFSET_STEP)
    for j, s in enumerate(steps, start=1):
        for sign in (1.0, -1.0):
            if not swept_ok(sign * s) or (rollouts and j % 5):
                continue
            if rollout_ok(sign * s):
                return float(sign * s)
            rollouts += 1
    return None


def test_offset_jump_search_matches_the_grid() -> None:
    """The jump search returns exactly the offset a test of every grid point returns."""
    checked = 0
    for sc in _scenarios(8, seed=21):
        team = sc.build_team()
        world = sc.build_world(team)
        args = (team, sc.q0_array(), world, sc.command_velocity(), sc.duration)
        try:
            got = plan_offset(*args, max_offset=4.0)
        except InfeasibleError:
            got = None
        assert got == _plan_offset_by_grid(*args, max_offset=4.0)
        checked += got is not None and got != 0.0
    assert checked >= 3


def test_compiled_offset_rollout_matches_the_simulator() -> None:
    """OffsetRollout.clears equals simulate(OffsetController) + margin check, offset by offset,
    for passing and failing offsets (platform pairs, obstacles, moving obstacles): the rollout is
    the simulator's run (dt 0.01 s, control period 0.05 s)."""
    verdicts = []
    for sc in _scenarios(8, seed=4):
        team = sc.build_team()
        world = sc.build_world(team)
        frame = TravelFrame.of(sc.command_velocity())
        v = frame.speed * frame.d
        q0 = sc.q0_array()
        rollout = OffsetRollout(team, world, v, sc.duration)
        for off in (-2.5, -0.8, 0.0, 0.6, 1.9, 4.0):
            ctrl = OffsetController(team, None, v, sc.duration, offset=off)
            res = simulate(team, q0, ctrl, sc.duration, dt=0.01, control_period=0.05,
                           world=world, stop_on_collision=True, stop_clearance=0.05,
                           clearance="minimum")
            assert world.platform_clearances(q0[None, :])[0] >= 0.05  # the pair rule is margin
            want = bool(res.completed and res.min_clearance >= 0.05)
            assert rollout.clears(q0, off, 0.05) == want, (sc.name, off)
            verdicts.append(want)
    assert any(verdicts) and not all(verdicts)


def test_clearances_without_platform_pairs_is_the_obstacle_part() -> None:
    rng = np.random.default_rng(17)
    team = Team([(1.0, 0.8)] * 3)
    world = World(team, mixed_geometry(3), random_obstacles(rng, 10))
    for _ in range(20):
        q = random_q(rng, 3)
        full = world.clearances(q, 0.0, cutoff=1.0, gradients=True)
        part = world.clearances(q, 0.0, cutoff=1.0, gradients=True, platform_pairs=False)
        keep = ~full.is_robot_pair
        assert not part.is_robot_pair.any()
        np.testing.assert_array_equal(part.distance, full.distance[keep])
        np.testing.assert_array_equal(part.grad_q, full.grad_q[keep])


def test_large_world_bound_fallback_is_a_weaker_valid_bound() -> None:
    """Above COMPILED_BOUND_PAIRS the per-pose coarse bound is used: never above the compiled
    (refined) bound, never above the exact clearance."""
    rng = np.random.default_rng(23)
    team = Team([(1.0, 0.8)] * 3)
    obstacles = random_obstacles(rng, 12)
    compiled = World(team, mixed_geometry(3), obstacles)
    fallback = World(team, mixed_geometry(3), obstacles)
    fallback.COMPILED_BOUND_PAIRS = 0
    qs = np.array([random_q(rng, 3) for _ in range(40)])
    a = compiled.obstacle_clearance_bounds(qs, 0.0)
    b = fallback.obstacle_clearance_bounds(qs, 0.0)
    exact = np.array([compiled.min_clearance_obstacles(q) for q in qs])
    assert np.all(b <= a + 1e-12) and np.all(a <= exact + 1e-12)
    assert np.any(b < a - 1e-6)  # the refinement is tighter somewhere
