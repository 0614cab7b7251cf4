"""The guided MPC's problem pieces, checked without a solver: the non-uniform stage grid, the
route (contouring) and posture cost terms, the sign of the X_i >= mu rows, the references built
from a route, and the candidate choice with hysteresis.

Tolerances: costs written out term by term agree to 1e-10 relative (round-off of sums of
~100 terms); the non-uniform rollout is compared with RK4 steps of the same lengths to 1e-12
(the same arithmetic in another order).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from npd_mpc import ReducedModel, Team
from npd_mpc.mpc import MpcSettings
from npd_mpc.mpc.candidates import Candidate, Chooser, planned_progress, problem_shift
from npd_mpc.mpc.problem import ClearanceRows, MpcProblem
from npd_mpc.mpc.references import PostureTargets, route_reference

Q0 = np.array(
    [[-1.5622, 0.2469, 0.0, 0.6, -1.0], [-1.9952, -0.5031, 0.0, 0.6, -1.0],
     [-1.1292, -0.5031, 0.0, 0.6, -1.0]]
).ravel()


@dataclass
class Polyline:
    """A reference route written independently of the guidance layer (arc-length maps)."""

    points: np.ndarray

    @property
    def length(self) -> float:
        return float(np.sum(np.hypot(*np.diff(self.points, axis=0).T)))

    def _locate(self, s):
        seg = np.diff(self.points, axis=0)
        lens = np.hypot(*seg.T)
        cum = np.concatenate([[0.0], np.cumsum(lens)])
        s = np.atleast_1d(np.asarray(s, dtype=float))
        i = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(lens) - 1)
        return s, i, cum, seg / lens[:, None]

    def point(self, s):
        s, i, cum, d = self._locate(s)
        return self.points[i] + (s - cum[i])[:, None] * d[i]

    def tangent(self, s):
        _, i, _, d = self._locate(s)
        return d[i]

    def project(self, p):
        best, arg, cum = math.inf, 0.0, 0.0
        for a, b in zip(self.points[:-1], self.points[1:]):
            d = b - a
            seg_len = float(np.hypot(*d))
            s = float(np.clip((np.asarray(p) - a) @ d / seg_len, 0.0, seg_len))
            dist = float(np.hypot(*(np.asarray(p) - a - s * d / seg_len)))
            if dist < best:
                best, arg = dist, cum + s
            cum += seg_len
        return arg


@pytest.fixture(scope="module")
def team_model():
    team = Team([(1.0, 0.8)] * 3)
    model, z0 = ReducedModel.from_q(team, Q0)
    return team, model, z0


def test_non_uniform_grid_rollout_and_linearisation(team_model) -> None:
    _, model, z0 = team_model
    s = MpcSettings(horizon=8, step=0.1, fine_stages=3, coarse_step=0.4)
    pr = MpcProblem(model, s)
    assert pr.steps.tolist() == [0.1, 0.1, 0.1, 0.4, 0.4, 0.4, 0.4, 0.4]
    assert pr.stage_times[-1] == pytest.approx(2.3, abs=1e-12) == s.preview
    rng = np.random.default_rng(1)
    u = np.zeros((8, model.n_u))
    u[:, 0] = 1.0
    u[:, 2:] = 0.2 * rng.standard_normal((8, model.n_u - 2))
    zz = pr.rollout(z0, u)
    ref = [z0]
    for k in range(8):  # RK4 steps of the stage lengths, one by one
        ref.append(model.step(ref[-1], u[k], pr.steps[k]))
    assert np.max(np.abs(zz - np.array(ref))) < 1e-12
    # the QP's dynamics rows are exact at the linearisation point
    qp = pr.qp(z0, zz, u, pr.reference(z0, [1.0, 0.0]),
               ClearanceRows.empty(8, pr.layout.k_pairs, model.n_z))
    w = pr.layout.join(zz, u)
    dyn = qp.row_blocks["dynamics"]
    assert np.max(np.abs(qp.A[dyn] @ w - qp.l[dyn])) < 1e-10


def test_route_and_posture_cost_is_the_written_out_sum(team_model) -> None:
    """The quadratic cost with contouring and posture terms equals the stage sum written out
    (integral weights on the non-uniform grid, the terminal multiplier on the last stage)."""
    team, model, z0 = team_model
    s = MpcSettings(horizon=6, step=0.1, fine_stages=2, coarse_step=0.3, w_rate=0.05,
                    w_terminal=3.0, w_contour=7.0, w_lag=2.0)
    pr = MpcProblem(model, s)
    route = Polyline(np.array([z0[:2], z0[:2] + [3.0, 0.0], z0[:2] + [3.0, 4.0]]))
    posture = PostureTargets(np.tile([0.4, -1.0], (3, 1)), np.array([5.0, 0.0, 1.0]), start=0.0)
    ref = route_reference(pr, z0, 0.0, route, 1.5, np.linspace(-0.1, 0.1, model.n_u),
                          w_contour=s.w_contour, w_lag=s.w_lag, x_sign=np.ones(3),
                          x_lower=np.full(3, s.mu), posture=posture)
    rng = np.random.default_rng(2)
    zz = z0 + 0.1 * rng.standard_normal((7, model.n_z))
    uu = rng.standard_normal((6, model.n_u))
    ss = np.abs(rng.standard_normal((6, pr.layout.k_pairs)))
    w = pr.layout.join(zz, uu, ss)
    omega = pr.steps / 0.1
    expected, prev = 0.0, ref.u_prev
    for k in range(6):
        expected += omega[k] * (s.w_track * np.sum((uu[k, :2] - ref.v_ref[k]) ** 2)
                                + s.w_internal * np.sum(uu[k, 2:] ** 2))
        expected += s.w_rate * np.sum((uu[k] - prev) ** 2)
        prev = uu[k]
        term = s.w_terminal if k == 5 else 1.0
        e = zz[k + 1, :2] - ref.track[k + 1]
        tng = ref.track_weight[k + 1]
        expected += omega[k] * term * (s.w_heading * np.sum((zz[k + 1, 2::3] - ref.phi_ref[k]) ** 2)
                                       + e @ tng @ e)
        for i in range(3):
            da = zz[k + 1, 3 + 3 * i] - posture.targets[i, 0]
            db = zz[k + 1, 4 + 3 * i] - posture.targets[i, 1]
            expected += omega[k] * posture.weights[i] * (da**2 + db**2)
    expected += s.w_slack * ss.sum()
    assert pr.cost(w, ref) == pytest.approx(expected, rel=1e-10)
    # the contouring weight: w_contour across the route, w_lag along it (route along +x first)
    assert ref.track_weight[1] == pytest.approx(np.diag([s.w_lag, s.w_contour]), abs=1e-12)
    assert np.linalg.eigvalsh(pr.hessian(ref).toarray()).min() > -1e-9  # convex
    # the QP's Hessian has the pattern fixed at build time
    qp = pr.qp(z0, zz, uu, ref, ClearanceRows.empty(6, pr.layout.k_pairs, model.n_z))
    assert np.array_equal(qp.P.indices, pr.P_pattern.indices)
    assert np.array_equal(qp.P.indptr, pr.P_pattern.indptr)


def test_route_reference_follows_the_route(team_model) -> None:
    _, model, z0 = team_model
    pr = MpcProblem(model, MpcSettings(horizon=10, step=0.1))
    p0 = z0[:2]
    route = Polyline(np.array([p0 - [1.0, 0.0], p0 + [0.5, 0.0], p0 + [0.5, 3.0]]))
    ref = route_reference(pr, z0, 0.0, route, 2.0, np.zeros(model.n_u), w_contour=1.0,
                          w_lag=1.0, x_sign=np.ones(3), x_lower=np.full(3, 0.3))
    # the carrot starts at the projection (s = 1.0) and advances 0.2 m a stage round the corner
    expected = [p0 + [min(0.2 * k, 0.5), max(0.2 * k - 0.5, 0.0)] for k in range(11)]
    assert np.max(np.abs(ref.track - np.array(expected))) < 1e-12
    assert np.max(np.abs(np.hypot(*ref.v_ref.T) - 2.0)) < 0.6  # the corner stage is shorter
    assert ref.phi_ref[-1] == pytest.approx(np.full(3, np.pi / 2), abs=1e-12)
    # an arm behind its platform travels backwards: its heading target is turned by pi
    back = route_reference(pr, z0, 0.0, route, 2.0, np.zeros(model.n_u), w_contour=1.0,
                           w_lag=1.0, x_sign=np.array([-1.0, 1.0, 1.0]),
                           x_lower=np.full(3, 0.3))
    assert abs(np.cos(back.phi_ref[0, 0] - ref.phi_ref[0, 0]) + 1.0) < 1e-12
    # a goal: the carrot stops at the route's end
    stop = route_reference(pr, z0, 0.0, Polyline(np.array([p0, p0 + [0.5, 0.0]])), 2.0,
                           np.zeros(model.n_u), w_contour=1.0, w_lag=1.0, x_sign=np.ones(3),
                           x_lower=np.full(3, 0.3), end="stop")
    assert stop.track[-1] == pytest.approx(p0 + [0.5, 0.0], abs=1e-12)
    assert stop.v_ref[-1] == pytest.approx([0.0, 0.0], abs=1e-12)


def test_route_reference_of_a_guidance_route_is_the_same_by_every_path(team_model) -> None:
    """route_reference takes the guidance Route's points and tangents from one segment search
    (Route.frame) and the object's arc length from the caller when given (s0, which the control
    step has already): both give the Reference of the point / tangent / project path exactly,
    round a corner and at the route's end, and of the independent Polyline closely."""
    from npd_mpc.guidance import Route

    _, model, z0 = team_model
    pr = MpcProblem(model, MpcSettings(horizon=10, step=0.1))
    p0 = z0[:2]
    pts = np.array([p0 - [1.0, 0.2], p0 + [0.5, 0.1], p0 + [0.9, 3.0], p0 + [-2.0, 4.0]])

    class Bare:  # a route with only the protocol's methods: no frame
        def __init__(self, r):
            self.r, self.length = r, r.length

        def project(self, p):
            return self.r.project(p)

        def point(self, s):
            return self.r.point(s)

        def tangent(self, s):
            return self.r.tangent(s)

    kw = dict(w_contour=3.0, w_lag=0.5, x_sign=np.array([1.0, -1.0, 1.0]),
              x_lower=np.full(3, 0.3))
    for end in ("continue", "stop"):
        route = Route("r", "detour", pts)
        args = (pr, z0, 0.0, route, 2.0, np.linspace(-0.1, 0.1, model.n_u))
        ref = route_reference(*args, end=end, **kw)
        bare = route_reference(pr, z0, 0.0, Bare(route), 2.0, args[5], end=end, **kw)
        given = route_reference(*args, end=end, s0=route.project(z0[:2]), **kw)
        for other in (bare, given):
            for name in ("v_ref", "phi_ref", "track", "track_weight"):
                assert np.array_equal(getattr(ref, name), getattr(other, name)), (end, name)
        poly = route_reference(pr, z0, 0.0, Polyline(pts), 2.0, args[5], end=end, **kw)
        np.testing.assert_allclose(ref.track, poly.track, atol=1e-12)
        np.testing.assert_allclose(ref.phi_ref, poly.phi_ref, atol=1e-12)


