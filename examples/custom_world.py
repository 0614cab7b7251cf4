"""A custom world in Python: four robots, a box, a cylinder and a triangle mesh, no scenario file.

    python examples/custom_world.py                 # 12 s, reconfiguration and offset
    python examples/custom_world.py --duration 3 --figure out/custom.png

Shows the pieces a scenario file builds for you: the team (link lengths), its collision geometry,
the obstacles (a mesh given as arrays: no trimesh needed), the world's clearances and their
gradients, a strategy's controller, the closed-loop simulation and a figure on your own axes.
"""

from __future__ import annotations

import argparse

import numpy as np

import npd_mpc as npd
from npd_mpc.geometry import RobotGeometry
from npd_mpc.strategies.offset import OffsetController
from npd_mpc.strategies.reconfiguration import ReconfigurationController


def pyramid(center: tuple[float, float], half: float, height: float) -> npd.MeshObstacle:
    """A square pyramid as a triangle mesh (a convex, truly 3-D obstacle)."""
    base = [(-half, -half, 0.0), (half, -half, 0.0), (half, half, 0.0), (-half, half, 0.0)]
    vertices = np.array([*base, (0.0, 0.0, height)])
    faces = np.array([(0, 2, 1), (0, 3, 2), (0, 1, 4), (1, 2, 4), (2, 3, 4), (3, 0, 4)])
    return npd.MeshObstacle.placed(vertices, faces, center=center)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=12.0, help="[s]")
    p.add_argument("--figure", default=None, help="write the snapshots of both runs here (PNG)")
    args = p.parse_args(argv)

    team = npd.Team(link_lengths=[(1.0, 0.8), (1.0, 0.8), (0.9, 0.7), (0.9, 0.7)])
    # four robots round the object, arms forward (X_i > 0), all heading +x
    q0 = np.array([[-1.55, 0.75, 0.0, 0.6, -1.0], [-1.55, -0.75, 0.0, -0.6, 1.0],
                   [-2.35, 0.35, 0.0, 0.5, -0.9], [-2.35, -0.35, 0.0, -0.5, 0.9]])
    geometry = npd.TeamGeometry.uniform(4, RobotGeometry(platform_radius=0.3))
    obstacles = [
        npd.BoxObstacle(center=(6.0, 2.0), size=(1.0, 0.6), yaw=0.3, height=1.0),
        npd.CylinderObstacle(center=(9.0, -2.2), radius=0.3, height=1.0),
        pyramid((4.0, 1.0), 0.2, 0.15),  # low, in robot 0's path: only platforms can hit it
    ]
    world = npd.World(team, geometry, obstacles)
    c = world.clearances(q0.ravel(), gradients=True, cutoff=10.0)
    k = c.argmin()
    other = f"robot {c.other[k]}'s platform" if c.is_robot_pair[k] else f"obstacle {c.other[k]}"
    print(f"closest pair at q0: the {c.kind[k]} of robot {c.robot[k]} and {other}, "
          f"{c.distance[k]:.3f} m; |d distance / dq| = {np.linalg.norm(c.grad_q[k]):.3f}")
    obstacle_rows = ~c.is_robot_pair
    j = int(np.argmin(np.where(obstacle_rows, c.distance, np.inf)))
    print(f"closest obstacle: {c.other[j]} ({type(obstacles[c.other[j]]).__name__}), "
          f"{c.distance[j]:.3f} m from the {c.kind[j]} of robot {c.robot[j]}")

    v = np.array([1.0, 0.0])
    runs = {
        "reconfiguration": ReconfigurationController(team, world, v, args.duration),
        "offset": OffsetController(team, world, v, args.duration),
    }
    results = {}
    for name, ctrl in runs.items():
        try:
            res = npd.simulate(team, q0, ctrl, args.duration, world=world, clearance="minimum")
        except npd.InfeasibleError as e:  # the strategy found no admissible plan
            print(f"{name}: infeasible: {e}")
            continue
        results[name] = res
        print(f"{name}: {res.status}, min clearance {res.min_clearance:.3f} m, "
              f"max grasp error {res.grasp_error.max():.1e} m")
    if args.figure:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        from npd_mpc.plots import draw_snapshots

        sc = _scenario_for_plots(team, q0, v, args.duration)
        fig, axes = plt.subplots(len(results), 1, figsize=(11, 3.5 * len(results)),
                                 squeeze=False)
        axes = axes[:, 0]
        for ax, (name, res) in zip(axes, results.items()):
            draw_snapshots(ax, res, sc, world, count=6)
            ax.set_title(name)
        fig.tight_layout()
        fig.savefig(args.figure, dpi=100)
        print(f"wrote {args.figure}")
    return 0 if len(results) == len(runs) and all(r.status == "completed"
                                                  for r in results.values()) else 1


def _scenario_for_plots(team: npd.Team, q0: np.ndarray, v: np.ndarray, duration: float
                        ) -> npd.Scenario:
    """The drawing code reads body sizes from a scenario: the same team as a Scenario."""
    return npd.Scenario.model_validate({
        "name": "custom-world", "duration": duration,
        "team": {"link_lengths": [list(map(float, p)) for p in zip(team.l1, team.l2)],
                 "q0": q0.tolist(), "platform_radius": 0.3},
        "command": {"velocity": v.tolist()},
    })


if __name__ == "__main__":
    raise SystemExit(main())
