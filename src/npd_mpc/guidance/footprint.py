"""The formation's footprint around the object centre p_c over a range of travel headings.

Under the locked modes the object translates without rotating: every end-effector keeps its
world-frame offset ``c_i = p^e_i - p_c``, and each robot turns rigidly about its end-effector as its
platform heading follows the travel heading psi (thesis swing, DESIGN.md §2): ``phi_i = psi`` for an
arm in front of the platform (``X_i > 0``), ``psi + pi`` for one behind it (``X_i < 0``). The arm
joints do not change, so robot i's bodies at heading psi are its bodies at ``q`` turned about
``p^e_i`` by ``phi_i(psi) - phi_i(q)``; the object does not turn.

Per body the footprint keeps the convex hull of its core at sampled headings of
``[psi_0 - spread, psi_0 + spread]`` plus its rounding radius; the samples are dense enough that
the arcs between them bulge out by at most ``heading_tolerance`` (the chord sagitta), which is
added to the radius, so the hull covers the body at every heading of the range. Heights are kept
per body (:class:`BodyFootprint`): which bodies an obstacle can touch is decided in
:mod:`.cspace`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import shapely
from numpy.typing import NDArray

from ..geometry import World
from ..team import DOF_PER_ROBOT, Team

FloatArray = NDArray[np.float64]

__all__ = ["BodyFootprint", "Footprint", "posture_key"]


@dataclass(frozen=True)
class BodyFootprint:
    """One body over the heading range, relative to p_c.

    ``points`` (M, 2) [m]: the vertices of the convex hull of the core at every sampled heading
    (that hull plus ``radius`` [m] covers the body's footprint at every heading of the range); ``z0``, ``z1`` [m]
    its vertical extent and ``ball`` [m] its ball radius (capsule links), as in the rounded prisms
    of :mod:`npd_mpc.geometry.analytic`.
    """

    kind: str
    robot: int
    points: FloatArray
    radius: float
    z0: float
    z1: float
    ball: float


@dataclass(frozen=True)
class Footprint:
    """The formation's bodies (``world.bodies`` order) over headings ``heading`` +- ``spread``."""

    bodies: tuple[BodyFootprint, ...]
    heading: float  # [rad] centre of the range
    spread: float  # [rad] half-width of the range (pi: every heading)
    headings: FloatArray  # [rad] the sampled travel headings

    @classmethod
    def build(
        cls,
        team: Team,
        world: World,
        q: FloatArray,
        heading: float,
        spread: float,
        tolerance: float = 0.005,
    ) -> Footprint:
        """Footprint of the formation at configuration ``q`` (5N,) for travel headings
        ``heading +- spread`` [rad]; ``tolerance`` [m] bounds the sampling's sagitta."""
        ee = np.asarray(team.num.ee_positions(q), dtype=float).T  # (N, 2)
        arm = np.asarray(team.num.arm_body(q), dtype=float).T  # (N, 2)
        pc = ee.mean(axis=0)
        phi = q[2::DOF_PER_ROBOT]
        settled = np.where(arm[:, 0] < 0.0, math.pi, 0.0)  # phi_i - psi once settled
        prisms = world.body_prisms(q)
        rel = []  # per body: core relative to its end-effector (robots) or to p_c (object)
        reach = 0.0
        for (kind, i), (core, _, _, _, _) in zip(world.bodies, prisms):
            c = np.asarray(core, dtype=float).reshape(-1, 2)
            c = c - (pc if kind == "object" else ee[i])
            rel.append(c)
            if kind != "object":
                reach = max(reach, float(np.hypot(c[:, 0], c[:, 1]).max()))
        spread = min(max(float(spread), 0.0), math.pi)
        if spread == 0.0 or reach == 0.0:
            psis = np.array([heading])
            step = 0.0
        else:
            max_step = 2.0 * math.acos(max(-1.0, 1.0 - tolerance / reach))
            if spread >= math.pi:  # every heading: a periodic grid
                k = max(3, math.ceil(2.0 * math.pi / max_step))
                psis = heading - math.pi + 2.0 * math.pi * np.arange(k) / k
                step = 2.0 * math.pi / k
            else:
                k = max(2, math.ceil(2.0 * spread / max_step) + 1)
                psis = heading + np.linspace(-spread, spread, k)
                step = 2.0 * spread / (k - 1)
        cos_h = math.cos(0.5 * step)
        bodies = []
        for (kind, i), (_, r2, z0, z1, ball), c in zip(world.bodies, prisms, rel):
            if kind == "object":
                pts, sag = c, 0.0
            else:
                delta = psis + settled[i] - phi[i]  # (K,) turn of robot i about its end-effector
                cs, sn = np.cos(delta), np.sin(delta)
                x = cs[:, None] * c[None, :, 0] - sn[:, None] * c[None, :, 1]
                y = sn[:, None] * c[None, :, 0] + cs[:, None] * c[None, :, 1]
                pts = np.stack([x.ravel(), y.ravel()], axis=1) + (ee[i] - pc)
                rho = float(np.hypot(c[:, 0], c[:, 1]).max())
                sag = rho * (1.0 - cos_h) if len(psis) > 1 else 0.0
            bodies.append(BodyFootprint(kind, int(i), pts, float(r2) + sag, float(z0), float(z1),
                                        float(ball)))
        # keep only the hull vertices of each body's points (the dilation sums them with every
        # obstacle vertex)
        counts = [len(b.points) for b in bodies]
        hulls = shapely.convex_hull(shapely.multipoints(
            np.concatenate([b.points for b in bodies]),
            indices=np.repeat(np.arange(len(bodies)), counts)))
        bodies = [dataclasses.replace(b, points=np.unique(shapely.get_coordinates(h), axis=0))
                  for b, h in zip(bodies, hulls)]
        return cls(tuple(bodies), float(heading), spread, psis)


def posture_key(team: Team, q: FloatArray) -> FloatArray:
    """What the footprint depends on besides the heading: the end-effector offsets from p_c
    (N, 2) [m] and the joint angles (alpha_i, beta_i) (N, 2) [rad], flattened."""
    ee = np.asarray(team.num.ee_positions(q), dtype=float).T
    joints = q.reshape(-1, DOF_PER_ROBOT)[:, 3:5]
    return np.concatenate([(ee - ee.mean(axis=0)).ravel(), joints.ravel()])
