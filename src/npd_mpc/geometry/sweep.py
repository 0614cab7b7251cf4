"""Swept clearances of a rigidly translating formation as a function of a lateral shift.

The whole-formation offset strategy asks, for many lateral shifts ``s`` of the same formation,
whether every body keeps a margin from every obstacle while the formation translates straight
for the rest of the run. Relative to one obstacle, a body sweeps a rounded prism (its core's
convex hull with the translate, :func:`~.analytic.swept_core`), and shifting the formation by
``s n`` shifts that prism rigidly. So, per (body, obstacle) pair:

- the swept core is built once (not once per shift);
- its distance to the obstacle is a **convex** function of ``s`` (the signed distance of two
  convex sets under translation along a line; the vertical gap is unchanged), so the shifts at
  which the pair is closer than a margin form one open interval;
- the bounding circles give that interval's superset in closed form (:meth:`LateralSweep.window`),
  so pairs that never come near are never measured.

:class:`LateralSweep` holds those per-pair data; the search over shifts lives with the strategy
(:func:`npd_mpc.strategies.offset.plan_offset`). Lengths in metres, times in seconds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from .analytic import prism_distance, swept_core
from .bounds import bounds

__all__ = ["LateralSweep", "SweptPair"]


@dataclass(frozen=True)
class SweptPair:
    """One (body, obstacle) pair of a :class:`LateralSweep` (prisms as in :mod:`.analytic`)."""

    body: int
    obstacle: int
    swept: tuple  # (core, r2, z0, z1, s3) of the body's swept set at shift 0
    prism: tuple  # the obstacle's prism at the sweep's start time
    centre: complex  # swept core's bounding-circle centre minus the obstacle's [m]
    reach: float  # sum of the bounding radii and balls [m]
    vertical: float  # vertical gap minus balls [m] (the pair's distance is never below it)


class LateralSweep:
    """Exact swept clearance of every (body, obstacle) pair of ``world`` while the formation at
    ``q`` translates with ``velocity`` [m/s] for ``duration`` [s] from ``t0`` [s] (obstacles with
    their own velocities), shifted sideways by ``s * normal`` [m].

    :meth:`distance` at shift 0 equals :meth:`World.swept_clearances
    <npd_mpc.geometry.World.swept_clearances>` for the same straight motion; ``bodies`` (boolean
    mask over ``world.bodies``) restricts the pairs.
    """

    def __init__(self, world: object, q: ArrayLike, velocity: ArrayLike, duration: float,
                 normal: ArrayLike, t0: float = 0.0, bodies: ArrayLike | None = None) -> None:
        from .world import World

        assert isinstance(world, World)
        v = np.asarray(velocity, dtype=float).reshape(2)
        nrm = np.asarray(normal, dtype=float).reshape(2)
        self.normal = (float(nrm[0]), float(nrm[1]))
        shapes = world.body_prisms(q)
        obstacles = world.obstacle_prisms(t0)
        mask = np.ones(len(shapes), dtype=bool) if bodies is None else np.asarray(bodies, bool)
        obs_bounds = bounds(obstacles)
        pairs: list[SweptPair] = []
        for o, (prism, ob) in enumerate(zip(obstacles, obs_bounds)):
            vel = world.obstacles[o].velocity
            dx, dy = (float(v[0]) - vel[0]) * duration, (float(v[1]) - vel[1]) * duration
            for b in np.flatnonzero(mask).tolist():
                core, r2, z0, z1, s3 = shapes[b]
                swept = (swept_core(core, 0.0, 0.0, dx, dy), r2, z0, z1, s3)
                bb = bounds([swept])[0]
                gap = max(ob[3] - bb[4], bb[3] - ob[4])
                pairs.append(SweptPair(b, o, swept, prism, complex(bb[0] - ob[0], bb[1] - ob[1]),
                                       bb[2] + ob[2] + bb[5] + ob[5], gap - bb[5] - ob[5]))
        #: every (body, obstacle) pair, obstacle-major
        self.pairs = pairs

    def distance(self, pair: int, s: float) -> float:
        """Exact minimum signed distance [m] of pair ``pair`` over the motion at shift ``s`` [m]."""
        p = self.pairs[pair]
        core, r2, z0, z1, s3 = p.swept
        ox, oy = s * self.normal[0], s * self.normal[1]
        moved = [(x + ox, y + oy) for x, y in core]
        return prism_distance(moved, r2, z0, z1, s3, *p.prism)[0]

    def window(self, pair: int, margin: float) -> tuple[float, float] | None:
        """Open interval of shifts [m] outside which pair ``pair`` certainly keeps ``margin`` [m]
        (its bounding-circle bound is at least ``margin`` there); None if it does for every
        shift."""
        p = self.pairs[pair]
        if p.vertical >= margin:
            return None
        reach = p.reach + margin + 1e-9
        w = p.centre
        nx, ny = self.normal
        along_n = w.real * nx + w.imag * ny
        across = -w.real * ny + w.imag * nx
        disc = reach * reach - across * across
        if disc <= 0.0:
            return None
        half = math.sqrt(disc)
        return (-along_n - half, -along_n + half)
