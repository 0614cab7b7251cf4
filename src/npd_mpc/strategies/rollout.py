"""Closed-loop rollouts for the planners: a control law and the simulator's plant compiled into one
CasADi evaluation per chunk of control periods (:func:`compiled_chunk`), and the check of every
plant step's clearances (:class:`StepCheck`).

The plant is :func:`~npd_mpc.simulate.simulate`'s: RK4 steps of ``dt`` with the input held over
each control period (``ratio`` steps), the locked-mode velocity law, no grasp-shape control (it
only corrects the ~1e-11 m drift of the locked modes). A plan checked here is checked on the run
the simulator makes, step for step.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..geometry import World
from ..simulate import rk4_expr
from ..team import DOF_PER_ROBOT, FloatArray, NumericFunction, Team

#: A control law in CasADi: (q (5N,), aux (A,), p (P,)) -> (u (2+2N,), aux after the call).
Law = Callable[[ca.SX, ca.SX, ca.SX], tuple[ca.SX, ca.SX]]

_STEPS: dict[tuple, ca.Function] = {}
_CHUNKS: dict[tuple, NumericFunction] = {}


def _period(team: Team, dt: float, ratio: int, name: str, law: Law, n_aux: int,
            n_p: int) -> ca.Function:
    """One control period of ``law`` and the plant, as a CasADi Function (built once per
    team, dt, ratio and law: building the RK4 expressions is what costs, ~15 ms)."""
    key = (team, dt, ratio, name, n_aux, n_p)
    step = _STEPS.get(key)
    if step is None:
        sym = team.sym
        s, p = ca.SX.sym("s", team.n_q + n_aux), ca.SX.sym("p", n_p)
        q = s[: team.n_q]
        u, aux = law(q, s[team.n_q :], p)
        qs, xs = [], []
        for _ in range(ratio):
            q = rk4_expr(sym.qdot_locked, q, u, dt)
            qs.append(q)
            xs.append(sym.arm_body(q)[0, :].T)
        step = ca.Function(f"{name}_period", [s, p],
                           [ca.vertcat(q, aux), ca.vertcat(*qs), ca.vertcat(*xs)])
        if len(_STEPS) >= 32:
            _STEPS.pop(next(iter(_STEPS)))
        _STEPS[key] = step
    return step


def compiled_chunk(team: Team, dt: float, ratio: int, periods: int, name: str, law: Law,
                   n_aux: int, n_p: int) -> NumericFunction:
    """``f(s, p) -> (s after each period (5N+A, periods), the states after each plant step
    (5N * ratio, periods), the arms' X_i after each step (N * ratio, periods))`` with s = (q, aux):
    ``periods`` control periods of ``law`` and the plant. Cached per (team, dt, ratio, periods,
    law ``name``, thread): a NumericFunction's buffers are per thread."""
    key = (team, dt, ratio, periods, name, n_aux, n_p, threading.get_ident())
    fn = _CHUNKS.get(key)
    if fn is None:
        step = _period(team, dt, ratio, name, law, n_aux, n_p)
        sm = ca.MX.sym("s", step.sparsity_in(0))
        pm = ca.MX.sym("p", step.sparsity_in(1))
        outs = step.mapaccum(f"{name}_rollout", periods).call([sm, ca.repmat(pm, 1, periods)])
        fn = NumericFunction(ca.Function(f"{name}_chunk", [sm, pm], outs))
        if len(_CHUNKS) >= 64:
            _CHUNKS.pop(next(iter(_CHUNKS)))
        _CHUNKS[key] = fn
    return fn


#: Control periods per compiled evaluation, in order, the last one repeating: short first, since
#: a failing candidate usually fails early and every state of a chunk gets its clearance bound.
CHUNK_SCHEDULE = (2, 4, 8, 20)


class Rollout:
    """A compiled law + plant (:func:`compiled_chunk`) stepped chunk by chunk over ``n_steps``
    plant steps (as :func:`~npd_mpc.simulate.simulate`: the last control period may be cut)."""

    def __init__(self, team: Team, dt: float, ratio: int, n_steps: int, name: str, law: Law,
                 n_aux: int, n_p: int) -> None:
        self.team, self.ratio, self.n_steps = team, ratio, n_steps
        self.fns = [compiled_chunk(team, dt, ratio, k, name, law, n_aux, n_p)
                    for k in CHUNK_SCHEDULE]

    def chunks(self, state: FloatArray, params: FloatArray
               ) -> Iterator[tuple[int, FloatArray, FloatArray, FloatArray]]:
        """Yields ``(done, qs, xs, state)``: plant steps done before the chunk, its states
        (m, 5N) and arms' X_i (m, N), and the state (q, aux) after it."""
        n_q, n = self.team.n_q, self.team.n_robots
        done, c = 0, 0
        while done < self.n_steps:
            fn = self.fns[min(c, len(self.fns) - 1)]
            periods = CHUNK_SCHEDULE[min(c, len(self.fns) - 1)]
            s_out, q_out, x_out = fn.call_all(state, params)
            m = min(periods * self.ratio, self.n_steps - done)
            qs = q_out.T.reshape(periods * self.ratio, n_q)[:m]
            xs = x_out.T.reshape(periods * self.ratio, n)[:m]
            state = s_out.reshape(-1, periods)[:, -1].copy()
            yield done, qs, xs, state
            done, c = done + m, c + 1


@dataclass(frozen=True)
class RolloutCheck:
    """Outcome of a rollout check: ``ok``; ``clearance`` [m] (ok: a lower bound of every
    clearance checked; not ok: the clearance at the first failing step, NaN for a singular or
    non-finite state); ``t`` [s] of that step; ``what`` failed (one phrase; empty: see
    :meth:`StepCheck.explain`, which names the closest pair at the failing state ``q``)."""

    ok: bool
    clearance: float
    t: float = math.nan
    what: str = ""
    q: FloatArray | None = None


class StepCheck:
    """Per-step clearance checks of rolled-out states against ``world``.

    Every step's body-obstacle clearance of the chosen robots (and optionally the object) must be
    >= ``margin`` and every platform pair >= ``pair_margin``. The compiled lower bound of the
    clearance (:meth:`~npd_mpc.geometry.World.clearance_bounds`) clears most steps; where it is
    below the margin the exact clearance is computed, and it also clears the following steps as
    long as the bodies cannot have moved its slack away (:meth:`moved`). So the check is exact
    at every plant step, and cheap where the bodies are far from the obstacles."""

    #: [m] above the margin, the exact value is replaced by a bound (enough to skip steps)
    CUT = 0.5

    def __init__(self, team: Team, world: World, dt: float) -> None:
        self.team, self.world, self.dt = team, world, dt
        n = team.n_robots
        self.rp, self.r1, self.r2 = np.zeros(n), np.zeros(n), np.zeros(n)
        for i, g in enumerate(world.geometry.robots):
            # a cylinder turning about its axis moves no point; a box's corners move
            self.rp[i] = 0.0 if g.platform_shape == "cylinder" else 0.5 * math.hypot(
                *g.platform_size)
            self.r1[i] = float(team.l1[i]) + g.link_radius
            self.r2[i] = float(team.l2[i]) + g.link_radius
        self.l1 = np.asarray(team.l1, dtype=float)
        self.l2 = np.asarray(team.l2, dtype=float)
        self.obstacle_speed = max((math.hypot(*o.velocity) for o in world.obstacles), default=0.0)
        self.owners = np.array([i for _, i in world.bodies], dtype=int)
        self._masks: dict[tuple[bytes, bool], NDArray[np.bool_]] = {}

    def moved(self, qs: FloatArray, robots: NDArray[np.intp], obj: bool) -> FloatArray:
        """(m,) bound [m] on how far any body point of ``robots`` (and the object if ``obj``) and
        any obstacle moved between the first state of ``qs`` (m, 5N) and each: platform = base
        shift + rp |d phi|, link 1 = base shift + r1 |d a1|, link 2 = base shift + l1 |d a1| +
        r2 |d a2| (a1 = phi + alpha, a2 = a1 + beta), object = shift of the end-effectors'
        centroid, plus the fastest obstacle's speed times the elapsed time."""
        x, y, phi = qs[:, 0::DOF_PER_ROBOT], qs[:, 1::DOF_PER_ROBOT], qs[:, 2::DOF_PER_ROBOT]
        a1 = phi + qs[:, 3::DOF_PER_ROBOT]
        a2 = a1 + qs[:, 4::DOF_PER_ROBOT]
        shift = np.hypot(x - x[0], y - y[0])
        d1, d2 = np.abs(a1 - a1[0]), np.abs(a2 - a2[0])
        body = np.maximum(np.maximum(self.rp * np.abs(phi - phi[0]), self.r1 * d1),
                          self.l1 * d1 + self.r2 * d2)
        moved = (shift + body)[:, robots].max(axis=1) if len(robots) else np.zeros(len(qs))
        if obj:
            ex = x + self.l1 * np.cos(a1) + self.l2 * np.cos(a2)
            ey = y + self.l1 * np.sin(a1) + self.l2 * np.sin(a2)
            cx, cy = ex.mean(axis=1), ey.mean(axis=1)
            moved = np.maximum(moved, np.hypot(cx - cx[0], cy - cy[0]))
        return moved + self.obstacle_speed * self.dt * np.arange(len(qs))

    def what(self, q: FloatArray, t: float) -> str:
        """Which pair is closest at (q, t), for messages (robots numbered from 1)."""
        c = self.world.clearances(q, t)
        if not len(c):
            return "?"
        k = c.argmin()
        body = "the object" if c.robot[k] < 0 else f"robot {c.robot[k] + 1}'s {c.kind[k]}"
        other = (f"robot {c.other[k] + 1}'s platform" if c.is_robot_pair[k]
                 else f"obstacle {c.other[k] + 1}")
        return f"{body} to {other}"

    def explain(self, c: RolloutCheck) -> str:
        """``c.what``, or the closest pair at its failing state (computed only when asked: a
        search discards most failures)."""
        if c.what or c.q is None:
            return c.what or "?"
        return self.what(c.q, c.t)

    def check(self, qs: FloatArray, ts: ArrayLike, margin: float, pair_margin: float,
              robots: NDArray[np.intp], obj: bool) -> tuple[RolloutCheck | None, float]:
        """(the first failure or None, a lower bound [m] of the clearances checked) over the
        steps ``qs`` (m, 5N) at times ``ts`` (m,) [s], for the bodies of ``robots`` (0-based
        indices; the object too if ``obj``) and every platform pair."""
        w = self.world
        ts = np.asarray(ts, dtype=float)
        lb, plat = w.clearance_bounds(qs, ts)
        low = np.flatnonzero(plat < pair_margin)
        m = len(ts)
        end = int(low[0]) if low.size else m
        lower = float(plat[:end].min()) if end else math.inf
        key = (robots.tobytes(), obj)
        mask = self._masks.get(key)
        if mask is None:
            mask = self._masks[key] = np.isin(self.owners, robots) | ((self.owners < 0) & obj)
        if mask.any() and w.obstacles:
            flagged = lb < margin
            j = 0
            while j < end:
                if not flagged[j]:
                    lower = min(lower, float(lb[j]))
                    j += 1
                    continue
                t = float(ts[j])
                sw = w.swept_clearances(qs[j], np.zeros((1, 2)), np.zeros(1), t, mask,
                                        margin + self.CUT)
                c = float(sw[mask].min())
                if c < margin:
                    return RolloutCheck(False, c, t, q=qs[j].copy()), lower
                left = c - self.moved(qs[j:end], robots, obj)  # still >= margin up to k
                k = int(np.argmax(left < margin)) if (left < margin).any() else len(left)
                lower = min(lower, float(left[:k].min()))
                j += max(k, 1)
        if end < m:
            t = float(ts[end])
            return RolloutCheck(False, float(plat[end]), t, q=qs[end].copy()), lower
        return None, lower
