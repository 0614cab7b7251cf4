"""The report of a batch: ``summary.md``, ``runs.csv`` (and ``runs.parquet``) and figures.

Built from ``<dir>/batch.sqlite`` (see :mod:`npd_mpc.batch`); needs the ``batch`` extra (pandas,
pyarrow). Definitions used throughout:

- a run *succeeds* when its metrics say ``success`` (a run that raised or timed out does not);
- every rate is shown with its 95 % Wilson score interval (``k/n [lo, hi]``): with few runs the
  interval, not the rate, says what is known (1/1 is [0.21, 1]);
- paired comparison: on every scenario both strategies ran, each MPC strategy against each
  analytic one: both succeed / only the MPC / only the other / neither, with the exact McNemar
  test (two-sided binomial test of the discordant pairs, ``scipy.stats.binomtest``);
- completion time is the simulated ``final_time`` of successful runs [s];
- MPC solve time per (strategy, family): the median over runs of each run's median solve time and
  the 95th percentile over runs of each run's p95 [ms];
- MPC step-time tails per strategy: the share of runs whose p95 step is within 2 x and whose
  largest step within 5 x their median step, by wall clock and by the thread's CPU clock
  (``solve_cpu_time_ms.*``, where the runs record it);
- the feasibility test is judged on the ``reconfiguration`` runs: the obstacle was *avoided* when
  that run succeeded;
- a batch extended with more scenarios or strategies (``npd-mpc batch --extend``) has *parts*
  (the invocations with the same arguments); when the store records them, the per-strategy table
  is also given per part, so that runs of different parts are not silently pooled.

``runs.csv`` has one row per (scenario, strategy): the run columns of the store, the scenario
family's parameters, and every metric of the run's metrics JSON (nested entries flattened with
dots, e.g. ``solve_time_ms.median``, ``fallbacks.safe_stop``; lists as JSON text), among them
``auto_choice``, ``safe_stop_reason`` and ``mpc_route.*`` where the runs report them.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .batch import DB_NAME, BatchStore
from .errors import ConfigurationError
from .extras import require

if TYPE_CHECKING:  # pragma: no cover
    import pandas as pd
    from matplotlib.axes import Axes
else:
    pd = require("pandas", "batch", "npd-mpc report")

MPC_PREFIX = "mpc"
#: The analytic (thesis) strategies the MPC is paired against.
ANALYTIC = ("auto", "potential", "offset", "reconfiguration")
FIGURES = ("success_rate.png", "metrics_boxplots.png", "solve_times.png",
           "success_vs_obstacle.png")
#: z of the 95 % two-sided normal quantile (Wilson intervals).
Z95 = 1.959963984540054
#: Line styles and markers per strategy in the figures (distinct even where curves coincide).
STYLES = (("-", "o"), ("--", "s"), ("-.", "^"), (":", "D"), ((0, (5, 1, 1, 1)), "v"),
          ((0, (1, 1)), "P"), ((0, (3, 1, 1, 1, 1, 1)), "X"))


@dataclass
class ReportFiles:
    """Paths written by :func:`write_report`."""

    summary: Path
    csv: Path
    parquet: Path | None
    figures: list[Path]


# ------------------------------------------------------------------------------------ statistics
def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval (lo, hi) of a proportion k/n (NaN, NaN for n = 0)."""
    if n <= 0:
        return (math.nan, math.nan)
    p = k / n
    den = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    # the interval holds p exactly (at k = n, centre + half rounds to just below 1)
    return (min(p, max(0.0, centre - half)), max(p, min(1.0, centre + half)))


def rate_text(k: int, n: int) -> str:
    """``"k/n = 0.83 [0.61, 0.94]"`` (95 % Wilson), ``"-"`` for n = 0."""
    if n <= 0:
        return "-"
    lo, hi = wilson(k, n)
    return f"{k}/{n} = {k / n:.2f} [{lo:.2f}, {hi:.2f}]"


