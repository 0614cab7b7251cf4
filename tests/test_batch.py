"""The batch runner: SQLite rows, failures recorded, resume after kill -9, Dask = local workers.

Most tests inject stand-in run functions (module-level here, so that spawned worker processes and
Dask workers import them by name) whose metrics are a deterministic function of the scenario, so
the runner is tested apart from the strategies' speed; one test runs the real strategies.
"""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

import pytest

from npd_mpc.batch import (
    BOOKKEEPING_COLUMNS,
    DB_NAME,
    BatchConfig,
    BatchStore,
    execute_task,
    plan_tasks,
    run_batch,
)
from npd_mpc.cli import main
from npd_mpc.errors import ConfigurationError

TESTS = Path(__file__).resolve().parent


def standin_run(scenario: Any, strategy: str) -> dict[str, Any]:
    """Deterministic metrics from the scenario (no simulation)."""
    n = scenario.n_robots
    n_obs = len(scenario.obstacles)
    success = (n + n_obs + len(strategy)) % 3 != 0
    m: dict[str, Any] = {
        "scenario": scenario.name, "strategy": strategy, "success": success,
        "collided": not success, "status": "completed" if success else "collision",
        "reason": "" if success else "stand-in contact",
        "min_clearance": 0.1 * n_obs - 0.25, "max_grasp_error": 1e-3 * n,
        "max_object_path_error": 0.01 * n_obs, "min_X": 0.5, "final_time": scenario.duration,
        "wall_time": 0.001,
    }
    if strategy == "reconfiguration":
        m["feasibility"] = {"feasible": n % 2 == 0, "Tc": 1.0 + n_obs}
    if strategy.startswith("mpc"):
        m["solve_time_ms"] = {"median": 2.0 + n, "p95": 4.0 + n, "max": 9.0 + n}
    return m


def slow_run(scenario: Any, strategy: str) -> dict[str, Any]:
    time.sleep(0.25)
    return standin_run(scenario, strategy)


def flaky_run(scenario: Any, strategy: str) -> dict[str, Any]:
    """potential raises, offset never returns, reconfiguration diverges, mpc kills its worker
    on scenario index 0; auto is fine."""
    if strategy == "potential":
        raise RuntimeError("stand-in failure in the controller")
    if strategy == "offset":
        while True:  # interrupted by the per-run limit
            pass
    if strategy == "mpc" and scenario.name.endswith("-0000"):
        os._exit(3)
    m = standin_run(scenario, strategy)
    if strategy == "reconfiguration":
        m.update(status="non_finite", success=False, reason="state became non-finite")
    return m


def _rows(out: Path) -> list[dict[str, Any]]:
    with BatchStore(out / DB_NAME) as s:
        return s.rows()


