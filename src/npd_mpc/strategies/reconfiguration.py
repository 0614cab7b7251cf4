"""Internal reconfiguration (thesis 4.1.2, DESIGN.md §4.3): keep the object on its commanded
straight path and move only the platforms that would hit an obstacle, with their xi^r modes.

The planner (:func:`plan_reconfiguration`) is the "algorithm" the thesis assumes:

1. settle every platform to the travel heading theta (the thesis's phi_i(T0) = 0) and sweep the
   formation along the commanded velocity for the rest of the run (:func:`swept_clearances`);
   robots whose platform or links come closer than the sweep margin to an obstacle must move. If
   the grasped object itself would come closer than ``margin``, no reconfiguration helps
   (:class:`InfeasibleError`).
2. for each such robot, in order, try targets Y_i^d nearest to the current Y_i first, on the arm
   circle of fixed beta_i with X_i^d = sqrt(R_i^2 - Y_i^d^2) >= mu; accept the first whose swept
   bodies clear every obstacle by the sweep margin and whose platform keeps ``margin`` from the
   other platforms at the target and along the way. No admissible target ->
   :class:`InfeasibleError`.
3. the rigid sweep is the *settled* formation; the controller drives a transient (the platforms
   turn while the arms move and until phi_i -> theta). So the plan is then checked on the
   closed-loop rollout of :class:`ReconfigurationController` with the simulator's plant
   (:class:`ReconfigurationRollout`): it is accepted only if every clearance stays >= ``margin``
   (platform pairs: >= min(margin, their clearance at T0)) at every plant step of the run, with no
   singularity. If it fails, steps 1-2 are repeated with the sweep margin raised by
   :data:`EXTRA_SWEEP_MARGINS` (targets farther from the obstacles), at most that many rollouts;
   if none holds, :class:`InfeasibleError`.

The controller then applies u = (v, u^r, 0) with u^r_i = gamma (Y_i - Y_i^d) until
|Y_i - Y_i^d| <= eps1, then u^r_i = 0 (latched), after which phi_i -> theta by (4.2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from ..errors import InfeasibleError
from ..geometry import World
from ..simulate import Controller, steps_per_control_period
from ..team import DOF_PER_ROBOT, FloatArray, Team
from .base import (
    ArmCircle,
    TravelFrame,
    arm_points,
    body_robot,
    ee_points,
    platform_pair_clearance,
    set_arm,
    settled_configuration,
    swept_clearances,
    wrap,
)
from .rollout import Rollout, RolloutCheck, StepCheck

_TARGET_STEP = 0.005  # [m] resolution of the Y_i^d search
_PATH_SAMPLES = 8  # intermediate arm poses checked against the other platforms
#: Sweep margins above ``margin`` [m] tried, in order, when the plan of the previous one fails
#: its closed-loop check: the transient costs ~1 mm where the platforms have settled before the
#: obstacle (four-robots-diagonal: 0.8 mm, held at +0.01 m) and up to ~8 cm where they are still
#: turning (family scenarios of the reference batch held only at +0.08 m).
EXTRA_SWEEP_MARGINS = (0.0, 0.01, 0.02, 0.04, 0.08)
#: The way out every refusal of the planner ends with (once).
GO_ROUND = "go round as a whole (strategy 'offset' or 'potential')"


@dataclass
class ReconfigurationPlan:
    """Which robots move and where: ``Y_d[i]`` [m] (NaN for robots that keep their arm); indices
    0-based (``to_dict`` numbers robots from 1)."""

    moving: list[int]
    Y_d: FloatArray
    X_d: FloatArray
    alpha_d: FloatArray
    q_target: FloatArray  # settled, reconfigured configuration at the start position
    frame: TravelFrame
    clearance: float  # [m] smallest swept clearance of the reconfigured formation
    notes: list[str] = field(default_factory=list)
    #: [m] the margin the rigid sweep was planned with (``margin`` + the extra that held)
    sweep_margin: float = math.nan
    #: [m] certified lower bound of every clearance of the closed-loop run (None: not checked)
    closed_loop_clearance: float | None = None
    #: per (robot, target) swept clearances already computed (reused by a re-plan)
    sweep_cache: dict[tuple[int, float], tuple[float, float]] = field(
        default_factory=dict, repr=False, compare=False)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary (``moving_robots`` numbered from 1; ``Y_d`` one entry per robot)."""
        return {
            "moving_robots": [i + 1 for i in self.moving],
            "Y_d": [None if math.isnan(y) else float(y) for y in self.Y_d],
            "clearance": float(self.clearance),
            "sweep_margin": None if math.isnan(self.sweep_margin) else float(self.sweep_margin),
            "closed_loop_clearance": None if self.closed_loop_clearance is None
            else float(self.closed_loop_clearance),
        }


