"""Closed-loop simulation: the full 5N-dimensional model as the plant.

A :class:`Controller` is called every control period with ``(t, q)`` and returns the locked-mode
inputs ``u = (u_x, u_y, u^r_1..N, u^t_1..N)``; the plant integrates the velocity law (thesis 3.6)

    q_dot = u_x xi_x + u_y xi_y + sum_i u^r_i xi^r_i + sum_i u^t_i xi^t_i  (+ lambda_h xi_h)

with a fixed-step RK4 of step ``dt``, ``u`` held constant over each control period, and, when
``grasp_gain > 0``, the grasp-shape control lambda_h = -k (dh/dq xi_h)^T (h - h_d) evaluated
continuously. The run stops with a recorded reason (never an exception) on a singularity
(|X_i| < ``x_tol``), a non-finite state, or a controller failure. Robots are numbered from 1 in
every recorded reason (as in the thesis); Python indices stay 0-based.
"""

from __future__ import annotations

import csv
import math
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike
from tqdm.auto import tqdm

from .decomposition import _parts, shape_basis
from .errors import ConfigurationError
from .team import COORDINATE_NAMES, DOF_PER_ROBOT, FloatArray, NumericFunction, Team

if TYPE_CHECKING:  # pragma: no cover
    from .geometry import World

#: Status values of :attr:`SimulationResult.status`.
STATUSES = ("completed", "singularity", "non_finite", "controller_error", "collision", "stopped")


class Controller(ABC):
    """The one step contract every strategy (analytic or MPC) implements.

    The simulator calls :meth:`reset` once, then ``controller(t, q)`` every control period; the
    returned ``u`` (2+2N,) is held until the next call. :meth:`info` may report per-step
    diagnostics (solver status, solve time, ...) that the simulator records. A controller that
    wants the run to end (e.g. a goal reached, a safe stop) sets :attr:`done` to True and
    :attr:`done_reason` to why (one line); the run then ends with status ``"stopped"`` and that
    reason.
    """

    #: Short name used in logs and metrics.
    name: str = "controller"
    done: bool = False
    #: Why the controller ended the run (one line), set together with :attr:`done`.
    done_reason: str = ""

    def reset(self, t0: float, q0: FloatArray) -> None:  # noqa: B027 - optional hook
        """Called once before the first step."""

    @abstractmethod
    def __call__(self, t: float, q: FloatArray) -> FloatArray:
        """Mode inputs u (2+2N,) to apply from time ``t`` [s] at configuration ``q``."""

    def info(self) -> dict[str, Any]:
        """Diagnostics of the last call (JSON-serialisable values); recorded per control step."""
        return {}


class ConstantInput(Controller):
    """Apply the same mode inputs ``u`` for the whole run."""

    name = "constant"

    def __init__(self, u: ArrayLike) -> None:
        self.u = np.asarray(u, dtype=float)

    def __call__(self, t: float, q: FloatArray) -> FloatArray:
        return self.u


class FunctionController(Controller):
    """Wrap a callable ``f(t, q) -> u`` as a :class:`Controller`."""

    def __init__(self, f: Callable[[float, FloatArray], ArrayLike], name: str = "function") -> None:
        self.f = f
        self.name = name

    def __call__(self, t: float, q: FloatArray) -> FloatArray:
        return np.asarray(self.f(t, q), dtype=float)


