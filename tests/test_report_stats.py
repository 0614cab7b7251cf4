"""The batch report's statistics (Wilson intervals, exact McNemar, paired counts), its complete
runs.csv, batch parts, and the figures' axes (legend, distinct styles, no empty panels)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import pandas as pd  # noqa: E402
import pytest  # noqa: E402
from test_batch import standin_run  # noqa: E402

from npd_mpc.batch import BatchConfig, run_batch  # noqa: E402
from npd_mpc.report import (  # noqa: E402
    load_runs,
    mcnemar_exact,
    paired_comparison,
    plot_success_rates,
    plot_success_vs,
    step_time_tails,
    success_panels,
    summary_markdown,
    wilson,
    write_report,
)

STRATEGIES = ("auto", "offset", "reconfiguration", "mpc-osqp")


def rich_run(scenario: Any, strategy: str) -> dict[str, Any]:
    """The stand-in metrics plus what real runs add: auto's choice, the MPC's safe stop and
    route, nested dicts."""
    m = standin_run(scenario, strategy)
    if strategy == "auto":
        m["auto_choice"] = "reconfiguration" if scenario.n_robots % 2 else "offset"
    if strategy.startswith("mpc"):
        m["safe_stop"] = not m["success"]
        m["safe_stop_reason"] = "" if m["success"] else "no admissible plan (stand-in)"
        m["fallbacks"] = {"shifted": 1, "safe_stop": int(not m["success"])}
        m["mpc_route"] = {"initial": "left", "final": "left", "n_switches": 0,
                          "switches": [], "share": {"left": 1.0}}
    return m


@pytest.fixture(scope="module")
def batch_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("batch")
    run_batch(BatchConfig(families="all", count=12, seed=3, strategies=STRATEGIES, out=out,
                          workers=0, progress=False), rich_run)
    return out


def test_wilson_against_published_values() -> None:
    # Wilson score intervals (z = 1.96): Newcombe (1998), Table I, and the closed forms at 0 / n
    assert wilson(81, 263) == pytest.approx((0.2553, 0.3662), abs=1e-4)
    assert wilson(15, 148) == pytest.approx((0.0624, 0.1605), abs=1e-4)
    assert wilson(0, 20) == pytest.approx((0.0, 0.1611), abs=1e-4)
    assert wilson(1, 1) == pytest.approx((0.2065, 1.0), abs=1e-4)
    assert all(math.isnan(x) for x in wilson(0, 0))


def test_wilson_interval_holds_the_rate_exactly() -> None:
    """lo <= k/n <= hi in floating point for every k of n <= 300 (at k = n the closed form rounds
    to just below 1 for some n, e.g. 30/30, which broke the error bars of the report's figure)."""
    for n in range(1, 301):
        for k in range(n + 1):
            lo, hi = wilson(k, n)
            assert 0.0 <= lo <= k / n <= hi <= 1.0, (k, n, lo, hi)
    assert wilson(30, 30)[1] == 1.0


def test_mcnemar_exact_p_values() -> None:
    # two-sided exact binomial test of the discordant pairs, closed forms
    assert mcnemar_exact(5, 0) == pytest.approx(2 * 0.5**5)
    assert mcnemar_exact(3, 3) == pytest.approx(1.0)
    assert mcnemar_exact(1, 7) == pytest.approx(2 * sum(math.comb(8, k) for k in (0, 1)) / 2**8)
    assert mcnemar_exact(0, 0) == 1.0


def test_paired_counts_agree_with_the_rows(batch_dir: Path) -> None:
    df, _ = load_runs(batch_dir)
    pairs = paired_comparison(df)
    assert pairs is not None
    assert set(pairs["other"]) == {"auto", "offset", "reconfiguration"}
    row = pairs[(pairs.other == "offset") & (pairs.family == "all")].iloc[0]
    m = df[df.strategy == "mpc-osqp"].set_index("scenario_id")["success"]
    o = df[df.strategy == "offset"].set_index("scenario_id")["success"]
    assert row.scenarios == 12
    assert row.both == int(((m == 1) & (o == 1)).sum())
    assert row.only_mpc == int(((m == 1) & (o == 0)).sum())
    assert row.only_other == int(((m == 0) & (o == 1)).sum())
    assert row.both + row.only_mpc + row.only_other + row.neither == 12
    assert row.mcnemar_p == pytest.approx(mcnemar_exact(row.only_mpc, row.only_other))
    fam = pairs[(pairs.other == "offset") & (pairs.family != "all")]
    assert fam.scenarios.sum() == 12


def test_runs_csv_is_complete(batch_dir: Path) -> None:
    files = write_report(batch_dir, figures=False)
    csv = pd.read_csv(files.csv)
    assert len(csv) == 48 and "metrics" not in csv.columns
    for col in ("auto_choice", "safe_stop_reason", "fallbacks.safe_stop", "mpc_route.initial",
                "mpc_route.n_switches", "solve_time_ms.median", "obstacle_size", "n_robots"):
        assert col in csv.columns, col
    auto = csv[csv.strategy == "auto"]
    assert set(auto.auto_choice) == {"reconfiguration", "offset"}
    stopped = csv[(csv.strategy == "mpc-osqp") & (csv.success == 0)]
    assert len(stopped) and (stopped.safe_stop_reason == "no admissible plan (stand-in)").all()
    assert json.loads(csv[csv.strategy == "mpc-osqp"]["mpc_route.switches"].iloc[0]) == []
    text = files.summary.read_text()
    assert "## Paired comparison" in text and "mcnemar_p" in text
    assert "Most frequent MPC safe-stop reasons" in text and "## What auto chose" in text
    n = int((csv.strategy == "offset").sum())
    k = int(csv[csv.strategy == "offset"].success.sum())
    lo, hi = wilson(k, n)
    assert f"{k}/{n} = {k / n:.2f} [{lo:.2f}, {hi:.2f}]" in text


def test_extended_batches_are_reported_per_part(tmp_path: Path) -> None:
    """A batch extended with ``--extend`` (another strategy): the report keeps the parts apart."""
    base = dict(families="all", count=8, seed=3, out=tmp_path, workers=0, progress=False)
    run_batch(BatchConfig(strategies=("auto", "offset"), **base), rich_run)
    run_batch(BatchConfig(strategies=("auto", "offset", "mpc-osqp"), extend=True, **base),
              rich_run)
    df, meta = load_runs(tmp_path)
    assert set(df["part"]) == {1, 2}
    assert (df[df.strategy == "mpc-osqp"]["part"] == 2).all()
    assert (df[df.strategy != "mpc-osqp"]["part"] == 1).all()
    text = summary_markdown(df, meta, [])
    assert "### Per part of the batch" in text and "--extend" in text


def test_figures_have_legends_distinct_styles_and_no_empty_panels(batch_dir: Path) -> None:
    df, _ = load_runs(batch_dir)
    fig, ax = plt.subplots()
    plot_success_rates(df, ax)
    assert ax.get_legend() is not None
    assert len(ax.get_legend().get_texts()) == len(STRATEGIES)
    plt.close(fig)
    cells = success_panels(df)
    assert cells and all(df[df.family == f][c].nunique() >= 2 for f, c in cells)
    assert not success_panels(df.assign(obstacle_size=1.0, obstacle_distance=float("nan")))
    fig, ax = plt.subplots()
    plot_success_vs(df, *cells[0], ax=ax)
    lines = ax.get_lines()
    assert len(lines) == len(STRATEGIES)
    assert len({(ln.get_linestyle(), ln.get_marker()) for ln in lines}) == len(STRATEGIES)
    xs = [tuple(ln.get_xdata()) for ln in lines]
    assert len(set(xs)) == len(xs)  # dodged: coinciding curves do not hide each other
    plt.close(fig)


def test_step_time_tails_count_the_runs_within_the_targets() -> None:
    """Per MPC strategy and clock: runs whose p95 <= 2 x and max <= 5 x their median step; a
    clock the runs did not record is left out, analytic strategies (no MPC steps) too."""
    def runs(wall: list[tuple[float, float, float]], cpu: list[tuple[float, float, float]] | None
             ) -> pd.DataFrame:
        rows = []
        for i, (med, p95, mx) in enumerate(wall):
            r = {"strategy": "mpc-osqp", "scenario_id": f"s{i}", "solve_ms_median": med,
                 "solve_ms_p95": p95, "solve_ms_max": mx}
            if cpu is not None:
                r.update(zip(("solve_cpu_time_ms.median", "solve_cpu_time_ms.p95",
                              "solve_cpu_time_ms.max"), cpu[i]))
            rows.append(r)
        rows.append({"strategy": "offset", "scenario_id": "s0", "solve_ms_median": math.nan,
                     "solve_ms_p95": math.nan, "solve_ms_max": math.nan})
        return pd.DataFrame(rows)

    wall = [(2.0, 4.0, 10.0), (2.0, 4.2, 6.0), (1.0, 1.5, 5.5), (3.0, 3.3, 3.6)]  # [ms]
    cpu = [(2.0, 3.0, 4.0), (2.0, 3.0, 4.0), (1.0, 1.5, 4.0), (3.0, 3.3, 16.0)]  # [ms]
    t = step_time_tails(runs(wall, cpu))
    assert t is not None and list(t["clock"]) == ["wall", "cpu"]
    w, c = t.iloc[0], t.iloc[1]
    assert w["runs"] == 4 and w["p95 <= 2 x median"].startswith("3/4 ")  # 4.2 / 2 > 2
    assert w["max <= 5 x median"].startswith("3/4 ") and w["both"].startswith("2/4 ")
    assert w["max / median (worst run)"] == pytest.approx(5.5)
    assert w["p95 / median (median over runs)"] == pytest.approx(1.75)  # of 2, 2.1, 1.5, 1.1
    assert c["p95 <= 2 x median"].startswith("4/4 ") and c["both"].startswith("3/4 ")
    assert "runs with a wall-time stop" not in t.columns  # not recorded: not reported
    df = runs(wall, cpu)
    df["time_stop_steps"] = [0, 3, 0, 1, math.nan]  # the analytic run records none
    cut = step_time_tails(df)
    assert cut is not None and list(cut["runs with a wall-time stop"].str[:4]) == ["2/4 "] * 2
    only_wall = step_time_tails(runs(wall, None))
    assert only_wall is not None and list(only_wall["clock"]) == ["wall"]
    assert step_time_tails(runs([], None).query("strategy == 'offset'")) is None