def _law(q: ca.SX, active: ca.SX, p: ca.SX, sym: Any, n: int) -> tuple[ca.SX, ca.SX]:
    """The controller's law in CasADi: p = (v_x, v_y, gamma, eps1, Y_d (N,)); ``active`` latches
    off once |Y_i - Y_i^d| <= eps1 (as :meth:`ReconfigurationController.__call__`)."""
    err = sym.arm_body(q)[1, :].T - p[4:]
    act = active * (ca.fabs(err) > p[3])
    return ca.vertcat(p[0], p[1], p[2] * err * act, ca.DM.zeros(n)), act


class ReconfigurationRollout:
    """Closed-loop rollouts of :class:`ReconfigurationController` on the simulator's plant
    (:mod:`.rollout`: compiled law and plant, every plant step checked).

    Only robots whose pose does more than translate are checked step by step: a robot that keeps
    its arm, already heads along theta and has X_i > 0 translates rigidly, and so does the
    object; their exact rigid sweep certifies them. Once every robot's u^r is latched off, the
    rest of the run is a translation with each robot turning rigidly about its end-effector
    towards theta (|phi_i - theta| only shrinks, (4.2)), so every body stays within
    rho_i |phi_i - theta| of the settled formation translated (rho_i: the farthest point of robot
    i's bodies from its end-effector); the exact rigid sweep of the settled formation minus that
    bound certifies the rest without rolling it out.
    """

    def __init__(self, team: Team, world: World, velocity: ArrayLike, duration: float, *,
                 gamma: float = 2.0, eps1: float = 1e-3, dt: float = 0.01,
                 control_period: float = 0.05, t0: float = 0.0, x_tol: float = 1e-3) -> None:
        self.team, self.world = team, world
        self.frame = TravelFrame.of(velocity)
        self.v = self.frame.speed * self.frame.d
        self.gamma, self.eps1, self.dt, self.t0, self.x_tol = gamma, eps1, dt, t0, x_tol
        self.ratio = steps_per_control_period(dt, control_period)
        self.n_steps = int(math.ceil(duration / dt - 1e-9))  # as simulate
        self.owners = body_robot(world)
        self.steps = StepCheck(team, world, dt)
        n = team.n_robots
        self._roll = Rollout(team, dt, self.ratio, self.n_steps, "reconfiguration",
                             lambda q, a, p: _law(q, a, p, team.sym, n), n, 4 + n)

    def _rho(self, q: FloatArray) -> FloatArray:
        """Per robot, the farthest horizontal distance [m] of its bodies from its end-effector."""
        ee = ee_points(self.team, q)
        rho = np.zeros(self.team.n_robots)
        for (core, r2, _z0, _z1, s3), i in zip(self.world.body_prisms(q), self.owners.tolist()):
            if i >= 0:
                far = max(math.hypot(x - ee[i, 0], y - ee[i, 1]) for x, y in core) + r2 + s3
                rho[i] = max(rho[i], far)
        return rho

    def _tail(self, q: FloatArray, t: float, remaining: float, margin: float,
              pair_margin: float) -> float | None:
        """A lower bound [m] of every clearance from (q, t) on with u^r off, if it certifies
        ``margin`` / ``pair_margin``; else None."""
        theta = self.frame.theta
        dphi = np.abs(wrap(q[2::DOF_PER_ROBOT] - theta))
        # |phi_i - theta| shrinks only for X_i > 0 (phi_i' = -s sin(phi_i - theta) / X_i)
        if not (np.all(arm_points(self.team, q)[:, 0] > 0.0) and np.all(dphi < math.pi / 2)):
            return None
        delta = self._rho(q) * dphi
        qs = settled_configuration(self.team, q, theta)
        per_body = np.where(self.owners >= 0, delta[np.maximum(self.owners, 0)], 0.0)
        bound = math.inf
        if self.world.obstacles:
            sw = swept_clearances(self.world, qs, self.v, max(remaining, 0.0), t,
                                  cutoff=margin + float(delta.max()))
            bound = float((sw.min(axis=1) - per_body).min()) if sw.size else math.inf
            if bound < margin:
                return None
        pairs = float(self.world.platform_clearances(qs[None, :])[0]) - 2.0 * float(delta.max())
        if pairs < pair_margin:
            return None
        return min(bound, pairs)

    def check(self, q0: ArrayLike, Y_d: ArrayLike, margin: float) -> RolloutCheck:
        """Roll the controller with targets ``Y_d`` (N,) [m] (NaN: the robot keeps its arm) out
        from ``q0`` over the whole run: ok iff every body-obstacle clearance stays >= ``margin``
        [m], every platform pair >= min(margin, its clearance at T0), and no |X_i| < x_tol."""
        team, w, n = self.team, self.world, self.team.n_robots
        q = team.check_q(q0)
        yd = np.asarray(Y_d, dtype=float)
        active = ~np.isnan(yd)
        plat0 = float(w.platform_clearances(q[None, :])[0])
        pair_margin = min(margin, plat0)
        c0 = w.min_clearance_obstacles(q, self.t0)
        if c0 < margin:
            return RolloutCheck(False, c0, self.t0,
                                "at the start, " + self.steps.what(q, self.t0))
        X0 = arm_points(team, q)[:, 0]
        if np.any(np.abs(X0) < self.x_tol):
            return RolloutCheck(False, math.nan, self.t0, "a singular arm (|X_i| < x_tol)")
        dphi0 = np.abs(wrap(q[2::DOF_PER_ROBOT] - self.frame.theta))
        transient = active | (dphi0 > 1e-9) | (X0 <= 0.0)
        duration = self.n_steps * self.dt
        lower = min(c0, plat0)
        if w.obstacles:  # the object and the robots that only translate: their rigid sweep
            rho = self._rho(q)
            owner = np.maximum(self.owners, 0)
            mask = (self.owners < 0) | ~transient[owner]
            slack = np.where(self.owners < 0, 0.0, (rho * dphi0)[owner])  # <= 1e-9 rho
            sw = swept_clearances(w, q, self.v, duration, self.t0, bodies=mask,
                                  cutoff=margin + float(slack.max()))
            bound = sw.min(axis=1) - slack  # per body; inf outside the mask
            obj = bound[self.owners < 0]
            if obj.size and obj.min() < margin:
                return RolloutCheck(False, float(obj.min()), math.nan,
                                    "the grasped object's straight path")
            per = np.full(n, np.inf)
            np.minimum.at(per, owner[self.owners >= 0], bound[self.owners >= 0])
            transient |= per < margin  # not certified by the sweep: check it step by step
            lower = min(lower, float(np.where(mask & ~transient[owner] | (self.owners < 0),
                                              bound, np.inf).min()))
        robots = np.flatnonzero(transient)
        params = np.concatenate([self.v, [self.gamma, self.eps1], np.where(active, yd, 0.0)])
        state = np.concatenate([q, active.astype(float)])
        t_end = self.t0 + self.n_steps * self.dt
        tail = self._tail(q, self.t0, t_end - self.t0, margin, pair_margin) if not active.any() \
            else None
        if tail is not None:  # nothing moves its arm: certified without rolling out
            return RolloutCheck(True, min(lower, tail))
        for done, qs, xs, after in self._roll.chunks(state, params):
            ts = self.t0 + self.dt * np.arange(done + 1, done + len(qs) + 1)
            bad = ~np.isfinite(qs).all(axis=1) | (np.abs(xs) < self.x_tol).any(axis=1)
            if bad.any():
                j = int(np.argmax(bad))
                return RolloutCheck(False, math.nan, float(ts[j]),
                                    "a singular arm (|X_i| < x_tol) or a non-finite state")
            fail, low = self.steps.check(qs, ts, margin, pair_margin, robots, obj=False)
            if fail is not None:
                return fail
            lower = min(lower, low)
            reached = done + len(qs)
            if reached < self.n_steps and not after[team.n_q :].any():
                # every u^r latched off: certify the rest
                t = self.t0 + reached * self.dt
                tail = self._tail(after[: team.n_q], t, t_end - t, margin, pair_margin)
                if tail is not None:
                    return RolloutCheck(True, min(lower, tail))
        return RolloutCheck(True, lower)


