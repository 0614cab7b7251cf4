"""Speed of the core: decompose(), one simulator step, and a 20 s closed-loop simulation.

Run:  python benchmarks/bench_core.py

Reports, for N = 3 and N = 12: microseconds per ``decompose`` call (locked + shape modes; and
with the quotient basis too), microseconds per simulator step (RK4 on the full 5N model, dt = 0.01
s, constant inputs, grasp error and X_i recorded), and the real-time factor of a 20 s simulation.
Aims (issue #2): decompose for N = 3 under 50 us; a 20 s simulation in well under a second.
"""

from __future__ import annotations

import os
import platform
import timeit

import numpy as np

from npd_mpc import ConstantInput, Team, decompose, simulate


def _team_and_q(n: int) -> tuple[Team, np.ndarray]:
    team = Team([(1.0, 0.8)] * n)
    q = np.zeros((n, 5))
    ang = 2 * np.pi * np.arange(n) / n
    q[:, 0], q[:, 1] = -1.8 + np.cos(ang), np.sin(ang)
    q[:, 2] = 0.05 * np.arange(n)
    q[:, 3], q[:, 4] = 0.6, -1.0
    return team, q.reshape(-1)


def _best_us(stmt, number: int) -> float:
    return min(timeit.repeat(stmt, number=number, repeat=5)) / number * 1e6


def main() -> None:
    print(
        f"machine: {platform.machine()} {platform.processor() or ''} cores={os.cpu_count()} "
        f"python={platform.python_version()} numpy={np.__version__}"
    )
    print(
        f"{'N':>3} {'decompose [us]':>15} {'+quotient [us]':>15} {'sim step [us]':>14} "
        f"{'20 s sim [s]':>13} {'real-time x':>12}"
    )
    for n in (3, 12):
        team, q = _team_and_q(n)
        decompose(team, q)  # build the CasADi functions once
        t_dec = _best_us(lambda t=team, x=q: decompose(t, x), 2000)
        t_quo = _best_us(lambda t=team, x=q: decompose(t, x).xi_c, 2000)
        u = np.r_[1.0, 0.0, 0.05 * np.ones(n), np.zeros(n)]
        ctrl = ConstantInput(u)
        simulate(team, q, ctrl, 0.1)  # warm-up
        walls = [simulate(team, q, ctrl, 20.0, dt=0.01).wall_time for _ in range(3)]
        wall = min(walls)
        print(
            f"{n:>3} {t_dec:>15.1f} {t_quo:>15.1f} {wall / 2000 * 1e6:>14.1f} "
            f"{wall:>13.3f} {20.0 / wall:>12.0f}"
        )


if __name__ == "__main__":
    main()
