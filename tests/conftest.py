"""Shared test configuration: deterministic hypothesis runs and small team factories."""

from __future__ import annotations

import os

import numpy as np
from hypothesis import HealthCheck, settings

# Deterministic property tests in CI and locally (same examples every run); the budget stays small
# so the whole suite runs in a few minutes on 2 cores.
settings.register_profile(
    "npd",
    derandomize=True,
    deadline=None,
    max_examples=40,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "npd"))


def random_configuration(
    rng: np.random.Generator, link_lengths: np.ndarray, min_abs_x: float = 0.1
) -> np.ndarray:
    """A random q (5N,) whose arms all have |X_i| >= ``min_abs_x`` [m] (away from the singularity).

    Positions are uniform in [-3, 3] m, angles uniform in [-pi, pi]; arms are re-drawn until
    |X_i| is large enough.
    """
    n = link_lengths.shape[0]
    q = np.empty((n, 5))
    for i in range(n):
        l1, l2 = link_lengths[i]
        while True:
            al, be = rng.uniform(-np.pi, np.pi, 2)
            if abs(l1 * np.cos(al) + l2 * np.cos(al + be)) >= min_abs_x:
                break
        q[i] = [*rng.uniform(-3, 3, 2), rng.uniform(-np.pi, np.pi), al, be]
    return q.reshape(-1)