def _stable(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The rows without wall-clock timings (columns and metrics entries)."""
    out = []
    for r in rows:
        r = {k: v for k, v in r.items() if k not in BOOKKEEPING_COLUMNS}
        r["metrics"] = {k: v for k, v in json.loads(r["metrics"]).items()
                        if "wall" not in k and "solve_time" not in k}
        out.append(r)
    return out


def test_in_process_batch_stores_one_row_per_run(tmp_path: Path) -> None:
    cfg = BatchConfig(families="all", count=5, seed=4, strategies=("auto", "reconfiguration"),
                      out=tmp_path, workers=0, progress=False)
    s = run_batch(cfg, standin_run)
    assert (s.total, s.ran, s.skipped) == (10, 10, 0)
    rows = _rows(tmp_path)
    scen, tasks = plan_tasks(cfg)
    assert sorted((r["scenario_id"], r["strategy"]) for r in rows) == sorted(t.key for t in tasks)
    by = {(r["scenario_id"], r["strategy"]): r for r in rows}
    for sc in scen:
        r = by[(sc.scenario_id, "reconfiguration")]
        expected = standin_run(sc.scenario(), "reconfiguration")
        assert r["success"] == int(expected["success"]) and r["family"] == sc.family
        assert r["feasible"] == int(expected["feasibility"]["feasible"])
        assert r["params"]["n_robots"] == sc.params["n_robots"]
    with BatchStore(tmp_path / DB_NAME) as st:
        assert st.get_meta("batch")["args"]["count"] == 5
        assert "casadi" in st.get_meta("versions")
        mode = st.conn.execute("PRAGMA journal_mode").fetchone()[0]
    assert mode == "wal"
    # started again with the same arguments: nothing to do
    again = run_batch(cfg, standin_run)
    assert (again.ran, again.skipped) == (0, 10)


def test_failures_are_recorded_and_the_batch_goes_on(tmp_path: Path) -> None:
    cfg = BatchConfig(families="small-hole", count=2, seed=0,
                      strategies=("auto", "potential", "offset", "reconfiguration", "mpc"),
                      out=tmp_path, workers=2, time_limit=2.0, progress=False)
    s = run_batch(cfg, flaky_run)
    assert s.ran == 10
    rows = {(r["idx"], r["strategy"]): r for r in _rows(tmp_path)}
    assert len(rows) == 10
    for i in range(2):
        assert rows[(i, "auto")]["outcome"] == "ok"
        assert rows[(i, "potential")]["outcome"] == "error"
        assert "RuntimeError: stand-in failure" in rows[(i, "potential")]["reason"]
        assert rows[(i, "offset")]["outcome"] == "timeout"
        assert "limit of 2 s" in rows[(i, "offset")]["reason"]
        assert rows[(i, "reconfiguration")]["outcome"] == "diverged"
    assert rows[(0, "mpc")]["outcome"] == "error" and "died" in rows[(0, "mpc")]["reason"]
    assert rows[(1, "mpc")]["outcome"] == "ok"  # in flight with the crash, re-run alone: fine
    # --retry-failed runs the errors and timeouts again (and they fail again the same way)
    retry = run_batch(BatchConfig(**{**cfg.__dict__, "retry_failed": True, "workers": 0,
                                     "strategies": ("auto", "potential"), "extend": True}),
                      flaky_run)
    assert retry.ran == 2 and retry.skipped == 2


def test_watchdog_interrupts_a_pure_python_loop_in_process() -> None:
    cfg = BatchConfig(families="clutter", count=1, seed=0, strategies=("offset",),
                      time_limit=0.3, progress=False)
    _, tasks = plan_tasks(cfg)
    t0 = time.perf_counter()
    row = execute_task(tasks[0], flaky_run)
    assert row["outcome"] == "timeout" and time.perf_counter() - t0 < 5.0


_KILL_SCRIPT = textwrap.dedent("""
    import sys
    sys.path.insert(0, {tests!r})
    from test_batch import slow_run
    from npd_mpc.batch import BatchConfig, run_batch
    run_batch(BatchConfig(families="all", count=8, seed=1, strategies=("auto", "potential"),
                          out={out!r}, workers=2, progress=False), slow_run)
""")


def _count(db: Path) -> int:
    try:
        con = sqlite3.connect(db, timeout=5.0)
        try:
            return con.execute("SELECT COUNT(*) FROM runs").fetchone()[0]
        finally:
            con.close()
    except sqlite3.Error:
        return 0


def test_resume_after_kill_9_loses_and_duplicates_nothing(tmp_path: Path) -> None:
    out = tmp_path / "killed"
    script = _KILL_SCRIPT.format(tests=str(TESTS), out=str(out))
    proc = subprocess.Popen([sys.executable, "-c", script], start_new_session=True)
    try:
        deadline = time.monotonic() + 60.0
        while _count(out / DB_NAME) < 4 and time.monotonic() < deadline:
            assert proc.poll() is None, "the batch ended before it could be killed"
            time.sleep(0.05)
        os.killpg(proc.pid, signal.SIGKILL)  # the batch and its workers, mid-run
    finally:
        proc.wait(timeout=30)
    before = {(r["scenario_id"], r["strategy"]): r for r in _rows(out)}
    assert 4 <= len(before) < 16
    subprocess.run([sys.executable, "-c", script], check=True, timeout=120)
    after = _rows(out)
    keys = [(r["scenario_id"], r["strategy"]) for r in after]
    assert len(keys) == len(set(keys)) == 16
    for r in after:  # what was stored before the kill was kept, not run again
        k = (r["scenario_id"], r["strategy"])
        if k in before:
            assert r["finished_at"] == before[k]["finished_at"]
    clean = tmp_path / "clean"
    run_batch(BatchConfig(families="all", count=8, seed=1, strategies=("auto", "potential"),
                          out=clean, workers=0, progress=False), standin_run)
    assert _stable(after) == _stable(_rows(clean))


def test_dask_cluster_matches_local_workers(tmp_path: Path) -> None:
    from distributed import LocalCluster

    common = dict(families="corridor,small-hole", count=4, seed=9,
                  strategies=("auto", "reconfiguration", "mpc-osqp"), progress=False)
    run_batch(BatchConfig(**common, out=tmp_path / "local", workers=2), standin_run)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=None, host="127.0.0.1") as cluster:
        s = run_batch(BatchConfig(**common, out=tmp_path / "dask",
                                  scheduler=cluster.scheduler_address), standin_run)
        # failures and the per-run limit work in Dask's worker threads too
        run_batch(BatchConfig(families="clutter", count=1, seed=0,
                              strategies=("potential", "offset"), out=tmp_path / "flaky",
                              scheduler=cluster.scheduler_address, time_limit=1.0,
                              progress=False), flaky_run)
    assert s.ran == 12
    outcomes = {r["strategy"]: r["outcome"] for r in _rows(tmp_path / "flaky")}
    assert outcomes == {"potential": "error", "offset": "timeout"}
    local, dask = _rows(tmp_path / "local"), _rows(tmp_path / "dask")
    assert len(local) == 12 and _stable(local) == _stable(dask)


def test_real_strategies_same_arguments_same_results(tmp_path: Path) -> None:
    args = ["batch", "--family", "small-hole,clutter", "--count", "2", "--seed", "5",
            "--strategies", "potential,reconfiguration", "--duration", "1.5", "--workers", "0",
            "--no-progress"]
    assert main(args + ["--out", str(tmp_path / "a")]) == 0
    assert main(args + ["--out", str(tmp_path / "b")]) == 0
    a, b = _rows(tmp_path / "a"), _rows(tmp_path / "b")
    assert len(a) == 4 and {r["outcome"] for r in a} <= {"ok", "diverged"}
    assert all(r["final_time"] is not None for r in a if r["sim_status"] != "infeasible")
    assert _stable(a) == _stable(b)


def test_bad_arguments_are_one_line_errors(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    with pytest.raises(ConfigurationError, match="unknown strategy 'bogus'"):
        BatchConfig(families="all", count=2, seed=0, strategies="auto,bogus")
    assert main(["batch", "--count", "0", "--out", str(tmp_path)]) == 2
    assert main(["batch", "--count", "2", "--strategies", "auto"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all(e.startswith("npd-mpc: error: ") for e in err)
    assert "--out DIR is required" in err[1]