@dataclass
class SimulationResult:
    """What a run recorded, one row per integration step (``dt``).

    ``u[k]`` is the input applied on [t[k], t[k+1]) (the last row repeats the last input).
    ``grasp_error[k] = |h(q[k]) - h_d|`` [m]; ``X[k]`` the arms' X_i [m]; ``clearance[k]`` the
    minimum clearance [m] over all bodies when a world was given (else None; NaN at steps the
    ``"minimum"`` clearance mode did not need, see :func:`simulate`).
    """

    team: Team
    t: FloatArray
    q: FloatArray
    u: FloatArray
    grasp_error: FloatArray
    X: FloatArray
    clearance: FloatArray | None
    status: str
    reason: str
    wall_time: float
    dt: float
    control_period: float
    control_steps: FloatArray  # indices (into t) of the control instants
    info: list[dict[str, Any]] = field(default_factory=list)

    @property
    def completed(self) -> bool:
        """True when the run reached its end time without a failure."""
        return self.status == "completed"

    @property
    def min_clearance(self) -> float:
        """Smallest clearance over the run [m] (inf without a world). Exact in both ``clearance``
        modes of :func:`simulate` (NaN steps of :attr:`clearance` are certainly above it)."""
        if self.clearance is None or not self.clearance.size:
            return math.inf
        return float(np.nanmin(self.clearance))

    @property
    def final_time(self) -> float:
        """Last recorded time [s]."""
        return float(self.t[-1])

    def object_path(self) -> FloatArray:
        """Centroid of the end-effectors p_c at every step [m], shape (K, 2)."""
        k, n = len(self.q), self.team.n_robots
        ee = np.asarray(self.team.sym.ee_positions.map(k)(self.q.T))  # (2, K N), N per sample
        return ee.reshape(2, k, n).mean(axis=2).T

    def to_dataframe(self) -> Any:
        """The run as a pandas DataFrame, one row per step (see
        :func:`npd_mpc.tables.simulation_frame`; needs the ``batch`` extra)."""
        from .tables import simulation_frame

        return simulation_frame(self)

    def to_csv(self, path: str | Path) -> Path:
        """Write ``t, x1,y1,phi1,alpha1,beta1, ..., ux,uy,ur1..urN,ut1..utN``, one row per
        control period (plus the final state). Returns the path."""
        n = self.team.n_robots
        header = ["t"]
        for i in range(1, n + 1):
            header += [f"{c}{i}" for c in COORDINATE_NAMES]
        header += ["ux", "uy"] + [f"ur{i}" for i in range(1, n + 1)]
        header += [f"ut{i}" for i in range(1, n + 1)]
        rows = list(self.control_steps.astype(int))
        if rows[-1] != len(self.t) - 1:
            rows.append(len(self.t) - 1)
        path = Path(path)
        with path.open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(header)
            for k in rows:
                w.writerow(
                    [f"{self.t[k]:.6g}"]
                    + [repr(float(v)) for v in self.q[k]]
                    + [repr(float(v)) for v in self.u[k]]
                )
        return path


ClearanceMode = Literal["every_step", "minimum"]


def steps_per_control_period(dt: float, control_period: float) -> int:
    """The number of plant steps ``dt`` [s] in one ``control_period`` [s]: a whole number >= 1
    (to 1e-9 relative). Raises :class:`~npd_mpc.errors.ConfigurationError` (one line, with the
    nearest valid value) otherwise; the scenario schema calls it to refuse such files."""
    if not (math.isfinite(dt) and math.isfinite(control_period) and dt > 0
            and control_period > 0):
        raise ConfigurationError(
            f"dt and control_period must be finite and > 0 s; got {dt:g} s, {control_period:g} s"
        )
    ratio = control_period / dt
    n = max(1, round(ratio))
    if abs(ratio - n) > 1e-9 * max(1.0, ratio):
        raise ConfigurationError(
            f"control_period = {control_period:g} s is not a whole multiple of dt = {dt:g} s; "
            f"use control_period = {n * dt:.6g} s (the nearest multiple) or change dt"
        )
    return n


def rk4_expr(qdot: ca.Function, q: ca.SX, u: ca.SX, dt: float) -> ca.SX:
    """One RK4 step of q' = qdot(q, u) with u held, as a CasADi expression (the plant's step)."""
    k1 = qdot(q, u)
    k2 = qdot(q + 0.5 * dt * k1, u)
    k3 = qdot(q + 0.5 * dt * k2, u)
    k4 = qdot(q + dt * k3, u)
    return q + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