def test_x_rows_keep_each_arm_on_its_side(team_model) -> None:
    """s_i X_i >= lower: an arm behind its platform (X < 0) is kept at X <= -mu; the rows are
    exact linearisations of s_i X_i."""
    team, model, z0 = team_model
    s = MpcSettings(horizon=4, step=0.1, mu=0.3)
    pr = MpcProblem(model, s)
    z = z0.copy()
    z[3], z[4] = 2.5, -1.0  # robot 0's arm reaches behind (thesis swing): X = -0.745 m
    sign, lower = pr.x_bounds(z)
    assert sign.tolist() == [-1.0, 1.0, 1.0] and lower.tolist() == [0.3, 0.3, 0.3]
    inside = z.copy()
    inside[3] = 1.9  # X_0 = 0.17 m: inside the band, may not get closer to 0
    assert pr.x_bounds(inside)[1][0] == pytest.approx(abs(pr.arm_x(inside)[0]) - 1e-3)
    u = np.zeros((4, model.n_u))
    u[:, 0] = 1.0
    zz = pr.rollout(z, u)
    qp = pr.qp(z, zz, u, pr.reference(z, [1.0, 0.0]),
               ClearanceRows.empty(4, pr.layout.k_pairs, model.n_z))
    rx = qp.row_blocks["arm_x"]
    lhs = (qp.A[rx] @ pr.layout.join(zz, u)).reshape(4, 3)
    x = np.array([pr.arm_x(zk) for zk in zz[1:]])
    # row value - lower bound = s_i X_i - lower_i at the linearisation point
    assert np.max(np.abs(lhs - qp.l[rx].reshape(4, 3) - (sign * x - lower))) < 1e-12
    assert np.all(sign * x - lower >= 0)  # the start's side is feasible


