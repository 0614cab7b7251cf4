"""The team of N mobile manipulators: configuration layout and kinematics.

Robot ``i`` is a unicycle platform carrying a planar 2-link arm whose base sits at the platform
centre. Its configuration is ``q_i = [x_i, y_i, phi_i, alpha_i, beta_i]`` ([m, m, rad, rad, rad]) and
the team's configuration is ``q = [q_1; ...; q_N]`` in R^{5N} (DESIGN.md §1).

The kinematics are written **once**, symbolically, in CasADi (:func:`_build_symbolic`). The numeric
methods of :class:`Team` (numpy in, numpy out) are evaluations of those same CasADi functions, and
the optimisers use them symbolically through :attr:`Team.sym`, so the simulator and the MPC can never
disagree about the model.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import ConfigurationError

FloatArray = NDArray[np.float64]

#: Number of configuration coordinates per robot: x, y, phi, alpha, beta.
DOF_PER_ROBOT = 5
#: Names of the per-robot coordinates, in layout order.
COORDINATE_NAMES = ("x", "y", "phi", "alpha", "beta")


@dataclass(frozen=True)
class SymbolicKinematics:
    """CasADi functions of the team's kinematics (all generated from one definition).

    Every function takes the stacked configuration ``q`` (5N,) as its first argument.

    - ``ee_positions(q) -> (2, N)``: end-effector positions p^e_i in the world [m].
    - ``arm_body(q) -> (2, N)``: (X_i, Y_i), the end-effector in robot i's body frame [m].
    - ``elbows(q) -> (2, N)``: elbow positions in the world [m].
    - ``pfaffian(q) -> (N, 5N)``: the no-slip constraint matrix A(q).
    - ``grasp_map(q) -> (2N-2,)``: h(q) = [p^e_1 - p^e_2; ...; p^e_{N-1} - p^e_N] [m].
    - ``grasp_jacobian(q) -> (2N-2, 5N)``: dh/dq.
    - ``locked_modes(q) -> (5N, 2+2N)``: columns xi_x, xi_y, xi_r_1..N, xi_t_1..N (DESIGN.md §2).
    - ``qdot_locked(q, u) -> (5N,)``: locked_modes(q) @ u, u = (u_x, u_y, u^r_1..N, u^t_1..N).
    - ``shape_generators(q) -> (5N, N)``: column i is (dp^e_i/dq)^T t_i, t_i = (cos phi_i, sin phi_i).
      The shape distribution D ∩ row(dh/dq) is {G s : sum_i s_i t_i = 0} (see decomposition.py).
    """

    ee_positions: ca.Function
    arm_body: ca.Function
    elbows: ca.Function
    pfaffian: ca.Function
    grasp_map: ca.Function
    grasp_jacobian: ca.Function
    locked_modes: ca.Function
    qdot_locked: ca.Function
    shape_generators: ca.Function


def arm_xy(l1: ca.SX | float, l2: ca.SX | float, alpha, beta):  # type: ignore[no-untyped-def]
    """Body-frame end-effector (X, Y) of a 2-link arm; works on CasADi symbols and floats.

    ``X = l1 cos(alpha) + l2 cos(alpha + beta)``, ``Y = l1 sin(alpha) + l2 sin(alpha + beta)``.
    """
    return (
        l1 * ca.cos(alpha) + l2 * ca.cos(alpha + beta),
        l1 * ca.sin(alpha) + l2 * ca.sin(alpha + beta),
    )


class NumericFunction:
    """Fast numpy evaluation of a CasADi function through its zero-copy buffer interface.

    Calling a CasADi ``Function`` with numpy arrays costs ~15 us of conversion; evaluating it
    through :meth:`casadi.Function.buffer` on preallocated arrays costs ~1 us. Outputs are
    densified and returned as fresh numpy arrays (shape of the CasADi output; vectors as 1-D).
    Not thread-safe (one buffer per instance): use processes for parallelism.
    """

    def __init__(self, fn: ca.Function) -> None:
        if all(fn.sparsity_out(k).is_dense() for k in range(fn.n_out())):
            self.function = fn  # no wrapper: its MX layer would cost a few us per call
        else:
            ins = [ca.MX.sym(fn.name_in(k), fn.sparsity_in(k)) for k in range(fn.n_in())]
            outs = [ca.densify(o) for o in fn.call(ins)]
            self.function = ca.Function(fn.name() + "_dense", ins, outs)
        self._in = [np.zeros(fn.nnz_in(k)) for k in range(fn.n_in())]
        # dense matrix inputs as column-major views of their buffers (filled without a copy)
        self._in_views = [a.reshape(fn.size_in(k), order="F") if fn.sparsity_in(k).is_dense()
                          and fn.size_in(k)[1] > 1 else None for k, a in enumerate(self._in)]
        shapes = [fn.size_out(k) for k in range(fn.n_out())]
        self._shapes = [(r,) if c == 1 else (r, c) for r, c in shapes]
        self._out = [np.zeros(r * c) for r, c in shapes]
        # each output buffer in its CasADi shape (column-major views, no copy)
        self._views = [o.reshape(shape, order="F") for o, shape in zip(self._out, self._shapes)]
        self._buf, self._eval = self.function.buffer()
        # (casadi's stubs declare a size argument that the Python binding does not take)
        for k, a in enumerate(self._in):
            self._buf.set_arg(k, memoryview(a))  # type: ignore[call-arg, arg-type]
        for k, a in enumerate(self._out):
            self._buf.set_res(k, memoryview(a))  # type: ignore[call-arg, arg-type]

    def call_all(self, *args: ArrayLike) -> tuple[FloatArray, ...]:
        """Evaluate and return every output (fresh arrays), in the function's output order."""
        for dst, view, a in zip(self._in, self._in_views, args):
            if type(a) is np.ndarray:  # the hot paths: skip np.ravel's overhead
                if a.ndim == 1:
                    dst[:] = a
                    continue
                if view is not None and a.shape == view.shape:
                    view[...] = a
                    continue
            dst[:] = np.ravel(a, order="F")
        self._eval()
        return tuple([v.copy() for v in self._views])

    def __call__(self, *args: ArrayLike) -> FloatArray:
        """Evaluate a single-output function; use :meth:`call_all` for several outputs."""
        if len(self._out) != 1:
            raise TypeError(f"{self.function.name()} has {len(self._out)} outputs; use .call_all()")
        return self.call_all(*args)[0]


