"""Homotopy classes of routes: winding about a point inside every C-obstacle, left / right of
the blocking ones, and the barrier rays that force a search to one side.

Two routes with the same end points are homotopic in the free plane exactly when they wind the
same way about every C-obstacle component; with a reference point inside each component, the
total angle ``theta`` a route sweeps about it differs between classes by whole turns. For a
component the straight segment crosses (a *blocker*) the reference point lies on the segment, and
``floor(theta / 2 pi)`` is -1 for a route that passes left of it (travelling along the segment)
and 0 for one that passes right; for the others the class is the number of turns relative to the
straight segment. To find the shortest route left of a blocker, the search forbids the edges
that cross the ray from its reference point to the right (perpendicular to the segment), and
vice versa.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .graph import crosses_ray
from .route import RouteKind

FloatArray = NDArray[np.float64]

__all__ = ["Frame", "barrier_mask", "names", "wrap"]


def wrap(a: Any) -> Any:
    """Angle(s) wrapped to [-pi, pi) [rad]."""
    return (np.asarray(a) + math.pi) % (2.0 * math.pi) - math.pi


def names(owners: tuple[int, ...]) -> str:
    """``"obstacle 3"`` or ``"obstacles 3+5"`` (0-based indices of the world's obstacles)."""
    if len(owners) == 1:
        return f"obstacle {owners[0]}"
    return "obstacles " + "+".join(str(o) for o in owners)


@dataclass
class Frame:
    """What routes are classified by: a reference point inside every component (``refs``, on
    the straight segment for the blocking ones), which components block (``blockers``, nearest
    first) and the obstacles in each component (``owners``)."""

    refs: FloatArray
    blocking: NDArray[np.bool_]
    blockers: list[int]
    owners: list[tuple[int, ...]]

    def sides(self, poly: FloatArray) -> list[str]:
        """The side ("left", "right", "around") of the polyline for every blocker."""
        sig = self.classify(poly)[0]
        return ["left" if sig[k] == -1 else "right" if sig[k] == 0 else "around"
                for k in self.blockers]

    def classify(self, poly: FloatArray) -> tuple[tuple[int, ...], str, RouteKind]:
        """(signature, label, kind) of a polyline (M, 2): its winding class about every
        reference point (module docstring), a label naming its side of every blocker, and
        ``"direct"`` for the straight segment when nothing blocks it."""
        if not len(self.refs):
            kind: RouteKind = "direct" if len(poly) == 2 else "detour"
            return (), kind, kind
        rel = poly[None, :, :] - self.refs[:, None, :]
        ang = np.arctan2(rel[..., 1], rel[..., 0])
        theta = wrap(np.diff(ang, axis=1)).sum(axis=1)
        base = wrap(ang[:, -1] - ang[:, 0])
        cls = np.where(self.blocking, np.floor(theta / (2 * math.pi)),
                       np.round((theta - base) / (2 * math.pi))).astype(int)
        sig = tuple(cls.tolist())
        if not self.blockers:  # "direct": the straight segment itself
            kind = "direct" if len(poly) == 2 else "detour"
            return sig, kind, kind
        sides = ["left" if cls[k] == -1 else "right" if cls[k] == 0 else "around"
                 for k in self.blockers]
        label = ", ".join(f"{side} of {names(self.owners[k])}"
                          for side, k in zip(sides, self.blockers))
        return sig, label, "detour"


def barrier_mask(a: FloatArray, b: FloatArray, frame: Frame, start: FloatArray,
                 target: FloatArray, blocker: int, side: str) -> NDArray[np.bool_]:
    """(E,) The edges a -> b (E, 2) a route on ``side`` ("left" / "right") of component
    ``blocker`` may use: those that do not cross the barrier ray from its reference point to the
    other side (perpendicular to the straight segment start -> target)."""
    d = target - start
    d = d / max(float(np.hypot(*d)), 1e-300)
    left = np.array([-d[1], d[0]])
    return ~crosses_ray(a, b, frame.refs[blocker], -left if side == "left" else left)
