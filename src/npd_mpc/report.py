"""The report of a batch: ``summary.md``, ``runs.csv`` (and ``runs.parquet``) and figures.

Built from ``<dir>/batch.sqlite`` (see :mod:`npd_mpc.batch`). Definitions used throughout:

- a run *succeeds* when its metrics say ``success`` (a run that raised or timed out does not);
- completion time is the simulated ``final_time`` of successful runs [s];
- MPC solve time per (strategy, family): the median over runs of each run's median solve time and
  the 95th percentile over runs of each run's p95 [ms];
- the feasibility test is judged on the ``reconfiguration`` runs: the obstacle was *avoided* when
  that run succeeded (ran to the end without contact or failure).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from .batch import DB_NAME, BatchStore
from .errors import ConfigurationError

MPC_PREFIX = "mpc"
FIGURES = ("success_rate.png", "metrics_boxplots.png", "solve_times.png",
           "success_vs_obstacle.png")


@dataclass
class ReportFiles:
    """Paths written by :func:`write_report`."""

    summary: Path
    csv: Path
    parquet: Path | None
    figures: list[Path]


def load_runs(directory: str | Path) -> tuple[pd.DataFrame, dict[str, Any]]:
    """The batch's runs as a DataFrame (one row per (scenario, strategy), scenario parameters
    as columns, no metrics JSON) and its meta table as a dict."""
    db = Path(directory) / DB_NAME
    if not db.is_file():
        raise ConfigurationError(
            f"{directory}: no {DB_NAME} here; give the --out directory of an `npd-mpc batch` run")
    with BatchStore(db) as store:
        rows = store.rows()
        meta = {k: json.loads(v) for k, v in store.conn.execute("SELECT key, value FROM meta")}
    if not rows:
        raise ConfigurationError(f"{db}: the batch has no finished runs yet; run `npd-mpc batch` "
                                 "with the same arguments to fill it")
    params = [r.pop("params") for r in rows]
    for r in rows:
        r.pop("metrics", None)
    df = pd.DataFrame(rows)
    pdf = pd.DataFrame(params).add_prefix("")
    for c in pdf.columns:
        if c not in df.columns:
            df[c] = pdf[c].values
    df["success"] = df["success"].fillna(0).astype(int)
    return df, meta


def write_report(directory: str | Path, *, figures: bool = True, parquet: bool = True
                 ) -> ReportFiles:
    """Write ``summary.md``, ``runs.csv``, ``runs.parquet`` and ``figures/*.png`` into
    ``directory`` (the batch's output directory)."""
    out = Path(directory)
    df, meta = load_runs(out)
    csv = out / "runs.csv"
    df.to_csv(csv, index=False, float_format="%.6g")
    pq: Path | None = None
    if parquet:
        try:
            df.to_parquet(out / "runs.parquet", index=False)
            pq = out / "runs.parquet"
        except ImportError:  # pragma: no cover - pyarrow is a dependency
            pq = None
    figs = _figures(df, out / "figures") if figures else []
    summary = out / "summary.md"
    summary.write_text(summary_markdown(df, meta, [f.relative_to(out) for f in figs]))
    return ReportFiles(summary, csv, pq, figs)


# ------------------------------------------------------------------------------------ tables
def strategy_table(df: pd.DataFrame) -> pd.DataFrame:
    """Per (strategy, family) and per strategy over all families: runs, success rate, failures,
    min clearance, object path / grasp error, completion time and MPC solve times."""
    parts = []
    for (strategy, family), g in df.groupby(["strategy", "family"], sort=True):
        parts.append(_stats(g, strategy, family))
    for strategy, g in df.groupby("strategy", sort=True):
        parts.append(_stats(g, strategy, "all"))
    return pd.DataFrame(parts)


def _stats(g: pd.DataFrame, strategy: str, family: str) -> dict[str, Any]:
    ok = g[g["success"] == 1]
    return {
        "strategy": strategy, "family": family, "runs": len(g),
        "success_rate": g["success"].mean(),
        "collided": int((g["collided"] == 1).sum()),
        "failed_runs": int(g["outcome"].isin(["error", "timeout", "diverged"]).sum()),
        "min_clearance_median_m": _median(g["min_clearance"]),
        "min_clearance_min_m": _min(g["min_clearance"]),
        "object_path_error_median_m": _median(g["max_object_path_error"]),
        "grasp_error_median_m": _median(g["max_grasp_error"]),
        "completion_time_median_s": _median(ok["final_time"]),
        "solve_ms_median": _median(g["solve_ms_median"]),
        "solve_ms_p95": _quantile(g["solve_ms_p95"], 0.95),
    }


def _finite(s: pd.Series) -> pd.Series:
    s = pd.to_numeric(s, errors="coerce")
    return s[np.isfinite(s)]


def _median(s: pd.Series) -> float:
    s = _finite(s)
    return float(s.median()) if len(s) else math.nan


def _min(s: pd.Series) -> float:
    s = _finite(s)
    return float(s.min()) if len(s) else math.nan


def _quantile(s: pd.Series, q: float) -> float:
    s = _finite(s)
    return float(s.quantile(q)) if len(s) else math.nan


def feasibility_confusion(df: pd.DataFrame) -> pd.DataFrame | None:
    """Counts of the feasibility test's verdict (rows) against whether the reconfiguration run
    avoided the obstacles (columns), per scenario; None without reconfiguration verdicts."""
    rec = df[(df["strategy"] == "reconfiguration") & df["feasible"].notna()]
    if rec.empty:
        return None
    avoided = rec["success"] == 1
    verdict = rec["feasible"].map({1: "test: feasible", 0: "test: infeasible"})
    table = pd.crosstab(verdict, avoided.map({True: "avoided", False: "not avoided"}))
    table.index.name, table.columns.name = "", ""
    for col in ("avoided", "not avoided"):
        if col not in table.columns:
            table[col] = 0
    for row in ("test: feasible", "test: infeasible"):
        if row not in table.index:
            table.loc[row] = 0
    return table.loc[["test: feasible", "test: infeasible"], ["avoided", "not avoided"]]


def feasibility_by_family(df: pd.DataFrame) -> pd.DataFrame | None:
    """The confusion counts per family, plus how many reconfiguration runs found no admissible
    target at all (the strategy refused to start: ``sim_status`` infeasible)."""
    rec = df[(df["strategy"] == "reconfiguration") & df["feasible"].notna()]
    if rec.empty:
        return None
    rows = []
    for fam, g in rec.groupby("family"):
        ok = g["success"] == 1
        fea = g["feasible"] == 1
        rows.append({"family": fam, "scenarios": len(g),
                     "feasible_avoided": int((fea & ok).sum()),
                     "feasible_not_avoided": int((fea & ~ok).sum()),
                     "infeasible_avoided": int((~fea & ok).sum()),
                     "infeasible_not_avoided": int((~fea & ~ok).sum()),
                     "no_admissible_target": int((g["sim_status"] == "infeasible").sum())})
    return pd.DataFrame(rows)


def mpc_where_infeasible(df: pd.DataFrame) -> pd.DataFrame | None:
    """Per MPC strategy: scenarios the feasibility test calls infeasible, and the MPC's success
    rate on them (and on the feasible ones)."""
    verdict = (df[df["feasible"].notna()].groupby("scenario_id")["feasible"].first())
    if verdict.empty:
        return None
    rows = []
    for strategy, g in df[df["strategy"].str.startswith(MPC_PREFIX)].groupby("strategy"):
        v = g["scenario_id"].map(verdict)
        inf, fea = g[v == 0], g[v == 1]
        rows.append({"strategy": strategy, "test_infeasible": len(inf),
                     "success_where_infeasible": inf["success"].mean() if len(inf) else math.nan,
                     "test_feasible": len(fea),
                     "success_where_feasible": fea["success"].mean() if len(fea) else math.nan})
    return pd.DataFrame(rows) if rows else None


def markdown_table(df: pd.DataFrame, index: bool = False) -> str:
    """A GitHub-flavoured Markdown table (floats to 4 significant digits, NaN as '-')."""
    if index:
        df = df.reset_index()
    cols = [str(c) for c in df.columns]
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    for _, r in df.iterrows():
        lines.append("| " + " | ".join(_cell(v) for v in r.values) + " |")
    return "\n".join(lines)


def _cell(v: Any) -> str:
    if isinstance(v, (float, np.floating)):
        return "-" if not math.isfinite(v) else f"{v:.4g}"
    return str(v)


def batch_commands(meta: dict[str, Any]) -> list[str]:
    """The ``npd-mpc batch`` command lines that filled the database, in order (each invocation,
    resumptions included, from the meta table)."""
    runs = meta.get("invocations") or [meta.get("batch") or {}]
    return [batch_command(b) for b in runs]


def batch_command(b: dict[str, Any]) -> str:
    """The ``npd-mpc batch`` command line of one invocation record of the meta table."""
    a = b.get("args") or {}
    if not a:
        return "(unknown)"
    cmd = (f"npd-mpc batch --family {','.join(a['families'])} --count {a['count']} "
           f"--seed {a['seed']} --strategies {','.join(a['strategies'])}")
    if a.get("duration") is not None:
        cmd += f" --duration {a['duration']:g}"
    if a.get("time_limit") is not None:
        cmd += f" --time-limit {a['time_limit']:g}"
    if b.get("scheduler"):
        cmd += f" --scheduler {b['scheduler']}"
    else:
        cmd += f" --workers {b.get('workers')}"
    return cmd + " --out DIR"


def summary_markdown(df: pd.DataFrame, meta: dict[str, Any], figures: list[Path]) -> str:
    """The text of summary.md."""
    n_sc = df["scenario_id"].nunique()
    out = ["# Batch summary", "",
           f"{len(df)} runs on {n_sc} scenarios "
           f"({', '.join(f'{f}: {c}' for f, c in df.groupby('family')['scenario_id'].nunique().items())}), "
           f"strategies: {', '.join(sorted(df['strategy'].unique()))}.", "",
           "Made by (in order; repeated lines are resumptions):", ""]
    out += [f"    {c}" for c in batch_commands(meta)] + [""]
    outcomes = df["outcome"].value_counts().to_dict()
    out += ["Outcomes: " + ", ".join(f"{k} {v}" for k, v in sorted(outcomes.items())) + ".", ""]
    vers = meta.get("versions") or {}
    mach = meta.get("machine") or {}
    if vers:
        out += ["Libraries: " + ", ".join(f"{k} {v}" for k, v in vers.items()) + ".", ""]
    if mach:
        out += [f"Machine: {mach.get('processor')} ({mach.get('cpu_count')} CPUs, "
                f"{mach.get('system')}); created {meta.get('created')}, last finished "
                f"{meta.get('finished')}.", ""]
    out += ["## Per strategy and family", "",
            "Success rate, contacts, failed runs (error/timeout/diverged), minimum clearance "
            "[m] (median over runs; worst), max object path error and max grasp error [m] "
            "(median over runs), completion time of successful runs [s] (median), MPC solve "
            "time [ms] (median of run medians; 95th percentile of run p95s).", "",
            markdown_table(strategy_table(df)), ""]
    fails = df[df["success"] != 1]
    if not fails.empty:
        why = pd.crosstab(fails["strategy"], fails["sim_status"].fillna(fails["outcome"]))
        why.index.name, why.columns.name = "strategy", ""
        out += ["Why unsuccessful runs failed (run status: collision = contact, "
                "infeasible = the strategy found no admissible plan, stalled = ran without "
                "contact but did not arrive (the commanded travel or goal within the arrival "
                "tolerance), e.g. the MPC's safe stop on a blocked path, grasp_lost = grasp "
                "error above tolerance; error, timeout as recorded by the runner):", "",
                markdown_table(why, index=True), ""]
    conf = feasibility_confusion(df)
    out += ["## Feasibility test against simulation", ""]
    if conf is None:
        out += ["No reconfiguration runs with a feasibility verdict in this batch.", ""]
    else:
        n_inf = int(conf.loc["test: infeasible"].sum())
        cons = conf.loc["test: infeasible", "avoided"] / n_inf if n_inf else math.nan
        n_fea = int(conf.loc["test: feasible"].sum())
        unsound = conf.loc["test: feasible", "not avoided"] / n_fea if n_fea else math.nan
        out += ["Verdict of the analytic test (rows) against whether the reconfiguration "
                "strategy actually avoided the obstacles (columns), one count per scenario.", "",
                markdown_table(conf, index=True), "",
                f"Conservativeness: of the scenarios the test calls infeasible, "
                f"{_pct(cons)} were avoided all the same. Of those it calls feasible, "
                f"{_pct(unsound)} were not avoided (the test is meant to be sufficient: this "
                "should be 0 where its assumptions hold).", ""]
        fam = feasibility_by_family(df)
        if fam is not None:
            out += ["Per family (no_admissible_target: the reconfiguration strategy found no "
                    "target Y_i^d clearing the obstacles and did not start):", "",
                    markdown_table(fam), ""]
        mpc = mpc_where_infeasible(df)
        if mpc is not None:
            out += ["MPC success where the test says infeasible (and where it says feasible):",
                    "", markdown_table(mpc), ""]
    if figures:
        out += ["## Figures", ""] + [f"![{f.stem}]({f.as_posix()})" for f in figures] + [""]
    return "\n".join(out)


def _pct(x: float) -> str:
    return "-" if not math.isfinite(x) else f"{100 * x:.1f}%"


# ------------------------------------------------------------------------------------ figures
def _figures(df: pd.DataFrame, directory: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    directory.mkdir(parents=True, exist_ok=True)
    strategies = sorted(df["strategy"].unique())
    families = sorted(df["family"].unique())
    paths = []

    # success rate per strategy and family
    fig, ax = plt.subplots(figsize=(9, 4))
    width = 0.8 / max(1, len(strategies))
    for k, s in enumerate(strategies):
        rates = [df[(df.strategy == s) & (df.family == f)]["success"].mean() for f in families]
        ax.bar(np.arange(len(families)) + k * width, rates, width, label=s)
    ax.set_xticks(np.arange(len(families)) + 0.4 - width / 2, families)
    ax.set_ylabel("success rate")
    ax.set_ylim(0, 1.3)
    ax.set_yticks(np.linspace(0, 1, 6))
    ax.legend(fontsize=8, ncol=min(6, len(strategies)), loc="upper center")
    ax.set_title("Success rate per strategy and family")
    paths.append(_save(fig, directory / "success_rate.png"))

    # box plots per strategy
    panels = [("min_clearance", "min clearance [m]"), ("max_object_path_error",
              "max object path error [m]"), ("max_grasp_error", "max grasp error [m]"),
              ("final_time", "completion time (successful) [s]")]
    fig, axes = plt.subplots(2, 2, figsize=(11, 7))
    for ax, (col, label) in zip(axes.flat, panels):
        src = df[df.success == 1] if col == "final_time" else df
        data = [_finite(src[src.strategy == s][col]).values for s in strategies]
        ax.boxplot([d if len(d) else [np.nan] for d in data], tick_labels=strategies)
        ax.set_ylabel(label)
        if col == "max_grasp_error" and any(len(d) and d.min() > 0 for d in data):
            ax.set_yscale("log")  # spans many decades (numerical drift to real violations)
        ax.tick_params(axis="x", rotation=30, labelsize=8)
    fig.suptitle("Per-run metrics by strategy")
    paths.append(_save(fig, directory / "metrics_boxplots.png"))

    # solve-time distributions
    mpc = [s for s in strategies if s.startswith(MPC_PREFIX)]
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, col, label in ((axes[0], "solve_ms_median", "per-run median solve time [ms]"),
                           (axes[1], "solve_ms_p95", "per-run p95 solve time [ms]")):
        for s in mpc:
            v = _finite(df[df.strategy == s][col]).values
            v = v[v > 0]
            if len(v):
                bins = np.logspace(np.log10(v.min()), np.log10(v.max()) + 1e-9, 30)
                ax.hist(v, bins=bins, alpha=0.6, label=s)
        ax.set_xscale("log")
        ax.set_xlabel(label)
        ax.set_ylabel("runs")
        if mpc:
            ax.legend(fontsize=8)
    if not mpc:
        axes[0].text(0.5, 0.5, "no MPC runs in this batch", ha="center",
                     transform=axes[0].transAxes)
    fig.suptitle("MPC solve-time distributions")
    paths.append(_save(fig, directory / "solve_times.png"))

    # success against obstacle size and distance, one row of panels per family
    fig, axes = plt.subplots(len(families), 2, figsize=(11, 3.2 * len(families)), squeeze=False)
    for row, fam in zip(axes, families):
        g = df[df.family == fam]
        for ax, col in zip(row, ("obstacle_size", "obstacle_distance")):
            if col not in g or g[col].notna().sum() < 2:
                ax.set_visible(False)
                continue
            edges = np.unique(np.quantile(g[col].dropna(), np.linspace(0, 1, 6)))
            if len(edges) < 2:
                ax.set_visible(False)
                continue
            mids = 0.5 * (edges[:-1] + edges[1:])
            for s in strategies:
                gs = g[g.strategy == s]
                b = np.clip(np.digitize(gs[col], edges[1:-1]), 0, len(mids) - 1)
                rates = [gs["success"][b == k].mean() if (b == k).any() else np.nan
                         for k in range(len(mids))]
                ax.plot(mids, rates, marker="o", label=s)
            ax.set_ylim(-0.05, 1.05)
            ax.set_xlabel(f"{col.replace('_', ' ')} [m]")
            ax.set_ylabel("success rate")
            ax.set_title(fam, fontsize=9)
    axes[0][0].legend(fontsize=7, ncol=2)
    fig.suptitle("Success against obstacle size and distance (quintile bins)")
    paths.append(_save(fig, directory / "success_vs_obstacle.png"))
    return paths


def _save(fig: Any, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