def mcnemar_exact(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar p-value of the discordant pairs (1.0 without any)."""
    n = only_a + only_b
    if n == 0:
        return 1.0
    from scipy.stats import binomtest

    return float(binomtest(only_a, n, 0.5, alternative="two-sided").pvalue)


# ------------------------------------------------------------------------------------ loading
def _flat_metrics(text: str | None) -> dict[str, Any]:
    """The metrics JSON flattened to scalar columns (nested keys joined by dots, lists as JSON)."""
    try:
        m = json.loads(text) if text else {}
    except json.JSONDecodeError:
        return {}
    out: dict[str, Any] = {}

    def walk(prefix: str, v: Any) -> None:
        if isinstance(v, dict):
            if not v and prefix:
                out[prefix] = "{}"
            for k, x in v.items():
                walk(f"{prefix}.{k}" if prefix else str(k), x)
        elif isinstance(v, list):
            out[prefix] = json.dumps(v)
        else:
            out[prefix] = v

    walk("", m)
    return out


def runs_frame(store: BatchStore) -> pd.DataFrame:
    """One row per (scenario, strategy) of ``store``: the run columns, the family parameters, the
    flattened metrics (columns already in the store keep the store's value) and, when the store
    records invocations, the ``part`` of the batch each row belongs to."""
    rows = store.rows()
    params = [r.pop("params") or {} for r in rows]
    extra = [_flat_metrics(r.pop("metrics", None)) for r in rows]
    df = pd.DataFrame(rows)
    if df.empty:
        return df
    for table in (params, extra):
        add = pd.DataFrame(table, index=df.index)
        new = [c for c in add.columns if c not in df.columns]
        if new:
            df = pd.concat([df, add[new]], axis=1)
    df["success"] = pd.to_numeric(df["success"], errors="coerce").fillna(0).astype(int)
    invs = _invocations(store)
    if "invocation" in df.columns and invs:
        part_of = {i["id"]: i.get("part", i["id"]) for i in invs}
        df["part"] = df["invocation"].map(part_of)
    return df


def _invocations(store: BatchStore) -> list[dict[str, Any]]:
    inv = getattr(store, "invocations", None)
    if callable(inv):
        return list(inv())
    return [{"id": i, **x} for i, x in enumerate(store.get_meta("invocations") or [], start=1)]


def load_runs(directory: str | Path) -> tuple[pd.DataFrame, dict[str, Any]]:
    """The batch's runs as a DataFrame (see :func:`runs_frame`) and its meta table as a dict."""
    db = Path(directory) / DB_NAME
    if not db.is_file():
        raise ConfigurationError(
            f"{directory}: no {DB_NAME} here; give the --out directory of an `npd-mpc batch` run")
    with BatchStore(db, read_only=True) as store:  # never writes (a foreign file stays as it is)
        df = runs_frame(store)
        meta = {k: json.loads(v) for k, v in store.conn.execute("SELECT key, value FROM meta")}
        meta["invocations"] = _invocations(store) or meta.get("invocations")
    if df.empty:
        raise ConfigurationError(f"{db}: the batch has no finished runs yet; run `npd-mpc batch` "
                                 "with the same arguments to fill it")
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
            _parquet_ready(df).to_parquet(out / "runs.parquet", index=False)
            pq = out / "runs.parquet"
        except ImportError:  # pragma: no cover - pyarrow is in the batch extra
            pq = None
    figs = _figures(df, out / "figures") if figures else []
    summary = out / "summary.md"
    summary.write_text(summary_markdown(df, meta, [f.relative_to(out) for f in figs]))
    return ReportFiles(summary, csv, pq, figs)


def _parquet_ready(df: pd.DataFrame) -> pd.DataFrame:
    """Columns of mixed Python types (e.g. a metric that is a number in some runs and text in
    others) as text, which Parquet needs."""
    out = df.copy()
    for c in out.columns:
        if out[c].dtype == object:
            kinds = {type(v) for v in out[c].dropna()}
            if len(kinds) > 1:
                out[c] = out[c].map(lambda v: None if v is None or v is np.nan else str(v))
    return out


# ------------------------------------------------------------------------------------ tables
def strategy_table(df: pd.DataFrame, by_part: bool = False) -> pd.DataFrame:
    """Per (strategy, family) and per strategy over all families (and per ``part`` first with
    ``by_part``): runs, successes, success rate with its Wilson interval, contacts, failed runs,
    min clearance, object path / grasp error, completion time and MPC solve times."""
    keys = (["part"] if by_part and "part" in df.columns else [])
    parts = []
    for key, g in df.groupby([*keys, "strategy", "family"], sort=True):
        parts.append(_stats(g, key[-2], key[-1], lead=dict(zip(keys, key[:len(keys)]))))
    for key, g in df.groupby([*keys, "strategy"], sort=True):
        key = key if isinstance(key, tuple) else (key,)
        parts.append(_stats(g, key[-1], "all", lead=dict(zip(keys, key[:len(keys)]))))
    return pd.DataFrame(parts)


def _stats(g: pd.DataFrame, strategy: str, family: str, lead: dict[str, Any] | None = None
           ) -> dict[str, Any]:
    ok = g[g["success"] == 1]
    n, k = len(g), int((g["success"] == 1).sum())
    lo, hi = wilson(k, n)
    collided = int((g["collided"] == 1).sum())
    failed = int(g["outcome"].isin(["error", "timeout", "diverged"]).sum())
    return {
        **(lead or {}),
        "strategy": strategy, "family": family, "runs": n, "successes": k,
        "success_rate": k / n if n else math.nan, "success_ci_low": lo, "success_ci_high": hi,
        "collided": collided, "collision_rate": collided / n if n else math.nan,
        "failed_runs": failed,
        "min_clearance_median_m": _median(g["min_clearance"]),
        "min_clearance_min_m": _min(g["min_clearance"]),
        "object_path_error_median_m": _median(g["max_object_path_error"]),
        "grasp_error_median_m": _median(g["max_grasp_error"]),
        "completion_time_median_s": _median(ok["final_time"]),
        "solve_ms_median": _median(g["solve_ms_median"]),
        "solve_ms_p95": _quantile(g["solve_ms_p95"], 0.95),
    }


def _shown_strategy_table(table: pd.DataFrame) -> pd.DataFrame:
    """The table as summary.md shows it: rates as ``k/n = r [lo, hi]``."""
    t = table.copy()
    t["success"] = [rate_text(int(k), int(n)) for k, n in zip(t["successes"], t["runs"])]
    t["contacts"] = [rate_text(int(k), int(n)) for k, n in zip(t["collided"], t["runs"])]
    drop = ["successes", "success_rate", "success_ci_low", "success_ci_high", "collided",
            "collision_rate"]
    front = [c for c in ("part", "strategy", "family", "runs", "success", "contacts")
             if c in t.columns]
    return t[front + [c for c in t.columns if c not in front and c not in drop]]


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


def paired_comparison(df: pd.DataFrame, by_family: bool = True) -> pd.DataFrame | None:
    """Each MPC strategy against each analytic strategy on the scenarios both ran: counts of
    both / only the MPC / only the other / neither succeeding, and the exact McNemar p-value;
    rows per family (with ``by_family``) and over all families. None without such pairs."""
    wide = df.pivot_table(index="scenario_id", columns="strategy", values="success",
                          aggfunc="first")
    family = df.groupby("scenario_id")["family"].first()
    mpcs = [s for s in wide.columns if str(s).startswith(MPC_PREFIX)]
    others = [s for s in ANALYTIC if s in wide.columns]
    rows = []
    for m in mpcs:
        for a in others:
            both = wide[[m, a]].dropna()
            groups = [("all", both)]
            if by_family:
                groups = [(f, both[family.loc[both.index] == f])
                          for f in sorted(family.loc[both.index].unique())] + groups
            for fam, g in groups:
                if g.empty:
                    continue
                sm, sa = g[m] == 1, g[a] == 1
                b, c = int((sm & ~sa).sum()), int((~sm & sa).sum())
                rows.append({"mpc": m, "other": a, "family": fam, "scenarios": len(g),
                             "both": int((sm & sa).sum()), "only_mpc": b, "only_other": c,
                             "neither": int((~sm & ~sa).sum()),
                             "mcnemar_p": mcnemar_exact(b, c)})
    return pd.DataFrame(rows) if rows else None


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
    rate on them (and on the feasible ones), with Wilson intervals."""
    verdict = (df[df["feasible"].notna()].groupby("scenario_id")["feasible"].first())
    if verdict.empty:
        return None
    rows = []
    for strategy, g in df[df["strategy"].str.startswith(MPC_PREFIX)].groupby("strategy"):
        v = g["scenario_id"].map(verdict)
        inf, fea = g[v == 0], g[v == 1]
        k_inf, k_fea = int((inf["success"] == 1).sum()), int((fea["success"] == 1).sum())
        rows.append({"strategy": strategy, "test_infeasible": len(inf),
                     "success_where_infeasible": k_inf / len(inf) if len(inf) else math.nan,
                     "where_infeasible": rate_text(k_inf, len(inf)),
                     "test_feasible": len(fea),
                     "success_where_feasible": k_fea / len(fea) if len(fea) else math.nan,
                     "where_feasible": rate_text(k_fea, len(fea))})
    return pd.DataFrame(rows) if rows else None


#: The real-time step's tail targets: a run's p95 and max step time against its median.
TAIL_P95, TAIL_MAX = 2.0, 5.0
#: Per-run step-time statistics by clock: wall (``solve_ms_*``, what a control loop waits for on
#: this machine, load included) and the thread's CPU time (``solve_cpu_time_ms.*``).
CLOCKS = {"wall": ("solve_ms_median", "solve_ms_p95", "solve_ms_max"),
          "cpu": ("solve_cpu_time_ms.median", "solve_cpu_time_ms.p95", "solve_cpu_time_ms.max")}


def step_time_tails(df: pd.DataFrame) -> pd.DataFrame | None:
    """Per MPC strategy and clock: how many runs meet the tail targets (their p95 step within
    ``TAIL_P95`` x and their largest within ``TAIL_MAX`` x their median step), and the median
    over runs of the two ratios; clocks the batch did not record are left out. Where the runs
    record it (``time_stop_steps``), the runs with a solve cut by the wall-time budget: their
    iterates, and so their outcomes, can differ on another machine or under another load."""
    rows = []
    for strategy, g in df[df["strategy"].str.startswith(MPC_PREFIX)].groupby("strategy"):
        for clock, (c_med, c_p95, c_max) in CLOCKS.items():
            if not {c_med, c_p95, c_max} <= set(g.columns):
                continue
            med, p95, mx = (pd.to_numeric(g[c], errors="coerce") for c in (c_med, c_p95, c_max))
            ok = np.isfinite(med) & np.isfinite(p95) & np.isfinite(mx) & (med > 0)
            if not ok.any():
                continue
            r95, rmax = (p95[ok] / med[ok]), (mx[ok] / med[ok])
            n = int(ok.sum())
            k95, kmax = int((r95 <= TAIL_P95).sum()), int((rmax <= TAIL_MAX).sum())
            kboth = int(((r95 <= TAIL_P95) & (rmax <= TAIL_MAX)).sum())
            rows.append({"strategy": strategy, "clock": clock, "runs": n,
                         f"p95 <= {TAIL_P95:g} x median": rate_text(k95, n),
                         f"max <= {TAIL_MAX:g} x median": rate_text(kmax, n),
                         "both": rate_text(kboth, n),
                         "p95 / median (median over runs)": float(r95.median()),
                         "max / median (median over runs)": float(rmax.median()),
                         "max / median (worst run)": float(rmax.max())})
            if "time_stop_steps" in g.columns:  # recorded since the count was added
                cut = pd.to_numeric(g["time_stop_steps"], errors="coerce")
                rows[-1]["runs with a wall-time stop"] = rate_text(
                    int((cut[ok] > 0).sum()), n)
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


def _toml_value(value: Any) -> str:
    """``value`` as ``--set`` reads it back (TOML; a string quoted only when it must be)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return value if value.replace("_", "").replace("-", "").isalnum() else json.dumps(value)
    return json.dumps(value)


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
    for name, value in (a.get("settings") or {}).items():
        cmd += f" --set {name}={_toml_value(value)}"
    if b.get("extend"):
        cmd += " --extend"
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
            "Success and contacts as k/n = rate [95 % Wilson interval]; failed runs "
            "(error/timeout/diverged); minimum clearance [m] (median over runs; worst); max "
            "object path error and max grasp error [m] (median over runs); completion time of "
            "successful runs [s] (median); MPC solve time [ms] (median of run medians; 95th "
            "percentile of run p95s).", "",
            markdown_table(_shown_strategy_table(strategy_table(df))), ""]
    if "part" in df.columns and df["part"].nunique() > 1:
        out += ["### Per part of the batch", "",
                "This batch was extended (`--extend`): each part is one set of arguments (its "
                "scenarios and strategies); rates per part, not pooled.", "",
                markdown_table(_shown_strategy_table(
                    strategy_table(df, by_part=True).query("family == 'all'"))), ""]
    pairs = paired_comparison(df)
    out += ["## Paired comparison: MPC against the analytic strategies", ""]
    if pairs is None:
        out += ["No scenario was run by both an MPC strategy and an analytic one.", ""]
    else:
        out += ["On every scenario both strategies ran: both succeed, only the MPC, only the "
                "other, neither. `mcnemar_p`: exact two-sided McNemar test of only_mpc against "
                "only_other (small p: the two strategies' success rates differ on these "
                "scenarios; with few discordant pairs no difference can be shown).", "",
                markdown_table(pairs), ""]
    fails = df[df["success"] != 1]
    if not fails.empty:
        why = pd.crosstab(fails["strategy"], fails["sim_status"].fillna(fails["outcome"]))
        why.index.name, why.columns.name = "strategy", ""
        out += ["## Why unsuccessful runs failed", "",
                "Run status: collision = contact, infeasible = the strategy found no admissible "
                "plan, stalled = ran without contact but did not arrive (the commanded travel or "
                "goal within the arrival tolerance), e.g. the MPC's safe stop on a blocked path, "
                "grasp_lost = grasp error above tolerance; error, timeout as recorded by the "
                "runner.", "",
                markdown_table(why, index=True), ""]
        if "safe_stop_reason" in fails.columns:
            reasons = fails["safe_stop_reason"].dropna()
            reasons = reasons[reasons.astype(str) != ""]
            if len(reasons):
                top = reasons.astype(str).str.slice(0, 120).value_counts().head(8)
                out += ["Most frequent MPC safe-stop reasons:", ""]
                out += [f"- {n} x {r}" for r, n in top.items()] + [""]
    tails = step_time_tails(df)
    if tails is not None:
        out += ["## MPC step-time tails", "",
                f"Per run: its p95 and its largest MPC step against its median step (the "
                f"real-time targets: p95 <= {TAIL_P95:g} x, max <= {TAIL_MAX:g} x). Wall clock: "
                "what a control loop waited for on this machine, with the batch's other "
                "workers running beside it; CPU clock: the step's thread CPU time, which the "
                "load does not move."
                + (" 'Runs with a wall-time stop': runs in which a solve was cut by the "
                   "step's wall-time budget (qp_budget), the one way a run's outcome can "
                   "depend on the machine's load; the others repeat exactly."
                   if "runs with a wall-time stop" in tails.columns else ""),
                "", markdown_table(tails), ""]
    if "auto_choice" in df.columns:
        auto = df[df["strategy"] == "auto"]
        if len(auto) and auto["auto_choice"].notna().any():
            out += ["## What auto chose", "", markdown_table(pd.crosstab(
                auto["auto_choice"].fillna("(none)"), auto["success"].map(
                    {1: "succeeded", 0: "failed"})).rename_axis(index="choice", columns=""),
                index=True), ""]
    conf = feasibility_confusion(df)
    out += ["## Feasibility test against simulation", ""]
    if conf is None:
        out += ["No reconfiguration runs with a feasibility verdict in this batch.", ""]
    else:
        n_inf = int(conf.loc["test: infeasible"].sum())
        k_cons = int(conf.loc["test: infeasible", "avoided"])
        n_fea = int(conf.loc["test: feasible"].sum())
        k_uns = int(conf.loc["test: feasible", "not avoided"])
        out += ["Verdict of the analytic test (rows) against whether the reconfiguration "
                "strategy actually avoided the obstacles (columns), one count per scenario.", "",
                markdown_table(conf, index=True), "",
                f"Conservativeness: of the scenarios the test calls infeasible, "
                f"{rate_text(k_cons, n_inf)} were avoided all the same. Of those it calls "
                f"feasible, {rate_text(k_uns, n_fea)} were not avoided (the test is meant to be "
                "sufficient: this should be 0 where its assumptions hold).", ""]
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


# ------------------------------------------------------------------------------------ figures
def _axes(ax: Axes | None, figsize: tuple[float, float]) -> Axes:
    if ax is not None:
        return ax
    import matplotlib.pyplot as plt

    return plt.subplots(figsize=figsize)[1]


def plot_success_rates(df: pd.DataFrame, ax: Axes | None = None) -> Axes:
    """Success rate per family (groups) and strategy (bars, hatched), with 95 % Wilson
    intervals as error bars and the run counts under the groups."""
    ax = _axes(ax, (10, 4.2))
    strategies = sorted(df["strategy"].unique())
    families = sorted(df["family"].unique())
    width = 0.8 / max(1, len(strategies))
    hatches = ("", "//", "..", "xx", "\\\\", "oo", "--")
    x = np.arange(len(families))
    for k, s in enumerate(strategies):
        rates, lo, hi = [], [], []
        for f in families:
            g = df[(df.strategy == s) & (df.family == f)]
            n, kk = len(g), int((g["success"] == 1).sum())
            r = kk / n if n else math.nan
            a, b = wilson(kk, n)
            rates.append(r)
            lo.append(r - a if n else 0.0)
            hi.append(b - r if n else 0.0)
        ax.bar(x + k * width, rates, width, yerr=[lo, hi], capsize=2, label=s,
               hatch=hatches[k % len(hatches)], edgecolor="black", linewidth=0.5)
    counts = [df[df.family == f]["scenario_id"].nunique() for f in families]
    ax.set_xticks(x + 0.4 - width / 2, [f"{f}\n({c} scenarios)" for f, c in zip(families, counts)])
    ax.set_ylabel("success rate (95 % Wilson interval)")
    ax.set_ylim(0, 1.05)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    ax.set_title("Success rate per strategy and family")
    return ax


def plot_metric(df: pd.DataFrame, column: str, label: str, ax: Axes | None = None,
                successful_only: bool = False) -> Axes:
    """Box plot of one per-run metric per strategy (log scale when it spans decades)."""
    ax = _axes(ax, (5, 3.5))
    strategies = sorted(df["strategy"].unique())
    src = df[df.success == 1] if successful_only else df
    data = [_finite(src[src.strategy == s][column]).values if column in src else np.array([])
            for s in strategies]
    ax.boxplot([d if len(d) else [np.nan] for d in data], tick_labels=strategies)
    ax.set_ylabel(label)
    pos = [d[d > 0] for d in data if len(d)]
    if pos and all(len(p) == len(d) for p, d in zip(pos, [d for d in data if len(d)])):
        lo, hi = min(p.min() for p in pos), max(p.max() for p in pos)
        if hi / lo > 1e3:
            ax.set_yscale("log")
    ax.tick_params(axis="x", rotation=30, labelsize=8)
    return ax


def plot_solve_times(df: pd.DataFrame, column: str = "solve_ms_median",
                     ax: Axes | None = None) -> Axes:
    """Histogram (log bins) of the per-run solve times of the MPC strategies [ms]."""
    ax = _axes(ax, (5, 3.5))
    mpc = [s for s in sorted(df["strategy"].unique()) if s.startswith(MPC_PREFIX)]
    drawn = False
    for s in mpc:
        v = _finite(df[df.strategy == s][column]).values
        v = v[v > 0]
        if len(v):
            bins = np.logspace(np.log10(v.min()), np.log10(v.max()) + 1e-9, 30).tolist()
            ax.hist(v, bins=bins, alpha=0.6, label=s, histtype="stepfilled", edgecolor="black")
            drawn = True
    if drawn:
        ax.set_xscale("log")
        ax.legend(fontsize=8)
    else:
        ax.text(0.5, 0.5, "no MPC runs in this batch", ha="center", transform=ax.transAxes)
    ax.set_xlabel(column.replace("solve_ms_", "per-run ") + " solve time [ms]")
    ax.set_ylabel("runs")
    return ax


def success_panels(df: pd.DataFrame, columns: tuple[str, ...] = ("obstacle_size",
                   "obstacle_distance")) -> list[tuple[str, str]]:
    """(family, column) pairs with enough data for a success-against-parameter curve."""
    out = []
    for fam in sorted(df["family"].unique()):
        g = df[df.family == fam]
        for col in columns:
            if col in g and g[col].notna().sum() >= 2 and g[col].nunique() >= 2:
                out.append((fam, col))
    return out


def plot_success_vs(df: pd.DataFrame, family: str, column: str, ax: Axes | None = None,
                    bins: int = 5) -> Axes:
    """Success rate against a scenario parameter (quantile bins) in one family, one curve per
    strategy with its own line style and marker, dodged sideways so coinciding curves stay
    visible."""
    ax = _axes(ax, (5, 3.5))
    g = df[df.family == family]
    strategies = sorted(df["strategy"].unique())
    edges = np.unique(np.quantile(g[column].dropna(), np.linspace(0, 1, bins + 1)))
    if len(edges) < 2:
        edges = np.array([g[column].min(), g[column].max() + 1e-9])
    mids = 0.5 * (edges[:-1] + edges[1:])
    span = float(edges[-1] - edges[0]) or 1.0
    dodge = 0.012 * span
    for k, s in enumerate(strategies):
        gs = g[g.strategy == s]
        b = np.clip(np.digitize(gs[column], edges[1:-1]), 0, len(mids) - 1)
        rates = [gs["success"][b == j].mean() if (b == j).any() else np.nan
                 for j in range(len(mids))]
        ls, marker = STYLES[k % len(STYLES)]
        ax.plot(mids + (k - (len(strategies) - 1) / 2) * dodge, rates, linestyle=ls,
                marker=marker, markersize=5, label=s, alpha=0.9)
    ax.set_ylim(-0.05, 1.05)
    ax.set_xlabel(f"{column.replace('_', ' ')} [m]")
    ax.set_ylabel("success rate")
    ax.set_title(family, fontsize=9)
    return ax


def _figures(df: pd.DataFrame, directory: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    directory.mkdir(parents=True, exist_ok=True)
    paths = []

    fig, ax = plt.subplots(figsize=(11, 4.2))
    plot_success_rates(df, ax)
    paths.append(_save(fig, directory / "success_rate.png", tight=True))

    panels = [("min_clearance", "min clearance [m]", False),
              ("max_object_path_error", "max object path error [m]", False),
              ("max_grasp_error", "max grasp error [m]", False),
              ("final_time", "completion time (successful) [s]", True)]
    fig, axes = plt.subplots(2, 2, figsize=(11, 7))
    for ax, (col, label, ok) in zip(axes.flat, panels):
        plot_metric(df, col, label, ax, successful_only=ok)
    fig.suptitle("Per-run metrics by strategy")
    paths.append(_save(fig, directory / "metrics_boxplots.png"))

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    plot_solve_times(df, "solve_ms_median", axes[0])
    plot_solve_times(df, "solve_ms_p95", axes[1])
    fig.suptitle("MPC solve-time distributions")
    paths.append(_save(fig, directory / "solve_times.png"))

    cells = success_panels(df)
    ncol = 2 if len(cells) > 1 else 1
    nrow = max(1, math.ceil(len(cells) / ncol))
    fig, axes = plt.subplots(nrow, ncol, figsize=(5.5 * ncol, 3.2 * nrow + 0.8), squeeze=False)
    for ax, (fam, col) in zip(axes.flat, cells):
        plot_success_vs(df, fam, col, ax)
    for ax in list(axes.flat)[len(cells):]:
        ax.remove()  # no empty panels
    if not cells:
        fig.text(0.5, 0.5, "no scenario parameters with two or more values", ha="center")
    else:
        handles, labels = axes.flat[0].get_legend_handles_labels()
        fig.legend(handles, labels, loc="upper center", ncol=min(7, len(labels)), fontsize=8,
                   bbox_to_anchor=(0.5, 1.0))
    fig.suptitle("Success against obstacle size and distance (quantile bins)", y=1.04)
    paths.append(_save(fig, directory / "success_vs_obstacle.png", tight=True))
    return paths


def _save(fig: Any, path: Path, tight: bool = False) -> Path:
    """Save and close; ``tight`` for figures with artists outside the axes (a second draw)."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=110, bbox_inches="tight" if tight else None)
    plt.close(fig)
    return path