def test_problem_shift_on_a_non_uniform_grid(team_model) -> None:
    _, model, _ = team_model
    pr = MpcProblem(model, MpcSettings(horizon=6, step=0.1, fine_stages=3, coarse_step=0.3))
    # stage starts 0, .1, .2, .3, .6, .9; after 0.1 s: .1, .2, .3, .4, .7, 1.0
    assert problem_shift(pr, 0.1).tolist() == [1, 2, 3, 3, 4, 5]
    assert problem_shift(pr, 0.0).tolist() == [0, 1, 2, 3, 4, 5]
    assert problem_shift(pr, 5.0).tolist() == [5] * 6


def test_planned_progress(team_model) -> None:
    _, model, _ = team_model
    pr = MpcProblem(model, MpcSettings(horizon=4, step=0.1, fine_stages=2, coarse_step=0.2))
    v = np.tile([1.0, 0.0], (4, 1))
    u = np.zeros((4, model.n_u))
    u[:2, 0] = 1.0  # full speed over the fine stages only: 0.2 of 0.6 m
    assert planned_progress(pr, u, v) == pytest.approx(0.2 / 0.6, abs=1e-12)
    assert planned_progress(pr, u, np.zeros((4, 2))) == 1.0


class _FakeBackend:
    def reset(self) -> None:
        pass