#: Compiled plant blocks per (team, dt, steps, thread): a team's rollouts and runs share them (a
#: Team is equal to another with the same link lengths); a NumericFunction's buffers must not be
#: shared between threads (e.g. a Dask worker with several threads).
_BLOCKS: dict[tuple[Team, float, int, int], NumericFunction] = {}


class _Plant:
    """The RK4 plant: ``block(q, u, m)`` integrates m steps of ``dt`` with ``u`` held and returns
    the states (m, 5N), grasp errors |h - h_d| (m,) and arm X_i (m, N) after each step.

    Without grasp-shape control the whole control period is one compiled CasADi evaluation (the
    RK4 steps unrolled by ``mapaccum``: ~15 us for 5 steps of N = 3, against ~30 us per step
    through numpy); with it, the shape basis (an SVD per evaluation) is stepped in numpy."""

    def __init__(self, team: Team, dt: float, hd: FloatArray, grasp_gain: float) -> None:
        self.team, self.dt, self.hd = team, dt, hd
        self.grasp_gain = grasp_gain
        self._parts = _parts(team) if grasp_gain > 0 else None

    def _compiled(self, m: int) -> NumericFunction:
        key = (self.team, self.dt, m, threading.get_ident())  # buffers are per thread
        fn = _BLOCKS.get(key)
        if fn is None:
            team, dt, sym = self.team, self.dt, self.team.sym
            q = ca.SX.sym("q", team.n_q)
            u = ca.SX.sym("u", team.n_u)
            hd = ca.SX.sym("hd", self.hd.size)
            qn = rk4_expr(sym.qdot_locked, q, u, dt)
            step = ca.Function("rk4_step", [q, u, hd],
                               [qn, ca.norm_2(sym.grasp_map(qn) - hd), sym.arm_body(qn)[0, :].T])
            qm, um, hm = (ca.MX.sym(n, v.sparsity()) for n, v in (("q", q), ("u", u), ("hd", hd)))
            outs = step.mapaccum("rk4_block", m).call([qm, ca.repmat(um, 1, m), ca.repmat(hm, 1, m)])
            fn = NumericFunction(ca.Function("plant_block", [qm, um, hm], outs))
            if len(_BLOCKS) >= 64:
                _BLOCKS.pop(next(iter(_BLOCKS)))
            _BLOCKS[key] = fn
        return fn

    def block(self, q: FloatArray, u: FloatArray, m: int) -> tuple[FloatArray, FloatArray, FloatArray]:
        if self._parts is None:
            qs, ge, xs = self._compiled(m).call_all(q, u, self.hd)
            return qs.reshape(self.team.n_q, m).T, ge.reshape(m), xs.reshape(self.team.n_robots, m).T
        num, dt = self.team.num, self.dt
        qs, ge, xs = np.empty((m, q.size)), np.empty(m), np.empty((m, self.team.n_robots))
        for j in range(m):
            k1 = self._f(q, u)
            k2 = self._f(q + 0.5 * dt * k1, u)
            k3 = self._f(q + 0.5 * dt * k2, u)
            k4 = self._f(q + dt * k3, u)
            q = q + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
            qs[j] = q
            if not np.all(np.isfinite(q)):
                qs[j + 1 :], ge[j:], xs[j:] = np.nan, np.nan, np.nan
                break
            ge[j] = float(np.linalg.norm(num.grasp_map(q) - self.hd))
            xs[j] = num.arm_body(q)[0]
        return qs, ge, xs

    def _f(self, q: FloatArray, u: FloatArray) -> FloatArray:
        assert self._parts is not None
        qd = self.team.num.qdot_locked(q, u)
        _, jac, gens, _ = self._parts.call_all(q)
        xi_h = shape_basis(gens, q[2::DOF_PER_ROBOT])
        if xi_h.shape[1]:
            lam = -self.grasp_gain * (jac @ xi_h).T @ (self.team.num.grasp_map(q) - self.hd)
            qd = qd + xi_h @ lam
        return qd