def _robot_sweep(world: World, q: FloatArray, velocity: FloatArray, duration: float, t0: float,
                 owners: FloatArray, i: int, cutoff: float = math.inf) -> float:
    """Smallest swept clearance [m] of robot i's bodies (a bound >= ``cutoff`` if above it)."""
    sw = swept_clearances(world, q, velocity, duration, t0, bodies=owners == i, cutoff=cutoff)
    rows = sw[owners == i]
    return float(rows.min()) if rows.size else math.inf


def _plan_by_sweep(team: Team, q0: FloatArray, world: World, frame: TravelFrame, duration: float,
                   margin: float, sweep_margin: float, mu: float, t0: float,
                   cache: dict[tuple[int, float], tuple[float, float]] | None = None,
                   ) -> ReconfigurationPlan:
    """Steps 1-2 of the module docstring: the robots whose settled sweep comes closer than
    ``sweep_margin`` [m] move to the nearest target whose sweep keeps it. A robot's sweep at a
    target depends on that robot alone, so ``cache`` keeps (value, cut-off it was computed
    with) per (robot, target) across calls with growing sweep margins."""
    cache = {} if cache is None else cache
    v = frame.speed * frame.d
    q = settled_configuration(team, q0, frame.theta)
    owners = body_robot(world)
    n = team.n_robots
    sweep = swept_clearances(world, q, v, duration, t0, cutoff=sweep_margin)  # < it matters
    if not sweep.size:
        nan = np.full(n, np.nan)
        return ReconfigurationPlan([], nan, nan.copy(), nan.copy(), q, frame, math.inf,
                                   sweep_margin=sweep_margin)
    if np.any(owners == -1):
        obj = float(sweep[owners == -1].min())
        if obj < margin:
            raise InfeasibleError(
                f"the grasped object itself comes within {obj:.4f} m of an obstacle (margin "
                f"{margin:g} m): internal reconfiguration cannot avoid it; {GO_ROUND}"
            )
    per_robot = [float(sweep[owners == i].min()) for i in range(n)]
    moving = [i for i, c in enumerate(per_robot) if c < sweep_margin]
    Y_d, X_d, alpha_d = np.full(n, np.nan), np.full(n, np.nan), np.full(n, np.nan)
    body = arm_points(team, q)
    for i in moving:
        j = DOF_PER_ROBOT * i
        circle = ArmCircle(float(team.l1[i]), float(team.l2[i]), float(q[j + 4]))
        R = circle.R
        if R <= mu:
            raise InfeasibleError(
                f"robot {i + 1} must move but its arm circle radius R = {R:.3f} m is not "
                f"above mu = {mu:g} m: no target keeps X_{i + 1}^d >= mu; lower mu or change "
                f"beta_{i + 1}"
            )
        y_max = math.sqrt(R * R - mu * mu)
        y0 = float(body[i, 1])
        grid = np.arange(-y_max, y_max + 1e-12, _TARGET_STEP)
        grid = grid[np.argsort(np.abs(grid - y0), kind="stable")]
        alpha0 = float(q[j + 3])
        chosen = None
        for y in grid:
            a = circle.alpha_of_y(float(y))
            a += 2 * math.pi * round((alpha0 - a) / (2 * math.pi))  # shortest way round
            qc = set_arm(team, q, i, a, frame.theta)
            key = (i, round(float(y), 9))
            val, cut = cache.get(key, (math.nan, -math.inf))
            if not (val < cut or val >= sweep_margin):  # unknown or a bound below the margin
                val = _robot_sweep(world, qc, v, duration, t0, owners, i, cutoff=sweep_margin)
                cache[key] = (val, sweep_margin)
            if val < sweep_margin:
                continue
            path = [set_arm(team, q, i, alpha0 + s * (a - alpha0), frame.theta)
                    for s in np.linspace(0.0, 1.0, _PATH_SAMPLES + 1)[1:]]
            if platform_pair_clearance(world, np.array(path), i) >= margin:
                chosen = (float(y), a, qc)
                break
        if chosen is None:
            raise InfeasibleError(
                f"robot {i + 1} must move, but no target Y_{i + 1}^d on its arm circle "
                f"(|Y| <= {y_max:.3f} m for X >= mu = {mu:g} m) clears the obstacles by "
                f"{sweep_margin:g} m without driving its platform into another; {GO_ROUND}"
            )
        Y_d[i], alpha_d[i], q = chosen[0], chosen[1], chosen[2]
        X_d[i] = circle.xy(chosen[1])[0]
    final = float(swept_clearances(world, q, v, duration, t0)[owners >= 0].min())
    return ReconfigurationPlan(moving, Y_d, X_d, alpha_d, q, frame, final,
                               sweep_margin=sweep_margin)