def _build_symbolic(l1s: Sequence[float], l2s: Sequence[float]) -> SymbolicKinematics:
    n = len(l1s)
    q = ca.SX.sym("q", DOF_PER_ROBOT * n)
    u = ca.SX.sym("u", 2 + 2 * n)
    ee, body, elbow = [], [], []
    a_rows = ca.SX(n, DOF_PER_ROBOT * n)
    modes = ca.SX(DOF_PER_ROBOT * n, 2 + 2 * n)
    for i in range(n):
        x, y, phi, al, be = (q[DOF_PER_ROBOT * i + k] for k in range(DOF_PER_ROBOT))
        l1, l2 = l1s[i], l2s[i]
        c, s = ca.cos(phi), ca.sin(phi)
        bx, by = arm_xy(l1, l2, al, be)
        dx = c * bx - s * by  # x^e_i - x_i
        dy = s * bx + c * by  # y^e_i - y_i
        ee.append(ca.vertcat(x + dx, y + dy))
        body.append(ca.vertcat(bx, by))
        elbow.append(ca.vertcat(x + l1 * ca.cos(phi + al), y + l1 * ca.sin(phi + al)))
        j = DOF_PER_ROBOT * i
        a_rows[i, j] = s
        a_rows[i, j + 1] = -c
        # xi_x, xi_y (all robots), DESIGN.md §2
        modes[j : j + 3, 0] = ca.vertcat(c * dx / bx, s * dx / bx, -s / bx)
        modes[j : j + 3, 1] = ca.vertcat(c * dy / bx, s * dy / bx, c / bx)
        # xi_r_i: spin in place, arm's absolute posture fixed
        modes[j + 2, 2 + i] = 1.0
        modes[j + 3, 2 + i] = -1.0
        # xi_t_i: drive along the heading, end-effector fixed
        modes[j : j + 5, 2 + n + i] = ca.vertcat(
            -l1 * l2 * c * ca.sin(be), -l1 * l2 * s * ca.sin(be), 0.0, l2 * ca.cos(al + be), -bx
        )
    gens = ca.SX(DOF_PER_ROBOT * n, n)
    for i in range(n):
        phi = q[DOF_PER_ROBOT * i + 2]
        t_i = ca.vertcat(ca.cos(phi), ca.sin(phi))
        gens[:, i] = ca.jacobian(ee[i], q).T @ t_i
    ee_m = ca.horzcat(*ee)
    h = ca.vertcat(*[ee[i] - ee[i + 1] for i in range(n - 1)])
    return SymbolicKinematics(
        ee_positions=ca.Function("ee_positions", [q], [ee_m]),
        arm_body=ca.Function("arm_body", [q], [ca.horzcat(*body)]),
        elbows=ca.Function("elbows", [q], [ca.horzcat(*elbow)]),
        pfaffian=ca.Function("pfaffian", [q], [a_rows]),
        grasp_map=ca.Function("grasp_map", [q], [h]),
        grasp_jacobian=ca.Function("grasp_jacobian", [q], [ca.jacobian(h, q)]),
        locked_modes=ca.Function("locked_modes", [q], [modes]),
        qdot_locked=ca.Function("qdot_locked", [q, u], [ca.mtimes(modes, u)]),
        shape_generators=ca.Function("shape_generators", [q], [gens]),
    )