def test_heading_targets_stay_continuous_round_a_spiral(team_model) -> None:
    """A route that turns by more than a full circle within the horizon (a polygon spiral), with
    the platforms' headings several turns away from the route's: the first heading target lies
    within pi of the current heading, each next one within pi of the one before, and every one
    is the route's heading (turned by pi for an arm behind its platform) up to whole turns,
    to 1e-9 rad (angles of order 10 rad)."""
    _, model, z0 = team_model
    pr = MpcProblem(model, MpcSettings(horizon=24, step=0.1))
    z = z0.copy()
    z[2::3] += np.array([4 * np.pi, -6 * np.pi, 2 * np.pi]) + 0.3
    ang = np.linspace(0.0, 2.6 * np.pi, 40)
    pts = z[:2] + np.stack([np.cos(ang), np.sin(ang)], axis=1) * (0.4 + 0.02 * ang[:, None])
    route = Polyline(pts - pts[0] + z[:2])
    sign = np.array([1.0, -1.0, 1.0])
    ref = route_reference(pr, z, 0.0, route, 2.0, np.zeros(model.n_u), w_contour=1.0,
                          w_lag=1.0, x_sign=sign, x_lower=np.full(3, 0.3))
    phi = ref.phi_ref  # (H, N)
    tang = np.diff(ref.track, axis=0)
    tan_k = route.tangent(route.project(z[:2]) + 2.0 * pr.stage_times[1:])
    heading = np.arctan2(tan_k[:, 1], tan_k[:, 0])
    want = heading[:, None] + np.where(sign < 0, np.pi, 0.0)[None, :]
    turns = (phi - want) / (2 * np.pi)
    assert np.max(np.abs(turns - np.round(turns))) < 1e-9 / (2 * np.pi)
    assert np.all(np.abs(phi[0] - z[2::3][:3]) <= np.pi + 1e-12)
    assert np.all(np.abs(np.diff(phi, axis=0)) <= np.pi + 1e-12)
    assert np.ptp(np.unwrap(np.arctan2(tang[:, 1], tang[:, 0]))) > 2 * np.pi  # it does turn


