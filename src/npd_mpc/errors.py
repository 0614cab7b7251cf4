"""One exception tree for npd_mpc.

Every error the package raises on purpose derives from :class:`NpdMpcError`, and each also
subclasses the built-in exception a caller would naturally catch (``ValueError`` for bad input,
``RuntimeError`` for a failed computation). Messages say what was wrong and how to fix it.
"""

from __future__ import annotations


class NpdMpcError(Exception):
    """Base class of every error raised by npd_mpc."""


class ConfigurationError(NpdMpcError, ValueError):
    """A team, a configuration vector or a parameter is malformed (wrong shape, NaN, bad sign)."""


class SingularityError(NpdMpcError, ArithmeticError):
    """The locked modes xi_x, xi_y are singular because an arm's body-frame X_i is (near) zero.

    Attributes
    ----------
    robot:
        0-based index of the offending robot (the message numbers robots from 1, as the thesis
        and every user-facing output do).
    X:
        Its body-frame arm coordinate X_i [m].
    """

    def __init__(self, robot: int, X: float, tol: float) -> None:
        self.robot = robot
        self.X = X
        self.tol = tol
        super().__init__(
            f"robot {robot + 1} has X_{robot + 1} = {X:.3e} m, within {tol:.1e} m of the "
            "singularity X = 0 of the xi_x/xi_y modes; keep the end-effector in front of the "
            "platform (X_i > 0), e.g. with the xi_r / xi_t modes, before commanding u_x, u_y"
        )


class GeometryError(NpdMpcError, ValueError):
    """A body or obstacle is degenerate (non-positive size, non-convex polygon, NaN position)."""


class ScenarioError(NpdMpcError, ValueError):
    """A scenario file cannot be read or fails validation. The message is one line."""


class InfeasibleError(NpdMpcError, RuntimeError):
    """A requested plan or reconfiguration does not exist (e.g. no admissible Y_i^d)."""


class SolverError(NpdMpcError, RuntimeError):
    """A numerical solver failed in a way the caller asked to be told about."""


class OutputError(NpdMpcError, OSError):
    """An output file or folder cannot be written (a file in the way, read-only, disk full,
    a name too long). The message is one line naming the path and how to fix it."""


class BatchError(NpdMpcError, RuntimeError):
    """A batch cannot start or go on: its folder is held by another batch, holds a different
    batch, its store is not a batch store, or the worker pool broke. The message is one line."""