def _targets(plan: ReconfigurationPlan) -> str:
    if not plan.moving:
        return "no robot moving"
    return ", ".join(f"robot {i + 1} to Y^d = {plan.Y_d[i]:.3f} m" for i in plan.moving)


def plan_reconfiguration(
    team: Team,
    q0: ArrayLike,
    world: World,
    velocity: ArrayLike,
    duration: float,
    *,
    margin: float = 0.05,
    mu: float = 0.3,
    t0: float = 0.0,
    gamma: float = 2.0,
    eps1: float = 1e-3,
    dt: float = 0.01,
    control_period: float = 0.05,
    closed_loop: bool = True,
) -> ReconfigurationPlan:
    """Choose the robots that must move and their Y_i^d (module docstring).

    ``duration`` [s] is how long the formation travels (the sweep length and the rollout);
    ``margin`` [m] the clearance to keep; ``mu`` [m] the smallest admissible X_i^d. With
    ``closed_loop`` (default) the plan must keep ``margin`` in the closed-loop run of
    :class:`ReconfigurationController` with gains ``gamma``, ``eps1`` and the simulator's ``dt``,
    ``control_period`` [s] (pass the scenario's: the guarantee is for that run);
    ``closed_loop=False`` returns the plan of the rigid sweep alone (the thesis's check). Raises
    :class:`InfeasibleError` with the reason when no admissible reconfiguration exists.
    """
    frame = TravelFrame.of(velocity)
    qq = team.check_q(q0)
    cache: dict[tuple[int, float], tuple[float, float]] = {}
    plan = _plan_by_sweep(team, qq, world, frame, duration, margin, margin, mu, t0, cache)
    plan.sweep_cache = cache
    if not closed_loop:
        return plan
    return hold_in_closed_loop(team, qq, world, velocity, duration, plan, margin=margin, mu=mu,
                               t0=t0, gamma=gamma, eps1=eps1, dt=dt,
                               control_period=control_period)