def _cand(label: str, kind: str, score: float, usable: bool = True) -> Candidate:
    c = Candidate(label=label, kind=kind, backend=_FakeBackend())  # type: ignore[arg-type]
    c.score, c.usable, c.result = score, usable, object()  # type: ignore[assignment]
    return c


def test_chooser_keeps_the_active_route_until_clearly_beaten() -> None:
    ch = Chooser(switch_margin=1.0, switch_confirm=3)
    left, right = _cand("left", "detour", 10.0), _cand("right", "detour", 10.0)
    free = _cand("free", "free", math.inf)
    cands = [left, right, free]
    active, why = ch.choose(None, cands, cands)
    assert active is left and why == "start"  # a tie keeps the guidance's order
    right.score = 9.5  # better, but within the margin: no switch
    for _ in range(5):
        assert ch.choose(active, cands, cands)[0] is left
    right.score = 8.5  # better by more than the margin: switch on the 3rd evaluation in a row
    assert ch.choose(active, cands, cands)[0] is left
    assert ch.choose(active, cands, cands)[0] is left
    chosen, why = ch.choose(active, cands, cands)
    assert chosen is right and "faster" in why
    # an unusable active candidate is replaced at once
    right.usable, right.score = False, math.inf
    chosen, why = ch.choose(right, cands, cands)
    assert chosen is left and "not usable" in why
    # the line candidate wins whenever it is usable; free only when nothing else is
    line = _cand("line", "line", 20.0)
    assert ch.choose(left, [left, line], [left, line, free])[0] is line
    left.usable = line.usable = False
    assert ch.choose(left, [left, line, free], [left, line, free])[0] is free
    free.usable = False
    assert ch.choose(left, [left, line, free], [left, line, free]) == (None, "no usable plan")


def test_chooser_ranks_kinds_and_says_why() -> None:
    """The ranking (line < direct = detour = any other route < free, then the score), the
    reason of every choice word for word, and the confirmation counters: reset on every switch,
    a tie at exactly the margin does not count."""
    rank = Chooser.rank
    assert [rank(_cand("x", k, 5.0)) for k in ("line", "direct", "detour", "free", "other")] == [
        (0, 5.0), (1, 5.0), (1, 5.0), (2, 5.0), (1, 5.0)]
    ch = Chooser(switch_margin=1.0, switch_confirm=2)
    left, right = _cand("left", "detour", 10.0), _cand("right", "direct", 10.0)
    cands = [left, right]

    def counts(n: int) -> None:
        for c in cands:
            c.better_count = n

    counts(5)
    assert ch.choose(None, cands, cands) == (left, "start")
    assert [c.better_count for c in cands] == [0, 0]
    gone = _cand("gone", "detour", 1.0)
    counts(5)
    assert ch.choose(gone, cands, cands) == (left, "route withdrawn")
    assert [c.better_count for c in cands] == [0, 0]
    assert ch.choose(left, cands, cands) == (left, "")  # kept: no reason
    right.score = 9.0  # better by exactly the margin: not better
    right.better_count = 1
    assert ch.choose(left, cands, cands) == (left, "") and right.better_count == 0
    right.score = 8.5
    assert ch.choose(left, cands, cands) == (left, "") and right.better_count == 1
    left.better_count = 4
    assert ch.choose(left, cands, cands) == (right, "right faster by 1.50 s")
    assert [c.better_count for c in cands] == [0, 0]
    # an active candidate that was not evaluated this step counts as unusable
    counts(3)
    assert ch.choose(left, [right], cands) == (right, "left not usable")
    assert [c.better_count for c in cands] == [0, 0]
    # a candidate of a better kind wins at once, whatever the scores
    line = _cand("line", "line", 50.0)
    assert ch.choose(right, [right, line], [right, line]) == (line, "line candidate usable")