class _ClearanceLog:
    """Per-step clearances of a run against ``world`` (see ``clearance`` of :func:`simulate`).

    Platform pairs are exact at every step (closed form, vectorised). The body-obstacle part is
    exact at every step in ``"every_step"`` mode; in ``"minimum"`` mode it is evaluated only where
    its vectorised lower bound says it may matter: online where contact (or ``stop_clearance``)
    is possible, and at the end by branch and bound over the steps, in increasing order of their
    bounds, until no bound is below the smallest clearance found. So the run's minimum clearance
    and its contact detection are exact; steps never evaluated hold NaN (their clearance is
    certainly above the minimum)."""

    def __init__(self, world: World, mode: str, stop: float | None) -> None:
        self.world, self.mode, self.stop = world, mode, stop
        self.q: list[FloatArray] = []
        self.t: list[FloatArray] = []
        self.plat: list[FloatArray] = []
        self.obst: list[FloatArray] = []
        self.lb: list[FloatArray] = []
        self.hit_value = math.nan  # clearance [m] of the step add() last reported

    def add(self, qs: FloatArray, ts: FloatArray) -> int | None:
        """Record steps ``qs`` (m, 5N) at ``ts``; the first row whose clearance is below the
        stop level (None if none or no stop level)."""
        w = self.world
        if self.mode == "every_step":
            plat = w.platform_clearances(qs)
            lb = np.full(len(ts), -np.inf)
            obst = np.array([w.min_clearance_obstacles(q, t) for q, t in zip(qs, ts.tolist())])
        else:
            lb, plat = w.clearance_bounds(qs, ts)
            obst = np.full(len(ts), np.nan)
            if self.stop is not None:
                for j in np.flatnonzero(lb < self.stop).tolist():
                    obst[j] = w.min_clearance_obstacles(qs[j], float(ts[j]))
        self.q.append(qs)
        self.t.append(ts)
        self.plat.append(plat)
        self.obst.append(obst)
        self.lb.append(lb)
        if self.stop is None:
            return None
        below = np.flatnonzero((plat < self.stop) | (obst < self.stop))
        if not below.size:
            return None
        j = int(below[0])
        self.hit_value = float(np.fmin(plat[j], obst[j]))
        return j

    def finish(self, n: int) -> FloatArray:
        """The (n,) clearance series of the first n steps, its minimum made exact."""
        if not self.q:
            return np.zeros(0)
        qs, ts = np.concatenate(self.q)[:n], np.concatenate(self.t)[:n]
        plat, obst = np.concatenate(self.plat)[:n], np.concatenate(self.obst)[:n]
        lb = np.concatenate(self.lb)[:n]
        known = ~np.isnan(obst)
        best = min(float(plat.min()) if n else math.inf,
                   float(obst[known].min()) if known.any() else math.inf)
        todo = np.flatnonzero(~known)
        for j in todo[np.argsort(lb[todo], kind="stable")].tolist():
            if lb[j] >= best:
                break
            obst[j] = self.world.min_clearance_obstacles(qs[j], float(ts[j]))
            best = min(best, obst[j])
        out = np.where(np.isnan(obst), np.where(plat <= lb, plat, np.nan), np.minimum(plat, obst))
        return out


