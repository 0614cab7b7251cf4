"""The result of a clearance query: per-pair arrays (see :class:`Clearances`)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

#: Body kinds, in the order of :attr:`World.bodies` for each robot.
KINDS = ("platform", "link1", "link2", "object")


@dataclass
class Clearances:
    """Signed distances over body pairs (arrays of length P, one entry per pair).

    Attributes
    ----------
    distance:
        Signed distance [m]; negative = penetration depth.
    kind:
        Body kind of the robot side: ``"platform"``, ``"link1"``, ``"link2"`` or ``"object"``.
    robot:
        Robot index of the body (-1 for the object).
    other:
        Obstacle index, or the other robot's index for platform pairs.
    is_robot_pair:
        True for platform-platform pairs.
    p_body, p_other:
        Witness points (P, 3) [m] on the body and on the other; ``p_body - p_other = distance *
        normal``.
    normal:
        Unit normal (P, 3) pointing from the other to the body (moving the body along it increases
        the distance).
    grad_q:
        d(distance)/dq, (P, 5N), or None if gradients were not requested.
    grad_z:
        d(distance)/dz, (P, 2+3N) (from :meth:`World.clearances_z`), else None.
    """

    distance: FloatArray
    kind: NDArray[np.str_]
    robot: NDArray[np.int_]
    other: NDArray[np.int_]
    is_robot_pair: NDArray[np.bool_]
    p_body: FloatArray
    p_other: FloatArray
    normal: FloatArray
    grad_q: FloatArray | None = None
    grad_z: FloatArray | None = None

    def __len__(self) -> int:
        return int(self.distance.shape[0])

    @property
    def min(self) -> float:
        """Smallest signed distance [m] (inf if there is no pair)."""
        return float(self.distance.min()) if len(self) else math.inf

    def argmin(self) -> int:
        """Index of the closest pair; raises ValueError if there is no pair."""
        if not len(self):
            raise ValueError("no pairs: nothing within the cut-off (min is inf)")
        return int(np.argmin(self.distance))