def hold_in_closed_loop(
    team: Team,
    q0: ArrayLike,
    world: World,
    velocity: ArrayLike,
    duration: float,
    plan: ReconfigurationPlan,
    *,
    margin: float = 0.05,
    mu: float = 0.3,
    t0: float = 0.0,
    gamma: float = 2.0,
    eps1: float = 1e-3,
    dt: float = 0.01,
    control_period: float = 0.05,
) -> ReconfigurationPlan:
    """Step 3 of the module docstring for a plan of the rigid sweep (``plan_reconfiguration(...,
    closed_loop=False)``): ``plan`` itself if its closed-loop run keeps ``margin``, else the
    first plan with a raised sweep margin that does (:data:`EXTRA_SWEEP_MARGINS`); raises
    :class:`InfeasibleError` saying why when none does. Parameters as
    :func:`plan_reconfiguration`."""
    if plan.closed_loop_clearance is not None:
        return plan
    frame = TravelFrame.of(velocity)
    qq = team.check_q(q0)
    rollout = ReconfigurationRollout(team, world, frame.speed * frame.d, duration, gamma=gamma,
                                     eps1=eps1, dt=dt, control_period=control_period, t0=t0)
    tried: list[tuple[ReconfigurationPlan, RolloutCheck]] = []
    stop = ""
    cache = plan.sweep_cache
    base = plan.sweep_margin - margin if math.isfinite(plan.sweep_margin) else 0.0
    extras = [base] + [x for x in EXTRA_SWEEP_MARGINS if x > base + 1e-12]
    for extra in extras:
        if tried:
            try:
                plan = _plan_by_sweep(team, qq, world, frame, duration, margin, margin + extra,
                                      mu, t0, cache)
            except InfeasibleError as e:
                reason = str(e).removesuffix(f"; {GO_ROUND}")  # said once, at the end
                stop = f"; with the sweep margin raised by {extra:g} m: {reason}"
                break
        same = next((c for p, c in tried if p.moving == plan.moving
                     and np.array_equal(p.Y_d, plan.Y_d, equal_nan=True)), None)
        check = same or rollout.check(qq, plan.Y_d, margin)
        if check.ok:
            plan.closed_loop_clearance = check.clearance
            plan.sweep_cache = cache
            if extra:
                plan.notes.append(f"sweep margin raised by {extra:g} m to hold in closed loop")
            return plan
        tried.append((plan, check))
    first, c = tried[0]
    best = max((ch.clearance for _, ch in tried if math.isfinite(ch.clearance)), default=math.nan)
    best_is = f"best {best:.4f} m" if math.isfinite(best) else "none with a finite clearance"
    raised = ", ".join(f"{x:g}" for x in extras[1 : len(tried)])
    what = rollout.steps.explain(c)
    at = (f"{what} comes to {c.clearance:.4f} m at t = {c.t:.2f} s"
          if math.isfinite(c.clearance) else f"{what} at t = {c.t:.2f} s")
    raise InfeasibleError(
        f"the reconfiguration the rigid sweep admits ({_targets(first)}) does not keep the "
        f"margin {margin:g} m in closed loop: {at}"
        + (f", nor with the sweep margin raised by {raised} m ({best_is})" if raised
           else "")
        + stop + f"; {GO_ROUND}"
    )


