"""Results as pandas DataFrames, and :func:`compare` (strategies side by side).

Needs pandas (the ``batch`` extra); without it each function raises a one-line
:class:`~npd_mpc.errors.ConfigurationError` naming the extra. Units as everywhere: m, rad, s.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .extras import require
from .team import COORDINATE_NAMES

if TYPE_CHECKING:  # pragma: no cover
    import pandas as pd

    from .run import RunOutcome
    from .scenario import Scenario
    from .simulate import SimulationResult

__all__ = ["compare", "outcome_frame", "simulation_frame"]


def simulation_frame(result: SimulationResult) -> pd.DataFrame:
    """One row per recorded step: ``t`` [s], ``x1, y1, phi1, alpha1, beta1, ...`` (the state),
    ``ux, uy, ur1..urN, ut1..utN`` (the input applied from that step on), ``grasp_error`` [m],
    ``X1..XN`` [m] (the arms' body-frame X_i) and ``clearance`` [m] (when a world was given; NaN
    at steps the ``"minimum"`` clearance mode skipped)."""
    pd = require("pandas", "batch", "SimulationResult.to_dataframe()")
    n = result.team.n_robots
    cols: dict[str, Any] = {"t": result.t}
    for i in range(n):
        for k, c in enumerate(COORDINATE_NAMES):
            cols[f"{c}{i + 1}"] = result.q[:, 5 * i + k]
    names = ["ux", "uy"] + [f"ur{i + 1}" for i in range(n)] + [f"ut{i + 1}" for i in range(n)]
    for j, c in enumerate(names):
        cols[c] = result.u[:, j]
    cols["grasp_error"] = result.grasp_error
    for i in range(n):
        cols[f"X{i + 1}"] = np.asarray(result.X)[:, i]
    if result.clearance is not None:
        cols["clearance"] = result.clearance
    return pd.DataFrame(cols)


def outcome_frame(outcomes: RunOutcome | Iterable[RunOutcome]) -> pd.DataFrame:
    """One row per run: every metric of :func:`npd_mpc.metrics.run_metrics` (nested ones
    flattened with dots, e.g. ``solve_time_ms.median``), lists kept as cells."""
    pd = require("pandas", "batch", "RunOutcome.to_dataframe()")
    from .run import RunOutcome

    items = [outcomes] if isinstance(outcomes, RunOutcome) else list(outcomes)
    rows = [dict(o.metrics) for o in items]
    return pd.json_normalize(rows, max_level=1) if rows else pd.DataFrame()


def compare(scenarios: Scenario | str | Path | Sequence[Scenario | str | Path],
            strategies: str | Sequence[str], *, duration: float | None = None,
            progress: bool = False) -> pd.DataFrame:
    """Run every strategy on every scenario (no files written) and return one row per run with
    the metrics columns (see :func:`outcome_frame`).

    ``scenarios``: :class:`~npd_mpc.scenario.Scenario` objects, scenario files or built-in
    names; ``strategies``: strategy kinds (``"auto"``, ``"mpc-osqp"``, ...; a comma-separated
    string works too); ``duration`` [s] overrides every scenario's; ``progress`` shows a bar.
    """
    pd = require("pandas", "batch", "npd_mpc.compare()")
    from .run import run_scenario
    from .scenario import STRATEGY_KINDS, Scenario, load_scenario, scenario_from_dict

    if isinstance(scenarios, (Scenario, str, Path)):
        scenarios = [scenarios]
    scs = [s if isinstance(s, Scenario) else load_scenario(s) for s in scenarios]
    if duration is not None:  # validated (model_copy would not check the new value)
        scs = [scenario_from_dict(s.model_dump() | {"duration": duration},
                                  f"compare(duration={duration})") for s in scs]
    kinds = [k.strip() for k in strategies.split(",")] if isinstance(strategies, str) \
        else list(strategies)
    from .errors import ScenarioError

    for k in kinds:
        if k not in STRATEGY_KINDS:
            raise ScenarioError(f"compare: unknown strategy kind {k!r}; expected one of "
                                + ", ".join(STRATEGY_KINDS))
    runs = [(s, k) for s in scs for k in kinds]
    bar: Any = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(runs), desc="compare", unit="run")
    outcomes = []
    try:
        for s, k in runs:
            outcomes.append(run_scenario(s, k))
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    df = outcome_frame(outcomes)
    return df if len(df) else pd.DataFrame(columns=["scenario", "strategy"])
