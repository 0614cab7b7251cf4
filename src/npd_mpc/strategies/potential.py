"""Whole-formation potential field (thesis 4.1): u_v = u - (dpsi/dp_c)^T.

psi(q) = sum_k f(d_k) over the (body, obstacle) pairs whose heights overlap (a low obstacle only
counts for the platforms), with the clearance d_k [m] from the geometry layer and

    f(d) = gain (D - d)^2 / (d - m)   for m < d < D,   0 for d >= D          (D = influence)

f is C^1, >= 0, grows without bound as d -> m (the margin) and its slope |f'(d)| grows with f, so
for every level M the set psi <= M keeps every d > m (no collision), and above the level where
|f'| >= 1 the field beats the command. The gradient is taken along the locked modes that the
inputs drive: g = sum_k f'(d_k) (dd_k/dq) [xi_x, xi_y] (2,), so d psi/dt = g . u_v exactly and,
with u_v = u - g, d psi/dt <= -|g|^2 + |g||u| <= 0 whenever |g| >= |u| (the thesis's argument).
|g| is capped at ``max_push * |u|`` (>= |u|, which keeps the inequality) so one control period
cannot fling the formation.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ..geometry import World
from ..simulate import Controller
from ..team import FloatArray, Team

_HORIZONTAL = 0.5  # |n_xy| above which a pair's normal counts as horizontal (heights overlap)


def potential_terms(d: FloatArray, margin: float, influence: float, gain: float
                    ) -> tuple[FloatArray, FloatArray]:
    """f(d) and f'(d) of the module docstring, elementwise; d <= margin maps to a huge value."""
    dd = np.maximum(np.asarray(d, dtype=float), margin + 1e-6)
    gap = np.maximum(influence - dd, 0.0)
    den = dd - margin
    f = gain * gap**2 / den
    fp = -gain * gap * (influence + dd - 2.0 * margin) / den**2
    return f, fp


class PotentialController(Controller):
    """Whole-formation potential field; with no obstacle in range it drives u = velocity."""

    name = "potential"

    def __init__(self, team: Team, world: World | None, velocity: ArrayLike, *,
                 margin: float = 0.05, influence: float = 1.0, gain: float = 1.0,
                 max_push: float = 3.0) -> None:
        self.team, self.world = team, world
        self.velocity = np.asarray(velocity, dtype=float)
        self.margin, self.influence, self.gain = margin, influence, gain
        self.max_push = max(1.0, max_push)
        self._psi = 0.0
        self._push = np.zeros(2)

    def field(self, t: float, q: FloatArray) -> tuple[float, FloatArray]:
        """psi(q) and its gradient g along (u_x, u_y) at time t."""
        if self.world is None or not self.world.obstacles:
            return 0.0, np.zeros(2)
        c = self.world.clearances(q, t, cutoff=self.influence, gradients=True,
                                  platform_pairs=False)
        keep = np.hypot(c.normal[:, 0], c.normal[:, 1]) > _HORIZONTAL
        if not np.any(keep):
            return 0.0, np.zeros(2)
        f, fp = potential_terms(c.distance[keep], self.margin, self.influence, self.gain)
        modes = np.asarray(self.team.num.locked_modes(q))[:, :2]  # (5N, 2): xi_x, xi_y
        assert c.grad_q is not None
        sens = c.grad_q[keep] @ modes  # (P, 2): d(d_k)/d(u_x, u_y) per unit time
        return float(f.sum()), fp @ sens

    def __call__(self, t: float, q: FloatArray) -> FloatArray:
        psi, g = self.field(t, q)
        cap = self.max_push * float(np.hypot(*self.velocity))
        norm = float(np.hypot(*g))
        if norm > cap > 0.0:
            g = g * (cap / norm)
        self._psi, self._push = psi, g
        u = np.zeros(self.team.n_u)
        u[:2] = self.velocity - g
        return u

    def info(self) -> dict[str, Any]:
        return {"psi": self._psi if math.isfinite(self._psi) else None}
