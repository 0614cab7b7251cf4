"""The report of a small batch: tables, the feasibility confusion table, CSV/Parquet, figures."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest
from test_batch import standin_run

from npd_mpc.batch import BatchConfig, run_batch
from npd_mpc.cli import main
from npd_mpc.report import (
    FIGURES,
    feasibility_by_family,
    feasibility_confusion,
    load_runs,
    mpc_where_infeasible,
    strategy_table,
    write_report,
)

STRATEGIES = ("auto", "potential", "reconfiguration", "mpc-osqp")


@pytest.fixture(scope="module")
def batch_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("batch")
    run_batch(BatchConfig(families="all", count=12, seed=2, strategies=STRATEGIES, out=out,
                          workers=0, progress=False), standin_run)
    return out


def test_tables_agree_with_the_rows(batch_dir: Path) -> None:
    df, meta = load_runs(batch_dir)
    assert len(df) == 48 and meta["batch"]["args"]["count"] == 12
    assert {"n_robots", "obstacle_size", "obstacle_distance"} <= set(df.columns)
    table = strategy_table(df)
    for s in STRATEGIES:
        row = table[(table.strategy == s) & (table.family == "all")].iloc[0]
        g = df[df.strategy == s]
        assert row.runs == 12
        assert row.success_rate == pytest.approx(g.success.mean())
        assert row.min_clearance_min_m == pytest.approx(g.min_clearance.min())
    mpc = table[(table.strategy == "mpc-osqp") & (table.family == "all")].iloc[0]
    assert mpc.solve_ms_median == pytest.approx(df[df.strategy == "mpc-osqp"].solve_ms_median.median())
    assert pd.isna(table[(table.strategy == "auto")].solve_ms_median).all()


def test_confusion_table_counts_the_verdicts(batch_dir: Path) -> None:
    df, _ = load_runs(batch_dir)
    conf = feasibility_confusion(df)
    rec = df[df.strategy == "reconfiguration"]
    assert conf is not None and int(conf.values.sum()) == len(rec)
    fea = rec[rec.feasible == 1]
    assert conf.loc["test: feasible", "avoided"] == int((fea.success == 1).sum())
    assert conf.loc["test: infeasible", "not avoided"] == int(
        ((rec.feasible == 0) & (rec.success == 0)).sum())
    fam = feasibility_by_family(df)
    assert fam.scenarios.sum() == len(rec) and set(fam.family) == set(rec.family)
    assert fam.feasible_avoided.sum() == conf.loc["test: feasible", "avoided"]
    assert fam.infeasible_not_avoided.sum() == conf.loc["test: infeasible", "not avoided"]
    m = mpc_where_infeasible(df).iloc[0]
    infeasible = set(rec[rec.feasible == 0].scenario_id)
    osqp = df[(df.strategy == "mpc-osqp") & df.scenario_id.isin(infeasible)]
    assert m.test_infeasible == len(osqp) and m.success_where_infeasible == pytest.approx(
        osqp.success.mean())


def test_report_files(batch_dir: Path) -> None:
    files = write_report(batch_dir)
    text = files.summary.read_text()
    assert "## Per strategy and family" in text and "## Feasibility test against simulation" in text
    assert "    npd-mpc batch --family small-hole,large-obstacle,corridor,clutter --count 12 " \
        "--seed 2 --strategies auto,potential,reconfiguration,mpc-osqp" in text
    csv = pd.read_csv(files.csv)
    assert len(csv) == 48 and "metrics" not in csv.columns
    assert files.parquet is not None and len(pd.read_parquet(files.parquet)) == 48
    assert sorted(p.name for p in files.figures) == sorted(FIGURES)
    for p in files.figures:
        assert p.stat().st_size > 5000  # a drawn PNG, not an empty canvas
        assert f"figures/{p.name}" in text


def test_cli_report_and_missing_batch(batch_dir: Path, tmp_path: Path,
                                      capsys: pytest.CaptureFixture) -> None:
    assert main(["report", str(batch_dir), "--no-figures", "--no-parquet"]) == 0
    assert main(["report", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("npd-mpc: error:") and "no batch.sqlite" in err and "\n" not in err
