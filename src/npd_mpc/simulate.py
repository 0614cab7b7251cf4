"""Closed-loop simulation: the full 5N-dimensional model as the plant.

A :class:`Controller` is called every control period with ``(t, q)`` and returns the locked-mode
inputs ``u = (u_x, u_y, u^r_1..N, u^t_1..N)``; the plant integrates the velocity law (thesis 3.6)

    q_dot = u_x xi_x + u_y xi_y + sum_i u^r_i xi^r_i + sum_i u^t_i xi^t_i  (+ lambda_h xi_h)

with a fixed-step RK4 of step ``dt``, ``u`` held constant over each control period, and, when
``grasp_gain > 0``, the grasp-shape control lambda_h = -k (dh/dq xi_h)^T (h - h_d) evaluated
continuously. The run stops with a recorded reason (never an exception) on a singularity
(|X_i| < ``x_tol``), a non-finite state, or a controller failure.
"""

from __future__ import annotations

import csv
import math
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike
from tqdm.auto import tqdm

from .decomposition import _parts, shape_basis
from .errors import ConfigurationError
from .team import COORDINATE_NAMES, DOF_PER_ROBOT, FloatArray, Team

if TYPE_CHECKING:  # pragma: no cover
    from .geometry import World

#: Status values of :attr:`SimulationResult.status`.
STATUSES = ("completed", "singularity", "non_finite", "controller_error", "collision", "stopped")


class Controller(ABC):
    """The one step contract every strategy (analytic or MPC) implements.

    The simulator calls :meth:`reset` once, then ``controller(t, q)`` every control period; the
    returned ``u`` (2+2N,) is held until the next call. :meth:`info` may report per-step
    diagnostics (solver status, solve time, ...) that the simulator records. A controller that
    wants the run to end (e.g. a goal reached) sets :attr:`done` to True.
    """

    #: Short name used in logs and metrics.
    name: str = "controller"
    done: bool = False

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
    minimum clearance [m] over all bodies when a world was given (else None).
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
    def final_time(self) -> float:
        """Last recorded time [s]."""
        return float(self.t[-1])

    def object_path(self) -> FloatArray:
        """Centroid of the end-effectors p_c at every step [m], shape (K, 2)."""
        ee = np.stack([self.team.num.ee_positions(qk) for qk in self.q])  # (K, 2, N)
        return ee.mean(axis=2)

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
    x_tol: float = 1e-3,
    t0: float = 0.0,
    progress: bool | str = False,
) -> SimulationResult:
    """Run ``controller`` in closed loop with the full-model plant.

    Parameters
    ----------
    team, q0: the team and its initial configuration (5N,).
    controller: returns mode inputs every ``control_period`` [s].
    duration: simulated time [s]. dt: RK4 step [s]; ``control_period`` is rounded to a multiple.
    grasp_gain: k of the grasp-shape control (0 disables it); h_d: desired grasp (default h(q0)).
    world: if given, the minimum clearance is recorded every step; with ``stop_on_collision``
        the run ends at the first contact (status ``"collision"``).
    x_tol: |X_i| [m] below which the run stops with status ``"singularity"``.
    progress: show a progress bar (str: its label) when the run takes more than 2 s of wall time.
    """
    qk = team.check_q(q0)
    if not (duration > 0 and dt > 0 and control_period > 0):
        raise ConfigurationError(
            f"duration, dt and control_period must be > 0 s; got {duration}, {dt}, {control_period}"
        )
    ratio = max(1, round(control_period / dt))
    n_steps = int(math.ceil(duration / dt - 1e-9))
    hd = team.grasp_map(qk) if h_d is None else np.asarray(h_d, dtype=float)
    qdot_locked = team.num.qdot_locked
    grasp_map = team.num.grasp_map
    arm_body = team.num.arm_body
    parts = _parts(team) if grasp_gain > 0 else None

    def f(q: FloatArray, u: FloatArray) -> FloatArray:
        qd = qdot_locked(q, u)
        if parts is not None:
            _, jac, gens, _ = parts.call_all(q)
            xi_h = shape_basis(gens, q[2::DOF_PER_ROBOT])
            if xi_h.shape[1]:
                lam = -grasp_gain * (jac @ xi_h).T @ (grasp_map(q) - hd)
                qd = qd + xi_h @ lam
        return qd

    ts = [t0]
    qs = [qk.copy()]
    us: list[FloatArray] = []
    ge = [float(np.linalg.norm(grasp_map(qk) - hd))]
    Xs = [arm_body(qk)[0].copy()]
    clear = [world.min_clearance(qk, t0)] if world is not None else None
    ctrl_idx: list[int] = []
    infos: list[dict[str, Any]] = []
    status, reason = "completed", ""
    u = np.zeros(team.n_u)
    wall0 = time.perf_counter()
    label = progress if isinstance(progress, str) else controller.name
    bar = tqdm(total=n_steps, desc=label, unit="step", delay=2.0, disable=not progress, leave=False)
    try:
        controller.reset(t0, qk.copy())
        for k in range(n_steps):
            t = t0 + k * dt
            if k % ratio == 0:
                if controller.done:
                    status, reason = (
                        "stopped",
                        f"controller {controller.name} finished at t = {t:.3f} s",
                    )
                    break
                try:
                    u = np.asarray(controller(t, qk.copy()), dtype=float).reshape(-1)
                except Exception as e:  # recorded, never lost: the run so far is kept
                    status = "controller_error"
                    reason = (
                        f"controller {controller.name} raised at t = {t:.3f} s: "
                        f"{type(e).__name__}: {e}"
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
            k1 = f(qk, u)
            k2 = f(qk + 0.5 * dt * k1, u)
            k3 = f(qk + 0.5 * dt * k2, u)
            k4 = f(qk + dt * k3, u)
            q_next = qk + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
            us.append(u)
            if not np.all(np.isfinite(q_next)):
                status, reason = "non_finite", f"state became non-finite at t = {t + dt:.3f} s"
                break
            qk = q_next
            ts.append(t + dt)
            qs.append(qk)
            ge.append(float(np.linalg.norm(grasp_map(qk) - hd)))
            X = arm_body(qk)[0].copy()
            Xs.append(X)
            bar.update(1)
            if clear is not None:
                clear.append(world.min_clearance(qk, t + dt))  # type: ignore[union-attr]
                if stop_on_collision and clear[-1] < 0.0:
                    status = "collision"
                    reason = f"contact (clearance {clear[-1]:.4f} m) at t = {t + dt:.3f} s"
                    break
            bad = np.flatnonzero(np.abs(X) < x_tol)
            if bad.size:
                i = int(bad[0])
                status = "singularity"
                reason = (
                    f"robot {i} (0-based) reached X = {X[i]:.2e} m (|X| < {x_tol:g} m) at "
                    f"t = {t + dt:.3f} s: the xi_x/xi_y modes are singular there"
                )
                break
    finally:
        bar.close()
    us.append(u)
    return SimulationResult(
        team=team,
        t=np.asarray(ts),
        q=np.asarray(qs),
        u=np.asarray(us[: len(ts)]),
        grasp_error=np.asarray(ge),
        X=np.asarray(Xs),
        clearance=None if clear is None else np.asarray(clear),
        status=status,
        reason=reason,
        wall_time=time.perf_counter() - wall0,
        dt=dt,
        control_period=ratio * dt,
        control_steps=np.asarray(ctrl_idx if ctrl_idx else [0], dtype=int),
        info=infos,
    )