class _NumericKinematics:
    """:class:`NumericFunction` wrappers of every :class:`SymbolicKinematics` function (each
    built on first use: a run needs only a few of them)."""

    def __init__(self, sym: SymbolicKinematics) -> None:
        self._sym = sym

    def __getattr__(self, name: str) -> NumericFunction:
        if name.startswith("_") or name not in SymbolicKinematics.__dataclass_fields__:
            raise AttributeError(name)
        fn = NumericFunction(getattr(self._sym, name))
        setattr(self, name, fn)  # found by normal lookup from now on
        return fn

    ee_positions: NumericFunction
    arm_body: NumericFunction
    elbows: NumericFunction
    pfaffian: NumericFunction
    grasp_map: NumericFunction
    grasp_jacobian: NumericFunction
    locked_modes: NumericFunction
    qdot_locked: NumericFunction
    shape_generators: NumericFunction


class Team:
    """N >= 2 nonholonomic mobile manipulators, each a unicycle carrying a 2-link arm.

    Parameters
    ----------
    link_lengths:
        One ``(l1, l2)`` pair per robot [m], both > 0. The number of pairs is N.

    Examples
    --------
    >>> team = Team(link_lengths=[(1.0, 0.8)] * 3)
    >>> team.n_robots
    3
    """

    def __init__(self, link_lengths: Sequence[Sequence[float]] | ArrayLike) -> None:
        try:
            ll = np.asarray(link_lengths, dtype=float)
        except (TypeError, ValueError) as e:
            raise ConfigurationError(
                f"link_lengths must be a list of (l1, l2) pairs of numbers, got {link_lengths!r}"
            ) from e
        if ll.ndim != 2 or ll.shape[1] != 2:
            raise ConfigurationError(
                f"link_lengths must be a list of (l1, l2) pairs, one per robot; got shape {ll.shape}"
            )
        if ll.shape[0] < 2:
            raise ConfigurationError(
                f"a team needs at least 2 robots to grasp an object, got N = {ll.shape[0]}"
            )
        if not np.all(np.isfinite(ll)) or np.any(ll <= 0.0):
            bad = int(np.argwhere(~(np.isfinite(ll) & (ll > 0)))[0, 0])
            raise ConfigurationError(
                f"robot {bad + 1} has link lengths l1 = {ll[bad, 0]:g} m, l2 = {ll[bad, 1]:g} m; "
                "both must be finite and > 0"
            )
        self._ll = ll
        self._ll.setflags(write=False)

    # ------------------------------------------------------------------ basic properties
    @property
    def n_robots(self) -> int:
        """Number of robots N."""
        return int(self._ll.shape[0])

    @property
    def n_q(self) -> int:
        """Length of the stacked configuration, 5N."""
        return DOF_PER_ROBOT * self.n_robots

    @property
    def n_u(self) -> int:
        """Number of locked-mode inputs, 2 + 2N: (u_x, u_y, u^r_1..N, u^t_1..N)."""
        return 2 + 2 * self.n_robots

    @property
    def link_lengths(self) -> FloatArray:
        """(N, 2) array of (l1_i, l2_i) [m] (read-only)."""
        return self._ll

    @property
    def l1(self) -> FloatArray:
        """First-link lengths l1_i [m], shape (N,)."""
        return self._ll[:, 0]

    @property
    def l2(self) -> FloatArray:
        """Second-link lengths l2_i [m], shape (N,)."""
        return self._ll[:, 1]

    def __repr__(self) -> str:
        return f"Team(link_lengths={self._ll.tolist()!r})"

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Team) and np.array_equal(self._ll, other._ll)

    def __hash__(self) -> int:
        return hash(self._ll.tobytes())

    # ------------------------------------------------------------------ symbolic model
    @cached_property
    def sym(self) -> SymbolicKinematics:
        """The CasADi functions every numeric method here evaluates (built on first use)."""
        return _build_symbolic(self.l1.tolist(), self.l2.tolist())

    @cached_property
    def num(self) -> _NumericKinematics:
        """Fast numpy evaluations of :attr:`sym` (no input validation: callers pass a valid q)."""
        return _NumericKinematics(self.sym)

    # ------------------------------------------------------------------ validation
    def check_q(self, q: ArrayLike) -> FloatArray:
        """Return ``q`` as a float (5N,) array; accept (5N,) or (N, 5). Raise on bad input."""
        try:
            arr = np.asarray(q, dtype=float)
        except (TypeError, ValueError) as e:
            raise ConfigurationError(f"q must be an array of numbers, got {q!r}") from e
        if arr.shape == (self.n_robots, DOF_PER_ROBOT):
            arr = arr.reshape(-1)
        if arr.shape != (self.n_q,):
            raise ConfigurationError(
                f"q must have 5N = {self.n_q} entries [x, y, phi, alpha, beta] per robot for "
                f"N = {self.n_robots}, got shape {arr.shape}"
            )
        if not np.isfinite(arr).all():
            k = int(np.argwhere(~np.isfinite(arr))[0, 0])
            raise ConfigurationError(
                f"q has a non-finite entry {arr[k]} at index {k} (robot {k // DOF_PER_ROBOT + 1}, "
                f"coordinate {COORDINATE_NAMES[k % DOF_PER_ROBOT]})"
            )
        return arr

    def robot_slice(self, i: int) -> slice:
        """Slice of robot ``i``'s 5 coordinates in the stacked q."""
        return slice(DOF_PER_ROBOT * i, DOF_PER_ROBOT * (i + 1))

    # ------------------------------------------------------------------ numeric kinematics
    def ee_positions(self, q: ArrayLike) -> FloatArray:
        """End-effector positions p^e_i in the world frame [m], shape (N, 2)."""
        return self.num.ee_positions(self.check_q(q)).T

    def arm_body(self, q: ArrayLike) -> FloatArray:
        """(X_i, Y_i): each end-effector in its robot's body frame [m], shape (N, 2)."""
        return self.num.arm_body(self.check_q(q)).T

    def elbows(self, q: ArrayLike) -> FloatArray:
        """Elbow positions in the world frame [m], shape (N, 2)."""
        return self.num.elbows(self.check_q(q)).T

    def platforms(self, q: ArrayLike) -> FloatArray:
        """Platform centres (x_i, y_i) [m], shape (N, 2)."""
        return self.check_q(q).reshape(self.n_robots, DOF_PER_ROBOT)[:, :2].copy()

    def object_center(self, q: ArrayLike) -> FloatArray:
        """p_c, the centroid of the end-effectors [m], shape (2,)."""
        return self.ee_positions(q).mean(axis=0)

    def pfaffian(self, q: ArrayLike) -> FloatArray:
        """No-slip constraint matrix A(q), shape (N, 5N); A(q) q_dot = 0 on every admissible motion."""
        return self.num.pfaffian(self.check_q(q))

    def grasp_map(self, q: ArrayLike) -> FloatArray:
        """h(q) = [p^e_1 - p^e_2; ...; p^e_{N-1} - p^e_N] [m], shape (2N-2,)."""
        return self.num.grasp_map(self.check_q(q))

    def grasp_jacobian(self, q: ArrayLike) -> FloatArray:
        """dh/dq, shape (2N-2, 5N)."""
        return self.num.grasp_jacobian(self.check_q(q))

    def nonholonomic_basis(self, q: ArrayLike) -> FloatArray:
        """An orthonormal basis of D(q) = null(A(q)), shape (5N, 4N).

        Per robot: the platform's heading direction (cos phi, sin phi) and the three angle axes.
        """
        qq = self.check_q(q)
        n = self.n_robots
        basis = np.zeros((self.n_q, 4 * n))
        for i in range(n):
            j = DOF_PER_ROBOT * i
            phi = qq[j + 2]
            basis[j, 4 * i] = np.cos(phi)
            basis[j + 1, 4 * i] = np.sin(phi)
            basis[j + 2, 4 * i + 1] = 1.0
            basis[j + 3, 4 * i + 2] = 1.0
            basis[j + 4, 4 * i + 3] = 1.0
        return basis

    def robot_inputs(self, q: ArrayLike, qdot: ArrayLike) -> FloatArray:
        """Per-robot kinematic inputs (v_i [m/s], w_i [rad/s], alpha_dot_i, beta_dot_i [rad/s]).

        ``qdot`` must satisfy the no-slip constraint; v_i is the speed along the heading.
        Returns shape (N, 4).
        """
        qq = self.check_q(q).reshape(self.n_robots, DOF_PER_ROBOT)
        qd = np.asarray(qdot, dtype=float).reshape(self.n_robots, DOF_PER_ROBOT)
        v = qd[:, 0] * np.cos(qq[:, 2]) + qd[:, 1] * np.sin(qq[:, 2])
        return np.column_stack([v, qd[:, 2], qd[:, 3], qd[:, 4]])