class ReconfigurationController(Controller):
    """u = (v, u^r, 0) with u^r_i = gamma (Y_i - Y_i^d) until |Y_i - Y_i^d| <= eps1, then 0.

    Parameters
    ----------
    team, world: the team and its world (obstacles).
    velocity: commanded object velocity (u_x, u_y) [m/s].
    duration: how long the formation travels [s] (sweep length of the planner).
    gamma [1/(m s)], eps1 [m], mu [m], margin [m]: see
        :class:`~npd_mpc.scenario.ReconfigurationSettings`.
    plan: a precomputed :class:`ReconfigurationPlan` (else planned at :meth:`reset`).
    dt, control_period [s]: the simulator's plant step and control period, for which the plan's
        closed-loop check holds (:func:`plan_reconfiguration`).
    """

    name = "reconfiguration"

    def __init__(self, team: Team, world: World, velocity: ArrayLike, duration: float, *,
                 gamma: float = 2.0, eps1: float = 1e-3, mu: float = 0.3, margin: float = 0.05,
                 plan: ReconfigurationPlan | None = None, dt: float = 0.01,
                 control_period: float = 0.05) -> None:
        self.team, self.world = team, world
        self.velocity = np.asarray(velocity, dtype=float)
        self.duration = float(duration)
        self.gamma, self.eps1, self.mu, self.margin = gamma, eps1, mu, margin
        self.dt, self.control_period = dt, control_period
        self.plan = plan
        self._active = np.zeros(team.n_robots, dtype=bool)
        self._switch: list[float | None] = [None] * team.n_robots

    def reset(self, t0: float, q0: FloatArray) -> None:
        """Plan (if no plan was given) and arm the moving robots."""
        if self.plan is None:
            self.plan = plan_reconfiguration(
                self.team, q0, self.world, self.velocity, self.duration,
                margin=self.margin, mu=self.mu, t0=t0, gamma=self.gamma, eps1=self.eps1,
                dt=self.dt, control_period=self.control_period,
            )
        self._active[:] = False
        self._active[self.plan.moving] = True
        self._switch = [None] * self.team.n_robots

    def __call__(self, t: float, q: FloatArray) -> FloatArray:
        assert self.plan is not None, "reset() plans before the first call"
        u = np.zeros(self.team.n_u)
        u[:2] = self.velocity
        Y = arm_points(self.team, q)[:, 1]
        for i in np.flatnonzero(self._active):
            err = Y[i] - self.plan.Y_d[i]
            if abs(err) <= self.eps1:
                self._active[i] = False
                self._switch[i] = t
                continue
            u[2 + i] = self.gamma * err
        return u

    def info(self) -> dict[str, Any]:
        return {"reconfiguring": int(self._active.sum())}

    def summary(self) -> dict[str, Any]:
        """Plan and switching times, merged into the run's metrics."""
        out: dict[str, Any] = {}
        if self.plan is not None:
            out["plan"] = self.plan.to_dict()
            out["switch_times"] = [None if s is None else float(s) for s in self._switch]
        return out
