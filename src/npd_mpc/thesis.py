"""Reproduce the thesis's figures: ``python -m npd_mpc.thesis [OUT_DIR]`` (default results/thesis).

Runs the built-in scenarios of thesis Fig. 3.3 (swing) and Fig. 4.1 (a) potential field,
(b) lateral offset, (c) internal reconfiguration, plus the feasibility test of (c), writes each
run's metrics.json, trajectory.csv, snapshots.png and timeseries.png to OUT_DIR/<scenario>/, a
combined fig4_1.png, and OUT_DIR/README.md with the metrics table.
"""

from __future__ import annotations

import json
import os
import platform
import sys
from pathlib import Path
from typing import Any

from .errors import InfeasibleError
from .feasibility import feasibility_test
from .metrics import clearance_split
from .run import run_scenario
from .scenario import Scenario, load_scenario
from .simulate import SimulationResult
from .strategies.base import TravelFrame, wrap

#: (scenario, what it shows)
THESIS_RUNS = (
    ("thesis-swing", "Fig. 3.3: X_1 < 0 under u_x = 1, phi_1 swings from 0.05 rad to pi"),
    ("thesis-potential", "Fig. 4.1(a): whole-formation potential field, the formation detours"),
    ("thesis-offset", "Fig. 4.1(b): whole-formation lateral offset"),
    ("thesis-reconfiguration", "Fig. 4.1(c): internal reconfiguration, object path straight"),
)

_COLUMNS = ("success", "min_clearance", "min_obstacle_clearance", "max_grasp_error", "max_object_path_error", "min_X",
            "final_heading_error", "wall_time")


def _cell(v: object) -> str:
    if isinstance(v, float):
        return f"{v:.3g}"
    return str(v)


def _measured_t1_t2(result: SimulationResult, metrics: dict, sc: Scenario) -> str:
    """T1 (switch-off time of u^r) and T2 (then until |phi_i - theta| <= eps2) from the run,
    next to their bounds."""
    import numpy as np

    eps2 = getattr(sc.strategy, "eps2", 1e-2)
    parts = []
    for r in metrics.get("feasibility", {}).get("robots", []):
        i = r["robot"] - 1  # numbered from 1 in the report
        t1 = metrics["switch_times"][i]
        if t1 is None:
            continue
        theta = TravelFrame.of(sc.command_velocity()).theta
        phi = np.abs(wrap(result.q[:, 5 * i + 2] - theta))
        after = np.flatnonzero((result.t >= t1) & (phi <= eps2))
        t2 = float(result.t[after[0]] - t1) if after.size else float("inf")
        parts.append(f"robot {i + 1}: T1 = {t1:.2f} s (bound {r['T1_bar']:.2f} s, switch checked "
                     f"every control period), T2 = {t2:.2f} s (bound {r['T2_bar']:.2f} s)")
    return "; ".join(parts) or "no robot moved"


def reproduce(out_dir: str | Path = "results/thesis") -> Path:
    """Run every thesis scenario into ``out_dir``; returns the README path."""
    from . import plots

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows: list[tuple[str, str, dict]] = []
    panels: dict[str, tuple[SimulationResult, Scenario, Any]] = {}
    for name, what in THESIS_RUNS:
        sc = load_scenario(name)
        outcome = run_scenario(sc, out_dir=out / name, figures=True)
        world = sc.build_world()
        if outcome.result is None:
            raise InfeasibleError(f"{name}: {outcome.metrics['reason']}")
        obst, _ = clearance_split(outcome.result, world)
        outcome.metrics["min_obstacle_clearance"] = float(obst.min()) if obst.size else None
        rows.append((name, what, outcome.metrics))
        panels[name] = (outcome.result, sc, world)
        print("\n".join(outcome.summary_lines()))
    plots.figure_panels(
        [(f"({tag}) {name}", *panels[name]) for tag, name in
         (("a", "thesis-potential"), ("b", "thesis-offset"), ("c", "thesis-reconfiguration"))],
        out / "fig4_1.png")
    rec = load_scenario("thesis-reconfiguration")
    feas = feasibility_test(rec)
    measured = _measured_t1_t2(panels["thesis-reconfiguration"][0], rows[-1][2], rec)
    (out / "feasibility-thesis-reconfiguration.json").write_text(
        json.dumps(feas.to_dict(), indent=2) + "\n")
    lines = [
        "# Thesis figures, reproduced",
        "",
        "Regenerate with `python -m npd_mpc.thesis results/thesis` (or one run with",
        "`npd-mpc run thesis-reconfiguration --out results/thesis/thesis-reconfiguration`).",
        "`fig4_1.png` stacks the snapshots of (a) potential field, (b) lateral offset and",
        "(c) internal reconfiguration; every directory holds `snapshots.png`, `timeseries.png`",
        "(phi_i, Y_i, commanded velocity, clearance, grasp error), `metrics.json`,",
        "`trajectory.csv` and the `scenario.toml` it ran.",
        "",
        "| scenario | shows | " + " | ".join(_COLUMNS) + " |",
        "|---|---|" + "---|" * len(_COLUMNS),
    ]
    for name, what, m in rows:
        lines.append(f"| {name} | {what} | " + " | ".join(_cell(m.get(c)) for c in _COLUMNS)
                     + " |")
    lines += [
        "",
        "Lengths in m, times in s. `min_clearance` is over all bodies and all times (platform",
        "pairs included), `min_obstacle_clearance` over body-obstacle pairs only (inf: no",
        "obstacle); `max_object_path_error` is the end-effectors' centroid's distance from",
        "the commanded straight line (the whole-formation strategies leave it on purpose).",
        "",
        f"Feasibility test of thesis-reconfiguration: {feas.reason}"
        f" (`feasibility-thesis-reconfiguration.json`). Simulated: {measured}.",
        "",
        f"Wall times measured on {platform.processor() or platform.machine()} "
        f"({os.cpu_count()} CPUs), Python {sys.version.split()[0]}.",
        "",
    ]
    readme = out / "README.md"
    readme.write_text("\n".join(lines))
    return readme


if __name__ == "__main__":  # pragma: no cover
    print(reproduce(sys.argv[1] if len(sys.argv) > 1 else "results/thesis"))