def simulate(
    team: Team,
    q0: ArrayLike,
    controller: Controller,
    duration: float,
    *,
    dt: float = 0.01,
    control_period: float = 0.05,
    grasp_gain: float = 0.0,
    h_d: ArrayLike | None = None,
    world: World | None = None,
    stop_on_collision: bool = False,
    stop_clearance: float = 0.0,
    clearance: ClearanceMode = "every_step",
    x_tol: float = 1e-3,
    t0: float = 0.0,
    progress: bool | str = False,
) -> SimulationResult:
    """Run ``controller`` in closed loop with the full-model plant.

    Parameters
    ----------
    team, q0: the team and its initial configuration (5N,).
    controller: returns mode inputs every ``control_period`` [s].
    duration: simulated time [s]. dt: RK4 step [s]; ``control_period`` [s] must be a whole
        multiple of ``dt`` (:func:`steps_per_control_period`; a ConfigurationError otherwise).
    grasp_gain: k of the grasp-shape control (0 disables it); h_d: desired grasp (default h(q0)).
    world: if given, the minimum clearance is recorded; with ``stop_on_collision`` the run ends at
        the first step whose clearance is below ``stop_clearance`` [m] (default 0: contact; status
        ``"collision"``), the initial configuration included (then at t = ``t0``, no step taken).
    clearance: ``"every_step"`` evaluates the exact clearance at every step; ``"minimum"`` only
        where it can matter (see :class:`_ClearanceLog`): contact detection and
        :attr:`SimulationResult.min_clearance` stay exact, other steps of
        :attr:`SimulationResult.clearance` are NaN. Several times cheaper far from obstacles.
    x_tol: |X_i| [m] below which the run stops with status ``"singularity"``.
    progress: show a progress bar (str: its label) when the run takes more than 2 s of wall time.
    """
    qk = team.check_q(q0)
    if not (duration > 0 and dt > 0 and control_period > 0):
        raise ConfigurationError(
            f"duration, dt and control_period must be > 0 s; got {float(duration):g}, "
            f"{float(dt):g}, {float(control_period):g}"
        )
    ratio = steps_per_control_period(dt, control_period)
    if clearance not in ("every_step", "minimum"):
        raise ConfigurationError(f"clearance must be 'every_step' or 'minimum', got {clearance!r}")
    if not math.isfinite(stop_clearance):
        raise ConfigurationError(f"stop_clearance must be finite [m], got {stop_clearance:g}")
    n_steps = int(math.ceil(duration / dt - 1e-9))
    hd = team.grasp_map(qk) if h_d is None else np.asarray(h_d, dtype=float)
    plant = _Plant(team, dt, hd, grasp_gain)
    num = team.num

    q_blocks = [qk.copy()[None, :]]
    ge_blocks = [np.array([float(np.linalg.norm(num.grasp_map(qk) - hd))])]
    x_blocks = [num.arm_body(qk)[0].copy()[None, :]]
    u_runs: list[tuple[FloatArray, int]] = []  # (u, number of steps it was applied)
    log = None
    initial_hit = None
    if world is not None:
        log = _ClearanceLog(world, clearance, stop_clearance if stop_on_collision else None)
        initial_hit = log.add(qk[None, :], np.array([t0]))  # contact at t0 ends the run there
    n_done = 0  # integration steps recorded
    ctrl_idx: list[int] = []
    infos: list[dict[str, Any]] = []
    status, reason = "completed", ""
    u = np.zeros(team.n_u)
    wall0 = time.perf_counter()
    label = progress if isinstance(progress, str) else controller.name
    bar = tqdm(total=n_steps, desc=label, unit="step", delay=2.0, disable=not progress, leave=False)
    try:
        if initial_hit is not None:
            assert log is not None
            what = "contact" if stop_clearance == 0.0 else f"below {stop_clearance:g} m"
            status = "collision"
            reason = (f"{what} (clearance {log.hit_value:.4f} m) at t = {t0:.3f} s: the initial "
                      "configuration")
            n_steps = 0
        elif np.any(np.abs(x_blocks[0][0]) < x_tol):
            X = x_blocks[0][0]
            i = int(np.flatnonzero(np.abs(X) < x_tol)[0])
            status = "singularity"
            reason = (f"robot {i + 1} has X_{i + 1} = {X[i]:.2e} m (|X| < {x_tol:g} m) at "
                      f"t = {t0:.3f} s: the initial configuration is singular for the xi_x/xi_y "
                      "modes")
            n_steps = 0
        else:
            controller.reset(t0, qk.copy())
        while n_done < n_steps:
            k = n_done
            t = t0 + k * dt
            if controller.done:
                why = controller.done_reason or str(getattr(controller, "safe_stop_reason", ""))
                status = "stopped"
                reason = f"controller {controller.name} finished at t = {t:.3f} s" + (
                    f": {why}" if why else "")
                break
            try:
                u = np.asarray(controller(t, qk.copy()), dtype=float).reshape(-1)
            except Exception as e:  # recorded, never lost: the run so far is kept
                status = "controller_error"
                reason = (
                    f"controller {controller.name} raised at t = {t:.3f} s: {type(e).__name__}: {e}"
                )
                break
            if u.shape != (team.n_u,) or not np.all(np.isfinite(u)):
                status = "controller_error"
                reason = (
                    f"controller {controller.name} returned u of shape {u.shape} "
                    f"(expected ({team.n_u},), finite) at t = {t:.3f} s"
                )
                break
            ctrl_idx.append(k)
            infos.append({"t": t, **controller.info()})
            m = min(ratio, n_steps - k)
            qs, ge, xs = plant.block(qk, u, m)
            ts = t0 + dt * np.arange(k + 1, k + m + 1, dtype=np.float64)
            # the first step that ends the run, and why (same order of checks as step by step)
            finite = np.isfinite(qs).all(axis=1)
            keep = m if finite.all() else int(np.argmin(finite))
            end, why = keep, "non_finite" if keep < m else ""
            hit = log.add(qs[:keep], ts[:keep]) if log is not None else None
            sing = np.flatnonzero((np.abs(xs[:keep]) < x_tol).any(axis=1))
            if hit is not None and (not sing.size or hit <= sing[0]):
                end, why = hit + 1, "collision"
            elif sing.size:
                end, why = int(sing[0]) + 1, "singularity"
            q_blocks.append(qs[:end])
            ge_blocks.append(ge[:end])
            x_blocks.append(xs[:end])
            u_runs.append((u, end))
            n_done += end
            bar.update(end)
            if end:
                qk = qs[end - 1].copy()
            if why == "non_finite":
                status, reason = "non_finite", f"state became non-finite at t = {ts[keep]:.3f} s"
                break
            if why == "collision":
                c = log.hit_value if log is not None else math.nan
                status = "collision"
                what = "contact" if stop_clearance == 0.0 else f"below {stop_clearance:g} m"
                reason = f"{what} (clearance {c:.4f} m) at t = {ts[end - 1]:.3f} s"
                break
            if why == "singularity":
                X = xs[end - 1]
                i = int(np.flatnonzero(np.abs(X) < x_tol)[0])
                status = "singularity"
                reason = (
                    f"robot {i + 1} reached X_{i + 1} = {X[i]:.2e} m (|X| < {x_tol:g} m) at "
                    f"t = {ts[end - 1]:.3f} s: the xi_x/xi_y modes are singular there"
                )
                break
    finally:
        bar.close()
    n = n_done + 1
    u_rows = [np.repeat(uu[None, :], c, axis=0) for uu, c in u_runs] + [u[None, :]]
    clear = log.finish(n) if log is not None else None
    return SimulationResult(
        team=team,
        t=t0 + dt * np.arange(n, dtype=np.float64),
        q=np.concatenate(q_blocks),
        u=np.concatenate(u_rows)[:n],
        grasp_error=np.concatenate(ge_blocks),
        X=np.concatenate(x_blocks),
        clearance=clear,
        status=status,
        reason=reason,
        wall_time=time.perf_counter() - wall0,
        dt=dt,
        control_period=ratio * dt,
        control_steps=np.asarray(ctrl_idx if ctrl_idx else [0], dtype=int),
        info=infos,
    )
